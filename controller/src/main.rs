//! `controller`: the robust RHC-LMI tracking controller.
//!
//! Subcommands: `offline` (single-process simulation of the paper's Section 4), `run` (the
//! controller process of the two-process loop), `replay` (a recording through this build's law),
//! `print-config`.

// eprintln!/eprint! that never panic on a closed or hung-up standard error (runtime docs)
#[macro_use]
extern crate runtime;

mod bench;
mod run;

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::{Args, Parser, Subcommand};
use controller::offline::{run_offline, GainUpdate, LawChoice, LawError, LawKind, OfflineRun, SolverKind};
use runtime::cli::ConfigArgs;
use controller::records::TrackingSummary;
use shared::choice::WaitStrategy;
use shared::config::{Config, ConfigError, PlantCase};

// Counts allocations per thread, so `bench` can show which hot paths allocate nothing.
#[global_allocator]
static ALLOCATOR: runtime::alloc_count::CountingAllocator = runtime::alloc_count::CountingAllocator;

#[derive(Parser)]
#[command(
    name = "controller",
    version,
    about = "Robust RHC-LMI trajectory-tracking controller (Kothare-style robust MPC)",
    after_help = runtime::cli::EXIT_CODES
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Simulate the closed loop in one process (the paper's Section 4 by default).
    #[command(after_help = runtime::cli::EXIT_CODES)]
    Offline(OfflineArgs),
    /// The controller process: answer the plant's state samples over iceoryx2.
    #[command(after_help = runtime::cli::EXIT_CODES)]
    Run(RunArgs),
    /// Build the offline ellipsoid table (Wan & Kothare) and write it to a file.
    #[command(after_help = runtime::cli::EXIT_CODES)]
    Table(TableArgs),
    /// Benchmarks: solve times, offline-table step, allocations per step, IPC round trip.
    #[command(after_help = runtime::cli::EXIT_CODES)]
    Bench(BenchArgs),
    /// Zero-work controller for the bench's round trip (internal).
    #[command(hide = true)]
    BenchEcho {
        #[arg(long)]
        prefix: String,
        #[arg(long, default_value = "block")]
        wait: String,
    },
    /// Unix-socket echo peer for the bench's baseline (internal).
    #[command(hide = true)]
    BenchUdsEcho {
        #[arg(long)]
        path: PathBuf,
        #[arg(long, default_value = "block")]
        wait: String,
    },
    /// Many offline runs in parallel over sampled plants, initial states, noise and delay.
    #[command(after_help = runtime::cli::EXIT_CODES)]
    Campaign(controller::campaign::args::CampaignArgs),
    /// Print the resolved configuration (defaults, file and overrides) as TOML.
    #[command(after_help = runtime::cli::EXIT_CODES)]
    PrintConfig(ScenarioArgs),
    /// Feed a recording's states (`recorder --out`) through this build's law and compare each
    /// torque with the recorded one. Exit 0 equal within --tolerance, 1 different, 2 bad input.
    #[command(after_help = runtime::cli::EXIT_CODES)]
    Replay(ReplayArgs),
}

#[derive(Args)]
struct ReplayArgs {
    /// The recording (MCAP, written by `recorder`).
    file: PathBuf,
    #[command(flatten)]
    scenario: ConfigArgs,
    #[command(flatten)]
    law: LawArgs,
    /// Largest |du| per component (N m) that counts as equal; 0: bit for bit.
    #[arg(long, default_value_t = 0.0)]
    tolerance: f64,
    /// Also write the figures as JSON to this file.
    #[arg(long, value_name = "FILE.json")]
    out: Option<PathBuf>,
    /// Solve budget in ms (as `controller run`; default none).
    #[arg(long)]
    solve_budget_ms: Option<f64>,
    /// Do not solve for the configured z(0) at start (as `controller run --no-seed`).
    #[arg(long)]
    no_seed: bool,
}

/// The configuration and the simulated plant: for the commands that simulate one (`offline`)
/// or show the configured cases (`print-config`). The others get [`ConfigArgs`] only: a
/// controller facing a plant (`run`, `replay`) or its nominal model (`table`, `bench`) has no
/// true mass or inertia to be told.
#[derive(Args, Clone)]
pub struct ScenarioArgs {
    #[command(flatten)]
    config: ConfigArgs,
    /// True mass as a multiple of nominal (one case instead of the configured ones).
    #[arg(long, allow_hyphen_values = true)]
    mass_scale: Option<f64>,
    /// True inertia as a multiple of nominal (one case instead of the configured ones).
    #[arg(long, allow_hyphen_values = true)]
    inertia_scale: Option<f64>,
}

