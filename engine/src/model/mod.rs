//! The manikin's skeleton (paper §II): a tree of rigid links joined by joints, with the index layout of
//! the configuration `q` and the velocity `ν`, and each link's skin (collision shapes).
//!
//! A `Model` is built once, before the loop, from `LinkSpec`s and `JointSpec`s (by the URDF loader or
//! the anthropometric generator). Building it checks the tree's shape and orders links so that a
//! parent always comes before its children, which is what lets kinematics run as one forward pass.

pub mod anthropometry;
pub mod urdf;

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use thiserror::Error;

/// Rigid transform of a link or a joint frame, in metres.
pub type Pose = Isometry3<f64>;

/// How a joint moves its child relative to its parent (after the joint's fixed `origin`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum JointKind {
    /// Welded: no degree of freedom.
    Fixed,
    /// Rotation about a unit axis of the joint frame; `q` is the angle in radians.
    Revolute {
        /// Rotation axis in the joint frame (made unit by `Model::new`).
        axis: Vector3<f64>,
    },
    /// Like `Revolute`, without limits (URDF `continuous`).
    Continuous {
        /// Rotation axis in the joint frame (made unit by `Model::new`).
        axis: Vector3<f64>,
    },
    /// Translation along a unit axis of the joint frame; `q` in metres.
    Prismatic {
        /// Translation axis in the joint frame (made unit by `Model::new`).
        axis: Vector3<f64>,
    },
    /// Ball joint on SO(3) (Bullet's `spherical` extension). Velocity: angular velocity in the
    /// child frame, 3 entries.
    Spherical,
    /// Free root on SE(3). Velocity `[v; ω]`, world-aligned at the child's origin, 6 entries.
    Floating,
}

impl JointKind {
    /// Entries of this joint in the velocity vector ν.
    pub fn nv(&self) -> usize {
        match self {
            JointKind::Fixed => 0,
            JointKind::Revolute { .. }
            | JointKind::Continuous { .. }
            | JointKind::Prismatic { .. } => 1,
            JointKind::Spherical => 3,
            JointKind::Floating => 6,
        }
    }
    /// Entries of this joint in the configuration vector `q` (quaternions stored `[w, x, y, z]`).
    pub fn nq(&self) -> usize {
        match self {
            JointKind::Fixed => 0,
            JointKind::Revolute { .. }
            | JointKind::Continuous { .. }
            | JointKind::Prismatic { .. } => 1,
            JointKind::Spherical => 4,
            JointKind::Floating => 7,
        }
    }
    /// True for joints whose velocity is one scalar.
    pub fn is_scalar(&self) -> bool {
        self.nv() == 1
    }
}

/// Limits of a spherical joint: a swing cone about the child frame's `twist_axis`, and a twist range
/// about that axis (radians).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SphericalLimits {
    /// Axis `a` in the child frame (normalised when used): the swing is the angle between `a` and its
    /// image `Rᵀa`, the twist the rotation about `a`.
    pub twist_axis: Vector3<f64>,
    /// Largest swing angle θ between `twist_axis` and its image (rad).
    pub swing_max_rad: f64,
    /// Lowest twist angle ψ about `twist_axis` (rad).
    pub twist_lower_rad: f64,
    /// Highest twist angle ψ about `twist_axis` (rad).
    pub twist_upper_rad: f64,
}

/// Position limits of a joint.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum JointLimits {
    /// Unlimited (fixed, continuous and floating joints, or a joint without limits).
    #[default]
    None,
    /// Scalar joints: `lower <= q <= upper`.
    Scalar {
        /// Lowest `q` (rad for revolute, m for prismatic joints; may be `-inf`).
        lower: f64,
        /// Highest `q` (rad for revolute, m for prismatic joints; may be `+inf`).
        upper: f64,
    },
    /// Spherical joints: a swing cone and a twist range.
    Spherical(SphericalLimits),
}

