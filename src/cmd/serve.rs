//! `manikin serve`: the service alone. Loads the manikin, opens the instance's iceoryx2 services
//! (refusing a second service of the same `--prefix`), prepares the process for real time, then runs
//! the 1 kHz loop (`service::runloop`) until SIGINT/SIGTERM or `--duration`, and prints a JSON summary.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use engine::haptic::PortConfig;
use engine::step::{Controller, StepConfig};
use nalgebra::Isometry3;
use service::runloop::{self, ClockMode, RunConfig, WakeStrategy};

use super::bad_input;
use super::common::{CalibrationArgs, ManikinArgs};
use engine::file_error::{field_of_message, line_of_key, FileError};

/// `--clock`.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum Clock {
    /// The service's own absolute deadlines at --rate-hz; newest inputs each tick.
    Timer,
    /// Each DeviceState is answered at once with a WrenchCommand, made before the manikin steps;
    /// the manikin steps every 1 ms of the device's timestamps, whatever the device's rate.
    Device,
}

/// `--wake`.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum Wake {
    /// Timer: sleep to the deadline minus --spin-us, then spin. Device: block on the event.
    Block,
    /// Busy-poll (a whole core).
    Poll,
    /// Device: block, then busy-poll ±--spin-us around the next expected sample.
    SpinWindow,
    /// Device: sleep to --spin-us before the next expected sample (the device's declared
    /// period after the last), then busy-poll until it comes (at most half a period late).
    Hybrid,
}

