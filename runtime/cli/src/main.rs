//! `valhil`: the command line of the valhil HIL runtime.
//!
//! This file holds the clap tree and the dispatch; each command group has its module:
//! [`run`] (run, node, arm, disarm, clean), [`replay`], [`experiment`] (experiment, tune), [`bench`],
//! [`emulate`], [`can`], [`config`], [`inject`], [`param`], [`test`] and [`top`].

mod ask;
mod bench;
mod can;
mod config;
mod emulate;
mod experiment;
mod inject;
mod param;
mod replay;
mod run;
mod test;
mod top;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use valhil_lab::command::{Common, ExperimentArgs, f64_in};

#[derive(Parser)]
#[command(
    name = "valhil",
    version,
    about = "Hardware-in-the-loop runtime for the VAL quadrotor"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Reproduce the paper's experiments in-process, faster than real time.
    Experiment(ExperimentArgs),
    /// Benchmarks (figures only).
    Bench {
        #[command(subcommand)]
        what: bench::BenchWhat,
    },
    /// Tune the gains of both airframes by the same procedure and print them.
    Tune {
        #[command(flatten)]
        common: Common,
        /// Mass at which to tune (kg, 0.01..=100).
        #[arg(long, default_value_t = 2.0, value_parser = f64_in(0.01, 100.0, "kg"))]
        mass_kg: f64,
    },
    /// CAN bus tools (DroneCAN).
    Can {
        #[command(subcommand)]
        what: can::CanWhat,
    },
    /// Run an emulated device standalone, for other tools.
    Emulate {
        #[command(subcommand)]
        what: emulate::EmulateWhat,
    },
    /// Bring up a complete HIL run against the simulated plant (or the hardware), supervise
    /// it, and print a summary.
    ///
    /// Exit status: 0 the run ended as asked (mission done, --duration, Ctrl-C) with no node
    /// failure, failsafe or crash; 1 the supervisor failed after the start; 2 the run was
    /// refused before any node started (bad option or config, a bus that cannot carry frames
    /// between processes, a bus another run holds); 3 a node died, stalled or failed at
    /// start; 4 the actuators entered failsafe; 5 the plant crashed. When several apply, the
    /// highest wins.
    Run(run::RunArgs),
    /// Replay journals (`valhil run --journal`: every node's) on the recorded inputs and
    /// compare every output bit for bit; exit status 1 on any difference.
    Replay(replay::ReplayArgs),
    /// Run scenarios (faults with the behaviour intended) as full HIL runs and print one
    /// verdict per expectation.
    ///
    /// Exit status: 0 every scenario passed, or failed as its `known_weakness` documents; 1 a
    /// scenario failed, errored, or passed although marked as a known weakness (update it);
    /// 2 a scenario file is invalid.
    Test(test::TestArgs),
    /// Start a fault in a running run (`valhil inject --prefix P esc_silent esc2`), or end
    /// them all (`--clear`); the run replies with what it applied or why not.
    ///
    /// Exit status: 0 applied; 1 refused by the run (the reason is printed); 2 bad arguments,
    /// or no run with that prefix answering.
    Inject(inject::InjectArgs),
    /// List, read or change the live parameters of a running run (`valhil param set --prefix P
    /// control.val.roll.kp 7`): the controller's gains and its tilt limit, checked against
    /// their ranges; the control node applies a change at its next tick, bumplessly.
    ///
    /// Exit status: 0 answered or applied; 1 refused by the run (the reason is printed); 2 bad
    /// arguments, or no run with that prefix answering.
    Param(param::ParamArgs),
    /// A live terminal view of a running run: nodes, arm state, flight, rotors, arms, ESCs,
    /// Tics, bus, latency and events; keys arm, disarm and inject or clear faults.
    ///
    /// Exit status: 0 quit; 1 no terminal, no run, or several runs and no --prefix (listed).
    Top(top::TopArgs),
    /// Run one node of a HIL run (`valhil run` starts them; systemd units too).
    Node(run::NodeArgs),
    /// Arm the actuators of a run (waits for the actuator node to confirm).
    Arm {
        /// Service prefix of the run.
        #[arg(long)]
        prefix: String,
    },
    /// Disarm the actuators of a run.
    Disarm {
        /// Service prefix of the run.
        #[arg(long)]
        prefix: String,
    },
    /// Remove the shared-memory resources of dead valhil nodes.
    Clean {
        /// Only this run prefix [default: every valhil run].
        #[arg(long)]
        prefix: Option<String>,
        /// Print the report as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Print the default configuration as TOML.
    Config,
}

/// A stop flag set by SIGINT/SIGTERM (Ctrl-C), for the commands that run until stopped.
fn stop_flag() -> Result<std::sync::Arc<std::sync::atomic::AtomicBool>> {
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let flag = stop.clone();
    ctrlc::set_handler(move || flag.store(true, std::sync::atomic::Ordering::SeqCst))
        .context("installing the SIGINT/SIGTERM handler")?;
    Ok(stop)
}

/// Prints a bench's or a tool's result: as pretty JSON with `--json`, else as `render` writes it.
fn print_report<T: serde::Serialize>(
    json: bool,
    r: &T,
    render: impl FnOnce(&T) -> String,
) -> Result<()> {
    if json {
        println!("{}", serde_json::to_string_pretty(r)?);
    } else {
        print!("{}", render(r));
    }
    Ok(())
}

fn main() -> Result<()> {
    // iceoryx2 warns on every start that it found no config file; only errors matter here
    // (IOX2_LOG_LEVEL still overrides).
    valhil_core::ipc::services::quiet_iceoryx2();
    // `valhil bench can` and `valhil bench ipc` re-run this binary as their peer process.
    if let Some(r) = bench::serve_peer_if_requested() {
        return r;
    }
    let cli = Cli::parse();
    match cli.command {
        Command::Experiment(a) => experiment::experiment(&a),
        Command::Tune { common, mass_kg } => experiment::tune(&common, mass_kg),
        Command::Emulate { what } => emulate::emulate(what),
        Command::Can { what } => can::can(what),
        Command::Bench { what } => bench::bench(what),
        Command::Run(a) => run::run(a),
        Command::Node(a) => run::node(a),
        Command::Replay(a) => replay::replay(a),
        Command::Test(a) => test::test(a),
        Command::Inject(a) => inject::inject(a),
        Command::Param(a) => param::param(a),
        Command::Top(a) => top::top(a),
        Command::Arm { prefix } => run::operator(&prefix, true),
        Command::Disarm { prefix } => run::operator(&prefix, false),
        Command::Clean { prefix, json } => run::clean(prefix.as_deref(), json),
        Command::Config => config::print_default(),
    }
}
