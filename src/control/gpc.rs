//! Generalized predictive control (Clarke, Mohtadi & Tuffs 1987) on a [`Carima`] model, with
//! optional input, rate and move-direction constraints solved as a QP.
//!
//! With the conventions of the [module root](super), the predictions over the costing horizon are
//!
//! ```text
//! Ŷ = G Ũ + P,   Ŷ = [ŷ(t+N1) … ŷ(t+N2)]ᵀ,   Ũ = [Δu(t) … Δu(t+Nu−1)]ᵀ,   G[j][i] = g_{N1+j−i}
//! ```
//!
//! where `P` is the free response (future `Δu = 0`) computed from the measured past `y` and the
//! *applied* past `Δu`. The cost `J = Σ (ŷ − w)² + λ Σ Δu²` is minimised by
//!
//! ```text
//! Ũ = (GᵀG + λI)⁻¹ Gᵀ (W − P),      Δu(t) = K (W − P),   K = first row of (GᵀG + λI)⁻¹Gᵀ
//! ```
//!
//! when no constraint binds. Otherwise `min ½ ŨᵀHŨ − (Gᵀ(W−P))ᵀŨ` subject to
//! `Δu_lo ≤ Δu(t+i) ≤ Δu_hi` and `u_min ≤ u(t−1) + Σ_{k≤i} Δu(t+k) ≤ u_max` for every
//! `i < Nu` is solved by [`ActiveSetQp`].
//!
//! **T-filter.** With `T ≠ 1` the free response is `P = T(q⁻¹) ŷ_f`, where `ŷ_f` is the free
//! prediction of `y_f = y / T` driven by `Δu_f = Δu / T` (future `Δu = 0`); `G` is unchanged.
//!
//! **Units.** The controller works in whatever units it is given; `λ` weighs squared output
//! error against squared moves, so it is only meaningful once both are normalised. The loops in
//! [`cascade`](super::cascade) feed it values in *percent of the nominal operating point*
//! (see [`Scaling`](super::Scaling)), so the paper's `λ = 0.5` means "a 1 % speed move costs as
//! much as a 0.71 % thickness error".

use super::ControlError;
use super::linalg::{cholesky_in_place, cholesky_solve};
use super::model::{Carima, MAX_DELAY, MAX_NA, MAX_NB, MAX_NT};
use super::qp::{ActiveSetQp, FEAS_TOL};
use serde::{Deserialize, Serialize};

/// Largest maximum costing horizon `N2`.
pub const MAX_N2: usize = 64;
/// Largest control horizon `Nu`.
pub const MAX_NU: usize = 10;

const HY: usize = MAX_NA + MAX_NT + 2;
const HU: usize = MAX_DELAY + MAX_NB + MAX_NT + 2;

/// GPC horizons and weights.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GpcTuning {
    /// Minimum costing horizon `N1 ≥ 1` (samples).
    pub n1: usize,
    /// Maximum costing horizon `N2 ≥ N1` (samples).
    pub n2: usize,
    /// Control horizon `1 ≤ Nu ≤ N2 − N1 + 1`.
    pub nu: usize,
    /// Move weighting `λ ≥ 0` (in normalised units).
    pub lambda: f64,
    /// First-order reference trajectory `r(t+j) = α r(t+j−1) + (1−α) w(t+j)`, `r(t) = y(t)`;
    /// `0 ≤ α < 1`, `0` = follow the setpoint directly.
    #[serde(default)]
    pub alpha: f64,
}

impl GpcTuning {
    /// The paper's inner (thick sheet) tuning: N1 = 1, N2 = 4, Nu = 2, λ = 0.5.
    pub const PAPER_INNER: Self = Self { n1: 1, n2: 4, nu: 2, lambda: 0.5, alpha: 0.0 };
    /// The paper's outer (thin film) tuning: N1 = 3, N2 = 8, Nu = 2, λ = 0.3.
    pub const PAPER_OUTER: Self = Self { n1: 3, n2: 8, nu: 2, lambda: 0.3, alpha: 0.0 };

