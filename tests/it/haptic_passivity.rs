//! In-process simulations of the haptic port: the simulated exoskeleton and operator
//! (`client::exo_sim`), the service's port (`engine::haptic`: observer, controller, shaping) and a
//! one-port virtual environment standing in for the manikin and its table: a unilateral
//! spring-damper wall under the hand. The loop is the real one's: the device publishes its state,
//! the port takes it, the environment gives the coupling wrench on the hand, the port makes the
//! command, the device renders it through its delay line.

#![allow(clippy::unwrap_used)] // tests: a panic is a failure report

use client::exo_sim::{Approach, ExoSim, ExoSimConfig, Intent};
use engine::haptic::{CommandLimits, GuardConfig, HapticPort, PassivityConfig, PortConfig};
use engine::math::Vec6;
use nalgebra::Vector3;
use proptest::prelude::*;
use shm_types::{DeviceState, Pose};
use testkit::figure;

/// Tolerance on the observed energy, J. The controller corrects a deficit with damping that reaches
/// the operator only after the device's delay, and its ceiling must stay below what a damper
/// delayed that long can render stably (about `m / delay`), so the first contact's deficit shows:
/// about 17 mJ in the active case below (the uncontrolled port reaches -75 J).
const EPS_J: f64 = 0.03;

#[derive(Clone, Copy, Debug)]
struct Wall {
    /// Height of the surface, m.
    z: f64,
    stiffness: f64,
    damping: f64,
}

impl Wall {
    /// The coupling wrench on the manikin's hand (world): minus the force the wall pushes the
    /// operator's hand with.
    fn hand_wrench(&self, x: &Vector3<f64>, v: &Vector3<f64>) -> Vec6 {
        let pen = self.z - x.z;
        let f = if pen > 0.0 {
            (self.stiffness * pen - self.damping * v.z).max(0.0)
        } else {
            0.0
        };
        Vec6::new(0.0, 0.0, -f, 0.0, 0.0, 0.0)
    }
}

#[derive(Debug, Default)]
struct Trace {
    t: Vec<f64>,
    /// The coordinate of the motion: the height (walls), m, or the angle (stops), rad.
    z: Vec<f64>,
    energy: Vec<f64>,
    /// The linear channel's α, N·s/m.
    alpha: Vec<f64>,
    /// The angular channel's α, N·m·s/rad.
    alpha_angular: Vec<f64>,
    /// The force (walls), N, or the torque (stops), N·m, along the motion.
    force: Vec<f64>,
    dissipated_j: f64,
    activations: u64,
    linear_activations: u64,
    angular_activations: u64,
    /// Samples the port refused.
    refused: u64,
}

impl Trace {
    fn record(&mut self, t: f64, z: f64, c: &engine::haptic::PortCommand, force: f64) {
        self.t.push(t);
        self.z.push(z);
        self.energy.push(c.energy_j);
        self.alpha.push(c.alpha);
        self.alpha_angular.push(c.alpha_angular);
        self.force.push(force);
    }

    fn finish(&mut self, port: &HapticPort) {
        self.dissipated_j = port.controller.dissipated_j;
        self.activations = port.controller.activations;
        self.linear_activations = port.controller.linear.activations;
        self.angular_activations = port.controller.angular.activations;
    }

    fn min_energy(&self) -> f64 {
        self.energy.iter().cloned().fold(f64::INFINITY, f64::min)
    }
}

fn port_config(wall: &Wall, pc: bool) -> PortConfig {
    PortConfig {
        // The uncontrolled runaway of this 400 N device reaches 6 m/s (1.5 kg): a real motion of
        // the simulated device, which the guard must not refuse here.
        guard: GuardConfig {
            max_speed_m_per_s: 20.0,
            ..GuardConfig::default()
        },
        limits: CommandLimits {
            max_force_n: 400.0,
            max_torque_nm: 4.0,
            max_force_rate_n_per_s: f64::INFINITY,
            max_torque_rate_nm_per_s: f64::INFINITY,
        },
        passivity: PassivityConfig {
            enabled: pc,
            storage_stiffness: [wall.stiffness, 60.0],
            max_damping_linear: 250.0,
            ..PassivityConfig::default()
        },
        ..PortConfig::default()
    }
}

