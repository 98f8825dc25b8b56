//! A connection to the bus as two channels: frames to send, frames received. [`open`] takes the
//! URL of `--can`: `socketcand://HOST:PORT/BUS` (a socketcand gateway or `filmline can-hub`) or
//! `socketcan:IFACE` (a Linux CAN interface through the kernel's AF_CAN sockets). A port
//! outlives its connection: a restarted gateway or hub is reconnected to with back-off.

use super::codec::Frame;
use super::socketcand::{self, Client};
use serde::Serialize;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;
use tokio::sync::mpsc;
use tokio::task::JoinHandle;

/// Bus statistics (shown in `/api/v1/status` and `/metrics`).
#[derive(Debug, Default)]
pub struct BusStats {
    /// Frames received.
    pub rx_frames: AtomicU64,
    /// Frames sent.
    pub tx_frames: AtomicU64,
    /// Frames not used: an unknown or extended identifier, a wrong length, CAN FD, a socketcand
    /// frame element whose identifier or data do not parse; and frames of ours that could not
    /// be encoded (a value outside its signal's range).
    pub bad_frames: AtomicU64,
    /// Frames with a bad CRC.
    pub crc_errors: AtomicU64,
    /// Frames with a repeated or skipped counter, and gauge scans repeated (their scan id again).
    pub counter_errors: AtomicU64,
    /// Timeouts (drive status or a heartbeat missing).
    pub timeouts: AtomicU64,
    /// Frames dropped: received while the receiver was behind, sent while disconnected, or
    /// refused by a full SocketCAN transmit queue.
    pub dropped: AtomicU64,
    /// The connection failed (then 1 until reconnected).
    pub disconnected: AtomicU64,
    /// Reconnections after a lost connection.
    pub reconnects: AtomicU64,
    /// Why the connection was last lost, or why the last reconnection failed.
    pub last_error: std::sync::Mutex<Option<String>>,
    /// `DriveCmd` frames heard that this HMI did not send: another controller on the bus.
    pub foreign_drive_cmds: AtomicU64,
    /// When the last of those was heard.
    pub foreign_last: std::sync::Mutex<Option<std::time::Instant>>,
}

/// How long one foreign `DriveCmd` keeps [`BusCounts::drive_commanded_elsewhere`] set (a
/// controller commands every 50–100 ms, so one that stops is gone within this).
pub const FOREIGN_HOLD: Duration = Duration::from_secs(2);

/// A snapshot of [`BusStats`].
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct BusCounts {
    /// Frames received.
    pub rx_frames: u64,
    /// Frames sent.
    pub tx_frames: u64,
    /// Not used (unknown or extended id, wrong length, CAN FD) or not encodable.
    pub bad_frames: u64,
    /// Bad CRC.
    pub crc_errors: u64,
    /// Counter errors.
    pub counter_errors: u64,
    /// Timeouts.
    pub timeouts: u64,
    /// Dropped.
    pub dropped: u64,
    /// Connection down.
    pub disconnected: bool,
    /// Reconnections.
    pub reconnects: u64,
    /// Why the connection was last lost, or the last failed reconnection.
    pub last_error: Option<String>,
    /// `DriveCmd` frames heard that this HMI did not send.
    pub foreign_drive_cmds: u64,
    /// One of those within [`FOREIGN_HOLD`]: another controller commands the drive.
    pub drive_commanded_elsewhere: bool,
}

impl BusStats {
    /// Current values.
    pub fn counts(&self) -> BusCounts {
        let g = |a: &AtomicU64| a.load(Ordering::Relaxed);
        BusCounts {
            rx_frames: g(&self.rx_frames),
            tx_frames: g(&self.tx_frames),
            bad_frames: g(&self.bad_frames),
            crc_errors: g(&self.crc_errors),
            counter_errors: g(&self.counter_errors),
            timeouts: g(&self.timeouts),
            dropped: g(&self.dropped),
            disconnected: g(&self.disconnected) != 0,
            reconnects: g(&self.reconnects),
            last_error: self.last_error.lock().ok().and_then(|e| e.clone()),
            foreign_drive_cmds: g(&self.foreign_drive_cmds),
            drive_commanded_elsewhere: self
                .foreign_last
                .lock()
                .ok()
                .and_then(|t| *t)
                .is_some_and(|t| t.elapsed() < FOREIGN_HOLD),
        }
    }