    /// Number of costed predictions `N2 − N1 + 1`.
    pub fn ny(&self) -> usize {
        self.n2 + 1 - self.n1
    }

    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<(), ControlError> {
        if self.n1 < 1 {
            return Err(ControlError::invalid("n1", "N1 must be at least 1"));
        }
        if self.n2 < self.n1 {
            return Err(ControlError::invalid("n2", "N2 must be at least N1"));
        }
        if self.n2 > MAX_N2 {
            return Err(ControlError::invalid("n2", format!("N2 must be at most {MAX_N2}")));
        }
        if self.nu < 1 || self.nu > self.ny() {
            return Err(ControlError::invalid("nu", "Nu must be in 1..=N2−N1+1"));
        }
        if self.nu > MAX_NU {
            return Err(ControlError::invalid("nu", format!("Nu must be at most {MAX_NU}")));
        }
        if !self.lambda.is_finite() || self.lambda < 0.0 {
            return Err(ControlError::invalid("lambda", "λ must be finite and ≥ 0"));
        }
        if !self.alpha.is_finite() || !(0.0..1.0).contains(&self.alpha) {
            return Err(ControlError::invalid("alpha", "α must be in [0, 1)"));
        }
        Ok(())
    }
}

/// Input constraints in the controller's units; `±∞` disables a bound.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Constraints {
    /// Lower bound on `u`.
    pub u_min: f64,
    /// Upper bound on `u`.
    pub u_max: f64,
    /// Bound on `|Δu|` per sample (`> 0`).
    pub du_max: f64,
}

impl Constraints {
    /// No constraint at all.
    pub const NONE: Self = Self { u_min: f64::NEG_INFINITY, u_max: f64::INFINITY, du_max: f64::INFINITY };

    /// Checks the bounds; the error names the bad field.
    pub fn validate(&self) -> Result<(), ControlError> {
        if self.u_min.is_nan() || self.u_min == f64::INFINITY {
            return Err(ControlError::invalid("u_min", "output limits must be numbers"));
        }
        if self.u_max.is_nan() || self.u_max == f64::NEG_INFINITY {
            return Err(ControlError::invalid("u_max", "output limits must be numbers"));
        }
        if self.u_min >= self.u_max {
            return Err(ControlError::invalid("u_max", "u_max must be greater than u_min"));
        }
        if self.du_max.is_nan() || self.du_max <= 0.0 {
            return Err(ControlError::invalid("du_max", "rate limit must be > 0"));
        }
        Ok(())
    }
}

/// Per-step restriction of the move direction (cascade anti-windup: the outer loop may not push
/// further into a saturated inner loop).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct MoveBlock {
    /// Forbid `Δu > 0` over the whole control horizon.
    pub increase: bool,
    /// Forbid `Δu < 0` over the whole control horizon.
    pub decrease: bool,
}

/// Setpoint for one step: `w(t+j) = future[j−1]` (the last value held beyond its end) when a
/// future sequence is given, otherwise `setpoint` for every `j`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reference<'a> {
    /// Constant setpoint.
    pub setpoint: f64,
    /// Known future setpoints `w(t+1), w(t+2), …` (e.g. the cascade trajectory `W2`).
    pub future: Option<&'a [f64]>,
}

impl Reference<'_> {
    /// A constant setpoint.
    pub fn constant(setpoint: f64) -> Self {
        Reference { setpoint, future: None }
    }

    fn at(&self, j: usize) -> f64 {
        match self.future {
            Some(f) if !f.is_empty() => f[(j - 1).min(f.len() - 1)],
            _ => self.setpoint,
        }
    }
}

/// How the move of the last step was obtained.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SolveStatus {
    /// The closed-form optimum respected every constraint.
    Unconstrained,
    /// The QP was solved with at least one constraint active.
    Constrained,
    /// The QP failed (should not happen): the unconstrained moves were used, made feasible one
    /// at a time ([`clip_moves`]), so the output still heads for the optimum.
    Fallback,
}

/// What one controller step computed, for trending and diagnosis. Its clone keeps the
/// vectors' capacity (the step refills them without allocating, in a copy too).
#[derive(Debug, PartialEq)]
pub struct GpcReport {
    /// `u(t)` to apply.
    pub u: f64,
    /// The optimised move `Δu*(t)`: `u(t) − u(t−1)`, less the step already pending at `t`
    /// ([`Gpc::compute_with_pending`]; none in [`Gpc::compute`]).
    pub du: f64,
    /// Planned moves `Δu(t) … Δu(t+Nu−1)`.
    pub planned_du: Vec<f64>,
    /// Predicted outputs `ŷ(t+N1) … ŷ(t+N2)` under the planned moves.
    pub predicted: Vec<f64>,
    /// Free response `P`.
    pub free: Vec<f64>,
    /// Reference `W` used.
    pub reference: Vec<f64>,
    /// How the move was obtained.
    pub status: SolveStatus,
    /// Constraints active at the optimum.
    pub active_constraints: usize,
    /// Active-set iterations (0 when unconstrained).
    pub qp_iterations: usize,
}