/// A collision shape of a link's skin, in the link frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SkinShape {
    /// Capsule along the local segment `a`-`b` with `radius` (metres).
    Capsule {
        /// One end of the axis segment, in the link frame (m).
        a: Vector3<f64>,
        /// The other end of the axis segment, in the link frame (m).
        b: Vector3<f64>,
        /// Distance of the surface from the segment (m).
        radius: f64,
    },
    /// Sphere of `radius` about `center`.
    Sphere {
        /// Centre in the link frame (m).
        center: Vector3<f64>,
        /// Radius (m).
        radius: f64,
    },
    /// Box with its own pose in the link frame and half extents.
    Cuboid {
        /// Pose of the box's centre and axes in the link frame.
        pose: Pose,
        /// Half side lengths along the box's own x, y, z axes (m).
        half_extents: Vector3<f64>,
    },
    /// Cylinder along the local z axis of `pose`.
    Cylinder {
        /// Pose of the cylinder's centre in the link frame; its axis is the local z.
        pose: Pose,
        /// Radius (m).
        radius: f64,
        /// Half the length along the axis (m), measured from the centre.
        half_length: f64,
    },
}

/// What the URDF loader or the generator gives for a link.
#[derive(Debug, Clone, PartialEq)]
pub struct LinkSpec {
    /// Link name, unique in the model; joints refer to links by it.
    pub name: String,
    /// Mass in kg (0 for massless "virtual" links).
    pub mass: f64,
    /// Centre of mass in the link frame.
    pub com: Vector3<f64>,
    /// Collision shapes in the link frame; empty for a link whose skin is derived or absent.
    pub skin: Vec<SkinShape>,
}

/// What the URDF loader or the generator gives for a joint.
#[derive(Debug, Clone, PartialEq)]
pub struct JointSpec {
    /// Joint name, unique in the model; it names the velocity entries (see `Model::velocity_names`).
    pub name: String,
    /// How the joint moves, with its axis in the joint frame.
    pub kind: JointKind,
    /// Name of the parent link.
    pub parent: String,
    /// Name of the child link.
    pub child: String,
    /// Fixed transform from the parent link frame to the joint frame.
    pub origin: Pose,
    /// Position limits (checked for order and finiteness by `Model::new`).
    pub limits: JointLimits,
}

/// A joint of a built model, with indices resolved.
#[derive(Debug, Clone, PartialEq)]
pub struct Joint {
    /// Joint name, unique in the model.
    pub name: String,
    /// How the joint moves; axes are unit vectors in the joint frame.
    pub kind: JointKind,
    /// Index of the parent link in `Model::links`.
    pub parent_link: usize,
    /// Index of the child link in `Model::links`.
    pub child_link: usize,
    /// Fixed transform from the parent link frame to the joint frame.
    pub origin: Pose,
    /// Position limits.
    pub limits: JointLimits,
    /// First index in `q`.
    pub q_index: usize,
    /// First index in ν (and the Jacobian's columns).
    pub v_index: usize,
}

/// A link of a built model.
#[derive(Debug, Clone, PartialEq)]
pub struct Link {
    /// Link name, unique in the model.
    pub name: String,
    /// Mass in kg (0 for massless "virtual" links).
    pub mass: f64,
    /// Centre of mass in the link frame (m).
    pub com: Vector3<f64>,
    /// Collision shapes in the link frame (derived capsules are added by the collision stage).
    pub skin: Vec<SkinShape>,
    /// The joint whose child this link is; `None` for the root link.
    pub parent_joint: Option<usize>,
    /// The parent link; `None` for the root.
    pub parent_link: Option<usize>,
}

/// The manikin's skeleton and skin. Links are in topological order (parent first, root at 0); joints
/// are in the order of their child links, so `joints[k].child_link` increases with `k`.
#[derive(Debug, Clone, PartialEq)]
pub struct Model {
    /// Name of the manikin (the URDF robot name).
    pub name: String,
    /// Links in topological order, root at 0.
    pub links: Vec<Link>,
    /// Joints in the order of their child links; their `q_index`/`v_index` increase with it.
    pub joints: Vec<Joint>,
    /// Size of `q`.
    pub nq: usize,
    /// Size of ν, the number of degrees of freedom.
    pub nv: usize,
    /// For each link, the joints with degrees of freedom between the root and it, root first.
    pub support: Vec<Vec<usize>>,
}