#[derive(Args)]
struct OfflineArgs {
    #[command(flatten)]
    scenario: ScenarioArgs,
    /// Output directory.
    #[arg(long, default_value = "out/offline")]
    out: PathBuf,
    #[command(flatten)]
    law: LawArgs,
    /// With --gain-update async: run this many times faster than real time (0.001 to 1000).
    #[arg(long, default_value_t = 1.0)]
    time_scale: f64,
    /// No live status (otherwise a bar on a terminal, a line every 5 s and per case elsewhere).
    #[arg(long)]
    quiet: bool,
}

#[derive(Args)]
struct RunArgs {
    #[command(flatten)]
    scenario: ConfigArgs,
    /// Service-name prefix shared with the plant (isolates runs).
    #[arg(long, default_value = shared::contract::DEFAULT_PREFIX)]
    prefix: String,
    /// iceoryx2's root directory (sockets, service and node files); the same for both
    /// processes of a loop. Default: the configuration's ipc.root_dir, else /tmp/iceoryx2-u<uid>.
    #[arg(long, value_name = "DIR")]
    iceoryx2_root: Option<PathBuf>,
    /// Output directory.
    #[arg(long, default_value = "out/controller")]
    out: PathBuf,
    #[command(flatten)]
    runs: runtime::runs::RunsArgs,
    #[command(flatten)]
    law: LawArgs,
    /// Solve budget in ms, passed to the solver as its time limit (default:
    /// controller.solve_budget_fraction x T / --time-scale in realtime, with --gain-update
    /// ahead 0.7 of that period more; none in lockstep). At most 1e9.
    #[arg(long)]
    solve_budget_ms: Option<f64>,
    /// How to wait for state samples.
    #[arg(long, value_parser = runtime::cli::choice::<WaitStrategy>(), default_value_t = WaitStrategy::Block)]
    wait: WaitStrategy,
    /// With --wait spin: spin this long before blocking.
    #[arg(long, default_value_t = 200)]
    spin_us: u32,
    /// The realtime plant's time scale: its periods are T / X of wall clock (1: a rig in real
    /// time). Sets the default solve budget and where the plant's answer windows fall, which
    /// bound every solve; a plant measured to run at another rate is said and followed.
    #[arg(long, default_value_t = 1.0)]
    time_scale: f64,
    /// Seconds to wait for a plant to appear (at start and after losing it).
    #[arg(long, default_value_t = 10.0)]
    plant_timeout_s: f64,
    /// Seconds without a state sample after which the plant counts as lost.
    #[arg(long, default_value_t = 2.0)]
    state_timeout_s: f64,
    /// Do not solve for the configured z(0) at start (then no gain exists until a step's own
    /// solve succeeds, and misses before that apply u = u_d).
    #[arg(long)]
    no_seed: bool,
    /// When the plant is lost: wait for it to reappear (up to --plant-timeout-s), or exit (code 4).
    #[arg(long, value_enum, default_value_t = OnPlantLost::Wait)]
    on_plant_lost: OnPlantLost,
    /// When the run-time assurance raises `outside_design` (docs/assurance.md): report it
    /// only, answer with the safe-state command from then on, or exit (code 5).
    #[arg(long, value_enum, default_value_t = controller::assurance::OutsideDesignAction::Report)]
    on_outside_design: controller::assurance::OutsideDesignAction,
    #[command(flatten)]
    rt: runtime::rt::RtArgs,
    #[command(flatten)]
    faults: runtime::faults::FaultArgs,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum OnPlantLost {
    Wait,
    Exit,
}

/// Which law, solver and gain update (shared by `offline` and `run`).
#[derive(Args, Clone)]
struct LawArgs {
    /// online: solve the LMI problem every step (the paper's law); offline-table: nested
    /// ellipsoids solved off line (Wan & Kothare 2003), looked up on line.
    #[arg(long, value_parser = runtime::cli::choice::<LawKind>(), default_value_t = LawKind::Online)]
    law: LawKind,
    /// LMI solver of the online law.
    #[arg(long, value_parser = runtime::cli::choice::<SolverKind>(), default_value_t = SolverKind::Clarabel)]
    solver: SolverKind,
    /// sync: solve before answering (the paper's law); async: answer at once with the latest
    /// gain while a worker thread solves for the newest state; ahead: after answering, solve
    /// the next step's problem for the state the nominal model predicts, and apply its gain
    /// at the next step once it verifies on the measured state.
    #[arg(long, value_parser = runtime::cli::choice::<GainUpdate>(), default_value_t = GainUpdate::Sync)]
    gain_update: GainUpdate,
    /// With --law offline-table: load the table written by `controller table` instead of
    /// building it at start.
    #[arg(long)]
    table: Option<PathBuf>,
    /// With --law offline-table: use the nearest ellipsoid's gain only, no interpolation.
    #[arg(long)]
    no_interpolate: bool,
}

impl LawArgs {
    fn prepare(&self, config: &Config) -> Result<LawChoice, LawError> {
        if self.law == LawKind::OfflineTable && self.gain_update != GainUpdate::Sync {
            // Harmless, so a warning: launchers may pass their realtime default through.
            eprintln!("controller: --gain-update {} has no effect with --law offline-table (the table law never solves on line)", self.gain_update.name());
        }
        if self.law == LawKind::Online && self.no_interpolate {
            eprintln!("controller: --no-interpolate has no effect without --law offline-table (the online law has no table)");
        }
        if self.law == LawKind::Online && self.table.is_some() {
            return Err(LawError::TableWithoutTableLaw);
        }
        LawChoice::prepare(
            config,
            self.law,
            config.controller.formulation,
            config.controller.vertices,
            self.solver,
            self.gain_update,
            !self.no_interpolate,
            self.table.as_deref(),
        )
    }
}

#[derive(Args)]
struct BenchArgs {
    #[command(flatten)]
    scenario: ConfigArgs,
    /// Output directory (bench.json, bench.txt).
    #[arg(long, default_value = "out/bench")]
    out: PathBuf,
    /// How many closed-loop states to solve per configuration (the run has 200).
    #[arg(long, default_value_t = 200)]
    states: usize,
    /// Solvers to time (comma-separated).
    #[arg(long, value_parser = runtime::cli::choice::<SolverKind>(), value_delimiter = ',', default_values_t = [SolverKind::Clarabel, SolverKind::ClarabelRebuild, SolverKind::Ipm])]
    solvers: Vec<SolverKind>,
    /// Round trips per IPC measurement.
    #[arg(long, default_value_t = 5000)]
    round_trips: usize,
    /// Skip the two-process round-trip measurement.
    #[arg(long)]
    skip_round_trip: bool,
    /// No phase lines or live status (otherwise a bar on a terminal, a line every 5 s elsewhere).
    #[arg(long)]
    quiet: bool,
}

#[derive(Args)]
struct TableArgs {
    #[command(flatten)]
    scenario: ConfigArgs,
    /// Where to write the table (JSON).
    #[arg(long, default_value = "out/table.json")]
    out: PathBuf,
    /// No live status (otherwise a bar on a terminal, a line every 5 s and at the end elsewhere).
    #[arg(long)]
    quiet: bool,
}


fn positive_seconds(field: &str, v: f64) -> Result<std::time::Duration, ConfigError> {
    if v.is_finite() && v > 0.0 && v <= 1e6 {
        Ok(std::time::Duration::from_secs_f64(v))
    } else {
        Err(ConfigError::new(field, format!("{v} must be in (0, 1e6]")))
    }
}

/// `--solve-budget-ms`: checked and named in milliseconds, as given (at most 1e6 s, as
/// `positive_seconds` and rehearse's bound).
fn solve_budget(ms: Option<f64>) -> Result<Option<std::time::Duration>, ConfigError> {
    match ms {
        Some(ms) if !(ms.is_finite() && ms > 0.0 && ms <= 1e9) => Err(ConfigError::new("--solve-budget-ms", format!("{ms} must be in (0, 1e9]"))),
        ms => Ok(ms.map(|ms| std::time::Duration::from_secs_f64(ms / 1e3))),
    }
}

fn run_controller(args: RunArgs) -> ExitCode {
    let resolved = (|| -> Result<_, ConfigError> {
        let config = args.scenario.resolve()?;
        let plant_timeout = positive_seconds("--plant-timeout-s", args.plant_timeout_s)?;
        let state_timeout = positive_seconds("--state-timeout-s", args.state_timeout_s)?;
        let solve_budget = solve_budget(args.solve_budget_ms)?;
        shared::contract::validate_prefix(&args.prefix).map_err(|e| ConfigError::new("--prefix", e.to_string()))?;
        args.rt.merged_with(&config.rt.controller).validate().map_err(|e| match e {
            runtime::rt::RtError::BadValue { option, message } => ConfigError::new(option, message),
            other => ConfigError::new("--cpu/--fifo-priority", other.to_string()),
        })?;
        args.faults.validate().map_err(|e| ConfigError::new(e.option, e.message))?;
        args.runs.validate()?;
        runtime::cli::check_time_scale("--time-scale", args.time_scale).map_err(|e| ConfigError::new(e.option, e.message))?;
        Ok((config, plant_timeout, state_timeout, solve_budget))
    })();
    let (config, plant_timeout, state_timeout, solve_budget) = match resolved {
        Ok(r) => r,
        Err(e) => {
            eprintln!("controller run: {e}");
            return ExitCode::from(2);
        }
    };
    // systemd's NOTIFY_SOCKET / WATCHDOG_USEC: refused now if unusable, not at the first pet
    if let Err(e) = runtime::notify::init_from_env() {
        eprintln!("controller run: {e}");
        return ExitCode::from(2);
    }
    // a stop during the table's build ends it (LawError::exit_code), before anything is written
    runtime::signals::install();
    // building the ellipsoid table (offline-table without --table) takes seconds: a bad --out
    // is refused first (otherwise the role is checked before the folder, as the plant does)
    if args.law.law == LawKind::OfflineTable && args.law.table.is_none() {
        if let Err(e) = args.runs.check_claimable(&args.out, runtime::files::Role::Controller) {
            let e = run::RunError::OutDir(e);
            eprintln!("controller run: {e}");
            return ExitCode::from(e.exit_code());
        }
    }
    let law = match args.law.prepare(&config) {
        Ok(l) => l,
        Err(e) => {
            eprintln!("controller run: {e}");
            return ExitCode::from(e.exit_code());
        }
    };
    let opts = run::RunOptions {
        prefix: args.prefix.clone(),
        iceoryx2_root: args.iceoryx2_root.clone().or_else(|| config.ipc.root_dir.as_ref().map(PathBuf::from)),
        wait: match args.wait {
            WaitStrategy::Block => runtime::ipc::WaitMode::Block,
            WaitStrategy::Spin => runtime::ipc::WaitMode::SpinThenBlock { spin_us: args.spin_us },
        },
        plant_timeout,
        state_timeout,
        out: args.out.clone(),
        runs: args.runs.clone(),
        solve_budget,
        time_scale: args.time_scale,
        law,
        rt: args.rt.merged_with(&config.rt.controller),
        exit_on_plant_lost: args.on_plant_lost == OnPlantLost::Exit,
        seed: !args.no_seed,
        faults: args.faults.clone(),
        on_outside_design: args.on_outside_design,
    };
    match run::run(&config, &opts) {
        Ok(end) => {
            if end == run::RunEnd::NoPlant {
                eprintln!("controller run: no plant appeared on prefix {:?} within {} s", args.prefix, args.plant_timeout_s);
            }
            ExitCode::from(end.exit_code())
        }
        Err(e) => {
            eprintln!("controller run: {e}");
            ExitCode::from(e.exit_code())
        }
    }
}

fn report_exit(r: Result<(), bench::BenchError>) -> ExitCode {
    match r {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("controller: {e}");
            ExitCode::from(1)
        }
    }
}

