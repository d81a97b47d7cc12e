//! Issue 19's cheaper constraint stage gives the answer of the former one: the sparse rows of
//! `N A Nᵀ` (built from the tree factor along each contact's chains) and the LCP's active-set
//! shortcut against the dense rows and Lemke's pivoting from the warm basis, on the same run.

#![allow(clippy::unwrap_used)]

use engine::contact::constraints::ConstraintConfig;
use engine::math::Vec6;
use engine::model::anthropometry::{default_manikin, standing_configuration};
use engine::step::{Controller, StepConfig, Target};
use nalgebra::{Isometry3, Translation3, Vector3};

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
}
