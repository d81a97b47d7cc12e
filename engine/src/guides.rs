//! Passive virtual guides (paper §III): a virtual object with first-order dynamics, constrained to a
//! mechanism, coupled by one spring-damper to the operator's target and by another to the manikin's
//! tool frame. The manikin's control point then tracks the virtual object instead of the operator;
//! its spring is the second coupling, and its reaction acts back on the object. Every element is a
//! physical analogue (springs, dampers, a constrained first-order body), never a projection, so the
//! loop stays passive.
//!
//! The object's velocity solves the same damping-implicit balance as eq. 10:
//! `(B_v + J_mᵀ(B_op + B_t)J_m) ṡ = J_mᵀ(K_op e_op + B_op v_op + K_t e_t + B_t v_t)`, with `J_m` the
//! mechanism's Jacobian (object twist per coordinate rate), `e_op`, `e_t` the pose errors from the
//! object to the operator's target and to the manikin's tool, and `v_op`, `v_t` their twists.
//! Allocation-free and clock-free: `dt` and every pose arrive as inputs.
//!
//! # Energy (issue 13)
//! Each step records the guide's balance in [`GuideEnergy`], from the same velocities the object
//! moved with. With `w_op = K_op e_op + B_op (v_op − v)` the operator coupling's wrench, `v = J_m ṡ`
//! the object's twist and `f_t = K_t e_t + B_t (v_t − v)` the tool coupling's wrench on the object,
//! - the operator supplies `w_op·v_op`, which goes into the operator spring `(K_op e_op)·(v_op − v)`,
//!   its damper `(v_op − v)ᵀB_op(v_op − v)` and the object, `w_op·v`;
//! - the object's balance `B_v ṡ = J_mᵀ(w_op + f_t)` (the equation above) splits `w_op·v` into its
//!   damping `ṡᵀB_vṡ`, the end stops' work (from the clamp: `h ṡ (ṡ_free − ṡ)`, ≥ 0) and what it
//!   **delivers** to the tool coupling, `−f_t·v`. Each term is computed from its own element, so
//!   the balance closing is a check, not an identity.
//!
//! What is delivered is what the manikin's control point should receive through its target. It
//! does not exactly (the point's spring is evaluated at the step's RK stages, the object here with
//! the previous step's tool pose, and during an engage or release ramp the point's target is a
//! blend of the operator's target and the object): the difference is the guide's injected energy,
//! measured by the drilling run (`scenario::drilling::run`).

use nalgebra::{Matrix3, Matrix6x3, Unit, UnitQuaternion, Vector3};

use crate::control::Target;
use crate::math::{ang, lin, pose_error, so3_exp, Vec6};
use crate::model::Pose;

/// The mechanism the virtual object lives on.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Mechanism {
    /// A slider: the object's origin moves on the line `origin + s·axis` with the fixed orientation
    /// `rotation` (one degree of freedom), between optional end stops `s_min`, `s_max` (m).
    Prismatic {
        /// The point of the line at `s = 0` (world, m).
        origin: Vector3<f64>,
        /// Direction of the line (unit, world).
        axis: Unit<Vector3<f64>>,
        /// The object's orientation, held fixed (world).
        rotation: UnitQuaternion<f64>,
        /// Lower end stop on `s` (m; `-inf` for none).
        s_min: f64,
        /// Upper end stop on `s` (m; `+inf` for none).
        s_max: f64,
    },
    /// An aiming guide: position free (three degrees of freedom), the object's `tool_axis` (in its own
    /// frame) always points at `point`.
    Aiming {
        /// The point aimed at (world, m).
        point: Vector3<f64>,
        /// The axis that points at `point`, in the object's frame (unit).
        tool_axis: Unit<Vector3<f64>>,
    },
    /// A fixed point: the object does not move.
    Fixed {
        /// The object's pose (world).
        pose: Pose,
    },
}

/// Gains of the two couplings and the object's own damping.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GuideGains {
    /// Operator → object spring (diagonal, `[N/m ×3, N·m/rad ×3]`) and damper.
    pub operator_stiffness: Vec6,
    /// Operator → object damper (diagonal, `[N·s/m ×3, N·m·s/rad ×3]`).
    pub operator_damping: Vec6,
    /// The object's damping per coordinate (N·s/m).
    pub object_damping: f64,
    /// Engagement ramp: fraction per second (engaging or releasing takes `1/ramp_per_s` s).
    pub ramp_per_s: f64,
}

