//! Recursive least squares with a variable forgetting factor (VFF-RLS), identifying a CARIMA
//! model on the incremental regression
//!
//! ```text
//! Δy(t) = φ(t)ᵀ θ + e(t),   θ = [a1 … a_na, b0 … b_{nb−1}]ᵀ,
//! φ(t)  = [−Δy(t−1) … −Δy(t−na), Δu(t−d) … Δu(t−d−nb+1)]ᵀ
//! ```
//!
//! with the update (`ε = Δy − φᵀθ` the a-priori error, `s = φᵀPφ`)
//!
//! ```text
//! β = clamp(law(ε, s), β_min, 1),   k = Pφ / (β + s),   θ ← θ + k ε,   P ← (P − k φᵀP) / β
//! ```
//!
//! The default law is Fortescue, Kershenbaum & Ydstie's constant-information rule
//! `β = 1 − ε² / (Σ0 (1 + s))` ([`Fortescue`]); any [`ForgettingLaw`] can be swapped in.
//! Safeguards: `P` is symmetrised each update and its trace bounded (a diagonal element over
//! `trace_max / (na + nb)` is brought to it by `P ← D P D`, so the forgetting of the
//! coordinates the data excite is kept); updates are skipped when the data carry no information (`‖φ‖∞` below
//! `excitation_min`), when `|ε| ≤ dead_zone`, when the caller inhibits them (loop in MAN, output
//! saturated, bad measurement) and until the regressor is filled with valid data; a non-finite
//! result restores the previous `θ` and resets `P ← P0`.
//!
//! A new estimate is handed on only if it passes [`ModelChecks`]: finite, `A` stable, and a
//! steady-state gain of the expected sign inside the configured range. Otherwise the last good
//! model is kept and the rejection reported.

use super::ControlError;
use super::model::{Carima, MAX_DELAY, MAX_NA, MAX_NB, is_stable};
use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};
use std::fmt;

/// A forgetting-factor law: the raw factor from the a-priori error `ε` and `s = φᵀPφ`.
/// The identifier clamps the result to `[β_min, 1]`.
pub trait ForgettingLaw: fmt::Debug + Send + Sync {
    /// Raw forgetting factor for this update.
    fn factor(&self, error: f64, phi_p_phi: f64) -> f64;
}

/// Fortescue–Kershenbaum–Ydstie constant-information law `β = 1 − ε² / (Σ0 (1 + φᵀPφ))`.
/// `Σ0 = σ² N0`: expected noise variance times the asymptotic memory length in samples.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Fortescue {
    /// Information bound `Σ0 > 0`.
    pub sigma0: f64,
}

impl ForgettingLaw for Fortescue {
    fn factor(&self, error: f64, phi_p_phi: f64) -> f64 {
        1.0 - error * error / (self.sigma0 * (1.0 + phi_p_phi))
    }
}

/// A constant forgetting factor (classic exponential forgetting).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ConstantForgetting(pub f64);

impl ForgettingLaw for ConstantForgetting {
    fn factor(&self, _error: f64, _phi_p_phi: f64) -> f64 {
        self.0
    }
}

/// Expected sign of the steady-state gain.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GainSign {
    /// Output falls when input rises (thickness vs. cast-drum speed).
    Negative,
    /// Output rises with input (thin film vs. thick-sheet setpoint).
    Positive,
    /// Either sign (offline identification of an unknown process).
    Any,
}

/// Acceptance checks for an identified model.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelChecks {
    /// Expected gain sign.
    pub gain_sign: GainSign,
    /// Smallest accepted `|gain|` (normalised units).
    pub gain_min_abs: f64,
    /// Largest accepted `|gain|`.
    pub gain_max_abs: f64,
    /// All poles of `A` must lie inside this radius (< 1 leaves a stability margin).
    pub pole_radius_max: f64,
    /// Largest accepted step-response value of the wrong sign, as a fraction of `|gain|`
    /// (checked over the first [`INVERSE_RESPONSE_SAMPLES`] samples; not with [`GainSign::Any`]).
    /// Thickness answers speed without inverse response, so an estimate whose early response
    /// points the wrong way (RLS catching a disturbance step) would drive a short-horizon
    /// controller the wrong way.
    #[serde(default = "default_inverse_response_max")]
    pub inverse_response_max: f64,
}

