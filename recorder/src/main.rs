//! `recorder`: a passive participant of a loop (see `runtime::ipc::ObserverEndpoint`) that
//! records the state and torque streams to MCAP (`--out`), prints them as JSON lines
//! (`--echo`) or prints their rates (`--hz`). docs/recording.md.
//!
//! Exit codes: 0 ended by `--exit-after-final` or `--duration-s`; 1 a failure (the file
//! could not be written: the message names it, what was written stays readable); 2 bad input;
//! 128 + signal when stopped by SIGINT/SIGTERM/SIGHUP (the file is finished first).

// eprintln!/eprint! that never panic on a closed or hung-up standard error (runtime docs)
#[macro_use]
extern crate runtime;

mod host;
mod tap;

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::mpsc;
use std::time::Duration;

use clap::Parser;
use recorder::format::{state_json, torque_json};
use recorder::rhythm::Rhythm;
use recorder::{RecordingFile, RecordingSpec, WriteError};
use runtime::ipc::{IpcConfig, IpcError, Observed, ObserverEndpoint};
use runtime::signals;
use shared::contract::{mono_now_ns, state_flags, torque_flags, ServiceNames};

#[derive(Parser, Debug)]
#[command(name = "recorder", version, about = "Records, echoes or rates the loop's state and torque streams (passive; MCAP)", after_help = runtime::cli::EXIT_CODES)]
struct Cli {
    /// Service-name prefix of the loop to observe.
    #[arg(long, default_value = shared::contract::DEFAULT_PREFIX)]
    prefix: String,
    /// iceoryx2's root directory, the same as the loop's. Default: the configuration's
    /// ipc.root_dir, else /tmp/iceoryx2-u<uid>.
    #[arg(long, value_name = "DIR")]
    iceoryx2_root: Option<PathBuf>,
    /// Write the streams to this MCAP file (never overwritten).
    #[arg(long, value_name = "FILE.mcap")]
    out: Option<PathBuf>,
    /// Print every sample as one JSON line on stdout.
    #[arg(long)]
    echo: bool,
    /// Print each stream's rate, gaps and latency once a second on stdout.
    #[arg(long)]
    hz: bool,
    /// The loop's configuration file: recorded (resolved) in the metadata, so `controller
    /// replay` can check it; also gives ipc.root_dir.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Leave out the raw payload channels (`<service>/raw`).
    #[arg(long)]
    no_raw: bool,
    /// Extra metadata entry (repeatable), e.g. the loop's command lines.
    #[arg(long, value_name = "KEY=VALUE")]
    meta: Vec<String>,
    /// End (exit 0) once the plant's last sample of a completed run and its answer were seen.
    #[arg(long)]
    exit_after_final: bool,
    /// End (exit 0) after this many seconds.
    #[arg(long)]
    duration_s: Option<f64>,
    /// Close a chunk and flush the file at least this often, ms: what a SIGKILL can lose, plus
    /// (polling a paced loop) the samples not yet taken, up to half a period old.
    #[arg(long, default_value_t = 100)]
    flush_ms: u64,
    /// A paced (realtime) loop is not woken on: the recorder looks for samples every N ms
    /// while the loop's rhythm is unknown, then in the middle of a period, where the loop is
    /// idle (every period, or every 2nd or 3rd of a loop faster than 3 ms); every 10 ms for a
    /// stream faster than 2 kHz, which a 4-sample buffer cannot keep whole anyway. The loop's
    /// publishes then wake nothing of the recorder (docs/recording.md, measured); log_time is
    /// up to a few periods after the arrival. A lockstep loop (and any loop before its first
    /// state) is followed on its doorbells, sample by sample.
    #[arg(long, value_name = "N", default_value_t = 1, conflicts_with = "listen")]
    poll_ms: u64,
    /// Wake on the loop's doorbells for a paced loop too: log_time is the arrival time and
    /// bursts are followed, but every publish of the loop rings one more socket and wakes the
    /// recorder at the moment the loop's peer wakes (on 2 cores the loop's round-trip p99 about
    /// 2-3x, docs/recording.md).
    #[arg(long)]
    listen: bool,
    /// Create this file once subscribed (launchers wait for it before starting the loop).
    #[arg(long)]
    ready_file: Option<PathBuf>,
    /// low: the thread that encodes and writes runs at nice 19, so it yields to the loop (the
    /// thread that takes the samples out of shared memory stays at ordinary priority, so
    /// none is lost); normal: both at ordinary priority.
    #[arg(long, value_enum, default_value_t = Priority::Low)]
    priority: Priority,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum Priority {
    Low,
    Normal,
}

/// Why the recorder stopped early; [`Fail::code`] is the one mapping to exit codes.
#[derive(Debug, thiserror::Error)]
enum Fail {
    #[error("{0}")]
    BadInput(String),
    #[error(transparent)]
    Write(#[from] WriteError),
    #[error("iceoryx2: {0}")]
    Ipc(IpcError),
}

impl Fail {
    fn code(&self) -> u8 {
        match self {
            Fail::BadInput(_) | Fail::Write(WriteError::Exists(_) | WriteError::NotAFile(..)) => 2,
            Fail::Ipc(IpcError::InvalidPrefix(_) | IpcError::Domain(_) | IpcError::Incompatible { .. } | IpcError::Settings { .. }) => 2,
            // a signal while the observer was being set up
            Fail::Ipc(IpcError::Interrupted) => signals::exit_code(),
            _ => 1,
        }
    }
}

/// How the run ended (without a failure).
enum End {
    Done,
    Signalled,
}

/// The recording's metadata: machine and build, the command line, the loop's configuration,
/// the user's `--meta` entries.
fn metadata(cli: &Cli, config: Option<&shared::config::Config>) -> Result<BTreeMap<String, String>, Fail> {
    let argv = provenance::argv();
    let mut m = host::entries(&argv);
    m.insert("prefix".into(), cli.prefix.clone());
    m.insert("started_unix_ns".into(), std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos()).to_string());
    m.insert("started_mono_ns".into(), mono_now_ns().to_string());
    if let Some(c) = config {
        m.insert("config_toml".into(), c.to_toml());
    }
    for entry in &cli.meta {
        let (k, v) = entry.split_once('=').ok_or_else(|| Fail::BadInput(format!("--meta {entry:?}: expected KEY=VALUE")))?;
        if k.is_empty() || m.contains_key(k) || k == "format_version" || k == "contract_version" {
            return Err(Fail::BadInput(format!("--meta {k:?}: empty or a key the recorder writes itself")));
        }
        m.insert(k.into(), v.into());
    }
    Ok(m)
}

/// When `--exit-after-final` is satisfied: the FINAL (not ABORTED) state of a plant run and the
/// FINAL torque answering it were both seen.
#[derive(Default)]
struct FinalWatch {
    final_state: Option<(u64, u64)>,
    answered: bool,
}

impl FinalWatch {
    fn observe(&mut self, o: &Observed) {
        match o {
            Observed::State(s) if s.has(state_flags::FINAL) && !s.has(state_flags::ABORTED) => self.final_state = Some((s.plant_run_id, s.seq)),
            Observed::Torque(t) if t.has(torque_flags::FINAL) && self.final_state == Some((t.plant_run_id, t.answers_seq)) => self.answered = true,
            _ => {}
        }
    }
}

fn run(cli: &Cli) -> Result<End, Fail> {
    if cli.out.is_none() && !cli.echo && !cli.hz {
        return Err(Fail::BadInput("nothing to do: give --out FILE.mcap, --echo or --hz".into()));
    }
    if let Some(d) = cli.duration_s.filter(|d| !(d.is_finite() && *d > 0.0 && *d <= 1e7)) {
        return Err(Fail::BadInput(format!("--duration-s: {d} must be in (0, 1e7]")));
    }
    if !(1..=60_000).contains(&cli.flush_ms) {
        return Err(Fail::BadInput(format!("--flush-ms: {} must be in [1, 60000]", cli.flush_ms)));
    }
    let config = cli.config.as_deref().map(runtime::files::load_config).transpose().map_err(|e| Fail::BadInput(e.to_string()))?;
    let ipc = IpcConfig::new(&cli.prefix)
        .and_then(|c| c.with_root_from(cli.iceoryx2_root.as_deref(), &config.clone().unwrap_or_default()))
        .map_err(|e| Fail::BadInput(format!("--prefix/--iceoryx2-root: {e}")))?;
    let meta = metadata(cli, config.as_ref())?;
    if let Some(ready) = cli.ready_file.as_deref().filter(|r| std::fs::symlink_metadata(r).is_ok()) {
        // its appearing is the signal: one there already would say "ready" too early, and
        // it would be truncated (whatever it is)
        return Err(Fail::BadInput(format!("--ready-file {}: exists already; its creation is the signal that the recorder is ready (remove it, or choose another path)", ready.display())));
    }
    signals::install();
    if !(1..=1000).contains(&cli.poll_ms) {
        return Err(Fail::BadInput(format!("--poll-ms: {} must be in [1, 1000]", cli.poll_ms)));
    }
    // dropped after the endpoint: every way out removes the prefix's iceoryx2 leftovers when
    // the loop is gone too (else nothing is removed)
    let _leftovers = runtime::ipc::LeftoversAtExit(&ipc);
    // listening until the first state says the loop is paced (realtime): a lockstep loop runs
    // as fast as its law, has no timing to disturb, and is followed sample by sample
    let mut endpoint = ObserverEndpoint::new(&ipc).map_err(Fail::Ipc)?;
    let names = endpoint.names().clone();
    let file = match &cli.out {
        Some(path) => {
            let spec = RecordingSpec { state_topic: &names.state, torque_topic: &names.torque, raw: !cli.no_raw, metadata: meta, flush_every_ns: cli.flush_ms * 1_000_000 };
            Some(RecordingFile::create(path, &spec, mono_now_ns())?)
        }
        None => None,
    };
    eprintln!("recorder: observing prefix {:?}{}", cli.prefix, cli.out.as_ref().map_or(String::new(), |p| format!(", recording to {}", p.display())));
    let outputs = Outputs::new(file, cli.echo, cli.hz, names);
    let (tx, rx) = mpsc::channel::<(Observed, u64)>();
    let low = cli.priority == Priority::Low;
    let writer = std::thread::Builder::new().name("recorder-writer".into()).spawn(move || outputs.run(rx, low)).map_err(|e| Fail::BadInput(format!("starting the writer thread: {e}")))?;
    // once subscribed and the writer runs: a launcher that waits for it starts the loop on a
    // recorder that has finished starting
    if let Some(ready) = &cli.ready_file {
        // a new file only (O_EXCL: never through a link, never one that appeared since the
        // start, never waiting on a FIFO)
        use std::io::Write as _;
        use std::os::unix::fs::OpenOptionsExt as _;
        std::fs::File::options()
            .write(true)
            .create_new(true)
            .custom_flags(libc::O_NOFOLLOW | libc::O_NONBLOCK | libc::O_NOCTTY)
            .open(ready)
            .and_then(|mut f| f.write_all(b"ready\n"))
            .map_err(|e| Fail::BadInput(format!("--ready-file {}: {e}", ready.display())))?;
    }
    let until = cli.duration_s.map(|d| mono_now_ns().saturating_add((d * 1e9) as u64));
    let mut finals = FinalWatch::default();
    let mut rhythm = Rhythm::default();
    // plant runs whose rhythm was caught or found too fast (logged once each)
    let mut told_runs: Vec<u64> = Vec::new();
    // (plant run, paced): the newest plant run and whether it is realtime (not LOCKSTEP)
    let mut mode: Option<(u64, bool)> = None;
    let mut writer_kicked_ns = 0u64;
    // this thread only copies samples out of shared memory and stamps them (a few us per
    // wake-up); encoding and writing happen on the writer thread, at low priority
    let end = loop {
        // on a stop request, one more look without waiting keeps what the loop published
        // since the last one
        let stopping = signals::stop_requested();
        if writer.is_finished() {
            break End::Done; // it failed: its error is reported below
        }
        // listening: the timeout only bounds how late a signal or the end is seen; polling:
        // the loop's idle half-period once its rhythm is known (recorder::rhythm)
        let wait = match (stopping, endpoint.is_listening()) {
            (true, _) => Duration::ZERO,
            (false, true) => Duration::from_millis(50),
            (false, false) => Duration::from_nanos(rhythm.sleep_ns(mono_now_ns(), cli.poll_ms * 1_000_000)),
        };
        let mut sink = |o: Observed, recv_ns: u64| {
            finals.observe(&o);
            if let Observed::State(s) = &o {
                // a plant's mode is fixed for its run: decided at its first state, so a sender
                // that flips LOCKSTEP sample by sample cannot make us recreate listeners each time
                if mode.is_none_or(|(run, _)| run != s.plant_run_id) {
                    mode = Some((s.plant_run_id, !s.has(state_flags::LOCKSTEP)));
                }
                rhythm.observe_state(s.plant_run_id, s.seq, s.send_mono_ns);
                if mode.is_some_and(|(_, paced)| paced) && !cli.listen && !told_runs.contains(&s.plant_run_id) {
                    let run = shared::records::RunIdHex(s.plant_run_id);
                    if let Some(p) = rhythm.period_ns() {
                        told_runs.push(s.plant_run_id);
                        match rhythm.phase_usable(mono_now_ns()) {
                            true => eprintln!("recorder: plant run {run}: period {:.3} ms, looking in the middle of every {}. period", p as f64 / 1e6, recorder::rhythm::stride_of(p)),
                            false => eprintln!("recorder: plant run {run}: period {:.3} ms, but its stamps are not on this host's clock: looking every {} ms", p as f64 / 1e6, cli.poll_ms),
                        }
                    } else if rhythm.too_fast() {
                        told_runs.push(s.plant_run_id);
                        eprintln!("recorder: plant run {run}: faster than 2 kHz, more than a 4-sample buffer keeps; looking every 10 ms, the recording has gaps (--listen follows such a stream more closely, at a cost to the loop)");
                    }
                }
            }
            let _ = tx.send((o, recv_ns));
        };
        match endpoint.wait(wait, &mut sink) {
            Ok(taken) if taken > 0 && mono_now_ns().saturating_sub(writer_kicked_ns) >= WRITER_TICK.as_nanos() as u64 => {
                // the writer runs now, right after this look: in the loop's idle half-period
                // when the rhythm is known, instead of at a phase of its own
                writer_kicked_ns = mono_now_ns();
                writer.thread().unpark();
            }
            Ok(_) | Err(IpcError::Interrupted) => {}
            Err(e) => return Err(Fail::Ipc(e)),
        }
        if stopping {
            break End::Signalled;
        }
        if let Some((_, paced)) = mode {
            endpoint.set_listening(cli.listen || !paced).map_err(Fail::Ipc)?;
        }
        if (cli.exit_after_final && finals.answered) || until.is_some_and(|u| mono_now_ns() >= u) {
            break End::Done;
        }
    };
    drop(tx);
    writer.thread().unpark();
    drop(endpoint);
    match writer.join() {
        Ok(Ok(())) => Ok(end),
        Ok(Err(e)) => Err(Fail::Write(e)),
        Err(_) => Err(Fail::BadInput("the writer thread panicked".into())),
    }
}

/// How often the receiving thread wakes the writer, at most (right after a look that took
/// samples).
const WRITER_TICK: Duration = Duration::from_millis(10);
/// How long the writer waits for that before it looks on its own (no samples: the rates, the
/// flush, the end).
const WRITER_IDLE_TICK: Duration = Duration::from_millis(20);

/// The writer thread's side: the file, the echo and the rates.
struct Outputs {
    file: Option<RecordingFile>,
    echo: bool,
    hz: bool,
    names: ServiceNames,
    state_rate: tap::StreamRate,
    torque_rate: tap::StreamRate,
    last_hz: u64,
    runs_seen: Vec<u64>,
}

impl Outputs {
    fn new(file: Option<RecordingFile>, echo: bool, hz: bool, names: ServiceNames) -> Outputs {
        Outputs { file, echo, hz, names, state_rate: tap::StreamRate::new("state"), torque_rate: tap::StreamRate::new("torque"), last_hz: mono_now_ns(), runs_seen: Vec::new() }
    }

