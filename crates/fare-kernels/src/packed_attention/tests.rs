//! Tests of the packed attention kernel: against an f64 reference, bitwise invariances, special
//! values and bad arguments.

use super::*;
use crate::aligned::CACHE_LINE;
use crate::testutil::{bits, check_attention, in_pool, Rng};

/// A segment's rows as plain data: (k, v, rows, row_stride) and the visible range.
struct Rows {
    k: Vec<f32>,
    v: Vec<f32>,
    len: usize,
    rs: usize,
    start: usize,
    visible: usize,
}

struct Case {
    q: Vec<f32>,
    q_len: usize,
    q_rs: usize,
    heads: usize,
    d: usize,
    rows: Vec<Rows>,
    packed: Vec<PackedKv>,
}

impl Case {
    /// `segs`: (rows, start, visible); odd-numbered segments are given plain (start 0).
    fn new(
        rng: &mut Rng,
        q_len: usize,
        segs: &[(usize, usize, usize)],
        heads: usize,
        d: usize,
        pad: usize,
    ) -> Case {
        let q_rs = heads * d + pad;
        let q = rng.normals(q_len.max(1) * q_rs, 1.0);
        let rows: Vec<Rows> = segs
            .iter()
            .map(|&(len, start, visible)| {
                let rs = heads * d + pad + (len % 3);
                let n = if len == 0 {
                    0
                } else {
                    (len - 1) * rs + heads * d
                };
                Rows {
                    k: rng.normals(n, 1.0),
                    v: rng.normals(n, 1.0),
                    len,
                    rs,
                    start,
                    visible,
                }
            })
            .collect();
        let packed = rows
            .iter()
            .map(|r| PackedKv::new(&r.k, &r.v, r.len, r.rs, heads, d, KvDtype::F32).unwrap())
            .collect();
        Case {
            q,
            q_len,
            q_rs,
            heads,
            d,
            rows,
            packed,
        }
    }

    /// Even segments packed, odd ones plain (plain ones must show all their rows).
    fn segments(&self, all_packed: bool) -> Vec<KvSegment<'_>> {
        self.rows
            .iter()
            .zip(&self.packed)
            .enumerate()
            .map(|(i, (r, p))| {
                if all_packed || i % 2 == 0 || r.start != 0 || r.visible != r.len {
                    KvSegment::Packed {
                        kv: p,
                        start: r.start,
                        len: r.visible,
                    }
                } else {
                    KvSegment::Plain(KvBlock {
                        k: &r.k,
                        v: &r.v,
                        len: r.len,
                        row_stride: r.rs,
                    })
                }
            })
            .collect()
    }

    fn run(&self, isa: Isa, out_rs: usize, all_packed: bool) -> Vec<f32> {
        let segs = self.segments(all_packed);
        let mut out = vec![f32::NAN; self.q_len.max(1) * out_rs];
        let mut jobs = [PackedAttentionJob {
            q: &self.q,
            q_len: self.q_len,
            q_row_stride: self.q_rs,
            segments: &segs,
            out: &mut out,
            out_row_stride: out_rs,
        }];
        let scale = 1.0 / (self.d as f32).sqrt();
        isa.pinned(|| attention_packed(&mut jobs, self.heads, self.d, scale))
            .unwrap();
        out
    }

    /// Straightforward f64 attention over the visible rows, in order.
    fn reference(&self) -> Vec<f64> {
        let (heads, d) = (self.heads, self.d);
        let scale = 1.0 / (d as f64).sqrt();
        let scale = f64::from(scale as f32);
        let mut out = vec![0.0; self.q_len * heads * d];
        for h in 0..heads {
            for i in 0..self.q_len {
                let qi = &self.q[i * self.q_rs + h * d..][..d];
                let mut scores = Vec::new();
                let mut vals = Vec::new();
                for r in &self.rows {
                    for t in r.start..r.start + r.visible {
                        let kr = &r.k[t * r.rs + h * d..][..d];
                        let dot: f64 = qi
                            .iter()
                            .zip(kr)
                            .map(|(&a, &c)| f64::from(a) * f64::from(c))
                            .sum();
                        scores.push(dot * scale);
                        vals.push(&r.v[t * r.rs + h * d..][..d]);
                    }
                }
                let mx = scores.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                let w: Vec<f64> = scores.iter().map(|s| (s - mx).exp()).collect();
                let sum: f64 = w.iter().sum();
                for (wj, vr) in w.iter().zip(&vals) {
                    for c in 0..d {
                        out[(i * heads + h) * d + c] += wj / sum * f64::from(vr[c]);
                    }
                }
            }
        }
        out
    }

    fn check(&self, got: &[f32], out_rs: usize, what: &str) {
        let want = self.reference();
        let vmax = self
            .rows
            .iter()
            .flat_map(|r| r.v.iter())
            .fold(0.0f32, |m, &x| m.max(x.abs()));
        let hd = self.heads * self.d;
        check_attention(got, &want, self.q_len, hd, out_rs, vmax, what);
    }

    /// Re-packs every segment from its rows, storing `dtype`.
    fn repack(&mut self, dtype: KvDtype) {
        let (heads, d) = (self.heads, self.d);
        self.packed = self
            .rows
            .iter()
            .map(|r| PackedKv::new(&r.k, &r.v, r.len, r.rs, heads, d, dtype).unwrap())
            .collect();
    }

    /// Every key and value rounded to bf16 (as f32), packed in f32.
    fn round_to_bf16(&mut self) {
        for r in &mut self.rows {
            for x in r.k.iter_mut().chain(r.v.iter_mut()) {
                *x = bf16::from_f32(*x).to_f32();
            }
        }
        self.repack(KvDtype::F32);
    }
}

