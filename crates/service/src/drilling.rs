//! The paper's drilling experiment (§IV): a worker drills a hole in a wall while lighting the spot
//! with a hand lamp. The operator's hands follow a scripted approach with seeded tremor and drift;
//! the drill (right hand, tool frame at the bit tip) reaches the wall's marked hole, drills 3 cm and
//! withdraws. Run with guides off (the hands track the operator) and on (a prismatic guide along the
//! hole's axis with fixed orientation for the drill, an aiming guide at the hole for the lamp).
//!
//! Free-hand motion model (why these numbers): physiological hand tremor is 8-12 Hz with amplitudes of
//! a few tenths of a millimetre (Elble & Koller, "Tremor", 1990), so three sines of 0.3 mm in that
//! band per axis; the slower drift of an unsupported arm is centimetres over seconds, so two sines of
//! 4 mm at 0.2-0.6 Hz; orientation wanders by a few degrees (2.5° drift at 0.2-0.5 Hz, 0.3° tremor).
//! Phases and frequencies come from a seeded generator: the run is deterministic.

use nalgebra::{UnitQuaternion, Vector3};

use crate::control::Target;
use crate::guides::{axis_angle_error, distance_to_axis, GuideGains, Mechanism, VirtualMechanism};
use crate::math::Vec6;
use crate::model::{Model, Pose};
use crate::step::{Controller, StepConfig, StepError};

/// Where the hole is and how the tools sit in the hands.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DrillingSetup {
    /// The hole's entry point on the wall and its axis (unit, into the wall).
    pub hole: Vector3<f64>,
    pub hole_axis: Vector3<f64>,
    /// Bit tip in the right hand's frame; the drill's axis is the hand's local x.
    pub drill_tip_in_hand: Vector3<f64>,
    /// Lamp head in the left hand's frame; its beam is the hand's local x.
    pub lamp_in_hand: Vector3<f64>,
    /// Depth to drill (m).
    pub depth_m: f64,
    /// Seed of the tremor and drift.
    pub seed: u64,
    /// Where the manikin's pelvis stands (x forward of the scene origin).
    pub stand_x: f64,
}

impl Default for DrillingSetup {
    fn default() -> Self {
        DrillingSetup {
            hole: Vector3::new(0.90, -0.20, 1.20),
            hole_axis: Vector3::new(1.0, 0.0, 0.0),
            drill_tip_in_hand: Vector3::new(0.25, 0.0, 0.0),
            lamp_in_hand: Vector3::new(0.10, 0.0, 0.0),
            depth_m: 0.03,
            seed: 2005,
            stand_x: 0.20,
        }
    }
}

/// One sample of the run, every 10 ms.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DrillingSample {
    pub t_s: f64,
    /// Angle between the drill's actual and ideal axes (Fig. 7).
    pub drill_angle_deg: f64,
    /// Distance of the bit tip from the hole's axis.
    pub tip_axis_distance_m: f64,
    /// Depth of the bit tip past the wall's surface along the axis (negative before contact).
    pub tip_depth_m: f64,
    /// Angle between the lamp's beam and the direction to the hole.
    pub lamp_aim_deg: f64,
    /// True while the bit is in the hole (drilling).
    pub drilling: bool,
    /// Energy supplied so far at the drill hand's port (J).
    pub port_energy_j: f64,
}

/// Figures of one run.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct DrillingFigures {
    pub drill_angle_rms_deg: f64,
    pub drill_angle_max_deg: f64,
    /// While drilling.
    pub drill_tip_axis_distance_max_m: f64,
    pub hole_position_error_m: f64,
    pub lamp_aim_error_rms_deg: f64,
    pub port_energy_min_j: f64,
    /// Lowest energy the operator supplied through the guides' couplings (J); passive guides keep it
    /// above minus the couplings' stored energy at the start (`guide_stored_start_j`).
    pub operator_energy_min_j: f64,
    pub guide_stored_start_j: f64,
}

