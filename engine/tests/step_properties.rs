//! Properties of the step that could fail: RKMK4's observed order, rotations staying on SO(3) over
//! 10^6 steps, bit-identical repeats, and the passivity of eq. 2 with its PD ports.

#![allow(clippy::unwrap_used)] // a failed unwrap in a test is a failed test

use engine::control::{joint_damping, Eq10Solver, JointDampingSpec, PointState, Target};
use engine::integrate::Rkmk4;
use engine::kinematics::{Kinematics, PointJacobian};
use engine::math::Vec6;
use engine::model::anthropometry::{default_manikin, standing_configuration};
use engine::model::{quat_at, JointKind, Model};
use engine::step::{Controller, StepConfig};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use sha2::{Digest, Sha256};
use testkit::figure;

fn manikin() -> (Model, Vec<f64>) {
    let m = default_manikin(1.75, 75.0).unwrap();
    let q = standing_configuration(&m, 1.75);
    (m, q)
}

/// Targets displaced from the start pose so that the flow is non-trivial.
fn displaced_targets(c: &Controller) -> Vec<Target> {
    (0..c.point_names().len())
        .map(|i| {
            let p = c.point_pose(i);
            let d = Vector3::new(0.15, -0.1 * i as f64, 0.05 * (i as f64 - 2.0));
            Target::hold(Isometry3::from_parts(
                Translation3::from(p.translation.vector + d),
                UnitQuaternion::from_euler_angles(0.4, -0.3 * i as f64, 0.2) * p.rotation,
            ))
        })
        .collect()
}

fn run_to(dt: f64, t_end: f64) -> Vec<f64> {
    let (m, q0) = manikin();
    let mut cfg = StepConfig::default_for(&m);
    cfg.dt = dt;
    cfg.q0 = Some(q0);
    cfg.gravity = Some(Vector3::new(0.0, 0.0, -9.81));
    let mut c = Controller::new(m, cfg).unwrap();
    let targets = displaced_targets(&c);
    let n = (t_end / dt).round() as usize;
    for _ in 0..n {
        c.step(&targets);
    }
    c.q().to_vec()
}

fn distance(model: &Model, a: &[f64], b: &[f64]) -> f64 {
    // Group distance: scalar differences and rotation angles between quaternions.
    let mut d2 = 0.0;
    for j in &model.joints {
        let i = j.q_index;
        match j.kind {
            JointKind::Fixed => {}
            JointKind::Spherical => d2 += (quat_at(a, i).inverse() * quat_at(b, i)).angle().powi(2),
            JointKind::Floating => {
                for k in 0..3 {
                    d2 += (a[i + k] - b[i + k]).powi(2);
                }
                d2 += (quat_at(a, i + 3).inverse() * quat_at(b, i + 3))
                    .angle()
                    .powi(2);
            }
            _ => d2 += (a[i] - b[i]).powi(2),
        }
    }
    d2.sqrt()
}

#[test]
fn rkmk4_has_order_four() {
    let (m, _) = manikin();
    let t_end = 0.064;
    let reference = run_to(0.000125, t_end);
    let steps = [0.008, 0.004, 0.002];
    let errors: Vec<f64> = steps
        .iter()
        .map(|&h| distance(&m, &run_to(h, t_end), &reference))
        .collect();
    for w in 0..steps.len() - 1 {
        let ratio = errors[w] / errors[w + 1];
        println!(
            "h = {:.4} s -> {:.4} s: error {:.3e} -> {:.3e}, ratio {:.2}, observed order {:.2}",
            steps[w],
            steps[w + 1],
            errors[w],
            errors[w + 1],
            ratio,
            ratio.log2()
        );
        assert!(
            (12.0..22.0).contains(&ratio),
            "halving the step divided the error by {ratio}, not about 16"
        );
    }
    // The docs quote the order from the two smallest steps (4 -> 2 ms).
    let last = steps.len() - 1;
    figure!(
        "integrate.rkmk4_order",
        format!("{:.2}", (errors[last - 1] / errors[last]).log2())
    );
}

