//! `rehearse`: the two-process rehearsal. Starts `plant` and `controller run` with one shared
//! prefix, forwards Ctrl-C / SIGTERM to both, waits, then merges their outputs into one
//! summary, a timing report, histograms and figures, and prints a one-screen report.
//!
//! With `--fault SCENARIO` it rehearses a failure (README, *Faults*): it injects the fault
//! into the right process (or, for the crash scenarios, SIGKILLs the victim when its CSV
//! reaches `--fault-step` and restarts it `--fault-ms` later, writing to `DIR/<role>.2`), and
//! the merged summary gets a `faults` object.
//!
//! With `--two-host netns|loopback|auto` the two halves run as two hosts joined by the Zenoh
//! bridge (module `two_host`): plant + plant-side bridge, controller-side bridge + controller,
//! on two prefixes; the bridges' own latencies join the report, and `--fault link-cut` /
//! `bridge-crash` break what lies between the hosts.
//!
//! Exit codes: 0 both processes completed (after a crash scenario: the survivor and the
//! restarted process; the killed one's SIGKILL is expected); 1 a process failed (or its
//! outputs are missing); 2 bad input (rejected here, or by a process: exit 2); 128 + signal
//! when stopped by SIGINT / SIGTERM.

// eprintln!/eprint! that never panic on a closed or hung-up standard error (runtime docs)
#[macro_use]
extern crate runtime;

mod args;
mod campaign;
mod cli;
mod criteria;
mod figures;
mod merge;
mod outputs;
mod report_md;
mod record;
mod scenario;
mod screen;
mod summary;
mod status;
mod supervise;
mod two_host;

use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, ExitCode, ExitStatus};
use std::time::{Duration, Instant};

use serde_json::{json, Map, Value};
use merge::{get, read_json};
use scenario::{Derived, Scenario, Target, Victim};
use runtime::ipc::IpcConfig;
use runtime::netns::Host;
use supervise::{launch, supervise, Crash, Disrupt, Launch, Proc};
use two_host::{Hosts, Security, CONTROLLER_SIDE, PLANT_SIDE};
use cli::{resolve, Cli, GainUpdate, StartOrder};
use figures::{draw, TIMING};

/// Why a rehearsal stopped early; [`Fail::code`] is the one mapping to exit codes (listed in
/// `--help`).
#[derive(Debug, thiserror::Error)]
enum Fail {
    /// An option, the configuration, a file or --out (exit 2).
    #[error("{0}")]
    BadInput(String),
    /// A missing binary, I/O, a process that could not start (exit 1).
    #[error("{0}")]
    Failed(String),
    /// A process ended before it began its work: its own exit code is passed on.
    #[error("{message}")]
    Passed { code: u8, message: String },
}

impl Fail {
    fn code(&self) -> u8 {
        match self {
            Fail::BadInput(_) => 2,
            Fail::Failed(_) => 1,
            Fail::Passed { code, .. } => *code,
        }
    }
}

/// Exit code of a run whose processes succeeded but whose `--criteria` did not all hold (also
/// passed on when the controller's `--on-outside-design exit` ended it: a check failed).
pub(crate) const EXIT_CRITERIA_FAILED: u8 = 5;

fn bad(msg: impl Into<String>) -> Fail {
    Fail::BadInput(msg.into())
}

fn range(option: &'static str, v: f64, lo_excl: f64, hi_incl: f64) -> Result<(), Fail> {
    runtime::cli::check_range(option, v, lo_excl, hi_incl).map_err(|e| bad(e.to_string()))
}

