//! Parallel maps whose results come back in item order, so that whatever
//! the thread count a caller reduces them in the same order.
//!
//! * `try_par_map`: fallible work items, the frames of an evaluation or a
//!   study. Contract: item `i` runs at most once, on one of up to `jobs`
//!   scoped workers, taken in increasing `i`; after an item fails no new
//!   item starts; the result is every item's value in item order, or the
//!   error of the first failed item in item order (items before it all ran,
//!   as they were taken before it). Which worker ran an item never shows in
//!   the result.
//! * `par_map`, `par_map_mut`, `map_parts`: short phases (a training step's
//!   layers, the chip run's accumulations and updates, the mapping's block
//!   checks), a few hundred per run, on a persistent pool per thread count
//!   (rayon): spawning two threads per phase cost a training run about 6 %
//!   of its CPU time in system time alone (thread stacks mapped and faulted
//!   in afresh). One item per task, so a slow item does not hold up the
//!   others.

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, OnceLock, PoisonError};

use rayon::prelude::*;

use crate::error::Result;

/// `(0..n).map(f).collect::<Result<Vec<_>>>()` on up to `jobs` workers,
/// stopping at the first failure.
pub fn try_par_map<R: Send>(
    jobs: usize,
    n: usize,
    f: impl Fn(usize) -> Result<R> + Sync,
) -> Result<Vec<R>> {
    let jobs = jobs.max(1).min(n.max(1));
    let next = AtomicUsize::new(0);
    let failed = AtomicBool::new(false);
    let slots: Vec<Mutex<Option<Result<R>>>> = (0..n).map(|_| Mutex::new(None)).collect();
    std::thread::scope(|s| {
        for _ in 0..jobs {
            s.spawn(|| {
                while !failed.load(Ordering::Relaxed) {
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    if i >= n {
                        break;
                    }
                    let r = f(i);
                    if r.is_err() {
                        failed.store(true, Ordering::Relaxed);
                    }
                    *slots[i].lock().unwrap_or_else(PoisonError::into_inner) = Some(r);
                }
            });
        }
    });
    let mut out = Vec::with_capacity(n);
    for slot in slots {
        match slot.into_inner().unwrap_or_else(PoisonError::into_inner) {
            Some(Ok(r)) => out.push(r),
            Some(Err(e)) => return Err(e),
            // Not started: an earlier item failed, and its error comes first.
            None => {}
        }
    }
    Ok(out)
}

/// The pool of `threads` workers, built on first use and kept for the
/// process (`None` if it could not be built: then the map runs inline).
fn pool(threads: usize) -> Option<Arc<rayon::ThreadPool>> {
    static POOLS: OnceLock<Mutex<HashMap<usize, Arc<rayon::ThreadPool>>>> = OnceLock::new();
    let mut pools = POOLS
        .get_or_init(Default::default)
        .lock()
        .unwrap_or_else(PoisonError::into_inner);
    if let Some(p) = pools.get(&threads) {
        return Some(Arc::clone(p));
    }
    let p = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .thread_name(|i| format!("worker-{i}"))
        .build()
        .ok()
        .map(Arc::new)?;
    pools.insert(threads, Arc::clone(&p));
    Some(p)
}

/// `(0..n).map(f)` on up to `threads` workers, results in item order.
pub fn par_map<R: Send>(threads: usize, n: usize, f: impl Fn(usize) -> R + Sync + Send) -> Vec<R> {
    map_parts(threads, (0..n).collect(), f)
}

/// `f(i, &mut items[i])` for every item on up to `threads` workers,
/// results in item order (each item is touched by one worker only, so the
/// outcome does not depend on the thread count).
pub fn par_map_mut<T: Send, R: Send>(
    threads: usize,
    items: &mut [T],
    f: impl Fn(usize, &mut T) -> R + Sync + Send,
) -> Vec<R> {
    map_parts(threads, items.iter_mut().enumerate().collect(), |(i, t)| {
        f(i, t)
    })
}

/// `parts.into_iter().map(f)` on up to `threads` workers, results in part
/// order (each part, owned, goes to one worker; one part per task, so a
/// slow part does not hold up the others).
pub fn map_parts<T: Send, R: Send>(
    threads: usize,
    parts: Vec<T>,
    f: impl Fn(T) -> R + Sync + Send,
) -> Vec<R> {
    let threads = threads.max(1);
    if threads == 1 || parts.len() <= 1 {
        return parts.into_iter().map(f).collect();
    }
    match pool(threads) {
        Some(p) => p.install(|| parts.into_par_iter().with_max_len(1).map(f).collect()),
        None => parts.into_iter().map(f).collect(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::error::{Error, Setting};

    #[test]
    fn results_come_in_item_order_on_any_worker_count() {
        for jobs in [1, 2, 7] {
            let v = try_par_map(jobs, 50, |i| Ok(i * i)).unwrap();
            assert_eq!(v, (0..50).map(|i| i * i).collect::<Vec<_>>());
        }
        assert!(try_par_map(4, 0, |_| Ok(())).unwrap().is_empty());
    }

    #[test]
    fn the_first_failure_in_item_order_is_returned_and_stops_new_items() {
        let ran = AtomicUsize::new(0);
        for jobs in [1, 3] {
            ran.store(0, Ordering::Relaxed);
            let e = try_par_map(jobs, 1000, |i| {
                ran.fetch_add(1, Ordering::Relaxed);
                if i == 5 || i == 9 {
                    Err(Error::setting(Setting::Frames, i, "fails"))
                } else {
                    Ok(i)
                }
            })
            .unwrap_err();
            assert!(
                matches!(&e, Error::Setting { value, .. } if value == "5"),
                "{e}"
            );
            // Each worker finishes at most the item it holds.
            assert!(
                ran.load(Ordering::Relaxed) <= 5 + 1 + jobs * 2,
                "jobs {jobs}"
            );
        }
    }

    #[test]
    fn results_come_in_item_order_on_any_thread_count() {
        for threads in [1, 2, 3, 8] {
            let v = par_map(threads, 37, |i| i * i);
            assert_eq!(v, (0..37).map(|i| i * i).collect::<Vec<_>>());
            let owned: Vec<String> = (0..29).map(|i| i.to_string()).collect();
            let lens = map_parts(threads, owned, |s| s.len());
            assert_eq!(
                lens,
                (0..29)
                    .map(|i: usize| i.to_string().len())
                    .collect::<Vec<_>>()
            );
        }
        assert!(par_map(2, 0, |i| i).is_empty());
    }

    #[test]
    fn each_item_is_updated_once() {
        for threads in [1, 2, 5] {
            let mut v: Vec<usize> = (0..23).collect();
            par_map_mut(threads, &mut v, |i, x| *x += 10 * i);
            assert_eq!(v, (0..23).map(|i| 11 * i).collect::<Vec<_>>());
        }
    }

    #[test]
    fn the_pool_is_kept_between_calls() {
        let a = pool(2).expect("a pool of two threads");
        let b = pool(2).expect("a pool of two threads");
        assert!(Arc::ptr_eq(&a, &b));
    }
}
