//! Featherstone's tree-structured `LᵀL` factorisation of eq. 10's matrix against faer's dense
//! Cholesky, the oracle: the same velocity to ~1e-12 relative on random configurations and targets
//! of the manikin, the same `H⁻¹b` through `solve_factored`, and `LᵀL = H` on random SPD matrices with
//! the branch-induced sparsity of several synthetic trees.

#![allow(clippy::unwrap_used)] // a failed unwrap in a test is a failed test

use engine::control::{
    joint_damping, ControlPoint, Eq10Factorization, Eq10Solver, JointDampingSpec, PointState,
    Target, TreeLtl,
};
use engine::integrate::retract;
use engine::kinematics::{Kinematics, PointJacobian};
use engine::model::anthropometry::{default_manikin, standing_configuration};
use engine::model::{synthetic_tree, Model};
use engine::step::StepConfig;
use faer::linalg::solvers::Solve;
use faer::Mat;
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use testkit::figure;

fn rng(mut seed: u64) -> impl FnMut() -> f64 {
    move || {
        seed ^= seed << 13;
        seed ^= seed >> 7;
        seed ^= seed << 17;
        (seed >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
    }
}

fn rel(a: &[f64], b: &[f64]) -> f64 {
    let d: f64 = a.iter().zip(b).map(|(x, y)| (x - y).powi(2)).sum::<f64>();
    let n: f64 = b.iter().map(|y| y * y).sum::<f64>();
    (d / n).sqrt()
}

#[test]
fn tree_factor_matches_faer_on_random_manikin_configurations() {
    let m = default_manikin(1.75, 75.0).unwrap();
    let q_stand = standing_configuration(&m, 1.75);
    let cfg = StepConfig::default_for(&m);
    let mut points: Vec<ControlPoint> = cfg
        .control_points
        .iter()
        .map(|s| {
            let jacobian = PointJacobian::for_link(&m, m.link_index(&s.link).unwrap());
            ControlPoint::new(s.clone(), jacobian, 0)
        })
        .collect();
    let b_a = joint_damping(&m, &JointDampingSpec::default());
    let g = Some(Vector3::new(0.0, 0.0, -9.81));
    let mut tree = Eq10Solver::new(&m, b_a.clone(), g);
    let mut dense = Eq10Solver::with_factorization(&m, b_a, g, Eq10Factorization::DenseFaer);
    assert_eq!(tree.factorization(), Eq10Factorization::Tree);
    assert_eq!(dense.factorization(), Eq10Factorization::DenseFaer);
    let mut kin = Kinematics::new(&m);
    let mut rand = rng(0x9E3779B97F4A7C15);
    let np = points.len();
    let (mut st_t, mut st_d) = (
        vec![PointState::default(); np],
        vec![PointState::default(); np],
    );
    let (mut nu_t, mut nu_d) = (vec![0.0; m.nv], vec![0.0; m.nv]);
    let mut worst_nu: f64 = 0.0;
    let mut worst_solve: f64 = 0.0;
    for trial in 0..50 {
        let dv: Vec<f64> = (0..m.nv).map(|_| rand() * 0.8).collect();
        let mut q = q_stand.clone();
        retract(&m, &q_stand, &dv, &mut q);
        kin.forward(&m, &q);
        let targets: Vec<Target> = points
            .iter()
            .enumerate()
            .map(|(i, p)| {
                let w = [1.0f64, 0.5, 0.0, 1.0][(trial + i) % 4];
                let pose = kin.link_poses[p.jacobian.link] * p.spec.offset;
                let d = Vector3::new(rand(), rand(), rand()) * 0.2;
                Target {
                    pose: Isometry3::from_parts(
                        Translation3::from(pose.translation.vector + d),
                        UnitQuaternion::from_scaled_axis(Vector3::new(rand(), rand(), rand()))
                            * pose.rotation,
                    ),
                    twist: engine::math::Vec6::from_fn(|_, _| rand()),
                    // Some points off, some faded: the pattern must not depend on which are on.
                    weight: w * (0.5 + 0.5 * rand().abs()),
                }
            })
            .collect();
        let extra: Vec<f64> = (0..m.nv).map(|_| rand() * 5.0).collect();
        tree.solve(
            &m,
            &kin,
            &mut points,
            &targets,
            1e-4,
            &mut st_t,
            Some(&extra),
            &mut nu_t,
        )
        .unwrap();
        dense
            .solve(
                &m,
                &kin,
                &mut points,
                &targets,
                1e-4,
                &mut st_d,
                Some(&extra),
                &mut nu_d,
            )
            .unwrap();
        worst_nu = worst_nu.max(rel(&nu_t, &nu_d));
        for (a, b) in st_t.iter().zip(&st_d) {
            assert!((a.wrench - b.wrench).norm() <= 1e-9 * (1.0 + b.wrench.norm()));
        }
        // The stored factor solves other right-hand sides too (the constraint stage's A nᵀ), two
        // columns at a time.
        let b: Vec<f64> = (0..2 * m.nv).map(|_| rand()).collect();
        let (mut x_t, mut x_d) = (b.clone(), b.clone());
        tree.solve_factored(&mut x_t);
        dense.solve_factored(&mut x_d);
        worst_solve = worst_solve.max(rel(&x_t, &x_d));
    }
    println!("tree LᵀL vs faer LLᵀ over 50 configurations: ν rel {worst_nu:.2e}, H⁻¹b rel {worst_solve:.2e}");
    figure!("oracle.eq10_nu_rel_err", format!("{worst_nu:.1e}"));
    assert!(worst_nu < 1e-12, "ν differs by {worst_nu:e} relative");
    assert!(
        worst_solve < 1e-12,
        "H⁻¹b differs by {worst_solve:e} relative"
    );
    // Wrong length: nothing happens, no panic.
    let mut odd = vec![1.0; m.nv + 1];
    tree.solve_factored(&mut odd);
    assert!(odd.iter().all(|&x| x == 1.0));
}

/// A random SPD matrix with the tree pattern: a diagonal plus `Σ JᵀDJ` of random 6-row Jacobians
/// on the support chains of random links, assembled into `TreeLtl` and, independently, densely.
fn random_tree_matrix(m: &Model, rand: &mut impl FnMut() -> f64) -> (TreeLtl, Mat<f64>) {
    let n = m.nv;
    let mut t = TreeLtl::new(m);
    let mut h = Mat::<f64>::zeros(n, n);
    for i in 0..n {
        let d = 0.01 + rand().abs();
        t.add(i, i, d);
        h[(i, i)] += d;
    }
    for _ in 0..6 {
        let link =
            1 + ((rand().abs() * (m.links.len() - 1) as f64) as usize).min(m.links.len() - 2);
        let jac = PointJacobian::for_link(m, link);
        let cols: Vec<[f64; 6]> = jac
            .v_indices
            .iter()
            .map(|_| std::array::from_fn(|_| rand()))
            .collect();
        let w: [f64; 6] = std::array::from_fn(|_| 1.0 + rand().abs() * 100.0);
        for (ka, &ia) in jac.v_indices.iter().enumerate() {
            for (kc, &ic) in jac.v_indices.iter().enumerate() {
                let v: f64 = (0..6).map(|r| cols[ka][r] * w[r] * cols[kc][r]).sum();
                h[(ia, ic)] += v;
                if kc <= ka {
                    t.add(ia, ic, v);
                }
            }
        }
    }
    (t, h)
}

#[test]
fn tree_factor_reconstructs_random_tree_matrices() {
    let mut rand = rng(0xD1B54A32D192ED03);
    let models: Vec<Model> = [(2, 2), (3, 3), (5, 3), (6, 8)]
        .iter()
        .map(|&(b, d)| synthetic_tree(b, d).unwrap())
        .chain(std::iter::once(default_manikin(1.6, 60.0).unwrap()))
        .collect();
    for m in &models {
        let n = m.nv;
        let (mut t, h) = random_tree_matrix(m, &mut rand);
        // The assembled pattern reads back as the dense matrix (the stored half and its mirror).
        for i in 0..n {
            for j in 0..n {
                assert!((t.get(i, j) - h[(i, j)]).abs() <= 1e-12 * (1.0 + h[(i, j)].abs()));
            }
        }
        t.factor().unwrap();
        let l = Mat::from_fn(n, n, |i, j| if j <= i { t.get(i, j) } else { 0.0 });
        let ltl = l.transpose() * &l;
        let err = (&ltl - &h).norm_max() / h.norm_max();
        // H x = b against faer's dense Cholesky.
        let b = Mat::from_fn(n, 1, |_, _| rand());
        let x_faer = h.llt(faer::Side::Lower).unwrap().solve(&b);
        let mut x = (0..n).map(|i| b[(i, 0)]).collect::<Vec<_>>();
        t.solve_in_place(&mut x);
        let x_ref: Vec<f64> = (0..n).map(|i| x_faer[(i, 0)]).collect();
        let e_solve = rel(&x, &x_ref);
        println!(
            "{} ({n} dof): |LᵀL - H|/|H| {err:.1e}, solve rel {e_solve:.1e}",
            m.name
        );
        assert!(err < 1e-13, "{}: LᵀL differs from H by {err:e}", m.name);
        assert!(e_solve < 1e-11, "{}: solve differs by {e_solve:e}", m.name);
        // `L b` against the dense L, and undone by `L x = y`.
        let lb = &l * &b;
        let mut y = (0..n).map(|i| b[(i, 0)]).collect::<Vec<_>>();
        t.mul_l_in_place(&mut y);
        let lb_ref: Vec<f64> = (0..n).map(|i| lb[(i, 0)]).collect();
        assert!(rel(&y, &lb_ref) < 1e-13, "{}: L b differs", m.name);
        t.solve_l_in_place(&mut y);
        let b_ref: Vec<f64> = (0..n).map(|i| b[(i, 0)]).collect();
        assert!(rel(&y, &b_ref) < 1e-11, "{}: L⁻¹ L b is not b", m.name);
    }
    // A matrix that is not positive definite is refused with the pivot's dof, not factored.
    let m = &models[0];
    let mut t = TreeLtl::new(m);
    for i in 0..m.nv {
        t.add(i, i, 1.0);
    }
    t.add(m.nv - 1, m.nv - 1, -2.0);
    assert_eq!(t.factor(), Err(m.nv - 1));
    let mut t = TreeLtl::new(m);
    t.add(0, 0, f64::NAN);
    assert!(t.factor().is_err());
}
