//! The model tools of the `fare` binary: `init-tiny` (write a random-weight checkpoint in the
//! reference layout), `check-parity` (compare the model with a parity fixture) and
//! `progress-probe` (one GRM estimate against an OpenAI-compatible endpoint).

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use fare_progress::probe::{progress_probe, ProbeOptions, ProbeResult};
use fare_server::config::{Config, ServeArgs};

/// `config/tiny.toml`: the run settings the `tiny` preset is meant for.
pub const TINY_TOML: &str = include_str!("../../../config/tiny.toml");
/// `config/bench.toml`: the run settings the `bench` preset is meant for.
pub const BENCH_TOML: &str = include_str!("../../../config/bench.toml");
/// Name of the config file `init-tiny` writes beside the checkpoint.
pub const CHECKPOINT_CONFIG: &str = "fare.toml";

/// Writes `out/transformer/`, `out/vae/`, `out/text_encoder/`, `out/tokenizer/` for `preset`
/// (random weights from `seed`, the reference tensor names and config files) and
/// `out/fare.toml`, a config serving that folder with the preset's run settings. Returns the
/// files written (relative to `out`).
pub fn init_checkpoint(preset: &str, seed: u64, out: &Path) -> Result<Vec<PathBuf>> {
    let wp: fare_wam::Preset = preset.parse().map_err(anyhow::Error::msg)?;
    let ep: fare_encoders::Preset = preset.parse().map_err(anyhow::Error::msg)?;
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    fare_wam::write_preset_checkpoint(wp, seed, out).context("writing transformer/")?;
    fare_encoders::presets::write_checkpoint(ep, seed, out)
        .context("writing vae/, text_encoder/, tokenizer/")?;
    // The config: the preset's run settings (tiny.toml for tiny, the embedded default for
    // small), serving this folder.
    let mut table: toml::Table = match preset {
        "tiny" => TINY_TOML.parse().context("config/tiny.toml")?,
        "bench" => BENCH_TOML.parse().context("config/bench.toml")?,
        _ => toml::Table::new(),
    };
    let abs = std::fs::canonicalize(out).unwrap_or_else(|_| out.to_path_buf());
    let model = table
        .entry("model")
        .or_insert_with(|| toml::Value::Table(toml::Table::new()));
    if let toml::Value::Table(m) = model {
        m.remove("preset");
        m.insert("source".into(), "dir".into());
        m.insert("dir".into(), abs.display().to_string().into());
    }
    let text = format!(
        "# Written by `fare init-tiny --preset {preset}`: serves this folder's random-weight\n\
         # checkpoint with the preset's run settings.\n#   fare serve --config {}\n\n{}",
        abs.join(CHECKPOINT_CONFIG).display(),
        toml::to_string(&table).context("serialising the config")?
    );
    // Check that it loads as a fare config before writing it.
    Config::from_layers(Some((CHECKPOINT_CONFIG, &text)), &ServeArgs::default())
        .context("the written config does not validate")?;
    std::fs::write(out.join(CHECKPOINT_CONFIG), text)?;
    let mut files = Vec::new();
    collect_files(out, out, &mut files)?;
    files.sort();
    Ok(files)
}

fn collect_files(root: &Path, dir: &Path, out: &mut Vec<PathBuf>) -> Result<()> {
    for e in std::fs::read_dir(dir)? {
        let p = e?.path();
        if p.is_dir() {
            collect_files(root, &p, out)?;
        } else {
            out.push(p.strip_prefix(root).unwrap_or(&p).to_path_buf());
        }
    }
    Ok(())
}

/// Runs the parity check on a fixture folder on `device` (`cpu` or `cuda:N`) with the weights
/// in `dtype` and prints one line per tensor. Returns whether every tensor is within its
/// tolerance (f32: 1e-4 relative; bf16: 1.5x PyTorch's own bf16 error, from the fixture's
/// `bf16_yardstick.json`).
pub fn check_parity(
    dir: &Path,
    device: &str,
    dtype: fare_wam::Dtype,
    out: &mut dyn Write,
) -> Result<bool> {
    let dev = fare_episode::device(device).context("--device")?;
    let backend = fare_wam::Backend::default_for(&dev);
    let report = fare_wam::check_parity_as(dir, &dev, backend, dtype)
        .with_context(|| format!("parity fixture {} on {device} in {dtype}", dir.display()))?;
    if report.tensors.is_empty() {
        bail!("the fixture {} holds no cases", dir.display());
    }
    writeln!(
        out,
        "{:<32} {:>12} {:>12} {:>12}  result",
        "tensor", "max_abs", "max_rel", "tolerance"
    )?;
    for t in &report.tensors {
        writeln!(
            out,
            "{:<32} {:>12.3e} {:>12.3e} {:>12.3e}  {}",
            t.name,
            t.max_abs,
            t.max_rel,
            t.tolerance,
            if t.passed() { "ok" } else { "FAIL" }
        )?;
    }
    let passed = report.passed();
    let rule = match dtype {
        fare_wam::Dtype::F32 => format!("tolerance {:.0e}", fare_wam::parity::PARITY_REL_TOLERANCE),
        fare_wam::Dtype::Bf16 => format!(
            "tolerance {}x PyTorch's bf16 error, {}",
            fare_wam::parity::BF16_YARDSTICK_FACTOR,
            fare_wam::parity::BF16_YARDSTICK_FILE
        ),
    };
    writeln!(
        out,
        "parity {} in {dtype}: worst relative error {:.3e} ({rule}) over {} tensors",
        if passed { "passed" } else { "FAILED" },
        report.worst_rel(),
        report.tensors.len()
    )?;
    Ok(passed)
}

