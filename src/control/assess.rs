//! Control performance assessment: the minimum-variance benchmark (Harris 1989).
//!
//! With the conventions of the [module root](super) a move computed at sample `t` first
//! reaches the output at `t + d`. Write the closed-loop error as its Wold (moving-average)
//! expansion in the innovations `a`:
//!
//! ```text
//! e(t) = ψ0 a(t) + ψ1 a(t−1) + … + ψ_{d−1} a(t−d+1)  +  ψ_d a(t−d) + …,      ψ0 = 1
//!        └──────────── feedback-invariant ───────────┘     └ what the controller shapes ┘
//! ```
//!
//! The first `d` terms are innovations that arrived after the last move able to act on
//! `e(t)` was computed, so *no* controller can remove them; a minimum-variance controller
//! removes all the rest. Hence the bound and the index
//!
//! ```text
//! σ²_mv = σ²_a · (ψ0² + … + ψ²_{d−1}),        η = σ²_mv / E[e²]   (0 ≤ η ≤ 1)
//! ```
//!
//! `η` near 1: the loop is as good as any linear controller can be with this delay; near 0:
//! most of its variance could be removed. Both are estimated from routine closed-loop data,
//! without a model of the disturbance: an AR(`p`) model `e(t) = Σ φ_k e(t−k) + a(t)` is fitted
//! to the mean-removed error by least squares, `σ²_a` is its residual variance (the residual sum
//! of squares over the `n − p` equations, divided by the `n − 2p` degrees of freedom the `p`
//! coefficients leave), and the `ψ`
//! are its impulse response, `ψ_i = Σ_{k=1}^{min(i,p)} φ_k ψ_{i−k}`. `E[e²]` is the mean square
//! of the error itself, so a steady offset counts against the loop.
//!
//! The estimate assumes the error is stationary over the window (a regulation period, not a
//! setpoint change) and that `d` is the loop's true delay; a delay taken too long makes every
//! loop look good (`η → 1`), one taken too short makes it look worse than it is.
//!
//! No allocation: the normal equations live in fixed arrays of order [`MAX_AR_ORDER`].

use super::ControlError;
use super::linalg::{cholesky_in_place, cholesky_solve};
use serde::Serialize;

/// Largest AR order the estimator fits.
pub const MAX_AR_ORDER: usize = 24;

/// Fewest samples per AR coefficient accepted (`n ≥ MIN_SAMPLES_PER_COEF · p`).
pub const MIN_SAMPLES_PER_COEF: usize = 5;

/// The minimum-variance benchmark of one error series.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Assessment {
    /// Root mean square of the error (its units), offset included.
    pub rms: f64,
    /// Mean of the error (the offset).
    pub mean: f64,
    /// Estimated standard deviation a minimum-variance controller would leave, `σ_mv`.
    pub mv_sigma: f64,
    /// Harris index `η = σ²_mv / E[e²]`, clipped to `[0, 1]`.
    pub harris: f64,
    /// Samples used.
    pub samples: usize,
}

impl Assessment {
    /// Standard deviation of the error (the offset removed).
    pub fn sigma(&self) -> f64 {
        (self.rms * self.rms - self.mean * self.mean).max(0.0).sqrt()
    }
}

