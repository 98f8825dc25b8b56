//! Exact primal active-set solver for the small, strictly convex QPs of constrained GPC:
//!
//! ```text
//! minimise ½ xᵀ H x + fᵀ x   subject to   A x ≤ b,     H = Hᵀ ≻ 0 (n × n),  A: m × n
//! ```
//!
//! Algorithm 16.3 of Nocedal & Wright (*Numerical Optimization*, 2nd ed.) started from a feasible
//! point. Each equality-constrained sub-problem is solved by the Schur complement on the Cholesky
//! factor of `H` (computed once per model, not per iteration):
//! `S μ = −A_W H⁻¹ g`, `S = A_W H⁻¹ A_Wᵀ`, `p = −H⁻¹ (g + A_Wᵀ μ)` with `g = H x + f`.
//! A constraint whose normal lies in the span of the working set has `aᵀp = 0` and is never
//! added, so the working set stays linearly independent and `S` positive definite.
//!
//! All buffers are sized at construction; [`ActiveSetQp::solve`] does not allocate. The tests
//! check it against the interior-point solver Clarabel.

use super::linalg::{cholesky_in_place, cholesky_solve, lu_solve_in_place};

/// Why a QP could not be solved.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum QpError {
    /// The starting point violates a constraint: the caller must supply a feasible start.
    #[error("starting point violates constraint {0}")]
    InfeasibleStart(usize),
    /// The working set became numerically dependent.
    #[error("working set became degenerate")]
    Degenerate,
    /// No convergence within the iteration limit (cycling).
    #[error("no convergence within {0} iterations")]
    IterationLimit(usize),
}

/// What one solve did.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct QpInfo {
    /// Active-set iterations used.
    pub iterations: usize,
    /// Constraints in the final working set.
    pub active: usize,
}

/// Workspace and constraint store of the active-set solver.
#[derive(Debug, Clone)]
pub struct ActiveSetQp {
    n: usize,
    m_cap: usize,
    m: usize,
    /// Constraint rows, row-major, `m_cap × n`.
    a: Vec<f64>,
    b: Vec<f64>,
    working: super::Reserved<usize>,
    in_working: Vec<bool>,
    g: Vec<f64>,
    v: Vec<f64>,
    z: Vec<f64>,
    s: Vec<f64>,
    mu: Vec<f64>,
    p: Vec<f64>,
    /// The KKT system of a working set, `(n + q)²` of `(2n)²` (see [`ActiveSetQp::kkt_step`]).
    kkt: Vec<f64>,
    kkt_rhs: Vec<f64>,
}

/// Feasibility tolerance on `a_iᵀx ≤ b_i` (absolute, in the problem's units).
pub const FEAS_TOL: f64 = 1e-9;

impl ActiveSetQp {
    /// A solver for `n` variables and at most `m_cap` constraints.
    pub fn new(n: usize, m_cap: usize) -> Self {
        Self {
            n,
            m_cap,
            m: 0,
            a: vec![0.0; m_cap * n],
            b: vec![0.0; m_cap],
            working: super::Reserved::with_capacity(n),
            in_working: vec![false; m_cap],
            g: vec![0.0; n],
            v: vec![0.0; n],
            z: vec![0.0; n * n],
            s: vec![0.0; n * n],
            mu: vec![0.0; n],
            p: vec![0.0; n],
            kkt: vec![0.0; 4 * n * n],
            kkt_rhs: vec![0.0; 2 * n],
        }
    }

    /// Whether the step `p` keeps the working set's constraints: each `|a_Wᵀ p|` within the
    /// round-off the blocking test allows a row (`|a| (1e-10 |p| + 1e-13 |H⁻¹g|)`), over `n`,
    /// so that no row dependent on the working set (a combination of its rows) can block the
    /// step. A step that is none but for round-off (against `xscale` and `H⁻¹g`, as the
    /// stationarity test judges it) is not judged: it is not taken.
    fn stays_on_working_set(&self, q: usize, xscale: f64) -> bool {
        let n = self.n;
        let pnorm = self.p[..n].iter().fold(0.0_f64, |m, v| m.max(v.abs()));
        let vnorm = self.v[..n].iter().fold(0.0_f64, |m, v| m.max(v.abs()));
        if pnorm <= 1e-12 * (xscale + vnorm) {
            return true;
        }
        self.working[..q].iter().all(|&w| {
            let row = &self.a[w * n..(w + 1) * n];
            let anorm = row.iter().fold(0.0_f64, |m, v| m.max(v.abs()));
            self.row_dot(w, &self.p).abs() <= anorm * (1e-10 * pnorm + 1e-13 * vnorm) / n as f64
        })
    }

