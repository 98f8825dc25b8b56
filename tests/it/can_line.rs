//! The line over CAN: `can-hub` + the simulated line as CAN nodes + the HMI on `--line can`,
//! all in this process on loopback sockets, at high speed-up.

use crate::api::{ADMIN_PW, LONG_WAIT, TestApp, temp_dir, test_config};
use filmline::app::Application;
use filmline::can::socketcand::{self, HubStats};
use filmline::plant::can_node::Nodes;
use reqwest::StatusCode;
use serde_json::json;
use std::sync::Arc;
use std::time::Duration;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::sync::watch;

async fn start_hub() -> (String, Arc<HubStats>, watch::Sender<bool>) {
    start_hub_at("127.0.0.1:0").await
}

async fn start_hub_at(addr: &str) -> (String, Arc<HubStats>, watch::Sender<bool>) {
    let listener = bind(addr).await;
    let addr = listener.local_addr().unwrap().to_string();
    let stats = Arc::new(HubStats::default());
    let (tx, rx) = watch::channel(false);
    tokio::spawn(socketcand::hub(listener, stats.clone(), rx));
    (addr, stats, tx)
}

/// A listener on `addr`. The same address again after a hub stopped: its task may not have let
/// go of the port yet, so a refused bind is retried for a while (the suite shares two cores).
async fn bind(addr: &str) -> tokio::net::TcpListener {
    for _ in 0..100 {
        match tokio::net::TcpListener::bind(addr).await {
            Ok(l) => return l,
            Err(e) if e.kind() == std::io::ErrorKind::AddrInUse => tokio::time::sleep(Duration::from_millis(50)).await,
            Err(e) => panic!("bind {addr}: {e}"),
        }
    }
    panic!("{addr} still in use after 5 s");
}

/// The line of `scenarios/nominal.toml` (its simulator settings, seed and noise) as CAN nodes.
async fn start_line(url: &str, speedup: f64) -> (watch::Sender<bool>, tokio::task::JoinHandle<()>) {
    start_nodes(url, speedup, Nodes::ALL).await
}

/// Some of the line's nodes, as one `line-sim` process would play them.
async fn start_nodes(url: &str, speedup: f64, nodes: Nodes) -> (watch::Sender<bool>, tokio::task::JoinHandle<()>) {
    let base = filmline::config::parse_table(filmline::config::DEFAULT_TOML).unwrap();
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios/nominal.toml");
    let s = filmline::scenario::Scenario::load(&path, &base).unwrap();
    let mut sim = filmline::plant::sim::SimLine::new(s.config.sim.clone()).unwrap();
    sim.set_disturbances(s.initial_disturbances()).unwrap();
    let port = filmline::can::bus::open(url).await.unwrap();
    let (tx, rx) = watch::channel(false);
    // Generous timeouts: the whole suite shares two cores with a browser.
    (tx, tokio::spawn(filmline::plant::can_node::run_nodes(sim, port, nodes, speedup, Duration::from_secs(3), rx)))
}

/// A mode request, pressed again (up to five times) when refused: a scan delayed on a loaded
/// machine makes one sample stale, and the mode table then refuses with that reason, as it
/// would to an operator, who presses again.
async fn put_mode(t: &TestApp, lp: &str, mode: &str) -> (StatusCode, serde_json::Value) {
    let mut r = t.put(&format!("/api/v1/loops/{lp}/mode"), json!({ "mode": mode })).await;
    for _ in 0..5 {
        if r.0 == StatusCode::OK {
            break;
        }
        tokio::time::sleep(Duration::from_millis(150)).await;
        r = t.put(&format!("/api/v1/loops/{lp}/mode"), json!({ "mode": mode })).await;
    }
    r
}

async fn start_hmi(url: &str, speedup: f64) -> TestApp {
    start_hmi_in(temp_dir("can-hmi"), url, speedup).await
}

/// The HMI on the CAN line at `url`, its database in `dir` (a restart: the one it ran in).
async fn start_hmi_in(dir: std::path::PathBuf, url: &str, speedup: f64) -> TestApp {
    let mut cfg = test_config(&dir, speedup);
    cfg.server.line = "can".into();
    cfg.server.can = url.into();
    cfg.server.can_drive_timeout_ms = 2000;
    cfg.server.can_heartbeat_timeout_ms = 4000;
    crate::api::spawn_app_with(cfg, dir).await
}

/// A `CanLine` on an in-memory port: frames sent on `to_hmi` reach the line, what it sends
/// arrives on `from_hmi`.
struct Wired {
    line: filmline::plant::can_line::CanLine,
    to_hmi: tokio::sync::mpsc::Sender<filmline::can::Frame>,
    from_hmi: tokio::sync::mpsc::Receiver<filmline::can::Frame>,
    stats: Arc<filmline::can::bus::BusStats>,
}

fn wired(drive_ms: u64, heartbeat_ms: u64) -> Wired {
    use filmline::can::bus::{BusStats, Port};
    use filmline::plant::can_line::{CanLine, CanTimeouts};
    let (to_hmi, rx) = tokio::sync::mpsc::channel(1024);
    let (tx, from_hmi) = tokio::sync::mpsc::channel(1024);
    let stats = Arc::new(BusStats::default());
    let port = Port { tx: tx.into(), rx, stats: stats.clone(), task: tokio::spawn(async {}) };
    let timeouts =
        CanTimeouts { drive: Duration::from_millis(drive_ms), heartbeat: Duration::from_millis(heartbeat_ms) };
    Wired { line: CanLine::new(port, timeouts, 30.0), to_hmi, from_hmi, stats }
}

/// `DriveStatus` carries the drum's measured speed: the cascade judges it within the band.
#[tokio::test]
async fn the_can_line_reads_back_a_measured_speed_within_its_band() {
    use filmline::control::cascade::SpeedReadBack;
    use filmline::plant::Line;
    let w = wired(500, 1500);
    assert_eq!(w.line.speed_read_back(), SpeedReadBack::Actual { band_m_per_min: 0.1 });
    let line = w.line.with_speed_band(0.25);
    assert_eq!(line.speed_read_back(), SpeedReadBack::Actual { band_m_per_min: 0.25 });
}

/// A ready `DriveStatus` at `speed` (m/min).
fn drive_status(counter: u8, speed: f64) -> filmline::can::Frame {
    let m = filmline::can::Message::DriveStatus {
        counter,
        ready: true,
        fault: false,
        actual_speed_m_per_min: speed,
        fault_code: 0,
    };
    filmline::can::encode(&m).unwrap()
}

