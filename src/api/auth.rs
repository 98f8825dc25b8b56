//! Users, roles, sessions. Passwords are argon2id with OWASP parameters (m = 19 MiB, t = 2,
//! p = 1); session tokens are 256 random bits, stored only as their SHA-256. The browser gets an
//! `HttpOnly; SameSite=Strict` cookie, scripts a bearer token. Cookie-authenticated writes must
//! come from the same origin (Fetch-Metadata `Sec-Fetch-Site` or `Origin` = `Host`): CSRF.
//! Failed logins are counted per user name; past the limit a minute gets 429.

use super::ApiContext;
use super::error::ApiError;
use crate::history::{EventRecord, Record, queries};
use argon2::password_hash::rand_core::{OsRng, RngCore};
use argon2::password_hash::{PasswordHash, PasswordHasher, PasswordVerifier, SaltString};
use argon2::{Algorithm, Argon2, Params, Version};
use axum::Json;
use axum::extract::{FromRequestParts, State};
use axum::http::request::Parts;
use axum::http::{HeaderMap, HeaderValue, Method, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::Instant;

/// Session cookie name.
pub const COOKIE: &str = "filmline_session";

/// Roles, each with the rights of the ones before it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Role {
    /// Reads.
    Viewer,
    /// + modes, setpoints, manual output, alarm ack.
    Operator,
    /// + tuning, identification, simulator disturbances.
    Engineer,
    /// + users.
    Admin,
}

impl Role {
    /// Parses `viewer` … `admin`.
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "viewer" => Some(Role::Viewer),
            "operator" => Some(Role::Operator),
            "engineer" => Some(Role::Engineer),
            "admin" => Some(Role::Admin),
            _ => None,
        }
    }
    /// The name.
    pub fn as_str(self) -> &'static str {
        match self {
            Role::Viewer => "viewer",
            Role::Operator => "operator",
            Role::Engineer => "engineer",
            Role::Admin => "admin",
        }
    }
}

/// How a request authenticated.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Via {
    /// Session cookie (browser).
    Cookie,
    /// `Authorization: Bearer` (scripts).
    Bearer,
}

/// An authenticated user.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct User {
    /// Name.
    pub name: String,
    /// Role.
    pub role: Role,
    /// How.
    pub via: Via,
    /// Session expiry (ms).
    pub expires_ms: i64,
    /// SHA-256 of the session token (to re-check a long-lived WebSocket).
    pub token_hash: String,
}

impl User {
    /// Refuses (403) unless the user has at least `role`.
    pub fn require(&self, role: Role) -> Result<(), ApiError> {
        if self.role >= role { Ok(()) } else { Err(ApiError::forbidden(role.as_str())) }
    }
}

/// Login throttling: attempts per user name from one client address, and per user name from
/// all of them ([`THROTTLE_ANY_CLIENT`] times as many), in the last minute (an attempt counts
/// from the moment it starts, so parallel guesses cannot slip past the check), and at most
/// [`VERIFY_PARALLEL`] password verifications at once (each takes 19 MiB). Per client, so one
/// machine guessing (or a script gone wrong) does not lock the account's owner out elsewhere;
/// and the limit from all addresses does not apply at an address the name has logged in from
/// since the server started ([`KNOWN_CLIENTS_MAX`] kept), so guessing spread over many
/// machines cannot lock the owner out at their own.
#[derive(Debug)]
pub struct AuthState {
    attempts: Mutex<HashMap<ThrottleKey, Vec<Instant>>>,
    /// `(name, client address)` pairs that logged in (or changed the password) here, with when.
    known: Mutex<HashMap<(String, std::net::IpAddr), Instant>>,
    verify: tokio::sync::Semaphore,
    /// Refusals of each user's requests audited in the current minute (see
    /// [`AuthState::admit_refusal`]): the minute's start, rows written, rows not written since.
    refusals: Mutex<HashMap<String, (Instant, u32, u64)>>,
    /// Verifications each client address has waiting for or holding a permit of `verify`.
    verifying: Arc<super::places::Places<Option<std::net::IpAddr>>>,
    /// Audit rows written for refusals nobody is accountable for: the minute's start, the rows
    /// written in it, and those not written since the last one that was.
    unattributed: Mutex<(Option<Instant>, u32, u64)>,
    /// A random key of this process for [`unknown_name`]'s hash: without it a viewer could
    /// test candidate passwords against a name shown hashed.
    name_key: [u8; 32],
    /// Bumped whenever sessions end here (logout, a password changed, a user replaced or
    /// deleted): each WebSocket checks its own session then, not only at its 30 s re-check.
    sessions_ended: tokio::sync::watch::Sender<u64>,
}

/// Audit rows a minute for refusals without a session and failed logins; the rest are counted
/// (in the next row written and in `/metrics`).
pub const UNATTRIBUTED_PER_MIN: u32 = 30;

/// Audit rows a minute for one user's refused requests (a wrong role, a bad body) that no
/// handler audited itself; the rest are counted, as [`UNATTRIBUTED_PER_MIN`]'s are. A viewer's
/// script looping on a refused write cannot grow the trail without bound nor bury the rows
/// that matter.
pub const REFUSALS_PER_USER_PER_MIN: u32 = 60;

/// `(name, client address)` pairs remembered as known at once; past that the one that logged in
/// longest ago gives way.
pub const KNOWN_CLIENTS_MAX: usize = 10_000;

/// Known addresses kept per name.
pub const KNOWN_PER_NAME: usize = 16;

/// Names tracked by the login throttle at once (see `AuthState::try_attempt`).
const THROTTLE_NAMES_MAX: usize = 10_000;

/// A name's failed attempts from all clients together may be this many times the limit of one
/// client's: guessing spread over many machines is slowed too.
pub const THROTTLE_ANY_CLIENT: usize = 10;

/// What the throttle counts under: a name from one client address (`None`: the server does not
/// know it), or a name from any.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
enum ThrottleKey {
    Client(Option<std::net::IpAddr>, String),
    Any(String),
}

/// The client's address of a connection (the socket's peer: behind a proxy, the proxy's), as
/// [`super::serve::serve`] hands it over in each request's extensions for the login throttle.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PeerAddr(pub std::net::SocketAddr);

/// A client address as the throttle counts it: an IPv6 address by its /64 (one host may hold
/// the whole prefix and rotate through it).
pub(crate) fn client_key(ip: std::net::IpAddr) -> std::net::IpAddr {
    match ip {
        std::net::IpAddr::V6(v6) => match v6.to_ipv4_mapped() {
            Some(v4) => std::net::IpAddr::V4(v4),
            None => std::net::IpAddr::V6(std::net::Ipv6Addr::from(u128::from(v6) & !((1u128 << 64) - 1))),
        },
        v4 => v4,
    }
}

