//! Jobs: the typed payload of every long piece of work (prepare a project, train a reward
//! version, relabel, train a policy, evaluate, import labels) and the worker loop that claims
//! them from the jobs table, runs them, renews their lease and records the end. The same loop
//! runs inside `preflab serve` and as `preflab worker` processes.
//!
//! Crash safety: a claim is a lease renewed every second; a worker that dies (kill -9, power
//! loss) stops renewing, and once the lease runs out another claim takes the job up again
//! (a policy run continues from its last checkpoint). Cancel: the heartbeat reads the job's
//! `cancel_requested` flag and raises the job's cancel check, which the learning core reads
//! every step. Shutdown: the process's root token stops the job at its next step, the run
//! checkpoints, and the job is handed back to the queue (its claim not counted).
//!
//! CPU: the learning core runs on a blocking thread inside a rayon pool of all cores but one
//! ([`App::compute`]) whose threads run at the lowest priority ([`lower_priority`]), so the
//! async runtime keeps a core for annotators, and wins any core it needs, while a DTR run
//! trains in the same process.

mod kinds;
mod worker;

pub use kinds::{
    EvaluatePayload, ImportLabelsPayload, JobPayload, PreparePayload, RelabelPayload, TrainPolicyPayload,
    TrainRewardPayload,
};
use worker::SHORT_SLOT;
pub use worker::run_worker;

use super::{App, AppError, AppResult};
use crate::store::{Job, StoreError};
use serde::Serialize;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use tokio_util::sync::CancellationToken;

/// How long a claim lasts without a heartbeat.
pub const LEASE_MS: i64 = 10_000;

/// Claims a job gets before it is failed (a crash costs one).
pub const MAX_ATTEMPTS: i64 = 3;

/// Why a job ended without a result.
#[derive(Debug, thiserror::Error)]
pub enum JobError {
    /// Its cancel check turned true (a cancel request or the process shutting down).
    #[error("cancelled")]
    Cancelled,
    /// It failed; the message is shown on the page.
    #[error("{0}")]
    Failed(String),
}

impl From<AppError> for JobError {
    fn from(e: AppError) -> Self {
        JobError::Failed(e.to_string())
    }
}

impl From<crate::learn::Error> for JobError {
    fn from(e: crate::learn::Error) -> Self {
        match e {
            crate::learn::Error::Cancelled => JobError::Cancelled,
            other => JobError::Failed(other.to_string()),
        }
    }
}

impl From<StoreError> for JobError {
    fn from(e: StoreError) -> Self {
        JobError::Failed(e.to_string())
    }
}

/// Where a queued job stands in its slot's queue.
#[derive(Debug, Clone, Serialize)]
pub struct QueuePlace {
    /// Jobs that run before it (the running one included).
    pub ahead: usize,
    /// Seconds until the job running in its slot expects to end, where it says.
    pub running_eta_s: Option<f64>,
}

/// What a running job gets: its row, a place for its latest progress (the heartbeat writes
/// it to the row), and its cancel check.
#[derive(Clone)]
pub struct JobCtx {
    /// The job.
    pub job: Job,
    progress: Arc<Mutex<serde_json::Value>>,
    /// The amount (`done`, else `fraction`) of this attempt's first report.
    first_amount: Arc<Mutex<Option<f64>>>,
    /// Wakes the heartbeat when the attempt first advances, so that the row says so at once.
    advanced: Arc<tokio::sync::Notify>,
    cancel: Arc<AtomicBool>,
    /// Set when a training run gives its turn to another project's (it stops at its next
    /// step, checkpointed, and queues again behind it).
    yielded: Arc<AtomicBool>,
    shutdown: CancellationToken,
}

