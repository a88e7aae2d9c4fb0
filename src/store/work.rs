//! Crowd work: leases (a pair reserved for the annotator it is shown to) and labels.
//!
//! The guarantees live in the schema, so they hold under any concurrency on both databases:
//! a query pair has `labels_per_pair` lease slots and `UNIQUE (pair_id, slot)` keeps it from
//! being handed out beyond k; `UNIQUE (pair_id, annotator_id)` on leases and on labels keeps an
//! annotator from getting or labeling a pair twice; `UNIQUE (annotator_id, idempotency_key)`
//! makes a retried submit land once. The code below only picks candidates and retries when a
//! constraint says another request won.

use super::projects::{PAIR_COLS, pair};
use super::{PairKind, PairRow, ProjectRow, Result, Store, StoreError, now_ms};
use sqlx::Row;
use sqlx::any::AnyRow;

/// A pair reserved for one annotator.
#[derive(Debug, Clone, serde::Serialize)]
pub struct LeaseRow {
    /// Lease id.
    pub id: i64,
    /// The pair.
    pub pair: PairRow,
    /// Which segment is on the left.
    pub shown: Shown,
    /// Reserved until, epoch ms.
    pub expires_ms: i64,
}

pub use crate::data::labels::{Choice, Shown};

/// The `shown` column of a row.
fn shown_of(r: &AnyRow) -> Result<Shown> {
    let s: String = r.try_get("shown")?;
    Shown::parse(&s).ok_or_else(|| StoreError::Invalid(format!("stored shown order {s:?}")))
}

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

fn label(r: &AnyRow) -> Result<LabelRow> {
    let kind = PairKind::parse(&r.try_get::<String, _>("kind")?)?;
    Ok(LabelRow {
        id: r.try_get("id")?,
        project_id: r.try_get("project_id")?,
        pair_id: r.try_get("pair_id")?,
        kind,
        annotator_id: r.try_get("annotator_id")?,
        y: r.try_get("y")?,
        skip_reason: r.try_get("skip_reason")?,
        shown: shown_of(r)?,
        response_ms: r.try_get("response_ms")?,
        idempotency_key: r.try_get("idempotency_key")?,
        late: r.try_get::<i64, _>("late")? != 0,
        created_ms: r.try_get("created_ms")?,
        a: (r.try_get("a_start")?, r.try_get("a_len")?),
        b: (r.try_get("b_start")?, r.try_get("b_len")?),
        gold_y: r.try_get("gold_y")?,
        repeat_of: r.try_get("repeat_of")?,
    })
}

/// How many candidate pairs one "next" looks at before giving up on a crowded moment.
const CANDIDATES: i64 = 24;

impl Store {
    /// Leases the next pair for `annotator_id` in `project`, or `None` when nothing is left.
    /// `exclude` are pairs the client already holds (the current one, when prefetching);
    /// an unexpired lease of the annotator outside `exclude` is returned again, so a reload
    /// does not burn slots. `roll` in [0, 1) decides between gold, repeat and query work;
    /// `shown` gives the display order of a pair for this annotator.
    pub async fn next_pair(
        &self,
        project: &ProjectRow,
        annotator_id: i64,
        exclude: &[i64],
        roll: f64,
        shown: &(dyn Fn(i64) -> Shown + Sync),
    ) -> Result<Option<LeaseRow>> {
        let now = now_ms();
        let pid = project.id;
        // 1. An unexpired lease the client does not hold yet (a reload, a second tab).
        let held = sqlx::query(
            "SELECT s.id, s.pair_id FROM leases s WHERE s.project_id = $1 AND s.annotator_id = $2 \
             AND s.state = 'leased' AND s.expires_ms > $3 ORDER BY s.id",
        )
        .bind(pid)
        .bind(annotator_id)
        .bind(now)
        .fetch_all(&self.pool)
        .await?;
        for r in &held {
            let pair_id: i64 = r.try_get("pair_id")?;
            if !exclude.contains(&pair_id) {
                return Ok(Some(self.lease(r.try_get("id")?).await?));
            }
        }
        // 2. Practice first, then gold / repeat by their shares, else crowd work; each falls
        // through to the next when it has nothing for this annotator.
        let practice_done = if project.settings.practice_pairs > 0 {
            self.count_labels_of_kind(pid, annotator_id, "practice").await?
        } else {
            0
        };
        let mut order: Vec<&str> = Vec::new();
        if practice_done < project.settings.practice_pairs {
            order.push("practice");
        }
        let g = project.settings.gold_share;
        let r = project.settings.repeat_share;
        if roll < g {
            order.extend(["gold", "query", "repeat"]);
        } else if roll < g + r {
            order.extend(["repeat", "query", "gold"]);
        } else {
            // Gold and repeats left over once the queries run out still get answered.
            order.extend(["query", "gold", "repeat"]);
        }
        for kind in order {
            if let Some(l) = self.lease_of_kind(project, annotator_id, kind, exclude, now, shown).await? {
                return Ok(Some(l));
            }
        }
        Ok(None)
    }

