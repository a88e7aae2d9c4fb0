//! `preflab serve`: the web app. With no flags: SQLite in the data dir, the demo project on
//! first start, the URL and a one-time admin sign-in link printed. Stops gracefully on Ctrl-C
//! or SIGTERM.

use crate::server::listen::ConnLimits;
use crate::server::{ServeConfig, serve};
use clap::Args;
use std::net::SocketAddr;
use std::path::PathBuf;

/// `preflab serve` arguments.
#[derive(Debug, Args)]
pub struct ServeArgs {
    /// Address to listen on (port 0 picks a free one).
    #[arg(long, default_value = "127.0.0.1:8080", env = "PREFLAB_ADDR")]
    addr: SocketAddr,
    /// Data dir: the SQLite file, datasets, uploads.
    #[arg(long, default_value = "preflab-data", env = "PREFLAB_DATA_DIR")]
    data_dir: PathBuf,
    /// `postgres://...` to use PostgreSQL instead of the embedded SQLite file.
    #[arg(long, env = "PREFLAB_DATABASE_URL")]
    database_url: Option<String>,
    /// The URL people reach the server at (for printed links; `https://...` marks cookies Secure).
    #[arg(long, env = "PREFLAB_PUBLIC_URL")]
    public_url: Option<String>,
    /// Do not make the demo project on first start.
    #[arg(long)]
    no_demo: bool,
    /// Do not run the job worker in this process.
    #[arg(long)]
    no_worker: bool,
    /// The most space one researcher's uploads may take in all, GiB.
    #[arg(long, default_value_t = 20, env = "PREFLAB_MAX_UPLOAD_SPACE_GIB")]
    max_upload_space_gib: u64,
    /// Connections served at once (default: the open-file limit, raised to its hard limit,
    /// less 256, at most 4096); more wait to be accepted.
    #[arg(long, env = "PREFLAB_MAX_CONNECTIONS")]
    max_connections: Option<usize>,
    /// Seconds a client may take to send a request's head.
    #[arg(long, default_value_t = 10.0, env = "PREFLAB_HEADER_TIMEOUT_SECS")]
    header_timeout_secs: f64,
    /// The most training steps one run launched from the app may ask for.
    #[arg(long, default_value_t = crate::app::runs::DEFAULT_MAX_RUN_STEPS, env = "PREFLAB_MAX_RUN_STEPS")]
    max_run_steps: usize,
    /// Seconds a shutdown waits for requests in flight before it closes what is open.
    #[arg(long, default_value_t = 10.0, env = "PREFLAB_SHUTDOWN_GRACE_SECS")]
    shutdown_grace_secs: f64,
}

/// Runs the server until Ctrl-C / SIGTERM.
pub fn run(a: ServeArgs) -> anyhow::Result<()> {
    let secs = |name: &str, v: f64| {
        if (0.1..=3600.0).contains(&v) {
            Ok(std::time::Duration::from_secs_f64(v))
        } else {
            Err(anyhow::anyhow!("--{name} {v}: must be 0.1 to 3600 seconds"))
        }
    };
    let mut limits = ConnLimits::for_this_process();
    if let Some(n) = a.max_connections {
        if !(1..=65_536).contains(&n) {
            anyhow::bail!("--max-connections {n}: must be 1 to 65536");
        }
        limits.max_connections = n;
    }
    limits.header_read_timeout = secs("header-timeout-secs", a.header_timeout_secs)?;
    limits.shutdown_grace = secs("shutdown-grace-secs", a.shutdown_grace_secs)?;
    if a.max_run_steps == 0 {
        anyhow::bail!("--max-run-steps must be at least 1");
    }
    let rt = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
    rt.block_on(async move {
        let cfg = ServeConfig {
            addr: a.addr,
            data_dir: a.data_dir,
            database_url: a.database_url,
            public_url: a.public_url,
            demo: !a.no_demo,
            worker: !a.no_worker,
            max_upload_space_bytes: a.max_upload_space_gib.saturating_mul(1 << 30),
            limits,
            max_run_steps: a.max_run_steps,
        };
        serve(
            cfg,
            |s| {
                // Machine-readable first line for scripts and tests, then the human version.
                println!("{}", serde_json::json!({"url": s.url, "admin_link": s.admin_link, "demo_invite": s.demo_invite}));
                eprintln!("preflab is serving at {}", s.url);
                eprintln!("admin sign-in link (one use, 1 hour): {}", s.admin_link);
                if let Some(i) = &s.demo_invite {
                    eprintln!("demo annotator invite link: {i}");
                }
            },
            shutdown_signal(),
        )
        .await
    })
}

pub(crate) async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        if let Ok(mut s) = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            s.recv().await;
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! { _ = ctrl_c => {}, _ = term => {} }
}
