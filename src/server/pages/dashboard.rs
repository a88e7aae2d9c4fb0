//! The project's workspace: one page of five sections, each with its own address
//! (`/projects/{id}` the overview: progress, annotators, charts, jobs; `/crowd`: invites,
//! exports and imports; `/reward`: reward versions and relabels; `/runs`: the run form and the
//! runs; `/settings`: settings and members). Every address renders the whole workspace with its
//! section shown, so the page's script switches sections without a load and its live feed
//! keeps the hidden ones current. A refused form comes back on its section with its message
//! beside the form and its inputs as sent.

use super::super::AppState;
use super::super::api::NewInvite;
use super::super::auth::{Auth, is_secure};
use super::super::error::HttpError;
use super::super::forms::FormName;
use crate::app::members::{MemberRole, MemberRow};
use crate::app::run_home::Score;
use crate::app::stats::ProjectStats;
use crate::app::{
    InviteRow, Job, JobStatus, LabelImportRow, ProjectRow, RelabelRow, RewardVersionRow, UserRow,
};
use askama::Template;
use askama_web::WebTemplate;
use axum::extract::{Path, State};
use axum::http::{HeaderMap, Uri, header};
use axum::response::{IntoResponse, Redirect, Response};
use axum::routing::{MethodRouter, get};

/// A section of the workspace.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Section {
    /// Progress, annotators, the charts and the jobs.
    Overview,
    /// Invites, label exports and imports.
    Crowd,
    /// Reward versions and relabels.
    Reward,
    /// The run form and the runs.
    Runs,
    /// Settings and members.
    Settings,
}

impl Section {
    /// Every section, in the tabs' order.
    pub const ALL: [Section; 5] =
        [Section::Overview, Section::Crowd, Section::Reward, Section::Runs, Section::Settings];

    /// Its name (the pane's `data-pane`).
    pub fn name(self) -> &'static str {
        match self {
            Section::Overview => "overview",
            Section::Crowd => "crowd",
            Section::Reward => "reward",
            Section::Runs => "runs",
            Section::Settings => "settings",
        }
    }

    /// Its tab's title.
    pub fn title(self) -> &'static str {
        match self {
            Section::Overview => "Overview",
            Section::Crowd => "Crowd",
            Section::Reward => "Reward",
            Section::Runs => "Runs",
            Section::Settings => "Settings",
        }
    }

    /// Its address in project `id`.
    pub fn path(self, id: i64) -> String {
        match self {
            Section::Overview => format!("/projects/{id}"),
            s => format!("/projects/{id}/{}", s.name()),
        }
    }
}

#[derive(Template, WebTemplate)]
#[template(path = "workspace.html")]
struct ProjectPage {
    /// The section shown (the others are in the page, hidden).
    section: &'static str,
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
    /// A form as it was sent, with why it was refused: shown beside it, inputs kept.
    refused: Option<Refused>,
    /// The in-training scores of runs that ended without a summary, by run id.
    so_far: std::collections::HashMap<i64, serde_json::Value>,
    /// Where each queued job stands (jobs ahead, the running one's ETA), by job id.
    queue: std::collections::HashMap<i64, crate::app::jobs::QueuePlace>,
    /// Who each annotator is (worker id, invite), by user id.
    people: std::collections::HashMap<i64, crate::app::Person>,
    /// The settings were just saved (`?saved=settings`, where a save redirects).
    saved: bool,
}

/// A refused form: which, why, the field it is about and every field as the researcher sent it.
pub struct Refused {
    /// The form.
    pub form: FormName,
    /// Why it was refused (names the problem).
    pub error: String,
    /// The field the refusal is about, where one is.
    pub field: Option<String>,
    /// The submitted fields by name (`steps`, `dtr.eta_max`, ...).
    pub values: std::collections::HashMap<String, String>,
}

impl Refused {
    /// What the message at the top of the page starts with.
    fn prefix(&self) -> &'static str {
        if self.form == FormName::Launch { "Not launched: " } else { "Not done: " }
    }
    /// The id of the form's element (the top message links to it).
    fn form_id(&self) -> &'static str {
        match self.form {
            FormName::Invite | FormName::Revoke => "invites",
            FormName::Import => "import-form",
            FormName::UniRlhf => "uni-rlhf-form",
            FormName::Member => "member-form",
            FormName::Settings => "settings",
            FormName::Retrain => "retrain-form",
            FormName::Relabel => "relabel-form",
            FormName::Launch => "run-form",
        }
    }
}

