//! Which scalars of each sample the logger records, and under which Rerun entity paths.
//!
//! Every numeric field of a sample becomes one scalar entity; its path names the stream, the
//! field and its unit, for instance `vehicle/state/position_m/x` or
//! `vehicle/feedback/esc/1/rpm`. [`Channels::names`] lists the paths in a fixed order and
//! [`Channels::values`] appends one sample's values in the same order.
//!
//! ```
//! use valhil_logger::schema::Channels;
//! use valhil_core::ipc::samples::StateEstimate;
//!
//! let names = StateEstimate::names("vehicle/state");
//! let mut values = Vec::new();
//! StateEstimate { position_m: [1.0, 2.0, 3.0], ..Default::default() }.values(&mut values);
//! assert_eq!(names.len(), values.len());
//! let z = names.iter().position(|n| n == "vehicle/state/position_m/z").unwrap();
//! assert_eq!(values[z], 3.0);
//! ```

use valhil_core::ipc::samples::{
    ActuatorCommand, ActuatorFeedback, LoopHealth, PlantTruth, RunStatus, SetpointSample,
    StateEstimate,
};

/// Names of the three axes of a vector.
pub const XYZ: [&str; 3] = ["x", "y", "z"];
/// Names of the three Euler angles (ZYX convention: roll about x, pitch about y, yaw about z).
pub const RPY: [&str; 3] = ["roll", "pitch", "yaw"];
/// Names of the four motors (M1 at +x, M2 at -y, M3 at -x, M4 at +y in the body frame).
pub const MOTORS: [&str; 4] = ["m1", "m2", "m3", "m4"];
/// Names of the four arms, numbered like the motors they carry.
pub const ARMS: [&str; 4] = ["1", "2", "3", "4"];

/// A sample type whose numeric fields the logger records as scalar entities.
pub trait Channels {
    /// The entity paths of the scalars below `root`, in the order of [`Channels::values`].
    fn names(root: &str) -> Vec<String>;
    /// Appends this sample's scalars to `out`, in the order of [`Channels::names`].
    fn values(&self, out: &mut Vec<f64>);
}

fn group(out: &mut Vec<String>, root: &str, field: &str, parts: &[&str]) {
    out.extend(parts.iter().map(|p| format!("{root}/{field}/{p}")));
}

fn flag(v: u8) -> f64 {
    f64::from(u8::from(v != 0))
}

impl Channels for StateEstimate {
    fn names(root: &str) -> Vec<String> {
        let mut n = Vec::new();
        group(&mut n, root, "position_m", &XYZ);
        group(&mut n, root, "velocity_m_s", &XYZ);
        group(&mut n, root, "attitude_rad", &RPY);
        group(&mut n, root, "rates_rad_s", &RPY);
        n.push(format!("{root}/age_us"));
        n
    }

    fn values(&self, out: &mut Vec<f64>) {
        out.extend(self.position_m);
        out.extend(self.velocity_m_s);
        out.extend(self.attitude_rad);
        out.extend(self.rates_rad_s);
        // How old the measurement was when the estimate was published.
        out.push(self.timestamp_ns.saturating_sub(self.source_timestamp_ns) as f64 / 1e3);
    }
}

impl Channels for SetpointSample {
    fn names(root: &str) -> Vec<String> {
        let mut n = Vec::new();
        group(&mut n, root, "position_m", &XYZ);
        group(&mut n, root, "velocity_m_s", &XYZ);
        n.push(format!("{root}/yaw_rad"));
        n.push(format!("{root}/phase"));
        n.push(format!("{root}/reached_altitude"));
        n
    }

    fn values(&self, out: &mut Vec<f64>) {
        out.extend(self.position_m);
        out.extend(self.velocity_m_s);
        out.push(self.yaw_rad);
        out.push(f64::from(self.phase));
        out.push(flag(self.reached_altitude));
    }
}

impl Channels for ActuatorCommand {
    fn names(root: &str) -> Vec<String> {
        let mut n = Vec::new();
        group(&mut n, root, "rotor_speed_rad_s", &MOTORS);
        group(&mut n, root, "arm_m", &ARMS);
        n.push(format!("{root}/armed"));
        group(&mut n, root, "motor_saturated", &MOTORS);
        group(&mut n, root, "arm_saturated", &ARMS);
        n.push(format!("{root}/thrust_saturated"));
        group(&mut n, root, "torque_saturated", &RPY);
        n.push(format!("{root}/state_to_command_us"));
        n
    }

