//! Pages for people (askama templates in `templates/`): sign-in, the researcher's projects
//! and dashboard, and the annotator's labeling page (whose player is `web/annotate.ts`).

mod label_browser;
mod run;
mod signin;

pub use label_browser::{labels_json, labels_page, pair_frames};
pub use run::{compare_page, run_page};
pub use signin::*;

use super::AppState;
use super::api::{NewInvite, UserRequest, make_invite, make_token, make_user};
use super::auth::{Auth, is_secure};
use super::error::HttpError;
use crate::app::members::{MemberRole, MemberRow};
use crate::app::projects::{CreateProject, Source};
use crate::app::stats::ProjectStats;
use crate::app::uploads::UploadForm;
use crate::app::{
    InviteRow, Job, JobStatus, LabelImportRow, ProjectRow, RelabelRow, RewardVersionRow, UserRow,
};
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

#[derive(Template, WebTemplate)]
#[template(path = "project.html")]
struct ProjectPage {
    user: UserRow,
    csrf: String,
    project: ProjectRow,
    /// Its dataset's name, rows and episodes.
    dataset: Option<crate::app::DatasetRow>,
    stats: ProjectStats,
    invites: Vec<InviteRow>,
    new_invite: Option<NewInvite>,
    job: Option<Job>,
    base: String,
    versions: Vec<RewardVersionRow>,
    relabels: Vec<RelabelRow>,
    runs: Vec<crate::app::runs::RunView>,
    jobs: Vec<Job>,
    imports: Vec<LabelImportRow>,
    members: Vec<MemberRow>,
    is_owner: bool,
    forms: Vec<AlgoForm>,
    /// The run form as it was sent, with why it was refused: shown inline, inputs kept.
    run_form: Option<RunFormEcho>,
    /// Who each annotator is (worker id, invite), by user id.
    people: std::collections::HashMap<i64, crate::app::Person>,
}

/// A refused run form: the message and every field as the researcher typed it.
pub(crate) struct RunFormEcho {
    /// Why the launch was refused (names the field).
    pub error: String,
    /// The submitted fields by name (`steps`, `dtr.eta_max`, ...).
    pub values: std::collections::HashMap<String, String>,
}

