//! Physically grounded film-line simulator.
//!
//! * **Mass balance at the drum.** Melt throughput `Q` (kg/h) cast into a sheet of width `W` (m)
//!   and density `ρ` (kg/m³) at drum speed `v` (m/min) gives `h1 = Q / (ρ · W · v)`.
//! * **Drive.** A ramp generator moves the followed setpoint toward the commanded one at the rate
//!   limit (this is the setpoint the drive reports as applied); the speed follows it with a
//!   first-order lag, within the speed limits.
//! * **Plug flow.** Every slice of sheet keeps the thickness it was cast with. Up to the MD
//!   stretcher at `stretch_m` it moves at the drum speed, after it at drum speed × `r_MD`. With
//!   `L(t) = ∫ v dt` and `L_md(t) = ∫ v·r_MD dt`, the sheet under gauge 1 (at `gauge1_m` < `stretch_m`)
//!   was cast when `L(t_c) = L(t) − gauge1_m`; the film under gauge 2 passed the stretcher when
//!   `L_md(t_s) = L_md(t) − (gauge2_m − stretch_m)` and was cast when `L(t_c) = L(t_s) − stretch_m`.
//!   Delays therefore follow the speed, and mass is conserved across speed changes.
//! * **Stretching.** `h2 = h1 / (r_MD · r_TD)`, both ratios taken when the slice passes the stretcher.
//! * **Scanning gauges.** The head crosses the web and comes back in one scan period, one lane
//!   reading per simulation step in zig-zag order (`0 … L−1, L−1 … 0`); a cross-direction profile
//!   (edge beads and the die lip's "smile") and white gauge noise are superimposed; the scan mean
//!   is the machine-direction value.
//!
//! * **Disturbances and faults** ([`Disturbances`]): throughput steps, ramps, random walk and
//!   surging; MD/TD stretch-ratio offsets; gauge dropout, frozen value, spikes and off-sheet;
//!   drive trip, rate-limit and speed-limit saturation.
//!
//! The simulation step is `scan_period_s / (2 · lanes)`. Randomness comes from a seeded SplitMix64
//! generator in this file, so runs are bit-for-bit reproducible across crate upgrades.

use super::disturbance::{DRIVE_TRIP_CODE, DisturbanceError, Disturbances, DriveFault, GaugeFault};
use super::{GaugeId, LineCommand, LineEvent, ScanStatus};
use crate::rng::Rng;
use serde::{Deserialize, Serialize};

/// Simulator parameters (units in the names). `Default` is a nominal BOPET line: 3 t/h,
/// 85 µm thin film at 30 m/min with r_MD = 3.4 and r_TD = 3.6.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimConfig {
    /// Melt throughput (kg/h).
    pub throughput_kg_per_h: f64,
    /// Polymer density (kg/m³), PET ≈ 1380.
    pub density_kg_per_m3: f64,
    /// Cast sheet width (m).
    pub cast_width_m: f64,
    /// Initial drum speed (m/min).
    pub speed_initial_m_per_min: f64,
    /// Drum speed limits (m/min).
    pub speed_min_m_per_min: f64,
    /// Drum speed limits (m/min).
    pub speed_max_m_per_min: f64,
    /// Drive first-order lag (s).
    pub drive_lag_s: f64,
    /// Drive rate limit (m/min per s).
    pub drive_rate_m_per_min_per_s: f64,
    /// Distance drum → gauge 1 (m).
    pub gauge1_m: f64,
    /// Distance drum → MD stretcher (m), beyond gauge 1.
    pub stretch_m: f64,
    /// Distance drum → gauge 2 (m).
    pub gauge2_m: f64,
    /// MD stretch ratio.
    pub md_ratio: f64,
    /// TD stretch ratio.
    pub td_ratio: f64,
    /// Scan period, across and back (s).
    pub scan_period_s: f64,
    /// Lanes across the web (≥ 32).
    pub lanes: u16,
    /// Edge-bead height (% of thickness) at the web's very edge, before the profile is scaled
    /// to mean 1: the bead decays e-fold every 1.5 lanes inwards, so the outermost lane (half a
    /// lane in) reads about 0.72 of it, and its width is in lanes, not metres.
    pub cd_edge_bead_pct: f64,
    /// Die-lip "smile": centre-to-edge bow (% of thickness).
    pub cd_smile_pct: f64,
    /// Gauge 1 noise, standard deviation per reading (µm).
    pub noise_thick_um: f64,
    /// Gauge 2 noise, standard deviation per reading (µm).
    pub noise_thin_um: f64,
    /// Random seed.
    pub seed: u64,
}

