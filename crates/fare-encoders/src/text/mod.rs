//! Text conditioning: the [`TextEncoder`] trait, the umT5 backend, the `precomputed` backend
//! (embeddings keyed by instruction in a safetensors file) and a bounded per-instruction LRU.

pub mod tokenizer;
pub mod umt5;

use std::collections::HashMap;
use std::path::Path;
use std::sync::{Arc, Mutex};

use candle_core::{DType, Device, Tensor};

use crate::error::{EncoderError, Result};
pub use tokenizer::Umt5Tokenizer;
pub use umt5::{Umt5Config, Umt5Encoder};

/// Text length of the real model (LingBot-VA pads umT5 output to 512 tokens).
pub const REAL_TEXT_LEN: usize = 512;
/// Default number of instructions kept by [`CachedTextEncoder`].
pub const DEFAULT_CACHE_CAPACITY: usize = 64;

/// What the server calls to turn an instruction into the transformer's text conditioning.
pub trait TextEncoder: Send + Sync {
    /// Tokens of the output (512 for the real model).
    fn text_len(&self) -> usize;
    /// Width of the output (4096 for umT5-XXL).
    fn text_dim(&self) -> usize;
    /// `[1, text_len, text_dim]`: the embedding of the real tokens, zero past them
    /// (LingBot-VA's `_get_t5_prompt_embeds`). The negative prompt is `""`.
    fn encode(&self, instruction: &str) -> Result<Tensor>;
}

/// Diffusers' `prompt_clean` without ftfy: HTML entities unescaped twice, whitespace runs
/// collapsed to one space, ends trimmed. (ftfy's mojibake repair is not reproduced; the
/// reference only applies it when ftfy is installed.)
pub fn prompt_clean(text: &str) -> String {
    let t = html_unescape(&html_unescape(text));
    t.split_whitespace().collect::<Vec<_>>().join(" ")
}

/// The HTML entities instructions realistically contain: `&amp; &lt; &gt; &quot; &apos; &nbsp;`
/// and numeric `&#NN;` / `&#xHH;`. Anything else is left as is.
fn html_unescape(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    let mut rest = s;
    while let Some(pos) = rest.find('&') {
        out.push_str(&rest[..pos]);
        rest = &rest[pos..];
        let end = rest.find(';').filter(|&e| e <= 10);
        let decoded = end.and_then(|e| {
            let name = &rest[1..e];
            let c = match name {
                "amp" => Some('&'),
                "lt" => Some('<'),
                "gt" => Some('>'),
                "quot" => Some('"'),
                "apos" => Some('\''),
                "nbsp" => Some('\u{a0}'),
                _ if name.starts_with("#x") || name.starts_with("#X") => {
                    u32::from_str_radix(&name[2..], 16)
                        .ok()
                        .and_then(char::from_u32)
                }
                _ if name.starts_with('#') => {
                    name[1..].parse::<u32>().ok().and_then(char::from_u32)
                }
                _ => None,
            };
            c.map(|c| (c, e))
        });
        match decoded {
            Some((c, e)) => {
                out.push(c);
                rest = &rest[e + 1..];
            }
            None => {
                out.push('&');
                rest = &rest[1..];
            }
        }
    }
    out.push_str(rest);
    out
}

/// Pads (with zeros) or checks an embedding of the real tokens `[L, D]` to `[1, text_len, D]`.
fn pad_to(emb: &Tensor, text_len: usize) -> Result<Tensor> {
    let (l, d) = emb.dims2()?;
    let emb = emb.narrow(0, 0, l.min(text_len))?;
    let out = if l < text_len {
        let z = Tensor::zeros((text_len - l, d), DType::F32, emb.device())?;
        Tensor::cat(&[&emb, &z], 0)?
    } else {
        emb
    };
    Ok(out.unsqueeze(0)?)
}

/// umT5 with its tokenizer.
#[derive(Debug)]
pub struct Umt5TextEncoder {
    tokenizer: Umt5Tokenizer,
    model: Umt5Encoder,
    text_len: usize,
}

