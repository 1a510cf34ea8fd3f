//! The endpoint layer against itself and against child processes.

use super::*;
use shared::contract::{mono_now_ns, new_run_id, state_flags, torque_flags, verdict, StateSample, TorqueSample, CONTRACT_VERSION};
use core::fmt::Debug;
use std::time::Instant;

use testkit::unique_prefix;

fn domain(tag: &str) -> ScratchDomain {
    ScratchDomain::new(&unique_prefix(tag))
}

fn state(run: u64, seq: u64) -> StateSample {
    StateSample::new(
        run,
        seq,
        seq as f64 * 0.1,
        [4.0 + seq as f64, 2.0, -1.047, 0.5, -0.25],
        state_flags::LOCKSTEP,
    )
}

fn torque_for(s: &StateSample, ctl_run: u64) -> TorqueSample {
    let mut t = TorqueSample::answering(s, ctl_run, [1.5, -0.75], verdict::ON_TIME);
    t.gamma = 12.5;
    t.solve_ns = 1234;
    t.step_ns = 5678;
    t.recv_mono_ns = s.send_mono_ns + 10;
    t
}

fn expect_received<T: Debug>(r: WaitResult<T>) -> T {
    match r {
        WaitResult::Received(v) => v,
        other => panic!("expected a sample, got {other:?}"),
    }
}

const LONG: Duration = Duration::from_secs(5);

#[test]
fn round_trip_preserves_every_field() {
    let dom = domain("rt");
    let cfg = dom.0.clone();
    let mut plant = PlantEndpoint::new(&cfg).unwrap();
    let mut ctl = ControllerEndpoint::new(&cfg).unwrap();
    assert!(plant.controller_present());
    assert!(ctl.plant_present());

    let run = new_run_id();
    let mut s = state(run, 7);
    s.flags = state_flags::HOLD_APPLIED | state_flags::FINAL | state_flags::OVERRUN;
    s.z = [
        f64::MIN_POSITIVE,
        -0.0,
        core::f64::consts::PI,
        1e300,
        -1e-300,
    ];
    let t0 = mono_now_ns();
    let stamp = plant.publish_state(&s).unwrap();
    assert!(stamp >= t0 && stamp <= mono_now_ns());

    let got = expect_received(ctl.wait_state(LONG).unwrap());
    let mut expect = s;
    expect.send_mono_ns = stamp;
    assert_eq!(got, expect);
    assert_eq!(got.z.map(f64::to_bits), expect.z.map(f64::to_bits)); // -0.0 kept
    assert_eq!(got.check_contract(), Ok(()));

    for gamma in [12.5, f64::NAN] {
        let mut t = torque_for(&got, 99);
        t.gamma = gamma;
        t.verdict = verdict::INFEASIBLE | verdict::FALLBACK;
        t.flags = torque_flags::SATURATED | torque_flags::RESYNC;
        let stamp = ctl.publish_torque(&t).unwrap();
        let back = expect_received(plant.wait_torque(LONG).unwrap());
        assert_eq!(back.send_mono_ns, stamp);
        assert_eq!(back.answers_seq, 7);
        assert_eq!(back.plant_run_id, run);
        assert_eq!(back.controller_run_id, 99);
        assert_eq!(back.u, [1.5, -0.75]);
        assert_eq!(back.gamma.to_bits(), gamma.to_bits());
        assert_eq!(
            (back.solve_ns, back.step_ns, back.recv_mono_ns),
            (1234, 5678, t.recv_mono_ns)
        );
        assert_eq!((back.verdict, back.flags), (t.verdict, t.flags));
        assert_eq!(
            (back.contract_version, back._reserved),
            (CONTRACT_VERSION, 0)
        );
        assert_eq!(back.check_contract(), Ok(()));
    }
    assert_eq!(plant.stats().published, 1);
    assert_eq!(ctl.stats().received, 1);
}

