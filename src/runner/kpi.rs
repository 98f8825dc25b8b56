//! Key performance indicators of a run, from the deviation series of the KPI window (kept,
//! 8 bytes per sample, since the minimum-variance benchmark needs it anyway).

use crate::control::assess;
use serde::Serialize;

/// AR order of the minimum-variance benchmark of a run.
pub const MV_AR_ORDER: usize = 16;

/// The minimum-variance benchmark of a run's deviation ([`assess::harris`]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct MvBenchmark {
    /// Two standard deviations a minimum-variance controller would leave (% of setpoint).
    pub two_sigma_pct: f64,
    /// Harris index `η = σ²_mv / E[e²]` (0…1; 1 = nothing left to gain).
    pub harris: f64,
    /// Loop delay the bound assumes (inner samples).
    pub delay: usize,
}

/// Deviation statistics of one measurement against its setpoint.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct LoopKpi {
    /// Fraction (0…1) of the samples within ±`band_pct` of the setpoint.
    pub within_1pct: f64,
    /// Two standard deviations of the deviation (% of setpoint).
    pub two_sigma_pct: f64,
    /// Integral of the absolute deviation, ∫|PV − SP| dt (µm·s).
    pub iae: f64,
    /// Worst deviation (% of setpoint).
    pub max_dev_pct: f64,
    /// Mean deviation (% of setpoint).
    pub mean_err_pct: f64,
    /// Samples counted.
    pub samples: u64,
    /// Minimum-variance benchmark; `None` when the run is too short to estimate it.
    pub mv: Option<MvBenchmark>,
}

/// Accumulates a [`LoopKpi`].
#[derive(Debug, Clone, Default)]
pub struct KpiAcc {
    within: u64,
    iae: f64,
    /// Deviation of every sample (% of setpoint): the statistics and the benchmark come from it.
    series_pct: Vec<f64>,
}

impl KpiAcc {
    /// An accumulator with room for `samples` deviations.
    pub fn with_capacity(samples: usize) -> Self {
        Self { series_pct: Vec::with_capacity(samples), ..Self::default() }
    }

    /// Adds one sample of `dt_s` seconds.
    pub fn push(&mut self, pv: f64, sp: f64, dt_s: f64, band_pct: f64) {
        let e = pv - sp;
        let e_pct = 100.0 * e / sp;
        if e_pct.abs() <= band_pct {
            self.within += 1;
        }
        self.iae += e.abs() * dt_s;
        self.series_pct.push(e_pct);
    }

    /// The indicators so far, with the minimum-variance benchmark for a loop whose moves act
    /// `mv_delay` samples later.
    pub fn finish(&self, mv_delay: usize) -> LoopKpi {
        LoopKpi {
            mv: assess::harris(&self.series_pct, mv_delay, MV_AR_ORDER).ok().map(|a| MvBenchmark {
                two_sigma_pct: 2.0 * a.mv_sigma,
                harris: a.harris,
                delay: mv_delay,
            }),
            ..self.stats()
        }
    }

    /// The indicators so far without the benchmark (samples that are not one regulation run).
    pub fn stats(&self) -> LoopKpi {
        let s = &self.series_pct;
        let n = s.len().max(1) as f64;
        let mean = s.iter().sum::<f64>() / n;
        let var = (s.iter().map(|e| e * e).sum::<f64>() / n - mean * mean).max(0.0);
        LoopKpi {
            within_1pct: if s.is_empty() { 0.0 } else { self.within as f64 / n },
            two_sigma_pct: 2.0 * var.sqrt(),
            iae: self.iae,
            max_dev_pct: s.iter().fold(0.0, |m: f64, e| m.max(e.abs())),
            mean_err_pct: mean,
            samples: s.len() as u64,
            mv: None,
        }
    }
}

/// How the thin film came back after one event.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Recovery {
    /// The event.
    pub event: String,
    /// When it happened (s).
    pub at_s: f64,
    /// Time until the thin film was back within the band and stayed there for the hold time
    /// (s, the first time it did); 0 when it never left; `None` when it had not recovered by the
    /// next event or the end, or when that came too soon to judge (see `judged`). Events at the
    /// same instant share one entry.
    pub recovery_s: Option<f64>,
    /// The window until the next event or the end was long enough to see the event at the gauge
    /// and hold (its transport delay plus the hold time), or the film was seen to recover in it:
    /// a film that stayed in the band for a shorter window is not "recovered in 0 s", nor one
    /// still out of it "not recovered"; neither was seen to the end. Nor is a film back in the
    /// band, within that time, but not yet for the hold time when the window closed.
    pub judged: bool,
    /// Worst deviation until the next event (% of setpoint).
    pub max_dev_pct: f64,
    /// Swing past the setpoint against the first deviation (% of setpoint) while the film
    /// recovers: until one transport delay (`reach_s` of the event) and the hold time after it
    /// first came back into the band and held there for the hold time, so windup shows here and
    /// a later, unrelated swing (surging's other half-wave, drift) does not.
    pub overshoot_pct: f64,
}

