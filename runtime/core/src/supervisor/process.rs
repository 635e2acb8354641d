//! Process control: starting the run's node processes and the logger (with what ties them to
//! the supervisor), restarting a node, and stopping and reaping them.

use std::io::{BufRead, BufReader};
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};

use super::{LOGGER_READY_TIMEOUT, PLANT_PTY_TIMEOUT, REAP_POLL, STOP_GRACE};
use crate::nodes::NodeName;

/// One node of the run: its process and what the supervisor knows of its liveness.
pub(super) struct NodeProc {
    pub(super) name: NodeName,
    pub(super) child: Child,
    pub(super) restarts: u32,
    /// Dead, to be restarted at this instant.
    pub(super) restart_at: Option<Instant>,
    /// When this incarnation was started.
    pub(super) started_at: Instant,
    /// The newest tick count this incarnation reported, and when it last grew.
    pub(super) ticks: Option<u64>,
    pub(super) progress_at: Instant,
    /// Reported stalled and not ticking again since.
    pub(super) stalled: bool,
    /// The run's first start of this node (not a restart).
    pub(super) first_start: bool,
}

impl NodeProc {
    /// The first incarnation of `name`, just started.
    pub(super) fn new(name: NodeName, child: Child) -> Self {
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
    pub(super) fn replace(&mut self, child: Child) {
        let restarts = self.restarts;
        *self = Self::new(self.name, child);
        self.restarts = restarts;
        self.first_start = false;
    }
}

/// Makes the child get SIGTERM when the supervisor (this thread) dies, and refuse to start if
/// it already has (see [`crate::supervision`]).
pub(super) fn die_with_supervisor(cmd: &mut Command) {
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
pub(super) struct Spawner {
    pub(super) exe: PathBuf,
    pub(super) config: PathBuf,
    pub(super) prefix: String,
    /// The run's command secret (given to the actuators only).
    pub(super) secret: u64,
    /// Incarnations started so far, per node (in the order of [`crate::nodes::NODES`]).
    pub(super) incarnations: [u64; 4],
    /// The run folder (the nodes' journals go there, and the plant reads the run's faults
    /// from it: [`crate::faults::write_run_faults`]).
    pub(super) run_dir: PathBuf,
    /// The run's start (`CLOCK_MONOTONIC` ns), handed to every node ([`crate::faults`]).
    pub(super) run_start_ns: u64,
    /// The run's live parameter changes (the control node applies them at start:
    /// [`crate::params::write_changes`]).
    pub(super) params_file: PathBuf,
}

impl Spawner {
    /// Starts one incarnation of the node `name` (`valhil node <name>`), on the Tic port
    /// `tic_port` for the actuators, with the secret or the incarnation token its role needs.
    pub(super) fn spawn(&mut self, name: NodeName, tic_port: Option<&str>) -> Result<Child> {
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
            .env(crate::faults::RUN_START_ENV, self.run_start_ns.to_string())
            .env_remove(sv::COMMAND_SECRET_ENV)
            .env_remove(sv::CONTROL_INCARNATION_ENV)
            .env_remove(sv::CONTROL_TOKEN_ENV)
            .env_remove(crate::faults::RUN_FAULTS_ENV)
            .env_remove(crate::params::RUN_PARAMS_ENV)
            .env(crate::journal::RUN_DIR_ENV, &self.run_dir)
            .env(
                crate::journal::INCARNATION_ENV,
                (self.incarnations[name as usize] + 1).to_string(),
            );
        match name {
            NodeName::Plant => {
                cmd.env(
                    crate::faults::RUN_FAULTS_ENV,
                    self.run_dir.join(crate::faults::RUN_FAULTS_FILE),
                );
            }
            NodeName::Actuators => {
                cmd.env(sv::COMMAND_SECRET_ENV, self.secret.to_string())
                    .env(crate::params::RUN_PARAMS_ENV, &self.params_file);
            }
            NodeName::Control => {
                let n = self.incarnations[NodeName::Control as usize] + 1;
                cmd.env(sv::CONTROL_INCARNATION_ENV, n.to_string())
                    .env(
                        sv::CONTROL_TOKEN_ENV,
                        sv::incarnation_token(self.secret, n).to_string(),
                    )
                    .env(crate::params::RUN_PARAMS_ENV, &self.params_file);
            }
            _ => {}
        }
        die_with_supervisor(&mut cmd);
        let child = cmd
            .spawn()
            .with_context(|| format!("spawning the {} node", name.name()))?;
        self.incarnations[name as usize] += 1;
        Ok(child)
    }

    /// Starts the plant; with `want_pty`, waits for the path of its Tic pty (killing it when
    /// none comes).
    pub(super) fn spawn_plant(&mut self, want_pty: bool) -> Result<(Child, Option<String>)> {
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
        match rx.recv_timeout(PLANT_PTY_TIMEOUT) {
            Ok(line) => Ok((child, line.strip_prefix("tic-pty ").map(str::to_string))),
            Err(_) => {
                let _ = child.kill();
                let status = child.wait().ok();
                anyhow::bail!(
                    "the plant node did not report its Tic pty within {} s ({})",
                    PLANT_PTY_TIMEOUT.as_secs(),
                    status.map_or_else(|| "killed".to_string(), |s| s.to_string())
                );
            }
        }
    }
}

/// Starts `names` in order with `spawn`, adding each to `procs`. When one fails to start,
/// stops and reaps every process already started (SIGTERM, SIGKILL after [`STOP_GRACE`]) before
/// returning the error, so that no node of a run that failed to start is left behind.
pub(super) fn launch(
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
pub(super) fn restart_node(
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
        wait_or_kill(&mut procs[a].child, STOP_GRACE);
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

/// SIGTERM to every node, then waits for each (SIGKILL after [`STOP_GRACE`]).
pub(super) fn stop_all(procs: &mut [NodeProc]) {
    for p in procs.iter() {
        terminate(&p.child);
    }
    for p in procs.iter_mut() {
        wait_or_kill(&mut p.child, STOP_GRACE);
    }
}

/// A child's stdout as lines, read on a thread of their own.
pub(super) fn stdout_lines(stdout: std::process::ChildStdout) -> std::sync::mpsc::Receiver<String> {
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
pub(super) struct LoggerProc {
    pub(super) child: Child,
    pub(super) lines: std::sync::mpsc::Receiver<String>,
    pub(super) rrd: PathBuf,
}

/// Starts `valhil-logger` from next to `exe` and waits until it has subscribed (it prints
/// `ready`). The logger is not needed to fly: when it is missing or fails to start, warns and
/// returns `None`.
pub(super) fn spawn_logger(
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
    match rx.recv_timeout(LOGGER_READY_TIMEOUT) {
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

/// Waits up to `within` for `child` to exit (polling every [`REAP_POLL`]), then kills and reaps it.
pub(super) fn wait_or_kill(child: &mut Child, within: Duration) {
    let t0 = Instant::now();
    while t0.elapsed() < within {
        if let Ok(Some(_)) = child.try_wait() {
            return;
        }
        std::thread::sleep(REAP_POLL);
    }
    let _ = child.kill();
    let _ = child.wait();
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
