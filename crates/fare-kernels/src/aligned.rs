//! A heap buffer (of `f32`, or of `bf16` for weights stored in bf16) whose first element sits
//! on a cache-line boundary, for packed operands that micro-kernels stream with full-vector
//! loads.

/// Bytes per cache line (and per AVX-512 vector).
pub(crate) const CACHE_LINE: usize = 64;
/// `f32` elements per cache line.
pub(crate) const LINE_F32: usize = CACHE_LINE / std::mem::size_of::<f32>();

/// `len` zero-initialised elements starting at a 64-byte boundary inside an owned `Vec`.
/// Moving the struct does not move the heap block, so the alignment holds for its lifetime.
/// `T` is a plain number whose size divides the cache line (`f32`, `bf16`).
#[derive(Clone, Default)]
pub(crate) struct Aligned<T> {
    data: Vec<T>,
    off: usize,
    len: usize,
}

/// The common case: a buffer of `f32`.
pub(crate) type AlignedBuf = Aligned<f32>;

impl AlignedBuf {
    /// An empty buffer (no allocation), usable in constants.
    pub(crate) const EMPTY: AlignedBuf = Aligned {
        data: Vec::new(),
        off: 0,
        len: 0,
    };
}

impl<T: Copy + Default> Aligned<T> {
    /// A buffer of `len` zeros.
    pub(crate) fn zeroed(len: usize) -> Self {
        let mut b = Aligned::default();
        b.reset(len);
        b
    }

    /// Resizes to `len` zeros, reusing the allocation when it is large enough.
    pub(crate) fn reset(&mut self, len: usize) {
        self.ensure(len);
        self.as_mut_slice().fill(T::default());
    }

    /// Resizes to `len` elements without clearing what the reused allocation holds (scratch
    /// whose every read element is written first).
    pub(crate) fn ensure(&mut self, len: usize) {
        let size = std::mem::size_of::<T>();
        let need = len + CACHE_LINE / size;
        if self.data.len() < need {
            self.data = vec![T::default(); need];
        }
        let addr = self.data.as_ptr() as usize;
        let mis = addr % CACHE_LINE;
        // The Vec's block is aligned to `T`, so the gap is a whole number of elements.
        self.off = if mis == 0 {
            0
        } else {
            (CACHE_LINE - mis) / size
        };
        self.len = len;
    }

    /// [`Self::ensure`] `len`, then the elements (whose every one the caller writes).
    pub(crate) fn sized(&mut self, len: usize) -> &mut [T] {
        self.ensure(len);
        self.as_mut_slice()
    }

    pub(crate) fn as_slice(&self) -> &[T] {
        &self.data[self.off..self.off + self.len]
    }

    pub(crate) fn as_mut_slice(&mut self) -> &mut [T] {
        &mut self.data[self.off..self.off + self.len]
    }

    /// Heap bytes held.
    pub(crate) fn capacity_bytes(&self) -> usize {
        self.data.len() * std::mem::size_of::<T>()
    }
}

impl<T> std::fmt::Debug for Aligned<T> {
    /// The length only: packed operands hold megabytes.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let name = std::any::type_name::<T>()
            .rsplit("::")
            .next()
            .unwrap_or("?");
        write!(f, "AlignedBuf({} {name})", self.len)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn aligned_and_zeroed_after_reuse() {
        let mut b = AlignedBuf::zeroed(37);
        assert_eq!(b.as_slice().as_ptr() as usize % CACHE_LINE, 0);
        b.as_mut_slice().fill(3.0);
        b.reset(20);
        assert_eq!(b.as_slice(), &[0.0; 20][..]);
        assert_eq!(b.as_slice().as_ptr() as usize % CACHE_LINE, 0);
        b.reset(1000);
        assert_eq!(b.as_slice().len(), 1000);
        assert_eq!(b.as_slice().as_ptr() as usize % CACHE_LINE, 0);
        assert_eq!(format!("{b:?}"), "AlignedBuf(1000 f32)");
        let h = Aligned::<half::bf16>::zeroed(33);
        assert_eq!(h.as_slice().as_ptr() as usize % CACHE_LINE, 0);
        assert_eq!(h.as_slice(), &[half::bf16::ZERO; 33][..]);
        assert_eq!(format!("{h:?}"), "AlignedBuf(33 bf16)");
    }
}
