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
//! plan is part of normal operation and stays in. A bad or stale sample is skipped, not
//! zero-filled, and so is one the control task never ran (a stall: [`PerformanceMonitor::missed`]);
//! after more than [`MAX_GAP`] skipped in a row the window starts again, since the fit assumes
//! equally spaced samples. The window,
//! the buffers and the estimate are preallocated: no allocation per sample. The window is not
//! persisted: after a restart it fills again.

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
    /// Loop delay assumed (samples): the model's.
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
    /// Why a window holding `needed` samples gives no benchmark (the model's delay longer than
    /// half the full window, or deviations no AR model fits); `None` otherwise.
    pub unavailable: Option<&'static str>,
}

/// Rolling benchmark of one loop.
#[derive(Debug, Clone)]
pub struct PerformanceMonitor {
    window: VecDeque<f64>,
    capacity: usize,
    min_samples: usize,
    order: usize,
    local_sp: Option<f64>,
    mode: Option<Mode>,
    gap: u32,
    last: Option<PerformanceSnapshot>,
    unavailable: Option<&'static str>,
}

/// Skipped samples in a row after which the window starts again.
pub const MAX_GAP: u32 = 2;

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
            local_sp: None,
            mode: None,
            gap: 0,
            last: None,
            unavailable: None,
        }
    }

    /// One loop sample. `pv` is `None` when the measurement was not good.
    pub fn sample(&mut self, mode: Mode, local_sp: f64, working_sp: f64, pv: Option<f64>, delay: usize) {
        let changed = self.local_sp.is_some_and(|s| s != local_sp) || self.mode.is_some_and(|m| m != mode);
        self.local_sp = Some(local_sp);
        self.mode = Some(mode);
        if mode == Mode::Man || changed {
            self.reset();
            if mode == Mode::Man {
                return;
            }
        }
        let Some(pv) = pv.filter(|v| v.is_finite() && working_sp.is_finite() && working_sp != 0.0) else {
            self.gap += 1;
            if self.gap > MAX_GAP {
                // Not current any more: withdrawn now, not at the next good sample.
                self.withdraw();
            }
            return;
        };
        if self.gap > MAX_GAP {
            self.reset();
        }
        self.gap = 0;
        if self.window.len() == self.capacity {
            self.window.pop_front();
        }
        self.window.push_back(100.0 * (pv - working_sp) / working_sp);
        if self.window.len() < self.min_samples {
            return;
        }
        // Rotated in place into one slice (no copy, no allocation).
        let n = self.window.len();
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
                self.last = None;
                // Said, not left collecting for ever: a delay even the full window cannot hold
                // (a mistyped model, say), or deviations with nothing to fit. A delay only the
                // window so far is too short for is collecting, as before the first benchmark.
                self.unavailable = if delay > self.capacity / 2 {
                    Some("the model's delay is more than half the benchmark window")
                } else if delay > n / 2 {
                    None
                } else {
                    Some("the deviations give no AR fit (the normal equations are singular)")
                };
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
            unavailable: self.unavailable,
        }
    }

    /// Starts the window again (also from outside: the controller changed, its samples are not
    /// comparable).
    pub fn reset(&mut self) {
        self.withdraw();
        self.gap = 0;
    }

    /// Empties the window and withdraws what it published (the gap count stays).
    fn withdraw(&mut self) {
        self.window.clear();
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
            m.sample(Mode::Auto, 100.0, 100.0, Some(wiggle(k)), 40);
        }
        let st = m.status();
        assert_eq!((st.benchmark, st.collected), (None, 60));
        assert_eq!(st.unavailable, Some("the model's delay is more than half the benchmark window"));
        m.sample(Mode::Auto, 100.0, 100.0, Some(wiggle(100)), 3);
        assert!(m.status().benchmark.is_some());
        assert_eq!(m.status().unavailable, None);
        // A delay the full window can hold but the window so far cannot: still collecting.
        let mut m = PerformanceMonitor::new(60, 30, 5);
        for k in 0..40 {
            m.sample(Mode::Auto, 100.0, 100.0, Some(wiggle(k)), 25);
        }
        assert_eq!((m.status().benchmark, m.status().unavailable), (None, None));
        for k in 40..60 {
            m.sample(Mode::Auto, 100.0, 100.0, Some(wiggle(k)), 25);
        }
        assert!(m.status().benchmark.is_some(), "{:?}", m.status());
    }

    #[test]
    fn publishes_once_the_window_is_long_enough_and_only_while_closed() {
        let mut m = PerformanceMonitor::new(240, 120, 10);
        for k in 0..119 {
            m.sample(Mode::Auto, 100.0, 100.0, Some(wiggle(k)), 3);
        }
        assert!(m.status().benchmark.is_none());
        m.sample(Mode::Auto, 100.0, 100.0, Some(wiggle(119)), 3);
        let s = m.status().benchmark.expect("published");
        assert_eq!(s.samples, 120);
        assert!((0.0..=1.0).contains(&s.harris));
        assert!(s.mv_two_sigma_pct <= s.two_sigma_pct);
        // An AR(1) error is partly predictable: well inside (0, 1).
        assert!(s.harris > 0.2 && s.harris < 0.9, "{s:?}");
        // A bad sample is skipped, not counted; a longer gap starts the window again.
        m.sample(Mode::Auto, 100.0, 100.0, None, 3);
        assert_eq!(m.status().collected, 120);
        m.sample(Mode::Auto, 100.0, 100.0, Some(wiggle(120)), 3);
        assert_eq!(m.status().collected, 121);
        // The window is bounded.
        for k in 0..500 {
            m.sample(Mode::Auto, 100.0, 100.0, Some(wiggle(k)), 3);
        }
        assert_eq!(m.status().benchmark.expect("published").samples, 240);
        // Opening the loop, changing its mode or its setpoint starts again.
        m.sample(Mode::Man, 100.0, 100.0, Some(100.0), 3);
        assert!(m.status().benchmark.is_none());
        assert_eq!(m.status().collected, 0);
        for k in 0..130 {
            m.sample(Mode::Auto, 100.0, 100.0, Some(wiggle(k)), 3);
        }
        assert!(m.status().benchmark.is_some());
        m.sample(Mode::Auto, 95.0, 95.0, Some(95.2), 3);
        assert!(m.status().benchmark.is_none());
        assert_eq!(m.status().collected, 1);
        m.sample(Mode::Cas, 95.0, 95.0, Some(95.2), 3);
        assert_eq!(m.status().collected, 1, "a mode change restarts the window");
    }

    #[test]
    fn a_moving_cascade_setpoint_does_not_restart_the_window() {
        let mut m = PerformanceMonitor::new(100, 50, 5);
        for k in 0..80 {
            let working = 100.0 + 0.01 * k as f64;
            m.sample(Mode::Auto, 100.0, working, Some(working + wiggle(k) - 100.0), 2);
        }
        assert_eq!(m.status().collected, 80);
        assert!(m.status().benchmark.is_some());
    }

    #[test]
    fn a_long_gap_restarts_the_window() {
        let mut m = PerformanceMonitor::new(100, 50, 5);
        for k in 0..60 {
            m.sample(Mode::Auto, 100.0, 100.0, Some(wiggle(k)), 2);
        }
        for _ in 0..MAX_GAP {
            m.sample(Mode::Auto, 100.0, 100.0, None, 2);
        }
        assert_eq!(m.status().collected, 60, "skipped samples are not counted");
        assert!(m.status().benchmark.is_some(), "a short gap keeps the benchmark");
        m.sample(Mode::Auto, 100.0, 100.0, None, 2);
        assert_eq!(m.status().collected, 0);
        assert!(m.status().benchmark.is_none(), "a long gap withdraws it at once");
        m.sample(Mode::Auto, 100.0, 100.0, Some(wiggle(61)), 2);
        assert_eq!(m.status().collected, 1);
    }

    #[test]
    fn samples_never_run_count_as_skipped() {
        let mut m = PerformanceMonitor::new(100, 50, 5);
        for k in 0..60 {
            m.sample(Mode::Auto, 100.0, 100.0, Some(wiggle(k)), 2);
        }
        m.missed(1);
        m.sample(Mode::Auto, 100.0, 100.0, None, 2);
        assert!(m.status().benchmark.is_some(), "two skipped in all: kept");
        m.sample(Mode::Auto, 100.0, 100.0, Some(wiggle(60)), 2);
        assert_eq!(m.status().collected, 61);
        m.missed(u64::from(MAX_GAP) + 1);
        assert!(m.status().benchmark.is_none(), "withdrawn at once");
        assert_eq!(m.status().collected, 0);
        m.sample(Mode::Auto, 100.0, 100.0, Some(wiggle(61)), 2);
        assert_eq!(m.status().collected, 1);
        m.missed(u64::MAX);
        assert_eq!(m.status().collected, 0, "no overflow");
    }
}