impl Clone for GpcReport {
    fn clone(&self) -> Self {
        use super::clone_reserved;
        Self {
            u: self.u,
            du: self.du,
            planned_du: clone_reserved(&self.planned_du),
            predicted: clone_reserved(&self.predicted),
            free: clone_reserved(&self.free),
            reference: clone_reserved(&self.reference),
            status: self.status,
            active_constraints: self.active_constraints,
            qp_iterations: self.qp_iterations,
        }
    }
}

/// The unconstrained GPC as a linear controller `R(q⁻¹) Δu(t) = −S(q⁻¹) y(t) + …` (see
/// [`Gpc::linear_law`]); `R` is monic.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LinearLaw {
    /// `R = [1, r1 …]`.
    pub r: Vec<f64>,
    /// `S = [s0, s1 …]`.
    pub s: Vec<f64>,
}

fn trim_trailing_zeros(p: &mut Vec<f64>) {
    while p.len() > 1 && p.last() == Some(&0.0) {
        p.pop();
    }
}

/// Past filtered outputs and applied moves, newest first. Sized for the largest model orders so
/// that a model or tuning change never reallocates.
#[derive(Debug, Clone)]
struct History {
    /// `yf[i] = y_f(t − i)`.
    yf: [f64; HY],
    /// `duf[i] = Δu_f(t − 1 − i)`.
    duf: [f64; HU],
    /// Last applied `u`, to difference the next read-back.
    u_last: f64,
    initialised: bool,
}

/// Matrices derived from a model and a tuning.
#[derive(Debug, Clone)]
struct Design {
    g: Vec<f64>,
    gm: Vec<f64>,
    h: Vec<f64>,
    l: Vec<f64>,
    k: Vec<f64>,
}

impl Design {
    fn new() -> Self {
        Self {
            g: vec![0.0; MAX_N2],
            gm: vec![0.0; MAX_N2 * MAX_NU],
            h: vec![0.0; MAX_NU * MAX_NU],
            l: vec![0.0; MAX_NU * MAX_NU],
            k: vec![0.0; MAX_N2],
        }
    }

    /// Step response, `G`, `H = GᵀG + λI`, its Cholesky factor and `K`. No allocation.
    fn build(&mut self, model: &Carima, t: &GpcTuning) -> Result<(), ControlError> {
        let (ny, nu) = (t.ny(), t.nu);
        model.step_response(&mut self.g[..t.n2]);
        // The move now must show within the horizon (`g_k ≠ 0` for some `N1 ≤ k ≤ N2`): else
        // the first column of G is zero, so is K, and the loop would never act (N2 < d).
        if self.g[t.n1 - 1..t.n2].iter().all(|g| *g == 0.0) {
            return Err(ControlError::invalid(
                "n2",
                format!(
                    "N2 = {} does not reach past the model's delay (d = {}): no move now would show in the \
                     prediction, and the controller would never act",
                    t.n2,
                    model.delay()
                ),
            ));
        }
        for j in 0..ny {
            for i in 0..nu {
                // G[j][i] = g_{N1+j−i}, zero when the index is below 1.
                let idx = t.n1 + j;
                self.gm[j * nu + i] = if idx > i { self.g[idx - i - 1] } else { 0.0 };
            }
        }
        for r in 0..nu {
            for c in 0..nu {
                let mut s: f64 = (0..ny).map(|j| self.gm[j * nu + r] * self.gm[j * nu + c]).sum();
                if r == c {
                    s += t.lambda;
                }
                self.h[r * nu + c] = s;
            }
        }
        self.l[..nu * nu].copy_from_slice(&self.h[..nu * nu]);
        cholesky_in_place(&mut self.l[..nu * nu], nu).map_err(|_| ControlError::Singular)?;
        // First row of H⁻¹ (H symmetric): c = H⁻¹ e1; K_j = Σ_i c_i G[j][i].
        let mut c = [0.0_f64; MAX_NU];
        c[0] = 1.0;
        cholesky_solve(&self.l[..nu * nu], nu, &mut c[..nu]);
        for j in 0..ny {
            self.k[j] = (0..nu).map(|i| c[i] * self.gm[j * nu + i]).sum();
        }
        if !self.k[..ny].iter().all(|v| v.is_finite()) {
            return Err(ControlError::Singular);
        }
        Ok(())
    }
}

