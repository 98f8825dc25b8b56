//! Cascade behaviour: the two-step commissioning, bumpless transfer, the W2 hold, the outer mean,
//! anti-windup, limits in MAN and shedding on lost measurements.

use crate::helpers::{LinearLine, SPEED, THICK_UM, THIN_UM, test_config};
use approx::assert_abs_diff_eq;
use filmline::control::cascade::{
    Algorithm, Cascade, CascadeError, CascadeEvent, ModelSpec, Saturation, SpeedReadBack,
};
use filmline::control::modes::{LoopId, Mode, ModeError};
use filmline::control::pid::{fopdt, simc};

fn run(line: &mut LinearLine, c: &mut Cascade, n: usize) {
    for _ in 0..n {
        line.step(c);
    }
}

/// Steps until the outer loop has run in the last sample.
fn step_until_outer_runs(line: &mut LinearLine, c: &mut Cascade) {
    loop {
        line.step(c);
        if c.report().outer.ran {
            return;
        }
    }
}

fn commissioned(algorithm: Algorithm) -> (LinearLine, Cascade) {
    let mut line = LinearLine::new();
    let mut cfg = test_config();
    cfg.algorithm = algorithm;
    let mut c = Cascade::new(cfg, line.speed()).unwrap();
    run(&mut line, &mut c, 16);
    c.set_mode(LoopId::Inner, Mode::Auto).unwrap();
    run(&mut line, &mut c, 8);
    c.set_mode(LoopId::Inner, Mode::Cas).unwrap();
    run(&mut line, &mut c, 8);
    c.set_mode(LoopId::Outer, Mode::Auto).unwrap();
    (line, c)
}

#[test]
fn two_step_commissioning_is_bumpless_and_offset_free() {
    let mut line = LinearLine::new();
    let mut c = Cascade::new(test_config(), line.speed()).unwrap();
    run(&mut line, &mut c, 16);
    // Step 1: outer MAN, inner AUTO on an operator setpoint.
    c.set_mode(LoopId::Inner, Mode::Auto).unwrap();
    let (speed_before, _) = (line.speed(), ());
    run(&mut line, &mut c, 1);
    assert_abs_diff_eq!(line.speed(), speed_before, epsilon = 1e-9);
    c.set_setpoint(LoopId::Inner, 1060.0).unwrap();
    run(&mut line, &mut c, 60);
    assert_abs_diff_eq!(line.thick_um(), 1060.0, epsilon = 0.5);
    assert!(line.speed() < SPEED, "thicker sheet needs a slower drum");
    // Step 2: close the cascade: nothing moves.
    let speed = line.speed();
    c.set_mode(LoopId::Inner, Mode::Cas).unwrap();
    run(&mut line, &mut c, 8);
    assert_abs_diff_eq!(line.speed(), speed, epsilon = 1e-6);
    assert_abs_diff_eq!(c.report().inner.working_sp, 1060.0, epsilon = 1e-9);
    assert_abs_diff_eq!(c.report().outer.out, 1060.0, epsilon = 1e-9);
    c.set_mode(LoopId::Outer, Mode::Auto).unwrap();
    c.set_setpoint(LoopId::Outer, 84.0).unwrap();
    run(&mut line, &mut c, 8 * 40);
    assert!((line.thin_um() - 84.0).abs() < 0.84 * 0.1, "thin {} µm", line.thin_um());
    assert_eq!(c.modes().outer, Mode::Auto);
}

#[test]
fn closing_the_cascade_is_refused_without_inner_auto_or_good_measurement() {
    let mut line = LinearLine::new();
    let mut c = Cascade::new(test_config(), line.speed()).unwrap();
    run(&mut line, &mut c, 2);
    assert_eq!(c.set_mode(LoopId::Inner, Mode::Cas), Err(CascadeError::Mode(ModeError::CascadeNeedsInnerAuto)));
    c.set_mode(LoopId::Inner, Mode::Auto).unwrap();
    line.step_with(&mut c, None, Some(THIN_UM));
    assert_eq!(c.set_mode(LoopId::Inner, Mode::Cas), Err(CascadeError::Mode(ModeError::BadMeasurement(LoopId::Inner))));
    assert_eq!(c.modes().inner, Mode::Auto);
    assert_eq!(c.set_mode(LoopId::Outer, Mode::Auto), Err(CascadeError::Mode(ModeError::OuterNeedsCascade)));
}

/// Closing the cascade moves nothing, so it is refused while the thick-sheet setpoint is outside
/// the outer loop's output limits (the outer loop would pull it in by itself); inside, it is
/// bumpless.
#[test]
fn closing_the_cascade_is_refused_while_the_setpoint_is_outside_the_outer_limits() {
    let mut line = LinearLine::new();
    let mut c = Cascade::new(test_config(), line.speed()).unwrap();
    run(&mut line, &mut c, 16);
    c.set_mode(LoopId::Inner, Mode::Auto).unwrap();
    c.set_setpoint(LoopId::Inner, 820.0).unwrap();
    run(&mut line, &mut c, 4);
    assert!(!c.permitted_modes(LoopId::Inner).contains(&Mode::Cas));
    let e = c.set_mode(LoopId::Inner, Mode::Cas).unwrap_err();
    assert!(matches!(e, CascadeError::Mode(ModeError::CascadeSetpointOutside)), "{e:?}");
    assert_eq!((c.modes().inner, e.field()), (Mode::Auto, Some("mode")));
    c.set_setpoint(LoopId::Inner, 900.0).unwrap();
    run(&mut line, &mut c, 4);
    c.set_mode(LoopId::Inner, Mode::Cas).unwrap();
    run(&mut line, &mut c, 8);
    assert_abs_diff_eq!(c.report().inner.working_sp, 900.0, epsilon = 1e-9);
}

#[test]
fn outer_loop_runs_every_m_samples_on_the_mean_of_the_window() {
    let mut line = LinearLine::new();
    let mut c = Cascade::new(test_config(), line.speed()).unwrap();
    let thins = [84.0, 85.0, 86.0, 87.0, 83.0, 85.5, 84.5, 86.5];
    let mut ran = 0;
    for (k, th) in thins.iter().enumerate() {
        line.step_with(&mut c, Some(THICK_UM), Some(*th));
        if c.report().outer.ran {
            ran += 1;
            assert_eq!(k, 7);
        }
    }
    assert_eq!(ran, 1);
    let mean = thins.iter().sum::<f64>() / 8.0;
    assert_abs_diff_eq!(c.report().outer.pv.unwrap(), mean, epsilon = 1e-12);
    // A window with too few good scans is a bad outer sample.
    for k in 0..8 {
        line.step_with(&mut c, Some(THICK_UM), if k < 3 { Some(85.0) } else { None });
    }
    assert!(!c.report().outer.pv_good);
}

#[test]
fn inner_reference_is_the_outer_plan_held_onto_the_inner_grid() {
    let (mut line, mut c) = commissioned(Algorithm::Gpc);
    // Wait for an outer sample, with a big setpoint change so the plan has distinct values.
    c.set_setpoint(LoopId::Outer, 80.0).unwrap();
    step_until_outer_runs(&mut line, &mut c);
    let plan = c.plan().to_vec();
    assert_eq!(plan.len(), 2, "Nu = 2 planned values");
    assert!((plan[0] - plan[1]).abs() > 1e-6, "plan {plan:?}");
    let s = c.loop_config(LoopId::Inner).scaling;
    let m = c.samples_per_outer();
    let n2 = c.gpc(LoopId::Inner).tuning().n2;
    // The step that made the plan already used it at age 0.
    for age in 0..m {
        if age > 0 {
            line.step(&mut c);
        }
        assert_abs_diff_eq!(c.report().inner.working_sp, plan[0], epsilon = 1e-9);
        let reference = &c.gpc(LoopId::Inner).report().reference;
        for j in 1..=n2 {
            let want = plan[((age + j) / m).min(1)];
            assert_abs_diff_eq!(reference[j - 1], s.pv_to_pct(want), epsilon = 1e-9);
        }
    }
}