/// Why a set of links and joints does not make a manikin.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum ModelError {
    /// No links were given.
    #[error("the model has no links")]
    Empty,
    /// Two links share this name.
    #[error("two links are named `{0}`; link names must be unique")]
    DuplicateLink(String),
    /// Two joints share this name.
    #[error("two joints are named `{0}`; joint names must be unique")]
    DuplicateJoint(String),
    /// A joint's parent link is not among the links.
    #[error("joint `{joint}` names parent link `{link}`, which does not exist")]
    MissingParent {
        /// The joint's name.
        joint: String,
        /// The missing parent link's name.
        link: String,
    },
    /// A joint's child link is not among the links.
    #[error("joint `{joint}` names child link `{link}`, which does not exist")]
    MissingChild {
        /// The joint's name.
        joint: String,
        /// The missing child link's name.
        link: String,
    },
    /// A link is the child of more than one joint.
    #[error("link `{link}` is the child of two joints, `{first}` and `{second}`")]
    TwoParents {
        /// The link's name.
        link: String,
        /// The first joint naming it as child.
        first: String,
        /// The second joint naming it as child.
        second: String,
    },
    /// More than one link is no joint's child.
    #[error(
        "the model has {count} root links (`{first}`, `{second}`, ...); a manikin has exactly one"
    )]
    TwoRoots {
        /// Number of root links.
        count: usize,
        /// The first root link's name.
        first: String,
        /// The second root link's name.
        second: String,
    },
    /// The joints form a cycle through the named link.
    #[error("the joints form a cycle through link `{0}`; the skeleton must be a tree")]
    Cycle(String),
    /// Every link is some joint's child, so there is no root.
    #[error(
        "the model has no root link (every link is some joint's child): the joints form a cycle"
    )]
    NoRoot,
    /// A number of a joint (origin, axis or limit) is NaN or infinite.
    #[error("joint `{joint}`: {what} is not finite")]
    NonFinite {
        /// The joint's name.
        joint: String,
        /// Which number: "origin xyz", "origin rpy", "axis", "limit" or "spherical limit".
        what: &'static str,
    },
    /// A link's mass or centre of mass is not finite, or its mass is negative.
    #[error("link `{link}`: {what} is not finite or negative")]
    BadLink {
        /// The link's name.
        link: String,
        /// Which number: "mass" or "centre of mass".
        what: &'static str,
    },
    /// A joint's lower limit (or lower twist limit) is above its upper one.
    #[error("joint `{joint}`: lower limit {lower} is above upper limit {upper}")]
    LimitOrder {
        /// The joint's name.
        joint: String,
        /// The lower limit (rad or m).
        lower: f64,
        /// The upper limit (rad or m).
        upper: f64,
    },
    /// A revolute, continuous or prismatic joint's axis is (nearly) zero.
    #[error("joint `{joint}`: its axis has zero length")]
    ZeroAxis {
        /// The joint's name.
        joint: String,
    },
    /// A floating joint sits below the root; only the root link's joint may float.
    #[error("joint `{joint}` is floating but is not the root's joint; only the root may float")]
    FloatingNotRoot {
        /// The joint's name.
        joint: String,
    },
}

