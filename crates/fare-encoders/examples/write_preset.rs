//! Writes a preset checkpoint (`vae/`, `text_encoder/`, `tokenizer/`) to a folder:
//! `cargo run -p fare-encoders --example write_preset -- tiny|small SEED OUT_DIR`
//! (what `fare init-tiny` does for these three folders).

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [preset, seed, out] = args.as_slice() else {
        anyhow::bail!("usage: write_preset tiny|small SEED OUT_DIR");
    };
    let preset: fare_encoders::Preset = preset.parse()?;
    fare_encoders::presets::write_checkpoint(preset, seed.parse()?, std::path::Path::new(out))?;
    println!("wrote {preset:?} to {out}");
    Ok(())
}
