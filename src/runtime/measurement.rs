//! Measurement conditioning between the line and the controllers: which scans the loops may use.
//!
//! Every completed scan is judged once, when it arrives; the control tick then takes the verdict
//! of the newest scan since the previous tick, or [`Verdict::Stale`] when none came. A scan is
//! rejected when the gauge flags it (status, too few valid readings, no mean), when it is outside
//! the plausible range, when it repeats the previous scan bit for bit (a frozen gauge: real scans
//! always differ in their noise; judged on the scan's readings as well as its mean where the line
//! reports them, since a mean sent rounded, as over CAN to 0.1 µm, repeats by chance in one scan in
//! ten while 64 readings never do), or when it jumps from the last accepted value by more than
//! `jump_max_pct`. A jump that persists, `jump_confirm_scans` judged scans in a row that agree
//! with each other within `confirm_band_pct`, is a real change and accepted, so a genuine step (or
//! the line coming back after an outage) can never lock the loop out. (A scan rejected before its
//! level is judged, by the gauge's flags, too few readings, frozen or out of range, neither counts
//! towards the run nor breaks it: an edge scan off the sheet in the middle of a real step does
//! not restart its confirmation.) A rejected or stale scan reaches the
//! controllers as `None`: they hold their output and say so.

use crate::plant::{GaugeId, ScanStatus};
use serde::{Deserialize, Serialize};

/// Acceptance rules for one gauge's scans.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScanChecks {
    /// Lowest plausible scan mean (µm).
    pub range_min_um: f64,
    /// Highest plausible scan mean (µm).
    pub range_max_um: f64,
    /// Fewest valid readings, as a fraction of the readings in a scan.
    pub min_valid_fraction: f64,
    /// Largest accepted change from the last accepted scan (% of it).
    pub jump_max_pct: f64,
    /// Consecutive agreeing scans that confirm a jump as real (scans rejected for another
    /// reason in between are passed over).
    pub jump_confirm_scans: u32,
    /// How closely confirming scans must agree with each other (%).
    pub confirm_band_pct: f64,
}

impl ScanChecks {
    /// Default rules around a nominal thickness: plausible within 0.5…1.5× nominal, half the
    /// readings valid, jumps above 8 % confirmed by 3 scans agreeing within 2 %.
    pub fn around(nominal_um: f64) -> Self {
        Self {
            range_min_um: 0.5 * nominal_um,
            range_max_um: 1.5 * nominal_um,
            min_valid_fraction: 0.5,
            jump_max_pct: 8.0,
            jump_confirm_scans: 3,
            confirm_band_pct: 2.0,
        }
    }

    /// Checks the fields; the error names the bad one.
    pub fn validate(&self) -> Result<(), (&'static str, &'static str)> {
        if !(self.range_min_um >= 0.0 && self.range_max_um > self.range_min_um && self.range_max_um.is_finite()) {
            return Err(("range_max_um", "must be finite and above range_min_um ≥ 0"));
        }
        if !(0.0..=1.0).contains(&self.min_valid_fraction) {
            return Err(("min_valid_fraction", "must be within [0, 1]"));
        }
        if !(self.jump_max_pct > 0.0 && self.jump_max_pct.is_finite()) {
            return Err(("jump_max_pct", "must be finite and > 0"));
        }
        if self.jump_confirm_scans == 0 {
            return Err(("jump_confirm_scans", "must be ≥ 1"));
        }
        if !(self.confirm_band_pct > 0.0 && self.confirm_band_pct.is_finite()) {
            return Err(("confirm_band_pct", "must be finite and > 0"));
        }
        Ok(())
    }
}

/// Why a scan was not used.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Rejection {
    /// No scan since the last control tick.
    Stale,
    /// The gauge flagged the scan.
    Status(ScanStatus),
    /// Fewer valid readings than required.
    TooFewReadings,
    /// The scan carried no mean.
    NoMean,
    /// Outside the plausible range.
    OutOfRange,
    /// Identical to the previous scan: the gauge is frozen.
    Frozen,
    /// An unconfirmed jump from the last accepted value (a spike).
    Jump,
}

impl std::fmt::Display for Rejection {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Rejection::Stale => f.write_str("no scan since the last sample"),
            Rejection::Status(s) => write!(f, "gauge reports {s:?}"),
            Rejection::TooFewReadings => f.write_str("too few valid readings"),
            Rejection::NoMean => f.write_str("scan without a mean"),
            Rejection::OutOfRange => f.write_str("outside the plausible range"),
            Rejection::Frozen => f.write_str("identical to the previous scan (frozen gauge)"),
            Rejection::Jump => f.write_str("unconfirmed jump (spike)"),
        }
    }
}

/// The verdict on the newest scan.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Verdict {
    /// Use this value (µm).
    Good(f64),
    /// Do not use the scan.
    Rejected(Rejection),
}

impl Verdict {
    /// The value, when good.
    pub fn value(self) -> Option<f64> {
        match self {
            Verdict::Good(v) => Some(v),
            Verdict::Rejected(_) => None,
        }
    }
}

/// A change in a gauge's measurement quality, reported once per run of bad scans.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum QualityEvent {
    /// The gauge's scans stopped being usable.
    Rejected {
        /// Gauge.
        gauge: GaugeId,
        /// Why.
        reason: Rejection,
    },
    /// Usable again.
    Recovered {
        /// Gauge.
        gauge: GaugeId,
        /// Samples that were not usable.
        after_samples: u32,
    },
}

