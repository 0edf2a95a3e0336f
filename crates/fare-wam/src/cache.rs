//! The per-session KV cache: an ordered list of immutable, reference-counted segments.
//!
//! Every forward pass that writes to the cache adds one [`SegmentData`]: the K (after
//! QK-RMSNorm and RoPE) and V of its tokens for every layer, `[rows, tokens, width]` per layer,
//! tagged real or predicted, in the model's dtype ([`SegmentData::dtype`]: bf16 for a bf16
//! model, half the bytes; [`KvCache::bytes`] counts what is held). Nothing below depends on
//! the dtype: eviction, snapshots and truncation move whole segments or a start offset.
//! Segments are never modified; eviction drops whole segments or hides the earliest tokens
//! of the oldest one behind a start offset. The list itself sits behind an `Arc`, so
//! [`KvCache::clone`] is the snapshot: O(1), no tensor copy, and branches that write afterwards
//! copy only the list of segment handles (copy-on-write), never each other's tensors.
//!
//! Eviction follows the reference's slot pool of `capacity` tokens: before every forward pass of
//! `n` tokens (temporary or not) the oldest tokens are evicted until `n` fit, and what a
//! temporary pass evicts stays gone. When only part of the oldest entry must go, its earliest
//! tokens go (the reference's choice there rests on an unstable sort; docs/design/spec.md §2).
//!
//! Chunk bookkeeping: after cache construction of chunk i the cache keeps a [`ChunkRecord`]
//! (its real latents and executed actions), so `truncate(i)` can restore `frame_st_id`, and a
//! prefix can be rebuilt by replay ([`crate::WorldActionModel::replay`]) when truncation is not
//! exact because tokens of the kept prefix were evicted.
//!
//! Records are bounded: with [`KvCache::with_record_limit`] only the latest `limit` records are
//! kept (a session's memory stays bounded however long the episode runs); chunk indices keep
//! counting ([`KvCache::num_chunks`]), [`KvCache::first_record_chunk`] is the oldest chunk that
//! still has its record, and truncation or replay can only reach back that far.

use std::sync::Arc;

use candle_core::{DType, Tensor};
use fare_kernels::{KvDtype, PackedKv};

use crate::actions::ActionChunk;
use crate::config::Dtype;
use crate::error::{Result, WamError};

/// Whether an entry holds real (observed / executed) or predicted (imagined) tokens.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EntryKind {
    /// Written by cache construction from what the robot observed and executed.
    Real,
    /// Written by the final pass of a generation loop; dropped by the next cache construction.
    Predicted,
}

/// Which kind of tokens an entry holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Modality {
    /// Video latent tokens.
    Video,
    /// Action tokens.
    Action,
}

/// How a segment's K/V are stored.
#[derive(Debug)]
pub enum KvStore {
    /// Per layer `[rows, len, width]` tensors, keys after norm and RoPE (candle's generic
    /// ops, any device).
    Tensors {
        /// Keys per layer.
        k: Vec<Tensor>,
        /// Values per layer.
        v: Vec<Tensor>,
    },
    /// Per layer, per batch row, packed once for the CPU attention kernel (fare-kernels'
    /// `PackedKv`): what the CPU path writes, so its attention never re-packs the cache.
    Packed(Vec<Vec<PackedKv>>),
}

/// The K/V written by one forward pass, for every layer. Immutable once built.
#[derive(Debug)]
pub struct SegmentData {
    /// Chunk index this entry belongs to.
    pub chunk: usize,
    /// Real or predicted.
    pub kind: EntryKind,
    /// Video or action tokens.
    pub modality: Modality,
    /// Batch rows stored (2 = [cond, uncond]).
    pub rows: usize,
    /// Tokens stored.
    pub len: usize,
    /// The keys and values.
    pub kv: KvStore,
}

