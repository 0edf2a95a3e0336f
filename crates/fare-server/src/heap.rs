//! Handing the heap that the model's load freed back to the operating system.
//!
//! Loading and warming up the model allocates far more than the server keeps: the checkpoint's
//! tensors (dropped once packed for the CPU kernels), the default checkpoint generated at
//! start-up, the warm-up chunk's activations. glibc keeps freed memory in its arenas and only
//! shrinks one from its top, so without help the server's resident memory would stay at the
//! load's level for its whole life. [`release_freed_heap`] asks glibc (`malloc_trim(0)`) to
//! return the free pages of every arena; the server calls it once, after a successful warm-up.
//!
//! Measured on `fare serve` with the embedded default (small preset, debug build), VmRSS at
//! SERVING: 125 MB without the trim, 79 MB after it.
//!
//! On other C libraries (musl, macOS) it does nothing and returns `None`.

/// The process's resident memory around a trim, in bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Trimmed {
    /// Resident bytes before.
    pub before: u64,
    /// Resident bytes after.
    pub after: u64,
}

impl Trimmed {
    /// Bytes returned to the operating system (0 if the resident set grew meanwhile).
    pub fn released(&self) -> u64 {
        self.before.saturating_sub(self.after)
    }
}

/// Returns every arena's free pages to the operating system; the resident memory before and
/// after, where this C library can trim and `/proc/self/statm` can be read.
pub fn release_freed_heap() -> Option<Trimmed> {
    imp::release()
}

#[cfg(all(target_os = "linux", target_env = "gnu"))]
mod imp {
    use super::Trimmed;

    /// Resident bytes: the second field of `/proc/self/statm`, in pages.
    fn resident() -> Option<u64> {
        let statm = std::fs::read_to_string("/proc/self/statm").ok()?;
        let pages: u64 = statm.split_whitespace().nth(1)?.parse().ok()?;
        // SAFETY: sysconf only reads a system constant.
        let page = unsafe { libc::sysconf(libc::_SC_PAGESIZE) };
        Some(pages * u64::try_from(page).ok()?)
    }

    pub(super) fn release() -> Option<Trimmed> {
        let before = resident()?;
        // SAFETY: malloc_trim takes no pointers; it only walks glibc's own arenas under their
        // locks, so any thread may call it at any time.
        unsafe { libc::malloc_trim(0) };
        Some(Trimmed {
            before,
            after: resident()?,
        })
    }
}

#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
mod imp {
    pub(super) fn release() -> Option<super::Trimmed> {
        None
    }
}

#[cfg(all(test, target_os = "linux", target_env = "gnu"))]
mod tests {
    use super::*;

    #[test]
    fn a_freed_hole_in_the_heap_is_returned() {
        // 48 MiB in 4 KiB blocks, each written (below the mmap threshold, so they come from
        // this thread's arena, and too large for glibc's per-thread caches), then one more
        // block above them, so that the hole is not at the arena's top, which glibc trims
        // by itself.
        const HOLE: usize = 48 << 20;
        let blocks: Vec<Vec<u8>> = (0..HOLE / 4096).map(|i| vec![i as u8 | 1; 4096]).collect();
        let above = vec![7u8; 4096];
        drop(blocks);
        let t = release_freed_heap().expect("glibc on Linux trims");
        // Other tests of this binary run meanwhile; half the hole leaves them room.
        assert!(
            t.released() >= (HOLE / 2) as u64,
            "released {} of a {HOLE}-byte hole ({t:?})",
            t.released()
        );
        assert_eq!(above[4095], 7);
    }
}
