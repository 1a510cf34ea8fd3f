//! The forwarding: the local endpoint held for the remote process, presence, the Zenoh
//! session, frames both ways, checkpoints.

use std::collections::{BTreeMap, BTreeSet};
use std::sync::mpsc::{channel, Receiver, Sender};
use std::sync::Arc;
use std::time::Duration;

use zenoh::liveliness::LivelinessToken;
use zenoh::qos::{CongestionControl, Priority};
use zenoh::sample::{Sample, SampleKind};
use zenoh::Wait;

use bridge::local::{wait_readable, LocalLink, LocalRole, Readiness, Side, Waker};
use bridge::exit::Exit;
use bridge::summary::{self, BridgeSummary, FrameCounts, Latencies, LinkCounts, Security};
use bridge::wire::{self, Frame, WireSample};
use runtime::background::FileWriter;
use shared::contract::mono_now_ns;
use runtime::ipc::IpcConfig;
use shared::timing::LatencyRecorder;
use crate::settings::{zenoh_config, LinkSecurity, Settings};

/// What the Zenoh callbacks hand to the main loop.
pub(crate) enum Inbound<T> {
    Frame { frame: Frame<T>, rx_ns: u64 },
    Refused { detail: String },
    Token { rest: String, alive: bool },
    /// The presence thread's verdict on the local process changed.
    LocalPeer { alive: bool },
}

/// (plant run id, seq, time) of recent samples, to pair answers with the samples they answer.
pub(crate) struct Pairing {
    pub(crate) slots: [(u64, u64, u64); 64],
}

impl Pairing {
    pub(crate) fn new() -> Self {
        Pairing { slots: [(0, u64::MAX, 0); 64] }
    }
    pub(crate) fn put(&mut self, run: u64, seq: u64, t: u64) {
        self.slots[(seq % 64) as usize] = (run, seq, t);
    }
    pub(crate) fn take(&mut self, run: u64, seq: u64) -> Option<u64> {
        let slot = &mut self.slots[(seq % 64) as usize];
        if slot.0 == run && slot.1 == seq {
            slot.1 = u64::MAX;
            Some(slot.2)
        } else {
            None
        }
    }
}

pub(crate) struct Outcome {
    pub(crate) end: &'static str,
    pub(crate) detail: Option<String>,
    pub(crate) exit_code: i32,
}

pub(crate) fn fatal(end: &'static str, code: Exit, detail: String) -> Outcome {
    Outcome { end, detail: Some(detail), exit_code: code.code() }
}

/// Everything one bridge run owns. Generic over the side.
pub(crate) struct Bridge<R: LocalRole> {
    pub(crate) s: Settings,
    pub(crate) zid: String,
    pub(crate) contract_id: String,
    pub(crate) link: LocalLink<R>,
    pub(crate) session: zenoh::Session,
    pub(crate) publisher: zenoh::pubsub::Publisher<'static>,
    pub(crate) peer_token: Option<LivelinessToken>,
    pub(crate) rx: Receiver<Inbound<R::In>>,
    pub(crate) waker: Arc<Waker>,
    // state
    pub(crate) remote_bridges: BTreeMap<String, String>,
    pub(crate) remote_peers: BTreeSet<String>,
    pub(crate) local_present: bool,
    pub(crate) frame_seq: u64,
    pub(crate) expected_in_seq: Option<u64>,
    pub(crate) loss_clock: summary::LossClock,
    pub(crate) buf: Vec<u8>,
    pub(crate) sent_pairs: Pairing,
    pub(crate) published_pairs: Pairing,
    // results
    pub(crate) frames: FrameCounts,
    pub(crate) counts: LinkCounts,
    pub(crate) ingress: LatencyRecorder,
    pub(crate) to_zenoh: LatencyRecorder,
    pub(crate) to_local: LatencyRecorder,
    pub(crate) remote_rt: LatencyRecorder,
    pub(crate) turnaround: LatencyRecorder,
    // checkpoints
    pub(crate) checkpoints: FileWriter,
    pub(crate) next_checkpoint_ns: u64,
    pub(crate) checkpoint_failed: bool,
}

/// How often the running bridge rewrites its summary. Rendering it costs the forwarding thread
/// a few microseconds once a second (the JSON: 3 us p50, 7 us p99 measured here, plus five
/// histograms' percentiles); the file I/O (which can block for 0.1-0.6 s on this VM's ext4) is
/// on the writer thread.
pub(crate) const CHECKPOINT_EVERY: Duration = Duration::from_secs(1);

