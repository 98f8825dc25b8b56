//! The HMI server over HTTP: spawned on port 0 with a temporary database at high speed-up, as
//! a script or a browser would use it.

use filmline::app::Application;
use filmline::config::Config;
use reqwest::StatusCode;
use serde_json::{Value, json};
use std::path::PathBuf;
use std::time::Duration;

pub const ADMIN_PW: &str = "admin-password-1";
/// How long a test waits for a state the line reaches in seconds of real time at its speed-up
/// (generous: the suite shares two cores with a browser).
pub const LONG_WAIT: Duration = Duration::from_secs(200);

pub struct TestApp {
    pub app: Option<Application>,
    pub base: String,
    pub client: reqwest::Client,
    pub dir: PathBuf,
    pub token: String,
}

pub fn temp_dir(tag: &str) -> PathBuf {
    use std::sync::atomic::{AtomicU32, Ordering};
    static N: AtomicU32 = AtomicU32::new(0);
    let d = std::env::temp_dir().join(format!(
        "filmline-{tag}-{}-{}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    ));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

pub fn test_config(dir: &std::path::Path, speedup: f64) -> Config {
    let mut c = Config::shipped().unwrap();
    c.server.bind = "127.0.0.1:0".into();
    c.server.db = dir.join("filmline.db").to_string_lossy().into_owned();
    c.server.speedup = speedup;
    c
}

pub async fn spawn_app_with(cfg: Config, dir: PathBuf) -> TestApp {
    let app = Application::build_with(cfg, Some(ADMIN_PW.into())).await.unwrap();
    let base = format!("http://{}", app.addr());
    let client = reqwest::Client::builder().cookie_store(true).build().unwrap();
    let mut t = TestApp { app: Some(app), base, client, dir, token: String::new() };
    t.token = t.login("admin", ADMIN_PW).await;
    t
}

pub async fn spawn_app(speedup: f64) -> TestApp {
    let dir = temp_dir("api");
    spawn_app_with(test_config(&dir, speedup), dir).await
}

impl TestApp {
    /// Another connection to the database file, holding its write lock (as a backup tool or a
    /// stuck reader might) until the caller rolls back or drops it.
    pub async fn lock_database(&self) -> sqlx::SqliteConnection {
        use sqlx::Connection;
        let path = PathBuf::from(test_config(&self.dir, 1.0).server.db);
        let mut c = sqlx::SqliteConnection::connect_with(&sqlx::sqlite::SqliteConnectOptions::new().filename(&path))
            .await
            .unwrap();
        sqlx::query("BEGIN EXCLUSIVE").execute(&mut c).await.unwrap();
        c
    }

    pub fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }
    /// A login as a script makes it (no cookies: another login through the browser-like
    /// `client` would end the session its cookie holds).
    pub async fn login(&self, user: &str, pw: &str) -> String {
        let r = reqwest::Client::new()
            .post(self.url("/api/v1/auth/login"))
            .json(&json!({"username": user, "password": pw}))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), StatusCode::OK, "login {user}");
        r.json::<Value>().await.unwrap()["token"].as_str().unwrap().to_string()
    }
    /// A request with a bearer token (no cookies: a fresh client).
    pub async fn call(
        &self,
        token: &str,
        method: reqwest::Method,
        path: &str,
        body: Option<Value>,
    ) -> (StatusCode, Value) {
        let c = reqwest::Client::new();
        let mut rb = c.request(method, self.url(path)).bearer_auth(token);
        if let Some(b) = body {
            rb = rb.json(&b);
        }
        let r = rb.send().await.unwrap();
        let status = r.status();
        let text = r.text().await.unwrap();
        (status, serde_json::from_str(&text).unwrap_or(Value::String(text)))
    }
    pub async fn get(&self, path: &str) -> Value {
        let (s, v) = self.call(&self.token, reqwest::Method::GET, path, None).await;
        assert_eq!(s, StatusCode::OK, "{path}: {v}");
        v
    }
    pub async fn put(&self, path: &str, body: Value) -> (StatusCode, Value) {
        self.call(&self.token, reqwest::Method::PUT, path, Some(body)).await
    }
    pub async fn status(&self) -> Value {
        self.get("/api/v1/status").await
    }
    /// Waits until line time has advanced by `line_s` seconds.
    pub async fn wait_line(&self, line_s: f64) {
        let t0 = self.status().await["t_ms"].as_i64().unwrap();
        for _ in 0..20_000 {
            if self.status().await["t_ms"].as_i64().unwrap() >= t0 + (line_s * 1000.0) as i64 {
                return;
            }
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
        panic!("line time did not advance");
    }
    pub async fn add_user(&self, name: &str, role: &str) -> String {
        let pw = format!("{name}-password-1");
        let (s, v) = self
            .call(
                &self.token,
                reqwest::Method::POST,
                "/api/v1/users",
                Some(json!({"name": name, "role": role, "password": pw})),
            )
            .await;
        assert_eq!(s, StatusCode::CREATED, "{v}");
        self.login(name, &pw).await
    }
    /// The status once it matches `pred`, polled every 10 ms for at most `within`.
    pub async fn status_until(&self, what: &str, within: Duration, pred: impl Fn(&Value) -> bool) -> Value {
        let t0 = std::time::Instant::now();
        loop {
            let s = self.status().await;
            if pred(&s) {
                return s;
            }
            assert!(t0.elapsed() < within, "{what}: not within {within:?}");
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    }
    /// Waits until the historian holds a control sample at or after `t_ms` (line time): it
    /// stores in the order records are sent, and a tick's record is sent before its status, so
    /// everything up to the status of `t_ms` is then stored too.
    pub async fn stored_through(&self, t_ms: i64) {
        let from = urlencode(&filmline::api::rfc3339(t_ms));
        let t0 = std::time::Instant::now();
        loop {
            let h = self.get(&format!("/api/v1/history?tags=inner.mode&max_points=10000&from={from}")).await;
            if h["tags"]["inner.mode"]["points"].as_array().is_some_and(|p| !p.is_empty()) {
                return;
            }
            assert!(t0.elapsed() < LONG_WAIT, "the historian did not store the samples up to {t_ms} ms");
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }
    /// [`TestApp::stored_through`] the line time the status shows now.
    pub async fn stored_now(&self) {
        let now = self.status().await["t_ms"].as_i64().unwrap();
        self.stored_through(now).await;
    }
    /// Events of `kind` once one matches `pred` (the writer stores them asynchronously).
    pub async fn event_where(&self, kind: &str, pred: impl Fn(&Value) -> bool) -> Value {
        let mut last = Value::Null;
        for _ in 0..500 {
            let ev = self.get(&format!("/api/v1/events?kind={kind}&limit=10000")).await;
            if let Some(e) = ev.as_array().unwrap().iter().find(|e| pred(e)) {
                return e.clone();
            }
            last = ev;
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
        panic!("no matching {kind} event in {last:#}");
    }
    pub async fn stop(mut self) -> PathBuf {
        if let Some(app) = self.app.take() {
            app.stop().await;
        }
        self.dir.clone()
    }
}

fn assert_error(status: StatusCode, v: &Value, want_status: StatusCode, field: &str) {
    assert_eq!(status, want_status, "{v}");
    assert!(v["error"]["code"].is_string() && v["error"]["message"].is_string(), "{v}");
    assert_eq!(v["error"]["field"], field, "{v}");
}

/// A user's refused requests that no handler audits (here a viewer's writes: 403) are audited
/// up to a rate per user; the rest are counted, and the next row says how many.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_users_refusals_are_audited_up_to_a_rate() {
    let t = spawn_app(10.0).await;
    let vera = t.add_user("vera", "viewer").await;
    let limit = filmline::api::auth::REFUSALS_PER_USER_PER_MIN as usize;
    for _ in 0..limit + 15 {
        let (s, _) =
            t.call(&vera, reqwest::Method::PUT, "/api/v1/loops/inner/mode", Some(json!({"mode": "AUTO"}))).await;
        assert_eq!(s, StatusCode::FORBIDDEN);
    }
    // Another user's are their own.
    let otto = t.add_user("otto", "operator").await;
    assert_eq!(
        t.call(&otto, reqwest::Method::PUT, "/api/v1/sim/disturbances", Some(json!({}))).await.0,
        StatusCode::FORBIDDEN
    );
    t.event_where("operator", |e| e["user"] == "otto" && e["result"] == "rejected: 403").await;
    let rows = t.get("/api/v1/events?kind=operator&limit=10000").await;
    let vera_rows = rows.as_array().unwrap().iter().filter(|e| e["user"] == "vera").count();
    assert_eq!(vera_rows, limit, "{vera_rows} rows for {} refusals", limit + 15);
    let m = reqwest::get(t.url("/metrics")).await.unwrap().text().await.unwrap();
    assert!(m.lines().any(|l| l == "filmline_audit_suppressed_total 15"), "{m}");
    t.stop().await;
}

/// The security trail (logins and their addresses, refusals, user changes, refused requests on
/// the users) is the admin's: another role asking for `auth` events is refused, naming `kind`,
/// and its listing of every kind leaves them out, every other event in it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn only_an_admin_reads_the_auth_events() {
    use reqwest::Method as M;
    let t = spawn_app(10.0).await;
    let viewer = t.add_user("vic", "viewer").await;
    let engineer = t.add_user("eng", "engineer").await;
    t.event_where("auth", |e| e["action"] == "login" && e["user"] == "eng").await;
    // A refused request on the user list is the admin's trail too: its path names an account.
    let (st, v) = t.call(&engineer, M::DELETE, "/api/v1/users/admin", None).await;
    assert_eq!(st, StatusCode::FORBIDDEN, "{v}");
    let refused = t.event_where("auth", |e| e["action"] == "DELETE /api/v1/users/admin").await;
    assert_eq!((refused["user"].as_str(), refused["result"].as_str()), (Some("eng"), Some("rejected: 403")));
    // Other refusals of theirs stay operator events.
    let (st, _) = t.call(&viewer, M::PUT, "/api/v1/loops/inner/mode", Some(json!({"mode": "AUTO"}))).await;
    assert_eq!(st, StatusCode::FORBIDDEN);
    t.event_where("operator", |e| e["user"] == "vic" && e["action"] == "PUT /api/v1/loops/inner/mode").await;
    let all = t.get("/api/v1/events").await;
    let all = all.as_array().unwrap();
    let ids = |v: &[Value], auth: bool| -> Vec<i64> {
        v.iter().filter(|e| (e["kind"] == "auth") == auth).map(|e| e["id"].as_i64().unwrap()).collect()
    };
    assert!(!ids(all, true).is_empty() && !ids(all, false).is_empty(), "{all:#?}");
    for token in [&viewer, &engineer] {
        for kinds in ["auth", "system,auth"] {
            let (st, v) = t.call(token, M::GET, &format!("/api/v1/events?kind={kinds}"), None).await;
            assert_error(st, &v, StatusCode::FORBIDDEN, "kind");
        }
        let (st, v) = t.call(token, M::GET, "/api/v1/events", None).await;
        assert_eq!(st, StatusCode::OK, "{v}");
        let listed = v.as_array().unwrap();
        assert!(ids(listed, true).is_empty(), "{listed:#?}");
        let seen = ids(listed, false);
        assert!(ids(all, false).iter().all(|id| seen.contains(id)), "{listed:#?}");
        let (st, v) = t.call(token, M::GET, "/api/v1/events?kind=system", None).await;
        assert_eq!(st, StatusCode::OK, "{v}");
        assert!(!v.as_array().unwrap().is_empty());
        // Nor whether an auth event has an id, and when: as a cursor it is no event.
        let auth_id = ids(all, true)[0];
        let (st, v) = t.call(token, M::GET, &format!("/api/v1/events?after={auth_id}"), None).await;
        assert_error(st, &v, StatusCode::BAD_REQUEST, "after");
        assert_eq!(v["error"]["message"], format!("no event has id {auth_id}"));
        let other_id = ids(all, false)[0];
        let (st, v) = t.call(token, M::GET, &format!("/api/v1/events?after={other_id}"), None).await;
        assert_eq!(st, StatusCode::OK, "{v}");
        // Nor the report's count of them.
        let (st, v) = t.call(token, M::GET, "/api/v1/report", None).await;
        assert_eq!(st, StatusCode::OK, "{v}");
        let kinds = v["events"]["by_kind"].as_object().unwrap();
        assert!(!kinds.contains_key("auth") && kinds.contains_key("system"), "{kinds:?}");
    }
    let report = t.get("/api/v1/report").await;
    assert!(report["events"]["by_kind"]["auth"].as_u64().is_some_and(|n| n > 0), "{report}");
    let auth_id = ids(all, true)[0];
    assert!(t.get(&format!("/api/v1/events?after={auth_id}")).await.is_array(), "the admin pages from it");
    t.stop().await;
}

/// Refusals nobody is accountable for are audited up to a rate (a flood of them cannot grow the
/// trail without bound), the rest counted in `/metrics`; a refusal a handler audited itself is
/// in the trail once.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn anonymous_refusals_are_audited_up_to_a_rate_and_each_refusal_once() {
    use reqwest::Method as M;
    let t = spawn_app(10.0).await;
    let c = reqwest::Client::new();
    // A password typed into the name field: the trail (an admin's to read) never shows it,
    // but a short hash of it, the same for the same name.
    // The sixth is throttled: not shown either.
    for k in 0..6 {
        let body = json!({"username": "S3cretPass!", "password": "x"});
        let r = c.post(t.url("/api/v1/auth/login")).json(&body).send().await.unwrap();
        let expected = if k < 5 { StatusCode::UNAUTHORIZED } else { StatusCode::TOO_MANY_REQUESTS };
        assert_eq!(r.status(), expected);
    }
    for _ in 0..94 {
        let r = c.put(t.url("/api/v1/loops/inner/mode")).json(&json!({"mode": "AUTO"})).send().await.unwrap();
        assert_eq!(r.status(), StatusCode::UNAUTHORIZED);
    }
    let long = "x".repeat(100);
    let r = c.post(t.url("/api/v1/auth/login")).json(&json!({"username": long, "password": "p"})).send().await.unwrap();
    assert_eq!(r.status(), StatusCode::UNAUTHORIZED);

    // An admin's refused request, audited by its handler: one row, not two.
    let (s, v) = t
        .call(
            &t.token,
            M::POST,
            "/api/v1/users",
            Some(json!({"name": "kim", "role": "king", "password": "kim-password-1"})),
        )
        .await;
    assert_error(s, &v, StatusCode::BAD_REQUEST, "role");
    t.event_where("auth", |e| e["action"] == "user.add" && e["result"] == "rejected: bad role").await;
    tokio::time::sleep(Duration::from_millis(300)).await;
    let ev = t.get("/api/v1/events?limit=10000").await;
    let ev = ev.as_array().unwrap();
    let unattributed =
        |e: &&Value| e["user"] == "anonymous" || e["user"].as_str().is_some_and(|u| u.starts_with("unknown name #"));
    let anonymous = ev.iter().filter(unattributed).count();
    assert_eq!(anonymous, filmline::api::auth::UNATTRIBUTED_PER_MIN as usize, "rows for 100 anonymous refusals");
    let text = serde_json::to_string(&ev).unwrap();
    assert!(!text.contains("S3cretPass!") && !text.contains(&long), "a name no account has is in the trail");
    let refused_login = |e: &&Value| {
        e["action"] == "login"
            && e["result"].as_str().is_some_and(|r| r.starts_with("rejected") && r != "rejected: too long")
    };
    let typed: Vec<&Value> = ev.iter().filter(refused_login).collect();
    assert_eq!(typed.len(), 6, "{typed:#?}");
    assert!(typed[0]["user"].as_str().unwrap().starts_with("unknown name #"));
    assert!(typed.iter().all(|e| e["user"] == typed[0]["user"]), "{typed:#?}");
    assert_eq!(typed.iter().filter(|e| e["result"] == "rejected: rate limited").count(), 1);
    assert_eq!(
        typed[0]["message"].as_str().unwrap(),
        format!("failed login for {}", typed[0]["user"].as_str().unwrap())
    );
    // Access attempts, not operators' requests: the report counts no refused operator request.
    assert!(ev.iter().filter(|e| e["user"] == "anonymous").all(|e| e["kind"] == "auth"), "{ev:#?}");
    assert_eq!(t.get("/api/v1/report").await["events"]["rejected"], 0);
    let users = ev.iter().filter(|e| e["action"] == "user.add" || e["action"] == "POST /api/v1/users").count();
    assert_eq!(users, 1, "{ev:#?}");
    let m = reqwest::get(t.url("/metrics")).await.unwrap().text().await.unwrap();
    let suppressed: u64 = m
        .lines()
        .find_map(|l| l.strip_prefix("filmline_audit_suppressed_total "))
        .and_then(|v| v.trim().parse().ok())
        .unwrap_or_else(|| panic!("{m}"));
    assert_eq!(suppressed, 101 - u64::from(filmline::api::auth::UNATTRIBUTED_PER_MIN));
    t.stop().await;
}

/// The dashboard's files, embedded or from `server.static_dir`, carry the same headers, answer
/// only GET and HEAD, and pass the API's middleware: counted in `/metrics`, a refused write
/// audited.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_dashboard_files_are_read_only_counted_and_carry_their_headers() {
    let requests_4xx = |m: &str| -> u64 {
        m.lines()
            .find_map(|l| l.strip_prefix("filmline_http_requests_total{class=\"4xx\"} "))
            .and_then(|v| v.trim().parse().ok())
            .unwrap_or_else(|| panic!("{m}"))
    };
    let embedded = spawn_app(10.0).await;
    let dir = temp_dir("static-dir-headers");
    let mut cfg = test_config(&dir, 10.0);
    cfg.server.static_dir = concat!(env!("CARGO_MANIFEST_DIR"), "/static").into();
    let from_dir = spawn_app_with(cfg, dir).await;
    let c = reqwest::Client::new();
    for t in [&embedded, &from_dir] {
        for (path, ctype) in [("/", "text/html"), ("/app.js", "text/javascript"), ("/app.css", "text/css")] {
            let r = c.get(t.url(path)).send().await.unwrap();
            assert_eq!(r.status(), StatusCode::OK, "{path}");
            let h = r.headers();
            let header = |name: &str| h.get(name).and_then(|v| v.to_str().ok()).unwrap_or_default().to_string();
            assert!(header("content-type").starts_with(ctype), "{path}: {h:?}");
            assert_eq!(header("content-security-policy"), filmline::api::static_files::CSP, "{path}");
            assert_eq!(header("x-content-type-options"), "nosniff", "{path}");
            assert_eq!(header("cache-control"), "no-cache", "{path}");
        }
        let r = c.head(t.url("/app.js")).send().await.unwrap();
        assert_eq!(r.status(), StatusCode::OK);
        let before = requests_4xx(&c.get(t.url("/metrics")).send().await.unwrap().text().await.unwrap());
        assert_eq!(c.get(t.url("/favicon.ico")).send().await.unwrap().status(), StatusCode::NOT_FOUND);
        for (method, path) in [(reqwest::Method::POST, "/"), (reqwest::Method::DELETE, "/app.js")] {
            let r = c.request(method.clone(), t.url(path)).send().await.unwrap();
            assert_eq!(r.status(), StatusCode::METHOD_NOT_ALLOWED, "{method} {path}");
            assert_eq!(r.headers()["allow"], "GET, HEAD", "{method} {path}");
        }
        let after = requests_4xx(&c.get(t.url("/metrics")).send().await.unwrap().text().await.unwrap());
        assert_eq!(after - before, 3, "the 404 and the two 405s counted");
        t.event_where("auth", |e| e["action"] == "DELETE /app.js" && e["result"] == "rejected: 405").await;
    }
    embedded.stop().await;
    from_dir.stop().await;
}