/// Samples of the step response [`ModelChecks::inverse_response_max`] looks at.
pub const INVERSE_RESPONSE_SAMPLES: usize = 32;

fn default_inverse_response_max() -> f64 {
    0.1
}

impl ModelChecks {
    /// Checks the fields.
    pub fn validate(&self) -> Result<(), ControlError> {
        if !(self.gain_min_abs >= 0.0) || !self.gain_min_abs.is_finite() {
            return Err(ControlError::invalid("gain_min_abs", "must be finite and ≥ 0"));
        }
        if !(self.gain_max_abs > self.gain_min_abs) {
            return Err(ControlError::invalid("gain_max_abs", "must be greater than gain_min_abs"));
        }
        if !(self.pole_radius_max > 0.0 && self.pole_radius_max <= 1.0) {
            return Err(ControlError::invalid("pole_radius_max", "must be in (0, 1]"));
        }
        if !(self.inverse_response_max >= 0.0) || self.inverse_response_max.is_nan() {
            return Err(ControlError::invalid("inverse_response_max", "must be ≥ 0"));
        }
        Ok(())
    }

    /// Checks `A = [1, a_tail…]`, `B = b`; returns the steady-state gain when accepted.
    pub fn check(&self, a_tail: &[f64], b: &[f64]) -> Result<f64, Rejection> {
        if a_tail.len() > MAX_NA || a_tail.iter().chain(b).any(|v| !v.is_finite()) {
            return Err(Rejection::NonFinite);
        }
        let mut a = [0.0_f64; MAX_NA + 1];
        a[0] = 1.0;
        a[1..=a_tail.len()].copy_from_slice(a_tail);
        if !is_stable(&a[..=a_tail.len()], self.pole_radius_max) {
            return Err(Rejection::Unstable);
        }
        let a1: f64 = a[..=a_tail.len()].iter().sum();
        let gain = b.iter().sum::<f64>() / a1;
        if !gain.is_finite() {
            return Err(Rejection::NonFinite);
        }
        let sign_ok = match self.gain_sign {
            GainSign::Negative => gain < 0.0,
            GainSign::Positive => gain > 0.0,
            GainSign::Any => gain != 0.0,
        };
        if !sign_ok {
            return Err(Rejection::GainSign { gain });
        }
        if gain.abs() < self.gain_min_abs || gain.abs() > self.gain_max_abs {
            return Err(Rejection::GainRange { gain });
        }
        let sign = match self.gain_sign {
            GainSign::Negative => -1.0,
            GainSign::Positive => 1.0,
            GainSign::Any => return Ok(gain),
        };
        // Unit-step response of B/A (delay omitted: it only shifts the response).
        let na = a_tail.len();
        let mut y = [0.0_f64; INVERSE_RESPONSE_SAMPLES];
        let mut b_sum = 0.0;
        for k in 0..INVERSE_RESPONSE_SAMPLES {
            b_sum += b.get(k).copied().unwrap_or(0.0);
            let mut v = b_sum;
            for i in 1..=na.min(k) {
                v -= a[i] * y[k - i];
            }
            y[k] = v;
            if sign * v < -self.inverse_response_max * gain.abs() {
                return Err(Rejection::InverseResponse { sample: k, value: v });
            }
        }
        Ok(gain)
    }
}