/// The client address of a request, when the server was started with it (not in a router
/// called without a connection), as the throttle counts it ([`client_key`]).
#[derive(Debug, Clone, Copy)]
pub struct Peer(pub Option<std::net::IpAddr>);

impl<S: Send + Sync> axum::extract::FromRequestParts<S> for Peer {
    type Rejection = std::convert::Infallible;
    async fn from_request_parts(parts: &mut axum::http::request::Parts, _: &S) -> Result<Self, Self::Rejection> {
        Ok(Peer(parts.extensions.get::<PeerAddr>().map(|c| client_key(c.0.ip()))))
    }
}

/// Concurrent argon2 verifications.
pub const VERIFY_PARALLEL: usize = 2;

/// Password checks (logins, password changes) one client address may have waiting or running
/// at once; one more is refused at once (429). The per-name throttle does not bound a flood of
/// made-up names from one machine, and the verifications queue in arrival order: without this,
/// a script firing a thousand logins put every other client's login behind all of them.
pub const VERIFY_QUEUE_PER_CLIENT: usize = 4;

/// A client's place in the verification queue ([`AuthState::enter_verify`]), given back when
/// dropped.
pub(crate) type VerifyTicket = super::places::Place<Option<std::net::IpAddr>>;

impl Default for AuthState {
    fn default() -> Self {
        Self {
            attempts: Mutex::new(HashMap::new()),
            known: Mutex::new(HashMap::new()),
            verify: tokio::sync::Semaphore::new(VERIFY_PARALLEL),
            verifying: Arc::default(),
            refusals: Mutex::new(HashMap::new()),
            unattributed: Mutex::new((None, 0, 0)),
            name_key: {
                let mut k = [0u8; 32];
                OsRng.fill_bytes(&mut k);
                k
            },
            sessions_ended: tokio::sync::watch::Sender::new(0),
        }
    }
}

impl AuthState {
    /// Says that sessions have ended (see `sessions_ended`).
    pub fn sessions_ended(&self) {
        self.sessions_ended.send_modify(|n| *n = n.wrapping_add(1));
    }

    /// Changes whenever sessions have ended.
    pub fn watch_sessions_ended(&self) -> tokio::sync::watch::Receiver<u64> {
        self.sessions_ended.subscribe()
    }

    /// A place for `peer` in the verification queue, unless it has [`VERIFY_QUEUE_PER_CLIENT`].
    pub(crate) fn enter_verify(&self, peer: Option<std::net::IpAddr>) -> Option<VerifyTicket> {
        self.verifying.take(peer, u64::MAX, VERIFY_QUEUE_PER_CLIENT as u64).ok()
    }

    /// Records an attempt of `name` from `peer` unless `limit` were made from there in the last
    /// minute, or `limit` × [`THROTTLE_ANY_CLIENT`] from anywhere (not checked from an address
    /// the name has logged in from: see [`AuthState`]; a success removes them: what is counted
    /// is failures). Check and record are one step under the lock, so concurrent
    /// attempts cannot get past the limit; called holding a verification permit, so attempts
    /// come no faster than argon2 allows. At most [`THROTTLE_NAMES_MAX`] keys are kept: past that
    /// a new one takes the place of the key whose last attempt is the oldest, so made-up names
    /// cannot grow the table nor lock anyone out, and a name under attack keeps its recent
    /// attempts.
    fn try_attempt(&self, name: &str, peer: Option<std::net::IpAddr>, limit: usize) -> bool {
        let known = peer.is_some_and(|ip| {
            self.known.lock().unwrap_or_else(|p| p.into_inner()).contains_key(&(name.to_string(), ip))
        });
        let mut m = self.attempts.lock().unwrap_or_else(|p| p.into_inner());
        let keys = [
            (ThrottleKey::Client(peer, name.to_string()), limit),
            (
                ThrottleKey::Any(name.to_string()),
                if known { usize::MAX } else { limit.saturating_mul(THROTTLE_ANY_CLIENT) },
            ),
        ];
        for (key, limit) in &keys {
            if let Some(v) = m.get_mut(key) {
                v.retain(|t| t.elapsed().as_secs_f64() < 60.0);
                if v.len() >= *limit {
                    return false;
                }
            }
        }
        for (key, _) in keys {
            if !m.contains_key(&key) && m.len() >= THROTTLE_NAMES_MAX {
                m.retain(|_, v| {
                    v.retain(|t| t.elapsed().as_secs_f64() < 60.0);
                    !v.is_empty()
                });
                if m.len() >= THROTTLE_NAMES_MAX {
                    let oldest = m.iter().min_by_key(|(_, v)| v.last().copied()).map(|(k, _)| k.clone());
                    if let Some(k) = oldest {
                        m.remove(&k);
                    }
                }
            }
            m.entry(key).or_default().push(Instant::now());
        }
        true
    }

    /// Whether a row for a refusal nobody is accountable for may be written now: `Some(n)`
    /// with the `n` not written before it, or `None` (counted) past [`UNATTRIBUTED_PER_MIN`].
    pub(crate) fn admit_unattributed(&self) -> Option<u64> {
        self.admit_unattributed_at(Instant::now())
    }

    /// Whether a row for a refusal of `user`'s request may be written now: `Some(n)` with the
    /// `n` of theirs not written before it, or `None` past [`REFUSALS_PER_USER_PER_MIN`].
    pub(crate) fn admit_refusal(&self, user: &str) -> Option<u64> {
        self.admit_refusal_at(user, Instant::now())
    }

    fn admit_refusal_at(&self, user: &str, now: Instant) -> Option<u64> {
        let mut m = self.refusals.lock().unwrap_or_else(|p| p.into_inner());
        // Users whose minute is over are forgotten once their count was said (a user deleted
        // meanwhile takes no room for good); users are the accounts, so the map stays small.
        m.retain(|_, (start, _, skipped)| now.saturating_duration_since(*start).as_secs_f64() < 60.0 || *skipped > 0);
        let (start, written, skipped) = m.entry(user.to_string()).or_insert((now, 0, 0));
        if now.saturating_duration_since(*start).as_secs_f64() >= 60.0 {
            *start = now;
            *written = 0;
        }
        if *written >= REFUSALS_PER_USER_PER_MIN {
            *skipped += 1;
            return None;
        }
        *written += 1;
        Some(std::mem::take(skipped))
    }

