//! The production report of a period: the offline runner's KPIs ([`crate::runner::kpi`])
//! computed on what the historian logged, so a shift on the real line is judged by the same
//! numbers as a simulated run. Pure: the caller fetches the series.
//!
//! Differences from a simulated run, by necessity: the deviations are those of the *measured*
//! scan means (the true thickness is not known on a real line; the thin film's are gauge 2's
//! scans, `thin.scan`, not the outer loop's 8-scan window means), only good measurements count, and
//! every sample counts whatever the loop's mode, since the film made in MAN is sold too; the
//! mode shares say how much of the period ran closed-loop. No minimum-variance benchmark: the
//! samples of a period with mode changes and gaps are not one regulation run (the live one is in
//! each loop's `performance`).

use crate::runner::BAND_PCT;
use crate::runner::kpi::{KpiAcc, LoopKpi};
use serde::Serialize;

/// One tag's samples in time order: `(t_ms, value)`.
pub type Series = [(i64, f64)];

/// The history tags a report reads, in the order of [`ReportInput::from_series`].
pub const SERIES_TAGS: [&str; 7] =
    ["thin.scan", "outer.sp", "inner.pv", "inner.sp", "outer.mode", "inner.mode", "inner.out"];

/// The logged series of a period.
#[derive(Debug, Clone, Copy)]
pub struct ReportInput<'a> {
    /// Thin film measured, gauge 2's scan means (`thin.scan`, µm).
    pub thin_pv: &'a Series,
    /// Thin-film setpoint (`outer.sp`, µm).
    pub thin_sp: &'a Series,
    /// Thick sheet measured (`inner.pv`, µm).
    pub thick_pv: &'a Series,
    /// Thick-sheet setpoint followed (`inner.sp`, µm).
    pub thick_sp: &'a Series,
    /// Outer mode (`outer.mode`: 0 MAN, 1 AUTO).
    pub outer_mode: &'a Series,
    /// Inner mode (`inner.mode`: 0 MAN, 1 AUTO, 2 CAS).
    pub inner_mode: &'a Series,
    /// Drum-speed command (`inner.out`, m/min).
    pub speed_cmd: &'a Series,
    /// The control task's starts (ms, time order): the series break there, and a jump of the
    /// command across one is no drum travel (see [`crate::history::STARTED`]).
    pub starts: &'a [i64],
    /// Inner sample period (s): the weight of one sample in the IAE.
    pub period_s: f64,
}

impl<'a> ReportInput<'a> {
    /// The samples in `[from_ms, to_ms)` (each series is in time order: no copy).
    pub fn between(&self, from_ms: i64, to_ms: i64) -> Self {
        let cut = |s: &'a Series| {
            let a = s.partition_point(|p| p.0 < from_ms);
            let b = s.partition_point(|p| p.0 < to_ms).max(a);
            &s[a..b]
        };
        Self {
            thin_pv: cut(self.thin_pv),
            thin_sp: cut(self.thin_sp),
            thick_pv: cut(self.thick_pv),
            thick_sp: cut(self.thick_sp),
            outer_mode: cut(self.outer_mode),
            inner_mode: cut(self.inner_mode),
            speed_cmd: cut(self.speed_cmd),
            starts: self.starts,
            period_s: self.period_s,
        }
    }

    /// The series of [`SERIES_TAGS`], in that order (a missing one counts as empty), and the
    /// control task's starts.
    pub fn from_series(series: &'a [Vec<(i64, f64)>], starts: &'a [i64], period_s: f64) -> Self {
        let s = |k: usize| series.get(k).map_or(&[][..], Vec::as_slice);
        Self {
            thin_pv: s(0),
            thin_sp: s(1),
            thick_pv: s(2),
            thick_sp: s(3),
            outer_mode: s(4),
            inner_mode: s(5),
            speed_cmd: s(6),
            starts,
            period_s,
        }
    }
}

/// Share (0…1) of the logged samples in each mode.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
#[serde(rename_all = "UPPERCASE")]
pub struct ModeShares {
    /// Manual.
    pub man: f64,
    /// Automatic on the local setpoint.
    pub auto: f64,
    /// Cascade.
    pub cas: f64,
}

/// Both loops' mode shares.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct Modes {
    /// Outer loop.
    pub outer: ModeShares,
    /// Inner loop.
    pub inner: ModeShares,
}

