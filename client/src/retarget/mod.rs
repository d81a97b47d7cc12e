//! Retargeting a [`Motion`] from the actor's body to the manikin's, the control points' gains, the
//! floor under the targets, and the feasibility watch (paper §I: when the manikin cannot do what the
//! actor does, the springs settle at a compromise, feet keep priority through their stiffness, and
//! the motion is reported infeasible rather than hidden).
//!
//! # Scaling
//! With `G(x) = (s x, s y, a_m + s (z - a_a))`, where `s` is the ratio of the manikin's leg (pelvis
//! above the ankles at rest) to the actor's and `a_m`, `a_a` their ankle heights above the soles, the
//! pelvis and feet go to `G(p)`: a foot flat on the actor's floor is flat on the manikin's. Head and
//! hands go to `G(pelvis) + s_i (p - pelvis)`, scaled about the pelvis by `s_i`, the ratio of their
//! rest distances from the pelvis ([`Scale::Segments`]), or by `s` ([`Scale::Legs`]), the stature
//! ratio ([`Scale::Stature`]), 1 ([`Scale::None`]) or a given factor. A point anchored to the
//! [`Anchor::World`] keeps the actor's world position (what the actor touches stays where it is).
//! The start is aligned: the actor's pelvis at `t = 0` is put over the manikin's, facing +x.
//!
//! Rotations are carried over relative to each skeleton's rest posture (both rigs stand with arms
//! hanging at rest; a mocap rest pose with the arms out is corrected for the hands).
//!
//! # Foot locking
//! A foot target that stands on the floor is kept from sliding ([`FootLockConfig`], footplant
//! cleanup after Kovar, Schreiner and Gleicher, "Footskate cleanup for motion capture editing",
//! SCA 2002, reduced to the feet's targets: the legs follow through the springs). The clips' feet
//! slide mostly while they roll: the actor's foot pitches about its ankle and ball, the manikin's
//! box sole about its heel or toe edge, so the edge on the floor is dragged at the pitch rate times
//! the ankle's height. The lock cancels the horizontal motion of the material point of the sole
//! that touches the floor, so the foot may still roll over that point but not slide; on release it
//! blends back to the motion. It is computed once over the motion (a function of time, the same
//! for `manikin replay`, the live bridge and a looping playback).

mod feasibility;

pub use feasibility::{Feasibility, FeasibilityConfig, Interval, Reason};

use engine::control::{ControlPointSpec, Target};
use engine::math::{so3_log, Vec6};
use engine::model::{Link, Model, SkinShape};
use nalgebra::{Point3, Translation3, UnitQuaternion, Vector3};
use serde::Deserialize;

use crate::motion::{
    slerp, Motion, Pose, HEAD, LEFT_FOOT, LEFT_HAND, PELVIS, POINTS, RIGHT_FOOT, RIGHT_HAND,
};

/// How positions are scaled from the actor to the manikin.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Scale {
    /// Pelvis and feet by the leg ratio `s`; head and hands by the ratio of their chains' lengths
    /// from the pelvis (the default).
    Segments,
    /// Every point by the leg ratio `s`.
    Legs,
    /// Every point by the stature ratio (the manikin's height over the actor's at rest).
    Stature,
    /// No scaling (1), the ankle heights ignored: the actor's positions as they are.
    None,
    /// Every point by this factor.
    Factor(f64),
}

/// Where a point's target lives.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Anchor {
    /// Scaled with the body.
    Body,
    /// Unscaled: the actor's displacement in the world since the start, added to the point's start
    /// pose (the giant's hands rise as far above their start as the actor's do).
    World,
}

/// Per-point settings.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PointSettings {
    /// Whether the point's target is scaled with the body or keeps the actor's world motion.
    pub anchor: Anchor,
    /// Multiplies the stiffness K of [`default_gains`].
    pub stiffness_scale: f64,
    /// Multiplies the coupling damping B_c of [`default_gains`].
    pub damping_scale: f64,
}

impl Default for PointSettings {
    fn default() -> Self {
        PointSettings {
            anchor: Anchor::Body,
            stiffness_scale: 1.0,
            damping_scale: 1.0,
        }
    }
}

/// Retargeting settings.
#[derive(Debug, Clone, PartialEq)]
pub struct RetargetConfig {
    /// How positions are scaled from the actor to the manikin.
    pub scale: Scale,
    /// Per point of [`POINTS`]: anchor and gain scales.
    pub points: [PointSettings; 6],
    /// Raise a target whose link skin would be under the floor `z = 0`.
    pub floor_clamp: bool,
    /// Blend from the manikin's start poses to the motion's first frame over this time (s).
    pub lead_in_s: f64,
    /// Keep the feet's targets from sliding while they stand on the floor.
    pub foot_lock: FootLockConfig,
}

