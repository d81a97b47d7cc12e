//! The Z-width of the haptic port (Colgate and Brown, 1994: the range of impedances a haptic display
//! renders passively): the lowest damping the operator feels in free air, and the stiffest virtual
//! wall that stays passive and settles, with 0, 1, 2 and 5 ms of device delay, the passivity
//! controller off and on.
//!
//! In-process and deterministic: the service's own tick (`service::tick::Tick`: the command from the
//! newest device state before the step, the soft engage, the port's shaping and passivity
//! observer/controller) on a synthetic 1 kHz device clock, coupled to the simulated exoskeleton and
//! operator of `client::exo_sim` (a 1.5 kg hand on a 300 N/m arm, critically damped, 42 N·s/m),
//! whose command path delays by whole device periods. The wall is a box of the manikin's scene in
//! front of the standing right hand; the operator reaches through it and pushes. The hand stops on
//! the box (the LCP's contact), so the device renders the hand's coupling: the wall the operator
//! feels is `K_c` (eq. 9's stiffness at the hand) with `B_c`, and `K_c` is what the sweep varies.
//!
//! A wall is *rendered* when the run's observed energy stays `E ≥ −ε` (Hannaford and Ryu's
//! observer, `ε` = 0.03 J as in `tests/it/haptic_passivity.rs`), no step goes non-finite, and the
//! contact settles: the felt force along the push varies by at most 1 N peak to peak over the last
//! 0.5 s (a growing or sustained oscillation does not). The stiffest rendered wall is found by
//! bisection on log K_c between 250 N/m and 256 000 N/m.

use client::exo_sim::{Approach, ExoSim, ExoSimConfig, Intent};
use engine::contact::scene::{Scene, SceneBox};
use engine::haptic::PortConfig;
use engine::mocap_targets::MocapTiming;
use nalgebra::{Isometry3, Vector3};
use serde::Serialize;
use service::tick::Tick;
use shm_types::{DeviceState, Pose};

use crate::common::ManikinArgs;
use service::config::{PointScales, StepSettings, HAPTIC_JOINT_DAMPING_RATE};

/// Tolerance on the observed energy, J (the passivity tests' ε).
pub(super) const EPS_J: f64 = 0.03;
/// Largest peak-to-peak felt force along the push over the last [`SETTLE_WINDOW_S`] of a settled
/// contact, N.
const SETTLED_P2P_N: f64 = 1.0;
const SETTLE_WINDOW_S: f64 = 0.5;
/// Smallest mean felt force over that window of a run that leans on the wall, N.
const PUSHING_N: f64 = 5.0;
/// The device delays of the table, ms (whole 1 ms device periods).
pub(super) const DELAYS_MS: [usize; 4] = [0, 1, 2, 5];
/// The bisection's bracket on K_c, N/m.
const K_LOW: f64 = 250.0;
const K_HIGH: f64 = 256_000.0;
/// The default manikin's hand coupling (`StepConfig::default_for`), N/m and N·s/m.
const K_HAND: f64 = 2000.0;
const B_HAND: f64 = 80.0;
/// The operator: the hand's mass with the device's moving parts, kg, and the arm's spring, N/m
/// (device-sim's defaults); the arm is critically damped.
const MASS_KG: f64 = 1.5;
const K_OP: f64 = 300.0;
/// The wall's face ahead of the standing hand's frame (the wrist), m, and the operator's reach
/// through it, m, over [`REACH_S`].
const WALL_AHEAD_M: f64 = 0.08;
const REACH_M: f64 = 0.10;
const REACH_S: f64 = 1.0;
/// Length of a wall run, s.
const WALL_RUN_S: f64 = 3.0;
/// The free-air reach (device-sim's `--reach 0.1,0,0.15 --reach-s 1`), and the speeds counted, m/s.
const FREE_REACH_M: [f64; 3] = [0.1, 0.0, 0.15];
const FREE_RUN_S: f64 = 2.5;
const FREE_MIN_SPEED: f64 = 0.05;
/// The soft engage (0.5 s) is not counted in free air, s.
const FREE_FROM_S: f64 = 0.6;

