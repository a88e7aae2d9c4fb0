//! The HTTP layer through the router itself (tower `oneshot`, no socket): every route of the
//! route table against every role, unauthenticated included; CSRF; annotators confined to
//! their own work; bad input answered with a message, never a panic or a 500.

mod common;

use axum::body::Body;
use axum::http::{Method, Request, StatusCode, header};
use common::app::{TestDb, annotator, app_with_project};
use preflab::app::{App, random_token, token_hash};
use preflab::server::auth::Access;
use preflab::server::{AppState, route_table, router};
use preflab::store::{Role, UserRow};
use std::sync::Arc;
use tower::ServiceExt;

struct Caller {
    cookie: String,
    csrf: String,
}

async fn session(app: &App, user: &UserRow) -> Caller {
    let (token, csrf) = (random_token(), random_token());
    app.store.create_session(&token_hash(&token), user.id, &csrf, 3_600_000).await.unwrap();
    Caller { cookie: format!("preflab_session={token}"), csrf }
}

async fn send(app: &Arc<App>, req: Request<Body>) -> (StatusCode, String) {
    let r = router(AppState { app: app.clone(), secure_cookies: false });
    let res = r.oneshot(req).await.unwrap();
    let status = res.status();
    let stream = res.headers().get(header::CONTENT_TYPE).is_some_and(|v| v == "text/event-stream");
    if stream {
        // A live stream never ends: its first event is what it answered.
        use futures_util::StreamExt;
        let mut body = res.into_body().into_data_stream();
        let first = body.next().await.map(|c| c.unwrap()).unwrap_or_default();
        return (status, String::from_utf8_lossy(&first).into_owned());
    }
    let body = axum::body::to_bytes(res.into_body(), 1 << 24).await.unwrap();
    (status, String::from_utf8_lossy(&body).into_owned())
}

fn request(method: &Method, path: &str, caller: Option<&Caller>, body: &str) -> Request<Body> {
    let mut b =
        Request::builder().method(method.clone()).uri(path).header(header::CONTENT_TYPE, "application/json");
    if let Some(c) = caller {
        b = b.header(header::COOKIE, &c.cookie).header("x-csrf-token", &c.csrf);
    }
    b.body(Body::from(body.to_string())).unwrap()
}

fn fill(path: &str) -> String {
    path.replace("{id}", "1")
        .replace("{token}", "0000")
        .replace("{part}", "indices_1")
        .replace("{file}", "x.mcap")
}

#[tokio::test]
async fn every_route_against_every_role() {
    let db = TestDb::sqlite();
    let (app, pid) = app_with_project(&db, 4, 1, |_| {}).await;
    assert_eq!(pid, 1);
    let admin = app.store.create_user("root", Role::Admin, None).await.unwrap();
    let researcher = app.store.create_user("rita", Role::Researcher, None).await.unwrap();
    let worker = annotator(&app, pid, "w1").await;
    let roles: [(&str, Option<&UserRow>); 4] = [
        ("nobody", None),
        ("annotator", Some(&worker)),
        ("researcher", Some(&researcher)),
        ("admin", Some(&admin)),
    ];
    let table = route_table(1 << 20);
    assert!(table.len() >= 30, "the table is the whole API: {}", table.len());
    let mut checked = 0;
    for (spec, _) in &table {
        for (name, user) in roles {
            // A fresh session per request: /logout ends the one it is called with.
            let caller = match user {
                Some(u) => Some(session(&app, u).await),
                None => None,
            };
            let (status, body) =
                send(&app, request(&spec.method, &fill(spec.path), caller.as_ref(), "{}")).await;
            let allowed = match user {
                None => spec.access == Access::Public,
                Some(u) => spec.access.allows(u.role),
            };
            let what =
                format!("{} {} as {name}: {status} {}", spec.method, spec.path, &body[..body.len().min(160)]);
            if allowed {
                assert!(![StatusCode::UNAUTHORIZED, StatusCode::FORBIDDEN].contains(&status), "{what}");
            } else if user.is_none() && spec.method == Method::GET && !spec.path.starts_with("/api/") {
                assert_eq!(status, StatusCode::SEE_OTHER, "pages send strangers to sign in: {what}");
            } else {
                assert!([StatusCode::UNAUTHORIZED, StatusCode::FORBIDDEN].contains(&status), "{what}");
            }
            assert_ne!(status, StatusCode::INTERNAL_SERVER_ERROR, "{what}");
            checked += 1;
        }
    }
    assert_eq!(checked, table.len() * 4);
}

