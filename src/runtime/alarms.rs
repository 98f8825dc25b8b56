//! Alarms with ISA-18.2 states: a condition becoming true raises an alarm *active-unacked*; an
//! acknowledgement makes it *active-acked*; the condition clearing before the ack leaves it
//! *cleared-unacked* (return to normal, unacknowledged) until acknowledged. Acked and cleared
//! alarms disappear. Conditions with a deadband and a delay (thickness deviation) are debounced
//! by [`Debounce`] before they reach [`Alarms::set`].
//!
//! **Shelving** (ISA-18.2 §11): an operator may shelve an alarm, for a stated reason and at most a
//! shift ([`MAX_SHELVE_MIN`]), e.g. a gauge alarm during its calibration. A shelved alarm leaves the
//! list (nothing to acknowledge) and its condition raises nothing, though it is followed; when the
//! time is up or it is unshelved, a condition still present raises it again at once,
//! unacknowledged. A cleared alarm cannot be shelved (it waits for its acknowledgement). Shelves
//! are part of the persisted state, so a restart does not unshelve early nor forget one.

use serde::{Deserialize, Serialize};

/// ISA-18.2 alarm state (the normal state is not listed).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AlarmState {
    /// Condition present, not acknowledged.
    ActiveUnacked,
    /// Condition present, acknowledged.
    ActiveAcked,
    /// Condition gone, not acknowledged.
    ClearedUnacked,
}

impl AlarmState {
    /// The state's name as the API writes it; `None` is the normal state.
    pub fn name(state: Option<Self>) -> &'static str {
        match state {
            Some(Self::ActiveUnacked) => "active_unacked",
            Some(Self::ActiveAcked) => "active_acked",
            Some(Self::ClearedUnacked) => "cleared_unacked",
            None => "normal",
        }
    }
}

/// The text of a deviation alarm: `what` at `pv_um` off `sp_um` by more than `limit`. Without
/// a usable scan now it says so rather than showing a value (a shelved alarm takes its text
/// every tick its condition holds, and returns with the last one).
pub fn deviation_text(what: &str, pv_um: Option<f64>, sp_um: f64, decimals: usize, limit: &str) -> String {
    match pv_um {
        Some(v) => format!("{what} {v:.decimals$} µm off setpoint {sp_um:.decimals$} µm by more than {limit}"),
        None => format!("{what} off setpoint {sp_um:.decimals$} µm by more than {limit} (no usable scan now)"),
    }
}

/// How urgent.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Severity {
    /// Product off specification or control lost.
    High,
    /// Needs attention.
    Medium,
    /// For information.
    Low,
}

/// The longest part of an unknown alarm id an error or an audit row quotes (characters).
pub const ID_SHOWN_CHARS: usize = 64;

/// Every alarm the runtime knows, with its id (stable, used in the API) and severity.
pub const ALARMS: [(&str, Severity); 14] = [
    ("thin_deviation", Severity::High),
    ("thick_deviation", Severity::Medium),
    ("thick_gauge", Severity::High),
    ("thin_gauge", Severity::High),
    ("inner_model", Severity::Medium),
    ("outer_model", Severity::Medium),
    ("drive_fault", Severity::High),
    ("can_bus", Severity::High),
    ("drive_commanded_elsewhere", Severity::High),
    ("output_saturated", Severity::Medium),
    ("history", Severity::Medium),
    ("loop_overrun", Severity::Low),
    ("inner_margins", Severity::Low),
    ("outer_margins", Severity::Low),
];

/// One alarm that is not in the normal state.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Alarm {
    /// Id, one of [`ALARMS`].
    pub id: &'static str,
    /// Severity.
    pub severity: Severity,
    /// State.
    pub state: AlarmState,
    /// What the condition is: its text when raised (or raised again from cleared-unacked, or
    /// back from a shelf: the last text while shelved). Not refreshed while it stays active,
    /// so a steady condition formats nothing.
    pub message: String,
    /// When it was raised (ms since the Unix epoch, line time).
    pub raised_ms: i64,
    /// When the state last changed.
    pub changed_ms: i64,
}