    /// The step `p` and multipliers `μ` on a working set of `q < n` rows from the KKT system
    ///
    /// ```text
    /// [ H    A_Wᵀ ] [ p ]   [ −g ]
    /// [ A_W   0   ] [ μ ] = [  0 ]
    /// ```
    ///
    /// by LU with partial pivoting: for when `S = A_W H⁻¹ A_Wᵀ` is too ill-conditioned to
    /// factorise (it has `H`'s conditioning; this system's constraint rows are well scaled).
    fn kkt_step(&mut self, h: &[f64], q: usize) -> Result<(), super::linalg::Singular> {
        let n = self.n;
        let m = n + q;
        let k = &mut self.kkt[..m * m];
        k.fill(0.0);
        for r in 0..n {
            k[r * m..r * m + n].copy_from_slice(&h[r * n..(r + 1) * n]);
            for c in 0..q {
                let a = self.a[self.working[c] * n + r];
                k[r * m + n + c] = a;
                k[(n + c) * m + r] = a;
            }
            self.kkt_rhs[r] = -self.g[r];
        }
        self.kkt_rhs[n..m].fill(0.0);
        lu_solve_in_place(k, m, &mut self.kkt_rhs[..m])?;
        self.p[..n].copy_from_slice(&self.kkt_rhs[..n]);
        self.mu[..q].copy_from_slice(&self.kkt_rhs[n..m]);
        Ok(())
    }

    /// Number of variables.
    pub fn n(&self) -> usize {
        self.n
    }

    /// Removes every constraint.
    pub fn clear(&mut self) {
        self.m = 0;
    }

    /// Adds `rowᵀ x ≤ rhs` and returns its index; the row is written through `fill`, which gets
    /// a zeroed slice of length `n`. Returns `None` when `m_cap` constraints are stored already.
    pub fn push(&mut self, rhs: f64, fill: impl FnOnce(&mut [f64])) -> Option<usize> {
        if self.m == self.m_cap {
            return None;
        }
        let i = self.m;
        let row = &mut self.a[i * self.n..(i + 1) * self.n];
        row.fill(0.0);
        fill(row);
        self.b[i] = rhs;
        self.m += 1;
        Some(i)
    }

    /// Number of stored constraints.
    pub fn len(&self) -> usize {
        self.m
    }

    /// Whether no constraint is stored.
    pub fn is_empty(&self) -> bool {
        self.m == 0
    }

    /// Whether constraint `i` is in the final working set of the last solve.
    pub fn is_active(&self, i: usize) -> bool {
        self.in_working.get(i).copied().unwrap_or(false)
    }

    /// Largest violation `max_i (a_iᵀx − b_i)` of the stored constraints (≤ 0 when feasible).
    pub fn max_violation(&self, x: &[f64]) -> f64 {
        (0..self.m).map(|i| self.row_dot(i, x) - self.b[i]).fold(f64::NEG_INFINITY, f64::max)
    }

    fn row_dot(&self, i: usize, x: &[f64]) -> f64 {
        self.a[i * self.n..(i + 1) * self.n].iter().zip(x).map(|(a, x)| a * x).sum()
    }

