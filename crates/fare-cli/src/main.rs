//! The `fare` binary. Subcommands arrive with issue 6; for now it only reports its version.

fn main() {
    println!("fare {}", env!("CARGO_PKG_VERSION"));
}
