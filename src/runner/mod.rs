//! The offline runner: plays a [`Scenario`] against the simulated line with CGPC, the PI cascade
//! or the single-loop GPC, faster than real time and deterministically (same scenario and seed →
//! identical output), and reports KPIs.
//!
//! Time advances in simulator steps (one lane reading); every inner period the
//! [`Station`](crate::runtime::Station) takes a control tick, exactly as the server's control
//! task does on a clock. KPIs are computed on the true thickness under each gauge averaged over
//! the scan (the simulator knows it), so a faulty gauge cannot flatter the controller; the CSV
//! carries both the true and the measured values.

pub mod kpi;
pub mod plot;

use crate::config::Config;
use crate::control::cascade::{Algorithm, Cascade, CascadeError, CascadeEvent, ModelSpec};
use crate::control::excitation::{Prbs, SampledPrbs};
use crate::control::modes::{LoopId, Mode};
use crate::control::single::SingleLoop;
use crate::plant::GaugeId;
use crate::plant::disturbance::{DriveFault, GaugeFault};
use crate::plant::sim::SimLine;
use crate::runtime::{Controller, Station};
use crate::scenario::{Action, Commissioning, Event, LoopName, Scenario};
use kpi::{KpiAcc, LoopKpi, Recovery, RecoveryTracker};
use serde::{Deserialize, Serialize};

/// Which controller a run uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ControllerKind {
    /// Cascade GPC (the paper).
    Cgpc,
    /// PI cascade, SIMC-tuned from the models the commissioning identified.
    Pi,
    /// Single loop GPC, thin film → speed.
    Gpc,
}

impl ControllerKind {
    /// Every kind, in table order.
    pub const ALL: [ControllerKind; 3] = [ControllerKind::Cgpc, ControllerKind::Pi, ControllerKind::Gpc];

    /// Column label.
    pub fn label(self) -> &'static str {
        match self {
            ControllerKind::Cgpc => "CGPC",
            ControllerKind::Pi => "PI cascade",
            ControllerKind::Gpc => "single GPC",
        }
    }
}

/// Run options.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RunOptions {
    /// Replace the scenario's duration (s); events after it do not happen.
    pub duration_s: Option<f64>,
    /// Keep one [`Row`] per inner sample (for CSV and plots).
    pub keep_rows: bool,
}

/// Commissioning phase of a sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Phase {
    /// Step 1: inner loop identification, outer loop open.
    Step1,
    /// Step 2: cascade closed, outer identification.
    Step2,
    /// Production: KPIs count.
    Run,
}

/// One inner sample of a run.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Row {
    /// Time (s).
    pub t_s: f64,
    /// Commissioning phase.
    pub phase: Phase,
    /// Outer (or single) loop mode.
    pub outer_mode: Mode,
    /// Inner loop mode (`MAN` for the single loop, which has none).
    pub inner_mode: Mode,
    /// Gauge 2's scan mean this sample, as judged usable (µm; empty when not): the single
    /// loop's PV.
    pub thin_pv_um: Option<f64>,
    /// The outer loop's PV, on the samples it ran (every outer period): the mean of the scans
    /// of its window (µm); empty between, when unusable, and for the single loop.
    pub outer_pv_um: Option<f64>,
    /// True thin film under gauge 2, averaged over the sample (µm).
    pub thin_true_um: f64,
    /// Thin-film setpoint (µm).
    pub thin_sp_um: f64,
    /// Outer output: the thick-sheet setpoint it asks for (µm); the single loop has none.
    pub outer_out_um: Option<f64>,
    /// Thick-sheet scan mean the controller used (µm).
    pub thick_pv_um: Option<f64>,
    /// True thick sheet under gauge 1, averaged over the sample (µm).
    pub thick_true_um: f64,
    /// Thick-sheet setpoint in force (µm): the cascade setpoint in CAS.
    pub thick_sp_um: f64,
    /// Speed commanded (m/min).
    pub speed_cmd_m_per_min: f64,
    /// Actual drum speed (m/min).
    pub speed_actual_m_per_min: f64,
    /// Drive ready.
    pub drive_ready: bool,
    /// Steady-state gain of the inner (or single) loop's model in use (normalised).
    pub inner_gain: Option<f64>,
    /// Steady-state gain of the outer loop's model in use.
    pub outer_gain: Option<f64>,
}

/// Something that happened during a run.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LogEntry {
    /// When (s).
    pub t_s: f64,
    /// `scenario`, `control`, `measurement` or `commissioning`.
    pub source: &'static str,
    /// What.
    pub text: String,
    /// The run did not do what the scenario asked: an event refused or cut short, the PI tuning
    /// failed, the commissioning unfinished, the scenario's modes kept from the automatic
    /// start. Each is in [`RunReport::warnings`] too.
    pub warning: bool,
}

impl LogEntry {
    fn info(t_s: f64, source: &'static str, text: String) -> Self {
        Self { t_s, source, text, warning: false }
    }
    fn warning(t_s: f64, source: &'static str, text: String) -> Self {
        Self { t_s, source, text, warning: true }
    }
}

/// Models in use at the end of commissioning (normalised units).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct IdentifiedModels {
    /// Inner (or the single loop's) model.
    pub inner: ModelSpec,
    /// Outer model (cascades only).
    pub outer: Option<ModelSpec>,
}

