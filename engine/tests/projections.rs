//! The paper's claims about projections (§II-B), as tests that could fail.
//! - Eq. 3-8: prioritised tasks with eq. 7's construction (J₂ = J₁, W₁ = -W₂/2; the printed
//!   `W₁ = W₂/2` is a sign typo) supply negative energy without bound, linearly in time.
//! - Eq. 14 as printed, `Π₁ᵀ = I - (J₁B⁻¹)ᵀ(J₁B⁻¹)^{+T}`, is `I - A⁺A` with `A = J₁B⁻¹` (checked
//!   against an SVD pseudo-inverse), the orthogonal projector onto ker(J₁B⁻¹): exact priority,
//!   `J₁B⁻¹Π₁ᵀ = 0`, which the Moore-Penrose `I - J₁⁺J₁` (this crate's "eq. 14" before) does not give.
//! - `B⁻¹Π₁ᵀ` is indefinite for an anisotropic B (a 2x2 counterexample and the manikin's B), so with
//!   eq. 14 as printed the projected potential gains energy while no port moves; the B⁻¹-weighted
//!   projector makes `B⁻¹Π₁ᵀ` positive semi-definite for any SPD B, and the potential only loses.
//! - Neither is passive at a port outside J₁: driving the first-priority point and a second port
//!   with periodic wrenches, the weighted projector gives energy back without bound, cycle after
//!   cycle, past the potential's initial energy; eq. 14 as printed does so only far below 0.1 rad/s.

#![allow(clippy::unwrap_used)] // a failed unwrap in a test is a failed test

mod oracle;

use engine::control::{joint_damping, JointDampingSpec};
use engine::integrate::Rkmk4;
use engine::kinematics::{Kinematics, PointJacobian};
use engine::model::anthropometry::{default_manikin, standing_configuration};
use engine::model::{JointKind, Model};
use faer::linalg::solvers::Solve;
use faer::Mat;
use nalgebra::Vector3;
use oracle::projections::{
    b_inv_times, min_symmetric_eigen, null_space_projector, prioritized_velocity, stack, Projector,
};
use testkit::figure;

fn manikin() -> (Model, Vec<f64>, Mat<f64>) {
    let m = default_manikin(1.75, 75.0).unwrap();
    let q = standing_configuration(&m, 1.75);
    let b = joint_damping(&m, &JointDampingSpec::default());
    let bm = Mat::from_fn(m.nv, m.nv, |i, j| if i == j { b[i] } else { 0.0 });
    (m, q, bm)
}

fn jacobian_of(m: &Model, kin: &Kinematics, link: &str) -> PointJacobian {
    let l = m.link_index(link).unwrap();
    let mut j = PointJacobian::for_link(m, l);
    kin.point_jacobian(m, &kin.link_poses[l].translation.vector, &mut j);
    j
}

/// The largest entry of `a - b` in absolute value.
fn max_diff(a: &Mat<f64>, b: &Mat<f64>) -> f64 {
    let mut d = 0.0f64;
    for i in 0..a.nrows() {
        for j in 0..a.ncols() {
            d = d.max((a[(i, j)] - b[(i, j)]).abs());
        }
    }
    d
}