/// The speeds of the `DriveCmd` frames sent since the last call.
fn drive_commands(from: &mut tokio::sync::mpsc::Receiver<filmline::can::Frame>) -> Vec<f64> {
    let mut speeds = Vec::new();
    while let Ok(f) = from.try_recv() {
        if let Ok(filmline::can::Message::DriveCmd { speed_setpoint_m_per_min, .. }) = filmline::can::decode(&f) {
            speeds.push(speed_setpoint_m_per_min);
        }
    }
    speeds
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn commissioning_over_can_holds_the_thin_film_and_a_dead_drive_sheds_the_loops() {
    // Real-time coupled over sockets: keep the speed-up moderate so a loaded CI machine still
    // delivers every scan on time.
    let speedup = 150.0;
    let (addr, hub, _hub_stop) = start_hub().await;
    let url = format!("socketcand://{addr}/vcan0");
    let (line_stop, line_task) = start_line(&url, speedup).await;
    let t = start_hmi(&url, speedup).await;
    t.wait_line(150.0).await;
    let s = t.status().await;
    assert_eq!(s["line"]["kind"], "can");
    assert!(s["line"]["ready"].as_bool().unwrap(), "{}", s["line"]);
    assert_eq!(s["loops"]["inner"]["pv_quality"], "good", "{}", s["loops"]["inner"]);
    // A CAN line's geometry is not the simulator's: without cascade.drum_to_gauge1_m its inner
    // loop's margins say no thickness range, and why.
    let s = t
        .status_until("the inner margins", Duration::from_secs(30), |s| s["loops"]["inner"]["margins"].is_object())
        .await;
    let m = &s["loops"]["inner"]["margins"];
    assert_eq!(m["coverage"], serde_json::Value::Null, "{m}");
    assert_eq!(m["no_coverage"]["code"], "no_distance", "{m}");
    assert!(m["no_coverage"]["message"].as_str().is_some_and(|w| w.contains("cascade.drum_to_gauge1_m")), "{m}");
    // Two-step commissioning over REST, as in tests/it/api.rs but shorter.
    t.call(
        &t.token,
        reqwest::Method::PUT,
        "/api/v1/loops/inner/identification",
        Some(json!({"enabled": true, "reset": true})),
    )
    .await;
    let (st, v) = put_mode(&t, "inner", "AUTO").await;
    assert_eq!(st, StatusCode::OK, "{v}");
    for k in 0..8 {
        t.put("/api/v1/loops/inner/setpoint", json!({"value": if k % 2 == 0 { 1050.4 } else { 1030.4 }})).await;
        t.wait_line(90.0).await;
    }
    t.put("/api/v1/loops/inner/setpoint", json!({"value": 1040.4})).await;
    t.wait_line(180.0).await;
    let (st, v) = put_mode(&t, "inner", "CAS").await;
    assert_eq!(
        st,
        StatusCode::OK,
        "{v} — modes {}; events {:#}",
        t.status().await["loops"]["inner"]["mode"],
        t.get("/api/v1/events?kind=mode").await
    );
    t.call(
        &t.token,
        reqwest::Method::PUT,
        "/api/v1/loops/outer/identification",
        Some(json!({"enabled": true, "reset": true})),
    )
    .await;
    let (st, v) = put_mode(&t, "outer", "AUTO").await;
    assert_eq!(st, StatusCode::OK, "{v}");
    t.wait_line(1200.0).await;
    // The film is on target: the last 10 minutes of the thin film within ±1 %.
    let s = t.status().await;
    t.stored_through(s["t_ms"].as_i64().unwrap()).await;
    let to = s["time"].as_str().unwrap().replace(':', "%3A").replace('+', "%2B");
    let h = t.get(&format!("/api/v1/history?tags=outer.pv&max_points=40&to={to}")).await;
    let pts = h["tags"]["outer.pv"]["points"].as_array().unwrap();
    assert!(pts.len() >= 5, "too little thin-film history to judge: {h}");
    for p in pts.iter().rev().take(5) {
        let (lo, hi) = (p[2].as_f64().unwrap(), p[3].as_f64().unwrap());
        assert!(lo > 85.0 * 0.99 && hi < 85.0 * 1.01, "thin film off ±1 % over CAN: {p}");
    }
    let bus = &s["line"]["bus"];
    assert!(bus["rx_frames"].as_u64().unwrap() > 1000 && bus["tx_frames"].as_u64().unwrap() > 10, "{bus}");
    assert_eq!(bus["crc_errors"], 0);
    let m = reqwest::get(t.url("/metrics")).await.unwrap().text().await.unwrap();
    assert!(m.contains("filmline_can_frames_total{kind=\"rx\"}"), "{m}");
    assert!(hub.frames.load(std::sync::atomic::Ordering::Relaxed) > 1000);
    // Scan means go over the bus rounded (0.1 µm on gauge 1) and repeat by chance; their
    // readings never do, so no scan was taken for a frozen gauge.
    let quality = t.get("/api/v1/events?kind=measurement&limit=10000").await;
    assert!(
        !quality.as_array().unwrap().iter().any(|e| e["message"].as_str().unwrap_or("").contains("frozen")),
        "{quality:#}"
    );

    // The drive node dies: within the timeout the HMI reports it, sheds to MAN, raises the alarm.
    let _ = line_stop.send(true);
    let _ = line_task.await;
    let mut shed = false;
    for _ in 0..250 {
        tokio::time::sleep(Duration::from_millis(20)).await;
        let s = t.status().await;
        if s["loops"]["inner"]["mode"] == "MAN"
            && s["loops"]["outer"]["mode"] == "MAN"
            && !s["line"]["ready"].as_bool().unwrap()
        {
            assert!(s["alarms"].as_array().unwrap().iter().any(|a| a["id"] == "drive_fault"), "{}", s["alarms"]);
            shed = true;
            break;
        }
    }
    assert!(shed, "loops not shed within 5 s of the drive going silent (timeout 2 s)");
    // The node carried the gauges too: whichever the HMI noticed first (a lost measurement or
    // the silent drive), the loops were shed with an event.
    t.event_where("mode", |e| e["message"].as_str().unwrap_or("").contains("→ Man")).await;
    // A reset cannot reach a drive that sends nothing (no command goes to it): refused, saying so.
    let silent = t.status_until("the drive silent", LONG_WAIT, |s| s["line"]["silent"] == true).await;
    let (st, v) = t.call(&t.token, reqwest::Method::POST, "/api/v1/line/drive-reset", Some(json!({}))).await;
    assert_eq!(st, StatusCode::CONFLICT, "{v}");
    assert_eq!(v["error"]["field"], "drive", "{v}");
    assert!(v["error"]["message"].as_str().unwrap().contains("sends no status"), "{v}");
    // Nor is its last speed heard logged as if measured: the history has a gap there, while the
    // command goes on being logged.
    let since = silent["time"].as_str().unwrap().to_string();
    let path = format!("/api/v1/history?tags=drive.speed,drive.applied,inner.out&from={since}&max_points=10000");
    let mut h = t.get(&path).await;
    for _ in 0..200 {
        if h["tags"]["inner.out"]["points"].as_array().is_some_and(|p| p.len() >= 2) {
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
        h = t.get(&path).await;
    }
    assert!(h["tags"]["inner.out"]["points"].as_array().unwrap().len() >= 2, "{h}");
    for tag in ["drive.speed", "drive.applied"] {
        assert_eq!(h["tags"][tag]["points"], json!([]), "{tag} logged while the drive was silent: {h}");
    }
    // The bus comes back (a new line node): nothing resumes until an operator says so.
    let (_line_stop2, _line_task2) = start_line(&url, speedup).await;
    // (Heard again first: a node never heard would leave the loops in MAN anyway.)
    t.status_until("the new line node heard", LONG_WAIT, |s| {
        s["line"]["silent"] == false && s["loops"]["inner"]["pv_quality"] == "good"
    })
    .await;
    t.wait_line(60.0).await;
    let s = t.status().await;
    assert_eq!(s["loops"]["inner"]["mode"], "MAN");
    assert_eq!(s["loops"]["outer"]["mode"], "MAN");
    t.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn drive_and_gauges_as_separate_nodes_a_dead_gauge_node_sheds_the_loops_and_the_drive_holds() {
    let speedup = 150.0;
    let (addr, _hub, _hub_stop) = start_hub().await;
    let url = format!("socketcand://{addr}/vcan0");
    let (_drive_stop, _drive) = start_nodes(&url, speedup, Nodes { drive: true, gauge1: false, gauge2: false }).await;
    let gauges = Nodes { drive: false, gauge1: true, gauge2: true };
    let (gauge_stop, gauge_task) = start_nodes(&url, speedup, gauges).await;
    let t = start_hmi(&url, speedup).await;
    t.wait_line(150.0).await;
    let s = t.status().await;
    assert!(s["line"]["ready"].as_bool().unwrap(), "{}", s["line"]);
    assert_eq!(s["loops"]["inner"]["pv_quality"], "good", "{}", s["loops"]["inner"]);
    let (st, v) = put_mode(&t, "inner", "AUTO").await;
    assert_eq!(st, StatusCode::OK, "{v}");
    // The gauge node casts at the speed the drive node reports: a thicker sheet asked for slows
    // the drum, and gauge 1 then measures it.
    t.put("/api/v1/loops/inner/setpoint", json!({"value": 1061.2})).await;
    t.wait_line(600.0).await;
    let s = t.status().await;
    let (pv, v) = (s["loops"]["inner"]["pv"].as_f64().unwrap(), s["line"]["speed_m_per_min"].as_f64().unwrap());
    assert!((pv - 1061.2).abs() < 1061.2 * 0.01, "thick sheet {pv} µm");
    assert!((v - 30.0 * 1040.4 / 1061.2).abs() < 0.3, "drum at {v} m/min for a 2 % thicker sheet");

    // The gauge node dies; the drive node goes on. The HMI holds the output, then sheds.
    let _ = gauge_stop.send(true);
    let _ = gauge_task.await;
    // Shed first, the alarm a scan later (two bad scans in a row).
    let s = t
        .status_until(
            "inner loop shed with the gauge alarm after gauge 1 went silent (timeout 4 s)",
            Duration::from_secs(15),
            |s| {
                s["loops"]["inner"]["mode"] == "MAN"
                    && s["alarms"].as_array().unwrap().iter().any(|a| a["id"] == "thick_gauge")
            },
        )
        .await;
    assert!(s["line"]["ready"].as_bool().unwrap(), "the drive is still there: {}", s["line"]);
    assert!(!s["alarms"].as_array().unwrap().iter().any(|a| a["id"] == "drive_fault"), "{}", s["alarms"]);
    let held = s["line"]["speed_m_per_min"].as_f64().unwrap();
    assert!((held - v).abs() < 0.2, "no move without a measurement: {v} → {held} m/min");
    t.event_where("mode", |e| e["message"].as_str().unwrap_or("").contains("→ Man")).await;
    // Without gauge 1 the loop ticks every second period; line time still keeps the clock's pace
    // (150 line-s a wall-second here), within a tick either side.
    let (t0, w0) = (t.status().await["t_ms"].as_i64().unwrap(), std::time::Instant::now());
    tokio::time::sleep(Duration::from_millis(1500)).await;
    let (t1, w1) = (t.status().await["t_ms"].as_i64().unwrap(), std::time::Instant::now());
    let want = w1.duration_since(w0).as_secs_f64() * speedup * 1000.0;
    let got = (t1 - t0) as f64;
    assert!((got - want).abs() <= 2.0 * 30_000.0, "line time {got} ms over {want} ms of the clock");
    // A new gauge node: measured again, and nothing resumes by itself.
    let (_g2, _g2_task) = start_nodes(&url, speedup, gauges).await;
    t.status_until("gauge 1 measured again", Duration::from_secs(15), |s| s["loops"]["inner"]["pv_quality"] == "good")
        .await;
    assert_eq!(t.status().await["loops"]["inner"]["mode"], "MAN");
    t.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn garbage_on_a_socketcand_connection_closes_it_and_the_hub_goes_on() {
    let (addr, stats, _stop) = start_hub().await;
    let mut s = tokio::net::TcpStream::connect(&addr).await.unwrap();
    let mut buf = [0u8; 256];
    let n = s.read(&mut buf).await.unwrap();
    assert_eq!(&buf[..n], b"< hi >");
    s.write_all(b"< open can0 >< rawmode >").await.unwrap();
    tokio::time::sleep(Duration::from_millis(100)).await;
    s.write_all(b"GARBAGE!!").await.unwrap();
    let mut text = Vec::new();
    let _ = tokio::time::timeout(Duration::from_secs(2), s.read_to_end(&mut text)).await;
    let text = String::from_utf8_lossy(&text);
    assert!(text.contains("< error"), "{text}");
    assert_eq!(stats.protocol_errors.load(std::sync::atomic::Ordering::Relaxed), 1);
    // Two well-behaved clients still exchange frames.
    let a = filmline::can::socketcand::Client::connect(&addr, "can0").await.unwrap();
    let b = filmline::can::socketcand::Client::connect(&addr, "can0").await.unwrap();
    let (_ra, mut wa) = a.split();
    let (mut rb, _wb) = b.split();
    tokio::time::sleep(Duration::from_millis(100)).await;
    let f = filmline::can::encode(&filmline::can::Message::DriveCmd {
        counter: 3,
        enable: true,
        speed_setpoint_m_per_min: 31.25,
    })
    .unwrap();
    socketcand::send(&mut wa, &f).await.unwrap();
    let got = tokio::time::timeout(Duration::from_secs(2), socketcand::recv(&mut rb)).await.unwrap().unwrap().unwrap();
    assert_eq!(got, f);
}

/// A client that falls behind the bus loses frames, as on a real bus under overload, and the
/// hub counts them: nothing is lost without a number.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn frames_a_slow_client_misses_are_counted() {
    use std::sync::atomic::Ordering;
    let (addr, stats, _stop) = start_hub().await;
    // The slow one, with a small receive buffer, reads nothing for 0.8 s, then all it can: the
    // hub's task serving it waits in a write meanwhile (not the write timeout that would drop
    // it), while the flood passes it by once the socket buffers and the bus's backlog (8192
    // frames) are full.
    let sock = tokio::net::TcpSocket::new_v4().unwrap();
    sock.set_recv_buffer_size(4096).unwrap();
    let mut s = sock.connect(addr.parse().unwrap()).await.unwrap();
    handshake(&mut s).await;
    let (mut rd, _wr) = s.into_split();
    let slow = tokio::spawn(async move {
        tokio::time::sleep(Duration::from_millis(800)).await;
        let mut buf = vec![0u8; 1 << 16];
        while let Ok(n) = rd.read(&mut buf).await {
            if n == 0 {
                break;
            }
        }
    });
    let mut fast = raw_client(&addr).await;
    let frame = b"< send 123 8 11 22 33 44 55 66 77 88 >";
    let burst: Vec<u8> = frame.iter().copied().cycle().take(frame.len() * 1000).collect();
    let flood = async {
        for _ in 0..300 {
            fast.write_all(&burst).await.unwrap();
        }
    };
    tokio::time::timeout(Duration::from_secs(30), flood).await.expect("the hub takes the flood");
    let relayed = || stats.frames.load(Ordering::Relaxed);
    for _ in 0..100 {
        if relayed() == 300_000 {
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert_eq!(relayed(), 300_000, "every frame sent reached the bus");
    // Counted when the slow client's task next reads the bus, after the write it may be in.
    let lagged = || stats.lagged_frames.load(Ordering::Relaxed);
    for _ in 0..100 {
        if lagged() > 8192 {
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    // More than a backlog's worth: the slow client's (the flooding client's own task, busy
    // reading, may pass a few of its own frames by too).
    assert!(lagged() > 8192, "the slow client lost {} frames", lagged());
    assert_eq!(stats.protocol_errors.load(Ordering::Relaxed), 0, "the slow client was dropped, not served on");
    slow.abort();
    // The summary says it (the count taken once the client is gone and the count stands).
    drop(fast);
    tokio::time::sleep(Duration::from_millis(200)).await;
    let n = lagged();
    assert!(stats.summary().contains(&format!("{n} bus frames passed slow clients by")), "{}", stats.summary());
}

/// A raw socketcand client of the hub, past the handshake.
async fn raw_client(addr: &str) -> tokio::net::TcpStream {
    let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
    handshake(&mut s).await;
    s
}

/// A socketcand client's side of the hub's handshake.
async fn handshake(s: &mut tokio::net::TcpStream) {
    let mut buf = [0u8; 64];
    let n = s.read(&mut buf).await.unwrap();
    assert_eq!(&buf[..n], b"< hi >");
    s.write_all(b"< open can0 >").await.unwrap();
    let n = s.read(&mut buf).await.unwrap();
    assert_eq!(&buf[..n], b"< ok >");
    s.write_all(b"< rawmode >").await.unwrap();
    let n = s.read(&mut buf).await.unwrap();
    assert_eq!(&buf[..n], b"< ok >");
}

/// A client that keeps asking for `< echo >` but never reads is dropped once the hub's reply
/// cannot be written for [`socketcand::WRITE_TIMEOUT`], like one too slow for frames: it is not
/// served for ever by a task blocked in a write (which would not see the hub stop either).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_hub_drops_a_client_that_asks_but_never_reads() {
    let (addr, _stats, _stop) = start_hub().await;
    let s = raw_client(&addr).await;
    let (_rd, mut wr) = s.into_split();
    let sent = Arc::new(std::sync::atomic::AtomicU64::new(0));
    let counted = sent.clone();
    let writer = tokio::spawn(async move {
        let chunk = b"< echo >".repeat(65_536);
        while wr.write_all(&chunk).await.is_ok() {
            counted.fetch_add(chunk.len() as u64, std::sync::atomic::Ordering::Relaxed);
        }
    });
    // Both directions fill (the replies are not read), then the hub's write times out and it
    // lets go: the client's writes fail.
    let ended = tokio::time::timeout(Duration::from_secs(30), writer).await;
    assert!(
        ended.is_ok(),
        "still connected after {} bytes of echo requests",
        sent.load(std::sync::atomic::Ordering::Relaxed)
    );
}

/// An element longer than the protocol allows (256 bytes) is refused however it arrives: here
/// whole, in one write, which is read in one piece.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_hub_refuses_an_overlong_element_that_arrives_whole() {
    let (addr, stats, _stop) = start_hub().await;
    let mut s = raw_client(&addr).await;
    s.write_all(format!("< echo {} >", "A".repeat(2000)).as_bytes()).await.unwrap();
    let mut got = Vec::new();
    tokio::time::timeout(Duration::from_secs(5), s.read_to_end(&mut got)).await.unwrap().unwrap();
    assert_eq!(String::from_utf8_lossy(&got), "< error protocol: element too long >");
    // Counted as the client's task ends, just after it let go of the socket.
    for _ in 0..100 {
        if stats.protocol_errors.load(std::sync::atomic::Ordering::Relaxed) == 1 {
            return;
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    panic!("the refusal was not counted as a protocol error");
}

/// The hub is a bus, not a filter: an extended frame reaches the other clients as extended
/// (eight digits), a standard one with three, and the HMI's port counts the extended one as
/// another bus user's instead of taking `00000311` for the gauge-1 scan.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_hub_relays_extended_frames_as_extended_and_the_hmi_leaves_them_alone() {
    let (addr, _stats, _stop) = start_hub().await;
    let mut a = raw_client(&addr).await;
    let mut c = raw_client(&addr).await;
    let mut port = filmline::can::bus::open(&format!("socketcand://{addr}/can0")).await.unwrap();
    tokio::time::sleep(Duration::from_millis(150)).await;
    a.write_all(b"< send 00000311 8 00 00 00 00 00 00 00 00 >< send 5 1 AA >").await.unwrap();
    let mut text = String::new();
    let mut buf = [0u8; 256];
    while text.matches("< frame").count() < 2 {
        let n = tokio::time::timeout(Duration::from_secs(2), c.read(&mut buf)).await.unwrap().unwrap();
        assert!(n > 0, "hub closed: {text}");
        text.push_str(std::str::from_utf8(&buf[..n]).unwrap());
    }
    assert!(text.contains("< frame 00000311 ") && text.contains(" 0000000000000000 >"), "{text}");
    assert!(text.contains("< frame 005 ") && text.ends_with(" AA >"), "{text}");
    let got = tokio::time::timeout(Duration::from_secs(2), port.rx.recv()).await.unwrap().unwrap();
    assert_eq!((got.id, got.bytes()), (0x005, &[0xAA_u8][..]), "only the standard frame reaches the HMI");
    let counts = port.stats.counts();
    assert_eq!((counts.rx_frames, counts.bad_frames), (2, 1), "{counts:?}");
}

/// The element reader takes elements split across reads and several in one read, and refuses
/// an element that never ends (over its length limit) and one cut off by the peer.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_socketcand_reader_reassembles_elements_and_refuses_broken_ones() {
    async fn pair() -> (tokio::net::TcpStream, socketcand::Reader) {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let (client, server) = tokio::join!(tokio::net::TcpStream::connect(addr), listener.accept());
        let (rd, _wr) = server.unwrap().0.into_split();
        (client.unwrap(), socketcand::Reader::new(rd))
    }
    let words = |w: Option<Vec<String>>| w.map(|w| w.join(" "));
    let (mut peer, mut rd) = pair().await;
    peer.write_all(b"  < frame 3").await.unwrap();
    peer.flush().await.unwrap();
    tokio::time::sleep(Duration::from_millis(30)).await;
    peer.write_all(b"11 1.000000 AA >< ok >\n< echo >").await.unwrap();
    assert_eq!(words(rd.next().await.unwrap()).as_deref(), Some("frame 311 1.000000 AA"));
    assert_eq!(words(rd.next().await.unwrap()).as_deref(), Some("ok"));
    assert_eq!(words(rd.next().await.unwrap()).as_deref(), Some("echo"));
    drop(peer);
    assert_eq!(rd.next().await.unwrap(), None, "a clean end");
    // Cut off inside an element.
    let (mut peer, mut rd) = pair().await;
    peer.write_all(b"< frame 311 1.0").await.unwrap();
    drop(peer);
    assert!(matches!(rd.next().await, Err(socketcand::ProtocolError::Garbage(m)) if m.contains("truncated")));
    // An element that never closes.
    let (mut peer, mut rd) = pair().await;
    let long = format!("< frame {}", "A".repeat(100_000));
    let writer = tokio::spawn(async move {
        let _ = peer.write_all(long.as_bytes()).await;
        peer
    });
    assert!(matches!(rd.next().await, Err(socketcand::ProtocolError::Garbage(m)) if m.contains("too long")));
    drop(writer.await);
}

/// A socketcand gateway's side of the session set-up: `< hi >`, then `< ok >` to the client's
/// open and to its rawmode.
async fn gateway_handshake(s: &mut tokio::net::TcpStream) {
    s.write_all(b"< hi >").await.unwrap();
    let mut buf = [0u8; 256];
    for _ in 0..2 {
        let _ = s.read(&mut buf).await.unwrap();
        s.write_all(b"< ok >").await.unwrap();
    }
}

/// A gateway that accepts the session and closes it at once (or answers an error) is not
/// reconnected ten times a second for ever: the back-off goes on doubling across such links.
/// Waits doubling from 0.1 s allow at most four reconnects in 3 s (0.1 + 0.2 + 0.4 + 0.8 s,
/// the next wait 1.6 s); starting afresh at 0.1 s each time, there were about thirty.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_gateway_that_closes_each_session_at_once_is_reconnected_with_a_growing_back_off() {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let sessions = std::sync::Arc::new(std::sync::atomic::AtomicUsize::new(0));
    let counted = sessions.clone();
    let gateway = tokio::spawn(async move {
        loop {
            let (mut s, _) = listener.accept().await.unwrap();
            counted.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            tokio::spawn(async move {
                gateway_handshake(&mut s).await;
                // Session up; closed at once.
            });
        }
    });
    let port = filmline::can::bus::open(&format!("socketcand://{addr}/can0")).await.unwrap();
    tokio::time::sleep(Duration::from_secs(3)).await;
    let n = sessions.load(std::sync::atomic::Ordering::Relaxed);
    assert!((3..=6).contains(&n), "{n} sessions in 3 s: {:?}", port.stats.counts());
    gateway.abort();
}

/// A gateway's extended and CAN FD frames, its CAN error frames, and complete frame elements
/// whose data or identifier do not parse, are counted, not acted on, and the connection goes on: the frame after them
/// arrives (dropping the link would lose the frames behind them and, retried, starve the drive's
/// watchdog).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_gateways_extended_and_fd_frames_are_counted_and_the_connection_goes_on() {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let gateway = tokio::spawn(async move {
        let (mut s, _) = listener.accept().await.unwrap();
        gateway_handshake(&mut s).await;
        s.write_all(
            b"< frame 00000311 1.000000 0000000000000000 >< fdframe 123 1.000000 0 AABB >< frame 311 1.000000 0G >\
              < frame 31X 1.000000 00 >< frame 311 1.000000 000000000000000000 >< error 004 1700000000.123456 >\
              < frame 005 1.000000 AA >",
        )
        .await
        .unwrap();
        tokio::time::sleep(Duration::from_secs(5)).await;
    });
    let mut port = filmline::can::bus::open(&format!("socketcand://{addr}/can0")).await.unwrap();
    let got = tokio::time::timeout(Duration::from_secs(2), port.rx.recv()).await.unwrap().unwrap();
    assert_eq!((got.id, got.bytes()), (0x005, &[0xAA_u8][..]));
    let counts = port.stats.counts();
    // (A CAN error frame the gateway forwards, too: a bus event, not the session refused.)
    assert_eq!((counts.rx_frames, counts.bad_frames, counts.disconnected), (7, 6, false), "{counts:?}");
    gateway.abort();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_hmi_refuses_a_bus_it_cannot_reach_naming_the_key() {
    let dir = temp_dir("can-bad");
    let mut cfg = test_config(&dir, 10.0);
    cfg.server.line = "can".into();
    cfg.server.can = "socketcand://127.0.0.1:1/can0".into();
    let e = Application::build_with(cfg.clone(), Some(ADMIN_PW.into())).await.unwrap_err();
    assert!(e.to_string().starts_with("server.can:"), "{e}");
    cfg.server.can = "can0".into();
    let e = Application::build_with(cfg.clone(), Some(ADMIN_PW.into())).await.unwrap_err();
    assert!(e.to_string().contains("server.can"), "{e}");
    // A failed first start makes no database (so no admin): the next start is a first start,
    // which generates (and prints) a password.
    assert!(!std::path::Path::new(&cfg.server.db).exists(), "a failed first start made a database");
    // On a database that exists, a bus that cannot be reached changes nothing in it.
    let mut on_sim = cfg.clone();
    on_sim.server.line = "sim".into();
    let app = Application::build_with(on_sim, Some(ADMIN_PW.into())).await.unwrap();
    let _ = app.stop().await;
    cfg.server.can = "socketcand://127.0.0.1:1/can0".into();
    let e = Application::build_with(cfg.clone(), Some(ADMIN_PW.into())).await.unwrap_err();
    assert!(e.to_string().starts_with("server.can:"), "{e}");
    let db = filmline::history::Db::open(std::path::Path::new(&cfg.server.db)).await.unwrap();
    assert_eq!(filmline::history::queries::user_count(&db).await.unwrap(), 1);
    db.close().await;
}

/// A start on a port already taken (a server running there) fails before anything else: no
/// database, no admin, no frame on the bus.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_start_on_a_taken_port_fails_before_creating_an_admin_or_commanding_the_drive() {
    let (addr, hub, _hub_stop) = start_hub().await;
    let taken = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let dir = temp_dir("taken-port");
    let mut cfg = test_config(&dir, 10.0);
    cfg.server.bind = taken.local_addr().unwrap().to_string();
    cfg.server.line = "can".into();
    cfg.server.can = format!("socketcand://{addr}/vcan0");
    let e = Application::build_with(cfg.clone(), None).await.unwrap_err();
    assert!(e.to_string().contains(&cfg.server.bind), "{e}");
    tokio::time::sleep(Duration::from_millis(200)).await;
    assert_eq!(hub.frames.load(std::sync::atomic::Ordering::Relaxed), 0, "a frame reached the bus");
    assert!(!std::path::Path::new(&cfg.server.db).exists(), "the database was created");
}

/// SocketCAN needs AF_CAN and a CAN interface (`vcan0`, e.g. `ip link add dev vcan0 type vcan`):
/// two sockets on it exchange a frame. Where the kernel has no AF_CAN it says so and skips.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn socketcan_transport_where_the_kernel_has_can() {
    let iface = std::env::var("FILMLINE_SOCKETCAN_IFACE").unwrap_or_else(|_| "vcan0".into());
    let url = format!("socketcan:{iface}");
    let a = match filmline::can::bus::open(&url).await {
        Ok(p) => p,
        Err(filmline::can::bus::BusError::Socketcan { source, .. }) => {
            eprintln!(
                "SKIPPED: SocketCAN test — cannot open {iface}: {source} (no AF_CAN in this kernel, or no such interface)"
            );
            return;
        }
        Err(e) => panic!("{e}"),
    };
    let mut b = filmline::can::bus::open(&url).await.unwrap();
    let f =
        filmline::can::encode(&filmline::can::Message::Heartbeat { node: filmline::can::codec::Node::Hmi, state: 7 })
            .unwrap();
    a.tx.send(f).await.unwrap();
    let got = tokio::time::timeout(Duration::from_secs(2), b.rx.recv()).await.unwrap().unwrap();
    assert_eq!(got, f);
}