/// Where the sibling binaries are: next to this executable. When started by `cargo run` of
/// this package (cargo then sets `CARGO_PKG_NAME=rehearse` for it), they are rebuilt first with
/// the same profile, so they are never stale. A rehearse that merely inherits cargo's variables
/// (a test's child, a script under `cargo test`) does not build: its build would have another
/// feature set than the outer one, recompile everything and wait on the outer build's lock.
/// With `bridge`, also the Zenoh bridge (its own build: it needs the `zenoh` feature, which the
/// default build leaves out).
fn locate_binaries(bridge: bool, recorder: bool) -> Result<(PathBuf, PathBuf, Option<PathBuf>), Fail> {
    let exe = std::env::current_exe().map_err(|e| Fail::Failed(format!("cannot locate this executable: {e}")))?;
    let dir = exe.parent().ok_or_else(|| Fail::Failed("executable has no parent directory".into()))?.to_path_buf();
    let run_by_cargo = std::env::var_os("CARGO_PKG_NAME").is_some_and(|n| n == env!("CARGO_PKG_NAME"));
    if let (true, Some(cargo), Some(manifest)) = (run_by_cargo, std::env::var_os("CARGO"), std::env::var_os("CARGO_MANIFEST_DIR")) {
        let profile = dir.file_name().and_then(|n| n.to_str()).unwrap_or("debug").to_string();
        let mut cmd = Command::new(cargo);
        cmd.current_dir(manifest).arg("build").arg("--quiet");
        match profile.as_str() {
            "debug" => {}
            "release" => {
                cmd.arg("--release");
            }
            other => {
                cmd.args(["--profile", other]);
            }
        }
        let mut bridge_cmd = Command::new(cmd.get_program());
        bridge_cmd.current_dir(cmd.get_current_dir().unwrap_or(Path::new("."))).args(cmd.get_args());
        cmd.args(["-p", "controller", "-p", "plant", "--bin", "controller", "--bin", "plant"]);
        if recorder {
            cmd.args(["-p", "recorder", "--bin", "recorder"]);
        }
        bridge_cmd.args(["-p", "bridge", "--features", "zenoh", "--bin", "bridge"]);
        let mut builds = vec![("controller and plant", cmd)];
        if bridge {
            builds.push(("the Zenoh bridge", bridge_cmd));
        }
        for (what, mut cmd) in builds {
            eprintln!("rehearse: building {what} ({profile})");
            // cargo's output only matters when the build fails (warnings would crowd the report)
            let out = cmd.output().map_err(|e| Fail::Failed(format!("running cargo build: {e}")))?;
            if !out.status.success() {
                eprint!("{}", String::from_utf8_lossy(&out.stderr));
                return Err(Fail::Failed(format!("cargo build of {what} failed ({})", out.status)));
            }
        }
    }
    let find = |name: &str| -> Result<PathBuf, Fail> {
        let p = dir.join(name);
        if p.is_file() {
            Ok(p)
        } else {
            Err(Fail::Failed(format!(
                    "the {name} binary is missing at {} (build it with `cargo build --release --bin {name}`, or run `cargo run --release --bin rehearse`)",
                    p.display()
                ),
            ))
        }
    };
    let bridge = match bridge {
        false => None,
        true => {
            let p = dir.join("bridge");
            if !p.is_file() {
                return Err(Fail::Failed(format!("--two-host: the bridge binary is missing at {} (build it with `cargo build --release -p bridge --features zenoh`)", p.display()),
                ));
            }
            Some(p)
        }
    };
    Ok((find("controller")?, find("plant")?, bridge))
}

fn default_prefix() -> String {
    let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos() as u64);
    format!("rh{}x{}", std::process::id(), nanos)
}

pub(crate) fn exit_code_of(s: Option<ExitStatus>) -> Value {
    use std::os::unix::process::ExitStatusExt;
    match s {
        Some(s) => match (s.code(), s.signal()) {
            (Some(c), _) => json!(c),
            (None, Some(sig)) => json!(128 + sig),
            _ => Value::Null,
        },
        None => Value::Null,
    }
}

fn main() -> ExitCode {
    runtime::signals::install();
    let cli: Cli = runtime::cli::parse_command_line();
    if let Some(file) = &cli.campaign {
        return campaign::command(file, cli.campaign_jobs, cli.out.as_deref().unwrap_or(Path::new(campaign::DEFAULT_OUT)));
    }
    match rehearse(&cli) {
        Ok(code) => ExitCode::from(code),
        Err(fail) => {
            eprintln!("rehearse: {fail}");
            ExitCode::from(fail.code())
        }
    }
}

/// Keeps a started process; when one could not be started, stops those already running.
fn push_or_stop(procs: &mut Vec<Proc>, started: Result<Proc, Fail>) -> Result<(), Fail> {
    match started {
        Ok(p) => {
            procs.push(p);
            Ok(())
        }
        Err(e) => {
            for p in procs.iter() {
                supervise::signal(p, libc::SIGTERM);
            }
            for p in procs.iter_mut() {
                let _ = p.child.wait();
            }
            Err(e)
        }
    }
}

/// One rehearsal from the command line to its exit code: set up, start and supervise, merge
/// and report.
fn rehearse(cli: &Cli) -> Result<u8, Fail> {
    let set_up = SetUp::new(cli)?;
    set_up.print_banner();
    let ran = start_and_supervise(&set_up)?;
    merge_and_report(&set_up, ran)
}

/// Everything decided before a process starts: the validated options, the resolved
/// configuration (written to `DIR/config.toml`), the claimed output folder, the binaries,
/// prefixes, host wrappers, directories and both processes' command lines.
struct SetUp<'a> {
    cli: &'a Cli,
    config: shared::config::Config,
    config_path: PathBuf,
    config_toml: String,
    criteria: Vec<criteria::Criterion>,
    provenance: provenance::Provenance,
    controller_bin: PathBuf,
    plant_bin: PathBuf,
    bridge_bin: Option<PathBuf>,
    recorder_bin: PathBuf,
    prefix: String,
    plant_prefix: String,
    ctl_prefix: String,
    // (fields drop in this order: the hosts' network namespaces first, the --out claim last)
    hosts: Option<Hosts>,
    security: Option<Security>,
    out_claim: runtime::files::OutDir,
    ipcs: Vec<IpcConfig>,
    wrap_a: Vec<String>,
    wrap_b: Vec<String>,
    realtime: bool,
    derived: Derived,
    fault_ms: f64,
    gain_update: GainUpdate,
    plant_dir: PathBuf,
    ctl_dir: PathBuf,
    plant_args: Vec<String>,
    ctl_args: Vec<String>,
    steps: usize,
}

/// What the start and the supervision leave for the merge.
struct Ran {
    procs: Vec<Proc>,
    signalled: Option<i32>,
    crash_report: Option<supervise::CrashReport>,
    recording: Option<Value>,
    wall_s: f64,
}

