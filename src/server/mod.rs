//! The HTTP server: the route table (every route with the role it needs, so the
//! route-by-role test walks the same list the router is built from), tower-http layers,
//! the in-process job worker, graceful shutdown, and `preflab serve`'s first-start demo.

pub mod api;
pub mod auth;
pub mod error;
pub mod forms;
pub mod listen;
pub mod pages;
pub mod runs;
pub mod views;

use crate::app::{App, AppConfig, random_token};
use auth::{Access, EDIT, OWN, VIEW};
use axum::Router;
use axum::extract::DefaultBodyLimit;
use axum::http::{HeaderValue, Method, StatusCode, header};
use axum::routing::{MethodRouter, get, post};
use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;
use tower_http::compression::CompressionLayer;
use tower_http::services::ServeDir;
use tower_http::set_header::SetResponseHeaderLayer;
use tower_http::timeout::TimeoutLayer;
use tower_http::trace::{DefaultOnResponse, TraceLayer};

/// What every handler gets.
#[derive(Clone)]
pub struct AppState {
    /// The app.
    pub app: Arc<App>,
    /// Mark cookies `Secure` (the server is reached over TLS).
    pub secure_cookies: bool,
}

/// One row of the route table.
#[derive(Debug, Clone)]
pub struct RouteSpec {
    /// Method.
    pub method: Method,
    /// Path, axum 0.8 syntax (`/projects/{id}`).
    pub path: &'static str,
    /// Who may call it.
    pub access: Access,
}

/// One row of the route table.
pub(crate) fn route(
    method: Method,
    path: &'static str,
    access: Access,
    h: MethodRouter<AppState>,
) -> (RouteSpec, MethodRouter<AppState>) {
    (RouteSpec { method, path, access }, h)
}

