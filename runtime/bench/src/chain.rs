//! `valhil bench chain`: the whole path, sensor frame sent to ESC command frame sent, in each
//! schedule (`run.schedule`), measured side by side in one invocation, with the floor the
//! transports set.
//!
//! - **The runs.** The same mission (VAL at 3.37 kg, the default path unless `--duration-s`
//!   cuts it short) flown once per schedule per pair, alternated in ABBA order (timer,
//!   triggered, triggered, timer, ...), each a whole `valhil run` (every loop its own process,
//!   no logger). From each run's summary: the end-to-end latency (`sensor_to_esc`: median,
//!   p99, max over the sensor frames), state to command, the tracking RMS, the deadline
//!   misses.
//! - **The floor**, measured in the same invocation before the runs: the three hops of the
//!   chain with nothing but the transports, each woken by its producer:
//!   - the bus hop (plant to sensors): the shm bus between two processes with blocking
//!     receives (`valhil bench can`'s `shm bus, blocking` series: half a round trip);
//!   - two sample hops (sensors to control, control to actuators): a raw iceoryx2 sample
//!     (`ipc` flavour, `loan_uninit`, `write_payload`, `send`) followed by an iceoryx2 event
//!     notification, received by a thread blocked in the event listener of its own iceoryx2
//!     node, one way (stamp at the send, clock read after the receive: one clock, no halving).
//!     Two threads of one process, not two processes: the wake-up is the same kernel path (a
//!     Unix datagram socket), the scheduler's choices may differ.
//!
//!   The floor is the bus hop plus twice the sample hop, median for median and p99 for p99:
//!   what a chain that did nothing but wake and pass its sample would take.
//!
//! On a 2-core machine the runs measure the scheduler as much as the code; read the figures
//! with the machine they were taken on. No test asserts on them.

use std::path::Path;
use std::process::Command;
use std::time::Duration;

use anyhow::{Context, Result};
use iceoryx2::prelude::*;
use serde::Serialize;
use valhil_core::config::Schedule;
use valhil_core::ipc::samples::{StateEstimate, now_ns};
use valhil_core::stats::median_of_finite;
use valhil_core::supervisor::{LatencyFigures, RunSummary};

use crate::can::latency::{BenchConfig as CanBenchConfig, LatencyStats, shm_one_way_latency};

/// One run's figures.
#[derive(Debug, Clone, Serialize)]
pub struct ChainRun {
    /// `timer` or `triggered`.
    pub schedule: String,
    /// Sensor frame sent to ESC command frame sent.
    pub sensor_to_esc: LatencyFigures,
    /// State sample to command.
    pub state_to_command: LatencyFigures,
    /// RMS horizontal tracking error over the path and hold (m).
    pub rms_xy_m: f64,
    /// The run tracked by the criteria.
    pub tracks: bool,
    /// Deadline misses, all loops.
    pub misses: u64,
}

/// One schedule's figures over its runs: medians of the per-run figures.
#[derive(Debug, Clone, Serialize)]
pub struct ChainMode {
    /// `timer` or `triggered`.
    pub schedule: String,
    /// Median over runs of the end-to-end median (µs).
    pub median_us: f64,
    /// Median over runs of the end-to-end p99 (µs).
    pub p99_us: f64,
    /// Largest end-to-end latency of any run (µs).
    pub max_us: f64,
    /// Median over runs of the tracking RMS (m).
    pub rms_xy_m: f64,
    /// Runs that tracked, of all.
    pub tracked: usize,
    /// Runs.
    pub runs: usize,
}

/// The floor of the chain: its three hops with nothing but the transports.
#[derive(Debug, Clone, Serialize)]
pub struct ChainFloor {
    /// The shm bus between two processes, blocking receives (half a round trip).
    pub bus_hop: LatencyStats,
    /// A raw iceoryx2 sample and an event wake-up, one way between two threads.
    pub sample_hop: LatencyStats,
    /// bus + 2 x sample, medians (µs).
    pub median_us: f64,
    /// bus + 2 x sample, p99s (µs).
    pub p99_us: f64,
}

/// What `valhil bench chain` measured.
#[derive(Debug, Clone, Serialize)]
pub struct ChainBench {
    /// The floor.
    pub floor: ChainFloor,
    /// Every run, in the order flown.
    pub runs: Vec<ChainRun>,
    /// Per schedule, over its runs.
    pub modes: Vec<ChainMode>,
    /// Triggered end-to-end median / floor median (target <= 5).
    pub triggered_over_floor_median: f64,
    /// Triggered end-to-end p99 / floor p99 (target <= 10).
    pub triggered_over_floor_p99: f64,
    /// Timer end-to-end median / triggered end-to-end median (target >= 10).
    pub timer_over_triggered_median: f64,
    /// `--duration-s`, if the runs were cut short.
    pub duration_s: Option<f64>,
}

/// The config each run flies: the default mission at 3.37 kg, on `schedule`.
pub fn config(schedule: Schedule) -> String {
    format!(
        "[run]\nauto_arm = true\nschedule = \"{}\"\n[run.tic]\nports = [\"emulated\"]\n",
        schedule.name()
    )
}

