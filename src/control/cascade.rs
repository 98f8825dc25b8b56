//! Cascade coordination of the two loops (paper §3.2), in engineering units at the boundary and
//! normalised units inside.
//!
//! * The **inner** loop (thick sheet → cast-drum speed) runs every inner sample `T_in` (15 s,
//!   one gauge-1 scan).
//! * The **outer** loop (thin film → inner setpoint) runs every `M` inner samples
//!   (`T_out = M · T_in`, 2 min with `M = 8`) on the mean of the last `M` thin-film scans.
//! * In `CAS` the outer GPC's optimal sequence `u1(s), u1(s+1), …` (constant after `Nu`) becomes
//!   the inner setpoint trajectory `W2`, zero-order held from `T_out` onto `T_in`: at `k` inner
//!   samples after the outer update, `w2(t+j) = u1(s + ⌊(k+j)/M⌋)`. The inner horizon in seconds
//!   (`N2_in · T_in`) must not exceed the outer one (`N2_out · T_out`).
//! * Anti-windup: every controller differences the *applied* input (inner: the speed read back
//!   from the line; outer: the inner working setpoint), and while the inner output sits at a limit
//!   the outer loop may not move its output further in the direction the inner loop cannot follow.
//! * Bumpless transfer: outputs start from the current applied value; while the cascade is open
//!   the outer output tracks the inner setpoint, so closing it moves nothing; `MAN → AUTO` can set
//!   `SP := PV`. Output limits and rate limits hold in every mode, MAN included, with two
//!   exceptions: MAN before an operator or a ready drive has given a target commands the speed
//!   the drive reports, as it is (nothing moves before someone says where to), and the outer
//!   loop's external reset may move the cascade setpoint faster than its rate limit (towards
//!   what the inner loop achieves; the drum itself never moves faster than its own).
//!
//! [`Cascade::step`] is the per-sample entry point; commands are plain methods returning
//! `Result`, refused with a reason and without side effects when not allowed.

use super::gpc::{Constraints, Gpc, GpcTuning, MoveBlock, Reference, SolveStatus};
use super::model::Carima;
use super::modes::{Conditions, LoopId, Mode, ModeError, ModeState, Transition};
use super::pid::{Pi, PiTuning, fopdt, simc};
use super::rls::{GainSign, IdentMode, Identifier, ModelChecks, Rejection, RlsConfig, RlsReport, SkipReason};
use super::{ControlError, Scaling};
use serde::{Deserialize, Serialize};

/// A model in normalised units, as configured or persisted.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelSpec {
    /// `[1, a1 … a_na]`.
    pub a: Vec<f64>,
    /// `[b0 … b_{nb−1}]`.
    pub b: Vec<f64>,
    /// Dead time in loop samples.
    pub delay: usize,
}

impl ModelSpec {
    /// Builds the validated model.
    pub fn to_model(&self) -> Result<Carima, ControlError> {
        Carima::new(&self.a, &self.b, self.delay)
    }
}

/// A setpoint moving to `target` at `rate_per_min` (the loop's PV units per minute), one
/// step each loop sample. GPC is given the future reference `w(t+j)` along it, up to one dead
/// time ahead ([`Loop::reference`]); PI follows `w(t)` only.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Ramp {
    /// Where the setpoint goes.
    pub target: f64,
    /// How fast (PV units per minute, > 0).
    pub rate_per_min: f64,
}

/// Longest setpoint ramp (minutes).
pub const MAX_RAMP_MIN: f64 = 24.0 * 60.0;

/// A ramp rate must be finite and positive.
pub(super) fn check_ramp_rate(rate_per_min: f64) -> Result<(), ControlError> {
    if !rate_per_min.is_finite() || rate_per_min <= 0.0 {
        return Err(ControlError::invalid("ramp_per_min", "must be finite and > 0"));
    }
    Ok(())
}

/// Which algorithm drives both loops.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Algorithm {
    /// Cascade GPC (the paper).
    Gpc,
    /// PI cascade, SIMC-tuned from the loop models (the baseline).
    Pi,
}

/// One loop's settings, engineering units unless stated.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LoopConfig {
    /// Normalisation (percent of nominal).
    pub scaling: Scaling,
    /// Lowest output.
    pub out_min: f64,
    /// Highest output.
    pub out_max: f64,
    /// Largest output change per loop sample (> 0).
    pub out_rate_max: f64,
    /// Lowest setpoint.
    pub sp_min: f64,
    /// Highest setpoint.
    pub sp_max: f64,
    /// Initial setpoint.
    pub setpoint: f64,
    /// GPC horizons and weight.
    pub tuning: GpcTuning,
    /// Initial model (normalised units, loop samples).
    pub model: ModelSpec,
    /// Identifier settings (`na`, `nb`, `delay` must match `model`).
    pub rls: RlsConfig,
    /// Acceptance checks for identified models.
    pub checks: ModelChecks,
    /// Identification running at start.
    pub identification: bool,
    /// On `MAN → AUTO`, set the setpoint to the measurement.
    pub sp_tracks_pv: bool,
    /// Consecutive bad samples held before the loop sheds to MAN.
    pub max_bad_samples: u32,
    /// SIMC closed-loop time constant for the PI baseline (s); `None`: `τc = θ`.
    #[serde(default)]
    pub pi_tau_c_s: Option<f64>,
}

impl LoopConfig {
    /// Checks the loop on its own, as it would run with a `period_s` sample (limits, model,
    /// checks, tuning, identifier); the error names the field within the loop.
    pub fn validate(&self, period_s: f64) -> Result<(), ControlError> {
        Loop::new(LoopId::Inner, self.clone(), period_s, self.out_min).map(|_| ())
    }

    /// Whether `value` lies within the setpoint limits (field `value`).
    pub fn check_setpoint(&self, value: f64) -> Result<(), ControlError> {
        if !value.is_finite() || value < self.sp_min || value > self.sp_max {
            return Err(ControlError::invalid(
                "value",
                format!("setpoint must be within [{}, {}]", self.sp_min, self.sp_max),
            ));
        }
        Ok(())
    }
}

/// Both loops.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CascadeConfig {
    /// Inner sample and control period (s).
    pub inner_period_s: f64,
    /// Outer control period (s), an integer multiple `M` of the inner one.
    pub outer_period_s: f64,
    /// GPC or PI.
    pub algorithm: Algorithm,
    /// Cast drum → gauge 1 along the sheet (m): how the inner loop's transport delay moves
    /// with the drum speed, for the thicknesses its law covers
    /// ([`operating`](super::operating)); `None`: the simulated line's `sim.gauge1_m`, and
    /// none on another line.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub drum_to_gauge1_m: Option<f64>,
    /// Thin film → thick-sheet setpoint.
    pub outer: LoopConfig,
    /// Thick sheet → cast-drum speed.
    pub inner: LoopConfig,
}

/// Errors of cascade commands and construction.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CascadeError {
    /// A parameter is invalid.
    #[error(transparent)]
    Control(#[from] ControlError),
    /// The mode request is refused.
    #[error(transparent)]
    Mode(#[from] ModeError),
    /// The command does not apply in the loop's current mode.
    #[error("{0}")]
    WrongMode(&'static str),
}

impl CascadeError {
    /// The field the error is about, when there is one.
    pub fn field(&self) -> Option<&'static str> {
        match self {
            CascadeError::Control(e) => e.field(),
            CascadeError::Mode(_) => Some("mode"),
            CascadeError::WrongMode(_) => Some("mode"),
        }
    }
}

/// Output saturation of a loop.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Saturation {
    /// Inside the limits.
    #[default]
    None,
    /// At the upper output limit.
    High,
    /// At the lower output limit.
    Low,
}