/// The outer loop put in MAN at any point of its plan (an operator, or gauge 2 shedding it) holds
/// the thick-sheet setpoint the inner loop was following: not the next planned value, which the
/// outer loop had not confirmed, even when the switch comes just before an outer sample.
#[test]
fn outer_man_holds_the_value_followed_at_every_age_of_the_plan() {
    let m = commissioned(Algorithm::Gpc).1.samples_per_outer();
    for age in 0..m {
        let (mut line, mut c) = commissioned(Algorithm::Gpc);
        c.set_setpoint(LoopId::Outer, 80.0).unwrap();
        step_until_outer_runs(&mut line, &mut c);
        let plan = c.plan().to_vec();
        assert!((plan[0] - plan[1]).abs() > 1e-6, "plan {plan:?}");
        run(&mut line, &mut c, age);
        c.set_mode(LoopId::Outer, Mode::Man).unwrap();
        assert_abs_diff_eq!(c.manual_output_target(LoopId::Outer).unwrap(), plan[0], epsilon = 1e-9);
        for _ in 0..2 * m {
            line.step(&mut c);
            let r = c.report();
            assert_abs_diff_eq!(r.inner.working_sp, plan[0], epsilon = 1e-9);
            assert_abs_diff_eq!(r.outer.out, plan[0], epsilon = 1e-9);
        }
    }
}

/// Over CAS the inner loop holds the drum on a bad thick-sheet scan; an outer sample meanwhile
/// neither advances the outer setpoint ramp nor plans a new thick-sheet setpoint (which the inner
/// loop would meet as a step when gauge 1 comes back), on GPC and PI.
#[test]
fn the_outer_loop_holds_while_the_inner_loop_holds_on_a_bad_scan() {
    for algorithm in [Algorithm::Gpc, Algorithm::Pi] {
        let (mut line, mut c) = commissioned(algorithm);
        run(&mut line, &mut c, 40);
        step_until_outer_runs(&mut line, &mut c);
        c.set_setpoint_ramp(LoopId::Outer, 80.0, 1.0).unwrap();
        let m = c.samples_per_outer();
        run(&mut line, &mut c, m - 2);
        let (sp0, w0) = (c.setpoint(LoopId::Outer), c.report().inner.working_sp);
        // Three bad thick-sheet scans (fewer than the shed's 4), the second an outer sample.
        let mut outer_ran = false;
        for _ in 0..3 {
            let thin = line.thin_um();
            line.step_with(&mut c, None, Some(thin));
            assert!(c.report().inner.tracking, "{algorithm:?}: the drum is held");
            outer_ran |= c.report().outer.ran;
        }
        assert!(outer_ran, "{algorithm:?}: an outer sample came meanwhile");
        assert_eq!(c.setpoint(LoopId::Outer), sp0, "{algorithm:?}: the ramp waited");
        assert_abs_diff_eq!(c.report().inner.working_sp, w0, epsilon = 1e-9);
        // Gauge 1 back: the ramp goes on at the next outer sample.
        run(&mut line, &mut c, m);
        assert!(c.setpoint(LoopId::Outer) < sp0, "{algorithm:?}: the ramp went on");
        // One bad scan (a spike) just at an outer sample is no hold: the outer loop runs.
        step_until_outer_runs(&mut line, &mut c);
        run(&mut line, &mut c, m - 1);
        let sp1 = c.setpoint(LoopId::Outer);
        let thin = line.thin_um();
        line.step_with(&mut c, None, Some(thin));
        assert!(c.report().outer.ran && c.report().inner.tracking, "{algorithm:?}");
        assert!(c.setpoint(LoopId::Outer) < sp1, "{algorithm:?}: one bad scan held the ramp");
    }
}

#[test]
fn saturated_inner_loop_does_not_wind_up_the_outer_loop() {
    let (mut line, mut c) = commissioned(Algorithm::Gpc);
    run(&mut line, &mut c, 80);
    // Limit the drum just above the current speed, then ask for much thinner film.
    let speed = line.speed();
    c.set_limits(LoopId::Inner, 20.0, speed + 0.3, 0.6).unwrap();
    c.set_setpoint(LoopId::Outer, 70.0).unwrap();
    run(&mut line, &mut c, 8 * 30);
    assert_eq!(c.report().inner.saturated, Saturation::High);
    let sp_sat = c.report().outer.out;
    // External reset feedback: the cascade setpoint sits at the thick sheet the drum achieves.
    assert!((sp_sat - line.thick_um()).abs() < 2.0, "{sp_sat} vs {}", line.thick_um());
    run(&mut line, &mut c, 8 * 30);
    // The inner setpoint stops where the saturated inner loop left it: no creeping.
    assert!((c.report().outer.out - sp_sat).abs() < 1.0, "{} vs {}", c.report().outer.out, sp_sat);
    // Setpoint back: the drum leaves the limit within two outer periods (nothing stored to unwind).
    c.set_setpoint(LoopId::Outer, THIN_UM).unwrap();
    let mut left = None;
    for k in 0..8 * 6 {
        line.step(&mut c);
        if c.report().inner.saturated == Saturation::None {
            left = Some(k);
            break;
        }
    }
    assert!(left.is_some_and(|k| k <= 16 + 8), "left saturation after {left:?} samples");
}

/// Limits narrowed under the output, then MAN: the output goes to the limit and the manual
/// target is the limit, so a later widening moves nothing no one asked for (inner loop, and the
/// outer loop over CAS).
#[test]
fn a_manual_target_is_never_left_outside_the_output_limits() {
    let (mut line, mut c) = commissioned(Algorithm::Gpc);
    run(&mut line, &mut c, 80);
    // Inner: AUTO, the drum's upper limit 3 m/min below its speed; MAN two samples on.
    c.set_mode(LoopId::Outer, Mode::Man).unwrap();
    c.set_mode(LoopId::Inner, Mode::Auto).unwrap();
    let cfg = c.loop_config(LoopId::Inner).clone();
    let speed = line.speed();
    c.set_limits(LoopId::Inner, cfg.out_min, speed - 3.0, cfg.out_rate_max).unwrap();
    run(&mut line, &mut c, 2);
    assert!(c.report().inner.out > speed - 3.0, "already at the limit: the test needs it on the way");
    c.set_mode(LoopId::Inner, Mode::Man).unwrap();
    assert_eq!(c.manual_target(LoopId::Inner), speed - 3.0);
    run(&mut line, &mut c, 20);
    assert_abs_diff_eq!(line.speed(), speed - 3.0, epsilon = 1e-9);
    c.set_limits(LoopId::Inner, cfg.out_min, cfg.out_max, cfg.out_rate_max).unwrap();
    run(&mut line, &mut c, 20);
    assert_abs_diff_eq!(line.speed(), speed - 3.0, epsilon = 1e-9);
    // Outer over CAS, in AUTO: its upper limit narrowed below its output, which returns at its
    // rate limit; MAN on the way.
    c.set_mode(LoopId::Inner, Mode::Auto).unwrap();
    c.set_mode(LoopId::Inner, Mode::Cas).unwrap();
    c.set_mode(LoopId::Outer, Mode::Auto).unwrap();
    run(&mut line, &mut c, 8 * 4);
    let ocfg = c.loop_config(LoopId::Outer).clone();
    let sp = c.report().outer.out;
    c.set_limits(LoopId::Outer, ocfg.out_min, sp - 5.0, 0.5).unwrap();
    run(&mut line, &mut c, 8);
    assert!(c.report().outer.out > sp - 5.0, "already at the limit: the test needs it on the way");
    c.set_mode(LoopId::Outer, Mode::Man).unwrap();
    assert_eq!(c.manual_target(LoopId::Outer), sp - 5.0);
    run(&mut line, &mut c, 8 * 20);
    assert_abs_diff_eq!(c.report().outer.out, sp - 5.0, epsilon = 1e-9);
    c.set_limits(LoopId::Outer, ocfg.out_min, ocfg.out_max, ocfg.out_rate_max).unwrap();
    run(&mut line, &mut c, 8 * 10);
    assert_abs_diff_eq!(c.report().outer.out, sp - 5.0, epsilon = 1e-9);
}