    /// Records why the connection is down.
    pub fn set_last_error(&self, why: String) {
        if let Ok(mut e) = self.last_error.lock() {
            *e = Some(why);
        }
    }
}

/// Identifier of the drive command (`DriveCmd`), the frame no stale copy of may reach the bus.
pub const DRIVE_CMD_ID: u16 = 0x200;

/// Longest a drive command may wait in the port's queue before it is written (five of its
/// 50 ms periods): one older is dropped and counted, never sent late (a gateway that reads
/// slower than commands come, each write within [`WRITE_TIMEOUT`], would otherwise get a
/// backlog of valid commands minutes old).
pub const MAX_COMMAND_AGE: Duration = Duration::from_millis(250);

/// The sending side of a [`Port`]: to a bus's pump, each frame stamped with when it was queued;
/// or straight to a channel of frames (a line wired to a test or an in-process node, no pump).
#[derive(Debug, Clone)]
pub enum FrameTx {
    /// To the connection's pump.
    Stamped(mpsc::Sender<(tokio::time::Instant, Frame)>),
    /// Straight to whoever reads the channel.
    Plain(mpsc::Sender<Frame>),
}

impl From<mpsc::Sender<Frame>> for FrameTx {
    fn from(tx: mpsc::Sender<Frame>) -> Self {
        FrameTx::Plain(tx)
    }
}

impl FrameTx {
    /// Queues `f`, waiting for room.
    pub async fn send(&self, f: Frame) -> Result<(), mpsc::error::SendError<Frame>> {
        match self {
            FrameTx::Stamped(tx) => {
                tx.send((tokio::time::Instant::now(), f)).await.map_err(|e| mpsc::error::SendError(e.0.1))
            }
            FrameTx::Plain(tx) => tx.send(f).await,
        }
    }

    /// Queues `f` if there is room now.
    pub fn try_send(&self, f: Frame) -> Result<(), mpsc::error::TrySendError<Frame>> {
        use mpsc::error::TrySendError::{Closed, Full};
        match self {
            FrameTx::Stamped(tx) => tx.try_send((tokio::time::Instant::now(), f)).map_err(|e| match e {
                Full(x) => Full(x.1),
                Closed(x) => Closed(x.1),
            }),
            FrameTx::Plain(tx) => tx.try_send(f),
        }
    }
}

/// Whether a frame queued at `at` is a drive command too old to send now.
fn stale_command(f: &Frame, at: tokio::time::Instant, now: tokio::time::Instant) -> bool {
    f.id == DRIVE_CMD_ID && now.saturating_duration_since(at) > MAX_COMMAND_AGE
}

/// An open bus.
#[derive(Debug)]
pub struct Port {
    /// Frames to send.
    pub tx: FrameTx,
    /// Frames received.
    pub rx: mpsc::Receiver<Frame>,
    /// Statistics.
    pub stats: Arc<BusStats>,
    /// The connection task.
    pub task: JoinHandle<()>,
}

/// Why a bus could not be opened.
#[derive(Debug, thiserror::Error)]
pub enum BusError {
    /// Not a supported URL.
    #[error("`{0}`: use socketcand://HOST:PORT/BUS or socketcan:IFACE")]
    Url(String),
    /// The CAN interface could not be opened (no AF_CAN in this kernel, no such interface).
    #[error("{url}: {source}")]
    Socketcan {
        /// The URL.
        url: String,
        /// Why.
        source: std::io::Error,
    },
    /// Connecting failed.
    #[error("{url}: {source}")]
    Connect {
        /// The URL.
        url: String,
        /// Why.
        source: socketcand::ProtocolError,
    },
}

/// Parses `socketcand://HOST:PORT/BUS` into `(HOST:PORT, BUS)`.
pub fn parse_url(url: &str) -> Result<(String, String), BusError> {
    let rest = url.strip_prefix("socketcand://").ok_or_else(|| BusError::Url(url.into()))?;
    let (addr, bus) = rest.split_once('/').ok_or_else(|| BusError::Url(url.into()))?;
    if addr.is_empty() || bus.is_empty() || !addr.contains(':') {
        return Err(BusError::Url(url.into()));
    }
    Ok((addr.to_string(), bus.to_string()))
}

