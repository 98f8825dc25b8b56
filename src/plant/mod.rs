//! The film line as the controller runtime sees it: one interface for every line, simulated or
//! real. A line emits [`LineEvent`]s (gauge lane readings, completed scans, drive status) and
//! takes [`LineCommand`]s (cast-drum speed setpoint, enable).

pub mod can_line;
pub mod can_node;
pub mod disturbance;
pub mod sim;

use serde::{Deserialize, Serialize};

/// Which scanning gauge.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GaugeId {
    /// Gauge 1, after the cast drum: thick sheet.
    Thick,
    /// Gauge 2, after the stretchers: thin film.
    Thin,
}

/// Status of a completed scan (as on the CAN `GaugeNScan` message).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ScanStatus {
    /// Good scan.
    Ok,
    /// Gauge standardising: no measurement.
    Standardising,
    /// Head off the sheet.
    OffSheet,
    /// Gauge fault.
    Fault,
}

/// Something the line reports.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum LineEvent {
    /// One lane reading of a scanning gauge.
    Lane {
        /// Gauge.
        gauge: GaugeId,
        /// Scan counter (wraps at 256).
        scan_id: u8,
        /// Lane across the web, 0 = operator side.
        lane: u16,
        /// Lanes per scan.
        lanes: u16,
        /// Reading (µm).
        thickness_um: f64,
        /// The reading is valid.
        valid: bool,
    },
    /// A scan is complete.
    Scan {
        /// Gauge.
        gauge: GaugeId,
        /// Scan counter (wraps at 256).
        scan_id: u8,
        /// Mean of the valid lanes (µm), `None` when none was valid.
        mean_um: Option<f64>,
        /// Valid readings in the scan (a scan reads every lane twice: across and back).
        valid_lanes: u16,
        /// Scan status.
        status: ScanStatus,
    },
    /// Cast-drum drive state.
    Drive {
        /// Actual drum speed (m/min).
        actual_m_per_min: f64,
        /// Speed setpoint the drive accepted (after its limits), m/min.
        applied_setpoint_m_per_min: f64,
        /// Drive ready (enabled, no fault).
        ready: bool,
        /// Fault code, when faulted.
        fault: Option<u8>,
        /// No status from the drive within its timeout (a line with its own drive link, CAN):
        /// then `ready` is false, `fault` is none and the speeds repeat the last known one. A
        /// flag, not a fault code, so no code the drive itself may report is taken for silence.
        #[serde(default)]
        silent: bool,
    },
}

/// Something the controller asks of the line.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum LineCommand {
    /// Cast-drum speed setpoint (m/min).
    Speed {
        /// Setpoint.
        m_per_min: f64,
    },
    /// Enable or disable the drive.
    Enable {
        /// On or off.
        on: bool,
    },
}

/// A line the control runtime can drive: the simulator here, the CAN-connected line later.
pub trait Line: Send + 'static {
    /// Lets `dt_s` of line time pass (the simulator computes it; a real line delivers what it
    /// received meanwhile) and pushes what the line reported into `out`. Never blocks.
    fn advance(&mut self, dt_s: f64, out: &mut Vec<LineEvent>);
    /// Sends a command.
    fn command(&mut self, cmd: LineCommand);
    /// `sim` or `can`.
    fn kind(&self) -> &'static str;
    /// The simulator behind this line, if it is one (disturbance injection).
    fn as_sim_mut(&mut self) -> Option<&mut sim::SimLine> {
        None
    }
    /// The simulator behind this line, if it is one.
    fn as_sim(&self) -> Option<&sim::SimLine> {
        None
    }
    /// Bus statistics, for a CAN-connected line.
    fn bus_stats(&self) -> Option<crate::can::bus::BusCounts> {
        None
    }
    /// Operator reset of a tripped drive: an `Enable` edge (off, then on). Whether the drive
    /// recovers is the drive's business; it reports its state as usual.
    fn reset_drive(&mut self) {}
    /// For a line with its own clock (a real gauge): changes each time gauge 1 completes a
    /// scan, so the runtime ticks on the scan instead of a free-running timer that would drift
    /// against it. `None`: the runtime's timer paces the line (the simulator).
    fn scan_signal(&self) -> Option<tokio::sync::watch::Receiver<u64>> {
        None
    }
    /// What this line reads back as the applied speed (the simulator: the drive's setpoint
    /// after its limits).
    fn speed_read_back(&self) -> crate::control::cascade::SpeedReadBack {
        crate::control::cascade::SpeedReadBack::Setpoint
    }
    /// Called by the control task several times a second between ticks: it is alive. A line
    /// whose commands go out on their own clock (CAN's `DriveCmd` every 50 ms) stops sending
    /// them when this stops, so the drive's watchdog acts on a hung controller.
    fn keepalive(&mut self) {}
}

impl Line for sim::SimLine {
    fn advance(&mut self, dt_s: f64, out: &mut Vec<LineEvent>) {
        let steps = (dt_s / self.config().step_s()).round().max(0.0) as u64;
        for _ in 0..steps {
            sim::SimLine::advance(self, out);
        }
    }
    fn command(&mut self, cmd: LineCommand) {
        sim::SimLine::command(self, cmd);
    }
    fn kind(&self) -> &'static str {
        "sim"
    }
    fn reset_drive(&mut self) {
        sim::SimLine::reset_drive(self);
    }
    fn as_sim_mut(&mut self) -> Option<&mut sim::SimLine> {
        Some(self)
    }
    fn as_sim(&self) -> Option<&sim::SimLine> {
        Some(self)
    }
}