    /// Until the receiving side hangs up (then everything sent is written and the file
    /// finished) or a write fails (the file keeps every chunk closed before the failure).
    fn run(mut self, rx: mpsc::Receiver<(Observed, u64)>, low: bool) -> Result<(), WriteError> {
        if low {
            if let Err(e) = runtime::rt::lower_current_thread_priority() {
                eprintln!("recorder: warning: {e}; the writer runs at normal priority");
            }
        }
        // woken by the receiving thread right after one of its looks (at most every
        // WRITER_TICK), not per sample: then it runs where the receiving thread does, in the
        // loop's idle half-period once the rhythm is known; on its own every WRITER_IDLE_TICK
        let mut open = true;
        while open {
            std::thread::park_timeout(WRITER_IDLE_TICK);
            loop {
                match rx.try_recv() {
                    Ok((o, recv_ns)) => self.sample(&o, recv_ns)?,
                    Err(mpsc::TryRecvError::Empty) => break,
                    Err(mpsc::TryRecvError::Disconnected) => {
                        open = false;
                        break;
                    }
                }
            }
            self.tick(mono_now_ns())?;
        }
        if let Some(f) = self.file {
            let (states, torques) = f.written;
            let path = f.path().to_path_buf();
            f.finish()?;
            eprintln!("recorder: {states} states, {torques} torques ({} plant runs) -> {}", self.runs_seen.len(), path.display());
        }
        Ok(())
    }

