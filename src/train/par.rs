//! A deterministic parallel map on a persistent pool: item `i` is computed
//! by some worker, but the results come back in item order, so whatever the
//! thread count the caller reduces them in the same order.
//!
//! A training step runs a few hundred short parallel phases (every layer's
//! conv, BatchNorm sums and element-wise passes, forward and backward), so
//! the workers are spawned once per thread count and kept (a rayon pool)
//! rather than spawned per phase: spawning two threads per phase cost about
//! 6 % of the CPU time of a 2-thread run in system time alone (thread
//! stacks mapped and faulted in afresh).

use std::collections::HashMap;
use std::sync::{Arc, Mutex, OnceLock, PoisonError};

use rayon::prelude::*;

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
        .thread_name(|i| format!("train-{i}"))
        .build()
        .ok()
        .map(Arc::new)?;
    pools.insert(threads, Arc::clone(&p));
    Some(p)
}

/// `(0..n).map(f)` on up to `threads` workers, results in item order.
pub fn par_map<R: Send>(threads: usize, n: usize, f: impl Fn(usize) -> R + Sync + Send) -> Vec<R> {
    let threads = threads.max(1);
    if threads == 1 || n <= 1 {
        return (0..n).map(f).collect();
    }
    match pool(threads) {
        // One item per task, so a slow sample does not hold up the others.
        Some(p) => p.install(|| (0..n).into_par_iter().with_max_len(1).map(f).collect()),
        None => (0..n).map(f).collect(),
    }
}

/// `f(i, &mut items[i])` for every item on up to `threads` workers,
/// results in item order (each item is touched by one worker only, so the
/// outcome does not depend on the thread count).
pub fn par_map_mut<T: Send, R: Send>(
    threads: usize,
    items: &mut [T],
    f: impl Fn(usize, &mut T) -> R + Sync + Send,
) -> Vec<R> {
    let threads = threads.max(1);
    if threads == 1 || items.len() <= 1 {
        return items.iter_mut().enumerate().map(|(i, t)| f(i, t)).collect();
    }
    match pool(threads) {
        Some(p) => p.install(|| {
            items
                .par_iter_mut()
                .with_max_len(1)
                .enumerate()
                .map(|(i, t)| f(i, t))
                .collect()
        }),
        None => items.iter_mut().enumerate().map(|(i, t)| f(i, t)).collect(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn results_come_in_item_order_on_any_thread_count() {
        for threads in [1, 2, 3, 8] {
            let v = par_map(threads, 37, |i| i * i);
            assert_eq!(v, (0..37).map(|i| i * i).collect::<Vec<_>>());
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
