//! Who is asking and may they: sessions (HttpOnly, SameSite=Lax cookies, Secure behind TLS),
//! API tokens (`Authorization: Bearer`), roles per route, and CSRF checks on every unsafe
//! request made with a session cookie (the session's token in an `x-csrf-token` header or a
//! `csrf` form field, the first field of a multipart form; never in the URL, where it would
//! land in logs and `Referer`s; cross-site requests refused outright).

use super::AppState;
use super::error::HttpError;
use crate::app::members::{MemberRole, Need, Owned};
use crate::app::{Role, UserRow};
use axum::body::Body;
use axum::extract::{FromRequestParts, Request, State};
use axum::http::request::Parts;
use axum::http::{HeaderMap, HeaderValue, Method, header};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};

/// The session cookie's name.
pub const COOKIE: &str = "preflab_session";
/// Session lifetime.
pub const SESSION_TTL_MS: i64 = 14 * 24 * 3_600_000;

/// Who may call a route.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Access {
    /// Anyone.
    Public,
    /// Any signed-in user (annotators see only their own work; handlers check ownership).
    Annotator,
    /// Researchers and admins.
    Researcher,
    /// Admins.
    Admin,
    /// Of the project the path's `{id}` names (directly or through the run, evaluation, ...
    /// it names): members with at least this role, and admins.
    Member(MemberRole),
    /// Of the project the path names: its annotators, members with at least this role, and
    /// admins.
    Work(MemberRole),
}

/// Reads a project (pages, labels, runs, exports, downloads).
pub const VIEW: Access = Access::Member(MemberRole::Viewer);
/// Changes a project (settings, invites, labels, training).
pub const EDIT: Access = Access::Member(MemberRole::Editor);
/// Manages a project's members.
pub const OWN: Access = Access::Member(MemberRole::Owner);

impl Access {
    /// Whether `role` may call a route with this access (for a project's routes, before the
    /// membership check).
    pub fn allows(self, role: Role) -> bool {
        match self {
            Access::Public | Access::Annotator | Access::Work(_) => true,
            Access::Researcher | Access::Member(_) => role >= Role::Researcher,
            Access::Admin => role == Role::Admin,
        }
    }

    /// What it needs of the project the path names, if anything.
    pub fn need(self) -> Option<Need> {
        match self {
            Access::Member(r) => Some(Need::Member(r)),
            Access::Work(r) => Some(Need::Work(r)),
            _ => None,
        }
    }
}

/// What a route's path names by its `{id}`: the kind (the segment before it) and the id in
/// `path` (its text when that is not a number). `None` when the template has no `{id}` after
/// a known kind.
pub fn scope_of(template: &str, path: &str) -> Option<(Owned, Result<i64, String>)> {
    let t: Vec<&str> = template.split('/').collect();
    let at = t.iter().position(|s| *s == "{id}")?;
    let what = match *t.get(at.checked_sub(1)?)? {
        "projects" => Owned::Project,
        "runs" => Owned::Run,
        "evaluations" => Owned::Evaluation,
        "reward-versions" => Owned::RewardVersion,
        "relabels" => Owned::Relabel,
        "jobs" => Owned::Job,
        "invites" => Owned::Invite,
        "pairs" => Owned::Pair,
        _ => return None,
    };
    let text = path.split('/').nth(at).unwrap_or("");
    Some((what, text.parse().map_err(|_| text.to_string())))
}

/// The caller, once authenticated.
#[derive(Debug, Clone)]
pub struct Auth {
    /// The user.
    pub user: UserRow,
    /// The session's CSRF token (`None` for API tokens, which need none: a browser never
    /// attaches them on its own).
    pub csrf: Option<String>,
}

impl<S: Send + Sync> FromRequestParts<S> for Auth {
    type Rejection = HttpError;

    async fn from_request_parts(parts: &mut Parts, _: &S) -> Result<Self, Self::Rejection> {
        parts.extensions.get::<Auth>().cloned().ok_or_else(HttpError::unauthenticated)
    }
}

/// The client's address, when the server was started with connect info (`preflab serve`;
/// router tests have none).
#[derive(Debug, Clone, Copy)]
pub struct ClientAddr(pub Option<std::net::IpAddr>);

impl<S: Send + Sync> FromRequestParts<S> for ClientAddr {
    type Rejection = std::convert::Infallible;

    async fn from_request_parts(parts: &mut Parts, _: &S) -> Result<Self, Self::Rejection> {
        let info = parts.extensions.get::<axum::extract::ConnectInfo<std::net::SocketAddr>>();
        Ok(ClientAddr(info.map(|c| c.0.ip())))
    }
}

