//! The writer task: drains the bounded channel into a bounded buffer and writes it in batches.
//! When a write fails the batch stays in the buffer and is retried with back-off; new records
//! keep queueing; if the buffer is full the oldest samples give way (events and state are kept
//! while any sample can be dropped instead: with none buffered an incoming sample is the one
//! dropped, an incoming event takes the oldest event's place), and every lost record is counted.
//!
//! Asked to stop, it writes what it holds; while the database stays unavailable it retries for
//! at most [`WriterConfig::stop_grace`] (an attempt under way then finishes: one busy timeout
//! more at worst), then gives up and counts what it held as lost.
//!
//! A sample is stored once per `(tag, t_ms)`: a second one for a time already stored (two
//! servers on one file, say) is not written, and counted as dropped, so the rollups count each
//! raw row exactly once. A value that is not a number is not stored either (the column
//! refuses NULL, which SQLite makes of NaN), and counted the same way.

use super::{Db, EventRecord, HistoryError, ROWS_PER_INSERT, Record};
use sqlx::SqliteConnection;
use std::collections::VecDeque;
use std::sync::atomic::Ordering;
use std::time::Duration;
use tokio::sync::{mpsc, watch};

/// Writer settings.
#[derive(Debug, Clone, Copy)]
pub struct WriterConfig {
    /// Records held while the database is unavailable.
    pub buffer_records: usize,
    /// Records per transaction at most.
    pub batch_records: usize,
    /// Raw samples older than this are deleted (days, line time); rollups are kept.
    pub retention_raw_days: f64,
    /// One-minute rollups older than this are deleted (days).
    pub retention_1m_days: f64,
    /// How long, once asked to stop, the writer keeps retrying an unavailable database.
    pub stop_grace: Duration,
}

impl Default for WriterConfig {
    fn default() -> Self {
        Self {
            buffer_records: 200_000,
            batch_records: 2_000,
            retention_raw_days: 30.0,
            retention_1m_days: 365.0,
            stop_grace: Duration::from_secs(10),
        }
    }
}

/// Runs until `shutdown` turns true (or its sender is dropped) and the channel is drained, or
/// the database stays unavailable for [`WriterConfig::stop_grace`] after that.
pub async fn run(db: Db, cfg: WriterConfig, mut rx: mpsc::Receiver<Record>, shutdown: watch::Receiver<bool>) {
    let mut buf: VecDeque<Record> = VecDeque::new();
    let mut backoff = Duration::from_millis(50);
    let mut last_retention_ms: Option<i64> = None;
    let mut stop = Stop { rx: shutdown, gone: false, give_up_at: None, grace: cfg.stop_grace };
    let health = db.health.clone();
    loop {
        if buf.is_empty() && !stop.asked() {
            tokio::select! {
                r = rx.recv() => match r {
                    Some(r) => push(&mut buf, r, &cfg, &db),
                    None => break,
                },
                _ = stop.changed() => {}
            }
        }
        if stop.asked() {
            // Nothing sent from now on is taken in (a sender's `try_send` fails, and it counts
            // the record), so what is drained below is all that was accepted.
            rx.close();
        }
        while let Ok(r) = rx.try_recv() {
            push(&mut buf, r, &cfg, &db);
        }
        publish_depth(&buf, &health);
        if buf.is_empty() {
            if stop.asked() {
                break;
            }
            continue;
        }
        let n = buf.len().min(cfg.batch_records);
        let newest = buf.range(..n).map(record_time).max().unwrap_or(0);
        match write_batch(&db, buf.range(..n)).await {
            Ok(not_stored) => {
                buf.drain(..n);
                publish_depth(&buf, &health);
                // Counted once: a record not stored whole is in `dropped`, not here.
                health.written.fetch_add((n as u64).saturating_sub(not_stored), Ordering::Relaxed);
                health.failing.store(false, Ordering::Relaxed);
                backoff = Duration::from_millis(50);
                // Retention once per hour of line time, measured on what was just written (a
                // pass that failed is tried again after the next batch).
                if last_retention_ms.is_none_or(|last| newest.saturating_sub(last) > 3_600_000) {
                    match retention(&db, &cfg, newest).await {
                        Ok(trimmed) => {
                            last_retention_ms = Some(newest);
                            if let Some(text) = trimmed.note(&cfg) {
                                push(&mut buf, Record::Event(EventRecord::system(newest, "system", text)), &cfg, &db);
                            }
                        }
                        Err(e) => {
                            if let Ok(mut s) = health.last_error.lock() {
                                *s = format!("retention: {e}");
                            }
                        }
                    }
                }
            }
            Err(e) => {
                health.failing.store(true, Ordering::Relaxed);
                if let Ok(mut s) = health.last_error.lock() {
                    *s = e.to_string();
                }
                let now = tokio::time::Instant::now();
                let mut wake = now + backoff;
                if stop.asked() {
                    let deadline = stop.give_up_at.unwrap_or(now);
                    if now >= deadline {
                        // Stopping and the database did not come back: give up, counting the loss.
                        health.count_dropped(buf.len() as u64);
                        break;
                    }
                    wake = wake.min(deadline);
                }
                tokio::select! {
                    _ = tokio::time::sleep_until(wake) => {}
                    _ = stop.changed() => {}
                }
                backoff = (backoff * 2).min(Duration::from_secs(5));
            }
        }
    }
    health.buffered.store(0, Ordering::Relaxed);
}

