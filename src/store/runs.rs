//! The loop's artifacts: reward versions, relabeled datasets, policy runs and evaluations.
//! Files live under the data dir; these rows say what they are and which job made them.
//! Reward versions and relabels are written by their job once the files exist (`job_id`
//! UNIQUE: a job run again after a crash finds its row); runs and evaluations are written
//! together with their job, so the page lists them while they are queued.

use super::jobs::{NewJob, insert_job};
use super::{Result, Store, StoreError, is_unique_violation, now_ms};
use serde::Serialize;

/// A reward model trained on a project's labels.
#[derive(Debug, Clone, Serialize, sqlx::FromRow)]
pub struct RewardVersionRow {
    /// Id (global).
    pub id: i64,
    /// Project.
    pub project_id: i64,
    /// 1, 2, ... within the project.
    pub version: i64,
    /// The job that trained it.
    pub job_id: i64,
    /// The version a fine-tune continued.
    pub parent_id: Option<i64>,
    /// `scratch` or `fine-tune`.
    pub mode: String,
    /// Model folder, relative to the data dir.
    pub path: String,
    /// Crowd labels in the set.
    pub label_count: i64,
    /// Pairs they aggregate to.
    pub pair_count: i64,
    /// SHA-256 of the label set file (`labels.jsonl` in the folder).
    pub labels_sha256: String,
    /// How labels were aggregated.
    pub aggregation: String,
    /// Accuracy on the held-out pairs.
    pub heldout_accuracy: Option<f64>,
    /// Held-out pairs.
    pub heldout_pairs: i64,
    /// Last training accuracy.
    pub train_accuracy: f64,
    /// Training time.
    pub seconds: f64,
    /// Created, epoch ms.
    pub created_ms: i64,
}

/// A reward version to record (the number is given by the store).
#[derive(Debug, Clone)]
pub struct NewRewardVersion {
    /// Project.
    pub project_id: i64,
    /// The job that trained it.
    pub job_id: i64,
    /// Continued version.
    pub parent_id: Option<i64>,
    /// `scratch` or `fine-tune`.
    pub mode: String,
    /// Model folder.
    pub path: String,
    /// Crowd labels.
    pub label_count: i64,
    /// Aggregated pairs.
    pub pair_count: i64,
    /// Label set hash.
    pub labels_sha256: String,
    /// Aggregation.
    pub aggregation: String,
    /// Held-out accuracy.
    pub heldout_accuracy: Option<f64>,
    /// Held-out pairs.
    pub heldout_pairs: i64,
    /// Training accuracy.
    pub train_accuracy: f64,
    /// Seconds.
    pub seconds: f64,
}

/// A relabeled dataset.
#[derive(Debug, Clone, Serialize, sqlx::FromRow)]
pub struct RelabelRow {
    /// Id.
    pub id: i64,
    /// Project.
    pub project_id: i64,
    /// The reward version it used.
    pub reward_version_id: i64,
    /// The job that made it.
    pub job_id: i64,
    /// Normalization (`ensemble`, ...).
    pub normalization: String,
    /// D4RL file, relative to the data dir.
    pub path: String,
    /// Rows.
    pub rows_count: i64,
    /// Pearson correlation with the true reward, when known.
    pub pearson: Option<f64>,
    /// Created.
    pub created_ms: i64,
}

/// A policy run.
#[derive(Debug, Clone, Serialize, sqlx::FromRow)]
pub struct RunRow {
    /// Id.
    pub id: i64,
    /// Project.
    pub project_id: i64,
    /// The relabeled dataset (None: the true reward).
    pub relabel_id: Option<i64>,
    /// `dtr`, `dt`, `td3bc`, `iql`.
    pub algo: String,
    /// A name for the page.
    pub name: String,
    /// The pipeline's TrainSpec, JSON (paths relative to the data dir).
    pub spec_json: String,
    /// Run folder, relative to the data dir.
    pub path: String,
    /// Its job.
    pub job_id: Option<i64>,
    /// The RunSummary, JSON, once finished.
    pub summary_json: Option<String>,
    /// Who launched it.
    pub created_by: Option<i64>,
    /// Created.
    pub created_ms: i64,
}

