//! One error type for every handler: the app's errors mapped to HTTP statuses, as JSON under
//! `/api` and as a short page elsewhere. Internal errors are logged and shown generically.

use crate::app::AppError;
use axum::http::StatusCode;
use axum::response::{Html, IntoResponse, Response};

/// A handler's error.
#[derive(Debug)]
pub struct HttpError {
    /// Status.
    pub status: StatusCode,
    /// Message for the user (names the problem).
    pub message: String,
    /// Render as JSON (API) or HTML (pages).
    pub json: bool,
    /// The request field the error is about (a form's input), where one is.
    pub field: Option<String>,
}

impl HttpError {
    /// An error with a status and message, JSON-rendered.
    pub fn new(status: StatusCode, message: impl Into<String>) -> HttpError {
        HttpError { status, message: message.into(), json: true, field: None }
    }

    /// 401.
    pub fn unauthenticated() -> HttpError {
        HttpError::new(
            StatusCode::UNAUTHORIZED,
            "sign in first (session cookie or Authorization: Bearer token)",
        )
    }

    /// 403.
    pub fn forbidden(m: impl Into<String>) -> HttpError {
        HttpError::new(StatusCode::FORBIDDEN, m)
    }

    /// 400.
    pub fn bad_request(m: impl Into<String>) -> HttpError {
        HttpError::new(StatusCode::BAD_REQUEST, m)
    }

    /// The same error, about request field `name`.
    pub fn on(mut self, name: &str) -> HttpError {
        self.field = Some(name.to_string());
        self
    }

    /// The same error rendered as a page.
    pub fn page(mut self) -> HttpError {
        self.json = false;
        self
    }
}

impl From<AppError> for HttpError {
    fn from(e: AppError) -> Self {
        let status = match &e {
            AppError::NotFound(_) => StatusCode::NOT_FOUND,
            AppError::Forbidden(_) => StatusCode::FORBIDDEN,
            AppError::Invalid(_) => StatusCode::UNPROCESSABLE_ENTITY,
            AppError::Conflict(_) => StatusCode::CONFLICT,
            AppError::Unavailable(_) => StatusCode::SERVICE_UNAVAILABLE,
            AppError::Internal(m) => {
                tracing::error!("internal error: {m}");
                return HttpError::new(
                    StatusCode::INTERNAL_SERVER_ERROR,
                    "internal error (logged on the server)",
                );
            }
        };
        HttpError::new(status, crate::app::redact_paths(&e.to_string()))
    }
}

impl IntoResponse for HttpError {
    fn into_response(self) -> Response {
        if self.json {
            let mut body = serde_json::json!({"error": self.message});
            if let Some(f) = self.field {
                body["field"] = f.into();
            }
            (self.status, axum::Json(body)).into_response()
        } else {
            let body = format!(
                "<!doctype html><meta charset=utf-8><title>{code}</title><link rel=stylesheet href=/static/app.css>\
                 <main class=narrow><h1>{code}</h1><p>{msg}</p><p><a href=/>Home</a></p></main>",
                code = self.status,
                msg = html_escape(&self.message)
            );
            (self.status, Html(body)).into_response()
        }
    }
}

/// Escapes text for HTML.
pub fn html_escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
        .replace('\'', "&#39;")
}

/// JSON body extractor whose rejections are [`HttpError`]s that name the problem.
#[derive(Debug, Clone, Copy, Default, axum::extract::FromRequest)]
#[from_request(via(axum::Json), rejection(HttpError))]
pub struct Json<T>(pub T);

impl<T: serde::Serialize> IntoResponse for Json<T> {
    fn into_response(self) -> Response {
        axum::Json(self.0).into_response()
    }
}

impl From<axum::extract::rejection::JsonRejection> for HttpError {
    fn from(r: axum::extract::rejection::JsonRejection) -> Self {
        HttpError::new(r.status(), r.body_text())
    }
}

/// Query-string extractor whose rejections are JSON [`HttpError`]s (axum's own answers plain
/// text: `?grid=-1` or a repeated `grid` got a bare 400).
#[derive(Debug, Clone, Copy, Default, axum::extract::FromRequestParts)]
#[from_request(via(axum::extract::Query), rejection(HttpError))]
pub struct Query<T>(pub T);

impl From<axum::extract::rejection::QueryRejection> for HttpError {
    fn from(r: axum::extract::rejection::QueryRejection) -> Self {
        HttpError::new(r.status(), format!("the query string: {}", r.body_text()))
    }
}

impl From<axum::extract::rejection::FormRejection> for HttpError {
    fn from(r: axum::extract::rejection::FormRejection) -> Self {
        HttpError::new(r.status(), r.body_text()).page()
    }
}
