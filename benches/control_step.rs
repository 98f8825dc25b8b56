//! Per-step cost of the control core with the paper's inner-loop tuning
//! (N1 = 1, N2 = 4, Nu = 2, λ = 0.5; na = 2, nb = 3; β_min = 0.8).
//!
//! * `adaptive_inner_step`: RLS update + rebuild of G/H/K from the new estimate (whenever it is
//!   accepted) + unconstrained solve: the RLS/GPC part of an inner sample (the scan checks and
//!   the Harris refit are not in it; the refit is timed below).
//! * `constrained_inner_step`: the same loop with rate limits tight enough that the QP is active
//!   in most steps (at least half of 100 steps before timing, asserted).
//! * `harris_inner_window`: the minimum-variance benchmark the runtime refits on every inner
//!   sample (AR(10) on the last 240 deviations, delay 3 as the shipped inner model).
//!
//! * `design_paper_inner`, `design/largest_request`: the tuning preview's computation
//!   (`POST /design`: step response, G, K, closed loop, RST law and robustness margins).
//!
//! * `inner_coverage`: the live margins' extra work for the inner loop
//!   (`control::operating::coverage`: the thick-sheet range the paper tuning covers on the
//!   shipped starting model, from 1040 µm at 30 m/min, within the shipped limits).
//!
//! Run: `cargo bench --bench control_step`.

use criterion::{Criterion, criterion_group, criterion_main};
use filmline::control::rls::{GainSign, Identifier, ModelChecks, RlsConfig};
use filmline::control::{Carima, Constraints, Gpc, GpcTuning, MoveBlock, Reference};
use std::hint::black_box;

fn setup(du_max: f64) -> (Gpc, Identifier, Carima) {
    let plant = Carima::new(&[1.0, -1.2, 0.35], &[-0.05, -0.07, -0.03], 2).expect("plant");
    let initial = Carima::new(&[1.0, -1.0, 0.2], &[-0.1, -0.05, -0.02], 2).expect("initial");
    let cfg = RlsConfig {
        na: 2,
        nb: 3,
        delay: 2,
        beta_min: 0.8,
        sigma0: 0.5,
        p0: 100.0,
        trace_max: 1e4,
        excitation_min: 1e-9,
        dead_zone: 0.0,
    };
    let checks = ModelChecks {
        gain_sign: GainSign::Negative,
        gain_min_abs: 0.01,
        gain_max_abs: 100.0,
        pole_radius_max: 0.999,
        inverse_response_max: f64::INFINITY,
    };
    let ident = Identifier::new(cfg, checks, &initial).expect("ident");
    let c = Constraints { u_min: -50.0, u_max: 50.0, du_max };
    let gpc = Gpc::new(initial.clone(), GpcTuning::PAPER_INNER, c).expect("gpc");
    (gpc, ident, plant)
}

/// A tiny deterministic plant + setpoint square wave driving the loop.
struct Loop {
    gpc: Gpc,
    ident: Identifier,
    plant: filmline::control::design::Plant,
    u: f64,
    k: u64,
}

impl Loop {
    fn step(&mut self) -> f64 {
        let y = self.plant.output();
        let r = *self.ident.update(Some(y), self.u, None);
        if r.accepted {
            let _ = self.gpc.update_coefficients(self.ident.good_a(), self.ident.good_b());
        }
        let _ = self.gpc.observe(y, self.u);
        let w = if (self.k / 20).is_multiple_of(2) { 1.0 } else { -1.0 };
        let u = self.gpc.compute(&Reference::constant(w), MoveBlock::default()).u;
        self.plant.apply(u);
        self.u = u;
        self.k += 1;
        u
    }
}

fn make(du_max: f64) -> Loop {
    let (gpc, ident, plant) = setup(du_max);
    let plant = filmline::control::design::Plant::new(&plant);
    let mut l = Loop { gpc, ident, plant, u: 0.0, k: 0 };
    for _ in 0..200 {
        l.step();
    }
    l
}

