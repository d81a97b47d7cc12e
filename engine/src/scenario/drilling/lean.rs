//! A side experiment beside the drilling (paper Fig. 9): the right hand leans on the workshop
//! table, its target pressed into the top, the LCP keeping the hand's skin on it.

use nalgebra::Vector3;

use super::operator::smooth;
use crate::balance::BalanceSummary;
use crate::contact::constraints::ConstraintConfig;
use crate::contact::scene::Scene;
use crate::control::Target;
use crate::ledger::EnergyLedger;
use crate::math::Vec6;
use crate::model::{Model, Pose};
use crate::step::{Controller, StepConfig, StepError};

/// One sample of the lean on the table (Fig. 9), every 10 ms.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LeanSample {
    /// Time since the start (s).
    pub t_s: f64,
    /// Height of the right hand's frame and of its target (m).
    pub hand_z_m: f64,
    /// Height of the right hand's target (m).
    pub target_z_m: f64,
    /// Smallest signed distance between the hand's skin and the table (m; negative = inside).
    pub clearance_m: f64,
}

/// The lean on the table (Fig. 9) with its energy ledger.
#[derive(Debug, Clone, PartialEq)]
pub struct LeanRun {
    /// The samples, every 10 ms.
    pub samples: Vec<LeanSample>,
    /// Height of the table top (m).
    pub table_top_z_m: f64,
    /// Smallest signed distance between the hand's skin and the table over the run (m).
    pub min_clearance_m: f64,
    /// The energy ledger at the end of the run (its totals are the run's; `engine::ledger`).
    pub ledger: EnergyLedger,
    /// The names of the ledger's control points, in the order of `ledger.points`.
    pub ledger_points: Vec<String>,
    /// The worst step's |residual| relative to that step's largest term.
    pub ledger_max_step_residual_relative: f64,
    /// What held the manikin up over the run, every step (module `balance`).
    pub balance: BalanceSummary,
}

/// The Fig. 9 hand path: from the right hand's start pose up to 20 cm over the table top and forward
/// (`lift_s`, clearing the near edge), then down to 10 cm into the top (`press_s`), then held
/// (`hold_s`); the orientation stays the start's.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LeanPath {
    /// The right hand's start pose.
    pub start: Pose,
    /// The point 20 cm over the table top the lift ends at (m, world).
    pub above: Vector3<f64>,
    /// The point 10 cm into the top the press ends at (m, world).
    pub goal: Vector3<f64>,
    /// Duration of the lift (s).
    pub lift_s: f64,
    /// Duration of the press (s).
    pub press_s: f64,
    /// Duration of the hold (s).
    pub hold_s: f64,
}

impl LeanPath {
    /// The path from the hand's start pose `start` onto a table whose top is at `top_z` (m).
    pub fn new(start: Pose, top_z: f64) -> LeanPath {
        let y = start.translation.y;
        LeanPath {
            start,
            above: Vector3::new(0.45, y, top_z + 0.20),
            goal: Vector3::new(0.45, y, top_z - 0.10),
            lift_s: 1.5,
            press_s: 1.0,
            hold_s: 2.5,
        }
    }

    /// The whole path's duration (s).
    pub fn duration_s(&self) -> f64 {
        self.lift_s + self.press_s + self.hold_s
    }

    /// The hand's target at `t` (s): its pose and its twist, the pose's rate (so that the ledger
    /// sees the path's work as supplied at the point, not as the spring's stretch; issue 13).
    pub fn target(&self, t: f64) -> Target {
        let h0 = &self.start;
        let (p, v) = if t < self.lift_s {
            let (s, ds) = smooth(t / self.lift_s);
            let ds = ds / self.lift_s;
            // Up first, then forward: the path clears the table's near edge.
            let up = Vector3::new(h0.translation.x, h0.translation.y, self.above.z);
            let (s1, ds1) = smooth(2.0 * s);
            let (s2, ds2) = smooth(2.0 * s - 1.0);
            (
                h0.translation.vector * (1.0 - s1) + up * s1 + (self.above - up) * s2,
                (up - h0.translation.vector) * (2.0 * ds1 * ds)
                    + (self.above - up) * (2.0 * ds2 * ds),
            )
        } else {
            let (s, ds) = smooth((t - self.lift_s) / self.press_s);
            (
                self.above * (1.0 - s) + self.goal * s,
                (self.goal - self.above) * (ds / self.press_s),
            )
        };
        Target {
            pose: Pose::from_parts(p.into(), h0.rotation),
            twist: Vec6::new(v.x, v.y, v.z, 0.0, 0.0, 0.0),
            ..Target::hold(*h0)
        }
    }
}