/// Every route: method, path, access, handler.
pub fn route_table(max_upload: usize) -> Vec<(RouteSpec, MethodRouter<AppState>)> {
    use crate::app::members::MemberRole;
    use Access::*;
    use pages::Section;
    let r = route;
    vec![
        r(Method::GET, "/healthz", Public, get(api::healthz)),
        r(Method::GET, "/", Public, get(pages::home)),
        r(Method::GET, "/login", Public, get(pages::login_page)),
        r(Method::POST, "/login", Public, post(pages::login)),
        r(Method::POST, "/logout", Annotator, post(pages::logout)),
        r(Method::GET, "/signin/{token}", Public, get(pages::signin_link)),
        r(Method::GET, "/join/{token}", Public, get(pages::join)),
        r(Method::GET, "/projects", Researcher, get(pages::projects)),
        r(Method::POST, "/projects", Researcher, post(pages::create_project)),
        r(
            Method::POST,
            UPLOAD_PATH,
            Researcher,
            post(pages::upload).layer(DefaultBodyLimit::max(max_upload)),
        ),
        // The workspace: one address per section, and the forms' addresses asked for with GET.
        r(Method::GET, "/projects/{id}", VIEW, pages::section_route(Section::Overview)),
        r(Method::GET, "/projects/{id}/crowd", VIEW, pages::section_route(Section::Crowd)),
        r(Method::GET, "/projects/{id}/reward", VIEW, pages::section_route(Section::Reward)),
        r(Method::GET, "/projects/{id}/runs", VIEW, pages::section_route(Section::Runs)),
        r(Method::GET, "/projects/{id}/settings", VIEW, pages::section_route(Section::Settings)),
        r(Method::GET, "/projects/{id}/invites", VIEW, pages::to_section(Section::Crowd)),
        r(Method::GET, "/projects/{id}/import", VIEW, pages::to_section(Section::Crowd)),
        r(Method::GET, "/projects/{id}/import/uni-rlhf", VIEW, pages::to_section(Section::Crowd)),
        r(Method::GET, "/projects/{id}/members", VIEW, pages::to_section(Section::Settings)),
        r(Method::GET, "/invites/{id}/revoke", EDIT, get(pages::revoke_invite_page)),
        r(Method::GET, "/projects/{id}/compare", VIEW, get(pages::compare_page)),
        r(Method::GET, "/projects/{id}/labels", VIEW, get(pages::labels_page)),
        r(Method::GET, "/api/v1/projects/{id}/label-browser", VIEW, get(pages::labels_json)),
        r(Method::GET, "/api/v1/projects/{id}/pairs/{pair}/frames", VIEW, get(pages::pair_frames)),
        r(Method::GET, "/runs/{id}", VIEW, get(pages::run_page)),
        r(Method::POST, "/projects/{id}/invites", EDIT, post(pages::create_invite)),
        r(Method::POST, "/projects/{id}/settings", EDIT, post(pages::update_settings)),
        r(Method::POST, "/invites/{id}/revoke", EDIT, post(pages::revoke_invite)),
        r(Method::GET, "/projects/{id}/annotate", Work(MemberRole::Viewer), get(pages::annotate)),
        r(Method::GET, "/projects/{id}/export/labels.jsonl", VIEW, get(pages::export_jsonl)),
        r(Method::GET, "/projects/{id}/export/labels.csv", VIEW, get(pages::export_csv)),
        r(Method::GET, "/projects/{id}/export/uni-rlhf/{part}", VIEW, get(pages::export_uni_rlhf)),
        r(Method::POST, "/tokens", Researcher, post(pages::create_token)),
        r(Method::POST, "/users", Admin, post(pages::create_user)),
        r(Method::GET, "/api/v1/me", Annotator, get(api::me)),
        r(Method::GET, "/api/v1/me/labels", Annotator, get(api::my_labels)),
        r(Method::GET, "/api/v1/projects", Researcher, get(api::projects)),
        r(Method::POST, "/api/v1/projects", Researcher, post(api::create_project)),
        r(Method::GET, "/api/v1/projects/{id}", Work(MemberRole::Viewer), get(api::project)),
        r(Method::GET, "/api/v1/projects/{id}/stats", VIEW, get(api::stats)),
        r(Method::POST, "/api/v1/projects/{id}/settings", EDIT, post(api::update_settings)),
        r(Method::GET, "/api/v1/projects/{id}/labels", VIEW, get(api::labels)),
        r(
            Method::POST,
            "/api/v1/projects/{id}/labels/import",
            EDIT,
            post(api::import_labels).layer(DefaultBodyLimit::max(64 << 20)),
        ),
        r(
            Method::POST,
            "/api/v1/projects/{id}/labels/uni-rlhf",
            EDIT,
            post(api::import_uni_rlhf).layer(DefaultBodyLimit::max(64 << 20)),
        ),
        r(
            Method::POST,
            "/projects/{id}/import/uni-rlhf",
            EDIT,
            post(pages::import_uni_rlhf).layer(DefaultBodyLimit::max(64 << 20)),
        ),
        r(Method::GET, "/api/v1/projects/{id}/label-imports", VIEW, get(api::label_imports)),
        r(
            Method::POST,
            "/projects/{id}/import",
            EDIT,
            post(pages::import_labels).layer(DefaultBodyLimit::max(64 << 20)),
        ),
        r(Method::GET, "/api/v1/projects/{id}/members", VIEW, get(api::members)),
        r(Method::POST, "/api/v1/projects/{id}/members", OWN, post(api::set_member)),
        r(Method::POST, "/projects/{id}/members", OWN, post(pages::set_member)),
        r(Method::POST, "/api/v1/projects/{id}/next", Work(MemberRole::Editor), post(api::next)),
        r(Method::GET, "/api/v1/projects/{id}/pairs", VIEW, get(api::pairs)),
        r(Method::POST, "/api/v1/pairs/{id}/gold", EDIT, post(api::set_gold)),
        r(Method::GET, "/api/v1/projects/{id}/invites", VIEW, get(api::invites)),
        r(Method::POST, "/api/v1/projects/{id}/invites", EDIT, post(api::create_invite)),
        r(Method::POST, "/api/v1/invites/{id}/revoke", EDIT, post(api::revoke_invite)),
        r(Method::POST, "/api/v1/labels", Annotator, post(api::submit)),
        r(Method::POST, "/api/v1/labels/{id}/undo", Annotator, post(api::undo)),
        r(Method::GET, "/api/v1/jobs/{id}", VIEW, get(api::job)),
        r(Method::POST, "/api/v1/tokens", Researcher, post(api::create_token)),
        r(Method::POST, "/api/v1/tokens/{id}/revoke", Researcher, post(api::revoke_token)),
        r(Method::POST, "/api/v1/users", Admin, post(api::create_user)),
    ]
    .into_iter()
    .chain(runs::routes())
    .chain(views::routes())
    .collect()
}

