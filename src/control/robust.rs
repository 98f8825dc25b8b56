//! Robustness margins of a linear loop: a [`Carima`] plant under a controller in RST form
//! ([`LinearLaw`], e.g. the unconstrained GPC from [`Gpc::linear_law`](super::Gpc::linear_law)).
//!
//! With the plant `y = q⁻ᵈ B/A · u` and the controller `R Δu = −S y + …`, the loop broken at the
//! plant input is
//!
//! ```text
//! L(z⁻¹) = z⁻ᵈ B(z⁻¹) S(z⁻¹) / (A(z⁻¹) Δ(z⁻¹) R(z⁻¹)),   Δ = 1 − z⁻¹,
//! ```
//!
//! and the closed loop's characteristic polynomial is `P = A Δ R + z⁻ᵈ B S` (monic in `z⁻¹`).
//! On the unit circle `z = e^{jω}`, `10⁻⁶ ≤ ω ≤ π` rad/sample:
//!
//! * **gain margin**: the loop stays stable for a plant gain `k · B` with
//!   `gain_margin_low < k < gain_margin`; the bounds are `1/|L|` where `L` crosses the negative
//!   real axis (`ω = 0` gives `k = 0`, through the integrator in `Δ`);
//! * **phase margin**: the least phase shift, lag or lead, that puts a gain crossover
//!   `|L(ω_c)| = 1` on `−1`: `|π + arg L(ω_c)|` (in `[0°, 180°]`, the smallest over several
//!   crossovers; a lead counts too, as a loop can be stable only conditionally);
//! * **delay margin**: how many whole samples of dead time the plant may have beyond the model's
//!   `d` with the loop still stable, found on `P` itself (`A Δ R + z⁻⁽ᵈ⁺ⁿ⁾ B S` for
//!   `n = 1, 2, …`). The continuous-time figure `(π + arg L(ω_c)) / ω_c` is not used: in a
//!   sampled loop whose `|L|` is above 1 at `ω = π` one sample more can destabilise it well
//!   short of that figure;
//! * **modulus margin**: `min_ω |1 + L|`, the distance of the Nyquist curve from `−1`, which
//!   bounds the others (`gain margin ≥ 1/(1 − m)`, `phase margin ≥ 2 asin(m/2)`); `1/m` is the
//!   peak of the sensitivity `|1/(1 + L)|`, the most a disturbance is amplified at any frequency.
//!
//! Margins are `None` when the nominal loop is unstable (they would mean nothing), and a bound
//! the loop never reaches (no crossing) is `None` too: unlimited.

use super::gpc::LinearLaw;
use super::model::{Carima, schur_cohn_unit};
use nalgebra::{Complex, DMatrix};
use serde::Serialize;
use std::f64::consts::PI;

/// Frequency points spaced evenly on `(0, π]`, before the crossings are refined by bisection.
const GRID: usize = 4096;

/// Points spaced evenly in `log ω` from [`W_MIN`] up to the first of [`GRID`] (0.7 % apart),
/// where a slow loop's crossover lies.
const LOW_GRID: usize = 1024;

/// Lowest frequency looked at (rad/sample): a gain crossover below it (a loop more than a
/// million samples slow) counts as none.
pub const W_MIN: f64 = 1e-6;

/// Longest extra dead time tried for the delay margin, in samples.
pub const MAX_DELAY_MARGIN: usize = 32;

/// The margins of one loop (see the [module documentation](self)).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Robustness {
    /// Every closed-loop pole strictly inside the unit circle.
    pub closed_loop_stable: bool,
    /// Largest closed-loop pole modulus: how fast the slowest mode dies away (`< 1` stable).
    pub pole_radius: f64,
    /// Factor on the plant gain at which the loop goes unstable; `None`: unstable, or no limit.
    pub gain_margin: Option<f64>,
    /// Factor on the plant gain below which the loop goes unstable; `None`: unstable, or none
    /// above 0 (only a gain of 0, which stops the integral action, ends it).
    pub gain_margin_low: Option<f64>,
    /// Phase margin in degrees at the gain crossover; `None`: unstable, or `|L|` never 1.
    pub phase_margin_deg: Option<f64>,
    /// Gain crossover frequency `ω_c` in rad/sample.
    pub crossover_rad_per_sample: Option<f64>,
    /// Whole samples of extra dead time the loop stands: every extra delay from 1 to this keeps
    /// it stable, one more does not (0: one sample more destabilises it). `None`: unstable, or
    /// stable with every extra delay up to [`MAX_DELAY_MARGIN`].
    pub delay_margin_samples: Option<usize>,
    /// `min |1 + L|`; `None`: unstable.
    pub modulus_margin: Option<f64>,
}

