//! `filmline serve` and `filmline user add`.

use super::ArgError;
use crate::api::auth::{Role, check_user, hash_password};
use crate::app::Application;
use crate::config::{Config, DEFAULT_TOML, apply_env, parse_table};
use crate::history::{Db, queries};
use clap::{Args, Subcommand};
use std::io::BufRead;
use std::path::PathBuf;

/// `filmline serve` arguments; each overrides `config/default.toml` and `FILMLINE_*`.
#[derive(Debug, Args, Default)]
#[command(allow_negative_numbers = true)]
pub struct ServeArgs {
    /// Configuration file instead of the shipped defaults.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Listen address (server.bind).
    #[arg(long)]
    pub bind: Option<String>,
    /// SQLite file (server.db).
    #[arg(long)]
    pub db: Option<String>,
    /// Line time per real time (server.speedup).
    #[arg(long)]
    pub speedup: Option<f64>,
    /// `sim` or `can` (server.line).
    #[arg(long)]
    pub line: Option<String>,
    /// Bus for `--line can`: socketcand://HOST:PORT/BUS or socketcan:IFACE (server.can).
    #[arg(long)]
    pub can: Option<String>,
}

/// `filmline can-hub` arguments.
#[derive(Debug, Args)]
pub struct HubArgs {
    /// Address to listen on.
    #[arg(long, default_value = "127.0.0.1:29536")]
    pub listen: String,
}

/// `filmline line-sim` arguments.
#[derive(Debug, Args)]
#[command(allow_negative_numbers = true)]
pub struct LineSimArgs {
    /// Bus: socketcand://HOST:PORT/BUS or socketcan:IFACE.
    #[arg(long)]
    pub can: String,
    /// Scenario whose simulator settings and noise processes to use (its timed events are not played).
    #[arg(long)]
    pub scenario: Option<PathBuf>,
    /// Line time per real time.
    #[arg(long, default_value_t = 1.0)]
    pub speedup: f64,
    /// Drive watchdog: no valid DriveCmd for this long trips the drive (ms).
    #[arg(long, default_value_t = 500)]
    pub watchdog_ms: u64,
    /// The nodes this process plays: any of drive, gauge1, gauge2 (the others may run as other
    /// line-sim processes on the same bus).
    #[arg(long, default_value = "drive,gauge1,gauge2")]
    pub nodes: String,
}

/// `filmline user …`.
#[derive(Debug, Args)]
pub struct UserArgs {
    /// What to do.
    #[command(subcommand)]
    pub action: UserAction,
}

/// User actions.
#[derive(Debug, Subcommand)]
pub enum UserAction {
    /// Create or replace a user; the password comes from FILMLINE_USER_PASSWORD or stdin.
    Add {
        /// User name.
        name: String,
        /// viewer, operator, engineer or admin.
        #[arg(long)]
        role: String,
        /// Configuration file (for server.db).
        #[arg(long)]
        config: Option<PathBuf>,
        /// SQLite file instead of server.db.
        #[arg(long)]
        db: Option<String>,
    },
}

/// The configuration `serve` runs with: file (or shipped), then `FILMLINE_*`, then flags.
pub fn load_config(
    path: Option<&std::path::Path>,
    env: impl IntoIterator<Item = (String, String)>,
    flags: &[(&str, toml::Value)],
) -> Result<Config, ArgError> {
    let text = match path {
        Some(p) => {
            std::fs::read_to_string(p).map_err(|e| ArgError::new("--config", format!("{}: {e}", p.display())))?
        }
        None => DEFAULT_TOML.to_string(),
    };
    let config_arg = if path.is_some() { "--config" } else { "config" };
    let mut table = parse_table(&text).map_err(|e| ArgError::new(config_arg, e.to_string()))?;
    let from_env = apply_env(&mut table, env).map_err(|e| ArgError::new(&e.key, e.message))?;
    let server = table.entry("server").or_insert_with(|| toml::Value::Table(toml::Table::new()));
    if let toml::Value::Table(t) = server {
        for (k, v) in flags {
            t.insert((*k).to_string(), v.clone());
        }
    }
    Config::from_table(table).map_err(|e| {
        // Named by where the value came from: the flag given, else the variable that set it,
        // else the file. A source is related to the key, or to a table holding it (a variable
        // may set an inline table). A key under the one at fault is not: a field missing from
        // `[server]` is the file's, not `--bind`'s.
        let related = |key: &str| key == e.key || e.key.strip_prefix(key).is_some_and(|r| r.starts_with('.'));
        let flag = flags
            .iter()
            .find(|(k, _)| related(&format!("server.{k}")))
            .map(|(k, _)| format!("--{}", k.replace('_', "-")));
        let var = from_env.iter().rev().find(|(key, _)| related(key)).map(|(_, name)| name.clone());
        let arg = flag.or(var).unwrap_or_else(|| config_arg.to_string());
        ArgError::new(&arg, e.to_string())
    })
}

