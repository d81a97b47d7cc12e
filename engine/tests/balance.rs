//! The balance report (`engine::balance`): standing on the floor with gravity, the contacts carry
//! the body's weight and its centre of mass projects inside the feet's support polygon; without
//! gravity they carry none; with the pelvis's target moved past the toes the centre of mass leaves
//! the polygon, and in balanced mode (`StepConfig::balanced`) the points left behind are reported
//! `BlockedByBalance` (a push from the sky would be needed), not `OutOfReach`.

#![allow(clippy::unwrap_used)]

use engine::contact::constraints::ConstraintConfig;
use engine::contact::scene::Scene;
use engine::model::anthropometry::{default_manikin, standing_configuration};
use engine::step::{Controller, Feasibility, StepConfig, Target};
use nalgebra::{Translation3, Vector3};
use testkit::figure;

fn standing(balanced: bool, gravity: bool) -> Controller {
    let model = default_manikin(1.75, 75.0).unwrap();
    let mut config = StepConfig::default_for(&model);
    config.q0 = Some(standing_configuration(&model, 1.75));
    config.gravity = gravity.then(|| Vector3::new(0.0, 0.0, -9.81));
    config.balanced = balanced;
    let floor = Scene::from_toml_str("[floor]\nheight = 0.0\n", "floor").unwrap();
    config.constraints = Some(ConstraintConfig::with_scene(floor));
    Controller::new(model, config).unwrap()
}

fn hold(c: &Controller) -> Vec<Target> {
    (0..c.point_names().len())
        .map(|i| Target::hold(c.point_pose(i)))
        .collect()
}

#[test]
fn standing_the_contacts_carry_the_weight_over_the_feet() {
    for balanced in [false, true] {
        let mut c = standing(balanced, true);
        let targets = hold(&c);
        for _ in 0..2000 {
            c.step(&targets);
        }
        let b = c.outputs().balance;
        println!("standing, balanced {balanced}: {b:?}");
        assert!(
            (b.weight_share - 1.0).abs() < 0.05,
            "weight share {}",
            b.weight_share
        );
        assert!(b.com_inside_support && b.support_margin_m > 0.02, "{b:?}");
        assert!(b.support_points >= 3);
        if !balanced {
            figure!(
                "balance.standing_weight_share",
                format!("{:.3}", b.weight_share)
            );
            figure!(
                "balance.standing_support_margin_mm",
                format!("{:.1} mm", b.support_margin_m * 1e3)
            );
        }
    }
    // No gravity: nothing to carry.
    let mut c = standing(false, false);
    let targets = hold(&c);
    for _ in 0..500 {
        c.step(&targets);
    }
    assert_eq!(c.outputs().balance.weight_share, 0.0);
}

#[test]
fn a_lean_past_the_toes_leaves_the_support_and_is_flagged_in_balanced_mode() {
    for balanced in [false, true] {
        let mut c = standing(balanced, true);
        let mut targets = hold(&c);
        let pelvis = c.point_names().iter().position(|n| n == "pelvis").unwrap();
        let start = targets[pelvis].pose;
        // Points reported out of reach while the body was off its support (the reason uses the
        // last step's balance).
        let (mut outside, mut flagged, mut reach) = (0, 0, 0);
        let mut was_outside = false;
        let mut worst_residual: f64 = 0.0;
        for k in 0..3000 {
            // The pelvis's target 0.35 m forward over 1 s (the toes are 0.21 m ahead of it).
            let s = (k as f64 / 1000.0).min(1.0);
            targets[pelvis].pose = Translation3::new(0.35 * s, 0.0, 0.0) * start;
            // The target's twist with its motion (the springs' ledger follows the target's path).
            targets[pelvis].twist =
                engine::math::Vec6::new(if k < 1000 { 0.35 } else { 0.0 }, 0.0, 0.0, 0.0, 0.0, 0.0);
            let out = c.step(&targets).clone();
            outside += !out.balance.com_inside_support as u32;
            for (i, p) in out.points.iter().enumerate() {
                if i != pelvis {
                    flagged += (p.feasibility == Feasibility::BlockedByBalance) as u32;
                    reach += (was_outside && p.feasibility == Feasibility::OutOfReach) as u32;
                }
            }
            was_outside = !out.balance.com_inside_support;
            let l = &out.ledger;
            worst_residual =
                worst_residual.max(l.residual.step.abs() / l.largest_term_j.max(1e-12));
        }
        let b = c.outputs().balance;
        println!(
            "lean, balanced {balanced}: {b:?}; steps outside {outside}, balance flags {flagged}, \
             reach flags off the support {reach}"
        );
        assert!(!b.com_inside_support && b.support_margin_m < 0.0, "{b:?}");
        assert!(outside > 1000, "outside in {outside} steps");
        // The ledger closes, and in balanced mode each spring's stored energy still follows its
        // potential while the root carries the point away (`root_actuation` books the cut
        // reactions' work).
        let l = &c.outputs().ledger;
        assert!(worst_residual < 1e-9, "ledger residual {worst_residual}");
        let names = c.point_names().to_vec();
        for (name, p) in names.iter().zip(&l.points) {
            let du = p.spring_potential_j - p.spring_potential_start_j;
            println!(
                "  {name}: spring stored {:.4} J, potential change {du:.4} J",
                p.spring_stored.total
            );
            assert!(
                (p.spring_stored.total - du).abs() <= 0.02 * du.abs().max(0.1),
                "{name}: spring stored {} J against its potential's change {du} J",
                p.spring_stored.total
            );
        }
        if balanced {
            assert!(
                l.root_actuation.net.total.abs() > 1e-3,
                "{:?}",
                l.root_actuation
            );
            assert!(
                flagged > 0 && reach == 0,
                "balance flags {flagged}, reach {reach}"
            );
            figure!("balance.lean_flagged_steps", format!("{flagged}"));
        } else {
            assert_eq!(flagged, 0, "balance is only a reason in balanced mode");
            assert!(reach > 0, "the points left behind are out of reach");
        }
    }
}
