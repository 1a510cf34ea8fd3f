//! `rehearse --campaign FILE`: a list of cases and faults (TOML) run as real process pairs,
//! one `rehearse` child per case (one at a time, or `--campaign-jobs N` at once, each on its
//! own prefix and in its own `DIR/<case>/`), their summaries gathered into one table with a
//! verdict per case: `DIR/campaign.json`, `DIR/campaign.txt`.
//!
//! ```toml
//! jobs = 2                  # optional; --campaign-jobs wins
//! [[case]]
//! name = "heavy"            # [A-Za-z0-9_-], unique: the case's directory
//! mass_scale = 1.5
//! inertia_scale = 1.5
//! [[case]]
//! name = "stall"
//! fault = "controller-stall"
//! fault_step = 40
//! expect_settled = false    # default: true without a fault, unchecked with one
//! ```
//!
//! A case passes when its `rehearse` exits with `expect_exit` (default 0), it settled (error
//! below 5 cm from `settle_by_s`, default 12 s, on) when that is expected, and no torque above
//! u_max reached the plant. Exit codes: 0 every case passed, 1 a case failed, 2 bad input (the
//! file, naming the key), 128 + signal when stopped (running cases are stopped with SIGTERM;
//! the table of the finished ones is written).

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use clap::ValueEnum;
use serde::Deserialize;
use serde_json::{json, Value};

use crate::scenario::Scenario;

/// Most cases one file may hold.
pub const MAX_CASES: usize = 200;
/// Most cases run at once.
pub const MAX_JOBS: usize = 8;
/// Largest campaign file read.
const MAX_FILE_BYTES: u64 = 1 << 20;

/// Why a campaign could not run or did not pass.
#[derive(Debug, thiserror::Error)]
pub enum CampaignError {
    #[error("{option}: {message}")]
    BadInput { option: String, message: String },
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    /// `--out` could not be claimed (a live run's or campaign's folder: exit 2).
    #[error(transparent)]
    OutDir(runtime::files::OutputError),
}

impl CampaignError {
    fn bad(option: impl Into<String>, message: impl Into<String>) -> CampaignError {
        CampaignError::BadInput { option: option.into(), message: message.into() }
    }

    pub fn exit_code(&self) -> u8 {
        match self {
            CampaignError::BadInput { .. } => 2,
            CampaignError::Io { .. } => 1,
            CampaignError::OutDir(e) => if e.is_refusal() { 2 } else { 1 },
        }
    }
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct CampaignFile {
    jobs: Option<usize>,
    #[serde(default)]
    case: Vec<CaseSpec>,
}

/// One case: the `rehearse` options it sets and what it expects.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CaseSpec {
    pub name: String,
    pub config: Option<PathBuf>,
    pub mass_scale: Option<f64>,
    pub inertia_scale: Option<f64>,
    pub reference: Option<String>,
    pub formulation: Option<String>,
    pub solver: Option<String>,
    pub duration: Option<f64>,
    pub mode: Option<String>,
    pub time_scale: Option<f64>,
    pub fault: Option<String>,
    pub fault_step: Option<u64>,
    pub fault_every: Option<u64>,
    pub fault_ms: Option<f64>,
    #[serde(default)]
    pub expect_exit: u8,
    pub expect_settled: Option<bool>,
    #[serde(default = "default_settle_by")]
    pub settle_by_s: f64,
}

fn default_settle_by() -> f64 {
    12.0
}

impl CaseSpec {
    /// The child's command line (without `--out` and `--prefix`).
    fn args(&self) -> Vec<String> {
        let mut a = vec!["--no-plots".to_string()];
        let mut opt = |k: &str, v: Option<String>| {
            if let Some(v) = v {
                a.push(format!("--{k}"));
                a.push(v);
            }
        };
        opt("config", self.config.as_ref().map(|p| p.display().to_string()));
        opt("mass-scale", self.mass_scale.map(|v| v.to_string()));
        opt("inertia-scale", self.inertia_scale.map(|v| v.to_string()));
        opt("reference", self.reference.clone());
        opt("formulation", self.formulation.clone());
        opt("solver", self.solver.clone());
        opt("duration", self.duration.map(|v| v.to_string()));
        opt("mode", self.mode.clone());
        opt("time-scale", self.time_scale.map(|v| v.to_string()));
        opt("fault", self.fault.clone());
        opt("fault-step", self.fault_step.map(|v| v.to_string()));
        opt("fault-every", self.fault_every.map(|v| v.to_string()));
        opt("fault-ms", self.fault_ms.map(|v| v.to_string()));
        a
    }

