//! `valhil top` in a real terminal: tmux (a private server, an 80x24 window) runs it against a
//! live `valhil run`; the test reads the screen with `capture-pane` and types with
//! `send-keys`, as an operator over ssh would.
//!
//! Needs tmux (`.ci/run` installs it); without it the test fails and says so.

use std::path::Path;
use std::process::{Command, Output};

use valhil_core::monitor::{Monitor, RunView};
use valhil_tests::run::{
    Run, iceoryx2_files, node_pids, scratch, serial, unique, wait_for, write_config,
};
use valhil_tests::valhil_bin;

/// The tmux target of session `name`'s current window: `=` for the exact session name (a bare
/// `top` may resolve to a window of that name in another session).
fn target(name: &str) -> String {
    format!("={name}:")
}

/// A tmux server of the test's own (`tmux -L <socket>`), killed on drop.
struct Tmux {
    socket: String,
}

impl Tmux {
    fn new(socket: String) -> Self {
        let v = Command::new("tmux").arg("-V").output();
        assert!(
            v.as_ref().is_ok_and(|o| o.status.success()),
            "tmux is needed for this test (apt install tmux; .ci/run installs it): {v:?}"
        );
        Self { socket }
    }

    fn cmd(&self, args: &[&str]) -> Output {
        Command::new("tmux")
            .arg("-L")
            .arg(&self.socket)
            .args(args)
            .output()
            .expect("tmux")
    }

    /// Starts `command` in a detached 80x24 session `top`; the pane stays after it exits.
    fn start(&self, command: &str, dir: &Path) {
        self.start_session("top", command, dir);
    }

    /// Starts `command` in a detached 80x24 session `name`; the pane stays after it exits.
    fn start_session(&self, name: &str, command: &str, dir: &Path) {
        let o = self.cmd(&[
            "new-session",
            "-d",
            "-x",
            "80",
            "-y",
            "24",
            "-s",
            name,
            "-c",
            &dir.display().to_string(),
            command,
        ]);
        assert!(o.status.success(), "tmux new-session: {o:?}");
        let o = self.cmd(&["set-option", "-t", &target(name), "remain-on-exit", "on"]);
        assert!(o.status.success(), "tmux set-option: {o:?}");
    }

    fn screen(&self) -> String {
        self.screen_of("top")
    }

    fn screen_of(&self, name: &str) -> String {
        String::from_utf8_lossy(
            &self
                .cmd(&["capture-pane", "-p", "-t", &target(name)])
                .stdout,
        )
        .into_owned()
    }

    fn keys(&self, keys: &[&str]) {
        let top = target("top");
        let mut args = vec!["send-keys", "-t", top.as_str()];
        args.extend_from_slice(keys);
        let o = self.cmd(&args);
        assert!(o.status.success(), "tmux send-keys: {o:?}");
    }

    /// Waits until the screen satisfies `f`; the panic shows the last screen.
    fn wait_screen(&self, what: &str, f: impl Fn(&str) -> bool) -> String {
        self.wait_screen_of("top", what, f)
    }

    /// The pid of the program in the pane.
    fn pane_pid(&self) -> i32 {
        self.session_pid("top")
    }

    /// The pid of the program in session `name`'s pane.
    fn session_pid(&self, name: &str) -> i32 {
        let o = self.cmd(&["list-panes", "-t", &target(name), "-F", "#{pane_pid}"]);
        String::from_utf8_lossy(&o.stdout)
            .trim()
            .parse()
            .unwrap_or_else(|_| panic!("pane pid: {o:?}"))
    }

    /// Whether the pane's program has exited (`remain-on-exit` keeps the pane).
    fn pane_dead(&self) -> bool {
        self.session_dead("top")
    }

    /// Whether session `name`'s program has exited.
    fn session_dead(&self, name: &str) -> bool {
        let o = self.cmd(&["list-panes", "-t", &target(name), "-F", "#{pane_dead}"]);
        String::from_utf8_lossy(&o.stdout).trim() == "1"
    }

    /// Waits until session `name`'s screen satisfies `f`; the panic shows the last screen.
    fn wait_screen_of(&self, name: &str, what: &str, f: impl Fn(&str) -> bool) -> String {
        let mut last = String::new();
        let found = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            wait_for(what, || {
                last = self.screen_of(name);
                f(&last)
            })
        }));
        if found.is_err() {
            panic!("timed out waiting for {what}; the screen:\n{last}");
        }
        last
    }
}

impl Drop for Tmux {
    fn drop(&mut self) {
        let _ = self.cmd(&["kill-server"]);
    }
}

/// Whether the header (the first line) does not say ARMED.
fn s_is_not_armed(screen: &str) -> bool {
    screen.lines().next().is_some_and(|l| !l.contains("ARMED"))
}

/// The line of the screen that starts with `start`.
fn line<'a>(screen: &'a str, start: &str) -> Option<&'a str> {
    screen.lines().find(|l| l.starts_with(start))
}

/// The control row's rate column (the fourth field, after name, state and schedule), when it
/// is a number.
fn control_rate_hz(screen: &str) -> Option<f64> {
    line(screen, "control")?
        .split_whitespace()
        .nth(3)?
        .parse()
        .ok()
}

/// CPU seconds (user + system) of `pid` from /proc (clock ticks of 1/100 s on Linux).
fn cpu_s(pid: i32) -> Option<f64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    let after = stat.rsplit_once(')')?.1;
    let f: Vec<&str> = after.split_whitespace().collect();
    let ticks: f64 = f.get(11)?.parse::<f64>().ok()? + f.get(12)?.parse::<f64>().ok()?;
    Some(ticks / 100.0)
}

