//! Command-line interface: argument parsing and the engineers' offline tools. `main.rs` only
//! calls [`run`].

use crate::control::batch::{self, Sample};
use crate::control::design::{DIVERGED, DesignReport, design, pi_design};
use crate::control::pid::PiTuning;
use crate::control::rls::{GainSign, ModelChecks, RlsConfig};
use crate::control::robust::{Guideline, MAX_DELAY_MARGIN, Robustness};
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
    /// Minimum-variance benchmark (Harris index) of a loop from logged data.
    Assess(AssessArgs),
    /// Run a scenario against the simulated line, faster than real time, and print KPIs.
    Simulate(offline::SimulateArgs),
    /// Run a scenario (or the whole library) with CGPC, PI cascade and single-loop GPC side by side.
    Compare(offline::CompareArgs),
}

/// `filmline design` arguments.
#[derive(Debug, Args)]
#[command(allow_negative_numbers = true)]
pub struct DesignArgs {
    /// A polynomial `1,a1,…,a_na` (once: a second `--a` is refused, not appended).
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true, required = true, action = clap::ArgAction::Set)]
    pub a: Vec<f64>,
    /// B polynomial `b0,…,b_{nb-1}`.
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true, required = true, action = clap::ArgAction::Set)]
    pub b: Vec<f64>,
    /// Dead time d ≥ 1 (samples).
    #[arg(long, default_value_t = 1)]
    pub delay: usize,
    /// T-filter polynomial `1,t1,…` (default 1).
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true, action = clap::ArgAction::Set)]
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
    /// A PI's gain Kc to compare on the same model (with `--pi-ti-s` and `--period-s`).
    #[arg(long, allow_hyphen_values = true, requires_all = ["pi_ti_s", "period_s"])]
    pub pi_kc: Option<f64>,
    /// That PI's integral time τI (s).
    #[arg(long, requires = "pi_kc")]
    pub pi_ti_s: Option<f64>,
    /// The loop's sample time (s), for the PI.
    #[arg(long, requires = "pi_kc")]
    pub period_s: Option<f64>,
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

/// `filmline assess` arguments.
#[derive(Debug, Args)]
#[command(allow_negative_numbers = true)]
pub struct AssessArgs {
    /// CSV file with a header row: one row per loop sample, equally spaced (a historian export of
    /// any loop, or the CSV of `filmline simulate --out`). Rows left out (empty measurement, or
    /// not selected by `--where`) join the series there; the output counts those gaps.
    #[arg(long)]
    pub csv: PathBuf,
    /// Column of the measurement.
    #[arg(long, default_value = "y")]
    pub column: String,
    /// Column of the setpoint (default: `--setpoint`, or else the measurement's mean).
    #[arg(long)]
    pub sp_column: Option<String>,
    /// A constant setpoint.
    #[arg(long, allow_hyphen_values = true, conflicts_with = "sp_column")]
    pub setpoint: Option<f64>,
    /// Only rows where a column has a value, `COLUMN=VALUE` (e.g. `phase=run` for the
    /// production part of a `simulate` CSV).
    #[arg(long = "where")]
    pub filter: Option<String>,
    /// The loop's dead time d ≥ 1 in samples: a move first shows in the measurement d samples
    /// later (for a filmline inner loop, the model's `delay`).
    #[arg(long)]
    pub delay: usize,
    /// Order of the AR model fitted to the deviation.
    #[arg(long, default_value_t = 16)]
    pub order: usize,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    pub json: bool,
}