impl Default for SimConfig {
    fn default() -> Self {
        let (q, rho, v, thin, md, td) = (3000.0, 1380.0, 30.0, 85.0, 3.4, 3.6);
        // Width so that h2 = 85 µm at the nominal speed: W = Q / (ρ · v · h1).
        let h1_m = thin * md * td * 1e-6;
        let width = (q / 60.0) / (rho * v * h1_m);
        Self {
            throughput_kg_per_h: q,
            density_kg_per_m3: rho,
            cast_width_m: width,
            speed_initial_m_per_min: v,
            speed_min_m_per_min: 10.0,
            speed_max_m_per_min: 60.0,
            drive_lag_s: 2.0,
            drive_rate_m_per_min_per_s: 1.0,
            gauge1_m: 15.0,
            stretch_m: 25.0,
            gauge2_m: 165.0,
            md_ratio: md,
            td_ratio: td,
            scan_period_s: 15.0,
            lanes: 32,
            cd_edge_bead_pct: 4.0,
            cd_smile_pct: 1.0,
            noise_thick_um: 2.0,
            noise_thin_um: 0.2,
            seed: 1,
        }
    }
}

/// An invalid simulator parameter, named.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field}: {message}")]
pub struct SimConfigError {
    /// The parameter.
    pub field: &'static str,
    /// What is wrong.
    pub message: String,
}

impl SimConfig {
    /// Checks every field.
    pub fn validate(&self) -> Result<(), SimConfigError> {
        let err = |field: &'static str, message: &str| Err(SimConfigError { field, message: message.to_string() });
        let pos = [
            ("throughput_kg_per_h", self.throughput_kg_per_h),
            ("density_kg_per_m3", self.density_kg_per_m3),
            ("cast_width_m", self.cast_width_m),
            ("speed_min_m_per_min", self.speed_min_m_per_min),
            ("drive_rate_m_per_min_per_s", self.drive_rate_m_per_min_per_s),
            ("gauge1_m", self.gauge1_m),
            ("md_ratio", self.md_ratio),
            ("td_ratio", self.td_ratio),
            ("scan_period_s", self.scan_period_s),
        ];
        for (f, v) in pos {
            if !(v > 0.0) || !v.is_finite() {
                return err(f, "must be finite and > 0");
            }
        }
        for (f, v) in [
            ("drive_lag_s", self.drive_lag_s),
            ("cd_edge_bead_pct", self.cd_edge_bead_pct),
            ("cd_smile_pct", self.cd_smile_pct),
            ("noise_thick_um", self.noise_thick_um),
            ("noise_thin_um", self.noise_thin_um),
        ] {
            if !(v >= 0.0) || !v.is_finite() {
                return err(f, "must be finite and ≥ 0");
            }
        }
        for (f, v) in [("md_ratio", self.md_ratio), ("td_ratio", self.td_ratio)] {
            if !(v >= 1.0) {
                return err(f, "must be ≥ 1: a stretcher stretches the sheet");
            }
        }
        if !(self.speed_max_m_per_min > self.speed_min_m_per_min) || !self.speed_max_m_per_min.is_finite() {
            return err("speed_max_m_per_min", "must be finite and above speed_min_m_per_min");
        }
        if !(self.speed_min_m_per_min..=self.speed_max_m_per_min).contains(&self.speed_initial_m_per_min) {
            return err("speed_initial_m_per_min", "must lie within the speed limits");
        }
        if !(self.stretch_m > self.gauge1_m) || !self.stretch_m.is_finite() {
            return err("stretch_m", "the MD stretcher must lie beyond gauge 1");
        }
        if !(self.gauge2_m > self.stretch_m) || !self.gauge2_m.is_finite() {
            return err("gauge2_m", "gauge 2 must lie beyond the MD stretcher");
        }
        if self.lanes < 32 || self.lanes > crate::plant::can_line::MAX_LANES {
            return err("lanes", &format!("must be in 32..={}", crate::plant::can_line::MAX_LANES));
        }
        if !(1.0..=600.0).contains(&self.scan_period_s) {
            return err("scan_period_s", "must be within [1, 600] s");
        }
        if self.history_steps() > MAX_HISTORY_STEPS {
            return err(
                "speed_min_m_per_min",
                "too low for these distances and this scan rate: the transport history to gauge 2 (stretch_m, then \
                 gauge2_m, at this speed, one step per lane reading: scan_period_s / (2 · lanes), the head going across and back) would exceed 4 \
                 million steps; raise it, or shorten gauge2_m / stretch_m",
            );
        }
        Ok(())
    }

