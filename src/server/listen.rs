//! The connection loop, with the limits `axum::serve` does not set (issue 23): a cap on the
//! connections served at once, below the open-file limit (raised at start where the OS
//! allows); a time limit on a request's head, so a client that sends half a head and waits
//! holds nothing for long; and a shutdown that waits a grace period for requests in flight,
//! not for ever on idle or half-open connections.

use axum::Router;
use axum::extract::ConnectInfo;
use hyper_util::rt::{TokioIo, TokioTimer};
use std::sync::Arc;
use std::time::Duration;
use tokio::net::TcpListener;
use tokio::sync::Semaphore;
use tokio_util::sync::CancellationToken;
use tokio_util::task::TaskTracker;
use tower::ServiceExt;

/// What a server holds open and for how long.
#[derive(Debug, Clone, Copy)]
pub struct ConnLimits {
    /// Connections served at once; more wait in the kernel's accept queue.
    pub max_connections: usize,
    /// The longest a client may take to send a request's head (and, on a fresh connection,
    /// its first bytes).
    pub header_read_timeout: Duration,
    /// Once a shutdown starts, how long requests in flight may take to finish.
    pub shutdown_grace: Duration,
}

/// File descriptors kept for everything but client sockets: the database, datasets, uploads,
/// rollout files, Python workers' pipes.
const RESERVED_FILES: u64 = 256;

impl ConnLimits {
    /// The defaults for this process: the open-file limit raised to its hard limit, and
    /// connections capped at what is left of it past [`RESERVED_FILES`] (at most 4096).
    pub fn for_this_process() -> ConnLimits {
        let files = raise_open_file_limit();
        ConnLimits {
            max_connections: files.saturating_sub(RESERVED_FILES).clamp(16, 4096) as usize,
            header_read_timeout: Duration::from_secs(10),
            shutdown_grace: Duration::from_secs(10),
        }
    }
}

/// Raises this process's soft open-file limit to its hard limit (at most 65 536); returns the
/// soft limit in force afterwards.
pub fn raise_open_file_limit() -> u64 {
    #[cfg(unix)]
    // SAFETY: getrlimit and setrlimit read and write the one struct passed, owned here.
    unsafe {
        let mut r = libc::rlimit { rlim_cur: 0, rlim_max: 0 };
        if libc::getrlimit(libc::RLIMIT_NOFILE, &mut r) != 0 {
            return 1024;
        }
        let want = r.rlim_max.min(65_536);
        if r.rlim_cur < want {
            let raised = libc::rlimit { rlim_cur: want, rlim_max: r.rlim_max };
            if libc::setrlimit(libc::RLIMIT_NOFILE, &raised) == 0 {
                r.rlim_cur = want;
            }
        }
        #[allow(clippy::unnecessary_cast)] // rlim_t is u64 on Linux, not everywhere
        {
            r.rlim_cur as u64
        }
    }
    #[cfg(not(unix))]
    1024
}

/// Serves `router` on `listener` until `shutdown` resolves, then stops accepting, lets each
/// connection finish the request it is answering (idle ones close at once), and returns after
/// at most `limits.shutdown_grace` whatever is still open.
pub async fn serve(
    listener: TcpListener,
    router: Router,
    limits: ConnLimits,
    shutdown: impl std::future::Future<Output = ()>,
) {
    let permits = Arc::new(Semaphore::new(limits.max_connections.max(1)));
    let connections = TaskTracker::new();
    let closing = CancellationToken::new();
    tokio::pin!(shutdown);
    loop {
        // A permit first: past the cap, clients wait in the accept queue, holding no file here.
        let permit = tokio::select! {
            p = permits.clone().acquire_owned() => p.expect("the semaphore is never closed"),
            _ = &mut shutdown => break,
        };
        let (stream, addr) = tokio::select! {
            r = listener.accept() => match r {
                Ok(c) => c,
                Err(e) => {
                    // Out of files (another part of the process holds them) or a connection
                    // reset before it was taken: wait a little rather than spin.
                    tracing::warn!("accepting a connection: {e}");
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    continue;
                }
            },
            _ = &mut shutdown => break,
        };
        let _ = stream.set_nodelay(true);
        let (router, closing) = (router.clone(), closing.clone());
        connections.spawn(async move {
            let _permit = permit;
            let service = tower::service_fn(move |mut req: hyper::Request<hyper::body::Incoming>| {
                req.extensions_mut().insert(ConnectInfo(addr));
                router.clone().oneshot(req.map(axum::body::Body::new))
            });
            let service = hyper_util::service::TowerToHyperService::new(service);
            // HTTP/1.1 only, as before (the pages and the API need nothing of HTTP/2).
            let mut builder = hyper::server::conn::http1::Builder::new();
            builder.timer(TokioTimer::new()).header_read_timeout(limits.header_read_timeout);
            let conn = builder.serve_connection(TokioIo::new(stream), service).with_upgrades();
            tokio::pin!(conn);
            let ended = tokio::select! {
                r = conn.as_mut() => r,
                _ = closing.cancelled() => {
                    conn.as_mut().graceful_shutdown();
                    conn.await
                }
            };
            if let Err(e) = ended {
                tracing::debug!("connection from {addr}: {e}");
            }
        });
    }
    drop(listener);
    closing.cancel();
    connections.close();
    if tokio::time::timeout(limits.shutdown_grace, connections.wait()).await.is_err() {
        tracing::warn!(
            "{} connection(s) still open {} s after the shutdown began: left to close with the process",
            connections.len(),
            limits.shutdown_grace.as_secs()
        );
    }
}
