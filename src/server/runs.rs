//! The loop's routes: reward versions, relabeled datasets, policy runs, evaluations, jobs and
//! the downloads (JSON API under `/api/v1`, and the workspace's forms, answered as
//! `super::forms` says: JSON to the page's script, pages without one). Downloads stream: a folder is written as a tar on a blocking thread into a
//! pipe that the response body reads.

use super::auth::{Auth, EDIT, VIEW};
use super::error::{HttpError, Json};
use super::forms::{Fields, FormName, Reply, field, number};
use super::pages::{Section, to_section};
use super::{AppState, RouteSpec};
use crate::app::runs::{
    Download, DownloadBody, EvaluateRequest, EvaluationRow, Job, LaunchRun, RelabelRequest, RelabelRow,
    RewardVersionRow, RunRow, RunView, write_tar,
};
use crate::learn::pipeline::Algo;
use axum::body::Body;
use axum::extract::{Form, Path, RawQuery, State};
use axum::http::{Method, StatusCode, header};
use axum::response::{IntoResponse, Redirect, Response};
use axum::routing::{MethodRouter, get, post};
use serde::Deserialize;
use serde_json::{Map, Value, json};

/// This module's rows of the route table.
pub fn routes() -> Vec<(RouteSpec, MethodRouter<AppState>)> {
    let r = super::route;
    vec![
        r(Method::GET, "/api/v1/projects/{id}/reward-versions", VIEW, get(reward_versions)),
        r(Method::POST, "/api/v1/projects/{id}/reward-versions", EDIT, post(train_reward)),
        r(Method::GET, "/api/v1/reward-versions/{id}", VIEW, get(reward_version)),
        r(Method::GET, "/api/v1/reward-versions/{id}/download", VIEW, get(download_reward)),
        r(Method::GET, "/api/v1/projects/{id}/relabels", VIEW, get(relabels)),
        r(Method::POST, "/api/v1/projects/{id}/relabels", EDIT, post(relabel)),
        r(Method::GET, "/api/v1/relabels/{id}", VIEW, get(relabel_one)),
        r(Method::GET, "/api/v1/relabels/{id}/download", VIEW, get(download_relabel)),
        r(Method::GET, "/api/v1/projects/{id}/run-defaults", VIEW, get(run_defaults)),
        r(Method::GET, "/api/v1/projects/{id}/runs", VIEW, get(runs)),
        r(Method::POST, "/api/v1/projects/{id}/runs", EDIT, post(launch)),
        r(Method::GET, "/api/v1/runs/{id}", VIEW, get(run)),
        r(Method::POST, "/api/v1/runs/{id}/cancel", EDIT, post(cancel_run)),
        r(Method::POST, "/api/v1/runs/{id}/evaluations", EDIT, post(evaluate)),
        r(Method::GET, "/api/v1/runs/{id}/bundle", VIEW, get(download_bundle)),
        r(Method::GET, "/api/v1/evaluations/{id}", VIEW, get(evaluation)),
        r(Method::GET, "/api/v1/evaluations/{id}/download", VIEW, get(download_evaluation)),
        r(Method::GET, "/api/v1/projects/{id}/jobs", VIEW, get(jobs)),
        r(Method::POST, "/api/v1/jobs/{id}/cancel", EDIT, post(cancel_job)),
        r(Method::POST, "/projects/{id}/reward-versions", EDIT, post(train_reward_form)),
        r(Method::POST, "/projects/{id}/relabels", EDIT, post(relabel_form)),
        r(Method::POST, "/projects/{id}/runs", EDIT, post(launch_form)),
        r(Method::POST, "/runs/{id}/cancel", EDIT, post(cancel_run_form)),
        r(Method::POST, "/runs/{id}/evaluations", EDIT, post(evaluate_form)),
        // The forms' addresses asked for with GET (a refused form's page reloaded): their page.
        r(Method::GET, "/projects/{id}/reward-versions", VIEW, to_section(Section::Reward)),
        r(Method::GET, "/projects/{id}/relabels", VIEW, to_section(Section::Reward)),
        r(Method::GET, "/runs/{id}/cancel", VIEW, get(to_run)),
        r(Method::GET, "/runs/{id}/evaluations", VIEW, get(to_run)),
    ]
}