impl SegmentData {
    /// The number format of the K/V (the model's dtype: bf16 for a bf16 model).
    pub fn dtype(&self) -> Dtype {
        let bf16 = match &self.kv {
            KvStore::Tensors { k, .. } => k.first().is_some_and(|t| t.dtype() == DType::BF16),
            KvStore::Packed(layers) => layers
                .first()
                .and_then(|rows| rows.first())
                .is_some_and(|p| p.dtype() == KvDtype::Bf16),
        };
        if bf16 {
            Dtype::Bf16
        } else {
            Dtype::F32
        }
    }

    /// Bytes held by this segment's K/V (half as many per value in bf16).
    pub fn bytes(&self) -> usize {
        match &self.kv {
            KvStore::Tensors { k, v } => k
                .iter()
                .chain(v.iter())
                .map(|t| t.elem_count() * t.dtype().size_in_bytes())
                .sum(),
            KvStore::Packed(layers) => layers.iter().flatten().map(PackedKv::bytes).sum(),
        }
    }
}

/// A view of a segment: the tokens from `start` on are visible.
#[derive(Debug, Clone)]
pub struct Segment {
    /// The shared, immutable data.
    pub data: Arc<SegmentData>,
    /// Number of the earliest tokens hidden by partial eviction.
    pub start: usize,
}

impl Segment {
    /// Visible tokens.
    pub fn len(&self) -> usize {
        self.data.len - self.start
    }

    /// Whether no token is visible.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Visible keys of `layer`, row `row`: `[len, width]` in the stored dtype (tensor-stored
    /// segments).
    pub fn k(&self, layer: usize, row: usize) -> Result<Tensor> {
        self.view(true, layer, row)
    }

    /// Visible values of `layer`, row `row`: `[len, width]` in the stored dtype (tensor-stored
    /// segments).
    pub fn v(&self, layer: usize, row: usize) -> Result<Tensor> {
        self.view(false, layer, row)
    }

    fn view(&self, keys: bool, layer: usize, row: usize) -> Result<Tensor> {
        let t = match &self.data.kv {
            KvStore::Tensors { k, v } => {
                if keys {
                    &k[layer]
                } else {
                    &v[layer]
                }
            }
            KvStore::Packed(_) => {
                return Err(WamError::invalid(
                    "cache",
                    "this segment was written by the CPU kernels (packed K/V); read it with \
                     the same model backend",
                ))
            }
        };
        if row >= self.data.rows {
            return Err(WamError::invalid(
                "cache row",
                format!(
                    "segment of chunk {} holds {} row(s), row {row} was asked for",
                    self.data.chunk, self.data.rows
                ),
            ));
        }
        Ok(t.get(row)?.narrow(0, self.start, self.len())?)
    }
}

/// What cache construction consumed for one chunk; enough to rebuild the cache by replay.
#[derive(Debug, Clone)]
pub struct ChunkRecord {
    /// `frame_st_id` before this chunk's real entries were written.
    pub frame_start: usize,
    /// The real latents written, `[1, C, F, h, w]` (for a pinned chunk the pinned first frame is
    /// included).
    pub latents: Tensor,
    /// The executed actions, in robot units.
    pub executed: ActionChunk,
}

impl ChunkRecord {
    /// Latent frames this chunk wrote (and by which `frame_st_id` advanced).
    pub fn frames(&self) -> usize {
        self.latents.dims().get(2).copied().unwrap_or(0)
    }
}

/// The persistent KV cache of one session. `clone()` is an O(1) snapshot.
#[derive(Debug, Clone)]
pub struct KvCache {
    segments: Arc<Vec<Segment>>,
    records: Arc<Vec<ChunkRecord>>,
    capacity: usize,
    frame_st_id: usize,
    /// Highest chunk index whose real tokens were (partly) evicted.
    evicted_through: Option<usize>,
    /// Most records kept (the oldest go first).
    record_limit: usize,
    /// Chunk index of `records[0]` (records of earlier chunks were dropped).
    first_record: usize,
    /// The pinned first frame of the chunk being generated, prepended to its real latents by
    /// cache construction (chunk 0, and the first chunk after a Prefix or Reset revision).
    pending_first_frame: Option<Tensor>,
}