/// Result of a run.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RunReport {
    /// Scenario name.
    pub scenario: String,
    /// Seed of every random process of the run (the scenario's, or `--seed`).
    pub seed: u64,
    /// Controller.
    pub controller: ControllerKind,
    /// When the KPIs start (s): the end of commissioning, later if the commissioning could not
    /// start on time (its modes refused) and ended late.
    pub kpi_from_s: f64,
    /// Thin-film KPIs. Their minimum-variance benchmark takes the delay of the inner (or the
    /// single loop's) model: for a cascade that is the drum → gauge 1 delay, the shortest path
    /// from any drum move to any gauge, so the bound is a lower bound for every controller
    /// acting on the drum (stretch disturbances, seen only at gauge 2, make it optimistic).
    pub thin: LoopKpi,
    /// Thick-sheet KPIs, against the inner loop's working setpoint; for the single loop, which
    /// has none, against the thick sheet that gives its thin setpoint at the stretch in force
    /// (thin SP × r_MD × r_TD, stretch disturbances included).
    pub thick: LoopKpi,
    /// Recovery of the thin film after each scenario event in the KPI window.
    pub recovery: Vec<Recovery>,
    /// Recovery of the thick sheet (against the setpoint in force) after the same events.
    pub thick_recovery: Vec<Recovery>,
    /// Total drum-speed travel Σ|Δv| in the KPI window (m/min).
    pub actuator_travel_m_per_min: f64,
    /// Total travel of the thick-sheet setpoint in the KPI window (µm); for the single loop,
    /// which has none, its thin-film setpoint's moves at the stretch in force.
    pub thick_sp_travel_um: f64,
    /// Samples in which a loop held its output on a stale or rejected scan (the whole run,
    /// commissioning included).
    pub held_samples: u64,
    /// Scans rejected, per gauge (the whole run).
    pub rejected_scans: RejectedScans,
    /// Modes forced by the controller (measurement lost, drive fault; the whole run).
    pub modes_forced: u64,
    /// Models at the end of commissioning (auto), or at the end of the run (configured).
    pub models: IdentifiedModels,
    /// What the run did not do as the scenario asked (the log's warnings): a result is only
    /// what its scenario says when this is empty.
    pub warnings: Vec<LogEntry>,
    /// Simulated time (s).
    pub sim_s: f64,
    /// Wall-clock time of the run (s): the one figure that differs between two runs of one
    /// scenario and seed.
    pub wall_s: f64,
}

/// Scans rejected per gauge.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct RejectedScans {
    /// Gauge 1.
    pub thick: u64,
    /// Gauge 2.
    pub thin: u64,
}

/// A run's report, its rows (when kept) and its log.
#[derive(Debug, Clone, PartialEq)]
pub struct RunOutput {
    /// KPIs and figures.
    pub report: RunReport,
    /// One row per inner sample.
    pub rows: Vec<Row>,
    /// What happened.
    pub log: Vec<LogEntry>,
}

/// A run that could not be set up.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RunError {
    /// The configuration cannot be run.
    #[error("{0}")]
    Setup(String),
    /// The requested run length cannot be run.
    #[error("{0}")]
    Duration(String),
}

pub use crate::scenario::MAX_DURATION_S;

/// Thickness band of the KPIs (± %).
pub const BAND_PCT: f64 = 1.0;
/// How long the film must stay in the band to count as recovered (s).
pub const RECOVERY_HOLD_S: f64 = 120.0;

/// Automatic commissioning and operator actions for one run.
#[derive(Debug)]
struct Operator {
    kind: ControllerKind,
    commissioning: Commissioning,
    phase: Phase,
    /// The loops were shed to MAN (a fault) during the commissioning after the automatic start
    /// had closed them: warned once.
    shed_warned: bool,
    /// Commissioning setpoints a loop refused (the first is warned): the scenario's checks
    /// should make it none.
    sp_refused: u32,
    /// A scenario mode event the controller accepted, changing a mode or asking for MAN, came
    /// before the automatic start had closed the loops: the scenario's modes stand, the
    /// automatic start stops.
    scenario_modes: bool,
    /// The PI cascade of a configured run has been selected (or its tuning failed, warned).
    pi_tried: bool,
    thick_sp: f64,
    thin_sp: f64,
    prbs_inner: Prbs,
    /// The cascade's outer excitation (the single loop's is a plain `Prbs` advanced per tick).
    prbs_outer: SampledPrbs,
    prbs_single: Prbs,
    models: Option<IdentifiedModels>,
    /// The inner sample period (s).
    period_s: f64,
    /// The first tick that may act, and when the automatic start closed the first loop (`None`:
    /// not yet): a start later than that shortens step 1 (or the single loop's identification).
    first_tick_s: Option<f64>,
    started_s: Option<f64>,
    /// When step 2 closed the cascade (`None`: not yet).
    step2_started_s: Option<f64>,
    /// When the commissioning ended (the KPIs start).
    run_s: Option<f64>,
}

impl Operator {
    /// The automatic start has closed the loops: the cascade (inner CAS, outer AUTO), or the
    /// single loop in AUTO.
    fn closed(&self) -> bool {
        self.started_s.is_some() && (self.kind == ControllerKind::Gpc || self.step2_started_s.is_some())
    }

    /// A commissioning setpoint the loop refused (`why`): the first is warned, once, so a fault
    /// that refuses every level does not fill the log.
    fn refused(&mut self, why: Option<String>, note: &mut impl FnMut(bool, String)) {
        let Some(why) = why else { return };
        self.sp_refused += 1;
        if self.sp_refused == 1 {
            note(true, format!("commissioning setpoint refused ({why}); later refusals are not listed"));
        }
    }

