//! The eq. 3 stage: prioritised external tasks, the second level acting through `Π₁B_a⁻¹J₂ᵀ`, its
//! small system solved by a hand-written pivoted elimination (no allocation).

use super::*;

/// The prioritised external tasks of eq. 3 as an option of the tick: the control points named in
/// `first` form the first-priority task (J₁), the others the second (J₂), projected into the null
/// space of the first: `q' = B⁻¹J₁ᵀW₁ + Π₁B⁻¹J₂ᵀW₂` with `B = B_a` and `Π₁ = I - J₁⁺J₁`
/// (Moore-Penrose or `B⁻¹`-weighted), or with eq. 14 as printed on the second task's torque,
/// `q' = B⁻¹J₁ᵀW₁ + B⁻¹Π₁ᵀJ₂ᵀW₂`. Each is `Π y = y - X(J₁X)⁻¹J₁y` on `y = B⁻¹J₂ᵀW₂` with
/// `X = J₁ᵀ`, `B⁻¹J₁ᵀ` or `B⁻²J₁ᵀ`, so `J₁Π = 0` for all three. Off by default, as in the paper,
/// which shows that it can break passivity (eq. 3-8).
#[derive(Debug, Clone, PartialEq)]
pub struct TaskPriority {
    /// Names of the first-priority control points.
    pub first: Vec<String>,
    /// Which projector `Π₁` the second level goes through.
    pub projection: NullSpaceProjection,
}

/// Eq. 3 inside the tick, in storage sized at construction (`Par::Seq`, one column at a time, no
/// allocation per call). The coupling damping stays implicit at both levels, as in eq. 10:
/// - level 1: `(B_a + J₁ᵀB₁J₁) ν₁ = J₁ᵀ(K₁e₁ + B₁v₁_d) + Γ` (eq. 10 with the first-priority points
///   only; `Γ` is gravity and the internal torque), so `ν₁ = B_a⁻¹(J₁ᵀW₁ + Γ)` with `W₁` the wrench
///   at the final velocity (`J₁Π₁ = 0`, so `J₁q' = J₁ν₁`);
/// - level 2: with `M = Π₁B_a⁻¹J₂ᵀ`, `W₂ = K₂e₂ + B₂(v₂_d - J₂q')` and `q' = ν₁ + M W₂` give
///   `(I + B₂J₂M) W₂ = K₂e₂ + B₂(v₂_d - J₂ν₁)`, a small (6·n₂)² system solved by LU with partial
///   pivoting.
///
/// The constraint stage, when on, still sees the mobility of eq. 10's first level.
pub struct PriorityStage {
    projection: NullSpaceProjection,
    /// Point indices of each level.
    first: Vec<usize>,
    second: Vec<usize>,
    /// The targets of level 1: the second level's switched off.
    level1: Vec<Target>,
    /// Stacked J₁ (6·n₁ x nv) and X = J₁ᵀ, B⁻¹J₁ᵀ or B⁻²J₁ᵀ (nv x 6·n₁).
    j1: Mat<f64>,
    x1: Mat<f64>,
    /// J₁X, factored by Cholesky.
    a1: Mat<f64>,
    /// A 6·n₁ column.
    s1: Mat<f64>,
    /// M = Π₁B⁻¹J₂ᵀ (nv x 6·n₂), its columns one at a time in `col`.
    m2: Mat<f64>,
    col: Vec<f64>,
    /// I + B₂J₂M, LU-factored in place, and the right side / W₂.
    lu: Mat<f64>,
    w2: Vec<f64>,
    stack: MemBuffer,
}

