//! Small dense linear algebra on pre-allocated, row-major buffers.
//!
//! The GPC and QP hot paths factorise matrices of order `Nu` (2 in the paper's tuning) on every
//! adaptive step. nalgebra's `Cholesky::new` consumes its matrix, so using it per step would mean
//! one allocation per factorisation; these helpers factorise in place instead. Matrices here are
//! symmetric, so row- versus column-major storage does not matter for the input.

/// The matrix handed to [`cholesky_in_place`] was not (numerically) positive definite.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("matrix is not positive definite (pivot {pivot})")]
pub struct NotPositiveDefinite {
    /// Row at which the factorisation broke down.
    pub pivot: usize,
}

/// Relative pivot threshold below which a matrix counts as singular.
const PIVOT_EPS: f64 = 1e-12;

/// Factorises the symmetric positive definite `n × n` matrix in `a` (row-major) as `L Lᵀ`,
/// leaving `L` in the lower triangle (the strict upper triangle is zeroed).
///
/// A pivot that is non-finite or below `PIVOT_EPS · max|a_ii|` is reported as an error.
pub fn cholesky_in_place(a: &mut [f64], n: usize) -> Result<(), NotPositiveDefinite> {
    debug_assert!(a.len() >= n * n);
    // Relative to the matrix's own scale only: a design in engineering units (a gain of 1e-7)
    // is as well posed as the same one in percent.
    let scale = (0..n).map(|i| a[i * n + i].abs()).fold(0.0_f64, f64::max);
    for j in 0..n {
        let mut d = a[j * n + j];
        for k in 0..j {
            d -= a[j * n + k] * a[j * n + k];
        }
        if !d.is_finite() || d <= PIVOT_EPS * scale {
            return Err(NotPositiveDefinite { pivot: j });
        }
        let ljj = d.sqrt();
        a[j * n + j] = ljj;
        for i in (j + 1)..n {
            let mut s = a[i * n + j];
            for k in 0..j {
                s -= a[i * n + k] * a[j * n + k];
            }
            a[i * n + j] = s / ljj;
        }
        for i in (j + 1)..n {
            a[j * n + i] = 0.0;
        }
    }
    Ok(())
}

/// Solves `L Lᵀ x = b` in place, with `L` as left by [`cholesky_in_place`].
pub fn cholesky_solve(l: &[f64], n: usize, b: &mut [f64]) {
    // Forward: L z = b.
    for i in 0..n {
        let mut s = b[i];
        for k in 0..i {
            s -= l[i * n + k] * b[k];
        }
        b[i] = s / l[i * n + i];
    }
    // Backward: Lᵀ x = z.
    for i in (0..n).rev() {
        let mut s = b[i];
        for k in (i + 1)..n {
            s -= l[k * n + i] * b[k];
        }
        b[i] = s / l[i * n + i];
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    #[test]
    fn solves_a_spd_system() {
        let mut a = [4.0, 2.0, 0.6, 2.0, 5.0, 1.0, 0.6, 1.0, 3.0];
        let orig = a;
        cholesky_in_place(&mut a, 3).expect("spd");
        let mut x = [1.0, 2.0, 3.0];
        cholesky_solve(&a, 3, &mut x);
        for i in 0..3 {
            let ax: f64 = (0..3).map(|k| orig[i * 3 + k] * x[k]).sum();
            assert_relative_eq!(ax, [1.0, 2.0, 3.0][i], epsilon = 1e-12);
        }
    }

    #[test]
    fn rejects_singular_and_nan() {
        let mut a = [1.0, 1.0, 1.0, 1.0];
        assert_eq!(cholesky_in_place(&mut a, 2), Err(NotPositiveDefinite { pivot: 1 }));
        let mut b = [f64::NAN, 0.0, 0.0, 1.0];
        assert!(cholesky_in_place(&mut b, 2).is_err());
    }
}