/// Number of consecutive scans without the local process before it is declared gone.
pub(crate) const ABSENT_SCANS: u32 = 3;

/// Longest block of the main loop (stop and `--max-runtime-s` are checked at least this often;
/// signals and all data wake it at once).
pub(crate) const MAX_BLOCK: Duration = Duration::from_millis(100);

/// Watches the local process's presence off the forwarding thread (a registry scan costs
/// ~0.1 ms) and reports changes: present at once, gone after [`ABSENT_SCANS`] scans.
pub(crate) fn spawn_presence_thread<T: Send + 'static>(cfg: IpcConfig, node: &'static str, interval: Duration, tx: Sender<Inbound<T>>, waker: Arc<Waker>) {
    std::thread::Builder::new()
        .name("presence".into())
        .spawn(move || {
            let (mut reported, mut absent) = (false, 0u32);
            let mut warned = false;
            while !runtime::signals::stop_requested() {
                match bridge::local::local_peer_alive(&cfg, node) {
                    Ok(alive) => {
                        absent = if alive { 0 } else { absent.saturating_add(1) };
                        let report = if alive { Some(true) } else if absent >= ABSENT_SCANS { Some(false) } else { None };
                        if let Some(a) = report {
                            if a != reported {
                                reported = a;
                                if tx.send(Inbound::LocalPeer { alive: a }).is_err() {
                                    return;
                                }
                                waker.wake();
                            }
                        }
                    }
                    Err(e) if !warned => {
                        eprintln!("bridge: presence scan failed: {e}");
                        warned = true;
                    }
                    Err(_) => {}
                }
                std::thread::sleep(interval);
            }
        })
        .expect("spawning the presence thread");
}

