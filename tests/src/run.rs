//! The harness of the multi-process tests: a `valhil run` spawned in a scratch folder with a
//! config of the test's own, its stderr collected line by line on a thread, stopped with
//! SIGINT (or left to end), its exit status, summary JSON and stderr read back; a run a
//! failed test leaves behind is killed on drop. Plus the small process helpers those tests
//! share (pgrep by pattern, kill(2), liveness in /proc, a bounded wait).
//!
//! Only std, libc and serde_json: the logger's tests use it too, and it depends on no crate
//! of ours.
//!
//! ```no_run
//! use valhil_tests::run::{Run, scratch, serial, unique, write_config};
//! let _one = serial();
//! let dir = scratch("doc");
//! let prefix = unique("doc");
//! let cfg = write_config(&dir, "run.toml", &format!("[run]\nprefix = \"{prefix}\"\n"));
//! let run = Run::builder(&dir)
//!     .config(&cfg)
//!     .bus(&format!("shm:{prefix}"))
//!     .args(["--duration", "5"])
//!     .spawn();
//! let done = run.wait();
//! assert_eq!(done.code, Some(0), "{}", done.stderr);
//! let summary = done.summary();
//! assert_eq!(summary["prefix"], prefix.as_str());
//! ```

use std::ffi::{OsStr, OsString};
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::mpsc::Receiver;
use std::sync::{Mutex, MutexGuard};
use std::time::{Duration, Instant};

use serde_json::Value;

use crate::valhil_bin;

/// The bound on every [`wait_for`]: generous, it only keeps a broken test from hanging.
pub const DEADLINE: Duration = Duration::from_secs(90);

/// How long [`Run::finish`] and [`Run::wait`] wait for the last stderr lines once the run
/// has exited (a node still holding the pipe must not hang the test).
const STDERR_DRAIN: Duration = Duration::from_secs(5);

static ONE_AT_A_TIME: Mutex<()> = Mutex::new(());

/// One HIL run at a time within a test binary (each is a handful of real-time processes on a
/// small machine): hold the guard for the test's length. A test that panicked while holding
/// it does not poison the others.
pub fn serial() -> MutexGuard<'static, ()> {
    ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner())
}

/// An empty scratch folder `valhil-<tag>-<pid>` in the temp dir (emptied if it existed).
pub fn scratch(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("valhil-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap_or_else(|e| panic!("scratch dir {}: {e}", d.display()));
    d
}

/// A name of this test process's own: `<tag><pid>` (a run prefix, a shm bus name).
pub fn unique(tag: &str) -> String {
    format!("{tag}{}", std::process::id())
}

/// Writes `text` to `dir/name` and returns its path.
pub fn write_config(dir: &Path, name: &str, text: &str) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap_or_else(|e| panic!("writing {}: {e}", p.display()));
    p
}

/// The iceoryx2 files whose names start with `start` (a run's `valhil_<prefix>_`, the shm
/// bus's `valhil_bus_`), in /dev/shm and under iceoryx2's root directory /tmp/iceoryx2,
/// sorted.
pub fn iceoryx2_files(start: &str) -> Vec<PathBuf> {
    fn walk(dir: &Path, start: &str, out: &mut Vec<PathBuf>) {
        let Ok(rd) = std::fs::read_dir(dir) else {
            return;
        };
        for e in rd.flatten() {
            let p = e.path();
            if p.is_dir() {
                walk(&p, start, out);
            } else if e.file_name().to_string_lossy().starts_with(start) {
                out.push(p);
            }
        }
    }
    let mut out = Vec::new();
    walk(Path::new("/dev/shm"), start, &mut out);
    walk(Path::new("/tmp/iceoryx2"), start, &mut out);
    out.sort();
    out
}

