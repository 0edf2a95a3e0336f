//! ARCHITECTURE.md stays true: its crate list draws exactly the workspace dependencies every
//! `Cargo.toml` declares, the crates it calls pure use no async runtime or network, and the
//! deployable daemon (`fare-cli`) reaches none of the lab's crates.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

type Graph = BTreeMap<String, BTreeSet<String>>;

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// The `crates` block of ARCHITECTURE.md: `name -> dep dep ...` per line, in its order.
fn drawn() -> Vec<(String, BTreeSet<String>)> {
    let text = std::fs::read_to_string(root().join("ARCHITECTURE.md")).unwrap();
    let block = text
        .split("```crates\n")
        .nth(1)
        .and_then(|rest| rest.split("```").next())
        .expect("ARCHITECTURE.md has a ```crates block");
    block
        .lines()
        .filter(|l| !l.trim().is_empty())
        .map(|line| {
            let (name, deps) = line
                .split_once("->")
                .unwrap_or_else(|| panic!("not `name -> deps`: {line:?}"));
            let deps = deps.split_whitespace().map(str::to_owned).collect();
            (name.trim().to_owned(), deps)
        })
        .collect()
}

/// Every workspace package's normal dependencies (all of them, by name), from its manifest.
fn declared() -> BTreeMap<String, BTreeSet<String>> {
    let mut manifests: Vec<PathBuf> = std::fs::read_dir(root().join("crates"))
        .unwrap()
        .map(|e| e.unwrap().path().join("Cargo.toml"))
        .filter(|p| p.exists())
        .collect();
    manifests.push(root().join("tests/Cargo.toml"));
    manifests
        .iter()
        .map(|m| {
            let doc: toml::Table = toml::from_str(&std::fs::read_to_string(m).unwrap()).unwrap();
            let name = doc["package"]["name"].as_str().unwrap().to_owned();
            let mut deps = BTreeSet::new();
            let mut tables = vec![doc.get("dependencies")];
            if let Some(targets) = doc.get("target").and_then(|t| t.as_table()) {
                tables.extend(targets.values().map(|t| t.get("dependencies")));
            }
            for table in tables.into_iter().flatten() {
                deps.extend(table.as_table().unwrap().keys().cloned());
            }
            (name, deps)
        })
        .collect()
}

fn workspace_edges(all: &BTreeMap<String, BTreeSet<String>>) -> Graph {
    all.iter()
        .map(|(name, deps)| {
            let inner = deps.iter().filter(|d| all.contains_key(*d)).cloned();
            (name.clone(), inner.collect())
        })
        .collect()
}

fn closure(graph: &Graph, from: &str) -> BTreeSet<String> {
    let mut seen = BTreeSet::new();
    let mut todo = vec![from.to_owned()];
    while let Some(c) = todo.pop() {
        for d in &graph[&c] {
            if seen.insert(d.clone()) {
                todo.push(d.clone());
            }
        }
    }
    seen
}

#[test]
fn the_crate_list_of_architecture_md_is_the_workspace() {
    let all = declared();
    let actual = workspace_edges(&all);
    let lines = drawn();
    let drawn: Graph = lines.iter().cloned().collect();
    let mut wrong = Vec::new();
    for (name, deps) in &actual {
        match drawn.get(name) {
            None => wrong.push(format!("{name} is not drawn")),
            Some(d) if d != deps => {
                wrong.push(format!("{name}: drawn -> {d:?}, Cargo.toml -> {deps:?}"))
            }
            Some(_) => {}
        }
    }
    for name in drawn.keys().filter(|n| !actual.contains_key(*n)) {
        wrong.push(format!("{name} is drawn but is no workspace crate"));
    }
    assert!(
        wrong.is_empty(),
        "ARCHITECTURE.md disagrees:\n{}",
        wrong.join("\n")
    );
    // Higher lines depend only on lower ones.
    let pos = |n: &str| lines.iter().position(|(l, _)| l == n).unwrap();
    for (name, deps) in &lines {
        for d in deps {
            assert!(pos(d) > pos(name), "{name} depends on {d}, drawn above it");
        }
    }
}

#[test]
fn pure_crates_stay_pure_and_the_daemon_links_no_lab() {
    let all = declared();
    let net = ["tokio", "tonic", "reqwest", "axum", "hyper", "tokio-stream"];
    for pure in [
        "fare-kernels",
        "fare-wam",
        "fare-encoders",
        "fare-controller",
        "fare-episode",
        "fare-sim",
    ] {
        let found: Vec<_> = net.iter().filter(|n| all[pure].contains(**n)).collect();
        assert!(found.is_empty(), "{pure} depends on {found:?}");
    }
    let graph = workspace_edges(&all);
    let mut daemon = closure(&graph, "fare-cli");
    daemon.insert("fare-cli".into());
    for lab in ["fare-lab", "fare-sim", "fare-grm"] {
        assert!(!daemon.contains(lab), "the daemon's tree reaches {lab}");
    }
    for c in &daemon {
        for charts in ["plotters", "dejavu"] {
            assert!(
                !all[c].contains(charts),
                "{c}, in the daemon's tree, uses {charts}"
            );
        }
    }
}
