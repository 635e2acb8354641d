//! Table I arm ranges and the attitude step responses for each dL.

use super::*;

/// A Table I row.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct ArmRange {
    /// dL.
    pub dl: f64,
    /// Eq 30 (m).
    pub l_min_m: f64,
    /// Eq 29 (m).
    pub l_max_m: f64,
}

/// Step response metrics of one axis.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct StepMetrics {
    /// dL.
    pub dl: f64,
    /// `roll`, `pitch` or `yaw`.
    pub axis: &'static str,
    /// 10 % to 90 % rise time (s); null if never reached.
    pub rise_s: Option<f64>,
    /// Time after which the response stays within 2 % of the step (s); null if never.
    pub settling_s: Option<f64>,
    /// Peak overshoot (% of the step).
    pub overshoot_pct: f64,
    /// |step - mean of the last second| (rad).
    pub ss_error_rad: f64,
}

/// Table I and the attitude steps.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct ArmSelection {
    /// Total mass (kg).
    pub mass_kg: f64,
    /// Step size (rad).
    pub step_rad: f64,
    /// Simulated time per step (s).
    pub duration_s: f64,
    /// Table I.
    pub ranges: Vec<ArmRange>,
    /// One per dL and axis.
    pub steps: Vec<StepMetrics>,
}

/// Metrics of a step response `y(t)` to a step of size `r` at t = 0.
pub fn step_metrics(times_s: &[f64], y: &[f64], r: f64) -> (Option<f64>, Option<f64>, f64, f64) {
    let cross = |frac: f64| {
        times_s
            .iter()
            .zip(y)
            .find(|&(_, v)| v / r >= frac)
            .map(|(t, _)| *t)
    };
    let rise = match (cross(0.1), cross(0.9)) {
        (Some(a), Some(b)) => Some(b - a),
        _ => None,
    };
    let band = 0.02 * r.abs();
    let last_out = y.iter().rposition(|v| (v - r).abs() > band);
    let settling = match last_out {
        None => Some(0.0),
        Some(i) if i + 1 < y.len() => Some(times_s[i + 1]),
        Some(_) => None,
    };
    let peak = y.iter().map(|v| v / r).fold(f64::NEG_INFINITY, f64::max);
    let overshoot = (100.0 * (peak - 1.0)).max(0.0);
    let t_end = times_s.last().copied().unwrap_or(0.0);
    let tail: Vec<f64> = times_s
        .iter()
        .zip(y)
        .filter(|&(t, _)| *t >= t_end - 1.0)
        .map(|(_, v)| *v)
        .collect();
    let mean = tail.iter().sum::<f64>() / tail.len().max(1) as f64;
    (rise, settling, overshoot, (r - mean).abs())
}

/// Runs one attitude step from hover at the flight altitude; returns the time series of the
/// stepped axis.
pub fn attitude_step(
    cfg: &Config,
    airframe: Airframe,
    axis: usize,
    step_rad: f64,
    duration_s: f64,
) -> Result<(Vec<f64>, Vec<f64>), SimError> {
    let mut sampler = StepSampler::new(&NoRecorder);
    attitude_step_sampled(cfg, airframe, axis, step_rad, duration_s, &mut sampler)
}

