//! Encoding and decoding of the filmline message set. Signals are little-endian (Intel) bit
//! fields, unsigned, `physical = raw × factor`; encoding rounds to the nearest raw value and
//! refuses what does not fit. `DriveCmd` and `DriveStatus` carry a CRC-8/AUTOSAR (poly 0x2F,
//! init 0xFF, xorout 0xFF) of bytes 1..7 in byte 0 and a 4-bit rolling counter.
//!
//! The layout table [`MESSAGES`] is the one source for the codec; a test checks it against
//! `config/filmline.dbc`, which other tools (cantools, bus monitors) load.

use crate::plant::{GaugeId, ScanStatus};

/// A classic CAN frame with a standard 11-bit identifier.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Frame {
    /// Identifier (11 bit).
    pub id: u16,
    /// Data length, 0 … 8.
    pub len: u8,
    /// Data; bytes past `len` are zero.
    pub data: [u8; 8],
}

impl Frame {
    /// The data bytes in use.
    pub fn bytes(&self) -> &[u8] {
        &self.data[..usize::from(self.len.min(8))]
    }
}

/// One signal of a message: bit position and width (little-endian), scale.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Signal {
    /// Name as in the DBC.
    pub name: &'static str,
    /// Start bit (Intel numbering).
    pub start: u8,
    /// Width in bits.
    pub len: u8,
    /// `physical = raw × factor`.
    pub factor: f64,
}

impl Signal {
    /// The largest physical value it carries (unsigned: the smallest is 0).
    pub fn max(&self) -> f64 {
        ((1u64 << self.len) - 1) as f64 * self.factor
    }
}

/// The `DriveCmd` speed setpoint's largest value (m/min): the drum speeds a CAN line can command
/// are `0 ..= this`.
pub fn speed_setpoint_max_m_per_min() -> f64 {
    MESSAGES
        .iter()
        .filter(|m| m.id == 0x200)
        .flat_map(|m| m.signals)
        .find(|s| s.name == "SpeedSetpoint")
        .map_or(0.0, Signal::max)
}

/// One message of the set.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MessageSpec {
    /// Identifier.
    pub id: u16,
    /// Name as in the DBC.
    pub name: &'static str,
    /// Data length.
    pub dlc: u8,
    /// Signals.
    pub signals: &'static [Signal],
}

const fn sig(name: &'static str, start: u8, len: u8, factor: f64) -> Signal {
    Signal { name, start, len, factor }
}

const LANE_1: &[Signal] = &[
    sig("ScanId", 0, 8, 1.0),
    sig("LaneIndex", 8, 16, 1.0),
    sig("LaneCount", 24, 16, 1.0),
    sig("Thickness", 40, 16, 0.1),
    sig("Valid", 56, 1, 1.0),
];
const LANE_2: &[Signal] = &[
    sig("ScanId", 0, 8, 1.0),
    sig("LaneIndex", 8, 16, 1.0),
    sig("LaneCount", 24, 16, 1.0),
    sig("Thickness", 40, 16, 0.01),
    sig("Valid", 56, 1, 1.0),
];
const SCAN_1: &[Signal] = &[
    sig("ScanId", 0, 8, 1.0),
    sig("MeanThickness", 8, 24, 0.1),
    sig("ValidLanes", 32, 16, 1.0),
    sig("Status", 48, 2, 1.0),
];
const SCAN_2: &[Signal] = &[
    sig("ScanId", 0, 8, 1.0),
    sig("MeanThickness", 8, 24, 0.01),
    sig("ValidLanes", 32, 16, 1.0),
    sig("Status", 48, 2, 1.0),
];
const HEARTBEAT: &[Signal] = &[sig("NodeState", 0, 8, 1.0)];

