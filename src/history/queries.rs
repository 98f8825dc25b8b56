//! Read queries (trend with server-side downsampling, events, state) and the user/session rows.

use super::{Db, EventRecord, HistoryError};
use serde::Serialize;
use sqlx::{Row, SqliteConnection};

/// One trend point: bucket start and the mean, min and max of the samples in it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Point {
    /// Bucket start (ms since the Unix epoch); the range's start for the first bucket of one
    /// that begins inside a rollup row.
    pub t_ms: i64,
    /// Mean.
    pub mean: f64,
    /// Smallest sample.
    pub min: f64,
    /// Largest sample.
    pub max: f64,
}

/// Which table served a trend query (ordered from the finest to the coarsest).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Source {
    /// Raw samples.
    Raw,
    /// One-minute rollups.
    Rollup1m,
    /// One-hour rollups.
    Rollup1h,
}

impl Source {
    /// The table, and the width of one of its rows (ms; 0 for raw samples).
    fn table(self) -> (&'static str, i64) {
        match self {
            Source::Raw => ("samples", 0),
            Source::Rollup1m => ("samples_1m", 60_000),
            Source::Rollup1h => ("samples_1h", 3_600_000),
        }
    }

    fn coarser(self) -> Option<Source> {
        match self {
            Source::Raw => Some(Source::Rollup1m),
            Source::Rollup1m => Some(Source::Rollup1h),
            Source::Rollup1h => None,
        }
    }
}

/// The first time `tag` has a row in `source`'s table (a seek on its primary key).
async fn first_row(conn: &mut SqliteConnection, source: Source, tag: &str) -> Result<Option<i64>, HistoryError> {
    let sql = format!("SELECT min(t_ms) FROM {} WHERE tag = ?", source.table().0);
    Ok(sqlx::query_scalar(&sql).bind(tag).fetch_one(&mut *conn).await?)
}

/// Trend of one tag between `from_ms` and `to_ms` in at most `max_points` buckets (min/max kept
/// per bucket, so no spike is lost to downsampling).
///
/// The source table is the finest whose row count for the range stays within 20 × `max_points`,
/// so a week of data never scans its raw rows (only those of the two partial rollup rows at its
/// ends, below), unless retention has already deleted the start of the
/// range from it and a coarser table goes back further (raw samples go first, then the 1-min
/// rollups): an old period is shown from the rollups rather than empty.
///
/// A rollup row covers `[t, t + width)`. The rows wholly inside the range are used, and the two
/// partial ones at its ends are made up from the raw samples when the raw table still holds
/// every sample of that row (as many as the row counts), so a point holds exactly the samples
/// in `[from_ms, to_ms)`; a partial row whose raw samples retention has begun to delete counts
/// whole (the first bucket may then hold up to a row's width of samples before `from_ms`, the
/// last up to one after `to_ms`).
///
/// Read in one transaction: retention or a batch committed meanwhile does not change the table
/// chosen under the query, nor one tag of [`trends`] against another.
///
/// From the rollups, buckets are whole rows on the rollup's grid (their width a multiple of the
/// row's): a row's samples are all in the bucket stamped with its time, never in one that began
/// up to a bucket earlier.
pub async fn trend(
    db: &Db,
    tag: &str,
    from_ms: i64,
    to_ms: i64,
    max_points: u32,
    sample_period_ms: i64,
) -> Result<(Source, Vec<Point>), HistoryError> {
    let mut tx = db.reader.begin().await?;
    let source = trend_source(&mut tx, tag, from_ms, to_ms, max_points, sample_period_ms).await?;
    let points = trend_in(&mut tx, tag, source, from_ms, to_ms, max_points).await?;
    tx.rollback().await?;
    Ok((source, points))
}

/// [`trend`] of each of `tags`, all from one table: the coarsest any of them needs, so their
/// points share bucket times (a chart of several tags lines them up; one tag kept raw and
/// another from the rollups, near the raw retention's edge, would not).
pub async fn trends(
    db: &Db,
    tags: &[&str],
    from_ms: i64,
    to_ms: i64,
    max_points: u32,
    sample_period_ms: i64,
) -> Result<Vec<(Source, Vec<Point>)>, HistoryError> {
    let mut tx = db.reader.begin().await?;
    let mut source = Source::Raw;
    for tag in tags {
        source = source.max(trend_source(&mut tx, tag, from_ms, to_ms, max_points, sample_period_ms).await?);
    }
    let mut out = Vec::with_capacity(tags.len());
    for tag in tags {
        out.push((source, trend_in(&mut tx, tag, source, from_ms, to_ms, max_points).await?));
    }
    tx.rollback().await?;
    Ok(out)
}

