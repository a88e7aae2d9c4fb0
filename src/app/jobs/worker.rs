//! The worker loop: two slots claim jobs from the jobs table (one takes any job, the other
//! every job but training runs), run each with its heartbeat (lease renewal, progress, cancel),
//! and record its end; a job whose earlier attempt took the process down in its setup is
//! failed, not rerun.

use super::{JobCtx, JobError, JobPayload, LEASE_MS};
use crate::app::App;
use crate::store::{Job, JobStatus, StoreError};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tokio_util::sync::CancellationToken;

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
    pub(super) static SHORT_SLOT: bool;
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
                if let (Some(pid), true) = (ctx.job.project_id, ctx.job.kind == crate::store::TRAINING_KIND)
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
    // The database's flag too: a cancel asked for since the last heartbeat is a cancel, not a
    // shutdown (the job would go back to the queue and run again).
    let user_cancel =
        ctx.cancel.load(Ordering::Relaxed) || app.store.cancel_requested(job.id).await.unwrap_or(false);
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
            app.store.finish_job(job.id, JobStatus::Failed, None, Some(&crate::app::redact_paths(e))).await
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
            let upload = matches!(p.request.source, crate::app::projects::request::Source::Upload { .. });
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
                if let crate::app::projects::request::Source::Upload { path, .. } = &p.request.source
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
