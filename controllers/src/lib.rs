//! # valhil-controllers
//!
//! The control stack of the VAL quadrotor paper (section III): a [`pid::Pid`] with the
//! options a real loop needs, the altitude, attitude and position cascade
//! ([`cascade::FlightController`]), the two mixers ([`mixer::ValMixer`]: arm lengths at one
//! common rotor speed; [`mixer::StandardMixer`]: rotor speeds), a path follower and the
//! mission logic.
//!
//! Pure code: no I/O, no threads, no clocks. The same code runs in the faster-than-real-time
//! experiments and in the real-time control node.
//!
//! ```
//! use nalgebra::Vector3;
//! use valhil_controllers::prelude::*;
//! // The runtime builds these from the plant parameters; here, the paper's 2 kg vehicle.
//! let vehicle = VehicleConstants {
//!     mass_kg: 2.0, gravity_m_s2: 9.81, thrust_coeff: 3.31e-5, drag_coeff: 7.5e-6,
//!     omega_max_rad_s: 500.0, arm_min_m: 0.20, arm_max_m: 0.30, arm_nominal_m: 0.25,
//!     standard_arm_m: 0.25,
//! };
//! let mut fc = FlightController::new(Airframe::Standard, vehicle, &ControlConfig::default())?;
//! let state = StateEstimate::default(); // on the ground
//! let sp = Setpoint { position_m: Vector3::new(0.0, 0.0, 1.0), ..Default::default() };
//! let out = fc.update(&state, &sp, 0.001);
//! assert!(out.requested.thrust_n > 2.0 * 9.81); // climbs
//! # Ok::<(), valhil_controllers::ConfigError>(())
//! ```

use serde::{Deserialize, Serialize};

pub mod cascade;
pub mod mission;
pub mod mixer;
pub mod path;
pub mod pid;

/// Number of motors (and of VAL arms) of the quadrotor, numbered M1..M4 as in the paper; the
/// length of every per-motor array of the mixers.
///
/// `valhil_plant::MOTOR_COUNT` is the plant's name for the same number (controllers and plant
/// depend on no crate of ours, so each names it); a unit test of `valhil-drivers`, which
/// depends on controllers and dev-depends on plant, fails if the two differ.
pub const MOTOR_COUNT: usize = 4;

/// Which airframe a controller drives (mirrors the plant's airframe).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Airframe {
    /// Variable arm length.
    Val,
    /// Standard quadrotor.
    Standard,
}

/// A configuration value that is out of range; `key` names it as in the config file.
///
/// This is the one configuration error of valhil's libraries: the controllers' gains and
/// mission and the drivers' device configurations (`valhil_drivers::config` re-exports it)
/// all return it from their `validate()`. It lives here because of the dependency direction:
/// controllers and plant depend on no crate of ours and drivers sits below both (see
/// ARCHITECTURE.md), so a type both controllers and drivers share can only live in
/// controllers or plant; plant reports its physical parameters with its own
/// `valhil_plant::params::ParamError`, which names them as plant parameters.
///
/// ```
/// use valhil_controllers::ConfigError;
/// let e = ConfigError::new("esc.command_rate_hz", "must be finite and > 0, got 0");
/// assert_eq!(e.to_string(), "config key `esc.command_rate_hz`: must be finite and > 0, got 0");
/// ```
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("config key `{key}`: {reason}")]
pub struct ConfigError {
    /// Dotted key, e.g. `control.val.roll.kp` or `esc.status_node_ids[2]`.
    pub key: String,
    /// What is wrong.
    pub reason: String,
}

impl ConfigError {
    /// An error for `key`.
    pub fn new(key: impl Into<String>, reason: impl Into<String>) -> Self {
        Self {
            key: key.into(),
            reason: reason.into(),
        }
    }
}

