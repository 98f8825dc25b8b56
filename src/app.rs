//! `Application::build`: everything `filmline serve` starts, in one place, so tests spawn the
//! same server on port 0 with a temporary database (`spawn_app` in `tests/it/api.rs`).
//!
//! Start-up: bind, take the database's lock file (one server per database), open a CAN line's
//! bus, open the database (migrations), load the persisted control state, create the first admin
//! when there is none, start the history writer and the control task, serve. A start that fails
//! once the database is open closes it, and removes it if the start made it.
//! Shutdown ([`Application::stop`]): stop accepting (waiting at most `server.shutdown_drain_s`
//! for open connections), let the control task persist its state, let the writer drain, close
//! the database. The server, control and writer tasks are tracked and awaited; a connection
//! still open after the drain is cut ([`api::listener`]), so its task ends too.

use crate::api::{self, ApiContext, Metrics, auth};
use crate::config::Config;
use crate::history::{Db, EventRecord, Record, queries, writer};
use crate::plant::Line;
use crate::plant::sim::SimLine;
use crate::runtime::task::{self, PersistedState, RuntimeHandle, TaskSettings};
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use tokio::sync::{mpsc, watch};
use tokio::task::JoinHandle;

/// A start-up failure, naming what to fix.
#[derive(Debug, thiserror::Error)]
pub enum AppError {
    /// Configuration.
    #[error("{0}")]
    Config(#[from] crate::config::ConfigError),
    /// Database.
    #[error("database {path}: {source}")]
    Db {
        /// File.
        path: String,
        /// Why.
        source: crate::history::HistoryError,
    },
    /// Another server holds the database (its lock file).
    #[error(
        "server.db {path}: in use by another filmline server (it holds {lock}); stop it, or give this one \
         another server.db"
    )]
    InUse {
        /// Database file.
        path: String,
        /// Its lock file.
        lock: String,
    },
    /// Binding the address.
    #[error("server.bind {addr}: {source}")]
    Bind {
        /// Address.
        addr: String,
        /// Why.
        source: std::io::Error,
    },
    /// Something else at start-up.
    #[error("{0}")]
    Other(String),
}

/// A running server.
#[derive(Debug)]
pub struct Application {
    addr: SocketAddr,
    /// Stops the listener and the WebSocket clients.
    stop_server: watch::Sender<bool>,
    /// Stops the control task (after the server).
    stop_control: watch::Sender<bool>,
    /// Stops the writer (after the control task: it drains what both sent).
    stop_writer: watch::Sender<bool>,
    server: JoinHandle<std::io::Result<()>>,
    /// How long [`Application::stop`] lets open connections finish.
    drain: std::time::Duration,
    /// Closes the connections still open after the drain.
    cutter: api::listener::Cutter,
    /// Held (locked) until the database is closed: one server per database. The writer holds it
    /// too, so an application dropped without [`Application::stop`] keeps it until its tasks
    /// are done with the database.
    lock: Arc<std::fs::File>,
    control: JoinHandle<()>,
    writer: JoinHandle<()>,
    db: Db,
    /// A sender of the history channel, never used to send: what is still queued in it when a
    /// stop is cut short is counted lost. (The writer ends on its stop flag, not on the senders.)
    history_queue: mpsc::Sender<Record>,
    runtime: RuntimeHandle,
    /// The generated admin password, when this start created the admin user without
    /// `FILMLINE_ADMIN_PASSWORD` (printed once by `filmline serve`).
    pub generated_admin_password: Option<String>,
}

impl Application {
    /// Builds and starts everything; serves until [`Application::stop`]. The first admin's
    /// password comes from `FILMLINE_ADMIN_PASSWORD`, or is generated.
    pub async fn build(cfg: Config) -> Result<Self, AppError> {
        Self::build_with(cfg, std::env::var("FILMLINE_ADMIN_PASSWORD").ok()).await
    }

    /// [`Application::build`] with the first admin's password given (tests).
    pub async fn build_with(cfg: Config, admin_password: Option<String>) -> Result<Self, AppError> {
        Self::build_on(cfg, admin_password, None).await
    }

