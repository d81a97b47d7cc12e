//! The bench press that Fig. 9 (`contacts_fig9.rs`) and the friction tests (`friction.rs`) share:
//! a bench top at 0.95 m in front of the standing default manikin, gravity on, the right hand on
//! the stiffest spring configured for any point, its target lifted over the bench's near edge and
//! then pressed into the top.

use engine::contact::constraints::ConstraintConfig;
use engine::contact::scene::Scene;
use engine::model::anthropometry::{default_manikin, standing_configuration};
use engine::step::{Controller, StepConfig};
use nalgebra::{Isometry3, Vector3};

/// The bench top's height (m).
pub const TOP: f64 = 0.95;
/// Seconds of the lift over the near edge, then of the press down to the goal.
pub const LIFT_S: f64 = 1.5;
pub const PRESS_S: f64 = 0.5;

/// A workbench: top at 0.95 m, near edge 0.2 m ahead, μ `friction`; a floor.
pub fn bench(friction: f64) -> Scene {
    let text = format!(
        "name = \"bench\"\n[floor]\nheight = 0.0\n[[box]]\nname = \"bench_top\"\n\
         center = [0.5, 0.0, 0.93]\nhalf_extents = [0.3, 0.6, 0.02]\nfriction = {friction}\n"
    );
    Scene::from_toml_str(&text, "bench").unwrap()
}

/// The manikin with `constraints`, and the index of its right hand's control point.
pub fn controller(constraints: Option<ConstraintConfig>) -> (Controller, usize) {
    let model = default_manikin(1.75, 75.0).unwrap();
    let q0 = standing_configuration(&model, 1.75);
    let mut config = StepConfig::default_for(&model);
    config.q0 = Some(q0);
    config.gravity = Some(Vector3::new(0.0, 0.0, -9.81));
    let stiff = config
        .control_points
        .iter()
        .max_by(|a, b| a.stiffness[0].total_cmp(&b.stiffness[0]))
        .cloned()
        .unwrap();
    let hand = config
        .control_points
        .iter()
        .position(|p| p.name == "right_hand")
        .unwrap();
    config.control_points[hand].stiffness = stiff.stiffness;
    config.control_points[hand].coupling_damping = stiff.coupling_damping;
    config.constraints = constraints;
    (Controller::new(model, config).unwrap(), hand)
}

fn smooth(x: f64) -> f64 {
    let x = x.clamp(0.0, 1.0);
    x * x * (3.0 - 2.0 * x)
}

/// The hand's target at `t` (s) from its start pose `h0`: up to 1.15 m and forward over the bench's
/// near edge in [`LIFT_S`], then down to `depth` m under the top, 15 cm behind the edge, in
/// [`PRESS_S`], and held there.
pub fn press_path(h0: &Isometry3<f64>, depth: f64, t: f64) -> Vector3<f64> {
    let goal = Vector3::new(0.35, h0.translation.y, TOP - depth);
    let above = Vector3::new(0.35, h0.translation.y, 1.15);
    if t < LIFT_S {
        let s = smooth(t / LIFT_S);
        // Raise first, then move forward: the path clears the bench's edge.
        let up = Vector3::new(h0.translation.x, h0.translation.y, above.z);
        let (s1, s2) = (smooth(2.0 * s), smooth(2.0 * s - 1.0));
        h0.translation.vector * (1.0 - s1) + up * s1 + (above - up) * s2
    } else {
        let s = smooth((t - LIFT_S) / PRESS_S);
        above * (1.0 - s) + goal * s
    }
}
