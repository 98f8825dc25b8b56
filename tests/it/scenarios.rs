//! Scenario files and configuration: every shipped file loads; unknown keys and impossible
//! values are refused with the key's path; durations parse.

use filmline::config::{Config, DEFAULT_TOML, parse_table};
use filmline::scenario::{Action, Commissioning, Scenario, Seconds};
use std::path::PathBuf;

pub fn base() -> toml::Table {
    parse_table(DEFAULT_TOML).unwrap()
}

pub fn library() -> Vec<PathBuf> {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("scenarios");
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "toml"))
        .collect();
    v.sort();
    v
}

const MINIMAL: &str = r#"
name = "t"
duration = "2h"
seed = 3
[commissioning]
mode = "configured"
"#;

fn load(extra: &str) -> Result<Scenario, filmline::config::ConfigError> {
    Scenario::from_toml(&format!("{MINIMAL}{extra}"), &base())
}

fn key_of(extra: &str) -> (String, String) {
    let e = load(extra).unwrap_err();
    (e.key, e.message)
}

#[test]
fn the_shipped_configuration_is_valid() {
    let c = Config::shipped().unwrap();
    // 85 µm at 30 m/min with the paper's stretch ratios.
    let thin = c.sim.cast_thickness_um(c.sim.throughput_kg_per_h, 30.0) / (c.sim.md_ratio * c.sim.td_ratio);
    assert!((thin - 85.0).abs() < 1e-6, "{thin}");
    assert_eq!(c.cascade.inner.tuning, filmline::control::GpcTuning::PAPER_INNER);
    assert_eq!(c.cascade.outer.tuning, filmline::control::GpcTuning::PAPER_OUTER);
    assert_eq!((c.cascade.inner.rls.na, c.cascade.inner.rls.nb), (2, 3));
    assert_eq!((c.cascade.outer.rls.na, c.cascade.outer.rls.nb), (2, 4));
    assert_eq!(c.cascade.inner.rls.beta_min, 0.8);
    // Every thin setpoint the outer loop accepts is one the cascade can make: at the nominal
    // stretch (the simulator's and the outer scaling's) its thick sheet lies inside the outer
    // output limits, and the single-loop baseline accepts the same range.
    let o = &c.cascade.outer;
    let scaled = o.scaling.out_nominal / o.scaling.pv_nominal;
    for stretch in [c.sim.md_ratio * c.sim.td_ratio, scaled] {
        for sp in [o.sp_min, o.sp_max] {
            assert!((o.out_min..=o.out_max).contains(&(sp * stretch)), "{sp} µm × {stretch} outside the outer output");
        }
    }
    assert_eq!((c.single.lp.sp_min, c.single.lp.sp_max), (o.sp_min, o.sp_max));
}

#[test]
fn the_library_has_the_eight_required_scenarios_and_all_load() {
    let files = library();
    let names: Vec<String> = files.iter().map(|p| p.file_stem().unwrap().to_string_lossy().into_owned()).collect();
    for want in ["nominal", "throughput_step", "throughput_walk", "throughput_surging", "stretch_step"] {
        assert!(names.iter().any(|n| n == want), "missing {want}: {names:?}");
    }
    for part in ["grade", "fault", "saturation"] {
        assert!(names.iter().any(|n| n.contains(part)), "no *{part}* scenario: {names:?}");
    }
    assert!(files.len() >= 8);
    for f in &files {
        let s = Scenario::load(f, &base()).unwrap_or_else(|e| panic!("{}: {e}", f.display()));
        assert!(!s.description.is_empty(), "{}: describe it", f.display());
        assert_eq!(s.config.sim.seed, s.seed);
    }
}

#[test]
fn durations_parse_in_every_documented_form() {
    for (text, s) in
        [("90s", 90.0), ("15min", 900.0), ("2h", 7200.0), ("1h30min", 5400.0), ("1d", 86400.0), ("600", 600.0)]
    {
        assert_eq!(Seconds::parse(text).unwrap().0, s, "{text}");
    }
    assert_eq!(Seconds::parse("1d2h3min4s").unwrap().0, 93_784.0);
    // Each unit once, largest first: a repeated or reordered one is more likely a typo.
    for bad in ["", "h", "5 parsecs", "-3h", "1e400", "5s5s", "30min1h", "1h1h"] {
        assert!(Seconds::parse(bad).is_err(), "{bad} accepted");
    }
}

#[test]
fn events_are_sorted_and_typed() {
    let s = load(
        r#"
[[events]]
at = "1h"
kind = "setpoint"
loop = "outer"
value = 75.0
[[events]]
at = "30min"
kind = "gauge_fault"
gauge = "thin"
fault = { kind = "spikes", probability = 0.1, size_pct = 10.0 }
duration = "5min"
"#,
    )
    .unwrap();
    assert_eq!(s.events.len(), 2);
    assert_eq!(s.events[0].at.0, 1800.0);
    assert!(matches!(s.events[0].action, Action::GaugeFault { .. }));
    assert!(matches!(s.events[1].action, Action::Setpoint { value, .. } if value == 75.0));
    assert_eq!(s.commissioning, Commissioning::Configured);
}