/// The framework's own refusals (a wrong method, a path that does not decode, a WebSocket
/// request without the upgrade, a query parameter of the wrong type, a body without its content
/// type) come with the API's one error body, naming what is wrong.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_refusal_has_the_error_body_and_names_its_field() {
    use reqwest::Method as M;
    let t = spawn_app(10.0).await;
    let (s, v) = t.call(&t.token, M::POST, "/api/v1/status", None).await;
    assert_error(s, &v, StatusCode::METHOD_NOT_ALLOWED, "method");
    assert_eq!(v["error"]["code"], "method_not_allowed");
    let (s, v) = t.call(&t.token, M::GET, "/api/v1/loops/%FF", None).await;
    assert_error(s, &v, StatusCode::BAD_REQUEST, "path");
    for path in ["/api/v1/no/such/route", "/api/v2/status", "/api/", "/api"] {
        let (s, v) = t.call(&t.token, M::GET, path, None).await;
        assert_error(s, &v, StatusCode::NOT_FOUND, "path");
        assert_eq!(v["error"]["code"], "not_found", "{path}: {v}");
        assert!(v["error"]["message"].as_str().unwrap().starts_with("no such API route"), "{v}");
    }
    // The same with the dashboard served from a directory.
    let dir = temp_dir("static-dir");
    let mut cfg = test_config(&dir, 10.0);
    cfg.server.static_dir = concat!(env!("CARGO_MANIFEST_DIR"), "/static").into();
    let t2 = spawn_app_with(cfg, dir).await;
    for m in [M::GET, M::POST] {
        let (s, v) = t2.call(&t2.token, m, "/api/v2/status", None).await;
        assert_error(s, &v, StatusCode::NOT_FOUND, "path");
    }
    assert!(reqwest::get(t2.url("/app.js")).await.unwrap().status().is_success());
    t2.stop().await;
    // A directory without the dashboard's page is refused at the start, naming the key.
    let dir = temp_dir("static-dir-empty");
    let mut cfg = test_config(&dir, 10.0);
    cfg.server.static_dir = dir.to_string_lossy().into_owned();
    let e = Application::build_with(cfg, Some(ADMIN_PW.into())).await.expect_err("started without index.html");
    assert!(e.to_string().starts_with("server.static_dir: "), "{e}");
    assert!(e.to_string().contains("has no index.html"), "{e}");
    let (s, v) = t.call(&t.token, M::GET, "/api/v1/ws", None).await;
    assert!(s.is_client_error(), "{s} {v}");
    assert_eq!(v["error"]["field"], "upgrade", "{v}");
    for (q, field) in [
        ("/api/v1/history?tags=outer.pv&max_points=abc", "max_points"),
        ("/api/v1/events?limit=-1", "limit"),
        ("/api/v1/history?tags=outer.pv&from=yesterday", "from"),
    ] {
        let (s, v) = t.call(&t.token, M::GET, q, None).await;
        assert_error(s, &v, StatusCode::BAD_REQUEST, field);
    }
    let r = reqwest::Client::new()
        .put(t.url("/api/v1/loops/inner/setpoint"))
        .bearer_auth(&t.token)
        .body("{\"value\": 1040}")
        .send()
        .await
        .unwrap();
    let s = r.status();
    let v: Value = r.json().await.unwrap();
    assert_error(s, &v, StatusCode::BAD_REQUEST, "content-type");
    // A number JSON cannot hold (1e400), or a broken escape, is a syntax error to the parser but
    // still one field's: named as a wrong type or value would be. One not inside any field is
    // the body's.
    for (path, body, field) in [
        ("/api/v1/loops/inner/setpoint", r#"{"value": 1e400}"#, "value"),
        ("/api/v1/loops/inner/setpoint", r#"{"value": 1040, "ramp_per_min": -1e999}"#, "ramp_per_min"),
        ("/api/v1/loops/inner/setpoint", r#"{"value": "\ud800"}"#, "value"),
        ("/api/v1/loops/inner/setpoint", r#"{"value": 1040"#, "body"),
        ("/api/v1/loops/inner/setpoint", r#"nonsense"#, "body"),
    ] {
        let r = reqwest::Client::new()
            .put(t.url(path))
            .bearer_auth(&t.token)
            .header("content-type", "application/json")
            .body(body)
            .send()
            .await
            .unwrap();
        let s = r.status();
        let v: Value = r.json().await.unwrap();
        assert_error(s, &v, StatusCode::BAD_REQUEST, field);
    }
    // A wrong type says what was expected and what came, not the parser's internals.
    let (s, v) = t.put("/api/v1/loops/inner/tuning", json!({"n2": 7.5})).await;
    assert_error(s, &v, StatusCode::BAD_REQUEST, "n2");
    assert_eq!(v["error"]["message"], "n2: expected a whole number ≥ 0, got 7.5", "{v}");
    t.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_step_commissioning_over_rest_then_history_events_and_kpis() {
    let t = spawn_app(2000.0).await;
    let s = t.status().await;
    let started = s["time"].as_str().unwrap().to_string();
    assert_eq!(s["loops"]["outer"]["mode"], "MAN");
    assert_eq!(s["units"]["thickness"], "µm");
    assert!(s["loops"]["inner"]["permitted_modes"].as_array().unwrap().contains(&json!("AUTO")));
    // What is not permitted says why, as a request would answer.
    assert_eq!(
        s["loops"]["outer"]["refused_modes"],
        json!([{"mode": "AUTO", "reason": "outer AUTO needs the cascade closed (inner loop in CAS)"}])
    );
    assert_eq!(
        s["loops"]["inner"]["refused_modes"],
        json!([{"mode": "CAS", "reason": "closing the cascade needs the inner loop in AUTO first"}])
    );
    // Step 1: outer MAN, inner AUTO, RLS on and reset, small setpoint steps to excite it.
    let (st, v) = t
        .call(
            &t.token,
            reqwest::Method::PUT,
            "/api/v1/loops/inner/identification",
            Some(json!({"enabled": true, "reset": true})),
        )
        .await;
    assert_eq!(st, StatusCode::OK, "{v}");
    // On, but the loop is in MAN: the model says why it does not adapt (once the regressor is
    // warm: a stalled tick under load starts its warm-up again, which it says meanwhile).
    let s = t
        .status_until("identification on, held by MAN", LONG_WAIT, |s| {
            let m = &s["loops"]["inner"]["model"];
            assert!(m["last_skip"] == "manual" || m["last_skip"] == "warm_up", "{m}");
            m["last_skip"] == "manual"
        })
        .await;
    assert_eq!(s["loops"]["inner"]["model"]["identification"], json!(true));
    let (st, v) = t.put("/api/v1/loops/inner/mode", json!({"mode": "AUTO"})).await;
    assert_eq!(st, StatusCode::OK, "{v}");
    assert_eq!(v["mode"], "AUTO");
    for k in 0..16 {
        let sp = if k % 2 == 0 { 1050.4 } else { 1030.4 };
        let (st, v) = t.put("/api/v1/loops/inner/setpoint", json!({"value": sp})).await;
        assert_eq!(st, StatusCode::OK, "{v}");
        t.wait_line(90.0).await;
    }
    t.put("/api/v1/loops/inner/setpoint", json!({"value": 1040.4})).await;
    t.wait_line(300.0).await;
    let m = t.get("/api/v1/loops/inner/model").await;
    assert_eq!(m["source"], "identified", "{m}");
    let g = m["gain"].as_f64().unwrap();
    assert!((g + 1.0).abs() < 0.25, "inner gain {g}");
    // Step 2: inner CAS, outer AUTO, outer identification under a PRBS of ±0.5 % on its setpoint.
    t.call(
        &t.token,
        reqwest::Method::PUT,
        "/api/v1/loops/outer/identification",
        Some(json!({"enabled": true, "reset": true})),
    )
    .await;
    let (st, v) = t.put("/api/v1/loops/inner/mode", json!({"mode": "CAS"})).await;
    assert_eq!(st, StatusCode::OK, "{v}");
    let (st, v) = t.put("/api/v1/loops/outer/mode", json!({"mode": "AUTO"})).await;
    assert_eq!(st, StatusCode::OK, "{v}");
    let (st, v) = t
        .call(
            &t.token,
            reqwest::Method::POST,
            "/api/v1/loops/outer/excitation",
            Some(json!({"amplitude_pct": 0.5, "duration_s": 4800.0})),
        )
        .await;
    assert_eq!(st, StatusCode::CREATED, "{v}");
    assert_eq!(v["min_hold_s"], 240.0, "two outer samples");
    // Ticks skipped so far: more than two in a row restart a benchmark window (by design), and
    // the inner one checked below fills over the last 240 ticks, well after this.
    let ticks_skipped = |s: &Value| s["timing"]["overruns"].as_u64().unwrap();
    let skipped_before = ticks_skipped(&t.status().await);
    let s = t.status_until("the excitation to end", LONG_WAIT, |s| s["excitation"].is_null()).await;
    assert_eq!(s["loops"]["outer"]["sp"], 85.0, "back to the base");
    // The outer setpoint moved only between outer samples (every 8 inner samples), holding each
    // level at least two of them: a PRBS at the outer loop's own rate.
    // The hour before the status that saw the end (raw samples): 57 min of the experiment and
    // the base after it, once the historian has written it. (A range fixed in line time: at
    // 2000× an hour is under 2 s, and under load the writer, or this test, can be minutes of
    // line time behind.)
    let end_ms = s["t_ms"].as_i64().unwrap();
    t.stored_through(end_ms).await;
    let (from, to) = (filmline::api::rfc3339(end_ms - 3_600_000), filmline::api::rfc3339(end_ms + 1));
    let h = t
        .get(&format!("/api/v1/history?tags=outer.sp&max_points=10000&from={}&to={}", urlencode(&from), urlencode(&to)))
        .await;
    let sps: Vec<f64> =
        h["tags"]["outer.sp"]["points"].as_array().unwrap().iter().map(|p| p[1].as_f64().unwrap()).collect();
    let mut runs = vec![1usize];
    for w in sps.windows(2) {
        if w[0] == w[1] {
            *runs.last_mut().unwrap() += 1;
        } else {
            runs.push(1);
        }
    }
    // Runs: the levels (the first cut by the window, the last by the end), then the base. (The
    // experiment's seed is its start's line time: some 10 levels in the hour, fewer than 3 whole
    // ones in about 1 draw of 10^5; fewer than 5, asked before, in about 1 of 1000.)
    // (240 ticks in the hour, fewer where a loaded machine made the control task skip some.)
    assert!(sps.len() > 120 && runs.len() > 4, "{} samples, runs {runs:?}", sps.len());
    let levels = &runs[1..runs.len() - 2];
    assert!(levels.iter().all(|&n| n >= 16 && n % 8 == 0), "{runs:?}");
    assert!(levels.iter().any(|&n| n > 16), "random lengths, not a square wave: {runs:?}");
    t.wait_line(1800.0).await;
    // The outer window restarted at its last setpoint change and is still filling (judged now:
    // it goes on filling while the inner benchmark is waited for).
    let s0 = t.status().await;
    let perf = &s0["loops"]["outer"]["performance"];
    assert!(perf["benchmark"].is_null(), "{perf}");
    let (got, needed) = (perf["collected"].as_u64().unwrap(), perf["needed"].as_u64().unwrap());
    // (After the setpoint change the window waited for the loop to settle: 10 outer samples; a
    // stall restarts it too.)
    assert!(got < needed, "{perf}");
    let m = reqwest::get(t.url("/metrics")).await.unwrap().text().await.unwrap();
    assert!(!m.contains("filmline_loop_harris_index{loop=\"outer\"}"), "outer window is still filling");
    // The minimum-variance benchmark: the inner loop has a full hour in CAS behind it, unless
    // the machine stalled the control task (at 2000× three ticks in a row are 22 ms): the
    // window then starts again, and the benchmark is back once it holds enough.
    let s = t
        .status_until("the inner loop's benchmark", LONG_WAIT, |s| {
            !s["loops"]["inner"]["performance"]["benchmark"].is_null()
        })
        .await;
    // The history reads below (trends, identification from history) need it stored.
    t.stored_through(s["t_ms"].as_i64().unwrap()).await;
    assert_eq!(s["commissioning"]["step"], "done", "{}", s["commissioning"]);
    assert_eq!(s["loops"]["outer"]["model"]["source"], "identified");
    let perf = &s["loops"]["inner"]["performance"];
    let b = &perf["benchmark"];
    if ticks_skipped(&s) == skipped_before {
        assert_eq!(b["samples"], 240, "no tick skipped in the last hours: the whole window ({perf})");
    }
    assert_eq!(b["delay"], s["loops"]["inner"]["model"]["delay"]);
    let (eta, rms, mv) =
        (b["harris"].as_f64().unwrap(), b["two_sigma_pct"].as_f64().unwrap(), b["mv_two_sigma_pct"].as_f64().unwrap());
    assert!(eta > 0.0 && eta <= 1.0 && mv <= rms && rms < 1.0, "{perf}");
    let m = reqwest::get(t.url("/metrics")).await.unwrap().text().await.unwrap();
    let line = m.lines().find(|l| l.starts_with("filmline_loop_harris_index{loop=\"inner\"} "));
    match line {
        Some(line) => {
            let v: f64 = line.rsplit(' ').next().unwrap().parse().unwrap();
            assert!(v > 0.0 && v <= 1.0, "{line}");
        }
        // A stall since the status can have emptied the window again: then the status says so.
        None => {
            let now = t.status().await;
            assert!(now["loops"]["inner"]["performance"]["benchmark"].is_null(), "no inner index in the metrics: {m}");
            assert!(ticks_skipped(&now) > ticks_skipped(&s), "the window emptied without a stall");
        }
    }
    let h = t
        .get(&format!("/api/v1/history?tags=inner.harris&max_points=10&to={}", urlencode(s["time"].as_str().unwrap())))
        .await;
    let pts = h["tags"]["inner.harris"]["points"].as_array().unwrap();
    assert!(!pts.is_empty(), "{h}");
    assert!(pts.iter().all(|p| p[2].as_f64().unwrap() > 0.0 && p[3].as_f64().unwrap() <= 1.0), "{h}");
    // History: every tag has rows; the thin film has been within ±1 % over the last 20 min.
    let to = s["time"].as_str().unwrap().to_string();
    let h = t.get(&format!("/api/v1/history?tags=outer.pv,inner.out&max_points=40&to={}", urlencode(&to))).await;
    let pts = h["tags"]["outer.pv"]["points"].as_array().unwrap();
    assert!(!pts.is_empty() && pts.len() <= 40, "{}", pts.len());
    let recent: Vec<&Value> = pts.iter().rev().take(13).collect();
    for p in recent {
        let (lo, hi) = (p[2].as_f64().unwrap(), p[3].as_f64().unwrap());
        assert!(lo > 85.0 * 0.99 && hi < 85.0 * 1.01, "thin film out of ±1 %: {p}");
    }
    let csv = reqwest::Client::new()
        .get(t.url("/api/v1/history.csv?tags=inner.pv&max_points=10"))
        .bearer_auth(&t.token)
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    assert!(csv.starts_with("tag,t,t_ms,mean,min,max\ninner.pv,"), "{csv}");
    // The audit trail has the operator actions with user, old → new and result.
    let close = t.event_where("operator", |e| e["action"] == "inner.mode" && e["new"] == "CAS").await;
    assert_eq!(close["user"], "admin");
    assert_eq!(close["old"], "AUTO");
    assert_eq!(close["result"], "ok");

    // Both models again from the history alone, as a fresh identifier finds them, and how they
    // and the models in use predict the run N2 samples ahead.
    use reqwest::Method as M;
    let (s, v) = t.call(&t.token, M::POST, "/api/v1/loops/inner/identify", Some(json!({"from": started}))).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    assert_eq!(v["passed_checks"], true, "{v:#}");
    let g = v["identified"]["gain"].as_f64().unwrap();
    assert!((g + 1.0).abs() < 0.25, "inner gain from history {g}: {v:#}");
    assert!(v["measured"].as_u64().unwrap() > 500, "{v:#}");
    for m in [&v["identified"], &v["in_use"]] {
        let p = &m["prediction"];
        assert_eq!(p["horizon"], 4, "{p}");
        assert!(p["rms_pct"].as_f64().unwrap() < p["hold_rms_pct"].as_f64().unwrap(), "beats no change: {v:#}");
    }
    // And on the last third, which the identification did not see: the model fitted before it
    // and the model in use, on the same predictions.
    let h = &v["holdout"];
    let ms = |x: &Value| filmline::api::parse_rfc3339("t", x.as_str().unwrap()).unwrap();
    assert!(ms(&v["from"]) < ms(&h["from"]) && ms(&h["from"]) < ms(&v["to"]), "{h:#}");
    let (held, all) = (h["measured"].as_f64().unwrap(), v["measured"].as_f64().unwrap());
    assert!((held / all - 1.0 / 3.0).abs() < 0.01, "{h:#}");
    assert_eq!(h["passed_checks"], true, "{h:#}");
    let (fit, now) = (&h["identified"]["prediction"], &h["in_use_prediction"]);
    assert_eq!(fit["count"], now["count"], "{h:#}");
    for p in [fit, now] {
        assert!(p["rms_pct"].as_f64().unwrap() < p["hold_rms_pct"].as_f64().unwrap(), "beats no change: {h:#}");
    }
    let (s, v) = t.call(&t.token, M::POST, "/api/v1/loops/outer/identify", Some(json!({}))).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    assert_eq!(v["passed_checks"], true, "{v:#}");
    let g = v["identified"]["gain"].as_f64().unwrap();
    assert!((0.6..1.5).contains(&g), "outer gain from history {g}: {v:#}");
    assert_eq!(v["identified"]["prediction"]["horizon"], 8, "{v:#}");
    // Refused: a period without history, a span too long, a viewer, a loop that does not exist.
    let (s, v) = t.call(&t.token, M::POST, "/api/v1/loops/inner/identify", Some(json!({"to": started}))).await;
    assert_error(s, &v, StatusCode::BAD_REQUEST, "from");
    let (s, v) =
        t.call(&t.token, M::POST, "/api/v1/loops/inner/identify", Some(json!({"from": "2000-01-01T00:00:00Z"}))).await;
    assert_error(s, &v, StatusCode::BAD_REQUEST, "from");
    let (s, v) = t.call(&t.token, M::POST, "/api/v1/loops/inner/identify", Some(json!({"na": 3}))).await;
    assert_error(s, &v, StatusCode::BAD_REQUEST, "na");
    let (s, v) = t.call(&t.token, M::POST, "/api/v1/loops/middle/identify", Some(json!({}))).await;
    assert_error(s, &v, StatusCode::NOT_FOUND, "loop");
    let vera = t.add_user("vera", "viewer").await;
    assert_eq!(t.call(&vera, M::POST, "/api/v1/loops/inner/identify", Some(json!({}))).await.0, StatusCode::FORBIDDEN);
    t.stop().await;
}

fn urlencode(s: &str) -> String {
    s.replace(':', "%3A").replace('+', "%2B")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_write_route_refuses_bad_input_naming_the_field_and_changes_nothing() {
    let t = spawn_app(200.0).await;
    t.wait_line(30.0).await;
    let before = t.status().await;
    use reqwest::Method as M;
    let cases: Vec<(M, &str, Value, StatusCode, &str)> = vec![
        (M::PUT, "/api/v1/loops/inner/mode", json!({"mode": "TURBO"}), StatusCode::BAD_REQUEST, "mode"),
        (M::PUT, "/api/v1/loops/outer/mode", json!({"mode": "CAS"}), StatusCode::CONFLICT, "mode"),
        (M::PUT, "/api/v1/loops/outer/mode", json!({"mode": "AUTO"}), StatusCode::CONFLICT, "mode"),
        (M::PUT, "/api/v1/loops/inner/mode", json!({"mod": "AUTO"}), StatusCode::BAD_REQUEST, "mod"),
        (M::PUT, "/api/v1/loops/middle/mode", json!({"mode": "AUTO"}), StatusCode::NOT_FOUND, "loop"),
        (M::PUT, "/api/v1/loops/inner/setpoint", json!({"value": 5000.0}), StatusCode::BAD_REQUEST, "value"),
        (M::PUT, "/api/v1/loops/inner/setpoint", json!({"value": "thick"}), StatusCode::BAD_REQUEST, "value"),
        (M::PUT, "/api/v1/loops/inner/setpoint", json!({}), StatusCode::BAD_REQUEST, "value"),
        (
            M::PUT,
            "/api/v1/loops/inner/setpoint",
            json!({"value": 1050.0, "ramp_per_min": -2.0}),
            StatusCode::BAD_REQUEST,
            "ramp_per_min",
        ),
        (M::PUT, "/api/v1/loops/inner/output", json!({"value": 99.0}), StatusCode::BAD_REQUEST, "value"),
        (M::PUT, "/api/v1/loops/outer/output", json!({"value": 1000.0}), StatusCode::CONFLICT, "mode"),
        (M::PUT, "/api/v1/loops/inner/tuning", json!({"nu": 0}), StatusCode::BAD_REQUEST, "nu"),
        // Horizons out of order are named by the one the request moved (inner N2 is 4, Nu 2).
        (M::PUT, "/api/v1/loops/inner/tuning", json!({"n1": 5}), StatusCode::BAD_REQUEST, "n1"),
        (M::PUT, "/api/v1/loops/inner/tuning", json!({"n2": 1}), StatusCode::BAD_REQUEST, "n2"),
        (M::PUT, "/api/v1/loops/inner/tuning", json!({"n1": 4}), StatusCode::BAD_REQUEST, "n1"),
        (M::PUT, "/api/v1/loops/inner/tuning", json!({"n1": 2, "n2": 3, "nu": 3}), StatusCode::BAD_REQUEST, "nu"),
        // Both or neither (N2 6 is not applied), and the bound sent is the one named.
        (M::PUT, "/api/v1/loops/inner/tuning", json!({"n2": 6, "out_min": 50.0}), StatusCode::BAD_REQUEST, "out_min"),
        (
            M::PUT,
            "/api/v1/loops/inner/tuning",
            json!({"out_min": 30.0, "out_max": 25.0}),
            StatusCode::BAD_REQUEST,
            "out_max",
        ),
        (M::PUT, "/api/v1/loops/inner/tuning", json!({"lambda": -1.0}), StatusCode::BAD_REQUEST, "lambda"),
        (M::PUT, "/api/v1/loops/inner/identification", json!({"beta_min": 2.0}), StatusCode::BAD_REQUEST, "beta_min"),
        (M::PUT, "/api/v1/loops/inner/model", json!({"a": [1.0, -0.2], "b": [-0.4]}), StatusCode::BAD_REQUEST, "a"),
        (
            M::PUT,
            "/api/v1/loops/inner/model",
            json!({"a": [1.0, -0.2, 0.0], "b": [0.4, 0.24, 0.0]}),
            StatusCode::BAD_REQUEST,
            "b",
        ),
        // A loop that does not exist, whatever the body: the path first.
        (M::PUT, "/api/v1/loops/middle/mode", json!({"mode": "TURBO"}), StatusCode::NOT_FOUND, "loop"),
        // A key missing in a nested object: named with the object.
        (
            M::POST,
            "/api/v1/grades/none/apply",
            json!({"confirmed": {"thin_um": 75.0}}),
            StatusCode::BAD_REQUEST,
            "confirmed.thick_um",
        ),
        (M::PUT, "/api/v1/algorithm", json!({"algorithm": "mpc"}), StatusCode::BAD_REQUEST, "algorithm"),
        (M::PUT, "/api/v1/algorithm", json!({}), StatusCode::BAD_REQUEST, "algorithm"),
        (
            M::PUT,
            "/api/v1/sim/disturbances",
            json!({"throughput_pct": 90.0}),
            StatusCode::BAD_REQUEST,
            "throughput_pct",
        ),
        (
            M::PUT,
            "/api/v1/sim/disturbances",
            json!({"thick_gauge": {"kind": "melted"}}),
            StatusCode::BAD_REQUEST,
            "thick_gauge.kind",
        ),
        (M::POST, "/api/v1/alarms/no_such_alarm/ack", json!({}), StatusCode::NOT_FOUND, "id"),
        (M::POST, "/api/v1/alarms/thin_deviation/ack", json!({}), StatusCode::CONFLICT, "id"),
        (
            M::POST,
            "/api/v1/design",
            json!({"a": [1.0, -0.8], "b": [0.4], "n2": 3, "nu": 5, "lambda": 0.8}),
            StatusCode::BAD_REQUEST,
            "nu",
        ),
        (
            M::POST,
            "/api/v1/users",
            json!({"name": "x y", "role": "viewer", "password": "long-enough-1"}),
            StatusCode::BAD_REQUEST,
            "name",
        ),
        // Not names: `/users/..` would be folded into `/` by a browser (and could not be removed).
        (
            M::POST,
            "/api/v1/users",
            json!({"name": "..", "role": "admin", "password": "long-enough-1"}),
            StatusCode::BAD_REQUEST,
            "name",
        ),
        (
            M::POST,
            "/api/v1/users",
            json!({"name": ".", "role": "viewer", "password": "long-enough-1"}),
            StatusCode::BAD_REQUEST,
            "name",
        ),
        (
            M::POST,
            "/api/v1/users",
            json!({"name": "-x", "role": "viewer", "password": "long-enough-1"}),
            StatusCode::BAD_REQUEST,
            "name",
        ),
        (
            M::POST,
            "/api/v1/users",
            json!({"name": "bob", "role": "king", "password": "long-enough-1"}),
            StatusCode::BAD_REQUEST,
            "role",
        ),
        (
            M::POST,
            "/api/v1/users",
            json!({"name": "bob", "role": "viewer", "password": "short"}),
            StatusCode::BAD_REQUEST,
            "password",
        ),
    ];
    for (m, path, body, want, field) in cases {
        let (s, v) = t.call(&t.token, m.clone(), path, Some(body.clone())).await;
        assert_error(s, &v, want, field);
        let _ = (m, path);
    }
    let (s, v) = t.call(&t.token, M::GET, "/api/v1/history?tags=outer.nonsense", None).await;
    assert_error(s, &v, StatusCode::BAD_REQUEST, "tags");
    let (s, v) = t.call(&t.token, M::GET, "/api/v1/history?tags=outer.pv&from=yesterday", None).await;
    assert_error(s, &v, StatusCode::BAD_REQUEST, "from");
    let (s, v) = t.call(&t.token, M::GET, "/api/v1/history?tags=outer.pv&max_points=0", None).await;
    assert_error(s, &v, StatusCode::BAD_REQUEST, "max_points");
    let (s, v) = t.call(&t.token, M::GET, "/api/v1/events?kind=gossip", None).await;
    assert_error(s, &v, StatusCode::BAD_REQUEST, "kind");
    // Nothing changed.
    let after = t.status().await;
    for lp in ["outer", "inner"] {
        for k in ["mode", "sp", "ramp", "manual_target", "tuning", "out_min", "out_max", "out_rate_max"] {
            assert_eq!(before["loops"][lp][k], after["loops"][lp][k], "{lp}.{k}");
        }
        for k in ["beta_min", "a", "b", "source"] {
            assert_eq!(before["loops"][lp]["model"][k], after["loops"][lp]["model"][k], "{lp}.model.{k}");
        }
    }
    assert_eq!(before["disturbances"], after["disturbances"]);
    assert_eq!(before["algorithm"], after["algorithm"]);
    assert_eq!((&before["grade"], &before["excitation"]), (&after["grade"], &after["excitation"]));
    // Rejections are audited too.
    t.event_where("operator", |e| {
        e["action"] == "inner.setpoint" && e["result"].as_str().unwrap_or("").starts_with("rejected")
    })
    .await;
    // A body over the limit.
    let big = "x".repeat(100_000);
    let r = reqwest::Client::new()
        .put(t.url("/api/v1/loops/inner/setpoint"))
        .bearer_auth(&t.token)
        .header("content-type", "application/json")
        .body(format!("{{\"value\": 1.0, \"pad\": \"{big}\"}}"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), StatusCode::PAYLOAD_TOO_LARGE);
    let v: Value = r.json().await.unwrap();
    assert_eq!(v["error"]["code"], "too_large", "{v}");
    t.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn roles_are_enforced_on_every_route() {
    let t = spawn_app(200.0).await;
    let viewer = t.add_user("vera", "viewer").await;
    let operator = t.add_user("otto", "operator").await;
    let engineer = t.add_user("erin", "engineer").await;
    t.wait_line(30.0).await;
    use reqwest::Method as M;
    // (method, path, body, least role)
    let routes: Vec<(M, &str, Value, u8)> = vec![
        (M::GET, "/api/v1/status", json!(null), 0),
        (M::GET, "/api/v1/loops/inner", json!(null), 0),
        (M::GET, "/api/v1/loops/inner/tuning", json!(null), 0),
        (M::GET, "/api/v1/loops/inner/model", json!(null), 0),
        (M::GET, "/api/v1/history?tags=inner.out", json!(null), 0),
        (M::GET, "/api/v1/events", json!(null), 0),
        (M::GET, "/api/v1/alarms", json!(null), 0),
        (M::GET, "/api/v1/auth/me", json!(null), 0),
        (M::POST, "/api/v1/design", json!({"a": [1.0, -0.8], "b": [0.4, 0.6], "n2": 3, "lambda": 0.8}), 0),
        (M::PUT, "/api/v1/loops/inner/setpoint", json!({"value": 1040.4}), 1),
        (M::PUT, "/api/v1/loops/inner/output", json!({"value": 30.0}), 1),
        (M::PUT, "/api/v1/loops/inner/mode", json!({"mode": "MAN"}), 1),
        (M::GET, "/api/v1/profile", json!(null), 0),
        (M::PUT, "/api/v1/loops/inner/tuning", json!({"lambda": 0.5}), 2),
        (M::PUT, "/api/v1/loops/inner/identification", json!({"enabled": true}), 2),
        // The configured model (the loops are in MAN: nothing identified yet).
        (M::PUT, "/api/v1/loops/inner/model", json!({"a": [1.0, -0.2, 0.0], "b": [-0.4, -0.24, 0.0]}), 2),
        (M::PUT, "/api/v1/algorithm", json!({"algorithm": "gpc"}), 2),
        (M::GET, "/api/v1/sim/disturbances", json!(null), 2),
        (M::PUT, "/api/v1/sim/disturbances", json!({}), 2),
        (M::POST, "/api/v1/users", json!({"name": "zed", "role": "viewer", "password": "zed-password-1"}), 3),
        (M::GET, "/api/v1/users", json!(null), 3),
    ];
    let tokens = [&viewer, &operator, &engineer, &t.token];
    for (m, path, body, least) in &routes {
        let body = (!body.is_null()).then(|| body.clone());
        let (s, v) = t.call("not-a-token", m.clone(), path, body.clone()).await;
        assert_eq!(s, StatusCode::UNAUTHORIZED, "{m} {path} anonymous: {v}");
        for (level, tok) in tokens.iter().enumerate() {
            let (s, v) = t.call(tok, m.clone(), path, body.clone()).await;
            if level as u8 >= *least {
                assert!(s.is_success(), "{m} {path} as level {level}: {s} {v}");
            } else {
                assert_eq!(s, StatusCode::FORBIDDEN, "{m} {path} as level {level}: {v}");
            }
        }
    }
    // Alarm ack is an operator action (nothing to ack → 409, but not 403).
    let (s, _) = t.call(&viewer, M::POST, "/api/v1/alarms/thin_deviation/ack", None).await;
    assert_eq!(s, StatusCode::FORBIDDEN);
    let (s, _) = t.call(&operator, M::POST, "/api/v1/alarms/thin_deviation/ack", None).await;
    assert_eq!(s, StatusCode::CONFLICT, "nothing to acknowledge");
    // So is a drive reset (the drive is ready here: nothing to reset, 409, but not 403).
    let (s, _) = t.call(&viewer, M::POST, "/api/v1/line/drive-reset", None).await;
    assert_eq!(s, StatusCode::FORBIDDEN);
    let (s, v) = t.call(&operator, M::POST, "/api/v1/line/drive-reset", None).await;
    assert_error(s, &v, StatusCode::CONFLICT, "drive");
    // A refusal by role is in the audit trail with the user.
    t.event_where("operator", |e| e["user"] == "vera" && e["result"] == "rejected: 403").await;
    // A viewer sending a malformed body is refused for the role, not the body.
    let (s, _) = t.call(&viewer, M::PUT, "/api/v1/loops/inner/setpoint", Some(json!({"nonsense": 1}))).await;
    assert_eq!(s, StatusCode::FORBIDDEN);
    // Changing a user's role or password ends their sessions.
    let (s, _) = t
        .call(
            &t.token,
            M::POST,
            "/api/v1/users",
            Some(json!({"name": "otto", "role": "viewer", "password": "otto-password-2"})),
        )
        .await;
    assert_eq!(s, StatusCode::CREATED);
    let (s, _) = t.call(&operator, M::GET, "/api/v1/auth/me", None).await;
    assert_eq!(s, StatusCode::UNAUTHORIZED);
    let me = t.call(&engineer, M::GET, "/api/v1/auth/me", None).await.1;
    assert_eq!(me["role"], "engineer");
    t.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn browser_sessions_csrf_login_flood_and_logout() {
    let t = spawn_app(200.0).await;
    // The login set an HttpOnly SameSite=Strict cookie; the cookie alone authenticates reads.
    let r = t
        .client
        .post(t.url("/api/v1/auth/login"))
        .json(&json!({"username": "admin", "password": ADMIN_PW}))
        .send()
        .await
        .unwrap();
    let cookie = r.headers()["set-cookie"].to_str().unwrap().to_string();
    assert!(cookie.contains("HttpOnly") && cookie.contains("SameSite=Strict"), "{cookie}");
    assert!(!cookie.contains("Secure"), "plain HTTP: {cookie}");
    // Behind a TLS proxy: HTTPS only.
    let behind_tls = reqwest::Client::new()
        .post(t.url("/api/v1/auth/login"))
        .header("x-forwarded-proto", "https")
        .json(&json!({"username": "admin", "password": ADMIN_PW}))
        .send()
        .await
        .unwrap();
    assert!(behind_tls.headers()["set-cookie"].to_str().unwrap().ends_with("; Secure"));
    let r = t.client.get(t.url("/api/v1/auth/me")).send().await.unwrap();
    assert_eq!(r.status(), StatusCode::OK);
    // A login from that browser (a shared workstation: the next user) ends the session its
    // cookie held, which is not left good for whoever copied it; the new one goes on.
    let token = t
        .client
        .post(t.url("/api/v1/auth/login"))
        .json(&json!({"username": "admin", "password": ADMIN_PW}))
        .send()
        .await
        .unwrap()
        .json::<Value>()
        .await
        .unwrap()["token"]
        .as_str()
        .unwrap()
        .to_string();
    let vera = t.add_user("vera", "viewer").await;
    assert_eq!(t.call(&token, reqwest::Method::GET, "/api/v1/auth/me", None).await.0, StatusCode::OK);
    let r = t
        .client
        .post(t.url("/api/v1/auth/login"))
        .json(&json!({"username": "vera", "password": "vera-password-1"}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), StatusCode::OK);
    assert_eq!(
        t.call(&token, reqwest::Method::GET, "/api/v1/auth/me", None).await.0,
        StatusCode::UNAUTHORIZED,
        "the replaced browser session still works"
    );
    let me: Value = t.client.get(t.url("/api/v1/auth/me")).send().await.unwrap().json().await.unwrap();
    assert_eq!(me["username"], "vera", "{me}");
    assert_eq!(t.call(&vera, reqwest::Method::GET, "/api/v1/auth/me", None).await.0, StatusCode::OK, "a script's own");
    // Back to the admin in that browser for what follows.
    let r = t
        .client
        .post(t.url("/api/v1/auth/login"))
        .json(&json!({"username": "admin", "password": ADMIN_PW}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), StatusCode::OK);
    // A cookie-authenticated write from another origin is refused; from the page's own, taken.
    let host = t.base.trim_start_matches("http://").to_string();
    let r = t
        .client
        .put(t.url("/api/v1/loops/inner/setpoint"))
        .header("origin", "http://evil.example")
        .json(&json!({"value": 1040.4}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), StatusCode::FORBIDDEN);
    let v: Value = r.json().await.unwrap();
    assert_eq!(v["error"]["code"], "csrf");
    let r = t
        .client
        .put(t.url("/api/v1/loops/inner/setpoint"))
        .header("origin", format!("http://{host}"))
        .json(&json!({"value": 1040.4}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), StatusCode::OK);
    let r = t
        .client
        .put(t.url("/api/v1/loops/inner/setpoint"))
        .header("sec-fetch-site", "cross-site")
        .json(&json!({"value": 1040.4}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), StatusCode::FORBIDDEN);
    // Audited as what it is, another site's request with the admin's session (kind `auth`,
    // rate-limited), not as the admin's own refused request.
    let e = t
        .event_where("auth", |e| {
            e["result"] == "rejected: cross-site" && e["action"] == "PUT /api/v1/loops/inner/setpoint"
        })
        .await;
    assert_eq!(e["user"], "admin");
    let own = t.get("/api/v1/events?kind=operator&limit=10000").await;
    assert!(
        !own.as_array().unwrap().iter().any(|e| e["action"] == "PUT /api/v1/loops/inner/setpoint"
            && e["result"].as_str().is_some_and(|r| r.starts_with("rejected"))),
        "also in the admin's own record: {own:#}"
    );
    // A login flood: the sixth failure within a minute is 429, even with the right password.
    let c = reqwest::Client::new();
    for _ in 0..5 {
        let r = c
            .post(t.url("/api/v1/auth/login"))
            .json(&json!({"username": "admin", "password": "wrong-password"}))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), StatusCode::UNAUTHORIZED);
    }
    let r = c
        .post(t.url("/api/v1/auth/login"))
        .json(&json!({"username": "admin", "password": ADMIN_PW}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), StatusCode::TOO_MANY_REQUESTS);
    // Counted per client address: the account's owner at another machine (here 127.0.0.2)
    // still logs in.
    let elsewhere = reqwest::Client::builder().local_address(std::net::IpAddr::from([127, 0, 0, 2])).build().unwrap();
    let r = elsewhere
        .post(t.url("/api/v1/auth/login"))
        .json(&json!({"username": "admin", "password": ADMIN_PW}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), StatusCode::OK, "locked out from every machine by one machine's failures");
    // Logout ends the session.
    let r =
        t.client.post(t.url("/api/v1/auth/logout")).header("origin", format!("http://{host}")).send().await.unwrap();
    assert_eq!(r.status(), StatusCode::NO_CONTENT);
    let r = t.client.get(t.url("/api/v1/auth/me")).send().await.unwrap();
    assert_eq!(r.status(), StatusCode::UNAUTHORIZED);
    t.event_where("auth", |e| e["result"] == "rejected: bad credentials").await;
    t.stop().await;
}

/// Guessing one name from many machines hits the limit from all addresses (ten times one
/// address's), right password or not, but not at an address the name has logged in from: the
/// owner at their own machine is not locked out.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_guess_spread_over_machines_does_not_lock_the_owner_out_at_theirs() {
    let dir = temp_dir("spread-guess");
    let mut cfg = test_config(&dir, 10.0);
    cfg.server.login_failures_per_minute = 1;
    // (The admin has logged in from 127.0.0.1 here.)
    let t = spawn_app_with(cfg, dir).await;
    let from =
        |k: u8| reqwest::Client::builder().local_address(std::net::IpAddr::from([127, 0, 0, k])).build().unwrap();
    let login = |c: reqwest::Client, password: &'static str| {
        let url = t.url("/api/v1/auth/login");
        async move { c.post(url).json(&json!({"username": "admin", "password": password})).send().await.unwrap().status() }
    };
    for k in 10..20 {
        assert_eq!(login(from(k), "wrong-password").await, StatusCode::UNAUTHORIZED);
    }
    assert_eq!(login(from(30), ADMIN_PW).await, StatusCode::TOO_MANY_REQUESTS, "the limit from all addresses");
    assert_eq!(login(from(1), ADMIN_PW).await, StatusCode::OK, "locked out at the owner's own machine");
    t.stop().await;
}

/// One machine firing logins (made-up names, each under the per-name throttle) gets at most a
/// few password checks under way at once and 429 for the rest, at once: another machine's login
/// does not queue behind all of them.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_login_flood_from_one_address_is_refused_past_a_few_at_once() {
    let t = spawn_app(10.0).await;
    let flooder = reqwest::Client::builder().local_address(std::net::IpAddr::from([127, 0, 0, 3])).build().unwrap();
    let flood = (0..40).map(|k| {
        let (c, url) = (flooder.clone(), t.url("/api/v1/auth/login"));
        async move {
            let r =
                c.post(url).json(&json!({"username": format!("made-up-{k}"), "password": "x"})).send().await.unwrap();
            let status = r.status();
            (status, r.json::<Value>().await.unwrap())
        }
    });
    let (answers, own) = tokio::join!(futures_util::future::join_all(flood), async {
        t.client
            .post(t.url("/api/v1/auth/login"))
            .json(&json!({"username": "admin", "password": ADMIN_PW}))
            .send()
            .await
    });
    assert_eq!(own.unwrap().status(), StatusCode::OK, "another machine's login");
    let refused: Vec<&Value> =
        answers.iter().filter(|(s, _)| *s == StatusCode::TOO_MANY_REQUESTS).map(|(_, v)| v).collect();
    let checked = answers.iter().filter(|(s, _)| *s == StatusCode::UNAUTHORIZED).count();
    assert!(!refused.is_empty(), "forty at once from one address all queued");
    assert!(checked >= 4, "the first few are checked: {checked}");
    assert_eq!(refused.len() + checked, answers.len());
    for v in &refused {
        assert_eq!(v["error"]["code"], "rate_limited", "{v}");
        assert!(v["error"]["message"].as_str().unwrap().contains("at once"), "{v}");
    }
    t.event_where("auth", |e| e["result"] == "rejected: too many at once" && e["user"] == "anonymous").await;
    // Given back: the next one from there is checked again.
    let r = flooder.post(t.url("/api/v1/auth/login")).json(&json!({"username": "later", "password": "x"})).send().await;
    assert_eq!(r.unwrap().status(), StatusCode::UNAUTHORIZED);
    t.stop().await;
}

/// A request naming another host than this server's (a page whose name was re-pointed here:
/// DNS rebinding) is refused, the dashboard and the unauthenticated routes too; IP addresses,
/// localhost and the configured names are this server's.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_request_for_another_host_is_refused() {
    let names = |v: &[&str]| v.iter().map(|s| s.to_string()).collect::<Vec<_>>();
    let allowed = names(&["hmi-line3.plant.example"]);
    for host in
        ["127.0.0.1:8080", "[::1]:8080", "localhost", "LOCALHOST.:8080", "a.localhost", "hmi-line3.plant.example:80"]
    {
        assert!(filmline::api::host_allowed(host, &allowed), "{host}");
    }
    for host in ["evil.example:8080", "hmi-line3", "127.0.0.1.evil.example", "[evil]:80", "localhost.evil.example"] {
        assert!(!filmline::api::host_allowed(host, &allowed), "{host}");
    }
    let t = spawn_app(200.0).await;
    let c = reqwest::Client::new();
    for path in ["/", "/api/v1/auth/me", "/metrics"] {
        let r = c.get(t.url(path)).header("host", "evil.example:8080").send().await.unwrap();
        assert_eq!(r.status(), StatusCode::MISDIRECTED_REQUEST, "{path}");
        let v: Value = r.json().await.unwrap();
        assert_eq!(v["error"]["code"], "host", "{v}");
    }
    let login = json!({"username": "admin", "password": ADMIN_PW});
    let r = c.post(t.url("/api/v1/auth/login")).header("host", "evil.example").json(&login).send().await.unwrap();
    assert_eq!(r.status(), StatusCode::MISDIRECTED_REQUEST);
    t.event_where("auth", |e| e["result"] == "rejected: host").await;
    // By its address, and by localhost, it answers.
    let r = c.get(t.url("/")).send().await.unwrap();
    assert_eq!(r.status(), StatusCode::OK);
    let port = t.base.rsplit(':').next().unwrap().to_string();
    let r = c.get(t.url("/")).header("host", format!("localhost:{port}")).send().await.unwrap();
    assert_eq!(r.status(), StatusCode::OK);
    t.stop().await;
}

/// Whether the server closes `ws` within `wait` (its messages until then read and dropped).
async fn closed_within<S>(ws: &mut S, wait: Duration) -> Result<bool, tokio::time::error::Elapsed>
where
    S: futures_util::Stream<
            Item = Result<tokio_tungstenite::tungstenite::Message, tokio_tungstenite::tungstenite::Error>,
        > + Unpin,
{
    use futures_util::StreamExt;
    tokio::time::timeout(wait, async {
        loop {
            match ws.next().await {
                None | Some(Err(_)) | Some(Ok(tokio_tungstenite::tungstenite::Message::Close(_))) => return true,
                Some(Ok(_)) => {}
            }
        }
    })
    .await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn websocket_gets_a_snapshot_then_samples() {
    use tokio_tungstenite::tungstenite::client::IntoClientRequest;
    let t = spawn_app(500.0).await;
    let url = t.base.replace("http://", "ws://") + "/api/v1/ws";
    let mut req = url.clone().into_client_request().unwrap();
    req.headers_mut().insert("authorization", format!("Bearer {}", t.token).parse().unwrap());
    let (mut ws, _) = tokio_tungstenite::connect_async(req).await.unwrap();
    use futures_util::StreamExt;
    let first: Value = serde_json::from_str(ws.next().await.unwrap().unwrap().to_text().unwrap()).unwrap();
    assert_eq!(first["type"], "snapshot");
    assert!(first["outer"]["mode"].is_string());
    let mut samples = 0;
    for _ in 0..200 {
        let m = tokio::time::timeout(Duration::from_secs(5), ws.next()).await.unwrap().unwrap().unwrap();
        let v: Value = serde_json::from_str(m.to_text().unwrap()).unwrap();
        if v["type"] == "sample" {
            assert!(v["values"]["inner.out"].is_number(), "{v}");
            samples += 1;
            if samples == 3 {
                break;
            }
        }
    }
    assert_eq!(samples, 3);
    // Clients only listen: a message of more than a few kilobytes (buffered whole, it would let
    // a viewer fill the server's memory) closes the connection.
    use futures_util::SinkExt;
    let big = tokio_tungstenite::tungstenite::Message::text("x".repeat(1 << 20));
    let _ = ws.send(big).await;
    let closed = closed_within(&mut ws, Duration::from_secs(5)).await;
    assert_eq!(closed, Ok(true), "a 1 MiB message was taken");
    // A session that ends (here a logout) ends its socket at once, not at the 30 s re-check.
    let token = t.login("admin", ADMIN_PW).await;
    let mut req = url.clone().into_client_request().unwrap();
    req.headers_mut().insert("authorization", format!("Bearer {token}").parse().unwrap());
    let (mut ws, _) = tokio_tungstenite::connect_async(req).await.unwrap();
    let first: Value = serde_json::from_str(ws.next().await.unwrap().unwrap().to_text().unwrap()).unwrap();
    assert_eq!(first["type"], "snapshot");
    assert_eq!(t.call(&token, reqwest::Method::POST, "/api/v1/auth/logout", None).await.0, StatusCode::NO_CONTENT);
    let closed = closed_within(&mut ws, Duration::from_secs(10)).await;
    assert_eq!(closed, Ok(true), "the socket of an ended session still streams");
    // Without a login, or from another origin, no upgrade.
    let req = url.clone().into_client_request().unwrap();
    assert!(tokio_tungstenite::connect_async(req).await.is_err());
    let mut req = url.into_client_request().unwrap();
    req.headers_mut().insert("authorization", format!("Bearer {}", t.token).parse().unwrap());
    req.headers_mut().insert("origin", "http://evil.example".parse().unwrap());
    assert!(tokio_tungstenite::connect_async(req).await.is_err());
    t.stop().await;
}

/// `server.ws_max_clients` clients at once, a quarter of them (at least one) per user: one more
/// is refused with the API's 503 body and takes nothing; once one closes, its place is free
/// again.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn websocket_clients_past_the_limits_are_refused_until_one_closes() {
    use futures_util::StreamExt;
    use tokio_tungstenite::tungstenite::client::IntoClientRequest;
    let dir = temp_dir("ws-limit");
    let mut cfg = test_config(&dir, 100.0);
    cfg.server.ws_max_clients = 4; // one per user
    let t = spawn_app_with(cfg, dir).await;
    let mut tokens = vec![t.token.clone()];
    for (name, role) in [("vera", "viewer"), ("otto", "operator"), ("erin", "engineer"), ("olga", "viewer")] {
        tokens.push(t.add_user(name, role).await);
    }
    let url = t.base.replace("http://", "ws://") + "/api/v1/ws";
    let request = |token: &str| {
        let mut req = url.clone().into_client_request().unwrap();
        req.headers_mut().insert("authorization", format!("Bearer {token}").parse().unwrap());
        req
    };
    let refused = |e: tokio_tungstenite::tungstenite::Error| match e {
        tokio_tungstenite::tungstenite::Error::Http(r) => {
            let body: Value = serde_json::from_slice(r.body().as_deref().unwrap_or_default()).unwrap();
            (r.status().as_u16(), body)
        }
        other => panic!("not an HTTP refusal: {other}"),
    };
    let (mut a, _) = tokio_tungstenite::connect_async(request(&tokens[0])).await.unwrap();
    // The admin's share is taken: a second of theirs is refused, another user's is not.
    let (status, body) = refused(tokio_tungstenite::connect_async(request(&tokens[0])).await.unwrap_err());
    assert_eq!((status, &body["error"]["code"]), (503, &json!("unavailable")), "{body}");
    assert!(body["error"]["message"].as_str().unwrap().starts_with("admin holds 1 WebSocket connections"), "{body}");
    // A plain request (the dashboard asks why its socket was refused) gets the same answer,
    // not the missing upgrade's; with a place free, the missing upgrade's.
    let (s, v) = t.call(&tokens[0], reqwest::Method::GET, "/api/v1/ws", None).await;
    assert_eq!((s.as_u16(), &v["error"]["message"]), (503, &body["error"]["message"]), "{v}");
    let (s, v) = t.call(&tokens[1], reqwest::Method::GET, "/api/v1/ws", None).await;
    assert_error(s, &v, StatusCode::BAD_REQUEST, "upgrade");
    let mut others = Vec::new();
    for tok in &tokens[1..4] {
        others.push(tokio_tungstenite::connect_async(request(tok)).await.unwrap().0);
    }
    // All four places taken: a fifth user is refused by the overall limit.
    for _ in 0..2 {
        let (status, body) = refused(tokio_tungstenite::connect_async(request(&tokens[4])).await.unwrap_err());
        assert_eq!(status, 503, "{body}");
        assert!(body["error"]["message"].as_str().unwrap().contains("server.ws_max_clients allows"), "{body}");
    }
    let m = reqwest::get(t.url("/metrics")).await.unwrap().text().await.unwrap();
    assert!(m.lines().any(|l| l == "filmline_ws_clients 4"), "refusals counted as clients:\n{m}");
    // The first closes: its place is given back, and a new client gets its snapshot.
    a.close(None).await.unwrap();
    let mut c = None;
    for _ in 0..100 {
        match tokio_tungstenite::connect_async(request(&tokens[4])).await {
            Ok((ws, _)) => {
                c = Some(ws);
                break;
            }
            Err(e) => {
                assert_eq!(refused(e).0, 503);
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
        }
    }
    let mut c = c.expect("the closed client's place was never given back");
    let first: Value = serde_json::from_str(c.next().await.unwrap().unwrap().to_text().unwrap()).unwrap();
    assert_eq!(first["type"], "snapshot");
    drop(others);
    t.stop().await;
}

/// A WebSocket client that reads too slowly is resynchronised with a fresh snapshot, one that
/// stops reading is dropped after the send timeout; meanwhile the loop runs on time and a
/// normal client keeps getting every sample.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn slow_and_stuck_websocket_clients_are_resynced_or_dropped_never_waited_for() {
    use futures_util::StreamExt;
    use tokio_tungstenite::tungstenite::client::IntoClientRequest;
    // A small kernel send buffer per connection (the shipped 256 KiB takes minutes to fill at
    // test speed); the server logic under test is the same.
    let dir = temp_dir("ws-slow");
    let mut cfg = test_config(&dir, 2000.0);
    cfg.server.socket_send_buffer_bytes = 8192;
    let t = spawn_app_with(cfg, dir).await;
    let url = t.base.replace("http://", "ws://") + "/api/v1/ws";
    let request = || {
        let mut req = url.clone().into_client_request().unwrap();
        req.headers_mut().insert("authorization", format!("Bearer {}", t.token).parse().unwrap());
        req
    };
    // A small receive buffer, so the server's sends block after a few kilobytes.
    let small = || async {
        let sock = tokio::net::TcpSocket::new_v4().unwrap();
        sock.set_recv_buffer_size(4096).unwrap();
        let stream = sock.connect(t.base.trim_start_matches("http://").parse().unwrap()).await.unwrap();
        tokio_tungstenite::client_async(request(), stream).await.unwrap().0
    };
    let metric = |m: &str, name: &str| -> u64 {
        m.lines().find_map(|l| l.strip_prefix(&format!("{name} "))).and_then(|v| v.parse().ok()).unwrap_or(0)
    };
    let metrics = || async { reqwest::get(t.url("/metrics")).await.unwrap().text().await.unwrap() };
    let _stuck = small().await; // never read
    let mut slow = small().await;
    let (mut normal, _) = tokio_tungstenite::connect_async(request()).await.unwrap();

    // The slow client takes a message every 20 ms while the server produces hundreds a second.
    let mut resynced = false;
    for k in 0..750 {
        tokio::time::timeout(Duration::from_secs(5), slow.next()).await.unwrap().unwrap().unwrap();
        tokio::time::sleep(Duration::from_millis(20)).await;
        if k % 25 == 0 && metric(&metrics().await, "filmline_ws_resyncs_total") > 0 {
            resynced = true;
            break;
        }
    }
    assert!(resynced, "the slow client was never resynchronised");
    // Reading at full speed now, it gets the fresh snapshot marked as a resync.
    let mut saw = false;
    for _ in 0..20_000 {
        let m = tokio::time::timeout(Duration::from_secs(5), slow.next()).await.unwrap().unwrap().unwrap();
        let v: Value = serde_json::from_str(m.to_text().unwrap()).unwrap();
        if v["type"] == "snapshot" && v["resync"] == true {
            assert!(v["outer"]["mode"].is_string(), "{v}");
            // What follows it is newer, not the backlog it replaces.
            let at = v["t_ms"].as_i64().unwrap();
            loop {
                let m = tokio::time::timeout(Duration::from_secs(5), slow.next()).await.unwrap().unwrap().unwrap();
                let n: Value = serde_json::from_str(m.to_text().unwrap()).unwrap();
                if n["type"] == "sample" {
                    assert!(
                        n["t_ms"].as_i64().unwrap() >= at,
                        "a sample older than the resync snapshot: {n} after {at}"
                    );
                    break;
                }
            }
            saw = true;
            break;
        }
    }
    assert!(saw, "no resync snapshot reached the slow client");
    // The stuck one is dropped once a send has waited the timeout.
    let mut dropped = false;
    for _ in 0..100 {
        if metric(&metrics().await, "filmline_ws_dropped_total") > 0 {
            dropped = true;
            break;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    assert!(dropped, "the stuck client was never dropped");
    // The normal client still gets samples, and the loop never overran.
    let mut samples = 0;
    while samples < 3 {
        let m = tokio::time::timeout(Duration::from_secs(5), normal.next()).await.unwrap().unwrap().unwrap();
        let v: Value = serde_json::from_str(m.to_text().unwrap()).unwrap();
        if v["type"] == "sample" {
            samples += 1;
        }
    }
    // A loop that waited on a client would stall for the 2 s send timeout: at 2000× (a 7.5 ms
    // period) that skips about 260 ticks. A debug build sharing two cores with the rest of the
    // suite may be late by a tick or two on its own (seen once in CI), which is not what this
    // test is about, nor is a loaded CI machine's scheduling (20 ticks are 150 ms): half a wait
    // on a client is what is refused.
    let overruns = metric(&metrics().await, "filmline_loop_overruns_total");
    assert!(overruns < 130, "{overruns} ticks skipped: the loop waited on a client");
    t.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn restart_resumes_modes_setpoints_and_models_without_a_bump() {
    let dir = temp_dir("restart");
    let t = spawn_app_with(test_config(&dir, 1000.0), dir.clone()).await;
    t.wait_line(150.0).await; // one outer window, so the thin film is measured
    assert_eq!(t.put("/api/v1/loops/inner/mode", json!({"mode": "AUTO"})).await.0, StatusCode::OK);
    assert_eq!(t.put("/api/v1/loops/inner/mode", json!({"mode": "CAS"})).await.0, StatusCode::OK);
    assert_eq!(t.put("/api/v1/loops/outer/mode", json!({"mode": "AUTO"})).await.0, StatusCode::OK);
    assert_eq!(t.put("/api/v1/loops/outer/setpoint", json!({"value": 84.0})).await.0, StatusCode::OK);
    assert_eq!(t.put("/api/v1/loops/inner/tuning", json!({"lambda": 0.7})).await.0, StatusCode::OK);
    t.wait_line(1800.0).await;
    // Freeze the identifiers so the models can be compared across the restart.
    for lp in ["inner", "outer"] {
        let (s, v) = t
            .call(
                &t.token,
                reqwest::Method::PUT,
                &format!("/api/v1/loops/{lp}/identification"),
                Some(json!({"enabled": false})),
            )
            .await;
        assert_eq!(s, StatusCode::OK, "{v}");
    }
    let before = t.status().await;
    let dir = t.stop().await;
    let t = spawn_app_with(test_config(&dir, 1000.0), dir.clone()).await;
    // The modes come back once both gauges are measured again (one outer window).
    t.wait_line(200.0).await;
    let after = t.status().await;
    assert!(after["t_ms"].as_i64() > before["t_ms"].as_i64(), "line time continues");
    assert_eq!(after["loops"]["outer"]["mode"], "AUTO");
    assert_eq!(after["loops"]["inner"]["mode"], "CAS");
    assert_eq!(after["loops"]["outer"]["sp"], 84.0);
    assert_eq!(after["loops"]["inner"]["tuning"]["lambda"], 0.7);
    assert_eq!(after["loops"]["inner"]["model"]["identification"], false);
    assert_eq!(before["loops"]["inner"]["model"]["a"], after["loops"]["inner"]["model"]["a"]);
    assert_eq!(before["loops"]["outer"]["model"]["b"], after["loops"]["outer"]["model"]["b"]);
    let (v0, v1) =
        (before["line"]["speed_m_per_min"].as_f64().unwrap(), after["line"]["speed_m_per_min"].as_f64().unwrap());
    assert!((v0 - v1).abs() < 0.1, "speed bump on restart: {v0} → {v1}");
    let (w0, w1) = (
        before["loops"]["inner"]["working_sp"].as_f64().unwrap(),
        after["loops"]["inner"]["working_sp"].as_f64().unwrap(),
    );
    assert!((w0 - w1).abs() < 3.0, "thick-sheet setpoint bump on restart: {w0} → {w1}");
    let thin = after["line"]["thin_true_um"].as_f64().unwrap();
    assert!((thin - 84.0).abs() < 0.84, "thin film {thin} after restart");
    t.event_where("mode", |e| e["message"].as_str().unwrap_or("").starts_with("resumed after restart")).await;
    t.stop().await;
}

/// Loops whose setpoint tracks the measurement in MAN (`sp_tracks_pv`) are put back in their
/// modes after a restart with the setpoints they had, not the measurements: resuming is no
/// operator's switch to AUTO.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_restart_keeps_the_setpoints_of_loops_that_track_the_measurement() {
    let dir = temp_dir("restart-tracking");
    let config = |dir: &PathBuf| {
        let mut cfg = test_config(dir, 1000.0);
        cfg.cascade.outer.sp_tracks_pv = true;
        cfg.cascade.inner.sp_tracks_pv = true;
        cfg
    };
    let t = spawn_app_with(config(&dir), dir.clone()).await;
    t.wait_line(150.0).await;
    for (lp, mode) in [("inner", "AUTO"), ("inner", "CAS"), ("outer", "AUTO")] {
        let (s, v) = t.put(&format!("/api/v1/loops/{lp}/mode"), json!({ "mode": mode })).await;
        assert_eq!(s, StatusCode::OK, "{v}");
    }
    // A setpoint the film is not at when the line stops.
    assert_eq!(t.put("/api/v1/loops/outer/setpoint", json!({"value": 84.0})).await.0, StatusCode::OK);
    t.wait_line(30.0).await;
    let dir = t.stop().await;
    let t = spawn_app_with(config(&dir), dir.clone()).await;
    let after = t.status_until("the modes back", LONG_WAIT, |s| s["loops"]["outer"]["mode"] == "AUTO").await;
    assert_eq!(after["loops"]["inner"]["mode"], "CAS");
    assert_eq!(after["loops"]["outer"]["sp"], 84.0, "the saved setpoint, not the measurement");
    t.event_where("control", |e| {
        e["message"].as_str().is_some_and(|m| m.starts_with("outer setpoint back at its saved 84 after restart"))
    })
    .await;
    // The inner loop, in CAS, follows the outer loop: its own setpoint is not in force, and
    // nothing is said of it.
    let v = t.get("/api/v1/events?kind=control&limit=10000").await;
    let inner: Vec<_> =
        v.as_array().unwrap().iter().filter(|e| e["message"].as_str().unwrap().starts_with("inner setpoint")).collect();
    assert!(inner.is_empty(), "{inner:?}");
    // A setpoint well above the film, then a restart with the setpoint limits narrowed below
    // it: the setpoint put back is the saved one as the limits keep it, as the start-up note
    // says (the film, near 84, is not there when the loop takes it going to AUTO).
    assert_eq!(t.put("/api/v1/loops/outer/setpoint", json!({"value": 86.0})).await.0, StatusCode::OK);
    let dir = t.stop().await;
    let mut cfg = config(&dir);
    cfg.cascade.outer.sp_max = 85.5;
    let t = spawn_app_with(cfg, dir.clone()).await;
    let after = t.status_until("the modes back", LONG_WAIT, |s| s["loops"]["outer"]["mode"] == "AUTO").await;
    assert_eq!(after["loops"]["outer"]["sp"], 85.5, "the saved setpoint within the limits in force");
    t.event_where("control", |e| {
        e["message"].as_str().is_some_and(|m| m.starts_with("outer setpoint back at its saved 85.5 after restart"))
    })
    .await;
    t.stop().await;
}

/// A saved state the configuration no longer admits (here: the outer output limits outside the
/// narrowed thick-sheet setpoint range) is not used: the loops stay in MAN at the drum's speed,
/// nothing closes by itself, and the models are reported as configured ones.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_unusable_saved_state_starts_in_man_where_the_drum_is() {
    let dir = temp_dir("restart-unusable");
    let t = spawn_app_with(test_config(&dir, 1000.0), dir.clone()).await;
    t.wait_line(150.0).await;
    for (lp, mode) in [("inner", "AUTO"), ("inner", "CAS"), ("outer", "AUTO")] {
        let (s, v) = t.put(&format!("/api/v1/loops/{lp}/mode"), json!({ "mode": mode })).await;
        assert_eq!(s, StatusCode::OK, "{v}");
    }
    assert_eq!(t.put("/api/v1/loops/outer/setpoint", json!({"value": 80.0})).await.0, StatusCode::OK);
    t.wait_line(1200.0).await;
    let v0 = t.status().await["line"]["speed_m_per_min"].as_f64().unwrap();
    let dir = t.stop().await;
    // Outer limits in the file now that the saved ones do not overlap: no limits within both.
    let mut cfg = test_config(&dir, 1000.0);
    cfg.cascade.outer.out_min = 1260.0;
    cfg.cascade.outer.out_max = 1290.0;
    let t = spawn_app_with(cfg, dir.clone()).await;
    t.event_where("system", |e| e["message"].as_str().unwrap_or("").starts_with("saved control state not usable"))
        .await;
    t.wait_line(600.0).await;
    let s = t.status().await;
    assert_eq!((&s["loops"]["outer"]["mode"], &s["loops"]["inner"]["mode"]), (&json!("MAN"), &json!("MAN")));
    let v1 = s["line"]["speed_m_per_min"].as_f64().unwrap();
    assert!((v1 - v0).abs() < 0.05, "the drum moved by itself: {v0} → {v1}");
    assert_eq!(s["loops"]["outer"]["sp"], 85.0, "the configuration's setpoint");
    for lp in ["outer", "inner"] {
        assert_eq!(s["loops"][lp]["model"]["source"], "configured", "{}", s["loops"][lp]["model"]);
    }
    assert_eq!(s["commissioning"]["step"], "step1", "{}", s["commissioning"]);
    let modes = t.get("/api/v1/events?kind=mode").await;
    assert!(
        !modes.as_array().unwrap().iter().any(|e| e["message"].as_str().unwrap_or("").contains("after restart")),
        "{modes:#}"
    );
    t.stop().await;
}

/// Opening the cascade under an outer AUTO forces the outer loop to MAN: the operator's audit row
/// and a mode event say so, not only the inner loop's change.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_mode_request_that_moves_the_other_loop_says_so() {
    let t = spawn_app(1000.0).await;
    t.wait_line(150.0).await;
    for (lp, mode) in [("inner", "AUTO"), ("inner", "CAS"), ("outer", "AUTO")] {
        let (s, v) = t.put(&format!("/api/v1/loops/{lp}/mode"), json!({ "mode": mode })).await;
        assert_eq!(s, StatusCode::OK, "{v}");
    }
    let (s, v) = t.put("/api/v1/loops/inner/mode", json!({"mode": "AUTO"})).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    assert_eq!(t.status().await["loops"]["outer"]["mode"], "MAN");
    let row = t.event_where("operator", |e| e["action"] == "inner.mode" && e["old"] == "CAS").await;
    assert_eq!(row["new"], "AUTO (outer loop forced AUTO → MAN)", "{row}");
    t.event_where("mode", |e| e["message"] == "outer loop Auto → Man: the cascade opened").await;
    t.stop().await;
}

/// The configuration's output limits bound the loops': the API narrows within them, and limits
/// saved before the file was narrowed come back within the file's, said in a start-up event.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_configured_output_limits_bound_the_api_and_a_restart() {
    let dir = temp_dir("limits-envelope");
    let t = spawn_app_with(test_config(&dir, 1000.0), dir.clone()).await;
    let cfg = test_config(&dir, 1000.0).cascade.inner;
    let (s, v) = t.put("/api/v1/loops/inner/tuning", json!({"out_max": cfg.out_max + 5.0})).await;
    assert_error(s, &v, StatusCode::BAD_REQUEST, "out_max");
    let (s, v) = t.put("/api/v1/loops/inner/tuning", json!({"out_rate_max": cfg.out_rate_max * 2.0})).await;
    assert_error(s, &v, StatusCode::BAD_REQUEST, "out_rate_max");
    let (s, v) = t.put("/api/v1/loops/inner/tuning", json!({"out_max": cfg.out_max - 1.0})).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    t.wait_line(60.0).await;
    let dir = t.stop().await;
    // The drive's limit lowered in the file since: it wins over the saved limit.
    let mut narrowed = test_config(&dir, 1000.0);
    narrowed.cascade.inner.out_max = cfg.out_max - 3.0;
    let t = spawn_app_with(narrowed, dir.clone()).await;
    assert_eq!(t.status().await["loops"]["inner"]["out_max"].as_f64(), Some(cfg.out_max - 3.0));
    t.event_where("system", |e| e["message"].as_str().unwrap_or("").starts_with("inner output limits saved as")).await;
    t.stop().await;
}

/// The tuning preview of a loop's own model and tuning gives the unconstrained loop's control law
/// and margins, counted in the loop's samples, which the status says in seconds of line time;
/// a loop the model as plant would make unstable says so and gives no margins.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_tuning_preview_gives_the_margins_of_a_loop_in_its_own_samples() {
    use filmline::control::design::design;
    use filmline::control::{Carima, Constraints, GpcTuning};
    let dir = temp_dir("design-margins");
    let cfg = test_config(&dir, 1000.0);
    let t = spawn_app_with(cfg.clone(), dir.clone()).await;
    let s = t.status().await;
    assert_eq!(s["loops"]["inner"]["sample_s"].as_f64(), Some(cfg.cascade.inner_period_s));
    let outer_s = s["loops"]["outer"]["sample_s"].as_f64().unwrap();
    assert!((outer_s - cfg.cascade.outer_period_s).abs() < 1e-9, "outer sample {outer_s} s");
    let l = &s["loops"]["inner"];
    let (m, tu) = (&l["model"], &l["tuning"]);
    let body = json!({"a": m["a"], "b": m["b"], "delay": m["delay"], "n1": tu["n1"], "n2": tu["n2"],
        "nu": tu["nu"], "lambda": tu["lambda"], "alpha": tu["alpha"], "samples": 1});
    let (st, v) = t.call(&t.token, reqwest::Method::POST, "/api/v1/design", Some(body)).await;
    assert_eq!(st, StatusCode::OK, "{v}");
    let coef = |x: &Value| -> Vec<f64> { x.as_array().unwrap().iter().map(|c| c.as_f64().unwrap()).collect() };
    let model = Carima::new(&coef(&m["a"]), &coef(&m["b"]), m["delay"].as_u64().unwrap() as usize).unwrap();
    let tuning: GpcTuning = serde_json::from_value(tu.clone()).unwrap();
    let want = design(&model, tuning, Constraints::NONE, 1).unwrap();
    assert_eq!(v["controller"], serde_json::to_value(&want.controller).unwrap());
    assert_eq!(v["robustness"], serde_json::to_value(&want.robustness).unwrap());
    assert_eq!(v["below_guideline"], json!([]), "the shipped inner tuning on its starting model meets it");
    let r = &v["robustness"];
    assert_eq!(r["closed_loop_stable"], json!(true), "{r}");
    for k in ["gain_margin", "phase_margin_deg", "crossover_rad_per_sample", "modulus_margin"] {
        assert!(r[k].as_f64().is_some_and(f64::is_finite), "{k} in {r}");
    }
    assert!(r["delay_margin_samples"].as_u64().is_some(), "{r}");
    assert!(v["pi"].is_null(), "no PI asked for: {v}");
    // The loop's PI backup on the same model, for comparison; a bad PI is named under `pi`.
    let pi = &l["pi"];
    let mut body = json!({"a": m["a"], "b": m["b"], "delay": m["delay"], "n2": 4, "lambda": 0.5, "samples": 1,
        "pi": {"kc": pi["kc"], "ti_s": pi["ti_s"], "period_s": cfg.cascade.inner_period_s}});
    let (st, v) = t.call(&t.token, reqwest::Method::POST, "/api/v1/design", Some(body.clone())).await;
    assert_eq!(st, StatusCode::OK, "{v}");
    let pi_tuning: filmline::control::pid::PiTuning = serde_json::from_value(pi.clone()).unwrap();
    let want = filmline::control::design::pi_design(&model, pi_tuning, cfg.cascade.inner_period_s).unwrap();
    assert_eq!(v["pi"]["robustness"], serde_json::to_value(&want.robustness).unwrap());
    assert_eq!(v["pi"]["controller"]["r"], json!([1.0]));
    body["pi"]["ti_s"] = json!(0.0);
    let (st, v) = t.call(&t.token, reqwest::Method::POST, "/api/v1/design", Some(body.clone())).await;
    assert_error(st, &v, StatusCode::BAD_REQUEST, "pi.ti_s");
    body["pi"] = json!({"kc": 1.0, "ti_s": 60.0});
    let (st, v) = t.call(&t.token, reqwest::Method::POST, "/api/v1/design", Some(body)).await;
    assert_eq!(st, StatusCode::BAD_REQUEST, "{v}");
    assert!(v["error"]["message"].as_str().unwrap().contains("period_s"), "{v}");
    // One-step-ahead control of y = u(t−1) + 0.5 u(t−4) leaves P = 1 + 0.5 z⁻³, whose companion
    // matrix is the cyclic shape nalgebra's QR iterations can circle on for ever: answered.
    let (st, v) = t
        .call(
            &t.token,
            reqwest::Method::POST,
            "/api/v1/design",
            Some(json!({"a": [1.0], "b": [1.0, 0.0, 0.0, 0.5], "n2": 1, "lambda": 0.0, "samples": 1})),
        )
        .await;
    assert_eq!(st, StatusCode::OK, "{v}");
    let radius = v["robustness"]["pole_radius"].as_f64().unwrap();
    assert!((radius - 0.5_f64.powf(1.0 / 3.0)).abs() < 1e-9, "{v}");
    // One-step-ahead control (N1 = N2 = 1, λ = 0) of a plant with a zero outside the unit circle
    // (B = 1 + 2 z⁻¹) cancels that zero: y is on the setpoint from the first sample while u
    // doubles each sample. The preview says the loop is unstable, with no margins.
    let (st, v) = t
        .call(
            &t.token,
            reqwest::Method::POST,
            "/api/v1/design",
            Some(json!({"a": [1.0, -0.5], "b": [1.0, 2.0], "n2": 1, "lambda": 0.0, "samples": 4})),
        )
        .await;
    assert_eq!(st, StatusCode::OK, "{v}");
    assert_eq!(v["closed_loop"]["y"], json!([0.0, 1.0, 1.0, 1.0]));
    let r = &v["robustness"];
    assert_eq!(r["closed_loop_stable"], json!(false), "{r}");
    assert!((r["pole_radius"].as_f64().unwrap() - 2.0).abs() < 1e-9, "{r}");
    for k in ["gain_margin", "gain_margin_low", "phase_margin_deg", "delay_margin_samples", "modulus_margin"] {
        assert!(r[k].is_null(), "{k} in {r}");
    }
    t.stop().await;
}

