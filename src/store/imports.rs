//! Label imports: the `label_imports` rows and the batched writes of an import job.
//!
//! An import writes its pairs (tagged with the import's id) and labels in short transactions,
//! so annotators' labels, which need the same single SQLite writer, wait for one batch at most.
//! Its labels are left out of [`Store::labels`] until the import is `done`, so a reward trained
//! meanwhile never sees half a file; a failed import's rows are deleted, batch by batch.

use super::{DbKind, Result, Store, StoreError, is_unique_violation, now_ms};
use serde::Serialize;
use sqlx::FromRow;

/// One row of `label_imports`.
#[derive(Debug, Clone, Serialize, FromRow)]
pub struct LabelImportRow {
    /// Id.
    pub id: i64,
    /// The project.
    pub project_id: i64,
    /// The researcher who imported it (the labels' annotator unless `label_as` is set).
    pub actor_id: i64,
    /// The annotator the labels are written as, when not the researcher (`uni-rlhf`).
    pub label_as: Option<i64>,
    /// SHA-256 of the file, hex.
    pub sha256: String,
    /// The file's name as uploaded.
    pub file_name: String,
    /// Where the file waits for its job, relative to the data dir (not shown to users).
    #[serde(skip)]
    pub path: String,
    /// The file's size.
    pub bytes: i64,
    /// `queued`, `running`, `done` or `failed`.
    pub state: String,
    /// The job that runs it.
    pub job_id: Option<i64>,
    /// Labels in the file, once read.
    pub total: Option<i64>,
    /// Labels written so far (all of them count only once `state` is `done`).
    pub imported: i64,
    /// Why it failed.
    pub error: Option<String>,
    /// Created, epoch ms.
    pub created_ms: i64,
    /// Done or failed, epoch ms.
    pub finished_ms: Option<i64>,
}

/// An import about to be stored.
#[derive(Debug, Clone)]
pub struct NewLabelImport {
    /// The project.
    pub project_id: i64,
    /// The researcher.
    pub actor_id: i64,
    /// SHA-256 of the file, hex.
    pub sha256: String,
    /// The file's name as uploaded.
    pub file_name: String,
    /// Where it is stored, relative to the data dir.
    pub path: String,
    /// Its size.
    pub bytes: i64,
    /// The annotator to write the labels as (`None`: the researcher).
    pub label_as: Option<i64>,
}

/// One imported label: its pair's two segments `(start, len)`, the answer, and where it came
/// from (kept in the audit log).
#[derive(Debug, Clone)]
pub struct ImportedLabel {
    /// Segment a.
    pub a: (i64, i64),
    /// Segment b.
    pub b: (i64, i64),
    /// y (None: a skip).
    pub y: Option<f64>,
    /// The skip's reason.
    pub skip: Option<String>,
    /// Annotator or teacher named in the file.
    pub source: String,
}

const IMPORT_COLS: &str = "id, project_id, actor_id, label_as, sha256, file_name, path, bytes, state, job_id, \
     total, imported, error, created_ms, finished_ms";

impl Store {
    /// Stores a queued import. The same file (SHA-256) in the same project is refused while
    /// an earlier import of it is queued, running or done: the conflict names that import.
    pub async fn create_label_import(&self, n: &NewLabelImport) -> Result<LabelImportRow> {
        self.fail_stale_label_imports(n.project_id).await?;
        let r: sqlx::Result<LabelImportRow> = sqlx::query_as(sqlx::AssertSqlSafe(format!(
            "INSERT INTO label_imports (project_id, actor_id, sha256, file_name, path, bytes, state, created_ms, label_as) \
             VALUES ($1, $2, $3, $4, $5, $6, 'queued', $7, $8) RETURNING {IMPORT_COLS}"
        )))
        .bind(n.project_id)
        .bind(n.actor_id)
        .bind(&n.sha256)
        .bind(&n.file_name)
        .bind(&n.path)
        .bind(n.bytes)
        .bind(now_ms())
        .bind(n.label_as)
        .fetch_all(self.write_pool())
        .await
        .and_then(super::one);
        match r {
            Ok(row) => Ok(row),
            Err(e) if is_unique_violation(&e) => {
                let prev: LabelImportRow = sqlx::query_as(sqlx::AssertSqlSafe(format!(
                    "SELECT {IMPORT_COLS} FROM label_imports WHERE project_id = $1 AND sha256 = $2 \
                     AND state <> 'failed'"
                )))
                .bind(n.project_id)
                .bind(&n.sha256)
                .fetch_one(self.reader())
                .await?;
                Err(StoreError::Conflict(format!(
                    "this file was imported into this project already (import {}, {:?}, {}): the same \
                     labels are not stored twice",
                    prev.id,
                    prev.file_name,
                    match prev.state.as_str() {
                        "done" => format!("{} labels", prev.imported),
                        s => s.to_string(),
                    }
                )))
            }
            Err(e) => Err(e.into()),
        }
    }

