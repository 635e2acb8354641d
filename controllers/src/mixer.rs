//! The two mixers: what the actuators must do to produce the requested thrust and torques.
//!
//! The paper gives neither mixer explicitly; both are the exact inverses of its input
//! equations (eq 12), with the saturation handling stated here.
//!
//! **VAL** (all rotors at one speed w, arm lengths l1..l4):
//! - w = sqrt(u1 / 4b), clamped to `0..=w_max`;
//! - with F = b w^2 and D = d w^2: l4 - l2 = u2 / F, l3 - l1 = u3 / F,
//!   (l2 + l4) - (l1 + l3) = u4 / D, and the mean length held at nominal;
//! - saturation: roll and pitch come first. Their half-differentials are clamped to the half
//!   range; yaw gets what is left of the range, so the lengths never leave `[L_min, L_max]`.
//!
//! **Standard** (fixed arm l): w_i^2 = u1 / 4b + r_i with
//! r = (-B/2 - C/4, -A/2 + C/4, B/2 - C/4, A/2 + C/4), A = u2 / (b l), B = u3 / (b l),
//! C = u4 / d. Two saturation policies ([`StandardPolicy`]):
//! - `clip` (default, what a plain quadrotor mixer does): each w_i^2 is clipped to
//!   `[0, w_max^2]` on its own, so thrust and attitude are both distorted;
//! - `attitude_priority`: the differential part is kept (yaw is given up first, then roll and
//!   pitch are scaled together if even they do not fit) and the collective is shifted to fit,
//!   so thrust is what is lost.

use serde::{Deserialize, Serialize};

use crate::MOTOR_COUNT;
use crate::VehicleConstants;

/// The four system inputs: u1 (N) and u2..u4 (N m).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Wrench {
    /// u1: collective thrust (N).
    pub thrust_n: f64,
    /// u2, u3, u4: roll, pitch, yaw torques (N m).
    pub torque_nm: [f64; 3],
}

/// What saturated in one mix.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Saturation {
    /// The collective thrust could not be delivered.
    pub thrust: bool,
    /// Roll, pitch, yaw torque could not be delivered in full.
    pub torque: [bool; 3],
    /// Rotor i is at 0 or w_max because of the mix.
    pub motors: [bool; MOTOR_COUNT],
    /// Arm i is at L_min or L_max.
    pub arms: [bool; MOTOR_COUNT],
}

impl Saturation {
    /// True if anything saturated.
    pub fn any(&self) -> bool {
        self.thrust
            || self.torque.iter().any(|&t| t)
            || self.motors.iter().any(|&m| m)
            || self.arms.iter().any(|&a| a)
    }

    /// True if any rotor saturated.
    pub fn any_motor(&self) -> bool {
        self.motors.iter().any(|&m| m)
    }

    /// True if any arm is at a limit.
    pub fn any_arm(&self) -> bool {
        self.arms.iter().any(|&a| a)
    }
}

/// Actuator commands from one mix, with what they deliver.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct MixerOutput {
    /// Rotor speeds w1..w4 (rad/s).
    pub rotor_speed_rad_s: [f64; MOTOR_COUNT],
    /// Arm lengths l1..l4 (m); the fixed arm for the standard airframe.
    pub arm_m: [f64; MOTOR_COUNT],
    /// The wrench these commands produce by eq 12.
    pub delivered: Wrench,
    /// What saturated.
    pub saturation: Saturation,
}

/// Saturation policy of the standard mixer (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum StandardPolicy {
    /// Clip each rotor on its own.
    #[default]
    Clip,
    /// Keep attitude, give up thrust (yaw first, then roll and pitch).
    AttitudePriority,
}

const REL_TOL: f64 = 1e-9;

fn differs(requested: f64, delivered: f64, scale: f64) -> bool {
    (requested - delivered).abs() > REL_TOL * scale.max(requested.abs()).max(1e-12)
}

