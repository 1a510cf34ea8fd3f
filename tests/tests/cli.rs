//! The command lines of every binary: `--help` lists the values of each enumerated option and
//! ends with the one exit-code list; the launcher refuses what it would forward before it
//! starts a process; options a role cannot know are not offered to it.

use std::path::Path;
use std::time::{Duration, Instant};

use runtime::cli::EXIT_CODES;
use shared::choice::{Choice, GainUpdate, HoldPolicy, LawKind, LoopMode, SolverKind, WaitStrategy};
use shared::config::{Formulation, ReferenceKind, VertexSet};
use testkit::{command, expect_exit, expect_success, read_json, run, unique_prefix, TempDir};

fn names<T: Choice>() -> Vec<&'static str> {
    T::ALL.iter().map(|c| c.name()).collect()
}

/// The part of a `--help` text that describes `option`: from its line to the next option's.
fn option_section<'a>(help: &'a str, option: &str) -> Option<Vec<&'a str>> {
    let is_option_line = |l: &str| {
        let t = l.trim_start();
        let indent = l.len() - t.len();
        indent <= 6 && (t.starts_with("--") || (t.starts_with('-') && t.get(2..4) == Some(", ")))
    };
    let lines: Vec<&str> = help.lines().collect();
    let names_option = |l: &str| l.split([' ', ',', '=', '<']).any(|w| w == option);
    let start = lines.iter().position(|l| is_option_line(l) && names_option(l))?;
    let end = lines[start + 1..].iter().position(|l| is_option_line(l)).map_or(lines.len(), |n| start + 1 + n);
    Some(lines[start..end].to_vec())
}

fn help_of(bin: &str, sub: &[&str]) -> String {
    let mut c = command(bin);
    c.args(sub).arg("--help");
    let out = run(bin, c);
    expect_success(&format!("{bin} {sub:?} --help"), &out);
    String::from_utf8(out.stdout).expect("--help is UTF-8")
}

#[test]
fn every_help_lists_the_values_of_each_enumerated_option_and_ends_with_the_exit_codes() {
    let config: Vec<(&str, Vec<&str>)> = vec![
        ("--formulation", names::<Formulation>()),
        ("--vertices", names::<VertexSet>()),
        ("--reference", names::<ReferenceKind>()),
    ];
    let law: Vec<(&str, Vec<&str>)> = vec![
        ("--law", names::<LawKind>()),
        ("--solver", names::<SolverKind>()),
        ("--gain-update", names::<GainUpdate>()),
    ];
    let faults = ("--fault", vec!["drop", "delay", "nan", "stall", "exit"]);
    let with = |base: &[Vec<(&'static str, Vec<&'static str>)>], extra: Vec<(&'static str, Vec<&'static str>)>| {
        base.iter().flatten().cloned().chain(extra).collect::<Vec<_>>()
    };
    let mut cases: Vec<(&str, Vec<&str>, Vec<(&str, Vec<&str>)>)> = vec![
        ("controller", vec!["offline"], with(&[config.clone(), law.clone()], vec![])),
        (
            "controller",
            vec!["run"],
            with(
                &[config.clone(), law.clone()],
                vec![
                    ("--wait", names::<WaitStrategy>()),
                    ("--on-plant-lost", vec!["wait", "exit"]),
                    ("--on-outside-design", vec!["report", "safe-state", "exit"]),
                    faults.clone(),
                ],
            ),
        ),
        ("controller", vec!["table"], config.clone()),
        ("controller", vec!["bench"], with(&[config.clone()], vec![("--solvers", names::<SolverKind>())])),
        (
            "controller",
            vec!["campaign"],
            with(&[config.clone()], vec![("--law", names::<LawKind>()), ("--solver", names::<SolverKind>()), ("--sampling", vec!["random", "grid"])]),
        ),
        ("controller", vec!["replay"], with(&[config.clone(), law.clone()], vec![])),
        ("controller", vec!["print-config"], config.clone()),
        ("controller", vec![], vec![]),
        (
            "plant",
            vec![],
            vec![("--mode", names::<LoopMode>()), ("--hold", names::<HoldPolicy>()), ("--wait", names::<WaitStrategy>()), faults.clone()],
        ),
        (
            "rehearse",
            vec![],
            with(
                &[config.clone(), law.clone()],
                vec![
                    ("--mode", names::<LoopMode>()),
                    ("--hold", names::<HoldPolicy>()),
                    ("--wait", names::<WaitStrategy>()),
                    ("--start", vec!["plant-first", "controller-first"]),
                    ("--fault", vec!["controller-crash", "plant-crash", "nan-state", "drop-torque", "delay-torque", "link-cut"]),
                    ("--two-host", vec!["auto", "netns", "loopback"]),
                ],
            ),
        ),
        ("recorder", vec![], vec![("--priority", vec!["low", "normal"])]),
    ];
    if cfg!(feature = "zenoh") {
        cases.push(("bridge", vec![], vec![("--role", vec!["plant-side", "controller-side"])]));
        cases.push(("bridge", vec!["gen-certs"], vec![]));
    }
    for (bin, sub, options) in &cases {
        let help = help_of(bin, sub);
        let what = format!("{bin} {}", sub.join(" "));
        assert!(help.trim_end().ends_with(EXIT_CODES), "{what} --help does not end with the exit codes:\n{help}");
        for (option, values) in options {
            let section = option_section(&help, option).unwrap_or_else(|| panic!("{what} --help has no {option}:\n{help}"));
            let text = section.join("\n");
            for v in values {
                let listed = text.split(|c: char| !(c.is_ascii_alphanumeric() || c == '-')).any(|w| w == *v);
                assert!(listed, "{what} --help: {option} does not list {v:?}:\n{text}");
            }
        }
    }
}

