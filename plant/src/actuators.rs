//! Rotor and stepper (arm slide) models.

use crate::MOTOR_COUNT;
use crate::params::{RotorParams, StepperParams};

/// Four rotors: the commanded speed at once (the paper), or a first-order lag. Speeds are
/// clamped to `0..=omega_max`.
///
/// ```
/// use valhil_plant::{actuators::RotorModel, params::RotorParams};
/// let mut r = RotorModel::new(RotorParams { time_constant_s: 0.05 }, 500.0);
/// r.step(&[600.0; 4], 0.001);
/// assert!(r.speeds_rad_s()[0] > 0.0 && r.speeds_rad_s()[0] < 500.0);
/// ```
#[derive(Debug, Clone)]
pub struct RotorModel {
    params: RotorParams,
    omega_max_rad_s: f64,
    speeds_rad_s: [f64; MOTOR_COUNT],
    cached_dt_s: f64,
    cached_alpha: f64,
}

impl RotorModel {
    /// Rotors at rest.
    pub fn new(params: RotorParams, omega_max_rad_s: f64) -> Self {
        Self {
            params,
            omega_max_rad_s,
            speeds_rad_s: [0.0; MOTOR_COUNT],
            cached_dt_s: f64::NAN,
            cached_alpha: 1.0,
        }
    }

    /// Sets the speeds directly (e.g. to start a run in hover), clamped.
    pub fn set_speeds(&mut self, speeds_rad_s: [f64; MOTOR_COUNT]) {
        self.speeds_rad_s = speeds_rad_s.map(|w| self.clamp(w));
    }

    fn clamp(&self, w: f64) -> f64 {
        if w.is_nan() {
            0.0
        } else {
            w.clamp(0.0, self.omega_max_rad_s)
        }
    }

    /// Advances by `dt_s` towards the commanded speeds (exact discretisation of the lag).
    pub fn step(&mut self, command_rad_s: &[f64; MOTOR_COUNT], dt_s: f64) {
        if self.params.time_constant_s <= 0.0 {
            self.speeds_rad_s = command_rad_s.map(|w| self.clamp(w));
            return;
        }
        if dt_s != self.cached_dt_s {
            self.cached_dt_s = dt_s;
            self.cached_alpha = 1.0 - (-dt_s / self.params.time_constant_s).exp();
        }
        for (w, c) in self.speeds_rad_s.iter_mut().zip(command_rad_s) {
            let target = if c.is_nan() {
                0.0
            } else {
                c.clamp(0.0, self.omega_max_rad_s)
            };
            *w += (target - *w) * self.cached_alpha;
        }
    }

    /// Current rotor speeds (rad/s).
    pub fn speeds_rad_s(&self) -> [f64; MOTOR_COUNT] {
        self.speeds_rad_s
    }
}

/// One arm driven by a stepper: slews toward its command at a bounded speed and
/// acceleration, within `[l_min, l_max]`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ArmSlide {
    /// Length (m).
    pub length_m: f64,
    /// Slide speed (m/s).
    pub speed_m_s: f64,
}

/// The four arm slides of the VAL airframe.
///
/// ```
/// use valhil_plant::{actuators::StepperModel, params::StepperParams};
/// let mut s = StepperModel::new(StepperParams { max_speed_m_s: 0.1, max_accel_m_s2: f64::INFINITY }, 0.2, 0.3, 0.25);
/// for _ in 0..100 { s.step(&[0.30; 4], 0.001); }       // 0.1 s at 0.1 m/s
/// assert!((s.lengths_m()[0] - 0.26).abs() < 1e-9);
/// ```
#[derive(Debug, Clone)]
pub struct StepperModel {
    params: StepperParams,
    l_min_m: f64,
    l_max_m: f64,
    arms: [ArmSlide; MOTOR_COUNT],
}

impl StepperModel {
    /// Four arms at `initial_m`, clamped to the range.
    pub fn new(params: StepperParams, l_min_m: f64, l_max_m: f64, initial_m: f64) -> Self {
        let l = initial_m.clamp(l_min_m, l_max_m);
        Self {
            params,
            l_min_m,
            l_max_m,
            arms: [ArmSlide {
                length_m: l,
                speed_m_s: 0.0,
            }; MOTOR_COUNT],
        }
    }

