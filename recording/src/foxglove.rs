//! What Foxglove's 3-D panel draws: the manikin's links as `foxglove.FrameTransforms` (every
//! [`TF_EVERY`]th AvatarState, from the `world` frame to each link's name) and its skins and the
//! scene as one `foxglove.SceneUpdate` (a capsule as a cylinder between two spheres, locked to its
//! link's frame; the scene's boxes and floor in `world`). JSON-encoded channels: Foxglove knows a
//! message by its schema's name (`foxglove.FrameTransforms`, `foxglove.SceneUpdate`), and the
//! schema text is the shape of the messages written (`layout::titled_schema`).

use engine::contact::scene::Scene;
use engine::model::{Model, SkinShape};
use nalgebra::{UnitQuaternion, Vector3};
use serde_json::{json, Value};
use shm_types::AvatarState;

/// The links' transforms (`foxglove.FrameTransforms`).
pub const TF_TOPIC: &str = "/manikin/foxglove/tf";
/// The skins and the scene (`foxglove.SceneUpdate`), once.
pub const SCENE_TOPIC: &str = "/manikin/foxglove/scene";
/// One FrameTransforms per this many AvatarStates: 50 Hz of the 1 kHz tick, enough to watch.
pub const TF_EVERY: u64 = 20;
/// The frame the links and the scene are in.
pub const WORLD: &str = "world";

/// Foxglove's `time` of a `CLOCK_MONOTONIC` ns stamp.
fn time(ns: u64) -> Value {
    json!({"sec": ns / 1_000_000_000, "nsec": ns % 1_000_000_000})
}

fn vec3(v: &Vector3<f64>) -> Value {
    json!({"x": v.x, "y": v.y, "z": v.z})
}

fn quat(q: &UnitQuaternion<f64>) -> Value {
    json!({"x": q.i, "y": q.j, "z": q.k, "w": q.w})
}

/// `foxglove.FrameTransforms` of an AvatarState: `world` to each of its links (`links` names them,
/// in the model's order).
pub fn frame_transforms(a: &AvatarState, links: &[String]) -> Value {
    let n = (a.link_count as usize).min(a.links.len()).min(links.len());
    let t = time(a.timestamp_ns);
    let transforms: Vec<Value> = a.links[..n]
        .iter()
        .zip(links)
        .map(|(p, name)| {
            json!({
                "timestamp": t,
                "parent_frame_id": WORLD,
                "child_frame_id": name,
                "translation": {"x": p.position_m[0], "y": p.position_m[1], "z": p.position_m[2]},
                "rotation": {"x": p.rotation_xyzw[0], "y": p.rotation_xyzw[1], "z": p.rotation_xyzw[2], "w": p.rotation_xyzw[3]},
            })
        })
        .collect();
    json!({ "transforms": transforms })
}

/// An entity with every primitive list present (empty but for what is given).
fn entity(
    id: &str,
    frame: &str,
    t_ns: u64,
    cubes: Vec<Value>,
    spheres: Vec<Value>,
    cylinders: Vec<Value>,
) -> Value {
    json!({
        "timestamp": time(t_ns), "frame_id": frame, "id": id, "lifetime": {"sec": 0, "nsec": 0},
        "frame_locked": true, "metadata": [], "arrows": [], "cubes": cubes, "spheres": spheres,
        "cylinders": cylinders, "lines": [], "triangles": [], "texts": [], "models": [],
    })
}

fn pose(position: &Vector3<f64>, orientation: &UnitQuaternion<f64>) -> Value {
    json!({"position": vec3(position), "orientation": quat(orientation)})
}

const SKIN: [f64; 4] = [0.85, 0.62, 0.45, 1.0];
const SCENE: [f64; 4] = [0.55, 0.55, 0.6, 1.0];

fn color(c: [f64; 4]) -> Value {
    json!({"r": c[0], "g": c[1], "b": c[2], "a": c[3]})
}