/// Every file under `dir` with its bytes, sorted.
fn snapshot(dir: &Path) -> Vec<(std::path::PathBuf, Vec<u8>)> {
    let mut files: Vec<_> = testkit::files_under(dir).into_iter().map(|p| {
        let bytes = std::fs::read(&p).unwrap();
        (p, bytes)
    }).collect();
    files.sort();
    files
}

#[test]
fn rehearse_refuses_what_it_would_forward_before_it_starts_a_process() {
    let dir = TempDir::new("cliout");
    let out = dir.join("out");
    std::fs::create_dir_all(&out).unwrap();
    std::fs::write(out.join("earlier-run.txt"), "kept as it was\n").unwrap();
    let before = snapshot(&out);
    let cases: &[(&[&str], &str)] = &[
        (&["--solver", "IPM"], "--solver"),
        (&["--law", "table"], "--law"),
        (&["--formulation", "frozen"], "--formulation"),
        (&["--vertices", "all"], "--vertices"),
        (&["--reference", "square"], "--reference"),
        (&["--hold", "last"], "--hold"),
        (&["--gain-update", "later"], "--gain-update"),
        (&["--wait", "poll"], "--wait"),
        (&["--mode", "fast"], "--mode"),
        // the plant gets one more than the controller, and 99 is the highest
        (&["--fifo-priority", "99"], "--fifo-priority"),
        (&["--fifo-priority", "0"], "--fifo-priority"),
        (&["--spin-us", "2000000"], "--spin-us"),
        (&["--mass-scale", "-2"], "--mass-scale"),
        (&["--duration", "-5"], "--duration"),
        (&["--solve-budget-ms", "0"], "--solve-budget-ms"),
    ];
    for (args, option) in cases {
        let prefix = unique_prefix("cli");
        let mut c = command("rehearse");
        c.args(*args).args(["--prefix", &prefix, "--out"]).arg(&out);
        let t0 = Instant::now();
        let o = c.output().unwrap();
        let took = t0.elapsed();
        expect_exit(&format!("rehearse {args:?}"), &o, 2, &[option]);
        assert!(took < Duration::from_secs(1), "rehearse {args:?} took {took:?} to refuse");
        assert_eq!(snapshot(&out), before, "rehearse {args:?} touched --out");
        for role in ["plant", "controller"] {
            assert!(!out.join(role).exists(), "rehearse {args:?} started the {role}");
        }
    }
    // a timeout it derives for the controller beyond what the controller accepts (2 W T / time
    // scale = 2 x 1000 x 1 s / 0.001 = 2e6 s against 1e6 s): refused naming where it came from
    let slow = dir.join("slow.toml");
    std::fs::write(&slow, "[simulation]\nperiod_s = 1.0\n[safety]\nwatchdog_periods = 1000\n").unwrap();
    let mut c = command("rehearse");
    c.args(["--mode", "realtime", "--time-scale", "0.001", "--prefix", &unique_prefix("cli"), "--out"]).arg(&out).arg("--config").arg(&slow);
    let t0 = Instant::now();
    let o = c.output().unwrap();
    expect_exit("rehearse --time-scale 0.001 (slow configuration)", &o, 2, &["--time-scale", "state timeout", "--state-timeout-s"]);
    assert!(t0.elapsed() < Duration::from_secs(1), "took {:?} to refuse", t0.elapsed());
    assert_eq!(snapshot(&out), before, "a refused derived timeout touched --out");
    // an iceoryx2 root the processes would refuse (here an entry that is no directory)
    let root = dir.join("iox");
    std::fs::create_dir(&root).unwrap();
    std::fs::set_permissions(&root, std::os::unix::fs::PermissionsExt::from_mode(0o700)).unwrap();
    std::fs::write(root.join("services"), "").unwrap();
    let mut c = command("rehearse");
    // a short prefix of its own: the scratch root leaves room for 10 bytes only
    c.args(["--prefix", &format!("r{}", std::process::id() % 100_000), "--out"]).arg(&out).arg("--iceoryx2-root").arg(&root);
    let o = c.output().unwrap();
    expect_exit("rehearse --iceoryx2-root <services a file>", &o, 2, &["--iceoryx2-root", "services"]);
    assert_eq!(snapshot(&out), before, "a refused root touched --out");
    // a path that is not UTF-8 cannot be passed on to the processes as text
    use std::os::unix::ffi::OsStrExt;
    let odd = dir.join(std::ffi::OsStr::from_bytes(b"\xfe.mcap"));
    for option in ["--record", "--config", "--out"] {
        let mut c = command("rehearse");
        c.args(["--prefix", &unique_prefix("cli")]);
        if option != "--out" {
            c.arg("--out").arg(&out);
        }
        c.arg(option).arg(&odd);
        let o = c.output().unwrap();
        expect_exit(&format!("rehearse {option} <not UTF-8>"), &o, 2, &[option, "not UTF-8"]);
        assert_eq!(snapshot(&out), before, "rehearse {option} <not UTF-8> touched --out");
        assert!(!odd.exists(), "{option}: something was made at the path");
    }
}

