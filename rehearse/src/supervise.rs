//! The launcher's children: start them with their output copied to a log file and to our
//! stderr, forward stop requests, stop the others when one fails, stop the services (the
//! bridges of a two-host run) once plant and controller have ended, and carry out a
//! disruption (SIGKILL of a victim, or a link cut, when a CSV reaches step K; restart or
//! restore after a pause).

use std::fs;
use std::io::{BufRead, BufReader, Read, Write};
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use shared::contract::mono_now_ns;

use crate::Fail;

/// A started child process.
pub struct Proc {
    /// `plant`, `controller`, or a bridge (`bridge-plant-side`, `bridge-controller-side`).
    pub role: &'static str,
    /// 1 for the first process of the role, 2 for a restarted one.
    pub instance: u32,
    pub out: PathBuf,
    pub child: Child,
    pub status: Option<ExitStatus>,
    /// Killed by the launcher on purpose (crash scenario): its exit is not a failure.
    pub killed_by_us: bool,
    /// Runs until told to stop (a bridge): the run is over when every other process has
    /// ended, and then services get SIGTERM.
    pub service: bool,
    copiers: Vec<std::thread::JoinHandle<()>>,
}

/// Most bytes of a child's output kept in its `stderr.log` (and echoed); the rest is read and
/// counted, so a flooding child neither fills the disk nor blocks on a full pipe.
const LOG_CAP_BYTES: u64 = 16 << 20;
/// Longest piece of one line handled at once (a line without newlines is cut into pieces).
const LINE_PIECE: usize = 64 << 10;

fn copy_lines(src: impl Read + Send + 'static, log: fs::File, echo: bool) -> std::thread::JoinHandle<()> {
    std::thread::spawn(move || {
        let mut log = log;
        let mut reader = BufReader::new(src);
        let (mut kept, mut dropped) = (0u64, 0u64);
        let mut line = Vec::with_capacity(256);
        loop {
            line.clear();
            match (&mut reader).take(LINE_PIECE as u64).read_until(b'\n', &mut line) {
                Ok(0) | Err(_) => break,
                Ok(n) => {
                    if kept + n as u64 > LOG_CAP_BYTES {
                        dropped += n as u64;
                        continue;
                    }
                    kept += n as u64;
                    let _ = log.write_all(&line);
                    if echo {
                        eprintln!("  {}", String::from_utf8_lossy(&line).trim_end_matches('\n'));
                    }
                }
            }
        }
        if dropped > 0 {
            let note = format!("[rehearse: this log keeps the first {kept} bytes; {dropped} more bytes of output were dropped]\n");
            let _ = log.write_all(note.as_bytes());
            if echo {
                eprint!("  {note}");
            }
        }
        let _ = log.flush();
    })
}

/// How to start a child: `wrapper` (e.g. `ip netns exec NS`, empty to run it directly)
/// followed by the program and its arguments.
pub struct Launch<'a> {
    pub role: &'static str,
    pub instance: u32,
    pub wrapper: &'a [String],
    pub program: &'a Path,
    pub args: &'a [String],
    pub out: &'a Path,
    pub service: bool,
}

/// Starts a child as `l` says, in its own process group, stdout and stderr copied to
/// `out/stderr.log` and echoed.
pub fn launch(l: &Launch<'_>) -> Result<Proc, Fail> {
    let Launch { role, instance, wrapper, program, args, out, service } = *l;
    fs::create_dir_all(out).map_err(|e| Fail::Failed(format!("--out {}: {e}", out.display())))?;
    let log_path = out.join("stderr.log");
    // never through a link left at the name
    let log = runtime::files::create_regular(&log_path).map_err(|e| Fail::Failed(e.to_string()))?;
    let log2 = log.try_clone().map_err(|e| Fail::Failed(format!("{}: {e}", log_path.display())))?;
    let mut cmd = match wrapper.split_first() {
        Some((w, rest)) => {
            let mut c = Command::new(w);
            c.args(rest).arg(program);
            c
        }
        None => Command::new(program),
    };
    cmd.args(args).stdin(Stdio::null()).stdout(Stdio::piped()).stderr(Stdio::piped());
    // Own process group: a terminal's Ctrl-C reaches only us, and we forward it once.
    cmd.process_group(0);
    // SAFETY: prctl is async-signal-safe; nothing else runs between fork and exec.
    unsafe {
        cmd.pre_exec(|| {
            // If the launcher dies, the children are told to stop (and write their outputs).
            libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
            Ok(())
        });
    }
    let mut child = cmd.spawn().map_err(|e| Fail::Failed(format!("starting {}: {e}", program.display())))?;
    let mut copiers = Vec::new();
    if let Some(o) = child.stdout.take() {
        copiers.push(copy_lines(o, log2, true));
    }
    if let Some(e) = child.stderr.take() {
        copiers.push(copy_lines(e, log, true));
    }
    Ok(Proc { role, instance, out: out.to_path_buf(), child, status: None, killed_by_us: false, service, copiers })
}

