//! CARIMA model `A(q⁻¹) y(t) = q⁻ᵈ B(q⁻¹) u(t) + T(q⁻¹) ξ(t) / Δ`.
//!
//! Coefficient convention (see the [module root](super)): `A = [1, a1 … a_na]`,
//! `B = [b0 … b_{nb−1}]` (`nb` counts the B coefficients), delay `d ≥ 1` samples, so that
//!
//! ```text
//! y(t) + a1 y(t−1) + … + a_na y(t−na) = b0 u(t−d) + b1 u(t−d−1) + … + b_{nb−1} u(t−d−nb+1)
//! ```
//!
//! `T = [1, t1 … t_nt]` is the optional noise (T-filter) polynomial, `[1]` by default.

use super::ControlError;

/// Largest `na` accepted (order of A).
pub const MAX_NA: usize = 8;
/// Largest `nb` accepted (number of B coefficients).
pub const MAX_NB: usize = 8;
/// Largest dead time in samples.
pub const MAX_DELAY: usize = 64;
/// Largest order of the T-filter polynomial.
pub const MAX_NT: usize = 4;

/// A validated CARIMA model. Construction checks every coefficient; the coefficient vectors
/// keep their length for the model's lifetime, so [`Carima::set_coefficients`] never allocates.
#[derive(Debug, Clone, PartialEq)]
pub struct Carima {
    a: Vec<f64>,
    b: Vec<f64>,
    delay: usize,
    t: Vec<f64>,
}

impl Carima {
    /// Builds a model from `a = [1, a1 …]`, `b = [b0 …]` and the delay `d ≥ 1`.
    pub fn new(a: &[f64], b: &[f64], delay: usize) -> Result<Self, ControlError> {
        validate_monic("a", a, MAX_NA)?;
        if b.is_empty() || b.len() > MAX_NB {
            return Err(ControlError::invalid("b", format!("needs 1..={MAX_NB} coefficients")));
        }
        if let Some(i) = b.iter().position(|v| !v.is_finite()) {
            return Err(ControlError::invalid("b", format!("coefficient b{i} is not finite")));
        }
        if b.iter().all(|v| *v == 0.0) {
            return Err(ControlError::invalid("b", "all coefficients are zero: no input effect"));
        }
        if !(1..=MAX_DELAY).contains(&delay) {
            return Err(ControlError::invalid("delay", format!("must be in 1..={MAX_DELAY}")));
        }
        Ok(Self { a: a.to_vec(), b: b.to_vec(), delay, t: vec![1.0] })
    }

    /// Returns the model with the T-filter polynomial `t = [1, t1 …]`, which must be stable.
    pub fn with_t_filter(mut self, t: &[f64]) -> Result<Self, ControlError> {
        validate_monic("t", t, MAX_NT)?;
        if !is_stable(t, 1.0) {
            return Err(ControlError::invalid("t", "T-filter polynomial must have all roots inside the unit circle"));
        }
        self.t = t.to_vec();
        Ok(self)
    }

    /// `A = [1, a1 … a_na]`.
    pub fn a(&self) -> &[f64] {
        &self.a
    }
    /// `B = [b0 … b_{nb−1}]`.
    pub fn b(&self) -> &[f64] {
        &self.b
    }
    /// Dead time `d` in samples.
    pub fn delay(&self) -> usize {
        self.delay
    }
    /// T-filter polynomial `[1, t1 …]`.
    pub fn t(&self) -> &[f64] {
        &self.t
    }
    /// `na`, the order of A.
    pub fn na(&self) -> usize {
        self.a.len() - 1
    }
    /// `nb`, the number of B coefficients.
    pub fn nb(&self) -> usize {
        self.b.len()
    }

    /// Overwrites `a1 … a_na` and `b0 … b_{nb−1}` in place (same orders, no allocation).
    /// The caller is responsible for having checked the values (see `rls::ModelChecks`).
    pub fn set_coefficients(&mut self, a_tail: &[f64], b: &[f64]) -> Result<(), ControlError> {
        if a_tail.len() != self.na() || b.len() != self.nb() {
            return Err(ControlError::invalid("model", "coefficient count differs from the model orders"));
        }
        if a_tail.iter().chain(b).any(|v| !v.is_finite()) {
            return Err(ControlError::invalid("model", "coefficients must be finite"));
        }
        self.a[1..].copy_from_slice(a_tail);
        self.b.copy_from_slice(b);
        Ok(())
    }

    /// Whether `other` has the same orders and delay (so it can be copied in without allocating).
    pub fn same_structure(&self, other: &Carima) -> bool {
        self.a.len() == other.a.len() && self.b.len() == other.b.len() && self.delay == other.delay
    }

    /// Steady-state gain `B(1) / A(1)`, or `None` when `A(1) ≈ 0` (integrating model).
    pub fn steady_state_gain(&self) -> Option<f64> {
        let a1: f64 = self.a.iter().sum();
        let b1: f64 = self.b.iter().sum();
        if a1.abs() < 1e-9 { None } else { Some(b1 / a1) }
    }

    /// Whether every root of `A(z) = z^na + a1 z^(na−1) + …` lies strictly inside the circle of
    /// radius `radius` (use `1.0` for plain stability, e.g. `0.995` for a margin).
    pub fn is_stable(&self, radius: f64) -> bool {
        is_stable(&self.a, radius)
    }

