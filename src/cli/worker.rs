//! `preflab worker`: the job loop of `preflab serve` as a process of its own, so training
//! runs on other machines (or other cores) while `preflab serve --no-worker` serves
//! annotators. Workers share the database (PostgreSQL across machines; SQLite on one machine,
//! the same data dir); a claim is a lease, so several workers never run one job at once.

use crate::app::jobs::run_worker;
use crate::app::{App, AppConfig, random_token};
use crate::store::Store;
use clap::Args;
use std::path::PathBuf;
use std::sync::Arc;

/// `preflab worker` arguments.
#[derive(Debug, Args)]
pub struct WorkerArgs {
    /// The server's data dir (datasets, models, runs): the same folder as the server's, or a
    /// shared mount when the worker is on another machine.
    #[arg(long, default_value = "preflab-data", env = "PREFLAB_DATA_DIR")]
    data_dir: PathBuf,
    /// `postgres://...`; default: the SQLite file in the data dir.
    #[arg(long, env = "PREFLAB_DATABASE_URL")]
    database_url: Option<String>,
}

/// Claims and runs jobs until Ctrl-C / SIGTERM; the job running then goes back to the queue
/// after its checkpoint.
pub fn run(a: WorkerArgs) -> anyhow::Result<()> {
    let rt = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
    rt.block_on(async move {
        std::fs::create_dir_all(&a.data_dir)?;
        let data_dir = a.data_dir.canonicalize()?;
        let url = match a.database_url {
            Some(u) => u,
            None => format!("sqlite://{}?mode=rwc", data_dir.join("preflab.db").display()),
        };
        let store = Store::connect(&url).await?;
        let app = Arc::new(App::new(store, AppConfig::new(&data_dir)));
        let id = format!("worker-{}-{}", std::process::id(), &random_token()[..6]);
        eprintln!("preflab worker {id} on {}", data_dir.display());
        let stop = tokio_util::sync::CancellationToken::new();
        let worker = tokio::spawn(run_worker(app, id, stop.clone()));
        super::serve::shutdown_signal().await;
        stop.cancel();
        let _ = tokio::time::timeout(std::time::Duration::from_secs(30), worker).await;
        Ok(())
    })
}