/// The stop request as the writer sees it: asked once the flag turns true or its sender is gone
/// (an owner dropped without stopping), with the time to give up from the moment first seen.
struct Stop {
    rx: watch::Receiver<bool>,
    gone: bool,
    give_up_at: Option<tokio::time::Instant>,
    grace: Duration,
}

impl Stop {
    fn asked(&mut self) -> bool {
        let asked = self.gone || *self.rx.borrow();
        if asked && self.give_up_at.is_none() {
            self.give_up_at = Some(tokio::time::Instant::now() + self.grace);
        }
        asked
    }

    /// Resolves on a change of the flag; never again once the sender is gone (a closed channel
    /// would otherwise wake every wait at once).
    async fn changed(&mut self) {
        if self.gone {
            return std::future::pending().await;
        }
        if self.rx.changed().await.is_err() {
            self.gone = true;
        }
    }
}

/// The buffer's depth and lag for the alarm and `/metrics`. The lag is the age of the oldest
/// control sample not yet written: samples come every tick in time order, while an event may
/// carry an earlier time of its own (an operator's note about something earlier).
fn publish_depth(buf: &VecDeque<Record>, health: &super::Health) {
    health.buffered.store(buf.len() as u64, Ordering::Relaxed);
    let oldest = buf.iter().find_map(|r| match r {
        Record::Samples { t_ms, .. } => Some(*t_ms),
        _ => None,
    });
    health.oldest_buffered_ms.store(oldest.unwrap_or(0), Ordering::Relaxed);
}

fn record_time(r: &Record) -> i64 {
    match r {
        Record::Samples { t_ms, .. } | Record::State { t_ms, .. } => *t_ms,
        Record::Event(e) => e.t_ms,
    }
}

fn push(buf: &mut VecDeque<Record>, r: Record, cfg: &WriterConfig, db: &Db) {
    // Only the newest state matters.
    if let Record::State { .. } = r {
        buf.retain(|x| !matches!(x, Record::State { .. }));
    }
    if buf.len() >= cfg.buffer_records {
        // Counted in records, as the control loop counts what it could not queue.
        db.health.count_dropped(1);
        let victim = match buf.iter().position(|x| matches!(x, Record::Samples { .. })) {
            Some(i) => i,
            None if matches!(r, Record::Samples { .. }) => return,
            // Events only (and the state, which is never the one to go).
            None => buf.iter().position(|x| !matches!(x, Record::State { .. })).unwrap_or(0),
        };
        let _ = buf.remove(victim);
    }
    buf.push_back(r);
}

