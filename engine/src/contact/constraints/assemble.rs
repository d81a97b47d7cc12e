//! The LCP's matrix `M = N A Nᵀ` and the velocity correction `A Nᵀ λ`: along each row's chains
//! with the tree factor (`y = L⁻ᵀ nᵀ`, `M = yᵀ y`), or dense with the dense factor; and the warm
//! active set solved alone when it solves the whole LCP.

use super::*;

impl ConstraintStage {
    /// The LCP on the warm active set alone (issue 19): of the `m` candidate rows (every row at
    /// stage 0, `stage_rows` at stages 1-3), those `S` whose warm multiplier is positive (the last
    /// step's at stage 0, stage 0's at stages 1-3) are solved as an LCP of their own, `M_SS`,
    /// `q_S` from their `y` only; then `ν = L⁻¹ (u + Σ_S λ_j y_j)` into `nu`, and every other
    /// candidate row's slack `w_r = b_r + n_r ν` by one dot product over its support. With
    /// `λ_r = 0` off `S`, `w_r = q_r + M_rS λ_S` is the whole LCP's slack, so when the small LCP is
    /// solved and no other slack is below −tolerance this is the whole LCP's solution, found
    /// without `y_r` or a row of `M` for any row off `S`. Multipliers and slacks by row in
    /// `lambda_row`, `w_row`. `None` (and `nu` to be rewritten) when it is not the solution: the
    /// caller solves every row; also when the LCP's warm start or its shortcut is off, or eq. 10
    /// has no tree factor. Allocation-free.
    pub(super) fn solve_warm_set(
        &mut self,
        solver: &Eq10Solver,
        m: usize,
        stage: bool,
        nu: &mut [f64],
    ) -> Option<LcpReport> {
        if !(self.config.lcp.warm_start && self.config.lcp.shortcut()) {
            return None;
        }
        let tree = self.tree(solver)?;
        let nv = self.nv;
        let candidate = |s: &Self, i: usize| if stage { s.stage_rows[i] } else { i };
        let warm = |s: &Self, r: usize| if stage { s.lambda0[r] } else { s.z[r] };
        let positive = |l: f64| l > 0.0 && l.is_finite();
        // S: the rows with a positive warm multiplier; but a contact that sticks (pressed, its
        // cone's slide 0) takes its tangential force along t₁ and t₂ as two free components, the
        // rows of t₁ and t₂ with `w = 0` (no slip), whatever their warm values: a sticking force on
        // one direction leaves the other at a degenerate 0 that a set of positive multipliers
        // would miss. A negative component is the opposite direction's multiplier.
        // A contact (its normal row) that sticks: pressed, its slide 0.
        let sticks =
            |s: &Self, normal: usize| positive(warm(s, normal)) && !positive(warm(s, normal + 5));
        // A free component: the t₁ or t₂ row of a sticking contact.
        let free_component = |s: &Self, r: usize| match s.kinds[r] {
            RowKind::Friction { normal, dir, .. } => dir % 2 == 0 && sticks(s, normal),
            _ => false,
        };
        self.solved.clear();
        let mut free = false;
        for i in 0..m {
            let r = candidate(self, i);
            let member = match self.kinds[r] {
                // Sticking: t₁ and t₂ free; sliding: the pushing directions; unloaded: none (its
                // cone is empty).
                RowKind::Friction { normal, .. } => {
                    let component = free_component(self, r);
                    free |= component;
                    component
                        || (!sticks(self, normal)
                            && positive(warm(self, normal))
                            && positive(warm(self, r)))
                }
                // An unloaded contact's slide is not solved for: it is its skin's tangential
                // speed, set below.
                RowKind::Slide { normal, .. } => {
                    positive(warm(self, normal)) && positive(warm(self, r))
                }
                _ => positive(warm(self, r)),
            };
            if member {
                self.solved.push(r);
                self.zs[self.solved.len() - 1] = warm(self, r).max(0.0);
            }
        }
        let k = self.solved.len();
        let mut report = LcpReport {
            status: LcpStatus::Solved,
            iterations: 0,
            complementarity: 0.0,
            min_w: f64::INFINITY,
            min_z: 0.0,
            warm_started: k > 0,
        };
        if k > 0 {
            self.assemble_sparse(tree, k);
            if free {
                // Every member's `w = 0`: one linear solve; the members that are multipliers
                // must come out ≥ 0, the free components may take either sign.
                if !self
                    .lcp
                    .solve_equalities(&self.m[..k * k], &self.q[..k], &mut self.zs[..k])
                {
                    return None;
                }
                for j in 0..k {
                    let r = self.solved[j];
                    if self.zs[j] < 0.0 && free_component(self, r) {
                        // The opposite direction's row: its `n` and `y` are this one's negated.
                        self.solved[j] = r + 1;
                        self.zs[j] = -self.zs[j];
                        let supp = &self.support[r * nv..r * nv + self.support_len[r]];
                        let y = &mut self.y[j * nv..(j + 1) * nv];
                        for &i in supp {
                            y[i as usize] = -y[i as usize];
                        }
                    } else if self.zs[j].is_nan() || self.zs[j] < 0.0 {
                        return None;
                    }
                    self.ws[j] = 0.0;
                }
            } else {
                report = self.lcp.solve(
                    &self.m[..k * k],
                    &self.q[..k],
                    &mut self.zs[..k],
                    &mut self.ws[..k],
                    &self.config.lcp,
                );
                if report.status != LcpStatus::Solved {
                    return None;
                }
            }
        }
        self.lam[..k].copy_from_slice(&self.zs[..k]);
        self.correction(Some(tree), k, nu);
        if !nu.iter().all(|x| x.is_finite()) {
            return None;
        }
        let tolerance = self.config.lcp.tolerance.abs();
        for i in 0..m {
            let r = candidate(self, i);
            self.lambda_row[r] = 0.0;
        }
        for j in 0..k {
            let r = self.solved[j];
            self.lambda_row[r] = self.zs[j];
            self.w_row[r] = self.ws[j];
            self.position[r] = j;
        }
        // The slide of a contact that carries nothing is its skin's tangential speed: `β = max(0,
        // −d_i ν)` over its four directions, so that every `w_i = d_i ν + β ≥ 0` with `λ_i = 0`
        // and `w_β = μ·0 − 0 = 0` (complementary whatever β).
        for i in 0..m {
            let r = candidate(self, i);
            if let RowKind::Slide { normal, .. } = self.kinds[r] {
                if self.position[r] == NOT_SOLVED && self.lambda_row[normal] == 0.0 {
                    let mut beta: f64 = 0.0;
                    for d in normal + 1..normal + 5 {
                        beta = beta.max(-self.row_velocity(d, nu, 0.0));
                    }
                    self.lambda_row[r] = beta;
                }
            }
        }
        let mut verified = true;
        for i in 0..m {
            let r = candidate(self, i);
            if self.position[r] != NOT_SOLVED {
                continue;
            }
            // Off S: λ_r = 0, so its slack must hold (and NaN never does).
            let w = match self.kinds[r] {
                // The cone: `μ λ_n − Σ_d λ_d`.
                RowKind::Slide { normal, .. } => {
                    let pushed: f64 = self.lambda_row[normal + 1..normal + 5].iter().sum();
                    self.mu[r] * self.lambda_row[normal] - pushed
                }
                kind => {
                    let mut w = self.row_velocity(r, nu, self.bias[r]);
                    // A direction's slack is its velocity plus the cone's slide `β`.
                    if let RowKind::Friction { normal, .. } = kind {
                        w += self.lambda_row[normal + 5];
                    }
                    w
                }
            };
            if w.is_nan() || w < -tolerance {
                verified = false;
                break;
            }
            report.min_w = report.min_w.min(w);
            self.w_row[r] = w;
        }
        for &r in &self.solved[..k] {
            self.position[r] = NOT_SOLVED;
        }
        verified.then_some(report)
    }