    /// Steps of history the plug-flow lookup needs: the longest transport to gauge 2 (at the
    /// lowest speed, with half the MD ratio as margin for stretch disturbances) plus slack.
    fn history_steps(&self) -> usize {
        let v_min = self.speed_min_m_per_min / 60.0;
        let worst_s = self.stretch_m / v_min + (self.gauge2_m - self.stretch_m) / (v_min * self.md_ratio * 0.5);
        let steps = (worst_s / self.step_s()).ceil();
        if steps.is_finite() && steps < 1e12 { steps as usize + 16 } else { usize::MAX }
    }

    /// Simulation step (s): one lane reading.
    pub fn step_s(&self) -> f64 {
        self.scan_period_s / (2.0 * f64::from(self.lanes))
    }

    /// Thick-sheet thickness cast at drum speed `v` (µm): `Q / (ρ W v)`.
    pub fn cast_thickness_um(&self, throughput_kg_per_h: f64, speed_m_per_min: f64) -> f64 {
        (throughput_kg_per_h / 60.0) / (self.density_kg_per_m3 * self.cast_width_m * speed_m_per_min) * 1e6
    }

    /// Cross-direction profile factor of `lane` (mean over all lanes exactly 1).
    fn cd_profile(&self) -> Vec<f64> {
        let n = usize::from(self.lanes);
        let raw: Vec<f64> = (0..n)
            .map(|i| {
                let x = 2.0 * (i as f64 + 0.5) / n as f64 - 1.0; // −1 … 1 across the web
                let smile = self.cd_smile_pct / 100.0 * (x * x);
                let bead = self.cd_edge_bead_pct / 100.0 * (-(1.0 - x.abs()) * n as f64 / 3.0).exp();
                1.0 + smile + bead
            })
            .collect();
        let mean = raw.iter().sum::<f64>() / n as f64;
        raw.into_iter().map(|v| v / mean).collect()
    }
}

/// Largest throughput offset a step, ramp or walk can reach (%), as `Disturbances::validate` allows.
const MAX_OFFSET_PCT: f64 = 50.0;

/// Bound on the transport history (steps): 4 M records of 32 bytes.
const MAX_HISTORY_STEPS: usize = 4_000_000;

/// One simulation step of history: cumulative lengths and what was cast / stretched then.
#[derive(Debug, Clone, Copy, Default)]
struct Record {
    /// `L(t) = ∫ v dt` (m).
    len_m: f64,
    /// `L_md(t) = ∫ v · r_MD dt` (m).
    len_md_m: f64,
    /// Thickness cast at t (µm).
    cast_um: f64,
    /// `r_MD · r_TD` at t.
    stretch: f64,
}

