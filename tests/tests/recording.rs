//! Record, tap and replay (docs/recording.md), with real processes: recordings are read back by
//! an independent reader (the Python `mcap` package, tests/py/read_recording.py), replayed by
//! `controller replay`, and cut short by SIGKILL.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use serde_json::Value;
use testkit::{command, expect_exit, expect_success, read_json, run, unique_prefix, wait_for_file, wait_for_lines, workspace_root, Csv, Proc, TempDir};


/// A Python with the `mcap` package: `python/.venv` when it has it, else `mcap` installed once
/// with `pip install --target` under the target directory (PyPI, as the rest of the set-up).
fn python() -> &'static (PathBuf, Option<PathBuf>) {
    static PY: OnceLock<(PathBuf, Option<PathBuf>)> = OnceLock::new();
    PY.get_or_init(|| {
        let has_mcap = |py: &Path, path: Option<&Path>| {
            let mut c = Command::new(py);
            c.args(["-c", "import mcap.stream_reader"]);
            if let Some(p) = path {
                c.env("PYTHONPATH", p);
            }
            c.output().is_ok_and(|o| o.status.success())
        };
        let venv = workspace_root().join("python/.venv/bin/python");
        if venv.is_file() && has_mcap(&venv, None) {
            return (venv, None);
        }
        let py = PathBuf::from("python3");
        let dir = testkit::bin_dir().parent().expect("target dir").join("py-mcap");
        if !has_mcap(&py, Some(&dir)) {
            let out = Command::new(&py).args(["-m", "pip", "install", "--quiet", "--disable-pip-version-check", "--target"]).arg(&dir).arg("mcap==1.6.0").output().expect("running python3 -m pip");
            assert!(out.status.success(), "installing the Python mcap package into {} failed:\n{}", dir.display(), String::from_utf8_lossy(&out.stderr));
        }
        assert!(has_mcap(&py, Some(&dir)), "python3 cannot import mcap from {}", dir.display());
        (py, Some(dir))
    })
}

/// The independent reader's view of a recording.
fn read_back(file: &Path) -> Value {
    let (py, path) = python();
    let mut c = Command::new(py);
    c.arg(workspace_root().join("tests/py/read_recording.py")).arg(file);
    if let Some(p) = path {
        c.env("PYTHONPATH", p);
    }
    let out = c.output().expect("running the Python reader");
    assert!(out.status.success(), "reader failed:\n{}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).expect("the reader prints JSON")
}

fn messages<'a>(rec: &'a Value, topic: &str) -> &'a Vec<Value> {
    rec["messages"][topic].as_array().unwrap_or_else(|| panic!("no messages on {topic}: channels {}", rec["channels"]))
}

fn f64_bits(v: &Value) -> u64 {
    v.as_u64().expect("bits")
}

/// Every JSON message equals its raw payload message, field by field and bit for bit.
fn assert_json_equals_raw(rec: &Value, topic: &str) {
    let (json, raw) = (messages(rec, topic), messages(rec, &format!("{topic}/raw")));
    assert_eq!(json.len(), raw.len(), "{topic}: JSON and raw channels differ in length");
    for (j, r) in json.iter().zip(raw) {
        assert_eq!(j["fields"], r["fields"], "{topic}: a JSON message differs from its payload bytes");
        assert_eq!((j["log_time"].clone(), j["publish_time"].clone()), (r["log_time"].clone(), r["publish_time"].clone()));
    }
}

/// Complete data rows of a CSV being written (0 before it exists).
fn data_rows(path: &Path) -> usize {
    std::fs::read(path).map_or(0, |b| b.iter().filter(|c| **c == b'\n').count().saturating_sub(1))
}

/// A rehearsal with the IPM (clarabel takes 90 ms a step here; what is recorded does not
/// depend on the solver).
fn rehearse_cmd(out: &Path, prefix: &str, extra: &[&str]) -> Command {
    let mut c = command("rehearse");
    c.args(["--no-plots", "--solver", "ipm", "--prefix", prefix, "--out"]).arg(out).args(extra);
    c
}

/// Sends `sig` to `p` and waits for it: its output and how long it took to end.
fn stop_and_time(p: Proc, sig: i32) -> (std::process::Output, Duration) {
    p.signal(sig);
    let signalled = Instant::now();
    let out = p.finish();
    (out, signalled.elapsed())
}

/// `rehearse --record DIR/loop.mcap --out DIR/run` with `args`, started: its folder (with the
/// run's prefix) and the process.
fn recorded_rehearsal(tag: &str, args: &[&str]) -> (TempDir, String, Proc) {
    let dir = TempDir::new(tag);
    let prefix = unique_prefix(tag);
    let mut c = command("rehearse");
    c.args(["--no-plots", "--prefix", &prefix]).args(args).arg("--out").arg(dir.join("run")).arg("--record").arg(dir.join("loop.mcap"));
    let p = Proc::spawn("rehearse --record", c);
    (dir, prefix, p)
}

/// The recorder on `prefix`, started and subscribed (its ready file exists).
fn start_recorder(dir: &Path, prefix: &str, args: &[&str]) -> Proc {
    // one per recorder: the file's creation is the signal (several recorders share a prefix)
    let ready = dir.join(format!("{}.ready", unique_prefix(prefix)));
    let mut c = command("recorder");
    c.args(["--prefix", prefix, "--ready-file"]).arg(&ready).args(args);
    let mut p = Proc::spawn("recorder", c);
    let start = Instant::now();
    while !ready.exists() {
        if let Some(s) = p.child.as_mut().and_then(|c| c.try_wait().ok().flatten()) {
            panic!("recorder exited with {s} before subscribing");
        }
        assert!(start.elapsed() < Duration::from_secs(30), "recorder did not subscribe");
        std::thread::sleep(Duration::from_millis(10));
    }
    p
}

