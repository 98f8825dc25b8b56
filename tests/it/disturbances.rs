//! The simulator's disturbances and faults, and the scan checks that guard the loops from them.

use approx::assert_abs_diff_eq;
use filmline::plant::disturbance::{DRIVE_TRIP_CODE, Disturbances, DriveFault, GaugeFault};
use filmline::plant::sim::{SimConfig, SimLine};
use filmline::plant::{GaugeId, LineCommand, LineEvent, ScanStatus};
use filmline::runtime::measurement::{GaugeChannel, QualityEvent, Rejection, ScanChecks, Verdict};

fn quiet() -> SimConfig {
    SimConfig { noise_thick_um: 0.0, noise_thin_um: 0.0, ..SimConfig::default() }
}

/// Advances `n` steps; returns the events.
fn advance(line: &mut SimLine, n: usize) -> Vec<LineEvent> {
    let mut ev = Vec::new();
    for _ in 0..n {
        line.advance(&mut ev);
    }
    ev
}

fn scans(ev: &[LineEvent], g: GaugeId) -> Vec<(Option<f64>, u16, ScanStatus)> {
    ev.iter()
        .filter_map(|e| match *e {
            LineEvent::Scan { gauge, mean_um, valid_lanes, status, .. } if gauge == g => {
                Some((mean_um, valid_lanes, status))
            }
            _ => None,
        })
        .collect()
}

/// Gauge 1's lane readings: lane, value (bits), valid.
fn thick_readings(ev: &[LineEvent]) -> Vec<(u16, u64, bool)> {
    ev.iter()
        .filter_map(|e| match *e {
            LineEvent::Lane { gauge: GaugeId::Thick, lane, thickness_um, valid, .. } => {
                Some((lane, thickness_um.to_bits(), valid))
            }
            _ => None,
        })
        .collect()
}

fn set(line: &mut SimLine, f: impl FnOnce(&mut Disturbances)) {
    let mut d = line.disturbances().clone();
    f(&mut d);
    line.set_disturbances(d).unwrap();
}

#[test]
fn throughput_and_stretch_offsets_scale_the_sheet_and_the_film() {
    let mut line = SimLine::new(quiet()).unwrap();
    advance(&mut line, 10);
    set(&mut line, |d| d.throughput_pct = -3.0);
    advance(&mut line, 64 * 20);
    assert_abs_diff_eq!(line.thick_at_gauge_um(), 1040.4 * 0.97, epsilon = 1e-6);
    assert_abs_diff_eq!(line.thin_at_gauge_um(), 85.0 * 0.97, epsilon = 1e-6);
    set(&mut line, |d| d.md_stretch_pct = 2.0);
    advance(&mut line, 64 * 20);
    assert_abs_diff_eq!(line.thick_at_gauge_um(), 1040.4 * 0.97, epsilon = 1e-6);
    assert_abs_diff_eq!(line.thin_at_gauge_um(), 85.0 * 0.97 / 1.02, epsilon = 1e-6);
}

#[test]
fn a_ramp_takes_its_time_and_surging_has_its_period() {
    let mut line = SimLine::new(quiet()).unwrap();
    set(&mut line, |d| {
        d.throughput_pct = 2.0;
        d.throughput_ramp_pct_per_min = 1.0;
    });
    let t0 = line.time_s();
    // Halfway (1 min) the throughput is up 1 %.
    while line.time_s() < t0 + 60.0 - 1e-9 {
        advance(&mut line, 1);
    }
    assert_abs_diff_eq!(line.throughput_kg_per_h(), 3000.0 * 1.01, epsilon = 0.1);
    advance(&mut line, 64 * 8);
    assert_abs_diff_eq!(line.throughput_kg_per_h(), 3000.0 * 1.02, epsilon = 1e-9);
    let mut line = SimLine::new(quiet()).unwrap();
    set(&mut line, |d| {
        d.surge_amplitude_pct = 1.5;
        d.surge_period_s = 120.0;
    });
    let mut q = Vec::new();
    for _ in 0..(240.0 / line.config().step_s()) as usize {
        advance(&mut line, 1);
        q.push(line.throughput_kg_per_h());
    }
    let (lo, hi) = q.iter().fold((f64::MAX, f64::MIN), |(a, b), &v| (a.min(v), b.max(v)));
    assert_abs_diff_eq!(hi, 3000.0 * 1.015, epsilon = 0.5);
    assert_abs_diff_eq!(lo, 3000.0 * 0.985, epsilon = 0.5);
}

