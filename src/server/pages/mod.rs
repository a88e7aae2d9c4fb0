//! Pages for people (askama templates in `templates/`): sign-in, the researcher's projects
//! and dashboard, and the annotator's labeling page (whose player is `web/annotate.ts`).

mod dashboard;
mod label_browser;
mod run;
mod signin;

use dashboard::project_page;
pub(crate) use dashboard::project_page_refusing;
pub use dashboard::{Refused, Section, section_route, to_section};
pub use label_browser::{labels_json, labels_page, pair_frames};
pub use run::{compare_page, run_page};
pub use signin::*;

use super::AppState;
use super::api::{UserRequest, make_invite, make_token, make_user};
use super::auth::Auth;
use super::error::HttpError;
use super::forms::{Fields, FormName, Reply, field, number};
use crate::app::projects::{CreateProject, Source};
use crate::app::uploads::UploadForm;
use crate::app::{ProjectRow, UserRow};
use askama::Template;
use askama_web::WebTemplate;
use axum::extract::{Form, Multipart, Path, State};
use axum::http::{HeaderMap, StatusCode, header};
use axum::response::{IntoResponse, Redirect, Response};
use serde::Deserialize;

#[derive(Template, WebTemplate)]
#[template(path = "projects.html")]
struct ProjectsPage {
    user: UserRow,
    csrf: String,
    projects: Vec<ProjectRow>,
    envs: Vec<&'static str>,
    gym_envs: Vec<&'static str>,
    new_token: Option<String>,
    message: Option<String>,
}

async fn projects_page(
    st: &AppState,
    auth: &Auth,
    new_token: Option<String>,
    message: Option<String>,
) -> Result<Response, HttpError> {
    Ok(ProjectsPage {
        user: auth.user.clone(),
        csrf: auth.csrf.clone().unwrap_or_default(),
        projects: st.app.visible_projects(&auth.user).await?,
        envs: crate::envs::ENV_NAMES.to_vec(),
        gym_envs: crate::envs::GYM_SUGGESTIONS.to_vec(),
        new_token,
        message,
    }
    .into_response())
}

/// `GET /projects`.
pub async fn projects(State(st): State<AppState>, auth: Auth) -> Result<Response, HttpError> {
    projects_page(&st, &auth, None, None).await
}

/// The new-project form.
#[derive(Deserialize)]
pub struct NewProjectForm {
    name: String,
    env: String,
    policy: String,
    steps: usize,
    seed: u64,
    segment_len: usize,
    labels_per_pair: i64,
    gold_share: f64,
    repeat_share: f64,
    practice_pairs: i64,
    #[serde(default)]
    instructions: String,
    #[serde(default)]
    completion_code: String,
}

/// `POST /projects`: a project on a generated dataset.
pub async fn create_project(
    State(st): State<AppState>,
    auth: Auth,
    Form(f): Form<NewProjectForm>,
) -> Result<Response, HttpError> {
    let source = Source::Generate { policy: f.policy, steps: f.steps, seed: f.seed };
    let req = CreateProject {
        segment_len: f.segment_len,
        labels_per_pair: f.labels_per_pair,
        gold_share: f.gold_share,
        repeat_share: f.repeat_share,
        practice_pairs: f.practice_pairs,
        instructions: f.instructions,
        completion_code: f.completion_code,
        ..CreateProject::new(&f.name, Some(&f.env), source)
    };
    match st.app.create_project(req, Some(auth.user.id)).await {
        Ok((p, _)) => Ok(Redirect::to(&format!("/projects/{}", p.id)).into_response()),
        Err(e) => projects_page(&st, &auth, None, Some(e.to_string()))
            .await
            .map(|r| (StatusCode::UNPROCESSABLE_ENTITY, r).into_response()),
    }
}

