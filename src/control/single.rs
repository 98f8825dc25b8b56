//! A single feedback loop, thin film → cast-drum speed: the "traditional single feedback loop"
//! the paper's cascade improves on, kept as the comparison baseline.
//!
//! It is one [`cascade`](super::cascade) loop on its own: the same GPC (or PI), identifier,
//! limits, measurement hold and bumpless `MAN ↔ AUTO`, with no cascade above it. The thin film is
//! measured every scan, so the loop runs at the scan period and its model carries the whole
//! transport delay from the drum to gauge 2.

use super::ControlError;
use super::cascade::{
    Algorithm, CascadeError, CascadeEvent, EVENTS_CAP, Loop, LoopConfig, LoopReport, Saturation, SpeedReadBack,
    check_ramp_rate,
};
use super::gpc::MoveBlock;
use super::modes::{Conditions, LoopId, Mode, ModeError, ModeState};
use super::rls::{IdentMode, SkipReason};
use serde::{Deserialize, Serialize};

/// The single loop's settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SingleLoopConfig {
    /// Sample and control period (s): one thin-film scan.
    pub period_s: f64,
    /// GPC or PI.
    pub algorithm: Algorithm,
    /// The loop: thin film (µm) → drum speed (m/min).
    #[serde(rename = "loop")]
    pub lp: LoopConfig,
}

/// Thin film → cast-drum speed, one loop.
#[derive(Debug, Clone)]
pub struct SingleLoop {
    algorithm: Algorithm,
    lp: Loop,
    mode: Mode,
    events: super::Reserved<CascadeEvent>,
    /// The future reference along a ramp (capacity `MAX_N2`).
    w: super::Reserved<f64>,
    /// The drive can follow a command ([`SingleLoop::set_line_ready`]).
    line_ready: bool,
}

impl SingleLoop {
    /// Builds the loop in MAN, its output at `initial_out` (the line's speed).
    pub fn new(cfg: SingleLoopConfig, initial_out: f64) -> Result<Self, ControlError> {
        if !(cfg.period_s > 0.0) || !cfg.period_s.is_finite() {
            return Err(ControlError::invalid("period_s", "must be finite and > 0"));
        }
        if !initial_out.is_finite() {
            return Err(ControlError::invalid("initial_out", "the line's speed must be a finite number"));
        }
        let lp = Loop::new(LoopId::Inner, cfg.lp, cfg.period_s, initial_out)?;
        Ok(Self {
            algorithm: cfg.algorithm,
            lp,
            mode: Mode::Man,
            events: super::Reserved::with_capacity(EVENTS_CAP + 1),
            w: super::Reserved::with_capacity(crate::control::gpc::MAX_N2),
            line_ready: true,
        })
    }

    /// Mode (`MAN` or `AUTO`).
    pub fn mode(&self) -> Mode {
        self.mode
    }

    /// The last step's report.
    pub fn report(&self) -> &LoopReport {
        &self.lp.report
    }

    /// Events of the last step.
    pub fn events(&self) -> &[CascadeEvent] {
        &self.events
    }

    /// The GPC (model, tuning, plan).
    pub fn gpc(&self) -> &crate::control::Gpc {
        &self.lp.gpc
    }

    /// Whether the drive can follow a command (from its status; ready until told otherwise).
    pub fn set_line_ready(&mut self, ready: bool) {
        self.line_ready = ready;
    }

    /// Requests `MAN` or `AUTO`; `AUTO` needs a good measurement, an accepted model and a
    /// drive that is ready.
    pub fn set_mode(&mut self, mode: Mode) -> Result<(), CascadeError> {
        if mode == Mode::Cas {
            return Err(ModeError::NoCasOnSingle.into());
        }
        let c = Conditions {
            inner_pv_good: self.lp.pv_good,
            outer_pv_good: false,
            inner_ready: self.lp.ident.good_gain().is_some(),
            outer_ready: false,
            line_ready: self.line_ready,
            cascade_sp_in_range: false,
        };
        let t = ModeState { outer: Mode::Man, inner: self.mode }.request(LoopId::Inner, mode, &c)?;
        if t.to.inner != self.mode {
            // As in the cascade: a mode change ends a ramp where it got to.
            self.lp.ramp = None;
        }
        if t.to.inner == Mode::Auto && self.mode != Mode::Auto {
            if self.lp.cfg.sp_tracks_pv
                && let Some(pv) = self.lp.pv
            {
                self.lp.sp = pv.clamp(self.lp.cfg.sp_min, self.lp.cfg.sp_max);
            }
            self.lp.pi.reset();
        }
        if t.to.inner == Mode::Man {
            let out = self.lp.out;
            self.lp.hold_at(out);
        }
        self.mode = t.to.inner;
        Ok(())
    }

