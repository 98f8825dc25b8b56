//! The control runtime: what runs the loops against a line.
//!
//! [`Station`] is its synchronous core, shared by the offline runner and the server's control
//! task: it takes the line's events as they come, judges every scan ([`measurement`]), and at
//! each control tick turns the newest verdicts and the drive's read-back into one controller
//! step and the speed command to send. It does no I/O and never blocks; whoever owns it decides
//! when the ticks happen (simulated steps or a clock).

pub mod alarms;
pub mod excitation;
pub mod margins;
pub mod measurement;
pub mod performance;
pub mod task;

use crate::control::cascade::{Cascade, CascadeEvent, CascadeInput};
use crate::control::modes::Mode;
use crate::control::single::SingleLoop;
use crate::plant::ScanStatus;
use crate::plant::{GaugeId, LineCommand, LineEvent};
use measurement::{GaugeChannel, QualityEvent, Rejection, ScanChecks, Verdict};

/// The controller a station runs.
#[derive(Debug, Clone)]
pub enum Controller {
    /// The cascade (GPC or PI).
    Cascade(Box<Cascade>),
    /// One loop, thin film → speed (the baseline).
    Single(Box<SingleLoop>),
}

/// The drive's last reported state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DriveStatus {
    /// Actual speed (m/min).
    pub actual_m_per_min: f64,
    /// Setpoint the drive follows (m/min).
    pub applied_setpoint_m_per_min: f64,
    /// Ready.
    pub ready: bool,
    /// Fault code.
    pub fault: Option<u8>,
    /// No status within the drive's timeout (`LineEvent::Drive::silent`).
    pub silent: bool,
}

/// What one control tick did.
#[derive(Debug, Clone, PartialEq)]
pub struct Tick {
    /// Verdict on the thick-sheet scan used.
    pub thick: Verdict,
    /// Verdict on the thin-film scan used.
    pub thin: Verdict,
    /// Speed command to send (m/min).
    pub speed_cmd: f64,
    /// Drive state the tick saw.
    pub drive: Option<DriveStatus>,
    /// Measurement-quality changes.
    pub quality: Vec<QualityEvent>,
    /// Controller events (mode forced, measurement held, model rejected, …).
    pub control: Vec<CascadeEvent>,
    /// The drive went silent since the last tick (it may be back already): the loops were shed
    /// and the manual drum speed is taken afresh from the drive.
    pub drive_lost: bool,
}

/// Why the loops are shed for the drive, said as the drive alarm says it: silent now, silent
/// since the last tick and back, or not ready.
fn shed_reason(drive: Option<DriveStatus>, ready: bool) -> &'static str {
    match drive {
        Some(d) if d.silent => "cast-drum drive silent",
        _ if ready => "cast-drum drive was silent",
        _ => "cast-drum drive not ready",
    }
}

/// The runtime's synchronous core: conditions measurements and steps the controller.
#[derive(Debug, Clone)]
pub struct Station {
    controller: Controller,
    thick: GaugeChannel,
    thin: GaugeChannel,
    drive: Option<DriveStatus>,
    readings_per_scan: [u16; 2],
    /// Per gauge, the scan the readings under way belong to: a reading of another scan starts
    /// them afresh, and a scan judges only its own (a scan frame lost, or one repeated with its
    /// readings after a gauge reset, would otherwise mix two scans' readings in one digest).
    reading_scan: [Option<u8>; 2],
    /// The drive went silent since the last tick (the controller is told at the tick, after any
    /// shed, so the shed's own MAN target does not undo it).
    lost_pending: bool,
    silent: bool,
    /// A drive status other than silence has come (a drive never heard is not "lost").
    heard_once: bool,
    /// Ticks in a row the drive has reported itself not ready without a fault (waiting for its
    /// first command or enable, as a drive node just started does).
    drive_waiting: u32,
    /// The drive has reported itself ready since the start (at a tick or between two): from
    /// then on not ready is alarmed at once, fault or not.
    drive_seen_ready: bool,
    /// A not-ready status (a fault first) reported since the last tick, by a drive that had
    /// been ready or with a fault: a drive that dropped out and came back between two ticks
    /// (statuses come every 50 ms over CAN, ticks every scan) is judged on it, as a silence is
    /// on `lost_pending`: shed, alarmed, a pending resume dropped.
    dropout: Option<DriveStatus>,
    /// What the line reads back as the applied speed.
    read_back: crate::control::cascade::SpeedReadBack,
}

