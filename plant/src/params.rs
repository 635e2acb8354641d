//! Physical parameters of the vehicle, with the paper's defaults (section V of
//! "Payload Capability of VAL-Quadrotor Based on PID Controller"; see `shared/paper.md`).
//!
//! Every struct deserializes from TOML with `deny_unknown_fields`, and every missing key takes
//! the paper's value, so a config file only lists what it changes.

use crate::MOTOR_COUNT;
use serde::{Deserialize, Serialize};

/// Which airframe the input equations (eq 12) describe.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Airframe {
    /// Variable arm length: one common rotor speed, attitude by arm lengths.
    Val,
    /// Standard quadrotor: fixed arms, attitude by differential rotor speeds.
    Standard,
}

impl Airframe {
    /// Both airframes, VAL first.
    pub const ALL: [Airframe; 2] = [Airframe::Val, Airframe::Standard];

    /// Lower-case name, as used in config files and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Airframe::Val => "val",
            Airframe::Standard => "standard",
        }
    }
}

impl std::fmt::Display for Airframe {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Airframe {
    type Err = ParamError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "val" => Ok(Airframe::Val),
            "standard" => Ok(Airframe::Standard),
            other => Err(ParamError::new(
                "airframe",
                format!("`{other}` is not an airframe (expected `val` or `standard`)"),
            )),
        }
    }
}

/// A parameter that is out of its valid range; `key` names it as in the TOML file.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("plant parameter `{key}`: {reason}")]
pub struct ParamError {
    /// Dotted key, e.g. `plant.arms.dl`.
    pub key: String,
    /// What is wrong with it.
    pub reason: String,
}

impl ParamError {
    /// Builds an error for `key`.
    pub fn new(key: impl Into<String>, reason: impl Into<String>) -> Self {
        Self {
            key: key.into(),
            reason: reason.into(),
        }
    }
}

fn positive(key: &str, v: f64) -> Result<(), ParamError> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(ParamError::new(
            key,
            format!("must be finite and > 0, got {v}"),
        ))
    }
}

fn non_negative(key: &str, v: f64) -> Result<(), ParamError> {
    if v.is_finite() && v >= 0.0 {
        Ok(())
    } else {
        Err(ParamError::new(
            key,
            format!("must be finite and >= 0, got {v}"),
        ))
    }
}

/// Arm geometry of the VAL airframe, eqs 29 and 30 of the paper.
///
/// ```
/// use valhil_plant::params::ArmGeometry;
/// let arms = ArmGeometry::default(); // dL = 0.25: Table I, first row
/// assert!((arms.l_max_m() - 0.30).abs() < 1e-12);
/// assert!((arms.l_min_m() - 0.20).abs() < 1e-12);
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ArmGeometry {
    /// Fixed arm length l_f (m).
    pub fixed_arm_m: f64,
    /// Motor diameter l_m (m).
    pub motor_diameter_m: f64,
    /// Slide margin l (m).
    pub slide_margin_m: f64,
    /// Fraction of travel dL (dimensionless, 0 < dL <= 0.25 in the paper). Not a speed.
    pub dl: f64,
}

impl Default for ArmGeometry {
    fn default() -> Self {
        Self {
            fixed_arm_m: 0.175,
            motor_diameter_m: 0.025,
            slide_margin_m: 0.05,
            dl: 0.25,
        }
    }
}

impl ArmGeometry {
    /// Geometry with the paper's lengths and another dL.
    pub fn with_dl(dl: f64) -> Self {
        Self {
            dl,
            ..Self::default()
        }
    }

    /// Nominal ("normal") arm length l_f + l_m + l (m).
    pub fn nominal_m(&self) -> f64 {
        self.fixed_arm_m + self.motor_diameter_m + self.slide_margin_m
    }

    /// Eq 29: L_max = (l_f + l_m + l) + dL (l_f + l_m).
    pub fn l_max_m(&self) -> f64 {
        self.nominal_m() + self.dl * (self.fixed_arm_m + self.motor_diameter_m)
    }

    /// Eq 30: L_min = (l_f + l_m + l) - dL (l_f + l_m).
    pub fn l_min_m(&self) -> f64 {
        self.nominal_m() - self.dl * (self.fixed_arm_m + self.motor_diameter_m)
    }

