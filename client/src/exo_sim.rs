//! A simulated exoskeleton worn by a simulated operator, for `manikin device-sim` and for in-process
//! tests of the haptic port. The device and the operator's hand are one point mass `m`; the
//! operator's arm pulls it towards an intent trajectory through a spring `k` and a damper `b`; the
//! device renders the wrench it received. Integrated at the device's period by semi-implicit Euler
//! (`v += a·T`, then `x += v·T`), so the work the device does in one period is exactly
//! `F·v(k+1)·T`: the sample reports the wrench rendered during the period that just ended with the
//! twist at its end, which is what the service's passivity observer multiplies.
//!
//! The command path has a configurable communication delay (whole periods) and sample-and-hold (the
//! rendered wrench is updated once every `hold_periods` periods): both make the coupling active on
//! purpose. Torques are rendered (reported) but the orientation is not simulated. No allocation,
//! no clock: time is the number of steps taken.

use engine::haptic::DeviceFrame;
use nalgebra::Vector3;

/// Longest communication delay the simulator holds, periods.
pub const MAX_DELAY_PERIODS: usize = 255;

/// The device and operator model.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ExoSimConfig {
    /// Device period, s.
    pub period_s: f64,
    /// Mass of the hand with the device's moving parts, kg.
    pub mass_kg: f64,
    /// Stiffness of the operator's arm towards the intent, N/m.
    pub arm_stiffness: f64,
    /// Damping of the operator's arm, N·s/m.
    pub arm_damping: f64,
    /// Delay of the command path, periods (at most [`MAX_DELAY_PERIODS`]).
    pub delay_periods: usize,
    /// The rendered wrench is updated once every this many periods (1: every period).
    pub hold_periods: usize,
}

impl Default for ExoSimConfig {
    fn default() -> Self {
        ExoSimConfig {
            period_s: 1e-3,
            mass_kg: 1.5,
            arm_stiffness: 300.0,
            arm_damping: 2.0 * (300.0f64 * 1.5).sqrt(),
            delay_periods: 0,
            hold_periods: 1,
        }
    }
}

/// What the operator intends: start at `start`, move by `reach` (m, world/device axes) along a
/// smoothstep over `reach_s`, then hold there, and after that trace circles of radius
/// `circle_m` in the plane normal to `reach` at `circle_hz`. Reaching "through" a surface is a push:
/// the arm's spring then presses with `k · depth`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Intent {
    /// Start position, m.
    pub start: Vector3<f64>,
    /// Displacement of the reach, m.
    pub reach: Vector3<f64>,
    /// Duration of the reach, s.
    pub reach_s: f64,
    /// Radius of the circles after the reach, m (0: none).
    pub circle_m: f64,
    /// Frequency of the circles, Hz.
    pub circle_hz: f64,
}

impl Intent {
    /// The intent's position and velocity at `t` s.
    pub fn at(&self, t: f64) -> (Vector3<f64>, Vector3<f64>) {
        let s = if self.reach_s > 0.0 {
            (t / self.reach_s).clamp(0.0, 1.0)
        } else {
            1.0
        };
        let moving = self.reach_s > 0.0 && t > 0.0 && t < self.reach_s;
        let ds = if moving {
            6.0 * s * (1.0 - s) / self.reach_s
        } else {
            0.0
        };
        let mut p = self.start + self.reach * (3.0 * s * s - 2.0 * s * s * s);
        let mut v = self.reach * ds;
        if self.circle_m > 0.0 && t > self.reach_s {
            let n = self.reach.try_normalize(1e-12).unwrap_or(Vector3::z());
            let a = n
                .cross(&Vector3::x())
                .try_normalize(1e-6)
                .unwrap_or(Vector3::y());
            let b = n.cross(&a);
            let w = 2.0 * core::f64::consts::PI * self.circle_hz;
            let tc = t - self.reach_s;
            let ramp = tc.min(1.0);
            let (c, sn) = ((w * tc).cos(), (w * tc).sin());
            p += (a * sn + b * (c - 1.0)) * self.circle_m * ramp;
            v += (a * c - b * sn) * self.circle_m * ramp * w;
        }
        (p, v)
    }
}

