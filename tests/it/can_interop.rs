//! Interop with independent tools: `cantools` decodes filmline's frames with
//! `config/filmline.dbc`, and a `python-can` socketcand client on `can-hub` exchanges
//! `DriveCmd` frames with filmline (CRC and counters agreeing both ways).
//!
//! Needs python3 with `python-can` and `cantools` (`pip install python-can cantools`); skips with
//! a message without them, unless `FILMLINE_INTEROP=require` (as `.ci/run` sets it).

use filmline::can::codec::Node;
use filmline::can::socketcand::{self, Client, HubStats};
use filmline::can::{Message, decode, encode};
use filmline::plant::{GaugeId, ScanStatus};
use serde_json::Value;
use std::sync::Arc;
use std::time::Duration;

fn python_ready() -> bool {
    let ok = std::process::Command::new("python3")
        .args(["-c", "import can, cantools"])
        .output()
        .is_ok_and(|o| o.status.success());
    if !ok {
        assert!(
            std::env::var("FILMLINE_INTEROP").map_or(true, |v| v != "require"),
            "FILMLINE_INTEROP=require but python3 with python-can and cantools is missing"
        );
        eprintln!(
            "SKIPPED: CAN interop — python3 with python-can and cantools not found (pip install python-can cantools)"
        );
    }
    ok
}

const DECODE: &str = r#"
import json, sys, cantools
db = cantools.database.load_file(sys.argv[1])
out = []
for f in json.load(open(sys.argv[2])):
    m = db.get_message_by_frame_id(f["id"])
    out.append({"name": m.name, "signals": {k: float(v) for k, v in m.decode(bytes.fromhex(f["data"]), decode_choices=False).items()}})
print(json.dumps(out))
"#;

#[test]
fn cantools_decodes_filmline_frames_with_the_dbc() {
    if !python_ready() {
        return;
    }
    let msgs = [
        Message::DriveCmd { counter: 9, enable: true, speed_setpoint_m_per_min: 31.234 },
        Message::DriveStatus { counter: 4, ready: true, fault: false, actual_speed_m_per_min: 29.876, fault_code: 0 },
        Message::Lane { gauge: GaugeId::Thick, scan_id: 200, lane: 17, lanes: 32, thickness_um: 1041.3, valid: true },
        Message::Lane { gauge: GaugeId::Thin, scan_id: 3, lane: 0, lanes: 32, thickness_um: 84.97, valid: false },
        Message::Scan {
            gauge: GaugeId::Thin,
            scan_id: 3,
            mean_um: 85.02,
            valid_lanes: 64,
            status: ScanStatus::OffSheet,
        },
        Message::Heartbeat { node: Node::Gauge2, state: 1 },
    ];
    let frames: Vec<Value> = msgs
        .iter()
        .map(|m| {
            let f = encode(m).unwrap();
            let hex: String = f.bytes().iter().map(|b| format!("{b:02x}")).collect();
            serde_json::json!({"id": f.id, "data": hex})
        })
        .collect();
    let dir = crate::api::temp_dir("cantools");
    let (script, input) = (dir.join("decode.py"), dir.join("frames.json"));
    std::fs::write(&script, DECODE).unwrap();
    std::fs::write(&input, serde_json::to_string(&frames).unwrap()).unwrap();
    let dbc = concat!(env!("CARGO_MANIFEST_DIR"), "/config/filmline.dbc");
    let out = std::process::Command::new("python3").arg(&script).arg(dbc).arg(&input).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    let s = |k: usize, name: &str| v[k]["signals"][name].as_f64().unwrap_or(f64::NAN);
    assert_eq!(v[0]["name"], "DriveCmd");
    assert!((s(0, "SpeedSetpoint") - 31.234).abs() < 1e-9);
    assert_eq!((s(0, "DriveCmd_Counter"), s(0, "Enable")), (9.0, 1.0));
    assert_eq!(s(0, "DriveCmd_CRC"), f64::from(encode(&msgs[0]).unwrap().data[0]));
    assert!((s(1, "ActualSpeed") - 29.876).abs() < 1e-9);
    assert_eq!(v[2]["name"], "Gauge1Lane");
    assert!((s(2, "Thickness") - 1041.3).abs() < 1e-9);
    assert_eq!((s(2, "LaneIndex"), s(2, "LaneCount"), s(2, "ScanId")), (17.0, 32.0, 200.0));
    assert!((s(3, "Thickness") - 84.97).abs() < 1e-9);
    assert_eq!(s(3, "Valid"), 0.0);
    assert_eq!(v[4]["name"], "Gauge2Scan");
    assert!((s(4, "MeanThickness") - 85.02).abs() < 1e-9);
    assert_eq!(s(4, "Status"), 2.0);
    assert_eq!(v[5]["name"], "HeartbeatGauge2");
}