impl PriorityStage {
    /// Sized for `model` with `first` (point indices) at the first level, the other points at the
    /// second.
    pub fn new(
        model: &Model,
        n_points: usize,
        first: Vec<usize>,
        projection: NullSpaceProjection,
    ) -> PriorityStage {
        let second: Vec<usize> = (0..n_points).filter(|i| !first.contains(i)).collect();
        let (m1, m2, n) = (6 * first.len(), 6 * second.len(), model.nv);
        let req = factor::cholesky_in_place_scratch::<f64>(m1, Par::Seq, Default::default())
            .or(solve::solve_in_place_scratch::<f64>(m1, 1, Par::Seq));
        PriorityStage {
            projection,
            first,
            second,
            level1: vec![Target::off(); n_points],
            j1: Mat::zeros(m1, n),
            x1: Mat::zeros(n, m1),
            a1: Mat::zeros(m1, m1),
            s1: Mat::zeros(m1, 1),
            m2: Mat::zeros(n, m2),
            col: vec![0.0; n],
            lu: Mat::zeros(m2, m2),
            w2: vec![0.0; m2],
            stack: MemBuffer::new(req),
        }
    }

    /// Eq. 3's velocity at the poses in `kin` (same arguments as [`Eq10Solver::solve`]). `states`
    /// receive every point's pose, error, twist `J q'` and wrench (eq. 9 at `q'`).
    #[allow(clippy::too_many_arguments)]
    pub fn solve(
        &mut self,
        solver: &mut Eq10Solver,
        model: &Model,
        kin: &Kinematics,
        points: &mut [ControlPoint],
        targets: &[Target],
        tau: f64,
        states: &mut [PointState],
        extra_tau: Option<&[f64]>,
        nu: &mut [f64],
    ) -> Result<(), SolveError> {
        let n = model.nv;
        // Level 1: eq. 10 with the first-priority points only (fills every point's Jacobian,
        // pose and error).
        for (l, t) in self.level1.iter_mut().zip(targets) {
            *l = *t;
        }
        for &p in &self.second {
            if let Some(l) = self.level1.get_mut(p) {
                l.weight = 0.0;
            }
        }
        solver.solve(model, kin, points, &self.level1, tau, states, extra_tau, nu)?;
        let weight = |p: usize| targets.get(p).map_or(0.0, |t| t.weight);
        // J₁ and X; a switched-off first-priority point imposes nothing (zero rows).
        self.j1.fill(0.0);
        self.x1.fill(0.0);
        for (a, &p) in self.first.iter().enumerate() {
            if weight(p) <= 0.0 {
                continue;
            }
            let jac = &points[p].jacobian;
            for (c, &i) in jac.cols.iter().zip(&jac.v_indices) {
                let b_inv = 1.0 / solver.joint_damping[i];
                let w = match self.projection {
                    NullSpaceProjection::MoorePenrose => 1.0,
                    NullSpaceProjection::Weighted => b_inv,
                    NullSpaceProjection::PaperEq14 => b_inv * b_inv,
                };
                for r in 0..6 {
                    self.j1[(6 * a + r, i)] = c[r];
                    self.x1[(i, 6 * a + r)] = w * c[r];
                }
            }
        }
        // A₁ = J₁X (lower half), identity on the rows of inactive points, a tiny regularisation for
        // singular postures (as in the rest-posture stage); a posture where it does not suffice
        // fails the factorisation and the step holds the configuration (`nonfinite`).
        let m1 = self.j1.nrows();
        for a in 0..m1 {
            for b in 0..=a {
                let mut g = 0.0;
                for i in 0..n {
                    g += self.j1[(a, i)] * self.x1[(i, b)];
                }
                self.a1[(a, b)] = g;
            }
            if self.a1[(a, a)] == 0.0 {
                self.a1[(a, a)] = 1.0;
            }
            // Relative to the entry: weighted entries span orders of magnitude (1/B_a ~ 1e-3..10).
            self.a1[(a, a)] *= 1.0 + 1e-12;
        }
        if m1 > 0 {
            let stack = MemStack::new(&mut self.stack);
            factor::cholesky_in_place(
                self.a1.as_mut(),
                Default::default(),
                Par::Seq,
                stack,
                Default::default(),
            )
            .map_err(|_| SolveError::NonFinite)?;
        }
        // M = Π₁B⁻¹J₂ᵀ column by column: Π₁y = y - X A₁⁻¹ J₁ y.
        self.m2.fill(0.0);
        for (c, &p) in self.second.iter().enumerate() {
            if weight(p) <= 0.0 {
                continue;
            }
            for r in 0..6 {
                self.col.fill(0.0);
                let jac = &points[p].jacobian;
                for (jc, &i) in jac.cols.iter().zip(&jac.v_indices) {
                    self.col[i] = jc[r] / solver.joint_damping[i];
                }
                if m1 > 0 {
                    for a in 0..m1 {
                        let mut s = 0.0;
                        for i in 0..n {
                            s += self.j1[(a, i)] * self.col[i];
                        }
                        self.s1[(a, 0)] = s;
                    }
                    let stack = MemStack::new(&mut self.stack);
                    solve::solve_in_place(self.a1.as_ref(), self.s1.as_mut(), Par::Seq, stack);
                    for i in 0..n {
                        let mut s = 0.0;
                        for a in 0..m1 {
                            s += self.x1[(i, a)] * self.s1[(a, 0)];
                        }
                        self.col[i] -= s;
                    }
                }
                for i in 0..n {
                    self.m2[(i, 6 * c + r)] = self.col[i];
                }
            }
        }
        // (I + B₂J₂M) W₂ = K₂e₂ + B₂(v₂_d - J₂ν₁).
        let m2 = self.lu.nrows();
        for (c, &p) in self.second.iter().enumerate() {
            let wt = weight(p);
            let cp = &points[p];
            let (k, b) = (cp.spec.stiffness * wt, cp.spec.coupling_damping * wt);
            let active = wt > 0.0;
            let v1 = cp.jacobian.twist(nu);
            for r in 0..6 {
                let row = 6 * c + r;
                for d in 0..m2 {
                    let mut s = 0.0;
                    if active {
                        for (jc, &i) in cp.jacobian.cols.iter().zip(&cp.jacobian.v_indices) {
                            s += jc[r] * self.m2[(i, d)];
                        }
                    }
                    self.lu[(row, d)] = b[r] * s + if row == d { 1.0 } else { 0.0 };
                }
                self.w2[row] = if active {
                    let tg = &targets[p];
                    k[r] * states[p].error[r] + b[r] * (tg.twist[r] - v1[r])
                } else {
                    0.0
                };
            }
        }
        lu_solve_in_place(&mut self.lu, &mut self.w2).ok_or(SolveError::NonFinite)?;
        // q' = ν₁ + M W₂.
        for (i, v) in nu.iter_mut().enumerate().take(n) {
            let mut s = 0.0;
            for (d, w) in self.w2.iter().enumerate() {
                s += self.m2[(i, d)] * w;
            }
            *v += s;
        }
        port_wrenches(points, targets, states, nu)
    }
}

