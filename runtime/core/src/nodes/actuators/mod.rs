//! The actuators node: arming, the command watchdog and failsafe ([`safety`]), the DroneCAN
//! ESC commands on the bus and the arm targets of the Tic boards ([`tic`]), and the
//! `feedback` of what the devices report.

pub mod safety;
pub mod tic;

use anyhow::Result;
use valhil_drivers::can::CanBus;
use valhil_drivers::esc::EscDriver;
use valhil_plant::params::Airframe;

use crate::config::Config;
use crate::config::Schedule;
use crate::ipc::samples::{
    ActuatorCommand, ActuatorFeedback, EventCode, EventLevel, FailsafeBit, OperatorCode,
    OperatorCommand, ParamChange, StateEstimate,
};
use crate::ipc::services::{SamplePublisher, SampleSubscriber, Stream, StreamWaiter};
use crate::journal::{ActuatorsRecord, JournalWriter};
use crate::nodes::tape::{Tape, TapedBus, TapedTics};
use crate::nodes::{
    EventSink, Node, NodeContext, NodeName, Ports, ProcessBus, STATE_STALE_NS,
    max_liftable_mass_kg, run_mass_kg, schedule_of,
};
use crate::rtloop::{Tick, Wake};
use crate::supervision::CommandGuard;
use safety::{FailsafeReason, PreArm, Safety, SafetyEvent, SafetyState, pre_arm_check};
use tic::{TIC_FAILURES_FOR_FAULT, TicLink, TicThread};

/// ESCs get this long after the start to report before a missing status counts as lost (ns).
pub const ESC_GRACE_NS: u64 = 1_000_000_000;

/// The oldest operator arm request the actuators act on (ns, by its `timestamp_ns` on
/// CLOCK_MONOTONIC): `valhil arm` sends its request again every 200 ms until it is confirmed,
/// so a request older than this was queued while nobody could act on it.
pub const OPERATOR_ARM_MAX_AGE_NS: u64 = 1_000_000_000;

/// Refused foreign commands are reported at most this often (ns).
const FOREIGN_REPORT_NS: u64 = 1_000_000_000;

/// What the actuators node is built with.
pub struct ActuatorsDevices<B, T> {
    /// Its participant on the bus (the ESCs).
    pub bus: B,
    /// The Tic boards of the arms.
    pub tics: T,
    /// Which commands may reach the ESCs (see [`crate::supervision`]).
    pub guard: CommandGuard,
}

/// What one actuators tick reads.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ActuatorsInput {
    /// The operator's commands that arrived since the last tick, oldest first.
    pub operator: Vec<OperatorCommand>,
    /// The newest actuator command ever received, however old (the safety state machine
    /// decides whether it may pass).
    pub command: Option<ActuatorCommand>,
    /// The newest state estimate that arrived since the last tick (for the pre-arm check).
    pub state: Option<StateEstimate>,
    /// From `params`: the oldest live parameter change not read yet (one per tick); the node
    /// applies its own keys (`run.watchdog_timeout_s`) and ignores the control node's.
    pub param: Option<ParamChange>,
}

/// Arming, watchdog and failsafe between the commands and the devices.
pub struct ActuatorsNode<B: CanBus, T: TicLink> {
    /// The run's config with the live changes applied so far.
    cfg: Config,
    esc: EscDriver<B>,
    tics: T,
    guard: CommandGuard,
    safety: Safety,
    neutral_m: f64,
    mass_kg: f64,
    max_liftable_kg: f64,
    /// The oldest AHRS solution a state may come from at arming
    /// (`run.sensor_reader.ahrs_timeout_ms`, the bound the control node flies with).
    attitude_limit_ns: u64,
    w_max_rad_s: f64,
    val: bool,
    start_ns: u64,
    last_seq: Option<u64>,
    /// Auto-arm is a standing request, granted at the first tick the pre-arm check passes (the
    /// ESCs need a moment to report); an operator's request is checked at its tick only.
    auto_arm_pending: bool,
    last_refusal: Option<u32>,
    last_state: Option<StateEstimate>,
    last_foreign_report_ns: Option<u64>,
}

impl<B: CanBus, T: TicLink> ActuatorsNode<B, T> {
    /// The safety state machine (for tests and inspection).
    pub fn safety(&self) -> &Safety {
        &self.safety
    }

    /// The ESC driver (for tests and inspection).
    pub fn esc(&self) -> &EscDriver<B> {
        &self.esc
    }

    /// The config the node runs with: the run's, with the live changes it applied.
    pub fn config(&self) -> &Config {
        &self.cfg
    }

