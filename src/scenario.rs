//! Scenario files (`scenarios/*.toml`): what the offline runner plays against the simulated line.
//!
//! ```toml
//! name = "throughput step"                  # required
//! description = "−3 % melt throughput at 2 h"
//! duration = "6h"                           # "90s", "90min", "2h30min", "1d", or seconds (≥ 60 s)
//! seed = 7                                  # every random process derives from it
//!
//! [initial]                                 # optional; defaults from the configuration
//! speed_m_per_min = 30.0
//! thin_sp_um = 85.0
//!
//! [commissioning]
//! mode = "auto"                             # or "configured": start from the configured models
//! step1 = "30min"                           # auto: inner identification, outer loop open
//! step2 = "60min"                           # auto: cascade closed, outer identification
//! inner_excitation_pct = 1.0                # PRBS amplitude on the inner setpoint in step 1
//! outer_excitation_pct = 0.5                # PRBS amplitude on the outer setpoint in step 2
//!
//! [noise]                                   # processes running from t = 0
//! throughput_walk_pct_per_sqrt_h = 0.5
//! throughput_walk_tau_s = 3600.0
//! surge_amplitude_pct = 0.0
//! surge_period_s = 600.0
//! thick_gauge_um = 2.0                      # gauge noise per reading (σ)
//! thin_gauge_um = 0.2
//!
//! [config]                                  # overrides of config/default.toml, same keys
//! sim.drive_lag_s = 3.0
//!
//! [[events]]                                # timed events, any order (at one time: file order)
//! at = "2h"
//! kind = "throughput_step"                  # see [`Action`] for every kind and its keys
//! pct = -3.0
//! ```
//!
//! Times are measured from the start of the run. Unknown keys and impossible values are rejected
//! with the key's path (`events[2].pct: …`; events are counted from 0 in the order of the file). The commissioning's steps are whole inner samples
//! (`cascade.inner_period_s`), the run lasts longer than the commissioning plus one sample, and
//! no event comes after the run's last sample; the seed is the top-level `seed` only (not
//! `config.sim.seed`). What a run still cannot do as asked (an event the controller refuses, a
//! ramp faster than the simulator's fastest, a setpoint event while a commissioning the line
//! delayed still runs: applied when it ends) is reported in the run's `warnings`.

use crate::config::{Config, ConfigError, de_error, join_key, merge, parse_table};
use crate::control::modes::{LoopId, Mode};
use crate::plant::GaugeId;
use crate::plant::disturbance::{Disturbances, DriveFault, GaugeFault};
use serde::{Deserialize, Deserializer, Serialize};
use std::path::Path;

/// Longest scenario (s): 31 days.
pub const MAX_DURATION_S: f64 = 31.0 * 86400.0;

/// A span of time in seconds, written `"90s"`, `"15min"`, `"2h"`, `"1d"`, combinations such as
/// `"1h30min"`, or a plain number of seconds.
#[derive(Debug, Clone, Copy, PartialEq, PartialOrd, Serialize)]
pub struct Seconds(pub f64);

impl Seconds {
    /// Parses the text form.
    pub fn parse(text: &str) -> Result<Self, String> {
        let t = text.trim();
        if t.is_empty() {
            return Err("empty duration".into());
        }
        if let Ok(v) = t.parse::<f64>() {
            return Self::checked(v, text);
        }
        // Units largest first, each at most once (`1h30min`, not `30min1h` or `5s5s`).
        let (mut total, mut rest, mut last_scale) = (0.0, t, f64::INFINITY);
        while !rest.is_empty() {
            let num_len = rest.find(|c: char| !(c.is_ascii_digit() || c == '.')).unwrap_or(rest.len());
            if num_len == 0 {
                return Err(format!("`{text}` is not a duration (e.g. 90s, 15min, 2h, 1h30min, 1d)"));
            }
            let n: f64 = rest[..num_len].parse().map_err(|_| format!("`{text}`: bad number"))?;
            rest = &rest[num_len..];
            let unit_len = rest.find(|c: char| c.is_ascii_digit() || c == '.').unwrap_or(rest.len());
            let unit = rest[..unit_len].trim();
            let scale = match unit {
                "s" | "sec" => 1.0,
                "m" | "min" => 60.0,
                "h" => 3600.0,
                "d" => 86400.0,
                _ => return Err(format!("`{text}`: unknown unit `{unit}` (use s, min, h or d)")),
            };
            if scale >= last_scale {
                return Err(format!("`{text}`: each unit once, largest first (e.g. 1h30min)"));
            }
            last_scale = scale;
            total += n * scale;
            rest = &rest[unit_len..];
        }
        Self::checked(total, text)
    }

    /// `v` as a duration; the error quotes `shown`, as written, so the loader can find its key.
    fn checked(v: f64, shown: &str) -> Result<Self, String> {
        if v.is_finite() && v >= 0.0 {
            Ok(Self(v))
        } else {
            Err(format!("`{shown}`: a duration must be finite and ≥ 0"))
        }
    }
}

impl<'de> Deserialize<'de> for Seconds {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        #[derive(Deserialize)]
        #[serde(untagged)]
        enum Raw {
            Num(f64),
            Text(String),
            Other(toml::Value),
        }
        match Raw::deserialize(d)? {
            Raw::Num(v) => Seconds::checked(v, &v.to_string()),
            Raw::Text(t) => Seconds::parse(&t),
            Raw::Other(v) => Err(format!("`{v}` is not a duration (e.g. \"90s\", \"15min\", \"2h\", or seconds)")),
        }
        .map_err(serde::de::Error::custom)
    }
}

/// Starting point, overriding the configuration.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Initial {
    /// Drum speed at t = 0 (m/min); the line starts at steady state there.
    pub speed_m_per_min: Option<f64>,
    /// Thin-film setpoint (µm).
    pub thin_sp_um: Option<f64>,
    /// Thick-sheet setpoint (µm); default: `thin_sp_um` times the stretch ratios when that is
    /// given, else the configured inner setpoint.
    pub thick_sp_um: Option<f64>,
}

