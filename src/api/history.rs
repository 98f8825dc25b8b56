//! Trends (`/history`, `/history.csv`), the event log (`/events`), the shift log (`/notes`),
//! the production report (`/report`) and a loop's identification from its history
//! (`/loops/{loop}/identify`).

use super::auth::{Operator, User};
use super::error::ApiError;
use super::{ApiContext, parse_rfc3339, rfc3339};
use crate::history::queries::{Point, Source};
use crate::history::{self, queries};
use axum::Json;
use axum::extract::rejection::QueryRejection;
use axum::extract::{Query, State};
use axum::http::header;
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// `GET /history` query.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HistoryQuery {
    /// Comma-separated tag names (see `history::TAGS`).
    pub tags: String,
    /// RFC 3339; default one hour before `to`.
    pub from: Option<String>,
    /// RFC 3339; default now (line time).
    pub to: Option<String>,
    /// Points per tag at most (1 … 10 000, default 500).
    pub max_points: Option<u32>,
}

struct Resolved {
    tags: Vec<&'static str>,
    from_ms: i64,
    to_ms: i64,
    max_points: u32,
}

fn resolve(ctx: &ApiContext, q: &HistoryQuery) -> Result<Resolved, ApiError> {
    let mut tags = Vec::new();
    for t in q.tags.split(',').map(str::trim).filter(|t| !t.is_empty()) {
        let known = history::tag(t).ok_or_else(|| {
            let all: Vec<&str> = history::TAGS.iter().map(|(n, _)| *n).collect();
            ApiError::invalid("tags", format!("unknown tag `{t}`; known: {}", all.join(", ")))
        })?;
        if !tags.contains(&known) {
            tags.push(known);
        }
    }
    if tags.is_empty() {
        return Err(ApiError::invalid("tags", "name at least one tag"));
    }
    let (from_ms, to_ms) = period(ctx, q.from.as_deref(), q.to.as_deref(), 3_600_000)?;
    let max_points = q.max_points.unwrap_or(500);
    if !(1..=10_000).contains(&max_points) {
        return Err(ApiError::invalid("max_points", "must be within 1 … 10000"));
    }
    Ok(Resolved { tags, from_ms, to_ms, max_points })
}

/// The end of "now" for a period (line time): just after the last tick, so what a command
/// changed since, stamped [`AFTER_TICK_MS`](crate::runtime::task::AFTER_TICK_MS) after it (a
/// grade applied, say), is in.
fn now_end_ms(ctx: &ApiContext) -> i64 {
    ctx.runtime.snapshot.borrow().t_ms + crate::runtime::task::AFTER_TICK_MS + 1
}

/// `[from, to)` of a query: `to` defaults to now (line time; just after the last tick, so what a
/// command changed since, stamped [`AFTER_TICK_MS`](crate::runtime::task::AFTER_TICK_MS) after
/// it, is in), `from` to `default_span_ms` before `to`; `to` must come after `from`.
fn period(
    ctx: &ApiContext,
    from: Option<&str>,
    to: Option<&str>,
    default_span_ms: i64,
) -> Result<(i64, i64), ApiError> {
    let to_ms = to.map(|s| parse_rfc3339("to", s)).transpose()?.unwrap_or(now_end_ms(ctx));
    let from_ms = from.map(|s| parse_rfc3339("from", s)).transpose()?.unwrap_or(to_ms - default_span_ms);
    if to_ms <= from_ms {
        // The field the client sent: a `from` past now when `to` was left to its default.
        return Err(match to {
            Some(_) => ApiError::invalid("to", "must be after `from`"),
            None => ApiError::invalid("from", "must be before now (line time), the default `to`"),
        });
    }
    Ok((from_ms, to_ms))
}

