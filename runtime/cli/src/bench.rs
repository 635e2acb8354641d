//! The bench group: `valhil bench sim|ipc|loop|logger|faults|chain|soak|can`, each a call into
//! `valhil-bench` and a print of its report.

use anyhow::{Context, Result};
use clap::{Args, Subcommand};
use valhil_lab::command::{Common, f64_in, load_config, threads, u64_in, usize_in};

/// The output option of a bench that flies a configuration of its own, or none: it takes no
/// `--config` (clap refuses one, rather than the bench ignoring it).
#[derive(Args, Debug, Clone)]
pub struct Output {
    /// Print one JSON document on stdout instead of tables.
    #[arg(long)]
    pub json: bool,
}

use crate::print_report;

/// The subcommands of `valhil bench`.
#[derive(Subcommand)]
pub enum BenchWhat {
    /// CAN figures: the shm bus's one-way latency to another process next to a raw iceoryx2
    /// sample's, measured in the same run.
    Can {
        #[command(flatten)]
        common: Output,
        /// Round trips per series (1..=10^7).
        #[arg(long, default_value_t = 2000, value_parser = usize_in(1, 10_000_000))]
        rounds: usize,
    },
    /// One-way sample latency between two processes: raw iceoryx2, valhil's sample path,
    /// UDP over loopback, and a crossbeam channel between threads, in the same run.
    Ipc {
        #[command(flatten)]
        common: Output,
        /// Round trips per transport (1..=10^7).
        #[arg(long, default_value_t = 20_000, value_parser = usize_in(1, 10_000_000))]
        rounds: usize,
    },
    /// 1 kHz wake jitter of valhil's loop against a bare clock_nanosleep loop, in one run.
    Loop {
        #[command(flatten)]
        common: Output,
        /// Total time, split between the two loops (s, 0.1..=600).
        #[arg(long, default_value_t = 20.0, value_parser = f64_in(0.1, 600.0, "s"))]
        duration_s: f64,
        /// Loop rate (Hz, 1..=10000).
        #[arg(long, default_value_t = 1000.0, value_parser = f64_in(1.0, 10_000.0, "Hz"))]
        rate_hz: f64,
        /// SCHED_FIFO priority for both loops (0 = none).
        #[arg(long, default_value_t = 0)]
        fifo: u8,
    },
    /// Control-loop wake jitter p99 of `valhil run` with the Rerun logger on against off, in
    /// paired runs (ABBA order), and the logger's sustained throughput.
    Logger {
        #[command(flatten)]
        common: Output,
        /// Pairs of runs (one with the logger, one without; 1..=1000).
        #[arg(long, default_value_t = 3, value_parser = usize_in(1, 1000))]
        pairs: usize,
        /// Length of each run (s, 1..=3600).
        #[arg(long, default_value_t = 20.0, value_parser = f64_in(1.0, 3600.0, "s"))]
        duration_s: f64,
        /// Fly the loops under SCHED_FIFO at this priority (1 to 99; 0 = the normal
        /// scheduler), as on a companion computer; needs CAP_SYS_NICE or root.
        #[arg(long, default_value_t = 0)]
        fifo: u8,
        /// One run instead of pairs: the logger started and stopped between phases of it.
        #[arg(long)]
        same_run: bool,
        /// With --same-run: phases (ABBA: off, on, on, off, ...; 1..=1000).
        #[arg(long, default_value_t = 8, value_parser = usize_in(1, 1000))]
        phases: usize,
        /// With --same-run: length of each phase (s, 1..=3600).
        #[arg(long, default_value_t = 10.0, value_parser = f64_in(1.0, 3600.0, "s"))]
        phase_s: f64,
    },
    /// What the fault injector costs a run that injects nothing: plant and control wake
    /// jitter p99 with the injector present against absent (`run.fault_injection`), in
    /// paired hovers (ABBA order).
    Faults {
        #[command(flatten)]
        common: Output,
        /// Pairs of runs (1..=1000).
        #[arg(long, default_value_t = 3, value_parser = usize_in(1, 1000))]
        pairs: usize,
        /// Length of each run (s, 2..=3600).
        #[arg(long, default_value_t = 15.0, value_parser = f64_in(2.0, 3600.0, "s"))]
        duration_s: f64,
    },
    /// What journaling costs the loops (wake jitter p99 of the plant, sensors, control and
    /// actuators with `run.journal` on against off, in paired hovers, ABBA order), each journal's size
    /// per minute, and each journal replayed here, timed (speed as a multiple of real time).
    Journal {
        #[command(flatten)]
        common: Output,
        /// Pairs of runs (1..=1000).
        #[arg(long, default_value_t = 3, value_parser = usize_in(1, 1000))]
        pairs: usize,
        /// Length of each run (s, 2..=3600).
        #[arg(long, default_value_t = 15.0, value_parser = f64_in(2.0, 3600.0, "s"))]
        duration_s: f64,
    },
    /// Sensor frame sent to ESC command frame sent in each schedule (`run.schedule`: timer,
    /// triggered), whole `valhil run`s alternated ABBA, next to the floor of the chain's hops
    /// (the shm bus between processes, raw iceoryx2 sample + event wake-up) measured in the
    /// same invocation; with the tracking RMS of each run.
    Chain {
        #[command(flatten)]
        common: Common,
        /// Pairs of runs, one per schedule each (1..=1000).
        #[arg(long, default_value_t = 2, value_parser = usize_in(1, 1000))]
        pairs: usize,
        /// Cut each run short after this long (s, 5..=3600) [default: the whole mission].
        #[arg(long, value_parser = f64_in(5.0, 3600.0, "s"))]
        duration_s: Option<f64>,
        /// Fly the four loops under SCHED_FIFO at this priority (1 to 99; 0 = the normal
        /// scheduler), strictly: a run refuses to start without CAP_SYS_NICE or root.
        #[arg(long, default_value_t = 0)]
        fifo: u8,
    },
    /// A long `valhil run` (the mission, then a hold): per node and the logger, RSS at the
    /// start and the end (growth target < 1 MB/h), deadline misses, lost samples, and the
    /// recording's size once a minute.
    Soak {
        #[command(flatten)]
        common: Output,
        /// Length of the run (s).
        #[arg(long, default_value_t = 3600.0)]
        duration_s: f64,
    },
    /// Closed-loop steps per second on one thread, and the default sweep's wall time.
    Sim {
        #[command(flatten)]
        common: Common,
        /// Steps timed per airframe (1..=10^10).
        #[arg(long, default_value_t = 2_000_000, value_parser = u64_in(1, 10_000_000_000))]
        steps: u64,
    },
}