#[test]
fn newest_pending_sample_wins_and_older_ones_are_counted() {
    let dom = domain("newest");
    let cfg = dom.0.clone();
    let mut plant = PlantEndpoint::new(&cfg).unwrap();
    let mut ctl = ControllerEndpoint::new(&cfg).unwrap();
    let run = new_run_id();
    for k in 0..3 {
        plant.publish_state(&state(run, k)).unwrap();
    }
    assert_eq!(expect_received(ctl.wait_state(LONG).unwrap()).seq, 2);
    assert_eq!(ctl.stats().superseded, 2);
    // more than the buffer: safe overflow drops the oldest, the newest still arrives
    for k in 3..(3 + 3 * SUBSCRIBER_BUFFER as u64) {
        plant.publish_state(&state(run, k)).unwrap();
    }
    assert_eq!(
        expect_received(ctl.wait_state(LONG).unwrap()).seq,
        2 + 3 * SUBSCRIBER_BUFFER as u64
    );
    assert_eq!(ctl.try_state().unwrap(), None);
}

#[test]
fn timeout_is_reported_as_timeout_when_the_peer_is_there() {
    let dom = domain("timeout");
    let cfg = dom.0.clone();
    let _plant = PlantEndpoint::new(&cfg).unwrap();
    let mut ctl = ControllerEndpoint::new(&cfg).unwrap();
    for timeout_ms in [0u64, 20, 60] {
        let t0 = Instant::now();
        let r = ctl.wait_state(Duration::from_millis(timeout_ms)).unwrap();
        let took = t0.elapsed();
        assert_eq!(r, WaitResult::Timeout);
        assert!(took >= Duration::from_millis(timeout_ms), "{took:?}");
        // generous: the test machine is shared
        assert!(took < Duration::from_millis(timeout_ms + 200), "{took:?}");
    }
    assert_eq!(ctl.stats().timeouts, 3);
}

#[test]
fn waiting_without_a_peer_reports_peer_gone() {
    let dom = domain("nopeer");
    let cfg = dom.0.clone();
    let mut ctl = ControllerEndpoint::new(&cfg).unwrap();
    assert!(!ctl.plant_present());
    assert_eq!(
        ctl.wait_state(Duration::from_millis(20)).unwrap(),
        WaitResult::PeerGone
    );
    let t0 = Instant::now();
    assert!(!ctl.wait_for_plant(Duration::from_millis(50)).unwrap());
    assert!(t0.elapsed() >= Duration::from_millis(50));
}

#[test]
fn state_published_before_the_controller_exists_is_delivered() {
    // single thread: the plant notices the controller in wait_for_controller
    let dom = domain("hist1");
    let cfg = dom.0.clone();
    let mut plant = PlantEndpoint::new(&cfg).unwrap();
    let run = new_run_id();
    plant.publish_state(&state(run, 0)).unwrap();
    let mut ctl = ControllerEndpoint::new(&cfg).unwrap();
    assert!(plant.wait_for_controller(LONG).unwrap());
    assert_eq!(expect_received(ctl.wait_state(LONG).unwrap()).seq, 0);
}

#[test]
fn late_controller_gets_the_state_while_the_plant_waits_for_torque() {
    // lockstep start-up with the plant first: it publishes k=0 and blocks on torque; the
    // controller appears later in another thread and must still see k=0.
    let dom = domain("hist2");
    let cfg = dom.0.clone();
    let cfg2 = cfg.clone();
    let mut plant = PlantEndpoint::new(&cfg).unwrap();
    let run = new_run_id();
    plant.publish_state(&state(run, 0)).unwrap();
    let ctl = std::thread::spawn(move || {
        std::thread::sleep(Duration::from_millis(50));
        let mut ctl = ControllerEndpoint::new(&cfg2).unwrap();
        let s = expect_received(ctl.wait_state(LONG).unwrap());
        ctl.publish_torque(&torque_for(&s, 1)).unwrap();
        hold_until_the_plant_is_gone(&mut ctl);
        s.seq
    });
    let t = loop {
        match plant.wait_torque(LONG).unwrap() {
            WaitResult::Received(t) => break t,
            WaitResult::PeerGone => continue, // controller not there yet
            other => panic!("{other:?}"),
        }
    };
    assert_eq!((t.answers_seq, t.plant_run_id), (0, run));
    assert!(plant.stats().peer_joins >= 1);
    drop(plant);
    assert_eq!(ctl.join().unwrap(), 0);
}

