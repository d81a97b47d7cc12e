//! Eq. 10: the velocity of the first-order manikin `(B_a + Σ JᵀB_cJ) ν = Σ Jᵀ(K e + B_c ξ_t) + Γ`,
//! assembled on the support rows and solved by the tree factor (faer's dense Cholesky as oracle and
//! fallback).

use super::*;

/// The eq. 10 solver: assembles `H = B_a + Σ JᵀB_cJ` and `Σ Jᵀ(K e + B_c v_d) + Γ_g`, factors H by
/// Cholesky and solves for ν, all in storage sized at construction. `H` is assembled on the
/// points' support columns only, into the tree storage of [`TreeLtl`], and factored there (or copied
/// into a dense faer matrix with [`Eq10Factorization::DenseFaer`]).
pub struct Eq10Solver {
    /// Diagonal of `B_a` (eq. 2), one entry per velocity index (N·m·s/rad or N·s/m).
    pub joint_damping: Vec<f64>,
    /// Gravitational acceleration (world, m/s²) whose torque `Γ_g` is added; `None`: no gravity.
    pub gravity: Option<Vector3<f64>>,
    factorization: Eq10Factorization,
    tree: TreeLtl,
    /// Dense copy for [`Eq10Factorization::DenseFaer`] (0 x 0 otherwise).
    h: Mat<f64>,
    rhs: Vec<f64>,
    stack: MemBuffer,
    /// Subtree masses and first moments, for the gravity torque.
    sub_m: Vec<f64>,
    sub_mc: Vec<Vector3<f64>>,
}

/// What [`Eq10Solver::solve_half`] wrote.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Eq10Solution {
    /// The velocity ν_free of eq. 10 (or of eq. 3, with the task priority).
    Velocity,
    /// `u = L⁻ᵀ r` with the tree factor `H = LᵀL`: `ν_free = L⁻¹ u`.
    Half,
}

/// Why eq. 10 could not be solved this evaluation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum SolveError {
    /// The Cholesky factorisation met a pivot that is not positive (the dof index).
    #[error("the matrix of eq. 10 is not positive definite (pivot {0}); an input is not finite")]
    NotPositiveDefinite(usize),
    /// The solved velocity ν has a NaN or infinite entry.
    #[error("the velocity of eq. 10 is not finite")]
    NonFinite,
}

impl Eq10Solver {
    /// With the tree factorisation ([`Eq10Factorization::Tree`]).
    pub fn new(
        model: &Model,
        joint_damping: Vec<f64>,
        gravity: Option<Vector3<f64>>,
    ) -> Eq10Solver {
        Eq10Solver::with_factorization(model, joint_damping, gravity, Eq10Factorization::Tree)
    }

    /// With the given factorisation; `Tree` falls back to `DenseFaer` when the model's dof order
    /// does not put every parent before its children (never for [`Model`]'s own ordering).
    pub fn with_factorization(
        model: &Model,
        joint_damping: Vec<f64>,
        gravity: Option<Vector3<f64>>,
        factorization: Eq10Factorization,
    ) -> Eq10Solver {
        let n = model.nv;
        let tree = TreeLtl::new(model);
        let factorization = if tree.ordered {
            factorization
        } else {
            Eq10Factorization::DenseFaer
        };
        let (h, req) = match factorization {
            Eq10Factorization::Tree => (Mat::zeros(0, 0), faer::dyn_stack::StackReq::EMPTY),
            Eq10Factorization::DenseFaer => (
                Mat::zeros(n, n),
                factor::cholesky_in_place_scratch::<f64>(n, Par::Seq, Default::default())
                    .or(solve::solve_in_place_scratch::<f64>(n, 1, Par::Seq)),
            ),
        };
        Eq10Solver {
            joint_damping,
            gravity,
            factorization,
            tree,
            h,
            rhs: vec![0.0; n],
            stack: MemBuffer::new(req),
            sub_m: vec![0.0; model.links.len()],
            sub_mc: vec![Vector3::zeros(); model.links.len()],
        }
    }

    /// The factorisation in use.
    pub fn factorization(&self) -> Eq10Factorization {
        self.factorization
    }

    /// Evaluates eq. 9-10 at the poses in `kin` (already forward-computed for the configuration) and
    /// writes ν. `targets[i]` drives `points[i]`, advanced by `tau`; `states[i]` receives the point's
    /// pose, error and (after the solve) twist and wrench. `extra_tau`, when given, is added to the
    /// generalized force (the projected internal potential).
    #[allow(clippy::too_many_arguments)]
    pub fn solve(
        &mut self,
        model: &Model,
        kin: &Kinematics,
        points: &mut [ControlPoint],
        targets: &[Target],
        tau: f64,
        states: &mut [PointState],
        extra_tau: Option<&[f64]>,
        nu: &mut [f64],
    ) -> Result<(), SolveError> {
        let solution = self.solve_half(model, kin, points, targets, tau, states, extra_tau, nu)?;
        self.finish(solution, points, targets, states, nu)
    }