    fn expects_settled(&self) -> bool {
        self.expect_settled.unwrap_or(self.fault.is_none())
    }
}

/// Reads and checks a campaign file: structure, names, counts and the values this launcher
/// can check without starting anything (the children check the rest, and say so: exit 2).
pub fn load(path: &Path) -> Result<(Vec<CaseSpec>, Option<usize>), CampaignError> {
    let text = runtime::files::read_bounded("--campaign", path, MAX_FILE_BYTES).map_err(|e| CampaignError::bad("--campaign", e.to_string()))?;
    let file: CampaignFile = toml::from_str(&text).map_err(|e| {
        let key = e.span().map(|s| format!(" {}", shared::config::locate_key(&text, s.start))).unwrap_or_default();
        CampaignError::bad(format!("--campaign {}{key}", path.display()), e.message().trim().to_string())
    })?;
    if file.case.is_empty() {
        return Err(CampaignError::bad("--campaign", "holds no [[case]]"));
    }
    if file.case.len() > MAX_CASES {
        return Err(CampaignError::bad("--campaign", format!("{} cases, at most {MAX_CASES} are accepted", file.case.len())));
    }
    let mut names = std::collections::HashSet::new();
    for (i, c) in file.case.iter().enumerate() {
        let key = |k: &str| format!("--campaign case[{i}].{k}");
        let good = !c.name.is_empty() && c.name.len() <= 64 && c.name.chars().all(|ch| ch.is_ascii_alphanumeric() || ch == '-' || ch == '_');
        if !good {
            return Err(CampaignError::bad(key("name"), format!("{:?} must be 1..=64 of [A-Za-z0-9_-]", c.name)));
        }
        if !names.insert(c.name.clone()) {
            return Err(CampaignError::bad(key("name"), format!("{:?} is used twice", c.name)));
        }
        // the ranges the case's rehearse checks, so a case is refused here, before any starts
        for (k, v) in [("mass_scale", c.mass_scale), ("inertia_scale", c.inertia_scale)] {
            if let Some(e) = v.and_then(|v| shared::config::check_plant_scale(k, v).err()) {
                return Err(CampaignError::bad(key(k), e.message));
            }
        }
        if let Some(e) = c.time_scale.and_then(|v| runtime::cli::check_time_scale("time_scale", v).err()) {
            return Err(CampaignError::bad(key("time_scale"), e.message));
        }
        if let Some(d) = c.duration {
            if !(d.is_finite() && d > 0.0 && d <= 1e6) {
                return Err(CampaignError::bad(key("duration"), format!("{d} must be in (0, 1e6]")));
            }
        }
        if !(c.settle_by_s.is_finite() && c.settle_by_s > 0.0) {
            return Err(CampaignError::bad(key("settle_by_s"), format!("{} must be > 0", c.settle_by_s)));
        }
        if let Some(f) = &c.fault {
            Scenario::from_str(f, false).map_err(|_| CampaignError::bad(key("fault"), format!("'{f}' is not a fault scenario (see rehearse --help)")))?;
        }
        if let Some(m) = &c.mode {
            m.parse::<shared::choice::LoopMode>().map_err(|e| CampaignError::bad(key("mode"), e.to_string()))?;
        }
        if let Some(v) = &c.solver {
            v.parse::<shared::choice::SolverKind>().map_err(|e| CampaignError::bad(key("solver"), e.to_string()))?;
        }
        if let Some(r) = &c.reference {
            r.parse::<shared::config::ReferenceKind>().map_err(|e| CampaignError::bad(key("reference"), e.to_string()))?;
        }
        if let Some(f) = &c.formulation {
            f.parse::<shared::config::Formulation>().map_err(|e| CampaignError::bad(key("formulation"), e.to_string()))?;
        }
        if let Some(p) = &c.config {
            runtime::files::load_config(p).map_err(|e| CampaignError::bad(key("config"), e.to_string()))?;
        }
    }
    if let Some(j) = file.jobs {
        check_jobs("--campaign jobs", j)?;
    }
    Ok((file.case, file.jobs))
}