/// A run: its samples and figures.
#[derive(Debug, Clone, PartialEq)]
pub struct DrillingRun {
    pub guided: bool,
    pub samples: Vec<DrillingSample>,
    pub figures: DrillingFigures,
}

/// Seeded sums of sines: the operator's free-hand tremor and drift.
struct Wobble {
    pos: Vec<(Vector3<f64>, f64, f64)>,
    rot: Vec<(Vector3<f64>, f64, f64)>,
}

impl Wobble {
    fn new(seed: u64) -> Wobble {
        let mut s = seed;
        let mut next = move || {
            // SplitMix64.
            s = s.wrapping_add(0x9E3779B97F4A7C15);
            let mut z = s;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58476D1CE4E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D049BB133111EB);
            (z ^ (z >> 31)) as f64 / u64::MAX as f64
        };
        let dir =
            |n: &mut dyn FnMut() -> f64| Vector3::new(n() - 0.5, n() - 0.5, n() - 0.5).normalize();
        let mut pos = vec![];
        let mut rot = vec![];
        for _ in 0..3 {
            pos.push((
                dir(&mut next) * 0.0003,
                8.0 + 4.0 * next(),
                next() * std::f64::consts::TAU,
            ));
        }
        for _ in 0..2 {
            pos.push((
                dir(&mut next) * 0.004,
                0.2 + 0.4 * next(),
                next() * std::f64::consts::TAU,
            ));
        }
        for _ in 0..2 {
            rot.push((
                dir(&mut next) * 2.5f64.to_radians(),
                0.2 + 0.3 * next(),
                next() * std::f64::consts::TAU,
            ));
        }
        rot.push((
            dir(&mut next) * 0.3f64.to_radians(),
            8.0 + 4.0 * next(),
            next() * std::f64::consts::TAU,
        ));
        Wobble { pos, rot }
    }

    /// Offset and rotation vector at time t, and their rates.
    fn at(&self, t: f64) -> (Vector3<f64>, Vector3<f64>, Vector3<f64>, Vector3<f64>) {
        let tau = std::f64::consts::TAU;
        let sum = |terms: &[(Vector3<f64>, f64, f64)]| {
            terms.iter().fold(
                (Vector3::zeros(), Vector3::zeros()),
                |(x, v), (a, f, ph)| {
                    let w = tau * f;
                    (x + a * (w * t + ph).sin(), v + a * (w * (w * t + ph).cos()))
                },
            )
        };
        let (p, v) = sum(&self.pos);
        let (r, w) = sum(&self.rot);
        (p, v, r, w)
    }
}

/// Smooth 0→1 (cubic) over [0, 1].
fn smooth(s: f64) -> (f64, f64) {
    let s = s.clamp(0.0, 1.0);
    (s * s * (3.0 - 2.0 * s), 6.0 * s * (1.0 - s))
}

/// The operator's intended drill-tip path: approach (0-2.5 s), settle (2.5-3 s), drill `depth` (3-6
/// s), hold (6-6.5 s), withdraw (6.5-8 s). Returns position and velocity.
fn drill_path(setup: &DrillingSetup, t: f64) -> (Vector3<f64>, Vector3<f64>) {
    let start = setup.hole - setup.hole_axis * 0.25 + Vector3::new(0.0, 0.05, -0.10);
    let entry = setup.hole - setup.hole_axis * 0.005;
    let bottom = setup.hole + setup.hole_axis * setup.depth_m;
    let seg = |a: Vector3<f64>, b: Vector3<f64>, t0: f64, t1: f64| {
        let (s, ds) = smooth((t - t0) / (t1 - t0));
        (a + (b - a) * s, (b - a) * ds / (t1 - t0))
    };
    match t {
        t if t < 2.5 => seg(start, entry, 0.0, 2.5),
        t if t < 3.0 => (entry, Vector3::zeros()),
        t if t < 6.0 => seg(entry, bottom, 3.0, 6.0),
        t if t < 6.5 => (bottom, Vector3::zeros()),
        _ => seg(bottom, start, 6.5, 8.0),
    }
}

