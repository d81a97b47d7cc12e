//! The constrained step still allocates nothing, with 20 or more contacts in play (counting
//! allocator, as `step_alloc.rs`), repeats bit for bit, and meets degenerate input with a status;
//! an LCP answer that is not `Solved` is flagged, counted and not applied.

#![allow(clippy::unwrap_used)]

use engine::contact::constraints::ConstraintConfig;
use engine::contact::lcp::LcpStatus;
use engine::contact::scene::Scene;
use engine::math::Vec6;
use engine::model::anthropometry::{default_manikin, standing_configuration};
use engine::step::{Controller, StepConfig, Target};
use nalgebra::{Isometry3, Translation3, Vector3};

use testkit as alloc;

#[global_allocator]
static GLOBAL: testkit::Counting = testkit::Counting;

fn allocs() -> u64 {
    alloc::allocations()
}

/// The default manikin in the workshop, with a wide gap margin so that many pairs are in play.
fn controller(capacity: usize, margin: f64) -> Controller {
    controller_with(capacity, margin, |_| {})
}

/// As [`controller`], with `edit` applied to the constraint configuration (`None` removes it).
fn controller_with(
    capacity: usize,
    margin: f64,
    edit: impl FnOnce(&mut Option<ConstraintConfig>),
) -> Controller {
    let model = default_manikin(1.75, 75.0).unwrap();
    let mut config = StepConfig::default_for(&model);
    config.control_points.truncate(5);
    config.q0 = Some(standing_configuration(&model, 1.75));
    config.gravity = Some(Vector3::new(0.0, 0.0, -9.81));
    let mut cc = ConstraintConfig::default_workshop();
    cc.collision.capacity = capacity;
    cc.collision.margin = margin;
    config.constraints = Some(cc);
    edit(&mut config.constraints);
    Controller::new(model, config).unwrap()
}

/// Runs `n` steps of moving targets; returns the bits of every output that matters, and the fewest
/// contacts seen in a step.
fn drive(c: &mut Controller, n: usize, check_allocs: bool) -> (Vec<u64>, usize, usize) {
    let np = c.point_names().len();
    let start: Vec<Isometry3<f64>> = (0..np).map(|i| c.point_pose(i)).collect();
    let mut targets: Vec<Target> = start.iter().map(|p| Target::hold(*p)).collect();
    let mut bits = Vec::with_capacity(n * 8);
    let (mut fewest, mut most_active) = (usize::MAX, 0);
    let before = allocs();
    for k in 0..n {
        let t = k as f64 * 1e-3;
        for (i, tg) in targets.iter_mut().enumerate() {
            let d = 0.15 * (t * (1.0 + i as f64)).sin();
            tg.pose = Isometry3::from_parts(
                Translation3::from(
                    start[i].translation.vector + Vector3::new(d, 0.5 * d, -0.3 * d.abs()),
                ),
                start[i].rotation,
            );
            tg.twist = Vec6::zeros();
        }
        let out = c.step(&targets);
        assert!(!out.nonfinite, "step {k}");
        fewest = fewest.min(out.constraints.contacts);
        most_active = most_active.max(out.constraints.active_rows);
        if bits.len() + 8 <= bits.capacity() {
            bits.push(out.link_poses[5].translation.x.to_bits());
            bits.push(out.points[0].wrench[2].to_bits());
            bits.push(out.constraints.iterations as u64);
            bits.push(out.constraints.complementarity.to_bits());
        }
    }
    if check_allocs {
        assert_eq!(
            allocs() - before,
            0,
            "allocations during {n} constrained steps"
        );
    }
    (bits, fewest, most_active)
}

#[test]
fn constrained_steps_allocate_nothing_and_repeat_bit_for_bit() {
    let mut a = controller(32, 0.12);
    let (bits_a, fewest, active) = drive(&mut a, 3000, true);
    println!(
        "contacts per step >= {fewest}, most active rows {active}, overflow at the end {}",
        a.outputs().constraints.overflow
    );
    assert!(fewest >= 20, "only {fewest} contacts in some step");
    let mut b = controller(32, 0.12);
    let (bits_b, _, _) = drive(&mut b, 3000, false);
    assert_eq!(bits_a, bits_b, "two runs differ");
    assert_eq!(
        a.q().iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
        b.q().iter().map(|x| x.to_bits()).collect::<Vec<_>>()
    );
}