fn one_run(
    exe: &Path,
    dir: &Path,
    schedule: Schedule,
    duration_s: Option<f64>,
) -> Result<ChainRun> {
    let cfg = dir.join(format!("{}.toml", schedule.name()));
    std::fs::write(&cfg, config(schedule)).with_context(|| format!("writing {}", cfg.display()))?;
    let bus = format!("shm:benchchain{}", std::process::id());
    let mut cmd = Command::new(exe);
    cmd.arg("run")
        .arg("--config")
        .arg(&cfg)
        .args(["--json", "--no-logger", "--bus", &bus])
        .current_dir(dir);
    if let Some(d) = duration_s {
        cmd.args(["--duration", &d.to_string()]);
    }
    let out = cmd.output().context("spawning valhil run")?;
    let s = RunSummary::from_json(&String::from_utf8_lossy(&out.stdout)).with_context(|| {
        format!(
            "reading the summary of the {} run: {}",
            schedule.name(),
            String::from_utf8_lossy(&out.stderr)
        )
    })?;
    Ok(ChainRun {
        schedule: schedule.name().into(),
        sensor_to_esc: s.sensor_to_esc,
        state_to_command: s.state_to_command,
        rms_xy_m: s.rms_xy_m,
        tracks: s.tracks,
        misses: s.loops.values().map(|l| l.misses).sum(),
    })
}

/// One way, a raw iceoryx2 sample and an event wake-up between two threads (see the
/// [module docs](self)): `rounds` measurements after `warmup`.
pub fn sample_hop(rounds: usize, warmup: usize) -> Result<LatencyStats> {
    type F = ipc::Service;
    let name = format!("valhil-bench-chain-{}-{}", std::process::id(), now_ns());
    let (ready_tx, ready_rx) = crossbeam::channel::bounded::<()>(1);
    let (ack_tx, ack_rx) = crossbeam::channel::bounded::<Option<u64>>(1);
    let total = rounds + warmup;
    let service = name.clone();
    let receiver = std::thread::spawn(move || -> Result<()> {
        let node = NodeBuilder::new()
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<F>()?;
        let sn = ServiceName::new(&service)?;
        let ps = node
            .service_builder(&sn)
            .publish_subscribe::<StateEstimate>()
            .open_or_create()?;
        let ev = node.service_builder(&sn).event().open_or_create()?;
        let sub = ps.subscriber_builder().create()?;
        let listener = ev.listener_builder().create()?;
        let _ = ready_tx.send(());
        for _ in 0..total {
            let mut got = None;
            while got.is_none() {
                if listener.timed_wait(|_| {}, Duration::from_secs(10))? == 0 {
                    anyhow::bail!("no wake-up within 10 s");
                }
                while let Some(s) = sub.receive()? {
                    got = Some(now_ns().saturating_sub(s.payload().timestamp_ns));
                }
            }
            if ack_tx.send(got).is_err() {
                break;
            }
        }
        Ok(())
    });
    let node = NodeBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<F>()?;
    let sn = ServiceName::new(&name)?;
    let ps = node
        .service_builder(&sn)
        .publish_subscribe::<StateEstimate>()
        .open_or_create()?;
    let ev = node.service_builder(&sn).event().open_or_create()?;
    let publisher = ps.publisher_builder().create()?;
    let notifier = ev.notifier_builder().create()?;
    ready_rx
        .recv_timeout(Duration::from_secs(10))
        .context("the receiving thread did not start")?;
    let mut samples = Vec::with_capacity(rounds);
    for i in 0..total {
        let sample = publisher.loan_uninit()?;
        let sample = sample.write_payload(StateEstimate {
            timestamp_ns: now_ns(),
            sequence: i as u64,
            ..StateEstimate::default()
        });
        sample.send()?;
        notifier.notify()?;
        let one_way = ack_rx
            .recv_timeout(Duration::from_secs(10))
            .context("no answer from the receiving thread")?;
        if i >= warmup
            && let Some(ns) = one_way
        {
            samples.push(ns);
        }
    }
    receiver
        .join()
        .map_err(|_| anyhow::anyhow!("the receiving thread panicked"))??;
    LatencyStats::from_samples(samples).context("no sample hop measured")
}

fn mode_of(runs: &[ChainRun], schedule: Schedule) -> ChainMode {
    let r: Vec<&ChainRun> = runs
        .iter()
        .filter(|r| r.schedule == schedule.name())
        .collect();
    let med = |f: &dyn Fn(&ChainRun) -> f64| {
        median_of_finite(&r.iter().map(|x| f(x)).collect::<Vec<_>>())
    };
    ChainMode {
        schedule: schedule.name().into(),
        median_us: med(&|x| x.sensor_to_esc.median_us),
        p99_us: med(&|x| x.sensor_to_esc.p99_us),
        max_us: r.iter().map(|x| x.sensor_to_esc.max_us).fold(0.0, f64::max),
        rms_xy_m: med(&|x| x.rms_xy_m),
        tracked: r.iter().filter(|x| x.tracks).count(),
        runs: r.len(),
    }
}

