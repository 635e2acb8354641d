//! `valhil bench logger`: what recording a run costs the real-time loops.
//!
//! **Scheme: paired runs in ABBA order.** The logger is a process of its own, so "on" and
//! "off" cannot share one run; instead whole `valhil run`s of the same length fly the same
//! mission, alternately without and with the logger (off, on, on, off, off, on, …) so that
//! neither always goes first and a drift in the machine's load falls on both. Each pair gives
//! the ratio of the control loop's wake-jitter p99 with the logger to without it (target:
//! at most 1.1); the bench reports every pair, the median ratio and, from the runs with the
//! logger, its sustained throughput (samples per second of busy time) and how busy it was.
//!
//! Without real-time priority the loops share the CPUs with everything else on the machine
//! as equals, and single runs swing by 2x either way; `--fifo N` flies every run with the four
//! loops under `SCHED_FIFO` at priority N (`[run.realtime.<node>] sched_fifo_priority`), the
//! way a companion computer runs them, so the logger (nice 10, normal scheduler) can only
//! take time the loops leave.
//!
//! The bench prints figures only; no test asserts a time.

use std::fmt::Write as _;
use std::path::Path;
use std::process::Command;

use anyhow::{Context, Result};
use serde::Serialize;

/// One run's figures.
#[derive(Debug, Clone, Serialize)]
pub struct LoggerRun {
    /// The logger recorded this run.
    pub logger: bool,
    /// Control-loop wake jitter p99 (µs).
    pub control_jitter_p99_us: f64,
    /// Plant-loop wake jitter p99 (µs).
    pub plant_jitter_p99_us: f64,
    /// Deadline misses, all loops.
    pub misses: u64,
    /// Samples the logger recorded.
    pub logger_samples: Option<u64>,
    /// Samples it lost.
    pub logger_lost_samples: Option<u64>,
    /// Samples per second of the run (what the run produced and the logger kept up with).
    pub logger_samples_per_s: Option<f64>,
    /// Samples per second of the logger's busy time (what it could sustain).
    pub logger_throughput_samples_per_busy_s: Option<f64>,
    /// Share of the run the logger was busy (%).
    pub logger_busy_pct: Option<f64>,
    /// Size of the recording (bytes).
    pub rrd_bytes: Option<u64>,
}

/// The bench's result.
#[derive(Debug, Clone, Serialize)]
pub struct LoggerBench {
    /// Length of each run (s).
    pub duration_s: f64,
    /// Every run, in the order flown.
    pub runs: Vec<LoggerRun>,
    /// Per pair: control jitter p99 with the logger / without.
    pub pair_ratios: Vec<f64>,
    /// Median of the pair ratios (target ≤ 1.1).
    pub median_ratio: f64,
    /// The loops' `SCHED_FIFO` priority in every run (`None`: the normal scheduler).
    pub sched_fifo_priority: Option<u8>,
}