/// One wall run.
#[derive(Serialize, Clone, Copy, Debug)]
pub(super) struct WallRun {
    pub stiffness_n_per_m: f64,
    pub min_energy_j: f64,
    /// Peak-to-peak felt force along the push over the last 0.5 s, N.
    pub force_p2p_n: f64,
    /// Mean felt force along the push over the last 0.5 s, N (the operator pushes with this).
    pub force_mean_n: f64,
    pub nonfinite: bool,
    /// Steps with contact rows between the hand or arm and the wall (within the contact margin).
    pub contact_steps: u64,
    pub passive: bool,
    pub settled: bool,
}

impl WallRun {
    /// Passive (E ≥ −ε), settled and finite: the wall is rendered.
    pub fn rendered(&self) -> bool {
        self.passive && self.settled && !self.nonfinite && self.force_mean_n >= PUSHING_N
    }

    /// Why a run does not render its wall.
    fn failure(&self) -> &'static str {
        if self.nonfinite {
            "non-finite step"
        } else if self.force_mean_n < PUSHING_N {
            "not pushing"
        } else if !self.passive {
            "E < -eps"
        } else if !self.settled {
            "oscillation"
        } else {
            "-"
        }
    }
}

/// The stiffest rendered wall with one delay and controller setting.
#[derive(Serialize, Clone, Debug)]
pub(super) struct StiffestWall {
    /// The stiffest K_c rendered, N/m (0 when even the bracket's low end is not).
    pub stiffness_n_per_m: f64,
    /// The run at that stiffness (the low end's when none is rendered).
    pub at: WallRun,
    /// The first stiffer run that failed (none when the bracket's high end is rendered).
    pub above: Option<WallRun>,
    /// Why `above` failed.
    pub above_fails_by: &'static str,
}

/// One row of the table: a device delay.
#[derive(Serialize, Clone, Debug)]
pub(super) struct ZWidthRow {
    pub delay_ms: usize,
    /// Free air: `Σ −F·v / Σ |v|²` along the reach at speeds over 0.05 m/s, default K_c, the
    /// controller on, N·s/m.
    pub free_air_damping_n_s_per_m: f64,
    /// Largest felt force over that reach, N.
    pub free_air_max_force_n: f64,
    pub controller_off: StiffestWall,
    pub controller_on: StiffestWall,
    /// `controller_on / controller_off` stiffness (0 when off renders none).
    pub ratio_on_vs_off: f64,
}

/// The Z-width section of the report.
#[derive(Serialize, Clone, Debug)]
pub(super) struct ZWidth {
    pub rows: Vec<ZWidthRow>,
    pub eps_j: f64,
    pub coupling_damping_n_s_per_m: f64,
    pub default_stiffness_n_per_m: f64,
    pub operator: &'static str,
    pub criterion: &'static str,
    pub bisection_steps: usize,
    pub literature: &'static str,
}

/// The literature the table is read against, as docs/guide/benchmarks.md states it.
const LITERATURE: &str =
    "Colgate and Brown (1994) define the Z-width as the dynamic range of impedances \
a display renders passively, with the sampled wall's condition b > KT/2 + |B| (b the device's \
physical damping, T the sample period, K and B the virtual wall's); Hannaford and Ryu (2002) show \
the time-domain passivity observer and controller stabilising walls that are active without it. \
Their exact experimental figures were not found through this project's search tool and are not \
quoted; the comparison is with the form of their results: the passive stiffness falls as delay \
grows, and the observer and controller extend the walls rendered.";

