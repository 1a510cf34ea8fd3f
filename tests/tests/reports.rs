//! What a rehearsal leaves for a test record: `report.md` with the verdict, the criteria, the
//! configuration and the provenance; `--criteria` deciding exit 5; `--out` that will not mix
//! two runs; a new folder per run without `--out`.

use std::path::Path;
use std::time::{Duration, Instant};

use testkit::{command, expect_exit, expect_success, read_json, run, unique_prefix, Proc, TempDir};

/// A short lockstep rehearsal (5 steps) on its own prefix, with the given output options.
fn rehearse(out_args: &[&str], extra: &[&str]) -> std::process::Command {
    rehearse_for("0.5", out_args, extra)
}

/// The same for `duration` simulated seconds.
fn rehearse_for(duration: &str, out_args: &[&str], extra: &[&str]) -> std::process::Command {
    let mut c = command("rehearse");
    c.args(["--duration", duration, "--no-plots", "--prefix", &unique_prefix("rep")]).args(out_args).args(extra);
    c
}

/// Keys (at any depth) that are jq keywords, so that `jq '{key}'` would not parse.
fn jq_keyword_keys(v: &serde_json::Value) -> Vec<String> {
    const JQ_KEYWORDS: [&str; 18] = ["def", "as", "if", "then", "elif", "else", "end", "reduce", "foreach", "try", "catch", "label", "import", "include", "and", "or", "not", "__loc__"];
    match v {
        serde_json::Value::Object(m) => m.iter().flat_map(|(k, v)| JQ_KEYWORDS.contains(&k.as_str()).then(|| k.clone()).into_iter().chain(jq_keyword_keys(v))).collect(),
        serde_json::Value::Array(a) => a.iter().flat_map(jq_keyword_keys).collect(),
        _ => Vec::new(),
    }
}

fn read(path: &Path) -> String {
    std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

#[test]
fn a_run_writes_an_attachable_report_and_failed_criteria_exit_5_after_writing_everything() {
    let dir = TempDir::new("report");
    let (pass, fail) = (dir.join("pass"), dir.join("fail"));
    let p = pass.to_str().unwrap();
    let out = run("rehearse", rehearse(&["--out", p], &["--criteria", "late_torques<=0, steps==5, round_trip_us.p99<=1e9"]));
    expect_success("rehearse", &out);
    let md = read(&pass.join("report.md"));
    assert!(md.contains("**PASS: every process succeeded and all 3 criteria held** (exit 0)."), "{md}");
    for row in ["| `late_torques<=0` | 0 | pass |", "| `steps==5` | 5 | pass |", "| git commit |", "| PREEMPT_RT |", "| kernel | Linux ", "| command line | `"] {
        assert!(md.contains(row), "report.md lacks {row:?}:\n{md}");
    }
    // the configuration both processes read, and the one-screen report that went to stdout
    assert!(md.contains(&read(&pass.join("config.toml")).trim_end().to_string()));
    let stdout = String::from_utf8_lossy(&out.stdout);
    let tracking = stdout.lines().find(|l| l.contains("  tracking ")).expect("a tracking line on stdout");
    assert!(md.contains(tracking), "{md}");
    let s = read_json(&pass.join("summary.json"));
    assert_eq!(s["schema_version"], 2);
    for json in ["timing.json", "plant/summary.json", "controller/summary.json"] {
        assert_eq!(read_json(&pass.join(json))["schema_version"], 2, "{json}");
    }
    // no key anywhere in a record is a jq keyword (`jq '{end}'` is a syntax error)
    for json in ["summary.json", "timing.json", "plant/summary.json", "controller/summary.json"] {
        let bad = jq_keyword_keys(&read_json(&pass.join(json)));
        assert!(bad.is_empty(), "{json} has jq keywords as keys: {bad:?}");
    }
    assert_eq!((s["outcomes"]["plant"].as_str(), s["outcomes"]["controller"].as_str()), (Some("completed"), Some("completed")), "{s}");
    assert_eq!(s["criteria"][1], serde_json::json!({"criterion": "steps==5", "value": 5.0, "pass": true}));
    let prov = &s["provenance"];
    assert!(prov["command_line"].as_str().unwrap().contains("--criteria"), "{prov}");
    assert!(prov["started_utc"].as_str().unwrap().ends_with('Z') && prov["cpus_online"].as_u64() >= Some(1), "{prov}");

    // an unmet bound and a figure the run does not have: exit 5, and every output is there
    let f = fail.to_str().unwrap();
    let out = run("rehearse", rehearse(&["--out", f], &["--criteria", "late_torques<=0,round_trip_us.p99<0.001,no_such.figure<=1"]));
    expect_exit("rehearse with failing criteria", &out, 5, &["CRITERIA FAILED", "round_trip_us.p99<0.001", "no_such.figure<=1"]);
    let md = read(&fail.join("report.md"));
    assert!(md.contains("**FAIL: 2 of 3 criteria failed; every process succeeded** (exit 5)."), "{md}");
    assert!(md.contains("| `no_such.figure<=1` | not in this run's figures | FAIL |"), "{md}");
    let s = read_json(&fail.join("summary.json"));
    assert_eq!(s["exit_codes"], serde_json::json!({"plant": 0, "controller": 0}));
    assert_eq!(s["criteria"].as_array().unwrap().iter().filter(|c| c["pass"] == false).count(), 2);
    assert_eq!(read(&fail.join("trajectory.csv")).lines().count(), 6, "header and 5 rows");
}

/// A reader of the screen that goes away (`rehearse | head -c 10`) changes nothing: the run
/// completes with exit 0 and report.md is written (println! panicked with exit 101 before it).
#[test]
fn a_closed_stdout_does_not_fail_the_run_or_lose_the_report() {
    use std::io::Read;
    let dir = TempDir::new("pipe");
    let out = dir.join("run");
    let mut c = rehearse(&["--out", out.to_str().unwrap()], &["--solver", "ipm"]);
    c.stdout(std::process::Stdio::piped()).stderr(std::process::Stdio::null());
    let mut child = c.spawn().unwrap();
    let mut first = [0u8; 10];
    child.stdout.take().unwrap().read_exact(&mut first).unwrap();
    // the read end is closed here: every later write to stdout fails with EPIPE
    let t0 = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        assert!(t0.elapsed() < Duration::from_secs(120), "rehearse did not end");
        std::thread::sleep(Duration::from_millis(50));
    };
    assert_eq!(status.code(), Some(0), "{status:?}");
    assert!(read(&out.join("report.md")).contains("(exit 0)"), "report.md");
}

