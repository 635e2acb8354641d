//! The dependency direction of the workspace, enforced rather than hoped for.
//!
//! Read from `cargo metadata` (the resolved graph of normal dependencies, as the crates are
//! built; dev-dependencies are left out, since tests may reach across): the real-time core
//! never depends on the lab or the benchmarks, the pure crates (`valhil-controllers`,
//! `valhil-plant`) depend on no crate of ours, the logger never on the benchmarks, and no crate
//! but `valhil-logger` links `rerun`.

use std::collections::{BTreeMap, BTreeSet};
use std::process::Command;

use serde_json::Value;

/// Package name -> names of its normal (non-dev, non-build) dependencies, resolved.
fn graph() -> BTreeMap<String, BTreeSet<String>> {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let manifest = concat!(env!("CARGO_MANIFEST_DIR"), "/../Cargo.toml");
    // This machine's platform only: the others' dependencies need not be downloaded.
    let platform = format!("{}-unknown-linux-gnu", std::env::consts::ARCH);
    let out = Command::new(cargo)
        .args(["metadata", "--format-version", "1", "--offline"])
        .args(["--filter-platform", &platform, "--manifest-path", manifest])
        .output()
        .expect("run cargo metadata");
    assert!(
        out.status.success(),
        "cargo metadata failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let doc: Value = serde_json::from_slice(&out.stdout).expect("cargo metadata JSON");
    let names: BTreeMap<&str, &str> = doc["packages"]
        .as_array()
        .expect("packages")
        .iter()
        .map(|p| (p["id"].as_str().unwrap(), p["name"].as_str().unwrap()))
        .collect();
    let mut g = BTreeMap::new();
    for node in doc["resolve"]["nodes"].as_array().expect("resolve.nodes") {
        let name = names[node["id"].as_str().unwrap()].to_string();
        let deps: BTreeSet<String> = node["deps"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|d| {
                d["dep_kinds"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .any(|k| k["kind"].is_null())
            })
            .map(|d| names[d["pkg"].as_str().unwrap()].to_string())
            .collect();
        g.insert(name, deps);
    }
    g
}

/// Every package `root` reaches through normal dependencies (without itself).
fn reach(g: &BTreeMap<String, BTreeSet<String>>, root: &str) -> BTreeSet<String> {
    let mut seen = BTreeSet::new();
    let mut todo = vec![root.to_string()];
    while let Some(p) = todo.pop() {
        for d in g.get(&p).into_iter().flatten() {
            if seen.insert(d.clone()) {
                todo.push(d.clone());
            }
        }
    }
    seen
}

const OURS: [&str; 9] = [
    "valhil-controllers",
    "valhil-plant",
    "valhil-drivers",
    "valhil-core",
    "valhil-lab",
    "valhil-bench",
    "valhil-cli",
    "valhil-logger",
    "valhil-tests",
];

#[test]
fn every_crate_of_ours_is_in_the_graph() {
    let g = graph();
    for c in OURS {
        assert!(g.contains_key(c), "{c} missing from cargo metadata");
    }
}

#[test]
fn the_pure_crates_depend_on_no_crate_of_ours() {
    let g = graph();
    for pure in ["valhil-controllers", "valhil-plant"] {
        let ours: Vec<_> = reach(&g, pure)
            .into_iter()
            .filter(|d| OURS.contains(&d.as_str()))
            .collect();
        assert!(ours.is_empty(), "{pure} depends on {ours:?}");
    }
}

#[test]
fn the_core_depends_on_neither_the_lab_nor_the_benchmarks() {
    let g = graph();
    let r = reach(&g, "valhil-core");
    for banned in ["valhil-lab", "valhil-bench", "valhil-cli", "valhil-logger"] {
        assert!(!r.contains(banned), "valhil-core depends on {banned}");
    }
    let lab = reach(&g, "valhil-lab");
    for banned in ["valhil-bench", "valhil-cli", "valhil-logger"] {
        assert!(!lab.contains(banned), "valhil-lab depends on {banned}");
    }
}

#[test]
fn the_logger_never_links_the_benchmarks() {
    let g = graph();
    assert!(
        !reach(&g, "valhil-logger").contains("valhil-bench"),
        "valhil-logger depends on valhil-bench"
    );
}

#[test]
fn only_the_logger_links_rerun() {
    let g = graph();
    assert!(
        reach(&g, "valhil-logger").contains("rerun"),
        "the check cannot see rerun at all: valhil-logger should reach it"
    );
    for c in OURS.iter().filter(|c| **c != "valhil-logger") {
        assert!(
            !reach(&g, c).contains("rerun"),
            "{c} links rerun (keep it in valhil-logger only)"
        );
    }
}
