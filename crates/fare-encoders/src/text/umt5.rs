//! The umT5 encoder (transformers' `UMT5EncoderModel`) in candle: T5-style RMS norms, gated
//! GELU feed-forward, unscaled attention with a relative position bias in **every** layer
//! (the difference from T5, where only layer 0 has one).

use std::path::Path;

use candle_core::{Device, Tensor, D};
use serde_json::{json, Value};

use crate::config_util::{read_json, Fields};
use crate::error::{EncoderError, Result};
use crate::weights::{Scope, TensorStore};

/// `UMT5Config` fields the encoder uses (transformers' names).
#[derive(Debug, Clone, PartialEq)]
pub struct Umt5Config {
    /// Embedding rows (`vocab_size`, 256384 for umT5-XXL).
    pub vocab_size: usize,
    /// Width (`d_model`, 4096) = the text embedding dim the transformer sees.
    pub d_model: usize,
    /// Per-head dim (`d_kv`, 64).
    pub d_kv: usize,
    /// Feed-forward width (`d_ff`, 10240).
    pub d_ff: usize,
    /// Encoder layers (`num_layers`, 24).
    pub num_layers: usize,
    /// Heads (`num_heads`, 64).
    pub num_heads: usize,
    /// Relative-position buckets (`relative_attention_num_buckets`, 32).
    pub relative_attention_num_buckets: usize,
    /// Distance beyond which buckets saturate (`relative_attention_max_distance`, 128).
    pub relative_attention_max_distance: usize,
    /// RMS norm epsilon (`layer_norm_epsilon`, 1e-6).
    pub layer_norm_epsilon: f64,
    /// `feed_forward_proj`: `gated-gelu` (umT5), `gated-relu`, `relu` or `gelu`.
    pub feed_forward_proj: String,
}

impl Umt5Config {
    /// Reads `config.json`.
    pub fn from_file(path: &Path) -> Result<Self> {
        let v = read_json(path)?;
        Self::from_value(&v, &path.display().to_string())
    }

    /// Parses a config object (transformers' defaults where a field is absent).
    pub fn from_value(v: &Value, origin: &str) -> Result<Self> {
        let f = Fields::new(v, origin)?;
        let cfg = Self {
            vocab_size: f.usize_or("vocab_size", 250112)?,
            d_model: f.usize_or("d_model", 512)?,
            d_kv: f.usize_or("d_kv", 64)?,
            d_ff: f.usize_or("d_ff", 1024)?,
            num_layers: f.usize_or("num_layers", 8)?,
            num_heads: f.usize_or("num_heads", 6)?,
            relative_attention_num_buckets: f.usize_or("relative_attention_num_buckets", 32)?,
            relative_attention_max_distance: f.usize_or("relative_attention_max_distance", 128)?,
            layer_norm_epsilon: f.f64_or("layer_norm_epsilon", 1e-6)?,
            feed_forward_proj: f.string_or("feed_forward_proj", "gated-gelu")?,
        };
        for (name, val) in [
            ("vocab_size", cfg.vocab_size),
            ("d_model", cfg.d_model),
            ("d_kv", cfg.d_kv),
            ("d_ff", cfg.d_ff),
            ("num_layers", cfg.num_layers),
            ("num_heads", cfg.num_heads),
        ] {
            f.check(val > 0, name, "must be positive")?;
        }
        f.check(
            cfg.relative_attention_num_buckets >= 4,
            "relative_attention_num_buckets",
            "need at least 4 buckets",
        )?;
        f.check(
            cfg.relative_attention_max_distance > cfg.relative_attention_num_buckets / 4,
            "relative_attention_max_distance",
            "must exceed num_buckets / 4",
        )?;
        f.check(
            matches!(
                cfg.feed_forward_proj.as_str(),
                "gated-gelu" | "gated-relu" | "relu" | "gelu"
            ),
            "feed_forward_proj",
            format!("unsupported `{}`", cfg.feed_forward_proj),
        )?;
        Ok(cfg)
    }

    /// The transformers `config.json`.
    pub fn to_json(&self) -> Value {
        json!({
            "architectures": ["UMT5EncoderModel"],
            "model_type": "umt5",
            "vocab_size": self.vocab_size,
            "d_model": self.d_model,
            "d_kv": self.d_kv,
            "d_ff": self.d_ff,
            "num_layers": self.num_layers,
            "num_decoder_layers": self.num_layers,
            "num_heads": self.num_heads,
            "relative_attention_num_buckets": self.relative_attention_num_buckets,
            "relative_attention_max_distance": self.relative_attention_max_distance,
            "dropout_rate": 0.0,
            "layer_norm_epsilon": self.layer_norm_epsilon,
            "feed_forward_proj": self.feed_forward_proj,
            "is_encoder_decoder": true,
            "pad_token_id": 0,
            "eos_token_id": 1,
            "decoder_start_token_id": 0,
            "tie_word_embeddings": false,
            "scalable_attention": true,
        })
    }