/// The VAL mixer.
///
/// ```
/// use valhil_controllers::{mixer::{ValMixer, Wrench}, VehicleConstants};
/// # let v = VehicleConstants { mass_kg: 2.0, gravity_m_s2: 9.81, thrust_coeff: 3.31e-5, drag_coeff: 7.5e-6, omega_max_rad_s: 500.0, arm_min_m: 0.20, arm_max_m: 0.30, arm_nominal_m: 0.25, standard_arm_m: 0.25 };
/// let m = ValMixer::new(v);
/// let out = m.mix(&Wrench { thrust_n: v.mass_kg * v.gravity_m_s2, torque_nm: [0.0; 3] });
/// assert_eq!(out.arm_m, [0.25; 4]); // zero torque: four equal arms at nominal
/// ```
#[derive(Debug, Clone, Copy)]
pub struct ValMixer {
    v: VehicleConstants,
}

impl ValMixer {
    /// A mixer for this vehicle.
    pub fn new(v: VehicleConstants) -> Self {
        Self { v }
    }

    /// Eq 12 for VAL: the wrench of a common speed and four arm lengths.
    pub fn forward(&self, omega_rad_s: f64, arm_m: &[f64; MOTOR_COUNT]) -> Wrench {
        let f = self.v.thrust_coeff * omega_rad_s * omega_rad_s;
        let dd = self.v.drag_coeff * omega_rad_s * omega_rad_s;
        let l = arm_m;
        Wrench {
            thrust_n: MOTOR_COUNT as f64 * f,
            torque_nm: [
                f * (l[3] - l[1]),
                f * (l[2] - l[0]),
                dd * (l[1] + l[3] - l[0] - l[2]),
            ],
        }
    }

    /// Arm lengths and the common speed for `w`.
    pub fn mix(&self, w: &Wrench) -> MixerOutput {
        let v = &self.v;
        let wmax = v.omega_max_rad_s;
        let want = (w.thrust_n.max(0.0) / (MOTOR_COUNT as f64 * v.thrust_coeff)).sqrt();
        let omega = if want.is_finite() {
            want.min(wmax)
        } else {
            0.0
        };
        let mut sat = Saturation {
            thrust: differs(
                w.thrust_n,
                MOTOR_COUNT as f64 * v.thrust_coeff * omega * omega,
                w.thrust_n.abs(),
            ),
            ..Saturation::default()
        };
        let f = v.thrust_coeff * omega * omega;
        let dd = v.drag_coeff * omega * omega;
        let l0 = v.arm_nominal_m;
        let range = (v.arm_max_m - l0).min(l0 - v.arm_min_m).max(0.0);
        let [u2, u3, u4] = w.torque_nm.map(|t| if t.is_finite() { t } else { 0.0 });
        let (h2, h3, y) = if f > 0.0 {
            let h2 = (u2 / (2.0 * f)).clamp(-range, range);
            let h3 = (u3 / (2.0 * f)).clamp(-range, range);
            let yaw_room = range - h2.abs().max(h3.abs());
            let y = if dd > 0.0 {
                (u4 / (4.0 * dd)).clamp(-yaw_room, yaw_room)
            } else {
                0.0
            };
            (h2, h3, y)
        } else {
            (0.0, 0.0, 0.0)
        };
        let c24 = l0 + y;
        let c13 = l0 - y;
        let arm_m = [c13 - h3, c24 - h2, c13 + h3, c24 + h2]
            .map(|l: f64| l.clamp(v.arm_min_m, v.arm_max_m));
        let delivered = self.forward(omega, &arm_m);
        for (i, (req, got)) in [u2, u3, u4].iter().zip(delivered.torque_nm).enumerate() {
            sat.torque[i] = differs(*req, got, 1e-6);
        }
        let eps = 1e-12;
        sat.arms = arm_m.map(|l| l >= v.arm_max_m - eps || l <= v.arm_min_m + eps);
        sat.motors =
            [want > wmax || (want.is_finite() && omega >= wmax && sat.thrust); MOTOR_COUNT];
        MixerOutput {
            rotor_speed_rad_s: [omega; MOTOR_COUNT],
            arm_m,
            delivered,
            saturation: sat,
        }
    }
}

