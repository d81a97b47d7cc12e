//! The rest-posture stage (eq. 12-14): the rest potential's torque projected into the null space of
//! the external tasks (the paper's eq. 14 projector, its `B_a⁻¹`-weighted form, or Moore-Penrose).

use super::*;

/// The projected rest-posture potential of eq. 12-14 inside the tick: `Γ_int = α Π₁ᵀ(-∇U)` with
/// `U = ½ k |q ⊖ q_rest|²` (scalar joints by difference, spherical joints by their log map; the
/// floating root is free) and `Π₁` the projector of [`NullSpaceProjection`] built from the active
/// control points' Jacobians `J`. All three are `Π₁ᵀΓ = Γ - Y Jᵀ(J X Jᵀ)⁻¹ J Z Γ` with diagonal
/// `(X, Y, Z)`: `(I, I, I)` Moore-Penrose, `(B⁻¹, I, B⁻¹)` weighted, `(B⁻², B⁻¹, B⁻¹)` eq. 14 as
/// printed. Storage sized once; `Par::Seq`; no allocation per call.
pub struct RestPostureStage {
    spec: RestPosture,
    jacobians: Vec<PointJacobian>,
    /// Stacked 6m x nv Jacobian, `B⁻¹`-weighted copy, the 6m x 6m Gram matrix and a 6m right side.
    j: Mat<f64>,
    gram: Mat<f64>,
    rhs: Mat<f64>,
    gamma: Vec<f64>,
    tau: Vec<f64>,
    stack: MemBuffer,
}

impl RestPostureStage {
    /// Sized for `model` and the links of `points`.
    pub fn new(model: &Model, points: &[ControlPoint], spec: RestPosture) -> RestPostureStage {
        let m = 6 * points.len();
        let req = factor::cholesky_in_place_scratch::<f64>(m, Par::Seq, Default::default())
            .or(solve::solve_in_place_scratch::<f64>(m, 1, Par::Seq));
        RestPostureStage {
            spec,
            jacobians: points
                .iter()
                .map(|p| PointJacobian::for_link(model, p.link))
                .collect(),
            j: Mat::zeros(m, model.nv),
            gram: Mat::zeros(m, m),
            rhs: Mat::zeros(m, 1),
            gamma: vec![0.0; model.nv],
            tau: vec![0.0; model.nv],
            stack: MemBuffer::new(req),
        }
    }

    /// `α Π₁ᵀ Γ` at the configuration `q` (poses in `kin`), for the points active in `targets`.
    pub fn torque(
        &mut self,
        model: &Model,
        kin: &Kinematics,
        q: &[f64],
        points: &[ControlPoint],
        targets: &[Target],
        joint_damping: &[f64],
    ) -> &[f64] {
        let k = self.spec.stiffness;
        // Γ = -∇U (eq. 12).
        self.gamma.fill(0.0);
        for jt in &model.joints {
            let (qi, vi) = (jt.q_index, jt.v_index);
            match jt.kind {
                JointKind::Spherical => {
                    let r = crate::model::quat_at(q, qi);
                    let r0 = crate::model::quat_at(&self.spec.q_rest, qi);
                    let e = crate::math::so3_log(&(r0.inverse() * r));
                    for a in 0..3 {
                        self.gamma[vi + a] = -k * e[a];
                    }
                }
                JointKind::Revolute { .. }
                | JointKind::Continuous { .. }
                | JointKind::Prismatic { .. } => {
                    self.gamma[vi] = -k * (q[qi] - self.spec.q_rest[qi]);
                }
                JointKind::Fixed | JointKind::Floating => {}
            }
        }
        // J of the active points; an inactive point's rows stay zero and get an identity block.
        self.j.fill(0.0);
        for (p, ((cp, tg), jac)) in points
            .iter()
            .zip(targets)
            .zip(self.jacobians.iter_mut())
            .enumerate()
        {
            if tg.weight <= 0.0 {
                continue;
            }
            let x = (kin.link_poses[jac.link] * cp.spec.offset)
                .translation
                .vector;
            kin.point_jacobian(model, &x, jac);
            for (c, &i) in jac.cols.iter().zip(&jac.v_indices) {
                for r in 0..6 {
                    self.j[(6 * p + r, i)] = c[r];
                }
            }
        }
        let projection = self.spec.projection;
        // The diagonal weights (X, Y, Z) of the projector at dof i.
        let weights = |i: usize| {
            let b_inv = 1.0 / joint_damping[i];
            match projection {
                NullSpaceProjection::MoorePenrose => (1.0, 1.0, 1.0),
                NullSpaceProjection::Weighted => (b_inv, 1.0, b_inv),
                NullSpaceProjection::PaperEq14 => (b_inv * b_inv, b_inv, b_inv),
            }
        };
        // Gram matrix J X Jᵀ and right side J Z Γ.
        let (m, n) = (self.j.nrows(), self.j.ncols());
        for a in 0..m {
            let mut s = 0.0;
            for i in 0..n {
                s += self.j[(a, i)] * weights(i).2 * self.gamma[i];
            }
            self.rhs[(a, 0)] = s;
            for b in 0..=a {
                let mut g = 0.0;
                for i in 0..n {
                    g += self.j[(a, i)] * weights(i).0 * self.j[(b, i)];
                }
                self.gram[(a, b)] = g;
            }
            if self.gram[(a, a)] == 0.0 {
                self.gram[(a, a)] = 1.0;
            }
            // A tiny regularisation keeps singular postures (stretched arm) factorable; relative to
            // the entry, since the weighted entries span orders of magnitude (J B⁻² Jᵀ at the
            // pelvis ~1e-6, at a hand ~1e2).
            self.gram[(a, a)] *= 1.0 + 1e-12;
        }
        let stack = MemStack::new(&mut self.stack);
        if factor::cholesky_in_place(
            self.gram.as_mut(),
            Default::default(),
            Par::Seq,
            stack,
            Default::default(),
        )
        .is_err()
        {
            self.tau.fill(0.0);
            return &self.tau;
        }
        solve::solve_in_place(self.gram.as_ref(), self.rhs.as_mut(), Par::Seq, stack);
        // Π₁ᵀΓ = Γ - Y Jᵀ (J X Jᵀ)⁻¹ J Z Γ, scaled by α.
        for i in 0..n {
            let mut s = 0.0;
            for a in 0..m {
                s += self.j[(a, i)] * self.rhs[(a, 0)];
            }
            let t = self.spec.alpha * (self.gamma[i] - weights(i).1 * s);
            self.tau[i] = if t.is_finite() { t } else { 0.0 };
        }
        &self.tau
    }
}