/// How the run gets its models.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "mode", rename_all = "snake_case", try_from = "RawCommissioning")]
pub enum Commissioning {
    /// Start with the configured models, cascade closed from the first good sample.
    Configured,
    /// The two-step commissioning of the paper, run automatically.
    Auto {
        /// Step 1: outer loop open (MAN), inner in AUTO identifying its model under a PRBS on
        /// its setpoint.
        step1: Seconds,
        /// Step 2: cascade closed (inner CAS, outer AUTO), outer model identified under a PRBS
        /// on the outer setpoint.
        step2: Seconds,
        /// PRBS amplitude on the inner setpoint (% of it), default 1.
        inner_excitation_pct: f64,
        /// PRBS amplitude on the outer setpoint (% of it), default 0.5.
        outer_excitation_pct: f64,
    },
}

fn default_inner_exc() -> f64 {
    1.0
}
fn default_outer_exc() -> f64 {
    0.5
}

// Read flat and checked key by key: serde would ignore extra keys next to a unit variant's tag.
#[derive(Deserialize)]
#[serde(rename_all = "snake_case")]
enum CommissioningMode {
    Configured,
    Auto,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawCommissioning {
    mode: CommissioningMode,
    step1: Option<Seconds>,
    step2: Option<Seconds>,
    inner_excitation_pct: Option<f64>,
    outer_excitation_pct: Option<f64>,
}

impl TryFrom<RawCommissioning> for Commissioning {
    type Error = String;
    fn try_from(r: RawCommissioning) -> Result<Self, String> {
        match r.mode {
            CommissioningMode::Configured => {
                let auto_only = [
                    ("step1", r.step1.is_some()),
                    ("step2", r.step2.is_some()),
                    ("inner_excitation_pct", r.inner_excitation_pct.is_some()),
                    ("outer_excitation_pct", r.outer_excitation_pct.is_some()),
                ];
                match auto_only.iter().find(|(_, set)| *set) {
                    Some((key, _)) => Err(format!("`{key}` applies only to mode = \"auto\"")),
                    None => Ok(Commissioning::Configured),
                }
            }
            CommissioningMode::Auto => Ok(Commissioning::Auto {
                step1: r.step1.ok_or("mode = \"auto\" needs `step1`")?,
                step2: r.step2.ok_or("mode = \"auto\" needs `step2`")?,
                inner_excitation_pct: r.inner_excitation_pct.unwrap_or_else(default_inner_exc),
                outer_excitation_pct: r.outer_excitation_pct.unwrap_or_else(default_outer_exc),
            }),
        }
    }
}

impl Commissioning {
    /// Time at which commissioning is over and KPIs start (s).
    pub fn end_s(&self) -> f64 {
        match self {
            Commissioning::Configured => 0.0,
            Commissioning::Auto { step1, step2, .. } => step1.0 + step2.0,
        }
    }
}

/// Noise processes running from the start.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Noise {
    /// Throughput random walk's diffusion (%/√h: with τ = 0 the σ of its change over an hour;
    /// with τ > 0 a stationary spread of σ·√(τ / 7200 s)).
    #[serde(default)]
    pub throughput_walk_pct_per_sqrt_h: f64,
    /// Mean reversion of the walk (s); 0 = pure random walk.
    #[serde(default)]
    pub throughput_walk_tau_s: f64,
    /// Extruder surging amplitude (%).
    #[serde(default)]
    pub surge_amplitude_pct: f64,
    /// Surging period (s).
    #[serde(default)]
    pub surge_period_s: f64,
    /// Gauge 1 noise per reading (µm σ); default from the configuration.
    pub thick_gauge_um: Option<f64>,
    /// Gauge 2 noise per reading (µm σ).
    pub thin_gauge_um: Option<f64>,
}

/// Which loop an event addresses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LoopName {
    /// Thin film.
    Outer,
    /// Thick sheet.
    Inner,
}

impl From<LoopName> for LoopId {
    fn from(l: LoopName) -> Self {
        match l {
            LoopName::Outer => LoopId::Outer,
            LoopName::Inner => LoopId::Inner,
        }
    }
}

/// What a timed event does.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Action {
    /// Melt throughput offset steps to `pct` (% of nominal, absolute, not added).
    ThroughputStep {
        /// New offset.
        pct: f64,
    },
    /// Throughput offset ramps to `pct` over `over`.
    ThroughputRamp {
        /// Target offset.
        pct: f64,
        /// Ramp duration.
        over: Seconds,
    },
    /// Sets the throughput random walk.
    ThroughputWalk {
        /// Diffusion (%/√h, as `[noise] throughput_walk_pct_per_sqrt_h`); 0 switches it off,
        /// the throughput staying where the walk left it.
        pct_per_sqrt_h: f64,
        /// Mean reversion (s; 0: a pure random walk); left out, the one in force stays
        /// (`[noise] throughput_walk_tau_s`, or an earlier event's).
        #[serde(default)]
        tau_s: Option<f64>,
    },
    /// Sets extruder surging.
    Surging {
        /// Amplitude (%); 0 switches it off. A change (off too) takes over at the surge's next
        /// zero crossing, so it is no step.
        amplitude_pct: f64,
        /// Period (s).
        period_s: f64,
    },
    /// Stretch-ratio offsets step (absolute %, the outer loop's disturbance).
    StretchStep {
        /// MD ratio offset.
        #[serde(default)]
        md_pct: f64,
        /// TD ratio offset.
        #[serde(default)]
        td_pct: f64,
    },
    /// A gauge fault, cleared after `duration` (or never).
    GaugeFault {
        /// Gauge.
        gauge: GaugeId,
        /// The fault.
        fault: GaugeFault,
        /// How long it lasts.
        duration: Option<Seconds>,
    },
    /// A drive fault, cleared after `duration` (or never).
    DriveFault {
        /// The fault.
        fault: DriveFault,
        /// How long it lasts.
        duration: Option<Seconds>,
    },
    /// A setpoint change (grade change: `loop = "outer"`, `value = 75.0`), at once or along a
    /// ramp of `ramp_per_min` µm per minute.
    Setpoint {
        /// Loop.
        #[serde(rename = "loop")]
        lp: LoopName,
        /// New setpoint (µm).
        value: f64,
        /// Go there at this rate (µm/min, > 0) instead of at once.
        #[serde(default)]
        ramp_per_min: Option<f64>,
    },
    /// An operator mode switch.
    Mode {
        /// Loop.
        #[serde(rename = "loop")]
        lp: LoopName,
        /// Mode.
        mode: Mode,
    },
}

