//! `GET /api/v1/openapi.json` (built from [`super::ROUTES`]) and `GET /metrics` (Prometheus text).

use super::{ApiContext, ROUTES};
use axum::Json;
use axum::extract::State;
use axum::http::header;
use axum::response::{IntoResponse, Response};
use std::fmt::Write;
use std::sync::atomic::Ordering;

/// The OpenAPI 3.1 document: every route, its least role, its parameters.
pub async fn openapi() -> Response {
    let mut paths = serde_json::Map::new();
    for (method, path, role, summary) in ROUTES {
        let params: Vec<serde_json::Value> = path
            .split('/')
            .filter_map(|seg| seg.strip_prefix('{').and_then(|s| s.strip_suffix('}')))
            .map(|name| serde_json::json!({"name": name, "in": "path", "required": true, "schema": {"type": "string"}}))
            .collect();
        let security =
            if *role == "none" { serde_json::json!([]) } else { serde_json::json!([{"bearer": []}, {"cookie": []}]) };
        let op = serde_json::json!({
            "summary": summary,
            "x-role": role,
            "parameters": params,
            "security": security,
            "responses": {
                "200": {"description": "OK"},
                "4XX": {"description": "{\"error\": {\"code\", \"message\", \"field\"}}; nothing changed"}
            }
        });
        let entry = paths.entry(path.to_string()).or_insert_with(|| serde_json::json!({}));
        entry[method.to_lowercase()] = op;
    }
    Json(serde_json::json!({
        "openapi": "3.1.0",
        "info": {"title": "filmline HMI API", "version": env!("CARGO_PKG_VERSION"),
                 "description": "Cascade GPC of film thickness. Units: µm and m/min; times in queries and `time` fields RFC 3339, `*_ms` fields epoch milliseconds of line time."},
        "components": {"securitySchemes": {
            "bearer": {"type": "http", "scheme": "bearer"},
            "cookie": {"type": "apiKey", "in": "cookie", "name": super::auth::COOKIE}
        }},
        "paths": paths
    }))
    .into_response()
}