    /// Advances every arm by `dt_s` toward its (clamped) command.
    pub fn step(&mut self, command_m: &[f64; MOTOR_COUNT], dt_s: f64) {
        let vmax = self.params.max_speed_m_s;
        let amax = self.params.max_accel_m_s2;
        for (arm, cmd) in self.arms.iter_mut().zip(command_m) {
            let target = if cmd.is_nan() {
                arm.length_m
            } else {
                cmd.clamp(self.l_min_m, self.l_max_m)
            };
            let err = target - arm.length_m;
            if vmax.is_infinite() && amax.is_infinite() {
                arm.length_m = target;
                arm.speed_m_s = 0.0;
                continue;
            }
            // Fastest speed from which the arm can still stop at the target when it slows by
            // a dt every step: v^2 / 2a + v dt / 2 = |err|.
            let stop_speed = if amax.is_infinite() {
                f64::INFINITY
            } else {
                let h = 0.5 * amax * dt_s;
                (h * h + 2.0 * amax * err.abs()).sqrt() - h
            };
            let mut v_des = err.signum() * vmax.min(stop_speed).min(err.abs() / dt_s);
            if err == 0.0 {
                v_des = 0.0;
            }
            let dv_max = amax * dt_s;
            let v = arm.speed_m_s + (v_des - arm.speed_m_s).clamp(-dv_max, dv_max);
            let next = arm.length_m + v * dt_s;
            // Never step past the target; stop there.
            if (target - next) * err <= 0.0 && err != 0.0 {
                arm.length_m = target;
                arm.speed_m_s = 0.0;
            } else {
                arm.length_m = next.clamp(self.l_min_m, self.l_max_m);
                arm.speed_m_s = v;
            }
        }
    }

    /// Current arm lengths (m).
    pub fn lengths_m(&self) -> [f64; MOTOR_COUNT] {
        self.arms.map(|a| a.length_m)
    }

    /// Current slide states.
    pub fn arms(&self) -> &[ArmSlide; MOTOR_COUNT] {
        &self.arms
    }

    /// The allowed range (m).
    pub fn range_m(&self) -> (f64, f64) {
        (self.l_min_m, self.l_max_m)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rotor_ideal_follows_and_clamps() {
        let mut r = RotorModel::new(RotorParams::default(), 500.0);
        r.step(&[100.0, 700.0, -5.0, f64::NAN], 0.001);
        assert_eq!(r.speeds_rad_s(), [100.0, 500.0, 0.0, 0.0]);
    }

    #[test]
    fn rotor_lag_reaches_63_percent_after_one_time_constant() {
        let mut r = RotorModel::new(
            RotorParams {
                time_constant_s: 0.05,
            },
            500.0,
        );
        for _ in 0..50 {
            r.step(&[400.0; 4], 0.001);
        }
        let frac = r.speeds_rad_s()[0] / 400.0;
        assert!((frac - (1.0 - (-1.0f64).exp())).abs() < 1e-9, "{frac}");
    }

    #[test]
    fn stepper_respects_speed_accel_and_range() {
        let p = StepperParams {
            max_speed_m_s: 0.1,
            max_accel_m_s2: 1.0,
        };
        let mut s = StepperModel::new(p, 0.2, 0.3, 0.25);
        let mut prev = s.lengths_m()[0];
        let mut prev_v = 0.0;
        for _ in 0..2000 {
            s.step(&[0.5, 0.1, 0.25, 0.27], 0.001);
            let l = s.lengths_m()[0];
            let v = (l - prev) / 0.001;
            assert!(v <= 0.1 + 1e-9, "speed {v}");
            // The last step onto the target may stop from up to 2 a dt.
            assert!(
                (v - prev_v).abs() <= 2.0 * 1.0 * 0.001 + 1e-9,
                "accel {v} {prev_v}"
            );
            prev = l;
            prev_v = v;
        }
        let l = s.lengths_m();
        assert_eq!(l[0], 0.3); // clamped command reached exactly
        assert_eq!(l[1], 0.2);
        assert_eq!(l[2], 0.25);
        assert!((l[3] - 0.27).abs() < 1e-12);
        assert!(s.arms().iter().all(|a| a.speed_m_s == 0.0));
    }
}