/// One job of `q_len` queries, rows `stride` apart in `q` and `out`, over `segments`, with
/// `(heads, head_dim, scale)`.
fn attend_one(
    q: &[f32],
    q_len: usize,
    stride: usize,
    segments: &[KvSegment<'_>],
    out: &mut [f32],
    (heads, d, scale): (usize, usize, f32),
) -> Result<(), KernelError> {
    let mut jobs = [PackedAttentionJob {
        q,
        q_len,
        q_row_stride: stride,
        segments,
        out,
        out_row_stride: stride,
    }];
    attention_packed(&mut jobs, heads, d, scale)
}

#[test]
fn key_tiles_cover_each_segment_in_group_aligned_steps() {
    let kv = PackedKv::default();
    let segs = [
        Seg {
            kv: &kv,
            start: 0,
            len: 300,
        },
        Seg {
            kv: &kv,
            start: 5,
            len: 0,
        },
        Seg {
            kv: &kv,
            start: 13,
            len: 250,
        },
        Seg {
            kv: &kv,
            start: 3,
            len: 4,
        },
    ];
    let tiles = key_tiles(&segs);
    for (si, s) in segs.iter().enumerate() {
        let mine: Vec<_> = tiles.iter().filter(|t| t.seg == si).collect();
        let mut at = s.start;
        for t in &mine {
            assert_eq!(t.t0, at, "{si}: contiguous");
            assert!(t.t1 > t.t0);
            // Rows of S^T the tile needs, from its first group on.
            assert!(
                t.t1.div_ceil(KEY_GROUP) * KEY_GROUP - t.t0 / KEY_GROUP * KEY_GROUP <= KEY_TILE
            );
            if t.t1 != s.start + s.len {
                assert_eq!(t.t1 % KEY_GROUP, 0, "{si}: inner boundary on a group");
            }
            at = t.t1;
        }
        assert_eq!(at, s.start + s.len, "{si}: covered");
    }
    assert_eq!(tiles.iter().filter(|t| t.seg == 0).count(), 3);
}

/// (q_len, segments as (rows, start, visible), heads, head_dim).
type Spec = (usize, Vec<(usize, usize, usize)>, usize, usize);

#[test]
fn matches_f64_reference_on_mixed_segments() {
    let mut rng = Rng::new(81);
    // (q_len, segments (rows, start, visible), heads, head_dim)
    let cases: Vec<Spec> = vec![
        (1, vec![(1, 0, 1)], 1, 8),
        (3, vec![(1, 0, 1), (1, 0, 1), (1, 0, 1)], 2, 16),
        (
            17,
            vec![(5, 0, 5), (40, 0, 40), (1, 0, 1), (9, 0, 9)],
            2,
            24,
        ),
        (32, vec![(240, 0, 240), (32, 0, 32), (240, 0, 240)], 2, 128),
        (49, vec![(64, 0, 64)], 3, 40),
        (7, vec![(0, 0, 0), (13, 0, 13), (0, 0, 0), (2, 0, 2)], 1, 12),
        (9, vec![(3, 0, 3), (17, 0, 17), (1, 0, 1)], 2, 5),
        (20, vec![(100, 0, 100), (1, 0, 1), (50, 0, 50)], 1, 48),
        // Partly evicted packed segments: starts off the key groups.
        (
            33,
            vec![(240, 37, 203), (32, 3, 20), (300, 0, 300), (11, 10, 1)],
            2,
            32,
        ),
        (
            240,
            vec![(240, 0, 240), (32, 0, 32), (240, 0, 240), (32, 0, 32)],
            2,
            128,
        ),
        (5, vec![(130, 0, 130), (129, 1, 128)], 1, 3),
    ];
    for isa in Isa::supported() {
        for (q_len, segs, heads, d) in &cases {
            let case = Case::new(&mut rng, *q_len, segs, *heads, *d, 3);
            let out_rs = heads * d + 2;
            for all_packed in [false, true] {
                let got = case.run(isa, out_rs, all_packed);
                let what = format!("{isa:?} packed={all_packed} q{q_len} {segs:?} h{heads} d{d}");
                case.check(&got, out_rs, &what);
            }
        }
    }
}

#[test]
fn large_scores_stay_accurate() {
    let mut rng = Rng::new(83);
    let mut case = Case::new(
        &mut rng,
        9,
        &[(50, 0, 50), (70, 3, 60), (3, 0, 3)],
        2,
        16,
        0,
    );
    for x in case.q.iter_mut() {
        *x *= 12.0;
    }
    for isa in Isa::supported() {
        let got = case.run(isa, 32, false);
        case.check(&got, 32, &format!("{isa:?} large"));
    }
}

#[test]
fn bitwise_identical_for_threads_batches_and_packing() {
    let mut rng = Rng::new(84);
    let segs = [
        (240, 0, 240),
        (32, 0, 32),
        (240, 5, 235),
        (32, 0, 32),
        (240, 0, 240),
    ];
    let case = Case::new(&mut rng, 240, &segs, 2, 128, 0);
    let run = || bits(&case.run(Isa::active(), 256, false));
    let one = in_pool(1, run);
    assert_eq!(one, in_pool(2, run));
    assert_eq!(one, in_pool(3, run));
    assert_eq!(one, in_pool(2, run), "same call, same bits");
    let (a, b) = in_pool(2, || rayon::join(run, run));
    assert!(a == one && b == one, "called from inside parallel tasks");
    // The same keys packed or plain.
    assert_eq!(one, bits(&case.run(Isa::active(), 256, true)));
    // One query alone (a different query block and lane) and a batch of two jobs.
    let all = case.segments(false);
    for i in [0usize, 47, 48, 239] {
        let mut out = vec![0.0; 256];
        let mut jobs = [PackedAttentionJob {
            q: &case.q[i * 256..(i + 1) * 256],
            q_len: 1,
            q_row_stride: 256,
            segments: &all,
            out: &mut out,
            out_row_stride: 256,
        }];
        attention_packed(&mut jobs, 2, 128, 1.0 / (128f32).sqrt()).unwrap();
        assert_eq!(bits(&out), one[i * 256..(i + 1) * 256], "query {i}");
    }
    let other = Case::new(&mut rng, 100, &[(64, 0, 64), (7, 0, 7)], 2, 128, 0);
    let (sa, sb) = (case.segments(false), other.segments(false));
    let mut oa = vec![0.0; 240 * 256];
    let mut ob = vec![0.0; 100 * 256];
    let mut jobs = [
        PackedAttentionJob {
            q: &case.q,
            q_len: 240,
            q_row_stride: 256,
            segments: &sa,
            out: &mut oa,
            out_row_stride: 256,
        },
        PackedAttentionJob {
            q: &other.q,
            q_len: 100,
            q_row_stride: 256,
            segments: &sb,
            out: &mut ob,
            out_row_stride: 256,
        },
    ];
    in_pool(2, || {
        attention_packed(&mut jobs, 2, 128, 1.0 / (128f32).sqrt())
    })
    .unwrap();
    assert_eq!(bits(&oa), one);
    assert_eq!(bits(&ob), bits(&other.run(Isa::active(), 256, false)));
}

#[test]
fn nan_in_a_query_row_stays_in_that_row() {
    let mut rng = Rng::new(85);
    let mut case = Case::new(&mut rng, 6, &[(20, 0, 20)], 1, 16, 0);
    case.q[2 * 16 + 3] = f32::NAN;
    let got = case.run(Isa::active(), 16, false);
    for i in 0..6 {
        let row = &got[i * 16..(i + 1) * 16];
        assert_eq!(row.iter().all(|v| v.is_nan()), i == 2, "row {i}: {row:?}");
        assert!(i == 2 || row.iter().all(|v| v.is_finite()));
    }
}

#[test]
fn nan_in_a_key_or_value_reaches_every_row() {
    let mut rng = Rng::new(86);
    for isa in Isa::supported() {
        for (seg, in_v) in [(0, false), (1, false), (1, true), (2, true)] {
            let mut case = Case::new(&mut rng, 5, &[(20, 0, 20), (9, 0, 9), (3, 0, 3)], 1, 16, 0);
            let r = &mut case.rows[seg];
            let at = r.rs + 5;
            if in_v {
                r.v[at] = f32::NAN;
            } else {
                r.k[at] = f32::NAN;
            }
            case.packed[seg] = PackedKv::new(&r.k, &r.v, r.len, r.rs, 1, 16, KvDtype::F32).unwrap();
            for all_packed in [false, true] {
                let got = case.run(isa, 16, all_packed);
                for (i, row) in got.chunks(16).enumerate() {
                    let what = format!("{isa:?} seg {seg} v {in_v} packed {all_packed} row {i}");
                    assert!(row.iter().any(|x| x.is_nan()), "{what}: {row:?}");
                }
            }
        }
    }
}

#[test]
fn bad_arguments_are_typed_errors_and_write_nothing() {
    let q = vec![0.0f32; 8];
    let k = vec![0.0f32; 8];
    let kv = PackedKv::new(&k, &k, 2, 4, 1, 4, KvDtype::F32).unwrap();
    assert_eq!(
        (kv.len(), kv.heads(), kv.head_dim(), kv.is_empty()),
        (2, 1, 4, false)
    );
    let mut out = vec![5.0f32; 8];
    let call = |segs: &[KvSegment<'_>], heads, d, scale, out: &mut [f32]| {
        attend_one(&q, 2, 4, segs, out, (heads, d, scale))
    };
    assert_eq!(
        call(&[], 1, 4, 1.0, &mut out).unwrap_err(),
        KernelError::NoKeys
    );
    let none = [KvSegment::Packed {
        kv: &kv,
        start: 1,
        len: 0,
    }];
    assert_eq!(
        call(&none, 1, 4, 1.0, &mut out).unwrap_err(),
        KernelError::NoKeys
    );
    let e = call(&[(&kv).into()], 1, 2, 1.0, &mut out).unwrap_err();
    assert!(
        matches!(e, KernelError::Mismatch { ref name, expected: 2, actual: 4 } if name == "jobs[0].segments[0].head_dim"),
        "{e}"
    );
    let kv2 = PackedKv::new(&k, &k, 2, 4, 2, 2, KvDtype::F32).unwrap();
    let e = call(&[(&kv2).into()], 1, 4, 1.0, &mut out).unwrap_err();
    assert!(
        matches!(e, KernelError::Mismatch { ref name, .. } if name == "jobs[0].segments[0].heads"),
        "{e}"
    );
    let long = [KvSegment::Packed {
        kv: &kv,
        start: 1,
        len: 2,
    }];
    let e = call(&long, 1, 4, 1.0, &mut out).unwrap_err();
    assert!(
        matches!(e, KernelError::TooShort { ref name, needed: 3, actual: 2 } if name == "jobs[0].segments[0]"),
        "{e}"
    );
    let short = [KvSegment::Plain(KvBlock {
        k: &k,
        v: &k[..5],
        len: 2,
        row_stride: 4,
    })];
    let e = call(&short, 1, 4, 1.0, &mut out).unwrap_err();
    assert!(
        matches!(e, KernelError::TooShort { ref name, .. } if name == "jobs[0].segments[0].v"),
        "{e}"
    );
    let e = call(&[(&kv).into()], 2, 4, 1.0, &mut out).unwrap_err();
    assert!(matches!(e, KernelError::Stride { .. }), "{e}");
    for scale in [f32::INFINITY, f32::NAN] {
        let e = call(&[(&kv).into()], 1, 4, scale, &mut out).unwrap_err();
        assert!(matches!(e, KernelError::Param { name: "scale", .. }), "{e}");
    }
    let segs = [KvSegment::from(&kv)];
    let e = attend_one(&q[..7], 2, 4, &segs, &mut out, (1, 4, 1.0)).unwrap_err();
    assert!(
        matches!(e, KernelError::TooShort { ref name, .. } if name == "jobs[0].q"),
        "{e}"
    );
    let e = call(&[(&kv).into()], 0, 4, 1.0, &mut out).unwrap_err();
    assert!(matches!(e, KernelError::Dim { name: "heads", .. }), "{e}");
    assert_eq!(out, vec![5.0; 8]);
    // Packing errors.
    let e = PackedKv::new(&k, &k[..7], 2, 4, 1, 4, KvDtype::F32).unwrap_err();
    assert!(
        matches!(e, KernelError::TooShort { ref name, .. } if name == "v"),
        "{e}"
    );
    let e = PackedKv::new(&k, &k, 2, 3, 1, 4, KvDtype::F32).unwrap_err();
    assert!(
        matches!(e, KernelError::Stride { ref name, .. } if name == "row_stride"),
        "{e}"
    );
    let mut p = kv.clone();
    let long = KvBlock {
        k: &k,
        v: &k,
        len: 3,
        row_stride: 4,
    };
    assert!(p.repack(&long, 1, 4, KvDtype::F32).is_err());
    assert_eq!(p.len(), 2, "a failed repack leaves the packing as it was");
    // No queries: nothing to do, even without keys; equal keys give the mean of the values.
    let mut jobs = [PackedAttentionJob {
        q: &[],
        q_len: 0,
        q_row_stride: 4,
        segments: &[],
        out: &mut [],
        out_row_stride: 4,
    }];
    attention_packed(&mut jobs, 1, 4, 1.0).unwrap();
    let vals = [1.0f32, 2.0, 3.0, 4.0, 3.0, 2.0, 1.0, 0.0];
    let kvm = PackedKv::new(&k, &vals, 2, 4, 1, 4, KvDtype::F32).unwrap();
    call(&[(&kvm).into()], 1, 4, 1.0, &mut out).unwrap();
    assert_eq!(out, vec![2.0; 8]);
}

#[test]
fn bf16_segments_give_the_bits_of_f32_over_the_rounded_values_on_every_isa() {
    // Widening a bf16 is exact and the micro-kernels read the same f32 values in the same
    // order, so a segment stored in bf16 must give bit for bit what the f32 packing of its
    // rounded values gives, packed or plain, whatever the instruction set.
    let mut rng = Rng::new(87);
    let cases: Vec<Spec> = vec![
        (1, vec![(1, 0, 1)], 1, 8),
        (9, vec![(3, 0, 3), (17, 0, 17), (1, 0, 1)], 2, 5),
        (17, vec![(5, 0, 5), (40, 0, 40), (9, 0, 9)], 2, 24),
        (33, vec![(240, 37, 203), (32, 3, 20), (300, 0, 300)], 2, 32),
        (50, vec![(130, 0, 130), (129, 1, 128), (7, 0, 7)], 3, 40),
        (5, vec![(0, 0, 0), (13, 0, 13), (2, 0, 2)], 1, 3),
        (49, vec![(64, 0, 64), (32, 0, 32)], 2, 128),
    ];
    let mut differs = 0;
    for (q_len, segs, heads, d) in &cases {
        let mut case = Case::new(&mut rng, *q_len, segs, *heads, *d, 3);
        let out_rs = heads * d + 2;
        let exact = case.run(Isa::active(), out_rs, true);
        let originals: Vec<(Vec<f32>, Vec<f32>)> = case
            .rows
            .iter()
            .map(|r| (r.k.clone(), r.v.clone()))
            .collect();
        case.round_to_bf16();
        for isa in Isa::supported() {
            let what = format!("{isa:?} q{q_len} {segs:?} h{heads} d{d}");
            let want_packed = case.run(isa, out_rs, true);
            let want_mixed = case.run(isa, out_rs, false);
            case.check(&want_packed, out_rs, &what);
            // bf16 packings of the unrounded values: the packing rounds.
            let rounded = std::mem::take(&mut case.rows);
            case.rows = rounded
                .iter()
                .zip(&originals)
                .map(|(r, (k, v))| Rows {
                    k: k.clone(),
                    v: v.clone(),
                    ..*r
                })
                .collect();
            case.repack(KvDtype::Bf16);
            case.rows = rounded;
            assert!(case.packed.iter().all(|p| p.dtype() == KvDtype::Bf16));
            // Plain segments (odd ones) are the rounded f32 rows, packed ones bf16.
            let got_packed = case.run(isa, out_rs, true);
            let got_mixed = case.run(isa, out_rs, false);
            assert_eq!(bits(&got_packed), bits(&want_packed), "{what}: all packed");
            assert_eq!(bits(&got_mixed), bits(&want_mixed), "{what}: mixed");
            if isa == Isa::active() && bits(&got_packed) != bits(&exact) {
                differs += 1;
            }
            case.repack(KvDtype::F32);
        }
    }
    assert_eq!(
        differs,
        cases.len(),
        "bf16 rounding seen in {differs} cases"
    );
}

#[test]
fn bf16_packing_rounds_to_nearest_even_and_halves_the_bytes() {
    // One key: the softmax weight is 1, so the output is the stored value itself.
    let e = |p: i32| 2f32.powi(p);
    let v = [
        1.0 + e(-8),
        1.0 + 3.0 * e(-8),
        1.0 + e(-7) + e(-9),
        -3.0 - e(-9),
    ];
    let want = [1.0, 1.0 + e(-6), 1.0 + e(-7), -3.0];
    let k = [0.5f32; 4];
    let q = [1.0f32; 4];
    for isa in Isa::supported() {
        let kv = PackedKv::new(&k, &v, 1, 4, 1, 4, KvDtype::Bf16).unwrap();
        let segs = [KvSegment::from(&kv)];
        let mut out = [0.0f32; 4];
        let mut jobs = [PackedAttentionJob {
            q: &q,
            q_len: 1,
            q_row_stride: 4,
            segments: &segs,
            out: &mut out,
            out_row_stride: 4,
        }];
        isa.pinned(|| attention_packed(&mut jobs, 1, 4, 1.0))
            .unwrap();
        assert_eq!(out, want, "{isa:?}");
    }
    // Bytes: half the values' worth; each buffer keeps one cache line of alignment slack.
    let mut rng = Rng::new(88);
    for (len, heads, d) in [(1, 1, 4), (240, 2, 128), (37, 3, 5)] {
        let rows = rng.normals(len * heads * d, 1.0);
        let full = PackedKv::new(&rows, &rows, len, heads * d, heads, d, KvDtype::F32).unwrap();
        let half = PackedKv::new(&rows, &rows, len, heads * d, heads, d, KvDtype::Bf16).unwrap();
        assert_eq!((full.dtype(), half.dtype()), (KvDtype::F32, KvDtype::Bf16));
        assert_eq!(
            2 * half.bytes(),
            full.bytes() + 2 * CACHE_LINE,
            "len {len} h{heads} d{d}"
        );
        assert!(full.bytes() >= 2 * 4 * len * heads * d);
    }
    assert_eq!((KvDtype::F32.size(), KvDtype::Bf16.size()), (4, 2));
    assert_eq!(KvDtype::default(), KvDtype::F32);
}

#[test]
fn repack_switches_the_dtype_and_a_failed_one_changes_nothing() {
    let mut rng = Rng::new(89);
    let k = rng.normals(6 * 8, 1.0);
    let v = rng.normals(6 * 8, 1.0);
    let block = |len| KvBlock {
        k: &k,
        v: &v,
        len,
        row_stride: 8,
    };
    let mut p = PackedKv::from_block(&block(6), 2, 4, KvDtype::Bf16).unwrap();
    let half = PackedKv::new(&k, &v, 6, 8, 2, 4, KvDtype::Bf16).unwrap();
    let q = rng.normals(3 * 8, 1.0);
    let run = |kv: &PackedKv| {
        let segs = [KvSegment::from(kv)];
        let mut out = vec![0.0f32; 3 * 8];
        let mut jobs = [PackedAttentionJob {
            q: &q,
            q_len: 3,
            q_row_stride: 8,
            segments: &segs,
            out: &mut out,
            out_row_stride: 8,
        }];
        attention_packed(&mut jobs, 2, 4, 0.5).unwrap();
        bits(&out)
    };
    let bf = run(&p);
    assert_eq!(bf, run(&half));
    // Bad input in either dtype: a typed error naming the argument, the packing unchanged.
    for dtype in [KvDtype::F32, KvDtype::Bf16] {
        let e = p.repack(&block(7), 2, 4, dtype).unwrap_err();
        assert!(
            matches!(e, KernelError::TooShort { ref name, .. } if name == "k"),
            "{e}"
        );
        let e = p.repack(&block(6), 0, 4, dtype).unwrap_err();
        assert!(matches!(e, KernelError::Dim { name: "heads", .. }), "{e}");
        let e = PackedKv::new(&k, &v[..40], 6, 8, 2, 4, dtype).unwrap_err();
        assert!(
            matches!(e, KernelError::TooShort { ref name, .. } if name == "v"),
            "{e}"
        );
        let e = PackedKv::new(&k, &v, 6, 7, 2, 4, dtype).unwrap_err();
        assert!(
            matches!(e, KernelError::Stride { ref name, .. } if name == "row_stride"),
            "{e}"
        );
        assert_eq!((p.dtype(), p.len()), (KvDtype::Bf16, 6));
        assert_eq!(run(&p), bf);
    }
    // To f32 and back: each packing gives its own dtype's bits.
    p.repack(&block(6), 2, 4, KvDtype::F32).unwrap();
    assert_eq!(p.dtype(), KvDtype::F32);
    let full = run(&p);
    assert_eq!(
        full,
        run(&PackedKv::new(&k, &v, 6, 8, 2, 4, KvDtype::F32).unwrap())
    );
    assert_ne!(full, bf);
    p.repack(&block(3), 2, 4, KvDtype::Bf16).unwrap();
    assert_eq!((p.dtype(), p.len()), (KvDtype::Bf16, 3));
    p.repack(&block(6), 2, 4, KvDtype::Bf16).unwrap();
    assert_eq!(run(&p), bf);
    // A bf16 segment whose head_dim does not match the call: nothing is written.
    let segs = [KvSegment::from(&half)];
    let mut out = vec![7.0f32; 3 * 8];
    let e = attend_one(&q, 3, 8, &segs, &mut out, (4, 2, 0.5)).unwrap_err();
    assert!(
        matches!(e, KernelError::Mismatch { ref name, .. } if name == "jobs[0].segments[0].heads"),
        "{e}"
    );
    assert_eq!(out, vec![7.0; 3 * 8]);
}

#[test]
fn nan_in_a_bf16_key_or_value_reaches_every_row() {
    let mut rng = Rng::new(90);
    for isa in Isa::supported() {
        for in_v in [false, true] {
            let mut case = Case::new(&mut rng, 5, &[(20, 0, 20), (9, 0, 9)], 1, 16, 0);
            let r = &mut case.rows[1];
            let at = r.rs + 5;
            if in_v {
                r.v[at] = f32::NAN;
            } else {
                r.k[at] = f32::NAN;
            }
            case.repack(KvDtype::Bf16);
            let got = case.run(isa, 16, true);
            for (i, row) in got.chunks(16).enumerate() {
                assert!(
                    row.iter().any(|x| x.is_nan()),
                    "{isa:?} v {in_v} row {i}: {row:?}"
                );
            }
        }
    }
}
