//! The control task: owns the line and the [`Station`], runs one control tick per inner period
//! of line time, applies operator commands as they arrive, publishes a [`Snapshot`] (`watch`)
//! and [`Broadcast`] messages, and `try_send`s history [`Record`]s. It never awaits HTTP or SQL:
//! it awaits only its own timer (on a CAN line, the gauge's scan signal and a keep-alive tick
//! instead), the command channel and the shutdown signal.
//!
//! **Time.** Line time advances one inner period per tick. At `speedup = N` a tick is due every
//! `period / N` of real time (a demo or test runs an hour of line in seconds with the same
//! control behaviour). Timestamps are line time: `start_ms` plus the simulated seconds, so at
//! `N = 1` they run with the wall clock (from the wall clock at start, or just after the saved
//! state's time if that is later, as after a faster run). A late tick is skipped and counted, never replayed back to
//! back (`MissedTickBehavior::Skip`): several control moves in a row would be a bump. The clock
//! is tokio's, so a test can run the task on paused time and step it precisely.

use super::alarms::{AlarmChange, AlarmState, Alarms, Debounce, ScanRun, ShelveError, Shelved};
use super::excitation::{End, ExcitationRequest, ExcitationStatus, Experiment};
use super::margins::{CLEAR_FACTOR, LiveMargins, MARGINS_EVERY, MarginsReport};
use super::measurement::Verdict;
use super::performance::{PerformanceMonitor, PerformanceStatus};
use super::{Controller, Station};
use crate::config::Config;
use crate::control::GpcTuning;
use crate::control::cascade::{Algorithm, Cascade, CascadeError, CascadeEvent, ModelSpec, Ramp, Saturation};
use crate::control::modes::{LoopId, Mode, ModeState};
use crate::control::operating::OperatingPoint;
use crate::control::pid::PiTuning;
use crate::history::{EventRecord, Health, Record};
use crate::plant::disturbance::Disturbances;
use crate::plant::{GaugeId, Line, LineEvent};
use serde::{Deserialize, Serialize};
use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::sync::{broadcast, mpsc, oneshot, watch};

/// What an operator (or script) asks of the control task.
#[derive(Debug, Clone, PartialEq)]
pub enum Request {
    /// `MAN`, `AUTO` or `CAS`.
    Mode(LoopId, Mode),
    /// Local setpoint: at once, or along a ramp of the given rate (PV units per minute).
    Setpoint(LoopId, f64, Option<f64>),
    /// Manual output target (MAN only).
    Output(LoopId, f64),
    /// GPC tuning and output limits.
    Tuning(LoopId, TuningRequest),
    /// Identification controls.
    Identification {
        /// Loop.
        lp: LoopId,
        /// Run or freeze.
        enabled: Option<bool>,
        /// New `β_min`.
        beta_min: Option<f64>,
        /// Reset the covariance.
        reset: bool,
    },
    /// Simulator disturbances (simulated line only).
    Disturbances(Disturbances),
    /// Acknowledge an alarm.
    AckAlarm(String),
    /// Reset a tripped drive (an `Enable` edge).
    DriveReset,
    /// Run both loops on GPC or on the SIMC-tuned PI backup (bumpless; see
    /// [`Cascade::set_algorithm`]).
    Algorithm(Algorithm),
    /// Start an identification experiment: a PRBS on the loop's local setpoint.
    Excite(LoopId, ExcitationRequest),
    /// Stop the loop's experiment; its setpoint returns to the value at the start.
    StopExcitation(LoopId),
    /// Shelve an alarm for `minutes`, saying why.
    Shelve {
        /// Alarm id.
        id: String,
        /// How long.
        minutes: f64,
        /// Why.
        reason: String,
    },
    /// Unshelve an alarm.
    Unshelve(String),
    /// Hand a loop a given model (see [`Cascade::load_model`]).
    LoadModel(LoopId, ModelSpec),
    /// Put a product grade's setpoints into force (see [`GradeRequest`]).
    Grade(GradeRequest),
}

/// A product grade to put into force: both loops' setpoints in one step, both or neither.
///
/// The outer loop takes `thin_um`: along a ramp at `ramp_per_min` when it is in AUTO and a
/// rate is given, at once otherwise (in MAN its local setpoint, used when it goes to AUTO). The
/// inner loop takes `thick_um` unless it is in CAS, where its setpoint is the outer loop's
/// output: in AUTO (the outer loop then open) along a ramp at the grade's relative rate
/// (`ramp_per_min · thick_um / thin_um`: the same percent per minute), at once otherwise.
/// Refused while an experiment runs, the modes are still being restored after a restart, or a
/// loop in MAN has `sp_tracks_pv` (its setpoint follows the measurement).
#[derive(Debug, Clone, PartialEq)]
pub struct GradeRequest {
    /// Grade name.
    pub name: String,
    /// Thin-film setpoint (µm).
    pub thin_um: f64,
    /// Thick-sheet setpoint (µm).
    pub thick_um: f64,
    /// Thin-film ramp rate (µm/min); `None`: at once.
    pub ramp_per_min: Option<f64>,
    /// The modes the operator saw when confirming what the grade would do (it depends on
    /// them): refused if they are others at the apply. `None`: whatever they are.
    pub modes: Option<ModeState>,
}

impl GradeRequest {
    /// `thin … µm, thick … µm, ramp …/min` (or `at once`): how the audit trail names a grade's
    /// setpoints.
    pub fn setpoints_text(&self) -> String {
        let ramp = self.ramp_per_min.map_or("at once".to_string(), |r| format!("ramp {r}/min"));
        format!("thin {} µm, thick {} µm, {ramp}", self.thin_um, self.thick_um)
    }
}

/// The grade in force: the last one applied, while the setpoints are still its own (see
/// `Task::check_grade`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AppliedGrade {
    /// Grade name.
    pub name: String,
    /// Its thin-film setpoint (µm).
    pub thin_um: f64,
    /// Its thick-sheet setpoint (µm).
    pub thick_um: f64,
    /// Its thin-film ramp rate (µm/min), if any.
    pub ramp_per_min: Option<f64>,
    /// When it was applied (line time, ms).
    pub applied_ms: i64,
    /// By whom.
    pub by: String,
}

/// New tuning; absent fields keep their value.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct TuningRequest {
    /// N1.
    pub n1: Option<usize>,
    /// N2.
    pub n2: Option<usize>,
    /// Nu.
    pub nu: Option<usize>,
    /// λ.
    pub lambda: Option<f64>,
    /// Lowest output.
    pub out_min: Option<f64>,
    /// Highest output.
    pub out_max: Option<f64>,
    /// Largest output change per sample.
    pub out_rate_max: Option<f64>,
}

/// The loops' reports of one tick, as the task judges them after it.
#[derive(Debug, Clone, Copy)]
struct TickLoops {
    inner: crate::control::cascade::LoopReport,
    outer: crate::control::cascade::LoopReport,
}

/// A command with who asked and where the answer goes.
#[derive(Debug)]
pub struct Command {
    /// User name, for the audit trail.
    pub user: String,
    /// What.
    pub request: Request,
    /// The answer: the snapshot after the change, or why not.
    pub reply: oneshot::Sender<Result<Arc<Snapshot>, CommandError>>,
}

/// A refused command: nothing changed.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{message}")]
pub struct CommandError {
    /// `invalid` (a value), `wrong_mode`, `refused` (mode request), `wrong_state`, `changed`,
    /// `not_found`, `not_simulated`, `unavailable`.
    pub code: &'static str,
    /// What is wrong.
    pub message: String,
    /// The request field at fault.
    pub field: Option<String>,
}

impl CommandError {
    fn new(code: &'static str, message: impl Into<String>, field: Option<&str>) -> Self {
        Self { code, message: message.into(), field: field.map(str::to_string) }
    }
    fn from_cascade(e: &CascadeError) -> Self {
        let code = match e {
            CascadeError::Control(_) => "invalid",
            CascadeError::Mode(_) => "refused",
            CascadeError::WrongMode(_) => "wrong_mode",
        };
        let message = match e {
            CascadeError::Control(crate::control::ControlError::Invalid { message, .. }) => message.clone(),
            other => other.to_string(),
        };
        Self { code, message, field: e.field().map(str::to_string) }
    }
}

/// Quality of a loop's measurement now.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Quality {
    /// The last sample's scan was good.
    Good,
    /// No scan since the last sample.
    Stale,
    /// The last scan was rejected.
    Bad,
    /// Nothing received yet.
    None,
}

/// A mode a loop may not be switched to now.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RefusedMode {
    /// The mode.
    pub mode: Mode,
    /// Why the loop may not be switched to it now.
    pub reason: String,
}

/// One loop as the HMI sees it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LoopSnapshot {
    /// Mode.
    pub mode: Mode,
    /// Modes it may be switched to now.
    pub permitted_modes: Vec<Mode>,
    /// The others, each with why not (what a request would answer).
    pub refused_modes: Vec<RefusedMode>,
    /// Last good measurement (µm).
    pub pv: Option<f64>,
    /// Quality of the measurement now.
    pub pv_quality: Quality,
    /// Why the last scan was not used.
    pub pv_rejection: Option<String>,
    /// When the last good measurement was taken (ms).
    pub pv_t_ms: Option<i64>,
    /// Local setpoint.
    pub sp: f64,
    /// The ramp the local setpoint is on, if any.
    pub ramp: Option<Ramp>,
    /// Setpoint followed now (inner in CAS: the outer plan).
    pub working_sp: f64,
    /// Output (outer: thick-sheet setpoint µm; inner: speed m/min).
    pub out: f64,
    /// In MAN, where the output is going at its rate limit (`PUT …/output` sets it; narrowed
    /// output limits clamp it); null in AUTO or CAS, and for the inner loop before the drive's
    /// speed is known.
    pub manual_target: Option<f64>,
    /// Output saturation.
    pub saturated: Saturation,
    /// Setpoint limits.
    pub sp_min: f64,
    /// Setpoint limits.
    pub sp_max: f64,
    /// Output limits.
    pub out_min: f64,
    /// Output limits.
    pub out_max: f64,
    /// Largest output change per sample.
    pub out_rate_max: f64,
    /// The loop's sample time in line time (s): a model's delay and a design's margins are
    /// counted in these samples.
    pub sample_s: f64,
    /// GPC tuning.
    pub tuning: GpcTuning,
    /// The PI backup's tuning in the loop's normalised units (`kc` in % output per % PV, `ti_s`
    /// in seconds): SIMC from the model, re-derived each time the cascade switches to PI.
    pub pi: PiTuning,
    /// The model in use.
    pub model: ModelSnapshot,
    /// The loop's robustness margins on that model under the law in force (GPC or PI),
    /// recomputed off the control task after each change of model, tuning or algorithm (at
    /// most once a second; `basis_t_ms` says which status they are of); null until the first.
    pub margins: Option<LiveMargins>,
    /// Minimum-variance benchmark over the loop's recent closed-loop samples.
    pub performance: PerformanceStatus,
}

/// A loop's model.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ModelSnapshot {
    /// `[1, a1 …]`.
    pub a: Vec<f64>,
    /// `[b0 …]`.
    pub b: Vec<f64>,
    /// Dead time (loop samples).
    pub delay: usize,
    /// Steady-state gain (%/%).
    pub gain: Option<f64>,
    /// `configured` until the identifier has accepted an estimate (`identified`) or an engineer
    /// has loaded one (`loaded`); the later of the two.
    pub source: &'static str,
    /// When an estimate was last accepted or loaded (ms).
    pub last_update_ms: Option<i64>,
    /// Identification running.
    pub identification: bool,
    /// On the PI backup (which keeps identification frozen): whether the loop identifies again
    /// back on GPC (as before the switch, or as set since with `PUT …/identification`); null on
    /// GPC.
    pub identification_on_gpc: Option<bool>,
    /// `β_min`.
    pub beta_min: f64,
    /// Forgetting factor of the last update.
    pub beta: f64,
    /// Updates made.
    pub updates: u64,
    /// Why the last estimate was rejected, if it was.
    pub last_rejection: Option<String>,
    /// Why the loop's last sample did not update the estimate (MAN, saturated, frozen, bad
    /// data, a gap, warm-up, not excited, dead zone); null when it did.
    pub last_skip: Option<crate::control::rls::SkipReason>,
    /// The acceptance checks an estimate must pass before the controller uses it.
    pub checks: crate::control::rls::ModelChecks,
}

/// The drive and line.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LineSnapshot {
    /// `sim` or `can`.
    pub kind: &'static str,
    /// Actual drum speed (m/min).
    pub speed_m_per_min: Option<f64>,
    /// Setpoint the drive follows (m/min).
    pub applied_m_per_min: Option<f64>,
    /// Drive ready.
    pub ready: bool,
    /// Drive fault code.
    pub fault: Option<u8>,
    /// No status from the drive within its timeout (CAN).
    pub silent: bool,
    /// Simulator: throughput now (kg/h).
    pub throughput_kg_per_h: Option<f64>,
    /// Simulator: true thin film under gauge 2 (µm).
    pub thin_true_um: Option<f64>,
    /// Simulator: MD and TD stretch ratios in force.
    pub stretch_ratios: Option<[f64; 2]>,
    /// CAN line: bus statistics.
    pub bus: Option<crate::can::bus::BusCounts>,
}

/// Loop timing.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct Timing {
    /// Nominal real-time period (s) = inner period / speedup.
    pub period_s: f64,
    /// Ticks run.
    pub ticks: u64,
    /// Ticks skipped because the loop was late (never replayed).
    pub overruns: u64,
    /// On a scan-paced line, gauge-1 scans that came sooner than half a period after the last
    /// scan's tick, or within the grace after the scan a tick is on (a gauge resending its
    /// buffer): no tick of their own (the next tick uses the newest scan), so the loops' samples
    /// stay a period apart.
    pub early_scans: u64,
    /// How far the last tick was off its schedule (ms): on the timer's path how late after its
    /// grid point it fired; on a scan-paced line |interval − nominal| between ticks on scans.
    pub jitter_last_ms: f64,
    /// Largest jitter seen (ms).
    pub jitter_max_ms: f64,
    /// 99th percentile of the last 1000 jitters (ms).
    pub jitter_p99_ms: f64,
    /// Time the last finished tick's work took (ms; a tick's own snapshot, published before its
    /// end, shows the one before's).
    pub work_last_ms: f64,
}

/// Everything the HMI shows, published after every tick and every command.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Snapshot {
    /// Line time (ms since the Unix epoch).
    pub t_ms: i64,
    /// Ticks since start.
    pub tick: u64,
    /// Speed-up of line time over real time.
    pub speedup: f64,
    /// GPC or PI.
    pub algorithm: Algorithm,
    /// Line and drive.
    pub line: LineSnapshot,
    /// Thin film → thick-sheet setpoint.
    pub outer: LoopSnapshot,
    /// Thick sheet → drum speed.
    pub inner: LoopSnapshot,
    /// Alarms not in the normal state.
    pub alarms: Vec<super::alarms::Alarm>,
    /// Shelved alarms.
    pub shelved: Vec<Shelved>,
    /// Commissioning progress.
    pub commissioning: Commissioning,
    /// Simulator disturbances in force (simulated line only).
    pub disturbances: Option<Disturbances>,
    /// The identification experiment running, if any.
    pub excitation: Option<ExcitationStatus>,
    /// The product grade in force, if any.
    pub grade: Option<AppliedGrade>,
    /// Loop timing.
    pub timing: Timing,
}

/// Where the two-step commissioning stands, derived from the modes and models.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Commissioning {
    /// `step1` (outer open, tune the inner loop), `step2` (cascade closed, outer loop
    /// identifying) or `done`.
    pub step: &'static str,
    /// Inner model accepted by its identifier at least once, or loaded by an engineer (a model
    /// from data, identified offline).
    pub inner_identified: bool,
    /// Outer model accepted at least once, or loaded.
    pub outer_identified: bool,
}

/// One tick's values, as streamed to WebSocket clients.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Sample {
    /// Line time (ms).
    pub t_ms: i64,
    /// Tag values (`outer.pv`, …; see `history::TAGS`).
    pub values: Vec<(&'static str, f64)>,
}

/// A gauge's cross-direction profile from its latest complete scan: the mean of the two
/// readings of each lane (across and back), `None` for a lane without a valid reading.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Profile {
    /// Gauge.
    pub gauge: GaugeId,
    /// Line time of the scan (ms).
    pub t_ms: i64,
    /// Per lane, operator side first (µm).
    pub lanes_um: Vec<Option<f64>>,
}

