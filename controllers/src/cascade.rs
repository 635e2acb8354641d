//! The control cascade of section III: position -> attitude -> mixer, with the altitude loop
//! beside it.
//!
//! - Altitude: a PID on the z error gives a vertical acceleration; the thrust is
//!   `M (g + a_z) / (cos(phi) cos(theta))`: hover feed-forward `M g` and tilt compensation
//!   (bounded by `max_tilt_compensation`).
//! - Position: a PID per horizontal axis gives the desired accelerations (eq 22), turned into
//!   desired roll and pitch by eq 25 and saturated to `|angle| <= max_tilt_rad` (eqs 26-28).
//!   **Sign**: as printed, eq 25 is positive feedback with the translation equations (10); the
//!   consistent small-angle inverse of x'' = g (phi s_psi + theta c_psi),
//!   y'' = g (theta s_psi - phi c_psi) is used instead:
//!   theta_d = (a_x c_psi + a_y s_psi) / g, phi_d = (a_x s_psi - a_y c_psi) / g.
//! - Attitude: a PID per axis whose output is the body torque itself (u2 = u_phi, and so on:
//!   the workable reading of eqs 18 and 20), with the derivative taken from the measured rates.
//! - The mixer of the airframe turns (u1, u2, u3, u4) into actuator commands.
//!
//! The derivative terms of the altitude and position loops act on the error rate by default,
//! using the reference velocity as feed-forward (`error_rate = v_ref - v`); with
//! `derivative = "on_measurement"` they use `-v`. The attitude loops always take the measured
//! rates (`-rate`: the attitude setpoint's own rate is not known).

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use crate::mixer::{Mixer, MixerOutput, StandardMixer, StandardPolicy, ValMixer, Wrench};
use crate::pid::{AntiWindup, DerivativeMode, Pid, PidConfig};
use crate::{Airframe, ConfigError, VehicleConstants};

/// Attitude gains of one airframe; each PID's output is a torque (N m).
///
/// In a raw TOML table all three loops must be given; the runtime's config loader merges a
/// partial table over the defaults.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AttitudeGains {
    /// Roll loop (u2).
    pub roll: PidConfig,
    /// Pitch loop (u3).
    pub pitch: PidConfig,
    /// Yaw loop (u4).
    pub yaw: PidConfig,
}

impl AttitudeGains {
    /// Default attitude gains of an airframe (found by `valhil tune`, see the README).
    pub fn default_for(airframe: Airframe) -> Self {
        // No output clamp of its own: the mixer's limits are the real ones, and the PIDs are
        // told what the mixer delivered (anti-windup). The same integral limit for both.
        let pid = |kp: f64, kd: f64| PidConfig {
            kp,
            ki: 0.1 * kp,
            kd,
            integral_limit: 0.5,
            anti_windup: AntiWindup::Clamp,
            ..PidConfig::default()
        };
        match airframe {
            Airframe::Val => Self {
                roll: pid(6.0, 6.0),
                pitch: pid(6.0, 6.0),
                yaw: pid(6.0, 8.0),
            },
            Airframe::Standard => Self {
                roll: pid(24.0, 8.0),
                pitch: pid(24.0, 8.0),
                yaw: pid(32.0, 12.0),
            },
        }
    }

    fn validate(&self, key: &str) -> Result<(), ConfigError> {
        self.roll.validate(&format!("{key}.roll"))?;
        self.pitch.validate(&format!("{key}.pitch"))?;
        self.yaw.validate(&format!("{key}.yaw"))
    }
}