    fn values(&self, out: &mut Vec<f64>) {
        out.extend(self.rotor_speed_rad_s);
        out.extend(self.arm_m);
        out.push(flag(self.armed));
        out.extend(self.motor_saturated.map(flag));
        out.extend(self.arm_saturated.map(flag));
        out.push(flag(self.thrust_saturated));
        out.extend(self.torque_saturated.map(flag));
        out.push(self.timestamp_ns.saturating_sub(self.state_timestamp_ns) as f64 / 1e3);
    }
}

impl Channels for ActuatorFeedback {
    fn names(root: &str) -> Vec<String> {
        let mut n = Vec::new();
        group(&mut n, root, "rotor_speed_rad_s", &MOTORS);
        group(&mut n, root, "arm_m", &ARMS);
        for i in ARMS {
            group(
                &mut n,
                root,
                &format!("esc/{i}"),
                &[
                    "rpm",
                    "voltage_v",
                    "current_a",
                    "temperature_k",
                    "error_count",
                    "lost",
                ],
            );
        }
        for i in ARMS {
            group(
                &mut n,
                root,
                &format!("tic/{i}"),
                &["operation_state", "error_bits", "lost"],
            );
        }
        n.push(format!("{root}/failsafe"));
        n.push(format!("{root}/failsafe_reason"));
        n.push(format!("{root}/armed"));
        n.push(format!("{root}/failsafe_count"));
        n.push(format!("{root}/sensor_to_esc_us"));
        n
    }

    fn values(&self, out: &mut Vec<f64>) {
        out.extend(self.rotor_speed_rad_s);
        out.extend(self.arm_m);
        for e in &self.esc {
            out.extend([
                e.rpm,
                e.voltage_v,
                e.current_a,
                e.temperature_k,
                f64::from(e.error_count),
                flag(e.lost),
            ]);
        }
        for t in &self.tic {
            out.extend([
                f64::from(t.operation_state),
                f64::from(t.error_bits),
                flag(t.lost),
            ]);
        }
        out.push(flag(self.failsafe));
        out.push(f64::from(self.failsafe_reason));
        out.push(flag(self.armed));
        out.push(f64::from(self.failsafe_count));
        // The whole path of this tick's ESC command frame: NaN (a gap in the plot) when the
        // tick sent none that goes back to a sensor frame.
        out.push(self.end_to_end_ns().map_or(f64::NAN, |ns| ns as f64 / 1e3));
    }
}

impl Channels for PlantTruth {
    fn names(root: &str) -> Vec<String> {
        let mut n = vec![format!("{root}/sim_time_s")];
        group(&mut n, root, "position_m", &XYZ);
        group(&mut n, root, "velocity_m_s", &XYZ);
        group(&mut n, root, "attitude_rad", &RPY);
        group(&mut n, root, "rates_rad_s", &RPY);
        group(&mut n, root, "rotor_speed_rad_s", &MOTORS);
        group(&mut n, root, "arm_m", &ARMS);
        group(
            &mut n,
            root,
            "inputs",
            &[
                "thrust_n",
                "roll_torque_n_m",
                "pitch_torque_n_m",
                "yaw_torque_n_m",
            ],
        );
        n.push(format!("{root}/on_ground"));
        n.push(format!("{root}/crashed"));
        n
    }

    fn values(&self, out: &mut Vec<f64>) {
        out.push(self.sim_time_s);
        out.extend(self.position_m);
        out.extend(self.velocity_m_s);
        out.extend(self.attitude_rad);
        out.extend(self.rates_rad_s);
        out.extend(self.rotor_speed_rad_s);
        out.extend(self.arm_m);
        out.extend(self.inputs);
        out.push(flag(self.on_ground));
        out.push(flag(self.crashed));
    }
}

