//! Properties of the GPC: offset-free unconstrained loops, bounds never broken by constrained
//! moves, and the T-filter leaving the nominal setpoint response unchanged.

use approx::assert_abs_diff_eq;
use filmline::control::design::{Plant, design};
use filmline::control::{Carima, Constraints, Gpc, GpcTuning, MoveBlock, Reference};
use proptest::prelude::*;

/// Stable second-order models with real poles |p| ≤ 0.8 and a B of one sign (gain ≥ 0.2).
fn stable_model() -> impl Strategy<Value = Carima> {
    (-0.8f64..0.8, -0.8f64..0.8, prop::collection::vec(0.2f64..1.0, 1..4), 1usize..4, prop::bool::ANY).prop_map(
        |(p1, p2, b, d, neg)| {
            let b: Vec<f64> = b.into_iter().map(|v| if neg { -v } else { v }).collect();
            Carima::new(&[1.0, -(p1 + p2), p1 * p2], &b, d).unwrap()
        },
    )
}

fn tuning_for(d: usize) -> impl Strategy<Value = GpcTuning> {
    (0usize..=1, 15usize..30, 1usize..=2, 0.01f64..2.0).prop_map(move |(n1_off, h, nu, lambda)| {
        let n1 = (d + n1_off).max(1);
        GpcTuning { n1, n2: n1 + h, nu, lambda, alpha: 0.0 }
    })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(96))]

    #[test]
    fn unconstrained_loop_is_offset_free((model, tuning) in stable_model().prop_flat_map(|m| { let d = m.delay(); (Just(m), tuning_for(d)) })) {
        let d = design(&model, tuning, Constraints::NONE, 1500).unwrap();
        let y_end = d.closed_loop.y[1499];
        prop_assert!((y_end - 1.0).abs() < 1e-6, "y(1499) = {y_end}");
    }

    #[test]
    fn constrained_moves_never_break_a_bound(
        (model, tuning) in stable_model().prop_flat_map(|m| { let d = m.delay(); (Just(m), tuning_for(d)) }),
        u_max in 0.2f64..3.0,
        du_max in 0.01f64..0.5,
        setpoints in prop::collection::vec(-5.0f64..5.0, 4),
        disturbance in -2.0f64..2.0,
    ) {
        let c = Constraints { u_min: -u_max, u_max, du_max };
        let mut gpc = Gpc::new(model.clone(), tuning, c).unwrap();
        let mut plant = Plant::new(&model);
        let mut u_prev = 0.0;
        for k in 0..160 {
            let w = setpoints[k / 40];
            let y = plant.output() + if k >= 80 { disturbance } else { 0.0 };
            let r = gpc.step(y, u_prev, &Reference::constant(w), MoveBlock::default()).unwrap();
            let mut u = u_prev;
            for du in &r.planned_du {
                prop_assert!(du.abs() <= du_max + 1e-9, "|Δu| = {} > {du_max}", du.abs());
                u += du;
                prop_assert!(u <= u_max + 1e-9 && u >= -u_max - 1e-9, "u = {u} outside ±{u_max}");
            }
            u_prev = r.u;
            plant.apply(r.u);
        }
    }

    /// A blocked direction (an actuator at a limit the controller does not know, anti-windup)
    /// gets no planned move, whichever way the unblocked plan would first move.
    #[test]
    fn move_block_is_respected(model in stable_model(), w in -3.0f64..3.0) {
        prop_assume!(w.abs() > 0.1);
        let t = GpcTuning { n1: model.delay(), n2: model.delay() + 10, nu: 2, lambda: 0.5, alpha: 0.0 };
        let mut unblocked = Gpc::new(model.clone(), t, Constraints::NONE).unwrap();
        let free = unblocked.step(0.0, 0.0, &Reference::constant(w), MoveBlock::default()).unwrap().clone();
        let first = free.planned_du[0];
        prop_assume!(first.abs() > 1e-6);
        let block = MoveBlock { increase: first > 0.0, decrease: first < 0.0 };
        let mut gpc = Gpc::new(model, t, Constraints::NONE).unwrap();
        let r = gpc.step(0.0, 0.0, &Reference::constant(w), block).unwrap();
        if block.increase {
            prop_assert!(r.planned_du.iter().all(|du| *du <= 1e-12), "{:?}", r.planned_du);
        } else {
            prop_assert!(r.planned_du.iter().all(|du| *du >= -1e-12), "{:?}", r.planned_du);
        }
        prop_assert!((r.u - free.u).abs() > 1e-9, "the block changed nothing: {} vs {}", r.u, free.u);
    }
}

