//! The active-set solver against the interior-point solver Clarabel on random strictly convex
//! QPs of GPC size and shape.

use clarabel::algebra::CscMatrix;
use clarabel::solver::{DefaultSettings, DefaultSolver, IPSolver, SolverStatus, SupportedConeT};
use filmline::control::linalg::cholesky_in_place;
use filmline::control::qp::ActiveSetQp;
use proptest::prelude::*;

fn clarabel_solve(n: usize, h: &[f64], f: &[f64], rows: &[Vec<f64>], b: &[f64]) -> Vec<f64> {
    // Clarabel takes the upper triangle of P.
    let p: Vec<Vec<f64>> = (0..n).map(|r| (0..n).map(|c| if c >= r { h[r * n + c] } else { 0.0 }).collect()).collect();
    let p = CscMatrix::from(&p);
    let a = CscMatrix::from(rows);
    let cones = [SupportedConeT::NonnegativeConeT(b.len())];
    let settings = DefaultSettings {
        verbose: false,
        tol_gap_abs: 1e-11,
        tol_gap_rel: 1e-11,
        tol_feas: 1e-11,
        ..Default::default()
    };
    let mut s = DefaultSolver::new(&p, f, &a, b, &cones, settings).unwrap();
    s.solve();
    assert!(matches!(s.solution.status, SolverStatus::Solved | SolverStatus::AlmostSolved), "{:?}", s.solution.status);
    s.solution.x.clone()
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(200))]

    #[test]
    fn matches_clarabel(
        n in 1usize..=5,
        seed_m in prop::collection::vec(-1.0f64..1.0, 25),
        f in prop::collection::vec(-5.0f64..5.0, 5),
        du_max in 0.05f64..1.0,
        u_prev in -1.0f64..1.0,
        u_max in 0.0f64..2.0,
    ) {
        // H = MᵀM + 0.1 I, GPC-shaped constraints: |x_i| ≤ du_max, −2 ≤ u_prev + Σ_{k≤i} x_k ≤ u_max + 1.
        let mut h = vec![0.0; n * n];
        for r in 0..n {
            for c in 0..n {
                h[r * n + c] = (0..5).map(|k| seed_m[k * 5 + r] * seed_m[k * 5 + c]).sum::<f64>() + if r == c { 0.1 } else { 0.0 };
            }
        }
        let hi = u_max + 1.0;
        let mut rows = Vec::new();
        let mut b = Vec::new();
        for i in 0..n {
            let mut r = vec![0.0; n]; r[i] = 1.0; rows.push(r); b.push(du_max);
            let mut r = vec![0.0; n]; r[i] = -1.0; rows.push(r); b.push(du_max);
            let r: Vec<f64> = (0..n).map(|k| if k <= i { 1.0 } else { 0.0 }).collect(); rows.push(r); b.push(hi - u_prev);
            let r: Vec<f64> = (0..n).map(|k| if k <= i { -1.0 } else { 0.0 }).collect(); rows.push(r); b.push(u_prev + 2.0);
        }
        let mut qp = ActiveSetQp::new(n, rows.len());
        for (r, bi) in rows.iter().zip(&b) {
            qp.push(*bi, |dst| dst.copy_from_slice(r)).unwrap();
        }
        let mut l = h.clone();
        cholesky_in_place(&mut l, n).unwrap();
        let mut x = vec![0.0; n]; // feasible: u_prev ∈ [−1, 1] ⊂ [−2, u_max + 1]
        qp.solve(&h, &l, &f[..n], &mut x).unwrap();
        let want = clarabel_solve(n, &h, &f[..n], &rows, &b);
        for (a, w) in x.iter().zip(&want) {
            prop_assert!((a - w).abs() < 1e-6, "active set {x:?} vs clarabel {want:?}");
        }
        prop_assert!(qp.max_violation(&x) <= 1e-9);
    }
}