    /// Sets the setpoint (within its limits).
    pub fn set_setpoint(&mut self, value: f64) -> Result<(), CascadeError> {
        self.lp.check_sp(value)?;
        self.lp.sp = value;
        self.lp.ramp = None;
        Ok(())
    }

    /// Moves the setpoint to `target` at `rate_per_min` (µm per minute), one step per sample, as
    /// [`crate::control::cascade::Cascade::set_setpoint_ramp`] does. On error nothing changes.
    pub fn set_setpoint_ramp(&mut self, target: f64, rate_per_min: f64) -> Result<(), CascadeError> {
        check_ramp_rate(rate_per_min)?;
        if self.mode != Mode::Auto {
            return Err(CascadeError::WrongMode("a setpoint ramp needs the loop in AUTO"));
        }
        self.lp.check_sp(target)?;
        Ok(self.lp.start_ramp(target, rate_per_min)?)
    }

    /// Sets the manual output target (MAN only).
    pub fn set_output(&mut self, value: f64) -> Result<(), CascadeError> {
        if self.mode != Mode::Man {
            return Err(CascadeError::WrongMode("the output can only be set in MAN"));
        }
        let c = &self.lp.cfg;
        if !value.is_finite() || value < c.out_min || value > c.out_max {
            return Err(ControlError::invalid(
                "value",
                format!("output must be within [{}, {}]", c.out_min, c.out_max),
            )
            .into());
        }
        self.lp.man_target = value;
        Ok(())
    }

    /// Identification controls: run/freeze and covariance reset.
    pub fn set_identification(&mut self, enabled: Option<bool>, reset: bool) -> Result<(), CascadeError> {
        if let Some(on) = enabled {
            self.lp.ident.set_mode(if on { IdentMode::Run } else { IdentMode::Freeze });
            self.lp.cfg.identification = on;
        }
        if reset {
            self.lp.ident.reset_covariance();
        }
        Ok(())
    }

    /// One sample: the thin-film scan mean (`None` when stale or bad) and the speed the drive
    /// applied (`read_back`: what that speed is). Returns the speed to command.
    pub fn step(&mut self, thin_um: Option<f64>, speed_applied: f64, read_back: SpeedReadBack) -> f64 {
        self.events.clear();
        let u_app = if speed_applied.is_finite() { speed_applied } else { self.lp.out };
        let drive_limited = self.lp.drive_limited(u_app, read_back);
        let inhibit = match self.mode {
            Mode::Man => Some(SkipReason::Manual),
            _ if self.lp.report.saturated != Saturation::None => Some(SkipReason::Saturated),
            _ => None,
        };
        let u_known = speed_applied.is_finite();
        self.lp.observe(thin_um, u_app, u_known, inhibit, self.algorithm, &mut self.events);
        let rate = self.lp.cfg.out_rate_max;
        // Held while the measurement is bad or the drum saturated, as in the cascade.
        let hold = self.lp.ramp_held();
        self.lp.advance_ramp(hold);
        let (out, tracking) = match self.mode {
            Mode::Auto if self.lp.pv_good => {
                let reference = self.lp.reference(&mut self.w);
                (self.lp.compute(self.algorithm, &reference, u_app, MoveBlock::default(), 0.0), false)
            }
            Mode::Auto => {
                self.lp.report.solve = None;
                if self.lp.bad > self.lp.cfg.max_bad_samples {
                    self.mode = Mode::Man;
                    self.lp.ramp = None;
                    self.lp.hold_at(u_app);
                    // Beyond the cap: a forced mode change is never lost.
                    self.events.push(CascadeEvent::ModeForced {
                        loop_id: LoopId::Inner,
                        from: Mode::Auto,
                        to: Mode::Man,
                        reason: "thin-film measurement lost",
                    });
                }
                (self.lp.ramp(u_app, u_app, rate), true)
            }
            _ => {
                self.lp.report.solve = None;
                if self.lp.cfg.sp_tracks_pv
                    && let Some(pv) = self.lp.pv
                {
                    self.lp.sp = pv.clamp(self.lp.cfg.sp_min, self.lp.cfg.sp_max);
                    self.lp.ramp = None;
                }
                (self.lp.ramp(u_app, self.lp.man_target, rate), false)
            }
        };
        self.lp.out = out;
        let saturated = match self.lp.saturation(out) {
            Saturation::None => drive_limited,
            limit => limit,
        };
        let r = &mut self.lp.report;
        r.mode = self.mode;
        r.pv = self.lp.pv;
        r.pv_good = self.lp.pv_good;
        r.bad_samples = self.lp.bad;
        r.sp = self.lp.sp;
        r.working_sp = self.lp.sp;
        r.dout = out - u_app;
        r.out = out;
        r.saturated = saturated;
        r.tracking = tracking;
        r.ran = true;
        out
    }
}
