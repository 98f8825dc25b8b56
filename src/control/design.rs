//! The offline design computation behind `filmline design` and the tuning preview: step
//! response, `G`, `K`, the closed loop with the model as plant, and the unconstrained loop's
//! control law and [robustness margins](super::robust).

use super::ControlError;
use super::gpc::LinearLaw;
use super::gpc::{Constraints, Gpc, GpcTuning, MoveBlock, Reference};
use super::model::Carima;
use super::pid::PiTuning;
use super::robust::{Guideline, Robustness, margins};
use serde::Serialize;

/// Largest closed-loop simulation length accepted.
pub const MAX_SAMPLES: usize = 10_000;

/// Largest simulated output or input: past it the closed loop is taken as diverging (an unstable model
/// the constraints keep GPC from stabilising) and the simulation stops.
pub const DIVERGED: f64 = 1e12;

/// Closed-loop trajectories: `y[t]` the measurement at `t`, `u[t]` the input applied at `t`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ClosedLoop {
    /// Output, `y[0] = 0`.
    pub y: Vec<f64>,
    /// Input.
    pub u: Vec<f64>,
    /// The sample at which `|y|` or `|u|` passed [`DIVERGED`]: the loop diverges, and `y` and
    /// `u` end before it. `None`: all the samples asked for were simulated.
    pub diverged_at: Option<usize>,
}

/// Result of [`design`].
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Design {
    /// `g_1 … g_N2`.
    pub step_response: Vec<f64>,
    /// `G`, one inner vector per row (`N2 − N1 + 1` rows of `Nu`).
    pub g_matrix: Vec<Vec<f64>>,
    /// `K`, first row of `(GᵀG + λI)⁻¹Gᵀ`.
    pub gain: Vec<f64>,
    /// Closed loop after a unit setpoint step at `t = 0` from rest, noise-free, model as plant.
    pub closed_loop: ClosedLoop,
    /// The unconstrained control law `R Δu = −S y + …` ([`Gpc::linear_law`]).
    pub controller: LinearLaw,
    /// Margins of the unconstrained loop with the model as plant (constraints left out: they
    /// only ever cut moves).
    pub robustness: Robustness,
    /// Those of the margins short of [`Guideline::USUAL`] ([`Guideline::shortfalls`]).
    pub below_guideline: Vec<&'static str>,
}

/// Runs the design computation. The closed loop honours `constraints` (use
/// [`Constraints::NONE`] for the unconstrained loop).
pub fn design(
    model: &Carima,
    tuning: GpcTuning,
    constraints: Constraints,
    samples: usize,
) -> Result<Design, ControlError> {
    if samples == 0 || samples > MAX_SAMPLES {
        return Err(ControlError::invalid("samples", format!("must be in 1..={MAX_SAMPLES}")));
    }
    let mut gpc = Gpc::new(model.clone(), tuning, constraints)?;
    let nu = tuning.nu;
    let g_matrix = gpc.g_matrix().chunks(nu).map(<[f64]>::to_vec).collect();
    let step_response = gpc.step_response().to_vec();
    let gain = gpc.gain().to_vec();
    let controller = gpc.linear_law();
    let robustness = margins(model, &controller);
    let below_guideline = Guideline::USUAL.shortfalls(&robustness);
    let mut plant = Plant::new(model);
    let (mut y, mut u) = (Vec::with_capacity(samples), Vec::with_capacity(samples));
    let mut u_prev = 0.0;
    let reference = Reference::constant(1.0);
    let mut diverged_at = None;
    for t in 0..samples {
        let yt = plant.output();
        if !(yt.abs() <= DIVERGED) {
            diverged_at = Some(t);
            break;
        }
        let ut = gpc.step(yt, u_prev, &reference, MoveBlock::default())?.u;
        if !(ut.abs() <= DIVERGED) {
            diverged_at = Some(t);
            break;
        }
        plant.apply(ut);
        y.push(yt);
        u.push(ut);
        u_prev = ut;
    }
    Ok(Design {
        step_response,
        g_matrix,
        gain,
        closed_loop: ClosedLoop { y, u, diverged_at },
        controller,
        robustness,
        below_guideline,
    })
}

/// A PI loop on a model, for comparison with the GPC's (`filmline design --pi-kc`, the tuning
/// preview's PI backup).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PiDesign {
    /// The PI as `R Δu = −S y + …` ([`PiTuning::linear_law`]).
    pub controller: LinearLaw,
    /// Margins of that loop with the model as plant.
    pub robustness: Robustness,
    /// Those short of [`Guideline::USUAL`].
    pub below_guideline: Vec<&'static str>,
}

/// What `filmline design` prints and `POST /design` answers: the GPC's design, and a PI's
/// margins when one was asked for (`null` otherwise).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DesignReport {
    /// The GPC.
    #[serde(flatten)]
    pub gpc: Design,
    /// The PI, if asked for.
    pub pi: Option<PiDesign>,
}

/// Checks a PI and its sample time for [`pi_design`]; the error names the field (`kc`, `ti_s`,
/// `period_s`).
pub fn check_pi(pi: &PiTuning, period_s: f64) -> Result<(), ControlError> {
    pi.validate()?;
    if !period_s.is_finite() || period_s <= 0.0 {
        return Err(ControlError::invalid("period_s", "must be finite and > 0"));
    }
    Ok(())
}

/// The margins of `pi`, sampled every `period_s`, on `model`.
pub fn pi_design(model: &Carima, pi: PiTuning, period_s: f64) -> Result<PiDesign, ControlError> {
    check_pi(&pi, period_s)?;
    let controller = pi.linear_law(period_s);
    let robustness = margins(model, &controller);
    let below_guideline = Guideline::USUAL.shortfalls(&robustness);
    Ok(PiDesign { controller, robustness, below_guideline })
}

/// The model used as a noise-free plant, from rest.
#[derive(Debug, Clone)]
pub struct Plant {
    model: Carima,
    y: Vec<f64>,
    u: Vec<f64>,
}

impl Plant {
    /// A plant at rest (all past `y` and `u` zero).
    pub fn new(model: &Carima) -> Self {
        let hu = model.delay() + model.nb();
        Self { model: model.clone(), y: vec![0.0; model.na() + 1], u: vec![0.0; hu] }
    }

    /// `y(t)`, from the past outputs and inputs.
    pub fn output(&self) -> f64 {
        self.y[0]
    }

    /// Applies `u(t)` and advances to `t + 1`.
    pub fn apply(&mut self, ut: f64) {
        // u[k] = u(t − k) after the shift.
        self.u.rotate_right(1);
        self.u[0] = ut;
        let (a, b, d) = (self.model.a(), self.model.b(), self.model.delay());
        let mut next = 0.0;
        for (j, bj) in b.iter().enumerate() {
            // u(t+1−d−j) = self.u[d + j − 1]
            next += bj * self.u[d + j - 1];
        }
        for i in 1..a.len() {
            // y(t+1−i) = self.y[i − 1]
            next -= a[i] * self.y[i - 1];
        }
        self.y.rotate_right(1);
        self.y[0] = next;
    }
}
