//! Projects, their datasets (files under the data dir, hash recorded) and segment pairs.

use super::columns::{parsed, segment};
use super::{Result, Store, StoreError, now_ms};
use sqlx::any::AnyRow;
use sqlx::{FromRow, Row};

/// A dataset file to record.
#[derive(Debug, Clone)]
pub struct NewDataset {
    /// Display name.
    pub name: String,
    /// Path relative to the data dir.
    pub path: String,
    /// SHA-256 of the file, hex.
    pub sha256: String,
    /// `d4rl`, `minari`, ...
    pub format: String,
    /// The built-in environment that can draw it, if any.
    pub env: Option<String>,
    /// Raw rows.
    pub rows: i64,
    /// Episodes.
    pub episodes: i64,
}

/// A recorded dataset.
#[derive(Debug, Clone, serde::Serialize, FromRow)]
pub struct DatasetRow {
    /// Id.
    pub id: i64,
    /// Display name.
    pub name: String,
    /// Path relative to the data dir.
    pub path: String,
    /// SHA-256, hex.
    pub sha256: String,
    /// Layout.
    pub format: String,
    /// Drawing environment.
    pub env: Option<String>,
    /// Raw rows.
    #[sqlx(rename = "rows_count")]
    pub rows: i64,
    /// Episodes.
    pub episodes: i64,
}

/// A project's settings at creation.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize, FromRow)]
pub struct NewProject {
    /// Name.
    pub name: String,
    /// The built-in environment (drawing and, for generated data, the dataset).
    pub env: Option<String>,
    /// Shown to annotators before they start (plain text).
    pub instructions: String,
    /// Rows per segment.
    pub segment_len: i64,
    /// Query sampler name (`uniform`, `disagreement`, ...).
    pub sampler: String,
    /// k: labels wanted per query pair.
    pub labels_per_pair: i64,
    /// Share of gold pairs among what an annotator is shown.
    pub gold_share: f64,
    /// Share of repeated pairs (consistency checks).
    pub repeat_share: f64,
    /// Practice pairs before real work.
    pub practice_pairs: i64,
    /// How long a shown pair stays reserved for its annotator.
    pub lease_ms: i64,
    /// Shown when an annotator finishes (crowd platforms' completion code).
    pub completion_code: String,
    /// Retrain the reward every this many new crowd labels (0: only on demand).
    pub retrain_every: i64,
    /// How several labels of a pair become one target (`mean`, `majority`,
    /// `reliability-weighted`).
    pub aggregation: String,
}

/// A stored project.
#[derive(Debug, Clone, serde::Serialize, FromRow)]
pub struct ProjectRow {
    /// Id.
    pub id: i64,
    /// `preparing` (its job runs), `ready`, `failed`.
    pub status: String,
    /// The dataset once prepared.
    pub dataset_id: Option<i64>,
    /// Settings.
    #[serde(flatten)]
    #[sqlx(flatten)]
    pub settings: NewProject,
    /// Created, epoch ms.
    pub created_ms: i64,
    /// Raised by every settings save ([`Store::update_project_settings`]).
    pub settings_version: i64,
}

/// What a pair is for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PairKind {
    /// Crowd work: k labels.
    Query,
    /// Known answer, shown to every annotator, scores them.
    Gold,
    /// Known answer, shown first with feedback; not crowd data.
    Practice,
    /// A query shown again (segments swapped) to those who labeled it.
    Repeat,
}

impl PairKind {
    /// Stored name.
    pub fn as_str(self) -> &'static str {
        match self {
            PairKind::Query => "query",
            PairKind::Gold => "gold",
            PairKind::Practice => "practice",
            PairKind::Repeat => "repeat",
        }
    }
}

impl TryFrom<String> for PairKind {
    type Error = String;

    fn try_from(s: String) -> std::result::Result<PairKind, String> {
        Ok(match s.as_str() {
            "query" => PairKind::Query,
            "gold" => PairKind::Gold,
            "practice" => PairKind::Practice,
            "repeat" => PairKind::Repeat,
            _ => return Err(format!("stored pair kind {s:?}")),
        })
    }
}

/// A pair to insert.
#[derive(Debug, Clone)]
pub struct NewPair {
    /// Kind.
    pub kind: PairKind,
    /// Segment a: (start, len) in raw rows.
    pub a: (i64, i64),
    /// Segment b.
    pub b: (i64, i64),
    /// The known y (gold, practice).
    pub gold_y: Option<f64>,
    /// Who knew it: `oracle` or `researcher`.
    pub gold_source: Option<String>,
    /// The query a repeat repeats.
    pub repeat_of: Option<i64>,
    /// Which sampler chose it (`uniform`, `disagreement@v2`), for query pairs.
    pub sampler: Option<String>,
    /// Pairs with a higher priority are served first (0: the queue's random order).
    pub priority: i64,
}