#[test]
fn t_filter_leaves_the_nominal_setpoint_response_unchanged_but_not_the_disturbance_response() {
    let base = Carima::new(&[1.0, -1.5, 0.7], &[0.5, 0.3], 1).unwrap();
    let filtered = base.clone().with_t_filter(&[1.0, -0.8]).unwrap();
    let t = GpcTuning { n1: 1, n2: 10, nu: 2, lambda: 0.3, alpha: 0.0 };
    let a = design(&base, t, Constraints::NONE, 40).unwrap();
    let b = design(&filtered, t, Constraints::NONE, 40).unwrap();
    for (ya, yb) in a.closed_loop.y.iter().zip(&b.closed_loop.y) {
        assert_abs_diff_eq!(ya, yb, epsilon = 1e-9);
    }
    // An output step disturbance is rejected differently (and still without offset).
    let run = |m: &Carima| {
        let mut gpc = Gpc::new(m.clone(), t, Constraints::NONE).unwrap();
        let mut plant = Plant::new(&base);
        let mut u = 0.0;
        let mut ys = Vec::new();
        for k in 0..80 {
            let y = plant.output() + if k >= 10 { 1.0 } else { 0.0 };
            u = gpc.step(y, u, &Reference::constant(0.0), MoveBlock::default()).unwrap().u;
            plant.apply(u);
            ys.push(y);
        }
        ys
    };
    let (ya, yb) = (run(&base), run(&filtered));
    assert!(ya.iter().zip(&yb).any(|(a, b)| (a - b).abs() > 1e-3), "T must change the disturbance response");
    assert_abs_diff_eq!(ya[79], 0.0, epsilon = 1e-6);
    assert_abs_diff_eq!(yb[79], 0.0, epsilon = 1e-6);
}

#[test]
fn invalid_tunings_are_errors_naming_the_field() {
    let m = Carima::new(&[1.0, -0.8], &[0.4], 2).unwrap();
    let cases = [
        (GpcTuning { n1: 0, n2: 4, nu: 1, lambda: 0.1, alpha: 0.0 }, "n1"),
        (GpcTuning { n1: 3, n2: 2, nu: 1, lambda: 0.1, alpha: 0.0 }, "n2"),
        (GpcTuning { n1: 1, n2: 4, nu: 0, lambda: 0.1, alpha: 0.0 }, "nu"),
        (GpcTuning { n1: 1, n2: 4, nu: 5, lambda: 0.1, alpha: 0.0 }, "nu"),
        (GpcTuning { n1: 1, n2: 4, nu: 1, lambda: -0.1, alpha: 0.0 }, "lambda"),
        (GpcTuning { n1: 1, n2: 4, nu: 1, lambda: f64::NAN, alpha: 0.0 }, "lambda"),
        (GpcTuning { n1: 1, n2: 4, nu: 1, lambda: 0.1, alpha: 1.0 }, "alpha"),
        // N2 = 1 < d: no move shows in the prediction (G = 0), whatever λ: the loop would
        // never act.
        (GpcTuning { n1: 1, n2: 1, nu: 1, lambda: 0.0, alpha: 0.0 }, "n2"),
        (GpcTuning { n1: 1, n2: 1, nu: 1, lambda: 0.5, alpha: 0.0 }, "n2"),
        // λ = 0 and N2 = 2 < d + Nu − 1 = 3: the second move never shows, GᵀG singular.
        (GpcTuning { n1: 1, n2: 2, nu: 2, lambda: 0.0, alpha: 0.0 }, "lambda"),
    ];
    for (t, field) in cases {
        let e = Gpc::new(m.clone(), t, Constraints::NONE).unwrap_err();
        assert_eq!(e.field(), Some(field), "{t:?}: {e}");
    }
    let bad = Constraints { u_min: 1.0, u_max: 0.0, du_max: 1.0 };
    assert_eq!(Gpc::new(m.clone(), GpcTuning::PAPER_INNER, bad).unwrap_err().field(), Some("u_max"));
    let bad = Constraints { u_min: 0.0, u_max: 1.0, du_max: f64::NAN };
    assert_eq!(Gpc::new(m, GpcTuning::PAPER_INNER, bad).unwrap_err().field(), Some("du_max"));
}