/// Most waypoints an [`Approach`] holds.
pub const MAX_WAYPOINTS: usize = 8;

/// A path the intent follows before its [`Intent`]: from `start` through `points` (absolute, m)
/// in order, each leg a smoothstep of `segment_s`; the intent then begins (its clock starts when
/// the approach ends), so its `start` should be the last waypoint. For "reach over the table, then
/// down onto it and push": the approach lifts the hand over the table's edge, the intent reaches
/// through the table top.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Approach {
    /// Where the device starts, m.
    pub start: Vector3<f64>,
    points: [Vector3<f64>; MAX_WAYPOINTS],
    count: usize,
    /// Duration of each leg, s.
    pub segment_s: f64,
}

impl Approach {
    /// No approach: the device starts at `start` and the intent begins at once.
    pub fn none(start: Vector3<f64>) -> Approach {
        Approach {
            start,
            points: [Vector3::zeros(); MAX_WAYPOINTS],
            count: 0,
            segment_s: 0.0,
        }
    }

    /// From `start` through `points`, `segment_s` per leg; `None` with more than
    /// [`MAX_WAYPOINTS`] points, or a leg duration that is not finite and positive.
    pub fn through(
        start: Vector3<f64>,
        points: &[Vector3<f64>],
        segment_s: f64,
    ) -> Option<Approach> {
        if points.len() > MAX_WAYPOINTS
            || !(points.is_empty() || segment_s.is_finite() && segment_s > 0.0)
        {
            return None;
        }
        let mut a = Approach::none(start);
        a.points[..points.len()].copy_from_slice(points);
        a.count = points.len();
        a.segment_s = segment_s;
        Some(a)
    }

    /// The waypoints.
    pub fn points(&self) -> &[Vector3<f64>] {
        &self.points[..self.count]
    }

    /// How long the approach lasts, s.
    pub fn duration_s(&self) -> f64 {
        self.count as f64 * self.segment_s
    }

    /// Position and velocity at `t` s, while `t` < [`Approach::duration_s`].
    fn at(&self, t: f64) -> (Vector3<f64>, Vector3<f64>) {
        let k = ((t / self.segment_s).floor().max(0.0) as usize).min(self.count.saturating_sub(1));
        let from = if k == 0 {
            self.start
        } else {
            self.points[k - 1]
        };
        let d = self.points[k] - from;
        let s = ((t - k as f64 * self.segment_s) / self.segment_s).clamp(0.0, 1.0);
        (
            from + d * (3.0 * s * s - 2.0 * s * s * s),
            d * (6.0 * s * (1.0 - s) / self.segment_s),
        )
    }
}

/// One sample of the simulated device.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ExoSample {
    /// End-effector position, m.
    pub position: Vector3<f64>,
    /// End-effector velocity, m/s.
    pub velocity: Vector3<f64>,
    /// Wrench rendered on the operator during the period that ended now, `[f; τ]`.
    pub applied_wrench: [f64; 6],
    /// The intent's position now.
    pub intent: Vector3<f64>,
}

/// The simulator's state.
#[derive(Clone, Debug)]
pub struct ExoSim {
    config: ExoSimConfig,
    approach: Approach,
    intent: Intent,
    x: Vector3<f64>,
    v: Vector3<f64>,
    line: [[f64; 6]; MAX_DELAY_PERIODS + 1],
    head: usize,
    rendered: [f64; 6],
    steps: u64,
}

impl ExoSim {
    /// A device at rest at the intent's start; the delay line starts at zero wrench.
    pub fn new(config: ExoSimConfig, intent: Intent) -> ExoSim {
        ExoSim::with_approach(config, Approach::none(intent.start), intent)
    }

