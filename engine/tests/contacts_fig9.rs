//! Paper Fig. 9: the hand's target is driven 10 cm into a table top for 5 s with the stiffest
//! configured spring; the hand's skin never enters the table by more than 1 mm at any step, and the
//! other control points keep tracking. Also: the same run without constraints does go through (so
//! the test can fail), the point reports why it is off target, and the scene file is honoured.

#![allow(clippy::unwrap_used)]

mod bench_press;

use bench_press::{press_path, LIFT_S, PRESS_S, TOP};
use engine::contact::constraints::{ConstraintConfig, Feasibility};
use engine::contact::scene::BODY_FRICTION;
use engine::step::Target;
use nalgebra::{Isometry3, Translation3};
use testkit::figure;

struct Run {
    max_hand_penetration: f64,
    max_reported_penetration: f64,
    max_other_error: f64,
    final_hand_feasibility: Feasibility,
    max_iterations: usize,
    max_complementarity: f64,
    max_rows: usize,
    hand_z_min: f64,
}

fn run(constraints: bool, seconds: f64) -> Run {
    let scene =
        constraints.then(|| ConstraintConfig::with_scene(bench_press::bench(BODY_FRICTION)));
    let (mut c, hand_i) = bench_press::controller(scene);
    let hand_link = c.model().link_index("right_hand").unwrap();
    let np = c.point_names().len();
    let start: Vec<Isometry3<f64>> = (0..np).map(|i| c.point_pose(i)).collect();
    let mut targets: Vec<Target> = start.iter().map(|p| Target::hold(*p)).collect();
    let h0 = start[hand_i];
    // Up and over the bench's near edge first, then 10 cm down into the top; pressed for `seconds`.
    let steps = ((LIFT_S + PRESS_S + seconds) / 1e-3) as usize;
    let mut r = Run {
        max_hand_penetration: 0.0,
        max_reported_penetration: 0.0,
        max_other_error: 0.0,
        final_hand_feasibility: Feasibility::Feasible,
        max_iterations: 0,
        max_complementarity: 0.0,
        max_rows: 0,
        hand_z_min: f64::INFINITY,
    };
    for k in 0..steps {
        let t = k as f64 * 1e-3;
        let p = press_path(&h0, 0.10, t);
        targets[hand_i].pose = Isometry3::from_parts(Translation3::from(p), h0.rotation);
        let out = c.step(&targets).clone();
        assert!(!out.nonfinite, "step {k}");
        let rep = out.constraints;
        r.max_reported_penetration = r.max_reported_penetration.max(rep.scene_penetration_m);
        r.max_iterations = r.max_iterations.max(rep.iterations);
        r.max_complementarity = r.max_complementarity.max(rep.complementarity);
        r.max_rows = r.max_rows.max(rep.rows);
        if t > LIFT_S + PRESS_S + 0.5 {
            for (i, po) in out.points.iter().enumerate() {
                if i != hand_i {
                    r.max_other_error = r.max_other_error.max(po.error_m);
                }
            }
        }
        r.final_hand_feasibility = out.points[hand_i].feasibility;
        let poses = c.outputs().link_poses.clone();
        r.hand_z_min = r.hand_z_min.min(poses[hand_link].translation.z);
        if let Some(stage) = c.constraint_stage_mut() {
            let pen = stage
                .collision_mut()
                .link_scene_penetration(&poses, hand_link);
            r.max_hand_penetration = r.max_hand_penetration.max(pen);
        }
    }
    r
}

#[test]
fn hand_pressed_into_the_bench_stays_on_its_top() {
    let r = run(true, 5.0);
    println!(
        "fig9: max hand penetration {:.3e} m (reported {:.3e}), other points' max error {:.4} m, \
         max LCP rows {}, max iterations {}, max complementarity {:.2e}, hand feasibility {:?}, hand z min {:.3}",
        r.max_hand_penetration,
        r.max_reported_penetration,
        r.max_other_error,
        r.max_rows,
        r.max_iterations,
        r.max_complementarity,
        r.final_hand_feasibility,
        r.hand_z_min
    );
    figure!(
        "contacts.fig9_penetration_mm",
        format!("{:.3} mm", r.max_hand_penetration * 1e3)
    );
    assert!(
        r.max_hand_penetration <= 1e-3,
        "hand entered the bench by {} m",
        r.max_hand_penetration
    );
    assert!(
        r.max_reported_penetration <= 1e-3,
        "{}",
        r.max_reported_penetration
    );
    // The stiff hand spring pushes the body back (5000 N/m x 10 cm): the other springs settle at a
    // compromise of a few centimetres (the head measured 6.5 cm), they do not lock or drift.
    assert!(
        r.max_other_error < 0.08,
        "other points stopped tracking: {} m",
        r.max_other_error
    );
    assert_eq!(r.final_hand_feasibility, Feasibility::BlockedByContact);
    assert!(r.max_complementarity < 1e-6, "{}", r.max_complementarity);
}

#[test]
fn without_constraints_the_hand_goes_through() {
    // The same drive with the constraints off reaches well below the bench top: the test above can
    // fail. Measured on the constrained controller's geometry.
    let free = run(false, 2.0);
    assert!(
        free.hand_z_min < TOP - 0.03,
        "hand z min {}",
        free.hand_z_min
    );
}