/// One interface for every transport: how to (re)connect to the bus. [`Transport::open`] makes
/// a [`Port`] of it that stays usable across connection losses.
pub trait Transport: Send + Sync + 'static {
    /// Connects once.
    fn connect(&self) -> impl std::future::Future<Output = Result<Link, BusError>> + Send;

    /// Connects, then keeps the connection: when it drops, the port reports `disconnected`,
    /// discards (and counts as dropped) what is sent meanwhile, and reconnects with back-off
    /// ([`RECONNECT_MIN`] doubling up to [`RECONNECT_MAX`], going on doubling across links that
    /// die as soon as they are up, afresh after one that lasted). The first connection must succeed,
    /// so a wrong address fails at start-up instead of looking like a lost bus.
    fn open(self) -> impl std::future::Future<Output = Result<Port, BusError>> + Send
    where
        Self: Sized,
    {
        async move {
            let first = self.connect().await?;
            Ok(supervise(self, first))
        }
    }
}

/// First wait before reconnecting.
pub const RECONNECT_MIN: Duration = Duration::from_millis(100);
/// Longest wait between reconnection attempts.
pub const RECONNECT_MAX: Duration = Duration::from_secs(5);

/// One live connection of either transport.
pub enum Link {
    /// A socketcand session in raw mode.
    Socketcand {
        /// Read half.
        rd: socketcand::Reader,
        /// Write half.
        wr: tokio::net::tcp::OwnedWriteHalf,
    },
    /// A kernel CAN socket.
    SocketCan(socketcan::tokio::CanSocket),
}

impl std::fmt::Debug for Link {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Link::Socketcand { .. } => "Link::Socketcand",
            Link::SocketCan(_) => "Link::SocketCan",
        })
    }
}

/// How a connection's pump ended.
enum Ended {
    /// The port was dropped: stop.
    Closed,
    /// The connection failed (why): reconnect.
    Lost(String),
}

/// Longest a frame may take to be written before the connection counts as lost (a gateway
/// that stopped reading).
pub const WRITE_TIMEOUT: Duration = Duration::from_secs(1);