/// Foot locking (see the module documentation). A foot's target locks when the lowest point of
/// its skin comes within `engage_height_m` of the floor while that point moves slower than
/// `max_speed_m_per_s` (a swing foot passing low is not locked); while locked, the target is shifted
/// horizontally so that the material point of the sole on the floor stays where it is; the lock is
/// released when the foot rises above `release_height_m` or the shift exceeds `max_drift_m` (then
/// not locked again before the foot lifts), and the shift returns to zero over `release_s`
/// (smoothstep, so the target does not jump).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FootLockConfig {
    /// Lock the feet at all.
    pub enabled: bool,
    /// The lock engages when the skin's lowest point is this close to the floor (m).
    pub engage_height_m: f64,
    /// The lock releases when the lowest point rises above this (m; not below `engage_height_m`).
    pub release_height_m: f64,
    /// The lock engages only while the lowest point moves slower than this (m/s).
    pub max_speed_m_per_s: f64,
    /// The lock releases when its horizontal shift grows beyond this (m).
    pub max_drift_m: f64,
    /// Time for the shift to return to zero after a release (s).
    pub release_s: f64,
}

impl Default for FootLockConfig {
    fn default() -> Self {
        FootLockConfig {
            enabled: true,
            engage_height_m: 0.005,
            release_height_m: 0.02,
            max_speed_m_per_s: 1.5,
            max_drift_m: 0.1,
            release_s: 0.2,
        }
    }
}

impl FootLockConfig {
    /// Checks the settings; the reason when they are unusable.
    pub fn validate(&self) -> Result<(), String> {
        let ok = |x: f64, hi: f64| x.is_finite() && (0.0..=hi).contains(&x);
        if !(ok(self.engage_height_m, 1.0)
            && ok(self.release_height_m, 1.0)
            && ok(self.max_speed_m_per_s, 100.0)
            && ok(self.max_drift_m, 10.0)
            && ok(self.release_s, 10.0))
        {
            return Err("the foot_lock settings must be finite, non-negative numbers (heights up to 1 m, speed up to 100 m/s, drift up to 10 m, release up to 10 s)".into());
        }
        if self.release_height_m < self.engage_height_m {
            return Err(format!(
                "foot_lock.release_height_m ({}) must not be below engage_height_m ({})",
                self.release_height_m, self.engage_height_m
            ));
        }
        Ok(())
    }
}

/// A foot's lock over the motion: the horizontal shift of its target on a regular grid of motion
/// time (linear between samples).
#[derive(Debug, Clone, Default)]
pub struct FootLockTrack {
    /// Grid step in motion time (s).
    pub step_s: f64,
    /// Per sample: the target's horizontal shift `[x, y]` (m, world).
    pub shift: Vec<[f64; 2]>,
    /// Per sample: true while locked.
    pub locked: Vec<bool>,
}

impl FootLockTrack {
    /// The shift at motion time `t` (m).
    pub fn at(&self, t: f64) -> Vector3<f64> {
        let n = self.shift.len();
        if n == 0 || self.step_s <= 0.0 || !t.is_finite() {
            return Vector3::zeros();
        }
        let x = (t / self.step_s).clamp(0.0, (n - 1) as f64);
        let k = (x.floor() as usize).min(n - 1);
        let (a, b) = (self.shift[k], self.shift[(k + 1).min(n - 1)]);
        let u = x - k as f64;
        Vector3::new(a[0] + (b[0] - a[0]) * u, a[1] + (b[1] - a[1]) * u, 0.0)
    }
}

/// Grid step of the foot lock (s), and the most samples per foot (a 10 000-cycle clip gets a
/// coarser grid rather than hundreds of megabytes).
const LOCK_STEP_S: f64 = 2e-3;
const LOCK_MAX_SAMPLES: usize = 1 << 19;

impl Default for RetargetConfig {
    fn default() -> Self {
        RetargetConfig {
            scale: Scale::Segments,
            points: [PointSettings::default(); 6],
            floor_clamp: true,
            lead_in_s: 1.0,
            foot_lock: FootLockConfig::default(),
        }
    }
}

/// The control points' gains before per-point scaling (diagonals of K, B_c; N/m, N·m/rad, N·s/m,
/// N·m·s/rad). Every point has `K / B_c = 25/s`, as in `StepConfig::default_for`, which keeps the
/// 1 kHz RKMK step far inside its stability region. The pelvis is stiffest: it must drag the whole
/// body through the floating root's damping `B_a` (750 N·s/m for 75 kg at 10/s), and the lag at
/// speed `v` is about `B_a v / ΣK`. The feet come next, and outrank the hands twenty to one: a
/// hand pulled 0.5 m out of reach lifts the body by about `K_hand · 0.5 / ΣK`, under 1 cm.
pub fn default_gains(point: usize) -> (Vec6, Vec6) {
    let g = |k: f64, kr: f64| {
        (
            Vec6::new(k, k, k, kr, kr, kr),
            Vec6::new(k, k, k, kr, kr, kr) / 25.0,
        )
    };
    match point {
        PELVIS => g(30000.0, 1500.0),
        HEAD => g(3000.0, 150.0),
        LEFT_HAND | RIGHT_HAND => g(1000.0, 30.0),
        _ => g(20000.0, 600.0),
    }
}

