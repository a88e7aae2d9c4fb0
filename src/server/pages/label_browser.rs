//! The label browser page (`/projects/{id}/labels`) and the frames of one pair for its
//! player (`/api/v1/projects/{id}/pairs/{pair}/frames`).

use super::super::AppState;
use super::super::auth::Auth;
use super::super::error::{HttpError, Json};
use crate::app::UserRow;
use crate::app::label_browser::{Agreement, BrowsedPair, LabelBrowser, LabelFilter, ModelFilter};
use askama::Template;
use askama_web::WebTemplate;
use axum::extract::{Path, RawQuery, State};
use axum::response::{IntoResponse, Response};
use serde_json::{Value, json};

#[derive(Template, WebTemplate)]
#[template(path = "labels.html")]
struct LabelsPage {
    user: UserRow,
    csrf: String,
    project_id: i64,
    project_name: String,
    filter: LabelFilter,
    b: LabelBrowser,
}

impl LabelsPage {
    fn selected(&self, field: &str, value: &str) -> &'static str {
        let chosen = match field {
            "annotator" => self.filter.annotator.map(|a| a.to_string()),
            "kind" => self.filter.kind.map(|k| k.as_str().to_string()),
            "agreement" => self.filter.agreement.map(|a| agreement_name(a).to_string()),
            "model" => self.filter.model.map(|m| model_name(m).to_string()),
            _ => None,
        };
        if chosen.as_deref() == Some(value) { " selected" } else { "" }
    }
    fn agreement(&self, p: &BrowsedPair) -> &'static str {
        p.agreement.map_or("-", agreement_name)
    }
    fn crowd(&self, p: &BrowsedPair) -> String {
        p.crowd_y.map_or_else(|| "-".into(), |y| format!("{y:.2}"))
    }
    fn model(&self, p: &BrowsedPair) -> String {
        match p.model {
            None => "-".into(),
            Some((m, sd)) => format!("{m:.2} ± {sd:.2}"),
        }
    }
    fn disagrees(&self, p: &BrowsedPair) -> bool {
        p.model_disagrees()
    }
    /// The query of page `n` under the same filter.
    fn page_link(&self, n: usize) -> String {
        let f = &self.filter;
        let mut q = url::form_urlencoded::Serializer::new(String::new());
        if let Some(a) = f.annotator {
            q.append_pair("annotator", &a.to_string());
        }
        if let Some(k) = f.kind {
            q.append_pair("kind", k.as_str());
        }
        if let Some(a) = f.agreement {
            q.append_pair("agreement", agreement_name(a));
        }
        if let Some(m) = f.model {
            q.append_pair("model", model_name(m));
        }
        q.append_pair("page", &n.to_string());
        format!("?{}", q.finish())
    }
}

fn agreement_name(a: Agreement) -> &'static str {
    match a {
        Agreement::Single => "single",
        Agreement::Unanimous => "unanimous",
        Agreement::Split => "split",
    }
}

fn model_name(m: ModelFilter) -> &'static str {
    match m {
        ModelFilter::Disagrees => "disagrees",
        ModelFilter::Uncertain => "uncertain",
    }
}

fn filter_of(q: Option<String>) -> Result<LabelFilter, HttpError> {
    let q = q.unwrap_or_default();
    let fields: Vec<(String, String)> = url::form_urlencoded::parse(q.as_bytes()).into_owned().collect();
    Ok(LabelFilter::parse(fields.iter().map(|(k, v)| (k.as_str(), v.as_str())))?)
}

/// `GET /projects/{id}/labels`: the label browser.
pub async fn labels_page(
    State(st): State<AppState>,
    auth: Auth,
    Path(id): Path<i64>,
    RawQuery(q): RawQuery,
) -> Result<Response, HttpError> {
    let filter = filter_of(q).map_err(HttpError::page)?;
    let project = st.app.project(id).await.map_err(|e| HttpError::from(e).page())?;
    let b = st.app.label_browser(id, &filter).await.map_err(|e| HttpError::from(e).page())?;
    Ok(LabelsPage {
        user: auth.user.clone(),
        csrf: auth.csrf.clone().unwrap_or_default(),
        project_id: id,
        project_name: project.settings.name.clone(),
        filter,
        b,
    }
    .into_response())
}

/// `GET /api/v1/projects/{id}/label-browser`: the same page of the browser as JSON.
pub async fn labels_json(
    State(st): State<AppState>,
    Path(id): Path<i64>,
    RawQuery(q): RawQuery,
) -> Result<Json<LabelBrowser>, HttpError> {
    Ok(Json(st.app.label_browser(id, &filter_of(q)?).await?))
}

/// `GET /api/v1/projects/{id}/pairs/{pair}/frames`: both segments, A then B.
pub async fn pair_frames(
    State(st): State<AppState>,
    Path((id, pair)): Path<(i64, i64)>,
) -> Result<Json<Value>, HttpError> {
    let (a, b) = st.app.pair_frames(id, pair).await?;
    Ok(Json(json!({"pair_id": pair, "a": a, "b": b})))
}
