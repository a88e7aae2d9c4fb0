//! Tallies: what the views read instead of every label (issue 37). Triggers keep them as
//! labels are stored and taken back (migration 0011): per pair its answers by side, per vote
//! count the sums that agreement statistics need, per annotator and kind their counts, per
//! hour the labels stored. The label browser pages in SQL over them; the dashboard reads a
//! few rows. A reward version's scores of the pairs it was trained on are stored here too,
//! once, by the job that made it.
//!
//! Every tally carries the import it came from (0: the crowd's); only the crowd's and those of
//! imports that are done count, as in [`super::labels`]'s `COUNTED`.

use super::columns::parsed;
use super::{PairKind, PairRow, Result, Store};
use sqlx::any::AnyRow;
use sqlx::{FromRow, Row};

/// The tallies that count: the crowd's, and those of imports that are done.
const COUNTED_KEY: &str = "(t.import_key = 0 OR t.import_key IN \
     (SELECT i.id FROM label_imports i WHERE i.project_id = $1 AND i.state = 'done'))";

/// How far a pair's annotators agree (skips are not votes).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Agreement {
    /// One vote.
    Single,
    /// Two or more, all the same.
    Unanimous,
    /// Two or more that differ.
    Split,
}

/// What the model says of a pair against the crowd.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum ModelFilter {
    /// The model's preferred side is not the crowd's (ties left out).
    Disagrees,
    /// Every pair the model scored, the members' largest disagreement (spread of P) first.
    /// (It kept only spreads of 0.15 and more: a well-trained ensemble has none, so "members
    /// disagree (most first)" answered 0 of 72 pairs, issue 38.)
    Uncertain,
}

/// The browser's filter, as the store applies it.
#[derive(Debug, Clone, Default)]
pub struct BrowseFilter {
    /// Only pairs this annotator answered.
    pub annotator: Option<i64>,
    /// Only this kind.
    pub kind: Option<PairKind>,
    /// Only this agreement.
    pub agreement: Option<Agreement>,
    /// Only pairs where the model (`version`'s scores) does this.
    pub model: Option<ModelFilter>,
    /// The reward version whose stored scores come with the pairs.
    pub version: Option<i64>,
}

/// A labeled pair with its tally and, where stored, the version's score.
#[derive(Debug, Clone)]
pub struct PairTally {
    /// The pair.
    pub pair: PairRow,
    /// Answers for A, for B, equal, and skips (stored order).
    pub n_a: i64,
    /// For B.
    pub n_b: i64,
    /// Equal.
    pub n_eq: i64,
    /// Skips.
    pub n_skip: i64,
    /// The version's members' mean P(B ≻ A) and standard deviation.
    pub score: Option<(f64, f64)>,
}

impl<'r> FromRow<'r, AnyRow> for PairTally {
    fn from_row(r: &'r AnyRow) -> sqlx::Result<PairTally> {
        let mean: Option<f64> = r.try_get("p_mean")?;
        let sd: Option<f64> = r.try_get("p_sd")?;
        Ok(PairTally {
            pair: PairRow::from_row(r)?,
            n_a: r.try_get("n_a")?,
            n_b: r.try_get("n_b")?,
            n_eq: r.try_get("n_eq")?,
            n_skip: r.try_get("n_skip")?,
            score: mean.zip(sd),
        })
    }
}

/// One vote count's sums over the query pairs that hold it (`m` votes each): items, the
/// unanimous ones, and per side the sums of counts, of squares and of cross products.
#[derive(Debug, Clone, Default, PartialEq, FromRow)]
pub struct VoteTally {
    /// Votes per pair.
    pub m: i64,
    /// Pairs.
    pub items: i64,
    /// Of those with two or more votes, the ones with all votes on one side.
    pub unanimous: i64,
    /// Σ votes for A, B, equal.
    pub sa: i64,
    /// Σ votes for B.
    pub sb: i64,
    /// Σ equal votes.
    pub se: i64,
    /// Σ of squares.
    pub saa: i64,
    /// Σ of squares (B).
    pub sbb: i64,
    /// Σ of squares (equal).
    pub see: i64,
    /// Σ of products A·B.
    pub sab: i64,
    /// Σ of products A·equal.
    pub sae: i64,
    /// Σ of products B·equal.
    pub sbe: i64,
}