    /// Fails the project's imports whose job ended without ending them (cancelled while
    /// queued, or out of attempts after crashes), deleting what they wrote, so their file can
    /// be imported again.
    async fn fail_stale_label_imports(&self, project_id: i64) -> Result<()> {
        let stale: Vec<i64> = sqlx::query_scalar(
            "SELECT i.id FROM label_imports i JOIN jobs j ON j.id = i.job_id WHERE i.project_id = $1 \
             AND i.state IN ('queued', 'running') AND j.status IN ('failed', 'cancelled')",
        )
        .bind(project_id)
        .fetch_all(self.reader())
        .await?;
        for id in stale {
            self.finish_label_import(id, Some("its job ended before the import did")).await?;
        }
        Ok(())
    }

    /// Sets the job that runs an import.
    pub async fn set_label_import_job(&self, id: i64, job_id: i64) -> Result<()> {
        sqlx::query("UPDATE label_imports SET job_id = $1 WHERE id = $2")
            .bind(job_id)
            .bind(id)
            .execute(self.write_pool())
            .await?;
        Ok(())
    }

    /// One import.
    pub async fn label_import(&self, id: i64) -> Result<LabelImportRow> {
        sqlx::query_as(sqlx::AssertSqlSafe(format!("SELECT {IMPORT_COLS} FROM label_imports WHERE id = $1")))
            .bind(id)
            .fetch_optional(self.reader())
            .await?
            .ok_or_else(|| StoreError::NotFound(format!("label import {id}")))
    }

    /// A project's imports, newest first.
    pub async fn label_imports(&self, project_id: i64) -> Result<Vec<LabelImportRow>> {
        Ok(sqlx::query_as(sqlx::AssertSqlSafe(format!(
            "SELECT {IMPORT_COLS} FROM label_imports WHERE project_id = $1 ORDER BY id DESC"
        )))
        .bind(project_id)
        .fetch_all(self.reader())
        .await?)
    }

    /// Marks an import running with `total` labels to write, after deleting whatever an
    /// earlier attempt of it wrote (an attempt cut off by a crash starts over).
    pub async fn start_label_import(&self, id: i64, total: i64) -> Result<()> {
        self.delete_label_import_rows(id).await?;
        sqlx::query("UPDATE label_imports SET state = 'running', total = $1, imported = 0, error = NULL WHERE id = $2")
            .bind(total)
            .bind(id)
            .execute(self.write_pool())
            .await?;
        Ok(())
    }

