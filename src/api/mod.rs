//! The REST + WebSocket API (`/api/v1`): the only module that handles requests and defines the
//! wire DTOs (separate from the control types). Handlers validate, then ask the control task
//! ([`RuntimeHandle`]) or read the historian.

pub mod auth;
pub mod error;
pub mod grades;
pub mod history;
pub mod listener;
pub mod loops;
pub mod meta;
pub mod places;
pub mod serve;
pub mod static_files;
pub mod ws;

use crate::config::Config;
use crate::history::{Db, Record};
use crate::runtime::task::{RuntimeHandle, Timing};
use auth::AuthState;
use axum::extract::{FromRequest, Request};
use axum::routing::{delete, get, post, put};
use axum::{Json, Router};
use error::ApiError;
use serde::de::DeserializeOwned;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use tokio::sync::mpsc;

/// The longest part of a request's path an audit row quotes (characters).
const PATH_SHOWN_CHARS: usize = 200;

/// The longest part of a request's method an audit row quotes (characters; the standard ones
/// have at most 7).
const METHOD_SHOWN_CHARS: usize = 16;

/// Counters for `/metrics`.
#[derive(Debug, Default)]
pub struct Metrics {
    /// HTTP requests answered, by class: 2xx, 4xx, 5xx (index 0, 1, 2; others in 0).
    pub requests: [AtomicU64; 3],
    /// WebSocket clients connected now, in all and per user name ([`ws`]'s per-user share).
    pub ws: Arc<places::Places<String>>,
    /// WebSocket clients dropped for being too slow.
    pub ws_dropped: AtomicU64,
    /// WebSocket resynchronisations after a lag.
    pub ws_resyncs: AtomicU64,
    /// Refusals nobody is accountable for (no session, failed logins) counted but not written
    /// one by one ([`auth::AuthState::admit_unattributed`]).
    pub audit_suppressed: AtomicU64,
    /// HTTP connections open now, in all and per client address ([`serve`]'s limits).
    pub connections: Arc<places::Places<std::net::IpAddr>>,
    /// Connections refused over a limit (answered 503, or closed beyond the refusals at once).
    pub connections_refused: AtomicU64,
    /// Refusal answers under way.
    pub refusals_under_way: AtomicU64,
    /// Connections closed because a request head did not arrive in time.
    pub header_timeouts: AtomicU64,
}

/// What every handler gets.
#[derive(Debug, Clone)]
pub struct ApiContext {
    /// The control task.
    pub runtime: RuntimeHandle,
    /// The historian.
    pub db: Db,
    /// The historian's channel (audit of logins).
    pub history: mpsc::Sender<Record>,
    /// Configuration.
    pub cfg: Arc<Config>,
    /// Login throttling.
    pub auth: Arc<AuthState>,
    /// A hash verified when the user does not exist (constant-time-ish logins).
    pub dummy_hash: String,
    /// Control-loop timing.
    pub timing: Arc<Mutex<Timing>>,
    /// Counters.
    pub metrics: Arc<Metrics>,
    /// Turns true when the server stops (WebSocket clients close).
    pub shutdown: tokio::sync::watch::Receiver<bool>,
    /// One `POST /design` computed at a time, per server ([`loops::design_turn`]).
    pub design_turn: Arc<tokio::sync::Semaphore>,
}

/// JSON body extractor whose rejection is the API error naming the field.
#[derive(Debug)]
pub struct ApiJson<T>(pub T);

impl<T: DeserializeOwned, S: Send + Sync> FromRequest<S> for ApiJson<T> {
    type Rejection = ApiError;
    async fn from_request(req: Request, state: &S) -> Result<Self, ApiError> {
        let Json(v) = Json::<T>::from_request(req, state).await?;
        Ok(ApiJson(v))
    }
}

/// Wall-clock time (ms since the Unix epoch).
pub fn now_ms() -> i64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_millis() as i64)
}

/// RFC 3339 of a time in ms.
pub fn rfc3339(ms: i64) -> String {
    time::OffsetDateTime::from_unix_timestamp_nanos(i128::from(ms) * 1_000_000)
        .ok()
        .and_then(|t| t.format(&time::format_description::well_known::Rfc3339).ok())
        .unwrap_or_default()
}