/// A GPC controller: validated at construction; [`Gpc::observe`] and [`Gpc::compute`] do not
/// allocate.
#[derive(Debug, Clone)]
pub struct Gpc {
    model: Carima,
    staged_model: Carima,
    tuning: GpcTuning,
    constraints: Constraints,
    design: Design,
    staged: Design,
    hist: History,
    ext_y: Vec<f64>,
    ext_du: Vec<f64>,
    e: Vec<f64>,
    rhs: Vec<f64>,
    x: Vec<f64>,
    neg_rhs: Vec<f64>,
    qp: ActiveSetQp,
    report: GpcReport,
}

impl Gpc {
    /// Builds a controller. Errors (never panics) for an invalid tuning or constraint set, or a
    /// singular `GᵀG + λI`.
    pub fn new(model: Carima, tuning: GpcTuning, constraints: Constraints) -> Result<Self, ControlError> {
        tuning.validate()?;
        constraints.validate()?;
        let mut design = Design::new();
        design.build(&model, &tuning)?;
        let report = GpcReport {
            u: 0.0,
            du: 0.0,
            planned_du: Vec::with_capacity(MAX_NU),
            predicted: Vec::with_capacity(MAX_N2),
            free: Vec::with_capacity(MAX_N2),
            reference: Vec::with_capacity(MAX_N2),
            status: SolveStatus::Unconstrained,
            active_constraints: 0,
            qp_iterations: 0,
        };
        Ok(Self {
            staged_model: model.clone(),
            model,
            tuning,
            constraints,
            staged: design.clone(),
            design,
            hist: History { yf: [0.0; HY], duf: [0.0; HU], u_last: 0.0, initialised: false },
            ext_y: vec![0.0; HY + MAX_N2],
            ext_du: vec![0.0; HU + MAX_N2],
            e: vec![0.0; MAX_N2],
            rhs: vec![0.0; MAX_NU],
            x: vec![0.0; MAX_NU],
            neg_rhs: vec![0.0; MAX_NU],
            qp: ActiveSetQp::new(tuning.nu, 4 * tuning.nu),
            report,
        })
    }

    /// The model in use.
    pub fn model(&self) -> &Carima {
        &self.model
    }
    /// The tuning in use.
    pub fn tuning(&self) -> &GpcTuning {
        &self.tuning
    }
    /// The constraints in use.
    pub fn constraints(&self) -> &Constraints {
        &self.constraints
    }
    /// Step response `g_1 … g_N2` of the model in use.
    pub fn step_response(&self) -> &[f64] {
        &self.design.g[..self.tuning.n2]
    }
    /// `G`, row-major `(N2−N1+1) × Nu`.
    pub fn g_matrix(&self) -> &[f64] {
        &self.design.gm[..self.tuning.ny() * self.tuning.nu]
    }
    /// `K`, the first row of `(GᵀG + λI)⁻¹Gᵀ`.
    pub fn gain(&self) -> &[f64] {
        &self.design.k[..self.tuning.ny()]
    }
    /// The last step's report.
    pub fn report(&self) -> &GpcReport {
        &self.report
    }
    /// The last applied input seen by [`Gpc::observe`].
    pub fn last_applied(&self) -> f64 {
        self.hist.u_last
    }

    /// Replaces `a1 …` and `b0 …` of the model (same orders and delay) and rebuilds `G` and `K`
    /// without allocating. On error (singular `GᵀG + λI`) the previous model stays in use.
    pub fn update_coefficients(&mut self, a_tail: &[f64], b: &[f64]) -> Result<(), ControlError> {
        self.staged_model.set_coefficients(a_tail, b)?;
        self.staged.build(&self.staged_model, &self.tuning)?;
        std::mem::swap(&mut self.model, &mut self.staged_model);
        std::mem::swap(&mut self.design, &mut self.staged);
        Ok(())
    }

    /// Replaces the model (any structure; keeps the I/O history). Not for the per-step path.
    pub fn set_model(&mut self, model: Carima) -> Result<(), ControlError> {
        let mut d = Design::new();
        d.build(&model, &self.tuning)?;
        if model.t() != self.model.t() {
            self.hist.initialised = false;
        }
        self.staged_model = model.clone();
        self.model = model;
        self.design = d;
        Ok(())
    }

    /// Replaces the tuning; on error nothing changes.
    pub fn set_tuning(&mut self, tuning: GpcTuning) -> Result<(), ControlError> {
        tuning.validate()?;
        let mut d = Design::new();
        d.build(&self.model, &tuning)?;
        self.design = d;
        self.staged = self.design.clone();
        self.tuning = tuning;
        self.qp = ActiveSetQp::new(tuning.nu, 4 * tuning.nu);
        Ok(())
    }

