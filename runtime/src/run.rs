//! `valhil run`: brings up a complete HIL run, supervises it and summarises it.
//!
//! The supervisor spawns each node as its own process (`valhil node <name>`), hands the
//! plant's Tic pty to the actuator node, watches the run through the iceoryx2 services (it
//! reads, it never blocks a loop), restarts dead nodes when the config says so, and at the end
//! stops every node with SIGTERM and prints the summary.
//!
//! Unless `[run] logger = false`, it first starts the Rerun logger (`valhil-logger`, found next
//! to the `valhil` executable; a missing one is warned about, not fatal), waits until it has
//! subscribed, and stops it last, so that it records the whole run; the summary names the
//! `.rrd` file (`--rrd`, default `runs/<stamp>-<airframe>.rrd`) and the logger's counts.

use std::collections::HashMap;
use std::io::{BufRead, BufReader, IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use nalgebra::Vector3;
use serde::Serialize;
use valhil_controllers::mission::Phase;
use valhil_drivers::can::{BusOptions, open_bus};
use valhil_plant::params::Airframe;

use crate::canlog::{CanWatcher, candump_iface};
use crate::config::{Config, RestartPolicy};
use crate::nodes::{NodeName, run_mass_kg};
use crate::samples::{
    ActuatorCommand, ActuatorFeedback, Event, LoopHealth, NodeId, OperatorCommand, PlantTruth,
    SetpointSample, operator_code,
};
use crate::services::{ServiceSet, Stream};
use crate::sim::{SaturationFlags, TrackingMetrics, judge};

/// The built-in configuration of `valhil run` without `--config`: `deploy/sim.toml`.
pub const SIM_TOML: &str = include_str!("../../deploy/sim.toml");

/// Command-line overrides of `valhil run`.
#[derive(Debug, Clone, Default)]
pub struct RunOptions {
    /// Config file; `deploy/sim.toml` (built in) when absent.
    pub config: Option<PathBuf>,
    /// Stop after this long (s); default: when the mission is done.
    pub duration_s: Option<f64>,
    /// Airframe override.
    pub airframe: Option<Airframe>,
    /// Payload override (kg).
    pub payload_kg: Option<f64>,
    /// Bus override.
    pub bus: Option<String>,
    /// Print a live status line when stderr is a terminal.
    pub live: bool,
    /// Where the logger writes the run's Rerun recording [default: `runs/<stamp>-<airframe>.rrd`].
    pub rrd: Option<PathBuf>,
    /// Also stream the recording to a Rerun viewer at this URL.
    pub connect: Option<String>,
    /// Where the CAN traffic is logged in candump format [default: `runs/<stamp>-<airframe>.candump`].
    pub candump: Option<PathBuf>,
    /// Do not start the logger, whatever `[run] logger` says.
    pub no_logger: bool,
}

/// Exit status of `valhil run`, so that scripts and CI can tell outcomes apart. When several
/// apply, the highest wins (a crash over a failsafe over a node failure).
pub mod exit_code {
    /// The run ended as asked (mission done, `--duration` reached, or Ctrl-C) and no node
    /// failed, no failsafe tripped, the plant did not crash.
    pub const OK: i32 = 0;
    /// An error after the run had started (the supervisor itself failed).
    pub const ERROR: i32 = 1;
    /// The run was refused before any node started: a bad option or config, a bus that
    /// cannot carry frames between processes, or a bus another run holds. Also what clap
    /// exits with for an unknown or malformed option.
    pub const REFUSED: i32 = 2;
    /// A node died (exited or was killed) during the run, restarted or not.
    pub const NODE_FAILURE: i32 = 3;
    /// The actuator node entered failsafe at least once.
    pub const FAILSAFE: i32 = 4;
    /// The simulated plant crashed.
    pub const CRASH: i32 = 5;
}

/// Marks an error of [`run`] that refused the run before any node started (exit status
/// [`exit_code::REFUSED`]): the outermost context of such an error ([`is_start_refused`]).
#[derive(Debug, thiserror::Error)]
#[error("valhil run refused to start")]
pub struct StartRefused;

/// Whether the error `e` from [`run`] is a refused start.
pub fn is_start_refused(e: &anyhow::Error) -> bool {
    e.downcast_ref::<StartRefused>().is_some() || e.chain().any(|c| c.is::<StartRefused>())
}

/// Loop figures of one node in the summary.
#[derive(Debug, Clone, Serialize, Default)]
pub struct LoopSummary {
    /// Measured rate (Hz).
    pub rate_hz: f64,
    /// Deadline misses.
    pub misses: u64,
    /// Wake jitter p99 (µs).
    pub jitter_p99_us: f64,
    /// Ticks run.
    pub ticks: u64,
}

/// What `valhil run` prints at the end.
#[derive(Debug, Clone, Serialize)]
pub struct RunSummary {
    /// `val` or `standard`.
    pub airframe: Airframe,
    /// Total mass flown (kg).
    pub mass_kg: f64,
    /// Payload (kg).
    pub payload_kg: f64,
    /// The bus used.
    pub bus: String,
    /// Service prefix of the run.
    pub prefix: String,
    /// Wall time (s).
    pub duration_s: f64,
    /// Reached the flight altitude.
    pub reached_altitude: bool,
    /// Highest altitude flown (m).
    pub max_altitude_m: f64,
    /// Altitude at the end (m).
    pub final_altitude_m: f64,
    /// RMS horizontal error over path and hold (m).
    pub rms_xy_m: f64,
    /// Max horizontal error (m).
    pub max_xy_m: f64,
    /// Max altitude deviation (m).
    pub max_alt_dev_m: f64,
    /// All criteria met.
    pub tracks: bool,
    /// The plant crashed.
    pub crashed: bool,
    /// Failsafes the actuator node entered.
    pub failsafes: u32,
    /// Node deaths seen, and restarts made.
    pub node_failures: u32,
    /// Restarts made.
    pub restarts: u32,
    /// Per node loop figures.
    pub loops: HashMap<String, LoopSummary>,
    /// CAN bus load, % of 1 Mbit/s, averaged over the run.
    pub can_bus_load_pct: f64,
    /// Frames seen on the bus.
    pub can_frames: u64,
    /// Frames the supervisor's bus participant lost (receive buffer overruns).
    pub can_overruns: u64,
    /// The run's CAN traffic in candump log format (`[run] candump`), replayable with canplayer.
    pub candump: Option<PathBuf>,
    /// Whole lines written to the candump log (only lines that reached the file).
    pub candump_lines: u64,
    /// Frames seen that the candump log lost: lines that could not be written (a full disk).
    pub candump_lost_lines: u64,
    /// Samples the supervisor's subscriptions lost.
    pub lost_samples: u64,
    /// End-to-end latency from state sample to command (median, µs).
    pub state_to_command_median_us: f64,
    /// The run folder (config, logs).
    pub run_dir: PathBuf,
    /// The Rerun recording, when the logger ran (`valhil-logger`, `[run] logger`), also when
    /// it is only partly written (see [`Self::rrd_status`]).
    pub rrd: Option<PathBuf>,
    /// What the recording holds, when the logger ran: `complete`, `partial` (the logger died
    /// or was killed before its report, or could not write everything: a full disk) or
    /// `missing` (no file at all).
    pub rrd_status: Option<RrdStatus>,
    /// Samples the logger recorded, from its exit report.
    pub logger_samples: Option<u64>,
    /// Samples the logger lost, from its exit report: its subscribers' sequence gaps plus
    /// [`Self::logger_unwritten_samples`].
    pub logger_lost_samples: Option<u64>,
    /// Samples the logger received but could not write to the file (a full disk).
    pub logger_unwritten_samples: Option<u64>,
    /// Samples the logger logged per second of its busy (not sleeping) time: what it could
    /// sustain.
    pub logger_throughput_samples_per_busy_s: Option<f64>,
    /// Share of the run the logger was busy (%).
    pub logger_busy_pct: Option<f64>,
    /// Criteria used.
    pub criteria: crate::config::Criteria,
}

/// What a run's `.rrd` file holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum RrdStatus {
    /// The logger stopped cleanly, reported, and wrote everything it received.
    Complete,
    /// The file holds only part of the run: the logger died or was killed before its report
    /// (the file is readable up to its last flush), or it could not write everything.
    Partial,
    /// The logger ran but left no file.
    Missing,
}

