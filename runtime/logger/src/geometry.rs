//! The vehicle's pose and arms as Rerun draws them: the attitude quaternion and the four arm
//! strips.

/// The rotation quaternion `[x, y, z, w]` of ZYX Euler angles (roll about x, then pitch about
/// y, then yaw about z, applied as `R = Rz(yaw) Ry(pitch) Rx(roll)`).
///
/// ```
/// let q = valhil_logger::quaternion_zyx([0.0, 0.0, std::f64::consts::FRAC_PI_2]);
/// assert!((q[2] - 0.5f32.sqrt()).abs() < 1e-6 && (q[3] - 0.5f32.sqrt()).abs() < 1e-6);
/// ```
pub fn quaternion_zyx([roll, pitch, yaw]: [f64; 3]) -> [f32; 4] {
    let (sr, cr) = (roll / 2.0).sin_cos();
    let (sp, cp) = (pitch / 2.0).sin_cos();
    let (sy, cy) = (yaw / 2.0).sin_cos();
    [
        (sr * cp * cy - cr * sp * sy) as f32,
        (cr * sp * cy + sr * cp * sy) as f32,
        (cr * cp * sy - sr * sp * cy) as f32,
        (cr * cp * cy + sr * sp * sy) as f32,
    ]
}

/// The four arms as line strips from the body origin, body frame: M1 at +x, M2 at -y, M3 at
/// -x, M4 at +y, each `arm_m[i]` long.
///
/// ```
/// let s = valhil_logger::arm_strips([0.1, 0.2, 0.3, 0.4]);
/// assert_eq!(s[1][1], [0.0, -0.2, 0.0]);
/// assert_eq!(s[3][1], [0.0, 0.4, 0.0]);
/// ```
pub fn arm_strips(arm_m: [f64; 4]) -> [[[f32; 3]; 2]; 4] {
    let l = arm_m.map(|a| a as f32);
    [
        [[0.0; 3], [l[0], 0.0, 0.0]],
        [[0.0; 3], [0.0, -l[1], 0.0]],
        [[0.0; 3], [-l[2], 0.0, 0.0]],
        [[0.0; 3], [0.0, l[3], 0.0]],
    ]
}
