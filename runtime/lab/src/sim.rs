//! Closed-loop simulation in one thread, lockstep and faster than real time: the plant and the
//! very controllers the HIL run uses, stepped together.

use nalgebra::Vector3;
use serde::Serialize;
use valhil_controllers::ConfigError;
use valhil_controllers::cascade::{ControlOutput, FlightController, Setpoint, StateEstimate};
use valhil_controllers::mission::{Mission, Phase};
use valhil_plant::params::{Airframe, PlantParams};
use valhil_plant::sensors::SensorReading;
use valhil_plant::{ActuatorDemand, Plant};

use valhil_core::config::{Config, controller_airframe, vehicle_constants};
pub use valhil_core::metrics::{SaturationFlags, TrackingMetrics, judge};

/// Why a simulation could not start.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// A plant parameter is out of range.
    #[error(transparent)]
    Plant(#[from] valhil_plant::params::ParamError),
    /// A controller or mission setting is out of range.
    #[error(transparent)]
    Control(#[from] ConfigError),
}

/// The controller's view of a measurement.
pub fn estimate(m: &SensorReading) -> StateEstimate {
    StateEstimate {
        position_m: m.state.position_m,
        velocity_m_s: m.state.velocity_m_s,
        euler_rad: m.state.euler_rad,
        euler_rate_rad_s: m.state.euler_rate_rad_s,
    }
}

/// What an observer sees after each control step.
#[derive(Debug, Clone, Copy)]
pub struct StepView<'a> {
    /// Simulation time (s).
    pub time_s: f64,
    /// The plant.
    pub plant: &'a Plant,
    /// The setpoint used.
    pub setpoint: &'a Setpoint,
    /// What the controller computed.
    pub control: &'a ControlOutput,
    /// Mission phase.
    pub phase: Phase,
}

/// A closed loop: plant, controller and mission.
///
/// ```
/// use valhil_core::config::Config;
/// use valhil_lab::sim::ClosedLoop;
/// use valhil_plant::params::Airframe;
/// let mut cfg = Config::default();
/// cfg.plant.mass_kg = 2.0;
/// let mut sim = ClosedLoop::new(&cfg, Airframe::Val).unwrap();
/// for _ in 0..2000 { sim.step(); }
/// assert!(sim.plant().state().position_m.z > 0.0); // taking off
/// ```
pub struct ClosedLoop {
    plant: Plant,
    controller: FlightController,
    mission: Mission,
    control_every: u32,
    counter: u32,
    demand: ActuatorDemand,
    last: ControlOutput,
    setpoint: Setpoint,
    dt_s: f64,
}

impl ClosedLoop {
    /// A closed loop that starts on the ground at the first waypoint.
    pub fn new(cfg: &Config, airframe: Airframe) -> Result<Self, SimError> {
        let start = cfg
            .mission
            .waypoints_m
            .first()
            .copied()
            .unwrap_or([0.0, 0.0]);
        let plant = Plant::builder(cfg.plant.clone(), airframe)
            .dt_s(cfg.sim.dt_s)
            .start(valhil_plant::dynamics::RigidBodyState::at_rest(
                Vector3::new(start[0], start[1], 0.0),
            ))
            .build()?;
        Self::with_plant(cfg, plant)
    }

    /// A closed loop around an existing plant (e.g. one started in hover).
    pub fn with_plant(cfg: &Config, plant: Plant) -> Result<Self, SimError> {
        let vehicle = vehicle_constants(plant.params());
        let controller =
            FlightController::new(controller_airframe(plant.airframe()), vehicle, &cfg.control)?;
        let mission = Mission::new(cfg.mission.clone())?;
        let nominal = plant.params().arms.nominal_m();
        Ok(Self {
            dt_s: plant.dt_s(),
            plant,
            controller,
            mission,
            control_every: cfg.sim.control_every.max(1),
            counter: 0,
            demand: ActuatorDemand {
                rotor_speed_rad_s: [0.0; 4],
                arm_m: [nominal; 4],
            },
            last: ControlOutput::default(),
            setpoint: Setpoint::default(),
        })
    }

    /// One plant step, with a control step first when one is due. Returns true when a control
    /// step ran.
    pub fn step(&mut self) -> bool {
        let ran = self.counter == 0;
        if ran {
            let t = self.plant.time_s();
            let est = estimate(self.plant.measurement());
            self.setpoint = self.mission.update(t, &est);
            let dt = self.dt_s * f64::from(self.control_every);
            self.last = self.controller.update(&est, &self.setpoint, dt);
            self.demand = ActuatorDemand {
                rotor_speed_rad_s: self.last.mix.rotor_speed_rad_s,
                arm_m: self.last.mix.arm_m,
            };
        }
        self.counter = (self.counter + 1) % self.control_every;
        self.plant.step(&self.demand);
        ran
    }