/// The run form's fields of one learner: the resolved defaults for the project's environment,
/// each with its doc comment.
struct AlgoForm {
    algo: &'static str,
    /// Its default gradient steps here (what an empty steps field gives).
    steps: String,
    fields: Vec<(String, String, String)>,
    /// The names each enum field takes (shown as a select).
    choices: std::collections::HashMap<String, Vec<String>>,
    /// The measured pace here: seconds per step, evaluations included, of the newest
    /// finished run of this learner in the project, and that run's id.
    pace: Option<(f64, i64)>,
    /// The project of the run the pace comes from when it is another's (this project has no
    /// finished run of the learner yet; its config may differ).
    pace_from: Option<i64>,
}

impl AlgoForm {
    /// What a launch with the default steps would take at the measured pace.
    fn estimate(&self) -> String {
        match (self.pace, self.steps.parse::<f64>()) {
            (Some((pace, run)), Ok(steps)) => format!(
                "about {} for {steps} steps, at the pace of run {run} {} ({:.3} s a step with its evaluations)",
                duration(pace * steps),
                self.pace_where(),
                pace
            ),
            _ => format!("no {} run has finished on this server yet: no pace to estimate from", self.algo),
        }
    }

    /// The names field `name` takes, when it is an enum (empty otherwise).
    fn choices_of(&self, name: &str) -> &[String] {
        self.choices.get(name).map_or(&[], Vec::as_slice)
    }

    /// A sent value of enum field `name` that is none of its names (a refused form's echo:
    /// kept chosen, so what was sent is seen).
    fn not_a_choice(&self, name: &str, value: &str) -> bool {
        !value.is_empty() && !self.choices_of(name).iter().any(|c| c == value)
    }

    /// Where the pace was measured, in words.
    fn pace_where(&self) -> String {
        match self.pace_from {
            Some(p) => format!("of project {p} on this server, with its own config"),
            None => "here".into(),
        }
    }
}

/// A default as the form shows it: strings bare, numbers to 4 significant digits (the
/// `episodes` preset's floored EMA decay is 0.989821971266221: "0.9898" says what matters).
pub(crate) fn shown_value(v: &serde_json::Value) -> String {
    match v {
        serde_json::Value::String(s) => s.clone(),
        serde_json::Value::Number(n) if n.is_f64() => {
            let x = n.as_f64().unwrap_or(0.0);
            if x == 0.0 || !x.is_finite() {
                return x.to_string();
            }
            let digits = (4 - 1 - x.abs().log10().floor() as i32).max(0) as usize;
            let s = format!("{x:.digits$}");
            if s.contains('.') { s.trim_end_matches('0').trim_end_matches('.').to_string() } else { s }
        }
        other => other.to_string(),
    }
}