/// Per-loop figures of the last sample (engineering units).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct LoopReport {
    /// Mode.
    pub mode: Mode,
    /// Last good measurement.
    pub pv: Option<f64>,
    /// The last sample's measurement was good.
    pub pv_good: bool,
    /// Consecutive bad samples.
    pub bad_samples: u32,
    /// Local setpoint.
    pub sp: f64,
    /// Setpoint followed at this sample (inner in CAS: the cascade setpoint).
    pub working_sp: f64,
    /// Output commanded.
    pub out: f64,
    /// Output change this sample.
    pub dout: f64,
    /// Output saturation.
    pub saturated: Saturation,
    /// The output is tracking instead of computing (cascade open, or measurement held).
    pub tracking: bool,
    /// How the GPC move was obtained (when it ran this sample).
    pub solve: Option<SolveStatus>,
    /// What the identifier did.
    pub ident: RlsReport,
    /// Steady-state gain of the model in use (normalised).
    pub model_gain: Option<f64>,
    /// This loop computed this sample (always for inner; outer every `M` samples).
    pub ran: bool,
    /// The input the loop's model and identifier recorded with this sample's measurement, the
    /// input applied during the sample before (inner: the drum speed the line applied; outer:
    /// the thick sheet delivered in the window, on GPC and PI alike; the last such mean while a
    /// window has too few good gauge-1 scans, the setpoint followed before there was one).
    pub u_applied: f64,
}

/// Something the runtime should log.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum CascadeEvent {
    /// A mode changed without an operator request.
    ModeForced {
        /// Loop.
        loop_id: LoopId,
        /// Before.
        from: Mode,
        /// After.
        to: Mode,
        /// Why.
        reason: &'static str,
    },
    /// A bad or missing measurement: output held.
    MeasurementHeld {
        /// Loop.
        loop_id: LoopId,
    },
    /// Measurements good again.
    MeasurementRecovered {
        /// Loop.
        loop_id: LoopId,
    },
    /// An identified model was rejected (first of a run); the last good one stays in use.
    ModelRejected {
        /// Loop.
        loop_id: LoopId,
        /// Why.
        rejection: Rejection,
    },
    /// The controller could not use an accepted model (singular design); kept the old one.
    ModelUnusable {
        /// Loop.
        loop_id: LoopId,
    },
}

impl std::fmt::Display for CascadeEvent {
    /// The event-log text.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            CascadeEvent::ModeForced { loop_id, from, to, reason } => {
                write!(f, "{loop_id} loop {from:?} → {to:?}: {reason}")
            }
            CascadeEvent::MeasurementHeld { loop_id } => write!(f, "{loop_id} loop holds its output"),
            CascadeEvent::MeasurementRecovered { loop_id } => write!(f, "{loop_id} loop measurement recovered"),
            CascadeEvent::ModelRejected { loop_id, rejection } => write!(f, "{loop_id} model rejected: {rejection}"),
            CascadeEvent::ModelUnusable { loop_id } => write!(f, "{loop_id} model unusable, previous kept"),
        }
    }
}

/// What [`Cascade::step`] computed.
#[derive(Debug, PartialEq, Serialize)]
pub struct CascadeReport {
    /// Inner samples since start.
    pub tick: u64,
    /// Cast-drum speed to command (m/min).
    pub speed_cmd: f64,
    /// Outer loop.
    pub outer: LoopReport,
    /// Inner loop.
    pub inner: LoopReport,
    /// Events of this sample.
    pub events: Vec<CascadeEvent>,
}

/// Its events' capacity kept (the step fills them without allocating, in a copy too).
impl Clone for CascadeReport {
    fn clone(&self) -> Self {
        Self {
            tick: self.tick,
            speed_cmd: self.speed_cmd,
            outer: self.outer,
            inner: self.inner,
            events: super::clone_reserved(&self.events),
        }
    }
}

/// Measurements for one inner sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CascadeInput {
    /// Thick-sheet scan mean (µm), `None` when stale or bad.
    pub thick_um: Option<f64>,
    /// Thin-film scan mean (µm), `None` when stale or bad.
    pub thin_um: Option<f64>,
    /// Cast-drum speed setpoint the line applied last sample (m/min, read back).
    pub speed_applied: f64,
    /// What `speed_applied` is: it decides how far from the command it may be before the drive
    /// counts as not following (saturated).
    pub read_back: SpeedReadBack,
}

/// What a line reads back as the speed it applied.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum SpeedReadBack {
    /// The setpoint the drive follows after its own limits (its ramp generator's output, as the
    /// simulator reports it): equal to the command unless the drive limited it.
    #[default]
    Setpoint,
    /// The drum's measured speed (a drive that reports no setpoint, as over CAN): it lags the
    /// command and carries measurement noise, so it counts as following within
    /// `band_m_per_min` of it; only a drive further off (at its own limit) is saturated.
    Actual {
        /// m/min.
        band_m_per_min: f64,
    },
}

#[derive(Debug, Clone)]
pub(super) struct Loop {
    pub(super) id: LoopId,
    pub(super) cfg: LoopConfig,
    pub(super) period_s: f64,
    pub(super) gpc: Gpc,
    pub(super) pi: Pi,
    pub(super) ident: Identifier,
    pub(super) sp: f64,
    pub(super) out: f64,
    pub(super) man_target: f64,
    pub(super) pv: Option<f64>,
    pub(super) pv_good: bool,
    pub(super) bad: u32,
    pub(super) rejected_run: bool,
    /// The last accepted estimate could not be made a controller of (reported once a run).
    pub(super) unusable_run: bool,
    /// Samples were missed: the identifier breaks its run at this many of the loop's next
    /// samples (see [`Cascade::note_missed_samples`]).
    pub(super) gap: u8,
    pub(super) report: LoopReport,
    pub(super) ramp: Option<Ramp>,
}

pub(super) const EVENTS_CAP: usize = 16;

impl Loop {
    pub(super) fn new(id: LoopId, cfg: LoopConfig, period_s: f64, initial_out: f64) -> Result<Self, ControlError> {
        cfg.scaling.validate()?;
        validate_limits(&cfg)?;
        let model = cfg.model.to_model()?;
        cfg.checks
            .check(&model.a()[1..], model.b())
            .map_err(|r| ControlError::invalid("model", format!("initial model fails its checks: {r}")))?;
        let gpc = Gpc::new(model.clone(), cfg.tuning, constraints_pct(&cfg))?;
        let pi = Pi::new(simc(&fopdt(&model, period_s)?, cfg.pi_tau_c_s)?, period_s, constraints_pct(&cfg))?;
        let mut ident = Identifier::new(cfg.rls, cfg.checks, &model)?;
        ident.set_mode(if cfg.identification { IdentMode::Run } else { IdentMode::Freeze });
        let out = initial_out.clamp(cfg.out_min, cfg.out_max);
        let report = LoopReport {
            mode: Mode::Man,
            pv: None,
            pv_good: false,
            bad_samples: 0,
            sp: cfg.setpoint,
            working_sp: cfg.setpoint,
            out,
            dout: 0.0,
            saturated: Saturation::None,
            tracking: false,
            solve: None,
            ident: *ident.last_report(),
            model_gain: model.steady_state_gain(),
            ran: false,
            u_applied: out,
        };
        Ok(Self {
            id,
            sp: cfg.setpoint,
            cfg,
            period_s,
            gpc,
            pi,
            ident,
            out,
            man_target: out,
            pv: None,
            pv_good: false,
            bad: 0,
            rejected_run: false,
            unusable_run: false,
            gap: 0,
            ramp: None,
            report,
        })
    }

    fn s(&self) -> &Scaling {
        &self.cfg.scaling
    }

