//! Paper Fig. 8: the two forearms' targets cross through each other and the head's target passes
//! down through the torso; with self-collision on, no pair of skin shapes overlaps by more than 1 mm
//! at any step. The same run without constraints does overlap (so the test can fail). Overlaps are
//! measured by an independent `Collision` over every candidate pair, whatever the contact capacity.

#![allow(clippy::unwrap_used)]

use engine::contact::collision::{Collision, CollisionConfig};
use engine::contact::constraints::ConstraintConfig;
use engine::contact::scene::Scene;
use engine::model::anthropometry::{default_manikin, standing_configuration};
use engine::step::{Controller, StepConfig, Target};
use nalgebra::{Isometry3, Translation3, Vector3};
use testkit::figure;

fn run(constraints: bool) -> (f64, usize, usize) {
    let model = default_manikin(1.75, 75.0).unwrap();
    // GJK for every pair: the probe does not share the stage's capsule routine.
    let probe_config = CollisionConfig {
        analytic_pairs: false,
        ..CollisionConfig::default()
    };
    let mut probe = Collision::new(&model, &Scene::empty(), probe_config);
    let mut config = StepConfig::default_for(&model);
    config.q0 = Some(standing_configuration(&model, 1.75));
    if constraints {
        config.constraints = Some(ConstraintConfig::with_scene(Scene::empty()));
    }
    let mut c = Controller::new(model, config).unwrap();
    let names: Vec<String> = c.point_names().to_vec();
    let idx = |n: &str| names.iter().position(|x| x == n).unwrap();
    let (lh, rh, head) = (idx("left_hand"), idx("right_hand"), idx("head"));
    let start: Vec<Isometry3<f64>> = (0..names.len()).map(|i| c.point_pose(i)).collect();
    let mut targets: Vec<Target> = start.iter().map(|p| Target::hold(*p)).collect();
    // The hands swap sides in front of the chest; the head goes down to the pelvis.
    let goals = [
        (lh, Vector3::new(0.30, -0.20, 1.15)),
        (rh, Vector3::new(0.30, 0.20, 1.15)),
        (head, Vector3::new(0.0, 0.0, 1.0)),
    ];
    let (mut worst, mut max_rows, mut max_iter) = (0.0f64, 0usize, 0usize);
    for k in 0..3000 {
        let t = k as f64 * 1e-3;
        let s = (t / 2.0).min(1.0);
        let s = s * s * (3.0 - 2.0 * s);
        for &(i, g) in &goals {
            let p = start[i].translation.vector * (1.0 - s) + g * s;
            targets[i].pose = Isometry3::from_parts(Translation3::from(p), start[i].rotation);
        }
        let out = c.step(&targets);
        assert!(!out.nonfinite, "step {k}");
        max_rows = max_rows.max(out.constraints.rows);
        max_iter = max_iter.max(out.constraints.iterations);
        let poses = out.link_poses.clone();
        let (_, own) = probe.penetration(&poses);
        worst = worst.max(own);
    }
    let (_, own) = probe.penetration(&c.outputs().link_poses.clone());
    (worst.max(own), max_rows, max_iter)
}

#[test]
fn crossing_forearms_and_head_through_torso_do_not_overlap() {
    let (worst, rows, iters) = run(true);
    println!("fig8: max self overlap {worst:.3e} m, max LCP rows {rows}, max iterations {iters}");
    figure!("contacts.fig8_overlap_mm", format!("{:.3} mm", worst * 1e3));
    assert!(worst <= 1e-3, "skins overlap by {worst} m");
}

#[test]
fn without_constraints_the_skins_overlap() {
    let (worst, _, _) = run(false);
    println!("fig8 unconstrained: max self overlap {worst:.3e} m");
    figure!(
        "contacts.fig8_overlap_unconstrained_mm",
        format!("{:.0} mm", worst * 1e3)
    );
    assert!(
        worst > 0.02,
        "the scenario must drive the skins into each other, got {worst}"
    );
}
