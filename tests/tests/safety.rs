//! Safety outside the named faults: what a misbehaving rig, a second process, a foreign
//! participant, a hostile file or a full disk does to the loop, against the real binaries.
//! Each test is one row of the fault matrix's "beyond the named faults" part (docs/faults.md).
//!
//! Settings as in `faults.rs`: the default configuration (T = 0.1 s, W = 3, brake), the IPM;
//! lockstep runs at `--time-scale 10`, so a lockstep plant in its safe state runs on 10 ms
//! wall-clock periods.

use std::os::unix::fs::{FileTypeExt, PermissionsExt};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

use testkit::{assert_outputs_parseable, command, expect_exit, expect_success, read_json, run, u64_at, unique_prefix, Csv, Proc, TempDir};
use serde_json::Value;
use shared::contract::{new_run_id, state_flags, StateSample};
use runtime::ipc::{IpcConfig, PlantEndpoint};

const U_MAX: f64 = 4.0;
/// Generous bound on how long a refusal of bad input may take on a loaded machine (the
/// refusal itself takes milliseconds; the point is that nothing blocks or reads for ever).
const PROMPTLY: Duration = Duration::from_secs(5);

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

fn write(dir: &TempDir, name: &str, text: &str) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p
}

fn rehearse(dir: &TempDir, args: &[&str]) -> (Output, Value) {
    let mut c = command("rehearse");
    c.arg("--prefix").arg(unique_prefix("sfr")).arg("--out").arg(dir.path()).arg("--no-plots").args(args);
    let out = run("rehearse", c);
    let s = read_json(&dir.join("summary.json"));
    (out, s)
}

fn plant_cmd(prefix: &str, out: &Path, args: &[&str]) -> Command {
    let mut c = command("plant");
    c.arg("--prefix").arg(prefix).arg("--out").arg(out).args(args);
    c
}

fn controller_cmd(prefix: &str, out: &Path, args: &[&str]) -> Command {
    let mut c = command("controller");
    c.args(["run", "--solver", "ipm", "--prefix"]).arg(prefix).arg("--out").arg(out).args(args);
    c
}

