//! The thread count of the maths (`[pipeline] threads`): each process sets it once
//! ([`set_threads`]). Only work whose result does not depend on the thread count is split, each
//! part computed by the same code as on one thread and written to its own place (the dynamics
//! prior's EM over its clusters), so every number is the same with 1 thread or n (a test
//! compares the bits).

use std::sync::atomic::{AtomicUsize, Ordering};

static THREADS: AtomicUsize = AtomicUsize::new(1);

static POOL: std::sync::OnceLock<rayon::ThreadPool> = std::sync::OnceLock::new();

/// Sets the thread count (at least 1) for every later parallel section.
pub fn set_threads(n: usize) {
    THREADS.store(n.max(1), Ordering::Relaxed);
}

/// The pool parallel sections run on: [`threads`] threads, made on first use (a later
/// [`set_threads`] with a higher count still splits the work that far, on these threads).
pub(crate) fn pool() -> &'static rayon::ThreadPool {
    POOL.get_or_init(|| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads())
            .thread_name(|i| format!("smtgps-maths-{i}"))
            .build()
            .unwrap_or_else(|_| {
                // No thread could be started: one thread (the results are the same).
                rayon::ThreadPoolBuilder::new()
                    .num_threads(1)
                    .build()
                    .expect("a one-thread pool")
            })
    })
}

/// The thread count.
pub fn threads() -> usize {
    THREADS.load(Ordering::Relaxed)
}

/// Multiply-adds below which a part is not worth a task of its own (a task costs a few µs).
const MIN_PART_WORK: usize = 1 << 20;

/// Whether `parts` independent parts of about `work` multiply-adds each are split over the
/// threads: more than one thread and part, and parts large enough to pay for their task.
pub fn worth_splitting(parts: usize, work: usize) -> bool {
    threads() > 1 && parts > 1 && work >= MIN_PART_WORK
}