fn attitude_step_sampled(
    cfg: &Config,
    airframe: Airframe,
    axis: usize,
    step_rad: f64,
    duration_s: f64,
    sampler: &mut StepSampler,
) -> Result<(Vec<f64>, Vec<f64>), SimError> {
    let alt = cfg.mission.altitude_m;
    let mut plant = hovering_plant(&cfg.plant, airframe, alt, cfg.sim.dt_s)?;
    let mut fc = FlightController::new(
        controller_airframe(airframe),
        vehicle_constants(&cfg.plant),
        &cfg.control,
    )?;
    let mut sp = Vector3::zeros();
    sp[axis] = step_rad;
    let n = (duration_s / cfg.sim.dt_s).round() as usize;
    let mut t = Vec::with_capacity(n);
    let mut y = Vec::with_capacity(n);
    let every = cfg.sim.control_every.max(1) as usize;
    let mut demand = valhil_plant::ActuatorDemand::default();
    let hold = valhil_controllers::cascade::Setpoint {
        position_m: Vector3::new(0.0, 0.0, alt),
        ..Default::default()
    };
    for i in 0..n {
        if i % every == 0 {
            let out = fc.update_attitude(
                &estimate(plant.measurement()),
                alt,
                0.0,
                &sp,
                cfg.sim.dt_s * every as f64,
            );
            demand = valhil_plant::ActuatorDemand {
                rotor_speed_rad_s: out.mix.rotor_speed_rad_s,
                arm_m: out.mix.arm_m,
            };
            if sampler.due(plant.time_s()) {
                sampler.push(FlightStep::new(&plant, &hold, &out, None));
            }
        }
        plant.step(&demand);
        t.push(plant.time_s());
        y.push(plant.state().euler_rad[axis]);
    }
    Ok((t, y))
}

/// Table I for dL 0.25, 0.15 and 0.10, and a `step_rad` step in roll, pitch and yaw for each,
/// flown by VAL at `cfg.plant.mass_kg` from hover.
pub fn arm_selection(
    cfg: &Config,
    step_rad: f64,
    duration_s: f64,
) -> Result<ArmSelection, SimError> {
    arm_selection_recorded(cfg, step_rad, duration_s, &NoRecorder)
}

/// [`arm_selection`], handing each attitude step to `rec` (variant `dl0.25/roll`, …).
pub fn arm_selection_recorded(
    cfg: &Config,
    step_rad: f64,
    duration_s: f64,
    rec: &dyn FlightRecorder,
) -> Result<ArmSelection, SimError> {
    let mut ranges = Vec::new();
    let mut steps = Vec::new();
    for dl in [0.25, 0.15, 0.10] {
        let arms = ArmGeometry {
            dl,
            ..cfg.plant.arms
        };
        ranges.push(ArmRange {
            dl,
            l_min_m: arms.l_min_m(),
            l_max_m: arms.l_max_m(),
        });
        let mut c = cfg.clone();
        c.plant.arms = arms;
        for (axis, name) in ["roll", "pitch", "yaw"].into_iter().enumerate() {
            let mut sampler = StepSampler::new(rec);
            let (t, y) =
                attitude_step_sampled(&c, Airframe::Val, axis, step_rad, duration_s, &mut sampler)?;
            sampler.finish(
                rec,
                &FlightId {
                    variant: format!("dl{dl:.2}/{name}"),
                    ..FlightId::new("arm_selection", Airframe::Val, c.plant.mass_kg)
                },
            );
            let (rise_s, settling_s, overshoot_pct, ss_error_rad) = step_metrics(&t, &y, step_rad);
            steps.push(StepMetrics {
                dl,
                axis: name,
                rise_s,
                settling_s,
                overshoot_pct,
                ss_error_rad,
            });
        }
    }
    Ok(ArmSelection {
        mass_kg: cfg.plant.mass_kg,
        step_rad,
        duration_s,
        ranges,
        steps,
    })
}

impl ArmSelection {
    /// A readable table.
    pub fn render(&self) -> String {
        let mut s = String::from("Table I: arm range (eqs 29, 30)\n    dL   L_min_m  L_max_m\n");
        for r in &self.ranges {
            s += &format!("{:>6.2} {:>9.3} {:>8.3}\n", r.dl, r.l_min_m, r.l_max_m);
        }
        s += &format!(
            "\n{} rad attitude step, VAL at {} kg, from hover ({} s each)\n    dL  axis    rise_s  settle_s  overshoot%  ss_error_rad\n",
            self.step_rad, self.mass_kg, self.duration_s
        );
        for m in &self.steps {
            s += &format!(
                "{:>6.2}  {:<6} {:>7} {:>9} {:>11.1} {:>13.4}\n",
                m.dl,
                m.axis,
                opt(m.rise_s),
                opt(m.settling_s),
                m.overshoot_pct,
                m.ss_error_rad
            );
        }
        s
    }
}
