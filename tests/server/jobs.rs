//! The job worker through the app: a job that crashed its process in setup, training turns
//! between projects.

use super::*;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_job_whose_process_died_in_its_setup_is_not_run_into_the_same_crash() {
    use preflab::store::JobStatus;
    let db = TestDb::sqlite();
    let (app, pid) = app_with_project(&db, 4, 1, |_| {}).await;
    label_all(&app, pid).await;
    // Died before it made progress (a run whose sizes abort the process, say): failed, named.
    let job = app.request_reward_version(pid, true, "test").await.unwrap();
    claim_and_die(&app, job.id, None).await;
    let j = work_until_ended(&app, job.id).await;
    assert_eq!((j.status, j.attempts), (JobStatus::Failed, 2), "{j:?}");
    let err = j.error.as_deref().unwrap();
    assert!(
        err.contains("the server stopped while running this job") && err.contains("not run again"),
        "{err}"
    );
    // A prepare that died reading its dataset: the project fails, it is not read again.
    let req = preflab::app::projects::CreateProject::generated("died", "pendulum", 1000, 1);
    let (p, job) = app.create_project(req.clone(), None).await.unwrap();
    claim_and_die(&app, job, Some(serde_json::json!({"stage": "dataset", "fraction": 0.0}))).await;
    let j = work_until_ended(&app, job).await;
    assert_eq!(j.status, JobStatus::Failed, "{j:?}");
    assert_eq!(app.store().project(p.id).await.unwrap().status, "failed");
    // One that died past its setup (it reported more done than at its start) is resumed.
    let (p, job) = app.create_project(req, None).await.unwrap();
    claim_and_die(&app, job, Some(serde_json::json!({"stage": "pairs", "fraction": 0.5, "advanced": true})))
        .await;
    let j = work_until_ended(&app, job).await;
    assert_eq!((j.status, j.attempts), (JobStatus::Done, 2), "{j:?}");
    assert_eq!(app.store().project(p.id).await.unwrap().status, "ready");
    // A job's own reports mark it: the first is where it starts, a larger one is progress.
    let job = app.request_reward_version(pid, true, "test").await.unwrap();
    let j = work_until_ended(&app, job.id).await;
    assert_eq!(j.status, JobStatus::Done, "{j:?}");
    assert_eq!(j.progress.as_ref().unwrap()["advanced"], true, "{j:?}");
}

/// Issue 23: one long run held back every other project's runs. Training runs of different
/// projects now take turns: past its turn a run checkpoints, queues again behind the waiting
/// one, and resumes when its turn comes back.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn training_runs_of_two_projects_take_turns() {
    use preflab::store::JobStatus;
    let db = TestDb::sqlite();
    let (first, a) = app_with_project(&db, 2, 1, |_| {}).await;
    let req = preflab::app::projects::CreateProject::generated("b", "point-maze-umaze", 3000, 2);
    let (p, _) = first.create_project(req.clone(), None).await.unwrap();
    first
        .prepare_project(&preflab::app::jobs::PreparePayload { project_id: p.id, request: req }, &|_, _| {})
        .await
        .unwrap();
    let mut cfg = preflab::app::AppConfig::new(db.dir.path());
    cfg.training_turn = std::time::Duration::from_millis(500);
    let app = Arc::new(App::new(first.store().clone(), cfg));
    let launch: preflab::app::runs::LaunchRun = serde_json::from_value(serde_json::json!({
        "algo": "dtr", "reward": "ground-truth", "steps": 1_000_000, "eval_every": 0, "checkpoint_every": 20,
        "config": {"embed_dim": 16, "n_layer": 1, "n_head": 2, "n_inner": 32, "context_len": 4, "batch_size": 8,
            "critic_hidden": 16, "critic_depth": 2}}))
    .unwrap();
    let ra = app.launch_run(a, &launch, None).await.unwrap();
    let rb = app.launch_run(p.id, &launch, None).await.unwrap();
    let (ja, jb) = (ra.job_id.unwrap(), rb.job_id.unwrap());
    let stop = tokio_util::sync::CancellationToken::new();
    let worker = tokio::spawn(preflab::app::jobs::run_worker(app.clone(), "w".into(), stop.clone()));
    let done = |j: &preflab::store::Job| j.progress.as_ref().and_then(|p| p["done"].as_u64()).unwrap_or(0);
    // Both runs train, one after the other, the first back after the second's turn.
    let t0 = std::time::Instant::now();
    let (mut a_gave_way, mut b_ran, mut a_back) = (false, false, false);
    while !(a_gave_way && b_ran && a_back) && t0.elapsed() < std::time::Duration::from_secs(120) {
        let (x, y) = (app.store().job(ja).await.unwrap(), app.store().job(jb).await.unwrap());
        a_gave_way |= b_ran || (x.status == JobStatus::Queued && done(&x) > 0);
        b_ran |= y.status == JobStatus::Running && done(&y) > 0;
        a_back |= b_ran && x.status == JobStatus::Running && y.status == JobStatus::Queued;
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    }
    stop.cancel();
    worker.await.unwrap();
    assert!(a_gave_way && b_ran && a_back, "turns: a gave way {a_gave_way}, b ran {b_ran}, a back {a_back}");
    let (x, y) = (app.store().job(ja).await.unwrap(), app.store().job(jb).await.unwrap());
    assert_eq!((x.attempts, y.attempts), (0, 0), "a turn given is not an attempt: {x:?} {y:?}");
    assert!(done(&x) > 20 && done(&y) > 0, "{x:?} {y:?}");
}
