//! The dashboard in headless Chromium against the real server (simulated line, high speed-up),
//! driven over the Chrome DevTools Protocol on the WebSocket client the suite already has.
//!
//! Skips with a message when Chromium is absent, unless `FILMLINE_E2E=require` (as `.ci/run`
//! sets it). Screenshots go to `target/e2e-artifacts/`.

use crate::api::{ADMIN_PW, spawn_app_with, temp_dir, test_config};
use futures_util::{SinkExt, StreamExt};
use serde_json::{Value, json};
use std::path::PathBuf;
use std::time::{Duration, Instant};
use tokio::io::AsyncBufReadExt;

type Ws = tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

struct Browser {
    child: tokio::process::Child,
    ws: Ws,
    next: u64,
    session: String,
    errors: Vec<String>,
    _profile: PathBuf,
}

fn chromium() -> Option<PathBuf> {
    ["/usr/bin/chromium", "/usr/bin/chromium-browser", "/usr/bin/google-chrome"]
        .iter()
        .map(PathBuf::from)
        .find(|p| p.exists())
}

impl Browser {
    async fn launch(exe: &PathBuf) -> Browser {
        let profile = temp_dir("chromium");
        let mut child = tokio::process::Command::new(exe)
            .args([
                "--headless",
                "--no-sandbox",
                "--disable-gpu",
                "--disable-background-networking",
                "--disable-dev-shm-usage",
                "--no-first-run",
                "--remote-debugging-port=0",
                "--window-size=1280,800",
                &format!("--user-data-dir={}", profile.display()),
                "about:blank",
            ])
            .stderr(std::process::Stdio::piped())
            .stdout(std::process::Stdio::null())
            .kill_on_drop(true)
            .spawn()
            .expect("start chromium");
        let mut lines = tokio::io::BufReader::new(child.stderr.take().unwrap()).lines();
        let url = tokio::time::timeout(Duration::from_secs(30), async {
            while let Ok(Some(l)) = lines.next_line().await {
                if let Some(u) = l.split("DevTools listening on ").nth(1) {
                    return u.trim().to_string();
                }
            }
            panic!("chromium did not print its DevTools address");
        })
        .await
        .expect("chromium start timeout");
        // Keep draining stderr so Chromium never blocks on a full pipe.
        tokio::spawn(async move { while let Ok(Some(_)) = lines.next_line().await {} });
        let (ws, _) = tokio_tungstenite::connect_async(url.as_str()).await.expect("devtools ws");
        let mut b = Browser { child, ws, next: 0, session: String::new(), errors: Vec::new(), _profile: profile };
        let t = b.call_browser("Target.createTarget", json!({"url": "about:blank"})).await;
        let target = t["targetId"].as_str().unwrap().to_string();
        let a = b.call_browser("Target.attachToTarget", json!({"targetId": target, "flatten": true})).await;
        b.session = a["sessionId"].as_str().unwrap().to_string();
        b.call("Runtime.enable", json!({})).await;
        b.call("Page.enable", json!({})).await;
        b.call(
            "Emulation.setDeviceMetricsOverride",
            json!({"width": 1280, "height": 800, "deviceScaleFactor": 1, "mobile": false}),
        )
        .await;
        b
    }

