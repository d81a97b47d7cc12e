//! The static scene the manikin acts in: a floor (half-space), boxes (table, wall, workpiece), convex
//! meshes, and named target points (the drilling target), read from a TOML file. Geometry here is
//! plain nalgebra; `collision` turns it into parry shapes.
//!
//! File format (every length in metres, angles in radians, world z up, x forward, y left):
//!
//! ```toml
//! name = "workshop"                 # optional
//! [floor]                           # optional: no floor when absent
//! height = 0.0
//! friction = 0.8                    # optional: Coulomb μ of a skin on it (sole on floor)
//! [[box]]                           # any number
//! name = "table_top"
//! center = [0.6, 0.0, 0.73]
//! rpy = [0.0, 0.0, 0.0]             # optional, roll-pitch-yaw as in URDF
//! half_extents = [0.25, 0.6, 0.02]  # each > 0
//! friction = 0.6                    # optional: μ of a skin on it (hand on table); boxes, convexes
//! [[convex]]                        # any number: the convex hull of `points` (frame of center/rpy)
//! name = "wedge"
//! center = [0.0, 1.0, 0.0]
//! points = [[0,0,0], [0.2,0,0], [0,0.2,0], [0,0,0.2]]
//! [[target]]                        # named points, e.g. where to drill
//! name = "drill"
//! point = [0.9, -0.2, 1.2]
//! normal = [-1.0, 0.0, 0.0]         # optional
//! ```
//!
//! Unknown fields are refused. Every error names the file, the line and the field. `friction` is
//! the Coulomb coefficient μ between the manikin's skin and that body, in `[0, 5]`: defaults
//! [`FLOOR_FRICTION`] (a shoe sole on a floor) and [`BODY_FRICTION`] (a hand on a table).

use crate::file_error::{field_of_message, line_of, FileError};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use serde::Deserialize;
use toml::Spanned;

use crate::model::Pose;

/// The embedded default workshop scene (`engine/src/contact/default_scene.toml`).
pub const DEFAULT_SCENE_TOML: &str = include_str!("default_scene.toml");

/// μ of the floor when the file gives none: a rubber shoe sole on a dry floor (0.6-1.0 in
/// slip-resistance tables; 0.8 taken).
pub const FLOOR_FRICTION: f64 = 0.8;
/// μ of a box or convex mesh when the file gives none: skin (a hand, a forearm) on wood or
/// painted metal (0.4-0.8; 0.6 taken).
pub const BODY_FRICTION: f64 = 0.6;
/// The largest μ a file may give.
pub const MAX_FRICTION: f64 = 5.0;

/// A box of the scene.
#[derive(Debug, Clone, PartialEq)]
pub struct SceneBox {
    /// The box's `name` (`box[i]` when the file gives none), e.g. `table_top`.
    pub name: String,
    /// The box's centre and orientation in the world.
    pub pose: Pose,
    /// Half side lengths along the box's own axes (m, each > 0).
    pub half_extents: Vector3<f64>,
    /// Coulomb μ between the manikin's skin and the box.
    pub friction: f64,
}

/// A convex mesh of the scene: the convex hull of `points`, given in the frame `pose`.
#[derive(Debug, Clone, PartialEq)]
pub struct SceneConvex {
    /// The mesh's `name` (`convex[i]` when the file gives none).
    pub name: String,
    /// The frame of `points` in the world (`center`, `rpy`).
    pub pose: Pose,
    /// The hull's points in the frame `pose` (m; at least 4).
    pub points: Vec<Vector3<f64>>,
    /// Coulomb μ between the manikin's skin and the mesh.
    pub friction: f64,
}

/// A named point of the scene (a task target such as the drilling point).
#[derive(Debug, Clone, PartialEq)]
pub struct SceneTarget {
    /// The target's name, e.g. `drill`.
    pub name: String,
    /// The point in the world (m).
    pub point: Vector3<f64>,
    /// An optional unit direction at the point (world), e.g. the surface normal.
    pub normal: Option<Vector3<f64>>,
}

