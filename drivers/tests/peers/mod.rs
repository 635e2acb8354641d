//! Where the Python peers are, and which Python runs them.
//!
//! The scripts are found from the package directory cargo names when it runs the test
//! (`CARGO_MANIFEST_DIR` in the test's environment), falling back to the one it was compiled
//! in: a test binary reused from a shared `CARGO_TARGET_DIR` that another clone built must
//! read this clone's scripts, not the other's (which may be gone).

use std::path::PathBuf;

/// The peer script `name` in `drivers/tests/peers/`.
pub fn script(name: &str) -> PathBuf {
    std::env::var_os("CARGO_MANIFEST_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")))
        .join("tests/peers")
        .join(name)
}

/// The Python with the peers' packages: `$VALHIL_PYTHON`, else `python3`.
pub fn python() -> String {
    std::env::var("VALHIL_PYTHON").unwrap_or_else(|_| "python3".to_string())
}