    /// Step response `g_k`, `k = 1 … out.len()`: `y(k)` after a unit step of `u` at time 0 from
    /// rest, written to `out[k − 1]`. `g_k = 0` for `k < d`. Does not allocate.
    pub fn step_response(&self, out: &mut [f64]) {
        let na = self.na();
        for k in 1..=out.len() {
            let mut acc = 0.0;
            for (j, bj) in self.b.iter().enumerate() {
                // u(k − d − j) = 1 when k − d − j ≥ 0.
                if k >= self.delay + j {
                    acc += bj;
                }
            }
            for i in 1..=na.min(k - 1) {
                acc -= self.a[i] * out[k - i - 1];
            }
            out[k - 1] = acc;
        }
    }
}

fn validate_monic(field: &'static str, p: &[f64], max_order: usize) -> Result<(), ControlError> {
    if p.is_empty() || p.len() > max_order + 1 {
        return Err(ControlError::invalid(field, format!("needs 1..={} coefficients (leading 1)", max_order + 1)));
    }
    if p[0] != 1.0 {
        return Err(ControlError::invalid(field, "leading coefficient must be 1 (monic polynomial)"));
    }
    if let Some(i) = p.iter().position(|v| !v.is_finite()) {
        return Err(ControlError::invalid(field, format!("coefficient {field}{i} is not finite")));
    }
    Ok(())
}

/// Schur–Cohn (Jury) test: are all roots of `p(z) = z^n + p1 z^(n−1) + … + pn` inside the circle
/// of radius `radius`? `p = [1, p1 … pn]`, `n ≤ MAX_NA`. No allocation.
pub fn is_stable(p: &[f64], radius: f64) -> bool {
    let Some(n) = p.len().checked_sub(1) else {
        return false;
    };
    if n == 0 {
        return true;
    }
    if n > MAX_NA || !(radius > 0.0) {
        return false;
    }
    // Roots of p inside |z| < r  ⇔  roots of p(r w) inside |w| < 1; p(r w) ∝ Σ p_i r^(−i) w^(n−i).
    let mut c = [0.0_f64; MAX_NA + 1];
    let mut scale = 1.0;
    for (i, v) in p.iter().enumerate() {
        c[i] = v * scale;
        scale /= radius;
    }
    let mut next = [0.0_f64; MAX_NA + 1];
    schur_cohn_unit(&mut c[..=n], &mut next[..=n])
}

/// The Schur–Cohn recursion itself: are all roots of `c[0] z^n + c[1] z^(n−1) + … + c[n]` strictly
/// inside the unit circle? `c` is overwritten, `next` (as long as `c`) is scratch. No allocation;
/// [`is_stable`] and the margins' [`roots_inside`](super::robust::roots_inside) both run it.
pub fn schur_cohn_unit(c: &mut [f64], next: &mut [f64]) -> bool {
    let mut deg = c.len().saturating_sub(1);
    while deg > 0 {
        if !c[..=deg].iter().all(|v| v.is_finite()) || c[0] == 0.0 {
            return false;
        }
        let k = c[deg] / c[0];
        if k.abs() >= 1.0 {
            return false;
        }
        let den = 1.0 - k * k;
        for i in 0..deg {
            next[i] = (c[i] - k * c[deg - i]) / den;
        }
        c[..deg].copy_from_slice(&next[..deg]);
        deg -= 1;
    }
    true
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    #[test]
    fn tv1_step_response() {
        // y(k) = 0.8 y(k−1) + 0.4 u(k−2)
        let m = Carima::new(&[1.0, -0.8], &[0.4], 2).expect("valid");
        let mut g = [0.0; 4];
        m.step_response(&mut g);
        for (gk, want) in g.iter().zip([0.0, 0.4, 0.72, 0.976]) {
            assert_relative_eq!(*gk, want, epsilon = 1e-12);
        }
        assert_relative_eq!(m.steady_state_gain().expect("gain"), 2.0, epsilon = 1e-12);
    }

    #[test]
    fn stability_test_matches_known_roots() {
        assert!(is_stable(&[1.0, -1.5, 0.7], 1.0)); // |roots| = sqrt(0.7)
        assert!(!is_stable(&[1.0, -1.5, 0.7], 0.8));
        assert!(!is_stable(&[1.0, -2.0, 1.0], 1.0)); // double root at 1
        assert!(!is_stable(&[1.0, 0.5, -0.6], 1.0)); // roots 0.56, −1.06
        assert!(is_stable(&[1.0], 1.0));
    }

    #[test]
    fn rejects_bad_models_naming_the_field() {
        let e = Carima::new(&[2.0, 1.0], &[1.0], 1).unwrap_err();
        assert_eq!(e.field(), Some("a"));
        let e = Carima::new(&[1.0], &[f64::NAN], 1).unwrap_err();
        assert_eq!(e.field(), Some("b"));
        let e = Carima::new(&[1.0], &[1.0], 0).unwrap_err();
        assert_eq!(e.field(), Some("delay"));
        let e = Carima::new(&[1.0], &[1.0], 1).and_then(|m| m.with_t_filter(&[1.0, -1.2])).unwrap_err();
        assert_eq!(e.field(), Some("t"));
    }
}