fn wait_for_rows(path: &Path, rows: usize, what: &Proc) {
    let t0 = Instant::now();
    while !std::fs::read_to_string(path).is_ok_and(|t| t.lines().count() > rows) {
        assert!(t0.elapsed() < Duration::from_secs(60), "{} never reached {rows} rows ({})", path.display(), what.name);
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Every answer the controller gave a rejected state is open loop: not one is applied as a
/// torque; W in a row put the plant in its safe state (left only on a closed-loop answer), and
/// from the W-th on the controller sends the safe-state command itself, so a rig that applies
/// whatever it receives stops too. (At 202efe5 the plant applied 150 of them: the robot spun.)
#[test]
fn open_loop_answers_are_never_applied_and_bring_both_sides_to_the_safe_state() {
    let dir = TempDir::new("openloop");
    let (out, s) = rehearse(&dir, &["--mode", "lockstep", "--time-scale", "10", "--duration", "10", "--solver", "ipm", "--fault", "nan-state", "--fault-step", "50", "--fault-every", "1"]);
    expect_success("rehearse", &out);
    let f = &s["faults"];
    // states 50..99 (and the final one) were NaN: 50 rejected and answered open loop
    assert_eq!(u64_at(f, "/open_loop_answers/sent"), u64_at(f, "/open_loop_answers/received"), "{f}");
    let open = u64_at(f, "/open_loop_answers/received");
    assert!(open >= 50, "{f}");
    // from the W-th rejected state in a row on, the controller's answer is the safe command
    assert_eq!(u64_at(f, "/open_loop_answers/safe_state_commands"), open - 2, "{f}");
    assert_eq!(u64_at(f, "/watchdog_trips"), 1, "{f}");
    assert_eq!(f["plant"][0]["events"][0]["cause"], "open_loop_answers");
    eprintln!("open loop: safe state {} ms after the last closed-loop answer", f["plant"][0]["events"][0]["since_last_valid_ms"]);
    let p = Csv::read(&dir.join("plant/plant.csv"));
    let (torque, held, safe, seq) = (p.col("torque"), p.col("held"), p.col("safe_state"), p.col("seq"));
    for r in p.rows.iter().filter(|r| r[seq].parse::<u64>().unwrap() >= 50 && !r[torque].starts_with("final")) {
        assert_eq!((r[torque].as_str(), r[held].as_str()), ("open_loop", "1"), "period {}: an open-loop answer was applied", r[seq]);
        let k: u64 = r[seq].parse().unwrap();
        assert_eq!(r[safe] == "1", k >= 52, "period {k}: the safe state starts at the W-th open-loop answer");
    }
    // the brake stopped the robot: at 202efe5 it ended at omega = -3.47 rad/s
    let z = &s["plant_final_state"];
    let (v, w) = (z[3].as_f64().unwrap(), z[4].as_f64().unwrap());
    assert!(v.abs() < 1e-3 && w.abs() < 1e-3, "final v {v}, omega {w}");
    // the controller's safe-state commands are the brake of the state it rejected, in bound
    let c = read_json(&dir.join("controller/summary.json"));
    assert_eq!(c["safe_state_commands"], f["open_loop_answers"]["safe_state_commands"]);
    assert!(c["faults"]["events"].as_array().unwrap().iter().any(|e| e["kind"] == "safe_command_start"), "{}", c["faults"]);
}

/// A state rejected because the robot is too fast is answered with the brake, not with the
/// last accelerating command: |v| stays within W periods of acceleration of the bound. (At
/// 202efe5 85,205 answers in a row repeated one torque and v reached -4036 m/s.)
#[test]
fn a_robot_over_the_speed_bound_is_braked_not_driven_further() {
    let dir = TempDir::new("speed");
    // the circle needs v = 2 m/s; states above 1.5 m/s are rejected as out of range
    let cfg = write(&dir, "fast.toml", "[safety]\nmax_speed_m_s = 1.5\n");
    let (out, s) = rehearse(&dir, &["--config", cfg.to_str().unwrap(), "--mode", "lockstep", "--time-scale", "10", "--solver", "ipm"]);
    expect_success("rehearse", &out);
    let f = &s["faults"];
    assert!(u64_at(f, "/rejected_states/out_of_range") > 0, "{f}");
    assert!(u64_at(f, "/watchdog_trips") >= 1, "{f}");
    let p = Csv::read(&dir.join("plant/plant.csv"));
    // beta_hi u_max T = 4/6 * 0.1 per period; W - 1 held periods at most before the brake
    let bound = 1.5 + 3.0 * (4.0 / 6.0) * 0.1 + 1e-9;
    let vmax = p.f64s("v").iter().map(|v| v.abs()).fold(0.0, f64::max);
    assert!(vmax <= bound, "|v| reached {vmax} m/s (bound {bound})");
    assert!(p.f64s("u1").iter().zip(p.f64s("u2")).all(|(a, b)| a.is_nan() || a.hypot(b) <= U_MAX + 1e-9));
}

/// A second plant or controller with the same prefix or the same --out is refused (exit 2)
/// before it creates, opens or truncates anything: the live run's records stay byte for
/// byte. (At 202efe5 a refused plant turned rows 0-38 of the live plant.csv into NUL bytes.)
#[test]
fn a_refused_second_plant_or_controller_leaves_every_byte_of_the_live_run() {
    let dir = TempDir::new("dup");
    let prefix = unique_prefix("dup");
    // before the processes: a failure here kills them, and their files go with this
    let _domain = runtime::ipc::LeftoversOnPanic::new(&prefix);
    let (pout, cout) = (dir.join("plant"), dir.join("controller"));
    let ctl = Proc::spawn("controller", controller_cmd(&prefix, &cout, &[]));
    let plant = Proc::spawn("plant", plant_cmd(&prefix, &pout, &["--mode", "realtime", "--time-scale", "2", "--duration", "60", "--controller-timeout-s", "120"]));
    wait_for_rows(&pout.join("plant.csv"), 20, &plant);
    wait_for_rows(&cout.join("trajectory.csv"), 20, &ctl);
    let snap = |p: &Path| std::fs::read(p).unwrap();
    let files = [pout.join("plant.csv"), pout.join("summary.json"), cout.join("trajectory.csv")];
    let before: Vec<Vec<u8>> = files.iter().map(|f| if f.exists() { snap(f) } else { Vec::new() }).collect();
    let other = unique_prefix("dupo");
    let offline_into = |out: &Path| {
        let mut c = command("controller");
        c.args(["offline", "--solver", "ipm", "--duration", "0.3", "--out"]).arg(out);
        c
    };
    let campaign_file = write(&dir, "campaign.toml", "[[case]]\nname = \"a\"\nduration = 1\n");
    let controller_into = |args: &[&str], out: &Path| {
        let mut c = command("controller");
        c.args(args).arg("--out").arg(out);
        c
    };
    let mut campaign_into = command("rehearse");
    campaign_into.arg("--campaign").arg(&campaign_file).arg("--out").arg(&pout);
    let cases: [(&str, Command, &str); 11] = [
        ("plant, same prefix and --out", plant_cmd(&prefix, &pout, &["--controller-timeout-s", "1"]), "--prefix"),
        ("plant, same --out", plant_cmd(&other, &pout, &["--controller-timeout-s", "1"]), "--out"),
        ("controller, same prefix and --out", controller_cmd(&prefix, &cout, &["--plant-timeout-s", "1"]), "--prefix"),
        ("controller, same --out", controller_cmd(&other, &cout, &["--plant-timeout-s", "1"]), "--out"),
        // another role in a live run's folder: its summary.json would replace the run's
        ("controller into the live plant's --out", controller_cmd(&other, &pout, &["--plant-timeout-s", "1"]), "in use by a live plant"),
        ("offline into the live plant's --out", offline_into(&pout), "in use by a live plant"),
        ("offline into the live controller's --out", offline_into(&cout), "in use by a live controller"),
        // tools that write a file or two into a folder: not into a live run's
        ("rehearse --campaign into the live plant's --out", campaign_into, "in use by a live plant"),
        ("bench into the live controller's --out", controller_into(&["bench", "--states", "2", "--skip-round-trip", "--quiet"], &cout), "in use by a live controller"),
        ("replay report into the live plant's --out", controller_into(&["replay", "none.mcap"], &pout.join("replay.json")), "in use by a live plant"),
        ("table into the live controller's --out", controller_into(&["table", "--quiet"], &cout.join("table.json")), "in use by a live controller"),
    ];
    for (what, cmd, names) in cases {
        let t0 = Instant::now();
        let out = run(what, cmd);
        expect_exit(what, &out, 2, &[names]);
        assert!(t0.elapsed() < PROMPTLY, "{what}: refused after {:?}", t0.elapsed());
        eprintln!("duplicate {what}: refused after {:.0} ms", t0.elapsed().as_secs_f64() * 1e3);
    }
    for (f, b) in files.iter().zip(&before) {
        if b.is_empty() {
            // (the live plant's first checkpoint may not have been written yet)
            continue;
        }
        let now = snap(f);
        // the live run keeps writing: what was there is a prefix of what is there now
        if f.ends_with("summary.json") {
            assert!(!now.is_empty() && now.iter().all(|b| *b != 0), "{} damaged", f.display());
        } else {
            assert!(now.len() >= b.len() && now[..b.len()] == b[..], "{} changed under the live run", f.display());
        }
        assert!(!now.contains(&0), "{} holds NUL bytes", f.display());
    }
    plant.signal(libc::SIGINT);
    ctl.signal(libc::SIGINT);
    let (po, co) = (plant.finish(), ctl.finish());
    assert_eq!(po.status.code(), Some(130), "{}", stderr(&po));
    assert!(matches!(co.status.code(), Some(130) | Some(4)), "{}", stderr(&co));
    assert_outputs_parseable(dir.path());
}

/// `rehearse` starts both roles: on a prefix a live plant (or controller) of someone else
/// uses, its own plant would be refused, but its controller would drive the foreign plant (a
/// rig) or its plant use up the foreign controller. It refuses such a prefix before it starts
/// anything, and the foreign process goes on waiting for its own peer, untouched.
#[test]
fn rehearse_refuses_a_prefix_a_foreign_plant_or_controller_uses_before_starting_anything() {
    let dir = TempDir::new("rhfor");
    let (plant_prefix, ctl_prefix) = (unique_prefix("rhfp"), unique_prefix("rhfc"));
    let (pout, cout) = (dir.join("foreign-plant"), dir.join("foreign-controller"));
    let _domains = (runtime::ipc::LeftoversOnPanic::new(&plant_prefix), runtime::ipc::LeftoversOnPanic::new(&ctl_prefix));
    let plant = Proc::spawn("foreign plant", plant_cmd(&plant_prefix, &pout, &["--controller-timeout-s", "120"]));
    let ctl = Proc::spawn("foreign controller", controller_cmd(&ctl_prefix, &cout, &["--plant-timeout-s", "120"]));
    for (prefix, plant_side) in [(&plant_prefix, true), (&ctl_prefix, false)] {
        let cfg = IpcConfig::new(prefix).unwrap();
        let t0 = Instant::now();
        while !runtime::ipc::live_roles(&cfg).is_ok_and(|live| if plant_side { live.plant } else { live.controller }) {
            assert!(t0.elapsed() < Duration::from_secs(60), "the foreign process on {prefix} never came up");
            std::thread::sleep(Duration::from_millis(20));
        }
    }
    for (prefix, role, start) in [(&plant_prefix, "plant", "plant-first"), (&plant_prefix, "plant", "controller-first"), (&ctl_prefix, "controller", "plant-first")] {
        let out = dir.join(format!("rehearse-{role}-{start}"));
        let mut c = command("rehearse");
        c.args(["--prefix", prefix, "--start", start, "--duration", "1", "--no-plots", "--quiet", "--out"]).arg(&out);
        let t0 = Instant::now();
        let o = run("rehearse", c);
        expect_exit(&format!("rehearse on a foreign {role}'s prefix ({start})"), &o, 2, &["--prefix", &format!("live {role}")]);
        assert!(t0.elapsed() < PROMPTLY, "refused after {:?}", t0.elapsed());
        assert!(!out.exists(), "{}: made before the refusal", out.display());
    }
    // both foreign processes still wait for their own peer: no step ran, nothing was lost
    plant.signal(libc::SIGINT);
    ctl.signal(libc::SIGINT);
    let (po, co) = (plant.finish(), ctl.finish());
    assert_eq!(po.status.code(), Some(130), "the foreign plant: {}", stderr(&po));
    assert_eq!(co.status.code(), Some(130), "the foreign controller: {}", stderr(&co));
    assert!(stderr(&po).contains("while waiting for the controller"), "the foreign plant met a controller: {}", stderr(&po));
    let rows = |p: &Path| std::fs::read_to_string(p).map_or(0, |t| t.lines().count().saturating_sub(1));
    assert_eq!(rows(&cout.join("trajectory.csv")), 0, "the foreign controller answered a plant: {}", stderr(&co));
}

/// `controller campaign` writes `worst/run<N>/trajectory.csv` and its figures at the end: a
/// `worst` or `worst/run<N>` that is a link to a folder elsewhere, or an output that is a link
/// or another file's hard link, is refused (exit 2 naming it) before the first run, and the
/// files elsewhere stay as they were (it wrote through the links, and refused the others with
/// exit 1 after every run).
#[test]
fn a_campaign_refuses_links_among_its_outputs_before_its_runs() {
    let dir = TempDir::new("camplink");
    let elsewhere = dir.join("elsewhere");
    std::fs::create_dir_all(elsewhere.join("run0")).unwrap();
    let keep = [elsewhere.join("trajectory.csv"), elsewhere.join("run0").join("trajectory.csv")];
    for k in &keep {
        std::fs::write(k, "KEEP\n").unwrap();
    }
    let decoy = dir.join("decoy.csv");
    std::fs::write(&decoy, "KEEP\n").unwrap();
    type Setup = fn(&Path, &Path, &Path);
    let cases: [(&str, Setup, &str); 4] = [
        ("worst a link", |out, elsewhere, _| std::os::unix::fs::symlink(elsewhere, out.join("worst")).unwrap(), "worst: is a symbolic link, not a folder"),
        (
            "worst/run0 a link",
            |out, elsewhere, _| {
                std::fs::create_dir_all(out.join("worst")).unwrap();
                std::os::unix::fs::symlink(elsewhere, out.join("worst").join("run0")).unwrap()
            },
            "run0: is a symbolic link, not a folder",
        ),
        (
            "a worst trajectory hard-linked",
            |out, _, decoy| {
                std::fs::create_dir_all(out.join("worst").join("run7")).unwrap();
                std::fs::hard_link(decoy, out.join("worst").join("run7").join("trajectory.csv")).unwrap()
            },
            "hard links",
        ),
        ("campaign.json a link", |out, _, decoy| std::os::unix::fs::symlink(decoy, out.join("campaign.json")).unwrap(), "campaign.json: is a symbolic link"),
    ];
    for (i, (what, setup, says)) in cases.into_iter().enumerate() {
        let out = dir.join(format!("out{i}"));
        std::fs::create_dir_all(&out).unwrap();
        setup(&out, &elsewhere, &decoy);
        let mut c = command("controller");
        c.args(["campaign", "--runs", "200", "--duration", "5", "--quiet", "--out"]).arg(&out);
        let t0 = Instant::now();
        let o = run("controller campaign", c);
        expect_exit(&format!("campaign with {what}"), &o, 2, &["--out", says]);
        assert!(t0.elapsed() < PROMPTLY, "{what}: refused after {:?}", t0.elapsed());
        assert!(!out.join("campaign.csv").exists(), "{what}: a run's rows were written before the refusal");
    }
    for k in keep.iter().chain([&decoy]) {
        assert_eq!(std::fs::read_to_string(k).unwrap(), "KEEP\n", "{} changed", k.display());
    }
    assert_eq!(std::fs::read_dir(&elsewhere).unwrap().count(), 2, "a file was made in the folder a link points to");
}

/// A folder holds the runs of one role: an ended run of another role there (its
/// `.<role>.lock` stays) is refused, so that its `summary.json` and records are neither
/// replaced nor mixed with a run of another kind (offline, plant and controller used to write
/// over a rehearsal's summary.json); the same role runs there again as before.
#[test]
fn an_earlier_run_of_another_role_in_out_is_refused_and_kept() {
    let dir = TempDir::new("otherrole");
    let out = dir.join("offline");
    let offline = || {
        let mut c = command("controller");
        c.args(["offline", "--solver", "ipm", "--duration", "0.3", "--quiet", "--out"]).arg(&out);
        run("controller offline", c)
    };
    expect_success("controller offline", &offline());
    let snapshot = || -> Vec<(PathBuf, Vec<u8>)> {
        let mut files: Vec<_> = testkit::files_under(&out).into_iter().map(|f| { let b = std::fs::read(&f).unwrap(); (f, b) }).collect();
        files.sort();
        files
    };
    let before = snapshot();
    let prefix = unique_prefix("orl");
    let mut rehearse_into = command("rehearse");
    rehearse_into.args(["--prefix", &prefix, "--duration", "1", "--no-plots", "--replace", "--out"]).arg(&out);
    let mut campaign_into = command("controller");
    campaign_into.args(["campaign", "--runs", "2", "--duration", "1", "--quiet", "--out"]).arg(&out);
    let cases: [(&str, Command); 4] = [
        ("plant", plant_cmd(&prefix, &out, &["--controller-timeout-s", "0.2"])),
        ("controller run", controller_cmd(&prefix, &out, &["--plant-timeout-s", "0.2"])),
        ("rehearse --replace", rehearse_into),
        ("controller campaign", campaign_into),
    ];
    for (what, cmd) in cases {
        let t0 = Instant::now();
        let o = run(what, cmd);
        expect_exit(&format!("{what} into an offline run's folder"), &o, 2, &["--out", "holds an earlier offline run"]);
        assert!(t0.elapsed() < PROMPTLY, "{what}: refused after {:?}", t0.elapsed());
        assert!(snapshot() == before, "{what} changed the offline run's files");
    }
    // its own role replaces it, as before
    expect_success("controller offline again", &offline());
}

/// `controller offline` writes a folder per case under its --out: a case folder that is a live
/// run's (here held by this test as a controller's), or a link, is refused like --out itself,
/// and nothing in it changes. (Offline claimed only --out and rewrote the live trajectory.csv.)
#[test]
fn offline_refuses_a_case_folder_that_is_a_live_run_or_a_link() {
    let dir = TempDir::new("offcase");
    let out = dir.join("x");
    let case = out.join("m1.000_i1.000");
    let live = runtime::files::OutDir::claim("--out", &case, runtime::files::Role::Controller).unwrap();
    std::fs::write(case.join("trajectory.csv"), "LIVE CONTROLLER DATA\n").unwrap();
    let offline = |out: &Path| {
        let mut c = command("controller");
        c.args(["offline", "--solver", "ipm", "--mass-scale", "1", "--inertia-scale", "1", "--duration", "0.3", "--out"]).arg(out);
        run("controller offline", c)
    };
    expect_exit("offline over a live case folder", &offline(&out), 2, &["in use by a live controller"]);
    assert_eq!(std::fs::read_to_string(case.join("trajectory.csv")).unwrap(), "LIVE CONTROLLER DATA\n");
    drop(live);
    // a link in a case folder's place, to a folder holding a file
    let elsewhere = dir.join("elsewhere");
    std::fs::create_dir_all(&elsewhere).unwrap();
    std::fs::write(elsewhere.join("trajectory.csv"), "KEEP\n").unwrap();
    let out2 = dir.join("y");
    std::fs::create_dir_all(&out2).unwrap();
    std::os::unix::fs::symlink(&elsewhere, out2.join("m1.000_i1.000")).unwrap();
    expect_exit("offline through a linked case folder", &offline(&out2), 2, &["symbolic link"]);
    assert_eq!(std::fs::read_to_string(elsewhere.join("trajectory.csv")).unwrap(), "KEEP\n");
}

/// A foreign participant that creates a service first with other settings is refused: exit 2
/// naming the service and the setting. Three squats: more publishers (which would let a second
/// plant in; at 202efe5 two live plants were accepted: 601 reconnects), fewer nodes (the second
/// process failed with exit 1 and iceoryx2's words), and an event deadline (the loop ran, and a
/// plant stopped for longer than it failed with exit 1: "MissedDeadline").
#[test]
fn services_created_by_a_foreign_participant_with_other_settings_are_refused() {
    use iceoryx2::prelude::*;
    type Squat = fn(&Node<ipc::Service>, &shared::contract::ServiceNames) -> Box<dyn std::any::Any>;
    /// The state service with the contract's settings but these two limits.
    fn state_service(node: &Node<ipc::Service>, names: &shared::contract::ServiceNames, max_publishers: usize, max_nodes: usize) -> Box<dyn std::any::Any> {
        let s = node
            .service_builder(&ServiceName::new(&names.state).unwrap())
            .publish_subscribe::<StateSample>()
            .history_size(1)
            .subscriber_max_buffer_size(4)
            .subscriber_max_borrowed_samples(2)
            .enable_safe_overflow(true)
            .max_publishers(max_publishers)
            .max_subscribers(4)
            .max_nodes(max_nodes)
            .create()
            .unwrap();
        Box::new(s)
    }
    let squats: [(&str, Squat, &[&str]); 3] = [
        ("four publishers", |node, names| state_service(node, names, 4, 20), &["max_publishers = 4", "requires 1"]),
        ("two nodes", |node, names| state_service(node, names, 1, 2), &["max_nodes = another value", "requires 20"]),
        ("an event deadline", |node, names| {
            let s = node
                .service_builder(&ServiceName::new(&names.state_ready).unwrap())
                .event()
                .max_notifiers(4)
                .max_listeners(4)
                .notifier_created_event(EventId::new(2))
                .notifier_dropped_event(EventId::new(3))
                .notifier_dead_event(EventId::new(4))
                .deadline(Duration::from_millis(1500))
                .create()
                .unwrap();
            Box::new(s)
        }, &["deadline = 1.5s", "requires none"]),
    ];
    for (squat, make, words) in squats {
        let dir = TempDir::new("foreign");
        let prefix = unique_prefix("fgn");
        // declared before every process and endpoint of the prefix: their leftovers go at its drop
        let _domain = runtime::ipc::ScratchDomain::new(&prefix);
        let cfg = IpcConfig::new(&prefix).unwrap();
        let names = cfg.names().unwrap();
        runtime::iox_domain::prepare_root(&cfg.root).unwrap();
        let node = NodeBuilder::new().config(&cfg.iceoryx2_config().unwrap()).signal_handling_mode(SignalHandlingMode::Disabled).create::<ipc::Service>().unwrap();
        let squatted = make(&node, &names);
        let service = if squat == "an event deadline" { &names.state_ready } else { &names.state };
        for (what, cmd) in [("plant", plant_cmd(&prefix, &dir.join("p"), &["--controller-timeout-s", "1"])), ("controller", controller_cmd(&prefix, &dir.join("c"), &["--plant-timeout-s", "1"]))] {
            let t0 = Instant::now();
            let out = run(what, cmd);
            eprintln!("foreign settings ({squat}): {what} refused after {:.0} ms", t0.elapsed().as_secs_f64() * 1e3);
            let mut expected = vec![service.as_str()];
            expected.extend_from_slice(words);
            expect_exit(&format!("{what}, {squat}"), &out, 2, &expected);
            // refused before anything was written
            assert!(!dir.join(if what == "plant" { "p/plant.csv" } else { "c/trajectory.csv" }).exists());
        }
        drop(squatted);
        drop(node);
    }
}

/// A plant that is itself stopped (SIGSTOP: a starved or frozen rig process) counts the
/// periods it skipped as periods without a valid torque: W in a row trip the watchdog and the
/// rest of the overrun integrates under the brake. (At 202efe5 100 skipped periods integrated
/// the held torque: omega went from -1.2 to -4.8 rad/s.)
#[test]
fn a_stopped_plant_counts_its_skipped_periods_and_brakes_through_them() {
    let dir = TempDir::new("sigstop");
    let prefix = unique_prefix("stp");
    let (pout, cout) = (dir.join("plant"), dir.join("controller"));
    let ctl = Proc::spawn("controller", controller_cmd(&prefix, &cout, &["--state-timeout-s", "5"]));
    // 30 s of plant time at 10 ms periods: 3 s of wall clock
    let plant = Proc::spawn("plant", plant_cmd(&prefix, &pout, &["--mode", "realtime", "--time-scale", "10", "--duration", "30", "--controller-timeout-s", "120"]));
    wait_for_rows(&pout.join("plant.csv"), 30, &plant);
    plant.signal(libc::SIGSTOP);
    std::thread::sleep(Duration::from_millis(1000));
    plant.signal(libc::SIGCONT);
    let (po, co) = (plant.finish(), ctl.finish());
    expect_success("plant", &po);
    expect_success("controller", &co);
    let s = read_json(&pout.join("summary.json"));
    let skipped = u64_at(&s, "/skipped_periods");
    assert!(skipped >= 50, "1 s stopped at 10 ms periods: {skipped} skipped");
    let events = s["faults"]["events"].as_array().unwrap();
    let trip = events.iter().find(|e| e["kind"] == "safe_state_entry" && e["cause"] == "skipped_periods").unwrap_or_else(|| panic!("{events:?}"));
    eprintln!("stopped plant: safe state {} ms after the last valid torque (a 1000 ms stop), {skipped} skipped periods", trip["since_last_valid_ms"]);
    // the longest run of skipped rows: from its W-th row on in the safe state, braking
    let p = Csv::read(&pout.join("plant.csv"));
    let (tc, sc) = (p.col("torque"), p.col("safe_state"));
    let (mut best, mut cur) = ((0, 0), None);
    for (i, r) in p.rows.iter().enumerate() {
        match (r[tc] == "skipped", cur) {
            (true, None) => cur = Some(i),
            (false, Some(st)) => {
                if i - st > best.1 - best.0 {
                    best = (st, i);
                }
                cur = None;
            }
            _ => {}
        }
    }
    assert!(best.1 - best.0 >= 50, "{best:?}");
    let block = &p.rows[best.0..best.1];
    assert!(block[2..].iter().all(|r| r[sc] == "1"), "skipped periods from the W-th on are safe");
    let (v, w) = (p.f64s("v"), p.f64s("omega"));
    assert!(v[best.1 - 1].abs() <= v[best.0].abs() + 1e-9 && w[best.1 - 1].abs() <= w[best.0].abs() + 1e-9, "the robot sped up while the plant was stopped");
}

/// SIGTERM at any moment of a controller's start-up ends it promptly with 143 (or it dies of
/// the signal before its handler is in place). Sent at 0-60 ms in 5 ms steps, so the window
/// between the handler's installation and the first wait for a plant is hit by design: a signal
/// there was not seen until the 10 s wait for a plant ended.
#[test]
fn sigterm_during_start_up_ends_the_controller_promptly() {
    let dir = TempDir::new("earlyterm");
    for (i, delay_ms) in (0..=60).step_by(5).enumerate() {
        let prefix = unique_prefix("etm");
        let ctl = Proc::spawn("controller", controller_cmd(&prefix, &dir.join(format!("c{i}")), &["--plant-timeout-s", "30"]));
        std::thread::sleep(Duration::from_millis(delay_ms));
        let t0 = Instant::now();
        ctl.signal(libc::SIGTERM);
        let out = ctl.finish();
        let took = t0.elapsed();
        // 143: its handler ran; None: SIGTERM's default action, before the handler existed
        assert!(matches!(out.status.code(), Some(143) | None), "SIGTERM at {delay_ms} ms: {:?}\n{}", out.status, stderr(&out));
        assert!(took < PROMPTLY, "SIGTERM at {delay_ms} ms: exited after {took:?}\n{}", stderr(&out));
    }
}

/// The same with its plant starting beside it, both signalled together: while the two open the
/// prefix's services, a signal interrupts iceoryx2's system calls, which iceoryx2 reports as a
/// failed set-up step (`PublishSubscribeCreateError(Interrupt)` and the like); each process
/// still ends with 143 (or by the signal before its handler existed), never exit 1. The
/// controller may also end `plant_aborted` (4): the plant's `ABORTED` final, sent on its own
/// stop, can come before the controller's signal (docs/faults.md).
#[test]
fn sigterm_while_both_processes_start_ends_each_with_143() {
    let dir = TempDir::new("earlypair");
    // every millisecond: the window is a few of them wide
    for (i, delay_ms) in (0..=60).enumerate() {
        let prefix = unique_prefix("epr");
        let ctl = Proc::spawn("controller", controller_cmd(&prefix, &dir.join(format!("c{i}")), &["--plant-timeout-s", "30"]));
        let plant = Proc::spawn("plant", plant_cmd(&prefix, &dir.join(format!("p{i}")), &["--controller-timeout-s", "30"]));
        std::thread::sleep(Duration::from_millis(delay_ms));
        plant.signal(libc::SIGTERM);
        ctl.signal(libc::SIGTERM);
        let (p, c) = (plant.finish(), ctl.finish());
        assert!(matches!(p.status.code(), Some(143) | None), "SIGTERM at {delay_ms} ms: plant {:?}\n{}", p.status, stderr(&p));
        assert!(matches!(c.status.code(), Some(143 | 4) | None), "SIGTERM at {delay_ms} ms: controller {:?}\n{}", c.status, stderr(&c));
        let _ = IpcConfig::new(&prefix).unwrap().remove_leftovers();
    }
}

/// Hostile inputs: a device, a FIFO, an oversized file, too many cases; each is refused with
/// exit 2 naming the option, promptly, by every binary that reads it; a signal ends a wait.
/// (At 202efe5 `--config /dev/zero` took gigabytes and a FIFO blocked past SIGTERM.)
#[test]
fn devices_fifos_and_huge_files_are_refused_promptly_naming_the_option() {
    let dir = TempDir::new("hostile");
    let fifo = dir.join("fifo");
    testkit::mkfifo(&fifo);
    let big = write(&dir, "big.toml", &format!("# {}\n", "x".repeat(2 << 20)));
    let mut many = String::new();
    for _ in 0..1001 {
        many.push_str("[[simulation.cases]]\nmass_scale = 1.0\ninertia_scale = 1.0\n");
    }
    let many = write(&dir, "many.toml", &many);
    let paths: [(&Path, &str); 4] = [(Path::new("/dev/zero"), "character device"), (&fifo, "FIFO"), (&big, "bytes"), (&many, "simulation.cases")];
    for (path, why) in paths {
        for bin in ["plant", "controller", "rehearse"] {
            let mut c = command(bin);
            if bin == "controller" {
                c.arg("run");
            }
            c.arg("--prefix").arg(unique_prefix("hst")).arg("--out").arg(dir.join(bin)).arg("--config").arg(path);
            let t0 = Instant::now();
            let out = run(bin, c);
            expect_exit(&format!("{bin} --config {}", path.display()), &out, 2, &[if why == "simulation.cases" { why } else { "--config" }, why]);
            assert!(t0.elapsed() < PROMPTLY, "{bin}: {:?}", t0.elapsed());
            eprintln!("hostile --config {} ({why}): {bin} refused after {:.0} ms", path.display(), t0.elapsed().as_secs_f64() * 1e3);
        }
    }
    // --resume-from and --table read the same way
    for (what, mut c, opt) in [
        ("plant --resume-from FIFO", plant_cmd(&unique_prefix("hst"), &dir.join("p2"), &["--resume-from", fifo.to_str().unwrap()]), "--resume-from"),
        ("controller --table /dev/zero", controller_cmd(&unique_prefix("hst"), &dir.join("c2"), &["--law", "offline-table", "--table", "/dev/zero"]), "--table"),
    ] {
        c.stdin(std::process::Stdio::null());
        let t0 = Instant::now();
        let out = run(what, c);
        expect_exit(what, &out, 2, &[opt]);
        assert!(t0.elapsed() < PROMPTLY, "{what}: {:?}", t0.elapsed());
    }
    // SIGTERM ends a wait for the peer at once, with the shell's code for it
    let waiting = unique_prefix("hst");
    let p = Proc::spawn("plant", plant_cmd(&waiting, &dir.join("p3"), &["--controller-timeout-s", "600"]));
    // its prefix's management segment exists: the plant is set up (handlers first) and waits
    wait_for_segment(&waiting, |m| m.len() > 0);
    let t0 = Instant::now();
    p.signal(libc::SIGTERM);
    let out = p.finish();
    assert_eq!(out.status.code(), Some(143), "{}", stderr(&out));
    assert!(t0.elapsed() < PROMPTLY);
}

/// An `--out` that cannot be a folder (a regular file, a FIFO, a path under a file) is bad
/// input for every command that writes one: exit 2 naming `--out`, promptly, and what is at
/// the path is left exactly as it was.
#[test]
fn an_out_that_cannot_be_a_folder_is_bad_input_for_every_command_and_is_left_alone() {
    let dir = TempDir::new("outfile");
    let file = write(&dir, "a-file", "not a folder: kept byte for byte\n");
    let fifo = dir.join("a-fifo");
    testkit::mkfifo(&fifo);
    let under = file.join("below");
    // (the recorder's --out is a file, with its own tests in recording.rs)
    let commands: [(&str, &[&str]); 6] = [
        ("controller", &["offline", "--duration", "1"]),
        ("controller", &["run", "--plant-timeout-s", "1"]),
        ("controller", &["campaign", "--runs", "2"]),
        ("controller", &["bench", "--states", "2", "--skip-round-trip"]),
        ("plant", &["--controller-timeout-s", "1"]),
        ("rehearse", &["--duration", "1"]),
    ];
    for out in [&file, &fifo, &under] {
        for (bin, args) in commands {
            let mut c = command(bin);
            c.args(args);
            if bin != "controller" || args[0] == "run" {
                c.arg("--prefix").arg(unique_prefix("ouf"));
            }
            c.arg("--out").arg(out);
            let t0 = Instant::now();
            let o = run(bin, c);
            expect_exit(&format!("{bin} {args:?} --out {}", out.display()), &o, 2, &["--out"]);
            assert!(t0.elapsed() < PROMPTLY, "{bin} {args:?}: {:?}", t0.elapsed());
        }
    }
    assert_eq!(std::fs::read_to_string(&file).unwrap(), "not a folder: kept byte for byte\n");
    assert!(std::fs::symlink_metadata(&fifo).unwrap().file_type().is_fifo());
}

/// A record file that is a symbolic link, a hard link to another file or a FIFO is bad input
/// for the process that would write it (exit 2 naming it); the file behind it is untouched.
#[test]
fn a_record_file_that_is_a_link_or_a_fifo_is_refused_and_what_it_names_kept() {
    let dir = TempDir::new("reclink");
    let precious = write(&dir, "precious.txt", "someone else's file\n");
    for (kind, n) in [("symlink", 0), ("hard link", 1), ("FIFO", 2)] {
        for (bin, csv) in [("controller", "trajectory.csv"), ("plant", "plant.csv")] {
            let out = dir.join(format!("{bin}{n}"));
            std::fs::create_dir_all(&out).unwrap();
            match n {
                0 => std::os::unix::fs::symlink(&precious, out.join(csv)).unwrap(),
                1 => std::fs::hard_link(&precious, out.join(csv)).unwrap(),
                _ => testkit::mkfifo(&out.join(csv)),
            }
            let prefix = unique_prefix("rcl");
            let c = if bin == "plant" { plant_cmd(&prefix, &out, &["--controller-timeout-s", "1"]) } else { controller_cmd(&prefix, &out, &["--plant-timeout-s", "1"]) };
            let t0 = Instant::now();
            let o = run(bin, c);
            expect_exit(&format!("{bin} with {csv} a {kind}"), &o, 2, &["--out", csv]);
            assert!(t0.elapsed() < PROMPTLY, "{bin}: {:?}", t0.elapsed());
        }
    }
    assert_eq!(std::fs::read_to_string(&precious).unwrap(), "someone else's file\n");
}

/// A full disk: each record keeps only whole rows, the first failed write is named (file and
/// row), the process exits 1, no temporary file stays. Needs root (a 64 KiB tmpfs); CI runs as
/// root. (At 202efe5 both processes left a cut last row and the controller said "Completed".)
#[test]
fn a_full_disk_leaves_whole_rows_names_the_failed_write_and_exits_1() {
    // SAFETY: geteuid has no preconditions.
    if unsafe { libc::geteuid() } != 0 {
        eprintln!("skipped: mounting a tmpfs needs root");
        return;
    }
    let dir = TempDir::new("fulldisk");
    let mnt = dir.join("small");
    std::fs::create_dir_all(&mnt).unwrap();
    let st = Command::new("mount").args(["-t", "tmpfs", "-o", "size=64k", "tmpfs"]).arg(&mnt).status().unwrap();
    assert!(st.success(), "mount tmpfs");
    struct Unmount(PathBuf);
    impl Drop for Unmount {
        fn drop(&mut self) {
            let _ = Command::new("umount").arg(&self.0).status();
        }
    }
    let _guard = Unmount(mnt.clone());
    let mut c = command("rehearse");
    c.arg("--prefix").arg(unique_prefix("full")).arg("--out").arg(&mnt).args(["--no-plots", "--solver", "ipm"]);
    let out = run("rehearse", c);
    assert_eq!(out.status.code(), Some(1), "rehearse on a full disk: {:?}\n{}", out.status.code(), stderr(&out));
    let logs: String = ["plant/stderr.log", "controller/stderr.log"].iter().map(|l| std::fs::read_to_string(mnt.join(l)).unwrap_or_default()).collect();
    let all = format!("{}{}", stderr(&out), logs);
    assert!(all.contains("writing row") || all.contains("No space left"), "the failed write is not named:\n{all}");
    for f in testkit::files_under(&mnt) {
        let name = f.file_name().unwrap().to_string_lossy().into_owned();
        assert!(!name.ends_with(".tmp"), "temporary file left: {}", f.display());
        if name.ends_with(".csv") {
            let text = std::fs::read_to_string(&f).unwrap();
            assert!(text.is_empty() || text.ends_with('\n'), "{}: cut last row", f.display());
            Csv::read(&f);
        }
    }
    // a process that failed says so in its exit code and its summary (when it could write one)
    for (role, summary) in [("plant", "plant/summary.json"), ("controller", "controller/summary.json")] {
        if let Ok(t) = std::fs::read_to_string(mnt.join(summary)) {
            if let Ok(v) = serde_json::from_str::<Value>(&t) {
                assert_ne!(v["outcome"], "completed", "{role} reported completed on a full disk: {v}");
            }
        }
    }
}

/// `[rt.plant]` of the configuration is the plant's, checked and applied like `--cpu`.
/// (At 202efe5 the plant ignored it: cpu = 99999 with strict = true ran.)
#[test]
fn rt_plant_of_the_configuration_is_checked_and_applied() {
    let dir = TempDir::new("rtplant");
    let bad = write(&dir, "bad.toml", "[rt.plant]\ncpu = 99999\nstrict = true\n");
    let out = run("plant", plant_cmd(&unique_prefix("rtp"), &dir.join("p"), &["--config", bad.to_str().unwrap()]));
    expect_exit("plant [rt.plant] cpu = 99999", &out, 2, &["rt.plant.cpu"]);
    let good = write(&dir, "good.toml", "[rt.plant]\ncpu = 0\n");
    let out = run("plant", plant_cmd(&unique_prefix("rtp"), &dir.join("q"), &["--config", good.to_str().unwrap(), "--controller-timeout-s", "0.3"]));
    assert_eq!(out.status.code(), Some(3), "no controller: {}", stderr(&out));
    assert_eq!(read_json(&dir.join("q/summary.json"))["rt"]["pinned_cpu"], 0);
}

/// Waits for the controller's answer to plant run `run` (to its state `seq`, or to any of its
/// states), passing over other answers; false when no torque comes within 30 s.
fn wait_answer(ep: &mut PlantEndpoint, run: u64, seq: Option<u64>) -> bool {
    loop {
        match ep.wait_torque(Duration::from_secs(30)).unwrap() {
            runtime::ipc::WaitResult::Received(t) if t.plant_run_id == run && seq.is_none_or(|k| t.answers_seq == k) => return true,
            runtime::ipc::WaitResult::Received(_) => continue,
            _ => return false,
        }
    }
}

/// A flood of in-layout states with random run ids from the plant's publisher is not this
/// loop's plant: rejected (foreign_run), neither solved nor answered, no reconnect, and the log
/// stays small. (At 202efe5: 629,110 "reconnects" and 39 MB of stderr in 20 s.)
#[test]
fn a_flood_of_foreign_plant_runs_is_ignored_and_the_log_stays_small() {
    let dir = TempDir::new("flood");
    let prefix = unique_prefix("fld");
    // declared before every process and endpoint of the prefix: their leftovers go at its drop
    let _domain = runtime::ipc::ScratchDomain::new(&prefix);
    let ctl = Proc::spawn("controller", controller_cmd(&prefix, &dir.join("c"), &["--state-timeout-s", "10"]));
    let mut ep = PlantEndpoint::new(&IpcConfig::new(&prefix).unwrap()).unwrap();
    assert!(ep.wait_for_controller(Duration::from_secs(60)).unwrap(), "controller never appeared");
    let run_a = new_run_id();
    let z = [4.0, 2.0, -1.047, 0.0, 0.0];
    ep.publish_state(&StateSample::new(run_a, 0, 0.0, z, state_flags::LOCKSTEP)).unwrap();
    // its answer first: the newest pending sample wins, and run A must be the one connected
    assert!(wait_answer(&mut ep, run_a, None), "the controller never answered run A");
    let t0 = Instant::now();
    let mut sent = 0u64;
    while t0.elapsed() < Duration::from_secs(2) {
        ep.publish_state(&StateSample::new(new_run_id(), sent, 0.0, z, state_flags::LOCKSTEP)).unwrap();
        sent += 1;
    }
    // run A's last sample ends the controller's run
    std::thread::sleep(Duration::from_millis(200));
    ep.publish_state(&StateSample::new(run_a, 1, 0.1, z, state_flags::LOCKSTEP | state_flags::FINAL)).unwrap();
    let out = ctl.finish();
    drop(ep);
    expect_success("controller", &out);
    let s = read_json(&dir.join("c/summary.json"));
    assert_eq!((u64_at(&s, "/plant_runs_seen"), u64_at(&s, "/faults/reconnects")), (1, 0), "{s}");
    let foreign = u64_at(&s, "/faults/rejected_samples/foreign_run");
    assert!(foreign >= 100 && foreign <= sent, "{foreign} of {sent} rejected as foreign");
    assert_eq!(u64_at(&s, "/answered"), 1, "only run A's state was solved");
    let err = stderr(&out);
    assert!(err.len() < 64 << 10, "{} bytes of stderr for {sent} foreign states", err.len());
    eprintln!("flood: {sent} foreign states in 2 s, {foreign} rejected as foreign_run (the rest superseded), {} bytes of stderr", err.len());
    assert!(err.contains("ignoring a state of plant run"), "{err}");
}

/// A plant restarted under the same run id (a new publisher whose seq starts again) is
/// answered from its first state; a live plant whose seq goes back is not answered, and the
/// controller says why, also when the restarted plant's first sample is outside the contract.
/// (The restarted plant's first 30 states went unanswered as repeats.)
#[test]
fn a_plant_restarted_with_the_same_run_id_is_answered_and_a_seq_that_goes_back_is_named() {
    let dir = TempDir::new("sameid");
    let prefix = unique_prefix("sid");
    let _domain = runtime::ipc::ScratchDomain::new(&prefix);
    let mut ctl = Proc::spawn_with_stderr_file("controller", controller_cmd(&prefix, &dir.join("c"), &["--state-timeout-s", "30"]), &dir.join("controller.stderr"));
    let run = new_run_id();
    let z = [4.0, 2.0, -1.047, 0.0, 0.0];
    let answer = |ep: &mut PlantEndpoint, seq: u64| wait_answer(ep, run, Some(seq));
    {
        let mut first = PlantEndpoint::new(&IpcConfig::new(&prefix).unwrap()).unwrap();
        assert!(first.wait_for_controller(Duration::from_secs(60)).unwrap(), "controller never appeared");
        for k in 0..5 {
            first.publish_state(&StateSample::new(run, k, k as f64 * 0.1, z, state_flags::LOCKSTEP)).unwrap();
            assert!(answer(&mut first, k), "first plant, state {k} unanswered");
        }
    } // the first plant's endpoint is gone (a clean stop; a kill is found by the dead-node scan)
    let mut second = PlantEndpoint::new(&IpcConfig::new(&prefix).unwrap()).unwrap();
    assert!(second.wait_for_controller(Duration::from_secs(60)).unwrap());
    // its first sample is outside the contract (another version): refused, and it must not
    // make the restarted plant pass for the old one
    let mut foreign = StateSample::new(run, 100, 10.0, z, state_flags::LOCKSTEP);
    foreign.contract_version += 1;
    second.publish_state(&foreign).unwrap();
    // answered open loop (a rejected state): taken before the next one replaces it
    assert!(answer(&mut second, 100), "the sample outside the contract was not answered");
    for k in 0..3 {
        second.publish_state(&StateSample::new(run, k, k as f64 * 0.1, z, state_flags::LOCKSTEP)).unwrap();
        assert!(answer(&mut second, k), "the restarted plant's state {k} (same run id) was not answered");
    }
    // the live plant's seq goes back: not answered, and said
    second.publish_state(&StateSample::new(run, 1, 0.1, z, state_flags::LOCKSTEP)).unwrap();
    // not answered: the controller says so, and only then comes the final sample (which would
    // replace it in the newest-wins buffer)
    ctl.wait_for_stderr("not answering state 1", Duration::from_secs(60));
    second.publish_state(&StateSample::new(run, 3, 0.3, z, state_flags::LOCKSTEP | state_flags::FINAL)).unwrap();
    let out = ctl.finish();
    drop(second);
    expect_success("controller", &out);
    let s = read_json(&dir.join("c/summary.json"));
    assert_eq!(u64_at(&s, "/answered"), 8, "{s}");
    let err = stderr(&out);
    assert!(err.contains("not answering state 1") && err.contains("went back"), "{err}");
}

/// A prefix whose Unix socket paths would not fit is refused at validation, naming --prefix
/// and the limit. (At 202efe5 53-64 characters passed and failed at run time, exit 1.)
#[test]
fn a_prefix_too_long_for_the_socket_paths_is_bad_input() {
    let dir = TempDir::new("longpfx");
    let long = format!("p{}", "x".repeat(48));
    for (what, cmd) in [("plant", plant_cmd(&long, &dir.join("p"), &[])), ("controller", controller_cmd(&long, &dir.join("c"), &[]))] {
        let out = run(what, cmd);
        expect_exit(what, &out, 2, &["--prefix", "longest usable prefix"]);
    }
}

/// Values that would make a run meaningless are refused under the key the user wrote; the
/// plant checks its own state every period and a non-finite one ends the run with exit 1. A
/// record to resume from must be plausible and must not be the file the run replaces.
/// (At 202efe5 mass 1e-308 ran to exit 0 with a NaN state, and period_s = 1e308 was refused
/// as --lockstep-watchdog-s.)
#[test]
fn implausible_values_and_doctored_rows_to_resume_from_are_refused_naming_the_key() {
    let dir = TempDir::new("implausible");
    let cases = [
        ("[robot]\nmass_kg = 1e-308\n", "robot.mass_kg"),
        ("[robot]\nwheel_radius_m = 5e-324\n", "robot.wheel_radius_m"),
        ("[simulation]\nperiod_s = 1e-300\n", "simulation.period_s"),
        ("[simulation]\nperiod_s = 1e308\n", "simulation.period_s"),
        ("[simulation]\ninitial_state = [4.0, 2.0, -1.0, 1e300, 0.0]\n", "simulation.initial_state[3]"),
        ("[limits]\nu_max = 1e308\n", "limits.u_max"),
        ("[safety]\nstale_after_ms = 1e-300\n", "safety.stale_after_ms"),
        ("[reference.circle]\nradius_m = 1e300\n", "reference.circle.radius_m"),
        ("[weights]\nq1 = [[1e308,0,0,0,0],[0,1e308,0,0,0],[0,0,1e308,0,0],[0,0,0,1e308,0],[0,0,0,0,1e308]]\n", "weights.q1"),
    ];
    for (i, (toml, key)) in cases.iter().enumerate() {
        let cfg = write(&dir, &format!("c{i}.toml"), toml);
        for bin in ["plant", "controller", "rehearse"] {
            let mut c = command(bin);
            if bin == "controller" {
                c.arg("run");
            }
            c.arg("--prefix").arg(unique_prefix("imp")).arg("--out").arg(dir.join(bin)).arg("--config").arg(&cfg);
            let out = run(bin, c);
            expect_exit(&format!("{bin} with {toml}"), &out, 2, &[key]);
        }
    }
    // a doctored record to resume from: a state that would overflow in one period, a period
    // beyond the run (u64::MAX wrapped to 0 before), a time that is not its period's; refused
    // before the plant starts (the integrator's own defence is tested in plant/tests/loop_ipc.rs)
    let header = plant::log::PLANT_CSV_HEADER;
    for (i, (seq, t, v, words)) in [
        ("0", "0.000000", "1.7e308", "outside the safety envelope"),
        ("18446744073709551615", "0.000000", "0e0", "not one of this run's"),
        ("9", "55.5", "0e0", "plant time 55.5"),
    ]
    .into_iter()
    .enumerate()
    {
        // the first 18 columns as the plant writes them, the later ones (names) left empty
        let line = format!("{seq},{t},1e0,2e0,0e0,{v},0e0,4e0,0e0,0,ok,,,16,0,0,,1");
        let mut row: Vec<&str> = line.split(',').collect();
        row.resize(header.split(',').count(), "");
        let rec = write(&dir, &format!("plant{i}.csv"), &format!("{header}\n{}\n", row.join(",")));
        let t0 = std::time::Instant::now();
        let out = run("plant", plant_cmd(&unique_prefix("res"), &dir.join(format!("dp{i}")), &["--resume-from", rec.to_str().unwrap()]));
        expect_exit(&format!("plant --resume-from a row with seq {seq}, t {t}, v {v}"), &out, 2, &["--resume-from", words]);
        assert!(t0.elapsed() < std::time::Duration::from_secs(1), "took {:?}", t0.elapsed());
    }
    // the record this run would replace as it starts (also through a link): refused, kept
    let own = dir.join("own");
    std::fs::create_dir_all(&own).unwrap();
    let line = "5,0.500000,1e0,2e0,0e0,0e0,0e0,4e0,0e0,0,ok,,,16,0,0,,1";
    let mut row: Vec<&str> = line.split(',').collect();
    row.resize(header.split(',').count(), "");
    let record = format!("{header}\n{}\n", row.join(","));
    let rec = own.join("plant.csv");
    std::fs::write(&rec, &record).unwrap();
    std::os::unix::fs::symlink(&rec, own.join("link.csv")).unwrap();
    for given in [rec.clone(), own.join("link.csv")] {
        let out = run("plant", plant_cmd(&unique_prefix("own"), &own, &["--resume-from", given.to_str().unwrap(), "--controller-timeout-s", "1"]));
        expect_exit(&format!("plant --resume-from {} --out {}", given.display(), own.display()), &out, 2, &["--resume-from", "own output"]);
        assert_eq!(std::fs::read_to_string(&rec).unwrap(), record, "the record to resume from was changed");
    }
}

/// An interrupted run is told apart from a completed one on both sides: the plant exits with
/// the shell's code for the signal, its final sample says ABORTED, and the controller ends
/// `plant_aborted` with exit 4 instead of "Completed", 0.
#[test]
fn an_interrupted_plant_is_not_a_completed_run_for_the_controller() {
    let dir = TempDir::new("abort");
    for (sig, code) in [(libc::SIGINT, 130), (libc::SIGTERM, 143)] {
        let prefix = unique_prefix("abt");
        let (pout, cout) = (dir.join(format!("p{sig}")), dir.join(format!("c{sig}")));
        let ctl = Proc::spawn("controller", controller_cmd(&prefix, &cout, &[]));
        let plant = Proc::spawn("plant", plant_cmd(&prefix, &pout, &["--mode", "realtime", "--time-scale", "5", "--duration", "60", "--controller-timeout-s", "120"]));
        wait_for_rows(&pout.join("plant.csv"), 10, &plant);
        plant.signal(sig);
        let (po, co) = (plant.finish(), ctl.finish());
        assert_eq!(po.status.code(), Some(code), "plant: {}", stderr(&po));
        assert_eq!(co.status.code(), Some(4), "controller: {}", stderr(&co));
        let s = read_json(&cout.join("summary.json"));
        assert_eq!(s["outcome"], "plant_aborted", "{s}");
        let p = Csv::read(&pout.join("plant.csv"));
        let flags: u32 = p.rows.last().unwrap()[p.col("flags")].parse().unwrap();
        assert_ne!(flags & state_flags::ABORTED, 0, "the final sample says ABORTED");
    }
}

/// A signal ends the plant within a second even when its controller hangs (SIGSTOP): the plant
/// waits a bounded time for the final sample's answer, records the row as `final_missing`,
/// writes its outputs and exits 130 / 143.
#[test]
fn a_signal_ends_the_plant_within_a_second_when_its_controller_hangs() {
    let dir = TempDir::new("hungstop");
    for (mode, sig, code) in [("realtime", libc::SIGTERM, 143), ("lockstep", libc::SIGINT, 130)] {
        let prefix = unique_prefix("hs");
        let (pout, cout) = (dir.join(format!("p-{mode}")), dir.join(format!("c-{mode}")));
        let ctl = Proc::spawn("controller", controller_cmd(&prefix, &cout, &[]));
        let plant = Proc::spawn("plant", plant_cmd(&prefix, &pout, &["--mode", mode, "--duration", "600", "--controller-timeout-s", "120", "--lockstep-watchdog-s", "120"]));
        wait_for_rows(&pout.join("plant.csv"), 10, &plant);
        ctl.signal(libc::SIGSTOP);
        let t0 = Instant::now();
        plant.signal(sig);
        let po = plant.finish();
        let took = t0.elapsed();
        ctl.signal(libc::SIGCONT);
        ctl.signal(libc::SIGTERM);
        let _ = ctl.finish();
        assert_eq!(po.status.code(), Some(code), "{mode}: {}", stderr(&po));
        assert!(took < Duration::from_secs(1), "{mode}: the plant took {took:?} to end on the signal");
        eprintln!("{mode}: the plant ended {took:?} after the signal, its controller stopped");
        let p = Csv::read(&pout.join("plant.csv"));
        let last = p.rows.last().unwrap();
        assert_eq!(last[p.col("torque")], "final_missing", "{mode}: {last:?}");
        let flags: u32 = last[p.col("flags")].parse().unwrap();
        assert_ne!(flags & state_flags::ABORTED, 0, "{mode}: the final sample says ABORTED");
        let s = read_json(&pout.join("summary.json"));
        assert_eq!(s["final_answered"], false, "{mode}: {s}");
    }
}

/// SIGINT or SIGTERM ends `controller offline`, `campaign` and `bench` at their next step or
/// phase with exit 128 + n, and what they leave is consistent: whole rows of the steps and runs
/// that ran, a summary of the finished work only (never an earlier run's), no figures; what an
/// earlier run wrote and this one did not reach stays byte for byte. (They had no handler: a
/// signal killed them between a new CSV and an earlier run's summary and figures.)
#[test]
fn a_signal_ends_offline_campaign_and_bench_keeping_whole_rows_and_a_summary_of_what_ran() {
    let dir = TempDir::new("stopcmds");
    let whole_rows = |path: &Path| {
        let text = std::fs::read_to_string(path).unwrap();
        assert!(text.ends_with('\n'), "{}: a cut last row", path.display());
        let mut lines = text.lines();
        let fields = lines.next().unwrap().split(',').count();
        let rows: Vec<&str> = lines.collect();
        assert!(rows.iter().all(|r| r.split(',').count() == fields), "{}: a row of another width", path.display());
        rows.len()
    };
    let stop = |p: Proc, sig: i32, limit: Duration| -> Output {
        let t0 = Instant::now();
        p.signal(sig);
        let o = p.finish();
        assert!(t0.elapsed() < limit, "{}: {:?} to end on signal {sig}", stderr(&o), t0.elapsed());
        o
    };

    // offline: an earlier complete run in the same --out, then one stopped in its first case
    let off = dir.join("offline");
    let mut c = command("controller");
    c.args(["offline", "--solver", "ipm", "--duration", "1", "--quiet", "--out"]).arg(&off);
    expect_success("controller offline", &run("controller offline", c));
    let second_case = off.join("m1.250_i1.250/trajectory.csv");
    let earlier = std::fs::read(&second_case).unwrap();
    let mut c = command("controller");
    c.args(["offline", "--solver", "ipm", "--duration", "5000", "--quiet", "--out"]).arg(&off);
    let p = Proc::spawn("controller offline", c);
    let first_case = off.join("m1.000_i1.000/trajectory.csv");
    // the earlier run's first case had 11 lines: more is this run
    wait_for_rows(&first_case, 20, &p);
    let o = stop(p, libc::SIGTERM, Duration::from_secs(1));
    expect_exit("controller offline", &o, 143, &["stopped by a signal", "0 finished case"]);
    assert!(whole_rows(&first_case) >= 20);
    assert_eq!(read_json(&off.join("summary.json"))["cases"].as_array().map(Vec::len), Some(0), "the summary lists the finished cases only");
    assert_eq!(std::fs::read(&second_case).unwrap(), earlier, "a case the run did not reach is left as it was");

    // campaign: the runs that finished are in both tables and in campaign.json, no figures
    let camp = dir.join("campaign");
    let mut c = command("controller");
    c.args(["campaign", "--runs", "5000", "--quiet", "--out"]).arg(&camp);
    let p = Proc::spawn("controller campaign", c);
    wait_for_rows(&camp.join("campaign.csv"), 1, &p);
    let o = stop(p, libc::SIGINT, Duration::from_secs(1));
    expect_exit("controller campaign", &o, 130, &[]);
    let rows = whole_rows(&camp.join("campaign.csv"));
    assert_eq!(whole_rows(&camp.join("solver_times.csv")), rows);
    let j = read_json(&camp.join("campaign.json"));
    assert_eq!((j["runs"].as_u64(), j["stopped_by_signal"].as_i64()), (Some(rows as u64), Some(i64::from(libc::SIGINT))), "{j}");
    assert!(rows >= 32 && rows < 5000, "{rows} runs");
    assert_eq!(j["files"].as_array().map(Vec::len), Some(3), "{j}");
    assert!(!camp.join("margin_map.png").exists(), "figures of a stopped campaign");

    // bench: stopped in a phase, it writes nothing, and its earlier bench.json stays
    let bench = dir.join("bench");
    std::fs::create_dir_all(&bench).unwrap();
    std::fs::write(bench.join("bench.json"), "an earlier bench\n").unwrap();
    let mut c = command("controller");
    c.args(["bench", "--solvers", "ipm", "--out"]).arg(&bench);
    let mut p = Proc::spawn_with_stderr_file("controller bench", c, &dir.join("bench.log"));
    p.wait_for_stderr("bench: online solve", Duration::from_secs(60));
    // a phase runs to its next check: the ellipsoid table's build (about 3 s) is the longest
    let o = stop(p, libc::SIGTERM, Duration::from_secs(10));
    expect_exit("controller bench", &o, 143, &["stopped by a signal"]);
    assert_eq!(std::fs::read_to_string(bench.join("bench.json")).unwrap(), "an earlier bench\n");
    assert!(!bench.join("bench.txt").exists());
}

/// Threads of process `pid` other than its main thread.
fn other_threads(pid: i32) -> Vec<i32> {
    let tasks = std::fs::read_dir(format!("/proc/{pid}/task")).unwrap();
    tasks.flatten().filter_map(|t| t.file_name().to_str()?.parse().ok()).filter(|&t| t != pid).collect()
}

/// `sig` to thread `tid` of process `pid` only (tgkill): a process-directed signal may be
/// taken by any thread that does not block it, and then no wait on the main thread sees EINTR.
fn signal_thread(pid: i32, tid: i32, sig: i32) {
    // SAFETY: tgkill with plain integer arguments.
    let rc = unsafe { libc::syscall(libc::SYS_tgkill, pid, tid, sig) };
    assert_eq!(rc, 0, "tgkill({pid}, {tid}): {}", std::io::Error::last_os_error());
}

/// `controller bench-echo` (blocking waits) on `prefix`, and this test's plant endpoint after
/// one answered round trip (the peer is set up and waiting for the next state).
fn answering_echo_peer(prefix: &str) -> (Proc, PlantEndpoint) {
    let mut c = command("controller");
    c.args(["bench-echo", "--prefix", prefix, "--wait", "block"]);
    let echo = Proc::spawn("controller bench-echo", c);
    let mut ep = PlantEndpoint::new(&IpcConfig::new(prefix).unwrap()).unwrap();
    assert!(ep.wait_for_controller(Duration::from_secs(60)).unwrap(), "the echo peer never appeared");
    let run = new_run_id();
    ep.publish_state(&StateSample::new(run, 0, 0.0, [0.0; 5], 0)).unwrap();
    assert!(wait_answer(&mut ep, run, Some(0)), "the echo peer did not answer");
    (echo, ep)
}

/// A stop ends `controller bench-echo`'s blocking wait at once however it arrives: a SIGTERM
/// taken by one of its other threads (its main thread waits in ppoll and sees no EINTR), and
/// the same holds for one that lands after an answer and before the next wait (how the bench
/// ends its peer): the wait polls the stop eventfd.
#[test]
fn a_stop_taken_by_another_thread_ends_bench_echo_at_once() {
    let prefix = unique_prefix("bes");
    let _domain = runtime::ipc::ScratchDomain::new(&prefix);
    let (echo, _ep) = answering_echo_peer(&prefix);
    let others = other_threads(echo.pid());
    assert!(!others.is_empty(), "bench-echo has no thread besides its main one");
    let t0 = Instant::now();
    signal_thread(echo.pid(), others[others.len() - 1], libc::SIGTERM);
    let o = echo.finish();
    let took = t0.elapsed();
    assert_eq!(o.status.code(), Some(0), "bench-echo on SIGTERM: {}", stderr(&o));
    assert!(took < Duration::from_secs(1), "bench-echo took {took:?} to end");
}

/// A plant (`args`) against this test's controller endpoint: `into_the_wait` brings it to the
/// wait under test, then one of its threads other than the main one takes a SIGTERM. It must
/// end within 3 s (its final sample's 0.5 s wait for an answer included), exit 143, with the
/// summary of an interrupted run written.
fn plant_stops_at_once_on_a_stop_taken_by_another_thread(tag: &str, args: &[&str], into_the_wait: impl FnOnce(&mut runtime::ipc::ControllerEndpoint)) {
    let dir = TempDir::new(tag);
    let prefix = unique_prefix(tag);
    let _domain = runtime::ipc::ScratchDomain::new(&prefix);
    let mut ctl = runtime::ipc::ControllerEndpoint::new(&IpcConfig::new(&prefix).unwrap()).unwrap();
    let plant = Proc::spawn("plant", plant_cmd(&prefix, &dir.join("p"), args));
    into_the_wait(&mut ctl);
    let others = other_threads(plant.pid());
    assert!(!others.is_empty(), "the plant has no thread besides its main one");
    let t0 = Instant::now();
    signal_thread(plant.pid(), others[others.len() - 1], libc::SIGTERM);
    let o = plant.finish();
    let took = t0.elapsed();
    assert_eq!(o.status.code(), Some(143), "plant on SIGTERM: {}", stderr(&o));
    assert!(took < Duration::from_secs(3), "the plant took {took:?} to end");
    let s = read_json(&dir.join("p/summary.json"));
    assert_eq!(s["outcome"], "interrupted", "{s}");
}

/// The same for the plant waiting for a torque in lockstep (a controller that has not answered
/// yet, a 60 s lockstep watchdog).
#[test]
fn a_stop_taken_by_another_thread_ends_the_plants_torque_wait_at_once() {
    plant_stops_at_once_on_a_stop_taken_by_another_thread("pst", &["--mode", "lockstep", "--lockstep-watchdog-s", "60"], |ctl| {
        // its first state: the plant now waits for the answer, which never comes
        match ctl.wait_state(Duration::from_secs(60)).unwrap() {
            runtime::ipc::WaitResult::Received(s) => assert_eq!(s.seq, 0),
            other => panic!("waiting for the plant's first state: {other:?}"),
        }
    });
}

/// And for the realtime plant between periods (time scale 0.02: 5 s until its first period):
/// the sleep ends within its last 2 ms stretch (`plant::schedule::sleep_until` waits on the
/// stop eventfd until then).
#[test]
fn a_stop_taken_by_another_thread_ends_the_realtime_plants_sleep_at_once() {
    plant_stops_at_once_on_a_stop_taken_by_another_thread("psl", &["--mode", "realtime", "--time-scale", "0.02", "--duration", "100"], |ctl| {
        assert!(ctl.wait_for_plant(Duration::from_secs(60)).unwrap(), "the plant never appeared");
        // its set-up after the endpoint takes milliseconds; should the signal still come
        // before the sleep, the loop's look at the stop flag ends it just as soon
        std::thread::sleep(Duration::from_millis(300));
    });
}

/// `controller bench` with its round trips (iceoryx2 bare, with the recorder and with
/// `--listen`, and a Unix socket) leaves no file of its prefixes, in /dev/shm or under the
/// iceoryx2 root, and no peer process: each peer ends on SIGTERM and drops its ports and
/// services. (SIGKILLed peers left their services' segments in /dev/shm, 4 to 11 a run.)
#[test]
fn bench_round_trips_leave_no_segment_and_no_peer() {
    // the echo peer: SIGTERM ends it at once with exit 0, having dropped its ports
    let prefix = unique_prefix("bre");
    let _domain = runtime::ipc::ScratchDomain::new(&prefix);
    {
        let (echo, _ep) = answering_echo_peer(&prefix);
        let t0 = Instant::now();
        echo.signal(libc::SIGTERM);
        let o = echo.finish();
        assert_eq!(o.status.code(), Some(0), "bench-echo on SIGTERM: {}", stderr(&o));
        assert!(t0.elapsed() < Duration::from_secs(1), "bench-echo took {:?} to end", t0.elapsed());
    }
    // run on its own, the last process of its prefix, it removes its management segment
    let alone = unique_prefix("bea");
    let mut c = command("controller");
    c.args(["bench-echo", "--prefix", &alone, "--wait", "block"]);
    let echo = Proc::spawn("controller bench-echo", c);
    wait_for_segment(&alone, |m| m.len() > 0);
    echo.signal(libc::SIGTERM);
    assert_eq!(echo.finish().status.code(), Some(0));
    assert_eq!(segment_of(&alone), None, "a bench-echo on its own left its management segment");

    let dir = TempDir::new("benchrt");
    let out = dir.join("bench");
    let mut c = command("controller");
    c.args(["bench", "--states", "1", "--round-trips", "12", "--solvers", "ipm", "--quiet", "--out"]).arg(&out);
    let bench = Proc::spawn("controller bench", c);
    let tag = format!("bench{}x", bench.pid());
    let o = bench.finish();
    expect_success("controller bench", &o);
    let root = runtime::iox_domain::default_root();
    let mut left: Vec<PathBuf> = testkit::files_under(&root).into_iter().filter(|p| p.to_string_lossy().contains(&tag)).collect();
    left.extend(std::fs::read_dir("/dev/shm").unwrap().flatten().map(|e| e.path()).filter(|p| p.to_string_lossy().contains(&tag)));
    // its scratch recordings, ready files and sockets
    left.extend(std::fs::read_dir(std::env::temp_dir()).unwrap().flatten().map(|e| e.path()).filter(|p| p.to_string_lossy().contains(&tag)));
    assert!(left.is_empty(), "the bench left {left:?}");
    let peers: Vec<String> = std::fs::read_dir("/proc")
        .unwrap()
        .flatten()
        .filter_map(|e| std::fs::read(e.path().join("cmdline")).ok())
        .map(|c| String::from_utf8_lossy(&c).replace('\0', " "))
        .filter(|c| c.contains(&tag))
        .collect();
    assert!(peers.is_empty(), "peers outlived the bench: {peers:?}");
    let b = read_json(&out.join("bench.json"));
    let rows: Vec<(String, String, u64)> = b["round_trip_us"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| (r["transport"].as_str().unwrap().to_string(), r["wait"].as_str().unwrap().to_string(), r["n"].as_u64().unwrap()))
        .collect();
    for (transport, wait) in [("iceoryx2", "spin"), ("iceoryx2+rec", "spin"), ("iox2+rec lstn", "spin"), ("unix-stream", "spin"), ("iceoryx2", "block"), ("iox2 1kHz", "block"), ("iox2+lstn 1kHz", "block"), ("unix 1kHz", "block")] {
        assert!(rows.iter().any(|r| r.0 == transport && r.1 == wait && r.2 >= 12), "no {transport} / {wait} row of 12 samples: {rows:?}");
    }
}

/// What `kill -9` during start-up leaves in the prefix's iceoryx2 domain (a dead node without
/// its details, a node without a monitor, a service definition "hanging in creation") is
/// removed by the next run: afterwards no file of the prefix is left, under the root or in
/// /dev/shm. (At 202efe5 such entries stayed for ever and kept the management segment alive.)
#[test]
fn what_a_kill_during_start_up_leaves_is_cleaned_by_the_next_run() {
    let dir = TempDir::new("startkill");
    let prefix = unique_prefix("sk");
    let iox = shared::contract::iceoryx2_prefix(&prefix);
    let root = runtime::iox_domain::default_root();
    let files_of_prefix = || -> Vec<PathBuf> {
        let mut v: Vec<PathBuf> = testkit::files_under(&root).into_iter().filter(|p| p.to_string_lossy().contains(&iox)).collect();
        v.extend(std::fs::read_dir("/dev/shm").into_iter().flatten().filter_map(Result::ok).map(|e| e.path()).filter(|p| p.to_string_lossy().contains(&iox)));
        v
    };
    // kills at random points of the start-up (varied by the loop index, not by luck: the
    // assertion below holds whatever each kill left)
    for i in 0..30u64 {
        let mut p = Proc::spawn("plant", plant_cmd(&prefix, &dir.join("p"), &["--controller-timeout-s", "5"]));
        std::thread::sleep(Duration::from_micros(300 * (i % 15)));
        p.signal(libc::SIGKILL);
        let _ = p.child.take().map(|mut c| c.wait());
    }
    // and one made by hand: a dead node that lost its details (as a kill during the clean-up
    // of a dead node leaves it; iceoryx2 alone would look for it in its default domain)
    let mut p = Proc::spawn("plant", plant_cmd(&prefix, &dir.join("p"), &["--controller-timeout-s", "5"]));
    // its node exists (details and all) before the kill
    let t0 = Instant::now();
    while !testkit::files_under(&root.join("nodes")).iter().any(|f| f.file_name().is_some_and(|n| n.to_string_lossy().starts_with(&iox) && n.to_string_lossy().ends_with("node.details"))) {
        assert!(t0.elapsed() < Duration::from_secs(20), "the plant made no node");
        std::thread::sleep(Duration::from_millis(10));
    }
    p.signal(libc::SIGKILL);
    let _ = p.child.take().map(|mut c| c.wait());
    for f in testkit::files_under(&root.join("nodes")) {
        let n = f.file_name().unwrap().to_string_lossy().into_owned();
        if n.starts_with(&iox) && n.ends_with("node.details") {
            std::fs::remove_file(&f).unwrap();
        }
    }
    assert!(!files_of_prefix().is_empty(), "the kills left nothing to clean");
    // the next run works and leaves nothing behind
    let mut c = command("rehearse");
    c.arg("--prefix").arg(&prefix).arg("--out").arg(dir.join("r")).args(["--no-plots", "--solver", "ipm", "--duration", "1"]);
    expect_success("rehearse", &run("rehearse", c));
    assert_eq!(files_of_prefix(), Vec::<PathBuf>::new());
}

/// The path of a prefix's management segment in /dev/shm (iceoryx2 hashes part of its name):
/// a plant makes it and is stopped, and its end removes it, so the path is free for a test to
/// put a file there.
fn management_segment(dir: &TempDir, prefix: &str) -> PathBuf {
    let plant = Proc::spawn("plant", plant_cmd(prefix, &dir.join("segment-maker"), &["--controller-timeout-s", "60"]));
    let seg = wait_for_segment(prefix, |m| m.len() > 0);
    plant.signal(libc::SIGTERM);
    let out = plant.finish();
    assert_eq!(out.status.code(), Some(143), "{}", stderr(&out));
    assert!(segment_of(prefix).is_none(), "the plant's end left its management segment: {}", seg.display());
    seg
}

/// The management segment of a run's prefix in `/dev/shm`, if there is one.
fn segment_of(prefix: &str) -> Option<PathBuf> {
    let iox = shared::contract::iceoryx2_prefix(prefix);
    std::fs::read_dir("/dev/shm").unwrap().filter_map(Result::ok).map(|e| e.path()).find(|p| {
        let n = p.to_string_lossy();
        n.contains(&iox) && n.ends_with(".global_mgmt")
    })
}

/// Waits (at most 20 s) for the prefix's management segment to exist and be `ready`.
fn wait_for_segment(prefix: &str, ready: impl Fn(&std::fs::Metadata) -> bool) -> PathBuf {
    let t = Instant::now();
    loop {
        if let Some(p) = segment_of(prefix).filter(|p| std::fs::metadata(p).is_ok_and(|m| ready(&m))) {
            return p;
        }
        assert!(t.elapsed() < Duration::from_secs(20), "the plant made no management segment");
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// A management segment left empty by a process killed between creating and sizing it (which
/// iceoryx2 0.10 waits on for ever when it creates a node) is removed once it is old enough:
/// the next process of the prefix starts, and ends as it should.
#[test]
fn an_empty_management_segment_left_by_a_kill_does_not_hang_the_next_process() {
    let dir = TempDir::new("emptyseg");
    let prefix = unique_prefix("es");
    let seg = management_segment(&dir, &prefix);
    // as a kill right after shm_open leaves it: there, but of size 0
    std::fs::File::create(&seg).unwrap();
    assert_eq!(std::fs::metadata(&seg).unwrap().len(), 0);
    let t = Instant::now();
    let out = run("plant", plant_cmd(&prefix, &dir.join("p2"), &["--controller-timeout-s", "0.2"]));
    assert_eq!(out.status.code(), Some(3), "{}", stderr(&out));
    // the removal waits for the segment to age (1 s), then the plant waits 0.2 s for a controller
    assert!(t.elapsed() < Duration::from_secs(10), "the plant took {:?}", t.elapsed());
    let _ = std::fs::remove_file(&seg);
}

/// The same segment left *while* a process starts (a second process of the prefix killed while
/// the first one makes its node): the starting process removes it once it is old enough, or
/// once it has watched it that long, and ends as it should. The segment is made at a range of
/// moments after the spawn, before, inside and after that window.
#[test]
fn an_empty_management_segment_made_during_start_up_does_not_hang_it() {
    const LIMIT: Duration = Duration::from_secs(20);
    let dir = TempDir::new("emptysegrace");
    let prefix = unique_prefix("er");
    let seg = management_segment(&dir, &prefix);
    for delay_ms in (0..=16).step_by(2) {
        let _ = std::fs::remove_file(&seg);
        let mut plant = Proc::spawn("plant", plant_cmd(&prefix, &dir.join(format!("p{delay_ms}")), &["--controller-timeout-s", "0.2"]));
        let t = Instant::now();
        std::thread::sleep(Duration::from_millis(delay_ms));
        // as a kill right after shm_open leaves it; refused if the plant made its own already.
        // Every other one with a time stamp an hour ahead: it must not need to age by its clock
        if let Ok(f) = std::fs::OpenOptions::new().write(true).create_new(true).open(&seg) {
            if delay_ms % 4 == 2 {
                f.set_modified(std::time::SystemTime::now() + Duration::from_secs(3600)).unwrap();
            }
        }
        let child = plant.child.as_mut().unwrap();
        while child.try_wait().unwrap().is_none() {
            assert!(t.elapsed() < LIMIT, "the plant still runs {LIMIT:?} after an empty segment appeared {delay_ms} ms after its start");
            std::thread::sleep(Duration::from_millis(20));
        }
        // exited: finish only collects its output
        let out = plant.finish();
        assert_eq!(out.status.code(), Some(3), "segment after {delay_ms} ms: {}", stderr(&out));
    }
    let _ = std::fs::remove_file(&seg);
}

/// A management segment that stays unopenable while a node of the prefix lives (here: left in
/// iceoryx2's "being initialised" mode, 0200, under a running plant) cannot be repaired by a
/// newcomer: its node creation gives up after a bounded time naming the segment (exit 1), and
/// a SIGTERM while it retries ends it at once with 143.
#[test]
fn an_unopenable_management_segment_under_a_live_node_is_named_and_a_signal_ends_the_wait() {
    let dir = TempDir::new("lockedseg");
    let prefix = unique_prefix("ls");
    let plant = Proc::spawn("plant", plant_cmd(&prefix, &dir.join("p"), &["--controller-timeout-s", "120"]));
    // sized and narrowed to 0600: the plant's node is made
    let seg = wait_for_segment(&prefix, |m| m.len() > 0 && m.permissions().mode() & 0o777 == 0o600);
    std::fs::set_permissions(&seg, std::fs::Permissions::from_mode(0o200)).unwrap();
    let recorder = || {
        let mut c = command("recorder");
        c.args(["--prefix", &prefix, "--hz", "--duration-s", "1"]);
        c
    };
    // signalled while it retries
    let r = Proc::spawn("recorder", recorder());
    std::thread::sleep(Duration::from_millis(2500));
    let t = Instant::now();
    r.signal(libc::SIGTERM);
    let out = r.finish();
    assert_eq!(out.status.code(), Some(143), "{}", stderr(&out));
    assert!(t.elapsed() < Duration::from_secs(3), "the recorder took {:?} to stop", t.elapsed());
    // left alone: gives up, naming the segment
    let t = Instant::now();
    let out = run("recorder", recorder());
    let waited = t.elapsed();
    expect_exit("recorder", &out, 1, &["create node", &seg.display().to_string(), "mode 0200"]);
    assert!(waited < Duration::from_secs(20), "the recorder gave up after {waited:?}");
    // the live run was not disturbed
    std::fs::set_permissions(&seg, std::fs::Permissions::from_mode(0o600)).unwrap();
    plant.signal(libc::SIGTERM);
    let out = plant.finish();
    assert_eq!(out.status.code(), Some(143), "{}", stderr(&out));
}

/// Something other than a file in the management segment's place, with no process of the
/// prefix alive: a directory (not this tool's to remove) is refused within seconds naming its
/// path and kind (exit 1); a FIFO (size 0, like a segment left empty) is removed as one and
/// the process starts.
#[test]
fn a_directory_or_fifo_in_the_management_segments_place_is_named_or_removed() {
    use std::os::unix::ffi::OsStrExt;
    let dir = TempDir::new("dirseg");
    let prefix = unique_prefix("ds");
    let seg = management_segment(&dir, &prefix);
    std::fs::create_dir(&seg).unwrap();
    let t = Instant::now();
    let out = run("plant", plant_cmd(&prefix, &dir.join("p1"), &["--controller-timeout-s", "0.2"]));
    let waited = t.elapsed();
    std::fs::remove_dir(&seg).unwrap();
    expect_exit("plant", &out, 1, &["create node", &seg.display().to_string(), "a directory, not a file", "no process of the prefix is alive"]);
    assert!(waited < Duration::from_secs(20), "the plant gave up after {waited:?}");
    let path = std::ffi::CString::new(seg.as_os_str().as_bytes()).unwrap();
    assert_eq!(unsafe { libc::mkfifo(path.as_ptr(), 0o600) }, 0, "mkfifo {}", seg.display());
    let out = run("plant", plant_cmd(&prefix, &dir.join("p2"), &["--controller-timeout-s", "0.2"]));
    let fifo_left = segment_of(&prefix);
    let _ = std::fs::remove_file(&seg);
    assert_eq!(out.status.code(), Some(3), "{}", stderr(&out));
    assert_eq!(fifo_left, None, "the FIFO or a segment was left");
}

/// The iceoryx2 root is per user and private; a root or shared-memory file another user
/// could control is refused naming the option (exit 2). Parts need root (to make a directory
/// and a file of another user); CI runs as root.
#[test]
fn a_root_or_segment_another_user_controls_is_refused() {
    let dir = TempDir::new("root");
    // the default root: this user's, 0700
    let out = run("plant", plant_cmd(&unique_prefix("rt"), &dir.join("p"), &["--controller-timeout-s", "0.2"]));
    assert_eq!(out.status.code(), Some(3), "{}", stderr(&out));
    let root = runtime::iox_domain::default_root();
    let m = std::fs::metadata(&root).unwrap();
    assert_eq!(m.permissions().mode() & 0o777, 0o700, "{}", root.display());
    // roots in short paths (a root's length limits the prefix: the sockets live in it)
    let short = |tag: &str| {
        let p = PathBuf::from(format!("/tmp/lmr{}{tag}", std::process::id()));
        let _ = std::fs::remove_dir_all(&p);
        p
    };
    struct Gone(Vec<PathBuf>);
    impl Drop for Gone {
        fn drop(&mut self) {
            for p in &self.0 {
                let _ = std::fs::remove_dir_all(p);
            }
        }
    }
    let (open, theirs) = (short("o"), short("t"));
    let _gone = Gone(vec![open.clone(), theirs.clone()]);
    // group/world writable
    std::fs::create_dir(&open).unwrap();
    std::fs::set_permissions(&open, std::fs::Permissions::from_mode(0o777)).unwrap();
    let out = run("plant", plant_cmd(&unique_prefix("rt"), &dir.join("p2"), &["--iceoryx2-root", open.to_str().unwrap()]));
    expect_exit("plant, world-writable root", &out, 2, &["--iceoryx2-root", "777"]);
    // SAFETY: geteuid has no preconditions.
    if unsafe { libc::geteuid() } != 0 {
        eprintln!("skipped the other-user parts: they need root");
        return;
    }
    let nobody = |p: &Path| {
        let c = std::ffi::CString::new(p.to_str().unwrap()).unwrap();
        // SAFETY: a valid path; uid/gid 65534 (nobody).
        assert_eq!(unsafe { libc::chown(c.as_ptr(), 65534, 65534) }, 0);
    };
    std::fs::create_dir(&theirs).unwrap();
    std::fs::set_permissions(&theirs, std::fs::Permissions::from_mode(0o700)).unwrap();
    nobody(&theirs);
    let out = run("controller", controller_cmd(&unique_prefix("rt"), &dir.join("c"), &["--iceoryx2-root", theirs.to_str().unwrap()]));
    expect_exit("controller, another user's root", &out, 2, &["--iceoryx2-root", "uid 65534"]);
    // the management segment of a prefix, made first by another user
    let prefix = unique_prefix("rt");
    // a 16-byte node counter as iceoryx2 makes it, owned by nobody, as if that user had
    // created it first
    let seg = management_segment(&dir, &prefix);
    std::fs::write(&seg, [0u8; 16]).unwrap();
    nobody(&seg);
    let out = run("plant", plant_cmd(&prefix, &dir.join("p4"), &["--controller-timeout-s", "0.2"]));
    let _ = std::fs::remove_file(&seg);
    expect_exit("plant, another user's management segment", &out, 2, &["--prefix", "uid 65534"]);
}

/// `cmd` started with SIGHUP's disposition `action` (SIG_DFL, or SIG_IGN as `nohup` sets it),
/// whatever this test process inherited (the suite itself may run under `nohup`).
fn with_sighup(mut cmd: Command, action: libc::sighandler_t) -> Command {
    use std::os::unix::process::CommandExt;
    // SAFETY: signal(2) between fork and exec is async-signal-safe
    unsafe {
        cmd.pre_exec(move || {
            libc::signal(libc::SIGHUP, action);
            Ok(())
        });
    }
    cmd
}

/// Waits for `child` (up to `limit`, then kills it and fails).
fn wait_limited(what: &str, child: &mut std::process::Child, limit: Duration) -> std::process::ExitStatus {
    let t0 = Instant::now();
    loop {
        if let Some(s) = child.try_wait().unwrap() {
            return s;
        }
        if t0.elapsed() > limit {
            let _ = child.kill();
            let _ = child.wait();
            panic!("{what} did not exit within {limit:?}");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// A pseudo-terminal (master, slave), both ends close-on-exec from their creation: a process
/// that inherited the master, this test's or another test's, would keep it from hanging up.
fn pseudo_terminal() -> (std::os::fd::OwnedFd, std::os::fd::OwnedFd) {
    use std::os::fd::{AsRawFd, FromRawFd, OwnedFd};
    use std::os::unix::fs::OpenOptionsExt;
    // SAFETY: posix_openpt with valid flags; the descriptor is owned once
    let master = unsafe { libc::posix_openpt(libc::O_RDWR | libc::O_NOCTTY | libc::O_CLOEXEC) };
    assert!(master >= 0, "posix_openpt: {}", std::io::Error::last_os_error());
    let master = unsafe { OwnedFd::from_raw_fd(master) };
    let mut name = [0 as libc::c_char; 128];
    // SAFETY: grantpt/unlockpt/ptsname_r on our own master with a buffer of the given size
    unsafe {
        assert!(libc::grantpt(master.as_raw_fd()) == 0 && libc::unlockpt(master.as_raw_fd()) == 0);
        assert_eq!(libc::ptsname_r(master.as_raw_fd(), name.as_mut_ptr(), name.len()), 0);
    }
    // SAFETY: ptsname_r wrote a NUL-terminated name into the buffer
    let name = unsafe { std::ffi::CStr::from_ptr(name.as_ptr()) }.to_str().unwrap().to_string();
    let slave: OwnedFd = std::fs::OpenOptions::new().read(true).write(true).custom_flags(libc::O_NOCTTY).open(&name).unwrap().into();
    (master, slave)
}

/// A long realtime rehearsal writing to a terminal, started with SIGHUP's disposition
/// `sighup`; once it runs, the terminal hangs up (every write to it fails with EIO from then
/// on) and `signal` comes (the kernel's order). Returns its exit status, how long it took to
/// stop, and its summary.
fn rehearsal_whose_terminal_hangs_up(dir: &TempDir, sighup: libc::sighandler_t, signal: i32) -> (std::process::ExitStatus, Duration, Value) {
    let (master, slave) = pseudo_terminal();
    let mut c = with_sighup(command("rehearse"), sighup);
    c.args(["--no-plots", "--solver", "ipm", "--prefix", &unique_prefix("hup"), "--mode", "realtime", "--duration", "600"]).arg("--out").arg(dir.join("run"));
    c.stdin(std::process::Stdio::null()).stdout(slave.try_clone().unwrap()).stderr(slave);
    let mut child = c.spawn().unwrap();
    testkit::wait_for_lines(&dir.join("run/controller/trajectory.csv"), 4, Duration::from_secs(120));
    drop(master);
    // SAFETY: kill on our own, not yet reaped child
    unsafe { libc::kill(child.id() as libc::pid_t, signal) };
    let t0 = Instant::now();
    let status = wait_limited("rehearse after its terminal hung up", &mut child, Duration::from_secs(60));
    let took = t0.elapsed();
    let summary = read_json(&dir.join("run/summary.json"));
    assert_outputs_parseable(&dir.join("run"));
    (status, took, summary)
}

/// The plant was stopped by the forwarded `code` (128 + signal); the controller too, or it
/// took the plant's ABORTED final, sent on that same stop, first (then it ended
/// `plant_aborted`, exit 4).
fn assert_both_stopped(s: &Value, code: i32) {
    assert_eq!((s["exit_codes"]["plant"].as_i64(), &s["outcomes"]["plant"]), (Some(code as i64), &Value::from("interrupted")), "{s}");
    let controller = (s["exit_codes"]["controller"].as_i64(), s["outcomes"]["controller"].as_str());
    assert!(matches!(controller, (Some(c), Some("interrupted")) if c == code as i64) || controller == (Some(4), Some("plant_aborted")), "{s}");
}

/// The ssh session of a long rehearsal drops: its terminal hangs up and SIGHUP comes. The
/// rehearsal stops as on SIGTERM, with its outputs written, its processes stopped the same
/// way, and exit 129; it used to die of the signal with no `summary.json` (and, with SIGHUP
/// handled but the terminal kept, exit 101: a panic writing to it).
#[test]
fn a_hangup_stops_a_rehearsal_with_its_outputs_written_although_its_terminal_is_gone() {
    let dir = TempDir::new("hangup");
    let (status, took, s) = rehearsal_whose_terminal_hangs_up(&dir, libc::SIG_DFL, libc::SIGHUP);
    assert_eq!(status.code(), Some(129), "{status:?}");
    assert!(took < Duration::from_secs(15), "stopping took {took:?}");
    assert_both_stopped(&s, 129);
}

/// SIGHUP ignored (`trap '' HUP`, or `nohup` with a terminal left as output), the session
/// drops, and later SIGTERM comes: the stop must not panic writing to the hung-up terminal
/// (it did: exit 101 with no `summary.json`); exit 143 with every output written.
#[test]
fn a_stop_after_an_ignored_hangup_does_not_write_to_the_dead_terminal() {
    let dir = TempDir::new("hupign");
    let (status, took, s) = rehearsal_whose_terminal_hangs_up(&dir, libc::SIG_IGN, libc::SIGTERM);
    assert_eq!(status.code(), Some(143), "{status:?}");
    assert!(took < Duration::from_secs(15), "stopping took {took:?}");
    assert_both_stopped(&s, 143);
}

/// Standard output and error into a pipe whose reader went away (`rehearse 2>&1 | head -1`):
/// every later message fails with EPIPE. That used to panic (exit 101, no `summary.json`, the
/// children stopped mid-run); now the messages are dropped, the run goes on, and a SIGTERM
/// stops it as usual, every output written. The same for `controller run` alone.
#[test]
fn a_log_pipe_whose_reader_went_away_loses_no_output() {
    use std::io::BufRead;
    let dir = TempDir::new("epipe");
    for bin in ["rehearse", "controller"] {
        let out = dir.join(bin);
        let mut c = match bin {
            "rehearse" => {
                let mut c = command("rehearse");
                c.args(["--no-plots", "--solver", "ipm", "--prefix", &unique_prefix("epp"), "--mode", "realtime", "--duration", "600"]).arg("--out").arg(&out);
                c
            }
            _ => controller_cmd(&unique_prefix("epp"), &out, &["--plant-timeout-s", "60"]),
        };
        let (reader, writer) = std::io::pipe().unwrap();
        c.stdout(writer.try_clone().unwrap()).stderr(writer);
        let mut child = c.spawn().unwrap();
        drop(c); // the parent's copies of the write end
        // `head -1`: one line, then the reader is gone
        let mut first = String::new();
        std::io::BufReader::new(reader).read_line(&mut first).unwrap();
        let marker = if bin == "rehearse" { out.join("controller/trajectory.csv") } else { out.join("trajectory.csv") };
        let rows = if bin == "rehearse" { 4 } else { 1 };
        let t0 = Instant::now();
        while std::fs::read_to_string(&marker).map_or(0, |t| t.lines().count()) < rows {
            // it used to die at its next message
            assert!(child.try_wait().unwrap().is_none(), "{bin} ended after its log reader went away (first line: {first:?})");
            assert!(t0.elapsed() < Duration::from_secs(120), "{} did not reach {rows} lines", marker.display());
            std::thread::sleep(Duration::from_millis(20));
        }
        std::thread::sleep(Duration::from_secs(1));
        assert!(child.try_wait().unwrap().is_none(), "{bin} ended after its log reader went away (first line: {first:?})");
        // SAFETY: kill on our own, not yet reaped child
        unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGTERM) };
        let status = wait_limited(&format!("{bin} after SIGTERM"), &mut child, Duration::from_secs(60));
        assert_eq!(status.code(), Some(143), "{bin}: {status:?}");
        let s = read_json(&out.join("summary.json"));
        if bin == "rehearse" {
            assert_both_stopped(&s, 143);
        } else {
            assert_eq!(s["outcome"], "interrupted", "{s}");
        }
        assert_outputs_parseable(&out);
    }
}

/// A process started with SIGHUP ignored (`nohup`) keeps it ignored: a controller waiting for
/// its plant outlives a SIGHUP; without `nohup` the SIGHUP stops it at once with 129.
#[test]
fn sighup_stops_a_controller_unless_it_was_started_under_nohup() {
    let dir = TempDir::new("nohup");
    let under_nohup = with_sighup(controller_cmd(&unique_prefix("nhp"), &dir.join("c1"), &["--plant-timeout-s", "60"]), libc::SIG_IGN);
    let ctl = Proc::spawn("controller under nohup", under_nohup);
    let plain = Proc::spawn("controller", with_sighup(controller_cmd(&unique_prefix("nhp"), &dir.join("c2"), &["--plant-timeout-s", "60"]), libc::SIG_DFL));
    // both are past their start-up (the handler installed) once their outputs exist
    for d in ["c1", "c2"] {
        testkit::wait_for_file(&dir.join(d).join("trajectory.csv"), Duration::from_secs(60));
    }
    ctl.signal(libc::SIGHUP);
    plain.signal(libc::SIGHUP);
    let t0 = Instant::now();
    let out = plain.finish();
    assert_eq!(out.status.code(), Some(129), "{}", stderr(&out));
    assert!(t0.elapsed() < PROMPTLY, "{:?}", t0.elapsed());
    // had the SIGHUP stopped it, it would have ended as the other did, long ago
    std::thread::sleep(Duration::from_millis(500));
    ctl.signal(libc::SIGTERM);
    let out = ctl.finish();
    assert_eq!(out.status.code(), Some(143), "the SIGHUP under nohup ended it: {}", stderr(&out));
}
