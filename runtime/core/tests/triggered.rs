//! The triggered schedule (`run.schedule = "triggered"`) and the provenance stamps of the
//! end-to-end path, seen from outside each node:
//!
//! - the sensors node, on a loopback bus fed by the plant node: triggered, it publishes once
//!   per new AHRS solution, and every estimate carries the bus stamp of the frame that
//!   completed that solution, unchanged (on the timer it publishes at every fresh tick);
//! - the control node in its own thread, over real iceoryx2 services: triggered, it ticks
//!   exactly once per new state sample (one command per state, each state's sequence once),
//!   and each command carries the state's stamp, sequence and source stamp unchanged.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use valhil_core::config::{Config, Schedule};
use valhil_core::ipc::samples::{ActuatorCommand, StateEstimate, now_ns};
use valhil_core::ipc::services::{ServiceSet, Stream};
use valhil_core::nodes::plant::{ArmBoards, PlantDevices, PlantNode};
use valhil_core::nodes::sensors::SensorsNode;
use valhil_core::nodes::{Node, NodeContext, NodeName, control};
use valhil_core::rtloop::Tick;
use valhil_drivers::can::loopback::{LoopbackBus, LoopbackParticipant};

struct NoArms;

impl ArmBoards for NoArms {
    fn serve(&mut self, _since_start_ns: u64) -> anyhow::Result<()> {
        Ok(())
    }
    fn arm_m(&self, _i: usize) -> Option<f64> {
        None
    }
}

fn tick_at(index: u64, now: u64, period_ns: u64, t0: u64) -> Tick {
    Tick {
        index,
        seq: index,
        deadline_ns: now,
        wake_ns: now,
        skipped: 0,
        period_ns,
        start_ns: t0,
    }
}

fn config(schedule: Schedule) -> Config {
    let mut cfg = Config::default();
    cfg.run.payload_kg = 0.0;
    cfg.run.schedule = schedule;
    cfg.validate().unwrap();
    cfg
}

/// The plant node (at rest) on a loopback bus, a triggered and a timer sensors node listening.
/// Triggered: one estimate per AHRS solution, stamped with the frame that completed it; the
/// timer node, ticked at every plant tick, publishes at every fresh tick, and its estimates
/// carry the same frame stamps (the provenance is the bus's, not the schedule's).
#[test]
fn sensors_publish_once_per_ahrs_solution_with_its_frame_stamp() {
    let cfg = config(Schedule::Triggered);
    let hub = LoopbackBus::new("triggered-sensors", 1 << 16);
    let mut plant: PlantNode<LoopbackParticipant, NoArms> = PlantNode::new(
        &cfg,
        PlantDevices {
            esc_bus: hub.participant(),
            sensor_bus: hub.participant(),
            arms: None,
            run_start_ns: None,
        },
    )
    .unwrap();
    let mut triggered = SensorsNode::new(&cfg, hub.participant()).unwrap();
    let mut timer = SensorsNode::new(&config(Schedule::Timer), hub.participant()).unwrap();
    let mut events = Vec::new();
    let period = 1_000_000;
    let t0 = 1_000_000_000;
    plant.start(t0, &mut events).unwrap();
    let (mut solutions, mut published, mut timer_published) = (0, 0, 0);
    let mut stamps = Vec::new();
    for k in 0..2000u64 {
        let now = t0 + k * period;
        let tick = tick_at(k, now, period, t0);
        plant.tick(&tick, Vec::new(), &mut events).unwrap();
        // Every frame of this plant tick, one wait each (a zero timeout polls once); the
        // plant sends far fewer than 64 frames a tick.
        let mut fired = None;
        for _ in 0..64 {
            if let Some(stamp) = triggered.wait_for_ahrs(Duration::ZERO).unwrap() {
                solutions += 1;
                fired = Some(stamp);
            }
        }
        let out = triggered.tick(&tick, (), &mut events).unwrap();
        if let Some(s) = out {
            published += 1;
            // The estimate goes back to the frame that completed this tick's solution.
            assert_eq!(Some(s.source_timestamp_ns), fired, "tick {k}");
            stamps.push(s.source_timestamp_ns);
        } else if fired.is_some() && published > 0 {
            panic!("tick {k}: a new AHRS solution and no estimate");
        }
        if let Some(s) = timer.tick(&tick, (), &mut events).unwrap() {
            timer_published += 1;
            assert!(
                stamps.last() == Some(&s.source_timestamp_ns),
                "tick {k}: the timer node's estimate goes back to the same frame"
            );
        }
    }
    // 2 s at 200 Hz: about 400 solutions; all but those before the GNSS was fresh published.
    assert!(solutions > 300, "{solutions} AHRS solutions");
    assert!(
        published <= solutions && published + 20 >= solutions,
        "{published} estimates of {solutions} solutions"
    );
    // On the timer: one estimate per fresh tick, about five per solution.
    assert!(
        timer_published > 4 * published,
        "timer {timer_published}, triggered {published}"
    );
    // Each estimate's source is a distinct frame, in the order they were sent.
    assert!(stamps.windows(2).all(|w| w[0] < w[1]), "{stamps:?}");
}

