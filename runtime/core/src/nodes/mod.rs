//! The real-time nodes of a HIL run, one process each (`valhil node <name>`):
//!
//! | node | reads | does | writes |
//! |---|---|---|---|
//! | `plant` | ESC commands on the bus, Tic commands on its pty | the simulated airframe in real time; plays the ESCs, the AHRS and the GNSS on the bus and the Tic boards on a pty | bus frames, `truth` |
//! | `sensors` | AHRS and GNSS on the bus | decodes them into a state estimate | `state` |
//! | `control` | `state`, `feedback` | mission, cascades and mixer of the configured airframe | `setpoint`, `command` |
//! | `actuators` | `command`, `operator` | arming, watchdog, failsafe; DroneCAN ESC commands and Tic commands | bus frames, serial, `feedback` |
//!
//! Each loop reads the newest sample of each input at its own tick, so a slow or dead
//! producer never blocks a consumer. Every node publishes its loop health and its events.
//! On hardware the plant node is absent and nothing else changes but the config.

pub mod safety;

use std::ops::ControlFlow;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::{Context, Result};
use nalgebra::Vector3;
use valhil_controllers::cascade::{FlightController, Setpoint, StateEstimate as CtlState};
use valhil_controllers::mission::Mission;
use valhil_drivers::can::{BusOptions, CanBus, open_bus};
use valhil_drivers::emulated::escs::EmulatedEscs;
use valhil_drivers::emulated::sensors::{EmulatedSensors, SensorTruth};
use valhil_drivers::emulated::tic::EmulatedTicConfig;
use valhil_drivers::emulated::tic::{TicBus, TicPtyEmulator};
use valhil_drivers::esc::EscDriver;
use valhil_drivers::sensors::SensorReader;
use valhil_drivers::tic::driver::{TicDriver, TicDriverConfig};
use valhil_drivers::tic::transport::{SharedPort, open_serial};
use valhil_plant::params::Airframe;
use valhil_plant::{ActuatorDemand, Plant};

use crate::config::{Config, controller_airframe, vehicle_constants};
use crate::ipc::samples::{
    self, ActuatorCommand, ActuatorFeedback, Event, EventLevel, LoopHealth, NodeId,
    OperatorCommand, PlantTruth, SetpointSample, StateEstimate, operator_code,
};
use crate::ipc::services::{ServiceSet, Stream};
use crate::nodes::safety::{
    FailsafeReason, PreArm, Safety, SafetyEvent, SafetyState, pre_arm_check,
};
use crate::rtloop::{FixedRateLoop, KernelRt, MissPolicy, RtConfig};

/// Which node a process runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum NodeName {
    /// The simulated plant (bench only).
    Plant,
    /// Bus to state estimate.
    Sensors,
    /// Mission, cascades and mixer.
    Control,
    /// Arming, watchdog, ESC and Tic commands.
    Actuators,
}

impl NodeName {
    /// Lower-case name.
    pub fn name(self) -> &'static str {
        match self {
            NodeName::Plant => "plant",
            NodeName::Sensors => "sensors",
            NodeName::Control => "control",
            NodeName::Actuators => "actuators",
        }
    }

    fn id(self) -> NodeId {
        match self {
            NodeName::Plant => NodeId::Plant,
            NodeName::Sensors => NodeId::Sensors,
            NodeName::Control => NodeId::Control,
            NodeName::Actuators => NodeId::Actuators,
        }
    }
}

/// The total mass a run flies: the empty vehicle plus the payload.
pub fn run_mass_kg(cfg: &Config) -> f64 {
    cfg.plant.mass_kg + cfg.run.payload_kg
}

/// The largest total mass four rotors can lift at `w_max` (eq 13: `M g = 4 k_f w_max^2`), kg:
/// 3.374 kg with the paper's parameters.
///
/// ```
/// let p = valhil_plant::params::PlantParams::default();
/// let m = valhil_core::nodes::max_liftable_mass_kg(&p);
/// assert!((m - 3.374).abs() < 1e-3);
/// ```
pub fn max_liftable_mass_kg(p: &valhil_plant::params::PlantParams) -> f64 {
    4.0 * p.thrust_coeff * p.omega_max_rad_s * p.omega_max_rad_s / p.gravity_m_s2
}

/// Why a run of `cfg`'s total mass cannot take off, with the numbers (eq 13 at `w_max`);
/// `None` when the rotors can lift it.
pub fn cannot_take_off(cfg: &Config) -> Option<String> {
    let m = run_mass_kg(cfg);
    let max = max_liftable_mass_kg(&cfg.plant);
    let p = &cfg.plant;
    (m.is_nan() || m > max).then(|| {
        format!(
            "{m:.2} kg ({:.2} kg vehicle + {:.2} kg payload) cannot take off: four rotors lift at most {max:.3} kg at w_max = {} rad/s (eq 13: 4 k_f w_max^2 / g, k_f = {} N s^2, g = {} m/s^2), so arming will be refused",
            p.mass_kg, cfg.run.payload_kg, p.omega_max_rad_s, p.thrust_coeff, p.gravity_m_s2
        )
    })
}

/// The `[run.realtime.<node>]` table of `node`.
pub fn realtime_config(cfg: &Config, node: NodeName) -> &RtConfig {
    let rt = &cfg.run.realtime;
    match node {
        NodeName::Plant => &rt.plant,
        NodeName::Sensors => &rt.sensors,
        NodeName::Control => &rt.control,
        NodeName::Actuators => &rt.actuators,
    }
}