/// Reads the run's configuration and applies the overrides.
pub fn resolve_config(opts: &RunOptions) -> Result<Config> {
    let mut cfg = match &opts.config {
        Some(p) => Config::load(p).with_context(|| format!("reading config {}", p.display()))?,
        None => Config::from_toml_str(SIM_TOML, "deploy/sim.toml (built in)")?,
    };
    if let Some(a) = opts.airframe {
        cfg.run.airframe = a;
    }
    if let Some(p) = opts.payload_kg {
        cfg.run.payload_kg = p;
    }
    if let Some(b) = &opts.bus {
        cfg.run.bus = b.clone();
    }
    if cfg.run.prefix.is_empty() {
        cfg.run.prefix = format!("run{}", std::process::id());
    }
    cfg.validate()
        .map_err(anyhow::Error::msg)
        .context("command-line overrides")?;
    Ok(cfg)
}

/// `YYYYMMDDTHHMMSSZ` for now, UTC.
pub fn utc_stamp() -> String {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs()) as i64;
    let days = secs.div_euclid(86_400);
    let rem = secs.rem_euclid(86_400);
    // Civil from days (H. Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!(
        "{y:04}{m:02}{d:02}T{:02}{:02}{:02}Z",
        rem / 3600,
        rem % 3600 / 60,
        rem % 60
    )
}

