//! The unconstrained GPC's polynomial form and its robustness margins, checked against the
//! controller itself and against closed loops simulated in the time domain.

use filmline::control::design::{Plant, design};
use filmline::control::pid::{Pi, PiTuning};
use filmline::control::robust::{
    Guideline, MAX_DELAY_MARGIN, STABLE_RADIUS, characteristic, margins, margins_upto, spectral_radius,
};
use filmline::control::{Carima, Constraints, Gpc, GpcTuning, LinearLaw, MoveBlock, Reference};
use proptest::prelude::*;

/// Second-order models with real poles |p| ≤ 1 (integrating ones included), a B of either
/// sign that may have a zero outside the unit circle (`b1` against `b0`), delays up to 6, and a
/// T-filter on some.
fn model() -> impl Strategy<Value = Carima> {
    (
        prop_oneof![3 => -0.9f64..0.95, 1 => Just(1.0)],
        -0.9f64..0.9,
        0.1f64..1.0,
        prop::collection::vec(-1.5f64..1.5, 0..3),
        1usize..7,
        prop::bool::ANY,
        prop::option::of(0.0f64..0.8),
    )
        .prop_map(|(p1, p2, b0, tail, d, neg, t1)| {
            let sign = if neg { -1.0 } else { 1.0 };
            let b: Vec<f64> = std::iter::once(b0).chain(tail.into_iter().map(|v| v * b0)).map(|v| v * sign).collect();
            let m = Carima::new(&[1.0, -(p1 + p2), p1 * p2], &b, d).unwrap();
            match t1 {
                Some(t1) => m.with_t_filter(&[1.0, -t1]).unwrap(),
                None => m,
            }
        })
}

fn tuning_for(d: usize) -> impl Strategy<Value = GpcTuning> {
    (0usize..=2, 0usize..12, 1usize..=3, prop_oneof![0.0f64..2.0, 2.0f64..200.0], prop::option::of(0.0f64..0.9))
        .prop_map(move |(n1_off, h, nu, lambda, alpha)| {
            let n1 = (d + n1_off).saturating_sub(1).max(1);
            let n2 = (n1 + h).max(d + nu);
            GpcTuning { n1, n2, nu, lambda: lambda + 0.01, alpha: alpha.unwrap_or(0.0) }
        })
}

fn case() -> impl Strategy<Value = (Carima, GpcTuning)> {
    model().prop_flat_map(|m| {
        let d = m.delay();
        (Just(m), tuning_for(d))
    })
}

/// `Δu(t)` of `R Δu = −S y` on a sequence that was at `y(0)` forever before it.
fn rst_moves(law: &LinearLaw, ys: &[f64]) -> Vec<f64> {
    let at = |t: isize| ys[t.max(0) as usize];
    let mut du: Vec<f64> = Vec::with_capacity(ys.len());
    for t in 0..ys.len() {
        let mut v: f64 = -law.s.iter().enumerate().map(|(i, s)| s * at(t as isize - i as isize)).sum::<f64>();
        for (k, r) in law.r.iter().enumerate().skip(1) {
            if t >= k {
                v -= r * du[t - k];
            }
        }
        du.push(v);
    }
    du
}

