//! The scenario file: the TOML text's raw serde structures, the checks of its values (each naming
//! the key path and the line) and what they build, [`DrillingScenario`] with its control points,
//! tools and guides. The embedded default is `default_drilling.toml`, next to this file.

use std::f64::consts::PI;

use nalgebra::{Unit, UnitQuaternion, Vector3};
use serde::Deserialize;
use toml::Spanned;

use crate::contact::scene::Scene;
use crate::file_error::{field_of_message, line_of, FileError};
use crate::guides::{GuideGains, Mechanism};
use crate::math::Vec6;
use crate::model::{Pose, SkinShape};

/// Where the hole is and how the tools sit in the hands (derived from the scenario file).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DrillingSetup {
    /// The hole's entry point on the wall and its axis (unit, into the wall).
    pub hole: Vector3<f64>,
    /// Unit axis of the hole, pointing into the wall (world).
    pub hole_axis: Vector3<f64>,
    /// Bit tip in the right hand's frame; the drill's axis is the hand's local x.
    pub drill_tip_in_hand: Vector3<f64>,
    /// Lamp head in the left hand's frame; its beam is the hand's local x.
    pub lamp_in_hand: Vector3<f64>,
    /// Depth to drill (m).
    pub depth_m: f64,
    /// Seed of the tremor and drift.
    pub seed: u64,
    /// Where the manikin's pelvis stands (x forward of the scene origin).
    pub stand_x: f64,
}

/// The embedded default scenario (`engine/src/scenario/drilling/default_drilling.toml`).
pub const DEFAULT_DRILLING_TOML: &str = include_str!("default_drilling.toml");

/// The control points a scenario may name (those of [`crate::step::StepConfig::default_for`]).
pub const CONTROL_POINTS: [&str; 6] = shm_types::point::NAMES;

/// What the operator's script does with a control point.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ToolRole {
    /// The drill: approach, drill, withdraw (its tool frame is the bit tip).
    Drill,
    /// The lamp: held near the hole, aimed at it.
    Lamp,
}

/// One guide of a control point, as the scenario declares it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GuideSpec {
    /// The mechanism the guide's virtual object lives on (world frame).
    pub mechanism: Mechanism,
    /// The operator coupling's gains, the object's damping and the engagement ramp.
    pub gains: GuideGains,
    /// Engaged from `engage_s` until `release_s` (s; `None`: to the end).
    pub engage_s: f64,
    /// When the guide is released (s since the start); `None`: engaged to the end.
    pub release_s: Option<f64>,
}

/// A control point of the scenario: its tool, its coupling to the tool, its skin and its guides.
#[derive(Debug, Clone, PartialEq)]
pub struct PointSetup {
    /// The control point's name, one of [`CONTROL_POINTS`].
    pub name: String,
    /// The tool the point holds and the script drives; `None`: the point is only held.
    pub tool: Option<ToolRole>,
    /// Tool frame's origin in the link's frame (the control point's offset).
    pub tool_frame: Vector3<f64>,
    /// The grasp: the tool frame's orientation in the link's frame (`tool_rpy`, roll-pitch-yaw;
    /// identity when absent). The tool's axis is its local x.
    pub tool_rotation: UnitQuaternion<f64>,
    /// The target's weight (`weight`, in [0, 1], 1 when absent): it scales the point's spring and
    /// damper; 0 leaves the point untracked (a head that follows the body instead of holding its
    /// start pose).
    pub weight: f64,
    /// The control point's spring and damper (the object-tool coupling); `None` keeps the default.
    pub stiffness: Option<Vec6>,
    /// Diagonal of the coupling damping B_c (N·s/m ×3, N·m·s/rad ×3); `None` keeps the default.
    pub damping: Option<Vec6>,
    /// Tool skins added to the link's skin (link frame).
    pub skin: Vec<SkinShape>,
    /// Composed in order (see the module documentation).
    pub guides: Vec<GuideSpec>,
}

