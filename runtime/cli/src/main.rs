//! `valhil`: the command line of the valhil HIL runtime.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand, ValueEnum};
use valhil_lab::command::{Common, ExperimentArgs, f64_in, load_config, threads, u64_in, usize_in};
use valhil_lab::flight_record::NoRecorder;

#[derive(Parser)]
#[command(
    name = "valhil",
    version,
    about = "Hardware-in-the-loop runtime for the VAL quadrotor"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Reproduce the paper's experiments in-process, faster than real time.
    Experiment(ExperimentArgs),
    /// Benchmarks (figures only).
    Bench {
        #[command(subcommand)]
        what: BenchWhat,
    },
    /// Tune the gains of both airframes by the same procedure and print them.
    Tune {
        #[command(flatten)]
        common: Common,
        /// Mass at which to tune (kg, 0.01..=100).
        #[arg(long, default_value_t = 2.0, value_parser = f64_in(0.01, 100.0, "kg"))]
        mass_kg: f64,
    },
    /// Run an emulated device standalone, for other tools.
    Emulate {
        #[command(subcommand)]
        what: EmulateWhat,
    },
    /// Bring up a complete HIL run against the simulated plant (or the hardware), supervise
    /// it, and print a summary.
    ///
    /// Exit status: 0 the run ended as asked (mission done, --duration, Ctrl-C) with no node
    /// failure, failsafe or crash; 1 the supervisor failed after the start; 2 the run was
    /// refused before any node started (bad option or config, a bus that cannot carry frames
    /// between processes, a bus another run holds); 3 a node died, stalled or failed at
    /// start; 4 the actuators entered failsafe; 5 the plant crashed. When several apply, the
    /// highest wins.
    Run {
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
    },
    /// Run one node of a HIL run (`valhil run` starts them; systemd units too).
    Node {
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
    },
    /// Arm the actuators of a run (waits for the actuator node to confirm).
    Arm {
        /// Service prefix of the run.
        #[arg(long)]
        prefix: String,
    },
    /// Disarm the actuators of a run.
    Disarm {
        /// Service prefix of the run.
        #[arg(long)]
        prefix: String,
    },
    /// Remove the shared-memory resources of dead valhil nodes.
    Clean {
        /// Only this run prefix [default: every valhil run].
        #[arg(long)]
        prefix: Option<String>,
        /// Print the report as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Print the default configuration as TOML.
    Config,
}

