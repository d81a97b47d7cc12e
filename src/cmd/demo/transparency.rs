//! The demo's `transparency` section: the force the operator feels in free air against the hand's
//! speed, along device-sim's reach and circle paths, in-process (the service's own tick and the
//! simulated exoskeleton of `client::exo_sim`, one device period per step, on a synthetic 1 kHz
//! clock), with serve's joint damping rate and with the engine's, and `transparency.svg`.

use std::path::Path;

use client::exo_sim::{Approach, ExoSim, ExoSimConfig, Intent};
use engine::haptic::PortConfig;
use engine::mocap_targets::MocapTiming;
use nalgebra::Vector3;
use serde_json::{json, Value};
use service::tick::Tick;
use shm_types::{DeviceState, Pose};

use crate::common::ManikinArgs;
use crate::plot::curves_plot;
use service::config::{StepSettings, HAPTIC_JOINT_DAMPING_RATE};

/// The run, s; the engage before it is not counted, s.
const RUN_S: f64 = 5.0;
const FROM_S: f64 = 0.6;
/// Width of a speed bin, m/s, and the bins (up to 0.35 m/s).
const BIN: f64 = 0.05;
const BINS: usize = 7;
/// The engine's joint damping rate (`JointDampingSpec::default`), 1/s.
const ENGINE_RATE: f64 = 10.0;

/// Largest felt force per speed bin (None: no sample) of one run.
fn run(manikin: &ManikinArgs, rate: f64, circle_m: f64) -> anyhow::Result<Vec<Option<f64>>> {
    let file = StepSettings {
        joint_damping_rate: Some(rate),
        ..StepSettings::default()
    };
    let c = file.controller(manikin, None)?;
    let hand = c
        .point_names()
        .iter()
        .position(|n| n == "right_hand")
        .ok_or_else(|| anyhow::anyhow!("the manikin has no right_hand control point"))?;
    let start = c.point_pose(hand);
    let mut port = PortConfig::default();
    let spec = &c.config().control_points[hand];
    port.passivity.storage_stiffness = [spec.stiffness[0], spec.stiffness[3]];
    let timing = MocapTiming {
        timeout_ns: 500_000_000,
        fade_ns: 300_000_000,
    };
    let mut tick = Tick::new(c, port, timing, 1)?;
    let s0 = start.translation.vector;
    let (k_op, m) = (300.0, 1.5);
    let mut sim = ExoSim::with_approach(
        ExoSimConfig {
            period_s: 1e-3,
            mass_kg: m,
            arm_stiffness: k_op,
            arm_damping: 2.0 * (k_op * m).sqrt(),
            delay_periods: 0,
            hold_periods: 1,
        },
        Approach::none(s0),
        Intent {
            start: s0,
            reach: Vector3::new(0.1, 0.0, 0.15),
            reach_s: 1.0,
            circle_m,
            circle_hz: 0.5,
        },
    );
    let q = start.rotation.coords;
    let mut wrench = [0.0; 6];
    let mut bins = vec![None; BINS];
    let t0 = 1_000_000_000u64;
    for k in 0..(RUN_S * 1000.0) as u64 {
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
                rotation_xyzw: [q[0], q[1], q[2], q[3]],
            },
            twist: [v.x, v.y, v.z, 0.0, 0.0, 0.0],
            applied_wrench: sample.applied_wrench,
            ..DeviceState::default()
        };
        let accepted = tick.accept_device(&s, t);
        tick.answer(t, t, 2, !accepted, |c| wrench = c.wrench);
        if k as f64 * 1e-3 >= FROM_S {
            let f = Vector3::from_column_slice(&sample.applied_wrench[..3]).norm();
            let b = ((v.norm() / BIN) as usize).min(BINS - 1);
            let slot: &mut Option<f64> = &mut bins[b];
            *slot = Some(slot.map_or(f, |g: f64| g.max(f)));
        }
    }
    Ok(bins)
}

/// The section and `out/transparency.svg`.
pub(super) fn write(out: &Path, manikin: &ManikinArgs) -> anyhow::Result<Value> {
    let mut section = serde_json::Map::new();
    let mut curves: Vec<(String, Vec<(f64, f64)>)> = Vec::new();
    let mut peak_serve = 0.0f64;
    for (rate, which) in [
        (HAPTIC_JOINT_DAMPING_RATE, "serve"),
        (ENGINE_RATE, "engine"),
    ] {
        for (path, circle) in [("reach", 0.0), ("circle", 0.1)] {
            let bins = run(manikin, rate, circle)?;
            let pts: Vec<(f64, f64)> = bins
                .iter()
                .enumerate()
                .filter_map(|(i, f)| f.map(|f| ((i as f64 + 0.5) * BIN, f)))
                .collect();
            if which == "serve" {
                peak_serve = pts
                    .iter()
                    .filter(|p| p.0 <= 0.3)
                    .map(|p| p.1)
                    .fold(peak_serve, f64::max);
            }
            section.insert(
                format!("{path}_{which}"),
                json!({
                    "joint_damping_rate_per_s": rate,
                    "circle_m": circle,
                    "speed_bin_m_per_s": BIN,
                    "max_felt_force_n_by_speed": pts.iter().map(|p| json!({"speed_m_per_s": p.0, "max_felt_force_n": p.1})).collect::<Vec<_>>(),
                }),
            );
            curves.push((format!("{path}, B_a rate {rate}/s"), pts));
        }
    }
    section.insert(
        "max_felt_force_n_up_to_0_3_m_per_s".into(),
        json!(peak_serve),
    );
    section.insert("goal_n".into(), json!(3.0));
    section.insert("floor_n".into(), json!(5.0));
    curves_plot(
        &out.join("transparency.svg"),
        "Free-air felt force against hand speed (device-sim's reach and circles, after the engage)",
        "hand speed, m/s (bin centre)",
        "largest felt force, N",
        &curves,
    )?;
    Ok(Value::Object(section))
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    /// Serve's rate feels within the floor (5 N) up to 0.3 m/s; the engine's does not.
    #[test]
    fn the_section_has_both_paths_and_both_rates_and_serves_rate_feels_light() {
        let dir = std::env::temp_dir().join(format!("manikin-transp-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let manikin = ManikinArgs::embedded();
        let s = write(&dir, &manikin).unwrap();
        assert!(dir.join("transparency.svg").exists());
        let _ = std::fs::remove_dir_all(&dir);
        eprintln!("{}", serde_json::to_string_pretty(&s).unwrap());
        let peak = s["max_felt_force_n_up_to_0_3_m_per_s"].as_f64().unwrap();
        assert!(peak <= 5.0, "{peak} N");
        let engine: f64 = ["reach_engine", "circle_engine"]
            .iter()
            .flat_map(|k| {
                s[k]["max_felt_force_n_by_speed"]
                    .as_array()
                    .unwrap()
                    .clone()
            })
            .map(|p| p["max_felt_force_n"].as_f64().unwrap())
            .fold(0.0, f64::max);
        assert!(engine > 10.0, "{engine} N with the engine's rate");
    }
}