#[test]
fn a_controller_is_not_offered_the_true_mass_which_a_simulation_takes() {
    let dir = TempDir::new("climass");
    for sub in ["run", "table", "bench", "replay"] {
        let mut c = command("controller");
        c.args([sub, "--mass-scale", "2", "--out"]).arg(dir.join(sub));
        let o = run("controller", c);
        expect_exit(&format!("controller {sub} --mass-scale 2"), &o, 2, &["--mass-scale"]);
        assert!(!dir.join(sub).exists(), "controller {sub} wrote --out");
    }
    let off = dir.join("offline");
    let mut c = command("controller");
    c.args(["offline", "--mass-scale", "2", "--inertia-scale", "1.5", "--duration", "0.3", "--solver", "ipm", "--out"]).arg(&off);
    let o = run("controller offline", c);
    expect_success("controller offline --mass-scale 2", &o);
    let summary = read_json(&off.join("summary.json"));
    let cases = summary["cases"].as_array().expect("summary.json has cases");
    assert_eq!(cases.len(), 1, "{summary}");
    assert_eq!((cases[0]["mass_scale"].as_f64(), cases[0]["inertia_scale"].as_f64()), (Some(2.0), Some(1.5)), "{summary}");
}

/// A text option given bytes that are not UTF-8 is bad input naming the option, in every
/// binary (clap alone says "invalid UTF-8 was detected in one or more arguments"), also when
/// a path option before it holds such bytes too (paths may).
#[test]
fn a_text_option_that_is_not_utf8_is_refused_naming_the_option_in_every_binary() {
    use std::ffi::OsStr;
    use std::os::unix::ffi::OsStrExt;
    let dir = TempDir::new("notutf8");
    let bad = OsStr::from_bytes(b"lt\xffx");
    let path = dir.join(OsStr::from_bytes(b"out\xfe"));
    for (bin, sub) in [("controller", &["run"][..]), ("plant", &[]), ("rehearse", &[]), ("recorder", &[]), ("bridge", &["--role", "plant-side"])] {
        let mut c = command(bin);
        c.args(sub);
        if bin != "bridge" {
            c.arg("--out").arg(&path);
        }
        c.arg("--prefix").arg(bad);
        let t0 = Instant::now();
        let out = run(bin, c);
        expect_exit(&format!("{bin} --prefix <not UTF-8>"), &out, 2, &["--prefix", "not UTF-8"]);
        assert!(t0.elapsed() < Duration::from_secs(5), "{bin}: {:?}", t0.elapsed());
        assert!(!path.exists(), "{bin} made {}", path.display());
    }
}