/// Parses RFC 3339 into ms.
pub fn parse_rfc3339(field: &str, s: &str) -> Result<i64, ApiError> {
    time::OffsetDateTime::parse(s, &time::format_description::well_known::Rfc3339)
        .map(|t| (t.unix_timestamp_nanos() / 1_000_000) as i64)
        .map_err(|e| ApiError::invalid(field, format!("`{s}` is not an RFC 3339 time: {e}")))
}

/// A path on the users or the sessions (`/api/v1/users…`, `/api/v1/auth/…`): what is refused
/// there is audited as `auth`. Judged as a reader of the trail would read the path: percent
/// escapes decoded, letters in lower case, empty and `.` segments dropped and `..` taken back
/// (so `/api/v1/%75sers/admin` and `//API/v1/x/../users` are such paths too).
fn is_auth_path(path: &str) -> bool {
    let bytes = path.as_bytes();
    let mut decoded = Vec::with_capacity(bytes.len());
    let mut i = 0;
    while i < bytes.len() {
        let hex = |b: u8| (b as char).to_digit(16);
        match (bytes[i], bytes.get(i + 1).copied().and_then(hex), bytes.get(i + 2).copied().and_then(hex)) {
            (b'%', Some(h), Some(l)) => {
                decoded.push((h * 16 + l) as u8);
                i += 3;
            }
            (b, ..) => {
                decoded.push(b);
                i += 1;
            }
        }
    }
    let text = String::from_utf8_lossy(&decoded).to_ascii_lowercase();
    let mut segments: Vec<&str> = Vec::new();
    for seg in text.split('/') {
        match seg {
            "" | "." => {}
            ".." => {
                segments.pop();
            }
            s => segments.push(s),
        }
    }
    matches!(segments.as_slice(), ["api", "v1", "users" | "auth", ..])
}