/// `POST /projects/upload` (multipart: `name`, `env`, `segment_len`, `labels_per_pair`,
/// `file`): the file is streamed to the data dir under the size limit, then a job validates it.
pub async fn upload(
    State(st): State<AppState>,
    auth: Auth,
    mut mp: Multipart,
) -> Result<Response, HttpError> {
    let bad = |m: String| HttpError::new(StatusCode::UNPROCESSABLE_ENTITY, m).page();
    let app_err = |e: crate::app::AppError| HttpError::from(e).page();
    // However the request ends short of a project (cut off, refused, the client gone and this
    // future dropped), dropping the upload deletes what it wrote.
    let mut upload = st.app.begin_upload(auth.user.id).await.map_err(app_err)?;
    let idle = st.app.config().upload_idle;
    let stalled =
        || bad(format!("the upload stalled: nothing arrived for {} s", idle.as_secs_f64().round() as u64));
    let mut form = UploadForm { segment_len: 50, labels_per_pair: 3, ..UploadForm::default() };
    while let Some(mut field) = tokio::time::timeout(idle, mp.next_field())
        .await
        .map_err(|_| stalled())?
        .map_err(|e| bad(format!("upload: {e}")))?
    {
        let field_name = field.name().unwrap_or("").to_string();
        if field_name == "file" {
            form.file_name = field.file_name().unwrap_or_default().to_string();
            while let Some(chunk) = tokio::time::timeout(idle, field.chunk())
                .await
                .map_err(|_| stalled())?
                .map_err(|e| bad(format!("upload interrupted: {e}")))?
            {
                upload.write(&chunk).await.map_err(app_err)?;
            }
            upload.finish().await.map_err(app_err)?;
            continue;
        }
        let text = tokio::time::timeout(idle, field.text())
            .await
            .map_err(|_| stalled())?
            .map_err(|e| bad(e.to_string()))?;
        let number = |what: &str| format!("{what} {text:?} is not a number");
        match field_name.as_str() {
            "name" => form.name = text,
            "env" => form.env = text,
            "segment_len" => {
                form.segment_len = text.trim().parse().map_err(|_| bad(number("segment_len")))?
            }
            "labels_per_pair" => {
                form.labels_per_pair = text.trim().parse().map_err(|_| bad(number("labels_per_pair")))?
            }
            _ => {}
        }
    }
    let p =
        st.app.create_uploaded_project(upload, form, auth.user.id).await.map_err(|e| bad(e.to_string()))?;
    Ok(Redirect::to(&format!("/projects/{}", p.id)).into_response())
}

/// `POST /projects/{id}/settings` (the settings form). A number that is not one is refused
/// naming its field; the form's hidden `version` makes a save against newer settings a
/// conflict that says what changed.
pub async fn update_settings(
    State(st): State<AppState>,
    auth: Auth,
    headers: HeaderMap,
    reply: Reply,
    Path(id): Path<i64>,
    Form(f): Form<Fields>,
) -> Result<Response, HttpError> {
    let parsed = settings_of(&f);
    let result = match parsed {
        Ok(u) => st.app.update_settings(id, &u).await.map_err(HttpError::from),
        Err(e) => Err(e),
    };
    match result {
        Ok(p) => Ok(reply.done(
            format!("Saved: version {}.", p.settings_version),
            serde_json::json!({"settings_version": p.settings_version}),
            &format!("/projects/{id}/settings?saved=settings"),
        )),
        Err(e) => reply.refuse(&st, &auth, &headers, id, FormName::Settings, e, &f).await,
    }
}

/// The settings form's fields as the app's request.
fn settings_of(f: &Fields) -> Result<crate::app::projects::UpdateSettings, HttpError> {
    let text = |name: &str| f.iter().find(|(k, _)| k == name).map(|(_, v)| v.clone()).unwrap_or_default();
    let need = |name: &'static str, v: Option<i64>| {
        v.ok_or_else(|| HttpError::bad_request(format!("{name} is empty")).on(name))
    };
    Ok(crate::app::projects::UpdateSettings {
        name: text("name"),
        instructions: text("instructions"),
        labels_per_pair: need("labels_per_pair", number(f, "labels_per_pair")?)?,
        gold_share: number(f, "gold_share")?.unwrap_or(0.0),
        repeat_share: number(f, "repeat_share")?.unwrap_or(0.0),
        lease_seconds: need("lease_seconds", number(f, "lease_seconds")?)?,
        completion_code: text("completion_code"),
        sampler: field(f, "sampler").map(str::to_string),
        retrain_every: number(f, "retrain_every")?,
        aggregation: field(f, "aggregation").map(str::to_string),
        version: number(f, "version")?,
    })
}

/// `POST /projects/{id}/invites`: a new link, shown once (beside the button, or on the Crowd
/// section without a script).
pub async fn create_invite(
    State(st): State<AppState>,
    auth: Auth,
    headers: HeaderMap,
    reply: Reply,
    Path(id): Path<i64>,
    Form(f): Form<Fields>,
) -> Result<Response, HttpError> {
    let made = async {
        let max = number::<i64>(&f, "max_accounts")?;
        make_invite(&st, id, field(&f, "name").unwrap_or(""), max).await
    };
    match made.await {
        Ok(inv) if reply.json => {
            let link = format!("{}{}", dashboard::base_url(&st, &headers), inv.path);
            Ok(reply.done(
                "Invite link (shown once; add ?PROLIFIC_PID={{%PROLIFIC_PID%}} for Prolific):",
                serde_json::json!({"link": link}),
                "",
            ))
        }
        Ok(inv) => project_page(&st, &auth, &headers, id, Section::Crowd, Some(inv)).await,
        Err(e) => reply.refuse(&st, &auth, &headers, id, FormName::Invite, e, &f).await,
    }
}