/// The message set.
pub const MESSAGES: &[MessageSpec] = &[
    MessageSpec {
        id: 0x200,
        name: "DriveCmd",
        dlc: 8,
        signals: &[
            sig("DriveCmd_CRC", 0, 8, 1.0),
            sig("DriveCmd_Counter", 8, 4, 1.0),
            sig("Enable", 12, 1, 1.0),
            sig("SpeedSetpoint", 16, 24, 0.001),
        ],
    },
    MessageSpec {
        id: 0x180,
        name: "DriveStatus",
        dlc: 8,
        signals: &[
            sig("DriveStatus_CRC", 0, 8, 1.0),
            sig("DriveStatus_Counter", 8, 4, 1.0),
            sig("Ready", 12, 1, 1.0),
            sig("Fault", 13, 1, 1.0),
            sig("ActualSpeed", 16, 24, 0.001),
            sig("FaultCode", 40, 8, 1.0),
        ],
    },
    MessageSpec { id: 0x310, name: "Gauge1Lane", dlc: 8, signals: LANE_1 },
    MessageSpec { id: 0x311, name: "Gauge1Scan", dlc: 8, signals: SCAN_1 },
    MessageSpec { id: 0x320, name: "Gauge2Lane", dlc: 8, signals: LANE_2 },
    MessageSpec { id: 0x321, name: "Gauge2Scan", dlc: 8, signals: SCAN_2 },
    MessageSpec { id: 0x701, name: "HeartbeatHmi", dlc: 1, signals: HEARTBEAT },
    MessageSpec { id: 0x702, name: "HeartbeatDrive", dlc: 1, signals: HEARTBEAT },
    MessageSpec { id: 0x703, name: "HeartbeatGauge1", dlc: 1, signals: HEARTBEAT },
    MessageSpec { id: 0x704, name: "HeartbeatGauge2", dlc: 1, signals: HEARTBEAT },
];

/// A node on the bus (heartbeat sender).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Node {
    /// filmline.
    Hmi,
    /// Cast-drum drive.
    Drive,
    /// Gauge 1.
    Gauge1,
    /// Gauge 2.
    Gauge2,
}

/// A decoded message.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Message {
    /// HMI → drive.
    DriveCmd {
        /// Rolling counter 0 … 15.
        counter: u8,
        /// Drive enable.
        enable: bool,
        /// m/min.
        speed_setpoint_m_per_min: f64,
    },
    /// Drive → HMI.
    DriveStatus {
        /// Rolling counter.
        counter: u8,
        /// Ready.
        ready: bool,
        /// Faulted.
        fault: bool,
        /// m/min.
        actual_speed_m_per_min: f64,
        /// Fault code (0 = none).
        fault_code: u8,
    },
    /// One gauge reading.
    Lane {
        /// Which gauge.
        gauge: GaugeId,
        /// Scan counter.
        scan_id: u8,
        /// Lane.
        lane: u16,
        /// Lanes per scan.
        lanes: u16,
        /// µm.
        thickness_um: f64,
        /// Reading valid.
        valid: bool,
    },
    /// A completed scan.
    Scan {
        /// Which gauge.
        gauge: GaugeId,
        /// Scan counter.
        scan_id: u8,
        /// µm.
        mean_um: f64,
        /// Valid readings.
        valid_lanes: u16,
        /// Status.
        status: ScanStatus,
    },
    /// A node's heartbeat.
    Heartbeat {
        /// Sender.
        node: Node,
        /// Node state byte.
        state: u8,
    },
}

/// Why a frame was not built or not accepted.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CodecError {
    /// No message with this identifier.
    #[error("unknown identifier 0x{0:03X}")]
    UnknownId(u16),
    /// The data length is not the message's.
    #[error("0x{id:03X}: length {len}, expected {want}")]
    WrongLength {
        /// Identifier.
        id: u16,
        /// Received length.
        len: u8,
        /// Expected.
        want: u8,
    },
    /// Byte 0 does not match the CRC of bytes 1..7.
    #[error("0x{id:03X}: CRC 0x{got:02X}, expected 0x{want:02X}")]
    BadCrc {
        /// Identifier.
        id: u16,
        /// In the frame.
        got: u8,
        /// Computed.
        want: u8,
    },
    /// A value does not fit its signal.
    #[error("{signal}: {value} is outside the signal's range")]
    OutOfRange {
        /// Signal name.
        signal: &'static str,
        /// The value.
        value: f64,
    },
}

/// CRC-8/AUTOSAR: poly 0x2F, init 0xFF, no reflection, xorout 0xFF (check value 0xDF).
pub fn crc8_autosar(bytes: &[u8]) -> u8 {
    let mut crc: u8 = 0xFF;
    for &b in bytes {
        crc ^= b;
        for _ in 0..8 {
            crc = if crc & 0x80 != 0 { (crc << 1) ^ 0x2F } else { crc << 1 };
        }
    }
    crc ^ 0xFF
}