/// A thick grade with the model frozen where it was: the inner loop's margins on its model still
/// meet the guideline, but at the point now, with the model moved there (more gain, more
/// transport delay), they do not: the covers row says why and the advisory is raised, saying
/// where; back at the model's point it clears.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_thick_sheet_past_what_the_tuning_covers_raises_the_margins_advisory_at_the_point_now() {
    let dir = temp_dir("margins-here");
    let t = spawn_app_with(test_config(&dir, 200.0), dir.clone()).await;
    let (st, v) = t.put("/api/v1/loops/inner/identification", json!({"enabled": false})).await;
    assert_eq!(st, StatusCode::OK, "{v}");
    let s = t
        .status_until("the inner coverage", LONG_WAIT, |s| s["loops"]["inner"]["margins"]["coverage"].is_object())
        .await;
    let thickest = s["loops"]["inner"]["margins"]["coverage"]["thickest"].clone();
    assert_eq!(thickest["bound"], "guideline", "{thickest}");
    let past = (thickest["thick_um"].as_f64().unwrap() + 60.0).round();
    let alarm = |s: &Value| s["alarms"].as_array().unwrap().iter().find(|a| a["id"] == "inner_margins").cloned();
    for (path, body) in [("mode", json!({"mode": "AUTO"})), ("setpoint", json!({"value": past}))] {
        let (st, v) = t.put(&format!("/api/v1/loops/inner/{path}"), body).await;
        assert_eq!(st, StatusCode::OK, "{v}");
    }
    let s = t.status_until("the advisory at the point now", LONG_WAIT, |s| alarm(s).is_some()).await;
    let m = &s["loops"]["inner"]["margins"];
    assert_eq!(m["below_guideline"], json!([]), "sound on its model: {m}");
    let text = alarm(&s).unwrap()["message"].as_str().unwrap().to_string();
    assert!(text.starts_with("inner loop's GPC margins at the point now ("), "{text}");
    assert!(text.contains("its model stands for 1040 µm at 30.0 m/min) below the usual guideline: "), "{text}");
    let s = t
        .status_until("short here", LONG_WAIT, |s| {
            s["loops"]["inner"]["margins"]["no_coverage"]["code"] == "short_here"
        })
        .await;
    assert_eq!(s["loops"]["inner"]["margins"]["coverage"], Value::Null);
    // Back at the model's point: clear.
    let (st, v) = t.put("/api/v1/loops/inner/setpoint", json!({"value": 1040.4})).await;
    assert_eq!(st, StatusCode::OK, "{v}");
    t.status_until("the advisory cleared", LONG_WAIT, |s| alarm(s).is_some_and(|a| a["state"] == "cleared_unacked"))
        .await;
    t.stop().await;
}

/// The live loops' margins: each loop's status carries the margins of the law in force on the
/// model in use (the preview's figures for the same model and tuning), recomputed when the
/// tuning changes; a tuning whose margins fall short of the usual guideline raises the
/// advisory alarm once the loop is closed, and a sound one clears it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn each_loop_shows_its_live_margins_and_thin_ones_raise_an_advisory_while_closed() {
    let dir = temp_dir("live-margins");
    let t = spawn_app_with(test_config(&dir, 200.0), dir.clone()).await;
    // The model holds still (frozen; in MAN it would not adapt anyway).
    let (st, v) = t.put("/api/v1/loops/inner/identification", json!({"enabled": false})).await;
    assert_eq!(st, StatusCode::OK, "{v}");
    let s = t
        .status_until("both loops' margins", LONG_WAIT, |s| {
            s["loops"]["inner"]["margins"].is_object() && s["loops"]["outer"]["margins"].is_object()
        })
        .await;
    for lp in ["inner", "outer"] {
        let l = &s["loops"][lp];
        let (m, tu) = (&l["model"], &l["tuning"]);
        let body = json!({"a": m["a"], "b": m["b"], "delay": m["delay"], "n1": tu["n1"], "n2": tu["n2"],
            "nu": tu["nu"], "lambda": tu["lambda"], "alpha": tu["alpha"], "samples": 1});
        let (st, d) = t.call(&t.token, reqwest::Method::POST, "/api/v1/design", Some(body)).await;
        assert_eq!(st, StatusCode::OK, "{d}");
        assert_eq!(l["margins"]["controller"], "gpc", "{lp}: {l}");
        assert_eq!(l["margins"]["robustness"], d["robustness"], "{lp}");
        assert_eq!(l["margins"]["below_guideline"], json!([]), "{lp}");
        assert!(l["margins"]["basis_t_ms"].as_i64().is_some_and(|b| b <= s["t_ms"].as_i64().unwrap()), "{l}");
    }
    // The inner loop's law covers a range of thick-sheet thicknesses around the one made now, at
    // the throughput of now: what `control::operating` finds for this model and tuning, from the
    // point it gives (the simulated line's 15 m to gauge 1), within the loop's limits.
    for lp in ["inner", "outer"] {
        assert_eq!(s["loops"][lp]["margins"]["no_coverage"], Value::Null, "{lp}");
    }
    assert_eq!(s["loops"]["outer"]["margins"]["coverage"], Value::Null);
    let c = &s["loops"]["inner"]["margins"]["coverage"];
    let l = &s["loops"]["inner"];
    let num = |v: &Value| v.as_f64().unwrap_or_else(|| panic!("a number: {c}"));
    let point = |p: &Value| filmline::control::operating::OperatingPoint {
        thick_um: num(&p["thick_um"]),
        speed_m_per_min: num(&p["speed_m_per_min"]),
    };
    let (at, model_at) = (point(&c["at"]), point(&c["model_at"]));
    // The configured model stands for the loop's nominal point.
    assert_eq!(l["model"]["source"], "configured");
    assert_eq!((model_at.thick_um, model_at.speed_m_per_min), (1040.4, 30.0), "{c}");
    assert!((at.speed_m_per_min - num(&s["line"]["speed_m_per_min"])).abs() < 0.5, "{c}");
    assert!((at.thick_um - num(&l["sp"])).abs() < 30.0, "{c}");
    let floats = |v: &Value| -> Vec<f64> { v.as_array().unwrap().iter().map(num).collect() };
    let model = filmline::control::Carima::new(
        &floats(&l["model"]["a"]),
        &floats(&l["model"]["b"]),
        l["model"]["delay"].as_u64().unwrap() as usize,
    )
    .unwrap();
    let tuning: filmline::control::GpcTuning = serde_json::from_value(l["tuning"].clone()).unwrap();
    let law =
        filmline::control::Gpc::new(model.clone(), tuning, filmline::control::Constraints::NONE).unwrap().linear_law();
    let span = filmline::control::operating::Span {
        transport_m: 15.0,
        sample_s: 15.0,
        thick_um: [num(&l["sp_min"]), num(&l["sp_max"])],
        speed_m_per_min: [num(&l["out_min"]), num(&l["out_max"])],
    };
    let guideline = filmline::control::robust::Guideline::USUAL;
    let want = filmline::control::operating::coverage(&model, &law, guideline, model_at, at, span)
        .expect("the shipped tuning covers the point of now");
    assert_eq!(c, &serde_json::to_value(want).unwrap());
    assert!(num(&c["thinnest"]["thick_um"]) <= at.thick_um && at.thick_um <= num(&c["thickest"]["thick_um"]), "{c}");
    // Where it runs, for a preview of another tuning: a preview of this one covers what the
    // status says; a slower one (λ = 2) covers more on the thick side; the points checked by name.
    let op = &l["margins"]["operating"];
    assert_eq!((&op["at"], &op["model_at"], &op["transport_m"]), (&c["at"], &c["model_at"], &json!(15.0)), "{op}");
    let tu = &l["tuning"];
    let preview = |lambda: f64, coverage: Value| {
        json!({"a": l["model"]["a"], "b": l["model"]["b"], "delay": l["model"]["delay"], "n1": tu["n1"], "n2": tu["n2"],
            "nu": tu["nu"], "lambda": lambda, "alpha": tu["alpha"], "samples": 1, "coverage": coverage})
    };
    let limits = json!({"at": op["at"], "model_at": op["model_at"], "transport_m": op["transport_m"], "sample_s": l["sample_s"],
        "thick_um": [l["sp_min"], l["sp_max"]], "speed_m_per_min": [l["out_min"], l["out_max"]]});
    let (st, d) = t.call(&t.token, reqwest::Method::POST, "/api/v1/design", Some(preview(0.5, limits.clone()))).await;
    assert_eq!(st, StatusCode::OK, "{d}");
    assert_eq!((&d["coverage"], &d["no_coverage"]), (c, &Value::Null));
    let (st, d) = t.call(&t.token, reqwest::Method::POST, "/api/v1/design", Some(preview(2.0, limits.clone()))).await;
    assert_eq!(st, StatusCode::OK, "{d}");
    assert!(num(&d["coverage"]["thickest"]["thick_um"]) > num(&c["thickest"]["thick_um"]) + 20.0, "{}", d["coverage"]);
    let (st, d) = t.call(&t.token, reqwest::Method::POST, "/api/v1/design", Some(preview(0.5, Value::Null))).await;
    assert_eq!((st, &d["coverage"], &d["no_coverage"]), (StatusCode::OK, &Value::Null, &Value::Null), "{d}");
    for (key, v, field) in [
        ("transport_m", json!(0.0), "coverage.transport_m"),
        ("thick_um", json!([1300.0, 800.0]), "coverage.thick_um"),
        ("at", json!({"thick_um": 1040.0, "speed_m_per_min": -1.0}), "coverage.at.speed_m_per_min"),
        ("model_at", json!({"thick_um": 0.0, "speed_m_per_min": 30.0}), "coverage.model_at.thick_um"),
    ] {
        let mut bad = limits.clone();
        bad[key] = v;
        let (st, e) = t.call(&t.token, reqwest::Method::POST, "/api/v1/design", Some(preview(0.5, bad))).await;
        assert_error(st, &e, StatusCode::BAD_REQUEST, field);
    }
    // The same model loaded by hand stands for the point measured at its load, no longer the
    // nominal one.
    let m = &l["model"];
    let (st, v) = t.put("/api/v1/loops/inner/model", json!({"a": m["a"], "b": m["b"], "delay": m["delay"]})).await;
    assert_eq!((st, &v["source"]), (StatusCode::OK, &json!("loaded")), "{v}");
    let s2 = t
        .status_until("the model's point moved to the load's", LONG_WAIT, |s| {
            s["loops"]["inner"]["margins"]["coverage"]["model_at"]["thick_um"].as_f64().is_some_and(|h| h != 1040.4)
        })
        .await;
    let c2 = &s2["loops"]["inner"]["margins"]["coverage"];
    let loaded_at = point(&c2["model_at"]);
    assert!(
        (loaded_at.thick_um - at.thick_um).abs() < 30.0 && (loaded_at.speed_m_per_min - at.speed_m_per_min).abs() < 0.5,
        "{c2}"
    );
    // The historian keeps each loop's modulus margin, as the status gives it.
    t.wait_line(30.0).await;
    let s = t.status().await;
    let at = urlencode(s["time"].as_str().unwrap());
    t.stored_now().await;
    for lp in ["inner", "outer"] {
        let tag = format!("{lp}.modulus_margin");
        let h = t.get(&format!("/api/v1/history?tags={tag}&max_points=10000&to={at}")).await;
        let last = h["tags"][tag.as_str()]["points"].as_array().unwrap().last().cloned().expect("points");
        assert_eq!(last[1], s["loops"][lp]["margins"]["robustness"]["modulus_margin"], "{lp}: {last}");
    }
    // λ cut to 0.05 on the inner loop: short of the guideline, but no alarm while it is open.
    let (st, v) = t.put("/api/v1/loops/inner/tuning", json!({"lambda": 0.05})).await;
    assert_eq!(st, StatusCode::OK, "{v}");
    let s = t
        .status_until("the thin margins", LONG_WAIT, |s| {
            s["loops"]["inner"]["margins"]["below_guideline"].as_array().is_some_and(|b| !b.is_empty())
        })
        .await;
    let below = &s["loops"]["inner"]["margins"]["below_guideline"];
    assert!(below.as_array().unwrap().contains(&json!("gain_margin")), "{below}");
    assert_eq!(s["loops"]["inner"]["margins"]["coverage"], Value::Null, "short of the guideline now");
    assert_eq!(s["loops"]["inner"]["margins"]["no_coverage"]["code"], "short_here");
    t.wait_line(60.0).await;
    let alarm = |s: &Value| s["alarms"].as_array().unwrap().iter().find(|a| a["id"] == "inner_margins").cloned();
    assert_eq!(alarm(&t.status().await), None, "the loop is open");
    // A sound tuning, then AUTO at once: the thin margins of the tuning before are not judged.
    for (path, body) in [("tuning", json!({"lambda": 0.5})), ("mode", json!({"mode": "AUTO"}))] {
        let (st, v) = t.put(&format!("/api/v1/loops/inner/{path}"), body).await;
        assert_eq!(st, StatusCode::OK, "{v}");
    }
    t.wait_line(60.0).await;
    assert_eq!(alarm(&t.status().await), None, "judged on the tuning before");
    // Back to MAN, and the thin tuning closed: raised.
    for (path, body) in [("mode", json!({"mode": "MAN"})), ("tuning", json!({"lambda": 0.05}))] {
        let (st, v) = t.put(&format!("/api/v1/loops/inner/{path}"), body).await;
        assert_eq!(st, StatusCode::OK, "{v}");
    }
    let (st, v) = t.put("/api/v1/loops/inner/mode", json!({"mode": "AUTO"})).await;
    assert_eq!(st, StatusCode::OK, "{v}");
    let s = t.status_until("the margins alarm", LONG_WAIT, |s| alarm(s).is_some()).await;
    let a = alarm(&s).unwrap();
    assert_eq!((&a["severity"], &a["state"]), (&json!("low"), &json!("active_unacked")), "{a}");
    let text = a["message"].as_str().unwrap();
    assert!(
        text.starts_with("inner loop's GPC margins on its model below the usual guideline: gain margin ×"),
        "{text}"
    );
    // λ = 0.25 meets the guideline only just (gain margin 2.08, modulus margin 0.518): not
    // clear of it by the 5 % that returns the alarm to normal, so it stays (with the text it
    // was raised with).
    let (st, v) = t.put("/api/v1/loops/inner/tuning", json!({"lambda": 0.25})).await;
    assert_eq!(st, StatusCode::OK, "{v}");
    let s = t
        .status_until("λ = 0.25's margins", LONG_WAIT, |s| {
            s["loops"]["inner"]["margins"]["below_guideline"] == json!([])
        })
        .await;
    let gm = s["loops"]["inner"]["margins"]["robustness"]["gain_margin"].as_f64().unwrap();
    assert!((2.0..2.1).contains(&gm), "gain margin {gm}");
    t.wait_line(60.0).await;
    let held = alarm(&t.status().await).unwrap();
    assert_eq!(held["state"], "active_unacked", "{held}");
    assert_eq!(held["message"], a["message"]);
    // The paper's λ again: the margins clear the guideline, the alarm returns to normal.
    let (st, v) = t.put("/api/v1/loops/inner/tuning", json!({"lambda": 0.5})).await;
    assert_eq!(st, StatusCode::OK, "{v}");
    let s = t
        .status_until("the alarm cleared", LONG_WAIT, |s| alarm(s).is_some_and(|a| a["state"] == "cleared_unacked"))
        .await;
    assert_eq!(s["loops"]["inner"]["margins"]["below_guideline"], json!([]));
    assert_eq!(alarm(&s).unwrap()["message"], a["message"], "the text it was raised with");
    // From normal, λ = 0.25 raises nothing: the alarm is raised below the guideline itself.
    let (st, v) = t.call(&t.token, reqwest::Method::POST, "/api/v1/alarms/inner_margins/ack", None).await;
    assert_eq!(st, StatusCode::OK, "{v}");
    let (st, v) = t.put("/api/v1/loops/inner/tuning", json!({"lambda": 0.25})).await;
    assert_eq!(st, StatusCode::OK, "{v}");
    t.status_until("λ = 0.25's margins again", LONG_WAIT, |s| {
        s["loops"]["inner"]["margins"]["robustness"]["gain_margin"].as_f64().is_some_and(|g| g < 2.1)
    })
    .await;
    t.wait_line(60.0).await;
    assert_eq!(alarm(&t.status().await), None);
    // Raised again and acknowledged, it stays so across a restart: not cleared while the
    // margins are computed afresh and the loop is put back in AUTO (which would end it, and
    // raise it again unacknowledged).
    let (st, v) = t.put("/api/v1/loops/inner/tuning", json!({"lambda": 0.05})).await;
    assert_eq!(st, StatusCode::OK, "{v}");
    t.status_until("raised again", LONG_WAIT, |s| alarm(s).is_some()).await;
    let (st, v) = t.call(&t.token, reqwest::Method::POST, "/api/v1/alarms/inner_margins/ack", None).await;
    assert_eq!(st, StatusCode::OK, "{v}");
    let acked = alarm(&t.status().await).unwrap();
    assert_eq!(acked["state"], "active_acked", "{acked}");
    let dir = t.stop().await;
    let t = spawn_app_with(test_config(&dir, 200.0), dir.clone()).await;
    t.status_until("the loop back in AUTO with its margins", LONG_WAIT, |s| {
        s["loops"]["inner"]["mode"] == "AUTO" && s["loops"]["inner"]["margins"].is_object()
    })
    .await;
    t.wait_line(60.0).await;
    assert_eq!(alarm(&t.status().await), Some(acked), "re-raised or ended across the restart");
    t.stop().await;
}

/// An acknowledged margins alarm holds through a restart: the outer loop waits in MAN for a
/// full thin-film window before the resume puts it back in AUTO, and the alarm is judged as
/// that of a closed loop meanwhile (ended there and raised again, it would come back
/// unacknowledged).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_acknowledged_margins_alarm_holds_while_a_restart_puts_the_loop_back() {
    let dir = temp_dir("margins-restart");
    let t = spawn_app_with(test_config(&dir, 200.0), dir.clone()).await;
    t.wait_line(150.0).await; // one outer window, so the thin film is measured
    for (lp, mode) in [("inner", "AUTO"), ("inner", "CAS"), ("outer", "AUTO")] {
        let (st, v) = t.put(&format!("/api/v1/loops/{lp}/mode"), json!({"mode": mode})).await;
        assert_eq!(st, StatusCode::OK, "{lp} {mode}: {v}");
    }
    // The models hold still, so the margins are those of the tuning alone.
    for lp in ["inner", "outer"] {
        let (st, v) = t.put(&format!("/api/v1/loops/{lp}/identification"), json!({"enabled": false})).await;
        assert_eq!(st, StatusCode::OK, "{lp}: {v}");
    }
    // One-step-ahead-like outer tuning (N1 = 1, N2 = 3, λ = 0): gain margin 1.88.
    let (st, v) = t.put("/api/v1/loops/outer/tuning", json!({"n1": 1, "n2": 3, "lambda": 0.0})).await;
    assert_eq!(st, StatusCode::OK, "{v}");
    let alarm = |s: &Value| s["alarms"].as_array().unwrap().iter().find(|a| a["id"] == "outer_margins").cloned();
    let s = t.status_until("the outer margins alarm", LONG_WAIT, |s| alarm(s).is_some()).await;
    let text = alarm(&s).unwrap()["message"].as_str().unwrap().to_string();
    assert!(
        text.starts_with("outer loop's GPC margins on its model below the usual guideline: gain margin ×1.8"),
        "{text}"
    );
    let (st, v) = t.call(&t.token, reqwest::Method::POST, "/api/v1/alarms/outer_margins/ack", None).await;
    assert_eq!(st, StatusCode::OK, "{v}");
    let acked = alarm(&t.status().await).unwrap();
    assert_eq!(acked["state"], "active_acked", "{acked}");
    let dir = t.stop().await;
    // Slower after the restart, so the first status comes well inside the outer loop's wait
    // (one thin-film window: 3 s at 40×).
    let t = spawn_app_with(test_config(&dir, 40.0), dir.clone()).await;
    let first = t.status().await;
    assert_eq!(first["loops"]["outer"]["mode"], "MAN", "the outer loop waits for its window");
    t.status_until("the outer loop back in AUTO", LONG_WAIT, |s| s["loops"]["outer"]["mode"] == "AUTO").await;
    t.wait_line(60.0).await;
    assert_eq!(alarm(&t.status().await), Some(acked), "ended and raised again across the restart");
    t.stop().await;
}

/// The inner model's alarm: raised while the identifier's estimates fail the loop's checks (here
/// its gain beyond a bound set below the plant's), and its condition gone once identification
/// is frozen, so it clears and an acknowledgement ends it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_model_alarm_clears_when_identification_is_frozen() {
    let dir = temp_dir("model-alarm");
    let mut cfg = test_config(&dir, 1000.0);
    // The starting model (gain −0.8) passes; the plant's (about −1) does not.
    cfg.cascade.inner.checks.gain_max_abs = 0.9;
    let t = spawn_app_with(cfg, dir).await;
    t.wait_line(60.0).await;
    assert_eq!(t.put("/api/v1/loops/inner/mode", json!({"mode": "AUTO"})).await.0, StatusCode::OK);
    let (s, v) = t
        .call(
            &t.token,
            reqwest::Method::POST,
            "/api/v1/loops/inner/excitation",
            Some(json!({"amplitude_pct": 1.0, "duration_s": 3600.0})),
        )
        .await;
    assert_eq!(s, StatusCode::CREATED, "{v}");
    let alarm =
        |s: &serde_json::Value| s["alarms"].as_array().unwrap().iter().find(|a| a["id"] == "inner_model").cloned();
    let mut raised = None;
    for _ in 0..60 {
        t.wait_line(60.0).await;
        if let Some(a) = alarm(&t.status().await) {
            raised = Some(a);
            break;
        }
    }
    let raised = raised.expect("no inner_model alarm while the estimates fail the gain check");
    assert!(raised["message"].as_str().unwrap().contains("rejected"), "{raised}");
    let (s, v) = t.put("/api/v1/loops/inner/identification", json!({"enabled": false})).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    t.wait_line(30.0).await;
    let a = alarm(&t.status().await).expect("an unacknowledged alarm stays listed");
    assert_eq!(a["state"], "cleared_unacked", "{a}");
    let (s, v) = t.call(&t.token, reqwest::Method::POST, "/api/v1/alarms/inner_model/ack", None).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    t.wait_line(30.0).await;
    assert!(alarm(&t.status().await).is_none());
    t.stop().await;
}

/// Outer MAN over a closed cascade, its output (the thick-sheet setpoint) on the way to an
/// operator's target: after a restart it goes on there.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_outer_manual_target_is_still_the_target_after_a_restart() {
    let dir = temp_dir("restart-outer-man");
    let t = spawn_app_with(test_config(&dir, 1000.0), dir.clone()).await;
    t.wait_line(30.0).await;
    for (lp, mode) in [("inner", "AUTO"), ("inner", "CAS")] {
        let (s, v) = t.put(&format!("/api/v1/loops/{lp}/mode"), json!({ "mode": mode })).await;
        assert_eq!(s, StatusCode::OK, "{v}");
    }
    // 30 µm an outer sample: 150 µm take five of them (10 min); stopped after the first.
    let (s, v) = t.put("/api/v1/loops/outer/output", json!({"value": 1190.0})).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    t.wait_line(130.0).await;
    let dir = t.stop().await;
    let t = spawn_app_with(test_config(&dir, 1000.0), dir.clone()).await;
    t.event_where("mode", |e| e["message"].as_str().unwrap_or("").starts_with("resumed after restart")).await;
    t.wait_line(900.0).await;
    let s = t.status().await;
    assert_eq!((&s["loops"]["outer"]["mode"], &s["loops"]["inner"]["mode"]), (&json!("MAN"), &json!("CAS")));
    assert_eq!(s["loops"]["outer"]["out"], 1190.0, "{}", s["loops"]["outer"]);
    // Restarted again, slower: an operator who sets the thick sheet before the modes are back
    // has the last word, and the cascade closes there instead of walking back to the saved
    // target.
    let dir = t.stop().await;
    let t = spawn_app_with(test_config(&dir, 40.0), dir.clone()).await;
    let (s, v) = t.put("/api/v1/loops/inner/setpoint", json!({"value": 1000.0})).await;
    assert_eq!((s, &v["mode"]), (StatusCode::OK, &json!("MAN")), "{v}");
    t.event_where("control", |e| {
        e["message"] == "outer manual target 1190 not restored after restart (an operator set the inner setpoint first)"
    })
    .await;
    t.event_where("mode", |e| e["message"].as_str().unwrap_or("").starts_with("resumed after restart")).await;
    // Two outer samples (60 µm at the outer rate limit, had it gone back to 1190).
    t.wait_line(240.0).await;
    let s = t.status().await;
    assert_eq!(s["loops"]["inner"]["mode"], "CAS");
    assert_eq!(
        (s["loops"]["outer"]["out"].as_f64(), s["loops"]["inner"]["working_sp"].as_f64()),
        (Some(1000.0), Some(1000.0))
    );
    t.stop().await;
}

