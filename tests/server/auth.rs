//! Staff sign-in (passwords, one-time links, back-off) and invite links.

use super::*;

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