impl Default for GuideGains {
    fn default() -> Self {
        GuideGains {
            operator_stiffness: Vec6::new(800.0, 800.0, 800.0, 30.0, 30.0, 30.0),
            operator_damping: Vec6::new(40.0, 40.0, 40.0, 1.0, 1.0, 1.0),
            object_damping: 5.0,
            ramp_per_s: 2.0,
        }
    }
}

/// A guide's energy in one step, or summed over steps (J; module doc, "Energy"), each term from
/// its own element. They balance to rounding, `supplied = spring_stored + operator_damper_dissipated
/// + object_damper_dissipated + stop_absorbed + delivered`, because the object's motion solves its
/// force balance; an element whose force and power disagree (a flipped reaction, an elastic stop)
/// leaves a [`GuideEnergy::residual`].
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct GuideEnergy {
    /// `w_op·v_op Δt`: what the operator's target put into the operator coupling.
    pub supplied: f64,
    /// `(K_op e_op)·(v_op − v) Δt`: into the operator coupling's spring (power form).
    pub spring_stored: f64,
    /// `(v_op − v)ᵀ B_op (v_op − v) Δt ≥ 0`.
    pub operator_damper_dissipated: f64,
    /// `ṡᵀ B_v ṡ Δt ≥ 0`: the object's own damping.
    pub object_damper_dissipated: f64,
    /// `h ṡ (ṡ_free − ṡ) Δt`: absorbed by the end stops, from the clamp's own force (an inelastic
    /// stop, ≥ 0). Not the balance's remainder: [`GuideEnergy::residual`] is then a check.
    pub stop_absorbed: f64,
    /// `−f_t·v Δt`: what the object gave the tool coupling, i.e. the manikin's control point.
    pub delivered: f64,
}

impl GuideEnergy {
    /// `supplied − (everything it went to)`: 0 to rounding.
    pub fn residual(&self) -> f64 {
        self.supplied
            - self.spring_stored
            - self.operator_damper_dissipated
            - self.object_damper_dissipated
            - self.stop_absorbed
            - self.delivered
    }

    fn accumulate(&mut self, e: &GuideEnergy) {
        self.supplied += e.supplied;
        self.spring_stored += e.spring_stored;
        self.operator_damper_dissipated += e.operator_damper_dissipated;
        self.object_damper_dissipated += e.object_damper_dissipated;
        self.stop_absorbed += e.stop_absorbed;
        self.delivered += e.delivered;
    }
}

/// A virtual mechanism and its object's state.
#[derive(Debug, Clone, PartialEq)]
pub struct VirtualMechanism {
    /// The mechanism the object is constrained to.
    pub mechanism: Mechanism,
    /// The operator coupling's gains, the object's damping and the engagement ramp.
    pub gains: GuideGains,
    /// Slider coordinate (prismatic) or position (aiming).
    s: f64,
    p: Vector3<f64>,
    /// Current orientation of an aiming object (transported without twist about the aim axis).
    r: UnitQuaternion<f64>,
    twist: Vec6,
    /// 0 = released (the manikin follows the operator), 1 = engaged; ramps between.
    engagement: f64,
    engaged: bool,
    /// The last step's energies.
    pub energy: GuideEnergy,
    /// The energies summed since the guide was built.
    pub energy_total: GuideEnergy,
}

impl VirtualMechanism {
    /// A guide whose object starts at the mechanism's point nearest to `start`, released.
    pub fn new(mechanism: Mechanism, gains: GuideGains, start: &Pose) -> VirtualMechanism {
        let mut g = VirtualMechanism {
            mechanism,
            gains,
            s: 0.0,
            p: start.translation.vector,
            r: start.rotation,
            twist: Vec6::zeros(),
            engagement: 0.0,
            engaged: false,
            energy: GuideEnergy::default(),
            energy_total: GuideEnergy::default(),
        };
        if let Mechanism::Prismatic {
            origin,
            axis,
            s_min,
            s_max,
            ..
        } = mechanism
        {
            g.s = (start.translation.vector - origin)
                .dot(&axis)
                .clamp(s_min, s_max);
        }
        if let Mechanism::Aiming { point, tool_axis } = mechanism {
            g.r = aim(&g.r, &tool_axis, &(point - g.p));
        }
        g
    }

