//! The mission: take off to the flight altitude, fly the path once altitude is reached, then
//! hold at the last waypoint. Pure logic: it turns time and the state into setpoints.

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use crate::ConfigError;
use crate::cascade::{Setpoint, StateEstimate};
use crate::path::{PathError, PathFollower};

/// Mission settings. The default is a 5 m square at 10 m flown at 0.5 m/s (the paper gives no
/// path; its figures show a few metres in x and y at 10 m).
///
/// ```
/// use valhil_controllers::mission::MissionConfig;
/// let m = MissionConfig::default();
/// assert_eq!(m.altitude_m, 10.0);
/// assert_eq!(m.waypoints_m.len(), 5);
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MissionConfig {
    /// Flight altitude (m).
    pub altitude_m: f64,
    /// Rate at which the altitude reference climbs during take-off (m/s).
    pub climb_rate_m_s: f64,
    /// Altitude counts as reached within this band (m)...
    pub reach_tolerance_m: f64,
    /// ...while climbing slower than this (m/s)...
    pub reach_speed_m_s: f64,
    /// ...for this long without leaving the band (s).
    pub settle_s: f64,
    /// The path starts anyway this long after take-off began (s), so that a vehicle that
    /// never reaches altitude is still judged on the path.
    pub takeoff_timeout_s: f64,
    /// Horizontal waypoints (x, y) in metres, flown at `altitude_m`.
    pub waypoints_m: Vec<[f64; 2]>,
    /// Speed of the reference along the path (m/s).
    pub path_speed_m_s: f64,
    /// Time to hold at the last waypoint after the path (s).
    pub hold_s: f64,
    /// Heading held throughout (rad).
    pub yaw_rad: f64,
}

impl Default for MissionConfig {
    fn default() -> Self {
        Self {
            altitude_m: 10.0,
            climb_rate_m_s: 1.0,
            reach_tolerance_m: 0.2,
            reach_speed_m_s: 0.2,
            settle_s: 2.0,
            takeoff_timeout_s: 90.0,
            waypoints_m: vec![[0.0, 0.0], [5.0, 0.0], [5.0, 5.0], [0.0, 5.0], [0.0, 0.0]],
            path_speed_m_s: 0.5,
            hold_s: 10.0,
            yaw_rad: 0.0,
        }
    }
}

impl MissionConfig {
    /// Checks the settings; errors name the key under `prefix`.
    pub fn validate(&self, prefix: &str) -> Result<(), ConfigError> {
        let k = |n: &str| format!("{prefix}.{n}");
        let pos = |n: &str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(ConfigError::new(
                    k(n),
                    format!("must be finite and > 0, got {v}"),
                ))
            }
        };
        pos("altitude_m", self.altitude_m)?;
        pos("climb_rate_m_s", self.climb_rate_m_s)?;
        pos("reach_tolerance_m", self.reach_tolerance_m)?;
        pos("reach_speed_m_s", self.reach_speed_m_s)?;
        pos("takeoff_timeout_s", self.takeoff_timeout_s)?;
        if !(self.settle_s.is_finite() && self.settle_s >= 0.0) {
            return Err(ConfigError::new(k("settle_s"), "must be finite and >= 0"));
        }
        if !(self.hold_s.is_finite() && self.hold_s >= 0.0) {
            return Err(ConfigError::new(k("hold_s"), "must be finite and >= 0"));
        }
        if !self.yaw_rad.is_finite() {
            return Err(ConfigError::new(k("yaw_rad"), "must be finite"));
        }
        self.path().map(|_| ()).map_err(|e| match e {
            PathError::BadSpeed(_) => ConfigError::new(k("path_speed_m_s"), e.to_string()),
            _ => ConfigError::new(k("waypoints_m"), e.to_string()),
        })
    }

    /// The path at flight altitude.
    pub fn path(&self) -> Result<PathFollower, PathError> {
        let w = self
            .waypoints_m
            .iter()
            .map(|[x, y]| Vector3::new(*x, *y, self.altitude_m))
            .collect();
        PathFollower::new(w, self.path_speed_m_s)
    }

    /// Longest a mission can take (s): take-off timeout, path and hold.
    pub fn max_duration_s(&self) -> f64 {
        let path = self.path().map(|p| p.duration_s()).unwrap_or(0.0);
        self.takeoff_timeout_s + path + self.hold_s
    }
}

/// Where the mission is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Phase {
    /// Climbing to the flight altitude.
    TakeOff,
    /// Following the path.
    Path,
    /// Holding at the last waypoint.
    Hold,
    /// Hold time is over.
    Done,
}

/// The mission state machine.
///
/// ```
/// use valhil_controllers::{mission::{Mission, MissionConfig, Phase}, cascade::StateEstimate};
/// let mut m = Mission::new(MissionConfig::default()).unwrap();
/// let sp = m.update(2.0, &StateEstimate::default());
/// assert_eq!(m.phase(), Phase::TakeOff);
/// assert!(sp.position_m.z > 0.0 && sp.position_m.z < 10.0); // the reference climbs
/// ```
#[derive(Debug, Clone)]
pub struct Mission {
    cfg: MissionConfig,
    path: PathFollower,
    phase: Phase,
    start_xy: [f64; 2],
    path_start_s: f64,
    /// The path reference's time origin (s since the start): `path_start_s` until the path
    /// speed changes in flight ([`Mission::set_path_speed`]), then re-based so the reference
    /// goes on from where it was.
    path_origin_s: f64,
    reached_altitude: bool,
    reached_at_s: Option<f64>,
    in_band_since_s: Option<f64>,
    start_z_m: Option<f64>,
}