/// [`period`], at most [`REPORT_MAX_SAMPLES`] control samples long (a report, an identification:
/// `what`, for the message).
fn bounded_period(
    ctx: &ApiContext,
    from: Option<&str>,
    to: Option<&str>,
    default_span_ms: i64,
    what: &str,
) -> Result<(i64, i64), ApiError> {
    let (from_ms, to_ms) = period(ctx, from, to, default_span_ms)?;
    let max_span_ms = (REPORT_MAX_SAMPLES as f64 * ctx.cfg.cascade.inner_period_s * 1000.0) as i64;
    if to_ms - from_ms > max_span_ms {
        return Err(ApiError::invalid(
            "from",
            format!(
                "{what} covers at most {REPORT_MAX_SAMPLES} control samples ({} h) before `to`",
                max_span_ms / 3_600_000
            ),
        ));
    }
    Ok((from_ms, to_ms))
}

/// The trend of every requested tag, in request order.
async fn trends(ctx: &ApiContext, r: &Resolved) -> Result<Vec<(&'static str, Source, Vec<Point>)>, ApiError> {
    let period_ms = (ctx.cfg.cascade.inner_period_s * 1000.0) as i64;
    let all = queries::trends(&ctx.db, &r.tags, r.from_ms, r.to_ms, r.max_points, period_ms)
        .await
        .map_err(ApiError::history)?;
    Ok(r.tags.iter().zip(all).map(|(tag, (source, points))| (*tag, source, points)).collect())
}

async fn fetch(ctx: &ApiContext, r: &Resolved) -> Result<BTreeMap<&'static str, serde_json::Value>, ApiError> {
    let mut out = BTreeMap::new();
    for (tag, source, points) in trends(ctx, r).await? {
        let rows: Vec<[serde_json::Value; 4]> =
            points.iter().map(|p| [p.t_ms.into(), p.mean.into(), p.min.into(), p.max.into()]).collect();
        out.insert(
            tag,
            serde_json::json!({ "source": source, "columns": ["t_ms", "mean", "min", "max"], "points": rows }),
        );
    }
    Ok(out)
}

/// `GET /api/v1/history?tags=…&from=…&to=…&max_points=…`.
pub async fn history(
    State(ctx): State<ApiContext>,
    _u: User,
    q: Result<Query<HistoryQuery>, QueryRejection>,
) -> Result<Response, ApiError> {
    let Query(q) = q?;
    let r = resolve(&ctx, &q)?;
    let tags = fetch(&ctx, &r).await?;
    Ok(Json(serde_json::json!({
        "from": rfc3339(r.from_ms),
        "to": rfc3339(r.to_ms),
        "max_points": r.max_points,
        "tags": tags,
    }))
    .into_response())
}

/// `GET /api/v1/history.csv`: `tag,t,t_ms,mean,min,max`.
pub async fn history_csv(
    State(ctx): State<ApiContext>,
    _u: User,
    q: Result<Query<HistoryQuery>, QueryRejection>,
) -> Result<Response, ApiError> {
    let Query(q) = q?;
    let r = resolve(&ctx, &q)?;
    let mut text = String::from("tag,t,t_ms,mean,min,max\n");
    for (tag, _, points) in trends(&ctx, &r).await? {
        for p in points {
            text.push_str(&format!("{tag},{},{},{},{},{}\n", rfc3339(p.t_ms), p.t_ms, p.mean, p.min, p.max));
        }
    }
    Ok(([(header::CONTENT_TYPE, "text/csv; charset=utf-8")], text).into_response())
}

/// `GET /events` query.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EventsQuery {
    /// RFC 3339; default 24 h before `until` (or before now, line time), or no start with a
    /// cursor (`after`, `after_id`).
    pub since: Option<String>,
    /// RFC 3339, inclusive; default: no end.
    pub until: Option<String>,
    /// An event's `id`: only the events after it in the chosen order (the next page, with the
    /// last event of the previous one).
    pub after: Option<i64>,
    /// An event's `id` (or 0): the events logged after it, in the order they were logged, whatever
    /// time they carry (a client following the log: a note about something earlier, logged
    /// later, is not behind its cursor).
    pub after_id: Option<i64>,
    /// One kind or several, comma-separated: `operator`, `mode`, `control`, `measurement`,
    /// `alarm`, `system`, `auth`, `note`, `grade`.
    pub kind: Option<String>,
    /// At most this many (1 … 10 000, default 1000).
    pub limit: Option<u32>,
    /// `asc` (oldest first, default) or `desc` (the newest `limit`, newest first).
    pub order: Option<String>,
    /// `ok`: no refusals (a `result` beginning `rejected`); `rejected`: only them; default both.
    pub result: Option<String>,
}