/// The run's manikin and port, with the hand's coupling at `k` N/m and a wall in the scene
/// (`wall`), or none.
fn tick_for(
    manikin: &ManikinArgs,
    k: f64,
    wall: bool,
    controller_on: bool,
) -> anyhow::Result<(Tick, Isometry3<f64>)> {
    // Where the standing hand is, for the wall (the same manikin, no scene).
    let probe = manikin.controller()?;
    let hand = probe
        .point_names()
        .iter()
        .position(|n| n == "right_hand")
        .ok_or_else(|| anyhow::anyhow!("the manikin has no right_hand control point"))?;
    let start = probe.point_pose(hand);
    let scene = wall.then(|| {
        let h = start.translation.vector;
        let half = Vector3::new(0.05, 0.25, 0.3);
        Scene {
            name: "zwidth".into(),
            floor_height: None,
            floor_friction: engine::contact::scene::FLOOR_FRICTION,
            boxes: vec![SceneBox {
                name: "wall".into(),
                pose: Isometry3::translation(h.x + WALL_AHEAD_M + half.x, h.y, h.z),
                half_extents: half,
                friction: engine::contact::scene::BODY_FRICTION,
            }],
            convexes: vec![],
            targets: vec![],
        }
    });
    // Serve's B_a rate for the haptic port; self-collision off: the wall is the scene's only
    // contact (joint limits stay on).
    let mut file = StepSettings {
        self_collision: Some(false),
        joint_damping_rate: Some(HAPTIC_JOINT_DAMPING_RATE),
        ..StepSettings::default()
    };
    file.points.insert(
        "right_hand".into(),
        PointScales {
            stiffness_scale: k / K_HAND,
            damping_scale: 1.0,
        },
    );
    let c = file.controller(manikin, scene)?;
    let mut port = PortConfig::default();
    let spec = &c.config().control_points[hand];
    port.passivity.storage_stiffness = [spec.stiffness[0], spec.stiffness[3]];
    port.passivity.enabled = controller_on;
    let timing = MocapTiming {
        timeout_ns: 500_000_000,
        fade_ns: 300_000_000,
    };
    Ok((Tick::new(c, port, timing, 1)?, start))
}

/// A simulated exoskeleton at `start` reaching by `reach` over `reach_s`, `delay` periods late.
fn device(start: Vector3<f64>, reach: Vector3<f64>, delay: usize) -> ExoSim {
    ExoSim::with_approach(
        ExoSimConfig {
            period_s: 1e-3,
            mass_kg: MASS_KG,
            arm_stiffness: K_OP,
            arm_damping: 2.0 * (K_OP * MASS_KG).sqrt(),
            delay_periods: delay,
            hold_periods: 1,
        },
        Approach::none(start),
        Intent {
            start,
            reach,
            reach_s: REACH_S,
            circle_m: 0.0,
            circle_hz: 0.5,
        },
    )
}

/// Runs the tick and the device together for `secs` on a synthetic 1 kHz clock; `each(k, sample,
/// tick)` sees every device period.
fn couple(
    tick: &mut Tick,
    sim: &mut ExoSim,
    rotation: [f64; 4],
    secs: f64,
    mut each: impl FnMut(u64, &client::exo_sim::ExoSample, &Tick),
) {
    let mut wrench = [0.0; 6];
    let t0 = 1_000_000_000u64;
    for k in 0..(secs * 1000.0) as u64 {
        let t = t0 + k * 1_000_000;
        let sample = sim.step(&wrench);
        let (x, v) = (sample.position, sample.velocity);
        let s = DeviceState {
            seq: k + 1,
            timestamp_ns: t,
            session: 42,
            period_ns: 1_000_000,
            pose: Pose {
                position_m: [x.x, x.y, x.z],
                rotation_xyzw: rotation,
            },
            twist: [v.x, v.y, v.z, 0.0, 0.0, 0.0],
            applied_wrench: sample.applied_wrench,
            ..DeviceState::default()
        };
        let accepted = tick.accept_device(&s, t);
        tick.answer(t, t, 2, !accepted, |c| wrench = c.wrench);
        each(k, &sample, &*tick);
    }
}

fn rotation_of(pose: &Isometry3<f64>) -> [f64; 4] {
    let q = pose.rotation.coords;
    [q[0], q[1], q[2], q[3]]
}