    /// Replaces the constraints; on error nothing changes.
    pub fn set_constraints(&mut self, constraints: Constraints) -> Result<(), ControlError> {
        constraints.validate()?;
        self.constraints = constraints;
        Ok(())
    }

    /// Forgets the past: the next [`Gpc::observe`] assumes the process at rest there.
    pub fn reset_history(&mut self) {
        self.hist.initialised = false;
    }

    /// Records the measurement `y(t)` and the input `u(t−1)` the line actually applied (read
    /// back, so saturation downstream never winds the controller up). Call once per sample in
    /// every mode. Non-finite values are refused and change nothing.
    pub fn observe(&mut self, y: f64, u_applied: f64) -> Result<(), ControlError> {
        if !y.is_finite() {
            return Err(ControlError::invalid("y", "measurement is not finite"));
        }
        if !u_applied.is_finite() {
            return Err(ControlError::invalid("u", "applied input is not finite"));
        }
        let t = self.model.t();
        let h = &mut self.hist;
        if !h.initialised {
            let t1: f64 = t.iter().sum();
            h.yf.fill(y / t1);
            h.duf.fill(0.0);
            h.u_last = u_applied;
            h.initialised = true;
            return Ok(());
        }
        let du = u_applied - h.u_last;
        h.u_last = u_applied;
        h.duf.copy_within(0..HU - 1, 1);
        h.duf[0] = du - (1..t.len()).map(|i| t[i] * h.duf[i]).sum::<f64>();
        h.yf.copy_within(0..HY - 1, 1);
        h.yf[0] = y - (1..t.len()).map(|i| t[i] * h.yf[i]).sum::<f64>();
        Ok(())
    }

    /// Computes the free response `P` into `ext_y` and the report's `free` vector.
    fn free_response(&mut self) {
        let (a, b, t, d) = (self.model.a(), self.model.b(), self.model.t(), self.model.delay());
        let (na, nt, n2, n1) = (a.len() - 1, t.len() - 1, self.tuning.n2, self.tuning.n1);
        for i in 0..HY {
            self.ext_y[HY - 1 - i] = self.hist.yf[i];
        }
        for i in 0..HU {
            self.ext_du[HU - 1 - i] = self.hist.duf[i];
        }
        // Future Δu = 0, so Δu_f(t+m) = −Σ t_i Δu_f(t+m−i).
        for m in 0..n2 {
            let idx = HU + m;
            self.ext_du[idx] = -(1..=nt).map(|i| t[i] * self.ext_du[idx - i]).sum::<f64>();
        }
        let a_of = |i: usize| if i <= na { a[i] } else { 0.0 };
        for j in 1..=n2 {
            let idx = HY - 1 + j;
            let mut acc = 0.0;
            // Ã = A Δ: ã_i = a_i − a_{i−1}.
            for i in 1..=na + 1 {
                acc -= (a_of(i) - a_of(i - 1)) * self.ext_y[idx - i];
            }
            for (k, bk) in b.iter().enumerate() {
                acc += bk * self.ext_du[HU + j - d - k];
            }
            self.ext_y[idx] = acc;
        }
        self.report.free.clear();
        for j in n1..=n2 {
            let idx = HY - 1 + j;
            let f: f64 = (0..=nt).map(|i| t[i] * self.ext_y[idx - i]).sum();
            self.report.free.push(f);
        }
    }

    /// Computes `u(t)` from the history recorded by [`Gpc::observe`]. Returns the report.
    pub fn compute(&mut self, reference: &Reference<'_>, block: MoveBlock) -> &GpcReport {
        self.compute_with_pending(reference, block, 0.0)
    }

