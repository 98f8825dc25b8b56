//! The line over CAN, as the HMI sees it: a [`Line`] whose events come from the bus (drive
//! status, gauge lanes and scans) and whose commands go out as cyclic `DriveCmd` frames.
//!
//! Nothing from a bad frame is acted on: the codec refuses unknown ids, wrong lengths and bad
//! CRCs, a broken `DriveStatus` counter is counted and the frame dropped, and only what the
//! control task acts on is queued for it (other traffic cannot crowd out a scan or a drive
//! fault). When `DriveStatus` stops for longer than its timeout the drive is reported not
//! ready (the runtime sheds every loop to MAN and raises the drive alarm); a gauge whose
//! heartbeat stops is reported faulted at every tick (a `Fault` scan), so its loops shed at once
//! and the gauge alarm is raised. Nothing resumes by itself when the bus returns.

use super::{GaugeId, Line, LineCommand, LineEvent};
use crate::can::bus::{BusStats, Port};
use crate::can::codec::{CodecError, CounterCheck, Message, Node, decode, encode};
use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tokio::sync::mpsc;
use tokio::time::Instant;

/// The default of `server.can_speed_band_m_per_min` (m/min): a drum drive's lag a scan after a
/// move of the inner loop's largest step, and its speed measurement's noise, stay inside it.
pub const DEFAULT_SPEED_BAND_M_PER_MIN: f64 = 0.1;

/// Timeouts of the CAN line (real time).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CanTimeouts {
    /// `DriveStatus` missing this long: the drive is lost.
    pub drive: Duration,
    /// A gauge heartbeat missing this long: the gauge is lost.
    pub heartbeat: Duration,
}

impl Default for CanTimeouts {
    fn default() -> Self {
        Self { drive: Duration::from_millis(500), heartbeat: Duration::from_millis(1500) }
    }
}

#[derive(Debug, Clone, Copy)]
struct Cmd {
    /// The speed to command: none before the drive has been heard, then the speed it first
    /// reports (so opening the line commands no change) until the controller says otherwise.
    speed: Option<f64>,
    /// The drive is heard (two statuses in sequence, since the start or the last silence):
    /// before that the controller's speed commands are not sent (it knows no better than its
    /// start value).
    heard: bool,
    enable: bool,
    /// When the control task last showed itself alive (`advance`, `Line::keepalive`): the sender
    /// stops commanding a drive whose controller has stopped, so the drive's own watchdog trips.
    alive: Instant,
    /// A reset's "on", due at this instant: the sender applies it on its first tick after it
    /// (no task of its own to track). A newer reset moves it; an explicit Enable clears it.
    reenable_at: Option<Instant>,
    /// When the last accepted `DriveStatus` arrived (the forwarder stamps it as it comes,
    /// whenever the control task next runs).
    last_status: Option<Instant>,
    /// Times the sender found the drive silent past its timeout (it then stops commanding it
    /// and waits to hear it afresh); the control task reports each one as a silence, even if
    /// the drive is back by its next tick.
    losses: u64,
    /// When gauge 1's and gauge 2's last heartbeat arrived (the forwarder stamps them as they
    /// come, as `last_status`: a tick a scan later would see a dead gauge's last heartbeats as
    /// fresh). From the start: a gauge never heard of is lost too.
    gauge_heartbeat: [Instant; 2],
}

/// The sender goes quiet when the control task has not shown itself alive (a tick, or its
/// keep-alive several times a second) for this long.
const CONTROLLER_SILENT: Duration = Duration::from_secs(2);

/// The widest scan a gauge's lanes may describe (the simulator's gauges have 32 … 1024).
pub const MAX_LANES: u16 = 1024;

/// A gauge's scan with the id of its last one, within this, is that scan repeated (a gauge
/// scans every 15 s; its ids wrap after 256 scans).
const SCAN_REPEAT: Duration = Duration::from_secs(5);

/// How long a `DriveCmd` of ours is remembered, to tell it echoed by a gateway from another
/// controller's: long enough for a gateway's echo, short of the 0.8 s (16 frames) after which
/// ours repeat their bytes when the speed holds, so another controller sending the same speed
/// is not hidden by our older frames.
const ECHO_WINDOW: Duration = Duration::from_millis(500);

