//! The service's reports as JSON: a Diagnostics snapshot (`watch --once --json`), the warnings a
//! human should see, the control points of an AvatarState, a one-line status, and `serve`'s
//! summary at exit (keys listed in docs/guide/commands.md, "Output formats").

use engine::step::StepConfig;
use nalgebra::Isometry3;
use serde_json::{json, Value};
use shm_types::{clock_mode, point, point_flags, wake_mode, AvatarState, Diagnostics, Percentiles};

use crate::runloop::RunSummary;

fn pct(p: &Percentiles) -> Value {
    json!({ "p50": p.p50, "p99": p.p99, "p999": p.p999, "max": p.max })
}

/// Diagnostics as the JSON object of `watch --once --json` (keys listed in docs/guide/commands.md, "Output formats").
pub fn diagnostics_json(d: &Diagnostics) -> Value {
    json!({
        "seq": d.seq,
        "timestamp_ns": d.timestamp_ns,
        "clock": if d.clock == clock_mode::DEVICE { "device" } else { "timer" },
        "wake": match d.wake { wake_mode::POLL => "poll", wake_mode::SPIN_WINDOW => "spin-window", wake_mode::HYBRID => "hybrid", _ => "block" },
        "rate_hz": d.rate_hz,
        "tick_rate_hz": d.tick_rate_hz,
        "ticks": d.ticks,
        "step_index": d.step_index,
        "overruns": d.overruns,
        "late_ticks": d.late_ticks,
        "step_time_us": pct(&d.step_time_us),
        "lateness_us": pct(&d.lateness_us),
        "rejected_inputs": d.rejected_inputs,
        "rejected": {
            "nonfinite": d.rejected.nonfinite,
            "count_out_of_range": d.rejected.count_out_of_range,
            "non_unit_quaternion": d.rejected.non_unit_quaternion,
            "sequence_not_increasing": d.rejected.sequence_not_increasing,
            "out_of_range": d.rejected.out_of_range,
        },
        "nonfinite_outputs": d.nonfinite_outputs,
        "device_connected": d.device_connected != 0,
        "mocap_connected": d.mocap_connected != 0,
        "device_seq": d.device_seq,
        "mocap_seq": d.mocap_seq,
        "port_energy_j": d.port_energy_j,
        "priority": {"gamma": d.priority_gamma, "tank_j": d.priority_tank_j, "floor_events": d.priority_floor_events},
        "allocations_since_start": if d.allocations_since_start == u64::MAX { Value::Null } else { d.allocations_since_start.into() },
        "pool_allocations_since_start": if d.pool_allocations_since_start == u64::MAX { Value::Null } else { d.pool_allocations_since_start.into() },
        "pool_exhausted": d.pool_exhausted,
        "pool_high_water_bytes": d.pool_high_water_bytes,
        "dead_nodes_cleaned": d.dead_nodes_cleaned,
        "cpu_share": d.cpu_share,
        "memory_locked": d.memory_locked != 0,
        "realtime_scheduling": d.realtime_scheduling != 0,
    })
}

/// Warnings a human should see, from one snapshot.
pub fn warnings(d: &Diagnostics) -> Vec<String> {
    let mut w = Vec::new();
    if d.rate_hz > 0.0
        && d.clock == clock_mode::TIMER
        && (d.tick_rate_hz - d.rate_hz).abs() > 0.05 * d.rate_hz
    {
        w.push(format!(
            "tick rate {:.0} Hz is off the nominal {:.0} Hz",
            d.tick_rate_hz, d.rate_hz
        ));
    }
    if d.overruns > 0 {
        w.push(format!("{} overruns", d.overruns));
    }
    if d.rejected_inputs > 0 {
        w.push(format!("{} rejected inputs", d.rejected_inputs));
    }
    if d.nonfinite_outputs > 0 {
        w.push(format!("{} non-finite steps", d.nonfinite_outputs));
    }
    if d.device_connected == 0 {
        w.push("no device".into());
    }
    if d.mocap_connected == 0 {
        w.push("no mocap".into());
    }
    if d.allocations_since_start != 0 && d.allocations_since_start != u64::MAX {
        w.push(format!(
            "{} calls to the system allocator in the loop",
            d.allocations_since_start
        ));
    }
    if d.pool_exhausted > 0 {
        w.push(format!(
            "the loop's allocation pool was exhausted {} times (those went to the system allocator)",
            d.pool_exhausted
        ));
    }
    w
}

fn point_name(id: u32) -> String {
    point::NAMES
        .get(id as usize)
        .map_or_else(|| format!("point {id}"), |n| (*n).to_string())
}

