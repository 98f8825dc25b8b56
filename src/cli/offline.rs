//! `filmline simulate` and `filmline compare`: the offline runner on the command line.

use super::ArgError;
use crate::config::{DEFAULT_TOML, parse_table};
use crate::runner::kpi::{LoopKpi, MvBenchmark, Recovery};
use crate::runner::{self, ControllerKind, Row, RunOptions, RunOutput, RunReport};
use crate::scenario::{Scenario, Seconds};
use clap::{Args, ValueEnum};
use std::io::Write;
use std::path::{Path, PathBuf};

/// Controller choice on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ControllerArg {
    /// Cascade GPC (the paper).
    Cgpc,
    /// PI cascade, SIMC-tuned from the identified models.
    Pi,
    /// Single-loop GPC, thin film → drum speed.
    Gpc,
}

impl From<ControllerArg> for ControllerKind {
    fn from(c: ControllerArg) -> Self {
        match c {
            ControllerArg::Cgpc => ControllerKind::Cgpc,
            ControllerArg::Pi => ControllerKind::Pi,
            ControllerArg::Gpc => ControllerKind::Gpc,
        }
    }
}

/// `filmline simulate` arguments.
#[derive(Debug, Args)]
pub struct SimulateArgs {
    /// Scenario file (`scenarios/*.toml`).
    #[arg(long)]
    pub scenario: PathBuf,
    /// Controller.
    #[arg(long, value_enum, default_value_t = ControllerArg::Cgpc)]
    pub controller: ControllerArg,
    /// Run length instead of the scenario's (`24h`, `90min`, `3600`).
    #[arg(long, value_parser = parse_duration)]
    pub duration: Option<Seconds>,
    /// Write one CSV row per inner sample here.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Seed of every random process instead of the scenario's (at most 2⁶³ − 1, as a scenario
    /// file's `seed` can hold, so any run can be written back into one).
    #[arg(long, value_parser = parse_seed)]
    pub seed: Option<u64>,
    /// Configuration file instead of the shipped `config/default.toml`.
    #[arg(long)]
    pub config: Option<PathBuf>,
}

/// `filmline compare` arguments.
#[derive(Debug, Args)]
pub struct CompareArgs {
    /// Scenario file.
    #[arg(long, required_unless_present = "all", conflicts_with = "all")]
    pub scenario: Option<PathBuf>,
    /// Run every `*.toml` in `--dir` and print one summary table.
    #[arg(long)]
    pub all: bool,
    /// Scenario library for `--all` (not with `--scenario`).
    #[arg(long, default_value = "scenarios", conflicts_with = "scenario")]
    pub dir: PathBuf,
    /// Draw the trends of the three controllers into this SVG (single scenario only).
    #[arg(long, conflicts_with = "all")]
    pub plot: Option<PathBuf>,
    /// Run length instead of the scenario's.
    #[arg(long, value_parser = parse_duration)]
    pub duration: Option<Seconds>,
    /// Print JSON (an array of reports) instead of tables.
    #[arg(long)]
    pub json: bool,
    /// Seed of every random process instead of each scenario's (at most 2⁶³ − 1).
    #[arg(long, conflicts_with = "seeds", value_parser = parse_seed)]
    pub seed: Option<u64>,
    /// Run each scenario once per seed (`1-8`, or `1,4,9`; at most 100) and print the spread of
    /// CGPC against the PI cascade instead of one draw.
    #[arg(long, value_parser = parse_seeds, conflicts_with = "plot")]
    pub seeds: Option<Seeds>,
    /// Configuration file instead of the shipped `config/default.toml`.
    #[arg(long)]
    pub config: Option<PathBuf>,
}

/// Seeds for a sweep.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Seeds(pub Vec<u64>);

/// Most seeds in one sweep.
pub const MAX_SEEDS: usize = 100;

/// A seed: a whole number a scenario file's `seed` (a TOML integer, at most 2⁶³ − 1) can hold.
fn parse_seed(t: &str) -> Result<u64, String> {
    t.trim()
        .parse::<u64>()
        .ok()
        .filter(|v| i64::try_from(*v).is_ok())
        .ok_or_else(|| format!("`{t}` is not a seed (a whole number from 0 to {})", i64::MAX))
}