    /// How many labels `annotator_id` gave in a project, practice ones apart:
    /// `(work, practice)`.
    pub async fn label_counts(&self, project_id: i64, annotator_id: i64) -> Result<(i64, i64)> {
        let r = sqlx::query(
            "SELECT COUNT(*) AS n, COALESCE(SUM(CASE WHEN p.kind = 'practice' THEN 1 ELSE 0 END), 0) AS practice \
             FROM labels l JOIN pairs p ON p.id = l.pair_id WHERE l.project_id = $1 AND l.annotator_id = $2",
        )
        .bind(project_id)
        .bind(annotator_id)
        .fetch_one(&self.pool)
        .await?;
        let practice: i64 = r.try_get("practice")?;
        Ok((r.try_get::<i64, _>("n")? - practice, practice))
    }

    async fn count_labels_of_kind(
        &self,
        project_id: i64,
        annotator_id: i64,
        kind: &'static str,
    ) -> Result<i64> {
        let r = sqlx::query(
            "SELECT COUNT(*) AS n FROM labels l JOIN pairs p ON p.id = l.pair_id \
             WHERE l.project_id = $1 AND l.annotator_id = $2 AND p.kind = $3",
        )
        .bind(project_id)
        .bind(annotator_id)
        .bind(kind)
        .fetch_one(&self.pool)
        .await?;
        Ok(r.try_get("n")?)
    }

    async fn lease_of_kind(
        &self,
        project: &ProjectRow,
        annotator_id: i64,
        kind: &'static str,
        exclude: &[i64],
        now: i64,
        shown: &(dyn Fn(i64) -> Shown + Sync),
    ) -> Result<Option<LeaseRow>> {
        let k = project.settings.labels_per_pair;
        // Candidates: pairs of this kind the annotator has neither labeled nor leased, with a
        // free slot (query) or labeled original (repeat).
        let filter = match kind {
            "query" => {
                "AND (SELECT COUNT(*) FROM leases s WHERE s.pair_id = p.id AND \
                        (s.state = 'labeled' OR s.expires_ms > $3)) < $4"
            }
            "repeat" => {
                "AND EXISTS (SELECT 1 FROM labels o WHERE o.pair_id = p.repeat_of AND o.annotator_id = $2) \
                         AND $4 >= 0"
            }
            _ => "AND $4 >= 0",
        };
        // Scanned in id order from a random point (wrapping once), so a crowd spreads over the
        // queue and each request stops at the first CANDIDATES open pairs instead of ranking
        // the whole project.
        // The start is MIN(id) + f (MAX(id) - MIN(id) + 1) of this kind, computed by the database
        // in the same statement; a pass from f = 0 follows only when the first finds nothing.
        let range = "(SELECT MIN(id) FROM pairs WHERE project_id = $1 AND kind = $5 AND import_id IS NULL)";
        let top = "(SELECT MAX(id) FROM pairs WHERE project_id = $1 AND kind = $5 AND import_id IS NULL)";
        // Two statements, so that each can stop at its first CANDIDATES rows: pairs queued on
        // purpose (priority > 0, few, from their partial index) by priority, and the queue
        // (priority 0) in id order, which its index gives without a sort. One statement
        // ordered by (priority, id) over both had to read and sort every open pair past the
        // start on each request (issue 23: `next` p99 345 ms at 200 annotators).
        let sql = |priority: &str, order: &str| {
            format!(
                "SELECT {cols} FROM pairs p WHERE p.project_id = $1 AND p.kind = $5 \
                 AND p.id >= {range} + CAST($6 * ({top} - {range} + 1) AS BIGINT) \
                 AND NOT EXISTS (SELECT 1 FROM labels l WHERE l.pair_id = p.id AND l.annotator_id = $2) \
                 AND NOT EXISTS (SELECT 1 FROM leases s WHERE s.pair_id = p.id AND s.annotator_id = $2) \
                 AND $3 >= 0 AND $7 >= 0 AND {priority} AND p.import_id IS NULL {filter} \
                 ORDER BY {order} LIMIT {CANDIDATES}",
                cols = PAIR_COLS.split(", ").map(|c| format!("p.{c}")).collect::<Vec<_>>().join(", ")
            )
        };
        let asked = sql("p.priority > 0", "p.priority DESC, p.id");
        let queue = sql("p.priority = 0", "p.id");
        let mut cands = Vec::new();
        // Pairs queued on purpose first, from the start; then the queue from a random point,
        // wrapping once.
        for (sql, from, priority) in [(&asked, 0.0, 1), (&queue, rand::random::<f64>(), 0), (&queue, 0.0, 0)]
        {
            let rows = sqlx::query(sqlx::AssertSqlSafe(sql.clone()))
                .bind(project.id)
                .bind(annotator_id)
                .bind(now)
                .bind(k)
                .bind(kind)
                .bind(from)
                .bind(priority)
                .fetch_all(&self.pool)
                .await?;
            for r in &rows {
                cands.push(pair(r)?);
            }
            if !cands.is_empty() {
                break;
            }
        }
        let expires = now + project.settings.lease_ms;
        for p in cands {
            let pair_id = p.id;
            if exclude.contains(&pair_id) {
                continue;
            }
            let order = shown(pair_id);
            let order_name = order.as_str();
            let got = if kind == "query" {
                self.claim_slot(project.id, pair_id, annotator_id, k, order_name, now, expires).await?
            } else {
                self.insert_lease(project.id, pair_id, annotator_id, None, order_name, now, expires).await?
            };
            if let Some(id) = got {
                return Ok(Some(LeaseRow { id, pair: p, shown: order, expires_ms: expires }));
            }
        }
        Ok(None)
    }