    /// Records a sample into controller and identifier histories. `u_known`: `u_applied` is
    /// what the line did; otherwise (a stand-in: the last command, a held thick-sheet mean) the
    /// controller history still takes it, but the identifier sees a break, so neither the
    /// stand-in's zero move nor the lumped move after it is learnt as the plant's.
    pub(super) fn observe(
        &mut self,
        pv: Option<f64>,
        u_applied: f64,
        u_known: bool,
        inhibit: Option<SkipReason>,
        algorithm: Algorithm,
        events: &mut Vec<CascadeEvent>,
    ) {
        // A value so large its percent overflows is no measurement either.
        let pv = pv.filter(|v| v.is_finite() && self.s().pv_to_pct(*v).is_finite());
        self.report.u_applied = u_applied;
        let u_pct = self.s().out_to_pct(u_applied);
        match pv {
            Some(v) => {
                if self.bad > 0 && events.len() < EVENTS_CAP {
                    events.push(CascadeEvent::MeasurementRecovered { loop_id: self.id });
                }
                self.pv = Some(v);
                self.pv_good = true;
                self.bad = 0;
            }
            None => {
                if self.bad == 0 && events.len() < EVENTS_CAP {
                    events.push(CascadeEvent::MeasurementHeld { loop_id: self.id });
                }
                self.pv_good = false;
                self.bad = self.bad.saturating_add(1);
            }
        }
        // Hold the last good value in the controller history while the measurement is bad.
        if let Some(held) = self.pv {
            let _ = self.gpc.observe(self.s().pv_to_pct(held), u_pct);
        }
        let y_pct = pv.map(|v| self.s().pv_to_pct(v));
        if self.gap > 0 {
            self.gap -= 1;
            self.ident.break_run();
        }
        let r = *self.ident.update(y_pct, if u_known { u_pct } else { f64::NAN }, inhibit);
        self.report.ident = r;
        if r.accepted {
            self.rejected_run = false;
            // Reported once a run, as a rejection is: an estimate that stays unusable (λ = 0
            // and a B whose lead coefficient is nil) would say so every sample.
            if algorithm == Algorithm::Gpc {
                let usable = self.gpc.update_coefficients(self.ident.good_a(), self.ident.good_b()).is_ok();
                if !usable && !self.unusable_run && events.len() < EVENTS_CAP {
                    events.push(CascadeEvent::ModelUnusable { loop_id: self.id });
                }
                self.unusable_run = !usable;
            }
        } else if let Some(rejection) = r.rejection {
            if !self.rejected_run && events.len() < EVENTS_CAP {
                events.push(CascadeEvent::ModelRejected { loop_id: self.id, rejection });
            }
            self.rejected_run = true;
        }
        self.report.model_gain = self.gpc.model().steady_state_gain();
    }

    /// Moves the output toward `target` within the rate and amplitude limits.
    /// Holds the output at `value` in MAN, within the output limits: an output left outside them
    /// (limits narrowed) goes to the limit, and a target kept outside would be taken up again,
    /// unasked, by a later widening.
    pub(super) fn hold_at(&mut self, value: f64) {
        self.man_target = value.clamp(self.cfg.out_min, self.cfg.out_max);
    }

    pub(super) fn ramp(&self, from: f64, target: f64, rate: f64) -> f64 {
        // Limit the target to the output range first, then the move to the rate: an output left
        // outside the range (limits changed) returns at the rate limit, never in one jump.
        let target = target.clamp(self.cfg.out_min, self.cfg.out_max);
        from + (target - from).clamp(-rate, rate)
    }

    /// Whether `value` lies within the loop's setpoint limits.
    pub(super) fn check_sp(&self, value: f64) -> Result<(), ControlError> {
        self.cfg.check_setpoint(value)
    }

    /// Puts the setpoint on a ramp to `target` (already checked against the limits) at
    /// `rate_per_min`, refusing one that would take longer than [`MAX_RAMP_MIN`]; none when the
    /// setpoint is there already.
    pub(super) fn start_ramp(&mut self, target: f64, rate_per_min: f64) -> Result<(), ControlError> {
        if (target - self.sp).abs() / rate_per_min > MAX_RAMP_MIN {
            return Err(ControlError::invalid(
                "ramp_per_min",
                format!("the ramp would take more than {} h", MAX_RAMP_MIN / 60.0),
            ));
        }
        self.ramp = (target != self.sp).then_some(Ramp { target, rate_per_min });
        Ok(())
    }

    /// A ramp waits while the last measurement was bad or the loop's output saturated.
    pub(super) fn ramp_held(&self) -> bool {
        !self.pv_good || self.report.saturated != Saturation::None
    }

    /// The setpoint `j` loop samples on along the ramp (the setpoint itself without one).
    pub(super) fn ramp_at(&self, j: usize) -> f64 {
        match self.ramp {
            None => self.sp,
            Some(r) => {
                let step = r.rate_per_min * self.period_s / 60.0 * j as f64;
                let d = r.target - self.sp;
                if d.abs() <= step { r.target } else { self.sp + step.copysign(d) }
            }
        }
    }

    /// One loop sample along the ramp; it ends at its target. `hold`: the ramp waits (the
    /// measurement is bad or the loop cannot follow), so the setpoint never runs ahead of what
    /// the line delivers, and the rest of the ramp follows once it can.
    pub(super) fn advance_ramp(&mut self, hold: bool) {
        if hold {
            return;
        }
        if let Some(r) = self.ramp {
            self.sp = self.ramp_at(1);
            if self.sp == r.target {
                self.ramp = None;
            }
        }
    }

    /// The reference for this sample: the setpoint, and along a ramp the setpoint one dead time
    /// ahead, held (written into `buf`, no allocation: its capacity is `MAX_N2`):
    ///
    /// ```text
    /// w(t+j) = ramp(min(j, d)),   j = 1 … N2
    /// ```
    ///
    /// A move made now first shows `d` samples on, so it is aimed at where the ramp will be
    /// then. The whole ramp ahead is not given: the prediction holds the input constant after
    /// `Nu` moves, so setpoints further along a ramp cannot be followed and only pull the
    /// constant-input compromise ahead of it. (With `N1 > d`, as on the outer loop, every costed
    /// prediction sees the same held value: a lead of one sample, which is what measured best.)
    /// Tuned on one scenario, at 0.25 and 0.5 µm/min. Measured on `scenarios/grade_ramp.toml` (paper
    /// tuning, outer `d = 1`, `Nu = 2`, `N2 = 8`), thin IAE µm·s and the largest overshoot at the
    /// end of a ramp: the setpoint stepped each sample 4669 (no lead at all), the whole ramp ahead
    /// 7250 and 5.1 % (the film leads it by about half the horizon), `min(j, d + Nu − 1)` 1312
    /// but 1.2 % overshoot, `min(j, d)` 2301 and 0.1 %.
    pub(super) fn reference<'a>(&self, buf: &'a mut Vec<f64>) -> Reference<'a> {
        let s = self.cfg.scaling;
        buf.clear();
        if self.ramp.is_some() {
            let reach = self.gpc.model().delay().max(1);
            for j in 1..=self.gpc.tuning().n2 {
                buf.push(s.pv_to_pct(self.ramp_at(j.min(reach))));
            }
        }
        Reference { setpoint: s.pv_to_pct(self.sp), future: if buf.is_empty() { None } else { Some(buf) } }
    }

    /// Runs the algorithm on `reference` (normalised) from the applied output; returns the new
    /// output in engineering units and the GPC plan (normalised moves) in the report of the GPC.
    pub(super) fn compute(
        &mut self,
        algorithm: Algorithm,
        reference: &Reference<'_>,
        u_applied: f64,
        block: MoveBlock,
        pending_pct: f64,
    ) -> f64 {
        let u_app_pct = self.s().out_to_pct(u_applied);
        match algorithm {
            Algorithm::Gpc => {
                let r = self.gpc.compute_with_pending(reference, block, pending_pct);
                let (status, u) = (r.status, r.u);
                self.report.solve = Some(status);
                self.s().out_from_pct(u)
            }
            Algorithm::Pi => {
                self.report.solve = None;
                let y = self.pv.map(|v| self.s().pv_to_pct(v)).unwrap_or(reference.setpoint);
                // PI acts on w(t), the setpoint in force now (not the trajectory ahead).
                let r = self.pi.step(y, reference.setpoint, u_app_pct, block);
                self.s().out_from_pct(r.u)
            }
        }
    }

    /// Saturation seen in the read-back: the drive did not follow the last command (its own
    /// speed or rate limit), so the loop is saturated on that side even inside its configured
    /// output limits. A measured speed counts as following within its band.
    pub(super) fn drive_limited(&self, u_applied: f64, read_back: SpeedReadBack) -> Saturation {
        let exact = 1e-4 * (1.0 + self.cfg.out_max.abs().max(self.cfg.out_min.abs()));
        // The band at most half the largest move in force (its limits may have been narrowed
        // since the line was configured): the gap to a stuck drive is one move at most.
        let tol = match read_back {
            SpeedReadBack::Setpoint => exact,
            SpeedReadBack::Actual { band_m_per_min } => band_m_per_min.min(0.5 * self.cfg.out_rate_max).max(exact),
        };
        if u_applied < self.out - tol {
            Saturation::High
        } else if u_applied > self.out + tol {
            Saturation::Low
        } else {
            Saturation::None
        }
    }

    pub(super) fn saturation(&self, out: f64) -> Saturation {
        let tol = 1e-9 * (1.0 + self.cfg.out_max.abs().max(self.cfg.out_min.abs()));
        if out >= self.cfg.out_max - tol {
            Saturation::High
        } else if out <= self.cfg.out_min + tol {
            Saturation::Low
        } else {
            Saturation::None
        }
    }
}

