//! Eq. 3's prioritised external tasks as an option of the tick (`StepConfig::priority`):
//! - the velocity of `Controller::step` is the dense study operator `projections::prioritized_velocity`
//!   evaluated with the wrenches the step reports, for the three projectors (Moore-Penrose, eq. 14 as
//!   printed, weighted), and the first-priority ports move as if alone with each;
//! - eq. 3-8 through the real step: with J₂ = J₁ and W₁ = -W₂/2 (eq. 7) the energy supplied at the
//!   two ports falls linearly in time, below any bound.
//!
//! The zero-allocation check with the option on is in `step_alloc.rs` (counting allocator).

#![allow(clippy::unwrap_used)] // a failed unwrap in a test is a failed test

mod oracle;

use engine::control::{ControlPointSpec, EnergyTank, NullSpaceProjection, TaskPriority};
use engine::kinematics::{Kinematics, PointJacobian};
use engine::math::Vec6;
use engine::model::anthropometry::{default_manikin, standing_configuration};
use engine::model::Pose;
use engine::step::{Controller, StepConfig, StepError, Target};
use faer::Mat;
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use oracle::projections::{prioritized_velocity, stack, Projector};

fn check_against_dense(
    first: &[&str],
    projection: NullSpaceProjection,
    tank: Option<EnergyTank>,
) -> f64 {
    let m = default_manikin(1.75, 75.0).unwrap();
    let q0 = standing_configuration(&m, 1.75);
    let mut cfg = StepConfig::default_for(&m);
    cfg.q0 = Some(q0.clone());
    cfg.priority = Some(TaskPriority {
        levels: vec![first.iter().map(|s| s.to_string()).collect()],
        projection,
        tank,
    });
    let mut c = Controller::new(m.clone(), cfg.clone()).unwrap();
    let np = c.point_names().len();
    let targets: Vec<Target> = (0..np)
        .map(|i| {
            let p = c.point_pose(i);
            let f = i as f64 + 1.0;
            Target {
                pose: Isometry3::from_parts(
                    Translation3::from(
                        p.translation.vector + Vector3::new(0.05, -0.03 * f, 0.02 * f),
                    ),
                    UnitQuaternion::from_scaled_axis(Vector3::new(0.1, 0.05 * f, -0.1))
                        * p.rotation,
                ),
                twist: Vec6::new(0.1, 0.0, -0.05, 0.2, 0.0, 0.1) * f,
                weight: 1.0,
            }
        })
        .collect();
    let out = c.step(&targets).clone();
    assert!(!out.nonfinite);
    // Feasible targets: the tank pays the projection, the hierarchy stays exact (γ = 1), and the
    // ledger books the projection's work and closes.
    assert_eq!(out.priority.gamma, 1.0);
    let l = &out.ledger;
    assert!(l.covers_priority);
    assert!(
        l.residual.step.abs() <= 1e-9 * l.largest_term_j,
        "residual {:e} J against {:e} J (priority {:e} J)",
        l.residual.step,
        l.largest_term_j,
        l.priority.net.step
    );
    // The dense operator at the configuration the step started from, fed the reported wrenches.
    let mut kin = Kinematics::new(&m);
    kin.forward(&m, &q0);
    let jacs: Vec<PointJacobian> = cfg
        .control_points
        .iter()
        .map(|s| {
            let l = m.link_index(&s.link).unwrap();
            let mut j = PointJacobian::for_link(&m, l);
            let x = (kin.link_poses[l] * s.offset).translation.vector;
            kin.point_jacobian(&m, &x, &mut j);
            j
        })
        .collect();
    let names = c.point_names();
    let is_first = |i: usize| first.contains(&names[i].as_str());
    let lvl = |f: bool| -> Vec<usize> { (0..np).filter(|&i| is_first(i) == f).collect() };
    let (l1, l2) = (lvl(true), lvl(false));
    let j1 = stack(&l1.iter().map(|&i| &jacs[i]).collect::<Vec<_>>(), m.nv);
    let j2 = stack(&l2.iter().map(|&i| &jacs[i]).collect::<Vec<_>>(), m.nv);
    let w = |idx: &[usize]| {
        Mat::from_fn(6 * idx.len(), 1, |r, _| {
            out.points[idx[r / 6]].wrench[r % 6]
        })
    };
    let b_a = c.joint_damping();
    let b = Mat::from_fn(m.nv, m.nv, |i, j| if i == j { b_a[i] } else { 0.0 });
    let kind = match projection {
        NullSpaceProjection::MoorePenrose => Projector::MoorePenrose,
        NullSpaceProjection::Weighted => Projector::Weighted,
        NullSpaceProjection::PaperEq14 => Projector::PaperEq14,
    };
    let v = prioritized_velocity(
        b.as_ref(),
        j1.as_ref(),
        w(&l1).as_ref(),
        j2.as_ref(),
        w(&l2).as_ref(),
        kind,
    );
    let nu = c.velocity();
    let (mut d, mut s) = (0.0, 0.0);
    for i in 0..m.nv {
        d += (nu[i] - v[(i, 0)]).powi(2);
        s += v[(i, 0)].powi(2);
    }
    let rel = (d / s).sqrt();
    // The first-priority ports move as if alone: the second task does not disturb them.
    let plain = {
        let mut cfg1 = cfg.clone();
        cfg1.priority = None;
        let mut c1 = Controller::new(m.clone(), cfg1).unwrap();
        let t1: Vec<Target> = (0..np)
            .map(|i| {
                if is_first(i) {
                    targets[i]
                } else {
                    Target::off()
                }
            })
            .collect();
        c1.step(&t1).clone()
    };
    for &i in &l1 {
        let dv = (out.points[i].twist - plain.points[i].twist).norm();
        assert!(
            dv < 1e-9 * (1.0 + plain.points[i].twist.norm()),
            "point {i}: {dv}"
        );
    }
    rel
}