/// A thick-sheet value finite in µm but beyond what percent of the nominal can hold is a bad
/// scan, not a measurement: on PI too the drum command stays finite and holds.
#[test]
fn a_measurement_whose_percent_overflows_is_a_bad_scan() {
    let (mut line, mut c) = commissioned(Algorithm::Pi);
    run(&mut line, &mut c, 8);
    let held = c.report().speed_cmd;
    for _ in 0..2 {
        let thin = line.thin_um();
        line.step_with(&mut c, Some(1e307), Some(thin));
        let r = c.report();
        assert!(r.speed_cmd.is_finite() && !r.inner.pv_good, "{:?} {}", r.speed_cmd, r.inner.pv_good);
    }
    assert_abs_diff_eq!(c.report().speed_cmd, held, epsilon = 0.5);
}

#[test]
fn limits_hold_in_man_and_bad_writes_change_nothing() {
    let mut line = LinearLine::new();
    let mut c = Cascade::new(test_config(), line.speed()).unwrap();
    run(&mut line, &mut c, 2);
    let e = c.set_output(LoopId::Inner, 45.0).unwrap_err();
    assert_eq!(e.field(), Some("value"));
    let e = c.set_output(LoopId::Outer, 1000.0).unwrap_err();
    assert!(matches!(e, CascadeError::WrongMode(_)), "{e:?}");
    c.set_output(LoopId::Inner, 40.0).unwrap();
    let mut prev = line.speed();
    for _ in 0..40 {
        line.step(&mut c);
        assert!(line.speed() - prev <= 0.6 + 1e-9, "rate limit broken in MAN");
        assert!(line.speed() <= 40.0);
        prev = line.speed();
    }
    assert_abs_diff_eq!(line.speed(), 40.0, epsilon = 1e-9);
    let before = c.loop_config(LoopId::Inner).clone();
    assert!(c.set_limits(LoopId::Inner, 30.0, 25.0, 0.5).is_err());
    assert!(c.set_setpoint(LoopId::Inner, f64::NAN).is_err());
    assert!(c.set_setpoint(LoopId::Inner, 2000.0).is_err());
    // A horizon that ends before the model's delay (d = 2 here): no move would ever show in the
    // prediction, so the loop would never act. Refused naming n2.
    let short = filmline::control::GpcTuning { n1: 1, n2: 1, nu: 1, lambda: 0.5, ..before.tuning };
    let e = c.set_tuning(LoopId::Inner, short).unwrap_err();
    assert_eq!(e.field(), Some("n2"), "{e:?}");
    assert_eq!(c.loop_config(LoopId::Inner), &before);
    assert_eq!(c.report().inner.sp, THICK_UM);
}

/// Outer limits narrowed past the output it holds: it comes back at the rate limit, never in one
/// jump, with GPC as with PI; and a limit outside the inner setpoint range is refused naming
/// the bound that is out.
#[test]
fn an_output_left_outside_narrowed_limits_returns_at_the_rate_limit() {
    for algorithm in [Algorithm::Gpc, Algorithm::Pi] {
        let (mut line, mut c) = commissioned(algorithm);
        run(&mut line, &mut c, 40);
        let cfg = c.loop_config(LoopId::Outer).clone();
        let held = c.report().outer.out;
        let e = c.set_limits(LoopId::Outer, cfg.out_min, 5_000.0, cfg.out_rate_max).unwrap_err();
        assert_eq!(e.field(), Some("out_max"), "{e:?}");
        let narrowed = held + 2.5 * cfg.out_rate_max;
        assert!(narrowed < cfg.out_max);
        c.set_limits(LoopId::Outer, narrowed, cfg.out_max, cfg.out_rate_max).unwrap();
        let mut prev = held;
        for _ in 0..4 {
            step_until_outer_runs(&mut line, &mut c);
            let out = c.report().outer.out;
            assert!(out - prev <= cfg.out_rate_max + 1e-9, "{algorithm:?}: {prev} -> {out}");
            let mut last = prev;
            for p in c.plan() {
                assert!((p - last).abs() <= cfg.out_rate_max + 1e-9, "{algorithm:?}: plan {:?}", c.plan());
                last = *p;
            }
            prev = out;
        }
        assert!(prev >= narrowed - 1e-9, "{algorithm:?}: back inside after three samples: {prev}");
    }
}

#[test]
fn lost_measurement_holds_then_sheds_to_man() {
    let (mut line, mut c) = commissioned(Algorithm::Gpc);
    run(&mut line, &mut c, 8);
    let speed = line.speed();
    line.step_with(&mut c, None, Some(THIN_UM));
    assert!(c.report().events.contains(&CascadeEvent::MeasurementHeld { loop_id: LoopId::Inner }));
    assert_abs_diff_eq!(line.speed(), speed, epsilon = 1e-12);
    assert!(c.report().inner.tracking);
    for _ in 0..4 {
        line.step_with(&mut c, None, Some(THIN_UM));
        assert_abs_diff_eq!(line.speed(), speed, epsilon = 1e-12);
    }
    assert_eq!(c.modes().inner, Mode::Man);
    assert_eq!(c.modes().outer, Mode::Man);
    assert!(
        c.report()
            .events
            .iter()
            .any(|e| matches!(e, CascadeEvent::ModeForced { loop_id: LoopId::Inner, to: Mode::Man, .. }))
    );
    // Recovery needs an operator: the loop stays in MAN.
    run(&mut line, &mut c, 8);
    assert_eq!(c.modes().inner, Mode::Man);
}

#[test]
fn pi_cascade_runs_the_same_modes_and_is_offset_free() {
    let (mut line, mut c) = commissioned(Algorithm::Pi);
    c.set_setpoint(LoopId::Outer, 84.0).unwrap();
    run(&mut line, &mut c, 8 * 60);
    assert!((line.thin_um() - 84.0).abs() < 0.1, "thin {} µm", line.thin_um());
}

#[test]
fn leaving_cas_keeps_the_cascade_setpoint_and_sp_can_track_pv() {
    let (mut line, mut c) = commissioned(Algorithm::Gpc);
    c.set_setpoint(LoopId::Outer, 83.0).unwrap();
    run(&mut line, &mut c, 8 * 6);
    let wsp = c.report().inner.working_sp;
    assert!((wsp - THICK_UM).abs() > 5.0, "the cascade must have moved the inner setpoint");
    c.set_mode(LoopId::Inner, Mode::Man).unwrap();
    assert_eq!(c.modes().outer, Mode::Man);
    let speed = line.speed();
    run(&mut line, &mut c, 1);
    assert_abs_diff_eq!(line.speed(), speed, epsilon = 1e-12);
    // Outer output tracks the (taken-over) inner setpoint, which is the cascade one.
    assert_abs_diff_eq!(c.report().inner.sp, wsp, epsilon = 1.0);
    assert_abs_diff_eq!(c.report().outer.out, c.report().inner.sp, epsilon = 1e-12);

    // SP := PV on MAN → AUTO when configured.
    let mut cfg = test_config();
    cfg.inner.sp_tracks_pv = true;
    let mut line = LinearLine::new();
    line.thick_disturbance_pct = 2.0;
    let mut c = Cascade::new(cfg, line.speed()).unwrap();
    run(&mut line, &mut c, 4);
    c.set_mode(LoopId::Inner, Mode::Auto).unwrap();
    assert_abs_diff_eq!(c.report().inner.sp, line.thick_um(), epsilon = 1e-9);
    let speed = line.speed();
    run(&mut line, &mut c, 3);
    assert!((line.speed() - speed).abs() < 1e-6, "no bump with SP = PV");
}

