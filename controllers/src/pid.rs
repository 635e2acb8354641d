//! A PID controller with the options a real loop needs: derivative on measurement or on
//! error, a first-order low-pass on the derivative, an output clamp, anti-windup by clamping
//! (conditional integration) or back-calculation, and reset.

use serde::{Deserialize, Serialize};

/// Where the derivative term looks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum DerivativeMode {
    /// d/dt of the measurement, negated: no kick on setpoint steps.
    #[default]
    OnMeasurement,
    /// d/dt of the error.
    OnError,
}

/// How the integrator is kept from winding up while the output is clamped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum AntiWindup {
    /// No protection (only `integral_limit` applies).
    None,
    /// Conditional integration: stop integrating while the output is saturated and the
    /// error would push it further.
    #[default]
    Clamp,
    /// Back-calculation: the integrator is bled by `tracking_gain * (clamped - unclamped)`.
    BackCalculation,
}

/// PID gains and options. Deserializes from TOML with every key optional.
///
/// ```
/// use valhil_controllers::pid::PidConfig;
/// let c: PidConfig = toml::from_str("kp = 2.0\nkd = 0.5\noutput_limit = 1.0").unwrap();
/// assert_eq!(c.kp, 2.0);
/// assert_eq!(c.ki, 0.0);
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PidConfig {
    /// Proportional gain.
    pub kp: f64,
    /// Integral gain (1/s).
    pub ki: f64,
    /// Derivative gain (s).
    pub kd: f64,
    /// Derivative source.
    pub derivative: DerivativeMode,
    /// Time constant of the derivative low-pass (s); 0 for none.
    pub derivative_filter_s: f64,
    /// Symmetric output clamp; `inf` for none.
    pub output_limit: f64,
    /// Clamp on the integral term's contribution (output units); `inf` for none.
    pub integral_limit: f64,
    /// Anti-windup scheme.
    pub anti_windup: AntiWindup,
    /// Tracking gain of back-calculation (1/s).
    pub tracking_gain: f64,
}

impl Default for PidConfig {
    fn default() -> Self {
        Self {
            kp: 0.0,
            ki: 0.0,
            kd: 0.0,
            derivative: DerivativeMode::OnMeasurement,
            derivative_filter_s: 0.0,
            output_limit: f64::INFINITY,
            integral_limit: f64::INFINITY,
            anti_windup: AntiWindup::Clamp,
            tracking_gain: 5.0,
        }
    }
}

impl PidConfig {
    /// A config with these gains and the default options.
    pub fn new(kp: f64, ki: f64, kd: f64) -> Self {
        Self {
            kp,
            ki,
            kd,
            ..Self::default()
        }
    }

    /// The same config with an output clamp.
    pub fn with_output_limit(mut self, limit: f64) -> Self {
        self.output_limit = limit;
        self
    }

    /// Checks the config; `key` is where it sits in the config file.
    pub fn validate(&self, key: &str) -> Result<(), crate::ConfigError> {
        let bad = |field: &str, why: &str| crate::ConfigError::new(format!("{key}.{field}"), why);
        for (field, v) in [("kp", self.kp), ("ki", self.ki), ("kd", self.kd)] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(bad(field, "gains must be finite and >= 0"));
            }
        }
        if self.derivative_filter_s.is_nan() || self.derivative_filter_s < 0.0 {
            return Err(bad("derivative_filter_s", "must be >= 0"));
        }
        if self.output_limit.is_nan() || self.output_limit <= 0.0 {
            return Err(bad("output_limit", "must be > 0 (inf for none)"));
        }
        if self.integral_limit.is_nan() || self.integral_limit <= 0.0 {
            return Err(bad("integral_limit", "must be > 0 (inf for none)"));
        }
        if !(self.tracking_gain.is_finite() && self.tracking_gain > 0.0) {
            return Err(bad("tracking_gain", "must be finite and > 0"));
        }
        Ok(())
    }
}