#[test]
fn eq3_option_matches_the_dense_operator() {
    for (first, proj) in [
        (&["right_hand"][..], NullSpaceProjection::Weighted),
        (&["right_hand"][..], NullSpaceProjection::PaperEq14),
        (&["right_hand"][..], NullSpaceProjection::MoorePenrose),
        (
            &["right_hand", "left_foot"][..],
            NullSpaceProjection::Weighted,
        ),
        (&["pelvis", "left_hand"][..], NullSpaceProjection::PaperEq14),
        (
            &["pelvis", "left_hand"][..],
            NullSpaceProjection::MoorePenrose,
        ),
    ] {
        let rel = check_against_dense(first, proj, None);
        let with_tank = check_against_dense(first, proj, Some(EnergyTank::default()));
        assert_eq!(rel, with_tank, "a full tank changed the step");
        println!("first {first:?}, {proj:?}: |ν_step - ν_dense| / |ν_dense| = {rel:.2e}");
        // Eq. 14's Gram matrix J₁B⁻²J₁ᵀ is the worst conditioned (about 5e5 at a hand, 2e3 for
        // J₁B⁻¹J₁ᵀ, 7 for J₁J₁ᵀ): the step's regularisation (1e-12 of the diagonal) moves ν by
        // 1.3e-10 relative with the hand first (1e-13 with a 1e-15 regularisation).
        let tol = match proj {
            NullSpaceProjection::PaperEq14 => 1e-9,
            NullSpaceProjection::MoorePenrose | NullSpaceProjection::Weighted => 1e-10,
        };
        assert!(rel < tol, "{first:?} {proj:?}: relative difference {rel:e}");
    }
}

#[test]
fn unknown_priority_point_is_refused() {
    let m = default_manikin(1.75, 75.0).unwrap();
    let mut cfg = StepConfig::default_for(&m);
    cfg.priority = Some(TaskPriority {
        levels: vec![vec!["tail".into()]],
        projection: NullSpaceProjection::Weighted,
        tank: None,
    });
    assert!(matches!(
        Controller::new(m, cfg),
        Err(StepError::UnknownPriorityPoint(n)) if n == "tail"
    ));
}