/// The kind of the security trail, which only an admin reads.
const AUTH_KIND: &str = "auth";

const KINDS: [&str; 9] = ["operator", "mode", "control", "measurement", "alarm", "system", "auth", "note", "grade"];

/// `GET /api/v1/events?since=…&kind=…&limit=…`.
pub async fn events(
    State(ctx): State<ApiContext>,
    u: User,
    q: Result<Query<EventsQuery>, QueryRejection>,
) -> Result<Response, ApiError> {
    let Query(q) = q?;
    // Line time, as every event's: with a speed-up below 1 it runs behind the wall clock.
    let now = ctx.runtime.snapshot.borrow().t_ms;
    let until = q.until.as_deref().map(|s| parse_rfc3339("until", s)).transpose()?;
    // The cursor: the event to go on after, by `(t_ms, id)`. An auth event is none to anyone
    // but an admin (whether it exists, and when, is the security trail's).
    let admin = u.role >= super::auth::Role::Admin;
    let after = match q.after {
        None => None,
        Some(id) => match queries::event_time(&ctx.db, id).await.map_err(ApiError::history)? {
            Some((t_ms, kind)) if admin || kind != AUTH_KIND => Some((t_ms, id)),
            _ => return Err(ApiError::invalid("after", format!("no event has id {id}"))),
        },
    };
    if let Some(id) = q.after_id {
        if id < 0 {
            return Err(ApiError::invalid("after_id", "must be an event's id, or 0 for the first"));
        }
        if q.after.is_some() {
            return Err(ApiError::invalid("after_id", "one cursor at a time: `after` or `after_id`"));
        }
        if q.order.as_deref() == Some("desc") {
            return Err(ApiError::invalid("order", "`after_id` follows the log in the order it was written (`asc`)"));
        }
    }
    // Without `since`: the 24 h before `until` (or before now); none with a cursor, which is
    // where the previous page ended.
    let cursor = after.is_some() || q.after_id.is_some();
    let default_since = if cursor { i64::MIN } else { until.unwrap_or(now) - 86_400_000 };
    let since = q.since.as_deref().map(|s| parse_rfc3339("since", s)).transpose()?.unwrap_or(default_since);
    let until = until.unwrap_or(i64::MAX);
    if until < since {
        return Err(ApiError::invalid("until", "must not be before `since`"));
    }
    let kinds: Vec<&str> = match q.kind.as_deref() {
        None => Vec::new(),
        Some(list) => list.split(',').map(str::trim).collect(),
    };
    if kinds.iter().any(|k| k.is_empty()) {
        return Err(ApiError::invalid("kind", format!("an empty kind; each one of {}", KINDS.join(", "))));
    }
    if let Some(bad) = kinds.iter().find(|k| !KINDS.contains(k)) {
        return Err(ApiError::invalid("kind", format!("`{bad}`: each kind one of {}", KINDS.join(", "))));
    }
    // The security trail (logins and their addresses, refused requests, user changes) is the
    // admin's: asked for by anyone else, refused; left out of their listing of every kind.
    let kinds = if admin {
        kinds
    } else if kinds.contains(&AUTH_KIND) {
        let mut e = ApiError::new(
            axum::http::StatusCode::FORBIDDEN,
            "forbidden",
            "the `auth` events (logins, refused access, user and password changes) need the admin role",
        );
        e.field = Some("kind".into());
        return Err(e);
    } else if kinds.is_empty() {
        KINDS.iter().copied().filter(|k| *k != AUTH_KIND).collect()
    } else {
        kinds
    };
    let limit = q.limit.unwrap_or(1000);
    if !(1..=10_000).contains(&limit) {
        return Err(ApiError::invalid("limit", "must be within 1 … 10000"));
    }
    let newest_first = match q.order.as_deref() {
        None | Some("asc") => false,
        Some("desc") => true,
        Some(_) => return Err(ApiError::invalid("order", "`asc` or `desc`")),
    };
    let rejected = match q.result.as_deref() {
        None => None,
        Some("ok") => Some(false),
        Some("rejected") => Some(true),
        Some(_) => return Err(ApiError::invalid("result", "`ok` (no refusals) or `rejected` (only them)")),
    };
    let filter = queries::EventFilter {
        since_ms: since,
        until_ms: until,
        kinds: &kinds,
        limit,
        newest_first,
        after,
        after_id: q.after_id,
        rejected,
    };
    let rows = queries::events(&ctx.db, filter).await.map_err(ApiError::history)?;
    let rows: Vec<serde_json::Value> = rows
        .into_iter()
        .map(|e| {
            let mut v = serde_json::to_value(&e).unwrap_or_default();
            v["time"] = rfc3339(e.t_ms).into();
            v
        })
        .collect();
    Ok(Json(rows).into_response())
}

