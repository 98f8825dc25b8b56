//! The engineers' command-line tools, run as a user would.

use std::process::Command;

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
    let mut text = String::from("t,u,y\n");
    for t in 0..u.len() {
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
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let a: Vec<f64> = serde_json::from_value(v["a"].clone()).unwrap();
    let b: Vec<f64> = serde_json::from_value(v["b"].clone()).unwrap();
    for (got, want) in a.iter().zip([1.0, a1, a2]).chain(b.iter().zip([b0, b1])) {
        assert!((got - want).abs() < 1e-6, "{a:?} {b:?}");
    }
    assert_eq!(v["passed_checks"], true);
    assert!(v["residual_rms"].as_f64().unwrap() < 1e-6);
    let ff = v["forgetting_factor"].as_f64().unwrap();
    assert!((0.8..=1.0).contains(&ff));
    std::fs::remove_dir_all(&dir).ok();
}