/// A stored pair.
#[derive(Debug, Clone, serde::Serialize)]
pub struct PairRow {
    /// Id.
    pub id: i64,
    /// Project.
    pub project_id: i64,
    /// Kind.
    pub kind: PairKind,
    /// Segment a (start, len).
    pub a: (i64, i64),
    /// Segment b.
    pub b: (i64, i64),
    /// Known answer.
    pub gold_y: Option<f64>,
    /// Repeated query.
    pub repeat_of: Option<i64>,
    /// Which sampler chose it (`uniform`, `disagreement@v2`); `None` before samplers were recorded.
    pub sampler: Option<String>,
}

/// Written out, not derived: the segments are two columns each.
impl<'r> FromRow<'r, AnyRow> for PairRow {
    fn from_row(r: &'r AnyRow) -> sqlx::Result<PairRow> {
        Ok(PairRow {
            id: r.try_get("id")?,
            project_id: r.try_get("project_id")?,
            kind: parsed(r, "kind")?,
            a: segment(r, "a")?,
            b: segment(r, "b")?,
            gold_y: r.try_get("gold_y")?,
            repeat_of: r.try_get("repeat_of")?,
            sampler: r.try_get("sampler")?,
        })
    }
}

pub(super) const PAIR_COLS: &str =
    "id, project_id, kind, a_start, a_len, b_start, b_len, gold_y, repeat_of, sampler";
const PROJECT_COLS: &str = "id, status, dataset_id, name, env, instructions, segment_len, sampler, \
    labels_per_pair, gold_share, repeat_share, practice_pairs, lease_ms, completion_code, created_ms, \
    retrain_every, aggregation, settings_version";

impl Store {
    /// Records a dataset file.
    pub async fn create_dataset(&self, d: &NewDataset) -> Result<DatasetRow> {
        let id: i64 = sqlx::query_scalar(
            "INSERT INTO datasets (name, path, sha256, format, env, rows_count, episodes, created_ms) \
             VALUES ($1, $2, $3, $4, $5, $6, $7, $8) RETURNING id",
        )
        .bind(&d.name)
        .bind(&d.path)
        .bind(&d.sha256)
        .bind(&d.format)
        .bind(&d.env)
        .bind(d.rows)
        .bind(d.episodes)
        .bind(now_ms())
        .fetch_all(self.write_pool())
        .await
        .and_then(super::one)?;
        self.dataset(id).await
    }

    /// One dataset.
    pub async fn dataset(&self, id: i64) -> Result<DatasetRow> {
        sqlx::query_as(
            "SELECT id, name, path, sha256, format, env, rows_count, episodes FROM datasets WHERE id = $1",
        )
        .bind(id)
        .fetch_optional(self.reader())
        .await?
        .ok_or_else(|| StoreError::NotFound(format!("dataset {id}")))
    }

    /// Creates a project in `preparing` state; its creator (if a user) is its owner.
    pub async fn create_project(&self, p: &NewProject, created_by: Option<i64>) -> Result<ProjectRow> {
        let mut tx = self.begin_write().await?;
        let now = now_ms();
        let id: i64 = sqlx::query_scalar(
            "INSERT INTO projects (name, status, env, instructions, segment_len, sampler, labels_per_pair, \
             gold_share, repeat_share, practice_pairs, lease_ms, completion_code, created_by, created_ms, retrain_every, aggregation) \
             VALUES ($1, 'preparing', $2, $3, $4, $5, $6, $7, $8, $9, $10, $11, $12, $13, $14, $15) RETURNING id",
        )
        .bind(&p.name)
        .bind(&p.env)
        .bind(&p.instructions)
        .bind(p.segment_len)
        .bind(&p.sampler)
        .bind(p.labels_per_pair)
        .bind(p.gold_share)
        .bind(p.repeat_share)
        .bind(p.practice_pairs)
        .bind(p.lease_ms)
        .bind(&p.completion_code)
        .bind(created_by)
        .bind(now)
        .bind(p.retrain_every)
        .bind(&p.aggregation)
        .fetch_one(&mut *tx)
        .await?;
        if let Some(user) = created_by {
            sqlx::query(
                "INSERT INTO project_members (project_id, user_id, role, added_ms) VALUES ($1, $2, 'owner', $3)",
            )
            .bind(id)
            .bind(user)
            .bind(now)
            .execute(&mut *tx)
            .await?;
        }
        tx.commit().await?;
        self.project(id).await
    }

    /// One project.
    pub async fn project(&self, id: i64) -> Result<ProjectRow> {
        sqlx::query_as(sqlx::AssertSqlSafe(format!("SELECT {PROJECT_COLS} FROM projects WHERE id = $1")))
            .bind(id)
            .fetch_optional(self.reader())
            .await?
            .ok_or_else(|| StoreError::NotFound(format!("project {id}")))
    }