    /// Applies a live parameter change of this node (the watchdog) at `tick`, with an event
    /// naming the old and the new value; the control node's keys are not this node's to
    /// apply or refuse.
    fn apply_param(&mut self, tick: &Tick, p: &ParamChange, events: &mut dyn EventSink) {
        let key = p.key();
        if crate::params::node_of(&self.cfg, key).is_ok_and(|n| n != NodeName::Actuators) {
            return;
        }
        let old = crate::params::get(&self.cfg, key);
        match (old, crate::params::set(&self.cfg, key, p.value)) {
            (Ok(old), Ok(new)) => {
                self.safety
                    .set_watchdog_ns((new.run.watchdog_timeout_s * 1e9) as u64);
                self.cfg = new;
                events.event(
                    EventLevel::Info,
                    EventCode::Param,
                    &format!("param {key}: {old} -> {} at tick {}", p.value, tick.index),
                );
            }
            (Err(e), _) | (_, Err(e)) => events.event(
                EventLevel::Error,
                EventCode::Param,
                &format!("param {key} = {} refused: {e}", p.value),
            ),
        }
    }
}

impl<B: CanBus, T: TicLink> Node for ActuatorsNode<B, T> {
    const NAME: NodeName = NodeName::Actuators;
    type Devices = ActuatorsDevices<B, T>;
    type Input = ActuatorsInput;
    type Output = ActuatorFeedback;

    fn new(cfg: &Config, devices: ActuatorsDevices<B, T>) -> Result<Self> {
        let neutral_m = cfg.plant.arms.nominal_m();
        let watchdog_ns = (cfg.run.watchdog_timeout_s * 1e9) as u64;
        Ok(Self {
            cfg: cfg.clone(),
            esc: EscDriver::new(devices.bus, cfg.run.esc.clone())?,
            tics: devices.tics,
            guard: devices.guard,
            safety: Safety::new(watchdog_ns, neutral_m)
                .with_max_rotor_speed(cfg.plant.omega_max_rad_s),
            neutral_m,
            mass_kg: run_mass_kg(cfg),
            max_liftable_kg: max_liftable_mass_kg(&cfg.plant),
            attitude_limit_ns: (cfg.run.sensor_reader.ahrs_timeout_ms * 1e6) as u64,
            w_max_rad_s: cfg.plant.omega_max_rad_s,
            val: cfg.run.airframe == Airframe::Val,
            start_ns: 0,
            last_seq: None,
            auto_arm_pending: cfg.run.auto_arm,
            last_refusal: None,
            last_state: None,
            last_foreign_report_ns: None,
        })
    }

    fn start(&mut self, now_ns: u64, _: &mut dyn EventSink) -> Result<()> {
        self.start_ns = now_ns;
        Ok(())
    }