fn replay(file: &Path, args: &[&str], out: &Path) -> (std::process::Output, Value) {
    let mut c = command("controller");
    c.arg("replay").arg(file).args(args).arg("--out").arg(out);
    let o = run("controller replay", c);
    let report = if out.is_file() { read_json(out) } else { Value::Null };
    (o, report)
}

#[test]
fn a_recorded_lockstep_rehearsal_reads_back_bit_for_bit_and_replays() {
    let dir = TempDir::new("rec");
    let prefix = unique_prefix("rec");
    let file = dir.join("loop.mcap");
    // clarabel (about 90 ms a step here), not the IPM: the recorder must then be held off for
    // four steps, about 0.4 s, before its 4-sample buffer overflows. With the IPM's 1 ms steps
    // a recorder descheduled for 4-5 ms on a loaded machine lost a state now and then (a
    // lockstep loop does not wait for observers), and every sample recorded was luck. Five
    // seconds of plant time (50 periods and the final sample) cover the transient's largest
    // torques at a quarter of the default run's clarabel time (three runs of it here).
    const STEPS: usize = 50;
    let out = run("rehearse", {
        let mut c = command("rehearse");
        c.args(["--no-plots", "--solver", "clarabel", "--duration", "5", "--prefix", &prefix, "--out"]).arg(dir.join("run")).arg("--record").arg(&file);
        c
    });
    expect_success("rehearse --record", &out);
    // the replay line names the law's options, so that pasting it replays the same law
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains(&format!("--config {} --solver clarabel --gain-update sync", dir.join("run/config.toml").display())), "{stdout}");
    let summary = read_json(&dir.join("run/summary.json"));
    assert_eq!(summary["recording"]["exit"], 0, "{}", summary["recording"]);

    // the independent reader: STEPS + 1 of each, the JSON bit-equal to the payload bytes
    let rec = read_back(&file);
    assert_eq!(rec["error"], Value::Null, "a finished file reads to its end");
    let (state_topic, torque_topic) = (format!("{prefix}/labmate/state"), format!("{prefix}/labmate/torque"));
    for t in [&state_topic, &torque_topic] {
        assert_eq!(rec["channels"][t]["schema_encoding"], "jsonschema");
        assert_eq!(rec["channels"][t]["message_encoding"], "json");
        assert_json_equals_raw(&rec, t);
    }
    let (states, torques) = (messages(&rec, &state_topic), messages(&rec, &torque_topic));
    assert_eq!((states.len(), torques.len()), (STEPS + 1, STEPS + 1));
    let meta = &rec["metadata"]["labmate.recording"];
    for key in ["config_toml", "git_commit", "host", "kernel", "command_line", "controller_command_line", "plant_command_line", "recorder_version"] {
        assert!(meta[key].as_str().is_some_and(|v| !v.is_empty()), "metadata {key} missing: {meta}");
    }
    assert_eq!(meta["contract_version"], "1");

    // values: plant.csv and trajectory.csv write z and u in shortest round-trip form (bit-exact)
    let plant = Csv::read(&dir.join("run/plant/plant.csv"));
    let traj = Csv::read(&dir.join("run/controller/trajectory.csv"));
    assert_eq!(plant.rows.len(), STEPS + 1);
    let col = |c: &Csv, name: &str| c.col(name);
    for (k, (s, row)) in states.iter().zip(&plant.rows).enumerate() {
        let f = &s["fields"];
        assert_eq!(f["seq"], k as u64);
        assert_eq!(row[col(&plant, "seq")], k.to_string());
        for (i, name) in ["x", "y", "phi", "v", "omega"].iter().enumerate() {
            let csv: f64 = row[col(&plant, name)].parse().unwrap();
            assert_eq!(f64_bits(&f["z"][i]), csv.to_bits(), "state {k} {name}");
        }
        assert!(s["publish_time"].as_u64().unwrap() <= s["log_time"].as_u64().unwrap(), "publish_time is the send stamp, log_time the receive time");
    }
    for (k, t) in torques.iter().enumerate() {
        let f = &t["fields"];
        assert_eq!(f["answers_seq"], k as u64);
        let u: Vec<f64> = (0..2).map(|i| f64::from_bits(f64_bits(&f["u"][i]))).collect();
        let applied: Vec<f64> = ["u1", "u2"].iter().map(|n| plant.rows[k][col(&plant, n)].parse().unwrap()).collect();
        if k < STEPS {
            assert_eq!(u.iter().map(|v| v.to_bits()).collect::<Vec<_>>(), applied.iter().map(|v| v.to_bits()).collect::<Vec<_>>(), "torque {k} vs plant.csv");
            for (i, n) in ["u1", "u2"].iter().enumerate() {
                let cell: f64 = traj.rows[k][col(&traj, n)].parse().unwrap();
                assert_eq!(cell.to_bits(), u[i].to_bits(), "torque {k} {n} vs trajectory.csv");
            }
        } else {
            assert_eq!(u, vec![0.0, 0.0], "the answer to the final sample is zero");
        }
    }

    // replay: same build, same solver, tolerance 0: bit for bit
    let config = dir.join("run/config.toml");
    let config = config.to_str().unwrap();
    let (o, r) = replay(&file, &["--config", config, "--solver", "clarabel"], &dir.join("same.json"));
    expect_success("replay (same solver)", &o);
    assert_eq!((r["compared"].as_u64(), r["differing"].as_u64(), r["max_abs_du"].as_f64()), (Some(STEPS as u64), Some(0), Some(0.0)), "{r}");
    assert_eq!(r["schema_version"], 2, "{r}");
    assert_eq!(r["first_difference"], Value::Null);

    // another law: a 1 us solve budget no solve meets (the fallback gain answers), so it
    // differs at tolerance 0 and agrees above its difference
    let other = ["--config", config, "--solver", "ipm", "--solve-budget-ms", "0.001"];
    let (o, r) = replay(&file, &other, &dir.join("budget.json"));
    expect_exit("replay (1 us budget, tolerance 0)", &o, 1, &[]);
    let du = r["max_abs_du"].as_f64().unwrap();
    assert!(du > 0.0 && r["differing"].as_u64() > Some(0) && r["first_difference"]["seq"].is_u64(), "{r}");
    let tol = format!("{:e}", du * 1.01);
    let (o, r) = replay(&file, &[&other[..], &["--tolerance", &tol]].concat(), &dir.join("budget-tol.json"));
    expect_success("replay (1 us budget, tolerance above the difference)", &o);
    assert_eq!(r["differing"], 0);

    // bad input: a configuration that differs (named), a file that is not MCAP
    let (o, _) = replay(&file, &["--config", config, "--duration", "10"], &dir.join("never.json"));
    expect_exit("replay (other duration)", &o, 2, &["simulation.duration_s"]);
    let (o, _) = replay(&dir.join("run/config.toml"), &[], &dir.join("never.json"));
    expect_exit("replay (not MCAP)", &o, 2, &["config.toml", "not an MCAP file"]);
    assert!(!dir.join("never.json").exists());
    // --out in a folder not made yet: made first; under a file: refused before the replay
    // (the IPM's gains differ from the recorded clarabel ones in the last digits: exit 1)
    let (o, r) = replay(&file, &["--config", config, "--solver", "ipm"], &dir.join("new/folder/r.json"));
    expect_exit("replay --out in a new folder", &o, 1, &[]);
    assert_eq!(r["compared"].as_u64(), Some(STEPS as u64), "{r}");
    let (o, _) = replay(&file, &["--config", config, "--solver", "clarabel"], &dir.join("run/config.toml/r.json"));
    expect_exit("replay --out under a file", &o, 2, &["--out", "Not a directory"]);
    // --out replaces an earlier report (same.json, again), never the recording or the
    // configuration it was given
    let (o, _) = replay(&file, &["--config", config, "--solver", "clarabel"], &dir.join("same.json"));
    expect_success("replay over its own earlier report", &o);
    let before = (std::fs::read(&file).unwrap(), std::fs::read(config).unwrap());
    for target in [file.as_path(), Path::new(config)] {
        let t0 = std::time::Instant::now();
        let mut c = command("controller");
        c.arg("replay").arg(&file).args(["--config", config, "--solver", "clarabel", "--out"]).arg(target);
        let o = run("controller replay", c);
        expect_exit("replay --out over an input", &o, 2, &["--out", "not replaced"]);
        assert!(t0.elapsed() < std::time::Duration::from_secs(1), "refused after {:?}", t0.elapsed());
    }
    assert_eq!((std::fs::read(&file).unwrap(), std::fs::read(config).unwrap()), before, "the recording and the configuration are untouched");
    // a signal ends a replay at its next state (a clarabel replay of a long recording runs for
    // minutes): exit 128 + n, no report, the earlier one left as it was
    let earlier = std::fs::read(dir.join("same.json")).unwrap();
    let mut c = command("controller");
    c.arg("replay").arg(&file).args(["--config", config, "--solver", "clarabel", "--out"]).arg(dir.join("same.json"));
    let mut p = Proc::spawn("controller replay", c);
    p.wait_for_signal_handler(libc::SIGTERM, std::time::Duration::from_secs(30));
    let t0 = std::time::Instant::now();
    p.signal(libc::SIGTERM);
    let o = p.finish();
    expect_exit("replay stopped", &o, 143, &["stopped by a signal"]);
    assert!(t0.elapsed() < std::time::Duration::from_secs(1), "replay took {:?} to stop", t0.elapsed());
    assert_eq!(std::fs::read(dir.join("same.json")).unwrap(), earlier, "the earlier report is left as it was");
}