/// Why an identified model was not handed to the controller.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, thiserror::Error)]
#[serde(tag = "reason", rename_all = "snake_case")]
pub enum Rejection {
    /// A coefficient is NaN or infinite.
    #[error("estimate is not finite")]
    NonFinite,
    /// `A` has a pole outside the accepted radius.
    #[error("A has a pole outside the stability margin")]
    Unstable,
    /// The step response points the wrong way early on.
    #[error("step response {value:.4} at sample {sample} has the wrong sign (inverse response)")]
    InverseResponse {
        /// Sample after the delay.
        sample: usize,
        /// Response value.
        value: f64,
    },
    /// The steady-state gain has the wrong sign.
    #[error("steady-state gain {gain:.4} has the wrong sign")]
    GainSign {
        /// The estimate's gain.
        gain: f64,
    },
    /// The steady-state gain is outside the configured range.
    #[error("steady-state gain {gain:.4} is outside the accepted range")]
    GainRange {
        /// The estimate's gain.
        gain: f64,
    },
}

/// Identifier settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RlsConfig {
    /// Order of A.
    pub na: usize,
    /// Number of B coefficients.
    pub nb: usize,
    /// Dead time in samples (≥ 1).
    pub delay: usize,
    /// Lower bound of the forgetting factor, `0 < β_min ≤ 1` (paper: 0.8).
    pub beta_min: f64,
    /// Fortescue information bound `Σ0 > 0` (normalised units squared × samples).
    pub sigma0: f64,
    /// Initial / reset covariance `P0 = p0 · I`.
    pub p0: f64,
    /// Bound on `trace(P)`.
    pub trace_max: f64,
    /// Skip updates while `‖φ‖∞` is below this (no excitation).
    pub excitation_min: f64,
    /// Skip updates while `|ε|` is at most this (dead zone against noise drift).
    pub dead_zone: f64,
}

impl RlsConfig {
    /// Number of parameters `na + nb`.
    pub fn n_params(&self) -> usize {
        self.na + self.nb
    }

    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<(), ControlError> {
        if self.na > MAX_NA {
            return Err(ControlError::invalid("na", format!("must be at most {MAX_NA}")));
        }
        if self.nb < 1 || self.nb > MAX_NB {
            return Err(ControlError::invalid("nb", format!("must be in 1..={MAX_NB}")));
        }
        if self.delay < 1 || self.delay > MAX_DELAY {
            return Err(ControlError::invalid("delay", format!("must be in 1..={MAX_DELAY}")));
        }
        if !(self.beta_min > 0.0 && self.beta_min <= 1.0) {
            return Err(ControlError::invalid("beta_min", "must be in (0, 1]"));
        }
        if !(self.sigma0 > 0.0) || !self.sigma0.is_finite() {
            return Err(ControlError::invalid("sigma0", "must be finite and > 0"));
        }
        if !(self.p0 > 0.0) || !self.p0.is_finite() {
            return Err(ControlError::invalid("p0", "must be finite and > 0"));
        }
        if !(self.trace_max >= self.p0 * self.n_params() as f64) || !self.trace_max.is_finite() {
            return Err(ControlError::invalid("trace_max", "must be finite and ≥ p0 · (na + nb)"));
        }
        if !(self.excitation_min >= 0.0) || !self.excitation_min.is_finite() {
            return Err(ControlError::invalid("excitation_min", "must be finite and ≥ 0"));
        }
        if !(self.dead_zone >= 0.0) || !self.dead_zone.is_finite() {
            return Err(ControlError::invalid("dead_zone", "must be finite and ≥ 0"));
        }
        Ok(())
    }
}

/// Whether the estimator adapts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum IdentMode {
    /// Update on every informative sample.
    Run,
    /// Keep the estimate; the regressor still tracks the data.
    Freeze,
}

/// Why an update did not happen this sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SkipReason {
    /// Identification switched off (frozen).
    Frozen,
    /// The loop is in manual.
    Manual,
    /// The loop output is saturated.
    Saturated,
    /// The measurement is missing or bad.
    BadData,
    /// The sample follows a gap in the data (missed samples, a restart): the differences start
    /// again ([`Identifier::break_run`]).
    Gap,
    /// The regressor is not yet filled with valid data.
    WarmUp,
    /// No excitation in the regressor.
    NotExcited,
    /// Error inside the dead zone.
    DeadZone,
}

