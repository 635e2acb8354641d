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
//! **The config.** Every run flies the base config (`valhil bench chain --config`, the key
//! defaults without it) with `run.schedule` set to the run's, `run.auto_arm` on and emulated
//! Tic boards ([`config`]); `--fifo N` puts the four loops under `SCHED_FIFO` at priority N,
//! strictly (a run refuses to start without the privilege).
//!
//! On a 2-core machine the runs measure the scheduler as much as the code; read the figures
//! with the machine they were taken on. No test asserts on them.

use std::path::Path;
use std::process::Command;
use std::time::Duration;

use anyhow::{Context, Result};
use iceoryx2::prelude::*;
use serde::Serialize;
use valhil_core::config::{Config, Schedule};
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
    /// `valhil run`'s exit status (0: the run ended as planned; 4 a failsafe, 5 a crash).
    pub exit_code: Option<i32>,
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
    /// `--fifo`: the loops' `SCHED_FIFO` priority, if any.
    pub sched_fifo_priority: Option<u8>,
}

/// The config a run on `schedule` flies, as TOML: `base` (the mission at its payload, 3.37 kg
/// by default) with `run.schedule` set, `run.auto_arm` on, emulated Tic boards, and with
/// `fifo` the four loops under `SCHED_FIFO` at that priority (strict).
///
/// ```
/// use valhil_core::config::{Config, Schedule};
/// let mut base = Config::default();
/// base.run.payload_kg = 0.5;
/// let toml = valhil_bench::chain::config(&base, Schedule::Timer, Some(10)).unwrap();
/// let cfg = Config::from_toml_str(&toml, "chain.toml").unwrap();
/// assert_eq!((cfg.run.schedule, cfg.run.payload_kg), (Schedule::Timer, 0.5));
/// assert_eq!(cfg.run.realtime.sensors.sched_fifo_priority, Some(10));
/// assert!(valhil_bench::chain::config(&base, Schedule::Timer, Some(0)).is_err());
/// ```
pub fn config(base: &Config, schedule: Schedule, fifo: Option<u8>) -> Result<String> {
    let mut cfg = base.clone();
    cfg.run.schedule = schedule;
    cfg.run.auto_arm = true;
    cfg.run.tic.ports = vec!["emulated".into()];
    if let Some(p) = fifo {
        crate::logger::set_fifo(&mut cfg, p)?;
    }
    toml::to_string(&cfg).context("writing the chain bench's config")
}

fn one_run(
    exe: &Path,
    dir: &Path,
    toml: &str,
    schedule: Schedule,
    opts: &ChainOptions,
) -> Result<ChainRun> {
    let cfg = dir.join(format!("{}.toml", schedule.name()));
    std::fs::write(&cfg, toml).with_context(|| format!("writing {}", cfg.display()))?;
    let bus = format!("shm:benchchain{}", std::process::id());
    let mut cmd = Command::new(exe);
    cmd.arg("run")
        .arg("--config")
        .arg(&cfg)
        .args(["--json", "--no-logger", "--bus", &bus])
        .current_dir(dir);
    if let Some(d) = opts.duration_s {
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
    if !out.status.success() {
        // A run that failed safe or crashed still has a summary: its figures count, and what
        // went wrong is said here (its warnings and errors, when they came) and in the report
        // (`exit_code`, `tracks`).
        eprintln!(
            "bench chain: the {} run ended with {}; its warnings and errors:",
            schedule.name(),
            out.status
        );
        for e in s
            .events
            .iter()
            .filter(|e| e.level == "warn" || e.level == "error")
        {
            eprintln!(
                "  {:8.3} s  {:<10} {:<16} {}",
                e.t_s, e.node, e.code, e.text
            );
        }
    }
    Ok(ChainRun {
        exit_code: out.status.code(),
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

/// What `valhil bench chain` flies.
#[derive(Debug, Clone, Default)]
pub struct ChainOptions {
    /// Pairs of runs, one per schedule each (at least 1).
    pub pairs: usize,
    /// Cut each run short after this long (s); `None`: the whole mission.
    pub duration_s: Option<f64>,
    /// The config every run starts from (see [`config`]).
    pub base: Config,
    /// The loops' `SCHED_FIFO` priority (1 to 99), if any.
    pub fifo: Option<u8>,
}

/// Measures the floor, then flies `opts.pairs` pairs of runs with `exe` (the `valhil` binary)
/// in `dir`, ABBA.
pub fn bench_chain(exe: &Path, dir: &Path, opts: &ChainOptions) -> Result<ChainBench> {
    let pairs = opts.pairs;
    anyhow::ensure!(pairs >= 1, "--pairs {pairs}: at least one pair");
    // Both configs first: a bad base or priority is refused before anything is measured.
    let timer_toml = config(&opts.base, Schedule::Timer, opts.fifo)?;
    let triggered_toml = config(&opts.base, Schedule::Triggered, opts.fifo)?;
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
            let toml = match schedule {
                Schedule::Timer => &timer_toml,
                Schedule::Triggered => &triggered_toml,
            };
            let r = one_run(exe, dir, toml, schedule, opts)?;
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
        duration_s: opts.duration_s,
        sched_fifo_priority: opts.fifo,
    })
}

impl ChainBench {
    /// A readable report.
    pub fn render(&self) -> String {
        let f = &self.floor;
        let us = |ns: u64| ns as f64 / 1000.0;
        let mut s = format!(
            "valhil bench chain: sensor frame sent to ESC command frame sent, {} pairs of runs (ABBA){}{}\n",
            self.runs.len() / 2,
            self.duration_s.map_or_else(
                || ", whole mission".to_string(),
                |d| format!(", {d:.0} s each")
            ),
            self.sched_fifo_priority
                .map_or_else(String::new, |p| format!(", loops under SCHED_FIFO {p}"))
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
                "  run {:2} {:9}  sensor to ESC median {:7.1} us  p99 {:7.1} us  max {:8.1} us  state to command median {:6.1} us  rms xy {:.3} m  misses {}{}\n",
                i + 1,
                r.schedule,
                r.sensor_to_esc.median_us,
                r.sensor_to_esc.p99_us,
                r.sensor_to_esc.max_us,
                r.state_to_command.median_us,
                r.rms_xy_m,
                r.misses,
                match r.exit_code {
                    Some(0) => String::new(),
                    c => format!("  EXIT {c:?}"),
                }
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

    /// The two configs differ only in the schedule, and keep every key of the base; the
    /// base's own schedule does not leak into either.
    #[test]
    fn the_two_configs_differ_only_in_the_schedule() {
        let mut base = Config::default();
        base.run.payload_kg = 0.25;
        base.run.schedule = Schedule::Timer;
        let read = |s| Config::from_toml_str(&config(&base, s, None).unwrap(), "c").unwrap();
        let (a, mut b) = (read(Schedule::Timer), read(Schedule::Triggered));
        assert_eq!(
            (a.run.schedule, b.run.schedule),
            (Schedule::Timer, Schedule::Triggered)
        );
        assert_eq!((a.run.payload_kg, a.run.auto_arm), (0.25, true));
        assert_eq!(a.run.tic.ports, ["emulated"]);
        b.run.schedule = Schedule::Timer;
        assert_eq!(a, b);
        assert_eq!(a.run.realtime, base.run.realtime);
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