/// The table [`trend`] reads `tag` from: the finest within the budget, or, when that one starts
/// after `from_ms` (retention deleted the range's start from it), the finest coarser one that
/// starts there, or else the one that reaches back furthest.
async fn trend_source(
    conn: &mut SqliteConnection,
    tag: &str,
    from_ms: i64,
    to_ms: i64,
    max_points: u32,
    sample_period_ms: i64,
) -> Result<Source, HistoryError> {
    if to_ms <= from_ms {
        return Err(HistoryError::Invalid { field: "to", message: "must be after `from`".into() });
    }
    if max_points == 0 {
        return Err(HistoryError::Invalid { field: "max_points", message: "must be ≥ 1".into() });
    }
    let span = to_ms - from_ms;
    let budget = 20 * i64::from(max_points);
    let mut source = if span / sample_period_ms.max(1) <= budget {
        Source::Raw
    } else if span / 60_000 <= budget {
        Source::Rollup1m
    } else {
        Source::Rollup1h
    };
    // The chosen table and its first row; every coarser table is looked at while the chosen one
    // does not reach `from_ms` (the 1-min rollups may be cut where the raw samples are, the
    // 1-h ones reach further), and taken when it holds a row of its width before the one the
    // chosen table starts in (a rollup row's start is its width aligned).
    let mut first = first_row(conn, source, tag).await?;
    let mut next = source.coarser();
    while let Some(coarser) = next {
        if first.is_some_and(|f| f <= from_ms) {
            break;
        }
        let w = coarser.table().1;
        let coarser_first = first_row(conn, coarser, tag).await?;
        let earlier = match (first, coarser_first) {
            (_, None) => false,
            (None, Some(_)) => true,
            (Some(f), Some(c)) => c < f.div_euclid(w) * w,
        };
        if earlier {
            source = coarser;
            first = coarser_first;
        }
        next = coarser.coarser();
    }
    Ok(source)
}

/// Whether the raw table holds every sample of `tag`'s row `[row_ms, row_ms + w)` of `table`
/// (none deleted by retention): as many raw samples as the row counts. Two bounded seeks.
async fn raw_holds_row(
    conn: &mut SqliteConnection,
    table: &str,
    tag: &str,
    row_ms: i64,
    w: i64,
) -> Result<bool, HistoryError> {
    let sql = format!(
        "SELECT (SELECT count(*) FROM samples WHERE tag = ?1 AND t_ms >= ?2 AND t_ms < ?3), \
                (SELECT coalesce(sum(n), 0) FROM {table} WHERE tag = ?1 AND t_ms = ?2)"
    );
    let (raw, rolled): (i64, i64) =
        sqlx::query_as(&sql).bind(tag).bind(row_ms).bind(row_ms + w).fetch_one(&mut *conn).await?;
    Ok(raw >= rolled)
}

/// The points of `tag` in `[from_ms, to_ms)` from `source`.
async fn trend_in(
    conn: &mut SqliteConnection,
    tag: &str,
    source: Source,
    from_ms: i64,
    to_ms: i64,
    max_points: u32,
) -> Result<Vec<Point>, HistoryError> {
    let span = to_ms - from_ms;
    let per_point = |span: i64| ((span + i64::from(max_points) - 1) / i64::from(max_points)).max(1);
    // Buckets from `origin`, `bucket` wide. On a rollup, on its grid from the row `from_ms` is
    // in, whole rows each, as many as fit in `max_points` over `[origin, to_ms)` (everything
    // counted starts before `to_ms`).
    let (origin, bucket) = match source.table().1 {
        0 => (from_ms, per_point(span)),
        w => {
            let origin = from_ms.div_euclid(w) * w;
            let n = per_point(to_ms - origin);
            (origin, (n + w - 1) / w * w)
        }
    };
    let rows = if source == Source::Raw {
        sqlx::query(
            "SELECT (t_ms - ?1) / ?2 AS b, avg(value), min(value), max(value) FROM samples \
             WHERE tag = ?3 AND t_ms >= ?1 AND t_ms < ?4 GROUP BY b ORDER BY b",
        )
        .bind(from_ms)
        .bind(bucket)
        .bind(tag)
        .bind(to_ms)
        .fetch_all(&mut *conn)
        .await?
    } else {
        let (table, w) = source.table();
        // The rollup rows used: [lo, hi). A partial row at an end whose samples the raw table
        // still holds all of is made up from them.
        let floor = |t: i64| t.div_euclid(w) * w;
        let ceil = |t: i64| floor(t) + if t.rem_euclid(w) == 0 { 0 } else { w };
        let lo = if from_ms == floor(from_ms) || raw_holds_row(conn, table, tag, floor(from_ms), w).await? {
            ceil(from_ms)
        } else {
            floor(from_ms)
        };
        let hi = if to_ms == floor(to_ms) || raw_holds_row(conn, table, tag, floor(to_ms), w).await? {
            floor(to_ms)
        } else {
            ceil(to_ms)
        };
        // Both ends inside one rollup row: no row is whole, all of it from the raw samples.
        let (lo, hi) = if lo < hi { (lo, hi) } else { (to_ms, to_ms) };
        // The raw samples before the first whole row and from the end of the last: two bounded
        // seeks on the primary key, never a scan of the whole range.
        let sql = format!(
            "SELECT b, sum(s) / sum(n), min(mn), max(mx) FROM ( \
               SELECT (t_ms - ?9) / ?2 AS b, vsum AS s, n, vmin AS mn, vmax AS mx FROM {table} \
                 WHERE tag = ?3 AND t_ms >= ?5 AND t_ms < ?6 \
               UNION ALL \
               SELECT (t_ms - ?9) / ?2 AS b, value, 1, value, value FROM samples \
                 WHERE tag = ?3 AND t_ms >= ?1 AND t_ms < ?7 \
               UNION ALL \
               SELECT (t_ms - ?9) / ?2 AS b, value, 1, value, value FROM samples \
                 WHERE tag = ?3 AND t_ms >= ?8 AND t_ms < ?4 \
             ) GROUP BY b ORDER BY b"
        );
        sqlx::query(&sql)
            .bind(from_ms)
            .bind(bucket)
            .bind(tag)
            .bind(to_ms)
            .bind(lo)
            .bind(hi)
            .bind(lo.min(to_ms))
            .bind(hi.max(from_ms))
            .bind(origin)
            .fetch_all(&mut *conn)
            .await?
    };
    let mut out = Vec::with_capacity(rows.len());
    for r in rows {
        let b: i64 = r.try_get(0)?;
        let t_ms = (origin + b * bucket).max(from_ms);
        out.push(Point { t_ms, mean: r.try_get(1)?, min: r.try_get(2)?, max: r.try_get(3)? });
    }
    Ok(out)
}