fn bench(args: BenchArgs) -> ExitCode {
    let config = match args.scenario.resolve() {
        Ok(c) => c,
        Err(e) => {
            eprintln!("controller bench: {e}");
            return ExitCode::from(2);
        }
    };
    if args.states == 0 || args.round_trips == 0 {
        eprintln!("controller bench: --states and --round-trips must be >= 1");
        return ExitCode::from(2);
    }
    let exe = match std::env::current_exe() {
        Ok(p) => p,
        Err(e) => {
            eprintln!("controller bench: cannot locate this executable: {e}");
            return ExitCode::from(1);
        }
    };
    let opts = bench::BenchOptions {
        out: args.out.clone(),
        states: args.states,
        solvers: args.solvers.clone(),
        round_trips: args.round_trips,
        skip_round_trip: args.skip_round_trip,
        exe,
        display: report::progress::Display::for_stderr(args.quiet),
    };
    if let Some(ft) = std::fs::metadata(&args.out).ok().map(|m| m.file_type()).filter(|t| !t.is_dir()) {
        eprintln!("controller bench: --out {}: is a {}, not a folder", args.out.display(), runtime::files::file_kind(&ft));
        return ExitCode::from(2);
    }
    // its two files would replace a live run's, or be replaced by them
    if let Err(e) = runtime::files::refuse_live_run("--out", &args.out) {
        eprintln!("controller bench: {e}");
        return ExitCode::from(2);
    }
    // a stop ends the bench at its next phase or sample, its peers ended (BenchError::Stopped)
    runtime::signals::install();
    match bench::run_bench(&config, &opts) {
        Ok(report) => {
            print!("{}", bench::table_text(&report));
            println!("
wrote {}/bench.json and bench.txt", args.out.display());
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("controller bench: {e}");
            ExitCode::from(e.exit_code())
        }
    }
}

/// A single-file JSON output (`replay --out`, `table --out`) replaces only an earlier output
/// of its own kind (`runtime::files::check_replaceable`), and is not written into a live run's
/// folder: the run could replace it, or it a file of the run's.
fn check_replaceable(path: &Path, what: &str, is_ours: impl Fn(&serde_json::Value) -> bool) -> Result<(), runtime::files::OutputError> {
    let folder = path.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
    runtime::files::refuse_live_run("--out", folder)?;
    runtime::files::check_replaceable("--out", path, what, |text| serde_json::from_str::<serde_json::Value>(text).is_ok_and(|v| is_ours(&v)))
}

fn replay(args: ReplayArgs) -> ExitCode {
    // a stop ends the replay at its next state (ReplayError::Stopped), or the table's build
    runtime::signals::install();
    let prepared = (|| -> Result<_, String> {
        if let Some(out) = &args.out {
            check_replaceable(out, "replay report", |v| v.get("compared").is_some() && v.get("max_abs_du").is_some()).map_err(|e| e.to_string())?;
            // its folder is made before the replay (as `table` makes its own), so a path that
            // cannot be one is refused before the work, not after it
            if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
                std::fs::create_dir_all(dir).map_err(|e| format!("--out {}: cannot make its folder {}: {e}", out.display(), dir.display()))?;
            }
        }
        let config = args.scenario.resolve().map_err(|e| e.to_string())?;
        if !(args.tolerance.is_finite() && args.tolerance >= 0.0) {
            return Err(format!("--tolerance: {} must be finite and >= 0", args.tolerance));
        }
        let budget = solve_budget(args.solve_budget_ms).map_err(|e| e.to_string())?;
        Ok((config, budget))
    })();
    let (config, solve_budget) = match prepared {
        Ok(p) => p,
        Err(e) => {
            eprintln!("controller replay: {e}");
            return ExitCode::from(2);
        }
    };
    // the recording before the law: the table law's build takes seconds
    let recording = match controller::replay::read_recording(&args.file, &config) {
        Ok(r) => r,
        Err(e) => {
            eprintln!("controller replay: {e}");
            return ExitCode::from(e.exit_code());
        }
    };
    let law = match args.law.prepare(&config) {
        Ok(l) => l,
        Err(e) => {
            eprintln!("controller replay: {e}");
            return ExitCode::from(e.exit_code());
        }
    };
    let opts = controller::replay::ReplayOptions { file: args.file.clone(), law, seed: !args.no_seed, solve_budget, tolerance: args.tolerance };
    let report = match controller::replay::replay(&config, &recording, &opts) {
        Ok(r) => r,
        Err(e) => {
            eprintln!("controller replay: {e}");
            return ExitCode::from(e.exit_code());
        }
    };
    print!("{}", controller::replay::report_text(&report));
    if let Some(out) = &args.out {
        let text = shared::records::json_text(&report).expect("the report serialises");
        if let Err(e) = runtime::files::write_atomic(out, &text) {
            eprintln!("controller replay: --out {}: {e}", out.display());
            return ExitCode::from(1);
        }
    }
    ExitCode::from(if report.differing == 0 { 0 } else { 1 })
}

