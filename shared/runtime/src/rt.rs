//! Opt-in real-time setup: CPU pinning, SCHED_FIFO priority and locked memory.
//!
//! Each request that the system refuses is reported; without `--strict-rt` the process says
//! so on stderr and continues (a development machine has no CAP_SYS_NICE), with it the
//! process exits non-zero (a real-time rig must not silently run without its guarantees).
//!
//! Only the thread that runs the loop gets the real-time treatment. Linux threads inherit
//! their creator's policy and CPU mask, so a helper started after [`RtArgs::apply`] (the
//! checkpoint writer, the endpoint's dead-node scanner, the async law's solver) would otherwise
//! run under SCHED_FIFO at the loop's priority on the loop's CPU, where a 50 ms solve or a
//! 400 ms dead-node clean-up cannot be preempted by the loop it serves. Helpers call
//! [`demote_current_thread`] first.

use std::sync::OnceLock;

use thread_priority::{
    set_thread_priority_and_policy, thread_native_id, RealtimeThreadSchedulePolicy, ThreadPriority,
    ThreadSchedulePolicy,
};

/// Why a real-time request could not be checked or carried out.
#[derive(Debug, thiserror::Error)]
pub enum RtError {
    /// A value out of range (bad input), naming its option.
    #[error("{option}: {message}")]
    BadValue { option: &'static str, message: String },
    /// `--strict-rt`, and the system refused requests (each was reported on stderr).
    #[error("{who}: --strict-rt: {refused} real-time request(s) refused")]
    StrictRefused { who: String, refused: usize },
    /// The calling thread's scheduling could not be changed.
    #[error("{what}: {source}")]
    Thread { what: &'static str, source: std::io::Error },
}

/// Real-time options of one process (also in config files as `[rt]` of deploy examples).
#[derive(Debug, Clone, Default, PartialEq, clap::Args)]
pub struct RtArgs {
    /// Pin the process's main thread to this CPU (core_affinity).
    #[arg(long)]
    pub cpu: Option<usize>,
    /// Run the main thread under SCHED_FIFO at this priority (1..=99; needs CAP_SYS_NICE).
    #[arg(long, value_parser = clap::value_parser!(u8).range(1..=99))]
    pub fifo_priority: Option<u8>,
    /// Lock all current and future memory (mlockall; needs CAP_IPC_LOCK or a high RLIMIT_MEMLOCK).
    #[arg(long)]
    pub mlockall: bool,
    /// Exit non-zero when any of the above is refused, instead of warning and continuing.
    #[arg(long)]
    pub strict_rt: bool,
}

/// What was applied, for the run's summary.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct RtReport {
    pub pinned_cpu: Option<usize>,
    pub fifo_priority: Option<u8>,
    pub memory_locked: bool,
    /// Requests the system refused, with the reason.
    pub refused: Vec<String>,
}

impl RtArgs {
    /// The command line over the configuration's `[rt.<process>]` keys: an option given on
    /// the command line wins, a flag is on if either sets it.
    pub fn merged_with(&self, config: &shared::config::RtProcessConfig) -> RtArgs {
        RtArgs {
            cpu: self.cpu.or(config.cpu),
            fifo_priority: self.fifo_priority.or(config.fifo_priority),
            mlockall: self.mlockall || config.mlockall,
            strict_rt: self.strict_rt || config.strict,
        }
    }

    /// Checks the values without touching the system (exit code 2 on error).
    pub fn validate(&self) -> Result<(), RtError> {
        if let Some(p) = self.fifo_priority {
            if !(1..=99).contains(&p) {
                return Err(RtError::BadValue { option: "--fifo-priority", message: format!("{p} must be in 1..=99") });
            }
        }
        if let Some(cpu) = self.cpu {
            let n = core_affinity::get_core_ids().map_or(0, |c| c.len());
            if cpu >= n.max(1) {
                return Err(RtError::BadValue { option: "--cpu", message: format!("{cpu} must be < {} (CPUs available to this process)", n.max(1)) });
            }
        }
        Ok(())
    }

    /// Applies the requests to the calling thread / process. `Err` only with `--strict-rt`.
    pub fn apply(&self, who: &str) -> Result<RtReport, RtError> {
        let mut report = RtReport::default();
        if let Some(cpu) = self.cpu {
            remember_process_cpus();
            let ids = core_affinity::get_core_ids().unwrap_or_default();
            match ids.iter().find(|c| c.id == cpu) {
                Some(id) if core_affinity::set_for_current(*id) => report.pinned_cpu = Some(cpu),
                Some(_) => report.refused.push(format!("pin to CPU {cpu}: sched_setaffinity refused")),
                None => report.refused.push(format!("pin to CPU {cpu}: no such CPU for this process")),
            }
        }
        if let Some(p) = self.fifo_priority {
            let value = p.try_into().map_err(|e| RtError::BadValue { option: "--fifo-priority", message: format!("{p}: {e:?}") })?;
            let result = set_thread_priority_and_policy(
                thread_native_id(),
                ThreadPriority::Crossplatform(value),
                ThreadSchedulePolicy::Realtime(RealtimeThreadSchedulePolicy::Fifo),
            );
            match result {
                Ok(()) => report.fifo_priority = Some(p),
                Err(e) => report.refused.push(format!("SCHED_FIFO priority {p}: {e:?} (needs CAP_SYS_NICE or RLIMIT_RTPRIO)")),
            }
        }
        if self.mlockall {
            // SAFETY: mlockall has no memory-safety preconditions.
            let rc = unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) };
            if rc == 0 {
                report.memory_locked = true;
            } else {
                let err = std::io::Error::last_os_error();
                report.refused.push(format!("mlockall: {err} (needs CAP_IPC_LOCK or RLIMIT_MEMLOCK)"));
            }
        }
        for r in &report.refused {
            eprintln!("{who}: real-time setup refused: {r}");
        }
        if self.strict_rt && !report.refused.is_empty() {
            return Err(RtError::StrictRefused { who: who.to_string(), refused: report.refused.len() });
        }
        Ok(report)
    }
}

