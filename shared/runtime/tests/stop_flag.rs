//! A stop request that is no EINTR (the signal landed between the caller's look at the stop
//! flag and the poll) still ends a wait for the peer within one presence slice. Its own test
//! binary: the stop flag is process-wide.

use std::time::{Duration, Instant};

use runtime::ipc::{ControllerEndpoint, IpcError, ScratchDomain};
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