impl JobCtx {
    /// Replaces the job's progress (`{"stage": .., "done": .., "total": .., ...}`). Once an
    /// attempt reports more done (`done`, else `fraction`) than in its first report, the
    /// progress says `"advanced": true`: the attempt got past its setup, which decides whether
    /// a crash of this attempt is run again (`earlier_attempt_crashed_in_setup`).
    pub fn report(&self, mut progress: serde_json::Value) {
        let amount = progress.get("done").or_else(|| progress.get("fraction")).and_then(|v| v.as_f64());
        if let Some(a) = amount {
            let mut first = self.first_amount.lock().expect("progress lock");
            match *first {
                None => *first = Some(a),
                Some(f) if a > f => progress["advanced"] = true.into(),
                Some(_) => {}
            }
        }
        let mut current = self.progress.lock().expect("progress lock");
        // Once past its setup, always past it: a later stage counts from 0 again.
        if current["advanced"] == true && progress.is_object() {
            progress["advanced"] = true.into();
        }
        let first_advance = progress["advanced"] == true && current["advanced"] != true;
        *current = progress;
        drop(current);
        if first_advance {
            self.advanced.notify_one();
        }
    }

    /// True once the job should stop: a cancel was asked for or the process is shutting down.
    pub fn is_cancelled(&self) -> bool {
        self.cancel.load(Ordering::Relaxed)
            || self.shutdown.is_cancelled()
            || self.yielded.load(Ordering::Relaxed)
    }

    /// True when the stop is a shutdown (the job goes back to the queue), not a cancel.
    pub fn is_shutting_down(&self) -> bool {
        self.shutdown.is_cancelled() && !self.cancel.load(Ordering::Relaxed)
    }
}

impl App {
    /// Queues `payload` as a job of its project.
    pub async fn enqueue(&self, payload: &JobPayload, project_id: Option<i64>) -> AppResult<Job> {
        let j = payload.new_job();
        Ok(self.store.enqueue_job(j.kind, project_id, &j.payload, j.max_attempts).await?)
    }

    /// One job.
    pub async fn job(&self, id: i64) -> AppResult<Job> {
        Ok(self.store.job(id).await?)
    }

    /// Where a queued job stands: how many jobs run before it in its slot, and when the one
    /// running there expects to end (its `eta_s`; a training run reports one). `None` for a
    /// job that is not queued.
    pub async fn queue_place(&self, id: i64) -> AppResult<Option<QueuePlace>> {
        let job = self.store.job(id).await?;
        if job.status != crate::store::JobStatus::Queued {
            return Ok(None);
        }
        let ahead = self.store.jobs_ahead(id).await?;
        let running_eta_s = ahead
            .iter()
            .find(|j| j.status == crate::store::JobStatus::Running)
            .and_then(|j| j.progress.as_ref()?.get("eta_s")?.as_f64());
        Ok(Some(QueuePlace { ahead: ahead.len(), running_eta_s }))
    }

    /// A project's newest jobs.
    pub async fn project_jobs(&self, project_id: i64) -> AppResult<Vec<Job>> {
        self.store.project(project_id).await?;
        Ok(self.store.project_jobs(project_id, 50).await?)
    }

    /// Asks a job to stop (a queued one is cancelled at once).
    pub async fn cancel_job(&self, id: i64) -> AppResult<Job> {
        Ok(self.store.request_cancel(id).await?)
    }

    /// Runs `f` on a blocking thread inside the compute pool (all cores but one), so the
    /// learning core's rayon work never takes the runtime's last core.
    pub async fn compute<T: Send + 'static>(&self, f: impl FnOnce() -> T + Send + 'static) -> AppResult<T> {
        // The short-jobs slot has its own thread, so that it never waits on a training run.
        let short = SHORT_SLOT.try_with(|s| *s).unwrap_or(false);
        let pool = if short { self.short_pool.clone() } else { self.compute_pool.clone() };
        tokio::task::spawn_blocking(move || pool.install(f))
            .await
            .map_err(|e| AppError::Internal(format!("a job thread failed: {e}")))
    }
}

/// Gives the calling thread the lowest CPU priority (Linux: nice 19, for this thread only;
/// threads it starts inherit it). The compute threads call it once as they start, so that
/// when requests and training want the same core the scheduler gives it to the requests, and
/// training still has every idle cycle. (Raising a priority back needs privileges, so it is
/// only ever done on threads made for the learning core.)
pub fn lower_priority() {
    #[cfg(target_os = "linux")]
    // SAFETY: gettid and setpriority take plain integers and touch no memory of ours.
    unsafe {
        let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
        libc::setpriority(libc::PRIO_PROCESS, tid, 19);
    }
}