pub(super) fn validate_limits(cfg: &LoopConfig) -> Result<(), ControlError> {
    let finite =
        |f: &'static str, v: f64| if v.is_finite() { Ok(()) } else { Err(ControlError::invalid(f, "must be finite")) };
    finite("out_min", cfg.out_min)?;
    finite("out_max", cfg.out_max)?;
    finite("sp_min", cfg.sp_min)?;
    finite("sp_max", cfg.sp_max)?;
    finite("setpoint", cfg.setpoint)?;
    if cfg.out_min >= cfg.out_max {
        return Err(ControlError::invalid("out_max", "must be greater than out_min"));
    }
    if cfg.sp_min >= cfg.sp_max {
        return Err(ControlError::invalid("sp_max", "must be greater than sp_min"));
    }
    if !(cfg.out_rate_max > 0.0) || !cfg.out_rate_max.is_finite() {
        return Err(ControlError::invalid("out_rate_max", "must be finite and > 0"));
    }
    if !(cfg.sp_min..=cfg.sp_max).contains(&cfg.setpoint) {
        return Err(ControlError::invalid("setpoint", "must lie within [sp_min, sp_max]"));
    }
    Ok(())
}

pub(super) fn constraints_pct(cfg: &LoopConfig) -> Constraints {
    let s = cfg.scaling;
    let (a, b) = (s.out_to_pct(cfg.out_min), s.out_to_pct(cfg.out_max));
    Constraints { u_min: a.min(b), u_max: a.max(b), du_max: (s.out_to_pct(cfg.out_rate_max)).abs() }
}

/// The cascade controller: both loops, their modes and the coordination between them.
#[derive(Debug, Clone)]
pub struct Cascade {
    inner_period_s: f64,
    m: usize,
    algorithm: Algorithm,
    modes: ModeState,
    outer: Loop,
    inner: Loop,
    /// Outer plan `u1(s), u1(s+1), …` in engineering units (µm), constant after the last entry.
    plan: super::Reserved<f64>,
    /// Inner samples since the plan was made.
    plan_age: usize,
    window_sum: f64,
    window_good: usize,
    window_len: usize,
    /// Good thick-sheet measurements over the same window (the outer GPC's input).
    window_thick_sum: f64,
    window_thick_good: usize,
    /// The last window's thick-sheet mean, held while gauge 1 has no good scans.
    last_thick_mean: Option<f64>,
    w2: super::Reserved<f64>,
    /// The outer loop's future reference along a ramp (capacity `MAX_N2`).
    w1: super::Reserved<f64>,
    tick: u64,
    report: CascadeReport,
    /// The drive can follow a command ([`Cascade::set_line_ready`]).
    line_ready: bool,
    /// A drive status has come ([`Cascade::set_line_ready`]).
    drive_heard: bool,
    /// Where the inner loop's manual target comes from.
    man_source: ManSource,
}

/// Where the inner loop's manual target (the drum speed MAN ramps to) comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum ManSource {
    /// Not yet known: MAN commands the speed the drive reports, so starting the HMI on a
    /// running line moves nothing, until the drive first reports itself ready at a speed within
    /// the output limits, which is then taken once as the target.
    Pending,
    /// Taken from the drive at start-up.
    Drive,
    /// Set by an operator, or the output when the loop entered MAN.
    Chosen,
}

impl Cascade {
    /// Builds both loops; `speed` and `thick_sp` start values are taken from the configuration
    /// (inner setpoint) and `initial_speed` (usually the line's current speed).
    pub fn new(cfg: CascadeConfig, initial_speed: f64) -> Result<Self, ControlError> {
        if !initial_speed.is_finite() {
            return Err(ControlError::invalid("initial_speed", "the line's speed must be a finite number"));
        }
        if !(cfg.inner_period_s > 0.0) || !cfg.inner_period_s.is_finite() {
            return Err(ControlError::invalid("inner_period_s", "must be finite and > 0"));
        }
        let ratio = cfg.outer_period_s / cfg.inner_period_s;
        if !ratio.is_finite() || ratio < 1.0 || (ratio - ratio.round()).abs() > 1e-9 {
            return Err(ControlError::invalid("outer_period_s", "must be an integer multiple (≥ 1) of inner_period_s"));
        }
        let m = ratio.round() as usize;
        let inner_h = cfg.inner.tuning.n2 as f64 * cfg.inner_period_s;
        let outer_h = cfg.outer.tuning.n2 as f64 * cfg.outer_period_s;
        if inner_h > outer_h {
            return Err(ControlError::invalid(
                "inner.tuning.n2",
                "the inner horizon N2·T_in must not exceed the outer horizon N2·T_out",
            ));
        }
        if cfg.outer.out_min < cfg.inner.sp_min || cfg.outer.out_max > cfg.inner.sp_max {
            let field = if cfg.outer.out_min < cfg.inner.sp_min { "outer.out_min" } else { "outer.out_max" };
            return Err(ControlError::invalid(field, "outer output limits must lie within the inner setpoint limits"));
        }
        let inner_sp = cfg.inner.setpoint;
        let outer_period_s = cfg.outer_period_s;
        let inner = Loop::new(LoopId::Inner, cfg.inner, cfg.inner_period_s, initial_speed)?;
        let outer = Loop::new(LoopId::Outer, cfg.outer, outer_period_s, inner_sp)?;
        let report = CascadeReport {
            tick: 0,
            speed_cmd: inner.out,
            outer: outer.report,
            inner: inner.report,
            // Room for the forced mode changes beyond the cap (they are never dropped): the outer
            // loop's own, and a shed's two.
            events: Vec::with_capacity(EVENTS_CAP + 3),
        };
        let mut plan = super::Reserved::with_capacity(super::gpc::MAX_NU + 1);
        plan.push(inner_sp);
        Ok(Self {
            inner_period_s: cfg.inner_period_s,
            m,
            algorithm: cfg.algorithm,
            modes: ModeState::default(),
            outer,
            inner,
            plan,
            plan_age: 0,
            window_sum: 0.0,
            window_good: 0,
            window_len: 0,
            window_thick_sum: 0.0,
            window_thick_good: 0,
            last_thick_mean: None,
            w2: super::Reserved::with_capacity(super::gpc::MAX_N2),
            w1: super::Reserved::with_capacity(super::gpc::MAX_N2),
            tick: 0,
            report,
            line_ready: true,
            drive_heard: false,
            man_source: ManSource::Pending,
        })
    }

    /// Modes of both loops.
    pub fn modes(&self) -> ModeState {
        self.modes
    }
    /// Algorithm in use.
    pub fn algorithm(&self) -> Algorithm {
        self.algorithm
    }
    /// Inner samples per outer sample (`M`).
    pub fn samples_per_outer(&self) -> usize {
        self.m
    }
    /// Inner sample period (s).
    pub fn inner_period_s(&self) -> f64 {
        self.inner_period_s
    }
    /// The last step's report.
    pub fn report(&self) -> &CascadeReport {
        &self.report
    }
    /// One loop's GPC (model, tuning, last plan).
    pub fn gpc(&self, id: LoopId) -> &Gpc {
        &self.lp(id).gpc
    }
    /// One loop's PI.
    pub fn pi(&self, id: LoopId) -> &Pi {
        &self.lp(id).pi
    }
    /// The line moved on by inner periods no sample saw (the control task stalled): each
    /// loop's identifier breaks its run, so no regression takes samples periods apart for
    /// consecutive ones (a model identified across it is biased). The inner loop's at its next
    /// sample; the outer loop's at its next two: the window the stall fell in spans more than
    /// its M periods, so its mean is no regular sample either, and the differences start again
    /// from the window after it.
    pub fn note_missed_samples(&mut self) {
        self.inner.gap = 1;
        self.outer.gap = 2;
    }
    /// One loop's identifier.
    pub fn identifier(&self, id: LoopId) -> &Identifier {
        &self.lp(id).ident
    }
    /// One loop's configuration (limits as now in force).
    pub fn loop_config(&self, id: LoopId) -> &LoopConfig {
        &self.lp(id).cfg
    }
    /// The outer plan `u1(s), u1(s+1), …` now used as the inner trajectory (µm).
    pub fn plan(&self) -> &[f64] {
        &self.plan
    }

