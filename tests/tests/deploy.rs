//! The deployment in `deploy/` against the code: the systemd units pass `systemd-analyze
//! verify`; their command lines, run as systemd would run them (environment file, `${VAR}` and
//! `$VAR`, `%t` and `%S`), run the loop; the processes' notifications, received on fake
//! `NOTIFY_SOCKET`s, say READY=1 once the endpoint exists and WATCHDOG=1 at the bounded rate
//! from the loop, and none while the loop is stalled (`--fault stall`) or stopped (SIGSTOP).

use std::collections::HashMap;
use std::os::fd::AsRawFd;
use std::os::unix::net::UnixDatagram;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime};

use testkit::{bin, build_once, command, expect_exit, read_json, run, u64_at, unique_prefix, workspace_root, Proc, TempDir};

const UNITS: [&str; 4] = ["labmate.target", "labmate-plant.service", "labmate-controller.service", "two-host/labmate-bridge.service"];

fn deploy(name: &str) -> PathBuf {
    workspace_root().join("deploy").join(name)
}

/// The file name of a unit (the bridge's lives in deploy/two-host/).
fn unit_name(path: &str) -> &str {
    path.rsplit('/').next().unwrap()
}

fn read(path: &Path) -> String {
    std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// A unit's lines with continuations joined and comments dropped.
fn unit_lines(text: &str) -> Vec<String> {
    let mut lines = Vec::new();
    let mut cur = String::new();
    for l in text.lines() {
        let t = l.trim();
        if cur.is_empty() && (t.starts_with('#') || t.is_empty()) {
            continue;
        }
        match t.strip_suffix('\\') {
            Some(head) => cur.push_str(head),
            None => {
                cur.push_str(t);
                lines.push(std::mem::take(&mut cur));
            }
        }
    }
    lines
}

/// Every value of `key=` in a unit.
fn directive(text: &str, key: &str) -> Vec<String> {
    unit_lines(text).iter().filter_map(|l| l.strip_prefix(&format!("{key}=")).map(|v| v.trim().to_string())).collect()
}

fn one(text: &str, key: &str) -> String {
    let v = directive(text, key);
    assert_eq!(v.len(), 1, "{key}= should be set once: {v:?}");
    v[0].clone()
}

#[test]
fn units_pass_systemd_analyze_verify_and_say_what_the_runbook_says() {
    build_once();
    let dir = TempDir::new("units");
    for u in UNITS {
        // the binaries where the test built them, not /opt/labmate/bin
        let text = read(&deploy(u)).replace("/opt/labmate/bin", &bin("plant").parent().unwrap().display().to_string());
        std::fs::write(dir.join(unit_name(u)), text).unwrap();
    }
    let units: Vec<PathBuf> = UNITS.iter().map(|u| dir.join(unit_name(u))).collect();
    let out = Command::new("systemd-analyze").arg("verify").args(&units).output().expect("systemd-analyze (package systemd, see deploy/setup-debian.sh)");
    let err = String::from_utf8_lossy(&out.stderr);
    // verify exits 0 on unknown keys and bad values, but says so: nothing may be said
    assert!(out.status.success() && err.trim().is_empty(), "systemd-analyze verify: {}\n{err}", out.status);

    let target = read(&deploy("labmate.target"));
    let wants = one(&target, "Wants");
    let runbook = read(&deploy("RUNBOOK.md"));
    for svc in ["labmate-plant.service", "labmate-controller.service", "two-host/labmate-bridge.service"] {
        let text = read(&deploy(svc));
        assert!(wants.contains(unit_name(svc)), "labmate.target does not start {svc}");
        assert_eq!(one(&text, "PartOf"), "labmate.target", "{svc}");
        // one iceoryx2 domain on a host: every unit's root inside the same private directory
        let runtime_dir = one(&text, "RuntimeDirectory");
        assert!(one(&text, "ExecStart").contains(&format!("--iceoryx2-root %t/{runtime_dir}/iceoryx2 ")), "{svc}");
        assert_eq!(runtime_dir, "labmate", "{svc}");
        assert_eq!(one(&text, "RuntimeDirectoryMode"), "0700", "{svc}");
        assert_eq!(one(&text, "RuntimeDirectoryPreserve"), "yes", "{svc}: the others may still use it");
        if svc.contains("bridge") {
            continue;
        }
        assert_eq!(one(&text, "Type"), "notify", "{svc}");
        assert_eq!(one(&text, "Restart"), "on-failure", "{svc}");
        let prevent = one(&text, "RestartPreventExitStatus");
        assert!(prevent.split_whitespace().any(|c| c == "2"), "{svc}: bad input (2) must not restart");
        assert!(runbook.contains(&format!("RestartPreventExitStatus={prevent}")), "RUNBOOK does not state {svc}'s RestartPreventExitStatus={prevent}");
        let watchdog = one(&text, "WatchdogSec");
        assert!(runbook.contains(&format!("WatchdogSec={watchdog}")), "RUNBOOK does not state WatchdogSec={watchdog}");
        assert!(directive(&text, "StartLimitBurst").len() == 1 && directive(&text, "StartLimitIntervalSec").len() == 1, "{svc}: restart limits");
    }
    assert_eq!(one(&read(&deploy("labmate-controller.service")), "After"), "labmate-plant.service");
    // each environment file defines every variable the units of its layout use
    for (env, units) in [
        ("labmate.env", &["labmate-plant.service", "labmate-controller.service"][..]),
        ("two-host/host-a.env", &["labmate-plant.service", "two-host/labmate-bridge.service"][..]),
        ("two-host/host-b.env", &["labmate-controller.service", "two-host/labmate-bridge.service"][..]),
    ] {
        let vars = env_file(&deploy(env));
        for u in units {
            let argv = exec_start(u, &vars, Path::new("/run"), Path::new("/var/lib"));
            assert!(argv.iter().all(|a| !a.is_empty() && !a.contains('$')), "{u} with {env}: {argv:?}");
        }
    }
}

/// `KEY=value` lines of the environment file.
fn env_file(path: &Path) -> HashMap<String, String> {
    read(path)
        .lines()
        .filter(|l| !l.trim_start().starts_with('#'))
        .filter_map(|l| l.split_once('='))
        .map(|(k, v)| (k.trim().to_string(), v.trim().to_string()))
        .collect()
}

/// ExecStart= as systemd runs it: `${VAR}` one argument, `$VAR` split on spaces, `%t` / `%S`.
fn exec_start(unit: &str, env: &HashMap<String, String>, run_dir: &Path, state_dir: &Path) -> Vec<String> {
    let line = one(&read(&deploy(unit)), "ExecStart");
    let mut argv = Vec::new();
    for word in line.split_whitespace() {
        let word = word.replace("%t", &run_dir.display().to_string()).replace("%S", &state_dir.display().to_string());
        if let Some(name) = word.strip_prefix('$').filter(|n| !n.starts_with('{')) {
            argv.extend(env[name].split_whitespace().map(String::from));
            continue;
        }
        let mut w = word.clone();
        while let Some(start) = w.find("${") {
            let end = start + w[start..].find('}').expect("closing brace");
            let name = &w[start + 2..end];
            w = format!("{}{}{}", &w[..start], env.get(name).unwrap_or_else(|| panic!("{unit}: ${{{name}}} not in labmate.env")), &w[end + 1..]);
        }
        argv.push(w);
    }
    argv
}

/// One datagram received on a fake NOTIFY_SOCKET, with the kernel's receive stamp
/// (SO_TIMESTAMPNS, CLOCK_REALTIME): immune to the test thread's own scheduling delays.
#[derive(Debug, Clone)]
struct Note {
    at_s: f64,
    text: String,
}

struct NotifySocket {
    path: PathBuf,
    notes: Arc<Mutex<Vec<Note>>>,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

fn realtime_s(t: SystemTime) -> f64 {
    t.duration_since(SystemTime::UNIX_EPOCH).unwrap().as_secs_f64()
}

/// Receives one datagram with its SCM_TIMESTAMPNS stamp (None on timeout).
fn recv_stamped(sock: &UnixDatagram) -> Option<Note> {
    let mut buf = [0u8; 512];
    let mut cmsg = [0u64; 16];
    let mut iov = libc::iovec { iov_base: buf.as_mut_ptr().cast(), iov_len: buf.len() };
    // SAFETY: a zeroed msghdr pointing at live buffers of the stated sizes.
    let mut msg: libc::msghdr = unsafe { std::mem::zeroed() };
    msg.msg_iov = &mut iov;
    msg.msg_iovlen = 1;
    msg.msg_control = cmsg.as_mut_ptr().cast();
    msg.msg_controllen = std::mem::size_of_val(&cmsg);
    // SAFETY: recvmsg on our socket with the buffers above.
    let n = unsafe { libc::recvmsg(sock.as_raw_fd(), &mut msg, 0) };
    if n < 0 {
        return None;
    }
    let mut at_s = realtime_s(SystemTime::now());
    // SAFETY: walking the control messages the kernel wrote into `cmsg`.
    unsafe {
        let mut c = libc::CMSG_FIRSTHDR(&msg);
        while !c.is_null() {
            if (*c).cmsg_level == libc::SOL_SOCKET && (*c).cmsg_type == libc::SCM_TIMESTAMPNS {
                let ts: libc::timespec = std::ptr::read_unaligned(libc::CMSG_DATA(c).cast());
                at_s = ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9;
            }
            c = libc::CMSG_NXTHDR(&msg, c);
        }
    }
    Some(Note { at_s, text: String::from_utf8_lossy(&buf[..n as usize]).into_owned() })
}

impl NotifySocket {
    fn bind(path: PathBuf) -> NotifySocket {
        let sock = UnixDatagram::bind(&path).unwrap();
        let on: libc::c_int = 1;
        // SAFETY: setsockopt with a valid int option on our socket.
        let rc = unsafe { libc::setsockopt(sock.as_raw_fd(), libc::SOL_SOCKET, libc::SO_TIMESTAMPNS, (&on as *const libc::c_int).cast(), 4) };
        assert_eq!(rc, 0, "SO_TIMESTAMPNS");
        sock.set_read_timeout(Some(Duration::from_millis(50))).unwrap();
        let notes = Arc::new(Mutex::new(Vec::new()));
        let stop = Arc::new(AtomicBool::new(false));
        let (n, s) = (notes.clone(), stop.clone());
        let thread = std::thread::spawn(move || {
            while !s.load(Ordering::Relaxed) {
                if let Some(note) = recv_stamped(&sock) {
                    n.lock().unwrap().push(note);
                }
            }
        });
        NotifySocket { path, notes, stop, thread: Some(thread) }
    }

    fn notes(&self) -> Vec<Note> {
        self.notes.lock().unwrap().clone()
    }

    /// Waits (bounded) until a note with `text` arrived.
    fn wait_for(&self, text: &str, limit: Duration) -> bool {
        let give_up = Instant::now() + limit;
        while Instant::now() < give_up {
            if self.notes().iter().any(|n| n.text == text) {
                return true;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        false
    }

    fn finish(mut self) -> Vec<Note> {
        std::thread::sleep(Duration::from_millis(100));
        self.stop.store(true, Ordering::Relaxed);
        self.thread.take().unwrap().join().unwrap();
        self.notes()
    }
}

/// Files of the run prefix under the iceoryx2 root (`services/`, `nodes/<id>/`).
fn iox_files(root: &Path, prefix: &str, sub: &str) -> usize {
    let tag = shared::contract::iceoryx2_prefix(prefix);
    testkit::files_under(&root.join(sub)).iter().filter(|p| p.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.starts_with(&tag))).count()
}

/// True when this process may take SCHED_FIFO (the units' `--strict-rt` needs it).
fn fifo_allowed() -> bool {
    std::thread::spawn(|| {
        // SAFETY: scheduling calls on this short-lived thread only.
        unsafe {
            let p = libc::sched_param { sched_priority: 1 };
            let ok = libc::sched_setscheduler(0, libc::SCHED_FIFO, &p) == 0;
            let p0 = libc::sched_param { sched_priority: 0 };
            libc::sched_setscheduler(0, libc::SCHED_OTHER, &p0);
            ok
        }
    })
    .join()
    .unwrap()
}

/// Pet times of one process; checks the rate bound and returns the gaps between pets.
fn pet_gaps(who: &str, notes: &[Note], interval_s: f64) -> Vec<(f64, f64)> {
    let ready: Vec<&Note> = notes.iter().filter(|n| n.text == "READY=1").collect();
    assert_eq!(ready.len(), 1, "{who}: one READY=1: {notes:?}");
    let pets: Vec<f64> = notes.iter().filter(|n| n.text == "WATCHDOG=1").map(|n| n.at_s).collect();
    let first_pet = pets.first().copied().unwrap_or(f64::INFINITY);
    assert!(ready[0].at_s <= first_pet, "{who}: READY=1 must come before any WATCHDOG=1");
    assert!(pets.len() >= 5, "{who}: only {} pets: {notes:?}", pets.len());
    let gaps: Vec<(f64, f64)> = pets.windows(2).map(|w| (w[0], w[1] - w[0])).collect();
    for (at, g) in &gaps {
        // the sender spaces pets by >= interval on CLOCK_MONOTONIC; 20 % for the stamps' noise
        assert!(*g >= 0.8 * interval_s, "{who}: two pets {g:.3} s apart at {at:.3}, closer than the {interval_s} s bound");
    }
    gaps
}

/// The run folders under an `--out-root`.
fn run_folders(root: &Path) -> Vec<PathBuf> {
    std::fs::read_dir(root).unwrap().map(|e| e.unwrap().path()).filter(|p| p.is_dir()).collect()
}

/// Panics with what a process that never said READY=1 printed.
fn failed_start(p: Proc, sock: &NotifySocket) -> ! {
    p.signal(libc::SIGKILL);
    let name = p.name.clone();
    let out = p.finish();
    panic!("{name}: no READY=1 ({}; notes {:?}):\n{}", out.status, sock.notes(), String::from_utf8_lossy(&out.stderr));
}

#[test]
fn unit_command_lines_run_the_loop_and_notify_readiness_and_the_watchdog_from_the_loop() {
    build_once();
    let dir = TempDir::new("units");
    // %t short, as /run is: iceoryx2's socket paths must fit in 107 bytes with the prefix
    let short = TempDir(PathBuf::from(format!("/tmp/lmsd{}", std::process::id())));
    std::fs::create_dir_all(short.path()).unwrap();
    let (run_dir, state_dir) = (short.to_path_buf(), dir.join("state"));
    let prefix = unique_prefix("sd");
    let mut env = env_file(&deploy("labmate.env"));
    // realtime.toml's placement names CPUs 2 and 3 (validated even when the options override)
    let config = dir.join("realtime.toml");
    std::fs::write(&config, read(&deploy("realtime.toml")).replace("cpu = 2", "cpu = 0").replace("cpu = 3", "cpu = 1")).unwrap();
    // the rig's values for this machine: its CPUs, low priorities, a short accelerated run;
    // the plant stalls 2.5 s at step 100 (1 s into the loop)
    for (k, v) in [
        ("LABMATE_PREFIX", prefix.clone()),
        ("LABMATE_CONFIG", config.display().to_string()),
        ("LABMATE_PLANT_CPU", "0".into()),
        ("LABMATE_CONTROLLER_CPU", "1".into()),
        ("LABMATE_PLANT_PRIORITY", "10".into()),
        ("LABMATE_CONTROLLER_PRIORITY", "9".into()),
        ("LABMATE_KEEP_RUNS", "3".into()),
        ("LABMATE_PLANT_ARGS", "--mode realtime --time-scale 10 --duration 100 --hold hold-last --fault stall --fault-step 100 --fault-ms 2500".into()),
        ("LABMATE_CONTROLLER_ARGS", "--gain-update sync --solver ipm".into()),
    ] {
        assert!(env.contains_key(k), "labmate.env lacks {k}");
        env.insert(k.into(), v);
    }
    let rt_ok = fifo_allowed();
    if !rt_ok {
        eprintln!("SCHED_FIFO refused here: running the unit lines without --strict-rt (refusals are warnings)");
    }
    // WatchdogSec=1s instead of the units' 5 s: the same rule at a rate a test can afford
    let watchdog_usec = 1_000_000u64;
    let interval_s = watchdog_usec as f64 * 1e-6 / 4.0;
    let spawn = |unit: &str, sock: &NotifySocket| {
        let argv: Vec<String> = exec_start(unit, &env, &run_dir, &state_dir).into_iter().filter(|a| rt_ok || a != "--strict-rt").collect();
        let name = Path::new(&argv[0]).file_name().unwrap().to_str().unwrap().to_string();
        let mut c = command(&name);
        c.args(&argv[1..]).env("NOTIFY_SOCKET", &sock.path).env("WATCHDOG_USEC", watchdog_usec.to_string()).env_remove("WATCHDOG_PID");
        c.current_dir(dir.path());
        Proc::spawn(&name, c)
    };
    let iox_root = run_dir.join("labmate/iceoryx2");

    let plant_sock = NotifySocket::bind(dir.join("plant.notify"));
    let plant = spawn("labmate-plant.service", &plant_sock);
    if !plant_sock.wait_for("READY=1", Duration::from_secs(20)) {
        failed_start(plant, &plant_sock);
    }
    // READY=1 means: the endpoint exists (its services) and the run folder is claimed
    assert!(iox_files(&iox_root, &prefix, "services") >= 2, "plant READY=1 before its services exist under {}", iox_root.display());
    let plant_runs = run_folders(&state_dir.join("labmate/runs/plant"));
    assert!(plant_runs.len() == 1 && plant_runs[0].join(".plant.lock").is_file(), "{plant_runs:?}");
    let plant_nodes = iox_files(&iox_root, &prefix, "nodes");

    let ctrl_sock = NotifySocket::bind(dir.join("controller.notify"));
    let controller = spawn("labmate-controller.service", &ctrl_sock);
    if !ctrl_sock.wait_for("READY=1", Duration::from_secs(60)) {
        failed_start(controller, &ctrl_sock);
    }
    assert!(iox_files(&iox_root, &prefix, "nodes") > plant_nodes, "controller READY=1 before its node exists");

    // the controller stopped for 2.5 s mid-run (the plant's stall is over by then)
    std::thread::sleep(Duration::from_secs(4));
    let stopped_at = realtime_s(SystemTime::now());
    controller.signal(libc::SIGSTOP);
    std::thread::sleep(Duration::from_millis(2500));
    let continued_at = realtime_s(SystemTime::now());
    controller.signal(libc::SIGCONT);

    let (p_out, c_out) = (plant.finish(), controller.finish());
    expect_exit("plant", &p_out, 0, &[]);
    expect_exit("controller", &c_out, 0, &[]);
    let (p_notes, c_notes) = (plant_sock.finish(), ctrl_sock.finish());

    // plant: pets at the bounded rate, one silence as long as the stall, no other silence
    // systemd would take for a hang
    let gaps = pet_gaps("plant", &p_notes, interval_s);
    let longest = |g: &[(f64, f64)]| g.iter().map(|(_, g)| *g).fold(0.0, f64::max);
    let shortest = |g: &[(f64, f64)]| g.iter().map(|(_, g)| *g).fold(f64::INFINITY, f64::min);
    eprintln!("plant: {} pets, gaps {:.3}..{:.3} s", gaps.len() + 1, shortest(&gaps), longest(&gaps));
    let long: Vec<_> = gaps.iter().filter(|(_, g)| *g >= 2.5 - interval_s - 0.05).collect();
    assert_eq!(long.len(), 1, "plant: one silence for the 2.5 s stall: {gaps:?}");
    assert!(gaps.iter().all(|(_, g)| *g >= 2.0 || *g < watchdog_usec as f64 * 1e-6), "plant: a silence beyond WatchdogSec outside the stall: {gaps:?}");
    // controller: nothing while stopped, pets before and after
    let c_pets: Vec<f64> = c_notes.iter().filter(|n| n.text == "WATCHDOG=1").map(|n| n.at_s).collect();
    let during: Vec<f64> = c_pets.iter().copied().filter(|t| *t > stopped_at + 0.05 && *t < continued_at).collect();
    assert!(during.is_empty(), "controller petted while stopped: {during:?}");
    assert!(c_pets.iter().any(|t| *t < stopped_at) && c_pets.iter().any(|t| *t > continued_at), "{c_pets:?}");
    let gaps = pet_gaps("controller", &c_notes, interval_s);
    eprintln!("controller: {} pets, gaps {:.3}..{:.3} s (stopped {:.3} s)", gaps.len() + 1, shortest(&gaps), longest(&gaps), continued_at - stopped_at);
    assert!(gaps.iter().all(|(at, g)| *g < watchdog_usec as f64 * 1e-6 || (*at < continued_at && at + g > stopped_at)), "controller: a silence outside the stop: {gaps:?}");
    // both said they were stopping before they wrote their outputs
    assert!(p_notes.iter().any(|n| n.text == "STOPPING=1") && c_notes.iter().any(|n| n.text == "STOPPING=1"));

    // the run landed in its own folder, and petting cost the loop no allocation
    let s = read_json(&plant_runs[0].join("summary.json"));
    assert_eq!(s["outcome"], "completed", "{s}");
    assert_eq!(u64_at(&s, "/hot_path/allocations"), u64_at(&s, "/hot_path/publishes"), "plant hot path: {}", s["hot_path"]);
    assert!(u64_at(&s, "/faults/injected") == 1, "the stall was injected: {}", s["faults"]);
    let ctrl_runs = run_folders(&state_dir.join("labmate/runs/controller"));
    assert!(ctrl_runs.len() == 1 && ctrl_runs[0].join("summary.json").is_file(), "{ctrl_runs:?}");
}

#[test]
fn unusable_notification_environment_is_bad_input() {
    let dir = TempDir::new("notenv");
    for (bin_args, var, value) in [
        (&["plant"][..], "NOTIFY_SOCKET", "relative/notify"),
        (&["plant"][..], "NOTIFY_SOCKET", "/nonexistent/notify"),
        (&["controller", "run"][..], "NOTIFY_SOCKET", "/nonexistent/notify"),
    ] {
        let mut c = command(bin_args[0]);
        c.args(&bin_args[1..]).arg("--prefix").arg(unique_prefix("ne")).arg("--out").arg(dir.join("never")).env(var, value);
        let start = Instant::now();
        let out = run(bin_args[0], c);
        expect_exit(&format!("{bin_args:?} {var}={value}"), &out, 2, &[var]);
        assert!(start.elapsed() < Duration::from_secs(5), "refused after {:?}", start.elapsed());
    }
    let sock = UnixDatagram::bind(dir.join("ok.notify")).unwrap();
    let mut c = command("plant");
    c.arg("--prefix").arg(unique_prefix("ne")).arg("--out").arg(dir.join("never")).env("NOTIFY_SOCKET", dir.join("ok.notify")).env("WATCHDOG_USEC", "5s");
    expect_exit("plant WATCHDOG_USEC=5s", &run("plant", c), 2, &["WATCHDOG_USEC"]);
    drop(sock);
    assert!(!dir.join("never").exists(), "nothing written before the environment was checked");
}

/// The row `| label | n | ... |` of the report's latency table, as its cells.
fn report_row(report: &str, label: &str) -> Vec<String> {
    let line = report.lines().find(|l| l.starts_with(&format!("| {label} |"))).unwrap_or_else(|| panic!("no row {label:?} in:\n{report}"));
    line.trim_matches('|').split('|').map(|c| c.trim().to_string()).collect()
}

#[test]
fn measure_rt_checks_the_machine_and_reports_cyclictest_and_the_plant_side_by_side() {
    build_once();
    let dir = TempDir::new("mrt");
    let have_cyclictest = Command::new("sh").args(["-c", "command -v cyclictest"]).output().is_ok_and(|o| o.status.success());
    // with cyclictest when this machine has it, and as if it had not
    for (case, cyclictest) in [("with", "cyclictest"), ("without", "/nonexistent/cyclictest")] {
        let out_dir = dir.join(case);
        let mut c = Command::new(deploy("measure-rt.sh"));
        // a light rehearsal (2 s, the own IPM solver): at FIFO priority, a loop of heavy solves
        // would take a CPU from everything else on this machine
        c.args(["--ct-duration", "2", "--duration", "2", "--time-scale", "1", "--solver", "ipm", "--priority", "3", "--bin"])
            .arg(bin("rehearse").parent().unwrap())
            .arg("--out")
            .arg(&out_dir)
            .env("CYCLICTEST", cyclictest);
        let out = run("measure-rt.sh", c);
        testkit::expect_success("measure-rt.sh", &out);
        let report = read(&out_dir.join("report.md"));
        for check in ["| kernel |", "governor |", "isolated |", "| timer slack", "| RT throttling |"] {
            assert!(report.contains(check), "report lacks the check {check:?}:\n{report}");
        }
        // the plant's column is the rehearsal's own count of wake-ups
        let timing = read_json(&out_dir.join("rehearse/timing.json"));
        let plant = report_row(&report, "plant wakeup_jitter_us");
        assert_eq!(plant[1], timing["wakeup_jitter_us"]["n"].to_string(), "{report}");
        assert!(plant[1].parse::<u64>().unwrap() >= 15, "{report}");
        let ct = report_row(&report, "cyclictest");
        if case == "with" && have_cyclictest {
            // 2 s at 1 ms
            assert!(ct[1].parse::<u64>().is_ok_and(|n| n >= 1000), "cyclictest row: {ct:?}\n{report}");
        } else {
            assert_eq!(ct[1], "not measured", "{report}");
            assert!(report.contains("NOT RUN: cyclictest is not installed") || case == "with", "{report}");
        }
    }
    if !have_cyclictest {
        eprintln!("cyclictest is not installed here (rt-tests): only the report without it was checked");
    }
    let out = run("measure-rt.sh", {
        let mut c = Command::new(deploy("measure-rt.sh"));
        c.args(["--priority", "200"]);
        c
    });
    expect_exit("measure-rt.sh --priority 200", &out, 2, &["--priority"]);
}

/// The help text a command of the documentation is checked against.
fn help_of(cmd: &str, sub: Option<&str>) -> String {
    let mut c = match cmd {
        "measure-rt.sh" => Command::new(deploy("measure-rt.sh")),
        other => command(other),
    };
    if let Some(s) = sub {
        c.arg(s);
    }
    let out = c.arg("--help").output().unwrap();
    assert!(out.status.success(), "{cmd} --help");
    String::from_utf8_lossy(&out.stdout).into_owned()
}

#[test]
fn every_option_the_runbook_and_the_deployment_doc_use_exists() {
    build_once();
    let mut checked = 0;
    for doc in [deploy("RUNBOOK.md"), workspace_root().join("docs/deployment.md")] {
        let text = read(&doc);
        let mut in_code = false;
        let mut joined = Vec::new();
        let mut cur = String::new();
        for l in text.lines() {
            if l.trim_start().starts_with("```") {
                in_code = !in_code;
                continue;
            }
            if !in_code {
                continue;
            }
            match l.trim_end().strip_suffix('\\') {
                Some(head) => cur.push_str(head),
                None => {
                    cur.push_str(l);
                    joined.push(std::mem::take(&mut cur));
                }
            }
        }
        for line in joined {
            let words: Vec<&str> = line.split_whitespace().collect();
            for (i, w) in words.iter().enumerate() {
                let name = w.rsplit('/').next().unwrap();
                if !["plant", "controller", "rehearse", "measure-rt.sh"].contains(&name) || !w.contains('/') && name != "rehearse" {
                    continue;
                }
                let sub = (name == "controller").then(|| words.get(i + 1).copied()).flatten().filter(|s| !s.starts_with('-'));
                let help = help_of(name, sub);
                for opt in words[i + 1..].iter().take_while(|t| !["|", "&&", ";", "#"].contains(t)).filter(|t| t.starts_with("--")) {
                    let opt = opt.split('=').next().unwrap();
                    // the whole option, not a prefix of a longer one
                    let takes = help.match_indices(opt).any(|(at, _)| !help[at + opt.len()..].starts_with(|c: char| c.is_ascii_alphanumeric() || c == '-'));
                    assert!(takes, "{}: `{line}` uses {opt}, which {name} does not take", doc.display());
                    checked += 1;
                }
            }
        }
    }
    assert!(checked >= 20, "only {checked} options found in the documents' commands");
}

/// (comm, policy, Cpus_allowed_list) of each thread of `pid`.
fn threads(pid: i32) -> Vec<(String, i64, String)> {
    let mut v = Vec::new();
    for t in std::fs::read_dir(format!("/proc/{pid}/task")).into_iter().flatten().flatten() {
        let comm = std::fs::read_to_string(t.path().join("comm")).unwrap_or_default().trim().to_string();
        let stat = std::fs::read_to_string(t.path().join("stat")).unwrap_or_default();
        // fields after the ")" that closes comm: state is field 3, policy field 41
        let policy = stat.rsplit_once(')').and_then(|(_, rest)| rest.split_whitespace().nth(38)).and_then(|p| p.parse().ok()).unwrap_or(-1);
        let status = std::fs::read_to_string(t.path().join("status")).unwrap_or_default();
        let cpus = status.lines().find_map(|l| l.strip_prefix("Cpus_allowed_list:")).unwrap_or("").trim().to_string();
        v.push((comm, policy, cpus));
    }
    v
}

#[test]
fn runbook_the_async_worker_does_not_inherit_the_controllers_cpu_and_priority() {
    if !fifo_allowed() {
        eprintln!("SCHED_FIFO refused here: the RUNBOOK's statement on the async worker cannot be checked on this machine");
        return;
    }
    let runbook = read(&deploy("RUNBOOK.md"));
    assert!(!runbook.contains("inherits the controller's CPU and priority"), "the RUNBOOK's stale claim is back");
    let dir = TempDir::new("async");
    let prefix = unique_prefix("aw");
    let mut p = command("plant");
    p.args(["--mode", "realtime", "--time-scale", "10", "--duration", "30", "--prefix", &prefix]).arg("--out").arg(dir.join("plant"));
    let plant = Proc::spawn("plant", p);
    let mut c = command("controller");
    c.args(["run", "--gain-update", "async", "--solver", "ipm", "--cpu", "1", "--fifo-priority", "5", "--strict-rt", "--prefix", &prefix]).arg("--out").arg(dir.join("controller"));
    let controller = Proc::spawn("controller", c);
    // the worker exists once the loop runs; look for a bounded while
    let give_up = Instant::now() + Duration::from_secs(20);
    let seen = loop {
        let t = threads(controller.pid());
        if t.iter().any(|(n, ..)| n == "lmi-solver") || Instant::now() > give_up {
            break t;
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    let (p_out, c_out) = (plant.finish(), controller.finish());
    expect_exit("plant", &p_out, 0, &[]);
    expect_exit("controller", &c_out, 0, &[]);
    let main = seen.iter().find(|(n, ..)| n == "controller").unwrap_or_else(|| panic!("{seen:?}"));
    assert_eq!((main.1, main.2.as_str()), (libc::SCHED_FIFO as i64, "1"), "the loop thread: FIFO on CPU 1: {seen:?}");
    let worker = seen.iter().find(|(n, ..)| n == "lmi-solver").unwrap_or_else(|| panic!("no lmi-solver thread: {seen:?}"));
    assert_eq!(worker.1, libc::SCHED_OTHER as i64, "the worker is demoted: {seen:?}");
    assert_ne!(worker.2, "1", "the worker may leave the loop's CPU: {seen:?}");
}

#[test]
fn out_root_gives_each_run_its_folder_and_keeps_the_newest() {
    let dir = TempDir::new("outroot");
    let root = dir.join("runs");
    let mut made: Vec<PathBuf> = Vec::new();
    for _ in 0..3 {
        // no controller: exit 3 after 0.2 s, with the run's summary in its folder
        let mut c = command("plant");
        c.args(["--controller-timeout-s", "0.2", "--keep-runs", "2", "--prefix", &unique_prefix("or")]).arg("--out-root").arg(&root);
        expect_exit("plant --out-root", &run("plant", c), 3, &["writing to"]);
        let now = run_folders(&root);
        let new: Vec<PathBuf> = now.iter().filter(|p| !made.contains(p)).cloned().collect();
        made.extend(new);
        assert!(now.len() <= 2, "--keep-runs 2 kept {now:?}");
    }
    assert_eq!(made.len(), 3, "a new folder per run: {made:?}");
    let kept = run_folders(&root);
    assert!(!kept.contains(&made[0]) && kept.contains(&made[1]) && kept.contains(&made[2]), "the oldest goes: {made:?} -> {kept:?}");
    for k in &kept {
        assert_eq!(read_json(&k.join("summary.json"))["outcome"], "controller_absent", "{}", k.display());
    }
    for (args, word) in [(&["plant", "--out-root", "x", "--keep-runs", "0"][..], "--keep-runs"), (&["controller", "run", "--out-root", "x", "--keep-runs", "10001"][..], "--keep-runs"), (&["plant", "--out", "a", "--out-root", "b"][..], "--out-root")] {
        let mut c = command(args[0]);
        c.args(&args[1..]).current_dir(dir.path());
        expect_exit(&format!("{args:?}"), &run(args[0], c), 2, &[word]);
    }
    assert!(!dir.join("x").exists() && !dir.join("a").exists() && !dir.join("b").exists(), "nothing made for refused options");
}
