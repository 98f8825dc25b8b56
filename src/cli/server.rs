//! `filmline serve` and `filmline user add`.

use super::ArgError;
use crate::api::auth::{Role, check_new_user, hash_password};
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
    let mut table = parse_table(&text).map_err(|e| ArgError::new("--config", e.to_string()))?;
    apply_env(&mut table, env).map_err(|e| ArgError::new("environment", e.to_string()))?;
    let server = table.entry("server").or_insert_with(|| toml::Value::Table(toml::Table::new()));
    if let toml::Value::Table(t) = server {
        for (k, v) in flags {
            t.insert((*k).to_string(), v.clone());
        }
    }
    Config::from_table(table).map_err(|e| {
        let arg = match e.key.as_str() {
            "server.bind" => "--bind",
            "server.db" => "--db",
            "server.speedup" => "--speedup",
            "server.line" => "--line",
            _ => "config",
        };
        ArgError::new(arg, e.to_string())
    })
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
    let cfg = load_config(args.config.as_deref(), std::env::vars(), &flags)?;
    runtime()?.block_on(async move {
        let app = Application::build(cfg.clone()).await.map_err(|e| ArgError::new("serve", e.to_string()))?;
        println!("filmline: serving http://{} ({} line, speed-up {}, history {})", app.addr(), cfg.server.line, cfg.server.speedup, cfg.server.db);
        if let Some(p) = &app.generated_admin_password {
            println!("filmline: created user `admin` with password {p} (shown once; set FILMLINE_ADMIN_PASSWORD to choose it)");
        }
        app.run_until_signal().await;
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
    let cfg = load_config(config.as_deref(), std::env::vars(), &flags)?;
    let password = match std::env::var("FILMLINE_USER_PASSWORD") {
        Ok(p) => p,
        Err(_) => {
            eprintln!("password for {name}:");
            let mut line = String::new();
            std::io::stdin().lock().read_line(&mut line).map_err(|e| ArgError::new("password", e.to_string()))?;
            line.trim_end_matches(['\r', '\n']).to_string()
        }
    };
    check_new_user(name, &password).map_err(|e| ArgError::new(e.field.as_deref().unwrap_or("name"), e.message))?;
    let hash = hash_password(&password).map_err(|e| ArgError::new("password", e))?;
    runtime()?.block_on(async {
        let db =
            Db::open(std::path::Path::new(&cfg.server.db)).await.map_err(|e| ArgError::new("--db", e.to_string()))?;
        queries::put_user(&db, name, r.as_str(), &hash, crate::api::now_ms())
            .await
            .map_err(|e| ArgError::new("--db", e.to_string()))?;
        db.close().await;
        println!("user {name} ({}) saved in {}", r.as_str(), cfg.server.db);
        Ok(())
    })
}