    /// Writes one batch of an import in one transaction: a pair tagged with the import (and
    /// its line) and a label by the importing researcher for each, with an audit row. Four
    /// statements a batch, not three a label: the transaction holds the writer for
    /// milliseconds. `first` is the batch's first line.
    pub async fn write_label_import_batch(
        &self,
        import: &LabelImportRow,
        first: usize,
        batch: &[ImportedLabel],
    ) -> Result<()> {
        if batch.is_empty() {
            return Ok(());
        }
        let (lo, hi) = (first as i64, (first + batch.len()) as i64);
        let mut tx = self.begin_write().await?;
        let now = now_ms();
        let rows = |per: usize, row: &dyn Fn(usize) -> String| {
            (0..batch.len()).map(|i| row(4 + i * per)).collect::<Vec<_>>().join(", ")
        };
        let sql = format!(
            "INSERT INTO pairs (project_id, kind, a_start, a_len, b_start, b_len, created_ms, sampler, import_id, import_line) \
             VALUES {}",
            rows(5, &|b| format!(
                "($1, 'query', ${}, ${}, ${}, ${}, $2, 'import', $3, ${})",
                b,
                b + 1,
                b + 2,
                b + 3,
                b + 4
            ))
        );
        let mut q = sqlx::query(sqlx::AssertSqlSafe(sql)).bind(import.project_id).bind(now).bind(import.id);
        for (i, l) in batch.iter().enumerate() {
            q = q.bind(l.a.0).bind(l.a.1).bind(l.b.0).bind(l.b.1).bind(lo + i as i64);
        }
        q.execute(&mut *tx).await?;
        let mut pair_ids = vec![0i64; batch.len()];
        let stored: Vec<(i64, i64)> = sqlx::query_as(
            "SELECT id, import_line FROM pairs WHERE import_id = $1 AND import_line >= $2 AND import_line < $3",
        )
        .bind(import.id)
        .bind(lo)
        .bind(hi)
        .fetch_all(&mut *tx)
        .await?;
        for (id, line) in stored {
            pair_ids[(line - lo) as usize] = id;
        }
        let sql = format!(
            "INSERT INTO labels (project_id, pair_id, annotator_id, y, skip_reason, shown, response_ms, idempotency_key, late, created_ms) \
             VALUES {}",
            rows(4, &|b| format!("($1, ${}, $2, ${}, ${}, 'a_left', 0, ${}, 0, $3)", b, b + 1, b + 2, b + 3))
        );
        let mut q = sqlx::query(sqlx::AssertSqlSafe(sql))
            .bind(import.project_id)
            .bind(import.label_as.unwrap_or(import.actor_id))
            .bind(now);
        for (i, l) in batch.iter().enumerate() {
            q = q.bind(pair_ids[i]).bind(l.y).bind(l.skip.clone()).bind(format!(
                "import-{}-{}",
                import.id,
                lo + i as i64
            ));
        }
        q.execute(&mut *tx).await?;
        let mut label_ids = std::collections::HashMap::with_capacity(batch.len());
        let stored: Vec<(i64, i64)> = sqlx::query_as(
            "SELECT l.id, l.pair_id FROM labels l JOIN pairs p ON p.id = l.pair_id \
             WHERE p.import_id = $1 AND p.import_line >= $2 AND p.import_line < $3",
        )
        .bind(import.id)
        .bind(lo)
        .bind(hi)
        .fetch_all(&mut *tx)
        .await?;
        for (label_id, pair_id) in stored {
            label_ids.insert(pair_id, label_id);
        }
        let sql = format!(
            "INSERT INTO label_audit (label_id, project_id, actor_id, action, after_json, at_ms) VALUES {}",
            rows(2, &|b| format!("(${}, $1, $2, 'import', ${}, $3)", b, b + 1))
        );
        let mut q =
            sqlx::query(sqlx::AssertSqlSafe(sql)).bind(import.project_id).bind(import.actor_id).bind(now);
        for (i, l) in batch.iter().enumerate() {
            let label_id = label_ids.get(&pair_ids[i]).copied().unwrap_or_default();
            let after = serde_json::json!({"pair_id": pair_ids[i], "y": l.y, "skip": l.skip, "source": l.source,
                "import_id": import.id, "line": lo + i as i64 + 1});
            q = q.bind(label_id).bind(after.to_string());
        }
        q.execute(&mut *tx).await?;
        sqlx::query("UPDATE label_imports SET imported = imported + $1 WHERE id = $2")
            .bind(batch.len() as i64)
            .bind(import.id)
            .execute(&mut *tx)
            .await?;
        tx.commit().await?;
        Ok(())
    }