/// One wall run at K_c = `k`.
pub(super) fn wall_run(
    manikin: &ManikinArgs,
    k: f64,
    delay_ms: usize,
    controller_on: bool,
) -> anyhow::Result<WallRun> {
    let (mut tick, start) = tick_for(manikin, k, true, controller_on)?;
    let s0 = start.translation.vector;
    let mut sim = device(s0, Vector3::new(REACH_M, 0.0, 0.0), delay_ms);
    let window_from = ((WALL_RUN_S - SETTLE_WINDOW_S) * 1000.0) as u64;
    let (mut lo, mut hi, mut sum, mut n) = (f64::INFINITY, f64::NEG_INFINITY, 0.0, 0u64);
    let (mut nonfinite, mut contact_steps) = (false, 0u64);
    couple(
        &mut tick,
        &mut sim,
        rotation_of(&start),
        WALL_RUN_S,
        |k, sample, tick| {
            let out = tick.controller().outputs();
            nonfinite |= out.nonfinite;
            if out.constraints.contacts > 0 {
                contact_steps += 1;
            }
            if k >= window_from {
                // The felt force along the push (the wall pushes the operator back: −x).
                let f = -sample.applied_wrench[0];
                lo = lo.min(f);
                hi = hi.max(f);
                sum += f;
                n += 1;
            }
        },
    );
    let min_energy_j = tick.port().observer.min_energy_j;
    let p2p = if n > 0 { hi - lo } else { f64::INFINITY };
    Ok(WallRun {
        stiffness_n_per_m: k,
        min_energy_j,
        force_p2p_n: p2p,
        force_mean_n: if n > 0 { sum / n as f64 } else { 0.0 },
        nonfinite,
        contact_steps,
        passive: min_energy_j >= -EPS_J,
        settled: p2p <= SETTLED_P2P_N,
    })
}

/// The stiffest rendered wall by bisection on log K_c in `[K_LOW, K_HIGH]`, `steps` halvings.
pub(super) fn stiffest_wall(
    manikin: &ManikinArgs,
    delay_ms: usize,
    controller_on: bool,
    steps: usize,
) -> anyhow::Result<StiffestWall> {
    let low = wall_run(manikin, K_LOW, delay_ms, controller_on)?;
    if !low.rendered() {
        return Ok(StiffestWall {
            stiffness_n_per_m: 0.0,
            at: low,
            above: Some(low),
            above_fails_by: low.failure(),
        });
    }
    let high = wall_run(manikin, K_HIGH, delay_ms, controller_on)?;
    if high.rendered() {
        return Ok(StiffestWall {
            stiffness_n_per_m: K_HIGH,
            at: high,
            above: None,
            above_fails_by: "-",
        });
    }
    let (mut good, mut bad) = (low, high);
    for _ in 0..steps {
        let k = (good.stiffness_n_per_m * bad.stiffness_n_per_m).sqrt();
        let r = wall_run(manikin, k, delay_ms, controller_on)?;
        if r.rendered() {
            good = r;
        } else {
            bad = r;
        }
    }
    Ok(StiffestWall {
        stiffness_n_per_m: good.stiffness_n_per_m,
        at: good,
        above: Some(bad),
        above_fails_by: bad.failure(),
    })
}

/// Free air at the default K_c, the controller on: the felt damping `Σ −F·v / Σ |v|²` over the
/// reach's samples faster than 0.05 m/s after the engage (N·s/m), and the largest felt force (N).
pub(super) fn free_air(manikin: &ManikinArgs, delay_ms: usize) -> anyhow::Result<(f64, f64)> {
    let (mut tick, start) = tick_for(manikin, K_HAND, false, true)?;
    let s0 = start.translation.vector;
    let mut sim = device(s0, Vector3::from(FREE_REACH_M), delay_ms);
    let from = (FREE_FROM_S * 1000.0) as u64;
    let (mut power, mut speed2, mut max_f) = (0.0, 0.0, 0.0f64);
    couple(
        &mut tick,
        &mut sim,
        rotation_of(&start),
        FREE_RUN_S,
        |k, sample, _| {
            if k < from {
                return;
            }
            let f = Vector3::from_column_slice(&sample.applied_wrench[..3]);
            let v = sample.velocity;
            max_f = max_f.max(f.norm());
            if v.norm() > FREE_MIN_SPEED {
                power += -f.dot(&v);
                speed2 += v.norm_squared();
            }
        },
    );
    let b = if speed2 > 0.0 { power / speed2 } else { 0.0 };
    Ok((b, max_f))
}

