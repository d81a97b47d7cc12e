//! Issue 19's cheaper constraint stage gives the answer of the former one: the sparse rows of
//! `N A Nᵀ` (built from the tree factor along each contact's chains) and the LCP's active-set
//! shortcut against the dense rows and Lemke's pivoting from the warm basis, on the same run.

#![allow(clippy::unwrap_used)]

use engine::contact::constraints::ConstraintConfig;
use engine::control::{NullSpaceProjection, TaskPriority};
use engine::math::Vec6;
use engine::model::anthropometry::{default_manikin, standing_configuration};
use engine::step::{Controller, StepConfig, Target};
use nalgebra::{Isometry3, Translation3, Vector3};
use testkit::figure;

/// The default manikin in the workshop, gravity on, a gap margin wide enough for self-contacts.
fn controller(fast: bool) -> Controller {
    let model = default_manikin(1.75, 75.0).unwrap();
    let mut config = StepConfig::default_for(&model);
    config.control_points.truncate(5);
    config.q0 = Some(standing_configuration(&model, 1.75));
    config.gravity = Some(Vector3::new(0.0, 0.0, -9.81));
    let mut cc = ConstraintConfig::default_workshop();
    cc.collision.capacity = 48;
    cc.collision.margin = 0.06;
    cc.sparse_rows = fast;
    cc.lcp.active_set_shortcut = fast;
    // Frictionless: the two paths are compared on answers that are unique (the contacts' `w`, so
    // ν). With friction the feet's many contacts on one rigid link make the friction forces, and
    // with them the sliding of a loaded foot, one among many solutions, and the paths pick
    // different ones (4.5 mm apart after 3000 steps). `engine/tests/friction.rs` checks friction
    // against Coulomb's law instead.
    cc.friction = false;
    config.constraints = Some(cc);
    Controller::new(model, config).unwrap()
}

struct Run {
    /// Every link's position, per step.
    positions: Vec<Vec<Vector3<f64>>>,
    /// Active rows per step.
    active: Vec<usize>,
    /// Rows per step.
    rows: Vec<usize>,
    /// Steps solved with no pivot at all.
    no_pivot: usize,
    /// Largest multiplier seen (N·s scale of the problem).
    largest_lambda: f64,
}

