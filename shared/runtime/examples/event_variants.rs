//! What iceoryx2 0.10's event implementations cost a blocking round trip, against a Unix stream
//! socket (issue 17: "find what iceoryx2 0.10 offers, or show, measured, why not"). Three
//! ping-pongs between this process and a child it starts, one u64 each way:
//!
//! - `ipc`: the `ipc` service type (Unix datagram event) waited on as `runtime::ipc`'s link
//!   does: `ppoll` on the listener's descriptor, then `try_wait` (the drain);
//! - `sem`: a service type defined here, the `ipc` type with the shared-memory semaphore event
//!   (`SemaphoreShmCountingBitSet`) instead, waited on with `Listener::timed_wait`, the only
//!   timed wait it offers (it has no descriptor to poll);
//! - `sock`: a Unix stream socket, blocking `write` and `read`.
//!
//! It prints per configuration and round the round trip's p50, p99 and max and the CPU time
//! each side spends per round trip. Paced (third argument, microseconds between pings) is how a
//! loop waits; back to back is the bench's figure. A measurement, not a test.
//!
//! `cargo run --release -p labmate-runtime --example event_variants -- [n] [rounds] [pace_us]`
//! (defaults 2000, 3, 1000; about 20 s).
use core::fmt::Debug;
use std::io::{Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use iceoryx2::port::listener::Listener;
use iceoryx2::prelude::*;
use iceoryx2_bb_elementary_traits::testing::abandonable::Abandonable;
use iceoryx2_bb_elementary_traits::zero_copy_send::ZeroCopySend;
use iceoryx2_cal::shm_allocator::bump_allocator::BumpAllocator;
use iceoryx2_cal::shm_allocator::pool_allocator::PoolAllocator;
use iceoryx2_cal::{arc_sync_policy, bag, dynamic_storage, event, hash, monitoring, reactor, resizable_shared_memory};
use iceoryx2_cal::{serialize, shared_memory, static_storage, zero_copy_connection};

/// iceoryx2's `ipc::Service` with the semaphore event in place of the Unix datagram one.
#[derive(Debug, Clone)]
struct SemaphoreService {}

impl iceoryx2::service::Service for SemaphoreService {
    type StaticStorage = static_storage::recommended::Ipc;
    type ConfigSerializer = serialize::recommended::Recommended;
    type PersistentDynamicStorage<T: Debug + Send + Sync + ZeroCopySend + 'static> = dynamic_storage::recommended::PersistentIpc<T>;
    type Bag = bag::recommended::Recommended;
    type DynamicStorage<T: Debug + Send + Sync + ZeroCopySend + 'static> = dynamic_storage::recommended::Ipc<T>;
    type ServiceNameHasher = hash::recommended::Recommended;
    type SharedMemory = shared_memory::recommended::Ipc<PoolAllocator>;
    type ResizableSharedMemory = resizable_shared_memory::recommended::Ipc<PoolAllocator>;
    type Connection = zero_copy_connection::recommended::Ipc;
    type Event = event::SemaphoreShmCountingBitSet;
    type Monitoring = monitoring::recommended::Ipc;
    type Reactor = reactor::recommended::Ipc;
    type ArcThreadSafetyPolicy<T: Send + Debug + Abandonable> = arc_sync_policy::single_threaded::SingleThreaded<T>;
    type BlackboardMgmt<KeyType: Send + Sync + Debug + ZeroCopySend + 'static> = dynamic_storage::recommended::Ipc<KeyType>;
    type BlackboardPayload = shared_memory::recommended::Ipc<BumpAllocator>;
    type UniqueId = iceoryx2::unique_id_generator::unique_system_id::UniqueSystemId;
}
impl iceoryx2::service::internal::ServiceInternal<SemaphoreService> for SemaphoreService {}

/// A side that sees nothing from its peer for this long gives up (the peer died).
const PEER_SILENCE: Duration = Duration::from_secs(5);
const WAIT_SLICE: Duration = Duration::from_millis(100);

fn cpu_seconds() -> f64 {
    // SAFETY: getrusage fills the struct it is given.
    let mut ru: libc::rusage = unsafe { std::mem::zeroed() };
    unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut ru) };
    let t = |v: libc::timeval| v.tv_sec as f64 + v.tv_usec as f64 * 1e-6;
    t(ru.ru_utime) + t(ru.ru_stime)
}