/// Keeps a controller's ports until the plant's endpoint is gone: iceoryx2 discards a sample
/// its reader has not taken when the publisher goes, so an answer must outlive its reading
/// (the test drops the plant once it has it).
fn hold_until_the_plant_is_gone(ctl: &mut ControllerEndpoint) {
    let limit = Instant::now() + Duration::from_secs(60);
    while Instant::now() < limit {
        if ctl.wait_state(Duration::from_millis(200)).unwrap() == WaitResult::PeerGone {
            return;
        }
    }
    panic!("the plant's endpoint outlived its test");
}

#[test]
fn different_prefixes_do_not_see_each_other() {
    let (dom_a, dom_b) = (domain("isoA"), domain("isoB"));
    let (a, b) = (dom_a.0.clone(), dom_b.0.clone());
    let mut plant_a = PlantEndpoint::new(&a).unwrap();
    let mut ctl_a = ControllerEndpoint::new(&a).unwrap();
    let mut plant_b = PlantEndpoint::new(&b).unwrap(); // same role on another prefix: fine
    let mut ctl_b = ControllerEndpoint::new(&b).unwrap();
    let (run_a, run_b) = (new_run_id(), new_run_id());
    plant_a.publish_state(&state(run_a, 1)).unwrap();
    assert_eq!(
        ctl_b.wait_state(Duration::from_millis(30)).unwrap(),
        WaitResult::Timeout
    );
    plant_b.publish_state(&state(run_b, 2)).unwrap();
    assert_eq!(
        expect_received(ctl_a.wait_state(LONG).unwrap()).plant_run_id,
        run_a
    );
    assert_eq!(
        expect_received(ctl_b.wait_state(LONG).unwrap()).plant_run_id,
        run_b
    );
    assert_eq!(ctl_a.try_state().unwrap(), None);
}

#[test]
fn a_second_plant_on_the_same_prefix_is_refused() {
    let dom = domain("role");
    let cfg = dom.0.clone();
    let _plant = PlantEndpoint::new(&cfg).unwrap();
    match PlantEndpoint::new(&cfg) {
        Err(e @ IpcError::RoleTaken { role: "plant", .. }) => {
            assert!(
                e.to_string().contains("already in use by a live plant"),
                "{e}"
            )
        }
        other => panic!("expected RoleTaken, got {other:?}"),
    }
    // the other role is still free
    let _ctl = ControllerEndpoint::new(&cfg).unwrap();
    // nothing is removed while live nodes use the prefix
    assert_eq!(cfg.remove_leftovers(), Ok(false));
}

#[test]
fn a_service_with_another_payload_type_is_reported_as_incompatible() {
    let dom = domain("compat");
    let cfg = dom.0.clone();
    {
        // someone created the state service with another payload (e.g. an old contract)
        let node = NodeBuilder::new()
            .config(&cfg.iceoryx2_config().unwrap())
            .create::<Svc>()
            .unwrap();
        let names = cfg.names().unwrap();
        let _svc = node
            .service_builder(&ServiceName::new(&names.state).unwrap())
            .publish_subscribe::<[u64; 10]>()
            .open_or_create()
            .unwrap();
        match PlantEndpoint::new(&cfg) {
            Err(e @ IpcError::Incompatible { .. }) => {
                assert!(e.to_string().contains("labmate/state"), "{e}")
            }
            other => panic!("expected Incompatible, got {other:?}"),
        }
    }
    // once it is gone, the endpoint can be created
    let _plant = PlantEndpoint::new(&cfg).unwrap();
}

