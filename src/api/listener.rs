//! The TCP listener [`super::serve::serve`] runs on, with connections that can be cut.
//!
//! The graceful shutdown waits for every open connection to finish its request. One that
//! never does (a client stopped half-way through a request line, a link gone half-open) would
//! hold the stop for ever, so [`crate::app::Application::stop`] waits at most
//! `server.shutdown_drain_s` and then [`Cutter::cut`]s: every connection accepted here fails its
//! next read or write with `ConnectionAborted`, hyper drops it, its task ends and its socket is
//! closed. Before the cut a read or write costs an atomic load and a waker comparison: the
//! cut's future is polled (which takes the watch's lock) only when the task polling is another.

use std::future::Future;
use std::io;
use std::pin::Pin;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::task::{Context, Poll, Waker};
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::watch;

/// Cuts every connection of its [`CuttableListener`].
#[derive(Debug)]
pub struct Cutter {
    flag: Arc<AtomicBool>,
    wake: watch::Sender<bool>,
}

impl Cutter {
    /// Every connection's next read or write fails; the listener's later ones too.
    pub fn cut(&self) {
        // The flag first: a connection woken by the send sees it.
        self.flag.store(true, Ordering::SeqCst);
        let _ = self.wake.send(true);
    }
}

/// A [`TcpListener`] whose connections a [`Cutter`] can close.
#[derive(Debug)]
pub struct CuttableListener {
    inner: TcpListener,
    flag: Arc<AtomicBool>,
    cut: watch::Receiver<bool>,
}

impl CuttableListener {
    /// Wraps `inner`; the [`Cutter`] closes what it accepts.
    pub fn new(inner: TcpListener) -> (Self, Cutter) {
        let (tx, rx) = watch::channel(false);
        let flag = Arc::new(AtomicBool::new(false));
        (Self { inner, flag: flag.clone(), cut: rx }, Cutter { flag, wake: tx })
    }
}

impl CuttableListener {
    /// The next connection the kernel has.
    pub async fn accept(&mut self) -> io::Result<(TcpStream, std::net::SocketAddr)> {
        self.inner.accept().await
    }

    /// `io`, as one the [`Cutter`] closes; `slot` (its place under the connection limits) is
    /// given back when it is dropped.
    pub fn wrap(&self, io: TcpStream, slot: Option<super::serve::Slot>) -> CuttableStream {
        let mut cut = self.cut.clone();
        let cut = Box::pin(async move {
            // A cutter dropped without cutting (the application dropped, not stopped) cuts
            // nothing.
            if cut.wait_for(|c| *c).await.is_err() {
                std::future::pending::<()>().await;
            }
        });
        CuttableStream { io, flag: self.flag.clone(), cut, registered: None, _slot: slot }
    }

    /// The address it listens on.
    pub fn local_addr(&self) -> io::Result<std::net::SocketAddr> {
        self.inner.local_addr()
    }
}

/// An accepted connection: a [`TcpStream`] until it is cut.
pub struct CuttableStream {
    io: TcpStream,
    flag: Arc<AtomicBool>,
    /// Wakes the task that polled it last when the cut comes.
    cut: Pin<Box<dyn Future<Output = ()> + Send>>,
    /// That task's waker.
    registered: Option<Waker>,
    /// Its place under the connection limits.
    _slot: Option<super::serve::Slot>,
}

impl std::fmt::Debug for CuttableStream {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CuttableStream").field("io", &self.io).field("cut", &self.flag.load(Ordering::Relaxed)).finish()
    }
}

impl CuttableStream {
    /// Whether the cut has come; if not, the task polling now is woken when it does. The cut's
    /// future is ready only once the flag is set, so it is never polled after it was ready.
    fn check(&mut self, cx: &mut Context<'_>) -> io::Result<()> {
        let cut =
            || Err(io::Error::new(io::ErrorKind::ConnectionAborted, "the server stopped waiting for this connection"));
        if self.flag.load(Ordering::SeqCst) {
            return cut();
        }
        // Another task (a WebSocket upgrade moves the stream) or the first poll: register.
        if !self.registered.as_ref().is_some_and(|w| w.will_wake(cx.waker())) {
            if self.cut.as_mut().poll(cx).is_ready() {
                return cut();
            }
            self.registered = Some(cx.waker().clone());
        }
        Ok(())
    }
}

impl AsyncRead for CuttableStream {
    fn poll_read(self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &mut ReadBuf<'_>) -> Poll<io::Result<()>> {
        let this = self.get_mut();
        this.check(cx)?;
        Pin::new(&mut this.io).poll_read(cx, buf)
    }
}

impl AsyncWrite for CuttableStream {
    fn poll_write(self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &[u8]) -> Poll<io::Result<usize>> {
        let this = self.get_mut();
        this.check(cx)?;
        Pin::new(&mut this.io).poll_write(cx, buf)
    }

    fn poll_flush(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        let this = self.get_mut();
        this.check(cx)?;
        Pin::new(&mut this.io).poll_flush(cx)
    }

    fn poll_shutdown(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        let this = self.get_mut();
        if this.check(cx).is_err() {
            // Nothing more is sent on a cut connection; dropping it closes the socket.
            return Poll::Ready(Ok(()));
        }
        Pin::new(&mut this.io).poll_shutdown(cx)
    }

    fn poll_write_vectored(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        let this = self.get_mut();
        this.check(cx)?;
        Pin::new(&mut this.io).poll_write_vectored(cx, bufs)
    }

    fn is_write_vectored(&self) -> bool {
        self.io.is_write_vectored()
    }
}
