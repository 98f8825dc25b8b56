//! Configuration: `config/default.toml`, compiled into the binary so `filmline` runs from any
//! directory, optionally replaced by a file and overridden by scenario tables. Unknown keys and
//! impossible values are rejected with the key's path.

use crate::control::ControlError;
use crate::control::cascade::{Cascade, CascadeConfig};
use crate::control::single::{SingleLoop, SingleLoopConfig};
use crate::plant::sim::SimConfig;
use crate::runtime::measurement::ScanChecks;
use serde::{Deserialize, Serialize};

/// The default configuration file, as shipped.
pub const DEFAULT_TOML: &str = include_str!("../config/default.toml");

/// Scan acceptance of both gauges.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GaugeChecks {
    /// Gauge 1.
    pub thick: ScanChecks,
    /// Gauge 2.
    pub thin: ScanChecks,
}

/// `[server]`: the HMI server.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ServerConfig {
    /// Listen address.
    pub bind: String,
    /// SQLite file.
    pub db: String,
    /// `sim` or `can`.
    pub line: String,
    /// Bus URL for the CAN line: `socketcand://HOST:PORT/BUS` or `socketcan:IFACE`.
    pub can: String,
    /// Drive status timeout (ms).
    pub can_drive_timeout_ms: u64,
    /// Gauge heartbeat timeout (ms).
    pub can_heartbeat_timeout_ms: u64,
    /// The drum's measured speed (what `DriveStatus` reports) within this of the command counts
    /// as following it; further off, the drive is at a limit of its own (m/min).
    #[serde(default = "default_speed_band")]
    pub can_speed_band_m_per_min: f64,
    /// Line time per real time.
    pub speedup: f64,
    /// Directory to serve the dashboard from; empty: the copy compiled into the binary.
    pub static_dir: String,
    /// Unauthenticated reads of status, loops and alarms (a kiosk).
    pub allow_anonymous_status: bool,
    /// Host names (beyond IP addresses and `localhost`) requests may name in their `Host`
    /// header: any other is refused, so a page whose own name an attacker re-points at this
    /// server (DNS rebinding) cannot read or drive it from a browser inside the plant.
    #[serde(default)]
    pub allowed_hosts: Vec<String>,
    /// Session lifetime (h).
    pub session_hours: f64,
    /// Failed logins per user name, client address and minute before 429 (ten times as many
    /// from all addresses).
    pub login_failures_per_minute: u32,
    /// Largest request body (bytes).
    pub body_limit_bytes: usize,
    /// Kernel send buffer of each connection (bytes; `0`: the kernel's autotuning). Bounds the
    /// memory a client that stopped reading holds, and how long it takes to notice it.
    pub socket_send_buffer_bytes: u32,
    /// How long a stopping server lets open connections finish before it closes them (s): a
    /// client that sent half a request, or a link gone half-open, must not hold the
    /// control task's last save and the historian's drain for ever. Optional (5 s).
    #[serde(default = "default_drain_s")]
    pub shutdown_drain_s: f64,
    /// WebSocket clients connected at once, a quarter of them (at least one) per user; one more
    /// is refused (503) until one closes. Each holds a broadcast receiver and may be sent a
    /// whole snapshot at any time. Optional (64).
    #[serde(default = "default_ws_max_clients")]
    pub ws_max_clients: u32,
    /// HTTP connections open at once (a WebSocket is one while it lasts); one more is answered
    /// 503 and closed. Optional (512).
    #[serde(default = "default_max_connections")]
    pub max_connections: u32,
    /// Of those, from one client address (an IPv6 client by its /64). Optional (64).
    #[serde(default = "default_max_connections_per_client")]
    pub max_connections_per_client: u32,
    /// A request's head (the first on a connection, each next one on a kept-alive connection)
    /// must arrive within this, or the connection is closed (s). It is also how long an idle
    /// kept-alive connection stays open: the default is longer than common client pools keep one
    /// (90 s), so such a client closes it first and never sends a request into the server's
    /// close. Optional (120 s).
    #[serde(default = "default_header_read_timeout_s")]
    pub header_read_timeout_s: f64,
}

