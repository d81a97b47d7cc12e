//! Everything `serve` can be told, as one type: [`ServiceConfig`]. Its command-line flags and the
//! keys of a `--config` JSON file are the same names (`--max-force-n` is `max_force_n`), a flag
//! given on the command line wins over the file, and every refusal names its key (and, from a file,
//! the file and the line). [`ServiceConfig::build`] makes what the service runs: the controller at
//! its initial state and the loop's settings. The running service publishes the configuration as
//! JSON ([`shm_types::ServiceConfigText`]), so a recording stores what the service ran with and a
//! replay rebuilds the service from it.

mod manikin;
mod step;

pub use manikin::{CalibrationArgs, ManikinArgs};
pub use step::{FeasibilitySettings, PointScales, StepSettings};

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Duration;

use engine::contact::constraints::ConstraintConfig;
use engine::contact::scene::Scene;
use engine::file_error::{field_of_message, line_of_key};
use engine::haptic::PortConfig;
use engine::model::anthropometry;
use engine::model::urdf::{load_urdf_file_with, LoadOptions};
use engine::model::Model;
use engine::step::{Controller, StepConfig};
use nalgebra::Isometry3;
use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::runloop::{ClockMode, RunConfig, WakeStrategy};

/// B_a's rate in `serve` (1/s), for the haptic port's transparency: the hand the operator moves in
/// free air is this much lighter than with the engine's 10/s (the felt forces per rate are in
/// docs/guide/haptic-port.md, "Transparency", measured by `tests/it/haptic_transparency.rs`).
pub const HAPTIC_JOINT_DAMPING_RATE: f64 = 0.3;

/// Why a configuration was refused: which key, where it came from, and what is wrong.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{}`{key}`{}: {message}", origin_prefix(.file, .line), flag_suffix(.key))]
pub struct ConfigError {
    /// The key (`max_force_n`, `points.left_hand`; `(syntax)` for a file that is not JSON).
    pub key: String,
    /// The file the value came from (none: a flag or a default).
    pub file: Option<String>,
    /// 1-based line of the key in `file` (0: unknown).
    pub line: usize,
    /// What is wrong, as a sentence.
    pub message: String,
}

impl ConfigError {
    /// The error located in the file `file` of text `text` when its key is one the file sets
    /// (else unchanged: the value came from a flag or a default).
    pub fn located(self, file: &str, text: &str) -> ConfigError {
        if self.file.is_some() {
            return self;
        }
        let top = self.key.split('.').next().unwrap_or(&self.key);
        match line_of_key(text, top) {
            0 => self,
            line => ConfigError {
                file: Some(file.to_string()),
                line,
                ..self
            },
        }
    }
}

fn origin_prefix(file: &Option<String>, line: &usize) -> String {
    match file {
        Some(f) if *line > 0 => format!("{f}:{line}: "),
        Some(f) => format!("{f}: "),
        None => String::new(),
    }
}

/// ` (--the-flag)` for a key that is one of serve's flags (not for the keys only a file sets).
fn flag_suffix(key: &str) -> String {
    use clap::CommandFactory;
    if Defaults::command()
        .get_arguments()
        .any(|a| a.get_id() == key)
    {
        format!(" (--{})", key.replace('_', "-"))
    } else {
        String::new()
    }
}

fn refuse(key: &str, message: impl Into<String>) -> ConfigError {
    ConfigError {
        key: key.to_string(),
        file: None,
        line: 0,
        message: message.into(),
    }
}

/// `clock`: what drives the loop.
#[derive(clap::ValueEnum, Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq)]
#[serde(rename_all = "kebab-case")]
pub enum Clock {
    /// The service's own absolute deadlines at --rate-hz; newest inputs each tick.
    Timer,
    /// Each DeviceState is answered at once with a WrenchCommand, made before the manikin steps;
    /// the manikin steps every 1 ms of the device's timestamps, whatever the device's rate.
    Device,
}

/// `wake`: how the loop waits.
#[derive(clap::ValueEnum, Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq)]
#[serde(rename_all = "kebab-case")]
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

