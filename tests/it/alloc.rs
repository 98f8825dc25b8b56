//! No allocation in the per-step path once a controller is built.
//!
//! A counting global allocator counts allocations *of the current thread only*, so tests running
//! in parallel on other threads do not disturb the count.
#![allow(unsafe_code)] // GlobalAlloc is an unsafe trait; this impl only forwards to System.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

struct Counting;

thread_local! {
    static ALLOCS: Cell<u64> = const { Cell::new(0) };
}

// SAFETY: forwards every call to the system allocator unchanged; the counter is a const-init
// thread-local `Cell` that never allocates.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let _ = ALLOCS.try_with(|c| c.set(c.get() + 1));
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: same contract as the caller's.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        let _ = ALLOCS.try_with(|c| c.set(c.get() + 1));
        // SAFETY: same contract as the caller's.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn allocations_during(f: impl FnOnce()) -> u64 {
    let before = ALLOCS.with(Cell::get);
    f();
    ALLOCS.with(Cell::get) - before
}

use crate::helpers::{LinearLine, test_config};
use filmline::control::cascade::Cascade;
use filmline::control::modes::{LoopId, Mode};
use filmline::control::rls::{GainSign, Identifier, ModelChecks, RlsConfig};
use filmline::control::{Carima, Constraints, Gpc, GpcTuning, MoveBlock, Reference};

#[test]
fn adaptive_and_constrained_gpc_steps_do_not_allocate() {
    let model = Carima::new(&[1.0, -1.2, 0.35], &[-0.05, -0.07, -0.03], 2).unwrap();
    let cfg = RlsConfig {
        na: 2,
        nb: 3,
        delay: 2,
        beta_min: 0.8,
        sigma0: 0.5,
        p0: 100.0,
        trace_max: 1e4,
        excitation_min: 0.0,
        dead_zone: 0.0,
    };
    let checks = ModelChecks {
        gain_sign: GainSign::Negative,
        gain_min_abs: 0.0,
        gain_max_abs: 1e3,
        pole_radius_max: 1.0,
        inverse_response_max: f64::INFINITY,
    };
    let c = Constraints { u_min: -3.0, u_max: 3.0, du_max: 0.05 };
    // The controller as built, and a copy of it (as the runtime keeps a trial copy after a
    // command): a derived clone of a buffer has only its length, not the room reserved for it.
    for copy in [false, true] {
        let mut ident = Identifier::new(cfg, checks, &model).unwrap();
        let mut gpc = Gpc::new(model.clone(), GpcTuning::PAPER_INNER, c).unwrap();
        if copy {
            (ident, gpc) = (ident.clone(), gpc.clone());
        }
        let mut plant =
            filmline::control::design::Plant::new(&Carima::new(&[1.0, -1.1, 0.3], &[-0.06, -0.05, -0.04], 2).unwrap());
        let mut u = 0.0;
        let mut constrained = 0;
        let n = allocations_during(|| {
            for k in 0..400u32 {
                let y = plant.output();
                if ident.update(Some(y), u, None).accepted {
                    let _ = gpc.update_coefficients(ident.good_a(), ident.good_b());
                }
                gpc.observe(y, u).unwrap();
                let w = if (k / 25) % 2 == 0 { 1.0 } else { -1.0 };
                let r = gpc.compute(&Reference::constant(w), MoveBlock::default());
                if r.active_constraints > 0 {
                    constrained += 1;
                }
                u = r.u;
                plant.apply(u);
            }
        });
        assert!(constrained > 20, "the QP path must be exercised ({constrained} constrained steps)");
        assert_eq!(n, 0, "the per-step path allocated {n} times (copy: {copy})");
    }
}

#[test]
fn cascade_step_does_not_allocate() {
    for copy in [false, true] {
        cascade_steps_without_allocating(copy);
    }
}

/// The cascade as built, or a copy of it (as the runtime keeps its trial copy after a command).
fn cascade_steps_without_allocating(copy: bool) {
    let mut line = LinearLine::new();
    let mut c = Cascade::new(test_config(), line.speed()).unwrap();
    if copy {
        c = c.clone();
    }
    // Bring it to closed cascade first (mode changes may allocate: they are commands).
    for _ in 0..16 {
        line.step(&mut c);
    }
    c.set_mode(LoopId::Inner, Mode::Auto).unwrap();
    c.set_mode(LoopId::Inner, Mode::Cas).unwrap();
    for _ in 0..8 {
        line.step(&mut c);
    }
    c.set_mode(LoopId::Outer, Mode::Auto).unwrap();
    c.set_setpoint(LoopId::Outer, 84.0).unwrap();
    let n = allocations_during(|| {
        for _ in 0..400 {
            line.step(&mut c);
        }
    });
    assert_eq!(n, 0, "Cascade::step allocated {n} times");
    // Along a setpoint ramp (the setpoints ahead go into a preallocated buffer), outer and inner.
    c.set_setpoint_ramp(LoopId::Outer, 80.0, 0.05).unwrap();
    let n = allocations_during(|| {
        for _ in 0..200 {
            line.step(&mut c);
        }
    });
    assert!(c.ramp(LoopId::Outer).is_some(), "still on the ramp");
    assert_eq!(n, 0, "Cascade::step along an outer ramp allocated {n} times");
    c.set_mode(LoopId::Inner, Mode::Auto).unwrap();
    c.set_setpoint_ramp(LoopId::Inner, 1100.0, 2.0).unwrap();
    let n = allocations_during(|| {
        for _ in 0..40 {
            line.step(&mut c);
        }
    });
    assert!(c.ramp(LoopId::Inner).is_some(), "still on the ramp");
    assert_eq!(n, 0, "Cascade::step along an inner ramp allocated {n} times");
}

#[test]
fn the_performance_monitor_does_not_allocate_per_sample() {
    use filmline::runtime::performance::PerformanceMonitor;
    let mut m = PerformanceMonitor::new(240, 120, 10);
    // Seeded AR(1) noise: a full-rank fit, so the solve and the ψ recursion run every sample.
    let mut rng = filmline::rng::Rng::new(7);
    let mut e = 0.0;
    let series: Vec<f64> = (0..600)
        .map(|_| {
            e = 0.8 * e + 3.0 * rng.normal();
            1040.0 + e
        })
        .collect();
    let pv = |k: usize| series[k];
    // Fill the window first (the deque and scratch are preallocated, but fill them anyway).
    for k in 0..300 {
        m.sample(Mode::Auto, 1040.0, 1040.0, Some(pv(k)), 3, 0);
    }
    let b = m.status().benchmark.expect("published");
    assert!(b.harris > 0.05 && b.harris < 0.95, "a real fit, not a degenerate one: {b:?}");
    let n = allocations_during(|| {
        for k in 300..600 {
            m.sample(Mode::Auto, 1040.0, 1040.0, Some(pv(k)), 3, 0);
        }
    });
    assert_eq!(n, 0, "{n} allocations in 300 monitored samples (each refits the AR model)");
    // Nor while a delay longer than the window can hold is said, or one longer than the window
    // so far waited for, nor while it settles after a setpoint step, nor over spliced gaps.
    let n = allocations_during(|| {
        for k in 0..300 {
            m.sample(Mode::Auto, 1040.0, 1040.0, Some(pv(k)), 200, 0);
        }
        for k in 0..300 {
            let pv = (k % 3 != 1).then(|| pv(k));
            m.sample(Mode::Auto, 1041.0 + (k / 100) as f64, 1041.0, pv, 100, 12);
        }
    });
    assert_eq!(m.status().unavailable, None);
    assert_eq!(n, 0, "{n} allocations while no benchmark could be fitted");
}