/// Link names tried for each point on a manikin: the embedded manikin's, then
/// `deepmimic_humanoid.urdf`'s, then `human36.urdf`'s.
pub fn manikin_link_candidates(point: usize) -> &'static [&'static str] {
    match point {
        PELVIS => &["pelvis", "root", "Pelvis"],
        HEAD => &["head", "neck", "middle_head", "Head"],
        LEFT_HAND => &["left_hand", "left_wrist", "LeftHand"],
        RIGHT_HAND => &["right_hand", "right_wrist", "RightHand"],
        LEFT_FOOT => &["left_foot", "left_ankle", "LeftFoot"],
        _ => &["right_foot", "right_ankle", "RightFoot"],
    }
}

/// The control points for `model`: one per point whose link exists, with the scaled gains.
/// Returns the specs and, per point of [`POINTS`], its index among them.
pub fn control_points(
    model: &Model,
    cfg: &RetargetConfig,
) -> (Vec<ControlPointSpec>, [Option<usize>; 6]) {
    let mut specs = Vec::new();
    let mut index = [None; 6];
    for (i, name) in POINTS.iter().enumerate() {
        let Some(link) = manikin_link_candidates(i)
            .iter()
            .find(|l| model.link_index(l).is_some())
        else {
            continue;
        };
        let (k, b) = default_gains(i);
        let s = &cfg.points[i];
        index[i] = Some(specs.len());
        specs.push(ControlPointSpec {
            name: name.to_string(),
            link: link.to_string(),
            offset: Pose::identity(),
            stiffness: k * s.stiffness_scale.max(0.0),
            coupling_damping: b * s.damping_scale.max(0.0),
        });
    }
    (specs, index)
}

/// Per point, the length of `model`'s chain of links from `pelvis_link` to the point's link at
/// `poses` (sum of the distances between successive link origins; `None` when the pelvis is not
/// an ancestor).
pub fn chain_lengths(
    model: &Model,
    poses: &[Pose],
    links: &[Option<usize>; 6],
) -> [Option<f64>; 6] {
    std::array::from_fn(|i| {
        let (mut l, pel) = (links[i]?, links[PELVIS]?);
        let mut len = 0.0;
        for _ in 0..model.links.len() {
            if l == pel {
                return Some(len);
            }
            let p = model.links[l].parent_link?;
            len += (poses[l].translation.vector - poses[p].translation.vector).norm();
            l = p;
        }
        None
    })
}

/// The lowest world point of a skin shape on a link at `pose`.
pub fn shape_lowest_point(shape: &SkinShape, pose: &Pose) -> Vector3<f64> {
    let down = -Vector3::z();
    match shape {
        SkinShape::Sphere { center, radius } => {
            (pose * Point3::from(*center)).coords + down * *radius
        }
        SkinShape::Capsule { a, b, radius } => {
            let (pa, pb) = (
                (pose * Point3::from(*a)).coords,
                (pose * Point3::from(*b)).coords,
            );
            (if pa.z <= pb.z { pa } else { pb }) + down * *radius
        }
        SkinShape::Cuboid {
            pose: local,
            half_extents: h,
        } => {
            let w = pose * local;
            let mut best = w.translation.vector;
            let mut best_z = f64::INFINITY;
            for sx in [-1.0, 1.0] {
                for sy in [-1.0, 1.0] {
                    for sz in [-1.0, 1.0] {
                        let p = (w * Point3::new(sx * h.x, sy * h.y, sz * h.z)).coords;
                        if p.z < best_z {
                            best_z = p.z;
                            best = p;
                        }
                    }
                }
            }
            best
        }
        SkinShape::Cylinder {
            pose: local,
            radius,
            half_length,
        } => {
            let w = pose * local;
            let axis = w.rotation * Vector3::z();
            let c = w.translation.vector;
            let end = if axis.z > 0.0 {
                c - axis * *half_length
            } else {
                c + axis * *half_length
            };
            // Towards the floor, perpendicular to the axis.
            let mut d = down - axis * down.dot(&axis);
            if d.norm() > 1e-12 {
                d = d.normalize();
            }
            end + d * *radius
        }
    }
}

/// The lowest point of a link's skin at `pose` (`None` for a link without skin).
pub fn link_lowest_point(link: &Link, pose: &Pose) -> Option<Vector3<f64>> {
    link.skin
        .iter()
        .map(|s| shape_lowest_point(s, pose))
        .min_by(|a, b| a.z.total_cmp(&b.z))
}