impl Action {
    /// Short name for tables.
    pub fn label(&self) -> String {
        match self {
            Action::ThroughputStep { pct } => format!("throughput step {pct:+}%"),
            Action::ThroughputRamp { pct, over } => format!("throughput ramp to {pct:+}% over {:.0}s", over.0),
            Action::ThroughputWalk { pct_per_sqrt_h, .. } => format!("throughput walk {pct_per_sqrt_h}%/√h"),
            Action::Surging { amplitude_pct, period_s } => format!("surging ±{amplitude_pct}% / {period_s}s"),
            Action::StretchStep { md_pct, td_pct } => format!("stretch step MD {md_pct:+}% TD {td_pct:+}%"),
            Action::GaugeFault { gauge, fault, .. } => format!("{gauge:?} gauge {fault:?}").to_lowercase(),
            Action::DriveFault { fault, .. } => format!("drive {fault:?}").to_lowercase(),
            Action::Setpoint { lp, value, ramp_per_min: None } => format!("{lp:?} setpoint {value}").to_lowercase(),
            Action::Setpoint { lp, value, ramp_per_min: Some(r) } => {
                format!("{lp:?} setpoint {value} at {r}/min").to_lowercase()
            }
            Action::Mode { lp, mode } => format!("{lp:?} mode {mode:?}").to_lowercase(),
        }
    }

    /// Whether the event disturbs the line or the setpoint (its recovery is a KPI); mode
    /// switches are not (the runner also judges the moment a timed fault clears).
    pub fn is_disturbance(&self) -> bool {
        !matches!(self, Action::Mode { .. })
    }
}

/// A timed event.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Event {
    /// When (s from the start).
    pub at: Seconds,
    /// What.
    pub action: Action,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawScenario {
    name: String,
    #[serde(default)]
    description: String,
    duration: Seconds,
    seed: u64,
    #[serde(default)]
    initial: Initial,
    commissioning: Commissioning,
    #[serde(default)]
    noise: Noise,
    #[serde(default)]
    config: toml::Table,
    #[serde(default)]
    events: Vec<toml::Table>,
}

/// A loaded, validated scenario with the configuration it runs under.
#[derive(Debug, Clone, PartialEq)]
pub struct Scenario {
    /// Name.
    pub name: String,
    /// What it shows.
    pub description: String,
    /// Run length (s).
    pub duration_s: f64,
    /// Seed.
    pub seed: u64,
    /// Start.
    pub initial: Initial,
    /// Commissioning.
    pub commissioning: Commissioning,
    /// Noise processes.
    pub noise: Noise,
    /// Events, sorted by time.
    pub events: Vec<Event>,
    /// The configuration: defaults, the `[config]` overrides, the seed and the noise levels.
    pub config: Config,
}

/// A scenario error naming the key.
pub type ScenarioError = ConfigError;

fn err(key: impl Into<String>, message: impl Into<String>) -> ScenarioError {
    ConfigError { key: key.into(), message: message.into() }
}

impl Scenario {
    /// Reads and validates a scenario file against `base` (usually the shipped configuration).
    pub fn load(path: &Path, base: &toml::Table) -> Result<Self, ScenarioError> {
        // The caller names the file (`--scenario: FILE: …`): the error alone here.
        let text = std::fs::read_to_string(path).map_err(|e| err("", e.to_string()))?;
        Self::from_toml(&text, base)
    }