    /// The setpoint the loop follows now: the local one, or for the inner loop in CAS the plan's
    /// value at its age (the one it keeps on leaving CAS): the value followed last, right after
    /// closing the local setpoint it closed at, and along the outer loop's manual ramp (MAN over
    /// CAS) the one the outer output has moved to for the next sample, at most a rate step
    /// ahead. Unlike the last sample's [`LoopReport::working_sp`] it includes a command since
    /// that sample.
    pub fn working_setpoint(&self, id: LoopId) -> f64 {
        if id == LoopId::Inner && self.modes.inner == Mode::Cas {
            self.plan_at(self.plan_age.saturating_sub(1))
        } else {
            self.lp(id).sp
        }
    }

    /// The loop's output now: the inner loop's last speed command (m/min); the outer loop's
    /// value for the inner setpoint (µm), which tracks that setpoint while the inner loop is not
    /// in CAS and is the value held or ramped over CAS. Unlike the last sample's
    /// [`LoopReport::out`] it includes a command since that sample (a changed inner setpoint,
    /// the cascade closed, outer MAN over CAS).
    pub fn output(&self, id: LoopId) -> f64 {
        match id {
            LoopId::Outer if self.modes.inner != Mode::Cas => self.inner.sp,
            _ => self.lp(id).out,
        }
    }

    fn lp(&self, id: LoopId) -> &Loop {
        match id {
            LoopId::Outer => &self.outer,
            LoopId::Inner => &self.inner,
        }
    }
    fn lp_mut(&mut self, id: LoopId) -> &mut Loop {
        match id {
            LoopId::Outer => &mut self.outer,
            LoopId::Inner => &mut self.inner,
        }
    }

    /// The facts mode requests are judged on.
    pub fn conditions(&self) -> Conditions {
        Conditions {
            inner_pv_good: self.inner.pv_good,
            outer_pv_good: self.outer.pv_good,
            // Ready = holds an accepted model (the initial one must pass the checks at build).
            inner_ready: self.inner.ident.good_gain().is_some(),
            outer_ready: self.outer.ident.good_gain().is_some(),
            line_ready: self.line_ready,
            cascade_sp_in_range: self.cascade_sp_in_range(self.inner.sp),
        }
    }

    /// Whether an inner local setpoint `sp` lies within the outer output's limits (a cascade
    /// closed there would start inside them).
    fn cascade_sp_in_range(&self, sp: f64) -> bool {
        (self.outer.cfg.out_min..=self.outer.cfg.out_max).contains(&sp)
    }

    /// The conditions mode requests would be judged on with loop `id`'s local setpoint at `sp`,
    /// as [`Cascade::set_setpoint`] would leave it (unchanged where it would refuse it): what a
    /// mode change during an experiment is judged on, with its base setpoint back.
    pub fn conditions_with_setpoint(&self, id: LoopId, sp: f64) -> Conditions {
        let mut c = self.conditions();
        if id == LoopId::Inner && self.check_setpoint(id, sp).is_ok() {
            c.cascade_sp_in_range = self.cascade_sp_in_range(sp);
        }
        c
    }

    /// The drive's status: whether it can follow a command (ready until told otherwise). No
    /// loop leaves MAN while it cannot.
    pub fn set_line_ready(&mut self, ready: bool) {
        self.line_ready = ready;
        self.drive_heard = true;
    }

    /// The drive went silent (a power cycle, a cut cable): what it does when it is heard again
    /// is unknown, so MAN takes its target afresh from it then, as at start-up, rather than
    /// driving it back to the speed it had.
    pub fn drive_lost(&mut self) {
        self.man_source = ManSource::Pending;
    }

    /// Whether the inner loop's manual target was chosen (by an operator, or as the output
    /// when the loop entered MAN), rather than taken from the drive at start-up or not yet
    /// known: only a chosen one is worth restoring after a restart.
    pub fn manual_target_chosen(&self) -> bool {
        self.man_source == ManSource::Chosen
    }

    /// Modes `id` could be switched to now.
    pub fn permitted_modes(&self, id: LoopId) -> Vec<Mode> {
        self.modes.permitted(id, &self.conditions())
    }

    /// The modes loop `id` may not be switched to now, each with why (what a request would
    /// answer).
    pub fn refused_modes(&self, id: LoopId) -> Vec<(Mode, ModeError)> {
        self.modes.refused(id, &self.conditions())
    }

    /// Requests a mode; on success applies the bumpless initialisation of the new mode.
    pub fn set_mode(&mut self, id: LoopId, mode: Mode) -> Result<Transition, CascadeError> {
        let t = self.modes.request(id, mode, &self.conditions())?;
        self.apply_transition(&t);
        Ok(t)
    }

    /// Sheds both loops to MAN (line failure); returns the transition. Its events are appended
    /// to the report's (between steps those are still the last step's: take the new ones from
    /// the length before the call).
    pub fn shed(&mut self, reason: &'static str) -> Transition {
        let t = self.modes.shed();
        self.apply_transition(&t);
        for (id, from, to) in [(LoopId::Outer, t.from.outer, t.to.outer), (LoopId::Inner, t.from.inner, t.to.inner)] {
            // Beyond the cap: a forced mode change is never lost (at most two a shed).
            if from != to {
                self.report.events.push(CascadeEvent::ModeForced { loop_id: id, from, to, reason });
            }
        }
        t
    }

    fn apply_transition(&mut self, t: &Transition) {
        // Inner.
        if t.from.inner != t.to.inner {
            self.man_source = ManSource::Chosen;
            let wsp = self.working_setpoint(LoopId::Inner);
            let inner = &mut self.inner;
            // A mode change ends a ramp; the setpoint stays where it got to.
            inner.ramp = None;
            if t.from.inner == Mode::Cas {
                // Leaving CAS (to AUTO or MAN): the local setpoint takes over the cascade
                // setpoint the loop was following, so nothing jumps now or at the next AUTO.
                inner.sp = wsp.clamp(inner.cfg.sp_min, inner.cfg.sp_max);
            }
            match t.to.inner {
                Mode::Man => inner.hold_at(inner.out),
                Mode::Auto => {
                    if t.from.inner != Mode::Cas
                        && inner.cfg.sp_tracks_pv
                        && let Some(pv) = inner.pv
                    {
                        inner.sp = pv.clamp(inner.cfg.sp_min, inner.cfg.sp_max);
                    }
                    inner.pi.reset();
                }
                Mode::Cas => {
                    // Closing: the outer output already tracks the inner setpoint.
                    self.plan.clear();
                    self.plan.push(inner.sp);
                    self.plan_age = 0;
                    self.outer.out = inner.sp;
                    self.outer.hold_at(inner.sp);
                    inner.pi.reset();
                }
            }
        }
        if t.from.outer != t.to.outer {
            if t.to.outer == Mode::Man && t.to.inner == Mode::Cas {
                // Over CAS the plan's later values are moves the outer loop had not confirmed
                // (the next outer sample would have replanned): what is held is the value the
                // inner loop was following, also when the switch comes just before that sample.
                let followed = self.plan_at(self.plan_age.saturating_sub(1));
                self.plan.clear();
                self.plan.push(followed);
                self.plan_age = 0;
                self.outer.out = followed;
            }
            let outer = &mut self.outer;
            outer.ramp = None;
            match t.to.outer {
                Mode::Man => outer.hold_at(outer.out),
                Mode::Auto => {
                    if outer.cfg.sp_tracks_pv
                        && let Some(pv) = outer.pv
                    {
                        outer.sp = pv.clamp(outer.cfg.sp_min, outer.cfg.sp_max);
                    }
                    outer.pi.reset();
                }
                Mode::Cas => {}
            }
        }
        self.modes = t.to;
    }

    /// Whether `value` may be a loop's local setpoint now (within its limits; not the inner one
    /// while the cascade provides it).
    fn check_setpoint(&self, id: LoopId, value: f64) -> Result<(), CascadeError> {
        if id == LoopId::Inner && self.modes.inner == Mode::Cas {
            return Err(CascadeError::WrongMode(
                "the inner setpoint comes from the outer loop in CAS; set the outer setpoint",
            ));
        }
        Ok(self.lp(id).check_sp(value)?)
    }