impl KvCache {
    /// An empty cache holding at most `capacity` tokens.
    pub fn new(capacity: usize) -> Self {
        KvCache {
            segments: Arc::new(Vec::new()),
            records: Arc::new(Vec::new()),
            capacity,
            frame_st_id: 0,
            evicted_through: None,
            record_limit: usize::MAX,
            first_record: 0,
            pending_first_frame: None,
        }
    }

    /// This cache keeping at most `limit` chunk records (at least 1), the latest.
    pub fn with_record_limit(mut self, limit: usize) -> Self {
        self.record_limit = limit.max(1);
        self.prune_records();
        self
    }

    /// Most chunk records kept.
    pub fn record_limit(&self) -> usize {
        self.record_limit
    }

    /// Chunk index of the oldest record kept (0 while none was dropped).
    pub fn first_record_chunk(&self) -> usize {
        self.first_record
    }

    /// An empty cache with this one's capacity and record limit whose next chunk is
    /// `chunk`, starting at latent frame `frame_st_id` (native positions): where a replay of
    /// records that begin at `chunk` starts.
    pub fn empty_at(&self, chunk: usize, frame_st_id: usize) -> KvCache {
        KvCache {
            first_record: chunk,
            frame_st_id,
            ..KvCache::new(self.capacity).with_record_limit(self.record_limit)
        }
    }

    /// Distinct chunks with tokens in the cache (what it holds, the predicted entries of the
    /// chunk being generated included), as opposed to [`Self::num_chunks`].
    pub fn held_chunks(&self) -> usize {
        let mut n = 0;
        let mut last = None;
        for s in self.segments.iter().filter(|s| !s.is_empty()) {
            if last != Some(s.data.chunk) {
                n += 1;
                last = Some(s.data.chunk);
            }
        }
        n
    }

    fn prune_records(&mut self) {
        let excess = self.records.len().saturating_sub(self.record_limit);
        if excess > 0 {
            Arc::make_mut(&mut self.records).drain(..excess);
            self.first_record += excess;
        }
    }

    /// The O(1) snapshot (same as `clone`, named for readability at call sites).
    pub fn snapshot(&self) -> Self {
        self.clone()
    }

    /// Token capacity (the reference's slot pool size).
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Visible tokens.
    pub fn len(&self) -> usize {
        self.segments.iter().map(Segment::len).sum()
    }

    /// Whether the cache holds no token.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The segments in insertion order.
    pub fn segments(&self) -> &[Segment] {
        &self.segments
    }

    /// Completed chunks (cache construction done) since the cache was empty: the index of the
    /// next chunk. Records of the oldest may have been dropped (see [`Self::record_limit`]).
    pub fn num_chunks(&self) -> usize {
        self.first_record + self.records.len()
    }

    /// Records of the latest completed chunks: `records()[i]` is chunk
    /// `first_record_chunk() + i`.
    pub fn records(&self) -> &[ChunkRecord] {
        &self.records
    }

    /// Latent frame index where the next chunk starts.
    pub fn frame_st_id(&self) -> usize {
        self.frame_st_id
    }

    /// The pinned first frame of the chunk in progress, if any.
    pub fn pending_first_frame(&self) -> Option<&Tensor> {
        self.pending_first_frame.as_ref()
    }

    pub(crate) fn set_pending_first_frame(&mut self, frame: Option<Tensor>) {
        self.pending_first_frame = frame;
    }

    /// Bytes of K/V held by this cache (shared segments counted once per cache).
    pub fn bytes(&self) -> usize {
        self.segments.iter().map(|s| s.data.bytes()).sum()
    }

    /// Whether `truncate(chunk)` gives exactly what replaying chunks `0..=chunk` would:
    /// true when none of their real tokens was evicted.
    pub fn truncation_is_exact(&self, chunk: usize) -> bool {
        self.evicted_through.is_none_or(|e| e > chunk)
    }