/// Result of `filmline assess`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct AssessOutput {
    /// Samples used.
    pub samples: usize,
    /// Rows without a measurement (empty cell), left out.
    pub skipped_rows: usize,
    /// Mean deviation (measurement units).
    pub mean: f64,
    /// Two standard deviations of the deviation (measurement units).
    pub two_sigma: f64,
    /// Two standard deviations a minimum-variance controller would leave.
    pub mv_two_sigma: f64,
    /// Harris index `σ²_mv / E[e²]` (1: no controller could do better with this delay).
    pub harris: f64,
    /// How much of the RMS deviation (offset included) a minimum-variance controller would
    /// remove, `1 − √η`, 0…1.
    pub achievable_reduction: f64,
    /// Places where rows were left out between used ones (no measurement, or not selected by
    /// `--where`): the series is joined there, which the fit takes as consecutive samples.
    pub joined_gaps: usize,
    /// `two_sigma` in percent of the mean setpoint, when there is one.
    pub two_sigma_pct: Option<f64>,
    /// Delay assumed.
    pub delay: usize,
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
        Some(Command::Assess(args)) => run_assess(&args),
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
pub fn design_output(args: &DesignArgs) -> Result<DesignReport, ArgError> {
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
    let gpc = design(&model, tuning, constraints, args.samples).map_err(ArgError::from_control)?;
    let pi = match (args.pi_kc, args.pi_ti_s, args.period_s) {
        (Some(kc), Some(ti_s), Some(period_s)) => {
            Some(pi_design(&model, PiTuning { kc, ti_s }, period_s).map_err(|e| match e {
                ControlError::Invalid { field: "kc", message } => ArgError::new("--pi-kc", message),
                ControlError::Invalid { field: "ti_s", message } => ArgError::new("--pi-ti-s", message),
                ControlError::Invalid { field: "period_s", message } => ArgError::new("--period-s", message),
                other => ArgError::from_control(other),
            })?)
        }
        _ => None,
    };
    Ok(DesignReport { gpc, pi })
}

fn write_design_table(w: &mut impl Write, out: &DesignReport) -> std::io::Result<()> {
    let d = &out.gpc;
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
    if let Some(t) = d.closed_loop.diverged_at {
        writeln!(w, "  the closed loop diverges: |y| passed {:e} at t = {t}, the simulation stopped", DIVERGED)?;
    }
    let poly = |p: &[f64]| p.iter().map(|v| format!("{v:.6}")).collect::<Vec<_>>().join(", ");
    writeln!(
        w,
        "control law (unconstrained): R Δu = −S y + …, R = [{}], S = [{}]",
        poly(&d.controller.r),
        poly(&d.controller.s)
    )?;
    write_robustness(w, &d.robustness, &d.below_guideline)?;
    if let Some(pi) = &out.pi {
        writeln!(w, "PI on the same model: R = [{}], S = [{}]", poly(&pi.controller.r), poly(&pi.controller.s))?;
        write_robustness(w, &pi.robustness, &pi.below_guideline)?;
    }
    Ok(())
}

