//! An identification experiment on the live line: a PRBS on one loop's local setpoint
//! ([`crate::control::excitation`]) for a set time, so its identifier sees an excitation
//! independent of the noise.
//!
//! Commissioning step 1 excites the inner loop (AUTO, outer open), step 2 the outer loop (AUTO,
//! inner in CAS). The sequence advances once per sample *of the loop excited* (every inner
//! tick, or after each outer sample), so the outer loop sees a PRBS at its own rate, not a
//! square wave. An experiment needs the loop's identification running. It ends by itself when
//! its time is up, and at once when the loop is about to leave the mode it started in (an
//! operator, or a shed, in the tick of the shed), when its identification is frozen (also by a
//! switch to PI), when an operator sets that loop's setpoint (the operator's value stays), on a
//! stop request, or when the control task stops; except after an operator's setpoint the local
//! setpoint goes back to the value it had at the start. Only one experiment runs at a time. It
//! is not resumed after a restart: the state saved meanwhile holds the base setpoint, never an
//! excited one.
//!
//! A running experiment is a planned deviation: the deviation alarms judge its loop against the
//! base setpoint, and both loops with the limit widened by the amplitude.

use crate::control::excitation::SampledPrbs;
use crate::control::modes::{LoopId, Mode};
use serde::Serialize;
use std::fmt;

/// Largest amplitude (± % of the setpoint).
pub const MAX_AMPLITUDE_PCT: f64 = 5.0;
/// Longest experiment (s of line time).
pub const MAX_DURATION_S: f64 = 24.0 * 3600.0;
/// Shortest hold of one level, in loop samples, when none is asked for: three for the inner
/// loop, two for the outer (its samples are eight times longer), as the offline commissioning.
pub fn default_hold_samples(lp: LoopId) -> f64 {
    match lp {
        LoopId::Inner => 3.0,
        LoopId::Outer => 2.0,
    }
}

/// What an engineer asks for.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExcitationRequest {
    /// Amplitude (± % of the setpoint at the start).
    pub amplitude_pct: f64,
    /// Length (s of line time).
    pub duration_s: f64,
    /// Shortest time at one level (s); `None`: [`default_hold_samples`] loop samples.
    pub min_hold_s: Option<f64>,
}

/// A refused request: the field and why.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{field}: {message}")]
pub struct ExcitationError {
    /// `amplitude_pct`, `duration_s` or `min_hold_s`.
    pub field: &'static str,
    /// What is wrong.
    pub message: String,
}

impl ExcitationRequest {
    /// Checks the request against the loop's setpoint, its limits and sample time
    /// (`loop_period_s`); returns the hold in loop samples (the asked one rounded up).
    pub fn validate(
        &self,
        lp: LoopId,
        base_sp: f64,
        sp_limits: (f64, f64),
        loop_period_s: f64,
    ) -> Result<u32, ExcitationError> {
        let err = |field, message: String| Err(ExcitationError { field, message });
        let a = self.amplitude_pct;
        if !a.is_finite() || a <= 0.0 || a > MAX_AMPLITUDE_PCT {
            return err("amplitude_pct", format!("must be within (0, {MAX_AMPLITUDE_PCT}] %"));
        }
        let (lo, hi) = (base_sp * (1.0 - a / 100.0), base_sp * (1.0 + a / 100.0));
        if lo < sp_limits.0 || hi > sp_limits.1 {
            return err(
                "amplitude_pct",
                format!(
                    "±{a} % around {base_sp} gives {lo:.2} … {hi:.2}, outside the setpoint limits {} … {}",
                    sp_limits.0, sp_limits.1
                ),
            );
        }
        let hold_s = self.min_hold_s.unwrap_or(default_hold_samples(lp) * loop_period_s);
        // Four holds, rounded up to whole samples, fit in the longest experiment.
        let hold_max_s = MAX_DURATION_S / 4.0;
        // (A non-finite or huge hold saturates the count, and is refused below.)
        let samples = (hold_s / loop_period_s - 1e-9).ceil().max(1.0) as u32;
        let hold_used_s = f64::from(samples) * loop_period_s;
        if !hold_s.is_finite() || hold_s < loop_period_s || hold_used_s > hold_max_s {
            return err(
                "min_hold_s",
                format!(
                    "must be at least one sample of the {lp} loop ({loop_period_s} s) and at most {hold_max_s} s (a quarter of the longest experiment)"
                ),
            );
        }
        let d = self.duration_s;
        if !d.is_finite() || d > MAX_DURATION_S {
            return err(
                "duration_s",
                format!("must be finite and at most {MAX_DURATION_S} s ({} min)", MAX_DURATION_S / 60.0),
            );
        }
        if d < 4.0 * hold_used_s {
            return err(
                "duration_s",
                format!(
                    "must be at least four holds of {hold_used_s} s ({} s, {} min) to switch a few times",
                    4.0 * hold_used_s,
                    4.0 * hold_used_s / 60.0
                ),
            );
        }
        Ok(samples)
    }
}

