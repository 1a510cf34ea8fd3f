//! The command line of `rehearse`, and the configuration the children will resolve from it
//! (validated here first, so bad input exits 2 before anything starts).

use std::path::PathBuf;

use clap::{Parser, ValueEnum};
use crate::scenario::Scenario;
use runtime::cli::choice;
use shared::config::Config;
use crate::two_host::TwoHost;
use crate::{bad, range, Fail};

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub(crate) enum StartOrder {
    PlantFirst,
    ControllerFirst,
}

// The choices forwarded to the processes: the same types (and names) the plant and the
// controller parse, so a value clap takes here is one they take.
pub(crate) use shared::choice::{GainUpdate, HoldPolicy, LawKind, LoopMode as Mode, SolverKind, WaitStrategy as Wait};

#[derive(Parser, Debug)]
#[command(
    name = "rehearse",
    version,
    about = "Two-process rehearsal: plant + controller over iceoryx2, merged timing report",
    after_help = runtime::cli::EXIT_CODES
)]
pub(crate) struct Cli {
    /// lockstep (default: the plant waits for each answer, deterministic, equals `controller
    /// offline`) or realtime (wall-clock periods scaled by --time-scale, late answers held).
    /// With --fault, the default is realtime for controller-crash, plant-crash,
    /// controller-stall, plant-stall and delay-torque (wall-clock faults), lockstep for the
    /// others.
    #[arg(long, value_parser = choice::<Mode>())]
    pub(crate) mode: Option<Mode>,
    /// Realtime: run this many times faster than real time (0.001 to 1000).
    #[arg(long, allow_hyphen_values = true, default_value_t = 1.0)]
    pub(crate) time_scale: f64,
    /// The configuration both processes get (resolved here, written once, passed to both).
    #[command(flatten)]
    pub(crate) scenario: runtime::cli::ConfigArgs,
    /// iceoryx2's root directory for both processes (sets ipc.root_dir of the configuration
    /// they read). Default: the configuration's, else /tmp/iceoryx2-u<uid>.
    #[arg(long, value_name = "DIR")]
    pub(crate) iceoryx2_root: Option<PathBuf>,
    /// True mass as a multiple of nominal (plant).
    #[arg(long, allow_hyphen_values = true, default_value_t = 1.0)]
    pub(crate) mass_scale: f64,
    /// True inertia as a multiple of nominal (plant).
    #[arg(long, allow_hyphen_values = true, default_value_t = 1.0)]
    pub(crate) inertia_scale: f64,
    /// Controller solve budget in ms (default: none in lockstep; in realtime with
    /// --gain-update sync or ahead controller.solve_budget_fraction x T / time scale, with async 10 T /
    /// time scale but at least 1 s, as the worker's solve is off the critical path).
    #[arg(long, allow_hyphen_values = true)]
    pub(crate) solve_budget_ms: Option<f64>,
    /// Controller law (default: online, the paper's).
    #[arg(long, value_parser = choice::<LawKind>())]
    pub(crate) law: Option<LawKind>,
    /// LMI solver of the controller's online law (default: clarabel).
    #[arg(long, value_parser = choice::<SolverKind>())]
    pub(crate) solver: Option<SolverKind>,
    /// sync: solve before answering; async: answer at once, solve in a worker thread; ahead:
    /// after answering, solve for the predicted next state, verify at the next step.
    /// Default: sync in lockstep, async in realtime.
    #[arg(long, value_parser = choice::<GainUpdate>())]
    pub(crate) gain_update: Option<GainUpdate>,
    /// How both processes wait for samples (spin: for --spin-us, then block).
    #[arg(long, value_parser = choice::<Wait>(), default_value_t = Wait::Block)]
    pub(crate) wait: Wait,
    /// Spin window of --wait spin, microseconds (at most 1000000).
    #[arg(long, default_value_t = 200)]
    pub(crate) spin_us: u32,
    /// Plant hold policy for periods without a valid torque.
    #[arg(long, value_parser = choice::<HoldPolicy>(), default_value_t = HoldPolicy::HoldLast)]
    pub(crate) hold: HoldPolicy,
    /// Service prefix shared by both processes (default: unique per run, rh<pid>x<nanos>).
    #[arg(long)]
    pub(crate) prefix: Option<String>,
    /// Output directory of this run. One that holds an earlier run is refused (exit 2) unless
    /// --replace is given. Default: a new folder under --out-root.
    #[arg(long, value_name = "DIR")]
    pub(crate) out: Option<PathBuf>,
    /// With --out: replace the earlier run the folder holds (its known files are removed).
    #[arg(long, requires = "out")]
    pub(crate) replace: bool,
    /// Without --out, each run writes into a new folder <root>/<UTC start> (default root
    /// out/rehearse, 20 newest kept; <root>/latest points at the newest).
    #[command(flatten)]
    pub(crate) runs: runtime::runs::RunsArgs,
    /// Pass/fail bounds on the run's figures, comma-separated: FIGURE OP BOUND with OP one of
    /// <= < >= > ==, FIGURE a summary.json or timing.json key (dotted), e.g.
    /// `late_torques<=0,round_trip_us.p99<=500`. A failed (or absent) figure: exit 5, after
    /// every output is written.
    #[arg(long, value_name = "LIST", allow_hyphen_values = true)]
    pub(crate) criteria: Option<String>,
    /// No live status while the loop runs (by default: a progress bar on a terminal, else a
    /// status line on stderr every 5 s).
    #[arg(long)]
    pub(crate) quiet: bool,
    /// Which process starts first.
    #[arg(long, value_enum, default_value_t = StartOrder::PlantFirst)]
    pub(crate) start: StartOrder,
    /// Pause between starting the first and the second process, ms.
    #[arg(long, default_value_t = 0)]
    pub(crate) start_delay_ms: u64,
    /// How long each process waits for the other to appear, seconds.
    #[arg(long, allow_hyphen_values = true, default_value_t = 10.0)]
    pub(crate) peer_timeout_s: f64,
    /// Pin the plant to this CPU.
    #[arg(long)]
    pub(crate) plant_cpu: Option<usize>,
    /// Pin the controller's main thread to this CPU.
    #[arg(long)]
    pub(crate) controller_cpu: Option<usize>,
    /// SCHED_FIFO priority of the controller, 1..=98; the plant gets one more (it owns the
    /// clock).
    #[arg(long, value_parser = clap::value_parser!(u8).range(1..=MAX_CONTROLLER_FIFO_PRIORITY as i64))]
    pub(crate) fifo_priority: Option<u8>,
    /// mlockall in both processes.
    #[arg(long)]
    pub(crate) mlockall: bool,
    /// Fail instead of warning when a real-time request is refused.
    #[arg(long)]
    pub(crate) strict_rt: bool,
    /// Run the cases of a TOML file as process pairs and tabulate their verdicts (see
    /// `rehearse/src/campaign.rs` and docs/campaigns.md); only --out and --campaign-jobs apply.
    #[arg(long, value_name = "FILE")]
    pub(crate) campaign: Option<PathBuf>,
    /// With --campaign: cases run at once, each on its own prefix (1..=8; default the file's
    /// `jobs`, else 1).
    #[arg(long, value_name = "N", requires = "campaign")]
    pub(crate) campaign_jobs: Option<usize>,
    /// Do not draw the PNG figures.
    #[arg(long)]
    pub(crate) no_plots: bool,
    /// Rehearse a failure (see the README, *Faults*).
    #[arg(long, value_enum)]
    pub(crate) fault: Option<Scenario>,
    /// Step at which the fault fires (crash scenarios: the victim's CSV row count).
    #[arg(long, default_value_t = 50)]
    pub(crate) fault_step: u64,
    /// Fire again every N steps (0: once; not for the crash scenarios).
    #[arg(long, default_value_t = 0)]
    pub(crate) fault_every: u64,
    /// Stall or delay length, or for the crash scenarios the pause before the restart, ms
    /// (default: 500; delay-torque: 1.5 wall-clock periods).
    #[arg(long, allow_hyphen_values = true)]
    pub(crate) fault_ms: Option<f64>,
    /// Plant: lockstep watchdog, seconds (default max(safety.watchdog_periods x T, 2 s)).
    #[arg(long, allow_hyphen_values = true)]
    pub(crate) lockstep_watchdog_s: Option<f64>,
    /// Controller: no state for this long -> plant lost, seconds (default: realtime
    /// max(2 x watchdog_periods x T / time scale, 0.2 s); lockstep 2 x the lockstep watchdog
    /// + 0.5 s).
    #[arg(long, allow_hyphen_values = true)]
    pub(crate) state_timeout_s: Option<f64>,
    /// Run the halves as two hosts joined by the Zenoh bridge: netns (two network namespaces
    /// and a veth; root), loopback (two endpoints on 127.0.0.1), auto (netns if possible).
    /// Needs the `bridge` binary (`cargo run` builds it with --features zenoh).
    #[arg(long, value_enum)]
    pub(crate) two_host: Option<TwoHost>,
    /// Two hosts: the bridges' Zenoh lease, ms (a silent link is declared lost after it).
    #[arg(long, default_value_t = 1000)]
    pub(crate) bridge_lease_ms: u64,
    /// Two hosts: join the bridges by plain TCP (`bridge --insecure`) instead of mutually
    /// authenticated TLS with throw-away certificates made in DIR/tls.
    #[arg(long)]
    pub(crate) two_host_insecure: bool,
    /// Record both sample streams to this MCAP file with `recorder`, started before the loop
    /// (docs/recording.md); its log is in DIR/recorder/.
    #[arg(long, value_name = "FILE.mcap")]
    pub(crate) record: Option<PathBuf>,
}

