//! # valhil-plant
//!
//! The simulated VAL and standard quadrotors of "Payload Capability of VAL-Quadrotor Based on
//! PID Controller" (`shared/paper.md`): the 6-DOF rigid body of eqs 10 to 12, the rotor and
//! stepper models, ground contact, the sensor model and a fixed-step RK4 integrator.
//!
//! Pure code: no I/O, no threads, no clocks. The experiments step it faster than real time;
//! the HIL plant node steps it in real time.
//!
//! ```
//! use valhil_plant::prelude::*;
//! let params = PlantParams::with_mass(3.37);
//! let mut plant = Plant::builder(params, Airframe::Val).build()?; // on the ground
//! plant.step(&ActuatorDemand { rotor_speed_rad_s: [500.0; 4], arm_m: [0.25; 4] });
//! assert!(plant.state().position_m.z > 0.0); // 500 rad/s lifts 3.37 kg, barely
//! # Ok::<(), valhil_plant::params::ParamError>(())
//! ```

pub mod actuators;
pub mod dynamics;
pub mod params;
pub mod sensors;
pub mod vehicle;

/// Number of motors (and of VAL arms) of the quadrotor, numbered M1..M4 as in the paper; the
/// length of every per-motor array of the plant.
///
/// `valhil_controllers::MOTOR_COUNT` is the controllers' name for the same number (plant and
/// controllers depend on no crate of ours, so each names it); a unit test of
/// `valhil-drivers`, which sees both, fails if the two differ.
pub const MOTOR_COUNT: usize = 4;

pub use vehicle::{ActuatorDemand, Contact, Plant, PlantBuilder, Touchdown};

/// The types most users need.
pub mod prelude {
    pub use crate::dynamics::{Inputs, RigidBodyState};
    pub use crate::params::{Airframe, ArmGeometry, PlantParams};
    pub use crate::sensors::SensorReading;
    pub use crate::vehicle::{ActuatorDemand, Contact, Plant, PlantBuilder};
}
