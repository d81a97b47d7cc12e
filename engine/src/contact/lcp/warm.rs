//! The warm start's shortcut: the incoming active set solved by one small factorisation and checked
//! against every row, and the polish of an answer's support.

use super::*;

impl LcpSolver {
    /// The active-set shortcut of a warm start: with `S = {i : z_i > 0}` of the incoming `z`, solves
    /// `M_SS z_S = −q_S` by Cholesky (LU when the block is not symmetric; with the polish's
    /// refinement) and accepts the answer when it
    /// solves the LCP: `z_S > 0`, `w = M z + q ≥ −tolerance` off S and `|z_i w_i| ≤ tolerance`. That
    /// is the answer Lemke's method reaches from the same basis (a complementary feasible basis
    /// needs no pivot), without building the basis inverse (`O(n²)` per warm pivot). Declines (and
    /// leaves `z` untouched) when S is empty, when a pivot of the factorisation is small against
    /// its diagonal (the warm start's own test, [`WARM_SCHUR_RATIO`]: a nearly dependent set is left
    /// to the pivoting), or when the answer does not solve the problem (the active set changed).
    pub(super) fn warm_active_set(
        &mut self,
        m: &[f64],
        q: &[f64],
        z: &mut [f64],
        w: &mut [f64],
        alpha: f64,
        tolerance: f64,
    ) -> Option<LcpReport> {
        let n = q.len();
        let mut k = 0;
        for (j, &zj) in z.iter().enumerate() {
            if zj > 0.0 && zj.is_finite() {
                self.support[k] = j;
                k += 1;
            }
        }
        if k == 0 {
            return None;
        }
        let s = &self.support[..k];
        // A symmetric block (contacts and limits alone) is factored by Cholesky, whose pivots
        // test the set's independence; a block with friction's cone rows is not symmetric
        // (`constraints`' module doc, "Friction") and is factored by LU with partial pivoting.
        let symmetric = s
            .iter()
            .enumerate()
            .all(|(a, &i)| s[..a].iter().all(|&j| m[i * n + j] == m[j * n + i]));
        let factored = if symmetric {
            self.warm_cholesky(m, n, k, alpha)
        } else {
            self.factor_block_lu(m, n, k)
        };
        if !factored {
            return None;
        }
        self.solve_refined(m, q, k, symmetric);
        let s = &self.support[..k];
        if !self.tmp[..k].iter().all(|&v| v > 0.0 && v.is_finite()) {
            return None;
        }
        // w = M z + q (compensated, as the polish's), checked before z is written.
        // S is in increasing order: `a` walks it beside i. Off S only the sign of w matters (z_i = 0),
        // so a plain dot product does; on S, w_i ~ 0 and the compensated one keeps z_i w_i tiny.
        let mut a = 0;
        for i in 0..n {
            let row = &m[i * n..(i + 1) * n];
            let terms = s.iter().zip(&self.tmp[..k]).map(|(&j, &v)| (row[j], v));
            let (wi, zi) = if a < k && s[a] == i {
                a += 1;
                (dot2(q[i], terms), self.tmp[a - 1])
            } else {
                (terms.fold(q[i], |acc, (x, v)| acc + x * v), 0.0)
            };
            if !(wi >= -tolerance && (zi * wi).abs() <= tolerance) {
                return None;
            }
            self.rhs[i] = wi;
        }
        z.fill(0.0);
        for (a, &j) in s.iter().enumerate() {
            z[j] = self.tmp[a];
        }
        w.copy_from_slice(&self.rhs[..n]);
        let report = finish(LcpStatus::Solved, 0, true, z, w, tolerance);
        (report.status == LcpStatus::Solved).then_some(report)
    }

    /// Solves `M z = −q` (`n = q.len()`, `M` row-major `n x n`) by LU with partial pivoting and the
    /// polish's two steps of compensated refinement: the warm set of a constraint stage whose every
    /// member is an equality. False (and `z` unspecified) when `M` is singular, too large or the
    /// answer is not finite. Allocation-free.
    pub fn solve_equalities(&mut self, m: &[f64], q: &[f64], z: &mut [f64]) -> bool {
        let n = q.len();
        if n == 0 || n > self.capacity || m.len() != n * n || z.len() != n {
            return n == 0;
        }
        for (i, s) in self.support[..n].iter_mut().enumerate() {
            *s = i;
        }
        if !self.factor_block_lu(m, n, n) {
            return false;
        }
        self.solve_refined(m, q, n, false);
        z.copy_from_slice(&self.tmp[..n]);
        z.iter().all(|v| v.is_finite())
    }

