//! The run group: `valhil run` (a supervised HIL run), `valhil node` (one node of it),
//! `valhil arm`/`disarm` (operator commands) and `valhil clean` (stale shared memory).

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use valhil_lab::command::load_config;

use crate::stop_flag;

/// The options of `valhil run`.
#[derive(Args)]
pub struct RunArgs {
    /// Configuration file [default: deploy/sim.toml, built in].
    #[arg(long, short)]
    config: Option<PathBuf>,
    /// Stop after this long (s) [default: when the mission is done].
    #[arg(long)]
    duration: Option<f64>,
    /// Airframe [default: run.airframe].
    #[arg(long)]
    airframe: Option<valhil_plant::params::Airframe>,
    /// Payload on the 2 kg vehicle (kg) [default: run.payload_kg, 1.37: 3.37 kg in all].
    #[arg(long)]
    payload_kg: Option<f64>,
    /// CAN bus: shm:<name>, vcan0, can0 ... [default: run.bus].
    #[arg(long)]
    bus: Option<String>,
    /// Print the summary as one JSON document on stdout.
    #[arg(long)]
    json: bool,
    /// Where the logger writes the Rerun recording [default: runs/<stamp>-<airframe>.rrd].
    #[arg(long)]
    rrd: Option<PathBuf>,
    /// Also stream the recording live to a Rerun viewer, e.g.
    /// rerun+http://127.0.0.1:9876/proxy.
    #[arg(long)]
    connect: Option<String>,
    /// Where the CAN traffic is logged in candump format [default:
    /// runs/<stamp>-<airframe>.candump; `[run] candump = false` turns it off].
    #[arg(long)]
    candump: Option<PathBuf>,
    /// Fly unrecorded: no valhil-logger, whatever `[run] logger` says.
    #[arg(long, conflicts_with_all = ["rrd", "connect"])]
    no_logger: bool,
    /// Journal every node's ticks into the run folder, one <node>-<incarnation>.journal per
    /// incarnation, for `valhil replay` (sets `run.journal`).
    #[arg(long)]
    journal: bool,
}

/// The options of `valhil node`.
#[derive(Args)]
pub struct NodeArgs {
    /// Which node.
    name: valhil_core::nodes::NodeName,
    /// Configuration file.
    #[arg(long, short)]
    config: Option<PathBuf>,
    /// Service prefix of the run [default: run.prefix].
    #[arg(long)]
    prefix: Option<String>,
    /// Serial port of the Tic boards when run.tic.ports is `emulated` (the plant's pty).
    #[arg(long)]
    tic_port: Option<String>,
    /// Dry run: validate the arguments and the config as a start would, print what was
    /// checked and exit 0, without touching a bus, a service or a serial port.
    #[arg(long)]
    check: bool,
}

/// `valhil run`: supervises the run, prints its summary and exits with the summary's code
/// (or the refusal's, when the run could not start).
pub fn run(a: RunArgs) -> Result<()> {
    let opts = valhil_core::supervisor::RunOptions {
        config: a.config,
        duration_s: a.duration,
        airframe: a.airframe,
        payload_kg: a.payload_kg,
        bus: a.bus,
        live: !a.json,
        rrd: a.rrd,
        connect: a.connect,
        candump: a.candump,
        no_logger: a.no_logger,
        journal: a.journal,
    };
    let summary = match valhil_core::supervisor::run(&opts, stop_flag()?) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("Error: {e:?}");
            std::process::exit(valhil_core::supervisor::error_exit_code(&e));
        }
    };
    if a.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        print!("{}", summary.render());
    }
    let code = summary.exit_code();
    if code != valhil_core::supervisor::exit_code::OK {
        use std::io::Write;
        let _ = std::io::stdout().flush();
        std::process::exit(code);
    }
    Ok(())
}

/// `valhil node <name>`: checks (`--check`) or runs one node until stopped.
pub fn node(a: NodeArgs) -> Result<()> {
    let NodeArgs {
        name,
        config,
        prefix,
        tic_port,
        check,
    } = a;
    let mut cfg = load_config(&config)?;
    let prefix = valhil_core::supervisor::check::standalone_prefix(prefix.as_deref(), &cfg)?;
    cfg.run.prefix = prefix.clone();
    if check {
        let line =
            valhil_core::supervisor::check::check_node(&cfg, &prefix, name, tic_port.as_deref())?;
        println!("{line}");
        return Ok(());
    }
    // The handler first, so that the SIGTERM of a dying supervisor stops the node
    // cleanly (the actuators send zeros) instead of killing it.
    let stop = stop_flag()?;
    valhil_core::supervision::watch_supervisor(stop.clone())
        .with_context(|| format!("the {} node of run `{prefix}`", name.name()))?;
    let mut ctx = valhil_core::nodes::NodeContext::new(cfg, &prefix, name, stop)?;
    valhil_core::nodes::run_node(&mut ctx, name, tic_port)
}

/// `valhil arm` (`arm` true) and `valhil disarm`: waits up to 5 s for the actuators to confirm.
pub fn operator(prefix: &str, arm: bool) -> Result<()> {
    valhil_core::supervisor::operator(
        prefix,
        arm,
        valhil_core::supervisor::OPERATOR_CONFIRM_TIMEOUT,
    )
}

/// `valhil clean`: removes the shared memory of dead nodes and reports what it removed.
pub fn clean(prefix: Option<&str>, json: bool) -> Result<()> {
    let r = valhil_core::ipc::services::clean(prefix);
    if json {
        println!("{}", serde_json::to_string_pretty(&r)?);
    } else {
        print!("{}", r.render());
    }
    anyhow::ensure!(r.is_ok(), "some resources could not be removed");
    Ok(())
}
