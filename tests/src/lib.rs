//! End-to-end tests of valhil across processes live in `tests/tests/`. This library finds the
//! `valhil` binary for them and holds the harness they share ([`run`]: a `valhil run` spawned,
//! watched and stopped; process helpers), which the logger crate's tests use as well.

pub mod run;

use std::path::PathBuf;

/// The `valhil` binary: `$VALHIL_BIN`, or the one cargo built next to this test binary
/// (`cargo test --workspace` builds it, since `valhil-cli` has integration tests).
pub fn valhil_bin() -> PathBuf {
    if let Some(p) = std::env::var_os("VALHIL_BIN") {
        return PathBuf::from(p);
    }
    let exe = std::env::current_exe().expect("test executable path");
    // target/<profile>/deps/<test> -> target/<profile>/valhil
    let dir = exe
        .parent()
        .and_then(|d| d.parent())
        .expect("target/<profile>");
    let bin = dir.join("valhil");
    assert!(
        bin.exists(),
        "{} not found: build it with `cargo build --bin valhil` or set VALHIL_BIN",
        bin.display()
    );
    bin
}