    fn sample(&mut self, o: &Observed, recv_ns: u64) -> Result<(), WriteError> {
        let (topic, json) = match o {
            Observed::State(s) => {
                if !self.runs_seen.contains(&s.plant_run_id) {
                    self.runs_seen.push(s.plant_run_id);
                    eprintln!("recorder: plant run {} (seq {})", shared::records::RunIdHex(s.plant_run_id), s.seq);
                }
                self.state_rate.observe(s.plant_run_id, s.seq, s.send_mono_ns, recv_ns);
                (&self.names.state, self.echo.then(|| state_json(s)))
            }
            Observed::Torque(t) => {
                self.torque_rate.observe(t.plant_run_id, t.answers_seq, t.send_mono_ns, recv_ns);
                (&self.names.torque, self.echo.then(|| torque_json(t)))
            }
        };
        if let Some(json) = json {
            // a failed write is kept for the exit code; the recording goes on
            runtime::println!("{{\"topic\":\"{topic}\",\"log_time\":{recv_ns},\"message\":{}}}", String::from_utf8_lossy(&json));
        }
        match (self.file.as_mut(), o) {
            (Some(f), Observed::State(s)) => f.write_state(s, recv_ns),
            (Some(f), Observed::Torque(t)) => f.write_torque(t, recv_ns),
            (None, _) => Ok(()),
        }
    }

    fn tick(&mut self, now: u64) -> Result<(), WriteError> {
        if let Some(f) = self.file.as_mut() {
            f.flush_if_due(now)?;
        }
        if self.hz && now.saturating_sub(self.last_hz) >= 1_000_000_000 {
            let window_s = now.saturating_sub(self.last_hz) as f64 / 1e9;
            runtime::println!("{} | {}", self.state_rate.line(window_s), self.torque_rate.line(window_s));
            self.last_hz = now;
        }
        Ok(())
    }
}

fn main() -> ExitCode {
    let cli: Cli = runtime::cli::parse_command_line();
    let code = match run(&cli) {
        Ok(End::Done) => 0,
        Ok(End::Signalled) => signals::exit_code(),
        Err(e) => {
            eprintln!("recorder: {e}");
            e.code()
        }
    };
    // --echo / --hz lines that could not be written (a full disk; a reader that left is no
    // failure): exit 1 once the recording is complete
    ExitCode::from(runtime::stdout::exit_code_with_output_written("recorder", code))
}
