//! Tracking metrics and the tracking verdict, shared by the real-time supervisor (the
//! `valhil run` summary) and the lockstep experiments of `valhil-lab`.

use nalgebra::Vector3;

use crate::config::Criteria;

/// Tracking statistics over the path and the hold, shared by the lockstep experiments and
/// the real-time `valhil run` summary.
#[derive(Debug, Clone, Default)]
pub struct TrackingMetrics {
    n: u64,
    sum_sq_xy: f64,
    max_xy: f64,
    max_alt: f64,
    motor: u64,
    arm: u64,
    torque: u64,
}

/// What saturated in one control step, as counted by [`TrackingMetrics`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SaturationFlags {
    /// A rotor at 0 or w_max.
    pub motor: bool,
    /// An arm at a limit.
    pub arm: bool,
    /// A torque not delivered in full.
    pub torque: bool,
}

impl TrackingMetrics {
    /// Adds one control step of the path or hold phase.
    pub fn add(
        &mut self,
        position_m: &Vector3<f64>,
        reference_m: &Vector3<f64>,
        altitude_m: f64,
        sat: SaturationFlags,
    ) {
        let exy = ((position_m.x - reference_m.x).powi(2) + (position_m.y - reference_m.y).powi(2))
            .sqrt();
        self.n += 1;
        self.sum_sq_xy += exy * exy;
        self.max_xy = self.max_xy.max(exy);
        self.max_alt = self.max_alt.max((position_m.z - altitude_m).abs());
        self.motor += u64::from(sat.motor);
        self.arm += u64::from(sat.arm);
        self.torque += u64::from(sat.torque);
    }

    /// Steps counted.
    pub fn samples(&self) -> u64 {
        self.n
    }

    /// RMS horizontal error (m); infinite with no samples.
    pub fn rms_xy_m(&self) -> f64 {
        if self.n > 0 {
            (self.sum_sq_xy / self.n as f64).sqrt()
        } else {
            f64::INFINITY
        }
    }

    /// Largest horizontal error (m); infinite with no samples.
    pub fn max_xy_m(&self) -> f64 {
        if self.n > 0 {
            self.max_xy
        } else {
            f64::INFINITY
        }
    }

    /// Largest altitude deviation (m); infinite with no samples.
    pub fn max_alt_dev_m(&self) -> f64 {
        if self.n > 0 {
            self.max_alt
        } else {
            f64::INFINITY
        }
    }

    /// Fractions of steps with a rotor, an arm, a torque saturated.
    pub fn saturation_fractions(&self) -> (f64, f64, f64) {
        let n = self.n.max(1) as f64;
        (
            self.motor as f64 / n,
            self.arm as f64 / n,
            self.torque as f64 / n,
        )
    }
}

/// The tracking verdict.
pub fn judge(
    c: &Criteria,
    reached: bool,
    crashed: bool,
    rms_xy_m: f64,
    max_xy_m: f64,
    max_alt_dev_m: f64,
) -> bool {
    reached
        && !crashed
        && rms_xy_m <= c.max_rms_xy_m
        && max_xy_m <= c.max_xy_m
        && max_alt_dev_m <= c.max_alt_dev_m
}