pub fn signal(p: &Proc, sig: i32) {
    if p.status.is_none() {
        // SAFETY: kill with a pid we own (our child, not yet reaped).
        unsafe {
            libc::kill(p.child.id() as libc::pid_t, sig);
        }
    }
}

/// Complete data rows of a CSV file (lines after the header that end in a newline).
pub fn csv_rows(path: &Path) -> u64 {
    fs::read(path).map_or(0, |b| (b.iter().filter(|c| **c == b'\n').count() as u64).saturating_sub(1))
}

/// Counts the complete rows of a growing CSV file, reading only what was appended.
struct RowCounter {
    path: PathBuf,
    offset: u64,
    newlines: u64,
}

impl RowCounter {
    fn new(path: &Path) -> RowCounter {
        RowCounter { path: path.to_path_buf(), offset: 0, newlines: 0 }
    }

    fn rows(&mut self) -> u64 {
        use std::io::{Seek, SeekFrom};
        if let Ok((mut f, len)) = runtime::files::open_regular("the watched CSV", &self.path) {
            if len < self.offset {
                // recreated: start over
                self.offset = 0;
                self.newlines = 0;
            }
            if len > self.offset && f.seek(SeekFrom::Start(self.offset)).is_ok() {
                let mut buf = Vec::new();
                if f.take(len - self.offset).read_to_end(&mut buf).is_ok() {
                    self.offset += buf.len() as u64;
                    self.newlines += buf.iter().filter(|c| **c == b'\n').count() as u64;
                }
            }
        }
        self.newlines.saturating_sub(1)
    }
}

/// What a disruption does.
pub enum Disrupt<'a> {
    /// SIGKILL the newest process of role `victim`, later start a new one with `respawn`.
    Kill { victim: &'static str, respawn: &'a dyn Fn() -> Result<Proc, Fail> },
    /// `set(false)` (cut the link `what`), later `set(true)` (restore it).
    Toggle { what: &'static str, set: &'a dyn Fn(bool) -> Result<(), String> },
}

/// A disruption to carry out when `csv` (written by the process of role `watch`) holds
/// `at_rows` rows; undone `restart_after` later.
pub struct Crash<'a> {
    pub disrupt: Disrupt<'a>,
    pub watch: &'static str,
    pub csv: PathBuf,
    pub at_rows: u64,
    pub restart_after: Duration,
}

impl Crash<'_> {
    /// The killed role, or the cut link's name.
    pub fn victim(&self) -> &'static str {
        match self.disrupt {
            Disrupt::Kill { victim, .. } => victim,
            Disrupt::Toggle { what, .. } => what,
        }
    }
}

/// What the crash did.
#[derive(Debug, Clone, Default)]
pub struct CrashReport {
    pub victim: &'static str,
    /// Rows of the victim's CSV seen just before the kill, and just after it died.
    pub rows_at_kill: u64,
    pub rows_after_kill: u64,
    pub kill_mono_ns: u64,
    pub restart_mono_ns: Option<u64>,
    /// Why it was not carried out or not restarted.
    pub note: Option<String>,
}

fn spawn_waiter(tx: &mpsc::Sender<()>, pid: i32) {
    let tx = tx.clone();
    std::thread::spawn(move || {
        // waitid(WNOWAIT): block until the child exits without reaping it.
        // SAFETY: zeroed siginfo is a valid out-parameter.
        unsafe {
            let mut info: libc::siginfo_t = std::mem::zeroed();
            loop {
                let rc = libc::waitid(libc::P_PID, pid as libc::id_t, &mut info, libc::WEXITED | libc::WNOWAIT);
                if rc == 0 || std::io::Error::last_os_error().raw_os_error() != Some(libc::EINTR) {
                    break;
                }
            }
        }
        let _ = tx.send(());
    });
}