/// Height of the highest skin point (m) at `poses`, the stature the replay and the bridge measure
/// (the highest link origin when there is no skin).
pub fn highest_skin_z(model: &Model, poses: &[Pose]) -> f64 {
    let flip = Pose::from_parts(
        Translation3::identity(),
        UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI),
    );
    let flipped: Vec<Pose> = poses.iter().map(|p| flip * p).collect();
    let top = -lowest_skin_z(model, &flipped);
    if top.is_finite() {
        top
    } else {
        poses.iter().map(|p| p.translation.z).fold(0.0, f64::max)
    }
}

/// Lowest skin height of every link at `poses` (m; +inf without skin).
pub fn lowest_skin_z(model: &Model, poses: &[Pose]) -> f64 {
    model
        .links
        .iter()
        .zip(poses)
        .filter_map(|(l, p)| link_lowest_point(l, p))
        .map(|p| p.z)
        .fold(f64::INFINITY, f64::min)
}

/// Everything precomputed to turn a motion sample into the manikin's targets.
#[derive(Debug, Clone)]
pub struct Retarget {
    /// The settings it was built with.
    pub cfg: RetargetConfig,
    /// Leg ratio `s` and per-point scales `s_i`.
    pub leg_scale: f64,
    /// `s_i`: the scale of each point's position about the pelvis (see [`Scale`]).
    pub point_scale: [f64; 6],
    actor_ankle: f64,
    manikin_ankle: f64,
    yaw: UnitQuaternion<f64>,
    actor_origin: Vector3<f64>,
    manikin_origin: Vector3<f64>,
    /// Per point: rest rotation of the actor (Z up) and the manikin, and the hands' rest correction.
    actor_rest: [UnitQuaternion<f64>; 6],
    manikin_rest: [UnitQuaternion<f64>; 6],
    correction: [UnitQuaternion<f64>; 6],
    start: [Option<Pose>; 6],
    /// Per point anchored to the world: its start minus the actor's aligned start.
    world_offset: [Vector3<f64>; 6],
    /// Per point: the manikin link's skin (for the floor) and the point's offset on it.
    skins: [Option<(Link, Pose)>; 6],
    fd_half_step: f64,
    /// The feet's locks (empty tracks when locking is off or a foot has no skin).
    pub foot_locks: [FootLockTrack; 6],
}

fn ratio(a: f64, b: f64) -> f64 {
    if a.is_finite() && b.is_finite() && b > 1e-6 && a > 1e-6 {
        a / b
    } else {
        1.0
    }
}

