//! `run.schedule` and `run.trigger_timeout_s`, seen from outside the code that reads them: a
//! whole `valhil run` on the timer schedule (the triggered one, the bench default, is flown
//! by `hil_run.rs` and checked there), the loops observed in the
//! summary and on their `health/<node>` streams, and the deadline path of the triggered
//! schedule with the state producer killed. No test judges a time: counts and ratios of
//! counts only.

use valhil_core::ipc::samples::{Event, EventCode, LoopHealth, NodeId};
use valhil_core::ipc::services::{ServiceSet, Stream};
use valhil_tests::run::{Run, node_pid, scratch, serial, signal, wait_for, write_config};

fn own_bus(dir: &std::path::Path) -> String {
    format!(
        "shm:{}",
        dir.file_name().and_then(|n| n.to_str()).unwrap_or("sched")
    )
}

/// `run.schedule = "timer"` over the bench config: VAL at 3.37 kg flies the whole mission on
/// the timers and tracks; each loop says `timer` and ticks at its `run.rates.<node>_hz`
/// (control about as often as the plant, 1 kHz, the actuators about 0.4 times, 400 Hz), and
/// the whole path is measured on the timers too.
#[test]
fn the_timer_schedule_flies_the_mission_at_the_configured_rates() {
    let _one = serial();
    let dir = scratch("sched-timer");
    let cfg = write_config(
        &dir,
        "timer.toml",
        "[run]\nauto_arm = true\nschedule = \"timer\"\n[run.tic]\nports = [\"emulated\"]\n",
    );
    let out = Run::builder(&dir).bus(&own_bus(&dir)).config(&cfg).output();
    assert_eq!(out.code, Some(0), "{}", out.stderr);
    let doc = out.summary();
    assert_eq!(doc["reached_altitude"], true, "{doc}");
    assert_eq!(doc["tracks"], true, "{doc}");
    assert_eq!(doc["failsafes"], 0, "{doc}");
    let loops = &doc["loops"];
    for node in ["plant", "sensors", "control", "actuators"] {
        assert_eq!(loops[node]["schedule"], "timer", "{loops}");
    }
    let ticks = |n: &str| loops[n]["ticks"].as_f64().unwrap_or(0.0);
    let r = ticks("control") / ticks("plant");
    assert!(
        (r - 1.0).abs() < 0.1,
        "control / plant ticks {r:.3}: {loops}"
    );
    let r = ticks("actuators") / ticks("control");
    assert!(
        (r - 0.4).abs() < 0.05,
        "actuators / control ticks {r:.3}: {loops}"
    );
    assert!(
        doc["sensor_to_esc"]["samples"].as_u64().unwrap_or(0) > 1000,
        "{doc}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// With the state producer (the sensors node) killed mid-flight on the triggered schedule,
/// control runs on its deadline (`run.trigger_timeout_s`, seen as the period of its health
/// samples) and counts the misses, and the failsafe path trips as on the timer: the actuators'
/// watchdog sees no fresh command. The supervisor restarts the sensors node and the triggered
/// chain runs again.
#[test]
fn a_dead_state_producer_leaves_control_on_its_deadline_and_trips_the_failsafe() {
    let _one = serial();
    let dir = scratch("sched-dead");
    let prefix = valhil_tests::run::unique("schdead");
    let cfg = write_config(
        &dir,
        "dead.toml",
        &format!(
            "[run]\nprefix = \"{prefix}\"\nauto_arm = true\npayload_kg = 0.0\nschedule = \"triggered\"\n\
             trigger_timeout_s = 0.015\nrestart = \"on_failure\"\nrestart_delay_s = 1.0\nstop_on_crash = false\n\
             [run.tic]\nports = [\"emulated\"]\n"
        ),
    );
    let run = Run::builder(&dir)
        .args(["--duration", "40"])
        .bus(&own_bus(&dir))
        .config(&cfg)
        .spawn();
    let services = ServiceSet::builder()
        .prefix(&prefix)
        .node_name("sched-observer")
        .build()
        .unwrap();
    let mut events = services.subscriber::<Event>(Stream::Events).unwrap();
    let mut health = services
        .subscriber::<LoopHealth>(Stream::Health(NodeId::Control))
        .unwrap();
    let mut armed = false;
    wait_for("arming", || {
        let _ = events.drain(|e| armed |= e.code == EventCode::Armed.code());
        armed
    });
    let mut before = None;
    wait_for("control's health", || {
        let _ = health.drain(|h| before = Some(*h));
        before.is_some()
    });
    let before = before.unwrap();
    assert_eq!(before.schedule, 1, "triggered: {before:?}");
    assert_eq!(
        before.period_ns, 15_000_000,
        "the trigger timeout: {before:?}"
    );
    signal(node_pid("sensors", &prefix), libc::SIGKILL);
    let mut failsafe = None;
    let mut restarted = false;
    let mut misses = before.deadline_misses;
    wait_for(
        "failsafe, deadline ticks and the restarted sensors node",
        || {
            let _ = events.drain(|e| {
                if e.code == EventCode::Failsafe.code() && e.node_id() == NodeId::Actuators {
                    failsafe = Some(e.message().to_string());
                }
                if e.code == EventCode::NodeStart.code() && e.node_id() == NodeId::Sensors {
                    restarted = true;
                }
            });
            let _ = health.drain(|h| misses = misses.max(h.deadline_misses));
            failsafe.is_some() && restarted && misses > before.deadline_misses
        },
    );
    let reason = failsafe.unwrap();
    assert!(reason.contains("no fresh actuator command"), "{reason}");
    // Triggered again: between two health samples control ticks many times and misses no
    // deadline (it ticks on its triggers again).
    let mut prev: Option<LoopHealth> = None;
    let mut again = false;
    wait_for("control ticking on triggers again", || {
        let _ = health.drain(|h| {
            if let Some(p) = prev
                && h.deadline_misses == p.deadline_misses
                && h.ticks > p.ticks + 50
            {
                again = true;
            }
            prev = Some(*h);
        });
        again
    });
    let (doc, _log) = run.finish().summary_and_stderr();
    assert!(doc["failsafes"].as_u64().unwrap() >= 1, "{doc}");
    assert!(doc["restarts"].as_u64().unwrap() >= 1, "{doc}");
    assert!(
        doc["loops"]["control"]["misses"].as_u64().unwrap() > 0,
        "{doc}"
    );
    std::fs::remove_dir_all(&dir).ok();
}
