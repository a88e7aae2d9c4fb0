//! The in-process job worker: claims jobs from the jobs table, runs them, renews their lease
//! while they run, and records the result. A job whose worker died (kill -9, power loss) is
//! claimed again once its lease runs out, so long work survives a restart.

use super::App;
use super::projects::PreparePayload;
use crate::store::{Job, JobStatus};
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::watch;

/// How long a claim lasts without a heartbeat.
pub const LEASE_MS: i64 = 10_000;

/// Runs jobs until `stop` turns true.
pub async fn run_worker(app: Arc<App>, worker_id: String, mut stop: watch::Receiver<bool>) {
    loop {
        if *stop.borrow() {
            return;
        }
        match app.store.claim_job(&worker_id, LEASE_MS).await {
            Ok(Some(job)) => run_one(&app, &worker_id, job).await,
            Ok(None) => {
                tokio::select! {
                    _ = tokio::time::sleep(Duration::from_millis(500)) => {}
                    _ = stop.changed() => {}
                }
            }
            Err(e) => {
                tracing::warn!("job worker: {e}");
                tokio::time::sleep(Duration::from_secs(2)).await;
            }
        }
    }
}

async fn run_one(app: &Arc<App>, worker_id: &str, job: Job) {
    tracing::info!(job = job.id, kind = %job.kind, attempt = job.attempts, "job started");
    let progress = Arc::new(std::sync::Mutex::new(serde_json::json!({"stage": "started"})));
    // Heartbeat: renew the lease and publish progress every few seconds while the job runs.
    let beat = {
        let (app, worker, progress, id) = (app.clone(), worker_id.to_string(), progress.clone(), job.id);
        tokio::spawn(async move {
            loop {
                tokio::time::sleep(Duration::from_millis(1000)).await;
                let p = progress.lock().expect("progress").clone();
                if let Err(e) = app.store.heartbeat_job(id, &worker, LEASE_MS, &p).await {
                    tracing::warn!(job = id, "heartbeat: {e}");
                }
            }
        })
    };
    let report = |stage: &str, fraction: f64| {
        *progress.lock().expect("progress") = serde_json::json!({"stage": stage, "fraction": fraction});
    };
    let result = match job.kind.as_str() {
        "prepare_project" => match serde_json::from_value::<PreparePayload>(job.payload.clone()) {
            Ok(p) => {
                let r = app.prepare_project(&p, &report).await;
                if r.is_err() {
                    let _ = app.store.set_project_status(p.project_id, "failed", None).await;
                }
                r.map_err(|e| e.to_string())
            }
            Err(e) => Err(format!("bad payload: {e}")),
        },
        other => Err(format!("unknown job kind {other:?}")),
    };
    beat.abort();
    let p = progress.lock().expect("progress").clone();
    let _ = app.store.heartbeat_job(job.id, worker_id, LEASE_MS, &p).await;
    let done = match &result {
        Ok(v) => app.store.finish_job(job.id, JobStatus::Done, Some(v), None).await,
        Err(e) => app.store.finish_job(job.id, JobStatus::Failed, None, Some(e)).await,
    };
    if let Err(e) = done {
        tracing::warn!(job = job.id, "recording the job's end: {e}");
    }
    match result {
        Ok(_) => tracing::info!(job = job.id, "job done"),
        Err(e) => tracing::warn!(job = job.id, "job failed: {e}"),
    }
}