fn parse_seeds(s: &str) -> Result<Seeds, String> {
    let num = parse_seed;
    let seeds: Vec<u64> = match s.split_once('-') {
        Some((a, b)) => {
            let (a, b) = (num(a)?, num(b)?);
            if b < a {
                return Err(format!("the range {a}-{b} is empty"));
            }
            if b - a >= MAX_SEEDS as u64 {
                return Err(format!("at most {MAX_SEEDS} seeds"));
            }
            (a..=b).collect()
        }
        None => s.split(',').map(num).collect::<Result<_, _>>()?,
    };
    if seeds.len() > MAX_SEEDS {
        return Err(format!("at most {MAX_SEEDS} seeds"));
    }
    Ok(Seeds(seeds))
}

fn parse_duration(s: &str) -> Result<Seconds, String> {
    let d = Seconds::parse(s)?;
    if d.0 < 60.0 || d.0 > crate::scenario::MAX_DURATION_S {
        return Err("must be between one minute and 31 days".into());
    }
    Ok(d)
}

fn base_config(path: Option<&Path>) -> Result<toml::Table, ArgError> {
    let text = match path {
        Some(p) => {
            std::fs::read_to_string(p).map_err(|e| ArgError::new("--config", format!("{}: {e}", p.display())))?
        }
        None => DEFAULT_TOML.to_string(),
    };
    let table = parse_table(&text).map_err(|e| ArgError::new("--config", e.to_string()))?;
    // Check the file on its own, so its errors are not blamed on a scenario.
    crate::config::Config::from_table(table.clone()).map_err(|e| ArgError::new("--config", e.to_string()))?;
    // A file shared with `serve` may choose another algorithm; here `--controller` chooses each
    // run's (compare runs all three), so the choice is said to be unused rather than dropped
    // without a word.
    if let Some(p) = path {
        for section in ["cascade", "single"] {
            let chosen = table.get(section).and_then(|t| t.get("algorithm")).and_then(toml::Value::as_str);
            if let Some(a) = chosen.filter(|a| *a != "gpc") {
                eprintln!(
                    "note: --config {}: {section}.algorithm = {a:?} is not used here: the runner's --controller \
                     (cgpc, pi, gpc) chooses the algorithm of each run",
                    p.display()
                );
            }
        }
    }
    Ok(table)
}

/// Loads a scenario, reseeded with `seed` if one is given; errors name the file and the key.
pub fn load_scenario(path: &Path, base: &toml::Table, seed: Option<u64>) -> Result<Scenario, ArgError> {
    let mut s = Scenario::load(path, base).map_err(|e| {
        let key = if e.key.is_empty() { String::new() } else { format!("{}: ", e.key) };
        ArgError::new("--scenario", format!("{}: {key}{}", path.display(), e.message))
    })?;
    if let Some(seed) = seed {
        s.reseed(seed);
    }
    Ok(s)
}

fn run_one(
    s: &Scenario,
    kind: ControllerKind,
    duration: Option<Seconds>,
    keep_rows: bool,
) -> Result<RunOutput, ArgError> {
    let out =
        runner::run(s, kind, RunOptions { duration_s: duration.map(|d| d.0), keep_rows }).map_err(|e| match e {
            // The scenario's own duration when no `--duration` was given: the file is at fault.
            runner::RunError::Duration(m) => {
                ArgError::new(if duration.is_some() { "--duration" } else { "--scenario" }, m)
            }
            runner::RunError::Setup(m) => ArgError::new("--scenario", m),
        })?;
    // What the run did not do as asked is never only in the JSON: the table does not show it.
    for w in &out.report.warnings {
        eprintln!("warning: {} ({}, seed {}) at {:.0} s: {}", s.name, kind.label(), s.seed, w.t_s, w.text);
    }
    Ok(out)
}

/// An output file written whole or not at all. `<path>.part-<pid>` is created before the run,
/// so a path that cannot be written (a missing directory, a directory) is refused before a long
/// run rather than after it; it is filled, then renamed over `path`. On any error (or if the
/// run fails) it is removed, and a file already at `path` is left as it was, never truncated.
struct Output {
    path: PathBuf,
    part: PathBuf,
    flag: &'static str,
}