/// What one identifier sample did.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct RlsReport {
    /// Whether θ and P were updated.
    pub updated: bool,
    /// Why not, when not.
    pub skipped: Option<SkipReason>,
    /// A-priori prediction error ε (normalised units; 0 when not computed).
    pub error: f64,
    /// Forgetting factor used (1 when not updated).
    pub beta: f64,
    /// `trace(P)` after the sample.
    pub trace: f64,
    /// P was reset or rescaled by a safeguard this sample.
    pub covariance_guard: bool,
    /// A new estimate was accepted and should be handed to the controller.
    pub accepted: bool,
    /// The newest estimate was rejected, and why (the last good model is kept).
    pub rejection: Option<Rejection>,
}

/// VFF-RLS estimator with its regressor, safeguards and model checks.
#[derive(Debug, Clone)]
pub struct Identifier<L: ForgettingLaw = Fortescue> {
    cfg: RlsConfig,
    checks: ModelChecks,
    law: L,
    mode: IdentMode,
    theta: DVector<f64>,
    p: DMatrix<f64>,
    phi: DVector<f64>,
    pphi: DVector<f64>,
    saved_theta: DVector<f64>,
    /// `dy[i] = Δy(t−1−i)`.
    dy: [f64; MAX_NA],
    /// `du[i] = Δu(t−1−i)`.
    du: [f64; MAX_DELAY + MAX_NB],
    y_last: Option<f64>,
    u_last: Option<f64>,
    valid_run: usize,
    /// [`Identifier::break_run`] since the last sample.
    broken: bool,
    good_a: [f64; MAX_NA],
    good_b: [f64; MAX_NB],
    good_gain: Option<f64>,
    updates: u64,
    last_report: RlsReport,
}

impl Identifier<Fortescue> {
    /// An identifier with the Fortescue law (`Σ0` from the config), seeded with `initial`
    /// (whose orders and delay must match the config).
    pub fn new(cfg: RlsConfig, checks: ModelChecks, initial: &Carima) -> Result<Self, ControlError> {
        Self::with_law(cfg, checks, Fortescue { sigma0: cfg.sigma0 }, initial)
    }
}

impl<L: ForgettingLaw> Identifier<L> {
    /// An identifier with a custom forgetting law.
    pub fn with_law(cfg: RlsConfig, checks: ModelChecks, law: L, initial: &Carima) -> Result<Self, ControlError> {
        if initial.na() != cfg.na || initial.nb() != cfg.nb || initial.delay() != cfg.delay {
            return Err(ControlError::invalid("model", "initial model orders and delay must match na, nb and delay"));
        }
        let mut theta = Vec::with_capacity(cfg.n_params());
        theta.extend_from_slice(&initial.a()[1..]);
        theta.extend_from_slice(initial.b());
        let mut me = Self::from_theta(cfg, checks, law, &theta)?;
        me.good_gain = initial.steady_state_gain();
        Ok(me)
    }

    /// An identifier starting from the estimate `θ = [a1 …, b0 …]` (e.g. all zeros for offline
    /// identification of an unknown process). No model counts as accepted until one passes.
    pub fn from_theta(cfg: RlsConfig, checks: ModelChecks, law: L, theta0: &[f64]) -> Result<Self, ControlError> {
        cfg.validate()?;
        checks.validate()?;
        let n = cfg.n_params();
        if theta0.len() != n || theta0.iter().any(|v| !v.is_finite()) {
            return Err(ControlError::invalid("theta", "initial estimate must have na + nb finite values"));
        }
        let theta = DVector::from_column_slice(theta0);
        let mut good_a = [0.0; MAX_NA];
        good_a[..cfg.na].copy_from_slice(&theta0[..cfg.na]);
        let mut good_b = [0.0; MAX_NB];
        good_b[..cfg.nb].copy_from_slice(&theta0[cfg.na..]);
        Ok(Self {
            cfg,
            checks,
            law,
            mode: IdentMode::Run,
            saved_theta: theta.clone(),
            theta,
            p: DMatrix::identity(n, n) * cfg.p0,
            phi: DVector::zeros(n),
            pphi: DVector::zeros(n),
            dy: [0.0; MAX_NA],
            du: [0.0; MAX_DELAY + MAX_NB],
            y_last: None,
            u_last: None,
            valid_run: 0,
            broken: false,
            good_a,
            good_b,
            good_gain: None,
            updates: 0,
            last_report: RlsReport {
                updated: false,
                skipped: Some(SkipReason::WarmUp),
                error: 0.0,
                beta: 1.0,
                trace: cfg.p0 * n as f64,
                covariance_guard: false,
                accepted: false,
                rejection: None,
            },
        })
    }