/// Raw samples of each of `tags` in `[from_ms, to_ms)`, in time order, read in one transaction
/// so that they are one snapshot (a batch the writer commits meanwhile is in all or none).
pub async fn samples(db: &Db, tags: &[&str], from_ms: i64, to_ms: i64) -> Result<Vec<Vec<(i64, f64)>>, HistoryError> {
    let mut tx = db.reader.begin().await?;
    let mut out = Vec::with_capacity(tags.len());
    for tag in tags {
        let rows =
            sqlx::query("SELECT t_ms, value FROM samples WHERE tag = ?1 AND t_ms >= ?2 AND t_ms < ?3 ORDER BY t_ms")
                .bind(tag)
                .bind(from_ms)
                .bind(to_ms)
                .fetch_all(&mut *tx)
                .await?;
        out.push(
            rows.into_iter().map(|r| Ok((r.try_get(0)?, r.try_get(1)?))).collect::<Result<Vec<_>, HistoryError>>()?,
        );
    }
    tx.rollback().await?;
    Ok(out)
}

/// Events in `[from_ms, to_ms)` per kind: `(kind, count, of which rejected)`, by kind.
pub async fn event_counts(db: &Db, from_ms: i64, to_ms: i64) -> Result<Vec<(String, i64, i64)>, HistoryError> {
    let rows = sqlx::query(
        "SELECT kind, count(*), coalesce(sum(result LIKE 'rejected%'), 0) FROM events \
         WHERE t_ms >= ?1 AND t_ms < ?2 GROUP BY kind ORDER BY kind",
    )
    .bind(from_ms)
    .bind(to_ms)
    .fetch_all(&db.reader)
    .await?;
    rows.into_iter().map(|r| Ok((r.try_get(0)?, r.try_get(1)?, r.try_get(2)?))).collect()
}

/// When the control task started (its [`super::STARTED`] events) in `[from_ms, to_ms)`, oldest
/// first.
pub async fn starts(db: &Db, from_ms: i64, to_ms: i64) -> Result<Vec<i64>, HistoryError> {
    let rows = sqlx::query(
        "SELECT t_ms FROM events WHERE kind = 'system' AND message = ?3 AND t_ms >= ?1 AND t_ms < ?2 ORDER BY t_ms",
    )
    .bind(from_ms)
    .bind(to_ms)
    .bind(super::STARTED)
    .fetch_all(&db.reader)
    .await?;
    rows.into_iter().map(|r| Ok(r.try_get(0)?)).collect()
}

/// Which events [`events`] returns: `since_ms ≤ t ≤ until_ms`, of the given kinds (all when
/// empty), at most `limit`: the oldest first, or with `newest_first` the newest `limit`, newest
/// first. With `after`, only those that come after that event in the chosen order: events are
/// ordered by `(t_ms, id)`, so a client paging with the last event it got as `after` sees each
/// event once, even when many share a millisecond (of those stored when it paged: one stored
/// later with an earlier time lands behind its cursor). With `after_id`, those stored after that
/// event, ordered by `id`: the order they were written in (one writer), so a client following the
/// log as it grows sees each event once, whatever time it carries.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EventFilter<'a> {
    /// From (ms, inclusive).
    pub since_ms: i64,
    /// To (ms, inclusive).
    pub until_ms: i64,
    /// Kinds; empty: every kind.
    pub kinds: &'a [&'a str],
    /// Most rows.
    pub limit: u32,
    /// Newest first.
    pub newest_first: bool,
    /// The `(t_ms, id)` of the event to continue after (a page's last event).
    pub after: Option<(i64, i64)>,
    /// The `id` of the event to continue after in the order events were stored (oldest first
    /// only; not with `after`).
    pub after_id: Option<i64>,
    /// `Some(true)`: only refusals (a `result` beginning `rejected`); `Some(false)`: none of
    /// them; `None`: both.
    pub rejected: Option<bool>,
}