/// An alarm as kept in the persisted state, so an unacknowledged alarm survives a restart
/// (ISA-18.2: only an operator's acknowledgement ends it). The severity comes from [`ALARMS`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SavedAlarm {
    /// Id.
    pub id: String,
    /// State when saved.
    pub state: AlarmState,
    /// Its text.
    pub message: String,
    /// When it was raised (ms).
    pub raised_ms: i64,
    /// When its state last changed (ms).
    pub changed_ms: i64,
}

/// A change of an alarm's state, for the event log.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct AlarmChange {
    /// Alarm id.
    pub id: &'static str,
    /// New state (`None`: back to normal, or shelved when `shelved`).
    pub state: Option<AlarmState>,
    /// Its text.
    pub message: String,
    /// The alarm left the list because it was shelved, not because it returned to normal.
    pub shelved: bool,
}

/// Longest shelving (min): one shift.
pub const MAX_SHELVE_MIN: f64 = 480.0;
/// Longest reason for a shelving (characters).
pub const MAX_REASON_CHARS: usize = 200;

/// A shelved alarm.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Shelved {
    /// Alarm id.
    pub id: String,
    /// Who shelved it.
    pub by: String,
    /// Why.
    pub reason: String,
    /// Since (ms, line time).
    pub since_ms: i64,
    /// Until (ms, line time).
    pub until_ms: i64,
    /// The alarm's condition as last reported while shelved (some conditions, such as a model
    /// rejection, are reported only when they change): it decides whether the alarm returns.
    #[serde(default)]
    pub condition: bool,
    /// Its text while the condition holds.
    #[serde(default)]
    pub message: String,
}

/// Shelving failed: nothing changed.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ShelveError {
    /// No such alarm id.
    #[error("unknown alarm `{0}`")]
    Unknown(String),
    /// A bad value.
    #[error("{field}: {message}")]
    Invalid {
        /// `minutes` or `reason`.
        field: &'static str,
        /// What is wrong.
        message: String,
    },
    /// Unshelving an alarm that is not shelved.
    #[error("alarm `{0}` is not shelved")]
    NotShelved(String),
    /// A cleared alarm waits for its acknowledgement, not for a shelf.
    #[error("alarm `{0}` has cleared: acknowledge it instead")]
    Cleared(String),
}

/// Acknowledging failed.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum AckError {
    /// No such alarm id.
    #[error("unknown alarm `{0}`")]
    Unknown(String),
    /// The alarm is in the normal state or already acknowledged.
    #[error("alarm `{0}` has nothing to acknowledge")]
    NothingToAck(String),
    /// The alarm is shelved.
    #[error("alarm `{0}` is shelved: unshelve it first")]
    Shelved(String),
}

/// A gauge's alarm from its scans' verdicts: on after two rejected in a row (a single spike is
/// rejected quietly), off after two usable in a row (one usable scan between rejected ones does
/// not clear it: a gauge rejecting two scans in three would raise and clear it every 45 s).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ScanRun {
    bad: u32,
    good: u32,
    on: bool,
}

impl ScanRun {
    /// Scans in a row that raise (rejected) or clear (usable) the alarm.
    pub const IN_A_ROW: u32 = 2;

    /// A run restored after a restart with the alarm `on` (its debounce is not replayed).
    pub fn seeded(on: bool) -> Self {
        Self { bad: 0, good: 0, on }
    }

    /// Takes the next scan's verdict; returns whether the alarm is on.
    pub fn judge(&mut self, rejected: bool) -> bool {
        (self.bad, self.good) = if rejected { (self.bad + 1, 0) } else { (0, self.good + 1) };
        self.on = if self.on { self.good < Self::IN_A_ROW } else { self.bad >= Self::IN_A_ROW };
        self.on
    }
}

/// The alarm table.
#[derive(Debug, Clone, Default)]
pub struct Alarms {
    list: Vec<Alarm>,
    shelved: Vec<Shelved>,
    /// A shelved alarm's condition changed since [`Alarms::take_shelf_changed`]: the persisted
    /// shelf is out of date (a restart would not raise it at the shelf's end). Its message
    /// alone (a deviation's value) does not count: saved with the next save.
    shelf_changed: bool,
}