#[test]
fn unknown_keys_are_refused_naming_the_key() {
    let e = Scenario::from_toml(&format!("colour = \"red\"\n{MINIMAL}"), &base()).unwrap_err();
    assert!(e.message.contains("colour"), "{e}");
    // Inside a tagged table too (serde ignores extra keys on unit variants unless told).
    let e = Scenario::from_toml(&format!("{MINIMAL}step1 = \"1h\"\n"), &base()).unwrap_err();
    assert!(e.message.contains("step1"), "{e}");
    let (key, msg) = key_of("[[events]]\nat = \"1h\"\nkind = \"throughput_step\"\npct = 1.0\npcnt = 2.0\n");
    assert_eq!(key, "events[0].pcnt");
    assert!(msg.contains("pcnt"), "{msg}");
    let (key, msg) = key_of("[[events]]\nat = \"1h\"\nkind = \"throughput_jump\"\npct = 1.0\n");
    assert!(key.starts_with("events[0]"), "{key}");
    assert!(msg.contains("throughput_jump"), "{msg}");
    let (key, msg) = key_of("[config.sim]\ndrive_lag = 3.0\n");
    assert_eq!(key, "config.sim.drive_lag");
    assert!(msg.contains("drive_lag"), "{msg}");
    let (_, msg) = key_of("[noise]\nsurge_pct = 1.0\n");
    assert!(msg.contains("surge_pct"), "{msg}");
    let fault =
        |f: &str| key_of(&format!("[[events]]\nat = \"1h\"\nkind = \"gauge_fault\"\ngauge = \"thin\"\nfault = {f}\n"));
    // The key inside the fault table, though the event is internally tagged.
    for (f, word, want) in [
        ("{ kind = \"frozen\", size_pct = 3.0 }", "size_pct", "events[0].fault.size_pct"),
        ("{ kind = \"frozen\", colour = 3.0 }", "colour", "events[0].fault.colour"),
        ("{ kind = \"spikes\", probability = 0.1 }", "size_pct", "events[0].fault"),
        ("{ kind = \"melted\" }", "melted", "events[0].fault.kind"),
        ("{ kind = \"frozen\" }\nduration = \"-5min\"", "-5min", "events[0].duration"),
        ("{ kind = \"frozen\" }\nduration = true", "not a duration", "events[0].duration"),
    ] {
        let (key, msg) = fault(f);
        assert_eq!(key, want, "{f}: {msg}");
        assert!(msg.contains(word), "{f}: {msg}");
    }
    // No wrong key where the message does not tell: a missing field is the event's, a key of
    // the fault's name at the event's level is the event's, a value two keys hold is neither's.
    for (extra, want) in [
        ("[[events]]\nat = \"1h\"\nkind = \"mode\"\nloop = \"outer\"\n", "events[0]"),
        (
            "[[events]]\nat = \"1h\"\nkind = \"gauge_fault\"\ngauge = \"thin\"\nfault = { kind = \"spikes\", probability = 0.1, size_pct = 2.0 }\nsize_pct = 3.0\n",
            "events[0].size_pct",
        ),
        ("[[events]]\nat = \"1h\"\nkind = \"mode\"\nloop = \"outer\"\nmode = \"outer\"\n", "events[0]"),
    ] {
        let (key, msg) = key_of(extra);
        assert_eq!(key, want, "{extra}: {msg}");
    }
    let (_, msg) =
        key_of("[[events]]\nat = \"1h\"\nkind = \"drive_fault\"\nfault = { kind = \"trip\", max_m_per_min = 3.0 }\n");
    assert!(msg.contains("max_m_per_min"), "{msg}");
}