impl Mission {
    /// A mission with these settings.
    pub fn new(cfg: MissionConfig) -> Result<Self, ConfigError> {
        cfg.validate("mission")?;
        let path = cfg
            .path()
            .map_err(|e| ConfigError::new("mission.waypoints_m", e.to_string()))?;
        let start_xy = cfg.waypoints_m.first().copied().unwrap_or([0.0, 0.0]);
        Ok(Self {
            cfg,
            path,
            phase: Phase::TakeOff,
            start_xy,
            path_start_s: 0.0,
            path_origin_s: 0.0,
            reached_altitude: false,
            reached_at_s: None,
            in_band_since_s: None,
            start_z_m: None,
        })
    }

    /// The settings.
    pub fn config(&self) -> &MissionConfig {
        &self.cfg
    }

    /// The path.
    pub fn path(&self) -> &PathFollower {
        &self.path
    }

    /// The current phase.
    pub fn phase(&self) -> Phase {
        self.phase
    }

    /// Whether the flight altitude was reached during take-off.
    pub fn reached_altitude(&self) -> bool {
        self.reached_altitude
    }

    /// When the flight altitude was reached (s since the start), if it was.
    pub fn reached_at_s(&self) -> Option<f64> {
        self.reached_at_s
    }

    /// When the path started (s since the start); meaningful from [`Phase::Path`] on.
    pub fn path_start_s(&self) -> f64 {
        self.path_start_s
    }

    /// Changes the speed along the path at `t_s` seconds since the start (a live change:
    /// `valhil param set mission.path_speed_m_s`). The reference goes on from the point it
    /// had reached at `t_s`, at the new speed: its position does not jump, only its velocity
    /// changes. Before the path it only sets the speed the path will be flown at; during the
    /// hold it keeps the hold's end where it was.
    ///
    /// ```
    /// use valhil_controllers::{mission::{Mission, MissionConfig}, cascade::StateEstimate};
    /// let cfg = MissionConfig { takeoff_timeout_s: 1.0, ..MissionConfig::default() };
    /// let mut m = Mission::new(cfg).unwrap();
    /// let s = StateEstimate::default();
    /// m.update(1.0, &s); // the take-off timeout starts the path
    /// let before = m.update(5.0, &s); // 2 m along the first side, at 0.5 m/s
    /// m.set_path_speed(5.0, 1.0).unwrap();
    /// let after = m.update(5.0, &s);
    /// assert!((after.position_m - before.position_m).norm() < 1e-12);
    /// assert!((after.velocity_m_s.norm() - 1.0).abs() < 1e-12);
    /// assert!((m.update(6.0, &s).position_m.x - 3.0).abs() < 1e-12); // 1 m in 1 s
    /// assert!(m.set_path_speed(6.0, 0.0).is_err());
    /// ```
    pub fn set_path_speed(&mut self, t_s: f64, speed_m_s: f64) -> Result<(), PathError> {
        let old_duration_s = self.path.duration_s();
        let old_speed = self.cfg.path_speed_m_s;
        let new_cfg = MissionConfig {
            path_speed_m_s: speed_m_s,
            ..self.cfg.clone()
        };
        let path = new_cfg.path()?;
        if self.phase != Phase::TakeOff {
            let flown_m = (t_s - self.path_origin_s).max(0.0) * old_speed;
            if flown_m < path.length_m() {
                // Mid-path: the same arc length at `t_s`, at the new speed.
                self.path_origin_s = t_s - flown_m / speed_m_s;
            } else {
                // Holding: the path's end stays where it was on the clock.
                self.path_origin_s += old_duration_s - path.duration_s();
            }
        }
        self.cfg = new_cfg;
        self.path = path;
        Ok(())
    }

