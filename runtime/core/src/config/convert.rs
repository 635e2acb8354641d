//! From the configuration to what the controllers take: the vehicle constants (from the
//! plant parameters, their one source) and the airframe.

use valhil_controllers::VehicleConstants;
use valhil_plant::params::{Airframe, PlantParams};

/// What the controllers assume, from the plant parameters.
pub fn vehicle_constants(p: &PlantParams) -> VehicleConstants {
    VehicleConstants {
        mass_kg: p.mass_kg,
        gravity_m_s2: p.gravity_m_s2,
        thrust_coeff: p.thrust_coeff,
        drag_coeff: p.drag_coeff,
        omega_max_rad_s: p.omega_max_rad_s,
        arm_min_m: p.arms.l_min_m(),
        arm_max_m: p.arms.l_max_m(),
        arm_nominal_m: p.arms.nominal_m(),
        standard_arm_m: p.standard_arm_m,
    }
}

/// The controllers' name for a plant airframe.
pub fn controller_airframe(a: Airframe) -> valhil_controllers::Airframe {
    match a {
        Airframe::Val => valhil_controllers::Airframe::Val,
        Airframe::Standard => valhil_controllers::Airframe::Standard,
    }
}