    /// [`Gpc::compute`] when the input is already known to step by `pending` at `t`, on top of
    /// the history (the cascade's outer loop: the inner loop will bring the thick sheet it has
    /// measured to the setpoint in force). The step is part of `Δu(t)`, so the free response
    /// becomes `f + G[·,0]·pending`, the moves are planned from `u(t−1) + pending`, and
    /// `report.u = u(t−1) + pending + Δu*(t)`; `report.du` is the optimised part `Δu*(t)` only.
    pub fn compute_with_pending(&mut self, reference: &Reference<'_>, block: MoveBlock, pending: f64) -> &GpcReport {
        let (n1, ny, nu) = (self.tuning.n1, self.tuning.ny(), self.tuning.nu);
        self.free_response();
        let pending = if pending.is_finite() { pending } else { 0.0 };
        if pending != 0.0 {
            for j in 0..ny {
                self.report.free[j] += self.design.gm[j * nu] * pending;
            }
        }
        // Reference W, optionally through the first-order trajectory from r(t) = y(t).
        let y_now = self.current_output();
        let alpha = self.tuning.alpha;
        self.report.reference.clear();
        let mut r = y_now;
        for j in 1..=self.tuning.n2 {
            r = alpha * r + (1.0 - alpha) * reference.at(j);
            if j >= n1 {
                self.report.reference.push(r);
            }
        }
        for j in 0..ny {
            self.e[j] = self.report.reference[j] - self.report.free[j];
        }
        for i in 0..nu {
            self.rhs[i] = (0..ny).map(|j| self.design.gm[j * nu + i] * self.e[j]).sum();
        }
        self.x[..nu].copy_from_slice(&self.rhs[..nu]);
        cholesky_solve(&self.design.l[..nu * nu], nu, &mut self.x[..nu]);

        let u_prev = self.hist.u_last + pending;
        let c = self.constraints;
        let dlo = if block.decrease { 0.0 } else { -c.du_max };
        let dhi = if block.increase { 0.0 } else { c.du_max };
        let feasible = {
            let mut u = u_prev;
            let mut ok = true;
            for &xi in &self.x[..nu] {
                u += xi;
                ok &=
                    xi >= dlo - FEAS_TOL && xi <= dhi + FEAS_TOL && u >= c.u_min - FEAS_TOL && u <= c.u_max + FEAS_TOL;
            }
            ok
        };
        let (status, active, iters) =
            if feasible { (SolveStatus::Unconstrained, 0, 0) } else { self.solve_constrained(u_prev, dlo, dhi) };
        self.report.planned_du.clear();
        self.report.planned_du.extend_from_slice(&self.x[..nu]);
        self.report.predicted.clear();
        let gm = &self.design.gm;
        for j in 0..ny {
            let gx: f64 = (0..nu).map(|i| gm[j * nu + i] * self.x[i]).sum();
            self.report.predicted.push(self.report.free[j] + gx);
        }
        self.report.du = self.x[0];
        self.report.u = u_prev + self.x[0];
        self.report.status = status;
        self.report.active_constraints = active;
        self.report.qp_iterations = iters;
        &self.report
    }

    /// Records `y(t)`, `u(t−1)` and computes `u(t)`: [`Gpc::observe`] then [`Gpc::compute`].
    pub fn step(
        &mut self,
        y: f64,
        u_applied: f64,
        reference: &Reference<'_>,
        block: MoveBlock,
    ) -> Result<&GpcReport, ControlError> {
        self.observe(y, u_applied)?;
        Ok(self.compute(reference, block))
    }

    /// The unconstrained control law in polynomial (RST) form,
    ///
    /// ```text
    /// R(q⁻¹) Δu(t) = −S(q⁻¹) y(t) + (terms in the setpoint)
    /// ```
    ///
    /// read off the controller itself: `Δu(t)` is linear in the filtered past `y_f` and `Δu_f`
    /// when no constraint binds, so each coefficient is the move for one unit history (a
    /// reference trajectory's `r(t) = y(t)` is part of `S`). With `y_f = y/T` and
    /// `Δu_f = Δu/T`, `Δu = (S′/T) y + (q⁻¹H′/T) Δu`, hence `R = T − q⁻¹H′` and `S = −S′`.
    /// Trailing zero coefficients are dropped. Allocates; not for the per-step path.
    pub fn linear_law(&self) -> LinearLaw {
        let mut probe = self.clone();
        probe.constraints = Constraints::NONE;
        let zero = Reference::constant(0.0);
        let unit_move = |probe: &mut Gpc, y_at: Option<usize>, du_at: Option<usize>| {
            probe.hist = History { yf: [0.0; HY], duf: [0.0; HU], u_last: 0.0, initialised: true };
            if let Some(i) = y_at {
                probe.hist.yf[i] = 1.0;
            }
            if let Some(i) = du_at {
                probe.hist.duf[i] = 1.0;
            }
            probe.compute(&zero, MoveBlock::default()).du
        };
        let mut s: Vec<f64> = (0..HY).map(|i| -unit_move(&mut probe, Some(i), None)).collect();
        let h: Vec<f64> = (0..HU).map(|i| unit_move(&mut probe, None, Some(i))).collect();
        let t = self.model.t();
        let mut r = vec![0.0; HU + 1];
        r[..t.len()].copy_from_slice(t);
        for (k, hk) in h.iter().enumerate() {
            r[k + 1] -= hk;
        }
        trim_trailing_zeros(&mut s);
        trim_trailing_zeros(&mut r);
        LinearLaw { r, s }
    }