/// The time and kind of event `id`, if there is one.
pub async fn event_time(db: &Db, id: i64) -> Result<Option<(i64, String)>, HistoryError> {
    Ok(sqlx::query_as("SELECT t_ms, kind FROM events WHERE id = ?1").bind(id).fetch_optional(&db.reader).await?)
}

/// The statement of [`events`] for `filter`, and its kinds parameter (`?3`).
fn events_sql(filter: &EventFilter<'_>) -> (String, Option<String>) {
    // The kinds as one comma-separated parameter: `,a,b,` contains `,kind,`. One kind:
    // `kind = ?`, so the (kind, t_ms) index serves it, except in storing order (`after_id`):
    // there the rowid is the index to follow, and `+kind` keeps the planner off the kind index
    // (which would sort every event of the kind on each poll).
    let (kinds, kind_clause) = match filter.kinds {
        [] => (None, "?3 IS NULL"),
        [one] if filter.after_id.is_some() => (Some(one.to_string()), "+kind = ?3"),
        [one] => (Some(one.to_string()), "kind = ?3"),
        many => (Some(format!(",{},", many.join(","))), "instr(?3, ',' || kind || ',') > 0"),
    };
    // `(t_ms, id)` is the key of the time index (the id is the rowid); the range starts at the
    // cursor's time (`events` narrows `?1` or `?2` to it), so the cursor is a seek.
    let after_clause = match (filter.after, filter.newest_first) {
        (None, _) => "?5 IS NULL AND ?6 IS NULL",
        (Some(_), false) => "(t_ms, id) > (?5, ?6)",
        (Some(_), true) => "(t_ms, id) < (?5, ?6)",
    };
    // By `id` (the rowid), the order of storing: a seek on the rowid, the time range only
    // filtering (`+t_ms`: not the time index, whose order would need a sort).
    let (time_clause, id_clause, order) = match (filter.after_id, filter.newest_first) {
        (Some(_), _) => ("+t_ms >= ?1 AND +t_ms <= ?2", "id > ?7", "id"),
        (None, true) => ("t_ms >= ?1 AND t_ms <= ?2", "?7 IS NULL", "t_ms DESC, id DESC"),
        (None, false) => ("t_ms >= ?1 AND t_ms <= ?2", "?7 IS NULL", "t_ms, id"),
    };
    let sql = format!(
        "SELECT id, t_ms, kind, user, action, old, new, result, message FROM events \
         WHERE {time_clause} AND {kind_clause} AND {after_clause} AND {id_clause} \
           AND (?8 IS NULL OR (coalesce(result, '') LIKE 'rejected%') = ?8) \
         ORDER BY {order} LIMIT ?4"
    );
    (sql, kinds)
}

/// The time range of [`events`]: `filter`'s, starting (oldest first) or ending (newest first)
/// at the cursor's time, so the index seeks to the cursor instead of reading what lies before.
fn events_range(filter: &EventFilter<'_>) -> (i64, i64) {
    match (filter.after, filter.newest_first) {
        (Some((t, _)), false) => (filter.since_ms.max(t), filter.until_ms),
        (Some((t, _)), true) => (filter.since_ms, filter.until_ms.min(t)),
        (None, _) => (filter.since_ms, filter.until_ms),
    }
}

/// Events as `filter` says.
pub async fn events(db: &Db, filter: EventFilter<'_>) -> Result<Vec<EventRecord>, HistoryError> {
    let (sql, kinds) = events_sql(&filter);
    let (since_ms, until_ms) = events_range(&filter);
    let rows = sqlx::query(&sql)
        .bind(since_ms)
        .bind(until_ms)
        .bind(kinds)
        .bind(i64::from(filter.limit))
        .bind(filter.after.map(|a| a.0))
        .bind(filter.after.map(|a| a.1))
        .bind(filter.after_id)
        .bind(filter.rejected)
        .fetch_all(&db.reader)
        .await?;
    rows.into_iter()
        .map(|r| {
            Ok(EventRecord {
                id: r.try_get(0)?,
                t_ms: r.try_get(1)?,
                kind: r.try_get(2)?,
                user: r.try_get(3)?,
                action: r.try_get(4)?,
                old: r.try_get(5)?,
                new: r.try_get(6)?,
                result: r.try_get(7)?,
                message: r.try_get(8)?,
            })
        })
        .collect()
}

/// Rows in the raw sample table (tests, metrics).
pub async fn sample_count(db: &Db, tag: Option<&str>) -> Result<i64, HistoryError> {
    Ok(sqlx::query_scalar("SELECT count(*) FROM samples WHERE ?1 IS NULL OR tag = ?1")
        .bind(tag)
        .fetch_one(&db.reader)
        .await?)
}