/// The operator reaches 6 cm down over 1 s from 1 cm above the wall: a gentle contact (about
/// 5 cm/s), then a push of 5 cm × the arm's stiffness.
fn intent(wall: &Wall) -> Intent {
    Intent {
        start: Vector3::new(0.0, 0.0, wall.z + 0.01),
        reach: Vector3::new(0.0, 0.0, -0.06),
        reach_s: 1.0,
        circle_m: 0.0,
        circle_hz: 0.5,
    }
}

fn simulate(wall: Wall, exo: ExoSimConfig, port: PortConfig, seconds: f64) -> Trace {
    simulate_after_hover(wall, exo, port, 0.0, seconds)
}

/// [`simulate`], the operator first holding the device still at the intent's start for `hover_s`
/// (an [`Approach`] whose one waypoint is the start), then reaching: with `hover_s` past the
/// engage ramp, the wall is touched at full gain. A contact during the ramp meets the wall scaled
/// by `σ(t)`, which is not passive while `σ` rises: the spring gives back, at the higher gain,
/// more than it took (`∫ ½ K p² σ' dt`), and the controller rightly pays for it.
fn simulate_after_hover(
    wall: Wall,
    exo: ExoSimConfig,
    port: PortConfig,
    hover_s: f64,
    seconds: f64,
) -> Trace {
    let intent = intent(&wall);
    let mut sim = if hover_s > 0.0 {
        let hover = Approach::through(intent.start, &[intent.start], hover_s).unwrap();
        ExoSim::with_approach(exo, hover, intent)
    } else {
        ExoSim::new(exo, intent)
    };
    let seconds = seconds + hover_s;
    let mut port = HapticPort::new(port);
    let period_ns = (exo.period_s * 1e9).round() as u64;
    let mut cmd = [0.0; 6];
    let mut tr = Trace::default();
    let steps = (seconds / exo.period_s) as u64;
    for k in 1..=steps {
        let s = sim.step(&cmd);
        let now = k * period_ns;
        let state = DeviceState {
            seq: k,
            timestamp_ns: now,
            session: 1,
            period_ns,
            pose: Pose {
                position_m: s.position.into(),
                rotation_xyzw: [0.0, 0.0, 0.0, 1.0],
            },
            twist: [s.velocity.x, s.velocity.y, s.velocity.z, 0.0, 0.0, 0.0],
            applied_wrench: s.applied_wrench,
            ..DeviceState::default()
        };
        if let Err(f) = port.accept(&state, now) {
            panic!("sample {k} refused: {f:?} (|v| {} m/s)", s.velocity.norm());
        }
        let w = wall.hand_wrench(&s.position, &s.velocity);
        let c = port.command(Some(&w), now);
        cmd = c.wrench;
        tr.record(sim.time_s(), s.position.z, &c, c.wrench[2]);
    }
    tr.finish(&port);
    tr
}

/// A rotational stop about the device's z axis, the angular twin of [`Wall`]: it resists turning
/// below `angle`.
#[derive(Clone, Copy, Debug)]
struct Stop {
    /// rad.
    angle: f64,
    /// N·m/rad.
    stiffness: f64,
    /// N·m·s/rad.
    damping: f64,
}

impl Stop {
    /// The coupling wrench on the manikin's hand (world): minus the torque the stop turns the
    /// operator's hand with; no force.
    fn hand_wrench(&self, angle: f64, rate: f64) -> Vec6 {
        let pen = self.angle - angle;
        let t = if pen > 0.0 {
            (self.stiffness * pen - self.damping * rate).max(0.0)
        } else {
            0.0
        };
        Vec6::new(0.0, 0.0, 0.0, 0.0, 0.0, -t)
    }
}

/// A device that only turns, about its z axis: a rotor of inertia `inertia` (kg·m²) the operator's
/// wrist pulls towards an intent angle through a spring and a damper, rendering the torque it
/// received through a delay line (`client::exo_sim`'s model and integrator, turned).
#[derive(Clone, Copy, Debug)]
struct RotorConfig {
    period_s: f64,
    inertia: f64,
    /// N·m/rad.
    wrist_stiffness: f64,
    /// N·m·s/rad.
    wrist_damping: f64,
    delay_periods: usize,
}