/// Ctrl-C to `rehearse --record`: the run ends ABORTED, so the recorder's `--exit-after-final`
/// never comes; the launcher stops it at once (it used to wait 5 s first), and the file holds
/// every state the plant published, the aborted final one too, and reads to its end.
#[test]
fn ctrl_c_to_a_recorded_rehearsal_stops_the_recorder_at_once_with_every_state_kept() {
    use shared::contract::state_flags::{ABORTED, FINAL};
    // clarabel, 200 steps of about 90 ms: far longer than the test waits
    let (dir, prefix, p) = recorded_rehearsal("recint", &["--solver", "clarabel"]);
    let file = dir.join("loop.mcap");
    // the loop runs: a few answered steps
    wait_for_lines(&dir.join("run/controller/trajectory.csv"), 4, Duration::from_secs(120));
    let (out, took) = stop_and_time(p, libc::SIGINT);
    assert_eq!(out.status.code(), Some(130), "stderr:\n{}", String::from_utf8_lossy(&out.stderr));
    // the stop takes a fraction of a second; 4 s is generous and still below the 5 s the
    // launcher gives a recorder that is ending on its own
    assert!(took < Duration::from_secs(4), "rehearse took {took:?} to stop");
    let summary = read_json(&dir.join("run/summary.json"));
    assert_eq!((summary["recording"]["exit"].as_u64(), summary["recording"]["stopped_by_sigterm"].as_bool()), (Some(143), Some(true)), "{}", summary["recording"]);
    let rec = read_back(&file);
    assert_eq!(rec["error"], Value::Null, "the stopped recorder finished its file");
    let states = messages(&rec, &format!("{prefix}/labmate/state"));
    let plant = Csv::read(&dir.join("run/plant/plant.csv"));
    assert_eq!(states.len(), plant.rows.len(), "every state the plant logged is recorded");
    let flags = states.last().unwrap()["fields"]["flags"].as_u64().unwrap() as u32;
    assert_eq!(flags & (FINAL | ABORTED), FINAL | ABORTED, "the last recorded state is the aborted final one: flags {flags:#x}");
}

