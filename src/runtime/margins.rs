//! The live loops' robustness margins: a task beside the control task that recomputes each
//! loop's margins ([`crate::control::robust`]) on the model, tuning and algorithm in force
//! whenever one of them changes, and hands them back to the control task, which shows them in
//! the loop's status and raises an advisory alarm (`inner_margins`, `outer_margins`) when they
//! fall short of the usual guideline.
//!
//! The control task never waits for it: this task reads the published [`Snapshot`]s, computes
//! on a blocking thread (a few milliseconds; the control tick is never delayed by it), and
//! sends its [`MarginsReport`]s into a channel the control task drains at its next tick. A new
//! law (algorithm or tuning) is computed at once; while identification moves the model every
//! sample, it computes at most once per [`MARGINS_EVERY`] of wall time, each time on the newest
//! snapshot; a report says which snapshot's model it is of (`basis_t_ms`) and which law
//! ([`LiveMargins::law`]), and the control task judges only margins of the law in force.

use super::task::{LoopSnapshot, Snapshot};
use crate::control::cascade::Algorithm;
use crate::control::modes::LoopId;
use crate::control::pid::PiTuning;
use crate::control::robust::{Guideline, Robustness, margins};
use crate::control::{Carima, Constraints, Gpc, GpcTuning, LinearLaw};
use serde::Serialize;
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::{mpsc, watch};

/// The least wall time between two computations for one loop.
pub const MARGINS_EVERY: Duration = Duration::from_secs(1);

/// The factor by which margins must beat [`Guideline::USUAL`] for a margins alarm to clear
/// ([`Guideline::tightened`]), so that a model hovering at a limit does not make it chatter.
pub const CLEAR_FACTOR: f64 = 1.05;

/// The control law margins are of: the GPC's tuning, or the PI's with its sample time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Law {
    /// The GPC with this tuning (unconstrained).
    Gpc(GpcTuning),
    /// The PI backup with this tuning, sampled every so many seconds.
    Pi(PiTuning, f64),
}

impl Law {
    /// The law a loop runs: `algorithm`'s, with the loop's tuning.
    pub fn of(algorithm: Algorithm, tuning: GpcTuning, pi: PiTuning, sample_s: f64) -> Self {
        match algorithm {
            Algorithm::Gpc => Self::Gpc(tuning),
            Algorithm::Pi => Self::Pi(pi, sample_s),
        }
    }
    /// The algorithm it is of.
    pub fn algorithm(&self) -> Algorithm {
        match self {
            Self::Gpc(_) => Algorithm::Gpc,
            Self::Pi(..) => Algorithm::Pi,
        }
    }
}

/// A loop's margins as it runs.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LiveMargins {
    /// The law they are of: the GPC's or the PI backup's, whichever ran at `basis_t_ms`.
    pub controller: Algorithm,
    /// The law with its tuning (for the control task: margins of another tuning than the one
    /// in force are not judged).
    #[serde(skip)]
    pub law: Law,
    /// Line time of the status whose model, tuning and algorithm they were computed on (ms).
    pub basis_t_ms: i64,
    /// The margins, with the model as the plant (unconstrained).
    pub robustness: Robustness,
    /// Those short of [`Guideline::USUAL`].
    pub below_guideline: Vec<&'static str>,
}

/// One loop's new margins, for the control task: `None` when none could be computed for the
/// law and model in force (the control task's placeholder before its first status, a PI not
/// tuned yet, a failed computation), so that older ones are not taken for them.
#[derive(Debug, Clone, PartialEq)]
pub struct MarginsReport {
    /// Which loop.
    pub lp: LoopId,
    /// Its margins.
    pub margins: Option<LiveMargins>,
}

/// What a loop's margins depend on.
#[derive(Debug, Clone, PartialEq)]
struct Basis {
    law: Law,
    a: Vec<f64>,
    b: Vec<f64>,
    delay: usize,
}

