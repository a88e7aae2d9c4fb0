//! The HTTP layer through the router itself (tower `oneshot`, no socket): every route of the
//! route table against every role, unauthenticated included; CSRF; annotators confined to
//! their own work; bad input answered with a message, never a panic or a 500.

mod common;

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

/// Rows with id 1 of every kind a route can name, all in project 1: a reward version, a
/// relabel, a run and an evaluation (the project, its pairs, its prepare job and the
/// annotator's invite exist already).
async fn one_of_each(app: &App, pid: i64) {
    let v = app
        .store()
        .add_reward_version(&preflab::store::NewRewardVersion {
            project_id: pid,
            job_id: 1,
            parent_id: None,
            mode: "scratch".into(),
            path: "rewards/v1".into(),
            label_count: 0,
            pair_count: 0,
            labels_sha256: String::new(),
            aggregation: "mean".into(),
            heldout_accuracy: None,
            heldout_pairs: 0,
            train_accuracy: 0.5,
            seconds: 0.0,
        })
        .await
        .unwrap();
    let rl = app.store().add_relabel(pid, v.id, 1, "ensemble", "relabels/1.hdf5", 0, None).await.unwrap();
    let run = app
        .store()
        .create_run(
            pid,
            Some(rl.id),
            "dtr",
            "r",
            None,
            |id| ("{}".into(), format!("runs/{id}")),
            |_| serde_json::json!({}),
            3,
        )
        .await
        .unwrap();
    let e = app
        .store()
        .create_evaluation(&run, 1, 0, false, |id| format!("evals/{id}"), |_| serde_json::json!({}), 3)
        .await
        .unwrap();
    assert_eq!((v.id, rl.id, run.id, e.id), (1, 1, 1, 1));
}