/// Total length of the scenario (s).
pub const DURATION_S: f64 = 8.0;

/// Runs the scenario on `model` (the embedded manikin, standing at `q0`), guides off or on.
pub fn run(
    model: &Model,
    q0: &[f64],
    setup: &DrillingSetup,
    guided: bool,
) -> Result<DrillingRun, StepError> {
    let mut cfg = StepConfig::default_for(model);
    let mut q = q0.to_vec();
    if let Some(j) = model
        .joints
        .iter()
        .find(|j| matches!(j.kind, crate::model::JointKind::Floating))
    {
        q[j.q_index] += setup.stand_x;
    }
    cfg.q0 = Some(q);
    let idx = |name: &str| cfg.control_points.iter().position(|p| p.name == name);
    let (Some(rh), Some(lh)) = (idx("right_hand"), idx("left_hand")) else {
        return Err(StepError::UnknownLink {
            point: "right_hand/left_hand".into(),
            link: "hand".into(),
        });
    };
    cfg.control_points[rh].offset =
        Pose::from_parts(setup.drill_tip_in_hand.into(), UnitQuaternion::identity());
    cfg.control_points[lh].offset =
        Pose::from_parts(setup.lamp_in_hand.into(), UnitQuaternion::identity());
    // The tools are held firmly: stiffer hands than the default tracking.
    for k in 0..3 {
        cfg.control_points[rh].stiffness[k] = 5000.0;
        cfg.control_points[rh].coupling_damping[k] = 150.0;
    }
    for i in [rh, lh] {
        for k in 3..6 {
            cfg.control_points[i].stiffness[k] = 400.0;
            cfg.control_points[i].coupling_damping[k] = 8.0;
        }
    }
    let k_rh = cfg.control_points[rh].stiffness;
    let b_rh = cfg.control_points[rh].coupling_damping;
    let k_lh = cfg.control_points[lh].stiffness;
    let b_lh = cfg.control_points[lh].coupling_damping;
    let mut c = Controller::new(model.clone(), cfg)?;
    let np = c.point_names().len();
    let holds: Vec<Target> = (0..np).map(|i| Target::hold(c.point_pose(i))).collect();
    let mut targets = holds.clone();
    let wobble_r = Wobble::new(setup.seed);
    let wobble_l = Wobble::new(setup.seed.wrapping_add(1));
    // Ideal drill orientation: the hand's x along the hole's axis.
    let ideal = UnitQuaternion::rotation_between(&Vector3::x(), &setup.hole_axis)
        .unwrap_or_else(UnitQuaternion::identity);
    let lamp_pos = setup.hole + Vector3::new(-0.35, 0.35, 0.15);
    let lamp_ideal = UnitQuaternion::rotation_between(&Vector3::x(), &(setup.hole - lamp_pos))
        .unwrap_or_else(UnitQuaternion::identity);
    // The objects start where the operator's targets start, so the couplings start unstretched.
    let (p0, _) = drill_path(setup, 0.0);
    let start_tool = Pose::from_parts(p0.into(), ideal);
    let mut drill_guide = VirtualMechanism::new(
        Mechanism::Prismatic {
            origin: setup.hole,
            axis: nalgebra::Unit::new_normalize(setup.hole_axis),
            rotation: ideal,
            s_min: -0.5,
            s_max: setup.depth_m,
        },
        GuideGains::default(),
        &start_tool,
    );
    let mut lamp_guide = VirtualMechanism::new(
        Mechanism::Aiming {
            point: setup.hole,
            tool_axis: nalgebra::Unit::new_normalize(Vector3::x()),
        },
        GuideGains::default(),
        &Pose::from_parts(lamp_pos.into(), lamp_ideal),
    );
    let mut stored_at_start = None;
    let dt = c.config().dt;
    let steps = (DURATION_S / dt).round() as usize;
    let mut samples = Vec::with_capacity(steps / 10 + 1);
    let mut engaged = false;
    let mut operator_energy_min = 0.0f64;
    for k in 0..steps {
        let t = k as f64 * dt;
        // The operator: intended paths plus tremor and drift.
        let (p, v) = drill_path(setup, t);
        let (dp, dv, dr, dw) = wobble_r.at(t);
        let op_drill = Target {
            pose: Pose::from_parts((p + dp).into(), crate::math::so3_exp(&dr) * ideal),
            twist: Vec6::new(v.x + dv.x, v.y + dv.y, v.z + dv.z, dw.x, dw.y, dw.z),
            weight: 1.0,
        };
        let (lp, lv, lr, lw) = wobble_l.at(t);
        let op_lamp = Target {
            pose: Pose::from_parts(
                (lamp_pos + lp * 2.0).into(),
                crate::math::so3_exp(&(lr * 1.5)) * lamp_ideal,
            ),
            twist: Vec6::new(
                2.0 * lv.x,
                2.0 * lv.y,
                2.0 * lv.z,
                1.5 * lw.x,
                1.5 * lw.y,
                1.5 * lw.z,
            ),
            weight: 1.0,
        };
        // Guides engage once the approach has brought the drill near the hole.
        if guided && !engaged && t >= 1.0 {
            drill_guide.set_engaged(true);
            lamp_guide.set_engaged(true);
            engaged = true;
        }
        let out = c.outputs();
        let (tool_pose, tool_twist) = (out.points[rh].pose, out.points[rh].twist);
        let (lamp_pose, lamp_twist) = (out.points[lh].pose, out.points[lh].twist);
        if k == 0 {
            targets[rh] = op_drill;
            targets[lh] = op_lamp;
        }
        if stored_at_start.is_none() {
            stored_at_start = Some(
                drill_guide.stored_energy_j(&op_drill.pose)
                    + lamp_guide.stored_energy_j(&op_lamp.pose),
            );
        }
        if guided {
            targets[rh] = drill_guide.step(dt, &op_drill, &tool_pose, &tool_twist, &k_rh, &b_rh);
            targets[lh] = lamp_guide.step(dt, &op_lamp, &lamp_pose, &lamp_twist, &k_lh, &b_lh);
        } else {
            targets[rh] = op_drill;
            targets[lh] = op_lamp;
        }
        let out = c.step(&targets);
        if k % 10 == 0 {
            let tool = out.points[rh].pose;
            let tip = tool.translation.vector;
            let depth = (tip - setup.hole).dot(&setup.hole_axis);
            let lamp = out.points[lh].pose;
            samples.push(DrillingSample {
                t_s: t,
                drill_angle_deg: axis_angle_error(&tool, &Vector3::x(), &setup.hole_axis)
                    .to_degrees(),
                tip_axis_distance_m: distance_to_axis(&tip, &setup.hole, &setup.hole_axis),
                tip_depth_m: depth,
                lamp_aim_deg: axis_angle_error(
                    &lamp,
                    &Vector3::x(),
                    &(setup.hole - lamp.translation.vector),
                )
                .to_degrees(),
                drilling: depth > 0.0,
                port_energy_j: out.points[rh].energy_j,
            });
        }
        operator_energy_min =
            operator_energy_min.min(drill_guide.operator_energy_j + lamp_guide.operator_energy_j);
    }
    let figures = figures(
        &samples,
        operator_energy_min,
        stored_at_start.unwrap_or(0.0),
    );
    Ok(DrillingRun {
        guided,
        samples,
        figures,
    })
}