/// `args` with `--out dir` appended.
fn with_out(args: &[String], dir: &Path) -> Vec<String> {
    let mut a = args.to_vec();
    a.extend(["--out".into(), dir.display().to_string()]);
    a
}

impl<'a> SetUp<'a> {
    /// Validates, claims --out (before anything in it is removed or written), prepares the
    /// two-host certificates and wrappers, writes the resolved configuration and derives the
    /// command lines.
    fn new(cli: &'a Cli) -> Result<SetUp<'a>, Fail> {
        let config = resolve(cli)?;
        let criteria = cli.criteria.as_deref().map(criteria::parse).transpose().map_err(|e| bad(e.to_string()))?.unwrap_or_default();
        let argv = provenance::argv();
        let provenance = provenance::Provenance::collect(&format!("rehearse {}", env!("CARGO_PKG_VERSION")), &argv, std::time::SystemTime::now());
        let rt_check = runtime::rt::RtArgs { cpu: cli.plant_cpu, fifo_priority: cli.fifo_priority.map(|p| p.saturating_add(1).min(99)), mlockall: false, strict_rt: false };
        // the processes' own option is --cpu; here the user wrote --plant-cpu / --controller-cpu
        rt_check.validate().map_err(|e| bad(format!("plant {}", e.to_string().replacen("--cpu", "--plant-cpu", 1))))?;
        runtime::rt::RtArgs { cpu: cli.controller_cpu, fifo_priority: cli.fifo_priority, mlockall: false, strict_rt: false }
            .validate()
            .map_err(|e| bad(format!("controller {}", e.to_string().replacen("--cpu", "--controller-cpu", 1))))?;
        let (controller_bin, plant_bin, bridge_bin) = locate_binaries(cli.two_host.is_some(), cli.record.is_some())?;
        let recorder_bin = controller_bin.with_file_name("recorder");
        if cli.record.is_some() && !recorder_bin.is_file() {
            return Err(Fail::Failed(format!("--record: the recorder binary is missing at {} (build it with `cargo build --release -p recorder`)", recorder_bin.display())));
        }
        let prefix = cli.prefix.clone().unwrap_or_else(default_prefix);
        // two hosts: each half on its own prefix, so nothing crosses by shared memory
        let (plant_prefix, ctl_prefix) = match cli.two_host {
            Some(_) => (format!("{prefix}a"), format!("{prefix}b")),
            None => (prefix.clone(), prefix.clone()),
        };
        let ipc_of = |p: &str| IpcConfig::new(p).and_then(|c| c.with_root_from(None, &config)).map_err(|e| bad(format!("--prefix: {e}")));
        let mut ipcs = vec![ipc_of(&plant_prefix)?];
        // the root the processes will refuse (a foreign owner, writable by others, an entry
        // that is no directory): refused here, before anything is started or written
        runtime::iox_domain::prepare_root(&ipcs[0].root).map_err(|e| bad(e.to_string()))?;
        if ctl_prefix != plant_prefix {
            ipcs.push(ipc_of(&ctl_prefix)?);
        }
        // a prefix a live plant or controller uses is refused before anything starts: its own
        // plant (controller) would be refused there, but the other role would join the
        // foreign loop (a rig's plant driven, or a live controller used up)
        for ipc in &ipcs {
            let live = runtime::ipc::live_roles(ipc).map_err(|e| bad(format!("--prefix: {e}")))?;
            if let Some(role) = [(live.plant, "plant"), (live.controller, "controller")].into_iter().find_map(|(held, role)| held.then_some(role)) {
                return Err(bad(format!("--prefix: {}", runtime::ipc::IpcError::RoleTaken { role, prefix: ipc.prefix.clone() })));
            }
        }
        // Claimed before anything in it is removed or written: a second rehearsal on the same
        // --out is refused instead of deleting the live one's records.
        let out_claim = outputs::claim(cli)?;
        let out = out_claim.path();
        // two hosts: the bridges' certificates, made for this run
        let tls_dir = out.join("tls");
        let security = match (&cli.two_host, &bridge_bin) {
            (Some(_), Some(bin)) => Some(Security::prepare(bin, &tls_dir, &format!("rh{}", std::process::id()), cli.two_host_insecure)?),
            _ => None,
        };
        let hosts = match (cli.two_host, &security) {
            (Some(kind), Some(sec)) => Some(Hosts::new(kind, sec)?),
            _ => None,
        };
        if cli.fault == Some(Scenario::LinkCut) && hosts.as_ref().is_some_and(|h| h.veth.is_none()) {
            let why = hosts.as_ref().and_then(|h| h.fallback.clone()).unwrap_or_default();
            return Err(bad(format!("--fault link-cut: needs network namespaces (a veth to cut), and here {why}")));
        }
        let wrapper = |host: Host| hosts.as_ref().map_or_else(Vec::new, |h| h.wrapper(host));
        let (wrap_a, wrap_b) = (wrapper(Host::A), wrapper(Host::B));
        let realtime = cli.realtime();
        let derived = Derived::new(&config, realtime, cli.time_scale, cli.lockstep_watchdog_s, cli.state_timeout_s);
        let fault_ms = cli.fault_ms.unwrap_or_else(|| cli.fault.map_or(0.0, |f| f.default_ms(derived.wall_period_ms)));
        let gain_update = cli.gain_update();
        let budget_ms = cli.solve_budget_ms.or_else(|| default_budget_ms(&config, realtime, gain_update, cli.time_scale));

        let (plant_dir, ctl_dir) = (out.join("plant"), out.join("controller"));
        for d in [&plant_dir, &ctl_dir] {
            fs::create_dir_all(d).map_err(|e| Fail::Failed(format!("--out {}: {e}", d.display())))?;
        }
        // Both processes read the one resolved configuration (file + overrides), kept with the run.
        let config_path = out.join("config.toml");
        let config_toml = config.to_toml();
        runtime::files::replace_file(&config_path, &config_toml).map_err(|e| Fail::Failed(e.to_string()))?;
        let resolved = args::Resolved { config_path: &config_path, plant_prefix: &plant_prefix, ctl_prefix: &ctl_prefix, realtime, gain_update, budget_ms, fault_ms, derived: &derived };
        let (plant_args, ctl_args) = args::process_args(cli, &resolved);
        let steps = config.simulation.steps();
        Ok(SetUp {
            cli,
            config,
            config_path,
            config_toml,
            criteria,
            provenance,
            controller_bin,
            plant_bin,
            bridge_bin,
            recorder_bin,
            prefix,
            plant_prefix,
            ctl_prefix,
            ipcs,
            out_claim,
            security,
            hosts,
            wrap_a,
            wrap_b,
            realtime,
            derived,
            fault_ms,
            gain_update,
            plant_dir,
            ctl_dir,
            plant_args,
            ctl_args,
            steps,
        })
    }

    fn out(&self) -> &Path {
        self.out_claim.path()
    }

    fn print_banner(&self) {
        print_banner(&Banner {
            cli: self.cli,
            config: &self.config,
            realtime: self.realtime,
            prefix: &self.prefix,
            plant_prefix: &self.plant_prefix,
            ctl_prefix: &self.ctl_prefix,
            hosts: self.hosts.as_ref(),
            fault_ms: self.fault_ms,
            derived: &self.derived,
        });
        let _ = std::io::stdout().flush();
    }
}

/// Starts the recorder (first, so the recording holds every sample), the bridges, the two
/// processes in the asked order, and supervises them until they end, running the crash
/// scenario's kill and restart (the restarted process writes to `DIR/<role>.2`).
fn start_and_supervise(s: &SetUp<'_>) -> Result<Ran, Fail> {
    let (cli, out) = (s.cli, s.out());
    let (plant_dir, ctl_dir) = (&s.plant_dir, &s.ctl_dir);
    let (plant_dir2, ctl_dir2) = (out.join("plant.2"), out.join("controller.2"));
    let (bridge_a_dir, bridge_b_dir, bridge_a_dir2) = (out.join(PLANT_SIDE), out.join(CONTROLLER_SIDE), out.join(format!("{PLANT_SIDE}.2")));
    // the plant's side in two hosts
    let recorder = match &cli.record {
        Some(file) => Some(record::Recorder::start(&record::RecordSpec {
            program: &s.recorder_bin,
            file,
            out: &out.join("recorder"),
            prefix: &s.plant_prefix,
            config: &s.config_path,
            meta: vec![
                format!("rehearse_command_line={}", provenance::argv().join(" ")),
                format!("plant_command_line={} {}", s.plant_bin.display(), with_out(&s.plant_args, plant_dir).join(" ")),
                format!("controller_command_line={} {}", s.controller_bin.display(), with_out(&s.ctl_args, ctl_dir).join(" ")),
            ],
        })?),
        None => None,
    };
    let started = Instant::now();
    let start = |role: &'static str, instance: u32, wrapper: &[String], program: &Path, args: &[String], out: &Path| {
        launch(&Launch { role, instance, wrapper, program, args, out, service: false })
    };
    let spawn_plant = || start("plant", 1, &s.wrap_a, &s.plant_bin, &with_out(&s.plant_args, plant_dir), plant_dir);
    let spawn_ctl = || start("controller", 1, &s.wrap_b, &s.controller_bin, &with_out(&s.ctl_args, ctl_dir), ctl_dir);
    // the bridges first (in either order they find each other; first is just quicker)
    let loop_name = format!("rh{}", std::process::id());
    let spawn_bridge = |role: &'static str, instance: u32, out: &Path| -> Result<Proc, Fail> {
        let (Some(h), Some(bin), Some(sec)) = (&s.hosts, &s.bridge_bin, &s.security) else { unreachable!("bridges only with --two-host") };
        let (wrapper, pfx) = if role == PLANT_SIDE { (&s.wrap_a, &s.plant_prefix) } else { (&s.wrap_b, &s.ctl_prefix) };
        let args = two_host::bridge_args(role, pfx, s.config.ipc.root_dir.as_deref(), &loop_name, &h.endpoint, cli.bridge_lease_ms, out, sec);
        launch(&Launch { role, instance, wrapper, program: bin, args: &args, out, service: true })
    };
    let delay = Duration::from_millis(cli.start_delay_ms);
    type Spawn<'a> = &'a dyn Fn() -> Result<Proc, Fail>;
    let (first, second): (Spawn, Spawn) = match cli.start {
        StartOrder::PlantFirst => (&spawn_plant, &spawn_ctl),
        StartOrder::ControllerFirst => (&spawn_ctl, &spawn_plant),
    };
    let mut procs: Vec<Proc> = Vec::new();
    if s.hosts.is_some() {
        push_or_stop(&mut procs, spawn_bridge(PLANT_SIDE, 1, &bridge_a_dir))?;
        push_or_stop(&mut procs, spawn_bridge(CONTROLLER_SIDE, 1, &bridge_b_dir))?;
    }
    push_or_stop(&mut procs, first())?;
    std::thread::sleep(delay);
    if !runtime::signals::stop_requested() {
        push_or_stop(&mut procs, second())?;
    }
    // crash scenarios: the restarted process writes to DIR/<role>.2; a restarted plant
    // resumes from the killed one's last logged period
    let mut plant_args2 = with_out(&s.plant_args, &plant_dir2);
    plant_args2.extend(["--resume-from".into(), plant_dir.join("plant.csv").display().to_string()]);
    let respawn_plant = || start("plant", 2, &s.wrap_a, &s.plant_bin, &plant_args2, &plant_dir2);
    let respawn_ctl = || start("controller", 2, &s.wrap_b, &s.controller_bin, &with_out(&s.ctl_args, &ctl_dir2), &ctl_dir2);
    let respawn_bridge = || spawn_bridge(PLANT_SIDE, 2, &bridge_a_dir2);
    let set_link = |up: bool| match s.hosts.as_ref().and_then(|h| h.veth.as_ref()) {
        Some(v) => v.set_link(up),
        None => Err("no veth to cut".into()),
    };
    let restart_after = Duration::from_secs_f64(s.fault_ms / 1e3);
    let crash = match cli.fault.map(|f| f.target()) {
        Some(Target::Kill(v)) => Some(Crash {
            disrupt: Disrupt::Kill {
                victim: v.name(),
                respawn: match v {
                    Victim::Plant => &respawn_plant,
                    Victim::Controller => &respawn_ctl,
                    Victim::Bridge => &respawn_bridge,
                },
            },
            // a bridge has no CSV: it is killed at a plant step
            watch: match v {
                Victim::Controller => "controller",
                Victim::Plant | Victim::Bridge => "plant",
            },
            csv: match v {
                Victim::Plant | Victim::Bridge => plant_dir.join("plant.csv"),
                Victim::Controller => ctl_dir.join("trajectory.csv"),
            },
            at_rows: cli.fault_step,
            restart_after,
        }),
        Some(Target::Link) => Some(Crash { disrupt: Disrupt::Toggle { what: "link", set: &set_link }, watch: "plant", csv: plant_dir.join("plant.csv"), at_rows: cli.fault_step, restart_after }),
        _ => None,
    };
    // generous: after the plant's final sample the controller only writes its outputs
    let mut live = status::Live::new(vec![plant_dir.join("plant.csv"), plant_dir2.join("plant.csv")], s.steps as u64, cli.quiet);
    let (signalled, crash_report) = supervise(&mut procs, Duration::from_secs(30), crash, &mut live);
    let recording = recorder.map(record::Recorder::finish);
    // a stop while the recorder was ending interrupted the rehearsal too
    let signalled = signalled.or_else(|| runtime::signals::stop_requested().then(runtime::signals::stop_signal));
    Ok(Ran { procs, signalled, crash_report, recording, wall_s: started.elapsed().as_secs_f64() })
}

