//! The command lines `rehearse` gives the plant and `controller run`: a pure function of the
//! options and what was resolved from them, so the recorder's metadata, the first start and
//! every restart use the same lists.

use std::path::Path;

use crate::cli::{Cli, GainUpdate, Wait};
use crate::scenario::{Derived, Target};

/// What the rehearsal resolved before building the command lines.
pub(crate) struct Resolved<'a> {
    /// The run's resolved configuration, which both processes read.
    pub config_path: &'a Path,
    pub plant_prefix: &'a str,
    pub ctl_prefix: &'a str,
    pub realtime: bool,
    pub gain_update: GainUpdate,
    /// The controller's solve budget, when there is one.
    pub budget_ms: Option<f64>,
    /// `--fault-ms`, or the scenario's default.
    pub fault_ms: f64,
    pub derived: &'a Derived,
}

/// (the plant's arguments, the controller's), without `--out`.
pub(crate) fn process_args(cli: &Cli, r: &Resolved<'_>) -> (Vec<String>, Vec<String>) {
    let (plant_faults, ctl_faults) = fault_flags(cli, r.fault_ms);
    let s = |v: f64| format!("{v}");
    let mut common: Vec<String> = vec!["--config".into(), r.config_path.display().to_string()];
    common.extend(["--wait".into(), match cli.wait { Wait::Block => "block", Wait::Spin => "spin" }.into()]);
    common.extend(["--spin-us".into(), cli.spin_us.to_string()]);
    if cli.mlockall {
        common.push("--mlockall".into());
    }
    if cli.strict_rt {
        common.push("--strict-rt".into());
    }
    let mut plant_args = common.clone();
    plant_args.extend(["--prefix".into(), r.plant_prefix.to_string()]);
    plant_args.extend([
        "--mode".into(),
        if r.realtime { "realtime" } else { "lockstep" }.into(),
        "--time-scale".into(),
        s(cli.time_scale),
        "--mass-scale".into(),
        s(cli.mass_scale),
        "--inertia-scale".into(),
        s(cli.inertia_scale),
        "--hold".into(),
        cli.hold.name().into(),
        "--controller-timeout-s".into(),
        s(cli.peer_timeout_s),
        "--lockstep-watchdog-s".into(),
        s(r.derived.lockstep_watchdog_s),
    ]);
    plant_args.extend(plant_faults);
    if let Some(cpu) = cli.plant_cpu {
        plant_args.extend(["--cpu".into(), cpu.to_string()]);
    }
    if let Some(p) = cli.fifo_priority {
        plant_args.extend(["--fifo-priority".into(), p.saturating_add(1).min(99).to_string()]);
    }
    let mut ctl_args: Vec<String> = vec!["run".into(), "--prefix".into(), r.ctl_prefix.to_string()];
    ctl_args.extend(common);
    ctl_args.extend([
        "--gain-update".into(),
        r.gain_update.name().into(),
        "--plant-timeout-s".into(),
        s(cli.peer_timeout_s),
        "--state-timeout-s".into(),
        s(r.derived.state_timeout_s),
        // where the plant's answer windows fall
        "--time-scale".into(),
        s(cli.time_scale),
    ]);
    ctl_args.extend(ctl_faults);
    if let Some(b) = r.budget_ms {
        ctl_args.extend(["--solve-budget-ms".into(), s(b)]);
    }
    if let Some(l) = &cli.law {
        ctl_args.extend(["--law".into(), l.name().into()]);
    }
    if let Some(sv) = &cli.solver {
        ctl_args.extend(["--solver".into(), sv.name().into()]);
    }
    if let Some(cpu) = cli.controller_cpu {
        ctl_args.extend(["--cpu".into(), cpu.to_string()]);
    }
    if let Some(p) = cli.fifo_priority {
        ctl_args.extend(["--fifo-priority".into(), p.to_string()]);
    }
    (plant_args, ctl_args)
}

/// Which `--fault` flags each process gets.
fn fault_flags(cli: &Cli, ms: f64) -> (Vec<String>, Vec<String>) {
    let flags = |kind: &str| -> Vec<String> {
        vec![
            "--fault".into(),
            kind.into(),
            "--fault-step".into(),
            cli.fault_step.to_string(),
            "--fault-every".into(),
            cli.fault_every.to_string(),
            "--fault-ms".into(),
            format!("{ms}"),
        ]
    };
    match cli.fault.map(|f| f.target()) {
        Some(Target::Plant(kind)) => (flags(kind), Vec::new()),
        Some(Target::Controller(kind)) => (Vec::new(), flags(kind)),
        _ => (Vec::new(), Vec::new()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    fn args_of(argv: &[&str]) -> (Vec<String>, Vec<String>) {
        let cli = Cli::parse_from([&["rehearse"], argv].concat());
        let config = shared::config::Config::default();
        let derived = Derived::new(&config, cli.realtime(), cli.time_scale, None, None);
        let r = Resolved {
            config_path: Path::new("/run/config.toml"),
            plant_prefix: "pa",
            ctl_prefix: "pb",
            realtime: cli.realtime(),
            gain_update: GainUpdate::Async,
            budget_ms: Some(12.5),
            fault_ms: 300.0,
            derived: &derived,
        };
        process_args(&cli, &r)
    }

    fn value<'a>(args: &'a [String], flag: &str) -> Option<&'a str> {
        args.iter().position(|a| a == flag).map(|i| args[i + 1].as_str())
    }

    #[test]
    fn each_process_gets_its_prefix_its_fault_and_its_priority() {
        let (plant, ctl) = args_of(&["--mode", "realtime", "--fault", "controller-stall", "--fault-step", "50", "--fifo-priority", "98"]);
        assert_eq!((value(&plant, "--prefix"), value(&ctl, "--prefix")), (Some("pa"), Some("pb")));
        assert_eq!(ctl[0], "run");
        assert_eq!(value(&plant, "--config"), Some("/run/config.toml"));
        assert_eq!(value(&ctl, "--config"), Some("/run/config.toml"));
        // the fault goes to its target only, with the resolved length
        assert_eq!(value(&ctl, "--fault-step"), Some("50"));
        assert_eq!(value(&ctl, "--fault-ms"), Some("300"));
        assert_eq!(value(&plant, "--fault"), None);
        // the plant one priority above the controller
        assert_eq!((value(&plant, "--fifo-priority"), value(&ctl, "--fifo-priority")), (Some("99"), Some("98")));
        assert_eq!(value(&ctl, "--solve-budget-ms"), Some("12.5"));
        assert_eq!(value(&ctl, "--gain-update"), Some("async"));
        assert_eq!(value(&plant, "--mode"), Some("realtime"));
        assert!(value(&ctl, "--time-scale").is_some() && value(&ctl, "--time-scale") == value(&plant, "--time-scale"));
        assert!(!plant.iter().chain(&ctl).any(|a| a == "--out"), "--out is added per start");
    }

    #[test]
    fn a_plant_fault_goes_to_the_plant() {
        let (plant, ctl) = args_of(&["--fault", "nan-state", "--fault-step", "10", "--fifo-priority", "5"]);
        assert!(value(&plant, "--fault").is_some());
        assert_eq!(value(&ctl, "--fault"), None);
        assert_eq!((value(&plant, "--fifo-priority"), value(&ctl, "--fifo-priority")), (Some("6"), Some("5")));
        assert_eq!(value(&plant, "--mode"), Some("lockstep"));
    }
}