    /// Completes [`Self::solve_half`]: `ν = L⁻¹ u` when `nu` holds `u`, then the points' twists and
    /// wrenches ([`port_wrenches`]).
    pub fn finish(
        &self,
        solution: Eq10Solution,
        points: &[ControlPoint],
        targets: &[Target],
        states: &mut [PointState],
        nu: &mut [f64],
    ) -> Result<(), SolveError> {
        if solution == Eq10Solution::Half {
            self.tree.solve_l_in_place(nu);
        }
        port_wrenches(points, targets, states, nu)
    }

    /// What every solve of eq. 10 starts with, without its matrix: each point's Jacobian
    /// (`ControlPoint::update_jacobian`), pose and error (eq. 9) into `states`, and returns the
    /// generalized torque `Γ = Γ_g + extra_tau` (gravity and the internal torque). For the
    /// priority stage's task-space first level.
    #[allow(clippy::too_many_arguments)]
    pub fn prepare(
        &mut self,
        model: &Model,
        kin: &Kinematics,
        points: &mut [ControlPoint],
        targets: &[Target],
        tau: f64,
        states: &mut [PointState],
        extra_tau: Option<&[f64]>,
    ) -> &[f64] {
        point_states(model, kin, points, targets, tau, states);
        self.rhs.fill(0.0);
        self.add_internal(model, kin, extra_tau);
        &self.rhs
    }

    /// Adds `Γ_g + extra_tau` (gravity, the internal torque) to the right side.
    fn add_internal(&mut self, model: &Model, kin: &Kinematics, extra_tau: Option<&[f64]>) {
        if let Some(g) = self.gravity {
            self.add_gravity(model, kin, &g);
        }
        if let Some(t) = extra_tau {
            for (r, x) in self.rhs.iter_mut().zip(t) {
                *r += x;
            }
        }
    }

    /// [`Self::solve`] up to its last triangular solve, for the constraint stage. With the tree
    /// factor `H = LᵀL`, writes `u = L⁻ᵀ r` (r eq. 10's right side) into `nu` and returns
    /// [`Eq10Solution::Half`]: `ν_free = L⁻¹ u` is not formed, the constraint stage forms
    /// `ν = L⁻¹ (u + Σ λ_j y_j)` once. With the dense factor, writes ν_free and returns
    /// [`Eq10Solution::Velocity`]. Either way the points' twists and wrenches are left to
    /// [`port_wrenches`] on the final ν (their poses and errors are set).
    #[allow(clippy::too_many_arguments)]
    pub fn solve_half(
        &mut self,
        model: &Model,
        kin: &Kinematics,
        points: &mut [ControlPoint],
        targets: &[Target],
        tau: f64,
        states: &mut [PointState],
        extra_tau: Option<&[f64]>,
        nu: &mut [f64],
    ) -> Result<Eq10Solution, SolveError> {
        let n = model.nv;
        self.tree.clear();
        self.rhs.fill(0.0);
        for i in 0..n {
            self.tree.add(i, i, self.joint_damping[i]);
        }
        point_states(model, kin, points, targets, tau, states);
        for ((cp, tg), st) in points.iter().zip(targets).zip(states.iter()) {
            if tg.weight <= 0.0 {
                continue;
            }
            let k = cp.spec.stiffness * tg.weight;
            let b = cp.spec.coupling_damping * tg.weight;
            // Σ Jᵀ B_c J (eq. 10's left side), on the point's support columns only: they form one
            // chain from the root, so every pair (later, earlier) is (dof, ancestor) and lies in the
            // tree pattern.
            // Column ka is the dof at depth ka, so its row holds columns ka, ka-1, ..., 0 in order.
            let jac = &cp.jacobian;
            for (ka, (a, &ia)) in jac.cols.iter().zip(&jac.v_indices).enumerate() {
                let ba = b.component_mul(a);
                if self.tree.depth(ia) == ka {
                    let row = self.tree.row_mut(ia);
                    for (h, c) in row.iter_mut().zip(jac.cols[..=ka].iter().rev()) {
                        *h += ba.dot(c);
                    }
                } else {
                    for (c, &ic) in jac.cols[..=ka].iter().zip(&jac.v_indices[..=ka]) {
                        self.tree.add(ia, ic, ba.dot(c));
                    }
                }
            }
            // Σ Jᵀ (K e + B_c v_d) (eq. 10's right side).
            let f = k.component_mul(&st.error) + b.component_mul(&tg.twist);
            jac.add_transpose_times(&f, &mut self.rhs);
        }
        self.add_internal(model, kin, extra_tau);
        let Some(nu) = nu.get_mut(..n) else {
            return Err(SolveError::NonFinite);
        };
        nu.copy_from_slice(&self.rhs);
        match self.factorization {
            Eq10Factorization::Tree => {
                self.tree
                    .factor()
                    .map_err(SolveError::NotPositiveDefinite)?;
                self.tree.solve_lt_in_place(nu);
                Ok(Eq10Solution::Half)
            }
            Eq10Factorization::DenseFaer => {
                // Lower triangle only: that is all the factorisation reads.
                for i in 0..n {
                    for j in 0..=i {
                        self.h[(i, j)] = self.tree.get(i, j);
                    }
                }
                let stack = MemStack::new(&mut self.stack);
                factor::cholesky_in_place(
                    self.h.as_mut(),
                    Default::default(),
                    Par::Seq,
                    stack,
                    Default::default(),
                )
                .map_err(|e| match e {
                    faer::linalg::cholesky::llt::factor::LltError::NonPositivePivot { index } => {
                        SolveError::NotPositiveDefinite(index)
                    }
                })?;
                let col = faer::MatMut::from_column_major_slice_mut(nu, n, 1);
                solve::solve_in_place(self.h.as_ref(), col, Par::Seq, stack);
                Ok(Eq10Solution::Velocity)
            }
        }
    }

