//! `valhil run` end to end: every node its own process, samples over iceoryx2, DroneCAN on
//! the userspace shm bus, Tic boards on a pty. Bounds are generous; no test asserts a time.

use std::time::Duration;

use serde_json::Value;
use valhil_core::ipc::samples::{ActuatorCommand, Event, EventCode, NodeId};
use valhil_core::ipc::services::{ServiceSet, Stream};
use valhil_tests::run::{Run, node_pid, scratch, serial, signal, wait_for, write_config};

/// A shm CAN bus of this test's own: two simulated runs on one bus would drive each other's
/// ESCs (`valhil run` refuses to start when it sees another controller's commands).
fn own_bus(dir: &std::path::Path) -> String {
    format!(
        "shm:{}",
        dir.file_name().and_then(|n| n.to_str()).unwrap_or("e2e")
    )
}

fn run_json(args: &[&str], dir: &std::path::Path) -> Value {
    run_json_with_status(args, dir, valhil_core::supervisor::exit_code::OK)
}

/// Runs `valhil run` (with its logger) and asserts its exit status
/// (`valhil_core::supervisor::exit_code`) before reading its summary.
fn run_json_with_status(args: &[&str], dir: &std::path::Path, status: i32) -> Value {
    let out = Run::builder(dir)
        .with_logger()
        .args(args)
        .bus(&own_bus(dir))
        .output();
    assert_eq!(
        out.code,
        Some(status),
        "valhil run's exit status: {}",
        out.stderr
    );
    out.summary()
}

fn check_loops(doc: &Value) {
    for node in ["plant", "sensors", "control", "actuators"] {
        let l = &doc["loops"][node];
        assert!(
            l["ticks"].as_u64().unwrap_or(0) > 100,
            "{node} loop ran: {l}"
        );
        assert!(l["rate_hz"].as_f64().unwrap_or(0.0) > 0.0, "{node}: {l}");
        assert!(l.get("misses").is_some() && l.get("jitter_p99_us").is_some());
    }
}

/// The triggered chain, as `valhil run` flies it by default (the built-in `deploy/sim.toml`
/// sets `run.schedule = "triggered"`; the test below flies the whole mission on it): the
/// sensors, control and actuators loops say `triggered` and tick once per AHRS solution
/// (200 Hz, not their 1 kHz / 400 Hz timer rates): control as often as the sensors, the
/// actuators as often as control (within 2 %: deadline ticks at the start); the plant stays
/// on its timer. The whole path, sensor frame sent to ESC command frame sent, is measured.
fn check_triggered_chain(doc: &Value) {
    let loops = &doc["loops"];
    let l = |n: &str, k: &str| -> Value { loops[n][k].clone() };
    for node in ["sensors", "control", "actuators"] {
        assert_eq!(l(node, "schedule"), "triggered", "{loops}");
    }
    assert_eq!(l("plant", "schedule"), "timer", "{loops}");
    let ticks = |n: &str| l(n, "ticks").as_f64().unwrap_or(0.0);
    // Not on their timers: the plant ticks at up to 1 kHz (fewer when its loop skips late
    // slots), the AHRS sends at 200 Hz.
    for node in ["sensors", "control", "actuators"] {
        let r = ticks(node) / ticks("plant");
        assert!(r < 0.4, "{node}: {r:.3} of the plant's ticks: {loops}");
    }
    let (s, c, a) = (ticks("sensors"), ticks("control"), ticks("actuators"));
    assert!(
        (c / s - 1.0).abs() < 0.02 && (a / c - 1.0).abs() < 0.02,
        "{loops}"
    );
    let e2e = &doc["sensor_to_esc"];
    let frames = e2e["samples"].as_f64().unwrap_or(0.0);
    assert!(
        frames > 0.8 * c,
        "{frames} sensor frames measured of {c} control ticks: {e2e}"
    );
    assert!(e2e["median_us"].as_f64().unwrap() > 0.0, "{e2e}");
}

/// The paper's headline, flown for real: VAL at 3.37 kg takes off and tracks the path, on
/// the triggered schedule of the built-in bench config.
#[test]
fn val_at_3_37_kg_reaches_altitude_and_tracks_over_shm() {
    let _one = serial();
    let dir = scratch("e2e-val");
    let doc = run_json(&[], &dir);
    assert_eq!(doc["airframe"], "val");
    assert!((doc["mass_kg"].as_f64().unwrap() - 3.37).abs() < 1e-9);
    assert_eq!(doc["reached_altitude"], true, "{doc}");
    assert_eq!(doc["tracks"], true, "{doc}");
    assert_eq!(doc["failsafes"], 0, "{doc}");
    assert_eq!(doc["crashed"], false, "{doc}");
    assert!(
        doc["can_bus_load_pct"].as_f64().unwrap() > 1.0,
        "DroneCAN traffic was seen: {doc}"
    );
    assert_eq!(doc["lost_samples"], 0, "{doc}");
    check_loops(&doc);
    check_triggered_chain(&doc);
    check_candump(&doc, &dir);
    std::fs::remove_dir_all(&dir).ok();
}

