//! `plant`: the simulated LABMATE as a process. Publishes its state each sample, receives the
//! controller's torque over iceoryx2, integrates with the true mass and inertia.
//!
//! Exit codes: 0 completed (also after faults the watchdog handled); 1 I/O or IPC failure, or
//! a refused real-time request with `--strict-rt`; 2 bad input (the message names the field
//! and the bound; also an unusable `NOTIFY_SOCKET` / `WATCHDOG_USEC` of systemd); 3 no
//! controller appeared within `--controller-timeout-s`; 4 no live controller for longer than
//! `--controller-timeout-s` mid-run; 9 an injected `--fault exit`;
//! 128 + signal when stopped by SIGINT/SIGTERM/SIGHUP (outputs are written in every case once the
//! output directory exists; `summary.json` is also rewritten every 50 periods, so a killed
//! plant leaves a recent one with `outcome: "running"`).

// eprintln!/eprint! that never panic on a closed or hung-up standard error (runtime docs)
#[macro_use]
extern crate runtime;

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::{Duration, Instant};

use clap::Parser;
use plant::log::{check_resumable, last_period, Checkpoint, CsvLog, RowSink, StepRow, PLANT_CSV_HEADER};
use plant::model::Plant;
use plant::run::{default_lockstep_timeout, run, End, LoopOptions, Mode, WatchdogOptions};
use plant::summary::{summary_json, write_histograms, write_summary, Labels, PlantSummary};
use runtime::background::FileWriter;
use plant::torque::{HoldPolicy, SafeInput};
use shared::choice::WaitStrategy;
use shared::config::Config;
use runtime::faults::FaultArgs;
use shared::model::{integrate_zoh, Input, State};
use shared::contract::{new_run_id, DEFAULT_PREFIX};
use runtime::ipc::{IpcConfig, IpcError, PlantEndpoint, WaitMode};
use runtime::files::{read_head_and_tail, Role, RowFile, RESUME_TAIL_BYTES};
use runtime::rt::RtArgs;
use runtime::runs::RunsArgs;

#[global_allocator]
static ALLOC: runtime::alloc_count::CountingAllocator = runtime::alloc_count::CountingAllocator;

