//! What an experiment's flights look like to a recorder (`valhil experiment … --rrd`).
//!
//! The experiments ([`crate::experiment`]) take a [`FlightRecorder`]: each flight is named by a
//! [`FlightId`] (experiment, airframe, mass, variant) and handed over, when it ends, as a
//! series of [`FlightStep`]s sampled every [`FlightRecorder::sample_period_s`] of simulated
//! time. This crate does not know Rerun: the `valhil-logger` crate implements the trait and
//! writes the flights into a recording, with entity paths per airframe and mass, so VAL and
//! standard can be laid side by side as in the paper's figures 7 to 12.
//!
//! [`NoRecorder`] records nothing and costs nothing: the experiments skip gathering steps when
//! [`FlightRecorder::sample_period_s`] is `None`.
//!
//! ```
//! use std::sync::Mutex;
//! use valhil_lab::flight_record::{FlightId, FlightRecorder, FlightStep};
//!
//! /// Counts the steps of every flight.
//! struct Count(Mutex<Vec<(String, usize)>>);
//! impl FlightRecorder for Count {
//!     fn sample_period_s(&self) -> Option<f64> {
//!         Some(0.1)
//!     }
//!     fn record(&self, id: &FlightId, steps: &[FlightStep]) {
//!         self.0.lock().unwrap().push((id.entity_path(), steps.len()));
//!     }
//! }
//! let rec = Count(Mutex::new(Vec::new()));
//! let mut cfg = valhil_core::config::Config::default();
//! cfg.plant.mass_kg = 2.0;
//! valhil_lab::experiment::arm_selection_recorded(&cfg, 0.35, 1.0, &rec).unwrap();
//! let flights = rec.0.into_inner().unwrap();
//! assert_eq!(flights.len(), 9); // three dL, three axes
//! assert_eq!(flights[0].0, "experiment/arm_selection/val/2.00kg/dl0.25/roll");
//! assert!(flights.iter().all(|(_, n)| *n == 10)); // 1 s every 0.1 s
//! ```

use serde::Serialize;
use valhil_controllers::cascade::{ControlOutput, Setpoint};
use valhil_controllers::mission::Phase;
use valhil_plant::Plant;
use valhil_plant::params::Airframe;

/// Which flight a recording holds.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FlightId {
    /// `hover_table`, `arm_selection`, `payload_tracking` or `payload_sweep`.
    pub experiment: &'static str,
    /// The airframe flown.
    pub airframe: Airframe,
    /// Total mass (kg).
    pub mass_kg: f64,
    /// What else tells this flight from its siblings (`dl0.25/roll`), or empty.
    pub variant: String,
}

impl FlightId {
    /// A flight with no variant.
    pub fn new(experiment: &'static str, airframe: Airframe, mass_kg: f64) -> Self {
        Self {
            experiment,
            airframe,
            mass_kg,
            variant: String::new(),
        }
    }

    /// `experiment/<experiment>/<airframe>/<mass>kg[/<variant>]`: the entity path the
    /// flight's streams hang under.
    pub fn entity_path(&self) -> String {
        let mut p = format!(
            "experiment/{}/{}/{:.2}kg",
            self.experiment,
            self.airframe.name(),
            self.mass_kg
        );
        if !self.variant.is_empty() {
            p.push('/');
            p.push_str(&self.variant);
        }
        p
    }
}

/// One sampled instant of a simulated flight, in plain SI numbers (earth frame ENU, Z up;
/// roll, pitch, yaw).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct FlightStep {
    /// Simulated time (s).
    pub time_s: f64,
    /// Position (m).
    pub position_m: [f64; 3],
    /// The reference position (m).
    pub setpoint_m: [f64; 3],
    /// Roll, pitch, yaw (rad).
    pub attitude_rad: [f64; 3],
    /// The attitude the outer loops asked for (rad).
    pub attitude_setpoint_rad: [f64; 3],
    /// Rotor speeds, measured (rad/s).
    pub rotor_speed_rad_s: [f64; 4],
    /// Rotor speeds, commanded (rad/s).
    pub rotor_command_rad_s: [f64; 4],
    /// Arm lengths, measured (m).
    pub arm_m: [f64; 4],
    /// Arm lengths, commanded (m).
    pub arm_command_m: [f64; 4],
    /// A rotor was at 0 or w_max.
    pub motor_saturated: bool,
    /// An arm was at a limit.
    pub arm_saturated: bool,
    /// Mission phase (0 take-off, 1 path, 2 hold, 3 done; 255 none).
    pub phase: u8,
}

/// The phase as a number for plots: 0 take-off, 1 path, 2 hold, 3 done.
pub fn phase_code(p: Phase) -> u8 {
    match p {
        Phase::TakeOff => 0,
        Phase::Path => 1,
        Phase::Hold => 2,
        Phase::Done => 3,
    }
}

