//! URDF in and out: reads a URDF (with urdf-rs) into a validated [`Model`], and writes a `Model` back
//! as URDF text.
//!
//! What is read:
//! - joints `revolute`, `continuous`, `prismatic`, `fixed`, `floating` and Bullet's `spherical`
//!   (`planar` is refused: the model has no planar joint). A revolute or prismatic joint with a
//!   `<limit>` gets `JointLimits::Scalar` (URDF 1.2's omitted bounds are infinite; both infinite means
//!   no limit); without `<limit>` it has no limits. Spherical and continuous joints have no limits.
//! - each link's mass and centre of mass from `<inertial>` (the inertia tensor is not used: the
//!   manikin's dynamics are first order), and its skin from its `<collision>` shapes with their
//!   origins: `sphere`, `box`, `cylinder` and Bullet's `capsule` (along the local z axis, `length`
//!   being the cylindrical part). Meshes are ignored (`package://` files need not exist).
//!
//! Where the root's joint is not given (standard URDF), the root link is welded to the world at
//! identity. [`UrdfParts::with_floating_root`] (or `LoadOptions::floating_root`) instead inserts a
//! massless link `world` and a `Floating` joint `root` from it to the old root, so the root link's
//! pose is the first seven entries of `q`. If the file already has a floating joint, nothing is
//! added. If the names `world` or `root` are taken, `world_1`, `root_1`, ... are used.
//!
//! Errors are sentences naming the file, the element (joint or link) and, when it can be found, the
//! line. urdf-rs re-serialises the document before deserialising it, so its own positions are not
//! those of the file: lines come from a scan of the original text that follows RustyXML's tokenizer
//! (urdf-rs's XML parser), which also finds unknown joint types before urdf-rs does. Nothing here
//! panics on any input; documents nested deeper than [`MAX_DEPTH`] are refused before parsing, so the
//! recursive code of urdf-rs and its XML crates cannot exhaust the stack.

use std::fmt;
use std::path::Path;

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use thiserror::Error;

use crate::model::{
    JointKind, JointLimits, JointSpec, LinkSpec, Model, ModelError, Pose, SkinShape,
};

mod scan;
mod write;

use scan::Scan;
pub use write::{write_urdf, write_urdf_with_inertia};

/// The deepest element nesting accepted (a URDF needs about five levels).
pub const MAX_DEPTH: usize = 64;

/// Joint types the loader knows, as written in URDF.
const JOINT_TYPES: [&str; 7] = [
    "revolute",
    "continuous",
    "prismatic",
    "fixed",
    "floating",
    "spherical",
    "planar",
];

/// How to load a URDF.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LoadOptions {
    /// Every length is multiplied by this (`--urdf-scale`); must be finite and positive.
    pub scale: f64,
    /// Add a floating joint `root` between a massless `world` link and the root link.
    pub floating_root: bool,
}

impl Default for LoadOptions {
    fn default() -> Self {
        LoadOptions {
            scale: 1.0,
            floating_root: false,
        }
    }
}

/// A place in a file: its name and, when known, a line (1-based).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Location {
    /// The file's name (or the `source` given for text), as shown in messages.
    pub file: String,
    /// 1-based line in the original text, when it could be found.
    pub line: Option<usize>,
}

impl fmt::Display for Location {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.line {
            Some(l) => write!(f, "`{}`, line {l}", self.file),
            None => write!(f, "`{}`", self.file),
        }
    }
}