fn build_table(args: TableArgs) -> ExitCode {
    let config = match args.scenario.resolve() {
        Ok(c) => c,
        Err(e) => {
            eprintln!("controller table: {e}");
            return ExitCode::from(2);
        }
    };
    if let Err(e) = check_replaceable(&args.out, "ellipsoid table", |v| v.get("format").and_then(|f| f.as_str()) == Some(controller::table::FILE_FORMAT)) {
        eprintln!("controller table: {e}");
        return ExitCode::from(2);
    }
    let spec = controller::law::model_spec(&config, config.controller.formulation, config.controller.vertices);
    let levels = controller::table::TableOptions::from_config(&config, spec.formulation).levels;
    let meter = report::progress::Meter::new("controller table", "levels", levels as u64, report::progress::Display::for_stderr(args.quiet));
    // a stop ends the build at its next level, nothing written
    runtime::signals::install();
    let built = controller::table::EllipsoidTable::build_for_config_reporting(&config, &spec, &mut |done, _| {
        meter.set(done as u64, || "solving and nesting the ellipsoids".into());
        runtime::signals::unless_stopped()
    });
    meter.finish(if built.is_ok() { "verified" } else { "not built" });
    let table = match built {
        Ok(t) => t,
        Err(e) => {
            eprintln!("controller table: {e}");
            return ExitCode::from(e.exit_code());
        }
    };
    if let Some(dir) = args.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        if let Err(e) = std::fs::create_dir_all(dir) {
            eprintln!("controller table: --out {}: {e}", args.out.display());
            return ExitCode::from(1);
        }
    }
    match table.save(&args.out) {
        Ok(()) => {
            println!(
                "controller table: {} verified, nested entries in {:.1} s -> {}",
                table.len(),
                table.build_time().as_secs_f64(),
                args.out.display()
            );
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("controller table: {e}");
            ExitCode::from(1)
        }
    }
}

