//! Labels through the HTTP layer: a removed member, exports with the side shown, the pair cap of
//! "label here", label imports.

use super::*;

#[tokio::test]
async fn a_member_removed_from_a_project_labels_nothing_more_and_gives_back_their_pairs() {
    let db = TestDb::sqlite();
    let (app, pid) = app_with_project(&db, 4, 1, |_| {}).await;
    let ed = app.store().create_user("ed", Role::Researcher, None).await.unwrap();
    app.store().set_member(pid, ed.id, Some(MemberRole::Editor)).await.unwrap();
    let first = app.next_pair(&ed, pid, &[]).await.unwrap().pair.unwrap();
    let second = app.next_pair(&ed, pid, &[first.pair_id]).await.unwrap().pair.unwrap();
    let submit = |pair_id: i64, key: &str| preflab::app::work::SubmitRequest {
        pair_id,
        choice: preflab::store::Choice::Left,
        skip_reason: None,
        response_ms: 900,
        idempotency_key: key.into(),
    };
    let done = app.submit(&ed, &submit(first.pair_id, "k1")).await.unwrap();
    app.store().set_member(pid, ed.id, None).await.unwrap();
    // The pair leased before the removal is not theirs to label any more, nor the label to undo.
    let c = session(&app, &ed).await;
    let body = serde_json::json!({"pair_id": second.pair_id, "choice": "left", "response_ms": 900,
        "idempotency_key": "k2"});
    let (status, text) =
        send(&app, request(&Method::POST, "/api/v1/labels", Some(&c), &body.to_string())).await;
    assert_eq!(status, StatusCode::FORBIDDEN, "{text}");
    assert!(text.contains("not a member of project"), "{text}");
    let (status, text) =
        send(&app, request(&Method::POST, &format!("/api/v1/labels/{}/undo", done.label_id), Some(&c), "{}"))
            .await;
    assert_eq!(status, StatusCode::FORBIDDEN, "{text}");
    let labels = app.store().labels(pid).await.unwrap();
    assert_eq!(labels.iter().filter(|l| l.annotator_id == ed.id).count(), 1, "only the label made before");
    // Made a viewer: no labeling either. The pairs they held went back: another member gets
    // both of them at once.
    app.store().set_member(pid, ed.id, Some(MemberRole::Viewer)).await.unwrap();
    assert!(matches!(
        app.submit(&ed, &submit(second.pair_id, "k3")).await,
        Err(preflab::app::AppError::Forbidden(_))
    ));
    let olga = owner(&app, pid, "olga").await;
    let mut got = Vec::new();
    while let Some(p) = app.next_pair(&olga, pid, &got).await.unwrap().pair {
        got.push(p.pair_id);
    }
    assert!(got.contains(&second.pair_id), "the removed member's lease was kept: {got:?}");
}