/// `POST /invites/{id}/revoke`.
pub async fn revoke_invite(
    State(st): State<AppState>,
    auth: Auth,
    headers: HeaderMap,
    reply: Reply,
    Path(id): Path<i64>,
) -> Result<Response, HttpError> {
    let inv = st.app.invite(id).await.map_err(|e| reply.error(e))?;
    match st.app.revoke_invite(id).await {
        Ok(_) => Ok(reply.done(
            format!("Revoked {:?}: its link makes no more accounts.", inv.name),
            serde_json::json!({}),
            &Section::Crowd.path(inv.project_id),
        )),
        Err(e) => reply.refuse(&st, &auth, &headers, inv.project_id, FormName::Revoke, e, &vec![]).await,
    }
}

/// `GET /invites/{id}/revoke` (the address a refused revoke leaves): the invite's section.
pub async fn revoke_invite_page(
    State(st): State<AppState>,
    Path(id): Path<i64>,
) -> Result<Response, HttpError> {
    let inv = st.app.invite(id).await.map_err(|e| HttpError::from(e).page())?;
    Ok(Redirect::to(&Section::Crowd.path(inv.project_id)).into_response())
}

/// The token form.
#[derive(Deserialize)]
pub struct TokenForm {
    name: String,
}

/// `POST /tokens`: a new API token, shown once.
pub async fn create_token(
    State(st): State<AppState>,
    auth: Auth,
    Form(f): Form<TokenForm>,
) -> Result<Response, HttpError> {
    let (token, _) = make_token(&st, &auth.user, &f.name).await.map_err(HttpError::page)?;
    projects_page(&st, &auth, Some(token), None).await
}

/// The account form (admin).
#[derive(Deserialize)]
pub struct UserForm {
    name: String,
    role: String,
    password: String,
}

/// `POST /users` (admin): a staff account.
pub async fn create_user(
    State(st): State<AppState>,
    auth: Auth,
    Form(f): Form<UserForm>,
) -> Result<Response, HttpError> {
    let req = UserRequest { name: f.name, role: f.role, password: f.password };
    let msg = match make_user(&st, &req).await {
        Ok(u) => format!("created {} ({})", u.name, u.role.as_str()),
        Err(e) => e.message,
    };
    projects_page(&st, &auth, None, Some(msg)).await
}

#[derive(Template, WebTemplate)]
#[template(path = "annotate.html")]
struct AnnotatePage {
    csrf: String,
    project_id: i64,
    name: String,
    instructions: String,
    user: UserRow,
}

/// `GET /projects/{id}/annotate`: the labeling page (staff may open it to try it).
pub async fn annotate(
    State(st): State<AppState>,
    auth: Auth,
    Path(id): Path<i64>,
) -> Result<Response, HttpError> {
    let p = st.app.project_for(&auth.user, id).await.map_err(|e| HttpError::from(e).page())?;
    Ok(AnnotatePage {
        csrf: auth.csrf.clone().unwrap_or_default(),
        project_id: p.id,
        name: p.settings.name,
        instructions: p.settings.instructions,
        user: auth.user,
    }
    .into_response())
}

/// `POST /projects/{id}/members` (`name`, `role`: `owner`, `editor`, `viewer` or `remove`):
/// adds a member, changes their role or removes them.
pub async fn set_member(
    State(st): State<AppState>,
    auth: Auth,
    headers: HeaderMap,
    reply: Reply,
    Path(id): Path<i64>,
    Form(f): Form<Fields>,
) -> Result<Response, HttpError> {
    let name = field(&f, "name").unwrap_or("").trim().to_string();
    let done = async {
        let role = crate::server::api::member_role(field(&f, "role").unwrap_or(""))?;
        st.app.set_member(id, &name, role).await.map_err(HttpError::from)?;
        Ok::<_, HttpError>(role)
    };
    match done.await {
        Ok(role) => {
            let said = match role {
                Some(r) => format!("{name} is now {}.", r.as_str()),
                None => format!("{name} is no longer a member."),
            };
            Ok(reply.done(said, serde_json::json!({}), &Section::Settings.path(id)))
        }
        Err(e) => reply.refuse(&st, &auth, &headers, id, FormName::Member, e, &f).await,
    }
}

