//! The application: projects, crowd work, jobs and exports, between the HTTP layer (which
//! parses, authorizes and renders) and the store (SQL) and learning core (data, envs, learn).
//! Nothing here knows HTTP.

pub mod accounts;
pub mod downloads;
pub mod evaluations;
pub mod export;
pub mod frames;
pub mod imports;
pub mod inspect;
pub mod jobs;
pub mod label_browser;
pub mod label_value;
pub mod live;
pub mod members;
pub mod projects;
pub mod relabels;
pub mod rewards;
pub mod run_home;
pub mod runs;
pub mod signin;
pub mod stats;
pub mod uploads;
pub mod view_limits;
pub mod work;

use crate::data::Dataset;
// The rows and enums the app answers with, so callers (the HTTP layer) name the app, not the
// store.
pub use crate::store::{
    ApiTokenRow, DatasetRow, InviteRow, Job, JobStatus, LabelImportRow, LabelRow, PairRow, Person,
    ProjectRow, RelabelRow, RewardVersionRow, Role, UserRow,
};
use crate::store::{Store, StoreError};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

/// What can go wrong in a request, by what the caller should be told.
#[derive(Debug, thiserror::Error)]
pub enum AppError {
    /// No such thing, or not yours to see.
    #[error("{0}")]
    NotFound(String),
    /// Signed in but not allowed.
    #[error("{0}")]
    Forbidden(String),
    /// Bad input; the message names the problem.
    #[error("{0}")]
    Invalid(String),
    /// Conflicts with the stored state.
    #[error("{0}")]
    Conflict(String),
    /// Our fault; logged, shown as a generic message.
    #[error("internal error: {0}")]
    Internal(String),
    /// The server cannot store anything now (its disk is full); nothing was saved.
    #[error("{0}")]
    Unavailable(String),
}

impl From<StoreError> for AppError {
    fn from(e: StoreError) -> Self {
        match e {
            StoreError::NotFound(m) => AppError::NotFound(format!("{m} not found")),
            StoreError::Conflict(m) => AppError::Conflict(m),
            StoreError::Invalid(m) => AppError::Invalid(m),
            StoreError::Db(e) if crate::store::is_storage_full(&e) => {
                tracing::error!("the database cannot write: {e}");
                AppError::Unavailable(
                    "the server cannot store anything now (its disk is full), so nothing was saved: try again later"
                        .into(),
                )
            }
            other => AppError::Internal(other.to_string()),
        }
    }
}

impl From<crate::data::Error> for AppError {
    fn from(e: crate::data::Error) -> Self {
        AppError::Invalid(e.to_string())
    }
}

impl From<crate::learn::Error> for AppError {
    fn from(e: crate::learn::Error) -> Self {
        use crate::learn::Error as L;
        match e {
            // What the request asked for cannot be trained, sampled or read: the caller's to fix.
            L::Invalid(m) => AppError::Invalid(m),
            L::Data(e) => AppError::Invalid(e.to_string()),
            L::Nn(e) => AppError::Invalid(e.to_string()),
            other => AppError::Internal(other.to_string()),
        }
    }
}

/// Shorthand.
pub type AppResult<T> = std::result::Result<T, AppError>;

/// Settings of a running app.
#[derive(Debug, Clone)]
pub struct AppConfig {
    /// Where datasets, uploads and the SQLite file live; no request reaches outside it.
    pub data_dir: PathBuf,
    /// How long an annotator may take back a label.
    pub undo_window_ms: i64,
    /// Query pairs added when a project's queue runs dry.
    pub refill_pairs: usize,
    /// The most query pairs a project grows to by refills.
    pub max_query_pairs: usize,
    /// Largest upload accepted.
    pub max_upload_bytes: u64,
    /// The most space one researcher's uploads may take in all (kept files; refused ones are
    /// deleted).
    pub max_upload_space_bytes: u64,
    /// The URL people reach the server at (`--public-url`), when it is behind a proxy: a
    /// form posted from it is from this site whatever `Host` the proxy sends.
    pub public_url: Option<String>,
    /// The longest a request may take, head to answer (uploads excepted: see `upload_idle`).
    pub request_timeout: std::time::Duration,
    /// A dataset upload is cut when nothing arrives for this long; it may take as long as it
    /// keeps sending (a 2 GiB file on a slow link takes minutes).
    pub upload_idle: std::time::Duration,
    /// The most steps one run may ask for (`--max-run-steps`).
    pub max_run_steps: usize,
    /// How long a training run trains before it gives the training slot to another
    /// project's waiting run (and queues again behind it).
    pub training_turn: std::time::Duration,
    /// The most memory one dataset's arrays may take (checked before they are read).
    pub max_dataset_bytes: u64,
    /// The most memory the datasets kept loaded take in all; past it the least recently used
    /// are let go.
    pub dataset_cache_bytes: u64,
}