/// The priority of the actuators' Tic thread: one below the actuators loop's `SCHED_FIFO`
/// priority (at least 1), so serial waits never preempt the loop that commands the ESCs;
/// `None` (the thread keeps `SCHED_OTHER`) when the loop is not under `SCHED_FIFO`.
pub fn tic_thread_priority(actuators: &RtConfig) -> Option<u8> {
    actuators
        .sched_fifo_priority
        .map(|p| p.saturating_sub(1).max(1))
}

/// What every node needs: the config, the services and a stop flag.
pub struct NodeContext {
    /// Resolved configuration.
    pub cfg: Config,
    /// Services of this run.
    pub services: ServiceSet,
    /// Set by SIGINT/SIGTERM.
    pub stop: Arc<AtomicBool>,
    node: NodeId,
    events: crate::ipc::services::SamplePublisher<Event>,
    rt: Option<KernelRt>,
}

impl NodeContext {
    /// Opens the services of run `prefix` for `node`.
    pub fn new(cfg: Config, prefix: &str, node: NodeName, stop: Arc<AtomicBool>) -> Result<Self> {
        let services = ServiceSet::builder()
            .prefix(prefix)
            .node_name(format!("valhil-{}", node.name()))
            .build()
            .with_context(|| format!("opening the services of run `{prefix}`"))?;
        let events = services.publisher::<Event>(Stream::Events)?;
        Ok(Self {
            cfg,
            services,
            stop,
            node: node.id(),
            events,
            rt: None,
        })
    }

    /// Publishes an event (and prints it on stderr).
    pub fn event(&mut self, level: EventLevel, code: u32, message: &str) {
        eprintln!("[{}] {:?}: {message}", self.node, level);
        let _ = self
            .events
            .publish_stamped(Event::new(level, code, self.node, message));
    }

    /// A publisher of this node's loop health.
    fn health_publisher(&self) -> Result<HealthPublisher> {
        Ok(HealthPublisher {
            publisher: self
                .services
                .publisher::<LoopHealth>(Stream::Health(self.node))?,
            node: self.node,
            rt: self.rt.clone(),
        })
    }

    /// Applies `[run.realtime.<node>]` on the calling thread, the one that runs the node's
    /// loop (so the loop itself is built without a real-time request), and reads back what
    /// the kernel reports. Under `strict`, a refused step is an error naming the key.
    fn apply_realtime(&mut self, node: NodeName) -> Result<KernelRt> {
        let rt = realtime_config(&self.cfg, node).clone();
        rt.apply()
            .with_context(|| format!("config key `run.realtime.{}`", node.name()))?;
        let k = KernelRt::of_this_thread();
        self.rt = Some(k.clone());
        Ok(k)
    }

    fn fixed_loop(&self, rate_hz: f64) -> Result<FixedRateLoop> {
        Ok(FixedRateLoop::builder()
            .rate_hz(rate_hz)
            .miss_policy(MissPolicy::Skip)
            .health_interval(Duration::from_millis(500))
            .stop_flag(self.stop.clone())
            .build()?)
    }

    fn bus(&self) -> Result<Box<dyn CanBus + Send>> {
        let spec = &self.cfg.run.bus;
        let opts = BusOptions::default();
        open_bus(spec, &opts)
            .with_context(|| format!("opening CAN bus `{spec}` (config key run.bus)"))
    }
}

/// Publishes a node's [`crate::rtloop::LoopHealth`] as a [`LoopHealth`] sample.
struct HealthPublisher {
    publisher: crate::ipc::services::SamplePublisher<LoopHealth>,
    node: NodeId,
    rt: Option<KernelRt>,
}

impl HealthPublisher {
    fn publish(&mut self, h: &crate::rtloop::LoopHealth) {
        let s = LoopHealth {
            period_ns: h.period_ns,
            measured_rate_hz: h.measured_rate_hz,
            jitter: samples::DurationStats {
                min_ns: h.jitter_min_ns,
                median_ns: h.jitter_median_ns,
                p99_ns: h.jitter_p99_ns,
                max_ns: h.jitter_max_ns,
            },
            exec: samples::DurationStats {
                min_ns: h.exec_min_ns as i64,
                median_ns: h.exec_median_ns as i64,
                p99_ns: h.exec_p99_ns as i64,
                max_ns: h.exec_max_ns as i64,
            },
            deadline_misses: h.deadline_misses,
            overruns: h.overruns,
            ticks: h.ticks,
            node: self.node.code(),
            rt_mlocked: u8::from(self.rt.as_ref().is_some_and(KernelRt::mlocked)),
            rt_policy: self.rt.as_ref().map_or(-1, |r| r.policy),
            rt_priority: self.rt.as_ref().map_or(0, |r| r.priority),
            rt_affinity_mask: self.rt.as_ref().map_or(0, KernelRt::affinity_mask),
            ..LoopHealth::default()
        };
        let _ = self.publisher.publish_stamped(s);
    }
}