    /// Checks the geometry; `prefix` is the key path of this table.
    pub fn validate(&self, prefix: &str) -> Result<(), ParamError> {
        positive(&format!("{prefix}.fixed_arm_m"), self.fixed_arm_m)?;
        non_negative(&format!("{prefix}.motor_diameter_m"), self.motor_diameter_m)?;
        non_negative(&format!("{prefix}.slide_margin_m"), self.slide_margin_m)?;
        non_negative(&format!("{prefix}.dl"), self.dl)?;
        if self.l_min_m() <= 0.0 {
            return Err(ParamError::new(
                format!("{prefix}.dl"),
                format!("dL = {} makes L_min <= 0", self.dl),
            ));
        }
        Ok(())
    }
}

/// Rotor speed dynamics.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RotorParams {
    /// First-order lag time constant (s); 0 means the rotor follows its command at once
    /// (the paper's model).
    pub time_constant_s: f64,
}

impl Default for RotorParams {
    fn default() -> Self {
        Self {
            time_constant_s: 0.0,
        }
    }
}

/// Stepper (arm slide) dynamics.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StepperParams {
    /// Maximum slew speed of an arm (m/s). `inf` gives the paper's instantaneous arms.
    pub max_speed_m_s: f64,
    /// Maximum acceleration of an arm (m/s^2). `inf` for none.
    pub max_accel_m_s2: f64,
}

impl Default for StepperParams {
    fn default() -> Self {
        Self {
            max_speed_m_s: 0.1,
            max_accel_m_s2: 2.0,
        }
    }
}

/// Sensor model: ideal by default; optional white noise and a transport delay.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SensorParams {
    /// Standard deviation of position noise (m).
    pub position_noise_m: f64,
    /// Standard deviation of velocity noise (m/s).
    pub velocity_noise_m_s: f64,
    /// Standard deviation of attitude noise (rad).
    pub attitude_noise_rad: f64,
    /// Standard deviation of angular-rate noise (rad/s).
    pub rate_noise_rad_s: f64,
    /// Delay between truth and measurement (s), rounded to whole plant steps.
    pub delay_s: f64,
    /// Seed of the noise generator (runs are reproducible).
    pub seed: u64,
}

impl Default for SensorParams {
    fn default() -> Self {
        Self {
            position_noise_m: 0.0,
            velocity_noise_m_s: 0.0,
            attitude_noise_rad: 0.0,
            rate_noise_rad_s: 0.0,
            delay_s: 0.0,
            seed: 1,
        }
    }
}

impl SensorParams {
    /// True when the sensors return the truth.
    pub fn is_ideal(&self) -> bool {
        self.position_noise_m == 0.0
            && self.velocity_noise_m_s == 0.0
            && self.attitude_noise_rad == 0.0
            && self.rate_noise_rad_s == 0.0
            && self.delay_s == 0.0
    }
}

/// Ground contact at z = 0.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GroundParams {
    /// Touching down faster than this (m/s, vertical) counts as a crash.
    pub crash_speed_m_s: f64,
    /// Touching down tilted more than this (rad, roll or pitch) counts as a crash.
    pub crash_tilt_rad: f64,
}

impl Default for GroundParams {
    fn default() -> Self {
        Self {
            crash_speed_m_s: 2.0,
            crash_tilt_rad: 0.5,
        }
    }
}

