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

/// The paper's Table II: (total mass kg, hover speed rad/s).
pub const PAPER_TABLE_II: [(f64, f64); 6] = [
    (0.5, 192.0),
    (1.0, 272.0),
    (1.5, 333.0),
    (2.0, 385.0),
    (2.4, 421.0),
    (3.37, 500.0),
];

/// One row of the hover table.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct HoverRow {
    /// Total mass (kg).
    pub mass_kg: f64,
    /// The paper's Table II value (rad/s).
    pub paper_rad_s: f64,
    /// Eq 13 (rad/s).
    pub hover_rad_s: f64,
    /// Mean rotor speed of a closed-loop hover at the flight altitude (rad/s).
    pub closed_loop_rad_s: f64,
    /// The closed loop reached the altitude.
    pub reached_altitude: bool,
    /// Fraction of w_max the hover uses.
    pub fraction_of_max: f64,
}

/// Table II.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct HoverTable {
    /// Flight altitude (m).
    pub altitude_m: f64,
    /// Rows, by mass.
    pub rows: Vec<HoverRow>,
}

/// Averaging window at the end of the closed-loop hover (s).
const HOVER_AVERAGE_S: f64 = 5.0;

/// Table II: eq 13 and a closed-loop take-off and hover for each mass. The closed loop takes
/// off from the ground, climbs to the flight altitude, holds it, and averages the rotor speed
/// over the last 5 s.
pub fn hover_table(cfg: &Config) -> Result<HoverTable, SimError> {
    hover_table_recorded(cfg, &NoRecorder)
}

/// [`hover_table`], handing each closed-loop hover to `rec`.
pub fn hover_table_recorded(
    cfg: &Config,
    rec: &dyn FlightRecorder,
) -> Result<HoverTable, SimError> {
    let alt = cfg.mission.altitude_m;
    let mut rows = Vec::new();
    for (mass, paper) in PAPER_TABLE_II {
        let mut c = cfg.clone();
        c.plant.mass_kg = mass;
        c.mission.waypoints_m = vec![[0.0, 0.0]];
        let mut sim = ClosedLoop::new(&c, Airframe::Val)?;
        let limit = c.mission.takeoff_timeout_s + 20.0;
        let mut settled_from: Option<f64> = None;
        let (mut sum, mut n) = (0.0, 0u64);
        let mut sampler = StepSampler::new(rec);
        while sim.plant().time_s() < limit {
            if sim.step() && sampler.due(sim.plant().time_s()) {
                let v = sim.view();
                sampler.push(FlightStep::new(
                    v.plant,
                    v.setpoint,
                    v.control,
                    Some(v.phase),
                ));
            }
            let t = sim.plant().time_s();
            if sim.mission().phase() != Phase::TakeOff && settled_from.is_none() {
                settled_from = Some(t);
            }
            if let Some(t0) = settled_from {
                // Hold 10 s after reaching altitude, average over the last 5 s of it.
                if t >= t0 + 10.0 - HOVER_AVERAGE_S {
                    sum += sim.plant().rotor_speeds_rad_s().iter().sum::<f64>() / 4.0;
                    n += 1;
                }
                if t >= t0 + 10.0 {
                    break;
                }
            }
        }
        sampler.finish(rec, &FlightId::new("hover_table", Airframe::Val, mass));
        let hover = c.plant.hover_omega_rad_s();
        rows.push(HoverRow {
            mass_kg: mass,
            paper_rad_s: paper,
            hover_rad_s: hover,
            closed_loop_rad_s: if n > 0 { sum / n as f64 } else { f64::NAN },
            reached_altitude: sim.mission().reached_altitude(),
            fraction_of_max: hover / c.plant.omega_max_rad_s,
        });
    }
    Ok(HoverTable {
        altitude_m: alt,
        rows,
    })
}

impl HoverTable {
    /// A readable table.
    pub fn render(&self) -> String {
        let mut s = format!(
            "Table II: hover rotor speed at {} m (eq 13: M g = 4 b w^2)\n{:>9} {:>10} {:>10} {:>12} {:>8} {:>8}\n",
            self.altitude_m, "mass_kg", "paper", "eq13", "closed_loop", "w/wmax", "reached"
        );
        for r in &self.rows {
            s += &format!(
                "{:>9.2} {:>10.0} {:>10.2} {:>12.2} {:>7.1}% {:>8}\n",
                r.mass_kg,
                r.paper_rad_s,
                r.hover_rad_s,
                r.closed_loop_rad_s,
                100.0 * r.fraction_of_max,
                yes_no(r.reached_altitude)
            );
        }
        s
    }
}

fn yes_no(b: bool) -> &'static str {
    if b { "yes" } else { "no" }
}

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

