//! Identification and model checking on a logged series (the historian's, or a CSV file), as
//! the online identifier would have seen it.
//!
//! A series is one [`Sample`] per loop sample in normalised units: the measurement `y(t)`
//! (`None` when it was bad) and the input applied during the sample before, `u(t−1)` (the
//! read-back the online loop records, [`Identifier::update`]). With the conventions of
//! [`crate::control`] the model predicts
//!
//! ```text
//! Δy(t) = −a1 Δy(t−1) − … − a_na Δy(t−na) + b0 Δu(t−d) + … + b_{nb−1} Δu(t−d−nb+1)
//! ```
//!
//! where `Δu(t−d−k) = u_applied(t−d−k+1) − u_applied(t−d−k)`.

use super::model::MAX_NA;
use super::rls::{Fortescue, Identifier, ModelChecks, RlsConfig};
use super::{Carima, ControlError};
use serde::Serialize;

/// One loop sample of a logged series (normalised units).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sample {
    /// Measurement `y(t)`; `None` when bad or missing.
    pub y: Option<f64>,
    /// Input applied during the sample before, `u(t−1)`.
    pub u_applied: f64,
}

/// A series from two logs of `(t_ms, value)` in normalised units, one sample per logged finite
/// input (in time order): the input, and the measurement logged at the same time or `None`.
/// Where consecutive inputs are more than `period_ms + slack_ms` apart (the server was stopped,
/// ticks were skipped, an input was not finite) a break is put in: a sample with neither
/// (`u_applied` NaN), so that no prediction and no identifier update spans the gap. So a
/// non-finite `u_applied` is always a break, and the samples that are not breaks are the finite
/// inputs in order (the `k`-th is `u.iter().filter(finite)`'s `k`-th).
///
/// The slack is half the period a gap is counted in: a loop's own period for the inner loop,
/// the inner period for the outer one, whose sample is late by whole inner samples when ticks
/// were skipped (one skipped inner tick stretches an outer interval from 120 s to 135 s).
pub fn from_log(y: &[(i64, f64)], u: &[(i64, f64)], period_ms: f64, slack_ms: f64) -> Vec<Sample> {
    let mut out = Vec::with_capacity(u.len());
    let mut j = 0;
    let mut last_t: Option<i64> = None;
    for &(t, u_applied) in u.iter().filter(|p| p.1.is_finite()) {
        if last_t.is_some_and(|lt| (t - lt) as f64 > period_ms + slack_ms) {
            out.push(Sample { y: None, u_applied: f64::NAN });
        }
        while j < y.len() && y[j].0 < t {
            j += 1;
        }
        let y_t = y.get(j).filter(|p| p.0 == t).map(|p| p.1);
        out.push(Sample { y: y_t, u_applied });
        last_t = Some(t);
    }
    out
}

/// What [`identify`] found.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Identified {
    /// `[1, a1 …]`.
    pub a: Vec<f64>,
    /// `[b0 …]`.
    pub b: Vec<f64>,
    /// Dead time (samples).
    pub delay: usize,
    /// Steady-state gain (`None` when not finite).
    pub gain: Option<f64>,
    /// The estimate passes the checks (an online identifier would hand it to the controller).
    pub passed_checks: bool,
    /// Why not, when it does not.
    pub rejection: Option<String>,
    /// Forgetting factor of the last update.
    pub forgetting_factor: f64,
    /// Parameter updates made.
    pub updates: u64,
    /// Samples read (breaks not counted).
    pub samples: usize,
}

/// Runs a fresh identifier (estimate zero, covariance `p0·I`) through the series. Samples with
/// a bad measurement are skipped as online (and restart the warm-up). `checks` judges the
/// final estimate only.
pub fn identify(cfg: RlsConfig, checks: ModelChecks, series: &[Sample]) -> Result<Identified, ControlError> {
    let zeros = vec![0.0; cfg.n_params()];
    let mut ident = Identifier::from_theta(cfg, checks, Fortescue { sigma0: cfg.sigma0 }, &zeros)?;
    let mut beta = 1.0;
    for s in series {
        let r = ident.update(s.y, s.u_applied, None);
        if r.updated {
            beta = r.beta;
        }
    }
    let theta = ident.theta();
    let (a_tail, b) = theta.split_at(cfg.na);
    let check = checks.check(a_tail, b);
    let mut a = vec![1.0];
    a.extend_from_slice(a_tail);
    let a1: f64 = a.iter().sum();
    Ok(Identified {
        gain: Some(b.iter().sum::<f64>() / a1).filter(|g| g.is_finite()),
        a,
        b: b.to_vec(),
        delay: cfg.delay,
        passed_checks: check.is_ok(),
        rejection: check.err().map(|r| r.to_string()),
        forgetting_factor: beta,
        updates: ident.updates(),
        samples: series.iter().filter(|s| s.u_applied.is_finite()).count(),
    })
}

/// Fewest measured samples [`holdout`] fits on; it checks on at least half as many (so a
/// series needs 60).
pub const HOLDOUT_MIN_FIT: usize = 40;

/// A model identified on the start of a series and checked on the rest, which it was not
/// fitted to: what a model from the whole series cannot show (scored on its own data, it is
/// flattered against any other).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Holdout {
    /// Index of the first held-out sample: the fit reads `series[..split]`, the check
    /// `series[split..]`.
    pub split: usize,
    /// What [`identify`] found on `series[..split]`.
    pub identified: Identified,
    /// Its prediction on `series[split..]` (`None` when none could be checked).
    pub prediction: Option<Prediction>,
}

