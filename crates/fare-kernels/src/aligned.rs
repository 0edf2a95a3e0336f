//! A heap buffer of `f32` whose first element sits on a cache-line boundary, for packed
//! operands that micro-kernels stream with full-vector loads.

/// Bytes per cache line (and per AVX-512 vector).
pub(crate) const CACHE_LINE: usize = 64;
/// `f32` elements per cache line.
pub(crate) const LINE_F32: usize = CACHE_LINE / std::mem::size_of::<f32>();

/// `len` zero-initialised floats starting at a 64-byte boundary inside an owned `Vec`.
/// Moving the struct does not move the heap block, so the alignment holds for its lifetime.
#[derive(Clone, Default)]
pub(crate) struct AlignedBuf {
    data: Vec<f32>,
    off: usize,
    len: usize,
}

impl AlignedBuf {
    /// An empty buffer (no allocation), usable in constants.
    pub(crate) const EMPTY: AlignedBuf = AlignedBuf {
        data: Vec::new(),
        off: 0,
        len: 0,
    };

    /// A buffer of `len` zeros.
    pub(crate) fn zeroed(len: usize) -> Self {
        let mut b = AlignedBuf::default();
        b.reset(len);
        b
    }

    /// Resizes to `len` zeros, reusing the allocation when it is large enough.
    pub(crate) fn reset(&mut self, len: usize) {
        self.ensure(len);
        self.as_mut_slice().fill(0.0);
    }

    /// Resizes to `len` floats without clearing what the reused allocation holds (scratch
    /// whose every read element is written first).
    pub(crate) fn ensure(&mut self, len: usize) {
        let need = len + LINE_F32;
        if self.data.len() < need {
            self.data = vec![0.0; need];
        }
        let addr = self.data.as_ptr() as usize;
        let mis = addr % CACHE_LINE;
        // The Vec's block is at least 4-byte aligned, so the gap is a whole number of floats.
        self.off = if mis == 0 {
            0
        } else {
            (CACHE_LINE - mis) / std::mem::size_of::<f32>()
        };
        self.len = len;
    }

    pub(crate) fn as_slice(&self) -> &[f32] {
        &self.data[self.off..self.off + self.len]
    }

    pub(crate) fn as_mut_slice(&mut self) -> &mut [f32] {
        &mut self.data[self.off..self.off + self.len]
    }

    /// Heap bytes held.
    pub(crate) fn capacity_bytes(&self) -> usize {
        self.data.len() * std::mem::size_of::<f32>()
    }
}

impl std::fmt::Debug for AlignedBuf {
    /// The length only: packed operands hold megabytes.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "AlignedBuf({} f32)", self.len)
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
    }
}
