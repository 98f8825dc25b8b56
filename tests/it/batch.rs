//! Identification and prediction checks on logged series (`control::batch`).

use filmline::control::Carima;
use filmline::control::batch::{Sample, from_log, holdout, holdout_split, identify, predict};
use filmline::control::rls::{GainSign, ModelChecks, RlsConfig};

/// `y(t) = 1.1 y(t−1) − 0.3 y(t−2) + 0.4 u(t−2) + 0.2 u(t−3)` (na = 2, nb = 2, d = 2, gain 3),
/// PRBS-like input; `u_applied(t) = u(t−1)` as the online loop records it.
fn plant_series(n: usize) -> (Carima, Vec<Sample>) {
    plant_series_d(n, 2)
}

/// The same plant with delay `d`.
fn plant_series_d(n: usize, d: usize) -> (Carima, Vec<Sample>) {
    let model = Carima::new(&[1.0, -1.1, 0.3], &[0.4, 0.2], d).unwrap();
    let mut seed = 99u64;
    let mut u = vec![0.0; n];
    for v in u.iter_mut().skip(1) {
        seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        *v = if seed >> 63 == 0 { 1.0 } else { -1.0 };
    }
    let mut y = vec![0.0; n];
    for t in (d + 1)..n {
        y[t] = 1.1 * y[t - 1] - 0.3 * y[t - 2] + 0.4 * u[t - d] + 0.2 * u[t - d - 1];
    }
    let series = (0..n).map(|t| Sample { y: Some(y[t]), u_applied: if t == 0 { 0.0 } else { u[t - 1] } }).collect();
    (model, series)
}

fn cfg() -> (RlsConfig, ModelChecks) {
    let rls = RlsConfig {
        na: 2,
        nb: 2,
        delay: 2,
        beta_min: 0.8,
        sigma0: 0.05,
        p0: 100.0,
        trace_max: 1e4,
        excitation_min: 0.0,
        dead_zone: 0.0,
    };
    let checks = ModelChecks {
        gain_sign: GainSign::Positive,
        gain_min_abs: 0.1,
        gain_max_abs: 10.0,
        pole_radius_max: 0.99,
        inverse_response_max: 0.1,
    };
    (rls, checks)
}

#[test]
fn identify_recovers_the_plant_across_bad_scans_and_a_break() {
    let (_, mut series) = plant_series(400);
    let (rls, checks) = cfg();
    let clean = identify(rls, checks, &series).unwrap();
    // Bad scans and a gap in the log: skipped (no spurious step enters), and the estimate is
    // the plant's as closely as without them.
    for t in [50, 51, 120, 300] {
        series[t].y = None;
    }
    series.insert(200, Sample { y: None, u_applied: f64::NAN });
    let found = identify(rls, checks, &series).unwrap();
    for (got, want) in found.a.iter().zip([1.0, -1.1, 0.3]).chain(found.b.iter().zip([0.4, 0.2])) {
        assert!((got - want).abs() < 1e-3, "{found:?}");
    }
    for (got, want) in found.a.iter().zip(&clean.a).chain(found.b.iter().zip(&clean.b)) {
        assert!((got - want).abs() < 1e-4, "{found:?} vs {clean:?}");
    }
    assert!(found.passed_checks, "{found:?}");
    assert!((found.gain.unwrap() - 3.0).abs() < 1e-2);
    assert_eq!(found.samples, 400, "the break is not a sample");
    // Orders the checks refuse (a negative gain expected).
    let checks = ModelChecks { gain_sign: GainSign::Negative, ..checks };
    let refused = identify(rls, checks, &series).unwrap();
    assert!(!refused.passed_checks && refused.rejection.unwrap().contains("wrong sign"));
}

#[test]
fn predict_scores_the_true_model_exactly_and_a_wrong_one_worse_than_no_change() {
    let (model, series) = plant_series(300);
    let p = predict(&model, &series, 4).unwrap();
    assert!(p.rms < 1e-9, "{p:?}");
    assert!(p.hold_rms > 0.5, "{p:?}");
    assert_eq!(p.horizon, 4);
    // A model of the wrong sign predicts worse than assuming nothing changes.
    let wrong = Carima::new(&[1.0, -1.1, 0.3], &[-0.4, -0.2], 2).unwrap();
    let q = predict(&wrong, &series, 4).unwrap();
    assert!(q.rms > q.hold_rms, "{q:?}");
    assert_eq!(q.count, p.count);
    // No prediction spans a break or starts from a bad scan.
    let mut broken = series.clone();
    broken.insert(150, Sample { y: None, u_applied: f64::NAN });
    let r = predict(&model, &broken, 4).unwrap();
    assert!(r.rms < 1e-9 && r.count < p.count, "{r:?} vs {p:?}");
    assert!(predict(&model, &series[..4], 4).is_none());
    // With a delay of 3 (the shipped inner loop) and the level moved across the break: the
    // first measurement after it is not predicted from before it.
    let (model3, series3) = plant_series_d(300, 3);
    let whole = predict(&model3, &series3, 4).unwrap();
    assert!(whole.rms < 1e-9, "{whole:?}");
    let mut restarted = series3.clone();
    for s in &mut restarted[150..] {
        s.y = s.y.map(|v| v + 20.0);
        s.u_applied += 5.0;
    }
    restarted.insert(150, Sample { y: None, u_applied: f64::NAN });
    let r = predict(&model3, &restarted, 4).unwrap();
    assert!(r.rms < 1e-9 && r.count < whole.count, "{r:?}");
    assert!(predict(&model, &series, 0).is_none());
}

