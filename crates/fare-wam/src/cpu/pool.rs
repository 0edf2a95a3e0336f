//! Activation buffers recycled across passes on the calling thread. A pass needs a few dozen
//! buffers of up to a few MB; allocating them fresh costs page faults (measured: about half a
//! million faults over two `small` chunks, ~10% of the CPU time spent in the kernel). A reused
//! buffer keeps its old contents: every kernel here overwrites its output fully.

use std::cell::RefCell;
use std::ops::{Deref, DerefMut};

/// Buffers kept per thread at most.
const KEEP: usize = 64;

thread_local! {
    static FREE: RefCell<Vec<Vec<f32>>> = const { RefCell::new(Vec::new()) };
}

/// A pooled buffer of `len` f32 values (contents unspecified); returns to the pool on drop.
pub(crate) struct Buf(Vec<f32>);

impl Buf {
    /// A buffer of exactly `len` values.
    pub(crate) fn take(len: usize) -> Buf {
        let mut v = FREE.with(|f| {
            let mut f = f.borrow_mut();
            let best = f
                .iter()
                .enumerate()
                .filter(|(_, v)| v.capacity() >= len)
                .min_by_key(|(_, v)| v.capacity())
                .map(|(i, _)| i);
            match best {
                Some(i) => f.swap_remove(i),
                None => Vec::with_capacity(len),
            }
        });
        if v.len() >= len {
            v.truncate(len);
        } else {
            v.resize(len, 0.0);
        }
        Buf(v)
    }

    /// `v` as a buffer (it joins the pool when dropped).
    pub(crate) fn from_vec(v: Vec<f32>) -> Buf {
        Buf(v)
    }

    /// A pooled copy of `src` repeated `times` times.
    pub(crate) fn repeat(src: &[f32], times: usize) -> Buf {
        let mut b = Buf::take(src.len() * times);
        for chunk in b.chunks_mut(src.len().max(1)) {
            chunk.copy_from_slice(src);
        }
        b
    }

    /// Moves the values out (e.g. into a tensor); the storage leaves the pool.
    pub(crate) fn into_vec(mut self) -> Vec<f32> {
        std::mem::take(&mut self.0)
    }
}

impl Deref for Buf {
    type Target = [f32];
    fn deref(&self) -> &[f32] {
        &self.0
    }
}

impl DerefMut for Buf {
    fn deref_mut(&mut self) -> &mut [f32] {
        &mut self.0
    }
}

impl Drop for Buf {
    fn drop(&mut self) {
        let v = std::mem::take(&mut self.0);
        if v.capacity() == 0 {
            return;
        }
        FREE.with(|f| {
            let mut f = f.borrow_mut();
            if f.len() < KEEP {
                f.push(v);
            }
        });
    }
}
