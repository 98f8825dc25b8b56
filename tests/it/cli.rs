//! The engineers' command-line tools, run as a user would.

use std::process::Command;

/// A child process killed (and reaped) when dropped: a test that fails half-way leaves no
/// server running behind it.
struct Reaped(std::process::Child);

impl std::ops::Deref for Reaped {
    type Target = std::process::Child;
    fn deref(&self) -> &Self::Target {
        &self.0
    }
}

impl std::ops::DerefMut for Reaped {
    fn deref_mut(&mut self) -> &mut Self::Target {
        &mut self.0
    }
}

impl Drop for Reaped {
    fn drop(&mut self) {
        if matches!(self.0.try_wait(), Ok(None)) {
            let _ = self.0.kill();
        }
        let _ = self.0.wait();
    }
}

fn filmline(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_filmline")).args(args).output().unwrap()
}

#[test]
fn design_json_has_the_documented_fields() {
    let out = filmline(&[
        "design",
        "--a",
        "1,-0.8",
        "--b",
        "0.4,0.6",
        "--delay",
        "1",
        "--n1",
        "1",
        "--n2",
        "3",
        "--nu",
        "3",
        "--lambda",
        "0.8",
        "--samples",
        "5",
        "--json",
    ]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["step_response"].as_array().unwrap().len(), 3);
    assert_eq!(v["g_matrix"].as_array().unwrap().len(), 3);
    assert!((v["gain"][0].as_f64().unwrap() - 0.133391).abs() < 1e-6);
    assert!((v["closed_loop"]["y"][1].as_f64().unwrap() - 0.226566).abs() < 1e-6);
    assert_eq!(v["closed_loop"]["u"].as_array().unwrap().len(), 5);
    assert_eq!(v["controller"]["r"][0], serde_json::json!(1.0));
    assert_eq!(v["robustness"]["closed_loop_stable"], serde_json::json!(true));
    assert!(v["robustness"]["gain_margin"].as_f64().unwrap() > 1.0, "{}", v["robustness"]);
    // A polynomial given twice is refused, not joined into one ([1, -0.8, 1, -0.5]).
    let out = filmline(&["design", "--a", "1,-0.8", "--a", "1,-0.5", "--b", "0.4", "--n2", "3", "--lambda", "1"]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(err.contains("--a"), "{err}");
    // A bad upper limit is named as such.
    let out = filmline(&["design", "--a", "1,-0.8", "--b", "0.4", "--n2", "3", "--lambda", "1", "--u-max", "NaN"]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(err.starts_with("error: --u-max: "), "{err}");
}

#[test]
fn bad_arguments_name_the_argument_and_exit_2() {
    for (args, needle) in [
        (vec!["design", "--a", "1,-0.8", "--b", "0.4", "--n2", "3", "--nu", "5", "--lambda", "0.8"], "--nu"),
        (vec!["design", "--a", "1,-0.8", "--b", "0.4", "--n2", "3", "--lambda", "-1"], "--lambda"),
        (vec!["design", "--a", "2,-0.8", "--b", "0.4", "--n2", "3", "--lambda", "1"], "--a"),
        (vec!["design", "--a", "1,-0.8", "--b", "0.4", "--n2", "3", "--lambda", "1", "--delay", "0"], "--delay"),
        (vec!["design", "--a", "1,x", "--b", "0.4", "--n2", "3", "--lambda", "1"], "--a"),
        (vec!["identify", "--csv", "/nonexistent.csv", "--na", "1", "--nb", "1"], "--csv"),
        (vec!["identify", "--csv", "/dev/null", "--na", "1", "--nb", "1", "--beta-min", "1.5"], "--beta-min"),
        (vec!["identify", "--csv", "/dev/null", "--na", "1", "--nb", "1", "--p0", "1e308"], "--p0"),
        (vec!["identify", "--csv", "/dev/null", "--na", "1", "--nb", "1", "--gain-max", "-1"], "--gain-max"),
        (vec!["design", "--a", "1,-0.8", "--b", "0.4", "--lambda", "1"], "--n2"),
        (vec!["design", "--a", "1,-0.8", "--b", "0.4", "--n2", "3", "--lambda", "abc"], "--lambda"),
        (vec!["design", "--frobnicate"], "--frobnicate"),
        (vec!["assess", "--csv", "/nonexistent.csv", "--delay", "3"], "--csv"),
        // The file named once.
        (vec!["simulate", "--scenario", "/nonexistent.toml"], "--scenario: /nonexistent.toml: No such file"),
        (vec!["assess", "--csv", "/dev/null", "--delay", "0"], "--delay"),
        (vec!["assess", "--csv", "/dev/null", "--delay", "3", "--order", "99"], "--order"),
        (
            vec!["line-sim", "--can", "socketcand://127.0.0.1:1/can0", "--nodes", "drive,extruder"],
            "--nodes: unknown node",
        ),
        (vec!["line-sim", "--can", "socketcand://127.0.0.1:1/can0", "--nodes", ","], "--nodes: name at least one"),
        (
            vec!["assess", "--csv", "/dev/null", "--delay", "3", "--setpoint", "inf"],
            "--setpoint: must be a finite number",
        ),
    ] {
        let out = filmline(&args);
        assert_eq!(out.status.code(), Some(2), "{args:?}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(needle), "{args:?}: {err}");
        assert_eq!(err.trim_end().lines().count(), 1, "{args:?}: not one line: {err}");
    }
}

#[test]
fn design_prints_a_readable_table_without_json() {
    let out = filmline(&["design", "--a", "1,-0.8", "--b", "0.4", "--delay", "2", "--n2", "4", "--lambda", "0.1"]);
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("K = [0.000000, 0.231084, 0.415950, 0.563844]"), "{text}");
    assert!(text.contains("closed loop"), "{text}");
    assert!(text.contains("control law (unconstrained): R Δu = −S y + …, R = [1.000000"), "{text}");
    for line in ["plant gain the loop stands", "phase margin", "extra dead time it stands", "modulus margin"] {
        assert!(text.contains(line), "{line}: {text}");
    }
    // λ = 0.1 on this model: gain margin 1.62, no sample of extra dead time, modulus 0.38.
    assert!(text.contains("below the usual guideline (gain ×2 (lower limit ≤ ×0.5), phase 30°, 1 sample of dead time, modulus 0.5): gain margin, extra dead time, modulus margin\n"), "{text}");
    let out =
        filmline(&["design", "--a", "1,-0.8", "--b", "0.4", "--delay", "2", "--n2", "4", "--lambda", "0.1", "--json"]);
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["below_guideline"], serde_json::json!(["gain_margin", "delay_margin_samples", "modulus_margin"]));
    let out = filmline(&["design", "--a", "1,-0.8", "--b", "0.4", "--delay", "2", "--n2", "4", "--lambda", "5"]);
    assert!(String::from_utf8_lossy(&out.stdout).contains("  every margin meets the usual guideline ("));
    // A PI on the same model beside it; its settings come together or not at all.
    let pi = ["design", "--a", "1,-0.8", "--b", "0.4", "--delay", "2", "--n2", "4", "--lambda", "0.1"];
    let out = filmline(&[&pi[..], &["--pi-kc", "0.5", "--pi-ti-s", "60", "--period-s", "15"]].concat());
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("PI on the same model: R = [1.000000], S = [0.625000, -0.500000]"), "{text}");
    assert_eq!(text.matches("phase margin").count(), 2, "{text}");
    let out = filmline(&[&pi[..], &["--pi-kc", "0.5", "--period-s", "15"]].concat());
    assert_eq!(out.status.code(), Some(2), "{}", String::from_utf8_lossy(&out.stderr));
    let out = filmline(&[&pi[..], &["--pi-kc", "0.5", "--pi-ti-s", "0", "--period-s", "15"]].concat());
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--pi-ti-s"), "{}", String::from_utf8_lossy(&out.stderr));
    // A loop the model as plant makes unstable says so instead of margins.
    let out = filmline(&["design", "--a", "1,-0.5", "--b", "1,2", "--n2", "1", "--lambda", "0"]);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.contains("robustness: the closed loop is unstable with the model as plant (largest pole |z| = 2.0000)"),
        "{text}"
    );
}