/// Answers the sample records not stored whole (counted as dropped, with the reason in
/// `last_error`).
async fn write_batch<'a>(db: &Db, batch: impl Iterator<Item = &'a Record> + Clone) -> Result<u64, HistoryError> {
    let mut conn = db.writer.acquire().await?;
    let has_events = batch.clone().any(|r| matches!(r, Record::Event(_)));
    if has_events {
        // Audit rows must survive a power cut.
        sqlx::query("PRAGMA synchronous = FULL").execute(&mut *conn).await?;
    }
    let result = transaction(&mut conn, batch).await;
    if has_events {
        let _ = sqlx::query("PRAGMA synchronous = NORMAL").execute(&mut *conn).await;
    }
    let lost = result?;
    let not_stored = lost.duplicate_times.union(&lost.not_finite_times).count() as u64;
    if not_stored > 0 {
        db.health.count_dropped(not_stored);
        let mut why = Vec::new();
        if !lost.duplicate_times.is_empty() {
            why.push(format!(
                "{} sample records for a time stored already: the values stored first kept",
                lost.duplicate_times.len()
            ));
        }
        if let Some(tag) = lost.not_finite_tag {
            why.push(format!(
                "{} sample records with a value that is not a number (first {tag}): not stored",
                lost.not_finite_times.len()
            ));
        }
        if let Ok(mut s) = db.health.last_error.lock() {
            *s = why.join("; ");
        }
    }
    Ok(not_stored)
}

/// The sample values of a batch not stored, by the time of their record.
#[derive(Debug, Default)]
struct NotStored {
    /// A value for a `(tag, t_ms)` stored already.
    duplicate_times: std::collections::BTreeSet<i64>,
    /// A NaN or infinite value (SQLite would store NULL; the column refuses it).
    not_finite_times: std::collections::BTreeSet<i64>,
    /// The tag of the first of those.
    not_finite_tag: Option<&'static str>,
}

/// One `BEGIN IMMEDIATE` … `COMMIT`; on any failure the connection is rolled back, so the one
/// writer connection is never left inside a transaction. Answers the sample values not
/// written.
async fn transaction<'a>(
    conn: &mut SqliteConnection,
    batch: impl Iterator<Item = &'a Record>,
) -> Result<NotStored, HistoryError> {
    // A write transaction takes the write lock up front: a deferred one that reads first would
    // get SQLITE_BUSY without waiting.
    sqlx::query("BEGIN IMMEDIATE").execute(&mut *conn).await?;
    let result = match write_rows(conn, batch).await {
        Ok(lost) => sqlx::query("COMMIT").execute(&mut *conn).await.map(|_| lost).map_err(HistoryError::from),
        Err(e) => Err(e),
    };
    if result.is_err() {
        let _ = sqlx::query("ROLLBACK").execute(&mut *conn).await;
    }
    result
}

