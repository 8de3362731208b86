//! Fallible work items run in parallel with results in item order: the
//! frames of an evaluation or a study. Contract: item `i` runs at most once,
//! on one of up to `jobs` scoped workers, taken in increasing `i`; after an
//! item fails no new item starts; the result is every item's value in item
//! order, or the error of the first failed item in item order (items before
//! it all ran, as they were taken before it). Which worker ran an item never
//! shows in the result.

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Mutex, PoisonError};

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
}
