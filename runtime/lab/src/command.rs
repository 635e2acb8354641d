//! The `valhil experiment` command as a library, so that `valhil-logger experiment` (which
//! links Rerun, unlike `valhil`) runs the very same experiments while recording them.

use std::io::IsTerminal;
use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Args, ValueEnum};
use serde::Serialize;

use crate::experiment::{self, SweepRange};
use crate::flight_record::FlightRecorder;
use valhil_core::config::Config;

/// Which experiment `valhil experiment` runs.
#[derive(Clone, Copy, ValueEnum, PartialEq, Eq, Debug)]
pub enum ExperimentName {
    /// Table II: mass against hover rotor speed (eq 13 and closed loop).
    HoverTable,
    /// Table I ranges and a 0.35 rad step in roll, pitch and yaw for each dL.
    ArmSelection,
    /// Both airframes take off and follow the path at one mass.
    PayloadTracking,
    /// Payload tracking over a mass range; the largest mass each airframe still tracks.
    PayloadSweep,
    /// Everything above.
    All,
}

/// Options every command takes.
#[derive(Args, Debug, Clone)]
pub struct Common {
    /// Configuration file (TOML); keys not given keep their defaults.
    #[arg(long, short)]
    pub config: Option<PathBuf>,
    /// Print one JSON document on stdout instead of tables.
    #[arg(long)]
    pub json: bool,
}

/// The arguments of `valhil experiment`.
#[derive(Args, Debug, Clone)]
pub struct ExperimentArgs {
    /// Which experiment.
    pub name: ExperimentName,
    /// Config file and output format.
    #[command(flatten)]
    pub common: Common,
    /// Total mass for payload-tracking (kg, 0.01..=100) [default: 3.37].
    #[arg(long, value_parser = f64_in(0.01, 100.0, "kg"))]
    pub mass_kg: Option<f64>,
    /// Total mass for arm-selection (kg, 0.01..=100) [default: the config's plant.mass_kg, 2.0].
    #[arg(long, value_parser = f64_in(0.01, 100.0, "kg"))]
    pub step_mass_kg: Option<f64>,
    /// Attitude step for arm-selection (rad, 0.0001..=1.5).
    #[arg(long, default_value_t = 0.35, value_parser = f64_in(1e-4, 1.5, "rad"))]
    pub step_rad: f64,
    /// Simulated time of each attitude step (s, 0.1..=600; at most 10^7 plant steps).
    #[arg(long, default_value_t = 20.0, value_parser = f64_in(0.1, 600.0, "s"))]
    pub step_duration_s: f64,
    /// Lightest mass of the sweep (kg, 0.01..=100).
    #[arg(long, default_value_t = 2.0, value_parser = f64_in(0.01, 100.0, "kg"))]
    pub sweep_from_kg: f64,
    /// Heaviest mass of the sweep (kg, 0.01..=100).
    #[arg(long, default_value_t = 3.6, value_parser = f64_in(0.01, 100.0, "kg"))]
    pub sweep_to_kg: f64,
    /// Mass step of the sweep (kg, 0.001..=100; at most 10000 masses).
    #[arg(long, default_value_t = 0.05, value_parser = f64_in(0.001, 100.0, "kg"))]
    pub sweep_step_kg: f64,
    /// Worker threads for the sweep (1..=1024) [default: all cores].
    #[arg(long, value_parser = usize_in(1, 1024))]
    pub threads: Option<usize>,
    /// Tracking criterion: largest RMS horizontal error (m) [default: criteria.max_rms_xy_m].
    #[arg(long, value_parser = f64_in(1e-6, 1e4, "m"))]
    pub max_rms_xy_m: Option<f64>,
    /// Tracking criterion: largest horizontal error (m) [default: criteria.max_xy_m].
    #[arg(long, value_parser = f64_in(1e-6, 1e4, "m"))]
    pub max_xy_m: Option<f64>,
    /// Tracking criterion: largest altitude deviation (m) [default: criteria.max_alt_dev_m].
    #[arg(long, value_parser = f64_in(1e-6, 1e4, "m"))]
    pub max_alt_dev_m: Option<f64>,
    /// Also record every flight into this Rerun file (run by `valhil-logger`).
    #[arg(long)]
    pub rrd: Option<PathBuf>,
    /// Also stream the flights to a viewer, e.g. rerun+http://127.0.0.1:9876/proxy.
    #[arg(long)]
    pub connect: Option<String>,
    /// Samples per second of simulated time in the recording (0.1..=10000).
    #[arg(long, default_value_t = 100.0, value_parser = f64_in(0.1, 10_000.0, "Hz"))]
    pub rrd_rate_hz: f64,
}