/// A line on stdout that cannot fail the program: a closed pipe (`filmline serve | tee log`,
/// `tee` stopped first) would make `println!` panic, and the stop that went well exit 101.
fn say(line: &str) {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    let _ = writeln!(out, "{line}").and_then(|()| out.flush());
}

/// The `FILMLINE_*` variables of the environment. One that is not Unicode is refused by name;
/// the rest of the environment is not this program's to judge (`std::env::vars` would panic on
/// any variable that is not Unicode).
fn filmline_env() -> Result<Vec<(String, String)>, ArgError> {
    let mut vars = Vec::new();
    for (k, v) in std::env::vars_os() {
        let Some(name) = k.to_str().filter(|n| n.starts_with("FILMLINE_")) else { continue };
        let value = v.into_string().map_err(|_| ArgError::new(name, "is not valid UTF-8"))?;
        vars.push((name.to_string(), value));
    }
    Ok(vars)
}

fn runtime() -> Result<tokio::runtime::Runtime, ArgError> {
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .map_err(|e| ArgError::new("runtime", e.to_string()))
}

/// Runs the server until Ctrl-C / SIGTERM.
pub fn run_serve(args: &ServeArgs) -> Result<(), ArgError> {
    let mut flags = Vec::new();
    if let Some(b) = &args.bind {
        flags.push(("bind", toml::Value::String(b.clone())));
    }
    if let Some(d) = &args.db {
        flags.push(("db", toml::Value::String(d.clone())));
    }
    if let Some(s) = args.speedup {
        flags.push(("speedup", toml::Value::Float(s)));
    }
    if let Some(l) = &args.line {
        flags.push(("line", toml::Value::String(l.clone())));
    }
    if let Some(c) = &args.can {
        flags.push(("can", toml::Value::String(c.clone())));
    }
    let cfg = load_config(args.config.as_deref(), filmline_env()?, &flags)?;
    // The bus of a CAN line: given for a simulated one it would be taken and never used.
    if args.can.is_some() && cfg.server.line != "can" {
        return Err(ArgError::new(
            "--can",
            format!("the line is {:?}: --can is the bus of --line can", cfg.server.line),
        ));
    }
    runtime()?.block_on(async move {
        // Caught before the line saying it serves: a supervisor may signal as soon as it reads it.
        let signals = crate::app::StopSignals::new();
        let app = Application::build(cfg.clone()).await.map_err(|e| ArgError::new("serve", e.to_string()))?;
        say(&format!(
            "filmline: serving http://{} ({} line, speed-up {}, history {})",
            app.addr(),
            cfg.server.line,
            cfg.server.speedup,
            cfg.server.db
        ));
        if let Some(p) = &app.generated_admin_password {
            say(&format!(
                "filmline: created user `admin` with password {p} (shown once; set FILMLINE_ADMIN_PASSWORD to choose it)"
            ));
        }
        let report = app.run_until_stopped(signals).await;
        if report.clean() {
            say(&format!("filmline: stopped ({report})"));
        } else if report.unexpected.is_some() || !report.failed.is_empty() || report.cut_short {
            // Non-zero, so a supervisor restarts a server whose task died.
            return Err(ArgError::new("serve", format!("stopped, not cleanly: {report}")));
        } else {
            eprintln!("filmline: stopped, history lost: {report}");
        }
        Ok(())
    })
}