#[derive(Parser)]
#[command(name = "plant", version, about = "Simulated LABMATE plant: state out, torque in, over iceoryx2", after_help = runtime::cli::EXIT_CODES)]
struct Cli {
    /// Run prefix shared with the controller (isolates runs).
    #[arg(long, default_value = DEFAULT_PREFIX)]
    prefix: String,
    /// iceoryx2's root directory (sockets, service and node files); the same for both
    /// processes of a loop. Default: the configuration's ipc.root_dir, else /tmp/iceoryx2-u<uid>.
    #[arg(long, value_name = "DIR")]
    iceoryx2_root: Option<PathBuf>,
    /// TOML configuration file (defaults: the paper's scenario).
    #[arg(long)]
    config: Option<PathBuf>,
    /// True mass as a multiple of the configured nominal mass.
    #[arg(long, allow_hyphen_values = true, default_value_t = 1.0)]
    mass_scale: f64,
    /// True inertia as a multiple of the configured nominal inertia.
    #[arg(long, allow_hyphen_values = true, default_value_t = 1.0)]
    inertia_scale: f64,
    /// Simulated duration in seconds (overrides simulation.duration_s).
    #[arg(long, allow_hyphen_values = true)]
    duration: Option<f64>,
    /// lockstep: wait for each answer (deterministic); realtime: wall-clock periods.
    #[arg(long, value_parser = runtime::cli::choice::<Mode>(), default_value_t = Mode::Lockstep)]
    mode: Mode,
    /// Realtime: run this many times faster than real time (period T / X; 0.001 to 1000).
    #[arg(long, allow_hyphen_values = true, default_value_t = 1.0)]
    time_scale: f64,
    /// Input applied for a period without a valid torque.
    #[arg(long, value_parser = runtime::cli::choice::<HoldPolicy>(), default_value_t = HoldPolicy::HoldLast)]
    hold: HoldPolicy,
    /// How waits for torque block.
    #[arg(long, value_parser = runtime::cli::choice::<WaitStrategy>(), default_value_t = WaitStrategy::Block)]
    wait: WaitStrategy,
    /// Spin window of --wait spin, microseconds.
    #[arg(long, default_value_t = 200)]
    spin_us: u32,
    /// Longest wait for the controller to appear, to answer one sample (lockstep), or to come
    /// back (realtime), seconds.
    #[arg(long, allow_hyphen_values = true, default_value_t = 10.0)]
    controller_timeout_s: f64,
    /// Realtime: time kept between the answer deadline and the next period, microseconds
    /// (default: a tenth of the wall-clock period, at most 1000).
    #[arg(long, allow_hyphen_values = true)]
    deadline_margin_us: Option<f64>,
    /// Lockstep: longest wall-clock wait for one answer before the watchdog enters the safe
    /// state, seconds (default: max(safety.watchdog_periods x T, 2 s), so a slow but healthy
    /// solve is not taken for a fault).
    #[arg(long, allow_hyphen_values = true)]
    lockstep_watchdog_s: Option<f64>,
    /// Resume from the last period logged in this plant.csv (of a killed plant): start at the
    /// state after that period, with the next sequence number (a new plant run id).
    #[arg(long)]
    resume_from: Option<PathBuf>,
    /// Measurement noise: standard deviations of x, y, phi, v, omega (m, m, rad, m/s, rad/s),
    /// comma-separated, added to every published state (Gaussian, seeded by --noise-seed);
    /// the integrated state and plant.csv are noise-free.
    #[arg(long, value_name = "SX,SY,SPHI,SV,SOMEGA", value_delimiter = ',', allow_hyphen_values = true)]
    state_noise: Option<Vec<f64>>,
    /// Seed of the --state-noise generator.
    #[arg(long, default_value_t = 1)]
    noise_seed: u64,
    /// Output directory (plant.csv, summary.json, histograms).
    #[arg(long, default_value = "out/plant")]
    out: PathBuf,
    #[command(flatten)]
    runs: RunsArgs,
    #[command(flatten)]
    rt: RtArgs,
    #[command(flatten)]
    faults: FaultArgs,
}

/// The plant's row sink: `plant.csv`, plus `summary.json` rewritten at each checkpoint by a
/// writer thread (`runtime::background`: the file replacement can block for long enough to
/// cost periods).
struct Recorder<'a> {
    csv: CsvLog<RowFile>,
    out: &'a Path,
    labels: &'a Labels,
    config: &'a Config,
    steps: u64,
    checkpoints: FileWriter,
}

impl RowSink for Recorder<'_> {
    fn row(&mut self, row: &StepRow) -> std::io::Result<()> {
        self.csv.row(row)
    }

    fn checkpoint(&mut self, c: &Checkpoint<'_>) -> std::io::Result<()> {
        let s = PlantSummary::checkpoint(self.labels.clone(), self.steps, self.config, c);
        let text = summary_json(&s).map_err(std::io::Error::other)?;
        self.checkpoints.offer(self.out.join("summary.json"), text).map_err(std::io::Error::other)
    }
}

/// Where a resumed plant starts: first seq, state, the input it holds.
type ResumePoint = (u64, State, Input);

/// `--resume-from`: the point after the file's last logged period, if that period is one of
/// this run's (`config`) with its time and a state inside the envelope.
fn resume_point(path: &Path, plant: &Plant, config: &Config) -> Result<Option<ResumePoint>, Fail> {
    // only the header and the end: the file of a long run may be gigabytes
    let (head, tail) = read_head_and_tail("--resume-from", path, RESUME_TAIL_BYTES).map_err(|e| Fail::BadInput(e.to_string()))?;
    let refused = |e: String| Fail::BadInput(format!("--resume-from {}: {e}", path.display()));
    let last = last_period(&(head + &tail)).map_err(refused)?;
    if let Some(p) = &last {
        check_resumable(p, config.simulation.steps() as u64, config.simulation.period_s, &config.safety).map_err(refused)?;
    }
    Ok(last.map(|(seq, _, z, u)| {
        let (z, u) = (State::from_column_slice(&z), Input::new(u[0], u[1]));
        let next = integrate_zoh(&plant.gains(), &z, &u, plant.period_s(), plant.substeps());
        (seq + 1, next, u)
    }))
}

