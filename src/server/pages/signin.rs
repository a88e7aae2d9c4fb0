//! Sign-in pages: where each role starts, the password form, sign-in links, invite joins and
//! sign-out. A sign-in's `next` only ever leads back into this site ([`safe_next`]).

use crate::app::signin::SignIn;
use crate::app::{Role, UserRow};
use crate::server::AppState;
use crate::server::auth::{
    ClientAddr, MaybeAuth, clear_cookie, from_another_site, is_secure, session_cookie, start_session,
};
use crate::server::error::HttpError;
use askama::Template;
use askama_web::WebTemplate;
use axum::extract::{Form, Path, Query, State};
use axum::http::{HeaderMap, StatusCode, header};
use axum::response::{IntoResponse, Redirect, Response};
use serde::Deserialize;

/// `/`: where each role starts.
pub async fn home(MaybeAuth(auth): MaybeAuth) -> Redirect {
    match auth.map(|a| a.user) {
        None => Redirect::to("/login"),
        Some(UserRow { role: Role::Annotator, project_id: Some(p), .. }) => {
            Redirect::to(&format!("/projects/{p}/annotate"))
        }
        Some(_) => Redirect::to("/projects"),
    }
}

#[derive(Template, WebTemplate)]
#[template(path = "login.html")]
struct LoginPage {
    next: String,
    error: Option<String>,
}

/// `?next=` of the sign-in page.
#[derive(Deserialize)]
pub struct NextQuery {
    next: Option<String>,
}

/// Only a path on this site is followed after sign-in (no open redirect): one `/`, then
/// printable ASCII only. Browsers drop tabs and newlines from a `Location` (so `/\t/evil`
/// is `//evil`, another host) and treat `\` as `/`; CR, LF and non-ASCII cannot go in a header.
pub fn safe_next(n: Option<&str>) -> String {
    match n {
        Some(p)
            if p.starts_with('/')
                && !p.starts_with("//")
                && !p.contains('\\')
                && p.bytes().all(|b| b.is_ascii_graphic()) =>
        {
            p.to_string()
        }
        _ => "/".to_string(),
    }
}

/// `GET /login`.
pub async fn login_page(Query(q): Query<NextQuery>) -> impl IntoResponse {
    LoginPage { next: safe_next(q.next.as_deref()), error: None }
}

/// The sign-in form.
#[derive(Deserialize)]
pub struct LoginForm {
    name: String,
    password: String,
    #[serde(default)]
    next: Option<String>,
}

/// `POST /login`: name and password (staff accounts).
pub async fn login(
    State(st): State<AppState>,
    ClientAddr(addr): ClientAddr,
    headers: HeaderMap,
    Form(f): Form<LoginForm>,
) -> Result<Response, HttpError> {
    if from_another_site(&headers, st.app.config().public_url.as_deref()) {
        return Err(HttpError::forbidden("sign-in from another site is refused").page());
    }
    let user = match st.app.sign_in(&f.name, &f.password, addr).await? {
        SignIn::Ok(user) => user,
        SignIn::Wait(wait) => {
            let secs = wait.as_secs() + 1;
            let page = LoginPage {
                next: safe_next(f.next.as_deref()),
                error: Some(format!("too many sign-in attempts: try again in {secs} s")),
            };
            let retry = [(header::RETRY_AFTER, secs.to_string())];
            return Ok((StatusCode::TOO_MANY_REQUESTS, retry, page).into_response());
        }
        SignIn::Wrong => {
            let page = LoginPage {
                next: safe_next(f.next.as_deref()),
                error: Some("wrong name or password".into()),
            };
            return Ok((StatusCode::UNAUTHORIZED, page).into_response());
        }
    };
    let cookie = start_session(&st, &user, is_secure(&st, &headers)).await?;
    Ok(([(header::SET_COOKIE, cookie)], Redirect::to(&safe_next(f.next.as_deref()))).into_response())
}

/// `POST /logout`.
pub async fn logout(State(st): State<AppState>, headers: HeaderMap) -> Result<Response, HttpError> {
    if let Some(cookie) = session_cookie(&headers) {
        st.app.end_session(&cookie).await?;
    }
    Ok(([(header::SET_COOKIE, clear_cookie())], Redirect::to("/login")).into_response())
}

/// `GET /signin/{token}`: the one-time link printed at start.
pub async fn signin_link(
    State(st): State<AppState>,
    headers: HeaderMap,
    Path(token): Path<String>,
) -> Result<Response, HttpError> {
    let user = st.app.use_signin_link(&token).await?.ok_or_else(|| {
        HttpError::new(
            StatusCode::NOT_FOUND,
            "this sign-in link is unknown, used or expired (restart the server for a new one)",
        )
        .page()
    })?;
    let cookie = start_session(&st, &user, is_secure(&st, &headers)).await?;
    Ok(([(header::SET_COOKIE, cookie)], Redirect::to("/projects")).into_response())
}

/// Crowd-platform ids an invite link may carry.
#[derive(Deserialize)]
pub struct JoinQuery {
    #[serde(rename = "PROLIFIC_PID")]
    prolific_pid: Option<String>,
    worker_id: Option<String>,
}

/// `GET /join/{token}`: an annotator arrives through an invite link.
pub async fn join(
    State(st): State<AppState>,
    headers: HeaderMap,
    Path(token): Path<String>,
    Query(q): Query<JoinQuery>,
) -> Result<Response, HttpError> {
    let external = q.prolific_pid.or(q.worker_id).filter(|s| !s.is_empty());
    if external.as_ref().is_some_and(|e| e.len() > 100) {
        return Err(HttpError::bad_request("worker id longer than 100 characters").page());
    }
    let user = st.app.join_invite(&token, external.as_deref()).await?.ok_or_else(|| {
        HttpError::new(StatusCode::NOT_FOUND, "this invite link is unknown or was revoked").page()
    })?;
    let cookie = start_session(&st, &user, is_secure(&st, &headers)).await?;
    let to = format!("/projects/{}/annotate", user.project_id.unwrap_or(0));
    Ok(([(header::SET_COOKIE, cookie)], Redirect::to(&to)).into_response())
}
