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

pub mod buslock;
pub mod canlog;
pub mod check;
pub mod summary;

pub use summary::{
    ContractError, LoggerReport, LoopSummary, RealtimeSummary, RrdStatus, RunSummary, StreamCount,
};

use std::collections::BTreeMap;
use std::io::{BufRead, BufReader, IsTerminal, Write};
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use nalgebra::Vector3;
use valhil_controllers::mission::Phase;
use valhil_drivers::can::{BusOptions, open_bus};
use valhil_plant::params::Airframe;

use crate::config::{Config, RestartPolicy};
use crate::ipc::samples::{
    ActuatorCommand, ActuatorFeedback, Event, EventLevel, LoopHealth, NodeId, OperatorCommand,
    PlantTruth, SetpointSample, event_code, operator_code,
};
use crate::ipc::services::{ServiceSet, Stream};
use crate::metrics::{SaturationFlags, TrackingMetrics, judge};
use crate::nodes::{NodeName, run_mass_kg};
use crate::supervisor::canlog::{CanWatcher, candump_iface};

/// The built-in configuration of `valhil run` without `--config`: `deploy/sim.toml`.
pub const SIM_TOML: &str = include_str!("../../../../deploy/sim.toml");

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
    /// A node died (exited or was killed) or stalled (stopped ticking) during the run,
    /// restarted or not, or failed at start.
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

/// Marks an error of [`run`] in which a node could not be spawned or failed before its loop
/// first reported (exit status [`exit_code::NODE_FAILURE`]); every process already started
/// was stopped and reaped.
#[derive(Debug, thiserror::Error)]
#[error("a node of the run failed at start")]
pub struct NodeFailedAtStart;

/// Whether the error `e` from [`run`] is a node that failed at start.
pub fn is_node_failed_at_start(e: &anyhow::Error) -> bool {
    // anyhow's downcast looks through every layer of context, which `chain()` with `is`
    // does not (each layer is a private wrapper type there).
    e.downcast_ref::<NodeFailedAtStart>().is_some()
}

/// The exit status for an error returned by [`run`].
pub fn error_exit_code(e: &anyhow::Error) -> i32 {
    if is_start_refused(e) {
        exit_code::REFUSED
    } else if is_node_failed_at_start(e) {
        exit_code::NODE_FAILURE
    } else {
        exit_code::ERROR
    }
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

/// A node whose loop made no progress for this long (the tick count of its health samples,
/// published every 0.5 s, did not grow) while its process is there counts as stalled: hung, or
/// stopped (SIGSTOP). It is reported; with `run.restart = "on_failure"` it is killed and
/// restarted like a node that exited.
pub const NODE_LIVENESS_TIMEOUT: Duration = Duration::from_secs(2);

/// A node's first loop health must arrive within this long of its start; a first start that
/// takes longer fails the run's start.
pub const NODE_START_TIMEOUT: Duration = Duration::from_secs(30);

struct NodeProc {
    name: NodeName,
    child: Child,
    restarts: u32,
    /// Dead, to be restarted at this instant.
    restart_at: Option<Instant>,
    /// When this incarnation was started.
    started_at: Instant,
    /// The newest tick count this incarnation reported, and when it last grew.
    ticks: Option<u64>,
    progress_at: Instant,
    /// Reported stalled and not ticking again since.
    stalled: bool,
    /// The run's first start of this node (not a restart).
    first_start: bool,
}

impl NodeProc {
    fn new(name: NodeName, child: Child) -> Self {
        let now = Instant::now();
        Self {
            name,
            child,
            restarts: 0,
            restart_at: None,
            started_at: now,
            ticks: None,
            progress_at: now,
            stalled: false,
            first_start: true,
        }
    }

    /// A new incarnation runs.
    fn replace(&mut self, child: Child) {
        let restarts = self.restarts;
        *self = Self::new(self.name, child);
        self.restarts = restarts;
        self.first_start = false;
    }
}

/// Makes the child get SIGTERM when the supervisor (this thread) dies, and refuse to start if
/// it already has (see [`crate::supervision`]).
fn die_with_supervisor(cmd: &mut Command) {
    // SAFETY: getpid(2) has no memory effects.
    let supervisor = unsafe { libc::getpid() };
    // SAFETY: between fork and exec only async-signal-safe calls, no allocation: prctl(2) and
    // getppid(2); errors are built from raw OS codes.
    unsafe {
        cmd.pre_exec(move || {
            if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM as libc::c_ulong) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            if libc::getppid() != supervisor {
                return Err(std::io::Error::from_raw_os_error(libc::ESRCH));
            }
            Ok(())
        });
    }
}