/// A config field's doc comment as help text in plain words: rustdoc's links
/// ("[`DtrConfig::floor_target_horizons`]") become the name they point at, code marks go.
fn plain_doc(doc: &str) -> String {
    let mut out = String::with_capacity(doc.len());
    let mut rest = doc;
    while let Some(i) = rest.find("[`") {
        out.push_str(&rest[..i]);
        let after = &rest[i + 2..];
        match after.find("`]") {
            Some(j) => {
                let target = &after[..j];
                let name = target.rsplit("::").next().unwrap_or(target).trim_end_matches("()");
                out.push_str(name);
                rest = &after[j + 2..];
                // A link with its target spelled out after it: "[`x`](path)".
                if rest.starts_with('(')
                    && let Some(k) = rest.find(')')
                {
                    rest = &rest[k + 1..];
                }
            }
            None => {
                out.push_str("[`");
                rest = after;
            }
        }
    }
    out.push_str(rest);
    out.replace('`', "")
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
    let here = paces(runs);
    let mut out = Vec::new();
    for algo in Algo::ALL {
        let config = st.app.run_defaults(project_id, algo, None).await?;
        let docs = config_docs(algo);
        let fields = config
            .as_object()
            .into_iter()
            .flatten()
            .filter(|(k, _)| !["steps", "seed", "device"].contains(&k.as_str()))
            .map(|(k, v)| {
                let shown = shown_value(v);
                let doc = docs.iter().find(|(f, _)| f == k).map_or(String::new(), |(_, d)| plain_doc(d));
                (k.clone(), shown, doc)
            })
            .collect();
        let steps = config.get("steps").map_or_else(|| "?".into(), serde_json::Value::to_string);
        // Before this project has finished a run of the learner, the newest anywhere here.
        let (pace, pace_from) = match here.get(algo.name()) {
            Some(p) => (Some(*p), None),
            None => match st.app.newest_finished_run(algo).await? {
                Some(r) => {
                    let p = paces(std::slice::from_ref(&r)).get(algo.name()).copied();
                    (p, p.map(|_| r.run.project_id))
                }
                None => (None, None),
            },
        };
        let choices = st.app.run_field_choices(project_id, algo).await?.into_iter().collect();
        out.push(AlgoForm { algo: algo.name(), steps, fields, choices, pace, pace_from });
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
    /// A field of form `form`: as sent when that form comes back refused, else `default`.
    fn sent(&self, form: &str, name: &str, default: impl std::fmt::Display) -> String {
        self.refused
            .as_ref()
            .filter(|r| r.form.as_str() == form)
            .and_then(|r| r.values.get(name).cloned())
            .unwrap_or_else(|| default.to_string())
    }
    /// A learner's config field, as [`ProjectPage::sent`] in the run form.
    fn config_value(&self, algo: &str, name: &str, default: &str) -> String {
        self.sent("launch", &format!("{algo}.{name}"), default)
    }
    /// Why form `form` was refused, when it was.
    fn refusal(&self, form: &str) -> Option<&str> {
        self.refused.as_ref().filter(|r| r.form.as_str() == form).map(|r| r.error.as_str())
    }
    /// The refusal shown inside form `form` (HTML, escaped), or nothing.
    fn refusal_note(&self, form: &str) -> String {
        match self.refusal(form) {
            Some(e) => format!(
                "<output class=\"result error\" role=\"alert\">{}</output>",
                super::super::error::html_escape(e)
            ),
            None => String::new(),
        }
    }
    /// Whether relabel `id` is the run form's data: only when a refused launch sent it (else
    /// the first option, the newest relabel, is the browser's default).
    fn data_chosen(&self, id: &i64) -> bool {
        self.refusal("launch").is_some() && self.sent("launch", "relabel_id", "") == id.to_string()
    }
    /// The tabs: name, title, address, and whether it is the one shown.
    fn tabs(&self) -> Vec<(&'static str, &'static str, String, bool)> {
        Section::ALL
            .iter()
            .map(|s| (s.name(), s.title(), s.path(self.project.id), s.name() == self.section))
            .collect()
    }
    /// Whether more labels are still paying, in words (the label-value curve's verdict).
    fn label_slope(&self) -> String {
        match crate::app::label_value::label_slope(&self.versions) {
            Some(s) => s.said(),
            None => format!(
                "Whether more labels still pay shows once two reward versions {} labels apart have held-out pairs.",
                crate::app::label_value::MIN_SPAN
            ),
        }
    }
    /// The shown section's title.
    fn section_title(&self) -> &'static str {
        Section::ALL.iter().find(|s| s.name() == self.section).map_or("Overview", |s| s.title())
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
                    (_, JobStatus::Queued) => match self.queue.get(&j.id) {
                        Some(q) => {
                            let eta = q
                                .running_eta_s
                                .map(|e| format!("; the running one ends in about {}", duration(e)))
                                .unwrap_or_default();
                            format!("{s} · {} job{} ahead{eta}", q.ahead, if q.ahead == 1 { "" } else { "s" })
                        }
                        None => s,
                    },
                    _ => s,
                }
            }
        }
    }
    /// An in-training evaluation of a run's summary (`last` or `best`), saying which one it
    /// is: score ± its standard error, the step and the episodes.
    fn score(&self, run: &crate::app::runs::RunView, which: &str) -> String {
        let summary = run.summary.as_ref().or_else(|| self.so_far.get(&run.run.id));
        let Some(p) = summary.map(|s| &s[which]) else { return "-".into() };
        let Some(score) = Score::of(p) else { return "-".into() };
        match p["episodes"].as_u64() {
            Some(n) => format!("{score} (in training, step {}, {n} episodes)", p["step"]),
            None => format!("{score} (in training, step {})", p["step"]),
        }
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

/// This server's address as the browser reached it (`https://host`): invite links start with it.
pub(super) fn base_url(st: &AppState, headers: &HeaderMap) -> String {
    let host = headers.get(header::HOST).and_then(|h| h.to_str().ok()).unwrap_or("localhost");
    let scheme = if is_secure(st, headers) { "https" } else { "http" };
    format!("{scheme}://{host}")
}

/// The workspace at `section`, with a new invite link to show once (no-script invite form).
pub(super) async fn project_page(
    st: &AppState,
    auth: &Auth,
    headers: &HeaderMap,
    id: i64,
    section: Section,
    new_invite: Option<NewInvite>,
) -> Result<Response, HttpError> {
    project_page_with(st, auth, headers, id, section, new_invite, None, false).await
}

/// The workspace with a refused form on its section (its message beside it, the inputs as
/// sent); the caller sets the refusal's status.
pub(crate) async fn project_page_refusing(
    st: &AppState,
    auth: &Auth,
    headers: &HeaderMap,
    id: i64,
    refused: Refused,
) -> Result<Response, HttpError> {
    let section = refused.form.section();
    project_page_with(st, auth, headers, id, section, None, Some(refused), false).await
}

#[allow(clippy::too_many_arguments)]
async fn project_page_with(
    st: &AppState,
    auth: &Auth,
    headers: &HeaderMap,
    id: i64,
    section: Section,
    new_invite: Option<NewInvite>,
    refused: Option<Refused>,
    saved: bool,
) -> Result<Response, HttpError> {
    let project = st.app.project(id).await.map_err(|e| HttpError::from(e).page())?;
    let job = st.app.project_job(id).await?;
    let members = st.app.members(id).await?;
    let dataset = match project.dataset_id {
        Some(d) => Some(st.app.dataset_row(d).await?),
        None => None,
    };
    let runs = st.app.runs(id).await?;
    // A run that ended without a summary shows the evaluations it made in training.
    let mut so_far = std::collections::HashMap::new();
    for r in runs.iter().filter(|r| r.summary.is_none()) {
        if r.job.as_ref().is_some_and(|j| matches!(j.status, JobStatus::Cancelled | JobStatus::Failed))
            && let Some(v) = st.app.scores_so_far(r).await?
        {
            so_far.insert(r.run.id, v);
        }
    }
    let mut queue = std::collections::HashMap::new();
    for j in runs.iter().filter_map(|r| r.job.as_ref()).filter(|j| j.status == JobStatus::Queued) {
        if let Some(q) = st.app.queue_place(j.id).await? {
            queue.insert(j.id, q);
        }
    }
    Ok(ProjectPage {
        queue,
        so_far,
        section: section.name(),
        dataset,
        user: auth.user.clone(),
        csrf: auth.csrf.clone().unwrap_or_default(),
        stats: st.app.stats(id).await?,
        invites: st.app.invites(id).await?,
        project,
        new_invite,
        job,
        base: base_url(st, headers),
        versions: st.app.reward_versions(id).await?,
        relabels: st.app.relabels(id).await?,
        forms: algo_forms(st, id, &runs).await?,
        runs,
        jobs: st.app.project_jobs(id).await?.into_iter().take(10).collect(),
        imports: st.app.label_imports(id).await?.into_iter().take(10).collect(),
        is_owner: auth.user.role == crate::app::Role::Admin
            || members.iter().any(|m| m.user_id == auth.user.id && m.role == MemberRole::Owner),
        members,
        refused,
        people: st.app.people(id).await?,
        saved,
    }
    .into_response())
}

/// `GET /projects/{id}` and each section's address: the workspace at that section.
pub async fn section_page(
    st: &AppState,
    auth: &Auth,
    headers: &HeaderMap,
    id: i64,
    section: Section,
    uri: &axum::http::Uri,
) -> Result<Response, HttpError> {
    let saved = uri.query().is_some_and(|q| q.split('&').any(|kv| kv == "saved=settings"));
    project_page_with(st, auth, headers, id, section, None, None, saved).await
}

/// A handler that shows `section` (one per section's address in the route table).
pub fn section_route(section: Section) -> MethodRouter<AppState> {
    get(
        move |State(st): State<AppState>, auth: Auth, headers: HeaderMap, Path(id): Path<i64>, uri: Uri| async move {
            section_page(&st, &auth, &headers, id, section, &uri).await
        },
    )
}

/// A form's address, asked for with GET (a refused form's page reloaded, say): its section.
pub fn to_section(section: Section) -> MethodRouter<AppState> {
    get(move |Path(id): Path<i64>| async move { Redirect::to(&section.path(id)) })
}

#[cfg(test)]
mod tests {
    use super::plain_doc;

    #[test]
    fn defaults_are_shown_to_four_significant_digits() {
        use super::shown_value;
        use serde_json::json;
        assert_eq!(shown_value(&json!(0.989821971266221)), "0.9898");
        assert_eq!(shown_value(&json!(0.00995)), "0.00995");
        assert_eq!(shown_value(&json!(0.995)), "0.995");
        assert_eq!(shown_value(&json!(3.0e-4)), "0.0003");
        assert_eq!(shown_value(&json!(1234.5678)), "1235");
        assert_eq!(shown_value(&json!(1000)), "1000");
        assert_eq!(shown_value(&json!(true)), "true");
        assert_eq!(shown_value(&json!("best")), "best");
        assert_eq!(shown_value(&json!([0.5, 1.0])), "[0.5,1.0]");
    }

    #[test]
    fn help_text_has_no_rustdoc_links() {
        assert_eq!(
            plain_doc("floored by [`DtrConfig::floor_target_horizons`] to `steps / 10`"),
            "floored by floor_target_horizons to steps / 10"
        );
        assert_eq!(plain_doc("see [`ema`](crate::nn) and [`f()`]"), "see ema and f");
        assert_eq!(plain_doc("a [`broken link"), "a [broken link");
    }
}