#[test]
fn malformed_criteria_are_bad_input_before_anything_starts() {
    let dir = TempDir::new("badcrit");
    for (criteria, word) in [
        ("late_torques=0", "no comparison"),
        ("late torques<=0", "figure name"),
        ("late_torques<=nan", "finite"),
        ("", "empty item"),
        ("late_torques<=0,", "empty item"),
        ("late_torques<=1e-400", "too small"),
    ] {
        let out_dir = dir.join("never");
        let t = Instant::now();
        let out = run("rehearse", rehearse(&["--out", out_dir.to_str().unwrap()], &["--criteria", criteria]));
        expect_exit(&format!("--criteria {criteria}"), &out, 2, &["--criteria", word]);
        assert!(t.elapsed() < Duration::from_secs(5), "refused only after {:?}", t.elapsed());
        assert!(!out_dir.exists(), "{criteria}: the output folder was created");
    }
}

#[test]
fn an_out_holding_an_earlier_run_is_refused_whole_unless_replace_is_given() {
    let dir = TempDir::new("reuse");
    let out_dir = dir.join("run");
    let o = out_dir.to_str().unwrap();
    expect_success("first rehearse", &run("rehearse", rehearse(&["--out", o], &[])));
    let files = ["summary.json", "timing.json", "trajectory.csv", "config.toml", "report.md", "plant/plant.csv", "controller/trajectory.csv", ".rehearse.lock"];
    let before: Vec<Vec<u8>> = files.iter().map(|f| std::fs::read(out_dir.join(f)).unwrap()).collect();
    std::fs::write(out_dir.join("notes.txt"), "the operator's own file").unwrap();

    let t = Instant::now();
    let out = run("rehearse", rehearse(&["--out", o], &[]));
    expect_exit("rehearse on an earlier run", &out, 2, &["--out", "earlier run", "--replace"]);
    assert!(t.elapsed() < Duration::from_secs(5), "refused only after {:?}", t.elapsed());
    for (f, b) in files.iter().zip(&before) {
        assert_eq!(&std::fs::read(out_dir.join(f)).unwrap(), b, "{f} changed by a refused run");
    }

    let out = run("rehearse", rehearse(&["--out", o, "--replace"], &[]));
    expect_success("rehearse --replace", &out);
    let old_pid = serde_json::from_slice::<serde_json::Value>(&before[0]).unwrap()["provenance"]["pid"].clone();
    assert_ne!(read_json(&out_dir.join("summary.json"))["provenance"]["pid"], old_pid, "the new run's summary");
    assert_eq!(read(&out_dir.join("notes.txt")), "the operator's own file", "--replace removes only a run's own files");
    // a folder with another tool's earlier run: refused, and the refused run leaves no lock
    let other = dir.join("other");
    std::fs::create_dir(&other).unwrap();
    std::fs::write(other.join("trajectory.csv"), "t\n").unwrap();
    let out = run("rehearse", rehearse(&["--out", other.to_str().unwrap()], &[]));
    expect_exit("rehearse on another run", &out, 2, &["--out", "earlier run"]);
    let left: Vec<_> = std::fs::read_dir(&other).unwrap().map(|e| e.unwrap().file_name()).collect();
    assert_eq!(left, ["trajectory.csv"], "a refused run left something in the folder");
    // --replace without --out has nothing to replace
    expect_exit("--replace alone", &run("rehearse", rehearse(&["--replace"], &[])), 2, &["--out"]);
}