impl Output {
    fn prepare(path: &Path, flag: &'static str) -> Result<Self, ArgError> {
        let fail = |m: String| ArgError::new(flag, format!("{}: {m}", path.display()));
        // A link is written through, as a plain open would: the file it points at is replaced.
        let path = match std::fs::symlink_metadata(path) {
            Ok(m) if m.file_type().is_symlink() => std::fs::canonicalize(path).map_err(|e| fail(e.to_string()))?,
            _ => path.to_path_buf(),
        };
        if path.is_dir() || path.file_name().is_none() {
            return Err(fail("a directory, not a file".into()));
        }
        // Next to it (so the rename stays on one file system), under a name of this process's
        // own, created anew: a file of the user's that happens to be called so is never touched.
        let mut part = path.as_os_str().to_owned();
        part.push(format!(".part-{}", std::process::id()));
        let part = PathBuf::from(part);
        std::fs::OpenOptions::new().write(true).create_new(true).open(&part).map_err(|e| fail(e.to_string()))?;
        Ok(Self { path, part, flag })
    }

    /// Writes the file with `write` (given the path to write to), then puts it in place.
    fn finish(self, write: impl FnOnce(&Path) -> Result<(), String>) -> Result<(), ArgError> {
        write(&self.part)
            .and_then(|()| std::fs::rename(&self.part, &self.path).map_err(|e| e.to_string()))
            .map_err(|e| ArgError::new(self.flag, format!("{}: {e}", self.path.display())))
    }
}

impl Drop for Output {
    fn drop(&mut self) {
        // Gone already once it was put in place.
        let _ = std::fs::remove_file(&self.part);
    }
}

/// Runs `filmline simulate`.
pub fn run_simulate(args: &SimulateArgs) -> Result<(), ArgError> {
    let base = base_config(args.config.as_deref())?;
    let s = load_scenario(&args.scenario, &base, args.seed)?;
    let csv = args.out.as_deref().map(|p| Output::prepare(p, "--out")).transpose()?;
    let out = run_one(&s, args.controller.into(), args.duration, args.out.is_some())?;
    // The KPIs first: a CSV that cannot be written does not take a long run's figures with it.
    let mut stdout = std::io::stdout().lock();
    let res = if args.json {
        writeln!(stdout, "{}", serde_json::to_string(&out.report).unwrap_or_default())
    } else {
        write_report(&mut stdout, &out.report)
    };
    res.map_err(|e| ArgError::new("stdout", e.to_string()))?;
    if let Some(csv) = csv {
        csv.finish(|p| write_csv(p, &out.rows))?;
    }
    Ok(())
}

/// Runs `filmline compare`.
pub fn run_compare(args: &CompareArgs) -> Result<(), ArgError> {
    let base = base_config(args.config.as_deref())?;
    let mut stdout = std::io::stdout().lock();
    if let Some(seeds) = &args.seeds {
        let files = match &args.scenario {
            Some(p) => vec![p.clone()],
            None => scenario_files(&args.dir)?,
        };
        let mut sweeps = Vec::new();
        for f in &files {
            let mut runs = Vec::new();
            for &seed in &seeds.0 {
                let s = load_scenario(f, &base, Some(seed))?;
                let mut reports = Vec::new();
                for kind in ControllerKind::ALL {
                    reports.push(run_one(&s, kind, args.duration, false)?.report);
                }
                runs.push(reports);
            }
            let file = f.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
            sweeps.push((file, runs));
        }
        let res = if args.json {
            let flat: Vec<&RunReport> = sweeps.iter().flat_map(|(_, r)| r.iter().flatten()).collect();
            writeln!(stdout, "{}", serde_json::to_string(&flat).unwrap_or_default())
        } else {
            write_sweep(&mut stdout, &sweeps)
        };
        return res.map_err(|e| ArgError::new("stdout", e.to_string()));
    }
    if args.all {
        let files = scenario_files(&args.dir)?;
        let mut all = Vec::new();
        for f in &files {
            let s = load_scenario(f, &base, args.seed)?;
            let mut reports = Vec::new();
            for kind in ControllerKind::ALL {
                reports.push(run_one(&s, kind, args.duration, false)?.report);
            }
            let mut file = f.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
            if let Some(seed) = args.seed {
                file = format!("{file} (seed {seed})");
            }
            all.push((file, reports));
        }
        let res = if args.json {
            let flat: Vec<&RunReport> = all.iter().flat_map(|(_, r)| r.iter()).collect();
            writeln!(stdout, "{}", serde_json::to_string(&flat).unwrap_or_default())
        } else {
            write_summary(&mut stdout, &all)
        };
        return res.map_err(|e| ArgError::new("stdout", e.to_string()));
    }
    let Some(path) = &args.scenario else {
        return Err(ArgError::new("--scenario", "required unless --all is given"));
    };
    let s = load_scenario(path, &base, args.seed)?;
    let plot = args.plot.as_deref().map(|p| Output::prepare(p, "--plot")).transpose()?;
    let mut outs = Vec::new();
    for kind in ControllerKind::ALL {
        outs.push(run_one(&s, kind, args.duration, args.plot.is_some())?);
    }
    // The table first: a plot that fails does not take the runs' figures with it.
    let reports: Vec<&RunReport> = outs.iter().map(|o| &o.report).collect();
    let res = if args.json {
        writeln!(stdout, "{}", serde_json::to_string(&reports).unwrap_or_default())
    } else {
        write_side_by_side(&mut stdout, &s.name, &reports)
    };
    res.map_err(|e| ArgError::new("stdout", e.to_string()))?;
    if let Some(plot) = plot {
        let series: Vec<(&str, &[Row])> =
            outs.iter().map(|o| (o.report.controller.label(), o.rows.as_slice())).collect();
        plot.finish(|p| runner::plot::draw(p, &s.name, &series))?;
    }
    Ok(())
}