    /// Puts `x` back on the working set's constraints. The steps leave it off them by round-off
    /// that grows with the conditioning of `H` (up to ~1e-10 at λ → 0 over long horizons), and a
    /// bound missed on the inside by that much costs its multiplier times as much objective. The
    /// least-norm correction `δ = −A_Wᵀ (A_W A_Wᵀ)⁻¹ r`, `r = A_W x − b_W`: `A_W A_Wᵀ` does not
    /// involve `H` (for GPC's 0/±1 rows it is an integer matrix, invertible as the working set is
    /// independent). Kept only if it leaves no row, active or not, violated beyond
    /// [`FEAS_TOL`] and worse than before; a refused factorisation keeps `x` as it was.
    fn polish(&mut self, x: &mut [f64]) {
        let (n, q) = (self.n, self.working.len());
        if q == 0 {
            return;
        }
        self.p.copy_from_slice(x);
        for r in 0..q {
            let wr = self.working[r];
            for c in 0..q {
                let wc = self.working[c];
                self.s[r * q + c] = (0..n).map(|k| self.a[wr * n + k] * self.a[wc * n + k]).sum();
            }
            self.v[r] = self.row_dot(wr, x) - self.b[wr];
        }
        if cholesky_in_place(&mut self.s[..q * q], q).is_err() {
            return;
        }
        cholesky_solve(&self.s[..q * q], q, &mut self.v[..q]);
        for k in 0..n {
            x[k] -= (0..q).map(|c| self.a[self.working[c] * n + k] * self.v[c]).sum::<f64>();
        }
        // The answer before the polish (`p`) is read only when the polished one is out of
        // tolerance: the common path checks the rows once.
        let after = self.max_violation(x);
        if after > FEAS_TOL && after > self.max_violation(&self.p) {
            x.copy_from_slice(&self.p);
        }
    }