    /// [`Application::build_with`] on a line of the caller's instead of the one `server.line`
    /// configures: another plant interface behind the [`Line`] trait, or a test's. The status
    /// reports its [`Line::kind`]; it starts at whatever speed it reports.
    pub async fn build_with_line(
        cfg: Config,
        admin_password: Option<String>,
        line: Box<dyn Line>,
    ) -> Result<Self, AppError> {
        Self::build_on(cfg, admin_password, Some(line)).await
    }

    async fn build_on(
        cfg: Config,
        admin_password: Option<String>,
        given: Option<Box<dyn Line>>,
    ) -> Result<Self, AppError> {
        cfg.validate()?;
        // Not in `validate` (which reads no files): a dashboard directory without its page would
        // answer every browser with 404 while the API looked healthy.
        let dir = &cfg.server.static_dir;
        if !dir.is_empty() && !std::path::Path::new(dir).join("index.html").is_file() {
            return Err(crate::config::ConfigError::new(
                "server.static_dir",
                format!("{dir} has no index.html (\"\" serves the dashboard compiled into the binary)"),
            )
            .into());
        }
        // The port first: a start that cannot serve (the port taken, by a running server too)
        // must fail before it creates the first admin (whose generated password would be
        // printed only on success), commands a drive or spawns a task.
        let listener = listen(&cfg.server.bind, cfg.server.socket_send_buffer_bytes)
            .await
            .map_err(|source| AppError::Bind { addr: cfg.server.bind.clone(), source })?;
        let addr = listener.local_addr().map_err(|source| AppError::Bind { addr: cfg.server.bind.clone(), source })?;
        let db_path = PathBuf::from(&cfg.server.db);
        let db_err = |source| AppError::Db { path: cfg.server.db.clone(), source };
        // Before the database is touched: two servers on one file would each run a control task
        // on its setpoints, interleave their histories and overwrite each other's saved state
        // (and, on a CAN line, command one drive).
        let lock = Arc::new(lock_database(&db_path)?);
        // A CAN line's bus before the database: one that cannot be reached fails the start
        // before the database is touched. The line on it, whose sender commands the drive within
        // a status of hearing it, is made only once nothing else can fail (below): a start that
        // fails leaves no drive enabled and then dropped to trip its watchdog.
        let port = match (&given, cfg.server.line.as_str()) {
            (None, line) if line != "sim" => Some(
                crate::can::bus::open(&cfg.server.can)
                    .await
                    .map_err(|e| AppError::Other(format!("server.can: {e}")))?,
            ),
            _ => None,
        };
        // Under the lock: whether this start makes the database.
        let made_here = !db_path.exists();
        let db = match Db::open(&db_path).await {
            Ok(db) => db,
            Err(e) => {
                // Made, perhaps, and then not migrated (a full disk, say).
                if made_here {
                    remove_new_database(&db_path);
                }
                return Err(db_err(e));
            }
        };
        let Prepared { start_ms, state, cascade, line, speed0, startup, dummy_hash, generated_admin_password } =
            match Self::prepare(&cfg, &db, admin_password, given, port).await {
                Ok(p) => p,
                Err(e) => {
                    // A first start that fails takes back the database it made (but not the lock
                    // file, which another start may have open already): the next start is a first
                    // start again, not one on an empty database that says nothing of why. Unless
                    // it holds users: `filmline user add`, which takes no lock, may have written
                    // to it meanwhile (this start's own admin is its last step).
                    let users = queries::user_count(&db).await;
                    db.close().await;
                    match users {
                        Ok(0) if made_here => remove_new_database(&db_path),
                        Err(_) if made_here => eprintln!(
                            "filmline: warning: the start failed, and the database it made ({}) is kept: it could \
                             not be read to see whether anyone wrote to it meanwhile",
                            db_path.display()
                        ),
                        _ => {}
                    }
                    return Err(e);
                }
            };

        // Nothing fails after this: the CAN line may command the drive.
        let line: Box<dyn Line> = match line {
            Ok(line) => line,
            Err(mut port) => {
                // What came while the start-up read the database is old: the line hears the
                // drive and the gauges afresh, not a burst of stale statuses stamped now.
                while port.rx.try_recv().is_ok() {}
                let timeouts = crate::plant::can_line::CanTimeouts {
                    drive: std::time::Duration::from_millis(cfg.server.can_drive_timeout_ms),
                    heartbeat: std::time::Duration::from_millis(cfg.server.can_heartbeat_timeout_ms),
                };
                Box::new(
                    crate::plant::can_line::CanLine::new(port, timeouts, speed0)
                        .with_speed_band(cfg.server.can_speed_band_m_per_min),
                )
            }
        };
        let (stop_server, server_rx) = watch::channel(false);
        let (stop_control, control_rx) = watch::channel(false);
        let (stop_writer, writer_rx) = watch::channel(false);
        let (hist_tx, hist_rx) = mpsc::channel::<Record>(8192);
        let db_for_writer = db.clone();
        let wcfg = writer::WriterConfig {
            buffer_records: cfg.history.buffer_records,
            batch_records: 2000,
            retention_raw_days: cfg.history.retention_raw_days,
            retention_1m_days: cfg.history.retention_1m_days,
            stop_grace: std::time::Duration::from_secs_f64(cfg.history.stop_grace_s),
        };
        let writer_lock = lock.clone();
        let writer = tokio::spawn(async move {
            let _held = writer_lock;
            writer::run(db_for_writer, wcfg, hist_rx, writer_rx).await
        });
        // Before the control task starts, so these may wait for room; a writer gone already
        // loses them counted.
        for e in startup {
            if hist_tx.send(Record::Event(e)).await.is_err() {
                db.health.count_dropped(1);
            }
        }
        let settings = TaskSettings { speedup: cfg.server.speedup, start_ms };
        let (runtime, timing, control) = task::spawn(
            cfg.clone(),
            settings,
            line,
            cascade,
            state.as_ref(),
            hist_tx.clone(),
            db.health.clone(),
            control_rx,
        );
        let history_queue = hist_tx.clone();

        let metrics = Arc::new(Metrics::default());
        let ctx = ApiContext {
            runtime: runtime.clone(),
            db: db.clone(),
            history: hist_tx,
            cfg: Arc::new(cfg.clone()),
            auth: Arc::new(auth::AuthState::default()),
            dummy_hash,
            timing,
            metrics: metrics.clone(),
            shutdown: server_rx.clone(),
            design_turn: Arc::new(tokio::sync::Semaphore::new(1)),
        };
        let dashboard = if cfg.server.static_dir.is_empty() {
            api::Dashboard::Embedded
        } else {
            api::Dashboard::Dir(cfg.server.static_dir.clone())
        };
        let app = api::router(ctx, dashboard);
        let (listener, cutter) = api::listener::CuttableListener::new(listener);
        let limits = api::serve::Limits::of(&cfg.server);
        let server = tokio::spawn(api::serve::serve(listener, app, limits, metrics, server_rx));
        Ok(Self {
            addr,
            stop_server,
            stop_control,
            stop_writer,
            server,
            drain: std::time::Duration::from_secs_f64(cfg.server.shutdown_drain_s),
            cutter,
            lock,
            control,
            writer,
            db,
            history_queue,
            runtime,
            generated_admin_password,
        })
    }