/// A line that reads back the drum's measured speed (CAN's `DriveStatus`) rather than the
/// drive's setpoint: a speed a little off the command (the drive's lag a scan on, measurement
/// noise) is following it, within the band; a drive stuck at a limit of its own is saturated.
#[test]
fn a_measured_speed_follows_within_its_band_and_a_stuck_drive_is_saturated() {
    let (mut line, mut c) = commissioned(Algorithm::Gpc);
    run(&mut line, &mut c, 16);
    let band = 0.1;
    // 0.03 m/min off: a setpoint read back so far off means the drive limited the command …
    line.read_back_offset = -0.03;
    line.step(&mut c);
    assert_eq!(c.report().inner.saturated, Saturation::High, "a setpoint 0.03 below the command");
    // … a measured speed so far off is a drum still getting there (or noise).
    line.read_back = SpeedReadBack::Actual { band_m_per_min: band };
    for k in 0..24 {
        line.read_back_offset = if k % 2 == 0 { -0.03 } else { 0.03 };
        line.step(&mut c);
        assert_eq!(c.report().inner.saturated, Saturation::None, "sample {k}");
        // (The first sample's identifier still holds for the saturation before it.)
        if k > 0 {
            let skipped = c.report().inner.ident.skipped;
            assert_ne!(skipped, Some(filmline::control::rls::SkipReason::Saturated), "sample {k}");
        }
    }
    // Moves narrowed since (an engineer's limits, 0.04 m/min a sample): the band shrinks to half
    // a move, so 0.03 off is now a drive that did not follow.
    let (lo, hi) = (c.loop_config(LoopId::Inner).out_min, c.loop_config(LoopId::Inner).out_max);
    c.set_limits(LoopId::Inner, lo, hi, 0.04).unwrap();
    line.read_back_offset = -0.03;
    line.step(&mut c);
    assert_eq!(c.report().inner.saturated, Saturation::High, "0.03 off with moves of 0.04 at most");
    c.set_limits(LoopId::Inner, lo, hi, 0.6).unwrap();
    line.read_back_offset = 0.0;
    run(&mut line, &mut c, 4);
    // A drive at its own speed limit: the command runs away from the measured speed, which is
    // saturated once it is more than the band off (and the ramp, identifier and outer loop hold).
    line.read_back_offset = 0.0;
    line.speed_max = line.speed();
    line.thick_disturbance_pct = 3.0; // a thicker sheet: the drum should go faster, and cannot
    let mut saturated_at = None;
    for k in 0..16 {
        line.step(&mut c);
        if c.report().inner.saturated == Saturation::High {
            saturated_at = Some(k);
            break;
        }
    }
    // (At the next sample: the first move the drive cannot make is more than the band.)
    assert!(saturated_at.is_some_and(|k| k <= 2), "a drive stuck at its limit saturated at {saturated_at:?}");
}

/// An accepted estimate the GPC cannot use keeps the model in use, and is said once a run, not
/// at every sample: here λ = 0 with N2 just long enough, and a model and identifier that assume
/// one sample of dead time on a plant with two, so B's lead coefficient is identified as nil
/// (noise-free data, the setpoint stepping).
#[test]
fn an_unusable_estimate_is_reported_once_not_every_sample() {
    let mut cfg = test_config();
    cfg.inner.model = ModelSpec { a: vec![1.0, -0.5, 0.0], b: vec![-0.5, 0.0, 0.0], delay: 1 };
    cfg.inner.rls.delay = 1;
    cfg.inner.tuning = filmline::control::GpcTuning { n1: 1, n2: 2, nu: 2, lambda: 0.0, alpha: 0.0 };
    let mut line = LinearLine::new();
    let mut c = Cascade::new(cfg, line.speed()).unwrap();
    run(&mut line, &mut c, 16);
    c.set_mode(LoopId::Inner, Mode::Auto).unwrap();
    let mut unusable = 0;
    for k in 0..300 {
        if k % 10 == 0 {
            let sp = THICK_UM * if (k / 10) % 2 == 0 { 1.01 } else { 0.99 };
            c.set_setpoint(LoopId::Inner, sp).unwrap();
        }
        line.step(&mut c);
        unusable += c.report().events.iter().filter(|e| matches!(e, CascadeEvent::ModelUnusable { .. })).count();
    }
    // (Every accepted sample from about the 80th on, without the once-a-run rule.)
    assert_eq!(unusable, 1, "reported {unusable} times");
    assert!(c.identifier(LoopId::Inner).theta()[2].abs() < 1e-3, "B's lead not identified as nil");
}

#[test]
fn lost_thin_film_sheds_the_outer_loop_only() {
    let (mut line, mut c) = commissioned(Algorithm::Gpc);
    run(&mut line, &mut c, 8);
    for _ in 0..8 * 4 {
        let thick = line.thick_um();
        line.step_with(&mut c, Some(thick), None);
    }
    assert_eq!(c.modes().outer, Mode::Man);
    assert_eq!(c.modes().inner, Mode::Cas);
}

#[test]
fn man_takes_the_drive_speed_once_at_start_up_and_an_operator_speed_after() {
    use filmline::control::cascade::CascadeInput;
    let step = |c: &mut Cascade, applied: f64| {
        c.step(CascadeInput {
            thick_um: Some(THICK_UM),
            thin_um: Some(THIN_UM),
            speed_applied: applied,
            read_back: SpeedReadBack::Setpoint,
        })
        .speed_cmd
    };
    let rate = test_config().inner.out_rate_max;
    // Built for 30 m/min, the drum runs at 33 (an HMI started on a running line). Before the
    // drive is heard MAN commands what is applied, taking nothing as its target.
    let mut c = Cascade::new(test_config(), SPEED).unwrap();
    assert_abs_diff_eq!(step(&mut c, 33.0), 33.0, epsilon = 1e-12);
    assert!(!c.manual_target_chosen());
    // Heard ready at 33: taken once as the target. A drive then running a little slow (or one
    // glitched status) does not move the target: the command ramps back to it from what the
    // drive reports.
    c.set_line_ready(true);
    assert_abs_diff_eq!(step(&mut c, 33.0), 33.0, epsilon = 1e-12);
    assert_eq!(c.manual_target(LoopId::Inner), 33.0);
    assert_abs_diff_eq!(step(&mut c, 32.8), 33.0, epsilon = 1e-12);
    assert_abs_diff_eq!(step(&mut c, 5.0), 5.0 + rate, epsilon = 1e-12);
    assert_eq!(c.manual_target(LoopId::Inner), 33.0);
    assert!(!c.manual_target_chosen(), "taken from the drive, not chosen");
    // The operator's speed is the target from then on, chosen.
    c.set_output(LoopId::Inner, 34.0).unwrap();
    assert!(c.manual_target_chosen());
    assert_abs_diff_eq!(step(&mut c, 33.0), 33.0 + rate, epsilon = 1e-12);
    assert_abs_diff_eq!(step(&mut c, 33.0 + rate), 34.0, epsilon = 1e-12);
    // The drive goes silent (a power cycle) and comes back stopped: it is not driven back to
    // 34 by itself; the target is taken afresh, and a stopped drum is below the limits.
    c.drive_lost();
    c.set_line_ready(false);
    assert_eq!(step(&mut c, 0.0), 0.0);
    c.set_line_ready(true);
    assert_eq!(step(&mut c, 0.0), 0.0);
    assert!(!c.manual_target_chosen());
    // A drum standing still, its drive waiting to be enabled, then ready at a speed outside the
    // output limits: nothing moves and nothing is taken until an operator says where to.
    let mut c = Cascade::new(test_config(), SPEED).unwrap();
    c.set_line_ready(false);
    assert_eq!(step(&mut c, 0.0), 0.0);
    c.set_line_ready(true);
    assert_eq!(step(&mut c, 0.0), 0.0);
    assert_eq!(step(&mut c, 0.0), 0.0);
    c.set_output(LoopId::Inner, 20.0).unwrap();
    assert_abs_diff_eq!(step(&mut c, 0.0), rate, epsilon = 1e-12);
}

