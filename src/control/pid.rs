//! PI baseline in velocity form, tuned by Skogestad's SIMC rules from a model, so that the
//! comparison with CGPC starts from the same identified models.
//!
//! ```text
//! Δu(t) = Kc [ (e(t) − e(t−1)) + (T / τI) e(t) ],   e = w − y,   u(t) = u_applied(t−1) + Δu(t)
//! ```
//!
//! Because the increment is added to the *applied* input read back from the line and then
//! limited, the integrator cannot wind up (velocity-form anti-windup).
//!
//! SIMC (Skogestad 2003) for a first-order-plus-dead-time model `k e^{−θs} / (τs + 1)`:
//! `Kc = τ / (k (τc + θ))`, `τI = min(τ, 4 (τc + θ))`, with `τc = θ` by default ("tight" tuning).

use super::ControlError;
use super::gpc::{Constraints, LinearLaw, MoveBlock};
use super::model::Carima;
use serde::{Deserialize, Serialize};

/// PI settings in the loop's normalised units.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PiTuning {
    /// Proportional gain `Kc` (sign included: negative for a negative-gain process).
    pub kc: f64,
    /// Integral time `τI` in seconds.
    pub ti_s: f64,
}

impl PiTuning {
    /// The law in the RST form of [`Gpc::linear_law`](super::Gpc::linear_law), sampled every
    /// `period_s`: `Δu = −Kc (1 + T/τI) y(t) + Kc y(t−1) + …`, so `R = [1]` and
    /// `S = [Kc (1 + T/τI), −Kc]`.
    pub fn linear_law(&self, period_s: f64) -> LinearLaw {
        LinearLaw { r: vec![1.0], s: vec![self.kc * (1.0 + period_s / self.ti_s), -self.kc] }
    }

    /// Checks the fields.
    pub fn validate(&self) -> Result<(), ControlError> {
        if !self.kc.is_finite() || self.kc == 0.0 {
            return Err(ControlError::invalid("kc", "must be finite and non-zero"));
        }
        if !self.ti_s.is_finite() || self.ti_s <= 0.0 {
            return Err(ControlError::invalid("ti_s", "must be finite and > 0"));
        }
        Ok(())
    }
}

/// First-order-plus-dead-time approximation of a model.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Fopdt {
    /// Steady-state gain `k`.
    pub gain: f64,
    /// Time constant `τ` (s).
    pub tau_s: f64,
    /// Dead time `θ` (s).
    pub theta_s: f64,
}

/// The share of `B(1)` below which a leading B coefficient is taken as zero: dead time the model
/// carries in B.
pub const DEAD_SHARE: f64 = 0.05;

/// Fits a FOPDT to `model` sampled every `period_s`: `k = B(1)/A(1)`; `τ = t63 − θp` (at least
/// `T/2`), where `t63` is when the step response first reaches 63.2 % of `k`, and `θp` the
/// plant's own dead time; `θ = θp + T/2`, that dead time plus half a sample for the zero-order
/// hold (SIMC's rule for a sampled loop). `θp = (d − 1 + n) T`: the model's delay less the
/// sample every sampled plant has, and the `n` leading B coefficients below [`DEAD_SHARE`] of
/// `B(1)` (at least one coefficient is kept). An identifier whose fixed delay is shorter than the
/// plant's learns the rest as `b0 ≈ 0`; counted as lag, that delay would make the PI several
/// times too aggressive. A first-order model `y(k) = a y(k−1) + b u(k−d)`, however slow, gives
/// back its own `τ = −T / ln a` and `θp = (d − 1) T`, and `b = [0, 0, b]` with delay `d − 2`
/// the same fit.
pub fn fopdt(model: &Carima, period_s: f64) -> Result<Fopdt, ControlError> {
    if !period_s.is_finite() || period_s <= 0.0 {
        return Err(ControlError::invalid("period_s", "must be finite and > 0"));
    }
    let gain = model.steady_state_gain().filter(|g| g.is_finite() && *g != 0.0).ok_or_else(|| {
        ControlError::invalid("model", "SIMC needs a model with a finite, non-zero steady-state gain")
    })?;
    if !model.is_stable(1.0) {
        return Err(ControlError::invalid("model", "SIMC needs a stable model"));
    }
    const N: usize = 4000;
    let mut g = vec![0.0; N];
    model.step_response(&mut g);
    let target = 0.632 * gain.abs();
    let mut t63 = None;
    let mut prev = 0.0_f64;
    for (k, gk) in g.iter().enumerate() {
        let v = gk * gain.signum();
        if v >= target {
            let frac = if v > prev { (target - prev) / (v - prev) } else { 1.0 };
            t63 = Some((k as f64 + frac) * period_s);
            break;
        }
        prev = v;
    }
    let t63 = t63.ok_or_else(|| ControlError::invalid("model", "step response too slow to fit"))?;
    let b = model.b();
    let b_sum: f64 = b.iter().sum();
    let zeros = b.iter().take(b.len().saturating_sub(1)).take_while(|bi| bi.abs() < DEAD_SHARE * b_sum.abs()).count();
    let plant_delay_s = (model.delay() as f64 - 1.0 + zeros as f64) * period_s;
    // The half sample of the hold is dead time the loop sees, not a part of the plant's lag.
    let theta_s = plant_delay_s + 0.5 * period_s;
    let tau_s = (t63 - plant_delay_s).max(0.5 * period_s);
    Ok(Fopdt { gain, tau_s, theta_s })
}