    /// Energy stored in the operator's coupling spring for the operator's target `operator` (J):
    /// `½ eᵀ K e` (exact for an isotropic rotational stiffness).
    pub fn stored_energy_j(&self, operator: &Pose) -> f64 {
        let x = self.pose();
        let e = pose_error(
            &x.translation.vector,
            &x.rotation,
            &operator.translation.vector,
            &operator.rotation,
        );
        0.5 * e.dot(&self.gains.operator_stiffness.component_mul(&e))
    }

    /// Engages (true) or releases (false) the guide; the change is ramped by `step`.
    pub fn set_engaged(&mut self, on: bool) {
        self.engaged = on;
    }

    /// Current engagement in [0, 1].
    pub fn engagement(&self) -> f64 {
        self.engagement
    }

    /// The object's pose.
    pub fn pose(&self) -> Pose {
        match self.mechanism {
            Mechanism::Prismatic {
                origin,
                axis,
                rotation,
                ..
            } => Pose::from_parts((origin + axis.into_inner() * self.s).into(), rotation),
            Mechanism::Aiming { .. } => Pose::from_parts(self.p.into(), self.r),
            Mechanism::Fixed { pose } => pose,
        }
    }

    /// The object's twist during the last step.
    pub fn twist(&self) -> Vec6 {
        self.twist
    }

    /// Advances the object by `dt` under the operator's target and the manikin tool's state
    /// (`tool_pose`, `tool_twist`, and the tool coupling's gains `k_t`, `b_t`, i.e. the control
    /// point's K and B_c), and returns the target for the manikin's control point: the object's pose
    /// and twist, blended with the operator's target while the guide ramps.
    ///
    /// The engagement `t` first moves one ramp step towards its goal; the manikin's target is then
    /// `blend(operator, object, t)` and the object feels the share `t` of the tool coupling
    /// (`t K_t`, `t B_t`): what the manikin's spring pulls towards the object is what pulls the
    /// object back. A released guide (`t = 0`) is therefore coupled to the operator only and is
    /// not dragged by a tool that does not feel it (issue 13: before, the object felt the whole
    /// reaction while the target was blended).
    #[allow(clippy::too_many_arguments)]
    pub fn step(
        &mut self,
        dt: f64,
        operator: &Target,
        tool_pose: &Pose,
        tool_twist: &Vec6,
        k_t: &Vec6,
        b_t: &Vec6,
    ) -> Target {
        // Ramp the engagement so that engaging or releasing never makes the commanded force jump.
        let goal = if self.engaged { 1.0 } else { 0.0 };
        let ramp = self.gains.ramp_per_s * dt;
        let dt_engagement = (goal - self.engagement).clamp(-ramp, ramp);
        self.engagement += dt_engagement;
        let (k_t, b_t) = (&(k_t * self.engagement), &(b_t * self.engagement));
        let x = self.pose();
        let g = self.gains;
        let e_op = pose_error(
            &x.translation.vector,
            &x.rotation,
            &operator.pose.translation.vector,
            &operator.pose.rotation,
        );
        let e_t = pose_error(
            &x.translation.vector,
            &x.rotation,
            &tool_pose.translation.vector,
            &tool_pose.rotation,
        );
        let f = g.operator_stiffness.component_mul(&e_op)
            + g.operator_damping.component_mul(&operator.twist)
            + k_t.component_mul(&e_t)
            + b_t.component_mul(tool_twist);
        let b = g.operator_damping + b_t;
        // ṡᵀ B_v ṡ of the object's coordinates (module doc, "Energy"), and the power the end stops
        // absorb, from the clamp itself.
        let object_dissipation;
        let stop_power;
        match self.mechanism {
            Mechanism::Prismatic {
                axis, s_min, s_max, ..
            } => {
                let jm = Vec6::new(axis.x, axis.y, axis.z, 0.0, 0.0, 0.0);
                let h = g.object_damping + jm.dot(&b.component_mul(&jm));
                let free = jm.dot(&f) / h;
                let mut sdot = free;
                // End stops: an inelastic stop only removes energy.
                let next = self.s + sdot * dt;
                if next < s_min || next > s_max {
                    let clamped = next.clamp(s_min, s_max);
                    sdot = (clamped - self.s) / dt;
                    self.s = clamped;
                } else {
                    self.s = next;
                }
                self.twist = jm * sdot;
                object_dissipation = g.object_damping * sdot * sdot;
                // The stop's force is `h (ṡ − ṡ_free)` along the axis (`h ṡ = jmᵀ f + f_stop`); it
                // absorbs `−f_stop ṡ = h ṡ (ṡ_free − ṡ)`, ≥ 0 when the clamp only slows the object
                // towards the stop (`ṡ` between 0 and `ṡ_free`).
                stop_power = h * sdot * (free - sdot);
            }
            Mechanism::Aiming { point, tool_axis } => {
                let jm = aiming_jacobian(&self.p, &point);
                let mut h = Matrix3::identity() * g.object_damping;
                for r in 0..6 {
                    let row = jm.row(r);
                    h += row.transpose() * row * b[r];
                }
                let rhs = jm.transpose() * f;
                let pdot = h
                    .try_inverse()
                    .map(|hi| hi * rhs)
                    .unwrap_or_else(Vector3::zeros);
                self.p += pdot * dt;
                self.twist = jm * pdot;
                object_dissipation = g.object_damping * pdot.norm_squared();
                // No stop; a singular solve leaves the object still (`v = 0`: every term is 0).
                stop_power = 0.0;
                let w = ang(&self.twist) * dt;
                self.r = aim(&(so3_exp(&w) * self.r), &tool_axis, &(point - self.p));
            }
            Mechanism::Fixed { .. } => {
                self.twist = Vec6::zeros();
                object_dissipation = 0.0;
                stop_power = 0.0;
            }
        }
        // Power the operator supplies at this port: the coupling's wrench on the operator's side times
        // the operator's velocity. The guide is passive when this never drops below minus the
        // energy stored at the start.
        let w_op = g.operator_stiffness.component_mul(&e_op)
            + g.operator_damping
                .component_mul(&(operator.twist - self.twist));
        let v = self.twist;
        let slip = operator.twist - v;
        let f_t = k_t.component_mul(&e_t) + b_t.component_mul(&(tool_twist - v));
        self.energy = GuideEnergy {
            supplied: w_op.dot(&operator.twist) * dt,
            spring_stored: g.operator_stiffness.component_mul(&e_op).dot(&slip) * dt,
            operator_damper_dissipated: slip.dot(&g.operator_damping.component_mul(&slip)) * dt,
            object_damper_dissipated: object_dissipation * dt,
            stop_absorbed: stop_power * dt,
            delivered: -f_t.dot(&v) * dt,
        };
        self.energy_total.accumulate(&self.energy);
        blend(
            operator,
            &Target {
                pose: self.pose(),
                twist: self.twist,
                weight: operator.weight,
            },
            self.engagement,
            if dt > 0.0 { dt_engagement / dt } else { 0.0 },
        )
    }
}

