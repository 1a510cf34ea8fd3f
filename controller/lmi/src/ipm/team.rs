//! A second thread for the per-block work of an iteration (`IpmSettings::worker_thread`).
//!
//! Every phase of an iteration loops over the blocks, and the blocks are independent
//! within a phase: a task is one vertex block, or the two small blocks (0 then 1), and it
//! writes only its blocks and its own [`Partial`] (its share of a sum over the blocks). The
//! sums are then formed in block order on the calling thread ([`in_order`]). A vertex block
//! adds at most one term to each entry of a sum, so `0 + t` is `t` and the sums are the same
//! bits as when the blocks add into one sum one after another: a solve gives the same result
//! with or without the worker, and as before the worker existed.
//!
//! The worker is started only when the calling thread may run on two CPUs or more (a
//! controller pinned to one CPU solves on one thread), and it runs under the normal policy
//! (SCHED_OTHER) even when the caller is real-time: a spinning real-time thread could starve
//! a real-time plant or the caller itself on a shared CPU.
//!
//! The worker spins while a solve is under way (a phase's tasks take 1-10 us: waking a
//! sleeping thread would cost more than the task) and parks between solves. Tasks are
//! claimed one at a time from a single atomic word (generation, and the range of unclaimed
//! tasks), the calling thread from the front and the worker from the back: a worker that is
//! descheduled or not yet awake only means that the caller does its tasks, never that a
//! phase waits for a thread that has not started one.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;

use super::blocks::Block;
use super::{D1, NV};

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

/// Keeps a block's own value for a sum that does not start from zero (which the blocks must
/// then add one by one, in order: [`each_block_value`]): a vertex block's in `s[2]`, block 0's
/// and block 1's (which share partial 0) in `s[2]` and `s[3]`.
#[inline(always)]
pub(super) fn keep_block_value(part: &mut Partial, blk: &Block, v: f64) {
    if !blk.vertex && blk.dim == D1 {
        part.s[3] = v;
    } else {
        part.s[2] = v;
    }
}

/// The values of [`keep_block_value`] in block order.
pub(super) fn each_block_value(parts: &[Partial]) -> impl Iterator<Item = f64> + '_ {
    let small = parts.iter().take(1).flat_map(|p| [p.s[2], p.s[3]]);
    small.chain(parts.iter().skip(2).map(|p| p.s[2]))
}