#[derive(clap::Args, Debug, Clone)]
pub struct Args {
    /// Instance name: the iceoryx2 domain (prefix of its files in /dev/shm and /tmp/iceoryx2) and
    /// the root of the service names.
    #[arg(long, value_name = "NAME", default_value = "manikin")]
    pub prefix: String,
    #[command(flatten)]
    pub manikin: ManikinArgs,
    /// What drives the loop.
    #[arg(long, value_enum, default_value_t = Clock::Timer)]
    pub clock: Clock,
    /// How the loop waits for its deadline or its input.
    #[arg(long, value_enum, default_value_t = Wake::Block)]
    pub wake: Wake,
    /// Tick rate of the timer clock, Hz: each tick answers the newest device state with a
    /// command; the manikin keeps its own 1 ms step and steps as often as real time demands
    /// (every fourth tick at 4000 Hz, four times a tick at 250 Hz).
    #[arg(long, value_name = "HZ", default_value_t = 1000.0)]
    pub rate_hz: f64,
    /// Spin margin before a deadline (timer) or half spin window (device), µs.
    #[arg(long, value_name = "US", default_value_t = 50)]
    pub spin_us: u64,
    /// The device's force limit, N (the command's force norm is saturated to it).
    #[arg(long, value_name = "N", default_value_t = 40.0)]
    pub max_force_n: f64,
    /// The device's torque limit, N·m.
    #[arg(long, value_name = "NM", default_value_t = 4.0)]
    pub max_torque_nm: f64,
    /// The largest change of the commanded force, N/s (the command is rate-limited to it).
    #[arg(long, value_name = "N_PER_S", default_value_t = 20_000.0)]
    pub max_force_rate: f64,
    /// The device's largest translational damping, N·s/m: the ceiling on the passivity
    /// controller's linear α.
    #[arg(long, value_name = "NS_PER_M", default_value_t = 300.0)]
    pub max_device_damping: f64,
    /// The device's largest rotational damping, N·m·s/rad: the ceiling on the passivity
    /// controller's angular α.
    #[arg(long, value_name = "NMS_PER_RAD", default_value_t = 3.0)]
    pub max_device_angular_damping: f64,
    /// A DeviceState whose end effector moves faster than this is refused as implausible
    /// (zero force), m/s.
    #[arg(long, value_name = "M_PER_S", default_value_t = 5.0)]
    pub max_device_speed: f64,
    /// A DeviceState whose end effector turns faster than this is refused as implausible, rad/s.
    #[arg(long, value_name = "RAD_PER_S", default_value_t = 15.0)]
    pub max_device_angular_speed: f64,
    /// A DeviceState whose applied force (torque) exceeds this multiple of --max-force-n
    /// (--max-torque-nm) is refused as implausible.
    #[arg(long, value_name = "K", default_value_t = 3.0)]
    pub device_wrench_margin: f64,
    /// A DeviceState whose end effector is farther than this from the device frame's origin is
    /// refused as implausible, m.
    #[arg(long, value_name = "M", default_value_t = 3.0)]
    pub device_workspace_m: f64,
    /// The rate of the manikin's joint damping B_a (eq. 2), 1/s: each joint's damping is this
    /// times the inertia (mass) it moves. What the operator feels in free air is B_a seen
    /// through the arm, so a lower rate is a lighter hand; it is the same for every joint
    /// (default 0.3, the engine's 10 felt as 70-150 N·s/m at the hand).
    #[arg(long, value_name = "PER_S")]
    pub joint_damping_rate: Option<f64>,
    /// The soft engage: the coupling's target slides from the hand to the device and the felt
    /// force ramps in from zero over this long at every attach, reattach and return from a
    /// zero-force fault, s (0: at once).
    #[arg(long, value_name = "S", default_value_t = 0.5)]
    pub engage_ramp_s: f64,
    /// Observe the port's energy but never add damping.
    #[arg(long)]
    pub no_passivity_control: bool,
    /// Energy the port may bank beyond the coupling's storage before the observer caps it, J.
    #[arg(long, value_name = "J", default_value_t = 0.02)]
    pub energy_reserve_j: f64,
    /// A DeviceState older than this, or none for this long, zeroes the force, ms.
    #[arg(long, value_name = "MS", default_value_t = 20.0)]
    pub device_stale_ms: f64,
    /// A DeviceState whose end effector moved more than this in one period zeroes the force, m.
    #[arg(long, value_name = "M", default_value_t = 0.02)]
    pub max_jump_m: f64,
    /// No mocap frame for this long: its targets hold and fade out, ms.
    #[arg(long, value_name = "MS", default_value_t = 500.0)]
    pub mocap_timeout_ms: f64,
    /// Length of the mocap targets' fade out (after the timeout) and fade in, ms; 0: no fade.
    #[arg(long, value_name = "MS", default_value_t = 300.0)]
    pub mocap_fade_ms: f64,
    #[command(flatten)]
    pub calibration: CalibrationArgs,
    /// The device is worn on the operator's body (a portable exoskeleton, the paper's Fig. 2):
    /// its base is strapped to the tracked point SEGMENT of the mocap stream (pelvis, head, ...)
    /// and it measures the hand relative to that base, so its frame is `T_wd(t) = T_w,seg(t) ·
    /// T_seg,d`, with `T_seg,d` given after the colon as `X,Y,Z,QW,QX,QY,QZ` (default identity).
    /// The segment is rendered at the same time as the body's other targets; while its tracking
    /// is lost the frame holds and the force fades out with the stream (flagged
    /// MOUNT_UNTRACKED), and none is rendered before its first frame. Without it the device is
    /// grounded at --calibration.
    #[arg(
        long,
        value_name = "SEGMENT[:X,Y,Z,QW,QX,QY,QZ]",
        allow_hyphen_values = true
    )]
    pub device_mount: Option<String>,
    /// Capacity of the two-port observer's supply tank, J: the energy the tracked body supplied
    /// to the virtual side may pay the haptic port's deficit up to this much (0: the one-port
    /// observer, which damps the operator for what the tracked body did).
    #[arg(long, value_name = "J", default_value_t = 0.25)]
    pub supply_tank_j: f64,
    /// The largest force the operator feels in a conflict (the body cannot follow the device: the
    /// hand out of reach, held by a joint limit, or dragging the body; not a contact's push,
    /// which is rendered whole), N: the coupling's force is bounded smoothly towards it above two
    /// thirds of it (flagged CONFLICT).
    #[arg(long, value_name = "N", default_value_t = 20.0)]
    pub conflict_force_n: f64,
    /// Stop after this many seconds (default: run until SIGINT/SIGTERM); 0: check the model,
    /// scene and configuration files and the settings, then exit without attaching.
    #[arg(long, value_name = "S")]
    pub duration: Option<f64>,
    /// Do not try mlockall.
    #[arg(long)]
    pub no_mlock: bool,
    /// Serve the loop thread's allocations (iceoryx2's per-sample blocks) from the system
    /// allocator instead of the loop's fixed pool: only to measure the difference
    /// (`manikin bench` does).
    #[arg(long)]
    pub no_alloc_pool: bool,
    /// Pin the loop thread to this CPU.
    #[arg(long, value_name = "N")]
    pub cpu: Option<usize>,
    /// Ask for SCHED_FIFO at this priority (1-99) for the loop thread.
    #[arg(long, value_name = "PRIO")]
    pub fifo: Option<i32>,
    /// How often dead nodes of crashed processes are removed, ms.
    #[arg(long, value_name = "MS", default_value_t = 1000)]
    pub cleanup_interval_ms: u64,
    /// Also write the JSON summary to this file.
    #[arg(long, value_name = "FILE")]
    pub summary: Option<PathBuf>,
    /// Print nothing but the summary.
    #[arg(long)]
    pub quiet: bool,
    /// Run the contact and joint-limit stage (LCP) in the embedded workshop scene, or in --scene.
    #[arg(long)]
    pub contacts: bool,
    /// The step's settings as JSON: `{"points": {"left_foot": {"stiffness_scale": 2,
    /// "damping_scale": 2}}, "gravity": false, "joint_limits": true, "self_collision": true,
    /// "feasibility": {"error_m": 0.03, "error_rad": 0.3, "after_ms": 100}}` (every key optional;
    /// the last three apply with --contacts or --scene).
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Scene file (TOML, see docs/guide.md); implies --contacts.
    #[arg(long, value_name = "FILE")]
    pub scene: Option<std::path::PathBuf>,
}

