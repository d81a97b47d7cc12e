//! The shapes of the collision pass: each skin or scene shape as a convex core (point, segment, box,
//! cylinder, convex polyhedron) with a rounding radius, its bounds, and its pose in the world.

use super::*;

/// A convex core of a shape.
pub(super) enum Core {
    Point(Ball),
    Segment(Segment),
    Cuboid(Cuboid),
    Cylinder(Cylinder),
    Convex(Box<ConvexPolyhedron>),
}

impl Core {
    pub(super) fn support(&self) -> &dyn SupportMap {
        match self {
            Core::Point(b) => b,
            Core::Segment(s) => s,
            Core::Cuboid(c) => c,
            Core::Cylinder(c) => c,
            Core::Convex(c) => c.as_ref(),
        }
    }
}

pub(super) struct Shape {
    /// Owning link, or `None` for a scene shape.
    pub(super) link: Option<usize>,
    pub(super) core: Core,
    /// Rounding radius around the core.
    pub(super) radius: f64,
    /// Core frame in the link frame (skin) or the world (scene).
    pub(super) local: Pose,
    /// Bounding sphere in the local frame.
    pub(super) bound_center: Vector3<f64>,
    pub(super) bound_radius: f64,
    /// Half sizes of the core's box in the local frame (about `bound_center`).
    pub(super) local_half: Vector3<f64>,
    /// Updated each query.
    pub(super) world: PPose,
    pub(super) world_center: Vector3<f64>,
    /// Half sizes of the world-aligned box around the shape (radius included), about
    /// `world_center`: the broad phase's second, tighter test.
    pub(super) world_half: Vector3<f64>,
}

pub(super) fn to_ppose(p: &Pose) -> PPose {
    let t = p.translation.vector;
    let r = p.rotation;
    PPose::from_parts(
        PVec::new(t.x, t.y, t.z),
        PRot::from_xyzw(r.i, r.j, r.k, r.w),
    )
}

pub(super) fn to_pvec(v: &Vector3<f64>) -> PVec {
    PVec::new(v.x, v.y, v.z)
}

pub(super) fn from_pvec(v: PVec) -> Vector3<f64> {
    Vector3::new(v.x, v.y, v.z)
}

impl Shape {
    pub(super) fn new(link: Option<usize>, core: Core, radius: f64, local: Pose) -> Shape {
        // Bounding sphere from the support points along ± each axis (conservative for convex cores).
        let s = core.support();
        let mut lo = Vector3::repeat(f64::INFINITY);
        let mut hi = Vector3::repeat(f64::NEG_INFINITY);
        for k in 0..3 {
            let e = Vector3::ith(k, 1.0);
            hi[k] = from_pvec(s.local_support_point(to_pvec(&e)))[k];
            lo[k] = from_pvec(s.local_support_point(to_pvec(&-e)))[k];
        }
        let c = (lo + hi) * 0.5;
        let bound_radius = (hi - lo).norm() * 0.5 + radius;
        let mut shape = Shape {
            link,
            core,
            radius,
            local,
            bound_center: c,
            bound_radius,
            local_half: (hi - lo) * 0.5,
            world: to_ppose(&local),
            world_center: Vector3::zeros(),
            world_half: Vector3::zeros(),
        };
        shape.set_world(&local);
        shape
    }

    /// Whether the bounding volumes of `self` and `other` come within `margin`: spheres, then
    /// world-aligned boxes (a capsule along a box's face has a sphere far larger than its box).
    #[inline]
    pub(super) fn near(&self, other: &Shape, margin: f64, boxes: bool) -> bool {
        let d = self.world_center - other.world_center;
        if d.norm_squared() > (self.bound_radius + other.bound_radius + margin).powi(2) {
            return false;
        }
        if !boxes {
            return true;
        }
        let reach = self.world_half + other.world_half;
        (0..3).all(|k| d[k].abs() <= reach[k] + margin)
    }

