//! `manikin watch`: live status of a running service from its Diagnostics (rates, step time and
//! lateness percentiles, energy, warnings) and its AvatarState (control points that are
//! infeasible, with the reason, or whose mocap target is held); `--once --json` prints one
//! snapshot and exits.

use std::io::Write;
use std::time::Duration;

use client::{Domain, Reader};
use serde_json::{json, Value};
use shm_types::{clock_mode, point, point_flags, wake_mode, AvatarState, Diagnostics, Percentiles};

#[derive(clap::Args, Debug, Clone)]
pub struct Args {
    /// Instance name (iceoryx2 domain and service-name root) of the service to watch.
    #[arg(long, value_name = "NAME", default_value = "manikin")]
    pub prefix: String,
    /// Print one snapshot and exit.
    #[arg(long)]
    pub once: bool,
    /// Print JSON instead of a status line.
    #[arg(long)]
    pub json: bool,
    /// Refresh interval of the live screen, ms.
    #[arg(long, value_name = "MS", default_value_t = 500)]
    pub interval_ms: u64,
    /// How long to wait for the first Diagnostics, ms.
    #[arg(long, value_name = "MS", default_value_t = 3000)]
    pub timeout_ms: u64,
}

fn pct(p: &Percentiles) -> Value {
    json!({ "p50": p.p50, "p99": p.p99, "p999": p.p999, "max": p.max })
}

/// Diagnostics as the JSON object of `watch --once --json` (keys listed in docs/guide.md, "Output formats").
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

pub fn run(a: Args) -> anyhow::Result<()> {
    let domain = Domain::new(&a.prefix).map_err(|e| super::bad_input(e.to_string()))?;
    client::signal::install_termination_handler();
    let mut reader = Reader::<Diagnostics>::diagnostics(&domain)?;
    // The avatar stream is optional (an older service, or one without it): watch still shows
    // the diagnostics.
    let mut avatars = Reader::<AvatarState>::avatar(&domain).ok();
    let mut avatar = |wait: bool| -> Option<AvatarState> {
        let r = avatars.as_mut()?;
        let got = if wait {
            r.wait_latest(Duration::from_millis(200), Duration::from_millis(5))
        } else {
            r.latest()
        };
        match got {
            Ok(Some(a)) => Some(a),
            _ => r.last().copied(),
        }
    };
    let snapshot = |d: &Diagnostics, a: Option<&AvatarState>| -> Value {
        let mut j = diagnostics_json(d);
        if let (Some(o), Some(a)) = (j.as_object_mut(), a) {
            o.insert("points".into(), points_json(a));
        }
        j
    };
    let poll = Duration::from_millis(5);
    let first = reader.wait_latest(Duration::from_millis(a.timeout_ms), poll)?;
    let Some(mut d) = first else {
        anyhow::bail!(
            "no Diagnostics from a manikin service with --prefix {:?} within {} ms: is `manikin serve --prefix {}` running?",
            a.prefix,
            a.timeout_ms,
            a.prefix
        );
    };
    if a.once {
        let av = avatar(true);
        if a.json {
            println!(
                "{}",
                serde_json::to_string_pretty(&snapshot(&d, av.as_ref()))?
            );
        } else {
            println!("{}", status_line(&d, av.as_ref()));
        }
        return Ok(());
    }
    let mut out = std::io::stdout();
    while !client::signal::termination_requested() {
        let av = avatar(false);
        if a.json {
            writeln!(out, "{}", snapshot(&d, av.as_ref()))?;
        } else {
            write!(out, "\r\x1b[2K{}", status_line(&d, av.as_ref()))?;
        }
        out.flush()?;
        std::thread::sleep(Duration::from_millis(a.interval_ms.max(10)));
        match reader.latest()? {
            Some(n) => d = n,
            None => match reader.wait_latest(Duration::from_millis(a.timeout_ms), poll)? {
                Some(n) => d = n,
                None => {
                    writeln!(out)?;
                    anyhow::bail!(
                        "the service with --prefix {:?} stopped publishing Diagnostics",
                        a.prefix
                    );
                }
            },
        }
    }
    writeln!(out)?;
    Ok(())
}
