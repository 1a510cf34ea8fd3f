//! SIGINT / SIGTERM / SIGHUP to a stop flag, so loops end cleanly with their outputs written.
//!
//! SIGHUP (the terminal or the ssh session went away) stops a run like SIGTERM, unless the
//! process started with it ignored (`nohup`), which is kept. A hung-up terminal fails every
//! write with EIO, and std's `println!` panics on that (this crate's `eprintln!` drops the
//! message instead); so on SIGHUP the standard output and
//! error that were terminals at [`install`] are pointed at /dev/null, and the run ends with its
//! files written and exit 129 instead of a panic. Any other stop signal does the same for a
//! terminal that has hung up (SIGHUP ignored, then the session went away, then SIGTERM).
//!
//! The handler stores to an atomic and writes to an eventfd (both async-signal-safe). It is
//! installed without SA_RESTART, so a blocking wait (ppoll in the IPC layer) returns EINTR and
//! the loop sees the flag at once. A signal that lands between a loop's look at the flag and
//! its poll is no EINTR; the eventfd covers that window: it stays readable once a stop was
//! requested, and a wait that polls it too ([`stop_fd`], the endpoints'
//! `end_waits_on_stop`) returns at once. A second signal while stopping restores the default
//! action, so a stuck process can still be interrupted.

use std::os::fd::RawFd;
use std::sync::atomic::{AtomicBool, AtomicI32, Ordering};

static STOP: AtomicBool = AtomicBool::new(false);
static SIGNAL: AtomicI32 = AtomicI32::new(0);
/// The eventfd made readable by a stop request (-1 until [`install`]).
static STOP_FD: AtomicI32 = AtomicI32::new(-1);
/// A duplicate of a caller's eventfd, written with the stop fd (-1: none; [`also_wake`]).
static ALSO_WAKE_FD: AtomicI32 = AtomicI32::new(-1);
/// /dev/null, opened at [`install`], for the terminals a SIGHUP leaves behind (-1: none).
static DEV_NULL_FD: AtomicI32 = AtomicI32::new(-1);
/// Bit 1 << fd for standard output (1) and error (2) when they were terminals at [`install`].
static TTY_FDS: AtomicI32 = AtomicI32::new(0);

/// Makes [`STOP_FD`] (and [`ALSO_WAKE_FD`]) readable (async-signal-safe: a `write` each;
/// errno is kept).
fn ring_stop_fd() {
    for fd in [STOP_FD.load(Ordering::SeqCst), ALSO_WAKE_FD.load(Ordering::SeqCst)] {
        if fd >= 0 {
            let one: u64 = 1;
            // SAFETY: write(2) on an eventfd with an 8-byte buffer; errno saved and restored,
            // as a handler must not change it under the interrupted code.
            unsafe {
                let errno = *libc::__errno_location();
                let _ = libc::write(fd, (&one as *const u64).cast(), 8);
                *libc::__errno_location() = errno;
            }
        }
    }
}

/// Points the standard output and error that were terminals at /dev/null: all of them on
/// SIGHUP (`all`), else those whose terminal has hung up (an ioctl on one fails with EIO).
/// Async-signal-safe: `ioctl` and `dup2` only, errno kept.
fn leave_hung_up_terminal(all: bool) {
    let null = DEV_NULL_FD.load(Ordering::SeqCst);
    let ttys = TTY_FDS.load(Ordering::SeqCst);
    if null < 0 {
        return;
    }
    // SAFETY: errno read and restored around system calls on our own standard descriptors
    // and /dev/null descriptor; TIOCGPGRP writes one pid_t into `pgrp`.
    unsafe {
        let errno = *libc::__errno_location();
        for fd in [1, 2] {
            if ttys & (1 << fd) == 0 {
                continue;
            }
            let mut pgrp: libc::pid_t = 0;
            let hung_up = libc::ioctl(fd, libc::TIOCGPGRP, &mut pgrp) == -1 && *libc::__errno_location() == libc::EIO;
            if all || hung_up {
                libc::dup2(null, fd);
            }
        }
        *libc::__errno_location() = errno;
    }
}

extern "C" fn on_signal(sig: libc::c_int) {
    leave_hung_up_terminal(sig == libc::SIGHUP);
    if STOP.swap(true, Ordering::SeqCst) {
        // Second signal: fall back to the default action on the next one.
        // SAFETY: signal() is async-signal-safe.
        unsafe {
            libc::signal(sig, libc::SIG_DFL);
        }
    }
    // the first signal names the stop (a terminal's SIGHUP just after a Ctrl-C is no new one)
    let _ = SIGNAL.compare_exchange(0, sig, Ordering::SeqCst, Ordering::SeqCst);
    ring_stop_fd();
}