    fn tick(
        &mut self,
        tick: &Tick,
        input: ActuatorsInput,
        events: &mut dyn EventSink,
    ) -> Result<ActuatorFeedback> {
        let now = tick.wake_ns;
        if let Some(p) = &input.param {
            self.apply_param(tick, p, events);
        }
        if let Some(msg) = self.tics.take_report() {
            events.event(
                EventLevel::Info,
                EventCode::NodeStart,
                &format!("actuators Tic thread: {msg}"),
            );
        }
        // The operator's requests in the order they were sent: the last one wins, so an arm
        // followed by a disarm within one tick leaves the vehicle disarmed. A disarm always
        // acts; an arm request older than OPERATOR_ARM_MAX_AGE_NS (queued while this node was
        // stopped, say) is refused, with the reason: arming is asked for now, not replayed.
        let mut operator_arm = false;
        for op in &input.operator {
            match op.kind() {
                Some(OperatorCode::Arm) => {
                    let age_ns = now.saturating_sub(op.timestamp_ns);
                    if age_ns > OPERATOR_ARM_MAX_AGE_NS {
                        operator_arm = false;
                        events.event(
                            EventLevel::Warn,
                            EventCode::ArmRefused,
                            &format!(
                                "arming refused: the request is {:.1} s old (more than {:.1} s): ask again",
                                age_ns as f64 / 1e9,
                                OPERATOR_ARM_MAX_AGE_NS as f64 / 1e9
                            ),
                        );
                    } else {
                        operator_arm = true;
                    }
                }
                Some(OperatorCode::Disarm) => {
                    operator_arm = false;
                    self.auto_arm_pending = false;
                    self.safety.disarm();
                }
                _ => {}
            }
        }
        if let Some(s) = input.state {
            self.last_state = Some(s);
        }
        // A setpoint the ESC driver's rate limit deferred at the last tick is stale: this tick
        // computes a fresh one. Sending the stale one now would take this tick's slot and
        // defer the fresh one in turn, every command a tick late from then on.
        self.esc.discard_pending();
        self.esc.tick(now)?;
        let esc_health = self.esc.esc_health(now);
        if now.saturating_sub(self.start_ns) > ESC_GRACE_NS {
            for (m, h) in esc_health.iter().enumerate() {
                if !h.is_alive() {
                    self.safety
                        .fault(now, FailsafeReason::EscLost { motor: m as u8 + 1 });
                }
            }
        }
        let tics = self.tics.snapshot();
        if self.val {
            for (a, f) in tics.faulted.iter().enumerate() {
                if *f {
                    self.safety
                        .fault(now, FailsafeReason::TicFault { arm: a as u8 + 1 });
                }
            }
        }
        if (operator_arm || self.auto_arm_pending) && self.safety.state() != SafetyState::Armed {
            let pre = PreArm {
                esc_alive: esc_health.map(|h| h.is_alive()),
                state_age_ns: self.last_state.map(|s| now.saturating_sub(s.timestamp_ns)),
                state_limit_ns: STATE_STALE_NS,
                attitude_age_ns: self
                    .last_state
                    .filter(|s| s.source_timestamp_ns != 0)
                    .map(|s| now.saturating_sub(s.source_timestamp_ns)),
                attitude_limit_ns: self.attitude_limit_ns,
                tics: self
                    .val
                    .then(|| std::array::from_fn(|i| (tics.faulted[i], tics.operation_state[i]))),
                mass_kg: self.mass_kg,
                max_liftable_kg: self.max_liftable_kg,
                w_max_rad_s: self.w_max_rad_s,
            };
            match pre_arm_check(&pre) {
                Ok(()) => {
                    self.safety.arm(now);
                    self.auto_arm_pending = false;
                    self.last_refusal = None;
                }
                Err(r) => {
                    // The operator hears every refusal; auto-arm tells each new reason once.
                    if operator_arm || self.last_refusal != Some(r.code()) {
                        let text = if operator_arm {
                            format!("arming refused: {r}")
                        } else {
                            format!("auto-arm waiting: {r}")
                        };
                        events.event(EventLevel::Warn, EventCode::ArmRefused, &text);
                    }
                    self.last_refusal = Some(r.code());
                }
            }
        }
        // Only the control node this run's supervisor started may command (see
        // crate::supervision); anything else counts as no command at all.
        let cmd = input.command.filter(|c| self.guard.admits(c));
        if self
            .last_foreign_report_ns
            .is_none_or(|t| now.saturating_sub(t) >= FOREIGN_REPORT_NS)
            && let Some(n) = self.guard.take_unreported()
        {
            self.last_foreign_report_ns = Some(now);
            events.event(
                EventLevel::Error,
                EventCode::ForeignCommand,
                &format!("refused {n} commands not from this run's control node"),
            );
        }
        // Only a command stamped after the arming instant reaches the ESCs: never the last one
        // a dead or stopped controller left behind.
        let current = cmd.filter(|c| self.safety.passes(c.timestamp_ns));
        if let Some(c) = &current
            && self.last_seq != Some(c.sequence)
        {
            self.last_seq = Some(c.sequence);
            self.safety.command_received(now);
        }
        let (w, l) = current.map_or(([0.0; 4], [self.neutral_m; 4]), |c| {
            (c.rotor_speed_rad_s, c.arm_m)
        });
        let out = self.safety.output(now, &w, &l);
        let sent = self.esc.set_speeds(out.rotor_speed_rad_s, now)?;
        self.tics.set_targets_m(out.arm_m);
        for ev in self.safety.take_events() {
            let (level, code, text) = match ev {
                SafetyEvent::Armed => (EventLevel::Info, EventCode::Armed, "armed".to_string()),
                SafetyEvent::Disarmed => (
                    EventLevel::Info,
                    EventCode::Disarmed,
                    "disarmed".to_string(),
                ),
                SafetyEvent::Failsafe(r) => (
                    EventLevel::Error,
                    EventCode::Failsafe,
                    format!("failsafe ({}): {r}", r.name()),
                ),
            };
            events.event(level, code, &text);
        }
        let statuses = self.esc.esc_statuses();
        let mut fb = ActuatorFeedback {
            arm_m: tics.measured_m,
            armed: u8::from(out.armed),
            failsafe_count: self.safety.failsafes(),
            foreign_commands: self.guard.refused(),
            ..ActuatorFeedback::default()
        };
        // Where the end-to-end latency ends: the ESC command frame this tick sent, with the
        // sensor frame the command it carries goes back to.
        if sent && let Some(sent_ns) = self.esc.bus().last_send_ns() {
            fb.esc_command_sent_ns = sent_ns;
            if let Some(c) = current.filter(|_| out.armed) {
                fb.esc_command_source_ns = c.source_timestamp_ns;
                fb.esc_command_sequence = c.sequence;
            }
        }
        for m in 0..4 {
            if let Some(t) = &statuses[m] {
                fb.rotor_speed_rad_s[m] = t.speed_rad_s();
                fb.esc[m].rpm = f64::from(t.rpm);
                fb.esc[m].voltage_v = f64::from(t.voltage_v);
                fb.esc[m].current_a = f64::from(t.current_a);
                fb.esc[m].temperature_k = f64::from(t.temperature_k);
                fb.esc[m].error_count = t.error_count;
            }
            fb.esc[m].lost = u8::from(!esc_health[m].is_alive());
            fb.tic[m].operation_state = tics.operation_state[m];
            fb.tic[m].error_bits = tics.error_bits[m];
            fb.tic[m].lost = u8::from(tics.failures[m] >= TIC_FAILURES_FOR_FAULT);
        }
        if let SafetyState::Failsafe { reason, .. } = self.safety.state() {
            fb.failsafe = 1;
            fb.failsafe_reason = match reason {
                FailsafeReason::CommandTimeout => FailsafeBit::CommandStale,
                FailsafeReason::EscLost { .. } => FailsafeBit::EscLost,
                FailsafeReason::TicFault { .. } => FailsafeBit::DeviceError,
                FailsafeReason::Operator => FailsafeBit::Operator,
            }
            .code();
        }
        Ok(fb)
    }