/// Merges the processes' records into `DIR/summary.json`, `timing.json`, `trajectory.csv` and
/// the figures, prints the report (and writes it to `report.md`), removes the one-off prefix's
/// leftovers and decides the exit code. Still one piece because every output takes the
/// summaries and problems gathered on the way; the pure parts are `summary`, `screen`,
/// `merged_timing` and `exit_code`.
fn merge_and_report(s: &SetUp<'_>, ran: Ran) -> Result<u8, Fail> {
    let (cli, out, realtime, config) = (s.cli, s.out(), s.realtime, &s.config);
    let Ran { procs, signalled, crash_report, recording, wall_s } = ran;
    let of_role = |role: &str| procs.iter().filter(|p| p.role == role).collect::<Vec<&Proc>>();
    let (plants, ctls) = (of_role("plant"), of_role("controller"));
    let final_plant_dir = plants.last().map_or(s.plant_dir.clone(), |p| p.out.clone());
    let final_ctl_dir = ctls.last().map_or(s.ctl_dir.clone(), |p| p.out.clone());
    // ---- merge ----
    let summary_of = |p: &Proc| -> Value {
        let mut v = read_json(&p.out.join("summary.json")).unwrap_or(Value::Null);
        if p.killed_by_us {
            match p.role {
                "plant" => merge::patch_killed_plant(&mut v, &p.out.join("plant.csv")),
                _ => merge::patch_killed_controller(&mut v, &p.out.join("trajectory.csv")),
            }
        }
        v
    };
    let plant_sums: Vec<Value> = plants.iter().map(|p| summary_of(p)).collect();
    let ctl_sums: Vec<Value> = ctls.iter().map(|p| summary_of(p)).collect();
    let (ctl_sum, plant_sum) = (ctl_sums.last().cloned().unwrap_or(Value::Null), plant_sums.last().cloned().unwrap_or(Value::Null));
    let mut problems: Vec<String> = Vec::new();
    if ctl_sum.is_null() {
        problems.push(format!("{} is missing or not JSON", final_ctl_dir.join("summary.json").display()));
    }
    if plant_sum.is_null() {
        problems.push(format!("{} is missing or not JSON", final_plant_dir.join("summary.json").display()));
    }
    let traj_sources: Vec<PathBuf> = ctls.iter().map(|p| p.out.join("trajectory.csv")).collect();
    let traj_refs: Vec<&Path> = traj_sources.iter().map(PathBuf::as_path).collect();
    let traj_text = match merge::concat_csv(&traj_refs, &out.join("trajectory.csv")) {
        Ok(t) => Some(t),
        Err(e) => {
            problems.push(e.to_string());
            None
        }
    };

    let bridge_runs = |role: &str| procs.iter().filter(|p| p.role == role).map(|p| two_host::BridgeRun { dir: &p.out, killed: p.killed_by_us }).collect::<Vec<_>>();
    let bridge_merge = s.hosts.as_ref().map(|h| two_host::merge(h, cli.bridge_lease_ms, &bridge_runs(PLANT_SIDE), &bridge_runs(CONTROLLER_SIDE), &mut problems));
    let injection = merge::Injection {
        scenario: cli.fault.map(|f| f.name()),
        into: cli.fault.map(|f| match f.target() {
            Target::Plant(_) => "plant",
            Target::Controller(_) => "controller",
            Target::Kill(_) | Target::Link => "launcher",
        }),
        step: cli.fault_step,
        every: cli.fault_every,
        ms: s.fault_ms,
        crash: crash_report.as_ref(),
        plant_detect_bound_ms: s.derived.plant_detect_bound_ms(realtime),
        controller_detect_bound_ms: s.derived.controller_detect_bound_ms(),
    };
    let (mut summary, faults) = summary::merged(&summary::Runs {
        cli,
        realtime,
        gain_update: s.gain_update,
        prefix: &s.prefix,
        procs: &procs,
        plants: &plants,
        ctls: &ctls,
        plant_sums: &plant_sums,
        ctl_sums: &ctl_sums,
        traj_text: traj_text.as_deref(),
        two_host: bridge_merge.as_ref().map(|(two, _)| two),
        injection: &injection,
        recording: recording.as_ref(),
        wall_s,
        bridges: s.hosts.is_some(),
    });

    let mut timing = merged_timing(&Sources { realtime, plant_sum: &plant_sum, ctl_sum: &ctl_sum, plant_dir: &final_plant_dir, ctl_dir: &final_ctl_dir, out }, &mut problems);
    if let Some((_, bridge_timing)) = &bridge_merge {
        timing.insert("bridge".into(), bridge_timing.clone());
    }
    summary.insert("timing".into(), Value::Object(timing.clone()));
    let write = |name: &str, v: &Map<String, Value>| -> Result<(), Fail> {
        let text = serde_json::to_string_pretty(v).map_err(|e| Fail::Failed(e.to_string()))? + "\n";
        runtime::files::replace_file(&out.join(name), &text).map_err(|e| Fail::Failed(e.to_string()))
    };
    summary.insert("provenance".into(), json!(s.provenance));
    summary.insert("schema_version".into(), json!(shared::records::SCHEMA_VERSION));
    timing.insert("schema_version".into(), json!(shared::records::SCHEMA_VERSION));
    // judged on every figure the files will hold (provenance and schema_version included)
    let verdicts = criteria::judge(&s.criteria, &Value::Object(summary.clone()), &Value::Object(timing.clone()));
    summary.insert(
        "criteria".into(),
        verdicts.iter().map(|v| json!({"criterion": v.criterion.to_string(), "value": v.value, "pass": v.pass})).collect(),
    );
    write("summary.json", &summary)?;
    write("timing.json", &timing)?;
    let plot_errors = if cli.no_plots { Vec::new() } else { draw(out, &final_plant_dir, &final_ctl_dir, realtime, config) };

    // ---- report: on stdout, and the same lines in report.md ----
    let screen = screen::report(&screen::Inputs {
        cli,
        config,
        summary: &summary,
        timing: &timing,
        faults: &faults,
        plant_sum: &plant_sum,
        ctl_sum: &ctl_sum,
        plants: &plants,
        ctls: &ctls,
        wall_s,
        steps: s.steps,
        crash_report: crash_report.as_ref(),
        hosts: s.hosts.as_ref(),
        out,
        recording: recording.as_ref(),
        config_path: &s.config_path,
        verdicts: &verdicts,
    });
    say(format_args!("\n{screen}"));
    for e in &plot_errors {
        eprintln!("rehearse: figure: {e}");
    }
    let ok = |s: Option<ExitStatus>| s.is_some_and(|s| s.success());
    // every process must have succeeded, except the one the launcher killed on purpose
    let all_ok = procs.iter().all(|p| p.killed_by_us || ok(p.status));
    // the loop ran undisturbed, but the recording asked for did not end well
    if let Some(r) = recording.as_ref().filter(|r| r["exit"] != json!(0) && r["stopped_by_sigterm"] != json!(true)) {
        problems.push(format!("--record {}: the recorder exited with {} (see {}/recorder/stderr.log)", r["file"].as_str().unwrap_or(""), r["exit"], out.display()));
    }
    if all_ok {
        // (after a failed process, its missing outputs are a consequence, not news)
        for p in &problems {
            eprintln!("rehearse: {p}");
        }
    }

    // leftovers of a one-off prefix (all processes have ended)
    for ipc in &s.ipcs {
        if let Err(e) = ipc.remove_leftovers() {
            eprintln!("rehearse: cleaning iceoryx2 leftovers of {}: {e}", ipc.prefix);
        }
    }

    let ran_clean = all_ok && problems.is_empty();
    // a signal during the merge: every output is written, and the exit code still says the
    // run was asked to stop (128 + n, as documented)
    let signalled = signalled.or_else(|| runtime::signals::stop_requested().then(runtime::signals::stop_signal));
    let failed: Vec<String> = verdicts.iter().filter(|v| !v.pass).map(|v| v.criterion.to_string()).collect();
    if signalled.is_none() && !ran_clean {
        eprintln!("rehearse: FAILED (plant {}, controller {})", screen::exit_codes(&plants), screen::exit_codes(&ctls));
    } else if signalled.is_none() && !failed.is_empty() {
        eprintln!("rehearse: CRITERIA FAILED: {}", failed.join(", "));
    }
    let codes: Vec<Option<i32>> = procs.iter().map(|p| p.status.and_then(|s| s.code())).collect();
    let mut code = exit_code(signalled, ran_clean, &codes, !failed.is_empty());
    let report = report_md::ReportMd { dir: out, exit_code: code, screen: &screen, verdicts: &verdicts, config_toml: &s.config_toml, provenance: &s.provenance, figures: !cli.no_plots };
    if let Err(e) = report_md::write(&report) {
        eprintln!("rehearse: {}: {e}", out.join("report.md").display());
        if matches!(code, 0 | EXIT_CRITERIA_FAILED) {
            code = 1;
        }
    }
    Ok(code)
}