/// The `DriveCmd` payloads sent in the last [`ECHO_WINDOW`] and not yet echoed (at most 16:
/// one per 50 ms).
#[derive(Debug, Default)]
struct Sent {
    frames: std::collections::VecDeque<(Instant, [u8; 8])>,
}

impl Sent {
    fn record(&mut self, data: [u8; 8]) {
        let now = Instant::now();
        while self.frames.front().is_some_and(|(t, _)| now.duration_since(*t) > ECHO_WINDOW) || self.frames.len() >= 16
        {
            self.frames.pop_front();
        }
        self.frames.push_back((now, data));
    }

    /// A frame of ours echoed: it matches one sent within the window, which then matches no
    /// other (a gateway echoes a frame once; a second copy is another controller's).
    fn ours(&mut self, data: &[u8; 8]) -> bool {
        match self.frames.iter().position(|(t, d)| d == data && t.elapsed() <= ECHO_WINDOW) {
            Some(i) => {
                self.frames.remove(i);
                true
            }
            None => false,
        }
    }
}

/// The CAN-connected line.
#[derive(Debug)]
pub struct CanLine {
    /// What the control task acts on, decoded and checked by the forwarder: gauge lanes and
    /// scans; accepted drive statuses in a queue of their own (`drive_rx`), so a flood of lanes
    /// (a babbling gauge, a gateway replaying) cannot crowd them out and the drive be judged
    /// silent.
    rx: mpsc::Receiver<Message>,
    drive_rx: mpsc::Receiver<Message>,
    stats: Arc<BusStats>,
    cmd: Arc<Mutex<Cmd>>,
    timeouts: CanTimeouts,
    last_drive: Option<Instant>,
    /// When the line was opened: a drive never heard of is silent only a timeout after it.
    started: Instant,
    /// The sender's count of silences reported so far.
    seen_losses: u64,
    drive_lost: bool,
    gauge_lost: [bool; 2],
    last_speed: f64,
    /// The measured speed within this of the command counts as following it (m/min).
    speed_band_m_per_min: f64,
    sender: tokio::task::JoinHandle<()>,
    forwarder: tokio::task::JoinHandle<()>,
    scans: tokio::sync::watch::Receiver<u64>,
}

impl Drop for CanLine {
    fn drop(&mut self) {
        // No commands for a drive whose HMI is gone.
        self.sender.abort();
        self.forwarder.abort();
    }
}

