//! The projections of paper §II-B that can break passivity, as dense operators for study and tests:
//! the prioritised external tasks of eq. 3 (with the construction of eq. 7) and the null-space
//! projector of eq. 14 applied to an internal potential (eq. 12-13). Off the real-time path: these
//! allocate and are not used by `step`.
//!
//! Notation: `B` is the joint damping `B_a` (SPD), `J₁` the stacked Jacobian of the first-priority
//! tasks, `J B⁻¹ Jᵀ` the mobility seen at a port.

use faer::linalg::solvers::Solve;
use faer::{Mat, MatRef};

use engine::kinematics::PointJacobian;

/// The dense `6·k x nv` Jacobian of several points, rows `[v; ω]` per point.
pub fn stack(jacobians: &[&PointJacobian], nv: usize) -> Mat<f64> {
    let mut j = Mat::zeros(6 * jacobians.len(), nv);
    for (p, jac) in jacobians.iter().enumerate() {
        for (c, &i) in jac.cols.iter().zip(&jac.v_indices) {
            for r in 0..6 {
                j[(6 * p + r, i)] = c[r];
            }
        }
    }
    j
}

/// Which projector `Π₁` of [`crate::control::NullSpaceProjection`] (same names, same formulas).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Projector {
    /// `Π₁ = I - J⁺J`, Moore-Penrose `J⁺ = Jᵀ(JJᵀ)⁻¹`: the orthogonal projector onto ker J.
    MoorePenrose,
    /// Eq. 14 as printed, `Π₁ᵀ = I - (JB⁻¹)ᵀ(JB⁻¹)^{+T} = I - A⁺A` with `A = JB⁻¹`: the orthogonal
    /// projector onto ker(JB⁻¹), so `JB⁻¹Π₁ᵀ = 0`; `B⁻¹Π₁ᵀ` is indefinite for an anisotropic `B`.
    PaperEq14,
    /// `B⁻¹`-weighted `J⁺ = B⁻¹Jᵀ(JB⁻¹Jᵀ)⁻¹`: `JB⁻¹Π₁ᵀ = 0` and `B⁻¹Π₁ᵀ` is symmetric positive
    /// semi-definite for every SPD `B` (see `tests/projections.rs`).
    Weighted,
}

/// `Π₁` for a full-row-rank `J`: `I - X(YX)⁻¹Y` with `(X, Y) = (Jᵀ, J)` (Moore-Penrose),
/// `(B⁻¹Jᵀ, J)` (weighted) or `(B⁻¹Jᵀ, JB⁻¹) = (Aᵀ, A)` (eq. 14, where `Aᵀ(AAᵀ)⁻¹ = A⁺`). The identity
/// when `YX` does not factor.
pub fn null_space_projector(j: MatRef<'_, f64>, b: MatRef<'_, f64>, kind: Projector) -> Mat<f64> {
    let n = j.ncols();
    let (x, y) = match kind {
        Projector::MoorePenrose => (j.transpose().to_owned(), j.to_owned()),
        Projector::Weighted => (b_inv_times(b, j.transpose()), j.to_owned()),
        Projector::PaperEq14 => {
            // Aᵀ = B⁻¹Jᵀ for a symmetric B.
            let at = b_inv_times(b, j.transpose());
            let a = at.transpose().to_owned();
            (at, a)
        }
    };
    let yx = &y * &x;
    match yx.llt(faer::Side::Lower) {
        Ok(l) => Mat::<f64>::identity(n, n) - x * l.solve(&y),
        Err(_) => Mat::<f64>::identity(n, n),
    }
}

/// `B⁻¹ M` for an SPD `B`.
pub fn b_inv_times(b: MatRef<'_, f64>, m: MatRef<'_, f64>) -> Mat<f64> {
    b.llt(faer::Side::Lower)
        .map(|l| l.solve(m))
        .unwrap_or_else(|_| Mat::zeros(m.nrows(), m.ncols()))
}

/// The smallest eigenvalue of the symmetric part of `m`, and its eigenvector: a direction `x` with
/// `xᵀ m x < 0` when the value is negative.
pub fn min_symmetric_eigen(m: MatRef<'_, f64>) -> (f64, Vec<f64>) {
    let s = (m + m.transpose()) * faer::Scale(0.5);
    match s.self_adjoint_eigen(faer::Side::Lower) {
        Ok(e) => {
            let vals = e.S().column_vector();
            let mut k = 0;
            for i in 0..vals.nrows() {
                if vals[i] < vals[k] {
                    k = i;
                }
            }
            (vals[k], (0..s.nrows()).map(|r| e.U()[(r, k)]).collect())
        }
        Err(_) => (f64::NAN, vec![]),
    }
}

/// Eq. 3: the velocity with task 2 projected into the null space of task 1,
/// `q' = B⁻¹J₁ᵀW₁ + Π₁ B⁻¹J₂ᵀW₂`; for [`Projector::PaperEq14`] eq. 14's `Π₁ᵀ` acts on the torque,
/// `q' = B⁻¹J₁ᵀW₁ + B⁻¹Π₁ᵀJ₂ᵀW₂` (for the weighted projector the two forms agree: `B⁻¹Π₁ᵀ = Π₁B⁻¹`).
pub fn prioritized_velocity(
    b: MatRef<'_, f64>,
    j1: MatRef<'_, f64>,
    w1: MatRef<'_, f64>,
    j2: MatRef<'_, f64>,
    w2: MatRef<'_, f64>,
    kind: Projector,
) -> Mat<f64> {
    let p1 = null_space_projector(j1, b, kind);
    let v1 = b_inv_times(b, (j1.transpose() * w1).as_ref());
    let torque = j2.transpose() * w2;
    let v2 = match kind {
        Projector::PaperEq14 => b_inv_times(b, (p1.transpose() * torque).as_ref()),
        Projector::MoorePenrose | Projector::Weighted => p1 * b_inv_times(b, torque.as_ref()),
    };
    v1 + v2
}
