//! The tick allocates nothing: a counting global allocator over 10,000 steps of the default manikin
//! with 5 moving control points (CONTRIBUTING.md 4). Counting is per thread, so the test harness's
//! own threads do not disturb it.

#![allow(clippy::unwrap_used)] // a failed unwrap in a test is a failed test

use engine::math::Vec6;
use engine::model::anthropometry::{default_manikin, standing_configuration};
use engine::step::{Controller, StepConfig, Target};
use nalgebra::{Isometry3, Translation3, UnitQuaternion};
use testkit::figure;

use testkit as alloc;

#[global_allocator]
static GLOBAL: testkit::Counting = testkit::Counting;

fn counts() -> (u64, u64) {
    (alloc::allocations(), alloc::bytes())
}

#[test]
fn ten_thousand_steps_allocate_nothing() {
    let model = default_manikin(1.75, 75.0).unwrap();
    let q0 = standing_configuration(&model, 1.75);
    let mut config = StepConfig::default_for(&model);
    config.control_points.truncate(5);
    config.q0 = Some(q0);
    config.gravity = Some(nalgebra::Vector3::new(0.0, 0.0, -9.81));
    let mut c = Controller::new(model, config).unwrap();
    let start: Vec<Isometry3<f64>> = (0..5).map(|i| c.point_pose(i)).collect();
    let mut targets: Vec<Target> = start.iter().map(|p| Target::hold(*p)).collect();
    let before = counts();
    for k in 0..10_000 {
        let t = k as f64 * 1e-3;
        for (i, tg) in targets.iter_mut().enumerate() {
            let d = 0.1 * (t * (1.0 + i as f64)).sin();
            tg.pose = Isometry3::from_parts(
                Translation3::from(
                    start[i].translation.vector + nalgebra::Vector3::new(d, 0.5 * d, 0.2 * d),
                ),
                UnitQuaternion::from_euler_angles(0.3 * d, 0.0, 0.0) * start[i].rotation,
            );
            tg.twist = Vec6::new(0.1, 0.05, 0.02, 0.03, 0.0, 0.0) * (t * (1.0 + i as f64)).cos();
        }
        let out = c.step(&targets);
        assert!(!out.nonfinite);
    }
    let after = counts();
    assert_eq!(after.0 - before.0, 0, "allocations during 10,000 steps");
    assert_eq!(after.1 - before.1, 0, "bytes allocated during 10,000 steps");
    // The counter works: an allocation here is seen.
    let v: Vec<u8> = Vec::with_capacity(16);
    drop(v);
    assert!(counts().0 > after.0, "the counting allocator counts");
}

/// The rest-posture potential of eq. 12-14 as a step option: with only the right hand held, the
/// posture drifts towards rest in the hand's null space and the tick still allocates nothing. With
/// the weighted projector and with eq. 14 as printed (both `J₁B⁻¹Π₁ᵀ = 0`) the held hand stays put
/// to rounding, over 2000 steps; with the Moore-Penrose `I - J₁⁺J₁` (no priority) it moves.
#[test]
fn rest_posture_moves_in_the_null_space_and_allocates_nothing() {
    use engine::control::{NullSpaceProjection, RestPosture};
    let model = default_manikin(1.75, 75.0).unwrap();
    let q_rest = standing_configuration(&model, 1.75);
    let mut q0 = q_rest.clone();
    for j in &model.joints {
        if j.kind.is_scalar() {
            q0[j.q_index] += 0.2;
        }
    }
    let run = |alpha: f64, projection: NullSpaceProjection| {
        let mut config = StepConfig::default_for(&model);
        config.q0 = Some(q0.clone());
        config.rest_posture = Some(RestPosture {
            alpha,
            stiffness: 20.0,
            q_rest: q_rest.clone(),
            projection,
            task_points: vec![],
            tank: None,
        });
        let mut c = Controller::new(model.clone(), config).unwrap();
        let hand = c
            .point_names()
            .iter()
            .position(|n| n == "right_hand")
            .unwrap();
        let mut targets: Vec<Target> = (0..c.point_names().len()).map(|_| Target::off()).collect();
        targets[hand] = Target::hold(c.point_pose(hand));
        let before = counts();
        let mut worst_hand = 0.0f64;
        let mut share = 0.0;
        for _ in 0..2000 {
            let out = c.step(&targets);
            assert!(!out.nonfinite);
            worst_hand = worst_hand.max(out.points[hand].error_m);
            share += out.rest_projection_share / 2000.0;
        }
        let allocs = counts().0 - before.0;
        let dist: f64 = model
            .joints
            .iter()
            .filter(|j| j.kind.is_scalar())
            .map(|j| (c.q()[j.q_index] - q_rest[j.q_index]).powi(2))
            .sum::<f64>()
            .sqrt();
        (dist, worst_hand, allocs, share)
    };
    let (d_off, _, _, _) = run(0.0, NullSpaceProjection::Weighted);
    // About ten times what each achieves (1.9e-13 m and 3.5e-14 m).
    for (projection, bound) in [
        (NullSpaceProjection::Weighted, 2e-12),
        (NullSpaceProjection::PaperEq14, 5e-13),
    ] {
        let (d_on, hand_err, allocs, share) = run(1.0, projection);
        // Eq. 15: the share of the rest gradient the projection removes, every step. With the
        // right hand held it is far from 0, so the rest potential is not self-projective here
        // and the projection does work.
        println!("{projection:?}: |(I − Π₁ᵀ)∇U| / |∇U| = {share:.3} on average");
        assert!(
            share > 0.01 && share.is_finite(),
            "{projection:?}: the projection removed {share} of the gradient"
        );
        if projection == NullSpaceProjection::Weighted {
            testkit::figure!("rest.eq15_removed_share", format!("{share:.2}"));
        }
        println!(
            "{projection:?}: distance to rest {d_off:.4} (alpha 0) -> {d_on:.4} (alpha 1); hand error \
             max {hand_err:.2e} m"
        );
        assert_eq!(allocs, 0, "allocations with the rest posture on");
        assert!(
            d_on < 0.8 * d_off,
            "{projection:?}: the posture did not move towards rest: {d_on} vs {d_off}"
        );
        assert!(
            hand_err < bound,
            "{projection:?}: the internal potential moved the held hand by {hand_err} m"
        );
    }
    let (d_mp, hand_mp, _, _) = run(1.0, NullSpaceProjection::MoorePenrose);
    println!("MoorePenrose: distance to rest {d_mp:.4}; hand error max {hand_mp:.2e} m");
    figure!(
        "claims.rest_moore_penrose_hand_mm",
        format!("{:.1} mm", hand_mp * 1e3)
    );
    assert!(
        hand_mp > 1e-3,
        "Moore-Penrose: the hand moved only {hand_mp} m"
    );
}

