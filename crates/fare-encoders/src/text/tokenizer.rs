//! The umT5 tokenizer: loaded from `tokenizer.json` with the `tokenizers` crate, plus a
//! generator of a small SentencePiece-style (Unigram + Metaspace) `tokenizer.json` for the
//! random-weight presets, with the umT5 special ids (`<pad>` 0, `</s>` 1, `<unk>` 2).

use std::path::Path;

use serde_json::{json, Value};
use tokenizers::Tokenizer;

use crate::error::{EncoderError, Result};

/// Padding token id of T5 tokenizers.
pub const PAD_ID: u32 = 0;
/// End-of-sequence token id, appended to every instruction.
pub const EOS_ID: u32 = 1;
/// Unknown-piece id.
pub const UNK_ID: u32 = 2;
/// SentencePiece's word-boundary marker.
const SPIECE_UNDERLINE: &str = "\u{2581}";

/// Words of robot instructions that get a whole piece in the generated vocabulary (the rest
/// falls back to single characters). Order fixes the ids: never reorder, only append.
const PRESET_WORDS: &[&str] = &[
    "the",
    "a",
    "an",
    "and",
    "to",
    "of",
    "on",
    "in",
    "into",
    "onto",
    "from",
    "with",
    "then",
    "it",
    "pick",
    "place",
    "put",
    "up",
    "down",
    "lift",
    "move",
    "push",
    "pull",
    "open",
    "close",
    "stack",
    "grab",
    "hand",
    "over",
    "press",
    "turn",
    "rotate",
    "shake",
    "pour",
    "hang",
    "beat",
    "left",
    "right",
    "arm",
    "arms",
    "both",
    "red",
    "green",
    "blue",
    "yellow",
    "black",
    "white",
    "block",
    "blocks",
    "cube",
    "cup",
    "cups",
    "bowl",
    "bowls",
    "bottle",
    "bottles",
    "drawer",
    "shelf",
    "table",
    "box",
    "plate",
    "mug",
    "shoe",
    "shoes",
    "hammer",
    "button",
    "object",
    "objects",
    "microwave",
    "laptop",
    "phone",
    "stamp",
    "seal",
    "tower",
    "basket",
    "rack",
    "towel",
    "top",
];

/// Single characters that get their own piece (with and without the word marker).
const PRESET_CHARS: &str =
    "abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789.,;:!?'\"-()/&";

/// Builds the generated `tokenizer.json` (deterministic; the same bytes every time).
pub fn preset_tokenizer_json() -> Value {
    let mut vocab: Vec<(String, f64)> = vec![
        ("<pad>".into(), 0.0),
        ("</s>".into(), 0.0),
        ("<unk>".into(), 0.0),
        (SPIECE_UNDERLINE.into(), -2.0),
    ];
    for (i, w) in PRESET_WORDS.iter().enumerate() {
        // Whole words beat any split into characters; earlier words score slightly higher.
        vocab.push((format!("{SPIECE_UNDERLINE}{w}"), -3.0 - i as f64 * 0.01));
    }
    for (i, c) in PRESET_CHARS.chars().enumerate() {
        vocab.push((format!("{SPIECE_UNDERLINE}{c}"), -8.0 - i as f64 * 0.01));
        vocab.push((c.to_string(), -9.0 - i as f64 * 0.01));
    }
    let special = |id: u32, content: &str| {
        json!({"id": id, "content": content, "single_word": false, "lstrip": false,
               "rstrip": false, "normalized": false, "special": true})
    };
    let metaspace = json!({"type": "Metaspace", "replacement": SPIECE_UNDERLINE,
                           "prepend_scheme": "always", "split": true});
    json!({
        "version": "1.0",
        "truncation": null,
        "padding": null,
        "added_tokens": [special(PAD_ID, "<pad>"), special(EOS_ID, "</s>"), special(UNK_ID, "<unk>")],
        "normalizer": {"type": "Sequence", "normalizers": [
            {"type": "NFKC"},
            {"type": "Replace", "pattern": {"Regex": " {2,}"}, "content": " "}
        ]},
        "pre_tokenizer": metaspace,
        "post_processor": {
            "type": "TemplateProcessing",
            "single": [{"Sequence": {"id": "A", "type_id": 0}}, {"SpecialToken": {"id": "</s>", "type_id": 0}}],
            "pair": [{"Sequence": {"id": "A", "type_id": 0}}, {"SpecialToken": {"id": "</s>", "type_id": 0}},
                     {"Sequence": {"id": "B", "type_id": 0}}, {"SpecialToken": {"id": "</s>", "type_id": 0}}],
            "special_tokens": {"</s>": {"id": "</s>", "ids": [EOS_ID], "tokens": ["</s>"]}}
        },
        "decoder": metaspace,
        "model": {"type": "Unigram", "unk_id": UNK_ID, "vocab": vocab, "byte_fallback": false}
    })
}