/// The standard quadrotor mixer.
///
/// ```
/// use valhil_controllers::{mixer::{StandardMixer, StandardPolicy, Wrench}, VehicleConstants};
/// # let v = VehicleConstants { mass_kg: 2.0, gravity_m_s2: 9.81, thrust_coeff: 3.31e-5, drag_coeff: 7.5e-6, omega_max_rad_s: 500.0, arm_min_m: 0.20, arm_max_m: 0.30, arm_nominal_m: 0.25, standard_arm_m: 0.25 };
/// let m = StandardMixer::new(v, StandardPolicy::Clip);
/// let req = Wrench { thrust_n: 19.62, torque_nm: [0.1, -0.05, 0.02] };
/// let out = m.mix(&req);
/// assert!(!out.saturation.any());
/// assert!((out.delivered.torque_nm[0] - 0.1).abs() < 1e-9);
/// ```
#[derive(Debug, Clone, Copy)]
pub struct StandardMixer {
    v: VehicleConstants,
    policy: StandardPolicy,
}

fn spread(r: &[f64; MOTOR_COUNT]) -> f64 {
    let max = r.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let min = r.iter().copied().fold(f64::INFINITY, f64::min);
    max - min
}

impl StandardMixer {
    /// A mixer for this vehicle with this saturation policy.
    pub fn new(v: VehicleConstants, policy: StandardPolicy) -> Self {
        Self { v, policy }
    }

    /// The policy.
    pub fn policy(&self) -> StandardPolicy {
        self.policy
    }

    /// Eq 12 for the standard airframe.
    pub fn forward(&self, omega_rad_s: &[f64; MOTOR_COUNT]) -> Wrench {
        let v = &self.v;
        let w2 = omega_rad_s.map(|w| w * w);
        let b = v.thrust_coeff;
        let l = v.standard_arm_m;
        Wrench {
            thrust_n: b * w2.iter().sum::<f64>(),
            torque_nm: [
                b * l * (w2[3] - w2[1]),
                b * l * (w2[2] - w2[0]),
                v.drag_coeff * (w2[1] + w2[3] - w2[0] - w2[2]),
            ],
        }
    }

    /// Rotor speeds for `w`.
    pub fn mix(&self, w: &Wrench) -> MixerOutput {
        let v = &self.v;
        let b = v.thrust_coeff;
        let l = v.standard_arm_m;
        let wmax2 = v.omega_max_rad_s * v.omega_max_rad_s;
        let fin = |x: f64| if x.is_finite() { x } else { 0.0 };
        let t = fin(w.thrust_n).max(0.0) / b;
        let a = fin(w.torque_nm[0]) / (b * l);
        let bb = fin(w.torque_nm[1]) / (b * l);
        let c = if v.drag_coeff > 0.0 {
            fin(w.torque_nm[2]) / v.drag_coeff
        } else {
            0.0
        };
        let rp = [-bb / 2.0, -a / 2.0, bb / 2.0, a / 2.0];
        let ry = [-c / 4.0, c / 4.0, -c / 4.0, c / 4.0];
        let mut sat = Saturation::default();
        let w2: [f64; MOTOR_COUNT] = match self.policy {
            StandardPolicy::Clip => {
                let raw: [f64; MOTOR_COUNT] =
                    std::array::from_fn(|i| t / MOTOR_COUNT as f64 + rp[i] + ry[i]);
                sat.motors = raw.map(|w2| !(0.0..=wmax2).contains(&w2));
                raw.map(|w2| w2.clamp(0.0, wmax2))
            }
            StandardPolicy::AttitudePriority => {
                let full: [f64; MOTOR_COUNT] = std::array::from_fn(|i| rp[i] + ry[i]);
                let r = if spread(&full) <= wmax2 {
                    full
                } else if spread(&rp) <= wmax2 {
                    // Give up yaw: the largest fraction of it that still fits (bisection on a
                    // convex spread).
                    let (mut lo, mut hi) = (0.0f64, 1.0f64);
                    for _ in 0..40 {
                        let mid = 0.5 * (lo + hi);
                        let r: [f64; MOTOR_COUNT] = std::array::from_fn(|i| rp[i] + mid * ry[i]);
                        if spread(&r) <= wmax2 {
                            lo = mid
                        } else {
                            hi = mid
                        }
                    }
                    std::array::from_fn(|i| rp[i] + lo * ry[i])
                } else {
                    let k = wmax2 / spread(&rp);
                    rp.map(|x| x * k)
                };
                let rmax = r.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                let rmin = r.iter().copied().fold(f64::INFINITY, f64::min);
                let lo = -rmin;
                let hi = wmax2 - rmax;
                let collective = (t / MOTOR_COUNT as f64).clamp(lo, hi.max(lo));
                let out: [f64; MOTOR_COUNT] =
                    std::array::from_fn(|i| (collective + r[i]).clamp(0.0, wmax2));
                sat.motors = out.map(|w2| (w2 <= 0.0 && t > 0.0) || w2 >= wmax2);
                out
            }
        };
        let omega = w2.map(f64::sqrt);
        let delivered = self.forward(&omega);
        sat.thrust = differs(
            fin(w.thrust_n).max(0.0),
            delivered.thrust_n,
            fin(w.thrust_n).abs(),
        );
        for i in 0..3 {
            sat.torque[i] = differs(fin(w.torque_nm[i]), delivered.torque_nm[i], 1e-6);
        }
        if !sat.thrust && !sat.torque.iter().any(|&s| s) {
            sat.motors = [false; MOTOR_COUNT];
        }
        MixerOutput {
            rotor_speed_rad_s: omega,
            arm_m: [l; MOTOR_COUNT],
            delivered,
            saturation: sat,
        }
    }
}