/// The bridge's forwarding loop. One piece: local samples out, remote frames in, the link's
/// presence and the checkpoint are one wait loop whose branches share the endpoint and the
/// counters; the per-frame work itself is in the functions it calls.
pub(crate) fn run<R: LocalRole>(s: Settings) -> (Outcome, Option<BridgeSummary>) {
    // the output directory first: a bridge that cannot leave a summary does not start
    if let Err(e) = std::fs::create_dir_all(&s.out) {
        return (fatal("failed", Exit::BadArguments, format!("--out {}: {e}", s.out.display())), None);
    }
    let checkpoints = match FileWriter::spawn("checkpoints") {
        Ok(w) => w,
        Err(e) => return (fatal("failed", Exit::Failed, format!("starting the checkpoint writer: {e}")), None),
    };
    let waker = match Waker::new() {
        Ok(w) => Arc::new(w),
        Err(e) => return (fatal("failed", Exit::Failed, format!("eventfd: {e}")), None),
    };
    runtime::signals::install();
    runtime::signals::also_wake(waker.fd());
    if let LinkSecurity::Tls { material, .. } = &s.security {
        for w in &material.warnings {
            eprintln!("bridge: warning: {w}");
        }
    } else {
        // on every start: the unit's journal shows it as long as the link is unprotected
        eprintln!(
            "bridge: WARNING: --insecure: the link (listen {:?}, connect {:?}) is plain TCP, neither encrypted nor authenticated: anything that reaches it can read every sample and send {} (docs/security.md)",
            s.listen,
            s.connect,
            if R::SIDE == Side::PlantSide { "torques to the plant" } else { "states to the controller" }
        );
    }
    let config = match zenoh_config(&s) {
        Ok(c) => c,
        Err(e) => return (fatal("failed", Exit::BadArguments, e.to_string()), None),
    };
    let session = match zenoh::open(config).wait() {
        Ok(s) => s,
        Err(e) => return (fatal("failed", Exit::Failed, format!("opening the Zenoh session (listen {:?}, connect {:?}): {e}", s.listen, s.connect)), None),
    };
    let zid = session.zid().to_string();
    let contract_id = wire::contract_id_of(s.contract_version);
    let (tx, rx) = channel::<Inbound<R::In>>();
    let base = s.key_base.clone();
    let (out_key, in_key) = (format!("{base}/{}", R::Out::KIND.name()), format!("{base}/{}", R::In::KIND.name()));

    let setup = (|| -> Result<_, String> {
        let publisher = session
            .declare_publisher(out_key.clone())
            .congestion_control(CongestionControl::Drop)
            .priority(Priority::RealTime)
            .express(true)
            .wait()
            .map_err(|e| format!("declaring the publisher on {out_key}: {e}"))?;
        let data_sub = {
            let tx: Sender<Inbound<R::In>> = tx.clone();
            let waker = waker.clone();
            session
                .declare_subscriber(in_key.clone())
                .callback(move |sample: Sample| {
                    let rx_ns = mono_now_ns();
                    let bytes = sample.payload().to_bytes();
                    let msg = match wire::decode::<R::In>(&bytes) {
                        Ok(frame) => Inbound::Frame { frame, rx_ns },
                        Err(e) => Inbound::Refused { detail: format!("frame on {}: {e}", sample.key_expr()) },
                    };
                    let _ = tx.send(msg);
                    waker.wake();
                })
                .wait()
                .map_err(|e| format!("declaring the subscriber on {in_key}: {e}"))?
        };
        let live_sub = {
            let tx = tx.clone();
            let waker = waker.clone();
            let prefix = format!("{base}/");
            session
                .liveliness()
                .declare_subscriber(format!("{base}/**"))
                .history(true)
                .callback(move |sample: Sample| {
                    let key = sample.key_expr().as_str();
                    if let Some(rest) = key.strip_prefix(&prefix) {
                        let _ = tx.send(Inbound::Token { rest: rest.to_string(), alive: sample.kind() == SampleKind::Put });
                        waker.wake();
                    }
                })
                .wait()
                .map_err(|e| format!("declaring the liveliness subscriber on {base}/**: {e}"))?
        };
        let bridge_key = format!("{base}/bridge/{}/{zid}/{contract_id}", R::SIDE.name());
        let bridge_token = session
            .liveliness()
            .declare_token(bridge_key.clone())
            .wait()
            .map_err(|e| format!("declaring the liveliness token {bridge_key}: {e}"))?;
        Ok((publisher, data_sub, live_sub, bridge_token))
    })();
    let (publisher, data_sub, live_sub, bridge_token) = match setup {
        Ok(v) => v,
        Err(e) => return (fatal("failed", Exit::Failed, e), None),
    };
    let tx_presence = tx;

    // The presence thread, then the real-time setup of this (forwarding) thread: neither the
    // presence thread nor Zenoh's threads (started above) inherit it.
    spawn_presence_thread::<R::In>(s.ipc.clone(), R::LOCAL_PEER_NODE, s.presence_interval, tx_presence, waker.clone());
    if let Err(e) = s.rt.apply("bridge") {
        return (fatal("failed", Exit::Failed, e.to_string()), None);
    }

    let link = LocalLink::<R>::new(s.ipc.clone());
    let mut b = Bridge::<R> {
        s,
        zid,
        contract_id,
        link,
        session,
        publisher,
        peer_token: None,
        rx,
        waker,
        remote_bridges: BTreeMap::new(),
        remote_peers: BTreeSet::new(),
        local_present: false,
        frame_seq: 0,
        expected_in_seq: None,
        loss_clock: Default::default(),
        buf: Vec::with_capacity(wire::MAX_FRAME_LEN),
        sent_pairs: Pairing::new(),
        published_pairs: Pairing::new(),
        frames: FrameCounts::default(),
        counts: LinkCounts::default(),
        ingress: LatencyRecorder::new(0),
        to_zenoh: LatencyRecorder::new(0),
        to_local: LatencyRecorder::new(0),
        remote_rt: LatencyRecorder::new(0),
        turnaround: LatencyRecorder::new(0),
        checkpoints,
        next_checkpoint_ns: 0,
        checkpoint_failed: false,
    };
    eprintln!(
        "bridge: {} on prefix {:?}, keys {}/*, zenoh id {}, listen {:?}, connect {:?}, contract {}, {}",
        R::SIDE.name(),
        b.s.ipc.prefix,
        b.s.key_base,
        b.zid,
        b.s.listen,
        b.s.connect,
        b.contract_id,
        b.s.security.describe()
    );
    let started = mono_now_ns();
    let outcome = b.main_loop(started);
    let runtime_s = (mono_now_ns() - started) as f64 / 1e9;

    // Teardown: the local process sees its peer leave, the remote bridge sees us leave.
    b.link.close();
    // the last checkpoint lands before the final summary, never after it
    if let Err(e) = b.checkpoints.finish() {
        b.warn_checkpoint(&e.to_string());
    }
    if let Some(t) = b.peer_token.take() {
        let _ = t.undeclare().wait();
    }
    let _ = bridge_token.undeclare().wait();
    drop(data_sub);
    drop(live_sub);
    let summary = b.summary(&outcome, runtime_s);
    let _ = b.session.close().wait();
    (outcome, Some(summary))
}

