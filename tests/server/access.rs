//! Every route against every role and membership, CSRF, annotators confined to their own
//! work, bad input answered with a message, the security headers, no server path named.

use super::*;

/// A job no worker knows (the fixtures here never run it).
fn noop_job() -> preflab::store::NewJob {
    preflab::store::NewJob { kind: "noop", payload: serde_json::json!({}), max_attempts: 3 }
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
            &preflab::store::NewRun {
                project_id: pid,
                relabel_id: Some(rl.id),
                algo: "dtr",
                name: "r",
                created_by: None,
            },
            |id| ("{}".into(), format!("runs/{id}")),
            |_| noop_job(),
        )
        .await
        .unwrap();
    let e = app
        .store()
        .create_evaluation(&run, 1, 0, false, |id| format!("evals/{id}"), |_| noop_job())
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
    assert_eq!(
        send(&app, form_request("/logout", &c, format!("csrf={}", c.csrf))).await.0,
        StatusCode::SEE_OTHER
    );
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
    let long_env = format!(
        r#"{{"name":"x","env":"gym:{}","source":{{"kind":"generate","policy":"medium","steps":5000,"seed":0}}}}"#,
        "H".repeat(300)
    );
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
        // Issue 37: an environment id that could never start is refused at creation (a
        // newline, 300 characters), not later by the preparation job.
        (
            Method::POST,
            "/api/v1/projects".into(),
            &cr,
            r#"{"name":"x","env":"gym:Hopper-v4\nimport os","source":{"kind":"generate","policy":"medium","steps":5000,"seed":0}}"#,
            StatusCode::UNPROCESSABLE_ENTITY,
            "1 to 200 letters",
        ),
        (
            Method::POST,
            "/api/v1/projects".into(),
            &cr,
            &long_env,
            StatusCode::UNPROCESSABLE_ENTITY,
            "unknown environment",
        ),
        // A query string that does not parse is a JSON error too (axum's is plain text).
        (
            Method::GET,
            format!("/api/v1/projects/{pid}/stitching?evaluations=1&evaluations=2"),
            &cr,
            "",
            StatusCode::BAD_REQUEST,
            "\"error\":\"the query string",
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
    let req = upload_request(
        &cr,
        &[
            ("csrf", None, cr.csrf.as_bytes()),
            ("name", None, b"bad"),
            ("file", Some("x.hdf5"), b"not an hdf5 file"),
        ],
    );
    let (s, text) = send(&app, req).await;
    assert_eq!(s, StatusCode::UNPROCESSABLE_ENTITY, "{text}");
    assert!(text.contains("not HDF5"), "{text}");
    assert_eq!(app.store().projects().await.unwrap().len(), 1);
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

    // Issue 37: two tabs' forms, both made from the current version. Tab Y sets k = 3; tab X,
    // older, renames and sends its k = 2: refused, naming what changed, and Y's k stays.
    let version = app.store().project(pid).await.unwrap().settings_version;
    let form = |name: &str, k: i64| {
        format!(
            "csrf={}&version={version}&name={name}&instructions=x&labels_per_pair={k}&gold_share=0&repeat_share=0\
             &lease_seconds=60&completion_code=DONE-1&sampler=uniform&retrain_every=0&aggregation=mean",
            cr.csrf
        )
    };
    let settings = format!("/projects/{pid}/settings");
    let (s, text) = send(&app, form_request(&settings, &cr, form("renamed", 3))).await;
    assert_eq!(s, StatusCode::SEE_OTHER, "{text}");
    let (s, page) =
        send(&app, request(&Method::GET, &format!("/projects/{pid}?saved=settings"), Some(&cr), "")).await;
    assert_eq!(s, StatusCode::OK);
    assert!(page.contains(&format!("Saved: version {}", version + 1)), "a save says so");
    let (s, text) = send(&app, form_request(&settings, &cr, form("tab-x", 2))).await;
    assert_eq!(s, StatusCode::CONFLICT, "{text}");
    assert!(
        text.contains("changed since this form was loaded") && text.contains("k is 3 (this form: 2)"),
        "{text}"
    );
    let p = app.store().project(pid).await.unwrap();
    assert_eq!((p.settings.name.as_str(), p.settings.labels_per_pair), ("renamed", 3), "nothing reverted");
    assert_eq!(p.settings_version, version + 1);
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

/// Issue 25: a run form the app refuses comes back on the dashboard with the reason inline
/// and every input as it was typed (it answered a bare 422 page, and the form was lost).
#[tokio::test]
async fn a_refused_run_form_comes_back_with_its_message_and_inputs() {
    let db = TestDb::sqlite();
    let (app, pid) = app_with_project(&db, 4, 1, |_| {}).await;
    let r = owner(&app, pid, "rita").await;
    let c = session(&app, &r).await;
    let body = format!(
        "csrf={}&algo=dtr&relabel_id=ground-truth&name=my+sweep&steps=1234&seed=7&eval_every=&eval_episodes=3\
         &checkpoint_every=&dtr.selection=best&dtr.eta_max=0.3",
        c.csrf
    );
    let (status, page) = send(&app, form_request(&format!("/projects/{pid}/runs"), &c, body)).await;
    assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY, "{page}");
    assert!(page.contains(r#"id="run-form-error""#), "the reason is on the form");
    assert!(page.contains("selection"), "it names the field");
    for kept in [
        r#"name="name" placeholder="optional" value="my sweep""#,
        r#"name="steps" type="number" min="1" value="1234""#,
        r#"name="seed" type="number" min="0" value="7""#,
        r#"max="1000" value="3""#,
        // An enum field is a select; the refused name stays chosen in it.
        r#"<option>softmax</option><option selected>best</option></select>"#,
        r#"name="dtr.eta_max" value="0.3""#,
    ] {
        assert!(page.contains(kept), "the input {kept} is kept");
    }
    assert!(
        page.contains(r#"<details class="config" data-algo="dtr" open>"#),
        "the learner's fields are open"
    );
    assert!(app.store().runs(pid).await.unwrap().is_empty(), "nothing was launched");
    // Issue 38: the data chosen stays chosen (the select came back on the newest relabel), and
    // the live feed may not move it; the message is at the top, the Runs section shown.
    assert!(page.contains(r#"<option value="ground-truth" selected>"#), "the data chosen is kept");
    assert!(page.contains(r#"data-part="run-data" data-touched="1""#), "{page}");
    assert!(page.contains(r#"id="refused" role="alert">Not launched: "#), "the message is at the top");
    assert!(
        page.contains(r#"<div data-pane="runs">"#) && page.contains(r#"<div data-pane="overview" hidden>"#)
    );
    // The address the refused form left loads (it answered 405), as the Runs section.
    let (s, runs) = send(&app, request(&Method::GET, &format!("/projects/{pid}/runs"), Some(&c), "")).await;
    assert_eq!(s, StatusCode::OK, "{runs}");
    assert!(runs.contains(r#"<div data-pane="runs">"#) && !runs.contains(r#"id="refused""#));
    // The page's script asks for JSON: the refusal names its field, nothing navigates.
    let json_form = |body: String| {
        let mut r = form_request(&format!("/projects/{pid}/runs"), &c, body);
        r.headers_mut().insert(header::ACCEPT, "application/json".parse().unwrap());
        r
    };
    let too_many = format!("csrf={}&algo=td3bc&relabel_id=ground-truth&steps=99999999", c.csrf);
    let (s, answer) = send(&app, json_form(too_many)).await;
    assert_eq!(s, StatusCode::UNPROCESSABLE_ENTITY, "{answer}");
    let answer: serde_json::Value = serde_json::from_str(&answer).unwrap();
    assert_eq!(answer["field"], "steps", "{answer}");
    assert!(answer["error"].as_str().unwrap().starts_with("steps 99999999: must be 1 to"), "{answer}");
    let not_a_number = format!("csrf={}&algo=td3bc&relabel_id=ground-truth&steps=5&seed=x", c.csrf);
    let (s, answer) = send(&app, json_form(not_a_number)).await;
    assert_eq!(s, StatusCode::BAD_REQUEST, "{answer}");
    assert!(answer.contains(r#""field":"seed""#), "{answer}");
    assert!(app.store().runs(pid).await.unwrap().is_empty(), "nothing was launched");
    let good = format!("csrf={}&algo=td3bc&relabel_id=ground-truth&steps=5", c.csrf);
    let (s, answer) = send(&app, json_form(good.clone())).await;
    assert_eq!(s, StatusCode::OK, "{answer}");
    let answer: serde_json::Value = serde_json::from_str(&answer).unwrap();
    assert_eq!(answer["ok"], true);
    assert!(answer["message"].as_str().unwrap().starts_with(&format!("Run {} launched", answer["run_id"])));
    // Without a script a good form still launches, and goes back to the Runs section.
    let router = router(AppState { app: app.clone(), secure_cookies: false });
    let res = router.clone().oneshot(form_request(&format!("/projects/{pid}/runs"), &c, good)).await.unwrap();
    assert_eq!(res.status(), StatusCode::SEE_OTHER);
    assert_eq!(res.headers()[header::LOCATION], format!("/projects/{pid}/runs#runs").as_str());
    assert_eq!(app.store().runs(pid).await.unwrap().len(), 2);
    // Every form's address answers GET with its section.
    for (path, to) in [
        ("invites", "crowd"),
        ("import", "crowd"),
        ("import/uni-rlhf", "crowd"),
        ("members", "settings"),
        ("reward-versions", "reward"),
        ("relabels", "reward"),
    ] {
        let mut req = request(&Method::GET, &format!("/projects/{pid}/{path}"), Some(&c), "");
        *req.method_mut() = Method::GET;
        let res = router.clone().oneshot(req).await.unwrap();
        assert_eq!(res.status(), StatusCode::SEE_OTHER, "{path}");
        assert_eq!(res.headers()[header::LOCATION], format!("/projects/{pid}/{to}").as_str(), "{path}");
    }
    for section in ["crowd", "reward", "runs", "settings"] {
        let (s, page) =
            send(&app, request(&Method::GET, &format!("/projects/{pid}/{section}"), Some(&c), "")).await;
        assert_eq!(s, StatusCode::OK, "{section}");
        assert!(page.contains(&format!(r#"<div data-pane="{section}">"#)), "{section} is the pane shown");
        assert!(page.contains(&format!(r#"data-tab="{section}" aria-current="page""#)), "{section}");
    }
}

/// Issue 38: each form of the workspace answers the page's script in JSON (what was done, or a
/// refusal naming the field) and a browser without one with a page on the form's section.
#[tokio::test]
async fn the_workspace_forms_answer_json_to_the_script_and_pages_without_one() {
    let db = TestDb::sqlite();
    let (app, pid) = app_with_project(&db, 4, 1, |_| {}).await;
    let r = owner(&app, pid, "rita").await;
    let c = session(&app, &r).await;
    let post = |path: &str, body: String, json: bool| {
        let mut req = form_request(path, &c, body);
        if json {
            req.headers_mut().insert(header::ACCEPT, "application/json".parse().unwrap());
        }
        req
    };
    let invites = format!("/projects/{pid}/invites");
    let (s, answer) =
        send(&app, post(&invites, format!("csrf={}&name=batch+1&max_accounts=", c.csrf), true)).await;
    assert_eq!(s, StatusCode::OK, "{answer}");
    let answer: serde_json::Value = serde_json::from_str(&answer).unwrap();
    assert!(answer["link"].as_str().unwrap().contains("/join/"), "the link, shown once: {answer}");
    let (s, answer) =
        send(&app, post(&invites, format!("csrf={}&name=b2&max_accounts=x", c.csrf), true)).await;
    assert_eq!(s, StatusCode::BAD_REQUEST);
    assert!(answer.contains(r#""field":"max_accounts""#), "{answer}");
    // Without a script: the Crowd section with the message beside the form and the name kept.
    let (s, page) =
        send(&app, post(&invites, format!("csrf={}&name=b2&max_accounts=x", c.csrf), false)).await;
    assert_eq!(s, StatusCode::BAD_REQUEST);
    assert!(page.contains(r#"<div data-pane="crowd">"#), "{page}");
    assert!(
        page.contains(r#"value="b2""#)
            && page.contains(r#"<output class="result error" role="alert">max_accounts"#)
    );
    // Settings: a refusal names the field in words ("completion code ..."), a save its version.
    let settings = format!("/projects/{pid}/settings");
    let version = app.store().project(pid).await.unwrap().settings_version;
    let form = |code: &str| {
        format!(
            "csrf={}&version={version}&name=p&instructions=x&labels_per_pair=2&gold_share=0&repeat_share=0\
             &lease_seconds=60&completion_code={code}&sampler=uniform&retrain_every=7&aggregation=mean",
            c.csrf
        )
    };
    let (s, answer) = send(&app, post(&settings, form(&"x".repeat(120)), true)).await;
    assert_eq!(s, StatusCode::UNPROCESSABLE_ENTITY, "{answer}");
    assert!(answer.contains(r#""field":"completion_code""#), "{answer}");
    let (s, page) = send(&app, post(&settings, form(&"x".repeat(120)), false)).await;
    assert_eq!(s, StatusCode::UNPROCESSABLE_ENTITY);
    assert!(
        page.contains(r#"<div data-pane="settings">"#) && page.contains(&"x".repeat(120)),
        "kept as typed"
    );
    let (s, answer) = send(&app, post(&settings, form("DONE"), true)).await;
    assert_eq!(s, StatusCode::OK, "{answer}");
    assert!(answer.contains(&format!(r#""settings_version":{}"#, version + 1)), "{answer}");
    assert_eq!(app.store().project(pid).await.unwrap().settings.retrain_every, 7);
    // Retrain with no labels, relabel with no version: refused, in words, on the Reward section.
    let (s, answer) =
        send(&app, post(&format!("/projects/{pid}/relabels"), format!("csrf={}", c.csrf), true)).await;
    assert_eq!(s, StatusCode::BAD_REQUEST, "{answer}");
    assert!(answer.contains(r#""field":"reward_version_id""#), "{answer}");
    let (s, page) =
        send(&app, post(&format!("/projects/{pid}/relabels"), format!("csrf={}", c.csrf), false)).await;
    assert_eq!(s, StatusCode::BAD_REQUEST);
    assert!(page.contains(r#"<div data-pane="reward">"#), "{page}");
    // A member: said in words; an unknown role refused naming it.
    let members = format!("/projects/{pid}/members");
    let (s, answer) = send(&app, post(&members, format!("csrf={}&name=rita&role=boss", c.csrf), true)).await;
    assert_eq!(s, StatusCode::UNPROCESSABLE_ENTITY, "{answer}");
    let answer: serde_json::Value = serde_json::from_str(&answer).unwrap();
    assert!(answer["error"].as_str().unwrap().starts_with("role \"boss\""), "{answer}");
    assert_eq!(answer["field"], "role");
}

/// Issue 38: a refused annotator is named as their page names them, not by the account name
/// an invite made up for them.
#[tokio::test]
async fn the_403_page_names_an_annotator_as_their_header_does() {
    let db = TestDb::sqlite();
    let (app, _) = app_with_project(&db, 2, 1, |_| {}).await;
    let a = app.store().create_user("i1-59871138", Role::Annotator, None).await.unwrap();
    let c = session(&app, &a).await;
    let (s, page) = send(&app, request(&Method::GET, "/projects", Some(&c), "")).await;
    assert_eq!(s, StatusCode::FORBIDDEN, "{page}");
    assert!(page.contains(&format!("signed in as annotator {} (annotator)", a.id)), "{page}");
    assert!(!page.contains("i1-59871138"), "{page}");
}

/// Issue 38: a project with no finished run of a learner yet still estimates a run's time,
/// from the newest finished run of that learner on the server (it said "no pace").
#[tokio::test]
async fn a_new_project_estimates_from_another_projects_finished_run() {
    use preflab::app::runs::LaunchRun;
    use preflab::learn::pipeline::{Algo, RewardSource};
    let db = TestDb::sqlite();
    let (app, first) = app_with_project(&db, 4, 1, |_| {}).await;
    let mut req = preflab::app::projects::CreateProject::generated("second", "point-maze-umaze", 3000, 1);
    (req.initial_pairs, req.practice_pairs, req.gold_pairs, req.segment_len) = (4, 0, 0, 20);
    let (second, _) = app.create_project(req.clone(), None).await.unwrap();
    let payload = preflab::app::jobs::PreparePayload { project_id: second.id, request: req };
    app.prepare_project(&payload, &|_, _| {}).await.unwrap();
    let launch = LaunchRun {
        algo: Algo::Td3bc,
        name: String::new(),
        relabel_id: None,
        reward: RewardSource::GroundTruth,
        steps: Some(100),
        seed: 0,
        preset: None,
        config: serde_json::Map::new(),
        eval_every: None,
        eval_episodes: None,
        checkpoint_every: None,
    };
    let run = app.launch_run(first, &launch, None).await.unwrap();
    let summary = serde_json::json!({"steps": 100, "train_seconds": 10.0, "eval_seconds": 2.0});
    app.store().set_run_summary(run.id, &summary).await.unwrap();
    let r = owner(&app, second.id, "rita").await;
    let c = session(&app, &r).await;
    let (s, page) =
        send(&app, request(&Method::GET, &format!("/projects/{}/runs", second.id), Some(&c), "")).await;
    assert_eq!(s, StatusCode::OK);
    let said = format!(
        "at the pace of run {} of project {first} on this server, with its own config (0.120 s a step",
        run.id
    );
    assert!(page.contains(&said), "{said} in {page}");
    assert!(page.contains("no dtr run has finished on this server yet"), "{page}");
}