    /// Whatever happened, leaves the rotors stopped, then stops the Tic boards (arms to
    /// neutral).
    fn stop(&mut self, now_ns: u64, _: &mut dyn EventSink) -> Result<()> {
        let _ = self.esc.disarm(now_ns);
        self.tics.shutdown()
    }
}

/// The actuators node's streams: it reads `command`, `operator` and `state` and publishes
/// `feedback`. With `run.journal`, it also journals every tick, with the tick's [`Tape`] of
/// the bus and the Tic boards (see [`crate::journal::records`]).
pub struct ActuatorsPorts {
    command: SampleSubscriber<ActuatorCommand>,
    operator: SampleSubscriber<OperatorCommand>,
    state: SampleSubscriber<StateEstimate>,
    params: SampleSubscriber<ParamChange>,
    feedback: SamplePublisher<ActuatorFeedback>,
    waiter: Option<StreamWaiter>,
    pending: Option<ActuatorCommand>,
    journal: Option<(JournalWriter, Tape)>,
    last_input: ActuatorsInput,
}

impl<B: CanBus, T: TicLink> Ports<ActuatorsNode<B, T>> for ActuatorsPorts {
    fn read(&mut self) -> ActuatorsInput {
        let mut operator = Vec::new();
        let _ = self.operator.drain(|op| operator.push(*op));
        // The sample that triggered the tick, unless a newer one arrived since.
        let pending = self.pending.take();
        let command = self.command.latest().ok().flatten().or(pending);
        let input = ActuatorsInput {
            operator,
            command: command.or(self.command.last().copied()),
            state: self.state.latest().ok().flatten(),
            param: self.params.oldest().ok().flatten(),
        };
        if let Some((_, tape)) = &self.journal {
            tape.borrow_mut().begin_tick();
            self.last_input.clone_from(&input);
        }
        input
    }

    fn write(&mut self, output: &ActuatorFeedback) {
        let _ = self.feedback.publish_stamped(*output);
    }

    fn started(&mut self, now_ns: u64) {
        if let Some((j, _)) = &self.journal {
            j.set_start_ns(now_ns);
        }
    }

    fn after_tick(&mut self, tick: &Tick, output: &ActuatorFeedback) {
        if let Some((j, tape)) = &self.journal {
            let mut t = tape.borrow_mut();
            j.push_with(tick, |out| {
                ActuatorsRecord::encode_parts(tick, &self.last_input, &t, output, out)
            });
            t.clear();
        }
    }

    fn close(&mut self, events: &mut dyn EventSink) {
        if let Some((j, _)) = self.journal.take() {
            crate::nodes::close_journal(j, events);
        }
    }

    /// Triggered by a new `command` sample: its stamp.
    fn wait(&mut self, _: &mut ActuatorsNode<B, T>, timeout: std::time::Duration) -> Result<Wake> {
        let Some(waiter) = &self.waiter else {
            anyhow::bail!("the actuators node's ports were opened without a waiter on `command`");
        };
        if !waiter.wait(timeout)? {
            return Ok(Wake::Nothing);
        }
        self.pending = self.command.latest()?;
        Ok(self
            .pending
            .map_or(Wake::Nothing, |c| Wake::Fired(c.timestamp_ns)))
    }
}

/// The actuators node of a process: on its bus participant, with its Tic thread, both taped
/// when the node journals.
pub type ProcessActuators = ActuatorsNode<TapedBus<ProcessBus>, TapedTics<TicThread>>;

/// The ring of the actuators' journal: 4 s of ticks at 400 Hz.
const JOURNAL_RING_RECORDS: usize = 1600;
/// Each buffer of that ring (bytes): a record with a dozen frames takes about 1200.
const JOURNAL_RECORD_BYTES: usize = 4096;