    /// The plant.
    pub fn plant(&self) -> &Plant {
        &self.plant
    }

    /// The mission.
    pub fn mission(&self) -> &Mission {
        &self.mission
    }

    /// The last control output.
    pub fn last_control(&self) -> &ControlOutput {
        &self.last
    }

    /// The last setpoint.
    pub fn setpoint(&self) -> &Setpoint {
        &self.setpoint
    }

    /// A view for observers.
    pub fn view(&self) -> StepView<'_> {
        StepView {
            time_s: self.plant.time_s(),
            plant: &self.plant,
            setpoint: &self.setpoint,
            control: &self.last,
            phase: self.mission.phase(),
        }
    }
}

/// The outcome of one mission flight.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct FlightResult {
    /// `val` or `standard`.
    pub airframe: Airframe,
    /// Total mass (kg).
    pub mass_kg: f64,
    /// Simulated time (s).
    pub duration_s: f64,
    /// Reached the flight altitude during take-off.
    pub reached_altitude: bool,
    /// When it did (s), if it did.
    pub time_to_altitude_s: Option<f64>,
    /// RMS horizontal distance to the reference over path and hold (m).
    pub rms_xy_m: f64,
    /// Largest horizontal distance to the reference over path and hold (m).
    pub max_xy_m: f64,
    /// Largest |z - altitude| over path and hold (m).
    pub max_alt_dev_m: f64,
    /// Fraction of control steps in path and hold with a rotor saturated.
    pub motor_saturation_frac: f64,
    /// Fraction of control steps in path and hold with an arm at a limit.
    pub arm_saturation_frac: f64,
    /// Fraction of control steps in path and hold where the requested torque was not delivered.
    pub torque_saturation_frac: f64,
    /// Touched down hard or tilted.
    pub crashed: bool,
    /// All criteria met.
    pub tracks: bool,
}

/// Flies the configured mission with `airframe` at `cfg.plant.mass_kg`, calling `observe`
/// after every control step.
pub fn fly_mission(
    cfg: &Config,
    airframe: Airframe,
    mut observe: impl FnMut(&StepView<'_>),
) -> Result<FlightResult, SimError> {
    let mut sim = ClosedLoop::new(cfg, airframe)?;
    let alt = cfg.mission.altitude_m;
    let limit_s = cfg.mission.max_duration_s();
    let mut m = TrackingMetrics::default();
    while sim.mission.phase() != Phase::Done && sim.plant.time_s() < limit_s {
        let control_ran = sim.step();
        if control_ran {
            if matches!(sim.mission.phase(), Phase::Path | Phase::Hold) {
                let s = &sim.last.mix.saturation;
                let flags = SaturationFlags {
                    motor: s.any_motor(),
                    arm: s.any_arm(),
                    torque: s.torque.iter().any(|&t| t),
                };
                m.add(
                    &sim.plant.state().position_m,
                    &sim.setpoint.position_m,
                    alt,
                    flags,
                );
            }
            observe(&sim.view());
        }
        if sim.plant.contact().crashed {
            break;
        }
    }
    let crashed = sim.plant.contact().crashed;
    let reached = sim.mission.reached_altitude();
    let (motor, arm, torque) = m.saturation_fractions();
    Ok(FlightResult {
        airframe,
        mass_kg: cfg.plant.mass_kg,
        duration_s: sim.plant.time_s(),
        reached_altitude: reached,
        time_to_altitude_s: sim.mission.reached_at_s(),
        rms_xy_m: m.rms_xy_m(),
        max_xy_m: m.max_xy_m(),
        max_alt_dev_m: m.max_alt_dev_m(),
        motor_saturation_frac: motor,
        arm_saturation_frac: arm,
        torque_saturation_frac: torque,
        crashed,
        tracks: judge(
            &cfg.criteria,
            reached,
            crashed,
            m.rms_xy_m(),
            m.max_xy_m(),
            m.max_alt_dev_m(),
        ),
    })
}

/// A plant hovering at `z_m` at the eq 13 speed.
pub fn hovering_plant(
    params: &PlantParams,
    airframe: Airframe,
    z_m: f64,
    dt_s: f64,
) -> Result<Plant, SimError> {
    Ok(Plant::builder(params.clone(), airframe)
        .dt_s(dt_s)
        .hovering_at(z_m)
        .build()?)
}