impl Model {
    /// Builds a model: checks names, tree shape, finiteness and limits, orders links parent-first and
    /// assigns the `q` and ν layout. Axes are normalised.
    pub fn new(
        name: &str,
        links: Vec<LinkSpec>,
        joints: Vec<JointSpec>,
    ) -> Result<Model, ModelError> {
        if links.is_empty() {
            return Err(ModelError::Empty);
        }
        let find_link = |n: &str| links.iter().position(|l| l.name == n);
        for (i, l) in links.iter().enumerate() {
            if links[..i].iter().any(|m| m.name == l.name) {
                return Err(ModelError::DuplicateLink(l.name.clone()));
            }
            if !(l.mass.is_finite() && l.mass >= 0.0) {
                return Err(ModelError::BadLink {
                    link: l.name.clone(),
                    what: "mass",
                });
            }
            if !l.com.iter().all(|x| x.is_finite()) {
                return Err(ModelError::BadLink {
                    link: l.name.clone(),
                    what: "centre of mass",
                });
            }
        }
        let mut parent_of: Vec<Option<usize>> = vec![None; links.len()];
        let mut joint_parent = Vec::with_capacity(joints.len());
        for (k, j) in joints.iter().enumerate() {
            if joints[..k].iter().any(|o| o.name == j.name) {
                return Err(ModelError::DuplicateJoint(j.name.clone()));
            }
            check_joint_numbers(j)?;
            let p = find_link(&j.parent).ok_or_else(|| ModelError::MissingParent {
                joint: j.name.clone(),
                link: j.parent.clone(),
            })?;
            let c = find_link(&j.child).ok_or_else(|| ModelError::MissingChild {
                joint: j.name.clone(),
                link: j.child.clone(),
            })?;
            if let Some(prev) = parent_of[c] {
                return Err(ModelError::TwoParents {
                    link: j.child.clone(),
                    first: joints[prev].name.clone(),
                    second: j.name.clone(),
                });
            }
            if p == c {
                return Err(ModelError::Cycle(j.child.clone()));
            }
            parent_of[c] = Some(k);
            joint_parent.push((p, c));
        }
        let roots: Vec<usize> = (0..links.len())
            .filter(|&i| parent_of[i].is_none())
            .collect();
        match roots.len() {
            0 => return Err(ModelError::NoRoot),
            1 => {}
            n => {
                return Err(ModelError::TwoRoots {
                    count: n,
                    first: links[roots[0]].name.clone(),
                    second: links[roots[1]].name.clone(),
                })
            }
        }
        // Depth-first from the root, siblings by joint name: the order urdfdom and so Pinocchio give
        // (urdfdom keeps joints in a name-sorted map), so ν's columns match theirs. Parents come
        // before children and every subtree is a contiguous range.
        let mut by_name: Vec<usize> = (0..joints.len()).collect();
        by_name.sort_by(|&a, &b| joints[b].name.cmp(&joints[a].name));
        let mut order = Vec::with_capacity(links.len());
        let mut stack = vec![roots[0]];
        while let Some(l) = stack.pop() {
            if order.len() > links.len() {
                break;
            }
            order.push(l);
            for &k in &by_name {
                if joint_parent[k].0 == l {
                    stack.push(joint_parent[k].1);
                }
            }
        }
        if order.len() != links.len() {
            // Every link has one parent and one root exists, so the unreached links sit on a cycle.
            let stray = (0..links.len()).find(|i| !order.contains(i)).unwrap_or(0);
            return Err(ModelError::Cycle(links[stray].name.clone()));
        }
        let mut new_index = vec![0usize; links.len()];
        for (n, &old) in order.iter().enumerate() {
            new_index[old] = n;
        }
        let mut out_joints: Vec<Joint> = Vec::with_capacity(joints.len());
        let mut out_links: Vec<Link> = Vec::with_capacity(links.len());
        let (mut nq, mut nv) = (0, 0);
        for &old in &order {
            let spec = &links[old];
            let (parent_joint, parent_link) = match parent_of[old] {
                None => (None, None),
                Some(k) => {
                    let js = &joints[k];
                    let kind = normalise_axis(js)?;
                    if matches!(kind, JointKind::Floating) && parent_of[joint_parent[k].0].is_some()
                    {
                        return Err(ModelError::FloatingNotRoot {
                            joint: js.name.clone(),
                        });
                    }
                    out_joints.push(Joint {
                        name: js.name.clone(),
                        kind,
                        parent_link: new_index[joint_parent[k].0],
                        child_link: new_index[old],
                        origin: js.origin,
                        limits: js.limits,
                        q_index: nq,
                        v_index: nv,
                    });
                    nq += kind.nq();
                    nv += kind.nv();
                    (
                        Some(out_joints.len() - 1),
                        Some(new_index[joint_parent[k].0]),
                    )
                }
            };
            out_links.push(Link {
                name: spec.name.clone(),
                mass: spec.mass,
                com: spec.com,
                skin: spec.skin.clone(),
                parent_joint,
                parent_link,
            });
        }
        let mut support: Vec<Vec<usize>> = Vec::with_capacity(out_links.len());
        for link in &out_links {
            let mut s = match link.parent_link {
                None => Vec::new(),
                Some(p) => support[p].clone(),
            };
            if let Some(j) = link.parent_joint {
                if out_joints[j].kind.nv() > 0 {
                    s.push(j);
                }
            }
            support.push(s);
        }
        Ok(Model {
            name: name.to_string(),
            links: out_links,
            joints: out_joints,
            nq,
            nv,
            support,
        })
    }

    /// Index of the link named `name`.
    pub fn link_index(&self, name: &str) -> Option<usize> {
        self.links.iter().position(|l| l.name == name)
    }