/// The persisted control state, if any: `(t_ms, json)`.
pub async fn load_state(db: &Db) -> Result<Option<(i64, String)>, HistoryError> {
    let row = sqlx::query("SELECT t_ms, json FROM control_state WHERE id = 1").fetch_optional(&db.writer).await?;
    row.map(|r| Ok((r.try_get(0)?, r.try_get(1)?))).transpose()
}

/// SQL of [`latest_time`]. `samples` is keyed (tag, t_ms), so a plain `max(t_ms)` reads every
/// row (a month of raw samples: millions). The tags are walked by skip-scan instead (the next
/// tag: one seek) and each tag's newest time is one seek: a few dozen seeks for any history,
/// whatever tags it holds.
const LATEST_TIME: &str = "WITH RECURSIVE tags(tag) AS ( \
        SELECT min(tag) FROM samples \
        UNION ALL SELECT (SELECT min(tag) FROM samples WHERE tag > tags.tag) FROM tags WHERE tag IS NOT NULL) \
    SELECT max(t) FROM ( \
        SELECT (SELECT max(t_ms) FROM samples WHERE samples.tag = tags.tag) AS t FROM tags WHERE tag IS NOT NULL \
        UNION ALL SELECT max(t_ms) FROM events UNION ALL SELECT max(t_ms) FROM control_state)";

/// The newest time stored anywhere (ms), to continue line time after a restart.
pub async fn latest_time(db: &Db) -> Result<Option<i64>, HistoryError> {
    let t: Option<i64> = sqlx::query_scalar(LATEST_TIME).fetch_one(&db.writer).await?;
    Ok(t)
}

/// A user row.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct UserRow {
    /// Name.
    pub name: String,
    /// Role name.
    pub role: String,
    /// PHC string of the password hash.
    pub hash: String,
}

/// SQL: there is an admin other than the user `?1`.
const ANOTHER_ADMIN: &str = "EXISTS (SELECT 1 FROM users WHERE role = 'admin' AND name != ?1)";

/// Inserts or replaces a user, ending their sessions (a new password or role). Refused
/// (`Ok(false)`, nothing changed) when it would take the admin role from the last admin.
pub async fn put_user(db: &Db, name: &str, role: &str, hash: &str, now_ms: i64) -> Result<bool, HistoryError> {
    let mut tx = db.writer.begin().await?;
    // One statement decides, so two admins demoting each other cannot both succeed.
    let done = sqlx::query(&format!(
        "INSERT INTO users (name, role, hash, created_ms) VALUES (?1, ?2, ?3, ?4) \
         ON CONFLICT (name) DO UPDATE SET role = excluded.role, hash = excluded.hash \
         WHERE excluded.role = 'admin' OR users.role != 'admin' OR {ANOTHER_ADMIN}"
    ))
    .bind(name)
    .bind(role)
    .bind(hash)
    .bind(now_ms)
    .execute(&mut *tx)
    .await?
    .rows_affected()
        == 1;
    if done {
        sqlx::query("DELETE FROM sessions WHERE user = ?").bind(name).execute(&mut *tx).await?;
    }
    tx.commit().await?;
    Ok(done)
}

/// What [`delete_user`] did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Deleted {
    /// The user and their sessions are gone.
    Yes,
    /// No such user.
    NotFound,
    /// Refused: the last admin.
    LastAdmin,
}

/// Deletes a user and their sessions, unless it is the last admin.
pub async fn delete_user(db: &Db, name: &str) -> Result<Deleted, HistoryError> {
    // Each transaction here writes first: a deferred one that read first could not wait for
    // the write lock (SQLITE_BUSY at once when another process writes).
    let mut tx = db.writer.begin().await?;
    let n = sqlx::query(&format!("DELETE FROM users WHERE name = ?1 AND (role != 'admin' OR {ANOTHER_ADMIN})"))
        .bind(name)
        .execute(&mut *tx)
        .await?
        .rows_affected();
    if n == 0 {
        let exists: Option<String> =
            sqlx::query_scalar("SELECT role FROM users WHERE name = ?").bind(name).fetch_optional(&mut *tx).await?;
        return Ok(if exists.is_some() { Deleted::LastAdmin } else { Deleted::NotFound });
    }
    sqlx::query("DELETE FROM sessions WHERE user = ?").bind(name).execute(&mut *tx).await?;
    tx.commit().await?;
    Ok(Deleted::Yes)
}

/// Replaces a user's password hash `old` (the one the current password was checked against)
/// by `new` and ends their sessions except `keep` (the session that asked). Refused (`false`,
/// nothing changed) when the hash is no longer `old` (an admin reset it meanwhile) or the
/// session `keep` has ended.
pub async fn set_password(db: &Db, name: &str, old: &str, new: &str, keep: &str) -> Result<bool, HistoryError> {
    let mut tx = db.writer.begin().await?;
    let n = sqlx::query(
        "UPDATE users SET hash = ?1 WHERE name = ?2 AND hash = ?3 \
         AND EXISTS (SELECT 1 FROM sessions WHERE token_hash = ?4 AND user = ?2)",
    )
    .bind(new)
    .bind(name)
    .bind(old)
    .bind(keep)
    .execute(&mut *tx)
    .await?
    .rows_affected();
    if n != 1 {
        return Ok(false);
    }
    sqlx::query("DELETE FROM sessions WHERE user = ? AND token_hash != ?")
        .bind(name)
        .bind(keep)
        .execute(&mut *tx)
        .await?;
    tx.commit().await?;
    Ok(true)
}