/// Everything `serve` can be told. The flags' defaults are the defaults of the type
/// ([`Default`] parses an empty command line); a `--config` file sets any key by its name.
#[derive(clap::Args, Serialize, Deserialize, Debug, Clone, PartialEq)]
#[serde(default)]
pub struct ServiceConfig {
    /// Instance name: the iceoryx2 domain (prefix of its files in /dev/shm and /tmp/iceoryx2) and
    /// the root of the service names.
    #[arg(long, value_name = "NAME", default_value = "manikin")]
    pub prefix: String,
    /// The manikin.
    #[command(flatten)]
    #[serde(flatten)]
    pub manikin: ManikinArgs,
    /// What drives the loop.
    #[arg(long, value_enum, default_value_t = Clock::Timer)]
    pub clock: Clock,
    /// How the loop waits for its deadline or its input (the timer clock sleeps then spins
    /// under every mode but `poll`; with the device clock the default, `hybrid`, takes each state
    /// by polling, as `poll` does, for a fraction of a core: `manikin bench` measures each).
    #[arg(long, value_enum, default_value_t = Wake::Hybrid)]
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
    /// The step's settings.
    #[command(flatten)]
    #[serde(flatten)]
    pub step: StepSettings,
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
    /// The grounded device's calibration.
    #[command(flatten)]
    #[serde(flatten)]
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
    /// How often dead nodes of crashed processes are removed (and the configuration published
    /// again), ms.
    #[arg(long, value_name = "MS", default_value_t = 1000)]
    pub cleanup_interval_ms: u64,
    /// How often the service publishes a keyframe of its tick for recorders, besides one each
    /// time a reader attaches (seconds; 0: only then). `replay --mcap --from-s` starts at one.
    #[arg(long, value_name = "S", default_value_t = 5.0)]
    pub keyframe_every_s: f64,
    /// Run the contact and joint-limit stage (LCP) in the embedded workshop scene, or in --scene.
    #[arg(long)]
    pub contacts: bool,
    /// Scene file (TOML, see docs/guide/commands.md); implies --contacts.
    #[arg(long, value_name = "FILE")]
    pub scene: Option<PathBuf>,
}

/// An empty command line, to take [`ServiceConfig`]'s defaults from its flags.
#[derive(clap::Parser)]
struct Defaults {
    #[command(flatten)]
    config: ServiceConfig,
}

impl Default for ServiceConfig {
    fn default() -> Self {
        use clap::Parser;
        // The flags have no required argument: an empty command line always parses.
        Defaults::try_parse_from(["serve"])
            .map(|d| d.config)
            .unwrap_or_else(|e| unreachable!("serve's flags without arguments: {e}"))
    }
}

/// What the service runs, built from a [`ServiceConfig`]: the controller at its initial state, the
/// loop's settings and the device calibration.
pub struct Configured {
    /// The controller at its initial state.
    pub controller: Controller,
    /// The loop's settings (prefix, clocking, haptic port, mocap timing, the published JSON).
    pub run: RunConfig,
    /// The device frame's pose in the world (`calibration`).
    pub calibration: Isometry3<f64>,
}

impl ServiceConfig {
    /// The keys a file may set: every field's name, flattened.
    pub fn keys() -> Vec<String> {
        match serde_json::to_value(ServiceConfig::default()) {
            Ok(Value::Object(m)) => m.keys().cloned().collect(),
            _ => Vec::new(),
        }
    }