/// The operator turns by `reach` (rad) over 1 s (smoothstep) from 0.1 rad above the stop, then
/// holds: a push into the stop of (the reach's end beyond it) × the wrist's stiffness.
fn simulate_rotor(
    stop: Stop,
    rotor: RotorConfig,
    port: PortConfig,
    reach: f64,
    seconds: f64,
) -> Trace {
    let mut port = HapticPort::new(port);
    let period_ns = (rotor.period_s * 1e9).round() as u64;
    let start = stop.angle + 0.1;
    let (mut angle, mut rate) = (start, 0.0);
    let mut line = vec![0.0; rotor.delay_periods + 1];
    let mut tr = Trace::default();
    let mut cmd = 0.0;
    let steps = (seconds / rotor.period_s) as u64;
    for k in 1..=steps {
        // The wrench received enters the delay line; the one leaving it is rendered this period.
        let head = k as usize % line.len();
        line[head] = cmd;
        let rendered = line[(head + 1) % line.len()];
        let t = (k - 1) as f64 * rotor.period_s;
        let u = (t / 1.0).clamp(0.0, 1.0);
        let intent = start + reach * u * u * (3.0 - 2.0 * u);
        let intent_rate = if u < 1.0 {
            reach * 6.0 * u * (1.0 - u)
        } else {
            0.0
        };
        let acc = (rotor.wrist_stiffness * (intent - angle)
            + rotor.wrist_damping * (intent_rate - rate)
            + rendered)
            / rotor.inertia;
        rate += acc * rotor.period_s;
        angle += rate * rotor.period_s;
        let now = k * period_ns;
        let state = DeviceState {
            seq: k,
            timestamp_ns: now,
            session: 1,
            period_ns,
            pose: Pose {
                position_m: [0.0, 0.0, 1.0],
                rotation_xyzw: [0.0, 0.0, (angle / 2.0).sin(), (angle / 2.0).cos()],
            },
            twist: [0.0, 0.0, 0.0, 0.0, 0.0, rate],
            applied_wrench: [0.0, 0.0, 0.0, 0.0, 0.0, rendered],
            ..DeviceState::default()
        };
        if port.accept(&state, now).is_err() {
            tr.refused += 1;
        }
        let c = port.command(Some(&stop.hand_wrench(angle, rate)), now);
        cmd = c.wrench[5];
        tr.record(k as f64 * rotor.period_s, angle, &c, cmd);
    }
    tr.finish(&port);
    tr
}

/// Peak-to-peak amplitudes of `z` over successive oscillation cycles after `from` (cycles split at
/// upward crossings of the mean of the last part).
fn cycle_amplitudes(tr: &Trace, from: f64) -> Vec<f64> {
    let i0 = tr.t.iter().position(|&t| t >= from).unwrap();
    let z = &tr.z[i0..];
    let mean = z.iter().sum::<f64>() / z.len() as f64;
    let mut amps = Vec::new();
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    let mut started = false;
    for w in z.windows(2) {
        if w[0] < mean && w[1] >= mean {
            if started {
                amps.push(hi - lo);
            }
            started = true;
            lo = f64::INFINITY;
            hi = f64::NEG_INFINITY;
        }
        lo = lo.min(w[1]);
        hi = hi.max(w[1]);
    }
    amps
}

fn wall_active() -> (Wall, ExoSimConfig) {
    (
        Wall {
            z: 1.0,
            stiffness: 20_000.0,
            damping: 0.0,
        },
        ExoSimConfig {
            arm_damping: 5.0,
            delay_periods: 5,
            ..ExoSimConfig::default()
        },
    )
}

/// How long the passive cases hold the device before reaching: the engage ramp and 0.1 s.
fn hover_s() -> f64 {
    PortConfig::default().engage.ramp_s + 0.1
}