/// The partials of the tasks in block order: the small blocks' (partial 0), then each
/// vertex block's (partial 1 is unused).
pub(super) fn in_order(parts: &[Partial]) -> impl Iterator<Item = &Partial> {
    parts.iter().take(1).chain(parts.iter().skip(2))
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

struct Shared {
    claim: AtomicU64,
    /// Tasks the worker finished in the current generation.
    done: AtomicUsize,
    /// Address of the caller's `&dyn Fn(usize)` for the current generation (valid while a
    /// claimed task of it is unfinished: the caller waits for all of them).
    job: AtomicUsize,
    awake: AtomicBool,
    stop: AtomicBool,
    panicked: AtomicBool,
}

type Job<'a> = &'a (dyn Fn(usize) + Sync);

impl Shared {
    /// An unclaimed task of the generation in the word from `end`, if any.
    fn try_claim(&self, end: End) -> Option<usize> {
        let mut c = self.claim.load(Ordering::Acquire);
        loop {
            let (front, back) = (((c >> 16) & 0xffff) as usize, (c & 0xffff) as usize);
            if front >= back {
                return None;
            }
            let (task, claimed) = match end {
                End::Front => (front, c + (1 << 16)),
                End::Back => (back - 1, c - 1),
            };
            match self.claim.compare_exchange_weak(c, claimed, Ordering::AcqRel, Ordering::Acquire) {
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
                    let job: Job = unsafe { *(self.job.load(Ordering::Acquire) as *const Job) };
                    if catch_unwind(AssertUnwindSafe(|| job(task))).is_err() {
                        self.panicked.store(true, Ordering::Release);
                    }
                    self.done.fetch_add(1, Ordering::Release);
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
    generation: u64,
}

/// The calling thread under SCHED_OTHER (a thread inherits its creator's policy). If that is
/// refused the worker keeps its creator's policy, whose CPU mask it shares as well.
fn normal_policy() {
    let param = libc::sched_param { sched_priority: 0 };
    // SAFETY: plain system call on the calling thread with a valid parameter.
    unsafe {
        libc::pthread_setschedparam(libc::pthread_self(), libc::SCHED_OTHER, &param);
    }
}

impl Team {
    /// Starts the worker (once), if the calling thread may run on two CPUs or more; a
    /// failure to spawn leaves the team single-threaded too.
    pub(super) fn enable(&mut self) {
        if self.worker.is_some() || self.single {
            return;
        }
        // available_parallelism counts the CPUs of the calling thread's affinity mask.
        if std::thread::available_parallelism().map_or(true, |n| n.get() < 2) {
            self.single = true;
            return;
        }
        let shared = Arc::new(Shared {
            claim: AtomicU64::new(0),
            done: AtomicUsize::new(0),
            job: AtomicUsize::new(0),
            awake: AtomicBool::new(false),
            stop: AtomicBool::new(false),
            panicked: AtomicBool::new(false),
        });
        let theirs = Arc::clone(&shared);
        let work = move || {
            normal_policy();
            theirs.work()
        };
        match std::thread::Builder::new().name("ipm-worker".into()).spawn(work) {
            Ok(thread) => self.worker = Some(Worker { shared, thread: Some(thread) }),
            Err(_) => self.single = true,
        }
    }

    /// Whether a worker thread shares the tasks.
    pub(super) fn has_worker(&self) -> bool {
        self.worker.is_some()
    }

    /// The worker spins from now on (call at the start of a solve).
    pub(super) fn wake(&self) {
        if let Some(w) = &self.worker {
            w.shared.awake.store(true, Ordering::Release);
            if let Some(t) = &w.thread {
                t.thread().unpark();
            }
        }
    }

    /// The worker parks after its current task (call at the end of a solve).
    pub(super) fn rest(&self) {
        if let Some(w) = &self.worker {
            w.shared.awake.store(false, Ordering::Release);
        }
    }

    /// Runs `task(0..count)`, each index exactly once, on this thread and the worker;
    /// returns when all have finished.
    fn run(&mut self, count: usize, task: Job) {
        let Some(w) = &self.worker else {
            (0..count).for_each(task);
            return;
        };
        assert!(count < 1 << 16, "task count");
        let s = &*w.shared;
        self.generation += 1;
        let job: Job = task;
        s.done.store(0, Ordering::Relaxed);
        s.job.store(&job as *const Job as usize, Ordering::Relaxed);
        s.claim.store(claim_word(self.generation, 0, count), Ordering::Release);
        let mut finish = Finish { shared: s, count, mine: 0 };
        while let Some(t) = s.try_claim(End::Front) {
            finish.mine += 1;
            task(t);
        }
        drop(finish);
        if s.panicked.load(Ordering::Acquire) {
            panic!("a task on the IPM's worker thread panicked");
        }
    }

    /// Runs `f(block, partial)` for every block, with its task's partial cleared first (see
    /// the module documentation; `with_h`: the Schur complement's too). The small blocks'
    /// task (the smallest) is in the middle of the task list, claimed last by whichever
    /// thread gets there first; the first half of the vertex blocks goes to the caller, the
    /// second half to the worker.
    pub(super) fn for_each_block(&mut self, blocks: &mut [Box<Block>], parts: &mut [Partial], with_h: bool, f: impl Fn(&mut Block, &mut Partial) + Sync) {
        let n = blocks.len();
        assert!(n >= 2 && parts.len() == n, "two small blocks and one partial per block");
        let blocks = Disjoint(blocks.as_mut_ptr());
        let parts = Disjoint(parts.as_mut_ptr());
        let middle = (n - 2) / 2;
        let task = |t: usize| {
            // SAFETY: `run` calls every t in 0..n - 1 exactly once, and task t touches blocks
            // and partials no other task touches (one vertex block and its partial, or for the
            // middle task blocks 0 and 1 and partial 0), while `for_each_block` holds both
            // slices mutably.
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
        };
        self.run(n - 1, &task);
    }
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
        while self.mine + self.shared.done.load(Ordering::Acquire) < self.count {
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