    /// What [`Application::build_on`] reads and decides once the database is open: every step
    /// of a start that can still fail, none with an effect outside the database (the CAN line
    /// is not made yet, so no drive is commanded).
    async fn prepare(
        cfg: &Config,
        db: &Db,
        admin_password: Option<String>,
        given: Option<Box<dyn Line>>,
        port: Option<crate::can::bus::Port>,
    ) -> Result<Prepared, AppError> {
        let db_err = |source| AppError::Db { path: cfg.server.db.clone(), source };
        let now = api::now_ms();

        // Resume: line time continues after the newest stored record; the state carries the
        // modes, setpoints, tuning and models.
        let period_ms = (cfg.cascade.inner_period_s * 1000.0) as i64;
        let latest = queries::latest_time(db).await.map_err(db_err)?;
        let start_ms = latest.map_or(now, |t| (t + period_ms).max(now));
        let mut notes = Vec::new();
        // Why a grade in force before the restart would not be after it.
        let mut grade_lost = "the saved control state has none";
        let mut state: Option<PersistedState> = match queries::load_state(db).await.map_err(db_err)? {
            Some((_, json)) => match serde_json::from_str(&json) {
                Ok(s) => Some(s),
                Err(e) => {
                    notes.push(format!(
                        "saved control state ignored (unreadable: {e}); starting from the configuration"
                    ));
                    grade_lost = "the saved control state was unreadable at start-up";
                    None
                }
            },
            None => None,
        };
        // The line: the caller's, the simulator, or (made only once nothing else can fail, in
        // `build_on`) the CAN line on the bus opened already.
        let line: Result<Box<dyn Line>, crate::can::bus::Port> = match (given, port) {
            (Some(line), _) => Ok(line),
            (None, Some(port)) => Err(port),
            (None, None) => {
                let mut sc = cfg.sim.clone();
                if let Some(s) = &state {
                    sc.speed_initial_m_per_min =
                        s.speed_m_per_min.clamp(sc.speed_min_m_per_min, sc.speed_max_m_per_min);
                }
                Ok(Box::new(SimLine::new(sc).map_err(|e| AppError::Other(format!("sim.{e}")))?))
            }
        };
        let speed0 = state.as_ref().map_or(cfg.sim.speed_initial_m_per_min, |s| s.speed_m_per_min);
        // What the restore narrowed is said only if the saved state is the one used.
        let mut restored = Vec::new();
        let cascade = match task::build_cascade(cfg, state.as_ref(), speed0, &mut restored) {
            Ok(c) => {
                notes.extend(restored);
                c
            }
            Err(e) => {
                notes.push(format!(
                    "saved control state not usable ({e}); starting from the configuration, in MAN at the drum's speed"
                ));
                // The setpoints, models and tuning are the configuration's now: of the saved
                // state only the alarms and shelves still hold. Its modes would close the loops
                // on values nobody chose, a ramp or grade claim to go on from setpoints that are
                // not there, and its model times describe models not in use.
                if let Some(s) = state.as_mut() {
                    s.modes = crate::control::modes::ModeState::default();
                    s.ramps = [None; 2];
                    s.grade = None;
                    s.identified_ms = [None; 2];
                    s.loaded_ms = [None; 2];
                    s.identification_before_pi = None;
                    s.settling = None;
                    grade_lost = "the saved control state was not usable at start-up";
                }
                // At the speed the line starts at, so the drum does not move by itself.
                task::build_cascade(cfg, None, speed0, &mut notes).map_err(AppError::Other)?
            }
        };

        // The history's grade timeline (the report's runs) agrees with the grade the task starts
        // with, whatever became of the saved state.
        let starting = state.as_ref().and_then(|s| s.grade.as_ref());
        let grade_events = grade_consistency(db, start_ms, starting, grade_lost).await.map_err(db_err)?;
        let dummy_hash = auth::hash_password("not a password of anyone").map_err(AppError::Other)?;

        // First start (or a database whose users were added by `filmline user add`, none an
        // admin): an admin, never a default password. Last of what can fail, so a failed start
        // leaves none behind whose generated password nobody saw.
        let mut generated_admin_password = None;
        if queries::admin_count(db).await.map_err(db_err)? == 0 {
            let password = match admin_password {
                Some(p) => p,
                None => {
                    let p = auth::new_token()[..20].to_string();
                    generated_admin_password = Some(p.clone());
                    p
                }
            };
            auth::check_new_user("admin", &password)
                .map_err(|e| AppError::Other(format!("FILMLINE_ADMIN_PASSWORD: {}", e.message)))?;
            let hash = auth::hash_password(&password).map_err(AppError::Other)?;
            // One statement: a user added (or another server's admin created) meanwhile is
            // never overwritten.
            if !queries::create_first_admin(db, &hash, now).await.map_err(db_err)? {
                generated_admin_password = None;
                if queries::admin_count(db).await.map_err(db_err)? == 0 {
                    // The name is taken by someone who is not an admin: the line still runs, and
                    // says how to get an admin.
                    let role = queries::user(db, "admin").await.map_err(db_err)?.map_or_else(String::new, |u| u.role);
                    let text = format!(
                        "no admin account, and the name admin is taken by a user with role {role}: add an admin \
                         with `filmline user add NAME --role admin`"
                    );
                    eprintln!("filmline: warning: {text}");
                    notes.push(text);
                }
            }
        }

        let startup =
            notes.into_iter().map(|n| EventRecord::system(start_ms, "system", n)).chain(grade_events).collect();
        Ok(Prepared { start_ms, state, cascade, line, speed0, startup, dummy_hash, generated_admin_password })
    }