fn drive(c: &mut Controller, n: usize) -> Run {
    let np = c.point_names().len();
    let start: Vec<Isometry3<f64>> = (0..np).map(|i| c.point_pose(i)).collect();
    let mut targets: Vec<Target> = start.iter().map(|p| Target::hold(*p)).collect();
    let mut run = Run {
        positions: Vec::new(),
        active: Vec::new(),
        rows: Vec::new(),
        no_pivot: 0,
        largest_lambda: 0.0,
    };
    for k in 0..n {
        let t = k as f64 * 1e-3;
        for (i, tg) in targets.iter_mut().enumerate() {
            // Slow sweeps that press down: the feet stay loaded, hands and arms come near the body.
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
        assert!(!out.constraints.fallback, "step {k}: {:?}", out.constraints);
        run.positions.push(
            out.link_poses
                .iter()
                .map(|p| p.translation.vector)
                .collect(),
        );
        run.active.push(out.constraints.active_rows);
        run.rows.push(out.constraints.rows);
        if out.constraints.iterations == 0 && out.constraints.active_rows > 0 {
            run.no_pivot += 1;
        }
        for ct in c.contacts() {
            run.largest_lambda = run.largest_lambda.max(ct.lambda);
        }
    }
    run
}

#[test]
fn sparse_rows_and_the_active_set_shortcut_follow_the_dense_lemke_path() {
    let n = 3000;
    let fast = drive(&mut controller(true), n);
    let slow = drive(&mut controller(false), n);
    assert!(
        fast.largest_lambda > 1.0,
        "the run must load its contacts (largest λ {})",
        fast.largest_lambda
    );
    let mut worst = 0.0f64;
    for k in 0..n {
        for (a, b) in fast.positions[k].iter().zip(&slow.positions[k]) {
            worst = worst.max((a - b).norm());
        }
        assert_eq!(fast.rows[k], slow.rows[k], "rows at step {k}");
    }
    // Rounding differs (sums over a chain instead of over every dof, Cholesky instead of LU), so
    // the runs part by a few ulps per step; a wrong entry of M or q moves a link by millimetres.
    assert!(worst < 1e-9, "largest link position difference {worst:e} m");
    let same_active = (0..n).filter(|&k| fast.active[k] == slow.active[k]).count();
    assert!(
        same_active >= n - n / 100,
        "active sets differ in {} of {n} steps",
        n - same_active
    );
    assert!(
        fast.active.iter().filter(|&&a| a >= 4).count() > n / 2,
        "the feet must carry the body"
    );
    // The shortcut: most steps keep their active set and need no pivot.
    assert!(
        fast.no_pivot > n / 2,
        "steps with active rows and no pivot: {} of {n}",
        fast.no_pivot
    );
    assert_eq!(slow.no_pivot, 0, "the former path pivots its warm start in");
    println!(
        "largest link position difference {worst:.2e} m; no-pivot steps {} of {n}; active \
         sets equal in {same_active}",
        fast.no_pivot
    );
    figure!("oracle.sparse_vs_dense_link_m", format!("{worst:.1e} m"));
    figure!(
        "contacts.warm_set_no_pivot_steps",
        fast.no_pivot.to_string()
    );
}

/// With eq. 3's task priority the stage is given ν_free solved, not half solved, and takes
/// `u = L ν_free` from it: the sparse stage still follows the dense one.
#[test]
fn with_the_task_priority_the_sparse_stage_follows_the_dense_one() {
    let with_priority = |fast: bool| {
        let mut c = controller(fast);
        let mut config = c.config().clone();
        config.priority = Some(TaskPriority {
            levels: vec![vec!["left_foot".into()]],
            projection: NullSpaceProjection::Weighted,
            tank: None,
        });
        config.q0 = Some(c.q().to_vec());
        c = Controller::new(c.model().clone(), config).unwrap();
        c
    };
    let n = 1000;
    let fast = drive(&mut with_priority(true), n);
    let slow = drive(&mut with_priority(false), n);
    assert!(fast.largest_lambda > 1.0, "λ {}", fast.largest_lambda);
    let mut worst = 0.0f64;
    for k in 0..n {
        for (a, b) in fast.positions[k].iter().zip(&slow.positions[k]) {
            worst = worst.max((a - b).norm());
        }
    }
    println!("with the task priority: largest link position difference {worst:.2e} m");
    assert!(worst < 1e-9, "largest link position difference {worst:e} m");
}

/// With the stage on and nothing within its margin (the manikin 0.5 m above the floor, a 1 cm
/// margin, no limit rows; the bench's "nothing near" case), the step is the free step bit for bit:
/// link poses and the ledger.
#[test]
fn with_nothing_near_the_stage_on_is_the_free_step_bit_for_bit() {
    let make = |stage: bool| {
        let model = default_manikin(1.75, 75.0).unwrap();
        let mut config = StepConfig::default_for(&model);
        config.control_points.truncate(5);
        let mut q0 = standing_configuration(&model, 1.75);
        q0[2] += 0.5;
        config.q0 = Some(q0);
        if stage {
            let mut cc = ConstraintConfig::default_workshop();
            cc.joint_limits = false;
            cc.collision.margin = 0.01;
            config.constraints = Some(cc);
        }
        Controller::new(model, config).unwrap()
    };
    let (mut on, mut off) = (make(true), make(false));
    let np = on.point_names().len();
    let start: Vec<Isometry3<f64>> = (0..np).map(|i| on.point_pose(i)).collect();
    let mut targets: Vec<Target> = start.iter().map(|p| Target::hold(*p)).collect();
    for k in 0..1500 {
        let t = k as f64 * 1e-3;
        for (i, tg) in targets.iter_mut().enumerate() {
            let d = 0.02 * (t * (1.0 + i as f64)).sin();
            tg.pose = Isometry3::from_parts(
                Translation3::from(start[i].translation.vector + Vector3::new(0.0, 0.0, d)),
                start[i].rotation,
            );
        }
        let a = on.step(&targets).clone();
        let b = off.step(&targets).clone();
        assert_eq!(a.constraints.rows, 0, "step {k}: something came near");
        assert_eq!(a.constraints.contacts, 0, "step {k}");
        for (l, (pa, pb)) in a.link_poses.iter().zip(&b.link_poses).enumerate() {
            let (x, y) = (pa.to_homogeneous(), pb.to_homogeneous());
            assert!(
                x.iter()
                    .zip(y.iter())
                    .all(|(u, v)| u.to_bits() == v.to_bits()),
                "step {k}, link {l}: {pa:?} vs {pb:?}"
            );
        }
        let bits = |l: &engine::ledger::EnergyLedger| {
            [l.supplied, l.stored, l.dissipated, l.injected, l.residual].map(|e| e.total.to_bits())
        };
        assert_eq!(
            bits(&a.ledger),
            bits(&b.ledger),
            "step {k}: the ledgers differ"
        );
    }
}
