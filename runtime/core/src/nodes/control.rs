//! The control node: the mission, the cascades and the mixer of the configured airframe, from
//! the state estimate to the actuator command.

use anyhow::Result;
use nalgebra::Vector3;
use valhil_controllers::cascade::{FlightController, Setpoint, StateEstimate as CtlState};
use valhil_controllers::mission::Mission;

use crate::config::{Config, Schedule, controller_airframe, vehicle_constants};
use crate::ipc::samples::{
    ActuatorCommand, ActuatorFeedback, EventCode, EventLevel, ParamChange, PhaseCode,
    SetpointSample, StateEstimate,
};
use crate::ipc::services::{SamplePublisher, SampleSubscriber, Stream, StreamWaiter, StreamWaker};
use crate::journal::{ControlRecord, JournalWriter};
use crate::nodes::{
    EventSink, Node, NodeContext, NodeName, Ports, STATE_STALE_NS, run_mass_kg, schedule_of,
};
use crate::rtloop::{Tick, Wake};

/// Bounds of the controller step a triggered control node takes from the time between two
/// updates (s): a stalled producer does not make one step integrate seconds.
pub const TRIGGERED_DT_RANGE_S: (f64, f64) = (1e-4, 0.05);

/// Who the control node is to the actuators (see [`crate::supervision`]): the incarnation and
/// token it stamps into its commands; `(0, 0)` when not started by `valhil run`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ControlIdentity {
    /// This process's incarnation (1, 2, ... per restart).
    pub incarnation: u64,
    /// The token the actuators check it with.
    pub token: u64,
}

/// What one control tick reads: the newest sample of each input that arrived since the last
/// tick (`None`: nothing new).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ControlInput {
    /// From `state`.
    pub state: Option<StateEstimate>,
    /// From `feedback`.
    pub feedback: Option<ActuatorFeedback>,
    /// From `params`: the oldest live parameter change not applied yet (one per tick).
    pub param: Option<ParamChange>,
}

/// What one control tick publishes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ControlOutput {
    /// To `command`.
    pub command: ActuatorCommand,
    /// To `setpoint`.
    pub setpoint: SetpointSample,
}

fn to_ctl_state(s: &StateEstimate) -> CtlState {
    CtlState {
        position_m: Vector3::from(s.position_m),
        velocity_m_s: Vector3::from(s.velocity_m_s),
        euler_rad: Vector3::from(s.attitude_rad),
        euler_rate_rad_s: Vector3::from(s.rates_rad_s),
    }
}

/// The mission and the flight controller. It commands nothing until a state estimate at most
/// [`STATE_STALE_NS`] old is at hand, computed from an AHRS solution no older than the
/// sensors' own bound (`run.sensor_reader.ahrs_timeout_ms`, judged by the estimate's
/// `source_timestamp_ns`: on its timer the sensors node republishes the last estimate while
/// the AHRS is fresh, so the publish stamp alone made a lost AHRS look 50 ms younger than it
/// was, and the vehicle flew blind for up to 200 ms); the mission (and the integrators) start when the
/// actuators' feedback first reports armed; before that the setpoint holds the estimated
/// position.
///
/// On its timer the controller steps `1 / run.rates.control_hz` each tick. Triggered
/// (`run.schedule = "triggered"`), it ticks once per new state, at the sensor's rate, and
/// steps the time since its last update (from the ticks' `wake_ns`, so a replay steps the
/// same), bounded by [`TRIGGERED_DT_RANGE_S`].
#[derive(Debug)]
pub struct ControlNode {
    /// The config the controller flies with, live parameter changes included.
    cfg: Config,
    fc: FlightController,
    mission: Mission,
    dt_s: f64,
    measured_dt: bool,
    /// The oldest AHRS solution a state may come from (`run.sensor_reader.ahrs_timeout_ms`).
    source_stale_ns: u64,
    last_update_ns: Option<u64>,
    identity: ControlIdentity,
    last_state: Option<StateEstimate>,
    armed: bool,
    mission_start_ns: Option<u64>,
}

impl Node for ControlNode {
    const NAME: NodeName = NodeName::Control;
    type Devices = ControlIdentity;
    type Input = ControlInput;
    /// `None` while no fresh state estimate is at hand.
    type Output = Option<ControlOutput>;