#[test]
fn impossible_values_are_refused_naming_the_key() {
    let cases = [
        ("[[events]]\nat = \"1h\"\nkind = \"throughput_step\"\npct = 80.0\n", "events[0].pct"),
        ("[[events]]\nat = \"3h\"\nkind = \"throughput_step\"\npct = 1.0\n", "events[0].at"),
        ("[[events]]\nat = \"1h\"\nkind = \"setpoint\"\nloop = \"outer\"\nvalue = 500.0\n", "events[0].value"),
        (
            "[[events]]\nat = \"1h\"\nkind = \"setpoint\"\nloop = \"outer\"\nvalue = 80.0\nramp_per_min = 0.0\n",
            "events[0].ramp_per_min",
        ),
        ("[[events]]\nat = \"1h\"\nkind = \"mode\"\nloop = \"outer\"\nmode = \"CAS\"\n", "events[0].mode"),
        (
            "[[events]]\nat = \"1h\"\nkind = \"gauge_fault\"\ngauge = \"thick\"\nfault = { kind = \"spikes\", probability = 2.0, size_pct = 5.0 }\n",
            "events[0].fault.probability",
        ),
        (
            "[[events]]\nat = \"1h\"\nkind = \"drive_fault\"\nfault = { kind = \"rate_limit\", m_per_min_per_s = 0.0 }\n",
            "events[0].fault.m_per_min_per_s",
        ),
        // Drive faults that would limit nothing: above the drum's own top speed (60), below its
        // minimum (10, which the simulator would raise it to), faster than the drive's own rate.
        (
            "[[events]]\nat = \"1h\"\nkind = \"drive_fault\"\nfault = { kind = \"speed_limit\", max_m_per_min = 80.0 }\n",
            "events[0].fault.max_m_per_min",
        ),
        (
            "[[events]]\nat = \"1h\"\nkind = \"drive_fault\"\nfault = { kind = \"speed_limit\", max_m_per_min = 5.0 }\n",
            "events[0].fault.max_m_per_min",
        ),
        (
            "[[events]]\nat = \"1h\"\nkind = \"drive_fault\"\nfault = { kind = \"rate_limit\", m_per_min_per_s = 5.0 }\n",
            "events[0].fault.m_per_min_per_s",
        ),
        // ... or at or above the fastest any controller commands (out_max 40).
        (
            "[[events]]\nat = \"1h\"\nkind = \"drive_fault\"\nfault = { kind = \"speed_limit\", max_m_per_min = 50.0 }\n",
            "events[0].fault.max_m_per_min",
        ),
        // Spikes that never come; a `none` fault (which ends one) given a duration.
        (
            "[[events]]\nat = \"1h\"\nkind = \"gauge_fault\"\ngauge = \"thick\"\nfault = { kind = \"spikes\", probability = 0.0, size_pct = 5.0 }\n",
            "events[0].fault.probability",
        ),
        (
            "[[events]]\nat = \"1h\"\nkind = \"gauge_fault\"\ngauge = \"thin\"\nfault = { kind = \"none\" }\nduration = \"5min\"\n",
            "events[0].duration",
        ),
        (
            "[[events]]\nat = \"1h\"\nkind = \"drive_fault\"\nfault = { kind = \"none\" }\nduration = \"5min\"\n",
            "events[0].duration",
        ),
        // Setpoints the closed cascade cannot make: thin × 12.24 outside the outer loop's output
        // limits [850, 1250] µm, though inside its own setpoint limits.
        ("[[events]]\nat = \"1h\"\nkind = \"setpoint\"\nloop = \"outer\"\nvalue = 105.0\n", "events[0].value"),
        ("[[events]]\nat = \"1h\"\nkind = \"setpoint\"\nloop = \"outer\"\nvalue = 68.0\n", "events[0].value"),
        ("[initial]\nthin_sp_um = 68.0\n", "initial.thin_sp_um"),
        // An impossible duration inside an event names its key, however it is written.
        ("[[events]]\nat = \"1h\"\nkind = \"throughput_ramp\"\npct = 1.0\nover = -60\n", "events[0].over"),
        ("[[events]]\nat = \"1h\"\nkind = \"throughput_ramp\"\npct = 1.0\nover = -60.0\n", "events[0].over"),
        ("[[events]]\nat = \"1h\"\nkind = \"throughput_ramp\"\npct = 1.0\nover = nan\n", "events[0].over"),
        (
            "[[events]]\nat = \"1h\"\nkind = \"gauge_fault\"\ngauge = \"thin\"\nfault = { kind = \"dropout\" }\nduration = -300\n",
            "events[0].duration",
        ),
        (
            "[[events]]\nat = \"1h\"\nkind = \"gauge_fault\"\ngauge = \"thin\"\nfault = { kind = \"dropout\" }\nduration = \"-300\"\n",
            "events[0].duration",
        ),
        (
            "[[events]]\nat = \"1h\"\nkind = \"gauge_fault\"\ngauge = \"thin\"\nfault = { kind = \"dropout\" }\nduration = \"1e400\"\n",
            "events[0].duration",
        ),
        ("[[events]]\nat = \"1h\"\nkind = \"surging\"\namplitude_pct = 1.0\nperiod_s = 0.0\n", "events[0].period_s"),
        ("[initial]\nthin_sp_um = 300.0\n", "initial.thin_sp_um"),
        // A thin setpoint inside its own range whose thick one (× 12.24) the cascade cannot make:
        // the key written.
        ("[initial]\nthin_sp_um = 62.0\n", "initial.thin_sp_um"),
        ("[initial]\nthick_sp_um = 820.0\n", "initial.thick_sp_um"),
        // A limit or ratio of the configuration is named by its own key, not blamed on an
        // initial value that depends on it.
        ("[config.cascade.inner]\nsetpoint = 1400.0\n", "config.cascade.inner.setpoint"),
        ("[config.cascade.outer]\nsp_max = 50.0\n[initial]\nthin_sp_um = 75.0\n", "config.cascade.outer.sp_max"),
        ("[config.sim]\nmd_ratio = 0.2\n[initial]\nthin_sp_um = 75.0\n", "config.sim.md_ratio"),
        // Output limits moved so that the configured thin setpoint (85 µm: 1040 µm) is out of reach.
        ("[config.cascade.outer]\nout_min = 1100.0\n", "config.cascade.outer.setpoint"),
        // A number where a name belongs, next to another key holding the same value.
        (
            "[[events]]\nat = \"1h\"\nkind = \"gauge_fault\"\ngauge = 1\nfault = { kind = \"spikes\", probability = 0.5, size_pct = 1.0 }\n",
            "events[0].gauge",
        ),
        // A string where a number belongs, inside an event.
        ("[[events]]\nat = \"1h\"\nkind = \"setpoint\"\nloop = \"outer\"\nvalue = \"75\"\n", "events[0].value"),
        ("[initial]\nspeed_m_per_min = 99.0\n", "initial.speed_m_per_min"),
        ("[noise]\nthick_gauge_um = -1.0\n", "noise.thick_gauge_um"),
        ("[noise]\nsurge_amplitude_pct = 1.0\n", "noise.surge_period_s"),
        // Surging off does not make any period possible.
        ("[[events]]\nat = \"1h\"\nkind = \"surging\"\namplitude_pct = 0.0\nperiod_s = -5.0\n", "events[0].period_s"),
        ("[noise]\nsurge_period_s = -5.0\n", "noise.surge_period_s"),
        // The runner's --controller picks each run's algorithm: not a scenario's to set.
        ("[config.cascade]\nalgorithm = \"pi\"\n", "config.cascade.algorithm"),
        ("[config.single]\nalgorithm = \"pi\"\n", "config.single.algorithm"),
        ("[config.sim]\nmd_ratio = -3.4\n", "config.sim.md_ratio"),
        // A "stretcher" that thickens, and a line whose sheet no gauge range holds.
        ("[config.sim]\nmd_ratio = 0.2\n", "config.sim.md_ratio"),
        ("[config.sim]\nthroughput_kg_per_h = 30.0\n", "config.sim.speed_initial_m_per_min"),
        ("[config.cascade.inner]\nout_max = 10.0\n", "config.cascade.inner.out_max"),
        ("[config.cascade.outer.tuning]\nnu = 0\n", "config.cascade.outer.nu"),
        ("[config.gauges.thin]\njump_max_pct = 0.0\n", "config.gauges.thin.jump_max_pct"),
    ];
    for (extra, want) in cases {
        let (key, msg) = key_of(extra);
        assert_eq!(key, want, "{extra} → {key}: {msg}");
        assert!(!msg.is_empty());
    }
    // A base configuration for a CAN line (`--config`) does not turn off the simulator's
    // checks: a scenario always runs on the simulator.
    let mut can_base = base();
    let server = can_base.get_mut("server").and_then(toml::Value::as_table_mut).unwrap();
    server.insert("line".into(), toml::Value::String("can".into()));
    server.insert("can".into(), toml::Value::String("socketcand://127.0.0.1:29536/can0".into()));
    let e =
        Scenario::from_toml(&format!("{MINIMAL}[config.sim]\nthroughput_kg_per_h = 30.0\n"), &can_base).unwrap_err();
    assert_eq!(e.key, "config.sim.speed_initial_m_per_min", "{e}");
    // A scenario's own line is the simulator's: another one is refused, not overridden.
    let (key, _) = key_of("[config.server]\nline = \"can\"\n");
    assert_eq!(key, "config.server.line");
    let e = Scenario::from_toml(
        "name = \"t\"\nduration = \"2h\"\nseed = 1\n[commissioning]\nmode = \"auto\"\nstep1 = \"5min\"\nstep2 = \"1h\"\n",
        &base(),
    )
    .unwrap_err();
    assert_eq!(e.key, "commissioning.step1", "{e}");
    // Step 2's excitation takes the thin setpoint where the cascade cannot follow: 102 µm + 0.5 %
    // needs 1254.7 µm of thick sheet, above the outer output's 1250.
    let e = Scenario::from_toml(
        "name = \"t\"\nduration = \"2h\"\nseed = 1\n[initial]\nthin_sp_um = 102.0\n[commissioning]\nmode = \"auto\"\nstep1 = \"30min\"\nstep2 = \"30min\"\n",
        &base(),
    )
    .unwrap_err();
    assert_eq!(e.key, "commissioning.outer_excitation_pct", "{e}");
    let e = Scenario::from_toml(
        "name = \"t\"\nduration = \"soon\"\nseed = 1\n[commissioning]\nmode = \"configured\"\n",
        &base(),
    )
    .unwrap_err();
    assert!(e.message.contains("soon"), "{e}");
    assert_eq!(e.key, "duration");
    let (key, _) = key_of("[config.sim]\nlanes = \"many\"\n");
    assert_eq!(key, "config.sim.lanes");
    // The commissioning's excitation would take the setpoint past its limit: refused, not run
    // with its levels refused.
    let e = Scenario::from_toml(
        "name = \"t\"\nduration = \"4h\"\nseed = 1\n[initial]\nthick_sp_um = 1250.0\n\
         [commissioning]\nmode = \"auto\"\nstep1 = \"30min\"\nstep2 = \"30min\"\n\
         [config.cascade.inner]\nsp_max = 1255.0\n",
        &base(),
    )
    .unwrap_err();
    assert_eq!(e.key, "commissioning.inner_excitation_pct", "{e}");
    assert!(e.message.contains("1262.50"), "{e}");
    // A run of one sample (60 s samples, a 60 s run) has nothing to run.
    let e = Scenario::from_toml(
        "name = \"t\"\nduration = \"60s\"\nseed = 1\n[commissioning]\nmode = \"configured\"\n\
         [config.cascade]\ninner_period_s = 60.0\nouter_period_s = 480.0\n[config.single]\nperiod_s = 60.0\n",
        &base(),
    )
    .unwrap_err();
    assert_eq!(e.key, "duration", "{e}");
}