    async fn send(&mut self, msg: Value) -> Value {
        self.next += 1;
        let id = self.next;
        let mut msg = msg;
        msg["id"] = id.into();
        self.ws.send(tokio_tungstenite::tungstenite::Message::Text(msg.to_string().into())).await.unwrap();
        loop {
            let m = tokio::time::timeout(Duration::from_secs(30), self.ws.next())
                .await
                .expect("devtools reply")
                .unwrap()
                .unwrap();
            let Ok(text) = m.to_text() else { continue };
            let v: Value = serde_json::from_str(text).unwrap();
            match v["method"].as_str() {
                Some("Runtime.exceptionThrown") => self.errors.push(v["params"]["exceptionDetails"].to_string()),
                Some("Runtime.consoleAPICalled") if v["params"]["type"] == "error" => {
                    self.errors.push(v["params"]["args"].to_string())
                }
                _ => {}
            }
            if v["id"].as_u64() == Some(id) {
                assert!(v["error"].is_null(), "devtools error: {v}");
                return v["result"].clone();
            }
        }
    }
    async fn call_browser(&mut self, method: &str, params: Value) -> Value {
        self.send(json!({"method": method, "params": params})).await
    }
    async fn call(&mut self, method: &str, params: Value) -> Value {
        let s = self.session.clone();
        self.send(json!({"method": method, "params": params, "sessionId": s})).await
    }
    async fn eval(&mut self, expr: &str) -> Value {
        let r = self
            .call("Runtime.evaluate", json!({"expression": expr, "awaitPromise": true, "returnByValue": true}))
            .await;
        assert!(r["exceptionDetails"].is_null(), "{expr}: {}", r["exceptionDetails"]);
        r["result"]["value"].clone()
    }
    async fn wait(&mut self, expr: &str, secs: u64) {
        let t0 = Instant::now();
        while t0.elapsed() < Duration::from_secs(secs) {
            if self.eval(&format!("Boolean({expr})")).await == json!(true) {
                return;
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        // What the page says, for a failure that is not the test's expectation.
        let page = self
            .eval(
                "JSON.stringify({conn: (document.querySelector('#conn') || {}).textContent,
                    errors: [...document.querySelectorAll('.error')].map((e) => e.textContent).filter(Boolean)})",
            )
            .await;
        panic!("timed out waiting for {expr}; the page: {page}");
    }
    async fn goto(&mut self, url: &str) {
        self.call("Page.navigate", json!({"url": url})).await;
        self.wait("document.readyState === 'complete'", 20).await;
    }
    async fn click(&mut self, sel: &str) {
        let ok = self.eval(&format!("(() => {{ const e = document.querySelector({sel:?}); if (!e || e.disabled) return false; e.click(); return true; }})()")).await;
        assert_eq!(ok, json!(true), "cannot click {sel}");
    }
    async fn fill(&mut self, sel: &str, value: &str) {
        self.eval(&format!("(() => {{ const e = document.querySelector({sel:?}); e.value = {value:?}; e.dispatchEvent(new Event('input')); }})()")).await;
    }
    async fn text(&mut self, sel: &str) -> String {
        self.eval(&format!("(document.querySelector({sel:?}) || {{}}).textContent || ''"))
            .await
            .as_str()
            .unwrap_or("")
            .to_string()
    }
    /// Clicks a button that opens the confirmation dialog, then confirms.
    async fn click_confirm(&mut self, sel: &str) {
        self.click(sel).await;
        self.wait("document.querySelector('#confirm').open", 10).await;
        self.click("#confirm-ok").await;
    }
    async fn screenshot(&mut self, name: &str) {
        let r = self.call("Page.captureScreenshot", json!({"format": "png"})).await;
        use base64::Engine;
        let png = base64::engine::general_purpose::STANDARD.decode(r["data"].as_str().unwrap()).unwrap();
        let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("target/e2e-artifacts");
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join(format!("{name}.png")), png).unwrap();
    }
    async fn login(&mut self, base: &str, user: &str, pw: &str) {
        self.goto(base).await;
        self.wait("!document.querySelector('#login-view').hidden || !document.querySelector('#app-view').hidden", 20)
            .await;
        if self.eval("!document.querySelector('#app-view').hidden").await == json!(true) {
            self.click("#logout-btn").await;
            self.wait("!document.querySelector('#login-view').hidden", 10).await;
        }
        self.login_here(user, pw).await;
        self.wait("document.querySelector('#conn').textContent === 'connected'", 20).await;
    }
    /// Signs in from the login form the page shows now (no reload).
    async fn login_here(&mut self, user: &str, pw: &str) {
        self.fill("#login-user", user).await;
        self.fill("#login-pass", pw).await;
        self.click("#login-btn").await;
        self.wait("!document.querySelector('#app-view').hidden", 20).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_dashboard_commissions_the_line_and_handles_faults_in_a_real_browser() {
    let required = std::env::var("FILMLINE_E2E").is_ok_and(|v| v == "require");
    let Some(exe) = chromium() else {
        assert!(!required, "FILMLINE_E2E=require but Chromium is not installed (apt-get install chromium)");
        eprintln!(
            "SKIPPED: browser end-to-end test — Chromium not found (install Debian `chromium`, or set FILMLINE_E2E=require to fail instead)"
        );
        return;
    };
    let dir = temp_dir("e2e");
    let cfg = test_config(&dir, 400.0);
    let t = spawn_app_with(cfg.clone(), dir.clone()).await;
    let operator = "otto";
    t.add_user(operator, "operator").await;
    t.add_user("vera", "viewer").await;
    let base = t.base.clone();
    let mut b = Browser::launch(&exe).await;

    // Log in; the overview shows live values.
    b.login(&base, "admin", ADMIN_PW).await;
    b.wait("document.querySelector('#ov-thin').textContent !== '—'", 20).await;
    b.screenshot("overview").await;
    let t1 = b.eval("window.filmline.snap.t_ms").await.as_i64().unwrap();
    let pv1_t = b.eval("window.filmline.snap.loops.inner.pv_t_ms").await.as_i64().unwrap();
    // A resync on the live socket (the server sends a snapshot to a client that lagged) keeps
    // the status the page has until the fresh one: a control used meanwhile finds it.
    let kept = b
        .eval(
            "window.filmline.ws.onmessage({data: JSON.stringify({type: 'snapshot', t_ms: window.filmline.snap.t_ms})}); \
             window.filmline.snap !== null && window.filmline.connected",
        )
        .await;
    assert_eq!(kept, json!(true), "a resync left the page without a status");
    // A mode not offered says why on the faceplate, not only by a greyed-out button.
    let why = "outer AUTO needs the cascade closed (inner loop in CAS)";
    b.wait(
        &format!("document.querySelector('.faceplate[data-loop=outer] [data-k=why]').textContent === 'AUTO: {why}'"),
        10,
    )
    .await;
    assert_eq!(
        b.eval("document.querySelector('.faceplate[data-loop=outer] button[data-mode=AUTO]').title").await,
        json!(format!("AUTO not available: {why}"))
    );
    // A ramp is taken in AUTO only: in MAN the faceplate offers the setpoint at once, no rate.
    let ramp_offered = |lp: &str| {
        format!("!document.querySelector('.faceplate[data-loop={lp}] [data-k=ramp-in]').closest('label').hidden")
    };
    assert_eq!(b.eval(&ramp_offered("outer")).await, json!(false), "a ramp offered in MAN");
    // Nor is an experiment on a loop in MAN, and it says why; there is none to stop.
    assert_eq!(
        b.eval(
            "[document.querySelector('#wiz-inner-exc-start').disabled, document.querySelector('#wiz-inner-exc-stop').disabled,
              document.querySelector('#wiz-inner-exc').textContent]"
        )
        .await,
        json!([true, true, "no excitation running (to start one: the inner loop must be in AUTO)"])
    );

    // Step 1 in the wizard: identification on and reset, inner AUTO, setpoint moves.
    b.click(".tab[data-tab=wizard]").await;
    b.click("#wiz-inner-id-on").await;
    b.click_confirm("#wiz-inner-id-reset").await;
    // On but in MAN: the faceplate says the identifier is not adapting, and why.
    let inner_rls = "document.querySelector('.faceplate[data-loop=inner] [data-k=model]').textContent";
    b.wait(&format!("/RLS on · not adapting: (loop in MAN|warming up)$/.test({inner_rls})"), 20).await;
    // The live margins of the law in force, on the model in use.
    b.wait(
        "/^GPC: gain ×\\d\\.\\d\\d · phase \\d+\\.\\d° · dead time \\+\\d+ samples? \\(\\d+ s of line time\\) · modulus \\d\\.\\d\\d$/
          .test(document.querySelector('.faceplate[data-loop=inner] [data-k=margins]').textContent)",
        20,
    )
    .await;
    // And the thicknesses it covers at this throughput: on the configured model the paper tuning
    // reaches the guideline on the thick side (more gain, more transport delay).
    b.wait(
        "/^thick \\d+ µm \\((setpoint limit|guideline|drum speed limit)\\) … \\d+ µm \\(guideline\\) at this throughput · drum \\d+\\.\\d … \\d+\\.\\d m\\/min( · its model stands for \\d+ µm at \\d+\\.\\d m\\/min)?$/
          .test(document.querySelector('.faceplate[data-loop=inner] [data-k=covers]').textContent)",
        20,
    )
    .await;
    // A thick-sheet setpoint past it is said in the confirmation; cancelled, nothing is sent.
    let past = b.eval("Math.round(window.filmline.snap.loops.inner.margins.coverage.thickest.thick_um + 10)").await;
    let past = past.as_f64().unwrap();
    b.fill("#wiz-inner-sp", &format!("{past}")).await;
    b.click("#wiz-inner-sp-set").await;
    b.wait("document.querySelector('#confirm').open", 10).await;
    let asked = b.text("#confirm-text").await;
    assert!(
        asked.contains(&format!("at {past:.1} µm it falls short of it"))
            && asked.contains("keeps the usual margins guideline only up to"),
        "{asked}"
    );
    b.click("#confirm button[value=cancel]").await;
    b.wait("!document.querySelector('#confirm').open", 10).await;
    assert_ne!(b.eval("window.filmline.snap.loops.inner.sp").await, json!(past));
    b.wait("!document.querySelector('#wiz-inner-auto').disabled", 10).await;
    b.click_confirm("#wiz-inner-auto").await;
    b.wait("window.filmline.snap.loops.inner.mode === 'AUTO'", 20).await;
    b.wait(&ramp_offered("inner"), 10).await;
    // The wizard offers only the modes permitted now, as the faceplates do: not outer AUTO
    // with the cascade open, nor inner AUTO again.
    b.wait(
        "document.querySelector('#wiz-outer-auto').disabled && document.querySelector('#wiz-inner-auto').disabled",
        10,
    )
    .await;
    b.fill("#wiz-inner-sp", "1040.4").await;
    b.click("#wiz-inner-sp-set").await;
    b.wait("Math.abs(window.filmline.snap.loops.inner.sp - 1040.4) < 1e-6", 10).await;
    // The identification experiment: a PRBS of ±1 % on the thick-sheet setpoint for 20 min.
    b.wait("document.querySelector('#wiz-inner-exc-a').value === '1'", 10).await;
    b.fill("#wiz-inner-exc-minutes", "20").await;
    b.click_confirm("#wiz-inner-exc-start").await;
    b.wait("(window.filmline.snap.excitation || {}).loop === 'inner'", 20).await;
    // Nor while the experiment moves the setpoint.
    b.wait(&format!("!({})", ramp_offered("inner")), 10).await;
    // Nor a second experiment, on either loop.
    assert_eq!(
        b.eval(
            "[document.querySelector('#wiz-inner-exc-start').disabled, document.querySelector('#wiz-outer-exc-start').disabled,
              document.querySelector('#wiz-outer-exc').textContent]"
        )
        .await,
        json!([true, true, "excitation running on the inner loop (stop the inner loop's experiment first)"])
    );
    b.wait(
        "document.querySelector('#wiz-inner-exc').textContent.startsWith('excitation running: ±1 % around 1040.4')",
        10,
    )
    .await;
    b.wait("window.filmline.snap.commissioning.inner_identified", 90).await;
    b.wait(&format!("{inner_rls}.endsWith('RLS on · adapting')"), 30).await;
    // Freezing identification would end the experiment (and step the setpoint back): asked
    // first, and nothing is sent when cancelled.
    b.click("#wiz-inner-id-off").await;
    b.wait("document.querySelector('#confirm').open", 10).await;
    let asked = b.text("#confirm-text").await;
    assert!(asked.starts_with("inner loop identification off: the running excitation ends, setpoint "), "{asked}");
    assert!(asked.ends_with(" → 1040.4 µm (its base)"), "{asked}");
    b.click("#confirm button[value=cancel]").await;
    b.wait("!document.querySelector('#confirm').open", 10).await;
    tokio::time::sleep(Duration::from_millis(300)).await;
    assert_eq!(
        b.eval("[(window.filmline.snap.excitation || {}).loop, window.filmline.snap.loops.inner.model.identification]")
            .await,
        json!(["inner", true]),
        "a cancelled identification-off was sent"
    );
    b.click_confirm("#wiz-inner-exc-stop").await;
    b.wait("window.filmline.snap.excitation === null && window.filmline.snap.loops.inner.sp === 1040.4", 20).await;
    b.wait("document.querySelector('#wiz-inner-exc').textContent === 'no excitation running'", 10).await;
    // Step 1's checklist holds: cascade open, measurement good, inner AUTO, model identified.
    let step1 = "[...document.querySelectorAll('#wiz-1-pre li')].map((l) => l.className).join(' ')";
    b.wait(&format!("{step1} === 'ok ok ok ok'"), 10).await;
    // The inner model's step response is drawn on this tab only, and while identification moves
    // the model (at this speed-up between any two statuses, which come every second) at most
    // every 5 s: not one `POST /design` per status.
    b.eval(
        "(() => { window.designCalls = 0; const real = window.fetch; \
           window.fetch = (u, o) => { if (String(u).endsWith('/api/v1/design')) window.designCalls += 1; return real(u, o); }; })()",
    )
    .await;
    tokio::time::sleep(Duration::from_millis(6000)).await;
    let on_tab = b.eval("[window.filmline.stepChart !== undefined, window.designCalls]").await;
    assert!(on_tab[0] == json!(true) && on_tab[1].as_i64().unwrap() <= 2, "{on_tab}");
    b.click(".tab[data-tab=overview]").await;
    b.eval("window.designCalls = 0").await;
    tokio::time::sleep(Duration::from_millis(3000)).await;
    assert_eq!(b.eval("window.designCalls").await, json!(0), "the step response asked for off its tab");
    b.click(".tab[data-tab=wizard]").await;
    // Step 2: close the cascade, outer AUTO; the wizard reports done once the outer model is in.
    b.wait("!document.querySelector('#wiz-cas').disabled", 10).await;
    // While its confirmation is open the step's button stays disabled through the snapshots that
    // come meanwhile (each redraws the wizard), so it cannot be sent twice.
    b.click("#wiz-cas").await;
    b.wait("document.querySelector('#confirm').open", 10).await;
    let t_asked = b.eval("window.filmline.snap.t_ms").await.as_f64().unwrap();
    b.wait(&format!("window.filmline.snap.t_ms > {t_asked}"), 10).await;
    assert_eq!(b.eval("document.querySelector('#wiz-cas').disabled").await, json!(true), "re-enabled while asked");
    b.click("#confirm-ok").await;
    b.wait("window.filmline.snap.loops.inner.mode === 'CAS'", 20).await;
    // With the cascade closed Step 1's conditions no longer hold (it is not tuning the inner loop).
    b.wait(&format!("{step1} === 'no ok no ok'"), 10).await;
    b.click("#wiz-outer-id-on").await;
    b.wait("!document.querySelector('#wiz-outer-auto').disabled", 20).await;
    b.click_confirm("#wiz-outer-auto").await;
    b.wait("window.filmline.snap.loops.outer.mode === 'AUTO'", 20).await;
    for sp in ["85.4", "84.6", "85.0"] {
        b.fill("#wiz-outer-sp", sp).await;
        b.click("#wiz-outer-sp-set").await;
        b.wait(&format!("Math.abs(window.filmline.snap.loops.outer.sp - {sp}) < 1e-6"), 10).await;
        tokio::time::sleep(Duration::from_millis(600)).await;
    }
    b.wait("document.querySelector('#wiz-step').textContent === 'commissioned'", 120).await;
    b.screenshot("wizard").await;
    // Opening the cascade from the inner faceplate says the outer loop goes to MAN with it;
    // cancelled, nothing changes.
    b.click(".tab[data-tab=overview]").await;
    // The tab shown and the mode in force are said to assistive technology, not by style alone.
    let aria = b
        .eval(
            "[document.querySelector('.tab[data-tab=overview]').getAttribute('aria-selected'),
              document.querySelector('.tab[data-tab=wizard]').getAttribute('aria-selected'),
              [...document.querySelectorAll('.faceplate[data-loop=inner] button[data-mode]')]
                .map((b) => b.dataset.mode + ':' + b.getAttribute('aria-pressed')).join(' ')]",
        )
        .await;
    assert_eq!(aria, json!(["true", "false", "MAN:false AUTO:false CAS:true"]));
    b.click(".faceplate[data-loop=inner] button[data-mode=MAN]").await;
    b.wait("document.querySelector('#confirm').open", 10).await;
    let asked = b.text("#confirm-text").await;
    assert!(asked.contains("inner loop mode: CAS → MAN") && asked.contains("outer loop AUTO → MAN too"), "{asked}");
    // While it is asked (and sent) the loop's mode buttons stay off through the redraws.
    let t_asked = b.eval("window.filmline.snap.t_ms").await.as_f64().unwrap();
    b.wait(&format!("window.filmline.snap.t_ms > {t_asked}"), 10).await;
    let inner_man = "document.querySelector('.faceplate[data-loop=inner] button[data-mode=MAN]').disabled";
    assert_eq!(b.eval(inner_man).await, json!(true), "a second mode change could be asked behind the first");
    b.click("#confirm button[value=cancel]").await;
    b.wait("!document.querySelector('#confirm').open", 10).await;
    b.wait(&format!("!{inner_man}"), 10).await;
    tokio::time::sleep(Duration::from_millis(500)).await;
    let modes = b.eval("[window.filmline.snap.loops.outer.mode, window.filmline.snap.loops.inner.mode]").await;
    assert_eq!(modes, json!(["AUTO", "CAS"]), "a cancelled mode change was sent");
    // Asked with the outer loop in MAN, confirmed after another station put it in AUTO: what the
    // change now does (the outer loop goes to MAN with it) is asked again, not sent unsaid.
    assert_eq!(t.put("/api/v1/loops/outer/mode", json!({"mode": "MAN"})).await.0, reqwest::StatusCode::OK);
    b.wait("window.filmline.snap.loops.outer.mode === 'MAN'", 10).await;
    b.wait(&format!("!{inner_man}"), 10).await;
    b.click(".faceplate[data-loop=inner] button[data-mode=MAN]").await;
    b.wait("document.querySelector('#confirm').open", 10).await;
    let asked = b.text("#confirm-text").await;
    assert!(asked.starts_with("inner loop mode: CAS → MAN") && !asked.contains("outer loop"), "{asked}");
    assert_eq!(t.put("/api/v1/loops/outer/mode", json!({"mode": "AUTO"})).await.0, reqwest::StatusCode::OK);
    b.click("#confirm-ok").await;
    b.wait("document.querySelector('#confirm').open && document.querySelector('#confirm-text').textContent.startsWith('Changed meanwhile')", 10)
        .await;
    let asked = b.text("#confirm-text").await;
    assert!(asked.contains("outer loop AUTO → MAN too"), "{asked}");
    b.click("#confirm button[value=cancel]").await;
    b.wait("!document.querySelector('#confirm').open", 10).await;
    tokio::time::sleep(Duration::from_millis(500)).await;
    let modes = b.eval("[window.filmline.snap.loops.outer.mode, window.filmline.snap.loops.inner.mode]").await;
    assert_eq!(modes, json!(["AUTO", "CAS"]), "sent though the second question was cancelled");

    // Values move; a bad setpoint is refused with the server's message.
    b.click(".tab[data-tab=overview]").await;
    b.wait(&format!("window.filmline.snap.t_ms > {t1}"), 10).await;
    // The faceplate shows a measurement taken since (its value may round to the same 0.1 µm).
    b.wait(&format!("window.filmline.snap.loops.inner.pv_t_ms > {pv1_t}"), 10).await;
    let shown = b
        .eval(
            "(() => { const pv = window.filmline.snap.loops.inner.pv;
                return document.querySelector('.faceplate[data-loop=inner] [data-k=pv]').textContent === `${pv.toFixed(1)} µm`; })()",
        )
        .await;
    assert_eq!(shown, json!(true), "the faceplate PV is not the status's");
    // The inner faceplate shows its minimum-variance benchmark once the window holds enough samples.
    b.wait("window.filmline.snap.loops.inner.performance.benchmark !== null", 30).await;
    b.wait("document.querySelector('.faceplate[data-loop=inner] [data-k=perf]').textContent.startsWith('Harris ')", 10)
        .await;
    // The commissioning wizard shows it too, as the check after tuning.
    b.wait("document.querySelector('#wiz-inner-perf').textContent.startsWith('performance: Harris ')", 10).await;
    b.fill(".faceplate[data-loop=outer] [data-k=sp-in]", "500").await;
    b.click_confirm(".faceplate[data-loop=outer] [data-k=sp-set]").await;
    b.wait("document.querySelector('.faceplate[data-loop=outer] [data-k=msg]').textContent.includes('setpoint must be within')", 10).await;
    assert_eq!(b.eval("window.filmline.snap.loops.outer.sp").await.as_f64(), Some(85.0));
    // The field the server named is marked for assistive technology too, until the next send.
    let invalid = "document.querySelector('.faceplate[data-loop=outer] [data-k=sp-in]').getAttribute('aria-invalid')";
    assert_eq!(b.eval(invalid).await, json!("true"));
    // A grade move along a ramp: confirmed with its duration, shown on the faceplate, then ended
    // by a setpoint at once.
    b.fill(".faceplate[data-loop=outer] [data-k=sp-in]", "85.2").await;
    b.fill(".faceplate[data-loop=outer] [data-k=ramp-in]", "0.01").await;
    b.click(".faceplate[data-loop=outer] [data-k=sp-set]").await;
    b.wait("document.querySelector('#confirm').open && document.querySelector('#confirm-text').textContent.includes('at 0.01 µm/min (20.0 min)')", 10).await;
    b.click("#confirm-ok").await;
    b.wait("(window.filmline.snap.loops.outer.ramp || {}).target === 85.2", 10).await;
    b.wait("document.querySelector('.faceplate[data-loop=outer] [data-k=sp]').textContent.includes('→ 85.200 at 0.010 µm/min')", 10).await;
    b.fill(".faceplate[data-loop=outer] [data-k=sp-in]", "85").await;
    b.click(".faceplate[data-loop=outer] [data-k=sp-set]").await;
    b.wait("window.filmline.snap.loops.outer.ramp === null && window.filmline.snap.loops.outer.sp === 85", 10).await;
    assert_eq!(b.eval(invalid).await, json!(null), "still marked invalid after a setpoint was taken");
    // A product grade: saved by the engineer, applied with what it will do confirmed (the outer
    // loop ramps, the inner follows in CAS), shown as in force until a setpoint is set by hand.
    b.click("#grade-edit summary").await;
    b.fill("#grade-name", "PET 85.2").await;
    b.fill("#grade-thin", "85.2").await;
    b.fill("#grade-ramp", "0.01").await;
    b.click_confirm("#grade-save").await;
    b.wait("document.querySelector('#grades-table').textContent.includes('PET 85.2')", 10).await;
    assert_eq!(b.eval("document.querySelector('#grades-table').textContent.includes('1042.8')").await, json!(true));
    b.click("#grade-apply").await;
    b.wait("document.querySelector('#confirm').open && document.querySelector('#confirm-text').textContent.includes('thin film → 85.2 µm along a ramp at 0.01 µm/min; the thick sheet follows the outer loop (CAS)')", 10).await;
    b.click("#confirm-ok").await;
    b.wait("document.querySelector('#grade-now').textContent.startsWith('PET 85.2 (thin 85.2 µm')", 10).await;
    // While an experiment runs the server refuses a grade: Apply is off and says why.
    let apply = "[document.querySelector('#grade-apply').disabled, document.querySelector('#grade-apply').title]";
    b.wait(&format!("!{apply}[0]"), 10).await;
    // (Rendered and read in one script: a snapshot arriving in between would render again.)
    assert_eq!(
        b.eval(&format!(
            "(() => {{ renderGrade({{...window.filmline.snap, excitation: {{loop: 'inner'}}}}); return {apply}; }})()"
        ))
        .await,
        json!([true, "the inner loop's identification experiment runs: stop it before applying a grade"])
    );
    assert_eq!(
        b.eval(&format!("(() => {{ renderGrade(window.filmline.snap); return {apply}; }})()")).await,
        json!([false, ""])
    );
    b.wait("(window.filmline.snap.loops.outer.ramp || {}).target === 85.2", 10).await;
    b.screenshot("grade").await;
    // A small step, but one that ends the grade: confirmed, saying so.
    b.fill(".faceplate[data-loop=outer] [data-k=sp-in]", "85").await;
    b.click(".faceplate[data-loop=outer] [data-k=sp-set]").await;
    b.wait(
        "document.querySelector('#confirm').open && document.querySelector('#confirm-text').textContent.endsWith('; grade PET 85.2 ends (not its thin setpoint 85.2 µm)')",
        10,
    )
    .await;
    b.click("#confirm-ok").await;
    b.wait("document.querySelector('#grade-now').textContent === 'none'", 10).await;
    // A refused save keeps its message while the list reloads because someone else saved one.
    b.fill("#grade-name", "PET 200").await;
    b.fill("#grade-thin", "200").await;
    b.click_confirm("#grade-save").await;
    b.wait("document.querySelector('#grade-msg').textContent.startsWith('thin_um: ')", 10).await;
    let (s, v) = t.put("/api/v1/grades/PET-80", json!({"thin_um": 80.0})).await;
    assert!(s.is_success(), "{v}");
    b.wait("document.querySelector('#grades-table').textContent.includes('PET-80')", 10).await;
    assert_eq!(
        b.eval("document.querySelector('#grade-msg').textContent.startsWith('thin_um: ')").await,
        json!(true),
        "the error was wiped by the reload"
    );
    // Two loads of the list in quick succession: the answer to the first, held until the second
    // (after another save) is shown, comes last and does not put the older list back.
    let pet80 = "((window.filmline.grades || []).find((g) => g.name === 'PET-80') || {}).thin_um";
    b.eval(&format!(
        "(() => {{ window.heldDone = false; {HOLD_ANSWER} holdAnswer('/api/v1/grades', () => {pet80} === 80.5); loadGrades(); }})()"
    ))
    .await;
    let (s, v) = t.put("/api/v1/grades/PET-80", json!({"thin_um": 80.5})).await;
    assert!(s.is_success(), "{v}");
    b.wait("window.heldDone", 20).await;
    assert_eq!(b.eval(pet80).await, json!(80.5), "an older grade list replaced the newer one");

    // Trends from the historian.
    b.click(".tab[data-tab=trends]").await;
    b.wait("window.filmline.trend.data.outer && window.filmline.trend.data.outer[0].length > 10", 20).await;
    // Gauge 2's scans beside the outer loop's window mean.
    b.wait("window.filmline.trend.data.outer[4].some((v) => v !== null && v > 80 && v < 90)", 20).await;
    // The drum's measured speed beside its command.
    b.wait("(window.filmline.trend.data.inner || [])[4] && window.filmline.trend.data.inner[4].some((v) => v !== null && v > 20 && v < 40)", 20).await;
    // The inner loop's performance is trended once its window has filled.
    b.wait("(window.filmline.trend.data.perf || [[], []])[1].some((v) => v !== null && v > 0 && v <= 1)", 20).await;
    // And both loops' modulus margins beside it.
    b.wait("[3, 4].every((k) => ((window.filmline.trend.data.perf || [])[k] || []).some((v) => v !== null && v > 0 && v <= 1))", 20).await;
    // The commissioning's mode changes are marked on the trends; a note joins them. (Over the
    // last 8 h: at 400× the last hour is 9 s, which a loaded machine can take since the CAS.)
    let window = |w: &str| {
        format!(
            "(() => {{ const s = document.querySelector('#trend-window'); s.value = '{w}'; s.dispatchEvent(new Event('change')); }})()"
        )
    };
    b.eval(&window("28800")).await;
    b.wait("(window.filmline.trend.events || []).some((e) => e.action === 'inner.mode' && e.new === 'CAS')", 20).await;
    b.eval(&window("3600")).await;
    b.fill("#note-text", "die bolts 12-14 adjusted").await;
    b.click("#note-add").await;
    b.wait("document.querySelector('#trend-events tbody').textContent.includes('die bolts 12-14 adjusted')", 20).await;
    b.wait("window.filmline.trend.events.some((e) => e.kind === 'note' && e.user === 'admin')", 10).await;
    // A note dated back two hours takes its place by time in the event list, not the top
    // (checked once its live event has been handled).
    b.eval(
        "(() => { window.noteLive = false; const real = window.addLiveEvent; \
           window.addLiveEvent = (e) => { real(e); if (e.message === 'gauge 2 head cleaned') window.noteLive = true; }; })()",
    )
    .await;
    b.fill("#note-text", "gauge 2 head cleaned").await;
    b.fill("#note-ago", "120").await;
    b.click("#note-add").await;
    b.wait("document.querySelector('#note-text').value === '' && window.noteLive", 10).await;
    assert_eq!(
        b.eval("window.filmline.events.every((e, k, a) => k === 0 || a[k - 1].t_ms >= e.t_ms)").await,
        json!(true),
        "the event list is out of time order"
    );
    b.screenshot("trends").await;
    // The CSV of what is shown is fetched by the page and saved (here the file's contents are
    // caught on their way to the download); a refusal is said on the page, not saved as the file.
    b.eval(
        "(() => { const real = URL.createObjectURL; window.csvSaved = null; \
           URL.createObjectURL = (blob) => { blob.text().then((t) => { window.csvSaved = t; }); return real(blob); }; })()",
    )
    .await;
    b.click("#trend-csv").await;
    b.wait("(window.csvSaved || '').startsWith('tag,t,t_ms,mean,min,max\\nouter.pv,')", 10).await;
    b.eval(
        "(() => { const real = window.fetch; \
           window.fetch = (url, o) => String(url).includes('history.csv') \
             ? Promise.resolve(new Response(JSON.stringify({error: {code: 'unavailable', message: 'the historian is busy; try again', field: null}}), {status: 503, headers: {'content-type': 'application/json'}})) \
             : real(url, o); \
           window.restoreFetch = () => { window.fetch = real; }; })()",
    )
    .await;
    b.click("#trend-csv").await;
    b.wait("document.querySelector('#trend-csv-msg').textContent === 'the CSV could not be had: the historian is busy; try again'", 10).await;
    b.eval("window.restoreFetch()").await;
    // An outage (nothing logged for 10 min) is a gap in every line, not a line across it; a
    // value one tag lacks is a gap in that one only; no gap is made of a regular spacing.
    let merged = b
        .eval(
            "mergeTrend([[[0, 1], [15000, 2], [30000, 3], [630000, 4], [645000, 5]],
                         [[0, 7], [30000, 8], [630000, 9], [645000, 10]]], 15000)",
        )
        .await;
    assert_eq!(merged, json!([[0, 15, 30, 45, 630, 645], [1, 2, 3, null, 4, 5], [7, null, 8, null, 9, 10]]));

    // The PI backup from the Tuning page and back: confirmed, shown in the header and the table.
    b.click(".tab[data-tab=tuning]").await;
    b.wait("document.querySelector('#algo-now').textContent === 'GPC'", 10).await;
    b.click_confirm("#algo-switch").await;
    b.wait("window.filmline.snap.algorithm === 'pi' && document.querySelector('#algorithm').textContent === 'PI'", 20)
        .await;
    b.wait("document.querySelector('#algo-table tbody').textContent.includes('Kc ')", 10).await;
    b.wait("document.querySelector('#algo-switch').textContent === 'Switch to GPC…'", 10).await;
    b.screenshot("pi-backup").await;
    b.click_confirm("#algo-switch").await;
    b.wait("window.filmline.snap.algorithm === 'gpc'", 20).await;

    // Load a model by hand: refused in the browser when not a number, by the server when it
    // fails the loop's checks (a positive gain), then loaded with identification frozen.
    b.click(".tab[data-tab=wizard]").await;
    b.click("#wiz-inner-id-off").await;
    b.wait("window.filmline.snap.loops.inner.model.identification === false", 10).await;
    b.click(".tab[data-tab=tuning]").await;
    b.wait("document.querySelector('#mdl-a').value.startsWith('1')", 10).await;
    b.fill("#mdl-b", "-0.3, x, 0").await;
    b.click("#mdl-load").await;
    b.wait("document.querySelector('#mdl-msg').textContent === 'B: \"x\" is not a number'", 10).await;
    // A decimal comma is refused, not read as two coefficients ("0,2" → 0 and 2).
    b.fill("#mdl-b", "-0.3 -0,2 -0.1").await;
    b.click("#mdl-load").await;
    b.wait(
        "document.querySelector('#mdl-msg').textContent === \
         'B: \"0,2\": write decimals with a point, and separate coefficients with a space or \", \"'",
        10,
    )
    .await;
    b.fill("#mdl-a", "1, -0.5, 0.06").await;
    b.fill("#mdl-b", "0.3, 0.2, 0.1").await;
    b.click_confirm("#mdl-load").await;
    b.wait("document.querySelector('#mdl-msg').textContent.includes('wrong sign')", 10).await;
    b.fill("#mdl-b", "-0.3, -0.2, -0.1").await;
    b.click("#mdl-preview").await;
    b.wait("document.querySelector('#mdl-chart canvas') !== null", 10).await;
    b.click_confirm("#mdl-load").await;
    b.wait(
        "(() => { const m = window.filmline.snap.loops.inner.model; return m.source === 'loaded' && m.b.join() === '-0.3,-0.2,-0.1' && m.a.join() === '1,-0.5,0.06'; })()",
        10,
    )
    .await;
    b.wait("document.querySelector('#mdl-now').textContent.includes('loaded')", 10).await;
    // The form shows what the server took, not an older snapshot.
    assert_eq!(b.eval("document.querySelector('#mdl-b').value").await, json!("-0.3, -0.2, -0.1"));
    b.screenshot("model-load").await;
    // Identified again from the history of the commissioning, then put into the form.
    b.click("#mdl-id-run").await;
    b.wait("document.querySelector('#mdl-id-result').textContent.includes('identified: A = [1.0000')", 20).await;
    b.wait("document.querySelector('#mdl-id-result').textContent.includes('predicts 4 samples ahead')", 10).await;
    // The inner loop's commissioning gives hundreds of samples: both models are also checked on
    // the last third, which the identification did not see.
    b.wait("document.querySelector('#mdl-id-result').textContent.includes('on data not fitted to (the last')", 10)
        .await;
    b.click("#mdl-id-use").await;
    assert_eq!(
        b.eval("document.querySelector('#mdl-b').value === window.filmline.identified.b.join(', ')").await,
        json!(true)
    );
    // The inner loop's tuning preview also says which thick-sheet range the previewed tuning
    // covers where the loop runs now (the loaded model referred to the point measured since).
    assert_eq!(b.eval("document.querySelector('#tun-loop').value").await, json!("inner"));
    b.wait("(window.filmline.snap.loops.inner.margins.operating || {}).model_at != null", 20).await;
    b.click("#tun-preview").await;
    b.wait(
        "/^This tuning covers: (thick \\d+ µm \\(|— \\()/.test(document.querySelector('#tun-covers').textContent)",
        10,
    )
    .await;
    // "Tune the outer loop…" in the wizard fills both forms for the outer loop, the model's too;
    // an edit not yet applied survives a look at another tab, until "Reload current".
    b.click(".tab[data-tab=wizard]").await;
    b.click("#wiz-outer-tune").await;
    b.wait(
        "!document.querySelector('#tab-tuning').hidden && document.querySelector('#tun-loop').value === 'outer'",
        10,
    )
    .await;
    assert_eq!(
        b.eval(
            // (Its coefficients move on while the outer model identifies: its orders and delay,
            // unlike the inner loop's, do not.)
            "(() => { const m = window.filmline.snap.loops.outer.model;
                return document.querySelector('#mdl-b').value.split(',').length === m.b.length
                    && m.b.length !== window.filmline.snap.loops.inner.model.b.length
                    && document.querySelector('#mdl-d').value === String(m.delay); })()"
        )
        .await,
        json!(true),
        "the model form is the outer loop's"
    );
    // The preview lists the margins of the outer loop with its model as plant, its dead-time
    // margin in the outer loop's 2-min samples of line time.
    b.click("#tun-preview").await;
    b.wait("document.querySelectorAll('#tun-margins li').length === 5", 10).await;
    let margins = b.eval("document.querySelector('#tun-margins').textContent").await;
    let margins = margins.as_str().unwrap();
    for part in [
        "plant gain it stands: ",
        "phase margin: ",
        "extra dead time it stands: ",
        "modulus margin: ",
        "slowest closed-loop pole: |z| = 0.",
    ] {
        assert!(margins.contains(part), "{part}: {margins}");
    }
    assert!(margins.contains(" of line time)"), "{margins}");
    // … and the PI backup's on the same model beside them.
    b.wait("document.querySelectorAll('#tun-pi-margins li').length === 5", 10).await;
    let head = b.eval("document.querySelector('#tun-pi-head').textContent").await;
    assert!(head.as_str().unwrap().starts_with("The PI backup's tuning held now on the same model (Kc "), "{head}");
    b.screenshot("tuning-margins").await;
    b.fill("#tun-lambda", "0.8").await;
    b.click(".tab[data-tab=trends]").await;
    b.click(".tab[data-tab=tuning]").await;
    assert_eq!(b.eval("document.querySelector('#tun-lambda').value").await, json!("0.8"));
    b.click("#tun-reload").await;
    assert_eq!(
        b.eval(
            "document.querySelector('#tun-lambda').value === String(window.filmline.snap.loops.outer.tuning.lambda)"
        )
        .await,
        json!(true)
    );
    // A horizon is a whole number of samples: said by name before anything is sent.
    b.fill("#tun-n1", "1.5").await;
    b.click("#tun-apply").await;
    b.wait("document.querySelector('#tun-msg').textContent === 'N1: a whole number of samples, 1 or more'", 10).await;
    b.click("#tun-reload").await;
    // Someone else changes N2 while this form is open; an apply of λ alone keeps their N2 and
    // the confirmation says so.
    let n2 = t.get("/api/v1/loops/outer/tuning").await["n2"].as_u64().unwrap();
    assert_eq!(t.put("/api/v1/loops/outer/tuning", json!({"n2": n2 + 1})).await.0, reqwest::StatusCode::OK);
    b.wait(&format!("window.filmline.snap.loops.outer.tuning.n2 === {}", n2 + 1), 10).await;
    b.fill("#tun-lambda", "0.35").await;
    b.click("#tun-apply").await;
    b.wait("document.querySelector('#confirm').open", 10).await;
    let said = b.eval("document.querySelector('#confirm-text').textContent").await;
    let said = said.as_str().unwrap().to_string();
    assert!(said.starts_with("outer tuning: λ ") && said.contains("→0.35"), "{said}");
    assert!(said.contains(&format!("kept as it is: N2 (now {})", n2 + 1)), "{said}");
    b.click("#confirm-ok").await;
    b.wait("window.filmline.snap.loops.outer.tuning.lambda === 0.35", 10).await;
    assert_eq!(t.get("/api/v1/loops/outer/tuning").await["n2"], json!(n2 + 1), "the other's N2 put back");
    assert_eq!(b.eval("document.querySelector('#tun-n2').value").await, json!((n2 + 1).to_string()));

    // Users, as admin: add one, see it listed, delete it; oneself cannot be deleted.
    b.click(".tab[data-tab=users]").await;
    b.wait("document.querySelector('#users-table tbody').textContent.includes('vera')", 10).await;
    assert_eq!(b.eval("document.querySelector('#users-table button[data-del=admin]')").await, Value::Null);
    b.fill("#user-name", "pat").await;
    b.fill("#user-pass", "short").await;
    b.click_confirm("#user-save").await;
    b.wait(
        "document.querySelector('#user-msg').textContent === \
         'password: at least 10 characters and at most 256 bytes (UTF-8)'",
        10,
    )
    .await;
    b.fill("#user-pass", "pat-password-1").await;
    b.click_confirm("#user-save").await;
    b.wait("document.querySelector('#users-table button[data-del=pat]') !== null", 10).await;
    b.screenshot("users").await;
    b.click_confirm("#users-table button[data-del=pat]").await;
    b.wait("!document.querySelector('#users-table tbody').textContent.includes('pat')", 10).await;
    // A page loaded while the server cannot answer (starting, busy) with a good session shows
    // the login, says why, and asks again: it opens by itself once the server answers.
    let script = b
        .call(
            "Page.addScriptToEvaluateOnNewDocument",
            json!({"source": "(() => { const orig = window.fetch; let refused = 0;
                window.fetch = (u, o) => String(u).includes('/api/v1/auth/me') && refused++ < 1
                    ? Promise.resolve(new Response(JSON.stringify({error: {code: 'unavailable', message: 'the database is busy; try again', field: null}}),
                        {status: 503, headers: {'content-type': 'application/json'}}))
                    : orig(u, o); })()"}),
        )
        .await;
    b.goto(&t.base).await;
    b.wait("document.querySelector('#login-error').textContent.includes('the database is busy; try again')", 10).await;
    assert_eq!(b.eval("document.querySelector('#app-view').hidden").await, json!(true));
    b.wait(
        "!document.querySelector('#app-view').hidden && document.querySelector('#conn').textContent === 'connected'",
        20,
    )
    .await;
    assert_eq!(b.text("#login-error").await, "");
    b.call("Page.removeScriptToEvaluateOnNewDocument", json!({"identifier": script["identifier"]})).await;
    // A logout the server does not answer (busy) leaves the session valid (only the server
    // clears its cookie): the page says so and stays, rather than show a login a reload skips.
    b.eval(
        "(() => { const orig = window.fetch; window.fetchBeforeLogout = orig;
            window.fetch = (u, o) => String(u).includes('/api/v1/auth/logout')
                ? Promise.resolve(new Response(JSON.stringify({error: {code: 'unavailable', message: 'the database is busy; try again', field: null}}),
                    {status: 503, headers: {'content-type': 'application/json'}}))
                : orig(u, o); })()",
    )
    .await;
    b.click("#logout-btn").await;
    b.wait(
        "document.querySelector('#session-warn').textContent === 'log out failed (the database is busy; try again): still signed in'",
        10,
    )
    .await;
    assert_eq!(
        b.eval("[document.querySelector('#app-view').hidden, window.filmline.me !== null]").await,
        json!([false, true])
    );
    b.eval("window.fetch = window.fetchBeforeLogout").await;
    b.wait("!document.querySelector('#logout-btn').disabled", 10).await;
    // An identification asked for just before the logout, its answer read after the next user
    // signed in (held until then): nothing of it is shown to them.
    b.eval(&format!(
        "(() => {{ window.heldDone = false; {HOLD_ANSWER} \
           holdAnswer('/identify', () => (window.filmline.shown || {{}}).username === 'otto' && window.filmline.connected); \
           document.querySelector('#mdl-id-run').click(); }})()"
    ))
    .await;
    // Logged out on the Users tab, in the same page: the next user, an operator, sees none of it.
    b.click("#logout-btn").await;
    b.wait("!document.querySelector('#login-view').hidden", 10).await;
    assert_eq!(b.eval("document.querySelector('#users-table tbody').children.length").await, json!(0));
    b.login_here(operator, "otto-password-1").await;
    b.wait("document.querySelector('#conn').textContent === 'connected'", 20).await;
    assert_eq!(
        b.eval("[document.querySelector('#tab-users').hidden, document.querySelector('#tab-overview').hidden]").await,
        json!([true, false])
    );
    b.wait("window.heldDone", 20).await;
    assert_eq!(
        b.eval(
            "[document.querySelector('#mdl-id-result').textContent, document.querySelector('#mdl-msg').textContent,
              window.filmline.identified, document.querySelector('#mdl-id-run').disabled]"
        )
        .await,
        json!(["", "", null, false]),
        "the last session's identification shown to the next user"
    );

    // The server goes away: disconnected, controls blocked; it comes back: fresh snapshot.
    let addr = t.base.trim_start_matches("http://").to_string();
    b.click(".tab[data-tab=overview]").await;
    b.fill(".faceplate[data-loop=outer] [data-k=sp-in]", "86").await;
    b.eval("document.querySelector('#note-text').value = 'die bolts 12-14 half a turn'").await;
    let dir = t.stop().await;
    b.wait("document.querySelector('#conn').classList.contains('down')", 20).await;
    // A half-written shift-log note is kept (its sending is confirmed anyway), but not sendable.
    assert_eq!(
        b.eval("[document.querySelector('#note-text').value, document.querySelector('#note-add').disabled]").await,
        json!(["die bolts 12-14 half a turn", true])
    );
    // What was typed is gone and nothing can be typed or sent while down.
    assert_eq!(
        b.eval("(() => { const e = document.querySelector('.faceplate[data-loop=outer] [data-k=sp-in]'); return e.disabled && e.value === ''; })()").await,
        json!(true)
    );
    assert_eq!(
        b.eval("document.querySelector('.faceplate[data-loop=outer] button[data-mode=MAN]').disabled").await,
        json!(true)
    );
    // Every value the server sent is marked as last known, not shown as live.
    let unmarked = b
        .eval(
            "['#ov-speed', '#ov-applied', '#ov-drive', '#ov-thick', '#ov-thick-sp', '#ov-stretch', '#ov-q', '#ov-thin',
              '#ov-thin-sp', '#line-time', '#algorithm', '#grade-now', '.faceplate[data-loop=outer] [data-k=pv]',
              '.faceplate[data-loop=inner] [data-k=sp]', '#wiz-1-pre li', '#wiz-2-pre li']
                .filter((q) => { const e = document.querySelector(q); return !e || getComputedStyle(e, '::after').content !== '\" ?\"'; })",
        )
        .await;
    assert_eq!(unmarked, json!([]), "shown as live while disconnected");
    let mut cfg2 = cfg.clone();
    cfg2.server.bind = addr;
    let t = spawn_app_with(cfg2, dir).await;
    b.wait("document.querySelector('#conn').textContent === 'connected'", 40).await;
    b.wait("window.filmline.snap.loops.outer.mode === 'AUTO'", 30).await;
    // A connection that stays open but brings no samples (half-open TCP, a stopped control
    // task) counts as lost: here the page stops hearing its socket.
    // (The newest CD scan of each gauge until then is noted in the same turn.)
    b.eval(
        "window.lastScan = { thick: window.filmline.profiles.thick[0].t_ms, thin: window.filmline.profiles.thin[0].t_ms };
         window.filmline.ws.onmessage = () => {}",
    )
    .await;
    b.wait("document.querySelector('#conn').textContent.startsWith('disconnected (no data from the server for')", 10)
        .await;
    b.wait("document.querySelector('#conn').textContent === 'connected'", 40).await;
    // The scans the line made meanwhile are not to be had again: the CD waterfall shows a gap
    // row after the last one heard, not the next scan as its neighbour.
    b.wait(
        "['thick', 'thin'].every((g) => window.filmline.profiles[g].some((p) =>
            p.gap && p.t_ms === window.lastScan[g] && p.until_ms - p.t_ms > 100000))",
        20,
    )
    .await;
    let shown = b
        .eval(
            "(() => { document.querySelector('.tab[data-tab=profile]').click();
                return document.querySelector('#cd-thick-last').textContent; })()",
        )
        .await;
    assert!(shown.as_str().is_some_and(|t| t.contains("(scans not received)")), "{shown}");
    b.click(".tab[data-tab=overview]").await;
    // Refused at the upgrade (this user's share of the server's WebSocket places, a quarter of
    // 64, held by other tabs): the page shows the server's reason, and connects again once a
    // place is free. (Its reconnect is put 10 s off, so the sixteenth place is taken first.)
    b.eval(
        "window.extraSockets = []; window.openExtra = () => window.extraSockets.push(new WebSocket(`ws://${location.host}/api/v1/ws`));
         for (let k = 0; k < 15; k++) window.openExtra();",
    )
    .await;
    b.wait("window.extraSockets.every((w) => w.readyState === WebSocket.OPEN)", 10).await;
    b.eval("window.filmline.backoff = 10000; window.filmline.ws.close()").await;
    b.wait("document.querySelector('#conn').classList.contains('down')", 10).await;
    tokio::time::sleep(Duration::from_millis(500)).await;
    b.eval("window.openExtra()").await;
    b.wait("window.extraSockets.every((w) => w.readyState === WebSocket.OPEN)", 10).await;
    b.wait("document.querySelector('#conn').textContent.includes('WebSocket connections, the most one user may')", 30)
        .await;
    b.eval("window.extraSockets.forEach((w) => w.close())").await;
    b.wait("document.querySelector('#conn').textContent === 'connected'", 40).await;
    // Scans of one tick share its time: all are kept, newest on top, with no gap between; the
    // fetched latest scan the socket brought already is not added again, and one the socket
    // brings after it replaces it. A gauge that sent no scan while samples kept coming leaves a
    // gap; a stalled tick's scans (no sample between) do not. (All taken out after.)
    let kept = b
        .eval(
            "(() => { const F = window.filmline, L = F.profiles.thick, T = L[0].t_ms, P = linePeriodMs();
                const add = (t, v, fetched) => addProfile({ gauge: 'thick', t_ms: t, lanes_um: [v] }, fetched);
                const got = [];
                add(T, 1, false); add(T, 2, false); add(T, 9, true);
                got.push(L[0].lanes_um[0], L[1].lanes_um[0], L.slice(0, 3).some((p) => p.gap));
                add(T + 1, 5, true); add(T + 1, 6, false);
                got.push(L[0].lanes_um[0], L.filter((p) => p.t_ms === T + 1).length);
                F.lastSampleT = T + 5 * P; add(T + 10 * P, 7, false);
                got.push(L[0].lanes_um[0], L[1].gap === true);
                F.lastSampleT = T + 10 * P; add(T + 20 * P, 8, false);
                got.push(L[0].lanes_um[0], L[1].gap === true);
                L.splice(0, 6);
                return got; })()",
        )
        .await;
    assert_eq!(kept, json!([2, 1, false, 6, 1, 7, true, 8, false]));
    // So does one whose samples come but whose status hangs (the faceplates would show a frozen
    // status as live): the status fetch times out and the page says so.
    b.eval(
        "(() => { const orig = window.fetch; window.fetchOrig = orig;
            window.fetch = (u, o) => String(u).includes('/api/v1/status')
                ? new Promise((_, rej) => o.signal.addEventListener('abort', () => rej(new DOMException('aborted', 'AbortError'))))
                : orig(u, o); })()",
    )
    .await;
    b.wait("document.querySelector('#conn').textContent.startsWith('disconnected (no status from the server for')", 20)
        .await;
    assert_eq!(
        b.eval("document.querySelector('.faceplate[data-loop=outer] button[data-mode=MAN]').disabled").await,
        json!(true)
    );
    b.eval("window.fetch = window.fetchOrig").await;
    b.wait("document.querySelector('#conn').textContent === 'connected'", 40).await;
    // A refresh asked for while one is in flight answers with a status fetched after the ask
    // (confirmations are worked out from the server's state now, not an older answer).
    let fresh = b
        .eval(
            "(async () => {
                const starts = []; const orig = window.fetch;
                window.fetch = (u, o) => { if (String(u).includes('/api/v1/status')) starts.push(performance.now()); return orig(u, o); };
                try {
                    refreshStatus();
                    const asked = performance.now();
                    const ok = await refreshStatus();
                    return ok && starts.some((t) => t >= asked);
                } finally { window.fetch = orig; }
            })()",
        )
        .await;
    assert_eq!(fresh, json!(true), "a refresh answered from a fetch begun before it was asked for");
    // A question asked right after another was answered (before the dialog's close event, which
    // comes a frame later) gets its own answer, and the first keeps its own.
    let answers = b
        .eval(
            "(async () => {
                const hung = (p) => Promise.race([p, new Promise((r) => setTimeout(() => r('hung'), 3000))]);
                const first = confirmChange('first');
                document.querySelector('#confirm-ok').click();
                const second = confirmChange('second');
                const open = document.querySelector('#confirm').open;
                document.querySelector('#confirm button[value=cancel]').click();
                return [await hung(first), open, await hung(second)];
            })()",
        )
        .await;
    assert_eq!(answers, json!([true, true, false]));

    // An alarm: acknowledged by an operator; a viewer sees no ack and the server refuses one.
    let (s, v) = t.put("/api/v1/sim/disturbances", json!({"thin_gauge": {"kind": "off_sheet"}})).await;
    assert!(s.is_success(), "{v}");
    // The admin's `auth` events kind, left chosen at a logout, is not the next user's: an
    // operator signing in on the same page lists every kind they may read.
    for (user, pw) in [("admin", ADMIN_PW), (operator, "otto-password-1")] {
        if user == operator {
            b.click(".tab[data-tab=alarms]").await;
            b.eval("(() => { const s = document.querySelector('#ev-kind'); s.value = 'auth'; s.dispatchEvent(new Event('change')); })()").await;
            b.wait("window.filmline.events.length > 0 && window.filmline.events.every((e) => e.kind === 'auth')", 20)
                .await;
        }
        b.click("#logout-btn").await;
        b.wait("!document.querySelector('#login-view').hidden", 10).await;
        b.login_here(user, pw).await;
    }
    b.click(".tab[data-tab=alarms]").await;
    b.wait("document.querySelectorAll('#ev-table tbody tr').length > 0", 20).await;
    assert_eq!(
        b.eval(
            "[document.querySelector('#ev-kind').value, document.querySelector('#ev-kind option[data-role=admin]').disabled,
              document.querySelector('#ev-msg').textContent, window.filmline.events.some((e) => e.kind === 'auth')]"
        )
        .await,
        json!(["", true, "", false])
    );
    b.login(&base_of(&t), operator, "otto-password-1").await;
    b.click(".tab[data-tab=alarms]").await;
    b.wait("document.querySelector('#alarm-table button.ack[data-id=thin_gauge]')", 30).await;
    // Acknowledged from the keyboard: the focus stays in the table through its redraws (on the
    // next Ack, or the table), not back at the top of the page.
    b.eval("document.querySelector('#alarm-table button.ack[data-id=thin_gauge]').focus()").await;
    b.click("#alarm-table button.ack[data-id=thin_gauge]").await;
    b.wait("window.filmline.snap.alarms.some(a => a.id === 'thin_gauge' && a.state === 'active_acked')", 20).await;
    b.wait("!document.querySelector('#alarm-table button.ack[data-id=thin_gauge]')", 10).await;
    b.wait("window.filmline.ackFocus === null", 10).await;
    assert_eq!(
        b.eval("document.querySelector('#alarm-table').contains(document.activeElement)").await,
        json!(true),
        "focus lost after an Ack"
    );
    // Shelved for a calibration, with a reason; then unshelved by hand.
    b.wait("[...document.querySelectorAll('#shelve-id option')].some(o => o.value === 'thin_gauge')", 10).await;
    b.eval("(() => { const e = document.querySelector('#shelve-id'); e.value = 'thin_gauge'; })()").await;
    // Without a reason (the server's audit wants one) it is asked for, not confirmed first.
    b.fill("#shelve-reason", " ").await;
    b.click("#shelve-btn").await;
    b.wait("document.querySelector('#alarm-msg').textContent === 'reason: say why the alarm is shelved'", 10).await;
    assert_eq!(b.eval("document.querySelector('#confirm').open").await, json!(false));
    b.fill("#shelve-reason", "gauge 2 calibration").await;
    b.click_confirm("#shelve-btn").await;
    b.wait("window.filmline.snap.shelved.some(x => x.id === 'thin_gauge' && x.by === 'otto')", 20).await;
    b.wait("document.querySelector('#shelved-table tbody').textContent.includes('gauge 2 calibration')", 10).await;
    b.wait("!window.filmline.snap.alarms.some(a => a.id === 'thin_gauge')", 10).await;
    b.click("#shelved-table button.unshelve[data-id=thin_gauge]").await;
    b.wait("window.filmline.snap.shelved.length === 0", 20).await;
    b.wait("window.filmline.snap.alarms.some(a => a.id === 'thin_gauge')", 30).await;
    // Raised again, unacknowledged: acknowledged from the banner, on another tab.
    b.click(".tab[data-tab=overview]").await;
    b.wait("document.querySelector('#alarm-banner button.ack[data-id=thin_gauge]')", 30).await;
    b.click("#alarm-banner button.ack[data-id=thin_gauge]").await;
    b.wait("window.filmline.snap.alarms.some(a => a.id === 'thin_gauge' && a.state === 'active_acked')", 20).await;
    b.wait("!document.querySelector('#alarm-banner button.ack[data-id=thin_gauge]')", 10).await;
    // A tripped drive: the overview offers its reset (confirmed); the simulated trip clears on
    // it, as a real drive's does once its cause is gone.
    b.click(".tab[data-tab=overview]").await;
    assert_eq!(
        b.eval("document.querySelector('#ov-drive-reset').hidden").await,
        json!(true),
        "offered to a ready drive"
    );
    let (s, v) = t.put("/api/v1/sim/disturbances", json!({"drive": {"kind": "trip"}})).await;
    assert!(s.is_success(), "{v}");
    b.wait("!document.querySelector('#ov-drive-reset').hidden", 20).await;
    b.click_confirm("#ov-drive-reset").await;
    // Its audit row says the disturbance setting changed with it.
    t.event_where("operator", |e| {
        e["action"] == "drive.reset"
            && e["user"] == "otto"
            && e["new"] == "enable edge; the simulated trip cleared (drive: none)"
    })
    .await;
    b.wait("document.querySelector('#ov-drive-reset').hidden && window.filmline.snap.line.ready", 20).await;
    assert_eq!(t.status().await["disturbances"]["drive"]["kind"], "none");
    assert_eq!(b.text("#ov-drive-msg").await, "");
    b.login(&base_of(&t), "vera", "vera-password-1").await;
    b.click(".tab[data-tab=alarms]").await;
    assert_eq!(b.eval("document.querySelectorAll('#alarm-table button.ack').length").await, json!(0));
    assert_eq!(b.eval("document.querySelectorAll('#alarm-banner button.ack').length").await, json!(0));
    let status = b.eval("fetch('/api/v1/alarms/thin_deviation/ack', {method: 'POST', credentials: 'same-origin'}).then(r => r.status)").await;
    assert_eq!(status, json!(403));
    assert_eq!(
        b.eval("document.querySelectorAll('.faceplate button[data-mode]:not([hidden])').length").await,
        json!(0),
        "viewer sees no mode buttons"
    );
    // Nor the labels of inputs hidden from the role.
    assert_eq!(
        b.eval(
            "[...document.querySelectorAll('label')].filter((l) => { const c = l.querySelector('input, select');
                return c && !l.closest('[hidden][data-role]') && c.closest('[hidden][data-role]'); })
              .map((l) => l.textContent.trim())"
        )
        .await,
        json!([]),
        "a viewer sees labels of inputs hidden from them"
    );
    // The security trail is the admin's: no `auth` kind to choose in the event list.
    assert_eq!(
        b.eval("[...document.querySelectorAll('#ev-kind option')].filter((o) => !o.hidden).map((o) => o.textContent).includes('auth')")
            .await,
        json!(false)
    );
    // The event list pages back from its oldest event by (time, id): pages of two here.
    b.eval("(() => { window.filmline.evPage = 2; const s = document.querySelector('#ev-kind'); s.value = 'operator'; s.dispatchEvent(new Event('change')); })()").await;
    b.wait("document.querySelectorAll('#ev-table tbody tr').length === 2", 10).await;
    b.click("#ev-older").await;
    b.wait("document.querySelectorAll('#ev-table tbody tr').length === 4", 10).await;
    let listed = b.eval("window.filmline.events.filter((e) => e.kind === 'operator' && e.id).map((e) => e.id)").await;
    let listed: Vec<i64> = listed.as_array().unwrap().iter().map(|v| v.as_i64().unwrap()).collect();
    assert!(listed.len() >= 4, "{listed:?}");
    let next = t.get(&format!("/api/v1/events?kind=operator&order=desc&limit=2&after={}", listed[1])).await;
    let next: Vec<i64> = next.as_array().unwrap().iter().map(|e| e["id"].as_i64().unwrap()).collect();
    assert_eq!(next, listed[2..4], "the second page goes on after the first one's last event");
    // A double click asks for one page, not the same page twice.
    b.eval("(() => { const e = document.querySelector('#ev-older'); e.click(); e.click(); })()").await;
    b.wait("document.querySelectorAll('#ev-table tbody tr').length === 6", 10).await;
    tokio::time::sleep(Duration::from_millis(500)).await;
    let ids = b.eval("window.filmline.events.filter((e) => e.kind === 'operator' && e.id).map((e) => e.id)").await;
    let ids: Vec<i64> = ids.as_array().unwrap().iter().map(|v| v.as_i64().unwrap()).collect();
    let mut unique = ids.clone();
    unique.dedup();
    assert_eq!((ids.len(), unique.len()), (6, 6), "{ids:?}");
    // A resync of the live socket reloads the first page and keeps the older ones loaded.
    b.eval(
        "window.filmline.ws.onmessage({data: JSON.stringify({type: 'snapshot', resync: true, t_ms: window.filmline.snap.t_ms})})",
    )
    .await;
    tokio::time::sleep(Duration::from_millis(1000)).await;
    b.wait("document.querySelectorAll('#ev-table tbody tr').length >= 6", 10).await;
    let kept = b.eval("window.filmline.events.filter((e) => e.kind === 'operator' && e.id).map((e) => e.id)").await;
    let kept: Vec<i64> = kept.as_array().unwrap().iter().map(|v| v.as_i64().unwrap()).collect();
    assert!(ids.iter().all(|id| kept.contains(id)), "older pages dropped by a resync: {ids:?} → {kept:?}");
    // Kinds chosen in quick succession: the answer for the one chosen first (notes, held until
    // the other is shown) comes last and does not replace the list of the one chosen after it.
    let many_kinds = "new Set(window.filmline.events.map((e) => e.kind)).size > 1";
    b.eval(&format!(
        "(() => {{ window.filmline.evPage = 300; window.heldDone = false; {HOLD} \
           holdFirst('kind=note&since', () => {many_kinds}); \
           const s = document.querySelector('#ev-kind'); \
           s.value = 'note'; s.dispatchEvent(new Event('change')); \
           s.value = ''; s.dispatchEvent(new Event('change')); }})()"
    ))
    .await;
    b.wait("window.heldDone", 20).await;
    assert_eq!(b.eval(many_kinds).await, json!(true), "the list of every kind was replaced by the notes");

    // The production report, as a viewer: the historian's KPIs of the last shift.
    b.click(".tab[data-tab=report]").await;
    b.wait("(window.filmline.report || {}).samples > 100", 20).await;
    b.wait("document.querySelector('#rep-table tbody').textContent.includes('within ±1 %')", 10).await;
    b.wait("document.querySelector('#rep-other').textContent.includes('cascade closed')", 10).await;
    b.wait("document.querySelector('#rep-notes tbody').textContent.includes('die bolts 12-14 adjusted')", 10).await;
    // The grade applied earlier, ended by the setpoint set by hand, is a run of its own (in the
    // last day: at this speed-up a shift may not reach back to it).
    b.eval("(() => { const s = document.querySelector('#rep-period'); s.value = '86400'; s.dispatchEvent(new Event('change')); })()").await;
    b.wait("document.querySelector('#rep-grades tbody').textContent.startsWith('PET 85.2')", 10).await;
    b.screenshot("report").await;
    // Printed: the report on its own (no header, tabs or controls), saying when and by whom.
    b.eval("window.dispatchEvent(new Event('beforeprint'))").await;
    b.call("Emulation.setEmulatedMedia", json!({"media": "print"})).await;
    let printed = b
        .eval(
            "[...['header.top', 'nav.tabs', '#rep-refresh', '#rep-period', '#rep-printed', '#rep-table']
                .map((q) => getComputedStyle(document.querySelector(q)).display),
              document.querySelector('#rep-printed').textContent]",
        )
        .await;
    b.call("Emulation.setEmulatedMedia", json!({"media": ""})).await;
    let shown = printed.as_array().unwrap();
    assert_eq!(
        &shown[..6],
        &[json!("none"), json!("none"), json!("none"), json!("none"), json!("block"), json!("table")]
    );
    let line = shown[6].as_str().unwrap();
    assert!(
        line.starts_with("filmline production report · printed 20") && line.contains(" by vera · line time 20"),
        "{line}"
    );
    assert_eq!(b.eval("getComputedStyle(document.querySelector('#rep-printed')).display").await, json!("none"));
    // That grade's run as the period: the report of exactly it.
    let run = b.eval("(() => { const g = window.filmline.report.grades.find((g) => g.name === 'PET 85.2'); return [g.from, g.to]; })()").await;
    b.click("#rep-grades button[data-from]").await;
    b.wait(
        &format!(
            "document.querySelector('#rep-period').value === 'period' && !document.querySelector('#rep-span').hidden \
             && window.filmline.report.from === {from} && window.filmline.report.to === {to}",
            from = run[0],
            to = run[1]
        ),
        10,
    )
    .await;
    // A period of one's own that the server cannot read: refused naming the field, nothing shown.
    b.fill("#rep-from", "yesterday").await;
    b.click("#rep-refresh").await;
    b.wait("document.querySelector('#rep-msg').textContent.startsWith('from: ')", 10).await;
    assert_eq!(b.eval("document.querySelector('#rep-from').getAttribute('aria-invalid')").await, json!("true"));
    assert_eq!(b.eval("document.querySelector('#rep-table tbody').children.length").await, json!(0));
    // Written without its zone, as a shift start is typed ("2026-12-21 06:00"): read as UTC, as
    // every time on the page.
    let bare = |t: &Value| t.as_str().unwrap().trim_end_matches('Z').replacen('T', " ", 1);
    b.fill("#rep-from", &bare(&run[0])).await;
    b.fill("#rep-to", &bare(&run[1])).await;
    b.click("#rep-refresh").await;
    b.wait(
        &format!(
            "window.filmline.report && window.filmline.report.from === {} && window.filmline.report.to === {}",
            run[0], run[1]
        ),
        10,
    )
    .await;
    assert_eq!(b.text("#rep-msg").await, "");
    // Periods chosen in quick succession: the answer for the one chosen first comes last (held
    // until the other is shown), and does not replace it.
    let span_h = "(Date.parse(window.filmline.report.to) - Date.parse(window.filmline.report.from)) / 3.6e6";
    b.eval(&format!(
        "(() => {{ window.heldDone = false; {HOLD} \
           holdFirst('/api/v1/report', () => window.filmline.report && {span_h} === 8); \
           const s = document.querySelector('#rep-period'); \
           s.value = '604800'; s.dispatchEvent(new Event('change')); \
           s.value = '28800'; s.dispatchEvent(new Event('change')); }})()"
    ))
    .await;
    b.wait("window.heldDone", 30).await;
    assert_eq!(b.eval(span_h).await, json!(8), "the report shown is not the period chosen last");
    // Signed out and in again on the report tab, without a reload: nothing of the last session's
    // report stays, and the tab loads afresh once the status is in.
    b.eval("window.oldReport = window.filmline.report").await;
    b.click("#logout-btn").await;
    b.wait("!document.querySelector('#login-view').hidden", 10).await;
    assert_eq!(b.eval("document.querySelector('#rep-table tbody').children.length").await, json!(0));
    b.login_here("vera", "vera-password-1").await;
    b.wait("window.filmline.report && window.filmline.report !== window.oldReport", 20).await;
    b.wait("document.querySelector('#rep-table tbody').children.length > 0", 10).await;

    // A viewer has no Users tab, but changes their own password.
    assert_eq!(b.eval("document.querySelector('.tab[data-tab=users]').hidden").await, json!(true));
    b.click("#pw-btn").await;
    b.fill("#pw-current", "not-my-password").await;
    b.fill("#pw-new", "vera-new-password").await;
    b.fill("#pw-repeat", "vera-new-password").await;
    b.click("#pw-ok").await;
    b.wait("document.querySelector('#pw-msg').textContent === 'current: wrong password'", 10).await;
    b.fill("#pw-current", "vera-password-1").await;
    b.fill("#pw-new", "vera-new-password").await;
    b.fill("#pw-repeat", "vera-new-password").await;
    b.click("#pw-ok").await;
    b.wait("document.querySelector('#pw-done').textContent.startsWith('password changed')", 10).await;
    b.click("#pw-cancel").await;
    b.login(&base_of(&t), "vera", "vera-new-password").await;

    // A login in another tab (here from the page itself: the cookie is shared) replaces this
    // tab's session, so its requests act as that user: at its next check the page follows (the
    // header, the role's tabs) and says why.
    assert_eq!(b.eval("document.querySelector('.tab[data-tab=users]').hidden").await, json!(true));
    let login = format!(
        "fetch('/api/v1/auth/login', {{method: 'POST', headers: {{'Content-Type': 'application/json'}}, \
         body: JSON.stringify({{username: 'admin', password: '{ADMIN_PW}'}})}}).then((r) => r.status)"
    );
    assert_eq!(b.eval(&login).await, json!(200));
    b.eval("checkWho()").await;
    b.wait("document.querySelector('#who').textContent === 'admin (admin)'", 10).await;
    assert_eq!(b.eval("document.querySelector('.tab[data-tab=users]').hidden").await, json!(false));
    let said = b.eval("document.querySelector('#session-warn').textContent").await;
    assert_eq!(said, json!("now signed in as admin (admin): a login in another tab replaced this session"));
    // The word on it goes after five minutes (here the page's copy is moved on). (Following
    // the login started the page afresh: connected again first.)
    b.wait("window.filmline.connected", 20).await;
    b.eval("window.filmline.whoNote.until = 0; renderSession()").await;
    b.wait("document.querySelector('#session-warn').hidden", 10).await;
    // Also in a session's last quarter hour, whose warning asks who it is afresh itself.
    b.eval("window.filmline.me.ends_ms = Date.now() + 10 * 60000 - 1000; renderSession()").await;
    b.wait("!document.querySelector('#session-warn').hidden", 10).await;
    let login = login.replace("username: 'admin'", "username: 'otto'").replace(ADMIN_PW, "otto-password-1");
    assert_eq!(b.eval(&login).await, json!(200));
    b.eval("renderSession()").await;
    b.wait("document.querySelector('#who').textContent === 'otto (operator)'", 10).await;
    assert_eq!(b.eval("document.querySelector('.tab[data-tab=users]').hidden").await, json!(true));
    b.wait("window.filmline.connected", 20).await;
    b.eval("window.filmline.whoNote.until = 0; renderSession()").await;
    b.wait("document.querySelector('#session-warn').hidden", 10).await;

    // A tablet in portrait: nothing wider than the screen.
    b.call(
        "Emulation.setDeviceMetricsOverride",
        json!({"width": 768, "height": 1024, "deviceScaleFactor": 1, "mobile": true}),
    )
    .await;
    b.click(".tab[data-tab=overview]").await;
    tokio::time::sleep(Duration::from_millis(300)).await;
    let w = b.eval("document.documentElement.scrollWidth").await.as_f64().unwrap();
    assert!(w <= 769.0, "page {w} px wide on a 768 px tablet");
    b.screenshot("tablet-overview").await;

    // The last quarter hour of a session is announced; a session that ran out says so at the
    // login (here the page's copy of the session is moved on, as the clock would).
    assert_eq!(b.eval("document.querySelector('#session-warn').hidden").await, json!(true));
    b.eval("window.filmline.me.ends_ms = Date.now() + 10 * 60000 - 1000; renderSession()").await;
    assert_eq!(
        b.eval("[document.querySelector('#session-warn').hidden, document.querySelector('#session-warn').textContent]")
            .await,
        json!([false, "session ends in 10 min: log out and in again to go on"])
    );
    // While it shows, the session is asked afresh (a login in another tab replaces it): this one
    // has hours left, so the warning goes. (Asked only while the live stream is up: a loaded
    // machine can have it reconnecting after the tablet's resize.)
    b.wait("window.filmline.connected", 20).await;
    b.eval("renderSession()").await;
    b.wait("document.querySelector('#session-warn').hidden", 10).await;
    // A browser clock that runs ahead by all but ten minutes of the session: the countdown is on
    // the seconds the server says are left, so there is no warning (by the browser's own clock
    // against `expires_at`, there would be).
    let skewed = b
        .eval(
            "(async () => { const real = Date.now; \
             Date.now = () => real() + Date.parse(window.filmline.me.expires_at) - real() - 10 * 60000; \
             try { window.filmline.me = await fetchMe(); await renderSession(); \
                   return document.querySelector('#session-warn').hidden; } \
             finally { Date.now = real; } })()",
        )
        .await;
    assert_eq!(skewed, json!(true), "a fast browser clock warned of the session's end");
    b.eval("window.filmline.me.ends_ms = Date.now() + 10 * 60000 - 1000; renderSession()").await;
    b.eval("window.filmline.me.ends_ms = Date.now() - 1000; signedOut()").await;
    b.wait("!document.querySelector('#login-view').hidden", 10).await;
    let said = b.eval("document.querySelector('#login-error').textContent").await;
    assert!(
        said.as_str().is_some_and(|t| t.starts_with("Your session ended at ") && t.ends_with(" UTC: log in again.")),
        "{said}"
    );

    assert!(b.errors.is_empty(), "console errors: {:#?}", b.errors);
    let _ = b.child.kill().await;
    t.stop().await;
}