/// The `*.toml` files of a directory, sorted.
pub fn scenario_files(dir: &Path) -> Result<Vec<PathBuf>, ArgError> {
    let rd = std::fs::read_dir(dir).map_err(|e| ArgError::new("--dir", format!("{}: {e}", dir.display())))?;
    let mut files: Vec<PathBuf> =
        rd.filter_map(|e| e.ok().map(|e| e.path())).filter(|p| p.extension().is_some_and(|x| x == "toml")).collect();
    files.sort();
    if files.is_empty() {
        return Err(ArgError::new("--dir", format!("{}: no *.toml scenarios", dir.display())));
    }
    Ok(files)
}

/// Writes the rows as CSV.
pub fn write_csv(path: &Path, rows: &[Row]) -> Result<(), String> {
    let mut w = csv::Writer::from_path(path).map_err(|e| e.to_string())?;
    w.write_record([
        "t_s",
        "phase",
        "outer_mode",
        "inner_mode",
        "thin_pv_um",
        "outer_pv_um",
        "thin_true_um",
        "thin_sp_um",
        "outer_out_um",
        "thick_pv_um",
        "thick_true_um",
        "thick_sp_um",
        "speed_cmd_m_per_min",
        "speed_actual_m_per_min",
        "drive_ready",
        "inner_model_gain",
        "outer_model_gain",
    ])
    .map_err(|e| e.to_string())?;
    let opt = |v: Option<f64>| v.map(|x| format!("{x:.6}")).unwrap_or_default();
    for r in rows {
        w.write_record([
            format!("{:.3}", r.t_s),
            format!("{:?}", r.phase).to_lowercase(),
            format!("{:?}", r.outer_mode).to_uppercase(),
            format!("{:?}", r.inner_mode).to_uppercase(),
            opt(r.thin_pv_um),
            opt(r.outer_pv_um),
            format!("{:.6}", r.thin_true_um),
            format!("{:.6}", r.thin_sp_um),
            opt(r.outer_out_um),
            opt(r.thick_pv_um),
            format!("{:.6}", r.thick_true_um),
            format!("{:.6}", r.thick_sp_um),
            format!("{:.6}", r.speed_cmd_m_per_min),
            format!("{:.6}", r.speed_actual_m_per_min),
            r.drive_ready.to_string(),
            opt(r.inner_gain),
            opt(r.outer_gain),
        ])
        .map_err(|e| e.to_string())?;
    }
    w.flush().map_err(|e| e.to_string())
}

fn fmt_recovery(r: &Recovery) -> String {
    match (r.recovery_s, r.judged) {
        (Some(s), _) => format!("{s:.0} s"),
        (None, true) => "not recovered".into(),
        (None, false) => "too soon to judge".into(),
    }
}

