//! Identification excitation: a pseudo-random binary sequence (PRBS) to add to a loop's
//! setpoint while its model is identified.
//!
//! RLS only learns what the data excite. The paper's two-step commissioning identifies the inner
//! model with the outer loop open, then the outer model with the cascade closed; in both steps the
//! loop runs in closed loop, where the input is a function of the output and an estimate can lock
//! onto the controller instead of the process. A small PRBS on the setpoint, independent of the
//! noise, is the textbook remedy (Ljung, *System Identification*, §13.4):
//!
//! ```text
//! w(t) = w̄ · (1 + a/100 · s(t)),   s(t) ∈ {−1, +1}
//! ```
//!
//! `s` holds each level for at least `min_hold` samples and then switches with probability ½
//! per sample, so it never dwells at one level long enough to look like a setpoint change, and
//! its power is spread over the frequencies below about `1 / (2 · min_hold)` of the rate at which
//! it is advanced. That rate must be the sampling rate of the loop identified: advanced faster
//! and held for a whole number of the loop's samples, it degenerates towards a square wave. The
//! HMI's experiments and the offline runner's commissioning both advance it once per sample of
//! the loop excited. Seeded: the same seed gives the same sequence.

use crate::rng::Rng;

/// Pseudo-random binary sequence `s(t) ∈ {−1, +1}`.
#[derive(Debug, Clone)]
pub struct Prbs {
    rng: Rng,
    level: f64,
    hold: u32,
    min_hold: u32,
}

impl Prbs {
    /// A sequence from `seed` that starts at +1 and holds each level at least `min_hold`
    /// samples (0 is taken as 1).
    pub fn new(seed: u64, min_hold: u32) -> Self {
        Self { rng: Rng::new(seed), level: 1.0, hold: 0, min_hold: min_hold.max(1) }
    }

    /// The level for the next sample: +1 on the first call, and no switch before the level of
    /// the last calls has been given `min_hold` times.
    pub fn next_level(&mut self) -> f64 {
        if self.hold >= self.min_hold && self.rng.uniform() < 0.5 {
            self.level = -self.level;
            self.hold = 0;
        }
        self.hold += 1;
        self.level
    }

    /// Shortest hold (samples).
    pub fn min_hold(&self) -> u32 {
        self.min_hold
    }
}

/// A [`Prbs`] as a loop's setpoint excitation uses it: its first level (+1) on the first step,
/// then advanced once per sample of the loop excited (the first step's level is held until a
/// sample has used it). The HMI's experiments and the offline runner's outer commissioning both
/// step it so.
#[derive(Debug, Clone)]
pub struct SampledPrbs {
    prbs: Prbs,
    level: f64,
    fresh: bool,
}

impl SampledPrbs {
    /// From `seed`, each level held at least `min_hold` samples of the loop.
    pub fn new(seed: u64, min_hold: u32) -> Self {
        Self { prbs: Prbs::new(seed, min_hold), level: 1.0, fresh: true }
    }

    /// The level for this step; `new_sample`: the loop took a sample in the last step.
    pub fn step(&mut self, new_sample: bool) -> f64 {
        if std::mem::take(&mut self.fresh) || new_sample {
            self.level = self.prbs.next_level();
        }
        self.level
    }

    /// The level now.
    pub fn level(&self) -> f64 {
        self.level
    }

    /// Shortest hold (samples).
    pub fn min_hold(&self) -> u32 {
        self.prbs.min_hold()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn runs(levels: &[f64]) -> Vec<usize> {
        let mut out = Vec::new();
        let mut n = 1;
        for w in levels.windows(2) {
            if w[0] == w[1] {
                n += 1;
            } else {
                out.push(n);
                n = 1;
            }
        }
        out
    }

    #[test]
    fn binary_balanced_and_never_shorter_than_the_hold() {
        for min_hold in [1u32, 3, 16] {
            let mut p = Prbs::new(42, min_hold);
            let s: Vec<f64> = (0..20_000).map(|_| p.next_level()).collect();
            assert!(s.iter().all(|&v| v == 1.0 || v == -1.0));
            let mean = s.iter().sum::<f64>() / s.len() as f64;
            assert!(mean.abs() < 0.1, "hold {min_hold}: mean {mean}");
            // It starts at +1, and every completed level, the first too, lasts at least
            // min_hold samples, and on average min_hold + 1 (geometric tail, p = ½).
            assert_eq!(s[0], 1.0);
            let r = runs(&s);
            assert!(r.iter().all(|&n| n >= min_hold as usize), "hold {min_hold}: {:?}", &r[..10]);
            let avg = r.iter().skip(1).sum::<usize>() as f64 / (r.len() - 1) as f64;
            assert!((avg - (min_hold as f64 + 1.0)).abs() < 0.2 * (min_hold as f64 + 1.0), "hold {min_hold}: {avg}");
        }
    }

    #[test]
    fn seeded() {
        let (mut a, mut b, mut c) = (Prbs::new(7, 3), Prbs::new(7, 3), Prbs::new(8, 3));
        let sa: Vec<f64> = (0..200).map(|_| a.next_level()).collect();
        let sb: Vec<f64> = (0..200).map(|_| b.next_level()).collect();
        let sc: Vec<f64> = (0..200).map(|_| c.next_level()).collect();
        assert_eq!(sa, sb);
        assert_ne!(sa, sc);
        assert_eq!(Prbs::new(1, 0).min_hold(), 1);
    }

    #[test]
    fn sampled_starts_at_plus_one_and_advances_only_on_a_sample_after_the_first_step() {
        let mut s = SampledPrbs::new(7, 1);
        let mut p = Prbs::new(7, 1);
        // The first step is the sequence's first level (+1), whether a sample came or not.
        let want: Vec<f64> = (0..51).map(|_| p.next_level()).collect();
        let mut got = vec![s.step(true)];
        assert_eq!(got[0], 1.0);
        for _ in 0..50 {
            let level = s.level();
            s.step(false);
            assert_eq!(s.level(), level, "no sample: no advance");
            got.push(s.step(true));
        }
        assert_eq!(got, want);
        let mut fresh = SampledPrbs::new(7, 1);
        assert_eq!(fresh.step(false), 1.0);
        assert_eq!(fresh.step(true), want[1], "the step after the first takes the second level");
    }
}
