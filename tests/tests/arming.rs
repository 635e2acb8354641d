//! Issue 10, sections 1 and 2, end to end: auto-arm only on virtual buses, arming never
//! releases a stale command, the pre-arm checks refuse with their reason, `[run.realtime.*]`
//! applied (as the kernel reports it), `run.stop_on_crash` honoured and the crash reported at
//! the crash. Each run has its own prefix and its own shm bus; bounds are generous, no test
//! asserts a time.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

use valhil_core::ipc::samples::{ActuatorCommand, Event, EventCode, NodeId, PlantTruth, now_ns};
use valhil_core::ipc::services::{ServiceSet, Stream};
use valhil_tests::run::{DEADLINE, Run, node_pid, scratch, serial, signal, unique, wait_for};
use valhil_tests::valhil_bin;

/// A prefix and a shm bus of this test's own.
fn names(tag: &str) -> (String, String) {
    let p = unique(&format!("arm{tag}"));
    let bus = format!("shm:{p}");
    (p, bus)
}

/// `valhil run --bus bus --config cfg extra…` in `dir`.
fn start(dir: &Path, cfg: &Path, bus: &str, extra: &[&str]) -> Run {
    Run::builder(dir).bus(bus).config(cfg).args(extra).spawn()
}

fn observer(prefix: &str) -> ServiceSet {
    ServiceSet::builder()
        .prefix(prefix)
        .node_name("arming-observer")
        .build()
        .unwrap()
}

fn operator(verb: &str, prefix: &str) -> Output {
    Command::new(valhil_bin())
        .args([verb, "--prefix", prefix])
        .output()
        .expect("spawn valhil arm/disarm")
}

/// `valhil arm` until its refusal is not one of `transient` (start-up states: the ESCs not
/// reporting yet, no state estimate yet); returns its last stderr.
fn arm_refusal(prefix: &str, transient: &[&str], t0: Instant) -> String {
    loop {
        let out = operator("arm", prefix);
        let err = String::from_utf8_lossy(&out.stderr).to_string();
        assert!(!out.status.success(), "arming was granted: {err}");
        if !transient.iter().any(|t| err.contains(t)) || t0.elapsed() > DEADLINE {
            return err;
        }
    }
}

/// Waits for an event of `code` from `node` and returns its text.
fn wait_event(
    events: &mut valhil_core::ipc::services::SampleSubscriber<Event>,
    node: NodeId,
    code: EventCode,
    what: &str,
) -> String {
    let mut got = None;
    wait_for(what, || {
        let _ = events.drain(|e| {
            if got.is_none() && e.node_id() == node && e.kind() == Some(code) {
                got = Some(e.message().to_string());
            }
        });
        got.is_some()
    });
    got.unwrap()
}

/// The built-in config arms by itself: on a bus that is not virtual (a real SocketCAN name;
/// `can0` need not exist, the refusal comes first) `valhil run` refuses, naming both keys and
/// the way to arm, before it makes its run folder, opens a bus or spawns a node.
#[test]
fn auto_arm_on_a_real_bus_is_refused_before_anything_starts() {
    let dir = scratch("arming-can0");
    let out = Command::new(valhil_bin())
        .args(["run", "--no-logger", "--duration", "5", "--bus", "can0"])
        .current_dir(&dir)
        .output()
        .expect("spawn valhil run");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "started anyway: {stderr}");
    for needle in ["run.auto_arm", "run.bus", "can0", "valhil arm"] {
        assert!(stderr.contains(needle), "`{needle}` in: {stderr}");
    }
    assert!(
        !dir.join("runs").exists(),
        "a run folder was made: the run got past its config"
    );
    assert!(!stderr.contains("opening CAN bus"), "{stderr}");
    std::fs::remove_dir_all(&dir).ok();
}