/// Every route: `(method, path, least role, summary)`. The OpenAPI document is built from this
/// table and a test calls every entry, so the two cannot drift apart.
pub const ROUTES: &[(&str, &str, &str, &str)] = &[
    ("GET", "/api/v1/status", "viewer", "Line, both loops, alarms, commissioning, timing"),
    ("GET", "/api/v1/loops/{loop}", "viewer", "One loop (outer | inner)"),
    ("PUT", "/api/v1/loops/{loop}/mode", "operator", "Set MAN | AUTO | CAS (CAS: inner only)"),
    ("PUT", "/api/v1/loops/{loop}/setpoint", "operator", "Set the local setpoint"),
    ("PUT", "/api/v1/loops/{loop}/output", "operator", "Set the manual output (MAN only)"),
    ("GET", "/api/v1/loops/{loop}/tuning", "viewer", "N1, N2, Nu, λ and the output limits"),
    ("PUT", "/api/v1/loops/{loop}/tuning", "engineer", "Change tuning and output limits"),
    ("GET", "/api/v1/loops/{loop}/model", "viewer", "A, B, d, source, last update, checks"),
    ("PUT", "/api/v1/loops/{loop}/model", "engineer", "Load a model (A, B, d as GET shows it) into the GPC"),
    (
        "POST",
        "/api/v1/loops/{loop}/identify",
        "engineer",
        "Identify the loop's model from its history and check it and the model in use (changes nothing)",
    ),
    ("PUT", "/api/v1/loops/{loop}/identification", "engineer", "Run or freeze RLS, β_min, covariance reset"),
    (
        "POST",
        "/api/v1/loops/{loop}/excitation",
        "engineer",
        "Start a PRBS on the loop's setpoint (identification experiment)",
    ),
    (
        "DELETE",
        "/api/v1/loops/{loop}/excitation",
        "engineer",
        "Stop it; the setpoint returns to its value at the start",
    ),
    ("PUT", "/api/v1/algorithm", "engineer", "Both loops on GPC or on the SIMC-tuned PI backup (bumpless)"),
    ("POST", "/api/v1/design", "viewer", "GPC design of a model (tuning preview)"),
    ("GET", "/api/v1/history", "viewer", "Downsampled trends of tags"),
    ("GET", "/api/v1/history.csv", "viewer", "The same as CSV"),
    ("GET", "/api/v1/events", "viewer", "Audit trail and system events"),
    (
        "GET",
        "/api/v1/report",
        "viewer",
        "Production report of a period: thickness KPIs, per grade too, mode shares, events",
    ),
    ("POST", "/api/v1/notes", "operator", "A note in the shift log (on the trends and in the report)"),
    ("GET", "/api/v1/alarms", "viewer", "Alarms not in the normal state"),
    ("GET", "/api/v1/profile", "viewer", "Latest cross-direction profile of each gauge"),
    ("POST", "/api/v1/line/drive-reset", "operator", "Enable edge to a tripped drive (the simulator: clears a trip)"),
    ("POST", "/api/v1/alarms/{id}/ack", "operator", "Acknowledge an alarm"),
    ("POST", "/api/v1/alarms/{id}/shelve", "operator", "Shelve an alarm for at most a shift, saying why"),
    ("POST", "/api/v1/alarms/{id}/unshelve", "operator", "Unshelve an alarm"),
    ("POST", "/api/v1/auth/login", "none", "Log in: token, role, expiry and a session cookie"),
    ("POST", "/api/v1/auth/logout", "viewer", "End the session"),
    ("GET", "/api/v1/auth/me", "viewer", "Who am I"),
    ("PUT", "/api/v1/auth/password", "viewer", "Change one's own password (other sessions end)"),
    ("GET", "/api/v1/users", "admin", "Every user: role, created, live sessions"),
    ("POST", "/api/v1/users", "admin", "Create or replace a user"),
    ("DELETE", "/api/v1/users/{name}", "admin", "Delete a user and end their sessions"),
    ("GET", "/api/v1/grades", "viewer", "Product grades: thin and thick setpoints, ramp rate"),
    ("PUT", "/api/v1/grades/{name}", "engineer", "Create or replace a grade"),
    ("DELETE", "/api/v1/grades/{name}", "engineer", "Delete a grade"),
    ("POST", "/api/v1/grades/{name}/apply", "operator", "Put a grade's setpoints into force (both loops or neither)"),
    ("GET", "/api/v1/sim/disturbances", "engineer", "Simulator disturbances in force"),
    ("PUT", "/api/v1/sim/disturbances", "engineer", "Inject simulator disturbances"),
    ("GET", "/api/v1/ws", "viewer", "WebSocket: snapshot, then sample / event / alarm messages"),
    ("GET", "/api/v1/openapi.json", "none", "This document"),
    ("GET", "/metrics", "none", "Prometheus metrics"),
];

/// Where the dashboard's files come from.
#[derive(Debug, Clone)]
pub enum Dashboard {
    /// The files compiled into the binary.
    Embedded,
    /// A directory (`server.static_dir`).
    Dir(String),
}

