//! The transport part of `controller bench`: the round trip to a zero-work peer process over
//! iceoryx2 (with and without a recorder attached) and over a Unix stream socket, and the
//! peers themselves (`controller bench-echo`, `bench-uds-echo`).

use std::io::{Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use runtime::ipc::{ControllerEndpoint, IpcConfig, PlantEndpoint, WaitMode, WaitResult};
use shared::contract::{mono_now_ns, new_run_id, StateSample, TorqueSample};
use shared::timing::LatencyRecorder;

use super::{BenchError, RoundTrip};

struct ChildGuard(Child);

/// How long a peer has to end on SIGTERM (dropping its iceoryx2 ports and services) before it
/// is killed: a SIGKILLed peer leaves its services' segments in /dev/shm.
const PEER_STOP_GRACE: Duration = Duration::from_secs(2);

impl Drop for ChildGuard {
    fn drop(&mut self) {
        // SAFETY: kill on our own, not yet reaped child.
        unsafe {
            libc::kill(self.0.id() as libc::pid_t, libc::SIGTERM);
        }
        let give_up = Instant::now() + PEER_STOP_GRACE;
        while matches!(self.0.try_wait(), Ok(None)) && Instant::now() < give_up {
            std::thread::sleep(Duration::from_millis(1));
        }
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// A scratch file of the bench (a recording, a ready file, a socket), removed when dropped: on
/// every way out, a stop or an error in the middle of a measurement too.
struct ScratchFile(PathBuf);

impl Drop for ScratchFile {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}

fn stats_row(transport: &'static str, wait: &'static str, bytes: (usize, usize), rec: &LatencyRecorder) -> RoundTrip {
    let s = rec.stats();
    RoundTrip { transport, wait, payload_bytes: bytes, n: s.n, p50: s.p50, p99: s.p99, p999: s.p999, max: s.max, min: s.min, mean: s.mean }
}

const STATE_BYTES: usize = std::mem::size_of::<StateSample>();
const TORQUE_BYTES: usize = std::mem::size_of::<TorqueSample>();

/// Starts `recorder` (next to this executable) on `prefix`, recording to a scratch file, and
/// waits until it has subscribed. None when the binary is not there. The recorder drops first
/// (it ends and finishes its file), then its file is removed.
fn start_recorder(exe: &Path, prefix: &str, extra: &[&str]) -> Result<Option<(ChildGuard, ScratchFile)>, BenchError> {
    let bin = exe.with_file_name("recorder");
    if !bin.is_file() {
        return Ok(None);
    }
    let file = ScratchFile(std::env::temp_dir().join(format!("{prefix}.mcap")));
    let ready = ScratchFile(std::env::temp_dir().join(format!("{prefix}.ready")));
    let _ = std::fs::remove_file(&file.0);
    let _ = std::fs::remove_file(&ready.0);
    let mut child = ChildGuard(
        Command::new(&bin)
            .args(["--prefix", prefix, "--out"])
            .arg(&file.0)
            .arg("--ready-file")
            .arg(&ready.0)
            .args(extra)
            .stdin(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .map_err(BenchError::io("start recorder"))?,
    );
    let start = Instant::now();
    while !ready.0.exists() {
        if child.0.try_wait().ok().flatten().is_some() || start.elapsed() > Duration::from_secs(10) {
            return Err(BenchError::Peer("the recorder did not subscribe within 10 s".into()));
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    Ok(Some((child, file)))
}

/// How many times the configurations (no recorder, the default recorder, `--listen`, no
/// recorder again) alternate in one measurement: each gets 1/ROUNDS of the samples in every
/// round, so a machine whose load drifts during the bench weighs on all of them alike.
const ROUNDS: usize = 12;

/// The order of the configurations in each round: a Williams square, in which each one
/// follows each other one equally often (a run measured after a busy one fared differently
/// from one measured after an idle one on the development VM: 25 % apart at p99).
const ORDERS: [[usize; 4]; 4] = [[0, 1, 3, 2], [1, 2, 0, 3], [2, 3, 1, 0], [3, 0, 2, 1]];

/// The iceoryx2 round trip without a recorder, with the default (polling) recorder, with
/// `recorder --listen` and without a recorder again, alternated [`ROUNDS`] times in the same
/// run in balanced orders ([`ORDERS`]). Each row pools its rounds; each ratio is a pooled p99
/// over the bare loop's pooled p99. The second bare loop is the noise floor: how far two
/// identical configurations land apart (ratio key `..., none`).
/// `paced`: one round trip per millisecond (a 1 kHz loop) instead of back to back. Without a
/// recorder binary only the bare row and the floor.
pub(super) fn recorder_pair(exe: &Path, prefix: &str, wait: &'static str, n: usize, paced: bool, rows: &mut Vec<RoundTrip>, ratios: &mut Vec<(&'static str, f64)>) -> Result<(), BenchError> {
    let kinds = [Attached::None, Attached::Polling, Attached::Listening, Attached::None];
    let mut pooled: Vec<LatencyRecorder> = kinds.iter().map(|_| LatencyRecorder::new(0)).collect();
    let per_round = n.div_ceil(ROUNDS);
    let mut have_recorder = true;
    for round in 0..ROUNDS {
        for k in ORDERS[round % ORDERS.len()] {
            let attached = &kinds[k];
            if *attached != Attached::None && !have_recorder {
                continue;
            }
            let p = format!("{prefix}{round}x{k}");
            let ran = iceoryx_round_trip(exe, &p, wait, per_round, *attached, paced, &mut pooled[k]);
            let _ = IpcConfig::new(&p).map(|c| c.remove_leftovers());
            if !ran? {
                have_recorder = false;
            }
        }
    }
    let bare = stats_row(transport_name(Attached::None, paced), wait, (STATE_BYTES, TORQUE_BYTES), &pooled[0]);
    rows.push(bare.clone());
    // pooled p99s, not a median over rounds: a recorder that stalls the loop in some rounds
    // only is a real tail, which a median would hide
    let ratio_to_bare = |k: usize| pooled[k].stats().p99 / bare.p99;
    if have_recorder {
        for k in [1, 2] {
            rows.push(stats_row(transport_name(kinds[k], paced), wait, (STATE_BYTES, TORQUE_BYTES), &pooled[k]));
            ratios.push((ratio_key(wait, paced, kinds[k]), ratio_to_bare(k)));
        }
    } else {
        eprintln!("bench: no recorder binary next to {}; the recorder rows are left out", exe.display());
    }
    ratios.push((ratio_key(wait, paced, Attached::None), ratio_to_bare(3)));
    Ok(())
}

/// The `recorder_p99_ratio` key: the wait mode, the pace, the recorder (none: the noise floor).
fn ratio_key(wait: &str, paced: bool, attached: Attached) -> &'static str {
    match (wait == "spin", paced, attached) {
        (true, false, Attached::Polling) => "spin",
        (true, false, Attached::Listening) => "spin, --listen",
        (true, false, Attached::None) => "spin, none",
        (true, true, Attached::Polling) => "spin, 1 kHz",
        (true, true, Attached::Listening) => "spin, 1 kHz, --listen",
        (true, true, Attached::None) => "spin, 1 kHz, none",
        (false, false, Attached::Polling) => "block",
        (false, false, Attached::Listening) => "block, --listen",
        (false, false, Attached::None) => "block, none",
        (false, true, Attached::Polling) => "block, 1 kHz",
        (false, true, Attached::Listening) => "block, 1 kHz, --listen",
        (false, true, Attached::None) => "block, 1 kHz, none",
    }
}

fn transport_name(attached: Attached, paced: bool) -> &'static str {
    match (attached, paced) {
        (Attached::None, false) => "iceoryx2",
        (Attached::Polling, false) => "iceoryx2+rec",
        (Attached::Listening, false) => "iox2+rec lstn",
        (Attached::None, true) => "iox2 1kHz",
        (Attached::Polling, true) => "iox2+rec 1kHz",
        (Attached::Listening, true) => "iox2+lstn 1kHz",
    }
}

/// Which recorder a round trip runs with.
#[derive(Clone, Copy, PartialEq)]
pub(super) enum Attached {
    None,
    /// The default recorder: no doorbell of ours, samples taken every millisecond.
    Polling,
    /// `--listen`: woken by the loop's doorbells.
    Listening,
}

/// One run of `n` round trips (after a warm-up) into `rec`; false (nothing run) when a
/// recorder is asked for and its binary is not next to `exe`.
fn iceoryx_round_trip(exe: &Path, prefix: &str, wait: &'static str, n: usize, attached: Attached, paced: bool, rec: &mut LatencyRecorder) -> Result<bool, BenchError> {
    runtime::signals::unless_stopped()?;
    let extra: &[&str] = if attached == Attached::Listening { &["--listen"] } else { &[] };
    let recorder = match attached != Attached::None {
        true => match start_recorder(exe, prefix, extra)? {
            Some(r) => Some(r),
            None => return Ok(false),
        },
        false => None,
    };
    let mode = if wait == "spin" { WaitMode::SpinThenBlock { spin_us: 1000 } } else { WaitMode::Block };
    let ipc = IpcConfig::new(prefix)?.with_wait(mode);
    let mut plant = PlantEndpoint::new(&ipc)?;
    let _child = ChildGuard(
        Command::new(exe)
            .args(["bench-echo", "--prefix", prefix, "--wait", wait])
            .stdin(Stdio::null())
            .spawn()
            .map_err(BenchError::io("start echo peer"))?,
    );
    if !plant.wait_for_controller(Duration::from_secs(10))? {
        return Err(BenchError::Peer("echo peer did not appear within 10 s".into()));
    }
    let run = new_run_id();
    let warmup = 50;
    let start = Instant::now();
    for seq in 0..(n + warmup) as u64 {
        runtime::signals::unless_stopped()?;
        if paced {
            sleep_until_slot(start, seq);
        }
        let state = StateSample::new(run, seq, 0.0, [0.0; 5], 0);
        let sent = plant.publish_state(&state)?;
        loop {
            match plant.wait_torque(Duration::from_secs(2))? {
                WaitResult::Received(t) if t.answers_seq == seq => break,
                WaitResult::Received(_) => continue,
                WaitResult::Interrupted => runtime::signals::unless_stopped()?,
                _ => return Err(BenchError::Peer(format!("echo peer stopped answering at sample {seq}"))),
            }
        }
        if seq >= warmup as u64 {
            rec.record_ns(mono_now_ns().saturating_sub(sent));
        }
    }
    drop(plant);
    drop(recorder); // SIGTERM: the recorder finishes its file, which is then removed
    Ok(true)
}

/// A paced round trip's pace: sample `k` is sent `k` ms after `start` (at once when late).
fn sleep_until_slot(start: Instant, k: u64) {
    if let Some(rest) = Duration::from_millis(k).checked_sub(start.elapsed()) {
        std::thread::sleep(rest);
    }
}

/// Zero-work controller for the round-trip figure: answers every state at once.
pub fn echo_peer(prefix: &str, wait: &str) -> Result<(), BenchError> {
    let mode = if wait == "spin" { WaitMode::SpinThenBlock { spin_us: 1000 } } else { WaitMode::Block };
    let ipc = IpcConfig::new(prefix)?.with_wait(mode);
    // SIGTERM from the bench ends the loop and drops the endpoint (its ports and services)
    runtime::signals::install();
    // run on its own (not by the bench), the last process of its prefix: its leftovers go
    let _leftovers = runtime::ipc::LeftoversAtExit(&ipc);
    let mut ctrl = ControllerEndpoint::new(&ipc)?;
    // the bench sends SIGTERM right after an answer, i.e. often before the next wait has
    // begun: EINTR alone would miss that one and the peer would end only at the timeout
    ctrl.end_waits_on_stop(true);
    let run = new_run_id();
    loop {
        match ctrl.wait_state(Duration::from_secs(5)) {
            Ok(WaitResult::Received(s)) => {
                let t = TorqueSample::answering(&s, run, [0.0, 0.0], 0);
                ctrl.publish_torque(&t)?;
            }
            Ok(WaitResult::Interrupted) | Err(runtime::ipc::IpcError::Interrupted) if runtime::signals::stop_requested() => return Ok(()),
            Ok(WaitResult::Interrupted) => continue,
            Err(e) => return Err(e.into()),
            Ok(_) => return Ok(()),
        }
    }
}

/// The baseline: the same round trip over a Unix stream socket; `paced` as in
/// [`recorder_pair`] (one round trip per millisecond, as the paced iceoryx2 rows).
pub(super) fn uds_round_trip(exe: &Path, path: &Path, wait: &'static str, n: usize, paced: bool) -> Result<RoundTrip, BenchError> {
    let _ = std::fs::remove_file(path);
    let listener = UnixListener::bind(path).map_err(BenchError::io(format!("bind {}", path.display())))?;
    let _socket = ScratchFile(path.to_path_buf());
    let _child = ChildGuard(
        Command::new(exe)
            .args(["bench-uds-echo", "--path", path.to_str().unwrap_or_default(), "--wait", wait])
            .stdin(Stdio::null())
            .spawn()
            .map_err(BenchError::io("start UDS echo peer"))?,
    );
    let (mut stream, _) = listener.accept().map_err(BenchError::io("accept the UDS echo peer"))?;
    let spin = wait == "spin";
    stream.set_nonblocking(spin).map_err(BenchError::io("set_nonblocking"))?;
    let out = [0u8; STATE_BYTES];
    let mut back = [0u8; TORQUE_BYTES];
    let mut rec = LatencyRecorder::new(0);
    let warmup = 50;
    let start = Instant::now();
    for i in 0..(n + warmup) {
        runtime::signals::unless_stopped()?;
        if paced {
            sleep_until_slot(start, i as u64);
        }
        let sent = mono_now_ns();
        write_all_spin(&mut stream, &out)?;
        read_exact_spin(&mut stream, &mut back)?;
        if i >= warmup {
            rec.record_ns(mono_now_ns().saturating_sub(sent));
        }
    }
    drop(stream);
    Ok(stats_row(if paced { "unix 1kHz" } else { "unix-stream" }, wait, (STATE_BYTES, TORQUE_BYTES), &rec))
}

fn write_all_spin(s: &mut UnixStream, buf: &[u8]) -> Result<(), BenchError> {
    let mut done = 0;
    while done < buf.len() {
        match s.write(&buf[done..]) {
            Ok(k) => done += k,
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => std::hint::spin_loop(),
            Err(e) => return Err(BenchError::Io { what: "the UDS round trip".into(), source: e }),
        }
    }
    Ok(())
}

fn read_exact_spin(s: &mut UnixStream, buf: &mut [u8]) -> Result<(), BenchError> {
    let mut done = 0;
    while done < buf.len() {
        match s.read(&mut buf[done..]) {
            Ok(0) => return Err(BenchError::Peer("the UDS echo peer closed".into())),
            Ok(k) => done += k,
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => std::hint::spin_loop(),
            Err(e) => return Err(BenchError::Io { what: "the UDS round trip".into(), source: e }),
        }
    }
    Ok(())
}

/// The UDS baseline's peer: reads a state-sized message, answers a torque-sized one.
pub fn uds_echo_peer(path: &Path, wait: &str) -> Result<(), BenchError> {
    let mut stream = UnixStream::connect(path).map_err(BenchError::io(format!("connect {}", path.display())))?;
    stream.set_nonblocking(wait == "spin").map_err(BenchError::io("set_nonblocking"))?;
    let mut inbuf = [0u8; STATE_BYTES];
    let outbuf = [0u8; TORQUE_BYTES];
    loop {
        if read_exact_spin(&mut stream, &mut inbuf).is_err() {
            return Ok(());
        }
        write_all_spin(&mut stream, &outbuf)?;
    }
}
