//! `valhil bench logger`: what recording a run costs the real-time loops.
//!
//! **Scheme: paired runs in ABBA order.** Whole `valhil run`s of the same length fly the same
//! mission, alternately without and with the logger (off, on, on, off, off, on, …) so that
//! neither always goes first and a drift in the machine's load falls on both. Each pair gives
//! the ratio of the control loop's wake-jitter p99 with the logger to without it (target:
//! at most 1.1; each run's figure is its summary's, the p99 over the loop's last 1000 ticks,
//! so one second at 1 kHz); the bench reports every pair, the median ratio and, from the runs with the
//! logger, its sustained throughput (samples per second of busy time) and how busy it was.
//!
//! Without real-time priority the loops share the CPUs with everything else on the machine
//! as equals, and single runs swing by 2x either way; `--fifo N` flies every run with the four
//! loops under `SCHED_FIFO` at priority N (`[run.realtime.<node>] sched_fifo_priority`), the
//! way a companion computer runs them, so the logger (nice 10, normal scheduler) can only
//! take time the loops leave.
//!
//! **Scheme `--same-run`: phases of one run.** One `valhil run` flies (the mission, then a
//! hold at its last waypoint as long as the phases need), and the bench starts and stops `valhil-logger` between phases of a few
//! seconds, in ABBA order, reading the control loop's health as it goes: each phase's figure is
//! the median of the loop's per-window p99 (non-overlapping windows of its last 1000 ticks,
//! 1 s at 1 kHz) inside the phase. Neighbouring phases share the run and the minute, so this
//! comparison is the less noisy of the two.
//!
//! The bench prints figures only; no test asserts a time.

use std::fmt::Write as _;
use std::path::Path;
use std::process::Command;

use anyhow::{Context, Result};
use serde::Serialize;
use valhil_core::supervisor::{LoggerReport, RunSummary};

use valhil_core::stats::median_of_finite;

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
    let s = RunSummary::from_json(&String::from_utf8_lossy(&out.stdout))
        .context("reading the run's summary")?;
    let jitter = |n: &str| s.loops.get(n).map_or(f64::NAN, |l| l.jitter_p99_us);
    let misses = s.loops.values().map(|l| l.misses).sum();
    let duration_s = s.duration_s;
    let logger_samples = s.logger_samples;
    let rrd_bytes = logger
        .then(|| std::fs::metadata(&rrd).ok().map(|m| m.len()))
        .flatten();
    Ok(LoggerRun {
        logger,
        control_jitter_p99_us: jitter("control"),
        plant_jitter_p99_us: jitter("plant"),
        misses,
        logger_samples,
        logger_lost_samples: s.logger_lost_samples,
        logger_samples_per_s: logger_samples.map(|n| n as f64 / duration_s.max(1e-9)),
        logger_throughput_samples_per_busy_s: s.logger_throughput_samples_per_busy_s,
        logger_busy_pct: s.logger_busy_pct,
        rrd_bytes,
    })
}

/// The built-in run config (`deploy/sim.toml`) with the four loops under `SCHED_FIFO` at
/// `priority`, as TOML.
pub fn fifo_config(priority: u8) -> Result<String> {
    let mut cfg = valhil_core::config::Config::from_toml_str(
        valhil_core::supervisor::SIM_TOML,
        "deploy/sim.toml",
    )?;
    set_fifo(&mut cfg, priority)?;
    toml::to_string(&cfg).context("writing the bench's config")
}

/// Puts the four loops of `cfg` (plant, sensors, control, actuators) under `SCHED_FIFO` at
/// `priority`, strictly: a run refuses to start rather than fly at the normal priority when
/// the scheduler is not granted, so a bench never reports the wrong comparison.
pub fn set_fifo(cfg: &mut valhil_core::config::Config, priority: u8) -> Result<()> {
    anyhow::ensure!(
        (1..=99).contains(&priority),
        "--fifo {priority}: a SCHED_FIFO priority is 1 to 99"
    );
    let rt = &mut cfg.run.realtime;
    for node in [
        &mut rt.plant,
        &mut rt.sensors,
        &mut rt.control,
        &mut rt.actuators,
    ] {
        node.sched_fifo_priority = Some(priority);
        node.strict = true;
    }
    Ok(())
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
        median_ratio: median_of_finite(&pair_ratios),
        runs,
        pair_ratios,
        sched_fifo_priority: fifo,
    })
}

/// How the loops were scheduled, for a report's title.
fn scheduler(fifo: Option<u8>) -> String {
    fifo.map_or_else(
        || "at the normal scheduler".to_string(),
        |p| format!("under SCHED_FIFO {p}"),
    )
}