    /// A commissioning step, `planned_s` long, that ends now (`t`) having run closed since
    /// `from_s` only (its loops' modes were refused at first): warned, with what it got, for
    /// the model is identified from less.
    fn shortened(&self, what: &str, from_s: Option<f64>, planned_s: f64, t: f64) -> Option<String> {
        let planned = planned_s;
        let got = from_s.map_or(0.0, |f| t - f);
        // One sample's slack: a step ends on the tick at its boundary.
        (got < planned - 0.5 * self.period_s).then(|| {
            format!(
                "commissioning shortened: {what} ran closed for {:.1} min of the {:.1} it would have (its modes \
                 were refused at first; see the log): its model is identified from that much closed-loop data",
                got / 60.0,
                planned / 60.0
            )
        })
    }

    fn before_tick(&mut self, t: f64, ticks: u64, st: &mut Station, log: &mut Vec<LogEntry>) {
        if ticks == 0 {
            return; // the first sample only measures
        }
        let first_tick = *self.first_tick_s.get_or_insert(t);
        // Line time is a count of simulator steps: a tick meant to land on a commissioning
        // boundary (a whole number of samples, `Scenario::from_toml`) may come out a rounding
        // error short of it.
        let (step1_end, end) = match self.commissioning {
            Commissioning::Configured => (0.0, 0.0),
            Commissioning::Auto { step1, step2, .. } => (step1.0 - 1e-6, step1.0 + step2.0 - 1e-6),
        };
        let (exc_in, exc_out) = match self.commissioning {
            Commissioning::Configured => (0.0, 0.0),
            Commissioning::Auto { inner_excitation_pct, outer_excitation_pct, .. } => {
                (inner_excitation_pct, outer_excitation_pct)
            }
        };
        let mut note = |warning: bool, text: String| {
            log.push(LogEntry { t_s: t, source: "commissioning", text, warning });
        };
        match st.controller_mut() {
            Controller::Cascade(c) => {
                // Whatever the modes: a run labelled PI runs PI, or says why not.
                if self.kind == ControllerKind::Pi && self.commissioning == Commissioning::Configured && !self.pi_tried
                {
                    self.pi_tried = true;
                    if let Err(e) = c.set_algorithm(Algorithm::Pi) {
                        note(true, format!("PI tuning failed, GPC kept: {e}"));
                    }
                }
                if self.started_s.is_none() && !self.scenario_modes {
                    if self.phase == Phase::Step1 {
                        let _ = c.set_identification(LoopId::Inner, Some(true), None, true);
                    }
                    match c.set_mode(LoopId::Inner, Mode::Auto) {
                        Ok(_) => {
                            self.started_s = Some(t);
                            note(false, "inner loop AUTO".into());
                        }
                        Err(e) => note(false, format!("inner AUTO refused: {e}")),
                    }
                }
                if self.started_s.is_none() {
                    return;
                }
                // A fault during the commissioning sheds the loops, and nothing closes them again
                // (the scenario's own mode events come after it): said, not left silent.
                let m = c.modes();
                let open = match self.phase {
                    Phase::Step1 => m.inner == Mode::Man,
                    Phase::Step2 => self.step2_started_s.is_some() && (m.inner != Mode::Cas || m.outer != Mode::Auto),
                    Phase::Run => false,
                };
                if open && !self.shed_warned && !self.scenario_modes {
                    self.shed_warned = true;
                    note(
                        true,
                        format!(
                            "commissioning interrupted: the loops were shed (outer {:?}, inner {:?}) and are not closed \
                             again; what is identified from here is from open loops, and the run goes on in those modes",
                            m.outer, m.inner
                        ),
                    );
                }
                if self.phase == Phase::Step1 && t >= step1_end {
                    let r = c.set_setpoint(LoopId::Inner, self.thick_sp);
                    self.refused(r.err().map(|e| format!("inner setpoint {}: {e}", self.thick_sp)), &mut note);
                    let planned = step1_end - first_tick;
                    if let Some(w) = self.shortened("step 1 (the inner loop)", self.started_s, planned, t) {
                        note(true, w);
                    }
                    self.phase = Phase::Step2;
                }
                if self.phase == Phase::Step1 {
                    let v = self.thick_sp * (1.0 + exc_in / 100.0 * self.prbs_inner.next_level());
                    let r = c.set_setpoint(LoopId::Inner, v);
                    self.refused(r.err().map(|e| format!("inner setpoint {v}: {e}")), &mut note);
                }
                if self.phase != Phase::Step1 && self.step2_started_s.is_none() && !self.scenario_modes {
                    if matches!(self.commissioning, Commissioning::Auto { .. }) {
                        let _ = c.set_identification(LoopId::Outer, Some(true), None, true);
                    }
                    let r = c.set_mode(LoopId::Inner, Mode::Cas).and_then(|_| c.set_mode(LoopId::Outer, Mode::Auto));
                    match r {
                        Ok(_) => {
                            self.step2_started_s = Some(t);
                            note(false, "cascade closed: inner CAS, outer AUTO".into());
                        }
                        Err(e) => note(false, format!("closing the cascade refused: {e}")),
                    }
                }
                if self.phase == Phase::Step2 {
                    if t >= end {
                        // A cascade left open by the scenario's own modes, or by a shed already
                        // warned, is not a step 2 refused at first.
                        let planned = end - step1_end;
                        let shortened = self.shortened("step 2 (the outer loop)", self.step2_started_s, planned, t);
                        if let Some(w) = shortened.filter(|_| !self.scenario_modes && !self.shed_warned) {
                            note(true, w);
                        }
                        self.run_s = Some(t);
                        let r = c.set_setpoint(LoopId::Outer, self.thin_sp);
                        self.refused(r.err().map(|e| format!("outer setpoint {}: {e}", self.thin_sp)), &mut note);
                        self.models = Some(IdentifiedModels {
                            inner: spec(c.gpc(LoopId::Inner).model()),
                            outer: Some(spec(c.gpc(LoopId::Outer).model())),
                        });
                        if self.kind == ControllerKind::Pi && c.algorithm() != Algorithm::Pi {
                            match c.set_algorithm(Algorithm::Pi) {
                                Ok(()) => note(
                                    false,
                                    format!(
                                        "PI cascade SIMC-tuned from the identified models: inner {:?}, outer {:?}",
                                        c.pi(LoopId::Inner).tuning(),
                                        c.pi(LoopId::Outer).tuning()
                                    ),
                                ),
                                Err(e) => note(true, format!("PI tuning failed, GPC kept: {e}")),
                            }
                        }
                        self.phase = Phase::Run;
                        note(false, "commissioning complete".into());
                    } else if self.step2_started_s.is_some() {
                        // As the HMI's experiment: one advance per outer sample (the last step ran
                        // one), so the outer loop sees a PRBS at its own rate rather than a square
                        // wave of inner ticks.
                        let level = self.prbs_outer.step(c.report().outer.ran);
                        let v = self.thin_sp * (1.0 + exc_out / 100.0 * level);
                        let r = c.set_setpoint(LoopId::Outer, v);
                        self.refused(r.err().map(|e| format!("outer setpoint {v}: {e}")), &mut note);
                    }
                }
            }
            Controller::Single(s) => {
                if self.started_s.is_none() && !self.scenario_modes {
                    if self.phase != Phase::Run {
                        let _ = s.set_identification(Some(true), true);
                    }
                    match s.set_mode(Mode::Auto) {
                        Ok(()) => {
                            self.started_s = Some(t);
                            note(false, "single loop AUTO".into());
                        }
                        Err(e) => note(false, format!("single loop AUTO refused: {e}")),
                    }
                }
                if self.started_s.is_none() || self.phase == Phase::Run {
                    return;
                }
                if s.mode() == Mode::Man && !self.shed_warned && !self.scenario_modes {
                    self.shed_warned = true;
                    note(
                        true,
                        "commissioning interrupted: the single loop was shed to MAN and is not put back in AUTO; \
                         what is identified from here is from an open loop"
                            .into(),
                    );
                }
                if t >= end {
                    let planned = end - first_tick;
                    if let Some(w) = self.shortened("the single loop's identification", self.started_s, planned, t) {
                        note(true, w);
                    }
                    self.run_s = Some(t);
                    let r = s.set_setpoint(self.thin_sp);
                    self.refused(r.err().map(|e| format!("single-loop setpoint {}: {e}", self.thin_sp)), &mut note);
                    self.models = Some(IdentifiedModels { inner: spec(s.gpc().model()), outer: None });
                    self.phase = Phase::Run;
                    note(false, "commissioning complete".into());
                } else {
                    let v = self.thin_sp * (1.0 + exc_out / 100.0 * self.prbs_single.next_level());
                    let r = s.set_setpoint(v);
                    self.refused(r.err().map(|e| format!("single-loop setpoint {v}: {e}")), &mut note);
                }
            }
        }
    }
}

