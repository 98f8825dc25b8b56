//! The live loops' robustness margins: a task beside the control task that recomputes each
//! loop's margins ([`crate::control::robust`]) on the model, tuning and algorithm in force
//! whenever one of them changes, and hands them back to the control task, which shows them in
//! the loop's status and raises an advisory alarm (`inner_margins`, `outer_margins`) when they
//! fall short of the usual guideline.
//!
//! The control task never waits for it: this task reads the published [`Snapshot`]s, computes
//! on a blocking thread (about 10 ms with the inner loop's coverage, BENCHMARKS.md, and its
//! margins at the point now; the control tick is never delayed by it), and sends its
//! [`MarginsReport`]s into a channel the control task drains at its next tick. A new law (algorithm or tuning) is computed at once; while
//! identification moves the model every sample, it computes at most once per
//! [`MARGINS_EVERY`] of wall time, each time on the newest snapshot; a report says which
//! snapshot's model it is of (`basis_t_ms`) and which law ([`LiveMargins::law`]), and the
//! control task judges only margins of the law in force. The inner loop's margins also say
//! which thick-sheet thicknesses its law covers at the throughput of now
//! ([`LiveMargins::coverage`], [`crate::control::operating`]).

use super::task::{LoopSnapshot, Quality, Snapshot};
use crate::control::cascade::Algorithm;
use crate::control::modes::LoopId;
use crate::control::operating::{Coverage, NoCoverage, OperatingPoint, Span, coverage, plant_at};
use crate::control::pid::PiTuning;
use crate::control::robust::{Guideline, Robustness, margins, margins_upto};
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
    /// The inner loop's: the thick-sheet thicknesses around the one made now, at the
    /// throughput of now, at which the law (unchanged) meets [`Guideline::USUAL`] on the model
    /// moved there from the point it stands for ([`crate::control::operating`]); `None` for
    /// the outer loop, and for the inner loop when `no_coverage` says why.
    pub coverage: Option<Coverage>,
    /// Why the inner loop's margins have no `coverage`; `None` for the outer loop.
    pub no_coverage: Option<Uncovered>,
    /// The inner loop's points and the distance they were judged with, for a preview of
    /// another tuning (`POST /design`'s `coverage`); `None` for the outer loop and without a
    /// drum → gauge 1 distance.
    pub operating: Option<InnerOperating>,
    /// The inner loop's margins at the point now (`operating.at`), with the model moved there
    /// from the point it stands for (`operating.model_at`), for the control task's alarm;
    /// `None` where that point is not known.
    #[serde(skip)]
    pub here: Option<Robustness>,
}

/// Where the inner loop runs, as its coverage was found.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct InnerOperating {
    /// The point now.
    pub at: OperatingPoint,
    /// The point the model stands for; `None`: not known yet.
    pub model_at: Option<OperatingPoint>,
    /// Cast drum → gauge 1 (m).
    pub transport_m: f64,
}

/// Why the inner loop's margins have no coverage: a code and what it means.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Uncovered {
    /// `no_distance`, `unmeasured`, `outside_span`, `short_here` or `unmodelled`.
    pub code: &'static str,
    /// What it means.
    pub message: &'static str,
}

impl Uncovered {
    /// No drum → gauge 1 distance (a CAN line without `cascade.drum_to_gauge1_m`).
    pub const NO_DISTANCE: Self = Self {
        code: "no_distance",
        message: "the line's drum → gauge 1 distance is not configured (cascade.drum_to_gauge1_m)",
    };
    /// The model's point is not known yet: no measured point since its last update.
    pub const UNMEASURED: Self = Self {
        code: "unmeasured",
        message: "waiting for a measured point (a good gauge-1 scan at a known drum speed) to refer the model to",
    };

    /// The reason of a [`NoCoverage`].
    pub fn of(why: NoCoverage) -> Self {
        match why {
            NoCoverage::OutsideSpan => Self {
                code: "outside_span",
                message: "the thickness made now is outside the setpoint limits or the drum's speeds",
            },
            NoCoverage::ShortHere => Self {
                code: "short_here",
                message: "the law is short of the guideline at the point of now, with the model moved there from the point it stands for",
            },
            NoCoverage::Unmodelled => Self {
                code: "unmodelled",
                message: "no model of the point of now (a stopped drum, or a delay longer than a model may have)",
            },
        }
    }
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
    /// The inner loop's operating point and span, for its coverage.
    operating: Operating,
}