#[test]
fn a_broken_configuration_file_names_the_key() {
    let text = DEFAULT_TOML.replace("lanes = 32", "lanes = 8");
    let e = Config::from_toml(&text).unwrap_err();
    assert_eq!(e.key, "sim.lanes", "{e}");
    let text = DEFAULT_TOML.replace("outer_period_s = 120.0", "outer_period_s = 100.0");
    assert_eq!(Config::from_toml(&text).unwrap_err().key, "cascade.outer_period_s");
    let e = Config::from_toml("[sim\n").unwrap_err();
    assert!(e.message.contains("line 1"), "{e}");
    // A file written before `history.stop_grace_s` existed still loads, with its default.
    let older: String = DEFAULT_TOML.lines().filter(|l| !l.starts_with("stop_grace_s")).collect::<Vec<_>>().join("\n");
    assert_ne!(older, DEFAULT_TOML.trim_end());
    assert_eq!(Config::from_toml(&older).unwrap().history.stop_grace_s, 10.0);
    // So does one without `server.shutdown_drain_s`.
    let older: String =
        DEFAULT_TOML.lines().filter(|l| !l.starts_with("shutdown_drain_s")).collect::<Vec<_>>().join("\n");
    assert_ne!(older, DEFAULT_TOML.trim_end());
    assert_eq!(Config::from_toml(&older).unwrap().server.shutdown_drain_s, 5.0);
    // And one without `server.can_speed_band_m_per_min`; a band of 0 is refused by name.
    let older: String =
        DEFAULT_TOML.lines().filter(|l| !l.starts_with("can_speed_band_m_per_min")).collect::<Vec<_>>().join("\n");
    assert_ne!(older, DEFAULT_TOML.trim_end());
    assert_eq!(Config::from_toml(&older).unwrap().server.can_speed_band_m_per_min, 0.1);
    // On a CAN line: timeouts shorter than a few of their messages' periods, and a speed band
    // a whole move wide. A simulated line does not use them: what loaded before still loads.
    let on_can = DEFAULT_TOML.replace("line = \"sim\"", "line = \"can\"");
    assert_ne!(on_can, DEFAULT_TOML);
    Config::from_toml(&on_can).unwrap();
    for (key, old, new) in [
        ("server.can_drive_timeout_ms", "can_drive_timeout_ms = 500", "can_drive_timeout_ms = 100"),
        ("server.can_heartbeat_timeout_ms", "can_heartbeat_timeout_ms = 1500", "can_heartbeat_timeout_ms = 600"),
        ("server.can_speed_band_m_per_min", "can_speed_band_m_per_min = 0.1", "can_speed_band_m_per_min = 0.6"),
    ] {
        assert_ne!(on_can.replace(old, new), on_can);
        assert_eq!(Config::from_toml(&on_can.replace(old, new)).unwrap_err().key, key, "{new}");
        Config::from_toml(&DEFAULT_TOML.replace(old, new)).unwrap_or_else(|e| panic!("{new} on the sim line: {e}"));
    }
    // On a CAN line the inner loop's output limits are speeds a DriveCmd carries (0 …
    // 16 777.215 m/min): beyond them the wire would clamp to a speed nobody asked for.
    let inner_out = "out_min = 20.0\nout_max = 40.0\nout_rate_max = 0.6          #";
    for (key, new) in [
        ("cascade.inner.out_min", "out_min = -5.0\nout_max = 40.0\nout_rate_max = 0.6          #"),
        ("cascade.inner.out_max", "out_min = 20.0\nout_max = 17000.0\nout_rate_max = 0.6          #"),
    ] {
        assert_ne!(on_can.replace(inner_out, new), on_can);
        let e = Config::from_toml(&on_can.replace(inner_out, new)).unwrap_err();
        assert_eq!(e.key, key, "{e}");
        assert!(e.message.contains("16777.215"), "{e}");
    }
    let text = DEFAULT_TOML.replace("can_speed_band_m_per_min = 0.1", "can_speed_band_m_per_min = 0.0");
    assert_eq!(Config::from_toml(&text).unwrap_err().key, "server.can_speed_band_m_per_min");
    // The drum → gauge 1 distance: left out, the simulated line's own, and none on a CAN line;
    // given, a length, and on the simulated line that line's.
    assert_eq!(Config::from_toml(DEFAULT_TOML).unwrap().drum_to_gauge1_m(), Some(15.0));
    assert_eq!(Config::from_toml(&on_can).unwrap().drum_to_gauge1_m(), None);
    let given = |toml: &str, l: &str| toml.replace("# drum_to_gauge1_m = 15.0", &format!("drum_to_gauge1_m = {l}"));
    assert_ne!(given(&on_can, "22.0"), on_can);
    assert_eq!(Config::from_toml(&given(&on_can, "22.0")).unwrap().drum_to_gauge1_m(), Some(22.0));
    assert_eq!(Config::from_toml(&given(DEFAULT_TOML, "15.0")).unwrap().drum_to_gauge1_m(), Some(15.0));
    for (toml, l) in [(on_can.as_str(), "0.0"), (on_can.as_str(), "nan"), (DEFAULT_TOML, "22.0")] {
        let e = Config::from_toml(&given(toml, l)).unwrap_err();
        assert_eq!(e.key, "cascade.drum_to_gauge1_m", "{l}: {e}");
    }
    assert!(Config::from_toml(&given(DEFAULT_TOML, "22.0")).unwrap_err().message.contains("sim.gauge1_m (15 m)"));
    // A nominal point is a positive thickness or speed (a negative one would turn the directions
    // the anti-windup judges by).
    let text = DEFAULT_TOML.replace(
        "scaling = { pv_nominal = 1040.4, out_nominal = 30.0 }",
        "scaling = { pv_nominal = 1040.4, out_nominal = -30.0 }",
    );
    assert_ne!(text, DEFAULT_TOML);
    let e = Config::from_toml(&text).unwrap_err();
    assert!(e.key.ends_with("out_nominal") && e.message.contains("> 0"), "{e}");
    // A host name the server may be reached by is a name, not a URL or name:port.
    let text = DEFAULT_TOML.replace("allowed_hosts = []", "allowed_hosts = [\"hmi:8080\"]");
    assert_ne!(text, DEFAULT_TOML);
    assert_eq!(Config::from_toml(&text).unwrap_err().key, "server.allowed_hosts");
    let text = DEFAULT_TOML.replace("allowed_hosts = []", "allowed_hosts = [\"hmi-line3.plant.example\"]");
    assert_eq!(Config::from_toml(&text).unwrap().server.allowed_hosts, ["hmi-line3.plant.example"]);
    // Each retention key is named for its own fault.
    let text = DEFAULT_TOML.replace("retention_raw_days = 30.0", "retention_raw_days = 0.0");
    assert_eq!(Config::from_toml(&text).unwrap_err().key, "history.retention_raw_days");
    let text = DEFAULT_TOML.replace("retention_1m_days = 365.0", "retention_1m_days = 10.0");
    assert_eq!(Config::from_toml(&text).unwrap_err().key, "history.retention_1m_days");
    let text = DEFAULT_TOML.replace("shutdown_drain_s = 5.0", "shutdown_drain_s = 0.0");
    assert_eq!(Config::from_toml(&text).unwrap_err().key, "server.shutdown_drain_s");
    // No WebSocket client at all is no dashboard; a file without the key takes 64.
    let text = DEFAULT_TOML.replace("ws_max_clients = 64", "ws_max_clients = 0");
    assert_ne!(text, DEFAULT_TOML);
    assert_eq!(Config::from_toml(&text).unwrap_err().key, "server.ws_max_clients");
    let older: String =
        DEFAULT_TOML.lines().filter(|l| !l.starts_with("ws_max_clients")).collect::<Vec<_>>().join("\n");
    assert_ne!(older, DEFAULT_TOML.trim_end());
    assert_eq!(Config::from_toml(&older).unwrap().server.ws_max_clients, 64);
    // The connection limits: each named for its own fault; a file without them takes the
    // defaults.
    for (from, to, key) in [
        ("max_connections = 512 ", "max_connections = 0 ", "server.max_connections"),
        ("max_connections_per_client = 64", "max_connections_per_client = 513", "server.max_connections_per_client"),
        ("max_connections_per_client = 64", "max_connections_per_client = 0", "server.max_connections_per_client"),
        ("header_read_timeout_s = 120.0", "header_read_timeout_s = 0.5", "server.header_read_timeout_s"),
        ("header_read_timeout_s = 120.0", "header_read_timeout_s = nan", "server.header_read_timeout_s"),
    ] {
        let text = DEFAULT_TOML.replace(from, to);
        assert_ne!(text, DEFAULT_TOML, "{from}");
        assert_eq!(Config::from_toml(&text).unwrap_err().key, key, "{to}");
    }
    let older: String = DEFAULT_TOML
        .lines()
        .filter(|l| !l.starts_with("max_connections") && !l.starts_with("header_read_timeout_s"))
        .collect::<Vec<_>>()
        .join("\n");
    let sv = Config::from_toml(&older).unwrap().server;
    assert_eq!((sv.max_connections, sv.max_connections_per_client, sv.header_read_timeout_s), (512, 64, 120.0));
}