fn spec(m: &crate::control::Carima) -> ModelSpec {
    ModelSpec { a: m.a().to_vec(), b: m.b().to_vec(), delay: m.delay() }
}

/// Runs `scenario` with `kind`.
pub fn run(scenario: &Scenario, kind: ControllerKind, opts: RunOptions) -> Result<RunOutput, RunError> {
    let wall = std::time::Instant::now();
    let cfg: &Config = &scenario.config;
    let mut sim = SimLine::new(cfg.sim.clone()).map_err(|e| RunError::Setup(format!("sim.{e}")))?;
    sim.set_disturbances(scenario.initial_disturbances()).map_err(|e| RunError::Setup(format!("noise.{e}")))?;
    let speed0 = sim.speed();
    let controller = match kind {
        ControllerKind::Cgpc | ControllerKind::Pi => {
            let mut cc = cfg.cascade.clone();
            cc.algorithm = Algorithm::Gpc;
            Controller::Cascade(Box::new(
                Cascade::new(cc, speed0).map_err(|e| RunError::Setup(format!("cascade: {e}")))?,
            ))
        }
        // The single loop is GPC whatever a configuration file's `single.algorithm` says: the
        // column it fills is the traditional single GPC loop.
        ControllerKind::Gpc => Controller::Single(Box::new(
            SingleLoop::new(
                crate::control::single::SingleLoopConfig { algorithm: Algorithm::Gpc, ..cfg.single.clone() },
                speed0,
            )
            .map_err(|e| RunError::Setup(format!("single: {e}")))?,
        )),
    };
    let mut station = Station::new(controller, cfg.gauges.thick, cfg.gauges.thin);
    let step_s = cfg.sim.step_s();
    let period = cfg.cascade.inner_period_s;
    let spt = (period / step_s).round();
    if spt < 1.0 || (spt * step_s - period).abs() > 1e-9 * period {
        return Err(RunError::Setup(format!(
            "cascade.inner_period_s ({period} s) must be a whole number of simulator steps ({step_s} s)"
        )));
    }
    let spt = spt as u64;
    let duration = opts.duration_s.unwrap_or(scenario.duration_s);
    let kpi_from = scenario.commissioning.end_s();
    if !(duration > kpi_from + period) || duration > MAX_DURATION_S {
        return Err(RunError::Duration(format!(
            "the run must last longer than commissioning ({kpi_from} s) plus one sample, and at most {MAX_DURATION_S} s; got {duration} s"
        )));
    }
    let total_ticks = (duration / period).floor() as u64;
    let mut op = Operator {
        kind,
        commissioning: scenario.commissioning.clone(),
        phase: if matches!(scenario.commissioning, Commissioning::Configured) { Phase::Run } else { Phase::Step1 },
        shed_warned: false,
        sp_refused: 0,
        scenario_modes: false,
        pi_tried: false,
        thick_sp: cfg.cascade.inner.setpoint,
        thin_sp: cfg.cascade.outer.setpoint,
        prbs_inner: Prbs::new(scenario.seed ^ 0x1111, 3),
        // Shortest holds in samples of the loop excited, as the HMI's defaults
        // (`runtime::excitation::default_hold_samples`): the cascade's outer loop advanced once
        // per outer sample, the single loop (thin film every inner tick) once per tick.
        prbs_outer: SampledPrbs::new(scenario.seed ^ 0x2222, 2),
        prbs_single: Prbs::new(scenario.seed ^ 0x2222, 12),
        models: None,
        period_s: period,
        first_tick_s: None,
        started_s: None,
        step2_started_s: None,
        run_s: None,
    };
    if let Controller::Single(s) = station.controller_mut() {
        // (The scenario's checks keep the thin setpoint within the single loop's limits.)
        s.set_setpoint(op.thin_sp)
            .map_err(|e| RunError::Setup(format!("the single loop refuses the thin setpoint {}: {e}", op.thin_sp)))?;
    }
    let mut log = Vec::new();
    let mut rows = Vec::with_capacity(if opts.keep_rows { total_ticks as usize } else { 0 });
    let mut events = scenario.events.iter().filter(|e| e.at.0 <= duration).peekable();
    let mut clears: Vec<(f64, Clear)> = Vec::new();
    // Setpoint events that came while the commissioning was still running, and judged events
    // after its planned end while it still was: settled when it ends.
    let mut deferred: Vec<&Event> = Vec::new();
    let mut pending: Vec<(String, f64, [f64; 2])> = Vec::new();
    let samples = (duration / period).ceil() as usize;
    let (mut thin_acc, mut thick_acc) = (KpiAcc::with_capacity(samples), KpiAcc::with_capacity(samples));
    // Recovery of the thin film and of the thick sheet (each against its own setpoint).
    let mut recovery =
        [RecoveryTracker::new(BAND_PCT, RECOVERY_HOLD_S), RecoveryTracker::new(BAND_PCT, RECOVERY_HOLD_S)];
    let (mut travel, mut sp_travel, mut held, mut forced) = (0.0, 0.0, 0u64, 0u64);
    // The last sample's speed command, thick-sheet and thin-film setpoints.
    let mut prev: Option<(f64, f64, f64)> = None;
    let mut line_events = Vec::with_capacity(8);
    for tick in 0..total_ticks {
        let (mut thin_sum, mut thick_sum) = (0.0, 0.0);
        for _ in 0..spt {
            sim.advance(&mut line_events);
            for e in line_events.drain(..) {
                station.ingest(&e);
            }
            thin_sum += sim.thin_at_gauge_um();
            thick_sum += sim.thick_at_gauge_um();
            let now = sim.time_s() + 1e-9;
            while let Some(e) = events.next_if(|e| e.at.0 <= now) {
                let ts = sim.time_s();
                // A commissioning the line delayed past its planned end would set the setpoint
                // back at its own end: the change waits for it, said, rather than being lost.
                if matches!(e.action, Action::Setpoint { .. }) && op.phase != Phase::Run {
                    log.push(LogEntry::warning(
                        ts,
                        "scenario",
                        format!(
                            "{}: the commissioning has not ended yet (the line delayed it): applied when it ends",
                            e.action.label()
                        ),
                    ));
                    deferred.push(e);
                    continue;
                }
                let modes_before = modes_of(&station);
                let (accepted, judged) = apply(&e.action, &mut sim, &mut station, &mut clears, ts, &mut log);
                // A mode event the controller accepted that changed a mode, or asked for MAN (an
                // operator holding a loop open), takes the modes from the automatic start; a
                // refused one or a no-op (the single loop's inner AUTO) does not.
                let takes_modes = match e.action {
                    Action::Mode { mode, .. } => accepted && (mode == Mode::Man || modes_of(&station) != modes_before),
                    _ => false,
                };
                if takes_modes && !op.scenario_modes && !op.closed() {
                    op.scenario_modes = true;
                    log.push(LogEntry::warning(
                        ts,
                        "commissioning",
                        "the scenario sets a mode before the loops were closed: they are not closed automatically"
                            .into(),
                    ));
                }
                // From the commissioning's last sample on (its events are judged when the KPIs
                // start, whether the commissioning ends as planned or the line delayed it).
                if judged && e.at.0 > kpi_from - period + 1e-6 {
                    let reach = reach_s(&sim, period, cfg.cascade.outer_period_s);
                    judge(&mut recovery, &mut pending, op.phase, e.action.label(), e.at.0, reach);
                }
            }
            clears.retain(|(at, c)| {
                if *at <= now {
                    let mut d = sim.disturbances().clone();
                    let label = match c {
                        Clear::Gauge(GaugeId::Thick) => {
                            d.thick_gauge = GaugeFault::None;
                            "thick gauge fault cleared"
                        }
                        Clear::Gauge(GaugeId::Thin) => {
                            d.thin_gauge = GaugeFault::None;
                            "thin gauge fault cleared"
                        }
                        Clear::Drive => {
                            d.drive = DriveFault::None;
                            "drive fault cleared"
                        }
                    };
                    match sim.set_disturbances(d) {
                        Ok(()) => {
                            log.push(LogEntry::info(*at, "scenario", label.into()));
                            if *at > kpi_from - period + 1e-6 {
                                let reach = reach_s(&sim, period, cfg.cascade.outer_period_s);
                                judge(&mut recovery, &mut pending, op.phase, label.into(), *at, reach);
                            }
                        }
                        Err(e) => log.push(LogEntry::warning(*at, "scenario", format!("{label}: refused: {e}"))),
                    }
                    false
                } else {
                    true
                }
            });
        }
        let t = sim.time_s();
        op.before_tick(t, tick, &mut station, &mut log);
        if op.phase == Phase::Run {
            // Events during a commissioning the line delayed are not judged (the KPIs start
            // when it ends), but those of this last sample are, as they are at the planned end.
            for (label, at, reach) in std::mem::take(&mut pending) {
                if at > t - period + 1e-6 {
                    judge(&mut recovery, &mut pending, op.phase, label, at, reach);
                }
            }
            for e in deferred.drain(..) {
                let (_, judged) = apply(&e.action, &mut sim, &mut station, &mut clears, t, &mut log);
                if judged {
                    let reach = reach_s(&sim, period, cfg.cascade.outer_period_s);
                    judge(&mut recovery, &mut pending, op.phase, e.action.label(), t, reach);
                }
            }
        }
        let (tk, cmd) = station.tick();
        sim.command(cmd);
        for q in &tk.quality {
            log.push(LogEntry::info(t, "measurement", q.to_string()));
        }
        for c in &tk.control {
            if matches!(c, CascadeEvent::ModeForced { .. }) {
                forced += 1;
            }
            if !matches!(c, CascadeEvent::MeasurementHeld { .. } | CascadeEvent::MeasurementRecovered { .. }) {
                log.push(LogEntry::info(t, "control", c.to_string()));
            }
        }
        let n = spt as f64;
        let (thin_true, thick_true) = (thin_sum / n, thick_sum / n);
        let (outer_mode, inner_mode, thin_sp, outer_out, thick_sp, any_held, gains) = match station.controller() {
            Controller::Cascade(c) => {
                let r = c.report();
                let held = (r.inner.mode != Mode::Man && !r.inner.pv_good)
                    || (r.outer.mode != Mode::Man && r.outer.ran && !r.outer.pv_good);
                let gains = (r.inner.model_gain, r.outer.model_gain);
                (r.outer.mode, r.inner.mode, r.outer.sp, Some(r.outer.out), r.inner.working_sp, held, gains)
            }
            Controller::Single(s) => {
                let r = s.report();
                let held = r.mode != Mode::Man && !r.pv_good;
                // No thick setpoint of its own: the thick sheet that gives its thin setpoint at
                // the stretch in force now.
                let (c, d) = (sim.config(), sim.disturbances());
                let stretch =
                    c.md_ratio * (1.0 + d.md_stretch_pct / 100.0) * c.td_ratio * (1.0 + d.td_stretch_pct / 100.0);
                (r.mode, Mode::Man, r.sp, None, r.sp * stretch, held, (r.model_gain, None))
            }
        };
        if any_held {
            held += 1;
        }
        let in_kpi = op.phase == Phase::Run && t > op.run_s.unwrap_or(kpi_from) + 1e-9;
        if in_kpi {
            thin_acc.push(thin_true, thin_sp, period, BAND_PCT);
            thick_acc.push(thick_true, thick_sp, period, BAND_PCT);
            recovery[0].sample(t, 100.0 * (thin_true - thin_sp) / thin_sp);
            recovery[1].sample(t, 100.0 * (thick_true - thick_sp) / thick_sp);
            if let Some((pv, psp, pthin)) = prev {
                travel += (tk.speed_cmd - pv).abs();
                sp_travel += match outer_out {
                    Some(_) => (thick_sp - psp).abs(),
                    // The single loop has no thick setpoint: its own setpoint's moves at the
                    // stretch in force, not the stretch's (a stretch step moves no setpoint).
                    None => (thin_sp - pthin).abs() * thick_sp / thin_sp,
                };
            }
            prev = Some((tk.speed_cmd, thick_sp, thin_sp));
        }
        if opts.keep_rows {
            rows.push(Row {
                t_s: t,
                phase: op.phase,
                outer_mode,
                inner_mode,
                thin_pv_um: tk.thin.value(),
                outer_pv_um: match station.controller() {
                    Controller::Cascade(c) => {
                        let o = &c.report().outer;
                        o.pv.filter(|_| o.ran && o.pv_good)
                    }
                    Controller::Single(_) => None,
                },
                thin_true_um: thin_true,
                thin_sp_um: thin_sp,
                outer_out_um: outer_out,
                thick_pv_um: tk.thick.value(),
                thick_true_um: thick_true,
                thick_sp_um: thick_sp,
                speed_cmd_m_per_min: tk.speed_cmd,
                speed_actual_m_per_min: sim.speed(),
                drive_ready: tk.drive.is_none_or(|d| d.ready),
                inner_gain: gains.0,
                outer_gain: gains.1,
            });
        }
    }
    let models = op.models.clone().unwrap_or_else(|| match station.controller() {
        Controller::Cascade(c) => IdentifiedModels {
            inner: spec(c.gpc(LoopId::Inner).model()),
            outer: Some(spec(c.gpc(LoopId::Outer).model())),
        },
        Controller::Single(s) => IdentifiedModels { inner: spec(s.gpc().model()), outer: None },
    });
    // The delay from a drum-speed move to the first gauge that reports it: gauge 1 for the
    // cascades, gauge 2 for the single loop (see `RunReport::thin`). The thick sheet is always
    // judged with the drum → gauge-1 delay.
    let mv_delay = models.inner.delay;
    let thick_delay = if models.outer.is_some() { models.inner.delay } else { cfg.cascade.inner.model.delay };
    if op.phase != Phase::Run {
        log.push(LogEntry::warning(sim.time_s(), "commissioning", "the commissioning did not complete".into()));
    } else if !op.closed() && !op.scenario_modes {
        let text = "the automatic start never closed the loops (see the log's refusals)".into();
        log.push(LogEntry::warning(sim.time_s(), "commissioning", text));
    }
    if !deferred.is_empty() {
        let text = format!(
            "{} setpoint event(s) waiting for the end of the commissioning never applied: it did not end",
            deferred.len()
        );
        log.push(LogEntry::warning(sim.time_s(), "scenario", text));
    }
    let last_sample = total_ticks as f64 * period;
    let unreached = scenario.events.iter().filter(|e| e.at.0 > last_sample + 1e-9).count();
    if unreached > 0 {
        let text = format!("{unreached} scenario event(s) after the run's last sample ({last_sample} s) not run");
        log.push(LogEntry::warning(last_sample, "scenario", text));
    }
    let warnings = log.iter().filter(|l| l.warning).cloned().collect();
    let [thin_recovery, thick_recovery] = recovery;
    let report = RunReport {
        scenario: scenario.name.clone(),
        seed: scenario.seed,
        controller: kind,
        kpi_from_s: op.run_s.map_or(kpi_from, |r| r.max(kpi_from)),
        thin: thin_acc.finish(mv_delay),
        thick: thick_acc.finish(thick_delay),
        recovery: thin_recovery.finish(),
        thick_recovery: thick_recovery.finish(),
        actuator_travel_m_per_min: travel,
        thick_sp_travel_um: sp_travel,
        held_samples: held,
        rejected_scans: RejectedScans {
            thick: station.gauge(GaugeId::Thick).counts().1,
            thin: station.gauge(GaugeId::Thin).counts().1,
        },
        modes_forced: forced,
        models,
        warnings,
        sim_s: sim.time_s(),
        wall_s: wall.elapsed().as_secs_f64(),
    };
    Ok(RunOutput { report, rows, log })
}

