//! Deterministic work splitting: fixed chunk sizes, never derived from the thread count.

use rayon::prelude::*;

/// Elements per parallel task of an elementwise kernel (64 KiB of f32): large enough that
/// rayon's overhead (about a microsecond per task) stays under 5%, small enough to balance.
pub(crate) const ELEMENTWISE_CHUNK: usize = 16 * 1024;

/// Elements of row data per parallel task of a row-wise kernel (rows are never split).
pub(crate) const ROWWISE_CHUNK_ELEMS: usize = 16 * 1024;

/// Below this many elements a kernel runs on the calling thread (no rayon at all).
pub(crate) const SERIAL_BELOW: usize = 8 * 1024;

/// Runs `f` over fixed-size chunks of `x`, in parallel when `x` is large. Each element's result
/// must depend only on the element (the SIMD layer guarantees that for map kernels).
pub(crate) fn for_chunks(x: &mut [f32], f: impl Fn(&mut [f32]) + Sync) {
    if x.len() < SERIAL_BELOW {
        f(x);
    } else {
        x.par_chunks_mut(ELEMENTWISE_CHUNK).for_each(&f);
    }
}

/// Rows per task for a row-wise kernel with rows of `width` elements.
pub(crate) fn rows_per_task(width: usize) -> usize {
    (ROWWISE_CHUNK_ELEMS / width.max(1)).max(1)
}

/// Runs `f(first_row, n_rows, chunk)` over consecutive groups of `rows_per_task(stride)` rows
/// of a row-major buffer whose rows are `stride` apart (`chunk` starts at row `first_row`; its
/// last row may be cut short after the used part). Parallel when there is enough work. Row
/// results must not depend on the grouping, which holds for all row-wise kernels here.
pub(crate) fn for_row_chunks(
    buf: &mut [f32],
    rows: usize,
    stride: usize,
    f: impl Fn(usize, usize, &mut [f32]) + Sync,
) {
    let per = rows_per_task(stride);
    if rows.saturating_mul(stride) < SERIAL_BELOW || rows <= per {
        f(0, rows, buf);
        return;
    }
    buf.par_chunks_mut(per * stride)
        .enumerate()
        .for_each(|(t, chunk): (usize, &mut [f32])| {
            let first = t * per;
            if first < rows {
                f(first, per.min(rows - first), chunk);
            }
        });
}

/// A raw pointer that may be shared between rayon tasks which write disjoint parts of the
/// buffer behind it. Every use states why its writes are disjoint.
#[derive(Clone, Copy)]
pub(crate) struct SharedMut(pub *mut f32);

// SAFETY: the pointer is only dereferenced by tasks that write pairwise disjoint elements of a
// buffer that outlives the parallel region (each use site documents its partition).
unsafe impl Send for SharedMut {}
// SAFETY: as above.
unsafe impl Sync for SharedMut {}
