//! `GET /api/v1/ws`: on connect a full `{"type":"snapshot", …}`, then `sample`, `event` and
//! `alarm` messages as they happen. Each client has its own broadcast receiver: a client that
//! falls behind gets a fresh snapshot (`"resync": true`) instead of the messages it missed, and a
//! client that cannot take a message within 2 s is dropped; neither slows the loop or the others.
//! At most `server.ws_max_clients` are connected at once: one more is refused with 503.

use super::auth::{User, same_origin};
use super::error::ApiError;
use super::places::{Full, Place};
use super::{ApiContext, Metrics};
use crate::history::queries;
use crate::runtime::task::{Broadcast, Snapshot};
use axum::extract::State;
use axum::extract::ws::rejection::WebSocketUpgradeRejection;
use axum::extract::ws::{Message, WebSocket, WebSocketUpgrade};
use axum::http::{HeaderMap, StatusCode};
use axum::response::Response;
use std::sync::atomic::Ordering;
use std::time::Duration;
use tokio::sync::broadcast::error::RecvError;

const SEND_TIMEOUT: Duration = Duration::from_secs(2);

/// The largest message (and frame) a client may send: clients only listen, so a ping or a close
/// is all that comes; a larger one (which would be buffered whole) closes the connection.
const CLIENT_MESSAGE_MAX: usize = 4096;

/// Upgrades after checking the login, the `Origin` and that a place is free. A plain request
/// without the upgrade (the dashboard's, after its socket was refused: a browser sees only a
/// close) gets those refusals too, with their reasons, before the missing upgrade's 400.
pub async fn upgrade(
    State(ctx): State<ApiContext>,
    user: User,
    headers: HeaderMap,
    ws: Result<WebSocketUpgrade, WebSocketUpgradeRejection>,
) -> Result<Response, ApiError> {
    if !same_origin(&headers) {
        super::auth::refused_cross_site(&ctx, &user.name, "GET", "/api/v1/ws");
        return Err(ApiError::new(StatusCode::FORBIDDEN, "csrf", "WebSocket from another origin refused").audited());
    }
    let max = u64::from(ctx.cfg.server.ws_max_clients);
    let slot = take_slot(&ctx.metrics, &user.name, max).map_err(|full| {
        let message = match full {
            Full::All(_) => format!(
                "{max} WebSocket clients are connected, the most server.ws_max_clients allows; try again once one has closed"
            ),
            Full::Key(n) => format!(
                "{} holds {n} WebSocket connections, the most one user may (a quarter of server.ws_max_clients): close one",
                user.name
            ),
        };
        ApiError::new(StatusCode::SERVICE_UNAVAILABLE, "unavailable", message)
    })?;
    let ws = ws.map_err(|r| super::error::from_framework(r.status(), &r.body_text()))?;
    Ok(ws
        .max_message_size(CLIENT_MESSAGE_MAX)
        .max_frame_size(CLIENT_MESSAGE_MAX)
        .on_upgrade(move |socket| client(ctx, socket, user, slot)))
}

/// A connected client's place among `server.ws_max_clients` (the `ws_clients` gauge), and
/// among its user's share of them (a quarter, at least one: one account's scripts or tabs cannot
/// take every place and keep the operators' dashboards out): taken before the upgrade, so
/// clients arriving together cannot pass the limits between them; given back when dropped,
/// whether the connection ended or the upgrade never completed.
type Slot = Place<String>;

/// A place for one of `user`'s clients among `max`.
fn take_slot(metrics: &Metrics, user: &str, max: u64) -> Result<Slot, Full> {
    metrics.ws.take(user.to_string(), max, (max / 4).max(1))
}

fn snapshot_msg(s: &Snapshot, resync: bool) -> String {
    let mut v = serde_json::to_value(s).unwrap_or_default();
    v["type"] = "snapshot".into();
    v["resync"] = resync.into();
    v.to_string()
}

/// Whether a live client's session is over at `now_ms`: the database found no session
/// (`Ok(false)`), or its expiry passed. A failed lookup (`Err`) is not an end.
fn session_ended<E>(found: Result<bool, E>, now_ms: i64, expires_ms: i64) -> bool {
    matches!(found, Ok(false)) || now_ms >= expires_ms
}

/// How long from `now_ms` until a session expiring at `expires_ms` ends (zero if it has).
fn until_expiry(now_ms: i64, expires_ms: i64) -> Duration {
    Duration::from_millis(u64::try_from(expires_ms.saturating_sub(now_ms)).unwrap_or(0))
}

async fn send(socket: &mut WebSocket, text: String) -> bool {
    matches!(tokio::time::timeout(SEND_TIMEOUT, socket.send(Message::Text(text.into()))).await, Ok(Ok(())))
}

