//! The step's settings: the rate of B_a (eq. 2) and the keys only a file sets (per point gains of
//! eq. 9, gravity, the constraint stage's switches, the infeasibility report), and the controller
//! they make.

use super::*;

/// Per control point, scales of its default gains (eq. 9).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PointScales {
    /// Multiplies the point's stiffness K.
    pub stiffness_scale: f64,
    /// Multiplies the point's coupling damping.
    pub damping_scale: f64,
}

impl Default for PointScales {
    fn default() -> Self {
        PointScales {
            stiffness_scale: 1.0,
            damping_scale: 1.0,
        }
    }
}

/// When a control point is reported infeasible (see `ConstraintConfig`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FeasibilitySettings {
    /// Position error above which a point counts as not followed, m.
    pub error_m: f64,
    /// Orientation error above which a point counts as not followed, rad.
    pub error_rad: f64,
    /// How long the error must last, ms.
    pub after_ms: f64,
}

/// The step's settings: the rate of B_a (a flag) and the keys only a file sets (per point gains,
/// gravity, balanced mode, the constraint stage's switches and the infeasibility report).
#[derive(clap::Args, Serialize, Deserialize, Debug, Clone, Default, PartialEq)]
#[serde(default)]
pub struct StepSettings {
    /// The rate of the manikin's joint damping B_a (eq. 2), 1/s: each joint's damping is this
    /// times the inertia (mass) it moves. What the operator feels in free air is B_a seen
    /// through the arm, so a lower rate is a lighter hand; it is the same for every joint
    /// (serve's default 0.3, the engine's 10 felt as 70-150 N·s/m at the hand).
    #[arg(long, value_name = "PER_S")]
    pub joint_damping_rate: Option<f64>,
    /// Per control point, scales of its gains (file only: `"points": {"left_foot":
    /// {"stiffness_scale": 2, "damping_scale": 2}}`).
    #[arg(skip)]
    pub points: BTreeMap<String, PointScales>,
    /// Gravity on (-9.81 m/s² along z) or off (file only; default: the engine's, off).
    #[arg(skip)]
    pub gravity: Option<bool>,
    /// Joint limits in the constraint stage (file only; with contacts).
    #[arg(skip)]
    pub joint_limits: Option<bool>,
    /// Self-collision in the constraint stage (file only; with contacts).
    #[arg(skip)]
    pub self_collision: Option<bool>,
    /// Coulomb friction at the scene's contacts (file only; with contacts; default on, each
    /// body's μ from the scene file).
    #[arg(skip)]
    pub friction: Option<bool>,
    /// Balanced mode (file only): the tracked points act through the joints only, no force on
    /// the floating root but the pelvis's; with gravity and contacts the manikin stands on its
    /// feet or falls, and a point that would need a push from the sky is flagged `balance`.
    #[arg(skip)]
    pub balanced: Option<bool>,
    /// When a point is reported infeasible (file only; with contacts).
    #[arg(skip)]
    pub feasibility: Option<FeasibilitySettings>,
    /// Strict priorities between the tracked points (file only: `"priority": {"levels":
    /// [["left_foot", "right_foot"], ["pelvis", "head"]], "tank": true}`; the points not named
    /// form the last level; `tank`, default true, pays the projection from an energy tank).
    #[arg(skip)]
    pub priority: Option<PrioritySettings>,
}

/// Eq. 3's levels and whether an energy tank pays their projection (`engine::control`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PrioritySettings {
    /// The control points of each level, highest first, by name.
    pub levels: Vec<Vec<String>>,
    /// Whether the projection is paid from an energy tank (default true).
    #[serde(default = "yes")]
    pub tank: bool,
}

fn yes() -> bool {
    true
}

impl StepSettings {
    /// Checks the values a file may set.
    pub fn validate(&self) -> Result<(), ConfigError> {
        if let Some(r) = self.joint_damping_rate {
            if !(r.is_finite() && r > 0.0 && r <= 1000.0) {
                return Err(refuse(
                    "joint_damping_rate",
                    format!("{r}: must be a rate in (0, 1000] 1/s"),
                ));
            }
        }
        for (name, p) in &self.points {
            let ok = |x: f64| x.is_finite() && (0.0..=100.0).contains(&x);
            if !ok(p.stiffness_scale) || !ok(p.damping_scale) {
                return Err(refuse(
                    &format!("points.{name}"),
                    "stiffness_scale and damping_scale must be numbers in [0, 100]",
                ));
            }
        }
        if let Some(f) = &self.feasibility {
            let pos = |x: f64| x.is_finite() && x > 0.0;
            if !(pos(f.error_m) && pos(f.error_rad) && f.after_ms.is_finite() && f.after_ms >= 0.0)
            {
                return Err(refuse(
                    "feasibility",
                    "error_m and error_rad must be positive, after_ms non-negative",
                ));
            }
        }
        Ok(())
    }

    /// The controller of `manikin` with these settings, and `scene` for the constraint stage. The
    /// settings are taken as given (a file's are checked by [`Self::validate`] first; the Z-width
    /// bench scales the hand's stiffness beyond a file's range on purpose).
    pub fn controller(
        &self,
        manikin: &ManikinArgs,
        scene: Option<Scene>,
    ) -> Result<Controller, ConfigError> {
        let model = manikin.load()?;
        let mut config = StepConfig::default_for(&model);
        let names: Vec<String> = config
            .control_points
            .iter()
            .map(|p| p.name.clone())
            .collect();
        for (name, s) in &self.points {
            let p = config
                .control_points
                .iter_mut()
                .find(|p| &p.name == name)
                .ok_or_else(|| {
                    refuse(
                        &format!("points.{name}"),
                        format!(
                            "not a control point of this manikin (one of {})",
                            names.join(", ")
                        ),
                    )
                })?;
            p.stiffness *= s.stiffness_scale;
            p.coupling_damping *= s.damping_scale;
        }
        if let Some(r) = self.joint_damping_rate {
            config.joint_damping.rate_per_s = r;
        }
        match self.gravity {
            // The embedded manikin and the scenes are Z up.
            Some(true) => config.gravity = Some(nalgebra::Vector3::new(0.0, 0.0, -9.81)),
            Some(false) => config.gravity = None,
            None => {}
        }
        config.balanced = self.balanced.unwrap_or(false);
        if let Some(p) = &self.priority {
            for n in p.levels.iter().flatten() {
                if !names.contains(n) {
                    return Err(refuse(
                        "priority.levels",
                        format!(
                            "`{n}` is not a control point of this manikin (one of {})",
                            names.join(", ")
                        ),
                    ));
                }
            }
            config.priority = Some(engine::control::TaskPriority {
                levels: p.levels.clone(),
                projection: engine::control::NullSpaceProjection::Weighted,
                tank: p.tank.then(engine::control::EnergyTank::default),
            });
        }
        config.constraints = scene.map(ConstraintConfig::with_scene);
        if let Some(c) = config.constraints.as_mut() {
            if let Some(j) = self.joint_limits {
                c.joint_limits = j;
            }
            if let Some(f) = self.friction {
                c.friction = f;
            }
            if let Some(sc) = self.self_collision {
                c.collision.self_collision = sc;
            }
            if let Some(f) = &self.feasibility {
                c.infeasible_error_m = f.error_m;
                c.infeasible_error_rad = f.error_rad;
                c.infeasible_after_steps = (f.after_ms * 1e-3 / config.dt).round().min(1e9) as u32;
            }
        }
        config.q0 = Some(manikin.initial_q(&model));
        Controller::new(model, config).map_err(|e| refuse("urdf", format!("the controller: {e}")))
    }
}