/// When this process was started as the peer of `valhil bench can` or `valhil bench ipc`
/// (they re-run this binary), serves as the peer and returns `Some(result)`, for `main` to
/// return at once; otherwise `None`.
pub fn serve_peer_if_requested() -> Option<Result<()>> {
    if let Some(r) = valhil_bench::can::serve_peer_if_requested() {
        return Some(r.context("bench peer"));
    }
    valhil_bench::ipc::serve_bench_peer_if_requested().map(|r| r.context("ipc bench peer"))
}

/// Runs `bench` with this program's path and a scratch folder of its own
/// (`valhil-bench-<name>-<pid>` in the temp dir), removed afterwards whatever the result.
fn with_scratch<T>(
    name: &str,
    bench: impl FnOnce(&std::path::Path, &std::path::Path) -> Result<T>,
) -> Result<T> {
    let exe = std::env::current_exe().context("finding this program's path")?;
    let dir = std::env::temp_dir().join(format!("valhil-bench-{name}-{}", std::process::id()));
    let r = bench(&exe, &dir);
    let _ = std::fs::remove_dir_all(&dir);
    r
}

/// Runs the benchmark `what` and prints its report.
pub fn bench(what: BenchWhat) -> Result<()> {
    match what {
        BenchWhat::Can { common, rounds } => bench_can(&common, rounds),
        BenchWhat::Ipc { common, rounds } => {
            let cfg = valhil_bench::ipc::BenchIpcConfig {
                rounds,
                ..Default::default()
            };
            let r = valhil_bench::ipc::bench_ipc(&cfg)?;
            print_report(common.json, &r, |r| r.render())
        }
        BenchWhat::Loop {
            common,
            duration_s,
            rate_hz,
            fifo,
        } => {
            let mut opts = valhil_bench::jitter::LoopBenchOptions::default();
            if fifo > 0 {
                opts.rt.sched_fifo_priority = Some(fifo);
            }
            let r = valhil_bench::jitter::bench_loop(rate_hz, duration_s, &opts)?;
            print_report(common.json, &r, |r| r.render())
        }
        BenchWhat::Logger {
            common,
            pairs,
            duration_s,
            fifo,
            same_run,
            phases,
            phase_s,
        } => {
            let exe = std::env::current_exe().context("finding this program's path")?;
            let dir =
                std::env::temp_dir().join(format!("valhil-bench-logger-{}", std::process::id()));
            let fifo = (fifo > 0).then_some(fifo);
            if same_run {
                let r =
                    valhil_bench::logger::bench_logger_same_run(&exe, &dir, phases, phase_s, fifo);
                let _ = std::fs::remove_dir_all(&dir);
                let r = r?;
                return print_report(common.json, &r, |r| r.render());
            }
            let r = valhil_bench::logger::bench_logger(&exe, &dir, pairs, duration_s, fifo);
            let _ = std::fs::remove_dir_all(&dir);
            let r = r?;
            print_report(common.json, &r, |r| r.render())
        }
        BenchWhat::Chain {
            common,
            pairs,
            duration_s,
            fifo,
        } => {
            let opts = valhil_bench::chain::ChainOptions {
                pairs,
                duration_s,
                base: load_config(&common.config)?,
                fifo: (fifo > 0).then_some(fifo),
            };
            let r = with_scratch("chain", |exe, dir| {
                valhil_bench::chain::bench_chain(exe, dir, &opts)
            })?;
            print_report(common.json, &r, |r| r.render())
        }
        BenchWhat::Faults {
            common,
            pairs,
            duration_s,
        } => {
            let r = with_scratch("faults", |exe, dir| {
                valhil_bench::faults::bench_faults(exe, dir, pairs, duration_s)
            })?;
            print_report(common.json, &r, |r| r.render())
        }
        BenchWhat::Journal {
            common,
            pairs,
            duration_s,
        } => {
            let r = with_scratch("journal", |exe, dir| {
                valhil_bench::journal::bench_journal(exe, dir, pairs, duration_s)
            })?;
            print_report(common.json, &r, |r| r.render())
        }
        BenchWhat::Soak { common, duration_s } => {
            let r = with_scratch("soak", |exe, dir| {
                valhil_bench::soak::bench_soak(exe, dir, duration_s)
            })?;
            print_report(common.json, &r, |r| r.render())
        }
        BenchWhat::Sim { common, steps } => bench_sim(&common, steps),
    }
}