impl Station {
    /// A station around `controller` with scan checks for both gauges.
    pub fn new(controller: Controller, thick: ScanChecks, thin: ScanChecks) -> Self {
        Self {
            controller,
            thick: GaugeChannel::new(GaugeId::Thick, thick),
            thin: GaugeChannel::new(GaugeId::Thin, thin),
            drive: None,
            readings_per_scan: [0; 2],
            reading_scan: [None; 2],
            lost_pending: false,
            silent: false,
            heard_once: false,
            drive_waiting: 0,
            drive_seen_ready: false,
            dropout: None,
            read_back: crate::control::cascade::SpeedReadBack::Setpoint,
        }
    }

    /// With the line's kind of speed read-back ([`crate::plant::Line::speed_read_back`]).
    pub fn with_read_back(mut self, read_back: crate::control::cascade::SpeedReadBack) -> Self {
        self.read_back = read_back;
        self
    }

    /// The controller.
    pub fn controller(&self) -> &Controller {
        &self.controller
    }

    /// The controller, for commands.
    pub fn controller_mut(&mut self) -> &mut Controller {
        &mut self.controller
    }

    /// A gauge's channel (counts, last accepted value).
    pub fn gauge(&self, g: GaugeId) -> &GaugeChannel {
        match g {
            GaugeId::Thick => &self.thick,
            GaugeId::Thin => &self.thin,
        }
    }

    /// The drive's last reported state.
    pub fn drive(&self) -> Option<DriveStatus> {
        self.drive
    }

    /// Ticks in a row, this one included, that the drive has reported itself not ready without
    /// a fault.
    pub fn drive_waiting(&self) -> u32 {
        self.drive_waiting
    }

    /// Whether the drive has reported itself ready at any time since the start.
    pub fn drive_seen_ready(&self) -> bool {
        self.drive_seen_ready
    }

    /// Takes one line event.
    pub fn ingest(&mut self, e: &LineEvent) {
        match *e {
            LineEvent::Lane { gauge, scan_id, lane, lanes, thickness_um, valid } => {
                self.readings_per_scan[gauge as usize] = lanes.saturating_mul(2);
                let fresh = self.reading_scan[gauge as usize].replace(scan_id) != Some(scan_id);
                let ch = match gauge {
                    GaugeId::Thick => &mut self.thick,
                    GaugeId::Thin => &mut self.thin,
                };
                if fresh {
                    ch.restart_readings();
                }
                ch.on_reading(lane, thickness_um, valid);
            }
            LineEvent::Scan { gauge, scan_id, mean_um, valid_lanes, status } => {
                let readings = self.readings_per_scan[gauge as usize].max(1);
                let own = self.reading_scan[gauge as usize].take() == Some(scan_id);
                let ch = match gauge {
                    GaugeId::Thick => &mut self.thick,
                    GaugeId::Thin => &mut self.thin,
                };
                if !own {
                    ch.restart_readings();
                }
                ch.on_scan(mean_um, valid_lanes, readings, status);
            }
            LineEvent::Drive { actual_m_per_min, applied_setpoint_m_per_min, ready, fault, silent } => {
                let status = DriveStatus { actual_m_per_min, applied_setpoint_m_per_min, ready, fault, silent };
                self.drive = Some(status);
                // Ready at any moment counts, also between ticks: a drop after it is alarmed at once.
                self.drive_seen_ready |= ready && !silent;
                // A drop once it has been ready, or a fault; not a drive still starting up (not
                // ready, no fault, never ready yet), which the restart waits for.
                let dropped = !ready && !silent && (fault.is_some() || self.drive_seen_ready);
                if dropped && self.dropout.is_none_or(|d| d.fault.is_none() && fault.is_some()) {
                    self.dropout = Some(status);
                }
                self.lost_pending |= silent && !self.silent && self.heard_once;
                self.silent = silent;
                self.heard_once |= !silent;
                match &mut self.controller {
                    Controller::Cascade(c) => c.set_line_ready(ready),
                    Controller::Single(s) => s.set_line_ready(ready),
                }
            }
        }
    }

