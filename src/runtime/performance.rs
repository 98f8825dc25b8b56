//! Online control performance monitoring: the minimum-variance benchmark of each loop over a
//! rolling window of its own samples ([`crate::control::assess`]).
//!
//! A loop sample counts when the loop is closed (AUTO or CAS) and its measurement is good; its
//! deviation is `100 · (PV − working SP) / working SP`. The benchmark assumes regulation, so the
//! window starts again when the loop's mode changes (even between two of its samples: MAN and
//! back within one outer period), its *local* setpoint is changed (an operator action or a grade
//! change; for the inner loop in CAS under an outer loop in MAN, the outer output set by hand or
//! by a grade, which is its setpoint then, and every sample while that output moves to its
//! target) or the cascade switches between GPC and PI; a cascade setpoint moving under the outer
//! plan is part of normal operation and stays in. A window started again by such a change
//! collects only after the loop has settled: its delay plus its prediction horizon `N2` (the
//! `settle` of [`PerformanceMonitor::sample`]), so the step response it follows, predictable and
//! no part of regulation, is not taken for noise. A bad or stale sample is skipped, not
//! zero-filled, and so is one the control task never ran (a stall: [`PerformanceMonitor::missed`]);
//! after more than [`MAX_GAP`] skipped in a row, or more than [`MAX_SPLICED_SHARE`] of the
//! window's length skipped between the samples it holds, the window starts again, since the fit
//! assumes equally spaced samples. The window, the buffers and the estimate are preallocated: no
//! allocation per sample. The window is not persisted: after a restart it fills again.

use crate::control::assess::{self, MAX_AR_ORDER};
use crate::control::modes::Mode;
use serde::Serialize;
use std::collections::VecDeque;

/// The benchmark of one loop, as published in its snapshot.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PerformanceSnapshot {
    /// Harris index `η = σ²_mv / E[e²]` (0…1; 1 = no controller could do better with this
    /// delay).
    pub harris: f64,
    /// Two standard deviations of the deviation over the window (% of setpoint).
    pub two_sigma_pct: f64,
    /// Mean deviation over the window (% of setpoint); the index counts it against the loop.
    pub mean_pct: f64,
    /// What a minimum-variance controller would leave (% of setpoint).
    pub mv_two_sigma_pct: f64,
    /// Loop samples in the window.
    pub samples: usize,
    /// Loop delay assumed (samples): from the loop's move to its measurement (the inner model's;
    /// for the outer loop its model's, thick sheet at gauge 1 → thin film, plus the inner loop's
    /// in outer samples, rounded up).
    pub delay: usize,
}

/// A loop's benchmark and how far the window is towards the next one.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PerformanceStatus {
    /// The latest benchmark; `None` until the window holds `needed` samples.
    pub benchmark: Option<PerformanceSnapshot>,
    /// Loop samples in the window now.
    pub collected: usize,
    /// Samples needed before the first benchmark of a window.
    pub needed: usize,
    /// Loop samples still to pass, after a change, before the window collects (0: collecting).
    pub settling: usize,
    /// Why a window holding `needed` samples gives no benchmark (the loop's delay longer than
    /// half the full window, or deviations no AR model fits); `None` otherwise.
    pub unavailable: Option<&'static str>,
}

/// The outer loop's delay for its benchmark (outer samples): from its move to the first window
/// mean of gauge 2 that can show it. The move reaches gauge 1 through the inner loop (its delay
/// `inner_delay`, inner samples, in outer samples rounded up: the thick sheet delivered in the
/// window after the move has changed only in part), then gauge 2 by the outer model's delay
/// (thick sheet delivered in a window → thin film). The simulated line shows it
/// (`tests/it/runner.rs`: with the shipped 3 inner samples, 8 per outer, and an outer model
/// delay of 1 the first window mean to move is the second after the move).
pub fn outer_delay(outer_model_delay: usize, inner_delay: usize, samples_per_outer: usize) -> usize {
    outer_model_delay + inner_delay.div_ceil(samples_per_outer.max(1))
}

