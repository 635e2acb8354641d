//! `valhil run`: brings up a complete HIL run, supervises it and summarises it.
//!
//! The supervisor spawns each node as its own process (`valhil node <name>`), hands the
//! plant's Tic pty to the actuator node, watches the run through the iceoryx2 services (it
//! reads, it never blocks a loop), restarts dead nodes when the config says so, and at the end
//! stops every node with SIGTERM and prints the summary.
//!
//! Unless `[run] logger = false`, it first starts the Rerun logger (`valhil-logger`, found next
//! to the `valhil` executable; a missing one is warned about, not fatal), waits until it has
//! subscribed, and stops it last, so that it records the whole run; the summary names the
//! `.rrd` file (`--rrd`, default `runs/<stamp>-<airframe>.rrd`) and the logger's counts.
//!
//! By role:
//! - process control (`process.rs`): spawning the nodes and the logger, restarting,
//!   stopping and reaping them;
//! - the supervise loop (`supervise.rs`): [`run`];
//! - the summary ([`summary`]): [`RunSummary`] and [`LoggerReport`], the typed contracts
//!   between the processes of a run;
//! - operator commands ([`operator`]): `valhil arm`, `valhil disarm`;
//! - the CAN log ([`canlog`]), the bus lock ([`buslock`]) and the `--check` dry run
//!   ([`check`]);
//! - here: the options, the exit codes and every timeout the supervisor uses.

pub mod buslock;
pub mod canlog;
pub mod check;
pub mod operator;
pub mod params;
mod process;
pub mod summary;
mod supervise;

pub use operator::{OPERATOR_CONFIRM_TIMEOUT, operator};
pub use process::terminate;
pub use summary::{
    ContractError, FlightFigures, FlightTally, JournalFigures, LatencyFigures, LoggerReport,
    LoopSummary, RealtimeSummary, RrdStatus, RunSummary, StreamCount,
};
pub use supervise::{check_multiprocess_bus, resolve_config, run, utc_stamp};

use std::path::PathBuf;
use std::time::Duration;

use valhil_plant::params::Airframe;

/// The supervisor's log line of an answered request of a running run: `valhil run: inject:
/// applied …` or `valhil run: param: refused …`.
///
/// ```
/// use valhil_core::supervisor::reply_line;
/// assert_eq!(reply_line("param", false, "no"), "valhil run: param: refused no");
/// ```
pub fn reply_line(what: &str, accepted: bool, text: &str) -> String {
    let verdict = if accepted { "applied" } else { "refused" };
    format!("valhil run: {what}: {verdict} {text}")
}

/// The built-in configuration of `valhil run` without `--config`: `deploy/sim.toml`.
pub const SIM_TOML: &str = include_str!("../../../../deploy/sim.toml");

/// Command-line overrides of `valhil run`.
#[derive(Debug, Clone, Default)]
pub struct RunOptions {
    /// Config file; `deploy/sim.toml` (built in) when absent.
    pub config: Option<PathBuf>,
    /// Stop after this long (s); default: when the mission is done.
    pub duration_s: Option<f64>,
    /// Airframe override.
    pub airframe: Option<Airframe>,
    /// Payload override (kg).
    pub payload_kg: Option<f64>,
    /// Bus override.
    pub bus: Option<String>,
    /// Print a live status line when stderr is a terminal.
    pub live: bool,
    /// Where the logger writes the run's Rerun recording [default: `runs/<stamp>-<airframe>.rrd`].
    pub rrd: Option<PathBuf>,
    /// Also stream the recording to a Rerun viewer at this URL.
    pub connect: Option<String>,
    /// Where the CAN traffic is logged in candump format [default: `runs/<stamp>-<airframe>.candump`].
    pub candump: Option<PathBuf>,
    /// Do not start the logger, whatever `[run] logger` says.
    pub no_logger: bool,
    /// Journal the control node's ticks (sets `run.journal`).
    pub journal: bool,
}

