//! The scripted trajectory of `manikin mocap --scripted` (and of the demo's mocap feed): small
//! motions about the manikin's standing poses that a standing person can make, so the body does
//! what it is told and nothing else.
//!
//! The trunk sways: the pelvis ±1 cm and the head ±1.5 cm sideways at 0.25 Hz. The left hand
//! (the lamp) swings: the standing hand hangs at the arm's full reach, so any target below it is
//! out of reach and a target straight above it asks the straight arm for a motion along itself
//! (a singular direction): the whole shoulder, and with it the trunk, would be dragged along, and
//! with it the other hand. The lamp therefore moves on the sphere of the hanging arm's length about
//! the shoulder, 5 cm forward and back and 4 cm sideways, tangent to what the arm can do.

use nalgebra::Vector3;

/// The hanging arm's length assumed for the lamp's sphere, m (shoulder to hand of the 1.75 m
/// manikin; another length only adds a radial motion of a fraction of a millimetre).
pub const ARM_LENGTH_M: f64 = 0.6;

/// The trunk's sway at `t` s: offset and its velocity for the pelvis (`head = false`) or the head.
pub fn sway(t: f64, head: bool) -> (Vector3<f64>, Vector3<f64>) {
    let w = 2.0 * std::f64::consts::PI * 0.25;
    let a = if head { 0.015 } else { 0.01 };
    (
        Vector3::new(0.0, a * (w * t).sin(), 0.0),
        Vector3::new(0.0, a * w * (w * t).cos(), 0.0),
    )
}

/// The lamp hand's offset from its standing pose at `t` s, and its velocity: a slow loop (0.2 Hz)
/// on the sphere of [`ARM_LENGTH_M`] about the shoulder above the hanging hand.
pub fn lamp(t: f64) -> (Vector3<f64>, Vector3<f64>) {
    let w = 2.0 * std::f64::consts::PI * 0.2;
    let (x, vx) = (0.05 * (w * t).sin(), 0.05 * w * (w * t).cos());
    let (y, vy) = (0.04 * (1.0 - (w * t).cos()), 0.04 * w * (w * t).sin());
    let l = ARM_LENGTH_M;
    let d2 = (l * l - x * x - y * y).max(0.0);
    let h = d2.sqrt();
    // z = L − sqrt(L² − x² − y²): on the sphere of radius L about (0, 0, L).
    let vz = if h > 0.0 { (x * vx + y * vy) / h } else { 0.0 };
    (Vector3::new(x, y, l - h), Vector3::new(vx, vy, vz))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_lamp_stays_on_the_arms_sphere_and_its_velocity_is_its_derivative() {
        let shoulder = Vector3::new(0.0, 0.0, ARM_LENGTH_M);
        for k in 0..500 {
            let t = k as f64 * 0.01;
            let (p, v) = lamp(t);
            assert!(((p - shoulder).norm() - ARM_LENGTH_M).abs() < 1e-12);
            // Tangent to the sphere: no motion along the arm.
            assert!(v.dot(&(p - shoulder)).abs() < 1e-12);
            let h = 1e-6;
            let fd = (lamp(t + h).0 - lamp(t - h).0) / (2.0 * h);
            assert!((fd - v).norm() < 1e-6, "{t}: {fd} vs {v}");
            // Never below the hanging hand.
            assert!(p.z >= 0.0);
        }
        let (p, v) = sway(1.0, true);
        let fd = (sway(1.0 + 1e-6, true).0 - sway(1.0 - 1e-6, true).0) / 2e-6;
        assert!((fd - v).norm() < 1e-6 && p.y > 0.0);
    }
}
