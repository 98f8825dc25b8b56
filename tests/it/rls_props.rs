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