impl Alarms {
    /// Alarms not in the normal state, in the order they were raised.
    pub fn list(&self) -> &[Alarm] {
        &self.list
    }

    /// Whether a shelved alarm's condition changed since the last call (then the persisted
    /// state is saved again).
    pub fn take_shelf_changed(&mut self) -> bool {
        std::mem::take(&mut self.shelf_changed)
    }

    /// The table as saved in the persisted state.
    pub fn saved(&self) -> Vec<SavedAlarm> {
        self.list
            .iter()
            .map(|a| SavedAlarm {
                id: a.id.to_string(),
                state: a.state,
                message: a.message.clone(),
                raised_ms: a.raised_ms,
                changed_ms: a.changed_ms,
            })
            .collect()
    }

    /// Restores a saved table; returns the ids it does not know (a newer or older version's),
    /// which are not restored. An alarm restored active is re-judged at the next evaluation:
    /// if its condition has gone, it clears as it would have without the restart.
    pub fn restore(&mut self, saved: &[SavedAlarm]) -> Vec<String> {
        let mut unknown = Vec::new();
        self.list.clear();
        for a in saved {
            match ALARMS.iter().find(|(k, _)| *k == a.id) {
                Some(&(id, severity)) if !self.list.iter().any(|x| x.id == id) => self.list.push(Alarm {
                    id,
                    severity,
                    state: a.state,
                    message: a.message.clone(),
                    raised_ms: a.raised_ms,
                    changed_ms: a.changed_ms,
                }),
                Some(_) => {}
                None => unknown.push(a.id.clone()),
            }
        }
        unknown
    }

    /// Shelved alarms.
    pub fn shelved(&self) -> &[Shelved] {
        &self.shelved
    }

    /// Restores saved shelves, dropping those of unknown alarms and repeated ids, bounding each
    /// to a shift from its start and taking shelved ids off the alarm list. Call it after
    /// [`Alarms::restore`].
    pub fn restore_shelved(&mut self, saved: &[Shelved]) {
        self.shelved.clear();
        for s in saved {
            if ALARMS.iter().any(|(k, _)| *k == s.id) && !self.shelved.iter().any(|x| x.id == s.id) {
                let mut s = s.clone();
                s.until_ms = s.until_ms.min(s.since_ms + (MAX_SHELVE_MIN * 60_000.0) as i64);
                self.shelved.push(s);
            }
        }
        let shelved = &self.shelved;
        self.list.retain(|a| !shelved.iter().any(|s| s.id == a.id));
    }

    /// Shelves `id` for `minutes` (a shelved one: its time and reason are replaced, each shelving
    /// is one audited decision of at most a shift); returns the change when it leaves the list.
    /// A cleared alarm is refused: it waits for an acknowledgement.
    pub fn shelve(
        &mut self,
        id: &str,
        by: &str,
        reason: &str,
        minutes: f64,
        t_ms: i64,
    ) -> Result<Option<AlarmChange>, ShelveError> {
        let Some(&(known, _)) = ALARMS.iter().find(|(k, _)| *k == id) else {
            return Err(ShelveError::Unknown(crate::history::quote(id, ID_SHOWN_CHARS).into_owned()));
        };
        if !minutes.is_finite() || minutes <= 0.0 || minutes > MAX_SHELVE_MIN {
            let message = format!("must be within (0, {MAX_SHELVE_MIN}] (at most a shift)");
            return Err(ShelveError::Invalid { field: "minutes", message });
        }
        let reason = reason.trim();
        if reason.is_empty() || reason.chars().count() > MAX_REASON_CHARS {
            let message = format!("say why, in at most {MAX_REASON_CHARS} characters");
            return Err(ShelveError::Invalid { field: "reason", message });
        }
        // One line in the alarm list and the audit trail, as a note or a grade's description.
        if reason.chars().any(crate::history::breaks_a_line) {
            let message = "one line, no control characters".to_string();
            return Err(ShelveError::Invalid { field: "reason", message });
        }
        let pos = self.list.iter().position(|a| a.id == known);
        if pos.is_some_and(|i| self.list[i].state == AlarmState::ClearedUnacked) {
            return Err(ShelveError::Cleared(known.to_string()));
        }
        // The condition now: active if listed (the list holds it), else as already shelved.
        let previous = self.shelved.iter().position(|s| s.id == known).map(|i| self.shelved.remove(i));
        let (condition, message) = match (pos, previous) {
            (Some(i), _) => (true, self.list[i].message.clone()),
            (None, Some(p)) => (p.condition, p.message),
            (None, None) => (false, String::new()),
        };
        self.shelved.push(Shelved {
            id: known.to_string(),
            by: by.to_string(),
            reason: reason.to_string(),
            since_ms: t_ms,
            until_ms: t_ms + (minutes * 60_000.0).round() as i64,
            condition,
            message,
        });
        Ok(pos.map(|i| {
            self.list.remove(i);
            AlarmChange {
                id: known,
                state: None,
                message: format!("shelved for {minutes} min: {reason}"),
                shelved: true,
            }
        }))
    }

