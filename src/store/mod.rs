//! The store: the only place with SQL. One code path for SQLite (the embedded default) and
//! PostgreSQL through `sqlx::Any` (rust-stack.md §4.2): `$N` placeholders, BIGINT for every
//! integer and flag, epoch-ms times, JSON as TEXT.
//!
//! Durability: a label is acknowledged only after its transaction commits. On SQLite that is
//! WAL with `synchronous=FULL` (set on every connection in `after_connect`, checked by a test),
//! so a commit survives a power loss; on PostgreSQL the default `synchronous_commit=on`.

mod columns;
mod imports;
mod jobs;
mod labels;
mod members;
mod projects;
mod runs;
pub mod scratch;
mod tallies;
mod users;
mod work;

pub use imports::{ImportedLabel, LabelImportRow, NewLabelImport};
pub use jobs::{Job, JobStatus, NewJob, TRAINING_KIND};
pub use labels::{Choice, LabelRow, Shown, Submit, SubmitOutcome, UndoOutcome};
pub use members::{MemberRole, MemberRow, Owned};
pub use projects::{DatasetRow, NewDataset, NewPair, NewProject, PairKind, PairRow, ProjectRow};
pub use runs::{EvaluationRow, NewRewardVersion, NewRun, RelabelRow, RewardVersionRow, RunRow};
pub use tallies::{
    Agreement, AnnotatorTally, BrowseFilter, DashboardTallies, ModelFilter, PairTally, VoteTally,
};
pub use users::{ApiTokenRow, InviteRow, Person, Role, SessionRow, UserRow};
pub use work::LeaseRow;

use sqlx::ConnectOptions;
use sqlx::any::{AnyConnectOptions, AnyPoolOptions, install_default_drivers};
use sqlx::{AnyPool, Executor};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

/// What can go wrong in the store. Constraint violations that callers act on have their own
/// variants; everything else is a database error with its message.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// No such row (or not visible to the caller).
    #[error("{0} not found")]
    NotFound(String),
    /// The request conflicts with what is stored (already labeled, lease taken, ...).
    #[error("{0}")]
    Conflict(String),
    /// The request is malformed in a way only the store can tell.
    #[error("{0}")]
    Invalid(String),
    /// The database failed or refused.
    #[error("database: {0}")]
    Db(#[from] sqlx::Error),
    /// Migrations failed.
    #[error("migrations: {0}")]
    Migrate(#[from] sqlx::migrate::MigrateError),
}

/// Shorthand.
pub type Result<T> = std::result::Result<T, StoreError>;

/// Which database the pool talks to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DbKind {
    /// SQLite (one file, one writer).
    Sqlite,
    /// PostgreSQL.
    Postgres,
}

/// Which connections a task's queries use. The annotators' routes run in their own lane, so
/// that no researcher's view, however heavy or many, holds the connections an annotator's
/// `next` or submit waits for (issue 37).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Lane {
    /// Researchers' pages, the API, jobs: the main pools.
    Main,
    /// Annotators' routes and health checks: connections of their own.
    Annotators,
}

tokio::task_local! {
    static LANE: Lane;
}

/// Runs `f` with its queries in `lane`.
pub async fn in_lane<F: std::future::Future>(lane: Lane, f: F) -> F::Output {
    LANE.scope(lane, f).await
}

fn lane() -> Lane {
    LANE.try_with(|l| *l).unwrap_or(Lane::Main)
}

/// A connection pool plus the knowledge of which database it is.
#[derive(Debug, Clone)]
pub struct Store {
    /// Reads (and everything on PostgreSQL).
    pool: AnyPool,
    /// The annotators' lane: reads (and on PostgreSQL writes) of their routes.
    annotators: AnyPool,
    /// Writes. On SQLite one connection: writers queue in the pool (FIFO, async) instead of
    /// meeting in SQLite's busy handler, whose sleep-and-retry backoff (1 ms up to 100 ms)
    /// turned lock contention into tail latency. On PostgreSQL the same pool as `pool`.
    writer: AnyPool,
    kind: DbKind,
}

/// The one row of an autocommit write's `RETURNING`, read with `fetch_all`. On SQLite an
/// autocommit statement commits when it runs to its end; `fetch_one` and `fetch_optional` stop
/// after the first row, and a commit that then fails (a full disk) is never reported, so a
/// write was acknowledged that was never stored (issue 37: `next` served leases the database
/// did not hold). Every autocommit `INSERT/UPDATE … RETURNING` reads all its rows.
pub(crate) fn one<T>(rows: Vec<T>) -> std::result::Result<T, sqlx::Error> {
    rows.into_iter().next().ok_or(sqlx::Error::RowNotFound)
}

/// Whether a database error says the storage is full: SQLite's `SQLITE_FULL` (13, "database
/// or disk is full") or PostgreSQL's `disk_full` (53100), or an I/O error of a full disk.
pub fn is_storage_full(e: &sqlx::Error) -> bool {
    match e {
        sqlx::Error::Database(d) => {
            let code = d.code();
            matches!(code.as_deref(), Some("13") | Some("53100")) || d.message().contains("disk is full")
        }
        sqlx::Error::Io(io) => io.raw_os_error() == Some(28),
        _ => false,
    }
}

