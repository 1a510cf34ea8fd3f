//! Process-level tests of the two-host layout (feature `zenoh` only:
//! `cargo test --release -p bridge --features zenoh`).
//!
//! "Host A" runs `plant` + `bridge --role plant-side` on iceoryx2 prefix A, "host B" runs
//! `bridge --role controller-side` + `controller run` on prefix B. The prefixes differ, so
//! nothing can cross by shared memory (all processes share /dev/shm on this machine): every
//! sample goes through Zenoh.
//!
//! Where `ip netns` works (root), A and B are two network namespaces joined by a veth pair with
//! a private /30 that exists only inside them (created with the peer end put straight into B,
//! so nothing appears in the root namespace); the traffic never leaves the two namespaces.
//! Elsewhere the same tests run on two loopback endpoints, and "cutting the link" kills the
//! controller-side bridge instead of taking the veth down (`BRIDGE_TEST_LOOPBACK=1` forces this
//! mode). Every child is bounded
//! (`--max-runtime-s`, finite durations, a kill on drop) and the namespaces are deleted on drop.
//!
//! The tests run one at a time (a lock): they measure real-time behaviour on a 2-core machine.

use std::cell::RefCell;
use std::io::Read;
use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};

use std::sync::{Mutex, MutexGuard};
use std::time::{Duration, Instant};

use serde_json::Value;
use runtime::ipc::IpcConfig;
use runtime::netns::{Host, VethPair, ADDR_A};

fn loopback_forced() -> bool {
    std::env::var_os("BRIDGE_TEST_LOOPBACK").is_some_and(|v| v == "1")
}

// ---------------------------------------------------------------------------------------------
// harness

static SERIAL: Mutex<()> = Mutex::new(());

fn serial() -> MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

thread_local! {
    /// The scratch directories of the test running on this thread (its current attempt).
    static SCRATCH_DIRS: RefCell<Vec<PathBuf>> = const { RefCell::new(Vec::new()) };
}

/// A scratch directory, remembered so that a failed attempt's logs can be read.
fn scratch(tag: &str) -> Scratch {
    let d = Scratch::new(tag);
    SCRATCH_DIRS.with(|v| v.borrow_mut().push(d.path().to_path_buf()));
    d
}

/// Smallest allocation size taken as Zenoh's TLS abort rather than a real request: 1 TiB, far
/// beyond this machine's memory; the one abort seen asked for 140058346680736 bytes (a pointer
/// read as a length).
const TORN_ALLOCATION_BYTES: u128 = 1 << 40;

/// The log (under `dirs`) of a process that died of Zenoh's TLS abort: std's "memory allocation
/// of N bytes failed" with an N no real request could have.
fn upstream_tls_abort_log(dirs: &[PathBuf]) -> Option<(PathBuf, String)> {
    fn walk(dir: &Path, found: &mut Vec<PathBuf>) {
        for e in std::fs::read_dir(dir).into_iter().flatten().flatten() {
            let p = e.path();
            if p.is_dir() {
                walk(&p, found);
            } else if p.extension().is_some_and(|x| x == "log") {
                found.push(p);
            }
        }
    }
    let mut logs = Vec::new();
    for d in dirs {
        walk(d, &mut logs);
    }
    logs.into_iter().find_map(|p| {
        let text = std::fs::read_to_string(&p).ok()?;
        let line = text.lines().find(|l| {
            l.strip_prefix("memory allocation of ")
                .and_then(|rest| rest.strip_suffix(" bytes failed"))
                .and_then(|n| n.parse::<u128>().ok())
                .is_some_and(|n| n >= TORN_ALLOCATION_BYTES)
        })?;
        Some((p, line.to_string()))
    })
}

/// Runs a two-host test, one at a time. Zenoh's TLS link can abort a bridge (a data race
/// upstream, eclipse-zenoh/zenoh#2557; docs/security.md): when an attempt failed and a bridge's
/// log shows exactly that abort, the test runs once more. Any other failure, or that abort
/// twice, fails the test as it is.
fn serially_tolerating_upstream_tls_abort(body: impl Fn()) {
    let _s = serial();
    for attempt in 1..=2 {
        SCRATCH_DIRS.with(|v| v.borrow_mut().clear());
        let failure = match std::panic::catch_unwind(std::panic::AssertUnwindSafe(&body)) {
            Ok(()) => return,
            Err(failure) => failure,
        };
        let dirs = SCRATCH_DIRS.with(|v| v.borrow().clone());
        match upstream_tls_abort_log(&dirs) {
            Some((log, line)) if attempt == 1 => {
                eprintln!("attempt 1 failed on Zenoh's TLS abort ({}: {line:?}; eclipse-zenoh/zenoh#2557), not on this project: running the test once more", log.display());
            }
            _ => std::panic::resume_unwind(failure),
        }
    }
}

fn bin_dir() -> PathBuf {
    Path::new(env!("CARGO_BIN_EXE_bridge")).parent().unwrap().to_path_buf()
}

/// `plant`, `controller` and `rehearse` (release) are other packages' binaries: the kit builds
/// them once, with the feature set of the README's test command so cargo reuses its artifacts.
fn build_peers() {
    testkit::build_once();
}

fn exe(name: &str) -> PathBuf {
    if name != "bridge" {
        build_peers();
    }
    let p = bin_dir().join(name);
    assert!(p.is_file(), "{} missing", p.display());
    p
}

/// The kit's scratch directory (kept, and its path printed, when the test fails).
type Scratch = testkit::TempDir;

fn unique(tag: &str) -> String {
    testkit::unique_prefix(tag)
}

/// Removes what iceoryx2 leaves for a prefix once its processes are gone.
struct Prefix(String);

impl Drop for Prefix {
    fn drop(&mut self) {
        if let Ok(c) = IpcConfig::new(&self.0) {
            let _ = c.remove_leftovers();
        }
    }
}

/// A child process, killed (SIGKILL) and reaped on drop. Output goes to `<dir>/<name>.log`.
struct Proc {
    name: String,
    child: Option<Child>,
    log: PathBuf,
}

impl Proc {
    fn spawn(name: &str, mut cmd: Command, dir: &Path) -> Proc {
        let log = dir.join(format!("{name}.log"));
        let f = std::fs::File::create(&log).unwrap();
        cmd.stdin(Stdio::null()).stdout(f.try_clone().unwrap()).stderr(f);
        cmd.env_remove("CARGO");
        let child = cmd.spawn().unwrap_or_else(|e| panic!("starting {name}: {e}"));
        Proc { name: name.into(), child: Some(child), log }
    }

    fn pid(&self) -> i32 {
        self.child.as_ref().unwrap().id() as i32
    }

    fn signal(&self, sig: i32) {
        unsafe { libc::kill(self.pid(), sig) };
    }