/// Number of pieces of the generated vocabulary (the preset models' `vocab_size` covers it).
pub fn preset_vocab_len() -> usize {
    4 + PRESET_WORDS.len() + 2 * PRESET_CHARS.chars().count()
}

/// `tokenizer_config.json` so transformers' `T5TokenizerFast.from_pretrained` also reads the folder.
pub fn preset_tokenizer_config(max_len: usize) -> Value {
    json!({
        "tokenizer_class": "T5Tokenizer",
        "model_max_length": max_len,
        "pad_token": "<pad>",
        "eos_token": "</s>",
        "unk_token": "<unk>",
        "extra_ids": 0,
        "additional_special_tokens": []
    })
}

/// A loaded tokenizer.
pub struct Umt5Tokenizer {
    inner: Tokenizer,
}

impl std::fmt::Debug for Umt5Tokenizer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Umt5Tokenizer").finish_non_exhaustive()
    }
}

impl Umt5Tokenizer {
    /// Loads `tokenizer.json`. Padding and truncation settings stored in the file are
    /// dropped: [`Umt5Tokenizer::encode`] truncates itself and the output is padded after the
    /// model, as the reference does.
    pub fn from_file(path: &Path) -> Result<Self> {
        let inner = Tokenizer::from_file(path)
            .map_err(|e| EncoderError::Tokenizer(format!("{}: {e}", path.display())))?;
        Ok(Self::plain(inner))
    }

    fn plain(mut inner: Tokenizer) -> Self {
        inner.with_padding(None);
        // Clearing truncation cannot fail (only setting a too-small max length can).
        let _ = inner.with_truncation(None);
        Self { inner }
    }

    /// Parses a `tokenizer.json` held in memory.
    pub fn from_json(json: &str) -> Result<Self> {
        let inner = json
            .parse::<Tokenizer>()
            .map_err(|e| EncoderError::Tokenizer(e.to_string()))?;
        Ok(Self::plain(inner))
    }

    /// The generated preset tokenizer, without touching the file system.
    pub fn preset() -> Result<Self> {
        Self::from_json(&preset_tokenizer_json().to_string())
    }

    /// Token ids of `text` with the special tokens of the file's post-processor (`</s>`),
    /// truncated to `max_len` keeping the final `</s>`, as transformers' `truncation=True` does.
    pub fn encode(&self, text: &str, max_len: usize) -> Result<Vec<u32>> {
        let enc = self
            .inner
            .encode(text, true)
            .map_err(|e| EncoderError::Tokenizer(e.to_string()))?;
        let mut ids = enc.get_ids().to_vec();
        if ids.len() > max_len {
            let ends_with_eos = ids.last() == Some(&EOS_ID);
            ids.truncate(max_len);
            if ends_with_eos && max_len > 0 {
                ids[max_len - 1] = EOS_ID;
            }
        }
        Ok(ids)
    }
}