/// The result of one PID update.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PidOutput {
    /// The clamped output.
    pub value: f64,
    /// The output before the clamp.
    pub unclamped: f64,
    /// True when the clamp was active.
    pub saturated: bool,
}

/// A PID controller.
///
/// ```
/// use valhil_controllers::pid::{Pid, PidConfig};
/// let mut pid = Pid::new(PidConfig::new(2.0, 0.0, 0.0).with_output_limit(1.0));
/// let out = pid.update(1.0, 0.0, 0.01); // error 1, kp 2 -> 2, clamped to 1
/// assert_eq!(out.value, 1.0);
/// assert!(out.saturated);
/// ```
#[derive(Debug, Clone)]
pub struct Pid {
    cfg: PidConfig,
    integral: f64,
    prev_error: f64,
    prev_measurement: f64,
    derivative: f64,
    primed: bool,
    last_value: f64,
    last_increment: f64,
    last_error: f64,
}

impl Pid {
    /// A controller at rest.
    pub fn new(cfg: PidConfig) -> Self {
        Self {
            cfg,
            integral: 0.0,
            prev_error: 0.0,
            prev_measurement: 0.0,
            derivative: 0.0,
            primed: false,
            last_value: 0.0,
            last_increment: 0.0,
            last_error: 0.0,
        }
    }

    /// The configuration.
    pub fn config(&self) -> &PidConfig {
        &self.cfg
    }

    /// Clears the integrator and the derivative history.
    pub fn reset(&mut self) {
        self.integral = 0.0;
        self.derivative = 0.0;
        self.primed = false;
        self.last_value = 0.0;
        self.last_increment = 0.0;
        self.last_error = 0.0;
    }

    /// Takes new gains and options between two updates without a jump in the output
    /// (bumpless transfer): the integral term is re-based by what the proportional and
    /// derivative terms change at the last update's error and derivative, so that the next
    /// update, on the same inputs, gives the same output; from there the new gains act on the
    /// error as it changes, and the integrator works the shift off. Returns the shift (output
    /// units).
    ///
    /// With `ki = 0` in the new config there is no integrator to carry the shift (it would stay
    /// for ever): the gains then apply at once and the output steps by
    /// `Δkp · e + Δkd · ė`. The integral is clamped to the new `integral_limit`.
    ///
    /// ```
    /// use valhil_controllers::pid::{Pid, PidConfig};
    /// let mut pid = Pid::new(PidConfig::new(2.0, 1.0, 0.0));
    /// let before = pid.update(0.5, 0.0, 0.01).value;
    /// pid.retune(PidConfig::new(4.0, 1.0, 0.0));
    /// // The same error one step later: only the integrator's own step, no kp jump.
    /// let after = pid.update(0.5, 0.0, 0.01).value;
    /// assert!((after - before - 1.0 * 0.5 * 0.01).abs() < 1e-12);
    /// ```
    pub fn retune(&mut self, cfg: PidConfig) -> f64 {
        let old = self.cfg;
        let shift = if cfg.ki > 0.0 {
            (old.kp - cfg.kp) * self.last_error + (old.kd - cfg.kd) * self.derivative
        } else {
            0.0
        };
        let il = cfg.integral_limit;
        let before = self.integral;
        self.integral = (self.integral + shift).clamp(-il, il);
        self.cfg = cfg;
        self.integral - before
    }

    /// The integral term's current contribution (output units).
    pub fn integral(&self) -> f64 {
        self.integral
    }