fn default_max_connections() -> u32 {
    512
}

fn default_max_connections_per_client() -> u32 {
    64
}

fn default_header_read_timeout_s() -> f64 {
    120.0
}

fn default_drain_s() -> f64 {
    5.0
}

fn default_ws_max_clients() -> u32 {
    64
}

/// `[history]`: the historian.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HistoryConfig {
    /// Records held while the database is unavailable.
    pub buffer_records: usize,
    /// Raw-sample retention (days).
    pub retention_raw_days: f64,
    /// One-minute rollup retention (days).
    pub retention_1m_days: f64,
    /// How long a stopping server keeps retrying an unavailable database before it gives up on
    /// the history it still holds, counted as lost (s). Optional (10 s): a configuration file
    /// written before the key existed still loads.
    #[serde(default = "default_stop_grace_s")]
    pub stop_grace_s: f64,
}

fn default_speed_band() -> f64 {
    crate::plant::can_line::DEFAULT_SPEED_BAND_M_PER_MIN
}

fn default_stop_grace_s() -> f64 {
    10.0
}

/// Everything configurable.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// The server.
    pub server: ServerConfig,
    /// The historian.
    pub history: HistoryConfig,
    /// Simulated line.
    pub sim: SimConfig,
    /// Scan acceptance.
    pub gauges: GaugeChecks,
    /// The cascade.
    pub cascade: CascadeConfig,
    /// The single-loop baseline.
    pub single: SingleLoopConfig,
}

/// A configuration error, naming the key (`cascade.inner.out_max`).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{key}: {message}")]
pub struct ConfigError {
    /// Dotted path of the key (empty when the file does not parse at all).
    pub key: String,
    /// What is wrong.
    pub message: String,
}

impl ConfigError {
    pub(crate) fn new(key: impl Into<String>, message: impl Into<String>) -> Self {
        Self { key: key.into(), message: message.into() }
    }
}

impl Config {
    /// The shipped defaults.
    pub fn shipped() -> Result<Self, ConfigError> {
        Self::from_table(parse_table(DEFAULT_TOML)?)
    }

    /// A configuration from TOML text (a complete file).
    pub fn from_toml(text: &str) -> Result<Self, ConfigError> {
        Self::from_table(parse_table(text)?)
    }