#[test]
fn without_out_each_run_gets_a_new_folder_the_newest_kept_and_latest_pointing_at_it() {
    let dir = TempDir::new("roots");
    let root = dir.join("runs");
    let r = root.to_str().unwrap();
    let mut made = Vec::new();
    for _ in 0..3 {
        let out = run("rehearse", rehearse(&["--out-root", r, "--keep-runs", "2"], &[]));
        expect_success("rehearse --out-root", &out);
        let latest = std::fs::canonicalize(root.join("latest")).unwrap();
        assert!(latest.join("report.md").is_file() && latest.join("summary.json").is_file());
        assert!(String::from_utf8_lossy(&out.stdout).contains(&latest.file_name().unwrap().to_string_lossy().to_string()), "the report names its folder");
        made.push(latest);
    }
    assert!(made[0] != made[1] && made[1] != made[2], "{made:?}");
    let mut runs: Vec<_> = std::fs::read_dir(&root).unwrap().map(|e| e.unwrap().path()).filter(|p| p.is_dir() && !p.ends_with("latest")).collect();
    runs.sort();
    let kept: Vec<_> = runs.iter().map(|p| std::fs::canonicalize(p).unwrap()).collect();
    assert_eq!(kept, made[1..].to_vec(), "the two newest runs are kept");
}

#[test]
fn a_rehearse_that_only_inherits_cargos_variables_does_not_rebuild() {
    // what a test's or a script's child under `cargo test` sees: cargo's variables of another
    // package. A rebuild from there recompiled with another feature set and blocked on the
    // outer build's lock; a cargo that cannot run shows whether one is attempted.
    let dir = TempDir::new("nocargo");
    let mut c = rehearse(&["--out", dir.join("run").to_str().unwrap()], &[]);
    c.env("CARGO", "/nonexistent/cargo").env("CARGO_MANIFEST_DIR", dir.path()).env("CARGO_PKG_NAME", "loop-tests");
    let out = run("rehearse", c);
    expect_success("rehearse under another package's cargo variables", &out);
    assert!(!String::from_utf8_lossy(&out.stderr).contains("building"), "{}", String::from_utf8_lossy(&out.stderr));
}

#[test]
fn a_long_run_shows_its_status_every_few_seconds_off_a_terminal_and_quiet_shows_none() {
    // 7 s of wall clock (28 s simulated at time scale 4), with and without --quiet, at once
    let dir = TempDir::new("status");
    let runs: Vec<_> = [("shown", false), ("quiet", true)]
        .into_iter()
        .map(|(name, quiet)| {
            let out_dir = dir.join(name);
            let mut c = rehearse_for("28", &["--out", out_dir.to_str().unwrap()], &["--mode", "realtime", "--time-scale", "4", "--solver", "ipm"]);
            if quiet {
                c.arg("--quiet");
            }
            std::thread::spawn(move || run("rehearse", c))
        })
        .collect();
    let outs: Vec<_> = runs.into_iter().map(|h| h.join().unwrap()).collect();
    for out in &outs {
        expect_success("rehearse realtime", out);
    }
    let shown = String::from_utf8_lossy(&outs[0].stderr);
    let lines: Vec<&str> = shown.lines().filter(|l| l.starts_with("rehearse: status ")).collect();
    assert!(!lines.is_empty(), "no status line in:\n{shown}");
    for l in &lines {
        assert!(l.contains("/280 periods (") && l.contains(" s elapsed") && l.contains("answered ") && l.contains("round trip p99 so far"), "{l}");
    }
    assert!(!String::from_utf8_lossy(&outs[1].stderr).contains("rehearse: status"), "--quiet printed a status");
}