/// Moves frames between the port's channels and one connection until either ends.
async fn pump(
    link: &mut Link,
    to_bus: &mut mpsc::Receiver<(tokio::time::Instant, Frame)>,
    from_bus: &mpsc::Sender<Frame>,
    st: &BusStats,
) -> Ended {
    let deliver = |f: Frame| {
        st.rx_frames.fetch_add(1, Ordering::Relaxed);
        if from_bus.try_send(f).is_err() {
            st.dropped.fetch_add(1, Ordering::Relaxed);
        }
    };
    // A frame that could not be written is counted as dropped.
    let lost = |why: String| {
        st.dropped.fetch_add(1, Ordering::Relaxed);
        Ended::Lost(why)
    };
    match link {
        Link::Socketcand { rd, wr } => loop {
            tokio::select! {
                f = to_bus.recv() => match f {
                    Some((at, f)) if stale_command(&f, at, tokio::time::Instant::now()) => {
                        st.dropped.fetch_add(1, Ordering::Relaxed);
                    }
                    Some((_, f)) => match tokio::time::timeout(WRITE_TIMEOUT, socketcand::send(wr, &f)).await {
                        Ok(Ok(())) => { st.tx_frames.fetch_add(1, Ordering::Relaxed); }
                        Ok(Err(e)) => return lost(format!("send failed: {e}")),
                        Err(_) => return lost(format!("send blocked for {} ms", WRITE_TIMEOUT.as_millis())),
                    },
                    None => return Ended::Closed,
                },
                got = socketcand::recv(rd) => match got {
                    Ok(Some(f)) => deliver(f),
                    // A frame of another bus user (extended id), or one whose element does not
                    // parse (the stream still in step): counted, not acted on.
                    Err(socketcand::ProtocolError::Foreign(_) | socketcand::ProtocolError::BadFrame(_)) => {
                        st.rx_frames.fetch_add(1, Ordering::Relaxed);
                        st.bad_frames.fetch_add(1, Ordering::Relaxed);
                    }
                    Ok(None) => return Ended::Lost("the server closed the connection".into()),
                    Err(e) => return Ended::Lost(e.to_string()),
                },
            }
        },
        Link::SocketCan(sock) => {
            use socketcan::{CanFrame, EmbeddedFrame, Id, StandardId};
            loop {
                tokio::select! {
                    f = to_bus.recv() => match f {
                        Some((at, f)) if stale_command(&f, at, tokio::time::Instant::now()) => {
                            st.dropped.fetch_add(1, Ordering::Relaxed);
                        }
                        Some((_, f)) => {
                            let Some(frame) = StandardId::new(f.id).and_then(|id| CanFrame::new(id, f.bytes())) else {
                                st.bad_frames.fetch_add(1, Ordering::Relaxed);
                                continue;
                            };
                            match tokio::time::timeout(WRITE_TIMEOUT, sock.write_frame(frame)).await {
                                Ok(Ok(())) => { st.tx_frames.fetch_add(1, Ordering::Relaxed); }
                                // The interface's queue full (a busy bus, or no node to ack):
                                // this frame is lost, counted; the socket and what it has
                                // received are kept.
                                Ok(Err(e)) if queue_full(&e) => { st.dropped.fetch_add(1, Ordering::Relaxed); }
                                Ok(Err(e)) => return lost(format!("send failed: {e}")),
                                Err(_) => return lost(format!("send blocked for {} ms", WRITE_TIMEOUT.as_millis())),
                            }
                        }
                        None => return Ended::Closed,
                    },
                    got = sock.read_frame() => match got {
                        Ok(frame) => {
                            let (Id::Standard(id), data) = (frame.id(), frame.data()) else {
                                st.rx_frames.fetch_add(1, Ordering::Relaxed);
                                st.bad_frames.fetch_add(1, Ordering::Relaxed);
                                continue;
                            };
                            let mut d = [0u8; 8];
                            let n = data.len().min(8);
                            d[..n].copy_from_slice(&data[..n]);
                            deliver(Frame { id: id.as_raw(), len: n as u8, data: d });
                        }
                        Err(e) => return Ended::Lost(format!("receive failed: {e}")),
                    },
                }
            }
        }
    }
}

/// A SocketCAN write refused because the interface's transmit queue is full (`ENOBUFS`):
/// transient, unlike an interface gone down.
fn queue_full(e: &std::io::Error) -> bool {
    /// `ENOBUFS` on Linux, where SocketCAN exists.
    const ENOBUFS: i32 = 105;
    cfg!(target_os = "linux") && e.raw_os_error() == Some(ENOBUFS)
}

/// Runs `fut` while discarding (and counting as dropped) every frame handed to the port: with
/// no connection, nothing is queued to arrive late (a stale drive command must never be sent
/// after a reconnection). `None` when the port was dropped meanwhile.
async fn discarding<F: std::future::Future>(
    fut: F,
    to_bus: &mut mpsc::Receiver<(tokio::time::Instant, Frame)>,
    st: &BusStats,
) -> Option<F::Output> {
    tokio::pin!(fut);
    loop {
        tokio::select! {
            out = &mut fut => return Some(out),
            f = to_bus.recv() => match f {
                Some(_) => { st.dropped.fetch_add(1, Ordering::Relaxed); }
                None => return None,
            },
        }
    }
}

