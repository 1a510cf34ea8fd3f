//! The test kit of the workspace: locate and start the real binaries, temporary directories,
//! unique prefixes, process handles, CSV and JSON checks. (Allocation counting is
//! `runtime::alloc_count`, the binaries' own counting allocator.)
//!
//! * The binaries are built once per test binary (`$CARGO build --release` of `controller`,
//!   `plant`, `rehearse` and `recorder`) and taken from the workspace's target directory
//!   (`CARGO_TARGET_DIR`, else `<workspace>/target`), `release` profile.
//! * Every run gets its own prefix ([`unique_prefix`]) and its own output directory
//!   ([`TempDir`], kept when the test fails so the outputs can be inspected).
//! * Children are killed when their guard is dropped ([`Proc`]), so a failing test leaves no
//!   process behind; a run that exceeds [`RUN_LIMIT`] is killed and the test fails (a safety
//!   net against hangs, not a timing assertion).

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Output, Stdio};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Once;
use std::time::{Duration, Instant};

use serde_json::Value;

/// Longest a single child may run before the test gives up on it.
pub const RUN_LIMIT: Duration = Duration::from_secs(300);

/// The workspace root (this package is `tests/kit`).
pub fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).ancestors().nth(2).expect("tests/kit is two levels down").to_path_buf()
}

/// Directory of the release binaries.
pub fn bin_dir() -> PathBuf {
    let target = std::env::var_os("CARGO_TARGET_DIR").map(PathBuf::from).unwrap_or_else(|| workspace_root().join("target"));
    let target = if target.is_absolute() { target } else { workspace_root().join(target) };
    target.join("release")
}

/// Builds `controller`, `plant`, `rehearse` and `recorder` (release) once per test binary.
pub fn build_once() {
    static BUILD: Once = Once::new();
    BUILD.call_once(|| {
        let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
        let mut cmd = Command::new(cargo);
        cmd.current_dir(workspace_root()).args(["build", "--release", "-p", "controller", "-p", "plant", "-p", "rehearse", "-p", "recorder", "--bin", "controller", "--bin", "plant", "--bin", "rehearse", "--bin", "recorder"]);
        if cfg!(feature = "zenoh") {
            // the outer build's feature set (see Cargo.toml): nothing to recompile
            cmd.args(["-p", "bridge", "--features", "bridge/zenoh"]);
        }
        let out = cmd.output().expect("running cargo build");
        assert!(out.status.success(), "cargo build failed:\n{}", String::from_utf8_lossy(&out.stderr));
        for b in ["controller", "plant", "rehearse", "recorder"] {
            assert!(bin(b).is_file(), "{} missing after the build", bin(b).display());
        }
    });
}

/// Path of a release binary (after [`build_once`]).
pub fn bin(name: &str) -> PathBuf {
    bin_dir().join(name)
}

/// A command for a release binary, built first. `CARGO` is removed from its environment so
/// `rehearse` does not rebuild (the binaries are fresh).
pub fn command(name: &str) -> Command {
    build_once();
    let mut c = Command::new(bin(name));
    c.env_remove("CARGO").env_remove("CARGO_MANIFEST_DIR").stdin(Stdio::null());
    c
}

/// A prefix no other test or run uses: tag, pid, a per-process counter, nanoseconds.
pub fn unique_prefix(tag: &str) -> String {
    static N: AtomicU64 = AtomicU64::new(0);
    let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.subsec_nanos());
    format!("lt{tag}{}x{}x{nanos}", std::process::id(), N.fetch_add(1, Ordering::Relaxed))
}

/// A fresh directory under the system temp dir, removed on drop unless the test panicked.
pub struct TempDir(pub PathBuf);

impl TempDir {
    pub fn new(tag: &str) -> TempDir {
        let p = std::env::temp_dir().join("loop-tests").join(unique_prefix(tag));
        std::fs::create_dir_all(&p).expect("create temp dir");
        TempDir(p)
    }

    pub fn path(&self) -> &Path {
        &self.0
    }

    pub fn join(&self, p: impl AsRef<Path>) -> PathBuf {
        self.0.join(p)
    }
}

impl std::ops::Deref for TempDir {
    type Target = Path;
    fn deref(&self) -> &Path {
        &self.0
    }
}

impl AsRef<Path> for TempDir {
    fn as_ref(&self) -> &Path {
        &self.0
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        if std::thread::panicking() {
            eprintln!("outputs kept in {}", self.0.display());
        } else {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }
}

/// Makes a FIFO at `p` (a bad input that would block a reader that opens it).
pub fn mkfifo(p: &Path) {
    let c = std::ffi::CString::new(p.as_os_str().as_encoded_bytes()).expect("a path without NUL");
    // SAFETY: a valid C string path.
    assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0, "mkfifo {}", p.display());
}

