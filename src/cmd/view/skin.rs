//! What a page gets once when it connects (`"type": "init"`): the manikin's skin (each link's
//! collision capsules, spheres, boxes and cylinders in its link frame), its control points and
//! the links they sit on, and the scene (floor, boxes, convex hulls, named targets).

use engine::contact::scene::Scene;
use engine::control::ControlPointSpec;
use engine::model::{Model, Pose, SkinShape};
use nalgebra::Vector3;
use serde_json::{json, Value};

/// `[x, y, z, qx, qy, qz, qw]`: a pose as the page takes it (three.js's quaternion order).
pub fn pose7(p: &Pose) -> [f64; 7] {
    let t = p.translation.vector;
    let q = p.rotation.quaternion();
    [t.x, t.y, t.z, q.i, q.j, q.k, q.w]
}

fn v3(v: &Vector3<f64>) -> [f64; 3] {
    [v.x, v.y, v.z]
}

fn shape_json(s: &SkinShape) -> Value {
    match s {
        SkinShape::Capsule { a, b, radius } => {
            json!({"kind": "capsule", "a": v3(a), "b": v3(b), "radius": radius})
        }
        SkinShape::Sphere { center, radius } => {
            json!({"kind": "sphere", "center": v3(center), "radius": radius})
        }
        SkinShape::Cuboid { pose, half_extents } => {
            json!({"kind": "box", "pose": pose7(pose), "half_extents": v3(half_extents)})
        }
        SkinShape::Cylinder {
            pose,
            radius,
            half_length,
        } => {
            json!({"kind": "cylinder", "pose": pose7(pose), "radius": radius, "half_length": half_length})
        }
    }
}

/// The init message: `points` are the service's control points in its order (the order of
/// `AvatarState::points`), each with the wire id, the link index and the offset on it.
pub fn init_json(
    model: &Model,
    points: &[ControlPointSpec],
    scene: Option<&Scene>,
    max_rate_hz: f64,
) -> Value {
    let links: Vec<Value> = model
        .links
        .iter()
        .map(|l| json!({"name": l.name, "skin": l.skin.iter().map(shape_json).collect::<Vec<_>>()}))
        .collect();
    let points: Vec<Value> = points
        .iter()
        .map(|p| {
            json!({
                "name": p.name,
                "id": shm_types::point::id_of(&p.name),
                "link": model.link_index(&p.link),
                "offset": pose7(&p.offset),
            })
        })
        .collect();
    let scene = scene.map(|s| {
        json!({
            "name": s.name,
            "floor_height": s.floor_height,
            "boxes": s.boxes.iter().map(|b| json!({"name": b.name, "pose": pose7(&b.pose), "half_extents": v3(&b.half_extents)})).collect::<Vec<_>>(),
            "convexes": s.convexes.iter().map(|c| json!({"name": c.name, "pose": pose7(&c.pose), "points": c.points.iter().map(v3).collect::<Vec<_>>()})).collect::<Vec<_>>(),
            "targets": s.targets.iter().map(|t| json!({"name": t.name, "point": v3(&t.point), "normal": t.normal.as_ref().map(v3)})).collect::<Vec<_>>(),
        })
    });
    json!({
        "type": "init",
        "model": model.name,
        "links": links,
        "points": points,
        "point_names": shm_types::point::NAMES,
        "scene": scene,
        "max_rate_hz": max_rate_hz,
    })
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn the_init_message_carries_every_link_and_the_right_hand_on_its_link() {
        let model = engine::model::anthropometry::default_manikin(1.75, 75.0).unwrap();
        let config = engine::step::StepConfig::default_for(&model);
        let scene = Scene::default_workshop();
        let j = init_json(&model, &config.control_points, Some(&scene), 60.0);
        assert_eq!(j["links"].as_array().unwrap().len(), model.links.len());
        let skins: usize = j["links"]
            .as_array()
            .unwrap()
            .iter()
            .map(|l| l["skin"].as_array().unwrap().len())
            .sum();
        assert!(skins > 0);
        let hand = j["points"]
            .as_array()
            .unwrap()
            .iter()
            .find(|p| p["name"] == "right_hand")
            .unwrap();
        let link = hand["link"].as_u64().unwrap() as usize;
        assert_eq!(
            config
                .control_points
                .iter()
                .find(|p| p.name == "right_hand")
                .unwrap()
                .link,
            model.links[link].name
        );
        assert_eq!(
            j["scene"]["boxes"].as_array().unwrap().len(),
            scene.boxes.len()
        );
    }
}
