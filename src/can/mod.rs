//! The CAN message set of a filmline line (`config/filmline.dbc`): frames, the codec with
//! CRC-8/AUTOSAR and rolling counters, and the checks that keep a bad frame from being acted on.
//!
//! This is the wire format the CAN-connected line (drive and gauge nodes) and the HMI share;
//! the transports (SocketCAN, socketcand) and the line built on them come on top of it.

pub mod bus;
pub mod codec;
pub mod socketcand;

pub use codec::{CodecError, CounterCheck, Frame, Message, crc8_autosar, decode, encode};
