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
                 "description": "Cascade GPC of film thickness. Units: µm and m/min; times RFC 3339."},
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
    let mut s = String::new();
    let mut metric = |name: &str, kind: &str, help: &str, value: String| {
        let _ = write!(s, "# HELP {name} {help}\n# TYPE {name} {kind}\n{name} {value}\n");
    };
    metric("filmline_loop_period_seconds", "gauge", "Nominal real-time control period", t.period_s.to_string());
    metric("filmline_loop_ticks_total", "counter", "Control ticks run", t.ticks.to_string());
    metric(
        "filmline_loop_overruns_total",
        "counter",
        "Control ticks skipped because the loop was late",
        t.overruns.to_string(),
    );
    metric(
        "filmline_loop_jitter_seconds",
        "gauge",
        "Last tick's |actual - nominal| interval",
        (t.jitter_last_ms / 1000.0).to_string(),
    );
    metric(
        "filmline_loop_jitter_p99_seconds",
        "gauge",
        "99th percentile jitter of the last 1000 ticks",
        (t.jitter_p99_ms / 1000.0).to_string(),
    );
    metric("filmline_loop_jitter_max_seconds", "gauge", "Largest jitter seen", (t.jitter_max_ms / 1000.0).to_string());
    metric(
        "filmline_history_queue_depth",
        "gauge",
        "Records waiting in the history writer's buffer",
        h.buffered.load(Ordering::Relaxed).to_string(),
    );
    metric("filmline_history_lag_seconds", "gauge", "Line-time age of the oldest unwritten record", lag_s.to_string());
    metric(
        "filmline_history_written_total",
        "counter",
        "Records written",
        h.written.load(Ordering::Relaxed).to_string(),
    );
    metric(
        "filmline_history_dropped_total",
        "counter",
        "Records lost (queue full or buffer overflow)",
        h.dropped.load(Ordering::Relaxed).to_string(),
    );
    metric(
        "filmline_history_failing",
        "gauge",
        "1 while the last write failed",
        u8::from(h.failing.load(Ordering::Relaxed)).to_string(),
    );
    metric(
        "filmline_ws_clients",
        "gauge",
        "WebSocket clients connected",
        m.ws_clients.load(Ordering::Relaxed).to_string(),
    );
    metric(
        "filmline_ws_dropped_total",
        "counter",
        "WebSocket clients dropped as too slow",
        m.ws_dropped.load(Ordering::Relaxed).to_string(),
    );
    metric(
        "filmline_ws_resyncs_total",
        "counter",
        "WebSocket resynchronisations after lagging",
        m.ws_resyncs.load(Ordering::Relaxed).to_string(),
    );
    let _ = writeln!(
        s,
        "# HELP filmline_http_requests_total HTTP requests answered, by status class\n# TYPE filmline_http_requests_total counter"
    );
    for (i, class) in ["2xx", "4xx", "5xx"].iter().enumerate() {
        let _ =
            writeln!(s, "filmline_http_requests_total{{class=\"{class}\"}} {}", m.requests[i].load(Ordering::Relaxed));
    }
    {
        let snap = ctx.runtime.snapshot.borrow();
        let _ = writeln!(
            s,
            "# HELP filmline_loop_harris_index Minimum-variance benchmark of a loop (1 = at the bound; absent while its window fills)\n# TYPE filmline_loop_harris_index gauge"
        );
        for (name, lp) in [("outer", &snap.outer), ("inner", &snap.inner)] {
            if let Some(b) = lp.performance.benchmark {
                let _ = writeln!(s, "filmline_loop_harris_index{{loop=\"{name}\"}} {}", b.harris);
            }
        }
    }
    if let Some(b) = &ctx.runtime.snapshot.borrow().line.bus {
        let _ = writeln!(
            s,
            "# HELP filmline_can_frames_total CAN frames by direction and outcome\n# TYPE filmline_can_frames_total counter"
        );
        for (kind, v) in [
            ("rx", b.rx_frames),
            ("tx", b.tx_frames),
            ("bad", b.bad_frames),
            ("crc_error", b.crc_errors),
            ("counter_error", b.counter_errors),
            ("dropped", b.dropped),
        ] {
            let _ = writeln!(s, "filmline_can_frames_total{{kind=\"{kind}\"}} {v}");
        }
        let _ = writeln!(
            s,
            "# HELP filmline_can_timeouts_total Drive status or heartbeat timeouts\n# TYPE filmline_can_timeouts_total counter\nfilmline_can_timeouts_total {}",
            b.timeouts
        );
        let _ = writeln!(
            s,
            "# HELP filmline_can_disconnected 1 while the bus connection is down\n# TYPE filmline_can_disconnected gauge\nfilmline_can_disconnected {}",
            u8::from(b.disconnected)
        );
        let _ = writeln!(
            s,
            "# HELP filmline_can_reconnects_total Reconnections after a lost bus connection\n# TYPE filmline_can_reconnects_total counter\nfilmline_can_reconnects_total {}",
            b.reconnects
        );
    }
    ([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], s).into_response()
}