/// The usual guideline for a sampled loop's margins: modulus margin ≥ 0.5 (a disturbance
/// amplified at most twofold), gain margin ≥ 2 (and, for a conditionally stable loop, a lower
/// gain limit ≤ 0.5), phase margin ≥ 30°, and at least one sample of extra dead time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Guideline {
    /// Least modulus margin.
    pub modulus_min: f64,
    /// Least gain margin (factor on the plant gain).
    pub gain_min: f64,
    /// Largest lower gain limit.
    pub gain_low_max: f64,
    /// Least phase margin (degrees).
    pub phase_min_deg: f64,
    /// Least extra dead time (whole samples).
    pub delay_min_samples: usize,
}

impl Guideline {
    /// The usual values (see the type).
    pub const USUAL: Self =
        Self { modulus_min: 0.5, gain_min: 2.0, gain_low_max: 0.5, phase_min_deg: 30.0, delay_min_samples: 1 };

    /// The guideline made stricter by `factor` (> 1) on the continuous margins, and by one
    /// sample on the dead time (counted in whole samples): what margins must meet for an alarm
    /// raised below [`Guideline::USUAL`] to clear, so a model hovering at a limit does not
    /// chatter. A factor of 1 or less leaves the guideline as it is.
    pub fn tightened(self, factor: f64) -> Self {
        if factor <= 1.0 {
            return self;
        }
        Self {
            modulus_min: self.modulus_min * factor,
            gain_min: self.gain_min * factor,
            gain_low_max: self.gain_low_max / factor,
            phase_min_deg: self.phase_min_deg * factor,
            delay_min_samples: self.delay_min_samples + 1,
        }
    }

    /// The margins of `r` that fall short of the guideline, by their [`Robustness`] field
    /// names, judged as shown (gain and modulus margins to two decimals, the phase margin to
    /// one), so a value is never flagged beside a figure that reads as meeting it. An unstable
    /// loop gives `["closed_loop_stable"]`; a margin that is unlimited (`None`) meets it.
    pub fn shortfalls(&self, r: &Robustness) -> Vec<&'static str> {
        self.judge(r).filter_map(|(name, short)| short.then_some(name)).collect()
    }

    /// Every margin of `r` meets the guideline ([`Guideline::shortfalls`] is empty), without
    /// allocating: what the control task asks each tick an alarm is held.
    pub fn met_by(&self, r: &Robustness) -> bool {
        !self.judge(r).any(|(_, short)| short)
    }

    /// Each margin by its field name, and whether it falls short (as [`Guideline::shortfalls`]
    /// judges it).
    fn judge(&self, r: &Robustness) -> impl Iterator<Item = (&'static str, bool)> {
        let shown = |v: f64, decimals: i32| {
            let f = 10f64.powi(decimals);
            (v * f).round() / f
        };
        let stable = r.closed_loop_stable;
        // An unstable loop has no margins to judge: that alone.
        let margins = [
            ("gain_margin", r.gain_margin.is_some_and(|g| shown(g, 2) < self.gain_min)),
            ("gain_margin_low", r.gain_margin_low.is_some_and(|g| shown(g, 2) > self.gain_low_max)),
            ("phase_margin_deg", r.phase_margin_deg.is_some_and(|p| shown(p, 1) < self.phase_min_deg)),
            ("delay_margin_samples", r.delay_margin_samples.is_some_and(|d| d < self.delay_min_samples)),
            ("modulus_margin", r.modulus_margin.is_some_and(|m| shown(m, 2) < self.modulus_min)),
        ];
        std::iter::once(("closed_loop_stable", !stable)).chain(margins.into_iter().filter(move |_| stable))
    }
}