impl Basis {
    fn of(algorithm: Algorithm, l: &LoopSnapshot) -> Self {
        Self {
            law: Law::of(algorithm, l.tuning, l.pi, l.sample_s),
            a: l.model.a.clone(),
            b: l.model.b.clone(),
            delay: l.model.delay,
        }
    }

    /// The margins of the law on the model; `None` when the basis is not a loop (see
    /// [`MarginsReport`]).
    fn margins(&self, basis_t_ms: i64) -> Option<LiveMargins> {
        let model = Carima::new(&self.a, &self.b, self.delay).ok()?;
        let law: LinearLaw = match self.law {
            Law::Gpc(tuning) => Gpc::new(model.clone(), tuning, Constraints::NONE).ok()?.linear_law(),
            Law::Pi(pi, sample_s) => {
                crate::control::design::check_pi(&pi, sample_s).ok()?;
                pi.linear_law(sample_s)
            }
        };
        let robustness = margins(&model, &law);
        let below_guideline = Guideline::USUAL.shortfalls(&robustness);
        Some(LiveMargins { controller: self.law.algorithm(), law: self.law, basis_t_ms, robustness, below_guideline })
    }
}

/// Runs until `shutdown` or until the control task is gone (its snapshots or its report
/// channel closed). A change of the law (algorithm or tuning) is computed at once; a change of
/// the model alone (identification moves it every sample) at most once per `every`.
pub async fn run(
    mut snapshots: watch::Receiver<Arc<Snapshot>>,
    reports: mpsc::Sender<MarginsReport>,
    every: Duration,
    mut shutdown: watch::Receiver<bool>,
) {
    let mut done: [Option<Basis>; 2] = [None, None];
    let mut last: Option<tokio::time::Instant> = None;
    loop {
        let snap = snapshots.borrow_and_update().clone();
        let bases = [Basis::of(snap.algorithm, &snap.inner), Basis::of(snap.algorithm, &snap.outer)];
        let stale = [0, 1].map(|k| done[k].as_ref() != Some(&bases[k]));
        let law_changed = (0..2).any(|k| done[k].as_ref().is_none_or(|d| d.law != bases[k].law));
        let wait_until = last.map(|l| l + every).filter(|t| !law_changed && *t > tokio::time::Instant::now());
        if stale.contains(&true) {
            if let Some(until) = wait_until {
                // Only the model moved, and margins were computed less than `every` ago: then,
                // on the newest status (or at once on a change of the law meanwhile).
                tokio::select! {
                    _ = shutdown.changed() => return,
                    _ = tokio::time::sleep_until(until) => {}
                    r = snapshots.changed() => if r.is_err() { return },
                }
                continue;
            }
            let mut due: Vec<(LoopId, Basis)> = Vec::with_capacity(2);
            for (k, (id, b)) in [LoopId::Inner, LoopId::Outer].into_iter().zip(bases).enumerate() {
                if stale[k] {
                    done[k] = Some(b.clone());
                    due.push((id, b));
                }
            }
            let loops: Vec<LoopId> = due.iter().map(|(id, _)| *id).collect();
            let t = snap.t_ms;
            let computed = tokio::task::spawn_blocking(move || {
                due.into_iter().map(|(lp, b)| MarginsReport { lp, margins: b.margins(t) }).collect()
            });
            let found: Vec<MarginsReport> = tokio::select! {
                _ = shutdown.changed() => return,
                r = computed => r.unwrap_or_else(|e| {
                    // Told, and taken as none: the next change is computed afresh.
                    eprintln!("filmline: the live margins' computation failed ({e})");
                    loops.into_iter().map(|lp| MarginsReport { lp, margins: None }).collect()
                }),
            };
            last = Some(tokio::time::Instant::now());
            for r in found {
                tokio::select! {
                    _ = shutdown.changed() => return,
                    sent = reports.send(r) => if sent.is_err() { return },
                }
            }
        }
        tokio::select! {
            _ = shutdown.changed() => return,
            r = snapshots.changed() => if r.is_err() { return },
        }
    }
}