/// Gains and limits of the whole cascade. The altitude and position gains are shared by both
/// airframes; each airframe has its own attitude gains, tuned for its own actuator.
///
/// ```
/// use valhil_controllers::cascade::ControlConfig;
/// let c: ControlConfig = toml::from_str("max_tilt_rad = 0.1\n[altitude]\nkp = 3.0").unwrap();
/// assert_eq!(c.max_tilt_rad, 0.1);
/// assert_eq!(c.altitude.kp, 3.0);
/// assert_eq!(c.altitude.kd, 0.0); // raw serde: a table given replaces its default whole
/// assert_eq!(c.val, ControlConfig::default().val); // a table not given keeps its default
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ControlConfig {
    /// Altitude PID; output is a vertical acceleration (m/s^2).
    pub altitude: PidConfig,
    /// Position PID, x and y alike; output is a horizontal acceleration (m/s^2).
    pub position: PidConfig,
    /// k_max of eq 27: the largest commanded roll or pitch (rad).
    pub max_tilt_rad: f64,
    /// Upper bound of the tilt compensation factor 1 / (cos phi cos theta).
    pub max_tilt_compensation: f64,
    /// VAL attitude gains.
    pub val: AttitudeGains,
    /// Standard attitude gains.
    pub standard: AttitudeGains,
    /// Saturation policy of the standard mixer.
    pub standard_mixer: StandardPolicy,
}

impl Default for ControlConfig {
    fn default() -> Self {
        Self {
            altitude: PidConfig {
                derivative: DerivativeMode::OnError,
                kp: 1.2,
                ki: 0.1,
                kd: 1.8,
                output_limit: 4.0,
                integral_limit: 1.0,
                anti_windup: AntiWindup::Clamp,
                ..PidConfig::default()
            },
            position: PidConfig {
                derivative: DerivativeMode::OnError,
                kp: 0.5,
                ki: 0.01,
                kd: 1.8,
                output_limit: 2.0,
                integral_limit: 0.3,
                anti_windup: AntiWindup::Clamp,
                ..PidConfig::default()
            },
            max_tilt_rad: 0.2,
            max_tilt_compensation: 1.5,
            val: AttitudeGains::default_for(Airframe::Val),
            standard: AttitudeGains::default_for(Airframe::Standard),
            standard_mixer: StandardPolicy::Clip,
        }
    }
}

impl ControlConfig {
    /// Checks every value; errors name the key under `prefix` (e.g. `control`).
    pub fn validate(&self, prefix: &str) -> Result<(), ConfigError> {
        self.altitude.validate(&format!("{prefix}.altitude"))?;
        self.position.validate(&format!("{prefix}.position"))?;
        if !(self.max_tilt_rad > 0.0 && self.max_tilt_rad < std::f64::consts::FRAC_PI_2) {
            return Err(ConfigError::new(
                format!("{prefix}.max_tilt_rad"),
                "must be in (0, pi/2)",
            ));
        }
        if !(self.max_tilt_compensation >= 1.0 && self.max_tilt_compensation.is_finite()) {
            return Err(ConfigError::new(
                format!("{prefix}.max_tilt_compensation"),
                "must be finite and >= 1",
            ));
        }
        self.val.validate(&format!("{prefix}.val"))?;
        self.standard.validate(&format!("{prefix}.standard"))
    }

    /// The attitude gains of `airframe`.
    pub fn attitude(&self, airframe: Airframe) -> &AttitudeGains {
        match airframe {
            Airframe::Val => &self.val,
            Airframe::Standard => &self.standard,
        }
    }
}

/// What the controller knows of the vehicle state.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct StateEstimate {
    /// Position, earth frame, Z up (m).
    pub position_m: Vector3<f64>,
    /// Velocity (m/s).
    pub velocity_m_s: Vector3<f64>,
    /// Roll, pitch, yaw (rad).
    pub euler_rad: Vector3<f64>,
    /// Roll, pitch, yaw rates (rad/s).
    pub euler_rate_rad_s: Vector3<f64>,
}

/// Where the vehicle should be.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Setpoint {
    /// Position (m).
    pub position_m: Vector3<f64>,
    /// Feed-forward velocity of the reference (m/s).
    pub velocity_m_s: Vector3<f64>,
    /// Heading (rad).
    pub yaw_rad: f64,
}

/// Everything one control step computed.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ControlOutput {
    /// The actuator commands and what saturated.
    pub mix: MixerOutput,
    /// The wrench the loops asked for.
    pub requested: Wrench,
    /// The attitude the position loop asked for (rad).
    pub attitude_setpoint_rad: Vector3<f64>,
    /// The acceleration the position and altitude loops asked for (m/s^2).
    pub acceleration_setpoint_m_s2: Vector3<f64>,
}