    /// A device at rest at the approach's start, whose intent follows the approach and then
    /// `intent`.
    pub fn with_approach(config: ExoSimConfig, approach: Approach, intent: Intent) -> ExoSim {
        let mut config = config;
        config.delay_periods = config.delay_periods.min(MAX_DELAY_PERIODS);
        config.hold_periods = config.hold_periods.max(1);
        ExoSim {
            config,
            approach,
            intent,
            x: approach.start,
            v: Vector3::zeros(),
            line: [[0.0; 6]; MAX_DELAY_PERIODS + 1],
            head: 0,
            rendered: [0.0; 6],
            steps: 0,
        }
    }

    /// Moves the hand, at rest so far in its intent's frame, into the world by `carrier` (call
    /// once, before the first [`ExoSim::step_carried`]).
    pub fn carry_to(&mut self, carrier: &DeviceFrame) {
        (self.x, self.v) = self.carried((self.x, self.v), Some(carrier));
    }

    /// The configuration (delay and hold clamped to their ranges).
    pub fn config(&self) -> &ExoSimConfig {
        &self.config
    }

    /// Time simulated so far, s.
    pub fn time_s(&self) -> f64 {
        self.steps as f64 * self.config.period_s
    }

    /// The intent's position and velocity at `t` s: the approach, then the [`Intent`].
    pub fn intent_at(&self, t: f64) -> (Vector3<f64>, Vector3<f64>) {
        let ta = self.approach.duration_s();
        if t < ta {
            self.approach.at(t)
        } else {
            self.intent.at(t - ta)
        }
    }

    /// One period: `received` is the wrench the driver has now (newest command, or zero from the
    /// watchdog); it enters the delay line, the wrench leaving it is sampled every `hold_periods`
    /// and rendered during the period while the operator's arm pulls towards the intent. A
    /// non-finite wrench renders as zero.
    pub fn step(&mut self, received: &[f64; 6]) -> ExoSample {
        self.step_carried(received, None, self.config.period_s)
    }

    /// [`ExoSim::step`] for an operator whose shoulder is carried by a moving frame: the
    /// intent's path is given in `carrier`'s frame (the trunk the mocap tracks), and the hand, its
    /// mass and the arm's spring and damper live in the world. `received` is the wrench in the
    /// world. The sample's position and velocity are the world's; a worn device reports them
    /// relative to its base ([`DeviceFrame`]'s inverse), a grounded one in its fixed frame.
    /// `None` is [`ExoSim::step`] (one fixed frame for everything). The hand is integrated over
    /// `dt_s`, the time the carrier moved since the last period (a late period of the driver
    /// lasts longer for the body that carries the arm, too).
    pub fn step_carried(
        &mut self,
        received: &[f64; 6],
        carrier: Option<&DeviceFrame>,
        dt_s: f64,
    ) -> ExoSample {
        let c = self.config;
        let n = MAX_DELAY_PERIODS + 1;
        self.line[self.head] = if received.iter().all(|x| x.is_finite()) {
            *received
        } else {
            [0.0; 6]
        };
        let delayed = self.line[(self.head + n - c.delay_periods) % n];
        self.head = (self.head + 1) % n;
        if self.steps.is_multiple_of(c.hold_periods as u64) {
            self.rendered = delayed;
        }
        let t = self.time_s();
        let (xr, vr) = self.carried(self.intent_at(t), carrier);
        let f = Vector3::new(self.rendered[0], self.rendered[1], self.rendered[2]);
        let a = (c.arm_stiffness * (xr - self.x) + c.arm_damping * (vr - self.v) + f) / c.mass_kg;
        self.v += a * dt_s;
        self.x += self.v * dt_s;
        self.steps += 1;
        ExoSample {
            position: self.x,
            velocity: self.v,
            applied_wrench: self.rendered,
            intent: self.carried(self.intent_at(self.time_s()), carrier).0,
        }
    }