/// One annotator's counts over one pair kind.
#[derive(Debug, Clone, PartialEq)]
pub struct AnnotatorTally {
    /// Who.
    pub annotator_id: i64,
    /// Which kind of pair.
    pub kind: PairKind,
    /// Labels and skips.
    pub labels: i64,
    /// Skips.
    pub skips: i64,
    /// Stored after the lease expired.
    pub late: i64,
    /// Answers with y 0 or 1.
    pub decided: i64,
    /// Of those, the ones that picked the side shown on the left.
    pub left_picks: i64,
    /// First and last stored, epoch ms.
    pub first_ms: i64,
    /// Last stored.
    pub last_ms: i64,
}

impl<'r> FromRow<'r, AnyRow> for AnnotatorTally {
    fn from_row(r: &'r AnyRow) -> sqlx::Result<AnnotatorTally> {
        Ok(AnnotatorTally {
            annotator_id: r.try_get("annotator_id")?,
            kind: parsed(r, "kind")?,
            labels: r.try_get("labels")?,
            skips: r.try_get("skips")?,
            late: r.try_get("late")?,
            decided: r.try_get("decided")?,
            left_picks: r.try_get("left_picks")?,
            first_ms: r.try_get("first_ms")?,
            last_ms: r.try_get("last_ms")?,
        })
    }
}

/// What the dashboard reads: a few rows per annotator, kind, vote count and hour.
#[derive(Debug, Clone, Default)]
pub struct DashboardTallies {
    /// Per annotator and kind (counted labels only).
    pub annotators: Vec<AnnotatorTally>,
    /// Query pairs by vote count.
    pub votes: Vec<VoteTally>,
    /// Crowd labels (answers on every pair but practice ones, skips left out) per hour since
    /// the asked hour: `(hour, labels)`, hour = epoch ms / 3.6e6.
    pub hours: Vec<(i64, i64)>,
    /// Per annotator: gold answers with a known answer, and the right ones.
    pub gold: Vec<(i64, i64, i64)>,
    /// Per annotator: repeats answered where the original was, and the consistent ones.
    pub repeats: Vec<(i64, i64, i64)>,
    /// Per annotator: the median response time of their crowd labels on pairs but practice ones.
    pub median_response_ms: Vec<(i64, i64)>,
}