/// Body of a reward training request.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainRewardRequest {
    /// Fresh weights (the default: faster than a fine-tune and as accurate, see
    /// `App::maybe_retrain`); `false` fine-tunes the newest version on the labels since.
    #[serde(default = "yes")]
    pub from_scratch: bool,
}

impl Default for TrainRewardRequest {
    fn default() -> Self {
        TrainRewardRequest { from_scratch: true }
    }
}

fn yes() -> bool {
    true
}

async fn reward_versions(
    State(st): State<AppState>,
    Path(id): Path<i64>,
) -> Result<Json<Vec<RewardVersionRow>>, HttpError> {
    Ok(Json(st.app.reward_versions(id).await?))
}

async fn train_reward(
    State(st): State<AppState>,
    Path(id): Path<i64>,
    body: axum::body::Bytes,
) -> Result<Json<Job>, HttpError> {
    let req: TrainRewardRequest = optional_json(&body)?;
    Ok(Json(st.app.request_reward_version(id, req.from_scratch, "api").await?))
}

async fn reward_version(State(st): State<AppState>, Path(id): Path<i64>) -> Result<Json<Value>, HttpError> {
    let card = st.app.reward_version_card(id).await?;
    Ok(Json(json!({"lineage": card})))
}

async fn relabels(
    State(st): State<AppState>,
    Path(id): Path<i64>,
) -> Result<Json<Vec<RelabelRow>>, HttpError> {
    Ok(Json(st.app.relabels(id).await?))
}

async fn relabel(
    State(st): State<AppState>,
    Path(id): Path<i64>,
    Json(req): Json<RelabelRequest>,
) -> Result<Json<Job>, HttpError> {
    Ok(Json(st.app.request_relabel(id, &req).await?))
}

async fn relabel_one(State(st): State<AppState>, Path(id): Path<i64>) -> Result<Json<Value>, HttpError> {
    let row = st.app.relabel_row(id).await?;
    let card = st.app.relabel_card(id).await?;
    Ok(Json(json!({"relabel": row, "lineage": card})))
}

async fn run_defaults(
    State(st): State<AppState>,
    Path(id): Path<i64>,
    RawQuery(q): RawQuery,
) -> Result<Json<Value>, HttpError> {
    let algo = query_param(q.as_deref(), "algo").unwrap_or_else(|| "dtr".into());
    let algo: Algo = algo.parse().map_err(|e: crate::learn::Error| HttpError::bad_request(e.to_string()))?;
    let steps = match query_param(q.as_deref(), "steps").filter(|s| !s.trim().is_empty()) {
        Some(s) => Some(s.trim().parse().map_err(|_| {
            HttpError::bad_request(format!("steps = {s:?} is not a whole number")).on("steps")
        })?),
        None => None,
    };
    let config = st.app.run_defaults(id, algo, steps).await?;
    let docs: Map<String, Value> =
        crate::learn::pipeline::config_docs(algo).iter().map(|(f, d)| (f.to_string(), (*d).into())).collect();
    Ok(Json(json!({"algo": algo, "config": config, "docs": docs})))
}

async fn runs(State(st): State<AppState>, Path(id): Path<i64>) -> Result<Json<Vec<RunView>>, HttpError> {
    Ok(Json(st.app.runs(id).await?))
}

async fn launch(
    State(st): State<AppState>,
    auth: Auth,
    Path(id): Path<i64>,
    Json(req): Json<LaunchRun>,
) -> Result<Json<RunRow>, HttpError> {
    Ok(Json(st.app.launch_run(id, &req, Some(auth.user.id)).await?))
}

async fn run(State(st): State<AppState>, Path(id): Path<i64>) -> Result<Json<Value>, HttpError> {
    let view = st.app.run(id).await?;
    let card = st.app.run_card(id).await?;
    let mut v = serde_json::to_value(view).map_err(|e| HttpError::bad_request(e.to_string()))?;
    v["lineage"] = card;
    Ok(Json(v))
}