/// `GET /api/v1/report` query.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReportQuery {
    /// RFC 3339; default eight hours (a shift) before `to`.
    pub from: Option<String>,
    /// RFC 3339; default now (line time).
    pub to: Option<String>,
}

/// Most control samples a report reads per tag (7 days at the shipped 15 s): raw samples are
/// read (BENCHMARKS.md: 0.25 s for a week).
pub const REPORT_MAX_SAMPLES: i64 = 40_320;

/// Events of a report period.
#[derive(Debug, Serialize)]
pub struct EventCounts {
    /// Per kind (`operator`, `mode`, `alarm`, …).
    pub by_kind: BTreeMap<String, i64>,
    /// Operator requests refused (out of range, wrong mode, wrong role …; failed logins are
    /// under `auth`).
    pub rejected: i64,
}

/// `GET /api/v1/report` body.
#[derive(Debug, Serialize)]
pub struct ReportDto {
    /// Start (RFC 3339).
    pub from: String,
    /// End (RFC 3339).
    pub to: String,
    /// The first and last control sample found in the period (RFC 3339; `null` when none): a
    /// period reaching past the raw-sample retention or the start of the history is shorter.
    pub first_sample: Option<String>,
    /// See `first_sample`.
    pub last_sample: Option<String>,
    /// The KPIs.
    #[serde(flatten)]
    pub report: crate::report::Report,
    /// Events in the period.
    pub events: EventCounts,
    /// The operators' notes of the period, oldest first (at most [`REPORT_MAX_NOTES`]).
    pub notes: Vec<NoteDto>,
    /// The stretches with a product grade in force, in time order, each with its own KPIs.
    pub grades: Vec<GradeRunDto>,
}

/// One stretch of `grades` in a report.
#[derive(Debug, Serialize)]
pub struct GradeRunDto {
    /// Grade.
    pub name: String,
    /// Start (RFC 3339; the period's start if it was in force before).
    pub from: String,
    /// End (RFC 3339; the period's end if still in force).
    pub to: String,
    /// Hours of line time from `from` to `to`, a shutdown or stall included.
    pub hours: f64,
    /// Hours the control task logged: `samples` control periods (less than `hours` by the time
    /// the server was stopped or ticks were skipped).
    pub logged_hours: f64,
    /// Control samples logged.
    pub samples: usize,
    /// Thin film against its setpoint.
    pub thin: crate::runner::kpi::LoopKpi,
    /// Thick sheet against the setpoint it followed.
    pub thick: crate::runner::kpi::LoopKpi,
}

/// Grade changes a report reads.
pub const REPORT_MAX_GRADE_CHANGES: u32 = 10_000;

/// Notes a report lists.
pub const REPORT_MAX_NOTES: u32 = 500;

/// An operator's note.
#[derive(Debug, Serialize)]
pub struct NoteDto {
    /// When it is about (RFC 3339).
    pub time: String,
    /// Line time (ms).
    pub t_ms: i64,
    /// Who wrote it.
    pub user: Option<String>,
    /// What it says.
    pub text: String,
}

