//! The active-set solver against the interior-point solver Clarabel on random strictly convex
//! QPs of GPC size and shape.

use clarabel::algebra::CscMatrix;
use clarabel::solver::{DefaultSettings, DefaultSolver, IPSolver, SolverStatus, SupportedConeT};
use filmline::control::linalg::cholesky_in_place;
use filmline::control::qp::ActiveSetQp;
use proptest::prelude::*;

pub(crate) fn clarabel_solve(n: usize, h: &[f64], f: &[f64], rows: &[Vec<f64>], b: &[f64]) -> Vec<f64> {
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

/// GPC-shaped rows for `n` moves, per move i: `Δu_i ≤ du_max`, `−Δu_i ≤ du_max` and, with
/// `amplitude = (up, down)`, `Σ_{k≤i} Δu_k ≤ up`, `−Σ_{k≤i} Δu_k ≤ down`.
pub(crate) fn gpc_rows(n: usize, du_max: f64, amplitude: Option<(f64, f64)>) -> (Vec<Vec<f64>>, Vec<f64>) {
    let (mut rows, mut b) = (Vec::new(), Vec::new());
    for i in 0..n {
        for sign in [1.0, -1.0] {
            let mut r = vec![0.0; n];
            r[i] = sign;
            rows.push(r);
            b.push(du_max);
        }
        if let Some((up, down)) = amplitude {
            for (sign, rhs) in [(1.0, up), (-1.0, down)] {
                rows.push((0..n).map(|k| if k <= i { sign } else { 0.0 }).collect());
                b.push(rhs);
            }
        }
    }
    (rows, b)
}

/// A solver holding `rows`ᵀx ≤ `b`.
fn stored(n: usize, rows: &[Vec<f64>], b: &[f64]) -> ActiveSetQp {
    let mut qp = ActiveSetQp::new(n, rows.len());
    for (r, bi) in rows.iter().zip(b) {
        qp.push(*bi, |dst| dst.copy_from_slice(r)).unwrap();
    }
    qp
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
        let (rows, b) = gpc_rows(n, du_max, Some((u_max + 1.0 - u_prev, u_prev + 2.0)));
        let mut qp = stored(n, &rows, &b);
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

/// ½xᵀHx + fᵀx.
pub(crate) fn objective(n: usize, h: &[f64], f: &[f64], x: &[f64]) -> f64 {
    let quad: f64 = (0..n).map(|r| (0..n).map(|c| x[r] * h[r * n + c] * x[c]).sum::<f64>()).sum();
    0.5 * quad + (0..n).map(|r| f[r] * x[r]).sum::<f64>()
}

/// One of GPC's own QPs, H = GᵀG + λI from the step response s_k of
/// (b0 + b1 z⁻¹) z⁻¹ / ((1 − p1 z⁻¹)(1 − p2 z⁻¹)) over `horizon` (G[i][j] = s_{i−j}), under the
/// rate and amplitude rows of `n` moves from `u_prev` in ±0.5: solved, feasible to 1e-9, and its
/// objective within 1e-9 relative of Clarabel's.
fn gpc_shaped_case_matches_clarabel(
    n: usize,
    (p1, p2, b0, b1): (f64, f64, f64, f64),
    horizon: usize,
    lambda: f64,
    f: &[f64],
    du_max: f64,
    u_prev: f64,
) -> Result<(), TestCaseError> {
    let (a1, a2) = (p1 + p2, -p1 * p2);
    let mut y = vec![0.0_f64; horizon + 2];
    for k in 1..horizon + 2 {
        let ym2 = if k >= 2 { y[k - 2] } else { 0.0 };
        let u1 = if k >= 2 { b1 } else { 0.0 };
        y[k] = a1 * y[k - 1] + a2 * ym2 + b0 + u1;
    }
    let s = &y[1..];
    let mut h = vec![0.0; n * n];
    for r in 0..n {
        for c in 0..n {
            let gg: f64 = (r.max(c)..horizon).map(|i| s[i - r] * s[i - c]).sum();
            h[r * n + c] = gg + if r == c { lambda } else { 0.0 };
        }
    }
    let mut l = h.clone();
    // Numerically singular: GPC's design refuses such a model. A rejected case, counted (and
    // capped by proptest), not a pass.
    prop_assume!(cholesky_in_place(&mut l, n).is_ok(), "H not positive definite");
    let (rows, b) = gpc_rows(n, du_max, Some((0.5 - u_prev, u_prev + 0.5)));
    let mut qp = stored(n, &rows, &b);
    let mut x = vec![0.0; n]; // feasible: |u_prev| ≤ 0.5
    let info = qp.solve(&h, &l, &f[..n], &mut x);
    prop_assert!(info.is_ok(), "{info:?}");
    prop_assert!(qp.max_violation(&x) <= 1e-9, "violation {}", qp.max_violation(&x));
    let want = clarabel_solve(n, &h, &f[..n], &rows, &b);
    let (ours, theirs) = (objective(n, &h, &f[..n], &x), objective(n, &h, &f[..n], &want));
    prop_assert!(
        ours <= theirs + 1e-9 * (1.0 + theirs.abs()),
        "objective {ours} vs clarabel {theirs}: {x:?} vs {want:?}"
    );
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(300))]

    /// GPC's own ill-conditioned Hessians, H = GᵀG + λI from the step response of a slow plant
    /// over a long horizon with almost no move weighting (condition numbers up to ~10⁸), under
    /// rate and amplitude rows: the active-set plan is feasible and as good as Clarabel's (its
    /// objective within 1e-9 relative: a bound met to ~1e-11 moves it by about that much here).
    #[test]
    fn matches_clarabel_when_ill_conditioned(
        n in 2usize..=5,
        p1 in 0.85f64..0.97,
        p2 in 0.0f64..0.5,
        b0 in 0.05f64..0.3,
        b1 in 0.0f64..0.3,
        horizon in 25usize..40,
        lambda in 0.0f64..1e-2,
        f in prop::collection::vec(-300.0f64..300.0, 5),
        du_max in 0.005f64..0.05,
        u_prev in -0.5f64..0.5,
    ) {
        gpc_shaped_case_matches_clarabel(n, (p1, p2, b0, b1), horizon, lambda, &f, du_max, u_prev)?;
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(200))]

    /// The same with six to ten moves and λ below 1e-4, where the working set fills and its
    /// multipliers come from A_Wᵀ μ = −g (H's conditioning kept out of them): still feasible and
    /// as good as Clarabel's. (The KKT step is checked against Clarabel on GPC's own closed-loop
    /// problems, in `gpc_props`.)
    #[test]
    fn matches_clarabel_with_many_moves_and_almost_no_move_weighting(
        n in 6usize..=10,
        p1 in 0.85f64..0.97,
        p2 in 0.0f64..0.5,
        b0 in 0.05f64..0.3,
        b1 in 0.0f64..0.3,
        horizon in 25usize..40,
        lambda in 0.0f64..1e-4,
        f in prop::collection::vec(-300.0f64..300.0, 10),
        du_max in 0.005f64..0.05,
        u_prev in -0.5f64..0.5,
    ) {
        gpc_shaped_case_matches_clarabel(n, (p1, p2, b0, b1), horizon, lambda, &f, du_max, u_prev)?;
    }
}