/// A station around the commissioned GPC cascade (8 samples on), its scan checks at the nominal
/// thicknesses.
fn commissioned_station() -> filmline::runtime::Station {
    use filmline::runtime::measurement::ScanChecks;
    use filmline::runtime::{Controller, Station};
    let (mut line, mut c) = commissioned(Algorithm::Gpc);
    run(&mut line, &mut c, 8);
    Station::new(Controller::Cascade(Box::new(c)), ScanChecks::around(THICK_UM), ScanChecks::around(THIN_UM))
}

/// A drive status that is heard (not a silence), reporting `speed` as actual and applied.
fn drive_event(ready: bool, speed: f64, fault: Option<u8>) -> filmline::plant::LineEvent {
    filmline::plant::LineEvent::Drive {
        actual_m_per_min: speed,
        applied_setpoint_m_per_min: speed,
        ready,
        fault,
        silent: false,
    }
}

/// Gauge 1's scan `k`: the nominal thick sheet, alternating by 0.01 µm (so no two are equal).
fn thick_scan(k: usize) -> filmline::plant::LineEvent {
    filmline::plant::LineEvent::Scan {
        gauge: filmline::plant::GaugeId::Thick,
        scan_id: 0,
        mean_um: Some(THICK_UM + 0.01 * (k % 2) as f64),
        valid_lanes: 64,
        status: filmline::plant::ScanStatus::Ok,
    }
}

/// A scan judges its own readings only: when a scan frame is lost, the readings of that scan
/// are not folded into the next one's. Here scan 42 repeats scan 40 reading for reading (a frozen
/// gauge) with scan 41's frame lost between: judged against 40, it is frozen.
#[test]
fn a_scan_whose_frame_was_lost_leaves_no_readings_in_the_next_one() {
    use filmline::plant::{GaugeId, LineEvent, ScanStatus};
    use filmline::runtime::measurement::{Rejection, Verdict};
    let mut st = commissioned_station();
    let lanes = |st: &mut filmline::runtime::Station, scan_id: u8, offset_um: f64| {
        for pass in 0..2u16 {
            for k in 0..32u16 {
                let lane = if pass == 0 { k } else { 31 - k };
                let thickness_um = THICK_UM + offset_um + 0.001 * f64::from(lane);
                st.ingest(&LineEvent::Lane {
                    gauge: GaugeId::Thick,
                    scan_id,
                    lane,
                    lanes: 32,
                    thickness_um,
                    valid: true,
                });
            }
        }
    };
    let scan = |scan_id: u8| LineEvent::Scan {
        gauge: GaugeId::Thick,
        scan_id,
        mean_um: Some(THICK_UM),
        valid_lanes: 64,
        status: ScanStatus::Ok,
    };
    st.ingest(&drive_event(true, SPEED, None));
    lanes(&mut st, 40, 0.0);
    st.ingest(&scan(40));
    let (t, _) = st.tick();
    assert_eq!(t.thick, Verdict::Good(THICK_UM));
    lanes(&mut st, 41, 0.5); // its Scan frame lost
    lanes(&mut st, 42, 0.0);
    st.ingest(&scan(42));
    st.ingest(&drive_event(true, SPEED, None));
    let (t, _) = st.tick();
    assert_eq!(t.thick, Verdict::Rejected(Rejection::Frozen), "scan 41's readings were judged with 42's");
}

#[test]
fn a_drive_power_cycled_between_ticks_sheds_the_loops_and_is_not_driven_back() {
    use filmline::plant::LineEvent;
    use filmline::runtime::measurement::ScanChecks;
    use filmline::runtime::{Controller, Station};
    let mut st = commissioned_station();
    let silent = || LineEvent::Drive {
        actual_m_per_min: SPEED,
        applied_setpoint_m_per_min: SPEED,
        ready: false,
        fault: None,
        silent: true,
    };
    st.ingest(&drive_event(true, SPEED, None));
    st.ingest(&thick_scan(0));
    let (t, _) = st.tick();
    assert!(t.control.is_empty(), "{:?}", t.control);
    // Between two ticks the drive fell silent and came back stopped, ready (its first command).
    st.ingest(&silent());
    st.ingest(&drive_event(true, 0.0, None));
    st.ingest(&thick_scan(1));
    let (t, cmd) = st.tick();
    let forced = t.control.iter().filter(|e| matches!(e, CascadeEvent::ModeForced { .. })).count();
    assert_eq!(forced, 2, "both loops shed: {:?}", t.control);
    let said = |t: &filmline::runtime::Tick| {
        t.control.iter().find_map(|e| match e {
            CascadeEvent::ModeForced { reason, .. } => Some(*reason),
            _ => None,
        })
    };
    assert_eq!(said(&t), Some("cast-drum drive was silent"));
    assert_eq!(cmd, filmline::plant::LineCommand::Speed { m_per_min: 0.0 }, "driven back to {SPEED}?");
    st.ingest(&drive_event(true, 0.0, None));
    st.ingest(&thick_scan(2));
    let (_, cmd) = st.tick();
    assert_eq!(cmd, filmline::plant::LineCommand::Speed { m_per_min: 0.0 });
    // Still silent at the tick: the shed says so (as the drive alarm does), not "not ready".
    let mut st = commissioned_station();
    st.ingest(&drive_event(true, SPEED, None));
    st.ingest(&thick_scan(0));
    st.tick();
    st.ingest(&silent());
    st.ingest(&thick_scan(1));
    let (t, _) = st.tick();
    assert_eq!(said(&t), Some("cast-drum drive silent"), "{:?}", t.control);
    // A drive not heard yet when its timeout runs out is not one that was lost.
    let c = Cascade::new(test_config(), SPEED).unwrap();
    let mut st =
        Station::new(Controller::Cascade(Box::new(c)), ScanChecks::around(THICK_UM), ScanChecks::around(THIN_UM));
    st.ingest(&silent());
    let (t, _) = st.tick();
    assert!(!t.drive_lost);
    st.ingest(&drive_event(true, SPEED, None));
    let (t, _) = st.tick();
    assert!(!t.drive_lost);
    // A drive fault whose code is 254 (the silence's code once) is a fault, not a silence.
    st.ingest(&drive_event(false, SPEED, Some(0xFE)));
    let (t, _) = st.tick();
    assert!(!t.drive_lost, "a reported fault taken for a lost drive");
}

/// A drive that reported a fault (or not ready) and came back ready between two ticks sheds the
/// loops at the next tick, and the tick reports it not ready with the fault (the alarm's
/// source), at the speed it reports now.
#[test]
fn a_drive_fault_between_ticks_is_seen_at_the_next_one() {
    let mut st = commissioned_station();
    st.ingest(&drive_event(true, SPEED, None));
    st.ingest(&thick_scan(0));
    let (t, _) = st.tick();
    assert!(t.control.is_empty(), "{:?}", t.control);
    // Not ready, a fault, then ready again, all before the next tick.
    st.ingest(&drive_event(false, SPEED, None));
    st.ingest(&drive_event(false, SPEED, Some(7)));
    st.ingest(&drive_event(true, SPEED - 0.5, None));
    st.ingest(&thick_scan(1));
    let (t, _) = st.tick();
    let forced = t.control.iter().filter(|e| matches!(e, CascadeEvent::ModeForced { .. })).count();
    assert_eq!(forced, 2, "both loops shed: {:?}", t.control);
    let d = t.drive.expect("drive status");
    assert_eq!((d.ready, d.fault, d.actual_m_per_min), (false, Some(7), SPEED - 0.5));
    // The next tick, with the drive ready since: ready again (the operator re-engages).
    st.ingest(&drive_event(true, SPEED - 0.5, None));
    st.ingest(&thick_scan(2));
    let (t, _) = st.tick();
    assert!(t.drive.is_some_and(|d| d.ready), "{:?}", t.drive);
}

