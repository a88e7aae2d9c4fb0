//! The jobs table: long work started from a page or the API (project preparation, reward
//! training, relabeling, policy runs, evaluations) claimed by workers with a lease, so a job
//! whose worker died is claimed again after a restart (rust-stack.md §5.2). Cancelling sets a
//! flag the running worker reads with its heartbeat; a queued job is cancelled at once.

use super::columns::{Flag, JsonText};
use super::{DbKind, Result, Store, StoreError, is_unique_violation, now_ms};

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

impl TryFrom<String> for JobStatus {
    type Error = String;

    fn try_from(s: String) -> std::result::Result<JobStatus, String> {
        Ok(match s.as_str() {
            "queued" => JobStatus::Queued,
            "running" => JobStatus::Running,
            "done" => JobStatus::Done,
            "failed" => JobStatus::Failed,
            "cancelled" => JobStatus::Cancelled,
            _ => return Err(format!("stored job status {s:?}")),
        })
    }
}

/// A job row.
#[derive(Debug, Clone, serde::Serialize, sqlx::FromRow)]
pub struct Job {
    /// Id.
    pub id: i64,
    /// What to do (`prepare_project`, ...).
    pub kind: String,
    /// Its input, JSON.
    #[sqlx(rename = "payload_json", try_from = "JsonText")]
    pub payload: serde_json::Value,
    /// Status.
    #[sqlx(try_from = "String")]
    pub status: JobStatus,
    /// The project it belongs to.
    pub project_id: Option<i64>,
    /// Claims so far.
    pub attempts: i64,
    /// Claims allowed.
    pub max_attempts: i64,
    /// A cancel was asked for while it ran.
    #[sqlx(try_from = "Flag")]
    pub cancel_requested: bool,
    /// Latest progress, JSON (`{"done":..,"total":..,"stage":..}`).
    #[sqlx(rename = "progress_json", try_from = "JsonText")]
    pub progress: Option<serde_json::Value>,
    /// Result, JSON.
    #[sqlx(rename = "result_json", try_from = "JsonText")]
    pub result: Option<serde_json::Value>,
    /// Why it failed.
    pub error: Option<String>,
    /// Created, epoch ms.
    pub created_ms: i64,
    /// When it last entered the queue (its creation, or a turn given away), epoch ms: the
    /// queue's order.
    pub queued_ms: i64,
    /// Finished, epoch ms.
    pub finished_ms: Option<i64>,
}

const JOB_COLS: &str = "id, kind, project_id, payload_json, status, attempts, max_attempts, cancel_requested, queued_ms, \
    progress_json, result_json, error, created_ms, finished_ms";

/// The kind of the long jobs (training runs), which the queue schedules in a slot of their
/// own and in turns between projects; `JobPayload::TrainPolicy`'s kind.
pub const TRAINING_KIND: &str = "train_policy";

/// A job to queue: its kind and payload (the app's `JobPayload` names both).
#[derive(Debug, Clone)]
pub struct NewJob {
    /// The `kind` column.
    pub kind: &'static str,
    /// The payload.
    pub payload: serde_json::Value,
    /// Attempts before it is failed for good.
    pub max_attempts: i64,
}

impl Store {
    /// Queues a job. A second queued reward retraining of a project is a
    /// [`StoreError::Conflict`] (the partial unique index `jobs_one_queued_retrain`).
    pub async fn enqueue_job(
        &self,
        kind: &str,
        project_id: Option<i64>,
        payload: &serde_json::Value,
        max_attempts: i64,
    ) -> Result<Job> {
        let mut tx = self.begin_write().await?;
        let id = insert_job(&mut tx, kind, project_id, payload, max_attempts).await?;
        tx.commit().await?;
        self.job(id).await
    }

