//! Large zeroed buffers for engine state.
//!
//! A wide-model run holds about 0.8 GB of accumulators and membranes that
//! are touched sparsely; with 4 KiB pages the first touches cost hundreds of
//! thousands of page faults, which serialise across worker threads. On Linux
//! the buffers ask for transparent huge pages instead.

/// A zeroed vector of `n` values, backed by huge pages where the OS allows.
pub fn zeroed<T: Copy + Default>(n: usize) -> Vec<T> {
    let v = vec![T::default(); n];
    advise_huge(&v);
    v
}

#[cfg(target_os = "linux")]
fn advise_huge<T>(v: &[T]) {
    const HUGE: usize = 2 << 20;
    let bytes = std::mem::size_of_val(v);
    if bytes < 4 * HUGE {
        return;
    }
    let start = v.as_ptr() as usize;
    let aligned = (start + HUGE - 1) & !(HUGE - 1);
    let end = (start + bytes) & !(HUGE - 1);
    if end > aligned {
        // SAFETY: the range lies inside the vector's allocation; MADV_HUGEPAGE
        // only changes how the kernel backs untouched pages, never contents.
        unsafe {
            libc::madvise(
                aligned as *mut libc::c_void,
                end - aligned,
                libc::MADV_HUGEPAGE,
            );
        }
    }
}

#[cfg(not(target_os = "linux"))]
fn advise_huge<T>(_v: &[T]) {}
