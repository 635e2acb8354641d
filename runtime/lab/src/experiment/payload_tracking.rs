//! Payload tracking: both airframes take off and fly the path at one mass.

use super::*;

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