/// Tracks the recovery after the current event.
#[derive(Debug, Clone)]
pub struct RecoveryTracker {
    band_pct: f64,
    hold_s: f64,
    current: Option<Open>,
    done: Vec<Recovery>,
}

#[derive(Debug, Clone)]
struct Open {
    event: String,
    at_s: f64,
    /// How long the event takes to reach the gauge (s).
    reach_s: f64,
    in_band_since: Option<f64>,
    /// Start of the first in-band stretch that lasted the hold time after leaving the band.
    recovered_at: Option<f64>,
    left: bool,
    first_sign: f64,
    max_dev: f64,
    overshoot: f64,
    last_t: f64,
}

impl RecoveryTracker {
    /// A tracker for a `band_pct` band that must hold for `hold_s`.
    pub fn new(band_pct: f64, hold_s: f64) -> Self {
        Self { band_pct, hold_s, current: None, done: Vec::new() }
    }

    /// A new event at `t_s`, seen at the gauge `reach_s` later (its transport delay), closes the
    /// previous one; events at the same instant share a window (and the longer reach).
    pub fn event(&mut self, label: String, t_s: f64, reach_s: f64) {
        if let Some(o) = self.current.as_mut()
            && (o.at_s - t_s).abs() < 1e-6
        {
            o.event = format!("{} + {label}", o.event);
            o.reach_s = o.reach_s.max(reach_s);
            return;
        }
        self.close();
        self.current = Some(Open {
            event: label,
            at_s: t_s,
            reach_s,
            in_band_since: Some(t_s),
            recovered_at: None,
            left: false,
            first_sign: 0.0,
            max_dev: 0.0,
            overshoot: 0.0,
            last_t: t_s,
        });
    }

    /// One thin-film sample: deviation in % of setpoint.
    pub fn sample(&mut self, t_s: f64, e_pct: f64) {
        let band = self.band_pct;
        let Some(o) = self.current.as_mut() else { return };
        o.last_t = t_s;
        o.max_dev = o.max_dev.max(e_pct.abs());
        if o.first_sign == 0.0 && e_pct.abs() > band {
            o.first_sign = e_pct.signum();
        }
        // A move the controller makes as the film comes back shows a transport delay later;
        // past that and the hold, the recovery is over.
        let settled = o.recovered_at.is_some_and(|r| t_s > r + self.hold_s + o.reach_s + 1e-9);
        if o.first_sign != 0.0 && !settled {
            o.overshoot = o.overshoot.max(-o.first_sign * e_pct);
        }
        if e_pct.abs() > band {
            o.left = true;
            o.in_band_since = None;
        } else if o.in_band_since.is_none() {
            o.in_band_since = Some(t_s);
        }
        if let (true, None, Some(since)) = (o.left, o.recovered_at, o.in_band_since)
            && t_s - since >= self.hold_s
        {
            o.recovered_at = Some(since);
        }
    }

    fn close(&mut self) {
        if let Some(o) = self.current.take() {
            // Recovered (or never left) is only known once the window covered the reach and the
            // hold; a recovery seen within it counts whatever the window.
            let long_enough = o.last_t - o.at_s >= o.reach_s + self.hold_s - 1e-9;
            // Back in the band, within the time the event takes to reach the gauge and hold, but
            // not yet for the hold time when the window closed: not seen to the end either. A
            // film that came back later than that is judged: not recovered in its time.
            let holding = o.left
                && o.in_band_since.is_some_and(|since| {
                    o.last_t - since < self.hold_s - 1e-9 && since - o.at_s < o.reach_s + self.hold_s
                });
            let judged = o.recovered_at.is_some() || (long_enough && !holding);
            let recovery_s = match (o.left, judged) {
                (true, _) => o.recovered_at.map(|since| since - o.at_s),
                (false, true) => Some(0.0),
                (false, false) => None,
            };
            self.done.push(Recovery {
                event: o.event,
                at_s: o.at_s,
                recovery_s,
                judged,
                max_dev_pct: o.max_dev,
                overshoot_pct: o.overshoot,
            });
        }
    }

