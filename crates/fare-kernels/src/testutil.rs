//! Deterministic random data and references for the unit tests (no external RNG crate).

/// SplitMix64: a tiny, well-mixed, seedable generator.
pub(crate) struct Rng(u64);

impl Rng {
    pub(crate) fn new(seed: u64) -> Self {
        Rng(seed ^ 0x9E37_79B9_7F4A_7C15)
    }

    pub(crate) fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1).
    pub(crate) fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    /// Uniform integer in [lo, hi].
    pub(crate) fn range(&mut self, lo: usize, hi: usize) -> usize {
        lo + (self.next_u64() % (hi - lo + 1) as u64) as usize
    }

    /// Standard normal (Box-Muller), as f32.
    pub(crate) fn normal(&mut self) -> f32 {
        let u1 = self.uniform().max(1e-300);
        let u2 = self.uniform();
        ((-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()) as f32
    }

    pub(crate) fn normals(&mut self, n: usize, scale: f32) -> Vec<f32> {
        (0..n).map(|_| self.normal() * scale).collect()
    }
}

/// `n` evenly spaced f32 values from `lo` to `hi`.
pub(crate) fn grid(lo: f32, hi: f32, n: usize) -> Vec<f32> {
    (0..n)
        .map(|i| {
            (f64::from(lo) + (f64::from(hi) - f64::from(lo)) * i as f64 / (n - 1) as f64) as f32
        })
        .collect()
}

/// Bit patterns, for exact comparisons that also treat NaN == NaN.
pub(crate) fn bits(x: &[f32]) -> Vec<u32> {
    x.iter().map(|v| v.to_bits()).collect()
}

/// Runs `f` inside a fresh rayon pool of `threads` threads.
pub(crate) fn in_pool<R: Send>(threads: usize, f: impl FnOnce() -> R + Send) -> R {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .expect("rayon pool")
        .install(f)
}

/// Checks `got` (`rows x n`, `n = w.len() / k`) against an f64 reference of
/// `x [rows, k] . w [n, k]^T + b` at `1e-5 * (sum |x||w| + |b|)` per element.
pub(crate) fn check_linear(
    x: &[f32],
    rows: usize,
    k: usize,
    w: &[f32],
    b: Option<&[f32]>,
    got: &[f32],
) {
    let n = w.len() / k;
    for i in 0..rows {
        for j in 0..n {
            let mut s = b.map_or(0.0, |b| f64::from(b[j]));
            let mut mag = s.abs();
            for kk in 0..k {
                let p = f64::from(x[i * k + kk]) * f64::from(w[j * k + kk]);
                s += p;
                mag += p.abs();
            }
            let g = f64::from(got[i * n + j]);
            assert!(
                (g - s).abs() <= 1e-5 * mag + 1e-30,
                "rows {rows} k {k} n {n}: ({i},{j}) {g} vs {s}"
            );
        }
    }
}

/// Checks attention output `got` (`q_len` rows `out_rs` apart, `hd` head columns each)
/// against the f64 reference `want` (`[q_len, hd]`) at `1e-5 * vmax` (`vmax` = largest
/// `|v|`), and that the columns past the heads were not written (still NaN).
pub(crate) fn check_attention(
    got: &[f32],
    want: &[f64],
    q_len: usize,
    hd: usize,
    out_rs: usize,
    vmax: f32,
    what: &str,
) {
    for i in 0..q_len {
        for c in 0..hd {
            let g = f64::from(got[i * out_rs + c]);
            let w = want[i * hd + c];
            assert!(
                (g - w).abs() <= 1e-5 * f64::from(vmax),
                "{what}: out[{i}][{c}] = {g}, ref {w}"
            );
        }
        for c in hd..out_rs {
            assert!(got[i * out_rs + c].is_nan(), "{what}: wrote padding");
        }
    }
}