/// The run form's fields of one learner: the resolved defaults for the project's environment,
/// each with its doc comment.
struct AlgoForm {
    algo: &'static str,
    /// Its default gradient steps here (what an empty steps field gives).
    steps: String,
    fields: Vec<(String, String, &'static str)>,
    /// The measured pace here: seconds per step, evaluations included, of the newest
    /// finished run of this learner in the project, and that run's id.
    pace: Option<(f64, i64)>,
}

impl AlgoForm {
    /// What a launch with the default steps would take at the measured pace.
    fn estimate(&self) -> String {
        match (self.pace, self.steps.parse::<f64>()) {
            (Some((pace, run)), Ok(steps)) => format!(
                "about {} for {steps} steps, at the pace of run {run} here ({:.3} s a step with its evaluations)",
                duration(pace * steps),
                pace
            ),
            _ => format!("no {} run has finished in this project yet: no pace to estimate from", self.algo),
        }
    }
}

/// Seconds as a person reads them: "40 s", "12 min", "1.6 h".
fn duration(s: f64) -> String {
    if s < 90.0 {
        format!("{s:.0} s")
    } else if s < 5400.0 {
        format!("{:.0} min", s / 60.0)
    } else {
        format!("{:.1} h", s / 3600.0)
    }
}

/// Seconds per step (training and evaluations) of the newest finished run of each learner.
fn paces(runs: &[crate::app::runs::RunView]) -> std::collections::HashMap<String, (f64, i64)> {
    let mut out = std::collections::HashMap::new();
    for r in runs {
        let Some(s) = &r.summary else { continue };
        let steps = s["steps"].as_f64().unwrap_or(0.0);
        let secs = s["train_seconds"].as_f64().unwrap_or(0.0) + s["eval_seconds"].as_f64().unwrap_or(0.0);
        if steps > 0.0 && secs > 0.0 && out.get(&r.run.algo).is_none_or(|(_, id)| *id < r.run.id) {
            out.insert(r.run.algo.clone(), (secs / steps, r.run.id));
        }
    }
    out
}

/// The run form's fields for every learner; the launch fields (steps, seed, device) are
/// asked for once, above them.
async fn algo_forms(
    st: &AppState,
    project_id: i64,
    runs: &[crate::app::runs::RunView],
) -> Result<Vec<AlgoForm>, HttpError> {
    use crate::learn::pipeline::{Algo, config_docs};
    let paces = paces(runs);
    let mut out = Vec::new();
    for algo in Algo::ALL {
        let config = st.app.run_defaults(project_id, algo).await?;
        let docs = config_docs(algo);
        let fields = config
            .as_object()
            .into_iter()
            .flatten()
            .filter(|(k, _)| !["steps", "seed", "device"].contains(&k.as_str()))
            .map(|(k, v)| {
                let shown = v.as_str().map_or_else(|| v.to_string(), str::to_string);
                let doc = docs.iter().find(|(f, _)| f == k).map_or("", |(_, d)| *d);
                (k.clone(), shown, doc)
            })
            .collect();
        let steps = config.get("steps").map_or_else(|| "?".into(), serde_json::Value::to_string);
        out.push(AlgoForm { algo: algo.name(), steps, fields, pace: paces.get(algo.name()).copied() });
    }
    Ok(out)
}

impl ProjectPage {
    /// What version `i` (oldest first) covers when it took in more than one retraining
    /// threshold: its new labels and how many of the every-N thresholds it merged (the
    /// automatic retraining waits while one runs, so labels arriving meanwhile go into the
    /// next version together). Empty otherwise.
    fn merged(&self, i: &usize) -> String {
        let every = self.project.settings.retrain_every;
        let Some(v) = self.versions.get(*i) else { return String::new() };
        let before = if *i == 0 { 0 } else { self.versions[*i - 1].label_count };
        if every <= 0 || v.label_count <= before {
            return String::new();
        }
        let crossed = v.label_count / every - before / every;
        if crossed <= 1 {
            return String::new();
        }
        format!(
            " (labels {}–{}: {crossed} thresholds of every {every} merged into one version)",
            before + 1,
            v.label_count
        )
    }
    /// An annotator as the researcher knows them: worker id and invite, else the name.
    fn who(&self, id: &i64) -> String {
        self.people.get(id).map_or_else(|| format!("user {id}"), crate::app::Person::shown)
    }
    /// A run form field's value: as sent when the form comes back refused, else `default`.
    fn run_value(&self, name: &str, default: &str) -> String {
        self.run_form
            .as_ref()
            .and_then(|f| f.values.get(name).cloned())
            .unwrap_or_else(|| default.to_string())
    }
    /// A learner's config field, as [`ProjectPage::run_value`].
    fn config_value(&self, algo: &str, name: &str, default: &str) -> String {
        self.run_value(&format!("{algo}.{name}"), default)
    }
    fn fmt_f(&self, v: &f64) -> String {
        format!("{v:.3}")
    }
    fn job_text(&self, j: &Option<Job>) -> String {
        match j {
            None => "-".into(),
            Some(j) => {
                let s = if j.status == JobStatus::Running && j.cancel_requested {
                    "cancelling".to_string()
                } else {
                    format!("{:?}", j.status).to_lowercase()
                };
                match (&j.progress, j.status) {
                    (Some(p), JobStatus::Running) => match (p["done"].as_u64(), p["total"].as_u64()) {
                        (Some(d), Some(t)) => format!("{s} {d}/{t}"),
                        _ => s,
                    },
                    _ => s,
                }
            }
        }
    }
    /// An in-training evaluation of a run's summary (`last` or `best`), saying which one it
    /// is: score ± its standard error, the step and the episodes.
    fn score(&self, summary: &Option<serde_json::Value>, which: &str) -> String {
        let Some(p) = summary.as_ref().map(|s| &s[which]) else { return "-".into() };
        let Some(v) = p["normalized_score_mean"].as_f64() else { return "-".into() };
        format!(
            "{}{} (in training, step {}, {} episodes)",
            format_args!("{v:.1}"),
            p["normalized_score_se"].as_f64().map(|se| format!(" ± {se:.1}")).unwrap_or_default(),
            p["step"],
            p["episodes"]
        )
    }
    /// An evaluation asked for after training: its score ± standard error, episodes and seed.
    fn evaluation_score(&self, e: &crate::app::runs::EvaluationRow) -> String {
        let report: Option<serde_json::Value> =
            e.report_json.as_deref().and_then(|r| serde_json::from_str(r).ok());
        let Some(v) = report.as_ref().and_then(|r| r["normalized_score_mean"].as_f64()) else {
            return String::new();
        };
        let se = report.as_ref().and_then(|r| r["normalized_score_se"].as_f64());
        format!(
            "{v:.1}{} ({} episodes, seed {}{})",
            se.map(|se| format!(" ± {se:.1}")).unwrap_or_default(),
            e.episodes,
            e.seed,
            if e.best != 0 { ", best policy" } else { "" }
        )
    }
    fn losses(&self, j: &Option<Job>) -> String {
        let Some(p) = j.as_ref().and_then(|j| j.progress.as_ref()) else { return String::new() };
        let l = &p["losses"];
        ["bc", "q", "critic", "actor"]
            .iter()
            .filter_map(|k| l[*k].as_f64().map(|v| format!("{k} {v:.3}")))
            .collect::<Vec<_>>()
            .join(", ")
    }
    fn is_active(&self, j: &Option<Job>) -> bool {
        j.as_ref().is_some_and(|j| matches!(j.status, JobStatus::Queued | JobStatus::Running))
    }
    fn bar_width(&self, v: &Option<f64>) -> String {
        format!("{:.0}", v.unwrap_or(0.0) * 200.0)
    }
    /// A held-out accuracy as what it can say: right pairs of how many, and its 95% interval.
    fn heldout(&self, accuracy: &Option<f64>, pairs: &i64) -> String {
        let Some(a) = *accuracy else { return "n/a (no held-out pairs)".into() };
        let n = (*pairs).max(0) as usize;
        let (lo, hi) = crate::learn::reward::accuracy_interval(a, n);
        format!(
            "{} of {n} ({:.0}%; 95% interval {:.0}–{:.0}%)",
            (a * n as f64).round() as usize,
            100.0 * a,
            100.0 * lo,
            100.0 * hi
        )
    }
    /// A labels-per-hour bar's height: the busiest hour is 60 px, the others in proportion
    /// (at least 1 px, so an empty hour still shows).
    fn hour_bar(&self, n: &usize) -> usize {
        let most = self.stats.per_hour.iter().map(|(_, n)| *n).max().unwrap_or(0).max(1);
        1 + n * 59 / most
    }
    fn fmt_opt(&self, v: &Option<f64>) -> String {
        v.map(|x| format!("{x:.3}")).unwrap_or_else(|| "n/a".into())
    }
    fn pct(&self, n: &usize, d: &usize) -> String {
        let (n, d) = (*n, *d);
        if d == 0 { "n/a".into() } else { format!("{:.0}%", 100.0 * n as f64 / d as f64) }
    }
}

async fn project_page(
    st: &AppState,
    auth: &Auth,
    headers: &HeaderMap,
    id: i64,
    new_invite: Option<NewInvite>,
) -> Result<Response, HttpError> {
    project_page_with(st, auth, headers, id, new_invite, None).await
}

/// The dashboard with a refused run form on it (its message inline, the inputs as sent),
/// answered with the refusal's status.
pub(crate) async fn project_page_refusing_run(
    st: &AppState,
    auth: &Auth,
    headers: &HeaderMap,
    id: i64,
    refused: HttpError,
    values: std::collections::HashMap<String, String>,
) -> Result<Response, HttpError> {
    let status = refused.status;
    let mut page =
        project_page_with(st, auth, headers, id, None, Some(RunFormEcho { error: refused.message, values }))
            .await?;
    *page.status_mut() = status;
    Ok(page)
}

async fn project_page_with(
    st: &AppState,
    auth: &Auth,
    headers: &HeaderMap,
    id: i64,
    new_invite: Option<NewInvite>,
    run_form: Option<RunFormEcho>,
) -> Result<Response, HttpError> {
    let project = st.app.project(id).await.map_err(|e| HttpError::from(e).page())?;
    let job = st.app.project_job(id).await?;
    let members = st.app.members(id).await?;
    let host = headers.get(header::HOST).and_then(|h| h.to_str().ok()).unwrap_or("localhost");
    let scheme = if is_secure(st, headers) { "https" } else { "http" };
    let dataset = match project.dataset_id {
        Some(d) => Some(st.app.dataset_row(d).await?),
        None => None,
    };
    let runs = st.app.runs(id).await?;
    Ok(ProjectPage {
        dataset,
        user: auth.user.clone(),
        csrf: auth.csrf.clone().unwrap_or_default(),
        stats: st.app.stats(id).await?,
        invites: st.app.invites(id).await?,
        project,
        new_invite,
        job,
        base: format!("{scheme}://{host}"),
        versions: st.app.reward_versions(id).await?,
        relabels: st.app.relabels(id).await?,
        forms: algo_forms(st, id, &runs).await?,
        runs,
        jobs: st.app.project_jobs(id).await?.into_iter().take(10).collect(),
        imports: st.app.label_imports(id).await?.into_iter().take(10).collect(),
        is_owner: auth.user.role == crate::app::Role::Admin
            || members.iter().any(|m| m.user_id == auth.user.id && m.role == MemberRole::Owner),
        members,
        run_form,
        people: st.app.people(id).await?,
    }
    .into_response())
}

/// `GET /projects/{id}`: the dashboard.
pub async fn project(
    State(st): State<AppState>,
    auth: Auth,
    headers: HeaderMap,
    Path(id): Path<i64>,
) -> Result<Response, HttpError> {
    project_page(&st, &auth, &headers, id, None).await
}

/// `POST /projects/{id}/settings` (the dashboard's settings form).
pub async fn update_settings(
    State(st): State<AppState>,
    Path(id): Path<i64>,
    Form(u): Form<crate::app::projects::UpdateSettings>,
) -> Result<Response, HttpError> {
    st.app.update_settings(id, &u).await.map_err(|e| HttpError::from(e).page())?;
    Ok(Redirect::to(&format!("/projects/{id}")).into_response())
}

/// The invite form.
#[derive(Deserialize)]
pub struct InviteForm {
    name: String,
    /// Empty: the default.
    #[serde(default)]
    max_accounts: String,
}

/// `POST /projects/{id}/invites`: shows the new link once.
pub async fn create_invite(
    State(st): State<AppState>,
    auth: Auth,
    headers: HeaderMap,
    Path(id): Path<i64>,
    Form(f): Form<InviteForm>,
) -> Result<Response, HttpError> {
    let max = match f.max_accounts.trim() {
        "" => None,
        m => Some(m.parse::<i64>().map_err(|_| {
            HttpError::bad_request(format!("the most accounts must be a whole number, not {m:?}")).page()
        })?),
    };
    let inv = make_invite(&st, id, &f.name, max).await.map_err(HttpError::page)?;
    project_page(&st, &auth, &headers, id, Some(inv)).await
}

/// `POST /invites/{id}/revoke`.
pub async fn revoke_invite(State(st): State<AppState>, Path(id): Path<i64>) -> Result<Response, HttpError> {
    let inv = st.app.invite(id).await.map_err(|e| HttpError::from(e).page())?;
    st.app.revoke_invite(id).await.map_err(|e| HttpError::from(e).page())?;
    Ok(Redirect::to(&format!("/projects/{}", inv.project_id)).into_response())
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

/// The member form: a user's name and a role (`owner`, `editor`, `viewer`, or `remove`).
#[derive(Deserialize)]
pub struct MemberForm {
    name: String,
    role: String,
}

/// `POST /projects/{id}/members`: adds a member, changes their role or removes them.
pub async fn set_member(
    State(st): State<AppState>,
    Path(id): Path<i64>,
    Form(f): Form<MemberForm>,
) -> Result<Response, HttpError> {
    let role = crate::server::api::member_role(&f.role).map_err(HttpError::page)?;
    st.app.set_member(id, f.name.trim(), role).await.map_err(|e| HttpError::from(e).page())?;
    Ok(Redirect::to(&format!("/projects/{id}")).into_response())
}

/// `POST /projects/{id}/import` (multipart `file`): a label file from the dashboard.
pub async fn import_labels(
    State(st): State<AppState>,
    auth: Auth,
    Path(id): Path<i64>,
    mut mp: Multipart,
) -> Result<Response, HttpError> {
    let bad = |m: String| HttpError::new(StatusCode::UNPROCESSABLE_ENTITY, m).page();
    let (mut body, mut name) = (Vec::new(), String::new());
    while let Some(field) = mp.next_field().await.map_err(|e| bad(format!("upload: {e}")))? {
        if field.name() == Some("file") {
            name = field.file_name().unwrap_or("labels.jsonl").to_string();
            body = field.bytes().await.map_err(|e| bad(format!("upload: {e}")))?.to_vec();
        }
    }
    st.app.queue_label_import(id, auth.user.id, &name, &body).await.map_err(|e| HttpError::from(e).page())?;
    Ok(Redirect::to(&format!("/projects/{id}")).into_response())
}

/// `POST /projects/{id}/import/uni-rlhf` (multipart `files`: the triple): crowd labels from
/// the dashboard.
pub async fn import_uni_rlhf(
    State(st): State<AppState>,
    auth: Auth,
    Path(id): Path<i64>,
    mp: Multipart,
) -> Result<Response, HttpError> {
    let files = super::multipart_files(mp).await.map_err(HttpError::page)?;
    st.app.queue_uni_rlhf_import(id, auth.user.id, files).await.map_err(|e| HttpError::from(e).page())?;
    Ok(Redirect::to(&format!("/projects/{id}")).into_response())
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