/// Estimates the minimum-variance benchmark of `error` (one value per loop sample) for a loop
/// whose moves first act `delay ≥ 1` samples later, with an AR model of `order` (1 …
/// [`MAX_AR_ORDER`]). Needs at least `MIN_SAMPLES_PER_COEF · order` finite samples, and a
/// delay of at most half of them.
pub fn harris(error: &[f64], delay: usize, order: usize) -> Result<Assessment, ControlError> {
    if order == 0 || order > MAX_AR_ORDER {
        return Err(ControlError::invalid("order", format!("must be 1 … {MAX_AR_ORDER}")));
    }
    if delay == 0 {
        return Err(ControlError::invalid("delay", "must be ≥ 1 sample"));
    }
    let n = error.len();
    if n < MIN_SAMPLES_PER_COEF * order {
        return Err(ControlError::invalid(
            "error",
            format!("{n} samples; an AR({order}) fit needs at least {}", MIN_SAMPLES_PER_COEF * order),
        ));
    }
    if error.iter().any(|v| !v.is_finite()) {
        return Err(ControlError::invalid("error", "contains a non-finite value"));
    }
    // The bound sums the first `delay` impulse-response terms: a delay of half the series or
    // more says nothing (and a huge one would loop that long).
    if delay > n / 2 {
        return Err(ControlError::invalid("delay", format!("must be at most half the {n} samples ({})", n / 2)));
    }
    let p = order;
    let mean = error.iter().sum::<f64>() / n as f64;
    let ms = error.iter().map(|v| v * v).sum::<f64>() / n as f64;

    // Normal equations R φ = r over t = p … n−1, on the mean-removed series.
    let mut r_mat = [0.0; MAX_AR_ORDER * MAX_AR_ORDER];
    let mut phi = [0.0; MAX_AR_ORDER];
    for t in p..n {
        let y = error[t] - mean;
        for i in 0..p {
            let xi = error[t - 1 - i] - mean;
            phi[i] += xi * y;
            for j in 0..=i {
                r_mat[i * p + j] += xi * (error[t - 1 - j] - mean);
            }
        }
    }
    let trace: f64 = (0..p).map(|i| r_mat[i * p + i]).sum();
    if trace <= 0.0 {
        // The mean-removed error is identically zero: what is left is the offset, which a
        // controller with integral action removes entirely.
        return Ok(finish(ms, 0.0, mean, n));
    }
    for i in 0..p {
        for j in 0..i {
            r_mat[j * p + i] = r_mat[i * p + j];
        }
        // A ridge far below any noise level keeps R positive definite when the series is
        // (nearly) exactly predictable by fewer than `p` coefficients, e.g. a pure sinusoid;
        // the fit then finds that predictor and σ²_a ≈ 0, as it should.
        r_mat[i * p + i] += RIDGE * trace / p as f64;
    }
    // The equations scaled to a unit mean diagonal (the coefficients do not change), so the
    // fit's conditioning, not the series' amplitude, decides what counts as singular.
    let norm = p as f64 / trace;
    for v in r_mat[..p * p].iter_mut().chain(phi[..p].iter_mut()) {
        *v *= norm;
    }
    if cholesky_in_place(&mut r_mat[..p * p], p).is_err() {
        return Err(ControlError::invalid("error", "the AR normal equations are singular"));
    }
    cholesky_solve(&r_mat[..p * p], p, &mut phi[..p]);

    let mut rss = 0.0;
    for t in p..n {
        let mut pred = 0.0;
        for k in 0..p {
            pred += phi[k] * (error[t - 1 - k] - mean);
        }
        let a = error[t] - mean - pred;
        rss += a * a;
    }
    // Residual variance with the degrees of freedom the fit used taken off: `n − p` equations,
    // `p` coefficients fitted to them (`n ≥ 5p`, so at least `3p` are left). Divided by the
    // equations alone, it is low by `(n − 2p)/(n − p)`: 25 % at the shortest series accepted.
    let sigma2_a = rss / (n - 2 * p) as f64;

    // Impulse response ψ of 1 / (1 − Σ φ_k q⁻ᵏ), only the first `delay` terms are needed;
    // ψ_i depends on at most the last `p` of them, kept in a ring.
    let mut ring = [0.0; MAX_AR_ORDER];
    let mut sum_psi2 = 0.0;
    for i in 0..delay {
        let psi = if i == 0 { 1.0 } else { (1..=i.min(p)).map(|k| phi[k - 1] * ring[(i - k) % MAX_AR_ORDER]).sum() };
        ring[i % MAX_AR_ORDER] = psi;
        sum_psi2 += psi * psi;
    }
    Ok(finish(ms, sigma2_a * sum_psi2, mean, n))
}