    /// Settings in use.
    pub fn config(&self) -> &RlsConfig {
        &self.cfg
    }
    /// Acceptance checks in use.
    pub fn checks(&self) -> &ModelChecks {
        &self.checks
    }
    /// Run or freeze.
    pub fn mode(&self) -> IdentMode {
        self.mode
    }
    /// Sets run or freeze.
    pub fn set_mode(&mut self, mode: IdentMode) {
        self.mode = mode;
    }
    /// Changes `β_min` (validated; nothing changes on error).
    pub fn set_beta_min(&mut self, beta_min: f64) -> Result<(), ControlError> {
        let cfg = RlsConfig { beta_min, ..self.cfg };
        cfg.validate()?;
        self.cfg = cfg;
        Ok(())
    }
    /// Covariance reset `P ← P0` (the estimate is kept).
    pub fn reset_covariance(&mut self) {
        let n = self.cfg.n_params();
        self.p.fill(0.0);
        for i in 0..n {
            self.p[(i, i)] = self.cfg.p0;
        }
    }
    /// Current (unchecked) estimate `θ = [a1 …, b0 …]`.
    pub fn theta(&self) -> &[f64] {
        self.theta.as_slice()
    }
    /// Covariance `P` (row-major = column-major: symmetric).
    pub fn covariance(&self) -> &DMatrix<f64> {
        &self.p
    }
    /// Restores a persisted estimate and covariance (validated: sizes, finiteness, a positive
    /// definite covariance, used symmetrised).
    pub fn restore(&mut self, theta: &[f64], p: &[f64]) -> Result<(), ControlError> {
        let n = self.cfg.n_params();
        if theta.len() != n || p.len() != n * n {
            return Err(ControlError::invalid("theta", "estimate size does not match na + nb"));
        }
        if theta.iter().chain(p).any(|v| !v.is_finite()) {
            return Err(ControlError::invalid("theta", "estimate is not finite"));
        }
        let pm = DMatrix::from_column_slice(n, n, p);
        let sym = (&pm + pm.transpose()) * 0.5;
        // Positive definite, not only a positive diagonal: an indefinite P makes β + φᵀPφ
        // negative for some φ, and the update moves θ away from the data.
        if sym.clone().cholesky().is_none() {
            return Err(ControlError::invalid("covariance", "must be positive definite"));
        }
        self.theta.copy_from_slice(theta);
        self.p.copy_from(&sym);
        if let Ok(gain) = self.checks.check(&theta[..self.cfg.na], &theta[self.cfg.na..]) {
            self.good_a[..self.cfg.na].copy_from_slice(&theta[..self.cfg.na]);
            self.good_b[..self.cfg.nb].copy_from_slice(&theta[self.cfg.na..]);
            self.good_gain = Some(gain);
        }
        Ok(())
    }
    /// Replaces the estimate by a given model `A = [1, a_tail…]`, `B = b` (one identified offline,
    /// or saved earlier), which must have this identifier's orders and pass its [`ModelChecks`];
    /// it becomes the accepted model at once. The covariance is kept: how fast the estimate moves
    /// on from it is the identifier's as before. Returns the model's gain; on error nothing
    /// changes.
    pub fn set_estimate(&mut self, a_tail: &[f64], b: &[f64]) -> Result<f64, ControlError> {
        let (na, nb) = (self.cfg.na, self.cfg.nb);
        if a_tail.len() != na {
            return Err(ControlError::invalid("a", format!("needs 1 + na = {} coefficients [1, a1 …]", na + 1)));
        }
        if b.len() != nb {
            return Err(ControlError::invalid("b", format!("needs nb = {nb} coefficients [b0 …]")));
        }
        if a_tail.iter().any(|v| !v.is_finite()) {
            return Err(ControlError::invalid("a", "coefficients must be finite"));
        }
        if b.iter().any(|v| !v.is_finite()) {
            return Err(ControlError::invalid("b", "coefficients must be finite"));
        }
        let gain = self.checks.check(a_tail, b).map_err(|r| {
            let field = if matches!(r, Rejection::Unstable) { "a" } else { "b" };
            ControlError::invalid(field, format!("refused by the loop's model checks: {r}"))
        })?;
        self.theta.as_mut_slice()[..na].copy_from_slice(a_tail);
        self.theta.as_mut_slice()[na..].copy_from_slice(b);
        self.good_a[..na].copy_from_slice(a_tail);
        self.good_b[..nb].copy_from_slice(b);
        self.good_gain = Some(gain);
        self.last_report.rejection = None;
        Ok(gain)
    }
    /// `a1 … a_na` of the last accepted model.
    pub fn good_a(&self) -> &[f64] {
        &self.good_a[..self.cfg.na]
    }
    /// `b0 … b_{nb−1}` of the last accepted model.
    pub fn good_b(&self) -> &[f64] {
        &self.good_b[..self.cfg.nb]
    }
    /// Steady-state gain of the last accepted model.
    pub fn good_gain(&self) -> Option<f64> {
        self.good_gain
    }
    /// Number of parameter updates so far.
    pub fn updates(&self) -> u64 {
        self.updates
    }
    /// The last sample's report.
    pub fn last_report(&self) -> &RlsReport {
        &self.last_report
    }