/// Measures the floor, then flies `pairs` pairs of runs with `exe` (the `valhil` binary) in
/// `dir`, ABBA.
pub fn bench_chain(
    exe: &Path,
    dir: &Path,
    pairs: usize,
    duration_s: Option<f64>,
) -> Result<ChainBench> {
    anyhow::ensure!(pairs >= 1, "--pairs {pairs}: at least one pair");
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let bus_hop = shm_one_way_latency(Command::new(exe), &CanBenchConfig::default())
        .context("the bus hop (shm bus between two processes)")?
        .shm_blocking;
    let sample_hop = sample_hop(20_000, 2_000).context("the sample hop")?;
    let us = |ns: u64| ns as f64 / 1000.0;
    let floor = ChainFloor {
        median_us: us(bus_hop.median_ns) + 2.0 * us(sample_hop.median_ns),
        p99_us: us(bus_hop.p99_ns) + 2.0 * us(sample_hop.p99_ns),
        bus_hop,
        sample_hop,
    };
    let mut runs = Vec::new();
    for p in 0..pairs {
        let order = if p % 2 == 0 {
            [Schedule::Timer, Schedule::Triggered]
        } else {
            [Schedule::Triggered, Schedule::Timer]
        };
        for schedule in order {
            let r = one_run(exe, dir, schedule, duration_s)?;
            eprintln!(
                "bench chain: run {} ({}): sensor to ESC median {:.0} us, p99 {:.0} us; rms xy {:.3} m",
                runs.len() + 1,
                r.schedule,
                r.sensor_to_esc.median_us,
                r.sensor_to_esc.p99_us,
                r.rms_xy_m
            );
            runs.push(r);
        }
    }
    let timer = mode_of(&runs, Schedule::Timer);
    let triggered = mode_of(&runs, Schedule::Triggered);
    Ok(ChainBench {
        triggered_over_floor_median: triggered.median_us / floor.median_us,
        triggered_over_floor_p99: triggered.p99_us / floor.p99_us,
        timer_over_triggered_median: timer.median_us / triggered.median_us,
        floor,
        runs,
        modes: vec![timer, triggered],
        duration_s,
    })
}

impl ChainBench {
    /// A readable report.
    pub fn render(&self) -> String {
        let f = &self.floor;
        let us = |ns: u64| ns as f64 / 1000.0;
        let mut s = format!(
            "valhil bench chain: sensor frame sent to ESC command frame sent, {} pairs of runs (ABBA){}\n",
            self.runs.len() / 2,
            self.duration_s.map_or_else(
                || ", whole mission".to_string(),
                |d| format!(", {d:.0} s each")
            )
        );
        s += &format!(
            "  floor: bus hop median {:.1} us (p99 {:.1}) + 2 x sample hop median {:.1} us (p99 {:.1}) = median {:.1} us, p99 {:.1} us\n",
            us(f.bus_hop.median_ns),
            us(f.bus_hop.p99_ns),
            us(f.sample_hop.median_ns),
            us(f.sample_hop.p99_ns),
            f.median_us,
            f.p99_us
        );
        for (i, r) in self.runs.iter().enumerate() {
            s += &format!(
                "  run {:2} {:9}  sensor to ESC median {:7.1} us  p99 {:7.1} us  max {:8.1} us  state to command median {:6.1} us  rms xy {:.3} m  misses {}\n",
                i + 1,
                r.schedule,
                r.sensor_to_esc.median_us,
                r.sensor_to_esc.p99_us,
                r.sensor_to_esc.max_us,
                r.state_to_command.median_us,
                r.rms_xy_m,
                r.misses
            );
        }
        for m in &self.modes {
            s += &format!(
                "  {:9}: median {:7.1} us, p99 {:7.1} us, max {:8.1} us, rms xy {:.3} m, tracked {}/{}\n",
                m.schedule, m.median_us, m.p99_us, m.max_us, m.rms_xy_m, m.tracked, m.runs
            );
        }
        s += &format!(
            "  triggered / floor: median {:.2} (target <= 5), p99 {:.2} (target <= 10); timer / triggered median {:.1} (target >= 10)\n",
            self.triggered_over_floor_median,
            self.triggered_over_floor_p99,
            self.timer_over_triggered_median
        );
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_two_configs_differ_only_in_the_schedule() {
        use valhil_core::config::Config;
        let a = Config::from_toml_str(&config(Schedule::Timer), "a").unwrap();
        let mut b = Config::from_toml_str(&config(Schedule::Triggered), "b").unwrap();
        assert_eq!(
            (a.run.schedule, b.run.schedule),
            (Schedule::Timer, Schedule::Triggered)
        );
        b.run.schedule = Schedule::Timer;
        assert_eq!(a, b);
    }

    /// The sample hop measures something: every round trip of the two threads gives one
    /// one-way figure.
    #[test]
    fn the_sample_hop_takes_one_figure_per_round() {
        let s = sample_hop(50, 5).unwrap();
        assert_eq!(s.samples, 50);
        assert!(s.min_ns <= s.median_ns && s.median_ns <= s.max_ns);
    }
}