/// A drum speed set by hand in MAN is still the target after a restart.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_manual_drum_speed_is_still_the_target_after_a_restart() {
    let dir = temp_dir("restart-man");
    let t = spawn_app_with(test_config(&dir, 1000.0), dir.clone()).await;
    t.wait_line(30.0).await;
    assert_eq!(t.put("/api/v1/loops/inner/output", json!({"value": 36.0})).await.0, StatusCode::OK);
    t.wait_line(30.0).await;
    let dir = t.stop().await;
    let t = spawn_app_with(test_config(&dir, 1000.0), dir.clone()).await;
    // 0.6 m/min per sample from about 31: there within 10 samples.
    t.wait_line(300.0).await;
    let s = t.status().await;
    assert_eq!(s["loops"]["inner"]["out"], 36.0, "{}", s["loops"]["inner"]);
    assert!((s["line"]["speed_m_per_min"].as_f64().unwrap() - 36.0).abs() < 0.1, "{}", s["line"]);
    t.stop().await;
}

/// Until the saved modes are back (the outer loop waits for a measured thin film), an operator
/// who takes the drum speed by hand keeps it: the saved modes are not put back over it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_manual_output_before_the_modes_are_back_keeps_them_in_man() {
    let dir = temp_dir("restart-output");
    let t = spawn_app_with(test_config(&dir, 1000.0), dir.clone()).await;
    t.wait_line(150.0).await;
    for (lp, mode) in [("inner", "AUTO"), ("inner", "CAS"), ("outer", "AUTO")] {
        let (s, v) = t.put(&format!("/api/v1/loops/{lp}/mode"), json!({ "mode": mode })).await;
        assert_eq!(s, StatusCode::OK, "{v}");
    }
    t.wait_line(60.0).await;
    let dir = t.stop().await;
    // Slower, so the first outer window (2 min of line) takes a few seconds.
    let t = spawn_app_with(test_config(&dir, 40.0), dir.clone()).await;
    let (s, v) = t.put("/api/v1/loops/inner/output", json!({"value": 31.0})).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    let e = t
        .event_where("mode", |e| {
            e["message"]
                == "saved modes (outer AUTO, inner CAS) not resumed after restart (an operator set the inner output first)"
        })
        .await;
    assert!(e["user"].is_null(), "{e}");
    t.wait_line(150.0).await;
    let st = t.status().await;
    assert_eq!((&st["loops"]["outer"]["mode"], &st["loops"]["inner"]["mode"]), (&json!("MAN"), &json!("MAN")));
    assert_eq!(st["loops"]["inner"]["out"], 31.0, "{}", st["loops"]["inner"]);
    t.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_excitation_identifies_the_inner_loop_ends_on_time_or_on_an_operator_and_is_never_saved_excited() {
    let dir = temp_dir("excitation");
    let t = spawn_app_with(test_config(&dir, 1000.0), dir.clone()).await;
    let operator = t.add_user("otto", "operator").await;
    use reqwest::Method as M;
    let start = |a: f64, d: f64| json!({"amplitude_pct": a, "duration_s": d});
    t.wait_line(60.0).await;
    let (s, v) = t.call(&t.token, M::POST, "/api/v1/loops/inner/excitation", Some(start(1.0, 1800.0))).await;
    assert_error(s, &v, StatusCode::CONFLICT, "mode");
    assert!(v["error"]["message"].as_str().unwrap().contains("must be in AUTO"), "{v}");
    assert_eq!(t.put("/api/v1/loops/inner/mode", json!({"mode": "AUTO"})).await.0, StatusCode::OK);
    let (s, v) = t.put("/api/v1/loops/inner/identification", json!({"enabled": true, "reset": true})).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    let before = t.status().await;
    let base = before["loops"]["inner"]["sp"].as_f64().unwrap();
    let configured = before["loops"]["inner"]["model"].clone();
    for (body, field) in [
        (start(0.0, 1800.0), "amplitude_pct"),
        (start(10.0, 1800.0), "amplitude_pct"),
        (start(1.0, 60.0), "duration_s"),
        (json!({"amplitude_pct": 1.0, "duration_s": 1800.0, "min_hold_s": 5.0}), "min_hold_s"),
        (json!({"amplitude_pct": 1.0, "duration_s": 1800.0, "hold": 5.0}), "hold"),
        (json!({"duration_s": 1800.0}), "amplitude_pct"),
    ] {
        let (s, v) = t.call(&t.token, M::POST, "/api/v1/loops/inner/excitation", Some(body.clone())).await;
        assert_error(s, &v, StatusCode::BAD_REQUEST, field);
    }
    // The dashboard takes the length in minutes: the limit is said in both.
    let (s, v) = t.call(&t.token, M::POST, "/api/v1/loops/inner/excitation", Some(start(1.0, 1e6))).await;
    assert_error(s, &v, StatusCode::BAD_REQUEST, "duration_s");
    assert_eq!(v["error"]["message"], "must be finite and at most 86400 s (1440 min)", "{v}");
    let (s, v) = t.call(&t.token, M::POST, "/api/v1/loops/outer/excitation", Some(start(0.5, 3600.0))).await;
    assert_error(s, &v, StatusCode::CONFLICT, "mode");
    let (s, v) = t.call(&t.token, M::DELETE, "/api/v1/loops/inner/excitation", None).await;
    assert_error(s, &v, StatusCode::CONFLICT, "loop");
    for path in ["/api/v1/loops/inner/excitation"] {
        let (s, _) = t.call(&operator, M::POST, path, Some(start(1.0, 1800.0))).await;
        assert_eq!(s, StatusCode::FORBIDDEN);
        let (s, _) = t.call(&operator, M::DELETE, path, None).await;
        assert_eq!(s, StatusCode::FORBIDDEN);
    }
    // Frozen identification: nothing to excite for.
    t.put("/api/v1/loops/inner/identification", json!({"enabled": false})).await;
    let (s, v) = t.call(&t.token, M::POST, "/api/v1/loops/inner/excitation", Some(start(1.0, 1800.0))).await;
    assert_error(s, &v, StatusCode::CONFLICT, "identification");
    t.put("/api/v1/loops/inner/identification", json!({"enabled": true})).await;
    let now = t.status().await;
    assert!(now["excitation"].is_null(), "refusals started nothing");
    assert_eq!(now["loops"]["inner"]["sp"], base);

    // The design office's model put back by hand (the same as configured): then the experiment
    // identifies the line's own, and the source says so.
    let (s, v) = t.put("/api/v1/loops/inner/model", json!({"a": configured["a"], "b": configured["b"]})).await;
    assert_eq!((s, &v["source"]), (StatusCode::OK, &json!("loaded")), "{v}");
    // Step 1 of the commissioning with a PRBS of ±1 % for 30 min.
    let (s, v) = t.call(&t.token, M::POST, "/api/v1/loops/inner/excitation", Some(start(1.0, 1800.0))).await;
    assert_eq!(s, StatusCode::CREATED, "{v}");
    assert_eq!(v["loop"], "inner");
    assert_eq!(v["base_sp"], base);
    assert_eq!(v["min_hold_s"], 45.0);
    assert_eq!(v["ends_ms"].as_i64().unwrap() - v["started_ms"].as_i64().unwrap(), 1_800_000);
    // Excited from the answer on.
    let level = v["level"].as_f64().unwrap();
    assert!(level == 1.0 || level == -1.0, "{v}");
    assert_eq!(t.status().await["loops"]["inner"]["sp"], base * (1.0 + 0.01 * level));
    let (s, v) = t.call(&t.token, M::POST, "/api/v1/loops/outer/excitation", Some(start(0.5, 3600.0))).await;
    assert_error(s, &v, StatusCode::CONFLICT, "loop");
    // No model can be loaded into the loop the experiment identifies.
    let (s, v) = t.put("/api/v1/loops/inner/model", json!({"a": configured["a"], "b": configured["b"]})).await;
    assert_error(s, &v, StatusCode::CONFLICT, "loop");
    t.event_where("operator", |e| e["action"] == "inner.excitation" && e["result"] == "ok").await;
    t.wait_line(600.0).await;
    let mid = t.status().await;
    let sp = mid["loops"]["inner"]["sp"].as_f64().unwrap();
    assert!((sp - base * 0.99).abs() < 1e-9 || (sp - base * 1.01).abs() < 1e-9, "excited setpoint {sp}");
    assert!(mid["excitation"]["switches"].as_u64().unwrap() > 2, "{:#}", mid["excitation"]);
    let done = t.status_until("the excitation to end", LONG_WAIT, |s| s["excitation"].is_null()).await;
    // A planned deviation: the thick-sheet deviation alarm stayed quiet all through, and while
    // the loop came back to the base after it.
    t.wait_line(150.0).await;
    let alarms = t.get("/api/v1/events?kind=alarm&limit=10000").await;
    assert!(
        !alarms.as_array().unwrap().iter().any(|e| e["message"].as_str().unwrap_or("").contains("thick_deviation")),
        "{alarms:#}"
    );
    assert_eq!(done["loops"]["inner"]["sp"], base, "setpoint back to its base");
    t.event_where("control", |e| {
        e["message"].as_str().unwrap_or("").starts_with("excitation on the inner loop ended: completed after 1800 s")
    })
    .await;
    let m = &done["loops"]["inner"]["model"];
    assert_eq!(m["source"], "identified", "{m:#}");
    assert_ne!(m["b"], configured["b"]);
    let gain = m["gain"].as_f64().unwrap();
    // The line's gain: h ∝ 1/v, so −1 %/% at the nominal point (the configured model says −0.8).
    assert!((-1.15..-0.85).contains(&gain), "identified gain {gain}, configured {}", configured["gain"]);
    let h = t.get("/api/v1/history?tags=inner.sp&max_points=10000").await;
    let sps: Vec<f64> =
        h["tags"]["inner.sp"]["points"].as_array().unwrap().iter().map(|p| p[1].as_f64().unwrap()).collect();
    assert!(sps.iter().any(|&v| v < base * 0.995) && sps.iter().any(|&v| v > base * 1.005), "both levels logged");

    // An operator's setpoint ends it and stays.
    let (s, _) = t.call(&t.token, M::POST, "/api/v1/loops/inner/excitation", Some(start(1.0, 1800.0))).await;
    assert_eq!(s, StatusCode::CREATED);
    t.wait_line(100.0).await;
    let (s, v) = t.call(&operator, M::PUT, "/api/v1/loops/inner/setpoint", Some(json!({"value": 1035.0}))).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    let s1 = t.status().await;
    assert!(s1["excitation"].is_null());
    assert_eq!(s1["loops"]["inner"]["sp"], 1035.0);
    t.event_where("control", |e| e["message"].as_str().unwrap_or("").contains("an operator set the setpoint")).await;

    // A stop request ends it, back to the base.
    let (s, _) = t.call(&t.token, M::POST, "/api/v1/loops/inner/excitation", Some(start(2.0, 1800.0))).await;
    assert_eq!(s, StatusCode::CREATED);
    t.wait_line(100.0).await;
    let (s, v) = t.call(&t.token, M::DELETE, "/api/v1/loops/inner/excitation", None).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    assert_eq!(v["sp"], 1035.0);
    t.event_where("operator", |e| {
        e["action"] == "inner.excitation"
            && e["new"] == "off"
            && e["old"].as_str().unwrap_or("").starts_with("inner: ±2 % around 1035 for 1800 s, hold 45 s")
    })
    .await;

    // Closing the cascade ends it first, so the cascade takes over the base, not an excited value.
    let (s, _) = t.call(&t.token, M::POST, "/api/v1/loops/inner/excitation", Some(start(2.0, 1800.0))).await;
    assert_eq!(s, StatusCode::CREATED);
    assert_ne!(t.status().await["loops"]["inner"]["sp"], 1035.0);
    let (s, v) = t.put("/api/v1/loops/inner/mode", json!({"mode": "CAS"})).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    assert!(t.status().await["excitation"].is_null());
    t.wait_line(30.0).await; // the working setpoint is the last tick's
    let cas = t.status().await;
    assert_eq!(cas["loops"]["inner"]["working_sp"], 1035.0, "{:#}", cas["loops"]["inner"]);
    t.event_where("control", |e| e["message"].as_str().unwrap_or("").contains("the loop went to CAS")).await;
    assert_eq!(t.put("/api/v1/loops/inner/mode", json!({"mode": "AUTO"})).await.0, StatusCode::OK);

    // A switch to the PI backup freezes identification, which ends it.
    let (s, _) = t.call(&t.token, M::POST, "/api/v1/loops/inner/excitation", Some(start(2.0, 1800.0))).await;
    assert_eq!(s, StatusCode::CREATED);
    assert_eq!(t.put("/api/v1/algorithm", json!({"algorithm": "pi"})).await.0, StatusCode::OK);
    // At once, not at the next tick (a switch back before it would have kept it running).
    let pi = t.status().await;
    assert!(pi["excitation"].is_null(), "{}", pi["excitation"]);
    assert_eq!(pi["loops"]["inner"]["sp"], 1035.0);
    t.event_where("control", |e| e["message"].as_str().unwrap_or("").contains("identification was frozen")).await;
    assert_eq!(t.put("/api/v1/algorithm", json!({"algorithm": "gpc"})).await.0, StatusCode::OK);
    // So does freezing identification.
    let (s, _) = t.call(&t.token, M::POST, "/api/v1/loops/inner/excitation", Some(start(2.0, 1800.0))).await;
    assert_eq!(s, StatusCode::CREATED);
    let (s, v) = t.put("/api/v1/loops/inner/identification", json!({"enabled": false})).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    let frozen = t.status().await;
    assert!(frozen["excitation"].is_null(), "{}", frozen["excitation"]);
    assert_eq!(frozen["loops"]["inner"]["sp"], 1035.0);
    assert_eq!(t.put("/api/v1/loops/inner/identification", json!({"enabled": true})).await.0, StatusCode::OK);

    // A restart in the middle of one: the saved setpoint is the base, and it does not resume.
    let (s, _) = t.call(&t.token, M::POST, "/api/v1/loops/inner/excitation", Some(start(2.0, 1800.0))).await;
    assert_eq!(s, StatusCode::CREATED);
    let excited = t.status_until("an excited setpoint", LONG_WAIT, |s| s["loops"]["inner"]["sp"] != 1035.0).await;
    assert!(!excited["excitation"].is_null());
    let dir = t.stop().await;
    let t = spawn_app_with(test_config(&dir, 1000.0), dir.clone()).await;
    t.wait_line(60.0).await;
    let after = t.status().await;
    assert!(after["excitation"].is_null());
    assert_eq!(after["loops"]["inner"]["sp"], 1035.0);
    assert_eq!(after["loops"]["inner"]["mode"], "AUTO");

    // Leaving AUTO ends it, back to the base.
    let (s, _) = t.call(&t.token, M::POST, "/api/v1/loops/inner/excitation", Some(start(2.0, 1800.0))).await;
    assert_eq!(s, StatusCode::CREATED);
    t.status_until("an excited setpoint", LONG_WAIT, |s| s["loops"]["inner"]["sp"] != 1035.0).await;
    assert_eq!(t.put("/api/v1/loops/inner/mode", json!({"mode": "MAN"})).await.0, StatusCode::OK);
    let s2 = t.status_until("the excitation to end", LONG_WAIT, |s| s["excitation"].is_null()).await;
    assert_eq!(s2["loops"]["inner"]["sp"], 1035.0);
    t.event_where("control", |e| e["message"].as_str().unwrap_or("").contains("the loop went to MAN")).await;
    t.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_production_report_of_a_period_uses_the_logged_samples() {
    // 500×: a tick every 30 ms, which a debug build sharing two cores with the suite keeps up
    // with (at 2000×, 7.5 ms, it skipped a sixth of the ticks once, and the count below is of
    // the samples logged).
    let t = spawn_app(500.0).await;
    t.wait_line(60.0).await;
    assert_eq!(t.put("/api/v1/loops/inner/mode", json!({"mode": "AUTO"})).await.0, StatusCode::OK);
    t.wait_line(1800.0).await;
    // A 2 % thicker sheet: the thick sheet is off its new setpoint until the loop has moved the drum.
    assert_eq!(t.put("/api/v1/loops/inner/setpoint", json!({"value": 1061.2})).await.0, StatusCode::OK);
    let (s, _) = t.put("/api/v1/loops/inner/setpoint", json!({"value": 5000.0})).await;
    assert_eq!(s, StatusCode::BAD_REQUEST);
    t.wait_line(1800.0).await;
    // From before the start to a minute ago (so the historian has every sample of it): the run's
    // 3660 s of line time less that minute.
    let now = t.status().await["t_ms"].as_i64().unwrap();
    let (from, to) = (filmline::api::rfc3339(now - 2 * 3_600_000), filmline::api::rfc3339(now - 60_000));
    // Every read below of [from, to) sees the same rows.
    t.stored_through(now).await;
    let q = format!("from={}&to={}", urlencode(&from), urlencode(&to));
    let r = t.get(&format!("/api/v1/report?{q}")).await;
    assert_eq!(r["from"], from.as_str());
    // The period reaches back before the history: the samples found say so.
    assert!(r["first_sample"].as_str().unwrap() > from.as_str() && r["last_sample"].as_str().unwrap() < to.as_str());
    let n = r["samples"].as_u64().unwrap();
    assert!((230..=280).contains(&n), "{n} samples in about 3600 s of 15 s ticks: {r:#}");
    let inner = &r["modes"]["inner"];
    let total = inner["MAN"].as_f64().unwrap() + inner["AUTO"].as_f64().unwrap() + inner["CAS"].as_f64().unwrap();
    assert!((total - 1.0).abs() < 1e-9 && inner["AUTO"].as_f64().unwrap() > 0.8, "{inner}");
    assert_eq!(r["modes"]["outer"]["MAN"], 1.0);
    assert_eq!(r["cascade_closed"], 0.0);
    let thick = &r["thick"];
    let within = thick["within_1pct"].as_f64().unwrap();
    assert!(within > 0.9 && within < 1.0, "the setpoint step shows: {thick}");
    assert!(thick["samples"].as_u64().unwrap() as f64 >= 0.95 * n as f64, "{thick}");
    assert!(thick["mv"].is_null(), "no benchmark over a period");
    assert!(r["thin"]["samples"].as_u64().unwrap() > 0);
    assert!(r["speed_travel_m_per_min"].as_f64().unwrap() > 0.55, "{r:#}");
    assert!(r["events"]["by_kind"]["operator"].as_i64().unwrap() >= 2, "{:#}", r["events"]);
    assert!(r["events"]["rejected"].as_i64().unwrap() >= 1, "{:#}", r["events"]);
    // The same numbers as the logged samples give.
    let h = t.get(&format!("/api/v1/history?tags=inner.pv,inner.sp&max_points=10000&{q}")).await;
    let col = |tag: &str| -> Vec<(i64, f64)> {
        h["tags"][tag]["points"]
            .as_array()
            .unwrap()
            .iter()
            .map(|p| (p[0].as_i64().unwrap(), p[1].as_f64().unwrap()))
            .collect()
    };
    let (pv, sp) = (col("inner.pv"), col("inner.sp"));
    let hm = t.get(&format!("/api/v1/history?tags=inner.mode&max_points=10000&{q}")).await;
    let modes: Vec<f64> =
        hm["tags"]["inner.mode"]["points"].as_array().unwrap().iter().map(|p| p[1].as_f64().unwrap()).collect();
    assert_eq!(modes.len() as u64, n);
    let auto = modes.iter().filter(|&&m| m == 1.0).count() as f64 / modes.len() as f64;
    assert!((auto - inner["AUTO"].as_f64().unwrap()).abs() < 1e-12);
    let devs: Vec<f64> =
        pv.iter().filter_map(|(t, v)| sp.iter().find(|(ts, _)| ts == t).map(|(_, s)| 100.0 * (v - s) / s)).collect();
    assert_eq!(devs.len() as u64, thick["samples"].as_u64().unwrap());
    let mean = devs.iter().sum::<f64>() / devs.len() as f64;
    assert!((mean - thick["mean_err_pct"].as_f64().unwrap()).abs() < 1e-9, "{mean} vs {thick}");
    let inside = devs.iter().filter(|d| d.abs() <= 1.0).count() as f64 / devs.len() as f64;
    assert!((inside - within).abs() < 1e-12);
    let early = filmline::api::rfc3339(now - 3 * 3_600_000);
    let none = t.get(&format!("/api/v1/report?from={}&to={}", urlencode(&early), urlencode(&from))).await;
    assert_eq!((none["samples"].as_u64(), none["first_sample"].is_null()), (Some(0), true), "{none:#}");
    // The default period is the last 8 h (a shift), here the whole run.
    // (The samples after `to` may still be in the writer's buffer: the first sample says it.)
    let all = t.get("/api/v1/report").await;
    assert!(all["samples"].as_u64().unwrap() >= n, "{all:#}");
    assert_eq!(all["first_sample"], r["first_sample"]);
    use reqwest::Method as M;
    for (path, field) in [
        (format!("/api/v1/report?from={}&to={}", urlencode(&to), urlencode(&from)), "to"),
        (format!("/api/v1/report?from=1970-01-01T00:00:00Z&to={}", urlencode(&to)), "from"),
        ("/api/v1/report?from=yesterday".to_string(), "from"),
        // Past now with `to` left to its default (now): the field sent is the one at fault.
        ("/api/v1/report?from=2999-01-01T00:00:00Z".to_string(), "from"),
        ("/api/v1/history?tags=outer.pv&from=2999-01-01T00:00:00Z".to_string(), "from"),
    ] {
        let (s, v) = t.call(&t.token, M::GET, &path, None).await;
        assert_error(s, &v, StatusCode::BAD_REQUEST, field);
    }
    let (s, v) = t.call(&t.token, M::GET, "/api/v1/report?shift=1", None).await;
    assert_eq!(s, StatusCode::BAD_REQUEST, "{v}");
    t.stop().await;
}

/// Largest step of the drum-speed command between consecutive samples over the last hour of line
/// time (raw samples: 240 of them).
async fn largest_speed_step(t: &TestApp) -> f64 {
    t.stored_now().await;
    let v = t.get("/api/v1/history?tags=inner.out&max_points=10000").await;
    let pts: Vec<f64> =
        v["tags"]["inner.out"]["points"].as_array().unwrap().iter().map(|p| p[1].as_f64().unwrap()).collect();
    assert!(pts.len() > 150, "{} samples in the last hour", pts.len());
    pts.windows(2).map(|w| (w[1] - w[0]).abs()).fold(0.0, f64::max)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn switching_to_the_pi_backup_and_back_is_bumpless_audited_and_survives_a_restart() {
    let dir = temp_dir("algorithm");
    let t = spawn_app_with(test_config(&dir, 1000.0), dir.clone()).await;
    t.wait_line(150.0).await;
    for (lp, mode) in [("inner", "AUTO"), ("inner", "CAS"), ("outer", "AUTO")] {
        assert_eq!(t.put(&format!("/api/v1/loops/{lp}/mode"), json!({"mode": mode})).await.0, StatusCode::OK);
    }
    t.wait_line(1800.0).await;
    // The engineer froze the outer model before the switch: back on GPC it stays frozen.
    assert_eq!(t.put("/api/v1/loops/outer/identification", json!({"enabled": false})).await.0, StatusCode::OK);
    let before = t.status().await;
    assert_eq!(before["algorithm"], "gpc");
    assert!(before["loops"]["inner"]["performance"]["collected"].as_u64().unwrap() > 0, "{before:#}");

    let (s, v) = t.put("/api/v1/algorithm", json!({"algorithm": "pi"})).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    assert_eq!(v["algorithm"], "pi");
    // The models at the switch (the inner one may have moved on since `before`).
    let at_switch = v.clone();
    for lp in ["inner", "outer"] {
        let l = &v["loops"][lp];
        // SIMC from the model in use: the sign of the process gain, a positive integral time.
        let (kc, gain) = (l["pi"]["kc"].as_f64().unwrap(), l["model"]["gain"].as_f64().unwrap());
        assert!(kc * gain > 0.0 && l["pi"]["ti_s"].as_f64().unwrap() > 0.0, "{lp}: {l:#}");
        assert_eq!(l["model"]["identification"], false, "a fixed PI freezes identification");
        assert_eq!(l["mode"], before["loops"][lp]["mode"], "modes are kept");
        // The benchmark window starts again: GPC samples are not PI's.
        assert_eq!(l["performance"]["collected"], 0, "{lp}");
        assert!(l["performance"]["benchmark"].is_null());
    }
    t.event_where("operator", |e| {
        e["action"] == "algorithm" && e["old"] == "gpc" && e["new"] == "pi (identification frozen on both loops)"
    })
    .await;
    t.wait_line(1200.0).await;
    let after = t.status().await;
    assert_eq!(after["algorithm"], "pi");
    let thin = after["line"]["thin_true_um"].as_f64().unwrap();
    assert!((thin - 85.0).abs() < 0.85, "thin film {thin} on the PI backup");
    // Bumpless: over the hour around the switch the speed never moved by more than a sixth of
    // the rate limit (0.6 m/min) in one sample.
    let step = largest_speed_step(&t).await;
    assert!(step < 0.1, "speed step {step} m/min after the switch");

    // The choice survives a restart, with the same PI tuning.
    let dir = t.stop().await;
    let t = spawn_app_with(test_config(&dir, 1000.0), dir.clone()).await;
    t.wait_line(200.0).await;
    let restarted = t.status().await;
    assert_eq!(restarted["algorithm"], "pi");
    for lp in ["inner", "outer"] {
        assert_eq!(restarted["loops"][lp]["pi"], after["loops"][lp]["pi"], "{lp}");
        assert_eq!(restarted["loops"][lp]["mode"], after["loops"][lp]["mode"], "{lp}");
    }

    // On PI the engineer decides the inner model shall stay frozen too, back on GPC.
    assert_eq!(t.put("/api/v1/loops/inner/identification", json!({"enabled": false})).await.0, StatusCode::OK);
    // Identification asked for on PI does not run there (an estimate would reach no controller):
    // it is what the loop does back on GPC. (Asked off again below.)
    assert_eq!(t.put("/api/v1/loops/outer/identification", json!({"enabled": true})).await.0, StatusCode::OK);
    // (Long enough for the outer window, restarted with the modes resumed, to settle: its delay
    // and N2, 10 outer samples, 1200 s.)
    t.wait_line(1300.0).await;
    let on_pi = t.status().await;
    assert_eq!(on_pi["loops"]["outer"]["model"]["identification"], false, "{}", on_pi["loops"]["outer"]["model"]);
    // What it does back on GPC is shown: on for the outer loop now, off for the inner.
    assert_eq!(on_pi["loops"]["outer"]["model"]["identification_on_gpc"], true);
    assert_eq!(on_pi["loops"]["inner"]["model"]["identification_on_gpc"], false);
    // A model loaded re-tunes the PI; new tuning is another controller too: that loop's
    // benchmark window starts again, the other's goes on.
    assert!(on_pi["loops"]["inner"]["performance"]["collected"].as_u64().unwrap() > 0, "{on_pi:#}");
    assert!(on_pi["loops"]["outer"]["performance"]["collected"].as_u64().unwrap() > 0, "{on_pi:#}");
    // (The line runs on meanwhile: at most one sample a tick since the request.)
    let collected = |s: &Value, lp: &str| s["loops"][lp]["performance"]["collected"].as_u64().unwrap();
    let tick = |s: &Value| s["tick"].as_u64().unwrap();
    let m = &on_pi["loops"]["inner"]["model"];
    let asked = tick(&t.status().await);
    let (s, v) = t.put("/api/v1/loops/inner/model", json!({"a": m["a"], "b": m["b"], "delay": m["delay"]})).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    let loaded = t.status().await;
    assert!(collected(&loaded, "inner") <= tick(&loaded) - asked, "{:#}", loaded["loops"]["inner"]["performance"]);
    assert!(collected(&loaded, "outer") > 0, "{loaded:#}");
    // On PI a GPC weight reaches no running controller: the window goes on; an output limit
    // does reach it.
    let lambda = loaded["loops"]["outer"]["tuning"]["lambda"].as_f64().unwrap();
    let kept = collected(&t.status().await, "outer");
    assert_eq!(t.put("/api/v1/loops/outer/tuning", json!({"lambda": lambda + 0.1})).await.0, StatusCode::OK);
    assert!(collected(&t.status().await, "outer") >= kept, "a GPC weight restarted the PI's window");
    let rate = loaded["loops"]["outer"]["out_rate_max"].as_f64().unwrap();
    let asked = tick(&t.status().await);
    assert_eq!(t.put("/api/v1/loops/outer/tuning", json!({"out_rate_max": rate * 0.9})).await.0, StatusCode::OK);
    let tuned = t.status().await;
    // (The outer loop samples once every eight ticks.)
    assert!(
        collected(&tuned, "outer") <= (tick(&tuned) - asked).div_ceil(8),
        "{:#}",
        tuned["loops"]["outer"]["performance"]
    );
    let (s, v) = t.put("/api/v1/loops/outer/tuning", json!({"lambda": lambda, "out_rate_max": rate})).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    assert_eq!(
        on_pi["loops"]["outer"]["model"]["last_update_ms"],
        restarted["loops"]["outer"]["model"]["last_update_ms"]
    );
    t.event_where("operator", |e| {
        e["action"] == "outer.identification"
            && e["old"].as_str().unwrap_or("").starts_with("enabled=false (back on GPC)")
            && e["new"].as_str().unwrap_or("").starts_with("enabled=true (back on GPC)")
    })
    .await;
    // Nor does an experiment, which says why (identification "on" would not help on PI).
    let exc = json!({"amplitude_pct": 0.5, "duration_s": 3600.0});
    let (s, v) = t.call(&t.token, reqwest::Method::POST, "/api/v1/loops/outer/excitation", Some(exc)).await;
    assert_error(s, &v, StatusCode::CONFLICT, "algorithm");
    assert!(v["error"]["message"].as_str().unwrap().contains("switch to GPC to identify"), "{v}");
    assert_eq!(t.put("/api/v1/loops/outer/identification", json!({"enabled": false})).await.0, StatusCode::OK);
    // And back to GPC, on the models the identifiers last accepted.
    let (s, v) = t.put("/api/v1/algorithm", json!({"algorithm": "gpc"})).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    assert_eq!(v["algorithm"], "gpc");
    assert_eq!(v["loops"]["inner"]["model"]["a"], at_switch["loops"]["inner"]["model"]["a"]);
    // Identification as before the PI froze it (outer off: remembered across the restart, where
    // the configuration says on), with the change asked for on PI (inner off).
    assert_eq!(before["loops"]["inner"]["model"]["identification"], true);
    assert_eq!(before["loops"]["outer"]["model"]["identification"], false);
    assert_eq!(v["loops"]["outer"]["model"]["identification"], false);
    assert_eq!(v["loops"]["inner"]["model"]["identification"], false);
    assert!(v["loops"]["outer"]["model"]["identification_on_gpc"].is_null(), "only on PI");
    t.wait_line(1200.0).await;
    let back = t.status().await;
    let thin = back["line"]["thin_true_um"].as_f64().unwrap();
    assert!((thin - 85.0).abs() < 0.85, "thin film {thin} back on GPC");
    let step = largest_speed_step(&t).await;
    assert!(step < 0.1, "speed step {step} m/min after switching back");
    t.event_where("operator", |e| {
        e["action"] == "algorithm" && e["old"] == "pi" && e["new"] == "gpc (identification: outer off, inner off)"
    })
    .await;
    t.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_database_outage_loses_no_samples_and_raises_an_alarm() {
    let t = spawn_app(100.0).await;
    t.wait_line(60.0).await;
    // Another process holds the write lock for a while.
    let mut blocker = t.lock_database().await;
    let at_lock = t.status().await;
    let t_lock = at_lock["t_ms"].as_i64().unwrap();
    tokio::time::sleep(Duration::from_secs(8)).await;
    let during = t.status().await;
    let ids: Vec<&str> = during["alarms"].as_array().unwrap().iter().map(|a| a["id"].as_str().unwrap()).collect();
    assert!(ids.contains(&"history"), "no history alarm during the outage: {ids:?}");
    sqlx::query("ROLLBACK").execute(&mut blocker).await.unwrap();
    drop(blocker);
    let at_unlock = t.status().await;
    let t_unlock = at_unlock["t_ms"].as_i64().unwrap();
    // The writer catches up after its back-off: everything up to the unlock's tick stored.
    t.stored_through(t_unlock).await;
    let app = t.app.as_ref().unwrap();
    // Every tick of the outage is in the table: one `inner.out` row per tick (a tick a loaded
    // machine made the task skip has none: counted by the ticks run, not by line time).
    let rows: i64 =
        sqlx::query_scalar("SELECT count(*) FROM samples WHERE tag = 'inner.out' AND t_ms >= ? AND t_ms <= ?")
            .bind(t_lock)
            .bind(t_unlock)
            .fetch_one(&app.db().reader)
            .await
            .unwrap();
    // (Both ends are ticks' times, on the 15 s grid: the range holds one more tick than periods.)
    assert_eq!((t_unlock - t_lock) % 15_000, 0, "{t_lock} {t_unlock}");
    let ticks = |s: &Value| s["tick"].as_i64().unwrap();
    let expected = ticks(&at_unlock) - ticks(&at_lock) + 1;
    assert!(expected > 20, "an outage of {expected} ticks only");
    assert_eq!(rows, expected, "{rows} rows for {expected} ticks");
    assert_eq!(app.db().health.dropped.load(std::sync::atomic::Ordering::Relaxed), 0);
    let m = reqwest::get(t.url("/metrics")).await.unwrap().text().await.unwrap();
    assert!(m.contains("filmline_history_dropped_total 0"), "{m}");
    t.stop().await;
}

/// While the database is locked a change to the grade list is refused as busy (503, try again),
/// and while the historian's buffer is nearly full a note, such a change or a grade applied is
/// refused before
/// the database is asked, rather than stored with its audit row dropped; either way nothing
/// changes, and once the database is back they go through.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_busy_historian_refuses_notes_and_grade_changes_whose_audit_it_could_not_take() {
    use reqwest::Method as M;
    let dir = temp_dir("busy-historian");
    let mut cfg = test_config(&dir, 2000.0);
    cfg.history.buffer_records = 1000;
    let t = spawn_app_with(cfg, dir.clone()).await;
    assert_eq!(put_grade(&t, "A-80", json!({"thin_um": 80.0})).await.0, StatusCode::CREATED);
    t.wait_line(30.0).await;
    let mut blocker = t.lock_database().await;
    let busy = |(s, v): (StatusCode, Value)| {
        assert_eq!((s, v["error"]["code"].as_str()), (StatusCode::SERVICE_UNAVAILABLE, Some("unavailable")), "{v}");
    };
    // The database locked: a change waits its busy timeout, then is refused as worth a retry
    // (not an internal error).
    busy(put_grade(&t, "C-70", json!({"thin_um": 70.0})).await);
    let depth = |m: &str| -> u64 {
        let line = m.lines().find(|l| l.starts_with("filmline_history_queue_depth ")).unwrap();
        line.rsplit(' ').next().unwrap().parse::<f64>().unwrap() as u64
    };
    let deadline = std::time::Instant::now() + LONG_WAIT;
    loop {
        let m = reqwest::get(t.url("/metrics")).await.unwrap().text().await.unwrap();
        if depth(&m) > 760 {
            break;
        }
        assert!(std::time::Instant::now() < deadline, "the buffer did not fill: {}", depth(&m));
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    // Nearly full: refused before the database is asked.
    busy(put_grade(&t, "B-90", json!({"thin_um": 90.0})).await);
    busy(t.call(&t.token, M::DELETE, "/api/v1/grades/A-80", None).await);
    busy(t.call(&t.token, M::POST, "/api/v1/notes", Some(json!({"text": "hello"}))).await);
    // Applying a grade too: the report's grade runs are made of the events it queues.
    busy(t.call(&t.token, M::POST, "/api/v1/grades/A-80/apply", Some(json!({}))).await);
    assert!(t.status().await["grade"].is_null());
    sqlx::query("ROLLBACK").execute(&mut blocker).await.unwrap();
    drop(blocker);
    let names: Vec<String> = t
        .get("/api/v1/grades")
        .await
        .as_array()
        .unwrap()
        .iter()
        .map(|g| g["name"].as_str().unwrap().to_string())
        .collect();
    assert_eq!(names, ["A-80"], "refused: nothing changed");
    let deadline = std::time::Instant::now() + LONG_WAIT;
    loop {
        let (s, _) = put_grade(&t, "B-90", json!({"thin_um": 90.0})).await;
        if s == StatusCode::CREATED {
            break;
        }
        assert_eq!(s, StatusCode::SERVICE_UNAVAILABLE);
        assert!(std::time::Instant::now() < deadline, "still refused after the database came back");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    t.event_where("operator", |e| e["action"] == "grade.B-90").await;
    t.stop().await;
}

/// Every route of the table (`api::ROUTES`, from which the OpenAPI document is built) is refused
/// without a session (401), refused below its least role (403, judged before the body: none is
/// sent) and admitted at it and above (whatever the missing body then gets, not 401 or 403).
/// The logout comes last: it ends the sessions it is admitted with.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_route_is_refused_below_its_least_role_and_admitted_at_it() {
    let t = spawn_app(50.0).await;
    let tokens = [
        t.add_user("vera", "viewer").await,
        t.add_user("otto", "operator").await,
        t.add_user("erin", "engineer").await,
        t.token.clone(),
    ];
    let level = |role: &str| ["viewer", "operator", "engineer", "admin"].iter().position(|r| *r == role);
    let mut routes: Vec<_> = filmline::api::ROUTES.iter().filter(|r| r.2 != "none").collect();
    routes.sort_by_key(|r| r.1 == "/api/v1/auth/logout");
    assert!(routes.len() >= 39, "the table has {} routes that need a login", routes.len());
    for (method, path, least, _) in routes {
        let least = level(least).unwrap_or_else(|| panic!("{method} {path}: no such role {least}"));
        let concrete = path.replace("{loop}", "inner").replace("{id}", "thin_deviation").replace("{name}", "nobody");
        let m = reqwest::Method::from_bytes(method.as_bytes()).unwrap();
        let (s, v) = t.call("not-a-token", m.clone(), &concrete, None).await;
        assert_eq!(s, StatusCode::UNAUTHORIZED, "{method} {path} without a session: {v}");
        for (k, token) in tokens.iter().enumerate() {
            let (s, v) = t.call(token, m.clone(), &concrete, None).await;
            if k < least {
                assert_eq!(s, StatusCode::FORBIDDEN, "{method} {path} as level {k}: {v}");
                assert_eq!(v["error"]["code"], "forbidden", "{method} {path} as level {k}: {v}");
            } else {
                assert!(
                    s != StatusCode::FORBIDDEN && s != StatusCode::UNAUTHORIZED,
                    "{method} {path} as level {k}: {s} {v}"
                );
            }
        }
    }
    t.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn openapi_lists_every_route_and_each_answers_metrics_are_prometheus_text() {
    let t = spawn_app(200.0).await;
    let doc: Value = reqwest::get(t.url("/api/v1/openapi.json")).await.unwrap().json().await.unwrap();
    for (method, path, _, _) in filmline::api::ROUTES {
        assert!(doc["paths"][path][method.to_lowercase()].is_object(), "{method} {path} not documented");
        let concrete = path.replace("{loop}", "inner").replace("{id}", "thin_deviation").replace("{name}", "nobody");
        let m = reqwest::Method::from_bytes(method.as_bytes()).unwrap();
        let (s, v) = t.call(&t.token, m, &concrete, None).await;
        assert!(
            s != StatusCode::NOT_FOUND && s != StatusCode::METHOD_NOT_ALLOWED
                || v["error"]["field"] == "id"
                || v["error"]["field"] == "name",
            "{method} {path}: {s} {v}"
        );
    }
    let m = reqwest::get(t.url("/metrics")).await.unwrap().text().await.unwrap();
    for name in [
        "filmline_loop_period_seconds",
        "filmline_loop_jitter_p99_seconds",
        "filmline_loop_overruns_total",
        "filmline_history_queue_depth",
        "filmline_history_lag_seconds",
        "filmline_ws_clients",
        "filmline_http_requests_total",
    ] {
        assert!(m.contains(&format!("# TYPE {name}")), "{name} missing");
    }
    t.stop().await;
}

/// A client that sent half a request does not hold the shutdown: after
/// `server.shutdown_drain_s` its connection is closed (the client reads the end of it), and the
/// control task still stops as it should (its last event is in the history); the stop says what
/// became of the history.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_half_sent_request_does_not_hold_the_shutdown() {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let dir = temp_dir("drain");
    let mut cfg = test_config(&dir, 100.0);
    cfg.server.shutdown_drain_s = 0.5;
    let mut t = spawn_app_with(cfg, dir.clone()).await;
    t.wait_line(30.0).await;
    let mut half = tokio::net::TcpStream::connect(t.base.trim_start_matches("http://")).await.unwrap();
    half.write_all(b"GET /api/v1/status HTTP/1.1\r\n").await.unwrap();
    tokio::time::sleep(Duration::from_millis(100)).await;
    let app = t.app.take().unwrap();
    let report =
        tokio::time::timeout(Duration::from_secs(20), app.stop()).await.expect("the stop hung on half a request");
    assert!(report.clean() && report.written > 0, "{report}");
    let mut buf = [0u8; 256];
    let closed = tokio::time::timeout(Duration::from_secs(5), half.read(&mut buf)).await;
    assert!(matches!(closed, Ok(Ok(0)) | Ok(Err(_))), "the half-sent connection is still open: {closed:?}");
    drop(half);
    let t = spawn_app_with(test_config(&dir, 100.0), dir).await;
    t.event_where("system", |e| e["message"] == "control task stopped").await;
    t.stop().await;
}

/// A connection from `source` (a loopback address of its own: the server tells clients apart
/// by address) to the test server.
async fn connect_from(t: &TestApp, source: &str) -> tokio::net::TcpStream {
    let socket = tokio::net::TcpSocket::new_v4().unwrap();
    socket.bind(format!("{source}:0").parse().unwrap()).unwrap();
    socket.connect(t.base.trim_start_matches("http://").parse().unwrap()).await.unwrap()
}

/// Sends one `GET` on `conn` and reads its answer whole: the status line and the body.
async fn raw_get(t: &TestApp, conn: &mut tokio::net::TcpStream, path: &str) -> (String, String) {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let host = t.base.trim_start_matches("http://");
    conn.write_all(format!("GET {path} HTTP/1.1\r\nHost: {host}\r\n\r\n").as_bytes()).await.unwrap();
    let mut got = Vec::new();
    let mut buf = [0u8; 4096];
    let read = async {
        loop {
            let text = String::from_utf8_lossy(&got).into_owned();
            if let Some(end) = text.find("\r\n\r\n") {
                let length = text[..end]
                    .lines()
                    .find_map(|l| l.to_ascii_lowercase().strip_prefix("content-length: ").map(|v| v.trim().to_string()))
                    .map_or(0, |v| v.parse::<usize>().unwrap());
                if got.len() >= end + 4 + length {
                    let status = text.lines().next().unwrap_or_default().to_string();
                    return (status, text[end + 4..].to_string());
                }
            }
            let n = conn.read(&mut buf).await.unwrap();
            assert!(n > 0, "the connection closed before the answer was whole: {text:?}");
            got.extend_from_slice(&buf[..n]);
        }
    };
    tokio::time::timeout(Duration::from_secs(10), read).await.expect("no answer in 10 s")
}

/// Whether the server has closed `conn` (it reads the end of it within 10 s).
async fn closed_by_server(conn: &mut tokio::net::TcpStream) -> bool {
    use tokio::io::AsyncReadExt;
    let mut buf = [0u8; 256];
    matches!(tokio::time::timeout(Duration::from_secs(10), conn.read(&mut buf)).await, Ok(Ok(0)) | Ok(Err(_)))
}

/// A client that does not finish a request's head within `server.header_read_timeout_s` (one
/// byte now and then holds a connection and its task: "slowloris") has its connection closed,
/// counted in `/metrics`; one that does is served.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_request_head_that_does_not_arrive_in_time_closes_its_connection() {
    use tokio::io::AsyncWriteExt;
    let dir = temp_dir("header-timeout");
    let mut cfg = test_config(&dir, 100.0);
    cfg.server.header_read_timeout_s = 1.0;
    let t = spawn_app_with(cfg, dir).await;
    // (Timed from before the connection: the server's timer cannot have started earlier.)
    let started = std::time::Instant::now();
    let mut slow = connect_from(&t, "127.0.0.2").await;
    slow.write_all(b"GET /api/v1/status HTTP/1.1\r\n").await.unwrap();
    assert!(closed_by_server(&mut slow).await, "a half-sent head holds its connection");
    assert!(started.elapsed() >= Duration::from_millis(900), "closed before its time: {:?}", started.elapsed());
    let mut prompt = connect_from(&t, "127.0.0.2").await;
    let (status, _) = raw_get(&t, &mut prompt, "/api/v1/openapi.json").await;
    assert_eq!(status, "HTTP/1.1 200 OK");
    // Kept alive, it has as long again for its next request's head.
    assert!(closed_by_server(&mut prompt).await, "an idle kept-alive connection stays open");
    // Counted as the connection task ends, just after the close the client read.
    let mut m = String::new();
    for _ in 0..50 {
        m = reqwest::get(t.url("/metrics")).await.unwrap().text().await.unwrap();
        if m.lines().any(|l| l == "filmline_http_header_timeouts_total 2") {
            break;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    assert!(m.lines().any(|l| l == "filmline_http_header_timeouts_total 2"), "{m}");
    t.stop().await;
}

/// One client address holds at most `server.max_connections_per_client` connections and the
/// server at most `server.max_connections`: one more is answered 503 naming the limit and
/// closed, and the place is there again once one has closed.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn connections_over_the_limits_are_refused_naming_the_limit_until_one_closes() {
    use futures_util::StreamExt;
    use tokio_tungstenite::tungstenite::client::IntoClientRequest;
    let dir = temp_dir("connection-limits");
    let mut cfg = test_config(&dir, 100.0);
    cfg.server.max_connections = 6;
    cfg.server.max_connections_per_client = 2;
    let t = spawn_app_with(cfg, dir).await;
    let admitted = |status: &str| status != "HTTP/1.1 503 Service Unavailable";
    // Per client: two held open, one kept alive, one a WebSocket (which keeps its connection's
    // place for as long as it lasts).
    let mut held = Vec::new();
    let mut c = connect_from(&t, "127.0.0.2").await;
    let (status, _) = raw_get(&t, &mut c, "/api/v1/openapi.json").await;
    assert_eq!(status, "HTTP/1.1 200 OK");
    held.push(c);
    let mut req = (t.base.replace("http://", "ws://") + "/api/v1/ws").into_client_request().unwrap();
    req.headers_mut().insert("authorization", format!("Bearer {}", t.token).parse().unwrap());
    let (mut ws, _) = tokio_tungstenite::client_async(req, connect_from(&t, "127.0.0.2").await).await.unwrap();
    let first = ws.next().await.unwrap().unwrap();
    assert!(first.to_text().unwrap().contains("\"snapshot\""), "{first}");
    let mut third = connect_from(&t, "127.0.0.2").await;
    let (status, body) = raw_get(&t, &mut third, "/api/v1/openapi.json").await;
    assert_eq!(status, "HTTP/1.1 503 Service Unavailable", "{body}");
    let v: Value = serde_json::from_str(&body).unwrap();
    assert_eq!(v["error"]["code"], "unavailable");
    assert!(v["error"]["message"].as_str().unwrap().contains("server.max_connections_per_client"), "{v}");
    assert!(closed_by_server(&mut third).await, "a refused connection is closed");
    // One that says nothing is closed sooner than the header timeout (120 s).
    let mut silent = connect_from(&t, "127.0.0.2").await;
    assert!(closed_by_server(&mut silent).await, "a silent refused connection holds its refusal's place");
    // Another address is not refused for this one's.
    let mut other = connect_from(&t, "127.0.0.3").await;
    assert!(admitted(&raw_get(&t, &mut other, "/api/v1/openapi.json").await.0));
    // One closed: its place is there again (once the server has read the end of it).
    drop(held.pop());
    let mut again = None;
    for _ in 0..50 {
        let mut c = connect_from(&t, "127.0.0.2").await;
        if admitted(&raw_get(&t, &mut c, "/api/v1/openapi.json").await.0) {
            again = Some(c);
            break;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    held.push(again.expect("the closed connection's place came back"));
    held.push(other);
    assert!(ws.next().await.is_some(), "the WebSocket goes on");
    // In all: the test's own client holds some from 127.0.0.1; one address after another
    // fills the rest, until one more is refused for the server's limit.
    let mut refused = None;
    for i in 4..=12 {
        let mut c = connect_from(&t, &format!("127.0.0.{i}")).await;
        let (status, body) = raw_get(&t, &mut c, "/api/v1/openapi.json").await;
        if admitted(&status) {
            held.push(c);
        } else {
            refused = Some(body);
            break;
        }
    }
    let body = refused.expect("a seventh connection was admitted");
    assert!(body.contains("server.max_connections)"), "{body}");
    assert!(held.len() <= 6, "{} held", held.len());
    drop(held);
    drop(ws);
    // Read once the places are back (until then the metrics request may be one too many).
    let mut m = String::new();
    for _ in 0..50 {
        let r = reqwest::get(t.url("/metrics")).await.unwrap();
        if r.status() == StatusCode::OK {
            m = r.text().await.unwrap();
            break;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let refusals = m
        .lines()
        .find_map(|l| l.strip_prefix("filmline_http_connections_refused_total "))
        .map(|v| v.parse::<u64>().unwrap())
        .unwrap();
    assert!(refusals >= 2, "{m}");
    t.stop().await;
}

/// Users added with `filmline user add` before the first start, none an admin: the start still
/// creates the admin (or, the name taken, overwrites nobody and says how to get one), so the
/// users can be managed.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_database_with_users_but_no_admin_gets_one_at_the_start() {
    use filmline::history::{Db, queries};
    let dir = temp_dir("no-admin");
    let cfg = test_config(&dir, 100.0);
    let db = Db::open(std::path::Path::new(&cfg.server.db)).await.unwrap();
    let hash = filmline::api::auth::hash_password("olga-password-1").unwrap();
    queries::put_user(&db, "olga", "operator", &hash, 0).await.unwrap();
    db.close().await;
    let app = Application::build_with(cfg.clone(), None).await.unwrap();
    assert!(app.generated_admin_password.is_some());
    assert_eq!(queries::admin_count(app.db()).await.unwrap(), 1);
    app.stop().await;
    // The name taken by someone who is not an admin: the line still runs, the viewer is not
    // overwritten, and the start says how to get an admin.
    let dir = temp_dir("no-admin-named");
    let cfg = test_config(&dir, 100.0);
    let db = Db::open(std::path::Path::new(&cfg.server.db)).await.unwrap();
    queries::put_user(&db, "admin", "viewer", &hash, 0).await.unwrap();
    db.close().await;
    let app = Application::build_with(cfg, None).await.unwrap();
    assert!(app.generated_admin_password.is_none());
    assert_eq!(queries::user(app.db(), "admin").await.unwrap().unwrap().role, "viewer");
    let base = format!("http://{}", app.addr());
    let client = reqwest::Client::builder().cookie_store(true).build().unwrap();
    let mut t = TestApp { app: Some(app), base, client, dir, token: String::new() };
    t.token = t.login("admin", "olga-password-1").await;
    t.event_where("system", |e| {
        e["message"].as_str().is_some_and(|m| m.contains("add an admin with `filmline user add NAME --role admin`"))
    })
    .await;
    t.stop().await;
}

/// The control task alone on the simulated line (speedup 1, line time from 0), without server
/// or historian: its handle, its timing, the history channel's receiving end (of `capacity`),
/// and what keeps it running (the stop sender, its join handle: bind them, for a dropped stop
/// sender stops the task).
struct TaskAlone {
    rt: filmline::runtime::task::RuntimeHandle,
    timing: std::sync::Arc<std::sync::Mutex<filmline::runtime::task::Timing>>,
    hist_rx: tokio::sync::mpsc::Receiver<filmline::history::Record>,
    _stop: tokio::sync::watch::Sender<bool>,
    _join: tokio::task::JoinHandle<()>,
}

fn spawn_task_alone(capacity: usize) -> TaskAlone {
    let cfg = Config::shipped().unwrap();
    spawn_task_on(Box::new(filmline::plant::sim::SimLine::new(cfg.sim.clone()).unwrap()), capacity)
}

/// The control task alone (shipped configuration, line time from 0, speed-up 1) on `line`.
fn spawn_task_on(line: Box<dyn filmline::plant::Line>, capacity: usize) -> TaskAlone {
    spawn_task_with(Config::shipped().unwrap(), line, None, capacity)
}

/// The control task alone with `cfg` on `line`, started from a saved `state` (a restart) or
/// afresh (line time from 0, speed-up 1, the drum at 30 m/min).
fn spawn_task_with(
    cfg: Config,
    line: Box<dyn filmline::plant::Line>,
    state: Option<&filmline::runtime::task::PersistedState>,
    capacity: usize,
) -> TaskAlone {
    use filmline::runtime::task::{TaskSettings, build_cascade, spawn};
    let cascade = build_cascade(&cfg, state, 30.0, &mut Vec::new()).unwrap();
    let (hist_tx, hist_rx) = tokio::sync::mpsc::channel(capacity);
    let (stop, stop_rx) = tokio::sync::watch::channel(false);
    let health = std::sync::Arc::new(filmline::history::Health::default());
    let settings = TaskSettings { speedup: 1.0, start_ms: 0 };
    let (rt, timing, join) = spawn(cfg, settings, line, cascade, state, hist_tx, health, stop_rx);
    TaskAlone { rt, timing, hist_rx, _stop: stop, _join: join }
}

/// Records the control task could not hand to the history writer (its channel full) raise the
/// history alarm at the tick that finds them lost, though the writer is neither failing nor
/// behind: a loss never goes unseen. Nobody reads the channel here; after the first ticks fill
/// it, every tick loses its samples.
#[tokio::test(start_paused = true)]
async fn records_lost_to_a_full_history_channel_raise_the_history_alarm() {
    let TaskAlone { rt, hist_rx, _stop, _join, .. } = spawn_task_alone(4);
    let mut snap = rt.snapshot.clone();
    let mut raised = None;
    for _ in 0..20 {
        tokio::time::sleep(Duration::from_secs(15)).await;
        snap.changed().await.unwrap();
        let s = snap.borrow().clone();
        if let Some(a) = s.alarms.iter().find(|a| a.id == "history") {
            raised = Some((s.tick, a.message.clone()));
            break;
        }
    }
    let (tick, message) = raised.expect("records were lost and no history alarm was raised");
    assert!(message.starts_with("history records lost"), "{message}");
    assert_eq!(hist_rx.len(), 4, "the channel was full at tick {tick}");
    // The channel read again: no more losses. The alarm holds for a few ticks after the last
    // (no raise and clear each tick when losses come and go), then clears, unacknowledged.
    let mut hist_rx = hist_rx;
    let drain = tokio::spawn(async move { while hist_rx.recv().await.is_some() {} });
    let state = |s: &filmline::runtime::task::Snapshot| s.alarms.iter().find(|a| a.id == "history").map(|a| a.state);
    let mut active_ticks = 0;
    for _ in 0..10 {
        tokio::time::sleep(Duration::from_secs(15)).await;
        snap.changed().await.unwrap();
        match state(&snap.borrow()) {
            Some(filmline::runtime::alarms::AlarmState::ActiveUnacked) => active_ticks += 1,
            other => {
                assert_eq!(other, Some(filmline::runtime::alarms::AlarmState::ClearedUnacked));
                break;
            }
        }
    }
    assert!((3..=5).contains(&active_ticks), "held {active_ticks} ticks after the last loss");
    drain.abort();
}

/// The state a stopping control task saves last is not lost to a full history channel (there is
/// no next tick to save it again): the task waits for room, a little, as the writer drains.
#[tokio::test(start_paused = true)]
async fn the_last_saved_state_waits_for_room_in_a_full_history_channel() {
    use filmline::control::modes::LoopId;
    use filmline::runtime::task::Request;
    let TaskAlone { rt, mut hist_rx, _stop, _join, .. } = spawn_task_alone(4);
    let mut snap = rt.snapshot.clone();
    for _ in 0..3 {
        tokio::time::sleep(Duration::from_secs(15)).await;
        snap.changed().await.unwrap();
    }
    assert_eq!(hist_rx.len(), 4, "the channel is not full");
    rt.request("test", Request::Setpoint(LoopId::Inner, 1010.0, None)).await.unwrap();
    _stop.send(true).unwrap();
    // The task stops while the channel is still full; it is read only after a moment.
    tokio::time::sleep(Duration::from_millis(100)).await;
    let mut last_state = None;
    let mut stopped = false;
    while let Some(r) = hist_rx.recv().await {
        match r {
            filmline::history::Record::State { json, .. } => last_state = Some(json),
            filmline::history::Record::Event(e) => stopped |= e.message == "control task stopped",
            _ => {}
        }
    }
    let state: Value = serde_json::from_str(&last_state.expect("no state saved")).unwrap();
    assert_eq!(state["inner"]["sp"], json!(1010.0), "the last state saved is not the one the task stopped with");
    assert!(stopped, "the task's last event was lost");
    // Nobody reading (a writer stuck on a locked database): the stop waits a moment for each
    // last record, then ends all the same.
    let TaskAlone { rt, hist_rx, _stop, _join, .. } = spawn_task_alone(4);
    let mut snap = rt.snapshot.clone();
    for _ in 0..3 {
        tokio::time::sleep(Duration::from_secs(15)).await;
        snap.changed().await.unwrap();
    }
    _stop.send(true).unwrap();
    let t0 = tokio::time::Instant::now();
    tokio::time::timeout(Duration::from_secs(5), _join).await.expect("the stop waited for ever").unwrap();
    assert!(t0.elapsed() >= Duration::from_secs(2), "it did not wait for room: {:?}", t0.elapsed());
    drop(hist_rx);
}

/// The control task alone on paused time: one tick per period; after a stall the missed ticks
/// are skipped and counted, line time keeps up, and the controller moves once.
#[tokio::test(start_paused = true)]
async fn a_late_tick_is_skipped_and_counted_never_replayed() {
    let TaskAlone { rt, timing, mut hist_rx, _stop, _join } = spawn_task_alone(100_000);
    let mut snap = rt.snapshot.clone();
    for k in 1..=4u64 {
        tokio::time::sleep(Duration::from_secs(15)).await;
        snap.changed().await.unwrap();
        assert_eq!(snap.borrow().tick, k);
        assert_eq!(snap.borrow().t_ms, k as i64 * 15_000);
    }
    // A stall of ten periods: the runtime is blocked (here: the clock jumps).
    tokio::time::advance(Duration::from_secs(150)).await;
    snap.changed().await.unwrap();
    let s = snap.borrow().clone();
    assert_eq!(s.tick, 5, "one tick, not a burst of ten");
    assert_eq!(s.t_ms, 14 * 15_000, "line time kept up");
    assert_eq!(timing.lock().unwrap().overruns, 9);
    // The tick's own snapshot counts it and its skips.
    assert_eq!((s.timing.ticks, s.timing.overruns), (5, 9));
    assert!(s.alarms.iter().any(|a| a.id == "loop_overrun"));
    // One sample for the one tick.
    let inner_outs = |hist_rx: &mut tokio::sync::mpsc::Receiver<filmline::history::Record>| {
        let mut outs = Vec::new();
        while let Ok(r) = hist_rx.try_recv() {
            if let filmline::history::Record::Samples { values, .. } = r {
                outs.push(values.iter().find(|(t, _)| *t == "inner.out").map(|(_, v)| *v).unwrap());
            }
        }
        outs
    };
    assert_eq!(inner_outs(&mut hist_rx).len(), 5);
    // In AUTO, after a setpoint step the drum speed moves at its rate limit each tick. Over a
    // stall the controller steps once: one move of at most the limit, not ten replayed.
    use filmline::control::modes::LoopId;
    use filmline::runtime::task::Request;
    inner_auto_once_permitted(&rt, &mut snap).await;
    let sp = snap.borrow().inner.sp;
    rt.request("test", Request::Setpoint(LoopId::Inner, sp - 60.0, None)).await.unwrap();
    for _ in 0..2 {
        tokio::time::sleep(Duration::from_secs(15)).await;
        snap.changed().await.unwrap();
    }
    let rate = snap.borrow().inner.out_rate_max;
    let before = snap.borrow().inner.out;
    let moving = inner_outs(&mut hist_rx);
    let last_move = (moving[moving.len() - 1] - moving[moving.len() - 2]).abs();
    assert!(last_move > 0.5 * rate, "not moving at its limit before the stall: {last_move} of {rate}");
    tokio::time::advance(Duration::from_secs(150)).await;
    snap.changed().await.unwrap();
    let moved = (snap.borrow().inner.out - before).abs();
    assert!(moved > 0.0 && moved <= rate + 1e-9, "over the stall the output moved {moved} (limit {rate} a tick)");
}

/// A stall of two hours (a paused process): line time jumps the whole of it, but the simulated
/// line is run over its last hour only, and an event says so.
#[tokio::test(start_paused = true)]
async fn a_long_stall_runs_the_simulated_line_over_its_last_hour_and_says_so() {
    let TaskAlone { rt, mut hist_rx, _stop, _join, .. } = spawn_task_alone(100_000);
    let mut snap = rt.snapshot.clone();
    let s = next_tick(&mut snap).await;
    assert_eq!(s.t_ms, 15_000);
    tokio::time::advance(Duration::from_secs(7200)).await;
    snap.changed().await.unwrap();
    assert_eq!(snap.borrow().t_ms, 15_000 + 7200 * 1000, "line time kept up");
    let mut said = Vec::new();
    while let Ok(r) = hist_rx.try_recv() {
        if let filmline::history::Record::Event(e) = r
            && e.message.starts_with("the control task was stalled")
        {
            said.push(e.message);
        }
    }
    assert_eq!(said.len(), 1, "{said:?}");
    assert!(said[0].contains("7200 s of line time") && said[0].contains("the last 3600 s"), "{said:?}");
}

/// The simulator behind the `Line` trait with what a test changes: a clock of its own (ticked
/// on scans the test signals), a bus that reports foreign `DriveCmd` frames as the test says
/// (never within the bus's own 2-s flag: a burst between two ticks), a driver that crashes
/// (panics in `advance`) after some ticks, its kind.
struct TestLine {
    sim: filmline::plant::sim::SimLine,
    kind: &'static str,
    scans: Option<tokio::sync::watch::Receiver<u64>>,
    foreign: Option<std::sync::Arc<std::sync::atomic::AtomicU64>>,
    reconnects: Option<std::sync::Arc<std::sync::atomic::AtomicU64>>,
    bus_down: Option<std::sync::Arc<std::sync::atomic::AtomicBool>>,
    ticks_left: Option<u32>,
}

impl TestLine {
    fn new(cfg: &Config) -> Self {
        let sim = filmline::plant::sim::SimLine::new(cfg.sim.clone()).unwrap();
        Self { sim, kind: "sim", scans: None, foreign: None, reconnects: None, bus_down: None, ticks_left: None }
    }
}

impl filmline::plant::Line for TestLine {
    fn advance(&mut self, dt_s: f64, out: &mut Vec<filmline::plant::LineEvent>) {
        if let Some(n) = &mut self.ticks_left {
            if *n == 0 {
                panic!("the line's driver crashed (test)");
            }
            *n -= 1;
        }
        filmline::plant::Line::advance(&mut self.sim, dt_s, out);
    }
    fn command(&mut self, cmd: filmline::plant::LineCommand) {
        filmline::plant::Line::command(&mut self.sim, cmd);
    }
    fn kind(&self) -> &'static str {
        self.kind
    }
    fn scan_signal(&self) -> Option<tokio::sync::watch::Receiver<u64>> {
        self.scans.clone()
    }
    fn bus_stats(&self) -> Option<filmline::can::bus::BusCounts> {
        if self.foreign.is_none() && self.reconnects.is_none() {
            return None;
        }
        let load = |a: &Option<std::sync::Arc<std::sync::atomic::AtomicU64>>| {
            a.as_ref().map_or(0, |a| a.load(std::sync::atomic::Ordering::Relaxed))
        };
        let mut c = filmline::can::bus::BusStats::default().counts();
        c.foreign_drive_cmds = load(&self.foreign);
        c.reconnects = load(&self.reconnects);
        c.disconnected = self.bus_down.as_ref().is_some_and(|d| d.load(std::sync::atomic::Ordering::Relaxed));
        Some(c)
    }
}

/// The simulator with gauge 2's events replaced by what a test queues (one batch per tick).
struct ScriptedThinGauge {
    sim: filmline::plant::sim::SimLine,
    batches: std::sync::Arc<std::sync::Mutex<std::collections::VecDeque<Vec<filmline::plant::LineEvent>>>>,
}

impl filmline::plant::Line for ScriptedThinGauge {
    fn advance(&mut self, dt_s: f64, out: &mut Vec<filmline::plant::LineEvent>) {
        use filmline::plant::{GaugeId, LineEvent};
        let from = out.len();
        filmline::plant::Line::advance(&mut self.sim, dt_s, out);
        let mut own: Vec<LineEvent> = out.drain(from..).collect();
        own.retain(|e| {
            !matches!(e, LineEvent::Lane { gauge: GaugeId::Thin, .. } | LineEvent::Scan { gauge: GaugeId::Thin, .. })
        });
        out.extend(own);
        if let Some(batch) = self.batches.lock().unwrap().pop_front() {
            out.extend(batch);
        }
    }
    fn command(&mut self, cmd: filmline::plant::LineCommand) {
        filmline::plant::Line::command(&mut self.sim, cmd);
    }
    fn kind(&self) -> &'static str {
        "sim"
    }
}

/// A CD profile holds one scan's lanes: the lanes of a scan whose end never came (its `Scan`
/// lost) are not averaged into the next scan's, and a scan's end for lanes of another scan
/// publishes nothing.
#[tokio::test(start_paused = true)]
async fn a_cd_profile_holds_the_lanes_of_its_own_scan_only() {
    use filmline::plant::{GaugeId, LineEvent, ScanStatus};
    let cfg = Config::shipped().unwrap();
    let batches = std::sync::Arc::new(std::sync::Mutex::new(std::collections::VecDeque::new()));
    let sim = filmline::plant::sim::SimLine::new(cfg.sim.clone()).unwrap();
    let line = Box::new(ScriptedThinGauge { sim, batches: batches.clone() });
    let TaskAlone { rt, hist_rx: _hist_rx, _stop, _join, .. } = spawn_task_on(line, 100_000);
    let lane = |scan_id: u8, lane: u16, um: f64| LineEvent::Lane {
        gauge: GaugeId::Thin,
        scan_id,
        lane,
        lanes: 4,
        thickness_um: um,
        valid: true,
    };
    let end = |scan_id: u8| LineEvent::Scan {
        gauge: GaugeId::Thin,
        scan_id,
        mean_um: Some(85.0),
        valid_lanes: 4,
        status: ScanStatus::Ok,
    };
    {
        let mut b = batches.lock().unwrap();
        // Scan 1 read all four lanes; its end was lost. Scan 2 read two, and ended.
        b.push_back(vec![lane(1, 0, 100.0), lane(1, 1, 100.0), lane(1, 2, 100.0), lane(1, 3, 100.0)]);
        b.push_back(vec![lane(2, 0, 80.0), lane(2, 1, 82.0), lane(2, 0, 84.0), end(2)]);
        // Lanes of scan 3, then the end of scan 4 (scan 3's lost): nothing published.
        b.push_back(vec![lane(3, 0, 50.0), lane(3, 1, 50.0), end(4)]);
    }
    let thin = || rt.profiles.lock().unwrap()[1].clone();
    for _ in 0..4 {
        tokio::time::sleep(Duration::from_secs(15)).await;
    }
    tokio::task::yield_now().await;
    assert!(batches.lock().unwrap().is_empty(), "the line was not advanced through the script");
    let p = thin().expect("scan 2 published a profile");
    assert_eq!(
        p.lanes_um,
        vec![Some(82.0), Some(82.0), None, None],
        "not scan 2's lanes alone (scan 1's mixed in, or scan 3's published)"
    );
    let at = p.t_ms;
    // Scan 5 reads every lane and ends: published, with nothing of scan 3 in it.
    batches.lock().unwrap().push_back(vec![
        lane(5, 0, 90.0),
        lane(5, 1, 90.0),
        lane(5, 2, 90.0),
        lane(5, 3, 90.0),
        end(5),
    ]);
    tokio::time::sleep(Duration::from_secs(30)).await;
    let p = thin().expect("a profile");
    assert!(p.t_ms > at, "scan 5 not published");
    assert_eq!(p.lanes_um, vec![Some(90.0); 4]);
}

/// On a line that paces the loop with its scans, scans that came while the loop could not tick
/// are skipped ticks (counted, alarmed, as on the timer's path); a scan that does not come is
/// not: the tick on the deadline skipped nothing and is no jitter of the loop's.
#[tokio::test(start_paused = true)]
async fn on_a_scan_paced_line_scans_missed_by_the_loop_are_overruns_and_a_silent_gauge_is_not() {
    use filmline::runtime::alarms::AlarmState;
    let cfg = Config::shipped().unwrap();
    let (scan_tx, scans) = tokio::sync::watch::channel(0u64);
    let line = Box::new(TestLine { scans: Some(scans), ..TestLine::new(&cfg) });
    let TaskAlone { rt, timing, hist_rx: _hist_rx, _stop, _join } = spawn_task_on(line, 100_000);
    let mut snap = rt.snapshot.clone();
    let overrun_alarm =
        |s: &filmline::runtime::task::Snapshot| s.alarms.iter().find(|a| a.id == "loop_overrun").map(|a| a.state);
    tokio::time::sleep(Duration::from_secs(15)).await;
    scan_tx.send_modify(|n| *n += 1);
    snap.changed().await.unwrap();
    assert_eq!(snap.borrow().tick, 1);
    assert_eq!(timing.lock().unwrap().overruns, 0);
    // Two scans before the loop ticked (it was stalled for most of two periods, not quite the
    // 30 s after which it ticks without one): it ticks once, one was skipped.
    tokio::time::sleep(Duration::from_millis(29_900)).await;
    scan_tx.send_modify(|n| *n += 2);
    snap.changed().await.unwrap();
    assert_eq!(snap.borrow().tick, 2);
    assert_eq!(timing.lock().unwrap().overruns, 1);
    assert_eq!(overrun_alarm(&snap.borrow()), Some(AlarmState::ActiveUnacked));
    // The gauge falls silent: the loop ticks on its deadline, and no tick was skipped.
    snap.changed().await.unwrap();
    assert_eq!(snap.borrow().tick, 3);
    assert_eq!(timing.lock().unwrap().overruns, 1, "a silent gauge counted as a loop overrun");
    // Nor is it the loop's jitter (the second tick on a scan came 29.9 s after the first, for
    // two periods; the first, 15 s after the start, is not measured).
    let jitter_max_ms = timing.lock().unwrap().jitter_max_ms;
    assert!(jitter_max_ms < 200.0, "jitter {jitter_max_ms} ms");
    assert_eq!(
        overrun_alarm(&snap.borrow()),
        Some(AlarmState::ClearedUnacked),
        "the overrun is over: {:?}",
        snap.borrow().alarms
    );
    // The gauge comes back at a phase of its own, 7 s after the deadline's tick: that gap is
    // not the loop's jitter either; the next scan's, on time, is measured again.
    tokio::time::sleep(Duration::from_secs(7)).await;
    scan_tx.send_modify(|n| *n += 1);
    snap.changed().await.unwrap();
    assert_eq!(snap.borrow().tick, 4);
    let jitter_max_ms = timing.lock().unwrap().jitter_max_ms;
    assert!(jitter_max_ms < 200.0, "the gauge's phase taken for jitter: {jitter_max_ms} ms");
    tokio::time::sleep(Duration::from_millis(14_700)).await;
    scan_tx.send_modify(|n| *n += 1);
    snap.changed().await.unwrap();
    assert_eq!(snap.borrow().tick, 5);
    let t = *timing.lock().unwrap();
    assert!(t.jitter_last_ms > 250.0 && t.jitter_last_ms < 350.0, "{t:?}");
    // A scan a second after the last (a gauge resending its buffer): no tick of its own, counted
    // as early, not as a tick the loop skipped; the next on time ticks.
    tokio::time::sleep(Duration::from_secs(1)).await;
    scan_tx.send_modify(|n| *n += 1);
    tokio::time::sleep(Duration::from_secs(1)).await;
    assert_eq!(snap.borrow().tick, 5, "an early scan ticked the loops");
    let t = *timing.lock().unwrap();
    assert_eq!((t.early_scans, t.overruns), (1, 1));
    tokio::time::sleep(Duration::from_secs(13)).await;
    scan_tx.send_modify(|n| *n += 1);
    snap.changed().await.unwrap();
    assert_eq!(snap.borrow().tick, 6);
    assert_eq!(timing.lock().unwrap().overruns, 1, "the early scan counted as one the loop was late for");
    // A resent scan 5 ms after the one a tick is on (within its grace): early too.
    tokio::time::sleep(Duration::from_secs(15)).await;
    scan_tx.send_modify(|n| *n += 1);
    tokio::time::sleep(Duration::from_millis(5)).await;
    scan_tx.send_modify(|n| *n += 1);
    snap.changed().await.unwrap();
    assert_eq!(snap.borrow().tick, 7);
    let t = *timing.lock().unwrap();
    assert_eq!((t.early_scans, t.overruns), (2, 1), "a resent scan in the grace taken for a skipped tick");
}

/// Another controller heard between two ticks (15 s apart, its frames older than the bus's
/// 2-s flag) is alarmed at the next tick all the same, and the alarm clears at the tick after.
#[tokio::test(start_paused = true)]
async fn a_foreign_drive_command_between_ticks_is_alarmed_at_the_next() {
    use filmline::runtime::alarms::AlarmState;
    let cfg = Config::shipped().unwrap();
    let foreign = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
    let line = Box::new(TestLine { foreign: Some(foreign.clone()), ..TestLine::new(&cfg) });
    let TaskAlone { rt, hist_rx: _hist_rx, _stop, _join, .. } = spawn_task_on(line, 100_000);
    let mut snap = rt.snapshot.clone();
    let state = |s: &filmline::runtime::task::Snapshot| {
        s.alarms.iter().find(|a| a.id == "drive_commanded_elsewhere").map(|a| a.state)
    };
    tokio::time::sleep(Duration::from_secs(15)).await;
    snap.changed().await.unwrap();
    assert_eq!(state(&snap.borrow()), None);
    foreign.store(3, std::sync::atomic::Ordering::Relaxed);
    tokio::time::sleep(Duration::from_secs(15)).await;
    snap.changed().await.unwrap();
    assert_eq!(state(&snap.borrow()), Some(AlarmState::ActiveUnacked));
    tokio::time::sleep(Duration::from_secs(15)).await;
    snap.changed().await.unwrap();
    assert_eq!(state(&snap.borrow()), Some(AlarmState::ClearedUnacked));
}

/// A bus lost and back between two ticks (a gateway restarted within one scan: the bus is up
/// again at the tick) is alarmed at the next tick all the same, saying so, and clears after.
#[tokio::test(start_paused = true)]
async fn a_bus_outage_between_ticks_is_alarmed_at_the_next() {
    use filmline::runtime::alarms::AlarmState;
    let cfg = Config::shipped().unwrap();
    let reconnects = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
    let down = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let line = Box::new(TestLine {
        reconnects: Some(reconnects.clone()),
        bus_down: Some(down.clone()),
        ..TestLine::new(&cfg)
    });
    let TaskAlone { rt, hist_rx: _hist_rx, _stop, _join, .. } = spawn_task_on(line, 100_000);
    let mut snap = rt.snapshot.clone();
    let alarm = |s: &filmline::runtime::task::Snapshot| {
        s.alarms.iter().find(|a| a.id == "can_bus").map(|a| (a.state, a.message.clone()))
    };
    tokio::time::sleep(Duration::from_secs(15)).await;
    snap.changed().await.unwrap();
    assert_eq!(alarm(&snap.borrow()), None);
    reconnects.store(1, std::sync::atomic::Ordering::Relaxed);
    tokio::time::sleep(Duration::from_secs(15)).await;
    snap.changed().await.unwrap();
    let (state, message) = alarm(&snap.borrow()).expect("no can_bus alarm for the outage");
    assert_eq!(state, AlarmState::ActiveUnacked);
    assert!(message.starts_with("CAN bus connection was lost") && message.contains("is back"), "{message}");
    tokio::time::sleep(Duration::from_secs(15)).await;
    snap.changed().await.unwrap();
    assert_eq!(alarm(&snap.borrow()).map(|a| a.0), Some(AlarmState::ClearedUnacked));
    // An outage a tick saw, whose reconnect comes before the next: that is its end, not
    // another outage, and the alarm clears at once.
    down.store(true, std::sync::atomic::Ordering::Relaxed);
    tokio::time::sleep(Duration::from_secs(15)).await;
    snap.changed().await.unwrap();
    assert_eq!(alarm(&snap.borrow()).map(|a| a.0), Some(AlarmState::ActiveUnacked));
    down.store(false, std::sync::atomic::Ordering::Relaxed);
    reconnects.store(2, std::sync::atomic::Ordering::Relaxed);
    tokio::time::sleep(Duration::from_secs(15)).await;
    snap.changed().await.unwrap();
    assert_eq!(alarm(&snap.borrow()).map(|a| a.0), Some(AlarmState::ClearedUnacked), "held a tick for its own end");
}

/// Ticks (paused time) until the inner loop may go to AUTO, then puts it there.
async fn inner_auto_once_permitted(
    rt: &filmline::runtime::task::RuntimeHandle,
    snap: &mut tokio::sync::watch::Receiver<std::sync::Arc<filmline::runtime::task::Snapshot>>,
) {
    use filmline::control::modes::{LoopId, Mode};
    for _ in 0..200 {
        tokio::time::sleep(Duration::from_secs(15)).await;
        snap.changed().await.unwrap();
        if snap.borrow().inner.permitted_modes.contains(&Mode::Auto) {
            break;
        }
    }
    rt.request("test", filmline::runtime::task::Request::Mode(LoopId::Inner, Mode::Auto)).await.unwrap();
}

/// The last control state the task handed to the history writer so far.
fn last_saved_state(
    hist_rx: &mut tokio::sync::mpsc::Receiver<filmline::history::Record>,
) -> filmline::runtime::task::PersistedState {
    let mut saved = None;
    while let Ok(r) = hist_rx.try_recv() {
        if let filmline::history::Record::State { json, .. } = r {
            saved = Some(json);
        }
    }
    serde_json::from_str(&saved.expect("a saved state")).unwrap()
}

/// Closing the cascade just after a setpoint change, before the next tick: the answer and the
/// state saved say the thick sheet it closed at (not the last sample's setpoint), so a restart
/// before that tick re-closes it there instead of going back and forth (task alone, paused time).
#[tokio::test(start_paused = true)]
async fn a_cascade_closed_between_ticks_answers_and_saves_the_setpoint_it_closed_at() {
    use filmline::control::modes::{LoopId, Mode};
    use filmline::runtime::task::Request;
    let TaskAlone { rt, mut hist_rx, _stop, _join, .. } = spawn_task_alone(1_000_000);
    let mut snap = rt.snapshot.clone();
    inner_auto_once_permitted(&rt, &mut snap).await;
    tokio::time::sleep(Duration::from_secs(15)).await;
    snap.changed().await.unwrap();
    rt.request("test", Request::Setpoint(LoopId::Inner, 1000.0, None)).await.unwrap();
    let s = rt.request("test", Request::Mode(LoopId::Inner, Mode::Cas)).await.unwrap();
    assert_eq!((s.inner.mode, s.inner.working_sp), (Mode::Cas, 1000.0));
    let state = last_saved_state(&mut hist_rx);
    assert_eq!((state.modes.inner, state.inner.sp), (Mode::Cas, 1000.0));
}

/// A restart whose saved modes need a measurement that does not come back (gauge 1 off the
/// sheet) waits for it 40 ticks, then gives up, saying so: loops never close by themselves
/// hours later (control task alone, paused time).
#[tokio::test(start_paused = true)]
async fn a_resume_waits_for_the_measurements_forty_scans_not_for_ever() {
    use filmline::control::modes::Mode;
    use filmline::history::Record;
    // A state saved with the inner loop in AUTO.
    let TaskAlone { rt, mut hist_rx, _stop, _join, .. } = spawn_task_alone(1_000_000);
    let mut snap = rt.snapshot.clone();
    inner_auto_once_permitted(&rt, &mut snap).await;
    let state = last_saved_state(&mut hist_rx);
    assert_eq!(state.modes.inner, Mode::Auto);
    // Restarted with gauge 1 off the sheet.
    let cfg = Config::shipped().unwrap();
    let mut line = filmline::plant::sim::SimLine::new(cfg.sim.clone()).unwrap();
    let mut d = line.disturbances().clone();
    d.thick_gauge = filmline::plant::disturbance::GaugeFault::OffSheet;
    line.set_disturbances(d).unwrap();
    let TaskAlone { rt, mut hist_rx, _stop: _stop2, _join: _join2, .. } =
        spawn_task_with(cfg, Box::new(line), Some(&state), 1_000_000);
    let mut snap = rt.snapshot.clone();
    let given_up = |rx: &mut tokio::sync::mpsc::Receiver<Record>| {
        let mut found = false;
        while let Ok(r) = rx.try_recv() {
            if let Record::Event(e) = r {
                found |=
                    e.kind == "mode" && e.message.contains("not resumed after restart (the measurements were not good");
            }
        }
        found
    };
    for _ in 0..39 {
        tokio::time::sleep(Duration::from_secs(15)).await;
        snap.changed().await.unwrap();
    }
    assert!(!given_up(&mut hist_rx), "waited 40 scans");
    for _ in 0..3 {
        tokio::time::sleep(Duration::from_secs(15)).await;
        snap.changed().await.unwrap();
    }
    assert!(given_up(&mut hist_rx), "gave up, and said so");
    assert_eq!(snap.borrow().inner.mode, Mode::Man);
}

/// The snapshot of the next tick of a control task alone on paused time (15 s of it).
async fn next_tick(snap: &mut TaskSnapshots) -> std::sync::Arc<filmline::runtime::task::Snapshot> {
    tokio::time::sleep(Duration::from_secs(15)).await;
    snap.changed().await.unwrap();
    snap.borrow().clone()
}

/// One tick at a time until `done` holds (at most `max` ticks).
async fn ticks_until(
    snap: &mut TaskSnapshots,
    what: &str,
    max: usize,
    done: impl Fn(&filmline::runtime::task::Snapshot) -> bool,
) -> std::sync::Arc<filmline::runtime::task::Snapshot> {
    for _ in 0..max {
        let s = next_tick(snap).await;
        if done(&s) {
            return s;
        }
    }
    panic!("{what}: not within {max} ticks");
}

/// A control task's published snapshots.
type TaskSnapshots = tokio::sync::watch::Receiver<std::sync::Arc<filmline::runtime::task::Snapshot>>;

/// The benchmark windows assume equally spaced samples of a loop in regulation: a stall the
/// loops did not see, or a mode change between two samples of a loop (MAN and back within one
/// outer period), starts the window again (control task alone, paused time).
#[tokio::test(start_paused = true)]
async fn a_stall_or_a_mode_round_trip_between_samples_restarts_the_benchmark_window() {
    use filmline::control::modes::{LoopId, Mode};
    use filmline::runtime::task::Request;
    let TaskAlone { rt, mut hist_rx, _stop, _join, .. } = spawn_task_alone(1_000_000);
    tokio::spawn(async move { while hist_rx.recv().await.is_some() {} });
    let mut snap = rt.snapshot.clone();
    ticks_until(&mut snap, "inner AUTO permitted", 200, |s| s.inner.permitted_modes.contains(&Mode::Auto)).await;
    rt.request("test", Request::Mode(LoopId::Inner, Mode::Auto)).await.unwrap();
    let s = ticks_until(&mut snap, "inner samples", 50, |s| s.inner.performance.collected >= 5).await;
    assert!(s.inner.performance.collected >= 5);
    // A stall of five periods: one tick, whose sample starts the window again.
    tokio::time::advance(Duration::from_secs(75)).await;
    snap.changed().await.unwrap();
    assert_eq!(snap.borrow().inner.performance.collected, 1, "a stall the loop did not see stays in the window");

    // The cascade closed, the outer loop in AUTO with samples in its window.
    rt.request("test", Request::Mode(LoopId::Inner, Mode::Cas)).await.unwrap();
    ticks_until(&mut snap, "outer AUTO permitted", 400, |s| s.outer.permitted_modes.contains(&Mode::Auto)).await;
    rt.request("test", Request::Mode(LoopId::Outer, Mode::Auto)).await.unwrap();
    ticks_until(&mut snap, "outer samples", 100, |s| s.outer.performance.collected >= 2).await;
    // MAN and back with no tick in between: the outer loop had no sample in MAN, but it did not
    // regulate either.
    rt.request("test", Request::Mode(LoopId::Outer, Mode::Man)).await.unwrap();
    let back = rt.request("test", Request::Mode(LoopId::Outer, Mode::Auto)).await.unwrap();
    assert_eq!(back.outer.performance.collected, 0, "the round trip left the window as it was");
    // It collects again once the loop has settled: its delay (2 outer samples: the inner loop's
    // 3 inner ones, then the outer model's 1) plus N2 (8), eight ticks each.
    let settled = ticks_until(&mut snap, "the settled outer sample", 100, |s| s.outer.performance.collected > 0).await;
    assert_eq!(settled.outer.performance.collected, 1);
    assert!(settled.tick >= back.tick + 8 * 10, "collected after {} ticks", settled.tick - back.tick);
}

/// Over CAS under an outer loop in MAN, the outer output set by hand moves the inner working
/// setpoint a tick after it moves itself: the inner benchmark window collects only once the
/// inner loop has settled after the last of those steps (its delay plus N2), not a tick early.
#[tokio::test(start_paused = true)]
async fn the_inner_window_settles_after_the_last_step_of_the_outer_output() {
    use filmline::control::modes::{LoopId, Mode};
    use filmline::runtime::task::Request;
    let TaskAlone { rt, mut hist_rx, _stop, _join, .. } = spawn_task_alone(1_000_000);
    tokio::spawn(async move { while hist_rx.recv().await.is_some() {} });
    let mut snap = rt.snapshot.clone();
    ticks_until(&mut snap, "inner AUTO permitted", 200, |s| s.inner.permitted_modes.contains(&Mode::Auto)).await;
    rt.request("test", Request::Mode(LoopId::Inner, Mode::Auto)).await.unwrap();
    rt.request("test", Request::Mode(LoopId::Inner, Mode::Cas)).await.unwrap();
    // Settled in CAS first, then the thick sheet asked 50 µm thinner by hand (two outer samples
    // at the rate limit of 30).
    let mut s = next_tick(&mut snap).await;
    for _ in 1..40 {
        s = next_tick(&mut snap).await;
    }
    assert_eq!((s.inner.mode, s.outer.mode), (Mode::Cas, Mode::Man));
    let settle = s.inner.model.delay + s.inner.tuning.n2;
    rt.request("test", Request::Output(LoopId::Outer, s.outer.out - 50.0)).await.unwrap();
    let mut seen = Vec::new();
    for _ in 0..60 {
        let s = next_tick(&mut snap).await;
        seen.push((s.tick, s.inner.working_sp, s.inner.performance.collected));
    }
    let last_step = seen.windows(2).rfind(|w| w[1].1 != w[0].1).map(|w| w[1].0).expect("the setpoint moved");
    let first = seen.iter().find(|x| x.2 > 0).map(|x| x.0).expect("collecting again");
    // The last step's sample and the settle - 1 after it pass first.
    assert!(
        first >= last_step + settle as u64,
        "collected at tick {first}, {} after the last step at {last_step} (settle {settle}): {seen:?}",
        first - last_step
    );
}

/// ISA-18.2: an alarm nobody acknowledged is still there after a restart, with its times.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_unacknowledged_alarm_survives_a_restart() {
    let dir = temp_dir("alarm-restart");
    let t = spawn_app_with(test_config(&dir, 500.0), dir.clone()).await;
    t.wait_line(150.0).await;
    t.put("/api/v1/sim/disturbances", json!({"thin_gauge": {"kind": "off_sheet"}})).await;
    t.wait_line(60.0).await;
    t.put("/api/v1/sim/disturbances", json!({})).await;
    t.wait_line(120.0).await;
    let find = |v: &Value| v.as_array().unwrap().iter().find(|a| a["id"] == "thin_gauge").cloned();
    let before = find(&t.get("/api/v1/alarms").await).expect("thin_gauge alarm");
    assert_eq!(before["state"], "cleared_unacked", "{before}");
    let dir = t.stop().await;

    let t = spawn_app_with(test_config(&dir, 500.0), dir.clone()).await;
    t.wait_line(60.0).await;
    let after = find(&t.get("/api/v1/alarms").await).expect("thin_gauge alarm lost in the restart");
    assert_eq!(after, before);
    let (s, v) = t.call(&t.token, reqwest::Method::POST, "/api/v1/alarms/thin_gauge/ack", None).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    assert!(find(&v).is_none(), "{v}");
    // Acknowledged and cleared: not brought back by the next restart either.
    let dir = t.stop().await;
    let t = spawn_app_with(test_config(&dir, 500.0), dir.clone()).await;
    assert!(find(&t.get("/api/v1/alarms").await).is_none());
    // An acknowledged alarm whose condition holds across the restart stays acknowledged: the
    // thin film (85 µm, loops in MAN) is 3.5 % off a thin-film setpoint of 88 µm.
    assert_eq!(t.put("/api/v1/loops/outer/setpoint", json!({"value": 88.0})).await.0, StatusCode::OK);
    t.wait_line(240.0).await;
    let dev = |v: &Value| v.as_array().unwrap().iter().find(|a| a["id"] == "thin_deviation").cloned();
    assert_eq!(dev(&t.get("/api/v1/alarms").await).expect("thin_deviation")["state"], "active_unacked");
    let (s, v) = t.call(&t.token, reqwest::Method::POST, "/api/v1/alarms/thin_deviation/ack", None).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    let acked = dev(&v).expect("still active");
    assert_eq!(acked["state"], "active_acked");
    let dir = t.stop().await;
    let t = spawn_app_with(test_config(&dir, 500.0), dir.clone()).await;
    t.wait_line(240.0).await;
    let after = dev(&t.get("/api/v1/alarms").await).expect("thin_deviation after restart");
    assert_eq!(after, acked, "re-raised or lost its acknowledgement in the restart");
    t.stop().await;
}

/// A shelved alarm whose condition held when the server stopped still holds after the restart:
/// unshelved during the first ticks (before a debounce from scratch could have confirmed it),
/// it is back at once.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_shelved_alarm_whose_condition_held_returns_at_once_after_a_restart() {
    use reqwest::Method as M;
    let dir = temp_dir("shelf-restart");
    let t = spawn_app_with(test_config(&dir, 500.0), dir.clone()).await;
    // The thin film (85 µm, loops in MAN) 3.5 % off a setpoint of 88 µm.
    assert_eq!(t.put("/api/v1/loops/outer/setpoint", json!({"value": 88.0})).await.0, StatusCode::OK);
    t.wait_line(240.0).await;
    let dev = |v: &Value| v.as_array().unwrap().iter().find(|a| a["id"] == "thin_deviation").cloned();
    assert!(dev(&t.get("/api/v1/alarms").await).is_some(), "thin_deviation raised");
    let body = json!({"minutes": 60, "reason": "gauge 2 check"});
    let (s, v) = t.call(&t.token, M::POST, "/api/v1/alarms/thin_deviation/shelve", Some(body)).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    t.wait_line(30.0).await;
    let dir = t.stop().await;
    // Slow enough to unshelve after the first tick and before a fourth.
    let t = spawn_app_with(test_config(&dir, 10.0), dir.clone()).await;
    t.wait_line(16.0).await;
    let (s, v) = t.call(&t.token, M::POST, "/api/v1/alarms/thin_deviation/unshelve", None).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    let back = dev(&v["alarms"]).expect("back at once");
    assert_eq!(back["state"], "active_unacked", "{v}");
    t.stop().await;
}

/// The outer loop's PV is its 8-scan window mean: its quality and time are the loop's own (good
/// from the first outer sample whose window holds enough good scans; the time of that sample),
/// not gauge 2's latest scan's, which would call a value good and fresh that the loop, and its
/// permitted modes, do not yet.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_outer_pv_quality_and_time_are_the_outer_loops_own() {
    let t = spawn_app(100.0).await;
    t.wait_line(300.0).await;
    let outer = |s: &Value| s["loops"]["outer"].clone();
    let (s, v) = t.put("/api/v1/sim/disturbances", json!({"thin_gauge": {"kind": "off_sheet"}})).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    t.status_until("the outer window bad", LONG_WAIT, |s| outer(s)["pv_quality"] == "bad").await;
    t.wait_line(300.0).await;
    let (s, v) = t.put("/api/v1/sim/disturbances", json!({"thin_gauge": {"kind": "none"}})).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    let (mut waiting, mut times) = (false, std::collections::BTreeSet::new());
    for _ in 0..2000 {
        let o = outer(&t.status().await);
        if o["pv_quality"] == "bad"
            && o["pv_rejection"].as_str().is_some_and(|r| r.starts_with("gauge 2 measures again"))
        {
            waiting = true;
        }
        if o["pv_quality"] == "good" {
            times.insert(o["pv_t_ms"].as_i64().unwrap());
            if times.len() >= 3 {
                break;
            }
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    assert!(waiting, "gauge 2 good again before the outer window was: never shown as such");
    let times: Vec<i64> = times.into_iter().collect();
    assert!(times.len() >= 3, "{times:?}");
    // (An outer sample every 8 ticks of 15 s; a stalled tick may put one a tick later.)
    assert!(
        times.windows(2).all(|w| (w[1] - w[0]) % 15_000 == 0 && w[1] - w[0] >= 120_000),
        "outer samples are at least 2 min apart: {times:?}"
    );
    t.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_alarm_is_raised_acknowledged_and_cleared_through_the_api() {
    let t = spawn_app(500.0).await;
    t.wait_line(150.0).await;
    // Gauge 2 off the sheet (an engineer's simulator disturbance).
    let (s, v) = t.put("/api/v1/sim/disturbances", json!({"thin_gauge": {"kind": "off_sheet"}})).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    assert_eq!(v["thin_gauge"]["kind"], "off_sheet");
    t.wait_line(60.0).await;
    let alarms = t.get("/api/v1/alarms").await;
    let a = alarms.as_array().unwrap().iter().find(|a| a["id"] == "thin_gauge").cloned().expect("thin_gauge alarm");
    assert_eq!(a["state"], "active_unacked");
    assert_eq!(t.get("/api/v1/status").await["loops"]["outer"]["pv_quality"], "bad");
    let (s, v) = t.call(&t.token, reqwest::Method::POST, "/api/v1/alarms/thin_gauge/ack", None).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    assert_eq!(v.as_array().unwrap().iter().find(|a| a["id"] == "thin_gauge").unwrap()["state"], "active_acked");
    let ack = t.event_where("operator", |e| e["action"] == "alarm.thin_gauge.ack" && e["result"] == "ok").await;
    assert_eq!((&ack["old"], &ack["new"]), (&json!("active_unacked"), &json!("active_acked")), "{ack}");
    t.event_where("alarm", |e| e["message"].as_str().unwrap_or("").starts_with("thin_gauge: active_acked")).await;
    // Cleared after the ack: gone.
    t.put("/api/v1/sim/disturbances", json!({})).await;
    t.wait_line(60.0).await;
    let alarms = t.get("/api/v1/alarms").await;
    assert!(!alarms.as_array().unwrap().iter().any(|a| a["id"] == "thin_gauge"), "{alarms}");
    t.event_where("alarm", |e| e["message"].as_str().unwrap_or("").starts_with("thin_gauge: normal")).await;
    t.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_alarm_shelved_for_a_calibration_stays_quiet_survives_a_restart_and_returns_when_due() {
    use reqwest::Method as M;
    let dir = temp_dir("shelve");
    let t = spawn_app_with(test_config(&dir, 500.0), dir.clone()).await;
    let viewer = t.add_user("vera", "viewer").await;
    t.wait_line(150.0).await;
    let (s, _) = t.put("/api/v1/sim/disturbances", json!({"thin_gauge": {"kind": "off_sheet"}})).await;
    assert_eq!(s, StatusCode::OK);
    t.wait_line(60.0).await;
    assert!(t.get("/api/v1/alarms").await.as_array().unwrap().iter().any(|a| a["id"] == "thin_gauge"));
    // Refused, naming the field; nothing shelved.
    for (path, body, status, field) in [
        ("/api/v1/alarms/thin_gauge/shelve", json!({"minutes": 0, "reason": "x"}), StatusCode::BAD_REQUEST, "minutes"),
        (
            "/api/v1/alarms/thin_gauge/shelve",
            json!({"minutes": 600, "reason": "x"}),
            StatusCode::BAD_REQUEST,
            "minutes",
        ),
        ("/api/v1/alarms/thin_gauge/shelve", json!({"minutes": 30, "reason": " "}), StatusCode::BAD_REQUEST, "reason"),
        ("/api/v1/alarms/thin_gauge/shelve", json!({"minutes": 30}), StatusCode::BAD_REQUEST, "reason"),
        ("/api/v1/alarms/warp_core/shelve", json!({"minutes": 30, "reason": "x"}), StatusCode::NOT_FOUND, "id"),
        ("/api/v1/alarms/thin_gauge/unshelve", json!(null), StatusCode::CONFLICT, "id"),
        // One line in the alarm list and the audit trail.
        (
            "/api/v1/alarms/thin_gauge/shelve",
            json!({"minutes": 30, "reason": "cal\u{1b}[2J"}),
            StatusCode::BAD_REQUEST,
            "reason",
        ),
        (
            "/api/v1/alarms/thin_gauge/shelve",
            json!({"minutes": 30, "reason": "cal\nline 2"}),
            StatusCode::BAD_REQUEST,
            "reason",
        ),
    ] {
        let body = (!body.is_null()).then_some(body);
        let (s, v) = t.call(&t.token, M::POST, path, body).await;
        assert_error(s, &v, status, field);
    }
    // A refused request quotes its own words (an alarm id, a path) in the audit trail cut to a
    // few hundred characters, however long they were.
    let long = "x".repeat(20_000);
    let (s, v) = t.call(&t.token, M::POST, &format!("/api/v1/alarms/{long}/ack"), None).await;
    assert_error(s, &v, StatusCode::NOT_FOUND, "id");
    assert!(v["error"]["message"].as_str().unwrap().len() < 200, "{}", &v["error"]["message"].as_str().unwrap()[..200]);
    let (s, v) = t.call(&t.token, M::PUT, &format!("/api/v1/{long}"), Some(json!({}))).await;
    assert_error(s, &v, StatusCode::NOT_FOUND, "path");
    let refused =
        t.event_where("operator", |e| e["action"].as_str().is_some_and(|a| a.starts_with("PUT /api/v1/xxx"))).await;
    let acked = t.event_where("operator", |e| e["action"].as_str().is_some_and(|a| a.starts_with("alarm.xxx"))).await;
    // An extension method of any length is the request's own word too.
    let method = M::from_bytes(&[b'A'; 5_000]).unwrap();
    let (s, _) = t.call(&t.token, method, "/api/v1/alarms", None).await;
    assert!(s.is_client_error(), "{s}");
    let odd = t.event_where("operator", |e| e["action"].as_str().is_some_and(|a| a.starts_with("AAAA"))).await;
    // A refused reason is quoted on one line, its control characters escaped.
    let reason = t
        .event_where("operator", |e| {
            e["action"] == "alarm.thin_gauge.shelve" && e["new"].as_str().is_some_and(|n| n.contains("cal\\u{1b}[2J"))
        })
        .await;
    for e in [refused, acked, odd, reason] {
        let texts = [&e["action"], &e["new"], &e["message"]].map(|v| v.as_str().unwrap_or("").to_string());
        assert!(texts.iter().all(|x| x.chars().count() < 500 && !x.chars().any(char::is_control)), "{texts:?}");
    }
    let (s, _) =
        t.call(&viewer, M::POST, "/api/v1/alarms/thin_gauge/shelve", Some(json!({"minutes": 30, "reason": "x"}))).await;
    assert_eq!(s, StatusCode::FORBIDDEN);
    assert_eq!(t.status().await["shelved"], json!([]));

    // Shelved for 30 min: gone from the list and the banner, nothing to acknowledge.
    let (s, v) = t
        .call(
            &t.token,
            M::POST,
            "/api/v1/alarms/thin_gauge/shelve",
            Some(json!({"minutes": 30, "reason": "gauge 2 calibration"})),
        )
        .await;
    assert_eq!(s, StatusCode::OK, "{v}");
    assert!(!v["alarms"].as_array().unwrap().iter().any(|a| a["id"] == "thin_gauge"), "{v}");
    assert_eq!(v["shelved"][0]["id"], "thin_gauge");
    assert_eq!(v["shelved"][0]["by"], "admin");
    t.event_where("operator", |e| e["action"] == "alarm.thin_gauge.shelve" && e["result"] == "ok").await;
    t.wait_line(300.0).await;
    let s1 = t.status().await;
    assert!(!s1["alarms"].as_array().unwrap().iter().any(|a| a["id"] == "thin_gauge"), "still shelved");
    assert_eq!(s1["loops"]["outer"]["pv_quality"], "bad", "the condition is still there");
    // A restart keeps the shelf (the simulator's disturbances are not kept: off the sheet again).
    let dir = t.stop().await;
    let t = spawn_app_with(test_config(&dir, 500.0), dir.clone()).await;
    let (s, _) = t.put("/api/v1/sim/disturbances", json!({"thin_gauge": {"kind": "off_sheet"}})).await;
    assert_eq!(s, StatusCode::OK);
    t.wait_line(150.0).await;
    let s2 = t.status().await;
    assert_eq!(s2["shelved"][0]["id"], "thin_gauge", "{:#}", s2["shelved"]);
    assert!(!s2["alarms"].as_array().unwrap().iter().any(|a| a["id"] == "thin_gauge"));
    // Time up: back, unacknowledged, as the gauge is still off the sheet.
    let back = t
        .status_until("the shelf to expire", LONG_WAIT, |s| {
            s["alarms"].as_array().unwrap().iter().any(|a| a["id"] == "thin_gauge" && a["state"] == "active_unacked")
        })
        .await;
    assert_eq!(back["shelved"], json!([]));
    let until = s2["shelved"][0]["until_ms"].as_i64().unwrap();
    assert!(back["t_ms"].as_i64().unwrap() >= until, "not before its time");
    t.event_where("alarm", |e| e["message"].as_str().unwrap_or("").starts_with("thin_gauge: unshelved, time up")).await;
    // Shelved again and unshelved by hand: back at once.
    let (s, _) = t
        .call(&t.token, M::POST, "/api/v1/alarms/thin_gauge/shelve", Some(json!({"minutes": 480, "reason": "x"})))
        .await;
    assert_eq!(s, StatusCode::OK);
    let (s, v) = t.call(&t.token, M::POST, "/api/v1/alarms/thin_gauge/unshelve", None).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    t.status_until("the alarm to return", LONG_WAIT, |s| {
        s["alarms"].as_array().unwrap().iter().any(|a| a["id"] == "thin_gauge")
    })
    .await;
    t.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_kiosk_reads_status_only_and_sessions_expire() {
    let dir = temp_dir("kiosk");
    let mut cfg = test_config(&dir, 100.0);
    cfg.server.allow_anonymous_status = true;
    cfg.server.session_hours = 1.5 / 3600.0; // 1.5 s
    let t = spawn_app_with(cfg, dir).await;
    let anon = reqwest::Client::new();
    for (path, want) in [
        ("/api/v1/status", StatusCode::OK),
        ("/api/v1/loops/outer", StatusCode::OK),
        ("/api/v1/alarms", StatusCode::OK),
        ("/api/v1/events", StatusCode::UNAUTHORIZED),
        ("/api/v1/history?tags=outer.pv", StatusCode::UNAUTHORIZED),
        // What the status shows anyway, and the live CD profile.
        ("/api/v1/loops/outer/model", StatusCode::OK),
        ("/api/v1/loops/inner/tuning", StatusCode::OK),
        ("/api/v1/profile", StatusCode::OK),
        // The product grades are not live state.
        ("/api/v1/grades", StatusCode::UNAUTHORIZED),
        ("/api/v1/report", StatusCode::UNAUTHORIZED),
    ] {
        assert_eq!(anon.get(t.url(path)).send().await.unwrap().status(), want, "{path}");
    }
    let r = anon.put(t.url("/api/v1/loops/inner/setpoint")).json(&json!({"value": 1040.4})).send().await.unwrap();
    assert_eq!(r.status(), StatusCode::UNAUTHORIZED, "writes always need a login");
    let token = t.login("admin", ADMIN_PW).await;
    let (s, me) = t.call(&token, reqwest::Method::GET, "/api/v1/auth/me", None).await;
    assert_eq!(s, StatusCode::OK);
    // What is left, by the server's clock (a client counts down from it on its own).
    let left = me["expires_in_s"].as_f64().unwrap();
    assert!(left > 0.0 && left <= 1.5, "{me}");
    // A live stream ends with its session's expiry, not at the next 30 s re-check.
    {
        use futures_util::StreamExt;
        use tokio_tungstenite::tungstenite::client::IntoClientRequest;
        let mut req = (t.base.replace("http://", "ws://") + "/api/v1/ws").into_client_request().unwrap();
        req.headers_mut().insert("authorization", format!("Bearer {token}").parse().unwrap());
        let (mut ws, _) = tokio_tungstenite::connect_async(req).await.unwrap();
        let first: Value = serde_json::from_str(ws.next().await.unwrap().unwrap().to_text().unwrap()).unwrap();
        assert_eq!(first["type"], "snapshot");
        let closed = closed_within(&mut ws, Duration::from_secs(10)).await;
        assert_eq!(closed, Ok(true), "the socket of an expired session still streams");
    }
    let (s, _) = t.call(&token, reqwest::Method::GET, "/api/v1/auth/me", None).await;
    assert_eq!(s, StatusCode::UNAUTHORIZED, "expired session");
    t.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_engineer_loads_a_model_that_is_checked_audited_and_kept_across_a_restart() {
    let dir = temp_dir("model");
    let t = spawn_app_with(test_config(&dir, 200.0), dir.clone()).await;
    t.wait_line(30.0).await;
    assert_eq!(t.put("/api/v1/loops/inner/identification", json!({"enabled": false})).await.0, StatusCode::OK);
    let before = t.get("/api/v1/loops/inner/model").await;
    assert_eq!(before["source"], "configured", "{before}");
    let a = before["a"].clone();
    let scaled: Vec<f64> = before["b"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap() * 1.25).collect();
    let d = before["delay"].as_u64().unwrap();
    for (body, field) in [
        (json!({"a": a, "b": scaled, "delay": d + 1}), "delay"),
        (json!({"a": [2.0, -0.2, 0.0], "b": scaled}), "a"),
        (json!({"a": a}), "b"),
        (json!({"a": a, "b": scaled, "gain": -1.0}), "gain"),
        (json!({"a": a, "b": [-40.0, 0.0, 0.0]}), "b"),
    ] {
        let (s, v) = t.put("/api/v1/loops/inner/model", body.clone()).await;
        assert_error(s, &v, StatusCode::BAD_REQUEST, field);
        let now = t.get("/api/v1/loops/inner/model").await;
        assert_eq!((&now["a"], &now["b"]), (&before["a"], &before["b"]), "{body} changed the model");
    }
    let operator = t.add_user("olga", "operator").await;
    let (s, _) =
        t.call(&operator, reqwest::Method::PUT, "/api/v1/loops/inner/model", Some(json!({"a": a, "b": scaled}))).await;
    assert_eq!(s, StatusCode::FORBIDDEN);

    let (s, v) = t.put("/api/v1/loops/inner/model", json!({"a": a, "b": scaled})).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    assert_eq!(v["b"], json!(scaled));
    assert_eq!(v["source"], "loaded");
    assert!(v["last_update"].is_string(), "{v}");
    let gain = |m: &Value| m["gain"].as_f64().unwrap();
    assert!((gain(&v) - 1.25 * gain(&before)).abs() < 1e-9, "{v}");
    assert_eq!(t.status().await["loops"]["inner"]["model"]["b"], json!(scaled));
    t.event_where("operator", |e| {
        e["action"] == "inner.model"
            && e["result"] == "ok"
            && e["old"].as_str().is_some_and(|o| o.starts_with("A=[1.0, -0.2"))
            && e["new"].as_str().is_some_and(|n| n.contains(&format!("{:?}", scaled[0])))
    })
    .await;
    t.wait_line(120.0).await;
    assert_eq!(t.get("/api/v1/loops/inner/model").await["b"], json!(scaled), "frozen: kept as loaded");

    let dir = t.stop().await;
    let t = spawn_app_with(test_config(&dir, 200.0), dir.clone()).await;
    let m = t.get("/api/v1/loops/inner/model").await;
    assert_eq!((&m["b"], &m["source"]), (&json!(scaled), &json!("loaded")), "{m}");
    t.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn admins_list_and_delete_users_keep_an_admin_and_anyone_changes_their_own_password() {
    use reqwest::Method as M;
    let t = spawn_app(200.0).await;
    let vera = t.add_user("vera", "viewer").await;
    let erin = t.add_user("erin", "engineer").await;
    let users = t.get("/api/v1/users").await;
    let names: Vec<&str> = users.as_array().unwrap().iter().map(|u| u["name"].as_str().unwrap()).collect();
    assert_eq!(names, ["admin", "erin", "vera"], "{users}");
    assert_eq!(users[2]["role"], "viewer");
    assert_eq!(users[2]["sessions"], 1);
    assert!(users[2]["created"].as_str().unwrap().ends_with('Z'), "{users}");
    assert_eq!(t.call(&erin, M::GET, "/api/v1/users", None).await.0, StatusCode::FORBIDDEN);

    // Vera changes her password from one of two sessions: that one goes on, the other ends.
    let vera2 = t.login("vera", "vera-password-1").await;
    let pw = |current: &str, new: &str| json!({"current": current, "new": new});
    for (body, field) in [
        (pw("wrong-password-1", "vera-new-password"), "current"),
        (pw("vera-password-1", "short"), "new"),
        (pw("vera-password-1", "vera-password-1"), "new"),
        (json!({"current": "vera-password-1", "new": "vera-new-password", "confirm": "x"}), "confirm"),
    ] {
        let (s, v) = t.call(&vera, M::PUT, "/api/v1/auth/password", Some(body)).await;
        assert_error(s, &v, StatusCode::BAD_REQUEST, field);
    }
    assert_eq!(t.call(&vera2, M::GET, "/api/v1/auth/me", None).await.0, StatusCode::OK, "refusals change nothing");
    let (s, v) = t.call(&vera, M::PUT, "/api/v1/auth/password", Some(pw("vera-password-1", "vera-new-password"))).await;
    assert_eq!(s, StatusCode::NO_CONTENT, "{v}");
    assert_eq!(t.call(&vera, M::GET, "/api/v1/auth/me", None).await.0, StatusCode::OK);
    assert_eq!(t.call(&vera2, M::GET, "/api/v1/auth/me", None).await.0, StatusCode::UNAUTHORIZED);
    let login = |p: &str| json!({"username": "vera", "password": p});
    let (s, _) = t.call("-", M::POST, "/api/v1/auth/login", Some(login("vera-password-1"))).await;
    assert_eq!(s, StatusCode::UNAUTHORIZED, "the old password is gone");
    t.login("vera", "vera-new-password").await;
    t.event_where("auth", |e| e["action"] == "password" && e["user"] == "vera" && e["result"] == "ok").await;

    // Deleting: not oneself, not an unknown name, not as an engineer; then it ends the sessions.
    let (s, v) = t.call(&t.token, M::DELETE, "/api/v1/users/admin", None).await;
    assert_error(s, &v, StatusCode::CONFLICT, "name");
    let (s, v) = t.call(&t.token, M::DELETE, "/api/v1/users/nobody", None).await;
    assert_error(s, &v, StatusCode::NOT_FOUND, "name");
    // A name with a line break in the path (and one in a role refused): audited on one line.
    let (s, v) = t.call(&t.token, M::DELETE, "/api/v1/users/a%0Afake%20row", None).await;
    assert_error(s, &v, StatusCode::NOT_FOUND, "name");
    let bad = json!({"name": "x\nadmin logged in", "role": "r\noot", "password": "0123456789ab"});
    let (s, v) = t.call(&t.token, M::POST, "/api/v1/users", Some(bad)).await;
    assert_error(s, &v, StatusCode::BAD_REQUEST, "role");
    for (action, result) in [("user.delete", "rejected: unknown"), ("user.add", "rejected: bad role")] {
        let e = t
            .event_where("auth", |e| {
                e["action"] == action
                    && e["result"] == result
                    && e["message"].as_str().is_some_and(|m| m.contains("fake") || m.contains("logged in"))
            })
            .await;
        let m = e["message"].as_str().unwrap();
        assert!(!m.contains('\n') && m.contains("\\n"), "{m}");
    }
    assert_eq!(t.call(&erin, M::DELETE, "/api/v1/users/vera", None).await.0, StatusCode::FORBIDDEN);
    assert_eq!(t.call(&t.token, M::DELETE, "/api/v1/users/erin", None).await.0, StatusCode::NO_CONTENT);
    assert_eq!(t.call(&erin, M::GET, "/api/v1/status", None).await.0, StatusCode::UNAUTHORIZED);
    let (s, _) = t
        .call("-", M::POST, "/api/v1/auth/login", Some(json!({"username": "erin", "password": "erin-password-1"})))
        .await;
    assert_eq!(s, StatusCode::UNAUTHORIZED);
    t.event_where("auth", |e| {
        e["action"] == "user.delete" && e["result"] == "ok" && e["old"] == "engineer" && e["new"] == "deleted"
    })
    .await;

    // There is always an admin: the last one cannot be demoted or deleted.
    let add = |name: &str, role: &str| json!({"name": name, "role": role, "password": format!("{name}-password-1")});
    let (s, v) = t.call(&t.token, M::POST, "/api/v1/users", Some(add("admin", "viewer"))).await;
    assert_error(s, &v, StatusCode::CONFLICT, "role");
    assert_eq!(t.get("/api/v1/auth/me").await["role"], "admin", "refused, and the session lives on");
    let ada = t.add_user("ada", "admin").await;
    t.event_where("auth", |e| e["action"] == "user.add" && e["old"] == "none" && e["new"] == "admin").await;
    assert_eq!(t.call(&ada, M::DELETE, "/api/v1/users/admin", None).await.0, StatusCode::NO_CONTENT);
    let (s, v) = t.call(&ada, M::POST, "/api/v1/users", Some(add("ada", "operator"))).await;
    assert_error(s, &v, StatusCode::CONFLICT, "role");
    let users = t.call(&ada, M::GET, "/api/v1/users", None).await.1;
    assert_eq!(
        users,
        json!([{"name": "ada", "role": "admin", "created": users[0]["created"], "sessions": 1},
        {"name": "vera", "role": "viewer", "created": users[1]["created"], "sessions": 2}])
    );
    // Replacing a user says what it was (a promotion here), not just what it is now.
    let (s, v) = t.call(&ada, M::POST, "/api/v1/users", Some(add("vera", "operator"))).await;
    assert_eq!(s, StatusCode::CREATED, "{v}");
    // (Read as ada: the first admin is gone.)
    let mut replaced = None;
    for _ in 0..100 {
        let (_, ev) = t.call(&ada, M::GET, "/api/v1/events?kind=auth&limit=100", None).await;
        replaced = ev.as_array().and_then(|ev| {
            ev.iter().find(|e| e["action"] == "user.add" && e["old"] == "viewer" && e["new"] == "operator").cloned()
        });
        if replaced.is_some() {
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let replaced = replaced.expect("the replacement was not audited old → new");
    assert_eq!(replaced["message"], "ada replaced vera: role viewer → operator, a new password, sessions ended");
    t.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn operators_keep_a_shift_log_that_the_events_the_trends_and_the_report_show() {
    use reqwest::Method as M;
    let t = spawn_app(200.0).await;
    let vera = t.add_user("vera", "viewer").await;
    let otto = t.add_user("otto", "operator").await;
    t.wait_line(1200.0).await;
    let now = t.status().await["t_ms"].as_i64().unwrap();
    let note = |body: Value| t.call(&otto, M::POST, "/api/v1/notes", Some(body));
    let (s, _) = t.call(&vera, M::POST, "/api/v1/notes", Some(json!({"text": "hello"}))).await;
    assert_eq!(s, StatusCode::FORBIDDEN);
    let future = filmline::api::rfc3339(now + 3_600_000);
    let ancient = filmline::api::rfc3339(now - 8 * 86_400_000);
    for (body, field) in [
        (json!({"text": "   "}), "text"),
        (json!({"text": "x".repeat(501)}), "text"),
        (json!({"text": "bell\u{7}"}), "text"),
        (json!({"text": "ok", "at": "yesterday"}), "at"),
        (json!({"text": "ok", "at": future}), "at"),
        (json!({"text": "ok", "at": ancient}), "at"),
        (json!({"text": "ok", "colour": "red"}), "colour"),
    ] {
        let (s, v) = note(body).await;
        assert_error(s, &v, StatusCode::BAD_REQUEST, field);
    }
    let earlier = now - 600_000;
    let (s, v) = note(json!({"text": "die bolts 12-14 adjusted", "at": filmline::api::rfc3339(earlier)})).await;
    assert_eq!(s, StatusCode::CREATED, "{v}");
    assert_eq!((v["t_ms"].as_i64(), &v["user"]), (Some(earlier), &json!("otto")));
    let (s, v) = note(json!({"text": "  new resin lot 4711\r\nfrom silo B  "})).await;
    assert_eq!(s, StatusCode::CREATED, "{v}");
    assert_eq!(v["text"], "new resin lot 4711\nfrom silo B", "trimmed, line break kept (CRLF as LF)");
    // A note about two days ago is not a historian two days behind.
    let (s, v) =
        note(json!({"text": "found later: resin lot 4710 wet", "at": filmline::api::rfc3339(now - 2 * 86_400_000)}))
            .await;
    assert_eq!(s, StatusCode::CREATED, "{v}");
    t.wait_line(120.0).await;
    let st = t.status().await;
    assert!(!st["alarms"].as_array().unwrap().iter().any(|a| a["id"] == "history"), "{:#}", st["alarms"]);

    // The events: of one kind or several, in a window.
    let since = urlencode(&filmline::api::rfc3339(now - 3_600_000));
    let notes = t.event_where("note", |e| e["message"].as_str().is_some_and(|m| m.starts_with("new resin"))).await;
    assert_eq!(notes["user"], "otto");
    let ev = t.get(&format!("/api/v1/events?kind=note&since={since}")).await;
    let texts: Vec<&str> = ev.as_array().unwrap().iter().map(|e| e["message"].as_str().unwrap()).collect();
    assert_eq!(texts, ["die bolts 12-14 adjusted", "new resin lot 4711\nfrom silo B"], "oldest first");
    // Several kinds: each of them.
    let ev = t.get(&format!("/api/v1/events?kind=auth,note&since={since}&limit=10000")).await;
    for kind in ["auth", "note"] {
        assert!(ev.as_array().unwrap().iter().any(|e| e["kind"] == kind), "{kind} missing: {ev:#}");
    }
    assert!(ev.as_array().unwrap().iter().all(|e| e["kind"] == "auth" || e["kind"] == "note"), "{ev:#}");
    // `until` alone: the day before it.
    let two_days = urlencode(&filmline::api::rfc3339(now - 2 * 86_400_000 + 1));
    // (Posted after the note waited for above: polled until the writer has it too.)
    let t0 = std::time::Instant::now();
    let ev = loop {
        let ev = t.get(&format!("/api/v1/events?kind=note&until={two_days}")).await;
        if !ev.as_array().unwrap().is_empty() || t0.elapsed() > LONG_WAIT {
            break ev;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    };
    let texts: Vec<&str> = ev.as_array().unwrap().iter().map(|e| e["message"].as_str().unwrap()).collect();
    assert_eq!(texts, ["found later: resin lot 4710 wet"]);
    let until = urlencode(&filmline::api::rfc3339(now - 60_000));
    let ev = t.get(&format!("/api/v1/events?kind=note,operator&since={since}&until={until}")).await;
    assert!(ev.as_array().unwrap().iter().all(|e| e["t_ms"].as_i64().unwrap() <= now - 60_000), "{ev:#}");
    assert!(ev.as_array().unwrap().iter().any(|e| e["message"] == "die bolts 12-14 adjusted"), "{ev:#}");
    assert!(!ev.as_array().unwrap().iter().any(|e| e["kind"] == "auth"), "{ev:#}");
    for (q, field) in [
        ("kind=note,gossip", "kind"),
        ("kind=", "kind"),
        ("kind=note,", "kind"),
        (&format!("since={since}&until=2000-01-01T00:00:00Z") as &str, "until"),
    ] {
        let (s, v) = t.call(&t.token, M::GET, &format!("/api/v1/events?{q}"), None).await;
        assert_error(s, &v, StatusCode::BAD_REQUEST, field);
    }
    // The report of the period lists them, oldest first.
    let r = t.get("/api/v1/report").await;
    let listed: Vec<(&str, &str)> = r["notes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|n| (n["user"].as_str().unwrap(), n["text"].as_str().unwrap()))
        .collect();
    assert_eq!(listed, [("otto", "die bolts 12-14 adjusted"), ("otto", "new resin lot 4711\nfrom silo B")]);
    assert_eq!(r["events"]["by_kind"]["note"], 2, "the note of two days ago is not in the last shift");

    // Paging with `after`: events that share a millisecond are each seen once, in both orders.
    let same = filmline::api::rfc3339(now - 300_000);
    for text in ["page a", "page b", "page c"] {
        assert_eq!(note(json!({"text": text, "at": same})).await.0, StatusCode::CREATED);
    }
    t.event_where("note", |e| e["message"] == "page c").await;
    for order in ["asc", "desc"] {
        let mut seen = Vec::new();
        let mut q = format!("kind=note&since={since}&limit=1&order={order}");
        loop {
            let page = t.get(&format!("/api/v1/events?{q}")).await;
            let Some(e) = page.as_array().unwrap().first() else { break };
            assert_eq!(page.as_array().unwrap().len(), 1, "{page:#}");
            seen.push(e["message"].as_str().unwrap().to_string());
            // With a cursor, `since` defaults to no start: oldest first, the cursor is where the
            // page starts; newest first, `since` still ends the list (before the note of two
            // days ago).
            let since = if order == "desc" { format!("&since={since}") } else { String::new() };
            q = format!("kind=note&limit=1&order={order}&after={}{since}", e["id"]);
        }
        let mut want =
            vec!["die bolts 12-14 adjusted", "page a", "page b", "page c", "new resin lot 4711\nfrom silo B"];
        if order == "desc" {
            want.reverse();
        }
        assert_eq!(seen, want, "{order}");
    }
    for q in ["after=999999999", "after=first"] {
        let (s, v) = t.call(&t.token, M::GET, &format!("/api/v1/events?{q}"), None).await;
        assert_error(s, &v, StatusCode::BAD_REQUEST, "after");
    }
    // Following the log as it grows: `after_id` goes by the order of storing, so a note about
    // something earlier, written later, is not behind the cursor (as it is behind a time cursor).
    let log = t.get("/api/v1/events?kind=note&after_id=0").await;
    let texts: Vec<&str> = log.as_array().unwrap().iter().map(|e| e["message"].as_str().unwrap()).collect();
    assert_eq!(
        texts,
        [
            "die bolts 12-14 adjusted",
            "new resin lot 4711\nfrom silo B",
            "found later: resin lot 4710 wet",
            "page a",
            "page b",
            "page c"
        ],
        "in the order written, whatever their times"
    );
    let last = log.as_array().unwrap().last().unwrap()["id"].as_i64().unwrap();
    let newest_by_time = t.get("/api/v1/events?kind=note&order=desc&limit=1").await[0]["id"].as_i64().unwrap();
    let earlier = filmline::api::rfc3339(now - 600_000);
    assert_eq!(note(json!({"text": "late entry", "at": earlier})).await.0, StatusCode::CREATED);
    t.event_where("note", |e| e["message"] == "late entry").await;
    let next = t.get(&format!("/api/v1/events?kind=note&after_id={last}")).await;
    assert_eq!(next.as_array().unwrap().len(), 1, "{next:#}");
    assert_eq!(next[0]["message"], "late entry");
    let by_time = t.get(&format!("/api/v1/events?kind=note&after={newest_by_time}")).await;
    assert!(by_time.as_array().unwrap().is_empty(), "behind a time cursor: {by_time:#}");
    for (q, field) in [
        ("after_id=-1", "after_id"),
        (&format!("after_id={last}&after={last}") as &str, "after_id"),
        ("after_id=0&order=desc", "order"),
        ("after_id=x", "after_id"),
    ] {
        let (s, v) = t.call(&t.token, M::GET, &format!("/api/v1/events?{q}"), None).await;
        assert_error(s, &v, StatusCode::BAD_REQUEST, field);
    }
    t.stop().await;
}

/// The trail can be read without its refusals (what the trends mark: changes that happened), or
/// as only them (an audit of what was refused), so a flood of refused requests cannot push the
/// changes out of a limited page.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn events_can_leave_out_or_pick_the_refusals() {
    let dir = temp_dir("events-result");
    let t = spawn_app_with(test_config(&dir, 100.0), dir).await;
    t.wait_line(30.0).await;
    assert_eq!(t.put("/api/v1/loops/inner/setpoint", json!({"value": 1040.0})).await.0, StatusCode::OK);
    for _ in 0..5 {
        let (s, _) = t.put("/api/v1/loops/inner/setpoint", json!({"value": 1.0e9})).await;
        assert_eq!(s, StatusCode::BAD_REQUEST);
    }
    t.event_where("operator", |e| e["result"] == "ok").await;
    let refused = |e: &Value| e["result"].as_str().is_some_and(|r| r.starts_with("rejected"));
    // All five refusals stored (one found does not say the batch after it is in).
    let t0 = std::time::Instant::now();
    while t.get("/api/v1/events?kind=operator&result=rejected").await.as_array().unwrap().len() < 5 {
        assert!(t0.elapsed() < LONG_WAIT, "the five refusals were not stored");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let all = t.get("/api/v1/events?kind=operator").await;
    let all = all.as_array().unwrap();
    assert!(all.iter().filter(|e| refused(e)).count() >= 5, "{all:#?}");
    // The newest page of two: without the refusals, the change is on it.
    let ok = t.get("/api/v1/events?kind=operator&result=ok&order=desc&limit=2").await;
    let ok = ok.as_array().unwrap();
    assert!(!ok.is_empty() && ok.iter().all(|e| !refused(e)), "{ok:#?}");
    assert!(ok.iter().any(|e| e["action"] == "inner.setpoint" && e["result"] == "ok"), "{ok:#?}");
    let only = t.get("/api/v1/events?kind=operator&result=rejected").await;
    let only = only.as_array().unwrap();
    assert_eq!(only.len(), all.iter().filter(|e| refused(e)).count(), "{only:#?}");
    assert!(only.iter().all(refused));
    let (s, v) = t.call(&t.token, reqwest::Method::GET, "/api/v1/events?result=refused", None).await;
    assert_error(s, &v, StatusCode::BAD_REQUEST, "result");
    t.stop().await;
}

/// A grade move a restart interrupts goes on from the saved setpoint once the modes are back,
/// unless an operator set that loop's setpoint (or a mode) first.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_setpoint_ramp_goes_on_after_a_restart_unless_an_operator_acted_first() {
    let dir = temp_dir("ramp-restart");
    let t = spawn_app_with(test_config(&dir, 1000.0), dir.clone()).await;
    t.wait_line(60.0).await;
    assert_eq!(t.put("/api/v1/loops/inner/mode", json!({"mode": "AUTO"})).await.0, StatusCode::OK);
    let (s, v) = t.put("/api/v1/loops/inner/setpoint", json!({"value": 1075.0, "ramp_per_min": 0.25})).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    let sp = |s: &Value| s["loops"]["inner"]["sp"].as_f64().unwrap();
    let sp0 = v["sp"].as_f64().unwrap();
    assert!(sp0 < 1045.0, "{v}");
    // 3 µm on after 12 min of line time (under a second here), two hours (7 s) from its end.
    let seen = sp(&t.status_until("the ramp under way", LONG_WAIT, |s| sp(s) >= sp0 + 3.0).await);
    let dir = t.stop().await;
    let t = spawn_app_with(test_config(&dir, 1000.0), dir.clone()).await;
    let resumed = t
        .event_where("control", |e| {
            e["message"].as_str().is_some_and(|m| {
                m.starts_with("setpoint ramp on the inner loop to 1075 at 0.25/min resumed after restart from")
            })
        })
        .await;
    let from: f64 = resumed["message"].as_str().unwrap().rsplit(' ').next().unwrap().parse().unwrap();
    // Where the ramp had got to: the state is saved every outer sample, so at most one of them
    // (0.5 µm) behind what was seen before the stop.
    assert!(from >= seen - 0.5 - 1e-9 && from < 1075.0, "{resumed} (seen {seen})");
    let st = t.status_until("the modes back", LONG_WAIT, |s| s["loops"]["inner"]["mode"] == "AUTO").await;
    assert_eq!(st["loops"]["inner"]["ramp"], json!({"target": 1075.0, "rate_per_min": 0.25}));
    assert!(sp(&st) >= from, "{}", st["loops"]["inner"]);

    // Restarted again in real time (the first scan takes 15 s): an operator's setpoint before
    // the modes are back wins, and the ramp is reported as not resumed.
    let dir = t.stop().await;
    let t = spawn_app_with(test_config(&dir, 1.0), dir.clone()).await;
    let (s, v) = t.put("/api/v1/loops/inner/setpoint", json!({"value": 1050.0})).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    t.event_where("control", |e| {
        e["message"]
            == "setpoint ramp on the inner loop to 1075 not resumed after restart (an operator set the setpoint first)"
    })
    .await;
    let st = t.status().await;
    assert_eq!(st["loops"]["inner"]["mode"], "MAN", "the modes are not back yet");
    assert!(st["loops"]["inner"]["ramp"].is_null(), "{}", st["loops"]["inner"]);
    assert_eq!(sp(&st), 1050.0);
    t.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_setpoint_ramp_over_the_api_is_shown_audited_and_ends_at_its_target() {
    let t = spawn_app(400.0).await;
    t.wait_line(60.0).await;
    assert_eq!(t.put("/api/v1/loops/inner/mode", json!({"mode": "AUTO"})).await.0, StatusCode::OK);
    let (s, v) = t.put("/api/v1/loops/inner/setpoint", json!({"value": 1060.4, "ramp_per_min": 4.0})).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    assert_eq!(v["ramp"], json!({"target": 1060.4, "rate_per_min": 4.0}), "{v}");
    // 1 µm per 15-s sample: on its way after a minute, there after five.
    let mid = t
        .status_until("the ramp under way", LONG_WAIT, |s| {
            let sp = s["loops"]["inner"]["sp"].as_f64().unwrap();
            sp > 1041.0 && sp < 1059.0
        })
        .await;
    assert!(mid["loops"]["inner"]["ramp"].is_object(), "{}", mid["loops"]["inner"]);
    let done = t.status_until("the ramp to end", LONG_WAIT, |s| s["loops"]["inner"]["ramp"].is_null()).await;
    assert_eq!(done["loops"]["inner"]["sp"], 1060.4);
    t.event_where("control", |e| e["message"] == "setpoint ramp on the inner loop reached 1060.4").await;
    // A ramp needs the loop in AUTO; one that would take more than a day is refused.
    let (s, v) = t.put("/api/v1/loops/inner/setpoint", json!({"value": 1040.4, "ramp_per_min": 0.001})).await;
    assert_error(s, &v, StatusCode::BAD_REQUEST, "ramp_per_min");
    // Ended on the way by a mode change: logged where it got to.
    let (s, v) = t.put("/api/v1/loops/inner/setpoint", json!({"value": 1040.4, "ramp_per_min": 2.0})).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    t.status_until("the ramp under way", LONG_WAIT, |s| s["loops"]["inner"]["sp"].as_f64().unwrap() < 1058.0).await;
    assert_eq!(t.put("/api/v1/loops/inner/mode", json!({"mode": "MAN"})).await.0, StatusCode::OK);
    t.event_where("control", |e| {
        e["message"].as_str().is_some_and(|m| m.starts_with("setpoint ramp on the inner loop to 1040.4 ended at"))
    })
    .await;
    let (s, v) = t.put("/api/v1/loops/inner/setpoint", json!({"value": 1050.0, "ramp_per_min": 2.0})).await;
    assert_error(s, &v, StatusCode::CONFLICT, "mode");
    assert_eq!(t.put("/api/v1/loops/inner/mode", json!({"mode": "AUTO"})).await.0, StatusCode::OK);
    t.event_where("operator", |e| {
        e["action"] == "inner.setpoint" && e["new"] == "1060.4 (ramp at 4/min)" && e["result"] == "ok"
    })
    .await;
    // The thick sheet follows the setpoint.
    t.wait_line(300.0).await;
    let st = t.status().await;
    let (pv, sp) = (st["loops"]["inner"]["pv"].as_f64().unwrap(), st["loops"]["inner"]["sp"].as_f64().unwrap());
    assert!((pv - sp).abs() < 0.01 * sp, "thick sheet {pv} against {sp}");
    t.stop().await;
}

async fn put_grade(t: &TestApp, name: &str, body: Value) -> (StatusCode, Value) {
    t.call(&t.token, reqwest::Method::PUT, &format!("/api/v1/grades/{name}"), Some(body)).await
}

async fn apply_grade(t: &TestApp, token: &str, name: &str, body: Value) -> (StatusCode, Value) {
    t.call(token, reqwest::Method::POST, &format!("/api/v1/grades/{name}/apply"), Some(body)).await
}

/// Product grades: an engineer keeps the list (validated against the loops' limits, audited
/// old → new), an operator applies one (both loops' setpoints in one step or neither, along a
/// ramp where the loop is in AUTO), the status shows it while the setpoints are its own, and it
/// survives a restart.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn grades_are_kept_applied_whole_shown_while_in_force_and_survive_a_restart() {
    use reqwest::Method as M;
    let dir = temp_dir("grades");
    let t = spawn_app_with(test_config(&dir, 1000.0), dir.clone()).await;
    let otto = t.add_user("otto", "operator").await;
    let vera = t.add_user("vera", "viewer").await;
    assert_eq!(t.get("/api/v1/grades").await, json!([]));
    // Saved by an engineer; the thick sheet defaults to the nominal stretch (1040.4 / 85).
    let (s, v) =
        put_grade(&t, "PET%2075", json!({"thin_um": 75.0, "ramp_per_min": 0.02, "description": "capacitor"})).await;
    assert_eq!(s, StatusCode::CREATED, "{v}");
    assert_eq!(
        (v["name"].as_str(), v["thick_um"].as_f64(), v["updated_by"].as_str()),
        (Some("PET 75"), Some(918.0), Some("admin"))
    );
    let (s, v) = put_grade(&t, "PET%2075", json!({"thin_um": 75.0, "thick_um": 925.0, "ramp_per_min": 0.02})).await;
    assert_eq!(s, StatusCode::OK, "replaced: {v}");
    assert_eq!(put_grade(&t, "PET-85", json!({"thin_um": 85.0, "thick_um": 1040.4})).await.0, StatusCode::CREATED);
    // Refused, naming the field, changing nothing.
    for (name, body, field) in [
        ("PET-75", json!({"thin_um": 200.0}), "thin_um"),
        ("PET-75", json!({"thin_um": 75.0, "thick_um": 5000.0}), "thick_um"),
        // Inside the inner loop's setpoint limits [800, 1300], outside the outer loop's output
        // limits [850, 1250]: the closed cascade could not make it (68 × 12.24 = 832.3).
        ("PET-75", json!({"thin_um": 75.0, "thick_um": 820.0}), "thick_um"),
        // Outside the outer loop's setpoint limits [70, 102], the thin films the cascade can make.
        ("PET-68", json!({"thin_um": 68.0}), "thin_um"),
        ("PET-105", json!({"thin_um": 105.0}), "thin_um"),
        ("PET-75", json!({"thin_um": 75.0, "ramp_per_min": -1.0}), "ramp_per_min"),
        ("PET-75", json!({"thin_um": 75.0, "description": "x".repeat(201)}), "description"),
        ("PET-75", json!({"thin_um": 75.0, "description": "two\nlines"}), "description"),
        ("PET-75", json!({"thin_um": 75.0, "description": "bell\u{7}"}), "description"),
        ("PET-75", json!({"thin_um": 75.0, "description": "line\u{2028}separator"}), "description"),
        ("PET-75", json!({"thin_um": 75.0, "speed": 3.0}), "speed"),
        ("PET-75", json!({}), "thin_um"),
        ("%20PET", json!({"thin_um": 75.0}), "name"),
        ("PET%3B75", json!({"thin_um": 75.0}), "name"),
        ("PET%20%2075", json!({"thin_um": 75.0}), "name"),
        ("PET.", json!({"thin_um": 75.0}), "name"),
        ("P%C3%89T", json!({"thin_um": 75.0}), "name"),
    ] {
        let (s, v) = put_grade(&t, name, body).await;
        assert_error(s, &v, StatusCode::BAD_REQUEST, field);
    }
    for token in [&otto, &vera] {
        let (s, _) = t.call(token, M::PUT, "/api/v1/grades/PET-90", Some(json!({"thin_um": 90.0}))).await;
        assert_eq!(s, StatusCode::FORBIDDEN);
    }
    let list = t.call(&vera, M::GET, "/api/v1/grades", None).await.1;
    let names: Vec<&str> = list.as_array().unwrap().iter().map(|g| g["name"].as_str().unwrap()).collect();
    assert_eq!(names, ["PET 75", "PET-85"]);
    assert_eq!(list[0]["thick_um"], 925.0);
    t.event_where("operator", |e| {
        e["action"] == "grade.PET 75"
            && e["old"] == "thin 75 µm, thick 918 µm, ramp 0.02/min (\"capacitor\")"
            && e["user"] == "admin"
    })
    .await;
    let sp = |s: &Value, lp: &str| s["loops"][lp]["sp"].as_f64().unwrap();

    // Both loops open: both setpoints at once (in MAN, the ones they will start from).
    t.wait_line(150.0).await;
    assert_eq!(apply_grade(&t, &vera, "PET-85", json!({})).await.0, StatusCode::FORBIDDEN);
    let (s, v) = apply_grade(&t, &otto, "PET%2075", json!({})).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    assert_eq!((sp(&v, "outer"), sp(&v, "inner")), (75.0, 925.0));
    assert_eq!((v["grade"]["name"].as_str(), v["grade"]["by"].as_str()), (Some("PET 75"), Some("otto")));
    assert!(v["loops"]["outer"]["ramp"].is_null() && v["loops"]["inner"]["ramp"].is_null(), "{v}");
    t.event_where("operator", |e| {
        e["action"] == "grade"
            && e["new"]
                == "grade PET 75: thin 75 µm, thick 925 µm, ramp 0.02/min (outer setpoint for AUTO; inner at once)"
    })
    .await;
    // The inner loop in AUTO (outer open): it ramps at the grade's relative rate.
    assert_eq!(t.put("/api/v1/loops/inner/mode", json!({"mode": "AUTO"})).await.0, StatusCode::OK);
    assert_eq!(apply_grade(&t, &otto, "PET-85", json!({})).await.0, StatusCode::OK);
    let (s, v) = apply_grade(&t, &otto, "PET%2075", json!({})).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    assert_eq!(v["loops"]["inner"]["ramp"], json!({"target": 925.0, "rate_per_min": 0.02 * 925.0 / 75.0}), "{v}");
    // Both or neither: a grade whose inner ramp would take more than a day changes nothing,
    // not even the outer setpoint that alone would have been fine.
    assert_eq!(
        put_grade(&t, "SLOW", json!({"thin_um": 80.0, "thick_um": 1250.0, "ramp_per_min": 0.005})).await.0,
        StatusCode::CREATED
    );
    let (s, v) = apply_grade(&t, &otto, "SLOW", json!({})).await;
    assert_error(s, &v, StatusCode::BAD_REQUEST, "ramp_per_min");
    let st = t.status().await;
    assert_eq!(sp(&st, "outer"), 75.0, "the outer setpoint moved without the inner one");
    assert_eq!(st["loops"]["inner"]["ramp"]["target"], 925.0);
    assert_eq!(st["grade"]["name"], "PET 75");
    t.event_where("operator", |e| {
        e["action"] == "grade" && e["result"].as_str().unwrap_or("").starts_with("rejected") && e["user"] == "otto"
    })
    .await;
    // What was confirmed is what is applied: a grade saved again since is refused.
    let seen = json!({"confirmed": {"thin_um": 85.0, "thick_um": 1040.0}});
    let (s, v) = apply_grade(&t, &otto, "PET-85", seen).await;
    assert_error(s, &v, StatusCode::CONFLICT, "confirmed.thick_um");
    let seen = json!({"confirmed": {"thin_um": 85.0, "thick_um": 1040.4, "ramp_per_min": 0.5}});
    let (s, v) = apply_grade(&t, &otto, "PET-85", seen).await;
    assert_error(s, &v, StatusCode::CONFLICT, "confirmed.ramp_per_min");
    // ... and what it does depends on the modes: confirmed with others than now, refused.
    let seen = json!({"confirmed": {"thin_um": 85.0, "thick_um": 1040.4, "modes": {"outer": "MAN", "inner": "MAN"}}});
    let (s, v) = apply_grade(&t, &otto, "PET-85", seen).await;
    assert_error(s, &v, StatusCode::CONFLICT, "confirmed.modes");
    // Modes no loops could be in, or a key that is not one, are bad input, not a change.
    for (modes, field) in [
        (json!({"outer": "CAS", "inner": "MAN"}), "confirmed.modes.outer"),
        (json!({"outer": "AUTO", "inner": "AUTO"}), "confirmed.modes.outer"),
        (json!({"outer": "AUTO", "inner": "CAS", "outr": "MAN"}), "confirmed.modes.outr"),
    ] {
        let seen = json!({"confirmed": {"thin_um": 85.0, "thick_um": 1040.4, "modes": modes}});
        let (s, v) = apply_grade(&t, &t.token, "PET-85", seen).await;
        assert_error(s, &v, StatusCode::BAD_REQUEST, field);
    }
    assert!(
        v["error"]["message"].as_str().unwrap().contains("(outer MAN, inner MAN then, outer MAN, inner AUTO now)"),
        "{v}"
    );
    assert_eq!(t.status().await["grade"]["name"], "PET 75", "a refused grade changes nothing");

    // The cascade closed and the grade applied: the outer loop ramps, the inner follows in CAS.
    let seen = json!({"confirmed": {
        "thin_um": 85.0, "thick_um": 1040.4, "ramp_per_min": null, "modes": {"outer": "MAN", "inner": "AUTO"}
    }});
    assert_eq!(apply_grade(&t, &otto, "PET-85", seen).await.0, StatusCode::OK);
    for (lp, mode) in [("inner", "CAS"), ("outer", "AUTO")] {
        let (s, v) = t.put(&format!("/api/v1/loops/{lp}/mode"), json!({"mode": mode})).await;
        assert_eq!(s, StatusCode::OK, "{lp} {mode}: {v}");
    }
    assert_eq!(t.status().await["grade"]["name"], "PET-85", "closing the cascade keeps the grade");
    // The outer loop's output limits narrowed since PET 75 was saved: the cascade could not make
    // its thick sheet (925 µm), so applying it is refused and changes nothing.
    assert_eq!(t.put("/api/v1/loops/outer/tuning", json!({"out_min": 930.0})).await.0, StatusCode::OK);
    let (s, v) = apply_grade(&t, &otto, "PET%2075", json!({})).await;
    assert_error(s, &v, StatusCode::BAD_REQUEST, "thick_um");
    let st = t.status().await;
    assert_eq!((st["grade"]["name"].as_str(), sp(&st, "outer")), (Some("PET-85"), 85.0), "a refused grade changed it");
    assert_eq!(t.put("/api/v1/loops/outer/tuning", json!({"out_min": 850.0})).await.0, StatusCode::OK);
    let (s, v) = apply_grade(&t, &otto, "PET%2075", json!({})).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    assert_eq!(v["loops"]["outer"]["ramp"], json!({"target": 75.0, "rate_per_min": 0.02}), "{v}");
    assert!(v["loops"]["inner"]["ramp"].is_null());
    // 10 µm at 0.02 µm/min: 500 min of line time (30 s here); under way after 0.3 µm.
    t.status_until("the grade ramp under way", LONG_WAIT, |s| sp(s, "outer") < 84.7).await;
    // It survives a restart, the ramp too.
    let dir = t.stop().await;
    let t = spawn_app_with(test_config(&dir, 1000.0), dir.clone()).await;
    let st = t.status_until("the modes back", LONG_WAIT, |s| s["loops"]["outer"]["mode"] == "AUTO").await;
    assert_eq!(st["grade"]["name"], "PET 75");
    assert_eq!(st["loops"]["outer"]["ramp"]["target"], 75.0, "{}", st["loops"]["outer"]);
    // Opening the cascade ends the ramp half-way: the grade is no longer in force, and an event
    // says where the setpoints are.
    assert_eq!(t.put("/api/v1/loops/outer/mode", json!({"mode": "MAN"})).await.0, StatusCode::OK);
    assert!(t.status().await["grade"].is_null());
    let ended = t
        .event_where("grade", |e| {
            e["message"].as_str().is_some_and(|m| m.starts_with("grade PET 75 no longer in force: thin setpoint "))
        })
        .await;
    let msg = ended["message"].as_str().unwrap();
    let at: f64 =
        msg["grade PET 75 no longer in force: thin setpoint ".len()..].split(',').next().unwrap().parse().unwrap();
    assert!(at > 75.0 && at < 84.7, "ended half-way: {msg}");
    assert!(msg.ends_with("(the outer loop left it)"), "{msg}");
    // A setpoint set by hand ends it too, and the audit says so.
    let otto = t.login("otto", "otto-password-1").await;
    assert_eq!(apply_grade(&t, &otto, "PET-85", json!({})).await.0, StatusCode::OK);
    // (The grade's own setpoint, set again, is still the grade's.)
    assert_eq!(t.put("/api/v1/loops/outer/setpoint", json!({"value": 85.0})).await.0, StatusCode::OK);
    assert_eq!(t.status().await["grade"]["name"], "PET-85", "its own setpoint ended the grade");
    assert_eq!(t.put("/api/v1/loops/outer/setpoint", json!({"value": 84.0})).await.0, StatusCode::OK);
    assert!(t.status().await["grade"].is_null());
    t.event_where("operator", |e| {
        e["action"] == "outer.setpoint" && e["new"] == "84 (grade PET-85 no longer in force)"
    })
    .await;
    // An experiment keeps the grade (it moves the setpoint around the grade's own), and no grade
    // is applied while it runs: the refusal changes nothing.
    assert_eq!(t.put("/api/v1/loops/outer/mode", json!({"mode": "AUTO"})).await.0, StatusCode::OK);
    assert_eq!(apply_grade(&t, &otto, "PET-85", json!({})).await.0, StatusCode::OK);
    let exc = json!({"amplitude_pct": 0.5, "duration_s": 3600.0});
    let (s, v) = t.call(&t.token, M::POST, "/api/v1/loops/outer/excitation", Some(exc)).await;
    assert_eq!(s, StatusCode::CREATED, "{v}");
    let (s, v) = apply_grade(&t, &otto, "PET%2075", json!({})).await;
    assert_error(s, &v, StatusCode::CONFLICT, "name");
    let st = t.status().await;
    assert_eq!(st["grade"]["name"], "PET-85");
    assert_eq!(st["excitation"]["base_sp"], 85.0);
    assert!(st["loops"]["outer"]["ramp"].is_null(), "{}", st["loops"]["outer"]);
    assert_eq!(t.call(&t.token, M::DELETE, "/api/v1/loops/outer/excitation", None).await.0, StatusCode::OK);
    assert_eq!(t.status().await["grade"]["name"], "PET-85");
    let (s, v) = apply_grade(&t, &otto, "PET-90", json!({})).await;
    assert_error(s, &v, StatusCode::NOT_FOUND, "name");
    // Deleted by an engineer; the operator cannot.
    assert_eq!(t.call(&otto, M::DELETE, "/api/v1/grades/PET-85", None).await.0, StatusCode::FORBIDDEN);
    assert_eq!(t.call(&t.token, M::DELETE, "/api/v1/grades/PET-85", None).await.0, StatusCode::NO_CONTENT);
    let (s, v) = t.call(&t.token, M::DELETE, "/api/v1/grades/PET-85", None).await;
    assert_error(s, &v, StatusCode::NOT_FOUND, "name");
    assert_eq!(t.get("/api/v1/grades").await.as_array().unwrap().len(), 2);
    t.stop().await;
}

/// A shed ends an experiment in the tick of the shed, and its setpoint goes back to the base:
/// the excited value is never handed to the operator who takes over in MAN.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_drive_trip_during_an_experiment_ends_it_with_the_setpoint_back_at_its_base() {
    use reqwest::Method as M;
    let t = spawn_app(1000.0).await;
    t.wait_line(60.0).await;
    assert_eq!(t.put("/api/v1/loops/inner/mode", json!({"mode": "AUTO"})).await.0, StatusCode::OK);
    let (s, v) = t.put("/api/v1/loops/inner/identification", json!({"enabled": true, "reset": true})).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    let base = t.status().await["loops"]["inner"]["sp"].as_f64().unwrap();
    let body = json!({"amplitude_pct": 1.0, "duration_s": 3600.0});
    let (s, v) = t.call(&t.token, M::POST, "/api/v1/loops/inner/excitation", Some(body)).await;
    assert_eq!(s, StatusCode::CREATED, "{v}");
    t.status_until("the setpoint excited", LONG_WAIT, |s| {
        s["loops"]["inner"]["sp"].as_f64().is_some_and(|sp| (sp - base).abs() > 1.0)
    })
    .await;
    let (s, v) = t.put("/api/v1/sim/disturbances", json!({"drive": {"kind": "trip"}})).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    let st = t.status_until("the experiment ended", LONG_WAIT, |s| s["excitation"].is_null()).await;
    assert_eq!(st["loops"]["inner"]["mode"], "MAN", "{}", st["loops"]["inner"]);
    assert_eq!(st["loops"]["inner"]["sp"].as_f64(), Some(base), "the excited setpoint was handed on");
    t.event_where("control", |e| {
        e["message"].as_str().is_some_and(|m| {
            m.starts_with("excitation on the inner loop ended: the loop went to MAN")
                && m.ends_with(&format!("setpoint back to {base}"))
        })
    })
    .await;
    t.stop().await;
}

/// With the outer loop in MAN over an inner loop in CAS the outer output is the inner loop's
/// setpoint: set by hand or by a grade, it steps that setpoint, and the inner loop's benchmark
/// window starts again, as for a setpoint of its own.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_inner_benchmark_starts_again_when_the_outer_output_steps_its_setpoint() {
    let t = spawn_app(1000.0).await;
    assert_eq!(put_grade(&t, "PET-80", json!({"thin_um": 80.0, "thick_um": 980.0})).await.0, StatusCode::CREATED);
    t.wait_line(30.0).await;
    for mode in ["AUTO", "CAS"] {
        assert_eq!(t.put("/api/v1/loops/inner/mode", json!({"mode": mode})).await.0, StatusCode::OK);
    }
    let collected = |s: &Value| s["loops"]["inner"]["performance"]["collected"].as_u64().unwrap();
    let before = t.status_until("inner samples collected", LONG_WAIT, |s| collected(s) >= 5).await;
    let (s, v) = t.put("/api/v1/loops/outer/output", json!({"value": 1250.0})).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    // (The answer is the outer loop's: the window holds at most the ticks since, not the ones
    // before as well.)
    let after = t.status().await;
    let ticks = after["tick"].as_u64().unwrap() - before["tick"].as_u64().unwrap();
    assert!(collected(&after) <= ticks, "{} after {ticks} ticks", after["loops"]["inner"]["performance"]);
    // ... and while the output moves there (30 µm per outer sample: some 56 inner samples) it
    // starts again at every sample: the setpoint change is not regulation.
    let mut seen_moving = 0;
    loop {
        let s = t.status().await;
        let o = &s["loops"]["outer"];
        if o["out"] == o["manual_target"] {
            break;
        }
        seen_moving += 1;
        assert!(collected(&s) <= 1, "{} while the output moves: {o}", s["loops"]["inner"]["performance"]);
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    assert!(seen_moving > 0, "never seen moving");
    t.status_until("inner samples collected", LONG_WAIT, |s| collected(s) >= 5).await;
    let (s, v) = apply_grade(&t, &t.token, "PET-80", json!({})).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    assert_eq!(collected(&v), 0, "{}", v["loops"]["inner"]["performance"]);
    t.stop().await;
}

/// A site whose outer setpoint limits are wider than its output limits allow (the shipped ones
/// are not): a grade without a thick sheet, whose thin film × the nominal stretch the cascade
/// cannot make, is refused naming `thick_um` and saying the value was not given.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_grade_whose_nominal_thick_sheet_the_cascade_cannot_make_is_refused() {
    let dir = temp_dir("api");
    let mut cfg = test_config(&dir, 1.0);
    (cfg.cascade.outer.sp_min, cfg.cascade.outer.sp_max) = (60.0, 110.0);
    let t = spawn_app_with(cfg, dir).await;
    for thin in [68.0, 105.0] {
        let (s, v) = put_grade(&t, "WIDE", json!({"thin_um": thin})).await;
        assert_error(s, &v, StatusCode::BAD_REQUEST, "thick_um");
        let m = v["error"]["message"].as_str().unwrap();
        assert!(m.contains("(thin × nominal stretch; not given) is outside the outer loop's output limits"), "{m}");
    }
    assert_eq!(put_grade(&t, "WIDE", json!({"thin_um": 68.0, "thick_um": 850.0})).await.0, StatusCode::CREATED);
}

/// With the outer loop in MAN over an inner loop in CAS, the thick-sheet setpoint is the outer
/// loop's output: a grade applied then takes it to the grade's thick sheet (it would otherwise go
/// on making the old product while showing the new one), and that output set by hand ends it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_grade_applied_over_an_open_outer_loop_in_cas_moves_the_thick_sheet() {
    let t = spawn_app(1000.0).await;
    assert_eq!(put_grade(&t, "PET-75", json!({"thin_um": 75.0, "thick_um": 925.0})).await.0, StatusCode::CREATED);
    t.wait_line(150.0).await;
    for mode in ["AUTO", "CAS"] {
        let (s, v) = t.put("/api/v1/loops/inner/mode", json!({"mode": mode})).await;
        assert_eq!(s, StatusCode::OK, "inner {mode}: {v}");
    }
    // A thick sheet the inner loop could take but not the outer output (850 … 1250): refused at
    // the save; one the output limits, narrowed since, no longer allow: refused at the apply,
    // naming the grade's field and saying which limit.
    let (s, v) = put_grade(&t, "THICK-820", json!({"thin_um": 70.0, "thick_um": 820.0})).await;
    assert_error(s, &v, StatusCode::BAD_REQUEST, "thick_um");
    assert_eq!(put_grade(&t, "THICK-900", json!({"thin_um": 73.0, "thick_um": 900.0})).await.0, StatusCode::CREATED);
    assert_eq!(t.put("/api/v1/loops/outer/tuning", json!({"out_min": 950.0})).await.0, StatusCode::OK);
    let (s, v) = apply_grade(&t, &t.token, "THICK-900", json!({})).await;
    assert_error(s, &v, StatusCode::BAD_REQUEST, "thick_um");
    assert!(
        v["error"]["message"]
            .as_str()
            .unwrap()
            .contains("thick sheet 900 is outside the outer loop's output limits in force [950, 1250]"),
        "{v}"
    );
    let st = t.status().await;
    assert!(st["grade"].is_null() && st["loops"]["outer"]["sp"] != 73.0, "refused: nothing changed");
    assert_eq!(t.put("/api/v1/loops/outer/tuning", json!({"out_min": 850.0})).await.0, StatusCode::OK);
    let (s, v) = apply_grade(&t, &t.token, "PET-75", json!({})).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    assert_eq!(v["loops"]["outer"]["sp"], 75.0);
    t.event_where("operator", |e| {
        e["action"] == "grade"
            && e["new"].as_str().is_some_and(|n| {
                n.ends_with(
                    "(outer setpoint for AUTO; inner follows the outer output (CAS), set to the grade's thick sheet)",
                )
            })
    })
    .await;
    // The outer output, and so the inner loop's working setpoint, goes to 925 at its rate limit.
    let st = t
        .status_until("the thick-sheet setpoint at the grade's", LONG_WAIT, |s| {
            s["loops"]["inner"]["working_sp"].as_f64().is_some_and(|w| (w - 925.0).abs() < 1e-9)
        })
        .await;
    assert_eq!((st["grade"]["name"].as_str(), st["loops"]["inner"]["mode"].as_str()), (Some("PET-75"), Some("CAS")));
    // Applied again: the audit's "before" is the thick sheet the inner loop follows (CAS), not
    // its local setpoint left where the cascade closed.
    assert_eq!(apply_grade(&t, &t.token, "PET-75", json!({})).await.0, StatusCode::OK);
    t.event_where("operator", |e| e["action"] == "grade" && e["old"] == "grade PET-75 (thin 75, thick 925)").await;
    // The output set by hand to the grade's own thick sheet leaves the grade in force (as a
    // setpoint set to the grade's does); another value ends it, and the audit says so.
    assert_eq!(t.put("/api/v1/loops/outer/output", json!({"value": 925.0})).await.0, StatusCode::OK);
    t.event_where("operator", |e| e["action"] == "outer.output" && e["new"] == "925").await;
    assert_eq!(t.status().await["grade"]["name"], "PET-75");
    assert_eq!(t.put("/api/v1/loops/outer/output", json!({"value": 1000.0})).await.0, StatusCode::OK);
    assert!(t.status().await["grade"].is_null());
    t.event_where("operator", |e| {
        e["action"] == "outer.output" && e["new"] == "1000 (grade PET-75 no longer in force)"
    })
    .await;
    t.event_where("grade", |e| {
        e["message"]
            .as_str()
            .is_some_and(|m| m.contains("the outer output (the thick-sheet setpoint) set by hand to 1000"))
    })
    .await;
    t.stop().await;
}

/// Closing the cascade under an outer loop in MAN while the grade's inner ramp is half-way
/// hands the half-way thick sheet to the outer output: not the grade's, so the grade ends.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn closing_the_cascade_on_a_grade_ramp_half_way_ends_the_grade() {
    let t = spawn_app(1000.0).await;
    let grade = json!({"thin_um": 75.0, "thick_um": 925.0, "ramp_per_min": 0.2});
    assert_eq!(put_grade(&t, "PET-75", grade).await.0, StatusCode::CREATED);
    t.wait_line(150.0).await;
    assert_eq!(t.put("/api/v1/loops/inner/mode", json!({"mode": "AUTO"})).await.0, StatusCode::OK);
    let (s, v) = apply_grade(&t, &t.token, "PET-75", json!({})).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    t.status_until("the inner ramp under way", LONG_WAIT, |s| s["loops"]["inner"]["sp"].as_f64().unwrap() < 1035.0)
        .await;
    assert_eq!(t.status().await["grade"]["name"], "PET-75");
    let (s, v) = t.put("/api/v1/loops/inner/mode", json!({"mode": "CAS"})).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    let st = t.status().await;
    assert!(st["grade"].is_null(), "still in force at {}", st["loops"]["outer"]["manual_target"]);
    let handed = st["loops"]["outer"]["manual_target"].as_f64().unwrap();
    assert!(handed > 925.0 && handed < 1035.0, "{handed}");
    t.event_where("grade", |e| {
        e["message"].as_str().is_some_and(|m| m.contains("the cascade closed with the thick-sheet setpoint at"))
    })
    .await;
    t.event_where("operator", |e| {
        e["action"] == "inner.mode"
            && e["new"].as_str().is_some_and(|n| n.ends_with("(grade PET-75 no longer in force)"))
    })
    .await;
    t.stop().await;
}

/// A mode change that ends an experiment is tried with the base setpoint back first: refused
/// then (closing the cascade on a base outside the outer output limits), it leaves the
/// experiment running and says nothing of a change that did not happen; accepted then (the
/// excited setpoint outside, the base inside), it is made.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_mode_change_refused_at_the_base_setpoint_leaves_the_experiment_running() {
    // 100×: the PRBS holds its level 600 line-s, 6 s of the test, so the requests below meet the
    // level the experiment started at.
    let t = spawn_app(100.0).await;
    t.wait_line(60.0).await;
    assert_eq!(t.put("/api/v1/loops/inner/mode", json!({"mode": "AUTO"})).await.0, StatusCode::OK);
    let body = json!({"amplitude_pct": 1.0, "duration_s": 3600.0, "min_hold_s": 600.0});
    let (s, x) = t.call(&t.token, reqwest::Method::POST, "/api/v1/loops/inner/excitation", Some(body)).await;
    assert_eq!(s, StatusCode::CREATED, "{x}");
    // Outer output limits that take the excited setpoint but not the base.
    let limits = if x["level"] == 1.0 { json!({"out_min": 1045.0}) } else { json!({"out_max": 1035.0}) };
    let (s, v) = t.put("/api/v1/loops/outer/tuning", limits).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    // The status says what the request answers: CAS refused, with why.
    let cas = |st: &Value| {
        let inner = &st["loops"]["inner"];
        let permitted = inner["permitted_modes"].as_array().unwrap().contains(&json!("CAS"));
        let refused = inner["refused_modes"].as_array().unwrap().iter().any(|r| r["mode"] == "CAS");
        assert_ne!(permitted, refused, "{inner}");
        permitted
    };
    assert!(!cas(&t.status().await), "CAS shown as permitted, but a request is refused");
    let (s, v) = t.put("/api/v1/loops/inner/mode", json!({"mode": "CAS"})).await;
    assert_error(s, &v, StatusCode::CONFLICT, "mode");
    let st = t.status().await;
    assert_eq!(st["loops"]["inner"]["mode"], "AUTO");
    assert_eq!(st["excitation"]["started_ms"], x["started_ms"], "the experiment was ended: {}", st["excitation"]);
    let ev = t.get("/api/v1/events?kind=control&limit=10000").await;
    let ended = ev
        .as_array()
        .unwrap()
        .iter()
        .any(|e| e["message"].as_str().unwrap_or("").contains("excitation on the inner loop ended"));
    assert!(!ended, "{ev:#}");
    assert_eq!(t.status().await["excitation"]["level"], x["level"], "the level switched: the test saw another state");
    // The other way round: the setpoint excited outside the outer limits, the base inside. The
    // change is tried at the base, and made: the experiment ends and the cascade closes.
    let outside = if x["level"] == 1.0 {
        json!({"out_min": 850.0, "out_max": 1045.0})
    } else {
        json!({"out_min": 1035.0, "out_max": 1250.0})
    };
    let (s, v) = t.put("/api/v1/loops/outer/tuning", outside).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    assert_eq!(t.status().await["excitation"]["level"], x["level"], "the level switched: the test saw another state");
    assert!(cas(&t.status().await), "CAS shown as refused, but a request is accepted");
    let (s, v) = t.put("/api/v1/loops/inner/mode", json!({"mode": "CAS"})).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    let st = t.status().await;
    assert!(st["excitation"].is_null() && st["loops"]["inner"]["mode"] == "CAS", "{}", st["excitation"]);
    t.stop().await;
}

/// Output limits narrowed below a loop's manual target clamp the target (said in the audit and
/// shown in the status); widening them again moves nothing by itself.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn narrowed_output_limits_clamp_the_manual_target_and_widening_does_not_bring_it_back() {
    let t = spawn_app(1000.0).await;
    t.wait_line(150.0).await;
    assert_eq!(t.put("/api/v1/loops/inner/output", json!({"value": 38.0})).await.0, StatusCode::OK);
    assert_eq!(t.status().await["loops"]["inner"]["manual_target"], 38.0);
    t.status_until("the drum at 38 m/min", LONG_WAIT, |s| {
        (s["loops"]["inner"]["out"].as_f64().unwrap() - 38.0).abs() < 1e-9
    })
    .await;
    let (s, v) = t.put("/api/v1/loops/inner/tuning", json!({"out_max": 35.0})).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    assert_eq!(t.status().await["loops"]["inner"]["manual_target"], 35.0);
    t.event_where("operator", |e| {
        e["action"] == "inner.tuning"
            && e["new"].as_str().is_some_and(|n| n.ends_with("; manual output target 38 clamped to 35"))
    })
    .await;
    let (s, v) = t.put("/api/v1/loops/inner/tuning", json!({"out_max": 40.0})).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    let t0 = t.status().await["t_ms"].as_i64().unwrap();
    let st = t.status_until("150 s of line time", LONG_WAIT, |s| s["t_ms"].as_i64().unwrap() > t0 + 150_000).await;
    assert_eq!(st["loops"]["inner"]["manual_target"], 35.0);
    assert_eq!(st["loops"]["inner"]["out"], 35.0, "the drum went back to the old target by itself");
    // In AUTO there is no manual target.
    assert_eq!(t.put("/api/v1/loops/inner/mode", json!({"mode": "AUTO"})).await.0, StatusCode::OK);
    assert!(t.status().await["loops"]["inner"]["manual_target"].is_null());
    t.stop().await;
}

/// The report splits its period by the grade in force: each stretch with its own KPIs, the
/// grade of before the period counted from the period's start, none where no grade ran.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_report_gives_each_grade_run_of_the_period_its_own_kpis() {
    let t = spawn_app(1000.0).await;
    for (name, thin) in [("A-85", 85.0), ("B-86", 86.0)] {
        let (s, v) = put_grade(&t, name, json!({"thin_um": thin})).await;
        assert_eq!(s, StatusCode::CREATED, "{v}");
    }
    t.wait_line(60.0).await;
    let (s, v) = apply_grade(&t, &t.token, "A-85", json!({})).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    let a_at = v["t_ms"].as_i64().unwrap();
    t.wait_line(600.0).await;
    let (s, v) = apply_grade(&t, &t.token, "B-86", json!({})).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    let b_at = v["t_ms"].as_i64().unwrap();
    t.wait_line(600.0).await;
    // By hand: B ends, with a `grade` event saying how.
    assert_eq!(t.put("/api/v1/loops/outer/setpoint", json!({"value": 85.5})).await.0, StatusCode::OK);
    let ended = t.event_where("grade", |e| e["action"] == "ended" && e["old"] == "B-86").await;
    assert_eq!(ended["message"], "grade B-86 no longer in force: the outer setpoint set by hand to 85.5");
    let started = t.event_where("grade", |e| e["action"] == "in_force" && e["new"] == "A-85").await;
    let replaced = t.event_where("grade", |e| e["action"] == "ended" && e["old"] == "A-85").await;
    assert_eq!(
        (replaced["t_ms"].as_i64(), replaced["message"].as_str()),
        (Some(b_at + 1), Some("grade A-85 no longer in force: replaced by grade B-86"))
    );
    assert_eq!(ended["user"], "admin", "ended by hand: by whom");
    // A command's grade change is stamped just after its tick's sample (which still had the grade
    // before).
    assert_eq!((started["t_ms"].as_i64(), started["user"].as_str()), (Some(a_at + 1), Some("admin")));
    let end_at = ended["t_ms"].as_i64().unwrap();
    t.wait_line(300.0).await;
    // The report waits for the historian; a period from before A to after B.
    let q = |from: i64, to: i64| {
        format!(
            "/api/v1/report?from={}&to={}",
            urlencode(&filmline::api::rfc3339(from)),
            urlencode(&filmline::api::rfc3339(to))
        )
    };
    let to = end_at + 240_000;
    let mut r = Value::Null;
    for _ in 0..200 {
        r = t.get(&q(a_at - 30_000, to)).await;
        if r["last_sample"].as_str().is_some_and(|l| filmline::api::parse_rfc3339("t", l).unwrap() >= to - 15_000) {
            break;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let last = filmline::api::parse_rfc3339("t", r["last_sample"].as_str().unwrap()).unwrap();
    assert!(last >= to - 15_000, "the historian did not catch up: {}", r["last_sample"]);
    let runs = r["grades"].as_array().unwrap();
    let got: Vec<(&str, &str, &str)> = runs
        .iter()
        .map(|g| (g["name"].as_str().unwrap(), g["from"].as_str().unwrap(), g["to"].as_str().unwrap()))
        .collect();
    let iso = filmline::api::rfc3339;
    let (a, b) = (iso(a_at + 1), iso(b_at + 1));
    assert_eq!(got, [("A-85", a.as_str(), b.as_str()), ("B-86", b.as_str(), iso(end_at).as_str())]);
    for g in runs {
        // At least the 10 min waited; one 15-s sample per tick in it (ticks a stall skipped
        // have none).
        let (n, minutes) = (g["samples"].as_f64().unwrap(), g["hours"].as_f64().unwrap() * 60.0);
        assert!(minutes >= 10.0 && n >= 1.0 && n <= minutes * 4.0 + 1.0, "{g}");
        // The time logged: the samples' 15-s periods, at most the run's line time and a period.
        let logged = g["logged_hours"].as_f64().unwrap();
        assert!((logged - n * 15.0 / 3600.0).abs() < 1e-12 && logged * 60.0 <= minutes + 0.25, "{g}");
        assert!(g["thin"]["samples"].as_u64().unwrap() > 0, "{g}");
    }
    // A period starting inside A counts A from the period's start.
    let r = t.get(&q(a_at + 120_000, b_at)).await;
    assert_eq!(r["grades"][0]["from"], iso(a_at + 120_000));
    assert_eq!(r["grades"].as_array().unwrap().len(), 1);
    t.stop().await;
}

/// A refused model of any size is audited with its text cut, as any request's: one big body does
/// not become a row of its size.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_refused_huge_model_is_audited_cut() {
    let t = spawn_app(100.0).await;
    let mut a = vec![1.0];
    a.extend(std::iter::repeat_n(0.123_456_789, 5000));
    let (s, v) = t.put("/api/v1/loops/inner/model", json!({"a": a, "b": [-0.4]})).await;
    assert_error(s, &v, StatusCode::BAD_REQUEST, "a");
    let e = t.event_where("operator", |e| e["action"] == "inner.model" && e["result"] != "ok").await;
    let (new, message) = (e["new"].as_str().unwrap(), e["message"].as_str().unwrap());
    assert!(new.chars().count() <= 1001 && new.ends_with('…'), "{} characters", new.len());
    assert!(message.len() < 4000, "a message of {} bytes", message.len());
    t.stop().await;
}

/// A drive reset before the control task has taken in any status of the drive (its first tick,
/// on a CAN line the first scan, still to come) is refused: the drive may be running and ready,
/// and the Enable edge would drop it out.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_drive_reset_before_the_drive_is_heard_is_refused() {
    // The first tick 15 s after the start.
    let t = spawn_app(1.0).await;
    let (s, v) = t.call(&t.token, reqwest::Method::POST, "/api/v1/line/drive-reset", None).await;
    assert_error(s, &v, StatusCode::CONFLICT, "drive");
    assert!(v["error"]["message"].as_str().unwrap().contains("no status of the drive"), "{v}");
    assert_eq!(t.status().await["tick"], json!(0), "a tick came meanwhile: the case does not test it");
    t.stop().await;
}

/// The report of "now" (its default `to`) has a grade applied since the last tick: the change is
/// stamped just after the tick's time, which is still "now" until the next tick.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_default_report_has_a_grade_applied_since_the_last_tick() {
    // A tick every 7.5 s: the apply and the report's polls fit between two.
    let t = spawn_app(2.0).await;
    assert_eq!(put_grade(&t, "A-85", json!({"thin_um": 85.0})).await.0, StatusCode::CREATED);
    let t0 = t.status().await["t_ms"].as_i64().unwrap();
    while t.status().await["t_ms"].as_i64().unwrap() == t0 {
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    let (s, v) = apply_grade(&t, &t.token, "A-85", json!({})).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    let at = v["t_ms"].as_i64().unwrap();
    let mut runs = Value::Null;
    for _ in 0..50 {
        runs = t.get("/api/v1/report").await["grades"].clone();
        if runs.as_array().is_some_and(|r| r.last().is_some_and(|g| g["name"] == "A-85")) {
            break;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    assert_eq!(t.status().await["t_ms"].as_i64(), Some(at), "a tick came meanwhile: the case does not test it");
    assert_eq!(runs.as_array().and_then(|r| r.last()).map(|g| g["name"].clone()), Some(json!("A-85")), "{runs}");
    t.stop().await;
}

/// A grade the history has in force but the restarted task has not (its saved state was
/// unreadable) ends at the restart, so no report stretches it on.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_grade_lost_with_an_unreadable_saved_state_ends_at_the_restart() {
    use sqlx::Connection;
    let dir = temp_dir("grade-lost");
    let t = spawn_app_with(test_config(&dir, 1000.0), dir.clone()).await;
    assert_eq!(put_grade(&t, "A-85", json!({"thin_um": 85.0})).await.0, StatusCode::CREATED);
    t.wait_line(60.0).await;
    assert_eq!(apply_grade(&t, &t.token, "A-85", json!({})).await.0, StatusCode::OK);
    t.wait_line(60.0).await;
    let dir = t.stop().await;
    let db_path = dir.join("filmline.db");
    let mut c = sqlx::SqliteConnection::connect_with(&sqlx::sqlite::SqliteConnectOptions::new().filename(&db_path))
        .await
        .unwrap();
    sqlx::query("UPDATE control_state SET json = '{not json'").execute(&mut c).await.unwrap();
    c.close().await.unwrap();
    let t = spawn_app_with(test_config(&dir, 1000.0), dir.clone()).await;
    assert!(t.status().await["grade"].is_null());
    let ended = t.event_where("grade", |e| e["action"] == "ended" && e["old"] == "A-85").await;
    assert_eq!(ended["message"], "grade A-85 no longer in force: the saved control state was unreadable at start-up");
    t.wait_line(120.0).await;
    let to = t.status().await["t_ms"].as_i64().unwrap();
    let r = t.get(&format!("/api/v1/report?to={}", urlencode(&filmline::api::rfc3339(to)))).await;
    let runs = r["grades"].as_array().unwrap();
    assert_eq!(runs.len(), 1, "{runs:?}");
    assert_eq!(runs[0]["to"], filmline::api::rfc3339(ended["t_ms"].as_i64().unwrap()));
    // Started again with a state that has it (a restart as usual): nothing to add.
    let dir = t.stop().await;
    let t = spawn_app_with(test_config(&dir, 1000.0), dir.clone()).await;
    t.wait_line(30.0).await;
    let ev = t.get("/api/v1/events?kind=grade&limit=100").await;
    assert_eq!(ev.as_array().unwrap().len(), 2, "one in_force, one ended: {ev:#}");
    t.stop().await;
}

/// The deviation alarms' allowance after an experiment (while the loop settles back) is part of
/// the saved state: a restart in that window does not forget it. While the experiment runs, the
/// state saved already holds it, to its planned end and the settling after: a crash
/// mid-experiment comes back at the base setpoint with the loop still excited, unalarmed.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_alarm_allowance_after_an_experiment_is_saved_with_the_state() {
    use reqwest::Method as M;
    use sqlx::Connection;
    let dir = temp_dir("settling");
    // Slow enough that the stop comes well inside the 345-s settling (17 s here).
    let t = spawn_app_with(test_config(&dir, 20.0), dir.clone()).await;
    t.wait_line(30.0).await;
    assert_eq!(t.put("/api/v1/loops/inner/mode", json!({"mode": "AUTO"})).await.0, StatusCode::OK);
    let exc = json!({"amplitude_pct": 1.5, "duration_s": 1800.0});
    assert_eq!(t.call(&t.token, M::POST, "/api/v1/loops/inner/excitation", Some(exc)).await.0, StatusCode::CREATED);
    let ends = t.status().await["excitation"]["ends_ms"].as_i64().unwrap();
    t.wait_line(30.0).await;
    // The state saved with the excitation, once the writer has stored it.
    let t0 = std::time::Instant::now();
    let running = loop {
        let opts = sqlx::sqlite::SqliteConnectOptions::new().filename(dir.join("filmline.db")).read_only(true);
        let mut c = sqlx::SqliteConnection::connect_with(&opts).await.unwrap();
        let json: String = sqlx::query_scalar("SELECT json FROM control_state").fetch_one(&mut c).await.unwrap();
        c.close().await.unwrap();
        let v = serde_json::from_str::<Value>(&json).unwrap();
        if v["settling"][0] == 1.5 || t0.elapsed() > LONG_WAIT {
            break v;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    };
    assert_eq!(running["settling"][0], 1.5, "saved while it runs: {}", running["settling"]);
    let until = running["settling"][1].as_i64().unwrap();
    // The inner loop's delay + N2 samples, then the thin film's way to gauge 2: the outer loop's
    // delay and one outer sample.
    let settle = (3 + 4) * 15_000 + (1 + 1) * 120_000;
    assert!(until >= ends + settle && until <= ends + settle + 15_000, "{until} vs the planned end {ends}");
    assert_eq!(t.call(&t.token, M::DELETE, "/api/v1/loops/inner/excitation", None).await.0, StatusCode::OK);
    let stopped = t.status().await["t_ms"].as_i64().unwrap();
    let dir = t.stop().await;
    let mut c = sqlx::SqliteConnection::connect_with(
        &sqlx::sqlite::SqliteConnectOptions::new().filename(dir.join("filmline.db")),
    )
    .await
    .unwrap();
    let json: String = sqlx::query_scalar("SELECT json FROM control_state").fetch_one(&mut c).await.unwrap();
    c.close().await.unwrap();
    let state: Value = serde_json::from_str(&json).unwrap();
    // Amplitude 1.5 %, until the film has settled after the stop.
    assert_eq!(state["settling"][0], 1.5, "{}", state["settling"]);
    let until = state["settling"][1].as_i64().unwrap();
    assert!(until > stopped + settle - 15_000 && until <= stopped + settle + 15_000, "{until} vs {stopped}");
    // A crash mid-experiment: the restart finds the state saved while it ran. Nothing excites
    // the loop after it, so the allowance lasts the settling from the restart, not to the
    // experiment's planned end half an hour on.
    let mut c = sqlx::SqliteConnection::connect_with(
        &sqlx::sqlite::SqliteConnectOptions::new().filename(dir.join("filmline.db")),
    )
    .await
    .unwrap();
    sqlx::query("UPDATE control_state SET json = ?1").bind(running.to_string()).execute(&mut c).await.unwrap();
    c.close().await.unwrap();
    let t = spawn_app_with(test_config(&dir, 20.0), dir.clone()).await;
    let restarted = t.status().await["t_ms"].as_i64().unwrap();
    let dir = t.stop().await;
    let mut c = sqlx::SqliteConnection::connect_with(
        &sqlx::sqlite::SqliteConnectOptions::new().filename(dir.join("filmline.db")),
    )
    .await
    .unwrap();
    let json: String = sqlx::query_scalar("SELECT json FROM control_state").fetch_one(&mut c).await.unwrap();
    c.close().await.unwrap();
    let after: Value = serde_json::from_str(&json).unwrap();
    let until = after["settling"][1].as_i64().unwrap();
    assert!(until > restarted && until < ends, "{until}: restarted {restarted}, the experiment's planned end {ends}");
}

/// An account whose name an older rule allowed (`_svc`: no letter or digit first) can still be
/// replaced (a new password, another role); a new name must begin with a letter or digit.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_account_keeps_a_name_an_older_rule_allowed() {
    use reqwest::Method as M;
    let dir = temp_dir("old-name");
    let t = spawn_app_with(test_config(&dir, 100.0), dir.clone()).await;
    let dir = t.stop().await;
    let db = filmline::history::Db::open(&dir.join("filmline.db")).await.unwrap();
    assert!(filmline::history::queries::put_user(&db, "_svc", "viewer", "not-a-hash", 1).await.unwrap());
    db.close().await;
    let t = spawn_app_with(test_config(&dir, 100.0), dir.clone()).await;
    let body = |name: &str| json!({"name": name, "role": "operator", "password": "svc-password-12"});
    let (s, v) = t.call(&t.token, M::POST, "/api/v1/users", Some(body("_svc"))).await;
    assert!(s.is_success(), "{s} {v}");
    let svc = t.login("_svc", "svc-password-12").await;
    assert_eq!(t.call(&svc, M::GET, "/api/v1/auth/me", None).await.1["role"], "operator");
    let (s, v) = t.call(&t.token, M::POST, "/api/v1/users", Some(body("_svc2"))).await;
    assert_error(s, &v, StatusCode::BAD_REQUEST, "name");
    t.stop().await;
}

/// A saved estimate that cannot be restored (here its covariance spoilt) is dropped at the
/// restart and said in the event log. The model in use is still the saved one (only the
/// identifier starts again from it), so the loop still counts as identified.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_saved_estimate_that_cannot_be_restored_is_said() {
    use sqlx::Connection;
    let dir = temp_dir("bad-estimate");
    let t = spawn_app_with(test_config(&dir, 1000.0), dir.clone()).await;
    t.wait_line(30.0).await;
    let dir = t.stop().await;
    let opts = sqlx::sqlite::SqliteConnectOptions::new().filename(dir.join("filmline.db"));
    let mut c = sqlx::SqliteConnection::connect_with(&opts).await.unwrap();
    let json: String = sqlx::query_scalar("SELECT json FROM control_state").fetch_one(&mut c).await.unwrap();
    let mut state: Value = serde_json::from_str(&json).unwrap();
    state["inner"]["p"][0] = json!(0.0);
    state["identified_ms"] = json!([null, 1_000]);
    sqlx::query("UPDATE control_state SET json = ?1").bind(state.to_string()).execute(&mut c).await.unwrap();
    c.close().await.unwrap();
    let t = spawn_app_with(test_config(&dir, 1000.0), dir.clone()).await;
    let e = t
        .event_where("system", |e| {
            e["message"].as_str().is_some_and(|m| m.starts_with("inner identifier's saved estimate not restored"))
        })
        .await;
    assert!(e["message"].as_str().unwrap().contains("covariance: must be positive definite"), "{e}");
    let st = t.status().await;
    assert_eq!(st["commissioning"]["inner_identified"], json!(true), "{}", st["commissioning"]);
    t.stop().await;
}

/// A loop in MAN whose setpoint follows the measurement (`sp_tracks_pv`) would drop a grade's
/// setpoint at the next tick: the apply is refused up front, saying why, and changes nothing.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_grade_is_refused_while_a_loop_in_man_tracks_its_measurement() {
    let dir = temp_dir("grade-tracks");
    let mut cfg = test_config(&dir, 1000.0);
    cfg.cascade.outer.sp_tracks_pv = true;
    let t = spawn_app_with(cfg, dir).await;
    assert_eq!(put_grade(&t, "A-80", json!({"thin_um": 80.0})).await.0, StatusCode::CREATED);
    t.wait_line(60.0).await;
    let (s, v) = apply_grade(&t, &t.token, "A-80", json!({})).await;
    assert_error(s, &v, StatusCode::CONFLICT, "name");
    assert!(v["error"]["message"].as_str().unwrap().starts_with("the outer loop is in MAN with sp_tracks_pv"), "{v}");
    // (The outer setpoint itself moves with the measurement here, so it cannot be compared.)
    let st = t.status().await;
    assert!(st["grade"].is_null());
    assert!(st["loops"]["outer"]["sp"].as_f64().unwrap() > 84.0, "not the grade's 80: {}", st["loops"]["outer"]);
    // A setpoint by hand likewise: refused, not accepted and then lost.
    let (s, v) = t.put("/api/v1/loops/outer/setpoint", json!({"value": 80.0})).await;
    assert_error(s, &v, StatusCode::CONFLICT, "mode");
    assert!(v["error"]["message"].as_str().unwrap().contains("sp_tracks_pv"), "{v}");
    t.event_where("operator", |e| e["action"] == "outer.setpoint" && e["result"] != "ok").await;
    t.stop().await;
}

/// One server per database: a second start on a file in use fails naming `server.db`, the first
/// goes on serving, and the file is free again once the first server has stopped.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_second_server_on_the_same_database_is_refused_until_the_first_stops() {
    let dir = temp_dir("db-in-use");
    let cfg = test_config(&dir, 100.0);
    let t = spawn_app_with(cfg.clone(), dir.clone()).await;
    let e = Application::build_with(cfg.clone(), Some(ADMIN_PW.into())).await.expect_err("a second server started");
    let text = e.to_string();
    assert!(text.starts_with(&format!("server.db {}: in use by another filmline server", cfg.server.db)), "{text}");
    // Under another name too: a symbolic link to the file.
    let alias = temp_dir("db-in-use-link").join("alias.db");
    std::os::unix::fs::symlink(dir.join("filmline.db"), &alias).unwrap();
    let mut aliased = cfg.clone();
    aliased.server.db = alias.to_string_lossy().into_owned();
    let e = Application::build_with(aliased, Some(ADMIN_PW.into())).await.expect_err("started under an alias");
    assert!(e.to_string().contains("in use by another filmline server"), "{e}");
    t.wait_line(60.0).await; // the first still runs
    t.stop().await;
    // A link made before its target exists (SQLite creates the target): the server on the link
    // and one on the target's own name share the lock.
    let fresh = temp_dir("db-in-use-dangling");
    let dangling = fresh.join("link.db");
    std::os::unix::fs::symlink(fresh.join("real.db"), &dangling).unwrap();
    let mut on_link = test_config(&fresh, 100.0);
    on_link.server.db = dangling.to_string_lossy().into_owned();
    let first = spawn_app_with(on_link, fresh.clone()).await;
    let mut on_target = test_config(&fresh, 100.0);
    on_target.server.db = fresh.join("real.db").to_string_lossy().into_owned();
    let e = Application::build_with(on_target, Some(ADMIN_PW.into())).await.expect_err("two servers on one file");
    assert!(e.to_string().contains("in use by another filmline server"), "{e}");
    first.stop().await;
    let t2 = spawn_app_with(cfg, dir).await;
    t2.wait_line(30.0).await;
    t2.stop().await;
}

/// A control task that dies does not leave the server serving a frozen snapshot: the server
/// stops by itself, says which task ended, and the report is not clean (so `filmline serve`
/// exits non-zero and a supervisor restarts it). The line is the caller's (`build_with_line`),
/// whose kind the status reports.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_control_task_that_dies_stops_the_server_saying_so() {
    let dir = temp_dir("task-dies");
    let cfg = test_config(&dir, 100.0);
    let line = TestLine { kind: "test", ticks_left: Some(20), ..TestLine::new(&cfg) };
    let app = Application::build_with_line(cfg, Some(ADMIN_PW.into()), Box::new(line)).await.unwrap();
    let base = format!("http://{}", app.addr());
    let client = reqwest::Client::new();
    let token = crate::cli::login(&client, &base, "admin", ADMIN_PW).await;
    let status: Value =
        client.get(format!("{base}/api/v1/status")).bearer_auth(&token).send().await.unwrap().json().await.unwrap();
    assert_eq!(status["line"]["kind"], "test", "{status}");
    let report = tokio::time::timeout(Duration::from_secs(60), app.run_until_signal())
        .await
        .expect("the server went on after its control task died");
    assert_eq!(report.unexpected, Some("the control task"), "{report}");
    assert!(report.failed.contains(&"control task"), "{report}");
    assert!(!report.clean());
}

/// A drum speed an operator chose in MAN that the configuration no longer admits (its limit
/// narrowed since) is not restored, and the start-up notes say so: the target is the drive's
/// speed then, not a silent mix of the two (control task alone, paused time).
#[tokio::test(start_paused = true)]
async fn a_saved_manual_drum_speed_outside_new_limits_is_said_not_restored() {
    use filmline::control::modes::LoopId;
    use filmline::runtime::task::{Request, build_cascade};
    let TaskAlone { rt, mut hist_rx, _stop, _join, .. } = spawn_task_alone(1_000_000);
    let mut snap = rt.snapshot.clone();
    snap.changed().await.unwrap();
    rt.request("test", Request::Output(LoopId::Inner, 38.0)).await.unwrap();
    tokio::time::sleep(Duration::from_secs(15)).await;
    snap.changed().await.unwrap();
    let state = last_saved_state(&mut hist_rx);
    assert!(state.inner_man_chosen && state.inner.man_target == 38.0, "the chosen speed saved");
    let mut cfg = Config::shipped().unwrap();
    // As saved, it is restored, with nothing to say.
    let mut notes = Vec::new();
    let c = build_cascade(&cfg, Some(&state), 30.0, &mut notes).unwrap();
    assert!(notes.is_empty(), "{notes:?}");
    assert!(c.manual_target_chosen());
    assert_eq!(c.manual_target(LoopId::Inner), 38.0);
    cfg.cascade.inner.out_max = 35.0;
    let c = build_cascade(&cfg, Some(&state), 30.0, &mut notes).unwrap();
    assert!(!c.manual_target_chosen(), "taken from the drive");
    assert!(notes.iter().any(|n| n.starts_with("inner manual target saved as 38 not restored")), "{notes:?}");
}

/// While a restart's modes wait for a measurement (here gauge 2, off the sheet, for the outer
/// loop in AUTO), a loop whose setpoint tracks the measurement in MAN follows it meanwhile, but
/// the state saved keeps the setpoint saved before (here the thick sheet the cascade was closed
/// at), not the measurement (control task alone, paused time).
#[tokio::test(start_paused = true)]
async fn a_tracking_loops_saved_setpoint_is_kept_while_the_resume_waits() {
    use filmline::control::modes::{Mode, ModeState};
    let TaskAlone { rt, mut hist_rx, _stop, _join, .. } = spawn_task_alone(1_000_000);
    let mut snap = rt.snapshot.clone();
    inner_auto_once_permitted(&rt, &mut snap).await;
    let mut state = last_saved_state(&mut hist_rx);
    // As saved with the cascade closed, the outer loop in AUTO, at a thick-sheet setpoint the
    // sheet is not at.
    state.modes = ModeState { outer: Mode::Auto, inner: Mode::Cas };
    state.inner.sp = 1000.0;
    let mut cfg = Config::shipped().unwrap();
    cfg.cascade.inner.sp_tracks_pv = true;
    let mut line = filmline::plant::sim::SimLine::new(cfg.sim.clone()).unwrap();
    let mut d = line.disturbances().clone();
    d.thin_gauge = filmline::plant::disturbance::GaugeFault::OffSheet;
    line.set_disturbances(d).unwrap();
    let TaskAlone { rt: _rt, mut hist_rx, _stop: _stop2, _join: _join2, .. } =
        spawn_task_with(cfg, Box::new(line), Some(&state), 1_000_000);
    let mut snap = _rt.snapshot.clone();
    // Two outer samples' worth of ticks: the state is saved meanwhile.
    for _ in 0..20 {
        tokio::time::sleep(Duration::from_secs(15)).await;
        snap.changed().await.unwrap();
    }
    let now = snap.borrow().inner.clone();
    assert_eq!(now.mode, Mode::Man, "still waiting for gauge 2");
    assert!((now.sp - 1000.0).abs() > 10.0, "the setpoint tracks the measurement meanwhile: {}", now.sp);
    let saved = last_saved_state(&mut hist_rx);
    assert_eq!(saved.modes, state.modes, "the modes still to be resumed");
    assert_eq!(saved.inner.sp, 1000.0, "the setpoint to be put back");
}

/// A simulated line whose drive reports itself not ready, without a fault, for its first
/// `starting_s` of line time: a drive starting up, waiting for its first command.
struct StartingDrive {
    sim: filmline::plant::sim::SimLine,
    starting_s: f64,
    t_s: f64,
}

impl filmline::plant::Line for StartingDrive {
    fn advance(&mut self, dt_s: f64, out: &mut Vec<filmline::plant::LineEvent>) {
        use filmline::plant::LineEvent;
        let from = out.len();
        filmline::plant::Line::advance(&mut self.sim, dt_s, out);
        self.t_s += dt_s;
        if self.t_s < self.starting_s {
            for e in &mut out[from..] {
                if let LineEvent::Drive { ready, .. } = e {
                    *ready = false;
                }
            }
        }
    }
    fn command(&mut self, cmd: filmline::plant::LineCommand) {
        filmline::plant::Line::command(&mut self.sim, cmd);
    }
    fn kind(&self) -> &'static str {
        "sim"
    }
}