/// Eq. 3-8 through `Controller::step`: two ports on the right hand at the same frame (J₂ = J₁),
/// pure translational springs whose targets are re-placed every step so that they pull with constant
/// wrenches W₂ and W₁ = -W₂/2 (the printed `W₁ = W₂/2` is a sign typo, see `projections.rs`).
/// Eq. 3 gives `q' = B⁻¹J₁ᵀW₁` (the second task is projected away entirely), so the supplied power
/// `(W₁ + W₂)·A W₁ = -¼ W₂ᵀAW₂` is negative and constant: the energy falls without bound.
#[test]
fn eq3_to_8_through_the_step_supplies_negative_energy_without_bound() {
    let (mut c, w1, w2) = eq7_controller(None);
    let b_root_max = c.joint_damping()[..3].iter().cloned().fold(0.0, f64::max);
    // A = J B⁻¹ Jᵀ ≥ I / b_root, so the power stays below -|W₁|² / b_root (as in projections.rs).
    let rate_bound = -w1.norm_squared() / b_root_max;
    let mut log: Vec<(f64, f64)> = vec![];
    for step in 1..=4000 {
        let out = c.step(&eq7_targets(&c, w1, w2));
        assert!(!out.nonfinite);
        if step % 1000 == 0 {
            let e: f64 = out.points.iter().map(|p| p.energy_j).sum();
            log.push((step as f64 * 1e-3, e));
        }
    }
    for &(t, e) in &log {
        println!(
            "t = {t:.1} s: supplied energy {e:.4} J (bound {:.4} J)",
            rate_bound * t
        );
        assert!(
            e <= rate_bound * t * 0.999,
            "at {t} s the supplied energy {e} J is not below {} J",
            rate_bound * t
        );
    }
    let first = log[0].1;
    for w in log.windows(2) {
        let d = w[1].1 - w[0].1;
        assert!(
            d < 0.0 && (d / first - 1.0).abs() < 0.5,
            "per-second energy {d} vs first second {first}"
        );
    }
}

/// Eq. 3-8's two ports (as above) for `seconds`, with `tank`: the ports' energy `∫ Σ W·V` at each
/// whole second, the lowest tank level and γ, the floor events, and the ledger's worst step residual
/// relative to its largest term.
struct Eq7Run {
    /// (t, ∫ Σ W·V) at each whole second.
    log: Vec<(f64, f64)>,
    energy_min_j: f64,
    tank_min_j: f64,
    gamma_min: f64,
    floor_events: u64,
    residual_max_relative: f64,
    priority_created_j: f64,
}

/// The ports' springs' stiffness in eq. 7's construction (N/m).
const EQ7_K: f64 = 1000.0;

/// Eq. 7's construction through the step: two pure translational springs on the right hand at the
/// same frame (J₂ = J₁), `task1` first, with `tank`; and the wrenches W₁ = −W₂/2, W₂ they pull with
/// when their targets are re-placed at `W / k` every step.
fn eq7_controller(tank: Option<EnergyTank>) -> (Controller, Vector3<f64>, Vector3<f64>) {
    let m = default_manikin(1.75, 75.0).unwrap();
    let k = EQ7_K;
    let spring = |name: &str| ControlPointSpec {
        name: name.into(),
        link: "right_hand".into(),
        offset: Pose::identity(),
        stiffness: Vec6::new(k, k, k, 0.0, 0.0, 0.0),
        coupling_damping: Vec6::zeros(),
    };
    let mut cfg = StepConfig::default_for(&m);
    cfg.q0 = Some(standing_configuration(&m, 1.75));
    cfg.control_points = vec![spring("task1"), spring("task2")];
    cfg.priority = Some(TaskPriority {
        levels: vec![vec!["task1".into()]],
        projection: NullSpaceProjection::Weighted,
        tank,
    });
    let w2: Vector3<f64> = Vector3::new(0.0, 10.0, 20.0);
    (Controller::new(m, cfg).unwrap(), -w2 * 0.5, w2)
}

/// Eq. 7's two targets for the next step: each `W / k` ahead of the hand, so that the springs pull
/// with `W₁` and `W₂` whatever the hand did.
fn eq7_targets(c: &Controller, w1: Vector3<f64>, w2: Vector3<f64>) -> [Target; 2] {
    let p = c.point_pose(0);
    let at = |w: Vector3<f64>| {
        Target::hold(Isometry3::from_parts(
            Translation3::from(p.translation.vector + w / EQ7_K),
            p.rotation,
        ))
    };
    [at(w1), at(w2)]
}