/// The static scene.
#[derive(Debug, Clone, PartialEq)]
pub struct Scene {
    /// The scene's name (`scene` when the file gives none).
    pub name: String,
    /// Height of the floor plane z = h (solid below), if there is a floor.
    pub floor_height: Option<f64>,
    /// Coulomb μ between the manikin's skin and the floor.
    pub floor_friction: f64,
    /// The boxes, in file order (`ContactOther::Scene` indices come first from these).
    pub boxes: Vec<SceneBox>,
    /// The convex meshes, in file order (indexed after the boxes in `ContactOther::Scene`).
    pub convexes: Vec<SceneConvex>,
    /// The named points, in file order.
    pub targets: Vec<SceneTarget>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawScene {
    name: Option<String>,
    floor: Option<RawFloor>,
    #[serde(default, rename = "box")]
    boxes: Vec<RawBox>,
    #[serde(default, rename = "convex")]
    convexes: Vec<RawConvex>,
    #[serde(default, rename = "target")]
    targets: Vec<RawTarget>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawFloor {
    height: Spanned<f64>,
    friction: Option<Spanned<f64>>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawBox {
    name: Option<String>,
    center: Spanned<[f64; 3]>,
    rpy: Option<Spanned<[f64; 3]>>,
    half_extents: Spanned<[f64; 3]>,
    friction: Option<Spanned<f64>>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawConvex {
    name: Option<String>,
    center: Option<Spanned<[f64; 3]>>,
    rpy: Option<Spanned<[f64; 3]>>,
    points: Spanned<Vec<[f64; 3]>>,
    friction: Option<Spanned<f64>>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawTarget {
    name: String,
    point: Spanned<[f64; 3]>,
    normal: Option<Spanned<[f64; 3]>>,
}

impl Scene {
    /// The embedded default workshop scene.
    pub fn default_workshop() -> Scene {
        // The embedded file is checked by a test; an error here is a bug, and an empty scene is the
        // harmless answer.
        Scene::from_toml_str(DEFAULT_SCENE_TOML, "<default scene>")
            .unwrap_or_else(|_| Scene::empty())
    }

    /// No floor, no shapes.
    pub fn empty() -> Scene {
        Scene {
            name: "empty".into(),
            floor_height: None,
            floor_friction: FLOOR_FRICTION,
            boxes: vec![],
            convexes: vec![],
            targets: vec![],
        }
    }

    /// Reads a scene file.
    pub fn from_file(path: &std::path::Path) -> Result<Scene, FileError> {
        let file = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|e| FileError {
            file: file.clone(),
            line: 0,
            field: "(file)".into(),
            message: format!("cannot read the scene file: {e}"),
        })?;
        Scene::from_toml_str(&text, &file)
    }

    /// Parses scene text; `file` names it in errors.
    pub fn from_toml_str(text: &str, file: &str) -> Result<Scene, FileError> {
        let raw: RawScene = toml::from_str(text).map_err(|e| FileError {
            file: file.to_string(),
            line: e.span().map(|s| line_of(text, s.start)).unwrap_or(0),
            field: field_of_message(e.message()),
            message: e.message().trim().to_string(),
        })?;
        let err = |span: std::ops::Range<usize>, field: String, message: &str| FileError {
            file: file.to_string(),
            line: line_of(text, span.start),
            field,
            message: message.to_string(),
        };
        let vec3 = |s: &Spanned<[f64; 3]>, field: String| -> Result<Vector3<f64>, FileError> {
            let v = s.get_ref();
            if v.iter().all(|x| x.is_finite()) {
                Ok(Vector3::new(v[0], v[1], v[2]))
            } else {
                Err(err(s.span(), field, "every number must be finite"))
            }
        };
        let pose = |c: Option<&Spanned<[f64; 3]>>,
                    r: Option<&Spanned<[f64; 3]>>,
                    at: &str|
         -> Result<Pose, FileError> {
            let t = match c {
                Some(c) => vec3(c, format!("{at}.center"))?,
                None => Vector3::zeros(),
            };
            let rot = match r {
                Some(r) => {
                    let v = vec3(r, format!("{at}.rpy"))?;
                    UnitQuaternion::from_euler_angles(v.x, v.y, v.z)
                }
                None => UnitQuaternion::identity(),
            };
            Ok(Isometry3::from_parts(Translation3::from(t), rot))
        };
        let friction = |f: Option<&Spanned<f64>>, default: f64, field: String| match f {
            None => Ok(default),
            Some(f) => {
                let mu = *f.get_ref();
                if (0.0..=MAX_FRICTION).contains(&mu) {
                    Ok(mu)
                } else {
                    Err(err(
                        f.span(),
                        field,
                        "friction (Coulomb μ) must be within [0, 5]",
                    ))
                }
            }
        };
        let floor_friction = match &raw.floor {
            Some(f) => friction(f.friction.as_ref(), FLOOR_FRICTION, "floor.friction".into())?,
            None => FLOOR_FRICTION,
        };
        let floor_height = match &raw.floor {
            Some(f) => {
                let h = *f.height.get_ref();
                if !h.is_finite() {
                    return Err(err(
                        f.height.span(),
                        "floor.height".into(),
                        "must be finite",
                    ));
                }
                Some(h)
            }
            None => None,
        };
        let mut boxes = Vec::with_capacity(raw.boxes.len());
        for (i, b) in raw.boxes.iter().enumerate() {
            let at = format!("box[{i}]");
            let he = vec3(&b.half_extents, format!("{at}.half_extents"))?;
            if he.iter().any(|&x| x <= 0.0) {
                return Err(err(
                    b.half_extents.span(),
                    format!("{at}.half_extents"),
                    "each half extent must be > 0",
                ));
            }
            boxes.push(SceneBox {
                name: b.name.clone().unwrap_or_else(|| at.clone()),
                pose: pose(Some(&b.center), b.rpy.as_ref(), &at)?,
                half_extents: he,
                friction: friction(b.friction.as_ref(), BODY_FRICTION, format!("{at}.friction"))?,
            });
        }
        let mut convexes = Vec::with_capacity(raw.convexes.len());
        for (i, c) in raw.convexes.iter().enumerate() {
            let at = format!("convex[{i}]");
            let pts = c.points.get_ref();
            if pts.len() < 4 || pts.iter().flatten().any(|x| !x.is_finite()) {
                return Err(err(
                    c.points.span(),
                    format!("{at}.points"),
                    "give at least 4 points, every number finite, spanning a volume",
                ));
            }
            convexes.push(SceneConvex {
                name: c.name.clone().unwrap_or_else(|| at.clone()),
                pose: pose(c.center.as_ref(), c.rpy.as_ref(), &at)?,
                points: pts.iter().map(|p| Vector3::new(p[0], p[1], p[2])).collect(),
                friction: friction(c.friction.as_ref(), BODY_FRICTION, format!("{at}.friction"))?,
            });
        }
        let mut targets = Vec::with_capacity(raw.targets.len());
        for (i, t) in raw.targets.iter().enumerate() {
            let at = format!("target[{i}]");
            let normal = match &t.normal {
                Some(n) => {
                    let v = vec3(n, format!("{at}.normal"))?;
                    if v.norm() < 1e-9 {
                        return Err(err(
                            n.span(),
                            format!("{at}.normal"),
                            "the normal must not be zero",
                        ));
                    }
                    Some(v.normalize())
                }
                None => None,
            };
            targets.push(SceneTarget {
                name: t.name.clone(),
                point: vec3(&t.point, format!("{at}.point"))?,
                normal,
            });
        }
        Ok(Scene {
            name: raw.name.unwrap_or_else(|| "scene".into()),
            floor_height,
            floor_friction,
            boxes,
            convexes,
            targets,
        })
    }

    /// Coulomb μ between the manikin's skin and `other` (0 for another link: self-contacts are
    /// frictionless, module doc of `constraints`).
    pub fn friction(&self, other: crate::contact::collision::ContactOther) -> f64 {
        use crate::contact::collision::ContactOther;
        match other {
            ContactOther::Floor => self.floor_friction,
            ContactOther::Scene(i) if i < self.boxes.len() => self.boxes[i].friction,
            ContactOther::Scene(i) => self
                .convexes
                .get(i - self.boxes.len())
                .map_or(0.0, |c| c.friction),
            ContactOther::Link(_) => 0.0,
        }
    }

    /// The target named `name`.
    pub fn target(&self, name: &str) -> Option<&SceneTarget> {
        self.targets.iter().find(|t| t.name == name)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn default_scene_loads() {
        let s = Scene::from_toml_str(DEFAULT_SCENE_TOML, "default").unwrap();
        assert_eq!(s.floor_height, Some(0.0));
        let table = s.boxes.iter().find(|b| b.name == "table_top").unwrap();
        assert!((table.pose.translation.z + table.half_extents.z - 0.75).abs() < 1e-9);
        let drill = s.target("drill").unwrap();
        assert!((drill.point.z - 1.2).abs() < 1e-9);
    }

    #[test]
    fn bad_files_name_field_and_line() {
        let e = Scene::from_toml_str(
            "[[box]]\ncenter = [0, 0, 0]\nhalf_extents = [1, -1, 1]\n",
            "f.toml",
        )
        .unwrap_err();
        assert_eq!(
            (e.line, e.field.as_str()),
            (3, "box[0].half_extents"),
            "{e}"
        );
        let e = Scene::from_toml_str(
            "[[box]]\ncenter = [0, 0, 0]\nhalf_extnts = [1, 1, 1]\n",
            "f.toml",
        )
        .unwrap_err();
        assert_eq!((e.line, e.field.as_str()), (3, "half_extnts"), "{e}");
        let e = Scene::from_toml_str("[floor]\nheight = \"low\"\n", "f.toml").unwrap_err();
        assert_eq!(e.line, 2, "{e}");
        assert!(e.to_string().starts_with("f.toml:2:"), "{e}");
        let e =
            Scene::from_toml_str("[floor]\nheight = 0\nfriction = -0.1\n", "f.toml").unwrap_err();
        assert_eq!((e.line, e.field.as_str()), (3, "floor.friction"), "{e}");
    }

    #[test]
    fn friction_per_body_with_defaults() {
        let s = Scene::from_toml_str(
            "[floor]\nheight = 0\n[[box]]\ncenter = [0, 0, 1]\nhalf_extents = [1, 1, 1]\n\
             [[box]]\ncenter = [0, 0, 3]\nhalf_extents = [1, 1, 1]\nfriction = 0.25\n",
            "f.toml",
        )
        .unwrap();
        use crate::contact::collision::ContactOther;
        assert_eq!(s.friction(ContactOther::Floor), FLOOR_FRICTION);
        assert_eq!(s.friction(ContactOther::Scene(0)), BODY_FRICTION);
        assert_eq!(s.friction(ContactOther::Scene(1)), 0.25);
        assert_eq!(s.friction(ContactOther::Link(3)), 0.0);
    }
}
