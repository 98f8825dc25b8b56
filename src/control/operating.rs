//! The inner loop's plant at another thick-sheet thickness and drum speed, and the range of
//! thicknesses, at the throughput of now, over which a control law keeps the margins guideline.
//!
//! The cast sheet's thickness is the mass balance `h = Q / (ρ W v)` (throughput `Q`, density
//! `ρ`, width `W`, drum speed `v`), so the inner loop's gain (thickness per drum speed) at a
//! point `(h, v)` is
//!
//! ```text
//! ∂h/∂v = −Q / (ρ W v²) = −h / v,
//! ```
//!
//! and a model that stands for the point `(h_m, v_m)` has, at `(h, v)`, its gain times
//! `k = (h / v) / (h_m / v_m)` (in any units, the model's percent of nominal too). The sheet
//! travels `L` metres from the drum to gauge 1 at the drum speed, so the transport delay moves
//! by
//!
//! ```text
//! Δτ = L / v − L / v_m = L (v_m − v) / (v v_m)
//! ```
//!
//! (`v` in m/min: × 60 s). Moved by `Δτ / T = n + f` loop samples (`n` whole, `0 ≤ f < 1`), the
//! model `q⁻ᵈ B / A` becomes `q⁻⁽ᵈ⁺ⁿ⁾ k B (1 − f + f q⁻¹) / A`: the scanning gauge averages over
//! a scan, so a fraction of a sample's delay moves that fraction of each input's effect into
//! the next sample. The delay stays at least one sample (the convention of [`super`]); with
//! `B` at its longest ([`MAX_NB`] coefficients) a fraction is rounded up to a whole sample
//! instead, more delay, never less (but for less than 1/20 of a sample, which is dropped).
//!
//! At the throughput of now, `h₀ v₀ = Q / (ρ W)`, a thickness `h` is cast at `v₀ h₀ / h`
//! ([`OperatingPoint::speed_for`]), so there `k = (h / h₀)² · (h₀ / v₀) / (h_m / v_m)`: a
//! thicker sheet, cast slower, has more gain and a longer delay. [`coverage`] walks from the
//! thickness of now towards each side in steps of 1/20 of the setpoint range and bisects the
//! first step at which the law, unchanged, falls short of the guideline on the moved plant: the
//! contiguous range around now (a gap narrower than a step can be stepped over), within the
//! setpoint limits and the thicknesses the drum's speed limits allow at this throughput. It
//! says nothing of the outer loop, whose delay to gauge 2 moves with the speed too.

use super::ControlError;
use super::gpc::LinearLaw;
use super::model::{Carima, MAX_NB};
use super::robust::{Guideline, margins_upto};
use serde::Serialize;
use std::cmp::Ordering;

/// Steps across the setpoint range in [`coverage`]'s walk.
const STEPS: f64 = 20.0;

/// Halvings of the step at which [`coverage`]'s walk falls short.
const BISECTIONS: usize = 6;

/// The least fraction of a sample rounded up to a whole one when `B` is at its longest.
const ROUND_UP_FROM: f64 = 0.05;

/// How far (a fraction of the setpoint range) the thickness of now may lie outside the
/// thicknesses a [`Span`] allows and still start a [`coverage`] at the nearest one: a drum a
/// hair past its speed limit, a measurement at a setpoint limit.
const START_SLACK: f64 = 0.01;

/// Where the inner loop runs: the thickness made and the drum speed it is made at.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct OperatingPoint {
    /// Thick-sheet thickness (µm).
    pub thick_um: f64,
    /// Cast-drum speed (m/min).
    pub speed_m_per_min: f64,
}

impl OperatingPoint {
    /// The drum speed that casts `thick_um` at this point's throughput: `v₀ h₀ / h`.
    pub fn speed_for(&self, thick_um: f64) -> f64 {
        self.speed_m_per_min * self.thick_um / thick_um
    }
}