    fn new(cfg: &Config, identity: ControlIdentity) -> Result<Self> {
        let mut params = cfg.plant.clone();
        params.mass_kg = run_mass_kg(cfg);
        let fc = FlightController::new(
            controller_airframe(cfg.run.airframe),
            vehicle_constants(&params),
            &cfg.control,
        )?;
        Ok(Self {
            cfg: cfg.clone(),
            fc,
            mission: Mission::new(cfg.mission.clone())?,
            dt_s: 1.0 / cfg.run.rates.control_hz,
            measured_dt: schedule_of(cfg, NodeName::Control) == Schedule::Triggered,
            source_stale_ns: (cfg.run.sensor_reader.ahrs_timeout_ms * 1e6) as u64,
            last_update_ns: None,
            identity,
            last_state: None,
            armed: false,
            mission_start_ns: None,
        })
    }

    fn tick(
        &mut self,
        tick: &Tick,
        input: ControlInput,
        events: &mut dyn EventSink,
    ) -> Result<Option<ControlOutput>> {
        let now = tick.wake_ns;
        if let Some(p) = input.param {
            self.apply_param(tick, &p, events);
        }
        if let Some(s) = input.state {
            self.last_state = Some(s);
        }
        if let Some(f) = input.feedback {
            let now_armed = f.armed != 0;
            if now_armed && !self.armed {
                // A new flight: the mission and the integrators start at arming.
                self.fc.reset();
                if self.mission_start_ns.is_none() {
                    self.mission_start_ns = Some(now);
                }
            }
            self.armed = now_armed;
        }
        let Some(state) = self.last_state else {
            return Ok(None);
        };
        // Stale: published too long ago (the sensors node stopped), or computed from an AHRS
        // solution older than the sensors accept (a state without provenance, 0, is judged by
        // its publish stamp alone).
        if now.saturating_sub(state.timestamp_ns) > STATE_STALE_NS
            || (state.source_timestamp_ns != 0
                && now.saturating_sub(state.source_timestamp_ns) > self.source_stale_ns)
        {
            return Ok(None);
        }
        let est = to_ctl_state(&state);
        let started = self.mission_start_ns;
        let t_s = started.map_or(0.0, |t0| now.saturating_sub(t0) as f64 * 1e-9);
        let sp: Setpoint = if started.is_some() {
            self.mission.update(t_s, &est)
        } else {
            Setpoint {
                position_m: est.position_m,
                ..Setpoint::default()
            }
        };
        let dt_s = match (self.measured_dt, self.last_update_ns) {
            (true, Some(t)) => (now.saturating_sub(t) as f64 * 1e-9)
                .clamp(TRIGGERED_DT_RANGE_S.0, TRIGGERED_DT_RANGE_S.1),
            _ => self.dt_s,
        };
        self.last_update_ns = Some(now);
        let out = self.fc.update(&est, &sp, dt_s);
        let sat = &out.mix.saturation;
        let command = ActuatorCommand {
            rotor_speed_rad_s: out.mix.rotor_speed_rad_s,
            arm_m: out.mix.arm_m,
            state_sequence: state.sequence,
            state_timestamp_ns: state.timestamp_ns,
            source_timestamp_ns: state.source_timestamp_ns,
            armed: u8::from(self.armed),
            motor_saturated: sat.motors.map(u8::from),
            arm_saturated: sat.arms.map(u8::from),
            thrust_saturated: u8::from(sat.thrust),
            torque_saturated: sat.torque.map(u8::from),
            incarnation: self.identity.incarnation,
            incarnation_token: self.identity.token,
            ..ActuatorCommand::default()
        };
        let setpoint = SetpointSample {
            position_m: sp.position_m.into(),
            velocity_m_s: sp.velocity_m_s.into(),
            yaw_rad: sp.yaw_rad,
            phase: if started.is_some() {
                SetpointSample::phase_code(self.mission.phase())
            } else {
                PhaseCode::TakeOff.code()
            },
            reached_altitude: u8::from(self.mission.reached_altitude()),
            ..SetpointSample::default()
        };
        Ok(Some(ControlOutput { command, setpoint }))
    }
}

impl ControlNode {
    /// The config the node flies with (its start config with the live changes applied).
    pub fn config(&self) -> &Config {
        &self.cfg
    }

