//! A second thread for the per-block work of an iteration (`IpmSettings::worker_thread`).
//!
//! Every phase of an iteration loops over the blocks, and the blocks are independent
//! within a phase: a task is one vertex block, or the two small blocks (0 then 1), and it
//! writes only its blocks and its own [`Partial`] (its share of a sum over the blocks). The
//! caller then adds the partials in block order ([`Team::sums`]). A vertex block adds at most
//! one term to each entry of a sum, so `0 + t` is `t`, and the sums are the bits of the
//! blocks adding into one sum one after another, which is what a solve without the worker
//! does (all blocks into partial 0, in order). A term that must be added to a sum that does
//! not start from zero is kept per block instead (`Block::kept`), and added in block order.
//!
//! The worker takes part only in solves whose calling thread runs under a normal policy
//! (SCHED_OTHER): once the worker has claimed a task the caller must wait for it, and a
//! real-time caller (`--fifo-priority`) would then wait for a normal thread that any
//! real-time thread may preempt; a real-time worker spinning could starve the caller or a
//! real-time plant. It is started only when the calling thread may run on two CPUs or more
//! (a controller pinned with `--cpu` solves on one thread), and it inherits that thread's
//! policy and CPUs.
//!
//! The worker spins while a solve is under way (a phase's tasks take 1-10 us: waking a
//! sleeping thread would cost more than the task) and parks between solves. Tasks are
//! claimed one at a time from a single atomic word (generation, and the range of unclaimed
//! tasks), the calling thread from the front and the worker from the back: a worker that is
//! descheduled or not yet awake only means that the caller does the tasks it has not
//! claimed.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, AtomicPtr, AtomicU64, AtomicUsize, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;

use super::blocks::Block;
use super::NV;

/// One block's share of the sums a phase forms over the blocks.
#[derive(Clone)]
pub(super) struct Partial {
    pub(super) h: [f64; NV * NV],
    pub(super) v: [f64; NV],
    pub(super) v2: [f64; NV],
    pub(super) s: [f64; 4],
}

impl Partial {
    pub(super) fn new() -> Partial {
        Partial { h: [0.0; NV * NV], v: [0.0; NV], v2: [0.0; NV], s: [0.0; 4] }
    }

    /// Zeroes the sums (`h` too when `with_h`: it is 5 KB, and only the Schur assembly uses it).
    fn clear(&mut self, with_h: bool) {
        if with_h {
            self.h = [0.0; NV * NV];
        }
        self.v = [0.0; NV];
        self.v2 = [0.0; NV];
        self.s = [0.0; 4];
    }
}

/// to += from, element by element.
#[inline(always)]
pub(super) fn add_to<const L: usize>(to: &mut [f64; L], from: &[f64; L]) {
    for (t, f) in to.iter_mut().zip(from) {
        *t += f;
    }
}

/// The claim word: generation in bits 32..64; the unclaimed tasks are front..back, front in
/// bits 16..32, back in 0..16.
fn claim_word(generation: u64, front: usize, back: usize) -> u64 {
    (generation << 32) | ((front as u64) << 16) | back as u64
}

/// Which end of the unclaimed tasks a thread takes from: the caller from the front, the
/// worker from the back, so that each keeps the same blocks (and their data in its cache)
/// from phase to phase while both keep up.
#[derive(Clone, Copy)]
enum End {
    Front,
    Back,
}

/// Keeps a hot atomic on its own cache line (the claim word and the done count are written
/// by different threads).
#[repr(align(64))]
struct Line<T>(T);

struct Shared {
    claim: Line<AtomicU64>,
    /// Tasks the worker finished in the current generation.
    done: Line<AtomicUsize>,
    /// Address of the caller's `&dyn Fn(usize)` for the current generation (valid while a
    /// claimed task of it is unfinished: the caller waits for all of them).
    job: AtomicPtr<Job<'static>>,
    awake: AtomicBool,
    stop: AtomicBool,
    panicked: AtomicBool,
}

type Job<'a> = &'a (dyn Fn(usize) + Sync);

impl Shared {
    /// An unclaimed task of the generation in the word from `end`, if any.
    fn try_claim(&self, end: End) -> Option<usize> {
        let claim = &self.claim.0;
        let mut c = claim.load(Ordering::Acquire);
        loop {
            let (front, back) = (((c >> 16) & 0xffff) as usize, (c & 0xffff) as usize);
            if front >= back {
                return None;
            }
            let (task, claimed) = match end {
                End::Front => (front, c + (1 << 16)),
                End::Back => (back - 1, c - 1),
            };
            match claim.compare_exchange_weak(c, claimed, Ordering::AcqRel, Ordering::Acquire) {
                Ok(_) => return Some(task),
                Err(now) => c = now,
            }
        }
    }