    /// `M` and `q` from the tree factor `H = LᵀL` along each row's chains only: with
    /// `y_j = L⁻ᵀ n_jᵀ` (zero outside row `j`'s support, [`TreeLtl::solve_lt_sparse`]),
    /// `M_jk = n_j H⁻¹ n_kᵀ = y_j · y_k`, summed over the shorter support, and
    /// `q_j = b_j + n_j ν_free = b_j + y_j · u` (`ν_free = L⁻¹ u`) over row `j`'s support. No dense
    /// vector of `nv` is solved per row.
    pub(super) fn assemble_sparse(&mut self, tree: &TreeLtl, m: usize) {
        let nv = self.nv;
        for j in 0..m {
            let r = self.solved_row(j);
            let supp = &self.support[r * nv..r * nv + self.support_len[r]];
            let nr = &self.n[r * nv..(r + 1) * nv];
            let y = &mut self.y[j * nv..(j + 1) * nv];
            y.fill(0.0);
            for &i in supp {
                y[i as usize] = nr[i as usize];
            }
            tree.solve_lt_sparse(y, supp);
            let mut qj = self.bias[r];
            for &i in supp {
                qj += y[i as usize] * self.u[i as usize];
            }
            self.q[j] = qj;
        }
        for j in 0..m {
            let rj = self.solved_row(j);
            let yj = &self.y[j * nv..(j + 1) * nv];
            for c in j..m {
                let rc = self.solved_row(c);
                let yc = &self.y[c * nv..(c + 1) * nv];
                // Both are zero outside their own supports: the shorter one holds every product.
                let r = if self.support_len[rc] < self.support_len[rj] {
                    rc
                } else {
                    rj
                };
                let mut s = 0.0;
                for &i in &self.support[r * nv..r * nv + self.support_len[r]] {
                    s += yj[i as usize] * yc[i as usize];
                }
                self.m[j * m + c] = s;
                self.m[c * m + j] = s;
            }
        }
        self.couple_friction(m);
    }