    fn admit_unattributed_at(&self, now: Instant) -> Option<u64> {
        let mut w = self.unattributed.lock().unwrap_or_else(|p| p.into_inner());
        let (start, written, skipped) = &mut *w;
        if start.is_none_or(|s| now.saturating_duration_since(s).as_secs_f64() >= 60.0) {
            *start = Some(now);
            *written = 0;
        }
        if *written >= UNATTRIBUTED_PER_MIN {
            *skipped += 1;
            return None;
        }
        *written += 1;
        Some(std::mem::take(skipped))
    }

    fn succeeded(&self, name: &str, peer: Option<std::net::IpAddr>) {
        let mut m = self.attempts.lock().unwrap_or_else(|p| p.into_inner());
        m.remove(&ThrottleKey::Client(peer, name.to_string()));
        m.remove(&ThrottleKey::Any(name.to_string()));
    }

    /// Remembers `peer` as an address `name` logged in from (see [`AuthState`]): at most
    /// [`KNOWN_PER_NAME`] per name (its oldest gives way, so one account logging in from many
    /// addresses crowds out only its own) and [`KNOWN_CLIENTS_MAX`] in all.
    fn remember(&self, name: &str, peer: Option<std::net::IpAddr>) {
        let Some(ip) = peer else { return };
        let mut k = self.known.lock().unwrap_or_else(|p| p.into_inner());
        let pair = (name.to_string(), ip);
        if !k.contains_key(&pair) {
            let oldest_of = |k: &HashMap<(String, std::net::IpAddr), Instant>, own: bool| {
                k.iter().filter(|((n, _), _)| !own || n == name).min_by_key(|(_, t)| **t).map(|(p, _)| p.clone())
            };
            let own = k.keys().filter(|(n, _)| n == name).count();
            let gone = if own >= KNOWN_PER_NAME {
                oldest_of(&k, true)
            } else if k.len() >= KNOWN_CLIENTS_MAX {
                oldest_of(&k, false)
            } else {
                None
            };
            if let Some(p) = gone {
                k.remove(&p);
            }
        }
        k.insert(pair, Instant::now());
    }

    /// Forgets the addresses `name` logged in from: its password was replaced, or the user
    /// deleted (a name created again starts unknown).
    pub(crate) fn forget_known(&self, name: &str) {
        self.known.lock().unwrap_or_else(|p| p.into_inner()).retain(|(n, _), _| n != name);
    }
}

fn argon2() -> Argon2<'static> {
    // OWASP: argon2id, m = 19 MiB, t = 2, p = 1.
    let params = Params::new(19 * 1024, 2, 1, None).unwrap_or_default();
    Argon2::new(Algorithm::Argon2id, Version::V0x13, params)
}

/// Hashes a password (PHC string).
pub fn hash_password(password: &str) -> Result<String, String> {
    let salt = SaltString::generate(&mut OsRng);
    argon2().hash_password(password.as_bytes(), &salt).map(|h| h.to_string()).map_err(|e| e.to_string())
}

/// Checks a password against a PHC string.
pub fn verify_password(password: &str, phc: &str) -> bool {
    PasswordHash::new(phc).is_ok_and(|h| argon2().verify_password(password.as_bytes(), &h).is_ok())
}

/// Checks a new user name and password.
pub fn check_new_user(name: &str, password: &str) -> Result<(), ApiError> {
    check_user(name, password, false)
}

/// Checks a user name and password for a create-or-replace; `existing`: the name is an account's
/// already, which keeps it (even one an older rule allowed, such as `_svc`).
pub fn check_user(name: &str, password: &str, existing: bool) -> Result<(), ApiError> {
    check_user_name(name, existing)?;
    check_password(password, "password")
}

/// A user's name: 1–64 ASCII letters, digits, `.`, `_` or `-`; a new one begins with a letter or
/// digit (so `.` and `..`, which a browser or proxy folds out of `/users/{name}`, are not names).
fn check_user_name(name: &str, existing: bool) -> Result<(), ApiError> {
    let first_ok = existing || name.chars().next().is_some_and(|c| c.is_ascii_alphanumeric());
    let chars_ok = !name.is_empty() && name.chars().all(|c| c.is_ascii_alphanumeric() || "._-".contains(c));
    if !first_ok || name.len() > 64 || !chars_ok {
        return Err(ApiError::invalid(
            "name",
            "1–64 characters of letters, digits, '.', '_' or '-', beginning with a letter or digit",
        ));
    }
    Ok(())
}

/// A new password (`field`: where the request carries it).
fn check_password(password: &str, field: &str) -> Result<(), ApiError> {
    if password.chars().count() < 10 || password.len() > 256 {
        return Err(ApiError::invalid(field, "at least 10 characters and at most 256 bytes (UTF-8)"));
    }
    Ok(())
}

/// 256 random bits, hex.
pub fn new_token() -> String {
    let mut b = [0u8; 32];
    OsRng.fill_bytes(&mut b);
    b.iter().map(|x| format!("{x:02x}")).collect()
}

/// A name no account has, as the audit trail (which any viewer reads) shows it: a password
/// typed into the name field must not appear there. A short keyed hash (the key is this
/// process's, random) tells repeated attempts with one name apart from many names, without the
/// text and without a way to test guesses against it.
fn unknown_name(auth: &AuthState, name: &str) -> String {
    let mut h = Sha256::new();
    h.update(auth.name_key);
    h.update(name.as_bytes());
    let d = h.finalize();
    format!("unknown name #{}", d[..4].iter().map(|x| format!("{x:02x}")).collect::<String>())
}

fn token_hash(token: &str) -> String {
    Sha256::digest(token.as_bytes()).iter().map(|x| format!("{x:02x}")).collect()
}

fn cookie_token(headers: &HeaderMap) -> Option<String> {
    headers.get_all(header::COOKIE).iter().filter_map(|v| v.to_str().ok()).flat_map(|v| v.split(';')).find_map(|c| {
        let (k, v) = c.trim().split_once('=')?;
        (k == COOKIE).then(|| v.to_string())
    })
}

fn bearer_token(headers: &HeaderMap) -> Option<String> {
    let v = headers.get(header::AUTHORIZATION)?.to_str().ok()?;
    v.strip_prefix("Bearer ").map(|t| t.trim().to_string())
}