    /// The core as a world segment, when it is one (a capsule's axis, or a sphere's centre twice).
    pub(super) fn world_segment(&self) -> Option<(Vector3<f64>, Vector3<f64>)> {
        match &self.core {
            Core::Segment(s) => Some((
                from_pvec(self.world.transform_point(s.a)),
                from_pvec(self.world.transform_point(s.b)),
            )),
            Core::Point(_) => {
                let c = from_pvec(self.world.translation);
                Some((c, c))
            }
            _ => None,
        }
    }

    pub(super) fn set_world(&mut self, pose: &Pose) {
        self.world = to_ppose(pose);
        self.world_center = (pose * Point3::from(self.bound_center)).coords;
        let r = pose.rotation.to_rotation_matrix();
        let r = r.matrix();
        for k in 0..3 {
            self.world_half[k] = r[(k, 0)].abs() * self.local_half.x
                + r[(k, 1)].abs() * self.local_half.y
                + r[(k, 2)].abs() * self.local_half.z
                + self.radius;
        }
    }
}

pub(super) fn skin_shape(link: usize, s: &SkinShape) -> Option<Shape> {
    let ok = |x: f64| x.is_finite() && x >= 0.0;
    Some(match *s {
        SkinShape::Capsule { a, b, radius } => {
            if !ok(radius) {
                return None;
            }
            Shape::new(
                Some(link),
                Core::Segment(Segment::new(to_pvec(&a), to_pvec(&b))),
                radius,
                Pose::identity(),
            )
        }
        SkinShape::Sphere { center, radius } => {
            if !ok(radius) {
                return None;
            }
            Shape::new(
                Some(link),
                Core::Point(Ball::new(0.0)),
                radius,
                Isometry3::translation(center.x, center.y, center.z),
            )
        }
        SkinShape::Cuboid { pose, half_extents } => {
            if !half_extents.iter().all(|&x| ok(x)) {
                return None;
            }
            // Rounded edges: a core box inside and a radius around it, so that a shallow overlap
            // stays in GJK's separated case and normals turn smoothly over edges.
            let rho = (0.5 * half_extents.min()).min(SKIN_BOX_ROUNDING);
            let core = half_extents.map(|h| h - rho);
            Shape::new(
                Some(link),
                Core::Cuboid(Cuboid::new(to_pvec(&core))),
                rho,
                pose,
            )
        }
        SkinShape::Cylinder {
            pose,
            radius,
            half_length,
        } => {
            if !ok(radius) || !ok(half_length) {
                return None;
            }
            // parry's cylinder runs along its local y; ours along the pose's z.
            let turn =
                UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::FRAC_PI_2);
            let local = pose * Isometry3::from_parts(Default::default(), turn);
            Shape::new(
                Some(link),
                Core::Cylinder(Cylinder::new(half_length, radius)),
                0.0,
                local,
            )
        }
    })
}

/// The skin shapes of `model` (see the module documentation for derived capsules).
pub(super) fn model_shapes(model: &Model, derived_radius: f64) -> Vec<Shape> {
    let mut out = Vec::new();
    for (l, link) in model.links.iter().enumerate() {
        if !link.skin.is_empty() {
            out.extend(link.skin.iter().filter_map(|s| skin_shape(l, s)));
            continue;
        }
        if link.mass <= 0.0 {
            continue;
        }
        let mut any_child = false;
        for j in model.joints.iter().filter(|j| j.parent_link == l) {
            any_child = true;
            let t = j.origin.translation.vector;
            if t.norm() > 1e-6 {
                let seg = SkinShape::Capsule {
                    a: Vector3::zeros(),
                    b: t,
                    radius: derived_radius,
                };
                out.extend(skin_shape(l, &seg));
            }
        }
        if !any_child && link.com.norm() > 1e-6 {
            let seg = SkinShape::Capsule {
                a: Vector3::zeros(),
                b: link.com * 2.0,
                radius: derived_radius,
            };
            out.extend(skin_shape(l, &seg));
        }
    }
    out
}