fn median(v: &[f64]) -> f64 {
    let mut v: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

fn one_run(
    exe: &Path,
    dir: &Path,
    i: usize,
    logger: bool,
    duration_s: f64,
    config: Option<&Path>,
) -> Result<LoggerRun> {
    let rrd = dir.join(format!("run{i}.rrd"));
    let mut cmd = Command::new(exe);
    cmd.arg("run");
    if let Some(c) = config {
        cmd.arg("--config").arg(c);
    }
    // A bus of its own: another simulated run on the machine must not share it.
    let bus = format!("shm:benchlog{}", std::process::id());
    cmd.args([
        "--json",
        "--duration",
        &duration_s.to_string(),
        "--bus",
        &bus,
    ])
    .current_dir(dir);
    if logger {
        cmd.arg("--rrd").arg(&rrd);
    } else {
        cmd.arg("--no-logger");
    }
    let out = cmd.output().context("spawning valhil run")?;
    anyhow::ensure!(
        out.status.success(),
        "valhil run ({} the logger) failed: {}",
        if logger { "with" } else { "without" },
        String::from_utf8_lossy(&out.stderr)
    );
    // The run's summary (crate::run::RunSummary) as JSON.
    let s: serde_json::Value =
        serde_json::from_slice(&out.stdout).context("reading the run's summary")?;
    let jitter = |n: &str| s["loops"][n]["jitter_p99_us"].as_f64().unwrap_or(f64::NAN);
    let misses = s["loops"]
        .as_object()
        .map_or(0, |m| m.values().filter_map(|l| l["misses"].as_u64()).sum());
    let duration_s = s["duration_s"].as_f64().unwrap_or(f64::NAN);
    let logger_samples = s["logger_samples"].as_u64();
    let rrd_bytes = logger
        .then(|| std::fs::metadata(&rrd).ok().map(|m| m.len()))
        .flatten();
    Ok(LoggerRun {
        logger,
        control_jitter_p99_us: jitter("control"),
        plant_jitter_p99_us: jitter("plant"),
        misses,
        logger_samples,
        logger_lost_samples: s["logger_lost_samples"].as_u64(),
        logger_samples_per_s: logger_samples.map(|n| n as f64 / duration_s.max(1e-9)),
        logger_throughput_samples_per_busy_s: s["logger_throughput_samples_per_busy_s"].as_f64(),
        logger_busy_pct: s["logger_busy_pct"].as_f64(),
        rrd_bytes,
    })
}

/// The built-in run config (`deploy/sim.toml`) with the four loops under `SCHED_FIFO` at
/// `priority`, as TOML.
pub fn fifo_config(priority: u8) -> Result<String> {
    anyhow::ensure!(
        (1..=99).contains(&priority),
        "--fifo {priority}: a SCHED_FIFO priority is 1 to 99"
    );
    let mut cfg = crate::config::Config::from_toml_str(crate::run::SIM_TOML, "deploy/sim.toml")?;
    let rt = &mut cfg.run.realtime;
    for node in [
        &mut rt.plant,
        &mut rt.sensors,
        &mut rt.control,
        &mut rt.actuators,
    ] {
        node.sched_fifo_priority = Some(priority);
        // Refuse to fly at the normal priority when SCHED_FIFO is not granted: the bench
        // would report the wrong comparison.
        node.strict = true;
    }
    toml::to_string(&cfg).context("writing the bench's config")
}

/// Flies `pairs` pairs of `duration_s` runs with `exe` (the `valhil` binary), in scratch
/// folder `dir`, alternately without and with the logger; with `fifo`, the loops run under
/// `SCHED_FIFO` at that priority.
pub fn bench_logger(
    exe: &Path,
    dir: &Path,
    pairs: usize,
    duration_s: f64,
    fifo: Option<u8>,
) -> Result<LoggerBench> {
    anyhow::ensure!(pairs >= 1, "--pairs {pairs}: at least one pair");
    anyhow::ensure!(
        duration_s.is_finite() && duration_s >= 2.0,
        "--duration-s {duration_s}: at least 2 s"
    );
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let config = match fifo {
        Some(p) => {
            let path = dir.join("bench.toml");
            std::fs::write(&path, fifo_config(p)?)
                .with_context(|| format!("writing {}", path.display()))?;
            Some(path)
        }
        None => None,
    };
    let mut runs = Vec::new();
    let mut pair_ratios = Vec::new();
    for p in 0..pairs {
        // ABBA: off-on, on-off, off-on, …
        let order = if p % 2 == 0 {
            [false, true]
        } else {
            [true, false]
        };
        let mut pair = Vec::new();
        for logger in order {
            let r = one_run(exe, dir, runs.len(), logger, duration_s, config.as_deref())?;
            eprintln!(
                "bench logger: run {} (logger {}): control jitter p99 {:.1} us",
                runs.len() + 1,
                if logger { "on" } else { "off" },
                r.control_jitter_p99_us
            );
            pair.push(r.clone());
            runs.push(r);
        }
        let on = pair
            .iter()
            .find(|r| r.logger)
            .map(|r| r.control_jitter_p99_us);
        let off = pair
            .iter()
            .find(|r| !r.logger)
            .map(|r| r.control_jitter_p99_us);
        if let (Some(on), Some(off)) = (on, off) {
            pair_ratios.push(on / off);
        }
    }
    Ok(LoggerBench {
        duration_s,
        median_ratio: median(&pair_ratios),
        runs,
        pair_ratios,
        sched_fifo_priority: fifo,
    })
}

impl LoggerBench {
    /// A readable report.
    pub fn render(&self) -> String {
        let mut s = format!(
            "valhil run with the Rerun logger against without, {} s runs in ABBA order, loops {}\n{:>4} {:>7} {:>16} {:>14} {:>7} {:>12} {:>15} {:>7} {:>9}\n",
            self.duration_s,
            self.sched_fifo_priority.map_or_else(
                || "at the normal scheduler".to_string(),
                |p| format!("under SCHED_FIFO {p}")
            ),
            "run",
            "logger",
            "control_p99_us",
            "plant_p99_us",
            "misses",
            "samples/s",
            "samples/busy_s",
            "busy%",
            "rrd_MB"
        );
        let opt = |v: Option<f64>, d: usize| v.map_or_else(|| "-".into(), |x| format!("{x:.d$}"));
        for (i, r) in self.runs.iter().enumerate() {
            let _ = writeln!(
                s,
                "{:>4} {:>7} {:>16.1} {:>14.1} {:>7} {:>12} {:>15} {:>7} {:>9}",
                i + 1,
                if r.logger { "on" } else { "off" },
                r.control_jitter_p99_us,
                r.plant_jitter_p99_us,
                r.misses,
                opt(r.logger_samples_per_s, 0),
                opt(r.logger_throughput_samples_per_busy_s, 0),
                opt(r.logger_busy_pct, 1),
                opt(r.rrd_bytes.map(|b| b as f64 / 1e6), 1),
            );
        }
        let ratios: Vec<String> = self.pair_ratios.iter().map(|r| format!("{r:.2}")).collect();
        let _ = writeln!(
            s,
            "control jitter p99, logger on / off, per pair: {}; median {:.2} (target <= 1.1)",
            ratios.join(", "),
            self.median_ratio
        );
        let lost: u64 = self.runs.iter().filter_map(|r| r.logger_lost_samples).sum();
        let _ = writeln!(s, "samples the logger lost, all runs: {lost}");
        s
    }
}

#[cfg(test)]
mod tests {
    use super::{fifo_config, median};

    #[test]
    fn fifo_config_sets_every_loop_and_refuses_bad_priorities() {
        let text = fifo_config(40).unwrap();
        let cfg = crate::config::Config::from_toml_str(&text, "bench.toml").unwrap();
        let rt = &cfg.run.realtime;
        for node in [&rt.plant, &rt.sensors, &rt.control, &rt.actuators] {
            assert_eq!(node.sched_fifo_priority, Some(40));
            assert!(node.strict);
        }
        // The rest is the built-in run config.
        let sim = crate::config::Config::from_toml_str(crate::run::SIM_TOML, "sim").unwrap();
        assert_eq!(cfg.run.bus, sim.run.bus);
        assert_eq!(cfg.mission.waypoints_m, sim.mission.waypoints_m);
        for bad in [0, 100] {
            let e = fifo_config(bad).unwrap_err().to_string();
            assert!(e.contains("--fifo") && e.contains("1 to 99"), "{e}");
        }
    }

    #[test]
    fn median_of_odd_even_and_nan() {
        assert_eq!(median(&[3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&[4.0, 1.0, 2.0, 3.0]), 2.5);
        assert_eq!(median(&[f64::NAN, 1.0]), 1.0);
        assert!(median(&[]).is_nan());
    }
}