/// `Σ p_k z^{−k}` at `z⁻¹ = zi` (Horner's rule: one complex product a coefficient, no
/// trigonometry).
fn eval(p: &[f64], zi: Complex<f64>) -> Complex<f64> {
    p.iter().rev().fold(Complex::new(0.0, 0.0), |acc, c| acc * zi + c)
}

/// Product of two polynomials in `z⁻¹`.
pub fn poly_mul(p: &[f64], q: &[f64]) -> Vec<f64> {
    let mut out = vec![0.0; p.len() + q.len() - 1];
    for (i, a) in p.iter().enumerate() {
        for (j, b) in q.iter().enumerate() {
            out[i + j] += a * b;
        }
    }
    out
}

/// Coefficients at or below this fraction of the largest are rounding (the predictor cancels a
/// dead time's worth of them exactly) and are taken as 0: left in, an `m`-fold root at 0 moved
/// by `ε` would read as a pole of modulus `ε^(1/m)`.
const NOISE: f64 = 1e-12;

/// A closed loop counts as stable when its largest pole is inside this radius: a loop on the
/// unit circle to within rounding is not.
pub const STABLE_RADIUS: f64 = 1.0 - 1e-9;

/// Largest root modulus of `p(z) = z^n + p1 z^(n−1) + … + pn` (`p = [1, p1 … pn]`, any
/// degree; trailing zeros are roots at 0). From the eigenvalues of the companion matrix, with
/// the QR iterations capped: where they do not converge (nalgebra 0.35 has no exceptional
/// shifts, and a cyclic companion like `z³ + 0.5` can keep its shifts at 0), by bisection on the
/// radius with the Schur–Cohn test, which always ends. Non-finite coefficients: `∞`.
pub fn spectral_radius(p: &[f64]) -> f64 {
    if p.is_empty() || !p.iter().all(|v| v.is_finite()) || p[0] == 0.0 {
        return f64::INFINITY;
    }
    let scale = p.iter().fold(0.0_f64, |m, v| m.max(v.abs()));
    let mut q: Vec<f64> = p.iter().map(|v| if v.abs() <= NOISE * scale { 0.0 } else { v / p[0] }).collect();
    while q.len() > 1 && q.last() == Some(&0.0) {
        q.pop();
    }
    let n = q.len() - 1;
    if n == 0 {
        return 0.0;
    }
    let mut c = DMatrix::<f64>::zeros(n, n);
    for j in 0..n {
        c[(0, j)] = -q[j + 1];
    }
    for i in 1..n {
        c[(i, i - 1)] = 1.0;
    }
    match nalgebra::linalg::Schur::try_new(c, f64::EPSILON, 100 * n) {
        Some(schur) => schur
            .complex_eigenvalues()
            .iter()
            .map(|z| if z.norm().is_finite() { z.norm() } else { f64::INFINITY })
            .fold(0.0, f64::max),
        None => radius_by_bisection(&q),
    }
}

/// The root radius of monic `q` to 1e-12 relative, by bisection on [`roots_inside`].
fn radius_by_bisection(q: &[f64]) -> f64 {
    // Cauchy's bound: every root is within 1 + max |q_i|.
    let (mut lo, mut hi) = (0.0, 1.0 + q[1..].iter().fold(0.0_f64, |m, v| m.max(v.abs())));
    while hi - lo > 1e-12 * hi {
        let mid = 0.5 * (lo + hi);
        if roots_inside(q, mid) {
            hi = mid;
        } else {
            lo = mid;
        }
    }
    hi
}

/// Schur–Cohn test of any degree: are all roots of monic `q` strictly inside `|z| < radius`?
/// The roots of `q(r w)` are those of `q` over `r`; its coefficients `q_i r^(−i)` are formed in
/// logarithms and brought to a largest of 1, so no radius overflows them.
pub fn roots_inside(q: &[f64], radius: f64) -> bool {
    let n = q.len() - 1;
    if n == 0 {
        return true;
    }
    if !(radius > 0.0) {
        return false;
    }
    let logs: Vec<f64> = q.iter().enumerate().map(|(i, v)| v.abs().ln() - i as f64 * radius.ln()).collect();
    let top = logs.iter().copied().filter(|l| l.is_finite()).fold(f64::NEG_INFINITY, f64::max);
    let mut c: Vec<f64> = q.iter().zip(&logs).map(|(v, l)| v.signum() * (l - top).exp()).collect();
    for (ci, v) in c.iter_mut().zip(q) {
        if *v == 0.0 {
            *ci = 0.0;
        }
    }
    let mut next = vec![0.0; n + 1];
    schur_cohn_unit(&mut c, &mut next)
}