#[test]
fn the_random_walk_is_seeded_and_mean_reverting() {
    let walk = |seed| {
        let mut line = SimLine::new(SimConfig { seed, ..quiet() }).unwrap();
        set(&mut line, |d| {
            d.throughput_walk_pct_per_sqrt_h = 2.0;
            d.throughput_walk_tau_s = 600.0;
        });
        let mut q = Vec::new();
        for _ in 0..4 * 3600 {
            advance(&mut line, 4); // ~1 s
            q.push(line.throughput_kg_per_h() / 30.0 - 100.0);
        }
        q
    };
    let (a, b, c) = (walk(1), walk(1), walk(2));
    assert_eq!(a, b);
    assert_ne!(a, c);
    // Stationary σ of an OU walk: σ_h · √(τ / 2h) = 2 · √(600 / 7200) ≈ 0.58 %.
    let var = a.iter().map(|v| v * v).sum::<f64>() / a.len() as f64;
    assert!(var.sqrt() > 0.25 && var.sqrt() < 1.2, "σ = {}", var.sqrt());
}

/// A time constant shorter than the simulator's step (0.23 s) is a fast, small wobble, not an
/// explosion (an explicit Euler update flips sign and grows once dt > 2τ).
#[test]
fn a_random_walk_faster_than_the_step_stays_at_its_stationary_spread() {
    let mut line = SimLine::new(SimConfig { seed: 5, ..quiet() }).unwrap();
    set(&mut line, |d| {
        d.throughput_walk_pct_per_sqrt_h = 20.0;
        d.throughput_walk_tau_s = 0.05;
    });
    let mut q = Vec::new();
    for _ in 0..20_000 {
        advance(&mut line, 1);
        q.push(line.throughput_kg_per_h() / 30.0 - 100.0);
    }
    // Stationary σ: 20 · √(0.05 / 7200) ≈ 0.053 %.
    let sd = (q.iter().map(|v| v * v).sum::<f64>() / q.len() as f64).sqrt();
    assert!(sd > 0.04 && sd < 0.065, "σ = {sd}");
    assert!(q.iter().all(|v| v.abs() < 0.5), "worst {}", q.iter().fold(0.0_f64, |m, v| m.max(v.abs())));
}

#[test]
fn gauge_faults_show_on_the_gauge_only() {
    let mut line = SimLine::new(SimConfig::default()).unwrap();
    let ev = advance(&mut line, 64 * 2);
    let good = scans(&ev, GaugeId::Thick);
    assert_eq!(good.len(), 2);
    // Frozen: the last scan again, bit for bit, readings and mean.
    set(&mut line, |d| d.thick_gauge = GaugeFault::Frozen);
    let ev_frozen = advance(&mut line, 64 * 2);
    let frozen = scans(&ev_frozen, GaugeId::Thick);
    assert_eq!(frozen.len(), 2);
    assert_eq!(frozen[0].0.unwrap().to_bits(), good[1].0.unwrap().to_bits());
    assert_eq!(frozen[1].0, frozen[0].0);
    let (live, replayed) = (thick_readings(&ev), thick_readings(&ev_frozen));
    let last_live = &live[64..];
    assert_eq!(last_live.len(), 64);
    assert_eq!(&replayed[..64], last_live);
    assert_eq!(&replayed[64..], last_live);
    // Frozen from the start: no scan to repeat, so no reading counts as valid (not 0 µm).
    let mut fresh = SimLine::new(SimConfig::default()).unwrap();
    set(&mut fresh, |d| d.thick_gauge = GaugeFault::Frozen);
    let ev = advance(&mut fresh, 64 * 2);
    let lanes: Vec<bool> = thick_readings(&ev).into_iter().map(|(_, _, valid)| valid).collect();
    assert!(!lanes.is_empty() && lanes.iter().all(|v| !v), "{lanes:?}");
    assert!(scans(&ev, GaugeId::Thick).iter().all(|s| s.0.is_none() && s.1 == 0), "{:?}", scans(&ev, GaugeId::Thick));
    // Dropout: silence.
    set(&mut line, |d| d.thick_gauge = GaugeFault::Dropout);
    let ev = advance(&mut line, 64 * 2);
    assert!(!ev.iter().any(|e| matches!(
        e,
        LineEvent::Lane { gauge: GaugeId::Thick, .. } | LineEvent::Scan { gauge: GaugeId::Thick, .. }
    )));
    assert_eq!(scans(&ev, GaugeId::Thin).len(), 2, "the other gauge carries on");
    // Off-sheet: flagged, no mean, no valid readings.
    set(&mut line, |d| d.thick_gauge = GaugeFault::OffSheet);
    let ev = advance(&mut line, 64);
    assert_eq!(scans(&ev, GaugeId::Thick), vec![(None, 0, ScanStatus::OffSheet)]);
    // Spikes: whole scans offset by ±size.
    set(&mut line, |d| d.thick_gauge = GaugeFault::Spikes { probability: 1.0, size_pct: 20.0 });
    let ev = advance(&mut line, 64 * 4);
    assert_eq!(scans(&ev, GaugeId::Thick).len(), 4);
    for (m, _, _) in scans(&ev, GaugeId::Thick) {
        let r = m.unwrap() / line.thick_at_gauge_um();
        assert!((r - 1.2).abs() < 0.01 || (r - 0.8).abs() < 0.01, "{r}");
    }
    set(&mut line, |d| d.thick_gauge = GaugeFault::None);
    let ev = advance(&mut line, 64);
    let m = scans(&ev, GaugeId::Thick)[0].0.unwrap();
    assert!((m / line.thick_at_gauge_um() - 1.0).abs() < 0.01);
}