struct NodeProc {
    name: NodeName,
    child: Child,
    restarts: u32,
    /// Dead, to be restarted at this instant.
    restart_at: Option<Instant>,
}

fn spawn_node(
    exe: &Path,
    name: NodeName,
    config: &Path,
    prefix: &str,
    tic_port: Option<&str>,
) -> Result<Child> {
    let mut cmd = Command::new(exe);
    cmd.args(["node", name.name(), "--config"])
        .arg(config)
        .args(["--prefix", prefix]);
    if let Some(p) = tic_port {
        cmd.args(["--tic-port", p]);
    }
    if name == NodeName::Plant {
        cmd.stdout(Stdio::piped());
    } else {
        cmd.stdout(Stdio::null());
    }
    cmd.spawn()
        .with_context(|| format!("spawning the {} node", name.name()))
}

/// A child's stdout as lines, read on a thread of their own.
fn stdout_lines(stdout: std::process::ChildStdout) -> std::sync::mpsc::Receiver<String> {
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines().map_while(Result::ok) {
            if tx.send(line).is_err() {
                break;
            }
        }
    });
    rx
}

/// The logger process (`valhil-logger`) and the lines it prints on stdout.
struct LoggerProc {
    child: Child,
    lines: std::sync::mpsc::Receiver<String>,
    rrd: PathBuf,
}

/// Starts `valhil-logger` from next to `exe` and waits until it has subscribed (it prints
/// `ready`). The logger is not needed to fly: when it is missing or fails to start, warns and
/// returns `None`.
fn spawn_logger(
    exe: &Path,
    config: &Path,
    prefix: &str,
    rrd: &Path,
    connect: Option<&str>,
) -> Option<LoggerProc> {
    let bin = exe.with_file_name("valhil-logger");
    if !bin.exists() {
        eprintln!(
            "valhil run: warning: {} not found, the run is not recorded (build it with `cargo build -p valhil-logger`)",
            bin.display()
        );
        return None;
    }
    let mut cmd = Command::new(&bin);
    cmd.args(["--prefix", prefix, "--ready", "--json", "--config"])
        .arg(config)
        .arg("--rrd")
        .arg(rrd)
        .stdout(Stdio::piped());
    if let Some(url) = connect {
        cmd.args(["--connect", url]);
    }
    let mut child = match cmd.spawn() {
        Ok(c) => c,
        Err(e) => {
            eprintln!(
                "valhil run: warning: starting {}: {e}; the run is not recorded",
                bin.display()
            );
            return None;
        }
    };
    let Some(stdout) = child.stdout.take() else {
        let _ = child.kill();
        let _ = child.wait();
        return None;
    };
    let rx = stdout_lines(stdout);
    match rx.recv_timeout(Duration::from_secs(30)) {
        Ok(line) if line == "ready" => Some(LoggerProc {
            child,
            lines: rx,
            rrd: rrd.to_path_buf(),
        }),
        other => {
            eprintln!(
                "valhil run: warning: valhil-logger did not report ready ({other:?}); the run is not recorded"
            );
            let _ = child.kill();
            let _ = child.wait();
            None
        }
    }
}