/// Where the held-out part begins: the last third of the measured samples (`measured / 3`,
/// rounded down) are held out. `None` when the fit would have fewer than [`HOLDOUT_MIN_FIT`]
/// measured samples or the check fewer than half that.
pub fn holdout_split(series: &[Sample]) -> Option<usize> {
    let measured = series.iter().filter(|s| s.y.is_some()).count();
    let fit = measured - measured / 3;
    if fit < HOLDOUT_MIN_FIT || measured - fit < HOLDOUT_MIN_FIT.div_ceil(2) {
        return None;
    }
    let mut seen = 0;
    series.iter().position(|s| {
        seen += usize::from(s.y.is_some());
        seen > fit
    })
}

/// Identifies on the series up to [`holdout_split`] and checks the model `horizon` samples
/// ahead on the rest. `Ok(None)` when the series is too short to split.
pub fn holdout(
    cfg: RlsConfig,
    checks: ModelChecks,
    series: &[Sample],
    horizon: usize,
) -> Result<Option<Holdout>, ControlError> {
    let Some(split) = holdout_split(series) else { return Ok(None) };
    let identified = identify(cfg, checks, &series[..split])?;
    let prediction = Carima::new(&identified.a, &identified.b, identified.delay)
        .ok()
        .and_then(|m| predict(&m, &series[split..], horizon));
    Ok(Some(Holdout { split, identified, prediction }))
}

/// How well a model predicts a series `h` samples ahead.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Prediction {
    /// Samples ahead.
    pub horizon: usize,
    /// Predictions checked (every `t` with the model's whole history and `y(t+h)` measured).
    pub count: usize,
    /// RMS of `y(t+h) − ŷ(t+h|t)` (normalised units: percent of the nominal point).
    pub rms: f64,
    /// RMS of `y(t+h) − y(t)`: the error of assuming nothing changes, for comparison. A model
    /// worth having predicts better than this.
    pub hold_rms: f64,
}

/// Checks `model` on the series: from each `t` with its past measured, predicts `y(t+h)` with
/// the inputs that were applied (as the GPC's free response plus forced response would with
/// known moves). No prediction spans a break. `None` when no prediction could be checked.
///
/// ```text
/// ŷ(t+j|t) = ŷ(t+j−1|t) + Δŷ(t+j|t),   Δŷ from the difference equation with Δy(t+i) → Δŷ(t+i|t)
/// ```
pub fn predict(model: &Carima, series: &[Sample], horizon: usize) -> Option<Prediction> {
    if horizon == 0 {
        return None;
    }
    let (a, b, d) = (model.a(), model.b(), model.delay());
    let na = a.len() - 1;
    let nb = b.len();
    // Δu(k) = u(k) − u(k−1) with u(k) = u_applied(k+1).
    // Not finite across a break (see [`from_log`]).
    let du = |k: isize| -> Option<f64> {
        let i = usize::try_from(k + 1).ok()?;
        let j = usize::try_from(k).ok()?;
        Some(series.get(i)?.u_applied - series.get(j)?.u_applied).filter(|x| x.is_finite())
    };
    let y = |k: usize| series.get(k).and_then(|s| s.y);
    // breaks[k]: breaks among the first k samples, so a window [lo, hi] holds none when
    // breaks[hi + 1] == breaks[lo].
    let mut breaks = Vec::with_capacity(series.len() + 1);
    breaks.push(0usize);
    for s in series {
        breaks.push(breaks[breaks.len() - 1] + usize::from(!s.u_applied.is_finite()));
    }
    let (mut sq, mut sq_hold, mut count) = (0.0, 0.0, 0usize);
    let mut dy_hat = vec![0.0; horizon];
    'start: for t in na..series.len().saturating_sub(horizon) {
        // The measured past the prediction starts from.
        let (Some(y_t), Some(y_h)) = (y(t), y(t + horizon)) else { continue };
        let lo = t.saturating_sub(na.max(d + nb));
        if breaks[t + horizon + 1] != breaks[lo] {
            continue;
        }
        let mut dy_past = [0.0; MAX_NA];
        for (i, slot) in dy_past.iter_mut().enumerate().take(na) {
            match (y(t - i), t.checked_sub(i + 1).and_then(y)) {
                (Some(y1), Some(y0)) => *slot = y1 - y0,
                _ => continue 'start,
            }
        }
        let mut y_hat = y_t;
        for j in 1..=horizon {
            let mut v = 0.0;
            for i in 1..=na {
                // Δy(t+j−i): predicted when after t, measured otherwise.
                let back = j as isize - i as isize;
                v -= a[i] * if back > 0 { dy_hat[(back - 1) as usize] } else { dy_past[(-back) as usize] };
            }
            for (k, bk) in b.iter().enumerate().take(nb) {
                let Some(x) = du((t + j) as isize - d as isize - k as isize) else { continue 'start };
                v += bk * x;
            }
            dy_hat[j - 1] = v;
            y_hat += v;
        }
        if !y_hat.is_finite() {
            continue;
        }
        sq += (y_h - y_hat).powi(2);
        sq_hold += (y_h - y_t).powi(2);
        count += 1;
    }
    (count > 0).then(|| Prediction {
        horizon,
        count,
        rms: (sq / count as f64).sqrt(),
        hold_rms: (sq_hold / count as f64).sqrt(),
    })
}