#[test]
fn drive_faults_trip_slow_and_cap_the_drum() {
    let mut line = SimLine::new(quiet()).unwrap();
    set(&mut line, |d| d.drive = DriveFault::Trip);
    line.command(LineCommand::Speed { m_per_min: 35.0 });
    let ev = advance(&mut line, 64);
    assert_abs_diff_eq!(line.speed(), 30.0, epsilon = 1e-9);
    assert!(matches!(ev.last(), Some(LineEvent::Drive { ready: false, fault: Some(DRIVE_TRIP_CODE), .. })));
    // Cleared: it follows the stored setpoint at its own rate (1 m/min/s).
    set(&mut line, |d| d.drive = DriveFault::None);
    let ev = advance(&mut line, 64);
    assert_abs_diff_eq!(line.applied_setpoint(), 35.0, epsilon = 1e-9);
    assert!(matches!(ev.last(), Some(LineEvent::Drive { ready: true, fault: None, .. })));
    // Rate limit: 0.01 m/min/s for 15 s moves the ramp 0.15 m/min.
    set(&mut line, |d| d.drive = DriveFault::RateLimit { m_per_min_per_s: 0.01 });
    line.command(LineCommand::Speed { m_per_min: 30.0 });
    advance(&mut line, 64);
    assert_abs_diff_eq!(line.applied_setpoint(), 35.0 - 0.15, epsilon = 1e-6);
    // Speed limit: the accepted setpoint stops at the cap.
    set(&mut line, |d| d.drive = DriveFault::SpeedLimit { max_m_per_min: 31.0 });
    line.command(LineCommand::Speed { m_per_min: 40.0 });
    advance(&mut line, 64 * 4);
    assert_abs_diff_eq!(line.applied_setpoint(), 31.0, epsilon = 1e-9);
    assert!(line.speed() <= 31.0 + 1e-9);
}