    /// Applies a live parameter change at this tick's boundary, bumplessly
    /// ([`FlightController::retune`]), and reports it: the key, the old and the new value, as an
    /// `Info` event ([`EventCode::Param`]); a change the node's config refuses (it was checked
    /// by the supervisor against the same config, so only a mismatch of the two gets here) is
    /// an `Error` event and changes nothing.
    fn apply_param(&mut self, tick: &Tick, p: &ParamChange, events: &mut dyn EventSink) {
        let key = p.key();
        // Another node's key (the actuators' watchdog): not this node's to apply or refuse.
        if crate::params::node_of(&self.cfg, key).is_ok_and(|n| n != NodeName::Control) {
            return;
        }
        let old = crate::params::get(&self.cfg, key).map_err(|e| e.to_string());
        let t_s = self
            .mission_start_ns
            .map_or(0.0, |t0| tick.wake_ns.saturating_sub(t0) as f64 * 1e-9);
        let applied = crate::params::set(&self.cfg, key, p.value)
            .map_err(|e| e.to_string())
            .and_then(|new| {
                if new.mission.path_speed_m_s != self.cfg.mission.path_speed_m_s {
                    self.mission
                        .set_path_speed(t_s, new.mission.path_speed_m_s)
                        .map_err(|e| e.to_string())?;
                    return Ok((new, vec!["path"]));
                }
                let loops = self.fc.retune(&new.control).map_err(|e| e.to_string())?;
                Ok((new, loops))
            });
        match (old, applied) {
            (Ok(old), Ok((new, loops))) => {
                self.cfg = new;
                events.event(
                    EventLevel::Info,
                    EventCode::Param,
                    &format!(
                        "param {key}: {old} -> {} at tick {} ({})",
                        p.value,
                        tick.index,
                        if loops.is_empty() {
                            "no change".to_string()
                        } else {
                            format!("bumpless: {}", loops.join(", "))
                        }
                    ),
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

/// The control node's streams: it reads `state`, `feedback` and `params` and publishes
/// `command` and `setpoint`.
/// With `run.journal`, it also journals every tick (see [`crate::journal`]).
pub struct ControlPorts {
    state: SampleSubscriber<StateEstimate>,
    feedback: SampleSubscriber<ActuatorFeedback>,
    params: SampleSubscriber<ParamChange>,
    command: SamplePublisher<ActuatorCommand>,
    setpoint: SamplePublisher<SetpointSample>,
    journal: Option<JournalWriter>,
    last_input: ControlInput,
    wake: StreamWaker,
    waiter: Option<StreamWaiter>,
    pending: Option<StateEstimate>,
}

impl Ports<ControlNode> for ControlPorts {
    fn read(&mut self) -> ControlInput {
        // The sample that triggered the tick, unless a newer one arrived since.
        let pending = self.pending.take();
        let state = self.state.latest().ok().flatten().or(pending);
        let input = ControlInput {
            state,
            feedback: self.feedback.latest().ok().flatten(),
            param: self.params.oldest().ok().flatten(),
        };
        self.last_input = input;
        input
    }

    fn write(&mut self, output: &Option<ControlOutput>) {
        if let Some(o) = output {
            if self.command.publish_stamped(o.command).is_ok() {
                let _ = self.wake.wake();
            }
            let _ = self.setpoint.publish_stamped(o.setpoint);
        }
    }

    /// Triggered by a new `state` sample: its stamp.
    fn wait(&mut self, _: &mut ControlNode, timeout: std::time::Duration) -> Result<Wake> {
        let Some(waiter) = &self.waiter else {
            anyhow::bail!("the control node's ports were opened without a waiter on `state`");
        };
        if !waiter.wait(timeout)? {
            return Ok(Wake::Nothing);
        }
        // The wake may be for a sample a deadline tick has read already: then nothing is new.
        self.pending = self.state.latest()?;
        Ok(self
            .pending
            .map_or(Wake::Nothing, |s| Wake::Fired(s.timestamp_ns)))
    }

    fn after_tick(&mut self, tick: &Tick, output: &Option<ControlOutput>) {
        if let Some(j) = &self.journal {
            j.push(ControlRecord {
                tick: *tick,
                input: self.last_input,
                output: *output,
            });
        }
    }

    fn started(&mut self, now_ns: u64) {
        if let Some(j) = &self.journal {
            j.set_start_ns(now_ns);
        }
    }

    fn close(&mut self, events: &mut dyn EventSink) {
        if let Some(j) = self.journal.take() {
            crate::nodes::close_journal(j, events);
        }
    }
}

/// Builds the control node with this process's identity and opens its streams (for
/// [`crate::nodes::run`]).
pub fn open(ctx: &mut NodeContext) -> Result<(ControlNode, ControlPorts)> {
    let (incarnation, token) = crate::supervision::control_identity_from_env()?;
    let (params, cfg) = ctx.live_params()?;
    let node = ControlNode::new(&cfg, ControlIdentity { incarnation, token })?;
    let journal = ctx.open_journal(
        &cfg,
        incarnation,
        None,
        crate::journal::DEFAULT_RING_RECORDS,
        1024,
    )?;
    let s = &ctx.services;
    let ports = ControlPorts {
        state: s.newest_subscriber::<StateEstimate>(Stream::State)?,
        feedback: s.newest_subscriber::<ActuatorFeedback>(Stream::Feedback)?,
        params,
        command: s.publisher::<ActuatorCommand>(Stream::Command)?,
        setpoint: s.publisher::<SetpointSample>(Stream::Setpoint)?,
        journal,
        last_input: ControlInput::default(),
        wake: s.waker(Stream::Command)?,
        waiter: match schedule_of(&ctx.cfg, NodeName::Control) {
            Schedule::Triggered => Some(s.waiter(Stream::State)?),
            Schedule::Timer => None,
        },
        pending: None,
    };
    Ok((node, ports))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tick_at(now_ns: u64) -> Tick {
        Tick {
            index: 0,
            seq: 0,
            deadline_ns: now_ns,
            wake_ns: now_ns,
            skipped: 0,
            period_ns: 1_000_000,
            start_ns: now_ns,
        }
    }

    /// A config of the empty vehicle (2 kg), so hover is well below `w_max`.
    fn config() -> Config {
        let mut cfg = Config::default();
        cfg.run.payload_kg = 0.0;
        cfg
    }

    /// Hover speed of one rotor: `M g = 4 k_f w^2` (rad/s).
    fn hover_rad_s(cfg: &Config) -> f64 {
        let p = &cfg.plant;
        (run_mass_kg(cfg) * p.gravity_m_s2 / (4.0 * p.thrust_coeff)).sqrt()
    }

    /// Fed a level state at rest, the disarmed control node holds the estimated position:
    /// every rotor at the hover speed of the run's mass, the command echoing the state's
    /// sequence and stamp; the setpoint is the estimate in the take-off phase.
    #[test]
    fn a_level_state_at_rest_commands_hover_at_the_estimate() {
        let cfg = config();
        let mut node = ControlNode::new(
            &cfg,
            ControlIdentity {
                incarnation: 3,
                token: 77,
            },
        )
        .unwrap();
        let mut events = Vec::new();
        let now = 5_000_000_000;
        let state = StateEstimate {
            sequence: 41,
            timestamp_ns: now - 2_000_000,
            position_m: [1.0, 2.0, 3.0],
            ..StateEstimate::default()
        };
        let input = ControlInput {
            state: Some(state),
            feedback: None,
            param: None,
        };
        let out = node
            .tick(&tick_at(now), input, &mut events)
            .unwrap()
            .unwrap();
        let w = hover_rad_s(&cfg);
        for m in out.command.rotor_speed_rad_s {
            assert!((m - w).abs() < 1e-6 * w, "{m} vs hover {w}");
        }
        assert_eq!(out.command.state_sequence, 41);
        assert_eq!(out.command.state_timestamp_ns, now - 2_000_000);
        assert_eq!(out.command.armed, 0);
        assert_eq!(
            (out.command.incarnation, out.command.incarnation_token),
            (3, 77)
        );
        assert_eq!(out.setpoint.position_m, [1.0, 2.0, 3.0]);
        assert_eq!(out.setpoint.phase, PhaseCode::TakeOff.code());
        assert!(events.is_empty());
    }

    /// Armed on the ground, the mission starts: the take-off setpoint is above the vehicle, so
    /// the rotors spin faster than hover. A state older than `STATE_STALE_NS` commands nothing.
    #[test]
    fn arming_starts_the_climb_and_a_stale_state_commands_nothing() {
        let cfg = config();
        let mut node = ControlNode::new(&cfg, ControlIdentity::default()).unwrap();
        let mut events = Vec::new();
        let t0 = 1_000_000_000;
        let state = StateEstimate {
            timestamp_ns: t0,
            ..StateEstimate::default()
        };
        let armed = ActuatorFeedback {
            armed: 1,
            ..ActuatorFeedback::default()
        };
        let input = ControlInput {
            state: Some(state),
            feedback: Some(armed),
            param: None,
        };
        node.tick(&tick_at(t0), input, &mut events).unwrap();
        // Half a second into the mission, on a fresh state still on the ground.
        let t1 = t0 + 500_000_000;
        let fresh = StateEstimate {
            timestamp_ns: t1,
            ..state
        };
        let input = ControlInput {
            state: Some(fresh),
            feedback: None,
            param: None,
        };
        let out = node
            .tick(&tick_at(t1), input, &mut events)
            .unwrap()
            .unwrap();
        assert_eq!(out.command.armed, 1);
        assert!(out.setpoint.position_m[2] > 0.0, "{:?}", out.setpoint);
        let w = hover_rad_s(&cfg);
        assert!(
            out.command.rotor_speed_rad_s.iter().all(|m| *m > w),
            "{:?} vs hover {w}",
            out.command.rotor_speed_rad_s
        );
        // Nothing new, and the last state is now too old.
        let t2 = t1 + STATE_STALE_NS + 1;
        let out = node
            .tick(&tick_at(t2), ControlInput::default(), &mut events)
            .unwrap();
        assert_eq!(out, None);
    }

    /// A state republished fresh (its publish stamp new) but computed from an AHRS solution
    /// older than `run.sensor_reader.ahrs_timeout_ms` commands nothing: on its timer the
    /// sensors node republishes the last estimate while the AHRS is fresh, and a lost AHRS
    /// must not look younger than it is. One a little younger than the bound commands.
    #[test]
    fn a_fresh_state_of_an_old_ahrs_solution_commands_nothing() {
        let cfg = config();
        let bound_ns = (cfg.run.sensor_reader.ahrs_timeout_ms * 1e6) as u64;
        assert!(bound_ns < STATE_STALE_NS, "{bound_ns}");
        let mut node = ControlNode::new(&cfg, ControlIdentity::default()).unwrap();
        let mut events = Vec::new();
        let now = 10_000_000_000;
        let state = |source_age_ns: u64| ControlInput {
            state: Some(StateEstimate {
                timestamp_ns: now - 1_000_000,
                source_timestamp_ns: now - source_age_ns,
                ..StateEstimate::default()
            }),
            feedback: None,
            param: None,
        };
        let young = node
            .tick(&tick_at(now), state(bound_ns - 1_000_000), &mut events)
            .unwrap();
        assert!(young.is_some());
        let old = node
            .tick(&tick_at(now), state(bound_ns + 1), &mut events)
            .unwrap();
        assert_eq!(old, None);
        // Without provenance (0), the publish stamp alone judges: fresh.
        let unknown = node.tick(&tick_at(now), state(now), &mut events).unwrap();
        assert!(unknown.is_some());
    }

    /// A live `mission.path_speed_m_s` changes the reference's speed along the path from its
    /// tick on, without a jump in the setpoint; the change is an event. The actuators' key
    /// is not the control node's: no event, nothing changes.
    #[test]
    fn a_live_path_speed_goes_on_from_where_the_reference_was() {
        let mut cfg = config();
        // The take-off timeout starts the path 0.1 s after arming.
        cfg.mission.takeoff_timeout_s = 0.1;
        let mut node = ControlNode::new(&cfg, ControlIdentity::default()).unwrap();
        let mut events = Vec::new();
        let t0 = 1_000_000_000;
        let ms = 1_000_000;
        let mut step = |i: u64, param: Option<ParamChange>, events: &mut Vec<_>| {
            let now = t0 + i * ms;
            let input = ControlInput {
                state: Some(StateEstimate {
                    timestamp_ns: now,
                    ..StateEstimate::default()
                }),
                feedback: Some(ActuatorFeedback {
                    armed: 1,
                    ..ActuatorFeedback::default()
                }),
                param,
            };
            node.tick(&tick_at(now), input, events).unwrap().unwrap()
        };
        for i in 0..1100 {
            step(i, None, &mut events);
        }
        // 1 s along the first side (x) at 0.5 m/s.
        let before = step(1100, None, &mut events).setpoint;
        assert!((before.velocity_m_s[0] - 0.5).abs() < 1e-9, "{before:?}");
        let watchdog = ParamChange::new("run.watchdog_timeout_s", 0.2).unwrap();
        step(1101, Some(watchdog), &mut events);
        assert!(events.iter().all(|(_, c, _)| *c != EventCode::Param));
        let speed = ParamChange::new("mission.path_speed_m_s", 2.0).unwrap();
        let at = step(1102, Some(speed), &mut events).setpoint;
        assert!((at.velocity_m_s[0] - 2.0).abs() < 1e-9, "{at:?}");
        // Where the old speed had taken it by the change's tick (two ticks on at 0.5 m/s):
        // no jump; from there on at 2 m/s.
        let dx = at.position_m[0] - before.position_m[0];
        assert!((dx - 1e-3).abs() < 1e-9, "{dx}");
        let later = step(1202, None, &mut events).setpoint;
        assert!((later.position_m[0] - at.position_m[0] - 0.2).abs() < 1e-9);
        assert_eq!(node.config().mission.path_speed_m_s, 2.0);
        let texts: Vec<&str> = events.iter().map(|(_, _, t)| t.as_str()).collect();
        assert!(
            texts
                .iter()
                .any(|t| t.starts_with("param mission.path_speed_m_s: 0.5 -> 2 at tick")),
            "{texts:?}"
        );
    }
}
