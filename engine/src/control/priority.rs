//! The eq. 3 stage: prioritised external tasks, each level after the first acting through
//! `Π_<ℓB_a⁻¹J_ℓᵀ` (the null space of every level above), its small system solved by a
//! hand-written pivoted elimination (no allocation); the projection's force and the energy tank
//! that pays its work.

use super::*;

/// The prioritised external tasks of eq. 3 as an option of the tick. With two levels the control
/// points named first form the first-priority task (J₁), the others the second (J₂), projected
/// into the null space of the first (more levels nest the same way, [`PriorityStage`]): `q' = B⁻¹J₁ᵀW₁ + Π₁B⁻¹J₂ᵀW₂` with `B = B_a` and `Π₁ = I - J₁⁺J₁`
/// (Moore-Penrose or `B⁻¹`-weighted), or with eq. 14 as printed on the second task's torque,
/// `q' = B⁻¹J₁ᵀW₁ + B⁻¹Π₁ᵀJ₂ᵀW₂`. Each is `Π y = y - X(J₁X)⁻¹J₁y` on `y = B⁻¹J₂ᵀW₂` with
/// `X = J₁ᵀ`, `B⁻¹J₁ᵀ` or `B⁻²J₁ᵀ`, so `J₁Π = 0` for all three. Off by default, as in the paper,
/// which shows that it can break passivity (eq. 3-8).
#[derive(Debug, Clone, PartialEq)]
pub struct TaskPriority {
    /// The control points of each level, highest first, by name; every point not named forms one
    /// more level, the last (e.g. `[[left_foot, right_foot], [pelvis, head]]`: feet, then pelvis and
    /// head, then the hands).
    pub levels: Vec<Vec<String>>,
    /// Which projector `Π₁` the second level goes through.
    pub projection: NullSpaceProjection,
    /// The energy tank that pays the projection's work ([`EnergyTank`]); `None`: the hierarchy is
    /// always exact and nothing bounds what the projection puts in (the paper's negative result).
    pub tank: Option<EnergyTank>,
}

/// An energy tank for the priority stage, after Dietrich, Wu, Bussmann, Ott and Albu-Schäffer,
/// "Passive hierarchical impedance control via energy tanks" (RA-L 2017): the projection's power
/// `ν·f_p` (the ledger's `priority`) is paid from a tank `T` that a share `fill_share` of each
/// step's dissipation fills, up to `capacity_j`. When paying would take `T` below `floor_j`, the
/// hierarchy is blended out for the step: the velocity is `ν = γ ν_p + (1 − γ) ν₀` between eq. 3's
/// `ν_p` and eq. 10's unprojected `ν₀`, with the largest `γ ∈ [0, 1]` the tank can pay. Because
/// eq. 10's balance is affine in `ν`, the projection's force is then exactly `γ f_p`, so the
/// blend is `Π_γ = γΠ + (1 − γ)I` applied to the whole solve rather than to one projector: at
/// `γ = 0` the step is eq. 10 itself (passive, no projection force), at `γ = 1` eq. 3 exactly.
/// `γ` falls as fast as the tank needs and rises back by at most `gamma_rise_per_s` per second.
/// With the tank, `∫ supplied ≥ −(S₀ + T₀)` (module `ledger`): the manikin never gives the ports
/// more than its initial storage and the tank's initial level.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EnergyTank {
    /// `T₀` (J).
    pub initial_j: f64,
    /// The level below which the projection is not paid (J).
    pub floor_j: f64,
    /// The most the tank holds (J): dissipation beyond it is not stored.
    pub capacity_j: f64,
    /// The share of each step's dissipation (joint damping, dampers, friction) put in the tank,
    /// in [0, 1].
    pub fill_share: f64,
    /// How fast γ may return to 1 (1/s).
    pub gamma_rise_per_s: f64,
}

impl Default for EnergyTank {
    /// 1 J to start, a 0.1 J floor, 2 J at most, half the dissipation, γ back to 1 in 0.2 s.
    fn default() -> Self {
        EnergyTank {
            initial_j: 1.0,
            floor_j: 0.1,
            capacity_j: 2.0,
            fill_share: 0.5,
            gamma_rise_per_s: 5.0,
        }
    }
}

impl EnergyTank {
    /// Whether every value is finite and in range (levels ≥ 0, floor ≤ initial ≤ capacity, share in
    /// [0, 1], rise > 0).
    pub fn is_valid(&self) -> bool {
        let f = [
            self.initial_j,
            self.floor_j,
            self.capacity_j,
            self.fill_share,
            self.gamma_rise_per_s,
        ];
        f.iter().all(|x| x.is_finite())
            && self.floor_j >= 0.0
            && self.floor_j <= self.initial_j
            && self.initial_j <= self.capacity_j
            && (0.0..=1.0).contains(&self.fill_share)
            && self.gamma_rise_per_s > 0.0
    }
}

