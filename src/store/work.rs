//! Crowd work: leases (a pair reserved for the annotator it is shown to); the labels that
//! answer them are in [`super::labels`].
//!
//! The guarantees live in the schema, so they hold under any concurrency on both databases:
//! a query pair has `labels_per_pair` lease slots and `UNIQUE (pair_id, slot)` keeps it from
//! being handed out beyond k; `UNIQUE (pair_id, annotator_id)` on leases and on labels keeps an
//! annotator from getting or labeling a pair twice; `UNIQUE (annotator_id, idempotency_key)`
//! makes a retried submit land once. The code below only picks candidates and retries when a
//! constraint says another request won.

use super::labels::Shown;
use super::projects::PAIR_COLS;
use super::{PairRow, ProjectRow, Result, Store, StoreError, now_ms};

/// A pair reserved for one annotator ([`LEASE_SELECT`]'s columns).
#[derive(Debug, Clone, serde::Serialize, sqlx::FromRow)]
pub struct LeaseRow {
    /// Lease id.
    #[sqlx(rename = "lease_id")]
    pub id: i64,
    /// The pair.
    #[sqlx(flatten)]
    pub pair: PairRow,
    /// Which segment is on the left.
    #[sqlx(try_from = "String")]
    pub shown: Shown,
    /// Reserved until, epoch ms.
    pub expires_ms: i64,
}

/// A lease with its pair, for a `WHERE` on `s` (leases) or `p` (pairs) to follow.
pub(super) const LEASE_SELECT: &str = "SELECT s.id AS lease_id, s.shown, s.expires_ms, p.id, p.project_id, p.kind, \
     p.a_start, p.a_len, p.b_start, p.b_len, p.gold_y, p.repeat_of, p.sampler FROM leases s JOIN pairs p ON p.id = s.pair_id";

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
        let held: Vec<(i64, i64)> = sqlx::query_as(
            "SELECT s.id, s.pair_id FROM leases s WHERE s.project_id = $1 AND s.annotator_id = $2 \
             AND s.state = 'leased' AND s.expires_ms > $3 ORDER BY s.id",
        )
        .bind(pid)
        .bind(annotator_id)
        .bind(now)
        .fetch_all(self.reader())
        .await?;
        for &(lease_id, pair_id) in &held {
            if !exclude.contains(&pair_id) {
                return Ok(Some(self.lease(lease_id).await?));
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
    pub async fn label_counts(&self, project_id: i64, annotator_id: i64) -> Result<(i64, i64, i64)> {
        let (n, practice, skipped): (i64, i64, i64) = sqlx::query_as(
            "SELECT COUNT(*), COALESCE(SUM(CASE WHEN p.kind = 'practice' THEN 1 ELSE 0 END), 0), \
             COALESCE(SUM(CASE WHEN p.kind <> 'practice' AND l.y IS NULL THEN 1 ELSE 0 END), 0) \
             FROM labels l JOIN pairs p ON p.id = l.pair_id WHERE l.project_id = $1 AND l.annotator_id = $2",
        )
        .bind(project_id)
        .bind(annotator_id)
        .fetch_one(self.reader())
        .await?;
        Ok((n - practice, practice, skipped))
    }

    async fn count_labels_of_kind(
        &self,
        project_id: i64,
        annotator_id: i64,
        kind: &'static str,
    ) -> Result<i64> {
        Ok(sqlx::query_scalar(
            "SELECT COUNT(*) FROM labels l JOIN pairs p ON p.id = l.pair_id \
             WHERE l.project_id = $1 AND l.annotator_id = $2 AND p.kind = $3",
        )
        .bind(project_id)
        .bind(annotator_id)
        .bind(kind)
        .fetch_one(self.reader())
        .await?)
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
            let rows: Vec<PairRow> = sqlx::query_as(sqlx::AssertSqlSafe(sql.clone()))
                .bind(project.id)
                .bind(annotator_id)
                .bind(now)
                .bind(k)
                .bind(kind)
                .bind(from)
                .bind(priority)
                .fetch_all(self.reader())
                .await?;
            cands.extend(rows);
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
        let rows: Vec<(i64, i64, String, i64)> = sqlx::query_as(
            "SELECT id, slot, state, expires_ms FROM leases WHERE pair_id = $1 AND slot IS NOT NULL",
        )
        .bind(pair_id)
        .fetch_all(self.reader())
        .await?;
        let mut used = Vec::new();
        let mut expired = None;
        for (id, slot, state, exp) in rows {
            if state == "leased" && exp <= now && expired.is_none() {
                expired = Some((id, slot));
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
            .execute(self.write_pool())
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
        Ok(sqlx::query_scalar(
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
        // Read to the end: the autocommit's failure surfaces ([`super::one`]).
        .fetch_all(self.write_pool())
        .await?
        .into_iter()
        .next())
    }

    /// One lease with its pair.
    pub async fn lease(&self, id: i64) -> Result<LeaseRow> {
        sqlx::query_as(sqlx::AssertSqlSafe(format!("{LEASE_SELECT} WHERE s.id = $1")))
            .bind(id)
            .fetch_optional(self.reader())
            .await?
            .ok_or_else(|| StoreError::NotFound(format!("lease {id}")))
    }

    /// How many query pairs a project has.
    pub async fn query_pair_count(&self, project_id: i64) -> Result<i64> {
        Ok(sqlx::query_scalar("SELECT COUNT(*) FROM pairs WHERE project_id = $1 AND kind = 'query'")
            .bind(project_id)
            .fetch_one(self.reader())
            .await?)
    }
}