/// The table: every delay of [`DELAYS_MS`], controller off and on, `steps` bisection halvings.
pub(super) fn zwidth(manikin: &ManikinArgs, steps: usize) -> anyhow::Result<ZWidth> {
    let mut rows = Vec::new();
    for delay_ms in DELAYS_MS {
        let (b, max_f) = free_air(manikin, delay_ms)?;
        let off = stiffest_wall(manikin, delay_ms, false, steps)?;
        let on = stiffest_wall(manikin, delay_ms, true, steps)?;
        let ratio = if off.stiffness_n_per_m > 0.0 {
            on.stiffness_n_per_m / off.stiffness_n_per_m
        } else {
            0.0
        };
        rows.push(ZWidthRow {
            delay_ms,
            free_air_damping_n_s_per_m: b,
            free_air_max_force_n: max_f,
            controller_off: off,
            controller_on: on,
            ratio_on_vs_off: ratio,
        });
    }
    Ok(ZWidth {
        rows,
        eps_j: EPS_J,
        coupling_damping_n_s_per_m: B_HAND,
        default_stiffness_n_per_m: K_HAND,
        operator: "client::exo_sim: 1.5 kg hand, 300 N/m arm, critically damped (42.4 N·s/m), 1 kHz, command path delayed by whole periods",
        criterion: "rendered: E >= -eps (0.03 J), every step finite, the operator leaning on the wall (mean felt force >= 5 N over the last 0.5 s), and the felt force along the push within 1 N peak to peak over the last 0.5 s of a 3 s push (no growing or sustained oscillation); bisection on log K_c in [250, 256000] N/m, B_c fixed",
        bisection_steps: steps,
        literature: LITERATURE,
    })
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    /// The properties the table exists to show, and that could fail: the stiffest rendered wall
    /// falls as the device's delay grows (0 → 5 ms, controller off), and with 2 ms of delay the
    /// passivity controller renders a stiffer one than without it. Deterministic (a synthetic
    /// clock), so exact comparisons. (With 5 ms the controller renders a softer wall: its damping,
    /// up to 300 N·s/m, itself arrives 5 ms late; the bench's table shows it.)
    #[test]
    fn the_stiffest_passive_wall_falls_with_delay_and_the_controller_raises_it_at_2_ms() {
        let m = ManikinArgs::embedded();
        let steps = 5;
        let off0 = stiffest_wall(&m, 0, false, steps).unwrap();
        let off5 = stiffest_wall(&m, 5, false, steps).unwrap();
        let off2 = stiffest_wall(&m, 2, false, steps).unwrap();
        let on2 = stiffest_wall(&m, 2, true, steps).unwrap();
        let k = |w: &StiffestWall| w.stiffness_n_per_m;
        eprintln!(
            "K_max: 0 ms off {:.0}, 5 ms off {:.0}, 2 ms off {:.0}, 2 ms on {:.0} N/m; above 2 ms off: {:?}",
            k(&off0),
            k(&off5),
            k(&off2),
            k(&on2),
            off2.above
        );
        // The default coupling renders its wall without delay, and the run is a real push.
        assert!(k(&off0) >= K_HAND, "{off0:?}");
        assert!(off0.at.force_mean_n > PUSHING_N, "{off0:?}");
        assert!(
            k(&off5) < k(&off0),
            "5 ms: {} N/m, 0 ms: {} N/m",
            k(&off5),
            k(&off0)
        );
        assert!(
            k(&off5) < k(&off2),
            "5 ms: {} N/m, 2 ms: {} N/m",
            k(&off5),
            k(&off2)
        );
        assert!(
            k(&on2) > k(&off2),
            "2 ms: controller on {} N/m <= off {} N/m",
            k(&on2),
            k(&off2)
        );
    }

    /// Free air stays light: the felt damping along device-sim's reach is a small fraction of the
    /// issue's 120 N·s/m.
    #[test]
    fn free_air_felt_damping_is_light() {
        let (b, f) = free_air(&ManikinArgs::embedded(), 0).unwrap();
        eprintln!("free air: {b:.2} N·s/m, max {f:.2} N");
        assert!(b.is_finite() && b < 20.0, "{b} N·s/m");
        assert!(f < 5.0, "{f} N");
    }
}