    /// The intent's position and velocity in the world when its path is carried by `carrier`.
    fn carried(
        &self,
        (p, v): (Vector3<f64>, Vector3<f64>),
        carrier: Option<&DeviceFrame>,
    ) -> (Vector3<f64>, Vector3<f64>) {
        match carrier {
            None => (p, v),
            Some(f) => f.point_to_world(&p, &v),
        }
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    fn intent() -> Intent {
        Intent {
            start: Vector3::new(0.0, 0.0, 1.0),
            reach: Vector3::new(0.0, 0.0, -0.1),
            reach_s: 1.0,
            circle_m: 0.0,
            circle_hz: 0.5,
        }
    }

    #[test]
    fn free_hand_follows_the_intent() {
        let mut s = ExoSim::new(ExoSimConfig::default(), intent());
        let mut last = None;
        for _ in 0..3000 {
            last = Some(s.step(&[0.0; 6]));
        }
        let x = last.unwrap().position;
        assert!((x.z - 0.9).abs() < 1e-4, "{x:?}");
    }

    #[test]
    fn the_approach_visits_its_waypoints_then_the_intent_reaches() {
        let start = Vector3::new(0.0, 0.0, 1.0);
        let (w1, w2) = (Vector3::new(0.0, 0.0, 1.1), Vector3::new(0.2, 0.0, 1.1));
        let a = Approach::through(start, &[w1, w2], 0.5).unwrap();
        let intent = Intent {
            start: w2,
            reach: Vector3::new(0.0, 0.0, -0.3),
            ..intent()
        };
        let mut s = ExoSim::with_approach(ExoSimConfig::default(), a, intent);
        assert_eq!(s.intent_at(0.0).0, start);
        assert!((s.intent_at(0.5).0 - w1).norm() < 1e-12);
        assert!((s.intent_at(0.25).0 - (start + w1) / 2.0).norm() < 1e-12);
        assert!((s.intent_at(1.0).0 - w2).norm() < 1e-12);
        // Continuous at the legs' joints, at rest there.
        assert!((s.intent_at(0.5 - 1e-9).0 - w1).norm() < 1e-6);
        assert!(s.intent_at(0.5).1.norm() < 1e-12);
        let (mut z_min, mut x_max) = (f64::INFINITY, f64::NEG_INFINITY);
        let mut last = None;
        for k in 0..4000 {
            let x = s.step(&[0.0; 6]);
            if k < 1000 {
                z_min = z_min.min(x.position.z);
            }
            if k < 500 {
                x_max = x_max.max(x.position.x);
            }
            last = Some(x);
        }
        // Up first, not forward; then forward, never down; then the reach.
        assert!(x_max < 1e-9 && z_min > 1.0 - 1e-6, "{x_max} {z_min}");
        assert!((last.unwrap().position - Vector3::new(0.2, 0.0, 0.8)).norm() < 1e-4);
        assert!(Approach::through(start, &[w1; MAX_WAYPOINTS + 1], 0.5).is_none());
        assert!(Approach::through(start, &[w1], 0.0).is_none());
    }

    #[test]
    fn a_constant_push_balances_the_arm() {
        let mut s = ExoSim::new(ExoSimConfig::default(), intent());
        let mut last = None;
        for _ in 0..5000 {
            last = Some(s.step(&[0.0, 0.0, 15.0, 0.0, 0.0, 0.0]));
        }
        // 15 N up against 300 N/m: 5 cm above the intent.
        assert!((last.unwrap().position.z - 0.95).abs() < 1e-4);
    }

    #[test]
    fn the_delay_line_delays_by_whole_periods_and_holds() {
        let cfg = ExoSimConfig {
            delay_periods: 3,
            hold_periods: 2,
            ..ExoSimConfig::default()
        };
        let mut s = ExoSim::new(cfg, intent());
        let mut rendered = Vec::new();
        for k in 0..10 {
            rendered.push(s.step(&[k as f64, 0.0, 0.0, 0.0, 0.0, 0.0]).applied_wrench[0]);
        }
        // Delayed by 3 (zeros first), sampled on even steps and held.
        assert_eq!(
            rendered,
            vec![0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 3.0, 3.0, 5.0, 5.0]
        );
    }
}