/// A running child, killed (SIGKILL) and reaped on drop if still running.
pub struct Proc {
    pub name: String,
    pub child: Option<Child>,
    /// Where stderr goes when the test must read it while the process runs.
    stderr_file: Option<PathBuf>,
}

impl Proc {
    /// Starts `cmd` with stdout and stderr captured.
    pub fn spawn(name: &str, mut cmd: Command) -> Proc {
        let child = cmd.stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap_or_else(|e| panic!("starting {name}: {e}"));
        Proc { name: name.into(), child: Some(child), stderr_file: None }
    }

    /// [`Proc::spawn`] with stderr written to `path`, which [`Proc::wait_for_stderr`] reads
    /// while the process runs ([`Proc::finish`] still returns it).
    pub fn spawn_with_stderr_file(name: &str, mut cmd: Command, path: &Path) -> Proc {
        let file = std::fs::File::create(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        let child = cmd.stdout(Stdio::piped()).stderr(file).spawn().unwrap_or_else(|e| panic!("starting {name}: {e}"));
        Proc { name: name.into(), child: Some(child), stderr_file: Some(path.to_path_buf()) }
    }

    /// Waits until the stderr file holds `needle` (panics after `limit` or when the process
    /// ended without it): a point the process has reached, instead of a sleep.
    pub fn wait_for_stderr(&mut self, needle: &str, limit: Duration) {
        let path = self.stderr_file.clone().expect("started with spawn_with_stderr_file");
        let t0 = Instant::now();
        loop {
            let text = std::fs::read_to_string(&path).unwrap_or_default();
            if text.contains(needle) {
                return;
            }
            let ended = self.child.as_mut().and_then(|c| c.try_wait().ok().flatten());
            assert!(ended.is_none() && t0.elapsed() < limit, "{}: no {needle:?} after {:?} ({ended:?}); stderr:\n{text}", self.name, t0.elapsed());
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    /// Waits until the process catches `sig` (its handler is installed: `SigCgt` in
    /// /proc/PID/status), the point from which a signal is a stop and no longer a kill.
    pub fn wait_for_signal_handler(&mut self, sig: i32, limit: Duration) {
        let status = format!("/proc/{}/status", self.pid());
        let t0 = Instant::now();
        loop {
            let caught = std::fs::read_to_string(&status)
                .ok()
                .and_then(|t| t.lines().find_map(|l| l.strip_prefix("SigCgt:").and_then(|m| u64::from_str_radix(m.trim(), 16).ok())))
                .is_some_and(|mask| mask & (1 << (sig - 1)) != 0);
            if caught {
                return;
            }
            let ended = self.child.as_mut().and_then(|c| c.try_wait().ok().flatten());
            assert!(ended.is_none() && t0.elapsed() < limit, "{}: no handler for signal {sig} after {:?} ({ended:?})", self.name, t0.elapsed());
            std::thread::sleep(Duration::from_millis(5));
        }
    }

    pub fn pid(&self) -> i32 {
        self.child.as_ref().map_or(0, |c| c.id() as i32)
    }

    /// Sends a signal (if still running).
    pub fn signal(&self, sig: i32) {
        if let Some(c) = &self.child {
            // SAFETY: kill on our own unreaped child's pid.
            unsafe {
                libc::kill(c.id() as libc::pid_t, sig);
            }
        }
    }

    /// Waits for the exit (killing it after [`RUN_LIMIT`]) and returns its output.
    pub fn finish(mut self) -> Output {
        let mut child = self.child.take().expect("not finished yet");
        // Drain the pipes in threads so a chatty child cannot block on a full pipe.
        let mut so = child.stdout.take().expect("piped");
        let mut se: Box<dyn std::io::Read + Send> = match (child.stderr.take(), &self.stderr_file) {
            (Some(pipe), _) => Box::new(pipe),
            // read after the exit below: the file is complete then
            (None, Some(_)) => Box::new(std::io::empty()),
            (None, None) => panic!("stderr neither piped nor in a file"),
        };
        let t_out = std::thread::spawn(move || {
            let mut v = Vec::new();
            let _ = std::io::Read::read_to_end(&mut so, &mut v);
            v
        });
        let t_err = std::thread::spawn(move || {
            let mut v = Vec::new();
            let _ = std::io::Read::read_to_end(&mut se, &mut v);
            v
        });
        let start = Instant::now();
        let status: ExitStatus = loop {
            if let Some(s) = child.try_wait().expect("try_wait") {
                break s;
            }
            if start.elapsed() > RUN_LIMIT {
                let _ = child.kill();
                let _ = child.wait();
                panic!("{} did not finish within {:?}", self.name, RUN_LIMIT);
            }
            std::thread::sleep(Duration::from_millis(20));
        };
        let mut stderr = t_err.join().unwrap_or_default();
        if let Some(path) = &self.stderr_file {
            stderr = std::fs::read(path).unwrap_or_default();
        }
        Output { status, stdout: t_out.join().unwrap_or_default(), stderr }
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

/// Runs a command to completion (with the [`RUN_LIMIT`] safety net).
pub fn run(name: &str, cmd: Command) -> Output {
    Proc::spawn(name, cmd).finish()
}

/// Panics with both output streams unless the run exited 0.
pub fn expect_success(name: &str, out: &Output) {
    assert!(
        out.status.success(),
        "{name} failed with {}\n--- stdout\n{}\n--- stderr\n{}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

/// Parsed JSON file.
pub fn read_json(path: &Path) -> Value {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// A CSV file as a header and rows of cells (every row must have the header's arity).
pub struct Csv {
    pub header: Vec<String>,
    pub rows: Vec<Vec<String>>,
}

impl Csv {
    pub fn read(path: &Path) -> Csv {
        let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        let mut lines = text.lines();
        let header: Vec<String> = lines.next().unwrap_or_else(|| panic!("{} is empty", path.display())).split(',').map(String::from).collect();
        let rows: Vec<Vec<String>> = lines.map(|l| l.split(',').map(String::from).collect()).collect();
        for (i, r) in rows.iter().enumerate() {
            assert_eq!(r.len(), header.len(), "{} row {}: {} cells, header has {}", path.display(), i + 1, r.len(), header.len());
        }
        Csv { header, rows }
    }

    pub fn col(&self, name: &str) -> usize {
        self.header.iter().position(|h| h == name).unwrap_or_else(|| panic!("no column {name} in {:?}", self.header))
    }

    /// Column as numbers (empty cells as NaN).
    pub fn f64s(&self, name: &str) -> Vec<f64> {
        let i = self.col(name);
        self.rows.iter().map(|r| if r[i].is_empty() { f64::NAN } else { r[i].parse().unwrap_or_else(|_| panic!("{name}: {:?} is not a number", r[i])) }).collect()
    }
}

/// Columns of the trajectory CSV that depend on timing, not on the trajectory (the solve
/// time, and the arrival stamp a loop has and an offline run does not).
pub const TIMING_COLUMNS: [&str; 2] = ["solve_us", "state_recv_mono_ns"];

/// Compares two trajectory CSVs over the first `rows` rows: same header, numeric cells within
/// `tol` (empty cells must match), text cells equal; timing columns skipped. Returns the
/// largest numeric difference, or an error naming the first mismatch.
pub fn compare_trajectories(a: &Csv, b: &Csv, rows: usize, tol: f64) -> Result<f64, String> {
    if a.header != b.header {
        return Err(format!("headers differ: {:?} vs {:?}", a.header, b.header));
    }
    if a.rows.len() < rows || b.rows.len() < rows {
        return Err(format!("need {rows} rows, have {} and {}", a.rows.len(), b.rows.len()));
    }
    let skip: Vec<usize> = TIMING_COLUMNS.iter().filter_map(|c| a.header.iter().position(|h| h == c)).collect();
    let mut max = 0.0f64;
    for r in 0..rows {
        for (c, name) in a.header.iter().enumerate() {
            if skip.contains(&c) {
                continue;
            }
            let (x, y) = (&a.rows[r][c], &b.rows[r][c]);
            match (x.parse::<f64>(), y.parse::<f64>()) {
                (Ok(x), Ok(y)) => {
                    let d = (x - y).abs();
                    if d.is_nan() || d > tol {
                        return Err(format!("row {r} column {name}: {x} vs {y} (diff {d})"));
                    }
                    max = max.max(d);
                }
                _ => {
                    if x != y {
                        return Err(format!("row {r} column {name}: {x:?} vs {y:?}"));
                    }
                }
            }
        }
    }
    Ok(max)
}

/// Checks a LatencyStats object: all keys, n as expected, ordered quantiles, positive.
pub fn check_stats(name: &str, v: &Value, n: u64) {
    let f = |k: &str| v.get(k).and_then(Value::as_f64).unwrap_or_else(|| panic!("{name}.{k} missing in {v}"));
    assert_eq!(v.get("n").and_then(Value::as_u64), Some(n), "{name}.n in {v}");
    let q = ["min", "p50", "p90", "p99", "p999", "max"].map(f);
    assert!(q[0] > 0.0, "{name}: min {} must be positive", q[0]);
    assert!(q.windows(2).all(|w| w[0] <= w[1]), "{name}: quantiles not ordered: {q:?}");
    let mean = f("mean");
    assert!(q[0] <= mean && mean <= q[5], "{name}: mean {mean} outside [min, max]");
}

/// Numeric fields of a JSON object as a map (for compact assertions).
pub fn numbers(v: &Value) -> HashMap<String, f64> {
    v.as_object().map_or_else(HashMap::new, |m| m.iter().filter_map(|(k, v)| v.as_f64().map(|x| (k.clone(), x))).collect())
}

/// Slack added to every detection bound derived from the configuration (scheduling on a
/// loaded 2-core machine, the dead-node scan, process start-up): a generous bound, not a
/// tight timing assertion. Documented in the README, *Faults*.
pub const DETECT_SLACK_MS: f64 = 500.0;

/// `v` at a JSON pointer as u64 / f64, panicking with the document when absent.
pub fn u64_at(v: &Value, ptr: &str) -> u64 {
    v.pointer(ptr).and_then(Value::as_u64).unwrap_or_else(|| panic!("{ptr} missing or not an integer in {v}"))
}

pub fn f64_at(v: &Value, ptr: &str) -> f64 {
    v.pointer(ptr).and_then(Value::as_f64).unwrap_or_else(|| panic!("{ptr} missing or not a number in {v}"))
}

/// Every file under `dir` (recursively).
pub fn files_under(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).into_iter().flatten().flatten() {
            let p = e.path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.push(p);
            }
        }
    }
    out.sort();
    out
}

/// Every `.json` file under `dir` parses, and every `.csv` has rows of its header's arity
/// (what a fault left behind is complete and parseable). Returns how many files were checked.
pub fn assert_outputs_parseable(dir: &Path) -> usize {
    let mut n = 0;
    for p in files_under(dir) {
        match p.extension().and_then(|e| e.to_str()) {
            Some("json") => {
                read_json(&p);
                n += 1;
            }
            Some("csv") => {
                let text = std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
                assert!(text.is_empty() || text.ends_with('\n'), "{}: last line incomplete", p.display());
                Csv::read(&p);
                n += 1;
            }
            _ => {}
        }
    }
    n
}

/// No panic message in `texts` nor in any `stderr.log` under `dir`.
pub fn assert_no_panic(dir: &Path, texts: &[&[u8]]) {
    for t in texts {
        let t = String::from_utf8_lossy(t);
        assert!(!t.contains("panicked"), "panic in output:\n{t}");
    }
    for p in files_under(dir).into_iter().filter(|p| p.file_name().is_some_and(|n| n == "stderr.log")) {
        let t = std::fs::read_to_string(&p).unwrap_or_default();
        assert!(!t.contains("panicked"), "panic in {}:\n{t}", p.display());
    }
}

/// Waits until `path` exists; fails the test after `limit` (a bound against hangs, not a
/// timing assertion).
pub fn wait_for_file(path: &Path, limit: Duration) {
    let t0 = Instant::now();
    while !path.exists() {
        assert!(t0.elapsed() < limit, "{} did not appear within {limit:?}", path.display());
        std::thread::sleep(Duration::from_millis(2));
    }
}

/// Waits until the text file `path` has at least `lines` lines (e.g. a CSV's header and
/// rows: the loop is running); fails the test after `limit`.
pub fn wait_for_lines(path: &Path, lines: usize, limit: Duration) {
    let t0 = Instant::now();
    while std::fs::read_to_string(path).map_or(0, |t| t.lines().count()) < lines {
        assert!(t0.elapsed() < limit, "{} did not reach {lines} lines within {limit:?}", path.display());
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// The run exited `code` and its stderr mentions every one of `words` (and no panic).
pub fn expect_exit(name: &str, out: &Output, code: i32, words: &[&str]) {
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(code), "{name}: exit {:?}, expected {code}\n{err}", out.status.code());
    for w in words {
        assert!(err.contains(w), "{name}: stderr does not mention {w:?}:\n{err}");
    }
    assert!(!err.contains("panicked"), "{name}: {err}");
}

/// Each `(binary, args, word)` is bad input: the binary exits 2 and its message names `word`.
/// `--out` points at a directory nothing may be written to.
pub fn assert_bad_input(cases: &[(&str, &[&str], &str)]) {
    for (bin, args, field) in cases {
        // a folder of its own: an earlier case's leftovers must not decide this one
        let dir = TempDir::new("bad-input");
        let mut c = command(bin);
        c.args(*args).arg("--out").arg(dir.join("never-written"));
        let out = run(bin, c);
        expect_exit(&format!("{bin} {args:?}"), &out, 2, &[field]);
    }
}