#[test]
fn a_shed_reports_its_own_mode_changes_only() {
    use filmline::plant::{GaugeId, LineEvent, ScanStatus};
    use filmline::runtime::measurement::ScanChecks;
    use filmline::runtime::{Controller, Station};
    let (mut line, mut c) = commissioned(Algorithm::Gpc);
    run(&mut line, &mut c, 8);
    let mut st =
        Station::new(Controller::Cascade(Box::new(c)), ScanChecks::around(THICK_UM), ScanChecks::around(THIN_UM));
    let scan = |gauge, mean: Option<f64>| LineEvent::Scan {
        gauge,
        scan_id: 0,
        mean_um: mean,
        valid_lanes: 64,
        status: if mean.is_some() { ScanStatus::Ok } else { ScanStatus::Fault },
    };
    let drive = |ready: bool| LineEvent::Drive {
        actual_m_per_min: SPEED,
        applied_setpoint_m_per_min: SPEED,
        ready,
        fault: (!ready).then_some(1),
        silent: false,
    };
    let forced = |t: &filmline::runtime::Tick| -> Vec<LoopId> {
        t.control
            .iter()
            .filter_map(|e| match e {
                CascadeEvent::ModeForced { loop_id, .. } => Some(*loop_id),
                _ => None,
            })
            .collect()
    };
    // Gauge 2 silent: the outer loop holds, then is shed in a step, and that tick says so.
    st.ingest(&drive(true));
    let mut k = 0;
    loop {
        k += 1;
        assert!(k < 1000, "the outer loop was never shed");
        st.ingest(&scan(GaugeId::Thick, Some(THICK_UM + 0.01 * (k % 2) as f64)));
        let (t, _) = st.tick();
        if !forced(&t).is_empty() {
            assert_eq!(forced(&t), [LoopId::Outer]);
            break;
        }
    }
    // The drive trips the next tick: the inner loop's shed is reported, not the outer's again.
    st.ingest(&drive(false));
    st.ingest(&scan(GaugeId::Thick, Some(THICK_UM + 0.1)));
    let (t, _) = st.tick();
    assert_eq!(forced(&t), [LoopId::Inner]);
}

#[test]
fn outer_loop_records_the_setpoint_the_inner_loop_followed() {
    let (mut line, mut c) = commissioned(Algorithm::Gpc);
    c.set_setpoint(LoopId::Outer, 80.0).unwrap();
    step_until_outer_runs(&mut line, &mut c);
    let followed = c.plan()[0];
    for _ in 0..8 {
        line.step(&mut c);
    }
    assert!(c.report().outer.ran);
    // The new plan starts from what was applied (plan[0] of the last plan) within one rate limit.
    let first = c.plan()[0];
    assert!((first - followed).abs() <= c.loop_config(LoopId::Outer).out_rate_max + 1e-9, "{first} vs {followed}");
}

/// A model the inner loop of `test_config` accepts (na = 2, nb = 3, d = 2, gain −1).
fn inner_model(gain: f64) -> ModelSpec {
    ModelSpec { a: vec![1.0, -0.6, 0.05], b: vec![0.2 * gain, 0.15 * gain, 0.1 * gain], delay: 2 }
}

#[test]
fn a_loaded_model_is_checked_first_then_used_by_the_gpc_and_the_identifier() {
    let (mut line, mut c) = commissioned(Algorithm::Gpc);
    run(&mut line, &mut c, 16);
    let model_before = c.gpc(LoopId::Inner).model().clone();
    let theta_before = c.identifier(LoopId::Inner).theta().to_vec();
    let with = |f: &dyn Fn(&mut ModelSpec)| {
        let mut m = inner_model(-1.0);
        f(&mut m);
        m
    };
    let bad = [
        (with(&|m| m.a = vec![1.0, -0.5]), "a"),
        (with(&|m| m.a[0] = 0.5), "a"),
        (with(&|m| m.a = vec![1.0, -2.2, 1.21]), "a"),
        (with(&|m| m.a[1] = f64::NAN), "a"),
        (with(&|m| m.b = vec![-0.5]), "b"),
        (with(&|m| m.b[2] = f64::INFINITY), "b"),
        (inner_model(1.0), "b"),
        (inner_model(-9.0), "b"),
        (with(&|m| m.delay = 3), "delay"),
    ];
    for (spec, field) in bad {
        let e = c.load_model(LoopId::Inner, &spec).unwrap_err();
        assert_eq!(e.field(), Some(field), "{spec:?}: {e}");
        assert_eq!(c.gpc(LoopId::Inner).model(), &model_before, "{spec:?} changed the model");
        assert_eq!(c.identifier(LoopId::Inner).theta(), &theta_before[..], "{spec:?} changed the estimate");
    }
    // A model the tuning in use cannot make a controller of (λ = 0, and a leading zero in B
    // that leaves the second move unseen within N2): the request has only the model in it, so
    // the model is named, with the reason.
    let tuning = *c.gpc(LoopId::Inner).tuning();
    // N2 = d + Nu − 1: just enough for this loop's models.
    let tight = filmline::control::GpcTuning { lambda: 0.0, n1: 1, n2: 3, nu: 2, ..tuning };
    c.set_tuning(LoopId::Inner, tight).unwrap();
    let e = c.load_model(LoopId::Inner, &with(&|m| m.b = vec![0.0, -0.4, -0.4])).unwrap_err();
    assert_eq!(e.field(), Some("b"), "{e}");
    assert!(e.to_string().contains("tuning cannot use this model"), "{e}");
    assert_eq!(c.identifier(LoopId::Inner).theta(), &theta_before[..]);
    c.set_tuning(LoopId::Inner, tuning).unwrap();
    let good = inner_model(-1.0);
    c.load_model(LoopId::Inner, &good).unwrap();
    let m = c.gpc(LoopId::Inner).model();
    assert_eq!((m.a(), m.b(), m.delay()), (&good.a[..], &good.b[..], 2));
    let ident = c.identifier(LoopId::Inner);
    assert_eq!(ident.good_a(), &good.a[1..]);
    assert_eq!(ident.good_b(), &good.b[..]);
    assert_eq!(&ident.theta()[..2], &good.a[1..]);
    assert_abs_diff_eq!(ident.good_gain().unwrap(), -1.0, epsilon = 1e-12);
    // Frozen, the loop keeps it while it runs.
    c.set_identification(LoopId::Inner, Some(false), None, false).unwrap();
    run(&mut line, &mut c, 24);
    assert_eq!(c.gpc(LoopId::Inner).model().b(), &good.b[..]);
}

#[test]
fn a_model_loaded_on_pi_retunes_the_pi_by_simc() {
    let (mut line, mut c) = commissioned(Algorithm::Pi);
    run(&mut line, &mut c, 16);
    let before = *c.pi(LoopId::Inner).tuning();
    let spec = inner_model(-2.0);
    c.load_model(LoopId::Inner, &spec).unwrap();
    let model = spec.to_model().unwrap();
    let want = simc(&fopdt(&model, c.inner_period_s()).unwrap(), None).unwrap();
    assert_eq!(*c.pi(LoopId::Inner).tuning(), want);
    assert_ne!(want, before, "a model of twice the gain must change the PI");
    // On GPC the PI is left alone.
    let (_, mut g) = commissioned(Algorithm::Gpc);
    let pi_before = *g.pi(LoopId::Inner).tuning();
    g.load_model(LoopId::Inner, &spec).unwrap();
    assert_eq!(*g.pi(LoopId::Inner).tuning(), pi_before);
}

