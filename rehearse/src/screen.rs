//! The one-screen report of a rehearsal: what `rehearse` prints on stdout and `report.md`
//! repeats. A function of the merged figures.

use std::path::Path;

use serde_json::{Map, Value};
use shared::config::Config;

use crate::cli::Cli;
use crate::criteria::Verdict;
use crate::figures::{self, TIMING};
use crate::merge::get;
use crate::supervise::{CrashReport, Proc};
use crate::two_host::{self, Hosts};

/// What the report shows, merged by the launcher.
pub(crate) struct Inputs<'a> {
    pub cli: &'a Cli,
    pub config: &'a Config,
    pub summary: &'a Map<String, Value>,
    pub timing: &'a Map<String, Value>,
    pub faults: &'a Value,
    pub plant_sum: &'a Value,
    pub ctl_sum: &'a Value,
    pub plants: &'a [&'a Proc],
    pub ctls: &'a [&'a Proc],
    pub wall_s: f64,
    pub steps: usize,
    pub crash_report: Option<&'a CrashReport>,
    pub hosts: Option<&'a Hosts>,
    pub out: &'a Path,
    pub recording: Option<&'a Value>,
    pub config_path: &'a Path,
    pub verdicts: &'a [Verdict],
}

/// The exit codes of a role's processes, in start order ("0", "137, then 0").
pub(crate) fn exit_codes(ps: &[&Proc]) -> String {
    ps.iter().map(|p| crate::exit_code_of(p.status).to_string()).collect::<Vec<_>>().join(", then ")
}

fn num(v: &Value) -> String {
    match v.as_f64() {
        Some(x) if x.abs() >= 1e5 => format!("{x:.0}"),
        Some(x) => format!("{x:.1}"),
        None => "-".into(),
    }
}

fn opt_num(v: Option<&Value>, prec: usize, unit: &str) -> String {
    match v.and_then(Value::as_f64) {
        Some(x) => format!("{x:.prec$}{unit}"),
        None => "-".into(),
    }
}

/// Appends one line (format arguments) and its newline to the screen.
macro_rules! say {
    ($screen:expr, $($arg:tt)*) => {{
        $screen.push_str(&format!($($arg)*));
        $screen.push('\n');
    }};
}

/// The report's lines, each ending in a newline: the run's figures, then what a crash or the
/// two-host link did, the timing table, and where the outputs are.
pub(crate) fn report(i: &Inputs<'_>) -> String {
    let mut screen = String::new();
    figures_lines(&mut screen, i);
    if let Some(r) = i.crash_report {
        crash_lines(&mut screen, r, i.faults);
    }
    if let (Some(h), Some(two)) = (i.hosts, i.summary.get("two_host")) {
        two_host_line(&mut screen, h, two, i.cli);
    }
    timing_table(&mut screen, i.timing);
    outputs_lines(&mut screen, i);
    screen
}

