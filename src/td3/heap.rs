//! Keep the update's buffers in the heap.
//!
//! An update allocates and frees a few hundred tensors of 10-500 KB. glibc's malloc gives the
//! free top of its heap back to the kernel once it passes its trim threshold (by default twice
//! the mmap threshold, which starts at 128 KB), so every update grew the heap again with `brk`
//! and took a page fault and a page clear on each fresh page: 8 % of a Table 2/3 update's
//! profile was in the kernel's page-fault path, 2.6 % more in `brk` and `munmap`
//! (`perf record` on `cargo bench --bench td3_update`). Fixed thresholds (mmap only above
//! 32 MB, trim only above 1 GB free, grow by 64 MB) keep the pages mapped: the 1-thread update
//! went from 23.9-25.6 to 22.1-22.3 ms amortised and from 36.0-36.5 to 31.4-31.7 ms with the
//! actor every update (two runs each, alternated). The bits do not change: only where the
//! memory comes from.

/// Sets glibc's malloc thresholds once per process (no-op elsewhere). [`super::Td3::new`]
/// calls it; the memory a process keeps is its peak, as PyTorch's caching allocator does.
pub(crate) fn keep_heap() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        static ONCE: std::sync::Once = std::sync::Once::new();
        ONCE.call_once(|| {
            // SAFETY: mallopt only changes malloc's tuning; it takes malloc's own lock.
            unsafe {
                libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
                libc::mallopt(libc::M_TRIM_THRESHOLD, 1 << 30);
                libc::mallopt(libc::M_TOP_PAD, 64 << 20);
            }
        });
    }
}