/// A grade in force over a restart whose resume waits for a drive starting up: the inner loop,
/// in MAN meanwhile with its setpoint tracking the measurement, is judged by the setpoint it
/// will get back, so the grade is not ended before the modes are back (control task alone,
/// paused time).
#[tokio::test(start_paused = true)]
async fn a_grade_survives_a_resume_that_waits_for_the_drive_with_a_tracking_inner_loop() {
    use filmline::control::modes::{Mode, ModeState};
    use filmline::history::Record;
    use filmline::runtime::task::AppliedGrade;
    let TaskAlone { rt, mut hist_rx, _stop, _join, .. } = spawn_task_alone(1_000_000);
    let mut snap = rt.snapshot.clone();
    inner_auto_once_permitted(&rt, &mut snap).await;
    let mut state = last_saved_state(&mut hist_rx);
    // Saved with the cascade open, the inner loop in AUTO at a grade's thick sheet the sheet is
    // not at.
    state.modes = ModeState { outer: Mode::Man, inner: Mode::Auto };
    state.inner.sp = 1000.0;
    let thin = state.outer.sp;
    state.grade = Some(AppliedGrade {
        name: "g".into(),
        thin_um: thin,
        thick_um: 1000.0,
        ramp_per_min: None,
        applied_ms: 0,
        by: "test".into(),
    });
    let mut cfg = Config::shipped().unwrap();
    cfg.cascade.inner.sp_tracks_pv = true;
    let sim = filmline::plant::sim::SimLine::new(cfg.sim.clone()).unwrap();
    let line = StartingDrive { sim, starting_s: 50.0, t_s: 0.0 };
    let TaskAlone { rt: rt2, mut hist_rx, _stop: _stop2, _join: _join2, .. } =
        spawn_task_with(cfg, Box::new(line), Some(&state), 1_000_000);
    let mut snap = rt2.snapshot.clone();
    let mut tracked = false;
    for _ in 0..8 {
        tokio::time::sleep(Duration::from_secs(15)).await;
        snap.changed().await.unwrap();
        let s = snap.borrow().clone();
        tracked |= s.inner.mode == Mode::Man && (s.inner.sp - 1000.0).abs() > 10.0;
    }
    assert!(tracked, "the inner setpoint tracked the measurement while the resume waited");
    let s = snap.borrow().clone();
    assert_eq!((s.inner.mode, s.inner.sp), (Mode::Auto, 1000.0), "resumed at the grade's thick sheet");
    assert!(s.grade.is_some(), "the grade ended while the resume waited");
    while let Ok(r) = hist_rx.try_recv() {
        if let Record::Event(e) = r {
            assert!(e.kind != "grade" || !e.message.contains("no longer in force"), "{e:?}");
        }
    }
}