/// Messages to live subscribers.
#[derive(Debug, Clone, PartialEq)]
pub enum Broadcast {
    /// A gauge scan's CD profile.
    Profile(Arc<Profile>),
    /// One tick.
    Sample(Arc<Sample>),
    /// An event or operator action.
    Event(Arc<EventRecord>),
    /// An alarm changed state.
    Alarm(Arc<AlarmChange>),
}

/// The control state persisted on change, to resume after a restart (also after `kill -9`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PersistedState {
    /// Format version.
    pub version: u32,
    /// GPC or PI.
    pub algorithm: Algorithm,
    /// Modes.
    pub modes: ModeState,
    /// Drum speed when saved (the simulator restarts there).
    pub speed_m_per_min: f64,
    /// Outer loop.
    pub outer: PersistedLoop,
    /// Inner loop.
    pub inner: PersistedLoop,
    /// When each identifier last had an estimate accepted (`[outer, inner]`, ms).
    #[serde(default)]
    pub identified_ms: [Option<i64>; 2],
    /// Alarms not in the normal state (unacknowledged ones must survive a restart).
    #[serde(default)]
    pub alarms: Vec<super::alarms::SavedAlarm>,
    /// On PI: whether each loop (`[outer, inner]`) identified before the switch, so that back on
    /// GPC it does again.
    #[serde(default)]
    pub identification_before_pi: Option<[bool; 2]>,
    /// Shelved alarms (a restart must neither unshelve early nor forget one).
    #[serde(default)]
    pub shelved: Vec<Shelved>,
    /// When an engineer last loaded each loop's model (`[outer, inner]`, ms).
    #[serde(default)]
    pub loaded_ms: [Option<i64>; 2],
    /// Setpoint ramps under way (`[outer, inner]`): a grade move a restart interrupted goes on
    /// from the saved setpoint once the modes are back.
    #[serde(default)]
    pub ramps: [Option<Ramp>; 2],
    /// The product grade in force.
    #[serde(default)]
    pub grade: Option<AppliedGrade>,
    /// After an experiment: the amplitude the deviation alarms still allow, and until when
    /// (line time, ms), so a restart while the loop settles raises no false alarm.
    #[serde(default)]
    pub settling: Option<(f64, i64)>,
    /// Whether the inner loop's manual target was chosen (an operator's speed, or the output
    /// when it entered MAN) rather than taken from the drive at start-up: only a chosen one is
    /// restored.
    /// Older states: no (their MAN target may have been copied from the drive every tick).
    #[serde(default)]
    pub inner_man_chosen: bool,
}

/// One loop's persisted state.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PersistedLoop {
    /// Local setpoint.
    pub sp: f64,
    /// Output (outer: the thick-sheet setpoint in force).
    pub out: f64,
    /// Manual output target.
    pub man_target: f64,
    /// Tuning.
    pub tuning: GpcTuning,
    /// Output limits.
    pub out_min: f64,
    /// Output limits.
    pub out_max: f64,
    /// Rate limit.
    pub out_rate_max: f64,
    /// Identification running.
    pub identification: bool,
    /// `β_min`.
    pub beta_min: f64,
    /// RLS estimate.
    pub theta: Vec<f64>,
    /// RLS covariance (column-major).
    pub p: Vec<f64>,
    /// Model in use.
    pub model: ModelSpec,
}

/// Settings of the task.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TaskSettings {
    /// Line time per real time.
    pub speedup: f64,
    /// Line time at start (ms since the Unix epoch).
    pub start_ms: i64,
}

/// What the rest of the server holds to talk to the control task.
#[derive(Debug, Clone)]
pub struct RuntimeHandle {
    /// Commands (bounded).
    pub commands: mpsc::Sender<Command>,
    /// Latest snapshot.
    pub snapshot: watch::Receiver<Arc<Snapshot>>,
    /// Live messages.
    pub live: broadcast::Sender<Broadcast>,
    /// The latest CD profile of each gauge (`[thick, thin]`).
    pub profiles: Arc<Mutex<[Option<Arc<Profile>>; 2]>>,
}

impl RuntimeHandle {
    /// Sends a command and waits for its answer.
    pub async fn request(&self, user: &str, request: Request) -> Result<Arc<Snapshot>, CommandError> {
        let (tx, rx) = oneshot::channel();
        let cmd = Command { user: user.to_string(), request, reply: tx };
        self.commands
            .send(cmd)
            .await
            .map_err(|_| CommandError::new("unavailable", "the control task has stopped", None))?;
        rx.await.map_err(|_| CommandError::new("unavailable", "the control task has stopped", None))?
    }
}

/// A loop's output limits in the configuration, `(out_min, out_max, out_rate_max)`: the
/// envelope the API and a restart keep its limits in.
fn limits_envelope(cfg: &Config, id: LoopId) -> (f64, f64, f64) {
    let lc = match id {
        LoopId::Outer => &cfg.cascade.outer,
        LoopId::Inner => &cfg.cascade.inner,
    };
    (lc.out_min, lc.out_max, lc.out_rate_max)
}

/// Builds the cascade from the configuration and, when given, a persisted state. Saved output
/// limits and setpoints are kept within the configuration's (a limit narrowed in the file since
/// the state was saved wins); each one changed so is said in `notes`.
pub fn build_cascade(
    cfg: &Config,
    state: Option<&PersistedState>,
    speed: f64,
    notes: &mut Vec<String>,
) -> Result<Cascade, String> {
    let mut cc = cfg.cascade.clone();
    if let Some(s) = state {
        cc.algorithm = s.algorithm;
        for (name, lc, ps) in [("outer", &mut cc.outer, &s.outer), ("inner", &mut cc.inner, &s.inner)] {
            lc.model = ps.model.clone();
            lc.tuning = ps.tuning;
            let (lo, hi, rate) =
                (ps.out_min.max(lc.out_min), ps.out_max.min(lc.out_max), ps.out_rate_max.min(lc.out_rate_max));
            if (lo, hi, rate) != (ps.out_min, ps.out_max, ps.out_rate_max) {
                notes.push(format!(
                    "{name} output limits saved as [{}, {}] (rate {}) kept within the configuration's [{}, {}] \
                     (rate {}): now [{lo}, {hi}] (rate {rate})",
                    ps.out_min, ps.out_max, ps.out_rate_max, lc.out_min, lc.out_max, lc.out_rate_max
                ));
            }
            (lc.out_min, lc.out_max, lc.out_rate_max) = (lo, hi, rate);
            lc.identification = ps.identification;
            lc.rls.beta_min = ps.beta_min;
            let sp = ps.sp.clamp(lc.sp_min, lc.sp_max);
            if sp != ps.sp {
                notes.push(format!(
                    "{name} setpoint saved as {} is outside the configured [{}, {}]: {sp}",
                    ps.sp, lc.sp_min, lc.sp_max
                ));
            }
            lc.setpoint = sp;
        }
    }
    let mut c = Cascade::new(cc, speed).map_err(|e| e.to_string())?;
    if let Some(s) = state {
        for (id, ps) in [(LoopId::Outer, &s.outer), (LoopId::Inner, &s.inner)] {
            // An estimate that no longer fits the configuration is dropped, not fatal, and
            // said. The model in use is the saved one all the same (above): only the
            // identifier starts again from it, with a fresh covariance.
            if let Err(e) = c.restore_identifier(id, &ps.theta, &ps.p) {
                notes.push(format!(
                    "{id} identifier's saved estimate not restored ({e}): identification starts again from the \
                     saved model, with a fresh covariance"
                ));
            }
        }
        // A drum speed an operator set in MAN is still the target (the drum ramps on to it from
        // where it is), unless it is outside the limits now; one only taken from the drive is
        // taken again from where the drive is now.
        if s.modes.inner == Mode::Man
            && s.inner_man_chosen
            && let Err(e) = c.set_output(LoopId::Inner, s.inner.man_target)
        {
            notes.push(format!(
                "inner manual target saved as {} not restored ({e}): MAN leaves the drum where the drive has it and takes \
                 the drive's speed as its target once that is within the output limits; set a speed to move it",
                s.inner.man_target
            ));
        }
    }
    Ok(c)
}

struct Task {
    cfg: Config,
    settings: TaskSettings,
    line: Box<dyn Line>,
    station: Station,
    history: mpsc::Sender<Record>,
    health: Arc<Health>,
    snapshot: watch::Sender<Arc<Snapshot>>,
    live: broadcast::Sender<Broadcast>,
    timing: Arc<Mutex<Timing>>,
    /// The last 1000 jitters (ring) and a scratch buffer for the percentile (no per-tick alloc).
    jitters: std::collections::VecDeque<f64>,
    jitter_scratch: Vec<f64>,
    alarms: Alarms,
    thin_dev: Debounce,
    thick_dev: Debounce,
    events: Vec<LineEvent>,
    tick: u64,
    line_s: f64,
    /// Modes to re-establish after a restart, once the measurements are good.
    resume: Option<ModeState>,
    /// Setpoint ramps to resume with them (`[outer, inner]`).
    resume_ramps: [Option<Ramp>; 2],
    /// The local setpoints saved (`[outer, inner]`): a loop with `sp_tracks_pv` takes the
    /// measurement as its setpoint going to AUTO (and in MAN meanwhile); resuming is not an
    /// operator's switch, so the setpoint in force before the restart is put back.
    resume_setpoints: [Option<f64>; 2],
    /// The outer loop's manual target to resume with them (outer MAN over a closed cascade: the
    /// thick-sheet setpoint an operator is moving it to).
    resume_outer_man: Option<f64>,
    last_pv_ms: [Option<i64>; 2],
    last_model_ms: [Option<i64>; 2],
    /// When an engineer last loaded each loop's model; slots as `last_model_ms`.
    loaded_ms: [Option<i64>; 2],
    last_verdict: [Option<Verdict>; 2],
    /// Each gauge's alarm from its scans' verdicts ([`ScanRun`]).
    gauge_runs: [ScanRun; 2],
    /// Each gauge's last rejection, as its alarm says it.
    gauge_text: [String; 2],
    /// Lane sums and counts of the scan in progress, per gauge.
    lane_acc: [Vec<(f64, u32)>; 2],
    /// The scan each gauge's `lane_acc` is of (a lane of another starts it afresh; a scan
    /// publishes only its own lanes).
    lane_scan: [Option<u8>; 2],
    /// The latest complete profile per gauge.
    profiles: Arc<Mutex<[Option<Arc<Profile>>; 2]>>,
    /// Minimum-variance benchmark per loop; slots as `last_verdict`: 0 = inner, 1 = outer.
    performance: [PerformanceMonitor; 2],
    /// The modes the benchmark windows last saw (after each tick and each command): a change
    /// in between two samples of a loop, a MAN-and-back between outer samples, restarts its
    /// window too.
    perf_modes: ModeState,
    /// Inner periods skipped (stalls) since the outer loop's last sample.
    outer_skipped: u64,
    /// The live margins' reports ([`super::margins`]), drained at each tick.
    margins_rx: mpsc::Receiver<MarginsReport>,
    /// Each loop's newest margins (inner, outer).
    margins: [Option<LiveMargins>; 2],
    /// Each loop's margins alarm condition (inner, outer), held until the margins clear the
    /// tightened guideline.
    margins_low: [bool; 2],
    /// The outer output (MAN over CAS) was moving to its target at the last tick: the inner
    /// working setpoint follows it a tick later.
    outer_out_moving: bool,
    /// The identification experiment running, if any.
    excitation: Option<Experiment>,
    /// Foreign `DriveCmd` frames counted at the last tick: more since is another controller
    /// heard between ticks (a tick can be a scan, 15 s, apart; the bus's own flag lasts 2 s).
    foreign_seen: u64,
    /// `Health::dropped` at the last tick: a growth raises the history alarm.
    history_lost_seen: u64,
    /// Ticks the history alarm still holds for the last loss.
    history_loss_hold: u32,
    /// The bus's reconnects at the last tick: more since is an outage between two ticks.
    reconnects_seen: u64,
    /// The bus was down at the last tick.
    bus_down_seen: bool,
    /// Identification of `[outer, inner]` when the cascade switched to PI (which froze it).
    ident_before_pi: Option<[bool; 2]>,
    /// After an experiment: its amplitude, still allowed by the deviation alarms until the loop
    /// has settled (line time, ms).
    settling: Option<(f64, i64)>,
    /// Each loop's setpoint ramp at the last tick (`[outer, inner]`): its end is an event.
    last_ramp: [Option<Ramp>; 2],
    /// The product grade in force.
    grade: Option<AppliedGrade>,
    state_dirty: bool,
}

/// Inner-loop benchmark window: the last hour of scans, published after 30 min.
const PERF_INNER: (usize, usize, usize) = (240, 120, 10);
/// Outer-loop benchmark window: the last 2 h of outer samples, published after 1 h.
const PERF_OUTER: (usize, usize, usize) = (60, 30, 5);

/// Whether a count grew since it was `seen` (which becomes `now`): what happened between two
/// ticks, however briefly.
fn grew(seen: &mut u64, now: u64) -> bool {
    let grew = now > *seen;
    *seen = now;
    grew
}

/// Ticks the history alarm holds after the last lost record (a minute at the scan period).
const HISTORY_LOSS_HOLD_TICKS: u32 = 4;

/// How long a stopping control task waits for room in the history channel for each of its last
/// records ([`Task::finish`]).
const FINAL_SEND: Duration = Duration::from_secs(1);

/// How long the film takes to settle after a step of loop `id` of `c` back to its base (ms of
/// line time): the loop's dead time and horizon; after an inner step the thin film follows the
/// thick sheet to gauge 2, so the outer loop's dead time and one outer sample are added (the
/// deviation alarms of both loops are widened until then).
fn settle_ms(c: &Cascade, id: LoopId) -> i64 {
    let own = |id: LoopId| (c.gpc(id).model().delay() + c.loop_config(id).tuning.n2) as f64 * loop_period_s(c, id);
    let s = match id {
        LoopId::Outer => own(LoopId::Outer),
        LoopId::Inner => {
            own(LoopId::Inner) + (c.gpc(LoopId::Outer).model().delay() + 1) as f64 * loop_period_s(c, LoopId::Outer)
        }
    };
    (s * 1000.0) as i64
}

/// Loop `id`'s sample time in `c` (s).
fn loop_period_s(c: &Cascade, id: LoopId) -> f64 {
    match id {
        LoopId::Inner => c.inner_period_s(),
        LoopId::Outer => c.inner_period_s() * c.samples_per_outer() as f64,
    }
}

/// The most line time (s) one tick runs a simulated line over after a stall.
pub const MAX_SIM_CATCH_UP_S: f64 = 3600.0;

/// The periods a tick of the timer's path advances line time by (≥ 1), and how late it came
/// (ms of real time): from the last grid point reached (`grid`, moved on) to the latest one at
/// or before `now`, in whole periods, so line time keeps to the clock's grid however late each
/// tick fires (counted from the previous tick's firing instead, a tick a little late before a
/// stall lost a period for good). The first tick starts the grid at its deadline `due`. `None`:
/// that grid point is reached already (a tick fired again at once, behind): nothing to do.
fn grid_periods(
    grid: &mut Option<tokio::time::Instant>,
    due: tokio::time::Instant,
    now: tokio::time::Instant,
    period: Duration,
) -> Option<(u64, f64)> {
    let late_ms = |from: tokio::time::Instant| now.saturating_duration_since(from).as_secs_f64() * 1000.0;
    let Some(last) = *grid else {
        *grid = Some(due);
        return Some((1, late_ms(due)));
    };
    let n = now.saturating_duration_since(last).as_nanos() / period.as_nanos().max(1);
    if n == 0 {
        return None;
    }
    let reached = last + Duration::from_nanos(u64::try_from(period.as_nanos().saturating_mul(n)).unwrap_or(u64::MAX));
    *grid = Some(reached);
    Some((u64::try_from(n).unwrap_or(u64::MAX), late_ms(reached)))
}