/// `rehearse --record` on one of the run's own files (inside `--out`, where the plant's CSV,
/// the summary and the figures go) is bad input before anything starts: the run and the
/// recorder would write over each other.
#[test]
fn a_recording_among_the_runs_own_files_is_refused_before_the_run() {
    let dir = TempDir::new("recmine");
    let out_dir = dir.join("run");
    for inside in ["plant/plant.csv", "trajectory.csv", "summary.json", "sub/loop.mcap"] {
        let mut c = command("rehearse");
        c.args(["--no-plots", "--prefix", &unique_prefix("recmine"), "--out"]).arg(&out_dir).arg("--record").arg(out_dir.join(inside));
        let t = Instant::now();
        expect_exit(&format!("--record DIR/{inside}"), &run("rehearse", c), 2, &["--record", inside, "inside --out"]);
        assert!(t.elapsed() < Duration::from_secs(5), "refused only after {:?}", t.elapsed());
        assert!(!out_dir.exists(), "{inside}: the refused run left its folder");
    }
    // under --out-root, through `latest` (it would point at the new run): refused before a
    // folder is made or an old run pruned
    let root = dir.join("runs");
    for old in ["20260101T000000Z", "20260101T000001Z"] {
        std::fs::create_dir_all(root.join(old)).unwrap();
        std::fs::write(root.join(old).join(".rehearse.lock"), "").unwrap();
    }
    std::os::unix::fs::symlink("20260101T000001Z", root.join("latest")).unwrap();
    let mut c = command("rehearse");
    c.args(["--no-plots", "--prefix", &unique_prefix("recmine"), "--keep-runs", "1", "--out-root"]).arg(&root).arg("--record").arg(root.join("latest/plant/plant.csv"));
    expect_exit("--record ROOT/latest/plant/plant.csv", &run("rehearse", c), 2, &["--record", "latest", "the new run's folder"]);
    let mut left: Vec<String> = std::fs::read_dir(&root).unwrap().map(|e| e.unwrap().file_name().into_string().unwrap()).collect();
    left.sort();
    assert_eq!(left, ["20260101T000000Z", "20260101T000001Z", "latest"], "the refused run made or pruned a run folder");
}

/// The pid of `parent`'s child process named `name` (from /proc/*/stat), if there is one.
fn child_named(parent: i32, name: &str) -> Option<i32> {
    std::fs::read_dir("/proc").ok()?.flatten().find_map(|e| {
        let pid: i32 = e.file_name().to_str()?.parse().ok()?;
        let stat = std::fs::read_to_string(e.path().join("stat")).ok()?;
        // pid (comm) state ppid ...
        let (comm, rest) = stat.split_once(" (")?.1.rsplit_once(") ")?;
        let ppid: i32 = rest.split(' ').nth(1)?.parse().ok()?;
        (ppid == parent && comm == name).then_some(pid)
    })
}

/// A recorder that hangs (SIGSTOPped here) does not hold up a stopped rehearsal: Ctrl-C ends
/// it within a second or two, the hung recorder killed and its exit given as a number.
#[test]
fn a_hung_recorder_does_not_hold_up_a_stopped_rehearsal() {
    let (dir, _, p) = recorded_rehearsal("rechung", &["--solver", "clarabel"]);
    wait_for_lines(&dir.join("run/controller/trajectory.csv"), 4, Duration::from_secs(120));
    let recorder = child_named(p.pid(), "recorder").expect("the recorder is a child of rehearse");
    // SAFETY: kill on the recorder this test's rehearse started (still its child: it is running)
    assert_eq!(unsafe { libc::kill(recorder, libc::SIGSTOP) }, 0);
    let (out, took) = stop_and_time(p, libc::SIGINT);
    assert_eq!(out.status.code(), Some(130), "stderr:\n{}", String::from_utf8_lossy(&out.stderr));
    // 1 s of grace for the recorder, then SIGKILL; it used to be 10 s
    assert!(took < Duration::from_secs(5), "rehearse took {took:?} to stop");
    let r = &read_json(&dir.join("run/summary.json"))["recording"];
    assert_eq!((r["exit"].as_u64(), r["stopped_by_sigterm"].as_bool()), (Some(128 + 9), Some(false)), "{r}");
}

/// A stop that comes while the launcher is already ending a hung recorder (SIGTERM sent 5 s
/// after the loop, SIGKILL due 10 s later) cuts that wait to a second too.
#[test]
fn a_stop_while_a_hung_recorder_is_being_ended_does_not_wait_out_its_grace() {
    let (dir, _, p) = recorded_rehearsal("rechung2", &["--solver", "ipm", "--duration", "2"]);
    wait_for_file(&dir.join("run/recorder/ready"), Duration::from_secs(120));
    let recorder = child_named(p.pid(), "recorder").expect("the recorder is a child of rehearse");
    // SAFETY: kill on the recorder this test's rehearse started
    assert_eq!(unsafe { libc::kill(recorder, libc::SIGSTOP) }, 0);
    wait_for_file(&dir.join("run/controller/summary.json"), Duration::from_secs(120));
    // past the 5 s the launcher gives a recorder to end on its own: it has sent SIGTERM
    std::thread::sleep(Duration::from_millis(6500));
    let (out, took) = stop_and_time(p, libc::SIGTERM);
    assert_eq!(out.status.code(), Some(143), "stderr:\n{}", String::from_utf8_lossy(&out.stderr));
    assert!(took < Duration::from_secs(5), "rehearse took {took:?} to stop (the grace left was about 8.5 s)");
    assert_eq!(read_json(&dir.join("run/summary.json"))["recording"]["exit"].as_u64(), Some(128 + 9));
}