/// Arming with the controller stopped (SIGSTOP: its last command, non-zero rotor speeds,
/// stays in the service) arms, and then no non-zero rotor command goes out on the bus: the
/// actuators pass only commands stamped after arming, so they send zeros until the watchdog
/// trips. Seen from a bus participant of the test decoding the ESC commands.
#[test]
fn arming_with_the_controller_stopped_sends_no_rotor_command() {
    use valhil_drivers::can::{BusOptions, open_bus};
    use valhil_drivers::dronecan::{Decoder, KnownMessage, ReassemblerConfig};
    let _one = serial();
    let dir = scratch("arming-stale");
    let (prefix, bus) = names("stale");
    let cfg = dir.join("stale.toml");
    std::fs::write(
        &cfg,
        format!("[run]\nprefix = \"{prefix}\"\nauto_arm = false\n"),
    )
    .unwrap();
    let s = observer(&prefix);
    let mut events = s.subscriber::<Event>(Stream::Events).unwrap();
    let mut commands = s.subscriber::<ActuatorCommand>(Stream::Command).unwrap();
    // The test's own participant on the run's bus: every ESC command, decoded, with the time.
    let mut participant = open_bus(&bus, &BusOptions::default()).expect("open the shm bus");
    let (tx, esc_cmds) = std::sync::mpsc::channel::<(u64, Vec<i64>)>();
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let flag = stop.clone();
    let reader = std::thread::spawn(move || {
        let mut dec = Decoder::new(ReassemblerConfig::default());
        while !flag.load(std::sync::atomic::Ordering::Relaxed) {
            let Ok(Some(f)) = participant.recv_timeout(Duration::from_millis(20)) else {
                continue;
            };
            let t = now_ns();
            match dec.push(&f, t) {
                Ok(Some(r)) => match r.message {
                    KnownMessage::RpmCommand(c) => {
                        let _ = tx.send((t, c.rpm.iter().map(|&v| i64::from(v)).collect()));
                    }
                    KnownMessage::RawCommand(c) => {
                        let _ = tx.send((t, c.cmd.iter().map(|&v| i64::from(v)).collect()));
                    }
                    _ => {}
                },
                _ => continue,
            }
        }
    });
    let mut run = start(&dir, &cfg, &bus, &["--duration", "120"]);
    // Disarmed, the controller computes non-zero rotor speeds (it holds the vehicle's
    // position): what a stale command would release.
    let mut last: Option<ActuatorCommand> = None;
    let mut n = 0;
    wait_for("commands from the control node", || {
        let _ = commands.drain(|c| {
            n += 1;
            last = Some(*c);
        });
        n > 200
    });
    let control = node_pid("control", &prefix);
    signal(control, libc::SIGSTOP);
    let _ = commands.drain(|c| last = Some(*c));
    let stale = last.expect("a command");
    assert!(
        stale.rotor_speed_rad_s.iter().any(|&w| w > 1.0),
        "the stale command is non-zero: {stale:?}"
    );
    let before_arm = now_ns();
    // Arm (the reply may come before or after the watchdog trips; the events tell).
    let _ = operator("arm", &prefix);
    // Both in one wait: the failsafe follows the arming by 50 ms, often within one drain.
    let (mut armed, mut failsafe) = (false, None::<String>);
    wait_for("arming and the watchdog's failsafe", || {
        let _ = events.drain(|e| {
            if e.node_id() == NodeId::Actuators {
                armed |= e.kind() == Some(EventCode::Armed);
                if failsafe.is_none() && e.kind() == Some(EventCode::Failsafe) {
                    failsafe = Some(e.message().to_string());
                }
            }
        });
        armed && failsafe.is_some()
    });
    let why = failsafe.unwrap_or_default();
    assert!(why.contains("no fresh actuator command"), "{why}");
    // Every ESC command from before arming until well after the failsafe: all zero.
    let mut seen_after_arm = 0u64;
    let mut nonzero = Vec::new();
    let mut after_failsafe = 0;
    wait_for("ESC commands on the bus", || {
        while let Ok((t, v)) = esc_cmds.try_recv() {
            if t >= before_arm {
                seen_after_arm += 1;
                after_failsafe += 1;
                if v.iter().any(|&x| x != 0) {
                    nonzero.push(v);
                }
            }
        }
        after_failsafe > 200
    });
    signal(control, libc::SIGCONT);
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    reader.join().unwrap();
    let log = run.text();
    assert!(
        nonzero.is_empty(),
        "{} of {seen_after_arm} ESC commands after arming were non-zero, e.g. {:?}\n{log}",
        nonzero.len(),
        nonzero.first()
    );
    run.finish().summary();
    std::fs::remove_dir_all(&dir).ok();
}