/// The solve budget when `--solve-budget-ms` is not given. Realtime: a synchronous law must
/// answer within the wall-clock period, so its budget is the configured fraction of
/// T / time scale, solving ahead 0.7 T more (`ControllerConfig::budget_fraction`);
/// the asynchronous law's solve is off the critical path, so its budget (10 T
/// of wall clock, at least 1 s) only bounds how stale a gain can get, and a loaded machine
/// still produces gains (their age is reported). Lockstep: no budget.
fn default_budget_ms(config: &shared::config::Config, realtime: bool, gain_update: GainUpdate, time_scale: f64) -> Option<f64> {
    let period_ms = config.simulation.period_s / time_scale * 1e3;
    match (realtime, gain_update) {
        (false, _) => None,
        (true, GainUpdate::Sync | GainUpdate::Ahead) => Some(config.controller.budget_fraction(gain_update) * period_ms),
        (true, GainUpdate::Async) => Some((10.0 * period_ms).max(1000.0)),
    }
}

/// What the opening lines of a rehearsal say.
struct Banner<'a> {
    cli: &'a Cli,
    config: &'a shared::config::Config,
    realtime: bool,
    prefix: &'a str,
    plant_prefix: &'a str,
    ctl_prefix: &'a str,
    hosts: Option<&'a Hosts>,
    fault_ms: f64,
    derived: &'a Derived,
}