impl FlightStep {
    /// The step after a control update: the plant as it is, and what the controller asked.
    pub fn new(
        plant: &Plant,
        setpoint: &Setpoint,
        control: &ControlOutput,
        phase: Option<Phase>,
    ) -> Self {
        let s = plant.state();
        let v3 = |v: &nalgebra::Vector3<f64>| [v.x, v.y, v.z];
        Self {
            time_s: plant.time_s(),
            position_m: v3(&s.position_m),
            setpoint_m: v3(&setpoint.position_m),
            attitude_rad: v3(&s.euler_rad),
            attitude_setpoint_rad: v3(&control.attitude_setpoint_rad),
            rotor_speed_rad_s: plant.rotor_speeds_rad_s(),
            rotor_command_rad_s: control.mix.rotor_speed_rad_s,
            arm_m: plant.arm_lengths_m(),
            arm_command_m: control.mix.arm_m,
            motor_saturated: control.mix.saturation.any_motor(),
            arm_saturated: control.mix.saturation.any_arm(),
            phase: phase.map_or(255, phase_code),
        }
    }
}

/// Receives the flights of an experiment. Shared by the sweep's worker threads, hence `Sync`.
pub trait FlightRecorder: Sync {
    /// How often to sample a flight (s of simulated time), or `None` to record nothing (the
    /// experiments then gather no steps at all).
    fn sample_period_s(&self) -> Option<f64>;
    /// A flight has ended; `steps` are its samples in time order.
    fn record(&self, id: &FlightId, steps: &[FlightStep]);
}

/// Records nothing.
#[derive(Debug, Clone, Copy, Default)]
pub struct NoRecorder;

impl FlightRecorder for NoRecorder {
    fn sample_period_s(&self) -> Option<f64> {
        None
    }
    fn record(&self, _id: &FlightId, _steps: &[FlightStep]) {}
}

/// Gathers one flight's steps at the recorder's period.
#[derive(Debug)]
pub struct StepSampler {
    period_s: Option<f64>,
    next_s: f64,
    steps: Vec<FlightStep>,
}

impl StepSampler {
    /// A sampler for `rec`'s period.
    pub fn new(rec: &dyn FlightRecorder) -> Self {
        Self {
            period_s: rec.sample_period_s().filter(|p| p.is_finite() && *p > 0.0),
            next_s: 0.0,
            steps: Vec::new(),
        }
    }

    /// Whether a step at `time_s` is due (then call [`StepSampler::push`]).
    pub fn due(&self, time_s: f64) -> bool {
        self.period_s.is_some() && time_s + 1e-9 >= self.next_s
    }

    /// Keeps `step` when due.
    pub fn push(&mut self, step: FlightStep) {
        if let Some(p) = self.period_s
            && self.due(step.time_s)
        {
            self.steps.push(step);
            // The next multiple of the period after this step.
            self.next_s = ((step.time_s + 1e-9) / p).floor() * p + p;
        }
    }

    /// Hands the flight to `rec` (nothing when it records nothing).
    pub fn finish(self, rec: &dyn FlightRecorder, id: &FlightId) {
        if self.period_s.is_some() {
            rec.record(id, &self.steps);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    struct Every(f64);
    impl FlightRecorder for Every {
        fn sample_period_s(&self) -> Option<f64> {
            Some(self.0)
        }
        fn record(&self, _: &FlightId, _: &[FlightStep]) {}
    }

    #[test]
    fn sampler_keeps_one_step_per_period() {
        let rec = Every(0.01);
        let mut s = StepSampler::new(&rec);
        for i in 0..1000 {
            let t = f64::from(i) * 0.001;
            if s.due(t) {
                s.push(FlightStep {
                    time_s: t,
                    ..Default::default()
                });
            }
        }
        assert_eq!(s.steps.len(), 100);
        assert!((s.steps[1].time_s - 0.01).abs() < 1e-9);
    }

    #[test]
    fn no_recorder_gathers_nothing() {
        let mut s = StepSampler::new(&NoRecorder);
        assert!(!s.due(0.0));
        s.push(FlightStep::default());
        assert!(s.steps.is_empty());
    }

    #[test]
    fn entity_paths_name_airframe_mass_and_variant() {
        let mut id = FlightId::new("payload_tracking", Airframe::Standard, 3.37);
        assert_eq!(
            id.entity_path(),
            "experiment/payload_tracking/standard/3.37kg"
        );
        id.variant = "dl0.10/yaw".into();
        assert_eq!(
            id.entity_path(),
            "experiment/payload_tracking/standard/3.37kg/dl0.10/yaw"
        );
    }
}