/// Whether a loop's margins say what thicknesses its law covers.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Operating {
    /// Not the inner loop.
    NotInner,
    /// The inner loop on a line whose drum → gauge 1 distance is unknown.
    NoDistance,
    /// The inner loop at the point of now, with a model that stands for `model_at` (`None`:
    /// not known yet), within this span.
    At {
        /// The point the model stands for.
        model_at: Option<OperatingPoint>,
        /// The point of now.
        now: OperatingPoint,
        /// The limits and geometry.
        span: Span,
    },
}

/// What the margins task knows of the inner loop's line.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InnerLine {
    /// Cast drum → gauge 1 along the sheet (m); `None`: unknown (no coverage).
    pub transport_m: Option<f64>,
    /// The point the configured model stands for: the loop's nominal scaling (µm at m/min).
    pub nominal: OperatingPoint,
}

/// Statuses' drum speeds kept, to find the one a measured sheet was cast at.
const TRAIL_LEN: usize = 512;

/// The drum speeds of the statuses seen, oldest first (line time ms, m/min).
#[derive(Debug, Default)]
struct Trail(std::collections::VecDeque<(i64, f64)>);

impl Trail {
    /// Keeps `speed` at `t_ms` (a finite positive one); line time going back starts it afresh.
    fn push(&mut self, t_ms: i64, speed: f64) {
        if !(speed.is_finite() && speed > 0.0) {
            return;
        }
        match self.0.back() {
            Some((t, _)) if *t == t_ms => return,
            Some((t, _)) if *t > t_ms => self.0.clear(),
            _ => {}
        }
        if self.0.len() == TRAIL_LEN {
            self.0.pop_front();
        }
        self.0.push_back((t_ms, speed));
    }

    /// The speed at `t_ms`, linear between the statuses around it; before the oldest kept,
    /// the oldest; after the newest, the newest.
    fn at(&self, t_ms: i64) -> Option<f64> {
        let after = self.0.iter().position(|(t, _)| *t > t_ms);
        match after {
            None => self.0.back().map(|(_, v)| *v),
            Some(0) => self.0.front().map(|(_, v)| *v),
            Some(k) => {
                let ((t0, v0), (t1, v1)) = (self.0[k - 1], self.0[k]);
                Some(v0 + (v1 - v0) * (t_ms - t0) as f64 / (t1 - t0) as f64)
            }
        }
    }
}

