//! Labels: an annotator's answer to a leased pair, stored once (a retry with the same key is
//! the same label), taken back within the undo window, and read back for a project or a person.
//! The schema's `UNIQUE (pair_id, annotator_id)` and `UNIQUE (annotator_id, idempotency_key)`
//! keep an annotator from labeling a pair twice and a retried submit from landing twice.

use super::columns::{Flag, parsed, segment};
use super::work::{LEASE_SELECT, LeaseRow};
use super::{PairKind, Result, Store, StoreError, now_ms};
use sqlx::any::AnyRow;
use sqlx::{FromRow, Row};

pub use crate::data::labels::{Choice, Shown};

/// A label submission.
#[derive(Debug, Clone)]
pub struct Submit {
    /// The pair.
    pub pair_id: i64,
    /// Who.
    pub annotator_id: i64,
    /// What.
    pub choice: Choice,
    /// Why skipped (required for a skip).
    pub skip_reason: Option<String>,
    /// Milliseconds from showing the pair to the answer.
    pub response_ms: i64,
    /// The client's key for this submit; a retry with the same key is stored once.
    pub idempotency_key: String,
}

/// A stored label.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct LabelRow {
    /// Id.
    pub id: i64,
    /// Project.
    pub project_id: i64,
    /// Pair.
    pub pair_id: i64,
    /// Pair kind.
    pub kind: PairKind,
    /// Annotator.
    pub annotator_id: i64,
    /// y, or `None` for a skip.
    pub y: Option<f64>,
    /// Why skipped.
    pub skip_reason: Option<String>,
    /// Shown order.
    pub shown: Shown,
    /// Response time.
    pub response_ms: i64,
    /// The client's key.
    pub idempotency_key: String,
    /// Submitted after the lease expired.
    pub late: bool,
    /// Stored, epoch ms.
    pub created_ms: i64,
    /// Segments, for exports.
    pub a: (i64, i64),
    /// Segment b.
    pub b: (i64, i64),
    /// The pair's known answer.
    pub gold_y: Option<f64>,
    /// The query a repeat repeats.
    pub repeat_of: Option<i64>,
}

/// What a submit did.
#[derive(Debug, Clone, PartialEq)]
pub enum SubmitOutcome {
    /// Stored now.
    Stored(LabelRow),
    /// The same idempotency key was stored before: that label, unchanged.
    Replayed(LabelRow),
}

impl SubmitOutcome {
    /// The label either way.
    pub fn label(&self) -> &LabelRow {
        match self {
            SubmitOutcome::Stored(l) | SubmitOutcome::Replayed(l) => l,
        }
    }
}

/// What an undo did.
#[derive(Debug, Clone)]
pub struct UndoOutcome {
    /// The label as it was (kept in the audit log).
    pub removed: LabelRow,
    /// The lease the pair is back on, to show it again.
    pub lease: LeaseRow,
}

/// The labels that count: the crowd's, and those of imports that are done (an import's
/// labels appear all at once when it ends).
pub(super) const COUNTED: &str = "(p.import_id IS NULL OR EXISTS (SELECT 1 FROM label_imports i \
     WHERE i.id = p.import_id AND i.state = 'done'))";

const LABEL_SELECT: &str = "SELECT l.id, l.project_id, l.pair_id, p.kind, l.annotator_id, l.y, l.skip_reason, l.shown, \
     l.response_ms, l.idempotency_key, l.late, l.created_ms, p.a_start, p.a_len, p.b_start, p.b_len, p.gold_y, p.repeat_of \
     FROM labels l JOIN pairs p ON p.id = l.pair_id";

/// Written out, not derived: the segments are two columns each ([`LABEL_SELECT`]'s).
impl<'r> FromRow<'r, AnyRow> for LabelRow {
    fn from_row(r: &'r AnyRow) -> sqlx::Result<LabelRow> {
        Ok(LabelRow {
            id: r.try_get("id")?,
            project_id: r.try_get("project_id")?,
            pair_id: r.try_get("pair_id")?,
            kind: parsed(r, "kind")?,
            annotator_id: r.try_get("annotator_id")?,
            y: r.try_get("y")?,
            skip_reason: r.try_get("skip_reason")?,
            shown: parsed(r, "shown")?,
            response_ms: r.try_get("response_ms")?,
            idempotency_key: r.try_get("idempotency_key")?,
            late: r.try_get::<Flag, _>("late")?.into(),
            created_ms: r.try_get("created_ms")?,
            a: segment(r, "a")?,
            b: segment(r, "b")?,
            gold_y: r.try_get("gold_y")?,
            repeat_of: r.try_get("repeat_of")?,
        })
    }
}