    /// Sets a loop's local setpoint (within its limits), ending a ramp. The inner setpoint cannot
    /// be set while the cascade provides it.
    pub fn set_setpoint(&mut self, id: LoopId, value: f64) -> Result<(), CascadeError> {
        self.check_setpoint(id, value)?;
        let lp = self.lp_mut(id);
        lp.sp = value;
        lp.ramp = None;
        Ok(())
    }

    /// Moves a loop's local setpoint to `target` at `rate_per_min` (PV units per minute), one
    /// step per loop sample from the next one (the loop in AUTO; at most [`MAX_RAMP_MIN`]); GPC
    /// aims at the setpoint one dead time ahead on it ([`Loop::reference`]). A new setpoint or
    /// ramp replaces it; a mode change of the loop (a shed too) or a setpoint tracking the
    /// measurement ends it where it got to. Validated first; on error nothing changes (a ramp in
    /// progress goes on).
    pub fn set_setpoint_ramp(&mut self, id: LoopId, target: f64, rate_per_min: f64) -> Result<(), CascadeError> {
        // The inner loop in CAS hears why first: its setpoint is the outer loop's.
        self.check_setpoint(id, target)?;
        check_ramp_rate(rate_per_min)?;
        if self.modes.get(id) != Mode::Auto {
            return Err(CascadeError::WrongMode(
                "a setpoint ramp needs the loop in AUTO (a mode change would end it at once)",
            ));
        }
        Ok(self.lp_mut(id).start_ramp(target, rate_per_min)?)
    }

    /// A loop's setpoint ramp in progress.
    pub fn ramp(&self, id: LoopId) -> Option<Ramp> {
        self.lp(id).ramp
    }

    /// Sets a loop's manual output target (MAN only, within the output limits); the output
    /// ramps there at the rate limit.
    pub fn set_output(&mut self, id: LoopId, value: f64) -> Result<(), CascadeError> {
        if self.modes.get(id) != Mode::Man {
            return Err(CascadeError::WrongMode("the output can only be set in MAN"));
        }
        if id == LoopId::Outer && self.modes.inner != Mode::Cas {
            return Err(CascadeError::WrongMode(
                "the outer output tracks the inner setpoint while the cascade is open",
            ));
        }
        let lp = self.lp_mut(id);
        if !value.is_finite() || value < lp.cfg.out_min || value > lp.cfg.out_max {
            return Err(ControlError::invalid(
                "value",
                format!("output must be within [{}, {}]", lp.cfg.out_min, lp.cfg.out_max),
            )
            .into());
        }
        lp.man_target = value;
        if id == LoopId::Inner {
            self.man_source = ManSource::Chosen;
        }
        Ok(())
    }

    /// Replaces a loop's GPC tuning (validated against the cascade horizon rule too).
    pub fn set_tuning(&mut self, id: LoopId, tuning: GpcTuning) -> Result<(), CascadeError> {
        tuning.validate()?;
        let (inner_n2, outer_n2) = match id {
            LoopId::Inner => (tuning.n2, self.outer.cfg.tuning.n2),
            LoopId::Outer => (self.inner.cfg.tuning.n2, tuning.n2),
        };
        if inner_n2 as f64 * self.inner_period_s > outer_n2 as f64 * self.inner_period_s * self.m as f64 {
            return Err(ControlError::invalid(
                "n2",
                "the inner horizon N2·T_in must not exceed the outer horizon N2·T_out",
            )
            .into());
        }
        let lp = self.lp_mut(id);
        lp.gpc.set_tuning(tuning)?;
        lp.cfg.tuning = tuning;
        Ok(())
    }

    /// Replaces a loop's output limits and rate limit (engineering units, validated).
    pub fn set_limits(
        &mut self,
        id: LoopId,
        out_min: f64,
        out_max: f64,
        out_rate_max: f64,
    ) -> Result<(), CascadeError> {
        let mut cfg = self.lp(id).cfg.clone();
        cfg.out_min = out_min;
        cfg.out_max = out_max;
        cfg.out_rate_max = out_rate_max;
        validate_limits(&cfg)?;
        if id == LoopId::Outer && (out_min < self.inner.cfg.sp_min || out_max > self.inner.cfg.sp_max) {
            // The bound that is out, as sent.
            let field = if out_min < self.inner.cfg.sp_min { "out_min" } else { "out_max" };
            return Err(
                ControlError::invalid(field, "outer output limits must lie within the inner setpoint limits").into()
            );
        }
        let c = constraints_pct(&cfg);
        let lp = self.lp_mut(id);
        lp.gpc.set_constraints(c)?;
        lp.pi.set_constraints(c)?;
        lp.cfg = cfg;
        // A manual target outside the new limits would be held hidden at the limit and taken up
        // again by a later widening, with no operator asking: it is the limit from now on.
        let target = lp.man_target;
        lp.hold_at(target);
        Ok(())
    }

    /// Identification controls: run/freeze, `β_min`, covariance reset. Validated first; on error
    /// nothing changes.
    pub fn set_identification(
        &mut self,
        id: LoopId,
        enabled: Option<bool>,
        beta_min: Option<f64>,
        reset: bool,
    ) -> Result<(), CascadeError> {
        let lp = self.lp_mut(id);
        if let Some(b) = beta_min {
            lp.ident.set_beta_min(b)?;
            lp.cfg.rls.beta_min = b;
        }
        if let Some(on) = enabled {
            lp.ident.set_mode(if on { IdentMode::Run } else { IdentMode::Freeze });
            lp.cfg.identification = on;
        }
        if reset {
            lp.ident.reset_covariance();
        }
        Ok(())
    }

    /// Restores a loop's identifier (estimate and covariance, e.g. after a restart) and hands
    /// its accepted model to the GPC. Validated first; on error nothing changes.
    pub fn restore_identifier(&mut self, id: LoopId, theta: &[f64], p: &[f64]) -> Result<(), CascadeError> {
        let lp = self.lp_mut(id);
        let mut ident = lp.ident.clone();
        ident.restore(theta, p)?;
        let mut gpc = lp.gpc.clone();
        gpc.update_coefficients(ident.good_a(), ident.good_b())?;
        lp.ident = ident;
        lp.gpc = gpc;
        lp.report.model_gain = lp.gpc.model().steady_state_gain();
        Ok(())
    }

    /// Hands a loop a given model (`A = [1, a1 …]`, `B`, delay as in [`ModelSpec`], normalised
    /// units), one identified offline or saved earlier: the GPC uses it from the next sample,
    /// and the identifier takes it as its estimate and accepted model (so identification, if it
    /// runs, moves on from it; covariance kept). The orders and delay must be the loop's, and
    /// the model must pass the loop's checks. On PI the PI is re-tuned from it by SIMC (a tuning
    /// change is bumpless in its velocity form). Validated first; on error nothing changes.
    pub fn load_model(&mut self, id: LoopId, spec: &ModelSpec) -> Result<(), CascadeError> {
        let algorithm = self.algorithm;
        let lp = self.lp_mut(id);
        let delay = lp.gpc.model().delay();
        if spec.delay != delay {
            return Err(ControlError::invalid(
                "delay",
                format!("the loop's delay is {delay} samples; another delay needs a configuration change"),
            )
            .into());
        }
        let Some((&first, a_tail)) = spec.a.split_first() else {
            return Err(ControlError::invalid("a", "needs [1, a1 …]").into());
        };
        if first != 1.0 {
            return Err(ControlError::invalid("a", "must start with 1 (A = [1, a1 …])").into());
        }
        let mut ident = lp.ident.clone();
        ident.set_estimate(a_tail, &spec.b)?;
        // What the tuning in use cannot make a controller of is the model's fault here (the
        // request has no tuning in it): named `b`, with the reason.
        let unusable =
            |e: ControlError| ControlError::invalid("b", format!("the loop's tuning cannot use this model: {e}"));
        let mut gpc = lp.gpc.clone();
        gpc.update_coefficients(ident.good_a(), ident.good_b()).map_err(unusable)?;
        let pi = match algorithm {
            // The FOPDT fit is of the model; SIMC's own refusals are of the configuration
            // (`pi_tau_c_s`) and keep their field.
            Algorithm::Pi => Some(simc(&fopdt(gpc.model(), lp.period_s).map_err(unusable)?, lp.cfg.pi_tau_c_s)?),
            Algorithm::Gpc => None,
        };
        if let Some(t) = pi {
            lp.pi.set_tuning(t)?;
        }
        lp.ident = ident;
        lp.gpc = gpc;
        lp.report.model_gain = lp.gpc.model().steady_state_gain();
        // A rejection before the load says nothing of this model; the next one is reported.
        lp.rejected_run = false;
        lp.unusable_run = false;
        Ok(())
    }

