//! The CAN message set: CRC-8/AUTOSAR, every message round-trips at its limits with rounding to
//! the nearest raw value, bad frames are refused, counters are checked, and the codec's layout
//! is the one in `config/filmline.dbc`.

use filmline::can::codec::{CounterCheck, CounterError, MESSAGES, Node};
use filmline::can::{CodecError, Frame, Message, crc8_autosar, decode, encode};
use filmline::plant::{GaugeId, ScanStatus};

#[test]
fn crc8_autosar_check_value() {
    assert_eq!(crc8_autosar(b"123456789"), 0xDF);
    assert_eq!(crc8_autosar(&[0x00, 0x00, 0x00, 0x00]), 0x12);
    assert_eq!(crc8_autosar(&[]), 0x00);
}

fn raw(f: &Frame, start: u32, len: u32) -> u64 {
    let v = u64::from_le_bytes(f.data);
    (v >> start) & ((1u64 << len) - 1)
}

#[test]
fn every_message_round_trips_at_its_limits_with_nearest_rounding() {
    // Drive command: 0.001 m/min resolution, 24 bits.
    for (speed, want_raw) in [(0.0, 0u64), (30.0004, 30_000), (30.0006, 30_001), (16_777.215, 16_777_215)] {
        let m = Message::DriveCmd { counter: 7, enable: true, speed_setpoint_m_per_min: speed };
        let f = encode(&m).unwrap();
        assert_eq!((f.id, f.len), (0x200, 8));
        assert_eq!(raw(&f, 16, 24), want_raw, "{speed}");
        assert_eq!(raw(&f, 8, 4), 7);
        assert_eq!(f.data[0], crc8_autosar(&f.data[1..8]));
        let Message::DriveCmd { counter, enable, speed_setpoint_m_per_min } = decode(&f).unwrap() else { panic!() };
        assert_eq!((counter, enable), (7, true));
        assert_eq!((speed_setpoint_m_per_min * 1000.0).round() as u64, want_raw);
    }
    assert!(matches!(
        encode(&Message::DriveCmd { counter: 0, enable: false, speed_setpoint_m_per_min: 16_777.215_6 }),
        Err(CodecError::OutOfRange { signal: "SpeedSetpoint", .. })
    ));
    assert!(encode(&Message::DriveCmd { counter: 0, enable: false, speed_setpoint_m_per_min: -0.001 }).is_err());
    // The range the configuration judges a CAN line's output limits by is the signal's.
    let max = filmline::can::codec::speed_setpoint_max_m_per_min();
    assert!((max - 16_777.215).abs() < 1e-9, "{max}");
    encode(&Message::DriveCmd { counter: 0, enable: true, speed_setpoint_m_per_min: max }).unwrap();
    assert!(encode(&Message::DriveCmd { counter: 16, enable: false, speed_setpoint_m_per_min: 1.0 }).is_err());
    // Drive status.
    let m = Message::DriveStatus {
        counter: 15,
        ready: false,
        fault: true,
        actual_speed_m_per_min: 29.9995,
        fault_code: 255,
    };
    let f = encode(&m).unwrap();
    assert_eq!(raw(&f, 16, 24), 30_000, "29.9995 rounds to nearest (half away from zero)");
    let Message::DriveStatus { counter, ready, fault, fault_code, .. } = decode(&f).unwrap() else { panic!() };
    assert_eq!((counter, ready, fault, fault_code), (15, false, true, 255));
    // Lanes: 0.1 µm on gauge 1, 0.01 µm on gauge 2.
    for (gauge, id, t, want) in [(GaugeId::Thick, 0x310, 1040.44, 10_404u64), (GaugeId::Thin, 0x320, 85.005, 8_501)] {
        let m = Message::Lane { gauge, scan_id: 255, lane: 31, lanes: 32, thickness_um: t, valid: true };
        let f = encode(&m).unwrap();
        assert_eq!(f.id, id);
        assert_eq!(raw(&f, 40, 16), want, "{t}");
        let Message::Lane { gauge: g, scan_id, lane, lanes, valid, .. } = decode(&f).unwrap() else { panic!() };
        assert_eq!((g, scan_id, lane, lanes, valid), (gauge, 255, 31, 32, true));
    }
    assert!(
        encode(&Message::Lane {
            gauge: GaugeId::Thin,
            scan_id: 0,
            lane: 0,
            lanes: 32,
            thickness_um: 655.36,
            valid: true
        })
        .is_err()
    );
    // Scans with every status.
    for status in [ScanStatus::Ok, ScanStatus::Standardising, ScanStatus::OffSheet, ScanStatus::Fault] {
        let m = Message::Scan { gauge: GaugeId::Thin, scan_id: 9, mean_um: 84.996, valid_lanes: 64, status };
        let f = encode(&m).unwrap();
        assert_eq!((f.id, raw(&f, 8, 24)), (0x321, 8_500));
        assert!(
            matches!(decode(&f).unwrap(), Message::Scan { status: s, valid_lanes: 64, scan_id: 9, .. } if s == status)
        );
    }
    // Heartbeats.
    for (node, id) in [(Node::Hmi, 0x701), (Node::Drive, 0x702), (Node::Gauge1, 0x703), (Node::Gauge2, 0x704)] {
        let f = encode(&Message::Heartbeat { node, state: 5 }).unwrap();
        assert_eq!((f.id, f.len, f.data[0]), (id, 1, 5));
        assert_eq!(decode(&f).unwrap(), Message::Heartbeat { node, state: 5 });
    }
}

