//! The JSON API under `/api/v1`: everything the pages do, for scripts and simulated crowds
//! (API tokens in `Authorization: Bearer`). Handlers parse, call the app, serialize.

use super::AppState;
use super::auth::{Auth, hash_password};
use super::error::{HttpError, Json, Query};
use crate::app::members::{MemberRole, MemberRow};
use crate::app::projects::CreateProject;
use crate::app::stats::ProjectStats;
use crate::app::work::{Next, ShownPair, SubmitRequest, Submitted};
use crate::app::{ApiTokenRow, InviteRow, Job, LabelImportRow, LabelRow, PairRow, ProjectRow, Role, UserRow};
use axum::extract::{Path, State};
use axum::http::StatusCode;
use serde::{Deserialize, Serialize};

/// `GET /healthz`: 200 when the database answers.
pub async fn healthz(State(st): State<AppState>) -> Result<&'static str, HttpError> {
    st.app.ping().await?;
    Ok("ok")
}

/// `GET /api/v1/me`.
pub async fn me(auth: Auth) -> Json<UserRow> {
    Json(auth.user)
}

/// `GET /api/v1/projects`.
pub async fn projects(State(st): State<AppState>, auth: Auth) -> Result<Json<Vec<ProjectRow>>, HttpError> {
    Ok(Json(st.app.visible_projects(&auth.user).await?))
}

/// A created project and the job preparing it.
#[derive(Serialize)]
pub struct Created {
    /// The project (status `preparing`).
    pub project: ProjectRow,
    /// Poll `GET /api/v1/jobs/{job_id}`.
    pub job_id: i64,
}

/// `POST /api/v1/projects`.
pub async fn create_project(
    State(st): State<AppState>,
    auth: Auth,
    Json(req): Json<CreateProject>,
) -> Result<Json<Created>, HttpError> {
    // Only the server names an uploaded file (the upload form streams it to a random name);
    // a client that could name one could point a project at any file in the data dir.
    if matches!(req.source, crate::app::projects::Source::Upload { .. }) {
        return Err(HttpError::bad_request(
            "source kind \"upload\" is set by the server: upload the file with POST /projects/upload",
        ));
    }
    let (project, job_id) = st.app.create_project(req, Some(auth.user.id)).await?;
    Ok(Json(Created { project, job_id }))
}

/// `GET /api/v1/projects/{id}`: annotators see their own project only.
pub async fn project(
    State(st): State<AppState>,
    auth: Auth,
    Path(id): Path<i64>,
) -> Result<Json<serde_json::Value>, HttpError> {
    let p = st.app.project_for(&auth.user, id).await?;
    if auth.user.role == Role::Annotator {
        // What the annotator page needs, not the researcher's settings.
        return Ok(Json(serde_json::json!({
            "id": p.id, "name": p.settings.name, "status": p.status, "instructions": p.settings.instructions,
            "practice_pairs": p.settings.practice_pairs,
        })));
    }
    Ok(Json(serde_json::to_value(p).map_err(|e| HttpError::bad_request(e.to_string()))?))
}

/// `POST /api/v1/projects/{id}/settings`: change name, instructions, k, shares, lease,
/// completion code.
pub async fn update_settings(
    State(st): State<AppState>,
    Path(id): Path<i64>,
    Json(u): Json<crate::app::projects::UpdateSettings>,
) -> Result<Json<ProjectRow>, HttpError> {
    Ok(Json(st.app.update_settings(id, &u).await?))
}

/// `GET /api/v1/projects/{id}/stats`.
pub async fn stats(State(st): State<AppState>, Path(id): Path<i64>) -> Result<Json<ProjectStats>, HttpError> {
    Ok(Json(st.app.stats(id).await?))
}

/// Body of `next`.
#[derive(Deserialize, Default)]
pub struct NextRequest {
    /// Pairs the client already holds (the one on screen, when prefetching).
    #[serde(default)]
    pub exclude: Vec<i64>,
}

