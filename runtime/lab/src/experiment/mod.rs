//! The paper's experiments, in-process and faster than real time (`valhil experiment`).
//!
//! - [`hover_table`]: Table II, mass against hover rotor speed, from eq 13 and closed loop.
//! - [`arm_selection`]: Table I ranges and a 0.35 rad attitude step for each dL.
//! - [`payload_tracking`]: both airframes take off to the flight altitude and fly the path.
//! - [`payload_sweep`]: the same over a mass range, on all cores.
//!
//! Each has a `…_recorded` form that also hands every flight to a
//! [`FlightRecorder`](crate::flight_record::FlightRecorder) (`valhil experiment … --rrd`).

use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};

use nalgebra::Vector3;
use serde::Serialize;
use valhil_controllers::cascade::FlightController;
use valhil_controllers::mission::Phase;
use valhil_plant::params::{Airframe, ArmGeometry};

use crate::flight_record::{FlightId, FlightRecorder, FlightStep, NoRecorder, StepSampler};
use crate::sim::{ClosedLoop, FlightResult, SimError, estimate, fly_mission, hovering_plant};
use valhil_core::config::{Config, Criteria, controller_airframe, vehicle_constants};

fn yes_no(b: bool) -> &'static str {
    if b { "yes" } else { "no" }
}

/// Flies the mission, handing the flight to `rec` as `experiment`.
fn fly_recorded(
    cfg: &Config,
    airframe: Airframe,
    experiment: &'static str,
    rec: &dyn FlightRecorder,
) -> Result<FlightResult, SimError> {
    let mut sampler = StepSampler::new(rec);
    let r = fly_mission(cfg, airframe, |v| {
        if sampler.due(v.time_s) {
            sampler.push(FlightStep::new(
                v.plant,
                v.setpoint,
                v.control,
                Some(v.phase),
            ));
        }
    })?;
    sampler.finish(rec, &FlightId::new(experiment, airframe, cfg.plant.mass_kg));
    Ok(r)
}

fn criteria_line(c: &Criteria) -> String {
    format!(
        "tracks = reached altitude, no crash, RMS xy <= {} m, max xy <= {} m, max altitude deviation <= {} m (over path and hold)",
        c.max_rms_xy_m, c.max_xy_m, c.max_alt_dev_m
    )
}

fn flight_header() -> String {
    format!(
        "{:<9} {:>7} {:>8} {:>9} {:>8} {:>8} {:>9} {:>7} {:>7} {:>7} {:>7}\n",
        "airframe",
        "mass_kg",
        "reached",
        "t_alt_s",
        "rms_xy_m",
        "max_xy_m",
        "max_alt_m",
        "motor%",
        "arm%",
        "crash",
        "tracks"
    )
}

fn flight_row(r: &FlightResult) -> String {
    format!(
        "{:<9} {:>7.2} {:>8} {:>9} {:>8.3} {:>8.3} {:>9.3} {:>6.1}% {:>6.1}% {:>7} {:>7}\n",
        r.airframe.name(),
        r.mass_kg,
        yes_no(r.reached_altitude),
        opt(r.time_to_altitude_s),
        r.rms_xy_m,
        r.max_xy_m,
        r.max_alt_dev_m,
        100.0 * r.motor_saturation_frac,
        100.0 * r.arm_saturation_frac,
        yes_no(r.crashed),
        yes_no(r.tracks)
    )
}

mod arm_selection;
fn opt(v: Option<f64>) -> String {
    v.map_or_else(|| "never".to_string(), |x| format!("{x:.2}"))
}

mod hover_table;
mod parallel;
mod payload_sweep;
mod payload_tracking;

pub use arm_selection::*;
pub use hover_table::*;
pub use parallel::*;
pub use payload_sweep::*;
pub use payload_tracking::*;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn step_metrics_of_a_known_response() {
        // First-order response y = r (1 - e^{-t}): rise 10-90 % = ln 9, 2 % settling = ln 50.
        let t: Vec<f64> = (1..=20_000).map(|i| i as f64 * 0.001).collect();
        let y: Vec<f64> = t.iter().map(|t| 0.35 * (1.0 - (-t).exp())).collect();
        let (rise, settle, over, ss) = step_metrics(&t, &y, 0.35);
        assert!((rise.unwrap() - 9f64.ln()).abs() < 0.002);
        assert!((settle.unwrap() - 50f64.ln()).abs() < 0.002);
        assert_eq!(over, 0.0);
        assert!(ss < 1e-6);
    }

    #[test]
    fn sweep_masses_include_both_ends() {
        let m = SweepRange::default().masses();
        assert_eq!(m.len(), 33);
        assert_eq!(m[0], 2.0);
        assert_eq!(*m.last().unwrap(), 3.6);
        assert_eq!(m[27], 3.35);
    }

    #[test]
    fn reserve_rule_matches_the_papers_figures() {
        let r = reserve_rule(&Config::default(), 0.15);
        assert!(
            (r.standard_max_mass_kg - 2.4).abs() < 0.05,
            "{}",
            r.standard_max_mass_kg
        );
        assert!(
            (r.val_max_mass_kg - 3.37).abs() < 0.01,
            "{}",
            r.val_max_mass_kg
        );
        assert!((r.gain_pct - 40.0).abs() < 3.0, "{}", r.gain_pct);
    }
}