/// The build profile, as the text reports name it.
fn build() -> &'static str {
    if cfg!(debug_assertions) {
        "debug"
    } else {
        "release"
    }
}

fn bench_sim(common: &Common, steps: u64) -> Result<()> {
    let cfg = load_config(&common.config)?;
    let n = threads(None);
    let r = valhil_bench::sim::bench_sim(&cfg, steps, n)?;
    if common.json {
        println!("{}", serde_json::to_string_pretty(&r)?);
    } else {
        println!("valhil bench sim ({} build)", build());
        for (a, s) in &r.steps_per_s {
            println!("  closed-loop steps/s, one thread, {a:<8}: {s:>12.0}  (target >= 1,000,000)");
        }
        println!(
            "  default payload sweep: {} flights on {} threads in {:.2} s wall (target < 10 s)",
            r.sweep_flights, r.sweep_threads, r.sweep_wall_s
        );
    }
    Ok(())
}

fn bench_can(common: &Output, rounds: usize) -> Result<()> {
    use valhil_bench::can::{BenchConfig, DEFAULT_ITERATIONS, bench_codec, shm_one_way_latency};
    let exe = std::env::current_exe().context("finding this program's path")?;
    let cfg = BenchConfig {
        rounds,
        ..BenchConfig::default()
    };
    let codec = bench_codec(DEFAULT_ITERATIONS);
    let sensors = valhil_drivers::emulated::sensors::bus_load(&Default::default());
    let escs =
        valhil_drivers::dronecan::bus_load::esc_bus_load(&Default::default(), &Default::default());
    let latency = shm_one_way_latency(std::process::Command::new(exe), &cfg)
        .context("shm latency benchmark")?;
    if common.json {
        let doc = serde_json::json!({
            "codec": codec,
            "shm_latency": latency,
            "bus_load_pct": {"escs": escs.percent_of_1mbit(), "sensors": sensors.percent_of_1mbit()},
        });
        println!("{}", serde_json::to_string_pretty(&doc)?);
    } else {
        println!(
            "DroneCAN encode + decode ({} build; target < 1 us each):\n{codec}",
            build()
        );
        println!("bus load at the default rates:\n{escs}{sensors}");
        println!("{latency}");
    }
    Ok(())
}
