//! The offline runner against the scenario library: determinism, commissioning, the acceptance
//! thresholds (on shortened runs), and gauge faults holding the outputs.

use crate::scenarios::{base, library};
use filmline::control::modes::Mode;
use filmline::runner::{ControllerKind, Phase, RunOptions, RunOutput, run};
use filmline::scenario::Scenario;
use std::path::Path;

fn scenario(file: &str) -> Scenario {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios").join(file);
    Scenario::load(&p, &base()).unwrap()
}

fn go(s: &Scenario, kind: ControllerKind, duration_s: Option<f64>, keep_rows: bool) -> RunOutput {
    run(s, kind, RunOptions { duration_s, keep_rows }).unwrap()
}

/// A shortened run: the scenario up to 90 minutes after its last event.
fn shortened(s: &Scenario) -> f64 {
    let last = s.events.iter().map(|e| e.at.0).fold(s.commissioning.end_s(), f64::max);
    (last + 5400.0).min(s.duration_s)
}

#[test]
fn same_seed_same_output_other_seed_other_output() {
    let s = scenario("throughput_step.toml");
    let a = go(&s, ControllerKind::Cgpc, Some(3.0 * 3600.0), true);
    let b = go(&s, ControllerKind::Cgpc, Some(3.0 * 3600.0), true);
    assert_eq!(a.rows, b.rows);
    assert_eq!(a.log, b.log);
    let (mut ra, mut rb) = (a.report.clone(), b.report.clone());
    ra.wall_s = 0.0;
    rb.wall_s = 0.0;
    assert_eq!(ra, rb);
    let mut other = s.clone();
    other.config.sim.seed += 1;
    let c = go(&other, ControllerKind::Cgpc, Some(3.0 * 3600.0), true);
    assert_ne!(a.rows, c.rows);
}

/// Each run's algorithm is the runner's `--controller`: a base configuration's (the server's
/// start-up choice of the PI backup, say) changes nothing.
#[test]
fn the_controller_kind_alone_chooses_the_algorithm() {
    use filmline::control::cascade::Algorithm;
    let s = scenario("nominal.toml");
    let mut pi_configured = s.clone();
    pi_configured.config.cascade.algorithm = Algorithm::Pi;
    pi_configured.config.single.algorithm = Algorithm::Pi;
    for kind in [ControllerKind::Cgpc, ControllerKind::Gpc] {
        let (a, b) = (go(&s, kind, Some(2.0 * 3600.0), true), go(&pi_configured, kind, Some(2.0 * 3600.0), true));
        assert!(a.rows == b.rows, "{kind:?}: the configured algorithm changed the run");
    }
}

/// The single loop has no thick setpoint: a stretch step (which changes the thick sheet its
/// thin setpoint needs) is no setpoint travel; a grade change is, at the stretch in force.
#[test]
fn the_single_loops_setpoint_travel_is_its_own_setpoints() {
    let s = scenario("stretch_step.toml");
    let out = go(&s, ControllerKind::Gpc, Some(5.0 * 3600.0), false);
    assert_eq!(out.report.thick_sp_travel_um, 0.0);
    let g = scenario("grade_change.toml");
    let out = go(&g, ControllerKind::Gpc, None, false);
    let moved: f64 = g
        .events
        .iter()
        .filter(|e| e.at.0 >= out.report.kpi_from_s)
        .filter_map(|e| match e.action {
            filmline::scenario::Action::Setpoint { value, .. } => Some(value),
            _ => None,
        })
        .fold((85.0, 0.0), |(last, sum): (f64, f64), v| (v, sum + (v - last).abs()))
        .1;
    assert!(moved > 0.0, "the test needs a grade change");
    // At the nominal stretch (12.24), give or take the run's stretch noise.
    assert!(
        (out.report.thick_sp_travel_um - moved * 12.24).abs() < 0.01 * moved * 12.24,
        "{}",
        out.report.thick_sp_travel_um
    );
}