/// `foxglove.SceneUpdate` of the manikin's skins (one entity per link with a skin, in the link's
/// frame) and the scene's boxes and floor (one entity in `world`).
pub fn scene_update(model: &Model, scene: Option<&Scene>, t_ns: u64) -> Value {
    let sphere = |c: &Vector3<f64>, r: f64, rgba| json!({"pose": pose(c, &UnitQuaternion::identity()), "size": vec3(&Vector3::repeat(2.0 * r)), "color": color(rgba)});
    let mut entities = Vec::new();
    for link in &model.links {
        let (mut cubes, mut spheres, mut cylinders) = (Vec::new(), Vec::new(), Vec::new());
        for shape in &link.skin {
            match shape {
                SkinShape::Capsule { a, b, radius } => {
                    let axis = b - a;
                    // Foxglove's cylinder stands on its z axis.
                    let turn = UnitQuaternion::rotation_between(&Vector3::z(), &axis)
                        .unwrap_or_else(|| {
                            UnitQuaternion::from_axis_angle(
                                &Vector3::x_axis(),
                                std::f64::consts::PI,
                            )
                        });
                    cylinders.push(json!({
                        "pose": pose(&((a + b) * 0.5), &turn),
                        "size": vec3(&Vector3::new(2.0 * radius, 2.0 * radius, axis.norm())),
                        "bottom_scale": 1.0, "top_scale": 1.0, "color": color(SKIN),
                    }));
                    spheres.push(sphere(a, *radius, SKIN));
                    spheres.push(sphere(b, *radius, SKIN));
                }
                SkinShape::Sphere { center, radius } => spheres.push(sphere(center, *radius, SKIN)),
                SkinShape::Cuboid {
                    pose: p,
                    half_extents,
                } => cubes.push(json!({
                    "pose": pose(&p.translation.vector, &p.rotation),
                    "size": vec3(&(half_extents * 2.0)),
                    "color": color(SKIN),
                })),
                SkinShape::Cylinder {
                    pose: p,
                    radius,
                    half_length,
                } => cylinders.push(json!({
                    "pose": pose(&p.translation.vector, &p.rotation),
                    "size": vec3(&Vector3::new(2.0 * radius, 2.0 * radius, 2.0 * half_length)),
                    "bottom_scale": 1.0, "top_scale": 1.0, "color": color(SKIN),
                })),
            }
        }
        if !cubes.is_empty() || !spheres.is_empty() || !cylinders.is_empty() {
            entities.push(entity(
                &link.name, &link.name, t_ns, cubes, spheres, cylinders,
            ));
        }
    }
    if let Some(s) = scene {
        let mut cubes: Vec<Value> = s
            .boxes
            .iter()
            .map(|b| {
                json!({
                    "pose": pose(&b.pose.translation.vector, &b.pose.rotation),
                    "size": vec3(&(b.half_extents * 2.0)),
                    "color": color(SCENE),
                })
            })
            .collect();
        if let Some(h) = s.floor_height {
            cubes.push(json!({
                "pose": pose(&Vector3::new(0.0, 0.0, h - 0.005), &UnitQuaternion::identity()),
                "size": vec3(&Vector3::new(6.0, 6.0, 0.01)),
                "color": color([0.8, 0.8, 0.8, 1.0]),
            }));
        }
        entities.push(entity(
            &format!("scene:{}", s.name),
            WORLD,
            t_ns,
            cubes,
            vec![],
            vec![],
        ));
    }
    json!({ "deletions": [], "entities": entities })
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)] // a failed unwrap in a test is a failed test

    use super::*;

    /// The embedded manikin in the workshop: an entity per skinned link in its own frame, with a
    /// cylinder and two spheres per capsule; the scene's boxes and floor as cubes in `world`, each
    /// the box's full size at its pose; the transforms name every link, rotation as x, y, z, w.
    #[test]
    fn the_skins_and_the_workshop_are_drawn_where_they_are() {
        let model = engine::model::anthropometry::default_manikin(1.75, 75.0).unwrap();
        let scene = Scene::default_workshop();
        let u = scene_update(&model, Some(&scene), 1_500_000_000);
        let entities = u["entities"].as_array().unwrap();
        let capsules = |l: &engine::model::Link| {
            l.skin
                .iter()
                .filter(|s| matches!(s, SkinShape::Capsule { .. }))
                .count()
        };
        for link in model.links.iter().filter(|l| !l.skin.is_empty()) {
            let e = entities
                .iter()
                .find(|e| e["id"] == link.name.as_str())
                .unwrap();
            assert_eq!(e["frame_id"], link.name.as_str());
            assert_eq!(e["frame_locked"], true);
            assert_eq!(e["cylinders"].as_array().unwrap().len(), capsules(link));
            assert!(e["spheres"].as_array().unwrap().len() >= 2 * capsules(link));
            assert_eq!(e["timestamp"], json!({"sec": 1, "nsec": 500_000_000}));
        }
        let world: Vec<&Value> = entities.iter().filter(|e| e["frame_id"] == WORLD).collect();
        assert_eq!(world.len(), 1);
        let cubes = world[0]["cubes"].as_array().unwrap();
        assert_eq!(
            cubes.len(),
            scene.boxes.len() + usize::from(scene.floor_height.is_some())
        );
        for (c, b) in cubes.iter().zip(&scene.boxes) {
            assert_eq!(c["size"]["x"].as_f64().unwrap(), 2.0 * b.half_extents.x);
            assert_eq!(
                c["pose"]["position"]["z"].as_f64().unwrap(),
                b.pose.translation.vector.z
            );
        }
        // A capsule's cylinder stands on its axis: its z axis turned onto b − a.
        let (link, (a, b)) = model
            .links
            .iter()
            .find_map(|l| {
                l.skin.iter().find_map(|s| match s {
                    SkinShape::Capsule { a, b, .. } => Some((l, (*a, *b))),
                    _ => None,
                })
            })
            .unwrap();
        let e = entities
            .iter()
            .find(|e| e["id"] == link.name.as_str())
            .unwrap();
        let o = &e["cylinders"][0]["pose"]["orientation"];
        let q = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
            o["w"].as_f64().unwrap(),
            o["x"].as_f64().unwrap(),
            o["y"].as_f64().unwrap(),
            o["z"].as_f64().unwrap(),
        ));
        assert!((q * Vector3::z() - (b - a).normalize()).norm() < 1e-12);

        let mut avatar = AvatarState {
            link_count: model.links.len() as u32,
            ..AvatarState::default()
        };
        avatar.links[1].rotation_xyzw = [0.0, 0.0, 0.6, 0.8];
        let names: Vec<String> = model.links.iter().map(|l| l.name.clone()).collect();
        let tf = frame_transforms(&avatar, &names);
        let t = tf["transforms"].as_array().unwrap();
        assert_eq!(t.len(), model.links.len());
        assert_eq!(t[1]["child_frame_id"], names[1].as_str());
        assert_eq!(
            t[1]["rotation"],
            json!({"x": 0.0, "y": 0.0, "z": 0.6, "w": 0.8})
        );
    }
}