    /// The setpoint at `t_s` seconds since the start, given the state. During take-off the
    /// altitude reference climbs at `climb_rate_m_s` from the altitude of the first call.
    pub fn update(&mut self, t_s: f64, s: &StateEstimate) -> Setpoint {
        let alt = self.cfg.altitude_m;
        if self.phase == Phase::TakeOff {
            let in_band = (s.position_m.z - alt).abs() <= self.cfg.reach_tolerance_m
                && s.velocity_m_s.z.abs() <= self.cfg.reach_speed_m_s;
            if !in_band {
                self.in_band_since_s = None;
            } else if self.in_band_since_s.is_none() {
                self.in_band_since_s = Some(t_s);
            }
            let reached = self
                .in_band_since_s
                .is_some_and(|t0| t_s - t0 >= self.cfg.settle_s);
            if reached {
                self.reached_altitude = true;
                self.reached_at_s = Some(t_s);
            }
            if reached || t_s >= self.cfg.takeoff_timeout_s {
                self.phase = Phase::Path;
                self.path_start_s = t_s;
                self.path_origin_s = t_s;
            }
        }
        let yaw_rad = self.cfg.yaw_rad;
        match self.phase {
            Phase::TakeOff => {
                // The reference climbs from wherever the vehicle was at the first update.
                let z0 = *self.start_z_m.get_or_insert(s.position_m.z.min(alt));
                let z = (z0 + self.cfg.climb_rate_m_s * t_s).min(alt);
                let vz = if z < alt {
                    self.cfg.climb_rate_m_s
                } else {
                    0.0
                };
                Setpoint {
                    position_m: Vector3::new(self.start_xy[0], self.start_xy[1], z),
                    velocity_m_s: Vector3::new(0.0, 0.0, vz),
                    yaw_rad,
                }
            }
            _ => {
                let r = self.path.reference(t_s - self.path_origin_s);
                if r.done && self.phase == Phase::Path {
                    self.phase = Phase::Hold;
                }
                if self.phase == Phase::Hold
                    && t_s - self.path_origin_s >= self.path.duration_s() + self.cfg.hold_s
                {
                    self.phase = Phase::Done;
                }
                Setpoint {
                    position_m: r.position_m,
                    velocity_m_s: r.velocity_m_s,
                    yaw_rad,
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn phases_follow_the_vehicle() {
        let mut m = Mission::new(MissionConfig::default()).unwrap();
        let mut s = StateEstimate::default();
        m.update(1.0, &s);
        assert_eq!(m.phase(), Phase::TakeOff);
        s.position_m.z = 9.9;
        m.update(10.0, &s);
        assert_eq!(m.phase(), Phase::TakeOff, "in the band, not yet settled");
        let sp = m.update(12.0, &s);
        assert_eq!(m.phase(), Phase::Path);
        assert!(m.reached_altitude());
        assert_eq!(sp.position_m, Vector3::new(0.0, 0.0, 10.0));
        m.update(12.0 + 40.0, &s);
        assert_eq!(m.phase(), Phase::Hold);
        m.update(12.0 + 50.0, &s);
        assert_eq!(m.phase(), Phase::Done);
    }

    /// A speed change during the path keeps the reference continuous and its direction,
    /// and flies the rest at the new speed; one during the hold leaves its end in place.
    #[test]
    fn a_path_speed_change_goes_on_from_where_the_reference_was() {
        let cfg = MissionConfig {
            takeoff_timeout_s: 1.0,
            ..MissionConfig::default()
        };
        let s = StateEstimate::default();
        let mut m = Mission::new(cfg.clone()).unwrap();
        m.update(1.0, &s);
        assert_eq!(m.phase(), Phase::Path);
        // 15 s into the path at 0.5 m/s: 7.5 m, halfway up the second side.
        let before = m.update(16.0, &s);
        m.set_path_speed(16.0, 2.0).unwrap();
        let at = m.update(16.0, &s);
        assert!((at.position_m - before.position_m).norm() < 1e-12);
        assert!((at.velocity_m_s - before.velocity_m_s * 4.0).norm() < 1e-12);
        // 12.5 m left at 2 m/s.
        m.update(16.0 + 6.24, &s);
        assert_eq!(m.phase(), Phase::Path);
        m.update(16.0 + 6.26, &s);
        assert_eq!(m.phase(), Phase::Hold);
        assert_eq!(m.path_start_s(), 1.0, "the path's start is when it started");

        // The nominal mission ends its hold at 1 + 40 + 10 s; a change while holding keeps it.
        let mut m = Mission::new(cfg).unwrap();
        m.update(1.0, &s);
        m.update(45.0, &s);
        assert_eq!(m.phase(), Phase::Hold);
        m.set_path_speed(45.0, 0.1).unwrap();
        m.update(50.9, &s);
        assert_eq!(m.phase(), Phase::Hold);
        m.update(51.0, &s);
        assert_eq!(m.phase(), Phase::Done);
        assert_eq!(m.config().path_speed_m_s, 0.1);
        assert!(matches!(
            m.set_path_speed(51.0, f64::NAN),
            Err(PathError::BadSpeed(_))
        ));
        assert_eq!(
            m.config().path_speed_m_s,
            0.1,
            "a refused speed changes nothing"
        );
    }

    #[test]
    fn timeout_starts_the_path_without_reaching_altitude() {
        let mut m = Mission::new(MissionConfig::default()).unwrap();
        let s = StateEstimate::default();
        m.update(90.0, &s);
        assert_eq!(m.phase(), Phase::Path);
        assert!(!m.reached_altitude());
    }

    #[test]
    fn bad_config_names_the_key() {
        let cfg = MissionConfig {
            waypoints_m: vec![],
            ..MissionConfig::default()
        };
        assert_eq!(Mission::new(cfg).unwrap_err().key, "mission.waypoints_m");
        let cfg = MissionConfig {
            path_speed_m_s: -1.0,
            ..MissionConfig::default()
        };
        assert_eq!(Mission::new(cfg).unwrap_err().key, "mission.path_speed_m_s");
    }
}
