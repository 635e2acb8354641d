//! The devices group: `valhil emulate tic|esc`, the drivers' emulated devices run standalone.

use anyhow::{Context, Result};
use clap::{Subcommand, ValueEnum};
use valhil_lab::command::usize_in;

use crate::stop_flag;

/// The subcommands of `valhil emulate`.
#[derive(Subcommand)]
pub enum EmulateWhat {
    /// Emulated DroneCAN ESCs on a bus: they answer RPMCommand/RawCommand with esc.Status and
    /// NodeStatus, reporting the commanded speed as measured (ideal rotors), and stop their
    /// motors when commands stop, as real ESCs do. Runs until killed.
    Esc {
        /// CAN bus: shm:<name>, vcan0, can0 ...
        #[arg(long)]
        bus: String,
        /// One node per ESC (ids 1..4) or one 4-in-1 node (id 1).
        #[arg(long, default_value = "per-esc")]
        layout: EscLayoutArg,
    },
    /// Emulated Pololu Tic boards on one pseudo-terminal (device numbers 0..N-1, Pololu
    /// protocol; compact commands reach every board). Prints the pty path as the first line
    /// on stdout, then serves until killed.
    Tic {
        /// Number of boards on the line (1..=128).
        #[arg(long, default_value_t = 4, value_parser = usize_in(1, 128))]
        devices: usize,
    },
}

/// `--layout` of `valhil emulate esc`.
#[derive(Clone, Copy, ValueEnum)]
// No doc comments on the variants: clap would print them in `--help`, which lists the
// possible values only.
pub enum EscLayoutArg {
    PerEsc,
    FourInOne,
}

/// Runs the emulator `what` until stopped.
pub fn emulate(what: EmulateWhat) -> Result<()> {
    match what {
        EmulateWhat::Tic { devices } => emulate_tic(devices),
        EmulateWhat::Esc { bus, layout } => emulate_esc(&bus, layout),
    }
}

fn emulate_tic(devices: usize) -> Result<()> {
    use std::io::Write;
    use std::sync::Arc;
    use std::sync::atomic::{AtomicBool, Ordering};
    anyhow::ensure!(
        (1..=128).contains(&devices),
        "--devices {devices}: must be 1..=128"
    );
    let stop = Arc::new(AtomicBool::new(false));
    let flag = stop.clone();
    ctrlc::set_handler(move || flag.store(true, Ordering::SeqCst))
        .context("installing the SIGINT/SIGTERM handler")?;
    valhil_drivers::emulated::tic::run_tic_emulator(
        devices,
        |path| {
            let mut out = std::io::stdout().lock();
            // The first line on stdout is the pty path; tools wait for it.
            let _ = writeln!(out, "{}", path.display());
            let _ = out.flush();
        },
        &stop,
    )
    .context("serving the emulated Tic boards")
}

fn emulate_esc(bus_spec: &str, layout: EscLayoutArg) -> Result<()> {
    use std::ops::ControlFlow;
    use valhil_drivers::emulated::escs::{EmulatedEscConfig, EmulatedEscs, EscNodeLayout};
    let mut bus =
        valhil_drivers::can::open_bus(bus_spec, &valhil_drivers::can::BusOptions::default())
            .with_context(|| format!("opening CAN bus `{bus_spec}`"))?;
    let mut escs = EmulatedEscs::new(EmulatedEscConfig {
        layout: match layout {
            EscLayoutArg::PerEsc => EscNodeLayout::PerEsc,
            EscLayoutArg::FourInOne => EscNodeLayout::FourInOne,
        },
        ..EmulatedEscConfig::default()
    })?;
    eprintln!("emulated ESCs on {bus_spec}; Ctrl-C to stop");
    let stop = stop_flag()?;
    let mut lp = valhil_core::rtloop::FixedRateLoop::builder()
        .rate_hz(1000.0)
        .stop_flag(stop)
        .build()?;
    let mut failure = None;
    lp.run(|tick| {
        if let Err(e) = escs.poll(bus.as_mut(), tick.wake_ns) {
            failure = Some(e);
            return ControlFlow::Break(());
        }
        let w = escs.commanded_rad_s(tick.wake_ns);
        escs.set_measured_rad_s(w);
        ControlFlow::Continue(())
    })?;
    failure.map_or(Ok(()), |e| Err(e.into()))
}