impl AppConfig {
    /// Defaults for a data dir.
    pub fn new(data_dir: &Path) -> AppConfig {
        AppConfig {
            data_dir: data_dir.to_path_buf(),
            undo_window_ms: 30_000,
            refill_pairs: 50,
            max_query_pairs: 20_000,
            max_upload_bytes: 2 << 30,
            max_upload_space_bytes: 20 << 30,
            public_url: None,
            request_timeout: std::time::Duration::from_secs(60),
            upload_idle: std::time::Duration::from_secs(30),
            max_run_steps: runs::DEFAULT_MAX_RUN_STEPS,
            training_turn: std::time::Duration::from_secs(600),
            max_dataset_bytes: 2 << 30,
            dataset_cache_bytes: 4 << 30,
        }
    }
}

/// The app: shared by every request and the job worker.
pub struct App {
    /// The database: only the app's methods reach it (tests, with the `test-support`
    /// feature, read it through [`App::store`]).
    store: Store,
    /// Settings, fixed at start.
    config: AppConfig,
    /// Loaded datasets (frames and samplers need the rows), bounded in bytes.
    datasets: Mutex<DatasetCache>,
    /// Serializes queue refills within this process.
    refill: tokio::sync::Mutex<()>,
    /// Bias maps are computed one at a time (each holds the dataset's reward rows): a crowd
    /// of requests waits and then finds the one computed map in the cache.
    bias_maps: tokio::sync::Mutex<()>,
    /// Where jobs run the learning core: all cores but one, so that requests keep a core.
    compute_pool: Arc<rayon::ThreadPool>,
    /// Where the worker's short-jobs slot computes (one thread): never behind a training run.
    short_pool: Arc<rayon::ThreadPool>,
    /// Sign-in backoff per account and address.
    pub signin: signin::SignInLimits,
    /// Concurrent project views, per viewer and for all.
    pub views: view_limits::ViewLimits,
    /// The live feeds of watched projects (the pages' SSE streams).
    pub live: live::Live,
    /// Python workers that draw Gymnasium robots, one per environment id.
    draw: Arc<crate::envs::gym::DrawPool>,
    /// Cancelled when the process shuts down: the worker's job stops at its next step and
    /// the pages' live streams end (so a graceful shutdown does not wait on them).
    pub shutdown: tokio_util::sync::CancellationToken,
    /// Tests (`test-support`) hold its write half to stop a reward job between reading its
    /// labels and training on them, so that labels can arrive while it runs.
    #[cfg(feature = "test-support")]
    pub reward_job_gate: tokio::sync::RwLock<()>,
    /// Tests (`test-support`) step a label import through its batch boundaries with it: at
    /// each the import sends the boundary's number (batch b before it is written; the number
    /// of batches before the import is marked done, one more after) and waits for a go.
    #[cfg(feature = "test-support")]
    pub import_stepper: imports::Stepper,
}

impl App {
    /// An app over a connected store.
    pub fn new(store: Store, config: AppConfig) -> App {
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        let compute_pool = rayon::ThreadPoolBuilder::new()
            .num_threads(cores.saturating_sub(1).max(1))
            .thread_name(|i| format!("preflab-compute-{i}"))
            .start_handler(|_| jobs::lower_priority())
            .build()
            .expect("a thread pool of at least one thread builds");
        // rayon's global pool serves the learning core's threads outside the compute pool
        // (the DTR step runs its critic update on a second thread); in this process nothing
        // else uses it, so its threads yield to requests too. Another App, or a test, may
        // have made it already: then it stays as it is.
        let _ = rayon::ThreadPoolBuilder::new()
            .thread_name(|i| format!("preflab-rayon-{i}"))
            .start_handler(|_| jobs::lower_priority())
            .build_global();
        let short_pool = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .thread_name(|i| format!("preflab-short-{i}"))
            .start_handler(|_| jobs::lower_priority())
            .build()
            .expect("a thread pool of one thread builds");
        register_data_root(&config.data_dir);
        App {
            store,
            config,
            datasets: Mutex::new(DatasetCache::default()),
            draw: Arc::new(crate::envs::gym::DrawPool::new()),
            refill: tokio::sync::Mutex::new(()),
            bias_maps: tokio::sync::Mutex::new(()),
            compute_pool: Arc::new(compute_pool),
            short_pool: Arc::new(short_pool),
            signin: signin::SignInLimits::default(),
            views: view_limits::ViewLimits::new(cores),
            live: live::Live::default(),
            shutdown: tokio_util::sync::CancellationToken::new(),
            #[cfg(feature = "test-support")]
            reward_job_gate: tokio::sync::RwLock::new(()),
            #[cfg(feature = "test-support")]
            import_stepper: imports::Stepper::default(),
        }
    }