    /// The bound address (port 0 resolved).
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// The control task's handle (tests, benches).
    pub fn runtime(&self) -> &RuntimeHandle {
        &self.runtime
    }

    /// The database (tests).
    pub fn db(&self) -> &Db {
        &self.db
    }

    /// Stops gracefully: the server stops accepting and finishes requests, the control task
    /// persists its state, the writer drains, the database closes. Says what became of the
    /// history and of each task.
    pub async fn stop(self) -> StopReport {
        // In order: no new requests (in-flight ones finish, WebSocket clients close), then the
        // control task (it persists its state), then the writer, which drains everything both
        // sent before it exits.
        let mut failed = Vec::new();
        let _ = self.stop_server.send(true);
        // Bounded: a connection that never completes a request (half sent, a link gone
        // half-open) would hold the graceful drain, and everything after it, for ever. After the
        // drain such connections are cut: their next read fails, hyper drops them, and the
        // server's wait for them ends.
        let mut server = self.server;
        let served = match tokio::time::timeout(self.drain, &mut server).await {
            Ok(r) => Some(r),
            Err(_) => {
                eprintln!("filmline: closing connections still open after {:?}", self.drain);
                self.cutter.cut();
                match tokio::time::timeout(std::time::Duration::from_secs(2), &mut server).await {
                    Ok(r) => Some(r),
                    Err(_) => {
                        eprintln!(
                            "filmline: connections still open 2 s after they were cut; the HTTP server is aborted"
                        );
                        server.abort();
                        let _ = server.await;
                        None
                    }
                }
            }
        };
        if !matches!(served, Some(Ok(Ok(()))) | None) {
            failed.push("HTTP server");
        }
        let _ = self.stop_control.send(true);
        if self.control.await.is_err() {
            failed.push("control task");
        }
        let _ = self.stop_writer.send(true);
        if self.writer.await.is_err() {
            failed.push("historian");
        }
        let h = &self.db.health;
        let report = StopReport {
            written: h.written.load(std::sync::atomic::Ordering::Relaxed),
            lost: h.dropped.load(std::sync::atomic::Ordering::Relaxed),
            failed,
            unexpected: None,
            cut_short: false,
        };
        self.db.close().await;
        // Released only now: the next server may open the file.
        drop(self.lock);
        report
    }