impl<R: LocalRole> Bridge<R> {
    pub(crate) fn main_loop(&mut self, started: u64) -> Outcome {
        loop {
            if runtime::signals::stop_requested() {
                return Outcome { end: "stopped", detail: None, exit_code: Exit::Stopped.code() };
            }
            let now = mono_now_ns();
            if self.s.max_runtime_ns.is_some_and(|m| now - started >= m) {
                return Outcome { end: "max_runtime", detail: None, exit_code: Exit::Stopped.code() };
            }
            // Drain every wake-up source before looking for work, then block: nothing that
            // arrives after this point can be missed.
            self.waker.drain();
            if let Err(e) = self.link.drain_doorbell() {
                return fatal("failed", Exit::Failed, format!("local doorbell: {e}"));
            }
            while let Ok(msg) = self.rx.try_recv() {
                if let Some(o) = self.inbound(msg) {
                    return o;
                }
            }
            match self.link.take_out() {
                Ok(Some(v)) => self.forward_out(v),
                Ok(None) => {}
                Err(e) => return fatal("failed", Exit::Failed, format!("reading the local {}: {e}", R::Out::KIND.name())),
            }
            // after the forwarding, so no sample that woke this pass waits for it; none after
            // a failed write (the writer's error is sticky: every later offer would fail too)
            let now = mono_now_ns();
            if !self.checkpoint_failed && now >= self.next_checkpoint_ns {
                self.next_checkpoint_ns = now + CHECKPOINT_EVERY.as_nanos() as u64;
                self.checkpoint(now, started);
            }
            let mut fds = [self.waker.fd(), -1];
            let n = match self.link.doorbell_fd() {
                Some(fd) => {
                    fds[1] = fd;
                    2
                }
                None => 1,
            };
            match wait_readable(&fds[..n], MAX_BLOCK) {
                Ok(Readiness::Ready | Readiness::TimedOut | Readiness::Interrupted) => {}
                Err(e) => return fatal("failed", Exit::Failed, format!("ppoll: {e}")),
            }
        }
    }

    /// A local sample to the network.
    pub(crate) fn forward_out(&mut self, v: R::Out) {
        let took = mono_now_ns();
        if v.send_mono_ns() != 0 && v.send_mono_ns() <= took {
            self.ingress.record_ns(took - v.send_mono_ns());
        }
        wire::encode(&v, self.frame_seq, self.s.contract_version, &mut self.buf);
        self.frame_seq += 1;
        match self.publisher.put(&self.buf[..]).wait() {
            Ok(()) => self.frames.sent += 1,
            Err(e) => {
                self.frames.put_errors += 1;
                if self.frames.put_errors <= 3 {
                    eprintln!("bridge: put of {} {} failed: {e}", R::Out::KIND.name(), v.seq());
                }
            }
        }
        let done = mono_now_ns();
        self.to_zenoh.record_ns(done - took);
        match R::SIDE {
            // state out: pair with the torque that comes back
            Side::PlantSide => self.sent_pairs.put(v.plant_run_id(), v.seq(), done),
            // torque out: pair with the state we published locally
            Side::ControllerSide => {
                if let Some(t) = self.published_pairs.take(v.plant_run_id(), v.seq()) {
                    self.turnaround.record_ns(took.saturating_sub(t));
                }
            }
        }
        let st = self.link.stats();
        self.frames.local_superseded = st.superseded;
    }

