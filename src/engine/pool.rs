//! A persistent worker pool for one run: `threads - 1` workers are spawned
//! once, live for the whole run, and execute every parallel phase
//! (delivery + neuron update of one population) handed to them through
//! crossbeam channels; the calling thread works too.
//!
//! Contract of `Pool::map(n, f)`: calls `f(i)` exactly once for every
//! `i < n`, on some thread, and returns the results indexed by `i`. Tasks are
//! claimed from an atomic counter, so a slow task does not hold up the
//! others. The results, and therefore everything the engine computes, do not
//! depend on which thread ran which task. A panic in a task is re-raised on
//! the calling thread after every worker has stopped working on the phase.

use std::panic::{catch_unwind, resume_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};

use crossbeam::channel::{unbounded, Receiver, Sender};

type Job<'env> = Arc<dyn Fn() + Send + Sync + 'env>;
type Done = std::thread::Result<()>;

/// Workers of one run.
pub struct Pool<'env> {
    jobs: Vec<Sender<Job<'env>>>,
    done: Receiver<Done>,
}

/// Runs `body` with a pool of `threads` threads (the caller included).
pub fn with_pool<'env, R>(threads: usize, body: impl FnOnce(&Pool<'env>) -> R) -> R {
    std::thread::scope(|scope| {
        let (done_tx, done) = unbounded::<Done>();
        let mut jobs = Vec::new();
        for _ in 1..threads.max(1) {
            let (tx, rx) = unbounded::<Job<'env>>();
            let done_tx = done_tx.clone();
            scope.spawn(move || {
                for job in rx {
                    let r = catch_unwind(AssertUnwindSafe(|| job()));
                    // Release the phase before reporting, so the caller can take its results.
                    drop(job);
                    if done_tx.send(r).is_err() {
                        break;
                    }
                }
            });
            jobs.push(tx);
        }
        let pool = Pool { jobs, done };
        // Dropping the pool closes the job channels, which ends the workers.
        body(&pool)
    })
}

impl<'env> Pool<'env> {
    /// Threads working on a phase, the caller included.
    pub fn threads(&self) -> usize {
        self.jobs.len() + 1
    }

    /// `f(0..n)` over the pool; results in index order.
    pub fn map<R, F>(&self, n: usize, f: F) -> Vec<R>
    where
        R: Send + 'env,
        F: Fn(usize) -> R + Send + Sync + 'env,
    {
        if n <= 1 || self.jobs.is_empty() {
            return (0..n).map(f).collect();
        }
        struct Phase<R, F> {
            next: AtomicUsize,
            n: usize,
            f: F,
            out: Vec<Mutex<Option<R>>>,
        }
        let phase = Arc::new(Phase {
            next: AtomicUsize::new(0),
            n,
            f,
            out: (0..n).map(|_| Mutex::new(None)).collect(),
        });
        let work = {
            let phase = Arc::clone(&phase);
            move || loop {
                let i = phase.next.fetch_add(1, Ordering::Relaxed);
                if i >= phase.n {
                    break;
                }
                let r = (phase.f)(i);
                *phase.out[i].lock().unwrap_or_else(|e| e.into_inner()) = Some(r);
            }
        };
        let job: Job<'env> = Arc::new(work);
        let helpers = self.jobs.len().min(n - 1);
        let mut sent = 0;
        for tx in &self.jobs[..helpers] {
            if tx.send(Arc::clone(&job)).is_ok() {
                sent += 1;
            }
        }
        let mine = catch_unwind(AssertUnwindSafe(|| job()));
        let mut panic = mine.err();
        for _ in 0..sent {
            match self.done.recv() {
                Ok(Ok(())) => {}
                Ok(Err(p)) => panic = panic.or(Some(p)),
                Err(_) => break,
            }
        }
        if let Some(p) = panic {
            resume_unwind(p);
        }
        drop(job);
        let phase = Arc::try_unwrap(phase)
            .unwrap_or_else(|_| unreachable!("every worker finished the phase"));
        phase
            .out
            .into_iter()
            .map(|m| {
                m.into_inner()
                    .unwrap_or_else(|e| e.into_inner())
                    .expect("every task ran")
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_task_runs_once_in_index_order() {
        for threads in [1, 2, 3, 8] {
            let data: Vec<u64> = (0..1000).collect();
            let got = with_pool(threads, |pool| {
                let d = &data;
                let a = pool.map(257, move |i| d[i] * 2);
                let b = pool.map(3, move |i| d[i] + 1);
                (a, b)
            });
            assert_eq!(got.0, (0..257).map(|i| i * 2).collect::<Vec<u64>>());
            assert_eq!(got.1, vec![1, 2, 3]);
        }
    }

    #[test]
    fn workers_persist_across_phases() {
        use std::collections::HashSet;
        let ids = with_pool(2, |pool| {
            let mut seen = HashSet::new();
            for _ in 0..20 {
                for id in pool.map(64, |_| {
                    std::thread::sleep(std::time::Duration::from_micros(50));
                    std::thread::current().id()
                }) {
                    seen.insert(id);
                }
            }
            seen
        });
        // The caller and one persistent worker, never a fresh thread per phase.
        assert!(ids.len() <= 2, "{} distinct threads", ids.len());
    }

    #[test]
    fn two_threads_work_on_one_phase_at_once() {
        use std::sync::atomic::AtomicUsize;
        use std::time::{Duration, Instant};
        // Each task waits until both are running: this can only succeed if
        // the caller and the worker run tasks concurrently.
        let running = AtomicUsize::new(0);
        let met = with_pool(2, |pool| {
            let running = &running;
            pool.map(2, move |_| {
                running.fetch_add(1, Ordering::SeqCst);
                let start = Instant::now();
                while running.load(Ordering::SeqCst) < 2 {
                    if start.elapsed() > Duration::from_secs(20) {
                        return false;
                    }
                    std::thread::yield_now();
                }
                true
            })
        });
        assert_eq!(met, [true, true]);
    }

    #[test]
    fn a_panicking_task_reaches_the_caller() {
        let r = std::panic::catch_unwind(|| {
            with_pool(2, |pool| {
                pool.map(16, |i| {
                    if i == 7 {
                        panic!("task 7");
                    }
                    i
                })
            })
        });
        assert!(r.is_err());
    }
}
