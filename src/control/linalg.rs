//! Small dense linear algebra on pre-allocated, row-major buffers.
//!
//! The GPC and QP hot paths factorise matrices of order `Nu` (2 in the paper's tuning) on every
//! adaptive step. nalgebra's `Cholesky::new` consumes its matrix, so using it per step would mean
//! one allocation per factorisation; these helpers factorise in place instead. The Cholesky
//! helpers take symmetric matrices, so row- versus column-major storage does not matter for
//! their input; [`lu_solve_in_place`] takes a general one, row-major.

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

/// The matrix handed to [`lu_solve_in_place`] was (numerically) singular.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("matrix is singular (column {column})")]
pub struct Singular {
    /// Column whose pivot vanished.
    pub column: usize,
}

/// Solves the general `n × n` system `A x = b` in place by Gaussian elimination with partial
/// pivoting: `a` (row-major) is overwritten, `b` becomes `x`. A pivot below `1e-12` of the
/// largest entry of `A` counts as singular.
pub fn lu_solve_in_place(a: &mut [f64], n: usize, b: &mut [f64]) -> Result<(), Singular> {
    let scale = a[..n * n].iter().fold(0.0_f64, |m, v| m.max(v.abs()));
    for col in 0..n {
        let (pivot_row, pivot) = (col..n)
            .map(|r| (r, a[r * n + col].abs()))
            .fold((col, -1.0), |best, c| if c.1 > best.1 { c } else { best });
        if !(pivot > PIVOT_EPS * scale) {
            return Err(Singular { column: col });
        }
        if pivot_row != col {
            for k in 0..n {
                a.swap(col * n + k, pivot_row * n + k);
            }
            b.swap(col, pivot_row);
        }
        for r in (col + 1)..n {
            let f = a[r * n + col] / a[col * n + col];
            if f != 0.0 {
                for k in col..n {
                    a[r * n + k] -= f * a[col * n + k];
                }
                b[r] -= f * b[col];
            }
        }
    }
    for i in (0..n).rev() {
        let mut s = b[i];
        for k in (i + 1)..n {
            s -= a[i * n + k] * b[k];
        }
        b[i] = s / a[i * n + i];
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    #[test]
    fn solves_a_general_system_with_pivoting_and_refuses_a_singular_one() {
        // A zero in the first pivot position: solvable only with a row swap.
        let a0 = [0.0, 1.0, 1.0, 1.0, 1.0, 0.0, 1.0, 0.0, 0.0];
        let x = [2.0, -1.0, 3.0];
        let mut b = [0.0; 3];
        for r in 0..3 {
            b[r] = (0..3).map(|c| a0[r * 3 + c] * x[c]).sum();
        }
        let mut a = a0;
        lu_solve_in_place(&mut a, 3, &mut b).unwrap();
        for k in 0..3 {
            assert_relative_eq!(b[k], x[k], epsilon = 1e-12);
        }
        let mut a = [1.0, 2.0, 2.0, 4.0];
        assert_eq!(lu_solve_in_place(&mut a, 2, &mut [1.0, 2.0]), Err(Singular { column: 1 }));
    }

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