/// SIMC PI rules; `tau_c_s = None` uses `τc = θ`.
pub fn simc(f: &Fopdt, tau_c_s: Option<f64>) -> Result<PiTuning, ControlError> {
    let tau_c = tau_c_s.unwrap_or(f.theta_s);
    if !tau_c.is_finite() || tau_c < 0.0 || tau_c + f.theta_s <= 0.0 {
        return Err(ControlError::invalid("tau_c_s", "must be finite, ≥ 0 and τc + θ > 0"));
    }
    let kc = f.tau_s / (f.gain * (tau_c + f.theta_s));
    let ti_s = f.tau_s.min(4.0 * (tau_c + f.theta_s));
    let t = PiTuning { kc, ti_s };
    t.validate()?;
    Ok(t)
}

/// What one PI step computed.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PiReport {
    /// `u(t)` to apply.
    pub u: f64,
    /// `Δu(t)` after limiting.
    pub du: f64,
    /// Proportional part of the unlimited increment.
    pub p_term: f64,
    /// Integral part of the unlimited increment.
    pub i_term: f64,
    /// The increment was cut by a rate, amplitude or direction limit.
    pub limited: bool,
}

/// Velocity-form PI controller.
#[derive(Debug, Clone)]
pub struct Pi {
    tuning: PiTuning,
    period_s: f64,
    constraints: Constraints,
    e_prev: Option<f64>,
}

impl Pi {
    /// A PI for a loop sampled every `period_s`.
    pub fn new(tuning: PiTuning, period_s: f64, constraints: Constraints) -> Result<Self, ControlError> {
        tuning.validate()?;
        constraints.validate()?;
        if !period_s.is_finite() || period_s <= 0.0 {
            return Err(ControlError::invalid("period_s", "must be finite and > 0"));
        }
        Ok(Self { tuning, period_s, constraints, e_prev: None })
    }

    /// Tuning in use.
    pub fn tuning(&self) -> &PiTuning {
        &self.tuning
    }
    /// Constraints in use.
    pub fn constraints(&self) -> &Constraints {
        &self.constraints
    }
    /// Replaces the tuning (validated).
    pub fn set_tuning(&mut self, t: PiTuning) -> Result<(), ControlError> {
        t.validate()?;
        self.tuning = t;
        Ok(())
    }
    /// Replaces the constraints (validated).
    pub fn set_constraints(&mut self, c: Constraints) -> Result<(), ControlError> {
        c.validate()?;
        self.constraints = c;
        Ok(())
    }
    /// Bumpless start: the next step has no proportional kick.
    pub fn reset(&mut self) {
        self.e_prev = None;
    }