/// An evaluation of a run.
#[derive(Debug, Clone, Serialize, sqlx::FromRow)]
pub struct EvaluationRow {
    /// Id.
    pub id: i64,
    /// The run.
    pub run_id: i64,
    /// Project.
    pub project_id: i64,
    /// Episodes.
    pub episodes: i64,
    /// Seed of episode 0.
    pub seed: i64,
    /// 1: the best evaluation's policy, 0: the last.
    pub best: i64,
    /// MCAP folder, relative to the data dir.
    pub path: String,
    /// Its job.
    pub job_id: Option<i64>,
    /// The EvalReport, JSON, once finished.
    pub report_json: Option<String>,
    /// Created.
    pub created_ms: i64,
}

/// A run to create: what names it.
#[derive(Debug, Clone)]
pub struct NewRun<'a> {
    /// Project.
    pub project_id: i64,
    /// The relabeled dataset it trains on (`None`: ground truth).
    pub relabel_id: Option<i64>,
    /// Algorithm name.
    pub algo: &'a str,
    /// Display name.
    pub name: &'a str,
    /// Who launched it.
    pub created_by: Option<i64>,
}

impl Store {
    /// One row of `table` by id; `what` names it in the not-found error.
    async fn row_by_id<T>(&self, table: &'static str, what: &str, id: i64) -> Result<T>
    where
        T: for<'r> sqlx::FromRow<'r, sqlx::any::AnyRow> + Send + Unpin,
    {
        sqlx::query_as(sqlx::AssertSqlSafe(format!("SELECT * FROM {table} WHERE id = $1")))
            .bind(id)
            .fetch_optional(self.reader())
            .await?
            .ok_or_else(|| StoreError::NotFound(format!("{what} {id}")))
    }

    /// Sets the JSON text column `column` of row `id` of `table` (a finished job's result).
    async fn set_json(
        &self,
        table: &'static str,
        column: &'static str,
        id: i64,
        v: &serde_json::Value,
    ) -> Result<()> {
        sqlx::query(sqlx::AssertSqlSafe(format!("UPDATE {table} SET {column} = $1 WHERE id = $2")))
            .bind(v.to_string())
            .bind(id)
            .execute(self.write_pool())
            .await?;
        Ok(())
    }

    /// Records a reward version under the next number; a job that already recorded one gets
    /// that one back.
    pub async fn add_reward_version(&self, v: &NewRewardVersion) -> Result<RewardVersionRow> {
        if let Some(done) = self.reward_version_of_job(v.job_id).await? {
            return Ok(done);
        }
        let mut tx = self.begin_write().await?;
        // The next number is read and written in one write transaction (BEGIN IMMEDIATE on
        // SQLite); on PostgreSQL two racing jobs meet UNIQUE (project_id, version) instead.
        let id: i64 = sqlx::query_scalar(
            "INSERT INTO reward_versions (project_id, version, job_id, parent_id, mode, path, label_count, pair_count,
                 labels_sha256, aggregation, heldout_accuracy, heldout_pairs, train_accuracy, seconds, created_ms)
             SELECT $1, COALESCE(MAX(version), 0) + 1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11, $12, $13, $14
             FROM reward_versions WHERE project_id = $1
             RETURNING id",
        )
        .bind(v.project_id)
        .bind(v.job_id)
        .bind(v.parent_id)
        .bind(&v.mode)
        .bind(&v.path)
        .bind(v.label_count)
        .bind(v.pair_count)
        .bind(&v.labels_sha256)
        .bind(&v.aggregation)
        .bind(v.heldout_accuracy)
        .bind(v.heldout_pairs)
        .bind(v.train_accuracy)
        .bind(v.seconds)
        .bind(now_ms())
        .fetch_one(&mut *tx)
        .await
        .map_err(|e| {
            if is_unique_violation(&e) {
                StoreError::Conflict("another reward version was recorded at the same time; retry".into())
            } else {
                e.into()
            }
        })?;
        tx.commit().await?;
        self.reward_version(id).await
    }

    async fn reward_version_of_job(&self, job_id: i64) -> Result<Option<RewardVersionRow>> {
        Ok(sqlx::query_as("SELECT * FROM reward_versions WHERE job_id = $1")
            .bind(job_id)
            .fetch_optional(self.reader())
            .await?)
    }

