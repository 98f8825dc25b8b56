//! Server benchmarks (not timed tests): `cargo bench --bench server`.
//!
//! 1. `GET /api/v1/status` throughput: 8 concurrent keep-alive clients, 4000 requests.
//! 2. 200 WebSocket clients: delivery latency of `sample` messages (client receive time minus
//!    the server's `server_ms` stamp), p50 and p99, with the control loop at speed-up 100
//!    (a tick every 150 ms) and the REST load of (1) running at the same time.
//! 3. Control-loop jitter p99 while both run, from `/metrics` (over every tick of the run, about
//!    100, 80 of them under the combined load).
//!
//! Prints one table; the figures go to BENCHMARKS.md by hand with the date.

use filmline::app::Application;
use filmline::config::Config;
use futures_util::StreamExt;
use std::time::{Duration, Instant};
use tokio_tungstenite::tungstenite::client::IntoClientRequest;

fn pct(v: &mut [f64], p: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    if v.is_empty() {
        return f64::NAN;
    }
    v[((v.len() as f64 * p).ceil() as usize).clamp(1, v.len()) - 1]
}

fn now_ms() -> f64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0.0, |d| d.as_secs_f64() * 1000.0)
}

/// `GET /status` from 8 clients for `secs`; returns requests per second.
async fn status_load_for(base: &str, token: &str, secs: f64) -> f64 {
    let client = reqwest::Client::new();
    let t0 = Instant::now();
    let mut tasks = Vec::new();
    for _ in 0..8 {
        let (c, url, tok) = (client.clone(), format!("{base}/api/v1/status"), token.to_string());
        tasks.push(tokio::spawn(async move {
            let mut n = 0u64;
            while t0.elapsed().as_secs_f64() < secs {
                let r = c.get(&url).bearer_auth(&tok).send().await.expect("status");
                assert!(r.status().is_success());
                let _ = r.bytes().await;
                n += 1;
            }
            n
        }));
    }
    let mut total = 0;
    for t in tasks {
        total += t.await.expect("client task");
    }
    total as f64 / t0.elapsed().as_secs_f64()
}

async fn status_load(base: &str, token: &str, requests: usize) -> f64 {
    let client = reqwest::Client::new();
    let t0 = Instant::now();
    let mut tasks = Vec::new();
    for _ in 0..8 {
        let (c, url, tok) = (client.clone(), format!("{base}/api/v1/status"), token.to_string());
        tasks.push(tokio::spawn(async move {
            for _ in 0..requests / 8 {
                let r = c.get(&url).bearer_auth(&tok).send().await.expect("status");
                assert!(r.status().is_success());
                let _ = r.bytes().await;
            }
        }));
    }
    for t in tasks {
        t.await.expect("client task");
    }
    requests as f64 / t0.elapsed().as_secs_f64()
}

fn main() {
    let rt = tokio::runtime::Builder::new_multi_thread().enable_all().build().expect("runtime");
    rt.block_on(async {
        let dir = std::env::temp_dir().join(format!("filmline-bench-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("temp dir");
        let mut cfg = Config::shipped().expect("config");
        cfg.server.bind = "127.0.0.1:0".into();
        cfg.server.db = dir.join("bench.db").to_string_lossy().into_owned();
        cfg.server.speedup = 100.0;
        // 200 clients below, all the admin's: past the shipped limit of 64 at once and the
        // quarter of the places one user may hold.
        cfg.server.ws_max_clients = 800;
        // And every connection from one address (loopback), past the shipped 64 per client.
        cfg.server.max_connections = 1024;
        cfg.server.max_connections_per_client = 1024;
        let app = Application::build_with(cfg, Some("bench-password-1".into())).await.expect("server");
        let base = format!("http://{}", app.addr());
        let login: serde_json::Value = reqwest::Client::new()
            .post(format!("{base}/api/v1/auth/login"))
            .json(&serde_json::json!({"username": "admin", "password": "bench-password-1"}))
            .send()
            .await
            .expect("login")
            .json()
            .await
            .expect("login json");
        let token = login["token"].as_str().expect("token").to_string();

        // 1. REST alone.
        status_load(&base, &token, 400).await; // warm-up
        let rps_alone = status_load(&base, &token, 4000).await;

        // 2. 200 WebSocket clients, with the REST load alongside.
        let url = base.replace("http://", "ws://") + "/api/v1/ws";
        let mut clients = Vec::new();
        for _ in 0..200 {
            let mut req = url.clone().into_client_request().expect("ws request");
            req.headers_mut().insert("authorization", format!("Bearer {token}").parse().expect("header"));
            let (ws, _) = tokio_tungstenite::connect_async(req).await.expect("ws connect");
            clients.push(ws);
        }
        let mut readers = Vec::new();
        for mut ws in clients {
            readers.push(tokio::spawn(async move {
                let mut lat = Vec::new();
                let deadline = Instant::now() + Duration::from_secs(12);
                while Instant::now() < deadline {
                    match tokio::time::timeout(Duration::from_secs(2), ws.next()).await {
                        Ok(Some(Ok(m))) => {
                            if let Ok(text) = m.to_text()
                                && let Ok(v) = serde_json::from_str::<serde_json::Value>(text)
                                && v["type"] == "sample"
                                && let Some(s) = v["server_ms"].as_f64()
                            {
                                lat.push(now_ms() - s);
                            }
                        }
                        _ => break,
                    }
                }
                lat
            }));
        }
        // REST load for the whole time the WebSocket clients listen.
        let rps_with_ws = status_load_for(&base, &token, 11.0).await;
        let mut all = Vec::new();
        for r in readers {
            all.extend(r.await.expect("reader"));
        }
        let metrics = reqwest::Client::new()
            .get(format!("{base}/metrics"))
            .send()
            .await
            .expect("metrics")
            .text()
            .await
            .expect("text");
        let metric = |name: &str| {
            metrics
                .lines()
                .find_map(|l| l.strip_prefix(&format!("{name} ")).and_then(|v| v.parse::<f64>().ok()))
                .unwrap_or(f64::NAN)
        };
        let samples = all.len();
        println!("| bench | figure |");
        println!("|---|---|");
        println!("| GET /status, 8 clients, alone | {rps_alone:.0} req/s |");
        println!("| GET /status, 8 clients, with 200 WebSocket clients | {rps_with_ws:.0} req/s |");
        println!(
            "| WebSocket sample delivery latency p50 (200 clients, {samples} samples) | {:.2} ms |",
            pct(&mut all, 0.50)
        );
        println!("| WebSocket sample delivery latency p99 | {:.2} ms |", pct(&mut all, 0.99));
        println!(
            "| control-loop jitter p99 (last 1000 ticks, period 150 ms) | {:.2} ms |",
            metric("filmline_loop_jitter_p99_seconds") * 1000.0
        );
        println!("| control-loop overruns | {} |", metric("filmline_loop_overruns_total"));
        println!("| WebSocket clients dropped as too slow | {} |", metric("filmline_ws_dropped_total"));
        app.stop().await;
        let _ = std::fs::remove_dir_all(&dir);
    });
}
