//! Disturbances and faults of the simulated line: what a scenario (or, later, an engineer over the
//! API) can inject. [`Disturbances`] is the complete current setting; the simulator evolves the
//! ramp and the random walk and draws the spikes from its own seeded generators; surging is a
//! sine whose phase starts at 0 when surging comes on (no step at its onset).

use serde::{Deserialize, Serialize};

/// A gauge fault mode. Written `{ kind = "spikes", probability = 0.1, size_pct = 10.0 }`; a key
/// that does not belong to the kind is refused. A fault acts on whole scans: set or cleared
/// while a scan is under way, it takes effect from the gauge's next scan.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", try_from = "RawGaugeFault")]
pub enum GaugeFault {
    /// Healthy.
    #[default]
    None,
    /// The gauge stops reporting: no lane readings, no scans.
    Dropout,
    /// The gauge repeats its last scan, reading for reading.
    Frozen,
    /// Each scan is, with `probability`, offset by ±`size_pct` (a glitch on the whole scan).
    Spikes {
        /// Chance per scan, 0 … 1.
        probability: f64,
        /// Size of a spike (% of the reading).
        size_pct: f64,
    },
    /// The head is off the sheet: readings invalid, scans flagged `off_sheet` with no mean.
    OffSheet,
}

/// A cast-drum drive fault mode, written like [`GaugeFault`].
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", try_from = "RawDriveFault")]
pub enum DriveFault {
    /// Healthy.
    #[default]
    None,
    /// Tripped: not ready, ignores setpoints and holds its speed (mid-ramp too) until the fault
    /// clears; then it ramps from there to the setpoint.
    Trip,
    /// The drive's ramp is slowed to `m_per_min_per_s` (rate-limit saturation).
    RateLimit {
        /// Ramp rate while the fault lasts.
        m_per_min_per_s: f64,
    },
    /// The drive accepts no setpoint above `max_m_per_min` (speed-limit saturation); one below
    /// the drum's minimum speed holds it at that minimum.
    SpeedLimit {
        /// Highest accepted setpoint.
        max_m_per_min: f64,
    },
}

