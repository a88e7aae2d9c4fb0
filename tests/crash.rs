//! Kill -9 the server while 50 annotators label, restart it: every label that got a success
//! response is stored, none twice, and the submits that were in flight land once when the
//! clients retry them with their keys. On SQLite and PostgreSQL.

mod common;

use common::app::{TestDb, annotator, app_with_project};
use preflab::app::{random_token, token_hash};
use std::collections::{HashMap, HashSet};
use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

fn start(db: &TestDb) -> (Child, String) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_preflab"))
        .args(["serve", "--addr", "127.0.0.1:0", "--no-demo", "--database-url", &db.url, "--data-dir"])
        .arg(db.dir.path())
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap()).read_line(&mut line).unwrap();
    let v: serde_json::Value = serde_json::from_str(&line).unwrap_or_else(|e| panic!("{e}: {line:?}"));
    (child, v["url"].as_str().unwrap().to_string())
}

struct Client {
    cookie: String,
    csrf: String,
}

/// One annotator: next, submit, until told to stop; `acked` gets every key the server
/// confirmed, `pending` the submit in flight when the server went away.
async fn work(
    http: reqwest::Client,
    base: Arc<Mutex<String>>,
    c: Client,
    pid: i64,
    stop: Arc<Mutex<bool>>,
    acked: Arc<Mutex<Vec<String>>>,
) -> Option<serde_json::Value> {
    let mut n = 0;
    loop {
        if *stop.lock().unwrap() {
            return None;
        }
        let url = base.lock().unwrap().clone();
        let next = http
            .post(format!("{url}/api/v1/projects/{pid}/next"))
            .header("cookie", &c.cookie)
            .header("x-csrf-token", &c.csrf)
            .send()
            .await;
        let Ok(next) = next else { return None };
        let Ok(v) = next.json::<serde_json::Value>().await else { return None };
        let pair_id = v["pair"]["pair_id"].as_i64()?;
        n += 1;
        let choice = ["left", "right", "equal"][n % 3];
        let body = serde_json::json!({"pair_id": pair_id, "choice": choice,
            "response_ms": 500, "idempotency_key": format!("{}-{}", &c.csrf[..8], pair_id)});
        let res = http
            .post(format!("{url}/api/v1/labels"))
            .header("cookie", &c.cookie)
            .header("x-csrf-token", &c.csrf)
            .json(&body)
            .send()
            .await;
        match res {
            Ok(r) if r.status().is_success() => {
                acked.lock().unwrap().push(body["idempotency_key"].as_str().unwrap().into())
            }
            Ok(r) => panic!("submit refused: {} {}", r.status(), r.text().await.unwrap_or_default()),
            Err(_) => return Some(body),
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn kill_dash_nine_loses_no_acknowledged_label() {
    for db in TestDb::both().await {
        let (app, pid) = app_with_project(&db, 400, 3, |_| {}).await;
        let mut clients = Vec::new();
        for i in 0..50 {
            let u = annotator(&app, pid, &format!("w{i}")).await;
            let (token, csrf) = (random_token(), random_token());
            app.store().create_session(&token_hash(&token), u.id, &csrf, 3_600_000).await.unwrap();
            clients.push(Client { cookie: format!("preflab_session={token}"), csrf });
        }
        let (mut server, url) = start(&db);
        let base = Arc::new(Mutex::new(url));
        let stop = Arc::new(Mutex::new(false));
        let acked = Arc::new(Mutex::new(Vec::new()));
        let http = reqwest::Client::builder().timeout(Duration::from_secs(10)).build().unwrap();
        let mut tasks = Vec::new();
        let creds: Vec<(String, String)> =
            clients.iter().map(|c| (c.cookie.clone(), c.csrf.clone())).collect();
        for c in clients {
            tasks.push(tokio::spawn(work(http.clone(), base.clone(), c, pid, stop.clone(), acked.clone())));
        }
        // Let labels flow, then SIGKILL in the middle of it.
        let t0 = Instant::now();
        while acked.lock().unwrap().len() < 150 && t0.elapsed() < Duration::from_secs(60) {
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        server.kill().unwrap();
        server.wait().unwrap();
        let mut in_flight = Vec::new();
        for (t, cred) in tasks.into_iter().zip(&creds) {
            if let Some(body) = t.await.unwrap() {
                in_flight.push((cred.clone(), body));
            }
        }
        let acked_before: Vec<String> = acked.lock().unwrap().clone();
        // Restart on the same database; the clients retry what was in flight, same keys.
        let (mut server, url) = start(&db);
        let mut retried_ok = 0;
        for ((cookie, csrf), body) in &in_flight {
            let r = http
                .post(format!("{url}/api/v1/labels"))
                .header("cookie", cookie)
                .header("x-csrf-token", csrf)
                .json(body)
                .send()
                .await
                .unwrap();
            assert!(r.status().is_success(), "retry after restart: {}", r.text().await.unwrap_or_default());
            retried_ok += 1;
        }
        let stored = app.store().labels(pid).await.unwrap();
        let keys: HashMap<String, usize> = stored.iter().fold(HashMap::new(), |mut m, l| {
            *m.entry(l.idempotency_key.clone()).or_default() += 1;
            m
        });
        let missing: Vec<&String> = acked_before.iter().filter(|k| !keys.contains_key(*k)).collect();
        assert!(missing.is_empty(), "{}: acknowledged but lost: {missing:?}", db.kind);
        assert!(keys.values().all(|&n| n == 1), "{}: a key stored twice", db.kind);
        let in_flight_keys: HashSet<&str> =
            in_flight.iter().map(|(_, b)| b["idempotency_key"].as_str().unwrap()).collect();
        assert!(in_flight_keys.iter().all(|k| keys.contains_key(*k)));
        assert_eq!(
            stored.len(),
            acked_before.len()
                + in_flight_keys.iter().filter(|k| !acked_before.contains(&k.to_string())).count()
        );
        eprintln!(
            "crash test ({}): {} labels acknowledged before kill -9, all {} found after restart; {} submits in flight, retried once each ({} ok); {} stored in all, none twice",
            db.kind,
            acked_before.len(),
            acked_before.len(),
            in_flight.len(),
            retried_ok,
            stored.len()
        );
        *stop.lock().unwrap() = true;
        server.kill().unwrap();
        server.wait().unwrap();
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_job_cut_off_by_kill_dash_nine_in_its_setup_is_failed_not_rerun_after_the_restart() {
    let db = TestDb::sqlite();
    let serve = |demo: bool| {
        let mut c = Command::new(env!("CARGO_BIN_EXE_preflab"));
        c.args(["serve", "--addr", "127.0.0.1:0", "--database-url", &db.url, "--data-dir"])
            .arg(db.dir.path());
        if !demo {
            c.arg("--no-demo");
        }
        let mut child = c.stdout(Stdio::piped()).stderr(Stdio::null()).spawn().unwrap();
        let mut line = String::new();
        BufReader::new(child.stdout.take().unwrap()).read_line(&mut line).unwrap();
        child
    };
    // First start makes the demo project and its job; kill the server while the job runs.
    let mut first = serve(true);
    let store = preflab::store::Store::connect(&db.url).await.unwrap();
    let t0 = Instant::now();
    loop {
        let job = store.project_job(1).await.unwrap();
        if job.as_ref().is_some_and(|j| j.status == preflab::store::JobStatus::Running)
            || t0.elapsed() > Duration::from_secs(20)
        {
            break;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    first.kill().unwrap();
    first.wait().unwrap();
    let cut = store.project(1).await.unwrap();
    assert_eq!(cut.status, "preparing", "killed mid-job");
    // The restarted server claims it again once the dead worker's lease runs out, and sees
    // that the attempt ended with the process before the job made progress: what killed the
    // process may be the job itself, so it is failed, not run into the same crash. (A job cut
    // off past its setup resumes: tests/loop.rs and tests/server.rs.)
    let mut second = serve(false);
    let t0 = Instant::now();
    // The worker marks the project failed, then records the job's end: wait for both.
    let done = loop {
        let p = store.project(1).await.unwrap();
        let job = store.project_job(1).await.unwrap();
        use preflab::store::JobStatus::{Queued, Running};
        let job_ended = job.is_some_and(|j| !matches!(j.status, Queued | Running));
        if (p.status != "preparing" && job_ended) || t0.elapsed() > Duration::from_secs(60) {
            break p;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    second.kill().unwrap();
    second.wait().unwrap();
    assert_eq!(done.status, "failed");
    let job = store.project_job(1).await.unwrap().unwrap();
    assert_eq!((job.status, job.attempts), (preflab::store::JobStatus::Failed, 2), "{job:?}");
    let err = job.error.as_deref().unwrap();
    assert!(err.contains("the server stopped while running this job"), "{err}");
    assert_eq!(store.projects().await.unwrap().len(), 1, "no second demo on the restart");
    eprintln!(
        "job restart: killed during attempt 1's setup, failed on attempt 2 after {:.1} s",
        t0.elapsed().as_secs_f64()
    );
}