    /// Serves until Ctrl-C or SIGTERM, or until a task ends by itself (a panic, a lost scan
    /// signal), then stops gracefully. The signals are caught from this call on; `filmline
    /// serve` catches them before it says it is serving ([`Application::run_until_stopped`]).
    pub async fn run_until_signal(self) -> StopReport {
        self.run_until_stopped(StopSignals::new()).await
    }

    /// [`Application::run_until_signal`] on signals caught since `signals` was made. A second
    /// signal while the stop waits (connections draining, an unavailable database retried)
    /// cuts it short: the report says so, with the history not yet written counted lost.
    pub async fn run_until_stopped(self, mut signals: StopSignals) -> StopReport {
        let mut watch = tokio::time::interval(std::time::Duration::from_secs(1));
        let unexpected = loop {
            tokio::select! {
                _ = signals.recv() => break None,
                _ = watch.tick() => {
                    // A task that ended by itself: a server left serving a frozen snapshot (or
                    // losing its history) is worse than one that stops and says why.
                    let ended = [
                        (self.control.is_finished(), "the control task"),
                        (self.writer.is_finished(), "the historian"),
                        (self.server.is_finished(), "the HTTP server"),
                    ];
                    if let Some((_, what)) = ended.into_iter().find(|(done, _)| *done) {
                        break Some(what);
                    }
                }
            }
        };
        match unexpected {
            Some(what) => eprintln!("filmline: {what} ended by itself: stopping (a second Ctrl-C or SIGTERM: at once)"),
            None => eprintln!("filmline: stopping (a second Ctrl-C or SIGTERM: at once)"),
        }
        let health = self.db.health.clone();
        let queue = self.history_queue.clone();
        let stopping = self.stop();
        tokio::pin!(stopping);
        let mut report = tokio::select! {
            r = &mut stopping => r,
            _ = signals.recv() => {
                eprintln!("filmline: a second stop signal: not waiting for the stop to finish");
                let load = |a: &std::sync::atomic::AtomicU64| a.load(std::sync::atomic::Ordering::Relaxed);
                StopReport {
                    written: load(&health.written),
                    // Whatever the writer still held, or had not yet taken from its channel, is
                    // not written now.
                    lost: load(&health.dropped)
                        + load(&health.buffered)
                        + (queue.max_capacity() - queue.capacity()) as u64,
                    failed: Vec::new(),
                    unexpected: None,
                    cut_short: true,
                }
            }
        };
        report.unexpected = unexpected;
        report
    }
}