/// Spawns the control task. `resume` carries the persisted state's modes and setpoint ramps to
/// re-establish, its alarms, shelves and the grade in force.
#[allow(clippy::too_many_arguments)]
pub fn spawn(
    cfg: Config,
    settings: TaskSettings,
    line: Box<dyn Line>,
    cascade: Cascade,
    resume: Option<&PersistedState>,
    history: mpsc::Sender<Record>,
    health: Arc<Health>,
    shutdown: watch::Receiver<bool>,
) -> (RuntimeHandle, Arc<Mutex<Timing>>, tokio::task::JoinHandle<()>) {
    let (cmd_tx, cmd_rx) = mpsc::channel(64);
    let (margins_tx, margins_rx) = mpsc::channel(4);
    let profiles: Arc<Mutex<[Option<Arc<Profile>>; 2]>> = Arc::new(Mutex::new([None, None]));
    let (live, _) = broadcast::channel(1024);
    let settle_max_ms = settle_ms(&cascade, LoopId::Outer).max(settle_ms(&cascade, LoopId::Inner));
    // The saved setpoints as the cascade took them (kept within the limits in force).
    let saved_sp = [Some(cascade.setpoint(LoopId::Outer)), Some(cascade.setpoint(LoopId::Inner))];
    let station = Station::new(Controller::Cascade(Box::new(cascade)), cfg.gauges.thick, cfg.gauges.thin)
        .with_read_back(line.speed_read_back());
    let timing =
        Arc::new(Mutex::new(Timing { period_s: cfg.cascade.inner_period_s / settings.speedup, ..Timing::default() }));
    let mut task = Task {
        thin_dev: Debounce::new(1.0, 0.2, 4),
        thick_dev: Debounce::new(1.0, 0.2, 4),
        cfg,
        settings,
        line,
        station,
        history,
        health,
        snapshot: watch::channel(Arc::new(empty_snapshot())).0,
        live: live.clone(),
        timing: timing.clone(),
        jitters: std::collections::VecDeque::with_capacity(1000),
        jitter_scratch: Vec::with_capacity(1000),
        alarms: Alarms::default(),
        events: Vec::with_capacity(512),
        tick: 0,
        line_s: 0.0,
        // Both in MAN: nothing to re-establish.
        resume: resume.map(|s| s.modes).filter(|m| *m != ModeState::default()),
        resume_ramps: resume.map_or([None; 2], |s| s.ramps),
        resume_setpoints: resume.filter(|s| s.modes != ModeState::default()).map_or([None; 2], |_| saved_sp),
        resume_outer_man: resume
            .filter(|s| s.modes.outer == Mode::Man && s.modes.inner == Mode::Cas)
            .map(|s| s.outer.man_target),
        last_pv_ms: [None; 2],
        last_model_ms: resume.map_or([None; 2], |s| s.identified_ms),
        loaded_ms: resume.map_or([None; 2], |s| s.loaded_ms),
        last_verdict: [None; 2],
        gauge_runs: [ScanRun::default(); 2],
        gauge_text: ["gauge 1 scans not usable".into(), "gauge 2 scans not usable".into()],
        lane_acc: [Vec::new(), Vec::new()],
        lane_scan: [None; 2],
        profiles: profiles.clone(),
        performance: [PERF_INNER, PERF_OUTER].map(|(w, min, order)| PerformanceMonitor::new(w, min, order)),
        perf_modes: ModeState::default(),
        outer_skipped: 0,
        margins_rx,
        margins: [None, None],
        margins_low: [false, false],
        outer_out_moving: false,
        excitation: None,
        foreign_seen: 0,
        history_lost_seen: 0,
        history_loss_hold: 0,
        reconnects_seen: 0,
        bus_down_seen: false,
        ident_before_pi: resume.and_then(|s| s.identification_before_pi),
        // An allowance saved mid-experiment runs to the experiment's planned end; after a
        // restart nothing excites the loop any more, so it lasts at most the settling from now.
        settling: resume.and_then(|s| s.settling).map(|(a, until)| (a, until.min(settings.start_ms + settle_max_ms))),
        last_ramp: [None; 2],
        grade: resume.and_then(|s| s.grade.clone()),
        state_dirty: false,
    };
    if let Some(saved) = resume {
        for id in task.alarms.restore(&saved.alarms) {
            task.record_event(EventRecord::system(
                task.now_ms(),
                "alarm",
                format!("{id}: saved alarm not restored (unknown to this version)"),
            ));
        }
        task.alarms.restore_shelved(&saved.shelved);
        // The conditions behind restored alarms start where they were, so an active alarm is
        // cleared by its own debounce, not by the restart (and an acknowledged one stays so);
        // so do those of shelved alarms whose condition held, which then return at once when
        // their shelf ends.
        let listed = task.alarms.list().iter().filter(|a| a.state != AlarmState::ClearedUnacked).map(|a| a.id);
        let shelved = task.alarms.shelved().iter().filter(|s| s.condition).map(|s| s.id.as_str());
        let active: Vec<&str> = listed.chain(shelved).collect();
        task.thin_dev.seed(active.contains(&"thin_deviation"));
        task.thick_dev.seed(active.contains(&"thick_deviation"));
        for (k, id) in [(0, "thick_gauge"), (1, "thin_gauge")] {
            if active.contains(&id) {
                task.gauge_runs[k] = ScanRun::seeded(true);
            }
        }
        for (k, id) in [(0, "inner_margins"), (1, "outer_margins")] {
            task.margins_low[k] = active.contains(&id);
        }
    }
    let first = Arc::new(task.build_snapshot());
    let (snap_tx, snap_rx) = watch::channel(first);
    task.snapshot = snap_tx;
    let scaling = task.cfg.cascade.inner.scaling;
    let inner_line = super::margins::InnerLine {
        transport_m: task.cfg.drum_to_gauge1_m(),
        nominal: OperatingPoint { thick_um: scaling.pv_nominal, speed_m_per_min: scaling.out_nominal },
    };
    let margins =
        tokio::spawn(super::margins::run(snap_rx.clone(), margins_tx, MARGINS_EVERY, inner_line, shutdown.clone()));
    let handle = RuntimeHandle { commands: cmd_tx, snapshot: snap_rx, live, profiles };
    // The margins task is the control task's helper: it ends with it (on the same shutdown, or
    // when the control task's channels close), and the one handle waits for both.
    let join = tokio::spawn(async move {
        task.run(cmd_rx, shutdown).await;
        let _ = margins.await;
    });
    (handle, timing, join)
}

pub(crate) fn empty_snapshot() -> Snapshot {
    let lp = LoopSnapshot {
        mode: Mode::Man,
        permitted_modes: Vec::new(),
        refused_modes: Vec::new(),
        pv: None,
        pv_quality: Quality::None,
        pv_rejection: None,
        pv_t_ms: None,
        sp: 0.0,
        ramp: None,
        working_sp: 0.0,
        out: 0.0,
        manual_target: None,
        saturated: Saturation::None,
        sp_min: 0.0,
        sp_max: 0.0,
        out_min: 0.0,
        out_max: 0.0,
        out_rate_max: 0.0,
        sample_s: 0.0,
        tuning: GpcTuning::PAPER_INNER,
        pi: PiTuning { kc: 0.0, ti_s: 1.0 },
        model: ModelSnapshot {
            a: Vec::new(),
            b: Vec::new(),
            delay: 0,
            gain: None,
            source: "configured",
            last_update_ms: None,
            identification: false,
            identification_on_gpc: None,
            beta_min: 0.0,
            beta: 1.0,
            updates: 0,
            last_rejection: None,
            last_skip: None,
            checks: crate::control::rls::ModelChecks {
                gain_sign: crate::control::rls::GainSign::Any,
                gain_min_abs: 0.0,
                gain_max_abs: 1.0,
                pole_radius_max: 1.0,
                inverse_response_max: 0.0,
            },
        },
        margins: None,
        performance: PerformanceStatus { benchmark: None, collected: 0, needed: 0, settling: 0, unavailable: None },
    };
    Snapshot {
        t_ms: 0,
        tick: 0,
        speedup: 1.0,
        algorithm: Algorithm::Gpc,
        line: LineSnapshot {
            kind: "sim",
            speed_m_per_min: None,
            applied_m_per_min: None,
            ready: false,
            fault: None,
            silent: false,
            throughput_kg_per_h: None,
            thin_true_um: None,
            stretch_ratios: None,
            bus: None,
        },
        outer: lp.clone(),
        inner: lp,
        alarms: Vec::new(),
        shelved: Vec::new(),
        commissioning: Commissioning { step: "step1", inner_identified: false, outer_identified: false },
        disturbances: None,
        excitation: None,
        grade: None,
        timing: Timing::default(),
    }
}

impl Task {
    fn cascade(&self) -> &Cascade {
        match self.station.controller() {
            Controller::Cascade(c) => c,
            // The server only ever builds a cascade station.
            Controller::Single(_) => unreachable!("the control task runs a cascade"),
        }
    }
    fn cascade_mut(&mut self) -> &mut Cascade {
        match self.station.controller_mut() {
            Controller::Cascade(c) => c,
            Controller::Single(_) => unreachable!("the control task runs a cascade"),
        }
    }

    fn now_ms(&self) -> i64 {
        self.settings.start_ms + (self.line_s * 1000.0).round() as i64
    }

    async fn run(mut self, mut commands: mpsc::Receiver<Command>, mut shutdown: watch::Receiver<bool>) {
        let period = Duration::from_secs_f64(self.cfg.cascade.inner_period_s / self.settings.speedup);
        let mut interval = tokio::time::interval_at(tokio::time::Instant::now() + period, period);
        interval.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
        // The last grid point (a tick's deadline, `start + k · period`) line time has reached, on
        // tokio's clock, so tests on paused time see the same gaps the loop would in real time.
        let mut grid: Option<tokio::time::Instant> = None;
        self.record_event(EventRecord::started(self.now_ms()));
        if let Some(scans) = self.line.scan_signal() {
            self.run_on_scans(scans, period, commands, shutdown).await;
            return;
        }
        loop {
            tokio::select! {
                // The tick first: a stream of commands must not delay control.
                biased;
                _ = shutdown.changed() => break,
                due = interval.tick() => {
                    let now = tokio::time::Instant::now();
                    let work = Instant::now();
                    let Some((periods, jitter_ms)) = grid_periods(&mut grid, due, now, period) else {
                        // A tick for a grid point line time has passed already (a catch-up tick).
                        continue;
                    };
                    let skipped = periods - 1;
                    self.note_tick_timing(Some(jitter_ms), skipped);
                    self.step(self.cfg.cascade.inner_period_s * periods as f64, skipped);
                    self.note_work(work.elapsed().as_secs_f64() * 1000.0);
                }
                cmd = commands.recv() => match cmd {
                    Some(cmd) => self.handle(cmd),
                    None => break,
                },
            }
        }
        self.finish().await;
    }

    /// The loop for a line with its own clock: a tick follows each gauge-1 scan (after a short
    /// grace so the other gauge's scan of the same instant is in too); when a scan is a whole
    /// period late the loop ticks anyway, so a silent gauge is seen as stale and held.
    async fn run_on_scans(
        mut self,
        mut scans: watch::Receiver<u64>,
        period: Duration,
        mut commands: mpsc::Receiver<Command>,
        mut shutdown: watch::Receiver<bool>,
    ) {
        let grace = (period / 20).min(Duration::from_millis(20));
        let mut last = tokio::time::Instant::now();
        // Between scans (15 s apart in real time) the line is told the task is alive, or its
        // command sender would fall silent and the drive's watchdog trip.
        let mut keepalive = tokio::time::interval(Duration::from_millis(250));
        keepalive.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
        let mut seen_scans = *scans.borrow_and_update();
        // Whether the last tick was on a scan: the gap from the task's start, or from a tick on
        // the deadline, to a scan is the gauge's phase, not the loop's jitter.
        let mut last_on_scan = false;
        loop {
            let deadline = last + 2 * period;
            let on_scan = tokio::select! {
                biased;
                _ = shutdown.changed() => break,
                _ = keepalive.tick() => {
                    self.line.keepalive();
                    continue;
                }
                r = scans.changed() => {
                    if r.is_err() { break; }
                    true
                }
                _ = tokio::time::sleep_until(deadline) => false,
                cmd = commands.recv() => {
                    match cmd {
                        Some(cmd) => self.handle(cmd),
                        None => break,
                    }
                    continue;
                }
            };
            if on_scan && last_on_scan && tokio::time::Instant::now().duration_since(last) < period / 2 {
                // Too soon after the last scan's tick for a sample of the loops: counted, and
                // taken at the next tick (it is not a scan the loop was too late for). After a
                // tick on the deadline the gauge's next scan comes at a phase of its own.
                seen_scans = *scans.borrow_and_update();
                self.count_early_scans(1);
                continue;
            }
            // The scans up to the one this tick is on; those that come in the grace after it are
            // a burst (a gauge resending), early, not scans the loop was late for.
            let woke_on = on_scan.then(|| *scans.borrow_and_update());
            if on_scan {
                tokio::time::sleep(grace).await;
            }
            let now = tokio::time::Instant::now();
            let work = Instant::now();
            // Scans the loop was too late to tick on (it was busy or stalled while more than one
            // came): skipped ticks, as on the timer's path. A scan that does not come is the
            // gauge's alarm, not the loop's: the tick on the deadline skipped nothing.
            let n = *scans.borrow_and_update();
            let upto = woke_on.unwrap_or(n);
            let skipped = upto.wrapping_sub(seen_scans).saturating_sub(1);
            self.count_early_scans(n.wrapping_sub(upto));
            seen_scans = n;
            let gap = now.duration_since(last).as_secs_f64();
            let jitter_ms = (gap - period.as_secs_f64() * (skipped + 1) as f64).abs() * 1000.0;
            last = now;
            // A tick on the deadline is a scan that did not come: the gauge's lateness, not
            // the loop's jitter; jitter is between two ticks on scans.
            let measured = on_scan && last_on_scan;
            last_on_scan = on_scan;
            self.note_tick_timing(measured.then_some(jitter_ms), skipped);
            // Line time is the clock's, whatever the gauge's pace: a missed scan or a scan period
            // a little off the configured one must not make every timestamp drift.
            self.step(gap * self.settings.speedup, skipped);
            self.note_work(work.elapsed().as_secs_f64() * 1000.0);
        }
        self.finish().await;
    }

    /// Records the timing of the tick about to run (so its snapshot counts it); `jitter_ms`
    /// `None`: the tick says nothing of the loop's jitter.
    fn note_tick_timing(&mut self, jitter_ms: Option<f64>, skipped: u64) {
        if let Some(j) = jitter_ms {
            if self.jitters.len() == 1000 {
                self.jitters.pop_front();
            }
            self.jitters.push_back(j);
        }
        // The 99th percentile by selection (O(n)) in a reused buffer (none before a first jitter).
        let buf = &mut self.jitter_scratch;
        buf.clear();
        buf.extend(self.jitters.iter().copied());
        let n = buf.len();
        let k = ((n as f64 * 0.99).ceil() as usize).saturating_sub(1).min(n.saturating_sub(1));
        let p99 = (n > 0).then(|| *buf.select_nth_unstable_by(k, f64::total_cmp).1);
        if let Ok(mut t) = self.timing.lock() {
            t.ticks = self.tick + 1;
            t.overruns += skipped;
            if let (Some(j), Some(p99)) = (jitter_ms, p99) {
                t.jitter_last_ms = j;
                t.jitter_max_ms = t.jitter_max_ms.max(j);
                t.jitter_p99_ms = p99;
            }
        }
    }

    /// Counts `n` scans that came too soon for a tick of their own (`Timing::early_scans`).
    fn count_early_scans(&mut self, n: u64) {
        if n > 0
            && let Ok(mut t) = self.timing.lock()
        {
            t.early_scans += n;
        }
    }

    /// Records how long a tick's work took (its own snapshot was published before the end of it:
    /// it shows the tick before's).
    fn note_work(&mut self, work_ms: f64) {
        if let Ok(mut t) = self.timing.lock() {
            t.work_last_ms = work_ms;
        }
    }

    /// Takes the live margins computed since the last tick and judges each loop's margins alarm
    /// ([`super::margins::alarm_condition`]) on the margins of the law and tuning in force.
    /// Returns each loop's modulus margin of that law (inner, outer), for the historian: `None`
    /// while the law in force has no margins (or the loop is unstable on its model).
    fn take_margins(&mut self, t: i64) -> [Option<f64>; 2] {
        use super::margins::{Law, alarm_text, short_of};
        use crate::control::robust::Guideline;
        while let Ok(r) = self.margins_rx.try_recv() {
            let k = usize::from(r.lp == LoopId::Outer);
            self.margins[k] = r.margins;
        }
        let strict = Guideline::USUAL.tightened(CLEAR_FACTOR);
        let mut modulus = [None; 2];
        for (k, id, alarm) in [(0, LoopId::Inner, "inner_margins"), (1, LoopId::Outer, "outer_margins")] {
            let c = self.cascade();
            let law = Law::of(c.algorithm(), c.loop_config(id).tuning, *c.pi(id).tuning(), loop_period_s(c, id));
            // Margins of the law and tuning in force only: those of the tuning before a change
            // are not judged (the model may have moved a little since; identification moves
            // it every sample).
            let m = self.margins[k].as_ref().filter(|m| m.law == law);
            let was = self.margins_low[k];
            // Closed; or, held only, to be closed again by a restart's resume.
            let closed = c.modes().get(id) != Mode::Man;
            modulus[k] = m.and_then(|m| m.robustness.modulus_margin);
            let resuming = self.resume.is_some_and(|m: ModeState| m.get(id) != Mode::Man);
            let low = super::margins::alarm_condition(closed, resuming, was, m);
            self.margins_low[k] = low;
            let change = self.alarms.set(
                alarm,
                low,
                || match m {
                    Some(m) if short_of(m, Guideline::USUAL) => alarm_text(id, m, Guideline::USUAL),
                    Some(m) => alarm_text(id, m, strict),
                    None => format!("{id} loop's margins: not yet computed for the law in force"),
                },
                t,
            );
            self.publish_alarm(change);
        }
        modulus
    }