    fn current_output(&self) -> f64 {
        let t = self.model.t();
        (0..t.len()).map(|i| t[i] * self.hist.yf[i]).sum()
    }

    /// Sets up and solves the QP; leaves the moves in `x`.
    fn solve_constrained(&mut self, u_prev: f64, dlo: f64, dhi: f64) -> (SolveStatus, usize, usize) {
        let nu = self.tuning.nu;
        self.qp.clear();
        let (lo, hi) = reachable_bands(self.constraints, u_prev, dlo, dhi, nu);
        // Feasible start: greedy moves into the bands.
        clip_moves(u_prev, &[0.0; MAX_NU][..nu], &lo[..nu], &hi[..nu], dlo, dhi, &mut self.x[..nu]);
        for i in 0..nu {
            if dhi.is_finite() {
                let _ = self.qp.push(dhi, |r| r[i] = 1.0);
            }
            if dlo.is_finite() {
                let _ = self.qp.push(-dlo, |r| r[i] = -1.0);
            }
            // An amplitude row whose edge is what the rate limit reaches in i+1 moves is the sum
            // of the rate rows 0..=i: it adds nothing, and with those rows active it makes the
            // working set dependent. Only an edge set by u_min/u_max is a constraint of its own;
            // one within BAND_EDGE_TOL of the rate limit's reach (a ramp's round-off) is not.
            let steps = (i + 1) as f64;
            if hi[i].is_finite() && hi[i] < u_prev + steps * dhi - BAND_EDGE_TOL {
                let _ = self.qp.push(hi[i] - u_prev, |r| r[..=i].fill(1.0));
            }
            if lo[i].is_finite() && lo[i] > u_prev + steps * dlo + BAND_EDGE_TOL {
                let _ = self.qp.push(u_prev - lo[i], |r| r[..=i].fill(-1.0));
            }
        }
        for i in 0..nu {
            self.neg_rhs[i] = -self.rhs[i];
        }
        let d = &self.design;
        match self.qp.solve(&d.h[..nu * nu], &d.l[..nu * nu], &self.neg_rhs[..nu], &mut self.x[..nu]) {
            Ok(info) if info.active == 0 => (SolveStatus::Unconstrained, 0, info.iterations),
            Ok(info) => (SolveStatus::Constrained, info.active, info.iterations),
            Err(_) => {
                // The unconstrained optimum H⁻¹·rhs, made feasible move by move.
                let mut unconstrained = [0.0_f64; MAX_NU];
                unconstrained[..nu].copy_from_slice(&self.rhs[..nu]);
                cholesky_solve(&d.l[..nu * nu], nu, &mut unconstrained[..nu]);
                clip_moves(u_prev, &unconstrained[..nu], &lo[..nu], &hi[..nu], dlo, dhi, &mut self.x[..nu]);
                (SolveStatus::Fallback, 0, 0)
            }
        }
    }
}

/// How close to what the rate limit reaches an amplitude band edge counts as that reach: the
/// rate rows then hold u(t+i) to the edge within this, well inside [`FEAS_TOL`].
const BAND_EDGE_TOL: f64 = 0.25 * FEAS_TOL;

/// The amplitude band of each planned input u(t+i), i = 0 … nu−1, narrowed to what the rate
/// limits `[dlo, dhi]` reach from `u_prev` in i+1 moves, so the QP is always feasible: when
/// u(t−1) lies outside `[u_min, u_max]` the band is the point the plan reaches returning as fast
/// as the rate limit allows.
fn reachable_bands(c: Constraints, u_prev: f64, dlo: f64, dhi: f64, nu: usize) -> ([f64; MAX_NU], [f64; MAX_NU]) {
    let (mut lo, mut hi) = ([0.0; MAX_NU], [0.0; MAX_NU]);
    for i in 0..nu {
        let steps = (i + 1) as f64;
        let (reach_lo, reach_hi) = (u_prev + steps * dlo, u_prev + steps * dhi);
        (lo[i], hi[i]) = (c.u_min.max(reach_lo), c.u_max.min(reach_hi));
        if lo[i] > hi[i] {
            let point = if c.u_max < reach_lo { reach_lo } else { reach_hi };
            (lo[i], hi[i]) = (point, point);
        }
    }
    (lo, hi)
}