/// `POST /projects/{id}/import` (multipart `file`): a label file from the Crowd section.
pub async fn import_labels(
    State(st): State<AppState>,
    auth: Auth,
    headers: HeaderMap,
    reply: Reply,
    Path(id): Path<i64>,
    mut mp: Multipart,
) -> Result<Response, HttpError> {
    let bad = |m: String| HttpError::new(StatusCode::UNPROCESSABLE_ENTITY, m);
    let read = async {
        let (mut body, mut name) = (Vec::new(), String::new());
        while let Some(field) = mp.next_field().await.map_err(|e| bad(format!("upload: {e}")))? {
            if field.name() == Some("file") {
                name = field.file_name().unwrap_or("labels.jsonl").to_string();
                body = field.bytes().await.map_err(|e| bad(format!("upload: {e}")))?.to_vec();
            }
        }
        st.app.queue_label_import(id, auth.user.id, &name, &body).await.map_err(HttpError::from)
    };
    match read.await {
        Ok((i, _job)) => Ok(reply.done(
            format!("Import {} of {:?} queued: its labels count once it is done.", i.id, i.file_name),
            serde_json::json!({"import_id": i.id}),
            &Section::Crowd.path(id),
        )),
        Err(e) => reply.refuse(&st, &auth, &headers, id, FormName::Import, e, &vec![]).await,
    }
}

/// `POST /projects/{id}/import/uni-rlhf` (multipart `files`: the triple): crowd labels from
/// the Crowd section.
pub async fn import_uni_rlhf(
    State(st): State<AppState>,
    auth: Auth,
    headers: HeaderMap,
    reply: Reply,
    Path(id): Path<i64>,
    mp: Multipart,
) -> Result<Response, HttpError> {
    let read = async {
        let files = super::multipart_files(mp).await?;
        st.app.queue_uni_rlhf_import(id, auth.user.id, files).await.map_err(HttpError::from)
    };
    match read.await {
        Ok((i, _job)) => Ok(reply.done(
            format!("Import {} of {:?} queued: its labels count once it is done.", i.id, i.file_name),
            serde_json::json!({"import_id": i.id}),
            &Section::Crowd.path(id),
        )),
        Err(e) => reply.refuse(&st, &auth, &headers, id, FormName::UniRlhf, e, &vec![]).await,
    }
}

fn download(name: &str, mime: &'static str, body: Vec<u8>) -> Response {
    let disp = format!("attachment; filename=\"{name}\"");
    ([(header::CONTENT_TYPE, mime.to_string()), (header::CONTENT_DISPOSITION, disp)], body).into_response()
}

/// `GET /projects/{id}/export/labels.jsonl`.
pub async fn export_jsonl(State(st): State<AppState>, Path(id): Path<i64>) -> Result<Response, HttpError> {
    let body = st.app.export_jsonl(id).await.map_err(|e| HttpError::from(e).page())?;
    Ok(download(&format!("project-{id}-labels.jsonl"), "application/x-ndjson", body.into_bytes()))
}

/// `GET /projects/{id}/export/labels.csv`.
pub async fn export_csv(State(st): State<AppState>, Path(id): Path<i64>) -> Result<Response, HttpError> {
    let body = st.app.export_csv(id).await.map_err(|e| HttpError::from(e).page())?;
    Ok(download(&format!("project-{id}-labels.csv"), "text/csv", body.into_bytes()))
}

/// `GET /projects/{id}/export/uni-rlhf/{part}` with part `human_label`, `indices_1` or
/// `indices_2`: one file of the Uni-RLHF triple.
pub async fn export_uni_rlhf(
    State(st): State<AppState>,
    Path((id, part)): Path<(i64, String)>,
) -> Result<Response, HttpError> {
    if !["human_label", "indices_1", "indices_2"].contains(&part.as_str()) {
        return Err(HttpError::new(
            StatusCode::NOT_FOUND,
            format!("{part:?}: one of human_label, indices_1, indices_2"),
        ));
    }
    let files = st.app.export_uni_rlhf(id).await.map_err(|e| HttpError::from(e).page())?;
    let (name, bytes) = files
        .into_iter()
        .find(|(n, _)| n.starts_with(&format!("{part}_")))
        .ok_or_else(|| HttpError::new(StatusCode::INTERNAL_SERVER_ERROR, "export is missing a file"))?;
    Ok(download(&name, "application/octet-stream", bytes))
}