/// The configuration with the command line's overrides applied, validated.
trait Resolve {
    fn resolve(&self) -> Result<Config, ConfigError>;
}

impl Resolve for ConfigArgs {
    fn resolve(&self) -> Result<Config, ConfigError> {
        let config = self.load()?;
        config.validate()?;
        Ok(config)
    }
}

impl Resolve for ScenarioArgs {
    fn resolve(&self) -> Result<Config, ConfigError> {
        let mut config = self.config.load()?;
        // named as the user gave them, not as the case they become
        for (option, v) in [("--mass-scale", self.mass_scale), ("--inertia-scale", self.inertia_scale)] {
            v.map_or(Ok(()), |v| shared::config::check_plant_scale(option, v))?;
        }
        if self.mass_scale.is_some() || self.inertia_scale.is_some() {
            config.simulation.cases = vec![PlantCase {
                mass_scale: self.mass_scale.unwrap_or(1.0),
                inertia_scale: self.inertia_scale.unwrap_or(1.0),
            }];
        }
        config.validate()?;
        Ok(config)
    }
}

fn print_summary(cases: &[TrackingSummary]) {
    println!();
    println!("{:<46} {:>10} {:>11} {:>9} {:>9} {:>8} {:>9} {:>14}", "case (law/formulation/vertices)", "gamma0", "status0", "settle s", "final m", "max|u|", "fallback", "solve ms p50/p99");
    for c in cases {
        let name = format!("{}/{}/{} m x{} I x{}", c.law, c.formulation, c.vertices, c.mass_scale, c.inertia_scale);
        let gamma = c.gamma0.map_or("-".into(), |g| format!("{g:.3}"));
        let settle = c.settle_time_s.map_or("never".into(), |s| format!("{s:.1}"));
        println!(
            "{:<46} {:>10} {:>11} {:>9} {:>9.4} {:>8.4} {:>9} {:>7.1}/{:<6.1}",
            name, gamma, c.status0, settle, c.final_position_error_m, c.max_input_norm, c.fallback_steps, c.solve_time_ms.p50, c.solve_time_ms.p99
        );
    }
    if let Some(reason) = cases.iter().find_map(|c| c.infeasibility_reason.as_ref()) {
        println!("\ninfeasible by construction: {reason}");
        println!("(the controller applied u = u_d at every step; see README, 'Formulations')");
    }
}