/// `POST /api/v1/projects/{id}/next`: leases the next pair.
pub async fn next(
    State(st): State<AppState>,
    auth: Auth,
    Path(id): Path<i64>,
    body: axum::body::Bytes,
) -> Result<Json<Next>, HttpError> {
    // The body is optional: an empty one means "nothing held".
    let req: NextRequest = if body.iter().all(u8::is_ascii_whitespace) {
        NextRequest::default()
    } else {
        serde_json::from_slice(&body).map_err(|e| HttpError::bad_request(format!("body: {e}")))?
    };
    Ok(Json(st.app.next_pair(&auth.user, id, &req.exclude).await?))
}

/// `POST /api/v1/labels`: stores a label (idempotent by `idempotency_key`).
pub async fn submit(
    State(st): State<AppState>,
    auth: Auth,
    Json(req): Json<SubmitRequest>,
) -> Result<Json<Submitted>, HttpError> {
    Ok(Json(st.app.submit(&auth.user, &req).await?))
}

/// `POST /api/v1/labels/{id}/undo`: takes back the caller's label; returns its pair to show.
pub async fn undo(
    State(st): State<AppState>,
    auth: Auth,
    Path(id): Path<i64>,
) -> Result<Json<ShownPair>, HttpError> {
    Ok(Json(st.app.undo(&auth.user, id).await?))
}

/// `GET /api/v1/me/labels`: the caller's own labels.
pub async fn my_labels(
    State(st): State<AppState>,
    auth: Auth,
) -> Result<Json<Vec<crate::app::work::MyLabel>>, HttpError> {
    Ok(Json(st.app.my_labels(&auth.user).await?))
}

/// `GET /api/v1/projects/{id}/labels`: the labels that count (practice answers left out).
pub async fn labels(
    State(st): State<AppState>,
    Path(id): Path<i64>,
) -> Result<Json<Vec<LabelRow>>, HttpError> {
    Ok(Json(st.app.project_labels(id).await?))
}

/// `POST /api/v1/projects/{id}/labels/import[?name=FILE]`: a preflab JSON Lines label file as
/// the body. 202: the import and the job that reads it (`GET /api/v1/jobs/{job}` follows it).
pub async fn import_labels(
    State(st): State<AppState>,
    auth: Auth,
    Path(id): Path<i64>,
    Query(q): Query<ImportQuery>,
    body: axum::body::Bytes,
) -> Result<(StatusCode, Json<serde_json::Value>), HttpError> {
    let name = q.name.as_deref().unwrap_or("labels.jsonl");
    let (import, job) = st.app.queue_label_import(id, auth.user.id, name, &body).await?;
    Ok((StatusCode::ACCEPTED, Json(serde_json::json!({"import": import, "job": job}))))
}

/// `POST /api/v1/projects/{id}/labels/uni-rlhf` (multipart: the triple's three files, any
/// field names, each with the file name Uni-RLHF gave it): crowd labels as the `uni-rlhf`
/// annotator's. 202 as for a JSON Lines import.
pub async fn import_uni_rlhf(
    State(st): State<AppState>,
    auth: Auth,
    Path(id): Path<i64>,
    mp: axum::extract::Multipart,
) -> Result<(StatusCode, Json<serde_json::Value>), HttpError> {
    let files = super::multipart_files(mp).await?;
    let (import, job) = st.app.queue_uni_rlhf_import(id, auth.user.id, files).await?;
    Ok((StatusCode::ACCEPTED, Json(serde_json::json!({"import": import, "job": job}))))
}

/// Body of a member change.
#[derive(Deserialize)]
pub struct MemberRequest {
    /// The user's name.
    pub name: String,
    /// `owner`, `editor`, `viewer`, or `remove`.
    pub role: String,
}

/// A submitted member role: `None` for `remove`.
pub fn member_role(s: &str) -> Result<Option<MemberRole>, HttpError> {
    if s == "remove" {
        return Ok(None);
    }
    MemberRole::parse(s).map(Some).ok_or_else(|| {
        HttpError::new(
            StatusCode::UNPROCESSABLE_ENTITY,
            format!("role {s:?}: expected owner, editor, viewer or remove"),
        )
    })
}