#[test]
fn invalid_prefix_names_the_field() {
    let e = IpcConfig::new("bad/prefix").unwrap_err();
    assert!(
        e.to_string()
            .starts_with("prefix: invalid prefix \"bad/prefix\""),
        "{e}"
    );
}

#[test]
fn a_peer_that_leaves_is_reported_promptly() {
    let dom = domain("leave");
    let cfg = dom.0.clone();
    let cfg2 = cfg.clone();
    let (ready_tx, ready_rx) = std::sync::mpsc::channel();
    let waiter = std::thread::spawn(move || {
        let mut ctl = ControllerEndpoint::new(&cfg2).unwrap();
        ready_tx.send(()).unwrap();
        assert!(ctl.wait_for_plant(LONG).unwrap());
        ready_tx.send(()).unwrap();
        let t0 = Instant::now();
        let r = ctl.wait_state(Duration::from_secs(10)).unwrap();
        (r, t0.elapsed())
    });
    ready_rx.recv().unwrap();
    let plant = PlantEndpoint::new(&cfg).unwrap();
    // the controller has seen the plant: now it leaves
    ready_rx.recv().unwrap();
    drop(plant);
    let (r, took) = waiter.join().unwrap();
    assert_eq!(r, WaitResult::PeerGone);
    assert!(took < Duration::from_secs(2), "{took:?}");
}

extern "C" fn ignore_signal(_: libc::c_int) {}

#[test]
fn a_signal_interrupts_a_wait() {
    // a no-op SIGUSR2 handler (process-wide; harmless in this test binary)
    unsafe {
        let mut sa: libc::sigaction = core::mem::zeroed();
        sa.sa_sigaction = ignore_signal as extern "C" fn(libc::c_int) as usize;
        sa.sa_flags = libc::SA_RESTART;
        assert_eq!(
            libc::sigaction(libc::SIGUSR2, &sa, core::ptr::null_mut()),
            0
        );
    }
    let dom = domain("sig");
    let cfg = dom.0.clone();
    let _plant = PlantEndpoint::new(&cfg).unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    let waiter = std::thread::spawn(move || {
        let mut ctl = ControllerEndpoint::new(&cfg).unwrap();
        tx.send(unsafe { libc::pthread_self() }).unwrap();
        let t0 = Instant::now();
        (
            ctl.wait_state(Duration::from_secs(10)).unwrap(),
            t0.elapsed(),
        )
    });
    let tid = rx.recv().unwrap();
    while !waiter.is_finished() {
        unsafe { libc::pthread_kill(tid, libc::SIGUSR2) };
        std::thread::sleep(Duration::from_millis(20));
    }
    let (r, took) = waiter.join().unwrap();
    assert_eq!(r, WaitResult::Interrupted);
    assert!(took < Duration::from_secs(5), "{took:?}");
}