#[test]
fn one_row_per_inner_sample_and_the_commissioning_steps_in_order() {
    let s = scenario("nominal.toml");
    let out = go(&s, ControllerKind::Cgpc, Some(2.0 * 3600.0), true);
    assert_eq!(out.rows.len(), 2 * 3600 / 15);
    assert!((out.rows[0].t_s - 15.0).abs() < 1e-9);
    let phases: Vec<Phase> = out.rows.iter().map(|r| r.phase).collect();
    let first = |p| phases.iter().position(|&x| x == p).unwrap();
    assert!(first(Phase::Step1) < first(Phase::Step2) && first(Phase::Step2) < first(Phase::Run));
    // Step 1: outer open, inner in AUTO with its setpoint excited; step 2: cascade closed.
    let step1: Vec<_> = out.rows.iter().filter(|r| r.phase == Phase::Step1 && r.t_s > 60.0).collect();
    assert!(step1.iter().all(|r| r.outer_mode == Mode::Man && r.inner_mode == Mode::Auto));
    let sps: Vec<f64> = step1.iter().map(|r| r.thick_sp_um).collect();
    let (lo, hi) = sps.iter().fold((f64::MAX, f64::MIN), |(a, b), &v| (a.min(v), b.max(v)));
    assert!(hi - lo > 15.0, "inner setpoint not excited: {lo}…{hi}");
    // Step 2 excites the outer setpoint as the HMI's experiment does: a PRBS advanced once per
    // outer sample (8 inner ticks), each level held at least two of them, for random lengths.
    let step2: Vec<f64> = out.rows.iter().filter(|r| r.phase == Phase::Step2).map(|r| r.thin_sp_um).collect();
    let switches: Vec<usize> = (1..step2.len()).filter(|&i| step2[i] != step2[i - 1]).collect();
    let holds: Vec<usize> = switches.windows(2).map(|w| w[1] - w[0]).collect();
    assert!(holds.len() >= 5, "outer setpoint hardly excited: {holds:?}");
    assert!(holds.iter().all(|&n| n % 8 == 0 && n >= 16), "holds in ticks, whole outer samples ≥ 2: {holds:?}");
    assert!(holds.iter().any(|&n| n != holds[0]), "a square wave, not a PRBS: {holds:?}");
    assert!(
        out.rows
            .iter()
            .filter(|r| r.phase == Phase::Run)
            .all(|r| r.outer_mode == Mode::Auto && r.inner_mode == Mode::Cas)
    );
    assert!(out.log.iter().any(|l| l.text == "commissioning complete"));
    // The identified models carry the physics: −1 %/% for thickness vs speed, +1 %/% from the
    // thick sheet to the thin film.
    let gain = |m: &filmline::control::cascade::ModelSpec| m.b.iter().sum::<f64>() / m.a.iter().sum::<f64>();
    let gi = gain(&out.report.models.inner);
    let go_ = gain(out.report.models.outer.as_ref().unwrap());
    assert!((gi + 1.0).abs() < 0.15, "inner gain {gi}");
    assert!((go_ - 1.0).abs() < 0.15, "outer gain {go_}");
}

#[test]
fn pi_is_simc_tuned_from_the_models_the_commissioning_identified() {
    let s = scenario("nominal.toml");
    let (c, p) = (go(&s, ControllerKind::Cgpc, Some(7200.0), false), go(&s, ControllerKind::Pi, Some(7200.0), false));
    // Commissioning is the same procedure with the same seed, so the same models.
    assert_eq!(c.report.models, p.report.models);
    assert!(
        p.log.iter().any(|l| l.text.starts_with("PI cascade SIMC-tuned from the identified models")),
        "{:?}",
        p.log
    );
}

