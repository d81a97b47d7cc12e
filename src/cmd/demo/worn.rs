//! The demo's `worn` section: an operator who sways and steps while holding the tool still
//! relative to the trunk, wearing the exoskeleton on the pelvis. In-process, like
//! `transparency`: the service's own tick and `client::exo_sim`'s operator, carried by the trunk
//! (`ExoSim::step_carried`), on a synthetic 1 kHz clock, with the trunk's mocap at 100 Hz. The
//! device measures the hand relative to its base. The service either knows the mount (`serve
//! --device-mount pelvis`: the worn frame) or takes the device for a grounded one calibrated where
//! the base stood at the start (the fixed frame, the service before the worn frame). The section
//! has the felt force (RMS, peak, largest per trunk-speed bin) of each, and `worn.svg` plots
//! them against the trunk's speed.

use std::path::Path;

use client::exo_sim::{ExoSim, ExoSimConfig, Intent};
use engine::haptic::{DeviceFrame, PortConfig, WornMount};
use engine::math::Vec6;
use engine::mocap_targets::MocapTiming;
use engine::wire::pose_to_wire;
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use serde_json::{json, Value};
use service::tick::Tick;
use shm_types::{point, DeviceState, MocapFrame, Pose, TrackedPoint};

use crate::common::ManikinArgs;
use crate::plot::curves_plot;
use service::config::{StepSettings, HAPTIC_JOINT_DAMPING_RATE};

/// The run, s; the engage and the stream's attach before `FROM_S` are not counted, s.
const RUN_S: f64 = 8.0;
const FROM_S: f64 = 2.0;
/// Width of a trunk-speed bin, m/s, and the bins.
const BIN: f64 = 0.05;
const BINS: usize = 8;

/// The trunk about the pelvis's start `p0` at `t` s: 3 cm of sway and 0.1 rad of yaw at 0.5 Hz,
/// on steps forward (0.3 m/s from 2 s to 5 s, ramped in and out over 0.5 s).
fn trunk(p0: &Isometry3<f64>, t: f64) -> Isometry3<f64> {
    let w = 2.0 * std::f64::consts::PI * 0.5;
    let x = steps(t);
    let about = Isometry3::from_parts(p0.translation, UnitQuaternion::identity());
    Isometry3::from_parts(Translation3::new(x, 0.0, 0.0), UnitQuaternion::identity())
        * about
        * Isometry3::from_parts(
            Translation3::new(0.0, 0.03 * (w * t).sin(), 0.0),
            UnitQuaternion::from_scaled_axis(Vector3::z() * 0.1 * (w * t).sin()),
        )
        * about.inverse()
}

/// How far the steps have carried the trunk at `t` s, m: the integral of a speed ramped up to
/// 0.3 m/s over [2, 2.5] s, held to 4.5 s and ramped down to rest at 5 s.
fn steps(t: f64) -> f64 {
    match t {
        t if t <= 2.0 => 0.0,
        t if t <= 2.5 => 0.3 * (t - 2.0).powi(2),
        t if t <= 4.5 => 0.075 + 0.3 * (t - 2.5),
        t if t <= 5.0 => 0.675 + 0.3 * ((t - 4.5) - (t - 4.5).powi(2)),
        _ => 0.75,
    }
}

/// A pose's twist `[v; ω]` by central differences over ±0.5 ms.
fn twist_of(f: impl Fn(f64) -> Isometry3<f64>, t: f64) -> Vec6 {
    let h = 5e-4;
    let (a, b) = (f(t - h), f(t + h));
    let v = (b.translation.vector - a.translation.vector) / (2.0 * h);
    let w = (b.rotation * a.rotation.inverse()).scaled_axis() / (2.0 * h);
    Vec6::new(v.x, v.y, v.z, w.x, w.y, w.z)
}