/// The port's task: pump the connection, and reconnect when it drops.
fn supervise<T: Transport>(transport: T, first: Link) -> Port {
    let (tx, mut to_bus) = mpsc::channel::<(tokio::time::Instant, Frame)>(4096);
    let (from_bus, rx) = mpsc::channel::<Frame>(65_536);
    let stats = Arc::new(BusStats::default());
    let st = stats.clone();
    let task = tokio::spawn(async move {
        let mut link = first;
        // The back-off goes on growing across a link that dies as soon as it is up (a gateway
        // that accepts, then closes or answers an error): it starts afresh only after a link
        // that lasted.
        let (mut up_since, mut last_wait) = (tokio::time::Instant::now(), Duration::ZERO);
        loop {
            let why = match pump(&mut link, &mut to_bus, &from_bus, &st).await {
                Ended::Closed => break,
                Ended::Lost(why) => why,
            };
            drop(link);
            st.set_last_error(why); // first, so whoever sees `disconnected` also sees why
            st.disconnected.store(1, Ordering::Relaxed);
            let lasted = up_since.elapsed() >= 2 * RECONNECT_MAX;
            let mut wait =
                if lasted || last_wait.is_zero() { RECONNECT_MIN } else { (last_wait * 2).min(RECONNECT_MAX) };
            link = loop {
                if discarding(tokio::time::sleep(wait), &mut to_bus, &st).await.is_none() {
                    return;
                }
                match discarding(transport.connect(), &mut to_bus, &st).await {
                    None => return,
                    Some(Ok(l)) => break l,
                    Some(Err(e)) => {
                        st.set_last_error(format!("reconnecting: {e}"));
                        wait = (wait * 2).min(RECONNECT_MAX);
                    }
                }
            };
            st.disconnected.store(0, Ordering::Relaxed);
            st.reconnects.fetch_add(1, Ordering::Relaxed);
            (up_since, last_wait) = (tokio::time::Instant::now(), wait);
        }
        st.disconnected.store(1, Ordering::Relaxed);
    });
    Port { tx: FrameTx::Stamped(tx), rx, stats, task }
}

/// A socketcand server (a gateway or `filmline can-hub`): `socketcand://HOST:PORT/BUS`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Socketcand {
    /// `HOST:PORT`.
    pub addr: String,
    /// Bus name to open.
    pub bus: String,
}

/// A kernel CAN interface through AF_CAN sockets: `socketcan:IFACE`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SocketCan {
    /// Interface name (`can0`, `vcan0`).
    pub iface: String,
}

impl Transport for Socketcand {
    async fn connect(&self) -> Result<Link, BusError> {
        let url = format!("socketcand://{}/{}", self.addr, self.bus);
        let client =
            Client::connect(&self.addr, &self.bus).await.map_err(|source| BusError::Connect { url, source })?;
        let (rd, wr) = client.split();
        Ok(Link::Socketcand { rd, wr })
    }
}

impl Transport for SocketCan {
    async fn connect(&self) -> Result<Link, BusError> {
        let sock = socketcan::tokio::CanSocket::open(&self.iface)
            .map_err(|source| BusError::Socketcan { url: format!("socketcan:{}", self.iface), source })?;
        Ok(Link::SocketCan(sock))
    }
}

/// Opens the bus at `url` with the transport it names.
pub async fn open(url: &str) -> Result<Port, BusError> {
    if let Some(iface) = url.strip_prefix("socketcan:") {
        if iface.is_empty() {
            return Err(BusError::Url(url.into()));
        }
        return SocketCan { iface: iface.into() }.open().await;
    }
    let (addr, bus) = parse_url(url)?;
    Socketcand { addr, bus }.open().await
}

#[cfg(test)]
mod tests {
    /// A drive command that waited past MAX_COMMAND_AGE in the queue is not sent; other frames
    /// (lanes, heartbeats: nothing moves on them) go however late.
    #[test]
    fn only_a_drive_command_too_old_is_held_back() {
        use super::{DRIVE_CMD_ID, Frame, MAX_COMMAND_AGE, stale_command};
        let at = tokio::time::Instant::now();
        let cmd = Frame { id: DRIVE_CMD_ID, len: 8, data: [0; 8] };
        let lane = Frame { id: 0x310, len: 8, data: [0; 8] };
        assert!(!stale_command(&cmd, at, at + MAX_COMMAND_AGE));
        assert!(stale_command(&cmd, at, at + MAX_COMMAND_AGE + super::Duration::from_millis(1)));
        assert!(!stale_command(&lane, at, at + 10 * MAX_COMMAND_AGE));
    }

    /// Only a full transmit queue is passed over; an interface gone down (`ENETDOWN`) or any
    /// other error still drops the link and reconnects.
    #[test]
    fn only_a_full_transmit_queue_is_transient() {
        assert!(super::queue_full(&std::io::Error::from_raw_os_error(105)));
        for errno in [100, 6, 19] {
            assert!(!super::queue_full(&std::io::Error::from_raw_os_error(errno)), "{errno}");
        }
        assert!(!super::queue_full(&std::io::Error::other("closed")));
    }
}