/// `GET /api/v1/report?from=…&to=…`: the production report of a period (default the last 8 h).
pub async fn report(
    State(ctx): State<ApiContext>,
    u: User,
    q: Result<Query<ReportQuery>, QueryRejection>,
) -> Result<Response, ApiError> {
    let Query(q) = q?;
    let (from_ms, to_ms) = bounded_period(&ctx, q.from.as_deref(), q.to.as_deref(), 8 * 3_600_000, "a report")?;
    let series =
        queries::samples(&ctx.db, &crate::report::SERIES_TAGS, from_ms, to_ms).await.map_err(ApiError::history)?;
    let starts = queries::starts(&ctx.db, from_ms, to_ms).await.map_err(ApiError::history)?;
    let input = crate::report::ReportInput::from_series(&series, &starts, ctx.cfg.cascade.inner_period_s);
    let report = crate::report::build(&input);
    let mut events = EventCounts { by_kind: BTreeMap::new(), rejected: 0 };
    for (kind, n, rejected) in queries::event_counts(&ctx.db, from_ms, to_ms).await.map_err(ApiError::history)? {
        if kind == "operator" {
            events.rejected = rejected;
        }
        // Even the count of the security trail is the admin's (login volume tells of attacks).
        if kind == AUTH_KIND && u.role < super::auth::Role::Admin {
            continue;
        }
        events.by_kind.insert(kind, n);
    }
    // `[from, to)` as the rest of the report.
    let filter = queries::EventFilter {
        since_ms: from_ms,
        until_ms: to_ms - 1,
        kinds: &["note"],
        limit: REPORT_MAX_NOTES,
        newest_first: false,
        after: None,
        after_id: None,
        rejected: None,
    };
    let notes = queries::events(&ctx.db, filter)
        .await
        .map_err(ApiError::history)?
        .into_iter()
        .map(|e| NoteDto { time: rfc3339(e.t_ms), t_ms: e.t_ms, user: e.user, text: e.message })
        .collect();
    // The grade in force at the start (its last change before), then its changes in the period.
    let grade_events = |since_ms, until_ms, limit, newest_first| queries::EventFilter {
        since_ms,
        until_ms,
        kinds: &["grade"],
        limit,
        newest_first,
        after: None,
        after_id: None,
        rejected: None,
    };
    let change = |e: &history::EventRecord| match e.action.as_deref() {
        Some("in_force") => e.new.clone(),
        _ => None,
    };
    let before =
        queries::events(&ctx.db, grade_events(i64::MIN, from_ms - 1, 1, true)).await.map_err(ApiError::history)?;
    let before = before.first().and_then(change);
    let changes: Vec<(i64, Option<String>)> =
        queries::events(&ctx.db, grade_events(from_ms, to_ms - 1, REPORT_MAX_GRADE_CHANGES + 1, false))
            .await
            .map_err(ApiError::history)?
            .iter()
            .map(|e| (e.t_ms, change(e)))
            .collect();
    if changes.len() > REPORT_MAX_GRADE_CHANGES as usize {
        return Err(ApiError::invalid(
            "from",
            format!(
                "more than {REPORT_MAX_GRADE_CHANGES} grade events (a grade coming into force or ending) in the \
                 period; ask for a shorter one"
            ),
        ));
    }
    // A run still in force ends now, not at a `to` in the future.
    let now_ms = now_end_ms(&ctx);
    let grades = crate::report::grade_runs(&input, (from_ms, to_ms.min(now_ms)), before.as_deref(), &changes)
        .into_iter()
        .map(|r| GradeRunDto {
            from: rfc3339(r.from_ms),
            to: rfc3339(r.to_ms),
            hours: (r.to_ms - r.from_ms) as f64 / 3_600_000.0,
            logged_hours: r.samples as f64 * ctx.cfg.cascade.inner_period_s / 3600.0,
            name: r.name,
            samples: r.samples,
            thin: r.thin,
            thick: r.thick,
        })
        .collect();
    let modes = input.inner_mode;
    Ok(Json(ReportDto {
        from: rfc3339(from_ms),
        to: rfc3339(to_ms),
        first_sample: modes.first().map(|s| rfc3339(s.0)),
        last_sample: modes.last().map(|s| rfc3339(s.0)),
        report,
        events,
        notes,
        grades,
    })
    .into_response())
}