/// Ping-pong in two threads. After warm-up each side allocates exactly once per round:
/// the `Rc` iceoryx2 0.10 creates in `Publisher::loan_uninit` (freed by `send`). Waiting and
/// receiving (fast path and blocking path) allocate nothing.
fn ping_pong_without_allocation(wait: WaitMode) {
    const WARMUP: u64 = 200;
    const ROUNDS: u64 = 2000;
    let dom = domain("alloc");
    let cfg = dom.0.clone().with_wait(wait);
    let cfg2 = cfg.clone();
    let (ready_tx, ready_rx) = std::sync::mpsc::channel();
    let ctl = std::thread::spawn(move || {
        let mut ctl = ControllerEndpoint::new(&cfg2).unwrap();
        ready_tx.send(()).unwrap();
        let mut before = 0;
        for i in 0..ROUNDS {
            if i == WARMUP {
                before = crate::alloc_count::thread_allocations();
            }
            let s = expect_received(ctl.wait_state(LONG).unwrap());
            assert_eq!(s.seq, i);
            let t = torque_for(&s, 5);
            ctl.publish_torque(&t).unwrap();
        }
        let allocs = crate::alloc_count::thread_allocations() - before;
        hold_until_the_plant_is_gone(&mut ctl);
        allocs
    });
    ready_rx.recv().unwrap();
    let mut plant = PlantEndpoint::new(&cfg).unwrap();
    assert!(plant.wait_for_controller(LONG).unwrap());
    let run = new_run_id();
    let mut before = 0;
    for k in 0..ROUNDS {
        if k == WARMUP {
            before = crate::alloc_count::thread_allocations();
        }
        plant.publish_state(&state(run, k)).unwrap();
        let t = expect_received(plant.wait_torque(LONG).unwrap());
        assert_eq!(t.answers_seq, k);
    }
    let plant_allocs = crate::alloc_count::thread_allocations() - before;
    drop(plant);
    let ctl_allocs = ctl.join().unwrap();
    let rounds = ROUNDS - WARMUP;
    assert_eq!(
        plant_allocs, rounds,
        "plant: expected only iceoryx2's one allocation per loan"
    );
    assert_eq!(
        ctl_allocs, rounds,
        "controller: expected only iceoryx2's one allocation per loan"
    );
}

#[test]
fn receive_side_does_not_allocate_and_publish_allocates_once() {
    let dom = domain("alloc1");
    let cfg = dom.0.clone();
    let mut plant = PlantEndpoint::new(&cfg).unwrap();
    let mut ctl = ControllerEndpoint::new(&cfg).unwrap();
    let run = new_run_id();
    for k in 0..100u64 {
        let a0 = crate::alloc_count::thread_allocations();
        plant.publish_state(&state(run, k)).unwrap();
        let a1 = crate::alloc_count::thread_allocations();
        let s = expect_received(ctl.wait_state(LONG).unwrap());
        let a2 = crate::alloc_count::thread_allocations();
        if k >= 10 {
            assert_eq!(
                (a1 - a0, a2 - a1),
                (1, 0),
                "round {k}: (publish, wait) allocations"
            );
        }
        assert_eq!(s.seq, k);
    }
}

/// The variable that makes the test below its own child process.
const CHILD_PREFIX_VAR: &str = "LABMATE_IPC_TEST_CHILD_PREFIX";

/// The child role of the test below (this test binary re-executed with `CHILD_PREFIX_VAR`):
/// holds a controller endpoint on the prefix it is given until it is killed.
fn hold_a_controller_until_killed(prefix: &str) {
    let _ctl = ControllerEndpoint::new(&IpcConfig::new(prefix).unwrap()).unwrap();
    println!("child ready");
    use std::io::Write;
    std::io::stdout().flush().unwrap();
    std::thread::sleep(Duration::from_secs(60));
}