#[test]
fn reference_trajectory_alpha_softens_the_first_move() {
    let m = Carima::new(&[1.0, -0.8], &[0.4, 0.6], 1).unwrap();
    let sharp = design(&m, GpcTuning { n1: 1, n2: 3, nu: 3, lambda: 0.8, alpha: 0.0 }, Constraints::NONE, 60).unwrap();
    let soft = design(&m, GpcTuning { n1: 1, n2: 3, nu: 3, lambda: 0.8, alpha: 0.7 }, Constraints::NONE, 60).unwrap();
    assert!(soft.closed_loop.u[0] < sharp.closed_loop.u[0]);
    assert_abs_diff_eq!(soft.closed_loop.y[59], 1.0, epsilon = 1e-6);
}

#[test]
fn output_outside_limits_returns_at_the_rate_limit() {
    // u(t−1) = 2 above u_max = 1: the plan comes back as fast as |Δu| ≤ 0.25 allows.
    let m = Carima::new(&[1.0, -0.8], &[0.4], 1).unwrap();
    let c = Constraints { u_min: -1.0, u_max: 1.0, du_max: 0.25 };
    let mut gpc = Gpc::new(m, GpcTuning { n1: 1, n2: 6, nu: 3, lambda: 0.5, alpha: 0.0 }, c).unwrap();
    gpc.observe(10.0, 2.0).unwrap();
    let r = gpc.compute(&Reference::constant(10.0), MoveBlock::default());
    assert_abs_diff_eq!(r.planned_du[0], -0.25, epsilon = 1e-9);
    assert_abs_diff_eq!(r.u, 1.75, epsilon = 1e-9);
}

