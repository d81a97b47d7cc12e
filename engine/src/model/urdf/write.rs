//! A [`Model`] written back as URDF text.

use std::fmt::Write as _;

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

use crate::model::{JointKind, JointLimits, Link, Model, Pose, SkinShape};

/// Writes a model as URDF text that [`load_urdf_str`] reads back into the same model (origins to
/// within rounding of the roll-pitch-yaw conversion). Inertia tensors are written as zero, the model
/// having none; spherical joints' limits, which URDF cannot hold, are written as a comment.
pub fn write_urdf(model: &Model) -> String {
    write_urdf_with_inertia(model, |_| None)
}

/// Like [`write_urdf`], with each link's inertia tensor about its centre of mass, in the link frame,
/// as `[ixx, iyy, izz, ixy, ixz, iyz]` (kg m²), when `inertia` gives one.
pub fn write_urdf_with_inertia(
    model: &Model,
    inertia: impl Fn(&Link) -> Option<[f64; 6]>,
) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "<?xml version=\"1.0\"?>");
    let _ = writeln!(s, "<robot name=\"{}\">", escape(&model.name));
    for l in &model.links {
        write_link(&mut s, l, inertia(l));
    }
    let name_of = |i: usize| model.links.get(i).map(|l| l.name.as_str()).unwrap_or("");
    for j in &model.joints {
        let kind = match j.kind {
            JointKind::Fixed => "fixed",
            JointKind::Revolute { .. } => "revolute",
            JointKind::Continuous { .. } => "continuous",
            JointKind::Prismatic { .. } => "prismatic",
            JointKind::Spherical => "spherical",
            JointKind::Floating => "floating",
        };
        let _ = writeln!(s, "  <joint name=\"{}\" type=\"{kind}\">", escape(&j.name));
        let _ = writeln!(
            s,
            "    <parent link=\"{}\"/>",
            escape(name_of(j.parent_link))
        );
        let _ = writeln!(s, "    <child link=\"{}\"/>", escape(name_of(j.child_link)));
        let _ = writeln!(s, "    {}", origin_tag(&j.origin));
        match j.kind {
            JointKind::Revolute { axis }
            | JointKind::Continuous { axis }
            | JointKind::Prismatic { axis } => {
                let _ = writeln!(s, "    <axis xyz=\"{}\"/>", num3(&axis));
            }
            _ => {}
        }
        match j.limits {
            JointLimits::Scalar { lower, upper }
                if !matches!(j.kind, JointKind::Continuous { .. }) =>
            {
                let _ = writeln!(
                    s,
                    "    <limit lower=\"{}\" upper=\"{}\" effort=\"0\" velocity=\"0\"/>",
                    num(lower),
                    num(upper)
                );
            }
            JointLimits::Spherical(l) => {
                let _ = writeln!(
                    s,
                    "    <!-- spherical limits (not URDF): swing <= {} rad about twist axis {}, twist in [{}, {}] rad -->",
                    num(l.swing_max_rad),
                    num3(&l.twist_axis),
                    num(l.twist_lower_rad),
                    num(l.twist_upper_rad)
                );
            }
            _ => {}
        }
        let _ = writeln!(s, "  </joint>");
    }
    let _ = writeln!(s, "</robot>");
    s
}

pub(super) fn write_link(s: &mut String, l: &Link, inertia: Option<[f64; 6]>) {
    let empty =
        l.skin.is_empty() && l.mass == 0.0 && l.com == Vector3::zeros() && inertia.is_none();
    if empty {
        let _ = writeln!(s, "  <link name=\"{}\"/>", escape(&l.name));
        return;
    }
    let _ = writeln!(s, "  <link name=\"{}\">", escape(&l.name));
    let [ixx, iyy, izz, ixy, ixz, iyz] = inertia.unwrap_or([0.0; 6]);
    let _ = writeln!(s, "    <inertial>");
    let _ = writeln!(s, "      <origin xyz=\"{}\" rpy=\"0 0 0\"/>", num3(&l.com));
    let _ = writeln!(s, "      <mass value=\"{}\"/>", num(l.mass));
    let _ = writeln!(
        s,
        "      <inertia ixx=\"{}\" ixy=\"{}\" ixz=\"{}\" iyy=\"{}\" iyz=\"{}\" izz=\"{}\"/>",
        num(ixx),
        num(ixy),
        num(ixz),
        num(iyy),
        num(iyz),
        num(izz)
    );
    let _ = writeln!(s, "    </inertial>");
    for sh in &l.skin {
        let (pose, geometry) = match *sh {
            SkinShape::Capsule { a, b, radius } => {
                let d = b - a;
                let len = d.norm();
                let rot = if len > 0.0 {
                    UnitQuaternion::rotation_between(&Vector3::z(), &d).unwrap_or_else(|| {
                        // Antiparallel to z: half a turn about x.
                        UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI)
                    })
                } else {
                    UnitQuaternion::identity()
                };
                let p = Isometry3::from_parts(Translation3::from((a + b) * 0.5), rot);
                (
                    p,
                    format!(
                        "<capsule radius=\"{}\" length=\"{}\"/>",
                        num(radius),
                        num(len)
                    ),
                )
            }
            SkinShape::Sphere { center, radius } => (
                Isometry3::from_parts(Translation3::from(center), UnitQuaternion::identity()),
                format!("<sphere radius=\"{}\"/>", num(radius)),
            ),
            SkinShape::Cuboid { pose, half_extents } => (
                pose,
                format!("<box size=\"{}\"/>", num3(&(half_extents * 2.0))),
            ),
            SkinShape::Cylinder {
                pose,
                radius,
                half_length,
            } => (
                pose,
                format!(
                    "<cylinder radius=\"{}\" length=\"{}\"/>",
                    num(radius),
                    num(2.0 * half_length)
                ),
            ),
        };
        let _ = writeln!(s, "    <collision>");
        let _ = writeln!(s, "      {}", origin_tag(&pose));
        let _ = writeln!(s, "      <geometry>{geometry}</geometry>");
        let _ = writeln!(s, "    </collision>");
    }
    let _ = writeln!(s, "  </link>");
}

/// A number as the shortest text that reads back to the same `f64`.
pub(super) fn num(x: f64) -> String {
    if x == 0.0 {
        // Also turns -0 into 0.
        return "0".to_string();
    }
    format!("{x:?}")
}

pub(super) fn num3(v: &Vector3<f64>) -> String {
    format!("{} {} {}", num(v.x), num(v.y), num(v.z))
}

pub(super) fn origin_tag(p: &Pose) -> String {
    let (r, pitch, y) = p.rotation.euler_angles();
    format!(
        "<origin xyz=\"{}\" rpy=\"{}\"/>",
        num3(&p.translation.vector),
        num3(&Vector3::new(r, pitch, y))
    )
}

pub(super) fn escape(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&apos;"),
            c => out.push(c),
        }
    }
    out
}