impl Channels for LoopHealth {
    fn names(root: &str) -> Vec<String> {
        [
            "rate_hz",
            "jitter_median_us",
            "jitter_p99_us",
            "jitter_max_us",
            "exec_median_us",
            "exec_p99_us",
            "exec_max_us",
            "deadline_misses",
            "overruns",
        ]
        .iter()
        .map(|f| format!("{root}/{f}"))
        .collect()
    }

    fn values(&self, out: &mut Vec<f64>) {
        let us = |ns: i64| ns as f64 / 1e3;
        out.extend([
            self.measured_rate_hz,
            us(self.jitter.median_ns),
            us(self.jitter.p99_ns),
            us(self.jitter.max_ns),
            us(self.exec.median_ns),
            us(self.exec.p99_ns),
            us(self.exec.max_ns),
            self.deadline_misses as f64,
            self.overruns as f64,
        ]);
    }
}

impl Channels for RunStatus {
    fn names(root: &str) -> Vec<String> {
        let mut n = vec![
            format!("{root}/elapsed_s"),
            format!("{root}/bus_load_pct"),
            format!("{root}/bus_frames"),
            format!("{root}/bus_overruns"),
            format!("{root}/rms_xy_m"),
        ];
        for spec in &valhil_core::nodes::NODES {
            // The state as its NodeState code (0 absent .. 5 exited).
            n.push(format!("{root}/node/{}/state", spec.key));
            n.push(format!("{root}/node/{}/restarts", spec.key));
        }
        n
    }

    fn values(&self, out: &mut Vec<f64>) {
        out.push(self.elapsed_s);
        out.push(self.bus_load_pct);
        out.push(self.bus_frames as f64);
        out.push(self.bus_overruns as f64);
        out.push(self.rms_xy_m);
        for i in 0..valhil_core::nodes::NODES.len() {
            out.push(f64::from(self.node_state[i]));
            out.push(f64::from(self.node_restarts[i]));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashSet;

    fn check<T: Channels + Default>(root: &str) -> Vec<String> {
        let names = T::names(root);
        let mut v = Vec::new();
        T::default().values(&mut v);
        assert_eq!(names.len(), v.len(), "{root}: names and values differ");
        let unique: HashSet<_> = names.iter().collect();
        assert_eq!(unique.len(), names.len(), "{root}: duplicate names");
        assert!(names.iter().all(|n| n.starts_with(&format!("{root}/"))));
        names
    }

    #[test]
    fn names_match_values() {
        let state = check::<StateEstimate>("vehicle/state");
        assert!(state.contains(&"vehicle/state/position_m/x".to_string()));
        check::<SetpointSample>("vehicle/setpoint");
        let cmd = check::<ActuatorCommand>("vehicle/command");
        assert!(cmd.contains(&"vehicle/command/rotor_speed_rad_s/m1".to_string()));
        assert!(cmd.contains(&"vehicle/command/arm_m/1".to_string()));
        let fb = check::<ActuatorFeedback>("vehicle/feedback");
        assert!(fb.contains(&"vehicle/feedback/esc/1/rpm".to_string()));
        let truth = check::<PlantTruth>("vehicle/truth");
        assert!(truth.contains(&"vehicle/truth/position_m/z".to_string()));
        let st = check::<RunStatus>("run/status");
        assert!(st.contains(&"run/status/node/control/restarts".to_string()));
        let h = check::<LoopHealth>("health/control");
        assert!(h.contains(&"health/control/jitter_p99_us".to_string()));
    }

    #[test]
    fn values_land_on_their_names() {
        let fb = ActuatorFeedback {
            arm_m: [0.1, 0.2, 0.3, 0.4],
            esc: {
                let mut e = [valhil_core::ipc::samples::EscHealth::default(); 4];
                e[2].rpm = 4242.0;
                e
            },
            failsafe_count: 7,
            ..Default::default()
        };
        let names = ActuatorFeedback::names("f");
        let mut v = Vec::new();
        fb.values(&mut v);
        let at = |n: &str| v[names.iter().position(|x| x == n).unwrap()];
        assert_eq!(at("f/arm_m/4"), 0.4);
        assert_eq!(at("f/esc/3/rpm"), 4242.0);
        assert_eq!(at("f/failsafe_count"), 7.0);
    }
}
