//! `filmline line-sim`: the simulator as the drive and two gauge nodes on a CAN bus.
//!
//! The drive obeys valid `DriveCmd` frames (CRC and counter checked) and reports `DriveStatus`
//! every 50 ms (not ready until the first valid `DriveCmd` with Enable); its watchdog trips
//! when no valid `DriveCmd` came for 500 ms (configurable): it holds its speed,
//! raises `Fault` with [`FAULT_WATCHDOG`], and recovers only on a new `Enable` edge (off → on).
//! The gauges send every lane reading and every scan; all three nodes send heartbeats.
//!
//! A process may play any of the three nodes ([`Nodes`]), so the drive and the gauges can run
//! (and fail) as separate processes, as on a real line. A process without the drive follows the
//! drum speed it hears in `DriveStatus` ([`SimLine::follow_speed`], counter checked); its own
//! simulator carries the sheet physics and disturbances, the drive process's only the drive.
//! Before the first `DriveStatus` it casts at the configured initial speed; when the drive goes
//! silent it keeps the last speed heard (the HMI sees the drive lost and sheds anyway).

use super::disturbance::DriveFault;
use super::sim::SimLine;
use super::{GaugeId, LineCommand, LineEvent};
use crate::can::bus::Port;
use crate::can::codec::{CounterCheck, Message, Node, decode, encode};
use std::time::Duration;
use tokio::sync::watch;
use tokio::time::Instant;

/// Fault code of the drive watchdog.
pub const FAULT_WATCHDOG: u8 = 2;

/// The nodes a `line-sim` process plays.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Nodes {
    /// The cast-drum drive.
    pub drive: bool,
    /// Gauge 1 (thick sheet).
    pub gauge1: bool,
    /// Gauge 2 (thin film).
    pub gauge2: bool,
}

impl Nodes {
    /// The whole line.
    pub const ALL: Nodes = Nodes { drive: true, gauge1: true, gauge2: true };

    /// From a comma-separated list of `drive`, `gauge1`, `gauge2` (at least one).
    pub fn parse(list: &str) -> Result<Nodes, String> {
        let mut n = Nodes { drive: false, gauge1: false, gauge2: false };
        for name in list.split(',').map(str::trim).filter(|s| !s.is_empty()) {
            match name {
                "drive" => n.drive = true,
                "gauge1" => n.gauge1 = true,
                "gauge2" => n.gauge2 = true,
                other => return Err(format!("unknown node `{other}` (drive, gauge1, gauge2)")),
            }
        }
        if !(n.drive || n.gauge1 || n.gauge2) {
            return Err("name at least one node (drive, gauge1, gauge2)".into());
        }
        Ok(n)
    }

    fn plays_gauge(&self, g: GaugeId) -> bool {
        match g {
            GaugeId::Thick => self.gauge1,
            GaugeId::Thin => self.gauge2,
        }
    }
}

/// Runs the whole simulated line on `port` at `speedup` until `stop` turns true; the drive
/// watchdog trips after `watchdog` without a valid `DriveCmd` (500 ms on the bus of the message
/// set).
pub async fn run(sim: SimLine, port: Port, speedup: f64, watchdog: Duration, stop: watch::Receiver<bool>) {
    run_nodes(sim, port, Nodes::ALL, speedup, watchdog, stop).await;
}