/// A SIGKILLed controller is found dead by the scanner thread: the plant's wait timeouts
/// allocate nothing on its own thread (the scan, which does, runs elsewhere) and a later
/// wait reports PeerGone, with the dead node removed by that scan.
#[test]
fn a_killed_peer_is_found_by_the_scanner_thread_not_the_waiting_one() {
    use std::io::BufRead;
    if let Ok(prefix) = std::env::var(CHILD_PREFIX_VAR) {
        return hold_a_controller_until_killed(&prefix);
    }
    let dom = domain("killed");
    let mut cfg = dom.0.clone();
    cfg.liveness_check_interval = Duration::ZERO;
    let mut child = std::process::Command::new(std::env::current_exe().unwrap())
        .args(["--exact", "ipc::tests::a_killed_peer_is_found_by_the_scanner_thread_not_the_waiting_one", "--nocapture", "--test-threads", "1"])
        .env(CHILD_PREFIX_VAR, &cfg.prefix)
        .stdout(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut lines = std::io::BufReader::new(child.stdout.take().unwrap()).lines();
    assert!(lines.any(|l| l.unwrap().contains("child ready")), "the child did not start");
    let mut plant = PlantEndpoint::new(&cfg).unwrap();
    assert!(plant.wait_for_controller(LONG).unwrap());
    let run = new_run_id();
    plant.publish_state(&state(run, 0)).unwrap();
    // warm up the timeout path while the controller is alive (it never answers)
    assert_eq!(plant.wait_torque(Duration::from_millis(5)).unwrap(), WaitResult::Timeout);
    let cleaned_before = plant.stats().dead_nodes_cleaned;
    unsafe { libc::kill(child.id() as i32, libc::SIGKILL) };
    child.wait().unwrap();

    let t0 = Instant::now();
    let (mut timeouts, mut allocs) = (0u64, 0u64);
    loop {
        let a0 = crate::alloc_count::thread_allocations();
        let r = plant.wait_torque(Duration::from_millis(20)).unwrap();
        allocs += crate::alloc_count::thread_allocations() - a0;
        match r {
            WaitResult::Timeout => timeouts += 1,
            WaitResult::PeerGone => break,
            other => panic!("unexpected {other:?}"),
        }
        assert!(t0.elapsed() < Duration::from_secs(20), "the killed controller was never found dead");
    }
    assert_eq!(allocs, 0, "the waits before PeerGone ({timeouts} timeouts) allocated on the plant's thread");
    // the cleanup's dead-notifier event can wake the wait before the scanner counted it
    while plant.stats().dead_nodes_cleaned == cleaned_before {
        assert!(t0.elapsed() < Duration::from_secs(20), "{:?}", plant.stats());
        std::thread::sleep(Duration::from_millis(5));
    }
    assert!(!plant.controller_present());
}

#[test]
fn hot_path_does_not_allocate_block() {
    ping_pong_without_allocation(WaitMode::Block);
}

#[test]
fn hot_path_does_not_allocate_spin_then_block() {
    ping_pong_without_allocation(WaitMode::SpinThenBlock { spin_us: 50 });
}

/// Waits drain the listener after a wake-up and before a poll only when a sample was taken
/// without a drain: whatever mix of looks without a wait (`try_state`), samples already there
/// and samples that arrive while the wait blocks, no wait misses its sample (each is received
/// long before its timeout), and a wait in the drained steady state is not woken for nothing
/// more often than for samples.
#[test]
fn no_wait_misses_a_sample_however_the_last_one_was_taken() {
    let dom = domain("drain");
    let cfg = dom.0.clone();
    let cfg2 = cfg.clone();
    let (go_tx, go_rx) = std::sync::mpsc::channel::<(u64, u64)>();
    let (ready_tx, ready_rx) = std::sync::mpsc::channel::<()>();
    let run = new_run_id();
    // the plant publishes seq after delay_us, on request
    let plant = std::thread::spawn(move || {
        let mut plant = PlantEndpoint::new(&cfg2).unwrap();
        ready_tx.send(()).unwrap();
        while let Ok((seq, delay_us)) = go_rx.recv() {
            std::thread::sleep(Duration::from_micros(delay_us));
            plant.publish_state(&state(run, seq)).unwrap();
        }
    });
    ready_rx.recv().unwrap();
    let mut ctl = ControllerEndpoint::new(&cfg).unwrap();
    assert!(ctl.wait_for_plant(LONG).unwrap());
    let rounds = 300u64;
    let (mut waited, mut received_by_wait) = (0u64, 0u64);
    let wakeups_before = ctl.stats().wakeups;
    for seq in 0..rounds {
        // by turns: a sample that arrives while the wait blocks, one already there when the
        // wait starts, and one taken by a look without a wait (its notification left behind)
        match seq % 3 {
            0 => {
                go_tx.send((seq, 300)).unwrap();
                let t0 = Instant::now();
                let s = expect_received(ctl.wait_state(LONG).unwrap());
                assert!(t0.elapsed() < Duration::from_secs(2), "seq {seq}: {:?}", t0.elapsed());
                assert_eq!(s.seq, seq);
                waited += 1;
                received_by_wait += 1;
            }
            1 => {
                go_tx.send((seq, 0)).unwrap();
                let s = expect_received(ctl.wait_state(LONG).unwrap());
                assert_eq!(s.seq, seq);
                received_by_wait += 1;
            }
            _ => {
                go_tx.send((seq, 0)).unwrap();
                let t0 = Instant::now();
                let s = loop {
                    if let Some(s) = ctl.try_state().unwrap() {
                        break s;
                    }
                    assert!(t0.elapsed() < Duration::from_secs(2), "seq {seq} never arrived");
                    std::thread::yield_now();
                };
                assert_eq!(s.seq, seq);
            }
        }
    }
    drop(go_tx);
    plant.join().unwrap();
    let wakeups = ctl.stats().wakeups - wakeups_before;
    assert_eq!(received_by_wait, rounds - rounds / 3);
    assert!(wakeups <= 2 * received_by_wait, "{wakeups} wake-ups for {received_by_wait} samples received by a wait ({waited} of them blocked)");
}

/// A root iceoryx2 cannot take (not UTF-8, or characters outside its path set) is refused
/// naming `--iceoryx2-root`, where iceoryx2 itself would say "ExceedsMaximumLength".
#[test]
fn a_root_iceoryx2_cannot_take_is_refused_naming_the_option() {
    use std::os::unix::ffi::OsStrExt;
    let odd = std::path::PathBuf::from(std::ffi::OsStr::from_bytes(b"/tmp/i\xff"));
    for root in [odd.as_path(), std::path::Path::new("/tmp/é")] {
        let e = IpcConfig::new("rootchars").unwrap().with_root(Some(root)).unwrap_err();
        assert!(matches!(e, IpcError::Domain(iox_domain::DomainError::RootChars(_))), "{e}");
        assert!(e.to_string().contains("--iceoryx2-root"), "{e}");
    }
    assert!(IpcConfig::new("rootchars").unwrap().with_root(Some(std::path::Path::new("/tmp/ok_root-1.x"))).is_ok());
}

#[test]
fn live_roles_sees_a_live_plant_and_controller_and_not_an_ended_or_observing_one() {
    let dom = domain("live");
    let cfg = dom.0.clone();
    assert_eq!(live_roles(&cfg).unwrap(), LiveRoles::default(), "an unused prefix");
    let segments = || std::fs::read_dir("/dev/shm").unwrap().flatten().filter(|e| e.file_name().to_string_lossy().contains(&cfg.names().unwrap().iceoryx2_prefix)).count();
    assert_eq!(segments(), 0, "the probe of an unused prefix left its management segment");
    let _observer = ObserverEndpoint::new(&cfg).unwrap();
    assert_eq!(live_roles(&cfg).unwrap(), LiveRoles::default(), "an observer holds no role");
    let plant = PlantEndpoint::new(&cfg).unwrap();
    assert_eq!(live_roles(&cfg).unwrap(), LiveRoles { plant: true, controller: false });
    let ctl = ControllerEndpoint::new(&cfg).unwrap();
    assert_eq!(live_roles(&cfg).unwrap(), LiveRoles { plant: true, controller: true });
    drop(plant);
    assert_eq!(live_roles(&cfg).unwrap(), LiveRoles { plant: false, controller: true });
    drop(ctl);
    assert_eq!(live_roles(&cfg).unwrap(), LiveRoles::default());
    // the probe takes no role itself
    let _plant = PlantEndpoint::new(&cfg).unwrap();
    let _ctl = ControllerEndpoint::new(&cfg).unwrap();
}
