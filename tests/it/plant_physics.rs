//! Physics of the line simulator: mass balance, transport delays, mass conservation across a
//! speed change, zig-zag scanning, and scan means.

use approx::assert_abs_diff_eq;
use filmline::plant::disturbance::Disturbances;
use filmline::plant::sim::{SimConfig, SimLine};
use filmline::plant::{GaugeId, LineCommand, LineEvent};

fn quiet() -> SimConfig {
    SimConfig {
        cd_edge_bead_pct: 0.0,
        cd_smile_pct: 0.0,
        noise_thick_um: 0.0,
        noise_thin_um: 0.0,
        ..SimConfig::default()
    }
}

#[test]
fn steady_state_matches_the_mass_balance() {
    let cfg = quiet();
    let mut line = SimLine::new(cfg.clone()).unwrap();
    let mut ev = Vec::new();
    for _ in 0..2000 {
        line.advance(&mut ev);
    }
    let h1 = (3000.0 / 60.0) / (1380.0 * cfg.cast_width_m * 30.0) * 1e6;
    assert_abs_diff_eq!(line.thick_at_gauge_um(), h1, epsilon = 1e-9);
    assert_abs_diff_eq!(line.thin_at_gauge_um(), h1 / (3.4 * 3.6), epsilon = 1e-9);
    assert_abs_diff_eq!(line.thin_at_gauge_um(), 85.0, epsilon = 1e-9);
}

/// Time from a throughput step at the drum until the gauge sees it.
fn delay_s(speed: f64, gauge: GaugeId) -> f64 {
    let step = Disturbances { throughput_pct: 10.0, ..Disturbances::default() };
    delay_after(speed, Disturbances::default(), step, gauge)
}

/// Time from a change `base` → `change` (settled on `base` first) until the gauge sees it.
fn delay_after(speed: f64, base: Disturbances, change: Disturbances, gauge: GaugeId) -> f64 {
    let cfg = SimConfig { speed_initial_m_per_min: speed, ..quiet() };
    let mut line = SimLine::new(cfg).unwrap();
    line.set_disturbances(base).unwrap();
    let mut ev = Vec::new();
    for _ in 0..64 * 20 {
        line.advance(&mut ev);
    }
    let before = match gauge {
        GaugeId::Thick => line.thick_at_gauge_um(),
        GaugeId::Thin => line.thin_at_gauge_um(),
    };
    line.set_disturbances(change).unwrap();
    // The first slice cast (or stretched) with the change is the one recorded at the end of the
    // next step.
    let t0 = line.time_s() + line.config().step_s();
    loop {
        line.advance(&mut ev);
        let now = match gauge {
            GaugeId::Thick => line.thick_at_gauge_um(),
            GaugeId::Thin => line.thin_at_gauge_um(),
        };
        if (now - before).abs() > 1e-6 * before {
            return line.time_s() - t0;
        }
        assert!(line.time_s() - t0 < 3600.0, "no response");
    }
}

#[test]
fn transport_delay_is_distance_over_speed() {
    let step = quiet().step_s();
    for speed in [20.0, 30.0, 45.0] {
        let v = speed / 60.0;
        let d1 = delay_s(speed, GaugeId::Thick);
        assert!((d1 - 15.0 / v).abs() <= step + 1e-9, "gauge 1 at {speed} m/min: {d1} s vs {} s", 15.0 / v);
        let want2 = 25.0 / v + 140.0 / (v * 3.4);
        let d2 = delay_s(speed, GaugeId::Thin);
        assert!((d2 - want2).abs() <= step + 1e-9, "gauge 2 at {speed} m/min: {d2} s vs {want2} s");
    }
}