    /// One step from the measurement `y`, setpoint `w` and applied input `u(t−1)`.
    pub fn step(&mut self, y: f64, w: f64, u_applied: f64, block: MoveBlock) -> PiReport {
        let e = w - y;
        let e_prev = self.e_prev.unwrap_or(e);
        self.e_prev = Some(e);
        let p_term = self.tuning.kc * (e - e_prev);
        let i_term = self.tuning.kc * self.period_s / self.tuning.ti_s * e;
        let raw = p_term + i_term;
        if !raw.is_finite() {
            // (A caller's measurement beyond what the arithmetic holds: no move, not a NaN one.)
            self.e_prev = None;
            return PiReport { u: u_applied, du: 0.0, p_term, i_term, limited: true };
        }
        let c = self.constraints;
        let dlo = if block.decrease { 0.0 } else { -c.du_max };
        let dhi = if block.increase { 0.0 } else { c.du_max };
        // Amplitude first, then rate and direction: an input outside the range (limits changed)
        // returns at the rate limit rather than in one jump.
        let target = (u_applied + raw).clamp(c.u_min, c.u_max);
        let du = (target - u_applied).clamp(dlo, dhi);
        let u = u_applied + du;
        PiReport { u, du, p_term, i_term, limited: (du - raw).abs() > 1e-12 }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    #[test]
    fn fopdt_of_a_sampled_first_order_lag() {
        // y(t) = 0.8 y(t−1) + 0.2·2 u(t−3): k = 2, τ = −T / ln 0.8, pure delay 2 T.
        let m = Carima::new(&[1.0, -0.8], &[0.4], 3).expect("model");
        let f = fopdt(&m, 15.0).expect("fit");
        assert_relative_eq!(f.gain, 2.0, epsilon = 1e-12);
        assert_relative_eq!(f.theta_s, 37.5, epsilon = 1e-12);
        // The lag's own τ = −T / ln 0.8 = 67.2 s, found after the 30 s pure delay (the hold's
        // half sample is dead time, not lag): t63 interpolated between samples 4 and 5 of the
        // lag (67.6 s), so within half a second.
        let tau_cont = -15.0 / 0.8_f64.ln();
        assert!((f.tau_s - tau_cont).abs() < 0.5, "τ = {} vs {tau_cont}", f.tau_s);
        let t = simc(&f, None).expect("simc");
        assert_relative_eq!(t.kc, f.tau_s / (2.0 * 2.0 * f.theta_s), epsilon = 1e-12);
        assert_relative_eq!(t.ti_s, f.tau_s.min(8.0 * f.theta_s), epsilon = 1e-12);
    }

    /// The same plant with its dead time in leading zero (or near-zero) B coefficients instead
    /// of in the delay gets the same fit, not a dead time taken for lag and a PI several times
    /// too aggressive.
    #[test]
    fn dead_time_carried_in_b_is_dead_time() {
        let in_delay = fopdt(&Carima::new(&[1.0, -0.8], &[0.4], 3).expect("model"), 15.0).expect("fit");
        let in_b = fopdt(&Carima::new(&[1.0, -0.8], &[0.0, 0.0, 0.4], 1).expect("model"), 15.0).expect("fit");
        assert_relative_eq!(in_b.gain, in_delay.gain, epsilon = 1e-12);
        assert_relative_eq!(in_b.theta_s, in_delay.theta_s, epsilon = 1e-12);
        assert_relative_eq!(in_b.tau_s, in_delay.tau_s, epsilon = 1e-9);
        let (a, b) = (simc(&in_delay, None).expect("simc"), simc(&in_b, None).expect("simc"));
        assert_relative_eq!(a.kc, b.kc, epsilon = 1e-9);
        // Near zero: b0 1 % of B(1) is a sample of dead time too, and b1 is not.
        let near = fopdt(&Carima::new(&[1.0, -0.8], &[0.004, 0.396], 2).expect("model"), 15.0).expect("fit");
        assert_relative_eq!(near.theta_s, 37.5, epsilon = 1e-12);
        let first = fopdt(&Carima::new(&[1.0, -0.8], &[0.4], 1).expect("model"), 15.0).expect("fit");
        assert_relative_eq!(first.theta_s, 7.5, epsilon = 1e-12);
        // A slow lag's first sample is a small share of its gain, but no dead time: its own τ.
        let slow = fopdt(&Carima::new(&[1.0, -0.98], &[0.02], 1).expect("model"), 15.0).expect("fit");
        assert_relative_eq!(slow.theta_s, 7.5, epsilon = 1e-12);
        assert!((slow.tau_s + 15.0 / 0.98_f64.ln()).abs() < 8.0, "τ = {}", slow.tau_s);
    }

    #[test]
    fn velocity_form_does_not_wind_up() {
        let c = Constraints { u_min: 0.0, u_max: 1.0, du_max: 10.0 };
        let mut pi = Pi::new(PiTuning { kc: 1.0, ti_s: 1.0 }, 1.0, c).expect("pi");
        let mut u = 0.0;
        // Large persistent error: output saturates at 1.
        for _ in 0..50 {
            u = pi.step(0.0, 5.0, u, MoveBlock::default()).u;
        }
        assert_eq!(u, 1.0);
        // Error reverses: the output leaves the limit at once (no stored windup).
        let r = pi.step(6.0, 5.0, u, MoveBlock::default());
        assert!(r.u < 1.0, "{r:?}");
    }

    #[test]
    fn rejects_bad_tuning() {
        assert_eq!(PiTuning { kc: 0.0, ti_s: 1.0 }.validate().unwrap_err().field(), Some("kc"));
        assert_eq!(PiTuning { kc: 1.0, ti_s: -1.0 }.validate().unwrap_err().field(), Some("ti_s"));
    }
}
