//! `rehearse --record FILE.mcap`: the recorder alongside the loop (docs/recording.md).
//!
//! It starts before the loop and the loop starts only once it has subscribed (its ready file),
//! so the recording holds every sample. It is not one of the supervised processes: its
//! failure (a full disk) does not stop the loop, and it is reported on its own. It ends by
//! itself after the plant's last sample and its answer (`--exit-after-final`); one still
//! running when the loop is over (a run that did not complete) gets SIGTERM and finishes the
//! file.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use serde_json::{json, Value};

use crate::supervise::{launch, signal, Launch, Proc};
use crate::Fail;

/// How long the recorder may take to subscribe, and to end after the loop.
const READY_TIMEOUT: Duration = Duration::from_secs(20);
const END_TIMEOUT: Duration = Duration::from_secs(5);
/// How long a recorder may take to end its file after SIGTERM once the rehearsal is stopped
/// (it takes well under a second).
const STOP_GRACE: Duration = Duration::from_secs(1);

pub struct Recorder {
    proc: Proc,
    file: PathBuf,
}

/// What the recorder needs to know about the loop.
pub struct RecordSpec<'a> {
    pub program: &'a Path,
    pub file: &'a Path,
    pub out: &'a Path,
    pub prefix: &'a str,
    pub config: &'a Path,
    /// `KEY=VALUE` metadata entries (the loop's command lines).
    pub meta: Vec<String>,
}

/// Whether the recorder has ended (its status is then recorded, so it is never signalled
/// after it was reaped).
fn exited(proc: &mut Proc) -> bool {
    if proc.status.is_none() {
        if let Ok(Some(s)) = proc.child.try_wait() {
            proc.status = Some(s);
        }
    }
    proc.status.is_some()
}

/// Ends the recorder: SIGTERM (it finishes its file), up to `grace` to exit (at most
/// [`STOP_GRACE`] from a stop of the rehearsal), then SIGKILL.
fn end(proc: &mut Proc, grace: Duration) {
    signal(proc, libc::SIGTERM);
    let mut give_up = Instant::now() + grace;
    let mut stop_seen = false;
    while !exited(proc) && Instant::now() < give_up {
        if !stop_seen && runtime::signals::stop_requested() {
            stop_seen = true;
            give_up = give_up.min(Instant::now() + STOP_GRACE);
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    if !exited(proc) {
        signal(proc, libc::SIGKILL);
        proc.status = proc.child.wait().ok();
    }
}


impl Recorder {
    /// Starts the recorder and waits until it has subscribed. A recorder that cannot start
    /// (an unwritable or existing file) fails the rehearsal before the loop starts, with its
    /// exit code and its message (which names the file).
    pub fn start(spec: &RecordSpec) -> Result<Recorder, Fail> {
        let ready = spec.out.join("ready");
        let _ = std::fs::remove_file(&ready);
        let mut args: Vec<String> = vec!["--prefix".into(), spec.prefix.into(), "--out".into(), spec.file.display().to_string()];
        args.extend(["--config".into(), spec.config.display().to_string(), "--exit-after-final".into(), "--ready-file".into(), ready.display().to_string()]);
        for m in &spec.meta {
            args.extend(["--meta".into(), m.clone()]);
        }
        let mut proc = launch(&Launch { role: "recorder", instance: 1, wrapper: &[], program: spec.program, args: &args, out: spec.out, service: true })?;
        let started = Instant::now();
        while !ready.exists() {
            if let (true, Some(s)) = (exited(&mut proc), proc.status) {
                let code = s.code().map_or(1, |c| c.clamp(1, 255) as u8);
                return Err(Fail::Passed { code, message: format!("--record {}: the recorder exited with {s} before recording (see {})", spec.file.display(), spec.out.join("stderr.log").display()) });
            }
            if runtime::signals::stop_requested() {
                // stopped, not failed: the recorder ends its (empty) file, the exit is the signal's
                end(&mut proc, STOP_GRACE);
                let message = format!("--record {}: stopped by a signal before the recorder had subscribed", spec.file.display());
                return Err(Fail::Passed { code: runtime::signals::exit_code(), message });
            }
            if started.elapsed() > READY_TIMEOUT {
                end(&mut proc, Duration::ZERO);
                return Err(Fail::Failed(format!("--record {}: the recorder did not subscribe within {READY_TIMEOUT:?}", spec.file.display())));
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        Ok(Recorder { proc, file: spec.file.to_path_buf() })
    }

    /// After the loop: waits for the recorder to end (SIGTERM after [`END_TIMEOUT`], SIGKILL
    /// [`END_TIMEOUT`] x 2 later; or at once, and SIGKILL after [`STOP_GRACE`], when the
    /// rehearsal is stopped); returns the summary's `recording` object.
    pub fn finish(mut self) -> Value {
        // A stopped rehearsal's run ended ABORTED, so the recorder's --exit-after-final never
        // comes: end it now. Every sample is published by now (the loop's processes are gone)
        // and a SIGTERM'd recorder keeps every sample published before the signal.
        // A stop while waiting cuts the wait short too.
        let started = Instant::now();
        while !runtime::signals::stop_requested() && !exited(&mut self.proc) && started.elapsed() < END_TIMEOUT {
            std::thread::sleep(Duration::from_millis(10));
        }
        let termed = !exited(&mut self.proc);
        if termed {
            // once stopped, a recorder that does not end within STOP_GRACE is killed: the
            // rehearsal does not wait on it
            end(&mut self.proc, 2 * END_TIMEOUT);
        }
        // ended by the launcher's SIGTERM (128 + 15), not by its own end racing the signal
        let exit = crate::exit_code_of(self.proc.status);
        let stopped_by_sigterm = termed && exit == json!(128 + libc::SIGTERM);
        json!({"file": self.file.display().to_string(), "exit": exit, "stopped_by_sigterm": stopped_by_sigterm})
    }
}