/// Whether a request came from another site: `Sec-Fetch-Site: cross-site`, or an `Origin`
/// whose host is none of this site's: the `Host` it was sent to, the `X-Forwarded-Host` a
/// proxy in front set, or the host of `public_url` (`--public-url`). A sign-in form posted
/// from another site would sign the victim in as the attacker (login CSRF).
pub fn from_another_site(headers: &HeaderMap, public_url: Option<&str>) -> bool {
    let text = |h: &str| headers.get(h).and_then(|v| v.to_str().ok());
    if text("sec-fetch-site") == Some("cross-site") {
        return true;
    }
    let host_of =
        |url: &str| url.split_once("://").map(|(_, rest)| rest.split('/').next().unwrap_or("").to_string());
    let Some(origin) = text("origin") else { return false };
    if origin == "null" {
        return true;
    }
    let Some(origin_host) = host_of(origin) else { return true };
    let ours = [
        text("host").map(str::to_string),
        text("x-forwarded-host").map(str::to_string),
        public_url.and_then(host_of),
    ];
    !ours.iter().flatten().any(|h| h.eq_ignore_ascii_case(&origin_host))
}

/// The caller if signed in, for pages that change with it.
#[derive(Debug, Clone)]
pub struct MaybeAuth(pub Option<Auth>);

impl<S: Send + Sync> FromRequestParts<S> for MaybeAuth {
    type Rejection = std::convert::Infallible;

    async fn from_request_parts(parts: &mut Parts, _: &S) -> Result<Self, Self::Rejection> {
        Ok(MaybeAuth(parts.extensions.get::<Auth>().cloned()))
    }
}

fn cookie_value(headers: &HeaderMap, name: &str) -> Option<String> {
    headers
        .get_all(header::COOKIE)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(cookie::Cookie::split_parse)
        .filter_map(Result::ok)
        .find(|c| c.name() == name)
        .map(|c| c.value().to_string())
}

/// Resolves the caller (bearer token first, then session cookie) into the request's
/// extensions. Runs on every request; unknown credentials are simply no credentials.
pub async fn authenticate(State(st): State<AppState>, mut req: Request, next: Next) -> Response {
    let bearer = req
        .headers()
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.strip_prefix("Bearer "))
        .map(|t| t.trim().to_string());
    let auth = if let Some(t) = bearer {
        match st.app.user_of_api_token(&t).await {
            Ok(Some(user)) => Some(Auth { user, csrf: None }),
            Ok(None) => {
                return HttpError::new(axum::http::StatusCode::UNAUTHORIZED, "unknown or revoked API token")
                    .into_response();
            }
            Err(e) => return HttpError::from(e).into_response(),
        }
    } else if let Some(c) = cookie_value(req.headers(), COOKIE) {
        match st.app.session_of_cookie(&c).await {
            Ok(Some(s)) => Some(Auth { user: s.user, csrf: Some(s.csrf) }),
            Ok(None) => None,
            Err(e) => return HttpError::from(e).into_response(),
        }
    } else {
        None
    };
    if let Some(a) = auth {
        req.extensions_mut().insert(a);
    }
    next.run(req).await
}

/// Enforces a route's [`Access`] (its project's membership included) and the CSRF rule. Built
/// per route from the route table, so what the route-by-role test checks is what runs.
pub async fn guard(
    st: AppState,
    access: Access,
    template: &'static str,
    req: Request,
    next: Next,
) -> Response {
    let page = !req.uri().path().starts_with("/api/");
    let err = |e: HttpError| if page { e.page().into_response() } else { e.into_response() };
    let unsafe_method = !matches!(*req.method(), Method::GET | Method::HEAD | Method::OPTIONS);
    if unsafe_method
        && req.headers().get("sec-fetch-site").and_then(|v| v.to_str().ok()) == Some("cross-site")
    {
        return err(HttpError::forbidden("cross-site requests are refused"));
    }
    if access == Access::Public {
        return next.run(req).await;
    }
    let Some(auth) = req.extensions().get::<Auth>().cloned() else {
        if page && req.method() == Method::GET {
            let to = format!("/login?next={}", urlencode(&req.uri().to_string()));
            return axum::response::Redirect::to(&to).into_response();
        }
        return err(HttpError::unauthenticated());
    };
    if !access.allows(auth.user.role) {
        // An annotator is named as the page header names them (their crowd worker id), not
        // by the account name an invite made up ("i1-59871138").
        let who = match (&auth.user.external_id, auth.user.role) {
            (Some(x), _) => x.clone(),
            (None, crate::app::Role::Annotator) => format!("annotator {}", auth.user.id),
            (None, _) => auth.user.name.clone(),
        };
        return err(HttpError::forbidden(format!(
            "this needs the {} role; you are signed in as {who} ({})",
            match access {
                Access::Admin => "admin",
                _ => "researcher",
            },
            auth.user.role.as_str()
        )));
    }
    if let Some(need) = access.need() {
        let Some((what, id)) = scope_of(template, req.uri().path()) else {
            return err(HttpError::new(
                axum::http::StatusCode::INTERNAL_SERVER_ERROR,
                format!("route {template} needs a project but names none"),
            ));
        };
        let id = match id {
            Ok(id) => id,
            Err(text) => {
                return err(HttpError::bad_request(format!(
                    "cannot parse {text:?} as a {} id (a number)",
                    what.noun()
                )));
            }
        };
        if let Err(e) = st.app.check_access(&auth.user, what, id, need).await {
            return err(e.into());
        }
    }
    let req = match (&auth.csrf, unsafe_method) {
        (Some(csrf), true) => match check_csrf(req, csrf).await {
            Ok(r) => r,
            Err(e) => return err(e),
        },
        _ => req,
    };
    if super::HEAVY_VIEWS.contains(&template) && !unsafe_method {
        let Some(_turn) = st.app.views.enter(auth.user.id).await else {
            return err(HttpError::new(
                axum::http::StatusCode::TOO_MANY_REQUESTS,
                format!(
                    "you have {} views of projects running and {} waiting: wait for them before asking for more",
                    crate::app::view_limits::PER_VIEWER,
                    crate::app::view_limits::MAX_WAITING
                ),
            ));
        };
        return next.run(req).await;
    }
    next.run(req).await
}