/// Starts the nodes of one run, with what ties them to this supervisor.
struct Spawner {
    exe: PathBuf,
    config: PathBuf,
    prefix: String,
    /// The run's command secret (given to the actuators only).
    secret: u64,
    /// Incarnations of the control node started so far.
    control_incarnations: u64,
}

impl Spawner {
    fn spawn(&mut self, name: NodeName, tic_port: Option<&str>) -> Result<Child> {
        use crate::supervision as sv;
        let mut cmd = Command::new(&self.exe);
        cmd.args(["node", name.name(), "--config"])
            .arg(&self.config)
            .args(["--prefix", &self.prefix]);
        if let Some(p) = tic_port {
            cmd.args(["--tic-port", p]);
        }
        if name == NodeName::Plant {
            cmd.stdout(Stdio::piped());
        } else {
            cmd.stdout(Stdio::null());
        }
        cmd.env(sv::SUPERVISOR_PID_ENV, std::process::id().to_string())
            .env_remove(sv::COMMAND_SECRET_ENV)
            .env_remove(sv::CONTROL_INCARNATION_ENV)
            .env_remove(sv::CONTROL_TOKEN_ENV);
        match name {
            NodeName::Actuators => {
                cmd.env(sv::COMMAND_SECRET_ENV, self.secret.to_string());
            }
            NodeName::Control => {
                let n = self.control_incarnations + 1;
                cmd.env(sv::CONTROL_INCARNATION_ENV, n.to_string()).env(
                    sv::CONTROL_TOKEN_ENV,
                    sv::incarnation_token(self.secret, n).to_string(),
                );
            }
            _ => {}
        }
        die_with_supervisor(&mut cmd);
        let child = cmd
            .spawn()
            .with_context(|| format!("spawning the {} node", name.name()))?;
        if name == NodeName::Control {
            self.control_incarnations += 1;
        }
        Ok(child)
    }

    /// Starts the plant; with `want_pty`, waits for the path of its Tic pty (killing it when
    /// none comes).
    fn spawn_plant(&mut self, want_pty: bool) -> Result<(Child, Option<String>)> {
        let mut child = self.spawn(NodeName::Plant, None)?;
        let Some(stdout) = child.stdout.take() else {
            let _ = child.kill();
            let _ = child.wait();
            anyhow::bail!("the plant node's stdout");
        };
        let rx = stdout_lines(stdout);
        if !want_pty {
            return Ok((child, None));
        }
        match rx.recv_timeout(Duration::from_secs(30)) {
            Ok(line) => Ok((child, line.strip_prefix("tic-pty ").map(str::to_string))),
            Err(_) => {
                let _ = child.kill();
                let status = child.wait().ok();
                anyhow::bail!(
                    "the plant node did not report its Tic pty within 30 s ({})",
                    status.map_or_else(|| "killed".to_string(), |s| s.to_string())
                );
            }
        }
    }
}

/// Starts `names` in order with `spawn`, adding each to `procs`. When one fails to start,
/// stops and reaps every process already started (SIGTERM, SIGKILL after 5 s) before
/// returning the error, so that no node of a run that failed to start is left behind.
fn launch(
    procs: &mut Vec<NodeProc>,
    names: &[NodeName],
    mut spawn: impl FnMut(NodeName) -> Result<Child>,
) -> Result<()> {
    for &n in names {
        match spawn(n) {
            Ok(child) => procs.push(NodeProc::new(n, child)),
            Err(e) => {
                stop_all(procs);
                return Err(e);
            }
        }
    }
    Ok(())
}

/// Starts a new incarnation of `procs[i]` (its old process is dead). A new plant makes a new
/// Tic pty: an actuators node still on the old one would see every board faulted for good, so
/// the actuators are stopped first (rotors to zero) and started again on the new pty: a fresh
/// actuators node starts disarmed and checks its boards afresh, which is safer than repointing
/// a live one at new boards. Returns how many other nodes were restarted with it.
fn restart_node(
    spawner: &mut Spawner,
    procs: &mut [NodeProc],
    i: usize,
    want_pty: bool,
    tic_pty: &mut Option<String>,
) -> Result<u32> {
    let name = procs[i].name;
    if name != NodeName::Plant {
        let port = if name == NodeName::Actuators {
            tic_pty.clone()
        } else {
            None
        };
        let child = spawner.spawn(name, port.as_deref())?;
        procs[i].replace(child);
        procs[i].restarts += 1;
        return Ok(0);
    }
    let actuators = procs
        .iter()
        .position(|p| p.name == NodeName::Actuators && p.restart_at.is_none());
    if want_pty && let Some(a) = actuators {
        terminate(&procs[a].child);
        wait_or_kill(&mut procs[a].child, Duration::from_secs(5));
    }
    let (child, pty) = spawner.spawn_plant(want_pty)?;
    procs[i].replace(child);
    procs[i].restarts += 1;
    *tic_pty = pty;
    if want_pty && let Some(a) = actuators {
        let child = spawner.spawn(NodeName::Actuators, tic_pty.as_deref())?;
        procs[a].replace(child);
        return Ok(1);
    }
    Ok(0)
}