/// A trip (or a disabled drive) holds the drum where it is, also mid-ramp; once running again it
/// ramps from there. A speed cap below the drum's minimum holds it at the minimum, and the drive
/// reports the setpoint it follows, not one it cannot have.
#[test]
fn a_drive_tripped_or_disabled_mid_ramp_holds_its_speed_and_a_cap_below_the_minimum_is_the_minimum() {
    for stop in ["trip", "disable"] {
        let mut line = SimLine::new(quiet()).unwrap();
        line.command(LineCommand::Speed { m_per_min: 40.0 });
        advance(&mut line, 12);
        assert!(line.speed() > 30.5 && line.speed() < 39.0, "mid-ramp: {}", line.speed());
        match stop {
            "trip" => set(&mut line, |d| d.drive = DriveFault::Trip),
            _ => line.command(LineCommand::Enable { on: false }),
        }
        let held = line.speed();
        advance(&mut line, 64);
        assert_eq!(line.speed(), held, "{stop}: the drum moved while stopped");
        assert_eq!(line.applied_setpoint(), held, "{stop}");
        match stop {
            "trip" => set(&mut line, |d| d.drive = DriveFault::None),
            _ => line.command(LineCommand::Enable { on: true }),
        }
        advance(&mut line, 1);
        let rate = line.config().drive_rate_m_per_min_per_s * line.config().step_s();
        assert_abs_diff_eq!(line.applied_setpoint(), held + rate, epsilon = 1e-9);
        advance(&mut line, 64 * 8);
        assert_abs_diff_eq!(line.speed(), 40.0, epsilon = 1e-6);
    }
    let mut line = SimLine::new(quiet()).unwrap();
    let min = line.config().speed_min_m_per_min;
    set(&mut line, |d| d.drive = DriveFault::SpeedLimit { max_m_per_min: min / 2.0 });
    advance(&mut line, 64 * 20);
    assert_abs_diff_eq!(line.applied_setpoint(), min, epsilon = 1e-9);
    assert_abs_diff_eq!(line.speed(), min, epsilon = 1e-6);
}

/// Surging comes on without a step whenever it starts, and a change of its period keeps the
/// throughput continuous.
#[test]
fn surging_starts_from_zero_phase_and_a_new_period_is_continuous() {
    let mut line = SimLine::new(quiet()).unwrap();
    // A quarter period in: a sine of the line's time would start at its crest.
    advance(&mut line, 384);
    let q0 = line.throughput_kg_per_h();
    set(&mut line, |d| {
        d.surge_amplitude_pct = 1.5;
        d.surge_period_s = 360.0;
    });
    advance(&mut line, 1);
    let q1 = line.throughput_kg_per_h();
    assert!((q1 - q0).abs() < 1.0, "surging came on with a step of {} kg/h", q1 - q0);
    assert!(q1 > q0, "it rises first: {q0} → {q1}");
    advance(&mut line, 200);
    let q2 = line.throughput_kg_per_h();
    set(&mut line, |d| d.surge_period_s = 600.0);
    advance(&mut line, 1);
    assert!(
        (line.throughput_kg_per_h() - q2).abs() < 1.0,
        "a new period stepped: {q2} → {}",
        line.throughput_kg_per_h()
    );
}

/// Feeds one gauge's events to its channel as the runtime does; the verdict of each scan.
fn judge(ch: &mut GaugeChannel, ev: &[LineEvent], g: GaugeId) -> Vec<Verdict> {
    let mut out = Vec::new();
    let mut quality = Vec::new();
    for e in ev {
        match *e {
            LineEvent::Lane { gauge, lane, thickness_um, valid, .. } if gauge == g => {
                ch.on_reading(lane, thickness_um, valid)
            }
            LineEvent::Scan { gauge, mean_um, valid_lanes, status, .. } if gauge == g => {
                ch.on_scan(mean_um, valid_lanes, 64, status);
                out.push(ch.take(&mut quality));
            }
            _ => {}
        }
    }
    out
}

/// A gauge fault set or cleared mid-scan acts from the next scan: a scan is all live or all
/// replayed, so a gauge frozen part-way is caught at its first replayed scan, and a dropout
/// that ends part-way delivers no scan built on readings that were never sent.
#[test]
fn a_gauge_fault_set_or_cleared_mid_scan_acts_from_the_next_scan() {
    let mut line = SimLine::new(SimConfig::default()).unwrap();
    let mut ch = GaugeChannel::new(GaugeId::Thick, ScanChecks::around(1040.4));
    let v = judge(&mut ch, &advance(&mut line, 64 + 10), GaugeId::Thick);
    assert!(matches!(v[..], [Verdict::Good(_)]), "{v:?}");
    set(&mut line, |d| d.thick_gauge = GaugeFault::Frozen);
    // The scan under way finishes live; the next one is the last again and rejected at once.
    let v = judge(&mut ch, &advance(&mut line, 54 + 64), GaugeId::Thick);
    assert!(matches!(v[..], [Verdict::Good(_), Verdict::Rejected(Rejection::Frozen)]), "{v:?}");

    let mut line = SimLine::new(SimConfig::default()).unwrap();
    advance(&mut line, 64);
    set(&mut line, |d| d.thick_gauge = GaugeFault::Dropout);
    advance(&mut line, 64 + 20);
    set(&mut line, |d| d.thick_gauge = GaugeFault::None);
    let ev = advance(&mut line, 44 + 64);
    let lanes = thick_readings(&ev).len();
    let s = scans(&ev, GaugeId::Thick);
    assert_eq!((lanes, s.len()), (64, 1), "only the next whole scan: {s:?}");
    assert_eq!(s[0].1, 64);
}