/// Solves `A x = b` in place by Gaussian elimination with partial pivoting (`A` is overwritten);
/// `None` when a pivot is zero or not finite. For the small systems of [`PriorityStage`].
fn lu_solve_in_place(a: &mut Mat<f64>, b: &mut [f64]) -> Option<()> {
    let n = a.nrows();
    for k in 0..n {
        let mut piv = k;
        for r in k + 1..n {
            if a[(r, k)].abs() > a[(piv, k)].abs() {
                piv = r;
            }
        }
        let p = a[(piv, k)];
        if !(p != 0.0 && p.is_finite()) {
            return None;
        }
        if piv != k {
            for c in 0..n {
                let t = a[(k, c)];
                a[(k, c)] = a[(piv, c)];
                a[(piv, c)] = t;
            }
            b.swap(k, piv);
        }
        for r in k + 1..n {
            let f = a[(r, k)] / p;
            if f != 0.0 {
                for c in k..n {
                    a[(r, c)] -= f * a[(k, c)];
                }
                b[r] -= f * b[k];
            }
        }
    }
    for k in (0..n).rev() {
        let mut s = b[k];
        for c in k + 1..n {
            s -= a[(k, c)] * b[c];
        }
        b[k] = s / a[(k, k)];
    }
    Some(())
}