fn eq7_run(seconds: usize, tank: Option<EnergyTank>) -> Eq7Run {
    let (mut c, w1, w2) = eq7_controller(tank);
    let mut r = Eq7Run {
        log: vec![],
        energy_min_j: 0.0,
        tank_min_j: f64::INFINITY,
        gamma_min: 1.0,
        floor_events: 0,
        residual_max_relative: 0.0,
        priority_created_j: 0.0,
    };
    for step in 1..=seconds * 1000 {
        let out = c.step(&eq7_targets(&c, w1, w2));
        assert!(!out.nonfinite);
        let e: f64 = out.points.iter().map(|p| p.energy_j).sum();
        r.energy_min_j = r.energy_min_j.min(e);
        if tank.is_some() {
            r.tank_min_j = r.tank_min_j.min(out.priority.tank_j);
        }
        r.gamma_min = r.gamma_min.min(out.priority.gamma);
        r.floor_events = out.priority.floor_events;
        let l = &out.ledger;
        assert!(l.covers_priority);
        if l.largest_term_j > 0.0 {
            r.residual_max_relative = r
                .residual_max_relative
                .max(l.residual.step.abs() / l.largest_term_j);
        }
        r.priority_created_j = l.priority.created.total;
        if step % 1000 == 0 {
            r.log.push((step as f64 * 1e-3, e));
        }
    }
    r
}

/// The paper's open problem, closed with an energy tank (`EnergyTank`, after Dietrich et al.
/// 2017): the same eq. 7 ports that draw energy from the manikin without bound (above) now pay the
/// projection's work from a tank that a share of the dissipation fills. Over 60 s the ports'
/// energy never falls below `−(S₀ + T₀)` (S₀: the springs' constant storage here, ½|W|²/k each;
/// T₀: the tank's initial level), the tank never empties, the hierarchy is blended out at its floor
/// (counted), and the ledger books the projection by name and closes every step. Without the tank
/// the same run falls past that bound within seconds.
#[test]
fn eq7_with_an_energy_tank_stays_passive_over_a_minute() {
    let tank = EnergyTank::default();
    let k = EQ7_K;
    let s0 = 0.5 * (Vector3::<f64>::new(0.0, 10.0, 20.0).norm_squared() * 1.25) / k;
    let bound = -(s0 + tank.initial_j);
    let with = eq7_run(60, Some(tank));
    for &(t, e) in with.log.iter().step_by(10) {
        println!("tank: t = {t:.0} s, ports' energy {e:.4} J (bound {bound:.4} J)");
    }
    println!(
        "tank: lowest energy {:.4} J, lowest level {:.4} J, γ down to {:.3}, {} floor events, \
         priority created {:.4} J, worst residual {:.1e}",
        with.energy_min_j,
        with.tank_min_j,
        with.gamma_min,
        with.floor_events,
        with.priority_created_j,
        with.residual_max_relative
    );
    assert!(
        with.energy_min_j >= bound,
        "with the tank the ports drew {} J, past −(S₀ + T₀) = {bound} J",
        with.energy_min_j
    );
    assert!(
        with.tank_min_j >= 0.0,
        "the tank fell to {} J",
        with.tank_min_j
    );
    assert!(
        with.floor_events >= 1 && with.gamma_min < 0.5,
        "the tank never reached its floor ({} events, γ ≥ {})",
        with.floor_events,
        with.gamma_min
    );
    assert!(
        with.residual_max_relative <= 1e-9,
        "ledger residual {:e} of a step's largest term",
        with.residual_max_relative
    );
    assert!(
        with.priority_created_j > 0.0,
        "the projection's work was not booked"
    );
    let without = eq7_run(10, None);
    println!(
        "no tank: the ports' energy {:.4} J after 10 s (bound {bound:.4} J)",
        without.log.last().unwrap().1
    );
    assert!(
        without.energy_min_j < bound,
        "without the tank the ports drew only {} J",
        without.energy_min_j
    );
    assert!(without.residual_max_relative <= 1e-9);
    testkit::figure!(
        "priority.eq7_tank_energy_min_j",
        format!("{:.3} J", with.energy_min_j)
    );
    testkit::figure!("priority.eq7_tank_bound_j", format!("{bound:.3} J"));
    testkit::figure!(
        "priority.eq7_tank_floor_events",
        format!("{}", with.floor_events)
    );
    testkit::figure!(
        "priority.eq7_no_tank_energy_10s_j",
        format!("{:.2} J", without.log.last().unwrap().1)
    );
}