/// Prints one run's KPIs.
pub fn write_report(w: &mut impl Write, r: &RunReport) -> std::io::Result<()> {
    writeln!(
        w,
        "{} — {} (seed {}, {:.1} h simulated in {:.3} s)",
        r.scenario,
        r.controller.label(),
        r.seed,
        r.sim_s / 3600.0,
        r.wall_s
    )?;
    writeln!(w, "KPIs from t = {:.0} s (end of commissioning):", r.kpi_from_s)?;
    writeln!(w, "  {:<10} {:>10} {:>9} {:>12} {:>9} {:>9}", "", "within±1%", "2σ %", "IAE µm·s", "max %", "mean %")?;
    for (name, k) in [("thin film", &r.thin), ("thick", &r.thick)] {
        if k.samples == 0 {
            // Nothing measured is not a perfect film.
            writeln!(w, "  {name:<10} {:>10} {:>9} {:>12} {:>9} {:>9}  (no samples)", "—", "—", "—", "—", "—")?;
            continue;
        }
        writeln!(
            w,
            "  {:<10} {:>9.2}% {:>9.3} {:>12.0} {:>9.3} {:>9.3}",
            name,
            100.0 * k.within_1pct,
            k.two_sigma_pct,
            k.iae,
            k.max_dev_pct,
            k.mean_err_pct
        )?;
    }
    for (name, k) in [("thin film", &r.thin), ("thick", &r.thick)] {
        if let Some(m) = &k.mv {
            writeln!(
                w,
                "  {name}: minimum-variance bound 2σ {:.3} %, Harris index {:.2} (delay {} samples)",
                m.two_sigma_pct, m.harris, m.delay
            )?;
        }
    }
    writeln!(
        w,
        "  drum-speed travel {:.2} m/min, thick-setpoint travel {:.0} µm",
        r.actuator_travel_m_per_min, r.thick_sp_travel_um
    )?;
    writeln!(
        w,
        "  whole run, commissioning included: held samples {}, rejected scans thick {} / thin {}, modes forced {}",
        r.held_samples, r.rejected_scans.thick, r.rejected_scans.thin, r.modes_forced
    )?;
    for (name, list) in [("thin film", &r.recovery), ("thick", &r.thick_recovery)] {
        for rec in list {
            writeln!(
                w,
                "  {name:<9} at {:>6.0} s  {:<40} recovery {:>14}  worst {:.2} %  overshoot {:.2} %",
                rec.at_s,
                rec.event,
                fmt_recovery(rec),
                rec.max_dev_pct,
                rec.overshoot_pct
            )?;
        }
    }
    Ok(())
}

fn write_side_by_side(w: &mut impl Write, name: &str, rs: &[&RunReport]) -> std::io::Result<()> {
    match rs.first() {
        Some(r) => writeln!(w, "{name} (seed {})", r.seed)?,
        None => writeln!(w, "{name}")?,
    }
    write!(w, "  {:<28}", "")?;
    for r in rs {
        write!(w, " {:>14}", r.controller.label())?;
    }
    writeln!(w)?;
    type Cell = fn(&RunReport) -> String;
    let rows: [(&str, Cell); 15] = [
        ("thin within ±1 %", |r| kpi_cell(&r.thin, |k| format!("{:.2} %", 100.0 * k.within_1pct))),
        ("thin 2σ %", |r| kpi_cell(&r.thin, |k| format!("{:.3}", k.two_sigma_pct))),
        ("thin 2σ at MV bound %", |r| mv_cell(&r.thin, |m| format!("{:.3}", m.two_sigma_pct))),
        ("thin Harris index", |r| mv_cell(&r.thin, |m| format!("{:.2}", m.harris))),
        ("thin IAE µm·s", |r| kpi_cell(&r.thin, |k| format!("{:.0}", k.iae))),
        ("thin worst %", |r| kpi_cell(&r.thin, |k| format!("{:.3}", k.max_dev_pct))),
        ("thin mean error %", |r| kpi_cell(&r.thin, |k| format!("{:.3}", k.mean_err_pct))),
        ("thick within ±1 %", |r| kpi_cell(&r.thick, |k| format!("{:.2} %", 100.0 * k.within_1pct))),
        ("thick 2σ %", |r| kpi_cell(&r.thick, |k| format!("{:.3}", k.two_sigma_pct))),
        ("thick IAE µm·s", |r| kpi_cell(&r.thick, |k| format!("{:.0}", k.iae))),
        ("thick Harris index", |r| mv_cell(&r.thick, |m| format!("{:.2}", m.harris))),
        ("speed travel m/min", |r| format!("{:.2}", r.actuator_travel_m_per_min)),
        ("worst recovery", |r| worst_recovery(r)),
        ("thick worst recovery", |r| worst_of(&r.thick_recovery)),
        ("wall s", |r| format!("{:.3}", r.wall_s)),
    ];
    for (label, f) in rows {
        write!(w, "  {label:<28}")?;
        for r in rs {
            write!(w, " {:>14}", f(r))?;
        }
        writeln!(w)?;
    }
    Ok(())
}

