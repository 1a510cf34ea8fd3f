//! A stop request that is no EINTR (the signal landed between the caller's look at the stop
//! flag and the poll) still ends a wait: a wait for the peer within one presence slice, and a
//! wait for a state (its spin window too) at once on an endpoint with `end_waits_on_stop`.
//! Its own test binary: the stop flag is process-wide (every test sets it; none needs it
//! clear).

use std::time::{Duration, Instant};

use runtime::ipc::{ControllerEndpoint, IpcError, ScratchDomain, WaitMode, WaitResult};
use runtime::signals;

#[test]
fn a_stop_requested_before_the_poll_ends_the_wait_for_a_plant() {
    let prefix = testkit::unique_prefix("stopflag");
    let domain = ScratchDomain::new(&prefix);
    let mut ctl = ControllerEndpoint::new(&domain.0).unwrap();
    // the flag is set, no signal interrupts the poll: as when SIGTERM came just before it
    signals::request_stop();
    let t0 = Instant::now();
    let r = ctl.wait_for_plant(Duration::from_secs(30));
    assert!(matches!(r, Err(IpcError::Interrupted)), "{r:?}");
    assert!(t0.elapsed() < Duration::from_secs(5), "the wait took {:?}", t0.elapsed());
}

#[test]
fn a_stop_requested_before_the_poll_ends_the_wait_for_a_state_when_asked_to() {
    let prefix = testkit::unique_prefix("stopstate");
    let domain = ScratchDomain::new(&prefix);
    let mut ctl = ControllerEndpoint::new(&domain.0).unwrap();
    signals::install();
    let fd = signals::stop_fd().expect("install creates the stop descriptor");
    // off (the default): the stop request does not end a wait for a state, whose timeout is
    // what ends it (short here)
    signals::request_stop();
    let t0 = Instant::now();
    let r = ctl.wait_state(Duration::from_millis(300)).unwrap();
    assert!(!matches!(r, WaitResult::Interrupted), "{r:?}");
    assert!(t0.elapsed() >= Duration::from_millis(300), "ended after {:?}", t0.elapsed());
    // on: the request made before the wait ends it at once, and again for the next wait (a
    // level); the descriptor stays readable
    ctl.end_waits_on_stop(true);
    for _ in 0..2 {
        let t0 = Instant::now();
        let r = ctl.wait_state(Duration::from_secs(30)).unwrap();
        assert!(matches!(r, WaitResult::Interrupted), "{r:?}");
        assert!(t0.elapsed() < Duration::from_secs(5), "the wait took {:?}", t0.elapsed());
    }
    let mut pfd = libc::pollfd { fd, events: libc::POLLIN, revents: 0 };
    assert_eq!(unsafe { libc::poll(&mut pfd, 1, 0) }, 1, "the stop descriptor is readable");
}

#[test]
fn a_stop_ends_a_long_spin_window_when_asked_to() {
    let prefix = testkit::unique_prefix("stopspin");
    let mut domain = ScratchDomain::new(&prefix);
    // the longest window the binaries accept (--spin-us 1000000)
    domain.0.wait = WaitMode::SpinThenBlock { spin_us: 1_000_000 };
    let mut ctl = ControllerEndpoint::new(&domain.0).unwrap();
    signals::install();
    signals::request_stop();
    ctl.end_waits_on_stop(true);
    let t0 = Instant::now();
    let r = ctl.wait_state(Duration::from_secs(30)).unwrap();
    assert!(matches!(r, WaitResult::Interrupted), "{r:?}");
    assert!(t0.elapsed() < Duration::from_millis(500), "the spin went on for {:?}", t0.elapsed());
}

/// A loop's own eventfd given to `also_wake` is made readable by a stop request; once the loop
/// has closed it and a file took its number (a summary written at exit), a late stop request
/// writes nothing into that file.
#[test]
fn a_stop_never_writes_into_a_file_that_took_a_closed_wake_fd_number() {
    use std::os::fd::AsRawFd;
    signals::install();
    // SAFETY: eventfd(2) with valid flags; the descriptor is ours until closed below
    let wake = unsafe { libc::eventfd(0, libc::EFD_NONBLOCK | libc::EFD_CLOEXEC) };
    assert!(wake >= 0);
    signals::also_wake(wake);
    signals::request_stop();
    let mut count = 0u64;
    // SAFETY: an 8-byte read from our own eventfd into a u64
    assert_eq!(unsafe { libc::read(wake, (&mut count as *mut u64).cast(), 8) }, 8, "the stop did not wake the loop's eventfd");
    assert!(count > 0);
    let dir = testkit::TempDir::new("wakefd");
    let file = std::fs::File::create(dir.join("summary.json")).unwrap();
    // the eventfd closed and the file under its number, as the next open would get it; in one
    // step (dup2 closes the eventfd), so that no other test's thread can take the number
    // between (one closed it under iceoryx2's directory stream before)
    // SAFETY: dup2 of our own open file onto our own descriptor
    assert_eq!(unsafe { libc::dup2(file.as_raw_fd(), wake) }, wake);
    signals::request_stop();
    // SAFETY: closing the duplicate we made
    unsafe { libc::close(wake) };
    assert_eq!(std::fs::metadata(dir.join("summary.json")).unwrap().len(), 0, "a stop wrote into the file");
}