/// Runs `node` until its stop flag is set. `tic_port` overrides the Tic port (the plant's
/// pty, passed by `valhil run`).
pub fn run_node(ctx: &mut NodeContext, node: NodeName, tic_port: Option<String>) -> Result<()> {
    let rt = match ctx.apply_realtime(node) {
        Ok(rt) => rt,
        Err(e) => {
            ctx.event(
                EventLevel::Error,
                samples::event_code::NODE_STOP,
                &format!("{} node failed: {e:#}", node.name()),
            );
            return Err(e);
        }
    };
    ctx.event(
        EventLevel::Info,
        samples::event_code::NODE_START,
        &format!("{} node started; {}", node.name(), rt.describe()),
    );
    let r = match node {
        NodeName::Plant => plant_node(ctx),
        NodeName::Sensors => sensors_node(ctx),
        NodeName::Control => control_node(ctx),
        NodeName::Actuators => actuators_node(ctx, tic_port),
    };
    match &r {
        Ok(()) => ctx.event(
            EventLevel::Info,
            samples::event_code::NODE_STOP,
            &format!("{} node stopped", node.name()),
        ),
        Err(e) => ctx.event(
            EventLevel::Error,
            samples::event_code::NODE_STOP,
            &format!("{} node failed: {e:#}", node.name()),
        ),
    }
    r
}

fn plant_node(ctx: &mut NodeContext) -> Result<()> {
    let cfg = ctx.cfg.clone();
    anyhow::ensure!(
        cfg.run.simulated_plant,
        "config key run.simulated_plant is false: there is no plant to run"
    );
    let mut params = cfg.plant.clone();
    params.mass_kg = run_mass_kg(&cfg);
    // The emulated Tic boards move the arms at their own configured speed and acceleration.
    params.stepper.max_speed_m_s = f64::INFINITY;
    params.stepper.max_accel_m_s2 = f64::INFINITY;
    let airframe = cfg.run.airframe;
    let dt_s = 1.0 / cfg.run.rates.plant_hz;
    let start_xy = cfg
        .mission
        .waypoints_m
        .first()
        .copied()
        .unwrap_or([0.0, 0.0]);
    let mut plant = Plant::builder(params.clone(), airframe)
        .dt_s(dt_s)
        .start(valhil_plant::dynamics::RigidBodyState::at_rest(
            Vector3::new(start_xy[0], start_xy[1], 0.0),
        ))
        .build()?;
    let mut esc_bus = ctx.bus()?;
    let mut sensor_bus = ctx.bus()?;
    let mut escs = EmulatedEscs::new(cfg.run.emulated_esc.clone())?;
    let mut sensors = EmulatedSensors::new(cfg.run.emulated_sensors.clone())?;
    let tic = &cfg.run.tic;
    let mut tics = if tic.ports.iter().any(|p| p == "emulated") {
        let emu = TicPtyEmulator::new(TicBus::with_devices(4, EmulatedTicConfig::default()))
            .context("creating the emulated Tic boards' pty")?;
        // `valhil run` reads this line to hand the pty to the actuator node.
        println!("tic-pty {}", emu.slave_path().display());
        use std::io::Write;
        let _ = std::io::stdout().flush();
        Some(emu)
    } else {
        None
    };
    let mut truth_pub = ctx.services.publisher::<PlantTruth>(Stream::Truth)?;
    let mut lp = ctx.fixed_loop(cfg.run.rates.plant_hz)?;
    let start_ns = samples::now_ns();
    let nominal = params.arms.nominal_m();
    let mut arms_m = [nominal; 4];
    let mut crashed_reported = false;
    let mut error: Option<anyhow::Error> = None;
    let mut hp = ctx.health_publisher()?;
    lp.run_with_health(
        |tick| {
            let now = tick.wake_ns;
            if let Err(e) = escs.poll(esc_bus.as_mut(), now) {
                error = Some(e.into());
                return ControlFlow::Break(());
            }
            // A crashed vehicle stays on the ground: its rotors are stopped.
            let w_cmd = if crashed_reported {
                [0.0; 4]
            } else {
                escs.commanded_rad_s(now)
            };
            if let Some(t) = tics.as_mut() {
                if let Err(e) = t.poll(now.saturating_sub(start_ns)) {
                    error = Some(anyhow::Error::new(e).context("serving the Tic pty"));
                    return ControlFlow::Break(());
                }
                for (i, d) in cfg.run.tic.device_numbers.iter().enumerate() {
                    if let Some(b) = t.bus().board(*d) {
                        let steps = b.current_position();
                        arms_m[i] =
                            (f64::from(steps) - f64::from(tic.zero_offset_steps)) / tic.steps_per_m;
                    }
                }
            }
            let demand = ActuatorDemand {
                rotor_speed_rad_s: w_cmd,
                arm_m: arms_m,
            };
            for _ in 0..=tick.skipped {
                plant.step(&demand);
            }
            escs.set_measured_rad_s(plant.rotor_speeds_rad_s());
            let s = plant.state();
            let f = plant.specific_force_body_m_s2();
            sensors.set_truth(
                SensorTruth {
                    position_m: s.position_m.into(),
                    velocity_m_s: s.velocity_m_s.into(),
                    euler_rad: s.euler_rad.into(),
                    euler_rate_rad_s: s.euler_rate_rad_s.into(),
                    specific_force_body_m_s2: f.into(),
                },
                now,
            );
            if let Err(e) = sensors.poll(sensor_bus.as_mut(), now) {
                error = Some(e.into());
                return ControlFlow::Break(());
            }
            let c = plant.contact();
            let u = plant.inputs();
            let _ = truth_pub.publish_stamped(PlantTruth {
                sim_time_s: plant.time_s(),
                position_m: s.position_m.into(),
                velocity_m_s: s.velocity_m_s.into(),
                attitude_rad: s.euler_rad.into(),
                rates_rad_s: s.euler_rate_rad_s.into(),
                rotor_speed_rad_s: plant.rotor_speeds_rad_s(),
                arm_m: plant.arm_lengths_m(),
                inputs: [u.thrust_n, u.torque_nm.x, u.torque_nm.y, u.torque_nm.z],
                on_ground: u8::from(c.on_ground),
                airborne_once: u8::from(c.airborne_once),
                crashed: u8::from(c.crashed),
                ..PlantTruth::default()
            });
            if c.crashed && !crashed_reported {
                crashed_reported = true;
                let td = plant.last_touchdown().unwrap_or_default();
                let g = params.ground;
                ctx.event(
                    EventLevel::Error,
                    samples::event_code::CRASH,
                    &format!(
                        "plant crashed: touchdown {:.2} m/s, tilt {:.3} rad (limits {:.2} m/s, {:.3} rad)",
                        td.speed_m_s, td.tilt_rad, g.crash_speed_m_s, g.crash_tilt_rad
                    ),
                );
            }
            ControlFlow::Continue(())
        },
        |h| hp.publish(h),
    )?;
    error.map_or(Ok(()), Err)
}