/// The control points of an AvatarState as JSON: name, active, infeasibility reason (or null),
/// held mocap target, and the tracking error.
pub fn points_json(a: &AvatarState) -> Value {
    let n = (a.point_count as usize).min(a.points.len());
    Value::Array(
        a.points[..n]
            .iter()
            .map(|p| {
                json!({
                    "point": point_name(p.point),
                    "active": p.flags & point_flags::ACTIVE != 0,
                    "infeasible": point_flags::reason(p.flags),
                    "held": p.flags & point_flags::HELD != 0,
                    "error_m": p.error_m,
                    "error_rad": p.error_rad,
                })
            })
            .collect(),
    )
}

/// Warnings about control points: infeasible ones with their reason, held mocap targets.
pub fn point_warnings(a: &AvatarState) -> Vec<String> {
    let n = (a.point_count as usize).min(a.points.len());
    let mut w = Vec::new();
    for p in &a.points[..n] {
        if let Some(r) = point_flags::reason(p.flags) {
            w.push(format!(
                "{} infeasible ({r}, off by {:.3} m)",
                point_name(p.point),
                p.error_m
            ));
        }
    }
    let held: Vec<String> = a.points[..n]
        .iter()
        .filter(|p| p.flags & point_flags::HELD != 0)
        .map(|p| point_name(p.point))
        .collect();
    if !held.is_empty() {
        w.push(format!("mocap held: {}", held.join(" ")));
    }
    w
}

/// A one-line status.
pub fn status_line(d: &Diagnostics, avatar: Option<&AvatarState>) -> String {
    let mut w = warnings(d);
    if let Some(a) = avatar {
        w.extend(point_warnings(a));
    }
    format!(
        "{:>7.1} Hz  ticks {:>8}  step p50 {:>6.1} p99 {:>6.1} us  late p99 {:>7.1} max {:>7.1} us  energy {:>+8.3} J  cpu {:>4.0}%{}{}",
        d.tick_rate_hz,
        d.ticks,
        d.step_time_us.p50,
        d.step_time_us.p99,
        d.lateness_us.p99,
        d.lateness_us.max,
        d.port_energy_j,
        d.cpu_share * 100.0,
        if w.is_empty() { "" } else { "  ! " },
        w.join(", ")
    )
}

/// The haptic port's part of a Diagnostics, as JSON.
pub fn haptic_json(d: &Diagnostics) -> Value {
    json!({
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

/// The step's settings a run used, for its summary.
pub fn step_settings_json(c: &StepConfig) -> Value {
    json!({
        "gravity": c.gravity.is_some(),
        "balanced": c.balanced,
        "priority": c.priority.as_ref().map(|p| json!({
            "levels": p.levels,
            "tank": p.tank.map(|t| json!({"initial_j": t.initial_j, "floor_j": t.floor_j, "capacity_j": t.capacity_j, "fill_share": t.fill_share})),
        })),
        "joint_damping_rate_per_s": c.joint_damping.rate_per_s,
        "control_points": c.control_points.iter().map(|p| json!({
            "name": p.name,
            "link": p.link,
            "stiffness": p.stiffness.as_slice(),
            "damping": p.coupling_damping.as_slice(),
        })).collect::<Vec<_>>(),
        "constraints": c.constraints.as_ref().map(|k| json!({
            "scene": k.scene.name,
            "joint_limits": k.joint_limits,
            "self_collision": k.collision.self_collision,
            "friction": k.friction,
            "infeasible_error_m": k.infeasible_error_m,
            "infeasible_error_rad": k.infeasible_error_rad,
            "infeasible_after_steps": k.infeasible_after_steps,
        })),
    })
}

/// `serve`'s summary at exit: the last Diagnostics, the step's settings (`step`), the clock's
/// counts, and the haptic port with its calibration and mount.
pub fn summary_json(
    summary: &RunSummary,
    step: &Value,
    calibration: &Isometry3<f64>,
    mount: Option<&engine::haptic::WornMount>,
) -> Value {
    let mut json = diagnostics_json(&summary.diagnostics);
    if let Some(o) = json.as_object_mut() {
        o.insert("step".into(), step.clone());
        o.insert("port_errors".into(), summary.port_errors.into());
        o.insert("keyframes".into(), summary.keyframes.into());
        o.insert("keyframe_errors".into(), summary.keyframe_errors.into());
        let c = &summary.clock;
        o.insert(
            "clock_summary".into(),
            json!({
                "commands": c.commands,
                "steps": c.steps,
                "skipped_steps": c.skipped_steps,
                "reanchors": c.reanchors,
                "lost_ms": c.lost_ms,
                "rate_limited_states": c.rate_limited_states,
                "states_during_sleep": c.states_during_sleep,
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
                engine::haptic::format_calibration(calibration).into(),
            );
            h.insert(
                "device_mount".into(),
                match mount {
                    Some(m) => engine::haptic::format_mount(m).into(),
                    None => Value::Null,
                },
            );
        }
        o.insert("haptic".into(), h);
    }
    json
}
