//! The real `fare-lab` binary as a process: it offers the lab's commands, and refuses what it
//! must before any work (an evaluation on the bench model's training seeds, a missing trace).
//! The commands' own behaviour is tested end to end in the workspace's `tests/` crate.
//!
//! The test lives in fare-lab, the package of the binary, so that cargo builds the binary with
//! the tests (`CARGO_BIN_EXE_fare-lab`), which the training smoke then runs.

use std::process::{Command, Output};

fn lab(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_fare-lab"))
        .args(args)
        .env_remove("FARE_LOG")
        .output()
        .expect("run fare-lab")
}

#[test]
fn the_lab_offers_its_commands() {
    let out = lab(&["--help"]);
    assert!(out.status.success());
    let help = String::from_utf8(out.stdout).unwrap();
    for cmd in [
        "bench-effect",
        "demo",
        "plot",
        "progress-data",
        "progress-serve",
        "progress-eval",
    ] {
        assert!(help.contains(cmd), "{cmd} missing from:\n{help}");
    }
    let commands: Vec<&str> = help
        .lines()
        .filter_map(|l| l.strip_prefix("  ")?.split_whitespace().next())
        .collect();
    assert!(
        !commands.contains(&"serve"),
        "the daemon's serve is not a lab command:\n{help}"
    );
}

#[test]
fn the_lab_refuses_training_seeds_and_missing_traces() {
    let out = lab(&["bench-effect", "--seed", "0", "--episodes", "2"]);
    assert!(!out.status.success());
    let err = String::from_utf8(out.stderr).unwrap();
    assert!(err.contains("seed"), "{err}");
    assert!(err.contains("training"), "{err}");

    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("none.jsonl");
    let png = dir.path().join("fig.png");
    let out = lab(&[
        "plot",
        missing.to_str().unwrap(),
        "-o",
        png.to_str().unwrap(),
    ]);
    assert!(!out.status.success());
    let err = String::from_utf8(out.stderr).unwrap();
    assert!(err.contains("none.jsonl"), "{err}");
    assert!(!png.exists());
}