    fn work(&self) {
        while !self.stop.load(Ordering::Acquire) {
            if !self.awake.load(Ordering::Acquire) {
                std::thread::park();
                continue;
            }
            match self.try_claim(End::Back) {
                Some(task) => {
                    // SAFETY: a claimed, unfinished task keeps the caller inside `run`, whose
                    // stack holds the job (see `job`); it was stored before the claim word
                    // that made this task claimable (release, acquired by the claim).
                    let job: Job = unsafe { *self.job.load(Ordering::Acquire) };
                    let outcome = catch_unwind(AssertUnwindSafe(|| job(task)));
                    if outcome.is_err() {
                        self.panicked.store(true, Ordering::Release);
                    }
                    self.done.0.fetch_add(1, Ordering::Release);
                    // (a panic payload is dropped only after the task is counted as done)
                    drop(outcome);
                }
                None => std::hint::spin_loop(),
            }
        }
    }
}

struct Worker {
    shared: Arc<Shared>,
    thread: Option<JoinHandle<()>>,
}

/// The calling thread and, when enabled, one worker.
#[derive(Default)]
pub(super) struct Team {
    worker: Option<Worker>,
    /// No worker can be started (one CPU allowed, or the spawn failed): do not try again.
    single: bool,
    /// The worker shares this solve's tasks (see `begin_solve`).
    active: bool,
    generation: u64,
}

/// Whether the calling thread runs under a normal (not real-time) scheduling policy.
fn normal_policy() -> bool {
    // SAFETY: plain system call on the calling thread (pid 0).
    let policy = unsafe { libc::sched_getscheduler(0) } & !libc::SCHED_RESET_ON_FORK;
    matches!(policy, libc::SCHED_OTHER | libc::SCHED_BATCH | libc::SCHED_IDLE)
}

/// Sends the worker back to park when a solve ends, also by a panic.
pub(super) struct EndOfSolve(Option<Arc<Shared>>);

impl Drop for EndOfSolve {
    fn drop(&mut self) {
        if let Some(s) = &self.0 {
            s.awake.store(false, Ordering::Release);
        }
    }
}

impl Team {
    /// Begins a solve. With `wanted`, the worker shares its tasks if the calling thread runs
    /// under a normal policy: a real-time caller would have to wait for a normal worker that
    /// a real-time thread preempted, and a real-time worker spinning could starve the
    /// caller or a real-time plant. The worker is started at the first such solve, if the
    /// calling thread may run on two CPUs or more (and inherits its policy and CPUs).
    pub(super) fn begin_solve(&mut self, wanted: bool) -> EndOfSolve {
        self.active = false;
        if !wanted || !normal_policy() {
            return EndOfSolve(None);
        }
        self.start_worker();
        let Some(w) = &self.worker else {
            return EndOfSolve(None);
        };
        self.active = true;
        w.shared.awake.store(true, Ordering::Release);
        if let Some(t) = &w.thread {
            t.thread().unpark();
        }
        EndOfSolve(Some(Arc::clone(&w.shared)))
    }

    fn start_worker(&mut self) {
        if self.worker.is_some() || self.single {
            return;
        }
        // available_parallelism counts the CPUs of the calling thread's affinity mask.
        if std::thread::available_parallelism().map_or(true, |n| n.get() < 2) {
            self.single = true;
            return;
        }
        let shared = Arc::new(Shared {
            claim: Line(AtomicU64::new(0)),
            done: Line(AtomicUsize::new(0)),
            job: AtomicPtr::new(std::ptr::null_mut()),
            awake: AtomicBool::new(false),
            stop: AtomicBool::new(false),
            panicked: AtomicBool::new(false),
        });
        let theirs = Arc::clone(&shared);
        match std::thread::Builder::new().name("ipm-worker".into()).spawn(move || theirs.work()) {
            Ok(thread) => self.worker = Some(Worker { shared, thread: Some(thread) }),
            Err(_) => self.single = true,
        }
    }