fn spec(id: u16) -> Option<&'static MessageSpec> {
    MESSAGES.iter().find(|m| m.id == id)
}

fn put(data: &mut [u8; 8], start: u8, len: u8, raw: u64) {
    for k in 0..len {
        let bit = usize::from(start + k);
        let (byte, off) = (bit / 8, bit % 8);
        if raw >> k & 1 == 1 {
            data[byte] |= 1 << off;
        } else {
            data[byte] &= !(1 << off);
        }
    }
}

fn get(data: &[u8; 8], start: u8, len: u8) -> u64 {
    let mut v = 0u64;
    for k in 0..len {
        let bit = usize::from(start + k);
        v |= u64::from(data[bit / 8] >> (bit % 8) & 1) << k;
    }
    v
}

fn raw_of(s: &Signal, value: f64) -> Result<u64, CodecError> {
    let raw = (value / s.factor).round();
    let max = ((1u64 << s.len) - 1) as f64;
    if !raw.is_finite() || raw < 0.0 || raw > max {
        return Err(CodecError::OutOfRange { signal: s.name, value });
    }
    Ok(raw as u64)
}

fn set(frame: &mut Frame, m: &MessageSpec, name: &str, value: f64) -> Result<(), CodecError> {
    let s = m.signals.iter().find(|s| s.name == name).copied().ok_or(CodecError::UnknownId(m.id))?;
    let raw = raw_of(&s, value)?;
    put(&mut frame.data, s.start, s.len, raw);
    Ok(())
}

fn val(frame: &Frame, m: &MessageSpec, name: &str) -> f64 {
    m.signals.iter().find(|s| s.name == name).map_or(0.0, |s| get(&frame.data, s.start, s.len) as f64 * s.factor)
}

fn status_code(s: ScanStatus) -> f64 {
    match s {
        ScanStatus::Ok => 0.0,
        ScanStatus::Standardising => 1.0,
        ScanStatus::OffSheet => 2.0,
        ScanStatus::Fault => 3.0,
    }
}

fn status_of(code: f64) -> ScanStatus {
    match code as u8 {
        0 => ScanStatus::Ok,
        1 => ScanStatus::Standardising,
        2 => ScanStatus::OffSheet,
        _ => ScanStatus::Fault,
    }
}

/// Builds the frame of a message (CRC filled in where the message has one).
pub fn encode(msg: &Message) -> Result<Frame, CodecError> {
    let (id, fields): (u16, Vec<(&str, f64)>) = match *msg {
        Message::DriveCmd { counter, enable, speed_setpoint_m_per_min } => (
            0x200,
            vec![
                ("DriveCmd_Counter", f64::from(counter)),
                ("Enable", f64::from(u8::from(enable))),
                ("SpeedSetpoint", speed_setpoint_m_per_min),
            ],
        ),
        Message::DriveStatus { counter, ready, fault, actual_speed_m_per_min, fault_code } => (
            0x180,
            vec![
                ("DriveStatus_Counter", f64::from(counter)),
                ("Ready", f64::from(u8::from(ready))),
                ("Fault", f64::from(u8::from(fault))),
                ("ActualSpeed", actual_speed_m_per_min),
                ("FaultCode", f64::from(fault_code)),
            ],
        ),
        Message::Lane { gauge, scan_id, lane, lanes, thickness_um, valid } => (
            if gauge == GaugeId::Thick { 0x310 } else { 0x320 },
            vec![
                ("ScanId", f64::from(scan_id)),
                ("LaneIndex", f64::from(lane)),
                ("LaneCount", f64::from(lanes)),
                ("Thickness", thickness_um),
                ("Valid", f64::from(u8::from(valid))),
            ],
        ),
        Message::Scan { gauge, scan_id, mean_um, valid_lanes, status } => (
            if gauge == GaugeId::Thick { 0x311 } else { 0x321 },
            vec![
                ("ScanId", f64::from(scan_id)),
                ("MeanThickness", mean_um),
                ("ValidLanes", f64::from(valid_lanes)),
                ("Status", status_code(status)),
            ],
        ),
        Message::Heartbeat { node, state } => (
            match node {
                Node::Hmi => 0x701,
                Node::Drive => 0x702,
                Node::Gauge1 => 0x703,
                Node::Gauge2 => 0x704,
            },
            vec![("NodeState", f64::from(state))],
        ),
    };
    let m = spec(id).ok_or(CodecError::UnknownId(id))?;
    let mut f = Frame { id, len: m.dlc, data: [0; 8] };
    for (name, v) in fields {
        set(&mut f, m, name, v)?;
    }
    if id == 0x200 || id == 0x180 {
        f.data[0] = crc8_autosar(&f.data[1..8]);
    }
    Ok(f)
}