#[tokio::test]
async fn every_route_against_every_role_and_membership() {
    use preflab::store::MemberRole;
    let db = TestDb::sqlite();
    let (app, pid) = app_with_project(&db, 4, 1, |_| {}).await;
    assert_eq!(pid, 1);
    let admin = app.store().create_user("root", Role::Admin, None).await.unwrap();
    let worker = annotator(&app, pid, "w1").await;
    one_of_each(&app, pid).await;
    // An outsider: a researcher who owns another project, not this one.
    let outsider = app.store().create_user("otto", Role::Researcher, None).await.unwrap();
    let other = preflab::app::projects::CreateProject::generated("other", "pendulum", 1000, 1);
    app.create_project(other, Some(outsider.id)).await.unwrap();
    let mut members = Vec::new();
    for (name, role) in
        [("vera", MemberRole::Viewer), ("ed", MemberRole::Editor), ("olga", MemberRole::Owner)]
    {
        let u = app.store().create_user(name, Role::Researcher, None).await.unwrap();
        app.store().set_member(pid, u.id, Some(role)).await.unwrap();
        members.push((u, role));
    }
    // (name, user, role in project 1)
    let mut callers: Vec<(&str, Option<&UserRow>, Option<MemberRole>)> = vec![
        ("nobody", None, None),
        ("annotator", Some(&worker), None),
        ("outsider", Some(&outsider), None),
        ("admin", Some(&admin), None),
    ];
    for (u, role) in &members {
        callers.push((u.name.as_str(), Some(u), Some(*role)));
    }
    let table = route_table(1 << 20);
    assert!(table.len() >= 30, "the table is the whole API: {}", table.len());
    let mut checked = 0;
    for (spec, _) in &table {
        if spec.access.need().is_some() {
            assert!(
                preflab::server::auth::scope_of(spec.path, &fill(spec.path)).is_some(),
                "{} needs a project but its path names none",
                spec.path
            );
        }
        for (name, user, member) in &callers {
            // A fresh session per request: /logout ends the one it is called with.
            let caller = match user {
                Some(u) => Some(session(&app, u).await),
                None => None,
            };
            let (status, body) =
                send(&app, request(&spec.method, &fill(spec.path), caller.as_ref(), "{}")).await;
            let allowed = match (user, spec.access) {
                (None, access) => access == Access::Public,
                (Some(u), _) if u.role == Role::Admin => true,
                (Some(u), Access::Member(need)) => {
                    u.role >= Role::Researcher && member.is_some_and(|m| m >= need)
                }
                (Some(u), Access::Work(need)) => {
                    u.role == Role::Annotator || member.is_some_and(|m| m >= need)
                }
                (Some(u), access) => access.allows(u.role),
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
    assert_eq!(checked, table.len() * callers.len());
}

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
async fn an_invite_link_makes_at_most_its_accounts() {
    let db = TestDb::sqlite();
    let (app, pid) = app_with_project(&db, 4, 1, |_| {}).await;
    let olga = owner(&app, pid, "olga").await;
    let c = session(&app, &olga).await;
    let ask = |body: &str| request(&Method::POST, &format!("/api/v1/projects/{pid}/invites"), Some(&c), body);
    let (status, text) = send(&app, ask(r#"{"name": "batch", "max_accounts": 0}"#)).await;
    assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY, "{text}");
    assert!(text.contains("max_accounts = 0"), "{text}");
    let (status, text) = send(&app, ask(r#"{"name": "batch", "max_accounts": 3}"#)).await;
    assert_eq!(status, StatusCode::OK, "{text}");
    let made: serde_json::Value = serde_json::from_str(&text).unwrap();
    assert_eq!(made["invite"]["max_accounts"], 3);
    let token = made["path"].as_str().unwrap().trim_start_matches("/join/").to_string();
    let w7 = app.join_invite(&token, Some("w-7")).await.unwrap().unwrap();
    for _ in 0..2 {
        app.join_invite(&token, None).await.unwrap().unwrap();
    }
    let err = app.join_invite(&token, None).await.unwrap_err();
    assert!(err.to_string().contains("has made its 3 accounts"), "{err}");
    // At the limit the link still signs in whom it made; a new worker id gets the message.
    assert_eq!(app.join_invite(&token, Some("w-7")).await.unwrap().unwrap().id, w7.id);
    let (status, text) =
        send(&app, request(&Method::GET, &format!("/join/{token}?worker_id=w-8"), None, "")).await;
    assert_eq!(status, StatusCode::CONFLICT, "{text}");
    assert!(text.contains("ask the researcher for a new link"), "{text}");
    assert_eq!(app.store().invite(made["invite"]["id"].as_i64().unwrap()).await.unwrap().joined, 3);
    // A link made without a limit has the default.
    let (_, text) = send(&app, ask(r#"{"name": "plain"}"#)).await;
    let plain: serde_json::Value = serde_json::from_str(&text).unwrap();
    assert_eq!(plain["invite"]["max_accounts"], preflab::app::accounts::DEFAULT_INVITE_ACCOUNTS);
}

#[tokio::test]
async fn researchers_see_only_their_projects_and_owners_manage_members() {
    let db = TestDb::sqlite();
    let (app, pid) = app_with_project(&db, 4, 1, |_| {}).await;
    let olga = owner(&app, pid, "olga").await;
    let otto = app.store().create_user("otto", Role::Researcher, None).await.unwrap();
    let (co, ct) = (session(&app, &olga).await, session(&app, &otto).await);
    // A project a researcher creates is theirs; the list shows only the caller's.
    let (s, text) = send(
        &app,
        request(&Method::POST, "/api/v1/projects", Some(&ct), r#"{"name": "otto's", "env": "pendulum", "source": {"kind": "generate", "policy": "medium-replay", "steps": 1000, "seed": 1}}"#),
    )
    .await;
    assert_eq!(s, StatusCode::OK, "{text}");
    let theirs = serde_json::from_str::<serde_json::Value>(&text).unwrap()["project"]["id"].as_i64().unwrap();
    let list = |c| {
        let app = app.clone();
        async move {
            let (_, text) = send(&app, request(&Method::GET, "/api/v1/projects", Some(c), "")).await;
            serde_json::from_str::<Vec<serde_json::Value>>(&text)
                .unwrap()
                .iter()
                .map(|p| p["id"].as_i64().unwrap())
                .collect::<Vec<_>>()
        }
    };
    assert_eq!(list(&co).await, vec![pid]);
    assert_eq!(list(&ct).await, vec![theirs]);
    let (s, page) = send(&app, request(&Method::GET, "/projects", Some(&ct), "")).await;
    assert_eq!(s, StatusCode::OK);
    assert!(page.contains("otto&#39;s"), "{page}");
    assert!(!page.contains(&format!("/projects/{pid}\"")), "another's project is not listed: {page}");
    // Otto cannot read or change olga's project; the message says why.
    let (s, text) =
        send(&app, request(&Method::GET, &format!("/api/v1/projects/{pid}/labels"), Some(&ct), "")).await;
    assert_eq!(s, StatusCode::FORBIDDEN, "{text}");
    assert!(text.contains("not a member of project"), "{text}");
    // Olga makes him a viewer: he reads, and still cannot change.
    let add = |role: &str| {
        request(
            &Method::POST,
            &format!("/api/v1/projects/{pid}/members"),
            Some(&co),
            &format!(r#"{{"name": "otto", "role": "{role}"}}"#),
        )
    };
    let (s, text) = send(&app, add("viewer")).await;
    assert_eq!(s, StatusCode::OK, "{text}");
    assert!(text.contains("\"viewer\""), "{text}");
    let (s, _) =
        send(&app, request(&Method::GET, &format!("/api/v1/projects/{pid}/labels"), Some(&ct), "")).await;
    assert_eq!(s, StatusCode::OK);
    let (s, text) = send(
        &app,
        request(
            &Method::POST,
            &format!("/api/v1/projects/{pid}/settings"),
            Some(&ct),
            r#"{"name": "mine now"}"#,
        ),
    )
    .await;
    assert_eq!(s, StatusCode::FORBIDDEN, "{text}");
    assert!(text.contains("needs the editor role") && text.contains("you are a viewer"), "{text}");
    // A viewer cannot manage members; an annotator cannot be one; the last owner stays.
    let (s, _) = send(
        &app,
        request(
            &Method::POST,
            &format!("/api/v1/projects/{pid}/members"),
            Some(&ct),
            r#"{"name": "otto", "role": "owner"}"#,
        ),
    )
    .await;
    assert_eq!(s, StatusCode::FORBIDDEN);
    let w = annotator(&app, pid, "w").await;
    let body = format!(r#"{{"name": "{}", "role": "viewer"}}"#, w.name);
    let (s, text) =
        send(&app, request(&Method::POST, &format!("/api/v1/projects/{pid}/members"), Some(&co), &body))
            .await;
    assert_eq!(s, StatusCode::UNPROCESSABLE_ENTITY, "{text}");
    assert!(text.contains("is an annotator"), "{text}");
    let (s, text) = send(
        &app,
        request(
            &Method::POST,
            &format!("/api/v1/projects/{pid}/members"),
            Some(&co),
            r#"{"name": "nobody-here", "role": "viewer"}"#,
        ),
    )
    .await;
    assert_eq!(s, StatusCode::UNPROCESSABLE_ENTITY, "{text}");
    assert!(text.contains("no user called"), "{text}");
    let (s, text) = send(
        &app,
        request(
            &Method::POST,
            &format!("/api/v1/projects/{pid}/members"),
            Some(&co),
            r#"{"name": "olga", "role": "remove"}"#,
        ),
    )
    .await;
    assert_eq!(s, StatusCode::CONFLICT, "{text}");
    assert!(text.contains("only owner"), "{text}");
    let (s, text) = send(&app, add("sovereign")).await;
    assert_eq!(s, StatusCode::UNPROCESSABLE_ENTITY, "{text}");
    // Removed, he is out again.
    let (s, _) = send(&app, add("remove")).await;
    assert_eq!(s, StatusCode::OK);
    let (s, _) = send(&app, request(&Method::GET, &format!("/projects/{pid}"), Some(&ct), "")).await;
    assert_eq!(s, StatusCode::FORBIDDEN);
    // The owner's page lists the members and has the form.
    let (_, page) = send(&app, request(&Method::GET, &format!("/projects/{pid}"), Some(&co), "")).await;
    assert!(page.contains("id=\"members\"") && page.contains("/members\""), "{page}");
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
    let r = owner(&app, pid, "rita").await;
    let token = "pfl_test_token";
    app.store().create_api_token(r.id, "t", &token_hash(token)).await.unwrap();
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
        &preflab::app::jobs::PreparePayload { project_id: p2row.id, request: req },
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
    let r = owner(&app, pid, "rita").await;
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
    assert_eq!(app.store().projects().await.unwrap().len(), 1);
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

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_uploaded_d4rl_file_becomes_a_ready_project_through_the_job_worker() {
    let db = TestDb::sqlite();
    let (app, _) = app_with_project(&db, 2, 1, |_| {}).await;
    let r = app.store().create_user("rita", Role::Researcher, None).await.unwrap();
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
        .store()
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
        let p = app.store().project(project.id).await.unwrap();
        if p.status != "preparing" || t0.elapsed() > std::time::Duration::from_secs(60) {
            break p;
        }
        tokio::time::sleep(std::time::Duration::from_millis(100)).await;
    };
    stop.cancel();
    worker.await.unwrap();
    assert_eq!(ready.status, "ready", "{:?}", app.store().project_job(project.id).await.unwrap());
    let dsrow = app.store().dataset(ready.dataset_id.unwrap()).await.unwrap();
    assert_eq!(dsrow.rows, 2000);
    assert_eq!(dsrow.sha256, preflab::data::sha256_file(&file).unwrap(), "the hash of the bytes sent");
    assert!(dsrow.path.starts_with("uploads/"), "{}", dsrow.path);
    let job = app.store().project_job(project.id).await.unwrap().unwrap();
    assert_eq!(job.status, preflab::store::JobStatus::Done);
    // Its pairs draw: the pendulum frames come from the file's qpos/qvel.
    let w = annotator(&app, project.id, "u").await;
    let next = app.next_pair(&w, project.id, &[]).await.unwrap();
    assert_eq!(next.pair.unwrap().left.frames.len(), 25);
    // A researcher's own gold answer.
    let gold = app
        .store()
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
    assert_eq!(app.store().pair(gold.id).await.unwrap().gold_y, Some(0.5));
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
    let r = owner(&app, pid, "rita").await;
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
    let p = app.store().project(pid).await.unwrap();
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
    let admin = app.store().create_user("root", Role::Admin, None).await.unwrap();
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
    let stored = app.store().user_by_name("rita").await.unwrap().unwrap();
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
    app.store().create_signin_link(&token_hash(&token), admin.id, 60_000).await.unwrap();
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
    let r = owner(&app, pid, "rita").await;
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
    let r = app.store().create_user("rita", Role::Researcher, None).await.unwrap();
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
    let payload = preflab::app::jobs::PreparePayload { project_id: p.id, request: req };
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
    app.store().create_user("rita", Role::Researcher, Some(&hash)).await.unwrap();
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
        let c = app.store().claim_job("died", 1).await.unwrap().expect("the upload's job is queued");
        if c.id == job {
            break c;
        }
        // The fixture project's own prepare job, run by hand already.
        app.store().finish_job(c.id, preflab::store::JobStatus::Done, None, None).await.unwrap();
    };
    tokio::time::sleep(std::time::Duration::from_millis(20)).await;
    let stop = tokio_util::sync::CancellationToken::new();
    let worker = tokio::spawn(preflab::app::jobs::run_worker(app.clone(), "next".into(), stop.clone()));
    let t0 = std::time::Instant::now();
    let j = loop {
        let j = app.store().job(claimed.id).await.unwrap();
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
    assert_eq!(app.store().project(p.id).await.unwrap().status, "failed");
    assert!(!uploads.join("u.hdf5").exists(), "a refused upload is deleted");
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

/// Issue 23: an upload whose rows the chosen environment cannot draw was marked ready, and
/// its annotators got only errors. Now its preparation fails and says why.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_upload_that_can_never_be_drawn_is_refused_not_made_ready() {
    use preflab::store::JobStatus;
    let db = TestDb::sqlite();
    let (app, _) = app_with_project(&db, 2, 1, |_| {}).await;
    let uploads = db.dir.path().join("uploads");
    std::fs::create_dir_all(&uploads).unwrap();
    let make = |env: &str, drop_states: bool, file: &str| {
        let cfg = preflab::data::generate::GenerateConfig {
            env: env.into(),
            policy: preflab::data::generate::PolicyKind::Medium,
            steps: 300,
            seed: 2,
        };
        let mut ds = preflab::data::generate::generate(&cfg, &mut |_| {}).unwrap();
        if drop_states {
            (ds.qpos, ds.qvel) = (None, None);
        }
        preflab::data::d4rl::write(&ds, &uploads.join(file), preflab::data::d4rl::Precision::F32).unwrap();
    };
    make("pendulum", true, "no-states.hdf5");
    make("point-maze-umaze", false, "maze.hdf5");
    make("pendulum", false, "fine.hdf5");
    for (file, env, want) in [
        ("no-states.hdf5", "pendulum", Some("no infos/qpos")),
        ("maze.hdf5", "pendulum", Some("cannot be drawn as pendulum")),
        ("fine.hdf5", "pendulum", None),
    ] {
        let mut req = preflab::app::projects::CreateProject::generated(file, env, 300, 1);
        req.source =
            preflab::app::projects::Source::Upload { path: format!("uploads/{file}"), name: file.into() };
        let (p, job) = app.create_project(req, None).await.unwrap();
        let j = work_until_ended(&app, job).await;
        let status = app.store().project(p.id).await.unwrap().status;
        match want {
            Some(why) => {
                assert_eq!((j.status, status.as_str()), (JobStatus::Failed, "failed"), "{file}: {j:?}");
                let err = j.error.unwrap();
                assert!(err.contains(why) && err.contains("cannot be drawn"), "{file}: {err}");
                assert!(
                    !err.contains(&*db.dir.path().to_string_lossy()),
                    "{file}: the message names a server path: {err}"
                );
            }
            None => assert_eq!((j.status, status.as_str()), (JobStatus::Done, "ready"), "{file}: {j:?}"),
        }
    }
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

/// Issue 23: a cancel asked for while a project's file was read was ignored. A read is not
/// cut (it is bounded now), but the cancel stops the preparation when the read returns.
#[tokio::test]
async fn a_cancel_during_a_projects_reading_stops_it_when_the_read_returns() {
    let db = TestDb::sqlite();
    let (app, _) = app_with_project(&db, 2, 1, |_| {}).await;
    let req = preflab::app::projects::CreateProject::generated("c", "pendulum", 1000, 1);
    let (p, _) = app.create_project(req.clone(), None).await.unwrap();
    let payload = preflab::app::jobs::PreparePayload { project_id: p.id, request: req };
    // The cancel arrives while the dataset is made: the first look says go, every later one stop.
    let looks = std::sync::atomic::AtomicUsize::new(0);
    let asked = || looks.fetch_add(1, std::sync::atomic::Ordering::SeqCst) > 0;
    let err = app.prepare_project_until(&payload, &|_, _| {}, &asked).await.unwrap_err().to_string();
    assert!(err.contains("preparation cancelled"), "{err}");
    assert!(app.store().project(p.id).await.unwrap().dataset_id.is_some(), "the read finished");
    assert!(app.store().pairs(p.id).await.unwrap().is_empty(), "no pair was built after the cancel");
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
async fn the_csrf_token_travels_in_bodies_only_and_a_cut_off_upload_leaves_no_file() {
    let db = TestDb::sqlite();
    let (app, _) = app_with_project(&db, 2, 1, |_| {}).await;
    let r = app.store().create_user("rita", Role::Researcher, None).await.unwrap();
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

/// Issue 23: uploads were cut at the request time limit (2 GiB needed 34 MB/s) and left their
/// partial file. Now an upload may take as long as it keeps sending; one that stalls is cut
/// and leaves nothing; a crash's partial file is swept at the next start.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_upload_is_limited_by_idle_time_not_total_time_and_leaves_no_partial_file() {
    use futures_util::StreamExt;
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
    config.request_timeout = std::time::Duration::from_millis(1000);
    config.upload_idle = std::time::Duration::from_millis(400);
    let app = Arc::new(App::new(store, config));
    let r = app.store().create_user("rita", Role::Researcher, None).await.unwrap();
    let c = session(&app, &r).await;
    // The form in 12 pieces, `gap` apart; `stall` more after the 6th.
    let upload = |name: &str, gap: u64, stall: u64| {
        let b = "Zz";
        let mut body = format!(
            "--{b}\r\nContent-Disposition: form-data; name=\"csrf\"\r\n\r\n{}\r\n--{b}\r\nContent-Disposition: form-data; name=\"name\"\r\n\r\n{name}\r\n--{b}\r\nContent-Disposition: form-data; name=\"env\"\r\n\r\npendulum\r\n--{b}\r\nContent-Disposition: form-data; name=\"file\"; filename=\"p.hdf5\"\r\n\r\n",
            c.csrf
        )
        .into_bytes();
        body.extend_from_slice(&bytes);
        body.extend(format!("\r\n--{b}--\r\n").into_bytes());
        let piece = body.len().div_ceil(12);
        let pieces: Vec<Vec<u8>> = body.chunks(piece).map(<[u8]>::to_vec).collect();
        let stream =
            futures_util::stream::iter(pieces.into_iter().enumerate()).then(move |(i, p)| async move {
                let wait = gap + if i == 6 { stall } else { 0 };
                tokio::time::sleep(std::time::Duration::from_millis(wait)).await;
                Ok::<_, std::io::Error>(axum::body::Bytes::from(p))
            });
        Request::builder()
            .method("POST")
            .uri("/projects/upload")
            .header(header::COOKIE, &c.cookie)
            .header(header::CONTENT_TYPE, format!("multipart/form-data; boundary={b}"))
            .body(Body::from_stream(stream))
            .unwrap()
    };
    let folder = db.dir.path().join(app.upload_dir(r.id));
    let files = || -> Vec<String> {
        std::fs::read_dir(&folder)
            .map(|d| d.filter_map(Result::ok).map(|e| e.file_name().to_string_lossy().into_owned()).collect())
            .unwrap_or_default()
    };
    // 12 pieces 150 ms apart: 1.8 s in all, past the 1 s request limit, never idle 400 ms.
    let t0 = std::time::Instant::now();
    let (status, text) = send(&app, upload("slow", 150, 0)).await;
    assert!(t0.elapsed() > std::time::Duration::from_millis(1500));
    assert_eq!(status, StatusCode::SEE_OTHER, "a slow upload that keeps sending is taken: {text}");
    let kept = files();
    assert_eq!(kept.len(), 1, "{kept:?}");
    assert!(kept[0].ends_with(".hdf5"), "{kept:?}");
    // Silent for 700 ms mid-file: cut, named, and no file of it stays.
    let (status, text) = send(&app, upload("stalled", 10, 700)).await;
    assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY, "{text}");
    assert!(text.contains("the upload stalled: nothing arrived for"), "{text}");
    assert_eq!(files(), kept, "the stalled upload left a file");
    // A partial file a crash left is deleted when the server starts; kept files stay.
    std::fs::write(folder.join("dead.hdf5.part"), b"\x89HDF\r\n\x1a\n...").unwrap();
    assert_eq!(app.sweep_partial_uploads(), 1);
    assert_eq!(files(), kept);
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
    let rita = app.store().create_user("rita", Role::Researcher, None).await.unwrap();
    let sam = app.store().create_user("sam", Role::Researcher, None).await.unwrap();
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