/// `GET /api/v1/projects/{id}/members`.
pub async fn members(
    State(st): State<AppState>,
    Path(id): Path<i64>,
) -> Result<Json<Vec<MemberRow>>, HttpError> {
    Ok(Json(st.app.members(id).await?))
}

/// `POST /api/v1/projects/{id}/members`: adds a member, changes their role or removes them;
/// answers the members.
pub async fn set_member(
    State(st): State<AppState>,
    Path(id): Path<i64>,
    Json(m): Json<MemberRequest>,
) -> Result<Json<Vec<MemberRow>>, HttpError> {
    st.app.set_member(id, m.name.trim(), member_role(&m.role)?).await?;
    Ok(Json(st.app.members(id).await?))
}

/// Query of a label import.
#[derive(Deserialize)]
pub struct ImportQuery {
    /// The file's name, shown on the project page.
    pub name: Option<String>,
}

/// `GET /api/v1/projects/{id}/label-imports`: the project's imports, newest first.
pub async fn label_imports(
    State(st): State<AppState>,
    Path(id): Path<i64>,
) -> Result<Json<Vec<LabelImportRow>>, HttpError> {
    Ok(Json(st.app.label_imports(id).await?))
}

/// Body of a gold answer.
#[derive(Deserialize)]
pub struct GoldRequest {
    /// The known y: 0 (a better), 0.5 (equal) or 1 (b better).
    pub y: f64,
}

/// `POST /api/v1/pairs/{id}/gold`: the researcher's own answer for a gold or practice pair
/// (replacing the oracle's).
pub async fn set_gold(
    State(st): State<AppState>,
    Path(id): Path<i64>,
    Json(req): Json<GoldRequest>,
) -> Result<Json<serde_json::Value>, HttpError> {
    if ![0.0, 0.5, 1.0].contains(&req.y) {
        return Err(HttpError::new(
            axum::http::StatusCode::UNPROCESSABLE_ENTITY,
            format!("y = {}: one of 0, 0.5, 1", req.y),
        ));
    }
    st.app.set_gold(id, req.y).await?;
    Ok(Json(serde_json::json!({"pair_id": id, "gold_y": req.y})))
}

/// `GET /api/v1/projects/{id}/pairs`: a project's pairs with segments and gold answers.
pub async fn pairs(State(st): State<AppState>, Path(id): Path<i64>) -> Result<Json<Vec<PairRow>>, HttpError> {
    Ok(Json(st.app.project_pairs(id).await?))
}

/// Body of invite creation.
#[derive(Deserialize)]
pub struct InviteRequest {
    /// A name for the link (e.g. "Prolific batch 1").
    pub name: String,
    /// The most annotator accounts the link makes (default 500, at most 100 000).
    #[serde(default)]
    pub max_accounts: Option<i64>,
}

/// A new invite with its link (shown once: only its hash is stored).
#[derive(Serialize)]
pub struct NewInvite {
    /// The invite.
    pub invite: InviteRow,
    /// Path of the link; append `?PROLIFIC_PID=...` (or `worker_id=`) for crowd platforms.
    pub path: String,
}

/// Creates an invite for a project.
pub async fn make_invite(
    st: &AppState,
    project_id: i64,
    name: &str,
    max_accounts: Option<i64>,
) -> Result<NewInvite, HttpError> {
    let name = name.trim();
    if name.is_empty() || name.len() > 200 {
        return Err(HttpError::bad_request("invite name must be 1 to 200 characters"));
    }
    let (token, invite) = st.app.create_invite(project_id, name, max_accounts).await?;
    Ok(NewInvite { invite, path: format!("/join/{token}") })
}

/// `POST /api/v1/projects/{id}/invites`.
pub async fn create_invite(
    State(st): State<AppState>,
    Path(id): Path<i64>,
    Json(req): Json<InviteRequest>,
) -> Result<Json<NewInvite>, HttpError> {
    Ok(Json(make_invite(&st, id, &req.name, req.max_accounts).await?))
}