/// Opens the actuators node's bus participant, starts its Tic thread (VAL: on `run.tic.ports`,
/// where `emulated` means `tic_port`, the plant's pty) and opens its streams (for
/// [`crate::nodes::run`]).
pub fn open(
    ctx: &mut NodeContext,
    tic_port: Option<String>,
) -> Result<(ProcessActuators, ActuatorsPorts)> {
    let (params, cfg) = ctx.live_params()?;
    let cfg = &cfg;
    let bus = ctx.bus()?;
    let s = &ctx.services;
    let ports = ActuatorsPorts {
        command: s.newest_subscriber::<ActuatorCommand>(Stream::Command)?,
        operator: s.subscriber::<OperatorCommand>(Stream::Operator)?,
        params,
        feedback: s.publisher::<ActuatorFeedback>(Stream::Feedback)?,
        state: s.newest_subscriber::<StateEstimate>(Stream::State)?,
        waiter: match schedule_of(cfg, NodeName::Actuators) {
            Schedule::Triggered => Some(s.waiter(Stream::Command)?),
            Schedule::Timer => None,
        },
        pending: None,
        journal: None,
        last_input: ActuatorsInput::default(),
    };
    let neutral_m = cfg.plant.arms.nominal_m();
    let guard = CommandGuard::from_env()?;
    let incarnation = crate::nodes::incarnation_from_env()?;
    let journal = ctx.open_journal(
        cfg,
        incarnation,
        guard.secret(),
        JOURNAL_RING_RECORDS,
        JOURNAL_RECORD_BYTES,
    )?;
    let tape = journal.as_ref().map(|_| Tape::default());
    let tics = if cfg.run.airframe == Airframe::Val {
        let port_paths: Vec<String> = cfg
            .run
            .tic
            .ports
            .iter()
            .map(|p| {
                if p == "emulated" {
                    tic_port.clone().unwrap_or_default()
                } else {
                    p.clone()
                }
            })
            .collect();
        anyhow::ensure!(
            port_paths.iter().all(|p| !p.is_empty()),
            "config key run.tic.ports says `emulated`, but no pty was given (run through `valhil run`, or pass --tic-port)"
        );
        TicThread::spawn(cfg, &port_paths, neutral_m)?
    } else {
        TicThread::idle(neutral_m)
    };
    let devices = ActuatorsDevices {
        bus: TapedBus::new(bus, tape.clone()),
        tics: TapedTics::new(tics, tape.clone()),
        guard,
    };
    let node = ActuatorsNode::new(cfg, devices)?;
    let ports = ActuatorsPorts {
        journal: journal.zip(tape),
        ..ports
    };
    Ok((node, ports))
}

#[cfg(test)]
mod tests {
    use super::*;
    use tic::TicSnapshot;
    use valhil_drivers::can::loopback::{LoopbackBus, LoopbackParticipant};
    use valhil_drivers::emulated::escs::EmulatedEscs;

    /// Tic boards that are always ready and hold whatever target they were given.
    struct ReadyTics(TicSnapshot);

    impl TicLink for ReadyTics {
        fn snapshot(&self) -> TicSnapshot {
            self.0
        }
        fn set_targets_m(&mut self, targets_m: [f64; 4]) {
            self.0.targets_m = targets_m;
            self.0.measured_m = targets_m;
        }
    }

    /// The actuators node on an in-process bus, with emulated ESCs on the other end.
    struct Bench {
        node: ActuatorsNode<LoopbackParticipant, ReadyTics>,
        escs: EmulatedEscs,
        esc_bus: LoopbackParticipant,
        events: Vec<(EventLevel, EventCode, String)>,
        index: u64,
    }

    const T0: u64 = 1_000_000_000;
    const PERIOD: u64 = 2_500_000;

    impl Bench {
        fn new() -> Self {
            let cfg = Config::default();
            let hub = LoopbackBus::new("actuators-test", 1024);
            let bus = hub.participant();
            let esc_bus = hub.participant();
            let neutral = cfg.plant.arms.nominal_m();
            let tics = ReadyTics(TicSnapshot {
                targets_m: [neutral; 4],
                measured_m: [neutral; 4],
                operation_state: [safety::TIC_OPERATION_NORMAL; 4],
                ..TicSnapshot::default()
            });
            let devices = ActuatorsDevices {
                bus,
                tics,
                guard: CommandGuard::new(None),
            };
            let mut node = ActuatorsNode::new(&cfg, devices).unwrap();
            let mut events = Vec::new();
            node.start(T0, &mut events).unwrap();
            Self {
                node,
                escs: EmulatedEscs::new(cfg.run.emulated_esc.clone()).unwrap(),
                esc_bus,
                events,
                index: 0,
            }
        }

        /// A bench whose ESCs have reported for 100 ms (40 ticks with a fresh state),
        /// disarmed.
        fn ready() -> Self {
            let mut b = Self::new();
            for _ in 0..40 {
                let state = b.state();
                b.tick(ActuatorsInput {
                    state: Some(state),
                    ..ActuatorsInput::default()
                });
            }
            b
        }

        /// A [`ready`](Self::ready) bench, then armed by the operator.
        fn armed() -> Self {
            let mut b = Self::ready();
            let state = b.state();
            b.tick(ActuatorsInput {
                operator: vec![request(OperatorCode::Arm, b.now())],
                state: Some(state),
                ..ActuatorsInput::default()
            });
            b
        }

        fn now(&self) -> u64 {
            T0 + self.index * PERIOD
        }