#[derive(Debug, Clone)]
struct Gauge {
    id: GaugeId,
    scan_id: u8,
    /// Reading index within the scan, 0 … 2·lanes−1.
    pos: usize,
    sum: f64,
    valid: u16,
    noise_um: f64,
    /// Multiplier of this scan's readings (a spike scan ≠ 1).
    spike: f64,
    /// The fault of the scan in progress, taken at its first reading: a fault set or cleared
    /// mid-scan acts from the next scan, so no scan mixes live and replayed (or unsent) readings.
    fault: GaugeFault,
    /// The last complete scan's readings and mean, replayed by a frozen gauge.
    last: Vec<f64>,
    last_mean: Option<f64>,
    /// Readings of the scan in progress.
    current: Vec<f64>,
}

impl Gauge {
    fn new(id: GaugeId, lanes: u16, noise_um: f64) -> Self {
        let n = 2 * usize::from(lanes);
        Self {
            id,
            scan_id: 0,
            pos: 0,
            sum: 0.0,
            valid: 0,
            noise_um,
            spike: 1.0,
            fault: GaugeFault::None,
            last: vec![0.0; n],
            last_mean: None,
            current: vec![0.0; n],
        }
    }
}

/// State of the drive.
#[derive(Debug, Clone, Copy)]
struct Drive {
    /// Setpoint commanded (after the speed limits).
    setpoint: f64,
    /// Ramp generator output: the setpoint the drive follows now (reported as applied).
    ramp: f64,
    /// Actual speed.
    speed: f64,
    enabled: bool,
}

/// The simulated line.
#[derive(Debug, Clone)]
pub struct SimLine {
    cfg: SimConfig,
    /// Gauge noise.
    rng: Rng,
    /// Disturbance processes (walk) and faults (spikes): separate streams, so switching a fault
    /// on does not change the noise sequence.
    process_rng: Rng,
    fault_rng: Rng,
    profile: Vec<f64>,
    step: u64,
    drive: Drive,
    dist: Disturbances,
    /// Throughput offset now (%), moving to `dist.throughput_pct`.
    throughput_now_pct: f64,
    /// Random-walk state (%).
    walk_pct: f64,
    /// Surging's phase (rad): from 0 when surging comes on, so it starts without a step, and
    /// carried through a change of period.
    surge_phase: f64,
    /// Surging's amplitude (%) and period (s) in force: a new amplitude (off too) takes over at
    /// the surge's next zero crossing, so neither a change nor switching it off is a step.
    surge: (f64, f64),
    hist: Vec<Record>,
    head: usize,
    count: usize,
    g1: Gauge,
    g2: Gauge,
}

impl SimLine {
    /// A line at steady state at the initial speed.
    pub fn new(cfg: SimConfig) -> Result<Self, SimConfigError> {
        cfg.validate()?;
        let step = cfg.step_s();
        let cap = cfg.history_steps();
        let v = cfg.speed_initial_m_per_min;
        let h1 = cfg.cast_thickness_um(cfg.throughput_kg_per_h, v);
        let stretch = cfg.md_ratio * cfg.td_ratio;
        // Steady-state history: constant speed back to the start of the buffer.
        let mut hist = vec![Record::default(); cap];
        for (k, r) in hist.iter_mut().enumerate() {
            let back = (cap - 1 - k) as f64 * step;
            *r =
                Record { len_m: -(v / 60.0) * back, len_md_m: -(v / 60.0) * cfg.md_ratio * back, cast_um: h1, stretch };
        }
        let profile = cfg.cd_profile();
        Ok(Self {
            rng: Rng::new(cfg.seed),
            process_rng: Rng::new(cfg.seed ^ 0x5EED_5EED_0000_0002),
            fault_rng: Rng::new(cfg.seed ^ 0xFA17_0000_0000_0001),
            profile,
            step: 0,
            drive: Drive { setpoint: v, ramp: v, speed: v, enabled: true },
            dist: Disturbances::default(),
            throughput_now_pct: 0.0,
            walk_pct: 0.0,
            surge_phase: 0.0,
            surge: (0.0, 0.0),
            head: cap - 1,
            count: cap,
            hist,
            g1: Gauge::new(GaugeId::Thick, cfg.lanes, cfg.noise_thick_um),
            g2: Gauge::new(GaugeId::Thin, cfg.lanes, cfg.noise_thin_um),
            cfg,
        })
    }

