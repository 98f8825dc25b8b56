//! The control core: pure, synchronous mathematics with no I/O.
//!
//! # Conventions (used by every module here)
//!
//! **Polynomials.** `A = [1, a1 … a_na]`, `B = [b0 … b_{nb−1}]` (`nb` is the *count* of B
//! coefficients), delay `d ≥ 1` samples:
//!
//! ```text
//! y(t) + a1 y(t−1) + … + a_na y(t−na) = b0 u(t−d) + b1 u(t−d−1) + … + b_{nb−1} u(t−d−nb+1)
//! ```
//!
//! **Step response.** `g_k`, `k = 1 … N2`, is `y(k)` after a unit step of `u` at time 0 from
//! rest (so `g_k = 0` for `k < d`).
//!
//! **GPC matrices.** `G[j][i] = g_{N1+j−i}` (0 when the index is below 1), rows
//! `j = 0 … N2−N1` ↔ predictions `ŷ(t+N1+j)`, columns `i = 0 … Nu−1` ↔ moves `Δu(t+i)`.
//! `K` is the first row of `(GᵀG + λI)⁻¹Gᵀ`, so the unconstrained move is `Δu(t) = K (W − P)`.
//!
//! **Closed loop.** `y[t]` is the measurement at sample `t`, `u[t]` the input applied at `t`
//! (computed from `y[t]`), so `u[t]` first affects `y[t+d]`.
//!
//! **Units.** Controllers and identifiers work in normalised units: percent of the nominal
//! operating point ([`Scaling`]); the loops convert to and from µm and m/min at their boundary.
//!
//! These conventions are checked against published vectors in `tests/it/control_vectors.rs`.

pub mod assess;
pub mod batch;
pub mod cascade;
pub mod design;
pub mod excitation;
pub mod gpc;
pub mod linalg;
pub mod model;
pub mod modes;
pub mod operating;
pub mod pid;
pub mod qp;
pub mod rls;
pub mod robust;
pub mod single;

pub use gpc::{Constraints, Gpc, GpcReport, GpcTuning, LinearLaw, MoveBlock, Reference, SolveStatus};
pub use model::Carima;

use serde::{Deserialize, Serialize};

/// Errors of the control core. Each invalid-argument error names the offending field.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ControlError {
    /// A parameter is out of its valid range.
    #[error("{field}: {message}")]
    Invalid {
        /// Name of the parameter (as in configuration and API documents).
        field: &'static str,
        /// What is wrong with it.
        message: String,
    },
    /// `GᵀG + λI` is singular for this model and tuning: with `λ = 0`, `G` lacks full column
    /// rank unless `N2 ≥ d + Nu − 1` (each later move must show within the horizon too).
    #[error("GᵀG + λI is singular for this model and tuning (raise λ, or make N2 ≥ d + Nu − 1)")]
    Singular,
}

impl ControlError {
    /// An [`ControlError::Invalid`] for `field`.
    pub fn invalid(field: &'static str, message: impl Into<String>) -> Self {
        ControlError::Invalid { field, message: message.into() }
    }

    /// The parameter the error is about, when there is one.
    pub fn field(&self) -> Option<&'static str> {
        match self {
            ControlError::Invalid { field, .. } => Some(field),
            ControlError::Singular => Some("lambda"),
        }
    }
}

/// Normalisation of one loop: `normalised = 100 · (engineering − 0) / nominal`, i.e. percent of
/// the nominal operating point. Because every model is incremental (CARIMA), offsets cancel and
/// only the scale matters. With both sides in percent the thickness/speed gain of a cast line is
/// about −1 (`h ∝ 1/v`), so `λ` has the same meaning on every line and grade.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Scaling {
    /// Nominal process value (e.g. µm); one normalised unit is 1 % of it.
    pub pv_nominal: f64,
    /// Nominal output (e.g. m/min or µm); one normalised unit is 1 % of it.
    pub out_nominal: f64,
}

impl Scaling {
    /// No scaling: the controller sees engineering units.
    pub const IDENTITY: Self = Self { pv_nominal: 100.0, out_nominal: 100.0 };

    /// Checks that both nominals are finite and positive: a nominal thickness or speed (a
    /// negative one would turn the normalised directions the anti-windup judges by).
    pub fn validate(&self) -> Result<(), ControlError> {
        if !(self.pv_nominal.is_finite() && self.pv_nominal > 0.0) {
            return Err(ControlError::invalid("pv_nominal", "must be finite and > 0"));
        }
        if !(self.out_nominal.is_finite() && self.out_nominal > 0.0) {
            return Err(ControlError::invalid("out_nominal", "must be finite and > 0"));
        }
        Ok(())
    }
    /// Engineering PV → percent.
    pub fn pv_to_pct(&self, v: f64) -> f64 {
        100.0 * v / self.pv_nominal
    }
    /// Percent → engineering PV.
    pub fn pv_from_pct(&self, v: f64) -> f64 {
        v * self.pv_nominal / 100.0
    }
    /// Engineering output → percent.
    pub fn out_to_pct(&self, v: f64) -> f64 {
        100.0 * v / self.out_nominal
    }
    /// Percent → engineering output.
    pub fn out_from_pct(&self, v: f64) -> f64 {
        v * self.out_nominal / 100.0
    }
}

/// A `Vec` whose clone keeps the capacity reserved for it. The hot step fills such buffers up
/// to that capacity without allocating; a derived clone of a `Vec` has only its length, so a
/// controller copied (a trial the runtime keeps, a model loaded into a copy) would allocate at
/// its next steps.
#[derive(Debug, Default, PartialEq)]
pub struct Reserved<T>(Vec<T>);

impl<T> Reserved<T> {
    /// Empty, with room for `capacity` elements.
    pub fn with_capacity(capacity: usize) -> Self {
        Self(Vec::with_capacity(capacity))
    }
}

/// `v` cloned with its capacity (for the `Vec` fields of a public report).
pub(crate) fn clone_reserved<T: Clone>(v: &Vec<T>) -> Vec<T> {
    let mut c = Vec::with_capacity(v.capacity());
    c.extend_from_slice(v);
    c
}

impl<T: Clone> Clone for Reserved<T> {
    fn clone(&self) -> Self {
        Self(clone_reserved(&self.0))
    }
}

impl<T> std::ops::Deref for Reserved<T> {
    type Target = Vec<T>;
    fn deref(&self) -> &Vec<T> {
        &self.0
    }
}

impl<T> std::ops::DerefMut for Reserved<T> {
    fn deref_mut(&mut self) -> &mut Vec<T> {
        &mut self.0
    }
}
