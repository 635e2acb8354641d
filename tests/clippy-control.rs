//! The lint gate's negative control (tests/run.sh): this file breaks a default clippy lint
//! (`clippy::needless_return`) and nothing else, so compiling it through tests/clippy-wrapper
//! must fail, naming the lint, while plain rustc compiles it.

/// One, returned needlessly.
pub fn one() -> u32 {
    return 1;
}