    /// A project's jobs, newest first (at most `limit`).
    pub async fn project_jobs(&self, project_id: i64, limit: i64) -> Result<Vec<Job>> {
        Ok(sqlx::query_as(sqlx::AssertSqlSafe(format!(
            "SELECT {JOB_COLS} FROM jobs WHERE project_id = $1 ORDER BY id DESC LIMIT $2"
        )))
        .bind(project_id)
        .bind(limit)
        .fetch_all(self.reader())
        .await?)
    }

    /// The jobs that run before queued job `id` in its slot (training runs wait for training
    /// runs, every other job for the other jobs: `run_worker`'s two slots), running ones
    /// first, then the queued ones older than it.
    pub async fn jobs_ahead(&self, id: i64) -> Result<Vec<Job>> {
        let j = self.job(id).await?;
        if j.status != JobStatus::Queued {
            return Ok(Vec::new());
        }
        let same_slot = if j.kind == TRAINING_KIND {
            format!("kind = '{TRAINING_KIND}'")
        } else {
            format!("kind <> '{TRAINING_KIND}'")
        };
        Ok(sqlx::query_as(sqlx::AssertSqlSafe(format!(
            "SELECT {JOB_COLS} FROM jobs WHERE {same_slot} AND (status = 'running' OR (status = 'queued' \
             AND (queued_ms < $2 OR (queued_ms = $2 AND id < $1)))) \
             ORDER BY CASE WHEN status = 'running' THEN 0 ELSE 1 END, queued_ms, id LIMIT 1000"
        )))
        .bind(id)
        .bind(j.queued_ms)
        .fetch_all(self.reader())
        .await?)
    }

    /// Whether a job of `kind` other than `except` (a job that asks as it ends) is queued or
    /// running for the project.
    pub async fn has_pending_job_except(
        &self,
        project_id: i64,
        kind: &str,
        except: Option<i64>,
    ) -> Result<bool> {
        let n: i64 = sqlx::query_scalar(
            "SELECT COUNT(*) FROM jobs WHERE project_id = $1 AND kind = $2 AND status IN ('queued', 'running') \
             AND id <> $3",
        )
        .bind(project_id)
        .bind(kind)
        .bind(except.unwrap_or(-1))
        .fetch_one(self.reader())
        .await?;
        Ok(n > 0)
    }

    /// Asks a job to stop: a queued one is cancelled at once, a running one is flagged (its
    /// worker sees the flag at the next heartbeat and stops at the next step). Returns the
    /// job as it is now; a job that has ended is a conflict.
    pub async fn request_cancel(&self, id: i64) -> Result<Job> {
        let mut tx = self.begin_write().await?;
        let now = now_ms();
        // A label import's work counts once its import is marked done, in a transaction that
        // reads this flag (`finish_label_import`): after that commit a cancel is too late and
        // says so, rather than being acknowledged and then ignored (issue 37). The job's row is
        // locked first on PostgreSQL, as that commit locks it (SQLite has one writer).
        let lock = if self.kind == DbKind::Postgres { "FOR UPDATE" } else { "" };
        let row: Option<(String, String, String)> = sqlx::query_as(sqlx::AssertSqlSafe(format!(
            "SELECT kind, status, payload_json FROM jobs WHERE id = $1 {lock}"
        )))
        .bind(id)
        .fetch_optional(&mut *tx)
        .await?;
        if let Some((kind, status, payload)) = &row
            && kind == "import_labels"
            && status == "running"
            && let Some(import) =
                serde_json::from_str::<serde_json::Value>(payload).ok().and_then(|p| p["import_id"].as_i64())
        {
            let state: Option<String> = sqlx::query_scalar("SELECT state FROM label_imports WHERE id = $1")
                .bind(import)
                .fetch_optional(&mut *tx)
                .await?;
            if state.as_deref() == Some("done") {
                tx.rollback().await?;
                return Err(StoreError::Conflict(format!(
                    "job {id}: too late to cancel: import {import} had finished and its labels count"
                )));
            }
        }
        sqlx::query(
            "UPDATE jobs SET status = 'cancelled', error = 'cancelled before it started', finished_ms = $1 \
             WHERE id = $2 AND status = 'queued'",
        )
        .bind(now)
        .bind(id)
        .execute(&mut *tx)
        .await?;
        sqlx::query("UPDATE jobs SET cancel_requested = 1 WHERE id = $1 AND status = 'running'")
            .bind(id)
            .execute(&mut *tx)
            .await?;
        tx.commit().await?;
        let j = self.job(id).await?;
        if matches!(j.status, JobStatus::Done | JobStatus::Failed) {
            return Err(StoreError::Conflict(format!("job {id} has already ended ({:?})", j.status)));
        }
        Ok(j)
    }

