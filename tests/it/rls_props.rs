//! VFF-RLS: exact recovery on noise-free persistently exciting data, re-convergence after a
//! parameter jump, the forgetting factor inside [β_min, 1], and the model checks.

use filmline::control::Carima;
use filmline::control::rls::{GainSign, Identifier, ModelChecks, Rejection, RlsConfig, SkipReason};
use proptest::prelude::*;

fn cfg(na: usize, nb: usize, delay: usize, beta_min: f64) -> RlsConfig {
    RlsConfig { na, nb, delay, beta_min, sigma0: 1e-14, p0: 1e4, trace_max: 1e7, excitation_min: 0.0, dead_zone: 0.0 }
}

const ANY: ModelChecks = ModelChecks {
    gain_sign: GainSign::Any,
    gain_min_abs: 0.0,
    gain_max_abs: 1e6,
    pole_radius_max: 1.0,
    inverse_response_max: f64::INFINITY,
};

/// y(t) = −Σ a_i y(t−i) + Σ b_k u(t−d−k), driven by a ±1 pseudo-random input.
struct Sim {
    a: Vec<f64>,
    b: Vec<f64>,
    d: usize,
    y: Vec<f64>,
    u: Vec<f64>,
    seed: u64,
}

impl Sim {
    fn sample(&mut self) -> (f64, f64) {
        // Returns (y(t), u(t−1)) and advances; u(t) drawn now.
        self.seed = self.seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        let ut = if (self.seed >> 33) & 1 == 0 { 1.0 } else { -1.0 };
        let t = self.y.len();
        let mut yt = 0.0;
        for (i, ai) in self.a.iter().enumerate() {
            if t > i {
                yt -= ai * self.y[t - 1 - i];
            }
        }
        for (k, bk) in self.b.iter().enumerate() {
            if t >= self.d + k {
                yt += bk * self.u[t - self.d - k];
            }
        }
        let u_prev = self.u.last().copied().unwrap_or(0.0);
        self.y.push(yt);
        self.u.push(ut);
        (yt, u_prev)
    }
}

fn params() -> impl Strategy<Value = (Vec<f64>, Vec<f64>)> {
    (-0.9f64..0.9, -0.9f64..0.9, prop::collection::vec(-1.0f64..1.0, 2))
        .prop_map(|(p1, p2, b)| (vec![-(p1 + p2), p1 * p2], b))
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]

    #[test]
    fn recovers_true_parameters_and_reconverges_after_a_jump(
        (a, b) in params(),
        (a2, b2) in params(),
        d in 1usize..3,
        seed in any::<u64>(),
    ) {
        // Identifiable (na = 2, nb = 2) only without a common factor of z²A(z) and zB(z): their
        // resultant b1² − a1·b0·b1 + a2·b0² must stay away from zero.
        let res = |a: &[f64], b: &[f64]| b[1] * b[1] - a[0] * b[0] * b[1] + a[1] * b[0] * b[0];
        prop_assume!(res(&a, &b).abs() > 0.05 && res(&a2, &b2).abs() > 0.05);
        // Noise-free data: the information bound Σ0 = σ²·N0 is (almost) zero.
        let c = cfg(2, 2, d, 0.8);
        let zeros = [0.0; 4];
        let mut id = Identifier::from_theta(c, ANY, filmline::control::rls::Fortescue { sigma0: c.sigma0 }, &zeros).unwrap();
        let mut sim = Sim { a: a.clone(), b: b.clone(), d, y: vec![], u: vec![], seed };
        for _ in 0..1000 {
            let (y, u) = sim.sample();
            let r = *id.update(Some(y), u, None);
            prop_assert!(r.beta >= 0.8 && r.beta <= 1.0);
        }
        let want: Vec<f64> = a.iter().chain(&b).copied().collect();
        for (got, w) in id.theta().iter().zip(&want) {
            prop_assert!((got - w).abs() <= 1e-6, "θ̂ {:?} vs θ {:?}", id.theta(), want);
        }
        // Parameter jump.
        sim.a = a2.clone();
        sim.b = b2.clone();
        for _ in 0..2500 {
            let (y, u) = sim.sample();
            let r = *id.update(Some(y), u, None);
            prop_assert!(r.beta >= 0.8 && r.beta <= 1.0);
        }
        let want: Vec<f64> = a2.iter().chain(&b2).copied().collect();
        for (got, w) in id.theta().iter().zip(&want) {
            prop_assert!((got - w).abs() <= 1e-6, "after jump θ̂ {:?} vs θ {:?}", id.theta(), want);
        }
    }

    #[test]
    fn forgetting_factor_stays_in_bounds_on_wild_data(
        data in prop::collection::vec((-1e3f64..1e3, -1e3f64..1e3), 50..200),
        beta_min in 0.5f64..1.0,
    ) {
        let c = RlsConfig { sigma0: 0.01, p0: 100.0, trace_max: 1e4, ..cfg(2, 3, 1, beta_min) };
        let init = Carima::new(&[1.0, -0.5, 0.0], &[0.1, 0.0, 0.0], 1).unwrap();
        let mut id = Identifier::new(c, ANY, &init).unwrap();
        for (y, u) in data {
            let r = *id.update(Some(y), u, None);
            prop_assert!(r.beta >= beta_min && r.beta <= 1.0, "β = {}", r.beta);
            prop_assert!(r.trace <= 1e4 * (1.0 + 1e-9), "trace {}", r.trace);
            prop_assert!(id.theta().iter().all(|v| v.is_finite()));
        }
    }
}