/// Most plant steps one attitude step of `arm-selection` may simulate (`--step-duration-s`
/// over `sim.dt_s`): its traces are kept in memory.
pub const MAX_STEP_SAMPLES: f64 = 1e7;
/// Most masses one `payload-sweep` may fly.
pub const MAX_SWEEP_MASSES: usize = 10_000;

/// The range-checking clap value parsers (one generic parser, `value_in`, in
/// `valhil_core::config::bounds`), re-exported for the commands' argument types.
pub use valhil_core::config::bounds::{f64_in, u64_in, usize_in};

/// Reads the config file, or the defaults when none is given.
pub fn load_config(path: &Option<PathBuf>) -> Result<Config> {
    match path {
        Some(p) => Config::load(p).with_context(|| format!("reading config {}", p.display())),
        None => Ok(Config::default()),
    }
}

/// The worker threads to use: `arg`, or all cores.
pub fn threads(arg: Option<usize>) -> usize {
    arg.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
}

/// Everything `valhil experiment` computed (its `--json` document); an experiment not run is
/// left out.
#[derive(Serialize, Default)]
pub struct ExperimentOutput {
    /// Table II.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub hover_table: Option<experiment::HoverTable>,
    /// Table I and the attitude steps.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub arm_selection: Option<experiment::ArmSelection>,
    /// Payload tracking at one mass.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub payload_tracking: Option<experiment::PayloadTracking>,
    /// The payload sweep.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub payload_sweep: Option<experiment::PayloadSweep>,
}

/// Runs the experiments `a` names, prints their tables (or JSON) on stdout, and hands every
/// flight to `rec`.
pub fn run_experiment(a: &ExperimentArgs, rec: &dyn FlightRecorder) -> Result<ExperimentOutput> {
    let mut cfg = load_config(&a.common.config)?;
    if let Some(v) = a.max_rms_xy_m {
        cfg.criteria.max_rms_xy_m = v;
    }
    if let Some(v) = a.max_xy_m {
        cfg.criteria.max_xy_m = v;
    }
    if let Some(v) = a.max_alt_dev_m {
        cfg.criteria.max_alt_dev_m = v;
    }
    cfg.validate()
        .map_err(anyhow::Error::msg)
        .context("command-line overrides")?;
    anyhow::ensure!(
        a.rrd_rate_hz.is_finite() && a.rrd_rate_hz > 0.0,
        "--rrd-rate-hz {}: must be a positive number of samples per simulated second",
        a.rrd_rate_hz
    );
    let json = a.common.json;
    let all = a.name == ExperimentName::All;
    let mut out = ExperimentOutput::default();
    let mut text = Vec::new();
    if all || a.name == ExperimentName::HoverTable {
        let r = experiment::hover_table_recorded(&cfg, rec)?;
        text.push(r.render());
        out.hover_table = Some(r);
    }
    if all || a.name == ExperimentName::ArmSelection {
        let mut c = cfg.clone();
        if let Some(m) = a.step_mass_kg {
            c.plant.mass_kg = m;
        }
        c.validate()
            .map_err(anyhow::Error::msg)
            .context("--step-mass-kg")?;
        let steps = a.step_duration_s / c.sim.dt_s;
        anyhow::ensure!(
            steps <= MAX_STEP_SAMPLES,
            "--step-duration-s {} at sim.dt_s = {} s is {steps:.0} plant steps per attitude step, at most {MAX_STEP_SAMPLES:e}",
            a.step_duration_s,
            c.sim.dt_s
        );
        let r = experiment::arm_selection_recorded(&c, a.step_rad, a.step_duration_s, rec)?;
        text.push(r.render());
        out.arm_selection = Some(r);
    }
    if all || a.name == ExperimentName::PayloadTracking {
        let mut c = cfg.clone();
        c.plant.mass_kg = a.mass_kg.unwrap_or(3.37);
        c.validate()
            .map_err(anyhow::Error::msg)
            .context("--mass-kg")?;
        let r = experiment::payload_tracking_recorded(&c, rec)?;
        text.push(r.render());
        out.payload_tracking = Some(r);
    }
    if all || a.name == ExperimentName::PayloadSweep {
        let range = SweepRange {
            from_kg: a.sweep_from_kg,
            to_kg: a.sweep_to_kg,
            step_kg: a.sweep_step_kg,
        };
        // Counted before the masses are made: a tiny step must not allocate without bound.
        let count = ((range.to_kg - range.from_kg) / range.step_kg).floor() + 1.0;
        anyhow::ensure!(
            count <= MAX_SWEEP_MASSES as f64,
            "--sweep-from-kg {} / --sweep-to-kg {} / --sweep-step-kg {} give {count:.0} masses, at most {MAX_SWEEP_MASSES}",
            range.from_kg,
            range.to_kg,
            range.step_kg
        );
        anyhow::ensure!(
            !range.masses().is_empty() && range.from_kg > 0.0,
            "--sweep-from-kg {} / --sweep-to-kg {} / --sweep-step-kg {} give no masses",
            range.from_kg,
            range.to_kg,
            range.step_kg
        );
        let total = 2 * range.masses().len();
        let bar = if std::io::stderr().is_terminal() {
            let b = indicatif::ProgressBar::new(total as u64);
            b.set_style(
                indicatif::ProgressStyle::with_template(
                    "sweep [{bar:40}] {pos}/{len} flights ({elapsed})",
                )
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
            );
            Some(b)
        } else {
            None
        };
        let progress = |done: usize, _total: usize| {
            if let Some(b) = &bar {
                b.set_position(done as u64);
            }
        };
        let r =
            experiment::payload_sweep_recorded(&cfg, range, threads(a.threads), &progress, rec)?;
        if let Some(b) = &bar {
            b.finish_and_clear();
        }
        text.push(r.render());
        out.payload_sweep = Some(r);
    }
    if json {
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        println!("{}", text.join("\n"));
    }
    Ok(out)
}