    /// Waits up to `limit`; panics (after killing it) when the process is still running.
    fn wait(&mut self, limit: Duration) -> ExitStatus {
        let t0 = Instant::now();
        let child = self.child.as_mut().unwrap();
        loop {
            if let Some(st) = child.try_wait().unwrap() {
                self.child = None;
                return st;
            }
            if t0.elapsed() > limit {
                let _ = child.kill();
                let _ = child.wait();
                self.child = None;
                panic!("{} still running after {limit:?}; log:\n{}", self.name, self.log_text());
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// Waits until the log contains `needle` (panics after `limit`, or when the process ended).
    fn wait_for_log(&mut self, needle: &str, limit: Duration) {
        let t0 = Instant::now();
        while !self.log_text().contains(needle) {
            let ended = self.child.as_mut().unwrap().try_wait().unwrap();
            assert!(ended.is_none() && t0.elapsed() < limit, "{}: no {needle:?} after {:?} ({ended:?}); log:\n{}", self.name, t0.elapsed(), self.log_text());
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    fn stop(&mut self, limit: Duration) -> ExitStatus {
        self.signal(libc::SIGTERM);
        self.wait(limit)
    }

    fn log_text(&self) -> String {
        let mut s = String::new();
        if let Ok(mut f) = std::fs::File::open(&self.log) {
            let _ = f.read_to_string(&mut s);
        }
        s
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// Where the two halves run.
enum Hosts {
    Netns(VethPair),
    Loopback { port: u16 },
}

impl Hosts {
    /// Network namespaces where possible; `BRIDGE_TEST_LOOPBACK=1` forces loopback endpoints.
    fn new() -> Hosts {
        let netns = if loopback_forced() { Err("BRIDGE_TEST_LOOPBACK=1".to_string()) } else { VethPair::create("lmbt") };
        match netns {
            Ok(n) => Hosts::Netns(n),
            Err(e) => {
                eprintln!("network namespaces unavailable ({e}): running on two loopback endpoints");
                let port = TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
                Hosts::Loopback { port }
            }
        }
    }

    fn is_netns(&self) -> bool {
        matches!(self, Hosts::Netns(_))
    }

    fn cmd(&self, host: char, program: &str) -> Command {
        let p = exe(program);
        match self {
            Hosts::Netns(n) => {
                let w = n.exec_prefix(if host == 'a' { Host::A } else { Host::B });
                let mut c = Command::new(&w[0]);
                c.args(&w[1..]).arg(p);
                c
            }
            Hosts::Loopback { .. } => Command::new(p),
        }
    }

    /// Endpoint the plant-side bridge listens on and the controller side connects to, over
    /// `link`.
    fn endpoint_of(&self, link: Link) -> String {
        let scheme = match link {
            Link::Tls => "tls",
            Link::Insecure => "tcp",
        };
        match self {
            Hosts::Netns(_) => format!("{scheme}/{ADDR_A}:7447"),
            Hosts::Loopback { port } => format!("{scheme}/127.0.0.1:{port}"),
        }
    }

    /// The TLS endpoint.
    fn endpoint(&self) -> String {
        self.endpoint_of(Link::Tls)
    }
}

/// How the two bridges of a layout are joined.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Link {
    /// Mutually authenticated TLS with the layout's certificates (the default).
    Tls,
    /// `--insecure` plain TCP.
    Insecure,
}

/// A loop's certificates, made with `bridge::certs` as `bridge gen-certs` makes them.
struct Certs {
    dir: PathBuf,
    name: String,
}

impl Certs {
    fn make(dir: PathBuf, name: &str) -> Certs {
        let req = bridge::certs::Request { out: dir.clone(), name: name.into(), days: 30, ca_days: 30, ca: None };
        bridge::certs::generate(&req).unwrap();
        Certs { dir, name: name.into() }
    }

    /// The common name of the bridge of `side` (`plant-side` / `controller-side`).
    fn cn(&self, side: &str) -> String {
        format!("labmate-{}-{side}", self.name)
    }

    /// The loop's CA, to sign rogue certificates with.
    fn ca(&self) -> bridge::certs::Ca {
        bridge::certs::Ca::load(&self.dir.join("ca.pem"), &self.dir.join("ca.key")).unwrap()
    }

    /// The four `--tls-*` options of the bridge of `side`.
    fn args(&self, side: &str) -> Vec<String> {
        let other = if side == "plant-side" { "controller-side" } else { "plant-side" };
        let p = |f: String| self.dir.join(f).display().to_string();
        vec![
            "--tls-ca".into(),
            p("ca.pem".into()),
            "--tls-cert".into(),
            p(format!("{side}.pem")),
            "--tls-key".into(),
            p(format!("{side}.key")),
            "--tls-peer-name".into(),
            self.cn(other),
        ]
    }
}

/// One two-host loop: prefixes, output directory, certificates, processes.
struct Layout {
    hosts: Hosts,
    dir: Scratch,
    prefix_a: Prefix,
    prefix_b: Prefix,
    name: String,
    certs: Certs,
    link: Link,
}

impl Layout {
    /// Over TLS.
    fn new(tag: &str) -> Layout {
        Self::with_link(tag, Link::Tls)
    }

    fn with_link(tag: &str, link: Link) -> Layout {
        let dir = scratch(tag);
        let name = unique("t");
        let certs = Certs::make(dir.join("certs"), &name);
        Layout { hosts: Hosts::new(), dir, prefix_a: Prefix(unique("brA")), prefix_b: Prefix(unique("brB")), name, certs, link }
    }

    /// The bridge of `side` with the layout's certificates (or `--insecure`).
    fn bridge(&self, side: &str, out: &str, extra: &[&str]) -> Proc {
        let security = match self.link {
            Link::Tls => self.certs.args(side),
            Link::Insecure => vec!["--insecure".to_string()],
        };
        self.bridge_as(side, out, &security, extra)
    }

    /// The bridge of `side` on this layout's endpoint and prefix, presenting itself with
    /// `security` (the `--tls-*` options, or `--insecure`).
    fn bridge_as(&self, side: &str, out: &str, security: &[String], extra: &[&str]) -> Proc {
        let prefix = if side == "plant-side" { self.prefix_a.0.clone() } else { self.prefix_b.0.clone() };
        self.bridge_on(side, &prefix, out, security, extra)
    }

    fn bridge_on(&self, side: &str, prefix: &str, out: &str, security: &[String], extra: &[&str]) -> Proc {
        let host = if side == "plant-side" { 'a' } else { 'b' };
        let mut c = self.hosts.cmd(host, "bridge");
        c.args(["--role", side, "--prefix", prefix, "--name", &self.name, "--max-runtime-s", "90"]);
        let link = if security.iter().any(|a| a == "--insecure") { Link::Insecure } else { Link::Tls };
        if side == "plant-side" {
            c.args(["--listen", &self.hosts.endpoint_of(link)]);
        } else {
            c.args(["--connect", &self.hosts.endpoint_of(link)]);
        }
        c.arg("--out").arg(self.dir.join(out)).args(security).args(extra);
        Proc::spawn(out, c, &self.dir.0)
    }

    fn plant(&self, args: &[&str]) -> Proc {
        let mut c = self.hosts.cmd('a', "plant");
        c.args(["--prefix", &self.prefix_a.0]).arg("--out").arg(self.dir.join("plant")).args(args);
        if !args.contains(&"--controller-timeout-s") {
            c.args(["--controller-timeout-s", "30"]);
        }
        Proc::spawn("plant", c, &self.dir.0)
    }

    fn controller(&self, args: &[&str]) -> Proc {
        let mut c = self.hosts.cmd('b', "controller");
        c.args(["run", "--prefix", &self.prefix_b.0, "--law", "offline-table", "--plant-timeout-s", "30"])
            .arg("--out")
            .arg(self.dir.join("controller"))
            .args(args);
        Proc::spawn("controller", c, &self.dir.0)
    }

    fn json(&self, rel: &str) -> Value {
        let p = self.dir.join(rel);
        let text = std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
        serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
    }
}

const LIMIT: Duration = Duration::from_secs(120);

fn f(v: &Value, key: &str) -> f64 {
    v.pointer(key).and_then(Value::as_f64).unwrap_or_else(|| panic!("{key} missing in {v}"))
}

fn u(v: &Value, key: &str) -> u64 {
    v.pointer(key).and_then(Value::as_u64).unwrap_or_else(|| panic!("{key} missing in {v}"))
}

/// Where the plant reports them (its fault summary, issue 4): the watchdog tripped and the
/// controller was found gone (the bridge dropped its endpoint), as for a dead local controller.
fn assert_watchdog_and_peer_gone(ps: &Value) {
    if let Some(trips) = ps.pointer("/faults/watchdog_trips").or_else(|| ps.pointer("/watchdog_trips")).and_then(Value::as_u64) {
        assert!(trips >= 1, "the plant's watchdog did not trip: {ps}");
    }
    if let Some(lost) = ps.pointer("/faults/controller_lost").and_then(Value::as_u64) {
        assert!(lost >= 1, "the plant did not see its controller gone: {ps}");
    }
}

/// Rows of plant.csv as (seq, torque status, the state and input columns as text).
fn plant_rows(path: &Path) -> Vec<(u64, String, String)> {
    let text = std::fs::read_to_string(path).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = |n: &str| header.iter().position(|h| *h == n).unwrap_or_else(|| panic!("plant.csv has no column {n}"));
    let (seq, torque) = (col("seq"), col("torque"));
    let values: Vec<usize> = ["t", "x", "y", "phi", "v", "omega", "u1", "u2"].iter().map(|n| col(n)).collect();
    lines
        .map(|l| {
            let c: Vec<&str> = l.split(',').collect();
            let vals: Vec<&str> = values.iter().map(|&i| c[i]).collect();
            (c[seq].parse().unwrap(), c[torque].to_string(), vals.join(","))
        })
        .collect()
}

/// Runs plant + controller on one prefix, no bridge (the reference).
fn direct_lockstep(dir: &Path, duration: &str) -> PathBuf {
    let prefix = Prefix(unique("brD"));
    let out_p = dir.join("direct-plant");
    let mut c = Command::new(exe("controller"));
    c.args(["run", "--prefix", &prefix.0, "--law", "offline-table", "--duration", duration]).arg("--out").arg(dir.join("direct-controller"));
    let mut ctl = Proc::spawn("direct-controller", c, dir);
    let mut p = Command::new(exe("plant"));
    p.args(["--prefix", &prefix.0, "--duration", duration, "--controller-timeout-s", "30"]).arg("--out").arg(&out_p);
    let mut plant = Proc::spawn("direct-plant", p, dir);
    assert!(plant.wait(LIMIT).success(), "{}", plant.log_text());
    assert!(ctl.wait(LIMIT).success(), "{}", ctl.log_text());
    out_p.join("plant.csv")
}

/// The four processes of a lockstep run of `duration` plant seconds, run to completion;
/// returns the two bridges' logs.
fn lockstep_loop(l: &Layout, duration: &str) -> (String, String) {
    let mut ba = l.bridge("plant-side", "bridge-a", &[]);
    let mut bb = l.bridge("controller-side", "bridge-b", &[]);
    let mut ctl = l.controller(&["--duration", duration]);
    let mut plant = l.plant(&["--mode", "lockstep", "--duration", duration]);
    assert!(plant.wait(LIMIT).success(), "plant:\n{}", plant.log_text());
    assert!(ctl.wait(LIMIT).success(), "controller:\n{}", ctl.log_text());
    assert!(ba.stop(Duration::from_secs(10)).success(), "{}", ba.log_text());
    assert!(bb.stop(Duration::from_secs(10)).success(), "{}", bb.log_text());
    (ba.log_text(), bb.log_text())
}

/// The four processes of a realtime run (30 s of plant time at 2x: 15 s wall, 50 ms periods),
/// returned once the loop has run for 20 periods and 2 s more: (bridge A, bridge B,
/// controller, plant).
fn running_realtime_loop(l: &Layout) -> (Proc, Proc, Proc, Proc) {
    let ba = l.bridge("plant-side", "bridge-a", &[]);
    let bb = l.bridge("controller-side", "bridge-b", &[]);
    let ctl = l.controller(&["--duration", "30"]);
    let plant = l.plant(&["--mode", "realtime", "--time-scale", "2", "--duration", "30"]);
    let t0 = Instant::now();
    while !std::fs::read_to_string(l.dir.join("plant/plant.csv")).is_ok_and(|t| t.lines().count() > 20) {
        assert!(t0.elapsed() < Duration::from_secs(60), "the loop did not start:\n{}\n{}", plant.log_text(), ba.log_text());
        std::thread::sleep(Duration::from_millis(50));
    }
    std::thread::sleep(Duration::from_secs(2));
    (ba, bb, ctl, plant)
}

/// After an outage: the plant completed, held at least `min_held` periods (periods skipped by
/// a stalled wake-up count: they are integrated under hold too), its watchdog tripped and it
/// saw its controller gone; then the loop resumed (100 answered periods after the last
/// unanswered one) and tracks again. Returns (held, final error).
fn assert_outage_then_resumed(l: &Layout, min_held: u64) -> (u64, f64) {
    let ps = l.json("plant/summary.json");
    assert_eq!(ps["outcome"], "completed", "{ps}");
    let held = u(&ps, "/hold_steps");
    let skipped = u(&ps, "/skipped_periods");
    assert!(held + skipped >= min_held, "held {held} + skipped {skipped} periods, expected at least {min_held}");
    assert_watchdog_and_peer_gone(&ps);
    let rows = plant_rows(&l.dir.join("plant/plant.csv"));
    // the outage is the longest run of periods without an answer; after it the loop must
    // answer at least 100 periods (a stray late period later on is scheduling noise, not
    // the outage, so the count is not a streak)
    let (mut best, mut start) = ((0usize, 0usize), None);
    for (i, r) in rows.iter().enumerate() {
        match (r.1 != "ok" && r.1 != "final", start) {
            (true, None) => start = Some(i),
            (false, Some(s)) => {
                if i - s > best.1 - best.0 {
                    best = (s, i);
                }
                start = None;
            }
            _ => {}
        }
    }
    let ok_after = rows[best.1..].iter().filter(|r| r.1 == "ok").count();
    assert!(best.1 > best.0 && ok_after >= 100, "only {ok_after} answered periods after the outage (periods {}..{})", best.0, best.1);
    let err = f(&ps, "/final_position_error_m");
    assert!(err < 0.05, "final position error {err} m");
    (held, err)
}

// ---------------------------------------------------------------------------------------------
// tests

/// The tests, in a module of their own so that `tests/parallel-two-hosts.sh` can run them beside the
/// other binaries (`--test two_hosts`) and leave them out of the main group (`--skip two_hosts::`).
mod two_hosts {
    use super::*;

    /// Lockstep over the bridge tracks and gives exactly the direct loop's trajectory: the
    /// samples cross byte for byte (state, torque, every f64 bit).
    #[test]
    fn lockstep_over_the_bridge_equals_the_direct_loop() {
        serially_tolerating_upstream_tls_abort(|| {
            let l = Layout::new("lock");
            lockstep_loop(&l, "20");

            let ps = l.json("plant/summary.json");
            assert_eq!(ps["outcome"], "completed", "{ps}");
            assert_eq!(u(&ps, "/answered"), 200);
            let err = f(&ps, "/final_position_error_m");
            assert!(err < 0.02, "final position error {err} m");
            let a = l.json("bridge-a/bridge_summary.json");
            let b = l.json("bridge-b/bridge_summary.json");
            // 200 periods + the final sample, each way, nothing lost or refused
            for (s, what) in [(&a, "plant-side"), (&b, "controller-side")] {
                assert_eq!(s["role"], what);
                assert_eq!(u(s, "/frames/sent"), 201, "{s}");
                assert_eq!(u(s, "/frames/published"), 201, "{s}");
                assert_eq!(u(s, "/frames/gaps") + u(s, "/frames/refused") + u(s, "/frames/put_errors"), 0, "{s}");
                assert!(f(s, "/latency/zenoh_to_local_us/p50") > 0.0);
            }
            assert!(f(&a, "/latency/remote_round_trip_us/n") >= 200.0);
            assert!(f(&b, "/latency/local_turnaround_us/n") >= 200.0);
            // over mutually authenticated TLS, each pinning the other's name, nothing refused
            for (s, own, peer) in [(&a, "plant-side", "controller-side"), (&b, "controller-side", "plant-side")] {
                let sec = &s["security"];
                assert_eq!(sec["transport"], "tls", "{s}");
                assert_eq!(sec["own_common_name"].as_str(), Some(l.certs.cn(own).as_str()), "{s}");
                assert_eq!(sec["peer_name"].as_str(), Some(l.certs.cn(peer).as_str()), "{s}");
                assert_eq!(sec["refused"], serde_json::json!({"tls_handshakes": 0, "tls_connects": 0, "wrong_identity": 0, "second_peer": 0}), "{s}");
            }

            let bridged = plant_rows(&l.dir.join("plant/plant.csv"));
            let direct = plant_rows(&direct_lockstep(&l.dir.0, "20"));
            assert_eq!(bridged.len(), direct.len());
            for (x, y) in bridged.iter().zip(&direct) {
                assert_eq!(x, y, "bridged and direct lockstep runs differ");
            }
            eprintln!(
                "lockstep over {}: plant round trip p50 {:.0} us p99 {:.0} us",
                if l.hosts.is_netns() { "netns" } else { "loopback" },
                f(&ps, "/round_trip_us/p50"),
                f(&ps, "/round_trip_us/p99")
            );
        });
    }

    /// Cutting the link (veth down; on loopback: SIGKILL of the controller-side bridge) in a
    /// realtime run: the plant gets no torque and holds (its watchdog trips where it has one),
    /// the bridge reports the loss within the lease, and when the link returns the loop resumes
    /// and tracks again.
    #[test]
    fn cutting_the_link_holds_the_plant_and_the_loop_resumes() {
        serially_tolerating_upstream_tls_abort(|| {
            let l = Layout::new("cut");
            let (mut ba, mut bb, mut ctl, mut plant) = running_realtime_loop(&l);
            let mut bb2 = None;
            match &l.hosts {
                Hosts::Netns(n) => {
                    n.set_link(false).unwrap();
                    std::thread::sleep(Duration::from_millis(2500));
                    n.set_link(true).unwrap();
                }
                Hosts::Loopback { .. } => {
                    bb.signal(libc::SIGKILL);
                    let _ = bb.wait(Duration::from_secs(5));
                    std::thread::sleep(Duration::from_millis(2500));
                    bb2 = Some(l.bridge("controller-side", "bridge-b2", &[]));
                }
            }
            assert!(plant.wait(LIMIT).success(), "plant:\n{}", plant.log_text());
            assert!(ctl.wait(LIMIT).success(), "controller:\n{}", ctl.log_text());
            assert!(ba.stop(Duration::from_secs(10)).success(), "{}", ba.log_text());
            match bb2.as_mut() {
                Some(b2) => assert!(b2.stop(Duration::from_secs(10)).success(), "{}", b2.log_text()),
                None => assert!(bb.stop(Duration::from_secs(10)).success(), "{}", bb.log_text()),
            }

            // 2.5 s of cut at 20 periods/s: at least 40 periods without torque
            let (held, err) = assert_outage_then_resumed(&l, 40);
            let ps = l.json("plant/summary.json");
            assert!(u(&ps, "/late_torques") >= 40, "{ps}");

            let a = l.json("bridge-a/bridge_summary.json");
            assert!(u(&a, "/link/remote_bridge_downs") >= 1, "{a}");
            assert!(u(&a, "/link/remote_bridge_ups") >= 2, "{a}");
            assert!(u(&a, "/link/endpoint_drops") >= 2 && u(&a, "/link/endpoint_creates") >= 2, "{a}");
            let detect = a["link"]["loss_detect_ms"].as_array().unwrap().iter().filter_map(Value::as_f64).fold(0.0, f64::max);
            // lease 1000 ms (+ scheduling); a killed bridge is seen at once (its TCP connection closes)
            assert!(detect > 0.0 && detect < 1600.0, "loss detected after {detect} ms");
            eprintln!(
                "link cut over {}: held {held} periods, loss detected after {detect:.0} ms, round trip p50 {:.0} us p99 {:.0} us, final error {err:.2e} m",
                if l.hosts.is_netns() { "netns (veth down 2.5 s)" } else { "loopback (bridge killed 2.5 s)" },
                f(&ps, "/round_trip_us/p50"),
                f(&ps, "/round_trip_us/p99")
            );
        });
    }

    /// SIGKILL of the plant-side bridge: the plant finds its controller dead (iceoryx2 dead-node
    /// scan) and holds, the controller sees its plant gone (the other bridge saw the connection
    /// close), and a restarted bridge (which must clean up the killed one's endpoint) resumes the
    /// loop.
    #[test]
    fn killing_a_bridge_is_a_dead_peer_and_a_restart_resumes() {
        serially_tolerating_upstream_tls_abort(|| {
            // soon enough that the restarted bridge's cleanup of the killed one races the plant's scan
            const RESTART_AFTER_MS: u64 = 500;
            let l = Layout::new("kill");
            let (mut ba, mut bb, mut ctl, mut plant) = running_realtime_loop(&l);
            ba.signal(libc::SIGKILL);
            let _ = ba.wait(Duration::from_secs(5));
            std::thread::sleep(Duration::from_millis(RESTART_AFTER_MS));
            let mut ba2 = l.bridge("plant-side", "bridge-a2", &[]);
            assert!(plant.wait(LIMIT).success(), "plant:\n{}", plant.log_text());
            assert!(ctl.wait(LIMIT).success(), "controller:\n{}", ctl.log_text());
            assert!(ba2.stop(Duration::from_secs(10)).success(), "{}", ba2.log_text());
            assert!(bb.stop(Duration::from_secs(10)).success(), "{}", bb.log_text());

            // 50 ms periods: the plant holds at least until the restart
            let (held, err) = assert_outage_then_resumed(&l, RESTART_AFTER_MS / 50);
            let ps = l.json("plant/summary.json");
            eprintln!(
                "bridge kill: held {held} periods, skipped {}, controller found gone {:.0} ms after the last torque, final error {err:.2e} m",
                u(&ps, "/skipped_periods"),
                f(&ps, "/faults/max_peer_gone_ms")
            );
            let cs = l.json("controller/summary.json");
            assert!(u(&cs, "/faults/plant_lost") >= 1, "the controller did not see the plant gone: {cs}");
            let b = l.json("bridge-b/bridge_summary.json");
            let a2 = l.json("bridge-a2/bridge_summary.json");
            // The killed bridge went down and the restarted one (its own zenoh id) came up. Counts are
            // lower bounds: a start-up on a loaded machine can outlast the 1 s lease once, which is a
            // down and an up before any frame.
            assert!(u(&b, "/link/remote_bridge_downs") >= 1, "{b}");
            assert!(u(&b, "/link/remote_bridge_ups") >= 2, "{b}");
            let restarted = format!("plant-side bridge {} connected", a2["zenoh_id"].as_str().unwrap());
            assert!(bb.log_text().contains(&restarted), "no {restarted:?} in:\n{}", bb.log_text());
            // the first loss seen while frames were flowing is the kill
            let detect = b["link"]["loss_detect_ms"][0].as_f64().unwrap();
            assert!(detect < 500.0, "a killed bridge was noticed after {detect} ms");
            assert!(u(&a2, "/frames/published") >= 100, "{a2}");
            // the killed bridge left its last checkpoint (at most 1 s old; it had forwarded for > 3 s)
            let a = l.json("bridge-a/bridge_summary.json");
            assert_eq!((a["outcome"].as_str(), a["exit_code"].as_i64()), (Some("running"), Some(-1)), "{a}");
            assert!(u(&a, "/frames/sent") >= 20 && u(&a, "/frames/published") >= 20, "{a}");
            assert!(f(&a, "/runtime_s") >= 2.0, "{a}");
        });
    }

    /// A bridge built from another contract is refused by both sides with a clear message, before
    /// any sample flows.
    #[test]
    fn a_mismatched_peer_is_refused() {
        serially_tolerating_upstream_tls_abort(|| {
            let l = Layout::new("mismatch");
            let mut ba = l.bridge("plant-side", "bridge-a", &["--pretend-contract-version", "99"]);
            let mut bb = l.bridge("controller-side", "bridge-b", &[]);
            let sa = ba.wait(Duration::from_secs(30));
            let sb = bb.wait(Duration::from_secs(30));
            assert_eq!((sa.code(), sb.code()), (Some(6), Some(6)), "a:\n{}\nb:\n{}", ba.log_text(), bb.log_text());
            let log = bb.log_text();
            assert!(log.contains("refusing the peer") && log.contains("c99-") && log.contains("contract version 1"), "{log}");
            let b = l.json("bridge-b/bridge_summary.json");
            assert_eq!(b["outcome"], "refused_peer");
            assert_eq!(u(&b, "/link/endpoint_creates"), 0);
        });
    }

    /// The far end unreachable: the local process sees no peer, as if the controller never came.
    #[test]
    fn an_unreachable_far_end_looks_like_no_controller() {
        serially_tolerating_upstream_tls_abort(|| {
            let l = Layout::new("unreach");
            // only the plant side runs; nothing listens for it
            let mut c = l.hosts.cmd('a', "bridge");
            c.args(["--role", "plant-side", "--prefix", &l.prefix_a.0, "--name", &l.name, "--max-runtime-s", "90"])
                .args(["--connect", &l.hosts.endpoint()])
                .args(l.certs.args("plant-side"))
                .arg("--out")
                .arg(l.dir.join("bridge-a"));
            let mut ba = Proc::spawn("bridge-a", c, &l.dir.0);
            // The plant lives only 2 s: start it once the bridge watches the prefix (on a loaded
            // machine, starting Zenoh can take longer than the plant's whole life).
            ba.wait_for_log("bridge: plant-side on prefix", Duration::from_secs(60));
            let mut pc = l.hosts.cmd('a', "plant");
            pc.args(["--prefix", &l.prefix_a.0, "--controller-timeout-s", "2", "--duration", "1"]).arg("--out").arg(l.dir.join("plant"));
            let mut plant = Proc::spawn("plant", pc, &l.dir.0);
            let st = plant.wait(Duration::from_secs(30));
            assert!(!st.success());
            assert!(plant.log_text().contains("did not appear"), "{}", plant.log_text());
            assert!(ba.stop(Duration::from_secs(10)).success(), "{}", ba.log_text());
            let a = l.json("bridge-a/bridge_summary.json");
            assert_eq!(a["outcome"], "stopped", "{a}");
            assert_eq!(u(&a, "/link/remote_bridge_ups"), 0);
            assert_eq!(u(&a, "/link/local_peer_ups"), 1, "{a}");
            assert_eq!(u(&a, "/frames/sent"), 0);
        });
    }

    /// The retry is for Zenoh's TLS abort only: a failure whose logs show it runs once more, any
    /// other failure (a small failed allocation, the abort twice, no log at all) is the test's.
    #[test]
    fn only_the_upstream_tls_abort_earns_a_second_attempt() {
        struct Attempts {
            made: std::cell::Cell<u32>,
            dirs: RefCell<Vec<PathBuf>>,
        }
        fn failing_with<'a>(log_line: &'static str, a: &'a Attempts, fail_on: u32) -> impl Fn() + 'a {
            move || {
                a.made.set(a.made.get() + 1);
                if a.made.get() <= fail_on {
                    let dir = scratch("retry"); // kept on the panic, as a failing attempt's is
                    a.dirs.borrow_mut().push(dir.path().to_path_buf());
                    std::fs::write(dir.join("bridge-plant.log"), format!("connected\n{log_line}\n")).unwrap();
                    panic!("attempt {} failed", a.made.get());
                }
            }
        }
        let torn = "memory allocation of 140058346680736 bytes failed";
        let cases: [(&str, u32, bool, u32); 4] = [
            // (log line, attempts that fail, test passes, attempts made)
            (torn, 1, true, 2),
            (torn, 2, false, 2),
            ("memory allocation of 4096 bytes failed", 1, false, 1),
            ("thread 'main' panicked", 1, false, 1),
        ];
        for (line, fail_on, passes, made) in cases {
            let a = Attempts { made: std::cell::Cell::new(0), dirs: RefCell::new(Vec::new()) };
            let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| serially_tolerating_upstream_tls_abort(failing_with(line, &a, fail_on))));
            for d in a.dirs.borrow().iter() {
                let _ = std::fs::remove_dir_all(d);
            }
            assert_eq!(outcome.is_ok(), passes, "{line:?} failing {fail_on} attempt(s)");
            assert_eq!(a.made.get(), made, "{line:?} failing {fail_on} attempt(s)");
        }
    }

    /// Bad arguments: exit 2, the message names the option.
    #[test]
    fn bad_arguments_exit_2_naming_the_option() {
        let cases: [(&[&str], &str); 10] = [
            (&["--role", "plant-side", "--insecure"], "--listen / --connect"),
            // checked before anything opens: the listen port is never bound
            (&["--role", "plant-side", "--insecure", "--listen", "tcp/127.0.0.1:17999", "--out", "/dev/null/bridge"], "--out /dev/null/bridge"),
            (&["--role", "plant-side", "--insecure", "--listen", "tcp/nonsense"], "--listen"),
            (&["--role", "plant-side", "--connect", "udp/127.0.0.1:7447"], "TLS and TCP transports only"),
            (&["--role", "controller-side", "--insecure", "--connect", "tcp/127.0.0.1:7447", "--prefix", "a/b"], "prefix"),
            (&["--role", "controller-side", "--insecure", "--connect", "tcp/127.0.0.1:7447", "--key-base", "labmate/*"], "--key-base"),
            (&["--role", "plant-side", "--listen", "tcp/127.0.0.1:7447"], "plain TCP needs --insecure"),
            (&["--role", "plant-side", "--insecure", "--listen", "tls/127.0.0.1:7447"], "--insecure is plain TCP"),
            // an endpoint's parameters override the link's settings (mutual TLS off)
            (&["--role", "plant-side", "--listen", "tls/127.0.0.1:7447#enable_mtls=false"], "endpoint parameters"),
            (&["--role", "controller-side", "--connect", "tls/127.0.0.1:7447?iface=lo"], "endpoint parameters"),
        ];
        for (args, needle) in cases {
            let out = Command::new(exe("bridge")).args(args).stdin(Stdio::null()).output().unwrap();
            let err = String::from_utf8_lossy(&out.stderr);
            assert_eq!(out.status.code(), Some(2), "{args:?}: {err}");
            assert!(err.contains(needle), "{args:?}: {err}");
        }
        // --zenoh-config is an input file like the others: bounded, never a FIFO or a device, and
        // a parse error does not echo the file (it read /dev/zero to 24 GB, blocked for ever on a
        // FIFO, and printed a 100 MB file back)
        let dir = scratch("zcfg");
        let fifo = dir.join("z.json5");
        testkit::mkfifo(&fifo);
        let big = dir.join("big.json5");
        std::fs::write(&big, vec![b'x'; (2 << 20) as usize]).unwrap();
        let bad = dir.join("bad.json5");
        std::fs::write(&bad, format!("{{ mode: \"peer\", {} }}", "x".repeat(200_000))).unwrap();
        let yaml = dir.join("z.yaml");
        std::fs::write(&yaml, "mode: peer\n").unwrap();
        for (file, needle) in [("/dev/zero".into(), "character device"), (fifo, "FIFO"), (big, "bytes"), (bad, "--zenoh-config"), (yaml, "JSON5")] {
            let t0 = Instant::now();
            let out = Command::new(exe("bridge"))
                .args(["--role", "plant-side", "--insecure", "--listen", "tcp/127.0.0.1:17997", "--out"])
                .arg(dir.join("out"))
                .arg("--zenoh-config")
                .arg(&file)
                .stdin(Stdio::null())
                .output()
                .unwrap();
            let err = String::from_utf8_lossy(&out.stderr);
            assert_eq!(out.status.code(), Some(2), "--zenoh-config {}: {err}", file.display());
            assert!(err.contains("--zenoh-config") && err.contains(needle), "--zenoh-config {}: {err}", file.display());
            assert!(err.len() < 4096, "--zenoh-config {}: {} bytes of stderr", file.display(), err.len());
            assert!(t0.elapsed() < Duration::from_secs(2), "--zenoh-config {}: {:?}", file.display(), t0.elapsed());
        }
    }

    // ---------------------------------------------------------------------------------------------
    // `rehearse --two-host`: the launcher's two-host mode

    /// Runs `rehearse ARGS --out DIR/<out> --no-plots` (not through cargo: it finds `plant`,
    /// `controller` and `bridge` next to itself) and returns its exit code, its output and, when
    /// written, summary.json and timing.json.
    fn rehearse(dir: &Scratch, out: &str, args: &[&str]) -> (Option<i32>, String, Option<Value>, Option<Value>) {
        let mut c = Command::new(exe("rehearse"));
        c.args(args).arg("--no-plots").arg("--out").arg(dir.join(out));
        let mut p = Proc::spawn(&format!("rehearse-{out}"), c, &dir.0);
        let status = p.wait(Duration::from_secs(180));
        let read = |name: &str| std::fs::read_to_string(dir.join(out).join(name)).ok().and_then(|t| serde_json::from_str::<Value>(&t).ok());
        (status.code(), p.log_text(), read("summary.json"), read("timing.json"))
    }

    /// Whether namespaces can really be made here (root alone is not enough in a container
    /// without CAP_SYS_ADMIN): one pair is made and removed.
    fn netns_possible() -> bool {
        !loopback_forced() && VethPair::create("lmbt").is_ok()
    }

    /// The paper's scenario in lockstep on two hosts: every sample crosses Zenoh, the result is the
    /// one-host rehearsal's to the last digit, and the report adds the bridges' own latencies.
    #[test]
    fn rehearse_on_two_hosts_tracks_the_paper_scenario_like_one_host_and_reports_the_bridge() {
        serially_tolerating_upstream_tls_abort(|| {
            let dir = scratch("rh2");
            let layout = if netns_possible() { "netns" } else { "loopback" };
            let (code1, log1, one, _) = rehearse(&dir, "one", &["--solver", "ipm"]);
            assert_eq!(code1, Some(0), "{log1}");
            let (code2, log2, two, timing) = rehearse(&dir, "two", &["--solver", "ipm", "--two-host", layout]);
            assert_eq!(code2, Some(0), "{log2}");
            let (one, two, timing) = (one.unwrap(), two.unwrap(), timing.unwrap());
            for k in ["gamma0", "settle_time_s", "final_position_error_m", "max_input_norm", "steps", "plant_answered", "plant_final_state"] {
                assert_eq!(one[k], two[k], "{k}: one host {} vs two hosts {}", one[k], two[k]);
            }
            assert!(f(&two, "/final_position_error_m") < 0.02, "{two}");
            assert_eq!(two["two_host"]["layout"], layout);
            // over TLS by default, with the throw-away certificates made for the run
            assert_eq!(two["two_host"]["transport"], "tls", "{}", two["two_host"]);
            assert!(dir.join("two/tls/ca.pem").is_file() && dir.join("two/tls/plant-side.key").is_file());
            for side in ["plant_side", "controller_side"] {
                assert_eq!(two["two_host"][side]["refused"]["tls_handshakes"], 0, "{}", two["two_host"]);
            }
            // 200 periods + the final sample each way, none lost, on prefixes of their own
            assert_eq!(u(&two, "/two_host/plant_side/frames_sent"), 201, "{}", two["two_host"]);
            assert_eq!(u(&two, "/two_host/controller_side/frames_sent"), 201, "{}", two["two_host"]);
            assert_eq!(u(&two, "/two_host/plant_side/frame_gaps") + u(&two, "/two_host/controller_side/frame_gaps"), 0);
            let bridges = two["exit_codes_all"]["bridges"].as_array().unwrap();
            assert_eq!(bridges.len(), 2);
            assert!(bridges.iter().all(|b| b["exit"] == 0), "{bridges:?}");
            assert!(u(&timing, "/bridge/plant_side/remote_round_trip_us/n") >= 200, "{timing}");
            assert!(u(&timing, "/bridge/controller_side/local_turnaround_us/n") >= 200, "{timing}");
            // the part beyond host A is part of the plant's round trip
            assert!(f(&timing, "/bridge/plant_side/remote_round_trip_us/p50") < f(&timing, "/round_trip_us/p50"), "{timing}");
            assert!(log2.contains("two hosts") && log2.contains("A beyond host A") && log2.contains("B controller"), "{log2}");
            eprintln!(
                "rehearse two hosts ({layout}, lockstep): round trip p50 {:.0} us p99 {:.0} us (one host {:.0} / {:.0} us)",
                f(&timing, "/round_trip_us/p50"),
                f(&timing, "/round_trip_us/p99"),
                f(&one, "/timing/round_trip_us/p50"),
                f(&one, "/timing/round_trip_us/p99")
            );
        });
    }

    /// Checks common to the two rehearsed link faults: the plant's watchdog tripped within the
    /// bound of the README's fault matrix (+ the tests' slack) measured from the fault itself, the
    /// controller lost its plant, and the loop resumed and tracks again.
    fn assert_tripped_and_resumed(s: &Value, what: &str) {
        assert!(u(s, "/faults/watchdog_trips") >= 1, "{what}: {}", s["faults"]);
        let bound = f(s, "/faults/detect_bound_ms/plant") + 500.0;
        let detect = f(s, "/faults/kill/kill_to_safe_state_ms");
        assert!(detect > 0.0 && detect <= bound, "{what}: safe state {detect} ms after the fault, bound {bound} ms");
        assert!(u(s, "/faults/plant_lost") >= 1, "{what}: {}", s["faults"]);
        assert!(u(s, "/faults/controller_lost") >= 1, "{what}: {}", s["faults"]);
        assert!(f(s, "/faults/kill/restarted_after_ms") > 0.0, "{what}: {}", s["faults"]["kill"]);
        // the periods after the fault were answered again (30 s of plant time at 2x)
        let answered = u(s, "/plant_answered");
        assert!(answered >= 200, "{what}: only {answered} of 300 periods answered");
        let err = f(s, "/final_position_error_m");
        assert!(err < 0.05, "{what}: final position error {err} m");
        assert_eq!(u(s, "/torques_above_umax"), 0);
    }

    /// `--fault link-cut` (veth down 1.5 s) and `--fault bridge-crash` (SIGKILL of the plant-side
    /// bridge, restarted after 0.5 s) in realtime at 2x: each trips the plant's watchdog like a
    /// dead controller and the loop resumes. Without namespaces, link-cut is refused (exit 2).
    #[test]
    fn rehearse_on_two_hosts_a_cut_link_or_a_killed_bridge_trips_the_watchdog_and_the_loop_resumes() {
        serially_tolerating_upstream_tls_abort(|| {
            let dir = scratch("rhf");
            let common = ["--solver", "ipm", "--mode", "realtime", "--time-scale", "2", "--duration", "30", "--fault-step", "40"];
            if netns_possible() {
                let mut args = common.to_vec();
                args.extend(["--two-host", "netns", "--fault", "link-cut", "--fault-ms", "1500"]);
                let (code, log, s, _) = rehearse(&dir, "cut", &args);
                assert_eq!(code, Some(0), "{log}");
                let s = s.unwrap();
                assert_eq!(s["faults"]["kill"]["victim"], "link");
                assert_tripped_and_resumed(&s, "link cut");
                // the bridges saw the link go (after the lease) and come back
                for side in ["plant_side", "controller_side"] {
                    assert!(u(&s, &format!("/two_host/{side}/remote_bridge_downs")) >= 1, "{}", s["two_host"]);
                    assert!(u(&s, &format!("/two_host/{side}/remote_bridge_ups")) >= 2, "{}", s["two_host"]);
                }
                let loss = s["two_host"]["plant_side"]["loss_detect_ms"].as_array().unwrap().iter().filter_map(Value::as_f64).fold(0.0, f64::max);
                assert!((900.0..1600.0).contains(&loss), "link loss reported {loss} ms after the last frame (lease 1000 ms)");
                eprintln!("rehearse link cut: safe state {:.0} ms after the cut, loss reported after {loss:.0} ms", f(&s, "/faults/kill/kill_to_safe_state_ms"));
            } else {
                let mut args = common.to_vec();
                args.extend(["--two-host", "loopback", "--fault", "link-cut"]);
                let (code, log, _, _) = rehearse(&dir, "cut", &args);
                assert_eq!(code, Some(2), "{log}");
                assert!(log.contains("--fault link-cut") && log.contains("veth"), "{log}");
            }
            // restarted after the default 500 ms: the restarted bridge's clean-up of the killed one
            // races the plant's dead-node scan, which runs off the plant's loop thread
            let mut args = common.to_vec();
            args.extend(["--two-host", "auto", "--fault", "bridge-crash"]);
            let (code, log, s, _) = rehearse(&dir, "crash", &args);
            assert_eq!(code, Some(0), "{log}");
            let s = s.unwrap();
            assert_eq!(s["faults"]["kill"]["victim"], "bridge-plant-side");
            assert_tripped_and_resumed(&s, "bridge crash");
            let bridges = s["exit_codes_all"]["bridges"].as_array().unwrap();
            let exits: Vec<(String, u64)> = bridges.iter().map(|b| (b["role"].as_str().unwrap().to_string(), b["exit"].as_u64().unwrap())).collect();
            assert!(exits.contains(&("bridge-plant-side".into(), 137)) && exits.iter().filter(|e| e.1 == 0).count() == 2, "{exits:?}");
            eprintln!("rehearse bridge crash: safe state {:.0} ms after the kill", f(&s, "/faults/kill/kill_to_safe_state_ms"));
        });
    }

    // ---------------------------------------------------------------------------------------------
    // the link's security: mutually authenticated TLS, one peer, refusals counted

    /// Polls `<dir>/<out>/bridge_summary.json` (the running bridge's checkpoint, rewritten every
    /// second) until `key` reaches `at_least`; returns its value. Panics after `limit`.
    fn wait_count(l: &Layout, out: &str, key: &str, at_least: u64, limit: Duration, p: &mut Proc) -> u64 {
        let t0 = Instant::now();
        loop {
            let v = std::fs::read_to_string(l.dir.join(out).join("bridge_summary.json"))
                .ok()
                .and_then(|t| serde_json::from_str::<Value>(&t).ok())
                .and_then(|v| v.pointer(key).and_then(Value::as_u64))
                .unwrap_or(0);
            if v >= at_least {
                return v;
            }
            assert!(t0.elapsed() < limit, "{out}: {key} still {v} < {at_least} after {limit:?}; log of {}:\n{}", p.name, p.log_text());
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    /// A rogue peer's certificate and key, written into the layout's directory; returns the
    /// `--tls-*` options it presents (with the loop's CA, so the listener is the one that refuses).
    fn rogue_files(l: &Layout, tag: &str, issued: &bridge::certs::Issued, peer: &str) -> Vec<String> {
        let dir = l.dir.join("rogue");
        std::fs::create_dir_all(&dir).unwrap();
        let cert = dir.join(format!("{tag}.pem"));
        let key = dir.join(format!("{tag}.key"));
        bridge::certs::write_new(&cert, issued.cert_pem.as_bytes(), 0o644).unwrap();
        bridge::certs::write_new(&key, issued.key_pem.as_bytes(), 0o600).unwrap();
        let s = |p: &Path| p.display().to_string();
        vec!["--tls-ca".into(), s(&l.certs.dir.join("ca.pem")), "--tls-cert".into(), s(&cert), "--tls-key".into(), s(&key), "--tls-peer-name".into(), peer.into()]
    }

    fn validity(from_year: i64, to_year: i64) -> bridge::certs::Validity {
        let y = |n: i64| time::OffsetDateTime::from_unix_timestamp((n - 1970) * 365 * 86_400).unwrap();
        bridge::certs::Validity { not_before: y(from_year), not_after: y(to_year) }
    }

    /// Rogue controller-side bridges, each with a live controller behind it, try the plant-side
    /// bridge while the plant waits: without a client certificate, with a self-signed one, with
    /// an expired one of the loop's CA, with a valid one of the CA but another name. Each is
    /// refused and counted, none gets a state or hands a torque to the plant (the plant-side
    /// bridge never even presents a controller). Then the real controller-side bridge attaches;
    /// a second one with the very same certificate is refused while it is attached; and the loop
    /// runs exactly as the direct one, bit for bit.
    #[test]
    fn rogue_peers_get_no_sample_and_send_no_torque_and_a_second_peer_is_refused() {
        serially_tolerating_upstream_tls_abort(|| {
            let l = Layout::new("rogue");
            let (ca, ctl_cn, plant_cn, now) = (l.certs.ca(), l.certs.cn("controller-side"), l.certs.cn("plant-side"), bridge::certs::Validity::days_from_now(30));

            let mut ba = l.bridge("plant-side", "bridge-a", &[]);
            ba.wait_for_log("bridge: plant-side on prefix", Duration::from_secs(60));
            let mut plant = l.plant(&["--mode", "lockstep", "--duration", "20", "--controller-timeout-s", "120"]);

            let wrong = ca.issue(&l.certs.cn("intruder"), now).unwrap();
            let rogues: [(&str, Vec<String>, &str); 4] = [
                ("no-cert", [rogue_files(&l, "no-cert", &wrong, &plant_cn), vec!["--pretend-tls".into(), "no-certificate".into()]].concat(), "/security/refused/tls_handshakes"),
                (
                    "self-signed",
                    [rogue_files(&l, "self-signed", &bridge::certs::self_signed(&ctl_cn, now).unwrap(), &plant_cn), vec!["--pretend-tls".into(), "any-certificate".into()]].concat(),
                    "/security/refused/tls_handshakes",
                ),
                (
                    "expired",
                    [rogue_files(&l, "expired", &ca.issue(&ctl_cn, validity(2001, 2002)).unwrap(), &plant_cn), vec!["--pretend-tls".into(), "any-certificate".into()]].concat(),
                    "/security/refused/tls_handshakes",
                ),
                ("wrong-name", rogue_files(&l, "wrong-name", &wrong, &plant_cn), "/security/refused/wrong_identity"),
            ];
            let mut seen: std::collections::BTreeMap<&str, u64> = Default::default();
            for (tag, security, key) in &rogues {
                let prefix = Prefix(unique("brR"));
                let mut c = l.hosts.cmd('b', "controller");
                c.args(["run", "--prefix", &prefix.0, "--law", "offline-table", "--plant-timeout-s", "60"]).arg("--out").arg(l.dir.join(format!("rogue-{tag}-controller")));
                let mut ctl = Proc::spawn(&format!("rogue-{tag}-controller"), c, &l.dir.0);
                let out = format!("rogue-{tag}");
                let mut rogue = l.bridge_on("controller-side", &prefix.0, &out, security, &[]);
                let before = *seen.get(key).unwrap_or(&0);
                let now_count = wait_count(&l, "bridge-a", key, before + 1, Duration::from_secs(45), &mut ba);
                seen.insert(key, now_count);
                // a few more of its attempts, then it goes
                std::thread::sleep(Duration::from_millis(1500));
                assert!(rogue.stop(Duration::from_secs(10)).success(), "{}", rogue.log_text());
                ctl.signal(libc::SIGTERM);
                let _ = ctl.wait(Duration::from_secs(10));
                let r = l.json(&format!("{out}/bridge_summary.json"));
                assert_eq!(u(&r, "/frames/received"), 0, "{tag}: the rogue got samples: {r}");
                assert_eq!(u(&r, "/link/remote_bridge_ups"), 0, "{tag}: the rogue saw the plant-side bridge: {r}");
                assert_eq!(u(&r, "/link/remote_peer_ups"), 0, "{tag}: the rogue saw the plant: {r}");
                let a = l.json("bridge-a/bridge_summary.json");
                assert_eq!((u(&a, "/frames/received"), u(&a, "/link/endpoint_creates"), u(&a, "/link/remote_bridge_ups")), (0, 0, 0), "{tag}: {a}");
                eprintln!("rogue {tag}: refused ({key} = {now_count}): {}", a["security"]["last_refusal"]);
            }

            // the real controller-side bridge, first without its controller
            let mut bb = l.bridge("controller-side", "bridge-b", &[]);
            wait_count(&l, "bridge-a", "/link/remote_bridge_ups", 1, Duration::from_secs(45), &mut ba);
            // a copy of it (same certificate and key) with a controller of its own: one session only
            let prefix = Prefix(unique("brS"));
            let mut c = l.hosts.cmd('b', "controller");
            c.args(["run", "--prefix", &prefix.0, "--law", "offline-table", "--plant-timeout-s", "60"]).arg("--out").arg(l.dir.join("second-controller"));
            let mut ctl2 = Proc::spawn("second-controller", c, &l.dir.0);
            let mut second = l.bridge_on("controller-side", &prefix.0, "second", &l.certs.args("controller-side"), &[]);
            let n = wait_count(&l, "bridge-a", "/security/refused/second_peer", 1, Duration::from_secs(45), &mut ba);
            std::thread::sleep(Duration::from_millis(1500));
            assert!(second.stop(Duration::from_secs(10)).success(), "{}", second.log_text());
            ctl2.signal(libc::SIGTERM);
            let _ = ctl2.wait(Duration::from_secs(10));
            let s2 = l.json("second/bridge_summary.json");
            assert_eq!((u(&s2, "/frames/received"), u(&s2, "/link/remote_bridge_ups")), (0, 0), "the second peer got through: {s2}");
            eprintln!("second peer refused ({n} attempts)");

            // now the real controller: the loop runs
            let mut ctl = l.controller(&["--duration", "20"]);
            assert!(plant.wait(LIMIT).success(), "plant:\n{}", plant.log_text());
            assert!(ctl.wait(LIMIT).success(), "controller:\n{}", ctl.log_text());
            assert!(ba.stop(Duration::from_secs(10)).success(), "{}", ba.log_text());
            assert!(bb.stop(Duration::from_secs(10)).success(), "{}", bb.log_text());
            let a = l.json("bridge-a/bridge_summary.json");
            assert_eq!(u(&a, "/frames/received"), 201, "{a}");
            // Only the real peer was ever seen: every session bridge-a logged is bridge-b's. (Its link
            // may blink under load, a 1 s lease on two busy cores, and come back as the same peer:
            // counted as another up, not another peer.)
            let real = l.json("bridge-b/bridge_summary.json")["zenoh_id"].as_str().unwrap().to_string();
            let sessions: Vec<String> = ba.log_text().lines().filter_map(|line| line.strip_prefix("bridge: controller-side bridge ")?.strip_suffix(" connected").map(str::to_string)).collect();
            assert_eq!(sessions.len() as u64, u(&a, "/link/remote_bridge_ups"), "{a}\n{}", ba.log_text());
            assert!(!sessions.is_empty() && sessions.iter().all(|id| *id == real), "a peer other than bridge-b ({real}) was seen: {sessions:?}");
            assert_eq!(u(&a, "/link/endpoint_creates"), 1, "{a}");
            assert!(u(&a, "/security/refused/tls_handshakes") >= 3 && u(&a, "/security/refused/wrong_identity") >= 1 && u(&a, "/security/refused/second_peer") >= 1, "{a}");
            let bridged = plant_rows(&l.dir.join("plant/plant.csv"));
            let direct = plant_rows(&direct_lockstep(&l.dir.0, "20"));
            assert_eq!(bridged, direct, "the plant's run differs from the direct loop");
        });
    }

    /// The connecting side refuses what it cannot verify: a listener with a self-signed
    /// certificate under the right name fails the handshake (counted on every retry), one with a
    /// valid certificate of the CA under another name is denied every message; in neither case
    /// does the controller behind the connecting bridge get a state.
    #[test]
    fn a_connecting_bridge_refuses_a_listener_it_cannot_verify() {
        serially_tolerating_upstream_tls_abort(|| {
            let l = Layout::new("rogue-listener");
            let (ca, ctl_cn, plant_cn, now) = (l.certs.ca(), l.certs.cn("controller-side"), l.certs.cn("plant-side"), bridge::certs::Validity::days_from_now(30));
            let mut ctl = l.controller(&["--duration", "20"]);
            let mut bb = l.bridge("controller-side", "bridge-b", &[]);
            let cases: [(&str, Vec<String>, &str); 2] = [
                (
                    "self-signed",
                    [rogue_files(&l, "self-signed", &bridge::certs::self_signed(&plant_cn, now).unwrap(), &ctl_cn), vec!["--pretend-tls".into(), "any-certificate".into()]].concat(),
                    "/security/refused/tls_connects",
                ),
                ("wrong-name", rogue_files(&l, "wrong-name", &ca.issue(&l.certs.cn("intruder"), now).unwrap(), &ctl_cn), "/security/refused/wrong_identity"),
            ];
            for (tag, security, key) in &cases {
                // a rogue plant side with a plant of its own, on its own prefix
                let prefix = Prefix(unique("brR"));
                let mut pc = l.hosts.cmd('a', "plant");
                pc.args(["--prefix", &prefix.0, "--mode", "lockstep", "--duration", "20", "--controller-timeout-s", "60"]).arg("--out").arg(l.dir.join(format!("rogue-{tag}-plant")));
                let mut rplant = Proc::spawn(&format!("rogue-{tag}-plant"), pc, &l.dir.0);
                let out = format!("rogue-{tag}");
                let mut rogue = l.bridge_on("plant-side", &prefix.0, &out, security, &[]);
                let n = wait_count(&l, "bridge-b", key, 1, Duration::from_secs(45), &mut bb);
                std::thread::sleep(Duration::from_millis(1500));
                assert!(rogue.stop(Duration::from_secs(10)).success(), "{}", rogue.log_text());
                rplant.signal(libc::SIGTERM);
                let _ = rplant.wait(Duration::from_secs(10));
                let b = l.json("bridge-b/bridge_summary.json");
                assert_eq!((u(&b, "/frames/received"), u(&b, "/link/remote_bridge_ups"), u(&b, "/link/endpoint_creates")), (0, 0, 0), "{tag}: {b}");
                let r = l.json(&format!("{out}/bridge_summary.json"));
                assert_eq!((u(&r, "/frames/received"), u(&r, "/link/remote_bridge_ups")), (0, 0), "{tag}: the rogue got through: {r}");
                eprintln!("rogue listener {tag}: refused by the connecting bridge ({key} = {n}): {}", b["security"]["last_refusal"]);
            }
            assert!(bb.stop(Duration::from_secs(10)).success(), "{}", bb.log_text());
            ctl.signal(libc::SIGTERM);
            let _ = ctl.wait(Duration::from_secs(10));
        });
    }

    /// Without certificates and without `--insecure` the bridge does not start (exit 2, naming
    /// what is missing); unusable certificate files are refused the same way, at once, and leave
    /// an earlier summary in `--out` as it was; `gen-certs` never overwrites; `--help` ends with
    /// the exit codes.
    #[test]
    fn missing_or_unusable_certificates_exit_2_at_once_and_damage_nothing() {
        let dir = scratch("tlsargs");
        let certs = Certs::make(dir.join("certs"), "cli");
        let run = |args: &[String]| {
            let t0 = Instant::now();
            let out = Command::new(exe("bridge")).args(args).stdin(Stdio::null()).output().unwrap();
            (out.status.code(), String::from_utf8_lossy(&out.stderr).to_string(), t0.elapsed())
        };
        let base: Vec<String> = ["--role", "plant-side", "--listen", "tls/127.0.0.1:17998", "--out"].iter().map(|s| s.to_string()).chain([dir.join("out").display().to_string()]).collect();
        std::fs::create_dir_all(dir.join("out")).unwrap();
        std::fs::write(dir.join("out/bridge_summary.json"), "earlier run\n").unwrap();
        let fifo = dir.join("fifo.pem");
        testkit::mkfifo(&fifo);
        let open_key = dir.join("open.key");
        std::fs::copy(certs.dir.join("plant-side.key"), &open_key).unwrap();
        std::fs::set_permissions(&open_key, std::os::unix::fs::PermissionsExt::from_mode(0o644)).unwrap();
        let with = |pairs: &[(&str, String)]| -> Vec<String> {
            let mut a = base.clone();
            let mut tls = certs.args("plant-side");
            for (opt, v) in pairs {
                let i = tls.iter().position(|x| x == opt).unwrap();
                tls[i + 1] = v.clone();
            }
            a.extend(tls);
            a
        };
        let cases: Vec<(Vec<String>, Vec<&str>)> = vec![
            (base.clone(), vec!["--tls-ca, --tls-cert, --tls-key, --tls-peer-name: missing", "--insecure", "gen-certs"]),
            ([base.clone(), vec!["--tls-ca".into(), certs.dir.join("ca.pem").display().to_string()]].concat(), vec!["--tls-cert, --tls-key, --tls-peer-name: missing"]),
            ([base.clone(), vec!["--insecure".into()]].concat(), vec!["--listen", "--insecure is plain TCP"]),
            (
                [vec!["--role".to_string(), "plant-side".into(), "--listen".into(), "tcp/127.0.0.1:17998".into(), "--insecure".into()], certs.args("plant-side")].concat(),
                vec!["--insecure: plain TCP uses no certificates"],
            ),
            (with(&[("--tls-ca", fifo.display().to_string())]), vec!["--tls-ca", "is a FIFO"]),
            (with(&[("--tls-cert", "/dev/zero".into())]), vec!["--tls-cert /dev/zero: is a character device"]),
            (with(&[("--tls-key", open_key.display().to_string())]), vec!["--tls-key", "mode 0644", "chmod 600"]),
            (with(&[("--tls-key", dir.join("nope.key").display().to_string())]), vec!["--tls-key", "No such file"]),
            (with(&[("--tls-cert", certs.dir.join("controller-side.pem").display().to_string())]), vec!["--tls-key", "is not the key of --tls-cert"]),
            // the tests' rogue option never makes a listener accept peers without certificates
            ([with(&[]), vec!["--pretend-tls".into(), "no-certificate".into()]].concat(), vec!["only for a bridge that connects"]),
        ];
        for (args, needles) in cases {
            let (code, err, took) = run(&args);
            assert_eq!(code, Some(2), "{args:?}: {err}");
            for n in needles {
                assert!(err.contains(n), "{args:?}: no {n:?} in: {err}");
            }
            assert!(took < Duration::from_secs(3), "{args:?} took {took:?}");
            eprintln!("{took:>9.1?} {}", err.trim());
        }
        assert_eq!(std::fs::read_to_string(dir.join("out/bridge_summary.json")).unwrap(), "earlier run\n");

        // gen-certs: the files and their modes, then a refusal to overwrite
        let g = dir.join("gen");
        let args = |extra: &[&str]| -> Vec<String> { ["gen-certs", "--name", "rig1", "--out"].iter().map(|s| s.to_string()).chain([g.display().to_string()]).chain(extra.iter().map(|s| s.to_string())).collect() };
        let out = Command::new(exe("bridge")).args(args(&[])).output().unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let said = String::from_utf8_lossy(&out.stdout);
        assert!(said.contains("--tls-peer-name labmate-rig1-controller-side") && said.contains("--tls-peer-name labmate-rig1-plant-side"), "{said}");
        let key_before = std::fs::read(g.join("ca.key")).unwrap();
        for (f, mode) in [("ca.key", 0o600), ("plant-side.key", 0o600), ("controller-side.key", 0o600)] {
            let m = std::os::unix::fs::PermissionsExt::mode(&std::fs::metadata(g.join(f)).unwrap().permissions()) & 0o777;
            assert_eq!(m, mode, "{f}");
        }
        let (code, err, _) = run(&args(&[]));
        assert_eq!(code, Some(2), "{err}");
        assert!(err.contains("exists already"), "{err}");
        assert_eq!(std::fs::read(g.join("ca.key")).unwrap(), key_before);
        // rotation: new bridge certificates under the same CA, into a new directory
        let r = dir.join("gen-rotated");
        let out = Command::new(exe("bridge"))
            .args(["gen-certs", "--name", "rig1", "--out"])
            .arg(&r)
            .arg("--ca-cert")
            .arg(g.join("ca.pem"))
            .arg("--ca-key")
            .arg(g.join("ca.key"))
            .output()
            .unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        assert!(!r.join("ca.key").exists(), "the CA key is not copied");
        let rotated = bridge::tls::TlsPaths { ca: g.join("ca.pem"), cert: r.join("plant-side.pem"), key: r.join("plant-side.key"), peer_name: "labmate-rig1-controller-side".into() };
        bridge::tls::load(&rotated, bridge::tls::Uses { listen: true, connect: false }, bridge::tls::OwnChecks::Full, std::time::SystemTime::now()).unwrap();

        let help = Command::new(exe("bridge")).arg("--help").output().unwrap();
        let help = String::from_utf8_lossy(&help.stdout);
        assert!(help.trim_end().ends_with(runtime::cli::EXIT_CODES), "{help}");
        assert!(help.contains("--tls-peer-name") && help.contains("--insecure") && help.contains("gen-certs"), "{help}");
    }

    /// One lockstep loop over TLS and one over `--insecure` plain TCP in the same run: both give
    /// the direct loop's trajectory; plain TCP is named in the banner, in a warning and in the
    /// summary; the round trips of both are printed (a glance, not asserted: alternate more runs
    /// to compare them).
    #[test]
    fn tls_and_plain_tcp_in_the_same_run_track_alike_and_insecure_is_named() {
        serially_tolerating_upstream_tls_abort(|| {
            let dir = scratch("tlsvstcp");
            let direct = plant_rows(&direct_lockstep(&dir.0, "120"));
            let (mut figures, mut layout) = (Vec::new(), "");
            for (i, link) in [Link::Tls, Link::Insecure].into_iter().enumerate() {
                let l = Layout::with_link(&format!("lat{i}"), link);
                layout = if l.hosts.is_netns() { "netns" } else { "loopback" };
                let (ba, bb) = lockstep_loop(&l, "120");
                assert_eq!(plant_rows(&l.dir.join("plant/plant.csv")), direct, "{link:?}: the bridged run differs from the direct one");
                let (a, b, ps) = (l.json("bridge-a/bridge_summary.json"), l.json("bridge-b/bridge_summary.json"), l.json("plant/summary.json"));
                for (s, log) in [(&a, ba), (&b, bb)] {
                    match link {
                        Link::Insecure => {
                            assert_eq!((s["security"]["transport"].as_str(), s["security"]["insecure"].as_bool()), (Some("tcp-insecure"), Some(true)), "{s}");
                            assert!(log.contains("WARNING: --insecure") && log.contains("link INSECURE plain TCP"), "{log}");
                        }
                        Link::Tls => {
                            assert_eq!((s["security"]["transport"].as_str(), s["security"]["insecure"].as_bool()), (Some("tls"), Some(false)), "{s}");
                            assert!(s["security"]["own_sha256"].as_str().is_some_and(|f| f.len() == 95), "{s}");
                            assert!(!log.contains("INSECURE"), "{log}");
                        }
                    }
                    let r = &s["security"]["refused"];
                    assert_eq!((u(r, "/tls_handshakes"), u(r, "/wrong_identity"), u(r, "/second_peer")), (0, 0, 0), "{s}");
                }
                figures.push(format!(
                    "{:<8} plant round trip p50 {:>4.0} p99 {:>5.0} us | A beyond host A p50 {:>4.0} p99 {:>5.0} | A bridge put p50 {:>3.0} p99 {:>4.0} | B zenoh->ctl p50 {:>3.0} p99 {:>4.0}",
                    if link == Link::Tls { "tls" } else { "tcp" },
                    f(&ps, "/round_trip_us/p50"),
                    f(&ps, "/round_trip_us/p99"),
                    f(&a, "/latency/remote_round_trip_us/p50"),
                    f(&a, "/latency/remote_round_trip_us/p99"),
                    f(&a, "/latency/local_to_zenoh_us/p50"),
                    f(&a, "/latency/local_to_zenoh_us/p99"),
                    f(&b, "/latency/zenoh_to_local_us/p50"),
                    f(&b, "/latency/zenoh_to_local_us/p99"),
                ));
            }
            eprintln!("lockstep, 1200 samples per run, {layout}:");
            for l in figures {
                eprintln!("  {l}");
            }
        });
    }
}