/// Thin-film KPIs of CGPC on every scenario of the library, and CGPC against the PI cascade on
/// the film-forming (`*throughput*`) ones.
#[test]
fn acceptance_thresholds_on_shortened_runs() {
    let mut failures = Vec::new();
    // The library the issue asks for: a file renamed away from its `*throughput*` (or `*fault*`,
    // `*grade*`, `*saturation*`) name would drop out of the check it is named for.
    let names: Vec<String> = library().iter().map(|f| f.file_stem().unwrap().to_string_lossy().into_owned()).collect();
    for want in [
        "nominal",
        "throughput_step",
        "throughput_walk",
        "throughput_surging",
        "stretch_step",
        "grade_change",
        "gauge_faults",
        "drive_saturation",
    ] {
        assert!(names.iter().any(|n| n == want), "no scenario {want} in {names:?}");
    }
    for f in library() {
        let name = f.file_stem().unwrap().to_string_lossy().into_owned();
        let s = Scenario::load(&f, &base()).unwrap();
        let d = shortened(&s);
        let run = go(&s, ControllerKind::Cgpc, Some(d), false);
        // Every event of the library took effect as asked (a refused setpoint would be judged on
        // nothing, a refused mode leave a loop open for hours).
        for l in &run.report.warnings {
            failures.push(format!("{name}: {}", l.text));
        }
        let cgpc = run.report;
        let judged_by_recovery = ["fault", "grade", "saturation"].iter().any(|k| name.contains(k));
        if judged_by_recovery {
            // Every disturbance the line can recover from is recovered from, with no windup
            // overshoot. Under a drive limit the film cannot be on target until the limit goes:
            // those events are judged at the moment the fault clears.
            for r in &cgpc.recovery {
                let blocked = name.contains("saturation") && !r.event.contains("cleared") && !r.event.contains("+0%");
                // An event the next one follows too soon to judge (a gauge fault cleared after
                // minutes) is judged with that next one.
                if !blocked && r.judged && !r.recovery_s.is_some_and(|t| t <= 1200.0) {
                    failures.push(format!("{name}: {} at {} s recovered in {:?}", r.event, r.at_s, r.recovery_s));
                }
                if r.overshoot_pct > 1.0 {
                    failures.push(format!("{name}: {} overshoot {:.2} %", r.event, r.overshoot_pct));
                }
            }
        } else if cgpc.thin.within_1pct < 0.99 {
            failures.push(format!("{name}: CGPC thin within ±1 % {:.4}", cgpc.thin.within_1pct));
        }
        if name.contains("throughput") {
            let pi = go(&s, ControllerKind::Pi, Some(d), false).report;
            let ratio = cgpc.thin.iae / pi.thin.iae;
            // On the slow random walk ≤ 0.7× is out of reach of any controller acting on the
            // drum: CGPC is already at the minimum-variance bound set by the drum → gauge-1
            // delay, and 0.7× the PI cascade's spread lies below that bound (README, "Status").
            let bound = if name.contains("walk") { 0.95 } else { 0.7 };
            if ratio > bound {
                failures.push(format!("{name}: IAE CGPC/PI {ratio:.3} > {bound}"));
            }
            if name.contains("walk") {
                let (Some(mv_c), Some(mv_p)) = (cgpc.thin.mv, pi.thin.mv) else {
                    failures.push(format!("{name}: no minimum-variance benchmark"));
                    continue;
                };
                if cgpc.thin.two_sigma_pct > 1.1 * mv_c.two_sigma_pct || mv_c.harris < 0.8 {
                    failures.push(format!("{name}: CGPC not at its MV bound: {:?} vs {mv_c:?}", cgpc.thin));
                }
                let target = 0.7 * pi.thin.two_sigma_pct;
                if target >= mv_c.two_sigma_pct.min(mv_p.two_sigma_pct) {
                    failures.push(format!("{name}: 0.7× PI (2σ {target:.3} %) is reachable: {mv_c:?} {mv_p:?}"));
                }
            }
        }
    }
    assert!(failures.is_empty(), "{failures:#?}");
}

#[test]
fn a_rejected_or_stale_scan_holds_the_output_and_is_reported() {
    let s = scenario("gauge_faults.toml");
    let out = go(&s, ControllerKind::Cgpc, Some(4.5 * 3600.0), true);
    let mut held = 0;
    for w in out.rows.windows(2) {
        let (prev, r) = (&w[0], &w[1]);
        if r.thick_pv_um.is_none() && r.inner_mode != Mode::Man {
            held += 1;
            // Held: the command is the speed the drive already follows (no move).
            assert!(
                (r.speed_cmd_m_per_min - prev.speed_cmd_m_per_min).abs() < 1e-3,
                "moved on a bad scan at {} s: {} → {}",
                r.t_s,
                prev.speed_cmd_m_per_min,
                r.speed_cmd_m_per_min
            );
        }
        // Never a wild move: the thick-sheet setpoint moves at most one outer rate limit, the
        // speed at most its own.
        assert!((r.thick_sp_um - prev.thick_sp_um).abs() <= 30.0 + 1e-9, "setpoint jump at {}", r.t_s);
        assert!((r.speed_cmd_m_per_min - prev.speed_cmd_m_per_min).abs() <= 0.6 + 1e-9);
    }
    assert!(held >= 16, "only {held} held samples");
    let texts: Vec<&str> = out.log.iter().map(|l| l.text.as_str()).collect();
    for want in [
        "thick gauge: scan not used (identical to the previous scan (frozen gauge))",
        "thin gauge: scan not used (no scan since the last sample)",
        "thick gauge: scan not used (unconfirmed jump (spike))",
    ] {
        assert!(texts.contains(&want), "no `{want}` in {texts:#?}");
    }
    assert!(texts.iter().any(|t| t.starts_with("thick gauge: good again after")));
    assert!(out.report.rejected_scans.thick > 0);
}

