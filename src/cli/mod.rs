//! Command-line interface: argument parsing and the engineers' offline tools. `main.rs` only
//! calls [`run`].

use crate::control::design::{Design, design};
use crate::control::rls::{Fortescue, GainSign, Identifier, ModelChecks, RlsConfig};
use crate::control::{Carima, Constraints, ControlError, GpcTuning};
use clap::{Args, Parser, Subcommand, ValueEnum};
use serde::Serialize;
use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;

pub mod offline;
pub mod server;

/// filmline: cascade GPC of film thickness on a biaxial film line.
#[derive(Debug, Parser)]
#[command(name = "filmline", version, about)]
pub struct Cli {
    /// What to do (default: serve).
    #[command(subcommand)]
    pub command: Option<Command>,
}

/// Subcommands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Run the HMI server on a simulated or CAN-connected line (the default command).
    Serve(server::ServeArgs),
    /// Manage users (`filmline user add NAME --role R`).
    User(server::UserArgs),
    /// A virtual CAN bus (socketcand protocol) for the HMI, the simulated line and other tools.
    CanHub(server::HubArgs),
    /// The simulated line as drive and gauge nodes on a CAN bus.
    LineSim(server::LineSimArgs),
    /// GPC design: step response, G, K and the closed loop of a model.
    Design(DesignArgs),
    /// Identify a CARIMA model from a `u,y` CSV with VFF-RLS.
    Identify(IdentifyArgs),
    /// Run a scenario against the simulated line, faster than real time, and print KPIs.
    Simulate(offline::SimulateArgs),
    /// Run a scenario (or the whole library) with CGPC, PI cascade and single-loop GPC side by side.
    Compare(offline::CompareArgs),
}

/// `filmline design` arguments.
#[derive(Debug, Args)]
#[command(allow_negative_numbers = true)]
pub struct DesignArgs {
    /// A polynomial `1,a1,…,a_na`.
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true, required = true)]
    pub a: Vec<f64>,
    /// B polynomial `b0,…,b_{nb-1}`.
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true, required = true)]
    pub b: Vec<f64>,
    /// Dead time d ≥ 1 (samples).
    #[arg(long, default_value_t = 1)]
    pub delay: usize,
    /// T-filter polynomial `1,t1,…` (default 1).
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
    pub t: Option<Vec<f64>>,
    /// Minimum costing horizon N1.
    #[arg(long, default_value_t = 1)]
    pub n1: usize,
    /// Maximum costing horizon N2.
    #[arg(long)]
    pub n2: usize,
    /// Control horizon Nu.
    #[arg(long, default_value_t = 1)]
    pub nu: usize,
    /// Move weighting λ.
    #[arg(long)]
    pub lambda: f64,
    /// Reference-trajectory filter α in [0, 1).
    #[arg(long, default_value_t = 0.0)]
    pub alpha: f64,
    /// Closed-loop samples to simulate.
    #[arg(long, default_value_t = 30)]
    pub samples: usize,
    /// Lower input bound for the closed loop.
    #[arg(long, allow_hyphen_values = true)]
    pub u_min: Option<f64>,
    /// Upper input bound for the closed loop.
    #[arg(long, allow_hyphen_values = true)]
    pub u_max: Option<f64>,
    /// Bound on |Δu| per sample for the closed loop.
    #[arg(long)]
    pub du_max: Option<f64>,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    pub json: bool,
}

/// Expected gain sign for `identify`.
#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum GainSignArg {
    /// Output falls when the input rises.
    Negative,
    /// Output rises with the input.
    Positive,
    /// Either sign.
    Any,
}

/// `filmline identify` arguments.
#[derive(Debug, Args)]
#[command(allow_negative_numbers = true)]
pub struct IdentifyArgs {
    /// CSV file with a header row and columns `u` and `y` (optionally `t`).
    #[arg(long)]
    pub csv: PathBuf,
    /// Order of A.
    #[arg(long)]
    pub na: usize,
    /// Number of B coefficients.
    #[arg(long)]
    pub nb: usize,
    /// Dead time d ≥ 1 (samples).
    #[arg(long, default_value_t = 1)]
    pub delay: usize,
    /// Lower bound of the variable forgetting factor.
    #[arg(long, default_value_t = 0.8)]
    pub beta_min: f64,
    /// Fortescue information bound Σ0 (noise variance × memory length, data units²).
    #[arg(long, default_value_t = 1.0)]
    pub sigma0: f64,
    /// Initial covariance P0 = p0·I.
    #[arg(long, default_value_t = 1e6)]
    pub p0: f64,
    /// Expected sign of the steady-state gain for the checks.
    #[arg(long, value_enum, default_value_t = GainSignArg::Any)]
    pub expect_gain: GainSignArg,
    /// Largest accepted |gain| for the checks.
    #[arg(long, default_value_t = 1e6)]
    pub gain_max: f64,
}

/// A failure that names the argument at fault (exit code 2).
#[derive(Debug, thiserror::Error)]
#[error("{arg}: {message}")]
pub struct ArgError {
    /// The argument, as typed (`--lambda`).
    pub arg: String,
    /// What is wrong.
    pub message: String,
}