    /// The next sample does not follow the last one (the loop missed samples: a stalled
    /// control task): no regression spans the gap. The next sample only starts the differences
    /// again, and updates wait until the regressor holds samples from after it only, as after a
    /// bad measurement.
    pub fn break_run(&mut self) {
        self.y_last = None;
        self.u_last = None;
        self.valid_run = 0;
        self.broken = true;
    }

    /// Feeds one sample: `y(t)` (`None` when the measurement is bad) and the applied `u(t−1)`.
    /// `inhibit` names a reason from the loop for not adapting now (MAN, saturated). The
    /// regressor is kept up to date in every case. Does not allocate.
    pub fn update(&mut self, y: Option<f64>, u_applied: f64, inhibit: Option<SkipReason>) -> &RlsReport {
        let report = self.sample(y, u_applied, inhibit);
        self.last_report = report;
        &self.last_report
    }

    fn sample(&mut self, y: Option<f64>, u_applied: f64, inhibit: Option<SkipReason>) -> RlsReport {
        let (na, nb, d) = (self.cfg.na, self.cfg.nb, self.cfg.delay);
        let mut report = RlsReport {
            updated: false,
            skipped: None,
            error: 0.0,
            beta: 1.0,
            trace: self.p.trace(),
            covariance_guard: false,
            accepted: false,
            rejection: None,
        };
        // Input history (Δu(t−1) from the read-back).
        let du_now = match (self.u_last, u_applied.is_finite()) {
            (Some(ul), true) => Some(u_applied - ul),
            _ => None,
        };
        if u_applied.is_finite() {
            self.u_last = Some(u_applied);
        }
        let hu = d + nb;
        self.du.copy_within(0..hu - 1, 1);
        self.du[0] = du_now.unwrap_or(0.0);
        let y = y.filter(|v| v.is_finite());
        let dy_now = match (y, self.y_last) {
            (Some(y), Some(yl)) => Some(y - yl),
            _ => None,
        };
        self.y_last = y.or(self.y_last);
        let broken = std::mem::take(&mut self.broken);
        let (Some(dy_now), Some(_)) = (dy_now, du_now) else {
            self.valid_run = 0;
            let good = y.is_some() && u_applied.is_finite();
            report.skipped = Some(if broken && good { SkipReason::Gap } else { SkipReason::BadData });
            if y.is_none() {
                self.y_last = None;
            }
            return report;
        };
        self.valid_run += 1;
        // φ(t) = [−Δy(t−1) … −Δy(t−na), Δu(t−d) … Δu(t−d−nb+1)]
        for i in 0..na {
            self.phi[i] = -self.dy[i];
        }
        for k in 0..nb {
            self.phi[na + k] = self.du[d - 1 + k];
        }
        if na > 0 {
            self.dy.copy_within(0..na - 1, 1);
            self.dy[0] = dy_now;
        }
        let warm = self.valid_run > na.max(d + nb - 1);
        let skip = if !warm {
            Some(SkipReason::WarmUp)
        } else if let Some(r) = inhibit {
            Some(r)
        } else if self.mode == IdentMode::Freeze {
            Some(SkipReason::Frozen)
        } else if self.phi.amax() <= self.cfg.excitation_min {
            Some(SkipReason::NotExcited)
        } else {
            None
        };
        let error = dy_now - self.phi.dot(&self.theta);
        report.error = error;
        if let Some(r) = skip {
            report.skipped = Some(r);
            return report;
        }
        if error.abs() <= self.cfg.dead_zone {
            report.skipped = Some(SkipReason::DeadZone);
            return report;
        }
        self.pphi.gemv(1.0, &self.p, &self.phi, 0.0);
        let s = self.phi.dot(&self.pphi);
        let raw = self.law.factor(error, s);
        let beta = if raw.is_finite() { raw.clamp(self.cfg.beta_min, 1.0) } else { self.cfg.beta_min };
        let den = beta + s;
        self.saved_theta.copy_from(&self.theta);
        self.theta.axpy(error / den, &self.pphi, 1.0);
        self.p.ger(-1.0 / den, &self.pphi, &self.pphi, 1.0);
        self.p.scale_mut(1.0 / beta);
        // Symmetrise.
        let n = self.cfg.n_params();
        for r in 0..n {
            for c in (r + 1)..n {
                let avg = 0.5 * (self.p[(r, c)] + self.p[(c, r)]);
                self.p[(r, c)] = avg;
                self.p[(c, r)] = avg;
            }
        }
        let finite = self.theta.iter().chain(self.p.iter()).all(|v| v.is_finite());
        let trace = self.p.trace();
        if !finite || (0..n).any(|i| self.p[(i, i)] <= 0.0) {
            // Roll the update back: it did not happen.
            self.theta.copy_from(&self.saved_theta);
            self.reset_covariance();
            report.covariance_guard = true;
            report.trace = self.p.trace();
            return report;
        } else if trace > self.cfg.trace_max {
            // Per coordinate, not all of P: a diagonal element over trace_max / n is brought to
            // it by the congruence P ← D P D (D diagonal, d_i = √(cap / P_ii) ≤ 1), which keeps
            // P positive definite and leaves the coordinates the data excite, and their
            // forgetting, alone. (Scaling all of P back by trace_max / trace, sample after
            // sample while a barely excited coordinate grew, cancelled the 1/β everywhere.)
            let cap = self.cfg.trace_max / n as f64;
            let mut d = [1.0; MAX_NA + MAX_NB];
            for (i, di) in d.iter_mut().enumerate().take(n) {
                if self.p[(i, i)] > cap {
                    *di = (cap / self.p[(i, i)]).sqrt();
                }
            }
            for c in 0..n {
                for r in 0..n {
                    self.p[(r, c)] *= d[r] * d[c];
                }
            }
            report.covariance_guard = true;
        }
        self.updates += 1;
        report.updated = true;
        report.beta = beta;
        report.trace = self.p.trace();
        let (a_est, b_est) = self.theta.as_slice().split_at(na);
        match self.checks.check(a_est, b_est) {
            Ok(gain) => {
                self.good_a[..na].copy_from_slice(a_est);
                self.good_b[..nb].copy_from_slice(b_est);
                self.good_gain = Some(gain);
                report.accepted = true;
            }
            Err(r) => report.rejection = Some(r),
        }
        report
    }
}