/// The CPU mask the process had before [`RtArgs::apply`] pinned a thread (helpers go back to it).
static PROCESS_CPUS: OnceLock<libc::cpu_set_t> = OnceLock::new();

fn remember_process_cpus() {
    // SAFETY: cpu_set_t is plain data; sched_getaffinity fills it for the calling thread.
    let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    if unsafe { libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut set) } == 0 {
        let _ = PROCESS_CPUS.set(set);
    }
}

/// Puts the calling thread back to ordinary scheduling: SCHED_OTHER when it inherited a
/// real-time policy, and the process's CPUs from before any pinning. Lowering one's own
/// priority and widening to the process's own mask need no privilege; a failure is returned
/// for the caller to report, never fatal.
pub fn demote_current_thread() -> Result<(), RtError> {
    // SAFETY: plain libc calls on the calling thread (id 0) with valid, initialised arguments.
    unsafe {
        let policy = libc::sched_getscheduler(0);
        if policy == libc::SCHED_FIFO || policy == libc::SCHED_RR {
            let param = libc::sched_param { sched_priority: 0 };
            if libc::sched_setscheduler(0, libc::SCHED_OTHER, &param) != 0 {
                return Err(RtError::Thread { what: "back to SCHED_OTHER", source: std::io::Error::last_os_error() });
            }
        }
        if let Some(set) = PROCESS_CPUS.get() {
            if libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), set) != 0 {
                return Err(RtError::Thread { what: "back to the process's CPUs", source: std::io::Error::last_os_error() });
            }
        }
    }
    Ok(())
}

/// Lowers the calling thread to nice 19 (SCHED_OTHER): it still runs on a busy machine, but
/// yields to ordinary threads, whose wake-ups preempt it. For an observer's work that must not
/// disturb the loop (the recorder's writer). Lowering needs no privilege.
pub fn lower_current_thread_priority() -> Result<(), RtError> {
    // SAFETY: plain libc calls on the calling thread's own id.
    let rc = unsafe { libc::setpriority(libc::PRIO_PROCESS, libc::gettid() as libc::id_t, 19) };
    if rc != 0 {
        return Err(RtError::Thread { what: "nice 19", source: std::io::Error::last_os_error() });
    }
    Ok(())
}

/// The calling thread's (scheduling policy, number of CPUs it may run on).
pub fn current_thread_scheduling() -> (i32, usize) {
    // SAFETY: as in demote_current_thread.
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut set);
        (libc::sched_getscheduler(0), libc::CPU_COUNT(&set) as usize)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn validation_names_the_option_and_bound() {
        let bad = RtArgs { fifo_priority: Some(0), ..Default::default() };
        assert!(bad.validate().unwrap_err().to_string().starts_with("--fifo-priority: 0 "));
        let bad = RtArgs { cpu: Some(10_000), ..Default::default() };
        assert!(bad.validate().unwrap_err().to_string().starts_with("--cpu: 10000 "));
        assert!(RtArgs::default().validate().is_ok());
    }

    #[test]
    fn command_line_overrides_configuration() {
        let config = shared::config::RtProcessConfig { cpu: Some(0), fifo_priority: Some(50), mlockall: true, strict: false };
        let cli = RtArgs { fifo_priority: Some(70), ..Default::default() };
        let m = cli.merged_with(&config);
        assert_eq!((m.cpu, m.fifo_priority, m.mlockall, m.strict_rt), (Some(0), Some(70), true, false));
    }

    #[test]
    fn nothing_requested_nothing_refused() {
        let report = RtArgs::default().apply("test").unwrap();
        assert_eq!(report, RtReport::default());
    }

    /// A helper started by a pinned (and, where permitted, SCHED_FIFO) thread inherits both;
    /// after demote_current_thread it runs under SCHED_OTHER on the process's CPUs again.
    #[test]
    fn a_demoted_helper_leaves_the_loop_threads_cpu_and_priority() {
        let (_, all_cpus) = current_thread_scheduling();
        let cpu = core_affinity::get_core_ids().unwrap()[0].id;
        let (report, inherited, demoted) = std::thread::spawn(move || {
            let report = RtArgs { cpu: Some(cpu), fifo_priority: Some(5), ..Default::default() }.apply("test").unwrap();
            let inherited = std::thread::spawn(current_thread_scheduling).join().unwrap();
            let demoted = std::thread::spawn(|| {
                demote_current_thread().unwrap();
                current_thread_scheduling()
            })
            .join()
            .unwrap();
            (report, inherited, demoted)
        })
        .join()
        .unwrap();
        assert_eq!(report.pinned_cpu, Some(cpu));
        assert_eq!(inherited.1, 1, "a new thread inherits the pinning");
        if report.fifo_priority.is_some() {
            assert_eq!(inherited.0, libc::SCHED_FIFO, "a new thread inherits SCHED_FIFO");
        }
        assert_eq!(demoted, (libc::SCHED_OTHER, all_cpus));
    }

    #[test]
    fn pinning_to_an_available_cpu_works() {
        let cpu = core_affinity::get_core_ids().unwrap()[0].id;
        // Run in a scratch thread so the test harness's threads keep their affinity.
        let report = std::thread::spawn(move || RtArgs { cpu: Some(cpu), ..Default::default() }.apply("test").unwrap())
            .join()
            .unwrap();
        assert_eq!(report.pinned_cpu, Some(cpu));
    }
}