fn percentile(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[((v.len() as f64 - 1.0) * q).round() as usize]
}

/// As the link waits: `ppoll` on the listener's descriptor, then drain.
fn wait_datagram(l: &Listener<ipc::Service>) {
    use iceoryx2_bb_posix::file_descriptor::FileDescriptorBased;
    // SAFETY: the descriptor is owned by the listener, which outlives the call.
    let fd = unsafe { l.file_descriptor().native_handle() };
    let mut pfd = libc::pollfd { fd, events: libc::POLLIN, revents: 0 };
    let ts = libc::timespec { tv_sec: 0, tv_nsec: WAIT_SLICE.as_nanos() as libc::c_long };
    // SAFETY: one valid pollfd, a valid timespec, no signal mask.
    unsafe { libc::ppoll(&mut pfd, 1, &ts, core::ptr::null()) };
    l.try_wait(|_| {}).expect("drain");
}

fn wait_semaphore(l: &Listener<SemaphoreService>) {
    l.timed_wait(|_| {}, WAIT_SLICE).expect("timed wait");
}

/// One side over service type S: publishes and rings on `me`, takes and waits on `other`; the
/// pinger times each round trip. Returns the round trips (us) and this side's CPU seconds.
fn iceoryx2_side<S: iceoryx2::service::Service>(prefix: &str, ping: bool, n: usize, pace: Duration, wait: fn(&Listener<S>)) -> (Vec<f64>, f64) {
    let (me, other) = if ping { ("ping", "pong") } else { ("pong", "ping") };
    let mut config = iceoryx2::config::Config::default();
    config.global.prefix = FileName::new(prefix.as_bytes()).expect("prefix");
    let node = NodeBuilder::new().config(&config).create::<S>().expect("node");
    let name = |s: &str| ServiceName::new(s).expect("service name");
    let out = node.service_builder(&name(&format!("{me}/data"))).publish_subscribe::<u64>().open_or_create().expect("service");
    let inp = node.service_builder(&name(&format!("{other}/data"))).publish_subscribe::<u64>().open_or_create().expect("service");
    let bell_out = node.service_builder(&name(&format!("{me}/bell"))).event().open_or_create().expect("service");
    let bell_in = node.service_builder(&name(&format!("{other}/bell"))).event().open_or_create().expect("service");
    let publisher = out.publisher_builder().create().expect("publisher");
    let subscriber = inp.subscriber_builder().create().expect("subscriber");
    let notifier = bell_out.notifier_builder().create().expect("notifier");
    let listener = bell_in.listener_builder().create().expect("listener");
    let t0 = Instant::now();
    while inp.dynamic_config().number_of_publishers() < 1 || out.dynamic_config().number_of_subscribers() < 1 {
        assert!(t0.elapsed() < PEER_SILENCE, "no peer");
        std::thread::sleep(Duration::from_millis(5));
    }
    std::thread::sleep(Duration::from_millis(200));
    let send = |v: u64| {
        publisher.loan_uninit().expect("loan").write_payload(v).send().expect("send");
        notifier.notify().expect("notify");
    };
    let take = || -> u64 {
        let since = Instant::now();
        loop {
            if let Some(s) = subscriber.receive().expect("receive") {
                return *s;
            }
            assert!(since.elapsed() < PEER_SILENCE, "peer silent");
            wait(&listener);
        }
    };
    let mut rtt = Vec::with_capacity(n);
    let cpu0 = cpu_seconds();
    for i in 0..n as u64 {
        if ping {
            std::thread::sleep(pace);
            let t = Instant::now();
            send(i);
            assert_eq!(take(), i);
            rtt.push(t.elapsed().as_secs_f64() * 1e6);
        } else {
            send(take());
        }
    }
    let cpu = cpu_seconds() - cpu0;
    std::thread::sleep(Duration::from_millis(300)); // the peer takes the last sample
    (rtt, cpu)
}

