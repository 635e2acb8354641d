//! # valhil-runtime
//!
//! The only crate that wires the others: configuration, the closed-loop simulation, the
//! paper's experiments and the `valhil` command line.
//!
//! - [`config`]: the TOML configuration, merged over the defaults, errors naming the key.
//! - [`bounds`]: the range of every numeric config key and what the ranges bound.
//! - [`sim`]: plant and controllers in lockstep, faster than real time.
//! - [`experiment`]: Table II, arm selection, payload tracking and the payload sweep.
//! - [`nodes`]: the real-time nodes of a HIL run (plant, sensors, control, actuators).
//! - [`run`]: `valhil run`, the supervisor of a HIL run.
//! - [`check`]: `--check`, the dry run of the commands systemd units start.
//! - [`buslock`]: one controller per CAN bus (a `flock(2)` named after the bus).
//! - [`safety`]: arming, the command watchdog and failsafe of the actuator node.
//! - [`supervision`]: nodes stop with their supervisor; only its control node commands.
//! - [`tune`]: the gain-tuning procedure applied to both airframes alike.
//! - [`mod@bench`]: `valhil bench sim`.
//! - [`rtloop`]: the fixed-rate loop on absolute deadlines, its statistics and real-time setup.
//! - [`bench_soak`]: `valhil bench soak`, a long run watched for memory growth and losses.
//! - [`bench_loop`]: the loop's wake jitter against a bare `clock_nanosleep` loop.
//! - [`samples`]: the fixed-size samples the processes exchange.
//! - [`services`]: typed iceoryx2 services per run prefix, and `valhil clean`.
//! - [`bench_ipc`]: `valhil bench ipc`.

pub mod bench;
pub mod bench_ipc;
pub mod bench_logger;
pub mod bench_loop;
pub mod bench_soak;
pub mod bounds;
pub mod buslock;
pub mod canlog;
pub mod check;
pub mod cli;
pub mod config;
pub mod experiment;
pub mod flight_record;
pub mod nodes;
pub mod rtloop;
pub mod run;
pub mod safety;
pub mod samples;
pub mod services;
pub mod sim;
pub mod supervision;
pub mod tune;