#[test]
fn offline_and_table_show_their_status_off_a_terminal_and_quiet_shows_none() {
    let dir = TempDir::new("work-status");
    for quiet in [false, true] {
        let tag = if quiet { "quiet" } else { "shown" };
        let mut offline = command("controller");
        offline.args(["offline", "--solver", "ipm", "--duration", "2", "--out"]).arg(dir.join(format!("offline-{tag}")));
        let mut table = command("controller");
        table.args(["table", "--out"]).arg(dir.join(format!("table-{tag}.json")));
        if quiet {
            offline.arg("--quiet");
            table.arg("--quiet");
        }
        let (offline, table) = std::thread::scope(|s| {
            let table = s.spawn(|| run("controller table", table));
            (run("controller offline", offline), table.join().unwrap())
        });
        expect_success("controller offline", &offline);
        expect_success("controller table", &table);
        let (offline, table) = (String::from_utf8_lossy(&offline.stderr).into_owned(), String::from_utf8_lossy(&table.stderr).into_owned());
        // off a terminal: a line every few seconds and one when each piece of work ends
        let status = |text: &str, lead: &str| text.lines().filter(|l| l.starts_with(lead)).map(str::to_string).collect::<Vec<_>>();
        let offline_lines = status(&offline, "controller offline: 20/20 steps, ");
        let table_lines = status(&table, "controller table: ");
        if quiet {
            assert!(offline_lines.is_empty() && !table.contains(" levels, "), "--quiet printed a status:\n{offline}\n{table}");
        } else {
            assert_eq!(offline_lines.len(), 3, "one final line per case:\n{offline}");
            for (i, l) in offline_lines.iter().enumerate() {
                assert!(l.contains(" s elapsed; ") && l.contains(&format!("case {}/3", i + 1)), "{l}");
            }
            assert!(table_lines.iter().any(|l| l.contains(" levels, ") && l.contains(" s elapsed")), "{table}");
        }
    }
}

/// A stop asked for during the merge (SIGINT once the merged summary.json is written, while
/// the figures are drawn): the merge goes on, every output is whole, and the exit code and
/// the report's verdict say the run was stopped (130), not passed. A run whose merge ended
/// before the signal could be sent (a very slow test thread) is tried again.
#[test]
fn a_signal_during_the_merge_exits_128_plus_n_with_every_output_whole() {
    let dir = TempDir::new("lastsig");
    for attempt in 0..5 {
        let out_dir = dir.join(format!("run{attempt}"));
        // figures on: the merge then takes a while (they are drawn after summary.json)
        let mut c = command("rehearse");
        c.args(["--duration", "0.5", "--solver", "ipm", "--prefix", &unique_prefix("lastsig"), "--out"]).arg(&out_dir);
        let mut p = Proc::spawn("rehearse", c);
        let t0 = Instant::now();
        while !out_dir.join("summary.json").is_file() {
            assert!(t0.elapsed() < Duration::from_secs(60), "the merge wrote no summary");
            std::thread::sleep(Duration::from_millis(2));
        }
        // still merging: the report (written once the exit code is decided) is not there yet
        let merging = !out_dir.join("report.md").exists() && p.child.as_mut().is_some_and(|c| c.try_wait().ok().flatten().is_none());
        if merging {
            p.signal(libc::SIGINT);
        }
        let out = p.finish();
        if !merging {
            continue;
        }
        assert_eq!(out.status.code(), Some(130), "stderr:\n{}", String::from_utf8_lossy(&out.stderr));
        let summary = read_json(&out_dir.join("summary.json"));
        assert!(summary["provenance"].is_object() && summary["criteria"].is_array(), "{summary}");
        assert!(std::fs::read_dir(&out_dir).unwrap().flatten().any(|e| e.path().extension().is_some_and(|x| x == "png")), "the figures were drawn");
        let report = read(&out_dir.join("report.md"));
        assert!(report.contains("130"), "{report}");
        return;
    }
    panic!("in 5 runs the merge always ended before the test could signal it");
}