/// `filmline user add`.
pub fn run_user(args: &UserArgs) -> Result<(), ArgError> {
    let UserAction::Add { name, role, config, db } = &args.action;
    let r = Role::parse(role).ok_or_else(|| ArgError::new("--role", "one of viewer, operator, engineer, admin"))?;
    let mut flags = Vec::new();
    if let Some(d) = db {
        flags.push(("db", toml::Value::String(d.clone())));
    }
    let cfg = load_config(config.as_deref(), filmline_env()?, &flags)?;
    let password = match std::env::var("FILMLINE_USER_PASSWORD") {
        Ok(p) => p,
        Err(_) => {
            eprintln!("password for {name}:");
            let mut line = String::new();
            std::io::stdin().lock().read_line(&mut line).map_err(|e| ArgError::new("password", e.to_string()))?;
            line.trim_end_matches(['\r', '\n']).to_string()
        }
    };
    let refused = |e: crate::api::error::ApiError| ArgError::new(e.field.as_deref().unwrap_or("name"), e.message);
    // Checked before the database is opened (which would create it): everything but the rule
    // that only a new name must follow, and that one too when there is no database yet.
    check_user(name, &password, true).map_err(refused)?;
    let new_rule = check_user(name, &password, false);
    let db_path = std::path::Path::new(&cfg.server.db);
    if !db_path.exists() {
        new_rule.clone().map_err(refused)?;
    }
    let hash = hash_password(&password).map_err(|e| ArgError::new("password", e))?;
    runtime()?.block_on(async {
        let db = Db::open(db_path).await.map_err(|e| ArgError::new("--db", e.to_string()))?;
        // An existing account keeps its name, even one an older rule allowed.
        if let Err(e) = new_rule {
            let existing = queries::user(&db, name).await.map_err(|e| ArgError::new("--db", e.to_string()));
            if !matches!(existing, Ok(Some(_))) {
                db.close().await;
                return Err(existing.err().unwrap_or_else(|| refused(e)));
            }
        }
        let saved = queries::put_user(&db, name, r.as_str(), &hash, crate::api::now_ms())
            .await
            .map_err(|e| ArgError::new("--db", e.to_string()))?;
        db.close().await;
        if !saved {
            return Err(ArgError::new("--role", format!("{name} is the last admin; make another admin first")));
        }
        say(&format!("user {name} ({}) saved in {}", r.as_str(), cfg.server.db));
        Ok(())
    })
}

/// `filmline can-hub`: a virtual CAN bus speaking socketcand to any number of clients.
pub fn run_hub(args: &HubArgs) -> Result<(), ArgError> {
    runtime()?.block_on(async {
        let listener =
            tokio::net::TcpListener::bind(&args.listen).await.map_err(|e| ArgError::new("--listen", e.to_string()))?;
        let addr = listener.local_addr().map_err(|e| ArgError::new("--listen", e.to_string()))?;
        let mut signals = crate::app::StopSignals::new();
        say(&format!("filmline can-hub: socketcand on {addr} (bus name: any)"));
        let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
        let stats = std::sync::Arc::new(crate::can::socketcand::HubStats::default());
        let hub = tokio::spawn(crate::can::socketcand::hub(listener, stats.clone(), stop_rx));
        signals.recv().await;
        let _ = stop_tx.send(true);
        let _ = hub.await;
        say(&format!("filmline can-hub: stopped; {}", stats.summary()));
        Ok(())
    })
}

/// `filmline line-sim`: the simulated line as CAN nodes.
pub fn run_line_sim(args: &LineSimArgs) -> Result<(), ArgError> {
    if !(args.speedup >= 0.01 && args.speedup <= 10_000.0) {
        return Err(ArgError::new("--speedup", "must be within [0.01, 10000]"));
    }
    if !(50..=60_000).contains(&args.watchdog_ms) {
        return Err(ArgError::new("--watchdog-ms", "must be within [50, 60000]"));
    }
    let nodes = crate::plant::can_node::Nodes::parse(&args.nodes).map_err(|e| ArgError::new("--nodes", e))?;
    let (sim_cfg, noise) = match &args.scenario {
        Some(p) => {
            let base = parse_table(DEFAULT_TOML).map_err(|e| ArgError::new("config", e.to_string()))?;
            let s = super::offline::load_scenario(p, &base, None)?;
            (s.config.sim.clone(), s.initial_disturbances())
        }
        None => (Config::shipped().map_err(|e| ArgError::new("config", e.to_string()))?.sim, Default::default()),
    };
    let mut sim = crate::plant::sim::SimLine::new(sim_cfg).map_err(|e| ArgError::new("--scenario", e.to_string()))?;
    // The scenario's noise processes run; its timed events are the runner's, not played here.
    sim.set_disturbances(noise).map_err(|e| ArgError::new("--scenario", e.to_string()))?;
    runtime()?.block_on(async {
        let port = crate::can::bus::open(&args.can).await.map_err(|e| ArgError::new("--can", e.to_string()))?;
        let mut signals = crate::app::StopSignals::new();
        say(&format!("filmline line-sim: {} on {} at speed-up {}", args.nodes, args.can, args.speedup));
        let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
        let watchdog = std::time::Duration::from_millis(args.watchdog_ms);
        let mut node =
            tokio::spawn(crate::plant::can_node::run_nodes(sim, port, nodes, args.speedup, watchdog, stop_rx));
        tokio::select! {
            _ = signals.recv() => {}
            _ = &mut node => return Err(ArgError::new("--can", "the bus connection closed")),
        }
        let _ = stop_tx.send(true);
        let _ = node.await;
        Ok(())
    })
}