fn sensors_node(ctx: &mut NodeContext) -> Result<()> {
    let cfg = ctx.cfg.clone();
    let mut bus = ctx.bus()?;
    let mut reader = SensorReader::new(cfg.run.sensor_reader.clone())?;
    let mut state_pub = ctx.services.publisher::<StateEstimate>(Stream::State)?;
    let mut lp = ctx.fixed_loop(cfg.run.rates.sensors_hz)?;
    let mut error: Option<anyhow::Error> = None;
    let mut hp = ctx.health_publisher()?;
    let mut seq = 0u64;
    lp.run_with_health(
        |tick| {
            let now = tick.wake_ns;
            if let Err(e) = reader.poll(bus.as_mut(), now) {
                error = Some(e.into());
                return ControlFlow::Break(());
            }
            if reader.is_fresh(now) {
                let e = reader.estimate();
                seq += 1;
                let _ = state_pub.publish_stamped(StateEstimate {
                    position_m: e.position_m,
                    velocity_m_s: e.velocity_m_s,
                    attitude_rad: e.euler_rad,
                    rates_rad_s: e.euler_rate_rad_s,
                    source_timestamp_ns: e.ahrs.map_or(0, |a| a.received_ns),
                    source_sequence: seq,
                    ..StateEstimate::default()
                });
            }
            ControlFlow::Continue(())
        },
        |h| hp.publish(h),
    )?;
    error.map_or(Ok(()), Err)
}

fn to_ctl_state(s: &StateEstimate) -> CtlState {
    CtlState {
        position_m: Vector3::from(s.position_m),
        velocity_m_s: Vector3::from(s.velocity_m_s),
        euler_rad: Vector3::from(s.attitude_rad),
        euler_rate_rad_s: Vector3::from(s.rates_rad_s),
    }
}

/// A state sample older than this is not flown on (ns).
const STATE_STALE_NS: u64 = 100_000_000;

fn control_node(ctx: &mut NodeContext) -> Result<()> {
    let cfg = ctx.cfg.clone();
    let mut params = cfg.plant.clone();
    params.mass_kg = run_mass_kg(&cfg);
    let airframe = cfg.run.airframe;
    let mut fc = FlightController::new(
        controller_airframe(airframe),
        vehicle_constants(&params),
        &cfg.control,
    )?;
    let mut mission = Mission::new(cfg.mission.clone())?;
    let mut state_sub = ctx.services.subscriber::<StateEstimate>(Stream::State)?;
    let mut feedback_sub = ctx
        .services
        .subscriber::<ActuatorFeedback>(Stream::Feedback)?;
    let mut cmd_pub = ctx.services.publisher::<ActuatorCommand>(Stream::Command)?;
    let (incarnation, incarnation_token) = crate::supervision::control_identity_from_env()?;
    let mut sp_pub = ctx.services.publisher::<SetpointSample>(Stream::Setpoint)?;
    let dt_s = 1.0 / cfg.run.rates.control_hz;
    let mut lp = ctx.fixed_loop(cfg.run.rates.control_hz)?;
    let mut last_state: Option<StateEstimate> = None;
    let mut armed = false;
    let mut mission_start_ns: Option<u64> = None;
    let mut hp = ctx.health_publisher()?;
    lp.run_with_health(
        |tick| {
            let now = tick.wake_ns;
            if let Ok(Some(s)) = state_sub.latest() {
                last_state = Some(s);
            }
            if let Ok(Some(f)) = feedback_sub.latest() {
                let now_armed = f.armed != 0;
                if now_armed && !armed {
                    // A new flight: the mission and the integrators start at arming.
                    fc.reset();
                    if mission_start_ns.is_none() {
                        mission_start_ns = Some(now);
                    }
                }
                armed = now_armed;
            }
            let Some(state) = last_state else {
                return ControlFlow::Continue(());
            };
            if now.saturating_sub(state.timestamp_ns) > STATE_STALE_NS {
                return ControlFlow::Continue(());
            }
            let est = to_ctl_state(&state);
            let t_s = mission_start_ns.map_or(0.0, |t0| now.saturating_sub(t0) as f64 * 1e-9);
            let sp: Setpoint = if mission_start_ns.is_some() {
                mission.update(t_s, &est)
            } else {
                Setpoint {
                    position_m: est.position_m,
                    ..Setpoint::default()
                }
            };
            let out = fc.update(&est, &sp, dt_s);
            let sat = &out.mix.saturation;
            let _ = cmd_pub.publish_stamped(ActuatorCommand {
                rotor_speed_rad_s: out.mix.rotor_speed_rad_s,
                arm_m: out.mix.arm_m,
                state_sequence: state.sequence,
                state_timestamp_ns: state.timestamp_ns,
                armed: u8::from(armed),
                motor_saturated: sat.motors.map(u8::from),
                arm_saturated: sat.arms.map(u8::from),
                thrust_saturated: u8::from(sat.thrust),
                torque_saturated: sat.torque.map(u8::from),
                incarnation,
                incarnation_token,
                ..ActuatorCommand::default()
            });
            let _ = sp_pub.publish_stamped(SetpointSample {
                position_m: sp.position_m.into(),
                velocity_m_s: sp.velocity_m_s.into(),
                yaw_rad: sp.yaw_rad,
                phase: if mission_start_ns.is_some() {
                    SetpointSample::phase_code(mission.phase())
                } else {
                    samples::phase_code::TAKE_OFF
                },
                reached_altitude: u8::from(mission.reached_altitude()),
                ..SetpointSample::default()
            });
            ControlFlow::Continue(())
        },
        |h| hp.publish(h),
    )?;
    Ok(())
}