    /// Closes the last event and returns every recovery.
    pub fn finish(mut self) -> Vec<Recovery> {
        self.close();
        self.done
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The statistics of a short series worked out by hand: the deviations are
    /// 0, +1, −1, +0.5 µm on 85 µm, i.e. 0, +1.176, −1.176, +0.588 %.
    #[test]
    fn the_statistics_of_a_known_series() {
        let mut k = KpiAcc::default();
        for pv in [85.0, 86.0, 84.0, 85.5] {
            k.push(pv, 85.0, 15.0, 1.0);
        }
        let s = k.stats();
        let e: Vec<f64> = [0.0, 1.0, -1.0, 0.5].iter().map(|d| 100.0 * d / 85.0).collect();
        let mean = e.iter().sum::<f64>() / 4.0;
        // Two-pass population variance, independent of the accumulator's formula.
        let sigma = (e.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / 4.0).sqrt();
        assert_eq!(s.samples, 4);
        assert_eq!(s.within_1pct, 0.5, "0 and +0.588 % are inside ±1 %");
        assert!((s.iae - 15.0 * 2.5).abs() < 1e-12, "∫|e| dt = 15 s · (0 + 1 + 1 + 0.5) µm");
        assert!((s.max_dev_pct - 100.0 / 85.0).abs() < 1e-12);
        assert!((s.mean_err_pct - 0.5 * 100.0 / 85.0 / 4.0).abs() < 1e-12);
        assert!((s.two_sigma_pct - 2.0 * sigma).abs() < 1e-12, "{} vs {}", s.two_sigma_pct, 2.0 * sigma);
        // Nothing counted: zeros, not NaN.
        let empty = KpiAcc::default().stats();
        assert_eq!((empty.samples, empty.within_1pct, empty.two_sigma_pct, empty.iae), (0, 0.0, 0.0, 0.0));
        assert_eq!((empty.max_dev_pct, empty.mean_err_pct), (0.0, 0.0));
    }

    /// Recovery: out of the band from 45 s to 90 s after an event at 0, back from 105 s and held
    /// 60 s: recovered in 105 s, the overshoot the swing past the setpoint; an event too close
    /// to the end to see is not judged.
    #[test]
    fn recovery_times_of_a_known_trace() {
        let mut r = RecoveryTracker::new(1.0, 60.0);
        r.event("step".into(), 0.0, 30.0);
        let trace = [0.2, 0.5, 0.9, 1.5, 2.0, 1.2, 1.1, -0.4, -0.6, 0.1, 0.0, 0.2, 0.1, 0.0];
        for (k, e) in trace.iter().enumerate() {
            r.sample(15.0 * k as f64, *e);
        }
        r.event("late".into(), 15.0 * trace.len() as f64, 30.0);
        r.sample(15.0 * trace.len() as f64 + 15.0, 0.0);
        let done = r.finish();
        assert_eq!(done.len(), 2);
        assert_eq!(done[0].recovery_s, Some(105.0), "{:?}", done[0]);
        assert!(done[0].judged);
        assert_eq!(done[0].max_dev_pct, 2.0);
        assert_eq!(done[0].overshoot_pct, 0.6, "first out above, then 0.6 % below");
        assert_eq!((done[1].recovery_s, done[1].judged), (None, false), "15 s of a 90 s window seen");
    }

    /// The overshoot is the swing while the film recovers (up to reach + hold after it is back
    /// for good), not a swing an hour later.
    #[test]
    fn the_overshoot_ends_with_the_recovery() {
        let mut r = RecoveryTracker::new(1.0, 60.0);
        r.event("step".into(), 0.0, 30.0);
        for (k, e) in [1.5, 0.3, -0.4, 0.1, 0.0, 0.1, 0.0, 0.0].iter().enumerate() {
            r.sample(15.0 * (k + 1) as f64, *e);
        }
        r.sample(3600.0, -0.8);
        let done = r.finish();
        assert_eq!(done[0].recovery_s, Some(30.0));
        assert_eq!(done[0].overshoot_pct, 0.4, "{:?}", done[0]);
    }

    /// Back in the band, but not yet for the hold time, when the next event comes: too soon to
    /// judge, not "not recovered". Still out of the band after a window long enough, or back only
    /// after the reach and the hold: not recovered.
    #[test]
    fn a_recovery_the_next_event_cuts_short_is_not_judged() {
        let mut r = RecoveryTracker::new(1.0, 60.0);
        r.event("a".into(), 0.0, 30.0);
        for (t, e) in [(15.0, 0.2), (30.0, 1.5), (45.0, 1.4), (60.0, 0.5), (75.0, 0.3), (90.0, 0.2)] {
            r.sample(t, e);
        }
        r.event("b".into(), 105.0, 30.0);
        for k in 0..8 {
            r.sample(105.0 + 15.0 * k as f64, 1.5);
        }
        // Back only after the reach and the hold (105 s after the event), cut short: judged.
        r.event("c".into(), 300.0, 30.0);
        for (t, e) in [(315.0, 1.5), (330.0, 1.5), (360.0, 1.5), (390.0, 1.5), (405.0, 0.2), (420.0, 0.2)] {
            r.sample(t, e);
        }
        r.event("d".into(), 435.0, 30.0);
        let done = r.finish();
        assert_eq!((done[0].recovery_s, done[0].judged), (None, false), "{:?}", done[0]);
        assert_eq!((done[1].recovery_s, done[1].judged), (None, true), "{:?}", done[1]);
        assert_eq!((done[2].recovery_s, done[2].judged), (None, true), "{:?}", done[2]);
    }
}
