//! The historian: the only module that knows SQL (sqlx + SQLite, `migrations/`).
//!
//! * One **writer connection** (WAL journal, `synchronous = NORMAL` for samples) owned by the
//!   [`writer`] task, which batches records into `BEGIN IMMEDIATE` transactions; audit and event
//!   rows are committed with `synchronous = FULL` so they survive a power cut. Multi-row inserts
//!   stay far below SQLite's 32 766 bound-parameter limit ([`ROWS_PER_INSERT`]).
//! * A **read pool** for queries; reads never block the writer (WAL). Sessions and logins
//!   have a small pool of their own, so authentication never waits behind bulk reads.
//! * The control loop only ever `try_send`s [`Record`]s to the writer's bounded channel; the
//!   writer keeps a bounded buffer, so a database outage (locked, read-only, disk full) loses
//!   nothing the buffer covers, and what overflows is counted ([`Health`]).

pub mod queries;
pub mod writer;

use serde::Serialize;
use sqlx::sqlite::{SqliteConnectOptions, SqliteJournalMode, SqlitePool, SqlitePoolOptions, SqliteSynchronous};
use std::path::Path;
use std::str::FromStr;
use std::sync::Arc;
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, AtomicI64, AtomicU64, Ordering};
use std::time::Duration;

/// Rows per multi-row `INSERT` (3–6 parameters each: far below 32 766).
pub const ROWS_PER_INSERT: usize = 500;

/// Errors of the historian.
#[derive(Debug, thiserror::Error)]
pub enum HistoryError {
    /// SQLite said no.
    #[error("database: {0}")]
    Db(#[from] sqlx::Error),
    /// Migrations failed.
    #[error("migrations: {0}")]
    Migrate(#[from] sqlx::migrate::MigrateError),
    /// A query argument is invalid.
    #[error("{field}: {message}")]
    Invalid {
        /// The query parameter.
        field: &'static str,
        /// What is wrong.
        message: String,
    },
}

impl HistoryError {
    /// Whether the database was busy (another process holding its lock, a backup say) or no
    /// connection was free in time: worth trying again, not an internal fault.
    pub fn is_busy(&self) -> bool {
        match self {
            // SQLITE_BUSY (5) or SQLITE_LOCKED (6), in the extended code's low byte.
            HistoryError::Db(sqlx::Error::Database(e)) => {
                e.code().and_then(|c| c.parse::<i32>().ok()).is_some_and(|c| matches!(c & 0xff, 5 | 6))
            }
            HistoryError::Db(sqlx::Error::PoolTimedOut) => true,
            _ => false,
        }
    }
}

/// Something to store.
#[derive(Debug, Clone, PartialEq)]
pub enum Record {
    /// Values of tags at one instant.
    Samples {
        /// Time (ms since the Unix epoch, line time).
        t_ms: i64,
        /// `(tag, value)`.
        values: Vec<(&'static str, f64)>,
    },
    /// An event or operator action.
    Event(EventRecord),
    /// The control state to resume from (JSON), replacing the previous one.
    State {
        /// Time.
        t_ms: i64,
        /// Serialised state.
        json: String,
    },
}

/// A character that would break an event's one line: a control character or a Unicode line or
/// paragraph separator. Texts stored as they are (a grade's description, a shelve reason) are
/// refused with one; quoted ones ([`quote`]) have them escaped.
pub fn breaks_a_line(c: char) -> bool {
    c.is_control() || c == '\u{2028}' || c == '\u{2029}'
}

/// `text` as an event quotes a request's own words (a path, a method, an id, a refused reason),
/// which a refused request may send at any length and with any characters: cut to `max_chars`
/// characters (with `…` when cut), control characters and line separators escaped (`\n`,
/// `\u{1b}`), so a row stays one line of bounded size.
pub fn quote(text: &str, max_chars: usize) -> std::borrow::Cow<'_, str> {
    if text.chars().all(|c| !breaks_a_line(c)) && text.char_indices().nth(max_chars).is_none() {
        return std::borrow::Cow::Borrowed(text);
    }
    let mut out = String::new();
    for (k, c) in text.chars().enumerate() {
        if k == max_chars {
            out.push('…');
            break;
        }
        if breaks_a_line(c) {
            out.extend(c.escape_default());
        } else {
            out.push(c);
        }
    }
    std::borrow::Cow::Owned(out)
}

/// An event row.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EventRecord {
    /// Database id (0 until stored).
    pub id: i64,
    /// Time (ms since the Unix epoch).
    pub t_ms: i64,
    /// `operator`, `mode`, `control`, `measurement`, `alarm`, `system`, `auth`, `note`, `grade`.
    pub kind: String,
    /// Who (operator actions).
    pub user: Option<String>,
    /// What was asked (`outer.setpoint`).
    pub action: Option<String>,
    /// Value before.
    pub old: Option<String>,
    /// Value asked for / after.
    pub new: Option<String>,
    /// `ok` or `rejected: …`.
    pub result: Option<String>,
    /// Human-readable text.
    pub message: String,
}

/// The message of the `system` event the control task logs as it starts: where the logged series
/// break (a restart), found again by [`queries::starts`].
pub const STARTED: &str = "control task started";

impl EventRecord {
    /// The event of the control task's start at `t_ms`.
    pub fn started(t_ms: i64) -> Self {
        Self::system(t_ms, "system", STARTED)
    }