#[test]
fn a_drive_trip_sheds_to_man_and_the_cascade_closes_again_bumplessly() {
    let s = scenario("drive_saturation.toml");
    let out = go(&s, ControllerKind::Cgpc, None, true);
    let trip = out.rows.iter().position(|r| !r.drive_ready).unwrap();
    assert_eq!(out.rows[trip].inner_mode, Mode::Man);
    assert_eq!(out.rows[trip].outer_mode, Mode::Man);
    assert!(out.log.iter().any(|l| l.text.contains("drive not ready")));
    let back = trip + out.rows[trip..].iter().position(|r| r.inner_mode == Mode::Cas).unwrap();
    let (a, b) = (&out.rows[back - 1], &out.rows[back]);
    assert!((a.speed_cmd_m_per_min - b.speed_cmd_m_per_min).abs() < 0.05, "bump on re-engaging: {a:?} → {b:?}");
    assert_eq!(out.rows.last().unwrap().outer_mode, Mode::Auto);
}

#[test]
fn a_new_fault_replaces_the_pending_clearing_of_the_previous_one() {
    let text = r#"
name = "overlap"
duration = "2h"
seed = 9
[commissioning]
mode = "configured"
[[events]]
at = "30min"
kind = "gauge_fault"
gauge = "thick"
fault = { kind = "off_sheet" }
duration = "2min"
[[events]]
at = "31min"
kind = "gauge_fault"
gauge = "thick"
fault = { kind = "off_sheet" }
duration = "5min"
"#;
    let s = Scenario::from_toml(text, &base()).unwrap();
    let out = go(&s, ControllerKind::Cgpc, None, true);
    let bad: Vec<f64> = out.rows.iter().filter(|r| r.thick_pv_um.is_none()).map(|r| r.t_s).collect();
    // Off-sheet from 30 min to 36 min, not cleared at 32 min by the first fault's clearing.
    assert!(bad.iter().any(|&t| t > 34.0 * 60.0 && t < 36.0 * 60.0), "{bad:?}");
    assert!(bad.iter().all(|&t| t < 36.5 * 60.0), "{bad:?}");
    assert_eq!(out.log.iter().filter(|l| l.text == "thick gauge fault cleared").count(), 1);
}

#[test]
fn a_run_shorter_than_commissioning_is_refused() {
    let s = scenario("nominal.toml");
    let e = run(&s, ControllerKind::Cgpc, RunOptions { duration_s: Some(3600.0), keep_rows: false }).unwrap_err();
    assert!(matches!(e, filmline::runner::RunError::Duration(_)), "{e}");
}

/// Recovery is judged for the thick sheet too, after the same events: on a throughput step the
/// inner loop brings the thick sheet back before the thin film (150 m further on) is back.
#[test]
fn the_thick_sheet_recovers_from_a_throughput_step_before_the_thin_film() {
    let s = scenario("throughput_step.toml");
    let r = go(&s, ControllerKind::Cgpc, Some(shortened(&s)), false).report;
    assert!(!r.recovery.is_empty());
    let events =
        |v: &[filmline::runner::kpi::Recovery]| v.iter().map(|x| (x.event.clone(), x.at_s)).collect::<Vec<_>>();
    assert_eq!(events(&r.thick_recovery), events(&r.recovery));
    for (thick, thin) in r.thick_recovery.iter().zip(&r.recovery) {
        let (a, b) = (thick.recovery_s.expect("thick recovered"), thin.recovery_s.expect("thin recovered"));
        assert!(a > 0.0 && a < b, "{}: thick {a} s, thin {b} s", thick.event);
        assert!(thick.overshoot_pct < 1.0, "{thick:?}");
    }
}