#[test]
fn a_setpoint_ramp_moves_at_its_rate_ends_at_its_target_and_is_checked_first() {
    let (mut line, mut c) = commissioned(Algorithm::Gpc);
    // The cascade closed: the inner setpoint is the outer loop's.
    let e = c.set_setpoint_ramp(LoopId::Inner, THICK_UM + 20.0, 8.0).unwrap_err();
    assert!(matches!(e, CascadeError::WrongMode(_)) && e.to_string().contains("set the outer setpoint"), "{e:?}");
    // More than a day on the way.
    let e = c.set_setpoint_ramp(LoopId::Outer, THIN_UM - 2.0, 0.001).unwrap_err();
    assert_eq!(e.field(), Some("ramp_per_min"));
    // The outer loop: 0.5 µm/min is 1 µm per 2-min outer sample.
    for (target, rate, field) in
        [(THIN_UM + 1.0, 0.0, "ramp_per_min"), (THIN_UM + 1.0, f64::NAN, "ramp_per_min"), (500.0, 0.5, "value")]
    {
        let e = c.set_setpoint_ramp(LoopId::Outer, target, rate).unwrap_err();
        assert_eq!(e.field(), Some(field), "{e}");
        assert_eq!((c.ramp(LoopId::Outer), c.setpoint(LoopId::Outer)), (None, THIN_UM), "nothing changed");
    }
    c.set_setpoint_ramp(LoopId::Outer, THIN_UM - 2.5, 0.5).unwrap();
    let mut sps = Vec::new();
    for _ in 0..4 {
        step_until_outer_runs(&mut line, &mut c);
        sps.push(c.setpoint(LoopId::Outer));
    }
    assert_eq!(sps, [THIN_UM - 1.0, THIN_UM - 2.0, THIN_UM - 2.5, THIN_UM - 2.5], "1 µm per outer sample, then held");
    assert_eq!(c.ramp(LoopId::Outer), None, "ended at its target");
    // A step or a mode change ends a ramp where it got to.
    c.set_setpoint_ramp(LoopId::Outer, THIN_UM, 0.5).unwrap();
    c.set_setpoint(LoopId::Outer, THIN_UM - 1.0).unwrap();
    assert_eq!(c.ramp(LoopId::Outer), None);
    c.set_setpoint_ramp(LoopId::Outer, THIN_UM + 1.0, 0.5).unwrap();
    step_until_outer_runs(&mut line, &mut c);
    assert!(c.ramp(LoopId::Outer).is_some());
    // A refused ramp leaves the one in progress going.
    assert!(c.set_setpoint_ramp(LoopId::Outer, 500.0, 0.5).is_err());
    assert!(c.set_setpoint_ramp(LoopId::Outer, THIN_UM, -1.0).is_err());
    assert_eq!(c.ramp(LoopId::Outer).map(|r| r.target), Some(THIN_UM + 1.0));
    c.set_mode(LoopId::Outer, Mode::Man).unwrap();
    assert_eq!((c.ramp(LoopId::Outer), c.setpoint(LoopId::Outer)), (None, THIN_UM));
    // Not in MAN: nothing would follow it, and AUTO would end it.
    let e = c.set_setpoint_ramp(LoopId::Outer, THIN_UM - 1.0, 0.5).unwrap_err();
    assert!(matches!(e, CascadeError::WrongMode(_)), "{e:?}");
}

/// Sum of |thick − setpoint| (µm per sample) while the inner setpoint goes up 40 µm at
/// 8 µm/min and for a while after, with the ramp given to the loop or stepped sample by sample.
fn ramp_tracking_error(preview: bool, algorithm: Algorithm) -> f64 {
    let mut line = LinearLine::new();
    let mut cfg = test_config();
    cfg.algorithm = algorithm;
    cfg.inner.identification = false;
    let mut c = Cascade::new(cfg, line.speed()).unwrap();
    run(&mut line, &mut c, 16);
    c.set_mode(LoopId::Inner, Mode::Auto).unwrap();
    run(&mut line, &mut c, 16);
    let target = THICK_UM + 40.0;
    if preview {
        c.set_setpoint_ramp(LoopId::Inner, target, 8.0).unwrap();
    }
    if preview && algorithm == Algorithm::Gpc {
        // The reference the GPC gets: the setpoint one dead time (d = 2) ahead, held.
        let mut probe = c.clone();
        line.clone().step(&mut probe);
        let (sp, s) = (probe.setpoint(LoopId::Inner), probe.loop_config(LoopId::Inner).scaling);
        let n1 = probe.loop_config(LoopId::Inner).tuning.n1;
        let want: Vec<f64> = (n1..=probe.gpc(LoopId::Inner).tuning().n2)
            .map(|j| s.pv_to_pct((sp + 2.0 * j.min(2) as f64).min(target)))
            .collect();
        assert_eq!(probe.gpc(LoopId::Inner).report().reference, want);
    }
    let mut err = 0.0;
    for k in 0..40 {
        if !preview {
            // The same setpoints, one at a time (what a PI-style ramp generator hands a loop).
            let sp = (THICK_UM + 2.0 * (k + 1) as f64).min(target);
            c.set_setpoint(LoopId::Inner, sp).unwrap();
        }
        line.step(&mut c);
        err += (line.thick_um() - c.setpoint(LoopId::Inner)).abs();
    }
    assert!((c.setpoint(LoopId::Inner) - target).abs() < 1e-9);
    err
}

#[test]
fn gpc_tracks_a_ramp_it_is_given_better_than_the_same_setpoints_stepped() {
    // GPC is given the ramp one dead time ahead and moves ahead of it.
    let (ahead, stepped) = (ramp_tracking_error(true, Algorithm::Gpc), ramp_tracking_error(false, Algorithm::Gpc));
    assert!(ahead < 0.6 * stepped, "GPC: ramp {ahead:.1} µm vs stepped {stepped:.1} µm");
    // PI acts on w(t) only: the same either way.
    let (pi_ramp, pi_stepped) = (ramp_tracking_error(true, Algorithm::Pi), ramp_tracking_error(false, Algorithm::Pi));
    assert!((pi_ramp - pi_stepped).abs() < 1e-6 * pi_stepped, "PI: {pi_ramp} vs {pi_stepped}");
}

#[test]
fn a_ramp_waits_while_the_drum_cannot_follow_and_goes_on_when_it_can() {
    let mut line = LinearLine::new();
    let mut cfg = test_config();
    cfg.inner.identification = false;
    let mut c = Cascade::new(cfg, line.speed()).unwrap();
    run(&mut line, &mut c, 16);
    c.set_mode(LoopId::Inner, Mode::Auto).unwrap();
    run(&mut line, &mut c, 16);
    // A thinner sheet needs a faster drum, which the line holds at its speed now.
    line.speed_max = line.speed();
    let target = THICK_UM - 20.0;
    c.set_setpoint_ramp(LoopId::Inner, target, 8.0).unwrap();
    run(&mut line, &mut c, 3);
    let held = c.setpoint(LoopId::Inner);
    assert!(c.report().inner.saturated != Saturation::None, "{:?}", c.report().inner);
    run(&mut line, &mut c, 20);
    assert_eq!(c.setpoint(LoopId::Inner), held, "the setpoint waits for the drum");
    assert!(held > target + 10.0, "{held}");
    line.speed_max = f64::INFINITY;
    run(&mut line, &mut c, 40);
    assert_eq!((c.setpoint(LoopId::Inner), c.ramp(LoopId::Inner)), (target, None), "then goes on to its target");
}