/// Either mixer, chosen by airframe (enum dispatch keeps the control step cheap).
#[derive(Debug, Clone, Copy)]
pub enum Mixer {
    /// The VAL mixer.
    Val(ValMixer),
    /// The standard mixer.
    Standard(StandardMixer),
}

impl Mixer {
    /// Mixes `w` into actuator commands.
    pub fn mix(&self, w: &Wrench) -> MixerOutput {
        match self {
            Mixer::Val(m) => m.mix(w),
            Mixer::Standard(m) => m.mix(w),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn v() -> VehicleConstants {
        crate::paper_vehicle()
    }

    fn close(a: &Wrench, b: &Wrench, tol: f64) -> bool {
        (a.thrust_n - b.thrust_n).abs() < tol
            && a.torque_nm
                .iter()
                .zip(b.torque_nm)
                .all(|(x, y)| (x - y).abs() < tol)
    }

    #[test]
    fn val_zero_torque_gives_four_equal_arms() {
        for thrust in [5.0, 19.62, 33.0] {
            let out = ValMixer::new(v()).mix(&Wrench {
                thrust_n: thrust,
                torque_nm: [0.0; 3],
            });
            assert_eq!(out.arm_m, [v().arm_nominal_m; 4]);
            assert!(!out.saturation.any());
        }
    }

    #[test]
    fn val_saturates_within_range_with_roll_pitch_first() {
        let m = ValMixer::new(v());
        // Huge roll and yaw: roll takes the full range, yaw gets nothing.
        let out = m.mix(&Wrench {
            thrust_n: 19.62,
            torque_nm: [50.0, 0.0, 50.0],
        });
        assert!(out.saturation.torque[0] && out.saturation.torque[2]);
        assert!(!out.saturation.torque[1]);
        assert!((out.arm_m[3] - 0.30).abs() < 1e-12 && (out.arm_m[1] - 0.20).abs() < 1e-12);
        assert!(out.delivered.torque_nm[2].abs() < 1e-12);
        for l in out.arm_m {
            assert!((0.2..=0.3).contains(&l));
        }
    }

    #[test]
    fn val_thrust_saturation_is_reported() {
        let out = ValMixer::new(v()).mix(&Wrench {
            thrust_n: 100.0,
            torque_nm: [0.0; 3],
        });
        assert_eq!(out.rotor_speed_rad_s, [500.0; 4]);
        assert!(out.saturation.thrust && out.saturation.any_motor());
    }

    #[test]
    fn standard_clip_loses_torque_near_full_speed() {
        let m = StandardMixer::new(v(), StandardPolicy::Clip);
        let hover = 3.37 * 9.81; // 499.7 rad/s per rotor
        let out = m.mix(&Wrench {
            thrust_n: hover,
            torque_nm: [0.5, 0.0, 0.0],
        });
        assert!(out.saturation.torque[0] && out.saturation.motors[3]);
        assert!(out.delivered.torque_nm[0] < 0.5 * 0.6);
        assert!(out.delivered.thrust_n < hover);
    }

    #[test]
    fn standard_priority_keeps_torque_and_gives_up_thrust() {
        let m = StandardMixer::new(v(), StandardPolicy::AttitudePriority);
        let hover = 3.37 * 9.81;
        let out = m.mix(&Wrench {
            thrust_n: hover,
            torque_nm: [0.5, 0.0, 0.0],
        });
        assert!((out.delivered.torque_nm[0] - 0.5).abs() < 1e-9);
        assert!(out.saturation.thrust && !out.saturation.torque[0]);
        for w in out.rotor_speed_rad_s {
            assert!(w <= 500.0 + 1e-9);
        }
    }

    proptest! {
        #[test]
        fn val_round_trip_when_not_saturated(t in 5.0f64..33.0, u2 in -1.0f64..1.0, u3 in -1.0f64..1.0, u4 in -0.3f64..0.3) {
            let m = ValMixer::new(v());
            let req = Wrench { thrust_n: t, torque_nm: [u2, u3, u4] };
            let out = m.mix(&req);
            for l in out.arm_m { prop_assert!((0.2 - 1e-12..=0.3 + 1e-12).contains(&l)); }
            prop_assert!((out.arm_m.iter().sum::<f64>() / 4.0 - 0.25).abs() < 1e-12, "mean held at nominal");
            if !out.saturation.any() {
                prop_assert!(close(&out.delivered, &req, 1e-9), "{:?} vs {:?}", out.delivered, req);
            } else {
                prop_assert!(out.saturation.torque.iter().any(|&s| s) || out.saturation.thrust || out.saturation.any_arm());
            }
        }

        #[test]
        fn val_saturated_output_is_the_forward_model(t in 0.0f64..60.0, u2 in -5.0f64..5.0, u3 in -5.0f64..5.0, u4 in -5.0f64..5.0) {
            let m = ValMixer::new(v());
            let out = m.mix(&Wrench { thrust_n: t, torque_nm: [u2, u3, u4] });
            prop_assert!(close(&out.delivered, &m.forward(out.rotor_speed_rad_s[0], &out.arm_m), 1e-12));
            // Roll and pitch are never sacrificed for yaw: each is delivered in full or at the
            // full half-range.
            let f = v().thrust_coeff * out.rotor_speed_rad_s[0].powi(2);
            for (i, u) in [u2, u3].iter().enumerate() {
                let got = out.delivered.torque_nm[i];
                prop_assert!((got - u).abs() < 1e-9 || (got.abs() - f * 0.1).abs() < 1e-9 || f == 0.0);
            }
        }

        #[test]
        fn standard_round_trip_when_not_saturated(t in 0.0f64..40.0, u2 in -2.0f64..2.0, u3 in -2.0f64..2.0, u4 in -1.0f64..1.0, prio in any::<bool>()) {
            let policy = if prio { StandardPolicy::AttitudePriority } else { StandardPolicy::Clip };
            let m = StandardMixer::new(v(), policy);
            let req = Wrench { thrust_n: t, torque_nm: [u2, u3, u4] };
            let out = m.mix(&req);
            for w in out.rotor_speed_rad_s { prop_assert!((0.0..=500.0 + 1e-9).contains(&w)); }
            prop_assert!(close(&out.delivered, &m.forward(&out.rotor_speed_rad_s), 1e-9));
            if !out.saturation.thrust && !out.saturation.torque.iter().any(|&s| s) {
                prop_assert!(close(&out.delivered, &req, 1e-6));
            }
            if prio {
                // Roll and pitch are delivered in full whenever their spread fits the speed
                // range (max(|A|, |B|) <= w_max^2), whatever happens to thrust and yaw.
                let bl = v().thrust_coeff * v().standard_arm_m;
                if u2.abs().max(u3.abs()) / bl <= 500.0f64.powi(2) {
                    prop_assert!((out.delivered.torque_nm[0] - u2).abs() < 1e-6);
                    prop_assert!((out.delivered.torque_nm[1] - u3).abs() < 1e-6);
                }
            }
        }
    }
}