async fn write_rows<'a>(
    conn: &mut SqliteConnection,
    batch: impl Iterator<Item = &'a Record>,
) -> Result<NotStored, HistoryError> {
    let mut samples: Vec<(&'static str, i64, f64)> = Vec::new();
    let mut events: Vec<&EventRecord> = Vec::new();
    let mut state: Option<(i64, &str)> = None;
    let mut lost = NotStored::default();
    for r in batch {
        match r {
            Record::Samples { t_ms, values } => {
                for &(tag, v) in values.iter() {
                    if v.is_finite() {
                        samples.push((tag, *t_ms, v));
                    } else {
                        lost.not_finite_times.insert(*t_ms);
                        lost.not_finite_tag.get_or_insert(tag);
                    }
                }
            }
            Record::Event(e) => events.push(e),
            Record::State { t_ms, json } => state = Some((*t_ms, json)),
        }
    }
    for chunk in samples.chunks(ROWS_PER_INSERT) {
        let mut qb = sqlx::QueryBuilder::new("INSERT INTO samples (tag, t_ms, value) ");
        qb.push_values(chunk, |mut b, (tag, t, v)| {
            b.push_bind(*tag).push_bind(*t).push_bind(*v);
        });
        // Only the rows inserted go into the rollups.
        qb.push(" ON CONFLICT (tag, t_ms) DO NOTHING RETURNING tag, t_ms, value");
        let inserted: Vec<(String, i64, f64)> = qb.build_query_as().fetch_all(&mut *conn).await?;
        if inserted.len() < chunk.len() {
            // Counted in records, as every other loss: one per sample time with a value not
            // written (one record holds every tag of its tick; a key twice in one statement
            // keeps the first).
            let mut left: std::collections::HashMap<(&str, i64), usize> = std::collections::HashMap::new();
            for (tag, t, _) in chunk {
                *left.entry((*tag, *t)).or_default() += 1;
            }
            for (tag, t, _) in &inserted {
                if let Some(n) = left.get_mut(&(tag.as_str(), *t)) {
                    *n = n.saturating_sub(1);
                }
            }
            lost.duplicate_times.extend(left.iter().filter(|(_, n)| **n > 0).map(|((_, t), _)| *t));
        }
        if inserted.is_empty() {
            continue;
        }
        for (table, bucket) in [("samples_1m", 60_000_i64), ("samples_1h", 3_600_000)] {
            let mut qb = sqlx::QueryBuilder::new(format!("INSERT INTO {table} (tag, t_ms, n, vmin, vmax, vsum) "));
            qb.push_values(&inserted, |mut b, (tag, t, v)| {
                b.push_bind(tag.as_str())
                    .push_bind(t.div_euclid(bucket) * bucket)
                    .push_bind(1_i64)
                    .push_bind(*v)
                    .push_bind(*v)
                    .push_bind(*v);
            });
            qb.push(
                " ON CONFLICT (tag, t_ms) DO UPDATE SET n = n + excluded.n, vmin = min(vmin, excluded.vmin), \
                 vmax = max(vmax, excluded.vmax), vsum = vsum + excluded.vsum",
            );
            qb.build().execute(&mut *conn).await?;
        }
    }
    for chunk in events.chunks(ROWS_PER_INSERT) {
        let mut qb =
            sqlx::QueryBuilder::new("INSERT INTO events (t_ms, kind, user, action, old, new, result, message) ");
        qb.push_values(chunk, |mut b, e| {
            b.push_bind(e.t_ms)
                .push_bind(e.kind.clone())
                .push_bind(e.user.clone())
                .push_bind(e.action.clone())
                .push_bind(e.old.clone())
                .push_bind(e.new.clone())
                .push_bind(e.result.clone())
                .push_bind(e.message.clone());
        });
        qb.build().execute(&mut *conn).await?;
    }
    if let Some((t, json)) = state {
        sqlx::query("INSERT INTO control_state (id, t_ms, json) VALUES (1, ?, ?) ON CONFLICT (id) DO UPDATE SET t_ms = excluded.t_ms, json = excluded.json")
            .bind(t)
            .bind(json)
            .execute(&mut *conn)
            .await?;
    }
    Ok(lost)
}

/// Tags ever stored: the hourly rollups keep every one (and are small), so a tag no longer
/// logged is pruned too.
/// Every tag (each raw and one-minute row has its hourly rollup), one key seek per tag: the
/// hourly table is never trimmed, and `DISTINCT` would read all of it every line hour.
const RETENTION_TAGS: &str = "WITH RECURSIVE tags(tag) AS ( \
        SELECT min(tag) FROM samples_1h \
        UNION ALL SELECT (SELECT min(tag) FROM samples_1h WHERE tag > tags.tag) FROM tags WHERE tag IS NOT NULL) \
    SELECT tag FROM tags WHERE tag IS NOT NULL";
const RETENTION_RAW_OLDEST: &str = "SELECT min(t_ms) FROM samples WHERE tag = ?1";
const RETENTION_1M_OLDEST: &str = "SELECT min(t_ms) FROM samples_1m WHERE tag = ?1";
/// Per tag, so each delete is a range of the `(tag, t_ms)` key, not a scan of the table.
const RETENTION_RAW: &str = "DELETE FROM samples WHERE tag = ?1 AND t_ms < ?2";
const RETENTION_1M: &str = "DELETE FROM samples_1m WHERE tag = ?1 AND t_ms < ?2";

/// A retention pass that deletes more than this span of history at once (ms), where a pass each
/// line hour trims about an hour, says so in a system event: line time jumped ahead (a wall
/// clock set wrong at a start: line time resumes at it) or the server was stopped that long.
pub const RETENTION_NOTE_SPAN_MS: i64 = 86_400_000;

/// What a retention pass deleted: per table the rows and the span from the oldest of them to
/// the cut-off (ms).
#[derive(Debug, Default, Clone, Copy, PartialEq)]
struct Trimmed {
    raw: u64,
    raw_span_ms: i64,
    m1: u64,
    m1_span_ms: i64,
}

impl Trimmed {
    /// The event text for a pass that deleted more than [`RETENTION_NOTE_SPAN_MS`] of a table.
    fn note(&self, cfg: &WriterConfig) -> Option<String> {
        let days = |ms: i64| ms as f64 / 86_400_000.0;
        let mut parts = Vec::new();
        if self.raw > 0 && self.raw_span_ms > RETENTION_NOTE_SPAN_MS {
            parts.push(format!(
                "{} raw samples reaching back {:.1} days before the {} days raw samples are kept",
                self.raw,
                days(self.raw_span_ms),
                cfg.retention_raw_days
            ));
        }
        if self.m1 > 0 && self.m1_span_ms > RETENTION_NOTE_SPAN_MS {
            parts.push(format!(
                "{} one-minute rollups reaching back {:.1} days before the {} days they are kept",
                self.m1,
                days(self.m1_span_ms),
                cfg.retention_1m_days
            ));
        }
        (!parts.is_empty()).then(|| {
            format!(
                "retention deleted {} at once: line time jumped ahead (a wall clock set wrong at a start?) or the \
                 server was stopped that long",
                parts.join(", and ")
            )
        })
    }
}

async fn retention(db: &Db, cfg: &WriterConfig, now_ms: i64) -> Result<Trimmed, HistoryError> {
    let raw = now_ms - (cfg.retention_raw_days * 86_400_000.0) as i64;
    let m1 = now_ms - (cfg.retention_1m_days * 86_400_000.0) as i64;
    let tags: Vec<String> = sqlx::query_scalar(RETENTION_TAGS).fetch_all(&db.writer).await?;
    let mut t = Trimmed::default();
    for tag in &tags {
        for (oldest_sql, delete, cut, rows, span) in [
            (RETENTION_RAW_OLDEST, RETENTION_RAW, raw, &mut t.raw, &mut t.raw_span_ms),
            (RETENTION_1M_OLDEST, RETENTION_1M, m1, &mut t.m1, &mut t.m1_span_ms),
        ] {
            let oldest: Option<i64> = sqlx::query_scalar(oldest_sql).bind(tag).fetch_one(&db.writer).await?;
            let n = sqlx::query(delete).bind(tag).bind(cut).execute(&db.writer).await?.rows_affected();
            if n > 0 {
                *rows += n;
                *span = (*span).max(oldest.map_or(0, |o| cut.saturating_sub(o)));
            }
        }
    }
    Ok(t)
}

#[cfg(test)]
mod tests {
    use super::*;

    async fn temp_db(name: &str) -> (Db, std::path::PathBuf) {
        let dir = std::env::temp_dir().join(format!("filmline-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        (Db::open(&dir.join("h.sqlite")).await.unwrap(), dir)
    }

    /// A full buffer with no sample in it: an incoming sample is the one dropped, an incoming
    /// event takes the oldest event's place, and the state is never the one to go.
    #[tokio::test]
    async fn a_full_buffer_of_events_keeps_the_state_and_drops_a_sample_first() {
        let (db, dir) = temp_db("writer-evict").await;
        let cfg = WriterConfig { buffer_records: 3, ..WriterConfig::default() };
        let mut buf = VecDeque::new();
        let event = |t: i64| Record::Event(EventRecord::system(t, "system", "e"));
        push(&mut buf, Record::State { t_ms: 0, json: "{}".into() }, &cfg, &db);
        push(&mut buf, event(1), &cfg, &db);
        push(&mut buf, event(2), &cfg, &db);
        push(&mut buf, Record::Samples { t_ms: 3, values: vec![("thin.pv", 85.0)] }, &cfg, &db);
        let times: Vec<i64> = buf.iter().map(record_time).collect();
        assert_eq!(times, [0, 1, 2], "the sample went, not the state");
        push(&mut buf, event(4), &cfg, &db);
        assert!(matches!(buf[0], Record::State { .. }), "the state kept");
        assert_eq!(buf.iter().map(record_time).collect::<Vec<_>>(), [0, 2, 4], "the oldest event went");
        // A sample in the buffer gives way before any event.
        let mut buf = VecDeque::new();
        push(&mut buf, event(1), &cfg, &db);
        push(&mut buf, Record::Samples { t_ms: 2, values: vec![("thin.pv", 85.0)] }, &cfg, &db);
        push(&mut buf, event(3), &cfg, &db);
        push(&mut buf, event(4), &cfg, &db);
        assert_eq!(buf.iter().map(record_time).collect::<Vec<_>>(), [1, 3, 4]);
        assert_eq!(db.health.dropped.load(Ordering::Relaxed), 3, "every loss counted");
        db.close().await;
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// Makes every write of the one writer connection fail at once (SQLITE_READONLY) or work
    /// again.
    async fn set_read_only(db: &Db, on: bool) {
        let mut conn = db.writer.acquire().await.unwrap();
        sqlx::query(if on { "PRAGMA query_only = 1" } else { "PRAGMA query_only = 0" })
            .execute(&mut *conn)
            .await
            .unwrap();
    }

    /// The writer on `db`: its record channel, its stop flag and its task.
    fn spawn_writer(
        db: &Db,
        cfg: WriterConfig,
    ) -> (mpsc::Sender<Record>, watch::Sender<bool>, tokio::task::JoinHandle<()>) {
        let (tx, rx) = mpsc::channel(16);
        let (stop, stop_rx) = watch::channel(false);
        (tx, stop, tokio::spawn(run(db.clone(), cfg, rx, stop_rx)))
    }

    fn sample(t_ms: i64) -> Record {
        Record::Samples { t_ms, values: vec![("thin.pv", 85.0)] }
    }

    async fn stored_samples(db: &Db) -> i64 {
        sqlx::query_scalar("SELECT COUNT(*) FROM samples").fetch_one(&db.reader).await.unwrap()
    }

    /// An outage that began long before the stop (the back-off grown to seconds) and ends
    /// within the grace loses nothing: the grace counts from the stop, not from the back-off.
    #[tokio::test]
    async fn a_stop_waits_out_an_outage_that_ends_within_the_grace() {
        let (db, dir) = temp_db("writer-grace-recover").await;
        set_read_only(&db, true).await;
        // (A grace shorter than the back-off reached, with room for a loaded machine to turn the
        // database back on within it.)
        let cfg = WriterConfig { stop_grace: Duration::from_millis(2_500), ..WriterConfig::default() };
        let (tx, stop, writer) = spawn_writer(&db, cfg);
        tx.send(sample(1_000)).await.unwrap();
        // Six failures: the back-off is 3.2 s now.
        tokio::time::sleep(Duration::from_millis(3_500)).await;
        assert!(db.health.failing.load(Ordering::Relaxed));
        stop.send(true).unwrap();
        // The stop wakes a retry, which fails; the database comes back before the grace ends.
        tokio::time::sleep(Duration::from_millis(200)).await;
        set_read_only(&db, false).await;
        tokio::time::timeout(Duration::from_secs(5), writer).await.expect("the writer stops").unwrap();
        assert_eq!(db.health.dropped.load(Ordering::Relaxed), 0, "nothing lost");
        assert_eq!(stored_samples(&db).await, 1);
        db.close().await;
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// An outage that outlasts the grace: the writer stops once the grace is over and counts
    /// every record it still held as lost.
    #[tokio::test]
    async fn a_stop_gives_up_after_the_grace_and_counts_the_loss() {
        let (db, dir) = temp_db("writer-grace-give-up").await;
        set_read_only(&db, true).await;
        let cfg = WriterConfig { stop_grace: Duration::from_millis(500), ..WriterConfig::default() };
        let (tx, stop, writer) = spawn_writer(&db, cfg);
        tx.send(sample(1_000)).await.unwrap();
        tx.send(Record::Event(EventRecord::system(1_000, "system", "e"))).await.unwrap();
        let asked = std::time::Instant::now();
        stop.send(true).unwrap();
        // Once stopping, the writer takes nothing more in: a record sent now is refused to its
        // sender (who counts it), not taken into a channel nobody drains again.
        tokio::time::sleep(Duration::from_millis(200)).await;
        assert!(tx.try_send(sample(2_000)).is_err(), "taken in while giving up");
        tokio::time::timeout(Duration::from_secs(3), writer).await.expect("the writer gives up in time").unwrap();
        assert!(asked.elapsed() >= Duration::from_millis(500), "it retried for the whole grace");
        assert_eq!(db.health.dropped.load(Ordering::Relaxed), 2, "the loss counted");
        assert_eq!(db.health.buffered.load(Ordering::Relaxed), 0);
        set_read_only(&db, false).await;
        assert_eq!(stored_samples(&db).await, 0);
        db.close().await;
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// An outage the buffer cannot hold: every record offered is written or counted lost,
    /// samples give way first, every event is stored, and the two states waiting are one.
    #[tokio::test]
    async fn an_outage_past_the_buffer_accounts_for_every_record() {
        let (db, dir) = temp_db("writer-overflow").await;
        set_read_only(&db, true).await;
        let cfg = WriterConfig { buffer_records: 10, ..WriterConfig::default() };
        let (tx, stop, writer) = spawn_writer(&db, cfg);
        for k in 0..50_i64 {
            tx.send(sample(1_000 * (k + 1))).await.unwrap();
            if k % 20 == 5 {
                tx.send(Record::Event(EventRecord::system(1_000 * (k + 1), "system", "e"))).await.unwrap();
            }
            if k == 10 || k == 40 {
                tx.send(Record::State { t_ms: 1_000 * (k + 1), json: format!("{{\"k\":{k}}}") }).await.unwrap();
            }
        }
        assert!(db.health.failing.load(Ordering::Relaxed));
        set_read_only(&db, false).await;
        stop.send(true).unwrap();
        tokio::time::timeout(Duration::from_secs(10), writer).await.expect("the writer stops").unwrap();
        let (written, dropped) = (db.health.written.load(Ordering::Relaxed), db.health.dropped.load(Ordering::Relaxed));
        // 50 samples, 3 events, 1 state (the later one replaced the earlier while waiting).
        assert_eq!(written + dropped, 54, "written {written}, lost {dropped}");
        assert!(dropped > 0, "the buffer of 10 held an outage of 54");
        let events: i64 =
            sqlx::query_scalar("SELECT COUNT(*) FROM events WHERE message = 'e'").fetch_one(&db.reader).await.unwrap();
        assert_eq!(events, 3, "an event gave way while samples were there");
        let state: String = sqlx::query_scalar("SELECT json FROM control_state").fetch_one(&db.reader).await.unwrap();
        assert_eq!(state, r#"{"k":40}"#);
        assert_eq!(stored_samples(&db).await as u64, written - 3 - 1, "written counts what is stored");
        db.close().await;
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// A batch that fails after its samples went in (here its event is refused) leaves nothing
    /// of them: the rollups hold exactly the raw samples once it is written again.
    #[tokio::test]
    async fn a_failed_batch_leaves_no_rollup_behind() {
        let (db, dir) = temp_db("writer-rollback").await;
        sqlx::query("CREATE TRIGGER refuse BEFORE INSERT ON events BEGIN SELECT RAISE(ABORT, 'refused (test)'); END")
            .execute(&db.writer)
            .await
            .unwrap();
        // All queued before the writer starts: one batch.
        let (tx, rx) = mpsc::channel(16);
        for k in 0..5_i64 {
            tx.send(sample(1_000 * (k + 1))).await.unwrap();
        }
        tx.send(Record::Event(EventRecord::system(6_000, "system", "e"))).await.unwrap();
        let (stop, stop_rx) = watch::channel(false);
        let writer = tokio::spawn(run(db.clone(), WriterConfig::default(), rx, stop_rx));
        let t0 = std::time::Instant::now();
        while !db.health.failing.load(Ordering::Relaxed) {
            assert!(t0.elapsed() < Duration::from_secs(5), "the batch never failed");
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
        sqlx::query("DROP TRIGGER refuse").execute(&db.writer).await.unwrap();
        stop.send(true).unwrap();
        tokio::time::timeout(Duration::from_secs(10), writer).await.expect("the writer stops").unwrap();
        assert_eq!(db.health.dropped.load(Ordering::Relaxed), 0);
        assert_eq!(stored_samples(&db).await, 5);
        for table in ["samples_1m", "samples_1h"] {
            let n: i64 = sqlx::query_scalar(&format!("SELECT COALESCE(SUM(n), 0) FROM {table}"))
                .fetch_one(&db.reader)
                .await
                .unwrap();
            assert_eq!(n, 5, "{table} counts samples of the failed batch");
        }
        db.close().await;
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// An owner dropped without stopping stops the writer too (once it has written what it
    /// held) instead of leaving it to spin on a closed channel.
    #[tokio::test]
    async fn a_dropped_stop_sender_stops_the_writer() {
        let (db, dir) = temp_db("writer-stop-dropped").await;
        let (tx, stop, writer) = spawn_writer(&db, WriterConfig::default());
        tx.send(sample(1_000)).await.unwrap();
        drop(stop);
        tokio::time::timeout(Duration::from_secs(3), writer).await.expect("the writer stops").unwrap();
        assert_eq!(stored_samples(&db).await, 1, "what it held was written first");
        drop(tx);
        db.close().await;
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// Each retention statement is a search on the primary key, not a scan of the table.
    #[tokio::test]
    async fn retention_uses_the_key_not_a_table_scan() {
        let (db, dir) = temp_db("retention-plan").await;
        let plan: Vec<(i64, i64, i64, String)> =
            sqlx::query_as(&format!("EXPLAIN QUERY PLAN {RETENTION_TAGS}")).fetch_all(&db.writer).await.unwrap();
        let text: Vec<&str> = plan.iter().map(|r| r.3.as_str()).collect();
        assert!(!text.iter().any(|d| d.starts_with("SCAN samples_1h")), "{text:?}");
        for (sql, table) in [
            (RETENTION_RAW, "samples"),
            (RETENTION_1M, "samples_1m"),
            (RETENTION_RAW_OLDEST, "samples"),
            (RETENTION_1M_OLDEST, "samples_1m"),
        ] {
            let plan: Vec<(i64, i64, i64, String)> = sqlx::query_as(&format!("EXPLAIN QUERY PLAN {sql}"))
                .bind("thin.pv")
                .bind(0_i64)
                .fetch_all(&db.writer)
                .await
                .unwrap();
            let text: Vec<&str> = plan.iter().map(|r| r.3.as_str()).collect();
            assert!(
                text.iter().any(|d| d.starts_with(&format!("SEARCH {table} USING PRIMARY KEY"))),
                "{sql}: {text:?}"
            );
            assert!(!text.iter().any(|d| d.starts_with("SCAN")), "{sql}: {text:?}");
        }
        db.close().await;
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// Retention trims about an hour each line hour, and says nothing of it; a pass that deletes
    /// days at once (line time jumped ahead) says what it deleted in a system event.
    #[tokio::test]
    async fn a_retention_pass_that_deletes_days_at_once_says_so() {
        let (db, dir) = temp_db("retention-note").await;
        let cfg = WriterConfig { retention_raw_days: 1.0, ..WriterConfig::default() };
        let (tx, stop, writer) = spawn_writer(&db, cfg);
        let hour = 3_600_000;
        let t0 = 1_800_000_000_000;
        for h in 0..=30 {
            tx.send(sample(t0 + h * hour)).await.unwrap();
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
        let events = || async {
            let rows: Vec<String> = sqlx::query_scalar("SELECT message FROM events WHERE kind = 'system'")
                .fetch_all(&db.reader)
                .await
                .unwrap();
            rows
        };
        // Written and trimmed (a pass after each batch more than an hour on: where the last one
        // fell depends on how the samples were batched, so a day and an hour may be kept).
        // All 31 written (and each batch's pass done: it runs before the next batch is taken).
        for _ in 0..500 {
            if db.health.written.load(Ordering::Relaxed) == 31 {
                break;
            }
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
        assert_eq!(db.health.written.load(Ordering::Relaxed), 31);
        tokio::time::sleep(Duration::from_millis(100)).await;
        let kept = stored_samples(&db).await;
        assert!((25..=26).contains(&kept), "a day kept, the hours before it trimmed: {kept}");
        assert_eq!(events().await, Vec::<String>::new(), "routine trimming is not an event");
        // Ten days later (a clock set wrong): the day kept is deleted at once, and said.
        tx.send(sample(t0 + 30 * hour + 10 * 24 * hour)).await.unwrap();
        let mut waited = 0;
        while events().await.is_empty() && waited < 500 {
            tokio::time::sleep(Duration::from_millis(10)).await;
            waited += 1;
        }
        assert_eq!(stored_samples(&db).await, 1);
        let said = events().await;
        assert_eq!(said.len(), 1, "{said:?}");
        let want = format!("retention deleted {kept} raw samples reaching back 10.0 days before the 1 days");
        assert!(said[0].starts_with(&want), "{said:?}");
        stop.send(true).unwrap();
        tokio::time::timeout(Duration::from_secs(3), writer).await.expect("the writer stops").unwrap();
        db.close().await;
        let _ = std::fs::remove_dir_all(&dir);
    }
}