/// The point the inner model stands for, as the margins task follows it from the statuses:
/// the nominal point for the configured model; a loaded or restored model, the first measured
/// point once it is seen; and at each accepted estimate, the points it was fitted on weighted
/// as the identifier weights its data (each sample 1, forgotten by β each sample after), in
/// gain and delay coordinates (`h / v` and `1 / v`).
#[derive(Debug, Clone, Copy, PartialEq)]
struct ModelPoint {
    /// The model's source and last update it is of.
    key: (&'static str, Option<i64>),
    /// The estimates accepted at `key`.
    updates: u64,
    /// The point (`None`: no measured point yet).
    at: Option<OperatingPoint>,
    /// The weight of the samples `at` stands for.
    weight: f64,
}

impl ModelPoint {
    /// Follows the model of `m` given the point `measured` now (if there is one).
    fn follow(
        prev: Option<Self>,
        m: &super::task::ModelSnapshot,
        measured: Option<OperatingPoint>,
        nominal: OperatingPoint,
    ) -> Self {
        let key = (m.source, m.last_update_ms);
        if m.source == "configured" {
            return Self { key, updates: m.updates, at: Some(nominal), weight: 0.0 };
        }
        match prev {
            // Unchanged: taken from the first measured point if there was none.
            Some(p) if p.key == key => {
                Self { at: p.at.or(measured), weight: if p.at.is_some() { p.weight } else { 1.0 }, ..p }
            }
            // New estimates on the one the point stood for: the identifier's weighting.
            Some(p) if m.source == "identified" && m.updates > p.updates && p.at.is_some() => match (p.at, measured) {
                (Some(old), Some(new)) => {
                    let n = (m.updates - p.updates).min(1000) as i32;
                    let beta = m.beta.clamp(0.0, 1.0);
                    let kept = beta.powi(n);
                    let added = if beta < 1.0 { (1.0 - kept) / (1.0 - beta) } else { f64::from(n) };
                    let weight = kept * p.weight + added;
                    let mix = |a: f64, b: f64| (kept * p.weight * a + added * b) / weight;
                    let g = mix(old.thick_um / old.speed_m_per_min, new.thick_um / new.speed_m_per_min);
                    let r = mix(1.0 / old.speed_m_per_min, 1.0 / new.speed_m_per_min);
                    // Nothing kept of the old point (the configured model's): the new one as it is.
                    let at = if kept * p.weight == 0.0 {
                        new
                    } else {
                        OperatingPoint { thick_um: g / r, speed_m_per_min: 1.0 / r }
                    };
                    Self { key, updates: m.updates, at: Some(at), weight }
                }
                // No measured point to add: the point it stood for, kept.
                _ => Self { key, updates: m.updates, ..p },
            },
            // A load, a restored model, or the first estimate seen: the point now, once measured.
            _ => Self { key, updates: m.updates, at: measured, weight: 1.0 },
        }
    }
}

/// The inner loop's points of now: the thickness made (its measurement while good, else its
/// working setpoint) and the drum speed it was cast at, rounded to 1 µm and 0.01 m/min; and
/// whether it is a measured point (a good measurement, a drum speed heard from the drive).
/// For a measurement, the speed half a sample and one transport delay before it (the delay
/// at the speed then, found in two steps from the speed now), which keeps the throughput `h v`
/// right while the drum moves; else the speed now (measured, else commanded).
fn point_now(snap: &Snapshot, transport_m: Option<f64>, trail: &Trail) -> (OperatingPoint, Option<OperatingPoint>) {
    let l = &snap.inner;
    let heard = snap.line.speed_m_per_min.filter(|v| v.is_finite() && *v > 0.0);
    let speed_now = heard.unwrap_or(l.out);
    let good_pv = match (l.pv_quality, l.pv) {
        (Quality::Good, Some(pv)) if pv.is_finite() && pv > 0.0 => Some(pv),
        _ => None,
    };
    let cast_speed = match (good_pv, l.pv_t_ms, transport_m) {
        (Some(_), Some(t_pv), Some(transport_m)) if speed_now > 0.0 => {
            let at = |v: f64| {
                let back_s = l.sample_s / 2.0 + 60.0 * transport_m / v;
                trail.at(t_pv - (back_s * 1000.0) as i64)
            };
            at(speed_now).and_then(|v| at(v).or(Some(v)))
        }
        _ => None,
    };
    let round = |h: f64, v: f64| OperatingPoint { thick_um: h.round(), speed_m_per_min: (v * 100.0).round() / 100.0 };
    match good_pv {
        Some(pv) => {
            let p = round(pv, cast_speed.unwrap_or(speed_now));
            (p, heard.map(|_| p))
        }
        None => (round(l.working_sp, speed_now), None),
    }
}

impl Basis {
    fn of(algorithm: Algorithm, l: &LoopSnapshot) -> Self {
        Self {
            law: Law::of(algorithm, l.tuning, l.pi, l.sample_s),
            a: l.model.a.clone(),
            b: l.model.b.clone(),
            delay: l.model.delay,
            operating: Operating::NotInner,
        }
    }