    /// Unshelves `id`; a condition still present raises it again at once, unacknowledged.
    pub fn unshelve(&mut self, id: &str, t_ms: i64) -> Result<(Shelved, Option<AlarmChange>), ShelveError> {
        if !ALARMS.iter().any(|(k, _)| *k == id) {
            return Err(ShelveError::Unknown(crate::history::quote(id, ID_SHOWN_CHARS).into_owned()));
        }
        let i = self.shelved.iter().position(|s| s.id == id).ok_or_else(|| ShelveError::NotShelved(id.to_string()))?;
        let s = self.shelved.remove(i);
        let change = self.returned(&s, t_ms);
        Ok((s, change))
    }

    /// Unshelves those whose time is up at `t_ms`; returns them, each with the alarm it raises
    /// again if its condition is still present.
    pub fn expire(&mut self, t_ms: i64) -> Vec<(Shelved, Option<AlarmChange>)> {
        // Every tick: nothing due (the usual case) allocates nothing.
        if !self.shelved.iter().any(|s| s.until_ms <= t_ms) {
            return Vec::new();
        }
        let (done, keep): (Vec<Shelved>, Vec<Shelved>) =
            std::mem::take(&mut self.shelved).into_iter().partition(|s| s.until_ms <= t_ms);
        self.shelved = keep;
        done.into_iter()
            .map(|s| {
                let change = self.returned(&s, t_ms);
                (s, change)
            })
            .collect()
    }

    /// An unshelved alarm whose condition still holds: raised again, unacknowledged.
    fn returned(&mut self, s: &Shelved, t_ms: i64) -> Option<AlarmChange> {
        let &(id, _) = ALARMS.iter().find(|(k, _)| *k == s.id)?;
        let message = s.message.clone();
        s.condition.then(|| self.set(id, true, || message, t_ms)).flatten()
    }

    /// Sets the condition of `id`; returns the state change, if any. A shelved alarm raises
    /// nothing.
    pub fn set(
        &mut self,
        id: &'static str,
        active: bool,
        message: impl FnOnce() -> String,
        t_ms: i64,
    ) -> Option<AlarmChange> {
        if let Some(s) = self.shelved.iter_mut().find(|s| s.id == id) {
            if s.condition != active {
                self.shelf_changed = true;
            }
            s.condition = active;
            if active {
                s.message = message();
            }
            return None;
        }
        let pos = self.list.iter().position(|a| a.id == id);
        match (pos, active) {
            (None, true) => {
                let severity = ALARMS.iter().find(|(k, _)| *k == id).map_or(Severity::Medium, |(_, s)| *s);
                let message = message();
                self.list.push(Alarm {
                    id,
                    severity,
                    state: AlarmState::ActiveUnacked,
                    message: message.clone(),
                    raised_ms: t_ms,
                    changed_ms: t_ms,
                });
                Some(AlarmChange { id, state: Some(AlarmState::ActiveUnacked), message, shelved: false })
            }
            (None, false) => None,
            (Some(i), true) => {
                let a = &mut self.list[i];
                if a.state == AlarmState::ClearedUnacked {
                    a.state = AlarmState::ActiveUnacked;
                    a.message = message();
                    a.changed_ms = t_ms;
                    return Some(AlarmChange { id, state: Some(a.state), message: a.message.clone(), shelved: false });
                }
                None
            }
            (Some(i), false) => {
                let a = &mut self.list[i];
                match a.state {
                    AlarmState::ActiveUnacked => {
                        a.state = AlarmState::ClearedUnacked;
                        a.changed_ms = t_ms;
                        Some(AlarmChange { id, state: Some(a.state), message: a.message.clone(), shelved: false })
                    }
                    AlarmState::ActiveAcked => {
                        let a = self.list.remove(i);
                        Some(AlarmChange { id, state: None, message: a.message, shelved: false })
                    }
                    AlarmState::ClearedUnacked => None,
                }
            }
        }
    }