/// Where the browser files are: `./static` when run from the repository, else the one
/// next to the sources the binary was built from.
pub fn static_dir() -> PathBuf {
    let here = PathBuf::from("static");
    if here.join("annotate.js").exists() {
        here
    } else {
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("static")
    }
}

/// The Content-Security-Policy of every answer.
pub const CSP: &str = "default-src 'self'; script-src 'self'; style-src 'self' 'unsafe-inline'; img-src 'self' data:; \
    connect-src 'self'; object-src 'none'; base-uri 'none'; frame-ancestors 'none'; form-action 'self'";

/// The dataset upload's route.
const UPLOAD_PATH: &str = "/projects/upload";

/// The router with every layer.
pub fn router(state: AppState) -> Router {
    let max_upload = state.app.config().max_upload_bytes as usize;
    let mut by_path: BTreeMap<&'static str, MethodRouter<AppState>> = BTreeMap::new();
    for (spec, handler) in route_table(max_upload) {
        let (access, template, st) = (spec.access, spec.path, state.clone());
        let guarded = handler.layer(axum::middleware::from_fn(move |req, next| {
            auth::guard(st.clone(), access, template, req, next)
        }));
        // Every request has a time limit but the dataset upload, which has an idle limit
        // instead (its handler cuts it when nothing arrives for `upload_idle`).
        let guarded = if spec.path == UPLOAD_PATH {
            guarded
        } else {
            guarded.layer(TimeoutLayer::with_status_code(
                StatusCode::REQUEST_TIMEOUT,
                state.app.config().request_timeout,
            ))
        };
        let merged = match by_path.remove(spec.path) {
            Some(existing) => existing.merge(guarded),
            None => guarded,
        };
        by_path.insert(spec.path, merged);
    }
    let mut r = Router::new();
    for (path, mr) in by_path {
        r = r.route(path, mr);
    }
    // Pages and API answers are never cached: some show one-time secrets (invite links,
    // tokens). The static files, nested after this layer, may be.
    let r = r.layer(SetResponseHeaderLayer::if_not_present(
        header::CACHE_CONTROL,
        HeaderValue::from_static("no-store"),
    ));
    // No directory listing and no redirect for a folder (`/static/.` is a 404).
    r.nest_service("/static", ServeDir::new(static_dir()).append_index_html_on_directories(false))
        .fallback(|| async { error::HttpError::new(StatusCode::NOT_FOUND, "no such page or API route") })
        .layer(axum::middleware::from_fn_with_state(state.clone(), auth::authenticate))
        // Outside authentication, which reads the database too.
        .layer(axum::middleware::from_fn(lanes))
        .layer(DefaultBodyLimit::max(1 << 20))
        .layer(CompressionLayer::new())
        .layer(SetResponseHeaderLayer::if_not_present(
            header::X_CONTENT_TYPE_OPTIONS,
            HeaderValue::from_static("nosniff"),
        ))
        .layer(SetResponseHeaderLayer::if_not_present(
            header::X_FRAME_OPTIONS,
            HeaderValue::from_static("DENY"),
        ))
        // The pages load scripts and styles from /static only and run no inline script;
        // style attributes are allowed (the dashboard's bars, uPlot's layout).
        .layer(SetResponseHeaderLayer::if_not_present(
            header::CONTENT_SECURITY_POLICY,
            HeaderValue::from_static(CSP),
        ))
        .layer(SetResponseHeaderLayer::if_not_present(
            header::REFERRER_POLICY,
            HeaderValue::from_static("same-origin"),
        ))
        // One line a request at info (method, path, status, latency): the server's access log.
        // Secrets in paths (sign-in and invite links) and every query string stay out of it.
        .layer(
            TraceLayer::new_for_http()
                .make_span_with(|req: &axum::http::Request<_>| {
                    tracing::info_span!("request", method = %req.method(), path = %loggable_path(req.uri().path()))
                })
                .on_response(DefaultOnResponse::new().level(tracing::Level::INFO)),
        )
        .with_state(state)
}