#[test]
fn inhibited_and_bad_samples_do_not_update() {
    let c = cfg(1, 1, 1, 0.8);
    let init = Carima::new(&[1.0, -0.5], &[0.5], 1).unwrap();
    let mut id = Identifier::new(c, ANY, &init).unwrap();
    let mut sim = Sim { a: vec![-0.7], b: vec![0.2], d: 1, y: vec![], u: vec![], seed: 1 };
    for _ in 0..5 {
        let (y, u) = sim.sample();
        id.update(Some(y), u, None);
    }
    let theta = id.theta().to_vec();
    let (y, u) = sim.sample();
    assert_eq!(id.update(Some(y), u, Some(SkipReason::Manual)).skipped, Some(SkipReason::Manual));
    let (_, u) = sim.sample();
    assert_eq!(id.update(None, u, None).skipped, Some(SkipReason::BadData));
    // After bad data the regressor must refill before updating again.
    let (y, u) = sim.sample();
    assert_eq!(id.update(Some(y), u, None).skipped, Some(SkipReason::BadData));
    let (y, u) = sim.sample();
    assert_eq!(id.update(Some(y), u, None).skipped, Some(SkipReason::WarmUp));
    assert_eq!(id.theta(), &theta[..]);
    id.set_mode(filmline::control::rls::IdentMode::Freeze);
    let (y, u) = sim.sample();
    assert_eq!(id.update(Some(y), u, None).skipped, Some(SkipReason::Frozen));
    assert_eq!(id.theta(), &theta[..]);
}

/// A break reads as a gap, not as a measurement fault: the sample after it skips as `Gap`
/// when its data are good, as `BadData` when they are not, and warm-up follows either.
#[test]
fn the_sample_after_a_break_skips_as_a_gap_unless_its_data_are_bad() {
    let c = cfg(1, 1, 1, 0.8);
    let init = Carima::new(&[1.0, -0.5], &[0.5], 1).unwrap();
    let mut id = Identifier::new(c, ANY, &init).unwrap();
    let mut sim = Sim { a: vec![-0.7], b: vec![0.2], d: 1, y: vec![], u: vec![], seed: 3 };
    let mut feed = |id: &mut Identifier, good: bool| {
        let (y, u) = sim.sample();
        id.update(good.then_some(y), u, None).skipped
    };
    for _ in 0..5 {
        feed(&mut id, true);
    }
    assert_eq!(feed(&mut id, true), None, "running");
    id.break_run();
    assert_eq!(feed(&mut id, true), Some(SkipReason::Gap));
    assert_eq!(feed(&mut id, true), Some(SkipReason::WarmUp));
    id.break_run();
    assert_eq!(feed(&mut id, false), Some(SkipReason::BadData), "a bad measurement is reported as such");
    assert_eq!(feed(&mut id, true), Some(SkipReason::BadData), "the restart after it is the bad data's");
    assert_eq!(feed(&mut id, true), Some(SkipReason::WarmUp));
}

#[test]
fn wrong_gain_sign_is_rejected_and_the_last_good_model_kept() {
    // The process has a positive gain; the checks expect a negative one.
    let checks = ModelChecks {
        gain_sign: GainSign::Negative,
        gain_min_abs: 0.01,
        gain_max_abs: 10.0,
        pole_radius_max: 0.99,
        inverse_response_max: f64::INFINITY,
    };
    let c = cfg(1, 1, 1, 0.8);
    let init = Carima::new(&[1.0, -0.5], &[-0.5], 1).unwrap();
    let mut id = Identifier::new(c, checks, &init).unwrap();
    let mut sim = Sim { a: vec![-0.7], b: vec![0.4], d: 1, y: vec![], u: vec![], seed: 7 };
    let mut rejected = None;
    for _ in 0..200 {
        let (y, u) = sim.sample();
        let r = *id.update(Some(y), u, None);
        assert!(!r.accepted || id.good_gain().unwrap() < 0.0);
        if let Some(rej) = r.rejection {
            rejected = Some(rej);
        }
    }
    assert!(matches!(rejected, Some(Rejection::GainSign { gain }) if gain > 0.0), "{rejected:?}");
    assert_eq!(id.good_a(), &[-0.5]);
    assert_eq!(id.good_b(), &[-0.5]);
}