/// What a stop left behind.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StopReport {
    /// History records written since the start.
    pub written: u64,
    /// History records lost (a full channel, a full buffer, a database given up on at stop).
    pub lost: u64,
    /// Tasks that panicked (or, the server, failed).
    pub failed: Vec<&'static str>,
    /// The task whose end stopped the server, if it was not a signal.
    pub unexpected: Option<&'static str>,
    /// A second signal cut the stop short (the process ends without waiting for it).
    pub cut_short: bool,
}

impl StopReport {
    /// Nothing lost, nothing failed, stopped on request.
    pub fn clean(&self) -> bool {
        self.lost == 0 && self.failed.is_empty() && self.unexpected.is_none() && !self.cut_short
    }
}

impl std::fmt::Display for StopReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} history records written, {} lost", self.written, self.lost)?;
        if !self.failed.is_empty() {
            write!(f, "; failed: {}", self.failed.join(", "))?;
        }
        if let Some(w) = self.unexpected {
            write!(f, "; stopped because {w} ended by itself")?;
        }
        if self.cut_short {
            write!(f, "; cut short by a second stop signal")?;
        }
        Ok(())
    }
}

/// Ctrl-C and SIGTERM (`filmline serve`, `can-hub`, `line-sim`: a supervisor's stop is as
/// graceful as an operator's), caught from [`StopSignals::new`] on (on unix; elsewhere Ctrl-C
/// from the first wait): made before a program says it runs, so a supervisor that signals as
/// soon as it reads that line does not meet the default action (the process killed, nothing
/// saved). A signal that cannot be caught here is said, and waited for no more: the other
/// still stops.
#[derive(Debug)]
pub struct StopSignals {
    #[cfg(unix)]
    int: Option<tokio::signal::unix::Signal>,
    #[cfg(unix)]
    term: Option<tokio::signal::unix::Signal>,
}