// serde ignores unknown keys next to the tag of a unit variant even with `deny_unknown_fields`,
// so the fault tables are read as flat records and checked key by key.
#[derive(Deserialize)]
#[serde(rename_all = "snake_case")]
enum GaugeFaultKind {
    None,
    Dropout,
    Frozen,
    Spikes,
    OffSheet,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawGaugeFault {
    kind: GaugeFaultKind,
    probability: Option<f64>,
    size_pct: Option<f64>,
}

impl TryFrom<RawGaugeFault> for GaugeFault {
    type Error = String;
    fn try_from(r: RawGaugeFault) -> Result<Self, String> {
        let simple = |f: GaugeFault| match (r.probability, r.size_pct) {
            (None, None) => Ok(f),
            (Some(_), _) => Err("`probability` applies only to kind = \"spikes\"".to_string()),
            (_, Some(_)) => Err("`size_pct` applies only to kind = \"spikes\"".to_string()),
        };
        match r.kind {
            GaugeFaultKind::None => simple(GaugeFault::None),
            GaugeFaultKind::Dropout => simple(GaugeFault::Dropout),
            GaugeFaultKind::Frozen => simple(GaugeFault::Frozen),
            GaugeFaultKind::OffSheet => simple(GaugeFault::OffSheet),
            GaugeFaultKind::Spikes => match (r.probability, r.size_pct) {
                (Some(probability), Some(size_pct)) => Ok(GaugeFault::Spikes { probability, size_pct }),
                (None, _) => Err("kind = \"spikes\" needs `probability`".into()),
                (_, None) => Err("kind = \"spikes\" needs `size_pct`".into()),
            },
        }
    }
}

#[derive(Deserialize)]
#[serde(rename_all = "snake_case")]
enum DriveFaultKind {
    None,
    Trip,
    RateLimit,
    SpeedLimit,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawDriveFault {
    kind: DriveFaultKind,
    m_per_min_per_s: Option<f64>,
    max_m_per_min: Option<f64>,
}

impl TryFrom<RawDriveFault> for DriveFault {
    type Error = String;
    fn try_from(r: RawDriveFault) -> Result<Self, String> {
        let only = |want: Option<&str>| {
            for (key, v) in [("m_per_min_per_s", r.m_per_min_per_s), ("max_m_per_min", r.max_m_per_min)] {
                if v.is_some() && Some(key) != want {
                    return Err(format!("`{key}` does not apply to this kind of drive fault"));
                }
            }
            Ok(())
        };
        match r.kind {
            DriveFaultKind::None => only(None).map(|_| DriveFault::None),
            DriveFaultKind::Trip => only(None).map(|_| DriveFault::Trip),
            DriveFaultKind::RateLimit => {
                only(Some("m_per_min_per_s"))?;
                let m_per_min_per_s = r.m_per_min_per_s.ok_or("kind = \"rate_limit\" needs `m_per_min_per_s`")?;
                Ok(DriveFault::RateLimit { m_per_min_per_s })
            }
            DriveFaultKind::SpeedLimit => {
                only(Some("max_m_per_min"))?;
                let max_m_per_min = r.max_m_per_min.ok_or("kind = \"speed_limit\" needs `max_m_per_min`")?;
                Ok(DriveFault::SpeedLimit { max_m_per_min })
            }
        }
    }
}

/// Drive fault code reported on [`crate::plant::LineEvent::Drive`] while tripped.
pub const DRIVE_TRIP_CODE: u8 = 1;

/// Every disturbance and fault now in force. `Default` is none.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Disturbances {
    /// Throughput offset target (% of the configured throughput).
    pub throughput_pct: f64,
    /// Rate at which the offset moves to its target (% per minute); 0 = a step.
    pub throughput_ramp_pct_per_min: f64,
    /// Throughput random walk's diffusion (%/√h): with `throughput_walk_tau_s` 0 the standard
    /// deviation of its change over one hour; with τ > 0 it reverts, and its stationary spread
    /// is σ·√(τ / 7200 s) (2 %/√h at τ = 1200 s: 0.82 %, an hour's change 1.13 %).
    pub throughput_walk_pct_per_sqrt_h: f64,
    /// Mean-reversion time of the walk (s), an Ornstein–Uhlenbeck process; 0 = pure random walk.
    pub throughput_walk_tau_s: f64,
    /// Periodic extruder surging: amplitude (% of throughput).
    pub surge_amplitude_pct: f64,
    /// Surging period (s): 1 … 3600 s; 0 only while surging is off (a period not given).
    pub surge_period_s: f64,
    /// MD stretch-ratio offset (%).
    pub md_stretch_pct: f64,
    /// TD stretch-ratio offset (%).
    pub td_stretch_pct: f64,
    /// Gauge 1 (thick sheet) fault.
    pub thick_gauge: GaugeFault,
    /// Gauge 2 (thin film) fault.
    pub thin_gauge: GaugeFault,
    /// Cast-drum drive fault.
    pub drive: DriveFault,
}

/// An invalid disturbance setting, named by its key.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field}: {message}")]
pub struct DisturbanceError {
    /// The key, e.g. `thick_gauge.probability`.
    pub field: &'static str,
    /// What is wrong.
    pub message: String,
}

impl Disturbances {
    /// Checks every value is physically possible.
    pub fn validate(&self) -> Result<(), DisturbanceError> {
        let err = |field: &'static str, message: &str| Err(DisturbanceError { field, message: message.into() });
        for (f, v, lo, hi) in [
            ("throughput_pct", self.throughput_pct, -50.0, 50.0),
            ("md_stretch_pct", self.md_stretch_pct, -20.0, 20.0),
            ("td_stretch_pct", self.td_stretch_pct, -20.0, 20.0),
            ("surge_amplitude_pct", self.surge_amplitude_pct, 0.0, 20.0),
            ("throughput_walk_pct_per_sqrt_h", self.throughput_walk_pct_per_sqrt_h, 0.0, 20.0),
            ("throughput_ramp_pct_per_min", self.throughput_ramp_pct_per_min, 0.0, 100.0),
            ("throughput_walk_tau_s", self.throughput_walk_tau_s, 0.0, 1e7),
        ] {
            if !(lo..=hi).contains(&v) {
                return Err(DisturbanceError { field: f, message: format!("must be within [{lo}, {hi}]") });
            }
        }
        // At most an hour: extruder surging is seconds to minutes, and a change of it waits for
        // the next zero crossing (at most half a period).
        let period_ok = (1.0..=3600.0).contains(&self.surge_period_s);
        if self.surge_amplitude_pct > 0.0 && !period_ok {
            return err("surge_period_s", "must be within [1, 3600] s when surging is on");
        }
        if !period_ok && self.surge_period_s != 0.0 {
            return err("surge_period_s", "must be within [1, 3600] s (or 0 while surging is off)");
        }
        for (prefix, g) in [("thick_gauge", self.thick_gauge), ("thin_gauge", self.thin_gauge)] {
            if let GaugeFault::Spikes { probability, size_pct } = g {
                if !(0.0..=1.0).contains(&probability) {
                    let field =
                        if prefix == "thick_gauge" { "thick_gauge.probability" } else { "thin_gauge.probability" };
                    return err(field, "must be within [0, 1]");
                }
                if !(size_pct > 0.0 && size_pct <= 100.0) {
                    let field = if prefix == "thick_gauge" { "thick_gauge.size_pct" } else { "thin_gauge.size_pct" };
                    return err(field, "must be within (0, 100]");
                }
            }
        }
        match self.drive {
            DriveFault::RateLimit { m_per_min_per_s } if !(m_per_min_per_s > 0.0 && m_per_min_per_s.is_finite()) => {
                err("drive.m_per_min_per_s", "must be finite and > 0")
            }
            DriveFault::SpeedLimit { max_m_per_min } if !(max_m_per_min > 0.0 && max_m_per_min.is_finite()) => {
                err("drive.max_m_per_min", "must be finite and > 0")
            }
            _ => Ok(()),
        }
    }
}