/// `CanLine` on a hand-fed port: a gauge whose heartbeat stops reports a faulty scan (its loop
/// holds, then sheds), a drive that falls silent is reported not ready, and bad frames are
/// counted without effect.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_silent_node_is_reported_and_bad_frames_are_only_counted() {
    use filmline::can::bus::{BusStats, Port};
    use filmline::can::codec::Node;
    use filmline::plant::can_line::{CanLine, CanTimeouts};
    use filmline::plant::{GaugeId, Line, LineEvent, ScanStatus};
    let (to_hmi, rx) = tokio::sync::mpsc::channel(1024);
    let (tx, mut from_hmi) = tokio::sync::mpsc::channel(1024);
    let port = Port { tx: tx.into(), rx, stats: Arc::new(BusStats::default()), task: tokio::spawn(async {}) };
    let timeouts = CanTimeouts { drive: Duration::from_millis(300), heartbeat: Duration::from_millis(300) };
    let mut line = CanLine::new(port, timeouts, 30.0);
    let status = |counter| {
        filmline::can::encode(&filmline::can::Message::DriveStatus {
            counter,
            ready: true,
            fault: false,
            actual_speed_m_per_min: 30.0,
            fault_code: 0,
        })
        .unwrap()
    };
    let hb = |node| filmline::can::encode(&filmline::can::Message::Heartbeat { node, state: 1 }).unwrap();
    let mut ev = Vec::new();
    for k in 0..4u8 {
        to_hmi.send(status(k)).await.unwrap();
        to_hmi.send(hb(Node::Gauge1)).await.unwrap();
        to_hmi.send(hb(Node::Gauge2)).await.unwrap();
        tokio::time::sleep(Duration::from_millis(50)).await;
        line.advance(15.0, &mut ev);
    }
    assert!(ev.iter().any(|e| matches!(e, LineEvent::Drive { ready: true, .. })));
    assert!(!ev.iter().any(|e| matches!(e, LineEvent::Scan { status: ScanStatus::Fault, .. })));
    // A corrupted status and a repeated counter: counted, no event.
    let mut bad = status(4);
    bad.data[2] ^= 0xFF;
    to_hmi.send(bad).await.unwrap();
    to_hmi.send(status(3)).await.unwrap();
    tokio::time::sleep(Duration::from_millis(30)).await; // through the line's frame forwarder
    ev.clear();
    line.advance(15.0, &mut ev);
    assert!(!ev.iter().any(|e| matches!(e, LineEvent::Drive { ready: true, .. })), "{ev:?}");
    let c = line.bus_stats().unwrap();
    assert_eq!((c.crc_errors, c.counter_errors), (1, 1));
    // Gauge 2 falls silent, the drive and gauge 1 go on.
    for k in 5..15u8 {
        to_hmi.send(status(k % 16)).await.unwrap();
        to_hmi.send(hb(Node::Gauge1)).await.unwrap();
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    ev.clear();
    line.advance(15.0, &mut ev);
    assert!(
        ev.iter().any(|e| matches!(e, LineEvent::Scan { gauge: GaugeId::Thin, status: ScanStatus::Fault, .. })),
        "{ev:?}"
    );
    assert!(!ev.iter().any(|e| matches!(e, LineEvent::Scan { gauge: GaugeId::Thick, status: ScanStatus::Fault, .. })));
    // Then the drive too.
    tokio::time::sleep(Duration::from_millis(400)).await;
    ev.clear();
    line.advance(15.0, &mut ev);
    assert!(ev.iter().any(|e| matches!(e, LineEvent::Drive { ready: false, silent: true, .. })), "{ev:?}");
    assert!(line.bus_stats().unwrap().timeouts >= 2);
    // All the while the HMI kept commanding the drive, every 50 ms with a rolling counter.
    let mut counters = Vec::new();
    while let Ok(f) = from_hmi.try_recv() {
        if let Ok(filmline::can::Message::DriveCmd { counter, .. }) = filmline::can::decode(&f) {
            counters.push(counter);
        }
    }
    assert!(counters.len() >= 10, "{counters:?}");
    assert!(counters.windows(2).all(|w| (w[0] + 1) % 16 == w[1]), "{counters:?}");
}

