//! The HTTP server loop: what `axum::serve` does, with the two bounds a plant network needs.
//!
//! `axum::serve` gives hyper no timer, so a client may take for ever to send a request's head
//! (one byte a minute holds a connection and its task: "slowloris"), and it takes every
//! connection the kernel hands it, so one client (a script opening connections in a loop) can
//! hold every file descriptor the process has, and the dashboards with them. This loop serves the
//! same router over HTTP/1.1, with upgrades for the WebSocket, and:
//! * a request's head (the first on a connection, and each next one on a kept-alive connection)
//!   must arrive within `server.header_read_timeout_s`, or hyper closes the connection (so it is
//!   also how long an idle kept-alive connection lives). Only the head: a body trickled in, or an
//!   answer the client stops reading, holds the connection, within the client's share below;
//! * at most `server.max_connections` connections are open at once (a WebSocket is one for as
//!   long as it lasts), `server.max_connections_per_client` of them from one client address (as
//!   the login throttle counts it: an IPv6 client by its /64). One more is answered `503`
//!   `unavailable` with a message naming the limit, `Retry-After` and `Connection: close`, and
//!   closed; at most [`REFUSALS_AT_ONCE`] such answers are under way, each waiting at most
//!   [`REFUSAL_HEAD_TIMEOUT`] for the request's head, and a connection beyond them is closed
//!   unanswered. Both are counted in `/metrics`.
//!
//! Shutdown as axum's graceful one: the loop stops accepting, every connection is asked to end
//! after the request it is serving, and the loop's task ends when the last has closed (the
//! [`super::listener::Cutter`] ends those that do not, after `server.shutdown_drain_s`).

use super::Metrics;
use super::error::ApiError;
use super::listener::CuttableListener;
use super::places::{Full, Place};
use axum::Router;
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::IntoResponse;
use hyper::body::Incoming;
use hyper::server::conn::http1;
use hyper_util::rt::{TokioIo, TokioTimer};
use std::net::{IpAddr, SocketAddr};
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::Duration;
use tokio::sync::watch;

/// Refusal answers (`503`, over a connection limit) under way at once; a connection beyond them
/// is closed at once. Each lasts at most the header timeout.
pub const REFUSALS_AT_ONCE: u64 = 64;

/// How long a refused connection's request head may take: a client trickling heads into refused
/// connections does not hold the refusal answers' places for the whole header timeout.
pub const REFUSAL_HEAD_TIMEOUT: Duration = Duration::from_secs(5);

/// A refusal answer's place among [`REFUSALS_AT_ONCE`], given back when dropped.
struct Refusing(Arc<Metrics>);

impl Refusing {
    fn take(metrics: &Arc<Metrics>) -> Option<Self> {
        if metrics.refusals_under_way.fetch_add(1, Ordering::Relaxed) >= REFUSALS_AT_ONCE {
            metrics.refusals_under_way.fetch_sub(1, Ordering::Relaxed);
            return None;
        }
        Some(Self(metrics.clone()))
    }
}

impl Drop for Refusing {
    fn drop(&mut self) {
        self.0.refusals_under_way.fetch_sub(1, Ordering::Relaxed);
    }
}

/// The server's connection bounds (`[server]`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limits {
    /// `server.header_read_timeout_s`.
    pub header_read_timeout: Duration,
    /// `server.max_connections`.
    pub max_connections: u32,
    /// `server.max_connections_per_client`.
    pub max_connections_per_client: u32,
}

impl Limits {
    /// The configuration's.
    pub fn of(sv: &crate::config::ServerConfig) -> Self {
        Self {
            header_read_timeout: Duration::from_secs_f64(sv.header_read_timeout_s),
            max_connections: sv.max_connections,
            max_connections_per_client: sv.max_connections_per_client,
        }
    }
}

/// An admitted connection's place, given back when the connection (or the WebSocket it became)
/// is dropped.
pub type Slot = Place<IpAddr>;

/// A place for a connection from `client`, or why there is none.
fn admit(metrics: &Metrics, client: IpAddr, limits: &Limits) -> Result<Slot, String> {
    let max = u64::from(limits.max_connections);
    metrics.connections.take(client, max, u64::from(limits.max_connections_per_client)).map_err(|full| match full {
        Full::Key(mine) => format!(
            "this client address has {mine} connections open, its limit (server.max_connections_per_client); close \
             one first"
        ),
        Full::All(total) => format!(
            "the server has {total} connections open, its limit (server.max_connections); try again when one has \
             closed"
        ),
    })
}