/// What the Tic thread shares with the actuator loop.
#[derive(Debug, Clone, Copy, Default)]
struct TicShared {
    targets_m: [f64; 4],
    measured_m: [f64; 4],
    operation_state: [u8; 4],
    error_bits: [u32; 4],
    failures: [u32; 4],
    faulted: [bool; 4],
}

/// Consecutive failed Tic exchanges that count as a fault.
const TIC_FAILURES_FOR_FAULT: u32 = 5;

/// A set target also resets the Tic's command timeout (1 s by default), so each board's target
/// is sent when it changes and at least this often (ns).
const TIC_RESEND_NS: u64 = 200_000_000;

/// When to send each board its target: when it changed, and when it was last sent
/// [`TIC_RESEND_NS`] ago or longer. Timed on the loop clock, not counted in grid slots: under
/// [`MissPolicy::Skip`] a late loop skips slots, and a resend keyed on every 20th slot could be
/// skipped for longer than the command timeout (it was, under the VM's emulated CPU: the
/// boards timed out, entered safe start, and the failsafe stopped the flight).
#[derive(Debug, Clone, Copy)]
struct TargetResend {
    sent_m: [f64; 4],
    sent_ns: [Option<u64>; 4],
}

impl TargetResend {
    fn new() -> Self {
        Self {
            sent_m: [f64::NAN; 4],
            sent_ns: [None; 4],
        }
    }

    /// Whether board `i` should be sent `target_m` at `now_ns`.
    fn due(&self, i: usize, target_m: f64, now_ns: u64) -> bool {
        target_m.is_finite()
            && (self.sent_ns[i].is_none_or(|t| now_ns.saturating_sub(t) >= TIC_RESEND_NS)
                || (target_m - self.sent_m[i]).abs() > 1e-5)
    }

    /// Board `i` was sent `target_m` at `now_ns`.
    fn sent(&mut self, i: usize, target_m: f64, now_ns: u64) {
        self.sent_m[i] = target_m;
        self.sent_ns[i] = Some(now_ns);
    }
}

/// Sets up the Tic boards: a driver per board, energized, out of safe start, with the
/// stepper limits set, and a status read answered (a few tries, as a loaded machine can miss
/// one response). The error names the arm.
fn tic_init(
    ports: Vec<SharedPort<serialport::TTYPort>>,
    configs: Vec<TicDriverConfig>,
    max_speed_m_s: f64,
    max_accel_m_s2: f64,
) -> Result<Vec<TicDriver<SharedPort<serialport::TTYPort>>>> {
    let mut drivers = Vec::new();
    for (i, (port, c)) in ports.into_iter().zip(configs).enumerate() {
        let arm = i + 1;
        let fail =
            |e: valhil_drivers::tic::TicError| anyhow::anyhow!("Tic board of arm {arm}: {e}");
        let mut d = TicDriver::new(port, c).map_err(fail)?;
        d.energize_and_exit_safe_start().map_err(fail)?;
        if max_speed_m_s.is_finite() {
            d.set_max_speed_m_s(max_speed_m_s)
                .map_err(fail)
                .context("config key plant.stepper.max_speed_m_s")?;
        }
        if max_accel_m_s2.is_finite() {
            d.set_max_accel_m_s2(max_accel_m_s2)
                .map_err(fail)
                .context("config key plant.stepper.max_accel_m_s2")?;
            d.set_max_decel_m_s2(max_accel_m_s2)
                .map_err(fail)
                .context("config key plant.stepper.max_accel_m_s2")?;
        }
        let mut answered = d.read_status().map(|_| ());
        for _ in 1..TIC_FAILURES_FOR_FAULT {
            if answered.is_ok() {
                break;
            }
            answered = d.read_status().map(|_| ());
        }
        answered
            .map_err(fail)
            .context("the board does not answer")?;
        drivers.push(d);
    }
    Ok(drivers)
}