/// The KPIs of a period.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Report {
    /// Control samples logged in the period.
    pub samples: usize,
    /// Thin film against its setpoint.
    pub thin: LoopKpi,
    /// Thick sheet against the setpoint it followed.
    pub thick: LoopKpi,
    /// Mode shares.
    pub modes: Modes,
    /// Share of the samples with the cascade closed (outer AUTO, inner CAS).
    pub cascade_closed: f64,
    /// Total drum-speed travel, Σ|Δ command| between consecutive samples (m/min), however far
    /// apart (scans missed: the drum still moved), but not across a start of the control task
    /// (a restart: the jump is not a move it made).
    pub speed_travel_m_per_min: f64,
}

/// A stretch of a period with one product grade in force.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct GradeRun {
    /// Grade name.
    pub name: String,
    /// Start (ms; the period's start if the grade was in force before it).
    pub from_ms: i64,
    /// End (ms; the period's end if it is still in force).
    pub to_ms: i64,
    /// Control samples logged in it.
    pub samples: usize,
    /// Thin film against its setpoint.
    pub thin: LoopKpi,
    /// Thick sheet against the setpoint it followed.
    pub thick: LoopKpi,
}

/// The stretches of `[from_ms, to_ms)` with a grade in force, in time order: `before` is the
/// grade in force at `from_ms` (from the last change before it), `changes` the changes in the
/// period in time order (`Some(name)`: that grade came into force, `None`: it ended). Each
/// stretch is judged by [`build`] on its own samples.
pub fn grade_runs(
    input: &ReportInput<'_>,
    (from_ms, to_ms): (i64, i64),
    before: Option<&str>,
    changes: &[(i64, Option<String>)],
) -> Vec<GradeRun> {
    let mut runs = Vec::new();
    let mut open: Option<(&str, i64)> = before.map(|n| (n, from_ms));
    let mut close = |open: Option<(&str, i64)>, end: i64| {
        if let Some((name, start)) = open.filter(|&(_, start)| end > start) {
            let r = build(&input.between(start, end));
            runs.push(GradeRun {
                name: name.to_string(),
                from_ms: start,
                to_ms: end,
                samples: r.samples,
                thin: r.thin,
                thick: r.thick,
            });
        }
    };
    for (t, change) in changes.iter().filter(|(t, _)| (from_ms..to_ms).contains(t)) {
        close(open, *t);
        open = change.as_deref().map(|n| (n, *t));
    }
    close(open, to_ms);
    runs
}

/// A start in `(from_ms, to_ms]` (`starts` in time order).
fn restarted_between(starts: &[i64], from_ms: i64, to_ms: i64) -> bool {
    let i = starts.partition_point(|&t| t <= from_ms);
    starts.get(i).is_some_and(|&t| t <= to_ms)
}

/// The values of `a` and `b` logged at the same sample times (a merge join: both in time order).
fn pairs<'a>(a: &'a Series, b: &'a Series) -> impl Iterator<Item = (f64, f64)> + 'a {
    let mut j = 0;
    a.iter().filter_map(move |&(t, va)| {
        while j < b.len() && b[j].0 < t {
            j += 1;
        }
        b.get(j).filter(|&&(tb, _)| tb == t).map(|&(_, vb)| (va, vb))
    })
}

/// Deviation KPIs of `pv` against the `sp` logged at the same sample times.
fn kpi(pv: &Series, sp: &Series, period_s: f64) -> LoopKpi {
    let mut acc = KpiAcc::with_capacity(pv.len());
    for (v, s) in pairs(pv, sp) {
        if s.is_finite() && s != 0.0 && v.is_finite() {
            acc.push(v, s, period_s, BAND_PCT);
        }
    }
    acc.stats()
}

fn shares(modes: &Series) -> ModeShares {
    let n = modes.len();
    if n == 0 {
        return ModeShares::default();
    }
    let count = |m: f64| modes.iter().filter(|(_, v)| *v == m).count() as f64 / n as f64;
    ModeShares { man: count(0.0), auto: count(1.0), cas: count(2.0) }
}