        /// One actuators tick, then the ESCs answer on the bus.
        fn tick(&mut self, input: ActuatorsInput) -> ActuatorFeedback {
            let now = self.now();
            let tick = Tick {
                index: self.index,
                seq: self.index,
                deadline_ns: now,
                wake_ns: now,
                skipped: 0,
                period_ns: PERIOD,
                start_ns: T0,
            };
            let fb = self.node.tick(&tick, input, &mut self.events).unwrap();
            self.escs.poll(&mut self.esc_bus, now).unwrap();
            self.index += 1;
            fb
        }

        fn state(&self) -> StateEstimate {
            StateEstimate {
                timestamp_ns: self.now(),
                ..StateEstimate::default()
            }
        }

        fn events_with(&self, code: EventCode) -> usize {
            self.events.iter().filter(|e| e.1 == code).count()
        }

        /// The text of the first arming refusal (the test fails without one).
        fn refusal(&self) -> &str {
            self.events
                .iter()
                .find(|e| e.1 == EventCode::ArmRefused)
                .map(|e| e.2.as_str())
                .unwrap_or_else(|| panic!("a refusal: {:?}", self.events))
        }
    }

    fn command(sequence: u64, stamped_ns: u64) -> ActuatorCommand {
        ActuatorCommand {
            sequence,
            timestamp_ns: stamped_ns,
            rotor_speed_rad_s: [300.0; 4],
            ..ActuatorCommand::default()
        }
    }

    /// An operator request sent at `sent_ns`.
    fn request(code: OperatorCode, sent_ns: u64) -> OperatorCommand {
        OperatorCommand {
            timestamp_ns: sent_ns,
            command: code.code(),
            ..OperatorCommand::default()
        }
    }

    /// With a test-double bus and Tic boards, no process and no iceoryx2: an arming request
    /// before the ESCs report is refused; once armed, a command stamped before the arming
    /// instant never reaches the ESCs, and one stamped after it does.
    #[test]
    fn commands_stamped_before_arming_never_reach_the_escs() {
        let mut b = Bench::new();
        // Before any ESC status: refused, with the reason.
        let state = b.state();
        let fb = b.tick(ActuatorsInput {
            operator: vec![request(OperatorCode::Arm, b.now())],
            command: None,
            state: Some(state),
            param: None,
        });
        assert_eq!(fb.armed, 0);
        assert_eq!(b.events_with(EventCode::ArmRefused), 1);
        assert!(
            b.events[0].2.contains("ESC of motor 1 lost"),
            "{:?}",
            b.events
        );
        // A command stamped now, while disarmed; the ESCs report over 100 ms.
        let old = command(1, b.now());
        for _ in 0..40 {
            let state = b.state();
            let fb = b.tick(ActuatorsInput {
                command: Some(old),
                state: Some(state),
                ..ActuatorsInput::default()
            });
            assert_eq!(fb.armed, 0);
        }
        assert_eq!(b.escs.commanded_rad_s(b.now()), [0.0; 4]);
        // Armed now, the old command is still the newest: it must not pass.
        let armed_at = b.now();
        let state = b.state();
        b.tick(ActuatorsInput {
            operator: vec![request(OperatorCode::Arm, b.now())],
            command: Some(old),
            state: Some(state),
            param: None,
        });
        assert_eq!(b.node.safety().state(), SafetyState::Armed);
        assert_eq!(b.events_with(EventCode::Armed), 1);
        for _ in 0..8 {
            b.tick(ActuatorsInput {
                command: Some(old),
                ..ActuatorsInput::default()
            });
            assert_eq!(b.escs.commanded_rad_s(b.now()), [0.0; 4]);
        }
        assert_eq!(
            b.node.safety().state(),
            SafetyState::Armed,
            "{:?}",
            b.events
        );
        // A command stamped after the arming instant passes.
        let fresh = command(2, armed_at + 1);
        for _ in 0..4 {
            let fb = b.tick(ActuatorsInput {
                command: Some(fresh),
                ..ActuatorsInput::default()
            });
            assert_eq!(fb.armed, 1);
        }
        for w in b.escs.commanded_rad_s(b.now()) {
            assert!((w - 300.0).abs() < 0.2, "{w}");
        }
        assert_eq!(b.events_with(EventCode::Failsafe), 0, "{:?}", b.events);
    }

    /// Armed with no fresh command, the watchdog trips: failsafe, reported in the feedback
    /// and as an event; the rotors stay stopped.
    #[test]
    fn no_fresh_command_after_arming_is_a_failsafe() {
        let mut b = Bench::armed();
        assert_eq!(b.node.safety().state(), SafetyState::Armed);
        // 50 ms watchdog at 2.5 ms a tick.
        let mut fb = ActuatorFeedback::default();
        for _ in 0..25 {
            fb = b.tick(ActuatorsInput::default());
        }
        assert_eq!(fb.failsafe, 1);
        assert_eq!(fb.failsafe_reason, FailsafeBit::CommandStale.code());
        assert_eq!(b.events_with(EventCode::Failsafe), 1);
        assert_eq!(b.escs.commanded_rad_s(b.now()), [0.0; 4]);
    }