    /// Parameters.
    pub fn config(&self) -> &SimConfig {
        &self.cfg
    }
    /// Simulated time (s).
    pub fn time_s(&self) -> f64 {
        self.step as f64 * self.cfg.step_s()
    }
    /// Simulation steps taken.
    pub fn steps(&self) -> u64 {
        self.step
    }
    /// Actual drum speed (m/min).
    pub fn speed(&self) -> f64 {
        self.drive.speed
    }
    /// Setpoint the drive follows now (m/min): the commanded one after its speed limits and ramp.
    pub fn applied_setpoint(&self) -> f64 {
        self.drive.ramp
    }
    /// Disturbances and faults in force.
    pub fn disturbances(&self) -> &Disturbances {
        &self.dist
    }
    /// Throughput offset now (% of the configured throughput): step/ramp part only.
    pub fn throughput_offset_pct(&self) -> f64 {
        self.throughput_now_pct
    }

    /// Throughput now (kg/h), all disturbances included.
    pub fn throughput_kg_per_h(&self) -> f64 {
        self.cfg.throughput_kg_per_h * self.throughput_factor()
    }

    /// Replaces the disturbance setting (validated; on error nothing changes). Processes keep
    /// their state: a ramp continues from where the throughput is now.
    pub fn set_disturbances(&mut self, mut d: Disturbances) -> Result<(), DisturbanceError> {
        d.validate()?;
        if d.throughput_walk_pct_per_sqrt_h == 0.0 && self.walk_pct != 0.0 {
            // The walk switched off: the throughput stays where the walk left it, as a real one
            // would (within the offset range a step may set), and a ramp in progress goes on
            // from there. A throughput target set by the same change is its own: a step is
            // absolute (scenario events at one instant apply in file order, each its own change).
            let w = self.walk_pct;
            self.throughput_now_pct = (self.throughput_now_pct + w).clamp(-MAX_OFFSET_PCT, MAX_OFFSET_PCT);
            if d.throughput_pct == self.dist.throughput_pct {
                d.throughput_pct = (d.throughput_pct + w).clamp(-MAX_OFFSET_PCT, MAX_OFFSET_PCT);
            }
            self.walk_pct = 0.0;
        }
        self.dist = d;
        Ok(())
    }

    /// Applies a command. A non-finite speed is ignored; a tripped drive stores the setpoint but
    /// follows it only once the trip clears.
    pub fn command(&mut self, cmd: LineCommand) {
        match cmd {
            LineCommand::Speed { m_per_min } if m_per_min.is_finite() => {
                self.drive.setpoint = m_per_min.clamp(self.cfg.speed_min_m_per_min, self.cfg.speed_max_m_per_min);
            }
            LineCommand::Speed { .. } => {}
            LineCommand::Enable { on } => self.drive.enabled = on,
        }
    }

    /// An operator's drive reset (an `Enable` edge): a trip clears, as a real drive's does once
    /// its cause is gone, and the drive is enabled; it then ramps from where it held.
    pub fn reset_drive(&mut self) {
        if self.dist.drive == DriveFault::Trip {
            self.dist.drive = DriveFault::None;
        }
        self.drive.enabled = true;
    }