/// The grade ramp: each controller's thin-film setpoint goes down at 0.25 µm/min, in steps of
/// its own loop's period, and nothing is refused.
#[test]
fn a_scenario_ramp_moves_each_controllers_setpoint_at_its_rate() {
    let s = scenario("grade_ramp.toml");
    for (kind, step_um) in [(ControllerKind::Cgpc, 0.5), (ControllerKind::Pi, 0.5), (ControllerKind::Gpc, 0.0625)] {
        let out = go(&s, kind, Some(2.0 * 3600.0 + 1500.0), true);
        assert!(!out.log.iter().any(|l| l.text.contains("refused")), "{kind:?}: {:?}", out.log);
        let ramp: Vec<&filmline::runner::Row> = out.rows.iter().filter(|r| r.t_s >= 7200.0).collect();
        let largest = ramp.windows(2).map(|w| (w[1].thin_sp_um - w[0].thin_sp_um).abs()).fold(0.0, f64::max);
        assert!((largest - step_um).abs() < 1e-9, "{kind:?}: steps of {largest} µm");
        // 20 min in: 5 µm down (within one step).
        let at = ramp.iter().find(|r| r.t_s >= 7200.0 + 1200.0).unwrap();
        assert!((at.thin_sp_um - 80.0).abs() <= step_um + 1e-9, "{kind:?}: {} at {} s", at.thin_sp_um, at.t_s);
    }
}

/// A scenario that runs is a scenario that did what it says: a setpoint event just after the
/// commissioning is applied (not overwritten by the commissioning's last act), and the events
/// a run refuses or cannot do as asked are in its `warnings`.
#[test]
fn a_run_does_what_its_scenario_says_or_warns() {
    // 100 lanes: a simulator step that is not a binary fraction. Line time (a count of steps)
    // lands on the commissioning's end here without the runner's 1e-6 tolerance too, so this
    // checks the event after commissioning, not that tolerance (which is defensive).
    let auto = r#"
name = "just after"
duration = "3h"
seed = 4
[config.sim]
lanes = 100
[commissioning]
mode = "auto"
step1 = "30min"
step2 = "30min"
[[events]]
at = "3615s"
kind = "setpoint"
loop = "outer"
value = 75.0
"#;
    let s = Scenario::from_toml(auto, &base()).unwrap();
    let out = go(&s, ControllerKind::Cgpc, Some(4200.0), true);
    let after: Vec<f64> = out.rows.iter().filter(|r| r.t_s > 3630.0).map(|r| r.thin_sp_um).collect();
    assert!(!after.is_empty() && after.iter().all(|&v| v == 75.0), "{after:?}");
    assert!(out.report.warnings.is_empty(), "{:?}", out.report.warnings);

    // The inner loop is in CAS: its setpoint is the outer loop's, the event is refused.
    let refused = r#"
name = "refused"
duration = "1h"
seed = 4
[commissioning]
mode = "configured"
[[events]]
at = "30min"
kind = "setpoint"
loop = "inner"
value = 1000.0
[[events]]
at = "40min"
kind = "throughput_ramp"
pct = -20.0
over = "1s"
"#;
    let s = Scenario::from_toml(refused, &base()).unwrap();
    let r = go(&s, ControllerKind::Cgpc, None, false).report;
    let texts: Vec<&str> = r.warnings.iter().map(|w| w.text.as_str()).collect();
    assert_eq!(texts.len(), 2, "{texts:?}");
    assert!(texts[0].starts_with("inner setpoint 1000 refused"), "{texts:?}");
    assert!(texts[1].contains("fastest ramp (100 %/min): it takes 12.0 s"), "{texts:?}");
    assert!(r.warnings.iter().all(|w| w.warning));

    // An operator's MAN before the automatic start closed the loops stands.
    let man = r#"
name = "early MAN"
duration = "1h"
seed = 4
[commissioning]
mode = "configured"
[[events]]
at = "10s"
kind = "mode"
loop = "outer"
mode = "MAN"
"#;
    let s = Scenario::from_toml(man, &base()).unwrap();
    let out = go(&s, ControllerKind::Cgpc, None, true);
    assert!(out.rows.iter().all(|r| r.outer_mode == Mode::Man), "the automatic start closed the outer loop");
    assert_eq!(out.report.warnings.len(), 1, "{:?}", out.report.warnings);
    assert!(out.report.warnings[0].text.contains("not closed automatically"));

    // An inner AUTO early on: whatever it does, the PI run is PI (not the CGPC run again) and
    // the single loop, for which it means nothing, still closes.
    let early_auto = man.replace("loop = \"outer\"\nmode = \"MAN\"", "loop = \"inner\"\nmode = \"AUTO\"");
    assert!(early_auto.contains("mode = \"AUTO\""));
    let s = Scenario::from_toml(&early_auto, &base()).unwrap();
    let runs: Vec<RunOutput> = ControllerKind::ALL.into_iter().map(|k| go(&s, k, None, true)).collect();
    assert_ne!(runs[0].report.thick.iae, runs[1].report.thick.iae, "the PI cascade ran as CGPC");
    for out in &runs {
        assert_eq!(out.rows.last().unwrap().outer_mode, Mode::Auto, "{:?}", out.report.warnings);
    }
}