/// A change of the MD ratio speeds up all the film after the stretcher at once: the first slice
/// stretched anew reaches gauge 2 at the new speed, and so does sheet cast after it.
#[test]
fn a_stretch_ratio_change_moves_the_film_after_the_stretcher_at_its_new_speed() {
    let step = quiet().step_s();
    let stretched = Disturbances { md_stretch_pct: 10.0, ..Disturbances::default() };
    for speed in [20.0, 30.0] {
        let (v, md) = (speed / 60.0, 3.4 * 1.1);
        let d = delay_after(speed, Disturbances::default(), stretched.clone(), GaugeId::Thin);
        let want = 140.0 / (v * md);
        assert!((d - want).abs() <= step + 1e-9, "stretch change at {speed} m/min: {d} s vs {want} s");
        let thicker = Disturbances { throughput_pct: 10.0, ..stretched.clone() };
        let d = delay_after(speed, stretched.clone(), thicker, GaugeId::Thin);
        let want = 25.0 / v + 140.0 / (v * md);
        assert!((d - want).abs() <= step + 1e-9, "throughput step at {speed} m/min: {d} s vs {want} s");
    }
}

#[test]
fn a_speed_change_conserves_mass() {
    let cfg = SimConfig { drive_rate_m_per_min_per_s: 0.5, ..quiet() };
    let mut line = SimLine::new(cfg.clone()).unwrap();
    let mut ev = Vec::new();
    let dt = cfg.step_s();
    let rho_w = cfg.density_kg_per_m3 * cfg.cast_width_m;
    let h_before = line.thick_at_gauge_um() * 1e-6;
    line.command(LineCommand::Speed { m_per_min: 36.0 });
    let mut passed_kg = 0.0;
    // Long enough to settle (the ramp takes 12 s, the sheet 25 s to gauge 1), short enough that
    // the mass in the 15 m before the gauge (≈ 4 kg less after the change) stands out: a delay
    // that did not follow the speed would be off by most of a kilogram.
    let n = 1_500;
    for _ in 0..n {
        line.advance(&mut ev);
        passed_kg += rho_w * line.thick_at_gauge_um() * 1e-6 * (line.speed() / 60.0) * dt;
    }
    let h_after = line.thick_at_gauge_um() * 1e-6;
    let cast_kg = cfg.throughput_kg_per_h / 3600.0 * dt * n as f64;
    // Mass cast = mass past gauge 1 + growth of the mass between drum and gauge 1.
    let in_segment_change = rho_w * 15.0 * (h_after - h_before);
    let err = (cast_kg - (passed_kg + in_segment_change)).abs();
    assert!(err < 0.05, "mass balance off by {err} kg of {cast_kg} kg");
    assert_abs_diff_eq!(line.speed(), 36.0, epsilon = 1e-6);
    assert_abs_diff_eq!(h_after / h_before, 30.0 / 36.0, epsilon = 1e-9);
}

#[test]
fn scans_are_zig_zag_and_a_flat_profile_mean_is_the_true_thickness() {
    let cfg = quiet();
    let mut line = SimLine::new(cfg.clone()).unwrap();
    let mut ev = Vec::new();
    let lanes = usize::from(cfg.lanes);
    for _ in 0..2 * lanes {
        line.advance(&mut ev);
    }
    let order: Vec<u16> = ev
        .iter()
        .filter_map(|e| match e {
            LineEvent::Lane { gauge: GaugeId::Thick, lane, .. } => Some(*lane),
            _ => None,
        })
        .collect();
    let want: Vec<u16> = (0..lanes as u16).chain((0..lanes as u16).rev()).collect();
    assert_eq!(order, want);
    let scans: Vec<_> = ev
        .iter()
        .filter_map(|e| match e {
            LineEvent::Scan { gauge, mean_um, .. } => Some((*gauge, *mean_um)),
            _ => None,
        })
        .collect();
    assert_eq!(scans.len(), 2, "one scan per gauge per scan period");
    for (gauge, mean) in scans {
        let truth = if gauge == GaugeId::Thick { line.thick_at_gauge_um() } else { line.thin_at_gauge_um() };
        assert_abs_diff_eq!(mean.unwrap(), truth, epsilon = 1e-9);
    }
}