/// Page code for the late-answer checks: `holdFirst(part, released)` holds the first request
/// whose URL contains `part` until `released()` is true (the newer load has been shown; 5 s at
/// most, well inside the page's own request timeout), lets it through, and sets
/// `window.heldDone` half a second after its answer, or its failure, reached the page (which
/// handles it at once: the body is read already).
const HOLD: &str = "window.holdFirst = (part, released) => { const real = window.fetch; let held = true; \
    window.fetch = (url, o) => { \
      if (!held || !String(url).includes(part)) return real(url, o); \
      held = false; window.fetch = real; \
      const gate = new Promise((go) => { const t0 = Date.now(); \
        const iv = setInterval(() => { if (released() || Date.now() - t0 > 5000) { clearInterval(iv); go(); } }, 50); }); \
      return gate.then(() => real(url, o)).then((r) => r.text().then((text) => \
        new Response(text, { status: r.status, headers: r.headers }))) \
        .finally(() => setTimeout(() => { window.heldDone = true; }, 500)); }; };";

/// Page code as [`HOLD`], but the first request whose URL contains `part` goes at once and its
/// answer is held: `holdAnswer(part, released)` (an answer to a request of then, read later).
const HOLD_ANSWER: &str = "window.holdAnswer = (part, released) => { const real = window.fetch; let held = true; \
    window.fetch = (url, o) => { \
      if (!held || !String(url).includes(part)) return real(url, o); \
      held = false; window.fetch = real; \
      return real(url, o).then((r) => r.text().then((text) => new Promise((go) => { const t0 = Date.now(); \
        const iv = setInterval(() => { if (released() || Date.now() - t0 > 5000) { clearInterval(iv); \
          go(new Response(text, { status: r.status, headers: r.headers })); } }, 50); }))) \
        .finally(() => setTimeout(() => { window.heldDone = true; }, 500)); }; };";

fn base_of(t: &crate::api::TestApp) -> String {
    t.base.clone()
}