    /// One control tick, `dt` (s) of line time after the last. After `skipped` missed periods
    /// the line still advances by all of them (line time keeps up with the clock) but the
    /// controller moves once: missed ticks are never replayed back to back.
    fn step(&mut self, dt: f64, skipped: u64) {
        // A simulated line is run over a stall of at most MAX_SIM_CATCH_UP_S (the rest it stands
        // still, and says so): a process paused for an hour at a speed-up of 100 would otherwise
        // be simulated in this one tick, every step and scan of it held in memory.
        let simulated = if self.line.as_sim_mut().is_some() { dt.min(MAX_SIM_CATCH_UP_S) } else { dt };
        self.line.advance(simulated, &mut self.events);
        self.line_s += dt;
        self.tick += 1;
        let t_line = self.now_ms();
        if simulated < dt {
            let text = format!(
                "the control task was stalled for {:.0} s of line time (the process paused or the machine \
                 suspended): the simulated line ran the last {MAX_SIM_CATCH_UP_S:.0} s of it and stood still before",
                dt
            );
            self.record_event(EventRecord::system(t_line, "system", text));
        }
        for e in std::mem::take(&mut self.events) {
            self.profile_event(&e, t_line);
            self.station.ingest(&e);
        }
        self.drive_excitation();
        if skipped > 0 {
            self.cascade_mut().note_missed_samples();
        }
        let (tick, cmd) = self.station.tick();
        self.line.command(cmd);
        self.note_modes_for_benchmarks();
        // The line moved on `skipped` inner periods that no loop sample saw; the outer loop's
        // interval to its next sample is stretched by all those since its last one.
        if skipped > 0 {
            self.performance[0].missed(skipped);
            self.outer_skipped = self.outer_skipped.saturating_add(skipped);
        }
        // A shed in this tick ends the experiment now, not at the next tick (an operator could
        // put the loop back to AUTO in between).
        if let Some(x) = &self.excitation {
            let now_mode = self.cascade().modes().get(x.lp());
            if now_mode != x.mode() {
                self.end_excitation(End::ModeChanged(now_mode));
            }
        }
        let t = self.now_ms();
        // The outer loop's PV is its window mean, taken each outer sample: its time is that
        // sample's, not the latest scan's.
        let outer = self.cascade().report().outer;
        for (k, v) in [tick.thick, tick.thin].into_iter().enumerate() {
            let good = if k == 1 { outer.ran && outer.pv_good } else { matches!(v, Verdict::Good(_)) };
            if good {
                self.last_pv_ms[k] = Some(t);
            }
            self.last_verdict[k] = Some(v);
        }
        for q in &tick.quality {
            self.record_event(EventRecord::system(t, "measurement", q.to_string()));
        }
        for c in &tick.control {
            let kind = match c {
                CascadeEvent::ModeForced { .. } => {
                    self.state_dirty = true;
                    "mode"
                }
                CascadeEvent::ModelRejected { .. } | CascadeEvent::ModelUnusable { .. } => "control",
                CascadeEvent::MeasurementHeld { .. } | CascadeEvent::MeasurementRecovered { .. } => continue,
            };
            self.record_event(EventRecord::system(t, kind, c.to_string()));
        }
        if tick.drive_lost {
            // Whatever the drive is doing now, it is not the drive the loops were driving.
            self.drop_resume("the cast-drum drive was silent");
            let text = "cast-drum drive was silent: the manual drum speed is taken afresh from the drive";
            self.record_event(EventRecord::system(t, "control", text));
            self.state_dirty = true;
        }
        self.try_resume(tick.drive.is_none_or(|d| d.ready));
        self.note_ramp_ends(t);
        self.check_grade(t);
        // The two loops' reports (copies): the report's events were handled, and cloning them
        // would allocate their reserved room every tick.
        let r = {
            let rep = self.cascade().report();
            TickLoops { inner: rep.inner, outer: rep.outer }
        };
        // From each loop's move to its measurement (the outer move goes through the inner loop).
        let (inner_delay, outer_model_delay) =
            (self.cascade().gpc(LoopId::Inner).model().delay(), self.cascade().gpc(LoopId::Outer).model().delay());
        let per_outer = self.cascade().samples_per_outer().max(1);
        let delays = [inner_delay, super::performance::outer_delay(outer_model_delay, inner_delay, per_outer)];
        // A window started again waits out the delay and the prediction horizon.
        let settle = [LoopId::Inner, LoopId::Outer].map(|id| self.cascade().gpc(id).tuning().n2);
        let settle = [delays[0] + settle[0], delays[1] + settle[1]];
        if r.outer.ran && self.outer_skipped > 0 {
            // One missed outer sample per M inner periods skipped, or part of M.
            self.performance[1].missed(self.outer_skipped.div_ceil(per_outer as u64));
            self.outer_skipped = 0;
        }
        // Over CAS under an outer loop in MAN the outer output is the inner setpoint: while it
        // moves to the operator's target (at the outer rate limit, or clamped by narrowed
        // limits) the inner loop follows a setpoint change, not regulation.
        // (The inner loop takes the outer output of the tick before: the tick after the last
        // move too.)
        let moving =
            self.cascade().manual_output_target(LoopId::Outer).is_some_and(|to| (r.outer.out - to).abs() > 1e-9);
        let was_moving = std::mem::replace(&mut self.outer_out_moving, moving);
        if moving || was_moving {
            self.performance[0].reset();
        }
        for (k, lr) in [(0usize, &r.inner), (1, &r.outer)] {
            if lr.ran {
                let pv = lr.pv.filter(|_| lr.pv_good);
                self.performance[k].sample(lr.mode, lr.sp, lr.working_sp, pv, delays[k], settle[k]);
            }
        }
        for (k, lr) in [(0usize, &r.outer), (1, &r.inner)] {
            if lr.ident.accepted {
                self.last_model_ms[k] = Some(t);
            }
        }
        if r.outer.ran {
            // Persist each outer sample: the models and covariance move slowly.
            self.state_dirty = true;
        }
        self.evaluate_alarms(&tick, &r);
        let change =
            self.alarms.set("loop_overrun", skipped > 0, || format!("control loop late: {skipped} tick(s) skipped"), t);
        self.publish_alarm(change);
        let modulus = self.take_margins(t);
        let mode_num = |m: Mode| match m {
            Mode::Man => 0.0,
            Mode::Auto => 1.0,
            Mode::Cas => 2.0,
        };
        let drive = self.station.drive();
        let mut values: Vec<(&'static str, f64)> = Vec::with_capacity(crate::history::TAGS.len());
        if let Some(v) = r.outer.pv.filter(|_| r.outer.pv_good) {
            values.push(("outer.pv", v));
        }
        if let Some(v) = tick.thin.value() {
            values.push(("thin.scan", v));
        }
        if r.outer.ran {
            values.push(("outer.u", r.outer.u_applied));
        }
        values.push(("outer.sp", r.outer.sp));
        values.push(("outer.out", r.outer.out));
        if let Some(v) = tick.thick.value() {
            values.push(("inner.pv", v));
        }
        values.push(("inner.sp", r.inner.working_sp));
        values.push(("inner.out", r.inner.out));
        // A silent drive's figures are the last ones heard, not measurements: not logged (the
        // trend shows the gap, and identification from the history breaks there).
        if let Some(d) = drive.filter(|d| !d.silent) {
            values.push(("drive.speed", d.actual_m_per_min));
            values.push(("drive.applied", d.applied_setpoint_m_per_min));
        }
        values.push(("outer.mode", mode_num(r.outer.mode)));
        values.push(("inner.mode", mode_num(r.inner.mode)));
        if let Some(g) = r.inner.model_gain {
            values.push(("inner.gain", g));
        }
        if let Some(g) = r.outer.model_gain {
            values.push(("outer.gain", g));
        }
        for (k, tag) in [(0, "inner.harris"), (1, "outer.harris")] {
            if let Some(b) = self.performance[k].status().benchmark {
                values.push((tag, b.harris));
            }
        }
        for (k, tag) in [(0, "inner.modulus_margin"), (1, "outer.modulus_margin")] {
            if let Some(m) = modulus[k] {
                values.push((tag, m));
            }
        }
        let sample = Arc::new(Sample { t_ms: t, values });
        self.send_history(Record::Samples { t_ms: t, values: sample.values.clone() });
        let _ = self.live.send(Broadcast::Sample(sample));
        if self.state_dirty {
            self.persist();
        }
        self.publish();
    }

    /// Collects lane readings into per-gauge profiles; a completed scan publishes one.
    fn profile_event(&mut self, e: &LineEvent, t_ms: i64) {
        match *e {
            LineEvent::Lane { gauge, scan_id, lane, lanes, thickness_um, valid } => {
                let fresh = self.lane_scan[gauge as usize].replace(scan_id) != Some(scan_id);
                let acc = &mut self.lane_acc[gauge as usize];
                if acc.len() != usize::from(lanes) {
                    *acc = vec![(0.0, 0); usize::from(lanes)];
                } else if fresh {
                    acc.fill((0.0, 0));
                }
                if let (true, Some(slot)) = (valid && thickness_um.is_finite(), acc.get_mut(usize::from(lane))) {
                    slot.0 += thickness_um;
                    slot.1 += 1;
                }
            }
            LineEvent::Scan { gauge, scan_id, .. } => {
                let own = self.lane_scan[gauge as usize].take() == Some(scan_id);
                let acc = std::mem::take(&mut self.lane_acc[gauge as usize]);
                if acc.is_empty() || !own {
                    // No lanes of this scan (those of another are dropped with it).
                    self.lane_acc[gauge as usize] = vec![(0.0, 0); acc.len()];
                    return;
                }
                let lanes_um = acc.iter().map(|&(s, n)| (n > 0).then(|| s / f64::from(n))).collect();
                let p = Arc::new(Profile { gauge, t_ms, lanes_um });
                if let Ok(mut slot) = self.profiles.lock() {
                    slot[gauge as usize] = Some(p.clone());
                }
                let _ = self.live.send(Broadcast::Profile(p));
                self.lane_acc[gauge as usize] = vec![(0.0, 0); acc.len()];
            }
            LineEvent::Drive { .. } => {}
        }
    }

    /// After a restart: once both measurements are good, re-establish the saved modes in the
    /// order the mode table allows (inner AUTO → CAS, then outer AUTO), bumplessly, then the
    /// setpoint ramps that were under way.
    ///
    /// It waits for the drive's first status too. A drive that is not ready then (a CAN drive's
    /// watchdog trips while the HMI is away; one never heard is reported not ready after its
    /// timeout) would shed the loops again at once: the modes stay MAN, as after any trip, until
    /// an operator resets the drive and switches.
    fn try_resume(&mut self, ready_this_tick: bool) {
        let Some(want) = self.resume else { return };
        if self.station.drive().is_none() {
            return;
        }
        let c = self.cascade().conditions();
        // Not ready now, or at any time since the last tick (a fault that cleared meanwhile).
        if !c.line_ready || !ready_this_tick {
            // A drive just started waits for its first command (ready a moment later); one that
            // has tripped, gone silent, stays not ready for a minute, or was ready and is no
            // longer, is a drive to reset.
            let waiting = self.station.drive_waiting();
            if waiting == 0 || waiting > DRIVE_WAIT_TICKS || self.station.drive_seen_ready() {
                self.drop_resume("the cast-drum drive is not ready");
            }
            return;
        }
        if !c.inner_pv_good || (want.outer == Mode::Auto && !c.outer_pv_good) {
            // Not for ever: loops that close by themselves hours after a restart, when a gauge
            // is back from maintenance, would surprise whoever is at the line then.
            if self.tick > RESUME_WAIT_TICKS {
                self.drop_resume(&format!(
                    "the measurements were not good within {RESUME_WAIT_TICKS} control ticks of the start"
                ));
            }
            return;
        }
        let t = self.now_ms();
        let outer_man = self.resume_outer_man.take();
        let cascade = self.cascade_mut();
        let mut ok = true;
        if want.inner != Mode::Man {
            ok &= cascade.set_mode(LoopId::Inner, Mode::Auto).is_ok();
        }
        if want.inner == Mode::Cas {
            ok &= cascade.set_mode(LoopId::Inner, Mode::Cas).is_ok();
        }
        if want.outer == Mode::Auto {
            ok &= cascade.set_mode(LoopId::Outer, Mode::Auto).is_ok();
        }
        // Outer MAN over the closed cascade: its target is what it was moving to (none if it
        // is outside the limits now; the setpoint then stays where it is).
        let outer_refused =
            outer_man.and_then(|target| cascade.set_output(LoopId::Outer, target).err().map(|e| (target, e)));
        let got = cascade.modes();
        self.resume = None;
        let text = if ok {
            format!("resumed after restart: outer {:?}, inner {:?}", got.outer, got.inner)
        } else {
            format!(
                "resume after restart incomplete: wanted outer {:?} / inner {:?}, now {:?} / {:?}",
                want.outer, want.inner, got.outer, got.inner
            )
        };
        self.record_event(EventRecord::system(t, "mode", text));
        if let Some((target, e)) = outer_refused {
            let text = format!("outer manual target {target} not restored after restart ({e})");
            self.record_event(EventRecord::system(t, "control", text));
        }
        for id in [LoopId::Outer, LoopId::Inner] {
            let Some(saved) = self.resume_setpoints[slot(id)].take() else { continue };
            let c = self.cascade();
            let now = c.setpoint(id);
            // (In CAS the inner loop's own setpoint is not in force: the outer loop's output is.)
            if !c.loop_config(id).sp_tracks_pv || c.modes().get(id) != Mode::Auto || now == saved {
                continue;
            }
            let text = match self.cascade_mut().set_setpoint(id, saved) {
                Ok(()) => format!(
                    "{id} setpoint back at its saved {saved} after restart (sp_tracks_pv had set it to the measurement, {now})"
                ),
                Err(e) => format!("{id} setpoint {saved} not restored after restart ({e}); it stays at {now}"),
            };
            self.record_event(EventRecord::system(t, "control", text));
        }
        // A grade move under way goes on from the saved setpoint, at the rate confirmed; it
        // needs its loop back in AUTO.
        for id in [LoopId::Outer, LoopId::Inner] {
            let Some(r) = self.resume_ramps[slot(id)].take() else { continue };
            let from = self.cascade().setpoint(id);
            let text = match self.cascade_mut().set_setpoint_ramp(id, r.target, r.rate_per_min) {
                // (A setpoint that tracked the measurement into AUTO may be there already.)
                Ok(()) if self.cascade().ramp(id).is_none() => {
                    format!("setpoint ramp on the {id} loop to {} needs no resuming: the setpoint is there", r.target)
                }
                Ok(()) => format!(
                    "setpoint ramp on the {id} loop to {} at {}/min resumed after restart from {from}",
                    r.target, r.rate_per_min
                ),
                Err(e) => format!(
                    "setpoint ramp on the {id} loop to {} not resumed after restart ({e}); the setpoint stays at {from}",
                    r.target
                ),
            };
            self.record_event(EventRecord::system(t, "control", text));
        }
        self.state_dirty = true;
    }

    fn evaluate_alarms(&mut self, tick: &super::Tick, r: &TickLoops) {
        let t = self.now_ms();
        for (s, change) in self.alarms.expire(t) {
            let text = format!("{}: unshelved, time up (shelved by {}: {})", s.id, s.by, s.reason);
            self.record_event(EventRecord::system(t, "alarm", text));
            self.publish_alarm(change);
            self.state_dirty = true;
        }
        // An experiment is a planned deviation: its loop is judged against the base setpoint and
        // both loops with the limit widened by its amplitude.
        let (widen, base) = match (&self.excitation, self.settling) {
            (Some(x), _) => (x.status().amplitude_pct, Some((x.lp(), x.status().base_sp))),
            (None, Some((a, until))) if t < until => (a, None),
            _ => (0.0, None),
        };
        let reference = |id: LoopId, sp: f64| match base {
            Some((lp, b)) if lp == id => b,
            _ => sp,
        };
        let (thin_ref, thick_ref) =
            (reference(LoopId::Outer, r.outer.sp), reference(LoopId::Inner, r.inner.working_sp));
        let dev = |pv: Option<f64>, sp: f64| {
            pv.map(|v| {
                let d = 100.0 * (v - sp) / sp;
                d.signum() * (d.abs() - widen).max(0.0)
            })
        };
        let thin_active = self.thin_dev.update(dev(tick.thin.value(), thin_ref));
        let thick_active = self.thick_dev.update(dev(tick.thick.value(), thick_ref));
        // Only formatted when an alarm is raised.
        let running = self.excitation.is_some();
        let limit = || match (widen > 0.0, running) {
            (true, true) => format!("{} % (an excitation of ±{widen} % runs)", 1.0 + widen),
            (true, false) => format!("{} % (settling after an excitation of ±{widen} %)", 1.0 + widen),
            (false, _) => "1 %".into(),
        };
        let mut changes = Vec::new();
        let (thin_pv, thick_pv) = (tick.thin.value(), tick.thick.value());
        changes.push(self.alarms.set(
            "thin_deviation",
            thin_active,
            || super::alarms::deviation_text("thin film", thin_pv, thin_ref, 2, &limit()),
            t,
        ));
        changes.push(self.alarms.set(
            "thick_deviation",
            thick_active,
            || super::alarms::deviation_text("thick sheet", thick_pv, thick_ref, 1, &limit()),
            t,
        ));
        for (k, (id, gauge, v)) in
            [("thick_gauge", GaugeId::Thick, tick.thick), ("thin_gauge", GaugeId::Thin, tick.thin)]
                .into_iter()
                .enumerate()
        {
            let active = self.gauge_runs[k].judge(matches!(v, Verdict::Rejected(_)));
            let n = if gauge == GaugeId::Thick { 1 } else { 2 };
            // The last rejection's reason stays the alarm's text while one usable scan has not
            // cleared it (a shelf ending then shows why it was raised).
            if let Verdict::Rejected(reason) = v {
                self.gauge_text[k] = format!("gauge {n} scans not usable: {reason}");
            }
            // Cloned only where the alarm takes it (raised, or shelved): not every tick.
            let text = &self.gauge_text[k];
            changes.push(self.alarms.set(id, active, || text.clone(), t));
        }
        for (id, lid, lr) in [("inner_model", LoopId::Inner, &r.inner), ("outer_model", LoopId::Outer, &r.outer)] {
            if !self.cascade().loop_config(lid).identification {
                // Frozen (by an engineer, or on PI): no estimate is judged, so none is wrong.
                changes.push(self.alarms.set(id, false, String::new, t));
            } else if lr.ran && (lr.ident.updated || lr.ident.rejection.is_some() || lr.ident.covariance_guard) {
                // Rejected estimates and a covariance that ran into its bound (RLS diverging).
                let active = lr.ident.rejection.is_some() || lr.ident.covariance_guard;
                // Only formatted when the alarm takes it (raised, or shelved): not every update.
                let rejection = lr.ident.rejection;
                let text = move || match rejection {
                    Some(x) => format!("identified model rejected: {x}"),
                    None => "RLS covariance at its bound (estimate diverging); last good model kept".into(),
                };
                changes.push(self.alarms.set(id, active, text, t));
            }
        }
        // As this tick judged it: a fault or not-ready reported since the last tick counts even
        // if the drive is back by now (`Station::tick`).
        let drive = tick.drive;
        // A fault at once, and not ready at once once the drive has been ready; a drive not
        // ready yet since the start (a node just started, waiting for its first command) only
        // if it stays so as long as a restart waits for it.
        let drive_bad = drive
            .is_some_and(|d| d.fault.is_some() || d.silent || (!d.ready && self.station.drive_seen_ready()))
            || self.station.drive_waiting() > DRIVE_WAIT_TICKS
            || tick.drive_lost;
        changes.push(self.alarms.set(
            "drive_fault",
            drive_bad,
            || match drive {
                Some(d) if d.ready => {
                    "cast-drum drive was silent; loops shed to MAN, its speed taken afresh".to_string()
                }
                Some(d) if d.silent => {
                    "cast-drum drive silent (no status within its timeout); loops shed to MAN".into()
                }
                _ => format!("cast-drum drive not ready (fault {:?}); loops shed to MAN", drive.and_then(|d| d.fault)),
            },
            t,
        ));
        let bus = self.line.bus_stats();
        // Down now, or lost and back since the last tick (ticks follow scans over CAN, 15 s
        // apart: a gateway restarted in between is still said, and stays until acknowledged).
        let down = bus.as_ref().is_some_and(|b| b.disconnected);
        // (A reconnect ending an outage the last tick saw is no outage of its own.)
        let reconnected = bus.as_ref().is_some_and(|b| grew(&mut self.reconnects_seen, b.reconnects));
        let bounced = !self.bus_down_seen && reconnected;
        self.bus_down_seen = down;
        changes.push(self.alarms.set(
            "can_bus",
            down || bounced,
            || {
                let why = bus.as_ref().and_then(|b| b.last_error.clone()).map_or(String::new(), |w| format!(" ({w})"));
                if down {
                    format!("CAN bus connection lost{why}; reconnecting (drive and gauges unreachable)")
                } else {
                    format!(
                        "CAN bus connection was lost{why} and is back (drive and gauges were unreachable meanwhile)"
                    )
                }
            },
            t,
        ));
        // Not shed: the loops cannot take the drive back from the other sender, and MAN would
        // command the same drive all the same. Whoever finds that controller decides.
        let foreign = bus
            .as_ref()
            .is_some_and(|b| grew(&mut self.foreign_seen, b.foreign_drive_cmds) | b.drive_commanded_elsewhere);
        changes.push(self.alarms.set(
            "drive_commanded_elsewhere",
            foreign,
            || {
                "another controller sends DriveCmd on the CAN bus (counted in line.bus.foreign_drive_cmds): the \
                 drive may not follow this HMI"
                    .to_string()
            },
            t,
        ));
        let sat = r.inner.saturated != Saturation::None && r.inner.mode != Mode::Man;
        changes.push(self.alarms.set(
            "output_saturated",
            sat,
            || format!("drum speed saturated ({:?}) at {:.2} m/min", r.inner.saturated, r.inner.out),
            t,
        ));
        let failing = self.health.failing.load(Ordering::Relaxed);
        let lag_ms = match self.health.oldest_buffered_ms.load(Ordering::Relaxed) {
            0 => 0,
            oldest => t - oldest,
        };
        // A minute of real time behind (line time runs `speedup` times faster).
        let behind = failing || lag_ms as f64 > 60_000.0 * self.settings.speedup.max(1.0);
        // Records lost since the last tick (a full channel to the writer, an overflowing
        // buffer, a duplicate sample): raised then, even with the writer keeping up again, so no
        // loss goes unseen (the alarm stays until acknowledged), and held for a few ticks after
        // the last, so intermittent losses do not raise and clear it every tick.
        let dropped = self.health.dropped.load(Ordering::Relaxed);
        if grew(&mut self.history_lost_seen, dropped) {
            self.history_loss_hold = HISTORY_LOSS_HOLD_TICKS;
        } else {
            self.history_loss_hold = self.history_loss_hold.saturating_sub(1);
        }
        let losing = self.history_loss_hold > 0;
        changes.push(self.alarms.set(
            "history",
            behind || losing,
            || {
                let err = self.health.last_error.lock().map(|s| s.clone()).unwrap_or_default();
                if behind {
                    format!("history writer behind or failing ({err}); buffering, {dropped} records lost so far")
                } else if err.is_empty() {
                    format!("history records lost ({dropped} so far)")
                } else {
                    format!("history records lost ({dropped} so far; the writer's last error: {err})")
                }
            },
            t,
        ));
        for c in changes.into_iter().flatten() {
            self.publish_alarm(Some(c));
        }
        if self.alarms.take_shelf_changed() {
            self.state_dirty = true;
        }
    }

    fn publish_alarm(&mut self, change: Option<AlarmChange>) {
        let Some(c) = change else { return };
        let t = self.now_ms();
        // The state as the API names it.
        let state = if c.shelved && c.state.is_none() { "shelved" } else { AlarmState::name(c.state) };
        self.record_event(EventRecord::system(t, "alarm", format!("{}: {} ({})", c.id, state, c.message)));
        let _ = self.live.send(Broadcast::Alarm(Arc::new(c)));
        self.state_dirty = true;
    }

    fn send_history(&self, r: Record) {
        if self.history.try_send(r).is_err() {
            self.health.count_dropped(1);
        }
    }

    fn record_event(&self, e: EventRecord) {
        self.send_history(Record::Event(e.clone()));
        let _ = self.live.send(Broadcast::Event(Arc::new(e)));
    }

    fn publish(&mut self) {
        let s = Arc::new(self.build_snapshot());
        self.snapshot.send_replace(s);
    }

    /// How a request for `mode` on loop `id` is answered now (`Request::Mode`, and the
    /// snapshot's permitted and refused modes, so they agree). While an experiment runs, a
    /// change that would move its loop is judged with its base setpoint back (as its end
    /// restores it): accepted there, it ends the experiment (`Ok(Some(mode its loop goes to))`);
    /// refused there, it is refused and the experiment goes on. Any other change is judged as
    /// things are (`Ok(None)`: accepted, nothing ended).
    fn judge_mode(&self, id: LoopId, mode: Mode) -> Result<Option<Mode>, crate::control::modes::ModeError> {
        let c = self.cascade();
        let now = c.modes().request(id, mode, &c.conditions());
        let Some(x) = &self.excitation else { return now.map(|_| None) };
        let (lp, x_mode) = (x.lp(), x.mode());
        match c.modes().request(id, mode, &c.conditions_with_setpoint(lp, x.status().base_sp)) {
            Ok(tr) if tr.to.get(lp) != x_mode => Ok(Some(tr.to.get(lp))),
            Err(e) if now.as_ref().is_ok_and(|t| t.to.get(lp) != x_mode) => Err(e),
            _ => now.map(|_| None),
        }
    }

    /// What each loop (by slot) identifies on GPC: as before the switch to PI, or as configured.
    fn identification_on_gpc(&self) -> [bool; 2] {
        self.ident_before_pi.unwrap_or_else(|| self.configured_identification())
    }

    fn persist(&mut self) {
        self.state_dirty = false;
        // A state the writer's channel could not take is counted, and saved again at the next
        // tick rather than at the next change.
        if let Some(r) = self.state_record()
            && self.history.try_send(r).is_err()
        {
            self.health.count_dropped(1);
            self.state_dirty = true;
        }
    }

    /// The last records of a control task whose loop has ended: its saved state and its
    /// "stopped" event. With no next tick to save the state again, the channel is waited for
    /// (the writer still runs), for at most [`FINAL_SEND`]: a writer stuck on a locked database
    /// would hold the stop otherwise. What it cannot take is counted lost.
    async fn finish(&mut self) {
        self.end_excitation(End::Shutdown);
        self.state_dirty = false;
        let stopped = EventRecord::system(self.now_ms(), "system", "control task stopped");
        let _ = self.live.send(Broadcast::Event(Arc::new(stopped.clone())));
        for r in self.state_record().into_iter().chain([Record::Event(stopped)]) {
            if !matches!(tokio::time::timeout(FINAL_SEND, self.history.send(r)).await, Ok(Ok(()))) {
                self.health.count_dropped(1);
            }
        }
    }

    /// The saved state as a history record (`None`, with an event saying why, if it cannot be
    /// written as JSON).
    fn state_record(&mut self) -> Option<Record> {
        let c = self.cascade();
        let lp = |id: LoopId| {
            let cfg = c.loop_config(id);
            let ident = c.identifier(id);
            let rep = match id {
                LoopId::Outer => &c.report().outer,
                LoopId::Inner => &c.report().inner,
            };
            let m = c.gpc(id).model();
            PersistedLoop {
                // In CAS the inner loop follows the outer plan: resume from that setpoint, so
                // re-closing the cascade after a restart moves nothing.
                // While an experiment runs, its base: an excited setpoint is never saved.
                // Until the modes are back, a tracking loop's saved setpoint (in MAN it follows the
                // measurement meanwhile).
                sp: match (&self.excitation, self.pending_setpoint(id)) {
                    (Some(x), _) if x.lp() == id => x.status().base_sp,
                    (_, Some(saved)) => saved,
                    _ if id == LoopId::Inner => self.cascade().working_setpoint(LoopId::Inner),
                    _ => c.setpoint(id),
                },
                out: rep.out,
                // Until the modes are back, the outer target still to be restored with them.
                man_target: match self.resume_outer_man {
                    Some(t) if id == LoopId::Outer => t,
                    _ => c.manual_target(id),
                },
                tuning: cfg.tuning,
                out_min: cfg.out_min,
                out_max: cfg.out_max,
                out_rate_max: cfg.out_rate_max,
                identification: cfg.identification,
                beta_min: cfg.rls.beta_min,
                theta: ident.theta().to_vec(),
                p: ident.covariance().as_slice().to_vec(),
                model: ModelSpec { a: m.a().to_vec(), b: m.b().to_vec(), delay: m.delay() },
            }
        };
        let speed = self.station.drive().map_or(c.report().speed_cmd, |d| d.actual_m_per_min);
        let state = PersistedState {
            version: 1,
            algorithm: c.algorithm(),
            // Until a restart's resume is done, keep what was saved.
            modes: self.resume.unwrap_or(c.modes()),
            speed_m_per_min: speed,
            outer: lp(LoopId::Outer),
            inner: lp(LoopId::Inner),
            identified_ms: self.last_model_ms,
            alarms: self.alarms.saved(),
            identification_before_pi: self.ident_before_pi,
            shelved: self.alarms.shelved().to_vec(),
            loaded_ms: self.loaded_ms,
            ramps: if self.resume.is_some() {
                self.resume_ramps
            } else {
                [LoopId::Outer, LoopId::Inner].map(|id| c.ramp(id))
            },
            grade: self.grade.clone(),
            // While an experiment runs, the settling its end would bring, reckoned from its
            // planned end: a restart before then (a crash mid-experiment) comes back at the base
            // setpoint with the loop still at an excited level, and is not alarmed for it.
            settling: match &self.excitation {
                Some(x) => Some((x.status().amplitude_pct, x.status().ends_ms + self.settle_ms(x.lp()))),
                None => self.settling.filter(|&(_, until)| until > self.now_ms()),
            },
            inner_man_chosen: c.manual_target_chosen(),
        };
        match serde_json::to_string(&state) {
            Ok(json) => Some(Record::State { t_ms: self.now_ms(), json }),
            Err(e) => {
                self.record_event(EventRecord::system(self.now_ms(), "system", format!("state not saved: {e}")));
                None
            }
        }
    }

    fn build_snapshot(&self) -> Snapshot {
        let c = self.cascade();
        let r = c.report();
        let t = self.now_ms();
        let lp = |id: LoopId, k: usize| {
            let cfg = c.loop_config(id);
            let rep = match id {
                LoopId::Outer => &r.outer,
                LoopId::Inner => &r.inner,
            };
            let ident = c.identifier(id);
            let m = c.gpc(id).model();
            let slot = slot(id);
            let (quality, rejection) = match self.last_verdict[k] {
                None => (Quality::None, None),
                Some(Verdict::Good(_)) => (Quality::Good, None),
                Some(Verdict::Rejected(super::measurement::Rejection::Stale)) => (Quality::Stale, None),
                Some(Verdict::Rejected(x)) => (Quality::Bad, Some(x.to_string())),
            };
            // The outer loop shows its window mean: good only while the loop itself counts it
            // so (the last outer sample's window held enough good scans), which is also what
            // its modes go by, not as soon as gauge 2's latest scan is.
            let (quality, rejection) = match (id, quality) {
                (LoopId::Outer, Quality::Good) if !rep.pv_good && rep.pv.is_none() => (Quality::None, None),
                (LoopId::Outer, Quality::Good) if !rep.pv_good => (
                    Quality::Bad,
                    Some("gauge 2 measures again; the outer window is judged at the next outer sample".to_string()),
                ),
                _ => (quality, rejection),
            };
            let last = ident.last_report();
            // Each mode judged once, as a request would be: permitted, or refused with why.
            let (mut permitted_modes, mut refused_modes) = (Vec::new(), Vec::new());
            for &m in crate::control::modes::modes_of(id) {
                match self.judge_mode(id, m) {
                    Ok(_) => permitted_modes.push(m),
                    Err(e) => refused_modes.push(RefusedMode { mode: m, reason: e.to_string() }),
                }
            }
            LoopSnapshot {
                mode: c.modes().get(id),
                permitted_modes,
                refused_modes,
                pv: rep.pv,
                pv_quality: quality,
                pv_rejection: rejection,
                pv_t_ms: self.last_pv_ms[k],
                sp: c.setpoint(id),
                ramp: c.ramp(id),
                working_sp: c.working_setpoint(id),
                out: c.output(id),
                manual_target: c.manual_output_target(id),
                saturated: rep.saturated,
                sp_min: cfg.sp_min,
                sp_max: cfg.sp_max,
                out_min: cfg.out_min,
                out_max: cfg.out_max,
                out_rate_max: cfg.out_rate_max,
                sample_s: loop_period_s(c, id),
                tuning: cfg.tuning,
                pi: *c.pi(id).tuning(),
                model: ModelSnapshot {
                    a: m.a().to_vec(),
                    b: m.b().to_vec(),
                    delay: m.delay(),
                    gain: m.steady_state_gain(),
                    source: match (self.last_model_ms[slot], self.loaded_ms[slot]) {
                        (None, _) => "configured",
                        (Some(t), Some(l)) if l >= t => "loaded",
                        (Some(_), _) => "identified",
                    },
                    last_update_ms: self.last_model_ms[slot],
                    identification: cfg.identification,
                    identification_on_gpc: (c.algorithm() == Algorithm::Pi).then(|| self.identification_on_gpc()[slot]),
                    beta_min: cfg.rls.beta_min,
                    beta: last.beta,
                    updates: ident.updates(),
                    last_rejection: last.rejection.map(|x| x.to_string()),
                    last_skip: last.skipped,
                    checks: cfg.checks,
                },
                margins: self.margins[k].clone(),
                performance: self.performance[k].status(),
            }
        };
        // Verdict (and benchmark) slots: 0 = thick (inner), 1 = thin (outer).
        let outer = lp(LoopId::Outer, 1);
        let inner = lp(LoopId::Inner, 0);
        let drive = self.station.drive();
        let sim = self.line.as_sim();
        let modes = c.modes();
        let step = match (modes.inner, modes.outer) {
            (Mode::Cas, Mode::Auto) if self.last_model_ms[0].is_some() => "done",
            (Mode::Cas, _) => "step2",
            _ => "step1",
        };
        Snapshot {
            t_ms: t,
            tick: self.tick,
            speedup: self.settings.speedup,
            algorithm: c.algorithm(),
            line: LineSnapshot {
                kind: self.line.kind(),
                speed_m_per_min: drive.map(|d| d.actual_m_per_min),
                applied_m_per_min: drive.map(|d| d.applied_setpoint_m_per_min),
                ready: drive.is_some_and(|d| d.ready),
                fault: drive.and_then(|d| d.fault),
                silent: drive.is_some_and(|d| d.silent),
                throughput_kg_per_h: sim.map(|s| s.throughput_kg_per_h()),
                thin_true_um: sim.map(|s| s.thin_at_gauge_um()),
                bus: self.line.bus_stats(),
                stretch_ratios: sim.map(|s| {
                    let (c, d) = (s.config(), s.disturbances());
                    [c.md_ratio * (1.0 + d.md_stretch_pct / 100.0), c.td_ratio * (1.0 + d.td_stretch_pct / 100.0)]
                }),
            },
            outer,
            inner,
            alarms: self.alarms.list().to_vec(),
            shelved: self.alarms.shelved().to_vec(),
            commissioning: Commissioning {
                step,
                inner_identified: self.last_model_ms[1].is_some(),
                outer_identified: self.last_model_ms[0].is_some(),
            },
            disturbances: sim.map(|s| s.disturbances().clone()),
            excitation: self.excitation.as_ref().map(|x| *x.status()),
            grade: self.grade.clone(),
            timing: self.timing.lock().map(|t| *t).unwrap_or_default(),
        }
    }

    fn handle(&mut self, cmd: Command) {
        let t = self.now_ms();
        let (action, old, new, result) = self.apply(&cmd.user, &cmd.request);
        let result_text = match &result {
            Ok(()) => "ok".to_string(),
            Err(e) => format!("rejected: {e}"),
        };
        let message = match &result {
            Ok(()) => format!("{} set {action}: {old} → {new}", cmd.user),
            Err(e) => format!("{} asked {action} = {new}: rejected ({e})", cmd.user),
        };
        self.record_event(EventRecord {
            id: 0,
            t_ms: t,
            kind: "operator".into(),
            user: Some(cmd.user.clone()),
            action: Some(action),
            old: Some(old),
            new: Some(new),
            result: Some(result_text),
            message,
        });
        self.note_ramp_ends(t);
        self.check_grade(t + AFTER_TICK_MS);
        self.note_modes_for_benchmarks();
        if result.is_ok() || self.state_dirty {
            self.persist();
        }
        self.publish();
        let reply = result.map(|()| self.snapshot.borrow().clone());
        let _ = cmd.reply.send(reply);
    }

    /// Applies a request: `(action, old, new, result)` for the audit trail.
    fn apply(&mut self, user: &str, req: &Request) -> (String, String, String, Result<(), CommandError>) {
        let t = self.now_ms();
        match req {
            Request::Mode(id, mode) => {
                let old = format!("{:?}", self.cascade().modes().get(*id)).to_uppercase();
                // An experiment ends *before* its loop changes mode, while the base setpoint can
                // still be restored (in CAS the local setpoint would be refused, and the transition
                // would carry the excited value into the cascade).
                // Tried first on a copy with the base setpoint back (as the end of the
                // experiment restores it): accepted there and moving the excited loop, the
                // experiment ends and the change is made; refused there while it would move that
                // loop, it is refused and the experiment goes on, not ended for nothing.
                // (`judge_mode`, which the snapshot's permitted and refused modes come from too.)
                let r = match self.judge_mode(*id, *mode) {
                    Err(e) => Err(CommandError::from_cascade(&e.into())),
                    Ok(ends) => {
                        if let Some(to) = ends {
                            self.end_excitation(End::ModeChanged(to));
                        }
                        self.cascade_mut().set_mode(*id, *mode).map_err(|e| CommandError::from_cascade(&e))
                    }
                };
                let mut new = format!("{mode:?}").to_uppercase();
                if let Ok(tr) = &r {
                    self.drop_resume("an operator changed a mode first");
                    // The other loop moved too (the cascade opened under an outer AUTO): in the
                    // audit row and as a mode event, as a shed's forced changes are.
                    if tr.outer_forced_man {
                        new = format!("{new} (outer loop forced AUTO → MAN)");
                        let forced = CascadeEvent::ModeForced {
                            loop_id: LoopId::Outer,
                            from: tr.from.outer,
                            to: tr.to.outer,
                            reason: "the cascade opened",
                        };
                        self.record_event(EventRecord::system(t, "mode", forced.to_string()));
                    }
                    // The cascade closed under an outer loop in MAN: the thick-sheet setpoint is
                    // now the outer output, taken over from where the inner setpoint was (a grade
                    // ramp cut half-way leaves it there). Not the grade's: the grade ends.
                    let c = self.cascade();
                    let handed = c.manual_target(LoopId::Outer);
                    let over_cas = tr.to.inner == Mode::Cas && tr.to.outer == Mode::Man && tr.from.inner != Mode::Cas;
                    if over_cas && self.grade.as_ref().is_some_and(|g| g.thick_um != handed) {
                        let why = format!("the cascade closed with the thick-sheet setpoint at {handed}");
                        self.end_grade_by_operator(t, why, user, &mut new);
                    }
                }
                (format!("{id}.mode"), old, new, r.map(|_| ()))
            }
            Request::Setpoint(id, v, ramp) => {
                let old = match self.cascade().ramp(*id) {
                    Some(r) => {
                        format!("{} (ramp to {} at {}/min)", self.cascade().setpoint(*id), r.target, r.rate_per_min)
                    }
                    None => format!("{}", self.cascade().setpoint(*id)),
                };
                let experiment = self.no_experiment_on(*id);
                // A setpoint that follows the measurement in MAN would be replaced at once (the
                // inner loop) or on going to AUTO (the outer): refused, not accepted and lost.
                let c = self.cascade();
                let tracks = c.modes().get(*id) == Mode::Man && c.loop_config(*id).sp_tracks_pv;
                let r = match ramp {
                    _ if tracks => Err(CommandError::new(
                        "wrong_mode",
                        format!(
                            "the {id} loop is in MAN with sp_tracks_pv: its setpoint follows the measurement; put \
                             it in AUTO to set one"
                        ),
                        Some("mode"),
                    )),
                    None => self.cascade_mut().set_setpoint(*id, *v).map_err(|e| CommandError::from_cascade(&e)),
                    // The experiment moves the setpoint each sample: a ramp waits for its end.
                    Some(rate) => experiment.clone().and_then(|()| {
                        self.cascade_mut().set_setpoint_ramp(*id, *v, *rate).map_err(|e| CommandError::from_cascade(&e))
                    }),
                };
                let mut new = match ramp {
                    Some(rate) => format!("{v} (ramp at {rate}/min)"),
                    None => format!("{v}"),
                };
                if r.is_ok() {
                    if experiment.is_err() {
                        self.end_excitation(End::SetpointChanged);
                    }
                    self.drop_resume_ramp(*id, "an operator set the setpoint first");
                    if *id == LoopId::Inner {
                        // The thick sheet set by hand: the saved outer target (over CAS) would
                        // take it back at the resume.
                        self.drop_resume_outer_man("an operator set the inner setpoint first");
                    }
                    // A setpoint set by hand: the grade's setpoints are no longer what runs
                    // (unless it is the grade's own for this loop).
                    let own = self.grade.as_ref().map(|g| match id {
                        LoopId::Outer => g.thin_um,
                        LoopId::Inner => g.thick_um,
                    });
                    if own != Some(*v) {
                        let why = format!("the {id} setpoint set by hand to {v}");
                        self.end_grade_by_operator(t, why, user, &mut new);
                    }
                }
                (format!("{id}.setpoint"), old, new, r)
            }
            Request::Output(id, v) => {
                // What the snapshot shows (a command since the last tick included).
                let old = format!("{}", self.cascade().output(*id));
                let r = self.cascade_mut().set_output(*id, *v).map_err(|e| CommandError::from_cascade(&e));
                let mut new = format!("{v}");
                if r.is_ok() {
                    // The operator has taken the output by hand: the saved modes would override it.
                    self.drop_resume(&format!("an operator set the {id} output first"));
                    // The outer output (MAN over CAS) is the thick-sheet setpoint: set by hand,
                    // it is no longer the grade's (unless it is the grade's own).
                    if *id == LoopId::Outer {
                        if self.grade.as_ref().is_some_and(|g| g.thick_um != *v) {
                            let why = format!("the outer output (the thick-sheet setpoint) set by hand to {v}");
                            self.end_grade_by_operator(t, why, user, &mut new);
                        }
                        // Over CAS it steps the inner loop's setpoint: not regulation, for the
                        // inner benchmark, any more than a setpoint of its own.
                        if self.cascade().modes().inner == Mode::Cas {
                            self.performance[0].reset();
                        }
                    }
                }
                (format!("{id}.output"), old, new, r)
            }
            Request::Tuning(id, tr) => {
                let cfg = self.cascade().loop_config(*id).clone();
                let old = format!(
                    "N1={} N2={} Nu={} λ={} out=[{}, {}] rate={}",
                    cfg.tuning.n1,
                    cfg.tuning.n2,
                    cfg.tuning.nu,
                    cfg.tuning.lambda,
                    cfg.out_min,
                    cfg.out_max,
                    cfg.out_rate_max
                );
                let tuning = GpcTuning {
                    n1: tr.n1.unwrap_or(cfg.tuning.n1),
                    n2: tr.n2.unwrap_or(cfg.tuning.n2),
                    nu: tr.nu.unwrap_or(cfg.tuning.nu),
                    lambda: tr.lambda.unwrap_or(cfg.tuning.lambda),
                    alpha: cfg.tuning.alpha,
                };
                let (lo, hi, rate) = (
                    tr.out_min.unwrap_or(cfg.out_min),
                    tr.out_max.unwrap_or(cfg.out_max),
                    tr.out_rate_max.unwrap_or(cfg.out_rate_max),
                );
                let new = format!(
                    "N1={} N2={} Nu={} λ={} out=[{lo}, {hi}] rate={rate}",
                    tuning.n1, tuning.n2, tuning.nu, tuning.lambda
                );
                // The configuration's limits are the plant's: the API narrows within them (a
                // restart keeps saved limits within them too, `build_cascade`).
                let envelope = limits_envelope(&self.cfg, *id);
                let outside =
                    [("out_min", lo < envelope.0), ("out_max", hi > envelope.1), ("out_rate_max", rate > envelope.2)]
                        .into_iter()
                        .find(|(_, out)| *out)
                        .map(|(field, _)| {
                            CommandError::new(
                                "invalid",
                                format!(
                                    "outside the configured limits of the {id} loop ([{}, {}], rate ≤ {}; the \
                                 configuration file's cascade.{id}.out_*): narrow within them",
                                    envelope.0, envelope.1, envelope.2
                                ),
                                Some(field),
                            )
                        });
                // Both or neither: try on a copy first so a bad limit leaves the tuning untouched.
                let mut trial = self.cascade().clone();
                let r = match outside {
                    Some(e) => Err(e),
                    None => {
                        trial.set_tuning(*id, tuning).and_then(|()| trial.set_limits(*id, lo, hi, rate)).map_err(|e| {
                            let mut c = CommandError::from_cascade(&e);
                            // Limits in the wrong order are named by the bound the request moved.
                            if c.field.as_deref() == Some("out_max") && lo >= hi && tr.out_max.is_none() {
                                c.field = Some("out_min".into());
                            }
                            // So are horizons out of order (N1 ≤ N2, Nu ≤ N2 − N1 + 1): one
                            // the request did not send is named by one of the others it did.
                            let sent = |f: &str| match f {
                                "n1" => tr.n1.is_some(),
                                "n2" => tr.n2.is_some(),
                                "nu" => tr.nu.is_some(),
                                _ => true,
                            };
                            let related: &[&str] = match c.field.as_deref() {
                                Some("n2") => &["n2", "n1"],
                                Some("nu") => &["nu", "n2", "n1"],
                                _ => &[],
                            };
                            if related.first().is_some_and(|f| !sent(f))
                                && let Some(moved) = related.iter().find(|f| sent(f))
                            {
                                c.field = Some((*moved).to_string());
                            }
                            c
                        })
                    }
                };
                let mut new = new;
                if r.is_ok() {
                    let before = self.cascade().manual_target(*id);
                    *self.cascade_mut() = trial;
                    // Another controller from now: the benchmark judges the new tuning alone.
                    // On the PI backup only the limits reach the running controller.
                    let limits_changed = (lo, hi, rate) != (cfg.out_min, cfg.out_max, cfg.out_rate_max);
                    let gpc_changed = tuning != cfg.tuning && self.cascade().algorithm() == Algorithm::Gpc;
                    if limits_changed || gpc_changed {
                        self.performance[perf_index(*id)].reset();
                    }
                    let after = self.cascade().manual_target(*id);
                    if after != before && self.cascade().manual_output_target(*id).is_some() {
                        new.push_str(&format!("; manual output target {before} clamped to {after}"));
                        // Over CAS the outer output is the thick-sheet setpoint: no longer the grade's.
                        let m = self.cascade().modes();
                        let off_grade = self.grade.as_ref().is_some_and(|g| g.thick_um != after);
                        if *id == LoopId::Outer && m.inner == Mode::Cas && m.outer == Mode::Man && off_grade {
                            let why = format!("the outer output (the thick-sheet setpoint) clamped to {after}");
                            self.end_grade_by_operator(t, why, user, &mut new);
                        }
                    }
                }
                (format!("{id}.tuning"), old, new, r)
            }
            Request::Identification { lp, enabled, beta_min, reset } => {
                let cfg = self.cascade().loop_config(*lp).clone();
                // On PI identification stays frozen (the PI was tuned from the model at the
                // switch, and an estimate would reach no controller): `enabled` is what the loop
                // does back on GPC, and old → new says that.
                let on_pi = self.cascade().algorithm() == Algorithm::Pi;
                let (was, back) = if on_pi {
                    let before = self.identification_on_gpc();
                    (before[slot(*lp)], " (back on GPC)")
                } else {
                    (cfg.identification, "")
                };
                let old = format!("enabled={was}{back} beta_min={}", cfg.rls.beta_min);
                let new = format!(
                    "enabled={}{back} beta_min={} reset={reset}",
                    enabled.unwrap_or(was),
                    beta_min.unwrap_or(cfg.rls.beta_min)
                );
                let mut trial = self.cascade().clone();
                let now = if on_pi { None } else { *enabled };
                let r =
                    trial.set_identification(*lp, now, *beta_min, *reset).map_err(|e| CommandError::from_cascade(&e));
                if r.is_ok() {
                    *self.cascade_mut() = trial;
                    // Asked for while on PI: what the loop does back on GPC.
                    if let (Some(on), Algorithm::Pi) = (enabled, self.cascade().algorithm()) {
                        let configured = self.configured_identification();
                        self.ident_before_pi.get_or_insert(configured)[slot(*lp)] = *on;
                    }
                    self.end_excitation_unless_identifying();
                }
                (format!("{lp}.identification"), old, new, r)
            }
            Request::Disturbances(d) => {
                let new = serde_json::to_string(d).unwrap_or_default();
                let Some(sim) = self.line.as_sim_mut() else {
                    return (
                        "sim.disturbances".into(),
                        String::new(),
                        new,
                        Err(CommandError::new("not_simulated", "the line is not simulated", None)),
                    );
                };
                let old = serde_json::to_string(sim.disturbances()).unwrap_or_default();
                let r =
                    sim.set_disturbances(d.clone()).map_err(|e| CommandError::new("invalid", e.message, Some(e.field)));
                ("sim.disturbances".into(), old, new, r)
            }
            Request::DriveReset => {
                // Nor to a drive the control task has not heard yet (its first tick is still to
                // come; on a CAN line, the first tick after the drive's first status or its
                // timeout): it may be running, ready.
                if self.station.drive().is_none() {
                    let e = CommandError::new(
                        "wrong_state",
                        "no status of the drive has been taken in yet (none since the start: the first control \
                         tick is still to come; on a CAN line, the first after the drive is heard or its timeout \
                         passes): wait for it, then reset the drive if it is not ready",
                        Some("drive"),
                    );
                    return ("drive.reset".into(), "not heard yet".into(), "enable edge".into(), Err(e));
                }
                // Nothing is sent to a drive silent past its timeout: its Enable edge would be
                // lost, and the reset reported as done.
                if self.station.drive().is_some_and(|d| d.silent) {
                    let e = CommandError::new(
                        "wrong_state",
                        "the drive sends no status (silent past its timeout), so no command reaches it: check its \
                         power and the bus; reset it once it is heard again",
                        Some("drive"),
                    );
                    return ("drive.reset".into(), "silent".into(), "enable edge".into(), Err(e));
                }
                // A ready drive has nothing to reset, and the edge (Enable off, then on) would take
                // it out of operation for a moment: the loops would be shed for a dropout.
                if self.station.drive().is_some_and(|d| d.ready && d.fault.is_none()) {
                    let e = CommandError::new(
                        "wrong_state",
                        "the drive is ready: nothing to reset (the Enable edge would drop it out for a moment)",
                        Some("drive"),
                    );
                    return ("drive.reset".into(), "ready".into(), "enable edge".into(), Err(e));
                }
                // On the simulator the reset also changes a disturbance setting: said here, as a
                // `sim.disturbances` request would say it.
                let trip = crate::plant::disturbance::DriveFault::Trip;
                let clears = self.line.as_sim().is_some_and(|s| s.disturbances().drive == trip);
                self.line.reset_drive();
                let ready = self.station.drive().is_some_and(|d| d.ready);
                let new = if clears { "enable edge; the simulated trip cleared (drive: none)" } else { "enable edge" };
                ("drive.reset".into(), if ready { "ready" } else { "not ready" }.into(), new.into(), Ok(()))
            }
            Request::AckAlarm(id) => {
                let before = self.alarms.list().iter().find(|a| a.id == id.as_str()).map(|a| a.state);
                let (new, res) = match self.alarms.ack(id, t) {
                    Ok(change) => {
                        let new = AlarmState::name(change.state).to_string();
                        // In the alarm journal too: acknowledging a cleared alarm ends it.
                        self.publish_alarm(Some(change));
                        (new, Ok(()))
                    }
                    Err(e @ super::alarms::AckError::Unknown(_)) => {
                        (String::new(), Err(CommandError::new("not_found", e.to_string(), Some("id"))))
                    }
                    Err(e) => (String::new(), Err(CommandError::new("wrong_state", e.to_string(), Some("id")))),
                };
                (
                    format!("alarm.{}.ack", crate::history::quote(id, super::alarms::ID_SHOWN_CHARS)),
                    AlarmState::name(before).into(),
                    new,
                    res,
                )
            }
            Request::Shelve { id, minutes, reason } => {
                let old = self.shelf_text(id);
                let r = match self.alarms.shelve(id, user, reason, *minutes, t) {
                    Ok(change) => {
                        if let Some(c) = change {
                            self.publish_alarm(Some(c));
                        }
                        self.state_dirty = true;
                        Ok(())
                    }
                    Err(e) => Err(shelve_error(e)),
                };
                // The reason as asked, cut to the longest allowed (a refused one may be any size).
                let reason = crate::history::quote(reason.trim(), super::alarms::MAX_REASON_CHARS);
                (
                    format!("alarm.{}.shelve", crate::history::quote(id, super::alarms::ID_SHOWN_CHARS)),
                    old,
                    format!("shelved for {minutes} min: {reason}"),
                    r,
                )
            }
            Request::LoadModel(id, spec) => {
                // Cut as any request's text: a model that fits the orders is shorter (at most 17
                // coefficients), a refused one may be any size.
                let text = |a: &[f64], b: &[f64], d: usize| {
                    crate::history::quote(&format!("A={a:?} B={b:?} d={d}"), 1000).into_owned()
                };
                let m = self.cascade().gpc(*id).model();
                let old = text(m.a(), m.b(), m.delay());
                let mut new = text(&spec.a, &spec.b, spec.delay);
                // An experiment identifies this loop now: the loaded model would be overwritten.
                let r = self.no_experiment_on(*id).and_then(|()| {
                    self.cascade_mut().load_model(*id, spec).map_err(|e| CommandError::from_cascade(&e))
                });
                if r.is_ok() {
                    self.last_model_ms[slot(*id)] = Some(t);
                    self.loaded_ms[slot(*id)] = Some(t);
                    // The controller is designed (GPC) or tuned (PI) afresh from it: the benchmark
                    // window starts with it, as at a change of algorithm.
                    self.performance[perf_index(*id)].reset();
                    if self.cascade().algorithm() == Algorithm::Pi {
                        let p = self.cascade().pi(*id).tuning();
                        new.push_str(&format!(" (PI re-tuned: kc={:.4} ti_s={:.1})", p.kc, p.ti_s));
                    }
                }
                (format!("{id}.model"), old, new, r)
            }
            Request::Grade(g) => {
                let (thin, thick) =
                    (self.cascade().setpoint(LoopId::Outer), self.cascade().working_setpoint(LoopId::Inner));
                let old = match &self.grade {
                    Some(was) => format!("grade {} (thin {thin}, thick {thick})", was.name),
                    None => format!("no grade (thin {thin}, thick {thick})"),
                };
                let mut detail = g.setpoints_text();
                let r = self.apply_grade(g).map(|did| detail.push_str(&format!(" ({did})")));
                let new = format!("grade {}: {detail}", g.name);
                if r.is_ok() {
                    // (No restart resume is pending: `apply_grade` refuses then.)
                    self.end_grade(t + AFTER_TICK_MS, format!("replaced by grade {}", g.name), Some(user));
                    self.grade = Some(AppliedGrade {
                        name: g.name.clone(),
                        thin_um: g.thin_um,
                        thick_um: g.thick_um,
                        ramp_per_min: g.ramp_per_min,
                        applied_ms: t,
                        by: user.to_string(),
                    });
                    let by = GradeChange::InForce { name: &g.name, by: user };
                    self.record_event(grade_event(t + AFTER_TICK_MS, by, format!("{detail}, applied by {user}")));
                }
                ("grade".into(), old, new, r)
            }
            Request::Unshelve(id) => {
                let old = self.shelf_text(id);
                let r = match self.alarms.unshelve(id, t) {
                    Ok((_, change)) => {
                        self.publish_alarm(change);
                        self.state_dirty = true;
                        Ok(())
                    }
                    Err(e) => Err(shelve_error(e)),
                };
                (
                    format!("alarm.{}.unshelve", crate::history::quote(id, super::alarms::ID_SHOWN_CHARS)),
                    old,
                    "not shelved".into(),
                    r,
                )
            }
            Request::Algorithm(algorithm) => {
                let name = |a: Algorithm| match a {
                    Algorithm::Gpc => "gpc",
                    Algorithm::Pi => "pi",
                };
                let old = name(self.cascade().algorithm());
                let changed = old != name(*algorithm);
                let flags_now = [LoopId::Outer, LoopId::Inner].map(|id| self.cascade().loop_config(id).identification);
                // Both loops or neither: a PI that cannot be tuned from one loop's model (or a GPC
                // refusing a model) leaves the running algorithm untouched.
                let mut trial = self.cascade().clone();
                let mut r = trial.set_algorithm(*algorithm).map_err(|e| CommandError::from_cascade(&e));
                let mut new = name(*algorithm).to_string();
                let on_off = |on: bool| if on { "on" } else { "off" };
                if r.is_ok() && changed {
                    match algorithm {
                        Algorithm::Pi => new = "pi (identification frozen on both loops)".into(),
                        Algorithm::Gpc => {
                            // The PI froze identification: back on GPC it runs as it did before
                            // (after a restart on PI: as configured).
                            let flags = self.identification_on_gpc();
                            for (id, on) in [(LoopId::Outer, flags[0]), (LoopId::Inner, flags[1])] {
                                if r.is_ok() {
                                    r = trial
                                        .set_identification(id, Some(on), None, false)
                                        .map_err(|e| CommandError::from_cascade(&e));
                                }
                            }
                            new =
                                format!("gpc (identification: outer {}, inner {})", on_off(flags[0]), on_off(flags[1]));
                        }
                    }
                }
                if r.is_ok() && changed {
                    *self.cascade_mut() = trial;
                    self.ident_before_pi = (*algorithm == Algorithm::Pi).then_some(flags_now);
                    // A benchmark window must not mix two controllers.
                    for m in &mut self.performance {
                        m.reset();
                    }
                    // The PI keeps identification frozen: an experiment ends now, not at the
                    // next tick (a switch back before it would have kept it running).
                    self.end_excitation_unless_identifying();
                }
                ("algorithm".into(), old.into(), new, r)
            }
            Request::Excite(id, req) => {
                let old = self.excitation_text();
                let r = self.start_excitation(*id, req);
                let new = match &r {
                    Ok(()) => self.excitation_text(),
                    Err(_) => format!(
                        "±{} % for {} s, hold {}",
                        req.amplitude_pct,
                        req.duration_s,
                        req.min_hold_s.map_or("default".to_string(), |h| format!("{h} s"))
                    ),
                };
                (format!("{id}.excitation"), old, new, r)
            }
            Request::StopExcitation(id) => {
                let old = self.excitation_text();
                let r = match &self.excitation {
                    Some(x) if x.lp() == *id => {
                        self.end_excitation(End::Stopped);
                        Ok(())
                    }
                    _ => Err(CommandError::new(
                        "wrong_state",
                        format!("no excitation is running on the {id} loop"),
                        Some("loop"),
                    )),
                };
                (format!("{id}.excitation"), old, "off".into(), r)
            }
        }
    }

    /// An alarm's shelf, for the audit trail.
    fn shelf_text(&self, id: &str) -> String {
        match self.alarms.shelved().iter().find(|s| s.id == id) {
            Some(s) => {
                let left_min = (s.until_ms - self.now_ms()) as f64 / 60_000.0;
                format!("shelved by {} for {left_min:.1} more min: {}", s.by, s.reason)
            }
            None => "not shelved".into(),
        }
    }

    /// The experiment running, for the audit trail.
    fn excitation_text(&self) -> String {
        match &self.excitation {
            None => "off".into(),
            Some(x) => {
                let st = x.status();
                format!(
                    "{}: ±{} % around {} for {} s, hold {} s",
                    st.lp,
                    st.amplitude_pct,
                    st.base_sp,
                    (st.ends_ms - st.started_ms) as f64 / 1000.0,
                    st.min_hold_s
                )
            }
        }
    }

    fn start_excitation(&mut self, id: LoopId, req: &ExcitationRequest) -> Result<(), CommandError> {
        if let Some(x) = &self.excitation {
            return Err(CommandError::new(
                "wrong_state",
                format!("an excitation is already running on the {} loop; stop it first", x.lp()),
                Some("loop"),
            ));
        }
        let c = self.cascade();
        let mode = c.modes().get(id);
        if mode != Mode::Auto {
            return Err(CommandError::new(
                "wrong_mode",
                format!("the {id} loop must be in AUTO to excite its setpoint (it is {mode})"),
                Some("mode"),
            ));
        }
        if let Some(r) = c.ramp(id) {
            return Err(CommandError::new(
                "wrong_state",
                format!("the {id} setpoint is on a ramp to {}; wait for it or set the setpoint", r.target),
                Some("loop"),
            ));
        }
        let cfg = c.loop_config(id);
        // On the PI backup identification stays frozen whatever is asked (an "on" is kept for
        // the return to GPC): turning it on would not help.
        if c.algorithm() == Algorithm::Pi {
            return Err(CommandError::new(
                "wrong_state",
                "the loops run on the PI backup, which keeps identification frozen: switch to GPC to identify",
                Some("algorithm"),
            ));
        }
        if !cfg.identification {
            return Err(CommandError::new(
                "wrong_state",
                format!(
                    "identification is frozen on the {id} loop; an excitation is for identifying: turn it on first"
                ),
                Some("identification"),
            ));
        }
        let loop_period_s = self.loop_period_s(id);
        let base = c.setpoint(id);
        let hold = req
            .validate(id, base, (cfg.sp_min, cfg.sp_max), loop_period_s)
            .map_err(|e| CommandError::new("invalid", e.message, Some(e.field)))?;
        let x = Experiment::new(id, mode, base, req, (hold, loop_period_s), self.now_ms());
        // The first level at once: the answer shows the experiment as it runs.
        self.cascade_mut().set_setpoint(id, x.setpoint()).map_err(|e| CommandError::from_cascade(&e))?;
        self.excitation = Some(x);
        Ok(())
    }

    /// How long a loop takes to follow an experiment's last step back to its base (ms of line
    /// time): its dead time and horizon.
    fn settle_ms(&self, id: LoopId) -> i64 {
        settle_ms(self.cascade(), id)
    }

    /// A loop's sample time (s).
    fn loop_period_s(&self, id: LoopId) -> f64 {
        loop_period_s(self.cascade(), id)
    }

    /// One tick of the experiment, before the controller runs: the excited setpoint, or its end.
    fn drive_excitation(&mut self) {
        let now = self.now_ms();
        let Some(id) = self.excitation.as_ref().map(Experiment::lp) else { return };
        let c = self.cascade();
        let mode = c.modes().get(id);
        let identifying = c.loop_config(id).identification;
        // One advance per sample of the loop excited: every tick for the inner loop, after each
        // outer sample for the outer one (the last step ran it).
        let new_sample = id == LoopId::Inner || c.report().outer.ran;
        let Some(x) = self.excitation.as_mut() else { return };
        match x.step(now, mode, identifying, new_sample) {
            Ok(sp) => {
                if let Err(e) = self.cascade_mut().set_setpoint(id, sp) {
                    self.end_excitation(End::Refused(e.to_string()));
                }
            }
            Err(end) => self.end_excitation(end),
        }
    }

    /// Both loops' setpoints from a grade ([`GradeRequest`]), on a copy of the cascade kept only
    /// if both took theirs. Refused while an experiment runs (it moves a setpoint each sample).
    /// Returns what each loop did, for the audit trail.
    fn apply_grade(&mut self, g: &GradeRequest) -> Result<String, CommandError> {
        let refuse = |why: &str| Err(CommandError::new("wrong_state", why, Some("name")));
        if self.excitation.is_some() {
            return refuse("an identification experiment runs; stop it before applying a grade");
        }
        if self.resume.is_some() {
            return refuse(
                "the modes are still being restored after the restart; apply the grade once they are back \
                 (or set a mode first)",
            );
        }
        let mut trial = self.cascade().clone();
        let modes = trial.modes();
        // A loop in MAN whose setpoint follows the measurement would lose the grade's at once.
        for id in [LoopId::Outer, LoopId::Inner] {
            if modes.get(id) == Mode::Man && trial.loop_config(id).sp_tracks_pv {
                return Err(CommandError::new(
                    "wrong_state",
                    format!(
                        "the {id} loop is in MAN with sp_tracks_pv: its setpoint follows the measurement and would not keep \
                         the grade's; put it in AUTO first"
                    ),
                    Some("name"),
                ));
            }
        }
        if let Some(seen) = g.modes.filter(|&m| m != modes) {
            let up = |m: Mode| format!("{m:?}").to_uppercase();
            let text = |m: ModeState| format!("outer {}, inner {}", up(m.outer), up(m.inner));
            return Err(CommandError::new(
                "changed",
                format!(
                    "the modes changed since the confirmation ({} then, {} now); check and apply again",
                    text(seen),
                    text(modes)
                ),
                Some("confirmed.modes"),
            ));
        }
        // The cascade's `value` is the grade's setpoint of that loop; other fields (a ramp too
        // long: `ramp_per_min`) are the grade's own.
        let named = |field: &'static str, what: &'static str| {
            move |e: CascadeError| {
                let mut c = CommandError::from_cascade(&e);
                if c.field.as_deref().is_none_or(|f| f == "value") {
                    c.field = Some(field.to_string());
                }
                c.message = format!("{what}: {}", c.message);
                c
            }
        };
        let outer = match (modes.outer, g.ramp_per_min) {
            (Mode::Auto, Some(rate)) => {
                trial.set_setpoint_ramp(LoopId::Outer, g.thin_um, rate).map(|()| format!("outer ramps at {rate}/min"))
            }
            (Mode::Auto, None) => trial.set_setpoint(LoopId::Outer, g.thin_um).map(|()| "outer at once".to_string()),
            _ => trial.set_setpoint(LoopId::Outer, g.thin_um).map(|()| "outer setpoint for AUTO".to_string()),
        }
        .map_err(named("thin_um", "outer loop"))?;
        // With the cascade closed the outer loop makes the thick sheet, within its output limits
        // as now in force (an engineer may have narrowed them since the grade was saved).
        let limits = trial.loop_config(LoopId::Outer);
        if modes.inner == Mode::Cas && !(limits.out_min..=limits.out_max).contains(&g.thick_um) {
            return Err(CommandError::new(
                "invalid",
                format!(
                    "the grade's thick sheet {} is outside the outer loop's output limits in force [{}, {}]",
                    g.thick_um, limits.out_min, limits.out_max
                ),
                Some("thick_um"),
            ));
        }
        // The outer loop in MAN over CAS: its output is the thick-sheet setpoint, and what would
        // hold the old product's thick sheet is its manual target.
        let over_cas = modes.inner == Mode::Cas && modes.outer == Mode::Man;
        let thick_what = if over_cas { "outer output (the thick-sheet setpoint over CAS)" } else { "inner loop" };
        let inner = match (modes.inner, g.ramp_per_min) {
            (Mode::Cas, _) if over_cas => trial
                .set_output(LoopId::Outer, g.thick_um)
                .map(|()| "inner follows the outer output (CAS), set to the grade's thick sheet".to_string()),
            (Mode::Cas, _) => Ok("inner follows the outer loop (CAS)".to_string()),
            (Mode::Auto, Some(rate)) => {
                let r = rate * g.thick_um / g.thin_um;
                trial.set_setpoint_ramp(LoopId::Inner, g.thick_um, r).map(|()| format!("inner ramps at {r}/min"))
            }
            _ => trial.set_setpoint(LoopId::Inner, g.thick_um).map(|()| "inner at once".to_string()),
        }
        .map_err(named("thick_um", thick_what))?;
        *self.cascade_mut() = trial;
        if over_cas {
            // The inner loop's setpoint stepped through the outer output (see `Request::Output`).
            self.performance[0].reset();
        }
        Ok(format!("{outer}; {inner}"))
    }

    /// The grade stays in force only while each loop's setpoint is its own (or on its way there
    /// along a ramp, or, for the outer loop excited, its base): a shed that ends a grade ramp
    /// half-way, an opened cascade handing the inner loop the cascade's value, a setpoint
    /// tracking the measurement, or a clamp at restart ends it, with an event saying where the
    /// setpoints are. Called after every tick and every command.
    fn check_grade(&mut self, t: i64) {
        let Some(g) = &self.grade else { return };
        let c = self.cascade();
        let at = |id: LoopId, want: f64| {
            let sp = match (&self.excitation, self.pending_setpoint(id)) {
                (Some(x), _) if x.lp() == id => x.status().base_sp,
                (_, Some(saved)) => saved,
                _ => c.setpoint(id),
            };
            let going = c.ramp(id).or(self.resume_ramps[slot(id)]).map(|r| r.target);
            sp == want || going == Some(want)
        };
        let outer_ok = at(LoopId::Outer, g.thin_um);
        // (Before a restart's modes are back, the inner loop's saved setpoint in CAS is the
        // cascade's value.)
        let cas = c.modes().inner == Mode::Cas || self.resume.is_some_and(|m| m.inner == Mode::Cas);
        let inner_ok = cas || at(LoopId::Inner, g.thick_um);
        if outer_ok && inner_ok {
            return;
        }
        let why = format!(
            "thin setpoint {}, thick setpoint {} ({})",
            c.setpoint(LoopId::Outer),
            self.cascade().working_setpoint(LoopId::Inner),
            match (outer_ok, inner_ok) {
                (true, _) => "the inner loop left it",
                (false, true) => "the outer loop left it",
                (false, false) => "both loops left it",
            }
        );
        self.end_grade(t, why, None);
    }

    /// Restarts a loop's benchmark window when its mode changed since the last look (a shed in
    /// this tick, an operator's request), even if the loop had no sample in between.
    fn note_modes_for_benchmarks(&mut self) {
        let now = self.cascade().modes();
        for id in [LoopId::Inner, LoopId::Outer] {
            if now.get(id) != self.perf_modes.get(id) {
                self.performance[perf_index(id)].reset();
            }
        }
        self.perf_modes = now;
    }

    /// Ends the grade in force because of an operator's request (stamped just after the tick),
    /// and says so in the request's audit text `new`.
    fn end_grade_by_operator(&mut self, t: i64, why: String, user: &str, new: &mut String) {
        if let Some(g) = self.end_grade(t + AFTER_TICK_MS, why, Some(user)) {
            new.push_str(&format!(" (grade {g} no longer in force)"));
        }
    }

    /// Ends the grade in force, with its `grade` event (`by` the operator who did); returns its
    /// name.
    fn end_grade(&mut self, t: i64, why: String, by: Option<&str>) -> Option<String> {
        let g = self.grade.take()?;
        self.state_dirty = true;
        self.record_event(grade_event(t, GradeChange::Ended { name: &g.name, by }, why));
        Some(g.name)
    }

    /// A loop's saved setpoint while a restart's modes are not back yet, if the loop tracks the
    /// measurement (`sp_tracks_pv`): in MAN meanwhile its setpoint follows the measurement, but
    /// the saved one is what the resume puts back, so it is what is saved and what a grade is
    /// judged by until then.
    fn pending_setpoint(&self, id: LoopId) -> Option<f64> {
        self.resume?;
        self.resume_setpoints[slot(id)].filter(|_| self.cascade().loop_config(id).sp_tracks_pv)
    }

    /// Forgets the modes (and ramps) a restart would have resumed, with an event saying why.
    fn drop_resume(&mut self, why: &str) {
        let Some(want) = self.resume.take() else { return };
        self.resume_outer_man = None;
        self.resume_setpoints = [None; 2];
        let text =
            format!("saved modes (outer {}, inner {}) not resumed after restart ({why})", want.outer, want.inner);
        self.record_event(EventRecord::system(self.now_ms(), "mode", text));
        self.state_dirty = true;
        for lp in [LoopId::Outer, LoopId::Inner] {
            self.drop_resume_ramp(lp, why);
        }
    }

    /// Forgets the outer manual target a restart would have restored, with an event saying why.
    fn drop_resume_outer_man(&mut self, why: &str) {
        if let Some(target) = self.resume_outer_man.take() {
            let text = format!("outer manual target {target} not restored after restart ({why})");
            self.record_event(EventRecord::system(self.now_ms(), "control", text));
            self.state_dirty = true;
        }
    }

    /// Forgets the ramp a restart would have resumed on `id`, with an event saying why.
    fn drop_resume_ramp(&mut self, id: LoopId, why: &str) {
        if let Some(r) = self.resume_ramps[slot(id)].take() {
            let text = format!("setpoint ramp on the {id} loop to {} not resumed after restart ({why})", r.target);
            self.record_event(EventRecord::system(self.now_ms(), "control", text));
            self.state_dirty = true;
        }
    }

    /// A setpoint ramp that reached its target, or ended on the way (a mode change, a new
    /// setpoint or ramp), is logged: a grade move left half-way must not go unnoticed. Called
    /// after every tick and every command, so each end is seen where it happened.
    fn note_ramp_ends(&mut self, t: i64) {
        for id in [LoopId::Outer, LoopId::Inner] {
            let k = slot(id);
            let now = self.cascade().ramp(id);
            let sp = self.cascade().setpoint(id);
            let text = match (self.last_ramp[k], now) {
                (Some(was), None) if sp == was.target => Some(format!("setpoint ramp on the {id} loop reached {sp}")),
                (Some(was), None) => Some(format!(
                    "setpoint ramp on the {id} loop to {} ended at {sp} (mode change or new setpoint)",
                    was.target
                )),
                (Some(was), Some(new)) if was != new => Some(format!(
                    "setpoint ramp on the {id} loop to {} replaced at {sp} by one to {}",
                    was.target, new.target
                )),
                _ => None,
            };
            if let Some(text) = text {
                self.record_event(EventRecord::system(t, "control", text));
                // So that a restart does not resume a ramp that is over.
                self.state_dirty = true;
            }
            self.last_ramp[k] = now;
        }
    }

    /// Refuses (`wrong_state`, field `loop`) while an identification experiment runs on `id`.
    fn no_experiment_on(&self, id: LoopId) -> Result<(), CommandError> {
        match &self.excitation {
            Some(x) if x.lp() == id => Err(CommandError::new(
                "wrong_state",
                "an identification experiment runs on this loop; stop it first",
                Some("loop"),
            )),
            _ => Ok(()),
        }
    }

    /// Identification of `[outer, inner]` as configured.
    fn configured_identification(&self) -> [bool; 2] {
        [self.cfg.cascade.outer.identification, self.cfg.cascade.inner.identification]
    }

    /// Ends the experiment at once if its loop no longer identifies (identification frozen, or
    /// the PI backup switched in): its answer already shows the setpoint back at its base.
    fn end_excitation_unless_identifying(&mut self) {
        if let Some(id) = self.excitation.as_ref().map(Experiment::lp)
            && !self.cascade().loop_config(id).identification
        {
            self.end_excitation(End::IdentificationOff);
        }
    }

    /// Ends the experiment: back to its base setpoint (unless an operator set one), an event.
    fn end_excitation(&mut self, why: End) {
        let Some(x) = self.excitation.take() else { return };
        let st = *x.status();
        let mut back = String::new();
        if why.restores() {
            back = match self.cascade_mut().set_setpoint(st.lp, st.base_sp) {
                Ok(()) => format!("; setpoint back to {}", st.base_sp),
                Err(e) => format!("; setpoint not restored to {} ({e})", st.base_sp),
            };
        }
        let t = self.now_ms();
        let took_s = (t - st.started_ms) as f64 / 1000.0;
        self.settling = Some((st.amplitude_pct, t + self.settle_ms(st.lp)));
        self.record_event(EventRecord::system(
            t,
            "control",
            format!(
                "excitation on the {} loop ended: {why} after {took_s:.0} s, {} switches{back}",
                st.lp, st.switches
            ),
        ));
        self.state_dirty = true;
    }
}

/// How much after its tick's time a command's grade change is stamped: a command comes after
/// the sample its tick logged (line time moves per tick), so the report's runs, split at the
/// change, count that sample with the grade before it. A change found in a tick is stamped at
/// the tick: its sample already has the new setpoints.
pub const AFTER_TICK_MS: i64 = 1;

/// Ticks (one a scan) a restart waits for a drive that reports itself not ready without a fault
/// before it gives up resuming the saved modes, and before such a drive is an alarm.
const DRIVE_WAIT_TICKS: u32 = 4;

/// Control ticks a restart waits for the measurements its saved modes need before it gives up
/// resuming them: 10 min at 15 s (on a CAN line whose gauge 1 is silent the task ticks every
/// two periods, so 20 min).
const RESUME_WAIT_TICKS: u64 = 40;

/// A change of the grade in force, as a `grade` event.
#[derive(Debug, Clone, Copy)]
pub enum GradeChange<'a> {
    /// `name` came into force, applied by `by`.
    InForce {
        /// Grade.
        name: &'a str,
        /// Who applied it.
        by: &'a str,
    },
    /// `name` is no longer in force.
    Ended {
        /// Grade.
        name: &'a str,
        /// Who ended it, if an operator did.
        by: Option<&'a str>,
    },
}