    /// Solves the QP for `H` (row-major), its Cholesky factor `l` (from
    /// [`cholesky_in_place`](super::linalg::cholesky_in_place)) and `f`. `x` holds a feasible
    /// start on entry and the minimiser on return.
    pub fn solve(&mut self, h: &[f64], l: &[f64], f: &[f64], x: &mut [f64]) -> Result<QpInfo, QpError> {
        let n = self.n;
        for i in 0..self.m {
            if self.row_dot(i, x) - self.b[i] > FEAS_TOL {
                return Err(QpError::InfeasibleStart(i));
            }
        }
        self.working.clear();
        self.in_working[..self.m].fill(false);
        let max_iter = 4 * (self.m + n) + 10;
        let xscale = 1.0 + x.iter().fold(0.0_f64, |a, v| a.max(v.abs()));
        let mut at_minimiser = false;
        for iter in 1..=max_iter {
            // g = H x + f, v = H⁻¹ g
            for r in 0..n {
                self.g[r] = f[r] + (0..n).map(|c| h[r * n + c] * x[c]).sum::<f64>();
            }
            self.v.copy_from_slice(&self.g);
            cholesky_solve(l, n, &mut self.v);
            let q = self.working.len();
            if q == n {
                // As many independent constraints as variables: x is their vertex, the step is
                // none, and the multipliers solve A_Wᵀ μ = −g directly. Through S = A_W H⁻¹ A_Wᵀ
                // (below) they would carry H's conditioning, which small λ and long horizons
                // make too poor to factorise; A_W's rows are the problem's own, well scaled.
                for r in 0..n {
                    for c in 0..n {
                        self.s[r * n + c] = self.a[self.working[c] * n + r];
                    }
                    self.mu[r] = -self.g[r];
                }
                if lu_solve_in_place(&mut self.s[..n * n], n, &mut self.mu[..n]).is_err() {
                    return Err(QpError::Degenerate);
                }
                self.p[..n].fill(0.0);
            } else if q > 0 {
                // z_c = H⁻¹ a_{W[c]} stored as column c of an n × q block (row-major n × n).
                for c in 0..q {
                    let wi = self.working[c];
                    self.p.copy_from_slice(&self.a[wi * n..(wi + 1) * n]);
                    cholesky_solve(l, n, &mut self.p);
                    for r in 0..n {
                        self.z[r * n + c] = self.p[r];
                    }
                }
                for r in 0..q {
                    let wr = self.working[r];
                    for c in 0..q {
                        let dot: f64 = (0..n).map(|k| self.a[wr * n + k] * self.z[k * n + c]).sum();
                        self.s[r * q + c] = dot;
                    }
                    self.mu[r] = -(0..n).map(|k| self.a[wr * n + k] * self.v[k]).sum::<f64>();
                }
                // Symmetrise against round-off before factorising.
                for r in 0..q {
                    for c in (r + 1)..q {
                        let avg = 0.5 * (self.s[r * q + c] + self.s[c * q + r]);
                        self.s[r * q + c] = avg;
                        self.s[c * q + r] = avg;
                    }
                }
                let via_s = cholesky_in_place(&mut self.s[..q * q], q).is_ok();
                if via_s {
                    cholesky_solve(&self.s[..q * q], q, &mut self.mu[..q]);
                    for r in 0..n {
                        let zmu: f64 = (0..q).map(|c| self.z[r * n + c] * self.mu[c]).sum();
                        self.p[r] = -(self.v[r] + zmu);
                    }
                }
                // S carries H's conditioning (small λ, long horizons): when it cannot be
                // factorised, or the step it gave leaves the working set (A_W p ≠ 0 beyond
                // round-off, so a constraint dependent on the working set could block it), the
                // step and the multipliers come from the KKT system itself, which does not
                // invert H.
                if (!via_s || !self.stays_on_working_set(q, xscale)) && self.kkt_step(h, q).is_err() {
                    return Err(QpError::Degenerate);
                }
            } else {
                for r in 0..n {
                    self.p[r] = -self.v[r];
                }
            }
            // Two cases where the step on the working set is none, and `p` is zero but for
            // round-off, which grows with the conditioning of H and S (small λ, long horizons)
            // and must not be taken for a direction: n independent constraints in the working
            // set, and an x that is the working set's minimiser already because the last step was
            // taken in full (no constraint blocked it). Otherwise the step is judged against the
            // scale of x and of the unconstrained step H⁻¹g it was computed from.
            if q == n || at_minimiser {
                self.p[..n].fill(0.0);
            }
            let pnorm = self.p.iter().fold(0.0_f64, |a, v| a.max(v.abs()));
            let vnorm = self.v.iter().fold(0.0_f64, |a, v| a.max(v.abs()));
            if pnorm <= 1e-12 * (xscale + vnorm) {
                // Stationary on the working set: check the multipliers.
                let mut worst = None;
                let mut worst_mu = -1e-12;
                for c in 0..q {
                    if self.mu[c] < worst_mu {
                        worst_mu = self.mu[c];
                        worst = Some(c);
                    }
                }
                match worst {
                    None => {
                        self.polish(x);
                        return Ok(QpInfo { iterations: iter, active: q });
                    }
                    Some(c) => {
                        let idx = self.working.remove(c);
                        self.in_working[idx] = false;
                        at_minimiser = false;
                    }
                }
            } else {
                let mut alpha = 1.0;
                let mut blocking = None;
                for i in 0..self.m {
                    if self.in_working[i] {
                        continue;
                    }
                    let ap = self.row_dot(i, &self.p);
                    // Relative test: a row in the span of the working set has aᵢᵀp = 0 up to
                    // round-off, and must not block (adding it would make the working set
                    // linearly dependent). The round-off scales with the step and with H⁻¹g,
                    // which `p` was computed from (large for small λ); a row outside the span
                    // skipped under this line can be crossed by at most that round-off, far
                    // below FEAS_TOL at GPC sizes (the property tests assert the bounds).
                    let anorm = self.a[i * n..(i + 1) * n].iter().fold(0.0_f64, |m, v| m.max(v.abs()));
                    let round_off = anorm * (1e-10 * pnorm + 1e-13 * vnorm);
                    if ap > round_off && ap > 1e-14 {
                        let slack = (self.b[i] - self.row_dot(i, x)).max(0.0);
                        let ai = slack / ap;
                        if ai < alpha {
                            alpha = ai;
                            blocking = Some(i);
                        }
                    }
                }
                for r in 0..n {
                    x[r] += alpha * self.p[r];
                }
                at_minimiser = blocking.is_none();
                if let Some(i) = blocking {
                    // Not reached while a full working set takes no step; kept so that the
                    // working set can never outgrow its buffers.
                    if self.working.len() == n {
                        return Err(QpError::Degenerate);
                    }
                    self.working.push(i);
                    self.in_working[i] = true;
                }
            }
        }
        Err(QpError::IterationLimit(max_iter))
    }
}