    fn gated(&self) -> bool {
        self.feed_forward_proj.starts_with("gated-")
    }
}

/// T5's relative position bucket for a bidirectional encoder, computed as transformers does
/// (the log in f32, truncated toward zero).
pub fn relative_position_bucket(
    relative_position: i64,
    num_buckets: usize,
    max_distance: usize,
) -> usize {
    let half = (num_buckets / 2) as i64;
    let mut bucket = if relative_position > 0 { half } else { 0 };
    let rel = relative_position.abs();
    let max_exact = half / 2;
    if rel < max_exact {
        bucket += rel;
    } else {
        let denom = ((max_distance as f64) / (max_exact as f64)).ln() as f32;
        let ratio = ((rel as f32) / (max_exact as f32)).ln() / denom * ((half - max_exact) as f32);
        bucket += (max_exact + ratio as i64).min(half - 1);
    }
    bucket as usize
}

#[derive(Debug)]
struct Layer {
    ln_attn: Tensor,
    q: Tensor,
    k: Tensor,
    v: Tensor,
    o: Tensor,
    /// `[buckets, heads]`
    rel_bias: Tensor,
    ln_ff: Tensor,
    wi_0: Tensor,
    wi_1: Option<Tensor>,
    wo: Tensor,
}

/// `UMT5EncoderModel`.
#[derive(Debug)]
pub struct Umt5Encoder {
    cfg: Umt5Config,
    embed: Tensor,
    layers: Vec<Layer>,
    final_ln: Tensor,
    device: Device,
}

fn linear(x: &Tensor, w: &Tensor) -> Result<Tensor> {
    Ok(x.broadcast_matmul(&w.t()?)?)
}

impl Umt5Encoder {
    /// Builds the encoder from tensors under transformers' names (`shared.weight` or
    /// `encoder.embed_tokens.weight`, `encoder.block.N.layer.0.SelfAttention.q.weight`, ...).
    pub fn new(cfg: Umt5Config, store: &TensorStore) -> Result<Self> {
        let (d, inner, ff) = (cfg.d_model, cfg.num_heads * cfg.d_kv, cfg.d_ff);
        let embed_shape = [cfg.vocab_size, d];
        let embed =
            if store.contains("shared.weight") || !store.contains("encoder.embed_tokens.weight") {
                store.get("shared.weight", &embed_shape)?
            } else {
                store.get("encoder.embed_tokens.weight", &embed_shape)?
            };
        let enc = store.pp("encoder");
        let mut layers = Vec::with_capacity(cfg.num_layers);
        for i in 0..cfg.num_layers {
            let b: Scope = enc.pp(format!("block.{i}"));
            let sa = b.pp("layer.0.SelfAttention");
            let ffl = b.pp("layer.1");
            let dr = ffl.pp("DenseReluDense");
            let (wi_0, wi_1) = if cfg.gated() {
                (
                    dr.get("wi_0.weight", &[ff, d])?,
                    Some(dr.get("wi_1.weight", &[ff, d])?),
                )
            } else {
                (dr.get("wi.weight", &[ff, d])?, None)
            };
            layers.push(Layer {
                ln_attn: b.get("layer.0.layer_norm.weight", &[d])?,
                q: sa.get("q.weight", &[inner, d])?,
                k: sa.get("k.weight", &[inner, d])?,
                v: sa.get("v.weight", &[inner, d])?,
                o: sa.get("o.weight", &[d, inner])?,
                rel_bias: sa.get(
                    "relative_attention_bias.weight",
                    &[cfg.relative_attention_num_buckets, cfg.num_heads],
                )?,
                ln_ff: ffl.get("layer_norm.weight", &[d])?,
                wi_0,
                wi_1,
                wo: dr.get("wo.weight", &[d, ff])?,
            });
        }
        let final_ln = enc.get("final_layer_norm.weight", &[d])?;
        Ok(Self {
            cfg,
            embed,
            layers,
            final_ln,
            device: store.device().clone(),
        })
    }

