//! The project's dashboard (`GET /projects/{id}`): progress, annotators, invites, labels and
//! settings, reward versions, relabels, jobs and runs, and the run form with every learner's
//! defaults for the project's environment, its time estimate and a refused form's echo.

use super::super::AppState;
use super::super::api::NewInvite;
use super::super::auth::{Auth, is_secure};
use super::super::error::HttpError;
use crate::app::members::{MemberRole, MemberRow};
use crate::app::run_home::Score;
use crate::app::stats::ProjectStats;
use crate::app::{
    InviteRow, Job, JobStatus, LabelImportRow, ProjectRow, RelabelRow, RewardVersionRow, UserRow,
};
use askama::Template;
use askama_web::WebTemplate;
use axum::extract::{Path, State};
use axum::http::{HeaderMap, header};
use axum::response::{IntoResponse, Response};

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
    /// The settings were just saved (`?saved=settings`, where a save redirects).
    saved: bool,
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
        let Some(score) = Score::of(p) else { return "-".into() };
        format!("{score} (in training, step {}, {} episodes)", p["step"], p["episodes"])
    }
    /// An evaluation asked for after training: its score ± standard error, episodes and seed.
    fn evaluation_score(&self, e: &crate::app::runs::EvaluationRow) -> String {
        let report: Option<serde_json::Value> =
            e.report_json.as_deref().and_then(|r| serde_json::from_str(r).ok());
        let Some(score) = report.as_ref().and_then(Score::of) else {
            return String::new();
        };
        format!(
            "{score} ({} episodes, seed {}{})",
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

pub(super) async fn project_page(
    st: &AppState,
    auth: &Auth,
    headers: &HeaderMap,
    id: i64,
    new_invite: Option<NewInvite>,
) -> Result<Response, HttpError> {
    project_page_with(st, auth, headers, id, new_invite, None, false).await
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
    let mut page = project_page_with(
        st,
        auth,
        headers,
        id,
        None,
        Some(RunFormEcho { error: refused.message, values }),
        false,
    )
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
    saved: bool,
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
        saved,
    }
    .into_response())
}

/// `GET /projects/{id}`: the dashboard.
pub async fn project(
    State(st): State<AppState>,
    auth: Auth,
    headers: HeaderMap,
    Path(id): Path<i64>,
    uri: axum::http::Uri,
) -> Result<Response, HttpError> {
    let saved = uri.query().is_some_and(|q| q.split('&').any(|kv| kv == "saved=settings"));
    project_page_with(&st, &auth, &headers, id, None, None, saved).await
}