/// The request comes from the page's own origin (for cookie-authenticated writes and the
/// WebSocket upgrade). With neither Fetch-Metadata nor `Origin` it is not a browser request
/// made by another site, which always carries one of them.
pub fn same_origin(headers: &HeaderMap) -> bool {
    if let Some(site) = headers.get("sec-fetch-site").and_then(|v| v.to_str().ok()) {
        return site == "same-origin" || site == "none";
    }
    match (
        headers.get(header::ORIGIN).and_then(|v| v.to_str().ok()),
        headers.get(header::HOST).and_then(|v| v.to_str().ok()),
    ) {
        (Some(origin), Some(host)) => {
            origin.strip_prefix("http://").or_else(|| origin.strip_prefix("https://")).is_some_and(|o| o == host)
        }
        (Some(_), None) => false,
        (None, _) => true,
    }
}

/// Audits a request another site made with `user`'s session cookie: not the user's own doing
/// (kind `auth`, and rate-limited as refusals nobody is accountable for, so a page looping such
/// requests neither fills the user's record nor crowds the historian).
pub(crate) fn refused_cross_site(ctx: &ApiContext, user: &str, method: &str, path: &str) {
    let action = super::request_action(method, path);
    audit_unattributed(
        ctx,
        "auth",
        user,
        &action,
        "rejected: cross-site",
        format!("{action} from another site with {user}'s session refused (Origin / Sec-Fetch-Site)"),
    );
}

/// The user name behind a request's credentials, best effort (for the audit of rejections).
pub async fn user_name(ctx: &ApiContext, headers: &HeaderMap) -> Option<String> {
    let token = bearer_token(headers).or_else(|| cookie_token(headers))?;
    queries::session(&ctx.db, &token_hash(&token), super::now_ms()).await.ok().flatten().map(|(name, _, _)| name)
}

/// Looks the caller up; `None` when there is no (live) session.
pub async fn authenticate(ctx: &ApiContext, parts: &Parts) -> Result<Option<User>, ApiError> {
    let (token, via) = match (bearer_token(&parts.headers), cookie_token(&parts.headers)) {
        (Some(t), _) => (t, Via::Bearer),
        (None, Some(t)) => (t, Via::Cookie),
        (None, None) => return Ok(None),
    };
    let now = super::now_ms();
    let hash = token_hash(&token);
    let Some((name, role, expires_ms)) = queries::session(&ctx.db, &hash, now).await.map_err(ApiError::history)? else {
        return Ok(None);
    };
    let role = Role::parse(&role).unwrap_or(Role::Viewer);
    if via == Via::Cookie && !matches!(parts.method, Method::GET | Method::HEAD) && !same_origin(&parts.headers) {
        // The path as asked (the router nested under /api/v1 sees the rest of it).
        let path = parts.extensions.get::<axum::extract::OriginalUri>().map_or(parts.uri.path(), |u| u.0.path());
        refused_cross_site(ctx, &name, parts.method.as_str(), path);
        return Err(ApiError::new(
            StatusCode::FORBIDDEN,
            "csrf",
            "cross-site request refused (Origin / Sec-Fetch-Site)",
        )
        .audited());
    }
    Ok(Some(User { name, role, via, expires_ms, token_hash: hash }))
}

impl FromRequestParts<ApiContext> for User {
    type Rejection = ApiError;
    async fn from_request_parts(parts: &mut Parts, ctx: &ApiContext) -> Result<Self, ApiError> {
        authenticate(ctx, parts).await?.ok_or_else(ApiError::unauthorized)
    }
}

macro_rules! role_extractor {
    ($name:ident, $role:expr, $doc:literal) => {
        #[doc = $doc]
        #[derive(Debug, Clone)]
        pub struct $name(pub User);

        impl FromRequestParts<ApiContext> for $name {
            type Rejection = ApiError;
            async fn from_request_parts(parts: &mut Parts, ctx: &ApiContext) -> Result<Self, ApiError> {
                let user = User::from_request_parts(parts, ctx).await?;
                // Checked before the body is read: a viewer sending a bad body gets 403.
                user.require($role)?;
                Ok($name(user))
            }
        }
    };
}

role_extractor!(Operator, Role::Operator, "A user with at least the operator role.");
role_extractor!(Engineer, Role::Engineer, "A user with at least the engineer role.");
role_extractor!(Admin, Role::Admin, "A user with the admin role.");

/// A reader of the status-class routes (status, loops, alarms): a logged-in user, or nobody
/// when the kiosk setting allows anonymous status reads.
#[derive(Debug, Clone)]
pub struct Reader(pub Option<User>);

impl FromRequestParts<ApiContext> for Reader {
    type Rejection = ApiError;
    async fn from_request_parts(parts: &mut Parts, ctx: &ApiContext) -> Result<Self, ApiError> {
        match authenticate(ctx, parts).await? {
            Some(u) => Ok(Reader(Some(u))),
            None if ctx.cfg.server.allow_anonymous_status => Ok(Reader(None)),
            None => Err(ApiError::unauthorized()),
        }
    }
}

/// `POST /auth/login` body.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Login {
    /// User name.
    pub username: String,
    /// Password.
    pub password: String,
}

/// `POST /auth/login` answer.
#[derive(Debug, Serialize, Deserialize)]
pub struct LoginReply {
    /// Bearer token (also set as the session cookie).
    pub token: String,
    /// Role.
    pub role: Role,
    /// RFC 3339.
    pub expires_at: String,
    /// Seconds left by the server's clock: a client counts down from it on its own clock, so a
    /// client whose clock is off still warns at the right time.
    pub expires_in_s: f64,
}

/// Seconds from `now_ms` to `expires_ms` (never negative).
fn seconds_left(expires_ms: i64, now_ms: i64) -> f64 {
    (expires_ms - now_ms).max(0) as f64 / 1000.0
}

pub(crate) fn audit_as(ctx: &ApiContext, kind: &str, user: &str, action: &str, result: &str, message: String) {
    let e = EventRecord {
        id: 0,
        // Line time, like every other event.
        t_ms: ctx.runtime.snapshot.borrow().t_ms,
        kind: kind.into(),
        user: Some(user.to_string()),
        action: Some(action.to_string()),
        old: None,
        new: None,
        result: Some(result.to_string()),
        message,
    };
    send_audit(ctx, e);
}

/// An audit record from `api/` to the historian; one the channel cannot take is counted as
/// dropped (the request it records has been answered already).
pub(crate) fn send_audit(ctx: &ApiContext, e: EventRecord) {
    if ctx.history.try_send(Record::Event(e)).is_err() {
        ctx.db.health.count_dropped(1);
    }
}

/// A refused login's name as the trail shows it: an account's as it is (an attack on it is
/// worth seeing), any other as [`unknown_name`].
async fn shown_name(ctx: &ApiContext, name: &str) -> String {
    match queries::user(&ctx.db, name).await {
        Ok(Some(_)) => name.to_string(),
        _ => unknown_name(&ctx.auth, name),
    }
}

