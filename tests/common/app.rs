//! Helpers of the app tests: a throwaway database of each kind (SQLite in a temp dir, a
//! PostgreSQL database created and dropped per test on 127.0.0.1:5432), and a small project.
#![allow(dead_code)]

use preflab::app::jobs::PreparePayload;
use preflab::app::projects::CreateProject;
use preflab::app::{App, AppConfig};
use preflab::store::Store;
use std::sync::Arc;

/// The server every PostgreSQL test database is made on (`TEST_PG_URL` overrides).
pub fn pg_admin_url() -> String {
    std::env::var("TEST_PG_URL").unwrap_or_else(|_| "postgres://postgres@127.0.0.1:5432/test".into())
}

/// A database for one test.
pub struct TestDb {
    /// Connect here.
    pub url: String,
    /// `sqlite` or `postgres`.
    pub kind: &'static str,
    /// Data dir (and the SQLite file).
    pub dir: tempfile::TempDir,
    pg_name: Option<String>,
}

impl TestDb {
    /// A fresh SQLite file.
    pub fn sqlite() -> TestDb {
        TestDb::sqlite_in(tempfile::tempdir().unwrap())
    }

    /// A fresh SQLite file in `dir` (a folder on a filesystem the test chose).
    pub fn sqlite_in(dir: tempfile::TempDir) -> TestDb {
        let url = format!("sqlite://{}?mode=rwc", dir.path().join("preflab.db").display());
        TestDb { url, kind: "sqlite", dir, pg_name: None }
    }

    /// A fresh PostgreSQL database, or `None` (with a loud note) when no server answers
    /// outside CI; under `CI=true` a missing server fails the test.
    pub async fn postgres() -> Option<TestDb> {
        let admin = pg_admin_url();
        let (url, name) = match preflab::store::scratch::create_pg_database(&admin, "preflab_test").await {
            Ok(made) => made,
            Err(e) if std::env::var("CI").as_deref() == Ok("true") => {
                panic!("PostgreSQL at {admin} is needed under CI: {e}")
            }
            Err(e) => {
                eprintln!("SKIPPED the PostgreSQL half: no server at {admin} ({e})");
                return None;
            }
        };
        Some(TestDb { url, kind: "postgres", dir: tempfile::tempdir().unwrap(), pg_name: Some(name) })
    }

    /// Both kinds (PostgreSQL when available).
    pub async fn both() -> Vec<TestDb> {
        let mut v = vec![TestDb::sqlite()];
        v.extend(TestDb::postgres().await);
        v
    }
}

impl Drop for TestDb {
    fn drop(&mut self) {
        let Some(name) = self.pg_name.take() else { return };
        let admin = pg_admin_url();
        // Drop runs inside a tokio test; a plain thread with its own runtime does the async work.
        let _ = std::thread::spawn(move || {
            let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
            rt.block_on(async move {
                let _ = preflab::store::scratch::drop_pg_database(&admin, &name).await;
            })
        })
        .join();
    }
}

/// An app on `db` with a prepared point-maze project: `pairs` query pairs, `k` labels each,
/// no gold, practice or repeats unless asked; refills off (the project stays this size).
pub async fn app_with_project(
    db: &TestDb,
    pairs: usize,
    k: i64,
    tweak: impl FnOnce(&mut CreateProject),
) -> (Arc<App>, i64) {
    let store = Store::connect(&db.url).await.unwrap();
    let mut cfg = AppConfig::new(db.dir.path());
    cfg.max_query_pairs = pairs;
    let app = Arc::new(App::new(store, cfg));
    let mut req = CreateProject::generated("test", "point-maze-umaze", 3000, 1);
    req.initial_pairs = pairs;
    req.labels_per_pair = k;
    req.gold_share = 0.0;
    req.repeat_share = 0.0;
    req.practice_pairs = 0;
    req.gold_pairs = 0;
    req.segment_len = 20;
    tweak(&mut req);
    let (p, _job) = app.create_project(req.clone(), None).await.unwrap();
    app.prepare_project(&PreparePayload { project_id: p.id, request: req }, &|_, _| {}).await.unwrap();
    (app, p.id)
}

/// An annotator of `project_id` (through a fresh invite).
pub async fn annotator(app: &App, project_id: i64, ext: &str) -> preflab::store::UserRow {
    let token = preflab::app::random_token();
    app.store().create_invite(project_id, "t", &preflab::app::token_hash(&token), 500).await.unwrap();
    app.store().join_invite(&preflab::app::token_hash(&token), Some(ext)).await.unwrap().unwrap()
}

/// A `preflab serve` child on `db` (port 0, no demo, `extra` flags added), and the JSON of
/// its first stdout line (`url`, `admin_link`).
pub fn serve(db: &TestDb, extra: &[&str]) -> (std::process::Child, serde_json::Value) {
    use std::io::BufRead;
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_preflab"))
        .args(["serve", "--addr", "127.0.0.1:0", "--no-demo", "--database-url", &db.url, "--data-dir"])
        .arg(db.dir.path())
        .args(extra)
        // Its warnings and errors reach the test's output; its access log does not.
        .env("PREFLAB_LOG", "warn")
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::inherit())
        .spawn()
        .unwrap();
    let mut line = String::new();
    std::io::BufReader::new(child.stdout.take().unwrap()).read_line(&mut line).unwrap();
    let v = serde_json::from_str(&line).unwrap_or_else(|e| panic!("{e}: {line:?}"));
    (child, v)
}

/// A researcher called `name` who owns `project_id`.
pub async fn owner(app: &App, project_id: i64, name: &str) -> preflab::store::UserRow {
    let u = app.store().create_user(name, preflab::store::Role::Researcher, None).await.unwrap();
    app.store().set_member(project_id, u.id, Some(preflab::store::MemberRole::Owner)).await.unwrap();
    u
}