/// Found by `random_passive_walls_the_controller_stays_silent` when its reach began at the
/// attach: a stiff wall with the least extra damping, a heavy device on a soft arm. Touched while
/// the engage ramp rises (contact at 0.32 s of its 0.5 s), the rendered wall `σ(t)·wall` gives
/// back more than it took and the observed energy falls below zero: the controller acts, and the
/// energy stays above −ε. The same wall touched after the ramp is passive: the controller is
/// silent.
#[test]
fn a_wall_touched_during_the_engage_ramp_is_active_and_paid_for_after_it_passive() {
    let stiffness = 2941.47;
    let wall = Wall {
        z: 1.0,
        stiffness,
        damping: stiffness * 1e-3 / 2.0 + 0.5,
    };
    let (mass, arm_stiffness) = (2.9239, 100.0);
    let exo = ExoSimConfig {
        mass_kg: mass,
        arm_stiffness,
        arm_damping: 2.0 * (arm_stiffness * mass).sqrt(),
        ..ExoSimConfig::default()
    };
    let during = simulate(wall, exo, port_config(&wall, true), 2.5);
    let after = simulate_after_hover(wall, exo, port_config(&wall, true), hover_s(), 2.5);
    let first_contact = |tr: &Trace| tr.t[tr.z.iter().position(|&z| z < wall.z).unwrap()];
    eprintln!(
        "touched at {:.3} s: min E {:.3e} J, {} activations; at {:.3} s: min E {:.3e} J, {} activations",
        first_contact(&during),
        during.min_energy(),
        during.activations,
        first_contact(&after),
        after.min_energy(),
        after.activations
    );
    assert!(first_contact(&during) < PortConfig::default().engage.ramp_s);
    assert!(during.activations > 0, "the ramp's energy went unseen");
    assert!(during.min_energy() >= -EPS_J);
    assert!(first_contact(&after) > hover_s());
    assert_eq!(
        after.activations, 0,
        "the controller acted on a passive wall"
    );
    assert!(after.min_energy() >= 0.0, "min E {}", after.min_energy());
}

#[test]
fn passive_case_moderate_stiffness_no_delay_the_controller_never_acts() {
    let wall = Wall {
        z: 1.0,
        stiffness: 2000.0,
        damping: 5.0,
    };
    let exo = ExoSimConfig::default();
    let tr = simulate_after_hover(wall, exo, port_config(&wall, true), hover_s(), 3.0);
    let min_e = tr.energy.iter().cloned().fold(f64::INFINITY, f64::min);
    eprintln!(
        "passive: min E = {min_e:.3e} J, final E = {:.3e} J, activations = {}, final force = {:.2} N",
        tr.energy.last().unwrap(),
        tr.activations,
        tr.force.last().unwrap()
    );
    assert!(min_e >= 0.0, "E fell to {min_e} J on a passive wall");
    assert_eq!(tr.activations, 0, "the controller acted on a passive wall");
    assert!(tr.alpha.iter().all(|&a| a == 0.0));
    // The operator pushes 5 cm into the wall with a 300 N/m arm: 15 N felt (minus the wall's give).
    let f = *tr.force.last().unwrap();
    assert!(
        (f - 300.0 * 0.05 * 2000.0 / 2300.0).abs() < 0.5,
        "felt force {f} N"
    );
}

#[test]
fn active_case_stiff_wall_with_delay_grows_without_the_controller_and_decays_with_it() {
    let (wall, exo) = wall_active();
    let off = simulate(wall, exo, port_config(&wall, false), 2.0);
    let on = simulate(wall, exo, port_config(&wall, true), 2.0);
    let contact = |tr: &Trace| tr.t[tr.z.iter().position(|&z| z < wall.z).unwrap()];
    let a_off = cycle_amplitudes(&off, contact(&off));
    let a_on = cycle_amplitudes(&on, contact(&on));
    let first = |a: &[f64], n: usize| a.iter().take(n).cloned().collect::<Vec<_>>();
    eprintln!(
        "without controller, cycle amplitudes (mm): {:?}",
        first(&a_off, 8).iter().map(|x| x * 1e3).collect::<Vec<_>>()
    );
    eprintln!(
        "with controller, cycle amplitudes (mm): {:?}",
        first(&a_on, 8).iter().map(|x| x * 1e3).collect::<Vec<_>>()
    );
    let min_off = off.energy.iter().cloned().fold(f64::INFINITY, f64::min);
    let min_on = on.energy.iter().cloned().fold(f64::INFINITY, f64::min);
    eprintln!(
        "min E without = {min_off:.4} J, with = {min_on:.3e} J; dissipated {:.4} J; activations {}; max alpha {:.1}",
        on.dissipated_j,
        on.activations,
        on.alpha.iter().cloned().fold(0.0, f64::max)
    );
    figure!("haptic.active_wall_min_e_off_j", format!("{min_off:.0} J"));
    figure!(
        "haptic.active_wall_min_e_on_mj",
        format!("{:.1} mJ", min_on * 1e3)
    );
    let ratio_off = (a_off[3] / a_off[0]).powf(1.0 / 3.0);
    eprintln!("amplitude ratio per cycle without controller: {ratio_off:.3}");
    assert!(
        ratio_off > 1.0,
        "the oscillation must grow without the controller"
    );
    assert!(
        min_off < -EPS_J,
        "the uncontrolled port must generate energy"
    );
    assert!(
        min_on >= -EPS_J,
        "controlled port energy fell to {min_on} J"
    );
    let late_on = on.z[on.z.len() - 300..]
        .iter()
        .cloned()
        .fold(f64::NEG_INFINITY, f64::max)
        - on.z[on.z.len() - 300..]
            .iter()
            .cloned()
            .fold(f64::INFINITY, f64::min);
    eprintln!(
        "with controller, last 0.3 s peak-to-peak: {:.4} mm",
        late_on * 1e3
    );
    assert!(late_on < a_on[0], "the controlled oscillation must decay");
}