/// Wraps an angle to (-pi, pi].
pub fn wrap_angle(a: f64) -> f64 {
    if a > -std::f64::consts::PI && a <= std::f64::consts::PI {
        return a;
    }
    let two_pi = std::f64::consts::TAU;
    let mut x = (a + std::f64::consts::PI).rem_euclid(two_pi) - std::f64::consts::PI;
    if x <= -std::f64::consts::PI {
        x += two_pi;
    }
    x
}

/// The whole cascade for one airframe.
///
/// ```
/// use nalgebra::Vector3;
/// use valhil_controllers::prelude::*;
/// # let v = VehicleConstants { mass_kg: 2.0, gravity_m_s2: 9.81, thrust_coeff: 3.31e-5, drag_coeff: 7.5e-6, omega_max_rad_s: 500.0, arm_min_m: 0.20, arm_max_m: 0.30, arm_nominal_m: 0.25, standard_arm_m: 0.25 };
/// let mut fc = FlightController::new(Airframe::Val, v, &ControlConfig::default()).unwrap();
/// let s = StateEstimate { position_m: Vector3::new(0.0, 0.0, 10.0), ..Default::default() };
/// let sp = Setpoint { position_m: Vector3::new(0.0, 0.0, 10.0), ..Default::default() };
/// let out = fc.update(&s, &sp, 0.001);
/// // In hover: the eq 13 speed on every rotor, arms at nominal.
/// assert!((out.mix.rotor_speed_rad_s[0] - 384.95).abs() < 0.01);
/// assert_eq!(out.mix.arm_m, [0.25; 4]);
/// ```
#[derive(Debug, Clone)]
pub struct FlightController {
    airframe: Airframe,
    vehicle: VehicleConstants,
    max_tilt_rad: f64,
    max_tilt_compensation: f64,
    mixer: Mixer,
    altitude: Pid,
    x: Pid,
    y: Pid,
    roll: Pid,
    pitch: Pid,
    yaw: Pid,
}

impl FlightController {
    /// A cascade for `airframe` with the gains of `cfg`.
    pub fn new(
        airframe: Airframe,
        vehicle: VehicleConstants,
        cfg: &ControlConfig,
    ) -> Result<Self, ConfigError> {
        cfg.validate("control")?;
        vehicle.validate()?;
        let att = cfg.attitude(airframe);
        let mixer = match airframe {
            Airframe::Val => Mixer::Val(ValMixer::new(vehicle)),
            Airframe::Standard => Mixer::Standard(StandardMixer::new(vehicle, cfg.standard_mixer)),
        };
        Ok(Self {
            airframe,
            vehicle,
            max_tilt_rad: cfg.max_tilt_rad,
            max_tilt_compensation: cfg.max_tilt_compensation,
            mixer,
            altitude: Pid::new(cfg.altitude),
            x: Pid::new(cfg.position),
            y: Pid::new(cfg.position),
            roll: Pid::new(att.roll),
            pitch: Pid::new(att.pitch),
            yaw: Pid::new(att.yaw),
        })
    }

    /// The airframe.
    pub fn airframe(&self) -> Airframe {
        self.airframe
    }

    /// The vehicle constants the controller assumes.
    pub fn vehicle(&self) -> &VehicleConstants {
        &self.vehicle
    }

