//! The HTTP layer through the router itself (tower `oneshot`, no socket), one module per
//! feature: `access` (every route against every role, CSRF, bad input), `auth` (sign-in,
//! invites), `uploads`, `jobs` (the worker), `labels` (imports, exports, the pair cap), `disk`
//! (a full data folder). One test binary: the helpers below are shared.

#[path = "../common/mod.rs"]
mod common;

mod access;
mod auth;
mod disk;
mod jobs;
mod labels;
mod uploads;

use axum::body::Body;
use axum::http::{Method, Request, StatusCode, header};
use common::app::{TestDb, annotator, app_with_project, owner};
use preflab::app::{App, random_token, token_hash};
use preflab::server::auth::Access;
use preflab::server::{AppState, route_table, router};
use preflab::store::{MemberRole, Role, UserRow};
use std::sync::Arc;
use tower::ServiceExt;

struct Caller {
    cookie: String,
    csrf: String,
}

async fn session(app: &App, user: &UserRow) -> Caller {
    let (token, csrf) = (random_token(), random_token());
    app.store().create_session(&token_hash(&token), user.id, &csrf, 3_600_000).await.unwrap();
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

/// A browser form post (`application/x-www-form-urlencoded`) with the caller's cookie; the
/// body carries its own `csrf=` field, as a page's form does.
fn form_request(path: &str, caller: &Caller, body: String) -> Request<Body> {
    Request::builder()
        .method("POST")
        .uri(path)
        .header(header::COOKIE, &caller.cookie)
        .header(header::CONTENT_TYPE, "application/x-www-form-urlencoded")
        .body(Body::from(body))
        .unwrap()
}

fn request(method: &Method, path: &str, caller: Option<&Caller>, body: &str) -> Request<Body> {
    let mut b =
        Request::builder().method(method.clone()).uri(path).header(header::CONTENT_TYPE, "application/json");
    if let Some(c) = caller {
        b = b.header(header::COOKIE, &c.cookie).header("x-csrf-token", &c.csrf);
    }
    b.body(Body::from(body.to_string())).unwrap()
}

/// POST /projects/upload as `caller`: a multipart body of `(field, file name, bytes)` parts.
fn upload_request(caller: &Caller, parts: &[(&str, Option<&str>, &[u8])]) -> Request<Body> {
    let (content_type, body) = common::http::multipart(parts);
    Request::builder()
        .method("POST")
        .uri("/projects/upload")
        .header(header::COOKIE, &caller.cookie)
        .header(header::CONTENT_TYPE, content_type)
        .body(Body::from(body))
        .unwrap()
}

fn fill(path: &str) -> String {
    path.replace("{id}", "1")
        .replace("{token}", "0000")
        .replace("{part}", "indices_1")
        .replace("{file}", "x.mcap")
        .replace("{pair}", "1")
}

/// Labels every pair of the project (one annotator, "left" each time).
async fn label_all(app: &App, pid: i64) {
    let w = annotator(app, pid, "labeler").await;
    let mut n = 0;
    while let Some(p) = app.next_pair(&w, pid, &[]).await.unwrap().pair {
        let req = preflab::app::work::SubmitRequest {
            pair_id: p.pair_id,
            choice: if n % 2 == 0 { preflab::store::Choice::Left } else { preflab::store::Choice::Right },
            skip_reason: None,
            response_ms: 900,
            idempotency_key: format!("all-{n}"),
        };
        app.submit(&w, &req).await.unwrap();
        n += 1;
    }
    assert!(n > 0, "no pair to label");
}

/// Claims the next queued job as a worker that then dies (its 1 ms lease runs out with nothing
/// recorded but `progress`), finishing the fixture's own jobs by hand on the way.
async fn claim_and_die(app: &preflab::app::App, job: i64, progress: Option<serde_json::Value>) {
    loop {
        let c = app.store().claim_job("died", 1).await.unwrap().expect("the job is queued");
        if c.id == job {
            if let Some(p) = progress {
                app.store().heartbeat_job(job, "died", 1, &p).await.unwrap();
            }
            break;
        }
        app.store().finish_job(c.id, preflab::store::JobStatus::Done, None, None).await.unwrap();
    }
    tokio::time::sleep(std::time::Duration::from_millis(20)).await;
}

/// Runs a worker until `job` ends; returns its row.
async fn work_until_ended(app: &std::sync::Arc<preflab::app::App>, job: i64) -> preflab::store::Job {
    use preflab::store::JobStatus;
    let stop = tokio_util::sync::CancellationToken::new();
    let worker = tokio::spawn(preflab::app::jobs::run_worker(app.clone(), "next".into(), stop.clone()));
    let t0 = std::time::Instant::now();
    let j = loop {
        let j = app.store().job(job).await.unwrap();
        if matches!(j.status, JobStatus::Done | JobStatus::Failed | JobStatus::Cancelled)
            || t0.elapsed() > std::time::Duration::from_secs(60)
        {
            break j;
        }
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    };
    stop.cancel();
    worker.await.unwrap();
    j
}

/// A project's pairs as a label file: every pair `copies` times, y = 0, then `tail` appended.
fn label_file(pairs: &[preflab::store::PairRow], copies: usize, tail: &str) -> String {
    let mut out = String::new();
    for i in 0..copies {
        for p in pairs {
            let seg = |(start, len): (i64, i64)| preflab::data::labels::Segment {
                start: start as usize,
                len: len as usize,
            };
            let l =
                preflab::data::labels::Label::by_teacher(seg(p.a), seg(p.b), Some((i % 2) as f64), "file");
            out.push_str(&serde_json::to_string(&l).unwrap());
            out.push('\n');
        }
    }
    out + tail
}

async fn run_jobs_until(
    app: &Arc<App>,
    done: impl Fn(&preflab::store::Job) -> bool,
    job_id: i64,
) -> preflab::store::Job {
    let stop = tokio_util::sync::CancellationToken::new();
    let worker =
        tokio::spawn(preflab::app::jobs::run_worker(app.clone(), "test-worker".into(), stop.clone()));
    let t0 = std::time::Instant::now();
    let job = loop {
        let j = app.store().job(job_id).await.unwrap();
        if done(&j) || t0.elapsed() > std::time::Duration::from_secs(60) {
            break j;
        }
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    };
    stop.cancel();
    worker.await.unwrap();
    job
}
