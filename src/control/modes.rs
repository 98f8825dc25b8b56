//! Loop modes of the cascade as a pure state machine.
//!
//! * Outer loop (thin film): `MAN` or `AUTO`.
//! * Inner loop (thick sheet): `MAN`, `AUTO` (local setpoint) or `CAS` (setpoint from the
//!   outer loop: the cascade is *closed*).
//!
//! Rules:
//! * Any loop may always go to `MAN`.
//! * Inner `MAN → AUTO` needs a good thick-sheet measurement and a usable inner model.
//! * Inner `→ CAS` (closing the cascade) is refused unless the inner loop is in `AUTO` with a
//!   good measurement.
//! * Outer `MAN → AUTO` needs the cascade closed (inner `CAS`), a good thin-film measurement and
//!   a usable outer model.
//! * The inner loop leaving `CAS` (by request or shedding) forces the outer loop to `MAN`: an
//!   outer loop whose output goes nowhere must not integrate.
//! * [`ModeState::shed`] puts both loops in `MAN` (line or bus failure).

use serde::{Deserialize, Serialize};
use std::fmt;

/// Which loop.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LoopId {
    /// Thin film → thick-sheet setpoint.
    Outer,
    /// Thick sheet → cast-drum speed.
    Inner,
}

impl fmt::Display for LoopId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            LoopId::Outer => "outer",
            LoopId::Inner => "inner",
        })
    }
}

/// A loop mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "UPPERCASE")]
pub enum Mode {
    /// Manual: the operator sets the output.
    Man,
    /// Automatic on the local setpoint.
    Auto,
    /// Cascade: setpoint from the outer loop (inner loop only).
    Cas,
}

impl fmt::Display for Mode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Mode::Man => "MAN",
            Mode::Auto => "AUTO",
            Mode::Cas => "CAS",
        })
    }
}

/// Facts about the loops that decide which transitions are allowed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Conditions {
    /// Thick-sheet measurement is good and fresh.
    pub inner_pv_good: bool,
    /// Thin-film measurement is good and fresh.
    pub outer_pv_good: bool,
    /// The inner controller has a usable model / tuning.
    pub inner_ready: bool,
    /// The outer controller has a usable model / tuning.
    pub outer_ready: bool,
    /// The cast-drum drive is ready to follow a speed command (a tripped drive would shed any
    /// loop taken out of MAN at the next sample).
    pub line_ready: bool,
    /// The inner setpoint lies within the outer loop's output limits, so closing the cascade
    /// moves nothing (outside them, the outer loop would pull it in without an operator).
    pub cascade_sp_in_range: bool,
}

/// Why a mode request was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum ModeError {
    /// The outer loop has no CAS mode.
    #[error("the outer loop has no CAS mode")]
    NoCasOnOuter,
    /// The loop's measurement is not good.
    #[error("the {0} loop's measurement is not good")]
    BadMeasurement(LoopId),
    /// The loop's controller has no usable model.
    #[error("the {0} loop's controller is not ready (no accepted model)")]
    NotReady(LoopId),
    /// Closing the cascade needs inner AUTO first.
    #[error("closing the cascade needs the inner loop in AUTO first")]
    CascadeNeedsInnerAuto,
    /// A single loop has no cascade to follow.
    #[error("a single loop has no CAS mode")]
    NoCasOnSingle,
    /// The inner setpoint is outside the outer output limits: the outer loop could not hold it.
    #[error(
        "closing the cascade needs the thick-sheet setpoint within the outer loop's output limits \
         (it could not hold it there): move the setpoint inside them, or widen them, first"
    )]
    CascadeSetpointOutside,
    /// Outer AUTO needs the cascade closed.
    #[error("outer AUTO needs the cascade closed (inner loop in CAS)")]
    OuterNeedsCascade,
    /// The drive cannot follow a command.
    #[error("the cast-drum drive is not ready (reset it first)")]
    LineNotReady,
}

/// The modes of both loops.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ModeState {
    /// Outer loop: `Man` or `Auto`.
    pub outer: Mode,
    /// Inner loop: `Man`, `Auto` or `Cas`.
    pub inner: Mode,
}

/// The result of an accepted request: the new state and the loops whose mode changed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Transition {
    /// State before.
    pub from: ModeState,
    /// State after.
    pub to: ModeState,
    /// The outer loop was forced to MAN as a consequence (cascade opened).
    pub outer_forced_man: bool,
}

impl Default for ModeState {
    fn default() -> Self {
        Self { outer: Mode::Man, inner: Mode::Man }
    }
}

impl ModeState {
    /// Mode of one loop.
    pub fn get(&self, id: LoopId) -> Mode {
        match id {
            LoopId::Outer => self.outer,
            LoopId::Inner => self.inner,
        }
    }

    /// Whether the cascade is closed (inner in CAS).
    pub fn cascade_closed(&self) -> bool {
        self.inner == Mode::Cas
    }