    /// Whether a cancel of job `id` was asked for (read from the database, not a worker's
    /// heartbeat: a short job checks it between its steps).
    pub async fn cancel_requested(&self, id: i64) -> Result<bool> {
        let flag: Option<i64> = sqlx::query_scalar("SELECT cancel_requested FROM jobs WHERE id = $1")
            .bind(id)
            .fetch_optional(self.write_pool())
            .await?;
        Ok(flag.unwrap_or(0) != 0)
    }

    /// Gives a claimed job back (its worker is shutting down): queued again, the claim not
    /// counted, so the next worker resumes it from its checkpoint at once.
    pub async fn release_job(&self, id: i64, worker: &str) -> Result<()> {
        sqlx::query(
            "UPDATE jobs SET status = 'queued', worker_id = NULL, lease_until_ms = NULL, attempts = attempts - 1 \
             WHERE id = $1 AND worker_id = $2 AND status = 'running'",
        )
        .bind(id)
        .bind(worker)
        .execute(self.write_pool())
        .await?;
        Ok(())
    }

    /// Gives a running training run's turn away: queued again behind every job queued now,
    /// the claim not counted (it resumes from its checkpoint when its turn comes back).
    pub async fn yield_job(&self, id: i64, worker: &str) -> Result<()> {
        sqlx::query(
            "UPDATE jobs SET status = 'queued', worker_id = NULL, lease_until_ms = NULL, attempts = attempts - 1, \
             queued_ms = $3 WHERE id = $1 AND worker_id = $2 AND status = 'running'",
        )
        .bind(id)
        .bind(worker)
        .bind(now_ms())
        .execute(self.write_pool())
        .await?;
        Ok(())
    }

    /// Whether a training run of a project other than `project_id` waits in the queue.
    pub async fn other_project_run_waits(&self, project_id: i64) -> Result<bool> {
        let n: i64 = sqlx::query_scalar(
            "SELECT COUNT(*) FROM jobs WHERE status = 'queued' AND kind = $2 \
             AND (project_id IS NULL OR project_id <> $1)",
        )
        .bind(project_id)
        .bind(TRAINING_KIND)
        .fetch_one(self.reader())
        .await?;
        Ok(n > 0)
    }

    /// One job.
    pub async fn job(&self, id: i64) -> Result<Job> {
        sqlx::query_as(sqlx::AssertSqlSafe(format!("SELECT {JOB_COLS} FROM jobs WHERE id = $1")))
            .bind(id)
            .fetch_optional(self.reader())
            .await?
            .ok_or_else(|| StoreError::NotFound(format!("job {id}")))
    }

    /// The newest job of a project, if any.
    pub async fn project_job(&self, project_id: i64) -> Result<Option<Job>> {
        Ok(sqlx::query_as(sqlx::AssertSqlSafe(format!(
            "SELECT {JOB_COLS} FROM jobs WHERE project_id = $1 ORDER BY id DESC LIMIT 1"
        )))
        .bind(project_id)
        .fetch_optional(self.reader())
        .await?)
    }

    /// Claims the oldest queued job, or a running one whose lease ran out (its worker died),
    /// for `worker` until `now + lease_ms`.
    pub async fn claim_job(&self, worker: &str, lease_ms: i64) -> Result<Option<Job>> {
        self.claim_job_of(worker, lease_ms, false).await
    }