impl ArgError {
    pub(crate) fn new(arg: &str, message: impl Into<String>) -> Self {
        Self { arg: arg.to_string(), message: message.into() }
    }
    fn from_control(e: ControlError) -> Self {
        let arg = match e.field() {
            // Derived settings are reported against the option they come from.
            Some("trace_max") => "--p0".to_string(),
            Some("gain_max_abs") => "--gain-max".to_string(),
            Some(f) => format!("--{}", f.replace('_', "-")),
            None => "arguments".to_string(),
        };
        let message = match e {
            ControlError::Invalid { message, .. } => message,
            other => other.to_string(),
        };
        Self { arg, message }
    }
}

/// Parses the command line and runs it.
pub fn run() -> ExitCode {
    let cli = match Cli::try_parse() {
        Ok(cli) => cli,
        Err(e) if e.use_stderr() => {
            // One line naming the argument, as for every other bad argument.
            let text = e.to_string();
            let first: Vec<&str> = text.lines().take_while(|l| !l.trim().is_empty()).map(str::trim).collect();
            eprintln!("{}", first.join(" "));
            return ExitCode::from(2);
        }
        Err(e) => {
            // --help and --version.
            let _ = e.print();
            return ExitCode::SUCCESS;
        }
    };
    let result = match cli.command {
        None => server::run_serve(&server::ServeArgs::default()),
        Some(Command::Serve(args)) => server::run_serve(&args),
        Some(Command::User(args)) => server::run_user(&args),
        Some(Command::CanHub(args)) => server::run_hub(&args),
        Some(Command::LineSim(args)) => server::run_line_sim(&args),
        Some(Command::Design(args)) => run_design(&args),
        Some(Command::Identify(args)) => run_identify(&args),
        Some(Command::Simulate(args)) => offline::run_simulate(&args),
        Some(Command::Compare(args)) => offline::run_compare(&args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(2)
        }
    }
}

/// Runs `filmline design` and prints to stdout.
pub fn run_design(args: &DesignArgs) -> Result<(), ArgError> {
    let out = design_output(args)?;
    let mut stdout = std::io::stdout().lock();
    let res = if args.json {
        writeln!(stdout, "{}", serde_json::to_string(&out).unwrap_or_default())
    } else {
        write_design_table(&mut stdout, &out)
    };
    res.map_err(|e| ArgError::new("stdout", e.to_string()))
}

/// The `design` computation from CLI arguments.
pub fn design_output(args: &DesignArgs) -> Result<Design, ArgError> {
    let mut model = Carima::new(&args.a, &args.b, args.delay).map_err(ArgError::from_control)?;
    if let Some(t) = &args.t {
        model = model.with_t_filter(t).map_err(ArgError::from_control)?;
    }
    let tuning = GpcTuning { n1: args.n1, n2: args.n2, nu: args.nu, lambda: args.lambda, alpha: args.alpha };
    let constraints = Constraints {
        u_min: args.u_min.unwrap_or(f64::NEG_INFINITY),
        u_max: args.u_max.unwrap_or(f64::INFINITY),
        du_max: args.du_max.unwrap_or(f64::INFINITY),
    };
    design(&model, tuning, constraints, args.samples).map_err(ArgError::from_control)
}

fn write_design_table(w: &mut impl Write, d: &Design) -> std::io::Result<()> {
    writeln!(w, "step response g_k:")?;
    for (k, g) in d.step_response.iter().enumerate() {
        writeln!(w, "  g_{:<3} {:>12.6}", k + 1, g)?;
    }
    writeln!(w, "G ({} × {}):", d.g_matrix.len(), d.g_matrix.first().map_or(0, Vec::len))?;
    for row in &d.g_matrix {
        let cells: Vec<String> = row.iter().map(|v| format!("{v:>10.6}")).collect();
        writeln!(w, "  [{}]", cells.join(" "))?;
    }
    let k: Vec<String> = d.gain.iter().map(|v| format!("{v:.6}")).collect();
    writeln!(w, "K = [{}]", k.join(", "))?;
    writeln!(w, "closed loop (unit setpoint step at t = 0):")?;
    writeln!(w, "  {:>4} {:>12} {:>12}", "t", "y", "u")?;
    for (t, (y, u)) in d.closed_loop.y.iter().zip(&d.closed_loop.u).enumerate() {
        writeln!(w, "  {t:>4} {y:>12.6} {u:>12.6}")?;
    }
    Ok(())
}

/// Result of `filmline identify`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct IdentifyOutput {
    /// `[1, a1 … a_na]`.
    pub a: Vec<f64>,
    /// `[b0 … b_{nb−1}]`.
    pub b: Vec<f64>,
    /// Dead time.
    pub delay: usize,
    /// Forgetting factor of the last update.
    pub forgetting_factor: f64,
    /// RMS of the one-step residual `Δy − φᵀθ` of the final model over the data.
    pub residual_rms: f64,
    /// Steady-state gain `B(1)/A(1)`, when finite.
    pub gain: Option<f64>,
    /// Whether the final model passed the checks.
    pub passed_checks: bool,
    /// Why not, when not.
    pub rejection: Option<String>,
    /// Rows read.
    pub samples: usize,
    /// Parameter updates made.
    pub updates: u64,
}

