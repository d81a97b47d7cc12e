//! A side experiment of the drilling scenario: the drill pushed straight into the wall, to show
//! the bit passing the wall's opening and the drill's body stopped by the wall's contacts.

use super::operator::{smooth, Operator};
use super::{step_config, ContactSettings, DrillingScenario, ToolRole};
use crate::control::Target;
use crate::model::{Model, Pose};
use crate::step::{Controller, StepError};

/// What [`push_drill_into_wall`] measured.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WallPush {
    /// Deepest bit tip past the wall's surface (m).
    pub deepest_tip_m: f64,
    /// Smallest gap between the drill hand's skin (tools included) and the wall (m; negative =
    /// inside; infinite when they never came within the contact margin).
    pub min_wall_gap_m: f64,
}

/// The drill pushed straight along the hole's axis towards a target `push_m` past the wall's
/// surface, guides off, no tremor, contacts on whatever the scenario says: the bit passes the wall's
/// opening, the drill's body meets the wall. Walls are the scene boxes whose name starts with
/// `wall`.
pub fn push_drill_into_wall(
    model: &Model,
    q0: &[f64],
    scenario: &DrillingScenario,
    push_m: f64,
) -> Result<WallPush, StepError> {
    let setup = &scenario.setup;
    let mut sc = scenario.clone();
    sc.contacts.get_or_insert(ContactSettings {
        self_collision: false,
        joint_limits: false,
    });
    let (m, cfg) = step_config(model, q0, &sc)?;
    let Some(drill) = sc.points.iter().find(|p| p.tool == Some(ToolRole::Drill)) else {
        return Err(StepError::UnknownLink {
            point: "drill".into(),
            link: "hand".into(),
        });
    };
    let Some(rh) = cfg.control_points.iter().position(|c| c.name == drill.name) else {
        return Err(StepError::UnknownLink {
            point: drill.name.clone(),
            link: drill.name.clone(),
        });
    };
    let hand_link = m
        .link_index(&cfg.control_points[rh].link)
        .unwrap_or(usize::MAX);
    let walls: Vec<usize> = sc
        .scene
        .boxes
        .iter()
        .enumerate()
        .filter(|(_, b)| b.name.starts_with("wall"))
        .map(|(i, _)| i)
        .collect();
    let mut c = Controller::new(m, cfg)?;
    let np = c.point_names().len();
    let mut targets: Vec<Target> = (0..np).map(|i| Target::hold(c.point_pose(i))).collect();
    let lh = sc
        .points
        .iter()
        .find(|p| p.tool == Some(ToolRole::Lamp))
        .and_then(|p| c.point_names().iter().position(|n| n == &p.name));
    let op = Operator::new(
        setup,
        c.point_pose(rh),
        lh.map_or(Pose::identity(), |i| c.point_pose(i)),
    );
    if let Some(lh) = lh {
        targets[lh] = Target::hold(op.intended(ToolRole::Lamp, 0.0));
    }
    let start = op.intended(ToolRole::Drill, 0.0).translation.vector;
    let entry = setup.hole - setup.hole_axis * 0.05;
    let goal = setup.hole + setup.hole_axis * push_m;
    let (approach, push, hold) = (2.0, 2.0, 1.0);
    let dt = c.config().dt;
    let steps = ((approach + push + hold) / dt).round() as usize;
    let mut r = WallPush {
        deepest_tip_m: f64::NEG_INFINITY,
        min_wall_gap_m: f64::INFINITY,
    };
    for k in 0..steps {
        let t = k as f64 * dt;
        let p = if t < approach {
            start + (entry - start) * smooth(t / approach).0
        } else {
            entry + (goal - entry) * smooth((t - approach) / push).0
        };
        targets[rh] = Target::hold(Pose::from_parts(p.into(), op.ideal));
        let out = c.step(&targets);
        let tip = out.points[rh].pose.translation.vector;
        r.deepest_tip_m = r
            .deepest_tip_m
            .max((tip - setup.hole).dot(&setup.hole_axis));
        for ct in c.contacts() {
            if let crate::contact::collision::ContactOther::Scene(i) = ct.other {
                if ct.link == hand_link && walls.contains(&i) {
                    r.min_wall_gap_m = r.min_wall_gap_m.min(ct.gap);
                }
            }
        }
    }
    Ok(r)
}