/// An accepted change, old → new, as an audit row of `kind` at line time now.
pub(crate) fn change_record(
    ctx: &ApiContext,
    kind: &str,
    user: &str,
    action: &str,
    old: String,
    new: String,
    message: String,
) -> EventRecord {
    EventRecord {
        id: 0,
        t_ms: ctx.runtime.snapshot.borrow().t_ms,
        kind: kind.into(),
        user: Some(user.to_string()),
        action: Some(action.to_string()),
        old: Some(old),
        new: Some(new),
        result: Some("ok".into()),
        message,
    }
}

/// An accepted change of the user list, old → new, in the audit trail (kind `auth`).
fn audit_change(ctx: &ApiContext, user: &str, action: &str, old: String, new: String, message: String) {
    send_audit(ctx, change_record(ctx, "auth", user, action, old, new, message));
}

fn audit(ctx: &ApiContext, user: &str, action: &str, result: &str, message: String) {
    audit_as(ctx, "auth", user, action, result, message)
}

/// An audit row (of `kind`) for a refusal of `user`'s request that its handler did not audit,
/// at most [`REFUSALS_PER_USER_PER_MIN`] a minute per user: the rest are counted, in `/metrics`
/// and in that user's next row written.
pub(crate) fn audit_refusal(ctx: &ApiContext, kind: &str, user: &str, action: &str, result: &str, message: String) {
    match ctx.auth.admit_refusal(user) {
        Some(0) => audit_as(ctx, kind, user, action, result, message),
        Some(n) => audit_as(
            ctx,
            kind,
            user,
            action,
            result,
            format!(
                "{message} ({n} more refusals of {user}'s requests before this one were counted, not logged one by one)"
            ),
        ),
        None => {
            ctx.metrics.audit_suppressed.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        }
    }
}

/// An audit row for a refusal nobody is accountable for (no session; a failed login), at most
/// [`UNATTRIBUTED_PER_MIN`] a minute: the rest are counted, in `/metrics` and in the next row
/// written, never lost without a trace.
pub(crate) fn audit_unattributed(
    ctx: &ApiContext,
    kind: &str,
    user: &str,
    action: &str,
    result: &str,
    message: String,
) {
    match ctx.auth.admit_unattributed() {
        Some(0) => audit_as(ctx, kind, user, action, result, message),
        Some(n) => audit_as(
            ctx,
            kind,
            user,
            action,
            result,
            format!("{message} ({n} more such refusals before this one were counted, not logged one by one)"),
        ),
        None => {
            ctx.metrics.audit_suppressed.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        }
    }
}

/// The refusal of a password check past [`VERIFY_QUEUE_PER_CLIENT`].
fn too_many_at_once() -> ApiError {
    ApiError::new(
        StatusCode::TOO_MANY_REQUESTS,
        "rate_limited",
        "too many password checks at once from this address; wait for them to finish",
    )
    .audited()
}

/// `POST /api/v1/auth/login`.
pub async fn login(
    State(ctx): State<ApiContext>,
    peer: Peer,
    headers: HeaderMap,
    body: super::ApiJson<Login>,
) -> Result<Response, ApiError> {
    let Login { username, password } = body.0;
    if username.len() > 64 || password.len() > 256 {
        // (Only a password too long can be an account's.)
        let shown =
            if username.len() <= 64 { shown_name(&ctx, &username).await } else { unknown_name(&ctx.auth, &username) };
        audit_unattributed(
            &ctx,
            "auth",
            &shown,
            "login",
            "rejected: too long",
            format!("login with an over-long name or password ({shown})"),
        );
        return Err(ApiError::new(StatusCode::UNAUTHORIZED, "unauthorized", "wrong user name or password").audited());
    }
    let Some(_ticket) = ctx.auth.enter_verify(peer.0) else {
        // No lookup of the name: a flood is what this refuses.
        let from = peer.0.map_or_else(|| "an unknown address".to_string(), |ip| ip.to_string());
        audit_unattributed(
            &ctx,
            "auth",
            "anonymous",
            "login",
            "rejected: too many at once",
            format!("a login from {from} refused: {VERIFY_QUEUE_PER_CLIENT} password checks from there under way"),
        );
        return Err(too_many_at_once());
    };
    let _permit = ctx.auth.verify.acquire().await.map_err(ApiError::internal)?;
    if !ctx.auth.try_attempt(&username, peer.0, ctx.cfg.server.login_failures_per_minute as usize) {
        let shown = shown_name(&ctx, &username).await;
        audit_unattributed(
            &ctx,
            "auth",
            &shown,
            "login",
            "rejected: rate limited",
            format!("login for {shown} throttled"),
        );
        return Err(ApiError::new(
            StatusCode::TOO_MANY_REQUESTS,
            "rate_limited",
            "too many failed logins; wait a minute",
        )
        .audited());
    }
    let row = queries::user(&ctx.db, &username).await.map_err(ApiError::history)?;
    // Verify even for unknown users, so timing does not tell which names exist.
    let phc = row.as_ref().map(|r| r.hash.clone()).unwrap_or_else(|| ctx.dummy_hash.clone());
    let pw = password.clone();
    let ok = tokio::task::spawn_blocking(move || verify_password(&pw, &phc)).await.unwrap_or(false);
    let exists = row.is_some();
    let Some(row) = row.filter(|_| ok) else {
        if exists {
            // An account that exists: each attempt on it is in the trail (argon2 bounds the rate).
            let message = format!("failed login for {username}");
            audit(&ctx, &username, "login", "rejected: bad credentials", message);
        } else {
            let shown = unknown_name(&ctx.auth, &username);
            let message = format!("failed login for {shown}");
            audit_unattributed(&ctx, "auth", &shown, "login", "rejected: bad credentials", message);
        }
        return Err(ApiError::new(StatusCode::UNAUTHORIZED, "unauthorized", "wrong user name or password").audited());
    };
    ctx.auth.succeeded(&username, peer.0);
    let token = new_token();
    let now = super::now_ms();
    let expires_ms = now + (ctx.cfg.server.session_hours * 3_600_000.0) as i64;
    let stored = queries::put_session(&ctx.db, &token_hash(&token), &row.name, &row.hash, expires_ms, now)
        .await
        .map_err(ApiError::history)?;
    if !stored {
        // The account changed (a reset, a new role, deleted) while the password was checked:
        // what was verified is no longer this account's, so no session comes of it.
        audit(&ctx, &username, "login", "rejected: account changed", format!("login for {username} refused"));
        return Err(ApiError::new(StatusCode::UNAUTHORIZED, "unauthorized", "wrong user name or password").audited());
    }
    ctx.auth.remember(&row.name, peer.0);
    audit(&ctx, &row.name, "login", "ok", format!("{} logged in ({})", row.name, row.role));
    // The browser's session this login replaces (its cookie is overwritten by this one) ends
    // now, rather than staying good until its expiry for whoever copied its cookie.
    if let Some(old) = cookie_token(&headers) {
        match queries::delete_session(&ctx.db, &token_hash(&old)).await {
            Ok(()) => ctx.auth.sessions_ended(),
            Err(e) => eprintln!("login: the session it replaces could not be ended (it expires as set): {e}"),
        }
    }
    let role = Role::parse(&row.role).unwrap_or(Role::Viewer);
    let max_age = (ctx.cfg.server.session_hours * 3600.0) as i64;
    // Behind a TLS proxy (it says so in `X-Forwarded-Proto`) the cookie is sent over HTTPS only.
    let https = headers
        .get("x-forwarded-proto")
        .and_then(|v| v.to_str().ok())
        .is_some_and(|p| p.trim().eq_ignore_ascii_case("https"));
    let secure = if https { "; Secure" } else { "" };
    let cookie = format!("{COOKIE}={token}; HttpOnly; SameSite=Strict; Path=/; Max-Age={max_age}{secure}");
    let reply =
        LoginReply { token, role, expires_at: super::rfc3339(expires_ms), expires_in_s: seconds_left(expires_ms, now) };
    let mut resp = Json(reply).into_response();
    if let Ok(v) = HeaderValue::from_str(&cookie) {
        resp.headers_mut().insert(header::SET_COOKIE, v);
    }
    Ok(resp)
}