/// A slow plant (poles p1, p2, numerator `b`) under GPC with `nu` moves over `1 + h` samples
/// and move weighting `lambda`, limits ±0.5 and `du_max`, its setpoint stepped from `w` to `−w`:
/// no step falls back, and every plan meets every bound (FEAS_TOL = 1e-9).
fn closed_loop_never_falls_back(
    (p1, p2, b): (f64, f64, &[f64]),
    nu: usize,
    h: usize,
    lambda: f64,
    du_max: f64,
    w: f64,
) -> Result<(), TestCaseError> {
    use filmline::control::gpc::SolveStatus;
    let model = Carima::new(&[1.0, -(p1 + p2), p1 * p2], b, 1).unwrap();
    let tuning = GpcTuning { n1: 1, n2: 1 + h, nu, lambda, alpha: 0.0 };
    let c = Constraints { u_min: -0.5, u_max: 0.5, du_max };
    let mut gpc = Gpc::new(model.clone(), tuning, c).unwrap();
    let mut plant = Plant::new(&model);
    let mut u_prev = 0.0;
    for k in 0..120 {
        let r = gpc
            .step(plant.output(), u_prev, &Reference::constant(if k < 60 { w } else { -w }), MoveBlock::default())
            .unwrap();
        prop_assert_ne!(r.status, SolveStatus::Fallback, "sample {}", k);
        let mut u = u_prev;
        for du in &r.planned_du {
            prop_assert!(du.abs() <= du_max + 1e-9, "sample {}: |Δu| = {} > {}", k, du.abs(), du_max);
            u += du;
            prop_assert!(u.abs() <= 0.5 + 1e-9, "sample {}: u = {} outside ±0.5", k, u);
        }
        u_prev = r.u;
        plant.apply(r.u);
    }
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(1000))]

    /// Ill-conditioned set-ups (slow plant, long horizon, two to five moves, almost no move
    /// weighting) with the limits binding: the QP still solves, it never falls back, and its
    /// plan meets every bound.
    #[test]
    fn an_ill_conditioned_constrained_qp_still_solves(
        p1 in 0.85f64..0.97,
        p2 in 0.0f64..0.5,
        b in prop::collection::vec(0.05f64..0.3, 1..4),
        nu in 2usize..=5,
        h in 25usize..40,
        lambda in 0.0f64..1e-2,
        du_max in 0.005f64..0.05,
        w in 1.0f64..5.0,
    ) {
        closed_loop_never_falls_back((p1, p2, &b), nu, h, lambda, du_max, w)?;
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    /// The same with six to ten moves and λ below 1e-4, where the working set fills and the
    /// Schur complement A_W H⁻¹ A_Wᵀ has H's conditioning: still no fallback, every bound met.
    #[test]
    fn many_moves_with_almost_no_move_weighting_still_solve(
        p1 in 0.85f64..0.97,
        p2 in 0.0f64..0.5,
        b in prop::collection::vec(0.05f64..0.3, 1..4),
        nu in 6usize..=10,
        h in 25usize..40,
        lambda in 0.0f64..1e-4,
        du_max in 0.005f64..0.05,
        w in 1.0f64..5.0,
    ) {
        closed_loop_never_falls_back((p1, p2, &b), nu, h, lambda, du_max, w)?;
    }
}

/// Up to ten moves with almost no move weighting (λ = 1e-4, N2 = 36): when the working set
/// fills (as many active bounds as moves), the multipliers are still found and the QP does not
/// fall back. (Found by a review's port: the vertex's multipliers were solved through
/// A H⁻¹ Aᵀ, whose conditioning is H's.)
#[test]
fn a_full_working_set_with_almost_no_move_weighting_still_solves() {
    use filmline::control::gpc::SolveStatus;
    let model = Carima::new(&[1.0, -1.3391, 0.36816], &[0.10053, 0.13657], 1).unwrap();
    let c = Constraints { u_min: -0.5, u_max: 0.5, du_max: 0.020739 };
    use crate::qp_vs_clarabel::{clarabel_solve, gpc_rows, objective};
    // The step response, for the QP each step solves: min ½ xᵀHx + fᵀx, H = GᵀG + λI,
    // f = −Gᵀ(W − P), under the rate and amplitude rows.
    let (n2, lambda) = (36, 1e-4);
    let mut g = vec![0.0; n2];
    model.step_response(&mut g);
    let mut checked = 0;
    for nu in [8, 9, 10] {
        let tuning = GpcTuning { n1: 1, n2, nu, lambda, alpha: 0.0 };
        let mut gpc = Gpc::new(model.clone(), tuning, c).unwrap();
        let mut plant = Plant::new(&model);
        let mut u_prev = 0.0;
        let gm = |j: usize, i: usize| if j >= i { g[j - i] } else { 0.0 }; // G[j][i] = g_{1+j−i}
        let mut h = vec![0.0; nu * nu];
        for r in 0..nu {
            for col in 0..nu {
                h[r * nu + col] =
                    (0..n2).map(|j| gm(j, r) * gm(j, col)).sum::<f64>() + if r == col { lambda } else { 0.0 };
            }
        }
        for k in 0..120 {
            let w = if k < 60 { 3.3656 } else { -3.3656 };
            let r = gpc.step(plant.output(), u_prev, &Reference::constant(w), MoveBlock::default()).unwrap();
            assert_ne!(r.status, SolveStatus::Fallback, "Nu {nu}, sample {k}");
            if r.status == SolveStatus::Constrained {
                // As good as Clarabel's plan on the same problem.
                let e: Vec<f64> = (0..n2).map(|j| r.reference[j] - r.free[j]).collect();
                let f: Vec<f64> = (0..nu).map(|i| -(0..n2).map(|j| gm(j, i) * e[j]).sum::<f64>()).collect();
                let (rows, b) = gpc_rows(nu, c.du_max, Some((c.u_max - u_prev, u_prev - c.u_min)));
                let want = clarabel_solve(nu, &h, &f, &rows, &b);
                let (ours, theirs) = (objective(nu, &h, &f, &r.planned_du), objective(nu, &h, &f, &want));
                assert!(
                    ours <= theirs + 1e-7 * (1.0 + theirs.abs()),
                    "Nu {nu}, sample {k}: {ours} vs clarabel {theirs}"
                );
                checked += 1;
            }
            u_prev = r.u;
            plant.apply(r.u);
        }
    }
    assert!(checked > 100, "only {checked} constrained steps compared");
}