/// The plant runs one SCHED_FIFO level above the controller, and 99 is the highest.
const MAX_CONTROLLER_FIFO_PRIORITY: u8 = 98;

impl Cli {
    /// `--gain-update`, or its default: asynchronous in realtime, synchronous in lockstep.
    pub(crate) fn gain_update(&self) -> GainUpdate {
        self.gain_update.unwrap_or(if self.realtime() { GainUpdate::Async } else { GainUpdate::Sync })
    }

    /// The online law's solver and gain update (with their defaults), or None for the table
    /// law, which has neither.
    pub(crate) fn online_law(&self) -> Option<(SolverKind, GainUpdate)> {
        (self.law != Some(LawKind::OfflineTable)).then(|| (self.solver.unwrap_or(SolverKind::Clarabel), self.gain_update()))
    }

    pub(crate) fn realtime(&self) -> bool {
        match self.mode {
            Some(m) => m == Mode::Realtime,
            None => self.fault.is_some_and(|f| f.default_realtime()),
        }
    }
}

/// Why the path given as `option` cannot be passed on as text, if it cannot.
pub(crate) fn not_utf8(option: &str, path: &std::path::Path) -> Option<String> {
    path.to_str().is_none().then(|| format!("{option}: {} is not UTF-8 (rehearse passes its paths on to its processes as text); give a path in UTF-8", path.display()))
}