impl StopSignals {
    /// Catches both signals from now on (needs a tokio runtime).
    pub fn new() -> Self {
        #[cfg(unix)]
        {
            use tokio::signal::unix::{SignalKind, signal};
            let int = signal(SignalKind::interrupt())
                .map_err(|e| eprintln!("filmline: Ctrl-C cannot be caught here ({e}): stop with SIGTERM"))
                .ok();
            let term = signal(SignalKind::terminate())
                .map_err(|e| eprintln!("filmline: SIGTERM cannot be caught here ({e}): stop with Ctrl-C"))
                .ok();
            Self { int, term }
        }
        #[cfg(not(unix))]
        Self {}
    }

    /// The next Ctrl-C or SIGTERM since the last.
    pub async fn recv(&mut self) {
        #[cfg(unix)]
        {
            async fn next(s: &mut Option<tokio::signal::unix::Signal>) {
                match s {
                    Some(s) => {
                        s.recv().await;
                    }
                    None => std::future::pending::<()>().await,
                }
            }
            let Self { int, term } = self;
            tokio::select! {
                _ = next(int) => {}
                _ = next(term) => {}
            }
        }
        #[cfg(not(unix))]
        if tokio::signal::ctrl_c().await.is_err() {
            eprintln!("filmline: Ctrl-C cannot be caught here");
            std::future::pending::<()>().await;
        }
    }
}

impl Default for StopSignals {
    fn default() -> Self {
        Self::new()
    }
}

/// What a start has decided before it spawns anything ([`Application::prepare`]).
struct Prepared {
    /// Line time of the first sample.
    start_ms: i64,
    /// The saved control state, as far as it is used.
    state: Option<PersistedState>,
    cascade: crate::control::cascade::Cascade,
    /// The line, or the CAN bus to make it on once nothing can fail.
    line: Result<Box<dyn Line>, crate::can::bus::Port>,
    /// The speed the line starts at (m/min).
    speed0: f64,
    /// Events of the start: its notes and the grade timeline's repair.
    startup: Vec<EventRecord>,
    dummy_hash: String,
    generated_admin_password: Option<String>,
}

/// Removes the database file a failed first start made, with SQLite's files beside it (the
/// file the name resolves to: a symbolic link stays). What cannot be removed is said, not
/// hidden: the next start would find it.
fn remove_new_database(db: &std::path::Path) {
    let Ok(target) = resolve_file(db) else { return };
    for suffix in ["", "-wal", "-shm", "-journal"] {
        let mut name = target.clone().into_os_string();
        name.push(suffix);
        match std::fs::remove_file(&name) {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => eprintln!(
                "filmline: warning: the start failed, but {} it made could not be removed: {e}",
                std::path::Path::new(&name).display()
            ),
        }
    }
}

/// Takes `<db>.lock` (created next to the database, kept): an advisory lock the operating system
/// releases when the process ends, so a crashed server leaves nothing to clean up. A separate
/// file, not the database: SQLite's own locks are on that, and on some file systems `flock` and
/// SQLite's `fcntl` locks are one mechanism.
fn lock_database(db: &std::path::Path) -> Result<std::fs::File, AppError> {
    let show = |p: &std::path::Path| p.display().to_string();
    let other = |what: &str, e: std::io::Error| {
        AppError::Other(format!("server.db {}: cannot take its lock file ({what}): {e}", show(db)))
    };
    let dir = db.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(std::path::Path::new("."));
    std::fs::create_dir_all(dir).map_err(|e| other("creating its directory", e))?;
    if db.file_name().is_none() {
        return Err(AppError::Other(format!("server.db {}: must name a file", show(db))));
    }
    // One lock file for every name of the database: a symbolic link to the file (one whose
    // target SQLite is yet to create too) locks the file it names. (Names through a linked
    // directory are one file to the kernel already; hard links are not caught.)
    let target = resolve_file(db).map_err(|e| other("resolving its path", e))?;
    let mut name = target.into_os_string();
    name.push(".lock");
    let lock_path = PathBuf::from(name);
    let file = std::fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(&lock_path)
        .map_err(|e| other(&show(&lock_path), e))?;
    match file.try_lock() {
        Ok(()) => Ok(file),
        Err(std::fs::TryLockError::WouldBlock) => Err(AppError::InUse { path: show(db), lock: show(&lock_path) }),
        Err(std::fs::TryLockError::Error(e)) => Err(other(&show(&lock_path), e)),
    }
}