    /// Keeps chunks `0..=chunk` (their real entries and records) and restores `frame_st_id`
    /// to the end of that chunk. Fails when the chunk does not exist or when tokens of the kept
    /// prefix were evicted (then rebuild it with [`crate::WorldActionModel::replay`]).
    pub fn truncate(&mut self, chunk: usize) -> Result<()> {
        self.keep_chunks(chunk + 1)
    }

    /// Keeps the first `n` chunks (`n = 0` empties the cache).
    pub fn keep_chunks(&mut self, n: usize) -> Result<()> {
        if n > self.num_chunks() {
            return Err(WamError::invalid(
                "chunk",
                format!(
                    "cannot keep {n} chunks: the cache has {} completed chunk(s)",
                    self.num_chunks()
                ),
            ));
        }
        if n > 0 && n - 1 < self.first_record {
            return Err(WamError::invalid(
                "chunk",
                format!(
                    "cannot keep chunks up to {}: records are kept from chunk {} on (record \
                     limit {})",
                    n - 1,
                    self.first_record,
                    self.record_limit
                ),
            ));
        }
        if n > 0 && !self.truncation_is_exact(n - 1) {
            return Err(WamError::invalid(
                "chunk",
                format!(
                    "tokens of chunks up to {} were evicted, so truncating to chunk {} is not \
                     exact; rebuild the prefix by replay",
                    self.evicted_through.unwrap_or_default(),
                    n - 1
                ),
            ));
        }
        let keep: Vec<Segment> = self
            .segments
            .iter()
            .filter(|s| s.data.chunk < n && s.data.kind == EntryKind::Real)
            .cloned()
            .collect();
        self.segments = Arc::new(keep);
        let records: Vec<ChunkRecord> =
            self.records[..n.saturating_sub(self.first_record)].to_vec();
        self.frame_st_id = records.last().map_or(0, |r| r.frame_start + r.frames());
        self.records = Arc::new(records);
        self.pending_first_frame = None;
        if n == 0 {
            self.evicted_through = None;
            self.first_record = 0;
        }
        Ok(())
    }

    /// Evicts the oldest tokens until `n` more fit (the reference does this before every
    /// forward pass, temporary or not).
    pub fn make_room(&mut self, n: usize) -> Result<()> {
        if n > self.capacity {
            return Err(WamError::invalid(
                "tokens",
                format!(
                    "a pass of {n} tokens does not fit a cache of {} tokens",
                    self.capacity
                ),
            ));
        }
        let mut len = self.len();
        if len + n <= self.capacity {
            return Ok(());
        }
        let segs = Arc::make_mut(&mut self.segments);
        while len + n > self.capacity {
            let need = len + n - self.capacity;
            let first = &mut segs[0];
            if first.data.kind == EntryKind::Real {
                let c = first.data.chunk;
                self.evicted_through = Some(self.evicted_through.map_or(c, |e| e.max(c)));
            }
            if first.len() <= need {
                len -= first.len();
                segs.remove(0);
            } else {
                first.start += need;
                len -= need;
            }
        }
        Ok(())
    }

    /// Appends a segment (after [`Self::make_room`] made space for it).
    pub fn push(&mut self, data: SegmentData) -> Result<()> {
        if self.len() + data.len > self.capacity {
            return Err(WamError::invalid(
                "tokens",
                "segment does not fit: call make_room first",
            ));
        }
        Arc::make_mut(&mut self.segments).push(Segment {
            data: Arc::new(data),
            start: 0,
        });
        Ok(())
    }

    /// Drops every predicted entry (first step of cache construction).
    pub fn drop_predicted(&mut self) {
        if self
            .segments
            .iter()
            .any(|s| s.data.kind == EntryKind::Predicted)
        {
            Arc::make_mut(&mut self.segments).retain(|s| s.data.kind == EntryKind::Real);
        }
    }

    /// Accounts for a pass whose K/V is never read (the action loop's final predicted write,
    /// which the next cache construction drops before anything attends to it): its eviction
    /// still happens, as in the reference.
    pub fn reserve_unread(&mut self, n: usize) -> Result<()> {
        // Nothing is written between that pass and the drop, so its eviction is its only effect.
        self.make_room(n)
    }