#[test]
fn identify_recovers_a_model_from_csv() {
    // y(t) = 1.2 y(t−1) − 0.4 y(t−2) + 0.5 u(t−1) + 0.3 u(t−2), PRBS-like input.
    let (a1, a2, b0, b1) = (-1.2, 0.4, 0.5, 0.3);
    let mut seed = 12345u64;
    let mut u = Vec::new();
    for _ in 0..400 {
        seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        u.push(if seed >> 63 == 0 { 1.0 } else { -1.0 });
    }
    let mut y = vec![0.0; u.len()];
    for t in 2..u.len() {
        y[t] = -a1 * y[t - 1] - a2 * y[t - 2] + b0 * u[t - 1] + b1 * u[t - 2];
    }
    let dir = std::env::temp_dir().join(format!("filmline-identify-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("run.csv");
    let identify = |rows: usize| {
        let mut text = String::from("t,u,y\n");
        for t in 0..rows {
            text.push_str(&format!("{t},{},{}\n", u[t], y[t]));
        }
        std::fs::write(&path, text).unwrap();
        let out = filmline(&[
            "identify",
            "--csv",
            path.to_str().unwrap(),
            "--na",
            "2",
            "--nb",
            "2",
            "--delay",
            "1",
            "--expect-gain",
            "positive",
        ]);
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        serde_json::from_slice::<serde_json::Value>(&out.stdout).unwrap()
    };
    let v = identify(u.len());
    let a: Vec<f64> = serde_json::from_value(v["a"].clone()).unwrap();
    let b: Vec<f64> = serde_json::from_value(v["b"].clone()).unwrap();
    for (got, want) in a.iter().zip([1.0, a1, a2]).chain(b.iter().zip([b0, b1])) {
        assert!((got - want).abs() < 1e-6, "{a:?} {b:?}");
    }
    assert_eq!(v["passed_checks"], true);
    assert!(v["residual_rms"].as_f64().unwrap() < 1e-6);
    // Fitted on the first 267 rows, it predicts the last 133 as well.
    assert_eq!(v["holdout_rows"], 133);
    assert!(v["holdout_residual_rms"].as_f64().unwrap() < 1e-6, "{v}");
    // Too few rows to hold a third out.
    let short = identify(50);
    assert!(short["holdout_residual_rms"].is_null() && short["holdout_rows"] == 0, "{short}");
    let ff = v["forgetting_factor"].as_f64().unwrap();
    assert!((0.8..=1.0).contains(&ff));
    assert_eq!(v["breaks"], 0);
    // Rows 200 … 219 missing (`t` jumps): the fit restarts there rather than take rows 199 and
    // 220 as consecutive, so the model still explains every row it used exactly.
    let args = ["identify", "--csv", path.to_str().unwrap(), "--na", "2", "--nb", "2", "--delay", "1"];
    let mut text = String::from(
        "t,u,y
",
    );
    for t in (0..u.len()).filter(|t| !(200..220).contains(t)) {
        text.push_str(&format!(
            "{t},{},{}
",
            u[t], y[t]
        ));
    }
    std::fs::write(&path, &text).unwrap();
    let out = filmline(&args);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let gap: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!((gap["breaks"].as_u64(), gap["samples"].as_u64()), (Some(1), Some(380)), "{gap}");
    assert!(gap["residual_rms"].as_f64().unwrap() < 1e-6, "joined across the gap: {gap}");
    // Without `t` the same rows are taken as consecutive: the jump shows in the residual.
    let no_t: String = text.lines().map(|l| l.split_once(',').unwrap().1.to_string() + "\n").collect();
    std::fs::write(&path, no_t).unwrap();
    let joined: serde_json::Value = serde_json::from_slice(&filmline(&args).stdout).unwrap();
    assert!(joined["residual_rms"].as_f64().unwrap() > 1e-3, "{joined}");
    // RFC 3339 times (as the historian's CSV has them) are times too.
    let mut text = String::from("t,u,y\n");
    for t in (0..u.len()).filter(|t| !(200..220).contains(t)) {
        let at = filmline::api::rfc3339(1_800_000_000_000 + 15_000 * t as i64);
        text.push_str(&format!("{at},{},{}\n", u[t], y[t]));
    }
    std::fs::write(&path, &text).unwrap();
    let timed: serde_json::Value = serde_json::from_slice(&filmline(&args).stdout).unwrap();
    assert_eq!((timed["breaks"].as_u64(), timed["a"].clone()), (Some(1), gap["a"].clone()), "{timed}");
    // Times out of order are refused, naming the row.
    std::fs::write(&path, "t,u,y\n0,1,0\n1,1,0.5\n1,-1,0.9\n").unwrap();
    let out = filmline(&args);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("--csv") && err.contains("row 4"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

/// The input before a CSV's first row is not in it: `identify` makes up no move there. With a
/// delay of two samples the first prediction reaches back to that move; had `u(0)` stood in for
/// `u(−1)` (a move of 0), it would be off by `b0 · (u(0) − u(−1))`.
#[test]
fn identify_makes_up_no_input_before_the_first_row() {
    // y(t) = 0.6 y(t−1) + 0.5 u(t−2), run from before the file starts; u(−1) = −u(0).
    let mut seed = 99u64;
    let n = 300;
    let mut u = vec![0.0; n + 20];
    for v in u.iter_mut() {
        seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        *v = if seed >> 63 == 0 { 1.0 } else { -1.0 };
    }
    u[19] = -u[20];
    let mut y = vec![0.0; u.len()];
    for t in 2..u.len() {
        y[t] = 0.6 * y[t - 1] + 0.5 * u[t - 2];
    }
    let dir = tempdir();
    let path = dir.join("run.csv");
    let mut text = String::from("u,y\n");
    for t in 20..u.len() {
        text.push_str(&format!("{},{}\n", u[t], y[t]));
    }
    std::fs::write(&path, text).unwrap();
    let out = filmline(&["identify", "--csv", path.to_str().unwrap(), "--na", "1", "--nb", "1", "--delay", "2"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(v["residual_rms"].as_f64().unwrap() < 1e-6, "a move made up before the first row: {v}");
    assert_eq!(v["samples"], n, "{v}");
    let (a, b) = (v["a"][1].as_f64().unwrap(), v["b"][0].as_f64().unwrap());
    assert!((a + 0.6).abs() < 1e-6 && (b - 0.5).abs() < 1e-6, "{v}");
    std::fs::remove_dir_all(&dir).ok();
}

/// `assess` on logged data: an AR(1) deviation around a setpoint column, with rows of another
/// phase and rows without a measurement that must be left out, gives the analytic index.
#[test]
fn assess_gives_the_minimum_variance_benchmark_of_logged_data() {
    // e(t) = 0.9 e(t−1) + a(t): η(d = 3) = (1 + 0.81 + 0.6561)(1 − 0.81) = 0.4686.
    let mut rng = filmline::rng::Rng::new(5);
    let mut e = 0.0;
    let mut text = String::from("t,phase,pv,sp\n");
    for t in 0..8000 {
        e = 0.9 * e + rng.normal();
        let sp = if t < 4000 { 100.0 } else { 110.0 };
        text.push_str(&format!("{t},run,{},{sp}\n", sp + e));
        if t % 500 == 0 {
            text.push_str(&format!("{t},run,,{sp}\n")); // no measurement: skipped and counted
            text.push_str(&format!("{t},step1,999,{sp}\n")); // another phase: left out
        }
    }
    let dir = tempdir();
    let path = dir.join("log.csv");
    std::fs::write(&path, text).unwrap();
    let p = path.to_str().unwrap();
    let filtered =
        ["assess", "--csv", p, "--column", "pv", "--sp-column", "sp", "--delay", "3", "--where", "phase=run"];
    let out = filmline(&[&filtered[..], &["--json"]].concat());
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["samples"], 8000);
    assert_eq!(v["skipped_rows"], 16);
    assert_eq!(v["joined_gaps"], 16, "each left-out pair of rows is one joint in the series");
    let eta = v["harris"].as_f64().unwrap();
    assert!((eta - 0.4686).abs() < 0.04, "{v}");
    let red = v["achievable_reduction"].as_f64().unwrap();
    assert!((red - (1.0 - eta.sqrt())).abs() < 1e-12, "{v}");
    // Without the filter the 999 rows are in, and the error names the column that is missing.
    let out = filmline(&["assess", "--csv", p, "--column", "pv", "--sp-column", "sp", "--delay", "3", "--json"]);
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["samples"], 8016);
    let out = filmline(&["assess", "--csv", p, "--column", "thickness", "--delay", "3"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--column: no column `thickness`"));
    let out = filmline(&["assess", "--csv", p, "--column", "pv", "--delay", "3", "--where", "phase"]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("--where"));
    // A delay over half the series says nothing (and a huge one would have looped that long).
    for delay in ["4009", "1000000000000"] {
        let out = filmline(&["assess", "--csv", p, "--column", "pv", "--delay", delay]);
        assert_eq!(out.status.code(), Some(2), "--delay {delay}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains("--delay: must be at most half the 8016 samples (4008)"), "{err}");
    }
    // The table form says it in words.
    let out = filmline(&filtered);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains(&format!("Harris index {eta:.3}")) && text.contains("joined across 16 gap(s)"), "{text}");
    std::fs::remove_dir_all(&dir).ok();
}

fn scenario_path(name: &str) -> String {
    format!("{}/scenarios/{name}", env!("CARGO_MANIFEST_DIR"))
}

#[test]
fn simulate_prints_the_documented_json_and_writes_the_csv() {
    let dir = tempdir();
    let csv = dir.join("run.csv");
    let out = filmline(&[
        "simulate",
        "--scenario",
        &scenario_path("nominal.toml"),
        "--duration",
        "2h",
        "--out",
        csv.to_str().unwrap(),
        "--json",
    ]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    for side in ["thin", "thick"] {
        for k in ["within_1pct", "two_sigma_pct", "iae", "max_dev_pct", "mean_err_pct"] {
            assert!(v[side][k].is_number(), "{side}.{k} missing: {v}");
        }
        let w = v[side]["within_1pct"].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&w));
    }
    assert_eq!(v["sim_s"].as_f64().unwrap(), 7200.0);
    assert!(v["wall_s"].as_f64().unwrap() > 0.0);
    assert_eq!(v["controller"], "cgpc");
    let parts = std::fs::read_dir(&dir)
        .unwrap()
        .filter(|e| e.as_ref().unwrap().file_name().to_string_lossy().contains(".part"))
        .count();
    assert_eq!(parts, 0, "written in place, the part file gone");
    let text = std::fs::read_to_string(&csv).unwrap();
    let mut lines = text.lines();
    let header = lines.next().unwrap();
    for col in [
        "t_s",
        "outer_mode",
        "inner_mode",
        "thin_pv_um",
        "thin_sp_um",
        "outer_out_um",
        "thick_pv_um",
        "thick_sp_um",
        "speed_cmd_m_per_min",
    ] {
        assert!(header.split(',').any(|c| c == col), "no {col} in {header}");
    }
    let rows: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
    assert_eq!(rows.len(), 7200 / 15);
    // The outer loop's PV is on the samples it ran, one in eight (2 min of 15 s scans).
    let col = header.split(',').position(|c| c == "outer_pv_um").expect("an outer_pv_um column");
    let ran: Vec<usize> = (0..rows.len()).filter(|&k| !rows[k][col].is_empty()).collect();
    assert!(ran.len() > 10 && ran.len() <= rows.len() / 8 + 1, "{} outer samples", ran.len());
    assert!(ran.windows(2).all(|w| (w[1] - w[0]) % 8 == 0), "{ran:?}");
}

#[test]
fn simulate_is_deterministic_across_processes() {
    let run = || {
        let out = filmline(&[
            "simulate",
            "--scenario",
            &scenario_path("throughput_step.toml"),
            "--duration",
            "3h",
            "--controller",
            "pi",
            "--json",
        ]);
        assert!(out.status.success());
        let mut v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        v["wall_s"] = serde_json::Value::Null;
        v
    };
    assert_eq!(run(), run());
}

#[test]
fn seed_redraws_every_random_process_as_a_file_with_that_seed_would() {
    let json = |scenario: &str, seed: Option<&str>| {
        let mut args = vec!["simulate", "--scenario", scenario, "--duration", "3h", "--json"];
        if let Some(s) = seed {
            args.extend(["--seed", s]);
        }
        let out = filmline(&args);
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let mut v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        v["wall_s"] = serde_json::Value::Null;
        v
    };
    let shipped = scenario_path("throughput_walk.toml");
    let text = std::fs::read_to_string(&shipped).unwrap();
    assert!(text.lines().any(|l| l == "seed = 3"), "the test assumes the shipped seed 3");
    let dir = tempdir();
    let copy = dir.join("walk9.toml");
    std::fs::write(&copy, text.replace("\nseed = 3\n", "\nseed = 9\n")).unwrap();
    let (default, reseeded, file9) =
        (json(&shipped, None), json(&shipped, Some("9")), json(copy.to_str().unwrap(), None));
    assert_eq!(default["seed"], 3);
    assert_eq!(reseeded["seed"], 9);
    assert_eq!(reseeded, file9, "--seed 9 must be the file with seed = 9");
    assert_ne!(default["thin"], reseeded["thin"], "another seed, another draw");
    let out = filmline(&["compare", "--scenario", &shipped, "--duration", "3h", "--seed", "9"]);
    assert!(String::from_utf8_lossy(&out.stdout).starts_with("throughput random walk (seed 9)"));
    // `--dir` is the library of `--all`: with one scenario it would be ignored, so it is refused.
    let out = filmline(&["compare", "--scenario", &shipped, "--dir", "elsewhere"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--dir"), "{}", String::from_utf8_lossy(&out.stderr));
    // A sweep: each seed's run is the one `--seed` gives, and the table sums them up.
    let out = filmline(&["compare", "--scenario", &shipped, "--duration", "3h", "--seeds", "8-10", "--json"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let mut sweep: Vec<serde_json::Value> = serde_json::from_slice(&out.stdout).unwrap();
    let seeds: Vec<u64> = sweep.iter().map(|r| r["seed"].as_u64().unwrap()).collect();
    assert_eq!(seeds, [8, 8, 8, 9, 9, 9, 10, 10, 10], "three controllers per seed");
    sweep[3]["wall_s"] = serde_json::Value::Null;
    assert_eq!(sweep[3], reseeded, "the sweep's seed-9 CGPC run is `--seed 9`'s");
    let out = filmline(&["compare", "--scenario", &shipped, "--duration", "3h", "--seeds", "8,9,10"]);
    let table = String::from_utf8_lossy(&out.stdout);
    let row =
        table.lines().find(|l| l.starts_with("| throughput_walk.toml | 3 |")).unwrap_or_else(|| panic!("{table}"));
    let ratio = |k: usize| sweep[k]["thin"]["iae"].as_f64().unwrap() / sweep[k + 1]["thin"]["iae"].as_f64().unwrap();
    assert!(row.contains(&format!("9: {:.3}", ratio(3))), "{row}");
    let met = [0, 3, 6].iter().filter(|&&k| ratio(k) <= 0.7).count();
    assert!(row.ends_with(&format!("| {met} of 3 |")), "{row}");
    for bad in ["3-1", "x", "0-100", "1,,2"] {
        let out = filmline(&["compare", "--scenario", &shipped, "--seeds", bad]);
        assert_eq!(out.status.code(), Some(2), "{bad}");
        assert!(String::from_utf8_lossy(&out.stderr).contains("--seeds"), "{bad}");
    }
    let out = filmline(&["compare", "--scenario", &shipped, "--seeds", "1-2", "--seed", "3"]);
    assert_eq!(out.status.code(), Some(2), "--seed and --seeds together");
    let out = filmline(&["simulate", "--scenario", &shipped, "--seed", "soon"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--seed"), "{}", String::from_utf8_lossy(&out.stderr));
}

#[test]
fn bad_scenarios_and_arguments_are_named() {
    let dir = tempdir();
    let bad = dir.join("bad.toml");
    std::fs::write(&bad, "name = \"x\"\nduration = \"2h\"\nseed = 1\n[commissioning]\nmode = \"configured\"\n[[events]]\nat = \"1h\"\nkind = \"throughput_step\"\npct = 99.0\n").unwrap();
    let out = filmline(&["simulate", "--scenario", bad.to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("--scenario") && err.contains("events[0].pct"), "{err}");
    let out = filmline(&["simulate", "--scenario", &scenario_path("nominal.toml"), "--duration", "a while"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--duration"));
    let out = filmline(&["simulate", "--scenario", &scenario_path("nominal.toml"), "--controller", "mpc"]);
    assert_eq!(out.status.code(), Some(2));
    // A seed no scenario file could hold (TOML integers stop at 2⁶³ − 1).
    let out = filmline(&["simulate", "--scenario", &scenario_path("nominal.toml"), "--seed", "18446744073709551615"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--seed"), "{}", String::from_utf8_lossy(&out.stderr));
    let out = filmline(&["compare", "--all", "--seeds", "9223372036854775807-9223372036854775808"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--seeds"), "{}", String::from_utf8_lossy(&out.stderr));
    let out = filmline(&["simulate", "--scenario", "/nonexistent.toml"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("/nonexistent.toml"));
}

#[test]
fn compare_prints_all_three_controllers_and_draws_the_plot() {
    let dir = tempdir();
    let svg = dir.join("trend.svg");
    let out = filmline(&[
        "compare",
        "--scenario",
        &scenario_path("throughput_step.toml"),
        "--duration",
        "3h",
        "--plot",
        svg.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8_lossy(&out.stdout);
    for col in ["CGPC", "PI cascade", "single GPC", "thin within ±1 %", "thin IAE"] {
        assert!(text.contains(col), "{col} missing:\n{text}");
    }
    let parts = std::fs::read_dir(&dir)
        .unwrap()
        .filter(|e| e.as_ref().unwrap().file_name().to_string_lossy().contains(".part"))
        .count();
    assert_eq!(parts, 0);
    let svg = std::fs::read_to_string(&svg).unwrap();
    assert!(svg.starts_with("<svg") && (svg.contains("<polyline") || svg.contains("<path")), "not a plot");
    assert!(svg.contains("PI cascade"));
}

#[test]
fn compare_all_runs_a_library_into_one_table() {
    let dir = tempdir();
    for f in ["nominal.toml", "grade_change.toml"] {
        std::fs::copy(scenario_path(f), dir.join(f)).unwrap();
    }
    let out = filmline(&["compare", "--all", "--dir", dir.to_str().unwrap(), "--duration", "3h"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8_lossy(&out.stdout);
    assert_eq!(text.lines().filter(|l| l.starts_with("| ") && l.contains(".toml")).count(), 2, "{text}");
    let out = filmline(&["compare", "--all", "--dir", "/nonexistent"]);
    assert_eq!(out.status.code(), Some(2));
}

/// A run whose KPI window is empty (the drive tripped for good before the commissioning could
/// start) shows no numbers for it, not a perfect film; the summary's IAE ratio has three
/// decimals, so a ratio just above the 0.7 aim cannot print as 0.70.
#[test]
fn an_empty_kpi_window_shows_no_numbers_and_the_iae_ratio_has_three_decimals() {
    let dir = tempdir();
    let text = r#"
name = "tripped for good"
duration = "2h"
seed = 3
[commissioning]
mode = "auto"
step1 = "30min"
step2 = "30min"
[[events]]
at = "0s"
kind = "drive_fault"
fault = { kind = "trip" }
"#;
    let tripped = dir.join("tripped.toml");
    std::fs::write(&tripped, text).unwrap();
    let out = filmline(&["simulate", "--scenario", tripped.to_str().unwrap()]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let report = String::from_utf8_lossy(&out.stdout);
    let rows: Vec<&str> =
        report.lines().filter(|l| l.starts_with("  thin film ") || l.starts_with("  thick ")).collect();
    assert!(rows.len() >= 2 && rows[..2].iter().all(|l| l.contains("(no samples)") && !l.contains('%')), "{report}");
    assert!(String::from_utf8_lossy(&out.stderr).contains("did not complete"));
    std::fs::copy(scenario_path("nominal.toml"), dir.join("nominal.toml")).unwrap();
    let out = filmline(&["compare", "--all", "--dir", dir.to_str().unwrap(), "--duration", "2h"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let table = String::from_utf8_lossy(&out.stdout);
    let row = |f: &str| table.lines().find(|l| l.starts_with(&format!("| {f} "))).unwrap().to_string();
    let cells = |f: &str| row(f).split(" | ").map(str::to_string).collect::<Vec<_>>();
    assert_eq!(cells("tripped.toml")[1..4], ["— / — / —", "— / — / —", "—"], "{table}");
    let ratio = &cells("nominal.toml")[3];
    assert!(ratio.len() == 5 && ratio.parse::<f64>().is_ok(), "{ratio:?} in {table}");
}

fn tempdir() -> std::path::PathBuf {
    use std::sync::atomic::{AtomicU32, Ordering};
    static N: AtomicU32 = AtomicU32::new(0);
    let d =
        std::env::temp_dir().join(format!("filmline-cli-{}-{}", std::process::id(), N.fetch_add(1, Ordering::Relaxed)));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// `line-sim` refuses a watchdog time it would not run with (it was clamped without a word),
/// before it touches the bus.
#[test]
fn line_sim_refuses_a_watchdog_out_of_range_naming_the_flag() {
    for ms in ["0", "600000"] {
        let out = filmline(&["line-sim", "--can", "socketcand://127.0.0.1:1/x", "--watchdog-ms", ms]);
        assert_eq!(out.status.code(), Some(2), "{ms}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains("--watchdog-ms") && err.contains("[50, 60000]"), "{ms}: {err}");
    }
}

/// `filmline serve` as a process: an invalid setting stops start-up naming the key; after
/// `kill -9` the next start resumes the modes and setpoints.
#[test]
fn serve_refuses_bad_settings_and_survives_kill_9() {
    let out = filmline(&["serve", "--speedup", "-5"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--speedup"), "{}", String::from_utf8_lossy(&out.stderr));
    let out = Command::new(env!("CARGO_BIN_EXE_filmline"))
        .args(["serve"])
        .env("FILMLINE_SERVER__BIND", "not-an-address")
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    // Named by the variable that set it, not by a flag nobody typed.
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(err.starts_with("error: FILMLINE_SERVER__BIND: server.bind: "), "{err}");
    let out = filmline(&["serve", "--bind", "not-an-address"]);
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(err.starts_with("error: --bind: server.bind: "), "{err}");
    let out = Command::new(env!("CARGO_BIN_EXE_filmline"))
        .args(["serve"])
        .env("FILMLINE_SERVER__COLOUR", "red")
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(err.starts_with("error: FILMLINE_SERVER__COLOUR: ") && err.contains("colour"), "{err}");
    // A key mistyped with one underscore would be ignored without a word: refused by name.
    let out = Command::new(env!("CARGO_BIN_EXE_filmline"))
        .args(["serve", "--bind", "not-an-address"])
        .env("FILMLINE_SERVER_SPEEDUP", "60")
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(err.starts_with("error: FILMLINE_SERVER_SPEEDUP: not a configuration variable"), "{err}");
    // Another program's variable that is not Unicode is not ours to judge (no panic).
    #[cfg(unix)]
    {
        use std::os::unix::ffi::OsStrExt;
        let out = Command::new(env!("CARGO_BIN_EXE_filmline"))
            .args(["serve", "--bind", "not-an-address"])
            .env("JUNK", std::ffi::OsStr::from_bytes(b"\xff"))
            .output()
            .unwrap();
        assert_eq!(out.status.code(), Some(2), "{}", String::from_utf8_lossy(&out.stderr));
        assert!(String::from_utf8_lossy(&out.stderr).starts_with("error: --bind: "));
    }
    // The bus of a CAN line given for a simulated one: refused, not taken and ignored.
    // (On a port held here: a server that took the flag would fail to bind, not serve on.)
    let held = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let bind = held.local_addr().unwrap().to_string();
    let out = filmline(&["serve", "--can", "socketcand://127.0.0.1:1/can0", "--bind", &bind]);
    drop(held);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(err.starts_with("error: --can: the line is \"sim\""), "{err}");
    // A first start whose admin password will be refused leaves no empty database behind.
    let fresh = tempdir().join("first.db");
    let weak_start = || {
        let out = Command::new(env!("CARGO_BIN_EXE_filmline"))
            .args(["serve", "--bind", "127.0.0.1:0", "--db", fresh.to_str().unwrap()])
            .env("FILMLINE_ADMIN_PASSWORD", "short")
            .output()
            .unwrap();
        assert_ne!(out.status.code(), Some(0));
        let err = String::from_utf8_lossy(&out.stderr).into_owned();
        assert!(err.contains("FILMLINE_ADMIN_PASSWORD"), "{err}");
    };
    weak_start();
    assert!(!fresh.exists(), "a database was made for a start that failed");
    // One that exists (its only user no admin, so the start makes one and refuses the password)
    // is kept, with its user.
    let out = user_add("olga", "operator", &fresh, "olga-password-1");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    weak_start();
    assert!(fresh.exists(), "a failed start removed a database it did not make");
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    rt.block_on(async {
        let db = filmline::history::Db::open(&fresh).await.unwrap();
        let olga = filmline::history::queries::user(&db, "olga").await.unwrap();
        assert_eq!(olga.map(|u| u.role).as_deref(), Some("operator"));
        db.close().await;
    });
    // A field missing from the file is the file's, not blamed on a flag under the same table.
    let dir = std::env::temp_dir().join(format!("filmline-cfg-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("missing.toml");
    let text: String = filmline::config::DEFAULT_TOML
        .lines()
        .filter(|l| !l.starts_with("session_hours"))
        .map(|l| format!("{l}\n"))
        .collect();
    std::fs::write(&file, text).unwrap();
    let out = filmline(&["serve", "--config", file.to_str().unwrap(), "--bind", "127.0.0.1:0"]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(err.starts_with("error: --config: ") && err.contains("session_hours"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
    // A variable that sets a table is named for what is wrong inside it.
    let out = Command::new(env!("CARGO_BIN_EXE_filmline"))
        .args(["serve"])
        .env("FILMLINE_CASCADE__INNER__RLS", "{ na = 2 }")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(err.starts_with("error: FILMLINE_CASCADE__INNER__RLS: cascade.inner.rls"), "{err}");

    let dir = tempdir();
    let db = dir.join("f.db");
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    let start = || {
        use std::io::BufRead;
        let mut child = Reaped(
            Command::new(env!("CARGO_BIN_EXE_filmline"))
                .args(["serve", "--bind", "127.0.0.1:0", "--speedup", "1000", "--db", db.to_str().unwrap()])
                .env("FILMLINE_ADMIN_PASSWORD", "kill-nine-password")
                .stdout(std::process::Stdio::piped())
                .spawn()
                .unwrap(),
        );
        let mut line = String::new();
        std::io::BufReader::new(child.stdout.take().unwrap()).read_line(&mut line).unwrap();
        let addr = line.split("http://").nth(1).unwrap().split_whitespace().next().unwrap().to_string();
        (child, format!("http://{addr}"))
    };
    let (mut child, base) = start();
    rt.block_on(async {
        let c = reqwest::Client::new();
        let tok = login(&c, &base, "admin", "kill-nine-password").await;
        // Both loops measure (the outer one after a window of scans): the modes can be set.
        let status = || async {
            c.get(format!("{base}/api/v1/status"))
                .bearer_auth(&tok)
                .send()
                .await
                .unwrap()
                .json::<serde_json::Value>()
                .await
                .unwrap()
        };
        for _ in 0..300 {
            let s = status().await;
            let auto = s["loops"]["inner"]["permitted_modes"]
                .as_array()
                .is_some_and(|m| m.contains(&serde_json::json!("AUTO")));
            if auto && s["loops"]["outer"]["pv_quality"] == "good" {
                break;
            }
            tokio::time::sleep(std::time::Duration::from_millis(50)).await;
        }
        for (path, body) in [
            ("inner/mode", serde_json::json!({"mode": "AUTO"})),
            ("inner/mode", serde_json::json!({"mode": "CAS"})),
            ("outer/mode", serde_json::json!({"mode": "AUTO"})),
            ("outer/setpoint", serde_json::json!({"value": 86.0})),
        ] {
            let r = c.put(format!("{base}/api/v1/loops/{path}")).bearer_auth(&tok).json(&body).send().await.unwrap();
            assert!(r.status().is_success(), "{path}: {}", r.text().await.unwrap());
        }
        // Killed once the state with all of it is saved (as it is each tick it changes).
        use sqlx::Connection;
        let opts = sqlx::sqlite::SqliteConnectOptions::new().filename(&db).read_only(true);
        let mut conn = sqlx::SqliteConnection::connect_with(&opts).await.unwrap();
        let mut saved = false;
        for _ in 0..300 {
            let json: Option<String> =
                sqlx::query_scalar("SELECT json FROM control_state").fetch_optional(&mut conn).await.unwrap();
            let v: serde_json::Value =
                json.as_deref().map_or(serde_json::Value::Null, |j| serde_json::from_str(j).unwrap());
            if v["modes"]["outer"] == "AUTO" && v["modes"]["inner"] == "CAS" && v["outer"]["sp"] == 86.0 {
                saved = true;
                break;
            }
            tokio::time::sleep(std::time::Duration::from_millis(50)).await;
        }
        assert!(saved, "the state with the modes and setpoint was never saved");
        conn.close().await.unwrap();
    });
    child.kill().unwrap(); // SIGKILL: no graceful shutdown
    child.wait().unwrap();
    let (mut child, base) = start();
    rt.block_on(async {
        let c = reqwest::Client::new();
        let tok = login(&c, &base, "admin", "kill-nine-password").await;
        let mut s = serde_json::Value::Null;
        // (Up to 15 s: the resume waits for good scans again, and the suite shares two cores.)
        for _ in 0..300 {
            tokio::time::sleep(std::time::Duration::from_millis(50)).await;
            s = c.get(format!("{base}/api/v1/status")).bearer_auth(&tok).send().await.unwrap().json().await.unwrap();
            if s["loops"]["outer"]["mode"] == "AUTO" {
                break;
            }
        }
        if s["loops"]["outer"]["mode"] != "AUTO" {
            let _ = child.kill();
        }
        assert_eq!(s["loops"]["outer"]["mode"], "AUTO", "{}", s);
        assert_eq!(s["loops"]["inner"]["mode"], "CAS");
        assert_eq!(s["loops"]["outer"]["sp"], 86.0);
    });
    child.kill().unwrap();
    child.wait().unwrap();
}

/// `filmline user add NAME --role ROLE --db DB`, the password from the environment.
fn user_add(name: &str, role: &str, db: &std::path::Path, password: &str) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_filmline"))
        .args(["user", "add", name, "--role", role, "--db", db.to_str().unwrap()])
        .env("FILMLINE_USER_PASSWORD", password)
        .output()
        .unwrap()
}

#[test]
fn user_add_creates_a_user_who_can_log_in() {
    let dir = tempdir();
    let db = dir.join("u.db");
    let out = user_add("olga", "operator", &db, "olga-password-1");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let out = user_add("olga", "pilot", &db, "olga-password-1");
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--role"));
    let out = user_add("olga", "viewer", &db, "short");
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("password"));
    // A new name that does not begin with a letter or digit: refused, in a database that
    // exists and in one that does not (which is not created by the refusal).
    let nowhere = dir.join("none.db");
    for path in [&db, &nowhere] {
        let out = user_add("_svc", "viewer", path, "svc-password-12");
        assert_eq!(out.status.code(), Some(2), "{}", path.display());
        assert!(String::from_utf8_lossy(&out.stderr).contains("name: "), "{}", String::from_utf8_lossy(&out.stderr));
    }
    assert!(!nowhere.exists(), "a refused user add created a database");
    // An account an older rule allowed keeps its name: replaced (a new role) all the same.
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    rt.block_on(async {
        let db = filmline::history::Db::open(&db).await.unwrap();
        assert!(filmline::history::queries::put_user(&db, "_svc", "viewer", "not-a-hash", 1).await.unwrap());
        db.close().await;
    });
    let out = user_add("_svc", "operator", &db, "svc-password-12");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    rt.block_on(async {
        let db = filmline::history::Db::open(&db).await.unwrap();
        assert_eq!(filmline::history::queries::user(&db, "_svc").await.unwrap().unwrap().role, "operator");
        let u = filmline::history::queries::user(&db, "olga").await.unwrap().unwrap();
        assert_eq!(u.role, "operator");
        assert!(u.hash.starts_with("$argon2id$v=19$m=19456,t=2,p=1$"), "{}", u.hash);
        assert!(filmline::api::auth::verify_password("olga-password-1", &u.hash));
        db.close().await;
    });
}

/// `filmline can-hub`, `filmline line-sim` and `filmline serve --line can` as three processes
/// on one bus: the HMI sees a ready drive and good gauges; SIGTERM (a supervisor's stop) stops
/// each one gracefully, exit status 0.
#[test]
fn can_hub_line_sim_and_serve_as_processes() {
    use std::io::BufRead;
    let exe = env!("CARGO_BIN_EXE_filmline");
    // Closed before the stop: a program writing its last line to a closed pipe (`| tee log`
    // with `tee` gone first) must still stop cleanly.
    let mut outputs = Vec::new();
    let mut first_line = |child: &mut std::process::Child| {
        let mut line = String::new();
        let mut out = std::io::BufReader::new(child.stdout.take().unwrap());
        out.read_line(&mut line).unwrap();
        outputs.push(out);
        line
    };
    let mut hub = Reaped(
        Command::new(exe)
            .args(["can-hub", "--listen", "127.0.0.1:0"])
            .stdout(std::process::Stdio::piped())
            .spawn()
            .unwrap(),
    );
    let line = first_line(&mut hub);
    let addr = line.split("socketcand on ").nth(1).unwrap().split_whitespace().next().unwrap().to_string();
    let url = format!("socketcand://{addr}/can0");
    let mut sim = Reaped(
        Command::new(exe)
            .args(["line-sim", "--can", &url, "--speedup", "100", "--watchdog-ms", "3000"])
            .stdout(std::process::Stdio::piped())
            .spawn()
            .unwrap(),
    );
    assert!(first_line(&mut sim).contains("line-sim"));
    let dir = tempdir();
    let mut hmi = Reaped(
        Command::new(exe)
            .args(["serve", "--line", "can", "--can", &url, "--bind", "127.0.0.1:0", "--speedup", "100"])
            .args(["--db", dir.join("c.db").to_str().unwrap()])
            .env("FILMLINE_ADMIN_PASSWORD", "can-process-pw1")
            .env("FILMLINE_SERVER__CAN_DRIVE_TIMEOUT_MS", "3000")
            .stdout(std::process::Stdio::piped())
            .spawn()
            .unwrap(),
    );
    let line = first_line(&mut hmi);
    let base = format!("http://{}", line.split("http://").nth(1).unwrap().split_whitespace().next().unwrap());
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    let result = rt.block_on(async {
        let c = reqwest::Client::new();
        let tok = login(&c, &base, "admin", "can-process-pw1").await;
        let mut s = serde_json::Value::Null;
        for _ in 0..100 {
            tokio::time::sleep(std::time::Duration::from_millis(100)).await;
            s = c.get(format!("{base}/api/v1/status")).bearer_auth(&tok).send().await.unwrap().json().await.unwrap();
            if s["line"]["ready"] == true
                && s["loops"]["inner"]["pv_quality"] == "good"
                && s["loops"]["outer"]["pv_quality"] == "good"
            {
                break;
            }
        }
        // The drive is ready: its reset (an enable edge) is refused, nothing to reset, through
        // the separate processes as in one.
        let r = c.post(format!("{base}/api/v1/line/drive-reset")).bearer_auth(&tok).send().await.unwrap();
        (s, r.status())
    });
    drop(outputs);
    let mut stopped = Vec::new();
    for (name, mut p) in [("serve", hmi), ("line-sim", sim), ("can-hub", hub)] {
        let term = Command::new("kill").args(["-TERM", &p.id().to_string()]).status().unwrap();
        assert!(term.success());
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(20);
        let status = loop {
            if let Some(st) = p.try_wait().unwrap() {
                break Some(st);
            }
            if std::time::Instant::now() > deadline {
                let _ = p.kill();
                let _ = p.wait();
                break None;
            }
            std::thread::sleep(std::time::Duration::from_millis(50));
        };
        stopped.push((name, status));
    }
    for (name, status) in stopped {
        assert!(status.is_some_and(|s| s.success()), "{name} on SIGTERM: {status:?}");
    }
    let (s, reset) = result;
    assert_eq!(s["line"]["kind"], "can");
    assert_eq!(s["line"]["ready"], true, "{}", s["line"]);
    assert_eq!(s["loops"]["outer"]["pv_quality"], "good", "{}", s["loops"]["outer"]);
    assert!((s["loops"]["inner"]["pv"].as_f64().unwrap() - 1040.4).abs() < 10.0);
    assert_eq!(reset.as_u16(), 409);
}

/// Logs in over HTTP; the bearer token.
pub async fn login(c: &reqwest::Client, base: &str, user: &str, pw: &str) -> String {
    let v: serde_json::Value = c
        .post(format!("{base}/api/v1/auth/login"))
        .json(&serde_json::json!({"username": user, "password": pw}))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    v["token"].as_str().unwrap().to_string()
}

/// A stop that waits (here for a database another process holds locked, retried up to
/// `history.stop_grace_s`) is cut short by a second SIGTERM: at once, not cleanly (exit status
/// non-zero, saying so).
#[test]
fn a_second_sigterm_cuts_a_waiting_stop_short() {
    use std::io::BufRead;
    let dir = tempdir();
    let db = dir.join("held.db");
    let mut serve = Reaped(
        Command::new(env!("CARGO_BIN_EXE_filmline"))
            .args(["serve", "--bind", "127.0.0.1:0", "--speedup", "200", "--db", db.to_str().unwrap()])
            .env("FILMLINE_ADMIN_PASSWORD", "second-signal-pw1")
            .env("FILMLINE_HISTORY__STOP_GRACE_S", "600")
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap(),
    );
    let mut line = String::new();
    std::io::BufReader::new(serve.stdout.take().unwrap()).read_line(&mut line).unwrap();
    assert!(line.contains("serving"), "{line}");
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    let mut held = rt.block_on(async {
        use sqlx::Connection;
        let mut c = sqlx::SqliteConnection::connect_with(&sqlx::sqlite::SqliteConnectOptions::new().filename(&db))
            .await
            .unwrap();
        sqlx::query("BEGIN EXCLUSIVE").execute(&mut c).await.unwrap();
        // Samples come in meanwhile (about 13 ticks a second), held by the writer or waiting in
        // its channel while it waits for the database.
        tokio::time::sleep(std::time::Duration::from_millis(2000)).await;
        c
    });
    let pid = serve.id().to_string();
    let term = || assert!(Command::new("kill").args(["-TERM", &pid]).status().unwrap().success());
    term();
    std::thread::sleep(std::time::Duration::from_millis(1500));
    assert!(serve.try_wait().unwrap().is_none(), "the stop did not wait for the database");
    term();
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(10);
    let status = loop {
        if let Some(st) = serve.try_wait().unwrap() {
            break st;
        }
        assert!(std::time::Instant::now() < deadline, "a second SIGTERM did not cut the stop short");
        std::thread::sleep(std::time::Duration::from_millis(50));
    };
    let mut err = String::new();
    std::io::Read::read_to_string(&mut serve.stderr.take().unwrap(), &mut err).unwrap();
    assert_eq!(status.code(), Some(2), "{err}");
    assert!(err.contains("cut short by a second stop signal"), "{err}");
    // What was not written is counted lost: the writer's buffer and its channel (a record a
    // tick; the writer took only what had come before its batch got stuck on the lock).
    let lost: u64 = err
        .split(" history records written, ")
        .nth(1)
        .and_then(|r| r.split(" lost").next())
        .and_then(|n| n.trim().parse().ok())
        .unwrap_or_else(|| panic!("no loss count: {err}"));
    assert!(lost >= 15, "{lost} lost after 2 s of ticks at 200×: {err}");
    rt.block_on(async { sqlx::query("ROLLBACK").execute(&mut held).await.unwrap() });
    let _ = std::fs::remove_dir_all(&dir);
}

/// A `--config` file shared with `serve` may choose PI; the runner's `--controller` chooses each
/// run's algorithm, and says that the file's choice is not used rather than dropping it unsaid.
#[test]
fn a_config_files_algorithm_is_said_to_be_unused_by_the_runner() {
    let dir = tempdir();
    let scenario = concat!(env!("CARGO_MANIFEST_DIR"), "/scenarios/nominal.toml");
    let run = |text: String| {
        let file = dir.join("algo.toml");
        std::fs::write(&file, text).unwrap();
        let out = filmline(&[
            "simulate",
            "--scenario",
            scenario,
            "--duration",
            "2h",
            "--json",
            "--config",
            file.to_str().unwrap(),
        ]);
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        String::from_utf8_lossy(&out.stderr).into_owned()
    };
    let pi = filmline::config::DEFAULT_TOML.replacen("algorithm = \"gpc\"", "algorithm = \"pi\"", 1);
    let err = run(pi);
    assert!(err.contains("cascade.algorithm = \"pi\" is not used here"), "{err}");
    assert!(!err.contains("single.algorithm"), "{err}");
    // The shipped choice (the runner's own start) is no news.
    let err = run(filmline::config::DEFAULT_TOML.to_string());
    assert!(!err.contains("algorithm"), "{err}");
}