/// The opening lines: mode, law, scenario and prefix; the two hosts; the injected fault.
fn print_banner(b: &Banner<'_>) {
    let (cli, config, realtime) = (b.cli, b.config, b.realtime);
    let law = match cli.online_law() {
        Some((solver, gain_update)) => format!("{} / {}", solver.name(), gain_update.name()),
        None => "offline-table".to_string(),
    };
    say(format_args!(
        "rehearse: {} mode{}, {} / {} / {law}, mass x{} inertia x{}, {} steps of {} s, prefix {}\n",
        if realtime { "realtime" } else { "lockstep" },
        if realtime { format!(" at time scale {}", cli.time_scale) } else { String::new() },
        config.controller.formulation.name(),
        config.controller.vertices.name(),
        cli.mass_scale,
        cli.inertia_scale,
        config.simulation.steps(),
        config.simulation.period_s,
        b.prefix,
    ));
    if let Some(h) = b.hosts {
        say(format_args!("rehearse: two hosts: {}; prefixes {} (A: plant) and {} (B: controller)\n", h.describe(), b.plant_prefix, b.ctl_prefix));
    }
    if let Some(f) = cli.fault {
        say(format_args!(
            "rehearse: fault {} at step {}{}{}; plant detection bound {:.0} ms, controller {:.0} ms (plus slack, README *Faults*)\n",
            f.name(),
            cli.fault_step,
            if cli.fault_every > 0 { format!(" every {}", cli.fault_every) } else { String::new() },
            if b.fault_ms > 0.0 { format!(", {} ms", b.fault_ms) } else { String::new() },
            b.derived.plant_detect_bound_ms(realtime),
            b.derived.controller_detect_bound_ms()
        ));
    }
}