/// `POST /api/v1/auth/logout`.
pub async fn logout(State(ctx): State<ApiContext>, user: User, headers: HeaderMap) -> Result<Response, ApiError> {
    if let Some(t) = bearer_token(&headers).or_else(|| cookie_token(&headers)) {
        queries::delete_session(&ctx.db, &token_hash(&t)).await.map_err(ApiError::history)?;
        ctx.auth.sessions_ended();
    }
    audit(&ctx, &user.name, "logout", "ok", format!("{} logged out", user.name));
    let mut resp = StatusCode::NO_CONTENT.into_response();
    resp.headers_mut().insert(
        header::SET_COOKIE,
        HeaderValue::from_static("filmline_session=; HttpOnly; SameSite=Strict; Path=/; Max-Age=0"),
    );
    Ok(resp)
}

/// `GET /api/v1/auth/me` answer.
#[derive(Debug, Serialize)]
pub struct Me {
    /// Name.
    pub username: String,
    /// Role.
    pub role: Role,
    /// RFC 3339.
    pub expires_at: String,
    /// Seconds left by the server's clock (see [`LoginReply::expires_in_s`]).
    pub expires_in_s: f64,
}

/// `GET /api/v1/auth/me`.
pub async fn me(user: User) -> Json<Me> {
    Json(Me {
        username: user.name,
        role: user.role,
        expires_at: super::rfc3339(user.expires_ms),
        expires_in_s: seconds_left(user.expires_ms, super::now_ms()),
    })
}

/// `POST /api/v1/users` body.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NewUser {
    /// Name.
    pub name: String,
    /// Role.
    pub role: String,
    /// Password.
    pub password: String,
}

/// `POST /api/v1/users` (admin): creates or replaces a user.
pub async fn add_user(
    State(ctx): State<ApiContext>,
    Admin(user): Admin,
    body: super::ApiJson<NewUser>,
) -> Result<Response, ApiError> {
    let NewUser { name, role, password } = body.0;
    let Some(r) = Role::parse(&role) else {
        // The request's own words, cut and escaped (the stored text's one-line rule).
        let (shown, role) = (crate::history::quote(&name, 64), crate::history::quote(&role, 16));
        audit(
            &ctx,
            &user.name,
            "user.add",
            "rejected: bad role",
            format!("{} tried to add {shown} as {role}", user.name),
        );
        return Err(ApiError::invalid("role", "one of viewer, operator, engineer, admin").audited());
    };
    let before = queries::user(&ctx.db, &name).await.map_err(ApiError::history)?.map(|u| u.role);
    check_user(&name, &password, before.is_some())?;
    let hash = tokio::task::spawn_blocking(move || hash_password(&password))
        .await
        .map_err(ApiError::internal)?
        .map_err(ApiError::internal)?;
    if !queries::put_user(&ctx.db, &name, r.as_str(), &hash, super::now_ms()).await.map_err(ApiError::history)? {
        audit(
            &ctx,
            &user.name,
            "user.add",
            "rejected: last admin",
            format!("{} tried to make {name}, the last admin, {}", user.name, r.as_str()),
        );
        return Err(last_admin("role", &name).audited());
    }
    if before.is_some() {
        ctx.auth.sessions_ended();
        ctx.auth.forget_known(&name);
    }
    // Old → new in the audit trail: a replaced user's role before, and that its password and
    // sessions went with it.
    let (old, message) = match &before {
        Some(was) => (
            was.clone(),
            format!("{} replaced {name}: role {was} → {}, a new password, sessions ended", user.name, r.as_str()),
        ),
        None => ("none".to_string(), format!("{} added {name} as {}", user.name, r.as_str())),
    };
    audit_change(&ctx, &user.name, "user.add", old, r.as_str().to_string(), message);
    Ok((StatusCode::CREATED, Json(serde_json::json!({"name": name, "role": r}))).into_response())
}

fn last_admin(field: &str, name: &str) -> ApiError {
    ApiError::new(StatusCode::CONFLICT, "last_admin", format!("{name} is the last admin; make another admin first"))
        .with_field(field)
}

/// One user in `GET /api/v1/users`.
#[derive(Debug, Serialize)]
pub struct UserDto {
    /// Name.
    pub name: String,
    /// Role.
    pub role: String,
    /// RFC 3339.
    pub created: String,
    /// Live sessions.
    pub sessions: i64,
}

/// `GET /api/v1/users` (admin): every user with their role and live sessions.
pub async fn list_users(State(ctx): State<ApiContext>, _admin: Admin) -> Result<Json<Vec<UserDto>>, ApiError> {
    let users = queries::users(&ctx.db, super::now_ms()).await.map_err(ApiError::history)?;
    Ok(Json(
        users
            .into_iter()
            .map(|u| UserDto {
                name: u.name,
                role: u.role,
                created: super::rfc3339(u.created_ms),
                sessions: u.sessions,
            })
            .collect(),
    ))
}