#[test]
fn rotations_stay_orthonormal_and_exact_over_a_million_steps() {
    let (m, q0) = manikin();
    let mut q = q0.clone();
    let mut rk = Rkmk4::new(&m);
    // Constant velocity: body rates on spherical joints, world rate on the root, rates on scalars.
    let nu: Vec<f64> = (0..m.nv).map(|i| 0.5 + 0.37 * (i as f64).sin()).collect();
    let h = 1e-3;
    let steps = 1_000_000;
    for _ in 0..steps {
        rk.step(&m, &mut q, h, |_, _, _, out| out.copy_from_slice(&nu));
    }
    let t = h * steps as f64;
    let mut worst_orth = 0.0f64;
    let mut worst_exact = 0.0f64;
    for j in &m.joints {
        let (i, v) = (j.q_index, j.v_index);
        let (at, exact) = match j.kind {
            JointKind::Spherical => {
                let w = Vector3::new(nu[v], nu[v + 1], nu[v + 2]) * t;
                (i, quat_at(&q0, i) * engine::math::so3_exp(&w))
            }
            JointKind::Floating => {
                let w = Vector3::new(nu[v + 3], nu[v + 4], nu[v + 5]) * t;
                (i + 3, engine::math::so3_exp(&w) * quat_at(&q0, i + 3))
            }
            _ => continue,
        };
        let qq = nalgebra::Quaternion::new(q[at], q[at + 1], q[at + 2], q[at + 3]);
        let r = UnitQuaternion::new_unchecked(qq).to_rotation_matrix();
        let orth = (r.matrix().transpose() * r.matrix() - nalgebra::Matrix3::identity())
            .abs()
            .max();
        worst_orth = worst_orth.max(orth);
        worst_exact = worst_exact.max((quat_at(&q, at).inverse() * exact).angle());
    }
    println!(
        "after {steps} steps: |RᵀR - I| max {worst_orth:.2e}, angle to exact {worst_exact:.2e} rad"
    );
    figure!(
        "integrate.rotation_flow_err_rad",
        format!("{worst_exact:.1e} rad")
    );
    assert!(worst_orth < 1e-12);
    assert!(worst_exact < 1e-8);
}

fn output_hash(perturb: f64) -> String {
    let (m, q0) = manikin();
    let mut cfg = StepConfig::default_for(&m);
    cfg.q0 = Some(q0);
    cfg.gravity = Some(Vector3::new(0.0, 0.0, -9.81));
    let mut c = Controller::new(m, cfg).unwrap();
    let mut targets = displaced_targets(&c);
    targets[0].pose.translation.vector.x += perturb;
    let mut hasher = Sha256::new();
    for k in 0..2000 {
        targets[2].twist = Vec6::new(0.1, 0.0, 0.0, 0.0, 0.0, 0.2) * (k as f64 * 0.01).sin();
        let out = c.step(&targets);
        for p in &out.points {
            for x in p
                .wrench
                .iter()
                .chain(p.twist.iter())
                .chain([p.energy_j, p.power_w].iter())
            {
                hasher.update(x.to_le_bytes());
            }
        }
        for x in c.q() {
            hasher.update(x.to_le_bytes());
        }
    }
    format!("{:x}", hasher.finalize())
}

#[test]
fn same_inputs_give_bit_identical_outputs() {
    let a = output_hash(0.0);
    let b = output_hash(0.0);
    assert_eq!(a, b);
    assert_ne!(
        a,
        output_hash(1e-12),
        "the hash sees a 1e-12 m change of one target"
    );
}

/// The initial stored energy `Σ ½ eᵀKe` of the ports' springs (isotropic rotational stiffness:
/// the spring's exact potential).
fn stored(states: &[PointState], points: &[engine::control::ControlPoint]) -> f64 {
    states
        .iter()
        .zip(points)
        .map(|(s, p)| 0.5 * s.error.dot(&p.spec.stiffness.component_mul(&s.error)))
        .sum()
}