#[test]
fn impossible_disturbances_are_refused_and_change_nothing() {
    let mut line = SimLine::new(quiet()).unwrap();
    let before = line.disturbances().clone();
    for (d, field) in [
        (Disturbances { throughput_pct: 90.0, ..Disturbances::default() }, "throughput_pct"),
        (Disturbances { surge_amplitude_pct: 1.0, surge_period_s: 0.0, ..Disturbances::default() }, "surge_period_s"),
        (
            Disturbances {
                thin_gauge: GaugeFault::Spikes { probability: 1.5, size_pct: 5.0 },
                ..Disturbances::default()
            },
            "thin_gauge.probability",
        ),
        (
            Disturbances { drive: DriveFault::SpeedLimit { max_m_per_min: f64::NAN }, ..Disturbances::default() },
            "drive.max_m_per_min",
        ),
    ] {
        assert_eq!(line.set_disturbances(d).unwrap_err().field, field);
        assert_eq!(line.disturbances(), &before);
    }
}

fn channel() -> GaugeChannel {
    GaugeChannel::new(GaugeId::Thick, ScanChecks::around(1000.0))
}

/// A jump is confirmed by judged scans in a row: one rejected before its level is judged (off
/// the sheet) is passed over, one back at the old level restarts the count.
#[test]
fn a_scan_off_the_sheet_in_a_step_neither_confirms_nor_breaks_it() {
    let mut ch = channel();
    let mut ev = Vec::new();
    let mut take = |ch: &mut GaugeChannel| ch.take(&mut ev);
    ch.on_scan(Some(1000.0), 64, 64, ScanStatus::Ok);
    assert_eq!(take(&mut ch), Verdict::Good(1000.0));
    for (mean, status, want) in [
        (1105.0, ScanStatus::Ok, Verdict::Rejected(Rejection::Jump)),
        (1106.0, ScanStatus::Ok, Verdict::Rejected(Rejection::Jump)),
        (0.0, ScanStatus::OffSheet, Verdict::Rejected(Rejection::Status(ScanStatus::OffSheet))),
        (1000.5, ScanStatus::Ok, Verdict::Good(1000.5)),
        (1105.0, ScanStatus::Ok, Verdict::Rejected(Rejection::Jump)),
        (1106.0, ScanStatus::Ok, Verdict::Rejected(Rejection::Jump)),
        (0.0, ScanStatus::OffSheet, Verdict::Rejected(Rejection::Status(ScanStatus::OffSheet))),
        (1104.0, ScanStatus::Ok, Verdict::Good(1104.0)),
        (1000.0, ScanStatus::Ok, Verdict::Rejected(Rejection::Jump)),
    ] {
        ch.on_scan((status == ScanStatus::Ok).then_some(mean), 64, 64, status);
        assert_eq!(take(&mut ch), want, "{mean} {status:?}");
    }
}