impl CanLine {
    /// A line on `port`. Nothing is commanded before the drive is heard (two `DriveStatus` in
    /// sequence; the controller's commands before are dropped), then the speed it reports until the
    /// controller commands another, so opening the line never steps a running drum;
    /// `initial_speed` is the speed reported while the drive is silent.
    pub fn new(port: Port, timeouts: CanTimeouts, initial_speed: f64) -> Self {
        let started = Instant::now();
        let cmd = Arc::new(Mutex::new(Cmd {
            speed: None,
            heard: false,
            enable: true,
            alive: Instant::now(),
            reenable_at: None,
            last_status: None,
            losses: 0,
            gauge_heartbeat: [started; 2],
        }));
        let drive_timeout = timeouts.drive;
        let (tx, stats) = (port.tx.clone(), port.stats.clone());
        let stats_out = stats.clone();
        let c = cmd.clone();
        let sent = Arc::new(Mutex::new(Sent::default()));
        let sent_by_us = sent.clone();
        // DriveCmd every 50 ms once there is a speed to hold, the HMI heartbeat every 500 ms
        // while the control task is alive (heard drive or not: for a bus monitor, and any node
        // that watches the HMI).
        let sender = tokio::spawn(async move {
            let mut tick = tokio::time::interval(Duration::from_millis(50));
            tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
            let mut counter = 0u8;
            let mut n = 0u64;
            loop {
                tick.tick().await;
                let Cmd { speed, enable, alive, .. } = {
                    let mut c = c.lock().unwrap_or_else(|p| p.into_inner());
                    if c.reenable_at.is_some_and(|t| Instant::now() >= t) {
                        c.enable = true;
                        c.reenable_at = None;
                    }
                    // A drive silent past its timeout gets no more commands (its watchdog acts;
                    // one that comes back, say after a power cycle, is not started by a stale
                    // command): it is heard afresh first, at the speed it then reports. Judged
                    // here, every 50 ms, not at the control task's next tick a scan later.
                    if c.heard && c.last_status.is_some_and(|t| t.elapsed() > drive_timeout) {
                        c.heard = false;
                        c.speed = None;
                        c.losses += 1;
                    }
                    *c
                };
                if alive.elapsed() > CONTROLLER_SILENT {
                    // No control task behind the commands: say nothing, the drive's watchdog acts.
                    continue;
                }
                // Queued without waiting: the loop judges the drive every 50 ms however slow
                // the bus is (a full queue drops the frame, counted).
                let queue = |f| match tx.try_send(f) {
                    Ok(()) => true,
                    Err(tokio::sync::mpsc::error::TrySendError::Full(_)) => {
                        stats.dropped.fetch_add(1, Ordering::Relaxed);
                        true
                    }
                    Err(tokio::sync::mpsc::error::TrySendError::Closed(_)) => false,
                };
                if n.is_multiple_of(10) {
                    match encode(&Message::Heartbeat { node: Node::Hmi, state: 1 }) {
                        Ok(f) => {
                            if !queue(f) {
                                break;
                            }
                        }
                        Err(_) => {
                            stats.bad_frames.fetch_add(1, Ordering::Relaxed);
                        }
                    }
                }
                n += 1;
                let Some(speed) = speed else {
                    // Neither commanded nor heard yet: no speed to hold.
                    continue;
                };
                // Within the signal's range (0 … 16 777.215 m/min), which the configuration
                // keeps the inner loop's output limits inside; never silently skipped.
                let speed = speed.clamp(0.0, crate::can::codec::speed_setpoint_max_m_per_min());
                let frame = encode(&Message::DriveCmd { counter, enable, speed_setpoint_m_per_min: speed });
                counter = (counter + 1) & 0x0F;
                match frame {
                    Ok(f) => {
                        // Remembered before it can come back echoed.
                        sent_by_us.lock().unwrap_or_else(|p| p.into_inner()).record(f.data);
                        if !queue(f) {
                            break;
                        }
                    }
                    Err(_) => {
                        stats.bad_frames.fetch_add(1, Ordering::Relaxed);
                    }
                }
            }
        });
        // Frames pass through a forwarder that decodes them once and queues only what the control
        // task acts on (accepted drive statuses, lanes, scans), so other traffic on the bus
        // (unknown ids, our echoes, heartbeats, bad frames), however much of it, never fills the
        // queue ahead of a scan or a drive fault. It signals every completed gauge-1 scan, which
        // the runtime ticks on.
        let (fwd_tx, rx) = mpsc::channel::<Message>(65_536);
        // As deep as the other (statuses every 50 ms: 55 min of them), drained at each tick.
        let (drive_tx, drive_rx) = mpsc::channel::<Message>(65_536);
        let (scan_tx, scans) = tokio::sync::watch::channel(0u64);
        let mut port_rx = port.rx;
        let st = stats_out.clone();
        let held = cmd.clone();
        let forwarder = tokio::spawn(async move {
            // The drive's counter is checked here, as the frames come: only a status that keeps
            // its continuity shows the drive alive, so a drive resending one frame is silent.
            // At the start and after a gap longer than the timeout (a restarted drive counts
            // from 0) the check starts afresh, and the drive counts as heard from the second of
            // two statuses in sequence: a lone repeated frame never confirms it.
            let mut counter = CounterCheck::new(3);
            let mut last_ok: Option<Instant> = None;
            // Confirmed, or primed (one status in sequence, and when).
            let (mut confirmed, mut primed) = (false, None::<Instant>);
            // Each gauge's last scan: its id and when it came.
            let mut last_scan: [Option<(u8, Instant)>; 2] = [None; 2];
            // Each gauge's lanes of the scan under way: its id and how many came. A scan reads
            // each lane twice (across and back); past that, lanes are a gauge babbling.
            let mut lanes_of: [(Option<u8>, u32); 2] = [(None, 0); 2];
            while let Some(f) = port_rx.recv().await {
                let mut accepted = None;
                // Decoded once, here: nothing from a bad frame is queued.
                let msg = match decode(&f) {
                    Ok(m) => m,
                    Err(CodecError::BadCrc { .. }) => {
                        st.crc_errors.fetch_add(1, Ordering::Relaxed);
                        continue;
                    }
                    Err(_) => {
                        st.bad_frames.fetch_add(1, Ordering::Relaxed);
                        continue;
                    }
                };
                match msg {
                    Message::Heartbeat { .. } => {
                        if let Some(k) = [0x703, 0x704].iter().position(|id| *id == f.id) {
                            held.lock().unwrap_or_else(|p| p.into_inner()).gauge_heartbeat[k] = Instant::now();
                        }
                        continue;
                    }
                    // Ours echoed (a gateway may), or another controller's: two masters on one
                    // drive, which the runtime alarms. (A corrupted echo of ours is a CRC error,
                    // counted above, not a controller.)
                    Message::DriveCmd { .. } => {
                        if !sent.lock().unwrap_or_else(|p| p.into_inner()).ours(&f.data) {
                            st.foreign_drive_cmds.fetch_add(1, Ordering::Relaxed);
                            if let Ok(mut t) = st.foreign_last.lock() {
                                *t = Some(std::time::Instant::now());
                            }
                        }
                        continue;
                    }
                    // A lane of a scan wider than any gauge's, or past its own scan's width: a
                    // bad frame (a profile of 65 535 lanes would be made per frame otherwise).
                    Message::Lane { lane, lanes, .. } if lanes == 0 || lanes > MAX_LANES || lane >= lanes => {
                        st.bad_frames.fetch_add(1, Ordering::Relaxed);
                        continue;
                    }
                    Message::Lane { gauge, scan_id, lanes, .. } => {
                        let (id, n) = &mut lanes_of[gauge as usize];
                        if *id != Some(scan_id) {
                            (*id, *n) = (Some(scan_id), 0);
                        }
                        *n += 1;
                        if *n > 2 * u32::from(lanes) {
                            st.bad_frames.fetch_add(1, Ordering::Relaxed);
                            continue;
                        }
                    }
                    _ => {}
                }
                // A scan frame repeated (received twice, or a gauge resending after a reset): the
                // scan id of that gauge's last scan again, soon after it. Dropped and counted as a
                // counter error, so it neither ticks the control task twice nor arrives as a
                // second scan with the first one's mean (which the runtime would judge frozen).
                if let Message::Scan { gauge, scan_id, .. } = msg {
                    let now = Instant::now();
                    let last = &mut last_scan[gauge as usize];
                    if last.is_some_and(|(id, t)| id == scan_id && now.duration_since(t) < SCAN_REPEAT) {
                        st.counter_errors.fetch_add(1, Ordering::Relaxed);
                        continue;
                    }
                    *last = Some((scan_id, now));
                }
                // A completed gauge-1 scan the control task will find: decoded, and queued.
                let scan = matches!(msg, Message::Scan { gauge: GaugeId::Thick, .. });
                if let Message::DriveStatus { counter: n, actual_speed_m_per_min, .. } = msg {
                    let now = Instant::now();
                    let stale = |t: Option<Instant>| t.is_some_and(|t| now.duration_since(t) > drive_timeout);
                    // Heard afresh after a silence; or primed and never confirmed in time (a
                    // confirmed drive's priming is long past, and says nothing).
                    if (confirmed && stale(last_ok)) || (!confirmed && stale(primed)) {
                        (confirmed, primed) = (false, None);
                        counter = CounterCheck::new(3);
                    }
                    match counter.check(n) {
                        Err(_) => {
                            st.counter_errors.fetch_add(1, Ordering::Relaxed);
                            if !confirmed {
                                primed = None;
                                counter = CounterCheck::new(3);
                            }
                            continue;
                        }
                        Ok(()) if !confirmed && primed.is_none() => {
                            primed = Some(now);
                            continue;
                        }
                        Ok(()) => confirmed = true,
                    }
                    last_ok = Some(now);
                    accepted = Some((now, actual_speed_m_per_min));
                }
                // Queued before the drive counts as heard: the control task never sees it
                // heard without the status that made it so. A status that could not be queued
                // (the control task that long behind) does not show the drive alive either: the
                // sender finds it silent, as the control task would.
                let queue = if matches!(msg, Message::DriveStatus { .. }) { &drive_tx } else { &fwd_tx };
                let queued = queue.try_send(msg).is_ok();
                if !queued {
                    st.dropped.fetch_add(1, Ordering::Relaxed);
                }
                if let Some((now, speed)) = accepted.filter(|_| queued) {
                    let mut c = held.lock().unwrap_or_else(|p| p.into_inner());
                    c.last_status = Some(now);
                    // Heard (again): hold the drum where it is until the controller says.
                    if !c.heard && speed.is_finite() {
                        c.heard = true;
                        c.speed = Some(speed);
                    }
                }
                if scan && queued {
                    scan_tx.send_modify(|n| *n += 1);
                }
            }
        });
        Self {
            rx,
            drive_rx,
            stats: stats_out.clone(),
            cmd,
            timeouts,
            last_drive: None,
            started,
            seen_losses: 0,
            drive_lost: false,
            gauge_lost: [false; 2],
            last_speed: initial_speed,
            speed_band_m_per_min: DEFAULT_SPEED_BAND_M_PER_MIN,
            sender,
            forwarder,
            scans,
        }
    }