/// Closed loop of the GPC on the model with its gain scaled by `k` and `extra` samples more dead
/// time, disturbed by a unit output step: the largest `|y|` (the error, the setpoint being 0)
/// over the last quarter of the run divided by the largest over the first quarter.
fn growth(model: &Carima, tuning: GpcTuning, k: f64, extra: usize, samples: usize) -> f64 {
    let scaled: Vec<f64> = model.b().iter().map(|b| b * k).collect();
    let plant_model = Carima::new(model.a(), &scaled, model.delay() + extra).unwrap();
    let mut plant = Plant::new(&plant_model);
    let mut gpc = Gpc::new(model.clone(), tuning, Constraints::NONE).unwrap();
    let (mut u, mut early, mut late) = (0.0, 0.0_f64, 0.0_f64);
    for t in 0..samples {
        let y = plant.output() + if t > 0 { 1.0 } else { 0.0 };
        let r = gpc.step(y, u, &Reference::constant(0.0), MoveBlock::default()).unwrap();
        u = r.u;
        plant.apply(u);
        let e = y.abs().max(u.abs() * 1e-12);
        if !e.is_finite() || e > 1e12 {
            return f64::INFINITY;
        }
        if t < samples / 4 {
            early = early.max(e);
        } else if t >= samples * 3 / 4 {
            late = late.max(e);
        }
    }
    late / early
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(20))]

    /// The margins with the dead-time search cut short are the whole margins but a dead-time
    /// margin of at least the cut, which reads as unlimited; so they judge a guideline whose
    /// least dead time is within the cut as the whole margins do.
    #[test]
    fn margins_with_the_dead_time_search_cut_short_judge_as_the_whole(
        (model, tuning) in case(),
        cap in 0usize..5,
    ) {
        let law = Gpc::new(model.clone(), tuning, Constraints::NONE).unwrap().linear_law();
        let (whole, cut) = (margins(&model, &law), margins_upto(&model, &law, cap));
        prop_assert_eq!(cut.delay_margin_samples, whole.delay_margin_samples.filter(|d| *d < cap));
        let rest = |r: &filmline::control::robust::Robustness| (r.closed_loop_stable, r.gain_margin, r.gain_margin_low, r.phase_margin_deg, r.modulus_margin);
        prop_assert_eq!(rest(&cut), rest(&whole));
        for delay_min_samples in 0..=cap {
            let g = Guideline { delay_min_samples, ..Guideline::USUAL };
            prop_assert_eq!(g.met_by(&cut), g.met_by(&whole));
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(40))]

    /// The polynomial law is the controller: the same moves to 1e-9 on any measurement sequence.
    #[test]
    fn the_linear_law_reproduces_the_controllers_moves(
        (model, tuning) in case(),
        ys in prop::collection::vec(-3.0f64..3.0, 60),
    ) {
        // From rest at 0: with a T-filter, a start at y ≠ 0 is a past the RST form cannot share
        // (the controller's filter starts in steady state, where its law would have moved).
        let mut ys = ys;
        ys[0] = 0.0;
        let mut gpc = Gpc::new(model, tuning, Constraints::NONE).unwrap();
        let law = gpc.linear_law();
        prop_assert_eq!(law.r[0], 1.0);
        let want = rst_moves(&law, &ys);
        let mut u = 0.0;
        for (t, y) in ys.iter().enumerate() {
            let r = gpc.step(*y, u, &Reference::constant(0.0), MoveBlock::default()).unwrap();
            let du = r.u - u;
            u = r.u;
            prop_assert!((du - want[t]).abs() <= 1e-9 * (1.0 + want[t].abs()), "t = {t}: GPC Δu = {du}, RST {}", want[t]);
        }
    }

    /// The PI's polynomial law is the PI (first step included: no proportional kick, as from
    /// rest at its first measurement).
    #[test]
    fn the_pi_law_reproduces_the_pis_moves(
        kc in prop_oneof![-5.0f64..-0.01, 0.01f64..5.0],
        ti_s in 1.0f64..600.0,
        period_s in 1.0f64..120.0,
        ys in prop::collection::vec(-3.0f64..3.0, 40),
    ) {
        let tuning = PiTuning { kc, ti_s };
        let law = tuning.linear_law(period_s);
        let want = rst_moves(&law, &ys);
        let mut pi = Pi::new(tuning, period_s, Constraints::NONE).unwrap();
        let mut u = 0.0;
        for (t, y) in ys.iter().enumerate() {
            let r = pi.step(*y, 0.0, u, MoveBlock::default());
            prop_assert!((r.du - want[t]).abs() <= 1e-9 * (1.0 + want[t].abs()), "t = {t}: PI Δu = {}, RST {}", r.du, want[t]);
            u = r.u;
        }
    }

    /// The gain margins are where the closed loop's poles cross the unit circle, and the loop
    /// stands any extra whole-sample delay up to the delay margin and not one more. The pole
    /// radius, and so every verdict built on the characteristic polynomial, is borne out by the
    /// controller run on the (scaled, delayed) model in the time domain where the radius is
    /// clearly off the unit circle.
    #[test]
    fn the_margins_are_where_the_closed_loop_turns_unstable((model, tuning) in case()) {
        let d = design(&model, tuning, Constraints::NONE, 1).unwrap();
        let (law, r) = (&d.controller, &d.robustness);
        let radius = |k: f64, extra: usize| spectral_radius(&characteristic(&model, law, k, extra));
        let agrees = |k: f64, extra: usize| {
            let (rho, g) = (radius(k, extra), growth(&model, tuning, k, extra, 2400));
            (rho > 0.985 && rho < 1.015) || (rho <= 0.985) == (g < 1e-3)
        };
        prop_assert!(agrees(1.0, 0), "radius {} against the time domain", r.pole_radius);
        prop_assume!(r.closed_loop_stable);
        let m = r.modulus_margin.unwrap();
        prop_assert!(m > 0.0 && m <= 1.0 + 1e-9, "modulus margin {m}");
        match r.gain_margin {
            Some(gm) => {
                prop_assert!(gm > 1.0);
                prop_assert!(radius(gm * 0.99, 0) < 1.0, "stable below the gain margin {gm}");
                prop_assert!(radius(gm * 1.01, 0) > 1.0, "unstable above the gain margin {gm}");
                prop_assert!(agrees(gm * 1.2, 0));
                // The modulus margin bounds the gain margin: gm ≥ 1 / (1 − m).
                prop_assert!(m >= 1.0 || gm >= 1.0 / (1.0 - m) - 1e-6, "gm {gm} < 1/(1 − {m})");
            }
            None => {
                for k in [1.5, 4.0, 30.0] {
                    prop_assert!(radius(k, 0) < 1.0, "no upper gain margin, yet unstable at ×{k}");
                }
            }
        }
        match r.gain_margin_low {
            Some(lo) => {
                prop_assert!(lo < 1.0);
                prop_assert!(radius(lo * 1.01, 0) < 1.0, "stable above the low gain margin {lo}");
                prop_assert!(radius(lo * 0.99, 0) > 1.0, "unstable below the low gain margin {lo}");
            }
            None => {
                for k in [0.8, 0.3, 0.05] {
                    prop_assert!(radius(k, 0) < 1.0, "no lower gain margin, yet unstable at ×{k}");
                }
            }
        }
        if let Some(pm) = r.phase_margin_deg {
            // … and the phase margin: pm ≥ 2 asin(m/2).
            prop_assert!((0.0..=180.0).contains(&pm));
            prop_assert!(pm >= (2.0 * (m / 2.0).min(1.0).asin()).to_degrees() - 1e-6, "pm {pm}° with m {m}");
        }
        match r.delay_margin_samples {
            Some(dm) => {
                for extra in 1..=dm {
                    prop_assert!(radius(1.0, extra) < 1.0, "{extra} samples more is within the delay margin {dm}");
                }
                prop_assert!(radius(1.0, dm + 1) >= STABLE_RADIUS, "{} samples more is past the delay margin", dm + 1);
                prop_assert!(agrees(1.0, dm) && agrees(1.0, dm + 1), "the delay margin {dm} in the time domain");
            }
            None => prop_assert!(radius(1.0, MAX_DELAY_MARGIN) < 1.0),
        }
    }
}