    /// One message from the Zenoh callbacks. `Some`: the bridge must stop.
    pub(crate) fn inbound(&mut self, msg: Inbound<R::In>) -> Option<Outcome> {
        match msg {
            Inbound::Refused { detail } => {
                self.frames.refused += 1;
                Some(fatal("refused_peer", Exit::RefusedPeer, detail))
            }
            Inbound::Token { rest, alive } => self.token(&rest, alive),
            Inbound::LocalPeer { alive } => self.local_peer(alive),
            Inbound::Frame { frame, rx_ns } => {
                self.frames.received += 1;
                self.loss_clock.frame(rx_ns);
                match self.expected_in_seq {
                    Some(e) if frame.frame_seq > e => self.frames.gaps += frame.frame_seq - e,
                    _ => {}
                }
                self.expected_in_seq = Some(frame.frame_seq + 1);
                let v = frame.sample;
                if R::SIDE == Side::PlantSide {
                    if let Some(t) = self.sent_pairs.take(v.plant_run_id(), v.seq()) {
                        self.remote_rt.record_ns(rx_ns.saturating_sub(t));
                    }
                }
                match self.link.publish_in(&v) {
                    Ok(Some(stamp)) => {
                        self.frames.published += 1;
                        self.to_local.record_ns(stamp.saturating_sub(rx_ns));
                        if R::SIDE == Side::ControllerSide {
                            self.published_pairs.put(v.plant_run_id(), v.seq(), stamp);
                        }
                        None
                    }
                    Ok(None) => {
                        self.frames.dropped_no_endpoint += 1;
                        None
                    }
                    Err(e) => Some(fatal("failed", Exit::Failed, format!("publishing the {} locally: {e}", R::In::KIND.name()))),
                }
            }
        }
    }

    /// A liveliness token appeared or vanished (`rest` is the key after `<base>/`).
    pub(crate) fn token(&mut self, rest: &str, alive: bool) -> Option<Outcome> {
        let parts: Vec<&str> = rest.split('/').collect();
        match parts.as_slice() {
            ["bridge", side, zid, cid] => {
                if *zid == self.zid {
                    return None;
                }
                if *side == R::SIDE.name() {
                    if alive {
                        self.counts.same_role_conflicts += 1;
                        eprintln!(
                            "bridge: warning: another {} bridge ({zid}) runs on keys {}/*: one bridge per role and loop name",
                            R::SIDE.name(),
                            self.s.key_base
                        );
                    }
                    return None;
                }
                if *side != R::SIDE.other().name() {
                    return None;
                }
                if alive {
                    if *cid != self.contract_id {
                        return Some(fatal(
                            "refused_peer",
                            Exit::RefusedPeer,
                            format!(
                                "the {} bridge {zid} speaks contract {cid}, this bridge speaks {} (contract version {}, type tags of {} / {}): build both hosts from the same sources",
                                side,
                                self.contract_id,
                                self.s.contract_version,
                                shared::contract::STATE_TYPE_NAME,
                                shared::contract::TORQUE_TYPE_NAME
                            ),
                        ));
                    }
                    if self.remote_bridges.insert(zid.to_string(), cid.to_string()).is_none() {
                        self.counts.remote_bridge_ups += 1;
                        eprintln!("bridge: {} bridge {zid} connected", side);
                    }
                    return self.update_endpoint();
                } else if self.remote_bridges.remove(*zid).is_some() {
                    self.counts.remote_bridge_downs += 1;
                    let now = mono_now_ns();
                    let silent_ms = self.loss_clock.lost(now);
                    if let Some(ms) = silent_ms {
                        // only meaningful while frames were flowing
                        if ms < 60_000.0 {
                            self.counts.loss_detect_ms.push((ms * 1000.0).round() / 1000.0);
                        }
                    }
                    match silent_ms {
                        Some(ms) => eprintln!("bridge: {side} bridge {zid} lost (last frame {ms:.0} ms ago)"),
                        None => eprintln!("bridge: {side} bridge {zid} lost (no frame since it connected)"),
                    }
                    // its process announcements went with it
                    if self.remote_peers.remove(*zid) {
                        self.counts.remote_peer_downs += 1;
                    }
                    self.expected_in_seq = None;
                    self.update_endpoint()?;
                }
                None
            }
            ["peer", process, zid] => {
                if *zid == self.zid || *process != R::SIDE.remote_process() {
                    return None;
                }
                let changed = if alive { self.remote_peers.insert(zid.to_string()) } else { self.remote_peers.remove(*zid) };
                if changed {
                    if alive {
                        self.counts.remote_peer_ups += 1;
                    } else {
                        self.counts.remote_peer_downs += 1;
                    }
                    eprintln!("bridge: remote {process} {}", if alive { "present" } else { "gone" });
                }
                self.update_endpoint()
            }
            _ => None,
        }
    }

