//! Published test vectors for the GPC conventions documented in `filmline::control`.

use approx::assert_abs_diff_eq;
use filmline::control::design::design;
use filmline::control::{Carima, Constraints, Gpc, GpcTuning, MoveBlock, Reference, SolveStatus};

fn tuning(n1: usize, n2: usize, nu: usize, lambda: f64) -> GpcTuning {
    GpcTuning { n1, n2, nu, lambda, alpha: 0.0 }
}

#[test]
fn tv1_step_response_and_gain() {
    let model = Carima::new(&[1.0, -0.8], &[0.4], 2).expect("model");
    let gpc = Gpc::new(model, tuning(1, 4, 1, 0.1), Constraints::NONE).expect("gpc");
    for (g, want) in gpc.step_response().iter().zip([0.0, 0.4, 0.72, 0.976]) {
        assert_abs_diff_eq!(*g, want, epsilon = 1e-12);
    }
    for (k, want) in gpc.gain().iter().zip([0.0, 0.231084, 0.415950, 0.563844]) {
        assert_abs_diff_eq!(*k, want, epsilon = 5e-7);
    }
}

#[test]
fn tv2_gain_and_closed_loop() {
    let model = Carima::new(&[1.0, -0.8], &[0.4, 0.6], 1).expect("model");
    let d = design(&model, tuning(1, 3, 3, 0.8), Constraints::NONE, 30).expect("design");
    for (k, want) in d.gain.iter().zip([0.133391, 0.285917, 0.147106]) {
        assert_abs_diff_eq!(*k, want, epsilon = 5e-7);
    }
    let want_y = [0.0, 0.226566, 0.713005, 0.979382, 1.047912];
    for (y, want) in d.closed_loop.y.iter().zip(want_y) {
        assert_abs_diff_eq!(*y, want, epsilon = 5e-7);
    }
    // Offset-free: the loop settles on the setpoint.
    assert_abs_diff_eq!(d.closed_loop.y[29], 1.0, epsilon = 1e-6);
}

#[test]
fn tv2_constrained_first_plan() {
    let model = Carima::new(&[1.0, -0.8], &[0.4, 0.6], 1).expect("model");
    let c = Constraints { u_min: f64::NEG_INFINITY, u_max: 0.35, du_max: 0.2 };
    let mut gpc = Gpc::new(model, tuning(1, 3, 3, 0.8), c).expect("gpc");
    let r = gpc.step(0.0, 0.0, &Reference::constant(1.0), MoveBlock::default()).expect("step");
    assert_eq!(r.status, SolveStatus::Constrained);
    for (du, want) in r.planned_du.iter().zip([0.2, 0.15, 0.0]) {
        assert_abs_diff_eq!(*du, want, epsilon = 1e-9);
    }
}