async fn cancel_run(State(st): State<AppState>, Path(id): Path<i64>) -> Result<Json<Job>, HttpError> {
    let run = st.app.run(id).await?;
    let job =
        run.run.job_id.ok_or_else(|| HttpError::new(StatusCode::CONFLICT, format!("run {id} has no job")))?;
    Ok(Json(st.app.cancel_job(job).await?))
}

async fn evaluate(
    State(st): State<AppState>,
    Path(id): Path<i64>,
    body: axum::body::Bytes,
) -> Result<Json<EvaluationRow>, HttpError> {
    let req: EvaluateRequest = optional_json(&body)?;
    Ok(Json(st.app.request_evaluation(id, &req).await?))
}

async fn evaluation(State(st): State<AppState>, Path(id): Path<i64>) -> Result<Json<Value>, HttpError> {
    let row = st.app.evaluation(id).await?;
    let job = match row.job_id {
        Some(j) => Some(st.app.job(j).await?),
        None => None,
    };
    let card = st.app.evaluation_card(id).await?;
    Ok(Json(json!({"evaluation": row, "job": job, "lineage": card})))
}

async fn jobs(State(st): State<AppState>, Path(id): Path<i64>) -> Result<Json<Vec<Job>>, HttpError> {
    Ok(Json(st.app.project_jobs(id).await?))
}

async fn cancel_job(State(st): State<AppState>, Path(id): Path<i64>) -> Result<Json<Job>, HttpError> {
    Ok(Json(st.app.cancel_job(id).await?))
}

async fn download_reward(State(st): State<AppState>, Path(id): Path<i64>) -> Result<Response, HttpError> {
    stream(st.app.reward_download(id).await?).await
}

async fn download_relabel(State(st): State<AppState>, Path(id): Path<i64>) -> Result<Response, HttpError> {
    stream(st.app.relabel_download(id).await?).await
}

async fn download_bundle(
    State(st): State<AppState>,
    Path(id): Path<i64>,
    RawQuery(q): RawQuery,
) -> Result<Response, HttpError> {
    let best = matches!(query_param(q.as_deref(), "best").as_deref(), Some("1" | "true"));
    stream(st.app.bundle_download(id, best).await?).await
}

async fn download_evaluation(State(st): State<AppState>, Path(id): Path<i64>) -> Result<Response, HttpError> {
    stream(st.app.evaluation_download(id).await?).await
}

/// Sends a download: a file as it is, a folder as a tar written while it is sent.
async fn stream(d: Download) -> Result<Response, HttpError> {
    let disposition = format!("attachment; filename=\"{}\"", d.filename);
    let (content_type, body) = match d.body {
        DownloadBody::File(path) => {
            let file = tokio::fs::File::open(&path).await.map_err(|e| {
                tracing::error!("download {}: {e}", path.display());
                HttpError::new(StatusCode::NOT_FOUND, "the file is gone from the data dir")
            })?;
            let len = file.metadata().await.map(|m| m.len()).ok();
            let body = Body::from_stream(tokio_util::io::ReaderStream::new(file));
            let mut resp = (
                [
                    (header::CONTENT_TYPE, "application/x-hdf5".to_string()),
                    (header::CONTENT_DISPOSITION, disposition),
                ],
                body,
            )
                .into_response();
            if let Some(n) = len {
                resp.headers_mut().insert(header::CONTENT_LENGTH, n.into());
            }
            return Ok(resp);
        }
        DownloadBody::Tar { dir, prefix, lineage } => {
            // The tar is written on a blocking thread into one end of a pipe; the body reads
            // the other, so memory stays at the pipe's 64 KiB whatever the folder's size.
            let (reader, writer) = tokio::io::duplex(64 << 10);
            tokio::task::spawn_blocking(move || {
                let out = tokio_util::io::SyncIoBridge::new(writer);
                if let Err(e) = write_tar(&dir, &prefix, &lineage, out) {
                    // The client sees the connection end early; a tar reader then reports
                    // a truncated archive.
                    tracing::warn!("tar of {}: {e}", dir.display());
                }
            });
            ("application/x-tar", Body::from_stream(tokio_util::io::ReaderStream::new(reader)))
        }
    };
    Ok(([(header::CONTENT_TYPE, content_type.to_string()), (header::CONTENT_DISPOSITION, disposition)], body)
        .into_response())
}