impl Umt5TextEncoder {
    /// Combines a tokenizer and a model; `text_len` is the padded output length.
    pub fn new(tokenizer: Umt5Tokenizer, model: Umt5Encoder, text_len: usize) -> Result<Self> {
        if text_len == 0 {
            return Err(EncoderError::config(
                "<text encoder>",
                "text_len",
                "must be positive",
            ));
        }
        Ok(Self {
            tokenizer,
            model,
            text_len,
        })
    }

    /// Loads `root/tokenizer/tokenizer.json` and `root/text_encoder/` (the reference layout).
    pub fn from_checkpoint(root: &Path, text_len: usize, device: &Device) -> Result<Self> {
        let tokenizer = Umt5Tokenizer::from_file(&root.join("tokenizer").join("tokenizer.json"))?;
        let model = Umt5Encoder::from_dir(&root.join("text_encoder"), device)?;
        Self::new(tokenizer, model, text_len)
    }

    /// The model.
    pub fn model(&self) -> &Umt5Encoder {
        &self.model
    }

    /// Token ids the model sees for `instruction` (cleaned, with `</s>`, truncated).
    pub fn token_ids(&self, instruction: &str) -> Result<Vec<u32>> {
        self.tokenizer
            .encode(&prompt_clean(instruction), self.text_len)
    }
}

impl TextEncoder for Umt5TextEncoder {
    fn text_len(&self) -> usize {
        self.text_len
    }

    fn text_dim(&self) -> usize {
        self.model.config().d_model
    }

    fn encode(&self, instruction: &str) -> Result<Tensor> {
        let ids = self.token_ids(instruction)?;
        // Padded keys are masked out in the reference, so running the real tokens alone gives
        // the same values at the real positions; the rest is zeroed anyway.
        let h = self.model.forward(&ids, None)?.squeeze(0)?;
        pad_to(&h, self.text_len)
    }
}

/// Embeddings computed elsewhere (for deployments that cannot host umT5-XXL), keyed by the
/// cleaned instruction. Each tensor is `[L, D]` or `[1, L, D]` with `L <= text_len` (the real
/// tokens, or already padded); it is zero-padded to `text_len`. Include the key `""` for the
/// negative prompt.
#[derive(Debug)]
pub struct PrecomputedTextEncoder {
    table: HashMap<String, Tensor>,
    text_len: usize,
    text_dim: usize,
}

impl PrecomputedTextEncoder {
    /// Loads a safetensors file whose tensor names are instructions.
    pub fn from_file(path: &Path, text_len: usize, device: &Device) -> Result<Self> {
        let raw = candle_core::safetensors::load(path, device).map_err(|e| {
            EncoderError::Safetensors {
                path: path.to_path_buf(),
                reason: e.to_string(),
            }
        })?;
        Self::from_map(raw, text_len)
    }

    /// Builds from an in-memory map (same conventions as the file).
    pub fn from_map(raw: HashMap<String, Tensor>, text_len: usize) -> Result<Self> {
        let mut table = HashMap::with_capacity(raw.len());
        let mut text_dim = None;
        for (k, t) in raw {
            let t = match t.rank() {
                3 if t.dim(0)? == 1 => t.squeeze(0)?,
                2 => t,
                _ => {
                    return Err(EncoderError::TensorShape {
                        name: k,
                        expected: vec![text_len, text_dim.unwrap_or(0)],
                        actual: t.dims().to_vec(),
                    })
                }
            };
            let (l, d) = t.dims2()?;
            if l > text_len || *text_dim.get_or_insert(d) != d {
                return Err(EncoderError::TensorShape {
                    name: k,
                    expected: vec![text_len, text_dim.unwrap_or(d)],
                    actual: vec![l, d],
                });
            }
            table.insert(prompt_clean(&k), t.to_dtype(DType::F32)?);
        }
        let text_dim = text_dim.ok_or_else(|| {
            EncoderError::config("<precomputed>", "tensors", "the file holds no embeddings")
        })?;
        Ok(Self {
            table,
            text_len,
            text_dim,
        })
    }
}

