//! `manikin device-sim`: a simulated exoskeleton driver at its own clock (`--rate-hz`, 1 kHz by
//! default, up to 20 kHz), built on
//! `client::DeviceLink` and `client::exo_sim`. The operator's hand (mass, arm stiffness and
//! damping) follows an intent trajectory (reach by `--reach` from the manikin's right hand, by
//! default 15 cm down, then push there, optionally tracing circles; `--waypoint` adds an approach
//! before the reach, e.g. over a table's edge before reaching down through its top); the device
//! works in its own frame, the service's `--calibration` mapping it to the world; it renders the
//! service's wrench on it through a configurable communication delay and sample-and-hold, so the
//! coupling can be made active on purpose. Torques are displayed but not simulated (the
//! orientation stays at the start). At exit it prints a JSON summary: ticks, overruns, the longest
//! interval between two periods' starts, watchdog trips, round-trip times, the felt force, and the port energy and passivity activity the
//! service reported in its commands; `--log FILE` writes every period as CSV.

mod books;

use books::*;

use std::io::Write;
use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use client::clock::{monotonic_ns, sleep_then_spin_until_ns};
use client::exo_sim::{ExoSim, ExoSimConfig, Intent};
use client::{CommandSource, DeviceLink, DeviceLinkConfig, Domain, Measurement};
use hdrhistogram::Histogram;
use nalgebra::Vector3;
use serde_json::json;
use shm_types::{command_flags, Pose, WrenchCommand};

use super::bad_input;
use crate::common::{CalibrationArgs, ManikinArgs};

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
    /// Device rate, Hz (the operator's simulation runs at it; the service answers each state).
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
    /// The operator's reach from the start (the manikin's right hand), m, as `X,Y,Z` in the device
    /// frame; reaching through a surface pushes on it with the arm's stiffness times the depth.
    #[arg(
        long,
        value_name = "X,Y,Z",
        default_value = "0,0,-0.15",
        allow_hyphen_values = true
    )]
    pub reach: String,
    /// Duration of the reach, s.
    #[arg(long, value_name = "S", default_value_t = 2.0)]
    pub reach_s: f64,
    /// A waypoint of an approach before the reach, `X,Y,Z` from the start in the device frame
    /// (repeat for several, visited in order, each leg taking --waypoint-s); the reach then goes
    /// from the last waypoint to --reach. For instance: lift the hand over a table's edge, move
    /// over the table, then reach down through its top to push on it.
    #[arg(long, value_name = "X,Y,Z", allow_hyphen_values = true)]
    pub waypoint: Vec<String>,
    /// Duration of each leg of the approach, s.
    #[arg(long, value_name = "S", default_value_t = 1.0)]
    pub waypoint_s: f64,
    #[command(flatten)]
    pub calibration: CalibrationArgs,
    /// Radius of circles traced after the reach, m (0: hold still and push).
    #[arg(long, value_name = "M", default_value_t = 0.0)]
    pub amplitude_m: f64,
    /// Mass of the operator's hand with the device, kg.
    #[arg(long, value_name = "KG", default_value_t = 1.5)]
    pub hand_mass_kg: f64,
    /// Stiffness of the operator's arm towards the intent, N/m.
    #[arg(long, value_name = "N_PER_M", default_value_t = 300.0)]
    pub operator_stiffness: f64,
    /// Damping of the operator's arm, N·s/m (default: critical, `2 sqrt(k m)`).
    #[arg(long, value_name = "NS_PER_M")]
    pub operator_damping: Option<f64>,
    /// Communication delay of the command path, ms (whole device periods).
    #[arg(long, value_name = "MS", default_value_t = 0.0)]
    pub delay_ms: f64,
    /// The device updates the rendered wrench once every N periods (sample-and-hold).
    #[arg(long, value_name = "N", default_value_t = 1)]
    pub hold_periods: usize,
    /// Write every period as CSV (t_s, position, felt force, port energy, alpha, flags, and the
    /// seq of the newest mocap frame the command's service had).
    #[arg(long, value_name = "FILE")]
    pub log: Option<PathBuf>,
    /// Also write the JSON summary to this file.
    #[arg(long, value_name = "FILE")]
    pub summary: Option<PathBuf>,
    /// The operator's wrist yields: the device reports the orientation of the manikin's hand (from
    /// the last command, in the device frame) instead of holding the start's, so the hand's
    /// rotational coupling exerts no torque and the hand turns with the forearm. Without it the
    /// hand is held upright, which the wrist's range allows only for small elbow flexion.
    #[arg(long)]
    pub free_wrist: bool,
    /// The device is worn on the operator's body, its base strapped to the tracked point
    /// SEGMENT (give `serve --device-mount` the same text): the operator's shoulder is carried
    /// by that segment of the MocapFrame stream, the hand's path (--reach, --waypoint, circles,
    /// holds) is relative to it, and the device reports the end effector in its moving base frame,
    /// as a portable exoskeleton does.
    #[arg(
        long,
        value_name = "SEGMENT[:X,Y,Z,QW,QX,QY,QZ]",
        allow_hyphen_values = true
    )]
    pub worn: Option<String>,
    /// A grounded device whose operator's shoulder is carried by the tracked point SEGMENT: a
    /// person whose hand follows their body while the device stays put (it reports in its fixed
    /// frame, --calibration).
    #[arg(long, value_name = "SEGMENT", conflicts_with = "worn")]
    pub ride: Option<String>,
    /// The summary's `window` (felt force RMS, p99 and peak, passivity, flags) begins this long
    /// after the start, s (leave out the engage and a mocap's attach).
    #[arg(long, value_name = "S", default_value_t = 1.0)]
    pub window_from_s: f64,
    /// Print nothing but the summary.
    #[arg(long)]
    pub quiet: bool,
}