/// Waits until `f` holds, polling every 10 ms; panics naming `what` after [`DEADLINE`].
pub fn wait_for(what: &str, mut f: impl FnMut() -> bool) {
    let t0 = Instant::now();
    while !f() {
        assert!(t0.elapsed() < DEADLINE, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// The pids whose command line matches the extended regex `pattern` (`pgrep -f`; the
/// pattern may start with `--`).
pub fn pids_of(pattern: &str) -> Vec<i32> {
    let out = Command::new("pgrep")
        .args(["-f", "--", pattern])
        .output()
        .expect("pgrep");
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter_map(|l| l.trim().parse().ok())
        .collect()
}

/// The pids of node `node` of the run `prefix` (`valhil node <node> --config … --prefix P`).
pub fn node_pids(node: &str, prefix: &str) -> Vec<i32> {
    pids_of(&format!("node {node} --config .* --prefix {prefix}( |$)"))
}

/// The one node `node` of the run `prefix`; panics unless there is exactly one.
pub fn node_pid(node: &str, prefix: &str) -> i32 {
    let pids = node_pids(node, prefix);
    assert_eq!(pids.len(), 1, "one {node} node of {prefix}: {pids:?}");
    pids[0]
}

/// Sends `sig` to `pid`.
pub fn signal(pid: i32, sig: i32) {
    // SAFETY: kill(2) on a pid the test started or found by its own run's prefix.
    unsafe {
        libc::kill(pid, sig);
    }
}

/// Whether `pid` is a live process: in /proc and not a zombie.
pub fn alive(pid: i32) -> bool {
    let Ok(stat) = std::fs::read_to_string(format!("/proc/{pid}/stat")) else {
        return false;
    };
    let state = stat
        .rsplit_once(')')
        .and_then(|(_, rest)| rest.trim_start().chars().next());
    !matches!(state, Some('Z' | 'X') | None)
}

/// SIGKILL to every process of the run `prefix` (nodes, logger) still there.
pub fn kill_leftovers(prefix: &str) {
    for pid in pids_of(&format!("--prefix {prefix}")) {
        signal(pid, libc::SIGKILL);
    }
}

/// Runs `valhil args` in `dir` to its end.
pub fn valhil(args: &[&str], dir: &Path) -> Output {
    Command::new(valhil_bin())
        .args(args)
        .current_dir(dir)
        .output()
        .unwrap_or_else(|e| panic!("spawn valhil {args:?}: {e}"))
}

/// The stdout of `valhil args` run in `dir`, asserting that it succeeded (`ok`) or failed;
/// the assertion prints stdout and stderr.
pub fn valhil_stdout(args: &[&str], dir: &Path, ok: bool) -> String {
    let o = valhil(args, dir);
    let out = String::from_utf8_lossy(&o.stdout).into_owned();
    assert_eq!(
        o.status.success(),
        ok,
        "valhil {args:?}:\n{out}{}",
        String::from_utf8_lossy(&o.stderr)
    );
    out
}

/// The lines of `r`, read on a thread of their own (ends at EOF or when the receiver goes).
pub fn lines_of<R: std::io::Read + Send + 'static>(r: R, echo: bool) -> Receiver<String> {
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for l in BufReader::new(r).lines().map_while(Result::ok) {
            if echo {
                // Shown with --nocapture.
                eprintln!("  | {l}");
            }
            if tx.send(l).is_err() {
                break;
            }
        }
    });
    rx
}

/// How to start a `valhil run`: see [`Run::builder`].
#[derive(Debug)]
pub struct RunBuilder {
    command: Option<Command>,
    dir: PathBuf,
    args: Vec<OsString>,
    logger: bool,
    json: bool,
    echo: bool,
}

impl RunBuilder {
    /// The command to run `run …` with instead of the `valhil` binary itself (e.g. `setpriv …
    /// valhil`): the builder appends `run` and the rest.
    pub fn command(mut self, c: Command) -> Self {
        self.command = Some(c);
        self
    }

    /// `--config path`.
    pub fn config(self, path: &Path) -> Self {
        self.arg("--config").arg(path)
    }

    /// `--bus spec`.
    pub fn bus(self, spec: &str) -> Self {
        self.arg("--bus").arg(spec)
    }

    /// One more argument of `valhil run`.
    pub fn arg(mut self, a: impl AsRef<OsStr>) -> Self {
        self.args.push(a.as_ref().to_os_string());
        self
    }

    /// More arguments of `valhil run`.
    pub fn args<I, S>(mut self, args: I) -> Self
    where
        I: IntoIterator<Item = S>,
        S: AsRef<OsStr>,
    {
        self.args
            .extend(args.into_iter().map(|a| a.as_ref().to_os_string()));
        self
    }

    /// Let the run start its logger (the default is `--no-logger`).
    pub fn with_logger(mut self) -> Self {
        self.logger = true;
        self
    }

    /// No `--json` (the default asks for the summary as JSON on stdout).
    pub fn without_json(mut self) -> Self {
        self.json = false;
        self
    }

    /// Echo the run's stderr lines on the test's stderr as they come (`  | …`).
    pub fn echo_stderr(mut self) -> Self {
        self.echo = true;
        self
    }