#[allow(clippy::too_many_arguments)]
fn tic_thread(
    ports: Vec<SharedPort<serialport::TTYPort>>,
    configs: Vec<TicDriverConfig>,
    max_speed_m_s: f64,
    max_accel_m_s2: f64,
    shared: Arc<Mutex<TicShared>>,
    stop: Arc<AtomicBool>,
    rt: RtConfig,
    rt_report: std::sync::mpsc::Sender<String>,
    neutral_m: f64,
    started: std::sync::mpsc::SyncSender<std::result::Result<(), String>>,
) -> Result<()> {
    // It inherited the actuators loop's scheduling; set its own (see `tic_thread_priority`).
    if rt.sched_fifo_priority.is_some()
        && let Err(e) = rt
            .apply()
            .context("config key `run.realtime.actuators` (the Tic thread)")
    {
        let _ = started.send(Err(format!("{e:#}")));
        return Err(e);
    }
    let _ = rt_report.send(KernelRt::of_this_thread().describe());
    // The set-up's outcome goes to the actuators node before its loop starts: a board that
    // cannot be set up is a start failure of the node, never a silently dead thread.
    let mut drivers = match tic_init(ports, configs, max_speed_m_s, max_accel_m_s2) {
        Ok(d) => {
            let _ = started.send(Ok(()));
            d
        }
        Err(e) => {
            let _ = started.send(Err(format!("{e:#}")));
            return Err(e);
        }
    };
    let mut lp = FixedRateLoop::builder()
        .rate_hz(100.0)
        .miss_policy(MissPolicy::Skip)
        .stop_flag(stop)
        .build()?;
    let mut resend = TargetResend::new();
    lp.run(|tick| {
        let targets = shared.lock().map(|s| s.targets_m).unwrap_or([f64::NAN; 4]);
        for (i, d) in drivers.iter_mut().enumerate().take(4) {
            if resend.due(i, targets[i], tick.wake_ns) && d.set_target_arm_m(targets[i]).is_ok() {
                resend.sent(i, targets[i], tick.wake_ns);
            }
        }
        // Read one board per tick, so each board is read at 25 Hz: its position three
        // times out of four, its status the fourth.
        let n = drivers.len().max(1) as u64;
        let i = (tick.index % n) as usize;
        let status_round = (tick.index / n).is_multiple_of(4);
        if let Some(d) = drivers.get_mut(i) {
            let ok = if status_round {
                d.read_status().map(|st| {
                    if let Ok(mut s) = shared.lock() {
                        s.operation_state[i] = st.operation_state.to_u8();
                        s.error_bits[i] = st.error_status.0;
                        if st.error_status.0 != 0 && !s.faulted[i] {
                            eprintln!(
                                "[actuators] Error: Tic board of arm {}: error status {} (errors occurred: {})",
                                i + 1,
                                st.error_status.names().join(", "),
                                st.errors_occurred.names().join(", ")
                            );
                        }
                        s.faulted[i] = st.error_status.0 != 0;
                    }
                })
            } else {
                d.read_arm_m().map(|m| {
                    if let Ok(mut s) = shared.lock() {
                        s.measured_m[i] = m;
                    }
                })
            };
            if let Ok(mut s) = shared.lock() {
                match ok {
                    Ok(()) => s.failures[i] = 0,
                    Err(e) => {
                        s.failures[i] += 1;
                        if s.failures[i] >= TIC_FAILURES_FOR_FAULT && !s.faulted[i] {
                            eprintln!(
                                "[actuators] Error: Tic board of arm {}: {} failed exchanges in a row, the last: {e}",
                                i + 1,
                                s.failures[i]
                            );
                            s.faulted[i] = true;
                        }
                    }
                }
            }
        }
        ControlFlow::Continue(())
    })?;
    // Stopped (Ctrl-C, SIGTERM, the supervisor gone): leave the arms at neutral.
    for d in &mut drivers {
        let _ = d.set_target_arm_m(neutral_m);
    }
    Ok(())
}