#[test]
fn checks_reject_unstable_and_out_of_range_models() {
    let checks = ModelChecks {
        gain_sign: GainSign::Negative,
        gain_min_abs: 0.5,
        gain_max_abs: 2.0,
        pole_radius_max: 0.99,
        inverse_response_max: f64::INFINITY,
    };
    assert_eq!(checks.check(&[-1.2], &[-0.1]), Err(Rejection::Unstable));
    assert!(matches!(checks.check(&[-0.5], &[-0.05]), Err(Rejection::GainRange { .. })));
    assert!(matches!(checks.check(&[-0.5], &[0.5]), Err(Rejection::GainSign { .. })));
    assert_eq!(checks.check(&[f64::NAN], &[-0.5]), Err(Rejection::NonFinite));
    assert!(checks.check(&[-0.5], &[-0.5]).is_ok());
}

#[test]
fn covariance_reset_restores_p0() {
    let c = cfg(1, 1, 1, 0.8);
    let init = Carima::new(&[1.0, -0.5], &[0.5], 1).unwrap();
    let mut id = Identifier::new(c, ANY, &init).unwrap();
    let mut sim = Sim { a: vec![-0.7], b: vec![0.2], d: 1, y: vec![], u: vec![], seed: 3 };
    for _ in 0..50 {
        let (y, u) = sim.sample();
        id.update(Some(y), u, None);
    }
    assert!(id.covariance().trace() < 2.0 * c.p0);
    id.reset_covariance();
    assert_eq!(id.covariance().trace(), 2.0 * c.p0);
}

#[test]
fn no_excitation_and_dead_zone_skip_updates() {
    let c = RlsConfig { excitation_min: 1e-3, dead_zone: 0.5, ..cfg(1, 1, 1, 0.8) };
    let init = Carima::new(&[1.0, -0.5], &[0.5], 1).unwrap();
    let mut id = Identifier::new(c, ANY, &init).unwrap();
    // Constant data: no excitation.
    for _ in 0..10 {
        id.update(Some(1.0), 1.0, None);
    }
    assert_eq!(id.last_report().skipped, Some(SkipReason::NotExcited));
    // Small moves predicted within the dead zone.
    let mut y = 1.0;
    let mut u = 1.0;
    for k in 0..10 {
        let du = if k % 2 == 0 { 0.1 } else { -0.1 };
        u += du;
        y += 0.5 * du;
        id.update(Some(y), u, None);
    }
    assert_eq!(id.last_report().skipped, Some(SkipReason::DeadZone));
    assert_eq!(id.updates(), 0);
}

#[test]
fn another_forgetting_law_can_be_swapped_in() {
    use filmline::control::rls::ConstantForgetting;
    let c = cfg(1, 1, 1, 0.5);
    let mut id = Identifier::from_theta(c, ANY, ConstantForgetting(0.9), &[0.0, 0.0]).unwrap();
    let mut sim = Sim { a: vec![-0.7], b: vec![0.2], d: 1, y: vec![], u: vec![], seed: 5 };
    for _ in 0..300 {
        let (y, u) = sim.sample();
        let r = *id.update(Some(y), u, None);
        assert!(!r.updated || (r.beta - 0.9).abs() < 1e-15);
    }
    assert!((id.theta()[0] + 0.7).abs() < 1e-6 && (id.theta()[1] - 0.2).abs() < 1e-6, "{:?}", id.theta());
}

