//! The four nodes of a HIL run composed in one thread, in lockstep, with no process and no
//! iceoryx2: plant -> bus -> sensors -> control -> actuators -> bus -> plant, each node
//! ticked at its configured rate on one simulated clock, the streams replaced by in-memory
//! mailboxes, the CAN bus by an in-process loopback hub and the Tic boards by ideal arms. The
//! node code is the code the processes run (`valhil node <name>`); only the transports
//! differ. This is the foundation deterministic replay stands on.

use std::cell::Cell;
use std::rc::Rc;

use valhil_core::config::Config;
use valhil_core::ipc::samples::{
    ActuatorFeedback, EventCode, EventLevel, OperatorCommand, PhaseCode, PlantTruth, Sample,
    StateEstimate,
};
use valhil_core::nodes::actuators::safety::TIC_OPERATION_NORMAL;
use valhil_core::nodes::actuators::tic::{TicLink, TicSnapshot};
use valhil_core::nodes::actuators::{ActuatorsDevices, ActuatorsInput, ActuatorsNode};
use valhil_core::nodes::control::{ControlIdentity, ControlInput, ControlNode, ControlOutput};
use valhil_core::nodes::plant::{ArmBoards, PlantDevices, PlantNode};
use valhil_core::nodes::sensors::SensorsNode;
use valhil_core::nodes::{NODES, Node, NodeName};
use valhil_core::rtloop::Tick;
use valhil_core::supervision::CommandGuard;
use valhil_drivers::can::loopback::{LoopbackBus, LoopbackParticipant};

/// A stream in memory: the newest sample, stamped with the publisher's sequence and the
/// simulated time, as a `SampleSubscriber` sees it (`latest`: new since the last read;
/// `last`: the newest ever).
struct Mailbox<T: Sample> {
    newest: Option<T>,
    fresh: bool,
    next_sequence: u64,
}

impl<T: Sample> Mailbox<T> {
    fn new() -> Self {
        Self {
            newest: None,
            fresh: false,
            next_sequence: 0,
        }
    }

    fn publish(&mut self, mut sample: T, now_ns: u64) {
        sample.stamp(self.next_sequence, now_ns);
        self.next_sequence += 1;
        self.newest = Some(sample);
        self.fresh = true;
    }

    fn latest(&mut self) -> Option<T> {
        std::mem::take(&mut self.fresh)
            .then_some(self.newest)
            .flatten()
    }

    fn last(&self) -> Option<T> {
        self.newest
    }
}

/// Ideal arms: the actuators' targets are where the plant's arms are, at once.
#[derive(Clone)]
struct IdealArms(Rc<Cell<[f64; 4]>>);

impl TicLink for IdealArms {
    fn snapshot(&self) -> TicSnapshot {
        TicSnapshot {
            targets_m: self.0.get(),
            measured_m: self.0.get(),
            operation_state: [TIC_OPERATION_NORMAL; 4],
            ..TicSnapshot::default()
        }
    }

    fn set_targets_m(&mut self, targets_m: [f64; 4]) {
        self.0.set(targets_m);
    }
}

impl ArmBoards for IdealArms {
    fn serve(&mut self, _since_start_ns: u64) -> anyhow::Result<()> {
        Ok(())
    }

    fn arm_m(&self, i: usize) -> Option<f64> {
        self.0.get().get(i).copied()
    }
}

/// One node's place on the shared clock.
struct Schedule {
    period_ns: u64,
    index: u64,
    start_ns: u64,
}

impl Schedule {
    fn new(rate_hz: f64, start_ns: u64) -> Self {
        Self {
            period_ns: (1e9 / rate_hz).round() as u64,
            index: 0,
            start_ns,
        }
    }

    fn next_ns(&self) -> u64 {
        self.start_ns + self.index * self.period_ns
    }

    /// The tick due at `now_ns`, if this node has one.
    fn due(&mut self, now_ns: u64) -> Option<Tick> {
        (self.next_ns() == now_ns).then(|| {
            let t = Tick {
                index: self.index,
                seq: self.index,
                deadline_ns: now_ns,
                wake_ns: now_ns,
                skipped: 0,
                period_ns: self.period_ns,
                start_ns: self.start_ns,
            };
            self.index += 1;
            t
        })
    }
}