/// Rolling benchmark of one loop.
#[derive(Debug, Clone)]
pub struct PerformanceMonitor {
    window: VecDeque<f64>,
    capacity: usize,
    min_samples: usize,
    order: usize,
    /// Samples skipped just before each sample of the window, and their sum.
    gaps: VecDeque<u32>,
    spliced: u64,
    local_sp: Option<f64>,
    mode: Option<Mode>,
    gap: u32,
    /// A change asked the window to start again after the loop settles (from outside: `reset`).
    settle_pending: bool,
    /// Samples still to pass before the window collects.
    settling: usize,
    last: Option<PerformanceSnapshot>,
    unavailable: Option<&'static str>,
}

/// Skipped samples in a row after which the window starts again.
pub const MAX_GAP: u32 = 2;

/// The share of the window's length that may be skipped between the samples it holds (short
/// gaps spliced over); past it the window starts again: a series sampled at a rate of its own is
/// not the loop's.
pub const MAX_SPLICED_SHARE: f64 = 0.1;

impl PerformanceMonitor {
    /// A monitor over the last `capacity` loop samples, publishing once it holds `min_samples`
    /// (at least five per AR coefficient), with an AR model of `order` (clamped to 1 …
    /// [`MAX_AR_ORDER`]).
    pub fn new(capacity: usize, min_samples: usize, order: usize) -> Self {
        let order = order.clamp(1, MAX_AR_ORDER);
        let min_samples = min_samples.max(assess::MIN_SAMPLES_PER_COEF * order);
        let capacity = capacity.max(min_samples);
        Self {
            window: VecDeque::with_capacity(capacity),
            capacity,
            min_samples,
            order,
            gaps: VecDeque::with_capacity(capacity),
            spliced: 0,
            local_sp: None,
            mode: None,
            gap: 0,
            settle_pending: false,
            settling: 0,
            last: None,
            unavailable: None,
        }
    }

    /// One loop sample. `pv` is `None` when the measurement was not good; `settle` is how many
    /// samples a window started again by a change waits before it collects (the loop's delay
    /// plus its `N2`).
    pub fn sample(&mut self, mode: Mode, local_sp: f64, working_sp: f64, pv: Option<f64>, delay: usize, settle: usize) {
        let changed = self.local_sp.is_some_and(|s| s != local_sp) || self.mode.is_some_and(|m| m != mode);
        self.local_sp = Some(local_sp);
        self.mode = Some(mode);
        if mode == Mode::Man || changed || self.settle_pending {
            self.restart();
            self.settle_pending = false;
            if mode == Mode::Man {
                return;
            }
            self.settling = settle;
        }
        if self.settling > 0 {
            self.settling -= 1;
            return;
        }
        let Some(pv) = pv.filter(|v| v.is_finite() && working_sp.is_finite() && working_sp != 0.0) else {
            self.gap = self.gap.saturating_add(1);
            if self.gap > MAX_GAP {
                // Not current any more: withdrawn now, not at the next good sample.
                self.withdraw();
            }
            return;
        };
        if self.gap > MAX_GAP {
            self.restart();
        }
        if self.window.len() == self.capacity {
            self.window.pop_front();
            // (The first sample's gap is always 0: outside the window.)
            self.gaps.pop_front();
            // The gap before the new first sample is outside the window now.
            if let Some(g) = self.gaps.front_mut() {
                self.spliced -= u64::from(std::mem::take(g));
            }
        }
        self.window.push_back(100.0 * (pv - working_sp) / working_sp);
        // The gap before the window's first sample is outside it.
        let gap = if self.window.len() == 1 { 0 } else { self.gap };
        self.gaps.push_back(gap);
        self.spliced += u64::from(gap);
        self.gap = 0;
        if self.spliced as f64 > MAX_SPLICED_SHARE * self.capacity as f64 {
            self.restart();
            return;
        }
        if self.window.len() < self.min_samples {
            return;
        }
        let n = self.window.len();
        // Said without a fit (whose refusal would allocate its message every sample): a delay
        // even the full window cannot hold (a mistyped model, say), or one only the window so
        // far is too short for, collecting as before the first benchmark.
        if delay > self.capacity / 2 || delay > n / 2 {
            self.last = None;
            self.unavailable = (delay > self.capacity / 2)
                .then_some("the loop's delay (its model's, the outer loop's through the inner loop too) is more than half the benchmark window");
            return;
        }
        // Rotated in place into one slice (no copy, no allocation).
        match assess::harris(self.window.make_contiguous(), delay, self.order) {
            Ok(a) => {
                self.unavailable = None;
                self.last = Some(PerformanceSnapshot {
                    harris: a.harris,
                    two_sigma_pct: 2.0 * a.sigma(),
                    mean_pct: a.mean,
                    mv_two_sigma_pct: 2.0 * a.mv_sigma,
                    samples: a.samples,
                    delay,
                });
            }
            Err(_) => {
                // Said, not left collecting for ever: deviations with nothing to fit.
                self.last = None;
                self.unavailable = Some("the deviations give no AR fit (the normal equations are singular)");
            }
        }
    }

