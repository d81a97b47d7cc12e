//! The manikin's skin and the scene as parry3d shapes, and the contacts between them. This is the only
//! module that speaks parry (0.31, glam types through `glamx`, f64): poses and vectors are converted
//! here and nowhere else.
//!
//! - Skin: each link's `SkinShape`s; a link with mass and no skin (the links of `human36.urdf`) gets
//!   one capsule per chain segment, from its origin to each child joint's origin (zero-length
//!   segments skipped; a leaf link goes to twice its centre of mass), of radius
//!   [`CollisionConfig::derived_radius`]. Massless links (the virtual links between the axes of a
//!   two-axis joint) get none.
//! - Every shape is a convex *core* (point, segment, box, cylinder, convex hull) plus a radius, so
//!   capsules and spheres are handled by GJK on their cores and only a core-core penetration needs
//!   EPA (kept in the workspace, so it reuses its buffers). The floor is a half-space, met by a
//!   support-point query.
//! - Contacts are generated with a gap margin into a buffer of fixed capacity: when it is full the
//!   deepest contacts are kept and the overflow is counted. One contact (the closest points) per
//!   pair of shapes. Each carries a pair id, used to carry its multiplier to the next step.
//! - Self-collision skips a link's pairs with its parent, with its nearest skinned ancestor, and
//!   with the pairs listed in the configuration.
//! - Broad phase: bounding spheres, tested before every narrow-phase query.

use nalgebra::{Isometry3, Point3, UnitQuaternion, Vector3};
use parry3d_f64::math::{Pose as PPose, Rot3 as PRot, Vector as PVec};
use parry3d_f64::query::epa::EPA;
use parry3d_f64::query::gjk::{self, CsoPoint, GJKResult, VoronoiSimplex};
use parry3d_f64::shape::{Ball, ConvexPolyhedron, Cuboid, Cylinder, Segment, SupportMap};

use crate::contact::scene::Scene;
use crate::model::{Model, Pose, SkinShape};

/// Radius of the rounded edges of skin boxes (m); the box keeps its outer size.
pub const SKIN_BOX_ROUNDING: f64 = 0.005;

/// Parameters of contact generation.
#[derive(Debug, Clone, PartialEq)]
pub struct CollisionConfig {
    /// Most contacts kept per step; the deepest are kept when more are found.
    pub capacity: usize,
    /// Pairs closer than this (m) give a contact, so that it is caught before it penetrates.
    pub margin: f64,
    /// Radius of the capsules derived for skinless links (m).
    pub derived_radius: f64,
    /// Self-collision between the manikin's links.
    pub self_collision: bool,
    /// Link pairs (by name, either order) that never collide with each other.
    pub ignored_pairs: Vec<(String, String)>,
    /// Capsules and spheres against each other by the exact closest points of their segments
    /// ([`segment_closest_points`]), and against boxes by the closest points of a segment and a
    /// box ([`segment_box_closest_points`]), instead of GJK (issue 19; GJK/EPA still decide when
    /// the cores touch); false: GJK for every pair, the former path (feature `oracle`).
    #[cfg(feature = "oracle")]
    pub analytic_pairs: bool,
    /// The broad phase's world-aligned boxes after the bounding spheres, and no floor query for a
    /// shape whose box is above the margin; false: spheres only, the former path (feature
    /// `oracle`).
    #[cfg(feature = "oracle")]
    pub box_bounds: bool,
}

impl CollisionConfig {
    /// Whether capsule and sphere pairs take their closest points (always, but for the `oracle`
    /// feature's former path).
    fn analytic(&self) -> bool {
        #[cfg(feature = "oracle")]
        return self.analytic_pairs;
        #[cfg(not(feature = "oracle"))]
        true
    }

    /// Whether the broad phase uses world boxes (always, but for the `oracle` feature's former
    /// path).
    fn boxes(&self) -> bool {
        #[cfg(feature = "oracle")]
        return self.box_bounds;
        #[cfg(not(feature = "oracle"))]
        true
    }
}

impl Default for CollisionConfig {
    fn default() -> Self {
        CollisionConfig {
            capacity: 64,
            margin: 0.02,
            derived_radius: 0.04,
            self_collision: true,
            ignored_pairs: Vec::new(),
            #[cfg(feature = "oracle")]
            analytic_pairs: true,
            #[cfg(feature = "oracle")]
            box_bounds: true,
        }
    }
}

/// What the second body of a contact is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ContactOther {
    /// The floor half-space.
    #[default]
    Floor,
    /// A scene shape: index into `Scene::boxes` then `Scene::convexes` (boxes first).
    Scene(usize),
    /// Another link of the manikin (self-collision).
    Link(usize),
}

/// A contact between a skin shape of `link` and something else, at the configuration it was found.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Contact {
    /// Identifies the pair of shapes, stable from step to step (warm start).
    pub pair: u32,
    /// Index of the manikin's link (into `Model::links`) whose skin is in contact.
    pub link: usize,
    /// The body on the other side: floor, scene shape or another link.
    pub other: ContactOther,
    /// The closest point on `link`'s skin (world).
    pub point: Vector3<f64>,
    /// The closest point on the other body (world).
    pub other_point: Vector3<f64>,
    /// Unit normal from `link` towards the other body (world).
    pub normal: Vector3<f64>,
    /// Signed distance (m): negative when penetrating.
    pub gap: f64,
    /// The constraint's multiplier, from the last solve (and the warm start of the next).
    pub lambda: f64,
}