/// The line's geometry and the limits a [`coverage`] keeps to.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Span {
    /// Cast drum → gauge 1 along the sheet (m).
    pub transport_m: f64,
    /// The loop's sample (s).
    pub sample_s: f64,
    /// The loop's setpoint limits (µm).
    pub thick_um: [f64; 2],
    /// The drum's speed limits (m/min).
    pub speed_m_per_min: [f64; 2],
}

/// What ends a [`Coverage`] on one side.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Bound {
    /// Beyond it, the law falls short of the guideline.
    Guideline,
    /// The loop's setpoint limit.
    SetpointLimit,
    /// The drum's speed limit: no thicker (slower) or thinner (faster) sheet at this throughput.
    SpeedLimit,
    /// Beyond it the transport delay is longer than a model may have
    /// ([`MAX_DELAY`](super::model::MAX_DELAY) samples).
    ModelLimit,
}

/// Why there is no [`Coverage`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum NoCoverage {
    /// The thickness of now lies outside the setpoint limits or the drum's speeds.
    OutsideSpan,
    /// The law falls short of the guideline at the point of now, with the model moved there.
    ShortHere,
    /// No model can be made at the point of now (a speed of 0, a delay past the longest).
    Unmodelled,
}

/// One end of a [`Coverage`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Edge {
    /// Thick-sheet thickness (µm).
    pub thick_um: f64,
    /// The drum speed it is cast at (m/min).
    pub speed_m_per_min: f64,
    /// What ends the range there.
    pub bound: Bound,
}

/// The thicknesses around now, at the throughput of now, at which a law meets a guideline.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Coverage {
    /// The point of now (the throughput it stands for).
    pub at: OperatingPoint,
    /// The point the model stands for, which the plant is moved from.
    pub model_at: OperatingPoint,
    /// The thinnest end (the fastest drum).
    pub thinnest: Edge,
    /// The thickest end (the slowest drum).
    pub thickest: Edge,
}

/// `model`, standing for the point `from`, moved to the point `to`: its gain by
/// `(h / v) / (h_m / v_m)` and its delay by the transport's (see the
/// [module documentation](self)).
pub fn plant_at(
    model: &Carima,
    from: OperatingPoint,
    to: OperatingPoint,
    transport_m: f64,
    sample_s: f64,
) -> Result<Carima, ControlError> {
    let positive = |field: &'static str, v: f64| {
        if v.is_finite() && v > 0.0 {
            Ok(())
        } else {
            Err(ControlError::invalid(field, format!("must be a positive number, not {v}")))
        }
    };
    positive("thick_um", from.thick_um)?;
    positive("speed_m_per_min", from.speed_m_per_min)?;
    positive("thick_um", to.thick_um)?;
    positive("speed_m_per_min", to.speed_m_per_min)?;
    positive("transport_m", transport_m)?;
    positive("sample_s", sample_s)?;
    let k = (to.thick_um / to.speed_m_per_min) / (from.thick_um / from.speed_m_per_min);
    // L (v_m − v) / (v v_m): exactly no move at the same speed.
    let (vm, v) = (from.speed_m_per_min, to.speed_m_per_min);
    let moved_s = 60.0 * transport_m * (vm - v) / (v * vm);
    let delay = (model.delay() as f64 + moved_s / sample_s).max(1.0);
    // A fraction within rounding of a whole sample is that sample.
    let whole = (delay + 1e-9).floor();
    let f = (delay - whole).max(0.0);
    let scaled = model.b().iter().map(|v| k * v);
    if f < 1e-9 {
        let b: Vec<f64> = scaled.collect();
        return Carima::new(model.a(), &b, whole as usize);
    }
    if model.b().len() >= MAX_NB {
        // Rounded up, but not for a trace of a sample (a point rounded to 0.01 m/min against
        // one that is not): that would read as a whole sample more at the point itself.
        let b: Vec<f64> = scaled.collect();
        return Carima::new(model.a(), &b, whole as usize + usize::from(f >= ROUND_UP_FROM));
    }
    let mut b = vec![0.0; model.b().len() + 1];
    for (i, v) in scaled.enumerate() {
        b[i] += (1.0 - f) * v;
        b[i + 1] += f * v;
    }
    Carima::new(model.a(), &b, whole as usize)
}