/// Why the plant stopped before or instead of its loop; [`Fail::code`] is the one mapping to
/// exit codes (listed in `--help`).
#[derive(Debug, thiserror::Error)]
enum Fail {
    /// An option, the configuration, a file, the prefix or --out (exit 2).
    #[error("{0}")]
    BadInput(String),
    /// I/O, IPC, a refused real-time request with --strict-rt (exit 1).
    #[error("{0}")]
    Failed(String),
    /// No controller appeared in time (exit 3).
    #[error("{0}")]
    NoController(String),
    /// Stopped by a signal before the loop (exit 128 + n).
    #[error("{detail}")]
    Signalled { detail: String, code: u8 },
}

impl Fail {
    fn code(&self) -> u8 {
        match self {
            Fail::BadInput(_) => 2,
            Fail::Failed(_) => 1,
            Fail::NoController(_) => 3,
            Fail::Signalled { code, .. } => *code,
        }
    }

    /// How summary.json names this end.
    fn end(&self) -> &'static str {
        match self {
            Fail::BadInput(_) | Fail::Failed(_) => "failed",
            Fail::NoController(_) => "controller_absent",
            Fail::Signalled { .. } => "interrupted",
        }
    }
}

/// A rejected argument: exit code 2.
fn bad(msg: String) -> Result<(), Fail> {
    Err(Fail::BadInput(msg))
}

fn check_range(option: &'static str, v: f64, lo_excl: f64, hi_incl: f64) -> Result<(), Fail> {
    runtime::cli::check_range(option, v, lo_excl, hi_incl).map_err(|e| Fail::BadInput(e.to_string()))
}

fn resolve(cli: &Cli) -> Result<Config, Fail> {
    for (option, v) in [("--mass-scale", cli.mass_scale), ("--inertia-scale", cli.inertia_scale)] {
        shared::config::check_plant_scale(option, v).map_err(|e| Fail::BadInput(e.to_string()))?;
    }
    runtime::cli::check_time_scale("--time-scale", cli.time_scale).map_err(|e| Fail::BadInput(e.to_string()))?;
    check_range("--controller-timeout-s", cli.controller_timeout_s, 0.0, 86_400.0)?;
    if cli.spin_us > 1_000_000 {
        bad(format!("--spin-us: {} must be <= 1000000", cli.spin_us))?;
    }
    let mut config = match &cli.config {
        Some(path) => runtime::files::load_config(path).map_err(|e| Fail::BadInput(e.to_string()))?,
        None => Config::default(),
    };
    if let Some(d) = cli.duration {
        check_range("--duration", d, 0.0, 1e9)?;
        config.simulation.duration_s = d;
    }
    config.validate().map_err(|e| Fail::BadInput(e.to_string()))?;
    if let Some(m) = cli.deadline_margin_us {
        let half_period_us = config.simulation.period_s / cli.time_scale * 1e6 / 2.0;
        if !(m.is_finite() && m >= 0.0 && m < half_period_us) {
            bad(format!("--deadline-margin-us: {m} must be >= 0 and < half the wall-clock period ({half_period_us} us)"))?;
        }
    }
    cli.rt.validate().map_err(|e| Fail::BadInput(e.to_string()))?;
    cli.rt.merged_with(&config.rt.plant).validate().map_err(|e| Fail::BadInput(format!("{e} (with [rt.plant] of the configuration)")))?;
    cli.faults.validate().map_err(|e| Fail::BadInput(e.to_string()))?;
    cli.runs.validate().map_err(|e| Fail::BadInput(e.to_string()))?;
    if let Some(w) = cli.lockstep_watchdog_s {
        check_range("--lockstep-watchdog-s", w, 0.0, 86_400.0)?;
    }
    if let Some(sigma) = &cli.state_noise {
        if sigma.len() != 5 {
            bad(format!("--state-noise: {} values given, 5 expected (x, y, phi, v, omega)", sigma.len()))?;
        }
        for (name, s) in ["x", "y", "phi", "v", "omega"].iter().zip(sigma) {
            if !(s.is_finite() && (0.0..=10.0).contains(s)) {
                bad(format!("--state-noise: sigma of {name} = {s} must be in [0, 10]"))?;
            }
        }
    }
    Ok(config)
}

