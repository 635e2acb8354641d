//! Closed-loop behaviour of plant + controllers, in-process.

use proptest::prelude::*;
use valhil_controllers::mixer::{StandardMixer, StandardPolicy, ValMixer};
use valhil_core::config::{Config, vehicle_constants};
use valhil_lab::experiment::{
    arm_selection, attitude_step, hover_table, payload_tracking, step_metrics,
};
use valhil_lab::sim::{ClosedLoop, hovering_plant};
use valhil_plant::dynamics::inputs;
use valhil_plant::params::{Airframe, PlantParams};

#[test]
fn closed_loop_hover_holds_its_altitude() {
    for airframe in Airframe::ALL {
        let mut cfg = Config::default();
        cfg.plant.mass_kg = 3.0;
        cfg.mission.waypoints_m = vec![[0.0, 0.0]];
        // Start in hover, displaced 0.5 m below the flight altitude.
        let plant = hovering_plant(&cfg.plant, airframe, 9.5, cfg.sim.dt_s).unwrap();
        let mut sim = ClosedLoop::with_plant(&cfg, plant).unwrap();
        let mut worst_late = 0.0f64;
        for i in 0..60_000 {
            sim.step();
            if i > 30_000 {
                worst_late = worst_late.max((sim.plant().state().position_m.z - 10.0).abs());
            }
        }
        assert!(
            worst_late < 0.02,
            "{airframe}: altitude error {worst_late} m after 30 s"
        );
        assert!(!sim.plant().contact().crashed);
    }
}

#[test]
fn closed_loop_table_two_within_one_rad_s() {
    let t = hover_table(&Config::default()).unwrap();
    for r in &t.rows {
        assert!(
            r.reached_altitude,
            "{} kg did not reach altitude",
            r.mass_kg
        );
        assert!(
            (r.hover_rad_s - r.paper_rad_s).abs() < 1.0,
            "eq 13 at {} kg: {}",
            r.mass_kg,
            r.hover_rad_s
        );
        assert!(
            (r.closed_loop_rad_s - r.paper_rad_s).abs() < 1.0,
            "closed loop at {} kg: {}",
            r.mass_kg,
            r.closed_loop_rad_s
        );
    }
}

#[test]
fn attitude_step_of_0_35_rad_settles_for_both_airframes() {
    let cfg = Config::default();
    for airframe in Airframe::ALL {
        for axis in 0..3 {
            let (t, y) = attitude_step(&cfg, airframe, axis, 0.35, 25.0).unwrap();
            let (rise, settle, overshoot, ss) = step_metrics(&t, &y, 0.35);
            assert!(rise.is_some(), "{airframe} axis {axis} never rose");
            let settle = settle.unwrap_or(f64::INFINITY);
            assert!(
                settle < 20.0,
                "{airframe} axis {axis}: settles at {settle} s"
            );
            assert!(
                overshoot < 15.0,
                "{airframe} axis {axis}: overshoot {overshoot} %"
            );
            assert!(
                ss < 0.007,
                "{airframe} axis {axis}: steady-state error {ss} rad"
            );
        }
    }
}

#[test]
fn arm_selection_reports_table_one_and_nine_steps() {
    let r = arm_selection(&Config::default(), 0.35, 20.0).unwrap();
    let ranges: Vec<(f64, f64, f64)> = r
        .ranges
        .iter()
        .map(|x| (x.dl, x.l_min_m, x.l_max_m))
        .collect();
    for ((dl, lo, hi), (edl, elo, ehi)) in
        ranges
            .iter()
            .zip([(0.25, 0.20, 0.30), (0.15, 0.22, 0.28), (0.10, 0.23, 0.27)])
    {
        assert_eq!(*dl, edl);
        assert!((lo - elo).abs() < 1e-12 && (hi - ehi).abs() < 1e-12);
    }
    assert_eq!(r.steps.len(), 9);
    // A wider arm range gives more torque: the roll rise is fastest at dL = 0.25.
    let rise = |dl: f64| {
        r.steps
            .iter()
            .find(|s| s.dl == dl && s.axis == "roll")
            .and_then(|s| s.rise_s)
            .unwrap()
    };
    assert!(
        rise(0.25) < rise(0.15) && rise(0.15) < rise(0.10),
        "{} {} {}",
        rise(0.25),
        rise(0.15),
        rise(0.10)
    );
}

#[test]
fn at_3_37_kg_val_tracks_and_standard_does_not() {
    let mut cfg = Config::default();
    cfg.plant.mass_kg = 3.37;
    let r = payload_tracking(&cfg).unwrap();
    let val = r.runs.iter().find(|r| r.airframe == Airframe::Val).unwrap();
    let std = r
        .runs
        .iter()
        .find(|r| r.airframe == Airframe::Standard)
        .unwrap();
    assert!(
        val.reached_altitude && val.tracks && !val.crashed,
        "{val:?}"
    );
    assert!(
        std.reached_altitude,
        "the standard airframe reaches altitude: {std:?}"
    );
    assert!(!std.tracks, "{std:?}");
}

#[test]
fn at_2_kg_both_airframes_track() {
    let cfg = Config::default();
    let r = payload_tracking(&cfg).unwrap();
    for run in &r.runs {
        assert!(run.tracks, "{run:?}");
        assert!(run.motor_saturation_frac < 0.05, "{run:?}");
    }
}

proptest! {
    /// The controllers' forward models and the plant's input equations are the same eq 12.
    #[test]
    fn mixers_and_plant_agree_on_eq12(w in 0.0f64..500.0, l in proptest::array::uniform4(0.2f64..0.3), ws in proptest::array::uniform4(0.0f64..500.0)) {
        let p = PlantParams::default();
        let v = vehicle_constants(&p);
        let val = ValMixer::new(v).forward(w, &l);
        let u = inputs(&p, Airframe::Val, &[w; 4], &l);
        prop_assert!((val.thrust_n - u.thrust_n).abs() < 1e-9);
        for i in 0..3 { prop_assert!((val.torque_nm[i] - u.torque_nm[i]).abs() < 1e-9); }
        let std = StandardMixer::new(v, StandardPolicy::Clip).forward(&ws);
        let u = inputs(&p, Airframe::Standard, &ws, &[0.25; 4]);
        prop_assert!((std.thrust_n - u.thrust_n).abs() < 1e-9);
        for i in 0..3 { prop_assert!((std.torque_nm[i] - u.torque_nm[i]).abs() < 1e-9); }
    }
}