/// The API router, with the dashboard's files for every path that is not the API's.
pub fn router(ctx: ApiContext, dashboard: Dashboard) -> Router {
    let limit = ctx.cfg.server.body_limit_bytes;
    let api = Router::new()
        .route("/status", get(loops::status))
        .route("/loops/{loop}", get(loops::get_loop))
        .route("/loops/{loop}/mode", put(loops::put_mode))
        .route("/loops/{loop}/setpoint", put(loops::put_setpoint))
        .route("/loops/{loop}/output", put(loops::put_output))
        .route("/loops/{loop}/tuning", get(loops::get_tuning).put(loops::put_tuning))
        .route("/loops/{loop}/model", get(loops::get_model).put(loops::put_model))
        .route("/loops/{loop}/identify", post(history::identify))
        .route("/loops/{loop}/identification", put(loops::put_identification))
        .route("/loops/{loop}/excitation", post(loops::post_excitation).delete(loops::delete_excitation))
        .route("/algorithm", put(loops::put_algorithm))
        .route("/design", post(loops::design))
        .route("/history", get(history::history))
        .route("/history.csv", get(history::history_csv))
        .route("/events", get(history::events))
        .route("/report", get(history::report))
        .route("/notes", post(history::post_note))
        .route("/alarms", get(loops::alarms))
        .route("/profile", get(loops::profile))
        .route("/line/drive-reset", post(loops::drive_reset))
        .route("/alarms/{id}/ack", post(loops::ack_alarm))
        .route("/alarms/{id}/shelve", post(loops::shelve_alarm))
        .route("/alarms/{id}/unshelve", post(loops::unshelve_alarm))
        .route("/auth/login", post(auth::login))
        .route("/auth/logout", post(auth::logout))
        .route("/auth/me", get(auth::me))
        .route("/users", get(auth::list_users).post(auth::add_user))
        .route("/users/{name}", delete(auth::delete_user))
        .route("/auth/password", put(auth::change_password))
        .route("/grades", get(grades::list))
        .route("/grades/{name}", put(grades::put).delete(grades::delete))
        .route("/grades/{name}/apply", post(grades::apply))
        .route("/sim/disturbances", get(loops::get_disturbances).put(loops::put_disturbances))
        .route("/ws", get(ws::upgrade))
        .route("/openapi.json", get(meta::openapi));
    let routes = Router::new()
        .nest("/api/v1", api)
        // Anything else under /api/ (another version, a typo, an unknown /api/v1 path) is the
        // API's 404, inside the middleware, whichever static files serve the rest.
        .route("/api", axum::routing::any(no_route))
        .route("/api/", axum::routing::any(no_route))
        .route("/api/{*rest}", axum::routing::any(no_route))
        .route("/metrics", get(meta::metrics));
    // The fallback before the layers, so the dashboard's answers pass the middleware too.
    let routes = match dashboard {
        Dashboard::Embedded => routes.fallback(static_files::serve),
        Dashboard::Dir(dir) => routes.fallback_service(static_files::dir(&dir)),
    };
    routes
        .layer(tower_http::limit::RequestBodyLimitLayer::new(limit))
        .layer(axum::middleware::from_fn_with_state(ctx.clone(), observe))
        .with_state(ctx)
}

/// Any path under `/api/` that is no route (the nested `/api/v1` router's unknown paths come here
/// too).
async fn no_route() -> ApiError {
    ApiError::not_found("path", "no such API route (the routes are in GET /api/v1/openapi.json)")
}

/// A request's method and path as the audit trail shows them, cut and escaped: a refused one may
/// be tens of kilobytes long (an extension method too) and hold any character.
pub(crate) fn request_action(method: &str, path: &str) -> String {
    let method = crate::history::quote(method, METHOD_SHOWN_CHARS);
    let path = crate::history::quote(path, PATH_SHOWN_CHARS);
    format!("{method} {path}")
}

/// Whether a `Host` header names this server: an IP address (v4, or v6 in brackets), `localhost`
/// (or a name under it), or one of `allowed` (case aside; a port and a final dot ignored).
pub fn host_allowed(host: &str, allowed: &[String]) -> bool {
    let name = if let Some(rest) = host.strip_prefix('[') {
        return rest.split_once(']').is_some_and(|(ip, _)| ip.parse::<std::net::Ipv6Addr>().is_ok());
    } else {
        match host.rsplit_once(':') {
            Some((name, port)) if port.chars().all(|c| c.is_ascii_digit()) => name,
            _ => host,
        }
    };
    let name = name.trim_end_matches('.').to_ascii_lowercase();
    name.parse::<std::net::Ipv4Addr>().is_ok()
        || name == "localhost"
        || name.ends_with(".localhost")
        || allowed.iter().any(|a| a.trim_end_matches('.').eq_ignore_ascii_case(&name))
}