fn bench(c: &mut Criterion) {
    let mut l = make(f64::INFINITY);
    c.bench_function("adaptive_inner_step", |b| b.iter(|| black_box(l.step())));
    let mut l = make(0.05);
    let constrained = (0..100)
        .filter(|_| {
            l.step();
            l.gpc.report().status == filmline::control::SolveStatus::Constrained
        })
        .count();
    assert!(constrained >= 50, "the constrained bench must exercise the QP ({constrained}/100 steps did)");
    c.bench_function("constrained_inner_step", |b| b.iter(|| black_box(l.step())));
    // Seeded AR(1) noise, so the fit is full rank (a sum of sinusoids would be degenerate).
    let mut rng = filmline::rng::Rng::new(7);
    let mut e = 0.0;
    let window: Vec<f64> = (0..240)
        .map(|_| {
            e = 0.8 * e + rng.normal();
            e
        })
        .collect();
    let a = filmline::control::assess::harris(&window, 3, 10).expect("fit");
    assert!(a.harris > 0.05 && a.harris < 0.95, "the bench must exercise a real fit: {a:?}");
    c.bench_function("harris_inner_window", |b| {
        b.iter(|| black_box(filmline::control::assess::harris(black_box(&window), 3, 10)))
    });
}

/// `POST /design`'s computation: the paper's inner tuning on the shipped-like inner model, and
/// the largest request the API accepts (d = 64, na = nb = 8, a T-filter of order 4, N2 = 64,
/// Nu = 10) with a λ large enough that no dead-time limit is found, so all 32 extra delays
/// are tried: its worst case.
fn bench_design(c: &mut Criterion) {
    use filmline::control::design::design;
    let inner = Carima::new(&[1.0, -0.35, 0.0], &[-0.55, -0.1, 0.0], 2).expect("inner");
    c.bench_function("design_paper_inner", |b| {
        b.iter(|| black_box(design(&inner, GpcTuning::PAPER_INNER, Constraints::NONE, 40).expect("design")))
    });
    let largest = Carima::new(
        &[1.0, -0.5, 0.1, 0.01, 0.01, 0.01, 0.01, 0.01, 0.001],
        &[1.0, 0.5, 0.4, 0.3, 0.2, 0.1, 0.05, 0.01],
        64,
    )
    .and_then(|m| m.with_t_filter(&[1.0, -0.5, 0.06, 0.001, 0.0001]))
    .expect("largest");
    let tuning = GpcTuning { n1: 1, n2: 64, nu: 10, lambda: 10_000.0, alpha: 0.0 };
    let d = design(&largest, tuning, Constraints::NONE, 1000).expect("design");
    assert_eq!(d.robustness.delay_margin_samples, None, "every extra delay tried");
    let mut group = c.benchmark_group("design");
    group.sample_size(10);
    group.bench_function("largest_request", |b| {
        b.iter(|| black_box(design(&largest, tuning, Constraints::NONE, 1000).expect("design")))
    });
    group.finish();
}

/// The inner loop's coverage, as the live margins task computes it beside the margins.
fn bench_coverage(c: &mut Criterion) {
    use filmline::control::operating::{Bound, OperatingPoint, Span, coverage};
    use filmline::control::robust::Guideline;
    let model = Carima::new(&[1.0, -0.2, 0.0], &[-0.4, -0.24, 0.0], 3).expect("shipped");
    let law = Gpc::new(model.clone(), GpcTuning::PAPER_INNER, Constraints::NONE).expect("gpc").linear_law();
    let at = OperatingPoint { thick_um: 1040.0, speed_m_per_min: 30.0 };
    let span = Span { transport_m: 15.0, sample_s: 15.0, thick_um: [800.0, 1300.0], speed_m_per_min: [20.0, 40.0] };
    let c0 = coverage(&model, &law, Guideline::USUAL, at, at, span).expect("covered");
    assert_eq!(c0.thickest.bound, Bound::Guideline, "a bisection on the thick side: {c0:?}");
    c.bench_function("inner_coverage", |b| {
        b.iter(|| black_box(coverage(&model, &law, Guideline::USUAL, at, at, span).expect("covered")))
    });
}

criterion_group!(benches, bench, bench_design, bench_coverage);
criterion_main!(benches);