    /// Parses and validates scenario text.
    pub fn from_toml(text: &str, base: &toml::Table) -> Result<Self, ScenarioError> {
        let table = parse_table(text)?;
        let raw: RawScenario = toml::Value::Table(table).try_into().map_err(|e: toml::de::Error| de_error(&e))?;
        if raw.name.trim().is_empty() {
            return Err(err("name", "must not be empty"));
        }
        if !(raw.duration.0 >= 60.0) {
            return Err(err("duration", "must be at least one minute"));
        }
        // The simulator's seed is the scenario's (`--seed` and `compare --seeds` replace it): one
        // in `[config.sim]` would be overwritten without a word.
        if raw.config.get("sim").and_then(toml::Value::as_table).is_some_and(|t| t.contains_key("seed")) {
            return Err(err(
                "config.sim.seed",
                "the scenario's top-level `seed` seeds the simulator: set that instead",
            ));
        }
        // The runner's `--controller` picks the algorithm of every run (compare runs all three):
        // one set here would be overridden without a word.
        for section in ["cascade", "single"] {
            if raw.config.get(section).and_then(toml::Value::as_table).is_some_and(|t| t.contains_key("algorithm")) {
                return Err(err(
                    if section == "cascade" { "config.cascade.algorithm" } else { "config.single.algorithm" },
                    "the runner's --controller (cgpc, pi, gpc) chooses the algorithm of each run",
                ));
            }
        }
        // What the scenario's own keys set, set in `[config]` too: one would be overwritten
        // without a word.
        let in_config = |section: &str, sub: Option<&str>, key: &str| {
            let t = raw.config.get(section).and_then(toml::Value::as_table);
            let t = match sub {
                Some(sub) => t.and_then(|t| t.get(sub)).and_then(toml::Value::as_table),
                None => t,
            };
            t.is_some_and(|t| t.contains_key(key))
        };
        for (given, section, key, own) in [
            (raw.initial.speed_m_per_min.is_some(), "sim", "speed_initial_m_per_min", "initial.speed_m_per_min"),
            (raw.noise.thick_gauge_um.is_some(), "sim", "noise_thick_um", "noise.thick_gauge_um"),
            (raw.noise.thin_gauge_um.is_some(), "sim", "noise_thin_um", "noise.thin_gauge_um"),
        ] {
            if given && in_config(section, None, key) {
                return Err(err(
                    format!("config.{section}.{key}"),
                    format!("the scenario's `{own}` sets it: give one"),
                ));
            }
        }
        // The single loop runs at the cascade's thin setpoint, for a side-by-side comparison.
        if in_config("single", Some("loop"), "setpoint") {
            return Err(err(
                "config.single.loop.setpoint",
                "the single loop runs at the cascade's thin setpoint (`initial.thin_sp_um`, or \
                 `config.cascade.outer.setpoint`)",
            ));
        }
        let own_line = raw.config.get("server").and_then(|s| s.get("line")).and_then(toml::Value::as_str);
        if own_line.is_some_and(|l| l != "sim") {
            return Err(err("config.server.line", "a scenario runs on the simulated line: \"sim\" only"));
        }
        let mut cfg_table = base.clone();
        merge(&mut cfg_table, &raw.config);
        // A scenario runs on the simulator whatever line the base configuration serves: its
        // checks of the simulated line apply (a `--config` for a CAN line would skip them).
        if let Some(toml::Value::Table(server)) = cfg_table.get_mut("server") {
            server.insert("line".into(), toml::Value::String("sim".into()));
        }
        // Checked once the scenario's own `[initial]` and `[noise]` values are in: the defaults
        // they replace must not be judged against the scenario's limits (a higher speed_min
        // with the initial speed above it).
        let mut config: Config = toml::Value::Table(cfg_table).try_into().map_err(|e: toml::de::Error| {
            let e = de_error(&e);
            err(join_key("config", &e.key), e.message)
        })?;
        config.sim.seed = raw.seed;
        // A setpoint that follows the measurement in MAN would move what the KPIs judge by (after
        // a shed the scenario's setpoint is lost, and the offset left no longer counted).
        for (on, key) in [
            (config.cascade.inner.sp_tracks_pv, "config.cascade.inner.sp_tracks_pv"),
            (config.cascade.outer.sp_tracks_pv, "config.cascade.outer.sp_tracks_pv"),
            (config.single.lp.sp_tracks_pv, "config.single.loop.sp_tracks_pv"),
        ] {
            if on {
                return Err(err(
                    key,
                    "must be false in a scenario: its KPIs are judged against the setpoints the scenario sets",
                ));
            }
        }
        let i = &raw.initial;
        if let Some(v) = i.speed_m_per_min {
            config.sim.speed_initial_m_per_min = v;
        }
        let n = &raw.noise;
        if let Some(v) = n.thick_gauge_um {
            config.sim.noise_thick_um = v;
        }
        if let Some(v) = n.thin_gauge_um {
            config.sim.noise_thin_um = v;
        }
        if !(raw.duration.0 <= MAX_DURATION_S) {
            return Err(err("duration", format!("must be at most {MAX_DURATION_S} s (31 days)")));
        }
        // What the `[initial]` checks below rely on (the simulator's ratios, the loops' limits),
        // judged first: a broken limit is named by its own key, not blamed on an initial value.
        config.sim.validate().map_err(|e| match e.field {
            "speed_initial_m_per_min" if i.speed_m_per_min.is_some() => err("initial.speed_m_per_min", e.message),
            "noise_thick_um" if n.thick_gauge_um.is_some() => err("noise.thick_gauge_um", e.message),
            "noise_thin_um" if n.thin_gauge_um.is_some() => err("noise.thin_gauge_um", e.message),
            f => err(format!("config.sim.{f}"), e.message),
        })?;
        for (name, lp) in [
            ("cascade.outer", &config.cascade.outer),
            ("cascade.inner", &config.cascade.inner),
            ("single.loop", &config.single.lp),
        ] {
            for (lo_key, lo, hi_key, hi) in
                [("out_min", lp.out_min, "out_max", lp.out_max), ("sp_min", lp.sp_min, "sp_max", lp.sp_max)]
            {
                if !lo.is_finite() {
                    return Err(err(format!("config.{name}.{lo_key}"), "must be finite"));
                }
                if !(hi.is_finite() && hi > lo) {
                    return Err(err(
                        format!("config.{name}.{hi_key}"),
                        format!("must be finite and greater than {lo_key}"),
                    ));
                }
            }
        }
        if let Some(sp) = i.thin_sp_um {
            let c = &config.cascade.outer;
            if !(c.sp_min..=c.sp_max).contains(&sp) {
                return Err(err("initial.thin_sp_um", format!("must lie within [{}, {}]", c.sp_min, c.sp_max)));
            }
            config.cascade.outer.setpoint = sp;
            reachable_thin(sp, &config).map_err(|(_, m)| err("initial.thin_sp_um", m))?;
            let c = &config.single.lp;
            if !(c.sp_min..=c.sp_max).contains(&sp) {
                return Err(err(
                    "initial.thin_sp_um",
                    format!("must lie within single.loop [{}, {}]", c.sp_min, c.sp_max),
                ));
            }
            config.single.lp.setpoint = sp;
        }
        let stretch = config.sim.md_ratio * config.sim.td_ratio;
        let thick_sp = i.thick_sp_um.unwrap_or(if i.thin_sp_um.is_some() {
            config.cascade.outer.setpoint * stretch
        } else {
            config.cascade.inner.setpoint
        });
        let c = &config.cascade.inner;
        if !(c.sp_min..=c.sp_max).contains(&thick_sp) {
            // The key written: a thick setpoint derived from the thin one names the thin one.
            return Err(match (i.thick_sp_um, i.thin_sp_um) {
                (None, Some(thin)) => err(
                    "initial.thin_sp_um",
                    format!(
                        "gives a thick-sheet setpoint of {:.1} µm ({thin} µm × the stretch ratios {stretch:.2}), \
                         outside the inner loop's [{}, {}]",
                        thick_sp, c.sp_min, c.sp_max
                    ),
                ),
                (Some(_), _) => err("initial.thick_sp_um", format!("must lie within [{}, {}]", c.sp_min, c.sp_max)),
                (None, None) => {
                    err("config.cascade.inner.setpoint", format!("must lie within [{}, {}]", c.sp_min, c.sp_max))
                }
            });
        }
        // Every run closes the cascade (or tries to): the thin setpoint it starts on, and the
        // thick one the cascade closes from, lie within the outer loop's output limits.
        if i.thin_sp_um.is_none() {
            reachable_thin(config.cascade.outer.setpoint, &config)
                .map_err(|(_, m)| err("config.cascade.outer.setpoint", m))?;
            // The single loop runs at the same thin setpoint (compared side by side).
            let (sp, c) = (config.cascade.outer.setpoint, &config.single.lp);
            if !(c.sp_min..=c.sp_max).contains(&sp) {
                return Err(err(
                    "config.cascade.outer.setpoint",
                    format!(
                        "must lie within single.loop [{}, {}] too: the single loop runs at the same thin setpoint",
                        c.sp_min, c.sp_max
                    ),
                ));
            }
            config.single.lp.setpoint = sp;
        }
        let o = &config.cascade.outer;
        if !(o.out_min..=o.out_max).contains(&thick_sp) {
            let key = match (i.thick_sp_um, i.thin_sp_um) {
                (Some(_), _) => "initial.thick_sp_um",
                (None, Some(_)) => "initial.thin_sp_um",
                (None, None) => "config.cascade.inner.setpoint",
            };
            return Err(err(
                key,
                format!(
                    "a thick-sheet setpoint of {thick_sp:.1} µm is outside the outer loop's output limits [{}, {}]: \
                     the cascade would not close on it",
                    o.out_min, o.out_max
                ),
            ));
        }
        config.cascade.inner.setpoint = thick_sp;
        // A value the scenario gave is named by its own key.
        config.validate().map_err(|e| match e.key.as_str() {
            "sim.speed_initial_m_per_min" if i.speed_m_per_min.is_some() => err("initial.speed_m_per_min", e.message),
            "sim.noise_thick_um" if n.thick_gauge_um.is_some() => err("noise.thick_gauge_um", e.message),
            "sim.noise_thin_um" if n.thin_gauge_um.is_some() => err("noise.thin_gauge_um", e.message),
            "cascade.outer.setpoint" | "single.loop.setpoint" if i.thin_sp_um.is_some() => {
                err("initial.thin_sp_um", e.message)
            }
            "cascade.inner.setpoint" if i.thick_sp_um.is_some() => err("initial.thick_sp_um", e.message),
            "cascade.inner.setpoint" if i.thin_sp_um.is_some() => err("initial.thin_sp_um", e.message),
            k => err(join_key("config", k), e.message),
        })?;
        let period = config.cascade.inner_period_s;
        if raw.commissioning == Commissioning::Configured && !(raw.duration.0 > period) {
            return Err(err("duration", format!("must be longer than one inner sample ({period} s)")));
        }
        if let Commissioning::Auto { step1, step2, inner_excitation_pct, outer_excitation_pct } = &raw.commissioning {
            // Each step ends on a sample, so the events just after it come after it.
            for (k, v) in [("step1", step1.0), ("step2", step2.0)] {
                if ((v / period).round() * period - v).abs() > 1e-9 * v {
                    return Err(err(
                        format!("commissioning.{k}"),
                        format!("must be a whole number of inner samples ({period} s)"),
                    ));
                }
            }
            let samples = config.cascade.outer_period_s;
            if step1.0 < 10.0 * samples {
                return Err(err(
                    "commissioning.step1",
                    format!("must be at least 10 outer samples ({} s)", 10.0 * samples),
                ));
            }
            if step2.0 < 10.0 * samples {
                return Err(err(
                    "commissioning.step2",
                    format!("must be at least 10 outer samples ({} s)", 10.0 * samples),
                ));
            }
            if step1.0 + step2.0 >= raw.duration.0 {
                return Err(err("commissioning.step2", "commissioning must end before the run does"));
            }
            if !(raw.duration.0 > step1.0 + step2.0 + period) {
                return Err(err(
                    "duration",
                    format!(
                        "must be longer than the commissioning ({} s) plus one sample ({period} s)",
                        step1.0 + step2.0
                    ),
                ));
            }
            for (k, v) in
                [("inner_excitation_pct", *inner_excitation_pct), ("outer_excitation_pct", *outer_excitation_pct)]
            {
                if !(v > 0.0 && v <= 10.0) {
                    return Err(err(format!("commissioning.{k}"), "must be within (0, 10]"));
                }
            }
            // The excitation's levels are setpoints the loops must take: inside their limits, or
            // the runner's requests would be refused and the identification get no excitation.
            let (inner, outer, single) = (&config.cascade.inner, &config.cascade.outer, &config.single.lp);
            for (k, pct, sp, lo, hi, whose) in [
                ("inner_excitation_pct", *inner_excitation_pct, thick_sp, inner.sp_min, inner.sp_max, "loop's"),
                ("outer_excitation_pct", *outer_excitation_pct, outer.setpoint, outer.sp_min, outer.sp_max, "loop's"),
                // The single loop identifies under the same thin-film PRBS.
                (
                    "outer_excitation_pct",
                    *outer_excitation_pct,
                    outer.setpoint,
                    single.sp_min,
                    single.sp_max,
                    "single loop's",
                ),
            ] {
                let (down, up) = (sp * (1.0 - pct / 100.0), sp * (1.0 + pct / 100.0));
                if down < lo || up > hi {
                    return Err(err(
                        format!("commissioning.{k}"),
                        format!(
                            "±{pct} % around the setpoint {sp} takes it to {down:.2} … {up:.2}, outside the {whose} \
                             setpoint limits [{lo}, {hi}]"
                        ),
                    ));
                }
            }
            // Step 2's levels are thin setpoints the closed cascade must make.
            let sp = outer.setpoint;
            for level in [sp * (1.0 - outer_excitation_pct / 100.0), sp * (1.0 + outer_excitation_pct / 100.0)] {
                reachable_thin(level, &config).map_err(|(_, m)| {
                    err("commissioning.outer_excitation_pct", format!("its level {level:.2} µm {m}"))
                })?;
            }
        }
        let d = Disturbances {
            throughput_walk_pct_per_sqrt_h: n.throughput_walk_pct_per_sqrt_h,
            throughput_walk_tau_s: n.throughput_walk_tau_s,
            surge_amplitude_pct: n.surge_amplitude_pct,
            surge_period_s: n.surge_period_s,
            ..Disturbances::default()
        };
        d.validate().map_err(|e| {
            let key = match e.field {
                "throughput_walk_pct_per_sqrt_h"
                | "throughput_walk_tau_s"
                | "surge_amplitude_pct"
                | "surge_period_s" => {
                    format!("noise.{}", e.field)
                }
                f => format!("noise.{f}"),
            };
            err(key, e.message)
        })?;
        let mut events = Vec::with_capacity(raw.events.len());
        for (k, mut t) in raw.events.into_iter().enumerate() {
            let key = |f: &str| format!("events[{k}].{f}");
            let at = t.remove("at").ok_or_else(|| err(format!("events[{k}]"), "missing key `at`"))?;
            let at: Seconds = at.try_into().map_err(|e: toml::de::Error| err(key("at"), de_error(&e).message))?;
            if at.0 > raw.duration.0 {
                return Err(err(key("at"), "after the end of the run"));
            }
            // The run ends on its last whole sample: an event after it would never happen.
            let last_sample = (raw.duration.0 / period).floor() * period;
            if at.0 > last_sample + 1e-9 {
                return Err(err(key("at"), format!("after the run's last sample ({last_sample} s)")));
            }
            let action: Action = toml::Value::Table(t.clone()).try_into().map_err(|e: toml::de::Error| {
                let d = de_error(&e);
                // An internally tagged event loses the path inside it (`fault.x`): found again
                // from the table and the message.
                let inner = if d.key.is_empty() || d.message.starts_with("unknown field") {
                    locate(&t, &d.message).unwrap_or(d.key)
                } else {
                    d.key
                };
                err(join_key(&format!("events[{k}]"), &inner), d.message)
            })?;
            validate_action(&action, &config).map_err(|(f, m)| err(key(f), m))?;
            let commissioning_end = raw.commissioning.end_s();
            // At the very end too: the commissioning's last act sets both.
            if matches!(action, Action::Setpoint { .. } | Action::Mode { .. }) && at.0 <= commissioning_end {
                return Err(err(
                    key("at"),
                    format!(
                        "setpoint and mode events must come after commissioning ({commissioning_end} s): the commissioning sets both itself"
                    ),
                ));
            }
            events.push(Event { at, action });
        }
        check_fault_overlaps(&events)?;
        events.sort_by(|a, b| a.at.0.total_cmp(&b.at.0));
        Ok(Self {
            name: raw.name,
            description: raw.description,
            duration_s: raw.duration.0,
            seed: raw.seed,
            initial: raw.initial,
            commissioning: raw.commissioning,
            noise: raw.noise,
            events,
            config,
        })
    }

