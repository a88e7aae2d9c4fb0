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

use super::projects::PreparePayload;
use super::{App, AppError, AppResult};
use crate::store::{Job, JobStatus, StoreError};
use serde::{Deserialize, Serialize};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tokio_util::sync::CancellationToken;

/// How long a claim lasts without a heartbeat.
pub const LEASE_MS: i64 = 10_000;

/// Claims a job gets before it is failed (a crash costs one).
pub const MAX_ATTEMPTS: i64 = 3;

/// What a job does, with its input: the jobs table's `payload_json` (tagged by `kind`, which
/// is also the table's `kind` column).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum JobPayload {
    /// Write and hash the dataset, build the first pairs.
    PrepareProject(Box<PreparePayload>),
    /// Train a new reward version from the project's labels.
    TrainReward(TrainRewardPayload),
    /// Relabel the project's dataset with a reward version.
    Relabel(RelabelPayload),
    /// Train (or resume) a policy run.
    TrainPolicy(TrainPolicyPayload),
    /// Evaluate a run's policy, writing MCAP rollouts.
    Evaluate(EvaluatePayload),
    /// Import a researcher's label file in batches.
    ImportLabels(super::imports::ImportLabelsPayload),
}

/// Input of a reward training job.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrainRewardPayload {
    /// The project.
    pub project_id: i64,
    /// Fresh weights instead of fine-tuning the newest version.
    #[serde(default)]
    pub from_scratch: bool,
    /// What started it: `button`, `api`, or `every N labels`.
    #[serde(default)]
    pub trigger: String,
}

/// Input of a relabel job.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RelabelPayload {
    /// The project.
    pub project_id: i64,
    /// The reward version.
    pub reward_version_id: i64,
    /// `ensemble` (Eq. 10), `none`, `mean-then-normalize` or `min-max`.
    pub normalization: crate::learn::relabel::Normalization,
}

/// Input of a policy run job.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrainPolicyPayload {
    /// The project.
    pub project_id: i64,
    /// The run (its row holds the spec).
    pub run_id: i64,
}

/// Input of an evaluation job.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EvaluatePayload {
    /// The project.
    pub project_id: i64,
    /// The evaluation (its row holds the run, episodes and seed).
    pub evaluation_id: i64,
}

impl JobPayload {
    /// The `kind` column.
    pub fn kind(&self) -> &'static str {
        match self {
            JobPayload::PrepareProject(_) => "prepare_project",
            JobPayload::TrainReward(_) => "train_reward",
            JobPayload::Relabel(_) => "relabel",
            JobPayload::TrainPolicy(_) => "train_policy",
            JobPayload::Evaluate(_) => "evaluate",
            JobPayload::ImportLabels(_) => "import_labels",
        }
    }

    /// The payload of a stored job. Rows written before payloads were tagged carry the kind
    /// only in their `kind` column.
    pub fn of(job: &Job) -> Result<JobPayload, String> {
        let mut v = job.payload.clone();
        if let Some(obj) = v.as_object_mut() {
            obj.entry("kind").or_insert_with(|| job.kind.clone().into());
        }
        serde_json::from_value(v).map_err(|e| format!("job {} ({}): bad payload: {e}", job.id, job.kind))
    }
}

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
        let v = serde_json::to_value(payload).map_err(|e| AppError::Internal(e.to_string()))?;
        Ok(self.store.enqueue_job(payload.kind(), project_id, &v, MAX_ATTEMPTS).await?)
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

/// Runs jobs until `shutdown` is cancelled. A job running then is stopped at its next step
/// (a run checkpoints) and handed back to the queue.
pub async fn run_worker(app: Arc<App>, worker_id: String, shutdown: CancellationToken) {
    // Two slots: one takes any job, the other every job but training runs, so that a long
    // run (hours) holds back no other project's preparation, label import, reward training,
    // relabeling or evaluation. Training runs of different projects take turns
    // (`AppConfig::training_turn`); within a project they wait, oldest first.
    let short = tokio::spawn(
        SHORT_SLOT.scope(true, run_slot(app.clone(), format!("{worker_id}-short"), shutdown.clone(), true)),
    );
    run_slot(app, worker_id, shutdown, false).await;
    let _ = short.await;
}

tokio::task_local! {
    /// Set in the short-jobs slot: its computations run on their own thread.
    static SHORT_SLOT: bool;
}