#[test]
fn the_cd_profile_averages_out_and_runs_are_reproducible() {
    let run = |seed| {
        let mut line =
            SimLine::new(SimConfig { seed, noise_thick_um: 0.0, noise_thin_um: 0.0, ..SimConfig::default() }).unwrap();
        let mut ev = Vec::new();
        for _ in 0..64 {
            line.advance(&mut ev);
        }
        ev
    };
    let ev = run(7);
    let mean = ev
        .iter()
        .find_map(|e| match e {
            LineEvent::Scan { gauge: GaugeId::Thin, mean_um, .. } => *mean_um,
            _ => None,
        })
        .unwrap();
    assert_abs_diff_eq!(mean, 85.0, epsilon = 1e-9);
    let lanes: Vec<f64> = ev
        .iter()
        .filter_map(|e| match e {
            LineEvent::Lane { gauge: GaugeId::Thin, thickness_um, .. } => Some(*thickness_um),
            _ => None,
        })
        .collect();
    let spread = lanes.iter().cloned().fold(f64::MIN, f64::max) - lanes.iter().cloned().fold(f64::MAX, f64::min);
    assert!(spread > 1.0, "edge beads and smile must show across the web");
    let noisy = |seed| {
        let mut line = SimLine::new(SimConfig { seed, ..SimConfig::default() }).unwrap();
        let mut ev = Vec::new();
        for _ in 0..640 {
            line.advance(&mut ev);
        }
        format!("{ev:?}")
    };
    assert_eq!(noisy(3), noisy(3));
    assert_ne!(noisy(3), noisy(4));
}

#[test]
fn invalid_parameters_are_named() {
    let e = SimLine::new(SimConfig { gauge2_m: 10.0, ..SimConfig::default() }).unwrap_err();
    assert_eq!(e.field, "gauge2_m");
    let e = SimLine::new(SimConfig { lanes: 8, ..SimConfig::default() }).unwrap_err();
    assert_eq!(e.field, "lanes");
    let e = SimLine::new(SimConfig { density_kg_per_m3: f64::NAN, ..SimConfig::default() }).unwrap_err();
    assert_eq!(e.field, "density_kg_per_m3");
}

/// What `control::operating` assumes of the line, on the simulator: at one throughput, a
/// thickness `h` is cast at `v₀ h₀ / h`, where a small speed step moves the thickness at
/// gauge 1 by `(h / h₀)²` times what it does at `h₀`, one transport delay `L / v` later.
#[test]
fn the_thick_sheets_gain_and_delay_at_another_thickness_are_what_the_operating_point_says() {
    use filmline::control::operating::OperatingPoint;
    /// The settled thickness at gauge 1 at `speed`, the change a `δ` m/min step makes there,
    /// and how long after the step it first shows.
    fn respond(speed: f64, delta: f64) -> (f64, f64, f64) {
        let cfg = SimConfig { speed_initial_m_per_min: speed, ..quiet() };
        let mut line = SimLine::new(cfg).unwrap();
        let mut ev = Vec::new();
        for _ in 0..64 * 20 {
            line.advance(&mut ev);
        }
        let h = line.thick_at_gauge_um();
        line.command(LineCommand::Speed { m_per_min: speed + delta });
        let t0 = line.time_s();
        let mut seen = None;
        for _ in 0..64 * 40 {
            line.advance(&mut ev);
            if seen.is_none() && (line.thick_at_gauge_um() - h).abs() > 1e-9 * h {
                seen = Some(line.time_s() - t0);
            }
        }
        (h, line.thick_at_gauge_um() - h, seen.expect("a response"))
    }
    let delta = 0.01;
    let (h0, dh0, t0_s) = respond(30.0, delta);
    let at = OperatingPoint { thick_um: h0, speed_m_per_min: 30.0 };
    for speed in [22.5, 40.0] {
        let (h, dh, t_s) = respond(speed, delta);
        // The same throughput: this speed casts the thickness the point says.
        assert_abs_diff_eq!(at.speed_for(h), speed, epsilon = 1e-9);
        let k = (h / h0).powi(2);
        let gain_ratio = (dh / delta) / (dh0 / delta);
        assert!((gain_ratio / k - 1.0).abs() < 2e-3, "at {speed} m/min: gain × {gain_ratio}, the point says × {k}");
        // The response shows a transport delay later, 15 m at the speed (to the step, the drive
        // lag's first moment, and the simulation step).
        let moved_s = 60.0 * 15.0 * (1.0 / speed - 1.0 / 30.0);
        let step = quiet().step_s();
        assert!(((t_s - t0_s) - moved_s).abs() <= 2.0 * step, "at {speed} m/min: {t_s} s vs {t0_s} s + {moved_s} s");
    }
}