    /// One reward version.
    pub async fn reward_version(&self, id: i64) -> Result<RewardVersionRow> {
        self.row_by_id("reward_versions", "reward version", id).await
    }

    /// A project's reward versions, oldest first.
    pub async fn reward_versions(&self, project_id: i64) -> Result<Vec<RewardVersionRow>> {
        Ok(sqlx::query_as("SELECT * FROM reward_versions WHERE project_id = $1 ORDER BY version")
            .bind(project_id)
            .fetch_all(self.reader())
            .await?)
    }

    /// A project's newest reward version.
    pub async fn latest_reward_version(&self, project_id: i64) -> Result<Option<RewardVersionRow>> {
        Ok(sqlx::query_as(
            "SELECT * FROM reward_versions WHERE project_id = $1 ORDER BY version DESC LIMIT 1",
        )
        .bind(project_id)
        .fetch_optional(self.reader())
        .await?)
    }

    /// Records a relabeled dataset; a job that already recorded one gets that one back.
    #[allow(clippy::too_many_arguments)]
    pub async fn add_relabel(
        &self,
        project_id: i64,
        reward_version_id: i64,
        job_id: i64,
        normalization: &str,
        path: &str,
        rows: i64,
        pearson: Option<f64>,
    ) -> Result<RelabelRow> {
        let inserted = sqlx::query(
            "INSERT INTO relabels (project_id, reward_version_id, job_id, normalization, path, rows_count, pearson, created_ms)
             VALUES ($1, $2, $3, $4, $5, $6, $7, $8)",
        )
        .bind(project_id)
        .bind(reward_version_id)
        .bind(job_id)
        .bind(normalization)
        .bind(path)
        .bind(rows)
        .bind(pearson)
        .bind(now_ms())
        .execute(self.write_pool())
        .await;
        match inserted {
            Ok(_) => {}
            // Recorded by an earlier attempt of the same job.
            Err(e) if is_unique_violation(&e) => {}
            Err(e) => return Err(e.into()),
        }
        sqlx::query_as("SELECT * FROM relabels WHERE job_id = $1")
            .bind(job_id)
            .fetch_optional(self.reader())
            .await?
            .ok_or_else(|| StoreError::NotFound(format!("relabel of job {job_id}")))
    }

    /// One relabeled dataset.
    pub async fn relabel(&self, id: i64) -> Result<RelabelRow> {
        self.row_by_id("relabels", "relabeled dataset", id).await
    }

    /// A project's relabeled datasets, oldest first.
    pub async fn relabels(&self, project_id: i64) -> Result<Vec<RelabelRow>> {
        Ok(sqlx::query_as("SELECT * FROM relabels WHERE project_id = $1 ORDER BY id")
            .bind(project_id)
            .fetch_all(self.reader())
            .await?)
    }

    /// Creates a run and its job in one transaction. `spec` (the spec and the folder) and
    /// `job` get the run's id.
    pub async fn create_run(
        &self,
        run: &NewRun<'_>,
        spec: impl FnOnce(i64) -> (String, String),
        job: impl FnOnce(i64) -> NewJob,
    ) -> Result<RunRow> {
        let mut tx = self.begin_write().await?;
        let id: i64 = sqlx::query_scalar(
            "INSERT INTO runs (project_id, relabel_id, algo, name, spec_json, path, created_by, created_ms)
             VALUES ($1, $2, $3, $4, '', '', $5, $6)
             RETURNING id",
        )
        .bind(run.project_id)
        .bind(run.relabel_id)
        .bind(run.algo)
        .bind(run.name)
        .bind(run.created_by)
        .bind(now_ms())
        .fetch_one(&mut *tx)
        .await?;
        let (spec_json, path) = spec(id);
        attach_job(&mut tx, "runs", id, run.project_id, job(id), [("spec_json", spec_json), ("path", path)])
            .await?;
        tx.commit().await?;
        self.run(id).await
    }

    /// One run.
    pub async fn run(&self, id: i64) -> Result<RunRow> {
        self.row_by_id("runs", "run", id).await
    }

    /// A project's runs, newest first.
    pub async fn runs(&self, project_id: i64) -> Result<Vec<RunRow>> {
        Ok(sqlx::query_as("SELECT * FROM runs WHERE project_id = $1 ORDER BY id DESC")
            .bind(project_id)
            .fetch_all(self.reader())
            .await?)
    }