/// The trace bound does not undo forgetting where the data do excite: with one regressor barely
/// excited (a steady closed loop's Δu), its covariance grows to the bound, and the estimate of a
/// well-excited parameter still tracks a jump at β's pace. (A bound that scaled all of `P` back
/// every sample cancelled the 1/β in every direction: the excited parameter's gain fell off as
/// without forgetting, still far from the jump after 200 samples.)
#[test]
fn the_trace_bound_keeps_forgetting_where_the_data_excite() {
    use filmline::control::rls::ConstantForgetting;
    let c = RlsConfig {
        na: 1,
        nb: 1,
        delay: 1,
        beta_min: 0.8,
        sigma0: 1.0,
        p0: 10.0,
        trace_max: 1000.0,
        excitation_min: 0.0,
        dead_zone: 0.0,
    };
    let mut id = Identifier::from_theta(c, ANY, ConstantForgetting(0.95), &[0.0, 0.0]).unwrap();
    let mut rng = filmline::rng::Rng::new(7);
    let (mut y, mut u, mut dy_prev, mut du_prev) = (0.0, 0.0, 0.0, 0.0);
    let mut step = |id: &mut Identifier<ConstantForgetting>, a1: f64| {
        // Δy(t) + a1 Δy(t−1) = 0.5 Δu(t−1) + e(t); the input barely moves.
        let dy = -a1 * dy_prev + 0.5 * du_prev + rng.normal();
        y += dy;
        dy_prev = dy;
        let r = *id.update(Some(y), u, None);
        let du = 1e-3 * rng.normal();
        u += du;
        du_prev = du;
        r
    };
    let mut bounded = 0;
    for _ in 0..20_000 {
        bounded += usize::from(step(&mut id, -0.5).covariance_guard);
    }
    assert!(bounded > 1000, "the bound was reached {bounded} times: the case does not test it");
    assert!((id.theta()[0] + 0.5).abs() < 0.3, "{:?}", id.theta());
    assert!(id.covariance().trace() <= 1000.0 * (1.0 + 1e-12));
    // With β = 0.95 (a memory of about 20 samples) the estimate is noisy: its mean over the
    // samples 60 … 300 after the jump is judged.
    let mut sum = 0.0;
    for k in 0..300 {
        step(&mut id, 0.3);
        if k >= 60 {
            sum += id.theta()[0];
        }
    }
    let mean = sum / 240.0;
    assert!((mean - 0.3).abs() < 0.15, "a1 at {mean} on average after the jump to 0.3");
}

/// A saved covariance is restored only if it is positive definite: a positive diagonal is not
/// enough (P = [[1, 2], [2, 1]] makes β + φᵀPφ negative for φ = [1, −1], and the update would
/// move θ away from the data).
#[test]
fn restore_refuses_an_indefinite_covariance() {
    use filmline::control::rls::ConstantForgetting;
    let c = cfg(1, 1, 1, 0.8);
    let mut id = Identifier::from_theta(c, ANY, ConstantForgetting(0.9), &[0.0, 0.0]).unwrap();
    let before = id.covariance().clone();
    let e = id.restore(&[0.1, 0.2], &[1.0, 2.0, 2.0, 1.0]).unwrap_err();
    assert!(e.to_string().starts_with("covariance:"), "{e}");
    assert_eq!((id.theta(), id.covariance()), (&[0.0, 0.0][..], &before), "a refused restore changed the identifier");
    id.restore(&[0.1, 0.2], &[2.0, 1.0, 1.0, 2.0]).unwrap();
    assert_eq!(id.theta(), &[0.1, 0.2]);
}

/// Samples the loop missed (a stalled control task: the plant moved on two periods between two
/// samples fed) bias a model identified across them; a break at each gap leaves it exact.
#[test]
fn a_break_at_each_missed_sample_keeps_the_model_unbiased() {
    let identify = |breaks: bool| {
        let mut sim = Sim { a: vec![-0.7], b: vec![0.3, 0.0], d: 1, y: vec![], u: vec![], seed: 7 };
        let model = Carima::new(&[1.0, -0.5], &[0.1, 0.0], 1).unwrap();
        let mut id = Identifier::new(cfg(1, 2, 1, 0.98), ANY, &model).unwrap();
        let mut skipped = 0;
        for t in 0..3000 {
            let (y, u) = sim.sample();
            // Every 23rd sample is never seen: the next one fed is two periods on.
            if t % 23 == 11 {
                if breaks {
                    id.break_run();
                }
                continue;
            }
            let r = id.update(Some(y), u, None);
            if r.skipped == Some(SkipReason::Gap) {
                skipped += 1;
            }
        }
        (id.good_gain().unwrap(), id.theta().to_vec(), skipped)
    };
    let (gain, theta, skipped) = identify(true);
    assert!((gain - 1.0).abs() < 1e-6, "gain {gain}, θ {theta:?}");
    assert!(skipped > 100, "each break starts the differences again: {skipped}");
    let (gain, theta, _) = identify(false);
    assert!((gain - 1.0).abs() > 0.02, "without the breaks the gaps bias it: gain {gain}, θ {theta:?}");
}