/// B_a's rate in `serve` (1/s), for the haptic port's transparency: free-air felt force at
/// 0.3 m/s along device-sim's reach and circle paths, 18-19 N with the engine's 10/s, 3.0-4.9 N
/// with 1/s, 1.3-3.6 N with 0.3/s (docs/guide.md, "Transparency").
pub const HAPTIC_JOINT_DAMPING_RATE: f64 = 0.3;

/// The controller of a manikin at its initial configuration, with the default control points.
pub fn controller(manikin: &ManikinArgs) -> anyhow::Result<Controller> {
    controller_in(manikin, None)
}

/// [`controller`] with the constraint stage in `scene` (none: no constraints).
pub fn controller_in(
    manikin: &ManikinArgs,
    scene: Option<engine::contact::scene::Scene>,
) -> anyhow::Result<Controller> {
    controller_with(manikin, scene, &ServeConfig::default(), "")
}

/// Per control point, scales of its default gains (eq. 9).
#[derive(Debug, Clone, Copy, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PointScales {
    pub stiffness_scale: f64,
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
#[derive(Debug, Clone, Copy, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FeasibilitySettings {
    pub error_m: f64,
    pub error_rad: f64,
    pub after_ms: f64,
}

/// `serve --config FILE`: the step's settings.
#[derive(Debug, Clone, Default, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ServeConfig {
    pub points: std::collections::BTreeMap<String, PointScales>,
    pub gravity: Option<bool>,
    pub joint_limits: Option<bool>,
    pub self_collision: Option<bool>,
    pub feasibility: Option<FeasibilitySettings>,
    /// The rate of B_a, 1/s (`--joint-damping-rate`).
    pub joint_damping_rate: Option<f64>,
}