/// `J_m` of the aiming guide: object twist per unit of position rate. The position moves freely; the
/// aim direction `d` turns with `ω = -(d × ṗ)/r`, the minimal rotation that keeps it on the point.
fn aiming_jacobian(p: &Vector3<f64>, point: &Vector3<f64>) -> Matrix6x3<f64> {
    let to = point - p;
    let r = to.norm().max(1e-6);
    let d = to / r;
    let mut j = Matrix6x3::zeros();
    j.fixed_view_mut::<3, 3>(0, 0)
        .copy_from(&Matrix3::identity());
    j.fixed_view_mut::<3, 3>(3, 0)
        .copy_from(&(-d.cross_matrix() / r));
    j
}

/// `r` turned by the smallest rotation that makes its `tool_axis` point along `dir`.
fn aim(
    r: &UnitQuaternion<f64>,
    tool_axis: &Unit<Vector3<f64>>,
    dir: &Vector3<f64>,
) -> UnitQuaternion<f64> {
    let current = r * tool_axis.into_inner();
    let to = dir.normalize();
    let c = current.cross(&to);
    let s = c.norm();
    if !(s.is_finite() && to.iter().all(|x| x.is_finite())) || s < 1e-300 {
        return *r;
    }
    // atan2 keeps the small correction angles exact (acos of the dot product would not).
    let angle = s.atan2(current.dot(&to));
    so3_exp(&(c * (angle / s))) * r
}

