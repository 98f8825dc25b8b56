//! The film line as the controller runtime sees it: one interface for every line, simulated or
//! real. A line emits [`LineEvent`]s (gauge lane readings, completed scans, drive status) and
//! takes [`LineCommand`]s (cast-drum speed setpoint, enable).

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