#[test]
fn scan_checks_reject_flags_frozen_values_and_spikes_and_accept_a_confirmed_step() {
    let mut ch = channel();
    let mut ev = Vec::new();
    let mut take = |ch: &mut GaugeChannel| ch.take(&mut ev);
    assert_eq!(take(&mut ch), Verdict::Rejected(Rejection::Stale));
    ch.on_scan(Some(1000.0), 64, 64, ScanStatus::Ok);
    assert_eq!(take(&mut ch), Verdict::Good(1000.0));
    ch.on_scan(Some(1000.0), 64, 64, ScanStatus::Ok);
    assert_eq!(take(&mut ch), Verdict::Rejected(Rejection::Frozen));
    ch.on_scan(Some(1001.0), 20, 64, ScanStatus::Ok);
    assert_eq!(take(&mut ch), Verdict::Rejected(Rejection::TooFewReadings));
    ch.on_scan(None, 0, 64, ScanStatus::OffSheet);
    assert_eq!(take(&mut ch), Verdict::Rejected(Rejection::Status(ScanStatus::OffSheet)));
    ch.on_scan(Some(2000.0), 64, 64, ScanStatus::Ok);
    assert_eq!(take(&mut ch), Verdict::Rejected(Rejection::OutOfRange));
    // A spike is rejected; the next normal scan is good again.
    ch.on_scan(Some(1150.0), 64, 64, ScanStatus::Ok);
    assert_eq!(take(&mut ch), Verdict::Rejected(Rejection::Jump));
    ch.on_scan(Some(1002.0), 64, 64, ScanStatus::Ok);
    assert_eq!(take(&mut ch), Verdict::Good(1002.0));
    // A real step of 10 % is accepted once three scans agree on it.
    for k in 0..3 {
        ch.on_scan(Some(1102.0 + k as f64), 64, 64, ScanStatus::Ok);
        let v = take(&mut ch);
        if k < 2 {
            assert_eq!(v, Verdict::Rejected(Rejection::Jump));
        } else {
            assert_eq!(v, Verdict::Good(1104.0));
        }
    }
    // Quality changes are reported once per run (a rejection run starts here, and ends below).
    let scan = |ch: &mut GaugeChannel, mean: f64, readings: &[f64]| {
        for (lane, r) in readings.iter().enumerate() {
            ch.on_reading(lane as u16, *r, true);
        }
        ch.on_scan(Some(mean), 64, 64, ScanStatus::Ok);
    };
    // A mean sent rounded repeats by chance: with readings that differ it is no frozen gauge …
    scan(&mut ch, 1104.1, &[1103.9, 1104.3]);
    assert_eq!(take(&mut ch), Verdict::Good(1104.1));
    scan(&mut ch, 1104.1, &[1104.2, 1104.0]);
    assert_eq!(take(&mut ch), Verdict::Good(1104.1));
    // … while the same readings and mean again are.
    scan(&mut ch, 1104.1, &[1104.2, 1104.0]);
    assert_eq!(take(&mut ch), Verdict::Rejected(Rejection::Frozen));
    // The same readings in another order (or another lane) are another scan.
    scan(&mut ch, 1104.1, &[1104.0, 1104.2]);
    assert_eq!(take(&mut ch), Verdict::Good(1104.1));
    // A fault scan in between (no readings, no mean) is not what the next one is compared with:
    // the same rounded mean with other readings is still a live gauge.
    scan(&mut ch, 1104.3, &[1104.2, 1104.4]);
    assert_eq!(take(&mut ch), Verdict::Good(1104.3));
    ch.on_scan(None, 0, 64, ScanStatus::Fault);
    assert_eq!(take(&mut ch), Verdict::Rejected(Rejection::Status(ScanStatus::Fault)));
    scan(&mut ch, 1104.3, &[1104.1, 1104.5]);
    assert_eq!(take(&mut ch), Verdict::Good(1104.3));
    scan(&mut ch, 1104.1, &[1104.0, 1104.2]);
    assert_eq!(take(&mut ch), Verdict::Good(1104.1));
    // A scan without readings after one with: the mean decides.
    ch.on_scan(Some(1104.1), 64, 64, ScanStatus::Ok);
    assert_eq!(take(&mut ch), Verdict::Rejected(Rejection::Frozen));
    ch.on_scan(Some(1104.2), 64, 64, ScanStatus::Ok);
    assert_eq!(take(&mut ch), Verdict::Good(1104.2));
    let rejected = ev.iter().filter(|e| matches!(e, QualityEvent::Rejected { .. })).count();
    let recovered = ev.iter().filter(|e| matches!(e, QualityEvent::Recovered { .. })).count();
    assert_eq!((rejected, recovered), (6, 6), "{ev:?}");
    assert_eq!(ch.counts(), (20, 10));
}