/// A drilling scenario: the scene, the task, and per control point its tool and guides.
#[derive(Debug, Clone, PartialEq)]
pub struct DrillingScenario {
    /// The scenario's name (its `name` key, `drilling` when absent).
    pub name: String,
    /// The static scene: floor, boxes, convexes (the `scene` file, or the default workshop).
    pub scene: Scene,
    /// The LCP stage with the scene (the tools' skins take part); `None`: the manikin is free.
    pub contacts: Option<ContactSettings>,
    /// The hole, the tool frames, the seed and where the manikin stands.
    pub setup: DrillingSetup,
    /// Gravity in world axes (m/s², `gravity`); `None` when absent: no gravity.
    pub gravity: Option<Vector3<f64>>,
    /// Balanced mode (`balanced`, default false: `StepConfig::balanced`): the tracked points act
    /// through the joints, the pelvis through its stance leg, so the feet carry the body.
    pub balanced: bool,
    /// Postural tone (`[tone]`: `stiffness` in N·m/rad at the named `joints`): a passive stiffness
    /// about the start posture (`control::PosturalTone`), the trunk's muscle tone that holds it up
    /// under gravity; `None` when absent.
    pub tone: Option<ToneSettings>,
    /// The posture the operator starts in, over the standing one: one-axis joints by name and
    /// their angles (`start_joints_deg`, read in degrees, kept in radians), in name order.
    pub start_joints: Vec<(String, f64)>,
    /// The declared control points, in file order.
    pub points: Vec<PointSetup>,
}