    /// A configuration from a parsed table, validated.
    pub fn from_table(table: toml::Table) -> Result<Self, ConfigError> {
        let cfg: Config = toml::Value::Table(table).try_into().map_err(|e: toml::de::Error| de_error(&e))?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Cast drum → gauge 1 along the sheet (m), for the inner loop's operating range:
    /// `cascade.drum_to_gauge1_m`, else the simulated line's `sim.gauge1_m`; `None` on a CAN
    /// line without the key.
    pub fn drum_to_gauge1_m(&self) -> Option<f64> {
        self.cascade.drum_to_gauge1_m.or((self.server.line == "sim").then_some(self.sim.gauge1_m))
    }

    /// Checks every section by building what it configures.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let sv = &self.server;
        if sv.bind.parse::<std::net::SocketAddr>().is_err() {
            return Err(ConfigError::new(
                "server.bind",
                format!("`{}` is not an address such as 127.0.0.1:8080", sv.bind),
            ));
        }
        if sv.db.trim().is_empty() {
            return Err(ConfigError::new("server.db", "must name a file"));
        }
        if sv.line != "sim" && sv.line != "can" {
            return Err(ConfigError::new("server.line", "must be \"sim\" or \"can\""));
        }
        if sv.line == "can" && sv.can.strip_prefix("socketcan:").is_none_or(|i| i.is_empty()) {
            crate::can::bus::parse_url(&sv.can).map_err(|e| ConfigError::new("server.can", e.to_string()))?;
        }
        // On a CAN line, at least a few of the message's periods (DriveStatus every 50 ms, gauge
        // heartbeats every 500 ms): shorter, normal jitter would be taken for a node gone
        // silent. (Another line does not use them: only the old sanity range holds there, so a
        // simulated line's file that loaded before still loads.)
        let can = sv.line == "can";
        // The drum speeds a DriveCmd carries: an output limit outside them would be clamped on
        // the wire to a speed nobody asked for (below 0: a standstill).
        let speed_max = crate::can::codec::speed_setpoint_max_m_per_min();
        let inner = &self.cascade.inner;
        for (key, v) in [("out_min", inner.out_min), ("out_max", inner.out_max)] {
            if can && !(0.0..=speed_max).contains(&v) {
                return Err(ConfigError::new(
                    format!("cascade.inner.{key}"),
                    format!("must be within [0, {speed_max}] m/min on a CAN line (DriveCmd's speed setpoint)"),
                ));
            }
        }
        let (drive_min, heartbeat_min) = if can { (150, 1_000) } else { (50, 50) };
        if !(drive_min..=60_000).contains(&sv.can_drive_timeout_ms) {
            return Err(ConfigError::new(
                "server.can_drive_timeout_ms",
                format!("must be within [{drive_min}, 60000] (DriveStatus comes every 50 ms)"),
            ));
        }
        if !(heartbeat_min..=60_000).contains(&sv.can_heartbeat_timeout_ms) {
            return Err(ConfigError::new(
                "server.can_heartbeat_timeout_ms",
                format!("must be within [{heartbeat_min}, 60000] (gauge heartbeats come every 500 ms)"),
            ));
        }
        if !(sv.can_speed_band_m_per_min > 0.0 && sv.can_speed_band_m_per_min <= 10.0) {
            return Err(ConfigError::new("server.can_speed_band_m_per_min", "must be within (0, 10]"));
        }
        if !(sv.speedup >= 0.01 && sv.speedup <= 10_000.0) {
            return Err(ConfigError::new("server.speedup", "must be within [0.01, 10000]"));
        }
        if !(sv.session_hours > 0.0 && sv.session_hours <= 24.0 * 30.0) {
            return Err(ConfigError::new("server.session_hours", "must be within (0, 720]"));
        }
        if sv.login_failures_per_minute == 0 {
            return Err(ConfigError::new("server.login_failures_per_minute", "must be ≥ 1"));
        }
        if !(1024..=16 << 20).contains(&sv.body_limit_bytes) {
            return Err(ConfigError::new("server.body_limit_bytes", "must be within [1024, 16777216]"));
        }
        if sv.socket_send_buffer_bytes != 0 && !(4096..=16 << 20).contains(&sv.socket_send_buffer_bytes) {
            return Err(ConfigError::new(
                "server.socket_send_buffer_bytes",
                "must be 0 (kernel autotuning) or within [4096, 16777216]",
            ));
        }
        let h = &self.history;
        if !(1000..=10_000_000).contains(&h.buffer_records) {
            return Err(ConfigError::new("history.buffer_records", "must be within [1000, 10000000]"));
        }
        if !(sv.shutdown_drain_s > 0.0 && sv.shutdown_drain_s <= 300.0) {
            return Err(ConfigError::new("server.shutdown_drain_s", "must be within (0, 300]"));
        }
        if let Some(bad) = sv.allowed_hosts.iter().find(|h| {
            h.is_empty() || h.len() > 253 || !h.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '.')
        }) {
            return Err(ConfigError::new(
                "server.allowed_hosts",
                format!("`{bad}` is not a host name (letters, digits, '-' and '.'; no port)"),
            ));
        }
        if !(1..=10_000).contains(&sv.ws_max_clients) {
            return Err(ConfigError::new("server.ws_max_clients", "must be within [1, 10000]"));
        }
        if !(1..=65_536).contains(&sv.max_connections) {
            return Err(ConfigError::new("server.max_connections", "must be within [1, 65536]"));
        }
        if !(1..=sv.max_connections).contains(&sv.max_connections_per_client) {
            return Err(ConfigError::new(
                "server.max_connections_per_client",
                format!("must be within [1, server.max_connections = {}]", sv.max_connections),
            ));
        }
        if !(sv.header_read_timeout_s >= 1.0 && sv.header_read_timeout_s <= 3600.0) {
            return Err(ConfigError::new("server.header_read_timeout_s", "must be within [1, 3600]"));
        }
        // (`inf`: kept for ever.)
        if !(h.retention_raw_days > 0.0) {
            return Err(ConfigError::new("history.retention_raw_days", "must be > 0"));
        }
        if !(h.retention_1m_days >= h.retention_raw_days) {
            return Err(ConfigError::new(
                "history.retention_1m_days",
                "the 1-min rollups must be kept at least as long as the raw samples",
            ));
        }
        if !(h.stop_grace_s >= 0.0 && h.stop_grace_s <= 600.0) {
            return Err(ConfigError::new("history.stop_grace_s", "must be within [0, 600]"));
        }
        // On a measured-speed read-back the command is the speed read back plus this sample's
        // move, so the gap to a stuck drive is one move at most: a band of a whole move or more
        // would never see one.
        let rate = self.cascade.inner.out_rate_max;
        if sv.line == "can" && sv.can_speed_band_m_per_min >= rate {
            return Err(ConfigError::new(
                "server.can_speed_band_m_per_min",
                format!(
                    "must be below cascade.inner.out_rate_max ({rate} m/min, the largest move in a sample), or a drive at a limit of its own would never be seen"
                ),
            ));
        }
        self.sim.validate().map_err(|e| ConfigError::new(format!("sim.{}", e.field), e.message))?;
        for (name, c) in [("thick", self.gauges.thick), ("thin", self.gauges.thin)] {
            c.validate().map_err(|(f, m)| ConfigError::new(format!("gauges.{name}.{f}"), m))?;
        }
        // The simulated line at its starting point is one the gauges can read: a simulator whose
        // sheet falls outside a gauge's plausible range has every scan rejected, and the loops
        // would sit in MAN without a word. (A CAN line uses none of these figures.)
        let sim = &self.sim;
        let thick_um = sim.cast_thickness_um(sim.throughput_kg_per_h, sim.speed_initial_m_per_min);
        let thin_um = thick_um / (sim.md_ratio * sim.td_ratio);
        for (name, h, c) in [("thick", thick_um, self.gauges.thick), ("thin", thin_um, self.gauges.thin)] {
            if sv.line == "sim" && !(c.range_min_um..=c.range_max_um).contains(&h) {
                return Err(ConfigError::new(
                    "sim.speed_initial_m_per_min",
                    format!(
                        "the simulated line starts at {h:.1} µm {name}, outside gauges.{name}'s plausible range [{}, {}] µm (throughput, width, density, speed and stretch ratios do not fit the gauges)",
                        c.range_min_um, c.range_max_um
                    ),
                ));
            }
        }
        Cascade::new(self.cascade.clone(), self.sim.speed_initial_m_per_min)
            .map_err(|e| control_error("cascade", &e, &self.cascade))?;
        for (key, v) in [("sim.noise_thick_um", self.sim.noise_thick_um), ("sim.noise_thin_um", self.sim.noise_thin_um)]
        {
            if !(v > 0.0) {
                return Err(ConfigError::new(
                    key,
                    "must be > 0: a noise-free gauge repeats its scans bit for bit, which the frozen-gauge check rejects",
                ));
            }
        }
        let per_scan = self.cascade.inner_period_s / self.sim.scan_period_s;
        if !(per_scan >= 1.0 && (per_scan - per_scan.round()).abs() < 1e-9) {
            return Err(ConfigError::new(
                "cascade.inner_period_s",
                format!(
                    "must be a whole multiple of the scan period ({} s): the inner loop runs on scans",
                    self.sim.scan_period_s
                ),
            ));
        }
        if (self.single.period_s - self.cascade.inner_period_s).abs() > 1e-9 {
            return Err(ConfigError::new(
                "single.period_s",
                format!(
                    "must equal cascade.inner_period_s ({} s): both run on the same ticks",
                    self.cascade.inner_period_s
                ),
            ));
        }
        if let Some(l) = self.cascade.drum_to_gauge1_m {
            if !(l > 0.0 && l <= 10_000.0) {
                return Err(ConfigError::new("cascade.drum_to_gauge1_m", "must be within (0, 10000] m"));
            }
            if sv.line == "sim" && l != self.sim.gauge1_m {
                return Err(ConfigError::new(
                    "cascade.drum_to_gauge1_m",
                    format!(
                        "must be the simulated line's sim.gauge1_m ({} m), or left out to take it",
                        self.sim.gauge1_m
                    ),
                ));
            }
        }
        for (key, lp) in [("cascade.inner", &self.cascade.inner), ("single.loop", &self.single.lp)] {
            let v = self.sim.speed_initial_m_per_min;
            if !(lp.out_min..=lp.out_max).contains(&v) {
                return Err(ConfigError::new(
                    "sim.speed_initial_m_per_min",
                    format!("must lie within {key}.out_min … out_max ({} … {} m/min)", lp.out_min, lp.out_max),
                ));
            }
        }
        SingleLoop::new(self.single.clone(), self.sim.speed_initial_m_per_min).map_err(|e| match e.field() {
            Some("period_s") => ConfigError::new("single.period_s", message(&e)),
            Some(f) => ConfigError::new(format!("single.loop.{f}"), message(&e)),
            None => ConfigError::new("single.loop", e.to_string()),
        })?;
        Ok(())
    }
}