/// The walk switched off leaves the throughput where the walk took it, with no step; a step set
/// by a later change (scenario events at one instant apply in file order) is absolute.
#[test]
fn switching_the_walk_off_keeps_the_throughput_and_a_later_step_is_absolute() {
    let walked = || {
        let mut line = SimLine::new(SimConfig { seed: 3, ..quiet() }).unwrap();
        set(&mut line, |d| {
            d.throughput_walk_pct_per_sqrt_h = 2.0;
            d.throughput_walk_tau_s = 1200.0;
        });
        advance(&mut line, 16_000);
        line
    };
    let mut line = walked();
    let q = line.throughput_kg_per_h();
    assert!((q - 3000.0).abs() > 3.0, "the test needs the walk away from nominal: {q}");
    set(&mut line, |d| d.throughput_walk_pct_per_sqrt_h = 0.0);
    advance(&mut line, 1);
    assert_abs_diff_eq!(line.throughput_kg_per_h(), q, epsilon = 0.5);
    advance(&mut line, 1000);
    assert_abs_diff_eq!(line.throughput_kg_per_h(), q, epsilon = 0.5);
    // Walk off, then a step to 0 %: nominal throughput, whatever the walk had reached.
    let mut line = walked();
    set(&mut line, |d| d.throughput_walk_pct_per_sqrt_h = 0.0);
    set(&mut line, |d| d.throughput_pct = 0.0);
    advance(&mut line, 1);
    assert_abs_diff_eq!(line.throughput_kg_per_h(), 3000.0, epsilon = 1e-9);
    // Both in one change: the target given is the one taken.
    let mut line = walked();
    set(&mut line, |d| {
        d.throughput_walk_pct_per_sqrt_h = 0.0;
        d.throughput_pct = -2.0;
    });
    advance(&mut line, 1);
    assert_abs_diff_eq!(line.throughput_kg_per_h(), 3000.0 * 0.98, epsilon = 1e-9);
}

/// Surging switched off (or changed) ends at its next zero crossing: no step in the throughput.
#[test]
fn switching_surging_off_is_no_step() {
    let mut line = SimLine::new(quiet()).unwrap();
    set(&mut line, |d| {
        d.surge_amplitude_pct = 1.5;
        d.surge_period_s = 360.0;
    });
    let step_s = line.config().step_s();
    // A quarter period in: the surge at its crest (+1.5 %).
    advance(&mut line, (90.0 / step_s).round() as usize);
    let mut q = vec![line.throughput_kg_per_h()];
    assert!(q[0] > 3000.0 * 1.0149, "{}", q[0]);
    set(&mut line, |d| d.surge_amplitude_pct = 0.0);
    q.push(line.throughput_kg_per_h());
    for _ in 0..(200.0 / step_s) as usize {
        advance(&mut line, 1);
        q.push(line.throughput_kg_per_h());
    }
    let worst = q.windows(2).map(|w| (w[1] - w[0]).abs()).fold(0.0, f64::max);
    // One step of the sine at its steepest: 1.5 % · 2π · dt / 360 s ≈ 0.006 % (0.18 kg/h).
    assert!(worst < 0.25, "a step of {worst} kg/h");
    // Off from the crossing at half a period (90 s on): nominal, and it stays there.
    assert_abs_diff_eq!(*q.last().unwrap(), 3000.0, epsilon = 1e-9);
    assert_abs_diff_eq!(q[(100.0 / step_s) as usize], 3000.0, epsilon = 1e-9);
    assert!(q[(80.0 / step_s) as usize] > 3000.0, "ended before its crossing");
    // A period given while surging is off must still be one, and at most an hour (a change
    // waits for the next crossing, at most half a period).
    for p in [-5.0, 7200.0] {
        let mut d = line.disturbances().clone();
        d.surge_period_s = p;
        assert_eq!(line.set_disturbances(d).unwrap_err().field, "surge_period_s", "{p}");
    }
    // Switched off with a shorter period: it ends within half of that one.
    let mut line = SimLine::new(quiet()).unwrap();
    set(&mut line, |d| {
        d.surge_amplitude_pct = 1.5;
        d.surge_period_s = 3600.0;
    });
    advance(&mut line, (60.0 / step_s).round() as usize);
    set(&mut line, |d| {
        d.surge_amplitude_pct = 0.0;
        d.surge_period_s = 60.0;
    });
    advance(&mut line, (31.0 / step_s).round() as usize);
    assert_abs_diff_eq!(line.throughput_kg_per_h(), 3000.0, epsilon = 1e-9);
}