fn parse_xyz(text: &str) -> Option<Vector3<f64>> {
    let v: Vec<f64> = text
        .split(',')
        .map(|x| x.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .ok()?;
    (v.len() == 3 && v.iter().all(|x| x.is_finite())).then(|| Vector3::new(v[0], v[1], v[2]))
}

fn pct_us(h: &Histogram<u64>) -> serde_json::Value {
    if h.is_empty() {
        return serde_json::Value::Null;
    }
    let us = |q: f64| h.value_at_quantile(q) as f64 / 1000.0;
    json!({ "count": h.len(), "p50": us(0.5), "p99": us(0.99), "p999": us(0.999), "max": h.max() as f64 / 1000.0 })
}

/// The flags' values that no parser checks: returns the `--reach` offset, the delay in periods and
/// the waypoints.
fn checked(a: &Args) -> anyhow::Result<(Vector3<f64>, usize, Vec<Vector3<f64>>)> {
    if !(a.rate_hz.is_finite() && a.rate_hz > 0.0 && a.rate_hz <= 20_000.0) {
        return Err(bad_input(format!(
            "--rate-hz {} must be in (0, 20000]",
            a.rate_hz
        )));
    }
    if !(a.hand_mass_kg.is_finite() && a.hand_mass_kg > 0.0) {
        return Err(bad_input("--hand-mass-kg must be positive"));
    }
    let reach = parse_xyz(&a.reach).ok_or_else(|| {
        bad_input(format!(
            "--reach {:?}: expected three numbers X,Y,Z",
            a.reach
        ))
    })?;
    let ok = |x: f64| x.is_finite() && x >= 0.0;
    if !(ok(a.reach_s) && ok(a.amplitude_m) && ok(a.operator_stiffness) && ok(a.delay_ms)) {
        return Err(bad_input(
            "--reach-s, --amplitude-m, --operator-stiffness and --delay-ms must be finite and non-negative",
        ));
    }
    if a.operator_damping.is_some_and(|b| !ok(b)) {
        return Err(bad_input(
            "--operator-damping must be finite and non-negative",
        ));
    }
    let delay_periods = (a.delay_ms * 1e-3 * a.rate_hz).round() as usize;
    if delay_periods > client::exo_sim::MAX_DELAY_PERIODS || a.hold_periods == 0 {
        return Err(bad_input(format!(
            "--delay-ms must be at most {} periods and --hold-periods at least 1",
            client::exo_sim::MAX_DELAY_PERIODS
        )));
    }
    let mut waypoints = Vec::with_capacity(a.waypoint.len());
    for w in &a.waypoint {
        waypoints.push(
            parse_xyz(w).ok_or_else(|| {
                bad_input(format!("--waypoint {w:?}: expected three numbers X,Y,Z"))
            })?,
        );
    }
    if waypoints.len() > client::exo_sim::MAX_WAYPOINTS
        || !(a.waypoint_s.is_finite() && a.waypoint_s > 0.0)
    {
        return Err(bad_input(format!(
            "at most {} --waypoint, and --waypoint-s must be positive",
            client::exo_sim::MAX_WAYPOINTS
        )));
    }
    Ok((reach, delay_periods, waypoints))
}

// Long (CONTRIBUTING.md 17): one loop over the device's periods with a dozen accumulators; it
// shortens once the rest of its books move into a struct, as `books` began.
pub fn run(a: Args) -> anyhow::Result<()> {
    let (reach, delay_periods, waypoints) = checked(&a)?;
    let calibration = a.calibration.pose()?;
    let worn = a
        .worn
        .as_deref()
        .map(|m| crate::common::mount_arg("--worn", m))
        .transpose()?;
    let ride = a
        .ride
        .as_deref()
        .map(|m| crate::common::mount_arg("--ride", m))
        .transpose()?;
    let points = a.manikin.initial_points()?;
    let pose_of = |id: u32| {
        let name = shm_types::point::name_of(id).unwrap_or("?");
        points
            .iter()
            .find(|(n, _)| n == name)
            .map(|(_, p)| *p)
            .with_context(|| format!("the manikin has no {name} control point"))
    };
    let hand = pose_of(shm_types::point::RIGHT_HAND)
        .context("the exoskeleton is worn on the right hand")?;
    // The device frame at the start: the calibration, or the worn mount on its segment as the
    // manikin starts.
    let device0 = match &worn {
        Some(m) => pose_of(m.segment)? * m.offset,
        None => calibration,
    };
    // The device frame: T_d = T_wd⁻¹ · T_hand.
    let start = device0.inverse() * hand;
    let domain = Domain::new(&a.prefix).map_err(|e| bad_input(e.to_string()))?;
    let mut carrier = match worn.or(ride) {
        Some(m) => {
            let seg0 = pose_of(m.segment)?;
            Some(Carrier {
                reader: client::Reader::attach_buffered(
                    &domain,
                    shm_types::topology::MOCAP_FRAME,
                    "manikin-device-sim-mocap",
                    64,
                )?,
                targets: engine::mocap_targets::MocapTargets::new(
                    engine::mocap_targets::MocapTiming::default(),
                ),
                segment: m.segment,
                start: seg0,
                offset: if worn.is_some() {
                    m.offset
                } else {
                    seg0.inverse() * calibration
                },
                worn: worn.is_some(),
                frames: 0,
            })
        }
        None => None,
    };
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
    let s0 = start.translation.vector;
    let via: Vec<Vector3<f64>> = waypoints.iter().map(|w| s0 + w).collect();
    let approach = client::exo_sim::Approach::through(s0, &via, a.waypoint_s)
        .context("the approach's waypoints")?;
    let last = via.last().copied().unwrap_or(s0);
    let mut sim = ExoSim::with_approach(
        ExoSimConfig {
            period_s: dt,
            mass_kg: a.hand_mass_kg,
            arm_stiffness: a.operator_stiffness,
            arm_damping: a
                .operator_damping
                .unwrap_or(2.0 * (a.operator_stiffness * a.hand_mass_kg).sqrt()),
            delay_periods,
            hold_periods: a.hold_periods,
        },
        approach,
        Intent {
            start: last,
            reach: s0 + reach - last,
            reach_s: a.reach_s,
            circle_m: a.amplitude_m,
            circle_hz: 0.5,
        },
    );
    let mut log = match &a.log {
        Some(p) => {
            let f = std::fs::File::create(p)
                .with_context(|| format!("creating the log {}", p.display()))?;
            let mut w = std::io::BufWriter::new(f);
            writeln!(
                w,
                "t_s,x_m,y_m,z_m,intent_z_m,felt_fx_n,felt_fy_n,felt_fz_n,port_energy_j,alpha,command_flags,mocap_seq"
            )?;
            Some(w)
        }
        None => None,
    };
    if let Some(c) = carrier.as_mut() {
        let f = c.frame(monotonic_ns());
        sim.carry_to(&f);
    }
    let mut felt = Felt::default();
    let mut last_start_carried: Option<u64> = None;
    if !(a.window_from_s.is_finite() && a.window_from_s >= 0.0) {
        return Err(bad_input(
            "--window-from-s must be a non-negative number of seconds",
        ));
    }
    let mut window = Window {
        from_s: a.window_from_s,
        forces: Histogram::<u64>::new_with_bounds(1, 1_000_000_000, 3)?,
        n: 0,
        sum2: 0.0,
        max_n: 0.0,
        late: 0,
        saturated: 0,
        passivity: 0,
        conflict: 0,
        mount_untracked: 0,
        min_energy_j: 0.0,
    };
    let mut answers = Answers::default();
    let mut stamps = vec![(0u64, 0u64); STAMP_RING];
    let mut newest_seq = 0u64;
    let mut orientation = start.rotation;
    let mut x_end = start.translation.vector;
    let mut rtt = Histogram::<u64>::new_with_bounds(1, 10_000_000_000, 3)?;
    let mut lateness = Histogram::<u64>::new_with_bounds(1, 10_000_000_000, 3)?;
    let (mut ticks, mut overruns, mut replies_missed, mut fresh, mut port_errors) =
        (0u64, 0u64, 0u64, 0u64, 0u64);
    let mut trip_ages: Vec<u64> = Vec::new();
    let mut first_reply_ns: Option<u64> = None;
    // The longest interval between the starts of two consecutive periods (its own clock).
    let (mut last_start, mut max_interval_ns): (Option<u64>, u64) = (None, 0);
    let t0 = monotonic_ns();
    let end = a.duration.map(|d| t0 + (d * 1e9) as u64);
    let mut deadline = t0 + period_ns;
    while !client::signal::termination_requested() && end.is_none_or(|e| monotonic_ns() < e) {
        let now = sleep_then_spin_until_ns(deadline, 50_000);
        lateness.saturating_record((now - deadline).max(1));
        if let Some(p) = last_start {
            max_interval_ns = max_interval_ns.max(now - p);
        }
        last_start = Some(now);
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
            if let Some(c) = cmd
                .command
                .as_ref()
                .filter(|c| c.device_session == link.session() && c.device_seq > 0)
            {
                answers.record(c, newest_seq, &stamps);
            }
            if first_reply_ns.is_none()
                && cmd
                    .command
                    .is_some_and(|c| c.device_session == link.session())
            {
                first_reply_ns = Some(now - attach_start);
            }
        }
        // The operator's hand under the rendered wrench (through the delay line and the hold).
        let (sample, device_frame) = match carrier.as_mut() {
            None => (sim.step(&cmd.wrench), None),
            Some(c) => {
                let cf = c.frame(now);
                // The device's frame: the carrier's when worn, the calibration when grounded.
                let df = if c.worn {
                    cf
                } else {
                    engine::haptic::DeviceFrame::grounded(calibration)
                };
                let world: [f64; 6] = df
                    .wrench_to_world(&engine::math::Vec6::from_column_slice(&cmd.wrench))
                    .into();
                // The body moved for as long as this period really lasted.
                let dt_s = last_start_carried.map_or(dt, |p: u64| {
                    (now.saturating_sub(p) as f64 * 1e-9).clamp(0.25 * dt, 20.0 * dt)
                });
                last_start_carried = Some(now);
                let mut s = sim.step_carried(&world, Some(&cf), dt_s);
                s.applied_wrench = df
                    .wrench_to_device(&engine::math::Vec6::from_column_slice(&s.applied_wrench))
                    .into();
                (s, Some(df))
            }
        };
        // The end effector as the device measures it: in its frame (relative to its base).
        let (x, v) = match &device_frame {
            None => (sample.position, sample.velocity),
            Some(df) => df.to_device(&sample.position, &sample.velocity),
        };
        x_end = x;
        felt.record(&sample.applied_wrench, cmd.command.as_ref());
        {
            let f = &sample.applied_wrench;
            let force = (f[0] * f[0] + f[1] * f[1] + f[2] * f[2]).sqrt();
            let c = cmd
                .command
                .as_ref()
                .filter(|c| c.device_session == link.session());
            // Late: no command to render (none yet, watchdog, safe stop), a held one older than
            // two periods (a service on its own 1 kHz timer beside this 1 kHz clock leaves a
            // period without a fresh command now and then, and the last one is rendered again:
            // not a stall), one answering a state three or more periods old (such a service
            // answers the state of this period or the last, and a held command is one period
            // older), or one flagged stale.
            let held_long = cmd.source == CommandSource::Held && cmd.age_ns > 2 * period_ns;
            let late = !matches!(cmd.source, CommandSource::Fresh | CommandSource::Held)
                || held_long
                || c.is_none_or(|c| {
                    c.device_seq + 2 < newest_seq || c.flags & command_flags::DEVICE_STALE != 0
                });
            window.record(sim.time_s(), force, c, late);
        }
        if let Some(w) = log.as_mut() {
            let c = cmd.command.unwrap_or_default();
            let f = sample.applied_wrench;
            writeln!(
                w,
                "{:.4},{:.6},{:.6},{:.6},{:.6},{:.4},{:.4},{:.4},{:.6e},{:.3},{},{}",
                sim.time_s(),
                x.x,
                x.y,
                x.z,
                sample.intent.z,
                f[0],
                f[1],
                f[2],
                c.port_energy_j,
                c.passivity_alpha,
                c.flags,
                c.mocap_seq
            )?;
        }
        if a.free_wrist {
            if let Some(c) = cmd.command.as_ref() {
                let [x, y, z, w] = c.hand_pose.rotation_xyzw;
                let q = nalgebra::Quaternion::new(w, x, y, z);
                if q.coords.iter().all(|v| v.is_finite()) && q.norm() > 0.5 {
                    let r = device_frame.map_or(calibration.rotation, |f| f.pose.rotation);
                    orientation = r.inverse() * nalgebra::UnitQuaternion::new_normalize(q);
                }
            }
        }
        let q = orientation.coords;
        let m = Measurement {
            timestamp_ns: now,
            pose: Pose {
                position_m: [x.x, x.y, x.z],
                rotation_xyzw: [q[0], q[1], q[2], q[3]],
            },
            twist: [v.x, v.y, v.z, 0.0, 0.0, 0.0],
            applied_wrench: sample.applied_wrench,
        };
        match link.publish(&m, &cmd) {
            Ok(seq) => {
                newest_seq = seq;
                stamps[seq as usize % STAMP_RING] = (seq, now);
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
        "max_period_interval_ns": max_interval_ns,
        "rejected_commands": rejected.total(),
        "port_errors": port_errors,
        "dead_nodes_cleaned": link.dead_nodes_cleaned(),
        "wait_reply": format!("{:?}", a.wait_reply).to_lowercase(),
        "round_trip_us": pct_us(&rtt),
        "answers": answers.json(),
        "replies_missed": replies_missed,
        "lateness_us": pct_us(&lateness),
        "operator": {
            "reach_m": [reach.x, reach.y, reach.z],
            "waypoints_m": waypoints.iter().map(|w| [w.x, w.y, w.z]).collect::<Vec<_>>(),
            "calibration": engine::haptic::format_calibration(&calibration),
            "delay_periods": delay_periods,
            "hold_periods": a.hold_periods,
            "max_felt_force_n": felt.max_force_n,
            "final_felt_force_n": felt.last_force_n,
            "final_position_m": [x_end.x, x_end.y, x_end.z],
        },
        "window": window.json(),
        "carrier": carrier.as_ref().map(|c| json!({
            "segment": shm_types::point::name_of(c.segment),
            "worn": c.worn,
            "mocap_frames": c.frames,
        })),
        "port": {
            "commands": felt.commands,
            "min_port_energy_j": felt.min_energy_j,
            "final_port_energy_j": felt.last_energy_j,
            "passivity_active_commands": felt.passivity_commands,
            "max_alpha": felt.max_alpha,
            "saturated_commands": felt.saturated,
            "rate_limited_commands": felt.rate_limited,
            "zero_force_fault_commands": felt.faults,
            "stale_commands": felt.stale,
            "non_stale_fault_commands": felt.other_faults,
        },
    });
    drop(link);
    if let Some(mut w) = log {
        w.flush()?;
    }
    let text = serde_json::to_string_pretty(&summary)?;
    if let Some(path) = &a.summary {
        std::fs::write(path, &text)
            .with_context(|| format!("writing the summary {}", path.display()))?;
    }
    println!("{text}");
    Ok(())
}
