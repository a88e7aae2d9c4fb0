//! How the researcher's forms are answered (issue 38). The workspace's script sends each form
//! with `Accept: application/json` and gets JSON back: what was done, or a refusal that names
//! the problem and the field it is about, so the page shows it beside the control and nothing
//! navigates. Without a script the browser gets pages: a redirect to the form's section when
//! the form was taken, and that section with the refusal beside the form and its inputs as
//! sent when it was not. Every form's address also answers GET (with its section), so the
//! address a refused form leaves in the location bar can be reloaded.

use super::AppState;
use super::auth::Auth;
use super::error::HttpError;
use super::pages::{Refused, Section, project_page_refusing};
use axum::extract::FromRequestParts;
use axum::http::request::Parts;
use axum::http::{HeaderMap, StatusCode, header};
use axum::response::{IntoResponse, Redirect, Response};
use serde_json::{Value, json};

/// Form fields as pairs (repeated names allowed), as a urlencoded body gives them.
pub type Fields = Vec<(String, String)>;

/// A field's value, `None` when absent or blank.
pub fn field<'a>(f: &'a Fields, name: &str) -> Option<&'a str> {
    f.iter().find(|(k, _)| k == name).map(|(_, v)| v.as_str()).filter(|v| !v.trim().is_empty())
}

/// A number field, `None` when absent or blank; one that is not a number is refused naming
/// the field and what is wrong (`steps=-5` is not "not a number").
pub fn number<T: std::str::FromStr>(f: &Fields, name: &str) -> Result<Option<T>, HttpError> {
    field(f, name)
        .map(|v| {
            v.trim().parse::<T>().map_err(|_| {
                let why = match v.trim().parse::<f64>() {
                    Ok(x) if x < 0.0 => "must not be negative",
                    Ok(x) if x.fract() != 0.0 => "must be a whole number",
                    Ok(_) => "is out of range",
                    Err(_) => "is not a number",
                };
                HttpError::bad_request(format!("{name} = {v:?} {why}")).on(name)
            })
        })
        .transpose()
}

/// The project page's forms, each with its section.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FormName {
    /// New invite link.
    Invite,
    /// Revoke an invite.
    Revoke,
    /// Import labels (JSON Lines).
    Import,
    /// Import a Uni-RLHF triple.
    UniRlhf,
    /// Add, change or remove a member.
    Member,
    /// The project's settings.
    Settings,
    /// Retrain or fine-tune the reward.
    Retrain,
    /// Relabel the dataset.
    Relabel,
    /// Launch a run.
    Launch,
}

impl FormName {
    /// The name the templates use (`self.sent("launch", ..)`).
    pub fn as_str(self) -> &'static str {
        match self {
            FormName::Invite => "invite",
            FormName::Revoke => "revoke",
            FormName::Import => "import",
            FormName::UniRlhf => "uni-rlhf",
            FormName::Member => "member",
            FormName::Settings => "settings",
            FormName::Retrain => "retrain",
            FormName::Relabel => "relabel",
            FormName::Launch => "launch",
        }
    }

    /// The section that holds the form.
    pub fn section(self) -> Section {
        match self {
            FormName::Invite | FormName::Revoke | FormName::Import | FormName::UniRlhf => Section::Crowd,
            FormName::Member | FormName::Settings => Section::Settings,
            FormName::Retrain | FormName::Relabel => Section::Reward,
            FormName::Launch => Section::Runs,
        }
    }
}

/// How this request wants its answer: JSON for the page's script, else a page.
#[derive(Debug, Clone, Copy)]
pub struct Reply {
    /// The request asked for JSON (`Accept: application/json`).
    pub json: bool,
}

impl<S: Send + Sync> FromRequestParts<S> for Reply {
    type Rejection = std::convert::Infallible;

    async fn from_request_parts(parts: &mut Parts, _: &S) -> Result<Self, Self::Rejection> {
        Ok(Reply::of(&parts.headers))
    }
}

impl Reply {
    /// From the request's `Accept` header.
    pub fn of(headers: &HeaderMap) -> Reply {
        let json = headers
            .get(header::ACCEPT)
            .and_then(|v| v.to_str().ok())
            .is_some_and(|a| a.contains("application/json"));
        Reply { json }
    }

    /// The form was taken: `message` (and `extra`'s fields) for the script, else a redirect
    /// (303, so a reload does not send the form again) to `back`.
    pub fn done(&self, message: impl Into<String>, extra: Value, back: &str) -> Response {
        if !self.json {
            return Redirect::to(back).into_response();
        }
        let mut v = json!({"ok": true, "message": message.into()});
        if let (Some(o), Value::Object(e)) = (v.as_object_mut(), extra) {
            o.extend(e);
        }
        axum::Json(v).into_response()
    }