    /// Index of the joint named `name`.
    pub fn joint_index(&self, name: &str) -> Option<usize> {
        self.joints.iter().position(|j| j.name == name)
    }

    /// Total mass in kg.
    pub fn mass(&self) -> f64 {
        self.links.iter().map(|l| l.mass).sum()
    }

    /// The neutral configuration: scalar joints at 0 (clamped into their limits), rotations at identity.
    pub fn neutral(&self) -> Vec<f64> {
        let mut q = vec![0.0; self.nq];
        for j in &self.joints {
            match j.kind {
                JointKind::Spherical => q[j.q_index] = 1.0,
                JointKind::Floating => q[j.q_index + 3] = 1.0,
                JointKind::Fixed => {}
                _ => {
                    if let JointLimits::Scalar { lower, upper } = j.limits {
                        q[j.q_index] = 0.0_f64.clamp(lower, upper);
                    }
                }
            }
        }
        q
    }

    /// Names of the velocity entries (the Jacobian's columns), as `manikin fk`'s `joint_order` (docs/guide/commands.md, "Output formats").
    pub fn velocity_names(&self) -> Vec<String> {
        let mut names = Vec::with_capacity(self.nv);
        for j in &self.joints {
            match j.kind {
                JointKind::Fixed => {}
                JointKind::Spherical => {
                    for s in ["wx", "wy", "wz"] {
                        names.push(format!("{}.{s}", j.name));
                    }
                }
                JointKind::Floating => {
                    for s in ["vx", "vy", "vz", "wx", "wy", "wz"] {
                        names.push(format!("{}.{s}", j.name));
                    }
                }
                _ => names.push(j.name.clone()),
            }
        }
        names
    }

    /// Scales every length (joint origins, prismatic positions stay in q, skins, centres of mass).
    pub fn scaled(mut self, s: f64) -> Model {
        for j in &mut self.joints {
            j.origin.translation.vector *= s;
            if let (JointKind::Prismatic { .. }, JointLimits::Scalar { lower, upper }) =
                (j.kind, j.limits)
            {
                j.limits = JointLimits::Scalar {
                    lower: lower * s,
                    upper: upper * s,
                };
            }
        }
        for l in &mut self.links {
            l.com *= s;
            for sh in &mut l.skin {
                *sh = match *sh {
                    SkinShape::Capsule { a, b, radius } => SkinShape::Capsule {
                        a: a * s,
                        b: b * s,
                        radius: radius * s,
                    },
                    SkinShape::Sphere { center, radius } => SkinShape::Sphere {
                        center: center * s,
                        radius: radius * s,
                    },
                    SkinShape::Cuboid {
                        mut pose,
                        half_extents,
                    } => {
                        pose.translation.vector *= s;
                        SkinShape::Cuboid {
                            pose,
                            half_extents: half_extents * s,
                        }
                    }
                    SkinShape::Cylinder {
                        mut pose,
                        radius,
                        half_length,
                    } => {
                        pose.translation.vector *= s;
                        SkinShape::Cylinder {
                            pose,
                            radius: radius * s,
                            half_length: half_length * s,
                        }
                    }
                };
            }
        }
        self
    }
}

/// Reads a configuration quaternion stored `[w, x, y, z]` at `q[i..i+4]`, normalised.
pub fn quat_at(q: &[f64], i: usize) -> UnitQuaternion<f64> {
    UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
        q[i],
        q[i + 1],
        q[i + 2],
        q[i + 3],
    ))
}

/// Writes a unit quaternion as `[w, x, y, z]` at `q[i..i+4]`.
pub fn set_quat_at(q: &mut [f64], i: usize, r: &UnitQuaternion<f64>) {
    q[i] = r.w;
    q[i + 1] = r.i;
    q[i + 2] = r.j;
    q[i + 3] = r.k;
}

/// Reads the floating root's pose stored `[x, y, z, qw, qx, qy, qz]` at `q[i..i+7]`.
pub fn root_pose_at(q: &[f64], i: usize) -> Pose {
    Isometry3::from_parts(
        Translation3::new(q[i], q[i + 1], q[i + 2]),
        quat_at(q, i + 3),
    )
}