    /// Holds the local endpoint exactly while the remote process is announced by a remote
    /// bridge whose contract was checked.
    pub(crate) fn update_endpoint(&mut self) -> Option<Outcome> {
        let want = self.remote_peers.iter().any(|z| self.remote_bridges.contains_key(z));
        if want && !self.link.is_held() {
            match self.link.open() {
                Ok(()) => {}
                // a stop was requested while the endpoint was being set up: the loop ends next
                Err(runtime::ipc::IpcError::Interrupted) => return None,
                Err(e) => return Some(fatal(
                    "failed",
                    Exit::Failed,
                    format!("creating the local {} endpoint on prefix {:?} for the remote {}: {e}", R::SIDE.remote_process(), self.s.ipc.prefix, R::SIDE.remote_process()),
                )),
            }
            eprintln!("bridge: presenting the remote {} on prefix {:?}", R::SIDE.remote_process(), self.s.ipc.prefix);
        } else if !want && self.link.is_held() {
            self.link.close();
            eprintln!("bridge: remote {} gone: local endpoint dropped", R::SIDE.remote_process());
        }
        None
    }

    /// Announces the local process (or withdraws the announcement).
    pub(crate) fn local_peer(&mut self, alive: bool) -> Option<Outcome> {
        if alive && !self.local_present {
            let key = format!("{}/peer/{}/{}", self.s.key_base, R::SIDE.local_process(), self.zid);
            match self.session.liveliness().declare_token(key.clone()).wait() {
                Ok(t) => {
                    self.peer_token = Some(t);
                    self.local_present = true;
                    self.counts.local_peer_ups += 1;
                    eprintln!("bridge: local {} present: announced", R::SIDE.local_process());
                }
                Err(e) => return Some(fatal("failed", Exit::Failed, format!("declaring the liveliness token {key}: {e}"))),
            }
        } else if !alive && self.local_present {
            if let Some(t) = self.peer_token.take() {
                let _ = t.undeclare().wait();
            }
            self.local_present = false;
            self.counts.local_peer_downs += 1;
            eprintln!("bridge: local {} gone: announcement withdrawn", R::SIDE.local_process());
        }
        None
    }

    /// Offers the summary so far (`outcome: "running"`) to the writer thread. A failed write is
    /// reported once, ends the checkpoints, and the bridge goes on forwarding: the loop matters
    /// more than its record (the final summary is still attempted at exit).
    pub(crate) fn checkpoint(&mut self, now: u64, started: u64) {
        let running = Outcome { end: "running", detail: None, exit_code: -1 };
        let text = summary::render(&self.summary(&running, (now - started) as f64 / 1e9));
        if let Err(e) = self.checkpoints.offer(summary::path(&self.s.out), text) {
            self.warn_checkpoint(&e.to_string());
        }
    }

    pub(crate) fn warn_checkpoint(&mut self, e: &str) {
        if !self.checkpoint_failed {
            self.checkpoint_failed = true;
            eprintln!("bridge: writing a summary checkpoint failed (forwarding goes on): {e}");
        }
    }

    pub(crate) fn summary(&mut self, o: &Outcome, runtime_s: f64) -> BridgeSummary {
        self.frames.local_superseded = self.link.stats().superseded;
        self.counts.endpoint_creates = self.link.creates;
        self.counts.endpoint_drops = self.link.drops;
        let plant_side = R::SIDE == Side::PlantSide;
        BridgeSummary {
            role: R::SIDE.name(),
            prefix: self.s.ipc.prefix.clone(),
            key_base: self.s.key_base.clone(),
            zenoh_id: self.zid.clone(),
            listen: self.s.listen.clone(),
            connect: self.s.connect.clone(),
            lease_ms: self.s.lease_ms,
            contract_id: self.contract_id.clone(),
            end: o.end.to_string(),
            end_detail: o.detail.clone(),
            exit_code: o.exit_code,
            runtime_s,
            sends: R::Out::KIND.name(),
            receives: R::In::KIND.name(),
            frames: self.frames,
            link: self.counts.clone(),
            latency: Latencies {
                ingress_us: self.ingress.stats(),
                local_to_zenoh_us: self.to_zenoh.stats(),
                zenoh_to_local_us: self.to_local.stats(),
                remote_round_trip_us: plant_side.then(|| self.remote_rt.stats()),
                local_turnaround_us: (!plant_side).then(|| self.turnaround.stats()),
            },
            security: {
                let (refused, last_refusal) = bridge::refusals::snapshot();
                Security { refused, last_refusal, ..self.s.security.summary() }
            },
        }
    }
}