/// Refuses a `Host` that is not this server's name, counts every response, gives the body-limit 413 the API's error body, and writes refused
/// writes that the control task did not see (403, 400 on a bad body, 404 …) to the audit trail:
/// rejections are audited too.
async fn observe(
    axum::extract::State(ctx): axum::extract::State<ApiContext>,
    req: Request,
    next: axum::middleware::Next,
) -> axum::response::Response {
    use axum::response::IntoResponse;
    let method = req.method().clone();
    let path = req.uri().path().to_string();
    let headers = req.headers().clone();
    if let Some(host) = headers.get(axum::http::header::HOST)
        && !host_allowed(host.to_str().unwrap_or(""), &ctx.cfg.server.allowed_hosts)
    {
        ctx.metrics.requests[1].fetch_add(1, Ordering::Relaxed);
        let shown = crate::history::quote(&String::from_utf8_lossy(host.as_bytes()), 100).into_owned();
        let action = request_action(method.as_str(), &path);
        auth::audit_unattributed(
            &ctx,
            "auth",
            "anonymous",
            &action,
            "rejected: host",
            format!("{action} for host {shown} refused (not this server's name: server.allowed_hosts)"),
        );
        return ApiError::new(
            axum::http::StatusCode::MISDIRECTED_REQUEST,
            "host",
            format!("`{shown}` is not a name of this server; an administrator can add it to server.allowed_hosts"),
        )
        .into_response();
    }
    let mut resp = next.run(req).await;
    let status = resp.status();
    let class = match status.as_u16() {
        400..=499 => 1,
        500..=599 => 2,
        _ => 0,
    };
    ctx.metrics.requests[class].fetch_add(1, Ordering::Relaxed);
    let is_json = resp
        .headers()
        .get(axum::http::header::CONTENT_TYPE)
        .is_some_and(|v| v.to_str().is_ok_and(|s| s.starts_with("application/json")));
    if status == axum::http::StatusCode::PAYLOAD_TOO_LARGE && !is_json {
        resp =
            ApiError::new(status, "too_large", format!("request body over {} bytes", ctx.cfg.server.body_limit_bytes))
                .with_field("body")
                .into_response();
    } else if status.is_client_error() && !is_json && path.starts_with("/api/") {
        // The framework's own refusals are plain text: every API failure has the one body.
        let text = axum::body::to_bytes(std::mem::take(resp.body_mut()), 4096).await.unwrap_or_default();
        let mut wrapped = error::from_framework(status, &String::from_utf8_lossy(&text)).into_response();
        if let Some(allow) = resp.headers().get(axum::http::header::ALLOW) {
            wrapped.headers_mut().insert(axum::http::header::ALLOW, allow.clone());
        }
        resp = wrapped;
    }
    let write = !matches!(method, axum::http::Method::GET | axum::http::Method::HEAD);
    if write && status.is_client_error() && resp.extensions().get::<error::Audited>().is_none() {
        // The method and path as asked, cut and escaped: a refused one may be tens of kilobytes
        // long (an extension method too) and hold any character.
        let action = request_action(method.as_str(), &path);
        let result = format!("rejected: {}", status.as_u16());
        match auth::user_name(&ctx, &headers).await {
            // Up to a rate per user: a script looping on a refused request cannot grow the
            // trail without bound (the count of the rest is kept).
            // A refused request on the users or the sessions is the admin's trail (`auth`): its
            // path may name an account (`DELETE /api/v1/users/admin`).
            Some(user) => auth::audit_refusal(
                &ctx,
                if is_auth_path(&path) { "auth" } else { "operator" },
                &user,
                &action,
                &result,
                format!("{user}: {action} refused ({status})"),
            ),
            // Nobody to hold to account: rate-limited, so a flood of them cannot grow the trail
            // without bound or crowd the historian (the count of the rest is kept). Kind `auth`:
            // a request without a session is an access attempt, not an operator's request (the
            // report counts those refused).
            None => auth::audit_unattributed(
                &ctx,
                "auth",
                "anonymous",
                &action,
                &result,
                format!("anonymous: {action} refused ({status})"),
            ),
        }
    }
    resp
}

#[cfg(test)]
mod tests {
    use super::is_auth_path;

    #[test]
    fn the_users_and_sessions_paths_are_auth_paths_and_nothing_that_only_begins_alike() {
        for p in ["/api/v1/users", "/api/v1/users/admin", "/api/v1/auth/login", "/api/v1/auth/password"] {
            assert!(is_auth_path(p), "{p}");
        }
        // As a reader of the trail would read them.
        for p in [
            "/api/v1/%75sers/admin",
            "//api/v1/users",
            "/API/v1/Users/x",
            "/api/v1/loops/../users/admin",
            "/api/v1/%2e%2e/v1/auth",
        ] {
            assert!(is_auth_path(p), "{p}");
        }
        for p in [
            "/api/v1/usersx",
            "/api/v1/authority",
            "/api/v1/loops/inner/mode",
            "/api/v1/events",
            "/users",
            "/api/v1/users/../loops",
            "%zz",
        ] {
            assert!(!is_auth_path(p), "{p}");
        }
    }
}