fn figures(
    samples: &[DrillingSample],
    operator_energy_min_j: f64,
    guide_stored_start_j: f64,
) -> DrillingFigures {
    // Figures over the working phase (from settling at the hole to the end of drilling).
    let work: Vec<&DrillingSample> = samples
        .iter()
        .filter(|s| (2.5..6.5).contains(&s.t_s))
        .collect();
    let n = work.len().max(1) as f64;
    let rms = |f: &dyn Fn(&DrillingSample) -> f64| {
        (work.iter().map(|s| f(s).powi(2)).sum::<f64>() / n).sqrt()
    };
    let drilling: Vec<&&DrillingSample> = work.iter().filter(|s| s.drilling).collect();
    DrillingFigures {
        drill_angle_rms_deg: rms(&|s| s.drill_angle_deg),
        drill_angle_max_deg: work.iter().map(|s| s.drill_angle_deg).fold(0.0, f64::max),
        drill_tip_axis_distance_max_m: drilling
            .iter()
            .map(|s| s.tip_axis_distance_m)
            .fold(0.0, f64::max),
        hole_position_error_m: drilling
            .iter()
            .map(|s| s.tip_axis_distance_m)
            .fold(0.0, f64::max),
        lamp_aim_error_rms_deg: rms(&|s| s.lamp_aim_deg),
        port_energy_min_j: samples.iter().map(|s| s.port_energy_j).fold(0.0, f64::min),
        operator_energy_min_j,
        guide_stored_start_j,
    }
}

