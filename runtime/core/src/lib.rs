//! # valhil-core
//!
//! The real-time core of a HIL run: what the four node processes and their supervisor need,
//! and nothing of the lab or the benchmarks (a test in `valhil-tests` checks the direction).
//!
//! - [`ipc`]: the fixed-size samples, the typed iceoryx2 services per run prefix, `valhil clean`.
//! - [`rtloop`]: the fixed-rate loop on absolute deadlines, its statistics and real-time setup.
//! - [`config`]: the TOML configuration merged over the defaults, the typed sections and the
//!   range of every numeric key; errors name the key.
//! - [`nodes`]: the real-time nodes of a HIL run (plant, sensors, control, actuators) and the
//!   actuators' arming, watchdog and failsafe.
//! - [`supervisor`]: `valhil run`: process control, the supervise loop, the summary, operator
//!   commands, the CAN log, the bus lock and the `--check` dry run.
//! - [`supervision`]: nodes stop with their supervisor; only its control node commands.
//! - [`journal`]: per-tick journals of every node and their bit-for-bit replay
//!   (`valhil replay`).
//! - [`files`]: the run folder's files rewritten while a run goes (whole or not at all).
//! - [`params`]: the live parameters of a run (`valhil param`): which keys, their checks, the
//!   run folder's record of changes.
//! - [`monitor`]: a read-only view of a running run, fed from its streams (`valhil top`).
//! - [`metrics`]: the tracking metrics and verdict shared with the lab.
//! - [`stats`]: nearest-rank percentiles and series summaries, shared by the loop's health and
//!   every benchmark.

pub mod config;
pub mod faults;
pub mod files;
pub mod ipc;
pub mod journal;
pub mod metrics;
pub mod monitor;
pub mod nodes;
pub mod params;
pub mod rtloop;
pub mod stats;
pub mod supervision;
pub mod supervisor;