/// A KPI of a window with samples; "—" for one without (not a perfect 0).
fn kpi_cell(k: &LoopKpi, f: fn(&LoopKpi) -> String) -> String {
    if k.samples == 0 { "—".into() } else { f(k) }
}

/// CGPC's thin IAE over the PI cascade's, when both windows have samples and PI's IAE is > 0.
fn iae_ratio(c: &RunReport, p: &RunReport) -> Option<f64> {
    (c.thin.samples > 0 && p.thin.samples > 0 && p.thin.iae > 0.0).then(|| c.thin.iae / p.thin.iae)
}

fn mv_cell(k: &LoopKpi, f: fn(&MvBenchmark) -> String) -> String {
    k.mv.as_ref().map_or("—".into(), f)
}

fn worst_recovery(r: &RunReport) -> String {
    worst_of(&r.recovery)
}

fn worst_of(recovery: &[Recovery]) -> String {
    // An event the run ended (or the next one came) too soon to judge is not a failed one.
    if recovery.iter().any(|x| x.judged && x.recovery_s.is_none()) {
        return "not recovered".into();
    }
    recovery
        .iter()
        .filter_map(|x| x.recovery_s)
        .fold(None, |m: Option<f64>, v| Some(m.map_or(v, |m| m.max(v))))
        .map_or("—".into(), |v| format!("{v:.0} s"))
}

/// The IAE ratio the film-forming acceptance asks CGPC to reach against the PI cascade.
pub const IAE_RATIO_AIM: f64 = 0.7;

/// The `--seeds` table (Markdown): per scenario, CGPC's thin IAE over the PI cascade's across
/// the seeds, and how many of them reach [`IAE_RATIO_AIM`].
pub fn write_sweep(w: &mut impl Write, sweeps: &[(String, Vec<Vec<RunReport>>)]) -> std::io::Result<()> {
    writeln!(w, "| scenario | seeds | thin IAE CGPC/PI: min – max | mean | per seed | seeds ≤ {IAE_RATIO_AIM:.2} |")?;
    writeln!(w, "|---|---|---|---|---|---|")?;
    for (file, runs) in sweeps {
        let ratios: Vec<(u64, f64)> = runs
            .iter()
            .filter_map(|rs| match (rs.first(), rs.get(1)) {
                (Some(c), Some(p)) => iae_ratio(c, p).map(|r| (c.seed, r)),
                _ => None,
            })
            .collect();
        if ratios.is_empty() {
            writeln!(w, "| {file} | {} | — | — | — | — |", runs.len())?;
            continue;
        }
        let (lo, hi) = ratios.iter().fold((f64::MAX, f64::MIN), |(a, b), &(_, r)| (a.min(r), b.max(r)));
        let mean = ratios.iter().map(|&(_, r)| r).sum::<f64>() / ratios.len() as f64;
        let each: Vec<String> = ratios.iter().map(|(s, r)| format!("{s}: {r:.3}")).collect();
        let met = ratios.iter().filter(|&&(_, r)| r <= IAE_RATIO_AIM).count();
        writeln!(
            w,
            "| {file} | {} | {lo:.3} – {hi:.3} | {mean:.3} | {} | {met} of {} |",
            runs.len(),
            each.join(", "),
            ratios.len()
        )?;
    }
    Ok(())
}