    /// The settings it runs with.
    pub fn config(&self) -> &AppConfig {
        &self.config
    }

    /// The database, for the crate's benches (which measure it under the app).
    #[cfg(not(feature = "test-support"))]
    pub(crate) fn store(&self) -> &Store {
        &self.store
    }

    /// The database, for the crate's benches and the tests (`test-support`): they set up
    /// states no request makes and check what was stored.
    #[cfg(feature = "test-support")]
    pub fn store(&self) -> &Store {
        &self.store
    }

    /// What is recorded of a dataset (its name, rows and episodes; never shown: its path).
    pub async fn dataset_row(&self, dataset_id: i64) -> AppResult<DatasetRow> {
        Ok(self.store.dataset(dataset_id).await?)
    }

    /// The rows of a recorded dataset, loaded once (off the async runtime).
    pub async fn dataset(&self, dataset_id: i64) -> AppResult<Arc<Dataset>> {
        if let Some(ds) = self.datasets.lock().expect("dataset cache").get(dataset_id) {
            return Ok(ds);
        }
        let row = self.store.dataset(dataset_id).await?;
        let path = self.data_path(&row.path)?;
        let max = self.config.max_dataset_bytes;
        let ds = tokio::task::spawn_blocking(move || crate::data::load_within(&path, max))
            .await
            .map_err(|e| AppError::Internal(e.to_string()))??;
        let ds = Arc::new(ds);
        self.datasets.lock().expect("dataset cache").insert(
            dataset_id,
            ds.clone(),
            self.config.dataset_cache_bytes,
        );
        Ok(ds)
    }

    /// Bytes the datasets kept loaded take.
    pub fn dataset_cache_bytes(&self) -> u64 {
        self.datasets.lock().expect("dataset cache").bytes
    }

    /// `relative` inside the data dir; anything that could leave it (absolute, `..`) is
    /// refused. Stored paths are written by the app, so this is a second line of defence.
    pub fn data_path(&self, relative: &str) -> AppResult<PathBuf> {
        let p = Path::new(relative);
        let ok = !relative.is_empty() && p.components().all(|c| matches!(c, std::path::Component::Normal(_)));
        if !ok {
            return Err(AppError::Internal(format!("stored path {relative:?} is not inside the data dir")));
        }
        Ok(self.config.data_dir.join(p))
    }
}

/// Loaded datasets by id, at most a budget of bytes in all, the least recently used let go
/// first (a dataset bigger than the whole budget is not kept).
#[derive(Default)]
struct DatasetCache {
    entries: HashMap<i64, (Arc<Dataset>, u64, u64)>,
    bytes: u64,
    clock: u64,
}

impl DatasetCache {
    fn get(&mut self, id: i64) -> Option<Arc<Dataset>> {
        self.clock += 1;
        let e = self.entries.get_mut(&id)?;
        e.2 = self.clock;
        Some(e.0.clone())
    }

    fn insert(&mut self, id: i64, ds: Arc<Dataset>, budget: u64) {
        let size = ds.memory_bytes();
        if size > budget || self.entries.contains_key(&id) {
            return;
        }
        while self.bytes + size > budget {
            let Some((&old, _)) = self.entries.iter().min_by_key(|(_, e)| e.2) else { break };
            if let Some((_, b, _)) = self.entries.remove(&old) {
                self.bytes -= b;
            }
        }
        self.clock += 1;
        self.entries.insert(id, (ds, size, self.clock));
        self.bytes += size;
    }
}

/// What a starting server prints: the admin's one-time sign-in path and, on the first start
/// with the demo, the demo project's invite path.
pub struct StartLinks {
    /// `/signin/TOKEN`, valid for an hour.
    pub signin_path: String,
    /// `/join/TOKEN`.
    pub demo_invite: Option<String>,
}

impl App {
    /// Connects to the database (migrating it) and builds the app.
    pub async fn connect(database_url: &str, config: AppConfig) -> AppResult<App> {
        Ok(App::new(Store::connect(database_url).await?, config))
    }