/// One run: `(felt force, trunk speed)` of each period after `FROM_S`.
fn run(manikin: &ManikinArgs, worn: bool) -> anyhow::Result<Vec<(f64, f64)>> {
    // serve's joint damping (its --joint-damping-rate default), not the engine's.
    let file = StepSettings {
        joint_damping_rate: Some(HAPTIC_JOINT_DAMPING_RATE),
        ..StepSettings::default()
    };
    let c = file.controller(manikin, None)?;
    let index = |name: &str| {
        c.point_names()
            .iter()
            .position(|n| n == name)
            .ok_or_else(|| anyhow::anyhow!("the manikin has no {name} control point"))
    };
    let (pelvis0, hand0) = (
        c.point_pose(index("pelvis")?),
        c.point_pose(index("right_hand")?),
    );
    let starts: Vec<(u32, Isometry3<f64>)> = ["pelvis", "head", "left_foot", "right_foot"]
        .iter()
        .filter_map(|n| Some((point::id_of(n)?, c.point_pose(index(n).ok()?))))
        .collect();
    let mount = WornMount {
        segment: point::PELVIS,
        offset: Isometry3::identity(),
    };
    let mut port = PortConfig {
        calibration: pelvis0,
        mount: worn.then_some(mount),
        ..PortConfig::default()
    };
    let spec = &c.config().control_points[index("right_hand")?];
    port.passivity.storage_stiffness = [spec.stiffness[0], spec.stiffness[3]];
    let mut tick = Tick::new(c, port, MocapTiming::default(), 1)?;
    let base = |t: f64| trunk(&pelvis0, t) * pelvis0;
    let rel0 = pelvis0.inverse() * hand0;
    let (k_op, m) = (300.0, 1.5);
    let mut sim = ExoSim::new(
        ExoSimConfig {
            period_s: 1e-3,
            mass_kg: m,
            arm_stiffness: k_op,
            arm_damping: 2.0 * (k_op * m).sqrt(),
            delay_periods: 0,
            hold_periods: 1,
        },
        Intent {
            start: rel0.translation.vector,
            reach: Vector3::zeros(),
            reach_s: 0.0,
            circle_m: 0.0,
            circle_hz: 0.5,
        },
    );
    // The device's base, where the operator's trunk really is.
    let frame = |t: f64| DeviceFrame::worn(&base(t), &twist_of(base, t), &mount, 1.0);
    sim.carry_to(&frame(0.0));
    let q = rel0.rotation.coords;
    let mut wrench = [0.0; 6];
    let mut out = Vec::new();
    let t0 = 1_000_000_000u64;
    for k in 0..(RUN_S * 1000.0) as u64 {
        let (now, t) = (t0 + k * 1_000_000, k as f64 * 1e-3);
        if k % 10 == 0 {
            let mut f = MocapFrame {
                seq: k / 10 + 1,
                session: 9,
                source_time_ns: k * 1_000_000,
                count: starts.len() as u32,
                ..MocapFrame::default()
            };
            for (dst, (id, p0)) in f.points.iter_mut().zip(&starts) {
                let pose = |t: f64| {
                    if *id == point::PELVIS || *id == point::HEAD {
                        trunk(&pelvis0, t) * p0
                    } else {
                        // The feet go along with the trunk (a glide: the steps' own swing is not
                        // modelled).
                        Isometry3::from_parts(
                            Translation3::new(steps(t), 0.0, 0.0),
                            UnitQuaternion::identity(),
                        ) * p0
                    }
                };
                let v = twist_of(pose, t);
                *dst = TrackedPoint {
                    point: *id,
                    reserved: 0,
                    pose: pose_to_wire(&pose(t)),
                    twist: [v[0], v[1], v[2], v[3], v[4], v[5]],
                    weight: 1.0,
                };
            }
            tick.accept_mocap(&f, now);
        }
        let cf = frame(t);
        let world: [f64; 6] = cf.wrench_to_world(&Vec6::from_column_slice(&wrench)).into();
        let sample = sim.step_carried(&world, Some(&cf), 1e-3);
        // What the device measures: the hand relative to its base.
        let (x, v) = cf.to_device(&sample.position, &sample.velocity);
        let d = cf.wrench_to_device(&Vec6::from_column_slice(&sample.applied_wrench));
        let s = DeviceState {
            seq: k + 1,
            timestamp_ns: now,
            session: 42,
            period_ns: 1_000_000,
            pose: Pose {
                position_m: [x.x, x.y, x.z],
                rotation_xyzw: [q[0], q[1], q[2], q[3]],
            },
            twist: [v.x, v.y, v.z, 0.0, 0.0, 0.0],
            applied_wrench: [d[0], d[1], d[2], d[3], d[4], d[5]],
            ..DeviceState::default()
        };
        let accepted = tick.accept_device(&s, now);
        tick.answer(now, now, 2, !accepted, |c| wrench = c.wrench);
        if t >= FROM_S {
            let felt = Vector3::new(d[0], d[1], d[2]).norm();
            out.push((felt, cf.twist.fixed_rows::<3>(0).norm()));
        }
    }
    Ok(out)
}