/// Decodes a frame; an unknown identifier, a wrong length or a bad CRC is an error, so the
/// caller counts the frame and does not act on it.
pub fn decode(f: &Frame) -> Result<Message, CodecError> {
    let m = spec(f.id).ok_or(CodecError::UnknownId(f.id))?;
    if f.len != m.dlc {
        return Err(CodecError::WrongLength { id: f.id, len: f.len, want: m.dlc });
    }
    if f.id == 0x200 || f.id == 0x180 {
        let want = crc8_autosar(&f.data[1..8]);
        if f.data[0] != want {
            return Err(CodecError::BadCrc { id: f.id, got: f.data[0], want });
        }
    }
    let v = |name| val(f, m, name);
    let gauge = if f.id & 0xF0 == 0x10 { GaugeId::Thick } else { GaugeId::Thin };
    Ok(match f.id {
        0x200 => Message::DriveCmd {
            counter: v("DriveCmd_Counter") as u8,
            enable: v("Enable") != 0.0,
            speed_setpoint_m_per_min: v("SpeedSetpoint"),
        },
        0x180 => Message::DriveStatus {
            counter: v("DriveStatus_Counter") as u8,
            ready: v("Ready") != 0.0,
            fault: v("Fault") != 0.0,
            actual_speed_m_per_min: v("ActualSpeed"),
            fault_code: v("FaultCode") as u8,
        },
        0x310 | 0x320 => Message::Lane {
            gauge,
            scan_id: v("ScanId") as u8,
            lane: v("LaneIndex") as u16,
            lanes: v("LaneCount") as u16,
            thickness_um: v("Thickness"),
            valid: v("Valid") != 0.0,
        },
        0x311 | 0x321 => Message::Scan {
            gauge,
            scan_id: v("ScanId") as u8,
            mean_um: v("MeanThickness"),
            valid_lanes: v("ValidLanes") as u16,
            status: status_of(v("Status")),
        },
        id => Message::Heartbeat {
            node: match id {
                0x701 => Node::Hmi,
                0x702 => Node::Drive,
                0x703 => Node::Gauge1,
                _ => Node::Gauge2,
            },
            state: v("NodeState") as u8,
        },
    })
}

/// A rolling 4-bit counter's continuity: the next frame must carry `last + 1` (mod 16), or
/// skip at most `tolerance` values; a repeated counter is a stuck sender.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CounterCheck {
    last: Option<u8>,
    tolerance: u8,
}

/// A counter that broke continuity.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum CounterError {
    /// Same counter as the previous frame.
    #[error("counter {0} repeated")]
    Repeated(u8),
    /// Frames missing.
    #[error("counter jumped by {0}")]
    Skipped(u8),
}

impl CounterCheck {
    /// Accepts up to `tolerance` lost frames between two counters.
    pub fn new(tolerance: u8) -> Self {
        Self { last: None, tolerance: tolerance.min(14) }
    }

    /// Checks a received counter; the first one is always accepted.
    pub fn check(&mut self, counter: u8) -> Result<(), CounterError> {
        let c = counter & 0x0F;
        let r = match self.last {
            None => Ok(()),
            Some(l) if l == c => Err(CounterError::Repeated(c)),
            Some(l) => {
                let step = (c + 16 - l) % 16;
                if step - 1 <= self.tolerance { Ok(()) } else { Err(CounterError::Skipped(step - 1)) }
            }
        };
        self.last = Some(c);
        r
    }
}
