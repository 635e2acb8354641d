//! `valhil tune`: the one gain-tuning procedure, applied the same way to both airframes, so
//! that the comparison between them is fair.
//!
//! 1. **Attitude**, for each airframe and each axis on its own: from hover at the flight
//!    altitude at the tuning mass (the paper's 2 kg base vehicle), a `step_rad` step of that
//!    axis; every (kp, kd) of one grid is tried with ki = `ki_ratio` kp; the cost is the ITAE
//!    (integral of t |e| dt) over `duration_s`; gains whose overshoot exceeds
//!    `max_overshoot_pct` are rejected. Each airframe thus gets the best gains its own actuator
//!    (arm steppers or rotor speeds) allows.
//! 2. **Position**, one set for both airframes: with the attitude gains from step 1, every
//!    (kp, kd) of a grid flies the mission at the tuning mass with both airframes; the cost is
//!    the sum of the two RMS tracking errors. The altitude gains are shared and not tuned
//!    here (vertical motion is the same for both airframes).
//!
//! The defaults in `valhil-controllers` are this procedure's output with the default
//! settings; a test checks that they still are.

use serde::Serialize;
use valhil_controllers::cascade::AttitudeGains;
use valhil_controllers::pid::PidConfig;
use valhil_plant::params::Airframe;

use crate::experiment::{attitude_step, parallel_map, step_metrics};
use crate::sim::{SimError, fly_mission};
use valhil_core::config::{Config, controller_airframe};

/// Settings of the procedure.
#[derive(Debug, Clone, Serialize)]
pub struct TuneSettings {
    /// Mass at which the gains are tuned (kg).
    pub mass_kg: f64,
    /// Attitude step (rad).
    pub step_rad: f64,
    /// Simulated time of each step (s).
    pub duration_s: f64,
    /// ki = ki_ratio kp.
    pub ki_ratio: f64,
    /// Largest overshoot accepted (%).
    pub max_overshoot_pct: f64,
    /// Candidate attitude kp (N m/rad).
    pub attitude_kp: Vec<f64>,
    /// Candidate attitude kd (N m s/rad).
    pub attitude_kd: Vec<f64>,
    /// Candidate position kp (1/s^2).
    pub position_kp: Vec<f64>,
    /// Candidate position kd (1/s).
    pub position_kd: Vec<f64>,
}

impl Default for TuneSettings {
    fn default() -> Self {
        Self {
            mass_kg: 2.0,
            step_rad: 0.35,
            duration_s: 15.0,
            ki_ratio: 0.1,
            max_overshoot_pct: 10.0,
            attitude_kp: vec![0.5, 1.0, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0, 16.0, 24.0, 32.0],
            attitude_kd: vec![0.5, 1.0, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0, 16.0],
            position_kp: vec![0.1, 0.2, 0.3, 0.5, 0.8, 1.2],
            position_kd: vec![0.3, 0.6, 0.9, 1.2, 1.8, 2.4, 3.0],
        }
    }
}

/// The best gains of one airframe axis.
#[derive(Debug, Clone, Serialize)]
pub struct AxisResult {
    /// `val` or `standard`.
    pub airframe: Airframe,
    /// `roll`, `pitch` or `yaw`.
    pub axis: &'static str,
    /// kp.
    pub kp: f64,
    /// ki.
    pub ki: f64,
    /// kd.
    pub kd: f64,
    /// ITAE (rad s^2).
    pub itae: f64,
    /// Overshoot (%).
    pub overshoot_pct: f64,
    /// 2 % settling time (s).
    pub settling_s: Option<f64>,
}

/// What `valhil tune` found.
#[derive(Debug, Clone, Serialize)]
pub struct TuneResult {
    /// The settings.
    pub settings: TuneSettings,
    /// Attitude gains per airframe and axis.
    pub attitude: Vec<AxisResult>,
    /// Position kp.
    pub position_kp: f64,
    /// Position kd.
    pub position_kd: f64,
    /// Sum of both airframes' RMS xy at the tuning mass (m).
    pub position_cost_m: f64,
}

fn with_gains(base: &PidConfig, kp: f64, ki: f64, kd: f64) -> PidConfig {
    PidConfig {
        kp,
        ki,
        kd,
        ..*base
    }
}

fn gains_mut(cfg: &mut Config, airframe: Airframe) -> &mut AttitudeGains {
    match controller_airframe(airframe) {
        valhil_controllers::Airframe::Val => &mut cfg.control.val,
        valhil_controllers::Airframe::Standard => &mut cfg.control.standard,
    }
}

fn axis_pid(g: &mut AttitudeGains, axis: usize) -> &mut PidConfig {
    match axis {
        0 => &mut g.roll,
        1 => &mut g.pitch,
        _ => &mut g.yaw,
    }
}

