//! Task-level parallelism: the tasks of a meta-batch, and the tasks of an evaluation, run on
//! worker threads, one task per thread, each running candle single-threaded. For this model
//! size a task's ops are too small to split across cores (candle's intra-op threads spend their
//! time waiting), while tasks are independent: results are collected in task order, so they do
//! not depend on the thread count.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

static TASK_THREADS: AtomicUsize = AtomicUsize::new(1);

/// Reads the thread count from `RAYON_NUM_THREADS` (default: the machine's cores, as candle
/// counts them), makes it the task thread count, and turns candle's own threads off
/// (`RAYON_NUM_THREADS` = `CANDLE_NUM_THREADS` = 1 for the rest of the process). Returns the
/// count. Call at the top of `main`, before any thread starts: it sets environment variables.
pub fn use_task_threads_from_env() -> usize {
    let threads = candle_core::utils::get_num_threads().max(1);
    // Sound: called before the process has started any other thread.
    std::env::set_var("RAYON_NUM_THREADS", "1");
    std::env::set_var("CANDLE_NUM_THREADS", "1");
    set_task_threads(threads);
    threads
}

/// Sets the task thread count (at least 1) without touching candle's; for tests and for
/// library users who manage candle's threads themselves.
pub fn set_task_threads(threads: usize) {
    TASK_THREADS.store(threads.max(1), Ordering::Relaxed);
}

/// How many tasks run at once (1 unless [`use_task_threads_from_env`] said otherwise).
pub fn task_threads() -> usize {
    TASK_THREADS.load(Ordering::Relaxed)
}

/// `f(0), ..., f(n - 1)` on up to [`task_threads`] threads, in index order; the error of the
/// lowest failing index, if any.
pub fn map_tasks<T: Send, E: Send>(n: usize, f: impl Fn(usize) -> Result<T, E> + Sync) -> Result<Vec<T>, E> {
    let threads = task_threads().min(n);
    if threads <= 1 {
        return (0..n).map(f).collect();
    }
    let next = AtomicUsize::new(0);
    let results: Mutex<Vec<Option<Result<T, E>>>> = Mutex::new((0..n).map(|_| None).collect());
    std::thread::scope(|scope| {
        for _ in 0..threads {
            scope.spawn(|| loop {
                let i = next.fetch_add(1, Ordering::Relaxed);
                if i >= n {
                    break;
                }
                let result = f(i);
                results.lock().expect("a task thread panicked")[i] = Some(result);
            });
        }
    });
    results.into_inner().expect("a task thread panicked").into_iter().map(|r| r.expect("every index ran")).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn results_come_in_index_order_and_the_first_error_wins() {
        set_task_threads(3);
        let squares = map_tasks(10, |i| Ok::<_, ()>(i * i)).unwrap();
        assert_eq!(squares, (0..10).map(|i| i * i).collect::<Vec<_>>());
        let failed = map_tasks(10, |i| if i % 4 == 3 { Err(i) } else { Ok(i) });
        assert_eq!(failed, Err(3));
        set_task_threads(1);
    }
}