/// The `FILMLINE_*` variables that are not configuration keys: the first admin's and `user
/// add`'s passwords, and the test suite's switches.
pub const NOT_CONFIG_VARS: [&str; 5] = ["ADMIN_PASSWORD", "USER_PASSWORD", "E2E", "INTEROP", "SOCKETCAN_IFACE"];

/// Applies `FILMLINE_<SECTION>__<KEY>=value` overrides from `vars` (the environment) to a
/// configuration table: `FILMLINE_SERVER__SPEEDUP=60` sets `server.speedup`. A value is read as
/// a TOML literal when it parses as one (numbers, booleans, quoted strings), else as a string.
/// Unknown keys are caught by the validation that follows, naming the key. Answers which keys
/// were set, and by which variable: `("server.speedup", "FILMLINE_SERVER__SPEEDUP")`. An error
/// is named by the variable.
pub fn apply_env(
    table: &mut toml::Table,
    vars: impl IntoIterator<Item = (String, String)>,
) -> Result<Vec<(String, String)>, ConfigError> {
    let mut applied = Vec::new();
    for (name, value) in vars {
        let Some(path) = name.strip_prefix("FILMLINE_") else { continue };
        if !path.contains("__") {
            // FILMLINE_ADMIN_PASSWORD and friends are not configuration keys; any other is a
            // key mistyped (one underscore for two), which would be ignored without a word.
            if NOT_CONFIG_VARS.contains(&path) {
                continue;
            }
            return Err(ConfigError::new(
                name.clone(),
                format!(
                    "not a configuration variable (FILMLINE_<SECTION>__<KEY>, two underscores between, e.g. \
                     FILMLINE_SERVER__SPEEDUP) nor one of FILMLINE_{}",
                    NOT_CONFIG_VARS.join(", FILMLINE_")
                ),
            ));
        }
        let keys: Vec<String> = path.split("__").map(|k| k.to_ascii_lowercase()).collect();
        if keys.iter().any(|k| k.is_empty()) {
            return Err(ConfigError::new(name.clone(), "empty key segment"));
        }
        let parsed = format!("v = {value}")
            .parse::<toml::Table>()
            .ok()
            .and_then(|mut t| t.remove("v"))
            .unwrap_or(toml::Value::String(value.clone()));
        let mut t = &mut *table;
        for k in &keys[..keys.len() - 1] {
            let entry = t.entry(k.clone()).or_insert_with(|| toml::Value::Table(toml::Table::new()));
            t = match entry {
                toml::Value::Table(inner) => inner,
                _ => {
                    return Err(ConfigError::new(
                        name.clone(),
                        format!("`{k}` of {} is not a section", keys.join(".")),
                    ));
                }
            };
        }
        if let Some(last) = keys.last() {
            t.insert(last.clone(), parsed);
        }
        applied.push((keys.join("."), name));
    }
    Ok(applied)
}