fn offline(args: OfflineArgs) -> ExitCode {
    let config = match args.scenario.resolve() {
        Ok(c) => c,
        Err(e) => {
            eprintln!("controller offline: {e}");
            return ExitCode::from(2);
        }
    };
    if let Err(e) = runtime::cli::check_time_scale("--time-scale", args.time_scale) {
        eprintln!("controller offline: {e}");
        return ExitCode::from(2);
    }
    let pace = (args.law.gain_update == GainUpdate::Async)
        .then(|| std::time::Duration::from_secs_f64(config.simulation.period_s / args.time_scale));
    // a stop ends the run at its next step, the finished cases written (run_offline), or the
    // table's build (LawError::exit_code)
    runtime::signals::install();
    // the table's build takes seconds: a bad --out is refused first
    if args.law.law == LawKind::OfflineTable && args.law.table.is_none() {
        if let Err(e) = runtime::files::OutDir::claim_unannounced("--out", &args.out, runtime::files::Role::Offline).map(|claim| claim.abandon()) {
            eprintln!("controller offline: {e}");
            return ExitCode::from(2);
        }
    }
    let law = match args.law.prepare(&config) {
        Ok(l) => l,
        Err(e) => {
            eprintln!("controller offline: {e}");
            return ExitCode::from(e.exit_code());
        }
    };
    let run = OfflineRun {
        law,
        pace,
        cases: config.simulation.cases.clone(),
        out: args.out.clone(),
        display: report::progress::Display::for_stderr(args.quiet),
    };
    eprintln!(
        "controller offline: {} reference, {}, {} case(s), T = {} s, {} s -> {}",
        config.reference.kind.name(),
        run.law.label(),
        run.cases.len(),
        config.simulation.period_s,
        config.simulation.duration_s,
        run.out.display()
    );
    match run_offline(&config, &run) {
        Ok(cases) => {
            print_summary(&cases);
            println!("\nwrote {}/summary.json, <case>/trajectory.csv, ue1.png, ue2.png, xy.png, position_error.png", run.out.display());
            // a signal during the last case's figures: every output is written, its code stays
            match runtime::signals::stop_requested() {
                true => ExitCode::from(runtime::signals::exit_code()),
                false => ExitCode::SUCCESS,
            }
        }
        Err(e) => {
            eprintln!("controller offline: {e}");
            ExitCode::from(e.exit_code())
        }
    }
}

