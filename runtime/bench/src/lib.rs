//! # valhil-bench
//!
//! Every benchmark of valhil, so that neither the real-time core nor the logger links them.
//! Figures are reported side by side in one run (ratios), never judged by a threshold in a test;
//! the measured ones are in `docs/benchmarks.md`.
//!
//! - [`mod@sim`]: `valhil bench sim`, the lockstep simulation's speed.
//! - [`ipc`]: `valhil bench ipc`, one-way sample latency across transports.
//! - [`logger`]: `valhil bench logger`, what recording costs the loops.
//! - [`jitter`]: the loop's wake jitter against a bare `clock_nanosleep` loop.
//! - [`soak`]: `valhil bench soak`, a long run watched for memory growth and losses.
//! - [`can`]: `valhil bench can`, the shm CAN bus's latency and the DroneCAN codec's cost.

pub mod can;
pub mod chain;
pub mod faults;
pub mod ipc;
pub mod jitter;
pub mod logger;
pub mod sim;
pub mod soak;