/// Parses TOML text into a table; syntax errors carry line and column.
pub fn parse_table(text: &str) -> Result<toml::Table, ConfigError> {
    text.parse::<toml::Table>().map_err(|e| {
        let mut err = de_error(&e);
        if let Some(span) = e.span() {
            let line = text[..span.start.min(text.len())].matches('\n').count() + 1;
            err.message = format!("{} (line {line})", err.message);
        }
        err
    })
}

/// Merges `over` into `base`, table by table (`over` wins on leaves).
pub fn merge(base: &mut toml::Table, over: &toml::Table) {
    for (k, v) in over {
        match (base.get_mut(k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge(b, o),
            _ => {
                base.insert(k.clone(), v.clone());
            }
        }
    }
}

/// A deserialisation error with the dotted path of the key it is about: toml reports the path
/// as a last line "in `a.b`" (the table, for an unknown key, whose name the message carries).
pub fn de_error(e: &toml::de::Error) -> ConfigError {
    let message = e.message().trim().replace('\n', " ");
    let text = e.to_string();
    let mut key = text
        .lines()
        .rev()
        .find_map(|l| l.trim().strip_prefix("in `").and_then(|r| r.strip_suffix('`')))
        .unwrap_or("")
        .to_string();
    if let Some(rest) = message.strip_prefix("unknown field `")
        && let Some(name) = rest.split('`').next()
    {
        key = if key.is_empty() { name.to_string() } else { format!("{key}.{name}") };
    }
    ConfigError::new(key, message)
}

/// `key` under `prefix` (`prefix` alone when `key` is empty).
pub fn join_key(prefix: &str, key: &str) -> String {
    match (prefix.is_empty(), key.is_empty()) {
        (_, true) => prefix.to_string(),
        (true, false) => key.to_string(),
        (false, false) => format!("{prefix}.{key}"),
    }
}

/// Prefixes a control-core field with the loop it belongs to: each loop is checked alone first,
/// then the cascade's cross-checks (their fields come dotted already: `inner.tuning.n2`).
fn control_error(prefix: &str, e: &ControlError, cfg: &CascadeConfig) -> ConfigError {
    for (name, lp, period) in [("inner", &cfg.inner, cfg.inner_period_s), ("outer", &cfg.outer, cfg.outer_period_s)] {
        if let Err(le) = lp.validate(period) {
            return match le.field() {
                Some(f) => ConfigError::new(format!("{prefix}.{name}.{f}"), message(&le)),
                None => ConfigError::new(format!("{prefix}.{name}"), le.to_string()),
            };
        }
    }
    match e.field() {
        Some(f) => ConfigError::new(format!("{prefix}.{f}"), message(e)),
        None => ConfigError::new(prefix, e.to_string()),
    }
}

/// The message of a control error without its field (the caller prefixes the full key).
fn message(e: &ControlError) -> String {
    match e {
        ControlError::Invalid { message, .. } => message.clone(),
        other => other.to_string(),
    }
}