    pub(crate) fn finish_chunk(&mut self, record: ChunkRecord) {
        self.frame_st_id = record.frame_start + record.frames();
        Arc::make_mut(&mut self.records).push(record);
        self.prune_records();
        self.pending_first_frame = None;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};

    fn seg(chunk: usize, kind: EntryKind, len: usize, fill: f32) -> SegmentData {
        seg_as(chunk, kind, len, fill, DType::F32)
    }

    fn seg_as(chunk: usize, kind: EntryKind, len: usize, fill: f32, dt: DType) -> SegmentData {
        let t = (Tensor::ones((1, len, 4), DType::F32, &Device::Cpu).unwrap() * fill as f64)
            .unwrap()
            .to_dtype(dt)
            .unwrap();
        SegmentData {
            chunk,
            kind,
            modality: Modality::Video,
            rows: 1,
            len,
            kv: KvStore::Tensors {
                k: vec![t.clone()],
                v: vec![t],
            },
        }
    }

    fn record(frame_start: usize, frames: usize) -> ChunkRecord {
        ChunkRecord {
            frame_start,
            latents: Tensor::zeros((1, 1, frames, 1, 1), DType::F32, &Device::Cpu).unwrap(),
            executed: ActionChunk {
                data: vec![],
                steps: 0,
                channels: 0,
            },
        }
    }

    #[test]
    fn eviction_drops_oldest_and_trims_earliest_tokens() {
        let mut c = KvCache::new(10);
        c.make_room(4).unwrap();
        c.push(seg(0, EntryKind::Real, 4, 1.0)).unwrap();
        c.make_room(4).unwrap();
        c.push(seg(1, EntryKind::Real, 4, 2.0)).unwrap();
        // a temporary pass of 5 tokens evicts 3 tokens of the oldest entry
        c.make_room(5).unwrap();
        assert_eq!(c.len(), 5);
        assert_eq!(c.segments()[0].start, 3);
        assert_eq!(c.segments()[0].len(), 1);
        // chunk 0 lost tokens, so no prefix that keeps it truncates exactly
        assert!(!c.truncation_is_exact(0));
        assert!(!c.truncation_is_exact(1));
        // the next pass of 9 drops the trimmed entry entirely and trims chunk 1
        c.make_room(9).unwrap();
        assert_eq!(c.len(), 1);
        assert_eq!(c.segments().len(), 1);
        assert_eq!(c.segments()[0].data.chunk, 1);
        assert!(c.make_room(11).is_err());
    }

    #[test]
    fn bf16_segments_hold_half_the_bytes_and_evict_alike() {
        let fill = |dt| {
            let mut c = KvCache::new(10);
            for chunk in 0..2 {
                c.make_room(4).unwrap();
                c.push(seg_as(chunk, EntryKind::Real, 4, 1.5, dt)).unwrap();
            }
            c
        };
        let (mut full, mut half) = (fill(DType::F32), fill(DType::BF16));
        // 2 segments x (k, v) x 4 tokens x 4 values.
        assert_eq!(
            (full.bytes(), half.bytes()),
            (2 * 2 * 16 * 4, 2 * 2 * 16 * 2)
        );
        assert!(half
            .segments()
            .iter()
            .all(|s| s.data.dtype() == Dtype::Bf16));
        assert!(full.segments().iter().all(|s| s.data.dtype() == Dtype::F32));
        let snap = half.snapshot();
        for c in [&mut full, &mut half] {
            c.make_room(5).unwrap();
            assert_eq!((c.len(), c.segments()[0].start), (5, 3));
        }
        // A segment stays whole until its last token goes: bytes follow whole segments.
        assert_eq!(2 * half.bytes(), full.bytes());
        let k = half.segments()[0].k(0, 0).unwrap();
        assert_eq!((k.dims(), k.dtype()), (&[1usize, 4][..], DType::BF16));
        assert_eq!(snap.len(), 8, "the snapshot kept its tokens");
        assert_eq!(snap.bytes(), 2 * 2 * 16 * 2);
        // Packed bf16 segments say so too.
        let rows = vec![0.25f32; 3 * 4];
        let p = PackedKv::new(&rows, &rows, 3, 4, 1, 4, KvDtype::Bf16).unwrap();
        let packed = SegmentData {
            chunk: 0,
            kind: EntryKind::Real,
            modality: Modality::Action,
            rows: 1,
            len: 3,
            kv: KvStore::Packed(vec![vec![p.clone()]]),
        };
        assert_eq!((packed.dtype(), packed.bytes()), (Dtype::Bf16, p.bytes()));
    }