/// Without `--prefix`, `valhil top` finds the one run that is up, shows its control loop's
/// rate, its node states and that it is disarmed (auto-arm off); `a` then `y` arms it, and the
/// screen says ARMED once the actuators confirm; when the run ends, the screen says so and
/// `q` quits.
#[test]
fn top_in_tmux_shows_a_live_run_arms_it_and_sees_it_end() {
    let _one = serial();
    let dir = scratch("top-tmux");
    let prefix = unique("top");
    let cfg = write_config(
        &dir,
        "top.toml",
        &format!(
            "[run]\nprefix = '{prefix}'\nauto_arm = false\npayload_kg = 0.5\n\
             [mission]\naltitude_m = 2.0\nwaypoints_m = [[0.0, 0.0]]\nhold_s = 60.0\n"
        ),
    );
    let run = Run::builder(&dir)
        .args(["--duration", "60"])
        .bus(&format!("shm:{prefix}"))
        .config(&cfg)
        .spawn();
    // The supervisor opens the run's services before it starts the nodes.
    wait_for("the run's actuators node", || {
        !node_pids("actuators", &prefix).is_empty()
    });
    let tmux = Tmux::new(unique("valhil-top-"));
    tmux.start(
        &format!("{} top --refresh-hz 10", valhil_bin().display()),
        &dir,
    );
    let pid = tmux.pane_pid();
    let t0 = std::time::Instant::now();

    // The nodes start one after the other: wait for the screen that shows them all up.
    let s = tmux.wait_screen("the control rate, 'disarmed' and every node running", |s| {
        s.lines().next().is_some_and(|l| l.contains("disarmed"))
            && control_rate_hz(s).is_some()
            && ["plant", "sensors", "control", "actuators"]
                .iter()
                .all(|n| line(s, n).is_some_and(|l| l.contains("running")))
    });
    assert!(
        s.lines().next().unwrap().contains(&prefix),
        "top picked the only run that is up:\n{s}"
    );
    let rate = control_rate_hz(&s).unwrap();
    assert!(rate > 0.0, "control rate {rate}:\n{s}");
    // This config leaves `run.schedule` at its default: every loop but the plant's triggered.
    assert!(
        line(&s, "control").is_some_and(|l| l.split_whitespace().nth(2) == Some("triggered")),
        "the control loop's schedule:\n{s}"
    );
    for node in ["plant", "sensors", "actuators"] {
        assert!(
            line(&s, node).is_some_and(|l| l.contains("running")),
            "{node} running:\n{s}"
        );
    }

    tmux.keys(&["a"]);
    tmux.wait_screen("the confirmation prompt", |s| {
        s.contains("arm the actuators? y to confirm")
    });
    tmux.keys(&["y"]);
    let s = tmux.wait_screen("ARMED", |s| {
        s.lines().next().is_some_and(|l| l.contains("ARMED"))
    });
    assert!(
        s.contains("armed"),
        "the reply or the Armed event on the screen:\n{s}"
    );

    // A viewer that attaches now still gets the run's earlier events (each node's events
    // history), though no node sends another one while the vehicle hovers.
    {
        let mut late = Monitor::attach(&prefix).expect("attaching a late monitor");
        let mut view = RunView::new(&prefix);
        wait_for("a late viewer to get the earlier Armed event", || {
            late.poll(&mut view).expect("polling");
            view.events.iter().any(|e| e.text == "armed")
        });
        let stamps: Vec<u64> = view.events.iter().map(|e| e.timestamp_ns).collect();
        assert!(
            stamps.windows(2).all(|w| w[0] >= w[1]),
            "newest first: {stamps:?}"
        );
    }

    // A second top, hung up on as a dropped ssh session would (SIGHUP), quits as on `q`:
    // after the run it leaves none of the run's iceoryx2 files (checked below).
    tmux.start_session(
        "hup",
        &format!("{} top --prefix {prefix}", valhil_bin().display()),
        &dir,
    );
    let hup_pid = tmux.session_pid("hup");
    tmux.wait_screen_of("hup", "the second top's screen", |s| s.contains("ARMED"));
    // SAFETY: kill(2) with a pid and a signal number has no memory effects.
    assert_eq!(unsafe { libc::kill(hup_pid, libc::SIGHUP) }, 0);
    wait_for("the second top to quit on SIGHUP", || {
        tmux.session_dead("hup")
    });
    let busy_s = cpu_s(pid);
    let wall_s = t0.elapsed().as_secs_f64();

    run.signal(libc::SIGINT);
    tmux.wait_screen("RUN ENDED", |s| s.contains("RUN ENDED"));
    let done = run.wait();
    assert_eq!(done.code, Some(0), "{}", done.stderr);
    assert!(
        s_is_not_armed(&tmux.screen()),
        "an ended run is not shown ARMED:\n{}",
        tmux.screen()
    );
    assert!(!tmux.pane_dead(), "top outlives the run");
    tmux.keys(&["q"]);
    wait_for("top to quit on q", || tmux.pane_dead());
    let left = iceoryx2_files(&valhil_core::ipc::services::file_prefix(&prefix));
    assert!(left.is_empty(), "files of the run left behind: {left:?}");
    if let Some(b) = busy_s {
        eprintln!(
            "valhil top at 10 Hz: {b:.2} CPU s in {wall_s:.1} s ({:.1} % of one core)",
            100.0 * b / wall_s
        );
    }
}