/// Ctrl-C as a recorded rehearsal starts, whether the recorder has started, subscribed or
/// not: the rehearsal exits 130 naming the stop, never 1 with a recorder that "did not
/// subscribe"; and a recorder that ended on its own before the launcher looked is reported
/// as such, not as stopped by SIGTERM.
#[test]
fn ctrl_c_at_a_recorded_rehearsals_start_or_end_is_a_stop_and_says_what_the_recorder_did() {
    let start_of = |tag: &str, args: &[&str]| {
        let (dir, _, p) = recorded_rehearsal(tag, args);
        (dir, p)
    };
    let wait_for = |path: &Path| wait_for_file(path, Duration::from_secs(120));
    // at the start: once the rehearsal holds its folder (its handler is installed by then)
    for round in 0..3 {
        let (dir, p) = start_of(&format!("recst{round}"), &["--solver", "clarabel"]);
        wait_for(&dir.join("run/config.toml"));
        std::thread::sleep(Duration::from_millis(5 * round));
        p.signal(libc::SIGINT);
        let out = p.finish();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(130), "round {round}: {err}");
        assert!(!err.contains("did not subscribe"), "round {round}: a stop reported as a recorder failure: {err}");
    }
    // at the end: a 2-s lockstep run with the IPM ends in well under a second
    let (dir, p) = start_of("recend", &["--solver", "ipm", "--duration", "2"]);
    wait_for(&dir.join("run/controller/summary.json"));
    p.signal(libc::SIGINT);
    let out = p.finish();
    assert!(matches!(out.status.code(), Some(0) | Some(130)), "{}", String::from_utf8_lossy(&out.stderr));
    let r = &read_json(&dir.join("run/summary.json"))["recording"];
    let (exit, termed) = (r["exit"].as_u64().unwrap(), r["stopped_by_sigterm"].as_bool().unwrap());
    assert!((exit == 0 && !termed) || (exit == 143 && termed), "recording exit {exit} with stopped_by_sigterm {termed}: {r}");
}