/// The paths annotators work through, and the health check: their queries run on the
/// annotators' own connections ([`crate::app::view_limits::for_annotators`]), which no
/// researcher's view can hold.
pub fn annotator_lane(path: &str) -> bool {
    let s: Vec<&str> = path.trim_end_matches('/').split('/').collect();
    matches!(
        s.as_slice(),
        ["", "healthz"]
            | ["", "api", "v1", "labels"]
            | ["", "api", "v1", "labels", _, "undo"]
            | ["", "api", "v1", "projects", _, "next"]
            | ["", "projects", _, "annotate"]
            | ["", "join", _]
            | ["", "signin", _]
            | ["", "api", "v1", "me"]
            | ["", "api", "v1", "me", "labels"]
    )
}

async fn lanes(req: axum::extract::Request, next: axum::middleware::Next) -> axum::response::Response {
    if annotator_lane(req.uri().path()) {
        crate::app::view_limits::for_annotators(next.run(req)).await
    } else {
        next.run(req).await
    }
}

/// The views whose cost grows with a project (pages of labels, statistics, exports): each
/// viewer runs at most two at once, and all together one per core
/// ([`crate::app::view_limits`]).
pub const HEAVY_VIEWS: &[&str] = &[
    "/projects/{id}",
    "/projects/{id}/compare",
    "/projects/{id}/labels",
    "/api/v1/projects/{id}/label-browser",
    "/api/v1/projects/{id}/stats",
    "/api/v1/projects/{id}/labels",
    "/api/v1/projects/{id}/pairs",
    "/projects/{id}/export/labels.jsonl",
    "/projects/{id}/export/labels.csv",
    "/projects/{id}/export/uni-rlhf/{part}",
];

/// A request's path as the access log writes it: the token of a sign-in or invite link is
/// replaced by `…` (whoever reads the log must not be able to use the link).
fn loggable_path(path: &str) -> String {
    for secret in ["/signin/", "/join/"] {
        if path.starts_with(secret) {
            return format!("{secret}…");
        }
    }
    path.to_string()
}

/// Settings of `preflab serve`.
#[derive(Debug, Clone)]
pub struct ServeConfig {
    /// Listen address.
    pub addr: SocketAddr,
    /// Data dir.
    pub data_dir: PathBuf,
    /// Database URL; `None`: SQLite in the data dir.
    pub database_url: Option<String>,
    /// The URL people reach the server at (printed links; `https://` turns on Secure cookies).
    pub public_url: Option<String>,
    /// Make the demo project when the database has no project.
    pub demo: bool,
    /// Run the job worker in this process.
    pub worker: bool,
    /// The most space one researcher's uploads may take, bytes.
    pub max_upload_space_bytes: u64,
    /// Connections: how many at once, how long for a request's head, the shutdown's grace.
    pub limits: listen::ConnLimits,
    /// The most steps one run may ask for.
    pub max_run_steps: usize,
}

/// What a started server tells its caller.
pub struct Started {
    /// The bound address.
    pub addr: SocketAddr,
    /// The base URL printed.
    pub url: String,
    /// A one-time admin sign-in link.
    pub admin_link: String,
    /// An annotator invite link to the demo project, if one was made now.
    pub demo_invite: Option<String>,
}

