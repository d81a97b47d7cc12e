//! Featherstone's tree-structured `LᵀL` factorisation of eq. 10's matrix ("Efficient
//! factorization of the joint-space inertia matrix for branched kinematic trees", IJRR 2005): no fill
//! along the kinematic tree, assembled straight into the support rows.

use super::*;

/// Featherstone's `H = LᵀL` factorisation of a symmetric positive definite matrix with the sparsity
/// of a kinematic tree (IJRR 2005, Table 2 / RBDA Table 6.3): `H_ij ≠ 0` only when dof `j` is dof
/// `i` or one of its ancestors (or the reverse). `L` is lower triangular with the same sparsity, so
/// the factorisation fills nothing in. Storage is one row per dof, `[H_ii, H_iλ(i), H_iλ²(i), ...]`
/// (the dof and then its ancestors up to the root), sized at construction; nothing allocates after.
#[derive(Debug, Clone)]
pub struct TreeLtl {
    /// `λ(i)`, the parent dof, `usize::MAX` at the root.
    parent: Vec<usize>,
    /// Number of ancestors of each dof.
    depth: Vec<usize>,
    /// Start of each dof's row in `data`.
    offset: Vec<usize>,
    /// In `data`'s layout: at `offset[k] + p` (`p` in `1..=depth[k]`), the start of the row of
    /// `k`'s ancestor at distance `p`, the row [`Self::factor`] updates from entry `p` of row `k`
    /// (at `offset[k]`, unused). Walking `parent` and `offset` per entry cost as much as the
    /// arithmetic.
    ancestor_row: Vec<usize>,
    data: Vec<f64>,
    /// True when every parent dof precedes its children (the factorisation needs it).
    pub(crate) ordered: bool,
}

const NO_PARENT: usize = usize::MAX;

impl TreeLtl {
    /// The sparsity of `model`: dof `v+k` of a joint has parent `v+k-1`, its first dof the last dof
    /// of the nearest ancestor joint that has any.
    pub fn new(model: &Model) -> TreeLtl {
        let n = model.nv;
        let mut parent = vec![NO_PARENT; n];
        for j in &model.joints {
            let nv = j.kind.nv();
            if nv == 0 {
                continue;
            }
            parent[j.v_index] = model.support[j.parent_link]
                .last()
                .map(|&a| model.joints[a].v_index + model.joints[a].kind.nv() - 1)
                .unwrap_or(NO_PARENT);
            for k in 1..nv {
                parent[j.v_index + k] = j.v_index + k - 1;
            }
        }
        let ordered = parent
            .iter()
            .enumerate()
            .all(|(i, &p)| p == NO_PARENT || p < i);
        let mut depth = vec![0; n];
        let mut offset = vec![0; n];
        let mut len = 0;
        for i in 0..n {
            if ordered && parent[i] != NO_PARENT {
                depth[i] = depth[parent[i]] + 1;
            }
            offset[i] = len;
            len += depth[i] + 1;
        }
        let mut ancestor_row = vec![0; len];
        for k in 0..n {
            ancestor_row[offset[k]] = offset[k];
            let mut i = parent[k];
            for p in 1..=depth[k] {
                ancestor_row[offset[k] + p] = offset[i];
                i = parent[i];
            }
        }
        TreeLtl {
            parent,
            depth,
            offset,
            ancestor_row,
            data: vec![0.0; len],
            ordered,
        }
    }

    /// Size of the matrix.
    pub fn dim(&self) -> usize {
        self.parent.len()
    }

    /// Whether dof `j` is dof `i` or an ancestor of it.
    pub fn is_ancestor_or_self(&self, j: usize, mut i: usize) -> bool {
        while i != NO_PARENT && i >= j {
            if i == j {
                return true;
            }
            i = self.parent[i];
        }
        false
    }

    /// Sets every stored entry to zero.
    pub fn clear(&mut self) {
        self.data.fill(0.0);
    }

    /// Number of ancestors of dof `i` (0 for an index out of range).
    #[inline]
    pub fn depth(&self, i: usize) -> usize {
        self.depth.get(i).copied().unwrap_or(0)
    }

    /// The stored row of dof `i`: `[H_ii, H_iλ(i), H_iλ²(i), ...]`, `depth(i) + 1` entries.
    #[inline]
    pub fn row_mut(&mut self, i: usize) -> &mut [f64] {
        match (self.offset.get(i), self.depth.get(i)) {
            (Some(&o), Some(&d)) => &mut self.data[o..=o + d],
            _ => &mut [],
        }
    }

    /// `H_ij += v` (and `H_ji`), for `j` equal to `i` or an ancestor of it. Other pairs are outside
    /// the pattern and ignored.
    #[inline]
    pub fn add(&mut self, i: usize, j: usize, v: f64) {
        if let (Some(&di), Some(&dj)) = (self.depth.get(i), self.depth.get(j)) {
            if di >= dj {
                self.data[self.offset[i] + di - dj] += v;
            }
        }
    }

    /// `H_ij` for `j` equal to `i` or an ancestor of it (or `L_ij` after [`Self::factor`]); zero
    /// outside the pattern.
    pub fn get(&self, i: usize, j: usize) -> f64 {
        let (lo, hi) = if i >= j { (j, i) } else { (i, j) };
        if hi >= self.dim() || !self.is_ancestor_or_self(lo, hi) {
            return 0.0;
        }
        self.data[self.offset[hi] + self.depth[hi] - self.depth[lo]]
    }