impl Retarget {
    /// `start[i]`: pose of point `i` on the manikin standing at its start (soles on z = 0), `None`
    /// when the manikin has no such point; `manikin_stature`: its height (m); `chains[i]`: the
    /// length of the manikin's chain of links from the pelvis to point `i` ([`chain_lengths`]);
    /// `skins[i]`: the link of point `i` and the point's offset on it, for the floor.
    pub fn new(
        motion: &Motion,
        start: [Option<Pose>; 6],
        manikin_stature: f64,
        chains: [Option<f64>; 6],
        skins: [Option<(Link, Pose)>; 6],
        cfg: RetargetConfig,
    ) -> Retarget {
        let floor = motion.rest_floor;
        let z_of = |p: &Option<Pose>| p.map(|p| p.translation.z);
        let mean = |a: Option<f64>, b: Option<f64>| match (a, b) {
            (Some(a), Some(b)) => Some(0.5 * (a + b)),
            (a, b) => a.or(b),
        };
        let actor_ankle = mean(
            z_of(&motion.rest[LEFT_FOOT]),
            z_of(&motion.rest[RIGHT_FOOT]),
        )
        .map_or(0.0, |z| z - floor);
        let actor_pelvis = z_of(&motion.rest[PELVIS]).map_or(1.0, |z| z - floor);
        let manikin_ankle = mean(z_of(&start[LEFT_FOOT]), z_of(&start[RIGHT_FOOT])).unwrap_or(0.0);
        let manikin_pelvis = z_of(&start[PELVIS]).unwrap_or(1.0);
        let legs = ratio(manikin_pelvis - manikin_ankle, actor_pelvis - actor_ankle);
        let stature = ratio(manikin_stature, motion.rest_height);
        let (leg_scale, per_point) = match cfg.scale {
            Scale::Segments => (legs, None),
            Scale::Legs => (legs, Some(legs)),
            Scale::Stature => (stature, Some(stature)),
            Scale::None => (1.0, Some(1.0)),
            Scale::Factor(f) => (f, Some(f)),
        };
        let point_scale = std::array::from_fn(|i| match (i, per_point) {
            (_, Some(s)) => s,
            (PELVIS | LEFT_FOOT | RIGHT_FOOT, None) => leg_scale,
            (_, None) => match (chains[i], motion.chain_length(i)) {
                (Some(m), Some(a)) => ratio(m, a),
                _ => match (motion.rest[i], motion.rest[PELVIS], start[i], start[PELVIS]) {
                    (Some(a), Some(ap), Some(m), Some(mp)) => ratio(
                        (m.translation.vector - mp.translation.vector).norm(),
                        (a.translation.vector - ap.translation.vector).norm(),
                    ),
                    _ => leg_scale,
                },
            },
        });
        let (actor_ankle, manikin_ankle) = if matches!(cfg.scale, Scale::None) {
            (0.0, 0.0)
        } else {
            (actor_ankle, manikin_ankle)
        };
        // Heading at t = 0: the pelvis's rest forward (+x) turned by its rotation from rest.
        let p0 = motion.pose(PELVIS, 0.0);
        let yaw = match (p0, motion.rest[PELVIS]) {
            (Some(p), Some(r)) => {
                let f = p.rotation * r.rotation.inverse() * Vector3::x();
                UnitQuaternion::from_axis_angle(&Vector3::z_axis(), -f.y.atan2(f.x))
            }
            _ => UnitQuaternion::identity(),
        };
        let horizontal = |p: Option<Pose>| {
            p.map_or(Vector3::zeros(), |p| {
                Vector3::new(p.translation.x, p.translation.y, 0.0)
            })
        };
        let ident = UnitQuaternion::identity();
        let correction = std::array::from_fn(|i| {
            if !matches!(i, LEFT_HAND | RIGHT_HAND) {
                return ident;
            }
            // The manikin's arms hang at rest (-z); a mocap rest with the arms out is turned down.
            match motion.rest_segment(i) {
                Some(d) if d.angle(&-Vector3::z()) > 30f64.to_radians() => {
                    UnitQuaternion::rotation_between(&-Vector3::z(), &d).unwrap_or(ident)
                }
                _ => ident,
            }
        });
        let rate = motion.frame_rate_hz();
        let yaw_c = yaw;
        let origin_c = horizontal(p0);
        let world_offset = std::array::from_fn(|i| match (start[i], motion.pose(i, 0.0)) {
            (Some(s), Some(p)) => s.translation.vector - yaw_c * (p.translation.vector - origin_c),
            _ => Vector3::zeros(),
        });
        let mut rt = Retarget {
            foot_locks: Default::default(),
            world_offset,
            leg_scale,
            point_scale,
            actor_ankle,
            manikin_ankle,
            yaw,
            actor_origin: horizontal(p0),
            manikin_origin: horizontal(start[PELVIS]),
            actor_rest: std::array::from_fn(|i| motion.rest[i].map_or(ident, |p| p.rotation)),
            manikin_rest: std::array::from_fn(|i| start[i].map_or(ident, |p| p.rotation)),
            correction,
            start,
            skins,
            fd_half_step: if rate > 0.0 {
                (0.5 / rate).clamp(1e-3, 0.05)
            } else {
                1e-3
            },
            cfg,
        };
        if rt.cfg.foot_lock.enabled {
            for i in [LEFT_FOOT, RIGHT_FOOT] {
                rt.foot_locks[i] = rt.compute_foot_lock(motion, i);
            }
        }
        rt
    }

    /// The lock of foot `i` over the whole motion (see [`FootLockConfig`]).
    fn compute_foot_lock(&self, motion: &Motion, i: usize) -> FootLockTrack {
        let c = self.cfg.foot_lock;
        let Some((link, offset)) = &self.skins[i] else {
            return FootLockTrack::default();
        };
        let dur = motion.duration();
        if !(dur.is_finite() && dur > 0.0) {
            return FootLockTrack::default();
        }
        let n = ((dur / LOCK_STEP_S).ceil() as usize).clamp(1, LOCK_MAX_SAMPLES - 1) + 1;
        let step = dur / (n - 1) as f64;
        let mut track = FootLockTrack {
            step_s: step,
            shift: Vec::with_capacity(n),
            locked: Vec::with_capacity(n),
        };
        let mut shift = Vector3::zeros();
        let (mut locked, mut blocked) = (false, false);
        let mut release: Option<(f64, Vector3<f64>)> = None;
        // The sole's point on the floor at the previous sample: in the link's frame and in the world.
        let mut prev: Option<(Point3<f64>, Vector3<f64>)> = None;
        for k in 0..n {
            let t = k as f64 * step;
            let low = self.motion_pose(motion, i, t).and_then(|p| {
                let link_pose = self.floor(i, p).0 * offset.inverse();
                link_lowest_point(link, &link_pose)
                    .map(|c| (link_pose, c, link_pose.inverse() * Point3::from(c)))
            });
            let Some((link_pose, low, local)) = low else {
                track.shift.push([shift.x, shift.y]);
                track.locked.push(locked);
                continue;
            };
            // Horizontal displacement of last sample's contact point (a material point of the
            // sole): zero for a foot rolling over it, the sliding otherwise.
            let mut slip = prev.map_or(Vector3::zeros(), |(x, c)| (link_pose * x).coords - c);
            slip.z = 0.0;
            prev = Some((local, low));
            let speed = slip.norm() / step;
            if low.z > c.release_height_m {
                blocked = false;
                if locked {
                    locked = false;
                    release = Some((t, shift));
                }
            }
            if locked {
                shift -= slip;
                if shift.norm() > c.max_drift_m {
                    locked = false;
                    blocked = true;
                    release = Some((t, shift));
                }
            } else if !blocked && low.z <= c.engage_height_m && speed <= c.max_speed_m_per_s {
                locked = true;
                release = None;
            }
            if let Some((tr, from)) = release {
                let u = if c.release_s > 0.0 {
                    ((t - tr) / c.release_s).clamp(0.0, 1.0)
                } else {
                    1.0
                };
                shift = from * (1.0 - u * u * (3.0 - 2.0 * u));
                if u >= 1.0 {
                    release = None;
                }
            }
            track.shift.push([shift.x, shift.y]);
            track.locked.push(locked);
        }
        track
    }