    /// The inner loop's basis, at the point of `now` with a model that stands for `model_at`,
    /// given the drum → gauge 1 distance.
    fn of_inner(
        snap: &Snapshot,
        transport_m: Option<f64>,
        model_at: Option<OperatingPoint>,
        now: OperatingPoint,
    ) -> Self {
        let l = &snap.inner;
        let operating = match transport_m {
            Some(transport_m) => {
                let span = Span {
                    transport_m,
                    sample_s: l.sample_s,
                    thick_um: [l.sp_min, l.sp_max],
                    speed_m_per_min: [l.out_min, l.out_max],
                };
                Operating::At { model_at, now, span }
            }
            None => Operating::NoDistance,
        };
        Self { operating, ..Self::of(snap.algorithm, l) }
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
        let (coverage, no_coverage, operating, here) = match self.operating {
            Operating::NotInner => (None, None, None, None),
            Operating::NoDistance => (None, Some(Uncovered::NO_DISTANCE), None, None),
            Operating::At { model_at, now, span } => {
                let operating = Some(InnerOperating { at: now, model_at, transport_m: span.transport_m });
                match model_at {
                    None => (None, Some(Uncovered::UNMEASURED), operating, None),
                    Some(model_at) => {
                        let (c, why) = match coverage(&model, &law, Guideline::USUAL, model_at, now, span) {
                            Ok(c) => (Some(c), None),
                            Err(why) => (None, Some(Uncovered::of(why))),
                        };
                        // The dead-time search to what the alarm's tightened guideline asks.
                        let cap = Guideline::USUAL.tightened(CLEAR_FACTOR).delay_min_samples;
                        let here = plant_at(&model, model_at, now, span.transport_m, span.sample_s)
                            .ok()
                            .map(|p| margins_upto(&p, &law, cap));
                        (c, why, operating, here)
                    }
                }
            }
        };
        Some(LiveMargins {
            controller: self.law.algorithm(),
            law: self.law,
            basis_t_ms,
            robustness,
            below_guideline,
            coverage,
            no_coverage,
            operating,
            here,
        })
    }
}

/// Runs until `shutdown` or until the control task is gone (its snapshots or its report
/// channel closed). A change of the law (algorithm or tuning) is computed at once; a change of
/// the model or the operating point alone (identification moves the model every sample) at
/// most once per `every`. `inner`: what is known of the inner loop's line, for its coverage;
/// the point the inner model stands for is followed as [`ModelPoint`] says.
pub async fn run(
    mut snapshots: watch::Receiver<Arc<Snapshot>>,
    reports: mpsc::Sender<MarginsReport>,
    every: Duration,
    inner: InnerLine,
    mut shutdown: watch::Receiver<bool>,
) {
    let mut trail = Trail::default();
    let mut model_point: Option<ModelPoint> = None;
    let mut done: [Option<Basis>; 2] = [None, None];
    let mut last: Option<tokio::time::Instant> = None;
    loop {
        let snap = snapshots.borrow_and_update().clone();
        if let Some(v) = snap.line.speed_m_per_min {
            trail.push(snap.t_ms, v);
        }
        let (now, measured) = point_now(&snap, inner.transport_m, &trail);
        let followed = ModelPoint::follow(model_point, &snap.inner.model, measured, inner.nominal);
        model_point = Some(followed);
        let bases =
            [Basis::of_inner(&snap, inner.transport_m, followed.at, now), Basis::of(snap.algorithm, &snap.outer)];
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
/// * margins short of [`Guideline::USUAL`] on the model, or at the point now with the model
///   moved there ([`LiveMargins::here`]): yes (raised, or kept);
/// * the inner loop's margins at the point now not known (no measured point, a stopped drum):
///   as it was;
/// * otherwise, held only while they fall short of it tightened by [`CLEAR_FACTOR`]; raised
///   only below the guideline itself.
pub fn alarm_condition(closed: bool, resuming: bool, was: bool, m: Option<&LiveMargins>) -> bool {
    match m {
        _ if !(closed || (resuming && was)) => false,
        None => was,
        Some(m) if short_of(m, Guideline::USUAL) => true,
        // The inner loop's margins at the point now cannot be judged (no measured point yet, a
        // stopped drum): as it was.
        Some(m) if m.operating.is_some() && m.here.is_none() => was,
        Some(m) => was && short_of(m, Guideline::USUAL.tightened(CLEAR_FACTOR)),
    }
}

/// Whether `m` falls short of `guideline` on the model, or at the point now.
pub fn short_of(m: &LiveMargins, guideline: Guideline) -> bool {
    !guideline.met_by(&m.robustness) || m.here.as_ref().is_some_and(|h| !guideline.met_by(h))
}

/// The margins alarm's text against `guideline`: the margins on the model that fall short of
/// it, else those at the point now.
pub fn alarm_text(lp: LoopId, m: &LiveMargins, guideline: Guideline) -> String {
    let names = guideline.shortfalls(&m.robustness);
    let points = m.operating.and_then(|o| o.model_at.map(|model_at| (o.at, model_at)));
    match (&m.here, points) {
        (Some(h), Some((at, model_at))) if names.is_empty() => {
            let place = format!(
                "at the point now ({:.0} µm at {:.1} m/min; its model stands for {:.0} µm at {:.1} m/min)",
                at.thick_um, at.speed_m_per_min, model_at.thick_um, model_at.speed_m_per_min
            );
            text_of(lp, m.controller, h, &guideline.shortfalls(h), guideline, &place)
        }
        _ => shortfall_text(lp, m, &names, guideline),
    }
}

/// The alarm text for the margins `names` (each short of `guideline`) on the model.
pub fn shortfall_text(lp: LoopId, m: &LiveMargins, names: &[&str], guideline: Guideline) -> String {
    text_of(lp, m.controller, &m.robustness, names, guideline, "on its model")
}

/// The alarm text for the margins `names` of `r` (each short of `guideline`), `place` saying
/// where they are judged.
fn text_of(
    lp: LoopId,
    controller: Algorithm,
    r: &Robustness,
    names: &[&str],
    guideline: Guideline,
    place: &str,
) -> String {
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
    let law = match controller {
        Algorithm::Gpc => "GPC",
        Algorithm::Pi => "PI",
    };
    let list: Vec<String> = names.iter().map(|n| what(n)).collect();
    let how = if guideline == Guideline::USUAL {
        "below the usual guideline"
    } else {
        "not yet clear of the usual guideline"
    };
    format!("{lp} loop's {law} margins {place} {how}: {}", list.join(", "))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::runtime::task::ModelSnapshot;

    fn basis(lambda: f64) -> Basis {
        Basis {
            law: Law::Gpc(GpcTuning { lambda, ..GpcTuning::PAPER_INNER }),
            a: vec![1.0, -0.2, 0.0],
            b: vec![-0.4, -0.24, 0.0],
            delay: 3,
            operating: Operating::NotInner,
        }
    }

    #[test]
    fn the_inner_loops_margins_say_what_thicknesses_its_law_covers_and_none_where_it_falls_short() {
        let at = OperatingPoint { thick_um: 1040.0, speed_m_per_min: 30.0 };
        let span = Span { transport_m: 15.0, sample_s: 15.0, thick_um: [800.0, 1300.0], speed_m_per_min: [20.0, 40.0] };
        let model = Carima::new(&basis(0.5).a, &basis(0.5).b, 3).expect("model");
        let law = Gpc::new(model.clone(), GpcTuning::PAPER_INNER, Constraints::NONE).expect("gpc").linear_law();
        // The model standing for a point other than now's: the coverage is judged from there.
        let stood = OperatingPoint { thick_um: 1000.0, speed_m_per_min: 31.0 };
        let b = Basis { operating: Operating::At { model_at: Some(stood), now: at, span }, ..basis(0.5) };
        let m = b.margins(0).expect("margins");
        let c = m.coverage.expect("the paper tuning meets the guideline here");
        assert_eq!(Ok(c), coverage(&model, &law, Guideline::USUAL, stood, at, span));
        assert_ne!(Ok(c), coverage(&model, &law, Guideline::USUAL, at, at, span), "from where the model stands");
        assert!(c.thinnest.thick_um < 1040.0 && 1040.0 < c.thickest.thick_um, "{c:?}");
        assert_eq!(m.no_coverage, None);
        // Short of the guideline at the point of now (here on its own model), a model whose
        // point is not known yet, no distance, a point outside the span: none, and why; the
        // outer loop: none, and no reason either.
        let why = |operating: Operating, lambda: f64| {
            let m = Basis { operating, ..basis(lambda) }.margins(0).expect("margins");
            assert_eq!(m.coverage, None);
            m.no_coverage.map(|u| u.code)
        };
        let here = Operating::At { model_at: Some(at), now: at, span };
        assert_eq!(why(here, 0.05), Some("short_here"));
        let thick_now = OperatingPoint { thick_um: 1250.0, speed_m_per_min: 24.96 };
        assert_eq!(why(Operating::At { model_at: Some(at), now: thick_now, span }, 0.5), Some("short_here"));
        assert_eq!(why(Operating::At { model_at: None, now: at, span }, 0.5), Some("unmeasured"));
        assert_eq!(why(Operating::NoDistance, 0.5), Some("no_distance"));
        assert!(Uncovered::NO_DISTANCE.message.contains("cascade.drum_to_gauge1_m"));
        let off = OperatingPoint { thick_um: 1400.0, speed_m_per_min: 22.0 };
        assert_eq!(why(Operating::At { model_at: Some(off), now: off, span }, 0.5), Some("outside_span"));
        assert_eq!(why(Operating::NotInner, 0.5), None);
    }

    fn model_snapshot(source: &'static str, last_update_ms: Option<i64>, updates: u64, beta: f64) -> ModelSnapshot {
        ModelSnapshot {
            a: vec![1.0, -0.2],
            b: vec![-0.4],
            delay: 3,
            gain: None,
            source,
            last_update_ms,
            identification: true,
            identification_on_gpc: None,
            beta_min: 0.8,
            beta,
            updates,
            last_rejection: None,
            last_skip: None,
            checks: crate::control::rls::ModelChecks {
                gain_sign: crate::control::rls::GainSign::Negative,
                gain_min_abs: 0.2,
                gain_max_abs: 5.0,
                pole_radius_max: 0.995,
                inverse_response_max: 0.1,
            },
        }
    }

    #[test]
    fn the_model_stands_for_the_nominal_point_the_loads_and_the_points_its_estimates_were_fitted_on() {
        let nominal = OperatingPoint { thick_um: 1040.4, speed_m_per_min: 30.0 };
        let p = |h: f64, v: f64| OperatingPoint { thick_um: h, speed_m_per_min: v };
        // Configured: the nominal point, measured or not.
        let c = ModelPoint::follow(None, &model_snapshot("configured", None, 0, 1.0), Some(p(900.0, 35.0)), nominal);
        assert_eq!(c.at, Some(nominal));
        // The first estimate: all of its weight on the point now.
        let m1 = model_snapshot("identified", Some(10), 1, 0.9);
        let e1 = ModelPoint::follow(Some(c), &m1, Some(p(1000.0, 30.0)), nominal);
        assert_eq!((e1.at, e1.weight), (Some(p(1000.0, 30.0)), 1.0));
        // Two more at another point, forgotten by β = 0.9: weights 0.81 (old) and 1.9 (new),
        // in gain (h / v) and delay (1 / v) coordinates.
        let m3 = model_snapshot("identified", Some(20), 3, 0.9);
        let e3 = ModelPoint::follow(Some(e1), &m3, Some(p(1200.0, 25.0)), nominal);
        let w = 0.81 + 1.9;
        let g = (0.81 * 1000.0 / 30.0 + 1.9 * 1200.0 / 25.0) / w;
        let r = (0.81 / 30.0 + 1.9 / 25.0) / w;
        let at = e3.at.expect("a point");
        assert!((at.speed_m_per_min - 1.0 / r).abs() < 1e-9 && (at.thick_um - g / r).abs() < 1e-9, "{at:?}");
        assert!((e3.weight - w).abs() < 1e-12);
        // Seen again unchanged: the same point, whatever is measured now.
        assert_eq!(ModelPoint::follow(Some(e3), &m3, Some(p(800.0, 38.0)), nominal), e3);
        // A load with no measured point: not known, until one is measured.
        let loaded = model_snapshot("loaded", Some(30), 3, 0.9);
        let l0 = ModelPoint::follow(Some(e3), &loaded, None, nominal);
        assert_eq!(l0.at, None);
        let l1 = ModelPoint::follow(Some(l0), &loaded, Some(p(1100.0, 28.0)), nominal);
        assert_eq!(l1.at, Some(p(1100.0, 28.0)));
        // An estimate with nothing measured keeps the point it stood for.
        let m4 = model_snapshot("identified", Some(40), 4, 0.9);
        assert_eq!(ModelPoint::follow(Some(l1), &m4, None, nominal).at, l1.at);
    }

    #[test]
    fn the_point_now_is_the_measurement_at_the_speed_it_was_cast_at() {
        let mut snap = crate::runtime::task::empty_snapshot();
        let l = &mut snap.inner;
        (l.pv, l.pv_quality, l.pv_t_ms, l.sample_s, l.working_sp, l.out) =
            (Some(1040.2), Quality::Good, Some(100_000), 15.0, 1000.0, 31.0);
        snap.line.speed_m_per_min = Some(30.0);
        // The drum went from 28 to 30 m/min: the scan at 100 s was cast half a sample and 30 s
        // (15 m at 30 m/min, and then at the speed found) before it, near 62.5 s.
        let mut trail = Trail::default();
        for (t, v) in [(40_000, 28.0), (60_000, 28.0), (80_000, 30.0), (100_000, 30.0)] {
            trail.push(t, v);
        }
        let (now, measured) = point_now(&snap, Some(15.0), &trail);
        assert_eq!(now.thick_um, 1040.0);
        assert!(now.speed_m_per_min > 28.0 && now.speed_m_per_min < 28.6, "{now:?}");
        assert_eq!(measured, Some(now));
        // No drive status: the same point, but not a measured one.
        snap.line.speed_m_per_min = None;
        assert_eq!(point_now(&snap, Some(15.0), &trail).1, None);
        // No good measurement: the working setpoint at the speed now (the command, here).
        snap.inner.pv_quality = Quality::Stale;
        assert_eq!(
            point_now(&snap, Some(15.0), &trail),
            (OperatingPoint { thick_um: 1000.0, speed_m_per_min: 31.0 }, None)
        );
        // A drive reporting a NaN speed is no speed.
        snap.inner.pv_quality = Quality::Good;
        snap.line.speed_m_per_min = Some(f64::NAN);
        assert_eq!(point_now(&snap, Some(15.0), &trail).1, None);
        trail.push(120_000, f64::NAN);
        assert_eq!(trail.0.len(), 4);
    }

    #[test]
    fn the_trail_gives_the_speed_a_sheet_was_cast_at() {
        let mut t = Trail::default();
        assert_eq!(t.at(0), None);
        for (ms, v) in [(1000, 30.0), (2000, 31.0), (2000, 99.0), (3000, 32.0)] {
            t.push(ms, v);
        }
        assert_eq!([t.at(500), t.at(1000), t.at(2500), t.at(9000)], [Some(30.0), Some(30.0), Some(31.5), Some(32.0)]);
        // Line time going back: what came before is no guide.
        t.push(1500, 20.0);
        assert_eq!(t.at(1000), Some(20.0));
        for k in 0..TRAIL_LEN as i64 + 10 {
            t.push(2000 + k, 1.0);
        }
        assert_eq!(t.0.len(), TRAIL_LEN);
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
    fn margins_short_of_the_guideline_at_the_point_now_raise_the_alarm_and_say_where() {
        // The paper tuning on the shipped model, the model standing for 1040 µm at 30 m/min and
        // the line at 1200 µm at 26 m/min (the same throughput): sound on the model, short there.
        let span = Span { transport_m: 15.0, sample_s: 15.0, thick_um: [800.0, 1300.0], speed_m_per_min: [20.0, 40.0] };
        let model_at = OperatingPoint { thick_um: 1040.0, speed_m_per_min: 30.0 };
        let now = OperatingPoint { thick_um: 1200.0, speed_m_per_min: 26.0 };
        let m = Basis { operating: Operating::At { model_at: Some(model_at), now, span }, ..basis(0.5) }
            .margins(0)
            .expect("margins");
        assert!(m.below_guideline.is_empty(), "{:?}", m.below_guideline);
        let here = m.here.clone().expect("margins at the point now");
        let o = m.operating.expect("the points");
        assert_eq!((o.at, o.model_at), (now, Some(model_at)));
        assert!(!Guideline::USUAL.met_by(&here), "{here:?}");
        assert!(alarm_condition(true, false, false, Some(&m)));
        assert!(!alarm_condition(false, false, false, Some(&m)), "open: none");
        let text = alarm_text(LoopId::Inner, &m, Guideline::USUAL);
        assert!(
            text.starts_with(
                "inner loop's GPC margins at the point now (1200 µm at 26.0 m/min; its model stands for 1040 µm at 30.0 m/min) below the usual guideline: "
            ),
            "{text}"
        );
        // The point now not known (no measured point yet): the alarm as it was.
        let unknown = Basis { operating: Operating::At { model_at: None, now, span }, ..basis(0.5) };
        let m = unknown.margins(0).expect("margins");
        assert!(m.here.is_none() && m.operating.is_some());
        assert!(alarm_condition(true, false, true, Some(&m)), "held");
        assert!(!alarm_condition(true, false, false, Some(&m)), "not raised");
        // At the point the model stands for, the same margins as on the model: none raised, and
        // the model's text where they fall short.
        let at_model =
            Basis { operating: Operating::At { model_at: Some(model_at), now: model_at, span }, ..basis(0.5) };
        let m = at_model.margins(0).expect("margins");
        let h = m.here.as_ref().expect("here");
        assert_eq!((h.gain_margin, h.modulus_margin), (m.robustness.gain_margin, m.robustness.modulus_margin));
        assert!(!alarm_condition(true, false, false, Some(&m)));
        let short = Basis { law: Law::Gpc(GpcTuning { lambda: 0.05, ..GpcTuning::PAPER_INNER }), ..at_model };
        let m = short.margins(0).expect("margins");
        assert!(
            alarm_text(LoopId::Inner, &m, Guideline::USUAL).starts_with("inner loop's GPC margins on its model below")
        );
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