#[test]
fn a_log_becomes_one_sample_per_input_with_breaks_at_gaps() {
    let u = [(0, 1.0), (15_000, 2.0), (30_000, 3.0), (90_000, 4.0), (105_000, 5.0)];
    let y = [(0, 10.0), (30_000, 30.0), (31_000, 99.0), (105_000, 50.0)];
    let s = from_log(&y, &u, 15_000.0, 7_500.0);
    let got: Vec<(Option<f64>, Option<f64>)> =
        s.iter().map(|x| (x.y, Some(x.u_applied).filter(|v| v.is_finite()))).collect();
    assert_eq!(
        got,
        [
            (Some(10.0), Some(1.0)),
            (None, Some(2.0)),
            (Some(30.0), Some(3.0)),
            (None, None),
            (None, Some(4.0)),
            (Some(50.0), Some(5.0)),
        ]
    );
    // A non-finite input is no sample: the gap it leaves is a break like any other.
    let u = [(0, 1.0), (15_000, f64::NAN), (30_000, 3.0)];
    let s = from_log(&[(30_000, 30.0)], &u, 15_000.0, 7_500.0);
    let got: Vec<(Option<f64>, bool)> = s.iter().map(|x| (x.y, x.u_applied.is_finite())).collect();
    assert_eq!(got, [(None, true), (None, false), (Some(30.0), true)]);
}

#[test]
fn an_outer_sample_late_by_one_skipped_inner_tick_is_a_break() {
    // Outer samples every 120 s; a stall that skipped k inner ticks (15 s) makes the next one
    // late by 15·k s. Each of k = 1…4 breaks the run; an on-time interval does not.
    for k in 1..=4_i64 {
        let late = 360_000 + 15_000 * k;
        let u = [(0, 1.0), (120_000, 2.0), (240_000, 3.0), (late, 4.0), (late + 120_000, 5.0)];
        let s = from_log(&[], &u, 120_000.0, 7_500.0);
        let breaks: Vec<usize> =
            s.iter().enumerate().filter(|(_, x)| !x.u_applied.is_finite()).map(|(i, _)| i).collect();
        assert_eq!(breaks, [3], "{k} skipped tick(s)");
    }
}

#[test]
fn holdout_fits_the_first_two_thirds_of_the_measured_samples_and_checks_the_rest() {
    let (_, mut series) = plant_series(300);
    for t in [10, 11, 12, 250] {
        series[t].y = None;
    }
    let (rls, checks) = cfg();
    let h = holdout(rls, checks, &series, 4).unwrap().unwrap();
    let measured = |s: &[Sample]| s.iter().filter(|x| x.y.is_some()).count();
    // 296 measured: 98 held out, 198 fitted.
    assert_eq!(measured(&series[..h.split]), 198);
    assert_eq!(measured(&series[h.split..]), 98);
    assert!(series[h.split].y.is_some(), "the check starts at a measured sample");
    // The fit sees only the first part; the check is that model on the rest.
    assert_eq!(h.identified, identify(rls, checks, &series[..h.split]).unwrap());
    let m = Carima::new(&h.identified.a, &h.identified.b, h.identified.delay).unwrap();
    assert_eq!(h.prediction, predict(&m, &series[h.split..], 4));
    // The plant is the same throughout, so a model fitted on part of it predicts the rest.
    let p = h.prediction.unwrap();
    assert!(p.rms < 1e-3 && p.rms < 0.01 * p.hold_rms, "{p:?}");
    // The plant's gain changed sign in the last third: the check shows the fit does not carry
    // over.
    let (_, mut changed) = plant_series(300);
    let split = holdout_split(&changed).unwrap();
    for s in &mut changed[split..] {
        s.u_applied = -s.u_applied;
    }
    let h = holdout(rls, checks, &changed, 4).unwrap().unwrap();
    let p = h.prediction.unwrap();
    assert!(p.rms > p.hold_rms, "a sign flip the fit never saw: {p:?}");
    // Too short to split: fewer than 40 measured to fit or 20 to check. 60 is just enough.
    let (_, clean) = plant_series(100);
    assert_eq!(holdout_split(&clean[..60]), Some(40));
    assert!(holdout_split(&clean[..59]).is_none());
    assert!(holdout(rls, checks, &clean[..59], 4).unwrap().is_none());
    assert!(holdout(rls, checks, &series[..55], 4).unwrap().is_none(), "52 measured");
}