/// Why a URDF could not be loaded. Each message names the file, the element and, when known, the
/// line.
#[derive(Debug, Error)]
pub enum UrdfError {
    /// The file could not be read.
    #[error("cannot read the URDF file `{file}`: {cause}; check the path and its permissions")]
    Io {
        /// The path, as given.
        file: String,
        /// The operating system's error.
        cause: std::io::Error,
    },
    /// The bytes are not UTF-8.
    #[error("{at}: the file is not UTF-8 text; save it as UTF-8")]
    NotUtf8 {
        /// The file and the line of the first byte that is not UTF-8.
        at: Location,
    },
    /// The text has no element at all.
    #[error("{at}: the file holds no XML element; a URDF starts with `<robot name=\"...\">`")]
    Empty {
        /// Where: the file and, when known, the line.
        at: Location,
    },
    /// The top element is not `<robot>`.
    #[error("{at}: the top element is `<{found}>`; a URDF's top element is `<robot>`")]
    NotRobot {
        /// Where: the file and, when known, the line.
        at: Location,
        /// The name of the top element found instead.
        found: String,
    },
    /// The XML is not well formed (from the XML parser, with its line where it gives one).
    #[error("{at}: the XML is not well formed ({reason}); fix the markup")]
    Xml {
        /// Where: the file and, when known, the line.
        at: Location,
        /// The XML parser's message.
        reason: String,
    },
    /// Elements nested deeper than [`MAX_DEPTH`].
    #[error("{at}: elements are nested {depth} deep, more than the {max} a URDF can need; fix the markup")]
    TooDeep {
        /// The file and the line of the deepest element.
        at: Location,
        /// The deepest nesting found.
        depth: usize,
        /// The limit, [`MAX_DEPTH`].
        max: usize,
    },
    /// A joint without a `type` attribute.
    #[error("{at}: joint `{joint}` has no `type` attribute; add e.g. type=\"revolute\"")]
    MissingJointType {
        /// Where: the file and, when known, the line.
        at: Location,
        /// The joint's name.
        joint: String,
    },
    /// A joint type urdf-rs does not know.
    #[error(
        "{at}: joint `{joint}` has type `{kind}`, which is not a URDF joint type; use revolute, \
         continuous, prismatic, fixed, floating or spherical"
    )]
    UnknownJointType {
        /// Where: the file and, when known, the line.
        at: Location,
        /// The joint's name.
        joint: String,
        /// The `type` attribute as written.
        kind: String,
    },
    /// A joint type the model does not have.
    #[error("{at}: joint `{joint}` is `{kind}`, which the manikin does not support; use fixed, revolute, prismatic or spherical joints instead")]
    UnsupportedJointType {
        /// Where: the file and, when known, the line.
        at: Location,
        /// The joint's name.
        joint: String,
        /// The URDF joint type (`planar`).
        kind: String,
    },
    /// A number that is NaN or infinite where a finite one is needed.
    #[error("{at}: {element} has a {field} that is not a finite number ({value}); write a finite number")]
    NonFinite {
        /// Where: the file and, when known, the line.
        at: Location,
        /// The element, e.g. "joint `knee`" or "link `shin`".
        element: String,
        /// Which number, e.g. "lower limit" or "collision origin xyz".
        field: &'static str,
        /// The value as read.
        value: String,
    },
    /// A collision shape with a negative or non-finite size.
    #[error("{at}: link `{link}` has a collision {shape} whose {what}; sizes must be finite and not negative")]
    BadGeometry {
        /// Where: the file and, when known, the line.
        at: Location,
        /// The link's name.
        link: String,
        /// The URDF geometry, e.g. "sphere" or "box".
        shape: &'static str,
        /// What is wrong with it, e.g. "radius is -1".
        what: String,
    },
    /// Any other refusal of urdf-rs (a missing attribute, a malformed number, ...).
    #[error("{at}: this is not a URDF the loader can read: {what}")]
    Urdf {
        /// Where: the file and, when known, the line.
        at: Location,
        /// urdf-rs's message.
        what: String,
    },
    /// The links and joints do not make a model (tree shape, duplicates, limits, finiteness).
    #[error("{at}: {cause}; fix the file")]
    Model {
        /// The file and the line of the offending element, when it can be found.
        at: Location,
        /// Why [`Model::new`] refused the parts.
        cause: ModelError,
    },
    /// The scale is not a positive finite number.
    #[error("the URDF scale {scale} is not a positive finite number; pass e.g. --urdf-scale 0.25")]
    BadScale {
        /// The scale given.
        scale: f64,
    },
}

/// The links and joints read from a URDF, before they are built into a [`Model`].
#[derive(Debug, Clone)]
pub struct UrdfParts {
    /// `<robot name>`.
    pub name: String,
    /// The `<link>`s as read, in file order (lengths unscaled, m).
    pub links: Vec<LinkSpec>,
    /// The `<joint>`s in file order.
    pub joints: Vec<JointSpec>,
    /// The file's name, for messages.
    pub source: String,
    lines: Scan,
}

/// Reads URDF text into a model with default options (scale 1, root welded to the world).
/// `source` names the text in error messages (usually the file name).
pub fn load_urdf_str(text: &str, source: &str) -> Result<Model, UrdfError> {
    load_urdf_str_with(text, source, LoadOptions::default())
}