/// A scenario with the automatic commissioning (30 + 30 min, seed 4) and one event (its TOML
/// lines).
fn auto_commissioned(name: &str, duration: &str, event: &str) -> String {
    format!(
        "name = \"{name}\"\nduration = \"{duration}\"\nseed = 4\n[commissioning]\nmode = \"auto\"\nstep1 = \"30min\"\n\
         step2 = \"30min\"\n[[events]]\n{event}\n"
    )
}

/// A drive trip during the automatic commissioning sheds the loops, and nothing closes them
/// again (mode events belong after it): the run says so instead of going on as if commissioned.
#[test]
fn a_fault_that_sheds_the_loops_during_commissioning_is_warned() {
    let trip = "at = \"45min\"\nkind = \"drive_fault\"\nfault = { kind = \"trip\" }\nduration = \"1min\"";
    let text = auto_commissioned("trip while commissioning", "2h", trip);
    let s = Scenario::from_toml(&text, &base()).unwrap();
    for kind in [ControllerKind::Cgpc, ControllerKind::Gpc] {
        let r = go(&s, kind, None, false).report;
        let texts: Vec<&str> = r.warnings.iter().map(|w| w.text.as_str()).collect();
        assert!(texts.iter().any(|t| t.starts_with("commissioning interrupted")), "{kind:?}: {texts:?}");
    }
    // Without the fault: no such warning.
    let clean = Scenario::from_toml(&text[..text.find("[[events]]").unwrap()], &base()).unwrap();
    let r = go(&clean, ControllerKind::Cgpc, None, false).report;
    assert!(r.warnings.is_empty(), "{:?}", r.warnings);
}

/// A fault from the start that refuses the loops' modes delays the automatic commissioning: the
/// steps it shortens (a drive trip: both steps pass before the drive is back) are warned,
/// and the KPIs start when the commissioning really ended, not when it was planned to.
#[test]
fn a_commissioning_the_line_delays_is_warned_and_the_kpis_start_when_it_ended() {
    let text = |fault: &str, lasting: &str| {
        auto_commissioned("a fault at the start", "3h", &format!("at = \"0s\"\n{fault}\nduration = \"{lasting}\""))
    };
    let shortened = |r: &filmline::runner::RunReport| -> Vec<String> {
        r.warnings.iter().filter(|w| w.text.starts_with("commissioning shortened")).map(|w| w.text.clone()).collect()
    };
    let s =
        Scenario::from_toml(&text("kind = \"drive_fault\"\nfault = { kind = \"trip\" }", "70min"), &base()).unwrap();
    for kind in [ControllerKind::Cgpc, ControllerKind::Gpc] {
        let out = go(&s, kind, None, true);
        let first_run = out.rows.iter().find(|r| r.phase == Phase::Run).unwrap().t_s;
        assert!(first_run > 4200.0 - 1e-6, "{kind:?}: commissioning ended at {first_run} s");
        assert!((out.report.kpi_from_s - first_run).abs() < 1e-6, "{kind:?}: {}", out.report.kpi_from_s);
        let w = shortened(&out.report);
        let want = if kind == ControllerKind::Gpc { 1 } else { 2 };
        assert_eq!(w.len(), want, "{kind:?}: {:?}", out.report.warnings);
    }
    // Gauge 2 off the sheet through step 2: step 1 runs in full, the cascade closes late.
    let off_sheet = "kind = \"gauge_fault\"\ngauge = \"thin\"\nfault = { kind = \"off_sheet\" }";
    let s = Scenario::from_toml(&text(off_sheet, "45min"), &base()).unwrap();
    let r = go(&s, ControllerKind::Cgpc, None, false).report;
    let w = shortened(&r);
    assert!(w.len() == 1 && w[0].contains("step 2"), "{:?}", r.warnings);
    assert_eq!(r.kpi_from_s, 3600.0);
    // A trip during step 1 sheds the loops once they were closed: warned as interrupted, not
    // also as a step 2 refused at first.
    let trip = "kind = \"drive_fault\"\nfault = { kind = \"trip\" }";
    let s = Scenario::from_toml(&text(trip, "1min").replace("at = \"0s\"", "at = \"10min\""), &base()).unwrap();
    let r = go(&s, ControllerKind::Cgpc, None, false).report;
    assert!(r.warnings.iter().any(|w| w.text.starts_with("commissioning interrupted")), "{:?}", r.warnings);
    assert!(shortened(&r).is_empty(), "{:?}", r.warnings);
}