/// Relative ridge added to the diagonal of the AR normal equations.
const RIDGE: f64 = 1e-9;

fn finish(ms: f64, mv: f64, mean: f64, n: usize) -> Assessment {
    // The bound on the mean-removed error cannot exceed its variance (an estimate can, by a
    // rounding or a short-series bias).
    let mv = mv.clamp(0.0, (ms - mean * mean).max(0.0));
    let harris = if ms > 0.0 { (mv / ms).clamp(0.0, 1.0) } else { 1.0 };
    let mut a = Assessment { rms: ms.sqrt(), mean, mv_sigma: mv.sqrt(), harris, samples: n };
    // Clipped to the spread as `sigma()` computes it (from `rms`, which rounds once more than
    // `ms`): a loop at the bound reports the two equal, not the bound a bit above.
    a.mv_sigma = a.mv_sigma.min(a.sigma());
    a
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Seeded standard-normal noise (the simulator's generator; test-only use of `plant`).
    fn noise(n: usize, seed: u64) -> Vec<f64> {
        let mut rng = crate::rng::Rng::new(seed);
        (0..n).map(|_| rng.normal()).collect()
    }

    #[test]
    fn white_noise_is_at_the_bound() {
        let e = noise(20_000, 1);
        for d in [1, 3, 8] {
            let a = harris(&e, d, 10).expect("fit");
            assert!(a.harris > 0.98, "d {d}: η {}", a.harris);
        }
    }

    /// On the shortest series accepted (5 samples per coefficient) the bound is not biased low:
    /// white noise, at the bound by definition, scores about 1 in the median over seeds (the
    /// residual mean square over the equations alone gave 0.75).
    #[test]
    fn a_short_series_is_not_biased_below_the_bound() {
        let mut etas: Vec<f64> = (0..201).map(|seed| harris(&noise(100, seed), 1, 20).expect("fit").harris).collect();
        etas.sort_by(f64::total_cmp);
        let median = etas[etas.len() / 2];
        assert!(median > 0.9, "median η {median}");
    }

    /// The bound never exceeds the loop's own spread, to the last bit: a loop at the bound (η
    /// clipped to 1) reports `mv_sigma == sigma()`, not one rounding above it.
    #[test]
    fn the_bound_is_never_above_the_spread_it_is_clipped_to() {
        for seed in 0..2000 {
            let e: Vec<f64> = noise(100, seed).iter().map(|v| 0.37 * v + 0.01).collect();
            let a = harris(&e, 1, 20).expect("fit");
            assert!(a.mv_sigma <= a.sigma(), "seed {seed}: {} > {}", a.mv_sigma, a.sigma());
        }
    }

    #[test]
    fn ar1_matches_the_analytic_bound() {
        // e(t) = 0.9 e(t−1) + a(t): E[e²] = σa²/(1 − 0.81), σ²_mv(d=3) = σa² (1 + 0.81 + 0.6561).
        let a = noise(40_000, 2);
        let mut e = vec![0.0; a.len()];
        for t in 1..a.len() {
            e[t] = 0.9 * e[t - 1] + a[t];
        }
        let got = harris(&e, 3, 8).expect("fit");
        let expected = (1.0 + 0.81 + 0.6561) * (1.0 - 0.81);
        assert!((got.harris - expected).abs() < 0.03, "η {} vs {expected}", got.harris);
        assert!((got.mv_sigma - (1.0f64 + 0.81 + 0.6561).sqrt()).abs() < 0.05, "σ_mv {}", got.mv_sigma);
    }

    #[test]
    fn a_minimum_variance_loop_scores_one_and_a_sluggish_one_does_not() {
        // Under MV control with d = 3 the error is an MA(2) in the innovations.
        let a = noise(20_000, 3);
        let mv: Vec<f64> = (2..a.len()).map(|t| a[t] + 0.8 * a[t - 1] + 0.5 * a[t - 2]).collect();
        assert!(harris(&mv, 3, 12).expect("fit").harris > 0.95);
        // The same disturbance left to an error that keeps ringing is far from the bound.
        let slow: Vec<f64> = (10..a.len()).map(|t| (0..10).map(|k| 0.9f64.powi(k) * a[t - k as usize]).sum()).collect();
        assert!(harris(&slow, 3, 16).expect("fit").harris < 0.7);
    }

    #[test]
    fn an_offset_counts_against_the_loop() {
        let e: Vec<f64> = noise(5_000, 4).iter().map(|v| v + 2.0).collect();
        let a = harris(&e, 2, 4).expect("fit");
        assert!(a.harris < 0.3, "η {}", a.harris);
    }

    #[test]
    fn a_pure_offset_or_a_predictable_signal_is_far_from_the_bound() {
        // A constant offset is all removable: η = 0.
        let a = harris(&[0.5; 100], 3, 4).expect("constant");
        assert_eq!(a.harris, 0.0);
        assert!((a.rms - 0.5).abs() < 1e-12 && (a.mean - 0.5).abs() < 1e-12);
        // Two sinusoids follow an exact AR(4) recurrence: an AR(10) fit is rank-deficient, yet
        // it must find that the signal is predictable, not call it unimprovable.
        let e: Vec<f64> = (0..400).map(|k| (k as f64 * 0.37).sin() + 0.5 * (k as f64 * 1.71).cos()).collect();
        for order in [4, 5, 10, 24] {
            let a = harris(&e, 3, order).expect("fit");
            assert!(a.harris < 0.01, "AR({order}): η {}", a.harris);
            // At any amplitude: the fit does not depend on the units.
            for scale in [1e-3, 1e-4, 1e3] {
                let small: Vec<f64> = e.iter().map(|v| v * scale).collect();
                let b = harris(&small, 3, order).unwrap_or_else(|err| panic!("AR({order}) × {scale}: {err}"));
                assert!((b.harris - a.harris).abs() < 1e-6, "AR({order}) × {scale}: η {} vs {}", b.harris, a.harris);
            }
        }
        // All zeros: nothing to gain.
        assert_eq!(harris(&[0.0; 50], 2, 3).expect("zeros").harris, 1.0);
    }

    proptest::proptest! {
        #[test]
        fn the_index_is_a_fraction_and_scale_free(
            e in proptest::collection::vec(-50.0f64..50.0, 60..400),
            delay in 1usize..12,
            order in 1usize..10,
            scale in 0.01f64..100.0,
        ) {
            let a = harris(&e, delay, order).expect("fit");
            proptest::prop_assert!((0.0..=1.0).contains(&a.harris));
            proptest::prop_assert!(a.mv_sigma <= a.rms * (1.0 + 1e-12));
            let scaled: Vec<f64> = e.iter().map(|v| v * scale).collect();
            let b = harris(&scaled, delay, order).expect("fit");
            proptest::prop_assert!((a.harris - b.harris).abs() < 1e-6, "{} vs {}", a.harris, b.harris);
            proptest::prop_assert!((b.rms - scale * a.rms).abs() <= 1e-9 * b.rms.max(1.0));
        }
    }

    #[test]
    fn bad_arguments_name_the_field() {
        let e = noise(100, 5);
        assert_eq!(harris(&e, 3, 0).unwrap_err().field(), Some("order"));
        assert_eq!(harris(&e, 3, MAX_AR_ORDER + 1).unwrap_err().field(), Some("order"));
        assert_eq!(harris(&e, 0, 4).unwrap_err().field(), Some("delay"));
        assert_eq!(harris(&e[..19], 3, 4).unwrap_err().field(), Some("error"));
        let mut bad = e.clone();
        bad[7] = f64::NAN;
        assert_eq!(harris(&bad, 3, 4).unwrap_err().field(), Some("error"));
    }
}
