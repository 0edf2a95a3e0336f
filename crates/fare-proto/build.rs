//! Compiles `proto/fare/v1/fare.proto` with protox (a pure-Rust protobuf compiler, so no
//! `protoc` install is needed) and generates the prost messages and tonic client/server code
//! into OUT_DIR. The encoded file descriptor set is written beside them for server reflection.

use std::path::PathBuf;

use prost::Message;
use prost_types::FileDescriptorSet;

/// The proto root, relative to this crate.
const PROTO_ROOT: &str = "../../proto";
/// The contract file, relative to the proto root.
const PROTO_FILE: &str = "fare/v1/fare.proto";
/// Name of the descriptor set file in OUT_DIR (read by `include_bytes!` in lib.rs).
const DESCRIPTOR_FILE: &str = "fare_v1_descriptor.bin";

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let manifest = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR")?);
    let root = manifest.join(PROTO_ROOT);
    println!("cargo:rerun-if-changed={}", root.join(PROTO_FILE).display());

    let mut fds = protox::compile([PROTO_FILE], [&root])?;
    strip_doc_slashes(&mut fds);
    let out = PathBuf::from(std::env::var("OUT_DIR")?);
    std::fs::write(out.join(DESCRIPTOR_FILE), fds.encode_to_vec())?;

    tonic_prost_build::configure()
        .build_client(true)
        .build_server(true)
        .compile_fds(fds)?;
    Ok(())
}

/// The proto file writes its doc comments as `/// text` (as the issue asks), which the
/// protobuf tokenizer records as the comment `/ text`. Drop that third slash from every
/// comment line so the generated Rust docs and the reflection descriptors read `text`.
fn strip_doc_slashes(fds: &mut FileDescriptorSet) {
    fn clean(comment: &mut String) {
        let lines: Vec<&str> = comment
            .split_inclusive('\n')
            .map(|line| line.strip_prefix('/').unwrap_or(line))
            .collect();
        *comment = lines.concat();
    }
    for file in &mut fds.file {
        let Some(info) = file.source_code_info.as_mut() else {
            continue;
        };
        for loc in &mut info.location {
            if let Some(c) = loc.leading_comments.as_mut() {
                clean(c);
            }
            if let Some(c) = loc.trailing_comments.as_mut() {
                clean(c);
            }
            for c in &mut loc.leading_detached_comments {
                clean(c);
            }
        }
    }
}