/// `DELETE /api/v1/users/{name}` (admin): removes a user and ends their sessions. Not oneself,
/// not the last admin.
pub async fn delete_user(
    State(ctx): State<ApiContext>,
    Admin(user): Admin,
    axum::extract::Path(name): axum::extract::Path<String>,
) -> Result<Response, ApiError> {
    // The path's own words (in the error's message too), cut and escaped: the stored text's
    // one-line rule.
    let shown = crate::history::quote(&name, 64).into_owned();
    let refuse = |result: &str, e: ApiError| {
        let why = crate::history::quote(&e.message, 200);
        audit(&ctx, &user.name, "user.delete", result, format!("{} tried to delete {shown}: {why}", user.name));
        Err(e.audited())
    };
    if name == user.name {
        return refuse(
            "rejected: self",
            ApiError::new(StatusCode::CONFLICT, "self", "you cannot delete your own account").with_field("name"),
        );
    }
    // The role it had, for the audit trail's old → new.
    let was = queries::user(&ctx.db, &name).await.map_err(ApiError::history)?.map(|u| u.role);
    match queries::delete_user(&ctx.db, &name).await.map_err(ApiError::history)? {
        queries::Deleted::Yes => {
            ctx.auth.sessions_ended();
            ctx.auth.forget_known(&name);
            let was = was.unwrap_or_else(|| "unknown".into());
            let message = format!("{} deleted {name} ({was})", user.name);
            audit_change(&ctx, &user.name, "user.delete", was, "deleted".into(), message);
            Ok(StatusCode::NO_CONTENT.into_response())
        }
        queries::Deleted::NotFound => {
            refuse("rejected: unknown", ApiError::not_found("name", format!("no user `{name}`")))
        }
        queries::Deleted::LastAdmin => refuse("rejected: last admin", last_admin("name", &name)),
    }
}

/// `PUT /api/v1/auth/password` body.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NewPassword {
    /// The password now.
    pub current: String,
    /// The new one.
    pub new: String,
}