/// The run's CAN log: a candump file of every frame the supervisor saw, each line readable
/// (by our parser, which refuses anything canplayer would not take), with the ESC commands,
/// the ESC status and the NodeStatus of the DroneCAN nodes in it.
fn check_candump(doc: &Value, dir: &std::path::Path) {
    use valhil_drivers::can::candump::read_log;
    let path = doc["candump"]
        .as_str()
        .unwrap_or_else(|| panic!("no candump in the summary: {doc}"));
    // Absolute, in the run's working directory (as getcwd(3) names it: symlinks resolved).
    let cwd = dir.canonicalize().expect("the run's directory");
    assert!(
        std::path::Path::new(path).is_absolute() && std::path::Path::new(path).starts_with(&cwd),
        "{path} is not absolute under {}",
        cwd.display()
    );
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("reading {path}: {e}"));
    let lines = read_log(text.as_bytes()).unwrap_or_else(|e| panic!("{path}: {e}"));
    assert_eq!(
        lines.len() as u64,
        doc["candump_lines"].as_u64().unwrap(),
        "{doc}"
    );
    // Every frame seen is logged (none lost to the watcher's receive buffer).
    assert_eq!(doc["can_overruns"], 0, "{doc}");
    assert_eq!(
        lines.len() as u64,
        doc["can_frames"].as_u64().unwrap(),
        "{doc}"
    );
    // shm:<name> logs as interface <name>, cut to an interface name's 15 characters.
    let iface = valhil_core::supervisor::canlog::candump_iface(doc["bus"].as_str().unwrap());
    assert!(iface.len() <= 15 && doc["bus"].as_str().unwrap().contains(&iface));
    assert!(lines.iter().all(|l| l.iface == iface), "{iface}");
    // DroneCAN message type ids (bits 8..23 of a message frame's id).
    let types: std::collections::HashSet<u32> = lines
        .iter()
        .filter(|l| l.frame.id() & 0x80 == 0)
        .map(|l| (l.frame.id() >> 8) & 0xFFFF)
        .collect();
    for (id, what) in [
        (341, "uavcan.protocol.NodeStatus"),
        (1031, "uavcan.equipment.esc.RPMCommand"),
        (1034, "uavcan.equipment.esc.Status"),
    ] {
        assert!(types.contains(&id), "{what} ({id}) in {path}: {types:?}");
    }
    // Wall-clock stamps of this run: within the run's duration of each other.
    let (first, last) = lines.iter().fold((u64::MAX, 0), |(a, b), l| {
        (a.min(l.timestamp_us), b.max(l.timestamp_us))
    });
    let span_s = (last - first) as f64 / 1e6;
    let duration_s = doc["duration_s"].as_f64().unwrap();
    assert!(
        span_s > 0.5 * duration_s && span_s < duration_s + 1.0,
        "log spans {span_s} s of a {duration_s} s run"
    );
}

/// ...and the standard airframe at the same mass does not.
#[test]
fn standard_at_3_37_kg_does_not_track() {
    let _one = serial();
    let dir = scratch("e2e-std");
    // It loses the path, and at 3.37 kg it falls: the run ends on the crash with status 5.
    let doc = run_json_with_status(
        &["--airframe", "standard"],
        &dir,
        valhil_core::supervisor::exit_code::CRASH,
    );
    assert_eq!(doc["airframe"], "standard");
    assert_eq!(doc["tracks"], false, "{doc}");
    assert_eq!(doc["crashed"], true, "{doc}");
    check_loops(&doc);
    std::fs::remove_dir_all(&dir).ok();
}

/// kill -9 the control node mid-run: the actuators enter failsafe (seen in the event log),
/// the supervisor restarts the node, and it rejoins (commands flow again).
#[test]
fn killed_control_node_trips_failsafe_and_rejoins() {
    let _one = serial();
    let dir = scratch("e2e-kill");
    let prefix = valhil_tests::run::unique("kill");
    let cfg = write_config(
        &dir,
        "kill.toml",
        &format!(
            "[run]\nprefix = \"{prefix}\"\nauto_arm = true\npayload_kg = 0.0\nrestart = \"on_failure\"\nstop_on_crash = false\n[run.tic]\nports = [\"emulated\"]\n"
        ),
    );
    let run = Run::builder(&dir)
        .with_logger()
        .args(["--duration", "40"])
        .bus(&own_bus(&dir))
        .config(&cfg)
        .spawn();
    let services = ServiceSet::builder()
        .prefix(&prefix)
        .node_name("e2e-observer")
        .build()
        .unwrap();
    let mut events = services.subscriber::<Event>(Stream::Events).unwrap();
    let mut commands = services
        .subscriber::<ActuatorCommand>(Stream::Command)
        .unwrap();
    // Armed and commands flowing.
    let mut armed = false;
    wait_for("arming", || {
        let _ = events.drain(|e| armed |= e.code == EventCode::Armed.code());
        armed
    });
    let mut n = 0;
    wait_for("commands", || {
        let _ = commands.drain(|_| n += 1);
        n > 100
    });
    signal(node_pid("control", &prefix), libc::SIGKILL);
    let mut failsafe = None;
    let mut restarted = false;
    wait_for("failsafe and the restarted node", || {
        let _ = events.drain(|e| {
            if e.code == EventCode::Failsafe.code() && e.node_id() == NodeId::Actuators {
                failsafe = Some(e.message().to_string());
            }
            if e.code == EventCode::NodeStart.code() && e.node_id() == NodeId::Control {
                restarted = true;
            }
        });
        failsafe.is_some() && restarted
    });
    let reason = failsafe.unwrap();
    assert!(reason.contains("no fresh actuator command"), "{reason}");
    // The new control node publishes commands again.
    let mut after = 0;
    wait_for("commands from the restarted node", || {
        let _ = commands.drain(|_| after += 1);
        after > 100
    });
    // Stop the run and read its summary.
    let (doc, log) = run.finish().summary_and_stderr();
    assert!(doc["failsafes"].as_u64().unwrap() >= 1, "{doc}");
    assert!(doc["restarts"].as_u64().unwrap() >= 1, "{doc}");
    assert!(log.contains("the control node exited"), "{log}");
    std::fs::remove_dir_all(&dir).ok();
}