/// Connects, migrates, prepares the first-start demo, binds; then serves until `shutdown`
/// resolves. `on_start` gets the links once listening.
pub async fn serve(
    cfg: ServeConfig,
    on_start: impl FnOnce(&Started),
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> anyhow::Result<()> {
    std::fs::create_dir_all(&cfg.data_dir)?;
    let data_dir = cfg.data_dir.canonicalize()?;
    let url = match &cfg.database_url {
        Some(u) => u.clone(),
        None => format!("sqlite://{}?mode=rwc", data_dir.join("preflab.db").display()),
    };
    let config = AppConfig {
        max_upload_space_bytes: cfg.max_upload_space_bytes,
        public_url: cfg.public_url.clone(),
        max_run_steps: cfg.max_run_steps,
        ..AppConfig::new(&data_dir)
    };
    let app = Arc::new(App::connect(&url, config).await.map_err(|e| anyhow::anyhow!("{e}"))?);
    let swept = app.sweep_partial_uploads();
    if swept > 0 {
        tracing::info!("deleted {swept} partial upload(s) left by an earlier process");
    }
    let links = app.start_links(cfg.demo).await.map_err(|e| anyhow::anyhow!("{e}"))?;
    let listener = tokio::net::TcpListener::bind(cfg.addr).await?;
    let addr = listener.local_addr()?;
    let base =
        cfg.public_url.clone().unwrap_or_else(|| format!("http://{addr}")).trim_end_matches('/').to_string();
    let state = AppState { app: app.clone(), secure_cookies: base.starts_with("https://") };
    // The root token: cancelled on shutdown, it stops the worker and the job it runs, and
    // ends the pages' live streams.
    let stop = app.shutdown.clone();
    let worker = cfg.worker.then(|| {
        let id = format!("{}-{}", std::process::id(), &random_token()[..6]);
        tokio::spawn(crate::app::jobs::run_worker(app.clone(), id, stop.clone()))
    });
    on_start(&Started {
        addr,
        url: base.clone(),
        admin_link: format!("{base}{}", links.signin_path),
        demo_invite: links.demo_invite.map(|p| format!("{base}{p}")),
    });
    tracing::info!(
        max_connections = cfg.limits.max_connections,
        header_read_timeout_s = cfg.limits.header_read_timeout.as_secs_f64(),
        "listening on {addr}"
    );
    listen::serve(listener, router(state), cfg.limits, {
        let stop = stop.clone();
        async move {
            shutdown.await;
            stop.cancel();
        }
    })
    .await;
    if let Some(w) = worker {
        // The job mid-way stops at its next step (a run checkpoints) and goes back to the
        // queue; a step of the paper's network can take seconds, hence the wait.
        let _ = tokio::time::timeout(Duration::from_secs(30), w).await;
    }
    Ok(())
}

/// The files of a multipart form: each field that carries a file name, with its bytes (the
/// route's body limit bounds them all); at most eight.
pub(crate) async fn multipart_files(
    mut mp: axum::extract::Multipart,
) -> Result<Vec<(String, Vec<u8>)>, error::HttpError> {
    let bad = |m: String| error::HttpError::new(StatusCode::UNPROCESSABLE_ENTITY, m);
    let mut files = Vec::new();
    while let Some(field) = mp.next_field().await.map_err(|e| bad(format!("upload: {e}")))? {
        let Some(name) = field.file_name().map(str::to_string) else { continue };
        if files.len() == 8 {
            return Err(bad("more than eight files in one upload".into()));
        }
        let body = field.bytes().await.map_err(|e| bad(format!("upload: {e}")))?;
        files.push((name, body.to_vec()));
    }
    Ok(files)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_access_log_never_writes_a_routes_token() {
        for (spec, _) in route_table(1 << 20) {
            if spec.path.contains("{token}") {
                let path = spec.path.replace("{token}", "s3cr3t-t0ken");
                let logged = loggable_path(&path);
                assert!(!logged.contains("s3cr3t"), "{} is logged as {logged}", spec.path);
            }
        }
        assert_eq!(loggable_path("/api/v1/projects/3"), "/api/v1/projects/3");
    }
}