/// Writes to stdout, ignoring a reader that went away (`rehearse | head`): the run and its
/// files, report.md among them, do not depend on who reads the screen (println! panics there).
fn say(text: std::fmt::Arguments<'_>) {
    use std::io::Write as _;
    let mut out = std::io::stdout().lock();
    let _ = out.write_fmt(text).and_then(|()| out.flush());
}

/// Where the merged timing comes from: the last plant's and controller's summaries and
/// folders, and the run's folder the histograms are copied into.
struct Sources<'a> {
    realtime: bool,
    plant_sum: &'a Value,
    ctl_sum: &'a Value,
    plant_dir: &'a Path,
    ctl_dir: &'a Path,
    out: &'a Path,
}

/// timing.json's figures (without the bridges'), with each one's histograms copied next to
/// it; a histogram that cannot be copied is a problem of the run.
fn merged_timing(src: &Sources<'_>, problems: &mut Vec<String>) -> Map<String, Value> {
    let mut timing = Map::new();
    for (name, from) in TIMING {
        if !src.realtime && matches!(name, "wakeup_jitter_us" | "period_us") {
            continue;
        }
        let (sum, dir) = if from == "plant" { (src.plant_sum, src.plant_dir) } else { (src.ctl_sum, src.ctl_dir) };
        timing.insert(name.into(), get(sum, name));
        for file in [format!("{name}.hist.txt"), format!("{name}.hgrm")] {
            // replaced whole, never written through a link at the name (fs::copy would)
            let (from, to) = (dir.join(&file), src.out.join(&file));
            let copied = runtime::files::read_bounded("--out", &from, runtime::files::MAX_TABLE_BYTES)
                .map_err(|e| e.to_string())
                .and_then(|text| runtime::files::write_atomic(&to, &text).map_err(|e| format!("{}: {e}", to.display())));
            if let Err(e) = copied {
                problems.push(e);
            }
        }
    }
    if src.realtime {
        timing.insert("wall_period_us".into(), get(src.plant_sum, "wall_period_us"));
        timing.insert("deadline_margin_us".into(), get(src.plant_sum, "deadline_margin_us"));
    }
    timing
}