/// A user as an admin sees them.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct UserInfo {
    /// Name.
    pub name: String,
    /// Role name.
    pub role: String,
    /// Created (ms).
    pub created_ms: i64,
    /// Live sessions.
    pub sessions: i64,
}

/// Every user, by name, with their live sessions at `now_ms`.
pub async fn users(db: &Db, now_ms: i64) -> Result<Vec<UserInfo>, HistoryError> {
    let rows = sqlx::query(
        "SELECT u.name, u.role, u.created_ms, \
         (SELECT count(*) FROM sessions s WHERE s.user = u.name AND s.expires_ms > ?) \
         FROM users u ORDER BY u.name",
    )
    .bind(now_ms)
    .fetch_all(&db.reader)
    .await?;
    rows.iter()
        .map(|r| {
            Ok(UserInfo {
                name: r.try_get(0)?,
                role: r.try_get(1)?,
                created_ms: r.try_get(2)?,
                sessions: r.try_get(3)?,
            })
        })
        .collect()
}

/// A user by name.
pub async fn user(db: &Db, name: &str) -> Result<Option<UserRow>, HistoryError> {
    let row =
        sqlx::query("SELECT name, role, hash FROM users WHERE name = ?").bind(name).fetch_optional(&db.auth).await?;
    row.map(|r| Ok(UserRow { name: r.try_get(0)?, role: r.try_get(1)?, hash: r.try_get(2)? })).transpose()
}

/// Number of users.
pub async fn user_count(db: &Db) -> Result<i64, HistoryError> {
    Ok(sqlx::query_scalar("SELECT count(*) FROM users").fetch_one(&db.writer).await?)
}

/// Creates the user `admin` with role admin, in one statement, only if there is no admin and
/// no user of that name: `true` if it did. (A `filmline user add` or another server between a
/// caller's look and this cannot be overwritten.)
pub async fn create_first_admin(db: &Db, hash: &str, now_ms: i64) -> Result<bool, HistoryError> {
    let n = sqlx::query(
        "INSERT INTO users (name, role, hash, created_ms) SELECT 'admin', 'admin', ?1, ?2 \
         WHERE NOT EXISTS (SELECT 1 FROM users WHERE role = 'admin') ON CONFLICT (name) DO NOTHING",
    )
    .bind(hash)
    .bind(now_ms)
    .execute(&db.writer)
    .await?
    .rows_affected();
    Ok(n == 1)
}

/// Number of admins.
pub async fn admin_count(db: &Db) -> Result<i64, HistoryError> {
    Ok(sqlx::query_scalar("SELECT count(*) FROM users WHERE role = 'admin'").fetch_one(&db.writer).await?)
}

/// Stores a session for `user` only if their stored hash is still `verified_hash`, the one the
/// login checked: an admin's reset, role change or deletion meanwhile wins (`Ok(false)`,
/// nothing stored). The session takes the role stored with that hash.
pub async fn put_session(
    db: &Db,
    token_hash: &str,
    user: &str,
    verified_hash: &str,
    expires_ms: i64,
    now_ms: i64,
) -> Result<bool, HistoryError> {
    let mut tx = db.writer.begin().await?;
    // Sessions expired by now go with each login, so the table holds the live ones (and those
    // since the last login), not every login ever.
    sqlx::query("DELETE FROM sessions WHERE expires_ms <= ?").bind(now_ms).execute(&mut *tx).await?;
    let n = sqlx::query(
        "INSERT INTO sessions (token_hash, user, role, expires_ms) \
         SELECT ?1, name, role, ?2 FROM users WHERE name = ?3 AND hash = ?4",
    )
    .bind(token_hash)
    .bind(expires_ms)
    .bind(user)
    .bind(verified_hash)
    .execute(&mut *tx)
    .await?
    .rows_affected();
    tx.commit().await?;
    Ok(n == 1)
}

/// A live session: `(user, role, expires_ms)`.
pub async fn session(db: &Db, token_hash: &str, now_ms: i64) -> Result<Option<(String, String, i64)>, HistoryError> {
    // The role comes from the user row, so a changed role applies to live sessions at once.
    let row = sqlx::query(
        "SELECT s.user, u.role, s.expires_ms FROM sessions s JOIN users u ON u.name = s.user \
         WHERE s.token_hash = ? AND s.expires_ms > ?",
    )
    .bind(token_hash)
    .bind(now_ms)
    .fetch_optional(&db.auth)
    .await?;
    row.map(|r| Ok((r.try_get(0)?, r.try_get(1)?, r.try_get(2)?))).transpose()
}