impl Store {
    /// Stores a label. The pair must have been leased to the annotator (that lease records
    /// what was shown); a label after the lease expired is stored all the same and marked
    /// late. A retry with a stored idempotency key returns the stored label.
    pub async fn submit_label(&self, s: &Submit) -> Result<SubmitOutcome> {
        if s.choice == Choice::Skip && s.skip_reason.as_deref().is_none_or(|r| r.trim().is_empty()) {
            return Err(StoreError::Invalid("a skip needs a reason".into()));
        }
        let now = now_ms();
        // Read outside the write transaction (SQLite's one writer is the scarce resource):
        // what the lease says about this annotator and pair (shown order, expiry) is changed
        // only by this annotator's own undo, and the constraints below catch any race.
        let lease: Option<LeaseRow> = sqlx::query_as(sqlx::AssertSqlSafe(format!(
            "{LEASE_SELECT} WHERE s.pair_id = $1 AND s.annotator_id = $2"
        )))
        .bind(s.pair_id)
        .bind(s.annotator_id)
        .fetch_optional(self.reader())
        .await?;
        let Some(lease) = lease else {
            // A retry of a submit whose pair went through an undo and back is still a replay.
            if let Some(prev) = self.label_by_key(s.annotator_id, &s.idempotency_key).await? {
                return replay(prev, s);
            }
            return Err(StoreError::Conflict(format!("pair {} was not shown to you", s.pair_id)));
        };
        let LeaseRow { id: lease_id, pair: p, shown, expires_ms } = lease;
        // Late: the lease ran out (whether or not another annotator took its slot since).
        let late = expires_ms <= now;
        let y = s.choice.y(shown);
        let reason = if s.choice == Choice::Skip { s.skip_reason.clone() } else { None };
        let response_ms = s.response_ms.max(0);
        let mut tx = self.begin_write().await?;
        let inserted: Option<i64> = sqlx::query_scalar(
            "INSERT INTO labels (project_id, pair_id, annotator_id, y, skip_reason, shown, response_ms, \
             idempotency_key, late, created_ms) VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10) \
             ON CONFLICT DO NOTHING RETURNING id",
        )
        .bind(p.project_id)
        .bind(s.pair_id)
        .bind(s.annotator_id)
        .bind(y)
        .bind(reason.clone())
        .bind(shown.as_str())
        .bind(response_ms)
        .bind(&s.idempotency_key)
        .bind(late as i64)
        .bind(now)
        .fetch_optional(&mut *tx)
        .await?;
        let Some(id) = inserted else {
            tx.rollback().await?;
            // A constraint stopped it: this key was stored before (a retry), or the pair was
            // labeled under another key.
            if let Some(prev) = self.label_by_key(s.annotator_id, &s.idempotency_key).await? {
                return replay(prev, s);
            }
            return Err(StoreError::Conflict(format!("you already labeled pair {}", s.pair_id)));
        };
        // The lease keeps its slot as a labeled one (a late label whose slot was taken over
        // keeps a slot-less lease: the pair then has one label beyond k, human work kept).
        sqlx::query("UPDATE leases SET state = 'labeled' WHERE id = $1")
            .bind(lease_id)
            .execute(&mut *tx)
            .await?;
        tx.commit().await?;
        Ok(SubmitOutcome::Stored(LabelRow {
            id,
            project_id: p.project_id,
            pair_id: p.id,
            kind: p.kind,
            annotator_id: s.annotator_id,
            y,
            skip_reason: reason,
            shown,
            response_ms,
            idempotency_key: s.idempotency_key.clone(),
            late,
            created_ms: now,
            a: p.a,
            b: p.b,
            gold_y: p.gold_y,
            repeat_of: p.repeat_of,
        }))
    }

    async fn label_by_key(&self, annotator_id: i64, key: &str) -> Result<Option<LabelRow>> {
        Ok(sqlx::query_as(sqlx::AssertSqlSafe(format!(
            "{LABEL_SELECT} WHERE l.annotator_id = $1 AND l.idempotency_key = $2"
        )))
        .bind(annotator_id)
        .bind(key)
        .fetch_optional(self.reader())
        .await?)
    }