    #[test]
    fn snapshot_is_isolated_from_later_writes() {
        let mut c = KvCache::new(100);
        c.push(seg(0, EntryKind::Real, 4, 1.0)).unwrap();
        let snap = c.snapshot();
        c.push(seg(0, EntryKind::Predicted, 3, 2.0)).unwrap();
        assert_eq!(snap.len(), 4);
        assert_eq!(c.len(), 7);
        // the shared segment is the same allocation in both
        assert!(Arc::ptr_eq(&snap.segments()[0].data, &c.segments()[0].data));
        c.drop_predicted();
        assert_eq!(c.len(), 4);
    }

    #[test]
    fn records_are_bounded_and_chunk_indices_keep_counting() {
        let mut c = KvCache::new(100).with_record_limit(2);
        for i in 0..5 {
            c.make_room(4).unwrap();
            c.push(seg(i, EntryKind::Real, 4, 1.0)).unwrap();
            c.finish_chunk(record(2 * i, 2));
        }
        assert_eq!(c.num_chunks(), 5);
        assert_eq!(c.records().len(), 2);
        assert_eq!(c.first_record_chunk(), 3);
        assert_eq!(c.records()[0].frame_start, 6);
        assert_eq!(c.frame_st_id(), 10);
        assert_eq!(c.held_chunks(), 5);
        // Chunks whose record is gone cannot be kept; later ones can.
        assert!(c.snapshot().truncate(2).is_err());
        let mut t = c.snapshot();
        t.truncate(3).unwrap();
        assert_eq!(
            (t.num_chunks(), t.records().len(), t.frame_st_id()),
            (4, 1, 8)
        );
        assert_eq!(t.held_chunks(), 4);
        let mut e = c.snapshot();
        e.keep_chunks(0).unwrap();
        assert_eq!(
            (e.num_chunks(), e.first_record_chunk(), e.record_limit()),
            (0, 0, 2)
        );
        // A replay start: chunk 3 at frame 6, same limits.
        let r = c.empty_at(3, 6);
        assert_eq!((r.num_chunks(), r.frame_st_id(), r.capacity()), (3, 6, 100));
        assert!(r.is_empty() && r.records().is_empty());
        // Without a limit nothing is dropped.
        let mut u = KvCache::new(100);
        for i in 0..5 {
            u.finish_chunk(record(2 * i, 2));
        }
        assert_eq!((u.records().len(), u.first_record_chunk()), (5, 0));
    }

    #[test]
    fn truncate_restores_frame_start() {
        let mut c = KvCache::new(100);
        c.push(seg(0, EntryKind::Real, 4, 1.0)).unwrap();
        c.finish_chunk(record(0, 2));
        c.push(seg(1, EntryKind::Real, 4, 1.0)).unwrap();
        c.finish_chunk(record(2, 2));
        c.push(seg(2, EntryKind::Predicted, 4, 1.0)).unwrap();
        assert_eq!(c.frame_st_id(), 4);
        let mut t = c.snapshot();
        t.truncate(0).unwrap();
        assert_eq!(t.frame_st_id(), 2);
        assert_eq!(t.num_chunks(), 1);
        assert_eq!(t.len(), 4);
        assert!(t.truncate(3).is_err());
        let mut e = c.snapshot();
        e.keep_chunks(0).unwrap();
        assert!(e.is_empty());
        assert_eq!(e.frame_st_id(), 0);
        // the original is untouched
        assert_eq!(c.len(), 12);
    }
}