/// Ends a session.
pub async fn delete_session(db: &Db, token_hash: &str) -> Result<(), HistoryError> {
    sqlx::query("DELETE FROM sessions WHERE token_hash = ?").bind(token_hash).execute(&db.writer).await?;
    Ok(())
}

/// A product grade as stored (see `migrations/0002_grades.sql`).
#[derive(Debug, Clone, PartialEq)]
pub struct GradeRow {
    /// Name (the key).
    pub name: String,
    /// Thin-film setpoint (µm).
    pub thin_um: f64,
    /// Thick-sheet setpoint (µm).
    pub thick_um: f64,
    /// Thin-film ramp rate (µm/min); `None`: at once.
    pub ramp_um_per_min: Option<f64>,
    /// What it is.
    pub description: String,
    /// Who saved it last.
    pub updated_by: String,
    /// When (ms, line time).
    pub updated_ms: i64,
}

fn grade_row(r: &sqlx::sqlite::SqliteRow) -> Result<GradeRow, HistoryError> {
    Ok(GradeRow {
        name: r.try_get(0)?,
        thin_um: r.try_get(1)?,
        thick_um: r.try_get(2)?,
        ramp_um_per_min: r.try_get(3)?,
        description: r.try_get(4)?,
        updated_by: r.try_get(5)?,
        updated_ms: r.try_get(6)?,
    })
}

const GRADE_COLUMNS: &str = "name, thin_um, thick_um, ramp_um_per_min, description, updated_by, updated_ms";

/// Every grade, by name.
pub async fn grades(db: &Db) -> Result<Vec<GradeRow>, HistoryError> {
    let rows = sqlx::query(&format!("SELECT {GRADE_COLUMNS} FROM grades ORDER BY name")).fetch_all(&db.reader).await?;
    rows.iter().map(grade_row).collect()
}

/// A grade by name.
pub async fn grade(db: &Db, name: &str) -> Result<Option<GradeRow>, HistoryError> {
    let row = sqlx::query(&format!("SELECT {GRADE_COLUMNS} FROM grades WHERE name = ?"))
        .bind(name)
        .fetch_optional(&db.reader)
        .await?;
    row.as_ref().map(grade_row).transpose()
}

/// Inserts or replaces a grade; returns the one it replaced, if any (for the audit trail).
pub async fn put_grade(db: &Db, g: &GradeRow) -> Result<Option<GradeRow>, HistoryError> {
    let mut tx = db.writer.begin().await?;
    // Written first (see `delete_user`): the old row is read back from the statement itself.
    let old = sqlx::query(&format!("DELETE FROM grades WHERE name = ? RETURNING {GRADE_COLUMNS}"))
        .bind(&g.name)
        .fetch_optional(&mut *tx)
        .await?;
    let old = old.as_ref().map(grade_row).transpose()?;
    sqlx::query(&format!("INSERT INTO grades ({GRADE_COLUMNS}) VALUES (?, ?, ?, ?, ?, ?, ?)"))
        .bind(&g.name)
        .bind(g.thin_um)
        .bind(g.thick_um)
        .bind(g.ramp_um_per_min)
        .bind(&g.description)
        .bind(&g.updated_by)
        .bind(g.updated_ms)
        .execute(&mut *tx)
        .await?;
    tx.commit().await?;
    Ok(old)
}