/// A bind value of a query built from a filter.
enum Bind {
    Int(i64),
    Text(&'static str),
}

impl Store {
    /// One page of project `project_id`'s labeled pairs that count under `f`, newest first (the
    /// most uncertain first under [`ModelFilter::Uncertain`]), and how many matched. Filters and
    /// sort run in SQL on the tallies' indexes.
    pub async fn browse_pairs(
        &self,
        project_id: i64,
        f: &BrowseFilter,
        offset: i64,
        limit: i64,
    ) -> Result<(Vec<PairTally>, i64)> {
        let mut binds = vec![Bind::Int(project_id)];
        let mut cond = format!("t.project_id = $1 AND {COUNTED_KEY}");
        if let Some(a) = f.annotator {
            binds.push(Bind::Int(a));
            cond += &format!(
                " AND t.pair_id IN (SELECT l.pair_id FROM labels l WHERE l.project_id = $1 AND l.annotator_id = ${})",
                binds.len()
            );
        }
        if let Some(k) = f.kind {
            binds.push(Bind::Text(k.as_str()));
            cond += &format!(" AND t.kind = ${}", binds.len());
        }
        let one_side = "(t.n_b + t.n_eq = 0 OR t.n_a + t.n_eq = 0 OR t.n_a + t.n_b = 0)";
        match f.agreement {
            None => {}
            Some(Agreement::Single) => cond += " AND t.n_a + t.n_b + t.n_eq = 1",
            Some(Agreement::Unanimous) => cond += &format!(" AND t.n_a + t.n_b + t.n_eq >= 2 AND {one_side}"),
            Some(Agreement::Split) => cond += &format!(" AND t.n_a + t.n_b + t.n_eq >= 2 AND NOT {one_side}"),
        }
        // The version's scores, joined for the answers (and for the count only where filtered).
        binds.push(Bind::Int(f.version.unwrap_or(-1)));
        let scores =
            format!("LEFT JOIN pair_scores s ON s.version_id = ${} AND s.pair_id = t.pair_id", binds.len());
        let mut order = "t.pair_id DESC";
        match f.model {
            None => {}
            // The crowd leans to B exactly when it has more B votes than A (equal votes count
            // half each way); a tie on either side disagrees with nothing.
            Some(ModelFilter::Disagrees) => {
                cond += " AND s.p_mean IS NOT NULL AND ((s.p_mean > 0.5 AND t.n_a > t.n_b) OR (s.p_mean < 0.5 AND t.n_b > t.n_a))"
            }
            Some(ModelFilter::Uncertain) => {
                cond += " AND s.p_sd IS NOT NULL";
                order = "s.p_sd DESC, t.pair_id DESC";
            }
        }
        let bind = |sql: String, binds: &[Bind]| {
            let mut q = sqlx::query(sqlx::AssertSqlSafe(sql));
            for b in binds {
                q = match b {
                    Bind::Int(v) => q.bind(*v),
                    Bind::Text(s) => q.bind(*s),
                };
            }
            q
        };
        let matched: i64 = if f.annotator.is_none() && f.model.is_none() {
            // Read off the vote-count sums: a few rows, however many pairs match.
            let (sum, m) = match f.agreement {
                None => ("t.items", ""),
                Some(Agreement::Single) => ("t.items", " AND t.m = 1"),
                Some(Agreement::Unanimous) => ("t.unanimous", " AND t.m >= 2"),
                Some(Agreement::Split) => ("t.items - t.unanimous", " AND t.m >= 2"),
            };
            let kind = if f.kind.is_some() { " AND t.kind = $2" } else { "" };
            let sql = format!(
                "SELECT COALESCE(CAST(SUM({sum}) AS BIGINT), 0) FROM vote_tallies t \
                 WHERE t.project_id = $1 AND {COUNTED_KEY}{kind}{m}"
            );
            // The project, and the kind where filtered (binds[1] then).
            bind(sql, &binds[..1 + f.kind.is_some() as usize]).fetch_one(self.reader()).await?.try_get(0)?
        } else if f.model.is_none() && f.agreement.is_none() {
            // One annotator's pairs (of a kind): their labels, since a person labels a pair
            // once (the labels' unique key), read off their tallies.
            let kind = if f.kind.is_some() { " AND t.kind = $3" } else { "" };
            let sql = format!(
                "SELECT COALESCE(CAST(SUM(t.labels) AS BIGINT), 0) FROM annotator_tallies t \
                 WHERE t.project_id = $1 AND t.annotator_id = $2 AND {COUNTED_KEY}{kind}"
            );
            bind(sql, &binds[..binds.len() - 1]).fetch_one(self.reader()).await?.try_get(0)?
        } else if f.model.is_some() {
            bind(format!("SELECT COUNT(*) FROM pair_tallies t {scores} WHERE {cond}"), &binds)
                .fetch_one(self.reader())
                .await?
                .try_get(0)?
        } else {
            // No scores needed: the version's bind (the last) is left out.
            bind(format!("SELECT COUNT(*) FROM pair_tallies t WHERE {cond}"), &binds[..binds.len() - 1])
                .fetch_one(self.reader())
                .await?
                .try_get(0)?
        };
        let rows = bind(
            format!(
                "SELECT p.id, p.project_id, p.kind, p.a_start, p.a_len, p.b_start, p.b_len, p.gold_y, p.repeat_of, \
                 p.sampler, t.n_a, t.n_b, t.n_eq, t.n_skip, s.p_mean, s.p_sd \
                 FROM pair_tallies t JOIN pairs p ON p.id = t.pair_id {scores} WHERE {cond} \
                 ORDER BY {order} LIMIT {} OFFSET {}",
                limit.max(0),
                offset.max(0)
            ),
            &binds,
        )
        .fetch_all(self.reader())
        .await?;
        let pairs = rows.iter().map(PairTally::from_row).collect::<sqlx::Result<Vec<_>>>()?;
        Ok((pairs, matched))
    }

    /// Labeled pairs of the project that count (any answer, skips included).
    pub async fn labeled_pair_count(&self, project_id: i64) -> Result<i64> {
        Ok(sqlx::query_scalar(sqlx::AssertSqlSafe(format!(
            "SELECT COALESCE(CAST(SUM(t.items) AS BIGINT), 0) FROM vote_tallies t WHERE t.project_id = $1 AND {COUNTED_KEY}"
        )))
        .bind(project_id)
        .fetch_one(self.reader())
        .await?)
    }