/// The `--all` table (Markdown, so it pastes into the README).
pub fn write_summary(w: &mut impl Write, all: &[(String, Vec<RunReport>)]) -> std::io::Result<()> {
    writeln!(
        w,
        "| scenario | thin within ±1 % (CGPC / PI / GPC) | thin IAE µm·s (CGPC / PI / GPC) | IAE CGPC/PI | thin Harris index (CGPC / PI) | worst recovery CGPC | max overshoot CGPC % |"
    )?;
    writeln!(w, "|---|---|---|---|---|---|---|")?;
    for (file, rs) in all {
        let within: Vec<String> =
            rs.iter().map(|r| kpi_cell(&r.thin, |k| format!("{:.2}", 100.0 * k.within_1pct))).collect();
        let iae: Vec<String> = rs.iter().map(|r| kpi_cell(&r.thin, |k| format!("{:.0}", k.iae))).collect();
        // Three decimals: the aim is 0.7, and 0.704 must not read as met.
        let ratio = match (rs.first(), rs.get(1)) {
            (Some(c), Some(p)) => iae_ratio(c, p).map_or("—".into(), |r| format!("{r:.3}")),
            _ => "—".into(),
        };
        let (rec, over) = rs.first().map_or(("—".into(), 0.0), |c| {
            (worst_recovery(c), c.recovery.iter().map(|x| x.overshoot_pct).fold(0.0, f64::max))
        });
        let harris: Vec<String> = rs.iter().take(2).map(|r| mv_cell(&r.thin, |m| format!("{:.2}", m.harris))).collect();
        writeln!(
            w,
            "| {file} | {} | {} | {ratio} | {} | {rec} | {over:.2} |",
            within.join(" / "),
            iae.join(" / "),
            harris.join(" / ")
        )?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::Output;

    /// A file already at the path is replaced only by a whole new one: a run that fails (the
    /// output dropped unfinished) or a write that fails leaves it as it was, and no `.part`.
    #[test]
    fn an_output_is_written_whole_or_not_at_all() {
        let dir = std::env::temp_dir().join(format!("filmline-output-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("run.csv");
        let part = dir.join(format!("run.csv.part-{}", std::process::id()));
        // A file of the user's named like a part file is not touched.
        std::fs::write(dir.join("run.csv.part"), "mine").unwrap();
        std::fs::write(&path, "keep").unwrap();
        drop(Output::prepare(&path, "--out").unwrap());
        assert_eq!(std::fs::read_to_string(&path).unwrap(), "keep", "a failed run");
        assert!(!part.exists());
        let failed = Output::prepare(&path, "--out").unwrap().finish(|p| {
            std::fs::write(p, "half").unwrap();
            Err("disk full".into())
        });
        let e = failed.unwrap_err();
        assert!(e.to_string().contains("--out") && e.to_string().contains("disk full"), "{e}");
        assert_eq!(std::fs::read_to_string(&path).unwrap(), "keep", "a failed write");
        assert!(!part.exists());
        Output::prepare(&path, "--out")
            .unwrap()
            .finish(|p| std::fs::write(p, "new").map_err(|e| e.to_string()))
            .unwrap();
        assert_eq!(std::fs::read_to_string(&path).unwrap(), "new");
        assert!(!part.exists());
        assert_eq!(std::fs::read_to_string(dir.join("run.csv.part")).unwrap(), "mine");
        // A directory that is not there, or one that is: refused at once, naming the flag.
        let e = Output::prepare(&dir.join("missing/run.csv"), "--out").err().unwrap();
        assert!(e.to_string().contains("--out"), "{e}");
        let e = Output::prepare(&dir, "--out").err().unwrap();
        assert!(e.to_string().contains("a directory"), "{e}");
        // Through a link to the file it points at.
        #[cfg(unix)]
        {
            let link = dir.join("link.csv");
            std::os::unix::fs::symlink(&path, &link).unwrap();
            Output::prepare(&link, "--out")
                .unwrap()
                .finish(|p| std::fs::write(p, "via").map_err(|e| e.to_string()))
                .unwrap();
            assert_eq!(std::fs::read_to_string(&path).unwrap(), "via");
            assert!(std::fs::symlink_metadata(&link).unwrap().file_type().is_symlink(), "the link replaced");
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
