//! Small dense kernels: residuals, compensated dot products, LU with partial pivoting and Cholesky,
//! on row-major slices, allocation-free. The LCP solver's active-set blocks and the priority
//! stage's level systems use them.

/// `w = M z + q` with compensated dot products, over the columns in `support` (all when `None`).
pub(crate) fn residual(m: &[f64], q: &[f64], z: &[f64], w: &mut [f64], support: Option<&[usize]>) {
    let n = q.len();
    for i in 0..n {
        let row = &m[i * n..(i + 1) * n];
        w[i] = match support {
            Some(s) => dot2(q[i], s.iter().map(|&j| (row[j], z[j]))),
            None => dot2(q[i], row.iter().copied().zip(z.iter().copied())),
        };
    }
}

/// `init + Σ a_k b_k` in twice the working precision (algorithm Dot2 of Ogita, Rump and Oishi,
/// 2005): error-free products by fused multiply-add, error-free sums by TwoSum.
pub(crate) fn dot2(init: f64, terms: impl Iterator<Item = (f64, f64)>) -> f64 {
    let mut s = init;
    let mut c = 0.0;
    for (a, b) in terms {
        let p = a * b;
        let ep = a.mul_add(b, -p);
        let t = s + p;
        let bb = t - s;
        let es = (s - (t - bb)) + (p - bb);
        s = t;
        c += ep + es;
    }
    s + c
}

pub(crate) fn max_abs(v: &[f64]) -> f64 {
    v.iter().fold(0.0f64, |a, x| a.max(x.abs()))
}

/// In-place LU factorisation with partial pivoting of the k×k row-major `a`; `perm[i]` is the
/// original row of row i. False if a pivot is zero or negligible against the matrix's scale.
pub(crate) fn lu_factor(a: &mut [f64], perm: &mut [usize], k: usize) -> bool {
    let scale = max_abs(a);
    if scale == 0.0 {
        return false;
    }
    let tiny = scale * 1e-15;
    for (i, p) in perm.iter_mut().enumerate() {
        *p = i;
    }
    for c in 0..k {
        let mut p = c;
        for r in c + 1..k {
            if a[r * k + c].abs() > a[p * k + c].abs() {
                p = r;
            }
        }
        if a[p * k + c].abs() <= tiny {
            return false;
        }
        if p != c {
            for j in 0..k {
                a.swap(c * k + j, p * k + j);
            }
            perm.swap(c, p);
        }
        let piv = a[c * k + c];
        let (upper, lower) = a.split_at_mut((c + 1) * k);
        let prow = &upper[c * k..];
        for row in lower.chunks_exact_mut(k) {
            let f = row[c] / piv;
            row[c] = f;
            if f != 0.0 {
                for j in c + 1..k {
                    row[j] -= f * prow[j];
                }
            }
        }
    }
    true
}

/// Solves `L Lᵀ x = b` for the k×k row-major lower factor `l`.
pub(crate) fn cholesky_solve(l: &[f64], k: usize, b: &[f64], x: &mut [f64]) {
    cholesky_solve_leading(l, k, k, b, x);
}

/// Solves `L Lᵀ x = b` for the leading `k x k` block of the row-major lower factor `l` whose rows
/// are `stride` long (a leading block's factor is the leading block of the factor).
pub(crate) fn cholesky_solve_leading(l: &[f64], stride: usize, k: usize, b: &[f64], x: &mut [f64]) {
    forward_leading(l, stride, k, b, x);
    backward_leading_in_place(l, stride, k, x);
}

/// Solves `L x = b` for the leading `k x k` block of the row-major lower factor `l` (rows `stride`
/// long).
pub(crate) fn forward_leading(l: &[f64], stride: usize, k: usize, b: &[f64], x: &mut [f64]) {
    for i in 0..k {
        let row = &l[i * stride..i * stride + i];
        let mut s = b[i];
        for (lij, xj) in row.iter().zip(&x[..i]) {
            s -= lij * xj;
        }
        x[i] = s / l[i * stride + i];
    }
}

/// Solves `Lᵀ x = b` in place (`x` holds `b`) for the leading `k x k` block of the row-major lower
/// factor `l` (rows `stride` long).
pub(crate) fn backward_leading_in_place(l: &[f64], stride: usize, k: usize, x: &mut [f64]) {
    for i in (0..k).rev() {
        let mut s = x[i];
        for j in i + 1..k {
            s -= l[j * stride + i] * x[j];
        }
        x[i] = s / l[i * stride + i];
    }
}

/// `A = LLᵀ` in place on the lower triangle of the row-major `n x n` `a`; false when a pivot is
/// not positive and finite.
pub(crate) fn cholesky_factor(a: &mut [f64], n: usize) -> bool {
    for j in 0..n {
        let mut s = a[j * n + j];
        for k in 0..j {
            s -= a[j * n + k] * a[j * n + k];
        }
        if !(s > 0.0 && s.is_finite()) {
            return false;
        }
        let l = s.sqrt();
        a[j * n + j] = l;
        for i in j + 1..n {
            let mut s = a[i * n + j];
            for k in 0..j {
                s -= a[i * n + k] * a[j * n + k];
            }
            a[i * n + j] = s / l;
        }
    }
    true
}

/// Solves `A x = b` from the factors of [`lu_factor`].
pub(crate) fn lu_solve(lu: &[f64], perm: &[usize], k: usize, b: &[f64], x: &mut [f64]) {
    for i in 0..k {
        let mut s = b[perm[i]];
        for j in 0..i {
            s -= lu[i * k + j] * x[j];
        }
        x[i] = s;
    }
    for i in (0..k).rev() {
        let mut s = x[i];
        for j in i + 1..k {
            s -= lu[i * k + j] * x[j];
        }
        x[i] = s / lu[i * k + i];
    }
}