#[test]
fn bad_frames_are_refused() {
    let good = encode(&Message::DriveCmd { counter: 1, enable: true, speed_setpoint_m_per_min: 30.0 }).unwrap();
    let mut bad = good;
    bad.data[3] ^= 0x01;
    assert!(matches!(decode(&bad), Err(CodecError::BadCrc { id: 0x200, .. })));
    let mut short = good;
    short.len = 7;
    assert!(matches!(decode(&short), Err(CodecError::WrongLength { id: 0x200, len: 7, want: 8 })));
    assert_eq!(decode(&Frame { id: 0x123, len: 8, data: [0; 8] }), Err(CodecError::UnknownId(0x123)));
}

#[test]
fn counters_must_advance_within_tolerance() {
    let mut c = CounterCheck::new(2);
    assert_eq!(c.check(14), Ok(()));
    assert_eq!(c.check(15), Ok(()));
    assert_eq!(c.check(0), Ok(()), "wraps");
    assert_eq!(c.check(0), Err(CounterError::Repeated(0)));
    assert_eq!(c.check(3), Ok(()), "two lost frames tolerated");
    assert_eq!(c.check(7), Err(CounterError::Skipped(3)));
}

/// The codec's table and the DBC file describe the same frames.
#[test]
fn the_codec_matches_the_dbc() {
    let dbc = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/config/filmline.dbc")).unwrap();
    let mut current: Option<(u16, String, u8)> = None;
    let mut seen = Vec::new();
    // (message id, signal name) of every DBC signal: the codec has none the DBC lacks.
    let mut signals = Vec::new();
    for line in dbc.lines() {
        let l = line.trim();
        if let Some(rest) = l.strip_prefix("BO_ ") {
            let parts: Vec<&str> = rest.split_whitespace().collect();
            let id: u16 = parts[0].parse().unwrap();
            let name = parts[1].trim_end_matches(':').to_string();
            let dlc: u8 = parts[2].parse().unwrap();
            current = Some((id, name, dlc));
            let spec = MESSAGES.iter().find(|m| m.id == id).unwrap_or_else(|| panic!("0x{id:X} not in the codec"));
            assert_eq!((spec.name, spec.dlc), (current.as_ref().unwrap().1.as_str(), dlc));
            seen.push(id);
        } else if let Some(rest) = l.strip_prefix("SG_ ") {
            let (id, _, _) = current.as_ref().unwrap();
            let spec = MESSAGES.iter().find(|m| m.id == *id).unwrap();
            let name = rest.split_whitespace().next().unwrap();
            signals.push((*id, name.to_string()));
            let layout = rest.split(':').nth(1).unwrap().trim();
            let (bits, rest) = layout.split_once('@').unwrap();
            let (start, len) = bits.split_once('|').unwrap();
            assert!(rest.starts_with("1+"), "{name}: little-endian unsigned");
            let factor: f64 = rest.split('(').nth(1).unwrap().split(',').next().unwrap().parse().unwrap();
            let s =
                spec.signals.iter().find(|s| s.name == name).unwrap_or_else(|| panic!("{name} not in {}", spec.name));
            assert_eq!(
                (s.start, s.len, s.factor),
                (start.parse().unwrap(), len.parse().unwrap(), factor),
                "{}.{name}",
                spec.name
            );
        }
    }
    seen.sort();
    let mut all: Vec<u16> = MESSAGES.iter().map(|m| m.id).collect();
    all.sort();
    assert_eq!(seen, all, "every codec message is in the DBC");
    for m in MESSAGES {
        for sg in m.signals {
            assert!(
                signals.iter().any(|(id, name)| *id == m.id && name == sg.name),
                "{}.{} is in the codec but not in the DBC",
                m.name,
                sg.name
            );
        }
    }
}

/// socketcand tells a standard identifier from an extended one by its length, as socketcand
/// and python-can read it: eight digits are extended whatever the value (`00000311` is not
/// the gauge-1 scan), and filmline writes standard ones with three.
#[test]
fn socketcand_identifiers_are_standard_or_extended_by_their_length() {
    use filmline::can::socketcand::{
        ProtocolError, error_element, frame_element, parse_frame, parse_send, send_element,
    };
    let words = |s: &str| s.split_whitespace().map(str::to_string).collect::<Vec<_>>();
    let f = parse_frame(&words("frame 311 1.000000 0102")).unwrap();
    assert_eq!((f.id, f.len, f.bytes()), (0x311, 2, &[1u8, 2][..]));
    assert!(matches!(parse_frame(&words("frame 00000311 1.000000 0102")), Err(ProtocolError::Foreign(_))));
    assert!(matches!(parse_send(&words("send 00000703 1 01")), Err(ProtocolError::Foreign(_))));
    assert!(matches!(parse_frame(&words("frame 1ABCDEF 1.000000 01")), Err(ProtocolError::Foreign(_))));
    assert!(matches!(parse_frame(&words("frame 000000311 1.000000 01")), Err(ProtocolError::Garbage(_))));
    assert_eq!(parse_send(&words("send 5 1 AA")).unwrap().id, 5);
    let low = Frame { id: 0x05, len: 1, data: [0xAA, 0, 0, 0, 0, 0, 0, 0] };
    assert_eq!(send_element(&low), "< send 005 1 AA >");
    let wire = filmline::can::socketcand::WireFrame::from(&low);
    assert_eq!(frame_element(&wire, std::time::Duration::from_millis(1500)), "< frame 005 1.500000 AA >");
    let ext = filmline::can::socketcand::WireFrame { id: 0x311, extended: true, ..wire };
    assert_eq!(frame_element(&ext, std::time::Duration::ZERO), "< frame 00000311 0.000000 AA >");
    // An error's text never breaks the element it is sent in.
    assert_eq!(error_element("expected '<', got 'G'"), "< error expected ''', got 'G' >");
}
