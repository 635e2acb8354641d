//! The lab group: `valhil experiment` and `valhil tune`.

use anyhow::{Context, Result};
use valhil_lab::command::{Common, ExperimentArgs, load_config, threads};
use valhil_lab::flight_record::NoRecorder;

use crate::print_report;

/// `valhil experiment`: in this process, or, to record it (`--rrd`, `--connect`), in
/// `valhil-logger experiment`, which links Rerun and runs the very same code; `valhil` itself
/// never links Rerun, since it is also the real-time nodes' binary.
pub fn experiment(a: &ExperimentArgs) -> Result<()> {
    if a.rrd.is_none() && a.connect.is_none() {
        valhil_lab::command::run_experiment(a, &NoRecorder)?;
        return Ok(());
    }
    in_logger("--rrd/--connect")
}

/// Runs this command again in `valhil-logger` (next to this program), which links Rerun:
/// everything after `valhil` (`experiment …`, `replay …`) goes to it unchanged. `what` names
/// the options that need it, for the error when it is missing.
pub fn in_logger(what: &str) -> Result<()> {
    let exe = std::env::current_exe().context("finding this program's path")?;
    let logger = exe.with_file_name("valhil-logger");
    anyhow::ensure!(
        logger.exists(),
        "{what} need {} (build it with `cargo build --release -p valhil-logger`)",
        logger.display()
    );
    let status = std::process::Command::new(&logger)
        .args(std::env::args_os().skip(1))
        .status()
        .with_context(|| format!("running {}", logger.display()))?;
    anyhow::ensure!(status.success(), "{} failed ({status})", logger.display());
    Ok(())
}

/// `valhil tune`: tunes both airframes at `mass_kg` and prints the gains.
pub fn tune(common: &Common, mass_kg: f64) -> Result<()> {
    let cfg = load_config(&common.config)?;
    let settings = valhil_lab::tune::TuneSettings {
        mass_kg,
        ..Default::default()
    };
    let r = valhil_lab::tune::tune(&cfg, &settings, threads(None))?;
    print_report(common.json, &r, |r| r.render())
}