impl std::fmt::Display for QualityEvent {
    /// The event-log text (lower case): `thick gauge: scan not used (…)`.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let text = match self {
            QualityEvent::Rejected { gauge, reason } => format!("{gauge:?} gauge: scan not used ({reason})"),
            QualityEvent::Recovered { gauge, after_samples } => {
                format!("{gauge:?} gauge: good again after {after_samples} samples")
            }
        };
        f.write_str(&text.to_lowercase())
    }
}

/// One gauge's scans, judged.
#[derive(Debug, Clone)]
pub struct GaugeChannel {
    gauge: GaugeId,
    checks: ScanChecks,
    last_accepted: Option<f64>,
    last_raw: Option<f64>,
    /// Digest of the readings of the scan under way, and of the last scan judged as far as the
    /// frozen check (`None`: it had no readings reported).
    readings: Option<u64>,
    last_readings: Option<u64>,
    confirm: Option<(f64, u32)>,
    newest: Option<Verdict>,
    bad_run: u32,
    scans: u64,
    rejected: u64,
}

impl GaugeChannel {
    /// A channel with no history.
    pub fn new(gauge: GaugeId, checks: ScanChecks) -> Self {
        Self {
            gauge,
            checks,
            last_accepted: None,
            last_raw: None,
            readings: None,
            last_readings: None,
            confirm: None,
            newest: None,
            bad_run: 0,
            scans: 0,
            rejected: 0,
        }
    }

    /// Forgets the readings under way (they belong to another scan than the next one judged).
    pub fn restart_readings(&mut self) {
        self.readings = None;
    }

    /// One reading of the scan under way (folded into a digest: only whether a whole scan's
    /// readings repeat is kept).
    pub fn on_reading(&mut self, lane: u16, thickness_um: f64, valid: bool) {
        // FNV-1a over the reading's lane, value and flag, in the order they come.
        let mut h = self.readings.unwrap_or(0xcbf2_9ce4_8422_2325);
        for x in [u64::from(lane), thickness_um.to_bits(), u64::from(valid)] {
            h = (h ^ x).wrapping_mul(0x0000_0100_0000_01b3);
        }
        self.readings = Some(h);
    }

    /// Judges a completed scan (`readings`: the number of readings a full scan takes).
    pub fn on_scan(&mut self, mean_um: Option<f64>, valid: u16, readings: u16, status: ScanStatus) {
        self.scans += 1;
        let digest = self.readings.take();
        let v = self.judge(mean_um, valid, readings, status, digest);
        if let Verdict::Good(x) = v {
            self.last_accepted = Some(x);
        } else {
            self.rejected += 1;
        }
        self.newest = Some(v);
    }

    fn judge(
        &mut self,
        mean_um: Option<f64>,
        valid: u16,
        readings: u16,
        status: ScanStatus,
        digest: Option<u64>,
    ) -> Verdict {
        let c = self.checks;
        if status != ScanStatus::Ok {
            return Verdict::Rejected(Rejection::Status(status));
        }
        if f64::from(valid) < c.min_valid_fraction * f64::from(readings) {
            return Verdict::Rejected(Rejection::TooFewReadings);
        }
        let Some(m) = mean_um.filter(|m| m.is_finite()) else {
            return Verdict::Rejected(Rejection::NoMean);
        };
        // Against the last scan judged this far (its mean and its readings), not one the gauge
        // flagged in between (a fault scan carries no readings).
        let same_readings = match (digest, self.last_readings) {
            (Some(a), Some(b)) => a == b,
            // Without readings on both, the mean alone decides.
            _ => true,
        };
        let frozen = same_readings && self.last_raw.is_some_and(|p| p.to_bits() == m.to_bits());
        self.last_raw = Some(m);
        self.last_readings = digest;
        if frozen {
            return Verdict::Rejected(Rejection::Frozen);
        }
        if !(c.range_min_um..=c.range_max_um).contains(&m) {
            return Verdict::Rejected(Rejection::OutOfRange);
        }
        let Some(last) = self.last_accepted else {
            return Verdict::Good(m);
        };
        if (m - last).abs() <= c.jump_max_pct / 100.0 * last.abs() {
            self.confirm = None;
            return Verdict::Good(m);
        }
        // A jump: accept it once enough consecutive scans agree on the new level.
        let agree = |a: f64, b: f64| (a - b).abs() <= c.confirm_band_pct / 100.0 * b.abs();
        self.confirm = match self.confirm {
            Some((level, n)) if agree(m, level) => Some((level, n + 1)),
            _ => Some((m, 1)),
        };
        match self.confirm {
            Some((_, n)) if n >= c.jump_confirm_scans => {
                self.confirm = None;
                Verdict::Good(m)
            }
            _ => Verdict::Rejected(Rejection::Jump),
        }
    }

    /// The verdict for this control sample: the newest scan since the last call, or stale.
    /// Pushes a [`QualityEvent`] when the quality changes.
    pub fn take(&mut self, events: &mut Vec<QualityEvent>) -> Verdict {
        let v = self.newest.take().unwrap_or(Verdict::Rejected(Rejection::Stale));
        match v {
            Verdict::Good(_) => {
                if self.bad_run > 0 {
                    events.push(QualityEvent::Recovered { gauge: self.gauge, after_samples: self.bad_run });
                }
                self.bad_run = 0;
            }
            Verdict::Rejected(reason) => {
                if self.bad_run == 0 {
                    events.push(QualityEvent::Rejected { gauge: self.gauge, reason });
                }
                self.bad_run = self.bad_run.saturating_add(1);
            }
        }
        v
    }

    /// Scans received and rejected since start.
    pub fn counts(&self) -> (u64, u64) {
        (self.scans, self.rejected)
    }

    /// The last accepted value.
    pub fn last_accepted(&self) -> Option<f64> {
        self.last_accepted
    }
}
