//! The socketcand ASCII protocol (linux-can/socketcand, raw mode): `< hi >`, `< open can0 >`,
//! `< rawmode >`, `< ok >`, `< send ID LEN B0 B1 … >` (client → server) and
//! `< frame ID SECS.USECS HEXDATA >` (server → client); IDs and bytes in hex.
//!
//! [`Client`] is filmline as a client of a socketcand gateway; [`hub`] is a virtual bus that
//! speaks the server side to any number of clients and delivers every frame to all the others.
//! A connection that sends anything that is not a well-formed element is closed with an error;
//! the hub goes on.

use super::codec::Frame;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::tcp::{OwnedReadHalf, OwnedWriteHalf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{broadcast, watch};

/// Longest element accepted (bytes, `<` to `>`): a frame element is under 60.
const MAX_ELEMENT: usize = 256;

/// A protocol or connection failure.
#[derive(Debug, thiserror::Error)]
pub enum ProtocolError {
    /// Socket error.
    #[error("connection: {0}")]
    Io(#[from] std::io::Error),
    /// The peer sent something that is not a socketcand element.
    #[error("protocol: {0}")]
    Garbage(String),
    /// The peer refused (`< error … >`) or closed.
    #[error("peer: {0}")]
    Peer(String),
    /// A well-formed frame this bus does not use (an extended 29-bit identifier, a CAN FD
    /// frame): counted by the caller, the connection goes on.
    #[error("foreign frame: {0}")]
    Foreign(String),
    /// A `frame` element, complete (`< … >`, so the stream is still in step), whose identifier
    /// or data do not parse: counted by the caller as a bad frame, the connection goes on.
    #[error("bad frame element: {0}")]
    BadFrame(String),
}

/// Reads `< … >` elements from a byte stream.
#[derive(Debug)]
pub struct Reader {
    rd: OwnedReadHalf,
    buf: Vec<u8>,
    pos: usize,
}

impl Reader {
    /// Wraps the read half.
    pub fn new(rd: OwnedReadHalf) -> Self {
        Self { rd, buf: Vec::with_capacity(4096), pos: 0 }
    }

    /// The next element's words (`["frame", "200", "1.000000", "11AA"]`); `None` at a clean end.
    pub async fn next(&mut self) -> Result<Option<Vec<String>>, ProtocolError> {
        loop {
            // Skip whitespace between elements.
            while self.pos < self.buf.len() && self.buf[self.pos].is_ascii_whitespace() {
                self.pos += 1;
            }
            if self.pos == self.buf.len() {
                // Everything consumed (whitespace included): start the buffer afresh.
                self.buf.clear();
                self.pos = 0;
            } else if self.pos > 0 {
                self.buf.drain(..self.pos);
                self.pos = 0;
            }
            if self.pos < self.buf.len() {
                if self.buf[self.pos] != b'<' {
                    return Err(ProtocolError::Garbage(format!("expected '<', got {:?}", self.buf[self.pos] as char)));
                }
                if let Some(end) = self.buf[self.pos..].iter().position(|&b| b == b'>') {
                    // However it came (in one read or many).
                    if end + 1 > MAX_ELEMENT {
                        return Err(ProtocolError::Garbage("element too long".into()));
                    }
                    let inner = &self.buf[self.pos + 1..self.pos + end];
                    if !inner.is_ascii() {
                        return Err(ProtocolError::Garbage("not ASCII".into()));
                    }
                    let text = std::str::from_utf8(inner).map_err(|_| ProtocolError::Garbage("not ASCII".into()))?;
                    if text.contains('<') {
                        return Err(ProtocolError::Garbage("'<' inside an element".into()));
                    }
                    let words: Vec<String> = text.split_whitespace().map(str::to_string).collect();
                    self.pos += end + 1;
                    return Ok(Some(words));
                }
                if self.buf.len() - self.pos > MAX_ELEMENT {
                    return Err(ProtocolError::Garbage("element too long".into()));
                }
            }
            let mut chunk = [0u8; 4096];
            let n = self.rd.read(&mut chunk).await?;
            if n == 0 {
                return if self.pos >= self.buf.len() {
                    Ok(None)
                } else {
                    Err(ProtocolError::Garbage("truncated element".into()))
                };
            }
            self.buf.extend_from_slice(&chunk[..n]);
        }
    }

    async fn expect(&mut self, word: &str) -> Result<Vec<String>, ProtocolError> {
        match self.next().await? {
            Some(w) if w.first().map(String::as_str) == Some(word) => Ok(w),
            Some(w) => Err(ProtocolError::Peer(format!("expected < {word} >, got < {} >", w.join(" ")))),
            None => Err(ProtocolError::Peer(format!("closed while waiting for < {word} >"))),
        }
    }
}

/// A frame as socketcand carries it: a standard (11-bit) or extended (29-bit) identifier.
/// Only the hub handles extended frames (it relays them); filmline's own messages are standard.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct WireFrame {
    /// Identifier.
    pub id: u32,
    /// Whether the identifier is extended.
    pub extended: bool,
    /// Data length, 0 … 8.
    pub len: u8,
    /// Data; bytes past `len` are zero.
    pub data: [u8; 8],
}

impl WireFrame {
    /// The data bytes in use.
    pub fn bytes(&self) -> &[u8] {
        &self.data[..usize::from(self.len.min(8))]
    }

    /// The identifier as socketcand writes it: three hex digits for a standard one, eight for
    /// an extended one (the length is what tells them apart, as socketcand and python-can read
    /// it: extended `00000311` is not standard `311`).
    fn id_text(&self) -> String {
        if self.extended { format!("{:08X}", self.id) } else { format!("{:03X}", self.id) }
    }

    /// The frame for this bus; an extended one is another bus user's.
    pub fn standard(self) -> Result<Frame, ProtocolError> {
        if self.extended {
            return Err(ProtocolError::Foreign(format!("extended identifier {:08X}", self.id)));
        }
        // Standard identifiers are at most 0x7FF (`parse_id`).
        Ok(Frame { id: self.id as u16, len: self.len, data: self.data })
    }
}

impl From<&Frame> for WireFrame {
    fn from(f: &Frame) -> Self {
        Self { id: u32::from(f.id), extended: false, len: f.len, data: f.data }
    }
}

/// `< error TEXT >`, with any `<` or `>` of the text (a quoted byte of the peer's, say)
/// replaced, so the element stays one element.
pub fn error_element(text: &str) -> String {
    format!("< error {} >", text.replace(['<', '>'], "'"))
}

/// `< send ID LEN B0 … >` of a frame.
pub fn send_element(f: &Frame) -> String {
    let mut s = format!("< send {} {}", WireFrame::from(f).id_text(), f.len);
    for b in f.bytes() {
        s.push_str(&format!(" {b:02X}"));
    }
    s.push_str(" >");
    s
}

/// `< frame ID SECS.USECS HEX >` of a frame.
pub fn frame_element(f: &WireFrame, t: std::time::Duration) -> String {
    let hex: String = f.bytes().iter().map(|b| format!("{b:02X}")).collect();
    format!("< frame {} {}.{:06} {hex} >", f.id_text(), t.as_secs(), t.subsec_micros())
}

/// An identifier and whether it is extended: eight hex digits are (socketcand's own rule), as
/// is a value past 0x7FF written shorter.
fn parse_id(s: &str) -> Result<(u32, bool), ProtocolError> {
    let id = u32::from_str_radix(s, 16).map_err(|_| ProtocolError::Garbage(format!("bad id {s:?}")))?;
    if id > 0x1FFF_FFFF || s.len() > 8 {
        return Err(ProtocolError::Garbage(format!("bad id {s:?}")));
    }
    Ok((id, s.len() == 8 || id > 0x7FF))
}

/// Parses the words of a `send` element (a standard frame; an extended one is
/// [`ProtocolError::Foreign`]).
pub fn parse_send(w: &[String]) -> Result<Frame, ProtocolError> {
    parse_send_wire(w)?.standard()
}

/// Parses the words of a `send` element, standard or extended.
pub fn parse_send_wire(w: &[String]) -> Result<WireFrame, ProtocolError> {
    if w.len() < 3 || w[0] != "send" {
        return Err(ProtocolError::Garbage(format!("not a send element: {}", w.join(" "))));
    }
    let (id, extended) = parse_id(&w[1])?;
    let len: u8 = w[2].parse().map_err(|_| ProtocolError::Garbage(format!("bad length {:?}", w[2])))?;
    if len > 8 || w.len() != 3 + usize::from(len) {
        return Err(ProtocolError::Garbage(format!("length {len} does not match the data")));
    }
    let mut data = [0u8; 8];
    for (k, b) in w[3..].iter().enumerate() {
        data[k] = u8::from_str_radix(b, 16).map_err(|_| ProtocolError::Garbage(format!("bad byte {b:?}")))?;
    }
    Ok(WireFrame { id, extended, len, data })
}

/// Parses the words of a `frame` element (a standard frame; an extended one is
/// [`ProtocolError::Foreign`]).
pub fn parse_frame(w: &[String]) -> Result<Frame, ProtocolError> {
    if w.len() < 3 || w[0] != "frame" {
        return Err(ProtocolError::Garbage(format!("not a frame element: {}", w.join(" "))));
    }
    let hex = w.get(3).map(String::as_str).unwrap_or("").as_bytes();
    if !hex.len().is_multiple_of(2) || hex.len() > 16 {
        return Err(ProtocolError::Garbage("bad frame data".into()));
    }
    let mut data = [0u8; 8];
    for (k, pair) in hex.chunks(2).enumerate() {
        let digit = |c: u8| (c as char).to_digit(16).ok_or_else(|| ProtocolError::Garbage("bad frame data".into()));
        data[k] = (digit(pair[0])? * 16 + digit(pair[1])?) as u8;
    }
    let (id, extended) = parse_id(&w[1])?;
    WireFrame { id, extended, len: (hex.len() / 2) as u8, data }.standard()
}

/// filmline as a client of a socketcand server (a gateway or [`hub`]).
#[derive(Debug)]
pub struct Client {
    rd: Reader,
    wr: OwnedWriteHalf,
}

impl Client {
    /// Connects to `addr`, opens `bus` and switches to raw mode (within 5 s).
    pub async fn connect(addr: &str, bus: &str) -> Result<Self, ProtocolError> {
        tokio::time::timeout(std::time::Duration::from_secs(5), Self::handshake(addr, bus))
            .await
            .map_err(|_| ProtocolError::Peer("no socketcand handshake within 5 s".into()))?
    }

    async fn handshake(addr: &str, bus: &str) -> Result<Self, ProtocolError> {
        let s = TcpStream::connect(addr).await?;
        s.set_nodelay(true)?;
        // A gateway that loses power or its cable never closes the connection: keepalive probes
        // an idle connection after 2 s, and the user timeout drops one whose data (frames or
        // probes) stays unacknowledged for 3 s, instead of the kernel's ~15 min of retransmissions.
        let sock = socket2::SockRef::from(&s);
        sock.set_tcp_keepalive(
            &socket2::TcpKeepalive::new()
                .with_time(std::time::Duration::from_secs(2))
                .with_interval(std::time::Duration::from_secs(1))
                .with_retries(3),
        )?;
        #[cfg(target_os = "linux")]
        sock.set_tcp_user_timeout(Some(std::time::Duration::from_secs(3)))?;
        let (rd, mut wr) = s.into_split();
        let mut rd = Reader::new(rd);
        rd.expect("hi").await?;
        wr.write_all(format!("< open {bus} >").as_bytes()).await?;
        rd.expect("ok").await?;
        wr.write_all(b"< rawmode >").await?;
        rd.expect("ok").await?;
        Ok(Self { rd, wr })
    }

    /// Splits into a receiving and a sending half.
    pub fn split(self) -> (Reader, OwnedWriteHalf) {
        (self.rd, self.wr)
    }
}

/// Sends a frame on a client's write half.
pub async fn send(wr: &mut OwnedWriteHalf, f: &Frame) -> Result<(), ProtocolError> {
    wr.write_all(send_element(f).as_bytes()).await?;
    Ok(())
}

/// Receives the next frame on a client's read half (`None`: the server closed).
pub async fn recv(rd: &mut Reader) -> Result<Option<Frame>, ProtocolError> {
    loop {
        match rd.next().await? {
            None => return Ok(None),
            Some(w) if w.first().map(String::as_str) == Some("frame") => {
                return parse_frame(&w).map(Some).map_err(|e| match e {
                    ProtocolError::Garbage(why) => ProtocolError::BadFrame(format!("{why}: < {} >", w.join(" "))),
                    other => other,
                });
            }
            // A CAN error frame the gateway's socket received (`< error CLASS SECS.USECS >`, as
            // upstream socketcand forwards them when error frames are on): a bus event, counted
            // by the caller, not the peer refusing the session.
            Some(w) if error_frame(&w) => {
                return Err(ProtocolError::Foreign(format!("a CAN error frame (class {})", w[1])));
            }
            Some(w) if w.first().map(String::as_str) == Some("error") => return Err(ProtocolError::Peer(w.join(" "))),
            // A gateway on a CAN FD bus: another bus user's frame, counted by the caller.
            Some(w) if w.first().map(String::as_str) == Some("fdframe") => {
                return Err(ProtocolError::Foreign("a CAN FD frame".into()));
            }
            Some(_) => {} // `< ok >` and others carry nothing for us
        }
    }
}

/// Whether an element is upstream socketcand's error frame: `error`, a hexadecimal error class
/// and a `SECS.USECS` time stamp (a refusal is words).
fn error_frame(w: &[String]) -> bool {
    let [kind, class, stamp] = w else { return false };
    kind == "error"
        && !class.is_empty()
        && class.len() <= 8
        && class.chars().all(|c| c.is_ascii_hexdigit())
        && stamp.split_once('.').is_some_and(|(s, u)| {
            !s.is_empty() && !u.is_empty() && s.chars().chain(u.chars()).all(|c| c.is_ascii_digit())
        })
}

/// Hub counters (for tests and the log).
#[derive(Debug, Default)]
pub struct HubStats {
    /// Clients connected since start.
    pub clients: AtomicU64,
    /// Frames relayed.
    pub frames: AtomicU64,
    /// Connections closed for a protocol error, a handshake timeout or a client too slow to take
    /// a frame within [`WRITE_TIMEOUT`].
    pub protocol_errors: AtomicU64,
    /// Frames of the bus that passed clients by because they could not keep up (as on a real bus
    /// under overload; a client's own frames among them, which it would have skipped): counted,
    /// and each client's first loss said on stderr.
    pub lagged_frames: AtomicU64,
}

impl HubStats {
    /// One line on what the hub did, for its log at the stop.
    pub fn summary(&self) -> String {
        let g = |a: &AtomicU64| a.load(Ordering::Relaxed);
        format!(
            "{} clients, {} frames relayed, {} bus frames passed slow clients by, {} connections closed \
             (protocol errors, handshake timeouts, clients too slow to take a frame)",
            g(&self.clients),
            g(&self.frames),
            g(&self.lagged_frames),
            g(&self.protocol_errors)
        )
    }
}

/// A virtual CAN bus on `listener`: every frame a client sends (standard or extended) reaches
/// every other client.
/// Runs until `stop` turns true; then every client's task ends too (each serving one sees the
/// stop, and no write of theirs waits longer than [`WRITE_TIMEOUT`]; one still in its handshake
/// is cut after twice that), and is awaited.
pub async fn hub(listener: TcpListener, stats: Arc<HubStats>, mut stop: watch::Receiver<bool>) {
    let (bus, _) = broadcast::channel::<(u64, WireFrame)>(8192);
    let t0 = std::time::Instant::now();
    let mut next_id = 0u64;
    let mut clients = tokio::task::JoinSet::new();
    loop {
        tokio::select! {
            _ = stop.changed() => break,
            // Ended clients are reaped as they end.
            Some(_) = clients.join_next(), if !clients.is_empty() => {}
            accepted = listener.accept() => {
                let (sock, _) = match accepted {
                    Ok(a) => a,
                    Err(e) => {
                        // Out of file descriptors, say: accept fails at once each time, so
                        // wait a little rather than spin, and say why.
                        eprintln!("can-hub: accept failed: {e}; retrying in 100 ms");
                        tokio::time::sleep(std::time::Duration::from_millis(100)).await;
                        continue;
                    }
                };
                next_id += 1;
                stats.clients.fetch_add(1, Ordering::Relaxed);
                let (id, bus, stats, stop) = (next_id, bus.clone(), stats.clone(), stop.clone());
                clients.spawn(async move {
                    if let Err(e) = hub_client(id, sock, bus, &stats, t0, stop).await
                        && matches!(e, ProtocolError::Garbage(_) | ProtocolError::Peer(_))
                    {
                        stats.protocol_errors.fetch_add(1, Ordering::Relaxed);
                    }
                });
            }
        }
    }
    // Bounded all the same: a client's task that has not ended a little after its last write
    // could have is cut.
    let all = async { while clients.join_next().await.is_some() {} };
    if tokio::time::timeout(WRITE_TIMEOUT * 2, all).await.is_err() {
        clients.shutdown().await;
    }
}

/// The longest a hub client's write may wait: a client that does not read (its socket buffers
/// full) is dropped after it, not waited for.
pub const WRITE_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(2);

/// Writes `bytes` to a hub client, within [`WRITE_TIMEOUT`].
async fn write_to(wr: &mut tokio::net::tcp::OwnedWriteHalf, bytes: &[u8]) -> Result<(), ProtocolError> {
    match tokio::time::timeout(WRITE_TIMEOUT, wr.write_all(bytes)).await {
        Ok(r) => Ok(r?),
        Err(_) => Err(ProtocolError::Peer("client too slow".into())),
    }
}

async fn hub_client(
    me: u64,
    sock: TcpStream,
    bus: broadcast::Sender<(u64, WireFrame)>,
    stats: &HubStats,
    t0: std::time::Instant,
    mut stop: watch::Receiver<bool>,
) -> Result<(), ProtocolError> {
    sock.set_nodelay(true)?;
    let (rd, mut wr) = sock.into_split();
    let mut rd = Reader::new(rd);
    write_to(&mut wr, b"< hi >").await?;
    // A client that does not finish the handshake within 5 s is dropped.
    let open = match tokio::time::timeout(std::time::Duration::from_secs(5), rd.expect("open")).await {
        Ok(r) => r,
        Err(_) => return Err(ProtocolError::Peer("handshake timeout".into())),
    };
    let open = match open {
        Ok(o) => o,
        Err(e) => {
            let _ = write_to(&mut wr, b"< error expected open >").await;
            return Err(e);
        }
    };
    if open.len() != 2 {
        let _ = write_to(&mut wr, b"< error open needs a bus name >").await;
        return Err(ProtocolError::Garbage("open without a bus name".into()));
    }
    write_to(&mut wr, b"< ok >").await?;
    match tokio::time::timeout(std::time::Duration::from_secs(5), rd.expect("rawmode")).await {
        Ok(Ok(_)) => {}
        Ok(Err(e)) => {
            let _ = write_to(&mut wr, b"< error expected rawmode >").await;
            return Err(e);
        }
        Err(_) => return Err(ProtocolError::Peer("handshake timeout".into())),
    }
    write_to(&mut wr, b"< ok >").await?;
    // python-can's client wants each `< ok >` to arrive alone: pause before the first frame.
    tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    let mut rx = bus.subscribe();
    let mut lagged = false;
    loop {
        tokio::select! {
            _ = stop.changed() => return Ok(()),
            el = rd.next() => match el {
                Ok(None) => return Ok(()),
                Ok(Some(w)) => match w.first().map(String::as_str) {
                    // Extended frames too: the hub is a bus, not a filter.
                    Some("send") => match parse_send_wire(&w) {
                        Ok(f) => {
                            stats.frames.fetch_add(1, Ordering::Relaxed);
                            let _ = bus.send((me, f));
                        }
                        Err(e) => {
                            let _ = write_to(&mut wr, error_element(&e.to_string()).as_bytes()).await;
                            return Err(e);
                        }
                    },
                    Some("echo") => write_to(&mut wr, b"< echo >").await?,
                    _ => {
                        let _ = write_to(&mut wr, b"< error unknown command >").await;
                        return Err(ProtocolError::Garbage(format!("unknown command < {} >", w.join(" "))));
                    }
                },
                Err(e) => {
                    let _ = write_to(&mut wr, error_element(&e.to_string()).as_bytes()).await;
                    return Err(e);
                }
            },
            got = rx.recv() => match got {
                // A client that cannot take a frame within 2 s is dropped, not waited for.
                Ok((from, f)) if from != me => {
                    write_to(&mut wr, frame_element(&f, t0.elapsed()).as_bytes()).await?;
                }
                Ok(_) => {}
                // A client that cannot keep up loses frames, as on a real bus under overload:
                // counted, and said once per client.
                Err(broadcast::error::RecvError::Lagged(n)) => {
                    stats.lagged_frames.fetch_add(n, Ordering::Relaxed);
                    if !std::mem::replace(&mut lagged, true) {
                        eprintln!("can-hub: client #{me} fell behind the bus and lost {n} frames (later losses are counted)");
                    }
                }
                Err(broadcast::error::RecvError::Closed) => return Ok(()),
            },
        }
    }
}