    /// `M` and `q` with the dense factor: `A Nᵀ` one column at a time (faer's multi-column
    /// triangular solve goes through gemm, whose thread-local scratch is allocated on first use in
    /// a thread), then `M = N (A Nᵀ)` symmetrised.
    pub(super) fn assemble_dense(&mut self, solver: &mut Eq10Solver, m: usize) {
        let nv = self.nv;
        for j in 0..m {
            let r = self.solved_row(j);
            self.an[j * nv..(j + 1) * nv].copy_from_slice(&self.n[r * nv..(r + 1) * nv]);
            solver.solve_factored(&mut self.an[j * nv..(j + 1) * nv]);
        }
        for j in 0..m {
            let r = self.solved_row(j);
            let nr = &self.n[r * nv..(r + 1) * nv];
            for c in j..m {
                let ac = &self.an[c * nv..(c + 1) * nv];
                let mut s = 0.0;
                for i in 0..nv {
                    s += nr[i] * ac[i];
                }
                self.m[j * m + c] = s;
                self.m[c * m + j] = s;
            }
            let mut s = self.bias[r];
            for (a, b) in nr.iter().zip(&self.free) {
                s += a * b;
            }
            self.q[j] = s;
        }
        self.couple_friction(m);
    }

    /// The friction cones' entries of the `m`-row LCP being assembled (module doc, "Friction"):
    /// a direction's slack gains the cone's slide `β` (`M_dβ = 1`), and the slide's row is the
    /// cone `μ λ_n − Σ_d λ_d` (`M_βn = μ`, `M_βd = −1`; its `y` is zero, so the rest of its row and
    /// column is already 0). Rows of a cone missing from `solved` are 0 in this LCP.
    fn couple_friction(&mut self, m: usize) {
        if !self.solved[..m].iter().any(|&r| {
            matches!(
                self.kinds[r],
                RowKind::Slide { .. } | RowKind::Friction { .. }
            )
        }) {
            return;
        }
        for j in 0..m {
            self.position[self.solved[j]] = j;
        }
        for j in 0..m {
            let r = self.solved[j];
            match self.kinds[r] {
                RowKind::Friction { normal, .. } => {
                    let p = self.position[normal + 5];
                    if p != NOT_SOLVED {
                        self.m[j * m + p] = 1.0;
                    }
                }
                RowKind::Slide { normal, .. } => {
                    let p = self.position[normal];
                    if p != NOT_SOLVED {
                        self.m[j * m + p] = self.mu[r];
                    }
                    for d in 1..5 {
                        let p = self.position[normal + d];
                        if p != NOT_SOLVED {
                            self.m[j * m + p] = -1.0;
                        }
                    }
                }
                _ => {}
            }
        }
        for j in 0..m {
            self.position[self.solved[j]] = NOT_SOLVED;
        }
    }