    /// One control sample. A drive that is not ready sheds every loop to MAN first (the manual
    /// output holds the last command, and the controllers difference the speed the drive reports
    /// as applied), so nothing winds up while the line cannot follow.
    pub fn tick(&mut self) -> (Tick, LineCommand) {
        let mut quality = Vec::new();
        let thick = self.thick.take(&mut quality);
        let thin = self.thin.take(&mut quality);
        // The drive as this tick judges it: the last status, but not ready (with its fault) if
        // it reported so at any time since the last tick; the speeds are the last status's.
        let dropout = self.dropout.take();
        let drive = match (self.drive, dropout) {
            (Some(last), Some(d)) if last.ready => {
                Some(DriveStatus { ready: false, fault: d.fault, silent: false, ..last })
            }
            (last, _) => last,
        };
        let ready = drive.is_none_or(|d| d.ready);
        let waiting = drive.is_some_and(|d| !d.ready && d.fault.is_none() && !d.silent);
        self.drive_waiting = if waiting { self.drive_waiting.saturating_add(1) } else { 0 };
        // A drive gone silent since the last tick sheds the loops even if it is back by now
        // (power-cycled, it is not the drive the controllers were driving).
        let lost = std::mem::take(&mut self.lost_pending);
        // A gauge that reports itself faulted (or a CAN gauge gone silent) takes its loops to
        // MAN at once, rather than after the measurement-hold timeout.
        let faulted = |v: Verdict| matches!(v, Verdict::Rejected(Rejection::Status(ScanStatus::Fault)));
        let (speed_cmd, control) = match &mut self.controller {
            Controller::Cascade(c) => {
                let applied = drive.map_or(c.report().speed_cmd, |d| d.applied_setpoint_m_per_min);
                let mut shed = Vec::new();
                // The report still holds the last step's events: only the shed's are new.
                let before = c.report().events.len();
                if (!ready || lost) && (c.modes().inner != Mode::Man || c.modes().outer != Mode::Man) {
                    c.shed(shed_reason(drive, ready));
                    shed.extend_from_slice(&c.report().events[before..]);
                } else if faulted(thick) && (c.modes().inner != Mode::Man || c.modes().outer != Mode::Man) {
                    c.shed("gauge 1 faulted");
                    shed.extend_from_slice(&c.report().events[before..]);
                } else if faulted(thin) && c.modes().outer != Mode::Man {
                    let from = c.modes().outer;
                    if c.set_mode(crate::control::modes::LoopId::Outer, Mode::Man).is_ok() {
                        shed.push(CascadeEvent::ModeForced {
                            loop_id: crate::control::modes::LoopId::Outer,
                            from,
                            to: Mode::Man,
                            reason: "gauge 2 faulted",
                        });
                    }
                }
                // After the shed: its MAN target is the speed the drive had, which a drive
                // heard again after a silence must not be driven back to.
                if lost {
                    c.drive_lost();
                }
                let r = c.step(CascadeInput {
                    thick_um: thick.value(),
                    thin_um: thin.value(),
                    speed_applied: applied,
                    read_back: self.read_back,
                });
                shed.extend_from_slice(&r.events);
                (r.speed_cmd, shed)
            }
            Controller::Single(s) => {
                let applied = drive.map_or(s.report().out, |d| d.applied_setpoint_m_per_min);
                let mut events = Vec::new();
                if !ready && s.mode() != Mode::Man {
                    let from = s.mode();
                    if s.set_mode(Mode::Man).is_ok() {
                        events.push(CascadeEvent::ModeForced {
                            loop_id: crate::control::modes::LoopId::Inner,
                            from,
                            to: Mode::Man,
                            reason: shed_reason(drive, ready),
                        });
                    }
                }
                let out = s.step(thin.value(), applied, self.read_back);
                events.extend_from_slice(s.events());
                (out, events)
            }
        };
        let tick = Tick { thick, thin, speed_cmd, drive, quality, control, drive_lost: lost };
        (tick, LineCommand::Speed { m_per_min: speed_cmd })
    }
}