/// What the controllers assume about the vehicle: its mass and the actuator constants.
///
/// The controllers take these as input and hold no values of their own: the one source of the
/// vehicle's numbers is the plant parameters (`valhil_plant::params::PlantParams`, the paper's
/// values by default, overridden by the config's `[plant]` table, which is also what a
/// hardware config sets). The runtime turns them into `VehicleConstants` in one function
/// (`vehicle_constants` in the runtime's config module, a crate that sees both controllers and
/// plant). There is deliberately no `Default`, so no stale copy of the plant's numbers can be
/// used by accident.
///
/// ```
/// use valhil_controllers::VehicleConstants;
/// let v = VehicleConstants {
///     mass_kg: 2.0, gravity_m_s2: 9.81, thrust_coeff: 3.31e-5, drag_coeff: 7.5e-6,
///     omega_max_rad_s: 500.0, arm_min_m: 0.20, arm_max_m: 0.30, arm_nominal_m: 0.25,
///     standard_arm_m: 0.25,
/// };
/// assert!((v.hover_omega_rad_s() - 384.95).abs() < 0.01); // eq 13, Table II
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VehicleConstants {
    /// Total mass (kg).
    pub mass_kg: f64,
    /// Gravity (m/s^2).
    pub gravity_m_s2: f64,
    /// Thrust coefficient b (N s^2).
    pub thrust_coeff: f64,
    /// Drag coefficient d (N m s^2).
    pub drag_coeff: f64,
    /// Maximum rotor speed (rad/s).
    pub omega_max_rad_s: f64,
    /// Shortest VAL arm (m).
    pub arm_min_m: f64,
    /// Longest VAL arm (m).
    pub arm_max_m: f64,
    /// Nominal VAL arm (m).
    pub arm_nominal_m: f64,
    /// Fixed arm of the standard airframe (m).
    pub standard_arm_m: f64,
}

impl VehicleConstants {
    /// Checks the constants.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let pos = |k: &str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(ConfigError::new(
                    format!("vehicle.{k}"),
                    format!("must be finite and > 0, got {v}"),
                ))
            }
        };
        pos("mass_kg", self.mass_kg)?;
        pos("gravity_m_s2", self.gravity_m_s2)?;
        pos("thrust_coeff", self.thrust_coeff)?;
        pos("omega_max_rad_s", self.omega_max_rad_s)?;
        pos("arm_min_m", self.arm_min_m)?;
        pos("standard_arm_m", self.standard_arm_m)?;
        if !(self.arm_min_m <= self.arm_nominal_m && self.arm_nominal_m <= self.arm_max_m) {
            return Err(ConfigError::new(
                "vehicle.arm_nominal_m",
                "must lie within [arm_min_m, arm_max_m]",
            ));
        }
        if !(self.drag_coeff.is_finite() && self.drag_coeff >= 0.0) {
            return Err(ConfigError::new(
                "vehicle.drag_coeff",
                "must be finite and >= 0",
            ));
        }
        Ok(())
    }

    /// Eq 13: hover speed (rad/s).
    pub fn hover_omega_rad_s(&self) -> f64 {
        (self.mass_kg * self.gravity_m_s2 / (MOTOR_COUNT as f64 * self.thrust_coeff)).sqrt()
    }
}

/// The types most users need.
pub mod prelude {
    pub use crate::cascade::{
        AttitudeGains, ControlConfig, ControlOutput, FlightController, Setpoint, StateEstimate,
    };
    pub use crate::mission::{Mission, MissionConfig, Phase};
    pub use crate::mixer::{
        Mixer, MixerOutput, Saturation, StandardMixer, StandardPolicy, ValMixer, Wrench,
    };
    pub use crate::path::{PathFollower, Reference};
    pub use crate::pid::{AntiWindup, DerivativeMode, Pid, PidConfig};
    pub use crate::{Airframe, ConfigError, VehicleConstants};
}

/// Test data: the paper's 2 kg vehicle (section V), for the unit tests of this crate only.
#[cfg(test)]
pub(crate) fn paper_vehicle() -> VehicleConstants {
    VehicleConstants {
        mass_kg: 2.0,
        gravity_m_s2: 9.81,
        thrust_coeff: 3.31e-5,
        drag_coeff: 7.5e-6,
        omega_max_rad_s: 500.0,
        arm_min_m: 0.20,
        arm_max_m: 0.30,
        arm_nominal_m: 0.25,
        standard_arm_m: 0.25,
    }
}