/// SIGTERM to every node, then waits for each (SIGKILL after 5 s).
fn stop_all(procs: &mut [NodeProc]) {
    for p in procs.iter() {
        terminate(&p.child);
    }
    for p in procs.iter_mut() {
        wait_or_kill(&mut p.child, Duration::from_secs(5));
    }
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
    die_with_supervisor(&mut cmd);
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
pub fn terminate(child: &Child) {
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

/// Keeps the newest loop health of each node, and hands `fresh` each node that sent one with
/// its tick count.
fn collect_health(
    subs: &mut [(NodeName, crate::ipc::services::SampleSubscriber<LoopHealth>)],
    health: &mut BTreeMap<String, LoopSummary>,
    mut fresh: impl FnMut(NodeName, u64),
) {
    for (n, sub) in subs {
        if let Ok(Some(h)) = sub.latest() {
            fresh(*n, h.ticks);
            health.insert(
                n.name().to_string(),
                LoopSummary {
                    rate_hz: h.measured_rate_hz,
                    misses: h.deadline_misses,
                    jitter_p99_us: h.jitter.p99_ns as f64 / 1000.0,
                    ticks: h.ticks,
                    realtime: (h.rt_policy >= 0).then(|| RealtimeSummary {
                        policy: crate::rtloop::sched_policy_name(h.rt_policy).to_string(),
                        priority: h.rt_priority,
                        affinity: crate::rtloop::cpus_of_mask(h.rt_affinity_mask),
                        mlockall: h.rt_mlocked != 0,
                    }),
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
    if let Some(why) = crate::nodes::cannot_take_off(&cfg) {
        eprintln!("valhil run: warning: {why}");
    }
    // One controller per bus, held until this function returns (or the process dies).
    let _bus_lock = crate::supervisor::buslock::BusLock::acquire(&cfg.run.bus, &prefix)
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
    let mut ev_pub = services.publisher::<Event>(Stream::Events)?;
    let mut report = |level: EventLevel, code: u32, text: &str| {
        eprintln!("valhil run: {text}");
        let _ = ev_pub.publish_stamped(Event::new(level, code, NodeId::Supervisor, text));
    };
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

    // Start the nodes: the plant first, for its Tic pty. A node that cannot be started stops
    // and reaps the ones already started (and the logger) before the error is reported.
    let mut spawner = Spawner {
        exe: exe.clone(),
        config: config_path.clone(),
        prefix: prefix.clone(),
        secret: crate::supervision::new_secret(),
        control_incarnations: 0,
    };
    let want_pty = cfg.run.tic.ports.iter().any(|p| p == "emulated");
    let mut procs: Vec<NodeProc> = Vec::new();
    let mut tic_pty: Option<String> = None;
    let mut names = vec![NodeName::Sensors, NodeName::Control, NodeName::Actuators];
    if cfg.run.simulated_plant {
        names.insert(0, NodeName::Plant);
    }
    let launched = launch(&mut procs, &names, |n| match n {
        NodeName::Plant => {
            let (child, pty) = spawner.spawn_plant(want_pty)?;
            tic_pty = pty;
            Ok(child)
        }
        NodeName::Actuators => spawner.spawn(n, tic_pty.as_deref()),
        _ => spawner.spawn(n, None),
    });
    if let Err(e) = launched {
        if let Some(mut l) = logger.take() {
            terminate(&l.child);
            wait_or_kill(&mut l.child, Duration::from_secs(20));
        }
        return Err(e
            .context(NodeFailedAtStart)
            .context(format!("starting run `{prefix}`")));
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
    let mut health: BTreeMap<String, LoopSummary> = BTreeMap::new();
    let mut last_truth: Option<PlantTruth> = None;
    let mut max_z = 0.0f64;
    let mut fatal: Option<String> = None;
    let mut start_failure: Option<String> = None;
    let mut stalls = 0u32;
    let mut foreign = 0u64;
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
        let _ = fb_sub.drain(|f| {
            failsafes = failsafes.max(f.failsafe_count);
            foreign = foreign.max(f.foreign_commands);
        });
        let _ = ev_sub.drain(|_| {});
        let now = Instant::now();
        collect_health(&mut health_subs, &mut health, |n, ticks| {
            for p in procs
                .iter_mut()
                .filter(|p| p.name == n && p.restart_at.is_none())
            {
                // Ticks from the previous incarnation (a sample still queued) do not count:
                // a new incarnation restarts its count, so any change is progress.
                if p.ticks != Some(ticks) {
                    p.ticks = Some(ticks);
                    p.progress_at = now;
                }
            }
        });
        // Supervise. A dead logger is reported, not fatal: the run does not need it.
        if let Some(l) = &mut logger
            && let Ok(Some(status)) = l.child.try_wait()
        {
            eprintln!("valhil run: warning: valhil-logger exited ({status}); recording stopped");
            logger_gone = Some(l.rrd.clone());
            logger = None;
        }
        for i in 0..procs.len() {
            let p = &mut procs[i];
            if let Some(at) = p.restart_at {
                if Instant::now() >= at && !stop.load(Ordering::SeqCst) {
                    p.restart_at = None;
                    let name = p.name;
                    match restart_node(&mut spawner, &mut procs, i, want_pty, &mut tic_pty) {
                        Ok(companion) => {
                            restarts += 1 + companion;
                            let p = &procs[i];
                            eprintln!(
                                "valhil run: restarted the {} node ({} of {}){}",
                                name.name(),
                                p.restarts,
                                cfg.run.max_restarts,
                                if companion > 0 {
                                    ", and the actuators node with its new Tic pty"
                                } else {
                                    ""
                                }
                            );
                        }
                        Err(e) => fatal = Some(format!("{e:#}")),
                    }
                }
                continue;
            }
            let name = p.name.name();
            let restartable = cfg.run.restart == RestartPolicy::OnFailure
                && p.restarts < cfg.run.max_restarts
                && !stop.load(Ordering::SeqCst);
            if let Ok(Some(status)) = p.child.try_wait() {
                failures += 1;
                eprintln!("valhil run: the {name} node exited ({status})");
                // A first start that ends in an error before the loop ever reported (a Tic
                // port that does not open, say) would fail the same way again: the run does
                // not start. A node killed by a signal is an ordinary failure.
                if p.ticks.is_none()
                    && p.first_start
                    && status.code().is_some()
                    && !stop.load(Ordering::SeqCst)
                {
                    start_failure = Some(format!(
                        "the {name} node failed at start ({status}; its error is above)"
                    ));
                } else if restartable {
                    p.restart_at =
                        Some(Instant::now() + Duration::from_secs_f64(cfg.run.restart_delay_s));
                } else {
                    fatal = Some(format!("the {name} node exited ({status})"));
                }
                continue;
            }
            // Liveness: the process is there, but does its loop tick?
            let now = Instant::now();
            if p.ticks.is_none() && p.first_start {
                if now.duration_since(p.started_at) > NODE_START_TIMEOUT {
                    start_failure = Some(format!(
                        "the {name} node did not start its loop within {NODE_START_TIMEOUT:?}"
                    ));
                }
                continue;
            }
            let silent = now.duration_since(if p.ticks.is_some() {
                p.progress_at
            } else {
                p.started_at
            });
            let limit = if p.ticks.is_some() {
                NODE_LIVENESS_TIMEOUT
            } else {
                NODE_START_TIMEOUT
            };
            if !p.stalled && silent > limit {
                p.stalled = true;
                stalls += 1;
                let pid = p.child.id();
                report(
                    EventLevel::Error,
                    event_code::NODE_STALLED,
                    &format!(
                        "the {name} node (pid {pid}) stopped ticking: no loop progress for {:.1} s",
                        silent.as_secs_f64()
                    ),
                );
                if restartable {
                    failures += 1;
                    let _ = p.child.kill();
                    let _ = p.child.wait();
                    report(
                        EventLevel::Warn,
                        event_code::NODE_STALLED,
                        &format!("killed the stalled {name} node (pid {pid}) to restart it"),
                    );
                    p.restart_at =
                        Some(Instant::now() + Duration::from_secs_f64(cfg.run.restart_delay_s));
                } else if cfg.run.restart == RestartPolicy::OnFailure {
                    fatal = Some(format!(
                        "the {name} node stopped ticking and has no restart left"
                    ));
                }
            } else if p.stalled && silent <= limit {
                p.stalled = false;
                report(
                    EventLevel::Info,
                    event_code::NODE_STALLED,
                    &format!("the {name} node (pid {}) ticks again", p.child.id()),
                );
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
        if crashed && cfg.run.stop_on_crash {
            eprintln!("valhil run: the plant crashed, ending the run (run.stop_on_crash = true)");
            break;
        }
        if stop.load(Ordering::SeqCst)
            || done
            || fatal.is_some()
            || start_failure.is_some()
            || elapsed >= limit_s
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
    stop_all(&mut procs);
    // The logger last: it drains what the nodes sent last, finishes the file and reports.
    let mut rrd = None;
    let mut report: Option<LoggerReport> = None;
    let mut rrd_status = None;
    if let Some(mut l) = logger.take() {
        terminate(&l.child);
        wait_or_kill(&mut l.child, Duration::from_secs(20));
        let mut lines = Vec::new();
        while let Ok(line) = l.lines.try_recv() {
            lines.push(line);
        }
        match LoggerReport::from_stdout_lines(lines) {
            Ok(r) => report = r,
            Err(e) => eprintln!(
                "valhil run: warning: {e}; the counts of the recording {} are unknown",
                l.rrd.display()
            ),
        }
        rrd_status = Some(match &report {
            Some(r) if r.wrote_everything() => RrdStatus::Complete,
            _ => RrdStatus::Partial,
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
    collect_health(&mut health_subs, &mut health, |_, _| {});
    let _ = fb_sub.drain(|f| {
        failsafes = failsafes.max(f.failsafe_count);
        foreign = foreign.max(f.foreign_commands);
    });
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
    if let Some(f) = start_failure {
        return Err(anyhow::anyhow!("{f}; every node of the run was stopped")
            .context(NodeFailedAtStart)
            .context(format!("starting run `{prefix}`")));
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
        node_stalls: stalls,
        foreign_commands: foreign,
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
        logger_samples: report.as_ref().map(|r| r.samples),
        logger_lost_samples: report.as_ref().map(|r| r.lost),
        logger_unwritten_samples: report.as_ref().map(|r| r.unwritten),
        logger_throughput_samples_per_busy_s: report
            .as_ref()
            .map(|r| r.throughput_samples_per_busy_s),
        logger_busy_pct: report.as_ref().and_then(LoggerReport::busy_pct),
        criteria: cfg.criteria,
    })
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
    let mut events = services.subscriber::<Event>(Stream::Events)?;
    // Refusals older than this request (the events' history) are not ours.
    let asked_ns = crate::ipc::samples::now_ns();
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
        let mut refused = None;
        let _ = events.drain(|e| {
            if arm
                && e.code == crate::ipc::samples::event_code::ARM_REFUSED
                && e.node_id() == NodeId::Actuators
                && e.timestamp_ns >= asked_ns
                && e.message().starts_with("arming refused")
            {
                refused = Some(e.message().to_string());
            }
        });
        if let Some(why) = refused {
            anyhow::bail!("run `{prefix}`: {why}");
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    anyhow::bail!(
        "run `{prefix}`: the actuator node did not confirm {} within {:?} (is the run up? see `valhil run`)",
        if arm { "arming" } else { "disarming" },
        timeout
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A node that fails to spawn after others started: every process already started is
    /// stopped and reaped (gone from /proc) before the error comes back, and the error names
    /// the node.
    #[test]
    fn a_failed_spawn_stops_and_reaps_the_nodes_already_started() {
        let mut procs = Vec::new();
        let mut pids = Vec::new();
        let r = launch(
            &mut procs,
            &[NodeName::Plant, NodeName::Sensors, NodeName::Control],
            |n| {
                if n == NodeName::Control {
                    anyhow::bail!("spawning the control node: no such program");
                }
                let c = Command::new("sleep").arg("600").spawn()?;
                pids.push(c.id());
                Ok(c)
            },
        );
        let e = r.expect_err("the third spawn fails");
        assert!(format!("{e:#}").contains("control node"), "{e:#}");
        assert_eq!(pids.len(), 2);
        for pid in pids {
            assert!(
                !Path::new(&format!("/proc/{pid}")).exists(),
                "process {pid} was left behind"
            );
        }
    }
}