    /// Solves `H x = b` in place with the factor of the last successful [`Self::solve`]
    /// (`H = B_a + Σ JᵀB_cJ`, eq. 10), for `rhs.len() / nv` right-hand sides stored one after the
    /// other (column-major `nv x k`). Allocation-free; does nothing if `rhs.len()` is not a multiple
    /// of `nv`. Used by the constraint stage for `A nᵀ` with `A = H⁻¹`. With the dense factor and
    /// more than one column faer goes through gemm, which allocates a thread-local scratch on its
    /// first use in a thread: call it with one column at a time in the loop.
    pub fn solve_factored(&mut self, rhs: &mut [f64]) {
        let n = self.tree.dim();
        if n == 0 || rhs.is_empty() || !rhs.len().is_multiple_of(n) {
            return;
        }
        match self.factorization {
            Eq10Factorization::Tree => {
                for col in rhs.chunks_exact_mut(n) {
                    self.tree.solve_in_place(col);
                }
            }
            Eq10Factorization::DenseFaer => {
                let k = rhs.len() / n;
                let mat = faer::MatMut::from_column_major_slice_mut(rhs, n, k);
                let stack = MemStack::new(&mut self.stack);
                solve::solve_in_place(self.h.as_ref(), mat, Par::Seq, stack);
            }
        }
    }

    /// The tree factor `H = LᵀL` of the last successful [`Self::solve`], when the solver uses
    /// [`Eq10Factorization::Tree`] (`None` with the dense factor). The constraint stage builds its
    /// rows of `N H⁻¹ Nᵀ` from it along the contacts' chains only.
    pub fn tree_factor(&self) -> Option<&TreeLtl> {
        match self.factorization {
            Eq10Factorization::Tree => Some(&self.tree),
            Eq10Factorization::DenseFaer => None,
        }
    }

    /// Γ_g = Σ_links J_comᵀ m g added to the right-hand side (see [`add_gravity_torque`]).
    fn add_gravity(&mut self, model: &Model, kin: &Kinematics, g: &Vector3<f64>) {
        add_gravity_torque(
            model,
            kin,
            g,
            &mut self.sub_m,
            &mut self.sub_mc,
            &mut self.rhs,
        );
    }
}

/// Each point's Jacobian (`ControlPoint::update_jacobian`), pose and error (eq. 9, to its target
/// advanced by `tau`) into `states`: what every solve of eq. 10 starts with.
fn point_states(
    model: &Model,
    kin: &Kinematics,
    points: &mut [ControlPoint],
    targets: &[Target],
    tau: f64,
    states: &mut [PointState],
) {
    for ((cp, tg), st) in points.iter_mut().zip(targets).zip(states.iter_mut()) {
        let pose = kin.link_poses[cp.link] * cp.spec.offset;
        let x = pose.translation.vector;
        cp.update_jacobian(model, kin, &x);
        let (x_d, r_d) = tg.advanced(tau);
        st.pose = pose;
        st.error = pose_error(&x, &pose.rotation, &x_d, &r_d);
    }
}