impl TextEncoder for PrecomputedTextEncoder {
    fn text_len(&self) -> usize {
        self.text_len
    }

    fn text_dim(&self) -> usize {
        self.text_dim
    }

    fn encode(&self, instruction: &str) -> Result<Tensor> {
        let key = prompt_clean(instruction);
        let t = self
            .table
            .get(&key)
            .ok_or(EncoderError::UnknownInstruction(key))?;
        pad_to(t, self.text_len)
    }
}

#[derive(Debug, Default)]
struct Lru {
    map: HashMap<String, (Tensor, u64)>,
    clock: u64,
    hits: u64,
    misses: u64,
}

/// A bounded least-recently-used cache in front of any [`TextEncoder`], so each instruction
/// (and the negative prompt) is encoded once. Eviction scans for the oldest entry: O(capacity),
/// which is nothing next to one umT5 pass at the small capacities used.
#[derive(Debug)]
pub struct CachedTextEncoder<E> {
    inner: E,
    capacity: usize,
    lru: Mutex<Lru>,
}

/// Cache counters, for metrics and tests.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CacheStats {
    /// Lookups served from the cache.
    pub hits: u64,
    /// Lookups that ran the encoder.
    pub misses: u64,
    /// Entries held now.
    pub len: usize,
}

impl<E: TextEncoder> CachedTextEncoder<E> {
    /// Wraps `inner` with room for `capacity` instructions (at least 1).
    pub fn new(inner: E, capacity: usize) -> Self {
        Self {
            inner,
            capacity: capacity.max(1),
            lru: Mutex::new(Lru::default()),
        }
    }

    /// Hit/miss counters.
    pub fn stats(&self) -> CacheStats {
        let l = self.lru.lock().unwrap_or_else(|p| p.into_inner());
        CacheStats {
            hits: l.hits,
            misses: l.misses,
            len: l.map.len(),
        }
    }

    /// The wrapped encoder.
    pub fn inner(&self) -> &E {
        &self.inner
    }
}

impl<E: TextEncoder> TextEncoder for CachedTextEncoder<E> {
    fn text_len(&self) -> usize {
        self.inner.text_len()
    }

    fn text_dim(&self) -> usize {
        self.inner.text_dim()
    }

    fn encode(&self, instruction: &str) -> Result<Tensor> {
        let key = prompt_clean(instruction);
        {
            let mut l = self.lru.lock().unwrap_or_else(|p| p.into_inner());
            l.clock += 1;
            let now = l.clock;
            if let Some((t, used)) = l.map.get_mut(&key) {
                *used = now;
                let t = t.clone();
                l.hits += 1;
                return Ok(t);
            }
            l.misses += 1;
        }
        // Encode outside the lock: other sessions' cached lookups are not blocked meanwhile.
        let t = self.inner.encode(&key)?;
        let mut l = self.lru.lock().unwrap_or_else(|p| p.into_inner());
        if l.map.len() >= self.capacity && !l.map.contains_key(&key) {
            if let Some(oldest) = l
                .map
                .iter()
                .min_by_key(|(_, (_, u))| *u)
                .map(|(k, _)| k.clone())
            {
                l.map.remove(&oldest);
            }
        }
        let now = l.clock;
        l.map.insert(key, (t.clone(), now));
        Ok(t)
    }
}

/// A shared encoder, as a model holds one (`Arc<dyn TextEncoder>`).
impl<T: TextEncoder + ?Sized> TextEncoder for Arc<T> {
    fn text_len(&self) -> usize {
        (**self).text_len()
    }
    fn text_dim(&self) -> usize {
        (**self).text_dim()
    }
    fn encode(&self, instruction: &str) -> Result<Tensor> {
        (**self).encode(instruction)
    }
}