/// The margins block of the `design` table, and which fall short of the usual guideline.
fn write_robustness(w: &mut impl Write, r: &Robustness, below: &[&str]) -> std::io::Result<()> {
    let r_txt = format!("{:.4}", r.pole_radius);
    if !r.closed_loop_stable {
        writeln!(w, "robustness: the closed loop is unstable with the model as plant (largest pole |z| = {r_txt})")?;
        return Ok(());
    }
    writeln!(w, "robustness (model as plant, unconstrained):")?;
    writeln!(w, "  slowest closed-loop pole |z|  {r_txt}")?;
    let gain = match (r.gain_margin_low, r.gain_margin) {
        (Some(lo), Some(hi)) => format!("×{lo:.2} … ×{hi:.2}"),
        (None, Some(hi)) => format!("up to ×{hi:.2}"),
        (Some(lo), None) => format!("above ×{lo:.2}"),
        (None, None) => "any (no limit found)".into(),
    };
    writeln!(w, "  plant gain the loop stands    {gain}")?;
    match (r.phase_margin_deg, r.crossover_rad_per_sample) {
        (Some(pm), Some(wc)) => writeln!(w, "  phase margin                  {pm:.1}° at {wc:.4} rad/sample")?,
        _ => writeln!(w, "  phase margin                  — (|L| never crosses 1)")?,
    }
    match r.delay_margin_samples {
        Some(n) => writeln!(w, "  extra dead time it stands     {n} sample(s)")?,
        None => writeln!(w, "  extra dead time it stands     at least {MAX_DELAY_MARGIN} samples")?,
    }
    if let Some(m) = r.modulus_margin {
        writeln!(w, "  modulus margin min|1 + L|     {m:.2} (sensitivity peak {:.2})", 1.0 / m)?;
    }
    let g = Guideline::USUAL;
    let guide = format!(
        "gain ×{} (lower limit ≤ ×{}), phase {}°, {} sample of dead time, modulus {}",
        g.gain_min, g.gain_low_max, g.phase_min_deg, g.delay_min_samples, g.modulus_min
    );
    if below.is_empty() {
        writeln!(w, "  every margin meets the usual guideline ({guide})")?;
    } else {
        let words: Vec<&str> = below
            .iter()
            .map(|n| match *n {
                "gain_margin" => "gain margin",
                "gain_margin_low" => "lower gain limit",
                "phase_margin_deg" => "phase margin",
                "delay_margin_samples" => "extra dead time",
                "modulus_margin" => "modulus margin",
                other => other,
            })
            .collect();
        writeln!(w, "  below the usual guideline ({guide}): {}", words.join(", "))?;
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
    /// The same residual on the last third of the rows of a model identified on the first two
    /// thirds only: how the model does on data it was not fitted to. `null` with fewer than 60
    /// rows (or when no residual could be checked).
    pub holdout_residual_rms: Option<f64>,
    /// Rows in that last third.
    pub holdout_rows: usize,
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
    /// Gaps in `t` (a step over 1.5 × its median: rows missing) where the fit restarted its
    /// regressor rather than take the rows either side as consecutive samples.
    pub breaks: usize,
}

/// Runs `filmline identify` and prints JSON.
pub fn run_identify(args: &IdentifyArgs) -> Result<(), ArgError> {
    let out = identify_output(args)?;
    println!("{}", serde_json::to_string(&out).unwrap_or_default());
    Ok(())
}

/// A CSV file with a header row, as `--csv` takes it (fields trimmed, header names matched
/// without regard to case).
struct CsvInput {
    rdr: csv::Reader<std::fs::File>,
    headers: csv::StringRecord,
}

impl CsvInput {
    fn open(path: &std::path::Path) -> Result<Self, ArgError> {
        let mut rdr = csv::ReaderBuilder::new()
            .trim(csv::Trim::All)
            .from_path(path)
            .map_err(|e| ArgError::new("--csv", e.to_string()))?;
        let headers = rdr.headers().map_err(|e| ArgError::new("--csv", e.to_string()))?.clone();
        Ok(Self { rdr, headers })
    }

    /// Index of column `name`; the error names `arg` and lists the header.
    fn column(&self, name: &str, arg: &str) -> Result<usize, ArgError> {
        self.headers.iter().position(|h| h.eq_ignore_ascii_case(name)).ok_or_else(|| {
            ArgError::new(
                arg,
                format!("no column `{name}` in the header ({})", self.headers.iter().collect::<Vec<_>>().join(", ")),
            )
        })
    }

    /// The data rows, each with its index (0 = the first row after the header).
    fn rows(&mut self) -> impl Iterator<Item = Result<(usize, csv::StringRecord), ArgError>> + '_ {
        self.rdr
            .records()
            .enumerate()
            .map(|(i, r)| r.map(|r| (i, r)).map_err(|e| ArgError::new("--csv", e.to_string())))
    }
}

/// Cell `idx` of data row `row` as a finite number; the error names the row and column.
fn finite_cell(rec: &csv::StringRecord, row: usize, idx: usize, name: &str) -> Result<f64, ArgError> {
    let s = rec.get(idx).unwrap_or("");
    s.parse::<f64>().ok().filter(|v| v.is_finite()).ok_or_else(|| {
        ArgError::new("--csv", format!("row {}: column `{name}` is not a finite number: {s:?}", row + 2))
    })
}

/// The columns `identify` reads: `u`, `y`, and `t` if the file has one.
#[derive(Debug, Clone, PartialEq)]
pub struct UyColumns {
    /// Input applied at each row.
    pub u: Vec<f64>,
    /// Measurement at each row.
    pub y: Vec<f64>,
    /// Each row's time (a number in any unit, or an RFC 3339 time as seconds), strictly
    /// increasing.
    pub t: Option<Vec<f64>>,
}