    /// With the band within which the drum's measured speed counts as following the command
    /// (`server.can_speed_band_m_per_min`; default [`DEFAULT_SPEED_BAND_M_PER_MIN`]).
    pub fn with_speed_band(mut self, band_m_per_min: f64) -> Self {
        self.speed_band_m_per_min = band_m_per_min;
        self
    }

    /// Bus statistics.
    pub fn stats(&self) -> Arc<BusStats> {
        self.stats.clone()
    }
}

impl Line for CanLine {
    fn advance(&mut self, _dt_s: f64, out: &mut Vec<LineEvent>) {
        let now = Instant::now();
        // One snapshot before the queue is drained: a drive heard now has its status queued.
        let (losses, heard) = {
            let mut c = self.cmd.lock().unwrap_or_else(|p| p.into_inner());
            c.alive = now;
            (c.losses, c.heard)
        };
        // A silence the sender saw since the last tick is reported first, before the statuses
        // of a drive that may be back already: the controller then takes its speed afresh.
        if losses != self.seen_losses {
            self.stats.timeouts.fetch_add(losses - self.seen_losses, Ordering::Relaxed);
            self.seen_losses = losses;
            out.push(LineEvent::Drive {
                actual_m_per_min: self.last_speed,
                applied_setpoint_m_per_min: self.last_speed,
                ready: false,
                fault: None,
                silent: true,
            });
        }
        // The drive's statuses first (in their own order), then the gauges'.
        while let Ok(m) = self.drive_rx.try_recv().or_else(|_| self.rx.try_recv()) {
            match m {
                // Its counter was checked as it came (the forwarder).
                Message::DriveStatus { ready, fault, actual_speed_m_per_min, fault_code, .. } => {
                    self.last_drive = Some(now);
                    self.drive_lost = false;
                    self.last_speed = actual_speed_m_per_min;
                    out.push(LineEvent::Drive {
                        actual_m_per_min: actual_speed_m_per_min,
                        applied_setpoint_m_per_min: actual_speed_m_per_min,
                        ready: ready && !fault,
                        fault: fault.then_some(fault_code),
                        silent: false,
                    });
                }
                Message::Lane { gauge, scan_id, lane, lanes, thickness_um, valid } => {
                    out.push(LineEvent::Lane { gauge, scan_id, lane, lanes, thickness_um, valid })
                }
                Message::Scan { gauge, scan_id, mean_um, valid_lanes, status } => out.push(LineEvent::Scan {
                    gauge,
                    scan_id,
                    mean_um: (valid_lanes > 0).then_some(mean_um),
                    valid_lanes,
                    status,
                }),
                // Heartbeats and DriveCmds are the forwarder's; it queues none.
                Message::Heartbeat { .. } | Message::DriveCmd { .. } => {}
            }
        }
        // Timed from the start, as the gauges: the first status may come a little after the first
        // scan, and that is no fault.
        // Silence as the sender judges it (every 50 ms, from when statuses arrive), from the
        // snapshot (a status drained from before a silence cannot end it); a drive never heard
        // is silent a timeout after the start.
        // A drive heard again while the queue was drained is not silent: its confirming status
        // was queued before it counted as heard, so it is drained now or at the next tick.
        let (heard_now, gauge_heartbeat) = {
            let c = self.cmd.lock().unwrap_or_else(|p| p.into_inner());
            (c.heard, c.gauge_heartbeat)
        };
        let silent = if self.last_drive.is_some() {
            !(heard || heard_now)
        } else {
            now.duration_since(self.started) > self.timeouts.drive
        };
        if silent {
            self.drive_lost = self.last_drive.is_some() || self.drive_lost;
            out.push(LineEvent::Drive {
                actual_m_per_min: self.last_speed,
                applied_setpoint_m_per_min: self.last_speed,
                ready: false,
                fault: None,
                silent: true,
            });
        }
        for (k, g) in [GaugeId::Thick, GaugeId::Thin].into_iter().enumerate() {
            let lost = now.saturating_duration_since(gauge_heartbeat[k]) > self.timeouts.heartbeat;
            if lost && !self.gauge_lost[k] {
                self.stats.timeouts.fetch_add(1, Ordering::Relaxed);
            }
            self.gauge_lost[k] = lost;
            if lost {
                // A silent gauge is a faulted measurement: its loops shed at once, and the
                // gauge alarm is raised.
                out.push(LineEvent::Scan {
                    gauge: g,
                    scan_id: 0,
                    mean_um: None,
                    valid_lanes: 0,
                    status: super::ScanStatus::Fault,
                });
            }
        }
    }

