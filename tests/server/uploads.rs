//! Uploaded datasets: from the upload to a ready project, and every way an upload can go wrong
//! (a crash while reading, undrawable rows, a cancel, a stall, a cut-off body, the space quota).

use super::*;

/// A generated pendulum dataset written as a D4RL file at `path`; its bytes.
fn pendulum_file(path: &std::path::Path, steps: usize, seed: u64) -> Vec<u8> {
    let cfg = preflab::data::generate::GenerateConfig {
        env: "pendulum".into(),
        policy: preflab::data::generate::PolicyKind::Medium,
        steps,
        seed,
    };
    let ds = preflab::data::generate::generate(&cfg, &mut |_| {}).unwrap();
    preflab::data::d4rl::write(&ds, path, preflab::data::d4rl::Precision::F32).unwrap();
    std::fs::read(path).unwrap()
}

/// An app on `db` with its default settings changed by `set`.
async fn app_configured(db: &TestDb, set: impl FnOnce(&mut preflab::app::AppConfig)) -> Arc<App> {
    let store = preflab::store::Store::connect(&db.url).await.unwrap();
    let mut config = preflab::app::AppConfig::new(db.dir.path());
    set(&mut config);
    Arc::new(App::new(store, config))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_uploaded_d4rl_file_becomes_a_ready_project_through_the_job_worker() {
    let db = TestDb::sqlite();
    let (app, _) = app_with_project(&db, 2, 1, |_| {}).await;
    let r = app.store().create_user("rita", Role::Researcher, None).await.unwrap();
    let cr = session(&app, &r).await;
    let file = db.dir.path().join("upload-src.hdf5");
    let bytes = pendulum_file(&file, 2000, 5);
    let req = upload_request(
        &cr,
        &[
            ("csrf", None, cr.csrf.as_bytes()),
            ("name", None, b"uploaded pendulum"),
            ("env", None, b"pendulum"),
            ("segment_len", None, b"25"),
            ("labels_per_pair", None, b"2"),
            ("file", Some("p.hdf5"), &bytes),
        ],
    );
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

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_upload_whose_reading_killed_the_server_is_not_read_again() {
    let db = TestDb::sqlite();
    let (app, _) = app_with_project(&db, 2, 1, |_| {}).await;
    let uploads = db.dir.path().join("uploads");
    std::fs::create_dir_all(&uploads).unwrap();
    pendulum_file(&uploads.join("u.hdf5"), 300, 2);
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
    let bytes = pendulum_file(&db.dir.path().join("src.hdf5"), 2000, 4);
    let app = app_configured(&db, |config| {
        config.request_timeout = std::time::Duration::from_millis(1000);
        config.upload_idle = std::time::Duration::from_millis(400);
    })
    .await;
    let r = app.store().create_user("rita", Role::Researcher, None).await.unwrap();
    let c = session(&app, &r).await;
    // The form in 12 pieces, `gap` apart; `stall` more after the 6th.
    let upload = |name: &str, gap: u64, stall: u64| {
        let (content_type, body) = common::http::multipart(&[
            ("csrf", None, c.csrf.as_bytes()),
            ("name", None, name.as_bytes()),
            ("env", None, b"pendulum"),
            ("file", Some("p.hdf5"), &bytes),
        ]);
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
            .header(header::CONTENT_TYPE, content_type)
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
    let bytes = pendulum_file(&db.dir.path().join("src.hdf5"), 2000, 4);
    let app = app_configured(&db, |config| config.max_upload_space_bytes = bytes.len() as u64 * 3 / 2).await;
    let upload = |c: &Caller, name: &str| {
        upload_request(
            c,
            &[
                ("csrf", None, c.csrf.as_bytes()),
                ("name", None, name.as_bytes()),
                ("env", None, b"pendulum"),
                ("file", Some("p.hdf5"), &bytes),
            ],
        )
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