/// What a flight in lockstep showed.
#[derive(Debug, Default)]
struct Flight {
    ticks: [u64; 4],
    armed_at_s: Option<f64>,
    reached_at_s: Option<f64>,
    done_at_s: Option<f64>,
    max_alt_dev_after_reach_m: f64,
    max_altitude_m: f64,
    crashed: bool,
    failsafes: u32,
    events: Vec<(EventLevel, EventCode, String)>,
}

/// Flies `cfg` for at most `max_s` simulated seconds, or until the mission is done.
fn fly(cfg: &Config, max_s: f64) -> Flight {
    let hub = LoopbackBus::new("lockstep", 4096);
    let neutral = cfg.plant.arms.nominal_m();
    let arms = IdealArms(Rc::new(Cell::new([neutral; 4])));
    let mut plant = PlantNode::new(
        cfg,
        PlantDevices {
            esc_bus: hub.participant(),
            sensor_bus: hub.participant(),
            arms: Some(arms.clone()),
            run_start_ns: None,
        },
    )
    .unwrap();
    let mut sensors: SensorsNode<LoopbackParticipant> =
        SensorsNode::new(cfg, hub.participant()).unwrap();
    let mut control = ControlNode::new(cfg, ControlIdentity::default()).unwrap();
    let mut actuators = ActuatorsNode::new(
        cfg,
        ActuatorsDevices {
            bus: hub.participant(),
            tics: arms,
            guard: CommandGuard::new(None),
        },
    )
    .unwrap();

    let mut truth: Mailbox<PlantTruth> = Mailbox::new();
    let mut state: Mailbox<StateEstimate> = Mailbox::new();
    let mut command = Mailbox::new();
    let mut setpoint = Mailbox::new();
    let mut feedback: Mailbox<ActuatorFeedback> = Mailbox::new();
    // State has two readers (control and actuators): one mailbox each.
    let mut state_for_actuators: Mailbox<StateEstimate> = Mailbox::new();

    let t0 = 1_000_000_000u64;
    let mut schedules = NODES.map(|n| Schedule::new(cfg.run.rates.hz(n.name), t0));
    let mut f = Flight::default();
    let ev = &mut f.events;
    plant.start(t0, ev).unwrap();
    sensors.start(t0, ev).unwrap();
    control.start(t0, ev).unwrap();
    actuators.start(t0, ev).unwrap();
    let end_ns = t0 + (max_s * 1e9) as u64;
    let mut now = t0;
    while now <= end_ns && f.done_at_s.is_none() {
        let t_s = (now - t0) as f64 * 1e-9;
        // In data-path order, each node whose tick falls on `now`.
        for (i, spec) in NODES.iter().enumerate() {
            let Some(tick) = schedules[i].due(now) else {
                continue;
            };
            f.ticks[i] += 1;
            match spec.name {
                NodeName::Plant => {
                    let out = plant.tick(&tick, Vec::new(), &mut f.events).unwrap();
                    truth.publish(out, now);
                }
                NodeName::Sensors => {
                    if let Some(s) = sensors.tick(&tick, (), &mut f.events).unwrap() {
                        state.publish(s, now);
                        state_for_actuators.publish(s, now);
                    }
                }
                NodeName::Control => {
                    let input = ControlInput {
                        state: state.latest(),
                        feedback: feedback.latest(),
                        param: None,
                    };
                    if let Some(ControlOutput {
                        command: c,
                        setpoint: sp,
                    }) = control.tick(&tick, input, &mut f.events).unwrap()
                    {
                        command.publish(c, now);
                        setpoint.publish(sp, now);
                    }
                }
                NodeName::Actuators => {
                    let input = ActuatorsInput {
                        operator: Vec::<OperatorCommand>::new(),
                        command: command.last(),
                        state: state_for_actuators.latest(),
                        param: None,
                    };
                    let out = actuators.tick(&tick, input, &mut f.events).unwrap();
                    if out.armed != 0 && f.armed_at_s.is_none() {
                        f.armed_at_s = Some(t_s);
                    }
                    f.failsafes = out.failsafe_count;
                    feedback.publish(out, now);
                }
            }
        }
        if let (Some(tr), Some(sp)) = (truth.last(), setpoint.last()) {
            let z = tr.position_m[2];
            f.max_altitude_m = f.max_altitude_m.max(z);
            f.crashed |= tr.crashed != 0;
            if sp.reached_altitude != 0 {
                f.reached_at_s.get_or_insert(t_s);
                let dev = (z - cfg.mission.altitude_m).abs();
                f.max_alt_dev_after_reach_m = f.max_alt_dev_after_reach_m.max(dev);
            }
            if sp.phase == PhaseCode::Done.code() {
                f.done_at_s = Some(t_s);
            }
        }
        now = schedules.iter().map(Schedule::next_ns).min().unwrap();
    }
    let ev = &mut f.events;
    plant.stop(now, ev).unwrap();
    sensors.stop(now, ev).unwrap();
    control.stop(now, ev).unwrap();
    actuators.stop(now, ev).unwrap();
    f
}