fn main() -> ExitCode {
    lmi::blas::single_threaded();
    let cli: Cli = runtime::cli::parse_command_line();
    let code = match cli.command {
        Command::Offline(args) => offline(args),
        Command::Run(args) => run_controller(args),
        Command::Table(args) => build_table(args),
        Command::Bench(args) => bench(args),
        Command::Campaign(args) => controller::campaign::args::command(args),
        Command::BenchEcho { prefix, wait } => report_exit(bench::echo_peer(&prefix, &wait)),
        Command::BenchUdsEcho { path, wait } => report_exit(bench::uds_echo_peer(&path, &wait)),
        Command::Replay(args) => replay(args),
        Command::PrintConfig(args) => match args.resolve() {
            Ok(config) => {
                print!("{}", config.to_toml());
                ExitCode::SUCCESS
            }
            Err(e) => {
                eprintln!("controller print-config: {e}");
                ExitCode::from(2)
            }
        },
    };
    with_standard_output_written(code)
}

/// `code`, or exit 1 for a command that otherwise succeeded but could not write its standard
/// output (a reader that went away is no failure: `runtime::println!`).
fn with_standard_output_written(code: ExitCode) -> ExitCode {
    let succeeded = code == ExitCode::SUCCESS;
    match runtime::stdout::exit_code_with_output_written("controller", if succeeded { 0 } else { 1 }) {
        0 => code,
        _ if succeeded => ExitCode::from(1),
        _ => code,
    }
}