impl ServeConfig {
    /// Reads and checks a configuration file; errors name the file, the line and the key.
    pub fn from_file(path: &std::path::Path) -> anyhow::Result<ServeConfig> {
        let text = std::fs::read_to_string(path).map_err(|e| {
            bad_input(format!(
                "cannot read the configuration {}: {e}",
                path.display()
            ))
        })?;
        let w = path.display().to_string();
        let refuse = |field: &str, message: String| {
            bad_input(
                FileError {
                    file: w.clone(),
                    line: line_of_key(&text, field.rsplit('.').next().unwrap_or(field)),
                    field: field.to_string(),
                    message,
                }
                .to_string(),
            )
        };
        let c: ServeConfig = serde_json::from_str(&text).map_err(|e| {
            let message = e.to_string();
            bad_input(
                FileError {
                    file: w.clone(),
                    line: e.line(),
                    field: field_of_message(&message),
                    message,
                }
                .to_string(),
            )
        })?;
        for (name, p) in &c.points {
            let ok = |x: f64| x.is_finite() && (0.0..=100.0).contains(&x);
            if !ok(p.stiffness_scale) || !ok(p.damping_scale) {
                return Err(refuse(
                    &format!("points.{name}"),
                    "stiffness_scale and damping_scale must be numbers in [0, 100]".to_string(),
                ));
            }
        }
        if let Some(f) = &c.feasibility {
            let pos = |x: f64| x.is_finite() && x > 0.0;
            if !(pos(f.error_m) && pos(f.error_rad) && f.after_ms.is_finite() && f.after_ms >= 0.0)
            {
                return Err(refuse(
                    "feasibility",
                    "error_m and error_rad must be positive, after_ms non-negative".to_string(),
                ));
            }
        }
        Ok(c)
    }
}

/// The step's settings a run used, for its summary.
fn step_settings_json(c: &StepConfig) -> serde_json::Value {
    serde_json::json!({
        "gravity": c.gravity.is_some(),
        "joint_damping_rate_per_s": c.joint_damping.rate_per_s,
        "control_points": c.control_points.iter().map(|p| serde_json::json!({
            "name": p.name,
            "link": p.link,
            "stiffness": p.stiffness.as_slice(),
            "damping": p.coupling_damping.as_slice(),
        })).collect::<Vec<_>>(),
        "constraints": c.constraints.as_ref().map(|k| serde_json::json!({
            "scene": k.scene.name,
            "joint_limits": k.joint_limits,
            "self_collision": k.collision.self_collision,
            "infeasible_error_m": k.infeasible_error_m,
            "infeasible_error_rad": k.infeasible_error_rad,
            "infeasible_after_steps": k.infeasible_after_steps,
        })),
    })
}

/// The controller of `manikin`, with `scene` for the constraint stage and the settings of `file`
/// (`origin` names the file in errors).
pub fn controller_with(
    manikin: &ManikinArgs,
    scene: Option<engine::contact::scene::Scene>,
    file: &ServeConfig,
    origin: &str,
) -> anyhow::Result<Controller> {
    let model = manikin.load()?;
    let mut config = StepConfig::default_for(&model);
    let names: Vec<String> = config
        .control_points
        .iter()
        .map(|p| p.name.clone())
        .collect();
    for (name, s) in &file.points {
        let p = config
            .control_points
            .iter_mut()
            .find(|p| &p.name == name)
            .ok_or_else(|| {
                bad_input(format!(
                    "{origin}: `points.{name}`: not a control point of this manikin (one of {})",
                    names.join(", ")
                ))
            })?;
        p.stiffness *= s.stiffness_scale;
        p.coupling_damping *= s.damping_scale;
    }
    if let Some(r) = file.joint_damping_rate {
        config.joint_damping.rate_per_s = r;
    }
    match file.gravity {
        // The embedded manikin and the scenes are Z up.
        Some(true) => config.gravity = Some(nalgebra::Vector3::new(0.0, 0.0, -9.81)),
        Some(false) => config.gravity = None,
        None => {}
    }
    config.constraints = scene.map(engine::contact::constraints::ConstraintConfig::with_scene);
    if let Some(c) = config.constraints.as_mut() {
        if let Some(j) = file.joint_limits {
            c.joint_limits = j;
        }
        if let Some(sc) = file.self_collision {
            c.collision.self_collision = sc;
        }
        if let Some(f) = &file.feasibility {
            c.infeasible_error_m = f.error_m;
            c.infeasible_error_rad = f.error_rad;
            c.infeasible_after_steps = (f.after_ms * 1e-3 / config.dt).round().min(1e9) as u32;
        }
    }
    config.q0 = Some(manikin.initial_q(&model));
    Controller::new(model, config).context("building the controller")
}