/// The history's record of a grade change (kind `grade`; action `in_force` with the grade as
/// `new`, or `ended` with it as `old`): the report splits a period by these.
pub fn grade_event(t_ms: i64, change: GradeChange<'_>, detail: String) -> EventRecord {
    let (action, user, old, new, message) = match change {
        GradeChange::InForce { name, by } => {
            ("in_force", Some(by.to_string()), None, Some(name.to_string()), format!("grade {name} in force: {detail}"))
        }
        GradeChange::Ended { name, by } => (
            "ended",
            by.map(str::to_string),
            Some(name.to_string()),
            None,
            format!("grade {name} no longer in force: {detail}"),
        ),
    };
    EventRecord {
        id: 0,
        t_ms,
        kind: "grade".into(),
        user,
        action: Some(action.into()),
        old,
        new,
        result: None,
        message,
    }
}

/// The index of a loop in the task's `[outer, inner]` arrays (models, ramps, identification).
fn slot(id: LoopId) -> usize {
    usize::from(id == LoopId::Inner)
}

/// A loop's index in `performance` (and the verdict slots): 0 inner (thick), 1 outer (thin).
fn perf_index(id: LoopId) -> usize {
    usize::from(id == LoopId::Outer)
}

fn shelve_error(e: ShelveError) -> CommandError {
    match e {
        ShelveError::Unknown(_) => CommandError::new("not_found", e.to_string(), Some("id")),
        ShelveError::Invalid { field, message } => CommandError::new("invalid", message, Some(field)),
        ShelveError::NotShelved(_) | ShelveError::Cleared(_) => {
            CommandError::new("wrong_state", e.to_string(), Some("id"))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A tick a little late, then a stall that ends just past a grid point, a little less late:
    /// line time reaches that grid point (counted from the late tick's firing it would be one
    /// period short, for good); a catch-up tick at once after it does nothing.
    #[test]
    fn line_time_keeps_to_the_grid_however_late_the_ticks_fire() {
        let t0 = tokio::time::Instant::now();
        let p = Duration::from_millis(15);
        let ms = |m: u64| t0 + Duration::from_millis(m);
        let mut grid = None;
        assert_eq!(grid_periods(&mut grid, ms(15), ms(15), p), Some((1, 0.0)));
        let (n, late) = grid_periods(&mut grid, ms(30), ms(31), p).unwrap();
        assert_eq!(n, 1);
        assert!((late - 1.0).abs() < 1e-9, "{late}");
        // Stalled until 0.5 ms past the deadline three periods on (45 and 60 missed).
        let (n, late) = grid_periods(&mut grid, ms(45), t0 + Duration::from_micros(75_500), p).unwrap();
        assert_eq!(n, 3, "line time must reach 75 ms");
        assert!((late - 0.5).abs() < 1e-9, "{late}");
        assert_eq!(grid, Some(ms(75)));
        assert_eq!(grid_periods(&mut grid, ms(75), t0 + Duration::from_micros(75_600), p), None);
        assert_eq!(grid_periods(&mut grid, ms(90), ms(90), p), Some((1, 0.0)));
    }
}