    /// The newest finished run (one with a summary) of learner `algo` in any project: the
    /// pace a run form estimates from before its project has finished one.
    pub async fn newest_finished_run(&self, algo: &str) -> Result<Option<RunRow>> {
        Ok(sqlx::query_as(
            "SELECT * FROM runs WHERE algo = $1 AND summary_json IS NOT NULL ORDER BY id DESC LIMIT 1",
        )
        .bind(algo)
        .fetch_optional(self.reader())
        .await?)
    }

    /// Stores a finished run's summary.
    pub async fn set_run_summary(&self, id: i64, summary: &serde_json::Value) -> Result<()> {
        self.set_json("runs", "summary_json", id, summary).await
    }

    /// Creates an evaluation and its job in one transaction; `path` and `job` get its id.
    pub async fn create_evaluation(
        &self,
        run: &RunRow,
        episodes: i64,
        seed: i64,
        best: bool,
        path: impl FnOnce(i64) -> String,
        job: impl FnOnce(i64) -> NewJob,
    ) -> Result<EvaluationRow> {
        let mut tx = self.begin_write().await?;
        let id: i64 = sqlx::query_scalar(
            "INSERT INTO evaluations (run_id, project_id, episodes, seed, best, path, created_ms)
             VALUES ($1, $2, $3, $4, $5, '', $6)
             RETURNING id",
        )
        .bind(run.id)
        .bind(run.project_id)
        .bind(episodes)
        .bind(seed)
        .bind(i64::from(best))
        .bind(now_ms())
        .fetch_one(&mut *tx)
        .await?;
        attach_job(&mut tx, "evaluations", id, run.project_id, job(id), [("path", path(id))]).await?;
        tx.commit().await?;
        self.evaluation(id).await
    }

    /// One evaluation.
    pub async fn evaluation(&self, id: i64) -> Result<EvaluationRow> {
        self.row_by_id("evaluations", "evaluation", id).await
    }

    /// A run's evaluations, oldest first.
    pub async fn evaluations(&self, run_id: i64) -> Result<Vec<EvaluationRow>> {
        Ok(sqlx::query_as("SELECT * FROM evaluations WHERE run_id = $1 ORDER BY id")
            .bind(run_id)
            .fetch_all(self.reader())
            .await?)
    }

    /// Stores a finished evaluation's report.
    pub async fn set_evaluation_report(&self, id: i64, report: &serde_json::Value) -> Result<()> {
        self.set_json("evaluations", "report_json", id, report).await
    }

    /// Crowd labels of a project (query, gold and repeat pairs; skips and practice left out):
    /// what a reward version is trained on, counted to decide when to retrain.
    pub async fn crowd_label_count(&self, project_id: i64) -> Result<i64> {
        Ok(sqlx::query_scalar(sqlx::AssertSqlSafe(format!(
            "SELECT COUNT(*) FROM labels l JOIN pairs p ON p.id = l.pair_id \
             WHERE l.project_id = $1 AND l.y IS NOT NULL AND p.kind <> 'practice' AND {}",
            super::labels::COUNTED
        )))
        .bind(project_id)
        .fetch_one(self.reader())
        .await?)
    }
}

/// The second half of creating a row that a job works on, in the row's transaction: the job,
/// then the row's `job_id` and the columns that needed the row's id (its folder, its spec).
async fn attach_job<const N: usize>(
    tx: &mut sqlx::Transaction<'static, sqlx::Any>,
    table: &'static str,
    id: i64,
    project_id: i64,
    job: NewJob,
    columns: [(&'static str, String); N],
) -> Result<()> {
    let job_id = insert_job(tx, job.kind, Some(project_id), &job.payload, job.max_attempts).await?;
    let sets: Vec<String> =
        columns.iter().enumerate().map(|(i, (c, _))| format!("{c} = ${}", i + 1)).collect();
    let sql = format!("UPDATE {table} SET {}, job_id = ${} WHERE id = ${}", sets.join(", "), N + 1, N + 2);
    let mut q = sqlx::query(sqlx::AssertSqlSafe(sql));
    for (_, v) in columns {
        q = q.bind(v);
    }
    q.bind(job_id).bind(id).execute(&mut **tx).await?;
    Ok(())
}