/// Runs the `nodes` of the simulated line on `port`, as [`run`].
pub async fn run_nodes(
    mut sim: SimLine,
    mut port: Port,
    nodes: Nodes,
    speedup: f64,
    watchdog: Duration,
    mut stop: watch::Receiver<bool>,
) {
    let step = sim.config().step_s();
    let batch = Duration::from_millis(10);
    let mut tick = tokio::time::interval(batch);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let mut owed = 0.0_f64; // simulator steps due
    let mut events = Vec::with_capacity(256);
    let mut counter = CounterCheck::new(3);
    let mut status_check = CounterCheck::new(3);
    let mut last_cmd: Option<Instant> = None;
    let mut enable_prev = true;
    // The last accepted command's Enable: a disabled drive holds its speed and is not ready.
    let mut enabled = false;
    // Until the first valid DriveCmd the drive is not ready and holds its speed.
    let mut tripped = false;
    let mut waiting = true;
    let mut status_counter = 0u8;
    let mut next_status = Instant::now();
    let mut next_hb = Instant::now();
    loop {
        tokio::select! {
            _ = stop.changed() => break,
            _ = tick.tick() => {}
        }
        let now = Instant::now();
        // Commands.
        while let Ok(f) = port.rx.try_recv() {
            // Only DriveCmd concerns the drive; a broken one is counted and ignored. Without the
            // drive, only its DriveStatus matters: the drum speed the sheet is cast at.
            let (c, enable, speed_setpoint_m_per_min) = match decode(&f) {
                Ok(Message::DriveCmd { counter: c, enable, speed_setpoint_m_per_min }) if nodes.drive => {
                    (c, enable, speed_setpoint_m_per_min)
                }
                Ok(Message::DriveStatus { counter: c, actual_speed_m_per_min, .. }) if !nodes.drive => {
                    // Checked as the HMI checks it: a repeated or skipped counter is counted, not used.
                    if status_check.check(c).is_err() {
                        port.stats.counter_errors.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    } else {
                        sim.follow_speed(actual_speed_m_per_min);
                    }
                    continue;
                }
                Ok(_) => continue,
                Err(crate::can::CodecError::BadCrc { .. }) => {
                    port.stats.crc_errors.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    continue;
                }
                Err(_) => {
                    port.stats.bad_frames.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    continue;
                }
            };
            // After a silence the watchdog acts on, the commands are a new sender's (an HMI
            // restarted): its counter starts afresh, as the HMI's check of the drive does.
            if last_cmd.is_some_and(|t| now.duration_since(t) > watchdog) {
                counter = CounterCheck::new(3);
            }
            if counter.check(c).is_err() {
                port.stats.counter_errors.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                continue;
            }
            last_cmd = Some(now);
            enabled = enable;
            if waiting && enable {
                waiting = false;
            }
            if tripped && enable && !enable_prev {
                tripped = false;
                let mut d = sim.disturbances().clone();
                d.drive = DriveFault::None;
                let _ = sim.set_disturbances(d);
            }
            enable_prev = enable;
            if !tripped && !waiting {
                sim.command(LineCommand::Enable { on: enable });
                sim.command(LineCommand::Speed { m_per_min: speed_setpoint_m_per_min });
            }
        }
        // Watchdog.
        if nodes.drive && !tripped && last_cmd.is_some_and(|t| now.duration_since(t) > watchdog) {
            tripped = true;
            enable_prev = true; // a new edge is needed: off first
            let mut d = sim.disturbances().clone();
            d.drive = DriveFault::Trip;
            let _ = sim.set_disturbances(d);
        }
        // The line, at speed-up.
        owed += batch.as_secs_f64() * speedup / step;
        let n = owed.floor();
        owed -= n;
        for _ in 0..n as u64 {
            sim.advance(&mut events);
        }
        for e in events.drain(..) {
            let m = match e {
                LineEvent::Lane { gauge, .. } | LineEvent::Scan { gauge, .. } if !nodes.plays_gauge(gauge) => continue,
                LineEvent::Lane { gauge, scan_id, lane, lanes, thickness_um, valid } => {
                    Message::Lane { gauge, scan_id, lane, lanes, thickness_um: thickness_um.max(0.0), valid }
                }
                LineEvent::Scan { gauge, scan_id, mean_um, valid_lanes, status } => {
                    Message::Scan { gauge, scan_id, mean_um: mean_um.unwrap_or(0.0).max(0.0), valid_lanes, status }
                }
                LineEvent::Drive { .. } => continue,
            };
            // A value outside its signal's range cannot be sent: counted, as a bad frame.
            let Some(f) = encoded(&m, &port) else { continue };
            if port.tx.send(f).await.is_err() {
                return;
            }
        }
        if nodes.drive && now >= next_status {
            // On a fixed 50 ms schedule (not "50 ms after the last tick").
            next_status += Duration::from_millis(50);
            if next_status < now {
                next_status = now + Duration::from_millis(50);
            }
            let fault = tripped;
            let m = Message::DriveStatus {
                counter: status_counter,
                ready: !fault && !waiting && enabled,
                fault,
                actual_speed_m_per_min: sim.speed(),
                fault_code: if fault { FAULT_WATCHDOG } else { 0 },
            };
            status_counter = (status_counter + 1) & 0x0F;
            if let Some(f) = encoded(&m, &port) {
                let _ = port.tx.send(f).await;
            }
        }
        if now >= next_hb {
            next_hb += Duration::from_millis(500);
            if next_hb < now {
                next_hb = now + Duration::from_millis(500);
            }
            let played = [(Node::Drive, nodes.drive), (Node::Gauge1, nodes.gauge1), (Node::Gauge2, nodes.gauge2)];
            for node in played.into_iter().filter_map(|(n, on)| on.then_some(n)) {
                if let Some(f) = encoded(&Message::Heartbeat { node, state: 1 }, &port) {
                    let _ = port.tx.send(f).await;
                }
            }
        }
    }
}

/// The frame of `m`, or none, counted in the port's bad frames (a value outside its signal's
/// range, say a thin-film lane past 655.35 µm).
fn encoded(m: &Message, port: &Port) -> Option<crate::can::Frame> {
    let f = encode(m).ok();
    if f.is_none() {
        port.stats.bad_frames.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    }
    f
}