/// Eq. 2 with PD ports, under random bounded external wrenches at the links of the control points,
/// step by step: the ledger's balance (`engine::ledger`'s terms, RK-weighted over the four stages)
/// `supplied = Δstored + dissipated` closes to 1e-9 of the step's largest term, with supplied the
/// external wrenches' `W_ext·V` plus each point's `W·ξ_t`, stored each spring's `(Ke)·(ξ_t − V)` and
/// dissipated each damper's `(ξ_t − V)ᵀB_c(ξ_t − V)` and `νᵀB_aν`. And passivity: with nothing
/// injected, the energy the external wrenches supply never falls below minus the initial stored
/// energy `Σ ½ eᵀKe`.
#[test]
fn eq2_with_pd_ports_is_passive_under_random_wrenches() {
    let (m, q0) = manikin();
    let cfg = StepConfig::default_for(&m);
    let mut points: Vec<engine::control::ControlPoint> = cfg
        .control_points
        .iter()
        .map(|s| {
            let mut s = s.clone();
            // Isotropic rotational stiffness: ½ k |log(R_d Rᵀ)|² is then the spring's exact potential.
            s.stiffness = Vec6::new(
                s.stiffness[0],
                s.stiffness[1],
                s.stiffness[2],
                50.0,
                50.0,
                50.0,
            );
            let jacobian = PointJacobian::for_link(&m, m.link_index(&s.link).unwrap());
            engine::control::ControlPoint::new(s, jacobian, 0)
        })
        .collect();
    let np = points.len();
    let mut ext_jacs: Vec<PointJacobian> = points
        .iter()
        .map(|p| PointJacobian::for_link(&m, p.jacobian.link))
        .collect();
    let b_a = joint_damping(&m, &JointDampingSpec::default());
    let mut solver = Eq10Solver::new(&m, b_a.clone(), None);
    let mut kin = Kinematics::new(&m);
    let mut rk = Rkmk4::new(&m);
    let mut seed = 0x2545F4914F6CDD1Du64;
    let mut rand = move || {
        seed ^= seed << 13;
        seed ^= seed >> 7;
        seed ^= seed << 17;
        (seed >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
    };
    for trial in 0..8 {
        let mut q = q0.clone();
        kin.forward(&m, &q);
        let targets: Vec<Target> = points
            .iter()
            .map(|p| {
                let pose = kin.link_poses[p.jacobian.link] * p.spec.offset;
                let d = Vector3::new(rand(), rand(), rand()) * 0.1;
                Target::hold(Isometry3::from_parts(
                    Translation3::from(pose.translation.vector + d),
                    UnitQuaternion::from_scaled_axis(Vector3::new(rand(), rand(), rand()) * 0.3)
                        * pose.rotation,
                ))
            })
            .collect();
        let mut stage_states = vec![vec![PointState::default(); np]; 4];
        let mut supplied = 0.0;
        let mut h0 = None;
        let mut worst: f64 = f64::INFINITY;
        let mut worst_residual: f64 = 0.0;
        let mut wrenches = vec![Vec6::zeros(); np];
        let mut stage_power = [0.0; 4];
        // Per stage: [external supplied, points' supplied, springs, dampers, B_a] (W).
        let mut terms = [[0.0f64; 5]; 4];
        let mut tau = vec![0.0; m.nv];
        for k in 0..3000 {
            if k % 50 == 0 {
                for w in wrenches.iter_mut() {
                    *w = Vec6::new(
                        rand() * 80.0,
                        rand() * 80.0,
                        rand() * 80.0,
                        rand() * 8.0,
                        rand() * 8.0,
                        rand() * 8.0,
                    );
                }
            }
            rk.step(&m, &mut q, 1e-3, |qs, t, s, nu| {
                kin.forward(&m, qs);
                tau.fill(0.0);
                for (jac, w) in ext_jacs.iter_mut().zip(&wrenches) {
                    let p = kin.link_poses[jac.link].translation.vector;
                    kin.point_jacobian(&m, &p, jac);
                    jac.add_transpose_times(w, &mut tau);
                }
                solver
                    .solve(
                        &m,
                        &kin,
                        &mut points,
                        &targets,
                        t,
                        &mut stage_states[s],
                        Some(&tau),
                        nu,
                    )
                    .unwrap();
                stage_power[s] = ext_jacs
                    .iter()
                    .zip(&wrenches)
                    .map(|(j, w)| w.dot(&j.twist(nu)))
                    .sum();
                let mut t = [stage_power[s], 0.0, 0.0, 0.0, 0.0];
                for ((cp, tg), st) in points.iter().zip(&targets).zip(&stage_states[s]) {
                    let ke = (cp.spec.stiffness * tg.weight).component_mul(&st.error);
                    let d = tg.twist - st.twist;
                    t[1] += st.wrench.dot(&tg.twist);
                    t[2] += ke.dot(&d);
                    t[3] += d.dot(&(cp.spec.coupling_damping * tg.weight).component_mul(&d));
                }
                t[4] = nu.iter().zip(&b_a).map(|(v, b)| b * v * v).sum();
                terms[s] = t;
            });
            if k == 0 {
                h0 = Some(stored(&stage_states[0], &points));
            }
            // This step's energies, RK-weighted: the ledger's balance, per step.
            let mut e = [0.0f64; 5];
            for (s, t) in terms.iter().enumerate() {
                let wgt = 1e-3 * [1.0, 2.0, 2.0, 1.0][s] / 6.0;
                for (ei, ti) in e.iter_mut().zip(t) {
                    *ei += wgt * ti;
                }
            }
            let [ext, sup, spring, damper, ba] = e;
            let largest = e.iter().fold(0.0f64, |a, x| a.max(x.abs()));
            let residual = (ext + sup) - spring - (damper + ba);
            assert!(
                residual.abs() <= 1e-9 * largest,
                "trial {trial} step {k}: residual {residual:e} J of largest term {largest:e} J \
                 (supplied {ext:e} + {sup:e}, Δstored {spring:e}, dissipated {damper:e} + {ba:e})"
            );
            worst_residual = worst_residual.max(residual.abs() / largest);
            supplied += ext;
            worst = worst.min(supplied);
        }
        let h0 = h0.unwrap();
        println!(
            "trial {trial}: initial stored energy {h0:.4} J, lowest supplied energy {worst:.4} J, worst step residual {worst_residual:.1e} of the largest term"
        );
        assert!(h0 > 0.0);
        assert!(
            worst >= -h0 - 1e-6,
            "trial {trial}: supplied {worst} J below -H(0) = {}",
            -h0
        );
    }
}

/// Without a constraint stage, a point held off its target beyond the default thresholds for
/// their number of steps is reported out of reach, not before, and recovers when the target
/// comes back.
#[test]
fn an_unreachable_target_is_reported_out_of_reach_after_the_set_time() {
    use engine::step::{Feasibility, DEFAULT_INFEASIBILITY};
    let (model, q0) = manikin();
    let mut config = StepConfig::default_for(&model);
    config.q0 = Some(q0);
    // A soft hand (a twentieth of its gains), so that it does not drag the others off theirs.
    for p in config
        .control_points
        .iter_mut()
        .filter(|p| p.name == "left_hand")
    {
        p.stiffness *= 0.05;
        p.coupling_damping *= 0.05;
    }
    let mut c = Controller::new(model, config).unwrap();
    assert!(c.config().constraints.is_none());
    let hand = c
        .point_names()
        .iter()
        .position(|n| n == "left_hand")
        .unwrap();
    let held: Vec<Target> = (0..c.point_names().len())
        .map(|i| Target::hold(c.point_pose(i)))
        .collect();
    let mut far = held.clone();
    far[hand].pose.translation.vector.y += 1.2;
    let after = DEFAULT_INFEASIBILITY.2 as usize;
    let mut first_flagged = None;
    for k in 0..3 * after {
        let f = c.step(&far).points[hand].feasibility;
        if f != Feasibility::Feasible && first_flagged.is_none() {
            first_flagged = Some(k);
            assert_eq!(f, Feasibility::OutOfReach);
        }
    }
    let k = first_flagged.expect("never flagged");
    // The error crosses 3 cm within a few steps, then `after` steps must pass.
    assert!(k + 1 >= after && k < after + 50, "flagged at step {k}");
    for (i, p) in c.outputs().points.iter().enumerate() {
        eprintln!(
            "{}: error {:.4} m {:.4} rad",
            c.point_names()[i],
            p.error_m,
            p.error_rad
        );
    }
    for (i, p) in c.outputs().points.iter().enumerate() {
        if i != hand {
            assert_eq!(p.feasibility, Feasibility::Feasible, "point {i}");
        }
    }
    for _ in 0..2000 {
        c.step(&held);
    }
    assert_eq!(c.outputs().points[hand].feasibility, Feasibility::Feasible);
}