/// Names and initial world poses of the control points (where scripted inputs start).
pub fn initial_points(manikin: &ManikinArgs) -> anyhow::Result<Vec<(String, Isometry3<f64>)>> {
    let c = controller(manikin)?;
    Ok(c.point_names()
        .iter()
        .enumerate()
        .map(|(i, n)| (n.clone(), c.point_pose(i)))
        .collect())
}

/// The haptic port's part of a Diagnostics, as JSON.
pub fn haptic_json(d: &shm_types::Diagnostics) -> serde_json::Value {
    serde_json::json!({
        "passivity_energy_j": d.passivity_energy_j,
        "passivity_energy_min_j": d.passivity_energy_min_j,
        "passivity_dissipated_j": d.passivity_dissipated_j,
        "passivity_alpha_max": d.passivity_alpha_max,
        "passivity_activations": d.passivity_activations,
        "saturated_commands": d.saturated_commands,
        "rate_limited_commands": d.rate_limited_commands,
        "device_nonfinite": d.device_nonfinite,
        "device_stale": d.device_stale,
        "device_teleports": d.device_teleports,
        "device_second_publisher": d.device_second_publisher,
    })
}

/// What `serve` runs, built from its arguments: the controller at its initial state, the loop's
/// settings and the device calibration. `manikin replay --mcap` builds the same from a
/// recording's serve arguments, so its ticks start where the service's did.
pub struct Configured {
    /// The controller at its initial state.
    pub controller: Controller,
    /// The loop's settings (prefix, clocking, haptic port, mocap timing).
    pub config: RunConfig,
    /// The device frame's pose in the world (`--calibration`).
    pub calibration: Isometry3<f64>,
}

