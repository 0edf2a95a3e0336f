//! The GRM prompt template: text with `{task}` placeholders and one `<image>` marker per
//! image, in GRM order (reference start, reference end, BEFORE × views, AFTER × views).
//!
//! The embedded default is `config/grm_prompt.txt` (our own wording of the GRM structure:
//! the task inside a `<Task>` tag, one label line per image, calibration rules, output
//! format). Users can point `prompt_template` at the exact template of their checkpoint.

use std::borrow::Cow;
use std::path::Path;
use std::sync::Arc;

use serde::Serialize;

use crate::error::ConfigError;

/// The embedded default template (`config/grm_prompt.txt`).
pub const DEFAULT_TEMPLATE: &str = include_str!("../../../../config/grm_prompt.txt");
/// Where an image goes in the template.
pub const IMAGE_MARKER: &str = "<image>";
/// Replaced by the task instruction.
pub const TASK_MARKER: &str = "{task}";
/// Images before the BEFORE set: reference start and reference end.
pub const REFERENCE_IMAGES: usize = 2;

/// A parsed template: `images + 1` text segments around the image slots.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PromptTemplate {
    segments: Vec<String>,
}

/// One part of the user message's `content` array (OpenAI chat format).
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum ContentPart<'a> {
    /// A text part.
    Text {
        /// The text.
        text: Cow<'a, str>,
    },
    /// An image part.
    ImageUrl {
        /// The image.
        image_url: ImageUrl,
    },
}

/// `{"url": "data:image/jpeg;base64,..."}`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct ImageUrl {
    /// The data URL (shared with the image cache, so not copied per request).
    #[serde(serialize_with = "serialize_arc_str")]
    pub url: Arc<str>,
}

fn serialize_arc_str<S: serde::Serializer>(s: &Arc<str>, ser: S) -> Result<S::Ok, S::Error> {
    ser.serialize_str(s)
}

impl PromptTemplate {
    /// Parse a template. `field` names the config value in errors.
    ///
    /// Requirements: at least one `{task}`, and `2 + 2·V` `<image>` markers for V ≥ 1 views
    /// per set.
    pub fn parse(text: &str, field: &str) -> Result<Self, ConfigError> {
        let segments: Vec<String> = text.split(IMAGE_MARKER).map(str::to_owned).collect();
        let images = segments.len() - 1;
        if images < REFERENCE_IMAGES + 2 || (images - REFERENCE_IMAGES) % 2 != 0 {
            return Err(ConfigError::invalid(
                field,
                format!(
                    "the template needs 2 + 2·views `{IMAGE_MARKER}` markers (reference start, \
                     reference end, BEFORE views, AFTER views), found {images}"
                ),
            ));
        }
        if !text.contains(TASK_MARKER) {
            return Err(ConfigError::invalid(
                field,
                format!("the template must contain `{TASK_MARKER}` for the instruction"),
            ));
        }
        Ok(PromptTemplate { segments })
    }

    /// Read and parse a template file.
    pub fn load(path: &Path, field: &str) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|e| ConfigError::TemplateRead {
            field: field.to_owned(),
            path: path.display().to_string(),
            detail: e.to_string(),
        })?;
        Self::parse(&text, field)
    }

    /// The embedded default.
    pub fn embedded() -> Self {
        // The embedded file is checked by a unit test.
        Self::parse(DEFAULT_TEMPLATE, "embedded grm_prompt.txt")
            .unwrap_or_else(|e| unreachable!("embedded template is invalid: {e}"))
    }

    /// Number of image slots.
    pub fn images(&self) -> usize {
        self.segments.len() - 1
    }

    /// Views per BEFORE/AFTER set.
    pub fn views(&self) -> usize {
        (self.images() - REFERENCE_IMAGES) / 2
    }

    /// The message content: text segments (with `{task}` replaced; empty ones skipped)
    /// interleaved with `images`, which must hold exactly [`Self::images`] data URLs.
    pub fn render<'a>(&'a self, task: &str, images: &[Arc<str>]) -> Vec<ContentPart<'a>> {
        debug_assert_eq!(images.len(), self.images());
        let mut parts = Vec::with_capacity(self.segments.len() + images.len());
        for (i, seg) in self.segments.iter().enumerate() {
            if !seg.is_empty() {
                let text = if seg.contains(TASK_MARKER) {
                    Cow::Owned(seg.replace(TASK_MARKER, task))
                } else {
                    Cow::Borrowed(seg.as_str())
                };
                parts.push(ContentPart::Text { text });
            }
            if let Some(url) = images.get(i) {
                parts.push(ContentPart::ImageUrl {
                    image_url: ImageUrl { url: url.clone() },
                });
            }
        }
        parts
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn embedded_template_has_grm_structure() {
        let t = PromptTemplate::embedded();
        assert_eq!(t.images(), 8);
        assert_eq!(t.views(), 3);
        let urls: Vec<Arc<str>> = (0..8).map(|i| Arc::from(format!("u{i}"))).collect();
        let parts = t.render("open the drawer", &urls);
        // The images go in order. The label line before each is checked against the GRM
        // labels (`DEFAULT_LABELS`) by the endpoint tests' fake server, on every request.
        let mut seen = 0;
        for p in &parts {
            if let ContentPart::ImageUrl { image_url } = p {
                assert_eq!(&*image_url.url, format!("u{seen}"));
                seen += 1;
            }
        }
        assert_eq!(seen, 8);
        let ContentPart::Text { text } = &parts[0] else {
            panic!()
        };
        assert!(text.contains("<Task>\nopen the drawer\n"));
        assert!(!text.contains(TASK_MARKER));
        let json = serde_json::to_value(&parts[1]).unwrap();
        assert_eq!(json["type"], "image_url");
        assert_eq!(json["image_url"]["url"], "u0");
        assert_eq!(serde_json::to_value(&parts[0]).unwrap()["type"], "text");
    }

    #[test]
    fn instruction_cannot_inject_images() {
        let t = PromptTemplate::embedded();
        let urls: Vec<Arc<str>> = (0..8).map(|i| Arc::from(format!("u{i}"))).collect();
        let parts = t.render("say <image> twice", &urls);
        let images = parts
            .iter()
            .filter(|p| matches!(p, ContentPart::ImageUrl { .. }))
            .count();
        assert_eq!(images, 8);
    }

    #[test]
    fn bad_templates() {
        for bad in [
            "{task} <image> <image> <image>",
            "{task} <image><image><image><image><image>",
            "no task <image><image><image><image>",
        ] {
            assert!(matches!(
                PromptTemplate::parse(bad, "f"),
                Err(ConfigError::Invalid { ref field, .. }) if field == "f"
            ));
        }
        let t = PromptTemplate::parse("{task}<image><image><image><image>", "f").unwrap();
        assert_eq!(t.views(), 1);
        let urls: Vec<Arc<str>> = (0..4).map(|i| Arc::from(format!("u{i}"))).collect();
        // Empty segments between adjacent markers are skipped.
        assert_eq!(t.render("x", &urls).len(), 5);
        assert!(matches!(
            PromptTemplate::load(Path::new("/nonexistent/t.txt"), "f"),
            Err(ConfigError::TemplateRead { .. })
        ));
    }
}