/// Three levels, strictly (the feet, then pelvis and head, then hands): every level moves
/// as if the levels below it were absent. One step from the standing posture with every target
/// pulled away from its point in conflicting directions, against the same step with the hands
/// switched off, and with only the feet on: the feet's twists equal the feet-alone step's, and the
/// pelvis's and head's equal the step without the hands, to rounding. The ledger books the
/// projection and closes.
#[test]
fn three_levels_each_moves_as_if_the_levels_below_were_absent() {
    let m = default_manikin(1.75, 75.0).unwrap();
    let mut cfg = StepConfig::default_for(&m);
    cfg.q0 = Some(standing_configuration(&m, 1.75));
    cfg.priority = Some(TaskPriority {
        levels: vec![
            vec!["left_foot".into(), "right_foot".into()],
            vec!["pelvis".into(), "head".into()],
        ],
        projection: NullSpaceProjection::Weighted,
        tank: None,
    });
    let names: Vec<String> = cfg.control_points.iter().map(|p| p.name.clone()).collect();
    let level = |n: &str| match n {
        "left_foot" | "right_foot" => 1,
        "pelvis" | "head" => 2,
        _ => 3,
    };
    let pulls = |n: &str| match n {
        "left_hand" | "right_hand" => Vector3::new(0.2, 0.0, 0.5),
        "pelvis" => Vector3::new(0.0, 0.05, -0.1),
        "head" => Vector3::new(0.1, 0.0, 0.0),
        _ => Vector3::new(0.0, 0.02, 0.01),
    };
    // One step with the points of the levels up to `upto` on.
    let step = |upto: usize| {
        let mut c = Controller::new(m.clone(), cfg.clone()).unwrap();
        let targets: Vec<Target> = names
            .iter()
            .enumerate()
            .map(|(i, n)| {
                if level(n) > upto {
                    return Target::off();
                }
                let p = c.point_pose(i);
                Target::hold(Isometry3::from_parts(
                    Translation3::from(p.translation.vector + pulls(n)),
                    p.rotation,
                ))
            })
            .collect();
        c.step(&targets).clone()
    };
    let (all, two, one) = (step(3), step(2), step(1));
    assert!(!all.nonfinite);
    for (i, n) in names.iter().enumerate() {
        let against = match level(n) {
            1 => &one,
            2 => &two,
            _ => continue,
        };
        let (a, b) = (all.points[i].twist, against.points[i].twist);
        let d = (a - b).norm();
        println!(
            "{n}: twist {:.4} (alone above: {:.4}), differs by {d:.1e}",
            a.norm(),
            b.norm()
        );
        assert!(
            d < 1e-9 * (1.0 + b.norm()),
            "{n}: the levels below moved it by {d}"
        );
    }
    // The hands are held back: the strict hierarchy lets them move less than without it.
    let mut plain = cfg.clone();
    plain.priority = None;
    let mut c = Controller::new(m.clone(), plain).unwrap();
    let targets: Vec<Target> = names
        .iter()
        .enumerate()
        .map(|(i, n)| {
            let p = c.point_pose(i);
            Target::hold(Isometry3::from_parts(
                Translation3::from(p.translation.vector + pulls(n)),
                p.rotation,
            ))
        })
        .collect();
    let soft = c.step(&targets).clone();
    let foot = names.iter().position(|n| n == "left_foot").unwrap();
    println!(
        "left foot's speed: {:.4} m/s with priorities, {:.4} m/s with eq. 10's soft weighting",
        all.points[foot].twist.fixed_rows::<3>(0).norm(),
        soft.points[foot].twist.fixed_rows::<3>(0).norm()
    );
    let l = &all.ledger;
    assert!(
        l.residual.step.abs() <= 1e-9 * l.largest_term_j && l.priority.net.step != 0.0,
        "residual {:e} J against {:e} J, priority {:e} J",
        l.residual.step,
        l.largest_term_j,
        l.priority.net.step
    );
}