/// `--payload-kg 2` (4.0 kg in all) says at start that it cannot take off and why, with the
/// eq 13 numbers, and `valhil arm` is refused with the reason, which the event log has too.
#[test]
fn too_heavy_says_so_at_start_and_arming_is_refused() {
    let _one = serial();
    let t0 = Instant::now();
    let dir = scratch("arming-heavy");
    let (prefix, bus) = names("heavy");
    let cfg = dir.join("heavy.toml");
    std::fs::write(
        &cfg,
        format!("[run]\nprefix = \"{prefix}\"\nauto_arm = false\n"),
    )
    .unwrap();
    let s = observer(&prefix);
    let mut events = s.subscriber::<Event>(Stream::Events).unwrap();
    let mut run = start(
        &dir,
        &cfg,
        &bus,
        &["--duration", "120", "--payload-kg", "2"],
    );
    wait_for("the warning at start", || run.log_has("cannot take off"));
    let log = run.text();
    assert!(
        log.contains("4.00 kg") && log.contains("3.374 kg") && log.contains("w_max = 500"),
        "{log}"
    );
    let err = arm_refusal(
        &prefix,
        &[
            "ESC of motor",
            "state estimate stale",
            "Tic board",
            "the actuator node did not",
        ],
        t0,
    );
    assert!(
        err.contains("arming refused") && err.contains("4.00 kg is above the 3.374 kg"),
        "{err}"
    );
    let ev = wait_event(
        &mut events,
        NodeId::Actuators,
        EventCode::ArmRefused,
        "the refusal in the event log",
    );
    assert!(ev.starts_with("arming refused"), "{ev}");
    let (doc, log) = run.finish().summary_and_stderr();
    assert_eq!(doc["max_altitude_m"], 0.0, "{doc}\n{log}");
    assert!(!log.contains("] Info: armed"), "{log}");
    std::fs::remove_dir_all(&dir).ok();
}

/// No plant (so no ESC on the bus): arming is refused because an ESC is lost.
#[test]
fn arming_without_escs_is_refused_as_esc_lost() {
    let _one = serial();
    let t0 = Instant::now();
    let dir = scratch("arming-noesc");
    let (prefix, bus) = names("noesc");
    let cfg = dir.join("noesc.toml");
    std::fs::write(
        &cfg,
        format!(
            "[run]\nprefix = \"{prefix}\"\nauto_arm = false\nsimulated_plant = false\nairframe = \"standard\"\n[run.tic]\nports = [\"/nonexistent-tic\"]\n"
        ),
    )
    .unwrap();
    let s = observer(&prefix);
    let mut events = s.subscriber::<Event>(Stream::Events).unwrap();
    let run = start(&dir, &cfg, &bus, &["--duration", "120"]);
    wait_event(
        &mut events,
        NodeId::Actuators,
        EventCode::NodeStart,
        "the actuator node",
    );
    let err = arm_refusal(&prefix, &["the actuator node did not"], t0);
    assert!(
        err.contains("arming refused") && err.contains("ESC of motor 1 lost"),
        "{err}"
    );
    run.finish().summary();
    std::fs::remove_dir_all(&dir).ok();
}

/// The sensors node never gets a usable AHRS (it listens for node 99, the plant's is 20): no
/// state estimate, and arming is refused as stale state once the ESCs report.
#[test]
fn arming_without_a_state_estimate_is_refused_as_stale() {
    let _one = serial();
    let t0 = Instant::now();
    let dir = scratch("arming-nostate");
    let (prefix, bus) = names("nostate");
    let cfg = dir.join("nostate.toml");
    std::fs::write(
        &cfg,
        format!(
            "[run]\nprefix = \"{prefix}\"\nauto_arm = false\n[run.sensor_reader]\nahrs_node_id = 99\n"
        ),
    )
    .unwrap();
    let run = start(&dir, &cfg, &bus, &["--duration", "120"]);
    let err = arm_refusal(&prefix, &["ESC of motor", "the actuator node did not"], t0);
    assert!(
        err.contains("arming refused") && err.contains("state estimate stale"),
        "{err}"
    );
    run.finish().summary();
    std::fs::remove_dir_all(&dir).ok();
}