    /// Applies a request, or says why not (the state is then unchanged).
    pub fn request(&self, id: LoopId, target: Mode, c: &Conditions) -> Result<Transition, ModeError> {
        let mut to = *self;
        match (id, target) {
            (LoopId::Outer, Mode::Cas) => return Err(ModeError::NoCasOnOuter),
            (LoopId::Outer, Mode::Man) => to.outer = Mode::Man,
            (LoopId::Outer, Mode::Auto) => {
                if self.outer != Mode::Auto {
                    if self.inner != Mode::Cas {
                        return Err(ModeError::OuterNeedsCascade);
                    }
                    if !c.line_ready {
                        return Err(ModeError::LineNotReady);
                    }
                    if !c.outer_pv_good {
                        return Err(ModeError::BadMeasurement(LoopId::Outer));
                    }
                    if !c.outer_ready {
                        return Err(ModeError::NotReady(LoopId::Outer));
                    }
                }
                to.outer = Mode::Auto;
            }
            (LoopId::Inner, Mode::Man) => to.inner = Mode::Man,
            (LoopId::Inner, Mode::Auto) => {
                if self.inner == Mode::Man {
                    if !c.line_ready {
                        return Err(ModeError::LineNotReady);
                    }
                    if !c.inner_pv_good {
                        return Err(ModeError::BadMeasurement(LoopId::Inner));
                    }
                    if !c.inner_ready {
                        return Err(ModeError::NotReady(LoopId::Inner));
                    }
                }
                to.inner = Mode::Auto;
            }
            (LoopId::Inner, Mode::Cas) => {
                if self.inner != Mode::Cas {
                    if self.inner != Mode::Auto {
                        return Err(ModeError::CascadeNeedsInnerAuto);
                    }
                    if !c.inner_pv_good {
                        return Err(ModeError::BadMeasurement(LoopId::Inner));
                    }
                    if !c.cascade_sp_in_range {
                        return Err(ModeError::CascadeSetpointOutside);
                    }
                }
                to.inner = Mode::Cas;
            }
        }
        let outer_forced_man = to.inner != Mode::Cas && to.outer == Mode::Auto;
        if outer_forced_man {
            to.outer = Mode::Man;
        }
        Ok(Transition { from: *self, to, outer_forced_man })
    }

    /// Both loops to MAN (line, drive or bus failure). Returns the transition.
    pub fn shed(&self) -> Transition {
        let to = ModeState { outer: Mode::Man, inner: Mode::Man };
        Transition { from: *self, to, outer_forced_man: self.outer == Mode::Auto }
    }

    /// The modes `id` could be switched to now (its current mode included).
    pub fn permitted(&self, id: LoopId, c: &Conditions) -> Vec<Mode> {
        modes_of(id).iter().copied().filter(|m| self.request(id, *m, c).is_ok()).collect()
    }

    /// The modes loop `id` could have but may not be switched to now, each with why.
    pub fn refused(&self, id: LoopId, c: &Conditions) -> Vec<(Mode, ModeError)> {
        modes_of(id).iter().filter_map(|&m| self.request(id, m, c).err().map(|e| (m, e))).collect()
    }
}