/// The arguments of `valhil replay` (here so that `valhil-logger replay`, which writes the
/// `--rrd` overlay, parses the very same ones).
#[derive(Args, Debug, Clone)]
pub struct ReplayArgs {
    /// Journals (`<node>-<incarnation>.journal`), or run folders holding them.
    #[arg(required = true)]
    pub journals: Vec<PathBuf>,
    /// Replay only the journals of this node (repeatable); default: every journal given.
    #[arg(long = "node", value_name = "NAME")]
    pub nodes: Vec<valhil_core::nodes::NodeName>,
    /// Replay with this config key changed (TOML value; repeatable), e.g.
    /// `--set control.val.roll.kp=7`. Open loop: the inputs stay as recorded.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Replay a journal marked incomplete (its writer never closed it, or it dropped
    /// records) as far as its records go.
    #[arg(long)]
    pub allow_incomplete: bool,
    /// Replay a journal written by another valhil version.
    #[arg(long)]
    pub any_version: bool,
    /// Also write the recorded and the replayed outputs, tick by tick, into this Rerun file
    /// (`replay/<node>-<incarnation>/<field>/{recorded,replayed}` on the `replay_time`
    /// timeline; written by `valhil-logger replay`).
    #[arg(long)]
    pub rrd: Option<PathBuf>,
    /// Re-fly the whole run instead (every node's journal, each node fed by the others as
    /// re-flown, on the recorded ticks, sample ages and frame ages): with `--set`, what the
    /// change does to the flight; without, whether the run is reproduced. See
    /// `valhil_core::journal::closed`.
    #[arg(long, conflicts_with_all = ["nodes", "rrd"])]
    pub closed_loop: bool,
}

impl ReplayArgs {
    /// The replay options these arguments ask for (`overlay`: keep the outputs per tick).
    pub fn options(&self, overlay: bool) -> valhil_core::journal::replay::ReplayOptions {
        valhil_core::journal::replay::ReplayOptions {
            set: self.set.clone(),
            allow_incomplete: self.allow_incomplete,
            any_version: self.any_version,
            overlay,
        }
    }

    /// The journals to replay: [`valhil_core::journal::replay::journal_files`] of the paths,
    /// only `--node`'s when given (an error when none is left).
    pub fn files(&self) -> Result<Vec<PathBuf>> {
        let mut files = valhil_core::journal::replay::journal_files(&self.journals)?;
        if !self.nodes.is_empty() {
            files.retain(|p| {
                valhil_core::journal::JournalHeader::read(p)
                    .map_or(true, |h| self.nodes.iter().any(|n| n.name() == h.node))
            });
            anyhow::ensure!(
                !files.is_empty(),
                "no journal of the {} node among {}",
                self.nodes
                    .iter()
                    .map(|n| n.name())
                    .collect::<Vec<_>>()
                    .join(", "),
                self.journals
                    .iter()
                    .map(|p| p.display().to_string())
                    .collect::<Vec<_>>()
                    .join(" ")
            );
        }
        Ok(files)
    }
}