pub fn check_jobs(option: &str, jobs: usize) -> Result<usize, CampaignError> {
    if (1..=MAX_JOBS).contains(&jobs) {
        Ok(jobs)
    } else {
        Err(CampaignError::bad(option, format!("{jobs} must be in 1..={MAX_JOBS}")))
    }
}

/// One finished case.
struct Finished {
    spec: CaseSpec,
    exit: Option<i32>,
    wall_s: f64,
    summary: Value,
}

impl Finished {
    /// Pass/fail and why.
    fn verdict(&self, u_max: f64) -> (bool, Vec<String>) {
        let mut why = Vec::new();
        if self.exit != Some(i32::from(self.spec.expect_exit)) {
            why.push(format!("exit {} (expected {})", self.exit.map_or("signal".into(), |c| c.to_string()), self.spec.expect_exit));
        }
        let settle = self.summary.get("settle_time_s").and_then(Value::as_f64);
        if self.spec.expects_settled() && settle.is_none_or(|t| t > self.spec.settle_by_s) {
            why.push(format!("not settled by {} s", self.spec.settle_by_s));
        }
        let above = self.summary.get("torques_above_umax").and_then(Value::as_u64).unwrap_or(0);
        let max_u = self.summary.get("max_input_norm").and_then(Value::as_f64);
        if above > 0 || max_u.is_some_and(|u| u > u_max * (1.0 + 1e-9)) {
            why.push(format!("||u|| above u_max ({above} torques at the plant)"));
        }
        if self.summary.is_null() && self.spec.expect_exit == 0 {
            why.push("no summary.json".into());
        }
        (why.is_empty(), why)
    }
}

fn u_max_of(spec: &CaseSpec) -> f64 {
    spec.config
        .as_ref()
        .and_then(|p| runtime::files::load_config(p).ok())
        .unwrap_or_default()
        .limits
        .u_max
}

struct Running {
    spec: CaseSpec,
    child: Child,
    dir: PathBuf,
    start: Instant,
}

fn start(exe: &Path, out: &Path, prefix: &str, spec: &CaseSpec) -> Result<Running, CampaignError> {
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| CampaignError::Io { path, source }
    };
    // not through a link to a folder elsewhere: the case's rehearse would replace a run there
    let dir = runtime::files::output_subdir("--out", out, &spec.name).map_err(CampaignError::OutDir)?;
    let log_path = dir.join("rehearse.log");
    let log = runtime::files::create_regular(&log_path).map_err(|e| CampaignError::Io { path: log_path.clone(), source: std::io::Error::other(e.to_string()) })?;
    let err = log.try_clone().map_err(io(&log_path))?;
    let child = Command::new(exe)
        .args(spec.args())
        .arg("--out")
        .arg(&dir)
        // the case's folder is the campaign's: a campaign run again replaces its cases
        .arg("--replace")
        .arg("--prefix")
        .arg(prefix)
        .stdin(Stdio::null())
        .stdout(log)
        .stderr(err)
        .spawn()
        .map_err(io(exe))?;
    Ok(Running { spec: spec.clone(), child, dir, start: Instant::now() })
}

/// The cases in flight and those done.
struct Pool<'a> {
    cases: &'a [CaseSpec],
    exe: PathBuf,
    out: &'a Path,
    /// Prefix stem of this campaign; case i runs on `<base>c<i>`.
    base: String,
    running: Vec<Running>,
    done: Vec<Finished>,
    stopped: bool,
}