/// One sample of the lean on the table (Fig. 9), every 10 ms.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LeanSample {
    pub t_s: f64,
    /// Height of the right hand's frame and of its target (m).
    pub hand_z_m: f64,
    pub target_z_m: f64,
    /// Smallest signed distance between the hand's skin and the table (m; negative = inside).
    pub clearance_m: f64,
}

/// Paper Fig. 9: the right hand's target goes over the workshop table's near edge and then 10 cm
/// into its top, held there; the LCP keeps the hand's skin on the top. Returns the samples, the
/// table top's height and the smallest hand-table clearance.
pub fn lean_on_table(model: &Model, q0: &[f64]) -> Result<(Vec<LeanSample>, f64, f64), StepError> {
    let scene = crate::scene::Scene::default_workshop();
    let (table_i, top_z) = scene
        .boxes
        .iter()
        .enumerate()
        .find(|(_, b)| b.name == "table_top")
        .map(|(i, b)| (i, b.pose.translation.z + b.half_extents.z))
        .unwrap_or((usize::MAX, f64::NAN));
    let mut cfg = StepConfig::default_with_constraints(model);
    cfg.q0 = Some(q0.to_vec());
    cfg.gravity = Some(Vector3::new(0.0, 0.0, -9.81));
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
    let y = h0.translation.y;
    let above = Vector3::new(0.45, y, top_z + 0.20);
    let goal = Vector3::new(0.45, y, top_z - 0.10);
    let (lift, press, hold) = (1.5, 1.0, 2.5);
    let steps = ((lift + press + hold) / c.config().dt).round() as usize;
    let mut samples = Vec::with_capacity(steps / 10 + 1);
    let mut min_clearance = f64::INFINITY;
    for k in 0..steps {
        let t = k as f64 * c.config().dt;
        let p = if t < lift {
            let (s, _) = smooth(t / lift);
            // Up first, then forward: the path clears the table's near edge.
            let up = Vector3::new(h0.translation.x, y, above.z);
            let (s1, _) = smooth(2.0 * s);
            let (s2, _) = smooth(2.0 * s - 1.0);
            h0.translation.vector * (1.0 - s1) + up * s1 + (above - up) * s2
        } else {
            let (s, _) = smooth((t - lift) / press);
            above * (1.0 - s) + goal * s
        };
        targets[rh].pose = Pose::from_parts(p.into(), h0.rotation);
        let out = c.step(&targets);
        let hand_z = out
            .link_poses
            .get(hand_link)
            .map_or(f64::NAN, |t| t.translation.z);
        let clearance = c
            .contacts()
            .iter()
            .filter(|ct| {
                ct.link == hand_link && ct.other == crate::collision::ContactOther::Scene(table_i)
            })
            .map(|ct| ct.gap)
            .fold(f64::INFINITY, f64::min);
        min_clearance = min_clearance.min(clearance);
        if k % 10 == 0 {
            samples.push(LeanSample {
                t_s: t,
                hand_z_m: hand_z,
                target_z_m: p.z,
                clearance_m: clearance,
            });
        }
    }
    Ok((samples, top_z, min_clearance))
}