/// A setpoint event after the planned end of a commissioning the line delayed is applied when
/// the commissioning ends (which sets the setpoint itself), said, not lost; events during the
/// delay are not judged, and the KPIs start after the sample the commissioning ended on.
#[test]
fn a_setpoint_during_a_delayed_commissioning_is_applied_when_it_ends() {
    let events = "at = \"0s\"\nkind = \"drive_fault\"\nfault = { kind = \"trip\" }\nduration = \"70min\"\n\
                  [[events]]\nat = \"3700s\"\nkind = \"setpoint\"\nloop = \"outer\"\nvalue = 75.0\n\
                  [[events]]\nat = \"3800s\"\nkind = \"throughput_step\"\npct = 1.0";
    let s = Scenario::from_toml(&auto_commissioned("late", "3h", events), &base()).unwrap();
    for kind in [ControllerKind::Cgpc, ControllerKind::Gpc] {
        let out = go(&s, kind, None, true);
        let r = &out.report;
        assert!(r.kpi_from_s > 4200.0 - 1e-6, "{kind:?}: {}", r.kpi_from_s);
        let texts: Vec<&str> = r.warnings.iter().map(|w| w.text.as_str()).collect();
        assert!(
            texts.iter().any(|t| t.starts_with("outer setpoint 75") && t.contains("applied when it ends")),
            "{kind:?}: {texts:?}"
        );
        let last = out.rows.last().unwrap();
        assert_eq!(last.thin_sp_um, 75.0, "{kind:?}: the grade change was lost");
        let run: Vec<_> = out.rows.iter().filter(|row| row.phase == Phase::Run).collect();
        assert!(run.iter().all(|row| row.thin_sp_um == 75.0), "{kind:?}: {:?}", run[0]);
        let events: Vec<(&str, f64)> = r.recovery.iter().map(|e| (e.event.as_str(), e.at_s)).collect();
        // The trip's clearing came in the sample the commissioning ended on: judged, as at the
        // planned end; the throughput step during the delay is not.
        assert!(events.contains(&("outer setpoint 75", r.kpi_from_s)), "{kind:?}: {events:?}");
        assert!(events.iter().all(|(_, at)| *at > r.kpi_from_s - 15.0), "{kind:?}: {events:?}");
        let after = out.rows.iter().filter(|row| row.t_s > r.kpi_from_s + 1e-9).count() as u64;
        assert_eq!(r.thin.samples, after, "{kind:?}: KPI samples");
    }
}

/// A disturbance at the very end of an on-time commissioning is judged (the KPIs start on the
/// next sample); a setpoint event kept waiting by a commissioning that never ends is said.
#[test]
fn an_event_at_the_end_of_the_commissioning_is_judged_and_a_setpoint_never_applied_is_said() {
    let step = "at = \"60min\"\nkind = \"throughput_step\"\npct = 2.0";
    let s = Scenario::from_toml(&auto_commissioned("at the end", "3h", step), &base()).unwrap();
    let r = go(&s, ControllerKind::Cgpc, None, false).report;
    assert_eq!(r.kpi_from_s, 3600.0);
    assert!(r.recovery.iter().any(|e| e.event == "throughput step +2%" && e.at_s == 3600.0), "{:?}", r.recovery);
    // A trip that never clears: the commissioning never ends, the grade change waits for ever.
    let events = "at = \"0s\"\nkind = \"drive_fault\"\nfault = { kind = \"trip\" }\n\
                  [[events]]\nat = \"70min\"\nkind = \"setpoint\"\nloop = \"outer\"\nvalue = 75.0";
    let s = Scenario::from_toml(&auto_commissioned("never", "3h", events), &base()).unwrap();
    let r = go(&s, ControllerKind::Cgpc, None, false).report;
    let texts: Vec<&str> = r.warnings.iter().map(|w| w.text.as_str()).collect();
    assert!(
        texts
            .iter()
            .any(|t| t.starts_with("1 setpoint event(s) waiting") && t.ends_with("never applied: it did not end")),
        "{texts:?}"
    );
}