    /// One label.
    pub async fn label(&self, id: i64) -> Result<LabelRow> {
        sqlx::query_as(sqlx::AssertSqlSafe(format!("{LABEL_SELECT} WHERE l.id = $1")))
            .bind(id)
            .fetch_optional(self.reader())
            .await?
            .ok_or_else(|| StoreError::NotFound(format!("label {id}")))
    }

    /// A project's labels (all annotators) that count ([`COUNTED`]), oldest first.
    pub async fn labels(&self, project_id: i64) -> Result<Vec<LabelRow>> {
        Ok(sqlx::query_as(sqlx::AssertSqlSafe(format!(
            "{LABEL_SELECT} WHERE l.project_id = $1 AND {COUNTED} ORDER BY l.id"
        )))
        .bind(project_id)
        .fetch_all(self.reader())
        .await?)
    }

    /// The labels of pairs `pair_ids` (at most a page's), oldest first.
    pub async fn labels_of_pairs(&self, pair_ids: &[i64]) -> Result<Vec<LabelRow>> {
        if pair_ids.is_empty() {
            return Ok(Vec::new());
        }
        let marks: Vec<String> = (1..=pair_ids.len()).map(|i| format!("${i}")).collect();
        let mut q = sqlx::query_as(sqlx::AssertSqlSafe(format!(
            "{LABEL_SELECT} WHERE l.pair_id IN ({}) ORDER BY l.id",
            marks.join(", ")
        )));
        for id in pair_ids {
            q = q.bind(*id);
        }
        Ok(q.fetch_all(self.reader()).await?)
    }

    /// One annotator's labels, oldest first.
    pub async fn labels_of(&self, annotator_id: i64) -> Result<Vec<LabelRow>> {
        Ok(sqlx::query_as(sqlx::AssertSqlSafe(format!(
            "{LABEL_SELECT} WHERE l.annotator_id = $1 ORDER BY l.id"
        )))
        .bind(annotator_id)
        .fetch_all(self.reader())
        .await?)
    }

    /// Takes back the annotator's own label within `window_ms` of storing it: the row moves
    /// to the audit log and the pair goes back on a fresh lease, to be labeled again.
    pub async fn undo_label(
        &self,
        label_id: i64,
        annotator_id: i64,
        window_ms: i64,
        lease_ms: i64,
    ) -> Result<UndoOutcome> {
        let l = self.label(label_id).await?;
        if l.annotator_id != annotator_id {
            return Err(StoreError::NotFound(format!("label {label_id}")));
        }
        let now = now_ms();
        if now - l.created_ms > window_ms {
            return Err(StoreError::Conflict(format!(
                "label {label_id} is older than {} s and can no longer be undone",
                window_ms / 1000
            )));
        }
        let mut tx = self.begin_write().await?;
        let gone = sqlx::query("DELETE FROM labels WHERE id = $1 AND annotator_id = $2")
            .bind(label_id)
            .bind(annotator_id)
            .execute(&mut *tx)
            .await?;
        if gone.rows_affected() == 0 {
            return Err(StoreError::NotFound(format!("label {label_id}")));
        }
        sqlx::query(
            "INSERT INTO label_audit (label_id, project_id, actor_id, action, before_json, at_ms) VALUES ($1, $2, $3, 'undo', $4, $5)",
        )
        .bind(label_id)
        .bind(l.project_id)
        .bind(annotator_id)
        .bind(serde_json::to_string(&l).unwrap_or_default())
        .bind(now)
        .execute(&mut *tx)
        .await?;
        let lease: i64 = sqlx::query_scalar(
            "UPDATE leases SET state = 'leased', expires_ms = $1 WHERE pair_id = $2 AND annotator_id = $3 RETURNING id",
        )
        .bind(now + lease_ms)
        .bind(l.pair_id)
        .bind(annotator_id)
        .fetch_one(&mut *tx)
        .await?;
        tx.commit().await?;
        let lease = self.lease(lease).await?;
        Ok(UndoOutcome { removed: l, lease })
    }
}

/// A retry with a stored key: the stored label if it is the same submit, else a conflict
/// (a client bug reusing keys must not silently drop a different answer).
fn replay(prev: LabelRow, s: &Submit) -> Result<SubmitOutcome> {
    if prev.pair_id != s.pair_id {
        return Err(StoreError::Conflict(format!(
            "idempotency key {:?} was used for pair {}, not {}",
            s.idempotency_key, prev.pair_id, s.pair_id
        )));
    }
    Ok(SubmitOutcome::Replayed(prev))
}