/// An optional JSON body: empty means the defaults.
fn optional_json<T: serde::de::DeserializeOwned + Default>(body: &[u8]) -> Result<T, HttpError> {
    if body.iter().all(u8::is_ascii_whitespace) {
        return Ok(T::default());
    }
    serde_json::from_slice(body)
        .map_err(|e| HttpError::new(StatusCode::UNPROCESSABLE_ENTITY, format!("body: {e}")))
}

fn query_param(q: Option<&str>, name: &str) -> Option<String> {
    url::form_urlencoded::parse(q?.as_bytes()).find(|(k, _)| k == name).map(|(_, v)| v.into_owned())
}

/// `GET /runs/{id}/cancel` and `/evaluations`: the run's page.
async fn to_run(Path(id): Path<i64>) -> Redirect {
    Redirect::to(&format!("/runs/{id}"))
}

async fn train_reward_form(
    State(st): State<AppState>,
    auth: Auth,
    headers: axum::http::HeaderMap,
    reply: Reply,
    Path(id): Path<i64>,
    Form(f): Form<Fields>,
) -> Result<Response, HttpError> {
    let scratch = field(&f, "from_scratch") != Some("0");
    match st.app.request_reward_version(id, scratch, "button").await {
        Ok(job) => Ok(reply.done(
            format!(
                "{} queued (job {}): the new version appears in the table when it is trained.",
                if scratch { "Retraining" } else { "A fine-tune" },
                job.id
            ),
            json!({"job_id": job.id}),
            &Section::Reward.path(id),
        )),
        Err(e) => reply.refuse(&st, &auth, &headers, id, FormName::Retrain, e, &f).await,
    }
}

async fn relabel_form(
    State(st): State<AppState>,
    auth: Auth,
    headers: axum::http::HeaderMap,
    reply: Reply,
    Path(id): Path<i64>,
    Form(f): Form<Fields>,
) -> Result<Response, HttpError> {
    let queued = async {
        let reward_version_id = number(&f, "reward_version_id")?.ok_or_else(|| {
            HttpError::bad_request("reward_version_id: choose a reward version").on("reward_version_id")
        })?;
        let normalization = field(&f, "normalization")
            .unwrap_or("ensemble")
            .parse()
            .map_err(|e: crate::learn::Error| HttpError::bad_request(e.to_string()).on("normalization"))?;
        let req = RelabelRequest { reward_version_id, normalization };
        st.app.request_relabel(id, &req).await.map_err(HttpError::from)
    };
    match queued.await {
        Ok(job) => Ok(reply.done(
            format!(
                "Relabel queued (job {}): the data appears in the table and the run form when it is done.",
                job.id
            ),
            json!({"job_id": job.id}),
            &Section::Reward.path(id),
        )),
        Err(e) => reply.refuse(&st, &auth, &headers, id, FormName::Relabel, e, &f).await,
    }
}

/// The run form: the launch fields, and `algo.NAME` for each config field. A config field
/// whose value is still the default the form showed is left out, so defaults that follow
/// other settings (the `episodes` preset scales schedules to `steps`) keep following them.
/// `POST /projects/{id}/runs`: launches; a refused form is answered with its message and the
/// field it names (the script keeps the inputs), or, without a script, on the Runs section
/// with every input as sent.
async fn launch_form(
    State(st): State<AppState>,
    auth: Auth,
    headers: axum::http::HeaderMap,
    reply: Reply,
    Path(id): Path<i64>,
    Form(f): Form<Fields>,
) -> Result<Response, HttpError> {
    match launch_from_fields(&st, &auth, id, &f).await {
        Ok(run) => Ok(reply.done(
            format!("Run {} launched ({:?}): its row is in the table below.", run.id, run.name),
            json!({"run_id": run.id}),
            &format!("{}#runs", Section::Runs.path(id)),
        )),
        Err(e) => reply.refuse(&st, &auth, &headers, id, FormName::Launch, e, &f).await,
    }
}