    /// An error in the form this request wants: JSON for the script, a page otherwise.
    pub fn error(&self, e: impl Into<HttpError>) -> HttpError {
        let mut e = e.into();
        e.json = self.json;
        e
    }

    /// A refused form of project `project_id`. The script gets the message and the field it
    /// names; a browser without one gets the form's section with the refusal beside the form,
    /// its inputs as sent, answered with the refusal's status. Not found and forbidden are
    /// not the form's fault: those are answered as they are.
    #[allow(clippy::too_many_arguments)]
    pub async fn refuse(
        &self,
        st: &AppState,
        auth: &Auth,
        headers: &HeaderMap,
        project_id: i64,
        form: FormName,
        e: impl Into<HttpError>,
        fields: &Fields,
    ) -> Result<Response, HttpError> {
        let mut e = self.error(e);
        if e.field.is_none() {
            e.field = field_named(&e.message, fields);
        }
        if self.json || e.status == StatusCode::NOT_FOUND || e.status == StatusCode::FORBIDDEN {
            return Err(e);
        }
        let values = fields.iter().filter(|(k, _)| k != "csrf").cloned().collect();
        let refused = Refused { form, error: e.message, field: e.field, values };
        let mut page = project_page_refusing(st, auth, headers, project_id, refused).await?;
        *page.status_mut() = e.status;
        Ok(page)
    }
}

/// The submitted field a refusal is about: the messages start with the field's name
/// (`steps 0: must be 1 to ...`, `eta_max = "x" is not a number`), and a learner's config
/// field is sent as `algo.name`.
pub fn field_named(message: &str, fields: &Fields) -> Option<String> {
    let text = message.trim_start_matches(['`', '"']);
    let word: String =
        text.chars().take_while(|c| c.is_ascii_alphanumeric() || *c == '_' || *c == '.').collect();
    if word.is_empty() {
        return None;
    }
    if fields.iter().any(|(k, _)| *k == word) {
        return Some(word);
    }
    // In words: "labels per pair 0: ...", "lease 5 s: ..." (`lease_seconds`), longest first.
    let words: Vec<&str> = text.split_whitespace().take(3).collect();
    for n in (1..=words.len()).rev() {
        let joined = words[..n].join("_").to_lowercase();
        if let Some((k, _)) =
            fields.iter().find(|(k, _)| *k == joined || k.starts_with(&format!("{joined}_")))
        {
            return Some(k.clone());
        }
    }
    // A learner's field: the chosen learner's, else any learner's of that name.
    let algo = fields.iter().find(|(k, _)| k == "algo").map(|(_, v)| v.as_str());
    let chosen = algo.map(|a| format!("{a}.{word}"));
    if let Some(c) = chosen.filter(|c| fields.iter().any(|(k, _)| k == c)) {
        return Some(c);
    }
    fields.iter().map(|(k, _)| k).find(|k| k.rsplit_once('.').is_some_and(|(_, tail)| tail == word)).cloned()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fields(names: &[&str]) -> Fields {
        names
            .iter()
            .map(|n| (n.to_string(), if *n == "algo" { "dtr".into() } else { String::new() }))
            .collect()
    }

    #[test]
    fn a_refusal_is_placed_on_the_field_it_names() {
        let f = fields(&["algo", "steps", "eval_episodes", "dt.eta_max", "dtr.eta_max"]);
        assert_eq!(field_named("steps 0: must be 1 to 100000", &f).as_deref(), Some("steps"));
        assert_eq!(field_named("eval_episodes 0: must be 1 to 1000", &f).as_deref(), Some("eval_episodes"));
        assert_eq!(field_named("dtr.eta_max = \"x\" is not a number", &f).as_deref(), Some("dtr.eta_max"));
        // A bare config name goes to the chosen learner's field (algo = dtr), not the first sent.
        assert_eq!(field_named("eta_max: must be positive", &f).as_deref(), Some("dtr.eta_max"));
        assert_eq!(field_named("dt.eta_max: must be positive", &f).as_deref(), Some("dt.eta_max"));
        assert_eq!(field_named("project 3 is preparing, not ready", &f), None);
        let s = fields(&["name", "labels_per_pair", "lease_seconds", "completion_code"]);
        assert_eq!(field_named("labels per pair 0: must be 1 to 50", &s).as_deref(), Some("labels_per_pair"));
        assert_eq!(
            field_named("lease 5 s: must be 10 to 3600 seconds", &s).as_deref(),
            Some("lease_seconds")
        );
        assert_eq!(
            field_named("completion code must be 1 to 100 characters", &s).as_deref(),
            Some("completion_code")
        );
        assert_eq!(field_named("", &f), None);
    }
}