fn socket_side(path: &str, ping: bool, n: usize, pace: Duration) -> (Vec<f64>, f64) {
    let mut s = if ping {
        let t0 = Instant::now();
        loop {
            if let Ok(s) = UnixStream::connect(path) {
                break s;
            }
            assert!(t0.elapsed() < PEER_SILENCE, "no peer");
            std::thread::sleep(Duration::from_millis(5));
        }
    } else {
        UnixListener::bind(path).expect("bind").accept().expect("accept").0
    };
    s.set_read_timeout(Some(PEER_SILENCE)).expect("timeout");
    let mut rtt = Vec::with_capacity(n);
    let mut b = [0u8; 8];
    let cpu0 = cpu_seconds();
    for i in 0..n as u64 {
        if ping {
            std::thread::sleep(pace);
            let t = Instant::now();
            s.write_all(&i.to_le_bytes()).expect("write");
            s.read_exact(&mut b).expect("read");
            rtt.push(t.elapsed().as_secs_f64() * 1e6);
        } else {
            s.read_exact(&mut b).expect("read");
            s.write_all(&b).expect("write");
        }
    }
    (rtt, cpu_seconds() - cpu0)
}

fn side(kind: &str, target: &str, ping: bool, n: usize, pace: Duration) -> (Vec<f64>, f64) {
    match kind {
        "ipc" => iceoryx2_side::<ipc::Service>(target, ping, n, pace, wait_datagram),
        "sem" => iceoryx2_side::<SemaphoreService>(target, ping, n, pace, wait_semaphore),
        _ => socket_side(target, ping, n, pace),
    }
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if args.get(1).map(String::as_str) == Some("--pong") {
        let n = args[4].parse().expect("n");
        let (_, cpu) = side(&args[2], &args[3], false, n, Duration::ZERO);
        println!("{cpu}");
        return;
    }
    let arg = |i: usize, d: u64| args.get(i).map_or(d, |v| v.parse().expect("a number"));
    let (n, rounds, pace_us) = (arg(1, 2000) as usize, arg(2, 3), arg(3, 1000));
    let pace = Duration::from_micros(pace_us);
    println!("{n} round trips per configuration, pace {pace_us} us; CPU per round trip of the waiting (pong) side and the pinging side");
    for round in 0..rounds {
        for kind in ["ipc", "sem", "sock"] {
            let prefix = format!("labmate_event_variants_{}_{round}_{kind}_", std::process::id());
            let target = if kind == "sock" { std::env::temp_dir().join(format!("{prefix}.sock")).display().to_string() } else { prefix };
            let child = Command::new(&args[0])
                .args(["--pong", kind, &target, &n.to_string()])
                .stdout(Stdio::piped())
                .spawn()
                .expect("start the pong process");
            let (mut rtt, ping_cpu) = side(kind, &target, true, n, pace);
            let out = child.wait_with_output().expect("pong process");
            let pong_cpu: f64 = String::from_utf8_lossy(&out.stdout).trim().parse().unwrap_or(f64::NAN);
            if kind == "sock" {
                let _ = std::fs::remove_file(&target);
            } else {
                // iceoryx2 keeps a prefix's management segment after its processes end
                for e in std::fs::read_dir("/dev/shm").into_iter().flatten().filter_map(Result::ok) {
                    if e.file_name().to_string_lossy().starts_with(target.as_str()) {
                        let _ = std::fs::remove_file(e.path());
                    }
                }
            }
            println!(
                "round {round} {kind:4}: round trip p50 {:6.1} p99 {:6.1} max {:7.1} us; CPU per round trip: pong {:7.1} us, ping {:6.1} us",
                percentile(&mut rtt, 0.5),
                percentile(&mut rtt, 0.99),
                percentile(&mut rtt, 1.0),
                pong_cpu * 1e6 / n as f64,
                ping_cpu * 1e6 / n as f64
            );
        }
    }
}