/// The rotational twin of the active wall: a stiff stop (0.2 `J/τ²`) behind a 6-period round
/// trip, a lightly damped wrist.
fn stop_active() -> (Stop, RotorConfig) {
    let rotor = RotorConfig {
        period_s: 1e-3,
        inertia: 0.02,
        wrist_stiffness: 3.0,
        wrist_damping: 0.05,
        delay_periods: 5,
    };
    let tau = 6e-3;
    let stop = Stop {
        angle: 0.0,
        stiffness: 0.2 * rotor.inertia / (tau * tau),
        damping: 0.0,
    };
    (stop, rotor)
}

fn stop_port_config(stop: &Stop, pc: bool) -> PortConfig {
    PortConfig {
        limits: CommandLimits {
            max_force_n: 400.0,
            max_torque_nm: 4.0,
            max_force_rate_n_per_s: f64::INFINITY,
            max_torque_rate_nm_per_s: f64::INFINITY,
        },
        passivity: PassivityConfig {
            enabled: pc,
            storage_stiffness: [2000.0, stop.stiffness],
            ..PassivityConfig::default()
        },
        ..PortConfig::default()
    }
}

#[test]
fn a_rotational_active_stop_activates_only_the_angular_channel_within_its_own_ceiling() {
    let (stop, rotor) = stop_active();
    let off = simulate_rotor(stop, rotor, stop_port_config(&stop, false), -0.6, 2.0);
    let cfg = stop_port_config(&stop, true);
    let on = simulate_rotor(stop, rotor, cfg, -0.6, 2.0);
    let ceiling = cfg.passivity.max_damping_angular;
    let max_ang = on.alpha_angular.iter().cloned().fold(0.0, f64::max);
    let contact = |tr: &Trace| tr.t[tr.z.iter().position(|&z| z < stop.angle).unwrap()];
    let a_off = cycle_amplitudes(&off, contact(&off));
    let a_on = cycle_amplitudes(&on, contact(&on));
    let last = |tr: &Trace| {
        let z = &tr.z[tr.z.len() - 300..];
        z.iter().cloned().fold(f64::NEG_INFINITY, f64::max)
            - z.iter().cloned().fold(f64::INFINITY, f64::min)
    };
    eprintln!(
        "rotational stop {:.0} N·m/rad: min E without = {:.4} J ({} refused), with = {:.3e} J; \
         activations linear {} angular {}; max α_ang {max_ang:.3} N·m·s/rad (ceiling {ceiling}); \
         dissipated {:.4} J; first cycles (mrad) without {:?}, with {:?}; last 0.3 s p-p {:.4} mrad",
        stop.stiffness,
        off.min_energy(),
        off.refused,
        on.min_energy(),
        on.linear_activations,
        on.angular_activations,
        on.dissipated_j,
        a_off.iter().take(4).map(|a| (a * 1e3).round()).collect::<Vec<_>>(),
        a_on.iter().take(4).map(|a| (a * 1e3).round()).collect::<Vec<_>>(),
        last(&on) * 1e3,
    );
    assert!(
        off.min_energy() < -EPS_J,
        "the uncontrolled stop must generate energy"
    );
    assert_eq!(on.refused, 0);
    assert!(
        on.angular_activations > 0,
        "the angular channel never acted"
    );
    assert_eq!(
        on.linear_activations, 0,
        "the linear channel acted on a rotation"
    );
    assert!(on.alpha.iter().all(|&a| a == 0.0));
    assert!(
        on.alpha_angular.iter().all(|&a| a <= ceiling),
        "α_ang reached {max_ang} N·m·s/rad, above its ceiling {ceiling}"
    );
    assert!(
        on.min_energy() >= -EPS_J,
        "controlled port energy fell to {} J",
        on.min_energy()
    );
    assert!(last(&on) < a_on[0], "the controlled oscillation must decay");
}