impl Pool<'_> {
    /// Keeps `jobs` cases running until every case finished (or a stop was requested).
    fn drive(&mut self, jobs: usize) -> Result<(), CampaignError> {
        let mut queue = self.cases.iter().enumerate();
        loop {
            while !self.stopped && self.running.len() < jobs {
                let Some((i, spec)) = queue.next() else { break };
                eprintln!("rehearse campaign: case {}/{} {} started", i + 1, self.cases.len(), spec.name);
                self.running.push(start(&self.exe, self.out, &format!("{}c{i}", self.base), spec)?);
            }
            if self.running.is_empty() {
                return Ok(());
            }
            if runtime::signals::stop_requested() && !self.stopped {
                self.stopped = true;
                self.signal_all();
            }
            let mut i = 0;
            while i < self.running.len() {
                match self.running[i].child.try_wait() {
                    Ok(Some(status)) => {
                        let r = self.running.swap_remove(i);
                        let summary = crate::merge::read_json(&r.dir.join("summary.json")).unwrap_or(Value::Null);
                        let f = Finished { spec: r.spec, exit: status.code(), wall_s: r.start.elapsed().as_secs_f64(), summary };
                        eprintln!("rehearse campaign: {} finished: exit {:?} in {:.1} s", f.spec.name, f.exit, f.wall_s);
                        self.done.push(f);
                    }
                    Ok(None) => i += 1,
                    Err(e) => return Err(CampaignError::Io { path: self.running[i].dir.clone(), source: e }),
                }
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    fn signal_all(&self) {
        for r in &self.running {
            // SAFETY: kill on our own unreaped child's pid.
            unsafe {
                libc::kill(r.child.id() as libc::pid_t, libc::SIGTERM);
            }
        }
    }
}

/// Runs every case, `jobs` at once, and writes the table. Returns the exit code.
pub fn run(cases: &[CaseSpec], jobs: usize, out: &Path) -> Result<u8, CampaignError> {
    let exe = std::env::current_exe().map_err(|e| CampaignError::Io { path: "rehearse".into(), source: e })?;
    // as controller campaign's --out: not a live run's folder, nor a live campaign's
    let _claim = runtime::files::OutDir::claim("--out", out, runtime::files::Role::Campaign).map_err(CampaignError::OutDir)?;
    // controller campaign's campaign.json (the same role) is another table: not replaced
    for name in ["campaign.json", "campaign.txt"] {
        runtime::files::check_output_file("--out", &out.join(name)).map_err(CampaignError::OutDir)?;
    }
    runtime::files::check_replaceable("--out", &out.join("campaign.json"), "rehearse --campaign table", |t| {
        serde_json::from_str::<Value>(t).is_ok_and(|v| v.get("cases").is_some_and(Value::is_array))
    })
    .map_err(CampaignError::OutDir)?;
    let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.subsec_nanos());
    let mut pool = Pool { cases, exe, out, base: format!("rc{}x{nanos}", std::process::id()), running: Vec::new(), done: Vec::new(), stopped: false };
    if let Err(e) = pool.drive(jobs) {
        // a case could not be started or watched: stop the others rather than orphan them
        pool.signal_all();
        for r in &mut pool.running {
            let _ = r.child.wait();
        }
        return Err(e);
    }
    let mut done = pool.done;
    // the file's order, whatever finished first
    done.sort_by_key(|f| cases.iter().position(|c| c.name == f.spec.name));
    let (table, json, all_pass) = report(&done, cases.len());
    crate::say(format_args!("{table}"));
    let write = |name: &str, text: &str| runtime::files::write_atomic(&out.join(name), text).map_err(|e| CampaignError::Io { path: out.join(name), source: e });
    write("campaign.txt", &table)?;
    write("campaign.json", &(serde_json::to_string_pretty(&json).unwrap_or_default() + "\n"))?;
    Ok(if pool.stopped { runtime::signals::exit_code() } else if all_pass { 0 } else { 1 })
}

/// The table (text) and the JSON of the finished cases, and whether all passed.
fn report(done: &[Finished], total: usize) -> (String, Value, bool) {
    let mut t = String::new();
    let _ = writeln!(t, "{:<24} {:<18} {:>6} {:>6} {:>5} {:>9} {:>11} {:>8} {:>7}  verdict", "case", "fault", "m x", "I x", "exit", "settle s", "final m", "max|u|", "wall s");
    let mut rows = Vec::new();
    let mut all_pass = done.len() == total;
    for f in done {
        let (pass, why) = f.verdict(u_max_of(&f.spec));
        all_pass &= pass;
        let g = |k: &str| f.summary.get(k).and_then(Value::as_f64);
        let _ = writeln!(
            t,
            "{:<24} {:<18} {:>6} {:>6} {:>5} {:>9} {:>11} {:>8} {:>7.1}  {}",
            f.spec.name,
            f.spec.fault.as_deref().unwrap_or("-"),
            f.spec.mass_scale.unwrap_or(1.0),
            f.spec.inertia_scale.unwrap_or(1.0),
            f.exit.map_or("sig".into(), |c| c.to_string()),
            g("settle_time_s").map_or("never".into(), |v| format!("{v:.1}")),
            g("final_position_error_m").map_or("-".into(), |v| format!("{v:.2e}")),
            g("max_input_norm").map_or("-".into(), |v| format!("{v:.3}")),
            f.wall_s,
            if pass { "pass".to_string() } else { format!("FAIL: {}", why.join("; ")) }
        );
        rows.push(json!({
            "name": f.spec.name,
            "fault": f.spec.fault,
            "mass_scale": f.spec.mass_scale.unwrap_or(1.0),
            "inertia_scale": f.spec.inertia_scale.unwrap_or(1.0),
            "exit": f.exit,
            "expect_exit": f.spec.expect_exit,
            "expect_settled": f.spec.expects_settled(),
            "settle_time_s": f.summary.get("settle_time_s"),
            "final_position_error_m": f.summary.get("final_position_error_m"),
            "max_input_norm": f.summary.get("max_input_norm"),
            "torques_above_umax": f.summary.get("torques_above_umax"),
            "wall_s": f.wall_s,
            "pass": pass,
            "why": why,
        }));
    }
    let passed = rows.iter().filter(|r| r["pass"] == true).count();
    let _ = writeln!(t, "{passed}/{total} cases passed{}", if done.len() < total { format!(" ({} not run: stopped)", total - done.len()) } else { String::new() });
    (t, json!({"schema_version": 1, "cases": rows, "total": total, "finished": done.len(), "passed": passed, "all_passed": all_pass}), all_pass)
}

/// `--out` of `rehearse --campaign` when none is given.
pub const DEFAULT_OUT: &str = "out/rehearse-campaign";

/// Options other than these make no sense with `--campaign` (they belong in the file).
const CAMPAIGN_OPTIONS: [&str; 3] = ["--campaign", "--campaign-jobs", "--out"];

/// `rehearse --campaign FILE`.
pub fn command(file: &Path, jobs: Option<usize>, out: &Path) -> std::process::ExitCode {
    let result = (|| {
        if let Some(why) = crate::cli::not_utf8("--out", out) {
            return Err(CampaignError::bad("--out", why));
        }
        let mut args = provenance::argv().into_iter().skip(1);
        while let Some(a) = args.next() {
            let name = a.split('=').next().unwrap_or_default().to_string();
            if !CAMPAIGN_OPTIONS.contains(&name.as_str()) {
                return Err(CampaignError::bad(name, "does not apply with --campaign: set it per case in the file"));
            }
            if !a.contains('=') {
                args.next();
            }
        }
        let (cases, file_jobs) = load(file)?;
        let jobs = match jobs {
            Some(j) => check_jobs("--campaign-jobs", j)?,
            None => file_jobs.unwrap_or(1),
        };
        run(&cases, jobs, out)
    })();
    match result {
        Ok(code) => std::process::ExitCode::from(code),
        Err(e) => {
            eprintln!("rehearse: {e}");
            std::process::ExitCode::from(e.exit_code())
        }
    }
}
