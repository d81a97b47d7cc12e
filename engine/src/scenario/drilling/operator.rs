//! The operator's hands: the drill's scripted path (approach, settle, drill, hold, withdraw), the
//! lamp's place and aim, and the seeded free-hand tremor and drift on top of both (the numbers are
//! explained in the [drilling module's documentation](super)).

use nalgebra::{UnitQuaternion, Vector3};

use super::{DrillingSetup, ToolRole};
use crate::control::Target;
use crate::math::{so3_exp, so3_log, Vec6};
use crate::model::Pose;

/// Seeded sums of sines: the operator's free-hand tremor and drift.
struct Wobble {
    pos: Vec<(Vector3<f64>, f64, f64)>,
    rot: Vec<(Vector3<f64>, f64, f64)>,
}

impl Wobble {
    fn new(seed: u64) -> Wobble {
        let mut s = seed;
        let mut next = move || {
            // SplitMix64.
            s = s.wrapping_add(0x9E3779B97F4A7C15);
            let mut z = s;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58476D1CE4E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D049BB133111EB);
            (z ^ (z >> 31)) as f64 / u64::MAX as f64
        };
        let dir =
            |n: &mut dyn FnMut() -> f64| Vector3::new(n() - 0.5, n() - 0.5, n() - 0.5).normalize();
        let mut pos = vec![];
        let mut rot = vec![];
        for _ in 0..3 {
            pos.push((
                dir(&mut next) * 0.0003,
                8.0 + 4.0 * next(),
                next() * std::f64::consts::TAU,
            ));
        }
        for _ in 0..2 {
            pos.push((
                dir(&mut next) * 0.004,
                0.2 + 0.4 * next(),
                next() * std::f64::consts::TAU,
            ));
        }
        for _ in 0..2 {
            rot.push((
                dir(&mut next) * 2.5f64.to_radians(),
                0.2 + 0.3 * next(),
                next() * std::f64::consts::TAU,
            ));
        }
        rot.push((
            dir(&mut next) * 0.3f64.to_radians(),
            8.0 + 4.0 * next(),
            next() * std::f64::consts::TAU,
        ));
        Wobble { pos, rot }
    }

    /// Offset and rotation vector at time t, and their rates.
    fn at(&self, t: f64) -> (Vector3<f64>, Vector3<f64>, Vector3<f64>, Vector3<f64>) {
        let tau = std::f64::consts::TAU;
        let sum = |terms: &[(Vector3<f64>, f64, f64)]| {
            terms.iter().fold(
                (Vector3::zeros(), Vector3::zeros()),
                |(x, v), (a, f, ph)| {
                    let w = tau * f;
                    (x + a * (w * t + ph).sin(), v + a * (w * (w * t + ph).cos()))
                },
            )
        };
        let (p, v) = sum(&self.pos);
        let (r, w) = sum(&self.rot);
        (p, v, r, w)
    }
}

/// Smooth 0→1 (cubic) over [0, 1].
pub(super) fn smooth(s: f64) -> (f64, f64) {
    let s = s.clamp(0.0, 1.0);
    (s * s * (3.0 - 2.0 * s), 6.0 * s * (1.0 - s))
}

/// How long the operator takes to bring the lamp from where it is held at the start to its place.
const LAMP_PLACE_S: f64 = 1.5;

/// How far in front of the hole the operator brings the bit before entering it (m).
const STANDOFF_M: f64 = 0.10;

/// When the drill has turned to the hole's axis and reached the stand-off (s).
const ALIGNED_S: f64 = 1.5;

/// The operator's intended drill-tip path: from where the tip is at the start to a stand-off
/// [`STANDOFF_M`] in front of the hole (0-1.5 s), approach (1.5-2.5 s), settle (2.5-3 s), drill
/// `depth` (3-6 s), hold (6-6.5 s), withdraw to the stand-off (6.5-8 s). Returns position and
/// velocity.
fn drill_path(setup: &DrillingSetup, start: Vector3<f64>, t: f64) -> (Vector3<f64>, Vector3<f64>) {
    let standoff = setup.hole - setup.hole_axis * STANDOFF_M;
    let entry = setup.hole - setup.hole_axis * 0.005;
    let bottom = setup.hole + setup.hole_axis * setup.depth_m;
    let seg = |a: Vector3<f64>, b: Vector3<f64>, t0: f64, t1: f64| {
        let (s, ds) = smooth((t - t0) / (t1 - t0));
        (a + (b - a) * s, (b - a) * ds / (t1 - t0))
    };
    match t {
        t if t < ALIGNED_S => seg(start, standoff, 0.0, ALIGNED_S),
        t if t < 2.5 => seg(standoff, entry, ALIGNED_S, 2.5),
        t if t < 3.0 => (entry, Vector3::zeros()),
        t if t < 6.0 => seg(entry, bottom, 3.0, 6.0),
        t if t < 6.5 => (bottom, Vector3::zeros()),
        _ => seg(bottom, standoff, 6.5, 8.0),
    }
}