    /// `flags` with the keys of the JSON `text` (read from `file`) that no flag set: `given(key)`
    /// says whether the command line gave the key's flag. Errors name the file, the line and the
    /// key.
    pub fn with_file(
        flags: &ServiceConfig,
        given: &dyn Fn(&str) -> bool,
        file: &str,
        text: &str,
    ) -> Result<ServiceConfig, ConfigError> {
        let at = |key: &str, line: usize, message: String| ConfigError {
            key: key.to_string(),
            file: Some(file.to_string()),
            line,
            message,
        };
        let parsed: Value = serde_json::from_str(text).map_err(|e| {
            let message = e.to_string();
            at(&field_of_message(&message), e.line(), message)
        })?;
        let Value::Object(entries) = parsed else {
            return Err(at(
                "(syntax)",
                1,
                "must be a JSON object of settings".into(),
            ));
        };
        let keys = Self::keys();
        let mut merged = match serde_json::to_value(flags) {
            Ok(Value::Object(m)) => m,
            _ => return Err(at("(syntax)", 0, "the flags do not serialise".into())),
        };
        for (key, value) in entries {
            let line = line_of_key(text, &key);
            if !keys.contains(&key) {
                return Err(at(
                    &key,
                    line,
                    format!("not a setting of serve (one of {})", keys.join(", ")),
                ));
            }
            // Each value alone over the defaults, so that a wrong one is named by its key.
            let mut one = serde_json::Map::new();
            one.insert(key.clone(), value.clone());
            if let Err(e) = serde_json::from_value::<ServiceConfig>(Value::Object(one)) {
                return Err(at(&key, line, e.to_string()));
            }
            if !given(&key) {
                merged.insert(key, value);
            }
        }
        let c: ServiceConfig = serde_json::from_value(Value::Object(merged))
            .map_err(|e| at("(syntax)", 0, e.to_string()))?;
        c.validate().map_err(|e| e.located(file, text))?;
        Ok(c)
    }

