//! `manikin device-sim`: a simulated exoskeleton driver at its own 1 kHz clock, built on
//! `client::DeviceLink`. The operator's hand follows a scripted reference (reach towards the wall,
//! then small drilling circles) through a mass-spring-damper hand; the device renders the service's
//! force on it. Torques are displayed but not simulated (the orientation follows the reference).
//! At exit it prints a JSON summary: ticks, overruns, watchdog trips, round-trip times.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use client::clock::{monotonic_ns, sleep_then_spin_until_ns};
use client::{CommandSource, DeviceLink, DeviceLinkConfig, Domain, Measurement};
use hdrhistogram::Histogram;
use nalgebra::{Isometry3, Vector3};
use serde_json::json;
use shm_types::Pose;

use super::bad_input;
use super::common::ManikinArgs;

/// `--wait-reply`.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum WaitReply {
    /// Take the newest command at the next period (a real driver's habit).
    None,
    /// After publishing, block on the command event until the answer arrives (measures the round trip).
    Block,
    /// After publishing, busy-poll until the answer arrives (measures the round trip).
    Poll,
}

#[derive(clap::Args, Debug, Clone)]
pub struct Args {
    /// Instance name (iceoryx2 domain and service-name root).
    #[arg(long, value_name = "NAME", default_value = "manikin")]
    pub prefix: String,
    #[command(flatten)]
    pub manikin: ManikinArgs,
    /// Device rate, Hz.
    #[arg(long, value_name = "HZ", default_value_t = 1000.0)]
    pub rate_hz: f64,
    /// Stop after this many seconds (default: until SIGINT/SIGTERM).
    #[arg(long, value_name = "S")]
    pub duration: Option<f64>,
    /// Wait for the reply to each state, to measure the round trip.
    #[arg(long, value_enum, default_value_t = WaitReply::None)]
    pub wait_reply: WaitReply,
    /// Periods without a command before the watchdog renders zero force.
    #[arg(long, value_name = "N", default_value_t = 3)]
    pub watchdog_periods: u32,
    /// Amplitude of the drilling circles, m.
    #[arg(long, value_name = "M", default_value_t = 0.02)]
    pub amplitude_m: f64,
    /// Mass of the operator's hand with the device, kg.
    #[arg(long, value_name = "KG", default_value_t = 1.5)]
    pub hand_mass_kg: f64,
    /// Stiffness with which the operator holds the hand on the reference, N/m.
    #[arg(long, value_name = "N_PER_M", default_value_t = 300.0)]
    pub operator_stiffness: f64,
    /// Also write the JSON summary to this file.
    #[arg(long, value_name = "FILE")]
    pub summary: Option<PathBuf>,
    /// Print nothing but the summary.
    #[arg(long)]
    pub quiet: bool,
}

/// The scripted reference of the operator's hand at time `t` (s) from its start pose: reach 10 cm
/// forward over 2 s, then circles of radius `amp` at 0.5 Hz in the frontal plane.
fn reference(start: &Isometry3<f64>, t: f64, amp: f64) -> (Vector3<f64>, Vector3<f64>) {
    let reach = 0.10;
    let tr = 2.0;
    let s = (t / tr).min(1.0);
    // Smoothstep reach: zero velocity at both ends.
    let (x, dx) = (
        reach * (3.0 * s * s - 2.0 * s * s * s),
        if t < tr {
            reach * 6.0 * s * (1.0 - s) / tr
        } else {
            0.0
        },
    );
    let w = 2.0 * std::f64::consts::PI * 0.5;
    let tc = (t - tr).max(0.0);
    let ramp = (tc / 1.0).min(1.0);
    let (cy, sy) = ((w * tc).cos(), (w * tc).sin());
    let p = start.translation.vector + Vector3::new(x, amp * ramp * sy, amp * ramp * (cy - 1.0));
    let v = Vector3::new(dx, amp * ramp * w * cy, -amp * ramp * w * sy);
    (p, v)
}

fn pct_us(h: &Histogram<u64>) -> serde_json::Value {
    if h.is_empty() {
        return serde_json::Value::Null;
    }
    let us = |q: f64| h.value_at_quantile(q) as f64 / 1000.0;
    json!({ "count": h.len(), "p50": us(0.5), "p99": us(0.99), "p999": us(0.999), "max": h.max() as f64 / 1000.0 })
}