    /// A system event.
    pub fn system(t_ms: i64, kind: &str, message: impl Into<String>) -> Self {
        Self {
            id: 0,
            t_ms,
            kind: kind.to_string(),
            user: None,
            action: None,
            old: None,
            new: None,
            result: None,
            message: message.into(),
        }
    }
}

/// The writer's health, shared with the control loop (alarm) and `/metrics`.
#[derive(Debug, Default)]
pub struct Health {
    /// Records written since start.
    pub written: AtomicU64,
    /// Records lost: a sender found the channel full (or closed), the buffer overflowed, a
    /// sample was a duplicate of a stored `(tag, t_ms)` or not a number, or the buffer was given
    /// up on at stop.
    pub dropped: AtomicU64,
    /// Records waiting in the writer's buffer.
    pub buffered: AtomicU64,
    /// The last write failed.
    pub failing: AtomicBool,
    /// Time of the oldest buffered control sample (ms), 0 when none: the writer's lag.
    pub oldest_buffered_ms: AtomicI64,
    /// Last error text.
    pub last_error: Mutex<String>,
}

impl Health {
    /// Counts a record the sender could not queue.
    pub fn count_dropped(&self, n: u64) {
        self.dropped.fetch_add(n, Ordering::Relaxed);
    }
}

/// The database: the writer's connection and the read pool.
#[derive(Debug, Clone)]
pub struct Db {
    /// The one connection that writes (owned by the writer task; also used at start-up).
    pub writer: SqlitePool,
    /// Connections for queries.
    pub reader: SqlitePool,
    /// Connections for the session and login lookups only: every request's authentication,
    /// never queued behind trends, reports or identifications holding every `reader`.
    pub auth: SqlitePool,
    /// Writer health.
    pub health: Arc<Health>,
}

impl Db {
    /// Opens (creating when missing) the database at `path` and runs the migrations.
    pub async fn open(path: &Path) -> Result<Self, HistoryError> {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|e| HistoryError::Invalid {
                field: "db",
                message: format!("cannot create {}: {e}", dir.display()),
            })?;
        }
        let base = SqliteConnectOptions::from_str("sqlite://")?
            .filename(path)
            .create_if_missing(true)
            // sqlx defaults to journal DELETE and synchronous FULL: say what we want.
            .journal_mode(SqliteJournalMode::Wal)
            .synchronous(SqliteSynchronous::Normal)
            .foreign_keys(true)
            .busy_timeout(Duration::from_secs(5));
        let writer = SqlitePoolOptions::new().max_connections(1).min_connections(1).connect_with(base.clone()).await?;
        sqlx::migrate!("./migrations").run(&writer).await?;
        let read_only = base.read_only(true);
        let reader = SqlitePoolOptions::new().max_connections(4).connect_with(read_only.clone()).await?;
        let auth = SqlitePoolOptions::new().max_connections(2).connect_with(read_only).await?;
        Ok(Self { writer, reader, auth, health: Arc::new(Health::default()) })
    }

    /// Closes the pools (waits for connections to be returned).
    pub async fn close(&self) {
        self.auth.close().await;
        self.reader.close().await;
        self.writer.close().await;
    }
}

/// Tag names of the sample history (`GET /history?tags=…`).
pub const TAGS: [(&str, &str); 18] = [
    ("outer.pv", "thin film as the outer loop uses it: the mean of its last window of scans (µm)"),
    ("outer.u", "outer loop's model input at each outer sample: thick sheet delivered in the window (µm)"),
    ("thin.scan", "thin film, gauge 2's latest good scan mean (µm)"),
    ("outer.sp", "thin-film setpoint (µm)"),
    ("outer.out", "outer output: thick-sheet setpoint asked for (µm)"),
    ("inner.pv", "thick sheet, scan mean (µm)"),
    ("inner.sp", "thick-sheet setpoint in force (µm)"),
    ("inner.out", "inner output: cast-drum speed command (m/min)"),
    ("drive.speed", "cast-drum actual speed (m/min)"),
    ("drive.applied", "speed setpoint the drive follows (m/min)"),
    ("outer.mode", "outer mode: 0 MAN, 1 AUTO"),
    ("inner.mode", "inner mode: 0 MAN, 1 AUTO, 2 CAS"),
    ("inner.gain", "steady-state gain of the inner model in use (%/%)"),
    ("outer.gain", "steady-state gain of the outer model in use (%/%)"),
    ("inner.harris", "Harris index of the inner loop over its last hour in AUTO/CAS (0…1)"),
    ("outer.harris", "Harris index of the outer loop over its last 2 h in AUTO (0…1)"),
    (
        "inner.modulus_margin",
        "modulus margin min|1 + L| of the inner loop's law in force on its model (guideline ≥ 0.5)",
    ),
    (
        "outer.modulus_margin",
        "modulus margin min|1 + L| of the outer loop's law in force on its model (guideline ≥ 0.5)",
    ),
];

/// The tag name as stored, if known.
pub fn tag(name: &str) -> Option<&'static str> {
    TAGS.iter().map(|(t, _)| *t).find(|t| *t == name)
}
