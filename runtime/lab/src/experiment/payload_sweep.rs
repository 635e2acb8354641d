//! The payload sweep: payload tracking over a mass range, on all cores.

use super::*;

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