/// The prioritised tasks of eq. 3 as a step option: 1000 steps with the right hand first and the
/// other points projected into its null space, gravity on, the energy tank blending, allocate
/// nothing.
#[test]
fn prioritized_tasks_with_their_tank_allocate_nothing() {
    use engine::control::{EnergyTank, NullSpaceProjection, TaskPriority};
    let model = default_manikin(1.75, 75.0).unwrap();
    let mut config = StepConfig::default_for(&model);
    config.q0 = Some(standing_configuration(&model, 1.75));
    config.gravity = Some(nalgebra::Vector3::new(0.0, 0.0, -9.81));
    config.priority = Some(TaskPriority {
        levels: vec![vec!["right_hand".into()]],
        projection: NullSpaceProjection::Weighted,
        // A small tank, so that the blend is exercised (checked below).
        tank: Some(EnergyTank {
            initial_j: 0.02,
            floor_j: 0.01,
            capacity_j: 0.02,
            fill_share: 0.01,
            ..EnergyTank::default()
        }),
    });
    let mut c = Controller::new(model, config).unwrap();
    let np = c.point_names().len();
    let start: Vec<Isometry3<f64>> = (0..np).map(|i| c.point_pose(i)).collect();
    let mut targets: Vec<Target> = start.iter().map(|p| Target::hold(*p)).collect();
    let mut gamma_min = 1.0f64;
    let before = counts();
    for k in 0..1000 {
        let d = 0.05 * (k as f64 * 1e-2).sin();
        for (i, tg) in targets.iter_mut().enumerate() {
            tg.pose = Isometry3::from_parts(
                Translation3::from(start[i].translation.vector + nalgebra::Vector3::new(d, d, 0.0)),
                start[i].rotation,
            );
        }
        let out = c.step(&targets);
        assert!(!out.nonfinite);
        gamma_min = gamma_min.min(out.priority.gamma);
    }
    let after = counts();
    assert_eq!(
        after.0 - before.0,
        0,
        "allocations during 1000 prioritised steps"
    );
    assert!(gamma_min < 1.0, "the tank never blended (γ ≥ {gamma_min})");
    assert!(c.outputs().points.iter().all(|p| p.energy_j.is_finite()));
}

/// Balanced mode with contacts and gravity: the pelvis's coupling goes through a stance leg (its
/// Jacobian layouts swapped in as the stance foot changes) and the tick still allocates nothing.
/// The pelvis sways side to side over the feet, so the load moves from foot to foot.
#[test]
fn balanced_mode_through_a_stance_leg_with_a_trunk_tone_allocates_nothing() {
    let model = default_manikin(1.75, 75.0).unwrap();
    let q0 = standing_configuration(&model, 1.75);
    let mut config = StepConfig::default_with_constraints(&model);
    config.gravity = Some(nalgebra::Vector3::new(0.0, 0.0, -9.81));
    config.balanced = true;
    // The drilling worker's trunk tone too (its torque is written into preallocated storage).
    config.postural_tone = Some(
        engine::control::PosturalTone::on_joints(
            &model,
            &["lumbar", "thoracic", "neck"],
            100.0,
            q0.clone(),
        )
        .unwrap(),
    );
    config.q0 = Some(q0);
    let mut c = Controller::new(model, config).unwrap();
    let n = c.point_names().len();
    let start: Vec<Isometry3<f64>> = (0..n).map(|i| c.point_pose(i)).collect();
    let mut targets: Vec<Target> = start.iter().map(|p| Target::hold(*p)).collect();
    // Settle on the feet first (the first steps find the contacts and size their rows).
    for _ in 0..200 {
        c.step(&targets);
    }
    let before = counts();
    let mut shares = 0.0;
    for k in 0..3000 {
        let t = k as f64 * 1e-3;
        let y = 0.06 * (std::f64::consts::TAU * 0.5 * t).sin();
        targets[0].pose = Isometry3::from_parts(
            Translation3::from(start[0].translation.vector + nalgebra::Vector3::new(0.0, y, 0.0)),
            start[0].rotation,
        );
        let out = c.step(&targets);
        assert!(!out.nonfinite);
        shares += out.balance.weight_share;
    }
    let after = counts();
    assert_eq!(
        after.0 - before.0,
        0,
        "allocations during 3,000 balanced steps"
    );
    assert_eq!(
        after.1 - before.1,
        0,
        "bytes allocated during 3,000 balanced steps"
    );
    // The stance leg carried the body: the contacts held its weight.
    assert!(
        shares / 3000.0 > 0.9,
        "the contacts carried {} of the weight",
        shares / 3000.0
    );
}