/// The priority stage's state at the end of a step, in `StepOutputs::priority`.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PriorityReport {
    /// Whether the priority stage is on.
    pub on: bool,
    /// This step's blend γ (1: the hierarchy exact; 0: eq. 10 unprojected).
    pub gamma: f64,
    /// The tank's level after the step (J); 0 without a tank.
    pub tank_j: f64,
    /// Times the tank reached its floor (γ limited after a step that was not).
    pub floor_events: u64,
    /// Steps in which the tank limited γ below what its rise allowed.
    pub floor_steps: u64,
}

/// Eq. 3 inside the tick, generalised to any number of levels, in storage sized at construction
/// (`Par::Seq`, one column at a time, no allocation per call). The coupling damping stays implicit
/// at every level, as in eq. 10:
/// - level 1: `(B_a + J₁ᵀB₁J₁) ν₁ = J₁ᵀ(K₁e₁ + B₁v₁_d) + Γ` (eq. 10 with the first level's points
///   only; `Γ` is gravity and the internal torque), so `ν₁ = B_a⁻¹(J₁ᵀW₁ + Γ)` with `W₁` the wrench
///   at the final velocity (every later level moves in the null space of `J₁`);
/// - level ℓ ≥ 2: with `J_<ℓ` the levels above it stacked, `Π_<ℓ y = y − X_<ℓ(J_<ℓX_<ℓ)⁻¹J_<ℓ y`
///   and `M_ℓ = Π_<ℓB_a⁻¹J_ℓᵀ`, the velocity so far `ν_<ℓ` and `q' = ν_<ℓ + M_ℓW_ℓ + …` give
///   `(I + B_ℓJ_ℓM_ℓ) W_ℓ = K_ℓe_ℓ + B_ℓ(v_ℓ_d − J_ℓν_<ℓ)`, a small (6·n_ℓ)² system solved by LU
///   with partial pivoting. `J_kM_ℓ = 0` for every `k < ℓ`, so no level disturbs the ones above.
///
/// The Gram matrices `J_<ℓX_<ℓ` are the leading blocks of one matrix (the levels' rows stacked in
/// order), so one Cholesky factorisation serves every level (a leading block's factor is the
/// leading block of the factor). The projection's force, `f_p = B_a q' − Σ JᵀW − Γ =
/// Σ_ℓ B_a(Π_<ℓ − I)y_ℓ = −Σ_ℓ B_a X_<ℓ(J_<ℓX_<ℓ)⁻¹J_<ℓ y_ℓ` with `y_ℓ = B_a⁻¹J_ℓᵀW_ℓ`, is kept
/// for the ledger and the tank ([`PriorityStage::force`]).
pub struct PriorityStage {
    projection: NullSpaceProjection,
    /// Point indices of each level, highest first (no empty level).
    levels: Vec<Vec<usize>>,
    /// The first row of each level in the stacked Jacobian (and one past the last).
    rows: Vec<usize>,
    /// The targets of level 1: the other levels' switched off.
    level1: Vec<Target>,
    /// Every level but the last, stacked (6·n_upper x nv), and X = J ᵀ, B⁻¹Jᵀ or B⁻²Jᵀ.
    j: Mat<f64>,
    x: Mat<f64>,
    /// J X, factored by Cholesky; its leading blocks are the levels' Gram matrices.
    a: Mat<f64>,
    /// A column of `rows` entries.
    s: Mat<f64>,
    /// M_ℓ = Π_<ℓB⁻¹J_ℓᵀ for the levels after the first, side by side (nv x 6·n_lower).
    m: Mat<f64>,
    col: Vec<f64>,
    /// Per level after the first: I + B_ℓJ_ℓM_ℓ, LU-factored in place, and its right side / W_ℓ.
    lu: Vec<Mat<f64>>,
    w: Vec<Vec<f64>>,
    /// The projection's force `f_p` (then times the step's γ), and `y`.
    force: Vec<f64>,
    y: Vec<f64>,
    /// Each level's velocity increment `M_ℓW_ℓ` (column ℓ; column 0 unused), nv x levels.
    inc: Mat<f64>,
    /// The tank and the step's blend.
    tank: Option<EnergyTank>,
    report: PriorityReport,
    limited: bool,
    stack: MemBuffer,
}