/// Standard output carries data (`print-config`'s TOML, `offline`'s table, `gen-certs`' list).
/// When it cannot be written because the disk is full, the command fails with exit 1 naming
/// standard output, after writing every file of its own; when its reader has gone away
/// (`| head`) nobody is left to read, and the command ends as it would have. Neither panics.
#[test]
fn standard_output_on_a_full_disk_fails_with_exit_1_and_a_reader_that_left_is_no_failure() {
    let dir = TempDir::new("stdout");
    let full = || std::process::Stdio::from(std::fs::File::create("/dev/full").expect("/dev/full"));
    let gone = || {
        let (reader, writer) = std::io::pipe().expect("a pipe");
        drop(reader);
        std::process::Stdio::from(writer)
    };
    let cases: [(&str, Vec<String>, &str); 3] = [
        ("controller", vec!["print-config".into()], ""),
        ("controller", vec!["offline".into(), "--solver".into(), "ipm".into(), "--duration".into(), "1".into(), "--out".into()], "summary.json"),
        ("bridge", vec!["gen-certs".into(), "--out".into()], "ca.pem"),
    ];
    for (bin, args, written) in cases {
        for (reader, expected) in [("a full disk", 1), ("a reader that went away", 0)] {
            let out_dir = dir.join(&format!("{bin}-{}-{expected}", args[0]));
            let mut c = command(bin);
            c.args(&args);
            if !written.is_empty() {
                c.arg(&out_dir);
            }
            c.stdout(if expected == 1 { full() } else { gone() }).stderr(std::process::Stdio::piped());
            let out = c.output().unwrap_or_else(|e| panic!("starting {bin}: {e}"));
            let name = format!("{bin} {} to {reader}", args.join(" "));
            let words: &[&str] = if expected == 1 { &["standard output"] } else { &[] };
            expect_exit(&name, &out, expected, words);
            if !written.is_empty() {
                assert!(out_dir.join(written).is_file(), "{name}: {written} not written");
            }
        }
    }
}

/// A negative number for an unsigned option is refused by that option's parser, naming it,
/// in every binary (clap alone takes "-1" for an unknown flag and names no option); an option
/// that only applies with another is refused without it.
#[test]
fn a_negative_number_for_an_unsigned_option_is_refused_naming_the_option_in_every_binary() {
    let dir = TempDir::new("negative");
    let cases: [(&str, &[&str], &str); 5] = [
        ("plant", &["--spin-us", "-1"], "--spin-us"),
        ("rehearse", &["--spin-us", "-1"], "--spin-us"),
        ("controller", &["run", "--spin-us", "-5"], "--spin-us"),
        ("recorder", &["--flush-ms", "-100"], "--flush-ms"),
        ("bridge", &["--role", "plant-side", "--lease-ms", "-1"], "--lease-ms"),
    ];
    for (bin, args, option) in cases {
        let out = run(bin, { let mut c = command(bin); c.args(args); c });
        expect_exit(&format!("{bin} {args:?}"), &out, 2, &[option, "invalid value"]);
    }
    let mut c = command("rehearse");
    c.args(["--campaign-jobs", "4", "--out"]).arg(dir.join("never"));
    let out = run("rehearse", c);
    expect_exit("rehearse --campaign-jobs without --campaign", &out, 2, &["--campaign"]);
    assert!(!dir.join("never").exists());
}