#[test]
fn eq3_to_8_prioritized_tasks_supply_negative_energy_without_bound() {
    let (m, mut q, b) = manikin();
    let mut kin = Kinematics::new(&m);
    let mut rk = Rkmk4::new(&m);
    // Translational task at the right hand; W₂ constant, W₁ = -W₂/2 (eq. 7 with J₂ = J₁).
    let w2 = Mat::from_fn(3, 1, |i, _| [0.0, 10.0, 20.0][i]);
    let w1 = &w2 * faer::Scale(-0.5);
    let b_root_max = (0..3).map(|i| b[(i, i)]).fold(0.0, f64::max);
    // A = J B⁻¹ Jᵀ ≥ I / b_root (the root's translation moves the hand one to one), so the supplied
    // power W₁·V₁ + W₂·V₂ = -W₁ᵀ A W₁ stays below -|W₁|² / b_root.
    let w1_norm: f64 = w1.norm_l2();
    let rate_bound = -(w1_norm * w1_norm) / b_root_max;
    let (h, steps) = (1e-3, 4000);
    let mut supplied = 0.0;
    let mut log = vec![];
    for k in 0..steps {
        let mut power = 0.0;
        rk.step(&m, &mut q, h, |qs, _, s, nu| {
            kin.forward(&m, qs);
            let jac = jacobian_of(&m, &kin, "right_hand");
            let j6 = stack(&[&jac], m.nv);
            let j1 = j6.subrows(0, 3).to_owned();
            let v = prioritized_velocity(
                b.as_ref(),
                j1.as_ref(),
                w1.as_ref(),
                j1.as_ref(),
                w2.as_ref(),
                Projector::Weighted,
            );
            for i in 0..m.nv {
                nu[i] = v[(i, 0)];
            }
            if s == 0 {
                let vel = &j1 * &v;
                power = (w1.transpose() * &vel)[(0, 0)] + (w2.transpose() * &vel)[(0, 0)];
            }
        });
        supplied += power * h;
        if (k + 1) % 1000 == 0 {
            log.push(((k + 1) as f64 * h, supplied));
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
    let (t_end, e_end) = *log.last().unwrap();
    assert_eq!(t_end.round(), 4.0);
    figure!("claims.eq7_supplied_4s_j", format!("{e_end:.2} J"));
    // Linear in time: each second removes about as much as the first.
    let first = log[0].1;
    for w in log.windows(2) {
        let d = w[1].1 - w[0].1;
        assert!(
            d < 0.0 && (d / first - 1.0).abs() < 0.5,
            "per-second energy {d} vs first second {first}"
        );
    }
    // So any bound is crossed: -E grows like |rate| t.
    let bound = -1.0;
    let t_cross = bound / rate_bound;
    println!("the supplied energy falls below {bound} J after at most {t_cross:.1} s");
}

#[test]
fn eq14_as_printed_is_the_orthogonal_projector_onto_ker_j1_b_inv() {
    let (m, q, b) = manikin();
    let mut kin = Kinematics::new(&m);
    kin.forward(&m, &q);
    let j = stack(&[&jacobian_of(&m, &kin, "right_hand")], m.nv);
    let eye = Mat::<f64>::identity(m.nv, m.nv);
    // The formula as printed, with A⁺ from an SVD: Π₁ᵀ = I - (J₁B⁻¹)ᵀ(J₁B⁻¹)^{+T}.
    let a = b_inv_times(b.as_ref(), j.transpose())
        .transpose()
        .to_owned();
    let a_pinv = a.svd().unwrap().pseudoinverse();
    let printed = &eye - a.transpose() * a_pinv.transpose();
    let p = null_space_projector(j.as_ref(), b.as_ref(), Projector::PaperEq14);
    let d_printed = max_diff(&p.transpose().to_owned(), &printed);
    let d_sym = max_diff(&p, &p.transpose().to_owned());
    let d_idem = max_diff(&(&p * &p), &p);
    println!(
        "eq. 14 as printed vs I - A⁺A: {d_printed:.1e}; symmetric to {d_sym:.1e}; idempotent to {d_idem:.1e}"
    );
    assert!(d_printed < 1e-10 && d_sym < 1e-12 && d_idem < 1e-10);
    // Priority: the velocity B⁻¹Π₁ᵀΓ of the internal torque does not reach the first-priority point
    // (J₁B⁻¹Π₁ᵀ = 0) with eq. 14 or the weighted projector; with Moore-Penrose it does.
    let mut q_off = q.clone();
    for jt in &m.joints {
        if jt.kind.is_scalar() {
            q_off[jt.q_index] += 0.3;
        }
    }
    let gamma = internal_force(&m, &q_off, &q, 20.0);
    let norm = |x: &Mat<f64>| x.norm_l2();
    let jb = &j * b_inv_times(b.as_ref(), eye.as_ref());
    for (kind, leaks) in [
        (Projector::MoorePenrose, true),
        (Projector::PaperEq14, false),
        (Projector::Weighted, false),
    ] {
        let pt = null_space_projector(j.as_ref(), b.as_ref(), kind)
            .transpose()
            .to_owned();
        let leak = norm(&(&jb * &pt)) / norm(&jb);
        match kind {
            Projector::PaperEq14 => figure!("claims.eq14_leak", format!("{leak:.0e}")),
            Projector::MoorePenrose => figure!("claims.moore_penrose_leak", format!("{leak:.2}")),
            _ => {}
        }
        let v_hand = norm(&(&jb * &pt * &gamma));
        let v_free = norm(&(&jb * &gamma));
        println!(
            "{kind:?}: |J₁B⁻¹Π₁ᵀ| / |J₁B⁻¹| = {leak:.1e}; the hand's twist under the internal torque of a \
             0.3 rad offset: {v_hand:.2e} (unprojected {v_free:.2e})"
        );
        if leaks {
            assert!(
                leak > 0.1,
                "{kind:?}: expected the internal torque to move the hand"
            );
        } else {
            assert!(
                leak < 1e-12,
                "{kind:?}: the internal torque moves the hand: {leak:e}"
            );
        }
    }
}

#[test]
fn eq14_b_inv_pi_is_indefinite_for_anisotropic_damping() {
    // The 2x2 counterexample: B = diag(1, 100), J₁ = [1, -100], so A = J₁B⁻¹ = [1, -1] and eq. 14
    // gives Π₁ᵀ = ½[[1, 1], [1, 1]], B⁻¹Π₁ᵀ = ½[[1, 1], [0.01, 0.01]]: not symmetric, and its
    // symmetric part has the eigenvalue (0.505 - √0.50005)/2 = -0.10107; x = (1, -2) gives
    // xᵀB⁻¹Π₁ᵀx = -0.49.
    let b = Mat::from_fn(2, 2, |i, j| [[1.0, 0.0], [0.0, 100.0]][i][j]);
    let j = Mat::from_fn(1, 2, |_, c| [1.0, -100.0][c]);
    let x = Mat::from_fn(2, 1, |r, _| [1.0, -2.0][r]);
    let quad = |m: &Mat<f64>| (x.transpose() * m * &x)[(0, 0)];
    let p = null_space_projector(j.as_ref(), b.as_ref(), Projector::PaperEq14);
    let half = Mat::from_fn(2, 2, |_, _| 0.5);
    assert!(max_diff(&p.transpose().to_owned(), &half) < 1e-15);
    let bp = b_inv_times(b.as_ref(), p.transpose());
    let (lam, _) = min_symmetric_eigen(bp.as_ref());
    let lam_exact = (0.505 - 0.50005f64.sqrt()) / 2.0;
    println!(
        "2x2, eq. 14: B⁻¹Π₁ᵀ = [[{:.3}, {:.3}], [{:.3}, {:.3}]], min eig of its symmetric part {lam:.5} \
         (exact {lam_exact:.5}), xᵀB⁻¹Π₁ᵀx = {:.4} at x = (1, -2)",
        bp[(0, 0)],
        bp[(0, 1)],
        bp[(1, 0)],
        bp[(1, 1)],
        quad(&bp)
    );
    assert!((lam - lam_exact).abs() < 1e-12 && (quad(&bp) + 0.49).abs() < 1e-12);
    // The old Moore-Penrose operator is indefinite there too, barely: B⁻¹Π₁ᵀ = [[10⁴, 100], [1, 0.01]]
    // / 10001, whose symmetric part has the determinant (100 - 50.5²) / 10001² < 0. The weighted one
    // is (1/101)[[100, 1], [1, 0.01]]: symmetric, eigenvalues 0 and 100.01/101.
    let p_mp = null_space_projector(j.as_ref(), b.as_ref(), Projector::MoorePenrose);
    let (lam_mp, _) = min_symmetric_eigen(b_inv_times(b.as_ref(), p_mp.transpose()).as_ref());
    let p_w = null_space_projector(j.as_ref(), b.as_ref(), Projector::Weighted);
    let bp_w = b_inv_times(b.as_ref(), p_w.transpose());
    let (lam_w, _) = min_symmetric_eigen(bp_w.as_ref());
    println!("2x2: min eig, Moore-Penrose {lam_mp:.3e}, weighted {lam_w:.1e}");
    assert!(lam_mp < -2e-5);
    assert!(lam_w.abs() < 1e-12 && (bp_w[(0, 1)] - 1.0 / 101.0).abs() < 1e-15);

    let (m, q, b) = manikin();
    let mut kin = Kinematics::new(&m);
    kin.forward(&m, &q);
    let j = stack(&[&jacobian_of(&m, &kin, "right_hand")], m.nv);
    // Isotropic B: the three projectors coincide and B⁻¹Π₁ᵀ = Π₁/b is symmetric PSD.
    let iso = Mat::<f64>::identity(m.nv, m.nv) * faer::Scale(3.0);
    let p_iso = null_space_projector(j.as_ref(), iso.as_ref(), Projector::PaperEq14);
    for kind in [Projector::MoorePenrose, Projector::Weighted] {
        let other = null_space_projector(j.as_ref(), iso.as_ref(), kind);
        assert!(max_diff(&p_iso, &other) < 1e-12, "{kind:?}");
    }
    let (lam_iso, _) = min_symmetric_eigen(b_inv_times(iso.as_ref(), p_iso.transpose()).as_ref());
    println!("manikin, isotropic B: min eig of sym(B⁻¹Π₁ᵀ) = {lam_iso:.1e}");
    assert!(lam_iso > -1e-12);
    // The manikin's anisotropic B (0.1 to 751): counterexamples for eq. 14 and Moore-Penrose, also
    // among torques with no floating-root component (what the rest posture's Γ can be).
    let joints = joint_dofs(&m);
    for kind in [Projector::PaperEq14, Projector::MoorePenrose] {
        let p = null_space_projector(j.as_ref(), b.as_ref(), kind);
        let bp = b_inv_times(b.as_ref(), p.transpose());
        let (lam, x) = min_symmetric_eigen(bp.as_ref());
        let xm = Mat::from_fn(m.nv, 1, |i, _| x[i]);
        let quad = (xm.transpose() * &bp * &xm)[(0, 0)];
        let sub = Mat::from_fn(joints.len(), joints.len(), |r, c| {
            bp[(joints[r], joints[c])]
        });
        let (lam_joints, _) = min_symmetric_eigen(sub.as_ref());
        println!(
            "manikin, {kind:?}: min eig {lam:.3e} (counterexample xᵀB⁻¹Π₁ᵀx = {quad:.3}), over the \
             joints' torques {lam_joints:.3e}"
        );
        if kind == Projector::PaperEq14 {
            figure!("claims.eq14_manikin_min_eig", format!("{lam:.3}"));
        }
        assert!(
            quad < -1e-2 && lam_joints < -1e-2,
            "{kind:?}: expected a counterexample"
        );
    }
    // The weighted projector: B⁻¹Π₁ᵀ = B^{-1/2}(I - P)B^{-1/2} with P the orthogonal projector onto
    // the range of B^{-1/2}J₁ᵀ, so PSD for the manikin's B and for random full SPD matrices.
    let p = null_space_projector(j.as_ref(), b.as_ref(), Projector::Weighted);
    let (lam_w, _) = min_symmetric_eigen(b_inv_times(b.as_ref(), p.transpose()).as_ref());
    println!("manikin, weighted: min eig {lam_w:.1e}");
    assert!(lam_w > -1e-9);
    let mut seed = 7u64;
    let mut rand = move || {
        seed = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (seed >> 11) as f64 / (1u64 << 53) as f64 - 0.5
    };
    for _ in 0..20 {
        let g = Mat::from_fn(m.nv, m.nv, |_, _| rand());
        let spd = &g * g.transpose() + Mat::<f64>::identity(m.nv, m.nv) * faer::Scale(0.01);
        let p = null_space_projector(j.as_ref(), spd.as_ref(), Projector::Weighted);
        let (lam, _) = min_symmetric_eigen(b_inv_times(spd.as_ref(), p.transpose()).as_ref());
        let scale = spd.norm_l2();
        assert!(
            lam > -1e-9 * scale.max(1.0),
            "weighted projector not PSD for a random SPD B: {lam}"
        );
    }
}

/// The velocity dofs of the joints (all but the floating root's six), where the rest-posture
/// potential acts.
fn joint_dofs(m: &Model) -> Vec<usize> {
    let mut root = vec![false; m.nv];
    for jt in &m.joints {
        if matches!(jt.kind, JointKind::Floating) {
            for flag in root.iter_mut().skip(jt.v_index).take(6) {
                *flag = true;
            }
        }
    }
    (0..m.nv).filter(|&i| !root[i]).collect()
}

/// The internal rest-posture potential Γ = -k (q - q_rest) on the scalar joints and the spherical
/// joints (by their rotation vector).
fn internal_force(m: &Model, q: &[f64], q_rest: &[f64], k: f64) -> Mat<f64> {
    let mut g = Mat::zeros(m.nv, 1);
    for j in &m.joints {
        let (qi, vi) = (j.q_index, j.v_index);
        match j.kind {
            JointKind::Spherical => {
                let r = engine::model::quat_at(q, qi);
                let r0 = engine::model::quat_at(q_rest, qi);
                let e = engine::math::so3_log(&(r0.inverse() * r));
                for a in 0..3 {
                    g[(vi + a, 0)] = -k * e[a];
                }
            }
            JointKind::Revolute { .. }
            | JointKind::Continuous { .. }
            | JointKind::Prismatic { .. } => g[(vi, 0)] = -k * (q[qi] - q_rest[qi]),
            _ => {}
        }
    }
    g
}

/// `U = ½ k |q ⊖ q_rest|² = |Γ|² / 2k`.
fn potential(m: &Model, q: &[f64], q_rest: &[f64], k: f64) -> f64 {
    internal_force(m, q, q_rest, k).squared_norm_l2() / (2.0 * k)
}

/// The manikin's `q' = B⁻¹(Σ JᵢᵀWᵢ + Π₁ᵀΓ)` by explicit Euler, Π₁ from the first port's Jacobian
/// (`None`: no projection, Π₁ = I), the rest-posture potential of stiffness 20 about the standing
/// configuration, from `q0`. `wrench(t)` gives the ports' stacked wrenches; `each(t, q, supplied)`
/// sees every step, with the energy supplied at the ports so far.
fn simulate(
    ports: &[&str],
    projector: Option<Projector>,
    q0: &[f64],
    h: f64,
    steps: usize,
    wrench: impl Fn(f64) -> Mat<f64>,
    mut each: impl FnMut(f64, &Kinematics, &[f64], f64),
) {
    let (m, q_rest, b) = manikin();
    let mut q = q0.to_vec();
    let mut next = q.clone();
    let mut kin = Kinematics::new(&m);
    let mut supplied = 0.0;
    for k in 0..steps {
        let t = k as f64 * h;
        kin.forward(&m, &q);
        each(t, &kin, &q, supplied);
        let jacs: Vec<PointJacobian> = ports.iter().map(|p| jacobian_of(&m, &kin, p)).collect();
        let j = stack(&jacs.iter().collect::<Vec<_>>(), m.nv);
        let gamma = internal_force(&m, &q, &q_rest, 20.0);
        let w = wrench(t);
        let mut tau = match projector {
            Some(kind) => {
                let j1 = stack(&[&jacs[0]], m.nv);
                null_space_projector(j1.as_ref(), b.as_ref(), kind).transpose() * &gamma
            }
            None => gamma,
        };
        tau += j.transpose() * &w;
        let nu = b_inv_times(b.as_ref(), tau.as_ref());
        supplied += h * (w.transpose() * (&j * &nu))[(0, 0)];
        let dv: Vec<f64> = (0..m.nv).map(|i| nu[(i, 0)] * h).collect();
        engine::integrate::retract(&m, &q, &dv, &mut next);
        q.copy_from_slice(&next);
    }
    kin.forward(&m, &q);
    each(steps as f64 * h, &kin, &q, supplied);
}

/// With no wrench at any port, the hand (the first-priority point) stays where it is under either
/// eq. 14 or the weighted projector. Started where the rest-posture torque Γ lies along the
/// joint-torque counterexample of `eq14_b_inv_pi_is_indefinite_for_anisotropic_damping`
/// (`ΓᵀB⁻¹Π₁ᵀΓ < 0`), eq. 14 as printed makes the potential gain energy with no energy supplied:
/// it climbs to a posture farther from rest. The weighted projector only ever loses energy.
#[test]
fn eq14_as_printed_gains_energy_with_no_port_moving() {
    let (m, q_rest, b) = manikin();
    let mut kin = Kinematics::new(&m);
    kin.forward(&m, &q_rest);
    let j = stack(&[&jacobian_of(&m, &kin, "right_hand")], m.nv);
    let joints = joint_dofs(&m);
    let p = null_space_projector(j.as_ref(), b.as_ref(), Projector::PaperEq14);
    let bp = b_inv_times(b.as_ref(), p.transpose());
    let sub = Mat::from_fn(joints.len(), joints.len(), |r, c| {
        bp[(joints[r], joints[c])]
    });
    let (_, x) = min_symmetric_eigen(sub.as_ref());
    // q0 with Γ(q0) = 4x (|x| = 1), so U(q0) = 16 / (2·20) = 0.4 J.
    let k = 20.0;
    let mut gamma0 = vec![0.0; m.nv];
    for (r, &i) in joints.iter().enumerate() {
        gamma0[i] = 4.0 * x[r];
    }
    let mut q0 = q_rest.clone();
    for jt in &m.joints {
        let (qi, vi) = (jt.q_index, jt.v_index);
        match jt.kind {
            JointKind::Spherical => {
                let e = -Vector3::new(gamma0[vi], gamma0[vi + 1], gamma0[vi + 2]) / k;
                let r = engine::model::quat_at(&q_rest, qi) * engine::math::so3_exp(&e);
                q0[qi..qi + 4].copy_from_slice(&[r.w, r.i, r.j, r.k]);
            }
            _ if jt.kind.is_scalar() => q0[qi] = q_rest[qi] - gamma0[vi] / k,
            _ => {}
        }
    }
    let u0 = potential(&m, &q0, &q_rest, k);
    assert!((u0 - 0.4).abs() < 1e-12, "U(q0) = {u0}");
    let hand = m.link_index("right_hand").unwrap();
    let run = |kind: Projector| {
        let (mut u_max, mut rises, mut u_prev, mut u_end, mut moved) =
            (0.0f64, 0.0, u0, 0.0, 0.0f64);
        let mut x0 = None;
        simulate(
            &["right_hand"],
            Some(kind),
            &q0,
            1e-3,
            3000,
            |_| Mat::zeros(6, 1),
            |_, kin, q, supplied| {
                assert_eq!(supplied, 0.0);
                let x = kin.link_poses[hand].translation.vector;
                moved = moved.max((x - *x0.get_or_insert(x)).norm());
                let u = potential(&m, q, &q_rest, k);
                rises += (u - u_prev).max(0.0);
                u_max = u_max.max(u);
                u_prev = u;
                u_end = u;
            },
        );
        println!(
            "{kind:?}, no port wrench: U {u0:.3} J -> {u_end:.3} J in 3 s (highest {u_max:.3} J, sum of \
             the rises {rises:.2e} J); the hand moves {moved:.1e} m"
        );
        (u_max, rises, u_end, moved)
    };
    let (u_max, rises, u_end, moved) = run(Projector::PaperEq14);
    figure!("claims.eq14_potential_end_j", format!("{u_end:.2} J"));
    assert!(moved < 1e-4, "eq. 14 moved the hand by {moved} m");
    assert!(
        u_max > 1.5 * u0 && rises > 0.5 * u0,
        "eq. 14: expected the potential to gain energy, highest {u_max} J from {u0} J"
    );
    let (u_max, rises, u_end, moved) = run(Projector::Weighted);
    figure!("claims.weighted_potential_end_j", format!("{u_end:.2} J"));
    assert!(
        moved < 1e-4,
        "the weighted projector moved the hand by {moved} m"
    );
    assert!(
        u_max <= u0 && rises < 1e-12 && u_end < 0.5 * u0,
        "weighted: the potential gained {rises} J (highest {u_max} J from {u0} J)"
    );
}

/// The port map of the projected potential linearised at the standing configuration: with
/// `F = B⁻¹Π₁ᵀK` (K = 20 on the joints' dofs, 0 on the root's), the ports `J` see the mobility
/// `G(jω) = J jω(jωI + F)⁻¹B⁻¹Jᵀ`. Returns the smallest eigenvalue λ of its Hermitian part and its
/// eigenvector `w = (re, im)`: the wrenches `W(t) = a Re(w e^{jωt})` draw `-½λa²` W on average from
/// the ports in the periodic steady state. A passive port map has λ ≥ 0 at every ω.
fn port_map_min_eig(ports: &[&str], projector: Option<Projector>, omega: f64) -> (f64, Vec<f64>) {
    let (m, q, b) = manikin();
    let mut kin = Kinematics::new(&m);
    kin.forward(&m, &q);
    let jacs: Vec<PointJacobian> = ports.iter().map(|p| jacobian_of(&m, &kin, p)).collect();
    let j = stack(&jacs.iter().collect::<Vec<_>>(), m.nv);
    let (n, p) = (m.nv, j.nrows());
    let mut kmat = Mat::zeros(n, n);
    for i in joint_dofs(&m) {
        kmat[(i, i)] = 20.0;
    }
    let pt = match projector {
        Some(kind) => null_space_projector(stack(&[&jacs[0]], n).as_ref(), b.as_ref(), kind)
            .transpose()
            .to_owned(),
        None => Mat::<f64>::identity(n, n),
    };
    let f = b_inv_times(b.as_ref(), (&pt * &kmat).as_ref());
    // (jωI + F)(x_re + j x_im) = B⁻¹Jᵀ as a real system of twice the size.
    let big = Mat::from_fn(2 * n, 2 * n, |r, c| {
        let (ri, ci) = (r % n, c % n);
        let diag = if ri == ci { omega } else { 0.0 };
        match (r < n, c < n) {
            (true, true) | (false, false) => f[(ri, ci)],
            (true, false) => -diag,
            (false, true) => diag,
        }
    });
    let rhs0 = b_inv_times(b.as_ref(), j.transpose());
    let rhs = Mat::from_fn(2 * n, p, |r, c| if r < n { rhs0[(r, c)] } else { 0.0 });
    let x = big.partial_piv_lu().solve(&rhs);
    // G = J jω x: real part -ω J x_im, imaginary part ω J x_re.
    let g_re = &j * x.subrows(n, n) * faer::Scale(-omega);
    let g_im = &j * x.subrows(0, n) * faer::Scale(omega);
    // The Hermitian part H = (G + Gᴴ)/2 as the real symmetric [[Re H, -Im H], [Im H, Re H]].
    let h = Mat::from_fn(2 * p, 2 * p, |r, c| {
        let (ri, ci) = (r % p, c % p);
        let re = 0.5 * (g_re[(ri, ci)] + g_re[(ci, ri)]);
        let im = 0.5 * (g_im[(ri, ci)] - g_im[(ci, ri)]);
        match (r < p, c < p) {
            (true, true) | (false, false) => re,
            (true, false) => -im,
            (false, true) => im,
        }
    });
    min_symmetric_eigen(h.as_ref())
}

/// Entry `i` of the stacked port wrenches `a Re(w e^{jωt})` at `t`, from the eigenvector
/// `w = (re, im)` of [`port_map_min_eig`].
fn periodic(w: &[f64], omega: f64, a: f64, t: f64, i: usize) -> f64 {
    let (c, s) = ((omega * t).cos(), (omega * t).sin());
    a * (w[i] * c - w[w.len() / 2 + i] * s)
}

/// The standing posture 0.02 rad from rest on every scalar joint, so the rest potential has
/// energy to give back.
fn off_rest(m: &Model, q_rest: &[f64]) -> Vec<f64> {
    let mut q0 = q_rest.to_vec();
    for jt in &m.joints {
        if jt.kind.is_scalar() {
            q0[jt.q_index] += 0.02;
        }
    }
    q0
}

/// Eq. 12-14 with two ports: the right hand (J₁, which defines Π₁) and the left hand (outside J₁).
/// The port map linearised at the standing configuration is positive real (passive) without the
/// projection, and with eq. 14 as printed from 0.1 to 10 rad/s; with the weighted projector it is
/// not (and eq. 14's is not either far below, at 0.01 rad/s). Driven by the weighted projector's
/// worst wrenches at 1 rad/s (found from the linearisation), the manikin gives energy back at the
/// ports cycle after cycle, at the predicted rate: the supplied energy falls linearly, past minus
/// the potential's initial energy, so no storage bounds it. The same wrenches with eq. 14 as
/// printed, or without projection, supply energy (never below -U(0)).
#[test]
fn eq12_14_projected_potential_is_not_passive_at_a_second_port() {
    let ports = ["right_hand", "left_hand"];
    let omegas = [0.1, 0.2, 0.5, 1.0, 2.0, 5.0, 10.0];
    for projector in [None, Some(Projector::PaperEq14), Some(Projector::Weighted)] {
        let lams: Vec<f64> = omegas
            .iter()
            .map(|&w| port_map_min_eig(&ports, projector, w).0)
            .collect();
        let lam = lams.iter().cloned().fold(f64::MAX, f64::min);
        let (lam_slow, _) = port_map_min_eig(&ports, projector, 0.01);
        println!(
            "{projector:?}: smallest eigenvalue of the port map's Hermitian part, m/(N·s), at {:?} \
             rad/s: {:?}; at 0.01 rad/s {lam_slow:.3e}",
            omegas,
            lams.iter().map(|l| format!("{l:.2e}")).collect::<Vec<_>>()
        );
        match projector {
            Some(Projector::Weighted) => assert!(lam < -0.1, "weighted: {lam}"),
            _ => assert!(lam > -1e-12, "{projector:?}: {lam}"),
        }
        if projector == Some(Projector::PaperEq14) {
            assert!(lam_slow < -1e-3, "eq. 14 at 0.01 rad/s: {lam_slow}");
        }
    }
    let omega = 1.0;
    let (lam, w) = port_map_min_eig(&ports, Some(Projector::Weighted), omega);
    println!(
        "weighted, 1 rad/s: λ = {lam:.4}, w = {:?}",
        w.iter()
            .map(|v| (v * 1e3).round() / 1e3)
            .collect::<Vec<_>>()
    );
    let amp = 0.2;
    let period = 2.0 * std::f64::consts::PI / omega;
    let predicted = 0.5 * lam * amp * amp * period;
    let wrench = |t: f64| Mat::from_fn(12, 1, |i, _| periodic(&w, omega, amp, t, i));
    // Start 0.02 rad from rest on every scalar joint, so the potential has U(0) to give back.
    let (m, q_rest, _) = manikin();
    let q0 = off_rest(&m, &q_rest);
    let u0 = potential(&m, &q0, &q_rest, 20.0);
    let (h, cycles) = (2e-3, 5);
    let per_cycle = (period / h).round() as usize;
    let run = |projector: Option<Projector>| {
        let (mut at_cycle, mut lowest) = (vec![], 0.0f64);
        simulate(
            &ports,
            projector,
            &q0,
            h,
            cycles * per_cycle,
            wrench,
            |t, _, _, supplied| {
                lowest = lowest.min(supplied);
                if ((t / h).round() as usize).is_multiple_of(per_cycle) && t > 0.0 {
                    at_cycle.push(supplied);
                }
            },
        );
        println!(
            "{projector:?}: energy supplied at the ports after each cycle {:?} J, lowest {lowest:.4} J; \
             U(0) = {u0:.4} J",
            at_cycle.iter().map(|e| (e * 1e4).round() / 1e4).collect::<Vec<_>>()
        );
        (at_cycle, lowest)
    };
    let (at_cycle, _) = run(Some(Projector::Weighted));
    // The fall of the supplied energy per cycle, averaged over the cycles after the first.
    let loss_per_cycle = (at_cycle[0] - at_cycle[at_cycle.len() - 1]) / (at_cycle.len() - 1) as f64;
    println!(
        "weighted: predicted per cycle {predicted:.4} J, measured {:.4} J",
        -loss_per_cycle
    );
    figure!(
        "claims.outside_j1_loss_per_cycle_j",
        format!("{loss_per_cycle:.3} J")
    );
    for pair in at_cycle.windows(2) {
        let d = pair[1] - pair[0];
        assert!(
            d < 0.0 && (d / predicted - 1.0).abs() < 0.2,
            "per-cycle energy {d} J vs the predicted {predicted} J"
        );
    }
    let last = *at_cycle.last().unwrap();
    assert!(
        last < -3.0 * u0,
        "after {cycles} cycles {last} J, U(0) = {u0} J"
    );
    for projector in [Some(Projector::PaperEq14), None] {
        let (_, lowest) = run(projector);
        assert!(
            lowest >= -u0,
            "{projector:?}: {lowest} J below -U(0) = {} J",
            -u0
        );
    }
}

/// Eq. 12-14's second port through the real tick, and the tank that closes it. The same two ports
/// as above (the right hand, whose task alone is `J₁`, and the left hand outside it), driven by the
/// same worst wrenches at 1 rad/s (amplitude 0.5), pulled by stiff springs with no damper whose
/// targets are re-placed every step `W/K` ahead of the hands: the projected rest posture
/// (weighted, α = 1, k = 20) gives the ports energy back cycle after cycle, past −(U₀ + T₀), with
/// no tank; with the rest posture's tank (`RestPosture::tank`, the defaults) the ports' energy
/// stays above −(U₀ + T₀) over 20 cycles (U₀ = αU(q₀), T₀ the tank's initial level), the tank is
/// blended out at its floor (counted), and the ledger books the projection's work by name (rest
/// posture injected) beside the potential's storage and closes every step.
#[test]
fn eq12_14_the_rest_posture_tank_keeps_the_second_port_passive_in_the_tick() {
    use engine::control::{ControlPointSpec, EnergyTank, NullSpaceProjection, RestPosture};
    use engine::math::Vec6;
    use engine::model::Pose;
    use engine::step::{Controller, StepConfig, Target};
    use nalgebra::{Isometry3, Translation3, UnitQuaternion};
    let ports = ["right_hand", "left_hand"];
    let omega = 1.0;
    let (_, w) = port_map_min_eig(&ports, Some(Projector::Weighted), omega);
    let amp = 0.5;
    let period = 2.0 * std::f64::consts::PI / omega;
    let wrench =
        |t: f64, port: usize| Vec6::from_fn(|i, _| periodic(&w, omega, amp, t, 6 * port + i));
    let (m, q_rest, _) = manikin();
    let q0 = off_rest(&m, &q_rest);
    let u0 = potential(&m, &q0, &q_rest, 20.0);
    const K: f64 = 100.0;
    let cycles = 20;
    let run = |tank: Option<EnergyTank>| {
        let mut cfg = StepConfig::default_for(&m);
        cfg.q0 = Some(q0.clone());
        cfg.control_points = ports
            .iter()
            .map(|&link| ControlPointSpec {
                name: link.into(),
                link: link.into(),
                offset: Pose::identity(),
                stiffness: Vec6::repeat(K),
                coupling_damping: Vec6::zeros(),
            })
            .collect();
        cfg.rest_posture = Some(RestPosture {
            alpha: 1.0,
            stiffness: 20.0,
            q_rest: q_rest.clone(),
            projection: NullSpaceProjection::Weighted,
            task_points: vec!["right_hand".into()],
            tank,
        });
        let mut c = Controller::new(m.clone(), cfg).unwrap();
        let dt = c.config().dt;
        let steps = (cycles as f64 * period / dt).round() as usize;
        let per_cycle = (period / dt).round() as usize;
        let (mut lowest, mut at_cycle, mut worst_residual) = (0.0f64, vec![], 0.0f64);
        let (mut tank_min, mut gamma_min) = (f64::INFINITY, 1.0f64);
        let mut twists = [Vec6::zeros(); 2];
        // Σ |ΔU| per step: the scale of the potential audit's quadrature error.
        let mut variation = 0.0;
        for k in 0..steps {
            let t = k as f64 * dt;
            let targets: Vec<Target> = (0..2)
                .map(|i| {
                    let p = c.point_pose(i);
                    let wr = wrench(t, i);
                    let f = nalgebra::Vector3::new(wr[0], wr[1], wr[2]) / K;
                    let tau = nalgebra::Vector3::new(wr[3], wr[4], wr[5]) / K;
                    let mut tg = Target::hold(Isometry3::from_parts(
                        Translation3::from(p.translation.vector + f),
                        UnitQuaternion::from_scaled_axis(tau) * p.rotation,
                    ));
                    tg.twist = twists[i];
                    tg
                })
                .collect();
            let u_before = potential(&m, c.q(), &q_rest, 20.0);
            let out = c.step(&targets);
            assert!(!out.nonfinite);
            variation += (potential(&m, c.q(), &q_rest, 20.0) - u_before).abs();
            let out = c.outputs();
            for (tw, p) in twists.iter_mut().zip(&out.points) {
                *tw = p.twist;
            }
            let e: f64 = out.points.iter().map(|p| p.energy_j).sum();
            lowest = lowest.min(e);
            if (k + 1) % per_cycle == 0 {
                at_cycle.push(e);
            }
            let l = &out.ledger;
            if l.largest_term_j > 0.0 {
                worst_residual = worst_residual.max(l.residual.step.abs() / l.largest_term_j);
            }
            tank_min = tank_min.min(out.rest_tank.tank_j);
            gamma_min = gamma_min.min(out.rest_tank.gamma);
        }
        let out = c.outputs();
        let l = &out.ledger;
        // The potential's storage is αU's change.
        let u_end = potential(&m, c.q(), &q_rest, 20.0);
        // (to the RK quadrature's error: the power form against the state function, at most 2 %
        // of a step's change where the blended-out potential snaps the joints back in a few ms).
        let audit = (l.rest_stored.total - (u_end - u0)).abs();
        println!(
            "rest stored {:.6} J, αU changed by {:.6} J (Σ|ΔU| {variation:.4} J)",
            l.rest_stored.total,
            u_end - u0
        );
        assert!(
            audit <= 0.01 * variation,
            "rest stored {} J, αU changed by {} J (Σ|ΔU| {variation} J)",
            l.rest_stored.total,
            u_end - u0
        );
        println!(
            "tank {:?}: the ports' energy after each cycle {:?} J, lowest {lowest:.4} J; U₀ = {u0:.4} J; \
             projection created {:.4} J, absorbed {:.4} J; tank min {tank_min:.4} J, γ min \
             {gamma_min:.3}, {} floor events; worst residual {worst_residual:.1e}",
            tank.map(|t| t.initial_j),
            at_cycle
                .iter()
                .map(|e| (e * 1e3).round() / 1e3)
                .collect::<Vec<_>>(),
            l.rest_posture.created.total,
            l.rest_posture.absorbed.total,
            out.rest_tank.floor_events,
        );
        assert!(worst_residual <= 1e-9, "ledger residual {worst_residual:e}");
        (lowest, tank_min, gamma_min, out.rest_tank.floor_events)
    };
    let tank = EnergyTank::default();
    let bound = -(u0 + tank.initial_j);
    let (without, _, _, _) = run(None);
    assert!(
        without < bound,
        "without the tank the ports drew only {without} J (bound −(U₀ + T₀) = {bound} J)"
    );
    let (with, tank_min, gamma_min, events) = run(Some(tank));
    assert!(
        with >= bound,
        "with the tank the ports drew {with} J, past −(U₀ + T₀) = {bound} J"
    );
    assert!(tank_min >= 0.0, "the tank fell to {tank_min} J");
    assert!(
        events >= 1 && gamma_min < 0.5,
        "the tank never reached its floor ({events} events, γ ≥ {gamma_min})"
    );
    figure!("rest_tank.no_tank_energy_min_j", format!("{without:.3} J"));
    figure!("rest_tank.energy_min_j", format!("{with:.3} J"));
    figure!("rest_tank.bound_j", format!("{bound:.3} J"));
    figure!("rest_tank.floor_events", format!("{events}"));
}

/// The tick's rest-posture stage (`StepConfig::rest_posture`) computes `α Π₁ᵀΓ` with the same
/// projector as the dense operator, for each [`NullSpaceProjection`], with two held points (the
/// right hand and the left foot) and a third switched off.
#[test]
fn rest_posture_stage_is_the_dense_operator() {
    use engine::control::{ControlPoint, NullSpaceProjection, RestPosture, RestPostureStage};
    use engine::step::{StepConfig, Target};
    let (m, q_rest, b) = manikin();
    let mut q = q_rest.clone();
    for jt in &m.joints {
        if jt.kind.is_scalar() {
            q[jt.q_index] += 0.2;
        }
    }
    let mut kin = Kinematics::new(&m);
    kin.forward(&m, &q);
    let names = ["right_hand", "left_foot", "head"];
    let specs = StepConfig::default_for(&m).control_points;
    let mut points: Vec<ControlPoint> = names
        .iter()
        .map(|n| {
            let spec = specs.iter().find(|s| s.name == *n).unwrap().clone();
            let jacobian = PointJacobian::for_link(&m, m.link_index(&spec.link).unwrap());
            ControlPoint::new(spec, jacobian, 0)
        })
        .collect();
    let targets: Vec<Target> = points
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let pose = kin.link_poses[p.jacobian.link] * p.spec.offset;
            if i < 2 {
                Target::hold(pose)
            } else {
                Target::off()
            }
        })
        .collect();
    for p in points.iter_mut() {
        let x = (kin.link_poses[p.jacobian.link] * p.spec.offset)
            .translation
            .vector;
        kin.point_jacobian(&m, &x, &mut p.jacobian);
    }
    let j = stack(&[&points[0].jacobian, &points[1].jacobian], m.nv);
    let b_diag: Vec<f64> = (0..m.nv).map(|i| b[(i, i)]).collect();
    let gamma = internal_force(&m, &q, &q_rest, 20.0);
    let alpha = 0.7;
    for (projection, kind) in [
        (NullSpaceProjection::MoorePenrose, Projector::MoorePenrose),
        (NullSpaceProjection::PaperEq14, Projector::PaperEq14),
        (NullSpaceProjection::Weighted, Projector::Weighted),
    ] {
        let mut stage = RestPostureStage::new(
            &m,
            &points,
            RestPosture {
                alpha,
                stiffness: 20.0,
                q_rest: q_rest.clone(),
                projection,
                task_points: vec![],
                tank: None,
            },
        )
        .unwrap();
        let tau = stage.torque(&m, &kin, &q, &points, &targets, &b_diag);
        let dense = null_space_projector(j.as_ref(), b.as_ref(), kind).transpose()
            * &gamma
            * faer::Scale(alpha);
        let (mut d, mut s) = (0.0, 0.0);
        for i in 0..m.nv {
            d += (tau[i] - dense[(i, 0)]).powi(2);
            s += dense[(i, 0)].powi(2);
        }
        let rel = (d / s).sqrt();
        println!("{projection:?}: |τ_stage - α Π₁ᵀΓ| / |α Π₁ᵀΓ| = {rel:.1e}");
        assert!(rel < 1e-10, "{projection:?}: relative difference {rel:e}");
    }
}