/// The report of the logged series.
pub fn build(input: &ReportInput<'_>) -> Report {
    let closed = {
        let n =
            pairs(input.inner_mode, input.outer_mode).filter(|&(inner, outer)| inner == 2.0 && outer == 1.0).count();
        if input.inner_mode.is_empty() { 0.0 } else { n as f64 / input.inner_mode.len() as f64 }
    };
    Report {
        samples: input.inner_mode.len(),
        thin: kpi(input.thin_pv, input.thin_sp, input.period_s),
        thick: kpi(input.thick_pv, input.thick_sp, input.period_s),
        modes: Modes { outer: shares(input.outer_mode), inner: shares(input.inner_mode) },
        cascade_closed: closed,
        speed_travel_m_per_min: input
            .speed_cmd
            .windows(2)
            .filter(|w| !restarted_between(input.starts, w[0].0, w[1].0))
            .map(|w| (w[1].1 - w[0].1).abs())
            .sum(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn joins_by_sample_time_and_counts_modes() {
        // Four samples; the thin film is missing at t = 30 s (a bad scan) and 1.06 % high at 45 s.
        // The thick sheet is 1.05 % high at 15 s and exactly 1 % low (on the band's edge, in it)
        // at 30 s.
        let t = |k: i64| k * 15_000;
        let thin_pv = [(t(0), 85.0), (t(1), 85.0), (t(3), 85.9)];
        let thin_sp = [(t(0), 85.0), (t(1), 85.0), (t(2), 85.0), (t(3), 85.0)];
        let thick_pv = [(t(0), 1000.0), (t(1), 1010.5), (t(2), 990.0), (t(3), 1000.0)];
        let thick_sp = [(t(0), 1000.0), (t(1), 1000.0), (t(2), 1000.0), (t(3), 1000.0)];
        let outer_mode = [(t(0), 0.0), (t(1), 1.0), (t(2), 1.0), (t(3), 1.0)];
        let inner_mode = [(t(0), 1.0), (t(1), 2.0), (t(2), 2.0), (t(3), 2.0)];
        // A restart at t(40) (its first sample at that very time): the jump across it is no
        // travel. Scans missed before t(43) and t(50) (gauge 1 silent: the task ticks every two
        // periods, late), the moves across those gaps are.
        let speed = [
            (t(0), 30.0),
            (t(1), 30.5),
            (t(2), 30.0),
            (t(3), 30.0),
            (t(40), 33.0),
            (t(43) + 120, 33.25),
            (t(50), 33.0),
        ];
        let starts = [t(-10), t(40), t(60)];
        let r = build(&ReportInput {
            thin_pv: &thin_pv,
            thin_sp: &thin_sp,
            thick_pv: &thick_pv,
            thick_sp: &thick_sp,
            outer_mode: &outer_mode,
            inner_mode: &inner_mode,
            speed_cmd: &speed,
            starts: &starts,
            period_s: 15.0,
        });
        assert_eq!(r.samples, 4);
        assert_eq!(r.thin.samples, 3);
        assert!((r.thin.within_1pct - 2.0 / 3.0).abs() < 1e-12, "{:?}", r.thin);
        assert!((r.thin.max_dev_pct - 0.9 / 0.85).abs() < 1e-9);
        assert!((r.thin.iae - 0.9 * 15.0).abs() < 1e-9);
        assert_eq!(r.thick.samples, 4);
        assert!((r.thick.within_1pct - 0.75).abs() < 1e-12);
        // Deviations 0, +1.05, −1, 0 %: mean 0.0125 %, 2σ over the samples (population).
        assert!((r.thick.mean_err_pct - 0.0125).abs() < 1e-12, "{:?}", r.thick);
        let var = (1.05_f64.powi(2) + 1.0) / 4.0 - 0.0125_f64.powi(2);
        assert!((r.thick.two_sigma_pct - 2.0 * var.sqrt()).abs() < 1e-12, "{:?}", r.thick);
        assert!((r.thick.max_dev_pct - 1.05).abs() < 1e-12);
        assert_eq!(r.modes.outer, ModeShares { man: 0.25, auto: 0.75, cas: 0.0 });
        assert_eq!(r.modes.inner, ModeShares { man: 0.0, auto: 0.25, cas: 0.75 });
        assert!((r.cascade_closed - 0.75).abs() < 1e-12);
        assert!((r.speed_travel_m_per_min - 1.5).abs() < 1e-12, "{}", r.speed_travel_m_per_min);
        // A start between two samples (not at the second) breaks the series as well.
        let starts = [t(20)];
        let r = build(&ReportInput { speed_cmd: &speed, starts: &starts, ..ReportInput::from_series(&[], &[], 15.0) });
        assert!((r.speed_travel_m_per_min - 1.5).abs() < 1e-12, "{}", r.speed_travel_m_per_min);
        let r = build(&ReportInput { speed_cmd: &speed, ..ReportInput::from_series(&[], &[], 15.0) });
        assert!((r.speed_travel_m_per_min - 4.5).abs() < 1e-12, "no start: {}", r.speed_travel_m_per_min);
        assert!(r.thin.mv.is_none());
    }

    #[test]
    fn a_period_splits_into_the_stretches_of_each_grade() {
        // One sample a minute for an hour, the thin film 1.2 % high from minute 30.
        let t = |m: i64| m * 60_000;
        let thin_pv: Vec<(i64, f64)> = (0..60).map(|m| (t(m), if m < 30 { 85.0 } else { 86.0 })).collect();
        let sp: Vec<(i64, f64)> = (0..60).map(|m| (t(m), 85.0)).collect();
        let mode: Vec<(i64, f64)> = (0..60).map(|m| (t(m), 1.0)).collect();
        let input = ReportInput {
            thin_pv: &thin_pv,
            thin_sp: &sp,
            thick_pv: &thin_pv,
            thick_sp: &sp,
            outer_mode: &mode,
            inner_mode: &mode,
            speed_cmd: &mode,
            starts: &[],
            period_s: 60.0,
        };
        assert_eq!(input.between(t(10), t(20)).inner_mode.len(), 10);
        assert!(input.between(t(20), t(10)).thin_pv.is_empty());
        // A in force before the period, B from minute 20, ended at 40, A again from 50 (and a
        // change before the period that is not counted twice).
        let changes = [
            (t(-5), Some("A".to_string())),
            (t(20), Some("B".to_string())),
            (t(40), None),
            (t(50), Some("A".to_string())),
        ];
        let runs = grade_runs(&input, (t(0), t(60)), Some("A"), &changes);
        let got: Vec<(&str, i64, i64, usize)> =
            runs.iter().map(|r| (r.name.as_str(), r.from_ms, r.to_ms, r.samples)).collect();
        assert_eq!(got, [("A", t(0), t(20), 20), ("B", t(20), t(40), 20), ("A", t(50), t(60), 10)]);
        // B straddles the step at minute 30: half its time outside ±1 %.
        assert!((runs[1].thin.within_1pct - 0.5).abs() < 1e-12, "{:?}", runs[1].thin);
        assert_eq!(runs[0].thin.within_1pct, 1.0);
        assert!(grade_runs(&input, (t(0), t(60)), None, &[]).is_empty());
        let spans = |before: Option<&str>, changes: &[(i64, Option<String>)]| -> Vec<(String, i64, i64)> {
            grade_runs(&input, (t(0), t(60)), before, changes)
                .into_iter()
                .map(|r| (r.name, r.from_ms, r.to_ms))
                .collect()
        };
        let s = |n: &str| Some(n.to_string());
        let run = |n: &str, a: i64, b: i64| (n.to_string(), t(a), t(b));
        // In force before, no change: the whole period.
        assert_eq!(spans(Some("A"), &[]), [run("A", 0, 60)]);
        // Ended then replaced at the same instant, or replaced directly: the same two runs.
        assert_eq!(spans(Some("A"), &[(t(30), None), (t(30), s("B"))]), [run("A", 0, 30), run("B", 30, 60)]);
        assert_eq!(spans(Some("A"), &[(t(30), s("B"))]), [run("A", 0, 30), run("B", 30, 60)]);
        // Applied and ended at the same instant: no run; an end after an end changes nothing.
        assert_eq!(spans(None, &[(t(10), s("B")), (t(10), None), (t(20), None)]), []);
        // The same grade applied again: two runs of it.
        assert_eq!(spans(None, &[(t(10), s("A")), (t(40), s("A"))]), [run("A", 10, 40), run("A", 40, 60)]);
        // A change exactly at the period's start replaces the grade of before without a run of it.
        assert_eq!(spans(Some("A"), &[(t(0), s("B"))]), [run("B", 0, 60)]);
    }

    #[test]
    fn an_empty_period_is_all_zero() {
        let e: [(i64, f64); 0] = [];
        let r = build(&ReportInput {
            thin_pv: &e,
            thin_sp: &e,
            thick_pv: &e,
            thick_sp: &e,
            outer_mode: &e,
            inner_mode: &e,
            speed_cmd: &e,
            starts: &[],
            period_s: 15.0,
        });
        assert_eq!((r.samples, r.thin.samples, r.cascade_closed), (0, 0, 0.0));
        assert_eq!(r.thin.within_1pct, 0.0);
    }
}