    fn command(&mut self, cmd: LineCommand) {
        let mut c = self.cmd.lock().unwrap_or_else(|p| p.into_inner());
        match cmd {
            // Only once the control task itself has taken a status (`advance`), so its command is
            // worked out from the drive's speed, not its start value (the forwarder may have
            // heard the drive a moment before).
            LineCommand::Speed { m_per_min }
                if m_per_min.is_finite() && c.heard && self.last_drive.is_some() && !self.drive_lost =>
            {
                c.speed = Some(m_per_min)
            }
            LineCommand::Speed { .. } => {}
            LineCommand::Enable { on } => {
                c.enable = on;
                c.reenable_at = None;
            }
        }
    }

    fn kind(&self) -> &'static str {
        "can"
    }

    /// `DriveStatus` carries the drum's measured speed, not the drive's setpoint.
    fn speed_read_back(&self) -> crate::control::cascade::SpeedReadBack {
        crate::control::cascade::SpeedReadBack::Actual { band_m_per_min: self.speed_band_m_per_min }
    }

    fn reset_drive(&mut self) {
        // Off for three DriveCmd periods, then on (the sender applies it): the drive sees the
        // edge. A newer reset restarts the off time; an explicit Enable meanwhile wins.
        let mut c = self.cmd.lock().unwrap_or_else(|p| p.into_inner());
        c.enable = false;
        c.reenable_at = Some(Instant::now() + Duration::from_millis(150));
    }

    fn scan_signal(&self) -> Option<tokio::sync::watch::Receiver<u64>> {
        Some(self.scans.clone())
    }

    fn keepalive(&mut self) {
        self.cmd.lock().unwrap_or_else(|p| p.into_inner()).alive = Instant::now();
    }

    fn bus_stats(&self) -> Option<crate::can::bus::BusCounts> {
        Some(self.stats.counts())
    }
}