/// Exit status of `valhil run`, so that scripts and CI can tell outcomes apart. When several
/// apply, the highest wins (a crash over a failsafe over a node failure).
pub mod exit_code {
    /// The run ended as asked (mission done, `--duration` reached, or Ctrl-C) and no node
    /// failed, no failsafe tripped, the plant did not crash.
    pub const OK: i32 = 0;
    /// An error after the run had started (the supervisor itself failed).
    pub const ERROR: i32 = 1;
    /// The run was refused before any node started: a bad option or config, a bus that
    /// cannot carry frames between processes, or a bus another run holds. Also what clap
    /// exits with for an unknown or malformed option.
    pub const REFUSED: i32 = 2;
    /// A node died (exited or was killed) or stalled (stopped ticking) during the run,
    /// restarted or not, or failed at start.
    pub const NODE_FAILURE: i32 = 3;
    /// The actuator node entered failsafe at least once.
    pub const FAILSAFE: i32 = 4;
    /// The simulated plant crashed.
    pub const CRASH: i32 = 5;
}

/// Marks an error of [`run`] that refused the run before any node started (exit status
/// [`exit_code::REFUSED`]): the outermost context of such an error ([`is_start_refused`]).
#[derive(Debug, thiserror::Error)]
#[error("valhil run refused to start")]
pub struct StartRefused;

/// Whether the error `e` from [`run`] is a refused start.
pub fn is_start_refused(e: &anyhow::Error) -> bool {
    e.downcast_ref::<StartRefused>().is_some() || e.chain().any(|c| c.is::<StartRefused>())
}

/// Marks an error of [`run`] in which a node could not be spawned or failed before its loop
/// first reported (exit status [`exit_code::NODE_FAILURE`]); every process already started
/// was stopped and reaped.
#[derive(Debug, thiserror::Error)]
#[error("a node of the run failed at start")]
pub struct NodeFailedAtStart;

/// Whether the error `e` from [`run`] is a node that failed at start.
pub fn is_node_failed_at_start(e: &anyhow::Error) -> bool {
    // anyhow's downcast looks through every layer of context, which `chain()` with `is`
    // does not (each layer is a private wrapper type there).
    e.downcast_ref::<NodeFailedAtStart>().is_some()
}

/// The exit status for an error returned by [`run`].
pub fn error_exit_code(e: &anyhow::Error) -> i32 {
    if is_start_refused(e) {
        exit_code::REFUSED
    } else if is_node_failed_at_start(e) {
        exit_code::NODE_FAILURE
    } else {
        exit_code::ERROR
    }
}

/// A node whose loop made no progress for this long (the tick count of its health samples,
/// published every 0.5 s, did not grow) while its process is there counts as stalled: hung, or
/// stopped (SIGSTOP). It is reported; with `run.restart = "on_failure"` it is killed and
/// restarted like a node that exited.
pub const NODE_LIVENESS_TIMEOUT: Duration = Duration::from_secs(2);

/// A node's first loop health must arrive within this long of its start; a first start that
/// takes longer fails the run's start.
pub const NODE_START_TIMEOUT: Duration = Duration::from_secs(30);

/// How long the plant node may take to print the path of its emulated Tic pty.
pub const PLANT_PTY_TIMEOUT: Duration = Duration::from_secs(30);

/// How long the logger may take to subscribe to the run's services (it prints `ready`);
/// past it, the run goes on unrecorded.
pub const LOGGER_READY_TIMEOUT: Duration = Duration::from_secs(30);

/// A node (or a logger that recorded nothing yet) still there this long after SIGTERM is
/// killed (SIGKILL).
pub const STOP_GRACE: Duration = Duration::from_secs(5);

/// The logger is given this long after SIGTERM to drain what the nodes sent last, finish the
/// `.rrd` file and print its report, before it is killed.
pub const LOGGER_FINISH_GRACE: Duration = Duration::from_secs(20);

/// Before this run's nodes send anything, the supervisor listens this long for ESC commands
/// of another controller on the bus (a real one sends at hundreds of Hz).
pub const FOREIGN_CONTROLLER_LISTEN: Duration = Duration::from_millis(100);

/// How often the bus watcher's count of ESC commands is read while listening.
pub const FOREIGN_CONTROLLER_POLL: Duration = Duration::from_millis(5);

/// Period of the supervise loop: draining the subscriptions, checking the nodes.
pub const SUPERVISE_PERIOD: Duration = Duration::from_millis(20);

/// Period of the supervisor's [`RunStatus`](crate::ipc::samples::RunStatus) samples (the
/// `status` stream `valhil top` reads).
pub const RUN_STATUS_PERIOD: Duration = Duration::from_millis(250);

/// Period of the live status line (`--live` on a terminal).
pub const LIVE_STATUS_PERIOD: Duration = Duration::from_millis(250);

/// How often a child that was sent SIGTERM is polled for its exit.
pub const REAP_POLL: Duration = Duration::from_millis(20);