/// The launcher's exit code: 128 + n after signal n; when a process failed or an output is
/// missing, 2 if a process refused its input (exit 2), 5 if the controller's outside-design
/// check stopped it (exit 5, "a check failed"), else 1; 5 when a criterion failed; else 0.
/// `codes`: each process's exit code (`None`: killed by a signal or still unknown).
fn exit_code(signalled: Option<i32>, ran_clean: bool, codes: &[Option<i32>], criteria_failed: bool) -> u8 {
    let exited = |code: i32| codes.contains(&Some(code));
    if let Some(sig) = signalled {
        (128 + sig).clamp(0, 255) as u8
    } else if !ran_clean {
        if exited(2) {
            2
        } else if exited(i32::from(EXIT_CRITERIA_FAILED)) {
            EXIT_CRITERIA_FAILED
        } else {
            1
        }
    } else if criteria_failed {
        EXIT_CRITERIA_FAILED
    } else {
        0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exit_code_puts_a_signal_first_then_refused_input_then_a_failed_check() {
        assert_eq!(exit_code(Some(15), false, &[Some(2)], true), 143);
        assert_eq!(exit_code(None, false, &[Some(0), Some(2)], true), 2);
        assert_eq!(exit_code(None, false, &[Some(0), Some(5)], false), EXIT_CRITERIA_FAILED);
        assert_eq!(exit_code(None, false, &[None, Some(1)], false), 1);
        assert_eq!(exit_code(None, true, &[None, Some(0)], true), EXIT_CRITERIA_FAILED);
        assert_eq!(exit_code(None, true, &[Some(0), Some(0)], false), 0);
    }

    #[test]
    fn the_default_budget_is_a_fraction_of_the_wall_period_when_synchronous() {
        let config = shared::config::Config::default();
        let period_ms = config.simulation.period_s * 1e3;
        assert_eq!(default_budget_ms(&config, false, GainUpdate::Sync, 1.0), None);
        let sync = default_budget_ms(&config, true, GainUpdate::Sync, 100.0).unwrap();
        assert!((sync - config.controller.solve_budget_fraction * period_ms / 100.0).abs() < 1e-12, "{sync}");
        let ahead = default_budget_ms(&config, true, GainUpdate::Ahead, 100.0).unwrap();
        assert!((ahead - 1.6 * period_ms / 100.0).abs() < 1e-12, "{ahead}");
        assert_eq!(default_budget_ms(&config, false, GainUpdate::Ahead, 1.0), None);
        assert_eq!(default_budget_ms(&config, true, GainUpdate::Async, 100.0), Some(1000.0));
        assert_eq!(default_budget_ms(&config, true, GainUpdate::Async, 0.1), Some(10.0 * period_ms / 0.1));
    }
}