    /// A live `run.watchdog_timeout_s` acts from its tick: at 0.2 s the silence that tripped
    /// the 50 ms watchdog above does not, and 0.2 s of it does; the change is an event with
    /// both values. A value out of range is refused with an event and changes nothing, and
    /// the control node's keys are left to it (no event).
    #[test]
    fn a_live_watchdog_timeout_acts_from_its_tick() {
        let param = |key: &str, value: f64| ActuatorsInput {
            param: Some(ParamChange::new(key, value).unwrap()),
            ..ActuatorsInput::default()
        };
        let mut b = Bench::armed();
        assert_eq!(b.node.safety().watchdog_ns(), 50_000_000);
        b.tick(param("control.val.roll.kp", 7.0));
        b.tick(param("run.watchdog_timeout_s", 20.0));
        assert_eq!(b.events_with(EventCode::Param), 1, "{:?}", b.events);
        assert!(
            b.events
                .iter()
                .any(|e| e.2.contains("run.watchdog_timeout_s = 20 refused")
                    && e.2.contains("outside [0.001, 10] s")),
            "{:?}",
            b.events
        );
        b.tick(param("run.watchdog_timeout_s", 0.2));
        assert_eq!(b.node.safety().watchdog_ns(), 200_000_000);
        assert_eq!(b.node.config().run.watchdog_timeout_s, 0.2);
        assert!(
            b.events.iter().any(|e| e
                .2
                .starts_with("param run.watchdog_timeout_s: 0.05 -> 0.2 at tick")),
            "{:?}",
            b.events
        );
        // No command since arming: 25 ticks (62.5 ms) tripped the 50 ms watchdog.
        let mut fb = ActuatorFeedback::default();
        for _ in 0..25 {
            fb = b.tick(ActuatorsInput::default());
        }
        assert_eq!(fb.failsafe, 0, "{:?}", b.events);
        for _ in 0..60 {
            fb = b.tick(ActuatorsInput::default());
        }
        assert_eq!(fb.failsafe, 1);
        assert_eq!(fb.failsafe_reason, FailsafeBit::CommandStale.code());
    }

    /// The end of the end-to-end path: each feedback names the ESC command frame its tick
    /// sent (the bus's send stamp) and the sensor frame the command it carried goes back to,
    /// unchanged; disarmed, no command passes, so no source is named.
    #[test]
    fn feedback_names_the_sent_esc_frame_and_the_sensor_frame_behind_it() {
        let mut b = Bench::new();
        for _ in 0..40 {
            let state = b.state();
            let fb = b.tick(ActuatorsInput {
                state: Some(state),
                ..ActuatorsInput::default()
            });
            assert_eq!(fb.esc_command_source_ns, 0, "disarmed: no source");
        }
        let state = b.state();
        b.tick(ActuatorsInput {
            operator: vec![request(OperatorCode::Arm, b.now())],
            state: Some(state),
            ..ActuatorsInput::default()
        });
        assert_eq!(b.node.safety().state(), SafetyState::Armed);
        let mut sent = 0;
        for k in 0..20u64 {
            let mut c = command(100 + k, b.now());
            c.source_timestamp_ns = 7_000_000 + k;
            let fb = b.tick(ActuatorsInput {
                command: Some(c),
                ..ActuatorsInput::default()
            });
            if fb.esc_command_sent_ns == 0 {
                continue;
            }
            sent += 1;
            // The frame the ESCs' participant last received carries exactly this stamp.
            assert_eq!(
                Some(fb.esc_command_sent_ns),
                b.node.esc().bus().last_send_ns()
            );
            assert_eq!(fb.esc_command_source_ns, c.source_timestamp_ns, "{fb:?}");
            assert_eq!(fb.esc_command_sequence, c.sequence);
            assert_eq!(
                fb.end_to_end_ns(),
                Some(fb.esc_command_sent_ns - fb.esc_command_source_ns)
            );
        }
        assert!(
            sent >= 10,
            "the ESC driver sends at 400 Hz: {sent} of 20 ticks"
        );
    }

    /// The operator's requests in one tick act in the order sent, the last one winning: an
    /// arm then a disarm (a request replayed to a restarted node, then the operator's disarm)
    /// leaves the vehicle disarmed; a disarm then an arm arms it.
    #[test]
    fn the_last_operator_request_of_a_tick_wins() {
        let mut b = Bench::ready();
        let (now, state) = (b.now(), b.state());
        let fb = b.tick(ActuatorsInput {
            operator: vec![
                request(OperatorCode::Arm, now),
                request(OperatorCode::Disarm, now),
            ],
            state: Some(state),
            ..ActuatorsInput::default()
        });
        assert_eq!(fb.armed, 0, "{:?}", b.events);
        assert_eq!(b.events_with(EventCode::Armed), 0);
        let (now, state) = (b.now(), b.state());
        let fb = b.tick(ActuatorsInput {
            operator: vec![
                request(OperatorCode::Disarm, now),
                request(OperatorCode::Arm, now),
            ],
            state: Some(state),
            ..ActuatorsInput::default()
        });
        assert_eq!(fb.armed, 1, "{:?}", b.events);
    }