/// `GET /api/v1/projects/{id}/invites`.
pub async fn invites(
    State(st): State<AppState>,
    Path(id): Path<i64>,
) -> Result<Json<Vec<InviteRow>>, HttpError> {
    Ok(Json(st.app.invites(id).await?))
}

/// `POST /api/v1/invites/{id}/revoke`.
pub async fn revoke_invite(
    State(st): State<AppState>,
    Path(id): Path<i64>,
) -> Result<Json<InviteRow>, HttpError> {
    Ok(Json(st.app.revoke_invite(id).await?))
}

/// `GET /api/v1/jobs/{id}`.
pub async fn job(State(st): State<AppState>, Path(id): Path<i64>) -> Result<Json<JobView>, HttpError> {
    let job = st.app.job(id).await?;
    let queue = st.app.queue_place(id).await?;
    Ok(Json(JobView { job, queue }))
}

/// A job with, while it is queued, its place in the queue.
#[derive(Serialize)]
pub struct JobView {
    /// The job.
    #[serde(flatten)]
    pub job: Job,
    /// Queued: how many jobs run before it and when the running one expects to end.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub queue: Option<crate::app::jobs::QueuePlace>,
}

/// Body of token creation.
#[derive(Deserialize)]
pub struct TokenRequest {
    /// What the token is for.
    pub name: String,
}

/// `POST /api/v1/tokens`: a new API token for the caller (shown once).
pub async fn create_token(
    State(st): State<AppState>,
    auth: Auth,
    Json(req): Json<TokenRequest>,
) -> Result<Json<serde_json::Value>, HttpError> {
    let (token, row) = make_token(&st, &auth.user, &req.name).await?;
    Ok(Json(serde_json::json!({"token": token, "id": row.id, "name": row.name})))
}

/// Creates an API token for `user`.
pub async fn make_token(
    st: &AppState,
    user: &UserRow,
    name: &str,
) -> Result<(String, ApiTokenRow), HttpError> {
    let name = name.trim();
    if name.is_empty() || name.len() > 200 {
        return Err(HttpError::bad_request("token name must be 1 to 200 characters"));
    }
    Ok(st.app.create_api_token(user.id, name).await?)
}

/// `POST /api/v1/tokens/{id}/revoke`.
pub async fn revoke_token(
    State(st): State<AppState>,
    auth: Auth,
    Path(id): Path<i64>,
) -> Result<Json<serde_json::Value>, HttpError> {
    st.app.revoke_api_token(auth.user.id, id).await?;
    Ok(Json(serde_json::json!({"revoked": id})))
}

/// Body of user creation.
#[derive(Deserialize)]
pub struct UserRequest {
    /// Name (sign-in name).
    pub name: String,
    /// `researcher` or `admin`.
    pub role: String,
    /// Password, at least 10 characters.
    pub password: String,
}

/// `POST /api/v1/users` (admin): a researcher or admin account with a password.
pub async fn create_user(
    State(st): State<AppState>,
    Json(req): Json<UserRequest>,
) -> Result<Json<UserRow>, HttpError> {
    Ok(Json(make_user(&st, &req).await?))
}

/// Creates a staff account.
pub async fn make_user(st: &AppState, req: &UserRequest) -> Result<UserRow, HttpError> {
    let role = match Role::parse(&req.role) {
        Some(r @ (Role::Researcher | Role::Admin)) => r,
        _ => return Err(HttpError::bad_request(format!("role {:?}: researcher or admin", req.role))),
    };
    let name = req.name.trim();
    // A taken name (an invite's generated annotator names included) is a 409 from the store.
    if name.is_empty() || name.len() > 100 {
        return Err(HttpError::bad_request("name must be 1 to 100 characters"));
    }
    if req.password.chars().count() < 10 {
        return Err(HttpError::bad_request("password must be at least 10 characters"));
    }
    let hash = hash_password(&req.password)?;
    Ok(st.app.create_user(name, role, &hash).await?)
}