/// Deletes a grade; returns it, or `None` when there was none.
pub async fn delete_grade(db: &Db, name: &str) -> Result<Option<GradeRow>, HistoryError> {
    let row = sqlx::query(&format!("DELETE FROM grades WHERE name = ? RETURNING {GRADE_COLUMNS}"))
        .bind(name)
        .fetch_optional(&db.writer)
        .await?;
    row.as_ref().map(grade_row).transpose()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn filter<'a>(kinds: &'a [&'a str]) -> EventFilter<'a> {
        EventFilter {
            since_ms: i64::MIN,
            until_ms: i64::MAX,
            kinds,
            limit: 100,
            newest_first: false,
            after: None,
            after_id: None,
            rejected: None,
        }
    }

    /// A page after a cursor reads from the cursor's time on (oldest first) or up to it (newest
    /// first): the time index seeks there instead of reading every event before it.
    #[test]
    fn a_cursor_bounds_the_time_range_at_its_time() {
        let f = EventFilter { after: Some((5_000, 7)), ..filter(&[]) };
        assert_eq!(events_range(&f), (5_000, i64::MAX));
        assert_eq!(events_range(&EventFilter { newest_first: true, ..f }), (i64::MIN, 5_000));
        // A range of the caller's own that is narrower stays.
        assert_eq!(events_range(&EventFilter { since_ms: 9_000, ..f }), (9_000, i64::MAX));
        assert_eq!(events_range(&filter(&[])), (i64::MIN, i64::MAX));
    }

    /// Following the log in storing order (`after_id`) of one kind seeks on the rowid, not the
    /// kind index with every event of the kind sorted on each poll.
    #[tokio::test]
    async fn following_one_kind_in_storing_order_seeks_on_the_rowid() {
        let dir = std::env::temp_dir().join(format!("filmline-events-plan-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let db = Db::open(&dir.join("h.sqlite")).await.unwrap();
        for kinds in [&["note"][..], &[], &["note", "alarm"]] {
            let f = EventFilter { after_id: Some(10), ..filter(kinds) };
            let (sql, k) = events_sql(&f);
            let (since, until) = events_range(&f);
            let plan: Vec<(i64, i64, i64, String)> = sqlx::query_as(&format!("EXPLAIN QUERY PLAN {sql}"))
                .bind(since)
                .bind(until)
                .bind(k)
                .bind(100_i64)
                .bind(None::<i64>)
                .bind(None::<i64>)
                .bind(10_i64)
                .fetch_all(&db.reader)
                .await
                .unwrap();
            let text: Vec<&str> = plan.iter().map(|r| r.3.as_str()).collect();
            assert!(text.iter().any(|d| d.contains("USING INTEGER PRIMARY KEY (rowid>?)")), "{kinds:?}: {text:?}");
            assert!(!text.iter().any(|d| d.contains("TEMP B-TREE")), "{kinds:?}: {text:?}");
        }
        db.close().await;
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// The control task's starts are found by their event, in the range asked, and nothing else.
    #[tokio::test]
    async fn starts_are_the_started_events_of_the_range() {
        let dir = std::env::temp_dir().join(format!("filmline-starts-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let db = Db::open(&dir.join("h.sqlite")).await.unwrap();
        for (t, kind, message) in [
            (3000, "system", super::super::STARTED),
            (1000, "system", super::super::STARTED),
            (2000, "system", "control task stopped"),
            (2500, "note", super::super::STARTED),
            (9000, "system", super::super::STARTED),
        ] {
            sqlx::query("INSERT INTO events (t_ms, kind, message) VALUES (?1, ?2, ?3)")
                .bind(t)
                .bind(kind)
                .bind(message)
                .execute(&db.writer)
                .await
                .unwrap();
        }
        assert_eq!(starts(&db, 0, 9000).await.unwrap(), [1000, 3000]);
        assert_eq!(starts(&db, 1001, 10_000).await.unwrap(), [3000, 9000]);
        assert_eq!(EventRecord::started(5).message, super::super::STARTED);
        db.close().await;
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// The newest time over samples (any tag, whichever is newest), events and the saved state.
    /// (Its speed, seeks instead of a scan, is in `cargo bench --bench report`: SQLite's plan says
    /// SEARCH for the scan too.)
    #[tokio::test]
    async fn latest_time_is_the_newest_of_any_tag_event_or_state() {
        let dir = std::env::temp_dir().join(format!("filmline-latest-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let db = Db::open(&dir.join("h.sqlite")).await.unwrap();
        assert_eq!(latest_time(&db).await.unwrap(), None);
        let exec = |sql: &'static str| {
            let w = db.writer.clone();
            async move { sqlx::query(sql).execute(&w).await.unwrap() }
        };
        exec("INSERT INTO samples VALUES ('a', 1000, 1), ('a', 5000, 1), ('m', 7000, 1), ('z', 2000, 1)").await;
        assert_eq!(latest_time(&db).await.unwrap(), Some(7000));
        exec("INSERT INTO samples VALUES ('z', 9000, 1)").await;
        assert_eq!(latest_time(&db).await.unwrap(), Some(9000));
        exec("INSERT INTO events (t_ms, kind, message) VALUES (12000, 'system', 'x')").await;
        assert_eq!(latest_time(&db).await.unwrap(), Some(12000));
        exec("INSERT INTO control_state VALUES (1, 15000, '{}')").await;
        assert_eq!(latest_time(&db).await.unwrap(), Some(15000));
        db.close().await;
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// Bulk reads holding every connection of the read pool (four long trends or reports) do
    /// not hold up authentication: session lookups have connections of their own.
    #[tokio::test]
    async fn a_session_lookup_does_not_wait_for_the_read_pool() {
        let dir = std::env::temp_dir().join(format!("filmline-auth-pool-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let db = Db::open(&dir.join("h.sqlite")).await.unwrap();
        assert!(put_user(&db, "otto", "operator", "h", 0).await.unwrap());
        assert!(put_session(&db, "tok", "otto", "h", 10_000, 0).await.unwrap());
        let mut held = Vec::new();
        for _ in 0..db.reader.options().get_max_connections() {
            held.push(db.reader.acquire().await.unwrap());
        }
        let found = tokio::time::timeout(std::time::Duration::from_secs(5), session(&db, "tok", 1)).await;
        assert_eq!(
            found.expect("the session lookup waited for the read pool").unwrap(),
            Some(("otto".into(), "operator".into(), 10_000))
        );
        let found = tokio::time::timeout(std::time::Duration::from_secs(5), user(&db, "otto")).await;
        assert_eq!(
            found.expect("the login lookup waited for the read pool").unwrap().map(|u| u.role),
            Some("operator".into())
        );
        drop(held);
        db.close().await;
        let _ = std::fs::remove_dir_all(&dir);
    }
}