    /// Takes a slot of a query pair: an expired lease's (its holder keeps a slot-less record
    /// so a late label still finds what was shown), else the lowest free one. `None` when the
    /// pair filled up meanwhile or the annotator got it from another request.
    #[allow(clippy::too_many_arguments)]
    async fn claim_slot(
        &self,
        project_id: i64,
        pair_id: i64,
        annotator_id: i64,
        k: i64,
        shown: &str,
        now: i64,
        expires: i64,
    ) -> Result<Option<i64>> {
        let rows = sqlx::query(
            "SELECT id, slot, state, expires_ms FROM leases WHERE pair_id = $1 AND slot IS NOT NULL",
        )
        .bind(pair_id)
        .fetch_all(&self.pool)
        .await?;
        let mut used = Vec::new();
        let mut expired = None;
        for r in &rows {
            let slot: i64 = r.try_get("slot")?;
            let state: String = r.try_get("state")?;
            let exp: i64 = r.try_get("expires_ms")?;
            if state == "leased" && exp <= now && expired.is_none() {
                expired = Some((r.try_get::<i64, _>("id")?, slot));
            } else {
                used.push(slot);
            }
        }
        if let Some((lease_id, slot)) = expired {
            // Release the slot only if the lease is still expired and unlabeled: of two
            // requests doing this at once, the row lock (PostgreSQL) or the single writer
            // (SQLite) lets one through.
            let released = sqlx::query(
                "UPDATE leases SET slot = NULL WHERE id = $1 AND state = 'leased' AND expires_ms <= $2 AND slot = $3",
            )
            .bind(lease_id)
            .bind(now)
            .bind(slot)
            .execute(&self.writer)
            .await?;
            if released.rows_affected() == 1 {
                return self
                    .insert_lease(project_id, pair_id, annotator_id, Some(slot), shown, now, expires)
                    .await;
            }
            return Ok(None);
        }
        let Some(slot) = (0..k).find(|s| !used.contains(s)) else { return Ok(None) };
        self.insert_lease(project_id, pair_id, annotator_id, Some(slot), shown, now, expires).await
    }

    #[allow(clippy::too_many_arguments)]
    async fn insert_lease(
        &self,
        project_id: i64,
        pair_id: i64,
        annotator_id: i64,
        slot: Option<i64>,
        shown: &str,
        now: i64,
        expires: i64,
    ) -> Result<Option<i64>> {
        let r = sqlx::query(
            "INSERT INTO leases (pair_id, project_id, annotator_id, slot, state, shown, leased_ms, expires_ms) \
             VALUES ($1, $2, $3, $4, 'leased', $5, $6, $7) ON CONFLICT DO NOTHING RETURNING id",
        )
        .bind(pair_id)
        .bind(project_id)
        .bind(annotator_id)
        .bind(slot)
        .bind(shown)
        .bind(now)
        .bind(expires)
        .fetch_optional(&self.writer)
        .await?;
        r.map(|r| r.try_get("id")).transpose().map_err(Into::into)
    }