/// The design does not depend on the model's units: a gain of 1e-7 (an engineering-unit model
/// in `filmline design`) is not "singular", and its moves are the unit model's, scaled.
#[test]
fn a_small_gain_model_is_designed_as_the_unit_one_scaled() {
    let t = GpcTuning { n1: 1, n2: 3, nu: 1, lambda: 0.0, alpha: 0.0 };
    let unit = Carima::new(&[1.0, -0.8], &[1.0], 1).unwrap();
    let small = Carima::new(&[1.0, -0.8], &[1e-7], 1).unwrap();
    let mut a = Gpc::new(unit, t, Constraints::NONE).unwrap();
    let mut b = Gpc::new(small, t, Constraints::NONE).expect("a positive 1e-14 Hessian refused as singular");
    let du_a = a.step(0.0, 0.0, &Reference::constant(1.0), MoveBlock::default()).unwrap().du;
    let du_b = b.step(0.0, 0.0, &Reference::constant(1e-7), MoveBlock::default()).unwrap().du;
    assert!((du_a - du_b).abs() <= 1e-9 * du_a.abs(), "{du_a} vs {du_b}");
}

/// An unstable model the constraints keep GPC from stabilising: the preview stops where the
/// output diverges and says so, instead of failing on a measurement that is not a number.
#[test]
fn a_diverging_preview_stops_and_says_where() {
    let model = Carima::new(&[1.0, -3.0], &[1.0], 1).unwrap();
    let tuning = GpcTuning { n1: 1, n2: 4, nu: 1, lambda: 0.5, alpha: 0.0 };
    let c = Constraints { u_min: -0.1, u_max: 0.1, du_max: f64::INFINITY };
    let d = design(&model, tuning, c, 1000).expect("a diverging loop is a result, not an error");
    let at = d.closed_loop.diverged_at.expect("diverged");
    assert!(at > 10 && at < 1000, "{at}");
    assert_eq!((d.closed_loop.y.len(), d.closed_loop.u.len()), (at, at));
    assert!(d.closed_loop.y.iter().all(|y| y.abs() <= filmline::control::design::DIVERGED));
    assert_eq!(serde_json::to_value(&d).unwrap()["closed_loop"]["diverged_at"], at);
    // Unconstrained, GPC stabilises it: every sample, nothing diverged.
    let d = design(&model, tuning, Constraints::NONE, 200).unwrap();
    assert_eq!((d.closed_loop.diverged_at, d.closed_loop.y.len()), (None, 200));
    assert_eq!(serde_json::to_value(&d).unwrap()["closed_loop"]["diverged_at"], serde_json::Value::Null);
}