/// Prometheus text exposition.
pub async fn metrics(State(ctx): State<ApiContext>) -> Response {
    let t = ctx.timing.lock().map(|t| *t).unwrap_or_default();
    let h = &ctx.db.health;
    let now = ctx.runtime.snapshot.borrow().t_ms;
    let lag_s = match h.oldest_buffered_ms.load(Ordering::Relaxed) {
        0 => 0.0,
        oldest => (now - oldest).max(0) as f64 / 1000.0,
    };
    let m = &ctx.metrics;
    let mut x = Exposition::default();
    x.metric("filmline_loop_period_seconds", "gauge", "Nominal real-time control period", t.period_s);
    x.metric("filmline_loop_ticks_total", "counter", "Control ticks run", t.ticks);
    x.metric("filmline_loop_overruns_total", "counter", "Control ticks skipped because the loop was late", t.overruns);
    x.metric(
        "filmline_early_scans_total",
        "counter",
        "Gauge-1 scans sooner than half a period after the last tick (no tick of their own)",
        t.early_scans,
    );
    x.metric(
        "filmline_loop_jitter_seconds",
        "gauge",
        "Last tick's |actual - nominal| interval",
        t.jitter_last_ms / 1000.0,
    );
    x.metric(
        "filmline_loop_jitter_p99_seconds",
        "gauge",
        "99th percentile jitter of the last 1000 ticks",
        t.jitter_p99_ms / 1000.0,
    );
    x.metric("filmline_loop_jitter_max_seconds", "gauge", "Largest jitter seen", t.jitter_max_ms / 1000.0);
    x.metric(
        "filmline_history_queue_depth",
        "gauge",
        "Records waiting in the history writer's buffer",
        h.buffered.load(Ordering::Relaxed),
    );
    x.metric("filmline_history_lag_seconds", "gauge", "Line-time age of the oldest unwritten record", lag_s);
    x.metric("filmline_history_written_total", "counter", "Records written", h.written.load(Ordering::Relaxed));
    x.metric(
        "filmline_history_dropped_total",
        "counter",
        "Records lost (queue full, buffer overflow, duplicate or non-numeric sample, given up at stop)",
        h.dropped.load(Ordering::Relaxed),
    );
    x.metric(
        "filmline_history_failing",
        "gauge",
        "1 while the last write failed",
        u8::from(h.failing.load(Ordering::Relaxed)),
    );
    x.metric("filmline_ws_clients", "gauge", "WebSocket clients connected", m.ws.held());
    x.metric(
        "filmline_ws_dropped_total",
        "counter",
        "WebSocket clients dropped as too slow",
        m.ws_dropped.load(Ordering::Relaxed),
    );
    x.metric(
        "filmline_ws_resyncs_total",
        "counter",
        "WebSocket resynchronisations after lagging",
        m.ws_resyncs.load(Ordering::Relaxed),
    );
    x.metric("filmline_http_connections", "gauge", "HTTP connections open", m.connections.held());
    x.metric(
        "filmline_http_connections_refused_total",
        "counter",
        "Connections over server.max_connections or server.max_connections_per_client (answered 503, or closed)",
        m.connections_refused.load(Ordering::Relaxed),
    );
    x.metric(
        "filmline_http_header_timeouts_total",
        "counter",
        "Connections closed for a request head not whole within server.header_read_timeout_s (idle kept-alive ones included)",
        m.header_timeouts.load(Ordering::Relaxed),
    );
    x.metric(
        "filmline_audit_suppressed_total",
        "counter",
        "Refusals without a session (and failed logins) beyond the audit trail's rate, counted only",
        m.audit_suppressed.load(Ordering::Relaxed),
    );
    let requests =
        ["2xx", "4xx", "5xx"].iter().enumerate().map(|(i, class)| (*class, m.requests[i].load(Ordering::Relaxed)));
    x.labelled("filmline_http_requests_total", "counter", "HTTP requests answered, by status class", "class", requests);
    let snap = ctx.runtime.snapshot.borrow();
    let harris = [("outer", &snap.outer), ("inner", &snap.inner)]
        .into_iter()
        .filter_map(|(name, lp)| lp.performance.benchmark.map(|b| (name, b.harris)));
    x.labelled(
        "filmline_loop_harris_index",
        "gauge",
        "Minimum-variance benchmark of a loop (1 = at the bound; absent while its window fills)",
        "loop",
        harris,
    );
    if let Some(b) = &snap.line.bus {
        let frames = [
            ("rx", b.rx_frames),
            ("tx", b.tx_frames),
            ("bad", b.bad_frames),
            ("crc_error", b.crc_errors),
            ("counter_error", b.counter_errors),
            ("dropped", b.dropped),
        ];
        x.labelled("filmline_can_frames_total", "counter", "CAN frames by direction and outcome", "kind", frames);
        x.metric("filmline_can_timeouts_total", "counter", "Drive status or heartbeat timeouts", b.timeouts);
        x.metric("filmline_can_disconnected", "gauge", "1 while the bus connection is down", u8::from(b.disconnected));
        x.metric("filmline_can_reconnects_total", "counter", "Reconnections after a lost bus connection", b.reconnects);
        x.metric(
            "filmline_can_foreign_drive_commands_total",
            "counter",
            "DriveCmd frames heard that this HMI did not send (another controller on the bus)",
            b.foreign_drive_cmds,
        );
    }
    ([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], x.text).into_response()
}

/// Prometheus text exposition, written metric by metric.
#[derive(Default)]
struct Exposition {
    text: String,
}

impl Exposition {
    fn header(&mut self, name: &str, kind: &str, help: &str) {
        let _ = write!(self.text, "# HELP {name} {help}\n# TYPE {name} {kind}\n");
    }

    /// One unlabelled sample.
    fn metric(&mut self, name: &str, kind: &str, help: &str, value: impl std::fmt::Display) {
        self.header(name, kind, help);
        let _ = writeln!(self.text, "{name} {value}");
    }

    /// One sample per value of `label` (the header even when there is none).
    fn labelled<V: std::fmt::Display>(
        &mut self,
        name: &str,
        kind: &str,
        help: &str,
        label: &str,
        samples: impl IntoIterator<Item = (&'static str, V)>,
    ) {
        self.header(name, kind, help);
        for (key, value) in samples {
            let _ = writeln!(self.text, "{name}{{{label}=\"{key}\"}} {value}");
        }
    }
}