    /// `M_SS` of the `k` indices in `support` (`M` row-major `n x n`) into `lu`, factored by LU
    /// with partial pivoting; false when it is singular.
    fn factor_block_lu(&mut self, m: &[f64], n: usize, k: usize) -> bool {
        let s = &self.support[..k];
        let lu = &mut self.lu[..k * k];
        for (a, &i) in s.iter().enumerate() {
            for (b, &j) in s.iter().enumerate() {
                lu[a * k + b] = m[i * n + j];
            }
        }
        lu_factor(lu, &mut self.perm[..k], k)
    }

    /// `M_SS x = −q_S` for the `k` indices in `support` from the factor in `lu` (Cholesky's `L`
    /// when `cholesky`, else [`Self::factor_block_lu`]'s), with [`REFINE_STEPS`] steps of
    /// iterative refinement whose residuals use the compensated dot product; `x` into `tmp[..k]`.
    fn solve_refined(&mut self, m: &[f64], q: &[f64], k: usize, cholesky: bool) {
        let n = q.len();
        let solve = |lu: &[f64], perm: &[usize], b: &[f64], x: &mut [f64]| {
            if cholesky {
                cholesky_solve(lu, k, b, x)
            } else {
                lu_solve(lu, perm, k, b, x)
            }
        };
        let s = &self.support[..k];
        for (a, &i) in s.iter().enumerate() {
            self.rhs[a] = -q[i];
        }
        solve(
            &self.lu[..k * k],
            &self.perm[..k],
            &self.rhs[..k],
            &mut self.tmp[..k],
        );
        for _ in 0..REFINE_STEPS {
            for (a, &i) in s.iter().enumerate() {
                let row = &m[i * n..(i + 1) * n];
                self.rhs[a] = -dot2(
                    q[i],
                    s.iter().zip(&self.tmp[..k]).map(|(&j, &v)| (row[j], v)),
                );
            }
            solve(
                &self.lu[..k * k],
                &self.perm[..k],
                &self.rhs[..k],
                &mut self.sol[..k],
            );
            for a in 0..k {
                self.tmp[a] += self.sol[a];
            }
        }
    }

    /// `M_SS = L Lᵀ` into `lu` (row-major) for the `k` indices in `support`; false when a pivot is
    /// small against its diagonal (a nearly dependent set, [`WARM_SCHUR_RATIO`]) or not positive.
    fn warm_cholesky(&mut self, m: &[f64], n: usize, k: usize, alpha: f64) -> bool {
        let s = &self.support[..k];
        let l = &mut self.lu[..k * k];
        for a in 0..k {
            for b in 0..=a {
                let mut v = m[s[a] * n + s[b]];
                for c in 0..b {
                    v -= l[a * k + c] * l[b * k + c];
                }
                if a == b {
                    let diagonal = m[s[a] * n + s[a]].abs();
                    let floor = (WARM_PIVOT_TOL * alpha).max(WARM_SCHUR_RATIO * diagonal);
                    if v.is_nan() || v <= floor {
                        return false;
                    }
                    l[a * k + a] = v.sqrt();
                } else {
                    l[a * k + b] = v / l[b * k + b];
                }
            }
        }
        true
    }

    /// Solves `M_SS z_S = -q_S` for the basic set S from the original data, with refinement; indices
    /// whose value comes out negative (degenerate zeros) leave S and it is solved again. Writes `z`
    /// (zero off S) and leaves S in `support` (and in `row_of`). False if `M_SS` is singular, in which
    /// case `z` holds the pivoting's values.
    pub(super) fn polish(
        &mut self,
        m: &[f64],
        q: &[f64],
        z: &mut [f64],
        n: usize,
        scale: Scale,
    ) -> bool {
        self.basic_z(z, n, scale);
        loop {
            let mut k = 0;
            for j in 0..n {
                if self.row_of[n + j] != NONBASIC {
                    self.support[k] = j;
                    k += 1;
                }
            }
            if k == 0 {
                z[..n].fill(0.0);
                return true;
            }
            if !self.factor_block_lu(m, n, k) {
                return false;
            }
            self.solve_refined(m, q, k, false);
            let s = &self.support[..k];
            if !self.tmp[..k].iter().all(|v| v.is_finite()) {
                return false;
            }
            let mut dropped = false;
            for (a, &j) in s.iter().enumerate() {
                if self.tmp[a] < 0.0 {
                    self.row_of[n + j] = NONBASIC;
                    dropped = true;
                }
            }
            if !dropped {
                z[..n].fill(0.0);
                for (a, &j) in s.iter().enumerate() {
                    z[j] = self.tmp[a];
                }
                return true;
            }
        }
    }
}
