//! `valhil-logger`: records every stream of a valhil run to a Rerun `.rrd` file (and a live
//! viewer with `--connect`). `valhil run` starts it; see the crate docs of `valhil_logger`.
//!
//! `valhil-logger experiment …` takes `valhil experiment`'s arguments and runs the experiments
//! here, recording every flight (`valhil experiment … --rrd PATH` comes here); `valhil-logger
//! replay …` takes `valhil replay`'s and writes the recorded and replayed outputs side by side
//! (`valhil replay … --rrd PATH`).

use std::io::Write;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::{Context, Result};
use clap::Parser;
use valhil_core::config::Config;
use valhil_logger::{LoggerOptions, run};

/// Record a valhil run into Rerun.
#[derive(Debug, Parser)]
#[command(name = "valhil-logger", version)]
struct Args {
    /// Run prefix of the services to record (`valhil/<prefix>/<stream>`) [default:
    /// run.prefix of --config].
    #[arg(long)]
    prefix: Option<String>,
    /// The .rrd file to write [default: runs/<UTC timestamp>-<airframe>.rrd].
    #[arg(long)]
    rrd: Option<PathBuf>,
    /// Also stream to a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy.
    #[arg(long)]
    connect: Option<String>,
    /// The run's config (for the airframe and the path's waypoints) [default: built-in].
    #[arg(long, short)]
    config: Option<PathBuf>,
    /// Send the gathered samples to Rerun this often (ms): longer batches make fewer, larger
    /// chunks (a smaller file), shorter ones a livelier viewer.
    #[arg(long, default_value_t = 1000)]
    batch_ms: u64,
    /// Print `ready` on stdout once subscribed (for the supervisor).
    #[arg(long)]
    ready: bool,
    /// Print `flushed N` on stdout after every periodic flush, N the samples in the file by
    /// then (for supervisors and tests that wait for data to be on disk).
    #[arg(long)]
    progress: bool,
    /// Print the report as JSON on stdout at exit.
    #[arg(long)]
    json: bool,
    /// Nice value of the logger and its threads (0 to 19): above the loops' 0, so that on a
    /// busy machine the scheduler wakes the loops first; the logger has 512 samples of buffer
    /// per stream to catch up with.
    #[arg(long, default_value_t = 10, value_parser = clap::value_parser!(i32).range(0..=19))]
    nice: i32,
    /// Dry run: validate the arguments and the config as a start would, print what was
    /// checked and exit 0, without opening a service, the file or a viewer.
    #[arg(long)]
    check: bool,
}

/// Lowers this thread's priority to `nice`; every thread started afterwards (the Rerun SDK's
/// among them) inherits it.
fn lower_priority(nice: i32) {
    // SAFETY: setpriority(2) on the calling thread (who = 0); no memory is involved.
    if unsafe { libc::setpriority(libc::PRIO_PROCESS, 0, nice) } != 0 {
        eprintln!(
            "valhil-logger: warning: setpriority({nice}): {}",
            std::io::Error::last_os_error()
        );
    }
}

/// `valhil-logger experiment …`: `valhil experiment` recorded.
#[derive(Debug, Parser)]
#[command(name = "valhil-logger experiment", version)]
struct ExperimentCli {
    #[command(flatten)]
    args: valhil_lab::command::ExperimentArgs,
}

fn experiment(argv: Vec<std::ffi::OsString>) -> Result<()> {
    let a = ExperimentCli::parse_from(argv).args;
    let cfg = valhil_lab::command::load_config(&a.common.config)?;
    let rec = valhil_logger::experiment::ExperimentRecorder::new(
        a.rrd.clone(),
        a.connect.as_deref(),
        a.rrd_rate_hz,
        &cfg.mission.waypoints_m,
        cfg.mission.altitude_m,
    )
    .context("opening the recording")?;
    valhil_lab::command::run_experiment(&a, &rec)?;
    let report = rec.finish().context("recording the flights")?;
    eprintln!(
        "valhil-logger: {} flights, {} steps recorded{}",
        report.flights,
        report.steps,
        report
            .rrd
            .as_ref()
            .map(|p| format!(" -> {}", p.display()))
            .unwrap_or_default()
    );
    Ok(())
}

/// `valhil-logger replay …`: `valhil replay --rrd` recorded.
#[derive(Debug, Parser)]
#[command(name = "valhil-logger replay", version)]
struct ReplayCli {
    #[command(flatten)]
    args: valhil_lab::command::ReplayArgs,
}

fn replay(argv: Vec<std::ffi::OsString>) -> Result<()> {
    let a = ReplayCli::parse_from(argv).args;
    let r = valhil_logger::replay::record_replay(&a)?;
    eprintln!(
        "valhil-logger: {} journals, {} series of recorded and replayed outputs -> {}",
        r.journals,
        r.series,
        r.rrd.display()
    );
    Ok(())
}

fn main() -> Result<()> {
    let argv: Vec<std::ffi::OsString> = std::env::args_os().collect();
    if argv.get(1).is_some_and(|a| a == "experiment") {
        return experiment(argv[1..].to_vec());
    }
    if argv.get(1).is_some_and(|a| a == "replay") {
        return replay(argv[1..].to_vec());
    }
    let args = Args::parse();
    // First, before any thread exists.
    lower_priority(args.nice);
    let cfg = match &args.config {
        Some(p) => Config::load(p).with_context(|| format!("reading config {}", p.display()))?,
        None => Config::from_toml_str(valhil_core::supervisor::SIM_TOML, "deploy/sim.toml")?,
    };
    let prefix = valhil_core::supervisor::check::standalone_prefix(args.prefix.as_deref(), &cfg)?;
    if args.check {
        if let Some(url) = &args.connect {
            valhil_logger::check_connect_url(url)?;
        }
        println!("valhil-logger: check passed (prefix `{prefix}`); nothing was opened");
        return Ok(());
    }
    let rrd = args.rrd.clone().unwrap_or_else(|| {
        PathBuf::from("runs").join(format!(
            "{}-{}.rrd",
            valhil_core::supervisor::utc_stamp(),
            cfg.run.airframe.name()
        ))
    });
    let mut opts = LoggerOptions::new(&prefix, rrd);
    opts.connect = args.connect.clone();
    opts.waypoints_m = cfg.mission.waypoints_m.clone();
    opts.altitude_m = cfg.mission.altitude_m;
    opts.params = valhil_core::params::live_keys(&cfg)
        .into_iter()
        .filter_map(|k| {
            valhil_core::params::get(&cfg, &k.key)
                .ok()
                .map(|v| (k.key, v))
        })
        .collect();
    opts.batch = std::time::Duration::from_millis(args.batch_ms.max(1));
    opts.segment = (cfg.run.logger_segment_s > 0.0)
        .then(|| std::time::Duration::from_secs_f64(cfg.run.logger_segment_s));

    let stop = Arc::new(AtomicBool::new(false));
    let flag = stop.clone();
    ctrlc::set_handler(move || flag.store(true, Ordering::SeqCst))
        .context("installing the SIGINT/SIGTERM handler")?;

    let say = |line: std::fmt::Arguments| {
        let mut out = std::io::stdout().lock();
        let _ = writeln!(out, "{line}");
        let _ = out.flush();
    };
    let (ready, progress) = (args.ready, args.progress);
    let report = run(
        &opts,
        stop,
        || {
            if ready {
                say(format_args!("ready"));
            }
        },
        |n| {
            if progress {
                say(format_args!("flushed {n}"));
            }
        },
    )
    .with_context(|| format!("logging run `{prefix}`"))?;
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    }
    eprintln!("{}", report.render());
    Ok(())
}
