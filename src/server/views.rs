//! The researcher's views of the loop: live progress over server-sent events, the run page,
//! the replay page and its MCAP files (served as they are, with range requests), the
//! reward-bias map and its "label here" action, and the stitching inspector. The pages are one
//! template (`view.html`) whose data the browser code (`web/src/research.ts`) draws.

use super::auth::{Auth, EDIT, VIEW};
use super::error::{HttpError, Json, Query};
use super::{AppState, RouteSpec};
use crate::app::UserRow;
use crate::learn::bias_map::DEFAULT_GRID;
use askama::Template;
use askama_web::WebTemplate;
use axum::extract::{Path, Request, State};
use axum::http::{HeaderMap, HeaderValue, Method, header};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use axum::routing::{MethodRouter, get, post};
use futures_util::StreamExt;
use serde::Deserialize;
use serde_json::{Value, json};
use std::convert::Infallible;
use std::time::Duration;
use tower::ServiceExt;

/// This module's rows of the route table.
pub fn routes() -> Vec<(RouteSpec, MethodRouter<AppState>)> {
    let r = super::route;
    vec![
        r(Method::GET, "/api/v1/projects/{id}/events", VIEW, get(events)),
        r(Method::GET, "/evaluations/{id}/replay", VIEW, get(replay_page)),
        // Any signed-in user reaches the handler, which answers 404 to all but researchers:
        // an annotator learns nothing about which evaluations exist.
        r(Method::GET, "/evaluations/{id}/episodes/{file}", VIEW, get(episode_file)),
        r(Method::GET, "/reward-versions/{id}/map", VIEW, get(map_page)),
        r(Method::GET, "/api/v1/reward-versions/{id}/map", VIEW, get(bias_map)),
        r(Method::POST, "/api/v1/reward-versions/{id}/label-here", EDIT, post(label_here)),
        r(Method::GET, "/projects/{id}/stitching", VIEW, get(stitching_page)),
        r(Method::GET, "/api/v1/projects/{id}/stitching", VIEW, get(stitching)),
    ]
}

/// `?run=` of the event stream: that run's whole metrics log goes in the snapshot.
#[derive(Debug, Deserialize)]
pub struct EventsQuery {
    run: Option<i64>,
}

/// `GET /api/v1/projects/{id}/events`: the project's live feed. A new stream starts with a
/// `snapshot` event (jobs, runs with their evaluation curves, reward versions, and `?run=`'s
/// metrics); a stream resumed with `Last-Event-ID` gets the events it missed instead, or a
/// fresh snapshot when they are no longer kept. Then `job`, `run`, `metrics` and
/// `reward_version` events as they happen.
async fn events(
    State(st): State<AppState>,
    Path(id): Path<i64>,
    Query(q): Query<EventsQuery>,
    headers: HeaderMap,
) -> Result<Response, HttpError> {
    let feed = st.app.watch(id).await?;
    let rx = feed.subscribe();
    let start = feed.last_seq();
    let last_id = headers.get("last-event-id").and_then(|v| v.to_str().ok());
    let event = |feed: &crate::app::live::Feed, e: &crate::app::live::LiveEvent| {
        Event::default().event(e.kind).id(feed.id_of(e.seq)).data(e.data.as_str())
    };
    let (first, after) = match last_id.and_then(|l| feed.since(l)) {
        Some(missed) => {
            let after = missed.last().map_or(start, |e| e.seq).max(start);
            (missed.iter().map(|e| event(&feed, e)).collect::<Vec<_>>(), after)
        }
        None => {
            let snapshot = st.app.live_snapshot(id, q.run).await?;
            let e = Event::default()
                .event("snapshot")
                .id(feed.id_of(start))
                .retry(Duration::from_secs(1))
                .data(snapshot.to_string());
            (vec![e], start)
        }
    };
    let live = tokio_stream::wrappers::BroadcastStream::new(rx)
        // A page too slow to keep up ends its stream; the browser reconnects with its last id.
        .take_while(|r| std::future::ready(r.is_ok()))
        .filter_map(move |r| {
            let out = match r {
                Ok(e) if e.seq > after => Some(event(&feed, &e)),
                _ => None,
            };
            std::future::ready(out)
        });
    let stream = futures_util::stream::iter(first)
        .chain(live)
        .map(Ok::<_, Infallible>)
        .take_until(st.app.shutdown.clone().cancelled_owned());
    let mut res =
        Sse::new(stream).keep_alive(KeepAlive::new().interval(Duration::from_secs(15))).into_response();
    res.headers_mut().insert(header::CACHE_CONTROL, HeaderValue::from_static("no-cache"));
    Ok(res)
}

#[derive(Template, WebTemplate)]
#[template(path = "view.html")]
struct ViewPage {
    user: UserRow,
    csrf: String,
    /// `run`, `replay`, `map` or `stitching`.
    view: &'static str,
    title: String,
    project_id: i64,
    /// The page's data, JSON (an attribute, so askama escapes it).
    data: String,
}