/// The closed-loop characteristic polynomial `A Δ R + z⁻ᵈ B S` with the plant gain scaled by
/// `k` and `extra_delay` samples added to the plant's.
pub fn characteristic(model: &Carima, law: &LinearLaw, k: f64, extra_delay: usize) -> Vec<f64> {
    let adr = poly_mul(&poly_mul(model.a(), &[1.0, -1.0]), &law.r);
    let bs = poly_mul(model.b(), &law.s);
    let d = model.delay() + extra_delay;
    let mut p = vec![0.0; adr.len().max(d + bs.len())];
    p[..adr.len()].copy_from_slice(&adr);
    for (i, v) in bs.iter().enumerate() {
        p[d + i] += k * v;
    }
    p
}

/// The loop transfer `L(e^{jω})`.
pub fn loop_transfer(model: &Carima, law: &LinearLaw, w: f64) -> Complex<f64> {
    let zi = Complex::from_polar(1.0, -w);
    let num = eval(model.b(), zi) * eval(&law.s, zi) * Complex::from_polar(1.0, -(model.delay() as f64) * w);
    let den = eval(model.a(), zi) * (1.0 - zi) * eval(&law.r, zi);
    num / den
}

/// Bisects `f` (continuous, of opposite signs at `lo` and `hi`) to a root.
fn bisect(mut lo: f64, mut hi: f64, f: impl Fn(f64) -> f64) -> f64 {
    let flo = f(lo);
    for _ in 0..60 {
        let mid = 0.5 * (lo + hi);
        if (f(mid) > 0.0) == (flo > 0.0) {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    0.5 * (lo + hi)
}

/// The margins of `model` under `law`.
pub fn margins(model: &Carima, law: &LinearLaw) -> Robustness {
    margins_upto(model, law, MAX_DELAY_MARGIN)
}

/// [`margins`] with the dead-time search stopped after `max_extra_delay` samples (at most
/// [`MAX_DELAY_MARGIN`]): `delay_margin_samples` is `None` when the loop stands every extra
/// delay up to that. Enough to judge a [`Guideline`] with `max_extra_delay ≥
/// delay_min_samples`, and much cheaper than the whole search on a robust loop (one
/// eigenvalue problem a sample).
pub fn margins_upto(model: &Carima, law: &LinearLaw, max_extra_delay: usize) -> Robustness {
    let pole_radius = spectral_radius(&characteristic(model, law, 1.0, 0));
    let stable = pole_radius < STABLE_RADIUS;
    let mut out = Robustness {
        closed_loop_stable: stable,
        pole_radius,
        gain_margin: None,
        gain_margin_low: None,
        phase_margin_deg: None,
        crossover_rad_per_sample: None,
        delay_margin_samples: None,
        modulus_margin: None,
    };
    if !stable {
        return out;
    }
    let l = |w: f64| loop_transfer(model, law, w);
    // Evenly spaced in log ω up to the first linear point, then linearly: fine at both ends.
    let first = PI / GRID as f64;
    let step = (first / W_MIN).ln() / LOW_GRID as f64;
    let grid: Vec<f64> = (0..LOW_GRID)
        .map(|i| W_MIN * (step * i as f64).exp())
        .chain((1..=GRID).map(|i| PI * i as f64 / GRID as f64))
        .collect();
    let points = grid.len();
    let values: Vec<Complex<f64>> = grid.iter().map(|w| l(*w)).collect();
    let (mut gm_hi, mut gm_lo) = (f64::INFINITY, 0.0_f64);
    let mut note_real_crossing = |v: Complex<f64>| {
        // |L| ≈ 0 (a zero of B on the circle) is no crossing: no gain would bring it to −1.
        if v.re < -1e-9 && v.re.is_finite() {
            let k = 1.0 / v.re.abs();
            if k > 1.0 {
                gm_hi = gm_hi.min(k);
            } else if k < 1.0 {
                gm_lo = gm_lo.max(k);
            }
        }
    };
    let (mut pm_rad, mut wc) = (f64::INFINITY, None::<f64>);
    let mut min_dist = f64::INFINITY;
    let mut min_at = 0;
    for i in 0..points {
        let v = values[i];
        let dist = (v + 1.0).norm();
        if dist < min_dist {
            min_dist = dist;
            min_at = i;
        }
        if i + 1 == points {
            break;
        }
        let (w0, w1, v1) = (grid[i], grid[i + 1], values[i + 1]);
        if (v.im > 0.0) != (v1.im > 0.0) {
            let w = bisect(w0, w1, |w| l(w).im);
            let at = l(w);
            // A sign change through a pole of L (infinite there) is no crossing of the axis.
            if at.im.abs() <= 1e-6 * at.norm() {
                note_real_crossing(at);
            }
        }
        if (v.norm() > 1.0) != (v1.norm() > 1.0) {
            let w = bisect(w0, w1, |w| l(w).norm() - 1.0);
            // How far L(ω_c) is from −1 around the unit circle, either way: the least phase
            // shift, lag or lead, that puts this crossover on −1.
            let lag = (PI + l(w).arg()).rem_euclid(2.0 * PI);
            let shift = lag.min(2.0 * PI - lag);
            if shift < pm_rad {
                pm_rad = shift;
                wc = Some(w);
            }
        }
    }
    // L(e^{jπ}) is real: a crossing there has no sign change to find.
    let at_pi = values[points - 1];
    if at_pi.im.abs() <= 1e-12 * at_pi.norm().max(1.0) {
        note_real_crossing(at_pi);
    }
    // Refine the closest approach to −1 (golden section between the grid neighbours).
    let (mut a, mut b) = (grid[min_at.saturating_sub(1)], grid[(min_at + 1).min(points - 1)]);
    let dist = |w: f64| (l(w) + 1.0).norm();
    let g = (5.0_f64.sqrt() - 1.0) / 2.0;
    for _ in 0..60 {
        let (c, d) = (b - g * (b - a), a + g * (b - a));
        if dist(c) < dist(d) {
            b = d;
        } else {
            a = c;
        }
    }
    out.modulus_margin = Some(min_dist.min(dist(0.5 * (a + b))));
    out.gain_margin = gm_hi.is_finite().then_some(gm_hi);
    out.gain_margin_low = (gm_lo > 0.0).then_some(gm_lo);
    out.phase_margin_deg = pm_rad.is_finite().then(|| pm_rad.to_degrees());
    out.crossover_rad_per_sample = wc;
    out.delay_margin_samples = (1..=max_extra_delay.min(MAX_DELAY_MARGIN))
        .find(|n| spectral_radius(&characteristic(model, law, 1.0, *n)) >= STABLE_RADIUS)
        .map(|n| n - 1);
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    /// `L = k z⁻¹ / (1 − z⁻¹)`: the plant `y = z⁻¹ u` (A = 1, B = k) under `Δu = −y`.
    fn integrator(k: f64) -> (Carima, LinearLaw) {
        let m = Carima::new(&[1.0], &[k], 1).expect("model");
        (m, LinearLaw { r: vec![1.0], s: vec![1.0] })
    }

    #[test]
    fn the_guideline_names_each_margin_short_of_it_as_shown_and_its_tightened_form_more() {
        // The integrator at k = 1: gain margin 2 and modulus margin 0.5 to rounding, which meet
        // the guideline as shown; no sample of extra dead time, which does not.
        let (m, law) = integrator(1.0);
        let r = margins(&m, &law);
        assert_eq!(Guideline::USUAL.shortfalls(&r), ["delay_margin_samples"]);
        let strict = Guideline::USUAL.tightened(1.05);
        assert_eq!(strict.shortfalls(&r), ["gain_margin", "delay_margin_samples", "modulus_margin"]);
        // At k = 0.5 every margin meets it, and the tightened form too (two samples of extra
        // dead time, the one more it asks for); at k = 0.8 one sample only, which meets the
        // guideline but not its tightened form; at k = 1.2 the gain margin (1.67) and the
        // modulus margin fall short too.
        let (m, law) = integrator(0.5);
        let r = margins(&m, &law);
        assert_eq!(r.delay_margin_samples, Some(2), "{r:?}");
        assert!(Guideline::USUAL.shortfalls(&r).is_empty() && strict.shortfalls(&r).is_empty(), "{r:?}");
        let (m, law) = integrator(0.8);
        let r = margins(&m, &law);
        assert_eq!(r.delay_margin_samples, Some(1), "{r:?}");
        assert!(Guideline::USUAL.shortfalls(&r).is_empty(), "{r:?}");
        assert_eq!(strict.shortfalls(&r), ["delay_margin_samples"]);
        assert_eq!(Guideline::USUAL.tightened(1.0), Guideline::USUAL);
        let (m, law) = integrator(1.2);
        assert_eq!(
            Guideline::USUAL.shortfalls(&margins(&m, &law)),
            ["gain_margin", "delay_margin_samples", "modulus_margin"]
        );
        // Unstable (k past 2): that alone.
        let (m, law) = integrator(2.5);
        assert_eq!(Guideline::USUAL.shortfalls(&margins(&m, &law)), ["closed_loop_stable"]);
        // A lower gain limit above 0.5, and a phase margin under 30°, are named too.
        let low = Robustness {
            closed_loop_stable: true,
            pole_radius: 0.5,
            gain_margin: None,
            gain_margin_low: Some(0.6),
            phase_margin_deg: Some(29.94),
            crossover_rad_per_sample: Some(0.3),
            delay_margin_samples: None,
            modulus_margin: Some(0.6),
        };
        assert_eq!(Guideline::USUAL.shortfalls(&low), ["gain_margin_low", "phase_margin_deg"]);
        // 29.96° shows as 30.0°: met.
        assert_eq!(
            Guideline::USUAL.shortfalls(&Robustness { phase_margin_deg: Some(29.96), ..low }),
            ["gain_margin_low"]
        );
    }

    #[test]
    fn an_integrator_with_one_sample_of_delay_has_its_analytic_margins() {
        // arg L = −π/2 − ω/2 reaches −π at ω = π where |L| = k/2: gain margin 2/k. |L| = 1 at
        // ω_c = 2 asin(k/2), phase margin π/2 − ω_c/2; with k = 1: ω_c = π/3, 60°, 1 sample.
        let (m, law) = integrator(1.0);
        let r = margins(&m, &law);
        assert!(r.closed_loop_stable);
        assert_relative_eq!(r.pole_radius, 0.0, epsilon = 1e-9); // P = 1 − z⁻¹ + z⁻¹ = 1
        assert_relative_eq!(r.gain_margin.expect("gm"), 2.0, epsilon = 1e-9);
        assert_eq!(r.gain_margin_low, None);
        assert_relative_eq!(r.crossover_rad_per_sample.expect("wc"), PI / 3.0, epsilon = 1e-9);
        assert_relative_eq!(r.phase_margin_deg.expect("pm"), 60.0, epsilon = 1e-7);
        // 60° at π/3 rad/sample is one sample: one more puts the loop on the edge, which is not
        // stable (and at k = 1.01 past it).
        assert_eq!(r.delay_margin_samples, Some(0));
        let (m101, law101) = integrator(1.01);
        assert_eq!(margins(&m101, &law101).delay_margin_samples, Some(0));
        // |1 + L| = |1 − z⁻¹ + z⁻¹| / |1 − z⁻¹| = 1 / (2 sin(ω/2)), least (1/2) at ω = π.
        assert_relative_eq!(r.modulus_margin.expect("mm"), 0.5, epsilon = 1e-9);
        // One sample more and P = 1 − z⁻¹ + z⁻² has its roots on the unit circle.
        assert_relative_eq!(spectral_radius(&characteristic(&m, &law, 1.0, 1)), 1.0, epsilon = 1e-9);
        // At k = 0.5 (ω_c = 2 asin ¼, 75.5°): z⁻¹ … z⁻³ more keep 1 − z⁻¹ + 0.5 z⁻⁽¹⁺ⁿ⁾ stable?
        let (m, law) = integrator(0.5);
        let r = margins(&m, &law);
        let tolerated = r.delay_margin_samples.expect("dm");
        assert!(spectral_radius(&characteristic(&m, &law, 1.0, tolerated)) < STABLE_RADIUS);
        assert!(spectral_radius(&characteristic(&m, &law, 1.0, tolerated + 1)) >= STABLE_RADIUS);
        assert!(tolerated >= 1, "75° of phase margin at 0.5 rad/sample stands a sample more");
    }

    #[test]
    fn a_slow_loops_crossover_far_below_the_first_linear_grid_point_is_found() {
        // k = 10⁻⁴: ω_c = 2 asin(k/2) ≈ 10⁻⁴ rad/sample, phase margin 90° − ω_c/2.
        let (m, law) = integrator(1e-4);
        let r = margins(&m, &law);
        let wc = 2.0 * (0.5e-4_f64).asin();
        assert_relative_eq!(r.crossover_rad_per_sample.expect("wc"), wc, max_relative = 1e-9);
        assert_relative_eq!(r.phase_margin_deg.expect("pm"), (PI / 2.0 - wc / 2.0).to_degrees(), epsilon = 1e-7);
        assert_relative_eq!(r.gain_margin.expect("gm"), 2e4, max_relative = 1e-9);
    }

    #[test]
    fn an_unstable_loop_has_no_margins() {
        let (m, law) = integrator(2.5);
        let r = margins(&m, &law);
        assert!(!r.closed_loop_stable);
        assert!(r.pole_radius > 1.0);
        assert_eq!((r.gain_margin, r.phase_margin_deg, r.modulus_margin), (None, None, None));
    }

    #[test]
    fn spectral_radius_matches_known_roots() {
        assert_relative_eq!(spectral_radius(&[1.0, -1.5, 0.7]), 0.7_f64.sqrt(), epsilon = 1e-12);
        assert_relative_eq!(spectral_radius(&[1.0, 0.5, -0.6]), (0.25_f64 + 2.4).sqrt() / 2.0 + 0.25, epsilon = 1e-12);
        assert_eq!(spectral_radius(&[1.0, 0.0, 0.0]), 0.0);
        assert_eq!(spectral_radius(&[1.0]), 0.0);
        assert_eq!(spectral_radius(&[1.0, f64::NAN]), f64::INFINITY);
        // The cyclic companion of z³ + 0.5 (nalgebra#611's shape): roots of modulus 0.5^(1/3).
        assert_relative_eq!(spectral_radius(&[1.0, 0.0, 0.0, 0.5]), 0.5_f64.powf(1.0 / 3.0), epsilon = 1e-9);
        // Rounding where a dead time cancels is no pole: 1 − 0.3 z⁻¹ + 0.02 z⁻² (roots 0.2, 0.1)
        // with 1e-16 in the next 60 coefficients is still 0.2, not 1e-16^(1/60) ≈ 0.54.
        let mut p = vec![1.0, -0.3, 0.02];
        p.extend((0..60).map(|i| if i % 2 == 0 { 1e-16 } else { -1e-16 }));
        assert_relative_eq!(spectral_radius(&p), 0.2, epsilon = 1e-9);
    }

    #[test]
    fn the_bisection_and_the_eigenvalues_agree() {
        for p in
            [vec![1.0, -1.5, 0.7], vec![1.0, 0.5, -0.6], vec![1.0, 0.0, 0.0, 0.5], vec![1.0, -0.9, 0.2, 0.1, -0.05]]
        {
            assert_relative_eq!(radius_by_bisection(&p), spectral_radius(&p), max_relative = 1e-9);
        }
        // Far from 1 either way, where r^(−i) would overflow unscaled.
        let mut tiny = vec![1.0];
        tiny.extend(std::iter::repeat_n(0.0, 199));
        tiny.push(1e-300);
        assert_relative_eq!(radius_by_bisection(&tiny), 1e-300_f64.powf(1.0 / 200.0), max_relative = 1e-9);
        assert!(roots_inside(&[1.0, -0.5], 0.5 + 1e-12) && !roots_inside(&[1.0, -0.5], 0.5 - 1e-12));
    }
}