#[tokio::test]
async fn unsafe_requests_need_the_sessions_csrf_token_but_api_tokens_do_not() {
    let db = TestDb::sqlite();
    let (app, pid) = app_with_project(&db, 4, 1, |_| {}).await;
    let worker = annotator(&app, pid, "w1").await;
    let c = session(&app, &worker).await;
    let path = format!("/api/v1/projects/{pid}/next");
    let no_csrf = Request::builder()
        .method("POST")
        .uri(&path)
        .header(header::COOKIE, &c.cookie)
        .body(Body::empty())
        .unwrap();
    let (s, body) = send(&app, no_csrf).await;
    assert_eq!(s, StatusCode::FORBIDDEN);
    assert!(body.contains("CSRF"), "{body}");
    let wrong = Caller { cookie: c.cookie.clone(), csrf: "nope".into() };
    assert_eq!(send(&app, request(&Method::POST, &path, Some(&wrong), "")).await.0, StatusCode::FORBIDDEN);
    let cross = Request::builder()
        .method("POST")
        .uri(&path)
        .header(header::COOKIE, &c.cookie)
        .header("x-csrf-token", &c.csrf)
        .header("sec-fetch-site", "cross-site")
        .body(Body::empty())
        .unwrap();
    assert_eq!(send(&app, cross).await.0, StatusCode::FORBIDDEN);
    assert_eq!(send(&app, request(&Method::POST, &path, Some(&c), "")).await.0, StatusCode::OK);
    // A form post carries it as a field.
    let form = Request::builder()
        .method("POST")
        .uri("/logout")
        .header(header::COOKIE, &c.cookie)
        .header(header::CONTENT_TYPE, "application/x-www-form-urlencoded")
        .body(Body::from(format!("csrf={}", c.csrf)))
        .unwrap();
    assert_eq!(send(&app, form).await.0, StatusCode::SEE_OTHER);
    // API tokens: no cookie, no CSRF.
    let r = app.store.create_user("rita", Role::Researcher, None).await.unwrap();
    let token = "pfl_test_token";
    app.store.create_api_token(r.id, "t", &token_hash(token)).await.unwrap();
    let api = |m: &str, p: &str, body: &str| {
        Request::builder()
            .method(m)
            .uri(p)
            .header(header::AUTHORIZATION, format!("Bearer {token}"))
            .header(header::CONTENT_TYPE, "application/json")
            .body(Body::from(body.to_string()))
            .unwrap()
    };
    let (s, body) =
        send(&app, api("POST", &format!("/api/v1/projects/{pid}/invites"), r#"{"name":"batch"}"#)).await;
    assert_eq!(s, StatusCode::OK, "{body}");
    assert!(body.contains("/join/"));
    let bad = Request::builder()
        .uri("/api/v1/projects")
        .header(header::AUTHORIZATION, "Bearer wrong")
        .body(Body::empty())
        .unwrap();
    let (s, body) = send(&app, bad).await;
    assert_eq!(s, StatusCode::UNAUTHORIZED);
    assert!(body.contains("unknown or revoked API token"));
}

#[tokio::test]
async fn annotators_see_only_their_own_work() {
    let db = TestDb::sqlite();
    let (app, p1) = app_with_project(&db, 4, 2, |_| {}).await;
    let mut req = preflab::app::projects::CreateProject::generated("other", "pendulum", 2000, 2);
    req.initial_pairs = 3;
    req.segment_len = 20;
    let (p2row, _) = app.create_project(req.clone(), None).await.unwrap();
    app.prepare_project(
        &preflab::app::projects::PreparePayload { project_id: p2row.id, request: req },
        &|_, _| {},
    )
    .await
    .unwrap();
    let (a, b) = (annotator(&app, p1, "a").await, annotator(&app, p2row.id, "b").await);
    let (ca, cb) = (session(&app, &a).await, session(&app, &b).await);
    let (s, body) =
        send(&app, request(&Method::POST, &format!("/api/v1/projects/{p1}/next"), Some(&ca), "")).await;
    assert_eq!(s, StatusCode::OK, "{body}");
    let next: serde_json::Value = serde_json::from_str(&body).unwrap();
    let pair_id = next["pair"]["pair_id"].as_i64().unwrap();
    assert!(
        next["pair"].get("a").is_none() && !body.contains("gold_y"),
        "no a/b or answers leak to annotators"
    );
    // b (project 2) cannot see project 1, get its work, label its pairs.
    for (m, p) in [
        (Method::GET, format!("/api/v1/projects/{p1}")),
        (Method::POST, format!("/api/v1/projects/{p1}/next")),
    ] {
        let (s, _) = send(&app, request(&m, &p, Some(&cb), "")).await;
        assert_eq!(s, StatusCode::NOT_FOUND, "{m} {p}");
    }
    let submit = |key: &str| {
        format!(r#"{{"pair_id":{pair_id},"choice":"left","response_ms":800,"idempotency_key":"{key}"}}"#)
    };
    let (s, _) = send(&app, request(&Method::POST, "/api/v1/labels", Some(&cb), &submit("b1"))).await;
    assert_eq!(s, StatusCode::NOT_FOUND);
    let (s, body) = send(&app, request(&Method::POST, "/api/v1/labels", Some(&ca), &submit("a1"))).await;
    assert_eq!(s, StatusCode::OK, "{body}");
    let label_id = serde_json::from_str::<serde_json::Value>(&body).unwrap()["label_id"].as_i64().unwrap();
    let (s, _) =
        send(&app, request(&Method::POST, &format!("/api/v1/labels/{label_id}/undo"), Some(&cb), "")).await;
    assert_eq!(s, StatusCode::NOT_FOUND);
    let (_, mine) = send(&app, request(&Method::GET, "/api/v1/me/labels", Some(&cb), "")).await;
    assert_eq!(mine, "[]");
    let (_, mine) = send(&app, request(&Method::GET, "/api/v1/me/labels", Some(&ca), "")).await;
    let mine: serde_json::Value = serde_json::from_str(&mine).unwrap();
    assert_eq!(mine[0]["id"], label_id);
    assert_eq!(mine[0]["choice"], "left", "the answer as given");
    // Nothing that tells a gold pair or a repeat from a query (with the undo an annotator
    // could fix wrong gold answers).
    for hidden in ["kind", "gold_y", "repeat_of", "a", "b", "y", "shown", "annotator_id"] {
        assert!(mine[0].get(hidden).is_none(), "{hidden} leaks: {mine}");
    }
}

#[tokio::test]
async fn bad_input_gets_a_message_that_names_the_problem() {
    let db = TestDb::sqlite();
    let (app, pid) = app_with_project(&db, 4, 1, |_| {}).await;
    let r = app.store.create_user("rita", Role::Researcher, None).await.unwrap();
    let w = annotator(&app, pid, "a").await;
    let (cr, cw) = (session(&app, &r).await, session(&app, &w).await);
    let cases: Vec<(Method, String, &Caller, &str, StatusCode, &str)> = vec![
        (Method::POST, "/api/v1/labels".into(), &cw, "{not json", StatusCode::BAD_REQUEST, "JSON"),
        (
            Method::POST,
            "/api/v1/labels".into(),
            &cw,
            r#"{"pair_id":1,"choice":"up","response_ms":1,"idempotency_key":"k"}"#,
            StatusCode::UNPROCESSABLE_ENTITY,
            "unknown variant",
        ),
        (
            Method::POST,
            "/api/v1/labels".into(),
            &cw,
            r#"{"pair_id":1,"choice":"left","response_ms":-5,"idempotency_key":"k"}"#,
            StatusCode::UNPROCESSABLE_ENTITY,
            "response_ms",
        ),
        (
            Method::POST,
            "/api/v1/labels".into(),
            &cw,
            r#"{"pair_id":999,"choice":"left","response_ms":5,"idempotency_key":"k"}"#,
            StatusCode::NOT_FOUND,
            "pair 999",
        ),
        (
            Method::POST,
            "/api/v1/labels".into(),
            &cw,
            r#"{"pair_id":1,"choice":"left","response_ms":5,"idempotency_key":""}"#,
            StatusCode::UNPROCESSABLE_ENTITY,
            "idempotency_key",
        ),
        (
            Method::POST,
            format!("/api/v1/projects/{pid}/next"),
            &cw,
            r#"{"exclude":"x"}"#,
            StatusCode::BAD_REQUEST,
            "expected a sequence",
        ),
        (
            Method::POST,
            "/api/v1/projects".into(),
            &cr,
            r#"{"name":"x","env":"mars","source":{"kind":"generate","policy":"medium","steps":5000,"seed":0}}"#,
            StatusCode::UNPROCESSABLE_ENTITY,
            "unknown environment",
        ),
        (
            Method::POST,
            "/api/v1/projects".into(),
            &cr,
            r#"{"name":"x","env":"pendulum","source":{"kind":"generate","policy":"medium","steps":5000,"seed":0},"labels_per_pair":0}"#,
            StatusCode::UNPROCESSABLE_ENTITY,
            "labels per pair",
        ),
        (Method::GET, "/api/v1/projects/abc".into(), &cr, "", StatusCode::BAD_REQUEST, "parse"),
        (Method::GET, "/api/v1/projects/77".into(), &cr, "", StatusCode::NOT_FOUND, "project 77"),
        (Method::GET, "/api/v1/nothing".into(), &cr, "", StatusCode::NOT_FOUND, "no such"),
        (Method::GET, "/static/../Cargo.toml".into(), &cr, "", StatusCode::NOT_FOUND, ""),
        (Method::GET, "/static/%2e%2e/Cargo.toml".into(), &cr, "", StatusCode::NOT_FOUND, ""),
        (
            Method::GET,
            format!("/projects/{pid}/export/uni-rlhf/etc%2fpasswd"),
            &cr,
            "",
            StatusCode::NOT_FOUND,
            "one of",
        ),
    ];
    for (m, p, c, body, want, says) in cases {
        let (s, text) = send(&app, request(&m, &p, Some(c), body)).await;
        assert_eq!(s, want, "{m} {p} {body}: {text}");
        assert!(text.contains(says), "{m} {p}: {text:?} should mention {says:?}");
    }
    // An upload that is not HDF5 is refused before anything is stored.
    let boundary = "XyZ";
    let mp = format!(
        "--{boundary}\r\nContent-Disposition: form-data; name=\"csrf\"\r\n\r\n{}\r\n--{boundary}\r\nContent-Disposition: form-data; name=\"name\"\r\n\r\nbad\r\n--{boundary}\r\nContent-Disposition: form-data; name=\"file\"; filename=\"x.hdf5\"\r\nContent-Type: application/octet-stream\r\n\r\nnot an hdf5 file\r\n--{boundary}--\r\n",
        cr.csrf
    );
    let req = Request::builder()
        .method("POST")
        .uri("/projects/upload")
        .header(header::COOKIE, &cr.cookie)
        .header(header::CONTENT_TYPE, format!("multipart/form-data; boundary={boundary}"))
        .body(Body::from(mp))
        .unwrap();
    let (s, text) = send(&app, req).await;
    assert_eq!(s, StatusCode::UNPROCESSABLE_ENTITY, "{text}");
    assert!(text.contains("not HDF5"), "{text}");
    assert_eq!(app.store.projects().await.unwrap().len(), 1);
}

#[tokio::test]
async fn exports_hold_the_labels_with_their_shown_order() {
    let db = TestDb::sqlite();
    let (app, pid) = app_with_project(&db, 4, 1, |_| {}).await;
    let r = app.store.create_user("rita", Role::Researcher, None).await.unwrap();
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

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_uploaded_d4rl_file_becomes_a_ready_project_through_the_job_worker() {
    let db = TestDb::sqlite();
    let (app, _) = app_with_project(&db, 2, 1, |_| {}).await;
    let r = app.store.create_user("rita", Role::Researcher, None).await.unwrap();
    let cr = session(&app, &r).await;
    let cfg = preflab::data::generate::GenerateConfig {
        env: "pendulum".into(),
        policy: preflab::data::generate::PolicyKind::Medium,
        steps: 2000,
        seed: 5,
    };
    let ds = preflab::data::generate::generate(&cfg, &mut |_| {}).unwrap();
    let file = db.dir.path().join("upload-src.hdf5");
    preflab::data::d4rl::write(&ds, &file, preflab::data::d4rl::Precision::F32).unwrap();
    let bytes = std::fs::read(&file).unwrap();
    let boundary = "b0undary";
    let mut mp = Vec::new();
    for (name, value) in [
        ("csrf", cr.csrf.as_str()),
        ("name", "uploaded pendulum"),
        ("env", "pendulum"),
        ("segment_len", "25"),
        ("labels_per_pair", "2"),
    ] {
        mp.extend(
            format!("--{boundary}\r\nContent-Disposition: form-data; name=\"{name}\"\r\n\r\n{value}\r\n")
                .into_bytes(),
        );
    }
    mp.extend(
        format!("--{boundary}\r\nContent-Disposition: form-data; name=\"file\"; filename=\"p.hdf5\"\r\n\r\n")
            .into_bytes(),
    );
    mp.extend(&bytes);
    mp.extend(format!("\r\n--{boundary}--\r\n").into_bytes());
    let req = Request::builder()
        .method("POST")
        .uri("/projects/upload")
        .header(header::COOKIE, &cr.cookie)
        .header(header::CONTENT_TYPE, format!("multipart/form-data; boundary={boundary}"))
        .body(Body::from(mp))
        .unwrap();
    let (s, body) = send(&app, req).await;
    assert_eq!(s, StatusCode::SEE_OTHER, "{body}");
    let project = app
        .store
        .projects()
        .await
        .unwrap()
        .into_iter()
        .find(|p| p.settings.name == "uploaded pendulum")
        .unwrap();
    assert_eq!(project.status, "preparing");
    // The worker picks the job up, validates the file, builds pairs.
    let stop = tokio_util::sync::CancellationToken::new();
    let worker =
        tokio::spawn(preflab::app::jobs::run_worker(app.clone(), "test-worker".into(), stop.clone()));
    let t0 = std::time::Instant::now();
    let ready = loop {
        let p = app.store.project(project.id).await.unwrap();
        if p.status != "preparing" || t0.elapsed() > std::time::Duration::from_secs(60) {
            break p;
        }
        tokio::time::sleep(std::time::Duration::from_millis(100)).await;
    };
    stop.cancel();
    worker.await.unwrap();
    assert_eq!(ready.status, "ready", "{:?}", app.store.project_job(project.id).await.unwrap());
    let dsrow = app.store.dataset(ready.dataset_id.unwrap()).await.unwrap();
    assert_eq!(dsrow.rows, 2000);
    assert_eq!(dsrow.sha256, preflab::data::sha256_file(&file).unwrap(), "the hash of the bytes sent");
    assert!(dsrow.path.starts_with("uploads/"), "{}", dsrow.path);
    let job = app.store.project_job(project.id).await.unwrap().unwrap();
    assert_eq!(job.status, preflab::store::JobStatus::Done);
    // Its pairs draw: the pendulum frames come from the file's qpos/qvel.
    let w = annotator(&app, project.id, "u").await;
    let next = app.next_pair(&w, project.id, &[]).await.unwrap();
    assert_eq!(next.pair.unwrap().left.frames.len(), 25);
    // A researcher's own gold answer.
    let gold = app
        .store
        .pairs(project.id)
        .await
        .unwrap()
        .into_iter()
        .find(|p| p.kind == preflab::store::PairKind::Gold)
        .unwrap();
    let (s, body) = send(
        &app,
        request(&Method::POST, &format!("/api/v1/pairs/{}/gold", gold.id), Some(&cr), r#"{"y":0.5}"#),
    )
    .await;
    assert_eq!(s, StatusCode::OK, "{body}");
    assert_eq!(app.store.pair(gold.id).await.unwrap().gold_y, Some(0.5));
    let (s, _) = send(
        &app,
        request(&Method::POST, &format!("/api/v1/pairs/{}/gold", gold.id), Some(&cr), r#"{"y":0.7}"#),
    )
    .await;
    assert_eq!(s, StatusCode::UNPROCESSABLE_ENTITY);
}

#[tokio::test]
async fn settings_change_after_creation_and_bad_ones_are_refused() {
    let db = TestDb::sqlite();
    let (app, pid) = app_with_project(&db, 2, 1, |_| {}).await;
    let w = annotator(&app, pid, "a").await;
    let first = app.next_pair(&w, pid, &[]).await.unwrap().pair.unwrap();
    let req = preflab::app::work::SubmitRequest {
        pair_id: first.pair_id,
        choice: preflab::store::Choice::Left,
        skip_reason: None,
        response_ms: 5,
        idempotency_key: "k".into(),
    };
    app.submit(&w, &req).await.unwrap();
    let second = app.next_pair(&w, pid, &[]).await.unwrap().pair.unwrap();
    app.submit(
        &w,
        &preflab::app::work::SubmitRequest {
            pair_id: second.pair_id,
            idempotency_key: "k2".into(),
            ..req.clone()
        },
    )
    .await
    .unwrap();
    let w2 = annotator(&app, pid, "b").await;
    assert!(app.next_pair(&w2, pid, &[]).await.unwrap().pair.is_none(), "k = 1 and both pairs labeled");
    let r = app.store.create_user("rita", Role::Researcher, None).await.unwrap();
    let cr = session(&app, &r).await;
    let path = format!("/api/v1/projects/{pid}/settings");
    let body = |k: i64| {
        format!(
            r#"{{"name":"renamed","instructions":"Pick the one that reaches the goal.","labels_per_pair":{k},"gold_share":0.0,"repeat_share":0.0,"lease_seconds":60,"completion_code":"DONE-1"}}"#
        )
    };
    let (s, text) = send(&app, request(&Method::POST, &path, Some(&cr), &body(0))).await;
    assert_eq!(s, StatusCode::UNPROCESSABLE_ENTITY, "{text}");
    assert!(text.contains("labels per pair"), "{text}");
    let (s, text) = send(&app, request(&Method::POST, &path, Some(&cr), &body(2))).await;
    assert_eq!(s, StatusCode::OK, "{text}");
    let p = app.store.project(pid).await.unwrap();
    assert_eq!(
        (p.settings.name.as_str(), p.settings.labels_per_pair, p.settings.lease_ms),
        ("renamed", 2, 60_000)
    );
    assert!(app.next_pair(&w2, pid, &[]).await.unwrap().pair.is_some(), "raising k reopens the pairs");
    let done = app.finished(&w, pid).await.unwrap();
    assert_eq!(done.completion_code.as_deref(), Some("DONE-1"));
}

#[tokio::test]
async fn staff_sign_in_with_argon2_passwords_and_one_time_links() {
    let db = TestDb::sqlite();
    let (app, _) = app_with_project(&db, 2, 1, |_| {}).await;
    let admin = app.store.create_user("root", Role::Admin, None).await.unwrap();
    let ca = session(&app, &admin).await;
    let (s, body) = send(
        &app,
        request(
            &Method::POST,
            "/api/v1/users",
            Some(&ca),
            r#"{"name":"rita","role":"researcher","password":"correct horse battery"}"#,
        ),
    )
    .await;
    assert_eq!(s, StatusCode::OK, "{body}");
    let stored = app.store.user_by_name("rita").await.unwrap().unwrap();
    assert!(stored.password_hash.as_deref().unwrap().starts_with("$argon2id$"), "argon2id PHC string");
    assert!(!body.contains("argon2"), "the hash never leaves the server: {body}");
    let (s, body) = send(
        &app,
        request(
            &Method::POST,
            "/api/v1/users",
            Some(&ca),
            r#"{"name":"x","role":"researcher","password":"short"}"#,
        ),
    )
    .await;
    assert_eq!(s, StatusCode::BAD_REQUEST);
    assert!(body.contains("at least 10"), "{body}");
    let login = |pw: &str| {
        Request::builder()
            .method("POST")
            .uri("/login")
            .header(header::CONTENT_TYPE, "application/x-www-form-urlencoded")
            .body(Body::from(format!("name=rita&password={}&next=/projects", pw.replace(' ', "+"))))
            .unwrap()
    };
    let r = router(AppState { app: app.clone(), secure_cookies: false });
    let wrong = r.clone().oneshot(login("wrong password!")).await.unwrap();
    assert_eq!(wrong.status(), StatusCode::UNAUTHORIZED);
    assert!(wrong.headers().get(header::SET_COOKIE).is_none());
    let ok = r.clone().oneshot(login("correct horse battery")).await.unwrap();
    assert_eq!(ok.status(), StatusCode::SEE_OTHER);
    assert_eq!(ok.headers()[header::LOCATION], "/projects");
    let cookie = ok.headers()[header::SET_COOKIE].to_str().unwrap().to_string();
    assert!(
        cookie.contains("HttpOnly") && cookie.contains("SameSite=Lax") && !cookie.contains("Secure"),
        "{cookie}"
    );
    let session_cookie = cookie.split(';').next().unwrap().to_string();
    let page = Request::builder()
        .uri("/projects")
        .header(header::COOKIE, &session_cookie)
        .body(Body::empty())
        .unwrap();
    assert_eq!(r.clone().oneshot(page).await.unwrap().status(), StatusCode::OK);
    // Behind TLS the cookie is Secure; a one-time link works once.
    let token = random_token();
    app.store.create_signin_link(&token_hash(&token), admin.id, 60_000).await.unwrap();
    let tls = router(AppState { app: app.clone(), secure_cookies: true });
    let link = |t: &str| Request::builder().uri(format!("/signin/{t}")).body(Body::empty()).unwrap();
    let first = tls.clone().oneshot(link(&token)).await.unwrap();
    assert_eq!(first.status(), StatusCode::SEE_OTHER);
    assert!(first.headers()[header::SET_COOKIE].to_str().unwrap().contains("Secure"));
    assert_eq!(tls.clone().oneshot(link(&token)).await.unwrap().status(), StatusCode::NOT_FOUND, "used up");
    // Open redirects after sign-in are refused.
    let evil = Request::builder()
        .method("POST")
        .uri("/login")
        .header(header::CONTENT_TYPE, "application/x-www-form-urlencoded")
        .body(Body::from("name=rita&password=correct+horse+battery&next=//evil.example/"))
        .unwrap();
    let res = r.clone().oneshot(evil).await.unwrap();
    assert_eq!(res.headers()[header::LOCATION], "/");
    // A tab (browsers drop it: `//evil.example`), CR/LF and non-ASCII in `next`: sign-in still
    // works and lands on `/`, never a 500 or another host.
    for next in ["/%09/evil.example", "/%0d%0aSet-Cookie:%20x=1", "/caf%C3%A9", "/%5Cevil.example"] {
        let req = Request::builder()
            .method("POST")
            .uri("/login")
            .header(header::CONTENT_TYPE, "application/x-www-form-urlencoded")
            .body(Body::from(format!("name=rita&password=correct+horse+battery&next={next}")))
            .unwrap();
        let res = r.clone().oneshot(req).await.unwrap();
        assert_eq!(res.status(), StatusCode::SEE_OTHER, "next={next}");
        assert_eq!(res.headers()[header::LOCATION], "/", "next={next}");
    }
}

#[tokio::test]
async fn every_answer_has_a_content_security_policy_and_pages_are_not_cached() {
    let db = TestDb::sqlite();
    let (app, pid) = app_with_project(&db, 4, 1, |_| {}).await;
    let r = app.store.create_user("rita", Role::Researcher, None).await.unwrap();
    let cr = session(&app, &r).await;
    let router = router(AppState { app: app.clone(), secure_cookies: false });
    let get = |path: String| {
        let mut b = Request::builder().uri(path);
        b = b.header(header::COOKIE, &cr.cookie);
        b.body(Body::empty()).unwrap()
    };
    let page = router.clone().oneshot(get(format!("/projects/{pid}"))).await.unwrap();
    assert_eq!(page.status(), StatusCode::OK);
    let csp = page.headers()[header::CONTENT_SECURITY_POLICY].to_str().unwrap();
    assert!(csp.contains("script-src 'self'") && !csp.contains("unsafe-eval"), "{csp}");
    assert!(csp.contains("frame-ancestors 'none'"), "{csp}");
    assert_eq!(page.headers()[header::CACHE_CONTROL], "no-store", "the page can show a one-time invite link");
    let js = router.clone().oneshot(get("/static/annotate.js".into())).await.unwrap();
    assert_eq!(js.status(), StatusCode::OK);
    assert!(js.headers().contains_key(header::CONTENT_SECURITY_POLICY));
    assert!(js.headers().get(header::CACHE_CONTROL).is_none(), "static files may be cached");
    // No folder redirect under /static (it used to send `/static/.` to `/./`).
    let dot = router.clone().oneshot(get("/static/.".into())).await.unwrap();
    assert_eq!(dot.status(), StatusCode::NOT_FOUND);
    assert!(dot.headers().get(header::LOCATION).is_none());
}

#[tokio::test]
async fn a_client_cannot_name_a_server_file_and_errors_name_no_server_path() {
    let db = TestDb::sqlite();
    let (app, _) = app_with_project(&db, 2, 1, |_| {}).await;
    let r = app.store.create_user("rita", Role::Researcher, None).await.unwrap();
    let cr = session(&app, &r).await;
    let body = r#"{"name":"x","env":"pendulum","source":{"kind":"upload","path":"preflab.db","name":"x"}}"#;
    let (s, msg) = send(&app, request(&Method::POST, "/api/v1/projects", Some(&cr), body)).await;
    assert_eq!(s, StatusCode::BAD_REQUEST, "{msg}");
    assert!(msg.contains("set by the server"), "{msg}");
    // A file the reader refuses: the message names the researcher's file, not the server's path.
    let cfg = preflab::data::generate::GenerateConfig {
        env: "pendulum".into(),
        policy: preflab::data::generate::PolicyKind::Medium,
        steps: 500,
        seed: 1,
    };
    let ds = preflab::data::generate::generate(&cfg, &mut |_| {}).unwrap();
    let uploads = db.dir.path().join("uploads");
    std::fs::create_dir_all(&uploads).unwrap();
    let good = uploads.join("good.hdf5");
    preflab::data::d4rl::write(&ds, &good, preflab::data::d4rl::Precision::F32).unwrap();
    let bytes = std::fs::read(&good).unwrap();
    std::fs::write(uploads.join("cut.hdf5"), &bytes[..bytes.len() / 3]).unwrap();
    let mut req = preflab::app::projects::CreateProject::generated("cut", "pendulum", 500, 1);
    req.source = preflab::app::projects::Source::Upload {
        path: "uploads/cut.hdf5".into(),
        name: "my-run.hdf5".into(),
    };
    let (p, _) = app.create_project(req.clone(), None).await.unwrap();
    let payload = preflab::app::projects::PreparePayload { project_id: p.id, request: req };
    let err = app.prepare_project(&payload, &|_, _| {}).await.unwrap_err().to_string();
    let dir = db.dir.path().canonicalize().unwrap().display().to_string();
    assert!(!err.contains(&dir) && !err.contains(&db.dir.path().display().to_string()), "{err}");
    assert!(err.contains("my-run.hdf5"), "the file as the researcher named it: {err}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sign_in_backs_off_tells_no_names_apart_and_refuses_other_sites() {
    use preflab::app::signin::ACCOUNT_BURST;
    let db = TestDb::sqlite();
    let (app, _) = app_with_project(&db, 2, 1, |_| {}).await;
    let hash = preflab::server::auth::hash_password("correct horse battery").unwrap();
    app.store.create_user("rita", Role::Researcher, Some(&hash)).await.unwrap();
    let r = router(AppState { app: app.clone(), secure_cookies: false });
    let login = |name: &str, pw: &str, origin: Option<&str>| {
        let mut b = Request::builder()
            .method("POST")
            .uri("/login")
            .header(header::HOST, "preflab.test")
            .header(header::CONTENT_TYPE, "application/x-www-form-urlencoded");
        if let Some(o) = origin {
            b = b.header(header::ORIGIN, o);
        }
        b.body(Body::from(format!("name={name}&password={}", pw.replace(' ', "+")))).unwrap()
    };
    // Login CSRF: a form posted from another site is refused before any password check.
    let cross = r
        .clone()
        .oneshot(login("rita", "correct horse battery", Some("https://evil.example")))
        .await
        .unwrap();
    assert_eq!(cross.status(), StatusCode::FORBIDDEN);
    // An unknown name costs what a known one does (argon2 on a dummy hash).
    let mut known = Vec::new();
    let mut unknown = Vec::new();
    for i in 0..3 {
        let t = std::time::Instant::now();
        let res = r.clone().oneshot(login("rita", "wrong", Some("http://preflab.test"))).await.unwrap();
        assert_eq!(res.status(), StatusCode::UNAUTHORIZED);
        known.push(t.elapsed());
        let t = std::time::Instant::now();
        let res = r.clone().oneshot(login(&format!("nobody{i}"), "wrong", None)).await.unwrap();
        assert_eq!(res.status(), StatusCode::UNAUTHORIZED);
        unknown.push(t.elapsed());
    }
    known.sort();
    unknown.sort();
    assert!(unknown[1] * 3 > known[1], "unknown names answer in {unknown:?}, known in {known:?}");
    // Backoff: the account's burst, then 429 with Retry-After, the right password included.
    let mut last = StatusCode::OK;
    for _ in 3..ACCOUNT_BURST {
        last = r.clone().oneshot(login("rita", "wrong", None)).await.unwrap().status();
    }
    assert_eq!(last, StatusCode::UNAUTHORIZED);
    let held = r.clone().oneshot(login("rita", "correct horse battery", None)).await.unwrap();
    assert_eq!(held.status(), StatusCode::TOO_MANY_REQUESTS);
    let wait: u64 = held.headers()[header::RETRY_AFTER].to_str().unwrap().parse().unwrap();
    assert!((1..=31).contains(&wait), "{wait}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_upload_whose_reading_killed_the_server_is_not_read_again() {
    let db = TestDb::sqlite();
    let (app, _) = app_with_project(&db, 2, 1, |_| {}).await;
    let uploads = db.dir.path().join("uploads");
    std::fs::create_dir_all(&uploads).unwrap();
    let cfg = preflab::data::generate::GenerateConfig {
        env: "pendulum".into(),
        policy: preflab::data::generate::PolicyKind::Medium,
        steps: 300,
        seed: 2,
    };
    let ds = preflab::data::generate::generate(&cfg, &mut |_| {}).unwrap();
    preflab::data::d4rl::write(&ds, &uploads.join("u.hdf5"), preflab::data::d4rl::Precision::F32).unwrap();
    let mut req = preflab::app::projects::CreateProject::generated("crashy", "pendulum", 300, 1);
    req.source =
        preflab::app::projects::Source::Upload { path: "uploads/u.hdf5".into(), name: "u.hdf5".into() };
    let (p, job) = app.create_project(req, None).await.unwrap();
    // A worker claims the job and dies reading (its lease runs out, nothing is recorded).
    let claimed = loop {
        let c = app.store.claim_job("died", 1).await.unwrap().expect("the upload's job is queued");
        if c.id == job {
            break c;
        }
        // The fixture project's own prepare job, run by hand already.
        app.store.finish_job(c.id, preflab::store::JobStatus::Done, None, None).await.unwrap();
    };
    tokio::time::sleep(std::time::Duration::from_millis(20)).await;
    let stop = tokio_util::sync::CancellationToken::new();
    let worker = tokio::spawn(preflab::app::jobs::run_worker(app.clone(), "next".into(), stop.clone()));
    let t0 = std::time::Instant::now();
    let j = loop {
        let j = app.store.job(claimed.id).await.unwrap();
        if j.status == preflab::store::JobStatus::Failed || t0.elapsed() > std::time::Duration::from_secs(30)
        {
            break j;
        }
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    };
    stop.cancel();
    worker.await.unwrap();
    assert_eq!(j.status, preflab::store::JobStatus::Failed, "{j:?}");
    assert!(j.error.as_deref().unwrap().contains("the server stopped while reading this file"), "{j:?}");
    assert_eq!(app.store.project(p.id).await.unwrap().status, "failed");
    assert!(!uploads.join("u.hdf5").exists(), "a refused upload is deleted");
}

#[tokio::test]
async fn the_csrf_token_travels_in_bodies_only_and_a_cut_off_upload_leaves_no_file() {
    let db = TestDb::sqlite();
    let (app, _) = app_with_project(&db, 2, 1, |_| {}).await;
    let r = app.store.create_user("rita", Role::Researcher, None).await.unwrap();
    let cr = session(&app, &r).await;
    // In the URL it is refused (URLs land in logs and Referer headers).
    let in_url = Request::builder()
        .method("POST")
        .uri(format!("/tokens?csrf={}", cr.csrf))
        .header(header::COOKIE, &cr.cookie)
        .header(header::CONTENT_TYPE, "application/x-www-form-urlencoded")
        .body(Body::from("name=t"))
        .unwrap();
    assert_eq!(send(&app, in_url).await.0, StatusCode::FORBIDDEN);
    let multipart = |fields: &[(&str, &str)], tail: &[u8]| {
        let b = "B0und";
        let mut body = Vec::new();
        for (k, v) in fields {
            body.extend(
                format!("--{b}\r\nContent-Disposition: form-data; name=\"{k}\"\r\n\r\n{v}\r\n").bytes(),
            );
        }
        body.extend_from_slice(tail);
        Request::builder()
            .method("POST")
            .uri("/projects/upload")
            .header(header::COOKIE, &cr.cookie)
            .header(header::CONTENT_TYPE, format!("multipart/form-data; boundary={b}"))
            .body(Body::from(body))
            .unwrap()
    };
    // A multipart form whose first field is not the token is refused before it is read.
    let (s, text) = send(&app, multipart(&[("name", "x"), ("csrf", &cr.csrf)], b"--B0und--\r\n")).await;
    assert_eq!(s, StatusCode::FORBIDDEN, "{text}");
    assert!(text.contains("first field must be csrf"), "{text}");
    // Cut off in the middle of the file: refused, and nothing stays in uploads/.
    let mut cut =
        b"--B0und\r\nContent-Disposition: form-data; name=\"file\"; filename=\"x.hdf5\"\r\n\r\n".to_vec();
    cut.extend_from_slice(b"\x89HDF\r\n\x1a\n and then the connection drops");
    let (s, text) = send(&app, multipart(&[("csrf", &cr.csrf), ("name", "cut")], &cut)).await;
    assert!(s.is_client_error(), "{s}: {text}");
    let folder = db.dir.path().join(app.upload_dir(r.id));
    let left: Vec<_> = std::fs::read_dir(&folder)
        .map(|d| d.filter_map(Result::ok).map(|e| e.path()).collect())
        .unwrap_or_default();
    assert!(left.is_empty(), "partial uploads left behind: {left:?}");
}

#[tokio::test]
async fn a_researchers_uploads_stop_at_their_space_and_others_are_not_held_up() {
    let db = TestDb::sqlite();
    let cfg = preflab::data::generate::GenerateConfig {
        env: "pendulum".into(),
        policy: preflab::data::generate::PolicyKind::Medium,
        steps: 2000,
        seed: 4,
    };
    let ds = preflab::data::generate::generate(&cfg, &mut |_| {}).unwrap();
    let file = db.dir.path().join("src.hdf5");
    preflab::data::d4rl::write(&ds, &file, preflab::data::d4rl::Precision::F32).unwrap();
    let bytes = std::fs::read(&file).unwrap();
    let store = preflab::store::Store::connect(&db.url).await.unwrap();
    let mut config = preflab::app::AppConfig::new(db.dir.path());
    config.max_upload_space_bytes = bytes.len() as u64 * 3 / 2;
    let app = Arc::new(App::new(store, config));
    let upload = |c: &Caller, name: &str| {
        let b = "Qq";
        let mut body = format!(
            "--{b}\r\nContent-Disposition: form-data; name=\"csrf\"\r\n\r\n{}\r\n--{b}\r\nContent-Disposition: form-data; name=\"name\"\r\n\r\n{name}\r\n--{b}\r\nContent-Disposition: form-data; name=\"env\"\r\n\r\npendulum\r\n--{b}\r\nContent-Disposition: form-data; name=\"file\"; filename=\"p.hdf5\"\r\n\r\n",
            c.csrf
        )
        .into_bytes();
        body.extend_from_slice(&bytes);
        body.extend(format!("\r\n--{b}--\r\n").into_bytes());
        Request::builder()
            .method("POST")
            .uri("/projects/upload")
            .header(header::COOKIE, &c.cookie)
            .header(header::CONTENT_TYPE, format!("multipart/form-data; boundary={b}"))
            .body(Body::from(body))
            .unwrap()
    };
    let rita = app.store.create_user("rita", Role::Researcher, None).await.unwrap();
    let sam = app.store.create_user("sam", Role::Researcher, None).await.unwrap();
    let (cr, cs) = (session(&app, &rita).await, session(&app, &sam).await);
    let (s, text) = send(&app, upload(&cr, "first")).await;
    assert_eq!(s, StatusCode::SEE_OTHER, "{text}");
    let (s, text) = send(&app, upload(&cr, "second")).await;
    assert_eq!(s, StatusCode::UNPROCESSABLE_ENTITY, "{text}");
    assert!(text.contains("your uploads take") && text.contains("MiB"), "{text}");
    assert_eq!(app.upload_space_used(rita.id).await, bytes.len() as u64, "the refused file is gone");
    let (s, text) = send(&app, upload(&cs, "sam's")).await;
    assert_eq!(s, StatusCode::SEE_OTHER, "another researcher has their own space: {text}");
}