async fn run_slot(app: Arc<App>, worker_id: String, shutdown: CancellationToken, short_only: bool) {
    loop {
        if shutdown.is_cancelled() {
            return;
        }
        match app.store.claim_job_of(&worker_id, LEASE_MS, short_only).await {
            Ok(Some(job)) => run_one(&app, &worker_id, job, &shutdown).await,
            Ok(None) => {
                tokio::select! {
                    _ = tokio::time::sleep(Duration::from_millis(500)) => {}
                    _ = shutdown.cancelled() => {}
                }
            }
            Err(e) => {
                tracing::warn!("job worker: {e}");
                tokio::time::sleep(Duration::from_secs(2)).await;
            }
        }
    }
}

/// Whether the attempt before this one ended with the process (a crash, kill -9, the OS's OOM
/// killer: a shutdown hands a job back uncounted) before it got past its setup. Such a job is
/// not run again: what killed the process was most likely the job itself (its sizes, its
/// file), and running it again would take the server down again.
fn earlier_attempt_crashed_in_setup(job: &Job) -> bool {
    job.attempts > 1 && !job.progress.as_ref().is_some_and(|p| p["advanced"] == true)
}

async fn run_one(app: &Arc<App>, worker_id: &str, job: Job, shutdown: &CancellationToken) {
    tracing::info!(job = job.id, kind = %job.kind, attempt = job.attempts, "job started");
    let crashed_in_setup = earlier_attempt_crashed_in_setup(&job);
    let started = serde_json::json!({"stage": "started", "attempt": job.attempts});
    // Recorded before any work, so that the next claim reads this attempt's progress, not an
    // earlier one's.
    if let Err(e) = app.store.heartbeat_job(job.id, worker_id, LEASE_MS, &started).await {
        tracing::warn!(job = job.id, "recording the job's start: {e}");
        return;
    }
    let ctx = JobCtx {
        job: job.clone(),
        progress: Arc::new(Mutex::new(started)),
        first_amount: Arc::new(Mutex::new(None)),
        advanced: Arc::new(tokio::sync::Notify::new()),
        cancel: Arc::new(AtomicBool::new(job.cancel_requested)),
        yielded: Arc::new(AtomicBool::new(false)),
        shutdown: shutdown.clone(),
    };
    // Heartbeat: renew the lease, publish progress, read the cancel flag, every second. The
    // guard stops it however this function ends.
    let beat = CancellationToken::new();
    let stop_beat = beat.clone().drop_guard();
    {
        let (app, worker, ctx) = (app.clone(), worker_id.to_string(), ctx.clone());
        let started = std::time::Instant::now();
        let turn = app.config.training_turn;
        tokio::spawn(async move {
            let mut beats = 0u64;
            loop {
                tokio::select! {
                    _ = tokio::time::sleep(Duration::from_millis(1000)) => {}
                    _ = ctx.advanced.notified() => {}
                    _ = beat.cancelled() => return,
                }
                let p = ctx.progress.lock().expect("progress lock").clone();
                match app.store.heartbeat_job(ctx.job.id, &worker, LEASE_MS, &p).await {
                    Ok(true) => ctx.cancel.store(true, Ordering::Relaxed),
                    Ok(false) => {}
                    // Another worker holds it now (this one stalled past its lease): stop.
                    Err(StoreError::Conflict(m)) => {
                        tracing::warn!(job = ctx.job.id, "{m}; stopping");
                        ctx.cancel.store(true, Ordering::Relaxed);
                    }
                    Err(e) => tracing::warn!(job = ctx.job.id, "heartbeat: {e}"),
                }
                // Turns: a training run that has had its turn gives the slot to another
                // project's waiting run (checked every 5 beats).
                beats += 1;
                if let (Some(pid), true) = (ctx.job.project_id, ctx.job.kind == "train_policy")
                    && beats.is_multiple_of(5)
                    && started.elapsed() >= turn
                    && !ctx.yielded.load(Ordering::Relaxed)
                    && app.store.other_project_run_waits(pid).await.unwrap_or(false)
                {
                    tracing::info!(job = ctx.job.id, "another project's run waits: giving the turn");
                    ctx.yielded.store(true, Ordering::Relaxed);
                }
            }
        });
    }
    let result = match JobPayload::of(&job) {
        Ok(payload) => run_payload(app, &ctx, payload, crashed_in_setup).await,
        Err(e) => Err(JobError::Failed(e)),
    };
    drop(stop_beat);
    let p = ctx.progress.lock().expect("progress lock").clone();
    let _ = app.store.heartbeat_job(job.id, worker_id, LEASE_MS, &p).await;
    let user_cancel = ctx.cancel.load(Ordering::Relaxed);
    let recorded = match &result {
        Ok(v) => app.store.finish_job(job.id, JobStatus::Done, Some(v), None).await,
        Err(JobError::Cancelled)
            if !user_cancel && ctx.yielded.load(Ordering::Relaxed) && !shutdown.is_cancelled() =>
        {
            tracing::info!(job = job.id, "turn given: the run queues again behind the waiting one");
            app.store.yield_job(job.id, worker_id).await
        }
        Err(JobError::Cancelled) if !user_cancel => {
            tracing::info!(job = job.id, "shutting down: the job goes back to the queue");
            app.store.release_job(job.id, worker_id).await
        }
        Err(JobError::Cancelled) => {
            let at = p.get("done").map(|d| format!(" at step {d}")).unwrap_or_default();
            app.store.finish_job(job.id, JobStatus::Cancelled, None, Some(&format!("cancelled{at}"))).await
        }
        Err(JobError::Failed(e)) => {
            app.store.finish_job(job.id, JobStatus::Failed, None, Some(&super::redact_paths(e))).await
        }
    };
    if let Err(e) = recorded {
        tracing::warn!(job = job.id, "recording the job's end: {e}");
    }
    match result {
        Ok(_) => tracing::info!(job = job.id, "job done"),
        Err(e) => tracing::warn!(job = job.id, "job ended: {e}"),
    }
}

