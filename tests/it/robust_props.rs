//! The unconstrained GPC's polynomial form and its robustness margins, checked against the
//! controller itself and against closed loops simulated in the time domain.

use filmline::control::design::{Plant, design};
use filmline::control::robust::{MAX_DELAY_MARGIN, characteristic, spectral_radius};
use filmline::control::{Carima, Constraints, Gpc, GpcTuning, LinearLaw, MoveBlock, Reference};
use proptest::prelude::*;

/// Second-order models with real poles |p| ≤ 0.9 (some near-integrating), a B of one sign, and
/// a T-filter on some.
fn model() -> impl Strategy<Value = Carima> {
    (
        -0.9f64..0.9,
        -0.9f64..0.9,
        prop::collection::vec(0.1f64..1.0, 1..4),
        1usize..5,
        prop::bool::ANY,
        prop::option::of(0.0f64..0.8),
    )
        .prop_map(|(p1, p2, b, d, neg, t1)| {
            let b: Vec<f64> = b.into_iter().map(|v| if neg { -v } else { v }).collect();
            let m = Carima::new(&[1.0, -(p1 + p2), p1 * p2], &b, d).unwrap();
            match t1 {
                Some(t1) => m.with_t_filter(&[1.0, -t1]).unwrap(),
                None => m,
            }
        })
}

fn tuning_for(d: usize) -> impl Strategy<Value = GpcTuning> {
    (0usize..=2, 0usize..12, 1usize..=3, 0.0f64..2.0, prop::option::of(0.0f64..0.9)).prop_map(
        move |(n1_off, h, nu, lambda, alpha)| {
            let n1 = (d + n1_off).saturating_sub(1).max(1);
            let n2 = (n1 + h).max(d + nu);
            GpcTuning { n1, n2, nu, lambda: lambda + 0.01, alpha: alpha.unwrap_or(0.0) }
        },
    )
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

/// Closed loop of the GPC on the model with its gain scaled by `k`, disturbed by a unit output
/// step: the largest `|y|` (the error, the setpoint being 0) over the last quarter of the run
/// divided by the largest over the first quarter.
fn growth(model: &Carima, tuning: GpcTuning, k: f64, samples: usize) -> f64 {
    let scaled: Vec<f64> = model.b().iter().map(|b| b * k).collect();
    let plant_model = Carima::new(model.a(), &scaled, model.delay()).unwrap();
    let mut plant = Plant::new(&plant_model);
    let mut gpc = Gpc::new(model.clone(), tuning, Constraints::NONE).unwrap();
    let (mut u, mut early, mut late) = (0.0, 0.0_f64, 0.0_f64);
    for t in 0..samples {
        let y = plant.output() + if t > 0 { 1.0 } else { 0.0 };
        let r = gpc.step(y, u, &Reference::constant(0.0), MoveBlock::default()).unwrap();
        u = r.u;
        plant.apply(u);
        let e = y.abs();
        if !e.is_finite() || e > 1e9 {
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
    #![proptest_config(ProptestConfig::with_cases(128))]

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

    /// The gain margins are where the closed loop's poles cross the unit circle, and the loop
    /// stands any extra whole-sample delay shorter than the delay margin.
    #[test]
    fn the_margins_are_where_the_closed_loop_turns_unstable((model, tuning) in case()) {
        let d = design(&model, tuning, Constraints::NONE, 1).unwrap();
        let (law, r) = (&d.controller, &d.robustness);
        let radius = |k: f64, extra: usize| spectral_radius(&characteristic(&model, law, k, extra));
        prop_assert_eq!(r.closed_loop_stable, radius(1.0, 0) < 1.0);
        prop_assume!(r.closed_loop_stable);
        let m = r.modulus_margin.unwrap();
        prop_assert!(m > 0.0 && m <= 1.0 + 1e-9, "modulus margin {m}");
        if let Some(gm) = r.gain_margin {
            prop_assert!(gm > 1.0);
            prop_assert!(radius(gm * 0.99, 0) < 1.0, "stable below the gain margin {gm}");
            prop_assert!(radius(gm * 1.01, 0) > 1.0, "unstable above the gain margin {gm}");
            // The modulus margin bounds the gain margin: gm ≥ 1 / (1 − m).
            prop_assert!(m >= 1.0 || gm >= 1.0 / (1.0 - m) - 1e-6, "gm {gm} < 1/(1 − {m})");
        }
        if let Some(lo) = r.gain_margin_low {
            prop_assert!(lo < 1.0);
            prop_assert!(radius(lo * 1.01, 0) < 1.0, "stable above the low gain margin {lo}");
            prop_assert!(radius(lo * 0.99, 0) > 1.0, "unstable below the low gain margin {lo}");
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
                prop_assert!(radius(1.0, dm + 1) >= 1.0, "{} samples more is past the delay margin", dm + 1);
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
    assert!(growth(&model, tuning, gm * 0.95, 4000) < 1e-3, "decays just inside the gain margin");
    assert!(growth(&model, tuning, gm * 1.05, 4000) > 1e3, "grows just outside it");
}