/// Sends SIGTERM to `child` (a clean stop: the nodes and the logger finish on it).
pub(crate) fn terminate(child: &Child) {
    if let Ok(pid) = i32::try_from(child.id()) {
        // SAFETY: kill(2) with a child's pid and SIGTERM has no memory effects.
        unsafe {
            libc::kill(pid, libc::SIGTERM);
        }
    }
}

fn wait_or_kill(child: &mut Child, within: Duration) {
    let t0 = Instant::now();
    while t0.elapsed() < within {
        if let Ok(Some(_)) = child.try_wait() {
            return;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let _ = child.kill();
    let _ = child.wait();
}

/// Keeps the newest loop health of each node.
fn collect_health(
    subs: &mut [(NodeName, crate::services::SampleSubscriber<LoopHealth>)],
    health: &mut HashMap<String, LoopSummary>,
) {
    for (n, sub) in subs {
        if let Ok(Some(h)) = sub.latest() {
            health.insert(
                n.name().to_string(),
                LoopSummary {
                    rate_hz: h.measured_rate_hz,
                    misses: h.deadline_misses,
                    jitter_p99_us: h.jitter.p99_ns as f64 / 1000.0,
                    ticks: h.ticks,
                },
            );
        }
    }
}

/// Refuses a bus spec that cannot carry frames between the processes of a run
/// (`loopback:<name>` is a hub inside one process).
pub fn check_multiprocess_bus(bus: &str) -> Result<()> {
    use valhil_drivers::can::BusSpec;
    let spec: BusSpec = bus
        .parse()
        .with_context(|| format!("config key run.bus (or --bus) `{bus}`"))?;
    anyhow::ensure!(
        !matches!(spec, BusSpec::Loopback(_)),
        "run.bus (or --bus) `{bus}`: a loopback bus lives inside one process and cannot carry frames between the run's node processes; use shm:<name> (or vcan0, can0)"
    );
    Ok(())
}

/// Runs a whole HIL run and returns its summary. `stop` ends it early (Ctrl-C).
pub fn run(opts: &RunOptions, stop: Arc<AtomicBool>) -> Result<RunSummary> {
    if let Some(d) = opts.duration_s
        && !(d.is_finite() && d > 0.0)
    {
        return Err(
            anyhow::anyhow!("--duration {d}: must be a finite number of seconds > 0")
                .context(StartRefused),
        );
    }
    let cfg = resolve_config(opts).context(StartRefused)?;
    check_multiprocess_bus(&cfg.run.bus).context(StartRefused)?;
    let prefix = cfg.run.prefix.clone();
    // One controller per bus, held until this function returns (or the process dies).
    let _bus_lock = crate::buslock::BusLock::acquire(&cfg.run.bus, &prefix)
        .map_err(anyhow::Error::from)
        .context(StartRefused)?;
    // Absolute, so that the summary's paths name the files wherever it is read.
    let absolute =
        |p: PathBuf| std::path::absolute(&p).with_context(|| format!("resolving {}", p.display()));
    let run_dir = absolute(PathBuf::from("runs").join(format!(
        "{}-{}",
        utc_stamp(),
        cfg.run.airframe.name()
    )))?;
    std::fs::create_dir_all(&run_dir).with_context(|| format!("creating {}", run_dir.display()))?;
    let config_path = run_dir.join("config.toml");
    std::fs::write(&config_path, toml::to_string_pretty(&cfg)?)
        .with_context(|| format!("writing {}", config_path.display()))?;
    let exe = std::env::current_exe().context("finding the valhil executable")?;

    let services = ServiceSet::builder()
        .prefix(&prefix)
        .node_name("valhil-run")
        .subscriber_buffer(512)
        .build()
        .with_context(|| format!("opening the services of run `{prefix}`"))?;
    let mut truth_sub = services.subscriber::<PlantTruth>(Stream::Truth)?;
    let mut sp_sub = services.subscriber::<SetpointSample>(Stream::Setpoint)?;
    let mut cmd_sub = services.subscriber::<ActuatorCommand>(Stream::Command)?;
    let mut fb_sub = services.subscriber::<ActuatorFeedback>(Stream::Feedback)?;
    let mut ev_sub = services.subscriber::<Event>(Stream::Events)?;
    let nodes = [
        NodeName::Plant,
        NodeName::Sensors,
        NodeName::Control,
        NodeName::Actuators,
    ];
    let mut health_subs = Vec::new();
    for n in nodes {
        let id = match n {
            NodeName::Plant => NodeId::Plant,
            NodeName::Sensors => NodeId::Sensors,
            NodeName::Control => NodeId::Control,
            NodeName::Actuators => NodeId::Actuators,
        };
        health_subs.push((n, services.subscriber::<LoopHealth>(Stream::Health(id))?));
    }
    let bus = open_bus(&cfg.run.bus, &BusOptions::default())
        .with_context(|| format!("opening CAN bus `{}` to watch it", cfg.run.bus))?;
    let candump_path = match (cfg.run.candump, &opts.candump) {
        (false, _) => None,
        (true, Some(p)) => Some(absolute(p.clone())?),
        (true, None) => Some(run_dir.with_extension("candump")),
    };
    let watcher = CanWatcher::start(bus, &candump_iface(&cfg.run.bus), candump_path.as_deref())
        .with_context(|| match &candump_path {
            Some(p) => format!("starting the CAN log {}", p.display()),
            None => "starting the CAN watcher".to_string(),
        })?;

    // The logger first, so that it sees the nodes' first samples.
    let rrd_path = match &opts.rrd {
        Some(p) => absolute(p.clone())?,
        None => run_dir.with_extension("rrd"),
    };
    let mut logger = if cfg.run.logger && !opts.no_logger {
        spawn_logger(
            &exe,
            &config_path,
            &prefix,
            &rrd_path,
            opts.connect.as_deref(),
        )
    } else {
        if opts.rrd.is_some() || opts.connect.is_some() {
            eprintln!("valhil run: warning: [run] logger = false, --rrd and --connect are ignored");
        }
        None
    };

    // Two controllers on one bus would drive each other's ESCs. Another valhil run is kept
    // off by the bus lock above; a controller that is not valhil (a flight controller on a
    // real can0) takes no lock, so also listen briefly before this run's nodes send anything
    // (ESCs are commanded at hundreds of Hz), and refuse if someone is commanding.
    let listen_until = Instant::now() + Duration::from_millis(100);
    while watcher.esc_commands() == 0 && Instant::now() < listen_until {
        std::thread::sleep(Duration::from_millis(5));
    }
    if watcher.esc_commands() > 0 {
        if let Some(mut l) = logger.take() {
            terminate(&l.child);
            wait_or_kill(&mut l.child, Duration::from_secs(5));
        }
        return Err(anyhow::anyhow!(
            "another controller is already commanding ESCs on the bus `{}` ({} ESC commands seen before this run started): give this run its own bus (--bus shm:<name>, or [run] bus)",
            cfg.run.bus,
            watcher.esc_commands()
        )
        .context(StartRefused));
    }

    // Start the nodes: the plant first, for its Tic pty.
    let mut procs: Vec<NodeProc> = Vec::new();
    let mut tic_pty: Option<String> = None;
    if cfg.run.simulated_plant {
        let mut child = spawn_node(&exe, NodeName::Plant, &config_path, &prefix, None)?;
        let stdout = child.stdout.take().context("the plant node's stdout")?;
        let rx = stdout_lines(stdout);
        if cfg.run.tic.ports.iter().any(|p| p == "emulated") {
            match rx.recv_timeout(Duration::from_secs(30)) {
                Ok(line) => tic_pty = line.strip_prefix("tic-pty ").map(str::to_string),
                Err(_) => {
                    let _ = child.kill();
                    anyhow::bail!("the plant node did not report its Tic pty within 30 s");
                }
            }
        }
        procs.push(NodeProc {
            name: NodeName::Plant,
            child,
            restarts: 0,
            restart_at: None,
        });
    }
    for n in [NodeName::Sensors, NodeName::Control, NodeName::Actuators] {
        let port = if n == NodeName::Actuators {
            tic_pty.as_deref()
        } else {
            None
        };
        let child = spawn_node(&exe, n, &config_path, &prefix, port)?;
        procs.push(NodeProc {
            name: n,
            child,
            restarts: 0,
            restart_at: None,
        });
    }

    let t0 = Instant::now();
    let limit_s = opts
        .duration_s
        .unwrap_or(cfg.mission.max_duration_s() + 10.0);
    let alt = cfg.mission.altitude_m;
    let mut metrics = TrackingMetrics::default();
    let mut last_sp: Option<SetpointSample> = None;
    let mut last_sat = SaturationFlags::default();
    let mut reached = false;
    let mut crashed = false;
    let mut failsafes = 0u32;
    let mut failures = 0u32;
    let mut restarts = 0u32;
    let mut latencies: Vec<u64> = Vec::new();
    let mut health: HashMap<String, LoopSummary> = HashMap::new();
    let mut last_truth: Option<PlantTruth> = None;
    let mut max_z = 0.0f64;
    let mut fatal: Option<String> = None;
    // The recording of a logger that died during the run: partial, not absent.
    let mut logger_gone: Option<PathBuf> = None;
    let live = opts.live && std::io::stderr().is_terminal();
    let mut last_status = Instant::now();
    loop {
        let _ = cmd_sub.drain(|c| {
            last_sat = SaturationFlags {
                motor: c.motor_saturated.iter().any(|&m| m != 0),
                arm: c.arm_saturated.iter().any(|&a| a != 0),
                torque: c.torque_saturated.iter().any(|&t| t != 0),
            };
            if c.state_timestamp_ns > 0 && latencies.len() < 1_000_000 {
                latencies.push(c.timestamp_ns.saturating_sub(c.state_timestamp_ns));
            }
        });
        let _ = sp_sub.drain(|s| {
            reached |= s.reached_altitude != 0;
            last_sp = Some(*s);
        });
        let _ = truth_sub.drain(|t| {
            crashed |= t.crashed != 0;
            max_z = max_z.max(t.position_m[2]);
            if let Some(sp) = &last_sp
                && matches!(sp.mission_phase(), Some(Phase::Path | Phase::Hold))
            {
                metrics.add(
                    &Vector3::from(t.position_m),
                    &Vector3::from(sp.position_m),
                    alt,
                    last_sat,
                );
            }
            last_truth = Some(*t);
        });
        let _ = fb_sub.drain(|f| failsafes = failsafes.max(f.failsafe_count));
        let _ = ev_sub.drain(|_| {});
        collect_health(&mut health_subs, &mut health);
        // Supervise. A dead logger is reported, not fatal: the run does not need it.
        if let Some(l) = &mut logger
            && let Ok(Some(status)) = l.child.try_wait()
        {
            eprintln!("valhil run: warning: valhil-logger exited ({status}); recording stopped");
            logger_gone = Some(l.rrd.clone());
            logger = None;
        }
        for p in &mut procs {
            if let Some(at) = p.restart_at {
                if Instant::now() >= at && !stop.load(Ordering::SeqCst) {
                    p.restart_at = None;
                    let port = if p.name == NodeName::Actuators {
                        tic_pty.as_deref()
                    } else {
                        None
                    };
                    match spawn_node(&exe, p.name, &config_path, &prefix, port) {
                        Ok(c) => {
                            p.child = c;
                            p.restarts += 1;
                            restarts += 1;
                            eprintln!(
                                "valhil run: restarted the {} node ({} of {})",
                                p.name.name(),
                                p.restarts,
                                cfg.run.max_restarts
                            );
                        }
                        Err(e) => fatal = Some(format!("{e:#}")),
                    }
                }
                continue;
            }
            if let Ok(Some(status)) = p.child.try_wait() {
                failures += 1;
                eprintln!("valhil run: the {} node exited ({status})", p.name.name());
                if cfg.run.restart == RestartPolicy::OnFailure
                    && p.restarts < cfg.run.max_restarts
                    && !stop.load(Ordering::SeqCst)
                {
                    p.restart_at =
                        Some(Instant::now() + Duration::from_secs_f64(cfg.run.restart_delay_s));
                } else {
                    fatal = Some(format!("the {} node exited ({status})", p.name.name()));
                }
            }
        }
        let elapsed = t0.elapsed().as_secs_f64();
        let done = last_sp.as_ref().and_then(SetpointSample::mission_phase) == Some(Phase::Done);
        if live && last_status.elapsed() >= Duration::from_millis(250) {
            last_status = Instant::now();
            let z = last_truth.map_or(0.0, |t| t.position_m[2]);
            let ctl = health.get("control").map_or(0.0, |h| h.rate_hz);
            let misses: u64 = health.values().map(|h| h.misses).sum();
            eprint!(
                "\r{:6.1} s  z {:5.2} m  rms xy {:5.2} m  control {:6.1} Hz  misses {:4}  failsafes {}   ",
                elapsed,
                z,
                if metrics.samples() > 0 {
                    metrics.rms_xy_m()
                } else {
                    0.0
                },
                ctl,
                misses,
                failsafes
            );
            let _ = std::io::stderr().flush();
        }
        if stop.load(Ordering::SeqCst)
            || done
            || fatal.is_some()
            || elapsed >= limit_s
            || (crashed && elapsed > 1.0)
        {
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    if live {
        eprintln!();
    }
    let duration_s = t0.elapsed().as_secs_f64();
    // Stop every node and collect their last health.
    for p in &mut procs {
        terminate(&p.child);
    }
    for p in &mut procs {
        wait_or_kill(&mut p.child, Duration::from_secs(5));
    }
    // The logger last: it drains what the nodes sent last, finishes the file and reports.
    let mut rrd = None;
    let mut logger_samples = None;
    let mut logger_lost_samples = None;
    let mut logger_throughput = None;
    let mut logger_busy_pct = None;
    let mut logger_unwritten = None;
    let mut rrd_status = None;
    if let Some(mut l) = logger.take() {
        terminate(&l.child);
        wait_or_kill(&mut l.child, Duration::from_secs(20));
        while let Ok(line) = l.lines.try_recv() {
            if let Ok(doc) = serde_json::from_str::<serde_json::Value>(&line) {
                logger_samples = doc["samples"].as_u64();
                logger_lost_samples = doc["lost"].as_u64();
                logger_unwritten = doc["unwritten"].as_u64();
                logger_throughput = doc["throughput_samples_per_busy_s"].as_f64();
                logger_busy_pct = match (doc["busy_s"].as_f64(), doc["elapsed_s"].as_f64()) {
                    (Some(b), Some(e)) if e > 0.0 => Some(100.0 * b / e),
                    _ => None,
                };
            }
        }
        rrd_status = Some(if logger_samples.is_some() && logger_unwritten == Some(0) {
            RrdStatus::Complete
        } else {
            RrdStatus::Partial
        });
        rrd = Some(l.rrd);
    } else if let Some(p) = logger_gone {
        rrd_status = Some(RrdStatus::Partial);
        rrd = Some(p);
    }
    if let Some(p) = &rrd
        && !p.exists()
    {
        rrd_status = Some(RrdStatus::Missing);
    }
    collect_health(&mut health_subs, &mut health);
    let _ = fb_sub.drain(|f| failsafes = failsafes.max(f.failsafe_count));
    let can = watcher.stop();
    if let Some(e) = &can.first_error {
        eprintln!(
            "valhil run: warning: CAN watcher: {e} ({} lines not written)",
            can.log_errors
        );
    }
    let lost =
        truth_sub.stats().lost + sp_sub.stats().lost + cmd_sub.stats().lost + fb_sub.stats().lost;
    latencies.sort_unstable();
    let median_us = latencies
        .get(latencies.len() / 2)
        .map_or(0.0, |&l| l as f64 / 1000.0);
    if let Some(f) = fatal {
        eprintln!("valhil run: {f}");
    }
    let tracks = judge(
        &cfg.criteria,
        reached,
        crashed,
        metrics.rms_xy_m(),
        metrics.max_xy_m(),
        metrics.max_alt_dev_m(),
    );
    Ok(RunSummary {
        airframe: cfg.run.airframe,
        mass_kg: run_mass_kg(&cfg),
        payload_kg: cfg.run.payload_kg,
        bus: cfg.run.bus.clone(),
        prefix,
        duration_s,
        reached_altitude: reached,
        max_altitude_m: max_z,
        final_altitude_m: last_truth.map_or(0.0, |t| t.position_m[2]),
        rms_xy_m: metrics.rms_xy_m(),
        max_xy_m: metrics.max_xy_m(),
        max_alt_dev_m: metrics.max_alt_dev_m(),
        tracks,
        crashed,
        failsafes,
        node_failures: failures,
        restarts,
        loops: health,
        can_bus_load_pct: if duration_s > 0.0 {
            100.0 * can.bits as f64 / duration_s / 1e6
        } else {
            0.0
        },
        can_frames: can.frames,
        can_overruns: can.overruns,
        candump: can.log.clone(),
        candump_lines: can.logged,
        candump_lost_lines: can.log_errors,
        lost_samples: lost,
        state_to_command_median_us: median_us,
        run_dir,
        rrd,
        rrd_status,
        logger_samples,
        logger_lost_samples,
        logger_unwritten_samples: logger_unwritten,
        logger_throughput_samples_per_busy_s: logger_throughput,
        logger_busy_pct,
        criteria: cfg.criteria,
    })
}

impl RunSummary {
    /// The exit status `valhil run` ends with for this summary (see [`exit_code`]).
    pub fn exit_code(&self) -> i32 {
        if self.crashed {
            exit_code::CRASH
        } else if self.failsafes > 0 {
            exit_code::FAILSAFE
        } else if self.node_failures > 0 {
            exit_code::NODE_FAILURE
        } else {
            exit_code::OK
        }
    }

    /// A readable summary.
    pub fn render(&self) -> String {
        let mut s = format!(
            "valhil run: {} at {:.2} kg ({:.2} kg payload) on {} for {:.1} s\n  reached altitude: {}, tracks: {} (rms xy {:.3} m, max xy {:.3} m, max altitude deviation {:.3} m), crashed: {}\n  failsafes: {}, node failures: {}, restarts: {}\n  CAN bus load: {:.1} % of 1 Mbit/s ({} frames), state-to-command latency median {:.0} us, lost samples {}\n",
            self.airframe,
            self.mass_kg,
            self.payload_kg,
            self.bus,
            self.duration_s,
            self.reached_altitude,
            self.tracks,
            self.rms_xy_m,
            self.max_xy_m,
            self.max_alt_dev_m,
            self.crashed,
            self.failsafes,
            self.node_failures,
            self.restarts,
            self.can_bus_load_pct,
            self.can_frames,
            self.state_to_command_median_us,
            self.lost_samples
        );
        let mut names: Vec<&String> = self.loops.keys().collect();
        names.sort();
        for n in names {
            let l = &self.loops[n];
            s += &format!(
                "  {:<10} {:8.1} Hz  misses {:6}  jitter p99 {:8.1} us  ticks {}\n",
                n, l.rate_hz, l.misses, l.jitter_p99_us, l.ticks
            );
        }
        s += &format!("  run folder: {}\n", self.run_dir.display());
        if let Some(c) = &self.candump {
            s += &format!(
                "  CAN log: {} ({} frames{}; replay with `canplayer -I {} vcan0={}`)\n",
                c.display(),
                self.candump_lines,
                if self.candump_lost_lines > 0 {
                    format!(", {} lost: not written", self.candump_lost_lines)
                } else {
                    String::new()
                },
                c.display(),
                crate::canlog::candump_iface(&self.bus)
            );
        }
        if let Some(rrd) = &self.rrd {
            s += &format!(
                "  recording{}: {} ({} samples, {} lost; view it with `rerun {}`)\n",
                match self.rrd_status {
                    Some(RrdStatus::Partial) => " (partial)",
                    Some(RrdStatus::Missing) => " (missing: no file)",
                    _ => "",
                },
                rrd.display(),
                self.logger_samples
                    .map_or_else(|| "?".to_string(), |n| n.to_string()),
                self.logger_lost_samples
                    .map_or_else(|| "?".to_string(), |n| n.to_string()),
                rrd.display()
            );
        }
        s
    }
}

/// `valhil arm` / `valhil disarm`: publishes the request and waits until the actuator node's
/// feedback shows it took effect.
pub fn operator(prefix: &str, arm: bool, timeout: Duration) -> Result<()> {
    let services = ServiceSet::builder()
        .prefix(prefix)
        .node_name("valhil-operator")
        .build()?;
    let mut publisher = services.publisher::<OperatorCommand>(Stream::Operator)?;
    let mut fb = services.subscriber::<ActuatorFeedback>(Stream::Feedback)?;
    let t0 = Instant::now();
    let mut last_sent: Option<Instant> = None;
    while t0.elapsed() < timeout {
        if last_sent.is_none_or(|t| t.elapsed() >= Duration::from_millis(200)) {
            publisher.publish_stamped(OperatorCommand {
                command: if arm {
                    operator_code::ARM
                } else {
                    operator_code::DISARM
                },
                ..OperatorCommand::default()
            })?;
            last_sent = Some(Instant::now());
        }
        if let Ok(Some(f)) = fb.latest()
            && (f.armed != 0) == arm
        {
            return Ok(());
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    anyhow::bail!(
        "run `{prefix}`: the actuator node did not confirm {} within {:?} (is the run up? see `valhil run`)",
        if arm { "arming" } else { "disarming" },
        timeout
    )
}