/// A convex core of a shape.
enum Core {
    Point(Ball),
    Segment(Segment),
    Cuboid(Cuboid),
    Cylinder(Cylinder),
    Convex(Box<ConvexPolyhedron>),
}

impl Core {
    fn support(&self) -> &dyn SupportMap {
        match self {
            Core::Point(b) => b,
            Core::Segment(s) => s,
            Core::Cuboid(c) => c,
            Core::Cylinder(c) => c,
            Core::Convex(c) => c.as_ref(),
        }
    }
}

struct Shape {
    /// Owning link, or `None` for a scene shape.
    link: Option<usize>,
    core: Core,
    /// Rounding radius around the core.
    radius: f64,
    /// Core frame in the link frame (skin) or the world (scene).
    local: Pose,
    /// Bounding sphere in the local frame.
    bound_center: Vector3<f64>,
    bound_radius: f64,
    /// Half sizes of the core's box in the local frame (about `bound_center`).
    local_half: Vector3<f64>,
    /// Updated each query.
    world: PPose,
    world_center: Vector3<f64>,
    /// Half sizes of the world-aligned box around the shape (radius included), about
    /// `world_center`: the broad phase's second, tighter test.
    world_half: Vector3<f64>,
}

fn to_ppose(p: &Pose) -> PPose {
    let t = p.translation.vector;
    let r = p.rotation;
    PPose::from_parts(
        PVec::new(t.x, t.y, t.z),
        PRot::from_xyzw(r.i, r.j, r.k, r.w),
    )
}

fn to_pvec(v: &Vector3<f64>) -> PVec {
    PVec::new(v.x, v.y, v.z)
}

fn from_pvec(v: PVec) -> Vector3<f64> {
    Vector3::new(v.x, v.y, v.z)
}