/// Serves `app` on `listener` until `stop` turns true, then drains (see the module's doc).
pub async fn serve(
    mut listener: CuttableListener,
    app: Router,
    limits: Limits,
    metrics: Arc<Metrics>,
    mut stop: watch::Receiver<bool>,
) -> std::io::Result<()> {
    let mut builder = http1::Builder::new();
    builder.timer(TokioTimer::new()).header_read_timeout(limits.header_read_timeout);
    // Every connection task holds a receiver: the loop's task ends when the last is dropped.
    let (all_closed_tx, all_closed_rx) = watch::channel(());
    loop {
        let (tcp, addr) = tokio::select! {
            biased;
            () = stopped(&mut stop) => break,
            accepted = listener.accept() => match accepted {
                Ok(a) => a,
                // The peer gave up before it was accepted: nothing to serve.
                Err(e) if matches!(
                    e.kind(),
                    std::io::ErrorKind::ConnectionAborted
                        | std::io::ErrorKind::ConnectionReset
                        | std::io::ErrorKind::ConnectionRefused
                ) => continue,
                // Out of file descriptors (or memory): nothing can be accepted until some close
                // (a stop meanwhile is not kept waiting).
                Err(e) => {
                    eprintln!("filmline: accepting a connection failed ({e}); trying again in 1 s");
                    tokio::select! {
                        () = stopped(&mut stop) => break,
                        () = tokio::time::sleep(Duration::from_secs(1)) => continue,
                    }
                }
            },
        };
        let client = super::auth::client_key(addr.ip());
        let (io, refusal) = match admit(&metrics, client, &limits) {
            Ok(slot) => (listener.wrap(tcp, Some(slot)), None),
            Err(why) => {
                metrics.connections_refused.fetch_add(1, Ordering::Relaxed);
                // Bounded: a flood of refused connections is closed, not answered.
                let Some(place) = Refusing::take(&metrics) else {
                    drop(tcp);
                    continue;
                };
                (listener.wrap(tcp, None), Some((why, place)))
            }
        };
        let mut builder = builder.clone();
        let app = app.clone();
        let metrics = metrics.clone();
        let mut stop = stop.clone();
        let held = all_closed_rx.clone();
        tokio::spawn(async move {
            let _held = held;
            match refusal {
                None => {
                    if let Err(e) = serve_connection(&builder, io, admitted(app, addr), &mut stop).await
                        && e.is_timeout()
                    {
                        metrics.header_timeouts.fetch_add(1, Ordering::Relaxed);
                    }
                }
                Some((why, _place)) => {
                    builder.keep_alive(false).header_read_timeout(REFUSAL_HEAD_TIMEOUT.min(limits.header_read_timeout));
                    let _ = serve_connection(&builder, io, refused(why), &mut stop).await;
                }
            }
        });
    }
    drop(listener);
    drop(all_closed_rx);
    all_closed_tx.closed().await;
    Ok(())
}

/// Ready once `stop` is true (or its sender is gone: the server is going away).
async fn stopped(stop: &mut watch::Receiver<bool>) {
    let _ = stop.wait_for(|s| *s).await;
}

/// Serves one connection to its end; asked to stop, it finishes the request under way.
async fn serve_connection<S>(
    builder: &http1::Builder,
    io: super::listener::CuttableStream,
    service: S,
    stop: &mut watch::Receiver<bool>,
) -> hyper::Result<()>
where
    S: hyper::service::Service<hyper::Request<Incoming>, Response = axum::response::Response> + Send + 'static,
    S::Future: Send + 'static,
    S::Error: Into<Box<dyn std::error::Error + Send + Sync>>,
{
    let conn = builder.serve_connection(TokioIo::new(io), service).with_upgrades();
    let mut conn = std::pin::pin!(conn);
    let mut stopping = false;
    loop {
        tokio::select! {
            r = conn.as_mut() => return r,
            () = stopped(stop), if !stopping => {
                stopping = true;
                conn.as_mut().graceful_shutdown();
            }
        }
    }
}

/// The router, with the connection's peer address for the handlers (the login throttle).
fn admitted(
    app: Router,
    addr: SocketAddr,
) -> impl hyper::service::Service<
    hyper::Request<Incoming>,
    Response = axum::response::Response,
    Error = std::convert::Infallible,
    Future = impl Future<Output = Result<axum::response::Response, std::convert::Infallible>> + Send,
> + Send
+ 'static {
    hyper::service::service_fn(move |mut req: hyper::Request<Incoming>| {
        req.extensions_mut().insert(super::auth::PeerAddr(addr));
        let mut app = app.clone();
        async move {
            std::future::poll_fn(|cx| {
                <Router as tower_service::Service<hyper::Request<Incoming>>>::poll_ready(&mut app, cx)
            })
            .await?;
            <Router as tower_service::Service<hyper::Request<Incoming>>>::call(&mut app, req).await
        }
    })
}

/// Every request answered `503`: the connection is over a limit.
fn refused(
    why: String,
) -> impl hyper::service::Service<
    hyper::Request<Incoming>,
    Response = axum::response::Response,
    Error = std::convert::Infallible,
    Future = std::future::Ready<Result<axum::response::Response, std::convert::Infallible>>,
> + Send
+ 'static {
    hyper::service::service_fn(move |_req: hyper::Request<Incoming>| {
        let mut resp = ApiError::new(StatusCode::SERVICE_UNAVAILABLE, "unavailable", why.clone()).into_response();
        resp.headers_mut().insert(header::RETRY_AFTER, HeaderValue::from_static("5"));
        resp.headers_mut().insert(header::CONNECTION, HeaderValue::from_static("close"));
        std::future::ready(Ok(resp))
    })
}