    fn align(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.yaw * (p - self.actor_origin)
    }

    fn g(&self, p: &Vector3<f64>) -> Vector3<f64> {
        let s = self.leg_scale;
        Vector3::new(
            s * p.x,
            s * p.y,
            self.manikin_ankle + s * (p.z - self.actor_ankle),
        )
    }

    /// The retargeted pose of point `i` at motion time `t` (no lead-in, no floor).
    pub fn motion_pose(&self, motion: &Motion, i: usize, t: f64) -> Option<Pose> {
        let p = motion.pose(i, t)?;
        let pa = self.align(&p.translation.vector);
        let pos = match (self.cfg.points[i].anchor, i) {
            (Anchor::World, _) => pa + self.world_offset[i] - self.manikin_origin,
            (Anchor::Body, PELVIS | LEFT_FOOT | RIGHT_FOOT) => self.g(&pa),
            (Anchor::Body, _) => {
                let pel = self.align(&motion.pose(PELVIS, t)?.translation.vector);
                self.g(&pel) + (pa - pel) * self.point_scale[i]
            }
        } + self.manikin_origin;
        let rot = self.yaw
            * p.rotation
            * self.actor_rest[i].inverse()
            * self.correction[i]
            * self.manikin_rest[i];
        Some(Pose::from_parts(Translation3::from(pos), rot))
    }

    /// How far the floor raised the target (m), and the raised pose.
    fn floor(&self, i: usize, pose: Pose) -> (Pose, f64) {
        if !self.cfg.floor_clamp {
            return (pose, 0.0);
        }
        let Some((link, offset)) = &self.skins[i] else {
            return (pose, 0.0);
        };
        let link_pose = pose * offset.inverse();
        match link_lowest_point(link, &link_pose) {
            Some(p) if p.z < 0.0 => {
                let mut q = pose;
                q.translation.z -= p.z;
                (q, -p.z)
            }
            _ => (pose, 0.0),
        }
    }

    /// The pose of point `i` at replay time `t` (the lead-in first, then the motion), with the floor
    /// applied; and how much the floor raised it.
    pub fn pose_at(&self, motion: &Motion, i: usize, t: f64) -> Option<(Pose, f64)> {
        let lead = self.cfg.lead_in_s.max(0.0);
        let pose = if t < lead {
            let first = self.motion_pose(motion, i, 0.0)?;
            let start = self.start[i].unwrap_or(first);
            let u = (t / lead).clamp(0.0, 1.0);
            let s = u * u * (3.0 - 2.0 * u);
            let pos = start.translation.vector.lerp(&first.translation.vector, s);
            Pose::from_parts(
                Translation3::from(pos),
                slerp(&start.rotation, &first.rotation, s),
            )
        } else {
            let mut p = self.motion_pose(motion, i, t - lead)?;
            p.translation.vector += self.foot_locks[i].at(t - lead);
            p
        };
        Some(self.floor(i, pose))
    }

    /// Replay time at which the motion ends (s).
    pub fn end_time(&self, motion: &Motion) -> f64 {
        self.cfg.lead_in_s.max(0.0) + motion.duration()
    }