/// Checks `serve`'s arguments and builds what it runs (bad values are bad input, exit 2).
pub fn configure(a: &Args) -> anyhow::Result<Configured> {
    if let Some(d) = a.duration {
        if !(d.is_finite() && d >= 0.0) {
            return Err(bad_input(format!(
                "--duration {d} must be a non-negative number of seconds"
            )));
        }
    }
    let scene = match (&a.scene, a.contacts) {
        (Some(path), _) => Some(
            engine::contact::scene::Scene::from_file(path)
                .map_err(|e| super::bad_input(e.to_string()))?,
        ),
        (None, true) => Some(engine::contact::scene::Scene::default_workshop()),
        (None, false) => None,
    };
    let (file, origin) = match &a.config {
        Some(p) => (ServeConfig::from_file(p)?, p.display().to_string()),
        None => (ServeConfig::default(), String::new()),
    };
    if let Some(r) = a.joint_damping_rate {
        if !(r.is_finite() && r > 0.0 && r <= 1000.0) {
            return Err(bad_input(format!(
                "--joint-damping-rate {r}: must be a rate in (0, 1000] 1/s"
            )));
        }
    }
    let file = ServeConfig {
        joint_damping_rate: a
            .joint_damping_rate
            .or(file.joint_damping_rate)
            .or(Some(HAPTIC_JOINT_DAMPING_RATE)),
        ..file
    };
    let controller = controller_with(&a.manikin, scene, &file, &origin)?;
    let pos = |x: f64| x.is_finite() && x > 0.0;
    if !(pos(a.max_force_rate)
        && pos(a.max_device_damping)
        && pos(a.max_device_angular_damping)
        && pos(a.max_device_speed)
        && pos(a.max_device_angular_speed)
        && pos(a.device_wrench_margin)
        && pos(a.device_workspace_m)
        && pos(a.device_stale_ms)
        && pos(a.max_jump_m)
        && a.energy_reserve_j.is_finite()
        && a.energy_reserve_j >= 0.0)
    {
        return Err(bad_input(
            "--max-force-rate, --max-device-damping, --max-device-angular-damping, \
             --max-device-speed, --max-device-angular-speed, --device-wrench-margin, \
             --device-workspace-m, --device-stale-ms and --max-jump-m must be positive, \
             --energy-reserve-j non-negative",
        ));
    }
    let ms = |x: f64| x.is_finite() && (0.0..1e9).contains(&x);
    if !(ms(a.mocap_timeout_ms) && a.mocap_timeout_ms > 0.0) {
        return Err(bad_input(format!(
            "--mocap-timeout-ms {}: must be a positive number of milliseconds below 1e9",
            a.mocap_timeout_ms
        )));
    }
    if !ms(a.mocap_fade_ms) {
        return Err(bad_input(format!(
            "--mocap-fade-ms {}: must be a non-negative number of milliseconds below 1e9",
            a.mocap_fade_ms
        )));
    }
    if !(a.engage_ramp_s.is_finite() && (0.0..=60.0).contains(&a.engage_ramp_s)) {
        return Err(bad_input(format!(
            "--engage-ramp-s {}: must be a number of seconds in [0, 60]",
            a.engage_ramp_s
        )));
    }
    let calibration = a.calibration.pose()?;
    let mount = a
        .device_mount
        .as_deref()
        .map(|m| super::common::mount_arg("--device-mount", m))
        .transpose()?;
    if !(a.supply_tank_j.is_finite() && a.supply_tank_j >= 0.0) {
        return Err(bad_input(format!(
            "--supply-tank-j {}: must be a non-negative number of joules",
            a.supply_tank_j
        )));
    }
    if !(a.conflict_force_n.is_finite()
        && a.conflict_force_n > 0.0
        && a.conflict_force_n <= a.max_force_n)
    {
        return Err(bad_input(format!(
            "--conflict-force-n {}: must be positive and at most --max-force-n ({})",
            a.conflict_force_n, a.max_force_n
        )));
    }
    let mut haptic = PortConfig {
        calibration,
        mount,
        ..PortConfig::default()
    };
    haptic.passivity.supply_tank_j = a.supply_tank_j;
    let torque_share = a.max_torque_nm / a.max_force_n.max(f64::MIN_POSITIVE);
    haptic.conflict.ceiling_n = a.conflict_force_n;
    haptic.conflict.knee_n = a.conflict_force_n * 2.0 / 3.0;
    haptic.conflict.ceiling_nm = a.conflict_force_n * torque_share;
    haptic.conflict.knee_nm = haptic.conflict.ceiling_nm * 2.0 / 3.0;
    haptic.limits.max_force_n = a.max_force_n;
    haptic.limits.max_torque_nm = a.max_torque_nm;
    haptic.limits.max_force_rate_n_per_s = a.max_force_rate;
    haptic.engage.ramp_s = a.engage_ramp_s;
    haptic.passivity.enabled = !a.no_passivity_control;
    haptic.passivity.max_damping_linear = a.max_device_damping;
    haptic.passivity.max_damping_angular = a.max_device_angular_damping;
    haptic.passivity.energy_reserve_j = a.energy_reserve_j;
    haptic.guard.stale_ns = (a.device_stale_ms * 1e6) as u64;
    haptic.guard.max_jump_m = a.max_jump_m;
    haptic.guard.max_speed_m_per_s = a.max_device_speed;
    haptic.guard.max_angular_speed_rad_per_s = a.max_device_angular_speed;
    haptic.guard.wrench_margin = a.device_wrench_margin;
    haptic.guard.workspace_radius_m = a.device_workspace_m;
    // The coupling's stored energy is bounded with the hand point's own stiffness.
    if let Some(p) = controller
        .config()
        .control_points
        .iter()
        .find(|p| p.name == "right_hand")
    {
        haptic.passivity.storage_stiffness = [p.stiffness[0], p.stiffness[3]];
    }
    let config = RunConfig {
        prefix: a.prefix.clone(),
        clock: match a.clock {
            Clock::Timer => ClockMode::Timer,
            Clock::Device => ClockMode::Device,
        },
        wake: match a.wake {
            Wake::Block => WakeStrategy::Block,
            Wake::Poll => WakeStrategy::Poll,
            Wake::SpinWindow => WakeStrategy::SpinWindow,
            Wake::Hybrid => WakeStrategy::Hybrid,
        },
        rate_hz: a.rate_hz,
        spin_us: a.spin_us,
        haptic,
        duration: a.duration.map(Duration::from_secs_f64),
        lock_memory: !a.no_mlock,
        cpu: a.cpu,
        fifo_priority: a.fifo,
        cleanup_interval: Duration::from_millis(a.cleanup_interval_ms.max(10)),
        count_allocations: true,
        alloc_pool: !a.no_alloc_pool,
        mocap_timeout: Duration::from_secs_f64(a.mocap_timeout_ms * 1e-3),
        mocap_fade: Duration::from_secs_f64(a.mocap_fade_ms * 1e-3),
    };
    Ok(Configured {
        controller,
        config,
        calibration,
    })
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let Configured {
        controller,
        config,
        calibration,
    } = configure(&a)?;
    let step_json = step_settings_json(controller.config());
    let config_mount = config.haptic.mount;
    if a.duration == Some(0.0) {
        // Everything is loaded and checked; nothing is attached.
        runloop::check_config(&config).map_err(|e| match e {
            runloop::RunError::Config(m) => bad_input(m),
            other => anyhow::Error::new(other),
        })?;
        if !a.quiet {
            eprintln!("manikin serve: --duration 0: the model, files and settings are valid");
        }
        return Ok(());
    }
    shm_types::ipc::signal::install_termination_handler();
    let prepared = runloop::prepare(controller, config).map_err(|e| match e {
        runloop::RunError::Config(m) => bad_input(m),
        other => anyhow::Error::new(other),
    })?;
    if !a.quiet {
        for m in &prepared.realtime().messages {
            eprintln!("manikin serve: {m}");
        }
        eprintln!(
            "manikin serve: running, --prefix {} --clock {:?} --wake {:?} at {} Hz; SIGINT or SIGTERM stops",
            a.prefix, a.clock, a.wake, a.rate_hz
        );
    }
    let summary = prepared.run();
    let mut json = super::watch::diagnostics_json(&summary.diagnostics);
    if let Some(o) = json.as_object_mut() {
        o.insert("step".into(), step_json);
        o.insert("port_errors".into(), summary.port_errors.into());
        let c = &summary.clock;
        o.insert(
            "clock_summary".into(),
            serde_json::json!({
                "commands": c.commands,
                "steps": c.steps,
                "skipped_steps": c.skipped_steps,
                "reanchors": c.reanchors,
                "lost_ms": c.lost_ms,
                "rate_limited_states": c.rate_limited_states,
                "engages": c.engages,
                "command_latency_us": {
                    "p50": c.command_latency_us.p50,
                    "p99": c.command_latency_us.p99,
                    "p999": c.command_latency_us.p999,
                    "max": c.command_latency_us.max,
                },
            }),
        );
        o.insert(
            "realtime_messages".into(),
            summary.realtime.messages.clone().into(),
        );
        o.insert("stopped".into(), "safe-stop command sent".into());
        let mut h = haptic_json(&summary.diagnostics);
        if let Some(h) = h.as_object_mut() {
            h.insert(
                "calibration".into(),
                engine::haptic::format_calibration(&calibration).into(),
            );
            h.insert(
                "device_mount".into(),
                match &config_mount {
                    Some(m) => engine::haptic::format_mount(m).into(),
                    None => serde_json::Value::Null,
                },
            );
        }
        o.insert("haptic".into(), h);
    }
    let text = serde_json::to_string_pretty(&json)?;
    if let Some(path) = &a.summary {
        std::fs::write(path, &text)
            .with_context(|| format!("writing the summary {}", path.display()))?;
    }
    println!("{text}");
    Ok(())
}