impl Shape {
    fn new(link: Option<usize>, core: Core, radius: f64, local: Pose) -> Shape {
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
    fn near(&self, other: &Shape, margin: f64, boxes: bool) -> bool {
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
    fn world_segment(&self) -> Option<(Vector3<f64>, Vector3<f64>)> {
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

    fn set_world(&mut self, pose: &Pose) {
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

fn skin_shape(link: usize, s: &SkinShape) -> Option<Shape> {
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
fn model_shapes(model: &Model, derived_radius: f64) -> Vec<Shape> {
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

/// Skin and scene shapes, the self-collision pairs and the narrow-phase workspace.
pub struct Collision {
    config: CollisionConfig,
    body: Vec<Shape>,
    scene: Vec<Shape>,
    floor: Option<f64>,
    /// Self-collision candidate pairs (indices into `body`).
    self_pairs: Vec<(u16, u16)>,
    simplex: VoronoiSimplex,
    epa: EPA,
    /// Contacts found by the last `generate`, at most `capacity`.
    contacts: Vec<Contact>,
    overflow: usize,
}

/// What the narrow phase found between two shapes.
struct Hit {
    p1: Vector3<f64>,
    p2: Vector3<f64>,
    n: Vector3<f64>,
    dist: f64,
}

impl Collision {
    /// Builds the shapes of `model` and `scene`. Allocates; call once, before the loop.
    pub fn new(model: &Model, scene: &Scene, config: CollisionConfig) -> Collision {
        let body = model_shapes(model, config.derived_radius);
        let mut scene_shapes = Vec::new();
        for b in &scene.boxes {
            scene_shapes.push(Shape::new(
                None,
                Core::Cuboid(Cuboid::new(to_pvec(&b.half_extents))),
                0.0,
                b.pose,
            ));
        }
        for c in &scene.convexes {
            let pts: Vec<PVec> = c.points.iter().map(to_pvec).collect();
            match ConvexPolyhedron::from_convex_hull(&pts) {
                Some(h) => {
                    scene_shapes.push(Shape::new(None, Core::Convex(Box::new(h)), 0.0, c.pose))
                }
                // A flat or degenerate hull: keep the index layout with an empty point far away.
                None => scene_shapes.push(Shape::new(
                    None,
                    Core::Point(Ball::new(0.0)),
                    0.0,
                    Isometry3::translation(0.0, 0.0, -1e6),
                )),
            }
        }
        // Nearest skinned strict ancestor of every link.
        let has_skin: Vec<bool> = (0..model.links.len())
            .map(|l| body.iter().any(|s| s.link == Some(l)))
            .collect();
        let skinned_ancestor: Vec<Option<usize>> = (0..model.links.len())
            .map(|l| {
                let mut p = model.links[l].parent_link;
                while let Some(a) = p {
                    if has_skin[a] {
                        return Some(a);
                    }
                    p = model.links[a].parent_link;
                }
                None
            })
            .collect();
        let ignored = |a: usize, b: usize| {
            let (na, nb) = (&model.links[a].name, &model.links[b].name);
            config
                .ignored_pairs
                .iter()
                .any(|(x, y)| (x == na && y == nb) || (x == nb && y == na))
        };
        let adjacent = |a: usize, b: usize| {
            a == b
                || model.links[a].parent_link == Some(b)
                || model.links[b].parent_link == Some(a)
                || skinned_ancestor[a] == Some(b)
                || skinned_ancestor[b] == Some(a)
        };
        let mut self_pairs = Vec::new();
        if config.self_collision {
            for i in 0..body.len() {
                for j in i + 1..body.len() {
                    let (Some(a), Some(b)) = (body[i].link, body[j].link) else {
                        continue;
                    };
                    if !adjacent(a, b)
                        && !ignored(a, b)
                        && i <= u16::MAX as usize
                        && j <= u16::MAX as usize
                    {
                        self_pairs.push((i as u16, j as u16));
                    }
                }
            }
        }
        let mut c = Collision {
            contacts: Vec::with_capacity(2 * config.capacity),
            config,
            body,
            scene: scene_shapes,
            floor: scene.floor_height,
            self_pairs,
            simplex: VoronoiSimplex::new(),
            epa: EPA::new(),
            overflow: 0,
        };
        c.warm_up_epa();
        c
    }

    /// Runs EPA on deeply overlapping poses of every pair of shape kinds present, so that its
    /// buffers have grown before the loop starts (EPA keeps them between calls).
    fn warm_up_epa(&mut self) {
        let shapes: Vec<&Shape> = self.body.iter().chain(self.scene.iter()).collect();
        for a in 0..shapes.len() {
            for b in a..shapes.len() {
                let (g1, g2) = (shapes[a].core.support(), shapes[b].core.support());
                for k in 0..6 {
                    let s = 0.003 * k as f64;
                    let rot = PRot::from_xyzw(0.3 * k as f64, 0.1, 0.2 * k as f64, 1.0).normalize();
                    let pos12 = PPose::from_parts(PVec::new(s, -s, 0.5 * s), rot);
                    self.simplex
                        .reset(CsoPoint::from_shapes(&pos12, g1, g2, PVec::X));
                    if gjk::closest_points(&pos12, g1, g2, 1.0, true, &mut self.simplex)
                        == GJKResult::Intersection
                    {
                        let _ = self.epa.closest_points(&pos12, g1, g2, &self.simplex);
                    }
                }
            }
        }
        let a = Cuboid::new(PVec::new(0.1, 0.2, 0.3));
        let b = Cylinder::new(0.2, 0.1);
        for k in 0..8 {
            let s = 0.01 * k as f64;
            let pos12 = PPose::from_parts(
                PVec::new(s, 0.5 * s, 0.05),
                PRot::from_xyzw(0.1, 0.2, 0.0, 1.0).normalize(),
            );
            self.simplex
                .reset(CsoPoint::from_shapes(&pos12, &a, &b, PVec::X));
            if gjk::closest_points(&pos12, &a, &b, 1.0, true, &mut self.simplex)
                == GJKResult::Intersection
            {
                let _ = self.epa.closest_points(&pos12, &a, &b, &self.simplex);
            }
        }
    }

    /// The parameters of contact generation.
    pub fn config(&self) -> &CollisionConfig {
        &self.config
    }

    /// Number of skin shapes (derived capsules included).
    pub fn body_shape_count(&self) -> usize {
        self.body.len()
    }

    /// Number of self-collision candidate pairs.
    pub fn self_pair_count(&self) -> usize {
        self.self_pairs.len()
    }

    /// Links of the self-collision candidate pairs (for checks and reports).
    pub fn self_pair_links(&self) -> impl Iterator<Item = (usize, usize)> + '_ {
        self.self_pairs
            .iter()
            .filter_map(|&(i, j)| Some((self.body[i as usize].link?, self.body[j as usize].link?)))
    }

    /// The contacts of the last `generate`.
    pub fn contacts(&self) -> &[Contact] {
        &self.contacts
    }

    /// Mutable contacts (the constraint stage writes their multipliers).
    pub fn contacts_mut(&mut self) -> &mut [Contact] {
        &mut self.contacts
    }

    /// Contacts found beyond the capacity by the last `generate` (the shallowest were dropped).
    pub fn overflow(&self) -> usize {
        self.overflow
    }

    fn update_poses(&mut self, link_poses: &[Pose]) {
        for s in self.body.iter_mut() {
            if let Some(l) = s.link {
                let p = link_poses[l] * s.local;
                s.set_world(&p);
            }
        }
    }

    /// Finds every contact closer than the margin at the link poses `link_poses`, keeping the deepest
    /// `capacity`. Multipliers are carried over from the previous call by pair id. Allocation-free.
    pub fn generate(&mut self, link_poses: &[Pose]) {
        self.update_poses(link_poses);
        let margin = self.config.margin;
        let cap = self.config.capacity;
        // Previous multipliers move to the end of the buffer's spare capacity: keep them in place
        // and read them while the new contacts are written after them.
        let prev_len = self.contacts.len();
        let mut found = 0usize;
        self.overflow = 0;
        let nb = self.body.len();
        let ns = self.scene.len();
        let stride = (nb + ns + 1) as u32;
        // Pair ids: (shape i, other j) and a feature: 0 the closest points, 1..=8 a box vertex.
        let id = |i: usize, j: u32, feature: u32| (i as u32 * stride + j) * 9 + feature;
        // The new contacts are collected behind the previous ones, then moved to the front.
        for i in 0..nb {
            let boxed = matches!(self.body[i].core, Core::Cuboid(_));
            // Nothing of the shape within the margin of the floor: no floor query.
            let boxes = self.config.boxes();
            let above = |s: &Shape, z: f64| boxes && s.world_center.z - s.world_half.z - z > margin;
            if let Some(z) = self.floor.filter(|&z| !above(&self.body[i], z)) {
                if boxed {
                    // A box resting on the floor needs its corners, not one support point.
                    for v in 0..8 {
                        if let Some(h) = self.vertex_floor_hit(i, v, z, margin) {
                            self.push(
                                prev_len,
                                &mut found,
                                cap,
                                id(i, 0, 1 + v as u32),
                                i,
                                ContactOther::Floor,
                                h,
                            );
                        }
                    }
                } else if let Some(h) = self.floor_hit(i, z, margin) {
                    self.push(
                        prev_len,
                        &mut found,
                        cap,
                        id(i, 0, 0),
                        i,
                        ContactOther::Floor,
                        h,
                    );
                }
            }
            for k in 0..ns {
                if !self.body[i].near(&self.scene[k], margin, boxes) {
                    continue;
                }
                let other = ContactOther::Scene(k);
                let mut corners = 0;
                if boxed && matches!(self.scene[k].core, Core::Cuboid(_)) {
                    for v in 0..8 {
                        if let Some(h) = self.vertex_box_hit(i, v, k, margin) {
                            corners += 1;
                            self.push(
                                prev_len,
                                &mut found,
                                cap,
                                id(i, 1 + k as u32, 1 + v as u32),
                                i,
                                other,
                                h,
                            );
                        }
                    }
                }
                if let Some(h) = self.pair_hit(i, k, true, margin) {
                    // Skip the closest points when they are one of the corners already in.
                    if corners == 0 || !self.near_vertex(i, &h.p1) {
                        self.push(
                            prev_len,
                            &mut found,
                            cap,
                            id(i, 1 + k as u32, 0),
                            i,
                            other,
                            h,
                        );
                    }
                }
            }
        }
        for p in 0..self.self_pairs.len() {
            let (i, j) = (self.self_pairs[p].0 as usize, self.self_pairs[p].1 as usize);
            if !self.body[i].near(&self.body[j], margin, self.config.boxes()) {
                continue;
            }
            let (li, lj) = (
                self.body[i].link.unwrap_or(0),
                self.body[j].link.unwrap_or(0),
            );
            let mut corners = 0;
            if matches!(self.body[i].core, Core::Cuboid(_))
                && matches!(self.body[j].core, Core::Cuboid(_))
            {
                // Two boxes: the corners of each against the other (a face-to-face contact needs
                // more than one point).
                for v in 0..8 {
                    if let Some(h) = vertex_box(&self.body[i], v, &self.body[j], margin) {
                        corners += 1;
                        self.push(
                            prev_len,
                            &mut found,
                            cap,
                            id(i, (1 + ns + j) as u32, 1 + v as u32),
                            i,
                            ContactOther::Link(lj),
                            h,
                        );
                    }
                    if let Some(h) = vertex_box(&self.body[j], v, &self.body[i], margin) {
                        corners += 1;
                        self.push(
                            prev_len,
                            &mut found,
                            cap,
                            id(j, (1 + ns + i) as u32, 1 + v as u32),
                            j,
                            ContactOther::Link(li),
                            h,
                        );
                    }
                }
            }
            if let Some(h) = self.pair_hit(i, j, false, margin) {
                if corners == 0 || !(self.near_vertex(i, &h.p1) || self.near_vertex(j, &h.p2)) {
                    let pair = id(i, (1 + ns + j) as u32, 0);
                    self.push(
                        prev_len,
                        &mut found,
                        cap,
                        pair,
                        i,
                        ContactOther::Link(lj),
                        h,
                    );
                }
            }
        }
        // Warm start: carry λ by pair id, then move the new contacts to the front.
        for n in prev_len..prev_len + found {
            let pair = self.contacts[n].pair;
            self.contacts[n].lambda = self.contacts[..prev_len]
                .iter()
                .find(|c| c.pair == pair)
                .map_or(0.0, |c| c.lambda);
        }
        self.contacts.drain(..prev_len);
    }

    /// Adds a contact behind the `prev` old ones; when `cap` are held, replaces the shallowest if
    /// the new one is deeper. Never grows the buffer beyond `prev + cap` (its capacity is reserved
    /// for `2 cap` at most by `reserve_for_generate`).
    #[allow(clippy::too_many_arguments)]
    fn push(
        &mut self,
        prev: usize,
        found: &mut usize,
        cap: usize,
        pair: u32,
        i: usize,
        other: ContactOther,
        h: Hit,
    ) {
        let c = Contact {
            pair,
            link: self.body[i].link.unwrap_or(0),
            other,
            point: h.p1,
            other_point: h.p2,
            normal: h.n,
            gap: h.dist,
            lambda: 0.0,
        };
        if *found < cap {
            if self.contacts.len() < self.contacts.capacity() {
                self.contacts.push(c);
                *found += 1;
            } else {
                self.overflow += 1;
            }
            return;
        }
        self.overflow += 1;
        let slots = &mut self.contacts[prev..prev + *found];
        let mut worst = 0;
        for (k, s) in slots.iter().enumerate() {
            if s.gap > slots[worst].gap {
                worst = k;
            }
        }
        if cap > 0 && c.gap < slots[worst].gap {
            slots[worst] = c;
        }
    }

    /// Reserves the contact buffer (twice the capacity: the previous contacts and the new ones).
    pub fn reserve_for_generate(&mut self) {
        let want = 2 * self.config.capacity;
        if self.contacts.capacity() < want {
            self.contacts.reserve_exact(want - self.contacts.len());
        }
    }

    fn floor_hit(&self, i: usize, height: f64, margin: f64) -> Option<Hit> {
        let s = &self.body[i];
        // Lowest point of the core: support point towards -z.
        let down = s.world.rotation.inverse() * PVec::new(0.0, 0.0, -1.0);
        let p = from_pvec(
            s.world
                .transform_point(s.core.support().local_support_point(down)),
        );
        let dist = p.z - height - s.radius;
        if dist > margin {
            return None;
        }
        let n = Vector3::new(0.0, 0.0, -1.0);
        let p1 = p + n * s.radius;
        Some(Hit {
            p1,
            p2: Vector3::new(p.x, p.y, height),
            n,
            dist,
        })
    }

    /// Vertex `v` (0..8) of body box `i`, in the world.
    fn vertex(&self, i: usize, v: usize) -> Option<PVec> {
        box_vertex(&self.body[i], v)
    }

    fn near_vertex(&self, i: usize, p: &Vector3<f64>) -> bool {
        (0..8).any(|v| {
            self.vertex(i, v)
                .is_some_and(|q| (from_pvec(q) - p).norm() < 1e-6)
        })
    }

    fn vertex_floor_hit(&self, i: usize, v: usize, height: f64, margin: f64) -> Option<Hit> {
        let p = from_pvec(self.vertex(i, v)?);
        let r = self.body[i].radius;
        let dist = p.z - height - r;
        if dist > margin || !dist.is_finite() {
            return None;
        }
        let n = Vector3::new(0.0, 0.0, -1.0);
        Some(Hit {
            p1: p + n * r,
            p2: Vector3::new(p.x, p.y, height),
            n,
            dist,
        })
    }

    fn vertex_box_hit(&self, i: usize, v: usize, k: usize, margin: f64) -> Option<Hit> {
        vertex_box(&self.body[i], v, &self.scene[k], margin)
    }

    /// Closest points between body shape `i` and scene shape `j` (`scene`) or body shape `j`.
    fn pair_hit(&mut self, i: usize, j: usize, scene: bool, margin: f64) -> Option<Hit> {
        let a = &self.body[i];
        let b = if scene { &self.scene[j] } else { &self.body[j] };
        if self.config.analytic() {
            if let Some(h) = analytic_closest(a, b) {
                return (h.dist <= margin).then_some(h);
            }
        }
        gjk_hit(a, b, margin, &mut self.simplex, &mut self.epa)
    }

    /// The deepest penetrations (m, >= 0) at `link_poses`: (scene and floor, self). Checks every
    /// pair, whatever the capacity. For tests and reports; allocation-free.
    pub fn penetration(&mut self, link_poses: &[Pose]) -> (f64, f64) {
        self.update_poses(link_poses);
        let (mut scene, mut own) = (0.0f64, 0.0f64);
        for i in 0..self.body.len() {
            if let Some(h) = self.floor.and_then(|z| self.floor_hit(i, z, 0.0)) {
                scene = scene.max(-h.dist);
            }
            for k in 0..self.scene.len() {
                if let Some(h) = self.pair_hit(i, k, true, 0.0) {
                    scene = scene.max(-h.dist);
                }
            }
        }
        for p in 0..self.self_pairs.len() {
            let (i, j) = (self.self_pairs[p].0 as usize, self.self_pairs[p].1 as usize);
            if let Some(h) = self.pair_hit(i, j, false, 0.0) {
                own = own.max(-h.dist);
            }
        }
        (scene, own)
    }

    /// The self-collision pair of links that overlaps most at `link_poses`, with the overlap (m).
    pub fn worst_self_pair(&mut self, link_poses: &[Pose]) -> Option<(usize, usize, f64)> {
        self.update_poses(link_poses);
        let mut worst: Option<(usize, usize, f64)> = None;
        for p in 0..self.self_pairs.len() {
            let (i, j) = (self.self_pairs[p].0 as usize, self.self_pairs[p].1 as usize);
            if let Some(h) = self.pair_hit(i, j, false, 0.0) {
                if worst.is_none_or(|w| -h.dist > w.2) {
                    worst = Some((
                        self.body[i].link.unwrap_or(0),
                        self.body[j].link.unwrap_or(0),
                        -h.dist,
                    ));
                }
            }
        }
        worst
    }

    /// The deepest penetration of `link`'s skin into the scene and floor (m, >= 0).
    pub fn link_scene_penetration(&mut self, link_poses: &[Pose], link: usize) -> f64 {
        self.update_poses(link_poses);
        let mut worst = 0.0f64;
        for i in 0..self.body.len() {
            if self.body[i].link != Some(link) {
                continue;
            }
            if let Some(h) = self.floor.and_then(|z| self.floor_hit(i, z, 0.0)) {
                worst = worst.max(-h.dist);
            }
            for k in 0..self.scene.len() {
                if let Some(h) = self.pair_hit(i, k, true, 0.0) {
                    worst = worst.max(-h.dist);
                }
            }
        }
        worst
    }
}

/// The closest points of `a` and `b` by GJK (EPA when the cores overlap), within `margin`.
fn gjk_hit(
    a: &Shape,
    b: &Shape,
    margin: f64,
    simplex: &mut VoronoiSimplex,
    epa: &mut EPA,
) -> Option<Hit> {
    let (g1, g2) = (a.core.support(), b.core.support());
    let pos12 = a.world.inv_mul(&b.world);
    let dir = pos12.translation.try_normalize().unwrap_or(PVec::X);
    simplex.reset(CsoPoint::from_shapes(&pos12, g1, g2, dir));
    let rr = a.radius + b.radius;
    let (p1, p2, n1) = match gjk::closest_points(&pos12, g1, g2, margin + rr, true, simplex) {
        GJKResult::ClosestPoints(p1, p2, n1) => (p1, p2, n1),
        GJKResult::Intersection => epa.closest_points(&pos12, g1, g2, simplex)?,
        GJKResult::NoIntersection(_) | GJKResult::Proximity(_) => return None,
    };
    let core_dist = (p2 - p1).dot(n1);
    let n = from_pvec(a.world.rotation * n1);
    let q1 = from_pvec(a.world.transform_point(p1));
    let q2 = from_pvec(a.world.transform_point(p2));
    let dist = core_dist - rr;
    if !(dist.is_finite() && n.iter().all(|x| x.is_finite())) || dist > margin {
        return None;
    }
    Some(Hit {
        p1: q1 + n * a.radius,
        p2: q2 - n * b.radius,
        n,
        dist,
    })
}

/// The closest points of `a` and `b` without GJK when their cores are segments (capsules,
/// spheres) or a segment and a box, at any distance (the caller applies the margin). `None` when
/// GJK must decide: other cores, or cores that touch (no direction between them; EPA gives the
/// penetration).
fn analytic_closest(a: &Shape, b: &Shape) -> Option<Hit> {
    // (closest point of a's core, of b's core), world.
    let (c1, c2) = match (a.world_segment(), b.world_segment()) {
        (Some((p1, q1)), Some((p2, q2))) => segment_closest_points(&p1, &q1, &p2, &q2),
        (Some((p, q)), None) => segment_box_world(&p, &q, b)?,
        (None, Some((p, q))) => {
            let (on_seg, on_box) = segment_box_world(&p, &q, a)?;
            (on_box, on_seg)
        }
        (None, None) => return None,
    };
    let d = c2 - c1;
    let core_dist = d.norm();
    if core_dist <= 1e-9 || !core_dist.is_finite() {
        return None;
    }
    let n = d / core_dist;
    Some(Hit {
        p1: c1 + n * a.radius,
        p2: c2 - n * b.radius,
        n,
        dist: core_dist - (a.radius + b.radius),
    })
}

/// The closest points (on the segment, on the box) of the world segment `p q` and box shape `b`,
/// world; `None` if `b` is not a box.
fn segment_box_world(
    p: &Vector3<f64>,
    q: &Vector3<f64>,
    b: &Shape,
) -> Option<(Vector3<f64>, Vector3<f64>)> {
    let Core::Cuboid(c) = &b.core else {
        return None;
    };
    let local = |x: &Vector3<f64>| from_pvec(b.world.inverse_transform_point(to_pvec(x)));
    let world = |x: &Vector3<f64>| from_pvec(b.world.transform_point(to_pvec(x)));
    let (s, k) = segment_box_closest_points(&local(p), &local(q), &from_pvec(c.half_extents));
    Some((world(&s), world(&k)))
}

/// The closest points `(on the segment, on the box)` of the segment `p q` and the box
/// `[-h, h]` (its own frame). The squared distance to the box along the segment,
/// `f(t) = Σ_k max(0, |p_k + t d_k| − h_k)²`, is convex and quadratic between the (at most six)
/// values of `t` where the segment crosses a face's plane: each piece is minimised in closed form
/// and the least kept. A segment parallel to a face gives one of its closest pairs.
pub fn segment_box_closest_points(
    p: &Vector3<f64>,
    q: &Vector3<f64>,
    h: &Vector3<f64>,
) -> (Vector3<f64>, Vector3<f64>) {
    let d = q - p;
    // The pieces' ends: 0, the crossings inside (0, 1), 1, in increasing order.
    let mut ends = [0.0f64; 8];
    let mut n = 1;
    for k in 0..3 {
        if d[k] != 0.0 {
            for plane in [-h[k], h[k]] {
                let t = (plane - p[k]) / d[k];
                if t > 0.0 && t < 1.0 {
                    ends[n] = t;
                    n += 1;
                }
            }
        }
    }
    ends[n] = 1.0;
    n += 1;
    ends[..n].sort_unstable_by(f64::total_cmp);
    let excess2 = |t: f64| {
        let x = p + d * t;
        (0..3)
            .map(|k| (x[k].abs() - h[k]).max(0.0).powi(2))
            .sum::<f64>()
    };
    let (mut best_t, mut best) = (0.0, excess2(0.0));
    for w in ends[..n].windows(2) {
        let (t0, t1) = (w[0], w[1]);
        if t1 <= t0 {
            continue;
        }
        // On this piece each axis is below, inside or above the box throughout: the piece is
        // Σ over the outside axes of (p_k − bound_k + t d_k)², minimised at t = −B / A.
        let mid = p + d * (0.5 * (t0 + t1));
        let (mut qa, mut qb) = (0.0, 0.0);
        for k in 0..3 {
            let bound = if mid[k] > h[k] {
                h[k]
            } else if mid[k] < -h[k] {
                -h[k]
            } else {
                continue;
            };
            qa += d[k] * d[k];
            qb += d[k] * (p[k] - bound);
        }
        let t = if qa > 0.0 {
            (-qb / qa).clamp(t0, t1)
        } else {
            t0
        };
        let f = excess2(t);
        if f < best {
            (best_t, best) = (t, f);
        }
    }
    let on_segment = p + d * best_t;
    let on_box = Vector3::new(
        on_segment.x.clamp(-h.x, h.x),
        on_segment.y.clamp(-h.y, h.y),
        on_segment.z.clamp(-h.z, h.z),
    );
    (on_segment, on_box)
}

/// The closest points `(c1, c2)` of the segments `p1 q1` and `p2 q2` (either may be a point):
/// C. Ericson, "Real-Time Collision Detection" (2005), §5.1.9. Parallel segments give one of their
/// closest pairs.
pub fn segment_closest_points(
    p1: &Vector3<f64>,
    q1: &Vector3<f64>,
    p2: &Vector3<f64>,
    q2: &Vector3<f64>,
) -> (Vector3<f64>, Vector3<f64>) {
    const EPS: f64 = 1e-18;
    let (d1, d2, r) = (q1 - p1, q2 - p2, p1 - p2);
    let (a, e, f) = (d1.dot(&d1), d2.dot(&d2), d2.dot(&r));
    let (s, t) = if a <= EPS && e <= EPS {
        (0.0, 0.0)
    } else if a <= EPS {
        (0.0, (f / e).clamp(0.0, 1.0))
    } else {
        let c = d1.dot(&r);
        if e <= EPS {
            ((-c / a).clamp(0.0, 1.0), 0.0)
        } else {
            let b = d1.dot(&d2);
            let denom = a * e - b * b;
            let s = if denom > 0.0 {
                ((b * f - c * e) / denom).clamp(0.0, 1.0)
            } else {
                0.0
            };
            let t = (b * s + f) / e;
            if t < 0.0 {
                ((-c / a).clamp(0.0, 1.0), 0.0)
            } else if t > 1.0 {
                (((b - c) / a).clamp(0.0, 1.0), 1.0)
            } else {
                (s, t)
            }
        }
    };
    (p1 + d1 * s, p2 + d2 * t)
}

/// Vertex `v` (0..8) of a box shape, in the world.
fn box_vertex(s: &Shape, v: usize) -> Option<PVec> {
    let Core::Cuboid(c) = &s.core else {
        return None;
    };
    let h = c.half_extents;
    let local = PVec::new(
        if v & 1 == 0 { -h.x } else { h.x },
        if v & 2 == 0 { -h.y } else { h.y },
        if v & 4 == 0 { -h.z } else { h.z },
    );
    Some(s.world.transform_point(local))
}

/// Vertex `v` of box `a` against box `b`: signed distance to `b`, with the normal from the vertex
/// towards `b` (out of `b`'s nearest face when inside).
fn vertex_box(a: &Shape, v: usize, b: &Shape, margin: f64) -> Option<Hit> {
    let Core::Cuboid(c) = &b.core else {
        return None;
    };
    let pw = box_vertex(a, v)?;
    let p = b.world.inverse_transform_point(pw);
    let h = c.half_extents;
    let d = PVec::new(p.x.abs() - h.x, p.y.abs() - h.y, p.z.abs() - h.z);
    let (closest, n_local, dist) = if d.x > 0.0 || d.y > 0.0 || d.z > 0.0 {
        let q = p.clamp(-h, h);
        let dist = (q - p).length();
        if dist - a.radius - b.radius > margin {
            return None;
        }
        (q, (q - p) / dist, dist)
    } else {
        // Inside: out through the nearest face; the normal points into the box.
        let (axis, depth) = if d.x >= d.y && d.x >= d.z {
            (0, d.x)
        } else if d.y >= d.z {
            (1, d.y)
        } else {
            (2, d.z)
        };
        let mut q = p;
        let mut n = PVec::ZERO;
        let sgn = if p[axis] >= 0.0 { 1.0 } else { -1.0 };
        q[axis] = sgn * h[axis];
        n[axis] = -sgn;
        (q, n, depth)
    };
    let n = from_pvec(b.world.rotation * n_local);
    let dist = dist - a.radius - b.radius;
    if !(dist.is_finite() && n.iter().all(|x| x.is_finite())) || dist > margin {
        return None;
    }
    let p1 = from_pvec(pw) + n * a.radius;
    let p2 = from_pvec(b.world.transform_point(closest)) - n * b.radius;
    Some(Hit { p1, p2, n, dist })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Uniform numbers in [-1, 1) from a linear congruential generator seeded with `seed`.
    fn uniform(mut seed: u64) -> impl FnMut() -> f64 {
        move || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((seed >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
        }
    }

    /// `segment_closest_points` against a dense sampling of both segments: its distance is never
    /// above the sampled minimum, never below any sampled pair, and its points lie on the segments.
    #[test]
    fn segment_closest_points_are_the_closest_pair() {
        let mut rnd = uniform(7);
        let n = 100;
        for case in 0..300 {
            let mut v = || Vector3::new(rnd(), rnd(), rnd());
            let (p1, mut q1, p2, mut q2) = (v(), v(), v(), v());
            match case % 5 {
                0 => q1 = p1,                   // a point and a segment
                1 => q2 = p2 + (q1 - p1) * 0.5, // parallel
                2 => (q1, q2) = (p1, p2),       // two points
                _ => {}
            }
            let (c1, c2) = segment_closest_points(&p1, &q1, &p2, &q2);
            let d = (c2 - c1).norm();
            let on = |c: &Vector3<f64>, p: &Vector3<f64>, q: &Vector3<f64>| {
                let e = q - p;
                let t = if e.norm_squared() > 0.0 {
                    (c - p).dot(&e) / e.norm_squared()
                } else {
                    0.0
                };
                (-1e-12..=1.0 + 1e-12).contains(&t) && (p + e * t - c).norm() < 1e-12
            };
            assert!(
                on(&c1, &p1, &q1) && on(&c2, &p2, &q2),
                "case {case}: points off the segments"
            );
            let mut best = f64::INFINITY;
            for i in 0..=n {
                let a = p1 + (q1 - p1) * (i as f64 / n as f64);
                for j in 0..=n {
                    let b = p2 + (q2 - p2) * (j as f64 / n as f64);
                    best = best.min((b - a).norm());
                }
            }
            let step = ((q1 - p1).norm() + (q2 - p2).norm()) / n as f64;
            assert!(
                d <= best + 1e-12,
                "case {case}: {d} above the sampled minimum {best}"
            );
            assert!(
                d >= best - step,
                "case {case}: {d} far below the sampled minimum {best}"
            );
        }
    }

    /// `segment_box_closest_points` against a dense sampling of the segment: its distance is never
    /// above the sampled minimum, never below it by more than a sampling step, and its points lie
    /// on the segment and on the box.
    #[test]
    fn segment_box_closest_points_are_the_closest_pair() {
        let mut rnd = uniform(11);
        let n = 4000;
        for case in 0..400 {
            let h = Vector3::new(0.05 + rnd().abs(), 0.05 + rnd().abs(), 0.05 + rnd().abs()) * 0.5;
            let mut v = || Vector3::new(rnd(), rnd(), rnd()) * 1.5;
            let (p, mut q) = (v(), v());
            match case % 4 {
                0 => q = p,                                     // a sphere's centre
                1 => q = p + Vector3::new(q.x - p.x, 0.0, 0.0), // along an axis: parallel faces
                _ => {}
            }
            let (on_seg, on_box) = segment_box_closest_points(&p, &q, &h);
            let box_dist = |x: &Vector3<f64>| {
                Vector3::new(
                    (x.x.abs() - h.x).max(0.0),
                    (x.y.abs() - h.y).max(0.0),
                    (x.z.abs() - h.z).max(0.0),
                )
                .norm()
            };
            let e = q - p;
            let t = if e.norm_squared() > 0.0 {
                (on_seg - p).dot(&e) / e.norm_squared()
            } else {
                0.0
            };
            assert!(
                (-1e-12..=1.0 + 1e-12).contains(&t) && (p + e * t - on_seg).norm() < 1e-12,
                "case {case}: the point is off the segment"
            );
            assert!(
                (0..3).all(|k| on_box[k].abs() <= h[k]),
                "case {case}: the point is off the box"
            );
            let d = (on_box - on_seg).norm();
            assert!(
                (d - box_dist(&on_seg)).abs() < 1e-12,
                "case {case}: not the box's closest point"
            );
            let best = (0..=n)
                .map(|i| box_dist(&(p + e * (i as f64 / n as f64))))
                .fold(f64::INFINITY, f64::min);
            assert!(
                d <= best + 1e-12,
                "case {case}: {d} above the sampled minimum {best}"
            );
            assert!(
                d >= best - e.norm() / n as f64,
                "case {case}: {d} far below the sampled minimum {best}"
            );
        }
    }

    /// Capsules and spheres against boxes, by their segments and by GJK: the same distance and
    /// normal wherever the cores are apart (GJK's own tolerance, 1e-6 m), at random poses.
    #[test]
    fn capsules_against_boxes_agree_with_gjk() {
        let mut rnd = uniform(3);
        let (mut simplex, mut epa) = (VoronoiSimplex::new(), EPA::new());
        let mut compared = 0;
        for case in 0..500 {
            let mut pose = || {
                let axis = Vector3::new(rnd(), rnd(), rnd());
                Isometry3::from_parts(
                    Vector3::new(rnd(), rnd(), rnd()).scale(0.3).into(),
                    UnitQuaternion::from_scaled_axis(axis * 2.0),
                )
            };
            let (pa, pb) = (pose(), pose());
            let h = Vector3::new(0.1 + 0.1 * rnd(), 0.06 + 0.05 * rnd(), 0.12 + 0.1 * rnd());
            let bx = Shape::new(None, Core::Cuboid(Cuboid::new(to_pvec(&h))), 0.005, pb);
            let half = if case % 3 == 0 {
                0.0
            } else {
                0.15 * rnd().abs()
            };
            let core = if half == 0.0 {
                Core::Point(Ball::new(0.0))
            } else {
                Core::Segment(Segment::new(
                    PVec::new(0.0, 0.0, -half),
                    PVec::new(0.0, 0.0, half),
                ))
            };
            let cap = Shape::new(Some(0), core, 0.04, pa);
            for (a, b) in [(&cap, &bx), (&bx, &cap)] {
                let Some(fast) = analytic_closest(a, b) else {
                    continue; // cores touching: GJK/EPA's case
                };
                let slow = gjk_hit(a, b, f64::INFINITY, &mut simplex, &mut epa).unwrap();
                assert!(
                    (fast.dist - slow.dist).abs() < 1e-6,
                    "case {case}: distance {} by segments, {} by GJK",
                    fast.dist,
                    slow.dist
                );
                assert!(
                    fast.n.dot(&slow.n) > 1.0 - 1e-6,
                    "case {case}: normals differ"
                );
                assert!((fast.p2 - fast.p1 - fast.n * fast.dist).norm() < 1e-9);
                compared += 1;
            }
        }
        assert!(compared > 600, "{compared} pairs apart");
    }
}