impl PriorityStage {
    /// Sized for `model` with `levels` (point indices, highest first; empty levels are dropped).
    pub fn new(
        model: &Model,
        n_points: usize,
        levels: Vec<Vec<usize>>,
        projection: NullSpaceProjection,
        tank: Option<EnergyTank>,
    ) -> PriorityStage {
        let levels: Vec<Vec<usize>> = levels.into_iter().filter(|l| !l.is_empty()).collect();
        let mut rows = vec![0];
        for l in &levels {
            rows.push(rows[rows.len() - 1] + 6 * l.len());
        }
        let n = model.nv;
        // The stacked Jacobian needs every level but the last (the last defines no projector).
        let upper = rows[levels.len().saturating_sub(1)];
        let lower = rows[levels.len()] - rows[1.min(levels.len())];
        let req = factor::cholesky_in_place_scratch::<f64>(upper, Par::Seq, Default::default())
            .or(solve::solve_in_place_scratch::<f64>(upper, 1, Par::Seq));
        let n_levels = levels.len();
        PriorityStage {
            projection,
            lu: levels
                .iter()
                .skip(1)
                .map(|l| Mat::zeros(6 * l.len(), 6 * l.len()))
                .collect(),
            w: levels
                .iter()
                .skip(1)
                .map(|l| vec![0.0; 6 * l.len()])
                .collect(),
            levels,
            rows,
            level1: vec![Target::off(); n_points],
            j: Mat::zeros(upper, n),
            x: Mat::zeros(n, upper),
            a: Mat::zeros(upper, upper),
            s: Mat::zeros(upper, 1),
            m: Mat::zeros(n, lower),
            col: vec![0.0; n],
            force: vec![0.0; n],
            y: vec![0.0; n],
            inc: Mat::zeros(n, n_levels),
            tank,
            report: PriorityReport {
                on: true,
                gamma: 1.0,
                tank_j: tank.map_or(0.0, |t| t.initial_j),
                ..PriorityReport::default()
            },
            limited: false,
            stack: MemBuffer::new(req),
        }
    }

    /// The projection's force this stage, `γ f_p` (generalized, `nv`): its power `ν·γf_p` is the
    /// ledger's `priority`.
    pub fn force(&self) -> &[f64] {
        &self.force
    }

    /// The state after the last step.
    pub fn report(&self) -> PriorityReport {
        self.report
    }

    /// The tank's blend of one stage: `ν = γ ν_p + (1 − γ) ν₀` (`nu` holds `ν_p` and receives `ν`)
    /// and the force scaled to `γ f_p`. At the first stage (`choose`) γ is chosen for the step:
    /// the largest value, no more than the last step's plus the rise, whose projection work this
    /// step, `Δt ν(γ)·γf_p = Δt (γ²(a − b) + γb)` with `a = ν_p·f_p`, `b = ν₀·f_p` (its first
    /// stage's estimate), leaves the tank at or above its floor.
    pub fn blend(&mut self, choose: bool, dt: f64, nu: &mut [f64], nu_plain: &[f64]) {
        let Some(tank) = self.tank else {
            return;
        };
        if choose {
            let dot = |v: &[f64]| -> f64 { v.iter().zip(&self.force).map(|(a, b)| a * b).sum() };
            let (a, b) = (dot(nu), dot(nu_plain));
            let work = |g: f64| dt * (g * g * (a - b) + g * b);
            let budget = self.report.tank_j - tank.floor_j;
            let top = (self.report.gamma + tank.gamma_rise_per_s * dt).min(1.0);
            let gamma = if work(top) <= budget {
                top
            } else if budget <= 0.0 {
                0.0
            } else {
                // work(0) = 0 ≤ budget < work(top): bisect for a crossing, keep the paid end.
                let (mut lo, mut hi) = (0.0, top);
                for _ in 0..50 {
                    let mid = 0.5 * (lo + hi);
                    if work(mid) <= budget {
                        lo = mid;
                    } else {
                        hi = mid;
                    }
                }
                lo
            };
            let limited = gamma < top;
            if limited {
                self.report.floor_steps += 1;
                if !self.limited {
                    self.report.floor_events += 1;
                }
            }
            self.limited = limited;
            self.report.gamma = gamma;
        }
        let g = self.report.gamma;
        if g < 1.0 {
            for (v, v0) in nu.iter_mut().zip(nu_plain) {
                *v = g * *v + (1.0 - g) * v0;
            }
            for f in &mut self.force {
                *f *= g;
            }
        }
    }