    /// All projects, newest first.
    pub async fn projects(&self) -> Result<Vec<ProjectRow>> {
        Ok(sqlx::query_as(sqlx::AssertSqlSafe(format!(
            "SELECT {PROJECT_COLS} FROM projects ORDER BY id DESC"
        )))
        .fetch_all(self.reader())
        .await?)
    }

    /// Marks a project ready (with its dataset) or failed.
    pub async fn set_project_status(&self, id: i64, status: &str, dataset_id: Option<i64>) -> Result<()> {
        sqlx::query("UPDATE projects SET status = $1, dataset_id = COALESCE($2, dataset_id) WHERE id = $3")
            .bind(status)
            .bind(dataset_id)
            .bind(id)
            .execute(self.write_pool())
            .await?;
        Ok(())
    }

    /// Updates the settings a researcher may change after creation.
    /// Saves a project's settings if they are still at `version` (what the form was made
    /// from; `None`: whatever they are), raising it; `false` when another save came first.
    pub async fn update_project_settings(
        &self,
        id: i64,
        p: &NewProject,
        version: Option<i64>,
    ) -> Result<bool> {
        let done = sqlx::query(
            "UPDATE projects SET name = $1, instructions = $2, labels_per_pair = $3, gold_share = $4, \
             repeat_share = $5, lease_ms = $6, completion_code = $7, sampler = $8, retrain_every = $9, \
             aggregation = $10, settings_version = settings_version + 1 \
             WHERE id = $11 AND ($12 < 0 OR settings_version = $12)",
        )
        .bind(&p.name)
        .bind(&p.instructions)
        .bind(p.labels_per_pair)
        .bind(p.gold_share)
        .bind(p.repeat_share)
        .bind(p.lease_ms)
        .bind(&p.completion_code)
        .bind(&p.sampler)
        .bind(p.retrain_every)
        .bind(&p.aggregation)
        .bind(id)
        .bind(version.unwrap_or(-1))
        .execute(self.write_pool())
        .await?;
        Ok(done.rows_affected() == 1)
    }

    /// Inserts pairs in one transaction; returns their ids in order.
    pub async fn insert_pairs(&self, project_id: i64, pairs: &[NewPair]) -> Result<Vec<i64>> {
        let mut tx = self.begin_write().await?;
        let now = now_ms();
        let mut ids = Vec::with_capacity(pairs.len());
        for p in pairs {
            let id: i64 = sqlx::query_scalar(
                "INSERT INTO pairs (project_id, kind, a_start, a_len, b_start, b_len, gold_y, gold_source, repeat_of, created_ms, sampler, priority) \
                 VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11, $12) RETURNING id",
            )
            .bind(project_id)
            .bind(p.kind.as_str())
            .bind(p.a.0)
            .bind(p.a.1)
            .bind(p.b.0)
            .bind(p.b.1)
            .bind(p.gold_y)
            .bind(&p.gold_source)
            .bind(p.repeat_of)
            .bind(now)
            .bind(&p.sampler)
            .bind(p.priority)
            .fetch_one(&mut *tx)
            .await?;
            ids.push(id);
        }
        tx.commit().await?;
        Ok(ids)
    }

    /// One pair.
    pub async fn pair(&self, id: i64) -> Result<PairRow> {
        sqlx::query_as(sqlx::AssertSqlSafe(format!("SELECT {PAIR_COLS} FROM pairs WHERE id = $1")))
            .bind(id)
            .fetch_optional(self.reader())
            .await?
            .ok_or_else(|| StoreError::NotFound(format!("pair {id}")))
    }

    /// A project's pairs, by id.
    pub async fn pairs(&self, project_id: i64) -> Result<Vec<PairRow>> {
        Ok(sqlx::query_as(sqlx::AssertSqlSafe(format!(
            "SELECT {PAIR_COLS} FROM pairs WHERE project_id = $1 ORDER BY id"
        )))
        .bind(project_id)
        .fetch_all(self.reader())
        .await?)
    }

    /// Sets a gold answer (the researcher's, or the oracle's), turning a pair into gold.
    pub async fn set_gold(&self, pair_id: i64, y: f64, source: &str) -> Result<()> {
        let done = sqlx::query(
            "UPDATE pairs SET gold_y = $1, gold_source = $2 WHERE id = $3 AND kind IN ('gold', 'practice')",
        )
        .bind(y)
        .bind(source)
        .bind(pair_id)
        .execute(self.write_pool())
        .await?;
        match done.rows_affected() {
            0 => Err(StoreError::NotFound(format!("gold or practice pair {pair_id}"))),
            _ => Ok(()),
        }
    }
}