pub fn run(a: Args) -> anyhow::Result<()> {
    if !(a.rate_hz.is_finite() && a.rate_hz > 0.0 && a.rate_hz <= 20_000.0) {
        return Err(bad_input(format!(
            "--rate-hz {} must be in (0, 20000]",
            a.rate_hz
        )));
    }
    if !(a.hand_mass_kg.is_finite() && a.hand_mass_kg > 0.0) {
        return Err(bad_input("--hand-mass-kg must be positive"));
    }
    let points = super::serve::initial_points(&a.manikin)?;
    let start = points
        .iter()
        .find(|(n, _)| n == "right_hand")
        .map(|(_, p)| *p)
        .context("the manikin has no right_hand control point for the exoskeleton")?;
    let domain = Domain::new(&a.prefix).map_err(|e| bad_input(e.to_string()))?;
    client::signal::install_termination_handler();
    let period_ns = (1e9 / a.rate_hz).round() as u64;
    let attach_start = monotonic_ns();
    let mut link = DeviceLink::attach(
        &domain,
        DeviceLinkConfig {
            period_ns,
            watchdog_periods: a.watchdog_periods,
            ..DeviceLinkConfig::default()
        },
    )?;
    if !a.quiet {
        eprintln!(
            "manikin device-sim: attached to --prefix {} at {} Hz",
            a.prefix, a.rate_hz
        );
    }
    let dt = period_ns as f64 * 1e-9;
    let damping = 2.0 * (a.operator_stiffness * a.hand_mass_kg).sqrt(); // critically damped hand
    let mut x = start.translation.vector;
    let mut v = Vector3::zeros();
    let mut rtt = Histogram::<u64>::new_with_bounds(1, 10_000_000_000, 3)?;
    let mut lateness = Histogram::<u64>::new_with_bounds(1, 10_000_000_000, 3)?;
    let (mut ticks, mut overruns, mut replies_missed, mut fresh, mut port_errors) =
        (0u64, 0u64, 0u64, 0u64, 0u64);
    let mut trip_ages: Vec<u64> = Vec::new();
    let mut first_reply_ns: Option<u64> = None;
    let t0 = monotonic_ns();
    let end = a.duration.map(|d| t0 + (d * 1e9) as u64);
    let mut deadline = t0 + period_ns;
    while !client::signal::termination_requested() && end.is_none_or(|e| monotonic_ns() < e) {
        let now = sleep_then_spin_until_ns(deadline, 50_000);
        lateness.saturating_record((now - deadline).max(1));
        let trips_before = link.watchdog_trips();
        let cmd = match link.take_command(now) {
            Ok(c) => c,
            Err(_) => {
                port_errors += 1;
                client::Command {
                    wrench: [0.0; 6],
                    source: CommandSource::None,
                    command: None,
                    age_ns: u64::MAX,
                }
            }
        };
        if link.watchdog_trips() > trips_before {
            trip_ages.push(link.last_trip_age_ns());
        }
        if cmd.source == CommandSource::Fresh {
            fresh += 1;
            if first_reply_ns.is_none()
                && cmd
                    .command
                    .is_some_and(|c| c.device_session == link.session())
            {
                first_reply_ns = Some(now - attach_start);
            }
        }
        // Operator hand: m a = k (x_ref - x) + b (v_ref - v) + F_device (semi-implicit Euler).
        let t = (now - t0) as f64 * 1e-9;
        let (xr, vr) = reference(&start, t, a.amplitude_m);
        let f = Vector3::new(cmd.wrench[0], cmd.wrench[1], cmd.wrench[2]);
        let acc = (a.operator_stiffness * (xr - x) + damping * (vr - v) + f) / a.hand_mass_kg;
        v += acc * dt;
        x += v * dt;
        let q = start.rotation.coords;
        let m = Measurement {
            timestamp_ns: now,
            pose: Pose {
                position_m: [x.x, x.y, x.z],
                rotation_xyzw: [q[0], q[1], q[2], q[3]],
            },
            twist: [v.x, v.y, v.z, 0.0, 0.0, 0.0],
            applied_wrench: cmd.wrench,
        };
        match link.publish(&m, &cmd) {
            Ok(seq) => {
                if a.wait_reply != WaitReply::None {
                    let budget = Duration::from_nanos(period_ns * 9 / 10);
                    match link.wait_reply(seq, budget, a.wait_reply == WaitReply::Poll) {
                        Ok(Some(_)) => {
                            rtt.saturating_record(monotonic_ns().saturating_sub(now).max(1));
                        }
                        Ok(None) => replies_missed += 1,
                        Err(_) => port_errors += 1,
                    }
                }
            }
            Err(_) => port_errors += 1,
        }
        link.housekeeping(monotonic_ns());
        ticks += 1;
        let done = monotonic_ns();
        let mut next = deadline + period_ns;
        if done > next {
            let missed = (done - next) / period_ns + 1;
            overruns += missed;
            next += missed * period_ns;
        }
        deadline = next;
    }
    let rejected = link.rejected();
    let summary = json!({
        "ticks": ticks,
        "attach_to_first_reply_ms": first_reply_ns.map(|n| n as f64 * 1e-6),
        "overruns": overruns,
        "fresh_commands": fresh,
        "watchdog_trips": link.watchdog_trips(),
        "watchdog_trip_ages_ns": trip_ages,
        "period_ns": period_ns,
        "rejected_commands": rejected.total(),
        "port_errors": port_errors,
        "dead_nodes_cleaned": link.dead_nodes_cleaned(),
        "wait_reply": format!("{:?}", a.wait_reply).to_lowercase(),
        "round_trip_us": pct_us(&rtt),
        "replies_missed": replies_missed,
        "lateness_us": pct_us(&lateness),
    });
    drop(link);
    let text = serde_json::to_string_pretty(&summary)?;
    if let Some(path) = &a.summary {
        std::fs::write(path, &text)
            .with_context(|| format!("writing the summary {}", path.display()))?;
    }
    println!("{text}");
    Ok(())
}