/// A gauge is judged by when its heartbeats arrived, not when the control task reads them (a
/// scan later): heartbeats queued before the gauge died do not keep it alive.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_gauges_heartbeats_count_from_their_arrival_not_from_the_next_tick() {
    use filmline::can::codec::Node;
    use filmline::plant::{Line, LineEvent, ScanStatus};
    let mut w = wired(300, 300);
    for node in [Node::Gauge1, Node::Gauge2] {
        w.to_hmi
            .send(filmline::can::encode(&filmline::can::Message::Heartbeat { node, state: 1 }).unwrap())
            .await
            .unwrap();
    }
    // Both gauges die; the next tick comes well past the heartbeat timeout.
    tokio::time::sleep(Duration::from_millis(450)).await;
    let mut ev = Vec::new();
    w.line.advance(15.0, &mut ev);
    let faulty = ev.iter().filter(|e| matches!(e, LineEvent::Scan { status: ScanStatus::Fault, .. })).count();
    assert_eq!(faulty, 2, "{ev:?}");
}

/// A gauge babbling lanes between two ticks, at bus rate, does not crowd the drive's statuses
/// out (they have their own queue: the drive stays heard), and of one scan no more lanes are
/// queued than its readings.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_flood_of_lanes_does_not_crowd_out_the_drive() {
    use filmline::plant::{Line, LineEvent};
    let mut w = wired(300, 60_000);
    let lane = |scan_id: u8| {
        filmline::can::encode(&filmline::can::Message::Lane {
            gauge: filmline::plant::GaugeId::Thick,
            scan_id,
            lane: 3,
            lanes: 32,
            thickness_um: 1040.0,
            valid: true,
        })
        .unwrap()
    };
    // 200 lanes of one scan: its 64 readings are queued, the rest counted.
    for _ in 0..200 {
        w.to_hmi.send(lane(9)).await.unwrap();
    }
    tokio::time::sleep(Duration::from_millis(100)).await;
    let mut ev = Vec::new();
    w.line.advance(15.0, &mut ev);
    let lanes = ev.iter().filter(|e| matches!(e, LineEvent::Lane { .. })).count();
    assert_eq!((lanes, w.stats.counts().bad_frames), (64, 136), "{:?}", w.stats.counts());
    // 80 000 lanes of ever new scans (more than the gauges' queue holds), statuses between.
    let mut counter = 0u8;
    for k in 0..80_000u32 {
        w.to_hmi.send(lane(10u8.wrapping_add((k / 64) as u8))).await.unwrap();
        if k % 4000 == 0 {
            w.to_hmi.send(drive_status(counter, 30.0)).await.unwrap();
            counter = (counter + 1) & 0x0F;
        }
    }
    // Statuses on, every 50 ms, past the drive's timeout.
    for _ in 0..10 {
        w.to_hmi.send(drive_status(counter, 30.0)).await.unwrap();
        counter = (counter + 1) & 0x0F;
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let mut ev = Vec::new();
    w.line.advance(15.0, &mut ev);
    assert!(
        !ev.iter().any(|e| matches!(e, LineEvent::Drive { silent: true, .. })),
        "the drive judged silent: {:?}",
        w.stats.counts()
    );
    assert!(w.stats.counts().dropped > 0, "the flood did not fill the gauges' queue: {:?}", w.stats.counts());
}