/// The paper's inner loop on a model of the thick sheet like the one commissioning identifies
/// (percent units, 2 scans of transport): margins a control engineer would sign off, and the
/// gain margin borne out by the loop simulated in the time domain, not only by the algebra.
#[test]
fn the_paper_inner_tuning_has_sound_margins_borne_out_in_the_time_domain() {
    let model = Carima::new(&[1.0, -0.35, 0.0], &[-0.55, -0.1, 0.0], 2).unwrap();
    let tuning = GpcTuning::PAPER_INNER;
    let d = design(&model, tuning, Constraints::NONE, 1).unwrap();
    let r = &d.robustness;
    assert!(r.closed_loop_stable, "{r:?}");
    let gm = r.gain_margin.expect("a finite gain margin");
    let pm = r.phase_margin_deg.expect("a phase margin");
    assert!(gm > 1.5, "gain margin {gm}");
    assert!(pm > 30.0, "phase margin {pm}°");
    assert!(r.delay_margin_samples.expect("a delay margin") >= 1, "{r:?}");
    assert!(growth(&model, tuning, gm * 0.95, 0, 4000) < 1e-3, "decays just inside the gain margin");
    assert!(growth(&model, tuning, gm * 1.05, 0, 4000) > 1e3, "grows just outside it");
}