/// The file `path` names, symbolic links followed, whether or not it exists yet: the canonical
/// path of an existing file, else of its directory joined with its name.
fn resolve_file(path: &std::path::Path) -> std::io::Result<PathBuf> {
    let mut p = path.to_path_buf();
    for _ in 0..40 {
        match std::fs::symlink_metadata(&p) {
            Ok(m) if m.file_type().is_symlink() => {
                let to = std::fs::read_link(&p)?;
                p = match p.parent() {
                    Some(dir) if to.is_relative() => dir.join(to),
                    _ => to,
                };
            }
            Ok(_) => return std::fs::canonicalize(&p),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                let dir = p.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(std::path::Path::new("."));
                let name = p.file_name().ok_or_else(|| std::io::Error::other("does not name a file"))?;
                return Ok(std::fs::canonicalize(dir)?.join(name));
            }
            Err(e) => return Err(e),
        }
    }
    Err(std::io::Error::other("too many levels of symbolic links"))
}

/// Binds the HTTP listener to the first address of `bind` that accepts, as
/// `TcpListener::bind` would. A non-zero `send_buffer` fixes the kernel send buffer of the
/// listening socket, which accepted connections inherit (Linux doubles the value for its own
/// bookkeeping), instead of letting each grow to the autotuning maximum: a WebSocket client that
/// stops reading then holds at most that much, and its send times out (and it is dropped) soon.
async fn listen(bind: &str, send_buffer: u32) -> std::io::Result<tokio::net::TcpListener> {
    let mut last = None;
    for addr in tokio::net::lookup_host(bind).await? {
        let attempt = (|| {
            let sock = if addr.is_ipv4() { tokio::net::TcpSocket::new_v4()? } else { tokio::net::TcpSocket::new_v6()? };
            sock.set_reuseaddr(true)?;
            if send_buffer > 0 {
                sock.set_send_buffer_size(send_buffer)?;
            }
            sock.bind(addr)?;
            sock.listen(1024)
        })();
        match attempt {
            Ok(l) => return Ok(l),
            Err(e) => last = Some(e),
        }
    }
    Err(last.unwrap_or_else(|| std::io::Error::new(std::io::ErrorKind::AddrNotAvailable, "no address to bind")))
}

/// The `grade` events that make the history's last grade change agree with the grade the
/// control task starts with (`starting`): an `ended` for a grade the history has in force but
/// the task has not (`lost` says why), an `in_force` for one the history does not have.
async fn grade_consistency(
    db: &Db,
    start_ms: i64,
    starting: Option<&task::AppliedGrade>,
    lost: &str,
) -> Result<Vec<EventRecord>, crate::history::HistoryError> {
    let filter = queries::EventFilter {
        since_ms: i64::MIN,
        until_ms: i64::MAX,
        kinds: &["grade"],
        limit: 1,
        newest_first: true,
        after: None,
        after_id: None,
        rejected: None,
    };
    let last = queries::events(db, filter).await?;
    let in_history = last.first().filter(|e| e.action.as_deref() == Some("in_force")).and_then(|e| e.new.clone());
    let mut out = Vec::new();
    match (&in_history, starting) {
        (Some(h), Some(g)) if *h == g.name => {}
        (Some(h), _) => {
            let why = match starting {
                Some(g) => format!("the saved control state has grade {} in force instead", g.name),
                None => lost.to_string(),
            };
            out.push(task::grade_event(start_ms, task::GradeChange::Ended { name: h, by: None }, why));
        }
        (None, _) => {}
    }
    if let Some(g) = starting.filter(|g| in_history.as_deref() != Some(g.name.as_str())) {
        let by = task::GradeChange::InForce { name: &g.name, by: &g.by };
        out.push(task::grade_event(start_ms, by, "from the saved control state at start-up".to_string()));
    }
    Ok(out)
}