fn actuators_node(ctx: &mut NodeContext, tic_port: Option<String>) -> Result<()> {
    let cfg = ctx.cfg.clone();
    let bus = ctx.bus()?;
    let mut esc = EscDriver::new(bus, cfg.run.esc.clone())?;
    let mut cmd_sub = ctx
        .services
        .subscriber::<ActuatorCommand>(Stream::Command)?;
    let mut op_sub = ctx
        .services
        .subscriber::<OperatorCommand>(Stream::Operator)?;
    let mut fb_pub = ctx
        .services
        .publisher::<ActuatorFeedback>(Stream::Feedback)?;
    let mut state_sub = ctx.services.subscriber::<StateEstimate>(Stream::State)?;
    let neutral = cfg.plant.arms.nominal_m();
    let watchdog_ns = (cfg.run.watchdog_timeout_s * 1e9) as u64;
    let mut safety =
        Safety::new(watchdog_ns, neutral).with_max_rotor_speed(cfg.plant.omega_max_rad_s);
    let mass_kg = run_mass_kg(&cfg);
    let max_liftable_kg = max_liftable_mass_kg(&cfg.plant);
    let mut guard = crate::supervision::CommandGuard::from_env()?;
    let val = cfg.run.airframe == Airframe::Val;

    // Tic boards: in a thread of their own, so serial waits never stall the loop.
    let tic = &cfg.run.tic;
    let port_paths: Vec<String> = tic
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
    let shared = Arc::new(Mutex::new(TicShared {
        targets_m: [neutral; 4],
        measured_m: [neutral; 4],
        ..TicShared::default()
    }));
    let mut tic_handle = None;
    let (rt_tx, rt_rx) = std::sync::mpsc::channel::<String>();
    if val {
        anyhow::ensure!(
            port_paths.iter().all(|p| !p.is_empty()),
            "config key run.tic.ports says `emulated`, but no pty was given (run through `valhil run`, or pass --tic-port)"
        );
        let mut opened = Vec::new();
        for p in &port_paths {
            let port = open_serial(p, tic.baud)
                .with_context(|| format!("opening Tic port {p} (config key run.tic.ports)"))?;
            opened.push(SharedPort::new(port));
        }
        let ports: Vec<SharedPort<serialport::TTYPort>> = (0..4)
            .map(|i| opened[if opened.len() == 4 { i } else { 0 }].clone())
            .collect();
        let configs = cfg.run.tic_driver_configs(&cfg.plant);
        let (sh, st) = (shared.clone(), ctx.stop.clone());
        let (vmax, amax) = (
            cfg.plant.stepper.max_speed_m_s,
            cfg.plant.stepper.max_accel_m_s2,
        );
        let tic_rt = RtConfig {
            sched_fifo_priority: tic_thread_priority(&cfg.run.realtime.actuators),
            strict: cfg.run.realtime.actuators.strict,
            ..RtConfig::default()
        };
        let (started_tx, started_rx) = std::sync::mpsc::sync_channel(1);
        let handle = std::thread::spawn(move || {
            tic_thread(
                ports, configs, vmax, amax, sh, st, tic_rt, rt_tx, neutral, started_tx,
            )
        });
        // Wait for the boards before the loop starts. Bounded: each exchange of the set-up
        // waits at most run.tic.response_timeout_ms (<= 10 s by its range).
        let per_board_ms = tic
            .response_timeout_ms
            .saturating_mul(u64::from(TIC_FAILURES_FOR_FAULT) + 1);
        let wait = Duration::from_millis(per_board_ms.saturating_mul(4)) + Duration::from_secs(5);
        match started_rx.recv_timeout(wait) {
            Ok(Ok(())) => {}
            Ok(Err(e)) => {
                let _ = handle.join();
                anyhow::bail!("the Tic boards failed to start: {e}");
            }
            Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => {
                let _ = handle.join();
                anyhow::bail!("the Tic boards failed to start: the Tic thread panicked");
            }
            Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {
                ctx.stop.store(true, Ordering::SeqCst);
                anyhow::bail!(
                    "the Tic boards failed to start: no outcome within {} s",
                    wait.as_secs()
                );
            }
        }
        tic_handle = Some(handle);
    }

    let mut lp = ctx.fixed_loop(cfg.run.rates.actuators_hz)?;
    let start_ns = samples::now_ns();
    let mut last_seq: Option<u64> = None;
    // Auto-arm is a standing request, granted at the first tick the pre-arm check passes (the
    // ESCs need a moment to report); an operator's request is checked at its tick only.
    let mut auto_arm_pending = cfg.run.auto_arm;
    let mut last_refusal: Option<u32> = None;
    let mut last_state: Option<StateEstimate> = None;
    let mut last_foreign_report_ns: Option<u64> = None;
    let mut error: Option<anyhow::Error> = None;
    let mut hp = ctx.health_publisher()?;
    /// ESCs get this long to report before a missing status counts as lost (ns).
    const ESC_GRACE_NS: u64 = 1_000_000_000;
    lp.run_with_health(
        |tick| {
            let now = tick.wake_ns;
            if let Ok(msg) = rt_rx.try_recv() {
                ctx.event(
                    EventLevel::Info,
                    samples::event_code::NODE_START,
                    &format!("actuators Tic thread: {msg}"),
                );
            }
            let mut operator_arm = false;
            let _ = op_sub.drain(|op| match op.command {
                operator_code::ARM => operator_arm = true,
                operator_code::DISARM => {
                    auto_arm_pending = false;
                    safety.disarm();
                }
                _ => {}
            });
            if let Ok(Some(s)) = state_sub.latest() {
                last_state = Some(s);
            }
            if let Err(e) = esc.tick(now) {
                error = Some(e.into());
                return ControlFlow::Break(());
            }
            let esc_health = esc.esc_health(now);
            if now.saturating_sub(start_ns) > ESC_GRACE_NS {
                for (m, h) in esc_health.iter().enumerate() {
                    if !h.is_alive() {
                        safety.fault(now, FailsafeReason::EscLost { motor: m as u8 + 1 });
                    }
                }
            }
            let tics = shared.lock().map(|s| *s).unwrap_or_default();
            if val {
                for (a, f) in tics.faulted.iter().enumerate() {
                    if *f {
                        safety.fault(now, FailsafeReason::TicFault { arm: a as u8 + 1 });
                    }
                }
            }
            if (operator_arm || auto_arm_pending) && safety.state() != SafetyState::Armed {
                let pre = PreArm {
                    esc_alive: esc_health.map(|h| h.is_alive()),
                    state_age_ns: last_state.map(|s| now.saturating_sub(s.timestamp_ns)),
                    state_limit_ns: STATE_STALE_NS,
                    tics: val.then(|| {
                        std::array::from_fn(|i| (tics.faulted[i], tics.operation_state[i]))
                    }),
                    mass_kg,
                    max_liftable_kg,
                    w_max_rad_s: cfg.plant.omega_max_rad_s,
                };
                match pre_arm_check(&pre) {
                    Ok(()) => {
                        safety.arm(now);
                        auto_arm_pending = false;
                        last_refusal = None;
                    }
                    Err(r) => {
                        // The operator hears every refusal; auto-arm tells each new reason once.
                        if operator_arm || last_refusal != Some(r.code()) {
                            let text = if operator_arm {
                                format!("arming refused: {r}")
                            } else {
                                format!("auto-arm waiting: {r}")
                            };
                            ctx.event(EventLevel::Warn, samples::event_code::ARM_REFUSED, &text);
                        }
                        last_refusal = Some(r.code());
                    }
                }
            }
            // Only a command stamped after the arming instant reaches the ESCs: never the
            // last one a dead or stopped controller left behind.
            let cmd = cmd_sub.latest().ok().flatten().or(cmd_sub.last().copied());
            // Only the control node this run's supervisor started may command (see
            // crate::supervision); anything else counts as no command at all.
            let cmd = cmd.filter(|c| guard.admits(c));
            if last_foreign_report_ns.is_none_or(|t| now.saturating_sub(t) >= 1_000_000_000)
                && let Some(n) = guard.take_unreported()
            {
                last_foreign_report_ns = Some(now);
                ctx.event(
                    EventLevel::Error,
                    samples::event_code::FOREIGN_COMMAND,
                    &format!("refused {n} commands not from this run's control node"),
                );
            }
            let current = cmd.filter(|c| safety.passes(c.timestamp_ns));
            if let Some(c) = &current
                && last_seq != Some(c.sequence)
            {
                last_seq = Some(c.sequence);
                safety.command_received(now);
            }
            let (w, l) =
                current.map_or(([0.0; 4], [neutral; 4]), |c| (c.rotor_speed_rad_s, c.arm_m));
            let out = safety.output(now, &w, &l);
            if let Err(e) = esc.set_speeds(out.rotor_speed_rad_s, now) {
                error = Some(e.into());
                return ControlFlow::Break(());
            }
            if let Ok(mut s) = shared.lock() {
                s.targets_m = out.arm_m;
            }
            for ev in safety.take_events() {
                let (level, text) = match ev {
                    SafetyEvent::Armed => (EventLevel::Info, "armed".to_string()),
                    SafetyEvent::Disarmed => (EventLevel::Info, "disarmed".to_string()),
                    SafetyEvent::Failsafe(r) => (EventLevel::Error, format!("failsafe: {r}")),
                };
                let code = match ev {
                    SafetyEvent::Failsafe(_) => samples::event_code::FAILSAFE,
                    SafetyEvent::Armed => samples::event_code::ARMED,
                    SafetyEvent::Disarmed => samples::event_code::DISARMED,
                };
                ctx.event(level, code, &text);
            }
            let statuses = esc.esc_statuses();
            let mut fb = ActuatorFeedback {
                arm_m: tics.measured_m,
                armed: u8::from(out.armed),
                failsafe_count: safety.failsafes(),
                foreign_commands: guard.refused(),
                ..ActuatorFeedback::default()
            };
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
            if let SafetyState::Failsafe { reason, .. } = safety.state() {
                fb.failsafe = 1;
                fb.failsafe_reason = match reason {
                    FailsafeReason::CommandTimeout => samples::failsafe_reason::COMMAND_STALE,
                    FailsafeReason::EscLost { .. } => samples::failsafe_reason::ESC_LOST,
                    FailsafeReason::TicFault { .. } => samples::failsafe_reason::DEVICE_ERROR,
                    FailsafeReason::Operator => samples::failsafe_reason::OPERATOR,
                };
            }
            let _ = fb_pub.publish_stamped(fb);
            ControlFlow::Continue(())
        },
        |h| hp.publish(h),
    )?;
    // Whatever happened, leave the rotors stopped.
    let _ = esc.disarm(samples::now_ns());
    ctx.stop.store(true, Ordering::SeqCst);
    if let Some(h) = tic_handle {
        match h.join() {
            Ok(r) => r?,
            Err(_) => anyhow::bail!("the Tic thread panicked"),
        }
    }
    error.map_or(Ok(()), Err)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A late 100 Hz loop that skips slots so that it never runs a multiple of 20 still sends
    /// an unchanged target at least every `TIC_RESEND_NS`, well inside the Tic's 1 s command
    /// timeout; a changed target goes out at once; a NaN target never.
    #[test]
    fn tic_targets_are_resent_on_time_not_on_slots() {
        let period_ns = 10_000_000;
        let mut r = TargetResend::new();
        let mut sends = Vec::new();
        // Slots 1, 4, 7, ...: every third slot, none a multiple of 20 before slot 40.
        for index in (1..40u64).step_by(3) {
            let now = index * period_ns;
            if r.due(0, 0.2, now) {
                r.sent(0, 0.2, now);
                sends.push(index);
            }
        }
        assert_eq!(sends, [1, 22]);
        let now = 40 * period_ns;
        assert!(!r.due(0, 0.2, now));
        assert!(r.due(0, 0.21, now));
        assert!(!r.due(1, f64::NAN, now));
        assert!(r.due(1, 0.2, now));
    }
}
