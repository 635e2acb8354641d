//! Table II: mass against hover rotor speed, from eq 13 and a closed-loop hover.

use super::*;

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