fn main() -> ExitCode {
    runtime::signals::install();
    let cli: Cli = runtime::cli::parse_command_line();
    match real_main(&cli) {
        Ok(code) => ExitCode::from(code),
        Err(fail) => {
            eprintln!("plant: {fail}");
            ExitCode::from(fail.code())
        }
    }
}

/// The plant process from the command line to its exit code. One piece: it is the fixed
/// order of start-up (validate, claim --out, real-time setup, endpoint, wait for the
/// controller), the loop, and the summary written on every path out; each early exit writes
/// the summary of what it got to, which needs the same locals.
fn real_main(cli: &Cli) -> Result<u8, Fail> {
    let config = resolve(cli)?;
    // NOTIFY_SOCKET and WATCHDOG_USEC are inputs too: unusable ones are refused here, not
    // found out when systemd kills a plant that never said it was ready
    runtime::notify::init_from_env().map_err(|e| Fail::BadInput(e.to_string()))?;
    let ipc = IpcConfig::new(&cli.prefix)
        .and_then(|c| c.with_root_from(cli.iceoryx2_root.as_deref(), &config))
        .map_err(|e| match e {
            IpcError::InvalidPrefix(p) => Fail::BadInput(format!("--prefix: {p}")),
            e => Fail::BadInput(e.to_string()),
        })?;
    let wait = match cli.wait {
        WaitStrategy::Block => WaitMode::Block,
        WaitStrategy::Spin => WaitMode::SpinThenBlock { spin_us: cli.spin_us },
    };
    let ipc = ipc.with_wait(wait);
    let run_id = new_run_id();
    let mut plant = Plant::new(&config, cli.mass_scale, cli.inertia_scale, run_id);
    if let Some(s) = &cli.state_noise {
        plant.set_noise(plant::model::StateNoise::new([s[0], s[1], s[2], s[3], s[4]], cli.noise_seed));
    }
    let steps = config.simulation.steps() as u64;
    let mut first_seq = 0;
    if let Some(path) = &cli.resume_from {
        // the file this run replaces as it starts: its rows would be lost
        let own = cli.out.join("plant.csv");
        if runtime::files::same_file(path, &own) {
            return Err(Fail::BadInput(format!(
                "--resume-from {}: is this run's own output {} (--out), which the resumed run would replace; resume into another --out",
                path.display(),
                own.display()
            )));
        }
        match resume_point(path, &plant, &config)? {
            Some((seq, z, u)) => {
                plant.set_state(z);
                plant.write(u);
                first_seq = seq.min(steps);
                eprintln!("plant: resuming from {} at sample {first_seq}", path.display());
            }
            None => eprintln!("plant: {} holds no complete period; starting at sample 0", path.display()),
        }
    }
    // declared before the endpoint, so it drops after it: every way out removes the prefix's
    // iceoryx2 leftovers when no process of it is alive any more (as the controller does)
    let _leftovers = runtime::ipc::LeftoversAtExit(&ipc);
    // The role first, then the output directory, then its files: a refused second plant (same
    // prefix, or same --out) must leave every byte of the live run as it was.
    let mut ep = match PlantEndpoint::new(&ipc) {
        Ok(ep) => ep,
        Err(e) if e.is_refused_prefix() => return Err(Fail::BadInput(format!("--prefix: {e}"))),
        // names --iceoryx2-root or --prefix itself
        Err(e @ IpcError::Domain(_)) => return Err(Fail::BadInput(e.to_string())),
        Err(IpcError::Interrupted) => {
            let code = runtime::signals::exit_code();
            return Err(Fail::Signalled { detail: "stopped by a signal while opening the prefix".into(), code });
        }
        Err(e) => return Err(Fail::Failed(e.to_string())),
    };
    // a stop that lands between the loop's look at the flag and its wait for a torque ends
    // that wait at once, not at the controller timeout (the final answer's wait turns it off)
    ep.end_waits_on_stop(true);
    // (after reading --resume-from: it may name the file this run is about to replace)
    let out = cli.runs.claim(&cli.out, Role::Plant).map_err(|e| Fail::BadInput(e.to_string()))?;
    eprintln!("plant: writing to {}", out.path().display());
    let csv_path = out.join("plant.csv");
    let file = RowFile::create(&csv_path, PLANT_CSV_HEADER).map_err(|e| Fail::BadInput(e.to_string()))?;
    let csv = CsvLog::new(file, false).map_err(|e| Fail::Failed(format!("{}: {e}", csv_path.display())))?;
    let safe = SafeInput::from_config(&config, plant.gains());
    let mut watchdog = WatchdogOptions::from_config(&config, safe);
    watchdog.lockstep_timeout = match cli.lockstep_watchdog_s {
        Some(s) => Duration::from_secs_f64(s),
        None => default_lockstep_timeout(config.safety.watchdog_periods, config.simulation.period_s),
    };
    let labels = Labels {
        mode: cli.mode.name(),
        time_scale: cli.time_scale,
        hold: cli.hold.name(),
        wait: match wait {
            WaitMode::Block => "block".into(),
            WaitMode::SpinThenBlock { spin_us } => format!("spin {spin_us} us"),
        },
        prefix: cli.prefix.clone(),
        plant_run_id: shared::records::RunIdHex(run_id).to_string(),
        mass_scale: cli.mass_scale,
        inertia_scale: cli.inertia_scale,
        period_s: config.simulation.period_s,
        u_max: config.limits.u_max,
        watchdog_periods: config.safety.watchdog_periods,
        safe_state: config.safety.safe_state.name(),
        lockstep_watchdog_s: watchdog.lockstep_timeout.as_secs_f64(),
        first_seq,
        resumed_from: cli.resume_from.as_ref().map(|p| p.display().to_string()),
        fault_injection: cli.faults.fault.map(|f| {
            format!("{} at {} every {} ({} ms)", plant::log::fault_name(f), cli.faults.fault_step, cli.faults.fault_every, cli.faults.fault_ms)
        }),
    };
    // Every exit after this point leaves a summary.
    let early_exit = |plant: &Plant, fail: Fail, rt: serde_json::Value| -> Fail {
        let mut s = PlantSummary::without_loop(labels.clone(), steps, plant, &config, fail.end(), Some(fail.to_string()), fail.code() as i32);
        s.rt = rt;
        if let Err(e) = write_summary(out.path(), &s) {
            eprintln!("plant: {e}");
        }
        fail
    };

    let rt = match cli.rt.merged_with(&config.rt.plant).apply("plant") {
        Ok(report) => serde_json::to_value(&report).unwrap_or_default(),
        Err(e) => return Err(early_exit(&plant, Fail::Failed(e.to_string()), serde_json::Value::Null)),
    };

    if cli.mode == Mode::Realtime {
        // The default 50 us timer slack would add to every wake-up (SCHED_FIFO threads get
        // none anyway); 1 ns asks for the earliest expiry the hrtimer can give.
        // SAFETY: PR_SET_TIMERSLACK takes a plain integer and affects only this thread.
        unsafe {
            libc::prctl(libc::PR_SET_TIMERSLACK, 1 as libc::c_ulong);
        }
    }
    // the endpoint exists and the outputs are claimed: units ordered after this one may start
    runtime::notify::ready();
    runtime::notify::status("waiting for a controller");
    let timeout = Duration::from_secs_f64(cli.controller_timeout_s);
    eprintln!(
        "plant: {} mode, mass x{}, inertia x{}, {} steps of {} s{}; waiting up to {} s for a controller on prefix {:?}",
        cli.mode.name(),
        cli.mass_scale,
        cli.inertia_scale,
        steps,
        config.simulation.period_s,
        if cli.mode == Mode::Realtime { format!(" at time scale {}", cli.time_scale) } else { String::new() },
        cli.controller_timeout_s,
        cli.prefix
    );
    // In slices, so a stop request that arrived before the wait began is seen too.
    let give_up = Instant::now() + timeout;
    let appeared = loop {
        runtime::notify::pet();
        if runtime::signals::stop_requested() {
            break Err(IpcError::Interrupted);
        }
        let left = give_up.saturating_duration_since(Instant::now());
        match ep.wait_for_controller(left.min(Duration::from_millis(200))) {
            Ok(false) if !left.is_zero() => continue,
            other => break other,
        }
    };
    match appeared {
        Ok(true) => {}
        Ok(false) => {
            let msg = format!("controller did not appear within {} s (prefix {:?})", cli.controller_timeout_s, cli.prefix);
            return Err(early_exit(&plant, Fail::NoController(msg), rt));
        }
        Err(IpcError::Interrupted) => {
            let code = runtime::signals::exit_code();
            return Err(early_exit(&plant, Fail::Signalled { detail: "stopped by a signal while waiting for the controller".into(), code }, rt));
        }
        Err(e) => return Err(early_exit(&plant, Fail::Failed(e.to_string()), rt)),
    }

    let opts = LoopOptions {
        mode: cli.mode,
        time_scale: cli.time_scale,
        hold: cli.hold,
        steps,
        first_seq,
        u_max: config.limits.u_max,
        controller_timeout: timeout,
        margin_ns: cli.deadline_margin_us.map(|m| (m * 1e3) as u64),
        watchdog,
        faults: cli.faults.clone(),
        allocations: runtime::alloc_count::thread_allocations,
        alive: runtime::notify::pet,
        alive_every: runtime::notify::pet_interval(),
    };
    let checkpoints = match FileWriter::spawn("checkpoints") {
        Ok(w) => w,
        Err(e) => return Err(early_exit(&plant, Fail::Failed(format!("starting the checkpoint writer: {e}")), rt)),
    };
    runtime::notify::status("running");
    let mut sink = Recorder { csv, out: out.path(), labels: &labels, config: &config, steps, checkpoints };
    let result = run(&mut ep, &mut plant, &opts, &mut sink, &runtime::signals::stop_requested);
    runtime::notify::stopping();
    // the last checkpoint is on disk before the final summary replaces it
    let flushed = sink.checkpoints.finish();
    let outcome = match result {
        Ok(o) => o,
        Err(failure) => {
            // what the loop counted until it failed, not the zeros of a run that never began
            let fail = Fail::Failed(failure.error.to_string());
            let mut summary = PlantSummary::from_outcome(labels.clone(), steps, &plant, &config, &failure.outcome, fail.code() as i32);
            summary.end = fail.end().into();
            summary.end_detail = Some(fail.to_string());
            summary.rt = rt;
            if let Err(e) = write_summary(out.path(), &summary) {
                eprintln!("plant: {e}");
            }
            return Err(fail);
        }
    };
    if let Err(e) = flushed {
        // as a failed checkpoint during the run: the run failed, its summary says why
        return Err(early_exit(&plant, Fail::Failed(format!("summary.json checkpoint: {e}")), rt));
    }
    let code: u8 = match outcome.end {
        End::Completed => 0,
        End::Interrupted => runtime::signals::exit_code(),
        End::ControllerLost { .. } => 4,
    };
    let mut summary = PlantSummary::from_outcome(labels.clone(), steps, &plant, &config, &outcome, code as i32);
    summary.rt = rt;
    write_summary(out.path(), &summary).map_err(|e| Fail::Failed(e.to_string()))?;
    write_histograms(out.path(), &outcome, cli.mode == Mode::Realtime).map_err(|e| Fail::Failed(e.to_string()))?;
    let c = &summary.counters;
    let f = &summary.faults;
    eprintln!(
        "plant: {} after {} periods; answered {}, late {}, held {} (safe state {}), rejected {}, skipped {}; watchdog trips {}, controller lost {}, reconnects {}, max detect {:.1} ms; round trip p50 {:.1} us p99 {:.1} us; final position error {:.3e} m",
        summary.end,
        c.periods_integrated,
        c.answered,
        c.late_torques,
        c.hold_steps,
        f.safe_state_steps,
        c.rejected_torques,
        c.skipped_periods,
        f.watchdog_trips,
        f.controller_lost,
        f.reconnects,
        f.max_detect_ms,
        summary.round_trip_us.p50,
        summary.round_trip_us.p99,
        summary.final_position_error_m
    );
    if let Some(d) = &summary.end_detail {
        eprintln!("plant: {d}");
    }
    Ok(code)
}
