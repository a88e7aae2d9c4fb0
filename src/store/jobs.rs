//! The jobs table: long work started from a page (dataset generation, upload validation, pair
//! building; training later) claimed by workers with a lease, so a job whose worker died is
//! claimed again after a restart (rust-stack.md §5.2).

use super::{DbKind, Result, Store, StoreError, now_ms};
use sqlx::Row;
use sqlx::any::AnyRow;

/// Where a job is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum JobStatus {
    /// Waiting for a worker.
    Queued,
    /// A worker holds it.
    Running,
    /// Finished.
    Done,
    /// Gave up (error says why).
    Failed,
    /// Cancelled on request.
    Cancelled,
}

impl JobStatus {
    fn parse(s: &str) -> Result<JobStatus> {
        Ok(match s {
            "queued" => JobStatus::Queued,
            "running" => JobStatus::Running,
            "done" => JobStatus::Done,
            "failed" => JobStatus::Failed,
            "cancelled" => JobStatus::Cancelled,
            _ => return Err(StoreError::Invalid(format!("stored job status {s:?}"))),
        })
    }
}

/// A job row.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Job {
    /// Id.
    pub id: i64,
    /// What to do (`prepare_project`, ...).
    pub kind: String,
    /// Its input, JSON.
    pub payload: serde_json::Value,
    /// Status.
    pub status: JobStatus,
    /// Claims so far.
    pub attempts: i64,
    /// Latest progress, JSON (`{"done":..,"total":..,"stage":..}`).
    pub progress: Option<serde_json::Value>,
    /// Result, JSON.
    pub result: Option<serde_json::Value>,
    /// Why it failed.
    pub error: Option<String>,
    /// Created, epoch ms.
    pub created_ms: i64,
    /// Finished, epoch ms.
    pub finished_ms: Option<i64>,
}

const JOB_COLS: &str =
    "id, kind, payload_json, status, attempts, progress_json, result_json, error, created_ms, finished_ms";

fn json(s: Option<String>) -> Option<serde_json::Value> {
    s.and_then(|s| serde_json::from_str(&s).ok())
}

fn job(r: &AnyRow) -> Result<Job> {
    let status: String = r.try_get("status")?;
    Ok(Job {
        id: r.try_get("id")?,
        kind: r.try_get("kind")?,
        payload: json(Some(r.try_get("payload_json")?)).unwrap_or(serde_json::Value::Null),
        status: JobStatus::parse(&status)?,
        attempts: r.try_get("attempts")?,
        progress: json(r.try_get("progress_json")?),
        result: json(r.try_get("result_json")?),
        error: r.try_get("error")?,
        created_ms: r.try_get("created_ms")?,
        finished_ms: r.try_get("finished_ms")?,
    })
}

impl Store {
    /// Queues a job.
    pub async fn enqueue_job(
        &self,
        kind: &str,
        project_id: Option<i64>,
        payload: &serde_json::Value,
        max_attempts: i64,
    ) -> Result<Job> {
        let r = sqlx::query(
            "INSERT INTO jobs (kind, project_id, payload_json, status, attempts, max_attempts, cancel_requested, created_ms) \
             VALUES ($1, $5, $2, 'queued', 0, $3, 0, $4) RETURNING id",
        )
        .bind(kind)
        .bind(payload.to_string())
        .bind(max_attempts)
        .bind(now_ms())
        .bind(project_id)
        .fetch_one(&self.writer)
        .await?;
        self.job(r.try_get("id")?).await
    }

    /// One job.
    pub async fn job(&self, id: i64) -> Result<Job> {
        let r = sqlx::query(sqlx::AssertSqlSafe(format!("SELECT {JOB_COLS} FROM jobs WHERE id = $1")))
            .bind(id)
            .fetch_optional(&self.pool)
            .await?
            .ok_or_else(|| StoreError::NotFound(format!("job {id}")))?;
        job(&r)
    }

    /// The newest job of a project, if any.
    pub async fn project_job(&self, project_id: i64) -> Result<Option<Job>> {
        let r = sqlx::query(sqlx::AssertSqlSafe(format!(
            "SELECT {JOB_COLS} FROM jobs WHERE project_id = $1 ORDER BY id DESC LIMIT 1"
        )))
        .bind(project_id)
        .fetch_optional(&self.pool)
        .await?;
        r.as_ref().map(job).transpose()
    }

    /// Claims the oldest queued job, or a running one whose lease ran out (its worker died),
    /// for `worker` until `now + lease_ms`.
    pub async fn claim_job(&self, worker: &str, lease_ms: i64) -> Result<Option<Job>> {
        let now = now_ms();
        let lock = if self.kind == DbKind::Postgres { "FOR UPDATE SKIP LOCKED" } else { "" };
        let sql = format!(
            "UPDATE jobs SET status = 'running', worker_id = $1, lease_until_ms = $2, attempts = attempts + 1, \
             started_ms = $3 WHERE id = (SELECT id FROM jobs WHERE (status = 'queued' OR (status = 'running' \
             AND lease_until_ms < $3)) AND attempts < max_attempts ORDER BY id LIMIT 1 {lock}) RETURNING id"
        );
        let mut tx = self.begin_write().await?;
        let r = sqlx::query(sqlx::AssertSqlSafe(sql))
            .bind(worker)
            .bind(now + lease_ms)
            .bind(now)
            .fetch_optional(&mut *tx)
            .await?;
        // Jobs that ran out of attempts while their worker was gone are failed, not left
        // "running" forever.
        sqlx::query(
            "UPDATE jobs SET status = 'failed', error = 'the worker stopped (crash or restart) too many times', \
             finished_ms = $1 WHERE status = 'running' AND lease_until_ms < $1 AND attempts >= max_attempts",
        )
        .bind(now)
        .execute(&mut *tx)
        .await?;
        tx.commit().await?;
        match r {
            Some(r) => Ok(Some(self.job(r.try_get("id")?).await?)),
            None => Ok(None),
        }
    }

    /// Renews a claimed job's lease and records its progress. (`cancel_requested` is in the
    /// table for the training jobs to come; nothing sets it yet.)
    pub async fn heartbeat_job(
        &self,
        id: i64,
        worker: &str,
        lease_ms: i64,
        progress: &serde_json::Value,
    ) -> Result<()> {
        let done = sqlx::query(
            "UPDATE jobs SET lease_until_ms = $1, progress_json = $2 WHERE id = $3 AND worker_id = $4 AND status = 'running'",
        )
        .bind(now_ms() + lease_ms)
        .bind(progress.to_string())
        .bind(id)
        .bind(worker)
        .execute(&self.writer)
        .await?;
        match done.rows_affected() {
            0 => Err(StoreError::Conflict(format!("job {id} is no longer held by {worker}"))),
            _ => Ok(()),
        }
    }

    /// Ends a job: `done` with a result, or `failed` with an error, or `cancelled`.
    pub async fn finish_job(
        &self,
        id: i64,
        status: JobStatus,
        result: Option<&serde_json::Value>,
        error: Option<&str>,
    ) -> Result<()> {
        let status = match status {
            JobStatus::Done => "done",
            JobStatus::Failed => "failed",
            JobStatus::Cancelled => "cancelled",
            other => return Err(StoreError::Invalid(format!("{other:?} is not an end state"))),
        };
        sqlx::query(
            "UPDATE jobs SET status = $1, result_json = $2, error = $3, finished_ms = $4 WHERE id = $5",
        )
        .bind(status)
        .bind(result.map(|r| r.to_string()))
        .bind(error)
        .bind(now_ms())
        .bind(id)
        .execute(&self.writer)
        .await?;
        Ok(())
    }
}