/// `fare progress-probe` arguments.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct ProbeArgs {
    /// A fare config whose `[progress.openai]` section gives the endpoint settings.
    #[arg(long, env = "FARE_CONFIG")]
    pub config: Option<PathBuf>,
    /// Base URL of the OpenAI-compatible endpoint (overrides the config).
    #[arg(long, env = "FARE_PROGRESS_URL")]
    pub url: Option<String>,
    /// Model name at the endpoint (overrides the config).
    #[arg(long)]
    pub model: Option<String>,
    /// The task instruction (default: one matching the synthetic images).
    #[arg(long)]
    pub instruction: Option<String>,
    /// BEFORE images, one per camera in order (front, left wrist, right wrist), comma-separated.
    #[arg(long, value_delimiter = ',')]
    pub before: Option<Vec<PathBuf>>,
    /// AFTER images, same order.
    #[arg(long, value_delimiter = ',')]
    pub after: Option<Vec<PathBuf>>,
}

/// Runs one estimate; prints it as one JSON line.
pub async fn probe(args: &ProbeArgs, out: &mut dyn Write) -> Result<ProbeResult> {
    let cfg =
        Config::layered(args.config.as_deref(), &ServeArgs::default()).context("configuration")?;
    let mut section = cfg.progress.clone();
    section.executed = fare_progress::BackendKind::Openai;
    if let Some(u) = &args.url {
        section.openai.base_url = u.clone();
    }
    if let Some(m) = &args.model {
        section.openai.model = m.clone();
    }
    let pc = fare_server::config::progress_config(&section)?;
    let fare_progress::BackendConfig::Openai(mut openai) = pc.executed else {
        bail!("internal: the executed role is not openai");
    };
    // Report the endpoint's first answer, as ProbeOptions::new does.
    openai.max_retries = 0;
    let opts = ProbeOptions {
        config: openai,
        instruction: args.instruction.clone(),
        before: args.before.clone(),
        after: args.after.clone(),
    };
    let result = progress_probe(&opts).await?;
    writeln!(out, "{}", serde_json::to_string(&result)?)?;
    Ok(result)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn init_tiny_writes_a_loadable_checkpoint_and_config() {
        let dir = tempfile::tempdir().unwrap();
        let files = init_checkpoint("tiny", 3, dir.path()).unwrap();
        let names: Vec<String> = files.iter().map(|p| p.display().to_string()).collect();
        for want in [
            "fare.toml",
            "transformer/config.json",
            "transformer/diffusion_pytorch_model.safetensors",
            "vae/config.json",
            "text_encoder/config.json",
            "tokenizer/tokenizer.json",
        ] {
            assert!(names.iter().any(|n| n == want), "{want} missing: {names:?}");
        }
        let text = std::fs::read_to_string(dir.path().join("fare.toml")).unwrap();
        let cfg = Config::from_layers(Some(("fare.toml", &text)), &ServeArgs::default()).unwrap();
        assert_eq!(cfg.model.source, fare_server::config::ModelSource::Dir);
        assert_eq!(cfg.model.run.lat_h, 6);
        assert!(init_checkpoint("huge", 0, dir.path()).is_err());
    }

    #[test]
    fn check_parity_reports_the_fixture() {
        let dir = crate::reference_fixture_dir();
        let (f32, bf16) = (fare_wam::Dtype::F32, fare_wam::Dtype::Bf16);
        for dtype in [f32, bf16] {
            let mut out = Vec::new();
            assert!(check_parity(&dir, "cpu", dtype, &mut out).unwrap());
            let text = String::from_utf8(out).unwrap();
            assert!(
                text.contains(&format!("parity passed in {dtype}")),
                "{text}"
            );
        }
        let nowhere = Path::new("/nonexistent");
        assert!(check_parity(nowhere, "cpu", f32, &mut Vec::new()).is_err());
        let e = check_parity(&dir, "gpu", f32, &mut Vec::new()).unwrap_err();
        assert!(format!("{e:#}").contains("--device"), "{e:#}");
        // bf16 needs the fixture's yardstick: a copy without it is refused, naming the file.
        let tmp = tempfile::tempdir().unwrap();
        for f in ["case_config.json", "cases.safetensors"] {
            std::fs::copy(dir.join(f), tmp.path().join(f)).unwrap();
        }
        std::os::unix::fs::symlink(dir.join("transformer"), tmp.path().join("transformer"))
            .unwrap();
        assert!(check_parity(tmp.path(), "cpu", f32, &mut Vec::new()).unwrap());
        let e = check_parity(tmp.path(), "cpu", bf16, &mut Vec::new()).unwrap_err();
        assert!(format!("{e:#}").contains("bf16_yardstick.json"), "{e:#}");
    }

    #[tokio::test]
    async fn probe_reports_an_unreachable_endpoint_as_invalid() {
        // Port 9 (discard) on loopback: nothing listens, the connection is refused.
        let args = ProbeArgs {
            url: Some("http://127.0.0.1:9/v1".into()),
            ..Default::default()
        };
        let mut out = Vec::new();
        let r = probe(&args, &mut out).await.unwrap();
        assert!(!r.valid);
        assert!(r.error.is_some());
        let line: serde_json::Value = serde_json::from_slice(&out).unwrap();
        assert_eq!(line["valid"], false);
    }
}
