//! Alarms with ISA-18.2 states: a condition becoming true raises an alarm *active-unacked*; an
//! acknowledgement makes it *active-acked*; the condition clearing before the ack leaves it
//! *cleared-unacked* (return to normal, unacknowledged) until acknowledged. Acked and cleared
//! alarms disappear. Conditions with a deadband and a delay (thickness deviation) are debounced
//! by [`Debounce`] before they reach [`Alarms::set`].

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

/// Every alarm the runtime knows, with its id (stable, used in the API) and severity.
pub const ALARMS: [(&str, Severity); 11] = [
    ("thin_deviation", Severity::High),
    ("thick_deviation", Severity::Medium),
    ("thick_gauge", Severity::High),
    ("thin_gauge", Severity::High),
    ("inner_model", Severity::Medium),
    ("outer_model", Severity::Medium),
    ("drive_fault", Severity::High),
    ("can_bus", Severity::High),
    ("output_saturated", Severity::Medium),
    ("history", Severity::Medium),
    ("loop_overrun", Severity::Low),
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
    /// What the condition is (last text while active).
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
    /// New state (`None`: back to normal).
    pub state: Option<AlarmState>,
    /// Its text.
    pub message: String,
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
}

/// The alarm table.
#[derive(Debug, Clone, Default)]
pub struct Alarms {
    list: Vec<Alarm>,
}

impl Alarms {
    /// Alarms not in the normal state, in the order they were raised.
    pub fn list(&self) -> &[Alarm] {
        &self.list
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

    /// Sets the condition of `id`; returns the state change, if any.
    pub fn set(
        &mut self,
        id: &'static str,
        active: bool,
        message: impl FnOnce() -> String,
        t_ms: i64,
    ) -> Option<AlarmChange> {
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
                Some(AlarmChange { id, state: Some(AlarmState::ActiveUnacked), message })
            }
            (None, false) => None,
            (Some(i), true) => {
                let a = &mut self.list[i];
                if a.state == AlarmState::ClearedUnacked {
                    a.state = AlarmState::ActiveUnacked;
                    a.message = message();
                    a.changed_ms = t_ms;
                    return Some(AlarmChange { id, state: Some(a.state), message: a.message.clone() });
                }
                None
            }
            (Some(i), false) => {
                let a = &mut self.list[i];
                match a.state {
                    AlarmState::ActiveUnacked => {
                        a.state = AlarmState::ClearedUnacked;
                        a.changed_ms = t_ms;
                        Some(AlarmChange { id, state: Some(a.state), message: a.message.clone() })
                    }
                    AlarmState::ActiveAcked => {
                        let a = self.list.remove(i);
                        Some(AlarmChange { id, state: None, message: a.message })
                    }
                    AlarmState::ClearedUnacked => None,
                }
            }
        }
    }

    /// Acknowledges `id`.
    pub fn ack(&mut self, id: &str, t_ms: i64) -> Result<AlarmChange, AckError> {
        if !ALARMS.iter().any(|(k, _)| *k == id) {
            return Err(AckError::Unknown(id.to_string()));
        }
        let Some(i) = self.list.iter().position(|a| a.id == id) else {
            return Err(AckError::NothingToAck(id.to_string()));
        };
        let a = &mut self.list[i];
        match a.state {
            AlarmState::ActiveUnacked => {
                a.state = AlarmState::ActiveAcked;
                a.changed_ms = t_ms;
                Ok(AlarmChange { id: a.id, state: Some(a.state), message: a.message.clone() })
            }
            AlarmState::ClearedUnacked => {
                let a = self.list.remove(i);
                Ok(AlarmChange { id: a.id, state: None, message: a.message })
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