/// The configuration as the children will resolve it (checked here first for a clean exit 2).
pub(crate) fn resolve(cli: &Cli) -> Result<Config, Fail> {
    runtime::cli::check_time_scale("--time-scale", cli.time_scale).map_err(|e| bad(e.to_string()))?;
    for (option, v) in [("--mass-scale", cli.mass_scale), ("--inertia-scale", cli.inertia_scale)] {
        shared::config::check_plant_scale(option, v).map_err(|e| bad(e.to_string()))?;
    }
    range("--peer-timeout-s", cli.peer_timeout_s, 0.0, 86_400.0)?;
    if let Some(ms) = cli.solve_budget_ms {
        range("--solve-budget-ms", ms, 0.0, 1e9)?;
    }
    if cli.start_delay_ms > 600_000 {
        return Err(bad(format!("--start-delay-ms: {} must be <= 600000", cli.start_delay_ms)));
    }
    if cli.spin_us > 1_000_000 {
        return Err(bad(format!("--spin-us: {} must be <= 1000000", cli.spin_us)));
    }
    if let Some(p) = &cli.prefix {
        shared::contract::validate_prefix(p).map_err(|e| bad(format!("--prefix: {e}")))?;
    }
    // paths go to the processes and bridges on their command lines and into JSON as text
    let paths = [("--out", &cli.out), ("--out-root", &cli.runs.out_root), ("--record", &cli.record), ("--config", &cli.scenario.config), ("--iceoryx2-root", &cli.iceoryx2_root)];
    if let Some(why) = paths.iter().find_map(|(option, path)| not_utf8(option, path.as_deref()?)) {
        return Err(bad(why));
    }
    if let Some(d) = cli.scenario.duration {
        range("--duration", d, 0.0, 1e9)?;
    }
    let mut config = cli.scenario.load().map_err(|e| bad(e.to_string()))?;
    config.validate().map_err(|e| bad(e.to_string()))?;
    if let Some(w) = cli.lockstep_watchdog_s {
        range("--lockstep-watchdog-s", w, 0.0, 86_400.0)?;
    }
    if let Some(t) = cli.state_timeout_s {
        range("--state-timeout-s", t, 0.0, 86_400.0)?;
    }
    if let Some(ms) = cli.fault_ms {
        if !(ms.is_finite() && (0.0..=600_000.0).contains(&ms)) {
            return Err(bad(format!("--fault-ms: {ms} must be in [0, 600000]")));
        }
    }
    if let Some(f) = cli.fault {
        let steps = config.simulation.steps() as u64;
        if cli.fault_step >= steps {
            return Err(bad(format!("--fault-step: {} must be < the run's {steps} steps", cli.fault_step)));
        }
        if f.by_launcher() {
            if cli.fault_step == 0 {
                return Err(bad(format!("--fault-step: must be >= 1 for {} (a CSV row count)", f.name())));
            }
            if cli.fault_every != 0 {
                return Err(bad(format!("--fault-every: {} happens once (give 0)", f.name())));
            }
        }
        if f.needs_two_host() && cli.two_host.is_none() {
            return Err(bad(format!("--fault {}: needs --two-host (there is no bridge or link on one host)", f.name())));
        }
        if f == Scenario::LinkCut && cli.two_host == Some(TwoHost::Loopback) {
            return Err(bad("--fault link-cut: needs --two-host netns or auto (a veth to cut); loopback has none"));
        }
        if matches!(f, Scenario::ControllerStall | Scenario::PlantStall | Scenario::DelayTorque) && cli.fault_ms == Some(0.0) {
            return Err(bad("--fault-ms: must be > 0 for a stall or delay"));
        }
    }
    if !(100..=600_000).contains(&cli.bridge_lease_ms) {
        return Err(bad(format!("--bridge-lease-ms: {} must be in 100..=600000", cli.bridge_lease_ms)));
    }
    if let Some(r) = &cli.iceoryx2_root {
        let r = r.to_string_lossy(); // UTF-8: checked with the other paths above
        if !r.starts_with('/') {
            return Err(bad(format!("--iceoryx2-root: {r:?} must be an absolute path")));
        }
        config.ipc.root_dir = Some(r.to_string());
    }
    // a link there, even a dangling one, counts: the recorder refuses it
    if let Some(file) = cli.record.as_ref().filter(|f| std::fs::symlink_metadata(f).is_ok()) {
        // the recorder never overwrites; refused here rather than by the recorder once started
        return Err(bad(format!("--record: {} exists (a recording is never overwritten)", file.display())));
    }
    if cli.two_host_insecure && cli.two_host.is_none() {
        return Err(bad("--two-host-insecure: needs --two-host (there is no link on one host)"));
    }
    check_derived(cli, &config)?;
    Ok(config)
}