/// The HMI's heartbeat goes out while the control task runs, drive heard or not (the gauges
/// listen for it too); no `DriveCmd` before the drive is heard.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_hmi_heartbeat_goes_out_before_any_drive_is_heard() {
    use filmline::can::codec::Node;
    use filmline::plant::Line;
    let mut w = wired(300, 300);
    for _ in 0..8 {
        w.line.keepalive();
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let mut heartbeats = 0;
    while let Ok(f) = w.from_hmi.try_recv() {
        match filmline::can::decode(&f) {
            Ok(filmline::can::Message::Heartbeat { node: Node::Hmi, .. }) => heartbeats += 1,
            other => panic!("nothing else before the drive is heard: {other:?}"),
        }
    }
    assert!(heartbeats >= 1, "one every 500 ms");
}

/// Only a scan frame that decodes (and was queued for the control task) ticks the runtime: a
/// 0x311 of the wrong length is counted as bad, not a scan, and a scan frame received twice
/// ticks it once.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn only_a_decodable_scan_frame_ticks_the_runtime() {
    use filmline::plant::{GaugeId, Line, ScanStatus};
    let mut w = wired(300, 300);
    let scans = w.line.scan_signal().unwrap();
    w.to_hmi.send(filmline::can::Frame { id: 0x311, len: 4, data: [0; 8] }).await.unwrap();
    tokio::time::sleep(Duration::from_millis(100)).await;
    assert_eq!(*scans.borrow(), 0, "a broken frame is no scan");
    let scan = filmline::can::Message::Scan {
        gauge: GaugeId::Thick,
        scan_id: 1,
        mean_um: 1000.0,
        valid_lanes: 32,
        status: ScanStatus::Ok,
    };
    w.to_hmi.send(filmline::can::encode(&scan).unwrap()).await.unwrap();
    tokio::time::sleep(Duration::from_millis(100)).await;
    assert_eq!(*scans.borrow(), 1);
    // The same scan frame again (received twice): no second tick, no second scan, counted.
    w.to_hmi.send(filmline::can::encode(&scan).unwrap()).await.unwrap();
    tokio::time::sleep(Duration::from_millis(100)).await;
    assert_eq!(*scans.borrow(), 1, "a repeated scan ticked the runtime");
    let mut ev = Vec::new();
    w.line.advance(15.0, &mut ev);
    let scans_seen = ev.iter().filter(|e| matches!(e, filmline::plant::LineEvent::Scan { scan_id: 1, .. })).count();
    assert_eq!(scans_seen, 1, "{ev:?}");
    assert_eq!((w.stats.counts().bad_frames, w.stats.counts().counter_errors), (1, 1));
    // The next scan (its own id) ticks it.
    let next = filmline::can::Message::Scan {
        gauge: GaugeId::Thick,
        scan_id: 2,
        mean_um: 1000.0,
        valid_lanes: 32,
        status: ScanStatus::Ok,
    };
    w.to_hmi.send(filmline::can::encode(&next).unwrap()).await.unwrap();
    tokio::time::sleep(Duration::from_millis(100)).await;
    assert_eq!(*scans.borrow(), 2);
}

/// Traffic the control task does not act on (another node's ids, heartbeats), however much of
/// it comes between two ticks, is not queued for it: it cannot crowd out a gauge-1 scan or a
/// drive fault. A lane of a scan wider than any gauge's (or past its scan's width) is a bad frame.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_flood_of_other_traffic_crowds_out_no_scan_or_drive_fault() {
    use filmline::can::{Message, encode};
    use filmline::plant::{GaugeId, Line, LineEvent, ScanStatus};
    // A drive timeout longer than the flood takes to send on a loaded machine: the fault is
    // judged in sequence, not after a silence.
    let mut w = wired(60_000, 60_000);
    let scans = w.line.scan_signal().unwrap();
    w.to_hmi.send(drive_status(0, 30.0)).await.unwrap();
    w.to_hmi.send(drive_status(1, 30.0)).await.unwrap();
    // More than the queue holds (65 536), of an id no message has, between two ticks.
    for _ in 0..70_000 {
        w.to_hmi.send(filmline::can::Frame { id: 0x7F0, len: 0, data: [0; 8] }).await.unwrap();
    }
    for (lane, lanes) in [(0, 65_535), (40, 32), (0, 0)] {
        let m = Message::Lane { gauge: GaugeId::Thick, scan_id: 1, lane, lanes, thickness_um: 1000.0, valid: true };
        w.to_hmi.send(encode(&m).unwrap()).await.unwrap();
    }
    let fault =
        Message::DriveStatus { counter: 2, ready: false, fault: true, actual_speed_m_per_min: 30.0, fault_code: 7 };
    w.to_hmi.send(encode(&fault).unwrap()).await.unwrap();
    let scan =
        Message::Scan { gauge: GaugeId::Thick, scan_id: 1, mean_um: 1000.0, valid_lanes: 32, status: ScanStatus::Ok };
    w.to_hmi.send(encode(&scan).unwrap()).await.unwrap();
    tokio::time::sleep(Duration::from_millis(300)).await;
    assert_eq!(*scans.borrow(), 1, "the scan was crowded out: {:?}", w.stats.counts());
    let mut ev = Vec::new();
    w.line.advance(15.0, &mut ev);
    assert!(ev.iter().any(|e| matches!(e, LineEvent::Drive { fault: Some(7), ready: false, .. })), "{ev:?}");
    assert!(ev.iter().any(|e| matches!(e, LineEvent::Scan { scan_id: 1, .. })), "{ev:?}");
    assert!(!ev.iter().any(|e| matches!(e, LineEvent::Lane { .. })), "a lane past its scan's width: {ev:?}");
    let c = w.stats.counts();
    assert_eq!((c.dropped, c.bad_frames), (0, 70_003), "{c:?}");
}