/// `POST /api/v1/notes` body.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NoteBody {
    /// What happened (1–500 characters).
    pub text: String,
    /// When (RFC 3339, within the last 7 days of line time); default now.
    #[serde(default)]
    pub at: Option<String>,
}

/// Longest note.
pub const NOTE_MAX_CHARS: usize = 500;

/// `POST /api/v1/notes` (operator): a note in the shift log, on the trends and in the report.
pub async fn post_note(
    State(ctx): State<ApiContext>,
    Operator(user): Operator,
    body: super::ApiJson<NoteBody>,
) -> Result<Response, ApiError> {
    let NoteBody { text, at } = body.0;
    let text = text.replace("\r\n", "\n").trim().to_string();
    if text.is_empty() || text.chars().count() > NOTE_MAX_CHARS {
        return Err(ApiError::invalid("text", format!("1–{NOTE_MAX_CHARS} characters")));
    }
    if text.chars().any(|c| c.is_control() && c != '\n') {
        return Err(ApiError::invalid("text", "no control characters but line breaks"));
    }
    let now = ctx.runtime.snapshot.borrow().t_ms;
    // The status is as old as the last tick: a client's "now" may be up to a period ahead.
    let grace_ms = (ctx.cfg.cascade.inner_period_s * 1000.0) as i64;
    let t_ms = match at.as_deref() {
        None => now,
        Some(s) => {
            let t = parse_rfc3339("at", s)?;
            if t > now + grace_ms || t < now - 7 * 86_400_000 {
                return Err(ApiError::invalid("at", "must be within the last 7 days of line time, not later than now"));
            }
            t.min(now)
        }
    };
    historian_has_room(&ctx)?;
    let e = history::EventRecord {
        id: 0,
        t_ms,
        kind: "note".into(),
        user: Some(user.name.clone()),
        action: Some("note".into()),
        old: None,
        new: None,
        result: Some("ok".into()),
        message: text.clone(),
    };
    // A note the historian cannot take is refused, never dropped silently.
    ctx.history.try_send(history::Record::Event(e.clone())).map_err(|_| {
        ApiError::new(axum::http::StatusCode::SERVICE_UNAVAILABLE, "unavailable", "the historian is busy; try again")
    })?;
    let _ = ctx.runtime.live.send(crate::runtime::task::Broadcast::Event(std::sync::Arc::new(e)));
    let dto = NoteDto { time: rfc3339(t_ms), t_ms, user: Some(user.name), text };
    Ok((axum::http::StatusCode::CREATED, Json(dto)).into_response())
}

/// Refuses (503) a request whose record would crowd the historian: its channel and buffer are
/// shared with the control samples, and the buffer fills while the database is unavailable. A
/// note, or a change whose audit row must not be lost (the grade list), asks first.
pub(crate) fn historian_has_room(ctx: &ApiContext) -> Result<(), ApiError> {
    let buffered = ctx.db.health.buffered.load(std::sync::atomic::Ordering::Relaxed);
    if ctx.history.capacity() < ctx.history.max_capacity() / 4
        || buffered > ctx.cfg.history.buffer_records as u64 / 4 * 3
    {
        return Err(ApiError::new(
            axum::http::StatusCode::SERVICE_UNAVAILABLE,
            "unavailable",
            "the historian is busy; try again",
        ));
    }
    Ok(())
}

/// `POST /api/v1/loops/{loop}/identify` body.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IdentifyBody {
    /// RFC 3339; default 1 h (inner) or 8 h (outer) before `to`.
    #[serde(default)]
    pub from: Option<String>,
    /// RFC 3339; default now (line time).
    #[serde(default)]
    pub to: Option<String>,
}

/// Fewest loop samples with a measurement an identification from history needs.
pub const IDENTIFY_MIN_SAMPLES: usize = 40;

/// A model and how well it predicts the period.
#[derive(Debug, Serialize)]
pub struct ModelCheckDto {
    /// `[1, a1 …]`.
    pub a: Vec<f64>,
    /// `[b0 …]`.
    pub b: Vec<f64>,
    /// Dead time (loop samples).
    pub delay: usize,
    /// Steady-state gain (%/%).
    pub gain: Option<f64>,
    /// Its prediction `N2` samples ahead over the period (`null` when none could be checked).
    pub prediction: Option<PredictionDto>,
}