/// Reads a URDF file into a model with default options.
pub fn load_urdf_file(path: &Path) -> Result<Model, UrdfError> {
    load_urdf_file_with(path, LoadOptions::default())
}

/// Reads URDF text into a model: parse, optionally add a floating root, build, scale.
pub fn load_urdf_str_with(
    text: &str,
    source: &str,
    options: LoadOptions,
) -> Result<Model, UrdfError> {
    if !(options.scale.is_finite() && options.scale > 0.0) {
        return Err(UrdfError::BadScale {
            scale: options.scale,
        });
    }
    let mut parts = parse_urdf(text, source)?;
    if options.floating_root {
        parts = parts.with_floating_root();
    }
    let model = parts.build()?;
    Ok(if options.scale == 1.0 {
        model
    } else {
        model.scaled(options.scale)
    })
}

/// Reads a URDF file into a model.
pub fn load_urdf_file_with(path: &Path, options: LoadOptions) -> Result<Model, UrdfError> {
    let file = path.display().to_string();
    let bytes = std::fs::read(path).map_err(|cause| UrdfError::Io {
        file: file.clone(),
        cause,
    })?;
    let text = match String::from_utf8(bytes) {
        Ok(t) => t,
        Err(e) => {
            let upto = e.utf8_error().valid_up_to();
            let line = 1 + e
                .as_bytes()
                .iter()
                .take(upto)
                .filter(|&&b| b == b'\n')
                .count();
            return Err(UrdfError::NotUtf8 {
                at: Location {
                    file,
                    line: Some(line),
                },
            });
        }
    };
    load_urdf_str_with(&text, &file, options)
}

/// Parses URDF text into links and joints, without building the model (so that callers can add or
/// change parts first). Trailing NUL bytes and whitespace (the DeepMimic file ends with a NUL) and a
/// leading byte-order mark are ignored.
pub fn parse_urdf(text: &str, source: &str) -> Result<UrdfParts, UrdfError> {
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    let text = text.trim_end_matches(|c: char| c == '\0' || c.is_whitespace());
    let at = |line: Option<usize>| Location {
        file: source.to_string(),
        line,
    };
    let scan = Scan::new(text);
    if scan.max_depth > MAX_DEPTH {
        return Err(UrdfError::TooDeep {
            at: at(scan.deep_line),
            depth: scan.max_depth,
            max: MAX_DEPTH,
        });
    }
    if let Some((name, line)) = &scan.root {
        if name != "robot" {
            return Err(UrdfError::NotRobot {
                at: at(Some(*line)),
                found: name.clone(),
            });
        }
    }
    for j in &scan.joints {
        match &j.kind {
            None => {
                return Err(UrdfError::MissingJointType {
                    at: at(Some(j.line)),
                    joint: j.name.clone(),
                })
            }
            Some(k) if !JOINT_TYPES.contains(&k.as_str()) => {
                return Err(UrdfError::UnknownJointType {
                    at: at(Some(j.line)),
                    joint: j.name.clone(),
                    kind: k.clone(),
                })
            }
            Some(_) => {}
        }
    }
    let robot = urdf_rs::read_from_string(text)
        .map_err(|e| classify_urdf_rs(&e.to_string(), &scan, source))?;

    let mut links = Vec::with_capacity(robot.links.len());
    for l in &robot.links {
        links.push(convert_link(l, &scan, source)?);
    }
    let mut joints = Vec::with_capacity(robot.joints.len());
    for j in &robot.joints {
        joints.push(convert_joint(j, &scan, source)?);
    }
    Ok(UrdfParts {
        name: robot.name,
        links,
        joints,
        source: source.to_string(),
        lines: scan,
    })
}