const PEER: &str = r#"
import json, sys, time, can, cantools
def crc8(data):
    crc = 0xFF
    for b in data:
        crc ^= b
        for _ in range(8):
            crc = ((crc << 1) ^ 0x2F) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ 0xFF
db = cantools.database.load_file(sys.argv[3])
bus = can.Bus(interface="socketcand", host=sys.argv[1], port=int(sys.argv[2]), channel="can0")
seen = []
deadline = time.time() + 10
while len(seen) < 3 and time.time() < deadline:
    m = bus.recv(timeout=1.0)
    if m is not None and m.arbitration_id == 0x200:
        d = bytes(m.data)
        seen.append({"crc_ok": d[0] == crc8(d[1:8]), "counter": db.decode_message(0x200, d)["DriveCmd_Counter"]})
msg = db.get_message_by_name("DriveCmd")
data = bytearray(msg.encode({"DriveCmd_CRC": 0, "DriveCmd_Counter": 5, "Enable": 1, "SpeedSetpoint": 27.5}))
data[0] = crc8(data[1:8])
bus.send(can.Message(arbitration_id=0x200, data=bytes(data), is_extended_id=False))
time.sleep(0.5)
bus.shutdown()
print(json.dumps(seen))
"#;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn python_can_on_the_hub_exchanges_drive_commands_with_filmline() {
    if !python_ready() {
        return;
    }
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let (_stop, stop_rx) = tokio::sync::watch::channel(false);
    tokio::spawn(socketcand::hub(listener, Arc::new(HubStats::default()), stop_rx));
    let dir = crate::api::temp_dir("pycan");
    let script = dir.join("peer.py");
    std::fs::write(&script, PEER).unwrap();
    let dbc = concat!(env!("CARGO_MANIFEST_DIR"), "/config/filmline.dbc");
    let child = tokio::process::Command::new("python3")
        .arg(&script)
        .arg(addr.ip().to_string())
        .arg(addr.port().to_string())
        .arg(dbc)
        .output();
    let peer = tokio::spawn(child);
    // filmline's side: DriveCmd every 50 ms with a rolling counter, and listen for the peer's.
    let (mut rd, mut wr) = Client::connect(&addr.to_string(), "can0").await.unwrap().split();
    let sender = tokio::spawn(async move {
        for k in 0..80u8 {
            let f =
                encode(&Message::DriveCmd { counter: k % 16, enable: true, speed_setpoint_m_per_min: 30.0 }).unwrap();
            if socketcand::send(&mut wr, &f).await.is_err() {
                break;
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    });
    let got = tokio::time::timeout(Duration::from_secs(20), async {
        loop {
            let Some(f) = socketcand::recv(&mut rd).await.unwrap() else { panic!("hub closed") };
            if f.id == 0x200 {
                return decode(&f);
            }
        }
    })
    .await
    .expect("no DriveCmd from python-can");
    assert_eq!(
        got,
        Ok(Message::DriveCmd { counter: 5, enable: true, speed_setpoint_m_per_min: 27.5 }),
        "CRC computed by the peer accepted"
    );
    let out = peer.await.unwrap().unwrap();
    sender.abort();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let seen: Value = serde_json::from_slice(&out.stdout).unwrap();
    let seen = seen.as_array().unwrap();
    assert_eq!(seen.len(), 3, "{seen:?}");
    let counters: Vec<i64> = seen.iter().map(|s| s["counter"].as_f64().unwrap() as i64).collect();
    assert!(seen.iter().all(|s| s["crc_ok"] == true), "{seen:?}");
    for w in counters.windows(2) {
        assert_eq!((w[0] + 1) % 16, w[1], "consecutive counters: {counters:?}");
    }
}