    /// The start of `preflab serve`: an admin account if there is none, the demo project
    /// (point maze) when `demo` and the database has no project, and a one-time admin link.
    pub async fn start_links(&self, demo: bool) -> AppResult<StartLinks> {
        use crate::store::Role;
        let admin = match self.store.staff().await?.into_iter().find(|u| u.role == Role::Admin) {
            Some(a) => a,
            None => self.store.create_user("admin", Role::Admin, None).await?,
        };
        let mut demo_invite = None;
        if demo && self.store.projects().await?.is_empty() {
            let req = projects::CreateProject::generated("Demo: point maze", "point-maze-umaze", 20_000, 0);
            let (p, _) = self.create_project(req, Some(admin.id)).await?;
            let token = random_token();
            self.store
                .create_invite(p.id, "demo", &token_hash(&token), accounts::DEFAULT_INVITE_ACCOUNTS)
                .await?;
            demo_invite = Some(format!("/join/{token}"));
        }
        let token = random_token();
        self.store.create_signin_link(&token_hash(&token), admin.id, 3_600_000).await?;
        Ok(StartLinks { signin_path: format!("/signin/{token}"), demo_invite })
    }

    /// The user an API token (as sent) belongs to, unless unknown or revoked.
    pub async fn user_of_api_token(&self, token: &str) -> AppResult<Option<crate::store::UserRow>> {
        Ok(self.store.api_token_user(&token_hash(token)).await?)
    }

    /// The live session a session cookie (as sent) names.
    pub async fn session_of_cookie(&self, cookie: &str) -> AppResult<Option<crate::store::SessionRow>> {
        Ok(self.store.session(&token_hash(cookie)).await?)
    }

    /// Starts a session for `user_id` lasting `ttl_ms`; returns the cookie's secret (only its
    /// hash is stored).
    pub async fn start_session(&self, user_id: i64, ttl_ms: i64) -> AppResult<String> {
        let token = random_token();
        self.store.create_session(&token_hash(&token), user_id, &random_token(), ttl_ms).await?;
        Ok(token)
    }
}

/// A random secret, hex (sessions, tokens, links).
pub fn random_token() -> String {
    let bytes: [u8; 24] = rand::random();
    hex::encode(bytes)
}

/// The data folders of this process's apps, as configured and canonical.
static DATA_ROOTS: std::sync::Mutex<Vec<String>> = std::sync::Mutex::new(Vec::new());

fn register_data_root(dir: &std::path::Path) {
    let mut roots = DATA_ROOTS.lock().expect("roots lock");
    let canonical = dir.canonicalize().ok();
    for d in [Some(dir.to_path_buf()), canonical].into_iter().flatten() {
        let mut s = d.display().to_string();
        if !s.ends_with('/') {
            s.push('/');
        }
        if s.len() > 1 && !roots.contains(&s) {
            roots.push(s);
        }
    }
    // Longest first, so that a folder inside another is cut whole.
    roots.sort_by_key(|r| std::cmp::Reverse(r.len()));
}

/// `msg` with the server's data folder cut from every path in it: clients (error answers, a
/// job's error) see files as the data folder names them (`projects/3/relabeled/...`), never
/// where the server keeps them. The logs keep the whole path.
pub fn redact_paths(msg: &str) -> String {
    let roots = DATA_ROOTS.lock().expect("roots lock");
    roots.iter().fold(msg.to_string(), |m, r| m.replace(r.as_str(), ""))
}

/// SHA-256 of a secret, hex: what the store keeps.
pub fn token_hash(token: &str) -> String {
    use sha2::{Digest, Sha256};
    hex::encode(Sha256::digest(token.as_bytes()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rows(n: usize) -> Arc<Dataset> {
        use crate::data::Matrix;
        Arc::new(Dataset::from_rows(Matrix::new(2, vec![0.0; 2 * n]), Matrix::new(1, vec![0.0; n])))
    }

    #[test]
    fn the_dataset_cache_keeps_to_its_budget_and_lets_the_least_recently_used_go() {
        let one = rows(1000).memory_bytes();
        let mut c = DatasetCache::default();
        c.insert(1, rows(1000), 2 * one);
        c.insert(2, rows(1000), 2 * one);
        assert!(c.get(1).is_some(), "both fit");
        // A third pushes out the least recently used: 2 (1 was just read).
        c.insert(3, rows(1000), 2 * one);
        assert_eq!((c.get(1).is_some(), c.get(2).is_some(), c.get(3).is_some()), (true, false, true));
        assert_eq!(c.bytes, 2 * one);
        // One bigger than the whole budget is not kept.
        c.insert(4, rows(5000), 2 * one);
        assert!(c.get(4).is_none());
        assert_eq!(c.bytes, 2 * one);
    }
}