/// A turn from `a` to `b` over [t0, t1], smooth: the orientation and its angular velocity (world);
/// `a` before `t0`, `b` after `t1`, at rest ([`smooth`] clamps).
fn turn(
    a: &UnitQuaternion<f64>,
    b: &UnitQuaternion<f64>,
    t: f64,
    t0: f64,
    t1: f64,
) -> (UnitQuaternion<f64>, Vector3<f64>) {
    let w = so3_log(&(b * a.inverse()));
    let (s, ds) = smooth((t - t0) / (t1 - t0));
    (so3_exp(&(w * s)) * a, w * (ds / (t1 - t0)))
}

/// The operator's target for the drill and the lamp at `t`: the intended pose (no tremor) and the
/// target with tremor and drift.
pub(super) struct Operator {
    setup: DrillingSetup,
    wobble_r: Wobble,
    wobble_l: Wobble,
    /// Ideal drill orientation (the tool's x along the hole's axis), the lamp's place and aim.
    pub(super) ideal: UnitQuaternion<f64>,
    lamp_pos: Vector3<f64>,
    lamp_ideal: UnitQuaternion<f64>,
    /// Where the tools are at the start (the tool frames at the initial posture).
    drill_start: Pose,
    lamp_start: Pose,
}

impl Operator {
    /// The operator of `setup`, holding the drill at `drill_start` and the lamp at `lamp_start`.
    pub(super) fn new(setup: &DrillingSetup, drill_start: Pose, lamp_start: Pose) -> Operator {
        // The lamp's place: in front of the left shoulder, above and left of the hole.
        let lamp_pos = setup.hole + Vector3::new(-0.15, 0.25, 0.12);
        Operator {
            setup: *setup,
            wobble_r: Wobble::new(setup.seed),
            wobble_l: Wobble::new(setup.seed.wrapping_add(1)),
            ideal: UnitQuaternion::rotation_between(&Vector3::x(), &setup.hole_axis)
                .unwrap_or_else(UnitQuaternion::identity),
            lamp_pos,
            lamp_ideal: UnitQuaternion::rotation_between(&Vector3::x(), &(setup.hole - lamp_pos))
                .unwrap_or_else(UnitQuaternion::identity),
            drill_start,
            lamp_start,
        }
    }

    /// The drill's intended pose and twist: along [`drill_path`], turning from its start
    /// orientation to the ideal one on the way to the stand-off.
    fn drill(&self, t: f64) -> (Pose, Vector3<f64>, Vector3<f64>) {
        let (p, v) = drill_path(&self.setup, self.drill_start.translation.vector, t);
        let (r, w) = turn(&self.drill_start.rotation, &self.ideal, t, 0.0, ALIGNED_S);
        (Pose::from_parts(p.into(), r), v, w)
    }

    /// The lamp's intended pose and twist: from its start to its place and aim, then held.
    fn lamp(&self, t: f64) -> (Pose, Vector3<f64>, Vector3<f64>) {
        let a = self.lamp_start.translation.vector;
        let (s, ds) = smooth(t / LAMP_PLACE_S);
        let (r, w) = turn(
            &self.lamp_start.rotation,
            &self.lamp_ideal,
            t,
            0.0,
            LAMP_PLACE_S,
        );
        (
            Pose::from_parts((a + (self.lamp_pos - a) * s).into(), r),
            (self.lamp_pos - a) * (ds / LAMP_PLACE_S),
            w,
        )
    }

    pub(super) fn intended(&self, role: ToolRole, t: f64) -> Pose {
        match role {
            ToolRole::Drill => self.drill(t).0,
            ToolRole::Lamp => self.lamp(t).0,
        }
    }

    pub(super) fn target(&self, role: ToolRole, t: f64) -> Target {
        match role {
            ToolRole::Drill => {
                let (pose, v, w) = self.drill(t);
                let (dp, dv, dr, dw) = self.wobble_r.at(t);
                Target {
                    pose: Pose::from_parts(
                        (pose.translation.vector + dp).into(),
                        so3_exp(&dr) * pose.rotation,
                    ),
                    twist: Vec6::new(
                        v.x + dv.x,
                        v.y + dv.y,
                        v.z + dv.z,
                        w.x + dw.x,
                        w.y + dw.y,
                        w.z + dw.z,
                    ),
                    weight: 1.0,
                }
            }
            ToolRole::Lamp => {
                // The unsupported lamp hand wanders more: twice the drift, 1.5 times the turn.
                let (pose, v, w) = self.lamp(t);
                let (lp, lv, lr, lw) = self.wobble_l.at(t);
                Target {
                    pose: Pose::from_parts(
                        (pose.translation.vector + lp * 2.0).into(),
                        so3_exp(&(lr * 1.5)) * pose.rotation,
                    ),
                    twist: Vec6::new(
                        v.x + 2.0 * lv.x,
                        v.y + 2.0 * lv.y,
                        v.z + 2.0 * lv.z,
                        w.x + 1.5 * lw.x,
                        w.y + 1.5 * lw.y,
                        w.z + 1.5 * lw.z,
                    ),
                    weight: 1.0,
                }
            }
        }
    }
}