/// `controller run --law offline-table` without `--table` builds its table (seconds) before
/// it runs: a bad `--out` is refused before that, within a second, and an unused `--out`
/// folder the check made is gone again.
#[test]
fn controller_run_refuses_a_bad_out_before_building_its_table() {
    let dir = TempDir::new("cli-table-out");
    let file = dir.join("a-file");
    std::fs::write(&file, "mine").unwrap();
    let mut c = command("controller");
    c.args(["run", "--law", "offline-table", "--prefix", &unique_prefix("cto"), "--plant-timeout-s", "1", "--out"]).arg(file.join("out"));
    let t0 = Instant::now();
    let o = c.output().unwrap();
    let took = t0.elapsed();
    expect_exit("controller run --law offline-table --out <under a file>", &o, 2, &["--out"]);
    assert!(took < Duration::from_secs(1), "took {took:?} to refuse");
    assert_eq!(std::fs::read(&file).unwrap(), b"mine");
    // an --out-root that is a file, likewise
    let mut c = command("controller");
    c.args(["run", "--law", "offline-table", "--prefix", &unique_prefix("cto"), "--plant-timeout-s", "1", "--out-root"]).arg(&file);
    let t0 = Instant::now();
    let o = c.output().unwrap();
    expect_exit("controller run --law offline-table --out-root <a file>", &o, 2, &["--out-root", "not a folder"]);
    assert!(t0.elapsed() < Duration::from_secs(1), "took {:?} to refuse", t0.elapsed());
    assert_eq!(std::fs::read(&file).unwrap(), b"mine");
    // a good --out: the check leaves nothing; the run's own claim makes the folder
    let fresh = dir.join("fresh");
    let mut c = command("controller");
    c.args(["run", "--law", "offline-table", "--prefix", &unique_prefix("cto"), "--plant-timeout-s", "0.2", "--out"]).arg(&fresh);
    let o = c.output().unwrap();
    assert_eq!(o.status.code(), Some(3), "no plant: {}", String::from_utf8_lossy(&o.stderr));
    assert!(fresh.join("summary.json").is_file());
}

/// The ellipsoid table's build takes seconds (32 levels, about 0.1 s each here): a stop
/// during it ends `controller table`, `run --law offline-table` and `offline --law
/// offline-table` within a second with the signal's exit code and nothing written; before
/// it, the offline run refuses a bad `--out` as the controller does, and replay a bad file.
#[test]
fn a_stop_during_the_tables_build_ends_it_within_a_second_with_nothing_written() {
    let dir = TempDir::new("cli-table-stop");
    let file = dir.join("a-file");
    std::fs::write(&file, "mine").unwrap();
    let mut c = command("controller");
    c.args(["offline", "--law", "offline-table", "--out"]).arg(file.join("out"));
    let t0 = Instant::now();
    let o = c.output().unwrap();
    expect_exit("controller offline --law offline-table --out <under a file>", &o, 2, &["--out"]);
    assert!(t0.elapsed() < Duration::from_secs(1), "took {:?} to refuse", t0.elapsed());
    assert_eq!(std::fs::read(&file).unwrap(), b"mine");
    // the recording is read before the table law is prepared
    let mut c = command("controller");
    c.args(["replay", "--law", "offline-table"]).arg(dir.join("no-such.mcap"));
    let t0 = Instant::now();
    let o = c.output().unwrap();
    expect_exit("controller replay --law offline-table <missing file>", &o, 2, &["no-such.mcap"]);
    assert!(t0.elapsed() < Duration::from_secs(1), "took {:?} to refuse", t0.elapsed());

    let table = dir.join("table.json");
    let (run_out, offline_out) = (dir.join("run"), dir.join("offline"));
    let cases: [(&str, Vec<std::ffi::OsString>); 3] = [
        ("controller table", vec!["table".into(), "--quiet".into(), "--out".into(), table.clone().into()]),
        (
            "controller run --law offline-table",
            vec!["run".into(), "--law".into(), "offline-table".into(), "--prefix".into(), unique_prefix("cts").into(), "--out".into(), run_out.clone().into()],
        ),
        ("controller offline --law offline-table", vec!["offline".into(), "--law".into(), "offline-table".into(), "--quiet".into(), "--out".into(), offline_out.clone().into()]),
    ];
    for (name, args) in cases {
        let mut c = command("controller");
        c.args(&args);
        let mut p = testkit::Proc::spawn(name, c);
        // from here the build is under way (its handler is installed just before it)
        p.wait_for_signal_handler(libc::SIGTERM, Duration::from_secs(10));
        p.signal(libc::SIGTERM);
        let t0 = Instant::now();
        let o = p.finish();
        let took = t0.elapsed();
        expect_exit(name, &o, 143, &["stopped"]);
        assert!(took < Duration::from_secs(1), "{name}: ended {took:?} after the stop");
    }
    assert!(!table.exists(), "controller table wrote its file after a stop");
    assert!(!run_out.exists() && !offline_out.exists(), "a stopped build left its --out folder");
}