    /// The annotators with counted labels in the project, by id.
    pub async fn tallied_annotators(&self, project_id: i64) -> Result<Vec<i64>> {
        Ok(sqlx::query_scalar(sqlx::AssertSqlSafe(format!(
            "SELECT DISTINCT t.annotator_id FROM annotator_tallies t WHERE t.project_id = $1 AND {COUNTED_KEY} \
             ORDER BY t.annotator_id"
        )))
        .bind(project_id)
        .fetch_all(self.reader())
        .await?)
    }

    /// What changes whenever a label of the project is stored or taken back: its label rows
    /// and the newest one's time (a page that shows counts watches this, cheaply).
    pub async fn label_signal(&self, project_id: i64) -> Result<(i64, i64)> {
        Ok(sqlx::query_as(
            "SELECT COALESCE(CAST(SUM(labels) AS BIGINT), 0), COALESCE(MAX(last_ms), 0) FROM annotator_tallies WHERE project_id = $1",
        )
        .bind(project_id)
        .fetch_one(self.reader())
        .await?)
    }

    /// The dashboard's tallies of project `project_id`, its hours from `since_hour` on.
    pub async fn dashboard_tallies(&self, project_id: i64, since_hour: i64) -> Result<DashboardTallies> {
        let annotators: Vec<AnnotatorTally> = sqlx::query_as(sqlx::AssertSqlSafe(format!(
            "SELECT t.annotator_id, t.kind, CAST(SUM(t.labels) AS BIGINT) AS labels, CAST(SUM(t.skips) AS BIGINT) AS skips, CAST(SUM(t.late) AS BIGINT) AS late, \
             CAST(SUM(t.decided) AS BIGINT) AS decided, CAST(SUM(t.left_picks) AS BIGINT) AS left_picks, MIN(t.first_ms) AS first_ms, \
             MAX(t.last_ms) AS last_ms FROM annotator_tallies t WHERE t.project_id = $1 AND {COUNTED_KEY} \
             GROUP BY t.annotator_id, t.kind ORDER BY t.annotator_id, t.kind"
        )))
        .bind(project_id)
        .fetch_all(self.reader())
        .await?;
        let votes: Vec<VoteTally> = sqlx::query_as(sqlx::AssertSqlSafe(format!(
            "SELECT t.m, CAST(SUM(t.items) AS BIGINT) AS items, CAST(SUM(t.unanimous) AS BIGINT) AS unanimous, CAST(SUM(t.sa) AS BIGINT) AS sa, CAST(SUM(t.sb) AS BIGINT) AS sb, \
             CAST(SUM(t.se) AS BIGINT) AS se, CAST(SUM(t.saa) AS BIGINT) AS saa, CAST(SUM(t.sbb) AS BIGINT) AS sbb, CAST(SUM(t.see) AS BIGINT) AS see, CAST(SUM(t.sab) AS BIGINT) AS sab, \
             CAST(SUM(t.sae) AS BIGINT) AS sae, CAST(SUM(t.sbe) AS BIGINT) AS sbe FROM vote_tallies t \
             WHERE t.project_id = $1 AND t.kind = 'query' AND {COUNTED_KEY} GROUP BY t.m ORDER BY t.m"
        )))
        .bind(project_id)
        .fetch_all(self.reader())
        .await?;
        let hours: Vec<(i64, i64)> = sqlx::query_as(sqlx::AssertSqlSafe(format!(
            "SELECT t.hour, CAST(SUM(t.labels - t.skips) AS BIGINT) FROM hour_tallies t WHERE t.project_id = $1 AND t.kind <> 'practice' \
             AND t.hour >= $2 AND {COUNTED_KEY} GROUP BY t.hour ORDER BY t.hour"
        )))
        .bind(project_id)
        .bind(since_hour)
        .fetch_all(self.reader())
        .await?;
        // Gold and repeats are read from their own pairs (a share of the project's): a gold
        // answer can change after the labels, and a repeat is judged against the original.
        let gold: Vec<(i64, i64, i64)> = sqlx::query_as(
            "SELECT l.annotator_id, COUNT(*), SUM(CASE WHEN l.y = p.gold_y THEN 1 ELSE 0 END) \
             FROM pairs p JOIN labels l ON l.pair_id = p.id \
             WHERE p.project_id = $1 AND p.kind = 'gold' AND l.y IS NOT NULL AND p.gold_y IS NOT NULL \
             GROUP BY l.annotator_id",
        )
        .bind(project_id)
        .fetch_all(self.reader())
        .await?;
        let repeats: Vec<(i64, i64, i64)> = sqlx::query_as(
            "SELECT r.annotator_id, COUNT(*), SUM(CASE WHEN ABS(r.y - (1 - o.y)) < 1e-9 THEN 1 ELSE 0 END) \
             FROM pairs p JOIN labels r ON r.pair_id = p.id \
             JOIN labels o ON o.pair_id = p.repeat_of AND o.annotator_id = r.annotator_id \
             WHERE p.project_id = $1 AND p.kind = 'repeat' AND r.y IS NOT NULL AND o.y IS NOT NULL \
             GROUP BY r.annotator_id",
        )
        .bind(project_id)
        .fetch_all(self.reader())
        .await?;
        // The median walks the (project, annotator, response time) index to its middle, over
        // the crowd's labels only: an imported label has no response time (it is stored as 0),
        // and an importer's walk would be as long as their file.
        let work: Vec<(i64, i64)> = sqlx::query_as(
            "SELECT t.annotator_id, CAST(SUM(t.labels) AS BIGINT) FROM annotator_tallies t \
             WHERE t.project_id = $1 AND t.import_key = 0 AND t.kind <> 'practice' \
             GROUP BY t.annotator_id ORDER BY t.annotator_id",
        )
        .bind(project_id)
        .fetch_all(self.reader())
        .await?;
        let mut median_response_ms = Vec::with_capacity(work.len());
        for (id, n) in work {
            let m: Option<i64> = sqlx::query_scalar(
                "SELECT l.response_ms FROM labels l JOIN pairs p ON p.id = l.pair_id \
                 WHERE l.project_id = $1 AND l.annotator_id = $2 AND p.kind <> 'practice' AND p.import_id IS NULL \
                 ORDER BY l.response_ms LIMIT 1 OFFSET $3",
            )
            .bind(project_id)
            .bind(id)
            .bind(n / 2)
            .fetch_optional(self.reader())
            .await?;
            median_response_ms.extend(m.map(|m| (id, m)));
        }
        Ok(DashboardTallies { annotators, votes, hours, gold, repeats, median_response_ms })
    }