/// Processes, tracking, deadline, plant and fault counts: one line each.
fn figures_lines(screen: &mut String, i: &Inputs<'_>) {
    let (cli, config, summary, faults) = (i.cli, i.config, i.summary, i.faults);
    let (plant_sum, ctl_sum, wall_s, steps) = (i.plant_sum, i.ctl_sum, i.wall_s, i.steps);
    let t = |k: &str| summary.get(k);
    say!(
        screen,
        "  processes    plant: exit {} ({})   controller: exit {} ({})   wall {:.1} s",
        exit_codes(i.plants),
        get(plant_sum, "outcome").as_str().unwrap_or("no summary"),
        exit_codes(i.ctls),
        get(ctl_sum, "outcome").as_str().unwrap_or("no summary"),
        wall_s
    );
    say!(
        screen,
        "  tracking     gamma0 {}  settle {}  final error {}  max |u| {} (u_max {})  fallback steps {}  open-loop answers {}  safe-state commands {}",
        opt_num(t("gamma0"), 3, ""),
        opt_num(t("settle_time_s"), 1, " s"),
        t("final_position_error_m").and_then(Value::as_f64).map_or("-".into(), |e| format!("{e:.2e} m")),
        opt_num(t("max_input_norm"), 3, ""),
        config.limits.u_max,
        t("fallback_steps").map_or("-".into(), |v| v.to_string()),
        t("open_loop_answers").map_or("-".into(), |v| v.to_string()),
        t("safe_state_commands").map_or("-".into(), |v| v.to_string()),
    );
    let dm = summary.get("deadline_misses").cloned().unwrap_or(Value::Null);
    let dmv = |k: &str| dm.get(k).map_or("-".into(), |v| v.to_string());
    say!(
        screen,
        "  deadline     budget {}  misses: budget_exceeded {} solver_failure {} infeasible {} verification_failed {} no_gain {}; longest streak {}",
        opt_num(t("solve_budget_ms"), 1, " ms").replace('-', "none"),
        dmv("budget_exceeded"),
        dmv("solver_failure"),
        dmv("infeasible"),
        dmv("verification_failed"),
        dmv("no_gain"),
        t("longest_miss_streak").map_or("-".into(), |v| v.to_string())
    );
    let pv = |k: &str| summary.get(k).map_or("-".into(), |v| v.to_string());
    say!(
        screen,
        "  plant        answered {}/{}  late {}  held {}  rejected {}  open-loop {}  stale {}  skipped periods {}",
        pv("plant_answered"),
        steps,
        pv("late_torques"),
        pv("hold_steps"),
        pv("rejected_torques"),
        pv("plant_open_loop_answers"),
        pv("stale_torques"),
        pv("skipped_periods")
    );
    let fv = |k: &str| faults.get(k).map_or("-".into(), |v| v.to_string());
    say!(
        screen,
        "  faults       {}: watchdog trips {}  safe-state steps {}  max detect {} ms  reconnects {}  controller lost {}  plant lost {}  rejected {}  above u_max {}",
        cli.fault.map_or("none injected", |f| f.name()),
        fv("watchdog_trips"),
        fv("safe_state_steps"),
        opt_num(faults.get("max_detect_ms"), 1, ""),
        fv("reconnects"),
        fv("controller_lost"),
        fv("plant_lost"),
        faults["rejected_samples"].as_object().map_or(0, |o| o.values().filter_map(Value::as_u64).sum::<u64>()),
        fv("torques_above_umax"),
    );
}

/// What the killed process or the cut link did, and when the plant was safe.
fn crash_lines(screen: &mut String, r: &CrashReport, faults: &Value) {
    let restarted = faults.pointer("/kill/restarted_after_ms").and_then(Value::as_f64);
    let detect = faults.pointer("/kill/kill_to_safe_state_ms").and_then(Value::as_f64);
    let lost = faults.pointer("/kill/kill_to_plant_lost_ms").and_then(Value::as_f64);
    let link = r.victim == "link";
    say!(
        screen,
        "               {} {} at step {}{}{}",
        r.victim,
        if link { "cut" } else { "killed" },
        r.rows_at_kill,
        restarted.map_or(if link { ", not restored".into() } else { ", not restarted".into() }, |ms| format!(", {} after {ms:.0} ms", if link { "restored" } else { "restarted" })),
        detect.map_or(String::new(), |ms| format!("; the plant was in its safe state {ms:.1} ms after the {}", if link { "cut" } else { "kill" })),
    );
    if let Some(ms) = lost {
        say!(screen, "               the controller declared its plant lost {ms:.1} ms after the {}", if link { "cut" } else { "kill" });
    }
    if let Some(n) = &r.note {
        say!(screen, "               {n}");
    }
}