    /// One update from a setpoint and a measurement; the derivative is differenced
    /// (and filtered, if configured).
    pub fn update(&mut self, setpoint: f64, measurement: f64, dt_s: f64) -> PidOutput {
        let error = setpoint - measurement;
        let raw = if !self.primed || dt_s <= 0.0 {
            0.0
        } else {
            match self.cfg.derivative {
                DerivativeMode::OnMeasurement => -(measurement - self.prev_measurement) / dt_s,
                DerivativeMode::OnError => (error - self.prev_error) / dt_s,
            }
        };
        self.prev_error = error;
        self.prev_measurement = measurement;
        self.primed = true;
        let d = self.filter(raw, dt_s);
        self.finish(error, d, dt_s)
    }

    /// One update with a known rate, which is better than differencing when a sensor gives
    /// it (a gyro for attitude, a velocity for position). `error_rate` is d(error)/dt; for
    /// [`DerivativeMode::OnMeasurement`] pass minus the measured rate.
    pub fn update_with_rate(&mut self, error: f64, error_rate: f64, dt_s: f64) -> PidOutput {
        self.primed = false;
        let d = self.filter(error_rate, dt_s);
        self.finish(error, d, dt_s)
    }

    fn filter(&mut self, raw: f64, dt_s: f64) -> f64 {
        let tf = self.cfg.derivative_filter_s;
        self.derivative = if tf > 0.0 && dt_s > 0.0 {
            self.derivative + (raw - self.derivative) * (dt_s / (tf + dt_s))
        } else {
            raw
        };
        self.derivative
    }

    /// Tells the controller what the actuator actually delivered after its last output (a
    /// mixer may saturate below this PID's own clamp). If the actuator fell short in the
    /// direction the integrator was pushing, that last integration step is undone, so the
    /// integrator does not wind up against a limit it cannot see.
    pub fn actuator_delivered(&mut self, delivered: f64) {
        let shortfall = self.last_value - delivered;
        if shortfall.abs() > 1e-12 * self.last_value.abs().max(1e-12)
            && shortfall * self.last_increment > 0.0
        {
            self.integral -= self.last_increment;
            self.last_increment = 0.0;
        }
    }