    /// The configuration as JSON (what the service publishes and a recording stores).
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).unwrap_or_default()
    }

    /// A configuration from its JSON (as [`Self::to_json`] wrote it, or a file's keys), checked.
    pub fn from_json(origin: &str, text: &str) -> Result<ServiceConfig, ConfigError> {
        Self::with_file(&ServiceConfig::default(), &|_| false, origin, text)
    }

    /// Checks every value; the error names the first key that is wrong.
    pub fn validate(&self) -> Result<(), ConfigError> {
        if let Some(d) = self.duration {
            if !(d.is_finite() && d >= 0.0) {
                return Err(refuse(
                    "duration",
                    format!("{d} must be a non-negative number of seconds"),
                ));
            }
        }
        if !(self.rate_hz.is_finite() && self.rate_hz > 0.0 && self.rate_hz <= 20_000.0) {
            return Err(refuse(
                "rate_hz",
                format!(
                    "{} is out of range: give a rate in (0, 20000] Hz",
                    self.rate_hz
                ),
            ));
        }
        self.step.validate()?;
        let nonneg = |x: f64| x.is_finite() && x >= 0.0;
        for (key, v) in [
            ("max_force_n", self.max_force_n),
            ("max_torque_nm", self.max_torque_nm),
            ("energy_reserve_j", self.energy_reserve_j),
            ("supply_tank_j", self.supply_tank_j),
        ] {
            if !nonneg(v) {
                return Err(refuse(key, format!("{v}: must be finite and non-negative")));
            }
        }
        for (key, v) in [
            ("max_force_rate", self.max_force_rate),
            ("max_device_damping", self.max_device_damping),
            (
                "max_device_angular_damping",
                self.max_device_angular_damping,
            ),
            ("max_device_speed", self.max_device_speed),
            ("max_device_angular_speed", self.max_device_angular_speed),
            ("device_wrench_margin", self.device_wrench_margin),
            ("device_workspace_m", self.device_workspace_m),
            ("device_stale_ms", self.device_stale_ms),
            ("max_jump_m", self.max_jump_m),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(refuse(key, format!("{v}: must be a positive number")));
            }
        }
        let ms = |x: f64| x.is_finite() && (0.0..1e9).contains(&x);
        if !(ms(self.mocap_timeout_ms) && self.mocap_timeout_ms > 0.0) {
            return Err(refuse(
                "mocap_timeout_ms",
                format!(
                    "{}: must be a positive number of milliseconds below 1e9",
                    self.mocap_timeout_ms
                ),
            ));
        }
        if !ms(self.mocap_fade_ms) {
            return Err(refuse(
                "mocap_fade_ms",
                format!(
                    "{}: must be a non-negative number of milliseconds below 1e9",
                    self.mocap_fade_ms
                ),
            ));
        }
        if !(self.keyframe_every_s.is_finite() && (0.0..=3600.0).contains(&self.keyframe_every_s)) {
            return Err(refuse(
                "keyframe_every_s",
                format!(
                    "{}: must be a number of seconds in [0, 3600] (0: a keyframe only when a \
                     reader attaches)",
                    self.keyframe_every_s
                ),
            ));
        }
        if !(self.engage_ramp_s.is_finite() && (0.0..=60.0).contains(&self.engage_ramp_s)) {
            return Err(refuse(
                "engage_ramp_s",
                format!(
                    "{}: must be a number of seconds in [0, 60]",
                    self.engage_ramp_s
                ),
            ));
        }
        if !(self.conflict_force_n.is_finite()
            && self.conflict_force_n > 0.0
            && self.conflict_force_n <= self.max_force_n)
        {
            return Err(refuse(
                "conflict_force_n",
                format!(
                    "{}: must be positive and at most max_force_n ({})",
                    self.conflict_force_n, self.max_force_n
                ),
            ));
        }
        self.calibration.pose()?;
        self.mount()?;
        Ok(())
    }

    /// `device_mount`, parsed.
    pub fn mount(&self) -> Result<Option<engine::haptic::WornMount>, ConfigError> {
        self.device_mount
            .as_deref()
            .map(|m| {
                engine::haptic::parse_mount(m)
                    .map_err(|e| refuse("device_mount", format!("{m:?}: {e}")))
            })
            .transpose()
    }

    /// The scene of the constraint stage: `scene`'s file, the embedded workshop with `contacts`,
    /// or none.
    pub fn load_scene(&self) -> Result<Option<Scene>, ConfigError> {
        match (&self.scene, self.contacts) {
            (Some(path), _) => Scene::from_file(path)
                .map(Some)
                .map_err(|e| refuse("scene", e.to_string())),
            (None, true) => Ok(Some(Scene::default_workshop())),
            (None, false) => Ok(None),
        }
    }

    /// The haptic port's settings.
    pub fn port(&self, controller: &Controller) -> Result<PortConfig, ConfigError> {
        let calibration = self.calibration.pose()?;
        let mut haptic = PortConfig {
            calibration,
            mount: self.mount()?,
            ..PortConfig::default()
        };
        haptic.passivity.supply_tank_j = self.supply_tank_j;
        let torque_share = self.max_torque_nm / self.max_force_n.max(f64::MIN_POSITIVE);
        haptic.conflict.ceiling_n = self.conflict_force_n;
        haptic.conflict.knee_n = self.conflict_force_n * 2.0 / 3.0;
        haptic.conflict.ceiling_nm = self.conflict_force_n * torque_share;
        haptic.conflict.knee_nm = haptic.conflict.ceiling_nm * 2.0 / 3.0;
        haptic.limits.max_force_n = self.max_force_n;
        haptic.limits.max_torque_nm = self.max_torque_nm;
        haptic.limits.max_force_rate_n_per_s = self.max_force_rate;
        haptic.engage.ramp_s = self.engage_ramp_s;
        haptic.passivity.enabled = !self.no_passivity_control;
        haptic.passivity.max_damping_linear = self.max_device_damping;
        haptic.passivity.max_damping_angular = self.max_device_angular_damping;
        haptic.passivity.energy_reserve_j = self.energy_reserve_j;
        haptic.guard.stale_ns = (self.device_stale_ms * 1e6) as u64;
        haptic.guard.max_jump_m = self.max_jump_m;
        haptic.guard.max_speed_m_per_s = self.max_device_speed;
        haptic.guard.max_angular_speed_rad_per_s = self.max_device_angular_speed;
        haptic.guard.wrench_margin = self.device_wrench_margin;
        haptic.guard.workspace_radius_m = self.device_workspace_m;
        // The coupling's stored energy is bounded with the hand point's own stiffness.
        if let Some(p) = controller
            .config()
            .control_points
            .iter()
            .find(|p| p.name == "right_hand")
        {
            haptic.passivity.storage_stiffness = [p.stiffness[0], p.stiffness[3]];
        }
        Ok(haptic)
    }

    /// Checks the configuration and builds what the service runs.
    pub fn build(&self) -> Result<Configured, ConfigError> {
        self.validate()?;
        let scene = self.load_scene()?;
        let step = StepSettings {
            joint_damping_rate: self
                .step
                .joint_damping_rate
                .or(Some(HAPTIC_JOINT_DAMPING_RATE)),
            ..self.step.clone()
        };
        let controller = step.controller(&self.manikin, scene)?;
        let haptic = self.port(&controller)?;
        let calibration = haptic.calibration;
        let run = RunConfig {
            prefix: self.prefix.clone(),
            clock: match self.clock {
                Clock::Timer => ClockMode::Timer,
                Clock::Device => ClockMode::Device,
            },
            wake: match self.wake {
                Wake::Block => WakeStrategy::Block,
                Wake::Poll => WakeStrategy::Poll,
                Wake::SpinWindow => WakeStrategy::SpinWindow,
                Wake::Hybrid => WakeStrategy::Hybrid,
            },
            rate_hz: self.rate_hz,
            spin_us: self.spin_us,
            haptic,
            duration: self.duration.map(Duration::from_secs_f64),
            lock_memory: !self.no_mlock,
            cpu: self.cpu,
            fifo_priority: self.fifo,
            cleanup_interval: Duration::from_millis(self.cleanup_interval_ms.max(10)),
            count_allocations: true,
            alloc_pool: !self.no_alloc_pool,
            mocap_timeout: Duration::from_secs_f64(self.mocap_timeout_ms * 1e-3),
            mocap_fade: Duration::from_secs_f64(self.mocap_fade_ms * 1e-3),
            published_config: Some(self.to_json()),
            keyframe_every: (self.keyframe_every_s > 0.0)
                .then(|| Duration::from_secs_f64(self.keyframe_every_s)),
        };
        Ok(Configured {
            controller,
            run,
            calibration,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_round_trip_through_json() {
        let c = ServiceConfig::default();
        assert_eq!(c.rate_hz, 1000.0);
        assert_eq!(c.manikin.stature, 1.75);
        assert_eq!(c.calibration.calibration, "0,0,0,1,0,0,0");
        let back = ServiceConfig::from_json("t", &c.to_json()).unwrap();
        assert_eq!(back, c);
        assert!(ServiceConfig::keys().contains(&"stature".to_string()));
        assert!(ServiceConfig::keys().contains(&"points".to_string()));
    }

    #[test]
    fn a_flag_wins_over_the_file_and_the_file_over_the_default() {
        let flags = ServiceConfig {
            max_force_n: 30.0,
            ..ServiceConfig::default()
        };
        let text = "{\n  \"max_force_n\": 25,\n  \"rate_hz\": 500,\n  \"gravity\": true\n}";
        let given = |k: &str| k == "max_force_n";
        let c = ServiceConfig::with_file(&flags, &given, "f.json", text).unwrap();
        assert_eq!(c.max_force_n, 30.0);
        assert_eq!(c.rate_hz, 500.0);
        assert_eq!(c.step.gravity, Some(true));
        let c = ServiceConfig::with_file(&flags, &|_| false, "f.json", text).unwrap();
        assert_eq!(c.max_force_n, 25.0);
    }

    #[test]
    fn every_refusal_names_its_key_and_line() {
        let bad = |text: &str| {
            ServiceConfig::with_file(&ServiceConfig::default(), &|_| false, "f.json", text)
                .unwrap_err()
        };
        let e = bad("{\n \"rate_hz\": \"fast\"\n}");
        assert_eq!((e.key.as_str(), e.line), ("rate_hz", 2));
        let e = bad("{\n\n \"max_forse_n\": 3\n}");
        assert_eq!((e.key.as_str(), e.line), ("max_forse_n", 3));
        assert!(e.to_string().contains("not a setting"), "{e}");
        let e = bad("{\"max_jump_m\": -1}");
        assert_eq!(e.key, "max_jump_m");
        assert!(
            e.to_string()
                .starts_with("f.json:1: `max_jump_m` (--max-jump-m)"),
            "{e}"
        );
        let e = bad("{\"points\": {\"left_foot\": {\"stiffness_scale\": 1e9}}}");
        assert_eq!(e.key, "points.left_foot");
        let e = bad("{\"conflict_force_n\": 50}");
        assert_eq!(e.key, "conflict_force_n");
        let e = bad("{\"device_mount\": \"pelvis:1,2\"}");
        assert_eq!(e.key, "device_mount");
        let e = bad("[1]");
        assert_eq!(e.key, "(syntax)");
    }
}