#[test]
fn scenario_rules_that_protect_the_run() {
    // Setpoint and mode events belong after commissioning.
    let auto = "name = \"t\"\nduration = \"4h\"\nseed = 1\n[commissioning]\nmode = \"auto\"\nstep1 = \"30min\"\nstep2 = \"30min\"\n";
    let e = Scenario::from_toml(
        &format!("{auto}[[events]]\nat = \"20min\"\nkind = \"setpoint\"\nloop = \"outer\"\nvalue = 80.0\n"),
        &base(),
    )
    .unwrap_err();
    assert_eq!(e.key, "events[0].at", "{e}");
    // At its very end too (its last act sets the setpoints), and just after is fine.
    let at = |t: &str| {
        Scenario::from_toml(
            &format!("{auto}[[events]]\nat = \"{t}\"\nkind = \"setpoint\"\nloop = \"outer\"\nvalue = 80.0\n"),
            &base(),
        )
    };
    assert_eq!(at("1h").unwrap_err().key, "events[0].at");
    assert!(at("1h1min").is_ok());
    // A noise-free gauge would be judged frozen.
    let (key, _) = key_of("[noise]\nthin_gauge_um = 0.0\n");
    assert_eq!(key, "noise.thin_gauge_um");
    // The single loop runs on the cascade's ticks; the inner loop on scans.
    let (key, _) = key_of("[config.single]\nperiod_s = 30.0\n");
    assert_eq!(key, "config.single.period_s");
    let (key, _) =
        key_of("[config.cascade]\ninner_period_s = 10.0\nouter_period_s = 80.0\n[config.single]\nperiod_s = 10.0\n");
    assert_eq!(key, "config.cascade.inner_period_s");
    // A start outside the drum-speed limits of the loops.
    let (key, _) = key_of("[initial]\nspeed_m_per_min = 45.0\n");
    assert_eq!(key, "initial.speed_m_per_min");
    let (key, _) = key_of("[[events]]\nat = \"1h\"\nkind = \"throughput_ramp\"\npct = 2.0\nover = 0.5\n");
    assert_eq!(key, "events[0].over");
    let e = Scenario::from_toml(&MINIMAL.replace("\"2h\"", "\"40d\""), &base()).unwrap_err();
    assert_eq!(e.key, "duration");
    // The single loop runs (and is judged) at the cascades' thin setpoint: a configured one
    // outside its limits is refused, not left to a refusal the runner would have dropped.
    let thin68 = "[config.cascade.outer]\nsp_min = 65.0\nsetpoint = 68.0\nout_min = 800.0\n";
    let (key, message) = key_of(thin68);
    assert_eq!(key, "config.cascade.outer.setpoint", "{message}");
    assert!(message.contains("single.loop [70, 102]"), "{message}");
    let s = load(&format!("{thin68}[config.single.loop]\nsp_min = 65.0\n")).unwrap();
    assert_eq!(s.config.single.lp.setpoint, 68.0);
    // So are its PRBS levels in the automatic commissioning.
    let auto = "name = \"t\"\nduration = \"4h\"\nseed = 1\n[commissioning]\nmode = \"auto\"\nstep1 = \"30min\"\nstep2 = \"30min\"\n";
    let e = Scenario::from_toml(&format!("{auto}[config.single.loop]\nsp_max = 85.0\n"), &base()).unwrap_err();
    assert_eq!(e.key, "commissioning.outer_excitation_pct", "{e}");
    assert!(e.message.contains("single loop's setpoint limits"), "{e}");
    // A setpoint that tracks the measurement would move what the KPIs judge by.
    let (key, _) = key_of("[config.cascade.inner]\nsp_tracks_pv = true\n");
    assert_eq!(key, "config.cascade.inner.sp_tracks_pv");
    // What the scenario's own keys set is not set in [config] as well (one would be lost).
    let (key, _) = key_of("[initial]\nspeed_m_per_min = 31.0\n[config.sim]\nspeed_initial_m_per_min = 30.0\n");
    assert_eq!(key, "config.sim.speed_initial_m_per_min");
    let (key, _) = key_of("[noise]\nthin_gauge_um = 0.1\n[config.sim]\nnoise_thin_um = 0.2\n");
    assert_eq!(key, "config.sim.noise_thin_um");
    let (key, _) = key_of("[config.single.loop]\nsetpoint = 80.0\n");
    assert_eq!(key, "config.single.loop.setpoint");
}