/// The scenario's postural tone (`[tone]`).
#[derive(Debug, Clone, PartialEq)]
pub struct ToneSettings {
    /// `k` (N·m/rad), the same at each named joint.
    pub stiffness: f64,
    /// The joints it holds, by name (checked against the manikin by `run::step_config`).
    pub joints: Vec<String>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawTone {
    stiffness: Spanned<f64>,
    joints: Vec<String>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawScenario {
    name: Option<String>,
    scene: Option<Spanned<String>>,
    seed: Option<u64>,
    stand_x: Spanned<f64>,
    gravity: Option<Spanned<[f64; 3]>>,
    #[serde(default)]
    balanced: bool,
    #[serde(default)]
    start_joints_deg: std::collections::BTreeMap<String, Spanned<f64>>,
    tone: Option<RawTone>,
    contacts: Option<RawContacts>,
    hole: RawHole,
    #[serde(default, rename = "point")]
    points: Vec<RawPoint>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawContacts {
    #[serde(default)]
    self_collision: bool,
    #[serde(default)]
    joint_limits: bool,
}

/// The constraint stage of a scenario: contacts of the skins (tools included) with the scene, and
/// optionally self-collision and joint limits.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ContactSettings {
    /// Also contacts between the manikin's own links.
    pub self_collision: bool,
    /// Also the joint limits as constraint rows.
    pub joint_limits: bool,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawHole {
    point: Spanned<[f64; 3]>,
    axis: Spanned<[f64; 3]>,
    depth: Spanned<f64>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawPoint {
    name: Spanned<String>,
    tool: Option<Spanned<String>>,
    tool_frame: Option<Spanned<[f64; 3]>>,
    tool_rpy: Option<Spanned<[f64; 3]>>,
    weight: Option<Spanned<f64>>,
    stiffness: Option<Spanned<[f64; 6]>>,
    damping: Option<Spanned<[f64; 6]>>,
    #[serde(default)]
    skin: Vec<RawSkin>,
    #[serde(default)]
    guide: Vec<RawGuide>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawSkin {
    kind: Spanned<String>,
    a: Option<Spanned<[f64; 3]>>,
    b: Option<Spanned<[f64; 3]>>,
    center: Option<Spanned<[f64; 3]>>,
    radius: Spanned<f64>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawGuide {
    kind: Spanned<String>,
    origin: Option<Spanned<[f64; 3]>>,
    axis: Option<Spanned<[f64; 3]>>,
    rpy: Option<Spanned<[f64; 3]>>,
    s_min: Option<Spanned<f64>>,
    s_max: Option<Spanned<f64>>,
    point: Option<Spanned<[f64; 3]>>,
    tool_axis: Option<Spanned<[f64; 3]>>,
    position: Option<Spanned<[f64; 3]>>,
    operator_stiffness: Option<Spanned<[f64; 6]>>,
    operator_damping: Option<Spanned<[f64; 6]>>,
    object_damping: Option<Spanned<f64>>,
    engage_s: Spanned<f64>,
    release_s: Option<Spanned<f64>>,
    ramp_s: Option<Spanned<f64>>,
}

/// Checks of the scenario's values, each naming the key path and the line.
struct Check<'a> {
    text: &'a str,
    file: &'a str,
}

impl Check<'_> {
    fn err(&self, span: std::ops::Range<usize>, field: &str, message: &str) -> FileError {
        FileError {
            file: self.file.to_string(),
            line: line_of(self.text, span.start),
            field: field.to_string(),
            message: message.to_string(),
        }
    }

    fn num(&self, s: &Spanned<f64>, field: &str) -> Result<f64, FileError> {
        let x = *s.get_ref();
        if x.is_finite() {
            Ok(x)
        } else {
            Err(self.err(s.span(), field, "must be a finite number"))
        }
    }

    fn positive(&self, s: &Spanned<f64>, field: &str) -> Result<f64, FileError> {
        let x = self.num(s, field)?;
        if x > 0.0 {
            Ok(x)
        } else {
            Err(self.err(s.span(), field, "must be > 0"))
        }
    }

    fn non_negative(&self, s: &Spanned<f64>, field: &str) -> Result<f64, FileError> {
        let x = self.num(s, field)?;
        if x >= 0.0 {
            Ok(x)
        } else {
            Err(self.err(s.span(), field, "a gain must not be negative"))
        }
    }

    fn vec3(&self, s: &Spanned<[f64; 3]>, field: &str) -> Result<Vector3<f64>, FileError> {
        let v = s.get_ref();
        if v.iter().all(|x| x.is_finite()) {
            Ok(Vector3::new(v[0], v[1], v[2]))
        } else {
            Err(self.err(s.span(), field, "every number must be finite"))
        }
    }

    fn unit(&self, s: &Spanned<[f64; 3]>, field: &str) -> Result<Unit<Vector3<f64>>, FileError> {
        let v = self.vec3(s, field)?;
        if v.norm() < 1e-9 {
            return Err(self.err(s.span(), field, "the axis must not be zero"));
        }
        Ok(Unit::new_normalize(v))
    }

    fn gains6(&self, s: &Spanned<[f64; 6]>, field: &str) -> Result<Vec6, FileError> {
        let v = s.get_ref();
        if !v.iter().all(|x| x.is_finite()) {
            return Err(self.err(s.span(), field, "every number must be finite"));
        }
        if v.iter().any(|&x| x < 0.0) {
            return Err(self.err(s.span(), field, "a gain must not be negative"));
        }
        Ok(Vec6::from_column_slice(v))
    }

    fn required<'s, T>(
        &self,
        s: &'s Option<Spanned<T>>,
        kind: &Spanned<String>,
        field: &str,
    ) -> Result<&'s Spanned<T>, FileError> {
        s.as_ref().ok_or_else(|| {
            self.err(
                kind.span(),
                field,
                &format!("a {} guide needs this key", kind.get_ref()),
            )
        })
    }
}

fn guide_spec(c: &Check, g: &RawGuide, at: &str) -> Result<GuideSpec, FileError> {
    let f = |k: &str| format!("{at}.{k}");
    let kind = g.kind.get_ref().as_str();
    // Keys that do not apply to the kind are refused: a typo'd kind must not pass silently.
    let present = [
        ("origin", g.origin.is_some()),
        ("axis", g.axis.is_some()),
        ("rpy", g.rpy.is_some()),
        ("s_min", g.s_min.is_some()),
        ("s_max", g.s_max.is_some()),
        ("point", g.point.is_some()),
        ("tool_axis", g.tool_axis.is_some()),
        ("position", g.position.is_some()),
    ];
    let allowed: &[&str] = match kind {
        "prismatic" => &["origin", "axis", "rpy", "s_min", "s_max", "tool_axis"],
        "aiming" => &["point", "tool_axis"],
        "fixed" => &["position", "rpy"],
        other => {
            return Err(c.err(
                g.kind.span(),
                &f("kind"),
                &format!("unknown guide kind `{other}`: expected prismatic, aiming or fixed"),
            ))
        }
    };
    if let Some((k, _)) = present.iter().find(|(k, p)| *p && !allowed.contains(k)) {
        return Err(c.err(
            g.kind.span(),
            &f(k),
            &format!("`{k}` does not apply to a {kind} guide"),
        ));
    }
    let rpy = |c: &Check| -> Result<Option<UnitQuaternion<f64>>, FileError> {
        g.rpy
            .as_ref()
            .map(|r| {
                c.vec3(r, &f("rpy"))
                    .map(|v| UnitQuaternion::from_euler_angles(v.x, v.y, v.z))
            })
            .transpose()
    };
    let tool_axis = match &g.tool_axis {
        Some(a) => c.unit(a, &f("tool_axis"))?,
        None => Vector3::x_axis(),
    };
    let mechanism = match kind {
        "prismatic" => {
            let axis = c.unit(c.required(&g.axis, &g.kind, &f("axis"))?, &f("axis"))?;
            let origin = c.vec3(c.required(&g.origin, &g.kind, &f("origin"))?, &f("origin"))?;
            let s_min = match &g.s_min {
                Some(s) => c.num(s, &f("s_min"))?,
                None => f64::NEG_INFINITY,
            };
            let s_max = match &g.s_max {
                Some(s) => c.num(s, &f("s_max"))?,
                None => f64::INFINITY,
            };
            if s_min > s_max {
                let span = g.s_max.as_ref().map_or(g.kind.span(), |s| s.span());
                return Err(c.err(span, &f("s_max"), "the end stops must have s_min <= s_max"));
            }
            // The fixed orientation: as given, or the tool's axis along the guide's.
            let rotation = match rpy(c)? {
                Some(r) => r,
                None => UnitQuaternion::rotation_between(&tool_axis, &axis)
                    .unwrap_or_else(UnitQuaternion::identity),
            };
            Mechanism::Prismatic {
                origin,
                axis,
                rotation,
                s_min,
                s_max,
            }
        }
        "aiming" => Mechanism::Aiming {
            point: c.vec3(c.required(&g.point, &g.kind, &f("point"))?, &f("point"))?,
            tool_axis,
        },
        _ => Mechanism::Fixed {
            pose: Pose::from_parts(
                c.vec3(
                    c.required(&g.position, &g.kind, &f("position"))?,
                    &f("position"),
                )?
                .into(),
                rpy(c)?.unwrap_or_else(UnitQuaternion::identity),
            ),
        },
    };
    let d = GuideGains::default();
    let gains = GuideGains {
        operator_stiffness: match &g.operator_stiffness {
            Some(v) => c.gains6(v, &f("operator_stiffness"))?,
            None => d.operator_stiffness,
        },
        operator_damping: match &g.operator_damping {
            Some(v) => c.gains6(v, &f("operator_damping"))?,
            None => d.operator_damping,
        },
        object_damping: match &g.object_damping {
            Some(v) => c.positive(v, &f("object_damping"))?,
            None => d.object_damping,
        },
        ramp_per_s: match &g.ramp_s {
            Some(v) => 1.0 / c.positive(v, &f("ramp_s"))?,
            None => d.ramp_per_s,
        },
    };
    let engage_s = c.non_negative(&g.engage_s, &f("engage_s"))?;
    let release_s = match &g.release_s {
        Some(r) => {
            let x = c.num(r, &f("release_s"))?;
            if x < engage_s {
                return Err(c.err(r.span(), &f("release_s"), "must not be before engage_s"));
            }
            Some(x)
        }
        None => None,
    };
    Ok(GuideSpec {
        mechanism,
        gains,
        engage_s,
        release_s,
    })
}

fn skin_shape(c: &Check, s: &RawSkin, at: &str) -> Result<SkinShape, FileError> {
    let f = |k: &str| format!("{at}.{k}");
    let radius = c.positive(&s.radius, &f("radius"))?;
    let ends = || -> Result<(Vector3<f64>, Vector3<f64>), FileError> {
        let need = |v: &Option<Spanned<[f64; 3]>>, k: &str| {
            v.as_ref()
                .ok_or_else(|| c.err(s.kind.span(), &f(k), "this skin needs the key"))
                .and_then(|v| c.vec3(v, &f(k)))
        };
        Ok((need(&s.a, "a")?, need(&s.b, "b")?))
    };
    match s.kind.get_ref().as_str() {
        "capsule" => {
            let (a, b) = ends()?;
            Ok(SkinShape::Capsule { a, b, radius })
        }
        "cylinder" => {
            let (a, b) = ends()?;
            let d = b - a;
            if d.norm() < 1e-9 {
                return Err(c.err(s.kind.span(), &f("b"), "a cylinder needs a != b"));
            }
            let rot = UnitQuaternion::rotation_between(&Vector3::z(), &d)
                .unwrap_or_else(|| UnitQuaternion::from_axis_angle(&Vector3::x_axis(), PI));
            Ok(SkinShape::Cylinder {
                pose: Pose::from_parts(((a + b) * 0.5).into(), rot),
                radius,
                half_length: 0.5 * d.norm(),
            })
        }
        "sphere" => {
            let center = s
                .center
                .as_ref()
                .ok_or_else(|| c.err(s.kind.span(), &f("center"), "a sphere needs its center"))
                .and_then(|v| c.vec3(v, &f("center")))?;
            Ok(SkinShape::Sphere { center, radius })
        }
        other => Err(c.err(
            s.kind.span(),
            &f("kind"),
            &format!("unknown skin kind `{other}`: expected capsule, cylinder or sphere"),
        )),
    }
}

impl DrillingScenario {
    /// The embedded default scenario (checked by a test).
    pub fn default_drilling() -> Result<DrillingScenario, FileError> {
        DrillingScenario::from_toml_str(DEFAULT_DRILLING_TOML, "<default drilling>", None)
    }

    /// Reads a scenario file; its `scene` key is relative to the file's folder.
    pub fn from_file(path: &std::path::Path) -> Result<DrillingScenario, FileError> {
        let file = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|e| FileError {
            file: file.clone(),
            line: 0,
            field: "(file)".into(),
            message: format!("cannot read the scenario file: {e}"),
        })?;
        DrillingScenario::from_toml_str(&text, &file, path.parent())
    }

    /// Parses scenario text; `file` names it in errors, `dir` resolves its `scene` key.
    pub fn from_toml_str(
        text: &str,
        file: &str,
        dir: Option<&std::path::Path>,
    ) -> Result<DrillingScenario, FileError> {
        let raw: RawScenario = toml::from_str(text).map_err(|e| FileError {
            file: file.to_string(),
            line: e.span().map(|s| line_of(text, s.start)).unwrap_or(0),
            field: field_of_message(e.message()),
            message: e.message().trim().to_string(),
        })?;
        let c = Check { text, file };
        let scene = match &raw.scene {
            Some(p) => {
                let path = dir.unwrap_or(std::path::Path::new(".")).join(p.get_ref());
                Scene::from_file(&path).map_err(|e| {
                    c.err(
                        p.span(),
                        "scene",
                        &format!("the scene file was refused: {e}"),
                    )
                })?
            }
            None => Scene::default_workshop(),
        };
        let hole = c.vec3(&raw.hole.point, "hole.point")?;
        let hole_axis = c.unit(&raw.hole.axis, "hole.axis")?.into_inner();
        let depth_m = c.positive(&raw.hole.depth, "hole.depth")?;
        let stand_x = c.num(&raw.stand_x, "stand_x")?;
        let gravity = raw
            .gravity
            .as_ref()
            .map(|g| c.vec3(g, "gravity"))
            .transpose()?;
        let tone = match &raw.tone {
            None => None,
            Some(t) => Some(ToneSettings {
                stiffness: c.positive(&t.stiffness, "tone.stiffness")?,
                joints: t.joints.clone(),
            }),
        };
        let start_joints = raw
            .start_joints_deg
            .iter()
            .map(|(k, v)| {
                Ok((
                    k.clone(),
                    c.num(v, &format!("start_joints_deg.{k}"))?.to_radians(),
                ))
            })
            .collect::<Result<Vec<_>, FileError>>()?;
        let mut points: Vec<PointSetup> = Vec::with_capacity(raw.points.len());
        for (i, p) in raw.points.iter().enumerate() {
            let at = format!("point[{i}]");
            let f = |k: &str| format!("{at}.{k}");
            let name = p.name.get_ref();
            if !CONTROL_POINTS.contains(&name.as_str()) {
                return Err(c.err(
                    p.name.span(),
                    &f("name"),
                    &format!(
                        "unknown control point `{name}`: expected one of {}",
                        CONTROL_POINTS.join(", ")
                    ),
                ));
            }
            if points.iter().any(|q| &q.name == name) {
                return Err(c.err(
                    p.name.span(),
                    &f("name"),
                    &format!("control point `{name}` is declared twice"),
                ));
            }
            let tool = match &p.tool {
                None => None,
                Some(t) => match t.get_ref().as_str() {
                    "drill" => Some(ToolRole::Drill),
                    "lamp" => Some(ToolRole::Lamp),
                    other => {
                        return Err(c.err(
                            t.span(),
                            &f("tool"),
                            &format!("unknown tool `{other}`: expected drill or lamp"),
                        ))
                    }
                },
            };
            if let (Some(role), Some(t)) = (tool, &p.tool) {
                if points.iter().any(|q| q.tool == Some(role)) {
                    return Err(c.err(t.span(), &f("tool"), "two points hold the same tool"));
                }
            }
            let skin = p
                .skin
                .iter()
                .enumerate()
                .map(|(k, s)| skin_shape(&c, s, &format!("{at}.skin[{k}]")))
                .collect::<Result<Vec<_>, _>>()?;
            let guides = p
                .guide
                .iter()
                .enumerate()
                .map(|(k, g)| guide_spec(&c, g, &format!("{at}.guide[{k}]")))
                .collect::<Result<Vec<_>, _>>()?;
            points.push(PointSetup {
                name: name.clone(),
                tool,
                tool_frame: match &p.tool_frame {
                    Some(v) => c.vec3(v, &f("tool_frame"))?,
                    None => Vector3::zeros(),
                },
                tool_rotation: match &p.tool_rpy {
                    Some(v) => {
                        let r = c.vec3(v, &f("tool_rpy"))?;
                        UnitQuaternion::from_euler_angles(r.x, r.y, r.z)
                    }
                    None => UnitQuaternion::identity(),
                },
                weight: match &p.weight {
                    Some(w) => {
                        let x = c.non_negative(w, &f("weight"))?;
                        if x > 1.0 {
                            return Err(c.err(w.span(), &f("weight"), "must be in [0, 1]"));
                        }
                        x
                    }
                    None => 1.0,
                },
                stiffness: p
                    .stiffness
                    .as_ref()
                    .map(|v| c.gains6(v, &f("stiffness")))
                    .transpose()?,
                damping: p
                    .damping
                    .as_ref()
                    .map(|v| c.gains6(v, &f("damping")))
                    .transpose()?,
                skin,
                guides,
            });
        }
        let frame_of = |role: ToolRole, what: &str| {
            points
                .iter()
                .find(|p| p.tool == Some(role))
                .map(|p| p.tool_frame)
                .ok_or_else(|| FileError {
                    file: file.to_string(),
                    line: 0,
                    field: "point".into(),
                    message: format!("no control point holds the {what} (tool = \"{what}\")"),
                })
        };
        let setup = DrillingSetup {
            hole,
            hole_axis,
            drill_tip_in_hand: frame_of(ToolRole::Drill, "drill")?,
            lamp_in_hand: frame_of(ToolRole::Lamp, "lamp")?,
            depth_m,
            seed: raw.seed.unwrap_or(2005),
            stand_x,
        };
        Ok(DrillingScenario {
            name: raw.name.unwrap_or_else(|| "drilling".into()),
            scene,
            contacts: raw.contacts.map(|c| ContactSettings {
                self_collision: c.self_collision,
                joint_limits: c.joint_limits,
            }),
            setup,
            gravity,
            balanced: raw.balanced,
            tone,
            start_joints,
            points,
        })
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    /// The default scenario with `from` replaced by `to` (once; the text must contain it).
    fn edited(from: &str, to: &str) -> Result<DrillingScenario, FileError> {
        assert!(DEFAULT_DRILLING_TOML.contains(from), "{from}");
        let text = DEFAULT_DRILLING_TOML.replacen(from, to, 1);
        DrillingScenario::from_toml_str(&text, "s.toml", None)
    }

    fn line_with(needle: &str) -> usize {
        DEFAULT_DRILLING_TOML
            .lines()
            .position(|l| l.contains(needle))
            .unwrap()
            + 1
    }

    #[test]
    fn the_default_scenario_declares_the_guides_per_control_point() {
        let s = DrillingScenario::default_drilling().unwrap();
        let drill = s.points.iter().find(|p| p.name == "right_hand").unwrap();
        assert_eq!(drill.tool, Some(ToolRole::Drill));
        assert_eq!(drill.skin.len(), 2);
        assert!(matches!(
            drill.guides[..],
            [GuideSpec {
                mechanism: Mechanism::Prismatic { s_max, .. },
                engage_s,
                ..
            }] if (s_max - 0.03).abs() < 1e-12 && (engage_s - 1.0).abs() < 1e-12
        ));
        assert!((drill.guides[0].gains.ramp_per_s - 2.0).abs() < 1e-12);
        let lamp = s.points.iter().find(|p| p.name == "left_hand").unwrap();
        assert!(matches!(
            lamp.guides[..],
            [GuideSpec {
                mechanism: Mechanism::Aiming { .. },
                ..
            }]
        ));
        // The hole is the scene's drilling target, its axis into the wall.
        let t = s.scene.target("drill").unwrap();
        assert!((t.point - s.setup.hole).norm() < 1e-12);
        assert!((t.normal.unwrap() + s.setup.hole_axis).norm() < 1e-12);
    }

    #[test]
    fn bad_scenarios_name_the_key_and_the_reason() {
        let cases = [
            (
                "kind = \"prismatic\"",
                "kind = \"helical\"",
                "point[0].guide[0].kind",
                "unknown guide kind",
            ),
            (
                "axis = [1.0, 0.0, 0.0]\ns_min",
                "axis = [0.0, 0.0, 0.0]\ns_min",
                "point[0].guide[0].axis",
                "must not be zero",
            ),
            (
                "s_max = 0.03",
                "s_max = nan",
                "point[0].guide[0].s_max",
                "finite",
            ),
            (
                "operator_stiffness = [800.0, 800.0, 800.0, 30.0, 30.0, 30.0]",
                "operator_stiffness = [800.0, -800.0, 800.0, 30.0, 30.0, 30.0]",
                "point[0].guide[0].operator_stiffness",
                "negative",
            ),
            (
                "name = \"left_hand\"",
                "name = \"left_hnad\"",
                "point[1].name",
                "unknown control point",
            ),
            (
                "point = [0.75, -0.20, 1.20]\ntool_axis",
                "point = [0.75, -0.20, inf]\ntool_axis",
                "point[1].guide[0].point",
                "finite",
            ),
            (
                "tool_rpy = [0.0, 1.5707963267948966, 0.0]",
                "tool_rpy = [0.0, nan, 0.0]",
                "point[0].tool_rpy",
                "finite",
            ),
            (
                "tool = \"drill\"",
                "tool = \"drill\"\nweight = 1.5",
                "point[0].weight",
                "[0, 1]",
            ),
            (
                "right_elbow = 90.0",
                "right_elbow = inf",
                "start_joints_deg.right_elbow",
                "finite",
            ),
            (
                "tone = { stiffness = 100.0",
                "tone = { stiffness = -100.0",
                "tone.stiffness",
                "> 0",
            ),
            (
                "gravity = [0.0, 0.0, -9.81]",
                "gravity = [0.0, 0.0, nan]",
                "gravity",
                "finite",
            ),
            (
                "kind = \"aiming\"",
                "kind = \"fixed\"",
                "point[1].guide[0].point",
                "does not apply",
            ),
            (
                "ramp_s = 0.5",
                "ramp_s = 0.0",
                "point[0].guide[0].ramp_s",
                "> 0",
            ),
            (
                "radius = 0.004",
                "radius = -0.004",
                "point[0].skin[1].radius",
                "> 0",
            ),
            (
                "engage_s = 1.0",
                "engage_s = 1.0\nrelease_s = 0.5",
                "point[0].guide[0].release_s",
                "before engage_s",
            ),
            (
                "object_damping = 5.0",
                "object_dampnig = 5.0",
                "object_dampnig",
                "unknown field",
            ),
        ];
        for (from, to, field, reason) in cases {
            let e = edited(from, to).unwrap_err();
            assert_eq!(e.field, field, "{e}");
            assert!(e.message.contains(reason), "{e}");
            assert!(e.line > 0, "{e}");
            assert!(e.to_string().starts_with("s.toml:"), "{e}");
        }
        // The line is the offending value's.
        let e = edited("name = \"left_hand\"", "name = \"left_hnad\"").unwrap_err();
        assert_eq!(e.line, line_with("name = \"left_hand\""));
        // A start posture naming a joint the manikin lacks is refused by the run's configuration.
        let s = edited("right_elbow = 90.0", "right_elbw = 90.0").unwrap();
        let m = crate::model::anthropometry::default_manikin(1.75, 75.0).unwrap();
        let q0 = m.neutral();
        let e = crate::scenario::drilling::step_config(&m, &q0, &s).unwrap_err();
        assert!(e.to_string().contains("right_elbw"), "{e}");
        // A scenario without the lamp is refused.
        let e = edited("tool = \"lamp\"", "").unwrap_err();
        assert!(e.message.contains("lamp"), "{e}");
    }

    #[test]
    fn the_scene_key_reads_a_scene_file_next_to_the_scenario() {
        let dir = std::env::temp_dir().join(format!("manikin-scenario-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(
            dir.join("room.toml"),
            "name = \"room\"\n[[target]]\nname = \"drill\"\npoint = [1, 0, 1]\n",
        )
        .unwrap();
        let text = DEFAULT_DRILLING_TOML.replacen(
            "# scene = \"workshop.toml\"",
            "scene = \"room.toml\"",
            1,
        );
        std::fs::write(dir.join("s.toml"), &text).unwrap();
        let s = DrillingScenario::from_file(&dir.join("s.toml")).unwrap();
        assert_eq!(s.scene.name, "room");
        std::fs::write(dir.join("s.toml"), text.replace("room.toml", "nope.toml")).unwrap();
        let e = DrillingScenario::from_file(&dir.join("s.toml")).unwrap_err();
        assert_eq!(e.field, "scene", "{e}");
        assert!(e.message.contains("nope.toml"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