/// Waits for the children. Forwards a stop request to all; when one fails (other than by our
/// own SIGKILL), stops the others; when one (not a service) completes, gives the others
/// `grace` to finish; once every process but the services has ended, stops the services;
/// escalates to SIGKILL 10 s after a stop. Carries out `crash` if given. Returns the
/// forwarded signal, if any, and the crash report.
///
/// One piece: it is the supervisor's single wait loop, and each branch (stop forwarded, a
/// failure, a completion, the crash's kill and restart, the escalation) changes what the
/// others do next; split up, the order of those reactions within one tick would be hidden.
pub fn supervise(procs: &mut Vec<Proc>, grace: Duration, crash: Option<Crash<'_>>, live: &mut crate::status::Live) -> (Option<i32>, Option<CrashReport>) {
    let (tx, rx) = mpsc::channel::<()>();
    for p in procs.iter() {
        spawn_waiter(&tx, p.child.id() as i32);
    }
    let mut forwarded: Option<i32> = None;
    let mut stop_sent_at: Option<Instant> = None;
    let mut first_done_at: Option<Instant> = None;
    let mut killed = false;
    let mut services_stopped = false;
    let mut report: Option<CrashReport> = None;
    // armed: waiting for the victim to reach its step; then waiting to restart
    let mut armed = crash.is_some();
    let mut restart_at: Option<Instant> = None;
    let mut counter = crash.as_ref().map(|c| RowCounter::new(&c.csv));
    loop {
        let mut stop_now = false;
        for p in procs.iter_mut() {
            if p.status.is_none() {
                if let Ok(Some(s)) = p.child.try_wait() {
                    p.status = Some(s);
                    if p.killed_by_us {
                        if let Some(r) = report.as_mut() {
                            if let Some(c) = crash.as_ref() {
                                r.rows_after_kill = csv_rows(&c.csv);
                            }
                        }
                        continue;
                    }
                    if !s.success() && stop_sent_at.is_none() {
                        // one failed: the other would only wait for its peer
                        eprintln!("rehearse: {} #{} exited with {s}; stopping the other process", p.role, p.instance);
                        stop_sent_at = Some(Instant::now());
                        restart_at = None;
                        armed = false;
                        stop_now = true;
                        break;
                    }
                    if !p.service {
                        first_done_at.get_or_insert_with(Instant::now);
                    }
                }
            }
        }
        if stop_now {
            for q in procs.iter() {
                signal(q, libc::SIGTERM);
            }
        }
        if let (true, Some(c)) = (armed, crash.as_ref()) {
            let watched_running = procs.iter().rev().find(|p| p.role == c.watch).is_some_and(|p| p.status.is_none());
            let victim = match &c.disrupt {
                Disrupt::Kill { victim, .. } => procs.iter().rposition(|p| p.role == *victim).filter(|&i| procs[i].status.is_none()),
                Disrupt::Toggle { .. } => None,
            };
            let ready = watched_running && (matches!(c.disrupt, Disrupt::Toggle { .. }) || victim.is_some());
            if ready {
                let rows = counter.as_mut().map_or(0, RowCounter::rows);
                if rows >= c.at_rows {
                    let mut failed = None;
                    match &c.disrupt {
                        Disrupt::Kill { victim: name, .. } => {
                            let v = &mut procs[victim.expect("checked above")];
                            // SAFETY: kill with the pid of our own, not yet reaped child.
                            unsafe {
                                libc::kill(v.child.id() as libc::pid_t, libc::SIGKILL);
                            }
                            v.killed_by_us = true;
                            eprintln!("rehearse: fault: SIGKILL to the {name} at step {rows}; restart in {} ms", c.restart_after.as_millis());
                        }
                        Disrupt::Toggle { what, set } => match set(false) {
                            Ok(()) => eprintln!("rehearse: fault: {what} cut at step {rows}; restored in {} ms", c.restart_after.as_millis()),
                            Err(e) => failed = Some(e),
                        },
                    }
                    let at = mono_now_ns();
                    armed = false;
                    match failed {
                        None => {
                            report = Some(CrashReport { victim: c.victim(), rows_at_kill: rows, kill_mono_ns: at, ..CrashReport::default() });
                            restart_at = Some(Instant::now() + c.restart_after);
                        }
                        Some(e) => {
                            eprintln!("rehearse: fault: cutting the {}: {e}", c.victim());
                            report = Some(CrashReport { victim: c.victim(), note: Some(format!("not carried out: {e}")), ..CrashReport::default() });
                        }
                    }
                }
            } else {
                armed = false;
                report = Some(CrashReport {
                    victim: c.victim(),
                    note: Some(format!("the {} ended before reaching step {}", if watched_running { c.victim() } else { c.watch }, c.at_rows)),
                    ..CrashReport::default()
                });
            }
        }
        if let (Some(t), Some(c)) = (restart_at, crash.as_ref()) {
            match &c.disrupt {
                Disrupt::Kill { victim, respawn } => {
                    let others_running = procs.iter().any(|p| p.role != *victim && !p.service && p.status.is_none());
                    if !others_running || runtime::signals::stop_requested() {
                        restart_at = None;
                        if let Some(r) = report.as_mut() {
                            r.note = Some("not restarted: the other process had ended, or a stop was requested".into());
                        }
                    } else if Instant::now() >= t {
                        restart_at = None;
                        match respawn() {
                            Ok(p) => {
                                spawn_waiter(&tx, p.child.id() as i32);
                                eprintln!("rehearse: fault: restarted the {victim} (output in {})", p.out.display());
                                procs.push(p);
                                if let Some(r) = report.as_mut() {
                                    r.restart_mono_ns = Some(mono_now_ns());
                                }
                            }
                            Err(e) => {
                                eprintln!("rehearse: restarting the {victim}: {e}");
                                if let Some(r) = report.as_mut() {
                                    r.note = Some(format!("restart failed: {e}"));
                                }
                                stop_sent_at = Some(Instant::now());
                                for q in procs.iter() {
                                    signal(q, libc::SIGTERM);
                                }
                            }
                        }
                    }
                }
                Disrupt::Toggle { what, set } => {
                    // always restored (at once when the run is ending anyway)
                    let others_running = procs.iter().any(|p| !p.service && p.status.is_none());
                    if Instant::now() >= t || !others_running || runtime::signals::stop_requested() {
                        restart_at = None;
                        match set(true) {
                            Ok(()) => {
                                eprintln!("rehearse: fault: {what} restored");
                                if let Some(r) = report.as_mut() {
                                    r.restart_mono_ns = Some(mono_now_ns());
                                }
                            }
                            Err(e) => {
                                eprintln!("rehearse: restoring the {what}: {e}");
                                if let Some(r) = report.as_mut() {
                                    r.note = Some(format!("restore failed: {e}"));
                                }
                            }
                        }
                    }
                }
            }
        }
        if procs.iter().filter(|p| !p.service).all(|p| p.status.is_some()) && restart_at.is_none() {
            if procs.iter().all(|p| p.status.is_some()) {
                break;
            }
            if !services_stopped {
                // plant and controller are done: the bridges have nothing left to carry
                for p in procs.iter().filter(|p| p.service) {
                    signal(p, libc::SIGTERM);
                }
                services_stopped = true;
                stop_sent_at.get_or_insert_with(Instant::now);
            }
        }
        if runtime::signals::stop_requested() && forwarded.is_none() {
            let sig = match runtime::signals::stop_signal() {
                0 => libc::SIGINT,
                s => s,
            };
            eprintln!("rehearse: stopping all processes (signal {sig})");
            for p in procs.iter() {
                signal(p, sig);
            }
            forwarded = Some(sig);
            stop_sent_at.get_or_insert_with(Instant::now);
        }
        if let (Some(t), None) = (first_done_at, stop_sent_at) {
            if t.elapsed() > grace {
                eprintln!("rehearse: one process finished {} s ago, the other is still running; stopping it", grace.as_secs());
                for p in procs.iter() {
                    signal(p, libc::SIGTERM);
                }
                stop_sent_at = Some(Instant::now());
            }
        }
        if let Some(t) = stop_sent_at {
            if !killed && t.elapsed() > Duration::from_secs(10) {
                eprintln!("rehearse: a process did not stop within 10 s; killing it");
                for p in procs.iter() {
                    signal(p, libc::SIGKILL);
                }
                killed = true;
            }
        }
        live.tick();
        // while waiting for the victim's step, look often (a period is 10 ms at time scale 10)
        let tick = if armed { Duration::from_millis(2) } else { Duration::from_millis(20) };
        let _ = rx.recv_timeout(tick);
    }
    live.finish();
    for p in procs.iter_mut() {
        for c in p.copiers.drain(..) {
            let _ = c.join();
        }
    }
    (forwarded, report)
}