    /// `n` loop samples that never ran (the control task fell behind its clock): counted as
    /// skipped ones, so more than [`MAX_GAP`] in a row withdraw the benchmark and start the
    /// window again.
    pub fn missed(&mut self, n: u64) {
        self.gap = self.gap.saturating_add(u32::try_from(n).unwrap_or(u32::MAX));
        if self.gap > MAX_GAP {
            self.withdraw();
        }
    }

    /// The benchmark with the window's progress.
    pub fn status(&self) -> PerformanceStatus {
        PerformanceStatus {
            benchmark: self.last,
            collected: self.window.len(),
            needed: self.min_samples,
            settling: self.settling,
            unavailable: self.unavailable,
        }
    }

    /// Starts the window again, from outside (the controller changed, or a setpoint stepped
    /// through the outer output: its samples are not comparable), collecting once the loop has
    /// settled after the change.
    pub fn reset(&mut self) {
        self.restart();
        self.settle_pending = true;
    }

    /// Starts the window again now.
    fn restart(&mut self) {
        self.withdraw();
        self.gap = 0;
        self.settling = 0;
    }

    /// Empties the window and withdraws what it published (the gap count stays).
    fn withdraw(&mut self) {
        self.window.clear();
        self.gaps.clear();
        self.spliced = 0;
        self.last = None;
        self.unavailable = None;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A seeded AR(1) error around 100 (noise, not a predictable sinusoid), sample `k`.
    fn wiggle(k: usize) -> f64 {
        thread_local! {
            static SERIES: Vec<f64> = {
                let mut rng = crate::rng::Rng::new(11);
                let mut e = 0.0;
                (0..2000).map(|_| { e = 0.8 * e + 0.3 * rng.normal(); 100.0 + e }).collect()
            };
        }
        SERIES.with(|s| s[k % s.len()])
    }

    /// A delay the window can never hold (the outer window holds 60 samples, a model may say
    /// 64) is said, not left collecting for ever.
    #[test]
    fn a_delay_longer_than_half_the_window_is_said() {
        let mut m = PerformanceMonitor::new(60, 30, 5);
        for k in 0..100 {
            m.sample(Mode::Auto, 100.0, 100.0, Some(wiggle(k)), 40, 0);
        }
        let st = m.status();
        assert_eq!((st.benchmark, st.collected), (None, 60));
        assert!(st.unavailable.is_some_and(|u| u.ends_with("is more than half the benchmark window")), "{st:?}");
        m.sample(Mode::Auto, 100.0, 100.0, Some(wiggle(100)), 3, 0);
        assert!(m.status().benchmark.is_some());
        assert_eq!(m.status().unavailable, None);
        // A delay the full window can hold but the window so far cannot: still collecting.
        let mut m = PerformanceMonitor::new(60, 30, 5);
        for k in 0..40 {
            m.sample(Mode::Auto, 100.0, 100.0, Some(wiggle(k)), 25, 0);
        }
        assert_eq!((m.status().benchmark, m.status().unavailable), (None, None));
        for k in 40..60 {
            m.sample(Mode::Auto, 100.0, 100.0, Some(wiggle(k)), 25, 0);
        }
        assert!(m.status().benchmark.is_some(), "{:?}", m.status());
    }

    #[test]
    fn publishes_once_the_window_is_long_enough_and_only_while_closed() {
        let mut m = PerformanceMonitor::new(240, 120, 10);
        for k in 0..119 {
            m.sample(Mode::Auto, 100.0, 100.0, Some(wiggle(k)), 3, 0);
        }
        assert!(m.status().benchmark.is_none());
        m.sample(Mode::Auto, 100.0, 100.0, Some(wiggle(119)), 3, 0);
        let s = m.status().benchmark.expect("published");
        assert_eq!(s.samples, 120);
        assert!((0.0..=1.0).contains(&s.harris));
        assert!(s.mv_two_sigma_pct <= s.two_sigma_pct);
        // An AR(1) error is partly predictable: well inside (0, 1).
        assert!(s.harris > 0.2 && s.harris < 0.9, "{s:?}");
        // A bad sample is skipped, not counted; a longer gap starts the window again.
        m.sample(Mode::Auto, 100.0, 100.0, None, 3, 0);
        assert_eq!(m.status().collected, 120);
        m.sample(Mode::Auto, 100.0, 100.0, Some(wiggle(120)), 3, 0);
        assert_eq!(m.status().collected, 121);
        // The window is bounded.
        for k in 0..500 {
            m.sample(Mode::Auto, 100.0, 100.0, Some(wiggle(k)), 3, 0);
        }
        assert_eq!(m.status().benchmark.expect("published").samples, 240);
        // Opening the loop, changing its mode or its setpoint starts again.
        m.sample(Mode::Man, 100.0, 100.0, Some(100.0), 3, 0);
        assert!(m.status().benchmark.is_none());
        assert_eq!(m.status().collected, 0);
        for k in 0..130 {
            m.sample(Mode::Auto, 100.0, 100.0, Some(wiggle(k)), 3, 0);
        }
        assert!(m.status().benchmark.is_some());
        m.sample(Mode::Auto, 95.0, 95.0, Some(95.2), 3, 0);
        assert!(m.status().benchmark.is_none());
        assert_eq!(m.status().collected, 1);
        m.sample(Mode::Cas, 95.0, 95.0, Some(95.2), 3, 0);
        assert_eq!(m.status().collected, 1, "a mode change restarts the window");
    }

    /// A window started again by a change collects once the loop has settled after it, not
    /// from the step response on; one started again by a long gap at once.
    #[test]
    fn a_restarted_window_waits_for_the_loop_to_settle() {
        let mut m = PerformanceMonitor::new(100, 50, 5);
        let settle = 6;
        for k in 0..60 {
            m.sample(Mode::Auto, 100.0, 100.0, Some(wiggle(k)), 2, settle);
        }
        assert_eq!(m.status().collected, 60, "no change, no settling");
        let collected_after = |m: &mut PerformanceMonitor, sp: f64, mode: Mode, n: usize| -> Vec<usize> {
            (0..n)
                .map(|k| {
                    m.sample(mode, sp, sp, Some(sp + wiggle(k) - 100.0), 2, settle);
                    m.status().collected
                })
                .collect()
        };
        // A setpoint step: the step's sample and five more pass, then it collects.
        assert_eq!(collected_after(&mut m, 95.0, Mode::Auto, 8), [0, 0, 0, 0, 0, 0, 1, 2]);
        // A mode change, and a reset from outside (a tuning changed), the same.
        assert_eq!(collected_after(&mut m, 95.0, Mode::Cas, 8), [0, 0, 0, 0, 0, 0, 1, 2]);
        m.reset();
        assert_eq!(collected_after(&mut m, 95.0, Mode::Cas, 8), [0, 0, 0, 0, 0, 0, 1, 2]);
        // A bad sample while settling counts towards it; a long gap starts again at once.
        m.sample(Mode::Cas, 96.0, 96.0, None, 2, settle);
        assert_eq!(collected_after(&mut m, 96.0, Mode::Cas, 6), [0, 0, 0, 0, 0, 1]);
        for _ in 0..=MAX_GAP {
            m.sample(Mode::Cas, 96.0, 96.0, None, 2, settle);
        }
        assert_eq!(collected_after(&mut m, 96.0, Mode::Cas, 2), [1, 2]);
    }

    /// Short gaps are spliced over, but not so many that the window is a series sampled at a
    /// rate of its own: a gauge rejecting two scans of every three never gives a benchmark.
    #[test]
    fn a_window_spliced_over_too_many_gaps_starts_again() {
        let mut m = PerformanceMonitor::new(100, 50, 5);
        let mut most = 0;
        for k in 0..300 {
            let pv = (k % 3 == 0).then(|| wiggle(k));
            m.sample(Mode::Auto, 100.0, 100.0, pv, 2, 0);
            most = most.max(m.status().collected);
            assert!(m.status().benchmark.is_none(), "sample {k}: {:?}", m.status());
        }
        // 2 skipped before each good sample: past 10 (a tenth of the window) at the sixth.
        assert_eq!(most, 6);
        // One bad scan in twenty is spliced over for good.
        let mut m = PerformanceMonitor::new(100, 50, 5);
        for k in 0..400 {
            let pv = (k % 20 != 7).then(|| wiggle(k));
            m.sample(Mode::Auto, 100.0, 100.0, pv, 2, 0);
        }
        assert_eq!(m.status().collected, 100);
        assert!(m.status().benchmark.is_some());
        // Only the gaps between the samples held count: one the window has rolled past does not.
        let mut m = PerformanceMonitor::new(20, 5, 1);
        let good = |m: &mut PerformanceMonitor, k: usize| m.sample(Mode::Auto, 100.0, 100.0, Some(wiggle(k)), 1, 0);
        let bad = |m: &mut PerformanceMonitor| m.sample(Mode::Auto, 100.0, 100.0, None, 1, 0);
        good(&mut m, 0);
        bad(&mut m);
        bad(&mut m);
        for k in 1..20 {
            good(&mut m, k);
        }
        assert_eq!(m.status().collected, 20, "two skipped: the budget of 20 (a tenth)");
        // The next sample pushes out the first: the gap of two is before the first one now,
        // outside the window, and one more skipped fits.
        bad(&mut m);
        good(&mut m, 20);
        assert_eq!(m.status().collected, 20, "a gap the window rolled past counted: {:?}", m.status());
        bad(&mut m);
        bad(&mut m);
        good(&mut m, 21);
        assert_eq!(m.status().collected, 0, "three skipped between the samples held, over a tenth of 20");
    }

    #[test]
    fn a_moving_cascade_setpoint_does_not_restart_the_window() {
        let mut m = PerformanceMonitor::new(100, 50, 5);
        for k in 0..80 {
            let working = 100.0 + 0.01 * k as f64;
            m.sample(Mode::Auto, 100.0, working, Some(working + wiggle(k) - 100.0), 2, 0);
        }
        assert_eq!(m.status().collected, 80);
        assert!(m.status().benchmark.is_some());
    }

    #[test]
    fn a_long_gap_restarts_the_window() {
        let mut m = PerformanceMonitor::new(100, 50, 5);
        for k in 0..60 {
            m.sample(Mode::Auto, 100.0, 100.0, Some(wiggle(k)), 2, 0);
        }
        for _ in 0..MAX_GAP {
            m.sample(Mode::Auto, 100.0, 100.0, None, 2, 0);
        }
        assert_eq!(m.status().collected, 60, "skipped samples are not counted");
        assert!(m.status().benchmark.is_some(), "a short gap keeps the benchmark");
        m.sample(Mode::Auto, 100.0, 100.0, None, 2, 0);
        assert_eq!(m.status().collected, 0);
        assert!(m.status().benchmark.is_none(), "a long gap withdraws it at once");
        m.sample(Mode::Auto, 100.0, 100.0, Some(wiggle(61)), 2, 0);
        assert_eq!(m.status().collected, 1);
    }

    #[test]
    fn samples_never_run_count_as_skipped() {
        let mut m = PerformanceMonitor::new(100, 50, 5);
        for k in 0..60 {
            m.sample(Mode::Auto, 100.0, 100.0, Some(wiggle(k)), 2, 0);
        }
        m.missed(1);
        m.sample(Mode::Auto, 100.0, 100.0, None, 2, 0);
        assert!(m.status().benchmark.is_some(), "two skipped in all: kept");
        m.sample(Mode::Auto, 100.0, 100.0, Some(wiggle(60)), 2, 0);
        assert_eq!(m.status().collected, 61);
        m.missed(u64::from(MAX_GAP) + 1);
        assert!(m.status().benchmark.is_none(), "withdrawn at once");
        assert_eq!(m.status().collected, 0);
        m.sample(Mode::Auto, 100.0, 100.0, Some(wiggle(61)), 2, 0);
        assert_eq!(m.status().collected, 1);
        m.missed(u64::MAX);
        assert_eq!(m.status().collected, 0, "no overflow");
    }
}