/// The section and `out/worn.svg`.
pub(super) fn write(out: &Path, manikin: &ManikinArgs) -> anyhow::Result<Value> {
    let mut section = serde_json::Map::new();
    let mut curves: Vec<(String, Vec<(f64, f64)>)> = Vec::new();
    for (worn, name) in [(true, "worn_frame"), (false, "fixed_frame")] {
        let samples = run(manikin, worn)?;
        let n = samples.len().max(1) as f64;
        let rms = (samples.iter().map(|s| s.0 * s.0).sum::<f64>() / n).sqrt();
        let peak = samples.iter().map(|s| s.0).fold(0.0, f64::max);
        let mut bins = [None::<f64>; BINS];
        for (f, v) in &samples {
            let b = ((v / BIN) as usize).min(BINS - 1);
            bins[b] = Some(bins[b].map_or(*f, |g| g.max(*f)));
        }
        let pts: Vec<(f64, f64)> = bins
            .iter()
            .enumerate()
            .filter_map(|(i, f)| f.map(|f| ((i as f64 + 0.5) * BIN, f)))
            .collect();
        section.insert(
            name.into(),
            json!({
                "felt_rms_n": rms,
                "felt_max_n": peak,
                "max_felt_force_n_by_trunk_speed": pts.iter().map(|p| json!({"trunk_speed_m_per_s": p.0, "max_felt_force_n": p.1})).collect::<Vec<_>>(),
            }),
        );
        curves.push((
            if worn {
                "worn frame (serve --device-mount pelvis)".into()
            } else {
                "fixed frame (the device taken for a grounded one)".into()
            },
            pts,
        ));
    }
    section.insert("speed_bin_m_per_s".into(), json!(BIN));
    section.insert(
        "operator".into(),
        json!("sways 3 cm and turns 0.1 rad at 0.5 Hz, steps forward at 0.3 m/s from 2 s to 5 s, the hand held still relative to the pelvis"),
    );
    curves_plot(
        &out.join("worn.svg"),
        "Felt force against trunk speed, exoskeleton worn on the pelvis",
        "trunk speed, m/s (bin centre)",
        "largest felt force, N",
        &curves,
    )?;
    Ok(Value::Object(section))
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    /// The worn frame feels the task (the hand held still on the trunk: under 1.5 N); the fixed
    /// frame reads every step as the hand held back against the body.
    #[test]
    fn the_worn_frame_is_light_and_the_fixed_frame_is_not() {
        let dir = std::env::temp_dir().join(format!("manikin-worn-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let s = write(&dir, &ManikinArgs::embedded()).unwrap();
        assert!(dir.join("worn.svg").exists());
        let _ = std::fs::remove_dir_all(&dir);
        eprintln!("{}", serde_json::to_string_pretty(&s).unwrap());
        let worn = s["worn_frame"]["felt_max_n"].as_f64().unwrap();
        let fixed = s["fixed_frame"]["felt_rms_n"].as_f64().unwrap();
        assert!(worn <= 1.5, "worn frame: {worn} N");
        assert!(fixed >= 10.0, "fixed frame: {fixed} N RMS");
    }
}
