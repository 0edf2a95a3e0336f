//! The output files: the drawing rasterised to PNG (the thumbnails blitted into the
//! bitmap) or written as SVG (the thumbnails embedded as base64 PNGs).

use std::io::Cursor;
use std::path::Path;

use anyhow::{bail, Context, Result};
use base64::Engine as _;
use image::ImageEncoder as _;
use plotters::backend::RGBPixel;
use plotters::prelude::*;

use super::draw::{draw, image_height, thumbnails};
use super::{register_fonts, PlotSummary, TracedEpisode, MIN_WIDTH};

/// Draws `ep` to `out` (`.png` or `.svg`, by extension) at `width` pixels.
pub fn render(ep: &TracedEpisode, out: &Path, width: u32) -> Result<PlotSummary> {
    if width < MIN_WIDTH {
        bail!("--width: at least {MIN_WIDTH} pixels, got {width}");
    }
    let ext = out
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase);
    register_fonts();
    let height = image_height(ep);
    let thumbs = thumbnails(ep);
    match ext.as_deref() {
        Some("png") => {
            let mut buf = vec![0u8; (width * height * 3) as usize];
            let summary = {
                let root =
                    BitMapBackend::with_buffer(&mut buf, (width, height)).into_drawing_area();
                let (summary, slots) = draw(&root, ep, &thumbs)?;
                for (x, y, r, j) in slots {
                    let img = &thumbs[r][j].1;
                    let elem = BitMapElement::<_, RGBPixel>::with_owned_buffer(
                        (x, y),
                        (img.width(), img.height()),
                        img.as_raw().clone(),
                    )
                    .context("thumbnail buffer")?;
                    root.draw(&elem)
                        .map_err(|e| anyhow::anyhow!("drawing: {e:?}"))?;
                }
                root.present()
                    .map_err(|e| anyhow::anyhow!("drawing: {e:?}"))?;
                summary
            };
            // Best compression with adaptive filters: the plot is mostly flat colour.
            let file = std::fs::File::create(out)
                .with_context(|| format!("cannot write {}", out.display()))?;
            image::codecs::png::PngEncoder::new_with_quality(
                std::io::BufWriter::new(file),
                image::codecs::png::CompressionType::Best,
                image::codecs::png::FilterType::Adaptive,
            )
            .write_image(&buf, width, height, image::ExtendedColorType::Rgb8)
            .with_context(|| format!("cannot write {}", out.display()))?;
            Ok(summary)
        }
        Some("svg") => {
            let mut svg = String::new();
            let (summary, slots) = {
                let root = SVGBackend::with_string(&mut svg, (width, height)).into_drawing_area();
                let drawn = draw(&root, ep, &thumbs)?;
                root.present()
                    .map_err(|e| anyhow::anyhow!("drawing: {e:?}"))?;
                drawn
            };
            // plotters' SVG backend would blit pixel by pixel; embed PNGs instead.
            let mut images = String::new();
            for (x, y, r, j) in slots {
                let img = &thumbs[r][j].1;
                let mut png = Vec::new();
                img.write_to(&mut Cursor::new(&mut png), image::ImageFormat::Png)?;
                images.push_str(&format!(
                    "<image x=\"{x}\" y=\"{y}\" width=\"{}\" height=\"{}\" href=\"data:image/png;base64,{}\"/>\n",
                    img.width(),
                    img.height(),
                    base64::engine::general_purpose::STANDARD.encode(&png)
                ));
            }
            let end = svg
                .rfind("</svg>")
                .context("the SVG backend wrote no </svg>")?;
            svg.insert_str(end, &images);
            std::fs::write(out, svg).with_context(|| format!("cannot write {}", out.display()))?;
            Ok(summary)
        }
        _ => bail!("-o {}: the output must end in .png or .svg", out.display()),
    }
}