fn opt(v: Option<f64>) -> String {
    v.map_or_else(|| "never".to_string(), |x| format!("{x:.2}"))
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

/// Payload tracking at one mass, both airframes.
#[derive(Debug, Clone, Serialize)]
pub struct PayloadTracking {
    /// The criteria used.
    pub criteria: Criteria,
    /// Flight altitude (m).
    pub altitude_m: f64,
    /// Path length (m).
    pub path_length_m: f64,
    /// Path speed (m/s).
    pub path_speed_m_s: f64,
    /// One run per airframe.
    pub runs: Vec<FlightResult>,
}

/// Both airframes take off to the flight altitude and fly the path at `cfg.plant.mass_kg`.
pub fn payload_tracking(cfg: &Config) -> Result<PayloadTracking, SimError> {
    payload_tracking_recorded(cfg, &NoRecorder)
}

/// [`payload_tracking`], handing both flights to `rec`.
pub fn payload_tracking_recorded(
    cfg: &Config,
    rec: &dyn FlightRecorder,
) -> Result<PayloadTracking, SimError> {
    let runs = Airframe::ALL
        .iter()
        .map(|&a| fly_recorded(cfg, a, "payload_tracking", rec))
        .collect::<Result<Vec<_>, _>>()?;
    let path = cfg
        .mission
        .path()
        .map_err(|e| valhil_controllers::ConfigError::new("mission.waypoints_m", e.to_string()))?;
    Ok(PayloadTracking {
        criteria: cfg.criteria,
        altitude_m: cfg.mission.altitude_m,
        path_length_m: path.length_m(),
        path_speed_m_s: cfg.mission.path_speed_m_s,
        runs,
    })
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

impl PayloadTracking {
    /// A readable table.
    pub fn render(&self) -> String {
        let mut s = format!(
            "Payload tracking: take off to {} m, then a {:.0} m path at {} m/s\n{}\n",
            self.altitude_m,
            self.path_length_m,
            self.path_speed_m_s,
            criteria_line(&self.criteria)
        );
        s += &flight_header();
        for r in &self.runs {
            s += &flight_row(r);
        }
        s
    }
}

/// The payload sweep.
#[derive(Debug, Clone, Serialize)]
pub struct PayloadSweep {
    /// The criteria used.
    pub criteria: Criteria,
    /// Masses swept (kg).
    pub masses_kg: Vec<f64>,
    /// VAL's result.
    pub val: SweepSummary,
    /// The standard airframe's result.
    pub standard: SweepSummary,
    /// (VAL max / standard max - 1) * 100.
    pub gain_pct: Option<f64>,
    /// The paper's static figures, from eq 13.
    pub reserve_rule: ReserveRule,
    /// Every flight.
    pub rows: Vec<FlightResult>,
}

/// One airframe's result of the sweep.
#[derive(Debug, Clone, Serialize)]
pub struct SweepSummary {
    /// The largest mass such that it and every lighter mass swept track (kg).
    pub max_mass_kg: Option<f64>,
    /// The largest mass swept that tracks at all (kg).
    pub max_tracking_mass_kg: Option<f64>,
}

/// The paper's speed-reserve reading.
#[derive(Debug, Clone, Serialize)]
pub struct ReserveRule {
    /// Reserve kept by the standard airframe (fraction of w_max).
    pub reserve_frac: f64,
    /// Largest mass whose eq 13 hover speed leaves that reserve (kg).
    pub standard_max_mass_kg: f64,
    /// Largest mass eq 13 can hover at w_max (kg): the VAL figure.
    pub val_max_mass_kg: f64,
    /// (val / standard - 1) * 100.
    pub gain_pct: f64,
}

/// Sweep settings.
#[derive(Debug, Clone, Copy)]
pub struct SweepRange {
    /// Lightest mass (kg).
    pub from_kg: f64,
    /// Heaviest mass (kg), included.
    pub to_kg: f64,
    /// Step (kg).
    pub step_kg: f64,
}

impl Default for SweepRange {
    fn default() -> Self {
        Self {
            from_kg: 2.0,
            to_kg: 3.6,
            step_kg: 0.05,
        }
    }
}

impl SweepRange {
    /// The masses, rounded to the step's decimals.
    pub fn masses(&self) -> Vec<f64> {
        if self.step_kg.is_nan() || self.step_kg <= 0.0 || self.to_kg < self.from_kg {
            return vec![];
        }
        let n = ((self.to_kg - self.from_kg) / self.step_kg + 1e-9).floor() as usize;
        (0..=n)
            .map(|i| ((self.from_kg + i as f64 * self.step_kg) * 1e6).round() / 1e6)
            .collect()
    }
}

fn summary(rows: &[FlightResult], airframe: Airframe) -> SweepSummary {
    let mut mine: Vec<&FlightResult> = rows.iter().filter(|r| r.airframe == airframe).collect();
    mine.sort_by(|a, b| a.mass_kg.total_cmp(&b.mass_kg));
    let contiguous = mine
        .iter()
        .take_while(|r| r.tracks)
        .last()
        .map(|r| r.mass_kg);
    let any = mine
        .iter()
        .filter(|r| r.tracks)
        .map(|r| r.mass_kg)
        .fold(None, |m: Option<f64>, x| Some(m.map_or(x, |m| m.max(x))));
    SweepSummary {
        max_mass_kg: contiguous,
        max_tracking_mass_kg: any,
    }
}

/// The eq 13 figures behind the paper's 40 % claim.
pub fn reserve_rule(cfg: &Config, reserve_frac: f64) -> ReserveRule {
    let p = &cfg.plant;
    let mass_at = |w: f64| 4.0 * p.thrust_coeff * w * w / p.gravity_m_s2;
    let std_max = mass_at((1.0 - reserve_frac) * p.omega_max_rad_s);
    let val_max = mass_at(p.omega_max_rad_s);
    ReserveRule {
        reserve_frac,
        standard_max_mass_kg: std_max,
        val_max_mass_kg: val_max,
        gain_pct: 100.0 * (val_max / std_max - 1.0),
    }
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

/// Runs `payload_tracking` at every mass of `range`, for both airframes, on `threads` worker
/// threads. `progress` is called after each flight with (done, total).
pub fn payload_sweep(
    cfg: &Config,
    range: SweepRange,
    threads: usize,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Result<PayloadSweep, SimError> {
    payload_sweep_recorded(cfg, range, threads, progress, &NoRecorder)
}

/// [`payload_sweep`], handing every flight to `rec` (from the worker threads).
pub fn payload_sweep_recorded(
    cfg: &Config,
    range: SweepRange,
    threads: usize,
    progress: &(dyn Fn(usize, usize) + Sync),
    rec: &dyn FlightRecorder,
) -> Result<PayloadSweep, SimError> {
    let masses = range.masses();
    let jobs: Vec<(f64, Airframe)> = masses
        .iter()
        .flat_map(|&m| Airframe::ALL.map(|a| (m, a)))
        .collect();
    let rows = parallel_map(&jobs, threads, progress, |&(mass, airframe)| {
        let mut c = cfg.clone();
        c.plant.mass_kg = mass;
        fly_recorded(&c, airframe, "payload_sweep", rec)
    })?;
    let val = summary(&rows, Airframe::Val);
    let standard = summary(&rows, Airframe::Standard);
    let gain_pct = match (val.max_mass_kg, standard.max_mass_kg) {
        (Some(v), Some(s)) if s > 0.0 => Some(100.0 * (v / s - 1.0)),
        _ => None,
    };
    Ok(PayloadSweep {
        criteria: cfg.criteria,
        masses_kg: masses,
        val,
        standard,
        gain_pct,
        reserve_rule: reserve_rule(cfg, 0.15),
        rows,
    })
}

impl PayloadSweep {
    /// A readable table.
    pub fn render(&self) -> String {
        let mut s = format!(
            "Payload sweep: {} masses from {:.2} to {:.2} kg, both airframes\n{}\n",
            self.masses_kg.len(),
            self.masses_kg.first().copied().unwrap_or(0.0),
            self.masses_kg.last().copied().unwrap_or(0.0),
            criteria_line(&self.criteria)
        );
        s += &flight_header();
        for r in &self.rows {
            s += &flight_row(r);
        }
        let f = |v: Option<f64>| v.map_or_else(|| "none".to_string(), |x| format!("{x:.2} kg"));
        s += &format!(
            "\nDynamic (this simulation): VAL tracks up to {}, standard up to {}; gain {}\n",
            f(self.val.max_mass_kg),
            f(self.standard.max_mass_kg),
            self.gain_pct
                .map_or_else(|| "n/a".into(), |g| format!("{g:.1} %"))
        );
        let r = &self.reserve_rule;
        s += &format!(
            "Static (the paper's reading of eq 13): standard with {:.0} % speed reserve up to {:.2} kg, VAL at w_max up to {:.2} kg; gain {:.1} %\n",
            100.0 * r.reserve_frac,
            r.standard_max_mass_kg,
            r.val_max_mass_kg,
            r.gain_pct
        );
        s
    }
}

/// Maps `f` over `items` on `threads` scoped worker threads, keeping the order; `progress`
/// is called after each item with (done, total). The first error is returned.
pub fn parallel_map<T: Sync, R: Send>(
    items: &[T],
    threads: usize,
    progress: &(dyn Fn(usize, usize) + Sync),
    f: impl Fn(&T) -> Result<R, SimError> + Sync,
) -> Result<Vec<R>, SimError> {
    let next = AtomicUsize::new(0);
    let done = AtomicUsize::new(0);
    let out: Mutex<Vec<Option<Result<R, SimError>>>> =
        Mutex::new((0..items.len()).map(|_| None).collect());
    std::thread::scope(|scope| {
        for _ in 0..threads.max(1).min(items.len().max(1)) {
            scope.spawn(|| {
                loop {
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    let Some(item) = items.get(i) else { break };
                    let r = f(item);
                    if let Ok(mut v) = out.lock() {
                        v[i] = Some(r);
                    }
                    progress(done.fetch_add(1, Ordering::Relaxed) + 1, items.len());
                }
            });
        }
    });
    // A worker that panicked propagates its panic out of the scope, so every slot is filled.
    out.into_inner()
        .unwrap_or_default()
        .into_iter()
        .flatten()
        .collect()
}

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