    /// The answer of the LCP on the `k` rows of `solved` (in `z`, `w`) by row, into `lambda_row`
    /// and `w_row`.
    pub(super) fn scatter(&mut self, k: usize) {
        for j in 0..k {
            let r = self.solved[j];
            self.lambda_row[r] = self.z[j];
            self.w_row[r] = self.w[j];
        }
    }

    /// `ν = ν_free + A Nᵀ λ` into `nu` for the multipliers `lam[..m]` of the `m` rows last solved
    /// (`solved`), recorded in `applied` for [`Self::power`]; a multiplier that is not positive and
    /// finite adds nothing, and with none `nu` is `ν_free` ([`Self::no_correction`]). With the tree
    /// factor `ν = L⁻¹ (u + Σ_j λ_j y_j)`: one triangular solve for eq. 10's velocity and the
    /// correction together, whatever the number of rows.
    pub(super) fn correction(&mut self, tree: Option<&TreeLtl>, m: usize, nu: &mut [f64]) {
        let nv = self.nv;
        let positive = |l: f64| l > 0.0 && l.is_finite();
        if !self.lam[..m].iter().any(|&l| positive(l)) {
            self.no_correction(tree, nu);
            return;
        }
        self.applied.clear();
        self.applied_lambda.clear();
        nu.copy_from_slice(if tree.is_some() { &self.u } else { &self.free });
        for j in 0..m {
            let l = self.lam[j];
            let r = self.solved_row(j);
            // The cone's slide is a speed, not a force.
            if !positive(l) || matches!(self.kinds[r], RowKind::Slide { .. }) {
                continue;
            }
            self.applied.push(r);
            self.applied_lambda.push(l);
            match tree {
                Some(_) => {
                    let y = &self.y[j * nv..(j + 1) * nv];
                    for &i in &self.support[r * nv..r * nv + self.support_len[r]] {
                        nu[i as usize] += l * y[i as usize];
                    }
                }
                None => {
                    let col = &self.an[j * nv..(j + 1) * nv];
                    for (d, a) in nu.iter_mut().zip(col) {
                        *d += a * l;
                    }
                }
            }
        }
        if let Some(tree) = tree {
            tree.solve_l_in_place(nu);
        }
    }

    /// No correction: nothing applied, and `ν_free` into `nu`: `L⁻¹ u` when it was given half
    /// solved (the same operations as eq. 10's own solve, so bit for bit its ν), else `ν_free` as
    /// given.
    pub(super) fn no_correction(&mut self, tree: Option<&TreeLtl>, nu: &mut [f64]) {
        self.applied.clear();
        self.applied_lambda.clear();
        match (tree, self.given) {
            (Some(tree), Eq10Solution::Half) => {
                nu.copy_from_slice(&self.u);
                tree.solve_l_in_place(nu);
            }
            _ => nu.copy_from_slice(&self.free),
        }
    }
}