async fn client(ctx: ApiContext, mut socket: WebSocket, user: User, _slot: Slot) {
    // Sessions ended on this server (a logout, a password or user changed): looked at at once.
    // Watched from before anything is sent, and looked at once to begin with: a session that
    // ended between the upgrade's check and this (a logout right after the first snapshot,
    // on a loaded machine) ends the stream now, not at the 30 s re-check.
    let mut ended = ctx.auth.watch_sessions_ended();
    ended.mark_changed();
    let mut rx = ctx.runtime.live.subscribe();
    let first = snapshot_msg(&ctx.runtime.snapshot.borrow().clone(), false);
    let mut ok = send(&mut socket, first).await;
    let mut stop = ctx.shutdown.clone();
    let expiry = user.expires_ms;
    let mut recheck = tokio::time::interval(Duration::from_secs(30));
    recheck.tick().await;
    // The session's expiry is fixed at login: the stream ends when it comes, not at the next
    // re-check (up to 30 s later). A wall clock set back meanwhile is caught by the re-check.
    let expires = tokio::time::sleep(until_expiry(super::now_ms(), expiry));
    tokio::pin!(expires);
    while ok {
        tokio::select! {
            _ = stop.changed() => break,
            () = &mut expires => {
                if super::now_ms() >= expiry {
                    break;
                }
                expires.as_mut().reset(tokio::time::Instant::now() + until_expiry(super::now_ms(), expiry));
            }
            _ = async {
                tokio::select! {
                    _ = recheck.tick() => {}
                    r = ended.changed() => if r.is_err() { std::future::pending::<()>().await },
                }
            } => {
                // The session may have ended (logout, expiry, user changed) since the upgrade.
                // Only the database's "no such session" ends it: a busy database (a pool
                // exhausted by long reports) does not drop every dashboard; the expiry holds.
                let found = queries::session(&ctx.db, &user.token_hash, super::now_ms()).await;
                if let Err(e) = &found {
                    eprintln!("websocket: session recheck failed, kept until the next one: {e}");
                }
                if session_ended(found.as_ref().map(Option::is_some), super::now_ms(), expiry) {
                    break;
                }
            }
            msg = rx.recv() => {
                let text = match msg {
                    Ok(Broadcast::Sample(s)) => {
                        let values: serde_json::Map<String, serde_json::Value> =
                            s.values.iter().map(|(k, v)| ((*k).to_string(), (*v).into())).collect();
                        // `server_ms`: wall clock when sent, so a client can measure delivery latency.
                        serde_json::json!({"type": "sample", "t_ms": s.t_ms, "server_ms": super::now_ms(), "values": values})
                            .to_string()
                    }
                    Ok(Broadcast::Event(e)) => {
                        let mut v = serde_json::to_value(&*e).unwrap_or_default();
                        v["type"] = "event".into();
                        v.to_string()
                    }
                    Ok(Broadcast::Profile(p)) => {
                        let mut v = serde_json::to_value(&*p).unwrap_or_default();
                        v["type"] = "profile".into();
                        v.to_string()
                    }
                    Ok(Broadcast::Alarm(a)) => {
                        let mut v = serde_json::to_value(&*a).unwrap_or_default();
                        v["type"] = "alarm".into();
                        v.to_string()
                    }
                    Err(RecvError::Lagged(_)) => {
                        ctx.metrics.ws_resyncs.fetch_add(1, Ordering::Relaxed);
                        // From the live end: the receiver would go on with the oldest messages
                        // still held, older than the fresh snapshot (and lag again).
                        rx = rx.resubscribe();
                        snapshot_msg(&ctx.runtime.snapshot.borrow().clone(), true)
                    }
                    Err(RecvError::Closed) => break,
                };
                ok = send(&mut socket, text).await;
                if !ok {
                    ctx.metrics.ws_dropped.fetch_add(1, Ordering::Relaxed);
                }
            }
            incoming = socket.recv() => match incoming {
                Some(Ok(Message::Close(_))) | None | Some(Err(_)) => break,
                Some(Ok(_)) => {} // clients only listen
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::{Full, Metrics, Slot, session_ended, take_slot};

    #[test]
    fn a_slot_is_refused_at_the_limits_and_given_back_when_dropped() {
        let m = Metrics::default();
        // A limit of 8: a user's share is 2.
        let a = take_slot(&m, "otto", 8).expect("first");
        let b = take_slot(&m, "otto", 8).expect("second");
        assert_eq!(take_slot(&m, "otto", 8).err(), Some(Full::Key(2)), "a third of one user");
        let others: Vec<Slot> = ["vera", "vera", "erin", "erin", "ada", "ada"]
            .iter()
            .map(|u| take_slot(&m, u, 8).expect("another user's"))
            .collect();
        assert_eq!(take_slot(&m, "kim", 8).err(), Some(Full::All(8)), "past the limit of eight");
        assert_eq!(m.ws.held(), 8, "a refusal takes nothing");
        drop(a);
        assert_eq!(m.ws.held(), 7);
        let _c = take_slot(&m, "otto", 8).expect("the place given back is taken again");
        drop(b);
        drop(others);
        assert_eq!(m.ws.held(), 1);
        assert_eq!(m.ws.keys(), 1, "users without a connection are forgotten");
    }

    #[test]
    fn only_a_missing_session_or_its_expiry_ends_a_live_client() {
        assert!(!session_ended::<()>(Ok(true), 10, 20));
        assert!(session_ended::<()>(Ok(false), 10, 20), "logged out, replaced, user removed");
        assert!(!session_ended(Err("database busy"), 10, 20), "a busy database drops nobody");
        assert!(session_ended(Err("database busy"), 20, 20), "but the expiry holds");
        assert!(session_ended::<()>(Ok(true), 21, 20));
    }
}