/// The CSV's `u` and `y` columns, and its `t` column if it has one (each row's time: a number
/// in any unit, or an RFC 3339 time; strictly increasing: the error names the row).
pub fn read_uy_csv(path: &std::path::Path) -> Result<UyColumns, ArgError> {
    let mut input = CsvInput::open(path)?;
    let (Ok(iu), Ok(iy)) = (input.column("u", "--csv"), input.column("y", "--csv")) else {
        return Err(ArgError::new("--csv", "header must name columns `u` and `y`"));
    };
    let it = input.column("t", "--csv").ok();
    let (mut u, mut y, mut t) = (Vec::new(), Vec::new(), Vec::new());
    for row in input.rows() {
        let (i, rec) = row?;
        u.push(finite_cell(&rec, i, iu, "u")?);
        y.push(finite_cell(&rec, i, iy, "y")?);
        if let Some(it) = it {
            // Seconds (any unit, as numbers), or RFC 3339 times as the historian's CSV has them.
            let cell = rec.get(it).unwrap_or("");
            let rfc3339 = crate::api::parse_rfc3339("t", cell).ok().map(|ms| ms as f64 / 1000.0);
            let ti = match rfc3339 {
                Some(ti) => ti,
                None => finite_cell(&rec, i, it, "t").map_err(|_| {
                    ArgError::new(
                        "--csv",
                        format!("row {}: column `t` is neither a number nor an RFC 3339 time: {cell:?}", i + 2),
                    )
                })?,
            };
            if t.last().is_some_and(|&prev| ti <= prev) {
                return Err(ArgError::new("--csv", format!("row {}: `t` {ti} is not after the row before's", i + 2)));
            }
            t.push(ti);
        }
    }
    if u.len() < 2 {
        return Err(ArgError::new("--csv", "needs at least two data rows"));
    }
    Ok(UyColumns { u, y, t: it.map(|_| t) })
}

/// The series `identify` fits: row k is `y(k)` and the input before it, `u(k−1)`. Where `t`
/// jumps by more than 1.5 × its median step (rows missing), a break goes in, so the rows either
/// side are not taken as consecutive samples; returns the series and the number of breaks.
/// The first row's input before it, and that of the first row after a break, is not in the file:
/// NaN (unknown), so no move `Δu` is made up there (0, had `u(k)` stood in for it).
fn identify_series(u: &[f64], y: &[f64], t: Option<&[f64]>) -> (Vec<Sample>, usize) {
    let median = t.map(|t| {
        let mut steps: Vec<f64> = t.windows(2).map(|w| w[1] - w[0]).collect();
        steps.sort_by(f64::total_cmp);
        steps.get(steps.len() / 2).copied().unwrap_or(0.0)
    });
    let gap_after = |k: usize| match (t, median) {
        (Some(t), Some(m)) => t[k + 1] - t[k] > 1.5 * m,
        _ => false,
    };
    let mut series = Vec::with_capacity(u.len());
    let mut breaks = 0;
    for k in 0..u.len() {
        if k > 0 && gap_after(k - 1) {
            series.push(Sample { y: None, u_applied: f64::NAN });
            breaks += 1;
        }
        let u_applied = if k == 0 || series.last().is_some_and(|s| s.y.is_none()) { f64::NAN } else { u[k - 1] };
        series.push(Sample { y: Some(y[k]), u_applied });
    }
    (series, breaks)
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
    // The settings before the file: a bad flag is named even when the file is bad too.
    cfg.validate().map_err(ArgError::from_control)?;
    checks.validate().map_err(ArgError::from_control)?;
    let UyColumns { u, y, t } = read_uy_csv(&args.csv)?;
    let (series, breaks) = identify_series(&u, &y, t.as_deref());
    let found = batch::identify(cfg, checks, &series).map_err(ArgError::from_control)?;
    // One-step residual of the final model on the data.
    // (No residual when the estimate is no model at all, e.g. B all zero under a constant input.)
    let residual_rms = Carima::new(&found.a, &found.b, found.delay)
        .ok()
        .and_then(|m| batch::predict(&m, &series, 1))
        .map_or(0.0, |p| p.rms);
    let holdout = batch::holdout(cfg, checks, &series, 1).map_err(ArgError::from_control)?;
    Ok(IdentifyOutput {
        holdout_residual_rms: holdout.as_ref().and_then(|h| h.prediction).map(|p| p.rms),
        holdout_rows: holdout.map_or(0, |h| series.len() - h.split),
        a: found.a,
        b: found.b,
        delay: found.delay,
        forgetting_factor: found.forgetting_factor,
        residual_rms,
        gain: found.gain,
        passed_checks: found.passed_checks,
        rejection: found.rejection,
        samples: u.len(),
        updates: found.updates,
        breaks,
    })
}