/// Every physical parameter of the plant, with the paper's defaults.
///
/// ```
/// use valhil_plant::params::PlantParams;
/// let p: PlantParams = toml::from_str("mass_kg = 3.37").unwrap();
/// assert_eq!(p.mass_kg, 3.37);
/// assert_eq!(p.thrust_coeff, 3.31e-5); // the rest keeps the paper's values
/// assert!(toml::from_str::<PlantParams>("mass = 3").is_err()); // unknown keys are rejected
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PlantParams {
    /// Total mass M including payload (kg). The paper's base vehicle is 2 kg.
    pub mass_kg: f64,
    /// Gravity g (m/s^2).
    pub gravity_m_s2: f64,
    /// Thrust coefficient b (N s^2): f_i = b w_i^2.
    pub thrust_coeff: f64,
    /// Drag (yaw) coefficient d (N m s^2).
    pub drag_coeff: f64,
    /// Ixx, Iyy, Izz (N m s^2/rad, i.e. kg m^2) at nominal arm length.
    pub inertia_kg_m2: [f64; 3],
    /// k1, k2, k3: translational drag (N s/m).
    pub translational_drag_n_s_m: [f64; 3],
    /// k4, k5, k6: rotational drag (N m s/rad).
    pub rotational_drag_nm_s_rad: [f64; 3],
    /// Maximum rotor speed w_max (rad/s), both airframes.
    pub omega_max_rad_s: f64,
    /// Fixed arm length of the standard airframe (m).
    pub standard_arm_m: f64,
    /// VAL arm geometry (eqs 29, 30).
    pub arms: ArmGeometry,
    /// Rotor speed model.
    pub rotor: RotorParams,
    /// Stepper model of the VAL arms.
    pub stepper: StepperParams,
    /// Sensor model.
    pub sensors: SensorParams,
    /// Ground contact.
    pub ground: GroundParams,
    /// Mass of one motor with its propeller (kg); used only by the two options below.
    pub motor_mass_kg: f64,
    /// Option: the centre of mass moves with the motor masses as the arms slide, which
    /// shortens the thrust moment arms about the true centre of mass. Off in the paper.
    pub com_shift: bool,
    /// Option: inertia changes with arm length (motor point masses). Off in the paper.
    pub arm_inertia: bool,
}

impl Default for PlantParams {
    fn default() -> Self {
        Self {
            mass_kg: 2.0,
            gravity_m_s2: 9.81,
            thrust_coeff: 3.31e-5,
            drag_coeff: 7.5e-6,
            inertia_kg_m2: [1.25, 1.25, 2.5],
            translational_drag_n_s_m: [0.010; 3],
            rotational_drag_nm_s_rad: [0.12; 3],
            omega_max_rad_s: 500.0,
            standard_arm_m: 0.25,
            arms: ArmGeometry::default(),
            rotor: RotorParams::default(),
            stepper: StepperParams::default(),
            sensors: SensorParams::default(),
            ground: GroundParams::default(),
            motor_mass_kg: 0.06,
            com_shift: false,
            arm_inertia: false,
        }
    }
}

impl PlantParams {
    /// The paper's parameters at another total mass.
    pub fn with_mass(mass_kg: f64) -> Self {
        Self {
            mass_kg,
            ..Self::default()
        }
    }

    /// Eq 13: the rotor speed at which four rotors carry M g (rad/s).
    ///
    /// ```
    /// use valhil_plant::params::PlantParams;
    /// let w = PlantParams::with_mass(2.0).hover_omega_rad_s();
    /// assert!((w - 385.0).abs() < 1.0); // Table II
    /// ```
    pub fn hover_omega_rad_s(&self) -> f64 {
        (self.mass_kg * self.gravity_m_s2 / (MOTOR_COUNT as f64 * self.thrust_coeff)).sqrt()
    }