    /// Follows a drive that runs elsewhere: the drum is at `m_per_min` now (as a gauge node
    /// that hears `DriveStatus` on the bus sees it). A non-finite speed is ignored.
    pub fn follow_speed(&mut self, m_per_min: f64) {
        if m_per_min.is_finite() {
            let v = m_per_min.clamp(self.cfg.speed_min_m_per_min, self.cfg.speed_max_m_per_min);
            self.drive = Drive { setpoint: v, ramp: v, speed: v, enabled: true };
        }
    }

    fn throughput_factor(&self) -> f64 {
        let surge = self.surge.0 * self.surge_phase.sin();
        // Never below 5 % of nominal, however far a pure random walk wanders.
        (1.0 + (self.throughput_now_pct + self.walk_pct + surge) / 100.0).max(0.05)
    }

    fn rec(&self, back: usize) -> &Record {
        let cap = self.hist.len();
        &self.hist[(self.head + cap - back) % cap]
    }

    /// Steps back (0 = now) until `f(record) ≤ target`, by binary search over the monotone
    /// history, and interpolates the cast thickness / stretch between the bracketing records.
    fn lookup(&self, key: impl Fn(&Record) -> f64, target: f64) -> (f64, f64, f64) {
        let n = self.count.min(self.hist.len());
        let (mut lo, mut hi) = (0usize, n - 1); // key(rec(lo)) ≥ target ≥ key(rec(hi))
        if key(self.rec(hi)) > target {
            let r = self.rec(hi);
            return (r.cast_um, r.stretch, r.len_m);
        }
        while hi - lo > 1 {
            let mid = (lo + hi) / 2;
            if key(self.rec(mid)) > target {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        let (a, b) = (self.rec(lo), self.rec(hi));
        let (ka, kb) = (key(a), key(b));
        let w = if ka > kb { (target - kb) / (ka - kb) } else { 0.0 };
        // A slice has one step's thickness (no interpolation of h): that of the record nearest
        // its position, so a step change reaches a gauge up to half a simulation step (≈ 0.2 s)
        // from where the step it was cast in would put it; the delay tests allow one step.
        let r = if w >= 0.5 { a } else { b };
        (r.cast_um, r.stretch, b.len_m + w * (a.len_m - b.len_m))
    }

    /// True thick-sheet thickness now under gauge 1 (µm), no profile or noise.
    pub fn thick_at_gauge_um(&self) -> f64 {
        let now = self.rec(0).len_m;
        self.lookup(|r| r.len_m, now - self.cfg.gauge1_m).0
    }

    /// True thin-film thickness now under gauge 2 (µm), no profile or noise.
    pub fn thin_at_gauge_um(&self) -> f64 {
        let now_md = self.rec(0).len_md_m;
        let (_, stretch, len_at_stretch) =
            self.lookup(|r| r.len_md_m, now_md - (self.cfg.gauge2_m - self.cfg.stretch_m));
        let (cast, _, _) = self.lookup(|r| r.len_m, len_at_stretch - self.cfg.stretch_m);
        cast / stretch
    }

    /// Thickness being cast now (µm).
    pub fn cast_now_um(&self) -> f64 {
        self.rec(0).cast_um
    }

    /// Advances one simulation step (one lane reading per gauge); pushes events into `out`.
    pub fn advance(&mut self, out: &mut Vec<LineEvent>) {
        let dt = self.cfg.step_s();
        self.step_drive(dt);
        self.step_processes(dt);
        self.step += 1;
        let prev = *self.rec(0);
        let v = self.drive.speed / 60.0;
        let md = self.cfg.md_ratio * (1.0 + self.dist.md_stretch_pct / 100.0);
        let td = self.cfg.td_ratio * (1.0 + self.dist.td_stretch_pct / 100.0);
        let rec = Record {
            len_m: prev.len_m + v * dt,
            len_md_m: prev.len_md_m + v * md * dt,
            cast_um: self.cfg.cast_thickness_um(self.throughput_kg_per_h(), self.drive.speed),
            stretch: md * td,
        };
        let cap = self.hist.len();
        self.head = (self.head + 1) % cap;
        self.hist[self.head] = rec;
        self.count = (self.count + 1).min(cap);
        let thick = self.thick_at_gauge_um();
        let thin = self.thin_at_gauge_um();
        let mut g1 = std::mem::replace(&mut self.g1, Gauge::new(GaugeId::Thick, 0, 0.0));
        self.read(&mut g1, thick, self.dist.thick_gauge, out);
        self.g1 = g1;
        let mut g2 = std::mem::replace(&mut self.g2, Gauge::new(GaugeId::Thin, 0, 0.0));
        self.read(&mut g2, thin, self.dist.thin_gauge, out);
        self.g2 = g2;
        let tripped = self.dist.drive == DriveFault::Trip;
        out.push(LineEvent::Drive {
            actual_m_per_min: self.drive.speed,
            applied_setpoint_m_per_min: self.drive.ramp,
            ready: self.drive.enabled && !tripped,
            fault: tripped.then_some(DRIVE_TRIP_CODE),
            silent: false,
        });
    }

    /// Drive: the ramp generator moves the followed setpoint toward the commanded one at the
    /// rate limit; the speed follows it with a first-order lag.
    fn step_drive(&mut self, dt: f64) {
        let d = &mut self.drive;
        if self.dist.drive == DriveFault::Trip || !d.enabled {
            // Held where it is, mid-ramp too; once running again it ramps from there.
            d.ramp = d.speed;
            return;
        }
        let (mut target, mut rate) = (d.setpoint, self.cfg.drive_rate_m_per_min_per_s);
        match self.dist.drive {
            DriveFault::None | DriveFault::Trip => {}
            DriveFault::RateLimit { m_per_min_per_s } => rate = rate.min(m_per_min_per_s),
            // Never below the drum's own minimum, which the speed cannot go under either.
            DriveFault::SpeedLimit { max_m_per_min } => {
                target = target.min(max_m_per_min).max(self.cfg.speed_min_m_per_min)
            }
        }
        let max = rate * dt;
        d.ramp += (target - d.ramp).clamp(-max, max);
        let lag = if self.cfg.drive_lag_s > 0.0 { 1.0 - (-dt / self.cfg.drive_lag_s).exp() } else { 1.0 };
        d.speed =
            (d.speed + lag * (d.ramp - d.speed)).clamp(self.cfg.speed_min_m_per_min, self.cfg.speed_max_m_per_min);
    }

    /// Surging's phase and amplitude, then the throughput ramp and random walk.
    fn step_processes(&mut self, dt: f64) {
        use std::f64::consts::{PI, TAU};
        let wanted = self.dist.surge_amplitude_pct;
        if self.surge.0 == 0.0 {
            // Off: comes on at phase 0, at once.
            self.surge = (wanted, self.dist.surge_period_s);
            self.surge_phase = 0.0;
        } else if self.dist.surge_period_s >= 1.0 {
            // A new period carries the phase on (no step); the amplitude waits for a crossing
            // (a period given with the amplitude 0 sets how soon).
            self.surge.1 = self.dist.surge_period_s;
        }
        if self.surge.0 > 0.0 {
            let before = self.surge_phase;
            let after = before + TAU * dt / self.surge.1;
            // Through a zero of sin (π or 2π): a new amplitude takes over here; off ends here.
            if wanted != self.surge.0 && (after / PI).floor() != (before / PI).floor() {
                self.surge.0 = wanted;
            }
            self.surge_phase = if self.surge.0 > 0.0 { after % TAU } else { 0.0 };
        }
        self.step_throughput(dt);
    }

    /// Throughput ramp and random walk.
    fn step_throughput(&mut self, dt: f64) {
        let target = self.dist.throughput_pct;
        if self.dist.throughput_ramp_pct_per_min > 0.0 {
            let max = self.dist.throughput_ramp_pct_per_min / 60.0 * dt;
            self.throughput_now_pct += (target - self.throughput_now_pct).clamp(-max, max);
        } else {
            self.throughput_now_pct = target;
        }
        let sigma = self.dist.throughput_walk_pct_per_sqrt_h;
        if sigma > 0.0 {
            // Ornstein–Uhlenbeck with τ, exact over the step whatever τ:
            // w ← w·e^(−dt/τ) + σ·√(τ/7200 · (1 − e^(−2dt/τ)))·N, σ in %/√h, so the stationary
            // spread is σ·√(τ/7200) (→ σ·√(dt/3600) per step for dt ≪ τ); τ = 0: a plain walk.
            let tau = self.dist.throughput_walk_tau_s;
            let n = self.process_rng.normal();
            let w = if tau > 0.0 {
                let a = (-dt / tau).exp();
                self.walk_pct * a + sigma * (tau / 7200.0 * (1.0 - a * a)).sqrt() * n
            } else {
                self.walk_pct + sigma * (dt / 3600.0).sqrt() * n
            };
            self.walk_pct = w.clamp(-MAX_OFFSET_PCT, MAX_OFFSET_PCT);
        }
    }

    /// Lane index of reading `pos` of a scan: zig-zag `0 … L−1, L−1 … 0`.
    pub fn lane_of(lanes: u16, pos: usize) -> u16 {
        let l = usize::from(lanes);
        let p = pos % (2 * l);
        (if p < l { p } else { 2 * l - 1 - p }) as u16
    }

    fn read(&mut self, g: &mut Gauge, md_um: f64, fault: GaugeFault, out: &mut Vec<LineEvent>) {
        let lanes = self.cfg.lanes;
        let lane = Self::lane_of(lanes, g.pos);
        if g.pos == 0 {
            g.fault = fault;
        }
        let fault = g.fault;
        if g.pos == 0 {
            g.spike = match fault {
                GaugeFault::Spikes { probability, size_pct } if self.fault_rng.uniform() < probability => {
                    let sign = if self.fault_rng.uniform() < 0.5 { -1.0 } else { 1.0 };
                    1.0 + sign * size_pct / 100.0
                }
                _ => 1.0,
            };
        }
        // Noise is drawn for every reading whatever the fault, so a fault never shifts the noise
        // sequence of the rest of the run.
        let noise = g.noise_um * self.rng.normal();
        let value = (md_um * self.profile[usize::from(lane)] + noise) * g.spike;
        let (reading, valid) = match fault {
            // The last scan's readings again; before any scan there are none to repeat.
            GaugeFault::Frozen => (g.last[g.pos], g.last_mean.is_some()),
            GaugeFault::OffSheet => (0.0, false),
            _ => (value, true),
        };
        g.current[g.pos] = reading;
        if valid {
            g.sum += reading;
            g.valid += 1;
        }
        if fault != GaugeFault::Dropout {
            out.push(LineEvent::Lane { gauge: g.id, scan_id: g.scan_id, lane, lanes, thickness_um: reading, valid });
        }
        g.pos += 1;
        if g.pos == 2 * usize::from(lanes) {
            let (mean, status) = match fault {
                GaugeFault::Frozen => (g.last_mean, ScanStatus::Ok),
                GaugeFault::OffSheet => (None, ScanStatus::OffSheet),
                _ => ((g.valid > 0).then(|| g.sum / f64::from(g.valid)), ScanStatus::Ok),
            };
            if fault != GaugeFault::Dropout {
                out.push(LineEvent::Scan {
                    gauge: g.id,
                    scan_id: g.scan_id,
                    mean_um: mean,
                    valid_lanes: g.valid,
                    status,
                });
                if fault != GaugeFault::Frozen {
                    std::mem::swap(&mut g.last, &mut g.current);
                    g.last_mean = mean;
                }
            }
            g.scan_id = g.scan_id.wrapping_add(1);
            g.pos = 0;
            g.sum = 0.0;
            g.valid = 0;
        }
    }
}