    /// Books the step in the tank: `T ← min(T + σ·dissipated − priority, capacity)`, from the
    /// ledger's step energies (zero for a failed step).
    pub fn book(&mut self, dissipated_j: f64, priority_j: f64) {
        if let Some(tank) = self.tank {
            let t = self.report.tank_j + tank.fill_share * dissipated_j - priority_j;
            if t.is_finite() {
                self.report.tank_j = t.min(tank.capacity_j);
            }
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
        // Level 1: eq. 10 with the first level's points only (fills every point's Jacobian, pose
        // and error).
        for (l, t) in self.level1.iter_mut().zip(targets) {
            *l = *t;
        }
        for level in self.levels.iter().skip(1) {
            for &p in level {
                if let Some(l) = self.level1.get_mut(p) {
                    l.weight = 0.0;
                }
            }
        }
        solver.solve(model, kin, points, &self.level1, tau, states, extra_tau, nu)?;
        self.force.fill(0.0);
        let weight = |p: usize| targets.get(p).map_or(0.0, |t| t.weight);
        // The stacked J and X of every level but the last; a switched-off point imposes nothing
        // (zero rows).
        self.j.fill(0.0);
        self.x.fill(0.0);
        let upper = self.j.nrows();
        for (lvl, level) in self.levels.iter().enumerate() {
            if self.rows[lvl] >= upper {
                break;
            }
            for (a, &p) in level.iter().enumerate() {
                if weight(p) <= 0.0 {
                    continue;
                }
                let row = self.rows[lvl] + 6 * a;
                let jac = &points[p].jacobian;
                for (c, &i) in jac.cols.iter().zip(&jac.v_indices) {
                    let b_inv = 1.0 / solver.joint_damping[i];
                    let w = match self.projection {
                        NullSpaceProjection::MoorePenrose => 1.0,
                        NullSpaceProjection::Weighted => b_inv,
                        NullSpaceProjection::PaperEq14 => b_inv * b_inv,
                    };
                    for r in 0..6 {
                        self.j[(row + r, i)] = c[r];
                        self.x[(i, row + r)] = w * c[r];
                    }
                }
            }
        }
        // A = J X (lower half), identity on the rows of inactive points, a tiny regularisation for
        // singular postures (as in the rest-posture stage); a posture where it does not suffice
        // fails the factorisation and the step holds the configuration (`nonfinite`).
        for a in 0..upper {
            for b in 0..=a {
                let mut g = 0.0;
                for i in 0..n {
                    g += self.j[(a, i)] * self.x[(i, b)];
                }
                self.a[(a, b)] = g;
            }
            if self.a[(a, a)] == 0.0 {
                self.a[(a, a)] = 1.0;
            }
            // Relative to the entry: weighted entries span orders of magnitude (1/B_a ~ 1e-3..10).
            self.a[(a, a)] *= 1.0 + 1e-12;
        }
        if upper > 0 {
            let stack = MemStack::new(&mut self.stack);
            factor::cholesky_in_place(
                self.a.as_mut(),
                Default::default(),
                Par::Seq,
                stack,
                Default::default(),
            )
            .map_err(|_| SolveError::NonFinite)?;
        }
        for lvl in 1..self.levels.len() {
            // J_<ℓ: the leading rows; M_ℓ's columns start where the level's rows do, less level 1's.
            let above = self.rows[lvl];
            let col0 = self.rows[lvl] - self.rows[1];
            let level = &self.levels[lvl];
            // M_ℓ = Π_<ℓB⁻¹J_ℓᵀ column by column: Π_<ℓy = y − X A⁻¹ J y on the leading block.
            for (c, &p) in level.iter().enumerate() {
                for r in 0..6 {
                    self.col.fill(0.0);
                    if weight(p) > 0.0 {
                        let jac = &points[p].jacobian;
                        for (jc, &i) in jac.cols.iter().zip(&jac.v_indices) {
                            self.col[i] = jc[r] / solver.joint_damping[i];
                        }
                        gram_solve(
                            &self.j,
                            &self.a,
                            &mut self.s,
                            &mut self.stack,
                            above,
                            &self.col,
                        );
                        for i in 0..n {
                            let mut s = 0.0;
                            for a in 0..above {
                                s += self.x[(i, a)] * self.s[(a, 0)];
                            }
                            self.col[i] -= s;
                        }
                    }
                    for i in 0..n {
                        self.m[(i, col0 + 6 * c + r)] = self.col[i];
                    }
                }
            }
            // (I + B_ℓJ_ℓM_ℓ) W_ℓ = K_ℓe_ℓ + B_ℓ(v_ℓ_d − J_ℓν_<ℓ).
            let lu = &mut self.lu[lvl - 1];
            let w = &mut self.w[lvl - 1];
            let size = lu.nrows();
            for (c, &p) in level.iter().enumerate() {
                let wt = weight(p);
                let cp = &points[p];
                let (k, b) = (cp.spec.stiffness * wt, cp.spec.coupling_damping * wt);
                let active = wt > 0.0;
                let v = cp.jacobian.twist(nu);
                for r in 0..6 {
                    let row = 6 * c + r;
                    for d in 0..size {
                        let mut s = 0.0;
                        if active {
                            for (jc, &i) in cp.jacobian.cols.iter().zip(&cp.jacobian.v_indices) {
                                s += jc[r] * self.m[(i, col0 + d)];
                            }
                        }
                        lu[(row, d)] = b[r] * s + if row == d { 1.0 } else { 0.0 };
                    }
                    w[row] = if active {
                        k[r] * states[p].error[r] + b[r] * (targets[p].twist[r] - v[r])
                    } else {
                        0.0
                    };
                }
            }
            lu_solve_in_place(lu, w).ok_or(SolveError::NonFinite)?;
            // q' += M_ℓ W_ℓ.
            for (i, v) in nu.iter_mut().enumerate().take(n) {
                let mut s = 0.0;
                for (d, wd) in w.iter().enumerate() {
                    s += self.m[(i, col0 + d)] * wd;
                }
                self.inc[(i, lvl)] = s;
                *v += s;
            }
            // The level's share of the projection's force, B_a(Π_<ℓ y − y) = −B_a X A⁻¹ J y with
            // y = B⁻¹J_ℓᵀW_ℓ: with level 1's balance `B_a ν₁ = J₁ᵀW₁ + Γ` (W₁ at q', since
            // J₁M_ℓ = 0), `B_a q' − Σ JᵀW − Γ = Σ_ℓ` of these.
            self.y.fill(0.0);
            for (c, &p) in level.iter().enumerate() {
                if weight(p) <= 0.0 {
                    continue;
                }
                let jac = &points[p].jacobian;
                for (jc, &i) in jac.cols.iter().zip(&jac.v_indices) {
                    let mut s = 0.0;
                    for r in 0..6 {
                        s += jc[r] * w[6 * c + r];
                    }
                    self.y[i] += s / solver.joint_damping[i];
                }
            }
            gram_solve(
                &self.j,
                &self.a,
                &mut self.s,
                &mut self.stack,
                above,
                &self.y,
            );
            for i in 0..n {
                let mut s = 0.0;
                for a in 0..above {
                    s += self.x[(i, a)] * self.s[(a, 0)];
                }
                self.force[i] -= solver.joint_damping[i] * s;
            }
        }
        // What the regularisation leaks: a level's wrench was solved at the velocity of the levels
        // down to it, and the later levels move its point by `J_ℓ d_ℓ`, `d_ℓ = Σ_{k>ℓ} M_kW_k`
        // (zero but for the Gram matrices' 1e-12 regularisation). At the final velocity its
        // damper then pulls `B_ℓJ_ℓd_ℓ` less, which the body's balance shows as a force too:
        // `f_p += Σ_ℓ J_ℓᵀB_ℓJ_ℓ d_ℓ`, so `f_p = B_a q' − Σ JᵀW(q') − Γ` holds to rounding.
        self.col.fill(0.0);
        for lvl in (0..self.levels.len()).rev() {
            if lvl + 1 < self.levels.len() {
                for &p in &self.levels[lvl] {
                    let wt = weight(p);
                    if wt <= 0.0 {
                        continue;
                    }
                    let cp = &points[p];
                    let bv = (cp.spec.coupling_damping * wt)
                        .component_mul(&cp.jacobian.twist(&self.col));
                    cp.jacobian.add_transpose_times(&bv, &mut self.force);
                }
            }
            if lvl >= 1 {
                for i in 0..n {
                    self.col[i] += self.inc[(i, lvl)];
                }
            }
        }
        port_wrenches(points, targets, states, nu)
    }
}

/// `s[..m] = A_m⁻¹ J_m v` with `A_m` the leading `m x m` block of the factored Gram matrix `a` and
/// `J_m` the leading `m` rows of `j`.
fn gram_solve(
    j: &Mat<f64>,
    a: &Mat<f64>,
    s: &mut Mat<f64>,
    stack: &mut MemBuffer,
    m: usize,
    v: &[f64],
) {
    for r in 0..m {
        let mut acc = 0.0;
        for (i, vi) in v.iter().enumerate() {
            acc += j[(r, i)] * vi;
        }
        s[(r, 0)] = acc;
    }
    let stack = MemStack::new(stack);
    solve::solve_in_place(
        a.as_ref().submatrix(0, 0, m, m),
        s.as_mut().subrows_mut(0, m),
        Par::Seq,
        stack,
    );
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