impl UrdfParts {
    /// Inserts a massless link `world` and a floating joint `root` from it to the root link (see the
    /// module documentation). Does nothing if a joint is already floating or if there is not exactly
    /// one root link (building then reports the tree's problem).
    pub fn with_floating_root(mut self) -> UrdfParts {
        if self
            .joints
            .iter()
            .any(|j| matches!(j.kind, JointKind::Floating))
        {
            return self;
        }
        let mut roots = self
            .links
            .iter()
            .filter(|l| !self.joints.iter().any(|j| j.child == l.name));
        let root = match (roots.next(), roots.next()) {
            (Some(r), None) => r.name.clone(),
            _ => return self,
        };
        let world = unique_name("world", |n| self.links.iter().any(|l| l.name == n));
        let joint = unique_name("root", |n| self.joints.iter().any(|j| j.name == n));
        self.links.insert(
            0,
            LinkSpec {
                name: world.clone(),
                mass: 0.0,
                com: Vector3::zeros(),
                skin: Vec::new(),
            },
        );
        self.joints.insert(
            0,
            JointSpec {
                name: joint,
                kind: JointKind::Floating,
                parent: world,
                child: root,
                origin: Pose::identity(),
                limits: JointLimits::None,
            },
        );
        self
    }

    /// Builds the model (checking the tree, names, numbers and limits).
    pub fn build(self) -> Result<Model, UrdfError> {
        let at = |line: Option<usize>| Location {
            file: self.source.clone(),
            line,
        };
        // Model::new reports "no root" without a name when every link sits below a joint; name a
        // link on the cycle instead.
        if let Some(link) = link_on_cycle(&self.links, &self.joints) {
            let line = self.lines.link_line(&link, 0);
            return Err(UrdfError::Model {
                at: at(line),
                cause: ModelError::Cycle(link),
            });
        }
        Model::new(&self.name, self.links, self.joints).map_err(|cause| {
            let line = model_error_line(&cause, &self.lines);
            UrdfError::Model {
                at: at(line),
                cause,
            }
        })
    }
}

/// `base`, or `base_1`, `base_2`, ... whichever is not `taken`.
fn unique_name(base: &str, taken: impl Fn(&str) -> bool) -> String {
    if !taken(base) {
        return base.to_string();
    }
    let mut k = 1usize;
    loop {
        let n = format!("{base}_{k}");
        if !taken(&n) {
            return n;
        }
        k += 1;
    }
}

/// When every link is some joint's child, a link on one of the cycles this makes.
fn link_on_cycle(links: &[LinkSpec], joints: &[JointSpec]) -> Option<String> {
    if links.is_empty()
        || !links
            .iter()
            .all(|l| joints.iter().any(|j| j.child == l.name))
    {
        return None;
    }
    // Follow parents from the first link: with every link a child, the walk must repeat.
    let mut seen: Vec<&str> = Vec::new();
    let mut cur = links.first()?.name.as_str();
    loop {
        if seen.contains(&cur) {
            return Some(cur.to_string());
        }
        seen.push(cur);
        match joints.iter().find(|j| j.child == cur) {
            Some(j) => cur = j.parent.as_str(),
            // The parent is not a link: Model::new reports the missing link.
            None => return None,
        }
    }
}

/// The line of the element a model error is about.
fn model_error_line(e: &ModelError, lines: &Scan) -> Option<usize> {
    match e {
        ModelError::DuplicateLink(n) => lines.link_line(n, 1),
        ModelError::DuplicateJoint(n) => lines.joint_line(n, 1),
        ModelError::MissingParent { joint, .. }
        | ModelError::MissingChild { joint, .. }
        | ModelError::NonFinite { joint, .. }
        | ModelError::LimitOrder { joint, .. }
        | ModelError::ZeroAxis { joint }
        | ModelError::FloatingNotRoot { joint } => lines.joint_line(joint, 0),
        ModelError::TwoParents { second, .. } => lines.joint_line(second, 0),
        ModelError::TwoRoots { second, .. } => lines.link_line(second, 0),
        ModelError::Cycle(link) | ModelError::BadLink { link, .. } => lines.link_line(link, 0),
        ModelError::Empty | ModelError::NoRoot => None,
    }
}