/// A QP that a GPC property run set up (five moves, λ = 0, only the rate rows) and on which the
/// solver used to cycle to its iteration limit: after a full step the round-off left in the next
/// step (~1e-12, cond H ≈ 3·10⁶) was taken for a direction, again and again.
#[test]
fn a_full_step_ends_at_the_working_sets_minimiser() {
    #[rustfmt::skip]
    let h = [
        4805.606309684327, 4675.503945207954, 4539.820774662322, 4398.933897538873, 4253.3096749417655,
        4675.503945207954, 4553.473228740186, 4425.7346567532595, 4292.537053601792, 4154.26379222444,
        4539.820774662322, 4425.7346567532595, 4306.045571799822, 4180.769264570546, 4050.160774052582,
        4398.933897538873, 4292.537053601792, 4180.769264570546, 4063.5179412621637, 3940.804981233094,
        4253.3096749417655, 4154.26379222444, 4050.160774052582, 3940.804981233094, 3826.089912340256,
    ];
    let f = [-237.76585583019676, -231.3278500909913, -224.60964899728344, -217.63299775166763, -210.42207620766277];
    let du_max = 0.04656670881082881;
    let n = 5;
    let (rows, b) = gpc_rows(n, du_max, None);
    let mut qp = stored(n, &rows, &b);
    let mut l = h.to_vec();
    cholesky_in_place(&mut l, n).unwrap();
    let mut x = vec![0.0; n];
    let info = qp.solve(&h, &l, &f, &mut x).expect("solves");
    // The optimum has one bound active: Δu(t+1) at the rate limit.
    assert_eq!(info.active, 1);
    assert!(qp.is_active(2), "Δu(t+1) ≤ du_max active");
    let want = clarabel_solve(n, &h, &f, &rows, &b);
    for (a, w) in x.iter().zip(&want) {
        assert!((a - w).abs() < 1e-6, "active set {x:?} vs clarabel {want:?}");
    }
}