    /// The same scenario with every random process drawn from `seed` instead (the simulator's
    /// noise, disturbances and faults, and the commissioning's excitation): to see how much a
    /// result owes to one draw.
    pub fn reseed(&mut self, seed: u64) {
        self.seed = seed;
        self.config.sim.seed = seed;
    }

    /// The disturbances in force at t = 0 (the noise processes).
    pub fn initial_disturbances(&self) -> Disturbances {
        Disturbances {
            throughput_walk_pct_per_sqrt_h: self.noise.throughput_walk_pct_per_sqrt_h,
            throughput_walk_tau_s: self.noise.throughput_walk_tau_s,
            surge_amplitude_pct: self.noise.surge_amplitude_pct,
            surge_period_s: self.noise.surge_period_s,
            ..Disturbances::default()
        }
    }
}

/// The key inside an event table that a deserialisation `message` is about: an unknown field
/// (at any depth; the table whose other keys the message expects), a table whose `kind = "…"`
/// the message names, a value the message quotes (`-5min`), or a key it quotes (`size_pct`).
/// `None` (the event itself) for a missing field, or when nothing or more than one key matches.
fn locate(t: &toml::Table, message: &str) -> Option<String> {
    fn leaves<'a>(prefix: &str, t: &'a toml::Table, out: &mut Vec<(String, &'a str, &'a toml::Value)>) {
        for (k, v) in t {
            let path = join_key(prefix, k);
            if let toml::Value::Table(sub) = v {
                leaves(&path, sub, out);
            }
            out.push((path, k.as_str(), v));
        }
    }
    let parent = |path: &str| path.rsplit_once('.').map_or(String::new(), |(p, _)| p.to_string());
    let mut all = Vec::new();
    leaves("", t, &mut all);
    // The text between each pair of backticks.
    let quoted: Vec<&str> = message.split('`').skip(1).step_by(2).collect();
    // Only an unambiguous match names a key: two keys holding the quoted value name neither.
    let only = |hits: Vec<&String>| if hits.len() == 1 { Some(hits[0].clone()) } else { None };
    if message.starts_with("missing field") {
        return None; // the message names the field; the event is the place
    }
    if let Some(name) = quoted.first().filter(|_| message.starts_with("unknown field")) {
        // The table whose other keys (the tag aside) are all among those the message expects.
        let fits = |path: &String| {
            let up = parent(path);
            all.iter()
                .filter(|(p, k, _)| parent(p) == up && p != path && *k != "kind")
                .all(|(_, k, _)| quoted.contains(k))
        };
        let named: Vec<&String> = all.iter().filter(|(_, k, _)| k == name).map(|(p, _, _)| p).collect();
        return only(named.iter().copied().filter(|p| fits(p)).collect()).or_else(|| only(named));
    }
    if let Some(kind) = message.strip_prefix("kind = \"").and_then(|r| r.split('"').next()) {
        let paths = all.iter().filter(|(_, k, v)| *k == "kind" && v.as_str() == Some(kind)).map(|(p, _, _)| p);
        return only(paths.collect()).map(|p| parent(&p));
    }
    // serde quotes a string it did not expect in double quotes (`invalid type: string "75"`).
    if let Some(text) = message.strip_prefix("invalid type: string \"").and_then(|r| r.split('"').next()) {
        let hits: Vec<&String> = all.iter().filter(|(_, _, v)| v.as_str() == Some(text)).map(|(p, _, _)| p).collect();
        if !hits.is_empty() {
            return only(hits);
        }
    }
    for token in &quoted {
        let hits = all
            .iter()
            .filter(|(_, _, v)| match v {
                toml::Value::String(s) => s == token,
                toml::Value::Table(_) => false,
                other => other.to_string() == *token,
            })
            .map(|(p, _, _)| p)
            .collect::<Vec<_>>();
        if !hits.is_empty() {
            return only(hits);
        }
        // Then a number quoted as Rust prints it (`-300` for TOML's `-300.0`, `NaN`).
        let by_value = all
            .iter()
            .filter(|(_, _, v)| match v {
                toml::Value::Integer(i) => token.parse::<f64>().is_ok_and(|x| x == *i as f64),
                toml::Value::Float(f) => token.parse::<f64>().is_ok_and(|x| x == *f || (x.is_nan() && f.is_nan())),
                _ => false,
            })
            .map(|(p, _, _)| p)
            .collect::<Vec<_>>();
        if !by_value.is_empty() {
            return only(by_value);
        }
    }
    // A key the message names (`size_pct` applies only to …).
    quoted.iter().find_map(|token| only(all.iter().filter(|(_, k, _)| k == token).map(|(p, _, _)| p).collect()))
}