/// Installs the handler for SIGINT, SIGTERM and (unless ignored) SIGHUP (idempotent), and
/// creates the stop eventfd.
pub fn install() {
    if STOP_FD.load(Ordering::SeqCst) < 0 {
        // SAFETY: eventfd(2) with valid flags; a failure leaves -1 (waits then rely on EINTR).
        let fd = unsafe { libc::eventfd(0, libc::EFD_NONBLOCK | libc::EFD_CLOEXEC) };
        if fd >= 0 && STOP_FD.compare_exchange(-1, fd, Ordering::SeqCst, Ordering::SeqCst).is_err() {
            // SAFETY: our own descriptor, never published.
            unsafe { libc::close(fd) };
        }
        if stop_requested() {
            ring_stop_fd();
        }
        // SAFETY: open(2) of a constant path; isatty(3) on the standard descriptors.
        unsafe {
            let null = libc::open(c"/dev/null".as_ptr(), libc::O_WRONLY | libc::O_CLOEXEC);
            if null >= 0 && DEV_NULL_FD.compare_exchange(-1, null, Ordering::SeqCst, Ordering::SeqCst).is_err() {
                libc::close(null);
            }
            TTY_FDS.store([1, 2].iter().filter(|&&fd| libc::isatty(fd) == 1).fold(0, |bits, fd| bits | (1 << fd)), Ordering::SeqCst);
        }
    }
    for sig in [libc::SIGINT, libc::SIGTERM, libc::SIGHUP] {
        if sig == libc::SIGHUP && ignored(sig) {
            continue; // nohup: the caller asked for the run to outlive the terminal
        }
        // SAFETY: a zeroed sigaction with a valid handler and an empty mask is well formed.
        unsafe {
            let mut action: libc::sigaction = std::mem::zeroed();
            action.sa_sigaction = on_signal as extern "C" fn(libc::c_int) as usize;
            action.sa_flags = 0; // no SA_RESTART: blocking waits return EINTR
            libc::sigemptyset(&mut action.sa_mask);
            libc::sigaction(sig, &action, std::ptr::null_mut());
        }
    }
}

/// Whether `sig`'s disposition is SIG_IGN (inherited over exec, as `nohup` sets it).
fn ignored(sig: libc::c_int) -> bool {
    // SAFETY: sigaction with a null new action only reads the current one.
    unsafe {
        let mut old: libc::sigaction = std::mem::zeroed();
        libc::sigaction(sig, std::ptr::null(), &mut old) == 0 && old.sa_sigaction == libc::SIG_IGN
    }
}

/// Also makes the eventfd `fd` readable on a stop request, for a loop that waits on its own
/// descriptor rather than [`stop_fd`]. The handler writes a duplicate of `fd` that is never
/// closed: once the caller closes its own, a late signal must not write into a file that was
/// opened under the same number meanwhile (a summary being written at exit).
pub fn also_wake(fd: RawFd) {
    // SAFETY: fcntl(F_DUPFD_CLOEXEC) on a descriptor the caller holds open; -1 on failure
    let own = unsafe { libc::fcntl(fd, libc::F_DUPFD_CLOEXEC, 0) };
    if own < 0 {
        return; // the loop's waits still end by EINTR
    }
    // a duplicate made before stays open (never closed, for the reason above)
    ALSO_WAKE_FD.store(own, Ordering::SeqCst);
    if stop_requested() {
        ring_stop_fd();
    }
}

/// True once SIGINT, SIGTERM or SIGHUP arrived.
pub fn stop_requested() -> bool {
    STOP.load(Ordering::SeqCst)
}

/// Long work (an offline run, a campaign, a bench, a replay) ended at its next step because a
/// stop was requested; each command's error takes it by `From` (exit 128 + n, [`exit_code`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("stopped by a signal")]
pub struct Stopped;

/// `Err(Stopped)` once a stop was requested: the check long work makes between its steps.
pub fn unless_stopped() -> Result<(), Stopped> {
    match stop_requested() {
        true => Err(Stopped),
        false => Ok(()),
    }
}

/// For a sink whose errors are `io::Error` (a step sink that writes rows): `Interrupted`.
impl From<Stopped> for std::io::Error {
    fn from(stopped: Stopped) -> std::io::Error {
        std::io::Error::new(std::io::ErrorKind::Interrupted, stopped)
    }
}

/// Waits up to `timeout` or until a stop is requested, whichever comes first; `true`: a stop
/// was requested. It polls [`stop_fd`], so a request that no EINTR reports (a signal taken by
/// another thread, or one that landed just before the wait) ends it too. Before [`install`]
/// there is no descriptor and it just sleeps. Like every poll timeout on Linux, a normal
/// (not real-time) thread's may end up to about a thousandth of `timeout` late.
pub fn wait_for_stop(timeout: std::time::Duration) -> bool {
    if stop_requested() {
        return true;
    }
    let Some(fd) = stop_fd() else {
        std::thread::sleep(timeout);
        return stop_requested();
    };
    let ns = timeout.as_nanos().min(i64::MAX as u128) as u64;
    let ts = shared::contract::timespec_of_ns(ns);
    let mut pfd = libc::pollfd { fd, events: libc::POLLIN, revents: 0 };
    // SAFETY: one valid pollfd, a valid timespec, no signal mask change. Its result is not
    // needed: the flag says whether a stop came (EINTR from another signal is no stop).
    unsafe { libc::ppoll(&mut pfd, 1, &ts, core::ptr::null()) };
    stop_requested()
}

/// The first signal that requested the stop (0 if none).
pub fn stop_signal() -> i32 {
    SIGNAL.load(Ordering::SeqCst)
}

/// The exit code of a process stopped by a signal: 128 + its number (130 for SIGINT, 143 for
/// SIGTERM, 129 for SIGHUP), the shell's convention; 130 when the stop was requested without one.
pub fn exit_code() -> u8 {
    match stop_signal() {
        sig if sig > 0 => (128 + sig).min(255) as u8,
        _ => 130,
    }
}

/// Requests a stop from inside the process (e.g. a fatal condition in another thread).
pub fn request_stop() {
    STOP.store(true, Ordering::SeqCst);
    ring_stop_fd();
}

/// A descriptor that is readable once a stop was requested (by a signal or
/// [`request_stop`]), and stays so; `None` before [`install`]. Poll it beside a wait's own
/// descriptor, so that a request made just before the poll began ends the poll too.
pub fn stop_fd() -> Option<RawFd> {
    let fd = STOP_FD.load(Ordering::SeqCst);
    (fd >= 0).then_some(fd)
}