    fn build(self) -> (Command, bool) {
        let mut cmd = self.command.unwrap_or_else(|| Command::new(valhil_bin()));
        cmd.arg("run");
        if self.json {
            cmd.arg("--json");
        }
        if !self.logger {
            cmd.arg("--no-logger");
        }
        cmd.args(&self.args).current_dir(&self.dir);
        (cmd, self.echo)
    }

    /// Starts the run: stdout piped (the summary), stderr read line by line.
    pub fn spawn(self) -> Run {
        let (mut cmd, echo) = self.build();
        let mut child = cmd
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("spawn valhil run");
        let stderr = lines_of(child.stderr.take().expect("stderr"), echo);
        Run {
            child: Some(child),
            stderr,
            log: Vec::new(),
        }
    }

    /// Runs it to its end.
    pub fn output(self) -> Finished {
        self.spawn().wait()
    }
}

/// A running `valhil run` (killed with SIGKILL on drop if it is still running).
#[derive(Debug)]
pub struct Run {
    child: Option<Child>,
    stderr: Receiver<String>,
    log: Vec<String>,
}

/// A run that has ended.
#[derive(Debug)]
pub struct Finished {
    /// Its exit status (`None`: ended by a signal).
    pub code: Option<i32>,
    /// What it printed on stdout (the summary with `--json`).
    pub stdout: Vec<u8>,
    /// Its stderr, every line.
    pub stderr: String,
}

impl Finished {
    /// The summary JSON on stdout; panics with the run's stderr if there is none.
    pub fn summary(&self) -> Value {
        serde_json::from_slice(&self.stdout).unwrap_or_else(|e| {
            panic!(
                "summary JSON ({e}, exit {:?}); stderr:\n{}",
                self.code, self.stderr
            )
        })
    }

    /// The summary JSON (as [`summary`](Self::summary)) and the stderr.
    pub fn summary_and_stderr(self) -> (Value, String) {
        (self.summary(), self.stderr)
    }
}

impl Run {
    /// A run in `dir` (its working directory); see [`RunBuilder`].
    pub fn builder(dir: &Path) -> RunBuilder {
        RunBuilder {
            command: None,
            dir: dir.to_path_buf(),
            args: Vec::new(),
            logger: false,
            json: true,
            echo: false,
        }
    }

    fn child(&mut self) -> &mut Child {
        self.child.as_mut().expect("running")
    }

    /// The supervisor's pid.
    pub fn pid(&self) -> i32 {
        self.child.as_ref().expect("running").id() as i32
    }

    /// Sends `sig` to the supervisor.
    pub fn signal(&self, sig: i32) {
        signal(self.pid(), sig);
    }

    fn pump(&mut self) {
        while let Ok(l) = self.stderr.try_recv() {
            self.log.push(l);
        }
    }

    /// Whether a stderr line so far contains `needle`.
    pub fn log_has(&mut self, needle: &str) -> bool {
        self.pump();
        self.log.iter().any(|l| l.contains(needle))
    }

    /// Its stderr so far.
    pub fn text(&mut self) -> String {
        self.pump();
        self.log.join("\n")
    }

    /// Whether it has ended by itself.
    pub fn ended(&mut self) -> bool {
        matches!(self.child().try_wait(), Ok(Some(_)))
    }

    /// SIGINT (unless it has ended), then what it left.
    pub fn finish(mut self) -> Finished {
        if let Ok(None) = self.child().try_wait() {
            self.signal(libc::SIGINT);
        }
        self.collect()
    }

    /// Waits for it to end by itself, then what it left.
    pub fn wait(mut self) -> Finished {
        self.collect()
    }

    /// SIGKILL of the supervisor alone (its nodes are left to notice), reaped.
    pub fn kill9(mut self) {
        let mut child = self.child.take().expect("running");
        signal(child.id() as i32, libc::SIGKILL);
        let _ = child.wait();
    }

    fn collect(&mut self) -> Finished {
        let child = self.child.take().expect("running");
        let out = child.wait_with_output().expect("wait for valhil run");
        let mut log = std::mem::take(&mut self.log);
        while let Ok(l) = self.stderr.recv_timeout(STDERR_DRAIN) {
            log.push(l);
        }
        Finished {
            code: out.status.code(),
            stdout: out.stdout,
            stderr: log.join("\n"),
        }
    }
}

impl Drop for Run {
    /// A failed test does not leave its run flying.
    fn drop(&mut self) {
        if let Some(c) = &mut self.child
            && let Ok(None) = c.try_wait()
        {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}