    /// One loop's part of the last report.
    pub fn loop_report(&self, id: LoopId) -> &LoopReport {
        match id {
            LoopId::Outer => &self.report.outer,
            LoopId::Inner => &self.report.inner,
        }
    }

    /// A loop's local setpoint now (the report shows it from the next sample on).
    pub fn setpoint(&self, id: LoopId) -> f64 {
        self.lp(id).sp
    }

    /// The manual output target of a loop.
    pub fn manual_target(&self, id: LoopId) -> f64 {
        self.lp(id).man_target
    }

    /// Where a loop's output is going in MAN (at its rate limit): `None` in AUTO or CAS, for the
    /// inner loop before the drive's speed is known (MAN then commands the speed the drive
    /// reports), and for the outer loop while the cascade is open (its output then tracks the
    /// inner setpoint, whatever is set).
    pub fn manual_output_target(&self, id: LoopId) -> Option<f64> {
        let held = match id {
            LoopId::Inner => self.man_source != ManSource::Pending,
            LoopId::Outer => self.modes.inner == Mode::Cas,
        };
        (self.modes.get(id) == Mode::Man && held).then(|| self.lp(id).man_target)
    }

    /// Re-tunes a loop's PI by SIMC from the model its GPC uses now.
    pub fn retune_pi(&mut self, id: LoopId) -> Result<PiTuning, CascadeError> {
        let lp = self.lp_mut(id);
        let t = simc(&fopdt(lp.gpc.model(), lp.period_s)?, lp.cfg.pi_tau_c_s)?;
        lp.pi.set_tuning(t)?;
        Ok(t)
    }

    /// Switches both loops to `algorithm`, bumplessly: the new controllers start from the applied
    /// outputs. Switching to PI tunes both PIs by SIMC from the models the GPCs use now (the
    /// identified ones) and freezes identification, since a fixed PI would not use it; switching
    /// to GPC hands the GPCs the identifiers' last accepted models.
    pub fn set_algorithm(&mut self, algorithm: Algorithm) -> Result<(), CascadeError> {
        if algorithm == self.algorithm {
            return Ok(());
        }
        match algorithm {
            // Both loops' new controllers are made first and put in place only once both are:
            // a refused switch changes neither loop.
            Algorithm::Pi => {
                let mut pis = [self.outer.pi.clone(), self.inner.pi.clone()];
                for (pi, lp) in pis.iter_mut().zip([&self.outer, &self.inner]) {
                    pi.set_tuning(simc(&fopdt(lp.gpc.model(), lp.period_s)?, lp.cfg.pi_tau_c_s)?)?;
                    pi.reset();
                }
                for (lp, pi) in [&mut self.outer, &mut self.inner].into_iter().zip(pis) {
                    lp.pi = pi;
                    lp.ident.set_mode(IdentMode::Freeze);
                    lp.cfg.identification = false;
                }
            }
            Algorithm::Gpc => {
                let mut gpcs = [self.outer.gpc.clone(), self.inner.gpc.clone()];
                for (gpc, lp) in gpcs.iter_mut().zip([&self.outer, &self.inner]) {
                    gpc.update_coefficients(lp.ident.good_a(), lp.ident.good_b())?;
                }
                for (lp, gpc) in [&mut self.outer, &mut self.inner].into_iter().zip(gpcs) {
                    lp.gpc = gpc;
                }
            }
        }
        self.algorithm = algorithm;
        Ok(())
    }

    /// One inner sample: record the measurements, run the outer loop when its window is full,
    /// then the inner loop. Returns the speed to command and everything computed.
    pub fn step(&mut self, input: CascadeInput) -> &CascadeReport {
        self.report.events.clear();
        self.tick += 1;
        self.outer.report.ran = false;
        let u_app = if input.speed_applied.is_finite() { input.speed_applied } else { self.inner.out };
        let drive_limited = self.inner.drive_limited(u_app, input.read_back);

        // ---- Inner: record.
        let inner_inhibit = match self.modes.inner {
            Mode::Man => Some(SkipReason::Manual),
            _ if self.inner.report.saturated != Saturation::None => Some(SkipReason::Saturated),
            _ => None,
        };
        let u_known = input.speed_applied.is_finite();
        self.inner.observe(input.thick_um, u_app, u_known, inner_inhibit, self.algorithm, &mut self.report.events);

        // ---- Outer: window of M thin-film scans (and the thick sheet under gauge 1 meanwhile).
        if let (true, Some(v)) = (self.inner.pv_good, self.inner.pv) {
            self.window_thick_sum += v;
            self.window_thick_good += 1;
        }
        if let Some(v) = input.thin_um.filter(|v| v.is_finite()) {
            self.window_sum += v;
            self.window_good += 1;
        }
        self.window_len += 1;
        if self.window_len >= self.m {
            self.outer_sample();
        }

        // ---- Inner setpoint and output.
        let inner_rate = self.inner.cfg.out_rate_max;
        // Held while the last scan was bad or the drum could not follow (saturated, limited).
        let hold = self.inner.ramp_held();
        self.inner.advance_ramp(hold);
        let (working_sp, tracking, out) = match self.modes.inner {
            Mode::Man => {
                if self.inner.cfg.sp_tracks_pv
                    && let Some(pv) = self.inner.pv
                {
                    self.inner.sp = pv.clamp(self.inner.cfg.sp_min, self.inner.cfg.sp_max);
                    self.inner.ramp = None;
                }
                self.inner.report.solve = None;
                let within = (self.inner.cfg.out_min..=self.inner.cfg.out_max).contains(&u_app);
                if self.man_source == ManSource::Pending && self.drive_heard && self.line_ready && within {
                    self.inner.man_target = u_app;
                    self.man_source = ManSource::Drive;
                }
                let out = match self.man_source {
                    // The speed the drive reports, as it is (out of limits too: nothing moves
                    // before an operator says where to).
                    ManSource::Pending => u_app,
                    _ => self.inner.ramp(u_app, self.inner.man_target, inner_rate),
                };
                (self.inner.sp, false, out)
            }
            mode => {
                let cas = mode == Mode::Cas;
                let wsp = if cas { self.plan_at(self.plan_age) } else { self.inner.sp };
                if self.inner.pv_good {
                    let n2 = self.inner.gpc.tuning().n2;
                    let s = self.inner.cfg.scaling;
                    let reference = if cas {
                        self.w2.clear();
                        for j in 1..=n2 {
                            let w = self.plan_at(self.plan_age + j);
                            self.w2.push(s.pv_to_pct(w));
                        }
                        Reference { setpoint: s.pv_to_pct(wsp), future: Some(&self.w2) }
                    } else {
                        // AUTO: the local setpoint, and along a ramp the future reference.
                        self.inner.reference(&mut self.w2)
                    };
                    let out = self.inner.compute(self.algorithm, &reference, u_app, MoveBlock::default(), 0.0);
                    (wsp, false, out)
                } else {
                    self.inner.report.solve = None;
                    if self.inner.bad > self.inner.cfg.max_bad_samples {
                        self.shed("thick-sheet measurement lost");
                    }
                    (wsp, true, self.inner.ramp(u_app, u_app, inner_rate))
                }
            }
        };
        self.inner.out = out;
        if self.modes.inner == Mode::Man && tracking {
            self.inner.hold_at(out);
        }
        self.plan_age += 1;

        // Outer output tracking and manual ramp between outer samples.
        if self.modes.inner != Mode::Cas {
            self.outer.out = self.inner.sp;
            self.outer.hold_at(self.inner.sp);
        } else if self.modes.outer == Mode::Man {
            let rate = self.outer.cfg.out_rate_max / self.m as f64;
            let next = self.outer.ramp(self.plan_at(self.plan_age.saturating_sub(1)), self.outer.man_target, rate);
            if (next - self.outer.out).abs() > 0.0 || self.plan.len() != 1 {
                self.plan.clear();
                self.plan.push(next);
                self.plan_age = 0;
            }
            self.outer.out = next;
        }

        // ---- Reports.
        let inner_sat = match self.inner.saturation(out) {
            Saturation::None => drive_limited,
            limit => limit,
        };
        let ir = &mut self.inner.report;
        ir.dout = out - u_app;
        ir.mode = self.modes.inner;
        ir.pv = self.inner.pv;
        ir.pv_good = self.inner.pv_good;
        ir.bad_samples = self.inner.bad;
        ir.sp = self.inner.sp;
        ir.working_sp = working_sp;
        ir.out = out;
        ir.saturated = inner_sat;
        ir.tracking = tracking;
        ir.ran = true;
        let outer_sat = self.outer.saturation(self.outer.out);
        let or = &mut self.outer.report;
        or.mode = self.modes.outer;
        or.pv = self.outer.pv;
        or.pv_good = self.outer.pv_good;
        or.bad_samples = self.outer.bad;
        or.sp = self.outer.sp;
        or.working_sp = self.outer.sp;
        or.out = self.outer.out;
        or.tracking = self.modes.inner != Mode::Cas;
        or.saturated = outer_sat;
        self.report.tick = self.tick;
        self.report.speed_cmd = out;
        self.report.inner = self.inner.report;
        self.report.outer = self.outer.report;
        &self.report
    }