/// `a` blended towards `b` by `t` in [0, 1]: positions and twists linearly, rotations by SLERP. The
/// twist is the blended pose's rate: with `t` moving at `t_rate` (1/s) it includes
/// `t_rate [x_b − x_a; log(R_b R_aᵀ)]` (the SLERP `exp(t log(R_b R_aᵀ)) R_a` turns at `ṫ log(R_b R_aᵀ)`
/// in the world frame), so that a ramp that moves the target declares its velocity and the energy
/// ledger sees the ramp's work on the manikin's spring as supplied at the point (issue 13).
pub fn blend(a: &Target, b: &Target, t: f64, t_rate: f64) -> Target {
    if t <= 0.0 && t_rate == 0.0 {
        return *a;
    }
    if t >= 1.0 && t_rate == 0.0 {
        return *b;
    }
    let t = t.clamp(0.0, 1.0);
    let x = a
        .pose
        .translation
        .vector
        .lerp(&b.pose.translation.vector, t);
    let r = a
        .pose
        .rotation
        .try_slerp(&b.pose.rotation, t, 1e-12)
        .unwrap_or(b.pose.rotation);
    let ramp = pose_error(
        &a.pose.translation.vector,
        &a.pose.rotation,
        &b.pose.translation.vector,
        &b.pose.rotation,
    ) * t_rate;
    Target {
        pose: Pose::from_parts(x.into(), r),
        twist: a.twist * (1.0 - t) + b.twist * t + ramp,
        weight: a.weight,
    }
}

/// Angle (rad) between a tool's axis and an ideal axis.
pub fn axis_angle_error(tool: &Pose, tool_axis: &Vector3<f64>, ideal: &Vector3<f64>) -> f64 {
    let a = tool.rotation * tool_axis;
    a.angle(ideal)
}

/// Distance (m) of a point from a line through `origin` along unit `axis`.
pub fn distance_to_axis(p: &Vector3<f64>, origin: &Vector3<f64>, axis: &Vector3<f64>) -> f64 {
    let d = p - origin;
    (d - axis * d.dot(axis)).norm()
}