#[test]
fn a_translational_active_wall_activates_only_the_linear_channel() {
    let (wall, exo) = wall_active();
    let cfg = port_config(&wall, true);
    let on = simulate(wall, exo, cfg, 2.0);
    let max_lin = on.alpha.iter().cloned().fold(0.0, f64::max);
    eprintln!(
        "translational wall: activations linear {} angular {}; max α_lin {max_lin:.1} N·s/m",
        on.linear_activations, on.angular_activations
    );
    assert!(on.linear_activations > 0, "the linear channel never acted");
    assert_eq!(
        on.angular_activations, 0,
        "the angular channel acted on a translation"
    );
    assert!(on.alpha_angular.iter().all(|&a| a == 0.0));
    assert!(on
        .alpha
        .iter()
        .all(|&a| a <= cfg.passivity.max_damping_linear));
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 48, ..ProptestConfig::default() })]

    /// Random active one-port environments (stiff walls with delay and hold): the controlled
    /// port's energy never falls below -ε. Damping alone can passivate a wall delayed by τ only
    /// while the damping it needs (about `K τ`) stays below what a damper delayed by τ renders
    /// stably (about `m / τ`): the walls are drawn with `K τ² / m` in 0.05..0.3, and the device's
    /// damping ceiling is 0.8 `m / τ`.
    #[test]
    fn random_active_walls_controlled_energy_stays_above_minus_eps(
        ratio in 0.05f64..0.3,
        damping in 0.0f64..10.0,
        delay in 2usize..=6,
        hold in 1usize..=2,
        mass in 1.0f64..3.0,
        arm_damping in 1.0f64..10.0,
    ) {
        // Round trip: the delay line, the hold, and the one period every sampled loop has.
        let tau = (delay + hold) as f64 * 1e-3;
        let stiffness = ratio * mass / (tau * tau);
        let wall = Wall { z: 1.0, stiffness, damping };
        let exo = ExoSimConfig { mass_kg: mass, arm_damping, delay_periods: delay, hold_periods: hold, ..ExoSimConfig::default() };
        let mut cfg = port_config(&wall, true);
        cfg.passivity.max_damping_linear = 0.8 * mass / tau;
        let tr = simulate(wall, exo, cfg, 2.0);
        let min_e = tr.energy.iter().cloned().fold(f64::INFINITY, f64::min);
        prop_assert!(min_e >= -EPS_J, "min E {} J (K {}, delay {}, hold {}, m {})", min_e, stiffness, delay, hold, mass);
        prop_assert!(tr.force.iter().all(|f| f.is_finite() && f.abs() <= 400.0));
    }

    /// Random passive environments (walls whose damping exceeds the sampling's `K·T/2`, no delay,
    /// touched after the engage ramp): the controller stays silent.
    #[test]
    fn random_passive_walls_the_controller_stays_silent(
        stiffness in 200.0f64..3_000.0,
        extra_damping in 0.5f64..20.0,
        mass in 1.0f64..3.0,
        arm_stiffness in 100.0f64..600.0,
    ) {
        let wall = Wall { z: 1.0, stiffness, damping: stiffness * 1e-3 / 2.0 + extra_damping };
        let exo = ExoSimConfig {
            mass_kg: mass,
            arm_stiffness,
            arm_damping: 2.0 * (arm_stiffness * mass).sqrt(),
            ..ExoSimConfig::default()
        };
        let tr = simulate_after_hover(wall, exo, port_config(&wall, true), hover_s(), 2.5);
        let min_e = tr.energy.iter().cloned().fold(f64::INFINITY, f64::min);
        prop_assert_eq!(tr.activations, 0);
        prop_assert!(min_e >= 0.0, "min E {}", min_e);
    }
}