    /// `u1` planned for `k` inner samples after the plan was made (ZOH of the outer sequence).
    fn plan_at(&self, k: usize) -> f64 {
        let idx = (k / self.m).min(self.plan.len().saturating_sub(1));
        self.plan.get(idx).copied().unwrap_or(self.inner.sp)
    }

    fn outer_sample(&mut self) {
        let min_good = self.m.div_ceil(2);
        let mean = (self.window_good >= min_good).then(|| self.window_sum / self.window_good as f64);
        let thick_mean =
            (self.window_thick_good >= min_good).then(|| self.window_thick_sum / self.window_thick_good as f64);
        self.window_sum = 0.0;
        self.window_good = 0;
        self.window_len = 0;
        self.window_thick_sum = 0.0;
        self.window_thick_good = 0;
        // Anti-windup: the direction (in inner-setpoint terms) the saturated inner loop cannot
        // follow, from the expected sign of the inner gain.
        let inner_sign = match self.inner.cfg.checks.gain_sign {
            GainSign::Negative => -1.0,
            GainSign::Positive => 1.0,
            GainSign::Any => self.inner.report.model_gain.map_or(0.0, f64::signum),
        };
        let blocked_dir = match self.inner.report.saturated {
            Saturation::High => inner_sign,
            Saturation::Low => -inner_sign,
            Saturation::None => 0.0,
        };
        // The outer loop's applied output is the setpoint the inner loop followed, except that
        // while the inner loop is saturated it is the thick sheet actually achieved (external
        // reset feedback): a setpoint beyond what the drum can deliver was not applied. This
        // re-initialisation may move the cascade setpoint by more than the outer rate limit,
        // towards the measurement; the drum itself never moves faster than its own rate limit.
        let mut u1_applied = match self.modes.inner {
            // `plan_age` samples have passed since the plan was made; the last one followed
            // the value at age `plan_age − 1` (the first planned value, receding horizon).
            Mode::Cas => self.plan_at(self.plan_age.saturating_sub(1)),
            _ => self.inner.sp,
        };
        if let (Mode::Cas, Some(pv)) = (self.modes.inner, self.inner.pv)
            && ((blocked_dir < 0.0 && u1_applied < pv) || (blocked_dir > 0.0 && u1_applied > pv))
        {
            u1_applied = pv.clamp(self.outer.cfg.out_min, self.outer.cfg.out_max);
        }
        let inhibit = match (self.modes.outer, self.inner.report.saturated, self.outer.report.saturated) {
            (Mode::Man, _, _) => Some(SkipReason::Manual),
            (_, Saturation::None, Saturation::None) => None,
            _ => Some(SkipReason::Saturated),
        };
        // The outer model's input is the thick sheet actually delivered (the window mean at
        // gauge 1), not the setpoint: a thick-sheet transient the inner loop is already removing
        // is then predicted to pass through the thin film and is not corrected a second time.
        // The inner loop's remaining error is a known step of the input now (`pending`): it will
        // bring the thick sheet to the setpoint in force. PI has no predictor to tell it this and
        // acts from the setpoint (`u1_applied`), but the GPC history and the identifier take the
        // thick sheet under PI too, so a switch back to GPC finds no false step in them.
        // Without good thick-sheet scans in the window the last mean is held (switching to the
        // setpoint would put a false step into the history) and the identifier sees a break.
        if thick_mean.is_some() {
            self.last_thick_mean = thick_mean;
        }
        let u1_hist = thick_mean.or(self.last_thick_mean).unwrap_or(u1_applied);
        let inhibit = match inhibit {
            None if thick_mean.is_none() => Some(SkipReason::BadData),
            other => other,
        };
        let so = self.outer.cfg.scaling;
        let pending_pct = so.out_to_pct(u1_applied) - so.out_to_pct(u1_hist);
        self.outer.observe(mean, u1_hist, thick_mean.is_some(), inhibit, self.algorithm, &mut self.report.events);
        self.outer.report.ran = true;
        // Over CAS the inner loop holds its output on bad thick-sheet scans (as it does when
        // saturated): while it has held for more than this sample, it does not follow a new
        // setpoint, so the outer loop does not give one. One bad scan (a spike) is not a hold:
        // the inner loop follows the plan again at the next sample, and skipping the outer
        // sample for it would cost a whole outer period.
        let inner_held = self.modes.inner == Mode::Cas && !self.inner.pv_good && self.inner.bad > 1;
        // The setpoint ramp waits while the thin-film window just taken is bad or either loop
        // cannot follow (saturated, or the inner loop holding).
        let hold = self.outer.ramp_held() || self.inner.report.saturated != Saturation::None || inner_held;
        self.outer.advance_ramp(hold);
        if self.modes.outer != Mode::Auto || self.modes.inner != Mode::Cas {
            self.outer.report.solve = None;
            return;
        }
        if !self.outer.pv_good || inner_held {
            self.outer.report.solve = None;
            self.plan.clear();
            self.plan.push(u1_applied);
            self.plan_age = 0;
            self.outer.out = u1_applied;
            if !self.outer.pv_good && self.outer.bad > self.outer.cfg.max_bad_samples {
                let t = self.modes;
                if let Ok(tr) = t.request(LoopId::Outer, Mode::Man, &self.conditions()) {
                    self.apply_transition(&tr);
                    // Beyond the cap: a forced mode change is never lost.
                    self.report.events.push(CascadeEvent::ModeForced {
                        loop_id: LoopId::Outer,
                        from: Mode::Auto,
                        to: Mode::Man,
                        reason: "thin-film measurement lost",
                    });
                }
            }
            return;
        }
        // Do not push further into a saturated inner loop.
        let block = MoveBlock { increase: blocked_dir > 0.0, decrease: blocked_dir < 0.0 };
        let s = self.outer.cfg.scaling;
        let reference = self.outer.reference(&mut self.w1);
        let first = self.outer.compute(self.algorithm, &reference, u1_applied, block, pending_pct);
        self.plan.clear();
        match self.algorithm {
            Algorithm::Gpc => {
                // The GPC's moves keep the limits, and bring an output left outside them (limits
                // narrowed past it) back at the rate limit: the clamp only guards against
                // rounding, widened to the applied value so it never makes that return a jump.
                let lo = self.outer.cfg.out_min.min(u1_applied);
                let hi = self.outer.cfg.out_max.max(u1_applied);
                let mut u = s.out_to_pct(u1_applied);
                for du in &self.outer.gpc.report().planned_du {
                    u += du;
                    self.plan.push(s.out_from_pct(u).clamp(lo, hi));
                }
            }
            Algorithm::Pi => self.plan.push(first),
        }
        self.plan_age = 0;
        self.outer.out = self.plan[0];
        self.outer.report.dout = self.outer.out - u1_applied;
    }
}