/// Milliseconds since the Unix epoch.
pub fn now_ms() -> i64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_millis() as i64).unwrap_or(0)
}

impl Store {
    /// Connects to `url` (`sqlite:///path/app.db?mode=rwc` or `postgres://...`) and applies
    /// the migrations.
    pub async fn connect(url: &str) -> Result<Store> {
        install_default_drivers();
        let kind = if url.starts_with("sqlite:") {
            DbKind::Sqlite
        } else if url.starts_with("postgres:") || url.starts_with("postgresql:") {
            DbKind::Postgres
        } else {
            return Err(StoreError::Invalid(format!(
                "database URL {url:?} is neither sqlite: nor postgres:"
            )));
        };
        let options = |max: u32| {
            AnyPoolOptions::new().max_connections(max).acquire_timeout(Duration::from_secs(30)).after_connect(
                |conn, _| {
                    Box::pin(async move {
                        if conn.backend_name() == "SQLite" {
                            // FULL: a commit is on disk (WAL fsynced) before it returns, so an
                            // acknowledged label survives a power loss, not only a crash.
                            conn.execute(
                                "PRAGMA journal_mode = WAL; PRAGMA synchronous = FULL; \
                             PRAGMA busy_timeout = 10000; PRAGMA foreign_keys = ON;",
                            )
                            .await?;
                        }
                        Ok(())
                    })
                },
            )
        };
        // A statement is reported as slow (a warning) after 5 s, not sqlx's 1 s: under a
        // deliberate overload (`preflab bench serve`) queued inserts pass 1 s, and a warning
        // should mean something is wrong.
        let connect = url
            .parse::<AnyConnectOptions>()?
            .log_slow_statements(log::LevelFilter::Warn, Duration::from_secs(5));
        // SQLite: readers run beside the one writer (WAL).
        let pool = options(if kind == DbKind::Sqlite { 6 } else { 16 }).connect_with(connect.clone()).await?;
        let annotators =
            options(if kind == DbKind::Sqlite { 3 } else { 8 }).connect_with(connect.clone()).await?;
        let writer = match kind {
            DbKind::Sqlite => options(1).connect_with(connect).await?,
            DbKind::Postgres => pool.clone(),
        };
        let mut m = match kind {
            DbKind::Sqlite => sqlx::migrate!("./migrations/sqlite"),
            DbKind::Postgres => sqlx::migrate!("./migrations/postgres"),
        };
        m.set_ignore_missing(true);
        m.run(&writer).await?;
        Ok(Store { pool, annotators, writer, kind })
    }

    /// The pool reads of the current task's [`Lane`] use.
    fn reader(&self) -> &AnyPool {
        match lane() {
            Lane::Main => &self.pool,
            Lane::Annotators => &self.annotators,
        }
    }

    /// The pool writes use: SQLite's one writer whatever the lane (views never hold it); on
    /// PostgreSQL the lane's pool.
    fn write_pool(&self) -> &AnyPool {
        match (self.kind, lane()) {
            (DbKind::Postgres, Lane::Annotators) => &self.annotators,
            _ => &self.writer,
        }
    }

    /// Which database this is.
    pub fn kind(&self) -> DbKind {
        self.kind
    }

    /// The pool (for health checks and tests).
    pub fn pool(&self) -> &AnyPool {
        self.reader()
    }

    /// Answers when the database does (`/healthz`).
    pub async fn ping(&self) -> Result<()> {
        sqlx::query("SELECT 1").execute(self.reader()).await?;
        Ok(())
    }

    /// The durability settings in force on a pooled connection, as `(name, value)` pairs:
    /// SQLite's `journal_mode` and `synchronous` (2 = FULL), PostgreSQL's
    /// `synchronous_commit` and `fsync`.
    pub async fn durability(&self) -> Result<Vec<(String, String)>> {
        use sqlx::Row;
        let mut out = Vec::new();
        let queries: &[(&str, &'static str)] = match self.kind {
            DbKind::Sqlite => {
                &[("journal_mode", "PRAGMA journal_mode"), ("synchronous", "PRAGMA synchronous")]
            }
            DbKind::Postgres => &[("synchronous_commit", "SHOW synchronous_commit"), ("fsync", "SHOW fsync")],
        };
        let mut conn = self.reader().acquire().await?;
        for (name, q) in queries {
            let row = sqlx::query(*q).fetch_one(&mut *conn).await?;
            let value =
                row.try_get::<String, _>(0).or_else(|_| row.try_get::<i64, _>(0).map(|v| v.to_string()))?;
            out.push((name.to_string(), value));
        }
        Ok(out)
    }

    /// Opens a write transaction. On SQLite `BEGIN IMMEDIATE` takes the write lock at once, so
    /// read-then-write logic never fails on a lock upgrade (rust-stack.md §4.5).
    pub(crate) async fn begin_write(&self) -> Result<sqlx::Transaction<'static, sqlx::Any>> {
        Ok(match self.kind {
            DbKind::Sqlite => self.write_pool().begin_with("BEGIN IMMEDIATE").await?,
            DbKind::Postgres => self.write_pool().begin().await?,
        })
    }
}

/// True when `e` is a unique-constraint violation.
pub(crate) fn is_unique_violation(e: &sqlx::Error) -> bool {
    matches!(e, sqlx::Error::Database(d) if d.is_unique_violation())
}