/// Paper Fig. 9: the right hand's target goes over the workshop table's near edge and then 10 cm
/// into its top, held there; the LCP keeps the hand's skin on the top. Returns the samples, the
/// table top's height and the smallest hand-table clearance ([`lean_on_table_run`] also returns
/// the ledger).
pub fn lean_on_table(
    model: &Model,
    q0: &[f64],
    scene: &Scene,
) -> Result<(Vec<LeanSample>, f64, f64), StepError> {
    let r = lean_on_table_run(model, q0, scene)?;
    Ok((r.samples, r.table_top_z_m, r.min_clearance_m))
}

/// [`lean_on_table`] with the run's energy ledger.
pub fn lean_on_table_run(model: &Model, q0: &[f64], scene: &Scene) -> Result<LeanRun, StepError> {
    lean_on_table_in(model, q0, scene, false)
}

/// [`lean_on_table_run`], in balanced mode when `balanced` (`StepConfig::balanced`: the points act
/// through the joints, the pelvis through its stance leg, so the feet and the table carry the body).
pub fn lean_on_table_in(
    model: &Model,
    q0: &[f64],
    scene: &Scene,
    balanced: bool,
) -> Result<LeanRun, StepError> {
    let (table_i, top_z) = scene
        .boxes
        .iter()
        .enumerate()
        .find(|(_, b)| b.name == "table_top")
        .map(|(i, b)| (i, b.pose.translation.z + b.half_extents.z))
        .unwrap_or((usize::MAX, f64::NAN));
    let mut cfg = StepConfig::default_for(model);
    cfg.constraints = Some(ConstraintConfig::with_scene(scene.clone()));
    cfg.q0 = Some(q0.to_vec());
    cfg.gravity = Some(Vector3::new(0.0, 0.0, -9.81));
    cfg.balanced = balanced;
    let Some(rh) = cfg
        .control_points
        .iter()
        .position(|p| p.name == "right_hand")
    else {
        return Err(StepError::UnknownLink {
            point: "right_hand".into(),
            link: "right_hand".into(),
        });
    };
    let mut c = Controller::new(model.clone(), cfg)?;
    let hand_link = c.model().link_index("right_hand").unwrap_or(0);
    let np = c.point_names().len();
    let mut targets: Vec<Target> = (0..np).map(|i| Target::hold(c.point_pose(i))).collect();
    let h0 = c.point_pose(rh);
    let path = LeanPath::new(h0, top_z);
    let steps = (path.duration_s() / c.config().dt).round() as usize;
    let mut samples = Vec::with_capacity(steps / 10 + 1);
    let mut min_clearance = f64::INFINITY;
    let mut ledger_worst = 0.0f64;
    let mut balance = BalanceSummary::default();
    for k in 0..steps {
        let t = k as f64 * c.config().dt;
        targets[rh] = path.target(t);
        let out = c.step(&targets);
        balance.add(&out.balance);
        let rel = out.ledger.residual.step.abs() / (out.ledger.largest_term_j + 1e-12);
        if rel.is_finite() {
            ledger_worst = ledger_worst.max(rel);
        }
        let hand_z = out
            .link_poses
            .get(hand_link)
            .map_or(f64::NAN, |t| t.translation.z);
        let clearance = c
            .contacts()
            .iter()
            .filter(|ct| {
                ct.link == hand_link
                    && ct.other == crate::contact::collision::ContactOther::Scene(table_i)
            })
            .map(|ct| ct.gap)
            .fold(f64::INFINITY, f64::min);
        min_clearance = min_clearance.min(clearance);
        if k % 10 == 0 {
            samples.push(LeanSample {
                t_s: t,
                hand_z_m: hand_z,
                target_z_m: targets[rh].pose.translation.z,
                clearance_m: clearance,
            });
        }
    }
    Ok(LeanRun {
        samples,
        table_top_z_m: top_z,
        min_clearance_m: min_clearance,
        ledger: c.outputs().ledger.clone(),
        ledger_points: c.point_names().to_vec(),
        ledger_max_step_residual_relative: ledger_worst,
        balance,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::UnitQuaternion;

    /// The path's twist is its pose's rate: central differences over the whole path.
    #[test]
    fn the_lean_path_twist_is_the_rate_of_its_pose() {
        let start = Pose::from_parts(
            Vector3::new(0.1, -0.2, 0.9).into(),
            UnitQuaternion::from_euler_angles(0.1, 0.2, 0.3),
        );
        let path = LeanPath::new(start, 0.75);
        let h = 1e-6;
        let mut k = 0;
        let mut t = h;
        while t < path.duration_s() - h {
            let d = (path.target(t + h).pose.translation.vector
                - path.target(t - h).pose.translation.vector)
                / (2.0 * h);
            let v = path.target(t).twist;
            let err = (d - Vector3::new(v[0], v[1], v[2])).norm();
            assert!(
                err < 1e-6 * (1.0 + d.norm()),
                "t {t}: rate {d:?}, twist {v:?}"
            );
            assert_eq!(v.fixed_rows::<3>(3).norm(), 0.0);
            t += 0.0123;
            k += 1;
        }
        assert!(k > 300);
    }
}