#[test]
fn commissioning_steps_are_whole_samples_and_the_seed_is_the_scenarios() {
    let auto = |step2: &str| format!("[commissioning]\nmode = \"auto\"\nstep1 = \"20min\"\nstep2 = \"{step2}\"\n");
    let text = |extra: &str| format!("name = \"t\"\nduration = \"2h\"\nseed = 3\n{extra}");
    let e = Scenario::from_toml(&text(&auto("1207s")), &base()).unwrap_err();
    assert_eq!(e.key, "commissioning.step2", "{}", e.message);
    assert!(e.message.contains("whole number of inner samples (15 s)"), "{}", e.message);
    assert!(Scenario::from_toml(&text(&auto("1215s")), &base()).is_ok());
    let (key, msg) = key_of("[config.sim]\nseed = 99\n");
    assert_eq!(key, "config.sim.seed", "{msg}");
}

#[test]
fn recovery_is_the_first_time_the_film_is_back_and_stays() {
    use filmline::runner::kpi::RecoveryTracker;
    let mut r = RecoveryTracker::new(1.0, 60.0);
    r.event("a".into(), 0.0, 10.0);
    r.event("b".into(), 0.0, 10.0); // same instant: one window
    for (t, e) in
        [(15.0, 3.0), (30.0, 0.5), (45.0, 0.2), (60.0, 0.1), (75.0, 0.0), (90.0, 0.3), (105.0, 2.0), (120.0, 0.0)]
    {
        r.sample(t, e);
    }
    r.event("c".into(), 200.0, 15.0);
    for t in [215.0, 230.0, 245.0, 260.0, 275.0] {
        r.sample(t, 0.1);
    }
    r.event("d".into(), 300.0, 15.0);
    for t in [315.0, 330.0, 345.0, 360.0, 375.0, 390.0] {
        r.sample(t, -2.0);
    }
    // In the band, but the next event comes before it could be seen at the gauge and held.
    r.event("e".into(), 400.0, 30.0);
    for t in [415.0, 430.0, 445.0, 460.0, 475.0] {
        r.sample(t, 0.1);
    }
    r.event("f".into(), 490.0, 30.0);
    let out = r.finish();
    assert_eq!(out.len(), 5);
    assert_eq!(out[0].event, "a + b");
    assert_eq!(out[0].recovery_s, Some(30.0), "latched at the first stretch that held 60 s");
    assert_eq!(out[0].max_dev_pct, 3.0);
    assert_eq!((out[1].recovery_s, out[1].judged), (Some(0.0), true), "never left the band in 75 s ≥ 15 + 60");
    assert_eq!((out[2].recovery_s, out[2].judged), (None, true), "left the band and never came back");
    assert_eq!((out[3].recovery_s, out[3].judged), (None, false), "75 s < 30 s to the gauge + 60 s hold");
    assert_eq!((out[4].recovery_s, out[4].judged), (None, false), "no sample after it");
}