/// Turns a urdf-rs error message into an error with a line where one can be found.
fn classify_urdf_rs(msg: &str, scan: &Scan, source: &str) -> UrdfError {
    let at = |line: Option<usize>| Location {
        file: source.to_string(),
        line,
    };
    // RustyXML: "Parse error; Line: L, Column: C, Reason: R" (positions in the original text).
    if let Some(rest) = msg.split("Line: ").nth(1) {
        let line = rest
            .split(|c: char| !c.is_ascii_digit())
            .next()
            .and_then(|d| d.parse::<usize>().ok());
        let reason = rest
            .split("Reason: ")
            .nth(1)
            .unwrap_or(msg)
            .trim()
            .to_string();
        let col = rest
            .split("Column: ")
            .nth(1)
            .and_then(|r| r.split(|c: char| !c.is_ascii_digit()).next());
        let reason = match col {
            Some(c) if !c.is_empty() => format!("{reason}, at column {c}"),
            _ => reason,
        };
        return UrdfError::Xml {
            at: at(line),
            reason,
        };
    }
    if msg.contains("not properly nested") {
        return UrdfError::Xml {
            at: at(None),
            reason: "elements are not properly nested".to_string(),
        };
    }
    if msg.contains("No elements found") {
        return UrdfError::Empty { at: at(None) };
    }
    // urdf-rs's own checks say "joint [NAME]: ...".
    let line = msg
        .split("joint [")
        .nth(1)
        .and_then(|r| r.split(']').next())
        .and_then(|name| scan.joint_line(name, 0));
    UrdfError::Urdf {
        at: at(line),
        what: msg.to_string(),
    }
}

fn vec3(v: &urdf_rs::Vec3) -> Vector3<f64> {
    Vector3::new(v[0], v[1], v[2])
}

fn pose(p: &urdf_rs::Pose) -> Pose {
    Isometry3::from_parts(
        Translation3::from(vec3(&p.xyz)),
        UnitQuaternion::from_euler_angles(p.rpy[0], p.rpy[1], p.rpy[2]),
    )
}

fn show3(v: &urdf_rs::Vec3) -> String {
    format!("{} {} {}", v[0], v[1], v[2])
}

fn convert_joint(j: &urdf_rs::Joint, scan: &Scan, source: &str) -> Result<JointSpec, UrdfError> {
    let at = || Location {
        file: source.to_string(),
        line: scan.joint_line(&j.name, 0),
    };
    let axis = vec3(&j.axis.xyz);
    let scalar_limits = || -> Result<JointLimits, UrdfError> {
        // urdf-rs fills an absent <limit> with zeros: only the scan knows whether there was one.
        if !scan.joint_has_limit(&j.name).unwrap_or(true) {
            return Ok(JointLimits::None);
        }
        let (lower, upper) = (j.limit.lower, j.limit.upper);
        for (v, field) in [(lower, "lower limit"), (upper, "upper limit")] {
            if v.is_nan() {
                return Err(UrdfError::NonFinite {
                    at: at(),
                    element: format!("joint `{}`", j.name),
                    field,
                    value: v.to_string(),
                });
            }
        }
        Ok(if lower == f64::NEG_INFINITY && upper == f64::INFINITY {
            JointLimits::None
        } else {
            JointLimits::Scalar { lower, upper }
        })
    };
    let (kind, limits) = match j.joint_type {
        urdf_rs::JointType::Revolute => (JointKind::Revolute { axis }, scalar_limits()?),
        urdf_rs::JointType::Prismatic => (JointKind::Prismatic { axis }, scalar_limits()?),
        urdf_rs::JointType::Continuous => (JointKind::Continuous { axis }, JointLimits::None),
        urdf_rs::JointType::Fixed => (JointKind::Fixed, JointLimits::None),
        urdf_rs::JointType::Floating => (JointKind::Floating, JointLimits::None),
        urdf_rs::JointType::Spherical => (JointKind::Spherical, JointLimits::None),
        urdf_rs::JointType::Planar => {
            return Err(UrdfError::UnsupportedJointType {
                at: at(),
                joint: j.name.clone(),
                kind: "planar".to_string(),
            })
        }
    };
    // Finiteness of the origin and axis is checked by Model::new, which names the field.
    Ok(JointSpec {
        name: j.name.clone(),
        kind,
        parent: j.parent.link.clone(),
        child: j.child.link.clone(),
        origin: pose(&j.origin),
        limits,
    })
}