#[derive(Subcommand)]
enum EmulateWhat {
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

#[derive(Clone, Copy, ValueEnum)]
enum EscLayoutArg {
    PerEsc,
    FourInOne,
}

#[derive(Subcommand)]
enum BenchWhat {
    /// CAN figures: the shm bus's one-way latency to another process next to a raw iceoryx2
    /// sample's, measured in the same run.
    Can {
        #[command(flatten)]
        common: Common,
        /// Round trips per series (1..=10^7).
        #[arg(long, default_value_t = 2000, value_parser = usize_in(1, 10_000_000))]
        rounds: usize,
    },
    /// One-way sample latency between two processes: raw iceoryx2, valhil's sample path,
    /// UDP over loopback, and a crossbeam channel between threads, in the same run.
    Ipc {
        #[command(flatten)]
        common: Common,
        /// Round trips per transport (1..=10^7).
        #[arg(long, default_value_t = 20_000, value_parser = usize_in(1, 10_000_000))]
        rounds: usize,
    },
    /// 1 kHz wake jitter of valhil's loop against a bare clock_nanosleep loop, in one run.
    Loop {
        #[command(flatten)]
        common: Common,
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
        common: Common,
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
    /// A long `valhil run` (the mission, then a hold): per node and the logger, RSS at the
    /// start and the end (growth target < 1 MB/h), deadline misses, lost samples, and the
    /// recording's size once a minute.
    Soak {
        #[command(flatten)]
        common: Common,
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

/// `valhil experiment`: in this process, or, to record it (`--rrd`, `--connect`), in
/// `valhil-logger experiment`, which links Rerun and runs the very same code; `valhil` itself
/// never links Rerun, since it is also the real-time nodes' binary.
fn experiment_command(a: &ExperimentArgs) -> Result<()> {
    if a.rrd.is_none() && a.connect.is_none() {
        valhil_lab::command::run_experiment(a, &NoRecorder)?;
        return Ok(());
    }
    let exe = std::env::current_exe().context("finding this program's path")?;
    let logger = exe.with_file_name("valhil-logger");
    anyhow::ensure!(
        logger.exists(),
        "--rrd/--connect need {} (build it with `cargo build --release -p valhil-logger`)",
        logger.display()
    );
    // Everything after `valhil`, starting with `experiment`, goes to the logger unchanged.
    let status = std::process::Command::new(&logger)
        .args(std::env::args_os().skip(1))
        .status()
        .with_context(|| format!("running {}", logger.display()))?;
    anyhow::ensure!(status.success(), "{} failed ({status})", logger.display());
    Ok(())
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
    valhil_drivers::tic::bus::run_tic_emulator(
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

fn bench_can(common: &Common, rounds: usize) -> Result<()> {
    use valhil_drivers::can::bench::{BenchConfig, shm_one_way_latency};
    let exe = std::env::current_exe().context("finding this program's path")?;
    let cfg = BenchConfig {
        rounds,
        ..BenchConfig::default()
    };
    let codec = valhil_drivers::can::bench_codec::bench_codec(
        valhil_drivers::can::bench_codec::DEFAULT_ITERATIONS,
    );
    let sensors = valhil_drivers::emulated::sensors::bus_load(&Default::default());
    let escs = valhil_drivers::bus_load::esc_bus_load(&Default::default(), &Default::default());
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
        let build = if cfg!(debug_assertions) {
            "debug"
        } else {
            "release"
        };
        println!("DroneCAN encode + decode ({build} build; target < 1 us each):\n{codec}");
        println!("bus load at the default rates:\n{escs}{sensors}");
        println!("{latency}");
    }
    Ok(())
}

fn stop_flag() -> Result<std::sync::Arc<std::sync::atomic::AtomicBool>> {
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let flag = stop.clone();
    ctrlc::set_handler(move || flag.store(true, std::sync::atomic::Ordering::SeqCst))
        .context("installing the SIGINT/SIGTERM handler")?;
    Ok(stop)
}

/// Prints a bench's or a tool's result: as pretty JSON with `--json`, else as `render` writes it.
fn print_report<T: serde::Serialize>(
    json: bool,
    r: &T,
    render: impl FnOnce(&T) -> String,
) -> Result<()> {
    if json {
        println!("{}", serde_json::to_string_pretty(r)?);
    } else {
        print!("{}", render(r));
    }
    Ok(())
}

fn main() -> Result<()> {
    // iceoryx2 warns on every start that it found no config file; only errors matter here
    // (IOX2_LOG_LEVEL still overrides).
    valhil_core::ipc::services::quiet_iceoryx2();
    // `valhil bench can` re-runs this binary as its peer process.
    if let Some(r) = valhil_drivers::can::bench::serve_peer_if_requested() {
        return r.context("bench peer");
    }
    // `valhil bench ipc` too.
    if let Some(r) = valhil_bench::ipc::serve_bench_peer_if_requested() {
        return r.context("ipc bench peer");
    }
    let cli = Cli::parse();
    match cli.command {
        Command::Experiment(a) => experiment_command(&a),
        Command::Emulate { what } => match what {
            EmulateWhat::Tic { devices } => emulate_tic(devices),
            EmulateWhat::Esc { bus, layout } => emulate_esc(&bus, layout),
        },
        Command::Bench { what } => match what {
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
                let dir = std::env::temp_dir()
                    .join(format!("valhil-bench-logger-{}", std::process::id()));
                let fifo = (fifo > 0).then_some(fifo);
                if same_run {
                    let r = valhil_bench::logger::bench_logger_same_run(
                        &exe, &dir, phases, phase_s, fifo,
                    );
                    let _ = std::fs::remove_dir_all(&dir);
                    let r = r?;
                    return print_report(common.json, &r, |r| r.render());
                }
                let r = valhil_bench::logger::bench_logger(&exe, &dir, pairs, duration_s, fifo);
                let _ = std::fs::remove_dir_all(&dir);
                let r = r?;
                print_report(common.json, &r, |r| r.render())
            }
            BenchWhat::Soak { common, duration_s } => {
                let exe = std::env::current_exe().context("finding this program's path")?;
                let dir =
                    std::env::temp_dir().join(format!("valhil-bench-soak-{}", std::process::id()));
                let r = valhil_bench::soak::bench_soak(&exe, &dir, duration_s);
                let _ = std::fs::remove_dir_all(&dir);
                let r = r?;
                print_report(common.json, &r, |r| r.render())
            }
            BenchWhat::Sim { common, steps } => {
                let cfg = load_config(&common.config)?;
                let n = threads(None);
                let r = valhil_bench::sim::bench_sim(&cfg, steps, n)?;
                if common.json {
                    println!("{}", serde_json::to_string_pretty(&r)?);
                } else {
                    println!(
                        "valhil bench sim ({} build)",
                        if cfg!(debug_assertions) {
                            "debug"
                        } else {
                            "release"
                        }
                    );
                    for (a, s) in &r.steps_per_s {
                        println!(
                            "  closed-loop steps/s, one thread, {a:<8}: {s:>12.0}  (target >= 1,000,000)"
                        );
                    }
                    println!(
                        "  default payload sweep: {} flights on {} threads in {:.2} s wall (target < 10 s)",
                        r.sweep_flights, r.sweep_threads, r.sweep_wall_s
                    );
                }
                Ok(())
            }
        },
        Command::Tune { common, mass_kg } => {
            let cfg = load_config(&common.config)?;
            let settings = valhil_lab::tune::TuneSettings {
                mass_kg,
                ..Default::default()
            };
            let r = valhil_lab::tune::tune(&cfg, &settings, threads(None))?;
            print_report(common.json, &r, |r| r.render())
        }
        Command::Run {
            config,
            duration,
            airframe,
            payload_kg,
            bus,
            json,
            rrd,
            connect,
            candump,
            no_logger,
        } => {
            let opts = valhil_core::supervisor::RunOptions {
                config,
                duration_s: duration,
                airframe,
                payload_kg,
                bus,
                live: !json,
                rrd,
                connect,
                candump,
                no_logger,
            };
            let summary = match valhil_core::supervisor::run(&opts, stop_flag()?) {
                Ok(s) => s,
                Err(e) => {
                    eprintln!("Error: {e:?}");
                    std::process::exit(valhil_core::supervisor::error_exit_code(&e));
                }
            };
            if json {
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
        Command::Node {
            name,
            config,
            prefix,
            tic_port,
            check,
        } => {
            let mut cfg = load_config(&config)?;
            let prefix =
                valhil_core::supervisor::check::standalone_prefix(prefix.as_deref(), &cfg)?;
            cfg.run.prefix = prefix.clone();
            if check {
                let line = valhil_core::supervisor::check::check_node(
                    &cfg,
                    &prefix,
                    name,
                    tic_port.as_deref(),
                )?;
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
        Command::Arm { prefix } => valhil_core::supervisor::operator(
            &prefix,
            true,
            valhil_core::supervisor::OPERATOR_CONFIRM_TIMEOUT,
        ),
        Command::Disarm { prefix } => valhil_core::supervisor::operator(
            &prefix,
            false,
            valhil_core::supervisor::OPERATOR_CONFIRM_TIMEOUT,
        ),
        Command::Clean { prefix, json } => {
            let r = valhil_core::ipc::services::clean(prefix.as_deref());
            if json {
                println!("{}", serde_json::to_string_pretty(&r)?);
            } else {
                print!("{}", r.render());
            }
            anyhow::ensure!(r.is_ok(), "some resources could not be removed");
            Ok(())
        }
        Command::Config => {
            print!("{}", valhil_core::config::Config::default_toml());
            Ok(())
        }
    }
}