/// `--solve-budget-ms` is checked in milliseconds, as given and as rehearse checks it: the
/// message quotes the value given, and a budget over the bound is refused (it was checked in
/// seconds against 1e6 and said "-0.005" for -5).
#[test]
fn the_controllers_solve_budget_is_checked_and_named_in_milliseconds() {
    let dir = TempDir::new("cli-budget");
    for sub in ["run", "replay"] {
        for (given, said) in [("-5", "-5 must be in (0, 1e9]"), ("2e9", "2000000000 must be in (0, 1e9]"), ("nan", "NaN must be in (0, 1e9]")] {
            let mut c = command("controller");
            c.args([sub, "--solve-budget-ms", given]);
            match sub {
                "run" => c.args(["--prefix", &unique_prefix("cbud"), "--plant-timeout-s", "0.2", "--out"]).arg(dir.join("run")),
                _ => c.arg(dir.join("none.mcap")),
            };
            let o = c.output().unwrap();
            expect_exit(&format!("controller {sub} --solve-budget-ms {given}"), &o, 2, &["--solve-budget-ms", said]);
        }
    }
    assert!(!dir.join("run").exists(), "a refused run made its --out");
}

/// Options of the table law given to the online law: `--table` is refused, `--no-interpolate`
/// (harmless) is said to have no effect rather than taken silently.
#[test]
fn table_law_options_given_to_the_online_law_are_named() {
    let dir = TempDir::new("cli-tableopts");
    let mut c = command("controller");
    c.args(["offline", "--solver", "ipm", "--duration", "0.3", "--quiet", "--no-interpolate", "--out"]).arg(dir.join("a"));
    let o = run("controller offline --no-interpolate", c);
    expect_success("controller offline --no-interpolate", &o);
    assert!(String::from_utf8_lossy(&o.stderr).contains("--no-interpolate has no effect without --law offline-table"), "{}", String::from_utf8_lossy(&o.stderr));
    let mut c = command("controller");
    c.args(["offline", "--duration", "0.3", "--quiet", "--table"]).arg(dir.join("t.json")).arg("--out").arg(dir.join("b"));
    expect_exit("controller offline --table", &run("controller offline --table", c), 2, &["--table needs --law offline-table"]);
}

/// `controller bench --out` is a folder: a file there is refused naming what it is, and kept.
#[test]
fn bench_refuses_an_out_that_is_a_file() {
    let dir = TempDir::new("cli-benchout");
    let file = dir.join("notes.txt");
    std::fs::write(&file, "mine").unwrap();
    let mut c = command("controller");
    c.args(["bench", "--states", "1", "--skip-round-trip", "--quiet", "--out"]).arg(&file);
    expect_exit("controller bench --out <file>", &run("controller bench", c), 2, &["--out", "is a regular file, not a folder"]);
    assert_eq!(std::fs::read(&file).unwrap(), b"mine");
}