fn convert_link(l: &urdf_rs::Link, scan: &Scan, source: &str) -> Result<LinkSpec, UrdfError> {
    let at = || Location {
        file: source.to_string(),
        line: scan.link_line(&l.name, 0),
    };
    let mut skin = Vec::with_capacity(l.collision.len());
    for c in &l.collision {
        for (v, field) in [
            (&c.origin.xyz, "collision origin xyz"),
            (&c.origin.rpy, "collision origin rpy"),
        ] {
            if !v.iter().all(|x| x.is_finite()) {
                return Err(UrdfError::NonFinite {
                    at: at(),
                    element: format!("link `{}`", l.name),
                    field,
                    value: show3(v),
                });
            }
        }
        let p = pose(&c.origin);
        let bad = |shape: &'static str, what: String| UrdfError::BadGeometry {
            at: at(),
            link: l.name.clone(),
            shape,
            what,
        };
        let size_ok = |x: f64| x.is_finite() && x >= 0.0;
        let shape = match &c.geometry {
            urdf_rs::Geometry::Sphere { radius } => {
                if !size_ok(*radius) {
                    return Err(bad("sphere", format!("radius is {radius}")));
                }
                SkinShape::Sphere {
                    center: p.translation.vector,
                    radius: *radius,
                }
            }
            urdf_rs::Geometry::Box { size } => {
                if !size.iter().all(|&x| size_ok(x)) {
                    return Err(bad("box", format!("size is {}", show3(size))));
                }
                SkinShape::Cuboid {
                    pose: p,
                    half_extents: vec3(size) * 0.5,
                }
            }
            urdf_rs::Geometry::Cylinder { radius, length } => {
                if !(size_ok(*radius) && size_ok(*length)) {
                    return Err(bad(
                        "cylinder",
                        format!("radius is {radius} and length {length}"),
                    ));
                }
                SkinShape::Cylinder {
                    pose: p,
                    radius: *radius,
                    half_length: 0.5 * length,
                }
            }
            urdf_rs::Geometry::Capsule { radius, length } => {
                if !(size_ok(*radius) && size_ok(*length)) {
                    return Err(bad(
                        "capsule",
                        format!("radius is {radius} and length {length}"),
                    ));
                }
                let h = Vector3::new(0.0, 0.0, 0.5 * length);
                SkinShape::Capsule {
                    a: p.transform_point(&(-h).into()).coords,
                    b: p.transform_point(&h.into()).coords,
                    radius: *radius,
                }
            }
            urdf_rs::Geometry::Mesh { .. } => continue,
        };
        skin.push(shape);
    }
    // Finiteness and sign of mass and centre of mass are checked by Model::new.
    Ok(LinkSpec {
        name: l.name.clone(),
        mass: l.inertial.mass.value,
        com: vec3(&l.inertial.origin.xyz),
        skin,
    })
}

// ---------------------------------------------------------------------------------------------
// Writing

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn scan_finds_lines_types_and_limits() {
        let t = "<robot name='r'>\n<!-- <joint name='c' type='x'> -->\n<link name=\"a\"/>\n<joint name = \"j\" type=\"revolute\">\n <limit lower='0'/>\n</joint>\n<joint name='k' type='fixed'/>\n<transmission><joint name='t'/></transmission>\n</robot>\0";
        let s = Scan::new(t);
        assert_eq!(s.root.as_ref().map(|r| r.0.as_str()), Some("robot"));
        assert_eq!(s.link_line("a", 0), Some(3));
        assert_eq!(s.joint_line("j", 0), Some(4));
        assert_eq!(s.joint_has_limit("j"), Some(true));
        assert_eq!(s.joint_has_limit("k"), Some(false));
        assert_eq!(s.joints.len(), 2);
        assert_eq!(s.max_depth, 3);
    }

    #[test]
    fn scan_follows_the_xml_parser_through_comments_and_instructions() {
        // RustyXML ends a processing instruction at the first '>' after any '?': the elements after
        // it are real and must be counted.
        let deep = format!("<robot><?x? >{}", "<a>".repeat(100));
        assert_eq!(Scan::new(&deep).max_depth, 101);
        // "<!-->" does not close the comment it opens.
        let hidden = format!("<robot><!-->{}-->", "<a>".repeat(100));
        assert_eq!(Scan::new(&hidden).max_depth, 1);
        // Quotes: a '>' inside an attribute value does not end the tag.
        let s = Scan::new("<robot><joint name='a>b' type=\"fixed\"/></robot>");
        assert_eq!(s.joints[0].name, "a>b");
        assert_eq!(s.joints[0].kind.as_deref(), Some("fixed"));
        // Entities in names; parsing stops at the end of the top element.
        let s = Scan::new("<robot><link name='a&amp;b'/></robot><robot><link name='c'/></robot>");
        assert_eq!(s.links, vec![("a&b".to_string(), 1)]);
    }
}