#[test]
fn a_socket_send_buffer_out_of_range_is_refused_naming_the_key() {
    let with = |v: i64| {
        let mut t = base();
        t["server"].as_table_mut().unwrap().insert("socket_send_buffer_bytes".into(), v.into());
        Config::from_table(t).and_then(|c| c.validate().map(|()| c))
    };
    assert_eq!(with(0).unwrap().server.socket_send_buffer_bytes, 0, "0 = kernel autotuning");
    assert_eq!(with(65536).unwrap().server.socket_send_buffer_bytes, 65536);
    for bad in [100, 64 << 20] {
        assert_eq!(with(bad).unwrap_err().key, "server.socket_send_buffer_bytes", "{bad}");
    }
}

/// A different fault on a target while a timed one runs there would end it early (the simulator
/// holds one per gauge and one for the drive): refused, naming the later event. The same fault
/// again (a new end), a `none` fault (ending it), or one on another target are accepted.
#[test]
fn overlapping_faults_on_one_target_are_refused_unless_they_extend_or_end_it() {
    let fault = |at: &str, target: &str, fault: &str, duration: &str| {
        format!("[[events]]\nat = \"{at}\"\n{target}\nfault = {{ {fault} }}\n{duration}\n")
    };
    let drive = "kind = \"drive_fault\"";
    let thin = "kind = \"gauge_fault\"\ngauge = \"thin\"";
    let thick = "kind = \"gauge_fault\"\ngauge = \"thick\"";
    let limit = "kind = \"speed_limit\", max_m_per_min = 31.0";
    let rate = "kind = \"rate_limit\", m_per_min_per_s = 0.01";
    // A timed fault on gauge 2, from 30 to 50 min, then another event on a gauge.
    let off_then = |at: &str, target: &str, f: &str, duration: &str| {
        fault("30min", thin, "kind = \"off_sheet\"", "duration = \"20min\"") + &fault(at, target, f, duration)
    };
    let cases = [
        // Written out of order: the later event in time is named, by its place in the file.
        (
            fault("70min", drive, rate, "duration = \"5min\"") + &fault("1h", drive, limit, "duration = \"40min\""),
            Some("events[0].at"),
        ),
        (off_then("35min", thin, "kind = \"frozen\"", "duration = \"2min\""), Some("events[1].at")),
        (off_then("35min", thin, "kind = \"off_sheet\"", "duration = \"2min\""), None),
        (off_then("35min", thin, "kind = \"none\"", ""), None),
        (off_then("35min", thick, "kind = \"frozen\"", "duration = \"2min\""), None),
        (off_then("50min", thin, "kind = \"frozen\"", "duration = \"2min\""), None),
        // A fault without a duration runs until another replaces it.
        (
            fault("30min", thin, "kind = \"off_sheet\"", "")
                + &fault("35min", thin, "kind = \"frozen\"", "duration = \"2min\""),
            None,
        ),
    ];
    for (extra, want) in cases {
        let got = load(&extra).map(|_| ()).map_err(|e| (e.key, e.message));
        match want {
            Some(key) => assert_eq!(got.as_ref().map_err(|e| e.0.as_str()), Err(key), "{extra}: {got:?}"),
            None => assert!(got.is_ok(), "{extra}: {got:?}"),
        }
    }
}