/// The simulated drive: not ready before the first command, watchdog trip after 500 ms of
/// silence (speed held, Fault with its code), recovery only on a new Enable edge.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_drive_watchdog_trips_on_silence_and_needs_an_enable_edge() {
    use filmline::can::{Message, decode, encode};
    let (addr, _hub, _stop) = start_hub().await;
    let url = format!("socketcand://{addr}/vcan0");
    let cfg = filmline::config::Config::shipped().unwrap();
    let sim = filmline::plant::sim::SimLine::new(cfg.sim).unwrap();
    let port = filmline::can::bus::open(&url).await.unwrap();
    let node_stats = port.stats.clone();
    let (_node_stop, rx) = watch::channel(false);
    tokio::spawn(filmline::plant::can_node::run(sim, port, 10.0, Duration::from_millis(500), rx));
    let mut me = filmline::can::bus::open(&url).await.unwrap();
    // Latest DriveStatus seen within `ms`.
    async fn status(me: &mut filmline::can::bus::Port, ms: u64) -> (bool, bool, u8) {
        let mut last = None;
        let end = tokio::time::Instant::now() + Duration::from_millis(ms);
        while let Ok(Some(f)) = tokio::time::timeout_at(end, me.rx.recv()).await {
            if let Ok(Message::DriveStatus { ready, fault, fault_code, .. }) = decode(&f) {
                last = Some((ready, fault, fault_code));
            }
        }
        last.expect("no DriveStatus")
    }
    assert_eq!(status(&mut me, 300).await, (false, false, 0), "not ready before the first command");
    let mut counter = 0u8;
    let mut send = |enable: bool| {
        let f = encode(&Message::DriveCmd { counter, enable, speed_setpoint_m_per_min: 31.0 }).unwrap();
        counter = (counter + 1) % 16;
        f
    };
    for _ in 0..6 {
        me.tx.send(send(true)).await.unwrap();
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert_eq!(status(&mut me, 150).await, (true, false, 0));
    // Silence: the watchdog trips.
    assert_eq!(status(&mut me, 900).await, (false, true, filmline::plant::can_node::FAULT_WATCHDOG));
    // Commands again, from a sender whose counter starts elsewhere (an HMI restarted): after
    // the silence the drive takes them as a new sequence, not as counter errors. Enable still
    // on: no edge, still tripped.
    for _ in 0..6 {
        let _ = send(true);
    }
    for _ in 0..4 {
        me.tx.send(send(true)).await.unwrap();
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert!(status(&mut me, 150).await.1, "an Enable edge is needed");
    assert_eq!(node_stats.counts().counter_errors, 0, "a new sender's first command refused");
    // Off, then on: recovered.
    for enable in [false, false, true, true, true] {
        me.tx.send(send(enable)).await.unwrap();
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert_eq!(status(&mut me, 150).await, (true, false, 0));
    // Commanded with Enable off: it holds and is not ready (as the simulated line says), and is
    // ready again once enabled.
    for _ in 0..6 {
        me.tx.send(send(false)).await.unwrap();
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert_eq!(status(&mut me, 100).await, (false, false, 0), "a disabled drive reported ready");
    for _ in 0..4 {
        me.tx.send(send(true)).await.unwrap();
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert_eq!(status(&mut me, 150).await, (true, false, 0));
}

/// A restarted hub (or gateway) is reconnected to: while it is gone the port says
/// `disconnected` and counts what could not be sent, never queueing it for later; afterwards
/// frames flow again both ways.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_restarted_hub_is_reconnected_and_nothing_stale_is_sent_after() {
    use filmline::can::bus::Port;
    use filmline::can::codec::{Frame, Node};
    let (addr, _, stop) = start_hub().await;
    let url = format!("socketcand://{addr}/can0");
    let mut a = filmline::can::bus::open(&url).await.unwrap();
    let mut b = filmline::can::bus::open(&url).await.unwrap();
    let hb = |state| filmline::can::encode(&filmline::can::Message::Heartbeat { node: Node::Hmi, state }).unwrap();
    async fn until(what: &str, cond: impl Fn() -> bool) {
        for _ in 0..100 {
            if cond() {
                return;
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        panic!("timed out waiting for {what}");
    }
    // The hub subscribes a new client shortly after its handshake: send until one arrives.
    async fn relay(from: &Port, to: &mut Port, f: Frame) -> Frame {
        for _ in 0..30 {
            from.tx.send(f).await.unwrap();
            if let Ok(got) = tokio::time::timeout(Duration::from_millis(100), to.rx.recv()).await {
                return got.unwrap();
            }
        }
        panic!("no frame relayed");
    }
    assert_eq!(relay(&a, &mut b, hb(1)).await, hb(1));

    stop.send(true).unwrap();
    until("a disconnected", || a.stats.counts().disconnected).await;
    until("b disconnected", || b.stats.counts().disconnected).await;
    assert!(a.stats.counts().last_error.is_some_and(|e| e.contains("closed")), "{:?}", a.stats.counts());
    // A gateway that accepts but never answers the handshake: the port stays in its connect
    // attempt, and what is sent meanwhile is dropped and counted there, not queued for later.
    let silent = bind(&addr).await;
    let hold = tokio::spawn(async move {
        let mut held = Vec::new();
        while let Ok((sock, _)) = silent.accept().await {
            held.push(sock);
        }
    });
    tokio::time::sleep(Duration::from_millis(400)).await; // past the first back-off: connecting
    let before = a.stats.counts().dropped;
    for _ in 0..10 {
        a.tx.send(hb(2)).await.unwrap();
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    // Within a second, not after the 5 s handshake timeout.
    assert!(a.stats.counts().disconnected);
    for _ in 0..20 {
        if a.stats.counts().dropped >= before + 10 {
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert!(
        a.stats.counts().dropped >= before + 10,
        "frames queued during the connect attempt: {:?}",
        a.stats.counts()
    );
    hold.abort();
    let _ = hold.await;

    let (_, _, _stop2) = start_hub_at(&addr).await;
    until("both reconnected", || {
        let (ca, cb) = (a.stats.counts(), b.stats.counts());
        !ca.disconnected && !cb.disconnected && ca.reconnects == 1 && cb.reconnects == 1
    })
    .await;
    // What b still holds is hb(1) repeats from before the restart, never the dropped hb(2).
    tokio::time::sleep(Duration::from_millis(200)).await;
    while let Ok(f) = b.rx.try_recv() {
        assert_eq!(f, hb(1), "a frame sent while disconnected arrived after the reconnection");
    }
    assert_eq!(relay(&a, &mut b, hb(3)).await, hb(3));
    while a.rx.try_recv().is_ok() {}
    assert_eq!(relay(&b, &mut a, hb(4)).await, hb(4));
}

/// The HMI on a bus whose hub restarts: the `can_bus` alarm is raised while it is gone, both
/// the HMI and the line node reconnect by themselves, the alarm clears and drive status flows
/// again; the loops stay as the operator left them (here MAN).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_hmi_raises_the_bus_alarm_and_reconnects_after_a_hub_restart() {
    let speedup = 150.0;
    let (addr, _, hub_stop) = start_hub().await;
    let url = format!("socketcand://{addr}/vcan0");
    let (_line_stop, _line_task) = start_line(&url, speedup).await;
    let t = start_hmi(&url, speedup).await;
    t.wait_line(60.0).await;
    assert!(t.status().await["line"]["ready"].as_bool().unwrap());

    hub_stop.send(true).unwrap();
    let alarm = |s: &serde_json::Value| s["alarms"].as_array().unwrap().iter().find(|a| a["id"] == "can_bus").cloned();
    let mut raised = None;
    for _ in 0..100 {
        tokio::time::sleep(Duration::from_millis(20)).await;
        let s = t.status().await;
        if let Some(a) = alarm(&s).filter(|a| a["state"] == "active_unacked") {
            assert!(s["line"]["bus"]["disconnected"].as_bool().unwrap(), "{}", s["line"]);
            raised = Some(a);
            break;
        }
    }
    let raised = raised.expect("no can_bus alarm within 2 s of the hub going away");
    assert!(raised["message"].as_str().unwrap().contains("reconnecting"), "{raised}");

    let (_, _, _hub2) = start_hub_at(&addr).await;
    let mut back = false;
    for _ in 0..150 {
        tokio::time::sleep(Duration::from_millis(40)).await;
        let s = t.status().await;
        let bus = &s["line"]["bus"];
        if !bus["disconnected"].as_bool().unwrap()
            && s["line"]["ready"].as_bool().unwrap()
            && alarm(&s).is_some_and(|a| a["state"] == "cleared_unacked")
        {
            assert_eq!(bus["reconnects"], 1, "{bus}");
            assert_eq!(s["loops"]["inner"]["mode"], "MAN");
            back = true;
            break;
        }
    }
    assert!(back, "not reconnected within 6 s: {}", t.status().await["line"]);
    let m = reqwest::get(t.url("/metrics")).await.unwrap().text().await.unwrap();
    assert!(m.contains("filmline_can_reconnects_total 1"), "{m}");
    t.stop().await;
}

/// A drive not heard from yet is given its timeout to speak, like a gauge: the first scan may
/// come before the first `DriveStatus` (no spurious drive alarm at start-up); after the timeout
/// it is reported silent.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_drive_never_heard_is_silent_only_after_its_timeout() {
    use filmline::plant::{Line, LineEvent};
    let Wired { mut line, to_hmi: _to_hmi, from_hmi: _from_hmi, .. } = wired(400, 400);
    let silent = |ev: &[LineEvent]| ev.iter().any(|e| matches!(e, LineEvent::Drive { ready: false, silent: true, .. }));
    let mut ev = Vec::new();
    line.advance(15.0, &mut ev);
    assert!(!silent(&ev), "reported silent at once: {ev:?}");
    tokio::time::sleep(Duration::from_millis(600)).await;
    ev.clear();
    line.advance(15.0, &mut ev);
    assert!(silent(&ev), "not reported after its timeout: {ev:?}");
}

/// A restart of the HMI on a CAN line: the drive's watchdog trips while the HMI is away, so the
/// saved modes are not put back (the next sample would shed them) and no loop leaves MAN until
/// an operator has reset the drive.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_restart_while_the_drive_tripped_resumes_nothing_until_it_is_reset() {
    let speedup = 150.0;
    let (addr, _hub, _hub_stop) = start_hub().await;
    let url = format!("socketcand://{addr}/vcan0");
    let (_line_stop, _line_task) = start_line(&url, speedup).await;
    let t = start_hmi(&url, speedup).await;
    t.wait_line(60.0).await;
    let (st, v) = put_mode(&t, "inner", "AUTO").await;
    assert_eq!(st, StatusCode::OK, "{v}");
    t.wait_line(60.0).await;
    let dir = t.stop().await;
    // Longer than the node's watchdog (3 s): it trips.
    tokio::time::sleep(Duration::from_millis(4000)).await;
    let t = start_hmi_in(dir, &url, speedup).await;
    let e = t
        .event_where("mode", |e| {
            e["message"]
                == "saved modes (outer MAN, inner AUTO) not resumed after restart (the cast-drum drive is not ready)"
        })
        .await;
    assert_eq!(e["kind"], "mode");
    let s = t.status().await;
    assert_eq!(s["loops"]["inner"]["mode"], "MAN", "{}", s["loops"]["inner"]);
    assert_eq!(s["loops"]["inner"]["permitted_modes"], json!(["MAN"]), "nothing offered but MAN: {}", s["line"]);
    let why = s["loops"]["inner"]["refused_modes"].as_array().unwrap();
    assert!(
        why.iter().any(|r| r["mode"] == "AUTO" && r["reason"] == "the cast-drum drive is not ready (reset it first)"),
        "{why:?}"
    );
    let (st, v) = t.put("/api/v1/loops/inner/mode", json!({"mode": "AUTO"})).await;
    assert_eq!(st, StatusCode::CONFLICT, "{v}");
    assert!(v["error"]["message"].as_str().unwrap().contains("drive is not ready"), "{v}");
    // Reset by an operator: the drive is ready again and AUTO is accepted.
    let (st, v) = t.call(&t.token, reqwest::Method::POST, "/api/v1/line/drive-reset", Some(json!({}))).await;
    assert_eq!(st, StatusCode::OK, "{v}");
    let mut ready = false;
    for _ in 0..100 {
        tokio::time::sleep(Duration::from_millis(50)).await;
        if t.status().await["line"]["ready"] == true {
            ready = true;
            break;
        }
    }
    assert!(ready, "drive not ready after the reset");
    let (st, v) = put_mode(&t, "inner", "AUTO").await;
    assert_eq!(st, StatusCode::OK, "{v}");
    t.stop().await;
}

/// Opening the line commands no speed change: no `DriveCmd` before the drive is heard (the
/// controller's commands dropped), then the speed it reports, until the controller commands one.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn opening_the_line_commands_the_speed_the_drive_reports() {
    use filmline::plant::{Line, LineCommand};
    let Wired { mut line, to_hmi, mut from_hmi, .. } = wired(500, 1500);
    let commands = drive_commands;
    // The controller knows no better than its start value yet: dropped, nothing sent.
    line.command(LineCommand::Speed { m_per_min: 30.0 });
    tokio::time::sleep(Duration::from_millis(200)).await;
    assert_eq!(commands(&mut from_hmi), Vec::<f64>::new(), "a command before the drive was heard");
    // Two statuses in sequence: a drive is heard from the second.
    for counter in [0, 1] {
        to_hmi.send(drive_status(counter, 41.5)).await.unwrap();
    }
    tokio::time::sleep(Duration::from_millis(100)).await;
    // Heard by the line, not yet by the control task: its command (from its start value) is
    // still dropped.
    line.command(LineCommand::Speed { m_per_min: 30.0 });
    tokio::time::sleep(Duration::from_millis(100)).await;
    let held = commands(&mut from_hmi);
    assert!(!held.is_empty() && held.iter().all(|v| (v - 41.5).abs() < 0.01), "{held:?}");
    // Once the control task has taken the drive's status, its commands go out.
    let mut ev = Vec::new();
    line.advance(15.0, &mut ev);
    line.command(LineCommand::Speed { m_per_min: 40.9 });
    tokio::time::sleep(Duration::from_millis(200)).await;
    let after = commands(&mut from_hmi);
    assert!(after.last().is_some_and(|v| (v - 40.9).abs() < 0.01), "{after:?}");
}

/// The line and the HMI started again together, with a drive that reports itself not ready (no
/// fault) for a while after the HMI's first command, as one starting up may: the restart waits
/// for it and puts the saved modes back, with no drive alarm for the wait.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_cold_start_waits_for_a_drive_that_is_starting_and_resumes() {
    use filmline::can::{Message, encode};
    let speedup = 10.0;
    let (addr, _hub, _hub_stop) = start_hub().await;
    let url = format!("socketcand://{addr}/vcan0");
    let (line_stop, line_task) = start_line(&url, speedup).await;
    let t = start_hmi(&url, speedup).await;
    t.wait_line(30.0).await;
    let (st, v) = put_mode(&t, "inner", "AUTO").await;
    assert_eq!(st, StatusCode::OK, "{v}");
    t.wait_line(15.0).await;
    let dir = t.stop().await;
    let _ = line_stop.send(true);
    let _ = line_task.await;
    // The gauges as a node, and a drive that is ready 2.5 s (two scans here) after the first
    // command it hears.
    let gauges = Nodes { drive: false, gauge1: true, gauge2: true };
    let (_gauge_stop, _gauge_task) = start_nodes(&url, speedup, gauges).await;
    let mut drive = filmline::can::bus::open(&url).await.unwrap();
    let stopped = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let stop_it = stopped.clone();
    let drive_task = tokio::spawn(async move {
        let mut first_cmd: Option<std::time::Instant> = None;
        let mut counter = 0u8;
        loop {
            let ready = first_cmd.is_some_and(|t| t.elapsed() > Duration::from_millis(2500))
                && !stop_it.load(std::sync::atomic::Ordering::Relaxed);
            let m = Message::DriveStatus { counter, ready, fault: false, actual_speed_m_per_min: 30.0, fault_code: 0 };
            counter = (counter + 1) % 16;
            if drive.tx.send(encode(&m).unwrap()).await.is_err() {
                break;
            }
            while let Ok(f) = drive.rx.try_recv() {
                if f.id == 0x200 {
                    first_cmd.get_or_insert_with(std::time::Instant::now);
                }
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    });
    let t = start_hmi_in(dir, &url, speedup).await;
    t.event_where("mode", |e| e["message"].as_str().unwrap_or("").starts_with("resumed after restart")).await;
    let s = t.status().await;
    assert_eq!(s["loops"]["inner"]["mode"], "AUTO", "{}", s["loops"]["inner"]);
    let alarms = s["alarms"].as_array().unwrap();
    assert!(
        !alarms.iter().any(|a| a["id"] == "drive_fault"),
        "a drive alarm for a drive that was starting: {alarms:?}"
    );
    // Once it has been ready, a drive that stops being so (an interlock, no fault bit) is alarmed
    // at once, and the loop shed.
    stopped.store(true, std::sync::atomic::Ordering::Relaxed);
    t.status_until("drive alarm within two scans of the drive dropping ready", Duration::from_secs(4), |s| {
        s["alarms"].as_array().unwrap().iter().any(|a| a["id"] == "drive_fault") && s["loops"]["inner"]["mode"] == "MAN"
    })
    .await;
    t.stop().await;
    drive_task.abort();
}

/// A drive that reports a fault for a moment and is ready again before the next tick (statuses
/// every 50 ms, ticks every scan): the loops are shed and the drive alarm is raised all the same.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_drive_fault_shorter_than_a_scan_is_alarmed_and_sheds() {
    use filmline::can::{Message, encode};
    use std::sync::atomic::{AtomicBool, Ordering};
    let speedup = 5.0; // a tick every 3 s
    let (addr, _hub, _hub_stop) = start_hub().await;
    let url = format!("socketcand://{addr}/vcan0");
    let gauges = Nodes { drive: false, gauge1: true, gauge2: true };
    let (_gauge_stop, _gauge_task) = start_nodes(&url, speedup, gauges).await;
    let mut drive = filmline::can::bus::open(&url).await.unwrap();
    let faulted = Arc::new(AtomicBool::new(false));
    let fault_now = faulted.clone();
    let drive_task = tokio::spawn(async move {
        let mut counter = 0u8;
        loop {
            let fault = fault_now.load(Ordering::Relaxed);
            let m = Message::DriveStatus {
                counter,
                ready: !fault,
                fault,
                actual_speed_m_per_min: 30.0,
                fault_code: if fault { 7 } else { 0 },
            };
            counter = (counter + 1) % 16;
            if drive.tx.send(encode(&m).unwrap()).await.is_err() {
                break;
            }
            while drive.rx.try_recv().is_ok() {}
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    });
    let t = start_hmi(&url, speedup).await;
    t.wait_line(30.0).await;
    let (st, v) = put_mode(&t, "inner", "AUTO").await;
    assert_eq!(st, StatusCode::OK, "{v}");
    // Just after a tick: the fault lasts 400 ms of the 3 s to the next one.
    let t0 = t.status().await["tick"].as_u64().unwrap();
    t.status_until("the next tick", Duration::from_secs(10), |s| s["tick"].as_u64().unwrap() > t0).await;
    faulted.store(true, Ordering::Relaxed);
    tokio::time::sleep(Duration::from_millis(400)).await;
    faulted.store(false, Ordering::Relaxed);
    t.status_until("drive alarm and a shed after a fault between ticks", Duration::from_secs(10), |s| {
        s["alarms"].as_array().unwrap().iter().any(|a| a["id"] == "drive_fault") && s["loops"]["inner"]["mode"] == "MAN"
    })
    .await;
    t.stop().await;
    drive_task.abort();
}

/// Scans come seconds apart in real time (here 3.75 s, speed-up 4): between them the HMI still
/// commands the drive every 50 ms, so a drive watchdog shorter than a scan (1 s) never trips.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_drive_is_commanded_between_scans_seconds_apart() {
    let speedup = 4.0;
    let (addr, _hub, _hub_stop) = start_hub().await;
    let url = format!("socketcand://{addr}/vcan0");
    let base = filmline::config::parse_table(filmline::config::DEFAULT_TOML).unwrap();
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios/nominal.toml");
    let s = filmline::scenario::Scenario::load(&path, &base).unwrap();
    let sim = filmline::plant::sim::SimLine::new(s.config.sim.clone()).unwrap();
    let port = filmline::can::bus::open(&url).await.unwrap();
    let (_stop, rx) = watch::channel(false);
    let watchdog = Duration::from_secs(1);
    let _node = tokio::spawn(filmline::plant::can_node::run_nodes(sim, port, Nodes::ALL, speedup, watchdog, rx));
    let t = start_hmi(&url, speedup).await;
    // Three scan periods.
    tokio::time::sleep(Duration::from_millis(11_500)).await;
    let s = t.status().await;
    assert!(s["line"]["ready"].as_bool().unwrap(), "{}", s["line"]);
    let alarms = s["alarms"].as_array().unwrap();
    assert!(!alarms.iter().any(|a| a["id"] == "drive_fault"), "the drive tripped between scans: {alarms:?}");
    t.stop().await;
}

/// A drive heard, then silent past its timeout: nothing more is commanded to it (its watchdog
/// acts, and one that comes back is not started by a stale command) until it is heard again,
/// at the speed it then reports.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn nothing_is_commanded_to_a_drive_gone_silent_until_it_is_heard_again() {
    use filmline::plant::{Line, LineCommand};
    let Wired { mut line, to_hmi, mut from_hmi, .. } = wired(300, 60_000);
    let mut counter = 0u8;
    let mut status = |speed: f64| {
        let f = drive_status(counter, speed);
        counter = (counter + 1) % 16;
        f
    };
    let commands = drive_commands;
    let mut ev = Vec::new();
    to_hmi.send(status(33.0)).await.unwrap();
    to_hmi.send(status(33.0)).await.unwrap();
    tokio::time::sleep(Duration::from_millis(100)).await;
    line.advance(15.0, &mut ev);
    line.command(LineCommand::Speed { m_per_min: 34.0 });
    tokio::time::sleep(Duration::from_millis(150)).await;
    assert!(commands(&mut from_hmi).last().is_some_and(|v| (v - 34.0).abs() < 0.01));
    // Silent past the timeout, with no tick in between (a scan lasts 15 s in real time): the
    // sender stops by itself.
    tokio::time::sleep(Duration::from_millis(450)).await;
    line.keepalive();
    let _ = commands(&mut from_hmi);
    tokio::time::sleep(Duration::from_millis(300)).await;
    line.keepalive();
    assert_eq!(commands(&mut from_hmi), Vec::<f64>::new(), "commands to a silent drive");
    // Heard again, standing still, still before the next tick: commanded what it reports, not
    // the 34 it had.
    to_hmi.send(status(0.0)).await.unwrap();
    to_hmi.send(status(0.0)).await.unwrap();
    tokio::time::sleep(Duration::from_millis(200)).await;
    let back = commands(&mut from_hmi);
    assert!(!back.is_empty() && back.iter().all(|v| v.abs() < 0.01), "{back:?}");
    // The next tick learns of the silence first, then of the drive as it is now.
    ev.clear();
    line.advance(15.0, &mut ev);
    let drive: Vec<(bool, bool)> = ev
        .iter()
        .filter_map(|e| match e {
            filmline::plant::LineEvent::Drive { ready, silent, .. } => Some((*ready, *silent)),
            _ => None,
        })
        .collect();
    assert_eq!(drive, [(false, true), (true, false)], "the silence first, then the drive back");
    // A command the task works out from that goes out again.
    line.command(LineCommand::Speed { m_per_min: 0.6 });
    tokio::time::sleep(Duration::from_millis(150)).await;
    assert!(commands(&mut from_hmi).last().is_some_and(|v| (v - 0.6).abs() < 0.01));
}

/// A healthy drive (a status every 50 ms, counter in sequence) has every status after the first
/// (which primes the counter check) reach the runtime, however short the timeout: none is taken
/// for a drive heard afresh. (The priming time was never cleared once the drive was confirmed,
/// so 500 ms on one status was dropped to prime again, and with a timeout under about 100 ms
/// the sender judged a healthy drive silent.)
#[tokio::test(start_paused = true)]
async fn every_status_of_a_healthy_drive_after_the_first_reaches_the_runtime() {
    use filmline::plant::{Line, LineEvent};
    let Wired { mut line, to_hmi, from_hmi: _from_hmi, stats } = wired(90, 60_000);
    for k in 0..40u8 {
        to_hmi.send(drive_status(k % 16, 33.0)).await.unwrap();
        tokio::time::sleep(Duration::from_millis(50)).await;
        line.keepalive();
    }
    let mut ev = Vec::new();
    line.advance(15.0, &mut ev);
    let drive: Vec<bool> =
        ev.iter().filter_map(|e| if let LineEvent::Drive { silent, .. } = e { Some(*silent) } else { None }).collect();
    assert_eq!(drive.len(), 39, "{:?}", stats.counts());
    assert!(drive.iter().all(|silent| !silent), "a healthy drive judged silent: {ev:?}");
    assert_eq!((stats.counts().timeouts, stats.counts().counter_errors), (0, 0), "{:?}", stats.counts());
}

/// A drive whose controller froze and resends one frame (its counter never moves) is silent:
/// only statuses that keep the counter's continuity show it alive.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_drive_resending_one_frame_is_judged_silent() {
    use filmline::plant::{Line, LineEvent};
    let Wired { mut line, to_hmi, mut from_hmi, stats } = wired(300, 60_000);
    let frame = |counter: u8| drive_status(counter, 33.0);
    for k in 0..4 {
        to_hmi.send(frame(k)).await.unwrap();
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let mut ev = Vec::new();
    line.advance(15.0, &mut ev);
    // Frozen: the same frame, counter 3, every 50 ms for 0.6 s.
    for _ in 0..12 {
        to_hmi.send(frame(3)).await.unwrap();
        tokio::time::sleep(Duration::from_millis(50)).await;
        line.keepalive();
    }
    while from_hmi.try_recv().is_ok() {}
    tokio::time::sleep(Duration::from_millis(150)).await;
    let sent = drive_commands(&mut from_hmi).len();
    assert_eq!(sent, 0, "still commanding a frozen drive");
    ev.clear();
    line.advance(15.0, &mut ev);
    assert!(ev.iter().any(|e| matches!(e, LineEvent::Drive { ready: false, silent: true, .. })), "{ev:?}");
    assert!(stats.counts().counter_errors >= 6, "{:?}", stats.counts());
}

/// Two controllers on one drive: a `DriveCmd` this HMI did not send is counted and flags the
/// bus (the runtime alarms it), while its own commands echoed back by a gateway are not.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_drive_command_from_another_controller_is_told_from_our_own_echoed() {
    use filmline::plant::Line;
    let Wired { mut line, to_hmi, mut from_hmi, stats } = wired(5000, 5000);
    for counter in [0, 1] {
        to_hmi.send(drive_status(counter, 41.5)).await.unwrap();
    }
    // A gateway echoing everything we send, for a second (more than one turn of the counter).
    let mut echoed = 0;
    let until = tokio::time::Instant::now() + Duration::from_millis(1000);
    while tokio::time::Instant::now() < until {
        line.advance(0.0, &mut Vec::new()); // the control task is alive
        while let Ok(f) = from_hmi.try_recv() {
            if f.id == 0x200 {
                to_hmi.send(f).await.unwrap();
                echoed += 1;
            }
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    tokio::time::sleep(Duration::from_millis(100)).await;
    assert!(echoed >= 10, "only {echoed} commands sent");
    let c = stats.counts();
    assert_eq!((c.foreign_drive_cmds, c.drive_commanded_elsewhere), (0, false), "our own echo taken for another's");
    // A corrupted frame on the command's id is a CRC error, not a controller.
    let mut bad = filmline::can::encode(&filmline::can::Message::DriveCmd {
        counter: 2,
        enable: true,
        speed_setpoint_m_per_min: 12.5,
    })
    .unwrap();
    bad.data[0] ^= 0xFF;
    to_hmi.send(bad).await.unwrap();
    tokio::time::sleep(Duration::from_millis(100)).await;
    assert_eq!(stats.counts().foreign_drive_cmds, 0, "a corrupted frame taken for a controller");
    // Another controller's command (its own counter and speed).
    let foreign = filmline::can::Message::DriveCmd { counter: 3, enable: true, speed_setpoint_m_per_min: 12.5 };
    to_hmi.send(filmline::can::encode(&foreign).unwrap()).await.unwrap();
    tokio::time::sleep(Duration::from_millis(100)).await;
    let c = stats.counts();
    assert_eq!((c.foreign_drive_cmds, c.drive_commanded_elsewhere), (1, true));
    // It stops: the flag goes after its hold, the count stays.
    tokio::time::sleep(filmline::can::bus::FOREIGN_HOLD).await;
    let c = stats.counts();
    assert_eq!((c.foreign_drive_cmds, c.drive_commanded_elsewhere), (1, false));
    // Another controller sending exactly what we send (the speed the drive holds, its counter
    // in step with ours): each of our frames comes back twice, our echo and its copy. An echo
    // matches one frame of ours once, so the second is another controller's.
    let until = tokio::time::Instant::now() + Duration::from_millis(300);
    while tokio::time::Instant::now() < until {
        line.advance(0.0, &mut Vec::new());
        while let Ok(f) = from_hmi.try_recv() {
            if f.id == 0x200 {
                to_hmi.send(f).await.unwrap();
                to_hmi.send(f).await.unwrap();
            }
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    tokio::time::sleep(Duration::from_millis(100)).await;
    let c = stats.counts();
    assert!(c.foreign_drive_cmds >= 3 && c.drive_commanded_elsewhere, "identical commands not seen: {c:?}");
}

/// Over a real hub: another controller commanding the drive raises the high alarm
/// `drive_commanded_elsewhere`, counted in `line.bus` and `/metrics`; it clears once that
/// controller is quiet.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn another_controller_on_the_bus_is_alarmed() {
    let speedup = 100.0;
    let (addr, _hub, _hub_stop) = start_hub().await;
    let url = format!("socketcand://{addr}/vcan0");
    let (_line_stop, _line_task) = start_line(&url, speedup).await;
    let t = start_hmi(&url, speedup).await;
    t.wait_line(60.0).await;
    let alarm = |s: &serde_json::Value| {
        s["alarms"].as_array().unwrap().iter().find(|a| a["id"] == "drive_commanded_elsewhere").cloned()
    };
    assert!(alarm(&t.status().await).is_none());
    let other = filmline::can::bus::open(&url).await.unwrap();
    let mut raised = None;
    for k in 0..100u8 {
        let m = filmline::can::Message::DriveCmd { counter: k & 0x0F, enable: true, speed_setpoint_m_per_min: 25.0 };
        other.tx.send(filmline::can::encode(&m).unwrap()).await.unwrap();
        tokio::time::sleep(Duration::from_millis(50)).await;
        let s = t.status().await;
        if let Some(a) = alarm(&s) {
            raised = Some((a, s["line"]["bus"]["foreign_drive_cmds"].as_u64().unwrap()));
            break;
        }
    }
    let (a, n) = raised.expect("no alarm while another controller sent DriveCmd for 5 s");
    assert_eq!((a["severity"].as_str(), a["state"].as_str()), (Some("high"), Some("active_unacked")), "{a}");
    assert!(a["message"].as_str().unwrap().starts_with("another controller sends DriveCmd"), "{a}");
    assert!(n >= 1);
    let metrics = reqwest::get(t.url("/metrics")).await.unwrap().text().await.unwrap();
    assert!(metrics.lines().any(|l| l.starts_with("filmline_can_foreign_drive_commands_total ")), "{metrics}");
    // Quiet again: cleared (unacknowledged) within the hold and a few ticks.
    let mut cleared = false;
    for _ in 0..100 {
        tokio::time::sleep(Duration::from_millis(100)).await;
        if alarm(&t.status().await).is_some_and(|a| a["state"] == "cleared_unacked") {
            cleared = true;
            break;
        }
    }
    assert!(cleared, "still active 10 s after the other controller stopped");
    t.stop().await;
}
