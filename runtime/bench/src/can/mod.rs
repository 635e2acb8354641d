//! `valhil bench can`: the CAN figures (moved here from `valhil_drivers::can::{bench,
//! bench_codec}`, so that the drivers hold no benchmark code).
//!
//! - [`latency`]: the shm CAN bus's one-way latency to another process, next to a raw iceoryx2
//!   sample's in the same run ([`shm_one_way_latency`]; the peer is the same binary re-run,
//!   see [`serve_peer_if_requested`]).
//! - [`codec`]: the DroneCAN encode + decode time of the ESC loop's messages
//!   ([`bench_codec`]).
//!
//! The bus load at the default rates, which `valhil bench can` prints too, is computed by the
//! drivers themselves (`valhil_drivers::dronecan::bus_load`, `valhil_drivers::emulated::sensors::bus_load`).

pub mod codec;
pub mod latency;

pub use codec::{CodecBench, DEFAULT_ITERATIONS, bench_codec};
pub use latency::{
    BenchConfig, BenchError, LatencyReport, LatencyStats, PEER_ENV, serve_peer_if_requested,
    shm_one_way_latency,
};