/// Runs `filmline identify` and prints JSON.
pub fn run_identify(args: &IdentifyArgs) -> Result<(), ArgError> {
    let out = identify_output(args)?;
    println!("{}", serde_json::to_string(&out).unwrap_or_default());
    Ok(())
}

/// Reads the CSV's `u` and `y` columns.
pub fn read_uy_csv(path: &std::path::Path) -> Result<(Vec<f64>, Vec<f64>), ArgError> {
    let mut rdr = csv::ReaderBuilder::new()
        .trim(csv::Trim::All)
        .from_path(path)
        .map_err(|e| ArgError::new("--csv", e.to_string()))?;
    let headers = rdr.headers().map_err(|e| ArgError::new("--csv", e.to_string()))?.clone();
    let col = |name: &str| headers.iter().position(|h| h.eq_ignore_ascii_case(name));
    let (Some(iu), Some(iy)) = (col("u"), col("y")) else {
        return Err(ArgError::new("--csv", "header must name columns `u` and `y`"));
    };
    let (mut u, mut y) = (Vec::new(), Vec::new());
    for (i, rec) in rdr.records().enumerate() {
        let rec = rec.map_err(|e| ArgError::new("--csv", e.to_string()))?;
        let parse = |idx: usize, name: &str| -> Result<f64, ArgError> {
            let s = rec.get(idx).unwrap_or("");
            s.parse::<f64>().ok().filter(|v| v.is_finite()).ok_or_else(|| {
                ArgError::new("--csv", format!("row {}: column `{name}` is not a finite number: {s:?}", i + 2))
            })
        };
        u.push(parse(iu, "u")?);
        y.push(parse(iy, "y")?);
    }
    if u.len() < 2 {
        return Err(ArgError::new("--csv", "needs at least two data rows"));
    }
    Ok((u, y))
}

/// The `identify` computation from CLI arguments.
pub fn identify_output(args: &IdentifyArgs) -> Result<IdentifyOutput, ArgError> {
    let cfg = RlsConfig {
        na: args.na,
        nb: args.nb,
        delay: args.delay,
        beta_min: args.beta_min,
        sigma0: args.sigma0,
        p0: args.p0,
        trace_max: args.p0 * (args.na + args.nb).max(1) as f64 * 10.0,
        excitation_min: 0.0,
        dead_zone: 0.0,
    };
    let checks = ModelChecks {
        gain_sign: match args.expect_gain {
            GainSignArg::Negative => GainSign::Negative,
            GainSignArg::Positive => GainSign::Positive,
            GainSignArg::Any => GainSign::Any,
        },
        gain_min_abs: 0.0,
        gain_max_abs: args.gain_max,
        pole_radius_max: 1.0,
        inverse_response_max: f64::INFINITY,
    };
    let zeros = vec![0.0; cfg.n_params()];
    let mut ident = Identifier::from_theta(cfg, checks, Fortescue { sigma0: cfg.sigma0 }, &zeros)
        .map_err(ArgError::from_control)?;
    let (u, y) = read_uy_csv(&args.csv)?;
    let mut beta = 1.0;
    for t in 0..u.len() {
        let u_prev = if t == 0 { u[0] } else { u[t - 1] };
        let r = ident.update(Some(y[t]), u_prev, None);
        if r.updated {
            beta = r.beta;
        }
    }
    let theta = ident.theta().to_vec();
    let (a_tail, b) = theta.split_at(cfg.na);
    // One-step residual of the final model on the incremental data.
    let (na, d) = (cfg.na, cfg.delay);
    let mut sq = 0.0;
    let mut n = 0usize;
    let start = (na + 1).max(d + cfg.nb);
    for t in start..u.len() {
        let dy = |k: usize| y[k] - y[k - 1];
        let du = |k: usize| u[k] - u[k - 1];
        let mut pred = 0.0;
        for i in 1..=na {
            pred -= a_tail[i - 1] * dy(t - i);
        }
        for (k, bk) in b.iter().enumerate() {
            pred += bk * du(t - d - k);
        }
        let e = dy(t) - pred;
        sq += e * e;
        n += 1;
    }
    let residual_rms = if n > 0 { (sq / n as f64).sqrt() } else { 0.0 };
    let check = checks.check(a_tail, b);
    let mut a = vec![1.0];
    a.extend_from_slice(a_tail);
    let a1: f64 = a.iter().sum();
    let gain = Some(b.iter().sum::<f64>() / a1).filter(|g| g.is_finite());
    Ok(IdentifyOutput {
        a,
        b: b.to_vec(),
        delay: d,
        forgetting_factor: beta,
        residual_rms,
        gain,
        passed_checks: check.is_ok(),
        rejection: check.err().map(|r| r.to_string()),
        samples: u.len(),
        updates: ident.updates(),
    })
}