/// Checks an event's values; the error names the key inside the event.
fn validate_action(a: &Action, cfg: &Config) -> Result<(), (&'static str, String)> {
    let probe = |d: Disturbances| d.validate().map_err(|e| (e.field, e.message));
    match *a {
        Action::ThroughputStep { pct } => {
            probe(Disturbances { throughput_pct: pct, ..Default::default() }).map_err(|(_, m)| ("pct", m))
        }
        Action::ThroughputRamp { pct, over } => {
            probe(Disturbances { throughput_pct: pct, ..Default::default() }).map_err(|(_, m)| ("pct", m))?;
            if !(over.0 >= 1.0) {
                return Err(("over", "must be at least 1 s".into()));
            }
            Ok(())
        }
        Action::ThroughputWalk { pct_per_sqrt_h, tau_s } => probe(Disturbances {
            throughput_walk_pct_per_sqrt_h: pct_per_sqrt_h,
            throughput_walk_tau_s: tau_s.unwrap_or(0.0),
            ..Default::default()
        })
        .map_err(|(f, m)| (if f == "throughput_walk_tau_s" { "tau_s" } else { "pct_per_sqrt_h" }, m)),
        Action::Surging { amplitude_pct, period_s } => {
            probe(Disturbances { surge_amplitude_pct: amplitude_pct, surge_period_s: period_s, ..Default::default() })
                .map_err(|(f, m)| (if f == "surge_period_s" { "period_s" } else { "amplitude_pct" }, m))
        }
        Action::StretchStep { md_pct, td_pct } => {
            probe(Disturbances { md_stretch_pct: md_pct, td_stretch_pct: td_pct, ..Default::default() })
                .map_err(|(f, m)| (if f == "md_stretch_pct" { "md_pct" } else { "td_pct" }, m))
        }
        Action::GaugeFault { fault, duration, .. } => {
            probe(Disturbances { thick_gauge: fault, ..Default::default() }).map_err(|(f, m)| {
                (if f.ends_with("probability") { "fault.probability" } else { "fault.size_pct" }, m)
            })?;
            match fault {
                GaugeFault::Spikes { probability, .. } if !(probability > 0.0) => {
                    return Err(("fault.probability", "must be > 0: spikes that never come are no fault".into()));
                }
                GaugeFault::None if duration.is_some() => {
                    return Err(("duration", "a `none` fault ends the gauge's fault now: it has no duration".into()));
                }
                _ => {}
            }
            check_duration(duration)
        }
        Action::DriveFault { fault, duration } => {
            probe(Disturbances { drive: fault, ..Default::default() }).map_err(|(f, m)| {
                (if f.ends_with("max_m_per_min") { "fault.max_m_per_min" } else { "fault.m_per_min_per_s" }, m)
            })?;
            // A limit the drive never reaches, or one the simulator would raise to its minimum
            // speed, is not the saturation the scenario claims to test.
            let sim = &cfg.sim;
            match fault {
                DriveFault::SpeedLimit { max_m_per_min }
                    if !(max_m_per_min > sim.speed_min_m_per_min && max_m_per_min < sim.speed_max_m_per_min) =>
                {
                    return Err((
                        "fault.max_m_per_min",
                        format!(
                            "must lie between the drum's own limits, sim.speed_min_m_per_min ({}) and sim.speed_max_m_per_min ({}), to limit anything",
                            sim.speed_min_m_per_min, sim.speed_max_m_per_min
                        ),
                    ));
                }
                // Every controller commands at most its `out_max`: a limit at or above the highest
                // would never be reached.
                DriveFault::SpeedLimit { max_m_per_min }
                    if max_m_per_min >= cfg.cascade.inner.out_max.max(cfg.single.lp.out_max) =>
                {
                    return Err((
                        "fault.max_m_per_min",
                        format!(
                            "must be below the highest speed a controller commands, cascade.inner.out_max ({}) / \
                             single.loop.out_max ({}), to limit anything",
                            cfg.cascade.inner.out_max, cfg.single.lp.out_max
                        ),
                    ));
                }
                DriveFault::None if duration.is_some() => {
                    return Err(("duration", "a `none` fault ends the drive's fault now: it has no duration".into()));
                }
                DriveFault::RateLimit { m_per_min_per_s } if m_per_min_per_s >= sim.drive_rate_m_per_min_per_s => {
                    return Err((
                        "fault.m_per_min_per_s",
                        format!(
                            "must be below the drive's own rate, sim.drive_rate_m_per_min_per_s ({}), to limit anything",
                            sim.drive_rate_m_per_min_per_s
                        ),
                    ));
                }
                _ => {}
            }
            check_duration(duration)
        }
        Action::Setpoint { lp, value, ramp_per_min } => {
            let c = match lp {
                LoopName::Outer => &cfg.cascade.outer,
                LoopName::Inner => &cfg.cascade.inner,
            };
            if !(c.sp_min..=c.sp_max).contains(&value) {
                return Err(("value", format!("must lie within [{}, {}]", c.sp_min, c.sp_max)));
            }
            if lp == LoopName::Outer {
                reachable_thin(value, cfg)?;
                let s = &cfg.single.lp;
                if !(s.sp_min..=s.sp_max).contains(&value) {
                    return Err(("value", format!("must lie within single.loop [{}, {}]", s.sp_min, s.sp_max)));
                }
            }
            if ramp_per_min.is_some_and(|r| !(r.is_finite() && r > 0.0)) {
                return Err(("ramp_per_min", "must be finite and > 0 (leave it out for a step)".into()));
            }
            Ok(())
        }
        Action::Mode { lp, mode } => {
            if lp == LoopName::Outer && mode == Mode::Cas {
                return Err(("mode", "the outer loop has no CAS mode".into()));
            }
            Ok(())
        }
    }
}