impl LoggerBench {
    /// A readable report.
    pub fn render(&self) -> String {
        let mut s = format!(
            "valhil run with the Rerun logger against without, {} s runs in ABBA order, loops {}\n{:>4} {:>7} {:>16} {:>14} {:>7} {:>12} {:>15} {:>7} {:>9}\n",
            self.duration_s,
            scheduler(self.sched_fifo_priority),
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

// ---- The same-run scheme ----------------------------------------------------------------

/// One phase of the same-run bench: the logger on or off for `phase_s`.
#[derive(Debug, Clone, Serialize)]
pub struct SameRunPhase {
    /// The logger recorded during this phase.
    pub logger: bool,
    /// Non-overlapping health windows of the control loop wholly inside the phase.
    pub windows: usize,
    /// Median over those windows of the control loop's wake-jitter p99 (µs).
    pub control_jitter_p99_us: f64,
    /// Deadline misses of the control loop during the phase.
    pub misses: u64,
}

/// The same-run bench's result.
#[derive(Debug, Clone, Serialize)]
pub struct SameRunBench {
    /// Length of each phase (s).
    pub phase_s: f64,
    /// The control loop's health window (s): each jitter p99 is over this many seconds.
    pub window_s: f64,
    /// Every phase, in the order flown.
    pub phases: Vec<SameRunPhase>,
    /// Per pair of neighbouring phases: control jitter p99 with the logger / without.
    pub pair_ratios: Vec<f64>,
    /// Median of the pair ratios (target ≤ 1.1).
    pub median_ratio: f64,
    /// Median window p99 over every window with the logger / over every window without.
    pub pooled_ratio: f64,
    /// Samples the logger recorded, all phases.
    pub logger_samples: u64,
    /// Samples it lost, all phases.
    pub logger_lost_samples: u64,
    /// The loops' `SCHED_FIFO` priority (`None`: the normal scheduler).
    pub sched_fifo_priority: Option<u8>,
}

/// The same-run bench's config: the built-in run config on a prefix and bus of its own, the
/// mission holding at its last waypoint for `hold_s`, optionally the loops under SCHED_FIFO.
fn same_run_config(
    tag: &str,
    hold_s: f64,
    fifo: Option<u8>,
) -> Result<valhil_core::config::Config> {
    let mut cfg = match fifo {
        Some(p) => valhil_core::config::Config::from_toml_str(&fifo_config(p)?, "bench.toml")?,
        None => valhil_core::config::Config::from_toml_str(
            valhil_core::supervisor::SIM_TOML,
            "deploy/sim.toml",
        )?,
    };
    cfg.run.prefix = tag.to_string();
    cfg.run.bus = format!("shm:{tag}");
    cfg.mission.hold_s = hold_s;
    Ok(cfg)
}

/// Kills a child on drop (the bench's run and logger must not outlive an error).
struct KillOnDrop(std::process::Child);

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Flies one `valhil run` (with `exe`) of `phases` phases of `phase_s` each, and starts and
/// stops `valhil-logger` (next to `exe`) between them in ABBA order (off, on, on, off, …),
/// reading the control loop's health as the run goes: the phases share the run, so a change
/// in the machine's load falls on neighbouring phases alike.
///
/// Each phase's figure is the median, over the control loop's non-overlapping health windows
/// (its last [`DEFAULT_WINDOW`](valhil_core::rtloop::DEFAULT_WINDOW) ticks) that lie wholly inside
/// it, of the window's wake-jitter p99; a logger's start (until it is subscribed) and stop
/// (until it has finished its file) fall between phases.
pub fn bench_logger_same_run(
    exe: &Path,
    dir: &Path,
    phases: usize,
    phase_s: f64,
    fifo: Option<u8>,
) -> Result<SameRunBench> {
    use std::io::{BufRead, BufReader};
    use std::process::Stdio;
    use std::time::{Duration, Instant};
    use valhil_core::ipc::samples::{LoopHealth, NodeId, now_ns};
    use valhil_core::ipc::services::{ServiceSet, Stream};

    anyhow::ensure!(phases >= 2, "--phases {phases}: at least 2");
    anyhow::ensure!(
        phase_s.is_finite() && phase_s >= 3.0,
        "--phase-s {phase_s}: at least 3 s"
    );
    let logger_bin = exe.with_file_name("valhil-logger");
    anyhow::ensure!(
        logger_bin.exists(),
        "{} not found: build it with `cargo build --release --bins`",
        logger_bin.display()
    );
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let tag = format!("benchsr{}", std::process::id());
    // The run outlasts the phases (the take-off and each logger start and stop come on top);
    // the bench stops it when they are done.
    let total_s = phases as f64 * (phase_s + 5.0) + 60.0;
    let cfg = same_run_config(&tag, total_s, fifo)?;
    let config = dir.join("bench.toml");
    std::fs::write(&config, toml::to_string(&cfg)?)
        .with_context(|| format!("writing {}", config.display()))?;
    let window_ns =
        (valhil_core::rtloop::DEFAULT_WINDOW as f64 * 1e9 / cfg.run.rates.control_hz) as u64;

    let services = ServiceSet::builder()
        .prefix(&tag)
        .node_name("bench-logger")
        .subscriber_buffer(512)
        .build()
        .context("opening the run's services")?;
    let mut health = services.subscriber::<LoopHealth>(Stream::Health(NodeId::Control))?;
    let run_log = dir.join("run.log");
    let mut run = KillOnDrop(
        Command::new(exe)
            .arg("run")
            .arg("--config")
            .arg(&config)
            .args(["--no-logger", "--json", "--duration", &total_s.to_string()])
            .current_dir(dir)
            .stdout(Stdio::piped())
            .stderr(std::fs::File::create(&run_log).context("creating run.log")?)
            .spawn()
            .context("spawning valhil run")?,
    );
    let run_failed = |what: &str| {
        let log = std::fs::read_to_string(&run_log).unwrap_or_default();
        anyhow::anyhow!("valhil run {what}; its stderr:\n{log}")
    };

    // Flying: health flows.
    let t0 = Instant::now();
    let mut last: Option<LoopHealth> = None;
    while last.is_none() {
        anyhow::ensure!(
            run.0.try_wait()?.is_none(),
            run_failed("ended before its control loop reported")
        );
        anyhow::ensure!(
            t0.elapsed() < Duration::from_secs(60),
            run_failed("sent no control-loop health in 60 s")
        );
        health.drain(|h| last = Some(*h))?;
        std::thread::sleep(Duration::from_millis(50));
    }

    let mut out = Vec::new();
    let (mut logger_samples, mut logger_lost) = (0u64, 0u64);
    for p in 0..phases {
        // ABBA: off, on, on, off, off, on, …
        let logger_on = matches!(p % 4, 1 | 2);
        let mut logger = if logger_on {
            let mut child = KillOnDrop(
                Command::new(&logger_bin)
                    .args(["--prefix", &tag, "--ready", "--json", "--config"])
                    .arg(&config)
                    .arg("--rrd")
                    .arg(dir.join(format!("phase{p}.rrd")))
                    .stdout(Stdio::piped())
                    .spawn()
                    .context("spawning valhil-logger")?,
            );
            let stdout = child.0.stdout.take().context("the logger's stdout")?;
            let mut lines = BufReader::new(stdout).lines();
            let first = lines.next().transpose()?;
            anyhow::ensure!(
                first.as_deref() == Some("ready"),
                "valhil-logger did not report ready ({first:?})"
            );
            Some((child, lines))
        } else {
            None
        };
        // What came before the phase is not its own.
        health.drain(|h| last = Some(*h))?;
        let start_ns = now_ns();
        let misses_before = last.map_or(0, |h| h.deadline_misses);
        let end_ns = start_ns + (phase_s * 1e9) as u64;
        let mut p99s = Vec::new();
        let mut next_window_ns = start_ns + window_ns;
        loop {
            // One drain after the end too: samples stamped up to it count.
            let done = now_ns() >= end_ns;
            anyhow::ensure!(run.0.try_wait()?.is_none(), run_failed("ended early"));
            health.drain(|h| {
                // A window wholly inside the phase and after the previous one.
                if h.timestamp_ns >= next_window_ns && h.timestamp_ns <= end_ns {
                    p99s.push(h.jitter.p99_ns as f64 / 1000.0);
                    next_window_ns = h.timestamp_ns + window_ns;
                }
                last = Some(*h);
            })?;
            if done {
                break;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        if let Some((child, lines)) = logger.take() {
            valhil_core::supervisor::terminate(&child.0);
            // The report is the one line of JSON the logger prints (after `ready`).
            let report = lines
                .map_while(Result::ok)
                .find(|l| l.trim_start().starts_with('{'));
            if let Some(line) = report {
                let r = LoggerReport::from_json(&line)
                    .with_context(|| format!("phase {}: reading valhil-logger's report", p + 1))?;
                logger_samples += r.samples;
                logger_lost += r.lost;
            }
            drop(child);
        }
        let misses_after = last.map_or(0, |h| h.deadline_misses);
        let phase = SameRunPhase {
            logger: logger_on,
            windows: p99s.len(),
            control_jitter_p99_us: median_of_finite(&p99s),
            misses: misses_after.saturating_sub(misses_before),
        };
        eprintln!(
            "bench logger: phase {} (logger {}): control jitter p99 {:.1} us (median of {} windows), {} misses",
            p + 1,
            if logger_on { "on" } else { "off" },
            phase.control_jitter_p99_us,
            phase.windows,
            phase.misses
        );
        out.push((phase, p99s));
    }
    valhil_core::supervisor::terminate(&run.0);
    let status = run.0.wait()?;
    anyhow::ensure!(
        status.success(),
        run_failed(&format!("exited with {status}"))
    );

    let pair_ratios: Vec<f64> = out
        .chunks_exact(2)
        .filter_map(|pair| {
            let on = pair.iter().find(|(p, _)| p.logger)?;
            let off = pair.iter().find(|(p, _)| !p.logger)?;
            Some(on.0.control_jitter_p99_us / off.0.control_jitter_p99_us)
        })
        .collect();
    let pooled = |logger: bool| {
        let all: Vec<f64> = out
            .iter()
            .filter(|(p, _)| p.logger == logger)
            .flat_map(|(_, w)| w.iter().copied())
            .collect();
        median_of_finite(&all)
    };
    Ok(SameRunBench {
        phase_s,
        window_s: window_ns as f64 / 1e9,
        median_ratio: median_of_finite(&pair_ratios),
        pooled_ratio: pooled(true) / pooled(false),
        pair_ratios,
        phases: out.into_iter().map(|(p, _)| p).collect(),
        logger_samples,
        logger_lost_samples: logger_lost,
        sched_fifo_priority: fifo,
    })
}

impl SameRunBench {
    /// A readable report.
    pub fn render(&self) -> String {
        let mut s = format!(
            "one valhil run, the Rerun logger started and stopped between {} s phases (ABBA), loops {}\n{:>5} {:>7} {:>8} {:>16} {:>7}\n",
            self.phase_s,
            scheduler(self.sched_fifo_priority),
            "phase",
            "logger",
            "windows",
            "control_p99_us",
            "misses"
        );
        for (i, p) in self.phases.iter().enumerate() {
            let _ = writeln!(
                s,
                "{:>5} {:>7} {:>8} {:>16.1} {:>7}",
                i + 1,
                if p.logger { "on" } else { "off" },
                p.windows,
                p.control_jitter_p99_us,
                p.misses
            );
        }
        let ratios: Vec<String> = self.pair_ratios.iter().map(|r| format!("{r:.2}")).collect();
        let _ = writeln!(
            s,
            "control jitter p99 (per {:.1} s window), logger on / off, per pair: {}; median {:.2}, pooled {:.2} (target <= 1.1)",
            self.window_s,
            ratios.join(", "),
            self.median_ratio,
            self.pooled_ratio
        );
        let _ = writeln!(
            s,
            "the logger recorded {} samples, lost {}",
            self.logger_samples, self.logger_lost_samples
        );
        s
    }
}

#[cfg(test)]
mod tests {
    use super::{fifo_config, same_run_config};

    #[test]
    fn same_run_config_has_its_own_bus_and_a_long_hold() {
        let cfg = same_run_config("benchsr7", 300.0, None).unwrap();
        assert_eq!(cfg.run.prefix, "benchsr7");
        assert_eq!(cfg.run.bus, "shm:benchsr7");
        assert_eq!(cfg.mission.hold_s, 300.0);
        assert_eq!(cfg.run.realtime.control.sched_fifo_priority, None);
        let cfg = same_run_config("benchsr7", 300.0, Some(30)).unwrap();
        assert_eq!(cfg.run.realtime.control.sched_fifo_priority, Some(30));
        assert_eq!(cfg.run.bus, "shm:benchsr7");
        // It reads back as a run config (what `valhil run --config` does with it).
        let text = toml::to_string(&cfg).unwrap();
        assert_eq!(
            valhil_core::config::Config::from_toml_str(&text, "bench.toml").unwrap(),
            cfg
        );
    }

    #[test]
    fn fifo_config_sets_every_loop_and_refuses_bad_priorities() {
        let text = fifo_config(40).unwrap();
        let cfg = valhil_core::config::Config::from_toml_str(&text, "bench.toml").unwrap();
        let rt = &cfg.run.realtime;
        for node in [&rt.plant, &rt.sensors, &rt.control, &rt.actuators] {
            assert_eq!(node.sched_fifo_priority, Some(40));
            assert!(node.strict);
        }
        // The rest is the built-in run config.
        let sim =
            valhil_core::config::Config::from_toml_str(valhil_core::supervisor::SIM_TOML, "sim")
                .unwrap();
        assert_eq!(cfg.run.bus, sim.run.bus);
        assert_eq!(cfg.mission.waypoints_m, sim.mission.waypoints_m);
        for bad in [0, 100] {
            let e = fifo_config(bad).unwrap_err().to_string();
            assert!(e.contains("--fifo") && e.contains("1 to 99"), "{e}");
        }
    }
}