/// The two-host link: layout, lease, link ups and downs, loss detection, frames.
fn two_host_line(screen: &mut String, h: &Hosts, two: &Value, cli: &Cli) {
    let side = |k: &str| two.get(k).cloned().unwrap_or(Value::Null);
    let (a, b) = (side("plant_side"), side("controller_side"));
    let ud = |v: &Value| format!("{}/{}", get(v, "remote_bridge_ups"), get(v, "remote_bridge_downs"));
    say!(
        screen,
        "  two hosts    {} via {} ({}), lease {} ms; link ups/downs seen by A {} B {}; {}; frames A->B {} B->A {} (gaps {} / {})",
        h.layout,
        h.endpoint,
        h.transport,
        cli.bridge_lease_ms,
        ud(&a),
        ud(&b),
        {
            let ms = |v: &Value| {
                get(v, "loss_detect_ms").as_array().map_or_else(Vec::new, |l| l.iter().filter_map(Value::as_f64).map(|ms| format!("{ms:.0}")).collect::<Vec<_>>())
            };
            let (la, lb) = (ms(&a), ms(&b));
            if la.is_empty() && lb.is_empty() {
                "no loss of link".to_string()
            } else {
                format!("loss reported after the last frame: A [{}] ms, B [{}] ms", la.join(", "), lb.join(", "))
            }
        },
        get(&a, "frames_sent"),
        get(&b, "frames_sent"),
        get(&b, "frame_gaps"),
        get(&a, "frame_gaps"),
    );
}

/// The timing table: one row per measured interval, the bridges' rows on two hosts.
fn timing_table(screen: &mut String, timing: &Map<String, Value>) {
    say!(screen, "  timing (us)  {:<17} {:>6} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9}", "", "n", "min", "mean", "p50", "p90", "p99", "p99.9", "max");
    let mut row = |name: &str, v: &Value| {
        let f = |k: &str| num(v.get(k).unwrap_or(&Value::Null));
        say!(
            screen,
            "               {:<17} {:>6} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9}",
            name,
            v.get("n").map_or("-".into(), |n| n.to_string()),
            f("min"),
            f("mean"),
            f("p50"),
            f("p90"),
            figures::percentile_cell(v, 0.99, f("p99")),
            figures::percentile_cell(v, 0.999, f("p999")),
            f("max")
        );
    };
    for (name, _) in TIMING {
        if let Some(v) = timing.get(name) {
            row(name, v);
        }
    }
    if let Some(b) = timing.get("bridge") {
        for (side, key, label) in two_host::BRIDGE_TIMING {
            if let Some(v) = b.get(side).and_then(|s| s.get(key)).filter(|v| v.is_object()) {
                row(label, v);
            }
        }
    }
    if let Some(note) = figures::percentile_note(timing) {
        say!(screen, "{note}");
    }
}

/// Where the outputs and the recording are, and each pass criterion's verdict.
fn outputs_lines(screen: &mut String, i: &Inputs<'_>) {
    let figures = if i.cli.no_plots { "" } else { ", *.png" };
    say!(screen, "  outputs      {}/summary.json, timing.json, trajectory.csv, report.md, *.hist.txt, *.hgrm{figures}; plant/ and controller/ hold each process's own", i.out.display());
    if let Some(r) = i.recording {
        // the options that built the law, so that the replay builds the same one
        let law = match i.cli.online_law() {
            Some((solver, gain_update)) => format!(" --solver {} --gain-update {}", solver.name(), gain_update.name()),
            None => " --law offline-table".to_string(),
        };
        say!(screen, "  recording    {} (recorder exit {}); replay: controller replay {} --config {}{law}", r["file"].as_str().unwrap_or(""), r["exit"], r["file"].as_str().unwrap_or(""), i.config_path.display());
    }
    for v in i.verdicts {
        say!(screen, "  criterion    {:<40} {:>12}  {}", v.criterion.to_string(), v.value.map_or("absent".into(), |x| format!("{x}")), if v.pass { "pass" } else { "FAIL" });
    }
}