    /// Factors `H = LᵀL` in place. Errors with the dof whose pivot is not positive (or not finite).
    pub fn factor(&mut self) -> Result<(), usize> {
        let n = self.dim();
        for k in (0..n).rev() {
            let (d, start) = (self.depth[k], self.offset[k]);
            let (before, row_k) = self.data.split_at_mut(start);
            let row_k = &mut row_k[..=d];
            let pivot = row_k[0];
            if !(pivot > 0.0 && pivot.is_finite()) {
                return Err(k);
            }
            let s = pivot.sqrt();
            row_k[0] = s;
            let inv = 1.0 / s;
            for x in row_k[1..].iter_mut() {
                *x *= inv;
            }
            // H_ij -= L_ki L_kj for i an ancestor of k at distance p and j = i or an ancestor of i:
            // row i holds exactly the tail of row k from p on, so the update is one contiguous axpy.
            let rows = &self.ancestor_row[start + 1..=start + d];
            for (p, &ri) in (1..=d).zip(rows) {
                let tail = &row_k[p..];
                let a = tail[0];
                for (x, t) in before[ri..ri + tail.len()].iter_mut().zip(tail) {
                    *x -= a * t;
                }
            }
        }
        Ok(())
    }

    /// Solves `H x = b` in place with the factor of the last successful [`Self::factor`]:
    /// `Lᵀ y = b` from the leaves up, then `L x = y` from the root down.
    pub fn solve_in_place(&self, b: &mut [f64]) {
        if b.len() < self.dim() {
            return;
        }
        self.solve_lt_in_place(b);
        self.solve_l_in_place(b);
    }

    /// `Lᵀ y = b` in place (the first half of [`Self::solve_in_place`]), from the leaves up.
    pub fn solve_lt_in_place(&self, b: &mut [f64]) {
        let n = self.dim();
        if b.len() < n {
            return;
        }
        for k in (0..n).rev() {
            self.lt_eliminate(b, k);
        }
    }

    /// One column of the `Lᵀ` back-substitution: `y_k = b_k / L_kk`, then `b_i −= L_ki y_k` for each
    /// ancestor `i` of `k` (the only rows column `k` of `Lᵀ` reaches).
    #[inline]
    fn lt_eliminate(&self, b: &mut [f64], k: usize) {
        let row = &self.data[self.offset[k]..=self.offset[k] + self.depth[k]];
        let y = b[k] / row[0];
        b[k] = y;
        let mut i = self.parent[k];
        for l in &row[1..] {
            b[i] -= l * y;
            i = self.parent[i];
        }
    }

    /// `b ← L b` in place, from the leaves up (each row reads only its ancestors, not yet
    /// overwritten): the inverse of [`Self::solve_l_in_place`], which turns a solved velocity
    /// `ν = L⁻¹ u` back into its half-solved `u` (the constraint stage, with eq. 3's velocity).
    pub fn mul_l_in_place(&self, b: &mut [f64]) {
        let n = self.dim();
        if b.len() < n {
            return;
        }
        for k in (0..n).rev() {
            let row = &self.data[self.offset[k]..=self.offset[k] + self.depth[k]];
            let mut s = row[0] * b[k];
            let mut j = self.parent[k];
            for l in &row[1..] {
                s += l * b[j];
                j = self.parent[j];
            }
            b[k] = s;
        }
    }

    /// `L x = y` in place (the second half of [`Self::solve_in_place`]), from the root down.
    pub fn solve_l_in_place(&self, b: &mut [f64]) {
        let n = self.dim();
        if b.len() < n {
            return;
        }
        for k in 0..n {
            let row = &self.data[self.offset[k]..=self.offset[k] + self.depth[k]];
            let mut s = b[k];
            let mut j = self.parent[k];
            for l in &row[1..] {
                s -= l * b[j];
                j = self.parent[j];
            }
            b[k] = s / row[0];
        }
    }

    /// `Lᵀ y = b` in place for a `b` that is zero outside `support`, a set of dofs closed under
    /// [`Self::parent`] listed in decreasing order (one or two chains from the root, as
    /// [`Self::chain_union`] builds them). `y` is zero outside `support` too: row `k` of `Lᵀ`
    /// reaches only `k`'s ancestors (Featherstone, IJRR 2005, §5: a back-substitution with `Lᵀ`
    /// keeps the sparsity of a branch). Costs `Σ_{k ∈ support} depth(k)` instead of the whole tree's.
    pub fn solve_lt_sparse(&self, b: &mut [f64], support: &[u32]) {
        for &k in support {
            self.lt_eliminate(b, k as usize);
        }
    }

    /// `λ(i)`, the parent dof of `i`; `None` at a root (or for an index out of range).
    pub fn parent(&self, i: usize) -> Option<usize> {
        self.parent.get(i).copied().filter(|&p| p != NO_PARENT)
    }

    /// Writes into `out`, in decreasing order, the dofs of the chains from `a` and from `b` up to the
    /// root (the union; a shared tail once), and returns how many. `None` adds no chain. `out` must
    /// hold `dim()` entries; nothing allocates.
    pub fn chain_union(&self, a: Option<usize>, b: Option<usize>, out: &mut [u32]) -> usize {
        let n = self.dim();
        let valid = |x: Option<usize>| x.filter(|&x| x < n).unwrap_or(NO_PARENT);
        let (mut a, mut b) = (valid(a), valid(b));
        let mut len = 0;
        // Walk both chains down the index order: the larger index is never an ancestor of the
        // smaller one, so it is emitted and replaced by its parent; equal indices are the shared tail.
        loop {
            let k = match (a == NO_PARENT, b == NO_PARENT) {
                (true, true) => break,
                (false, true) => a,
                (true, false) => b,
                (false, false) => a.max(b),
            };
            if len < out.len() {
                out[len] = k as u32;
                len += 1;
            }
            if a == k {
                a = self.parent[a];
            }
            if b == k {
                b = self.parent[b];
            }
        }
        len
    }
}