fn thread_schedulers(pid: i32) -> Vec<(i32, i32, i32)> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(format!("/proc/{pid}/task"))
        .unwrap()
        .flatten()
    {
        let Ok(tid) = e.file_name().to_string_lossy().parse::<i32>() else {
            continue;
        };
        // SAFETY: plain syscalls on a thread id; `param` is written by the kernel.
        unsafe {
            let policy = libc::sched_getscheduler(tid);
            let mut param = libc::sched_param { sched_priority: 0 };
            if policy >= 0 && libc::sched_getparam(tid, &mut param) == 0 {
                out.push((tid, policy, param.sched_priority));
            }
        }
    }
    out
}

/// `[run.realtime.control] sched_fifo_priority = 10`: the control node's loop thread runs
/// under SCHED_FIFO 10 (read from the kernel while it runs), its start event says so, the
/// summary's `loops.control.realtime` says so, and the nodes without the key stay SCHED_OTHER.
/// The node's journal writer thread, which the loop thread starts, does not inherit the loop's
/// policy: it runs SCHED_OTHER at nice 10.
#[test]
fn realtime_priority_is_applied_to_the_control_loop() {
    let _one = serial();
    let dir = scratch("arming-rt");
    let (prefix, bus) = names("rt");
    let cfg = dir.join("rt.toml");
    std::fs::write(
        &cfg,
        format!(
            "[run]\nprefix = \"{prefix}\"\njournal = true\n[run.realtime.control]\nsched_fifo_priority = 10\n"
        ),
    )
    .unwrap();
    let s = observer(&prefix);
    let mut events = s.subscriber::<Event>(Stream::Events).unwrap();
    let run = start(&dir, &cfg, &bus, &["--duration", "120"]);
    let start = wait_event(
        &mut events,
        NodeId::Control,
        EventCode::NodeStart,
        "the control node's start",
    );
    assert!(start.contains("SCHED_FIFO 10"), "{start}");
    let control = node_pid("control", &prefix);
    let is_writer = |tid: i32| {
        std::fs::read_to_string(format!("/proc/{control}/task/{tid}/comm"))
            .is_ok_and(|c| c.trim() == "valhil-journal")
    };
    // SAFETY: getpriority(2) of one thread id; no memory involved.
    let nice_of = |tid: i32| unsafe { libc::getpriority(libc::PRIO_PROCESS, tid as libc::id_t) };
    // The writer thread names itself and lowers its own priority as it starts, which may be
    // after the start event was read (it was once, in the test command): wait for both.
    let mut threads = Vec::new();
    wait_for(
        "the control node's journal writer thread at nice 10",
        || {
            threads = thread_schedulers(control);
            threads
                .iter()
                .any(|&(tid, _, _)| is_writer(tid) && nice_of(tid) == 10)
        },
    );
    // The loop runs on the node's main thread (tid = pid).
    assert!(
        threads
            .iter()
            .any(|&(tid, p, prio)| tid == control && p == libc::SCHED_FIFO && prio == 10),
        "{threads:?}"
    );
    let writer: Vec<_> = threads
        .iter()
        .filter(|&&(tid, _, _)| is_writer(tid))
        .collect();
    assert_eq!(writer.len(), 1, "{threads:?}");
    let (wtid, wpolicy, _) = *writer[0];
    assert_eq!(
        wpolicy,
        libc::SCHED_OTHER,
        "the journal writer: {threads:?}"
    );
    assert_eq!(nice_of(wtid), 10, "the journal writer's nice value");
    let sensors = node_pid("sensors", &prefix);
    assert!(
        thread_schedulers(sensors)
            .iter()
            .all(|&(_, p, _)| p == libc::SCHED_OTHER),
        "the sensors node has no realtime key"
    );
    // Summaries carry the latest health: let every node publish one first.
    let mut health = s
        .subscriber::<valhil_core::ipc::samples::LoopHealth>(Stream::Health(NodeId::Control))
        .unwrap();
    let mut h = None;
    wait_for("the control loop's health", || {
        if let Ok(Some(x)) = health.latest() {
            h = Some(x);
        }
        h.is_some()
    });
    let h = h.unwrap();
    assert_eq!(
        (h.rt_policy, h.rt_priority),
        (libc::SCHED_FIFO, 10),
        "{h:?}"
    );
    let mut sensors_health = s
        .subscriber::<valhil_core::ipc::samples::LoopHealth>(Stream::Health(NodeId::Sensors))
        .unwrap();
    let mut hs = None;
    wait_for("the sensors loop's health", || {
        if let Ok(Some(x)) = sensors_health.latest() {
            hs = Some(x);
        }
        hs.is_some()
    });
    assert_eq!(hs.unwrap().rt_policy, libc::SCHED_OTHER);
    let (doc, log) = run.finish().summary_and_stderr();
    let rt = &doc["loops"]["control"]["realtime"];
    assert_eq!(rt["policy"], "SCHED_FIFO", "{doc}\n{log}");
    assert_eq!(rt["priority"], 10, "{doc}");
    assert_eq!(rt["mlockall"], false, "{doc}");
    assert!(!rt["affinity"].as_array().unwrap().is_empty(), "{doc}");
    assert_eq!(
        doc["loops"]["sensors"]["realtime"]["policy"], "SCHED_OTHER",
        "{doc}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// With CAP_SYS_NICE dropped (setpriv; this machine runs the tests as root) the kernel
/// refuses SCHED_FIFO: under `strict = true` the control node does not start, and the error
/// names the key, for the node alone and for the run that starts it.
#[test]
fn strict_realtime_refused_by_the_system_fails_the_start_naming_the_key() {
    let setpriv = ["/usr/bin/setpriv", "/bin/setpriv"]
        .into_iter()
        .find(|p| Path::new(p).exists())
        .expect("setpriv (util-linux) is needed to drop CAP_SYS_NICE");
    let no_nice = || {
        let mut c = Command::new(setpriv);
        c.args(["--inh-caps=-sys_nice", "--bounding-set=-sys_nice"])
            .arg(valhil_bin());
        c
    };
    let _one = serial();
    let dir = scratch("arming-strict");
    let (prefix, bus) = names("strict");
    let cfg = dir.join("strict.toml");
    std::fs::write(
        &cfg,
        format!(
            "[run]\nprefix = \"{prefix}\"\nbus = \"{bus}\"\n[run.realtime.control]\nsched_fifo_priority = 10\nstrict = true\n"
        ),
    )
    .unwrap();
    // The node alone.
    let out = no_nice()
        .args([
            "node",
            "control",
            "--prefix",
            &format!("{prefix}n"),
            "--config",
        ])
        .arg(&cfg)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "started anyway: {err}");
    assert!(
        err.contains("run.realtime.control") && err.contains("SCHED_FIFO priority 10"),
        "{err}"
    );
    // The run: its control node fails to start, so the whole run fails at start (every node
    // stopped and reaped) with the node-failure status and the key named.
    let mut run = Run::builder(&dir)
        .command(no_nice())
        .bus(&bus)
        .config(&cfg)
        .args(["--duration", "120"])
        .spawn();
    wait_for("the run to end", || run.ended());
    let done = run.wait();
    let (code, log) = (done.code, done.stderr);
    assert!(
        log.contains("run.realtime.control") && log.contains("the control node failed at start"),
        "{log}"
    );
    assert_eq!(
        code,
        Some(valhil_core::supervisor::exit_code::NODE_FAILURE),
        "{log}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// Flies up (at 2.5 kg: the default 3.37 kg has 0.1 % of thrust to spare and once, in a loaded
/// full suite, did not reach 1 m within the 90 s deadline), is disarmed above 1 m (the rotors
/// stop, it falls), and crashes. The plant
/// reports the crash with the touchdown speed and tilt (its event, which a node also prints on
/// the run's stderr). Returns the run (still going or not), the crash message from stderr,
/// the run's prefix and folder, and the observer's event subscriber.
fn crash_run(
    tag: &str,
    stop_on_crash: bool,
) -> (
    Run,
    String,
    String,
    PathBuf,
    (
        ServiceSet,
        valhil_core::ipc::services::SampleSubscriber<Event>,
    ),
) {
    let dir = scratch(&format!("arming-{tag}"));
    let (prefix, bus) = names(tag);
    let cfg = dir.join("crash.toml");
    std::fs::write(
        &cfg,
        format!(
            "[run]\nprefix = \"{prefix}\"\nauto_arm = true\npayload_kg = 0.5\nstop_on_crash = {stop_on_crash}\n"
        ),
    )
    .unwrap();
    let s = observer(&prefix);
    let events = s.subscriber::<Event>(Stream::Events).unwrap();
    let mut truth = s.subscriber::<PlantTruth>(Stream::Truth).unwrap();
    let mut run = start(&dir, &cfg, &bus, &["--duration", "300"]);
    let mut z = 0.0;
    wait_for("altitude above 1 m", || {
        let _ = truth.drain(|t| z = t.position_m[2]);
        z > 1.0
    });
    let out = operator("disarm", &prefix);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    wait_for("the crash report", || {
        run.log_has("plant crashed: touchdown")
    });
    let msg = run
        .text()
        .lines()
        .find(|l| l.contains("plant crashed: touchdown"))
        .unwrap()
        .to_string();
    (run, msg, prefix, dir, (s, events))
}

/// The number after `key` in `msg` (e.g. `touchdown 5.42 m/s`).
fn number_after(msg: &str, key: &str) -> f64 {
    let rest = &msg[msg.find(key).unwrap_or_else(|| panic!("`{key}` in {msg}")) + key.len()..];
    rest.split_whitespace()
        .next()
        .and_then(|w| w.parse().ok())
        .unwrap_or_else(|| panic!("a number after `{key}` in {msg}"))
}

/// `stop_on_crash = false`: the crash event comes while the run goes on (the plant keeps
/// publishing, crashed, on the ground), with a touchdown speed above the crash limit, and the
/// summary says crashed, on the ground.
#[test]
fn stop_on_crash_false_reports_the_crash_at_once_and_flies_on() {
    let _one = serial();
    let (mut run, msg, prefix, dir, (_s, mut events)) = crash_run("crashgo", false);
    let speed = number_after(&msg, "touchdown");
    let tilt = number_after(&msg, "tilt");
    assert!(speed > 2.0 && tilt >= 0.0, "{msg}");
    // The same on the event log, from the plant node, while the run goes on.
    let ev = wait_event(
        &mut events,
        NodeId::Plant,
        EventCode::Crash,
        "the crash event",
    );
    assert!(msg.ends_with(&ev), "{ev} / {msg}");
    // The run goes on: the plant keeps publishing, crashed and on the ground.
    let s = observer(&prefix);
    let mut truth = s.subscriber::<PlantTruth>(Stream::Truth).unwrap();
    let mut after = 0;
    wait_for("the plant after the crash", || {
        let _ = truth.drain(|t| {
            if t.crashed != 0 && t.position_m[2] == 0.0 {
                after += 1;
            }
        });
        after > 500
    });
    assert!(!run.ended(), "the run ended: {}", run.text());
    let (doc, log) = run.finish().summary_and_stderr();
    assert_eq!(doc["crashed"], true, "{doc}");
    assert_eq!(doc["final_altitude_m"], 0.0, "{doc}");
    assert!(!log.contains("ending the run (run.stop_on_crash"), "{log}");
    std::fs::remove_dir_all(&dir).ok();
}

/// `stop_on_crash = true`: the run ends by itself on the crash and says why.
#[test]
fn stop_on_crash_true_ends_the_run() {
    let _one = serial();
    let (mut run, msg, _prefix, dir, _events) = crash_run("crashstop", true);
    assert!(number_after(&msg, "touchdown") > 2.0, "{msg}");
    wait_for("the run to end", || run.ended());
    let (doc, log) = run.finish().summary_and_stderr();
    assert_eq!(doc["crashed"], true, "{doc}");
    assert!(
        log.contains("the plant crashed, ending the run (run.stop_on_crash = true)"),
        "{log}"
    );
    std::fs::remove_dir_all(&dir).ok();
}