/// Two controllers on one bus would drive each other's ESCs: a run refuses to start on a bus
/// where another controller is already sending ESC commands, and says which bus.
#[test]
fn run_refuses_a_bus_another_controller_commands() {
    use valhil_drivers::can::{BusOptions, CanBus, CanFrame, open_bus};
    let _one = serial();
    let dir = scratch("e2e-busy");
    let bus = own_bus(&dir);
    let mut other = open_bus(&bus, &BusOptions::default()).expect("open the shm bus");
    // esc.RPMCommand (1031) from node 77, a single-frame transfer (tail byte: start, end).
    let cmd = CanFrame::new((8 << 24) | (1031 << 8) | 77, &[0, 0, 0xC0]).unwrap();
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let flag = stop.clone();
    let sender = std::thread::spawn(move || {
        while !flag.load(std::sync::atomic::Ordering::Relaxed) {
            let _ = other.send(&cmd);
            std::thread::sleep(Duration::from_millis(2));
        }
    });
    let out = Run::builder(&dir)
        .without_json()
        .args(["--duration", "5"])
        .bus(&bus)
        .output();
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    sender.join().unwrap();
    let stderr = &out.stderr;
    assert_ne!(out.code, Some(0), "the run started anyway: {stderr}");
    assert!(
        stderr.contains("another controller") && stderr.contains(&bus),
        "{stderr}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// `run.rates.<node>_hz` sets each loop's rate on the timer schedule, seen from outside in the
/// summary: with the plant at 500 Hz, the sensors at 250 Hz and the actuators at 100 Hz, their
/// tick counts stand to the control loop's (1 kHz, the default) as about 1/2, 1/4 and 1/10,
/// where with the keys ignored they would stand at 1, 1 and 0.4 (the defaults). Each ratio is
/// judged closer to the configured one than to the default's, on a log scale (below their
/// geometric mean), and above half the configured one. Not within a fixed 20 %: on a starved
/// host (seen twice in the test command on the 2-vCPU EPYC VM: control lost 36 % of its
/// ticks, the plant 28 %, the actuators 5 %) the fastest loop skips the most slots, which
/// moves every ratio up; no timing is judged.
#[test]
fn rate_keys_set_each_loops_rate() {
    let _one = serial();
    let dir = scratch("e2e-rates");
    let prefix = valhil_tests::run::unique("rates");
    let cfg = write_config(
        &dir,
        "rates.toml",
        &format!(
            "[run]\nprefix = \"{prefix}\"\nauto_arm = false\nschedule = \"timer\"\n\
             [run.rates]\nplant_hz = 500.0\nsensors_hz = 250.0\nactuators_hz = 100.0\n"
        ),
    );
    let out = Run::builder(&dir)
        .args(["--duration", "6"])
        .bus(&own_bus(&dir))
        .config(&cfg)
        .output();
    assert_eq!(out.code, Some(0), "{}", out.stderr);
    let doc = out.summary();
    let ticks = |n: &str| doc["loops"][n]["ticks"].as_u64().unwrap_or(0) as f64;
    let control = ticks("control");
    assert!(control > 1000.0, "control ticked: {}", doc["loops"]);
    for (node, want, ignored) in [
        ("plant", 0.5, 1.0),
        ("sensors", 0.25, 1.0),
        ("actuators", 0.1, 0.4),
    ] {
        let ratio = ticks(node) / control;
        let boundary = f64::sqrt(want * ignored);
        assert!(
            ratio > want / 2.0 && ratio < boundary,
            "{node}: {} ticks, {ratio:.3} of control's {control} (want {want}, below {boundary:.3}; \
             {ignored} if the key were ignored): {}",
            ticks(node),
            doc["loops"]
        );
    }
}