/// Faults on one target (a gauge, the drive) overlap only when the later one is the same fault
/// (it sets a new end) or `none` (it ends the first): the simulator holds one fault per target,
/// so a different one would end a timed fault early without a word. `events` in file order.
fn check_fault_overlaps(events: &[Event]) -> Result<(), ScenarioError> {
    #[derive(PartialEq)]
    enum Fault {
        Gauge(GaugeFault),
        Drive(DriveFault),
    }
    let fault_of = |a: &Action| match *a {
        Action::GaugeFault { gauge, fault, duration } => Some((gauge as usize, Fault::Gauge(fault), duration)),
        Action::DriveFault { fault, duration } => Some((2, Fault::Drive(fault), duration)),
        _ => None,
    };
    let mut order: Vec<usize> = (0..events.len()).collect();
    order.sort_by(|&a, &b| events[a].at.0.total_cmp(&events[b].at.0));
    // Per target: the timed fault running, its event and its end.
    let mut running: [Option<(usize, f64)>; 3] = [None, None, None];
    for k in order {
        let Some((slot, fault, duration)) = fault_of(&events[k].action) else { continue };
        let at = events[k].at.0;
        if let Some((j, until)) = running[slot]
            && at < until - 1e-9
            && fault != Fault::Gauge(GaugeFault::None)
            && fault != Fault::Drive(DriveFault::None)
            && fault_of(&events[j].action).is_some_and(|(_, f, _)| f != fault)
        {
            let what = ["thick gauge", "thin gauge", "drive"][slot];
            return Err(err(
                format!("events[{k}].at"),
                format!(
                    "the {what}'s fault of events[{j}] runs until {until} s: a different fault on the {what} before then \
                     would end it early (one fault per {what}); end it with a `none` fault first, or start this one after"
                ),
            ));
        }
        running[slot] = duration.map(|d| (k, at + d.0));
    }
    Ok(())
}

/// A thin-film setpoint the closed cascade can make: the thick sheet it needs at the nominal
/// stretch lies within the outer loop's output limits (the thick-sheet setpoints it can ask for).
fn reachable_thin(thin_um: f64, cfg: &Config) -> Result<(), (&'static str, String)> {
    let stretch = cfg.sim.md_ratio * cfg.sim.td_ratio;
    let thick = thin_um * stretch;
    let o = &cfg.cascade.outer;
    if (o.out_min..=o.out_max).contains(&thick) {
        return Ok(());
    }
    Err((
        "value",
        format!(
            "needs a thick sheet of {thick:.1} µm ({thin_um} µm × the stretch ratios {stretch:.2}), outside the outer \
             loop's output limits [{}, {}] (cascade.outer.out_min/out_max): the cascade could not make it",
            o.out_min, o.out_max
        ),
    ))
}

fn check_duration(d: Option<Seconds>) -> Result<(), (&'static str, String)> {
    match d {
        Some(s) if !(s.0 > 0.0) => Err(("duration", "must be > 0".into())),
        _ => Ok(()),
    }
}