    /// Marks import `id` done, the moment its labels count, unless its job `job` was asked to
    /// cancel: read in the same write transaction (the job's row locked on PostgreSQL, as
    /// [`Store::request_cancel`] locks it), so a cancel either lands before, and the import
    /// does not count (`false`), or after, and is told it came too late.
    pub async fn finish_label_import_of_job(&self, id: i64, job: i64) -> Result<bool> {
        let mut tx = self.begin_write().await?;
        let lock = if self.kind == DbKind::Postgres { "FOR UPDATE" } else { "" };
        let flag: Option<i64> = sqlx::query_scalar(sqlx::AssertSqlSafe(format!(
            "SELECT cancel_requested FROM jobs WHERE id = $1 {lock}"
        )))
        .bind(job)
        .fetch_optional(&mut *tx)
        .await?;
        if flag.unwrap_or(0) != 0 {
            tx.rollback().await?;
            return Ok(false);
        }
        sqlx::query("UPDATE label_imports SET state = 'done', error = NULL, finished_ms = $1 WHERE id = $2")
            .bind(now_ms())
            .bind(id)
            .execute(&mut *tx)
            .await?;
        tx.commit().await?;
        self.analyze_after_bulk_write().await;
        Ok(true)
    }

    /// Refreshes PostgreSQL's planner statistics of the tables an import fills: right after
    /// 100k rows arrive (before autovacuum's next look) it plans the label browser's queries
    /// for a few hundred rows and runs them as nested loops, 3x slower (issue 37). SQLite
    /// plans without row statistics here. Best effort: a failure leaves autovacuum to do it.
    async fn analyze_after_bulk_write(&self) {
        if self.kind == DbKind::Postgres {
            let sql = "ANALYZE labels, pairs, pair_tallies, annotator_tallies";
            if let Err(e) = sqlx::query(sql).execute(self.write_pool()).await {
                tracing::warn!("{sql}: {e}");
            }
        }
    }

    /// Ends an import: `done` makes its labels count (one row changes, so they appear at
    /// once); `failed` records why, and its rows are deleted.
    pub async fn finish_label_import(&self, id: i64, error: Option<&str>) -> Result<()> {
        if error.is_some() {
            self.delete_label_import_rows(id).await?;
        }
        sqlx::query("UPDATE label_imports SET state = $1, error = $2, finished_ms = $3 WHERE id = $4")
            .bind(if error.is_some() { "failed" } else { "done" })
            .bind(error)
            .bind(now_ms())
            .bind(id)
            .execute(self.write_pool())
            .await?;
        if error.is_none() {
            self.analyze_after_bulk_write().await;
        }
        Ok(())
    }

    /// Deletes an import's labels, their audit rows and its pairs, a batch per transaction,
    /// giving the writer to whoever waits between batches (on SQLite there is one writer:
    /// annotators' submits queue behind each batch).
    async fn delete_label_import_rows(&self, id: i64) -> Result<()> {
        const BATCH: i64 = 500;
        loop {
            let mut tx = self.begin_write().await?;
            let ids: Vec<i64> =
                sqlx::query_scalar("SELECT id FROM pairs WHERE import_id = $1 ORDER BY id LIMIT $2")
                    .bind(id)
                    .bind(BATCH)
                    .fetch_all(&mut *tx)
                    .await?;
            if ids.is_empty() {
                tx.commit().await?;
                return Ok(());
            }
            let (lo, hi) = (ids[0], ids[ids.len() - 1]);
            let within = "pair_id IN (SELECT id FROM pairs WHERE import_id = $1 AND id BETWEEN $2 AND $3)";
            for sql in [
                format!(
                    "DELETE FROM label_audit WHERE action = 'import' AND label_id IN \
                     (SELECT id FROM labels WHERE {within})"
                ),
                format!("DELETE FROM labels WHERE {within}"),
                "DELETE FROM pairs WHERE import_id = $1 AND id BETWEEN $2 AND $3".to_string(),
            ] {
                sqlx::query(sqlx::AssertSqlSafe(sql)).bind(id).bind(lo).bind(hi).execute(&mut *tx).await?;
            }
            tx.commit().await?;
            tokio::task::yield_now().await;
        }
    }
}