    fn finish(&mut self, error: f64, derivative: f64, dt_s: f64) -> PidOutput {
        self.last_error = error;
        let c = &self.cfg;
        let p = c.kp * error;
        let d = c.kd * derivative;
        let lim = c.output_limit;
        let il = c.integral_limit;
        // Candidate integral with this step's error.
        let candidate = (self.integral + c.ki * error * dt_s).clamp(-il, il);
        let unclamped = p + candidate + d;
        let value = unclamped.clamp(-lim, lim);
        let saturated = value != unclamped;
        let before = self.integral;
        self.integral = match c.anti_windup {
            AntiWindup::None => candidate,
            AntiWindup::Clamp => {
                // Integrate only when that does not push deeper into saturation.
                if saturated && error * unclamped > 0.0 {
                    self.integral
                } else {
                    candidate
                }
            }
            AntiWindup::BackCalculation => {
                (candidate + c.tracking_gain * (value - unclamped) * dt_s).clamp(-il, il)
            }
        };
        self.last_increment = self.integral - before;
        self.last_value = value;
        if !value.is_finite() {
            // A NaN input must not poison the integrator for ever.
            self.integral = 0.0;
            self.last_increment = 0.0;
            self.last_value = 0.0;
            return PidOutput {
                value: 0.0,
                unclamped,
                saturated: true,
            };
        }
        PidOutput {
            value,
            unclamped,
            saturated,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A unit mass pushed by a clamped force: the integrator winds up without protection.
    fn overshoot(anti_windup: AntiWindup, tracking_gain: f64) -> f64 {
        let cfg = PidConfig {
            kp: 4.0,
            ki: 2.0,
            kd: 3.0,
            output_limit: 1.0,
            anti_windup,
            tracking_gain,
            ..PidConfig::default()
        };
        let mut pid = Pid::new(cfg);
        let (mut x, mut v) = (0.0f64, 0.0f64);
        let dt = 0.001;
        let mut max_x = 0.0f64;
        for _ in 0..40_000 {
            let u = pid.update_with_rate(1.0 - x, -v, dt).value;
            v += u * dt;
            x += v * dt;
            max_x = max_x.max(x);
        }
        assert!((x - 1.0).abs() < 1e-3, "settles at the setpoint: {x}");
        max_x - 1.0
    }

    #[test]
    fn anti_windup_cuts_overshoot() {
        let none = overshoot(AntiWindup::None, 5.0);
        let clamp = overshoot(AntiWindup::Clamp, 5.0);
        let back = overshoot(AntiWindup::BackCalculation, 5.0);
        assert!(none > 0.3, "windup shows without protection: {none}");
        assert!(clamp < none * 0.5, "clamp {clamp} vs none {none}");
        assert!(back < none * 0.5, "back-calculation {back} vs none {none}");
    }

    #[test]
    fn saturation_is_reported_and_integrator_held() {
        let mut pid = Pid::new(PidConfig::new(1.0, 10.0, 0.0).with_output_limit(0.5));
        for _ in 0..100 {
            let out = pid.update(1.0, 0.0, 0.01);
            assert!(out.saturated);
            assert_eq!(out.value, 0.5);
        }
        assert_eq!(pid.integral(), 0.0, "clamp anti-windup held the integrator");
    }

    #[test]
    fn external_saturation_stops_the_integrator() {
        let mut pid = Pid::new(PidConfig::new(1.0, 10.0, 0.0));
        for _ in 0..100 {
            let out = pid.update(1.0, 0.0, 0.01);
            assert!(!out.saturated, "the PID itself does not clamp");
            pid.actuator_delivered(0.5); // but the actuator only gives 0.5
        }
        assert_eq!(pid.integral(), 0.0);
        // Delivered in full: the integrator runs.
        pid.update(1.0, 0.0, 0.01);
        let v = pid.update(1.0, 0.0, 0.01).value;
        pid.actuator_delivered(v);
        assert!(pid.integral() > 0.0);
    }

    #[test]
    fn derivative_on_measurement_has_no_setpoint_kick() {
        let mut on_meas = Pid::new(PidConfig::new(0.0, 0.0, 1.0));
        let mut on_err = Pid::new(PidConfig {
            derivative: DerivativeMode::OnError,
            ..PidConfig::new(0.0, 0.0, 1.0)
        });
        on_meas.update(0.0, 0.0, 0.01);
        on_err.update(0.0, 0.0, 0.01);
        assert_eq!(on_meas.update(1.0, 0.0, 0.01).value, 0.0);
        assert!((on_err.update(1.0, 0.0, 0.01).value - 100.0).abs() < 1e-9);
    }

    #[test]
    fn derivative_filter_smooths() {
        let mut f = Pid::new(PidConfig {
            derivative: DerivativeMode::OnError,
            derivative_filter_s: 0.09,
            ..PidConfig::new(0.0, 0.0, 1.0)
        });
        f.update(0.0, 0.0, 0.01);
        let first = f.update(1.0, 0.0, 0.01).value;
        assert!(
            (first - 10.0).abs() < 1e-9,
            "a tenth of the raw 100: {first}"
        );
    }

    #[test]
    fn reset_clears_state_and_nan_does_not_stick() {
        let mut pid = Pid::new(PidConfig::new(1.0, 1.0, 0.0));
        pid.update(1.0, 0.0, 0.1);
        assert!(pid.integral() > 0.0);
        pid.reset();
        assert_eq!(pid.integral(), 0.0);
        let out = pid.update(f64::NAN, 0.0, 0.1);
        assert_eq!(out.value, 0.0);
        assert!(pid.update(1.0, 0.0, 0.1).value.is_finite());
    }

    #[test]
    fn validate_names_the_key() {
        let e = PidConfig::new(-1.0, 0.0, 0.0)
            .validate("control.altitude")
            .unwrap_err();
        assert_eq!(e.key, "control.altitude.kp");
    }
}