/// A short hover of the empty vehicle (2 kg; the default 3.37 kg is 1 ‰ below what the
/// rotors lift at `w_max` and climbs at a few mm/s): auto-arm, climb to 2 m, hold over the start for 2 s. The vehicle arms,
/// reaches the altitude, holds it within the mission criteria (`criteria.max_alt_dev_m`)
/// from the moment it counts as reached to the end of the hold, and neither crashes nor
/// fails safe; each node ran at its own rate on the shared clock.
#[test]
fn plant_sensors_control_actuators_hover_in_lockstep() {
    let mut cfg = Config::default();
    cfg.run.auto_arm = true;
    cfg.run.payload_kg = 0.0;
    cfg.mission.altitude_m = 2.0;
    cfg.mission.waypoints_m = vec![[0.0, 0.0]];
    cfg.mission.hold_s = 2.0;
    cfg.validate().unwrap();
    let f = fly(&cfg, 20.0);
    let summary = format!("{f:?}");
    assert!(f.armed_at_s.is_some_and(|t| t < 1.0), "{summary}");
    assert_eq!(
        f.events.iter().filter(|e| e.1 == EventCode::Armed).count(),
        1,
        "{summary}"
    );
    let reached = f.reached_at_s.expect("altitude never reached");
    let done = f.done_at_s.expect("mission never done");
    // The hold (the path is a single point) takes `hold_s`, to a control period.
    assert!(
        (done - reached - cfg.mission.hold_s).abs() < 2e-3,
        "{summary}"
    );
    assert!(
        f.max_alt_dev_after_reach_m <= cfg.criteria.max_alt_dev_m,
        "{summary}"
    );
    assert!(f.max_altitude_m > 0.9 * cfg.mission.altitude_m, "{summary}");
    assert!(!f.crashed, "{summary}");
    assert_eq!(f.failsafes, 0, "{summary}");
    // 1 kHz, 1 kHz, 1 kHz and 400 Hz on one clock.
    let [p, s, c, a] = f.ticks;
    assert_eq!((p, s, c), (p, p, p));
    assert_eq!(a, (p - 1) * 2 / 5 + 1, "{:?}", f.ticks);
}

/// Lockstep is deterministic: two flights of the same config agree to the bit.
#[test]
fn lockstep_flights_repeat_exactly() {
    let mut cfg = Config::default();
    cfg.run.auto_arm = true;
    cfg.run.payload_kg = 0.0;
    cfg.mission.altitude_m = 1.0;
    cfg.mission.waypoints_m = vec![[0.0, 0.0]];
    cfg.mission.hold_s = 0.5;
    let a = fly(&cfg, 1.5);
    let b = fly(&cfg, 1.5);
    assert_eq!(a.ticks, b.ticks);
    assert_eq!(a.max_altitude_m.to_bits(), b.max_altitude_m.to_bits());
    assert_eq!(a.armed_at_s, b.armed_at_s);
    assert!(a.max_altitude_m > 0.1, "{a:?}");
}