async fn launch_from_fields(st: &AppState, auth: &Auth, id: i64, f: &Fields) -> Result<RunRow, HttpError> {
    let algo: Algo = field(f, "algo")
        .unwrap_or("dtr")
        .parse()
        .map_err(|e: crate::learn::Error| HttpError::bad_request(e.to_string()).on("algo"))?;
    // A config field left empty, or holding the default for these steps, is left out: it
    // follows the steps as the learner resolves them.
    let steps = number(f, "steps")?;
    let shown = st.app.run_defaults(id, algo, steps.filter(|s| *s >= 1)).await.unwrap_or(Value::Null);
    let mut config = Map::new();
    for (k, v) in f {
        let Some(name) = k.strip_prefix(&format!("{}.", algo.name())) else { continue };
        if v.trim().is_empty() {
            continue;
        }
        let value = serde_json::from_str(v.trim()).unwrap_or_else(|_| Value::String(v.trim().to_string()));
        if shown.get(name) != Some(&value) {
            config.insert(name.to_string(), value);
        }
    }
    let (relabel_id, reward) = match field(f, "relabel_id") {
        Some("ground-truth") => (None, crate::learn::pipeline::RewardSource::GroundTruth),
        Some(v) => (
            Some(
                v.parse()
                    .map_err(|_| HttpError::bad_request(format!("relabel_id {v:?}")).on("relabel_id"))?,
            ),
            crate::learn::pipeline::RewardSource::Dataset,
        ),
        None => (None, crate::learn::pipeline::RewardSource::Dataset),
    };
    let req = LaunchRun {
        algo,
        name: field(f, "name").unwrap_or("").to_string(),
        relabel_id,
        reward,
        steps,
        seed: number(f, "seed")?.unwrap_or(0),
        preset: None,
        config,
        eval_every: number(f, "eval_every")?,
        eval_episodes: number(f, "eval_episodes")?,
        checkpoint_every: number(f, "checkpoint_every")?,
    };
    Ok(st.app.launch_run(id, &req, Some(auth.user.id)).await?)
}

async fn cancel_run_form(
    State(st): State<AppState>,
    reply: Reply,
    Path(id): Path<i64>,
    Form(f): Form<Fields>,
) -> Result<Response, HttpError> {
    let run = st.app.run(id).await.map_err(|e| reply.error(e))?;
    let said = match run.run.job_id {
        Some(job) => {
            st.app.cancel_job(job).await.map_err(|e| reply.error(e))?;
            format!("Cancel asked for: run {id} stops at its next step and keeps its last checkpoint.")
        }
        None => format!("Run {id} has no job to cancel."),
    };
    Ok(reply.done(said, json!({}), &back_from_run(&f, id, run.run.project_id)))
}

/// Back to the page the form was on: the run's page when it says `next=run`, else the
/// project's Runs section (no other target is taken: the field is not a URL, so it cannot
/// redirect away).
fn back_from_run(f: &Fields, run_id: i64, project_id: i64) -> String {
    match field(f, "next") {
        Some("run") => format!("/runs/{run_id}#evaluations-card"),
        _ => format!("{}#runs", Section::Runs.path(project_id)),
    }
}

async fn evaluate_form(
    State(st): State<AppState>,
    reply: Reply,
    Path(id): Path<i64>,
    Form(f): Form<Fields>,
) -> Result<Response, HttpError> {
    let asked = async {
        let req = EvaluateRequest {
            episodes: number(&f, "episodes")?.unwrap_or(10),
            seed: number(&f, "seed")?.unwrap_or(0),
            best: field(&f, "best") == Some("1"),
        };
        st.app.request_evaluation(id, &req).await.map_err(HttpError::from)
    };
    let e = asked.await.map_err(|e| reply.error(e))?;
    Ok(reply.done(
        format!("Evaluation {} queued: {} episodes, seed {}.", e.id, e.episodes, e.seed),
        json!({"evaluation_id": e.id}),
        &back_from_run(&f, id, e.project_id),
    ))
}