    /// The labeled pairs of the project that count, `(id, a, b)`, for a new reward version
    /// to score.
    pub async fn labeled_pair_segments(&self, project_id: i64) -> Result<Vec<(i64, (i64, i64), (i64, i64))>> {
        let rows: Vec<(i64, i64, i64, i64, i64)> = sqlx::query_as(sqlx::AssertSqlSafe(format!(
            "SELECT p.id, p.a_start, p.a_len, p.b_start, p.b_len FROM pair_tallies t JOIN pairs p ON p.id = t.pair_id \
             WHERE t.project_id = $1 AND {COUNTED_KEY} ORDER BY p.id"
        )))
        .bind(project_id)
        .fetch_all(self.reader())
        .await?;
        Ok(rows.into_iter().map(|(id, a0, a1, b0, b1)| (id, (a0, a1), (b0, b1))).collect())
    }

    /// Stores reward version `version_id`'s scores `(pair, mean P(B ≻ A), sd)`, in batches;
    /// a score already stored is kept.
    pub async fn add_pair_scores(&self, version_id: i64, scores: &[(i64, f64, f64)]) -> Result<()> {
        // 4 binds a row, well under SQLite's 32766 and PostgreSQL's 65535.
        for chunk in scores.chunks(2000) {
            let values: Vec<String> = (0..chunk.len())
                .map(|i| format!("($1, ${}, ${}, ${})", 2 + 3 * i, 3 + 3 * i, 4 + 3 * i))
                .collect();
            let sql = format!(
                "INSERT INTO pair_scores (version_id, pair_id, p_mean, p_sd) VALUES {} \
                 ON CONFLICT (version_id, pair_id) DO NOTHING",
                values.join(", ")
            );
            let mut q = sqlx::query(sqlx::AssertSqlSafe(sql)).bind(version_id);
            for (pair, mean, sd) in chunk {
                q = q.bind(*pair).bind(*mean).bind(*sd);
            }
            let mut tx = self.begin_write().await?;
            q.execute(&mut *tx).await?;
            tx.commit().await?;
            tokio::task::yield_now().await;
        }
        Ok(())
    }

    /// How many pairs reward version `version_id` has scores for.
    pub async fn scored_pair_count(&self, version_id: i64) -> Result<i64> {
        Ok(sqlx::query_scalar("SELECT COUNT(*) FROM pair_scores WHERE version_id = $1")
            .bind(version_id)
            .fetch_one(self.reader())
            .await?)
    }
}