/// The controller's limit on the timeouts rehearse derives for it (`controller run`
/// accepts `--state-timeout-s` and `--solve-budget-ms` up to 1e6 s).
const CONTROLLER_TIMEOUT_MAX_S: f64 = 1e6;

/// What rehearse derives from the time scale and the configuration and forwards must be what
/// the processes accept: refused here, naming what it came from, before anything starts.
fn check_derived(cli: &Cli, config: &Config) -> Result<(), Fail> {
    let realtime = cli.realtime();
    let derived = crate::scenario::Derived::new(config, realtime, cli.time_scale, cli.lockstep_watchdog_s, cli.state_timeout_s);
    if cli.state_timeout_s.is_none() && derived.state_timeout_s > CONTROLLER_TIMEOUT_MAX_S {
        return Err(bad(format!(
            "--time-scale: {} gives the controller a state timeout of {:.0} s (2 x safety.watchdog_periods x simulation.period_s / time scale), above the {CONTROLLER_TIMEOUT_MAX_S:.0} s it accepts; give a larger --time-scale or --state-timeout-s",
            cli.time_scale, derived.state_timeout_s
        )));
    }
    if let (None, Some(ms)) = (cli.solve_budget_ms, crate::default_budget_ms(config, realtime, cli.gain_update(), cli.time_scale)) {
        if ms / 1e3 > CONTROLLER_TIMEOUT_MAX_S {
            return Err(bad(format!(
                "--time-scale: {} gives the controller a solve budget of {:.0} s (from the wall-clock period), above the {CONTROLLER_TIMEOUT_MAX_S:.0} s it accepts; give a larger --time-scale or --solve-budget-ms",
                cli.time_scale,
                ms / 1e3
            )));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use shared::config::{Formulation, ReferenceKind, VertexSet};

    /// The configuration options are the controller's own (`runtime::cli::ConfigArgs`), and
    /// what they choose reaches the configuration both processes get.
    #[test]
    fn configuration_options_resolve_into_the_shared_configuration() {
        let cli = Cli::try_parse_from(["rehearse", "--formulation", "frozen-heading", "--vertices", "paired", "--reference", "line", "--duration", "3"]).unwrap();
        let config = resolve(&cli).unwrap();
        assert_eq!(config.controller.formulation, Formulation::FrozenHeading);
        assert_eq!(config.controller.vertices, VertexSet::Paired);
        assert_eq!(config.reference.kind, ReferenceKind::Line);
        assert_eq!(config.simulation.duration_s, 3.0);
        let refused = resolve(&Cli::try_parse_from(["rehearse", "--duration", "0"]).unwrap()).unwrap_err();
        assert!(refused.to_string().contains("--duration"), "{refused}");
        assert_eq!(refused.code(), 2);
    }
}