/// A running experiment, as the snapshot shows it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ExcitationStatus {
    /// The loop excited.
    #[serde(rename = "loop")]
    pub lp: LoopId,
    /// Amplitude (± %).
    pub amplitude_pct: f64,
    /// The local setpoint at the start, to which it returns.
    pub base_sp: f64,
    /// Shortest time at one level (s): whole samples of the loop.
    pub min_hold_s: f64,
    /// Start (line time, ms).
    pub started_ms: i64,
    /// Planned end (line time, ms).
    pub ends_ms: i64,
    /// Level now (−1 or +1).
    pub level: f64,
    /// Level switches so far.
    pub switches: u64,
}

/// Why an experiment ended.
#[derive(Debug, Clone, PartialEq)]
pub enum End {
    /// Its time was up.
    Completed,
    /// A stop request.
    Stopped,
    /// The loop left the mode it started in.
    ModeChanged(Mode),
    /// An operator set the loop's setpoint.
    SetpointChanged,
    /// The loop's identification was frozen (also by a switch to PI).
    IdentificationOff,
    /// The control task stopped.
    Shutdown,
    /// The cascade refused an excited setpoint.
    Refused(String),
}

impl End {
    /// Whether the setpoint goes back to its value at the start.
    pub fn restores(&self) -> bool {
        !matches!(self, End::SetpointChanged)
    }
}

impl fmt::Display for End {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            End::Completed => f.write_str("completed"),
            End::Stopped => f.write_str("stopped"),
            End::ModeChanged(m) => write!(f, "the loop went to {m}"),
            End::SetpointChanged => f.write_str("an operator set the setpoint"),
            End::IdentificationOff => f.write_str("identification was frozen"),
            End::Shutdown => f.write_str("the control task stopped"),
            End::Refused(e) => write!(f, "setpoint refused ({e})"),
        }
    }
}

/// One experiment.
#[derive(Debug, Clone)]
pub struct Experiment {
    status: ExcitationStatus,
    mode: Mode,
    prbs: SampledPrbs,
}

impl Experiment {
    /// Starts on `lp`, in `mode`, around `base_sp` at line time `now_ms`, holding each level at
    /// least `hold_samples` samples of the loop (`loop_period_s` each). It starts at the +1
    /// level, so [`Experiment::setpoint`] is the excited setpoint from the start.
    pub fn new(
        lp: LoopId,
        mode: Mode,
        base_sp: f64,
        req: &ExcitationRequest,
        (hold_samples, loop_period_s): (u32, f64),
        now_ms: i64,
    ) -> Self {
        let seed = (now_ms as u64) ^ if lp == LoopId::Inner { 0x1111 } else { 0x2222 };
        let prbs = SampledPrbs::new(seed, hold_samples);
        Self {
            status: ExcitationStatus {
                lp,
                amplitude_pct: req.amplitude_pct,
                base_sp,
                min_hold_s: f64::from(prbs.min_hold()) * loop_period_s,
                started_ms: now_ms,
                ends_ms: now_ms + (req.duration_s * 1000.0).round() as i64,
                level: prbs.level(),
                switches: 0,
            },
            mode,
            prbs,
        }
    }

    /// The excited setpoint now.
    pub fn setpoint(&self) -> f64 {
        self.status.base_sp * (1.0 + self.status.amplitude_pct / 100.0 * self.status.level)
    }

    /// The setpoint for the tick at `now_ms` with the loop in `mode` and its identification
    /// `identifying`, advancing the sequence when `new_sample` (the loop took a sample in the
    /// last step; never at the first tick, whose last step ran before the start); or why the
    /// experiment ends.
    pub fn step(&mut self, now_ms: i64, mode: Mode, identifying: bool, new_sample: bool) -> Result<f64, End> {
        if mode != self.mode {
            return Err(End::ModeChanged(mode));
        }
        if !identifying {
            return Err(End::IdentificationOff);
        }
        if now_ms >= self.status.ends_ms {
            return Err(End::Completed);
        }
        let level = self.prbs.step(new_sample);
        if level != self.status.level {
            self.status.switches += 1;
        }
        self.status.level = level;
        Ok(self.setpoint())
    }

    /// The mode the experiment runs in.
    pub fn mode(&self) -> Mode {
        self.mode
    }

    /// The loop excited.
    pub fn lp(&self) -> LoopId {
        self.status.lp
    }