/// Runs the procedure on `threads` threads. The attitude limits and options of `cfg` are
/// kept; only kp, ki and kd change.
pub fn tune(cfg: &Config, s: &TuneSettings, threads: usize) -> Result<TuneResult, SimError> {
    let mut base = cfg.clone();
    base.plant.mass_kg = s.mass_kg;
    // Step 1: attitude, one airframe axis at a time, grid in parallel.
    let mut tasks = Vec::new();
    for airframe in Airframe::ALL {
        for axis in 0..3 {
            for &kp in &s.attitude_kp {
                for &kd in &s.attitude_kd {
                    tasks.push((airframe, axis, kp, kd));
                }
            }
        }
    }
    let evals = parallel_map(&tasks, threads, &|_, _| {}, |&(airframe, axis, kp, kd)| {
        let mut c = base.clone();
        let g = gains_mut(&mut c, airframe);
        let pid = axis_pid(g, axis);
        *pid = with_gains(pid, kp, kp * s.ki_ratio, kd);
        let (t, y) = attitude_step(&c, airframe, axis, s.step_rad, s.duration_s)?;
        let dt = c.sim.dt_s;
        let itae: f64 = t
            .iter()
            .zip(&y)
            .map(|(t, y)| t * (s.step_rad - y).abs() * dt)
            .sum();
        let (_, settling, overshoot, _) = step_metrics(&t, &y, s.step_rad);
        Ok((itae, overshoot, settling))
    })?;
    let mut attitude = Vec::new();
    let mut tuned = base.clone();
    for airframe in Airframe::ALL {
        for (axis, name) in ["roll", "pitch", "yaw"].into_iter().enumerate() {
            let best = tasks
                .iter()
                .zip(&evals)
                .filter(|((a, ax, _, _), (itae, over, _))| {
                    *a == airframe
                        && *ax == axis
                        && *over <= s.max_overshoot_pct
                        && itae.is_finite()
                })
                .min_by(|x, y| x.1.0.total_cmp(&y.1.0));
            if let Some((&(_, _, kp, kd), &(itae, overshoot_pct, settling_s))) = best {
                let pid = axis_pid(gains_mut(&mut tuned, airframe), axis);
                *pid = with_gains(pid, kp, kp * s.ki_ratio, kd);
                attitude.push(AxisResult {
                    airframe,
                    axis: name,
                    kp,
                    ki: kp * s.ki_ratio,
                    kd,
                    itae,
                    overshoot_pct,
                    settling_s,
                });
            }
        }
    }
    // Step 2: shared position gains.
    let mut ptasks = Vec::new();
    for &kp in &s.position_kp {
        for &kd in &s.position_kd {
            for airframe in Airframe::ALL {
                ptasks.push((kp, kd, airframe));
            }
        }
    }
    let prms = parallel_map(&ptasks, threads, &|_, _| {}, |&(kp, kd, airframe)| {
        let mut c = tuned.clone();
        c.control.position = with_gains(&c.control.position, kp, c.control.position.ki, kd);
        let r = fly_mission(&c, airframe, |_| {})?;
        Ok(if r.crashed { f64::INFINITY } else { r.rms_xy_m })
    })?;
    let mut best = (
        f64::INFINITY,
        base.control.position.kp,
        base.control.position.kd,
    );
    for (pair_t, pair_r) in ptasks.chunks(2).zip(prms.chunks(2)) {
        let cost: f64 = pair_r.iter().sum();
        if cost < best.0 {
            best = (cost, pair_t[0].0, pair_t[0].1);
        }
    }
    Ok(TuneResult {
        settings: s.clone(),
        attitude,
        position_kp: best.1,
        position_kd: best.2,
        position_cost_m: best.0,
    })
}

impl TuneResult {
    /// The gains as a TOML fragment for a config file.
    pub fn to_toml(&self) -> String {
        let mut s = format!(
            "[control.position]\nkp = {}\nkd = {}\n",
            self.position_kp, self.position_kd
        );
        for a in &self.attitude {
            s += &format!(
                "\n[control.{}.{}]\nkp = {}\nki = {}\nkd = {}\n",
                a.airframe.name(),
                a.axis,
                a.kp,
                a.ki,
                a.kd
            );
        }
        s
    }

    /// A readable report.
    pub fn render(&self) -> String {
        let st = &self.settings;
        let mut s = format!(
            "Tuning at {} kg: {} rad attitude steps over {} s, ITAE, overshoot <= {} %, ki = {} kp\n{:<9} {:<6} {:>6} {:>7} {:>6} {:>9} {:>10} {:>9}\n",
            st.mass_kg,
            st.step_rad,
            st.duration_s,
            st.max_overshoot_pct,
            st.ki_ratio,
            "airframe",
            "axis",
            "kp",
            "ki",
            "kd",
            "itae",
            "overshoot%",
            "settle_s"
        );
        for a in &self.attitude {
            s += &format!(
                "{:<9} {:<6} {:>6} {:>7.3} {:>6} {:>9.4} {:>10.1} {:>9}\n",
                a.airframe.name(),
                a.axis,
                a.kp,
                a.ki,
                a.kd,
                a.itae,
                a.overshoot_pct,
                a.settling_s.map_or("never".into(), |v| format!("{v:.2}"))
            );
        }
        s += &format!(
            "position (both airframes): kp = {}, kd = {} (sum of RMS xy {:.3} m)\n\nAs a config fragment:\n{}",
            self.position_kp,
            self.position_kd,
            self.position_cost_m,
            self.to_toml()
        );
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The shipped gains are what the procedure finds: nobody tuned one airframe by hand.
    #[test]
    fn default_gains_are_the_procedures_output() {
        let cfg = Config::default();
        let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
        let r = tune(&cfg, &TuneSettings::default(), threads).unwrap();
        for a in &r.attitude {
            let g = cfg.control.attitude(controller_airframe(a.airframe));
            let pid = match a.axis {
                "roll" => g.roll,
                "pitch" => g.pitch,
                _ => g.yaw,
            };
            assert_eq!(
                (pid.kp, pid.ki, pid.kd),
                (a.kp, a.ki, a.kd),
                "{} {}",
                a.airframe,
                a.axis
            );
        }
        assert_eq!(
            r.attitude.len(),
            6,
            "every axis found gains within the overshoot bound"
        );
        assert_eq!(
            (cfg.control.position.kp, cfg.control.position.kd),
            (r.position_kp, r.position_kd)
        );
    }
}