/// Moves `want` (Δu per sample from `u_prev`) made feasible one at a time: the input each move
/// aims at is clipped into its band `[lo[i], hi[i]]` ([`reachable_bands`]), then the move into
/// the rate limits `[dlo, dhi]`. From anywhere in band i−1, band i lies within one rate step, so
/// every move and every input meets the QP's constraints; moves that already do are kept as
/// they are. `want` all zero gives the greedy start (each input moved just into its band).
pub fn clip_moves(u_prev: f64, want: &[f64], lo: &[f64], hi: &[f64], dlo: f64, dhi: f64, out: &mut [f64]) {
    let mut u = u_prev;
    for i in 0..want.len() {
        let target = (u + want[i]).clamp(lo[i], hi[i]);
        let step = (target - u).clamp(dlo, dhi);
        u += step;
        out[i] = step;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        /// Whatever the moves asked for, the clipped plan meets every constraint of the QP, and
        /// a plan that already did is left alone.
        #[test]
        fn clipped_moves_are_feasible_and_feasible_moves_are_kept(
            u_prev in -20.0..20.0_f64,
            u_min in -10.0..0.0_f64,
            width in 0.1..20.0_f64,
            du_max in 0.05..5.0_f64,
            want in proptest::collection::vec(-30.0..30.0_f64, 1..=MAX_NU),
        ) {
            let c = Constraints { u_min, u_max: u_min + width, du_max };
            let nu = want.len();
            let (lo, hi) = reachable_bands(c, u_prev, -du_max, du_max, nu);
            let mut out = [0.0; MAX_NU];
            clip_moves(u_prev, &want, &lo[..nu], &hi[..nu], -du_max, du_max, &mut out[..nu]);
            let (mut u, mut u_want, mut feasible) = (u_prev, u_prev, true);
            for i in 0..nu {
                prop_assert!(out[i].abs() <= du_max + 1e-12, "move {i}: {}", out[i]);
                u += out[i];
                prop_assert!(u >= lo[i] - 1e-9 && u <= hi[i] + 1e-9, "input {i}: {u} outside [{}, {}]", lo[i], hi[i]);
                u_want += want[i];
                feasible &= want[i].abs() <= du_max && u_want >= lo[i] && u_want <= hi[i];
            }
            if feasible {
                for i in 0..nu {
                    prop_assert!((out[i] - want[i]).abs() < 1e-9, "feasible move {i} changed");
                }
            }
        }
    }

    #[test]
    fn an_amplitude_edge_the_rate_limit_reaches_adds_no_row_even_off_by_round_off() {
        // The shipped inner loop ramping at its rate limit: u(t−1) = 38.80000000000004 after
        // 0.6 steps from 20.2, so two moves reach 40.00000000000004, one ulp past u_max = 40.
        let m = Carima::new(&[1.0, -0.8], &[0.4], 1).unwrap();
        let c = Constraints { u_min: 10.0, u_max: 40.0, du_max: 0.6 };
        let mut gpc = Gpc::new(m, GpcTuning { n1: 1, n2: 4, nu: 2, lambda: 0.5, alpha: 0.0 }, c).unwrap();
        let u_prev = 38.80000000000004;
        assert!(u_prev + 2.0 * 0.6 > 40.0);
        let _ = gpc.solve_constrained(u_prev, -0.6, 0.6);
        assert_eq!(gpc.qp.len(), 4, "rate rows only");
        // Where u_max is nearer than the rate limit's reach (u(t+1): 40.2), its row is there.
        let _ = gpc.solve_constrained(39.0, -0.6, 0.6);
        assert_eq!(gpc.qp.len(), 5, "rate rows and u(t+1) ≤ 40");
    }

    /// The fallback heads for the optimum: with the input inside its limits a greedy start is
    /// no move at all, the clipped optimum moves at the rate limit towards it.
    #[test]
    fn the_clipped_optimum_moves_where_the_greedy_start_does_not() {
        let c = Constraints { u_min: -10.0, u_max: 10.0, du_max: 0.5 };
        let (lo, hi) = reachable_bands(c, 0.0, -0.5, 0.5, 2);
        let mut greedy = [1.0; 2];
        clip_moves(0.0, &[0.0, 0.0], &lo[..2], &hi[..2], -0.5, 0.5, &mut greedy);
        assert_eq!(greedy, [0.0, 0.0]);
        let mut plan = [0.0; 2];
        clip_moves(0.0, &[3.0, 1.0], &lo[..2], &hi[..2], -0.5, 0.5, &mut plan);
        assert_eq!(plan, [0.5, 0.5]);
    }
}