/// The modes in force: (outer, inner) of a cascade, the single loop's as outer.
fn modes_of(st: &Station) -> (Mode, Mode) {
    match st.controller() {
        Controller::Cascade(c) => (c.modes().outer, c.modes().inner),
        Controller::Single(s) => (s.mode(), Mode::Man),
    }
}

/// Judges an event's recovery (thin film, thick sheet), or keeps it in `pending` while the
/// commissioning still runs.
fn judge(
    recovery: &mut [RecoveryTracker; 2],
    pending: &mut Vec<(String, f64, [f64; 2])>,
    phase: Phase,
    label: String,
    at: f64,
    reach: [f64; 2],
) {
    if phase == Phase::Run {
        for (r, reach) in recovery.iter_mut().zip(reach) {
            r.event(label.clone(), at, reach);
        }
    } else {
        pending.push((label, at, reach));
    }
}

/// How long an event takes to be seen, at the speed now (s): [thin film, thick sheet]. The thin
/// film: plug flow from the drum to gauge 2 plus one scan. The thick sheet: that, then the outer
/// window (`outer_s`), then plug flow to gauge 1 and a scan, since an event downstream of gauge 1
/// (a stretch step) reaches the thick sheet only through the outer loop. An upper bound for
/// every event (a stretch step starts nearer gauge 2, a setpoint change is seen at once).
fn reach_s(sim: &SimLine, scan_s: f64, outer_s: f64) -> [f64; 2] {
    let c = sim.config();
    let v = sim.speed().max(1e-6) / 60.0;
    let thin = c.stretch_m / v + (c.gauge2_m - c.stretch_m) / (v * c.md_ratio) + scan_s;
    [thin, thin + outer_s + c.gauge1_m / v + scan_s]
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Clear {
    Gauge(GaugeId),
    Drive,
}

impl Clear {
    fn same_target(self, other: Clear) -> bool {
        self == other
    }
}

/// Fastest throughput ramp the simulator accepts (% per minute).
const MAX_RAMP_PCT_PER_MIN: f64 = 100.0;

/// Applies a scenario event; returns whether it was accepted and whether its recovery is judged
/// (applied disturbances and setpoint changes). A fault with a duration queues its clearing; a new fault on the same
/// target replaces the pending clearing of the previous one.
fn apply(
    a: &Action,
    sim: &mut SimLine,
    st: &mut Station,
    clears: &mut Vec<(f64, Clear)>,
    t: f64,
    log: &mut Vec<LogEntry>,
) -> (bool, bool) {
    let mut d = sim.disturbances().clone();
    let mut result: Result<(), String> = Ok(());
    let mut target: Option<(Clear, Option<f64>)> = None;
    match *a {
        Action::ThroughputStep { pct } => {
            d.throughput_pct = pct;
            d.throughput_ramp_pct_per_min = 0.0;
        }
        Action::ThroughputRamp { pct, over } => {
            // From where the throughput is now, so an interrupted ramp still takes `over`; never
            // faster than the simulator's fastest ramp.
            let rate = (pct - sim.throughput_offset_pct()).abs() / (over.0 / 60.0);
            if rate > MAX_RAMP_PCT_PER_MIN {
                log.push(LogEntry::warning(
                    t,
                    "scenario",
                    format!(
                        "{}: faster than the simulator's fastest ramp ({MAX_RAMP_PCT_PER_MIN} %/min): it takes {:.1} s",
                        a.label(),
                        60.0 * (pct - sim.throughput_offset_pct()).abs() / MAX_RAMP_PCT_PER_MIN
                    ),
                ));
            }
            d.throughput_ramp_pct_per_min = rate.clamp(1e-9, MAX_RAMP_PCT_PER_MIN);
            d.throughput_pct = pct;
        }
        Action::ThroughputWalk { pct_per_sqrt_h, tau_s } => {
            d.throughput_walk_pct_per_sqrt_h = pct_per_sqrt_h;
            if let Some(tau_s) = tau_s {
                d.throughput_walk_tau_s = tau_s;
            }
        }
        Action::Surging { amplitude_pct, period_s } => {
            d.surge_amplitude_pct = amplitude_pct;
            d.surge_period_s = period_s;
        }
        Action::StretchStep { md_pct, td_pct } => {
            d.md_stretch_pct = md_pct;
            d.td_stretch_pct = td_pct;
        }
        Action::GaugeFault { gauge, fault, duration } => {
            match gauge {
                GaugeId::Thick => d.thick_gauge = fault,
                GaugeId::Thin => d.thin_gauge = fault,
            }
            target = Some((Clear::Gauge(gauge), duration.map(|s| t + s.0)));
        }
        Action::DriveFault { fault, duration } => {
            d.drive = fault;
            target = Some((Clear::Drive, duration.map(|s| t + s.0)));
        }
        Action::Setpoint { lp, value, ramp_per_min } => {
            result = match (st.controller_mut(), ramp_per_min) {
                (Controller::Cascade(c), None) => c.set_setpoint(lp.into(), value).map_err(|e| e.to_string()),
                (Controller::Cascade(c), Some(r)) => {
                    c.set_setpoint_ramp(lp.into(), value, r).map_err(|e| e.to_string())
                }
                (Controller::Single(s), None) if lp == LoopName::Outer => {
                    s.set_setpoint(value).map_err(|e| e.to_string())
                }
                (Controller::Single(s), Some(r)) if lp == LoopName::Outer => {
                    s.set_setpoint_ramp(value, r).map_err(|e| e.to_string())
                }
                (Controller::Single(_), _) => Err("the single loop has no thick-sheet setpoint".into()),
            };
        }
        Action::Mode { lp, mode } => {
            result = match st.controller_mut() {
                Controller::Cascade(c) => {
                    c.set_mode(lp.into(), mode).map(|_| ()).map_err(|e: CascadeError| e.to_string())
                }
                // The single loop stands for the whole cascade: outer AUTO ↔ its AUTO, any MAN ↔ MAN.
                Controller::Single(s) => match (lp, mode) {
                    (LoopName::Outer, Mode::Auto) => s.set_mode(Mode::Auto).map_err(|e| e.to_string()),
                    (_, Mode::Man) => s.set_mode(Mode::Man).map_err(|e| e.to_string()),
                    _ => Ok(()),
                },
            };
        }
    }
    if result.is_ok() && &d != sim.disturbances() {
        result = sim.set_disturbances(d).map_err(|e| e.to_string());
    }
    if let (Ok(()), Some((which, until))) = (&result, target) {
        clears.retain(|(_, c)| !c.same_target(which));
        if let Some(at) = until {
            clears.push((at, which));
        }
    }
    log.push(match &result {
        Ok(()) => LogEntry::info(t, "scenario", a.label()),
        Err(e) => LogEntry::warning(t, "scenario", format!("{} refused: {e}", a.label())),
    });
    (result.is_ok(), result.is_ok() && a.is_disturbance())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A `throughput_walk` event without `tau_s` changes the walk's size only: the mean
    /// reversion in force (from `[noise]`) stays; `tau_s = 0` is a pure random walk.
    #[test]
    fn a_walk_event_without_tau_keeps_the_reversion_in_force() {
        let cfg = crate::config::Config::shipped().unwrap();
        let mut sim = SimLine::new(cfg.sim.clone()).unwrap();
        let mut d = sim.disturbances().clone();
        (d.throughput_walk_pct_per_sqrt_h, d.throughput_walk_tau_s) = (0.2, 3600.0);
        sim.set_disturbances(d).unwrap();
        let cascade =
            crate::control::cascade::Cascade::new(cfg.cascade.clone(), cfg.sim.speed_initial_m_per_min).unwrap();
        let mut st = Station::new(Controller::Cascade(Box::new(cascade)), cfg.gauges.thick, cfg.gauges.thin);
        let (mut clears, mut log) = (Vec::new(), Vec::new());
        let walk = |sim: &SimLine| {
            (sim.disturbances().throughput_walk_pct_per_sqrt_h, sim.disturbances().throughput_walk_tau_s)
        };
        apply(
            &Action::ThroughputWalk { pct_per_sqrt_h: 1.0, tau_s: None },
            &mut sim,
            &mut st,
            &mut clears,
            0.0,
            &mut log,
        );
        assert_eq!(walk(&sim), (1.0, 3600.0));
        apply(
            &Action::ThroughputWalk { pct_per_sqrt_h: 1.0, tau_s: Some(0.0) },
            &mut sim,
            &mut st,
            &mut clears,
            0.0,
            &mut log,
        );
        assert_eq!(walk(&sim), (1.0, 0.0));
    }
}