/// Runs `filmline assess`.
pub fn run_assess(args: &AssessArgs) -> Result<(), ArgError> {
    let out = assess_output(args)?;
    if args.json {
        println!("{}", serde_json::to_string(&out).unwrap_or_default());
        return Ok(());
    }
    println!(
        "{} samples ({} rows without a measurement left out), delay {} samples",
        out.samples, out.skipped_rows, out.delay
    );
    if out.joined_gaps > 0 {
        println!(
            "  note: the series is joined across {} gap(s) of left-out rows; the fit takes them as consecutive",
            out.joined_gaps
        );
    }
    let pct = out.two_sigma_pct.map_or(String::new(), |p| format!(" ({p:.3} % of setpoint)"));
    println!("  deviation: mean {:.4}, 2σ {:.4}{pct}", out.mean, out.two_sigma);
    println!("  minimum-variance bound: 2σ {:.4}", out.mv_two_sigma);
    println!(
        "  Harris index {:.3}: a minimum-variance controller would cut the RMS deviation by {:.0} %",
        out.harris,
        100.0 * out.achievable_reduction
    );
    Ok(())
}

/// The `assess` computation from CLI arguments.
pub fn assess_output(args: &AssessArgs) -> Result<AssessOutput, ArgError> {
    if args.delay == 0 {
        return Err(ArgError::new("--delay", "must be ≥ 1 sample"));
    }
    if args.order == 0 || args.order > crate::control::assess::MAX_AR_ORDER {
        return Err(ArgError::new("--order", format!("must be 1 … {}", crate::control::assess::MAX_AR_ORDER)));
    }
    if let Some(sp) = args.setpoint.filter(|v| !v.is_finite()) {
        return Err(ArgError::new("--setpoint", format!("must be a finite number, not {sp}")));
    }
    let mut input = CsvInput::open(&args.csv)?;
    let ipv = input.column(&args.column, "--column")?;
    let isp = args.sp_column.as_deref().map(|c| input.column(c, "--sp-column")).transpose()?;
    let filter = match args.filter.as_deref() {
        None => None,
        Some(f) => {
            let (name, value) =
                f.split_once('=').ok_or_else(|| ArgError::new("--where", format!("`{f}`: use COLUMN=VALUE")))?;
            Some((input.column(name.trim(), "--where")?, value.trim().to_string()))
        }
    };
    let (mut pv, mut sp, mut skipped) = (Vec::new(), Vec::new(), 0usize);
    let (mut gaps, mut left_out) = (0usize, false);
    for row in input.rows() {
        let (i, rec) = row?;
        let cell = |idx: usize| rec.get(idx).unwrap_or("");
        if filter.as_ref().is_some_and(|(k, v)| cell(*k) != v) {
            left_out = true;
            continue;
        }
        if cell(ipv).is_empty() {
            skipped += 1;
            left_out = true;
            continue;
        }
        if left_out && !pv.is_empty() {
            gaps += 1;
        }
        left_out = false;
        pv.push(finite_cell(&rec, i, ipv, &args.column)?);
        if let (Some(k), Some(name)) = (isp, args.sp_column.as_deref()) {
            sp.push(finite_cell(&rec, i, k, name)?);
        }
    }
    if pv.is_empty() {
        let rows = if args.filter.is_some() { " in the rows selected by --where" } else { "" };
        return Err(ArgError::new("--csv", format!("no values in column `{}`{rows}", args.column)));
    }
    let mean_pv = pv.iter().sum::<f64>() / pv.len() as f64;
    let sp_at = |k: usize| match (sp.get(k), args.setpoint) {
        (Some(&v), _) => v,
        (None, Some(v)) => v,
        (None, None) => mean_pv,
    };
    let e: Vec<f64> = pv.iter().enumerate().map(|(k, v)| v - sp_at(k)).collect();
    let a = crate::control::assess::harris(&e, args.delay, args.order).map_err(|err| match err {
        crate::control::ControlError::Invalid { field, message } if field != "error" => {
            ArgError::new(&format!("--{field}"), message)
        }
        other => ArgError::new("--csv", other.to_string()),
    })?;
    let two_sigma = 2.0 * a.sigma();
    let mean_sp = (0..pv.len()).map(sp_at).sum::<f64>() / pv.len() as f64;
    let with_sp = args.sp_column.is_some() || args.setpoint.is_some();
    Ok(AssessOutput {
        samples: a.samples,
        skipped_rows: skipped,
        mean: a.mean,
        two_sigma,
        mv_two_sigma: 2.0 * a.mv_sigma,
        harris: a.harris,
        achievable_reduction: if a.rms > 0.0 { 1.0 - a.harris.sqrt() } else { 0.0 },
        two_sigma_pct: (with_sp && mean_sp != 0.0).then(|| 100.0 * two_sigma / mean_sp.abs()),
        joined_gaps: gaps,
        delay: args.delay,
    })
}