    /// As the snapshot shows it.
    pub fn status(&self) -> &ExcitationStatus {
        &self.status
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn req(a: f64, d: f64, hold: Option<f64>) -> ExcitationRequest {
        ExcitationRequest { amplitude_pct: a, duration_s: d, min_hold_s: hold }
    }

    #[test]
    fn validation_names_the_field() {
        let v = |r: ExcitationRequest| r.validate(LoopId::Inner, 1000.0, (800.0, 1300.0), 15.0);
        assert_eq!(v(req(1.0, 1800.0, None)), Ok(3));
        assert_eq!(v(req(1.0, 1800.0, Some(45.0))), Ok(3));
        assert_eq!(v(req(1.0, 1800.0, Some(50.0))), Ok(4), "rounded up to whole samples");
        for (r, field) in [
            (req(0.0, 1800.0, None), "amplitude_pct"),
            (req(f64::NAN, 1800.0, None), "amplitude_pct"),
            (req(6.0, 1800.0, None), "amplitude_pct"),
            (req(1.0, 1800.0, Some(10.0)), "min_hold_s"),
            (req(1.0, 100.0, None), "duration_s"),
            (req(1.0, f64::INFINITY, None), "duration_s"),
            (req(1.0, 1e9, None), "duration_s"),
            // A hold four of which no experiment could hold.
            (req(1.0, 86_400.0, Some(30_000.0)), "min_hold_s"),
        ] {
            assert_eq!(v(r).unwrap_err().field, field, "{r:?}");
        }
        // ... also once rounded up to whole samples (105 s: 21 600 s becomes 21 630 s).
        let e = req(1.0, 86_400.0, Some(21_600.0)).validate(LoopId::Inner, 1000.0, (800.0, 1300.0), 105.0);
        assert_eq!(e.unwrap_err().field, "min_hold_s");
        // Outside the setpoint limits.
        let e = req(5.0, 1800.0, None).validate(LoopId::Inner, 1290.0, (800.0, 1300.0), 15.0).unwrap_err();
        assert_eq!(e.field, "amplitude_pct");
        assert!(e.message.contains("outside the setpoint limits"), "{}", e.message);
        // The outer loop's default hold is two of its samples.
        assert_eq!(req(0.5, 3600.0, None).validate(LoopId::Outer, 85.0, (60.0, 110.0), 120.0), Ok(2));
    }

    #[test]
    fn moves_around_the_base_then_ends_on_time_or_on_a_mode_change() {
        let r = req(1.0, 600.0, None);
        let mut x = Experiment::new(LoopId::Inner, Mode::Auto, 1000.0, &r, (3, 15.0), 0);
        assert_eq!(x.status().min_hold_s, 45.0);
        assert_eq!(x.setpoint(), 1010.0, "excited from the start, at +1");
        let mut seen = vec![x.setpoint()];
        let mut t = 0;
        let end = loop {
            match x.step(t, Mode::Auto, true, true) {
                Ok(sp) => seen.push(sp),
                Err(e) => break e,
            }
            t += 15_000;
        };
        assert_eq!(end, End::Completed);
        assert_eq!(seen.len(), 41, "the start and 600 s of 15 s ticks");
        assert!(seen.iter().all(|&sp| sp == 990.0 || sp == 1010.0), "{seen:?}");
        // The first level lasts its hold too: the start, the first tick (no sample yet) and
        // three samples.
        assert!(seen[..5].iter().all(|&sp| sp == 1010.0), "{seen:?}");
        assert!(seen.contains(&990.0) && seen.contains(&1010.0));
        let switches = seen.windows(2).filter(|w| w[0] != w[1]).count() as u64;
        assert_eq!(x.status().switches, switches);
        assert!(End::Completed.restores() && !End::SetpointChanged.restores());

        let mut x = Experiment::new(LoopId::Inner, Mode::Auto, 1000.0, &r, (3, 15.0), 0);
        assert!(x.step(0, Mode::Auto, true, true).is_ok());
        assert_eq!(x.step(15_000, Mode::Man, true, true), Err(End::ModeChanged(Mode::Man)));
        assert_eq!(x.step(15_000, Mode::Auto, false, true), Err(End::IdentificationOff));
    }

    #[test]
    fn advances_only_on_a_sample_of_the_loop() {
        // The outer loop: one advance per 8 ticks; the level never changes in between, and each
        // level lasts at least two outer samples.
        let r = req(0.5, 7200.0, None);
        let mut x = Experiment::new(LoopId::Outer, Mode::Auto, 85.0, &r, (2, 120.0), 0);
        assert_eq!(x.status().min_hold_s, 240.0);
        let mut per_sample = vec![x.setpoint()];
        for k in 0..480i64 {
            let sp = x.step(k * 15_000, Mode::Auto, true, k % 8 == 7).unwrap();
            if k % 8 == 7 {
                per_sample.push(sp);
            } else {
                assert_eq!(sp, *per_sample.last().unwrap(), "tick {k}");
            }
        }
        let mut run = 1;
        let mut runs = Vec::new();
        for w in per_sample.windows(2) {
            if w[0] == w[1] {
                run += 1;
            } else {
                runs.push(run);
                run = 1;
            }
        }
        assert!(runs.len() > 5, "{per_sample:?}");
        assert!(runs.iter().skip(1).all(|&n| n >= 2), "{runs:?}");
        // Not a square wave: the levels last different numbers of samples.
        assert!(runs.iter().skip(1).any(|&n| n > 2), "{runs:?}");
        // The first level is used by two outer samples at least: the first tick does not
        // advance, the outer samples before ticks 7 and 15 both see +1 (holds 1 and 2).
        assert!(runs[0] >= 2, "{runs:?}");
        assert_eq!(x.status().switches as usize, runs.len());
    }
}