/// [`crate::control::batch::Prediction`] in percent of the nominal point.
#[derive(Debug, Serialize)]
pub struct PredictionDto {
    /// Samples ahead (the loop's N2).
    pub horizon: usize,
    /// Predictions checked.
    pub count: usize,
    /// RMS prediction error (%).
    pub rms_pct: f64,
    /// RMS error of assuming nothing changes (%): a model worth having beats it.
    pub hold_rms_pct: f64,
}

/// `POST /api/v1/loops/{loop}/identify` answer.
#[derive(Debug, Serialize)]
pub struct IdentifyDto {
    /// `outer` or `inner`.
    pub r#loop: &'static str,
    /// Start (RFC 3339).
    pub from: String,
    /// End (RFC 3339).
    pub to: String,
    /// Loop samples in the period, and of those with a good measurement.
    pub samples: usize,
    /// See `samples`.
    pub measured: usize,
    /// What a fresh identifier (the loop's orders, delay and settings) found over the period.
    pub identified: ModelCheckDto,
    /// It passes the loop's model checks (it could be loaded).
    pub passed_checks: bool,
    /// Why not.
    pub rejection: Option<String>,
    /// Forgetting factor of its last update, and the updates made.
    pub forgetting_factor: f64,
    /// See `forgetting_factor`.
    pub updates: u64,
    /// The model the loop uses now, checked on the same period.
    pub in_use: ModelCheckDto,
    /// Both checked on data this identification did not see: a model identified on the period
    /// up to `holdout.from` (the first two thirds of its measured samples), and the model in use,
    /// each scored on the rest. `null` when the period has too few measured samples to split
    /// (fewer than 40 to fit or 20 to check).
    pub holdout: Option<HoldoutDto>,
}

/// `holdout` of [`IdentifyDto`].
#[derive(Debug, Serialize)]
pub struct HoldoutDto {
    /// Where the held-out part begins (RFC 3339).
    pub from: String,
    /// Loop samples held out, and of those with a good measurement.
    pub samples: usize,
    /// See `samples`.
    pub measured: usize,
    /// Identified before `from`, scored after it.
    pub identified: ModelCheckDto,
    /// It passes the loop's model checks.
    pub passed_checks: bool,
    /// The model in use (`in_use` above), scored after `from` (`null` when no prediction could
    /// be checked). It may itself have been identified online on that part: the comparison is
    /// then fair to it, not to the fit.
    pub in_use_prediction: Option<PredictionDto>,
}