fn check_joint_numbers(j: &JointSpec) -> Result<(), ModelError> {
    let nf = |what| ModelError::NonFinite {
        joint: j.name.clone(),
        what,
    };
    if !j.origin.translation.vector.iter().all(|x| x.is_finite()) {
        return Err(nf("origin xyz"));
    }
    if !j.origin.rotation.coords.iter().all(|x| x.is_finite()) {
        return Err(nf("origin rpy"));
    }
    if let JointKind::Revolute { axis }
    | JointKind::Continuous { axis }
    | JointKind::Prismatic { axis } = j.kind
    {
        if !axis.iter().all(|x| x.is_finite()) {
            return Err(nf("axis"));
        }
    }
    match j.limits {
        JointLimits::None => {}
        JointLimits::Scalar { lower, upper } => {
            if lower.is_nan() || upper.is_nan() {
                return Err(nf("limit"));
            }
            if lower > upper {
                return Err(ModelError::LimitOrder {
                    joint: j.name.clone(),
                    lower,
                    upper,
                });
            }
        }
        JointLimits::Spherical(s) => {
            if ![s.swing_max_rad, s.twist_lower_rad, s.twist_upper_rad]
                .iter()
                .all(|x| x.is_finite())
                || !s.twist_axis.iter().all(|x| x.is_finite())
            {
                return Err(nf("spherical limit"));
            }
            if s.twist_lower_rad > s.twist_upper_rad {
                return Err(ModelError::LimitOrder {
                    joint: j.name.clone(),
                    lower: s.twist_lower_rad,
                    upper: s.twist_upper_rad,
                });
            }
        }
    }
    Ok(())
}

fn normalise_axis(j: &JointSpec) -> Result<JointKind, ModelError> {
    let unit = |a: Vector3<f64>| {
        let n = a.norm();
        if n < 1e-12 {
            Err(ModelError::ZeroAxis {
                joint: j.name.clone(),
            })
        } else {
            Ok(a / n)
        }
    };
    Ok(match j.kind {
        JointKind::Revolute { axis } => JointKind::Revolute { axis: unit(axis)? },
        JointKind::Continuous { axis } => JointKind::Continuous { axis: unit(axis)? },
        JointKind::Prismatic { axis } => JointKind::Prismatic { axis: unit(axis)? },
        k => k,
    })
}

/// A synthetic manikin for scaling studies (benchmarks): a floating root `root` (10 kg) and
/// `branches` chains of `3·depth` revolute joints (axes x, y, z in turn), links `b{branch}_{k}` of
/// 1 kg and 0.1 m with a sphere skin. Degrees of freedom: `6 + 3·branches·depth`.
pub fn synthetic_tree(branches: usize, depth: usize) -> Result<Model, ModelError> {
    let mut links = vec![
        LinkSpec {
            name: "world".into(),
            mass: 0.0,
            com: Vector3::zeros(),
            skin: vec![],
        },
        LinkSpec {
            name: "root".into(),
            mass: 10.0,
            com: Vector3::zeros(),
            skin: vec![],
        },
    ];
    let mut joints = vec![JointSpec {
        name: "root".into(),
        kind: JointKind::Floating,
        parent: "world".into(),
        child: "root".into(),
        origin: Isometry3::identity(),
        limits: JointLimits::None,
    }];
    for b in 0..branches {
        let mut parent = "root".to_string();
        for d in 0..depth * 3 {
            let name = format!("b{b}_{d}");
            links.push(LinkSpec {
                name: name.clone(),
                mass: 1.0,
                com: Vector3::new(0.05, 0.0, 0.0),
                skin: vec![SkinShape::Sphere {
                    center: Vector3::zeros(),
                    radius: 0.02,
                }],
            });
            let angle = b as f64 * 0.7;
            let off = if d == 0 {
                Vector3::new(angle.cos() * 0.1, angle.sin() * 0.1, 0.0)
            } else {
                Vector3::new(0.1, 0.0, 0.0)
            };
            joints.push(JointSpec {
                name: format!("j{b}_{d}"),
                kind: JointKind::Revolute {
                    axis: Vector3::ith(d % 3, 1.0),
                },
                parent: parent.clone(),
                child: name.clone(),
                origin: Isometry3::from_parts(Translation3::from(off), UnitQuaternion::identity()),
                limits: JointLimits::None,
            });
            parent = name;
        }
    }
    Model::new("synthetic", links, joints)
}