/// Whether a loop's margins alarm condition holds now, given whether the loop is `closed`
/// (AUTO or CAS), whether a restart's resume is still to close it (`resuming`), whether the
/// condition held at the last tick (`was`), and the newest margins of the law in force (`None`
/// while that law has none yet):
///
/// * open, and not held for a resume: no;
/// * no margins of the law in force yet (a restart, a switch, a new tuning): as it was;
/// * margins short of [`Guideline::USUAL`]: yes (raised, or kept);
/// * otherwise, held only while they fall short of it tightened by [`CLEAR_FACTOR`]; raised
///   only below the guideline itself.
pub fn alarm_condition(closed: bool, resuming: bool, was: bool, m: Option<&LiveMargins>) -> bool {
    match m {
        _ if !(closed || (resuming && was)) => false,
        None => was,
        Some(m) if !m.below_guideline.is_empty() => true,
        Some(m) => was && !Guideline::USUAL.tightened(CLEAR_FACTOR).met_by(&m.robustness),
    }
}

/// The alarm text for the margins `names` (each short of `guideline`).
pub fn shortfall_text(lp: LoopId, m: &LiveMargins, names: &[&str], guideline: Guideline) -> String {
    let r = &m.robustness;
    let g = guideline;
    let gl = if guideline == Guideline::USUAL { "guideline" } else { "clears at" };
    // A limit to three decimals at most, without trailing zeros: 2, 2.1, 0.525.
    let num = |v: f64| {
        let t = format!("{v:.3}");
        t.trim_end_matches('0').trim_end_matches('.').to_string()
    };
    let what = |name: &str| match name {
        "closed_loop_stable" => format!("the closed loop is unstable (largest pole |z| = {:.3})", r.pole_radius),
        "gain_margin" => format!("gain margin ×{:.2} ({gl} ≥ ×{})", r.gain_margin.unwrap_or(f64::NAN), num(g.gain_min)),
        "gain_margin_low" => {
            format!("lower gain limit ×{:.2} ({gl} ≤ ×{})", r.gain_margin_low.unwrap_or(f64::NAN), num(g.gain_low_max))
        }
        "phase_margin_deg" => {
            format!("phase margin {:.1}° ({gl} ≥ {}°)", r.phase_margin_deg.unwrap_or(f64::NAN), num(g.phase_min_deg))
        }
        "delay_margin_samples" => format!(
            "extra dead time it stands {} sample(s) ({gl} ≥ {})",
            r.delay_margin_samples.unwrap_or(0),
            g.delay_min_samples
        ),
        "modulus_margin" => {
            format!("modulus margin {:.2} ({gl} ≥ {})", r.modulus_margin.unwrap_or(f64::NAN), num(g.modulus_min))
        }
        other => other.to_string(),
    };
    let law = match m.controller {
        Algorithm::Gpc => "GPC",
        Algorithm::Pi => "PI",
    };
    let list: Vec<String> = names.iter().map(|n| what(n)).collect();
    let how = if guideline == Guideline::USUAL {
        "below the usual guideline"
    } else {
        "not yet clear of the usual guideline"
    };
    format!("{lp} loop's {law} margins on its model {how}: {}", list.join(", "))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn basis(lambda: f64) -> Basis {
        Basis {
            law: Law::Gpc(GpcTuning { lambda, ..GpcTuning::PAPER_INNER }),
            a: vec![1.0, -0.2, 0.0],
            b: vec![-0.4, -0.24, 0.0],
            delay: 3,
        }
    }

    #[test]
    fn the_alarm_text_names_each_margin_with_the_limit_it_is_judged_against() {
        let m = basis(0.05).margins(0).expect("margins");
        assert_eq!(m.below_guideline, ["gain_margin", "delay_margin_samples", "modulus_margin"]);
        let text = shortfall_text(LoopId::Inner, &m, &m.below_guideline, Guideline::USUAL);
        let gm = m.robustness.gain_margin.expect("gm");
        let mm = m.robustness.modulus_margin.expect("mm");
        assert_eq!(
            text,
            format!(
                "inner loop's GPC margins on its model below the usual guideline: gain margin ×{gm:.2} (guideline ≥ ×2), \
                 extra dead time it stands 0 sample(s) (guideline ≥ 1), modulus margin {mm:.2} (guideline ≥ 0.5)"
            )
        );
        // Held by the hysteresis: judged against the tightened limits, and said so.
        let m = basis(0.25).margins(0).expect("margins");
        assert!(m.below_guideline.is_empty());
        let strict = Guideline::USUAL.tightened(CLEAR_FACTOR);
        let near = strict.shortfalls(&m.robustness);
        assert_eq!(near, ["gain_margin", "delay_margin_samples", "modulus_margin"]);
        let text = shortfall_text(LoopId::Inner, &m, &near, strict);
        assert_eq!(
            text,
            "inner loop's GPC margins on its model not yet clear of the usual guideline: gain margin ×2.08 (clears at ≥ ×2.1), \
             extra dead time it stands 1 sample(s) (clears at ≥ 2), modulus margin 0.52 (clears at ≥ 0.525)"
        );
    }

    #[test]
    fn the_alarm_is_raised_below_the_guideline_cleared_past_it_and_held_while_unknown() {
        let below = basis(0.05).margins(0).expect("margins");
        let near = basis(0.25).margins(0).expect("margins");
        let clear = basis(0.5).margins(0).expect("margins");
        // (closed, resuming, was, margins) → condition
        let cases: [(bool, bool, bool, Option<&LiveMargins>, bool); 14] = [
            // Closed: raised below the guideline, not just short of its tightened form…
            (true, false, false, Some(&below), true),
            (true, false, false, Some(&near), false),
            (true, false, false, Some(&clear), false),
            // …held until clear of that, …
            (true, false, true, Some(&below), true),
            (true, false, true, Some(&near), true),
            (true, false, true, Some(&clear), false),
            // …and as it was while the law in force has no margins.
            (true, false, true, None, true),
            (true, false, false, None, false),
            // Open: none, unless held for a resume (which never raises).
            (false, false, true, Some(&below), false),
            (false, true, true, Some(&below), true),
            (false, true, true, None, true),
            (false, true, false, Some(&below), false),
            (false, true, true, Some(&clear), false),
            (false, false, false, None, false),
        ];
        for (k, (closed, resuming, was, m, want)) in cases.into_iter().enumerate() {
            assert_eq!(alarm_condition(closed, resuming, was, m), want, "case {k}");
        }
    }

    #[test]
    fn the_pi_backup_is_judged_on_its_own_law_and_an_untuned_one_gives_none() {
        let pi = PiTuning { kc: -0.5, ti_s: 30.0 };
        let mut b = Basis { law: Law::of(Algorithm::Pi, GpcTuning::PAPER_INNER, pi, 15.0), ..basis(0.5) };
        let m = b.margins(7).expect("margins");
        assert_eq!((m.controller, m.basis_t_ms, m.law), (Algorithm::Pi, 7, Law::Pi(pi, 15.0)));
        let model = Carima::new(&b.a, &b.b, b.delay).expect("model");
        assert_eq!(m.robustness, margins(&model, &pi.linear_law(15.0)));
        // The control task's placeholder before its first status: no PI, no model.
        b.law = Law::Pi(PiTuning { kc: 0.0, ..pi }, 15.0);
        assert_eq!(b.margins(0), None);
        assert_eq!(Basis { a: vec![], ..basis(0.5) }.margins(0), None);
    }
}