    /// Loads `dir/config.json` and `dir/model.safetensors` (or its shards).
    pub fn from_dir(dir: &Path, device: &Device) -> Result<Self> {
        let cfg = Umt5Config::from_file(&dir.join("config.json"))?;
        let store = TensorStore::open_dir(dir, "model", device)?;
        Self::new(cfg, &store)
    }

    /// The configuration.
    pub fn config(&self) -> &Umt5Config {
        &self.cfg
    }

    fn rms(&self, x: &Tensor, w: &Tensor) -> Result<Tensor> {
        let var = x.sqr()?.mean_keepdim(D::Minus1)?;
        let y = x.broadcast_div(&(var + self.cfg.layer_norm_epsilon)?.sqrt()?)?;
        Ok(y.broadcast_mul(w)?)
    }

    /// `[1, heads, L, L]` bias for layer `layer`.
    fn position_bias(&self, layer: &Layer, len: usize) -> Result<Tensor> {
        let nb = self.cfg.relative_attention_num_buckets;
        let md = self.cfg.relative_attention_max_distance;
        let mut idx = Vec::with_capacity(len * len);
        for q in 0..len as i64 {
            for k in 0..len as i64 {
                idx.push(relative_position_bucket(k - q, nb, md) as u32);
            }
        }
        let idx = Tensor::from_vec(idx, len * len, &self.device)?;
        let h = self.cfg.num_heads;
        Ok(layer
            .rel_bias
            .index_select(&idx, 0)? // [L*L, H]
            .reshape((len, len, h))?
            .permute((2, 0, 1))?
            .unsqueeze(0)?)
    }

    /// Last hidden state `[1, L, d_model]` for token ids; `mask` (1 = real, 0 = padding) hides
    /// padded keys exactly as transformers' bidirectional mask does.
    pub fn forward(&self, ids: &[u32], mask: Option<&[u32]>) -> Result<Tensor> {
        let len = ids.len();
        if len == 0 {
            return Err(EncoderError::Tokenizer("empty token sequence".into()));
        }
        if let Some(bad) = ids.iter().find(|&&i| i as usize >= self.cfg.vocab_size) {
            return Err(EncoderError::Tokenizer(format!(
                "token id {bad} outside the vocabulary of {}",
                self.cfg.vocab_size
            )));
        }
        let (h, dk) = (self.cfg.num_heads, self.cfg.d_kv);
        let idx = Tensor::from_slice(ids, len, &self.device)?;
        let mut x = self.embed.index_select(&idx, 0)?.unsqueeze(0)?; // [1, L, d]
        let mask_add = match mask {
            Some(m) => {
                if m.len() != len {
                    return Err(EncoderError::Tokenizer(format!(
                        "mask has {} entries for {len} tokens",
                        m.len()
                    )));
                }
                let v: Vec<f32> = m
                    .iter()
                    .map(|&b| if b > 0 { 0.0 } else { f32::MIN })
                    .collect();
                Some(Tensor::from_vec(v, (1, 1, 1, len), &self.device)?)
            }
            None => None,
        };
        for layer in &self.layers {
            let y = self.rms(&x, &layer.ln_attn)?;
            let split = |w: &Tensor| -> Result<Tensor> {
                Ok(linear(&y, w)?
                    .reshape((1, len, h, dk))?
                    .transpose(1, 2)?
                    .contiguous()?)
            };
            let (q, k, v) = (split(&layer.q)?, split(&layer.k)?, split(&layer.v)?);
            let mut scores = q
                .matmul(&k.t()?)?
                .broadcast_add(&self.position_bias(layer, len)?)?;
            if let Some(m) = &mask_add {
                scores = scores.broadcast_add(m)?;
            }
            let probs = candle_nn::ops::softmax_last_dim(&scores)?;
            let att = probs
                .matmul(&v)?
                .transpose(1, 2)?
                .reshape((1, len, h * dk))?;
            x = (x + linear(&att, &layer.o)?)?;
            let y = self.rms(&x, &layer.ln_ff)?;
            let a = linear(&y, &layer.wi_0)?;
            let hidden = match (&layer.wi_1, self.cfg.feed_forward_proj.as_str()) {
                (Some(w1), "gated-gelu") => (a.gelu()? * linear(&y, w1)?)?,
                (Some(w1), _) => (a.relu()? * linear(&y, w1)?)?,
                (None, "gelu") => a.gelu_erf()?,
                (None, _) => a.relu()?,
            };
            x = (x + linear(&hidden, &layer.wo)?)?;
        }
        self.rms(&x, &self.final_ln)
    }
}