/// The contiguous range of thicknesses around the one of `now`, at the throughput of `now`,
/// in which `law`, unchanged, meets `guideline` with `model` (standing for `model_at`) moved
/// there ([`plant_at`]).
pub fn coverage(
    model: &Carima,
    law: &LinearLaw,
    guideline: Guideline,
    model_at: OperatingPoint,
    now: OperatingPoint,
    span: Span,
) -> Result<Coverage, NoCoverage> {
    if !(now.thick_um > 0.0 && now.speed_m_per_min > 0.0 && now.speed_m_per_min.is_finite()) {
        return Err(NoCoverage::Unmodelled);
    }
    // The drum's speed limits, as thicknesses: the fastest casts the thinnest.
    let by_speed = [now.speed_for(span.speed_m_per_min[1]), now.speed_for(span.speed_m_per_min[0])];
    let lo = (
        span.thick_um[0].max(by_speed[0]),
        if by_speed[0] > span.thick_um[0] { Bound::SpeedLimit } else { Bound::SetpointLimit },
    );
    let hi = (
        span.thick_um[1].min(by_speed[1]),
        if by_speed[1] < span.thick_um[1] { Bound::SpeedLimit } else { Bound::SetpointLimit },
    );
    let slack = START_SLACK * (span.thick_um[1] - span.thick_um[0]);
    if !(lo.0 <= hi.0 && lo.0 - slack <= now.thick_um && now.thick_um <= hi.0 + slack) {
        return Err(NoCoverage::OutsideSpan);
    }
    let h0 = now.thick_um.clamp(lo.0, hi.0);
    // Whether the guideline holds at `h`; `None`: no model there.
    let met = |h: f64| {
        let to = OperatingPoint { thick_um: h, speed_m_per_min: now.speed_for(h) };
        plant_at(model, model_at, to, span.transport_m, span.sample_s)
            .ok()
            .map(|p| guideline.met_by(&margins_upto(&p, law, guideline.delay_min_samples)))
    };
    match met(h0) {
        None => return Err(NoCoverage::Unmodelled),
        Some(false) => return Err(NoCoverage::ShortHere),
        Some(true) => {}
    }
    let step = (span.thick_um[1] - span.thick_um[0]) / STEPS;
    let edge = |end: (f64, Bound), dir: Ordering| {
        let mut good = h0;
        loop {
            let next = match dir {
                Ordering::Greater => (good + step).min(end.0),
                _ => (good - step).max(end.0),
            };
            if !(next != good && step > 0.0) {
                return (good, end.1);
            }
            match met(next) {
                Some(true) => good = next,
                first => {
                    let mut bad = (next, first);
                    for _ in 0..BISECTIONS {
                        let mid = 0.5 * (good + bad.0);
                        match met(mid) {
                            Some(true) => good = mid,
                            m => bad = (mid, m),
                        }
                    }
                    let bound = if bad.1.is_none() { Bound::ModelLimit } else { Bound::Guideline };
                    return (good, bound);
                }
            }
        }
    };
    let at_edge = |(thick_um, bound): (f64, Bound)| Edge { thick_um, speed_m_per_min: now.speed_for(thick_um), bound };
    Ok(Coverage {
        at: now,
        model_at,
        thinnest: at_edge(edge(lo, Ordering::Less)),
        thickest: at_edge(edge(hi, Ordering::Greater)),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::robust::margins;
    use crate::control::{Constraints, Gpc, GpcTuning};

    const AT: OperatingPoint = OperatingPoint { thick_um: 1000.0, speed_m_per_min: 30.0 };

    /// The point of thickness `h` at the throughput of [`AT`].
    fn cast(h: f64) -> OperatingPoint {
        OperatingPoint { thick_um: h, speed_m_per_min: AT.speed_for(h) }
    }

    fn model() -> Carima {
        Carima::new(&[1.0, -0.6], &[-0.4, -0.2], 3).unwrap()
    }

    #[test]
    fn at_the_point_the_model_stands_for_the_plant_is_the_model() {
        assert_eq!(plant_at(&model(), AT, AT, 15.0, 15.0).unwrap(), model());
        // Speeds whose reciprocals differ in the last place: still no move.
        let v = OperatingPoint { thick_um: 1040.4, speed_m_per_min: 0.1 + 0.2 };
        assert_eq!(plant_at(&model(), v, v, 15.0, 15.0).unwrap(), model());
    }

    #[test]
    fn a_thicker_sheet_is_cast_slower_with_the_gain_squared_and_the_transport_longer() {
        // 1250 µm at 24 m/min: gain × 1.5625; 15 m takes 37.5 s instead of 30 s: 0.5 sample more.
        assert!((AT.speed_for(1250.0) - 24.0).abs() < 1e-12);
        let p = plant_at(&model(), AT, cast(1250.0), 15.0, 15.0).unwrap();
        assert_eq!(p.delay(), 3);
        let k = 1.5625;
        let want = [-0.4 * k * 0.5, (-0.4 * 0.5 - 0.2 * 0.5) * k, -0.2 * k * 0.5];
        assert_eq!(p.b().len(), 3);
        for (g, w) in p.b().iter().zip(want) {
            assert!((g - w).abs() < 1e-12, "{:?}", p.b());
        }
        assert_eq!(p.a(), model().a());
        let gain = |m: &Carima| m.steady_state_gain().unwrap();
        assert!((gain(&p) / gain(&model()) - k).abs() < 1e-12);
        // A whole sample more: 1500 µm at 20 m/min, 45 s.
        let p = plant_at(&model(), AT, cast(1500.0), 15.0, 15.0).unwrap();
        assert_eq!((p.delay(), p.b().len()), (4, 2));
    }

    #[test]
    fn more_throughput_at_the_same_thickness_is_a_faster_drum_with_less_gain() {
        // 1000 µm at 33 m/min (10 % more throughput): gain × 30/33; 15 m in 27.3 s, not 30 s.
        let to = OperatingPoint { thick_um: 1000.0, speed_m_per_min: 33.0 };
        let p = plant_at(&model(), AT, to, 15.0, 15.0).unwrap();
        let gain = |m: &Carima| m.steady_state_gain().unwrap();
        assert!((gain(&p) / gain(&model()) - 30.0 / 33.0).abs() < 1e-12);
        let f = 1.0 - (60.0 * 15.0 * 3.0 / (33.0 * 30.0)) / 15.0;
        assert_eq!((p.delay(), p.b().len()), (2, 3));
        assert!((p.b()[0] - 30.0 / 33.0 * -0.4 * (1.0 - f)).abs() < 1e-12, "{:?}", p.b());
    }

    #[test]
    fn a_thinner_sheet_loses_delay_but_keeps_at_least_one_sample() {
        // 750 µm at 40 m/min: 22.5 s, 0.5 sample less: d = 2.5.
        let p = plant_at(&model(), AT, cast(750.0), 15.0, 15.0).unwrap();
        assert_eq!((p.delay(), p.b().len()), (2, 3));
        assert!((p.b()[0] - 0.5625 * -0.4 * 0.5).abs() < 1e-12);
        // A transport far longer than the model's delay allows: one sample left.
        let p = plant_at(&model(), AT, cast(500.0), 1000.0, 15.0).unwrap();
        assert_eq!(p.delay(), 1);
    }

    #[test]
    fn a_fraction_is_rounded_up_when_b_is_at_its_longest() {
        let long = Carima::new(&[1.0, -0.5], &[-0.1; MAX_NB], 3).unwrap();
        let p = plant_at(&long, AT, cast(1250.0), 15.0, 15.0).unwrap();
        assert_eq!((p.delay(), p.b().len()), (4, MAX_NB));
        // A trace of a sample (30.004 m/min against 30): not a whole sample more.
        let near = OperatingPoint { thick_um: 1000.0, speed_m_per_min: 29.996 };
        assert_eq!(plant_at(&long, AT, near, 15.0, 15.0).unwrap().delay(), 3);
    }

    #[test]
    fn impossible_points_are_refused_by_name() {
        let stopped = OperatingPoint { thick_um: 1000.0, speed_m_per_min: 0.0 };
        let e = plant_at(&model(), stopped, AT, 15.0, 15.0).unwrap_err();
        assert_eq!(e.field(), Some("speed_m_per_min"));
        let e = plant_at(&model(), AT, stopped, 15.0, 15.0).unwrap_err();
        assert_eq!(e.field(), Some("speed_m_per_min"));
        let e = plant_at(&model(), AT, AT, f64::NAN, 15.0).unwrap_err();
        assert_eq!(e.field(), Some("transport_m"));
    }

    /// The shipped starting model of the inner loop.
    fn shipped() -> Carima {
        Carima::new(&[1.0, -0.2, 0.0], &[-0.4, -0.24, 0.0], 3).unwrap()
    }

    /// The paper's inner tuning with `lambda`, on the shipped model.
    fn law(lambda: f64) -> LinearLaw {
        let t = GpcTuning { n1: 1, n2: 4, nu: 2, lambda, alpha: 0.0 };
        Gpc::new(shipped(), t, Constraints::NONE).unwrap().linear_law()
    }

    const SPAN: Span =
        Span { transport_m: 15.0, sample_s: 15.0, thick_um: [700.0, 1500.0], speed_m_per_min: [15.0, 45.0] };

    #[test]
    fn the_range_ends_where_the_moved_plant_falls_short_of_the_guideline() {
        let law = law(0.5);
        let g = Guideline::USUAL;
        let c = coverage(&shipped(), &law, g, AT, AT, SPAN).expect("met at the point of now");
        assert_eq!((c.at, c.model_at), (AT, AT));
        assert!(c.thinnest.thick_um <= 1000.0 && 1000.0 <= c.thickest.thick_um, "{c:?}");
        for e in [c.thinnest, c.thickest] {
            assert!((e.speed_m_per_min - AT.speed_for(e.thick_um)).abs() < 1e-12);
            let r = |h: f64| margins(&plant_at(&shipped(), AT, cast(h), 15.0, 15.0).unwrap(), &law);
            assert!(g.met_by(&r(e.thick_um)), "{e:?}");
            match e.bound {
                // Just past a guideline end it is short of it.
                Bound::Guideline => {
                    let past = e.thick_um + if e == c.thickest { 1.0 } else { -1.0 };
                    assert!(!g.met_by(&r(past)), "{e:?}: {:?}", r(past));
                }
                Bound::SetpointLimit => assert!(SPAN.thick_um.contains(&e.thick_um), "{e:?}"),
                Bound::SpeedLimit => {
                    assert!(SPAN.speed_m_per_min.iter().any(|v| (v - e.speed_m_per_min).abs() < 1e-9), "{e:?}")
                }
                Bound::ModelLimit => panic!("no delay here is past a model's: {e:?}"),
            }
        }
        // A thicker sheet raises the gain: this law's range ends at the guideline there.
        assert_eq!(c.thickest.bound, Bound::Guideline, "{c:?}");
        // The drum's top speed, 45 m/min, casts 667 µm: below the setpoint limit, so the
        // thinnest end is the setpoint's or the guideline's.
        assert_ne!(c.thinnest.bound, Bound::SpeedLimit, "{c:?}");
    }

    #[test]
    fn a_model_that_stands_for_a_thinner_sheet_covers_less_on_the_thick_side() {
        // The same law and model, the model standing for 950 µm at the throughput of now: the
        // plant at every thickness has more gain than the model says, so the thick end comes
        // sooner, by the ratio the gain moves with: (h / h_m)².
        let law = law(0.5);
        let here = coverage(&shipped(), &law, Guideline::USUAL, AT, AT, SPAN).unwrap();
        let thinner = coverage(&shipped(), &law, Guideline::USUAL, cast(950.0), AT, SPAN).unwrap();
        assert_eq!(thinner.model_at, cast(950.0));
        assert!(thinner.thickest.thick_um < here.thickest.thick_um - 30.0, "{here:?} vs {thinner:?}");
        // Stood for far enough from now, not even now is covered.
        assert_eq!(coverage(&shipped(), &law, Guideline::USUAL, cast(800.0), AT, SPAN), Err(NoCoverage::ShortHere));
    }

    #[test]
    fn the_drums_speed_limit_ends_a_range_before_the_setpoint_does() {
        let span = Span { speed_m_per_min: [25.0, 32.0], ..SPAN };
        let c = coverage(&shipped(), &law(50.0), Guideline::USUAL, AT, AT, span).expect("a slow law meets it");
        assert_eq!(c.thinnest.bound, Bound::SpeedLimit);
        assert!((c.thinnest.thick_um - 937.5).abs() < 1e-9, "{c:?}");
        assert_eq!(c.thickest.bound, Bound::SpeedLimit);
        assert!((c.thickest.thick_um - 1200.0).abs() < 1e-9, "{c:?}");
        // A drum a hair past its top speed starts the range at its end, not none.
        let past = OperatingPoint { thick_um: 1000.0, speed_m_per_min: 32.01 };
        let c = coverage(&shipped(), &law(50.0), Guideline::USUAL, past, past, span).expect("at the limit");
        assert_eq!((c.thinnest.bound, c.thinnest.thick_um), (Bound::SpeedLimit, past.speed_for(32.0)));
    }

    #[test]
    fn a_transport_past_what_a_model_may_have_ends_the_range_at_the_model_limit() {
        // 600 m to gauge 1: 7 samples more from 45 m/min at 39.78 m/min (1131.3 µm), a delay
        // of 65, past the 64 a model may have; the law, detuned, stands far more than that.
        let span = Span { transport_m: 600.0, speed_m_per_min: [5.0, 45.0], ..SPAN };
        let now = OperatingPoint { thick_um: 1000.0, speed_m_per_min: 45.0 };
        let model = Carima::new(&[1.0, -0.2, 0.0], &[-0.4, -0.24, 0.0], 58).unwrap();
        let slow = GpcTuning { n1: 58, n2: 64, nu: 1, lambda: 1e4, alpha: 0.0 };
        let law = Gpc::new(model.clone(), slow, Constraints::NONE).unwrap().linear_law();
        let c = coverage(&model, &law, Guideline::USUAL, now, now, span).expect("met now");
        assert_eq!(c.thickest.bound, Bound::ModelLimit, "{c:?}");
        let v65 = 45.0 / (1.0 + 7.0 * 15.0 * 45.0 / 36_000.0);
        assert!((c.thickest.thick_um - now.speed_for(v65)).abs() < 1.0, "{c:?}: {}", now.speed_for(v65));
    }

    #[test]
    fn no_range_where_the_law_is_short_of_the_guideline_now_or_the_point_is_outside_the_span() {
        let law = law(0.5);
        let strict = Guideline { modulus_min: 0.99, ..Guideline::USUAL };
        assert_eq!(coverage(&shipped(), &law, strict, AT, AT, SPAN), Err(NoCoverage::ShortHere));
        let outside = OperatingPoint { thick_um: 1600.0, speed_m_per_min: 18.75 };
        assert_eq!(coverage(&shipped(), &law, Guideline::USUAL, outside, outside, SPAN), Err(NoCoverage::OutsideSpan));
        let stopped = OperatingPoint { thick_um: 1000.0, speed_m_per_min: 0.0 };
        assert_eq!(coverage(&shipped(), &law, Guideline::USUAL, AT, stopped, SPAN), Err(NoCoverage::Unmodelled));
        assert_eq!(coverage(&shipped(), &law, Guideline::USUAL, stopped, AT, SPAN), Err(NoCoverage::Unmodelled));
    }
}