    /// [`claim_job`](Self::claim_job), of jobs other than training runs only when
    /// `short_only` (a worker's second slot, so that a long run holds back no preparation,
    /// import, reward training, relabeling or evaluation).
    pub async fn claim_job_of(&self, worker: &str, lease_ms: i64, short_only: bool) -> Result<Option<Job>> {
        let now = now_ms();
        let lock = if self.kind == DbKind::Postgres { "FOR UPDATE SKIP LOCKED" } else { "" };
        let kinds = if short_only { format!("AND kind <> '{TRAINING_KIND}'") } else { String::new() };
        let sql = format!(
            "UPDATE jobs SET status = 'running', worker_id = $1, lease_until_ms = $2, attempts = attempts + 1, \
             started_ms = $3 WHERE id = (SELECT id FROM jobs WHERE (status = 'queued' OR (status = 'running' \
             AND lease_until_ms < $3 AND cancel_requested = 0)) AND attempts < max_attempts {kinds} \
             ORDER BY queued_ms, id LIMIT 1 {lock}) RETURNING id"
        );
        let mut tx = self.begin_write().await?;
        let claimed: Option<i64> = sqlx::query_scalar(sqlx::AssertSqlSafe(sql))
            .bind(worker)
            .bind(now + lease_ms)
            .bind(now)
            .fetch_optional(&mut *tx)
            .await?;
        // A job whose cancel was asked for and whose worker then died is cancelled, not rerun.
        sqlx::query(
            "UPDATE jobs SET status = 'cancelled', error = 'cancelled', finished_ms = $1 \
             WHERE status = 'running' AND lease_until_ms < $1 AND cancel_requested = 1",
        )
        .bind(now)
        .execute(&mut *tx)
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
        match claimed {
            Some(id) => Ok(Some(self.job(id).await?)),
            None => Ok(None),
        }
    }

    /// Renews a claimed job's lease and records its progress; returns whether a cancel was
    /// asked for. A job no longer held by `worker` is a conflict.
    pub async fn heartbeat_job(
        &self,
        id: i64,
        worker: &str,
        lease_ms: i64,
        progress: &serde_json::Value,
    ) -> Result<bool> {
        let cancel: Option<i64> = sqlx::query_scalar(
            "UPDATE jobs SET lease_until_ms = $1, progress_json = $2 WHERE id = $3 AND worker_id = $4 AND status = 'running' \
             RETURNING cancel_requested",
        )
        .bind(now_ms() + lease_ms)
        .bind(progress.to_string())
        .bind(id)
        .bind(worker)
        // Read to the end: the autocommit's failure surfaces ([`super::one`]).
        .fetch_all(self.write_pool())
        .await?
        .into_iter()
        .next();
        match cancel {
            None => Err(StoreError::Conflict(format!("job {id} is no longer held by {worker}"))),
            Some(flag) => Ok(flag != 0),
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
        .execute(self.write_pool())
        .await?;
        Ok(())
    }
}

/// Inserts a queued job inside `tx` (for rows made together with their job); returns its id.
pub(super) async fn insert_job(
    tx: &mut sqlx::Transaction<'static, sqlx::Any>,
    kind: &str,
    project_id: Option<i64>,
    payload: &serde_json::Value,
    max_attempts: i64,
) -> Result<i64> {
    sqlx::query_scalar(
        "INSERT INTO jobs (kind, project_id, payload_json, status, attempts, max_attempts, cancel_requested, created_ms, queued_ms) \
         VALUES ($1, $5, $2, 'queued', 0, $3, 0, $4, $4) RETURNING id",
    )
    .bind(kind)
    .bind(payload.to_string())
    .bind(max_attempts)
    .bind(now_ms())
    .bind(project_id)
    .fetch_one(&mut **tx)
    .await
    .map_err(|e| {
        if is_unique_violation(&e) {
            StoreError::Conflict(format!("a {kind} job is already queued for this project"))
        } else {
            e.into()
        }
    })
}