/// Helpers for the linear and angular parts of twists, re-exported for reports.
pub fn split(v: &Vec6) -> (Vector3<f64>, Vector3<f64>) {
    (lin(v), ang(v))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An engaged prismatic guide along x through (0.5, 0, 1.2), end stops at −0.5 and 0.03 m,
    /// and its axis.
    fn engaged_prismatic() -> (VirtualMechanism, Unit<Vector3<f64>>) {
        let axis = Unit::new_normalize(Vector3::new(1.0, 0.0, 0.0));
        let m = Mechanism::Prismatic {
            origin: Vector3::new(0.5, 0.0, 1.2),
            axis,
            rotation: UnitQuaternion::identity(),
            s_min: -0.5,
            s_max: 0.03,
        };
        let mut g = VirtualMechanism::new(m, GuideGains::default(), &Pose::identity());
        g.set_engaged(true);
        (g, axis)
    }

    #[test]
    fn prismatic_object_stays_on_its_axis_and_follows_the_operator_along_it() {
        let (mut g, axis) = engaged_prismatic();
        let op = Target::hold(Pose::from_parts(
            Vector3::new(0.52, 0.05, 1.25).into(),
            UnitQuaternion::from_euler_angles(0.2, 0.1, 0.0),
        ));
        let (k, b) = (Vec6::zeros(), Vec6::zeros());
        let mut t = op;
        for _ in 0..3000 {
            let tool = g.pose();
            t = g.step(1e-3, &op, &tool, &Vec6::zeros(), &k, &b);
        }
        let p = g.pose().translation.vector;
        assert!(distance_to_axis(&p, &Vector3::new(0.5, 0.0, 1.2), &axis) < 1e-12);
        assert!((p.x - 0.52).abs() < 1e-3, "follows along the axis: {}", p.x);
        assert!(t.pose.rotation.angle() < 1e-12, "orientation fixed");
        // The end stop holds.
        let far = Target::hold(Pose::from_parts(
            Vector3::new(0.9, 0.0, 1.2).into(),
            UnitQuaternion::identity(),
        ));
        for _ in 0..3000 {
            let tool = g.pose();
            g.step(1e-3, &far, &tool, &Vec6::zeros(), &k, &b);
        }
        assert!((g.pose().translation.vector.x - 0.53).abs() < 1e-12);
    }

    /// The end stops only absorb, and the guide's balance closes with each term from its own
    /// element: an operator pulling the object through its stop at `s_max` (with the tool coupling
    /// on) loses energy into the stop (`stop_absorbed ≥ 0` every step, `> 0` in all) and
    /// `supplied = stored + dissipated + stop + delivered` to rounding. An elastic stop (the object
    /// bounced back) or a tool reaction of the wrong sign breaks one or the other.
    #[test]
    fn end_stops_only_absorb_and_the_balance_closes() {
        let (mut g, _) = engaged_prismatic();
        let (k, b) = (
            Vec6::new(500.0, 500.0, 500.0, 20.0, 20.0, 20.0),
            Vec6::new(20.0, 20.0, 20.0, 1.0, 1.0, 1.0),
        );
        let (dt, v) = (1e-3, 0.2);
        let (mut stop, mut stop_min, mut residual): (f64, f64, f64) = (0.0, f64::INFINITY, 0.0);
        let mut tool = g.pose();
        for i in 0..3000 {
            // The operator's target moves along the axis at 0.2 m/s, 0.5 m → 1.1 m: through the
            // stop at 0.53 m; the tool lags the object by 5 mm.
            let x = 0.5 + v * i as f64 * dt;
            let mut op = Target::hold(Pose::from_parts(
                Vector3::new(x, 0.01, 1.2).into(),
                UnitQuaternion::identity(),
            ));
            op.twist = Vec6::new(v, 0.0, 0.0, 0.0, 0.0, 0.0);
            let tool_twist = g.twist;
            g.step(dt, &op, &tool, &tool_twist, &k, &b);
            tool = Pose::from_parts(
                (g.pose().translation.vector - Vector3::new(0.005, 0.0, 0.0)).into(),
                g.pose().rotation,
            );
            let e = g.energy;
            stop += e.stop_absorbed;
            stop_min = stop_min.min(e.stop_absorbed);
            residual = residual.max(e.residual().abs() / e.supplied.abs().max(1e-9));
        }
        assert!(
            stop_min >= -1e-15,
            "an end stop put {stop_min} J into the object"
        );
        assert!(stop > 1e-3, "the stop absorbed only {stop} J");
        assert!(
            residual < 1e-9,
            "the guide's balance is off by {residual} of a step's supply"
        );
    }

    #[test]
    fn aiming_object_points_at_its_point_from_anywhere() {
        let point = Vector3::new(1.0, 0.0, 1.2);
        let tool_axis = Unit::new_normalize(Vector3::new(0.0, 0.0, 1.0));
        let mut g = VirtualMechanism::new(
            Mechanism::Aiming { point, tool_axis },
            GuideGains::default(),
            &Pose::identity(),
        );
        g.set_engaged(true);
        for k in 0..2000 {
            let s = k as f64 * 1e-3;
            let op = Target::hold(Pose::from_parts(
                Vector3::new(0.3 * s.sin(), 0.4, 1.0 + 0.2 * s).into(),
                UnitQuaternion::identity(),
            ));
            let tool = g.pose();
            g.step(
                1e-3,
                &op,
                &tool,
                &Vec6::zeros(),
                &Vec6::zeros(),
                &Vec6::zeros(),
            );
            let pose = g.pose();
            // sin of the angle: `angle()` goes through acos and only resolves 1.5e-8 rad.
            let to = (point - pose.translation.vector).normalize();
            let aim_err = (pose.rotation * tool_axis.into_inner()).cross(&to).norm();
            assert!(aim_err < 1e-8, "step {k}: aim error {aim_err}");
        }
    }

    #[test]
    fn engaging_ramps_the_target_without_a_jump() {
        let m = Mechanism::Fixed {
            pose: Pose::from_parts(
                Vector3::new(0.0, 0.0, 1.0).into(),
                UnitQuaternion::identity(),
            ),
        };
        let mut g = VirtualMechanism::new(m, GuideGains::default(), &Pose::identity());
        let op = Target::hold(Pose::identity());
        let mut last = op.pose.translation.vector;
        g.set_engaged(true);
        for _ in 0..1000 {
            let t = g.step(
                1e-3,
                &op,
                &Pose::identity(),
                &Vec6::zeros(),
                &Vec6::zeros(),
                &Vec6::zeros(),
            );
            let jump = (t.pose.translation.vector - last).norm();
            assert!(
                jump <= 1.0 * 2.0 * 1e-3 + 1e-12,
                "target jumped {jump} m in one step"
            );
            last = t.pose.translation.vector;
        }
        assert!((last.z - 1.0).abs() < 1e-12);
    }
}