    /// Checks every parameter; the error names the key (under `prefix`, e.g. `plant`).
    pub fn validate(&self, prefix: &str) -> Result<(), ParamError> {
        let k = |name: &str| format!("{prefix}.{name}");
        positive(&k("mass_kg"), self.mass_kg)?;
        positive(&k("gravity_m_s2"), self.gravity_m_s2)?;
        positive(&k("thrust_coeff"), self.thrust_coeff)?;
        non_negative(&k("drag_coeff"), self.drag_coeff)?;
        for (i, v) in self.inertia_kg_m2.iter().enumerate() {
            positive(&format!("{}[{i}]", k("inertia_kg_m2")), *v)?;
        }
        for (i, v) in self.translational_drag_n_s_m.iter().enumerate() {
            non_negative(&format!("{}[{i}]", k("translational_drag_n_s_m")), *v)?;
        }
        for (i, v) in self.rotational_drag_nm_s_rad.iter().enumerate() {
            non_negative(&format!("{}[{i}]", k("rotational_drag_nm_s_rad")), *v)?;
        }
        positive(&k("omega_max_rad_s"), self.omega_max_rad_s)?;
        positive(&k("standard_arm_m"), self.standard_arm_m)?;
        self.arms.validate(&k("arms"))?;
        non_negative(&k("rotor.time_constant_s"), self.rotor.time_constant_s)?;
        if self.stepper.max_speed_m_s.is_nan() || self.stepper.max_speed_m_s <= 0.0 {
            return Err(ParamError::new(
                k("stepper.max_speed_m_s"),
                "must be > 0 (inf for instantaneous arms)",
            ));
        }
        if self.stepper.max_accel_m_s2.is_nan() || self.stepper.max_accel_m_s2 <= 0.0 {
            return Err(ParamError::new(
                k("stepper.max_accel_m_s2"),
                "must be > 0 (inf for no limit)",
            ));
        }
        let s = &self.sensors;
        non_negative(&k("sensors.position_noise_m"), s.position_noise_m)?;
        non_negative(&k("sensors.velocity_noise_m_s"), s.velocity_noise_m_s)?;
        non_negative(&k("sensors.attitude_noise_rad"), s.attitude_noise_rad)?;
        non_negative(&k("sensors.rate_noise_rad_s"), s.rate_noise_rad_s)?;
        non_negative(&k("sensors.delay_s"), s.delay_s)?;
        positive(&k("ground.crash_speed_m_s"), self.ground.crash_speed_m_s)?;
        positive(&k("ground.crash_tilt_rad"), self.ground.crash_tilt_rad)?;
        non_negative(&k("motor_mass_kg"), self.motor_mass_kg)?;
        if (self.com_shift || self.arm_inertia)
            && MOTOR_COUNT as f64 * self.motor_mass_kg >= self.mass_kg
        {
            return Err(ParamError::new(
                k("motor_mass_kg"),
                "four motors must weigh less than the whole vehicle",
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn table_one_ranges_are_exact() {
        for (dl, max, min) in [(0.25, 0.30, 0.20), (0.15, 0.28, 0.22), (0.10, 0.27, 0.23)] {
            let a = ArmGeometry::with_dl(dl);
            assert!(
                (a.l_max_m() - max).abs() < 1e-12,
                "dL {dl}: {}",
                a.l_max_m()
            );
            assert!(
                (a.l_min_m() - min).abs() < 1e-12,
                "dL {dl}: {}",
                a.l_min_m()
            );
            assert!((a.nominal_m() - 0.25).abs() < 1e-12);
        }
    }

    #[test]
    fn table_two_within_one_rad_s() {
        for (m, w) in [
            (0.5, 192.0),
            (1.0, 272.0),
            (1.5, 333.0),
            (2.0, 385.0),
            (2.4, 421.0),
            (3.37, 500.0),
        ] {
            let got = PlantParams::with_mass(m).hover_omega_rad_s();
            assert!(
                (got - w).abs() < 1.0,
                "{m} kg: eq 13 gives {got}, Table II {w}"
            );
        }
    }

    #[test]
    fn validation_names_the_key() {
        let mut p = PlantParams::default();
        p.arms.dl = 2.0;
        let e = p.validate("plant").unwrap_err();
        assert_eq!(e.key, "plant.arms.dl");
        let mut p = PlantParams::default();
        p.inertia_kg_m2[2] = -1.0;
        assert_eq!(
            p.validate("plant").unwrap_err().key,
            "plant.inertia_kg_m2[2]"
        );
        assert!(PlantParams::default().validate("plant").is_ok());
    }

    #[test]
    fn toml_overrides_nested_keys_and_rejects_unknown() {
        let p: PlantParams =
            toml::from_str("mass_kg = 3.0\n[stepper]\nmax_speed_m_s = inf\n[arms]\ndl = 0.1\n")
                .unwrap();
        assert_eq!(p.mass_kg, 3.0);
        assert!(p.stepper.max_speed_m_s.is_infinite());
        assert_eq!(p.arms.dl, 0.1);
        assert_eq!(p.arms.fixed_arm_m, 0.175);
        let err = toml::from_str::<PlantParams>("[arms]\nlength = 1\n").unwrap_err();
        assert!(err.to_string().contains("length"), "{err}");
    }
}