/// `PUT /api/v1/auth/password` (any user): changes one's own password, given the current one
/// (throttled like a login). Every other session of the user ends; this one goes on.
pub async fn change_password(
    State(ctx): State<ApiContext>,
    peer: Peer,
    user: User,
    body: super::ApiJson<NewPassword>,
) -> Result<Response, ApiError> {
    let NewPassword { current, new } = body.0;
    if current.len() > 256 {
        return Err(ApiError::invalid("current", "wrong password"));
    }
    // The password only: the name is the account's (older rules may have allowed it).
    check_password(&new, "new")?;
    if new == current {
        return Err(ApiError::invalid("new", "the new password must differ from the current one"));
    }
    let Some(_ticket) = ctx.auth.enter_verify(peer.0) else {
        let message = format!("password change for {} refused: too many checks at once", user.name);
        audit(&ctx, &user.name, "password", "rejected: too many at once", message);
        return Err(too_many_at_once());
    };
    let _permit = ctx.auth.verify.acquire().await.map_err(ApiError::internal)?;
    if !ctx.auth.try_attempt(&user.name, peer.0, ctx.cfg.server.login_failures_per_minute as usize) {
        audit(
            &ctx,
            &user.name,
            "password",
            "rejected: rate limited",
            format!("password change for {} throttled", user.name),
        );
        return Err(ApiError::new(
            StatusCode::TOO_MANY_REQUESTS,
            "rate_limited",
            "too many wrong passwords; wait a minute",
        )
        .audited());
    }
    let phc = queries::user(&ctx.db, &user.name).await.map_err(ApiError::history)?.map(|r| r.hash);
    let ok = match phc.clone() {
        Some(phc) => tokio::task::spawn_blocking(move || verify_password(&current, &phc)).await.unwrap_or(false),
        None => false,
    };
    let (true, Some(old)) = (ok, phc) else {
        audit(
            &ctx,
            &user.name,
            "password",
            "rejected: wrong password",
            format!("{}: wrong current password", user.name),
        );
        return Err(ApiError::invalid("current", "wrong password").audited());
    };
    ctx.auth.succeeded(&user.name, peer.0);
    let hash = tokio::task::spawn_blocking(move || hash_password(&new))
        .await
        .map_err(ApiError::internal)?
        .map_err(ApiError::internal)?;
    // Only over the hash just checked and while this session lives: an admin's reset in the
    // meantime wins.
    if !queries::set_password(&ctx.db, &user.name, &old, &hash, &user.token_hash).await.map_err(ApiError::history)? {
        audit(
            &ctx,
            &user.name,
            "password",
            "rejected: changed meanwhile",
            format!("{}: account changed meanwhile", user.name),
        );
        return Err(ApiError::new(
            StatusCode::CONFLICT,
            "changed",
            "the account was changed meanwhile (a reset, or this session ended); log in again",
        )
        .with_field("current")
        .audited());
    }
    ctx.auth.sessions_ended();
    // The addresses that knew the old password are not known for the new one; this one is.
    ctx.auth.forget_known(&user.name);
    ctx.auth.remember(&user.name, peer.0);
    audit(&ctx, &user.name, "password", "ok", format!("{} changed their password (other sessions ended)", user.name));
    Ok(StatusCode::NO_CONTENT.into_response())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    #[test]
    fn unattributed_rows_are_rate_limited_and_the_rest_counted_in_the_next() {
        let a = AuthState::default();
        let t0 = Instant::now();
        for _ in 0..UNATTRIBUTED_PER_MIN {
            assert_eq!(a.admit_unattributed_at(t0), Some(0));
        }
        for k in 0..5 {
            assert_eq!(a.admit_unattributed_at(t0 + Duration::from_secs(k * 10)), None);
        }
        // The next minute: the first row says how many were not written.
        assert_eq!(a.admit_unattributed_at(t0 + Duration::from_secs(61)), Some(5));
        assert_eq!(a.admit_unattributed_at(t0 + Duration::from_secs(62)), Some(0));
    }

    #[test]
    fn the_login_throttle_counts_failures_of_a_bounded_number_of_names() {
        let a = AuthState::default();
        let here = Some(std::net::IpAddr::from([10, 0, 0, 1]));
        for _ in 0..5 {
            assert!(a.try_attempt("admin", here, 5));
        }
        assert!(!a.try_attempt("admin", here, 5), "five attempts in a minute, none succeeded");
        a.succeeded("admin", here);
        assert!(a.try_attempt("admin", here, 5));
        // Under attack, and made-up names besides: the name under attack keeps its attempts
        // (each name takes two keys: from this client, and from any).
        for _ in 0..4 {
            assert!(a.try_attempt("admin", here, 5));
        }
        for k in 0..THROTTLE_NAMES_MAX / 2 - 1 {
            assert!(a.try_attempt(&format!("made-up-{k}"), here, 5));
        }
        assert!(!a.try_attempt("admin", here, 5), "the name under attack is still throttled");
        // More names than the table holds (more than argon2 lets through in the minute the
        // attempts count): it stays bounded and a new name is never refused for it, the oldest
        // giving way.
        for k in 0..20 {
            assert!(a.try_attempt(&format!("more-{k}"), here, 5));
        }
        assert!(a.attempts.lock().unwrap().len() <= THROTTLE_NAMES_MAX);
        assert!(a.try_attempt("someone-new", here, 5));
    }

    /// Guessing a name from many addresses hits the limit from all of them, but not at an
    /// address the name has logged in from: there only that address's own failures count.
    #[test]
    fn the_limit_from_all_addresses_spares_an_address_the_name_logged_in_from() {
        let a = AuthState::default();
        let at = |k: u8| Some(std::net::IpAddr::from([10, 0, 1, k]));
        a.remember("admin", at(1));
        for k in 0..10 {
            assert!(a.try_attempt("admin", at(100 + k), 1), "one from each of ten addresses");
        }
        assert!(!a.try_attempt("admin", at(200), 1), "the eleventh address: the limit from all");
        assert!(!a.try_attempt("admin", None, 1), "an unknown address too");
        assert!(a.try_attempt("admin", at(1), 1), "the owner's own address is not locked out");
        assert!(!a.try_attempt("admin", at(1), 1), "but its own failures still count");
        // Known per name: another name from that address is not spared.
        a.remember("otto", at(2));
        for k in 0..10 {
            assert!(a.try_attempt("vera", at(100 + k), 1));
        }
        assert!(!a.try_attempt("vera", at(2), 1), "known for otto, not for vera");
        // One account logging in from many addresses crowds out only its own oldest.
        for k in 0..KNOWN_PER_NAME as u8 + 5 {
            a.remember("otto", at(50 + k));
        }
        let known = a.known.lock().unwrap().clone();
        assert_eq!(known.keys().filter(|(n, _)| n == "otto").count(), KNOWN_PER_NAME);
        assert!(known.contains_key(&("admin".to_string(), at(1).unwrap())), "the admin's address stays");
        // A replaced password (or a deleted user) forgets the name's addresses.
        a.forget_known("admin");
        assert!(!a.known.lock().unwrap().keys().any(|(n, _)| n == "admin"), "no longer spared");
        assert!(a.known.lock().unwrap().keys().any(|(n, _)| n == "otto"), "others' stay");
    }

    /// An IPv6 client is counted by its /64 (a host can rotate through it); a v4-mapped one as
    /// its IPv4 address.
    #[test]
    fn a_client_is_counted_by_its_address_or_its_ipv6_prefix() {
        let v6 = |s: &str| client_key(s.parse().unwrap());
        assert_eq!(v6("2001:db8:1:2:aaaa::1"), v6("2001:db8:1:2:bbbb::2"));
        assert_ne!(v6("2001:db8:1:2::1"), v6("2001:db8:1:3::1"));
        assert_eq!(v6("::ffff:10.0.0.1"), v6("10.0.0.1"));
        assert_ne!(v6("10.0.0.1"), v6("10.0.0.2"));
    }

    /// Failures from one client throttle that client only; the owner logs in from another.
    /// Spread over many clients a name is throttled at ten times one client's limit.
    #[test]
    fn the_login_throttle_is_per_client_with_a_cap_over_all_clients() {
        let a = AuthState::default();
        let client = |k: u8| Some(std::net::IpAddr::from([10, 0, 0, k]));
        for _ in 0..5 {
            assert!(a.try_attempt("admin", client(1), 5));
        }
        assert!(!a.try_attempt("admin", client(1), 5));
        assert!(a.try_attempt("admin", client(2), 5), "the account's owner elsewhere is locked out");
        for k in 3..=10 {
            for _ in 0..5 {
                assert!(a.try_attempt("admin", client(k), 5));
            }
        }
        // 5 + 1 + 8 · 5 = 46 so far; four more from anywhere, then none.
        for k in 11..=14 {
            assert!(a.try_attempt("admin", client(k), 5));
        }
        assert!(!a.try_attempt("admin", client(15), 5), "fifty failures in the minute from anywhere");
        assert!(a.try_attempt("otto", client(1), 5), "another name is not throttled by it");
    }

    #[test]
    fn a_client_has_a_few_places_in_the_verification_queue_given_back_when_done() {
        let a = AuthState::default();
        let client = |k: u8| Some(std::net::IpAddr::from([10, 0, 0, k]));
        let held: Vec<_> = (0..VERIFY_QUEUE_PER_CLIENT).map(|_| a.enter_verify(client(1)).expect("a place")).collect();
        assert!(a.enter_verify(client(1)).is_none(), "one more than the client's share");
        let other = a.enter_verify(client(2)).expect("another client is not held up by it");
        let unknown = a.enter_verify(None).expect("nor is a request without an address");
        drop(held);
        assert!(a.enter_verify(client(1)).is_some(), "given back");
        drop((other, unknown));
        assert_eq!(a.verifying.keys(), 0, "clients with nothing under way are forgotten");
    }

    #[test]
    fn a_users_refusals_are_audited_up_to_a_rate_then_counted() {
        let a = AuthState::default();
        let t0 = Instant::now();
        for k in 0..REFUSALS_PER_USER_PER_MIN {
            assert_eq!(a.admit_refusal_at("vera", t0 + Duration::from_millis(u64::from(k))), Some(0));
        }
        assert_eq!(a.admit_refusal_at("vera", t0 + Duration::from_secs(1)), None);
        assert_eq!(a.admit_refusal_at("vera", t0 + Duration::from_secs(2)), None);
        assert_eq!(a.admit_refusal_at("otto", t0 + Duration::from_secs(2)), Some(0), "another user's are their own");
        // The next minute: written again, saying how many were not.
        assert_eq!(a.admit_refusal_at("vera", t0 + Duration::from_secs(61)), Some(2));
        assert_eq!(a.admit_refusal_at("vera", t0 + Duration::from_secs(62)), Some(0));
        // A user quiet for a minute, with nothing left to say, is forgotten.
        a.admit_refusal_at("vera", t0 + Duration::from_secs(200));
        assert_eq!(a.refusals.lock().unwrap().len(), 1, "otto's minute is long over");
    }
}