    /// An arm request older than OPERATOR_ARM_MAX_AGE_NS (queued while the node could not act)
    /// is refused with its age; a fresh one arms; a stale disarm still disarms.
    #[test]
    fn a_stale_arm_request_is_refused_and_a_stale_disarm_still_disarms() {
        let mut b = Bench::ready();
        let (now, state) = (b.now(), b.state());
        let fb = b.tick(ActuatorsInput {
            operator: vec![request(
                OperatorCode::Arm,
                now - OPERATOR_ARM_MAX_AGE_NS - 100_000_000,
            )],
            state: Some(state),
            ..ActuatorsInput::default()
        });
        assert_eq!(fb.armed, 0);
        let refusal = b.refusal();
        assert!(
            refusal.contains("1.1 s old") && refusal.starts_with("arming refused"),
            "{refusal:?}"
        );
        // Just inside the limit: armed.
        let (now, state) = (b.now(), b.state());
        let fb = b.tick(ActuatorsInput {
            operator: vec![request(OperatorCode::Arm, now - OPERATOR_ARM_MAX_AGE_NS)],
            state: Some(state),
            ..ActuatorsInput::default()
        });
        assert_eq!(fb.armed, 1, "{:?}", b.events);
        let (now, state) = (b.now(), b.state());
        let fb = b.tick(ActuatorsInput {
            operator: vec![request(
                OperatorCode::Disarm,
                now - OPERATOR_ARM_MAX_AGE_NS - 1,
            )],
            state: Some(state),
            ..ActuatorsInput::default()
        });
        assert_eq!(fb.armed, 0);
    }

    /// A state published just now but computed from an AHRS solution older than
    /// `run.sensor_reader.ahrs_timeout_ms` (50 ms) is no ground to arm: refused, naming the
    /// solution's age; the same state of a fresh solution arms.
    #[test]
    fn an_arm_request_on_a_state_of_an_old_ahrs_solution_is_refused() {
        let mut b = Bench::ready();
        // An arm request with a state published now of an AHRS solution `age_ns` old.
        let arm_with_solution_age = |b: &mut Bench, age_ns: u64| {
            let now = b.now();
            let state = StateEstimate {
                source_timestamp_ns: now - age_ns,
                ..b.state()
            };
            b.tick(ActuatorsInput {
                operator: vec![request(OperatorCode::Arm, now)],
                state: Some(state),
                ..ActuatorsInput::default()
            })
        };
        let fb = arm_with_solution_age(&mut b, 60_000_000);
        assert_eq!(fb.armed, 0, "{:?}", b.events);
        let refusal = b.refusal();
        assert!(
            refusal.contains("attitude stale") && refusal.contains("60 ms old, limit 50 ms"),
            "{refusal:?}"
        );
        let fb = arm_with_solution_age(&mut b, 10_000_000);
        assert_eq!(fb.armed, 1, "{:?}", b.events);
    }

    /// A command the ESC driver's 400 Hz rate limit defers (a tick that came early) is not
    /// sent at the start of the next tick, where it would take that tick's slot and defer the
    /// fresh command in turn (a lock: every command one tick late from then on). After one
    /// early tick, every tick on the 2.5 ms grid sends its own command.
    #[test]
    fn a_deferred_command_does_not_lock_every_later_one_a_tick_late() {
        let mut b = Bench::armed();
        let mut c = command(500, b.now());
        let on_grid = b.tick(ActuatorsInput {
            command: Some(c),
            ..ActuatorsInput::default()
        });
        assert_ne!(on_grid.esc_command_sent_ns, 0, "{on_grid:?}");
        // A tick 1 ms after that one (its slot is 2.5 ms, the slack 0.625 ms): deferred.
        let at = b.now() - PERIOD + 1_000_000;
        let early = Tick {
            index: b.index,
            seq: b.index,
            deadline_ns: at,
            wake_ns: at,
            skipped: 0,
            period_ns: PERIOD,
            start_ns: T0,
        };
        let input = ActuatorsInput {
            command: Some(c),
            ..ActuatorsInput::default()
        };
        let early_fb = b.node.tick(&early, input, &mut b.events).unwrap();
        assert_eq!(early_fb.esc_command_sent_ns, 0, "deferred: {early_fb:?}");
        for k in 0..20 {
            c.sequence = 600 + k;
            c.source_timestamp_ns = 9_000_000 + k;
            let fb = b.tick(ActuatorsInput {
                command: Some(c),
                ..ActuatorsInput::default()
            });
            assert_ne!(fb.esc_command_sent_ns, 0, "tick {k} sent nothing: {fb:?}");
            assert_eq!(fb.esc_command_sequence, c.sequence, "tick {k}: {fb:?}");
        }
    }
}