    /// The target of point `i` at replay time `t`: pose, and twist by central finite differences
    /// over the file's half frame period. Also returns how much the floor raised it (m).
    pub fn target(&self, motion: &Motion, i: usize, t: f64) -> Option<(Target, f64)> {
        let (pose, lift) = self.pose_at(motion, i, t)?;
        let h = self.fd_half_step;
        let (ta, tb) = ((t - h).max(0.0), (t + h).min(self.end_time(motion)));
        let mut twist = Vec6::zeros();
        if tb > ta {
            let (a, _) = self.pose_at(motion, i, ta)?;
            let (b, _) = self.pose_at(motion, i, tb)?;
            let v = (b.translation.vector - a.translation.vector) / (tb - ta);
            let w = so3_log(&(b.rotation * a.rotation.inverse())) / (tb - ta);
            twist = Vec6::new(v.x, v.y, v.z, w.x, w.y, w.z);
        }
        Some((
            Target {
                pose,
                twist,
                weight: 1.0,
            },
            lift,
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn feasibility_flags_only_lasting_errors() {
        let mut f = Feasibility::new(
            FeasibilityConfig {
                threshold_m: 0.05,
                min_duration_s: 0.2,
            },
            vec!["h".into()],
        );
        for k in 0..1000 {
            let t = k as f64 * 1e-3;
            let e = if (0.1..0.2).contains(&t) || (0.4..0.8).contains(&t) {
                0.1
            } else {
                0.0
            };
            f.update(0, t, e, None);
            if k == 150 || k == 500 || k == 900 {
                assert!(!f.is_infeasible(0, t), "{t}");
            }
            if k == 700 {
                assert!(f.is_infeasible(0, t));
            }
        }
        f.finish(1.0);
        assert_eq!(f.intervals.len(), 1);
        let iv = &f.intervals[0];
        assert!(
            (iv.start_s - 0.4).abs() < 2e-3
                && (iv.end_s - 0.8).abs() < 2e-3
                && iv.reason == Reason::Reach,
            "{iv:?}"
        );
    }

    /// A walker whose left foot slides forward at 0.1 m/s on the floor for 0.8 s, swings (lifted
    /// 10 cm, 1 m/s) for 0.4 s and slides again; the right foot stands. File axes Y up.
    fn sliding_walker() -> Motion {
        use crate::motion::{MotionData, PointMap};
        let p = |x: f64, y: f64, z: f64| Pose::translation(x, y, z);
        let names = ["Hips", "LFoot", "RFoot", "LToe", "RToe"]
            .map(String::from)
            .to_vec();
        let parents = vec![None, Some(0), Some(0), Some(1), Some(2)];
        let rest = vec![
            p(0.0, 1.0, 0.0),
            p(0.1, 0.08, 0.0),
            p(-0.1, 0.08, 0.0),
            p(0.1, 0.0, 0.1),
            p(-0.1, 0.0, 0.1),
        ];
        let (mut times, mut frames) = (Vec::new(), Vec::new());
        for k in 0..=200 {
            let t = k as f64 * 0.01;
            let (fwd, up) = if t <= 0.8 {
                (0.1 * t, 0.0)
            } else if t <= 1.2 {
                let u = (t - 0.8) / 0.4;
                (0.08 + 0.4 * u, 0.1 * (std::f64::consts::PI * u).sin())
            } else {
                (0.48 + 0.1 * (t - 1.2), 0.0)
            };
            times.push(t);
            frames.push(vec![
                p(0.0, 1.0, 0.3 * t),
                p(0.1, 0.08 + up, fwd),
                p(-0.1, 0.08, 0.0),
                p(0.1, up, fwd + 0.1),
                p(-0.1, 0.0, 0.1),
            ]);
        }
        let data = MotionData::new("walker", names, parents, rest, times, frames, false).unwrap();
        let map = PointMap::parse(
            "pelvis = Hips\nleft_foot = LFoot\nright_foot = RFoot\n",
            "test",
        )
        .unwrap();
        Motion::new(&data, &map).unwrap()
    }

    fn walker_retarget(motion: &Motion, lock: FootLockConfig) -> Retarget {
        let mut start = [None; 6];
        start[PELVIS] = Some(Pose::translation(0.0, 0.0, 1.0));
        start[LEFT_FOOT] = Some(Pose::translation(0.0, 0.1, 0.08));
        start[RIGHT_FOOT] = Some(Pose::translation(0.0, -0.1, 0.08));
        let foot = Link {
            name: "foot".into(),
            mass: 1.0,
            com: Vector3::zeros(),
            skin: vec![SkinShape::Sphere {
                center: Vector3::zeros(),
                radius: 0.08,
            }],
            parent_joint: None,
            parent_link: None,
        };
        let mut skins: [Option<(Link, Pose)>; 6] = Default::default();
        skins[LEFT_FOOT] = Some((foot.clone(), Pose::identity()));
        skins[RIGHT_FOOT] = Some((foot, Pose::identity()));
        let cfg = RetargetConfig {
            lead_in_s: 0.0,
            foot_lock: lock,
            ..RetargetConfig::default()
        };
        Retarget::new(motion, start, 1.7, [None; 6], skins, cfg)
    }

    /// Horizontal speed of the left foot's target between `t` and `t + 1 ms`, and its full step.
    fn step_of(rt: &Retarget, m: &Motion, t: f64) -> (f64, f64) {
        let at = |t: f64| rt.pose_at(m, LEFT_FOOT, t).unwrap().0.translation.vector;
        let d = at(t + 1e-3) - at(t);
        (d.xy().norm() / 1e-3, d.norm())
    }

    #[test]
    fn foot_lock_pins_a_sliding_stance_and_releases_without_a_jump() {
        let m = sliding_walker();
        let free = walker_retarget(
            &m,
            FootLockConfig {
                enabled: false,
                ..FootLockConfig::default()
            },
        );
        let rt = walker_retarget(&m, FootLockConfig::default());
        assert!((free.leg_scale - 1.0).abs() < 1e-9, "{}", free.leg_scale);
        let mut max_free_step: f64 = 0.0;
        let mut max_step: f64 = 0.0;
        for k in 0..1999 {
            let t = k as f64 * 1e-3;
            let (vf, sf) = step_of(&free, &m, t);
            let (v, s) = step_of(&rt, &m, t);
            max_free_step = max_free_step.max(sf);
            max_step = max_step.max(s);
            let stance = (0.02..0.78).contains(&t) || (1.22..1.98).contains(&t);
            if stance {
                // The motion slides at 0.1 m/s; the locked target stands.
                assert!((vf - 0.1).abs() < 0.02, "t {t}: free {vf}");
                assert!(v < 1e-3, "t {t}: locked foot moves at {v} m/s");
            }
        }
        // Released as the foot lifts, blended back to the motion over release_s.
        let lock = FootLockConfig::default();
        let shift = |t: f64| rt.foot_locks[LEFT_FOOT].at(t).norm();
        assert!((shift(0.8) - 0.08).abs() < 5e-3, "{}", shift(0.8));
        assert!(shift(1.1) < 1e-12, "{}", shift(1.1));
        let (a, b) = (
            rt.pose_at(&m, LEFT_FOOT, 1.1).unwrap().0,
            free.pose_at(&m, LEFT_FOOT, 1.1).unwrap().0,
        );
        assert!((a.translation.vector - b.translation.vector).norm() < 1e-12);
        // No jump: per 1 ms step the locked target moves at most as far as the motion does plus
        // the blend's peak rate (1.5 x shift / release_s).
        let blend = 1.5 * 0.08 / lock.release_s * 1e-3;
        assert!(
            max_step <= max_free_step + blend + 1e-6,
            "step {max_step} m vs free {max_free_step} m + blend {blend} m"
        );
        // The twist the controller gets agrees: the stance target is at rest.
        let (tg, _) = rt.target(&m, LEFT_FOOT, 0.4).unwrap();
        assert!(tg.twist.fixed_rows::<2>(0).norm() < 1e-3, "{:?}", tg.twist);
        // The live bridge's playback plays the same locked targets.
        let pb = crate::mocap::Playback::new(m.clone(), rt.clone(), false);
        let (tp, _) = pb.target(LEFT_FOOT, 0.4).unwrap();
        assert!(tp.twist.fixed_rows::<2>(0).norm() < 1e-3, "{:?}", tp.twist);
        assert!((tp.pose.translation.vector - tg.pose.translation.vector).norm() < 1e-12);
    }

    #[test]
    fn foot_lock_lets_go_of_a_foot_that_drifts_too_far() {
        let m = sliding_walker();
        let lock = FootLockConfig {
            max_drift_m: 0.03,
            ..FootLockConfig::default()
        };
        let rt = walker_retarget(&m, lock);
        let tr = &rt.foot_locks[LEFT_FOOT];
        // 3 cm at 0.1 m/s: released at 0.3 s, not locked again in that stance.
        let k = |t: f64| (t / tr.step_s).round() as usize;
        assert!(tr.locked[k(0.2)] && !tr.locked[k(0.35)] && !tr.locked[k(0.7)]);
        assert!(tr.at(0.3).norm() <= 0.03 + 1e-9);
        assert!(tr.at(0.3 + lock.release_s + 0.01).norm() < 1e-12);
        assert!(tr.locked[k(1.35)], "locked again in the next stance");
        let mut prev = rt.pose_at(&m, LEFT_FOOT, 0.0).unwrap().0.translation.vector;
        for j in 1..800 {
            let p = rt
                .pose_at(&m, LEFT_FOOT, j as f64 * 1e-3)
                .unwrap()
                .0
                .translation
                .vector;
            let d = (p - prev).norm();
            assert!(d < 1e-3 * (0.1 + 1.5 * 0.031 / lock.release_s), "{j}: {d}");
            prev = p;
        }
        assert!(FootLockConfig::default().validate().is_ok());
        assert!(FootLockConfig {
            release_height_m: 0.001,
            ..FootLockConfig::default()
        }
        .validate()
        .is_err());
    }

    #[test]
    fn lowest_point_of_a_tilted_capsule() {
        let s = SkinShape::Capsule {
            a: Vector3::zeros(),
            b: Vector3::new(0.0, 0.0, -1.0),
            radius: 0.1,
        };
        let p = shape_lowest_point(&s, &Pose::translation(0.0, 0.0, 2.0));
        assert!((p.z - 0.9).abs() < 1e-12);
    }
}