/// The modes loop `id` has (the outer loop no CAS).
pub fn modes_of(id: LoopId) -> &'static [Mode] {
    match id {
        LoopId::Outer => &[Mode::Man, Mode::Auto],
        LoopId::Inner => &[Mode::Man, Mode::Auto, Mode::Cas],
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use Mode::*;

    const GOOD: Conditions = Conditions {
        inner_pv_good: true,
        outer_pv_good: true,
        inner_ready: true,
        outer_ready: true,
        line_ready: true,
        cascade_sp_in_range: true,
    };

    fn st(outer: Mode, inner: Mode) -> ModeState {
        ModeState { outer, inner }
    }

    /// Every (state, loop, target) combination with good conditions, against the rule table.
    #[test]
    fn full_transition_table_with_good_conditions() {
        let states = [st(Man, Man), st(Man, Auto), st(Man, Cas), st(Auto, Cas)];
        for s in states {
            for (id, target) in [
                (LoopId::Outer, Man),
                (LoopId::Outer, Auto),
                (LoopId::Outer, Cas),
                (LoopId::Inner, Man),
                (LoopId::Inner, Auto),
                (LoopId::Inner, Cas),
            ] {
                let got = s.request(id, target, &GOOD);
                let expected: Result<ModeState, ModeError> = match (id, target) {
                    (LoopId::Outer, Cas) => Err(ModeError::NoCasOnOuter),
                    (LoopId::Outer, Man) => Ok(st(Man, s.inner)),
                    (LoopId::Outer, Auto) if s.inner != Cas => Err(ModeError::OuterNeedsCascade),
                    (LoopId::Outer, Auto) => Ok(st(Auto, Cas)),
                    (LoopId::Inner, Man) => Ok(st(Man, Man)),
                    (LoopId::Inner, Auto) => Ok(st(Man, Auto)),
                    (LoopId::Inner, Cas) if s.inner == Man => Err(ModeError::CascadeNeedsInnerAuto),
                    (LoopId::Inner, Cas) => Ok(st(s.outer, Cas)),
                };
                assert_eq!(got.map(|t| t.to), expected, "{s:?} {id} → {target}");
            }
        }
    }

    #[test]
    fn refusals_under_bad_conditions() {
        let bad_inner = Conditions { inner_pv_good: false, ..GOOD };
        assert_eq!(
            st(Man, Man).request(LoopId::Inner, Auto, &bad_inner),
            Err(ModeError::BadMeasurement(LoopId::Inner))
        );
        assert_eq!(
            st(Man, Auto).request(LoopId::Inner, Cas, &bad_inner),
            Err(ModeError::BadMeasurement(LoopId::Inner))
        );
        let outside = Conditions { cascade_sp_in_range: false, ..GOOD };
        assert_eq!(st(Man, Auto).request(LoopId::Inner, Cas, &outside), Err(ModeError::CascadeSetpointOutside));
        assert_eq!(st(Auto, Cas).request(LoopId::Inner, Cas, &outside).map(|t| t.to), Ok(st(Auto, Cas)), "in CAS");
        assert!(!st(Man, Auto).permitted(LoopId::Inner, &outside).contains(&Cas));
        let not_ready = Conditions { inner_ready: false, ..GOOD };
        assert_eq!(st(Man, Man).request(LoopId::Inner, Auto, &not_ready), Err(ModeError::NotReady(LoopId::Inner)));
        let bad_outer = Conditions { outer_pv_good: false, ..GOOD };
        assert_eq!(
            st(Man, Cas).request(LoopId::Outer, Auto, &bad_outer),
            Err(ModeError::BadMeasurement(LoopId::Outer))
        );
        let outer_not_ready = Conditions { outer_ready: false, ..GOOD };
        assert_eq!(
            st(Man, Cas).request(LoopId::Outer, Auto, &outer_not_ready),
            Err(ModeError::NotReady(LoopId::Outer))
        );
        // A drive that cannot follow: nothing leaves MAN, nothing is forced out of its mode.
        let tripped = Conditions { line_ready: false, ..GOOD };
        assert_eq!(st(Man, Man).request(LoopId::Inner, Auto, &tripped), Err(ModeError::LineNotReady));
        assert_eq!(st(Man, Cas).request(LoopId::Outer, Auto, &tripped), Err(ModeError::LineNotReady));
        assert_eq!(st(Man, Man).permitted(LoopId::Inner, &tripped), vec![Man]);
        assert_eq!(st(Man, Auto).permitted(LoopId::Inner, &tripped), vec![Man, Auto, Cas]);
        // Staying in a mode is never refused, whatever the conditions.
        let none = Conditions::default();
        assert!(st(Auto, Cas).request(LoopId::Outer, Auto, &none).is_ok());
        assert!(st(Man, Cas).request(LoopId::Inner, Cas, &none).is_ok());
        assert!(st(Man, Auto).request(LoopId::Inner, Auto, &none).is_ok());
    }

    #[test]
    fn opening_the_cascade_forces_outer_man() {
        let t = st(Auto, Cas).request(LoopId::Inner, Auto, &GOOD).expect("allowed");
        assert_eq!(t.to, st(Man, Auto));
        assert!(t.outer_forced_man);
        let t = st(Auto, Cas).shed();
        assert_eq!(t.to, st(Man, Man));
        assert!(t.outer_forced_man);
        let t = st(Man, Cas).request(LoopId::Inner, Auto, &GOOD).expect("allowed");
        assert!(!t.outer_forced_man);
    }

    #[test]
    fn permitted_modes() {
        assert_eq!(st(Man, Man).permitted(LoopId::Inner, &GOOD), vec![Man, Auto]);
        assert_eq!(st(Man, Auto).permitted(LoopId::Inner, &GOOD), vec![Man, Auto, Cas]);
        assert_eq!(st(Man, Auto).permitted(LoopId::Outer, &GOOD), vec![Man]);
        assert_eq!(st(Man, Cas).permitted(LoopId::Outer, &GOOD), vec![Man, Auto]);
        // The others, each with the refusal a request would get.
        assert_eq!(st(Man, Man).refused(LoopId::Inner, &GOOD), vec![(Cas, ModeError::CascadeNeedsInnerAuto)]);
        assert_eq!(st(Man, Auto).refused(LoopId::Outer, &GOOD), vec![(Auto, ModeError::OuterNeedsCascade)]);
        assert_eq!(st(Man, Cas).refused(LoopId::Outer, &GOOD), vec![]);
    }
}
