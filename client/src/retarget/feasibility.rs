//! Which retargeted points the manikin could not follow, and when: intervals per point, with the
//! reason (out of reach, a contact, a joint limit, balance) the step gave.

use super::*;

/// Feasibility watch settings.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FeasibilityConfig {
    /// A point is in trouble while its position error exceeds this (m).
    pub threshold_m: f64,
    /// ... and infeasible once the trouble lasts longer than this (s).
    pub min_duration_s: f64,
}

impl Default for FeasibilityConfig {
    fn default() -> Self {
        FeasibilityConfig {
            threshold_m: 0.05,
            min_duration_s: 0.25,
        }
    }
}

/// Why a point could not follow.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Reason {
    /// Out of the manikin's reach (the default when nothing else is known).
    Reach,
    /// A joint of the point's chain held at its limit (the step's joint-limit rows pushing).
    JointLimit,
    /// The target went under the floor, or a contact on the point's chain pushed back.
    Contact,
    /// Balanced mode: the contacts did not carry the body (a push from the sky was needed).
    Balance,
}

impl Reason {
    /// The step's diagnosis of a point (`engine::step::Feasibility`) as a reason, if it has one.
    pub fn from_step(f: engine::step::Feasibility) -> Option<Reason> {
        use engine::step::Feasibility as F;
        match f {
            F::Feasible => None,
            F::BlockedByContact => Some(Reason::Contact),
            F::BlockedByJointLimit => Some(Reason::JointLimit),
            F::OutOfReach => Some(Reason::Reach),
            F::BlockedByBalance => Some(Reason::Balance),
        }
    }

    /// The reason bits of an AvatarState point (`shm_types::point_flags`), if it is infeasible.
    pub fn from_point_flags(flags: u32) -> Option<Reason> {
        use shm_types::point_flags as pf;
        if flags & pf::INFEASIBLE == 0 {
            None
        } else if flags & pf::REASON_CONTACT != 0 {
            Some(Reason::Contact)
        } else if flags & pf::REASON_JOINT_LIMIT != 0 {
            Some(Reason::JointLimit)
        } else if flags & pf::REASON_BALANCE != 0 {
            Some(Reason::Balance)
        } else {
            Some(Reason::Reach)
        }
    }

    /// The reason's name in reports: `reach`, `joint_limit`, `contact` or `balance`.
    pub fn as_str(self) -> &'static str {
        match self {
            Reason::Reach => "reach",
            Reason::JointLimit => "joint_limit",
            Reason::Contact => "contact",
            Reason::Balance => "balance",
        }
    }
}

/// An interval during which a point was infeasible.
#[derive(Debug, Clone, PartialEq)]
pub struct Interval {
    /// When the error rose above the threshold (s, on the clock given to `update`).
    pub start_s: f64,
    /// When it fell back below (s), or when the watch was finished.
    pub end_s: f64,
    /// Name of the control point.
    pub point: String,
    /// The strongest reason seen during the interval (contact over joint limit over reach).
    pub reason: Reason,
    /// Largest position error during the interval (m).
    pub max_error_m: f64,
}

#[derive(Debug, Clone, Default)]
struct Watch {
    since: Option<f64>,
    /// The strongest reason seen during the interval (contact over joint limit over reach).
    reason: Option<Reason>,
    max_error: f64,
}

/// Flags each point infeasible when its error stays above the threshold for longer than the set
/// time; the interval runs from when the error rose above the threshold to when it fell back.
#[derive(Debug, Clone)]
pub struct Feasibility {
    /// Threshold and duration.
    pub cfg: FeasibilityConfig,
    names: Vec<String>,
    watch: Vec<Watch>,
    /// The closed intervals so far (sorted by start after [`Feasibility::finish`]).
    pub intervals: Vec<Interval>,
}

impl Feasibility {
    /// A watch of the points named `names` (indexed as in `update`), none in trouble yet.
    pub fn new(cfg: FeasibilityConfig, names: Vec<String>) -> Feasibility {
        Feasibility {
            cfg,
            watch: vec![Watch::default(); names.len()],
            names,
            intervals: Vec::new(),
        }
    }

    /// True while point `i` is flagged.
    pub fn is_infeasible(&self, i: usize, t: f64) -> bool {
        self.watch
            .get(i)
            .and_then(|w| w.since)
            .is_some_and(|s| t - s > self.cfg.min_duration_s)
    }

    /// Feeds point `i`'s error at time `t`, with the reason known this step if any (the target
    /// under the floor, or the step's own diagnosis: a contact or a joint limit on the chain).
    pub fn update(&mut self, i: usize, t: f64, error_m: f64, reason: Option<Reason>) {
        let min = self.cfg.min_duration_s;
        let Some(w) = self.watch.get_mut(i) else {
            return;
        };
        if error_m > self.cfg.threshold_m || !error_m.is_finite() {
            w.since.get_or_insert(t);
            w.reason = w.reason.max(reason);
            w.max_error = w.max_error.max(error_m);
        } else if let Some(since) = w.since.take() {
            if t - since > min {
                self.intervals.push(Interval {
                    start_s: since,
                    end_s: t,
                    point: self.names[i].clone(),
                    reason: w.reason.unwrap_or(Reason::Reach),
                    max_error_m: w.max_error,
                });
            }
            *w = Watch::default();
        }
    }

    /// Closes the open intervals at `t`.
    pub fn finish(&mut self, t: f64) {
        for i in 0..self.watch.len() {
            self.update(i, t, 0.0, None);
        }
        self.intervals
            .sort_by(|a, b| a.start_s.total_cmp(&b.start_s));
    }
}
