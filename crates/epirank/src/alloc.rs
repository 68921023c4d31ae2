//! glibc's allocator, set up for libtorch's CPU tensors.
//!
//! libtorch allocates every activation and gradient buffer with
//! `posix_memalign`. glibc serves a request above its mmap threshold
//! (128 KiB, rising adaptively to at most 32 MiB) with a fresh `mmap` and
//! gives it back with `munmap` on free, so every training step faults all
//! pages of its large buffers in again, each zeroed by the kernel. On the
//! 2-core VMs this project runs on, that fault path is most of a backbone
//! training step (README, "Performance": `benches/alloc_probe.py`).
//! With no mmap'd chunks and no trimming, freed buffers stay in the heap
//! and the next step reuses them. The cost: the process keeps its peak
//! heap until it exits, which for these commands is their working set.
//! (Off the main thread glibc still maps buffers above 64 MiB, the most a
//! thread arena's heap holds; the training loops allocate on the main one.)
//!
//! `EPIRANK_MALLOC=glibc` keeps glibc's defaults, and so does any
//! `glibc.malloc.*` setting in `GLIBC_TUNABLES` (the user's choice wins).

/// Whether the environment asks to keep glibc's defaults.
fn keeps_defaults(epirank_malloc: Option<&str>, glibc_tunables: Option<&str>) -> bool {
    epirank_malloc.is_some_and(|v| v.eq_ignore_ascii_case("glibc"))
        || glibc_tunables.is_some_and(|t| t.contains("glibc.malloc."))
}

/// Sets the allocator up for libtorch, unless the environment keeps glibc's
/// defaults; call first thing in `main`, before any thread starts.
/// (`scripts/test.sh` gives the test binaries the same setting through
/// `GLIBC_TUNABLES`.)
pub fn tune() {
    let keep = keeps_defaults(
        std::env::var("EPIRANK_MALLOC").ok().as_deref(),
        std::env::var("GLIBC_TUNABLES").ok().as_deref(),
    );
    if !keep {
        apply();
    }
}

/// Heap only: `M_MMAP_MAX` 0, `M_TRIM_THRESHOLD` at its maximum; whether
/// glibc took both.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
fn apply() -> bool {
    // SAFETY: mallopt only changes glibc's allocation policy; it is called
    // before other threads exist, and both values are in range.
    unsafe {
        libc::mallopt(libc::M_MMAP_MAX, 0) == 1
            && libc::mallopt(libc::M_TRIM_THRESHOLD, libc::c_int::MAX) == 1
    }
}

/// Not glibc: nothing to set.
#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
fn apply() -> bool {
    false
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_environment_can_keep_glibcs_defaults() {
        assert!(!keeps_defaults(None, None));
        assert!(keeps_defaults(Some("glibc"), None));
        assert!(!keeps_defaults(Some("heap"), None));
        assert!(keeps_defaults(None, Some("glibc.malloc.hugetlb=1")));
        assert!(!keeps_defaults(
            None,
            Some("glibc.rtld.optional_static_tls=4096")
        ));
    }

    /// After `apply`, a 16 MiB buffer — which glibc's defaults would mmap
    /// (threshold 128 KiB at start) — comes from the heap: no mmap'd chunk
    /// appears while it lives, and freeing it leaves the memory with the
    /// process. (The test runs off the main thread, in a thread arena, whose
    /// heaps glibc caps at 64 MiB: larger buffers there are mmap'd anyway.)
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    #[test]
    fn large_buffers_come_from_the_heap_and_stay_there() {
        const SIZE: usize = 16 << 20;
        assert!(apply(), "mallopt refused the heap setting");
        let mmapped = || unsafe { libc::mallinfo2() }.hblks;
        let before = mmapped();
        let buf = vec![1u8; SIZE];
        assert_eq!(mmapped(), before, "the buffer was mmap'd");
        let kept = unsafe { libc::mallinfo2() }.arena;
        assert!(buf.iter().all(|&b| b == 1));
        drop(buf);
        let after = unsafe { libc::mallinfo2() };
        assert!(after.arena >= kept, "the heap was trimmed on free");
        assert!(after.fordblks >= SIZE, "the freed buffer is not kept");
    }
}