    /// Acknowledges `id`.
    pub fn ack(&mut self, id: &str, t_ms: i64) -> Result<AlarmChange, AckError> {
        if !ALARMS.iter().any(|(k, _)| *k == id) {
            return Err(AckError::Unknown(crate::history::quote(id, ID_SHOWN_CHARS).into_owned()));
        }
        if self.shelved.iter().any(|s| s.id == id) {
            return Err(AckError::Shelved(id.to_string()));
        }
        let Some(i) = self.list.iter().position(|a| a.id == id) else {
            return Err(AckError::NothingToAck(id.to_string()));
        };
        let a = &mut self.list[i];
        match a.state {
            AlarmState::ActiveUnacked => {
                a.state = AlarmState::ActiveAcked;
                a.changed_ms = t_ms;
                Ok(AlarmChange { id: a.id, state: Some(a.state), message: a.message.clone(), shelved: false })
            }
            AlarmState::ClearedUnacked => {
                let a = self.list.remove(i);
                Ok(AlarmChange { id: a.id, state: None, message: a.message, shelved: false })
            }
            AlarmState::ActiveAcked => Err(AckError::NothingToAck(id.to_string())),
        }
    }
}

/// A debounced threshold: active after `delay` samples beyond `limit`, cleared after `delay`
/// samples within `limit − deadband`.
#[derive(Debug, Clone)]
pub struct Debounce {
    limit: f64,
    deadband: f64,
    delay: u32,
    active: bool,
    count: u32,
}

impl Debounce {
    /// A debounced `|x| > limit` condition.
    pub fn new(limit: f64, deadband: f64, delay: u32) -> Self {
        Self { limit, deadband, delay: delay.max(1), active: false, count: 0 }
    }

    /// Starts from `active` (an alarm restored after a restart), as if the debounce had settled.
    pub fn seed(&mut self, active: bool) {
        self.active = active;
        self.count = 0;
    }

    /// Feeds one sample (`None`: no measurement, the state holds); returns the debounced state.
    pub fn update(&mut self, x: Option<f64>) -> bool {
        let Some(x) = x else { return self.active };
        let crossing = if self.active { x.abs() < self.limit - self.deadband } else { x.abs() > self.limit };
        if crossing {
            self.count += 1;
            if self.count >= self.delay {
                self.active = !self.active;
                self.count = 0;
            }
        } else {
            self.count = 0;
        }
        self.active
    }
}

#[cfg(test)]
mod tests {
    use super::AlarmState;

    /// `AlarmState::name` is written by hand for the journal; it must stay the name serde puts
    /// in the API, or a journal row and the snapshot would call one state two things.
    #[test]
    fn state_names_match_the_serde_names() {
        for state in [AlarmState::ActiveUnacked, AlarmState::ActiveAcked, AlarmState::ClearedUnacked] {
            let serde_name = serde_json::to_value(state).expect("a unit variant serialises");
            assert_eq!(serde_name, serde_json::Value::from(AlarmState::name(Some(state))), "{state:?}");
        }
        assert_eq!(AlarmState::name(None), "normal");
    }
}
