//! A connection to the bus as two channels: frames to send, frames received. [`open`] takes the
//! URL of `--can`: `socketcand://HOST:PORT/BUS` (a socketcand gateway or `filmline can-hub`) or
//! `socketcan:IFACE` (a Linux CAN interface through the kernel's AF_CAN sockets).

use super::codec::Frame;
use super::socketcand::{self, Client};
use serde::Serialize;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use tokio::sync::mpsc;
use tokio::task::JoinHandle;

/// Bus statistics (shown in `/api/v1/status` and `/metrics`).
#[derive(Debug, Default)]
pub struct BusStats {
    /// Frames received.
    pub rx_frames: AtomicU64,
    /// Frames sent.
    pub tx_frames: AtomicU64,
    /// Frames with an unknown identifier or a wrong length.
    pub bad_frames: AtomicU64,
    /// Frames with a bad CRC.
    pub crc_errors: AtomicU64,
    /// Frames with a repeated or skipped counter.
    pub counter_errors: AtomicU64,
    /// Timeouts (drive status or a heartbeat missing).
    pub timeouts: AtomicU64,
    /// Frames dropped because the receiver was behind.
    pub dropped: AtomicU64,
    /// The connection failed (then 1 until reconnected).
    pub disconnected: AtomicU64,
}

/// A snapshot of [`BusStats`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct BusCounts {
    /// Frames received.
    pub rx_frames: u64,
    /// Frames sent.
    pub tx_frames: u64,
    /// Unknown id or wrong length.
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
        }
    }
}

/// An open bus.
#[derive(Debug)]
pub struct Port {
    /// Frames to send.
    pub tx: mpsc::Sender<Frame>,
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

/// Opens a kernel CAN interface (SocketCAN, Linux).
fn open_socketcan(url: &str, iface: &str) -> Result<Port, BusError> {
    use socketcan::{CanFrame, EmbeddedFrame, Id, StandardId};
    let sock =
        socketcan::tokio::CanSocket::open(iface).map_err(|source| BusError::Socketcan { url: url.into(), source })?;
    let (tx, mut to_bus) = mpsc::channel::<Frame>(4096);
    let (from_bus, rx) = mpsc::channel::<Frame>(65_536);
    let stats = Arc::new(BusStats::default());
    let st = stats.clone();
    let task = tokio::spawn(async move {
        loop {
            tokio::select! {
                f = to_bus.recv() => match f {
                    Some(f) => {
                        let Some(frame) = StandardId::new(f.id).and_then(|id| CanFrame::new(id, f.bytes())) else {
                            st.bad_frames.fetch_add(1, Ordering::Relaxed);
                            continue;
                        };
                        if sock.write_frame(frame).await.is_err() { break; }
                        st.tx_frames.fetch_add(1, Ordering::Relaxed);
                    }
                    None => break,
                },
                got = sock.read_frame() => match got {
                    Ok(frame) => {
                        st.rx_frames.fetch_add(1, Ordering::Relaxed);
                        let (Id::Standard(id), data) = (frame.id(), frame.data()) else {
                            st.bad_frames.fetch_add(1, Ordering::Relaxed);
                            continue;
                        };
                        let mut d = [0u8; 8];
                        let n = data.len().min(8);
                        d[..n].copy_from_slice(&data[..n]);
                        if from_bus.try_send(Frame { id: id.as_raw(), len: n as u8, data: d }).is_err() {
                            st.dropped.fetch_add(1, Ordering::Relaxed);
                        }
                    }
                    Err(_) => break,
                },
            }
        }
        st.disconnected.store(1, Ordering::Relaxed);
    });
    Ok(Port { tx, rx, stats, task })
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

/// One interface for every transport: open a connection to the bus as a [`Port`].
pub trait Transport: Send + Sync {
    /// Opens the connection.
    fn open(&self) -> impl std::future::Future<Output = Result<Port, BusError>> + Send;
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
    async fn open(&self) -> Result<Port, BusError> {
        open_socketcand(&self.addr, &self.bus).await
    }
}

impl Transport for SocketCan {
    async fn open(&self) -> Result<Port, BusError> {
        open_socketcan(&format!("socketcan:{}", self.iface), &self.iface)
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

async fn open_socketcand(addr: &str, bus: &str) -> Result<Port, BusError> {
    let url = format!("socketcand://{addr}/{bus}");
    let client = Client::connect(addr, bus).await.map_err(|source| BusError::Connect { url, source })?;
    let (mut rd, mut wr) = client.split();
    let (tx, mut to_bus) = mpsc::channel::<Frame>(4096);
    let (from_bus, rx) = mpsc::channel::<Frame>(65_536);
    let stats = Arc::new(BusStats::default());
    let st = stats.clone();
    let task = tokio::spawn(async move {
        loop {
            tokio::select! {
                f = to_bus.recv() => match f {
                    Some(f) => {
                        if socketcand::send(&mut wr, &f).await.is_err() { break; }
                        st.tx_frames.fetch_add(1, Ordering::Relaxed);
                    }
                    None => break,
                },
                got = socketcand::recv(&mut rd) => match got {
                    Ok(Some(f)) => {
                        st.rx_frames.fetch_add(1, Ordering::Relaxed);
                        if from_bus.try_send(f).is_err() {
                            st.dropped.fetch_add(1, Ordering::Relaxed);
                        }
                    }
                    // A frame of another bus user (extended id): counted, not acted on.
                    Err(socketcand::ProtocolError::Foreign(_)) => {
                        st.rx_frames.fetch_add(1, Ordering::Relaxed);
                        st.bad_frames.fetch_add(1, Ordering::Relaxed);
                    }
                    _ => break,
                },
            }
        }
        st.disconnected.store(1, Ordering::Relaxed);
    });
    Ok(Port { tx, rx, stats, task })
}