/// `POST /api/v1/loops/{loop}/identify` (engineer): identifies the loop's model from its logged
/// history with a fresh identifier of the loop's settings, and checks it and the model in use on
/// that period. Unlike online, samples in MAN or saturated count too (a step test in MAN is
/// data). The model from the whole period is scored on the data it was fitted to, which
/// flatters it against the model in use; `holdout` compares the two on data the identification
/// did not see. Changes nothing; `PUT …/model` loads the result.
pub async fn identify(
    State(ctx): State<ApiContext>,
    _e: super::auth::Engineer,
    super::loops::LoopPath(id): super::loops::LoopPath,
    body: super::ApiJson<IdentifyBody>,
) -> Result<Response, ApiError> {
    use crate::control::batch;
    use crate::control::modes::LoopId;
    let c = &ctx.cfg.cascade;
    let (lc, period_s, tags, default_h) = match id {
        LoopId::Inner => (&c.inner, c.inner_period_s, ["inner.pv", "drive.applied"], 1),
        LoopId::Outer => (&c.outer, c.outer_period_s, ["outer.pv", "outer.u"], 8),
    };
    let b = body.0;
    // As a report: at most REPORT_MAX_SAMPLES control samples (7 d at 15 s) for either loop.
    let (from_ms, to_ms) =
        bounded_period(&ctx, b.from.as_deref(), b.to.as_deref(), default_h * 3_600_000, "an identification")?;
    // The settings in force now (β_min may have been changed), the model in use.
    let snap = ctx.runtime.snapshot.borrow().clone();
    let live = match id {
        LoopId::Inner => &snap.inner,
        LoopId::Outer => &snap.outer,
    };
    let mut rls = lc.rls;
    rls.beta_min = live.model.beta_min;
    let checks = live.model.checks;
    let horizon = live.tuning.n2;
    let series = queries::samples(&ctx.db, &tags, from_ms, to_ms).await.map_err(ApiError::history)?;
    let (Some(y), Some(u)) = (series.first(), series.get(1)) else {
        return Err(ApiError::internal("history read returned fewer series than asked"));
    };
    let s = lc.scaling;
    let y: Vec<(i64, f64)> = y.iter().map(|&(t, v)| (t, s.pv_to_pct(v))).collect();
    let u: Vec<(i64, f64)> = u.iter().map(|&(t, v)| (t, s.out_to_pct(v))).collect();
    if u.is_empty() {
        return Err(ApiError::invalid("from", format!("no logged input (`{}`) in the period", tags[1])));
    }
    // A late sample is late by whole inner ticks (skipped ones): half an inner period of slack.
    let data = batch::from_log(&y, &u, period_s * 1000.0, c.inner_period_s * 500.0);
    let samples = data.iter().filter(|x| x.u_applied.is_finite()).count();
    let measured = data.iter().filter(|x| x.y.is_some()).count();
    if measured < IDENTIFY_MIN_SAMPLES {
        return Err(ApiError::invalid(
            "from",
            format!(
                "{measured} loop samples with a measurement in the period; identification needs at least {IDENTIFY_MIN_SAMPLES}"
            ),
        ));
    }
    let found = batch::identify(rls, checks, &data).map_err(|e| ApiError::internal(e.to_string()))?;
    let dto = |p: batch::Prediction| PredictionDto {
        horizon: p.horizon,
        count: p.count,
        rms_pct: p.rms,
        hold_rms_pct: p.hold_rms,
    };
    let score = |a: &[f64], b: &[f64], d: usize, on: &[batch::Sample]| {
        crate::control::Carima::new(a, b, d).ok().and_then(|m| batch::predict(&m, on, horizon)).map(dto)
    };
    let identified = ModelCheckDto {
        prediction: score(&found.a, &found.b, found.delay, &data),
        a: found.a,
        b: found.b,
        delay: found.delay,
        gain: found.gain,
    };
    let m = &live.model;
    let in_use = ModelCheckDto {
        prediction: score(&m.a, &m.b, m.delay, &data),
        a: m.a.clone(),
        b: m.b.clone(),
        delay: m.delay,
        gain: m.gain,
    };
    let holdout =
        batch::holdout(rls, checks, &data, horizon).map_err(|e| ApiError::internal(e.to_string()))?.map(|h| {
            let (fit, rest) = data.split_at(h.split);
            // One finite logged input per sample that is not a break (`batch::from_log`), and
            // the check starts at a measured sample: the split's time is that input's.
            let inputs = fit.iter().filter(|x| x.u_applied.is_finite()).count();
            let at = u.iter().filter(|p| p.1.is_finite()).nth(inputs).map_or(to_ms, |&(t, _)| t);
            HoldoutDto {
                from: rfc3339(at),
                samples: rest.iter().filter(|x| x.u_applied.is_finite()).count(),
                measured: rest.iter().filter(|x| x.y.is_some()).count(),
                identified: ModelCheckDto {
                    prediction: h.prediction.map(dto),
                    a: h.identified.a,
                    b: h.identified.b,
                    delay: h.identified.delay,
                    gain: h.identified.gain,
                },
                passed_checks: h.identified.passed_checks,
                in_use_prediction: score(&m.a, &m.b, m.delay, rest),
            }
        });
    Ok(Json(IdentifyDto {
        r#loop: if id == LoopId::Inner { "inner" } else { "outer" },
        from: rfc3339(from_ms),
        to: rfc3339(to_ms),
        samples,
        measured,
        identified,
        passed_checks: found.passed_checks,
        rejection: found.rejection,
        forgetting_factor: found.forgetting_factor,
        updates: found.updates,
        in_use,
        holdout,
    })
    .into_response())
}