/// The control node in a thread of its own, triggered by `state` over iceoryx2: each state
/// published (the test waits for the command it causes before publishing the next) gives
/// exactly one command, which carries that state's stamp, sequence and source stamp (each a
/// fresh AHRS stamp: control refuses a state from a solution older than the sensors' AHRS
/// timeout). No tick runs on its deadline meanwhile (the trigger timeout is 1 s, and a tick
/// without a new state would find it stale and command nothing anyway). Every wait is
/// bounded: a node that stops commanding fails the test instead of hanging it.
#[test]
fn a_triggered_control_node_ticks_once_per_state_and_keeps_the_stamps() {
    let prefix = format!("trig-control-{}", std::process::id());
    let mut cfg = config(Schedule::Triggered);
    cfg.run.trigger_timeout_s = 1.0;
    let stop = Arc::new(AtomicBool::new(false));
    let services = ServiceSet::builder()
        .prefix(&prefix)
        .node_name("test-observer")
        .build()
        .unwrap();
    let mut state = services.publisher::<StateEstimate>(Stream::State).unwrap();
    let state_wake = services.waker(Stream::State).unwrap();
    let mut commands = services
        .subscriber::<ActuatorCommand>(Stream::Command)
        .unwrap();
    let command_wait = services.waiter(Stream::Command).unwrap();
    let node = {
        let (cfg, prefix, stop) = (cfg.clone(), prefix.clone(), stop.clone());
        std::thread::spawn(move || {
            let mut ctx = NodeContext::new(cfg, &prefix, NodeName::Control, stop).unwrap();
            valhil_core::nodes::run(&mut ctx, control::open)
        })
    };
    // The node's waiter exists once it has opened its ports: until then a wake reaches
    // nobody. Publish the first state again until its command arrives.
    let mut got: Vec<ActuatorCommand> = Vec::new();
    let mut sent: Vec<StateEstimate> = Vec::new();
    let mut tries = 0;
    let first = loop {
        tries += 1;
        assert!(
            tries <= 100,
            "no command for the first state in 100 tries of 200 ms"
        );
        let s = state
            .publish_stamped(StateEstimate {
                source_timestamp_ns: now_ns(),
                ..StateEstimate::default()
            })
            .unwrap();
        state_wake.wake().unwrap();
        if command_wait.wait(Duration::from_millis(200)).unwrap()
            && let Some(c) = commands.latest().unwrap()
        {
            break (s, c);
        }
        assert!(!node.is_finished(), "the control node ended early");
    };
    let _ = first;
    for k in 0..50u64 {
        let s = state
            .publish_stamped(StateEstimate {
                source_timestamp_ns: now_ns(),
                attitude_rad: [0.01 * k as f64, 0.0, 0.0],
                ..StateEstimate::default()
            })
            .unwrap();
        sent.push(s);
        state_wake.wake().unwrap();
        // Wait for this state's command (wakes for earlier ones are skipped).
        loop {
            assert!(
                command_wait.wait(Duration::from_secs(30)).unwrap(),
                "no command within 30 s of state {k}"
            );
            let _ = commands.drain(|c| got.push(*c));
            if got.last().is_some_and(|c| c.state_sequence == s.sequence) {
                break;
            }
        }
    }
    stop.store(true, Ordering::Release);
    node.join().unwrap().unwrap();
    let _ = commands.drain(|c| got.push(*c));
    // Exactly one command per state of the loop, in order, stamps unchanged.
    let after: Vec<&ActuatorCommand> = got
        .iter()
        .filter(|c| c.state_sequence >= sent[0].sequence)
        .collect();
    assert_eq!(after.len(), sent.len(), "one command per state");
    for (c, s) in after.iter().zip(&sent) {
        assert_eq!(c.state_sequence, s.sequence);
        assert_eq!(c.state_timestamp_ns, s.timestamp_ns);
        assert_eq!(c.source_timestamp_ns, s.source_timestamp_ns);
        assert!(c.timestamp_ns >= s.timestamp_ns && c.timestamp_ns <= now_ns());
    }
}