#[tokio::test]
async fn exports_hold_the_labels_with_their_shown_order() {
    let db = TestDb::sqlite();
    let (app, pid) = app_with_project(&db, 4, 1, |_| {}).await;
    let r = owner(&app, pid, "rita").await;
    let w = annotator(&app, pid, "a").await;
    let mut stored = Vec::new();
    while let Some(p) = app.next_pair(&w, pid, &[]).await.unwrap().pair {
        // One skip whose reason a spreadsheet would run as a formula.
        let skip = stored.is_empty();
        let req = preflab::app::work::SubmitRequest {
            pair_id: p.pair_id,
            choice: if skip { preflab::store::Choice::Skip } else { preflab::store::Choice::Right },
            skip_reason: skip.then(|| r#"=HYPERLINK("http://evil.example","x")"#.to_string()),
            response_ms: 1000,
            idempotency_key: format!("k{}", p.pair_id),
        };
        stored.push(app.submit(&w, &req).await.unwrap());
    }
    let cr = session(&app, &r).await;
    let (s, jsonl) =
        send(&app, request(&Method::GET, &format!("/projects/{pid}/export/labels.jsonl"), Some(&cr), ""))
            .await;
    assert_eq!(s, StatusCode::OK);
    let lines: Vec<serde_json::Value> = jsonl.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(lines.len(), 4);
    for l in lines.iter().filter(|l| l.get("skip").is_none_or(|s| s.is_null())) {
        // "right" is b when a is on the left, a when b is.
        let want = if l["shown"] == "a_left" { 1.0 } else { 0.0 };
        assert_eq!(l["y"].as_f64().unwrap(), want, "{l}");
        assert_eq!(l["response_ms"], 1000);
    }
    let dir = tempfile::tempdir().unwrap();
    let labels = dir.path().join("labels.jsonl");
    std::fs::write(&labels, &jsonl).unwrap();
    let back = preflab::data::labels::read_jsonl(&labels).unwrap();
    assert_eq!(back.len(), 4, "the export is preflab's own label file");
    let (s, csv) =
        send(&app, request(&Method::GET, &format!("/projects/{pid}/export/labels.csv"), Some(&cr), "")).await;
    assert_eq!(s, StatusCode::OK);
    assert_eq!(csv.lines().count(), 5);
    assert!(!csv.contains(",=HYPERLINK") && !csv.contains(",\"=HYPERLINK"), "a formula cell: {csv}");
    assert!(csv.contains(r#""'=HYPERLINK(""http://evil.example"",""x"")""#), "{csv}");
    // A project that does not exist has no export (not an empty 200), and the page says so.
    for part in ["labels.jsonl", "labels.csv", "uni-rlhf/human_label"] {
        let (s, body) =
            send(&app, request(&Method::GET, &format!("/projects/999/export/{part}"), Some(&cr), "")).await;
        assert_eq!(s, StatusCode::NOT_FOUND, "{part}");
        assert!(!body.starts_with('{'), "a page, not JSON: {body}");
    }
    let (s, _) = send(
        &app,
        request(&Method::GET, &format!("/projects/{pid}/export/uni-rlhf/human_label"), Some(&cr), ""),
    )
    .await;
    assert_eq!(s, StatusCode::OK);
}

/// Issue 25: annotators have names. The dashboard, both exports and the annotator's own
/// header say who someone is by their crowd worker id and invite (they said ids, `u2` and a
/// generated `i1-…`).
#[tokio::test]
async fn annotators_are_named_by_worker_id_and_invite_everywhere() {
    let db = TestDb::sqlite();
    let (app, pid) = app_with_project(&db, 4, 1, |_| {}).await;
    let r = owner(&app, pid, "rita").await;
    let token = preflab::app::random_token();
    app.store().create_invite(pid, "Prolific batch 1", &token_hash(&token), 10).await.unwrap();
    let w = app.store().join_invite(&token_hash(&token), Some("5f3a9c0prolific")).await.unwrap().unwrap();
    let p = app.next_pair(&w, pid, &[]).await.unwrap().pair.unwrap();
    let req = preflab::app::work::SubmitRequest {
        pair_id: p.pair_id,
        choice: preflab::store::Choice::Left,
        skip_reason: None,
        response_ms: 900,
        idempotency_key: "k".into(),
    };
    app.submit(&w, &req).await.unwrap();
    let cr = session(&app, &r).await;
    let (_, page) = send(&app, request(&Method::GET, &format!("/projects/{pid}"), Some(&cr), "")).await;
    assert!(page.contains("<td>5f3a9c0prolific (Prolific batch 1)</td>"), "the dashboard names them");
    let (_, jsonl) =
        send(&app, request(&Method::GET, &format!("/projects/{pid}/export/labels.jsonl"), Some(&cr), ""))
            .await;
    let l: serde_json::Value = serde_json::from_str(jsonl.lines().next().unwrap()).unwrap();
    assert_eq!(l["annotator_external_id"], "5f3a9c0prolific", "{l}");
    assert_eq!(l["annotator_invite"], "Prolific batch 1", "{l}");
    let (_, csv) =
        send(&app, request(&Method::GET, &format!("/projects/{pid}/export/labels.csv"), Some(&cr), "")).await;
    let mut lines = csv.lines();
    assert!(lines.next().unwrap().contains("annotator,annotator_external_id,annotator_invite,"), "{csv}");
    assert!(lines.next().unwrap().contains(",5f3a9c0prolific,Prolific batch 1,"), "{csv}");
    let cw = session(&app, &w).await;
    let (_, own) =
        send(&app, request(&Method::GET, &format!("/projects/{pid}/annotate"), Some(&cw), "")).await;
    assert!(own.contains("5f3a9c0prolific (annotator)"), "the annotator's header shows their worker id");
    assert!(!own.contains(&w.name), "not the generated name {}", w.name);
}

/// Issue 25: a version that took in several retraining thresholds says so (labels 61-158
/// became one version with no notice).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_version_that_merged_thresholds_says_so() {
    let db = TestDb::sqlite();
    let (app, pid) = app_with_project(&db, 12, 1, |r| r.retrain_every = 5).await;
    // The 5th label queues a retraining; nobody works it until all 12 are in.
    label_all(&app, pid).await;
    let jobs = app.project_jobs(pid).await.unwrap();
    let queued: Vec<_> =
        jobs.iter().filter(|j| j.kind == preflab::app::jobs::JobPayload::TRAIN_REWARD).collect();
    assert_eq!(queued.len(), 1, "one automatic retraining waits: {jobs:?}");
    work_until_ended(&app, queued[0].id).await;
    let r = owner(&app, pid, "rita").await;
    let c = session(&app, &r).await;
    let (_, page) = send(&app, request(&Method::GET, &format!("/projects/{pid}"), Some(&c), "")).await;
    assert!(
        page.contains("labels 1–12: 2 thresholds of every 5 merged into one version"),
        "{}",
        &page[page.find("reward-versions").unwrap_or(0)..][..2000.min(page.len())]
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn label_here_holds_the_projects_pair_cap() {
    let db = TestDb::sqlite();
    let (app, pid) = app_with_project(&db, 4, 1, |_| {}).await;
    label_all(&app, pid).await;
    let job = app.request_reward_version(pid, true, "test").await.unwrap();
    let j = work_until_ended(&app, job.id).await;
    let v = j.result.unwrap()["reward_version_id"].as_i64().unwrap();
    // At the cap (the fixture's cap is its pair count): refused, naming it.
    let err = app.label_here(v, 5, 7).await.unwrap_err();
    assert!(matches!(err, preflab::app::AppError::Conflict(_)), "{err:?}");
    assert!(err.to_string().contains("the most it may (4)"), "{err}");
    // Two below it: two of the seven asked for, then refused again.
    let mut cfg = preflab::app::AppConfig::new(db.dir.path());
    cfg.max_query_pairs = 6;
    let roomier = App::new(app.store().clone(), cfg);
    let (added, _) = roomier.label_here(v, 5, 7).await.unwrap();
    assert_eq!(added, 2);
    assert_eq!(app.store().query_pair_count(pid).await.unwrap(), 6);
    assert!(matches!(roomier.label_here(v, 5, 7).await, Err(preflab::app::AppError::Conflict(_))));
}

#[tokio::test]
async fn a_label_import_is_a_job_counted_once_all_or_nothing_and_its_pairs_go_to_no_annotator() {
    let db = TestDb::sqlite();
    let (app, pid) = app_with_project(&db, 40, 1, |_| {}).await;
    let rita = owner(&app, pid, "rita").await;
    let cr = session(&app, &rita).await;
    let pairs = app.store().pairs(pid).await.unwrap();
    // 30 copies of 40 pairs: 1200 labels, three batches.
    let body = label_file(&pairs, 30, "");
    let import = |body: String| {
        request(
            &Method::POST,
            &format!("/api/v1/projects/{pid}/labels/import?name=crowd.jsonl"),
            Some(&cr),
            &body,
        )
    };
    let (s, text) = send(&app, import(body.clone())).await;
    assert_eq!(s, StatusCode::ACCEPTED, "{text}");
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    assert_eq!(v["import"]["state"], "queued");
    assert_eq!(v["import"]["file_name"], "crowd.jsonl");
    assert!(v["import"].get("path").is_none(), "no server path in the answer: {v}");
    let job_id = v["job"]["id"].as_i64().unwrap();
    assert_eq!(app.store().labels(pid).await.unwrap().len(), 0, "nothing counts before the job");
    // The same file again, while the first is queued: refused, naming the first.
    let (s, text) = send(&app, import(body.clone())).await;
    assert_eq!(s, StatusCode::CONFLICT, "{text}");
    assert!(text.contains("imported into this project already") && text.contains("crowd.jsonl"), "{text}");

    let job = run_jobs_until(&app, |j| j.finished_ms.is_some(), job_id).await;
    assert_eq!(job.status, preflab::store::JobStatus::Done, "{job:?}");
    assert_eq!(job.result.as_ref().unwrap()["labels"], 1200);
    assert_eq!(job.progress.as_ref().unwrap()["done"], 1200, "{:?}", job.progress);
    assert_eq!(app.store().labels(pid).await.unwrap().len(), 1200);
    assert_eq!(app.store().crowd_label_count(pid).await.unwrap(), 1200);
    let imports = app.label_imports(pid).await.unwrap();
    assert_eq!(
        (imports[0].state.as_str(), imports[0].imported, imports[0].total),
        ("done", 1200, Some(1200))
    );
    assert!(!app.config().data_dir.join(&imports[0].path).exists(), "the stored file goes once read");
    // Imported twice: still 1200.
    let (s, text) = send(&app, import(body.clone())).await;
    assert_eq!(s, StatusCode::CONFLICT, "{text}");
    assert!(text.contains("1200 labels"), "{text}");
    assert_eq!(app.store().labels(pid).await.unwrap().len(), 1200);

    // A file whose last line is wrong stores nothing, and says which line.
    let bad = label_file(
        &pairs,
        20,
        "{\"a\": {\"start\": 0, \"len\": 5}, \"b\": {\"start\": 9, \"len\": 5}, \"y\": 2}\n",
    );
    let (s, text) = send(&app, import(bad)).await;
    assert_eq!(s, StatusCode::ACCEPTED, "{text}");
    let job_id = serde_json::from_str::<serde_json::Value>(&text).unwrap()["job"]["id"].as_i64().unwrap();
    let job = run_jobs_until(&app, |j| j.finished_ms.is_some(), job_id).await;
    assert_eq!(job.status, preflab::store::JobStatus::Failed);
    let err = job.error.unwrap();
    assert!(err.contains("line 801") && err.contains("outside [0, 1]"), "{err}");
    assert!(!err.contains(&app.config().data_dir.display().to_string()), "no server path: {err}");
    assert_eq!(app.store().labels(pid).await.unwrap().len(), 1200, "all or nothing");
    assert_eq!(app.store().pairs(pid).await.unwrap().len(), 40 + 1200, "the failed import's pairs are gone");

    // The project's own pairs go to annotators; the imported ones (already labeled) do not.
    let w = annotator(&app, pid, "w").await;
    let own: std::collections::HashSet<i64> = pairs.iter().map(|p| p.id).collect();
    let mut served = 0;
    while let Some(p) = app.next_pair(&w, pid, &[]).await.unwrap().pair {
        assert!(own.contains(&p.pair_id), "pair {} is an imported one", p.pair_id);
        let submit = preflab::store::Submit {
            pair_id: p.pair_id,
            annotator_id: w.id,
            choice: preflab::store::Choice::Left,
            skip_reason: None,
            response_ms: 1,
            idempotency_key: format!("k{served}"),
        };
        app.store().submit_label(&submit).await.unwrap();
        served += 1;
        assert!(served <= 40);
    }
    assert_eq!(served, 40);
    // The page lists the imports.
    let (s, page) = send(&app, request(&Method::GET, &format!("/projects/{pid}"), Some(&cr), "")).await;
    assert_eq!(s, StatusCode::OK);
    assert!(
        page.contains("crowd.jsonl") && page.contains("1200 / 1200") && page.contains("line 801"),
        "{page}"
    );
}

/// Issue 25: a held-out accuracy on a handful of pairs was shown to three decimals. The
/// project page says how many pairs it rests on and its 95% interval.
#[tokio::test]
async fn a_held_out_accuracy_says_how_many_pairs_and_its_interval() {
    let db = TestDb::sqlite();
    let (app, pid) = app_with_project(&db, 4, 1, |_| {}).await;
    let r = owner(&app, pid, "rita").await;
    let cr = session(&app, &r).await;
    app.store()
        .add_reward_version(&preflab::store::NewRewardVersion {
            project_id: pid,
            job_id: 1,
            parent_id: None,
            mode: "scratch".into(),
            path: "rewards/v1".into(),
            label_count: 40,
            pair_count: 40,
            labels_sha256: String::new(),
            aggregation: "mean".into(),
            heldout_accuracy: Some(0.5),
            heldout_pairs: 10,
            train_accuracy: 0.9,
            seconds: 1.0,
        })
        .await
        .unwrap();
    let (s, page) = send(&app, request(&Method::GET, &format!("/projects/{pid}"), Some(&cr), "")).await;
    assert_eq!(s, StatusCode::OK);
    assert!(page.contains("5 of 10 (50%; 95% interval 24–76%)"), "{page}");
}

/// Issue 25: the runs table showed an in-training score and an evaluation's beside it with
/// nothing to tell them apart. Each says what it is: in training (step, episodes) or an
/// evaluation (episodes, seed), with its standard error.
#[tokio::test]
async fn a_runs_scores_say_which_evaluation_they_are() {
    let db = TestDb::sqlite();
    let (app, pid) = app_with_project(&db, 4, 1, |_| {}).await;
    let r = owner(&app, pid, "rita").await;
    let cr = session(&app, &r).await;
    let job = |_| preflab::store::NewJob { kind: "noop", payload: serde_json::json!({}), max_attempts: 1 };
    let run = app
        .store()
        .create_run(
            &preflab::store::NewRun {
                project_id: pid,
                relabel_id: None,
                algo: "dtr",
                name: "r",
                created_by: None,
            },
            |id| ("{}".into(), format!("runs/{id}")),
            job,
        )
        .await
        .unwrap();
    let point = serde_json::json!({"step": 10000, "return_mean": -3.0, "normalized_score_mean": -14.1,
        "normalized_score_se": 3.2, "episodes": 10});
    app.store().set_run_summary(run.id, &serde_json::json!({"last": point, "best": point})).await.unwrap();
    let e = app.store().create_evaluation(&run, 5, 0, false, |id| format!("evals/{id}"), job).await.unwrap();
    app.store()
        .set_evaluation_report(
            e.id,
            &serde_json::json!({"normalized_score_mean": 1.9, "normalized_score_se": 2.0}),
        )
        .await
        .unwrap();
    let (s, page) = send(&app, request(&Method::GET, &format!("/projects/{pid}"), Some(&cr), "")).await;
    assert_eq!(s, StatusCode::OK);
    assert!(page.contains("-14.1 ± 3.2 (in training, step 10000, 10 episodes)"), "{page}");
    assert!(page.contains(&format!("eval {}: 1.9 ± 2.0 (5 episodes, seed 0)", e.id)), "{page}");
    // The dataset by its rows and episodes, not its id; no relabel offered without a reward.
    let rows = regex_like_rows(&page);
    assert!(rows, "the dataset's rows and episodes: {page}");
    assert!(
        page.contains("Train a reward version first.") && page.contains(r#"required disabled"#),
        "{page}"
    );
}

/// Whether the page says "<n> rows, <m> episodes" somewhere.
fn regex_like_rows(page: &str) -> bool {
    page.split(" rows, ").skip(1).any(|rest| {
        let digits: String = rest.chars().take_while(char::is_ascii_digit).collect();
        !digits.is_empty() && rest[digits.len()..].starts_with(" episodes")
    })
}

/// Issue 37: labels that arrived while a retraining ran found it running and queued nothing,
/// so with nobody labeling after them they never reached a version. The job is held after it
/// has read its labels (5 of them) while 7 more arrive; when it ends it queues the next.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn labels_that_arrive_during_a_retraining_get_the_next_version() {
    use preflab::app::jobs::JobPayload;
    let db = TestDb::sqlite();
    let (app, pid) = app_with_project(&db, 12, 1, |r| r.retrain_every = 5).await;
    let w = annotator(&app, pid, "steady").await;
    let label = |n: usize| {
        let (app, w) = (app.clone(), w.clone());
        async move {
            let p = app.next_pair(&w, pid, &[]).await.unwrap().pair.expect("a pair");
            let req = preflab::app::work::SubmitRequest {
                pair_id: p.pair_id,
                choice: preflab::store::Choice::Left,
                skip_reason: None,
                response_ms: 900,
                idempotency_key: format!("during-{n}"),
            };
            app.submit(&w, &req).await.unwrap();
        }
    };
    for n in 0..5 {
        label(n).await;
    }
    let retrains = |jobs: Vec<preflab::store::Job>| -> Vec<preflab::store::Job> {
        jobs.into_iter().filter(|j| j.kind == JobPayload::TRAIN_REWARD).collect()
    };
    let first = retrains(app.project_jobs(pid).await.unwrap());
    assert_eq!(first.len(), 1, "the 5th label queues a retraining: {first:?}");
    let gate = app.reward_job_gate.write().await;
    let stop = tokio_util::sync::CancellationToken::new();
    let worker = tokio::spawn(preflab::app::jobs::run_worker(app.clone(), "w".into(), stop.clone()));
    // Wait until the job has read its 5 labels (its progress says so), then 7 more arrive.
    let t0 = std::time::Instant::now();
    loop {
        let j = app.store().job(first[0].id).await.unwrap();
        if j.progress.as_ref().is_some_and(|p| p["stage"] == "labels read") {
            assert_eq!(j.progress.as_ref().unwrap()["labels"], 5, "{j:?}");
            break;
        }
        assert!(t0.elapsed().as_secs() < 30, "the retraining never read its labels: {j:?}");
        tokio::time::sleep(std::time::Duration::from_millis(20)).await;
    }
    for n in 5..12 {
        label(n).await;
    }
    assert_eq!(retrains(app.project_jobs(pid).await.unwrap()).len(), 1, "one retraining runs, none queued");
    drop(gate);
    // The first version holds 5 labels; the job that made it queued the next, which holds 12.
    let t0 = std::time::Instant::now();
    let versions = loop {
        let v = app.reward_versions(pid).await.unwrap();
        if v.len() >= 2 || t0.elapsed().as_secs() > 60 {
            break v;
        }
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    };
    stop.cancel();
    worker.await.unwrap();
    let counts: Vec<i64> = versions.iter().map(|v| v.label_count).collect();
    assert_eq!(counts, vec![5, 12], "every label reaches a version with nobody labeling after them");
}

/// Issue 37: a cancel answered `cancel_requested: true` and the import still ended done with
/// every label (the job saw the flag only at its next heartbeat). Stepped through every
/// boundary of a 3-batch import (before each batch, before it is marked done, after): a
/// cancel before the import counts is acknowledged and leaves nothing; after, it is refused
/// as too late and every label counts.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_import_cancelled_at_any_batch_boundary_leaves_nothing_or_says_it_was_too_late() {
    use preflab::store::JobStatus;
    let batches = 3;
    for at in 0..=batches + 1 {
        let db = TestDb::sqlite();
        let (app, pid) = app_with_project(&db, 40, 1, |_| {}).await;
        let rita = owner(&app, pid, "rita").await;
        let pairs = app.store().pairs(pid).await.unwrap();
        // 37 copies of the 40 pairs: 1480 labels, batches of 500, 500 and 480.
        let body = label_file(&pairs, 37, "");
        let (_, job) = app.queue_label_import(pid, rita.id, "crowd.jsonl", body.as_bytes()).await.unwrap();
        let (at_tx, mut at_rx) = tokio::sync::mpsc::unbounded_channel();
        let (go_tx, go_rx) = tokio::sync::mpsc::unbounded_channel();
        *app.import_stepper.channels.lock().unwrap() =
            Some((at_tx, std::sync::Arc::new(tokio::sync::Mutex::new(go_rx))));
        let stop = tokio_util::sync::CancellationToken::new();
        let worker = tokio::spawn(preflab::app::jobs::run_worker(app.clone(), "w".into(), stop.clone()));
        let mut answer = None;
        let t0 = std::time::Instant::now();
        let j = loop {
            match tokio::time::timeout(std::time::Duration::from_millis(100), at_rx.recv()).await {
                Ok(Some(b)) => {
                    if b == at {
                        answer = Some(app.cancel_job(job.id).await);
                    }
                    go_tx.send(()).unwrap();
                }
                _ => {
                    let j = app.store().job(job.id).await.unwrap();
                    if j.finished_ms.is_some() || t0.elapsed().as_secs() > 60 {
                        break j;
                    }
                }
            }
        };
        stop.cancel();
        worker.await.unwrap();
        let answer = answer.unwrap_or_else(|| panic!("boundary {at} was never reached"));
        let counted = app.store().crowd_label_count(pid).await.unwrap();
        let state = app.label_imports(pid).await.unwrap()[0].state.clone();
        if at <= batches {
            let acked = answer.unwrap_or_else(|e| panic!("boundary {at}: the cancel was refused: {e}"));
            assert!(acked.cancel_requested || acked.status == JobStatus::Cancelled, "{acked:?}");
            assert_eq!(
                j.status,
                JobStatus::Cancelled,
                "boundary {at}: an acknowledged cancel cancels: {j:?}"
            );
            assert_eq!((counted, state.as_str()), (0, "failed"), "boundary {at}: nothing is left");
            assert_eq!(app.store().labels(pid).await.unwrap().len(), 0, "boundary {at}");
        } else {
            let e = answer.expect_err("a cancel after the import counted is refused");
            assert!(e.to_string().contains("too late"), "{e}");
            assert_eq!(j.status, JobStatus::Done, "{j:?}");
            assert_eq!((counted, state.as_str()), (1480, "done"));
        }
    }
}