/// The scenario's `[initial]` values replace the configured ones before the configuration is
/// judged: limits the scenario moves past a default are not held against that default.
#[test]
fn initial_values_are_judged_in_place_of_the_defaults_they_replace() {
    let s = load("[config.sim]\nspeed_min_m_per_min = 32.0\n[initial]\nspeed_m_per_min = 35.0\n").unwrap();
    assert_eq!(s.config.sim.speed_initial_m_per_min, 35.0);
    let s = load(
        "[config.cascade.outer]\nsp_min = 90.0\n[config.single.loop]\nsp_min = 90.0\n[initial]\nthin_sp_um = 95.0\n",
    )
    .unwrap();
    assert_eq!((s.config.cascade.outer.setpoint, s.config.single.lp.setpoint), (95.0, 95.0));
    // ... while a value of the scenario's that breaks a limit is still named by its own key.
    let (key, msg) = key_of("[config.sim]\nspeed_min_m_per_min = 32.0\n[initial]\nspeed_m_per_min = 31.0\n");
    assert_eq!(key, "initial.speed_m_per_min", "{msg}");
    let (key, msg) = key_of("[config.sim]\nspeed_min_m_per_min = 32.0\n");
    assert_eq!(key, "config.sim.speed_initial_m_per_min", "the default breaks it: {msg}");
}