/// Writes an MCAP file with the Python writer: a channel with `schema` and metadata.
fn foreign_mcap(path: &Path, schema: &str, contract_version: &str, compression: &str) {
    let (py, pp) = python();
    let script = format!(
        "from mcap.writer import CompressionType, Writer\nw = Writer(open({path:?}, 'wb'), compression=CompressionType.{compression})\nw.start()\nw.add_metadata('labmate.recording', {{'format_version': '1', 'contract_version': '{contract_version}'}})\n\
         s = w.register_schema('{schema}', 'jsonschema', b'{{}}')\nc = w.register_channel('p/labmate/state', 'json', s)\n\
         w.add_message(c, log_time=1, publish_time=1, data=b'{{}}')\nw.finish()\n",
        path = path.display().to_string()
    );
    let mut c = Command::new(py);
    c.args(["-c", &script]);
    if let Some(p) = pp {
        c.env("PYTHONPATH", p);
    }
    let o = c.output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

#[test]
fn replay_refuses_foreign_schemas_and_contract_versions() {
    let dir = TempDir::new("recbad");
    let foreign = dir.join("foreign.mcap");
    foreign_mcap(&foreign, "geometry_msgs/Pose", "1", "NONE");
    let (o, _) = replay(&foreign, &[], &dir.join("r.json"));
    expect_exit("replay (foreign schema)", &o, 2, &["geometry_msgs/Pose"]);
    let future = dir.join("v2.mcap");
    foreign_mcap(&future, "labmate.StateSample", "2", "NONE");
    let (o, _) = replay(&future, &[], &dir.join("r.json"));
    expect_exit("replay (contract version 2)", &o, 2, &["contract_version"]);
    // another tool's compressed file: refused as such, not as a broken file
    let zstd = dir.join("zstd.mcap");
    foreign_mcap(&zstd, "labmate.StateSample", "1", "ZSTD");
    let (o, _) = replay(&zstd, &[], &dir.join("r.json"));
    expect_exit("replay (zstd chunks)", &o, 2, &["zstd"]);
    // what is not a regular file is refused at once, never read (a FIFO or a device would
    // block or never end), and a missing file is bad input too
    let fifo = dir.join("fifo.mcap");
    testkit::mkfifo(&fifo);
    for (file, words) in [(fifo.as_path(), &["recording", "FIFO"][..]), (Path::new("/dev/zero"), &["recording", "character device"]), (&dir.join("missing.mcap"), &["recording", "missing.mcap"])] {
        let t = Instant::now();
        let (o, _) = replay(file, &[], &dir.join("r.json"));
        expect_exit("replay (not a regular file)", &o, 2, words);
        assert!(t.elapsed() < Duration::from_secs(5), "{} took {:?}", file.display(), t.elapsed());
    }
}

#[test]
fn a_recorder_killed_mid_run_leaves_a_readable_file_and_the_loop_undisturbed() {
    let dir = TempDir::new("reckill");
    let prefix = unique_prefix("reckill");
    let file = dir.join("cut.mcap");
    let recorder = start_recorder(&dir, &prefix, &["--out", file.to_str().unwrap(), "--flush-ms", "20"]);
    // clarabel (about 90 ms a step here), not the IPM: the 60 periods before the kill then
    // take seconds, so many 20 ms chunks have closed by design (with the IPM's 1 ms steps
    // they took 0.1 s and the count of closed chunks was luck)
    let mut c = command("rehearse");
    c.args(["--no-plots", "--solver", "clarabel", "--prefix", &prefix, "--out"]).arg(dir.join("run"));
    let rehearsal = Proc::spawn("rehearse", c);
    // kill it once the loop is well under way (the plant has logged 60 periods)
    let plant_csv = dir.join("run/plant/plant.csv");
    let start = Instant::now();
    while data_rows(&plant_csv) < 60 {
        assert!(start.elapsed() < Duration::from_secs(120), "the rehearsal did not get going");
        std::thread::sleep(Duration::from_millis(5));
    }
    recorder.signal(libc::SIGKILL);
    let killed = recorder.finish();
    assert_eq!(std::os::unix::process::ExitStatusExt::signal(&killed.status), Some(libc::SIGKILL));
    let out = rehearsal.finish();
    expect_success("rehearse (its recorder killed)", &out);

    let rec = read_back(&file);
    assert!(rec["error"].is_string(), "a killed recorder's file has no footer: the reader stops at its end");
    let states = messages(&rec, &format!("{prefix}/labmate/state"));
    assert!(states.len() >= 10, "the chunks closed before the kill read back: {}", states.len());
    for (k, s) in states.iter().enumerate() {
        assert_eq!(s["fields"]["seq"], k as u64, "the states read back are the run's first ones, in order");
    }
    // and the project's own reader replays what is there
    let (o, r) = replay(&file, &["--config", dir.join("run/config.toml").to_str().unwrap(), "--solver", "clarabel"], &dir.join("r.json"));
    expect_success("replay of a cut file", &o);
    assert!(r["truncated"].is_string() && r["compared"].as_u64() > Some(0), "{r}");
    assert_eq!(r["differing"], 0);
}

/// SIGTERM to a recorder polling a paced loop, early in a period (after a state was published,
/// before the recorder's look in the middle of the period): the file is finished and holds
/// every state published before the signal. Three recorders, signalled 5, 15 and 25 ms after
/// three publishes.
#[test]
fn a_recorder_stopped_by_sigterm_keeps_every_state_published_before_the_signal() {
    let dir = TempDir::new("recterm");
    let prefix = unique_prefix("recterm");
    let files: Vec<PathBuf> = (0..3).map(|i| dir.join(format!("r{i}.mcap"))).collect();
    let mut recorders: Vec<Option<Proc>> = files.iter().map(|f| Some(start_recorder(&dir, &prefix, &["--out", f.to_str().unwrap()]))).collect();
    let rehearsal = Proc::spawn("rehearse", rehearse_cmd(&dir.join("run"), &prefix, &["--mode", "realtime", "--duration", "8"]));
    let plant_csv = dir.join("run/plant/plant.csv");
    let start = Instant::now();
    // well past the rhythm's capture (a few periods)
    while data_rows(&plant_csv) < 20 {
        assert!(start.elapsed() < Duration::from_secs(120), "the rehearsal did not get going");
        std::thread::sleep(Duration::from_millis(2));
    }
    let mut signalled_ns = Vec::new();
    for (i, slot) in recorders.iter_mut().enumerate() {
        // a new row: that period's state was published a millisecond or two ago
        let rows = data_rows(&plant_csv);
        while data_rows(&plant_csv) == rows {
            std::thread::sleep(Duration::from_millis(1));
        }
        std::thread::sleep(Duration::from_millis(5 + 10 * i as u64));
        let r = slot.take().unwrap();
        signalled_ns.push(shared::contract::mono_now_ns());
        r.signal(libc::SIGTERM);
        let out = r.finish();
        assert_eq!(out.status.code(), Some(143), "recorder {i}: {}", String::from_utf8_lossy(&out.stderr));
    }
    expect_success("rehearse (its recorders stopped)", &rehearsal.finish());

    let csv = Csv::read(&plant_csv);
    let (seq, stamp) = (csv.col("seq"), csv.col("state_mono_ns"));
    let published: Vec<(u64, u64)> = csv.rows.iter().map(|r| (r[seq].parse().unwrap(), r[stamp].parse().unwrap())).collect();
    for (i, (file, &signal_ns)) in files.iter().zip(&signalled_ns).enumerate() {
        let rec = read_back(file);
        assert!(rec["error"].is_null(), "recorder {i}: a stopped recorder finishes its file: {}", rec["error"]);
        let recorded: Vec<u64> = messages(&rec, &format!("{prefix}/labmate/state")).iter().map(|m| m["fields"]["seq"].as_u64().unwrap()).collect();
        // stamped 2 ms before the signal: published before it
        let before: Vec<u64> = published.iter().filter(|(_, t)| t + 2_000_000 < signal_ns).map(|(k, _)| *k).collect();
        assert!(before.len() >= 20, "recorder {i}: {} states before the signal", before.len());
        let missing: Vec<&u64> = before.iter().filter(|k| !recorded.contains(k)).collect();
        assert!(missing.is_empty(), "recorder {i}: states {missing:?} were published before the SIGTERM but are not recorded (recorded up to {:?})", recorded.last());
    }
}

#[test]
fn recording_a_realtime_run_with_a_tap_leaves_late_torques_at_zero() {
    let dir = TempDir::new("recrt");
    let prefix = unique_prefix("recrt");
    let file = dir.join("rt.mcap");
    // a second observer: the tap, echoing and rating the same streams
    let tap = start_recorder(&dir, &prefix, &["--echo", "--hz", "--duration-s", "60", "--exit-after-final"]);
    let out = run("rehearse", {
        let mut c = rehearse_cmd(&dir.join("run"), &prefix, &["--mode", "realtime", "--duration", "4", "--record"]);
        c.arg(&file);
        c
    });
    expect_success("rehearse --mode realtime --record", &out);
    let tapped = tap.finish();
    expect_success("recorder --echo --hz", &tapped);
    let summary = read_json(&dir.join("run/summary.json"));
    assert_eq!(summary["late_torques"], 0, "{summary}");
    assert_eq!(summary["recording"]["exit"], 0);
    // the recorder caught the loop's 100 ms rhythm and looked in the middle of its periods
    let log = std::fs::read_to_string(dir.join("run/recorder/stderr.log")).expect("recorder log");
    let caught: Vec<f64> = log.lines().filter(|l| l.contains("looking in the middle of every 1. period")).filter_map(|l| l.split("period ").nth(1)?.split(' ').next()?.parse().ok()).collect();
    assert!(caught.len() == 1 && (caught[0] - 100.0).abs() < 5.0, "{log}");
    let published = summary["plant_published"].as_u64().expect("plant_published");

    let rec = read_back(&file);
    let (states, torques) = (messages(&rec, &format!("{prefix}/labmate/state")), messages(&rec, &format!("{prefix}/labmate/torque")));
    assert_eq!(states.len() as u64, published, "every published state is recorded");
    assert_eq!(torques.len(), states.len(), "every state was answered and recorded");

    let text = String::from_utf8_lossy(&tapped.stdout);
    let echoed: Vec<Value> = text.lines().filter(|l| l.starts_with('{')).map(|l| serde_json::from_str(l).expect("an echo line is JSON")).collect();
    let of = |topic: &str| echoed.iter().filter(|v| v["topic"] == topic).count() as u64;
    assert_eq!(of(&format!("{prefix}/labmate/state")), published);
    assert!(echoed.iter().all(|v| v["message"].is_object() && v["log_time"].is_u64()));
    let hz: Vec<&str> = text.lines().filter(|l| l.starts_with("state:")).collect();
    assert!(!hz.is_empty() && hz.iter().all(|l| l.contains("Hz") && l.contains("torque:") && l.contains("latency")), "{text}");
}

/// `recorder --echo --hz` whose standard output is a full disk records its file whole and
/// then exits 1 naming standard output; to a reader that went away it is no failure (exit 0).
#[test]
fn an_echo_to_a_full_disk_exits_1_after_the_recording_and_a_reader_that_left_is_no_failure() {
    let dir = TempDir::new("recfull");
    let prefix = unique_prefix("recfull");
    let gone = || {
        let (reader, writer) = std::io::pipe().expect("a pipe");
        drop(reader);
        std::process::Stdio::from(writer)
    };
    let taps: Vec<(&str, i32, std::process::Child, PathBuf)> = [("a full disk", 1), ("a reader that went away", 0)]
        .into_iter()
        .map(|(to, code)| {
            let (ready, file) = (dir.join(format!("tap{code}.ready")), dir.join(format!("tap{code}.mcap")));
            let mut c = command("recorder");
            c.args(["--prefix", &prefix, "--echo", "--hz", "--duration-s", "120", "--exit-after-final", "--ready-file"]).arg(&ready).arg("--out").arg(&file);
            let out = if code == 1 { std::process::Stdio::from(std::fs::File::create("/dev/full").expect("/dev/full")) } else { gone() };
            let child = c.stdout(out).stderr(std::process::Stdio::piped()).spawn().expect("recorder");
            let start = Instant::now();
            while !ready.exists() {
                assert!(start.elapsed() < Duration::from_secs(30), "recorder to {to} did not subscribe");
                std::thread::sleep(Duration::from_millis(10));
            }
            (to, code, child, file)
        })
        .collect();
    // in real time (100 ms periods): a recorder held off by a loaded machine for a few ms
    // loses nothing (in lockstep with the IPM's 1 ms steps, four steps overflow its buffer)
    expect_success("rehearse", &run("rehearse", rehearse_cmd(&dir.join("run"), &prefix, &["--mode", "realtime", "--duration", "1"])));
    for (to, code, mut child, file) in taps {
        let start = Instant::now();
        while child.try_wait().expect("try_wait").is_none() {
            assert!(start.elapsed() < Duration::from_secs(60), "recorder to {to} did not end after the run");
            std::thread::sleep(Duration::from_millis(20));
        }
        let out = child.wait_with_output().expect("recorder output");
        expect_exit(&format!("recorder --echo to {to}"), &out, code, if code == 1 { &["standard output"] } else { &[] });
        let rec = read_back(&file);
        assert!(rec["error"].is_null(), "recorder to {to}: its file is whole: {}", rec["error"]);
        assert_eq!(messages(&rec, &format!("{prefix}/labmate/state")).len(), 11, "recorder to {to}: every state recorded");
    }
}

#[test]
fn a_recording_follows_a_plant_restart() {
    let dir = TempDir::new("recre");
    let prefix = unique_prefix("recre");
    let file = dir.join("restart.mcap");
    let out = run("rehearse", {
        let mut c = rehearse_cmd(&dir.join("run"), &prefix, &["--fault", "plant-crash", "--fault-step", "15", "--duration", "4", "--record"]);
        c.arg(&file);
        c
    });
    expect_success("rehearse --fault plant-crash --record", &out);
    let rec = read_back(&file);
    let states = messages(&rec, &format!("{prefix}/labmate/state"));
    let mut runs: Vec<u64> = states.iter().map(|s| s["fields"]["plant_run_id"].as_u64().unwrap()).collect();
    runs.dedup();
    assert_eq!(runs.len(), 2, "two plant runs, one after the other");
}

#[test]
fn recorder_refuses_bad_input_and_names_an_unwritable_file() {
    let dir = TempDir::new("recin");
    let prefix = unique_prefix("recin");
    let exists = dir.join("exists.mcap");
    std::fs::write(&exists, "keep me").unwrap();
    // a link to a file (which would be overwritten through it), a dangling one, a FIFO
    // (whose open would wait for a reader, deaf to SIGTERM)
    let precious = dir.join("precious.txt");
    std::fs::write(&precious, "precious").unwrap();
    let link = dir.join("link.mcap");
    std::os::unix::fs::symlink(&precious, &link).unwrap();
    let dangling = dir.join("dangling.mcap");
    std::os::unix::fs::symlink(dir.join("elsewhere.mcap"), &dangling).unwrap();
    let fifo = dir.join("fifo.mcap");
    testkit::mkfifo(&fifo);
    let ready_fifo = dir.join("ready.fifo");
    testkit::mkfifo(&ready_fifo);
    let dir_slash = format!("{}/", dir.join("a-folder").display());
    std::fs::create_dir(dir.join("a-folder")).unwrap();
    let cases: &[(&[&str], i32, &str)] = &[
        (&[], 2, "nothing to do"),
        (&["--out", exists.to_str().unwrap()], 2, "exists.mcap"),
        (&["--out", link.to_str().unwrap()], 2, "symbolic link"),
        (&["--out", dangling.to_str().unwrap()], 2, "symbolic link"),
        (&["--out", fifo.to_str().unwrap()], 2, "FIFO"),
        // a directory, named with or without its trailing slash
        (&["--out", dir_slash.as_str()], 2, "directory"),
        (&["--out", dir_slash.trim_end_matches('/')], 2, "directory"),
        (&["--echo", "--ready-file", ready_fifo.to_str().unwrap()], 2, "--ready-file"),
        // an existing file would say "ready" before the recorder is, and would be truncated
        (&["--echo", "--ready-file", exists.to_str().unwrap()], 2, "--ready-file"),
        (&["--echo", "--meta", "novalue"], 2, "--meta"),
        (&["--echo", "--meta", "host=x"], 2, "--meta"),
        (&["--echo", "--duration-s", "0"], 2, "--duration-s"),
        (&["--echo", "--prefix", "a/b"], 2, "prefix"),
        (&["--out", "/nonexistent-dir/x.mcap"], 1, "/nonexistent-dir/x.mcap"),
        // a full disk
        (&["--out", "/dev/full"], 1, "/dev/full"),
        (&["--out", "/dev/full"], 1, "No space left on device"),
    ];
    for (args, code, word) in cases {
        let mut c = command("recorder");
        if !args.contains(&"--prefix") {
            c.args(["--prefix", &prefix]);
        }
        c.args(*args);
        if !args.contains(&"--duration-s") {
            c.args(["--duration-s", "0.2"]);
        }
        let o = run("recorder", c);
        expect_exit(&format!("recorder {args:?}"), &o, *code, &[word]);
    }
    assert_eq!(std::fs::read_to_string(&exists).unwrap(), "keep me", "an existing file is never touched");
    assert_eq!(std::fs::read_to_string(&precious).unwrap(), "precious", "nor one a link points at");
    assert!(!dir.join("elsewhere.mcap").exists(), "nor is a dangling link's target created");
    // rehearse --record in a folder that is not there is bad input before anything is made;
    // one the recorder cannot write (/proc) fails before the loop starts; both name the file
    let out = run("rehearse", rehearse_cmd(&dir.join("run"), &prefix, &["--record", "/nonexistent-dir/x.mcap"]));
    expect_exit("rehearse --record in a missing folder", &out, 2, &["/nonexistent-dir/x.mcap", "not a folder"]);
    assert!(!dir.join("run").exists(), "the run's folder was made");
    let out = run("rehearse", rehearse_cmd(&dir.join("run"), &prefix, &["--record", "/proc/x.mcap"]));
    expect_exit("rehearse --record unwritable", &out, 1, &["/proc/x.mcap"]);
    assert!(!dir.join("run/plant/plant.csv").exists(), "the loop did not start");
}

/// `controller run --on-outside-design safe-state`, recorded: the answers from the detection
/// on are safe-state commands, which the replay counts and does not feed, and every answer
/// before them replays bit for bit (lockstep). Latched, the loop runs at tens of us a step
/// and the recorder does not keep every sample (it may miss some when a loop outpaces it):
/// the counts are checked against what the file holds. Before the latch the law solves with
/// clarabel (about 90 ms a step, as in the first test here: the recorder would have to be held
/// off for 0.4 s to miss a state); should it miss one all the same, the law's history differs
/// from there on, so the answers are compared bit for bit up to the first state missing.
#[test]
fn a_recorded_safe_state_latch_replays_the_law_up_to_it_and_counts_the_safe_answers() {
    let dir = TempDir::new("recsafe");
    let prefix = unique_prefix("recsafe");
    let file = dir.join("safe.mcap");
    let recorder = start_recorder(&dir, &prefix, &["--out", file.to_str().unwrap()]);
    let mut c = command("controller");
    c.args(["run", "--solver", "clarabel", "--on-outside-design", "safe-state", "--prefix", &prefix, "--plant-timeout-s", "30", "--out"]).arg(dir.join("controller"));
    let controller = Proc::spawn("controller run", c);
    let mut p = command("plant");
    p.args(["--mass-scale", "2", "--prefix", &prefix, "--out"]).arg(dir.join("plant"));
    expect_success("plant", &Proc::spawn("plant", p).finish());
    expect_success("controller run", &controller.finish());
    recorder.signal(libc::SIGTERM);
    let stopped = recorder.finish();
    assert!(matches!(stopped.status.code(), Some(0 | 143)), "recorder: {stopped:?}");
    let safe = read_json(&dir.join("controller/summary.json"))["safe_state_commands"].as_u64().unwrap();
    assert!(safe > 0 && safe < 200, "outside_design raised part way: {safe} safe-state commands");
    let (o, r) = replay(&file, &["--solver", "clarabel"], &dir.join("r.json"));
    let n = |k: &str| r[k].as_u64().unwrap_or_else(|| panic!("{k}: {r}\n{}", String::from_utf8_lossy(&o.stderr)));
    assert!((1..=safe).contains(&n("safe_state_answers")), "{r}");
    assert!((1..=200 - safe).contains(&n("compared")), "{r}");
    assert_eq!(n("compared") + n("safe_state_answers") + n("open_loop_answers") + n("unanswered_states"), n("states") - n("final_states"), "every recorded state accounted for: {r}");
    // the first state the recorder did not keep before the latch (the first safe command), if any
    let rec = read_back(&file);
    let seqs: Vec<u64> = messages(&rec, &format!("{prefix}/labmate/state")).iter().map(|m| m["fields"]["seq"].as_u64().unwrap()).collect();
    let latch = messages(&rec, &format!("{prefix}/labmate/torque"))
        .iter()
        .find(|m| m["fields"]["flags"].as_u64().unwrap() & u64::from(shared::contract::torque_flags::SAFE_COMMAND) != 0)
        .map(|m| m["fields"]["answers_seq"].as_u64().unwrap())
        .expect("a safe-state command recorded");
    let missing = seqs.iter().enumerate().find(|(k, s)| **s != *k as u64).map(|(k, _)| k as u64).filter(|&g| g < latch);
    match missing {
        None => {
            expect_success("replay of a safe-state latch", &o);
            assert_eq!((n("differing"), n("verdict_mismatches")), (0, 0), "every state before the latch recorded: {r}");
        }
        Some(gap) => {
            eprintln!("the recorder missed state {gap}, before the latch at {latch}: compared up to it");
            if let Some(first) = r["first_difference"]["seq"].as_u64() {
                assert!(first >= gap, "a difference at seq {first}, before the first state missing ({gap}): {r}");
            }
        }
    }
}