async fn run_payload(
    app: &Arc<App>,
    ctx: &JobCtx,
    payload: JobPayload,
    crashed_in_setup: bool,
) -> Result<serde_json::Value, JobError> {
    let crashed = || {
        format!(
            "the server stopped while running this job (attempt {} of it ended with the process \
             before the job made progress); it is not run again into the same crash: check its \
             settings (a run's network, batch and context sizes; the file it reads) and start it again",
            ctx.job.attempts - 1
        )
    };
    if crashed_in_setup && !matches!(payload, JobPayload::PrepareProject(_)) {
        return Err(JobError::Failed(crashed()));
    }
    match payload {
        JobPayload::PrepareProject(p) => {
            let report = |stage: &str, fraction: f64| {
                ctx.report(serde_json::json!({"stage": stage, "fraction": fraction}))
            };
            // The claim counted this attempt before any byte was read. An uploaded file whose
            // earlier attempt never ended (the process died: a crash, the OS's OOM killer) is
            // not read again into the same crash; a shutdown hands the job back uncounted.
            let upload = matches!(p.request.source, super::projects::Source::Upload { .. });
            let r = if upload && ctx.job.attempts > 1 {
                Err(super::AppError::Invalid(format!(
                    "the server stopped while reading this file (attempt {} of this job); it is not \
                     read again: check the file, or upload a fixed one",
                    ctx.job.attempts - 1
                )))
            } else if crashed_in_setup {
                Err(super::AppError::Invalid(crashed()))
            } else {
                app.prepare_project_until(&p, &report, &|| ctx.is_cancelled()).await
            };
            if r.is_err() && ctx.is_shutting_down() {
                // Stopped by a shutdown, not refused: the job goes back to the queue as it is.
                return Err(JobError::Cancelled);
            }
            if r.is_err() {
                let _ = app.store.set_project_status(p.project_id, "failed", None).await;
                // A refused upload is not kept: nothing refers to it.
                if let super::projects::Source::Upload { path, .. } = &p.request.source
                    && let Ok(file) = app.data_path(path)
                {
                    let _ = tokio::fs::remove_file(file).await;
                }
                if ctx.is_cancelled() {
                    return Err(JobError::Cancelled);
                }
            }
            Ok(r?)
        }
        JobPayload::TrainReward(p) => app.train_reward_job(ctx, &p).await,
        JobPayload::Relabel(p) => app.relabel_job(ctx, &p).await,
        JobPayload::TrainPolicy(p) => app.train_policy_job(ctx, &p).await,
        JobPayload::Evaluate(p) => app.evaluate_job(ctx, &p).await,
        JobPayload::ImportLabels(p) => app.import_labels_job(ctx, &p).await,
    }
}