    /// The partials holding the sums of the last `for_each_block`, in block order: with the
    /// worker, the small blocks' (partial 0), then each vertex block's (partial 1 is unused);
    /// without it, partial 0 alone, which every block added into in block order.
    pub(super) fn sums<'a>(&self, parts: &'a [Partial]) -> impl Iterator<Item = &'a Partial> {
        let vertex_parts = if self.active { 2 } else { parts.len() };
        parts.iter().take(1).chain(parts.iter().skip(vertex_parts))
    }

    /// Whether the worker shares the current (or the last) solve's tasks.
    pub(super) fn is_active(&self) -> bool {
        self.active
    }

    /// Runs `task(0..count)`, each index exactly once, on this thread and the worker;
    /// returns when all have finished.
    fn run(&mut self, count: usize, task: Job) {
        let w = self.worker.as_ref().expect("an active team has a worker");
        assert!(count < 1 << 16, "task count");
        let s = &*w.shared;
        self.generation += 1;
        let mut job: Job = task;
        s.done.0.store(0, Ordering::Relaxed);
        // The worker reads the job only through a claim of this generation, and `Finish`
        // keeps this frame alive until every claimed task is done.
        s.job.store((&mut job as *mut Job).cast(), Ordering::Relaxed);
        s.claim.0.store(claim_word(self.generation, 0, count), Ordering::Release);
        let mut finish = Finish { shared: s, count, mine: 0 };
        while let Some(t) = s.try_claim(End::Front) {
            finish.mine += 1;
            task(t);
        }
        drop(finish);
        if s.panicked.swap(false, Ordering::AcqRel) {
            panic!("a task on the IPM's worker thread panicked");
        }
    }

    /// Runs `f(block, partial)` for every block, with its task's partial cleared first (see
    /// the module documentation; `with_h`: the Schur complement's too). The small blocks'
    /// task (the smallest) is in the middle of the task list, claimed last by whichever
    /// thread gets there first; the first half of the vertex blocks goes to the caller, the
    /// second half to the worker. Without the worker every block adds into partial 0, in
    /// block order, inline.
    #[inline(always)]
    pub(super) fn for_each_block(&mut self, blocks: &mut [Box<Block>], parts: &mut [Partial], with_h: bool, f: impl Fn(&mut Block, &mut Partial) + Sync) {
        let n = blocks.len();
        assert!(n >= 2 && parts.len() == n, "two small blocks and one partial per block");
        if !self.active {
            // Every block in order into partial 0, as one sum: the same additions in the same
            // order as the tasks' partials summed in block order. Inlined into the caller,
            // and so compiled with its target features (AVX2); a plain loop, since
            // `Iterator::for_each` would call `f` through a closure of its own, not inlined.
            let part = &mut parts[0];
            part.clear(with_h);
            for blk in blocks.iter_mut() {
                f(blk, part);
            }
            return;
        }
        let blocks = Disjoint(blocks.as_mut_ptr());
        let parts = Disjoint(parts.as_mut_ptr());
        let middle = (n - 2) / 2;
        let task = same(#[inline(always)] |t: usize| {
            // SAFETY: `run` runs every t in 0..n - 1 exactly once, and task t touches blocks
            // and partials no other task touches (one vertex block and its partial, or for
            // the middle task blocks 0 and 1 and partial 0), while `for_each_block` holds
            // both slices mutably.
            unsafe {
                if t != middle {
                    let b = if t < middle { 2 + t } else { 1 + t };
                    let part = &mut *parts.at(b);
                    part.clear(with_h);
                    f(&mut **blocks.at(b), part);
                } else {
                    let part = &mut *parts.at(0);
                    part.clear(with_h);
                    f(&mut **blocks.at(0), part);
                    f(&mut **blocks.at(1), part);
                }
            }
        });
        // A task called through `run` is not inlined into the caller's AVX2 copy of the
        // iteration: it is compiled with AVX2 here, chosen as `IpmSolver::run` chooses.
        #[cfg(target_arch = "x86_64")]
        {
            if std::is_x86_feature_detected!("avx2") {
                // SAFETY: the processor supports AVX2 (checked just above).
                let with_avx2 = |t: usize| unsafe { run_with_avx2(&task, t) };
                self.run(n - 1, &with_avx2);
                return;
            }
        }
        self.run(n - 1, &task);
    }
}

/// Its argument (lets a closure bound by `let` carry `#[inline(always)]`).
#[inline(always)]
fn same<F: Fn(usize)>(f: F) -> F {
    f
}

/// `task(t)` compiled with AVX2 (`task` is inlined here).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn run_with_avx2(task: &impl Fn(usize), t: usize) {
    task(t)
}

impl Drop for Team {
    fn drop(&mut self) {
        if let Some(w) = &mut self.worker {
            w.shared.stop.store(true, Ordering::Release);
            if let Some(t) = w.thread.take() {
                t.thread().unpark();
                let _ = t.join();
            }
        }
    }
}

/// Waits, also when a task of the calling thread panics, until no task of the generation
/// is unclaimed or running: the worker may still hold the job, which lives on the caller's
/// stack.
struct Finish<'a> {
    shared: &'a Shared,
    count: usize,
    /// Tasks this thread claimed (counted before it runs them).
    mine: usize,
}

impl Drop for Finish<'_> {
    fn drop(&mut self) {
        while self.shared.try_claim(End::Front).is_some() {
            self.mine += 1;
        }
        while self.mine + self.shared.done.0.load(Ordering::Acquire) < self.count {
            std::hint::spin_loop();
        }
    }
}

/// A slice's base pointer shared by tasks that each touch a different element.
struct Disjoint<T>(*mut T);

// SAFETY: the tasks access disjoint elements (see `for_each_block`); T is Send.
unsafe impl<T: Send> Sync for Disjoint<T> {}

impl<T> Disjoint<T> {
    /// # Safety
    /// `i` is in bounds and no other task accesses element `i`.
    unsafe fn at(&self, i: usize) -> *mut T {
        self.0.add(i)
    }
}