/// An event after the run's last sample, or a run no longer than the commissioning plus one
/// sample, is refused when the scenario loads, naming the key.
#[test]
fn a_scenario_whose_run_cannot_reach_an_event_is_refused() {
    let with = |extra: &str, duration: &str| {
        let text = format!(
            "name = \"t\"\nduration = \"{duration}\"\nseed = 1\n[commissioning]\nmode = \"auto\"\nstep1 = \"20min\"\nstep2 = \"20min\"\n{extra}"
        );
        Scenario::from_toml(&text, &base()).map(|_| ()).map_err(|e| e.key)
    };
    let late = "[[events]]\nat = \"3605s\"\nkind = \"throughput_step\"\npct = 1.0\n";
    assert_eq!(with(late, "3610s"), Err("events[0].at".into()), "the last sample is at 3600 s");
    assert_eq!(with(late, "3620s"), Ok(()));
    assert_eq!(with("", "2410s"), Err("duration".into()), "commissioning 2400 s + one 15 s sample");
    assert_eq!(with("", "2415.5s"), Ok(()));
}

/// The outer loop's benchmark delay is the line's: a step of the thick-sheet setpoint at an
/// outer sample (what an outer move does) first shows in the `outer_delay`-th window mean of
/// gauge 2 after it, not before. (With gauge noise near zero, and the outer loop open.)
#[test]
fn the_outer_benchmark_delay_is_the_delay_the_line_shows() {
    let text = "name = \"delay probe\"\nduration = \"70min\"\nseed = 1\n[commissioning]\nmode = \"configured\"\n\
        [noise]\nthick_gauge_um = 0.001\nthin_gauge_um = 0.0001\n\
        [[events]]\nat = \"30min\"\nkind = \"mode\"\nloop = \"outer\"\nmode = \"MAN\"\n\
        [[events]]\nat = \"31min\"\nkind = \"mode\"\nloop = \"inner\"\nmode = \"AUTO\"\n\
        [[events]]\nat = \"60min\"\nkind = \"setpoint\"\nloop = \"inner\"\nvalue = 1050.0\n";
    let s = Scenario::from_toml(text, &base()).unwrap();
    let c = &s.config.cascade;
    let per_outer = (c.outer_period_s / c.inner_period_s).round() as usize;
    let want = filmline::runtime::performance::outer_delay(c.outer.model.delay, c.inner.model.delay, per_outer);
    let out = go(&s, ControllerKind::Cgpc, None, true);
    // The outer samples from the step on (it falls on one: 3600 s is a multiple of 120 s).
    let outer: Vec<(f64, f64)> =
        out.rows.iter().filter(|r| r.t_s >= 3600.0).filter_map(|r| r.outer_pv_um.map(|v| (r.t_s, v))).collect();
    assert_eq!(outer[0].0, 3600.0, "the step is not at an outer sample: {:?}", &outer[..3]);
    let before = outer[0].1;
    let first = outer.iter().position(|&(_, v)| (v - before).abs() > 0.05).expect("the thin film never moved");
    assert_eq!(first, want, "first window mean to move: {:?}", &outer[..first + 1]);
    assert_eq!(want, 2, "the shipped configuration's delays changed: check the test still probes the point");
}

/// An event in the commissioning's last sample is judged when the KPIs start (its transient is
/// in their window), as when the line delays the commissioning; one before that sample is not.
#[test]
fn an_event_in_the_last_sample_of_commissioning_is_judged() {
    let judged_at = |at_s: f64| {
        let step = format!("at = {at_s}\nkind = \"throughput_step\"\npct = 2.0");
        let s = Scenario::from_toml(&auto_commissioned("last sample", "2h", &step), &base()).unwrap();
        let r = go(&s, ControllerKind::Cgpc, None, false).report;
        r.recovery.iter().map(|x| x.at_s).collect::<Vec<_>>()
    };
    // Commissioning ends at 3600 s, its last sample is (3585, 3600].
    assert_eq!(judged_at(3590.0), [3590.0]);
    assert_eq!(judged_at(3580.0), Vec::<f64>::new());
}