/// Passes the request on if it carries the session's CSRF token; a urlencoded form body is
/// read (bounded) and put back; of a multipart body (an upload, up to gigabytes) only the
/// first field is read, which must be `csrf`, and the stream goes on from where it was.
async fn check_csrf(req: Request, csrf: &str) -> Result<Request, HttpError> {
    let ok = |v: &str| constant_time_eq(v.as_bytes(), csrf.as_bytes());
    if req.headers().get("x-csrf-token").and_then(|v| v.to_str().ok()).is_some_and(ok) {
        return Ok(req);
    }
    let content_type =
        req.headers().get(header::CONTENT_TYPE).and_then(|v| v.to_str().ok()).unwrap_or("").to_string();
    if content_type.starts_with("multipart/form-data")
        && let Ok(boundary) = multer::parse_boundary(&content_type)
    {
        use futures_util::StreamExt;
        let (parts, body) = req.into_parts();
        let mut stream = body.into_data_stream();
        let mut head: Vec<u8> = Vec::new();
        let first = loop {
            if let Some(field) = first_field(&head, &boundary).await {
                break Some(field);
            }
            if head.len() > MAX_FIRST_FIELD {
                break None;
            }
            match stream.next().await {
                Some(Ok(chunk)) => head.extend_from_slice(&chunk),
                _ => break None,
            }
        };
        return match first {
            Some((name, value)) if name == "csrf" && ok(&value) => {
                let rest = futures_util::stream::iter([Ok::<_, axum::Error>(axum::body::Bytes::from(head))])
                    .chain(stream);
                Ok(Request::from_parts(parts, Body::from_stream(rest)))
            }
            _ => Err(HttpError::forbidden(
                "missing or wrong CSRF token: a multipart form's first field must be csrf (reload the page and try again)",
            )),
        };
    }
    let is_form = content_type.starts_with("application/x-www-form-urlencoded");
    if is_form {
        let (parts, body) = req.into_parts();
        let bytes = axum::body::to_bytes(body, 1 << 20)
            .await
            .map_err(|_| HttpError::new(axum::http::StatusCode::PAYLOAD_TOO_LARGE, "form body over 1 MiB"))?;
        let text = String::from_utf8_lossy(&bytes);
        if form_field(&text, "csrf").as_deref().is_some_and(ok) {
            return Ok(Request::from_parts(parts, Body::from(bytes)));
        }
    }
    Err(HttpError::forbidden("missing or wrong CSRF token (reload the page and try again)"))
}

/// How much of a multipart body is read to find its first field.
const MAX_FIRST_FIELD: usize = 8192;

/// The first field of a multipart body, `(name, value)`, once `head` holds all of it (multer
/// parses the bytes read so far; an incomplete field is `None` until more arrive).
async fn first_field(head: &[u8], boundary: &str) -> Option<(String, String)> {
    let bytes = axum::body::Bytes::copy_from_slice(head);
    let stream = futures_util::stream::once(async move { Ok::<_, std::convert::Infallible>(bytes) });
    let mut form = multer::Multipart::new(stream, boundary);
    let field = form.next_field().await.ok()??;
    let name = field.name()?.to_string();
    let value = field.text().await.ok()?;
    Some((name, value))
}

fn form_field(encoded: &str, name: &str) -> Option<String> {
    url::form_urlencoded::parse(encoded.as_bytes()).find(|(k, _)| k == name).map(|(_, v)| v.into_owned())
}

fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    use subtle::ConstantTimeEq;
    a.ct_eq(b).into()
}

/// Percent-encodes a query value.
pub fn urlencode(s: &str) -> String {
    url::form_urlencoded::byte_serialize(s.as_bytes()).collect()
}

/// Starts a session for `user`: the `Set-Cookie` value to send.
pub async fn start_session(st: &AppState, user: &UserRow, secure: bool) -> Result<HeaderValue, HttpError> {
    let token = st.app.start_session(user.id, SESSION_TTL_MS).await?;
    let cookie = format!(
        "{COOKIE}={token}; Path=/; HttpOnly; SameSite=Lax; Max-Age={}{}",
        SESSION_TTL_MS / 1000,
        if secure { "; Secure" } else { "" }
    );
    HeaderValue::from_str(&cookie)
        .map_err(|e| HttpError::new(axum::http::StatusCode::INTERNAL_SERVER_ERROR, e.to_string()))
}

/// The cookie that ends a session in the browser.
pub fn clear_cookie() -> HeaderValue {
    HeaderValue::from_static("preflab_session=; Path=/; HttpOnly; SameSite=Lax; Max-Age=0")
}

/// The session cookie a request carries, as sent (for sign-out).
pub fn session_cookie(headers: &HeaderMap) -> Option<String> {
    cookie_value(headers, COOKIE)
}

/// Whether the request came over TLS (directly configured, or said by a proxy).
pub fn is_secure(st: &AppState, headers: &HeaderMap) -> bool {
    st.secure_cookies || headers.get("x-forwarded-proto").and_then(|v| v.to_str().ok()) == Some("https")
}

/// Hashes a password with argon2id (PHC string).
pub fn hash_password(pw: &str) -> Result<String, HttpError> {
    use argon2::password_hash::{PasswordHasher, SaltString};
    let salt = SaltString::encode_b64(&rand::random::<[u8; 16]>())
        .map_err(|e| HttpError::new(axum::http::StatusCode::INTERNAL_SERVER_ERROR, e.to_string()))?;
    argon2::Argon2::default()
        .hash_password(pw.as_bytes(), &salt)
        .map(|h| h.to_string())
        .map_err(|e| HttpError::new(axum::http::StatusCode::INTERNAL_SERVER_ERROR, e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::{from_another_site, scope_of};
    use crate::app::members::Owned;
    use axum::http::HeaderMap;

    fn headers(pairs: &[(&'static str, &str)]) -> HeaderMap {
        let mut h = HeaderMap::new();
        for (k, v) in pairs {
            h.insert(*k, v.parse().unwrap());
        }
        h
    }

    #[test]
    fn a_form_from_this_site_passes_behind_a_proxy_and_others_do_not() {
        let direct = headers(&[("host", "127.0.0.1:8080"), ("origin", "http://127.0.0.1:8080")]);
        assert!(!from_another_site(&direct, None));
        // A proxy that sends its upstream's Host: the Origin is the public one.
        let proxied = headers(&[("host", "127.0.0.1:8080"), ("origin", "https://preflab.example")]);
        assert!(from_another_site(&proxied, None), "unknown without the public URL");
        assert!(!from_another_site(&proxied, Some("https://preflab.example/")));
        let forwarded = headers(&[
            ("host", "127.0.0.1:8080"),
            ("x-forwarded-host", "preflab.example"),
            ("origin", "https://preflab.example"),
        ]);
        assert!(!from_another_site(&forwarded, None));
        let evil = headers(&[("host", "preflab.example"), ("origin", "https://evil.example")]);
        assert!(from_another_site(&evil, Some("https://preflab.example")));
        assert!(from_another_site(&headers(&[("origin", "null")]), None));
        assert!(from_another_site(&headers(&[("sec-fetch-site", "cross-site")]), None));
        assert!(!from_another_site(&headers(&[("host", "a")]), None), "no Origin: a same-site navigation");
    }

    #[test]
    fn a_routes_path_names_its_project_or_the_resource_that_belongs_to_one() {
        assert_eq!(scope_of("/projects/{id}", "/projects/7"), Some((Owned::Project, Ok(7))));
        assert_eq!(scope_of("/api/v1/runs/{id}/bundle", "/api/v1/runs/3/bundle"), Some((Owned::Run, Ok(3))));
        assert_eq!(
            scope_of("/evaluations/{id}/episodes/{file}", "/evaluations/2/episodes/e.mcap"),
            Some((Owned::Evaluation, Ok(2)))
        );
        assert_eq!(scope_of("/projects/{id}", "/projects/x"), Some((Owned::Project, Err("x".into()))));
        assert_eq!(scope_of("/signin/{token}", "/signin/abc"), None);
        assert_eq!(scope_of("/api/v1/tokens/{id}/revoke", "/api/v1/tokens/1/revoke"), None);
    }
}