/// A window with too few good thick-sheet scans holds the outer model's input at the last mean.
/// The identifier must see that as a break, not learn the held zero move (and then two windows'
/// change lumped into one) as the plant's: after it, it warms up again.
#[test]
fn a_held_thick_mean_is_a_break_for_the_outer_identifier() {
    use filmline::control::rls::SkipReason;
    let (mut line, mut c) = commissioned(Algorithm::Gpc);
    c.set_setpoint(LoopId::Outer, 84.0).unwrap();
    for _ in 0..6 {
        step_until_outer_runs(&mut line, &mut c);
    }
    // Five of the window's eight thick-sheet scans are bad (at most two in a row, so
    // the inner loop holds rather than sheds): no thick mean.
    for k in 0..8 {
        let thick = if k % 2 == 0 || k == 7 { None } else { Some(line.thick_um()) };
        let thin = Some(line.thin_um());
        line.step_with(&mut c, thick, thin);
    }
    assert!(c.report().outer.ran);
    assert_eq!(c.modes().outer, Mode::Auto);
    assert_eq!(c.report().outer.ident.skipped, Some(SkipReason::BadData));
    step_until_outer_runs(&mut line, &mut c);
    assert_eq!(c.report().outer.ident.skipped, Some(SkipReason::WarmUp), "{:?}", c.report().outer.ident);
}

/// A drive that gives no read-back: the inner loop goes on from its last command, but the
/// identifier does not take that command as what the drum did.
#[test]
fn a_missing_speed_read_back_is_a_break_for_the_inner_identifier() {
    use filmline::control::cascade::CascadeInput;
    use filmline::control::rls::SkipReason;
    let (mut line, mut c) = commissioned(Algorithm::Gpc);
    run(&mut line, &mut c, 40);
    let r = c.step(CascadeInput {
        thick_um: Some(line.thick_um()),
        thin_um: Some(line.thin_um()),
        speed_applied: f64::NAN,
        read_back: SpeedReadBack::Setpoint,
    });
    assert_eq!(r.inner.ident.skipped, Some(SkipReason::BadData));
    line.step(&mut c);
    assert_eq!(c.report().inner.ident.skipped, Some(SkipReason::WarmUp));
}

/// Under PI the outer loop acts from its setpoint, but the GPC history and the identifier take
/// the thick sheet delivered, as under GPC: a switch back to GPC finds no false step.
#[test]
fn under_pi_the_outer_history_takes_the_thick_sheet_delivered() {
    let (mut line, mut c) = commissioned(Algorithm::Gpc);
    run(&mut line, &mut c, 8 * 10);
    c.set_algorithm(Algorithm::Pi).unwrap();
    step_until_outer_runs(&mut line, &mut c);
    // A thick-sheet disturbance the inner loop is still removing: delivered ≠ followed.
    line.thick_disturbance_pct = 2.0;
    let mut scans = Vec::new();
    for _ in 0..8 {
        scans.push(line.thick_um());
        line.step(&mut c);
    }
    assert!(c.report().outer.ran);
    let mean = scans.iter().sum::<f64>() / scans.len() as f64;
    let followed = c.report().inner.working_sp;
    assert!((mean - followed).abs() > 1.0, "the test needs a tracking error: {mean} vs {followed}");
    assert_abs_diff_eq!(c.report().outer.u_applied, mean, epsilon = 1e-9);
}

/// What the faceplates show between samples: a command since the last sample is in the working
/// setpoint and the output at once, not a tick later.
#[test]
fn setpoint_and_output_now_include_a_command_since_the_last_sample() {
    let mut line = LinearLine::new();
    let mut c = Cascade::new(test_config(), line.speed()).unwrap();
    run(&mut line, &mut c, 16);
    c.set_mode(LoopId::Inner, Mode::Auto).unwrap();
    run(&mut line, &mut c, 4);
    let before = c.report().outer.out;
    // The outer output tracks the inner setpoint while the cascade is open.
    c.set_setpoint(LoopId::Inner, before + 20.0).unwrap();
    assert_abs_diff_eq!(c.report().outer.out, before, epsilon = 1e-9);
    assert_abs_diff_eq!(c.output(LoopId::Outer), before + 20.0, epsilon = 1e-9);
    assert_abs_diff_eq!(c.working_setpoint(LoopId::Inner), before + 20.0, epsilon = 1e-9);
    // Closed before the next sample: the inner loop follows, and the outer output is, that value.
    c.set_mode(LoopId::Inner, Mode::Cas).unwrap();
    assert_abs_diff_eq!(c.output(LoopId::Outer), before + 20.0, epsilon = 1e-9);
    assert_abs_diff_eq!(c.working_setpoint(LoopId::Inner), before + 20.0, epsilon = 1e-9);
    run(&mut line, &mut c, 1);
    assert_abs_diff_eq!(c.report().outer.out, before + 20.0, epsilon = 1e-9);
    assert_abs_diff_eq!(c.output(LoopId::Outer), c.report().outer.out, epsilon = 1e-9);
    assert_abs_diff_eq!(c.output(LoopId::Inner), c.report().inner.out, epsilon = 1e-9);
}

/// The cascade's horizon rule (`N2_in · T_in ≤ N2_out · T_out`) holds for a tuning changed
/// while running, from either side, and a refused one changes nothing.
#[test]
fn a_tuning_change_is_refused_when_the_inner_horizon_would_outlast_the_outer_one() {
    use filmline::control::ControlError;
    use filmline::control::gpc::GpcTuning;
    let (_line, mut c) = commissioned(Algorithm::Gpc);
    let field = |r: Result<(), CascadeError>| match r {
        Err(CascadeError::Control(ControlError::Invalid { field, .. })) => Some(field),
        other => panic!("not refused: {other:?}"),
    };
    // The outer horizon is 8 × 120 s = 960 s: 64 inner samples of 15 s, and no more.
    let inner = GpcTuning { n2: 64, ..GpcTuning::PAPER_INNER };
    assert!(c.set_tuning(LoopId::Inner, inner).is_ok(), "exactly the outer horizon");
    let outer = GpcTuning { n2: 7, ..GpcTuning::PAPER_OUTER };
    assert_eq!(field(c.set_tuning(LoopId::Outer, outer)), Some("n2"), "840 s outer against 960 s inner");
    assert_eq!(c.loop_config(LoopId::Outer).tuning, GpcTuning::PAPER_OUTER, "a refused tuning was taken");
    // Shorter again, the outer change is taken.
    assert!(c.set_tuning(LoopId::Inner, GpcTuning::PAPER_INNER).is_ok());
    assert!(c.set_tuning(LoopId::Outer, outer).is_ok());
}

/// Samples missed (a stalled control task) break each identifier's run: the inner loop's at its
/// next sample, the outer loop's at its next two outer samples, and only there.
#[test]
fn missed_samples_break_each_identifiers_run_at_its_next_sample() {
    use filmline::control::rls::SkipReason;
    let (mut line, mut c) = commissioned(Algorithm::Gpc);
    run(&mut line, &mut c, 40);
    step_until_outer_runs(&mut line, &mut c);
    let skipped = |c: &Cascade, id| c.identifier(id).last_report().skipped;
    assert_ne!(skipped(&c, LoopId::Inner), Some(SkipReason::Gap));
    c.note_missed_samples();
    line.step(&mut c);
    assert_eq!(skipped(&c, LoopId::Inner), Some(SkipReason::Gap), "a break: the differences start again");
    assert!(!c.report().outer.ran);
    line.step(&mut c);
    assert_ne!(skipped(&c, LoopId::Inner), Some(SkipReason::Gap), "the next one follows on");
    // The outer loop's at its next two samples: the window the stall fell in is no regular
    // sample either.
    for k in 1..=2 {
        step_until_outer_runs(&mut line, &mut c);
        assert_eq!(skipped(&c, LoopId::Outer), Some(SkipReason::Gap), "outer sample {k} after the gap");
    }
    step_until_outer_runs(&mut line, &mut c);
    assert_ne!(skipped(&c, LoopId::Outer), Some(SkipReason::Gap));
}