    /// One lease with its pair.
    pub async fn lease(&self, id: i64) -> Result<LeaseRow> {
        let r = sqlx::query(
            "SELECT s.id AS lease_id, s.shown, s.expires_ms, p.id, p.project_id, p.kind, p.a_start, p.a_len, p.b_start, \
             p.b_len, p.gold_y, p.repeat_of, p.sampler FROM leases s JOIN pairs p ON p.id = s.pair_id WHERE s.id = $1",
        )
        .bind(id)
        .fetch_optional(&self.pool)
        .await?
        .ok_or_else(|| StoreError::NotFound(format!("lease {id}")))?;
        Ok(LeaseRow {
            id: r.try_get("lease_id")?,
            pair: pair(&r)?,
            shown: shown_of(&r)?,
            expires_ms: r.try_get("expires_ms")?,
        })
    }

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
        let lease = sqlx::query(
            "SELECT s.id AS lease_id, s.shown, s.expires_ms, p.id, p.project_id, p.kind, p.a_start, p.a_len, p.b_start, \
             p.b_len, p.gold_y, p.repeat_of, p.sampler FROM leases s JOIN pairs p ON p.id = s.pair_id \
             WHERE s.pair_id = $1 AND s.annotator_id = $2",
        )
        .bind(s.pair_id)
        .bind(s.annotator_id)
        .fetch_optional(&self.pool)
        .await?;
        let Some(lease) = lease else {
            // A retry of a submit whose pair went through an undo and back is still a replay.
            if let Some(prev) = self.label_by_key(s.annotator_id, &s.idempotency_key).await? {
                return replay(prev, s);
            }
            return Err(StoreError::Conflict(format!("pair {} was not shown to you", s.pair_id)));
        };
        let p = pair(&lease)?;
        let lease_id: i64 = lease.try_get("lease_id")?;
        let shown = shown_of(&lease)?;
        // Late: the lease ran out (whether or not another annotator took its slot since).
        let late = lease.try_get::<i64, _>("expires_ms")? <= now;
        let y = s.choice.y(shown);
        let reason = if s.choice == Choice::Skip { s.skip_reason.clone() } else { None };
        let response_ms = s.response_ms.max(0);
        let mut tx = self.begin_write().await?;
        let inserted = sqlx::query(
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
        let Some(row) = inserted else {
            tx.rollback().await?;
            // A constraint stopped it: this key was stored before (a retry), or the pair was
            // labeled under another key.
            if let Some(prev) = self.label_by_key(s.annotator_id, &s.idempotency_key).await? {
                return replay(prev, s);
            }
            return Err(StoreError::Conflict(format!("you already labeled pair {}", s.pair_id)));
        };
        let id: i64 = row.try_get("id")?;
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
        let r = sqlx::query(sqlx::AssertSqlSafe(format!(
            "{LABEL_SELECT} WHERE l.annotator_id = $1 AND l.idempotency_key = $2"
        )))
        .bind(annotator_id)
        .bind(key)
        .fetch_optional(&self.pool)
        .await?;
        r.as_ref().map(label).transpose()
    }

    /// One label.
    pub async fn label(&self, id: i64) -> Result<LabelRow> {
        let r = sqlx::query(sqlx::AssertSqlSafe(format!("{LABEL_SELECT} WHERE l.id = $1")))
            .bind(id)
            .fetch_optional(&self.pool)
            .await?
            .ok_or_else(|| StoreError::NotFound(format!("label {id}")))?;
        label(&r)
    }

    /// A project's labels (all annotators) that count ([`COUNTED`]), oldest first.
    pub async fn labels(&self, project_id: i64) -> Result<Vec<LabelRow>> {
        let rows = sqlx::query(sqlx::AssertSqlSafe(format!(
            "{LABEL_SELECT} WHERE l.project_id = $1 AND {COUNTED} ORDER BY l.id"
        )))
        .bind(project_id)
        .fetch_all(&self.pool)
        .await?;
        rows.iter().map(label).collect()
    }

    /// One annotator's labels, oldest first.
    pub async fn labels_of(&self, annotator_id: i64) -> Result<Vec<LabelRow>> {
        let rows = sqlx::query(sqlx::AssertSqlSafe(format!(
            "{LABEL_SELECT} WHERE l.annotator_id = $1 ORDER BY l.id"
        )))
        .bind(annotator_id)
        .fetch_all(&self.pool)
        .await?;
        rows.iter().map(label).collect()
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
        let lease = sqlx::query(
            "UPDATE leases SET state = 'leased', expires_ms = $1 WHERE pair_id = $2 AND annotator_id = $3 RETURNING id",
        )
        .bind(now + lease_ms)
        .bind(l.pair_id)
        .bind(annotator_id)
        .fetch_one(&mut *tx)
        .await?;
        tx.commit().await?;
        let lease = self.lease(lease.try_get("id")?).await?;
        Ok(UndoOutcome { removed: l, lease })
    }

    /// How many query pairs a project has.
    pub async fn query_pair_count(&self, project_id: i64) -> Result<i64> {
        let r = sqlx::query("SELECT COUNT(*) AS n FROM pairs WHERE project_id = $1 AND kind = 'query'")
            .bind(project_id)
            .fetch_one(&self.pool)
            .await?;
        Ok(r.try_get("n")?)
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