    /// Takes the gains and limits of `cfg` between two updates, each loop's PID bumplessly
    /// ([`Pid::retune`]): a change applied at a tick boundary does not jump the command. The
    /// attitude gains are `cfg`'s for this controller's airframe; the mixer policy is kept.
    /// Returns the names of the loops whose PID changed (`altitude`, `position`, `roll`,
    /// `pitch`, `yaw`), in that order.
    ///
    /// ```
    /// use valhil_controllers::cascade::{ControlConfig, FlightController};
    /// use valhil_controllers::{Airframe, VehicleConstants};
    /// # let v = VehicleConstants { mass_kg: 2.0, gravity_m_s2: 9.81, thrust_coeff: 3.31e-5, drag_coeff: 7.5e-6, omega_max_rad_s: 500.0, arm_min_m: 0.20, arm_max_m: 0.30, arm_nominal_m: 0.25, standard_arm_m: 0.25 };
    /// let mut cfg = ControlConfig::default();
    /// let mut fc = FlightController::new(Airframe::Val, v, &cfg).unwrap();
    /// cfg.val.roll.kp *= 2.0;
    /// assert_eq!(fc.retune(&cfg).unwrap(), vec!["roll"]);
    /// cfg.max_tilt_rad = 2.0;
    /// assert!(fc.retune(&cfg).unwrap_err().to_string().contains("control.max_tilt_rad"));
    /// ```
    pub fn retune(&mut self, cfg: &ControlConfig) -> Result<Vec<&'static str>, ConfigError> {
        cfg.validate("control")?;
        let att = *cfg.attitude(self.airframe);
        let mut changed = Vec::new();
        for (name, pids, new) in [
            ("altitude", vec![&mut self.altitude], cfg.altitude),
            ("position", vec![&mut self.x, &mut self.y], cfg.position),
            ("roll", vec![&mut self.roll], att.roll),
            ("pitch", vec![&mut self.pitch], att.pitch),
            ("yaw", vec![&mut self.yaw], att.yaw),
        ] {
            if pids.iter().any(|p| *p.config() != new) {
                for p in pids {
                    p.retune(new);
                }
                changed.push(name);
            }
        }
        self.max_tilt_rad = cfg.max_tilt_rad;
        self.max_tilt_compensation = cfg.max_tilt_compensation;
        Ok(changed)
    }

    /// Clears every integrator (e.g. on arming).
    pub fn reset(&mut self) {
        for pid in [
            &mut self.altitude,
            &mut self.x,
            &mut self.y,
            &mut self.roll,
            &mut self.pitch,
            &mut self.yaw,
        ] {
            pid.reset();
        }
    }

    /// One full step: position and altitude, attitude, mixer.
    pub fn update(&mut self, s: &StateEstimate, sp: &Setpoint, dt_s: f64) -> ControlOutput {
        let g = self.vehicle.gravity_m_s2;
        let ex = sp.position_m - s.position_m;
        let ev = sp.velocity_m_s - s.velocity_m_s;
        let ev = self.position_rate(ev, s.velocity_m_s);
        let ax = self.x.update_with_rate(ex.x, ev.x, dt_s).value;
        let ay = self.y.update_with_rate(ex.y, ev.y, dt_s).value;
        let (spsi, cpsi) = s.euler_rad.z.sin_cos();
        let k = self.max_tilt_rad;
        let pitch_d = ((ax * cpsi + ay * spsi) / g).clamp(-k, k);
        let roll_d = ((ax * spsi - ay * cpsi) / g).clamp(-k, k);
        let att_sp = Vector3::new(roll_d, pitch_d, sp.yaw_rad);
        let mut out = self.update_attitude(s, sp.position_m.z, sp.velocity_m_s.z, &att_sp, dt_s);
        out.acceleration_setpoint_m_s2.x = ax;
        out.acceleration_setpoint_m_s2.y = ay;
        out
    }

    /// The derivative input of the position loop: the error rate `v_ref - v` (on error, with
    /// the reference velocity as feed-forward) or `-v` (on measurement).
    fn position_rate(&self, error_rate: Vector3<f64>, velocity: Vector3<f64>) -> Vector3<f64> {
        match self.x.config().derivative {
            DerivativeMode::OnError => error_rate,
            DerivativeMode::OnMeasurement => -velocity,
        }
    }

    /// Altitude hold at `z_m` with an attitude setpoint given directly (the position loop is
    /// bypassed); used by attitude step tests.
    pub fn update_attitude(
        &mut self,
        s: &StateEstimate,
        z_m: f64,
        vz_m_s: f64,
        attitude_sp_rad: &Vector3<f64>,
        dt_s: f64,
    ) -> ControlOutput {
        let v = &self.vehicle;
        let vz_rate = match self.altitude.config().derivative {
            DerivativeMode::OnError => vz_m_s - s.velocity_m_s.z,
            DerivativeMode::OnMeasurement => -s.velocity_m_s.z,
        };
        let az = self
            .altitude
            .update_with_rate(z_m - s.position_m.z, vz_rate, dt_s)
            .value;
        let tilt =
            (s.euler_rad.x.cos() * s.euler_rad.y.cos()).max(1.0 / self.max_tilt_compensation);
        let thrust_n = (v.mass_kg * (v.gravity_m_s2 + az) / tilt).max(0.0);
        let e = attitude_sp_rad - s.euler_rad;
        let r = -s.euler_rate_rad_s;
        let u2 = self.roll.update_with_rate(e.x, r.x, dt_s).value;
        let u3 = self.pitch.update_with_rate(e.y, r.y, dt_s).value;
        let u4 = self.yaw.update_with_rate(wrap_angle(e.z), r.z, dt_s).value;
        let requested = Wrench {
            thrust_n,
            torque_nm: [u2, u3, u4],
        };
        let mix = self.mixer.mix(&requested);
        // Anti-windup against the mixer's limits, which the PIDs' own clamps do not see.
        let [d2, d3, d4] = mix.delivered.torque_nm;
        self.roll.actuator_delivered(d2);
        self.pitch.actuator_delivered(d3);
        self.yaw.actuator_delivered(d4);
        if mix.saturation.thrust && thrust_n > 0.0 {
            self.altitude
                .actuator_delivered(mix.delivered.thrust_n * tilt / v.mass_kg - v.gravity_m_s2);
        }
        ControlOutput {
            mix,
            requested,
            attitude_setpoint_rad: *attitude_sp_rad,
            acceleration_setpoint_m_s2: Vector3::new(0.0, 0.0, az),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A roll gain doubled mid-flight, on both airframes: two controllers fed the same wobbling
    /// state, one retuned at a peak of the roll error. Before the change their torques are
    /// identical; at the change tick they differ by under 1 % of the difference the new gain
    /// builds up over the next half second (the response changed); a gain applied without
    /// re-basing (a fresh controller's state, the same integrators) would step by
    /// `Δkp · e`, half of that difference at this error.
    #[test]
    fn a_retuned_roll_gain_changes_the_response_without_a_step() {
        let v = crate::paper_vehicle();
        for airframe in [Airframe::Val, Airframe::Standard] {
            let cfg = ControlConfig::default();
            let mut tuned = cfg;
            match airframe {
                Airframe::Val => tuned.val.roll.kp *= 2.0,
                Airframe::Standard => tuned.standard.roll.kp *= 2.0,
            }
            let mut a = FlightController::new(airframe, v, &cfg).unwrap();
            let mut b = a.clone();
            let dt = 0.001;
            let sp = Setpoint {
                position_m: Vector3::new(0.0, 0.0, 10.0),
                ..Default::default()
            };
            // Roll error 0.01 sin(2 pi t): its peak at 1.25 s, tick 1250.
            let change = 1250;
            let (mut at_change, mut after) = (0.0f64, 0.0f64);
            for k in 0..1800 {
                let t = k as f64 * dt;
                let w = 2.0 * std::f64::consts::PI;
                let s = StateEstimate {
                    position_m: Vector3::new(0.0, 0.0, 10.0),
                    euler_rad: Vector3::new(0.01 * (w * t).sin(), 0.0, 0.0),
                    euler_rate_rad_s: Vector3::new(0.01 * w * (w * t).cos(), 0.0, 0.0),
                    ..Default::default()
                };
                if k == change {
                    assert_eq!(b.retune(&tuned).unwrap(), vec!["roll"]);
                }
                let ta = a.update(&s, &sp, dt).requested.torque_nm[0];
                let tb = b.update(&s, &sp, dt).requested.torque_nm[0];
                let d = (tb - ta).abs();
                if k < change {
                    assert_eq!(ta, tb, "{airframe:?}: tick {k}, before the change");
                } else if k == change {
                    at_change = d;
                } else if k < change + 500 {
                    after = after.max(d);
                }
            }
            let kp = cfg.attitude(airframe).roll.kp;
            assert!(
                after > 0.5 * kp * 0.01,
                "{airframe:?}: the response changed by {after}"
            );
            assert!(
                at_change < 0.01 * after,
                "{airframe:?}: step {at_change} at the change, {after} after"
            );
        }
    }

    #[test]
    fn eq25_sign_drives_toward_the_setpoint() {
        // Setpoint ahead in +x and +y: pitch must be positive (x'' = g theta) and roll
        // negative (y'' = -g phi) at zero yaw; at yaw 90 deg the roles swap.
        let v = crate::paper_vehicle();
        let mut fc = FlightController::new(Airframe::Val, v, &ControlConfig::default()).unwrap();
        let s = StateEstimate {
            position_m: Vector3::new(0.0, 0.0, 10.0),
            ..Default::default()
        };
        let sp = Setpoint {
            position_m: Vector3::new(1.0, 1.0, 10.0),
            ..Default::default()
        };
        let out = fc.update(&s, &sp, 0.001);
        assert!(out.attitude_setpoint_rad.y > 0.0 && out.attitude_setpoint_rad.x < 0.0);
        let mut fc = FlightController::new(Airframe::Val, v, &ControlConfig::default()).unwrap();
        let s90 = StateEstimate {
            euler_rad: Vector3::new(0.0, 0.0, std::f64::consts::FRAC_PI_2),
            ..s
        };
        let sp_x = Setpoint {
            position_m: Vector3::new(1.0, 0.0, 10.0),
            yaw_rad: std::f64::consts::FRAC_PI_2,
            ..Default::default()
        };
        let out = fc.update(&s90, &sp_x, 0.001);
        // x'' = g phi at yaw 90 deg: roll must be positive, pitch zero.
        assert!(
            out.attitude_setpoint_rad.x > 0.0,
            "{:?}",
            out.attitude_setpoint_rad
        );
        assert!(out.attitude_setpoint_rad.y.abs() < 1e-12);
    }

    #[test]
    fn tilt_is_saturated_by_eq27() {
        let v = crate::paper_vehicle();
        let cfg = ControlConfig::default();
        let mut fc = FlightController::new(Airframe::Standard, v, &cfg).unwrap();
        let s = StateEstimate::default();
        let sp = Setpoint {
            position_m: Vector3::new(1000.0, -1000.0, 0.0),
            ..Default::default()
        };
        let out = fc.update(&s, &sp, 0.001);
        assert_eq!(out.attitude_setpoint_rad.x, cfg.max_tilt_rad);
        assert_eq!(out.attitude_setpoint_rad.y, cfg.max_tilt_rad);
    }

    #[test]
    fn tilt_compensation_raises_thrust() {
        let v = crate::paper_vehicle();
        let mut fc = FlightController::new(Airframe::Val, v, &ControlConfig::default()).unwrap();
        let level = StateEstimate {
            position_m: Vector3::new(0.0, 0.0, 10.0),
            ..Default::default()
        };
        let tilted = StateEstimate {
            euler_rad: Vector3::new(0.1, 0.1, 0.0),
            ..level
        };
        let a = fc
            .update_attitude(&level, 10.0, 0.0, &Vector3::zeros(), 0.001)
            .requested
            .thrust_n;
        fc.reset();
        let b = fc
            .update_attitude(&tilted, 10.0, 0.0, &Vector3::zeros(), 0.001)
            .requested
            .thrust_n;
        assert!((a - v.mass_kg * v.gravity_m_s2).abs() < 1e-9);
        assert!((b - a / (0.1f64.cos() * 0.1f64.cos())).abs() < 1e-9);
    }

    #[test]
    fn wrap_angle_wraps() {
        use std::f64::consts::PI;
        assert!((wrap_angle(3.0 * PI / 2.0) + PI / 2.0).abs() < 1e-12);
        assert!((wrap_angle(-3.0 * PI / 2.0) - PI / 2.0).abs() < 1e-12);
        assert_eq!(wrap_angle(0.3), 0.3);
        assert!((wrap_angle(-PI) - PI).abs() < 1e-12);
    }

    #[test]
    fn invalid_config_names_the_key() {
        let mut cfg = ControlConfig::default();
        cfg.standard.yaw.kd = f64::NAN;
        let e =
            FlightController::new(Airframe::Standard, crate::paper_vehicle(), &cfg).unwrap_err();
        assert_eq!(e.key, "control.standard.yaw.kd");
    }
}