fn page(auth: &Auth, view: &'static str, title: String, project_id: i64, data: Value) -> Response {
    ViewPage {
        user: auth.user.clone(),
        csrf: auth.csrf.clone().unwrap_or_default(),
        view,
        title,
        project_id,
        data: data.to_string(),
    }
    .into_response()
}

/// `GET /evaluations/{id}/replay`: the replay player.
async fn replay_page(
    State(st): State<AppState>,
    auth: Auth,
    Path(id): Path<i64>,
) -> Result<Response, HttpError> {
    let data = st.app.replay_data(id).await.map_err(|e| HttpError::from(e).page())?;
    let pid = data["project_id"].as_i64().unwrap_or_default();
    Ok(page(&auth, "replay", format!("Replay of evaluation {id}"), pid, data))
}

/// `GET /evaluations/{id}/episodes/{file}`: one episode's MCAP, with range requests (206).
async fn episode_file(
    State(st): State<AppState>,
    Path((id, file)): Path<(i64, String)>,
    req: Request,
) -> Result<Response, HttpError> {
    let path = st.app.episode_file(id, &file).await?;
    let res = match tower_http::services::ServeFile::new(&path).oneshot(req).await {
        Ok(res) => res,
        Err(never) => match never {},
    };
    Ok(res.map(axum::body::Body::new))
}

/// `GET /reward-versions/{id}/map`: the reward-bias map.
async fn map_page(
    State(st): State<AppState>,
    auth: Auth,
    Path(id): Path<i64>,
) -> Result<Response, HttpError> {
    let data = st.app.map_page_data(id).await.map_err(|e| HttpError::from(e).page())?;
    let title = format!("Reward v{} on the state space", data["version"]["version"]);
    let pid = data["version"]["project_id"].as_i64().unwrap_or_default();
    Ok(page(&auth, "map", title, pid, data))
}

/// `?grid=` of the map.
#[derive(Debug, Deserialize)]
pub struct MapQuery {
    grid: Option<usize>,
}

/// `GET /api/v1/reward-versions/{id}/map?grid=N`: the map's layers (cached).
async fn bias_map(
    State(st): State<AppState>,
    Path(id): Path<i64>,
    Query(q): Query<MapQuery>,
) -> Result<Response, HttpError> {
    let bytes = st.app.bias_map(id, q.grid.unwrap_or(DEFAULT_GRID)).await?;
    Ok(([(header::CONTENT_TYPE, "application/json")], bytes.as_ref().clone()).into_response())
}

/// Body of "label here".
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LabelHere {
    /// How many of the most uncertain cells.
    #[serde(default = "default_cells")]
    pub cells: usize,
    /// How many pairs to queue.
    #[serde(default = "default_pairs")]
    pub pairs: usize,
}

fn default_cells() -> usize {
    12
}

fn default_pairs() -> usize {
    20
}

/// `POST /api/v1/reward-versions/{id}/label-here`: queues pairs through the most uncertain cells.
async fn label_here(
    State(st): State<AppState>,
    Path(id): Path<i64>,
    body: axum::body::Bytes,
) -> Result<Json<Value>, HttpError> {
    let req: LabelHere = if body.iter().all(u8::is_ascii_whitespace) {
        LabelHere { cells: default_cells(), pairs: default_pairs() }
    } else {
        serde_json::from_slice(&body).map_err(|e| HttpError::bad_request(format!("label-here body: {e}")))?
    };
    let (added, cells) = st.app.label_here(id, req.cells, req.pairs).await?;
    Ok(Json(json!({"pairs_added": added, "cells": cells})))
}

/// `?evaluations=1,2,3`.
#[derive(Debug, Deserialize)]
pub struct StitchQuery {
    evaluations: Option<String>,
}

fn ids(q: &StitchQuery) -> Result<Vec<i64>, HttpError> {
    q.evaluations
        .as_deref()
        .unwrap_or("")
        .split(',')
        .filter(|s| !s.trim().is_empty())
        .map(|s| {
            s.trim()
                .parse()
                .map_err(|_| HttpError::bad_request(format!("evaluation id {s:?} is not a number")))
        })
        .collect()
}

/// `GET /projects/{id}/stitching?evaluations=..`: the stitching inspector.
async fn stitching_page(
    State(st): State<AppState>,
    auth: Auth,
    Path(id): Path<i64>,
    Query(q): Query<StitchQuery>,
) -> Result<Response, HttpError> {
    let chosen = ids(&q).map_err(HttpError::page)?;
    let (name, data) =
        st.app.stitching_page_data(id, &chosen).await.map_err(|e| HttpError::from(e).page())?;
    Ok(page(&auth, "stitching", format!("{name}: stitching"), id, data))
}

/// `GET /api/v1/projects/{id}/stitching?evaluations=..`: the paths.
async fn stitching(
    State(st): State<AppState>,
    Path(id): Path<i64>,
    Query(q): Query<StitchQuery>,
) -> Result<Json<Value>, HttpError> {
    Ok(Json(st.app.stitching(id, &ids(&q)?).await?))
}