#[test]
fn degenerate_inputs_return_a_status() {
    // Capacity 0: contacts are only counted as overflow.
    let mut c = controller(0, 0.02);
    let (_, _, _) = drive(&mut c, 50, false);
    assert!(c.outputs().constraints.overflow > 0);
    // Two identical tables (redundant contacts) and the manikin started inside a box.
    let text = "[floor]\nheight = 0.0\n[[box]]\ncenter = [0.0, 0.0, 1.0]\nhalf_extents = [0.3, 0.3, 0.05]\n\
                [[box]]\ncenter = [0.0, 0.0, 1.0]\nhalf_extents = [0.3, 0.3, 0.05]\n";
    let model = default_manikin(1.75, 75.0).unwrap();
    let mut config = StepConfig::default_for(&model);
    config.q0 = Some(standing_configuration(&model, 1.75));
    config.constraints = Some(ConstraintConfig::with_scene(
        Scene::from_toml_str(text, "t").unwrap(),
    ));
    let mut c = Controller::new(model, config).unwrap();
    let np = c.point_names().len();
    let mut targets: Vec<Target> = (0..np).map(|i| Target::hold(c.point_pose(i))).collect();
    for k in 0..500 {
        if k == 100 {
            targets[0].pose.translation.x = f64::NAN;
        }
        if k == 101 {
            targets[0] = Target::hold(c.point_pose(0));
        }
        let out = c.step(&targets);
        assert!(
            out.constraints.status.is_some(),
            "step {k}: rows {}",
            out.constraints.rows
        );
        if out.constraints.status != Some(LcpStatus::Solved) {
            assert!(out.constraints.fallback, "step {k}: {:?}", out.constraints);
            assert_eq!(out.constraints.active_rows, 0);
        }
        assert!(out
            .link_poses
            .iter()
            .all(|p| p.translation.vector.iter().all(|x| x.is_finite())));
        assert!(out.constraints.complementarity.is_finite());
        if k == 100 {
            assert_eq!(out.rejected_targets, 1);
        }
    }
    assert!(c.q().iter().all(|x| x.is_finite()));
}

/// A pivot budget of three leaves the LCP of the feet on the floor (and the hands pressed into the
/// table) unsolved (`MaxIterations`). Each such step must be flagged and counted, apply no
/// correction (`Δν = 0`, every λ = 0, no contact energy in the ledger) and so advance the manikin
/// exactly as the step without constraints does from the same configuration, allocation-free.
#[test]
fn an_unsolved_lcp_is_flagged_counted_and_not_applied() {
    let mut c = controller_with(32, 0.02, |cc| {
        cc.as_mut().unwrap().lcp.max_iterations = 3;
    });
    let mut free = controller_with(32, 0.02, |cc| *cc = None);
    let np = c.point_names().len();
    let start: Vec<Isometry3<f64>> = (0..np).map(|i| c.point_pose(i)).collect();
    // Hands 5 cm below where they start, feet held: rows that need several pivots.
    let targets: Vec<Target> = start
        .iter()
        .map(|p| {
            Target::hold(Isometry3::from_parts(
                Translation3::from(p.translation.vector + Vector3::new(0.05, 0.0, -0.05)),
                p.rotation,
            ))
        })
        .collect();
    let (mut flagged, mut solved) = (0u64, 0u64);
    let before = allocs();
    for k in 0..400 {
        free.set_q(c.q());
        let out = c.step(&targets);
        let rep = out.constraints;
        let contacts_energy = out.ledger.contacts.net.step;
        free.step(&targets);
        assert!(c.velocity().iter().all(|v| v.is_finite()), "step {k}");
        match rep.status {
            Some(LcpStatus::Solved) | None => assert!(!rep.fallback, "step {k}: {rep:?}"),
            Some(_) => {
                assert!(rep.fallback, "step {k}: {rep:?}");
                flagged += 1;
                assert_eq!(rep.fallbacks, flagged, "step {k}");
                assert!(c.contacts().iter().all(|ct| ct.lambda == 0.0), "step {k}");
                assert_eq!(contacts_energy, 0.0, "step {k}: contacts did work");
                // ν = ν_free: bounded by eq. 10, bit for bit the unconstrained step.
                assert!(
                    c.velocity()
                        .iter()
                        .zip(free.velocity())
                        .all(|(a, b)| a.to_bits() == b.to_bits()),
                    "step {k}: ν differs from eq. 10's"
                );
                assert!(
                    c.q()
                        .iter()
                        .zip(free.q())
                        .all(|(a, b)| a.to_bits() == b.to_bits()),
                    "step {k}: q differs from the unconstrained step's"
                );
                assert_eq!(rep.active_rows, 0, "step {k}");
            }
        }
        solved += u64::from(rep.status == Some(LcpStatus::Solved));
    }
    assert_eq!(allocs() - before, 0, "allocations with fallbacks");
    let total = c.outputs().constraints.fallbacks;
    println!("400 steps with a pivot budget of 3: {flagged} fallbacks, {solved} solved");
    assert_eq!(total, flagged);
    assert!(
        flagged >= 100,
        "only {flagged} unsolved steps: the test proves nothing"
    );
}
