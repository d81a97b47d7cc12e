//! The replay of `manikin replay --mcap FILE`: a recording's inputs fed back through the service's own tick
//! (`service::tick::Tick`), tick by tick, and every recorded WrenchCommand and AvatarState
//! compared bit for bit (`f64::to_bits`) with what the replay makes.
//!
//! Each recorded command carries its tick's copperlist (`shm_types::TickInputs`): the tick's
//! `now`, the driving clock's time, the step limit, and the session and seq of the DeviceState
//! and MocapFrame handed in. With the service's initial state (rebuilt from the configuration the
//! service published and the recording stores, with its attached files, by the same
//! `ServiceConfig::build` as `serve`) each tick is then a pure function of the
//! recording. What it cannot reproduce is said as such, not as a mismatch: a recording that
//! starts mid-session (the service's first command is not in it), or an input or command the
//! recorder lost.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use serde::Serialize;
use service::config::ServiceConfig;
use service::tick::{Tick, MIN_DEVICE_PERIOD_NS};
use shm_types::{
    command_flags, tick_input_flags, AvatarState, DeviceState, MocapFrame, Pose, WrenchCommand,
};

use crate::layout::{self as recording, Recording, Service};
use crate::refused as bad_input;

/// The first difference between a recorded sample and the replayed one.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct Difference {
    /// `WrenchCommand` or `AvatarState`.
    pub message: &'static str,
    /// The tick: the recorded command's seq.
    pub tick: u64,
    /// The message's seq.
    pub seq: u64,
    /// The field, e.g. `points[3].wrench[2]`.
    pub field: String,
    /// The recorded value's bits (f64 as `to_bits`), and the value.
    pub recorded_bits: u64,
    /// The replayed value's bits.
    pub replayed_bits: u64,
    /// The values as text (floats as floats).
    pub recorded: String,
    /// The replayed value as text.
    pub replayed: String,
}

/// What `replay --mcap` reports.
#[derive(Clone, Debug, Serialize)]
pub struct McapReplayReport {
    /// The recording.
    pub file: String,
    /// `identical`, `different`, or `not_replayable` (see `reason`).
    pub verdict: &'static str,
    /// Why the recording cannot be replayed (mid-session, lost samples), if so.
    pub reason: Option<String>,
    /// The service session replayed.
    pub session: u64,
    /// Ticks replayed (commands made).
    pub ticks: u64,
    /// Commands compared bit for bit.
    pub commands_compared: u64,
    /// AvatarStates compared bit for bit.
    pub avatars_compared: u64,
    /// AvatarStates the replay made that the recording does not hold (the recorder lost them).
    pub avatars_missing: u64,
    /// The first difference, if any.
    pub first_difference: Option<Difference>,
    /// Samples in the recording, by channel.
    pub samples: std::collections::BTreeMap<&'static str, u64>,
    /// Seconds of the recording's ticks (first to last command's `now`).
    pub recorded_s: f64,
    /// Seconds the replay took (reading the file aside).
    pub replay_s: f64,
    /// Notes on what was assumed.
    pub notes: Vec<String>,
}

type Fields = Vec<(String, u64, String)>;

fn f(out: &mut Fields, name: impl Into<String>, x: f64) {
    out.push((name.into(), x.to_bits(), format!("{x:e}")));
}
fn u(out: &mut Fields, name: impl Into<String>, x: u64) {
    out.push((name.into(), x, x.to_string()));
}
fn fs(out: &mut Fields, name: &str, xs: &[f64]) {
    for (i, x) in xs.iter().enumerate() {
        f(out, format!("{name}[{i}]"), *x);
    }
}
fn pose(out: &mut Fields, name: &str, p: &Pose) {
    fs(out, &format!("{name}.position_m"), &p.position_m);
    fs(out, &format!("{name}.rotation_xyzw"), &p.rotation_xyzw);
}

/// A command's fields but `timestamp_ns` (the shell's publishing time, not the tick's output).
fn command_fields(c: &WrenchCommand) -> Fields {
    let mut o = Vec::new();
    u(&mut o, "seq", c.seq);
    u(&mut o, "session", c.session);
    u(&mut o, "device_seq", c.device_seq);
    u(&mut o, "device_session", c.device_session);
    u(&mut o, "mocap_seq", c.mocap_seq);
    u(&mut o, "step_index", c.step_index);
    fs(&mut o, "wrench", &c.wrench);
    pose(&mut o, "hand_pose", &c.hand_pose);
    f(&mut o, "port_energy_j", c.port_energy_j);
    f(&mut o, "passivity_alpha", c.passivity_alpha);
    u(&mut o, "flags", u64::from(c.flags));
    u(&mut o, "reserved", u64::from(c.reserved));
    let i = &c.inputs;
    u(&mut o, "inputs.now_ns", i.now_ns);
    u(&mut o, "inputs.clock_ns", i.clock_ns);
    u(&mut o, "inputs.device_session", i.device_session);
    u(&mut o, "inputs.device_seq", i.device_seq);
    u(&mut o, "inputs.mocap_session", i.mocap_session);
    u(&mut o, "inputs.mocap_seq", i.mocap_seq);
    u(&mut o, "inputs.max_steps", u64::from(i.max_steps));
    u(&mut o, "inputs.flags", u64::from(i.flags));
    o
}

/// An AvatarState's fields (valid entries of its arrays).
fn avatar_fields(a: &AvatarState) -> Fields {
    let mut o = Vec::new();
    u(&mut o, "seq", a.seq);
    u(&mut o, "timestamp_ns", a.timestamp_ns);
    u(&mut o, "session", a.session);
    u(&mut o, "step_index", a.step_index);
    u(&mut o, "device_seq", a.device_seq);
    u(&mut o, "mocap_seq", a.mocap_seq);
    u(&mut o, "flags", u64::from(a.flags));
    u(&mut o, "point_count", u64::from(a.point_count));
    u(&mut o, "link_count", u64::from(a.link_count));
    u(&mut o, "reserved", u64::from(a.reserved));
    for (i, p) in a.points.iter().enumerate() {
        let n = |s: &str| format!("points[{i}].{s}");
        u(&mut o, n("point"), u64::from(p.point));
        u(&mut o, n("flags"), u64::from(p.flags));
        pose(&mut o, &n("pose"), &p.pose);
        fs(&mut o, &n("twist"), &p.twist);
        fs(&mut o, &n("wrench"), &p.wrench);
        f(&mut o, n("error_m"), p.error_m);
        f(&mut o, n("error_rad"), p.error_rad);
        f(&mut o, n("power_w"), p.power_w);
        f(&mut o, n("energy_j"), p.energy_j);
    }
    for (i, l) in a
        .links
        .iter()
        .take((a.link_count as usize).min(a.links.len()))
        .enumerate()
    {
        pose(&mut o, &format!("links[{i}]"), l);
    }
    o
}

fn first_difference(
    message: &'static str,
    tick: u64,
    seq: u64,
    recorded: Fields,
    replayed: Fields,
) -> Option<Difference> {
    if recorded.len() != replayed.len() {
        return Some(Difference {
            message,
            tick,
            seq,
            field: "(number of valid entries)".to_string(),
            recorded_bits: recorded.len() as u64,
            replayed_bits: replayed.len() as u64,
            recorded: recorded.len().to_string(),
            replayed: replayed.len().to_string(),
        });
    }
    recorded
        .into_iter()
        .zip(replayed)
        .find(|(r, p)| r.1 != p.1)
        .map(|(r, p)| Difference {
            message,
            tick,
            seq,
            field: r.0,
            recorded_bits: r.1,
            replayed_bits: p.1,
            recorded: r.2,
            replayed: p.2,
        })
}

/// The service's configuration the recording stores, with the attached files written to `dir`
/// and named instead of the paths the service read (so the replay does not depend on files that
/// may have changed since).
fn recorded_config(rec: &Recording, dir: &Path) -> anyhow::Result<ServiceConfig> {
    let meta = rec.metadata(recording::METADATA_NAME)?.ok_or_else(|| {
        bad_input(format!(
            "{}: no {:?} metadata: not a recording of `manikin record`",
            rec.path,
            recording::METADATA_NAME
        ))
    })?;
    let text = meta.get("config").ok_or_else(|| {
        bad_input(format!(
            "{}: no service configuration in the recording (no service ran while it recorded, \
             or an older recorder made it)",
            rec.path
        ))
    })?;
    let mut c =
        ServiceConfig::from_json(&format!("{}: the recorded configuration", rec.path), text)?;
    let attachments = rec.attachments()?;
    let put = |name: &str| -> anyhow::Result<Option<PathBuf>> {
        let Some((_, data)) = attachments.iter().find(|(n, _)| n == name) else {
            return Ok(None);
        };
        std::fs::create_dir_all(dir)?;
        let p = dir.join(name);
        std::fs::write(&p, data)?;
        Ok(Some(p))
    };
    let missing = |what: &str| {
        bad_input(format!(
            "{}: the configuration names a {what} file but the recording has no attachment of it",
            rec.path
        ))
    };
    if c.manikin.urdf.is_some() {
        c.manikin.urdf = Some(put("model.urdf")?.ok_or_else(|| missing("URDF"))?);
    }
    if c.scene.is_some() {
        c.scene = Some(put("scene.toml")?.ok_or_else(|| missing("scene"))?);
    }
    Ok(c)
}

/// Replays `path`; the report says whether every recorded output was reproduced.
pub fn replay(path: &Path) -> anyhow::Result<McapReplayReport> {
    let rec = Recording::open(path)?;
    let notes = Vec::new();
    let dir = std::env::temp_dir().join(format!("manikin-replay-{}", std::process::id()));
    let configured = recorded_config(&rec, &dir).and_then(|c| Ok(c.build()?));
    let _ = std::fs::remove_dir_all(&dir);
    let configured = configured?;
    let samples = rec.raw_samples()?;

    let mut devices: HashMap<(u64, u64), DeviceState> = HashMap::new();
    let mut mocap: HashMap<(u64, u64), MocapFrame> = HashMap::new();
    let mut commands: Vec<WrenchCommand> = Vec::new();
    let mut avatars: Vec<(u64, u64, usize)> = Vec::new();
    let mut counts = std::collections::BTreeMap::new();
    for (i, s) in samples.iter().enumerate() {
        *counts.entry(s.service.name()).or_insert(0u64) += 1;
        match s.service {
            Service::Device => {
                let d: DeviceState = rec.decode(s, i)?;
                devices.insert((d.session, d.seq), d);
            }
            Service::Mocap => {
                let m: MocapFrame = rec.decode(s, i)?;
                mocap.insert((m.session, m.seq), m);
            }
            Service::Command => commands.push(rec.decode(s, i)?),
            Service::Avatar => {
                let a: AvatarState = rec.decode(s, i)?;
                avatars.push((a.session, a.seq, i));
            }
            Service::Diagnostics => {}
        }
    }
    let mut report = McapReplayReport {
        file: rec.path.clone(),
        verdict: "not_replayable",
        reason: None,
        session: 0,
        ticks: 0,
        commands_compared: 0,
        avatars_compared: 0,
        avatars_missing: 0,
        first_difference: None,
        samples: counts,
        recorded_s: 0.0,
        replay_s: 0.0,
        notes,
    };
    let Some(first) = commands.first().copied() else {
        report.reason = Some("the recording holds no WrenchCommand: no tick to replay".into());
        return Ok(report);
    };
    let session = first.session;
    report.session = session;
    let sessions = {
        let mut s: Vec<u64> = commands.iter().map(|c| c.session).collect();
        s.dedup();
        s.len()
    };
    if sessions > 1 {
        report.notes.push(format!(
            "the recording holds {sessions} service sessions; the first ({session}) is replayed"
        ));
    }
    commands.retain(|c| c.session == session);
    commands.sort_by_key(|c| c.seq);
    avatars.retain(|a| a.0 == session);
    avatars.sort_by_key(|a| a.1);
    if first.seq != 1 {
        report.reason = Some(format!(
            "recorded mid-session: the first command of service session {session} in the file is \
             seq {} (the replay starts from the service's initial state, so it needs the session \
             from seq 1: start `manikin record` before `manikin serve`). Nothing of this \
             recording is reproducible tick by tick: the manikin's state when it starts is not \
             in it",
            first.seq
        ));
        return Ok(report);
    }
    let timing = engine::mocap_targets::MocapTiming {
        timeout_ns: configured.run.mocap_timeout.as_nanos() as u64,
        fade_ns: configured.run.mocap_fade.as_nanos() as u64,
    };
    let mut tick = Tick::new(
        configured.controller,
        configured.run.haptic,
        timing,
        session,
    )?;
    if configured.run.clock == service::runloop::ClockMode::Device {
        tick.set_clock_reanchor_ns(
            configured
                .run
                .haptic
                .guard
                .stale_ns
                .max(MIN_DEVICE_PERIOD_NS),
        );
    }
    let started = std::time::Instant::now();
    let mut next_avatar = 0usize;
    let mut avatar = Box::<AvatarState>::default();
    for (expected_seq, c) in (1u64..).zip(commands.iter()) {
        if c.seq != expected_seq {
            report.reason = Some(format!(
                "the recorder lost commands {expected_seq}..{} of session {session}: their ticks' \
                 inputs are unknown, so the replay stops after tick {}",
                c.seq - 1,
                expected_seq - 1
            ));
            break;
        }
        let mut stepped = 0;
        let made = if c.flags & command_flags::SAFE_STOP != 0 {
            tick.safe_stop()
        } else {
            let i = c.inputs;
            let mut rejected = false;
            if i.flags & tick_input_flags::DEVICE != 0 {
                let Some(s) = devices.get(&(i.device_session, i.device_seq)) else {
                    report.reason = Some(format!(
                        "tick {}: its DeviceState (session {}, seq {}) is not in the recording \
                         (lost by the recorder); the replay stops there",
                        c.seq, i.device_session, i.device_seq
                    ));
                    break;
                };
                rejected = !tick.accept_device(s, i.now_ns);
            }
            if i.flags & tick_input_flags::MOCAP != 0 {
                let Some(m) = mocap.get(&(i.mocap_session, i.mocap_seq)) else {
                    report.reason = Some(format!(
                        "tick {}: its MocapFrame (session {}, seq {}) is not in the recording \
                         (lost by the recorder); the replay stops there",
                        c.seq, i.mocap_session, i.mocap_seq
                    ));
                    break;
                };
                tick.accept_mocap(m, i.now_ns);
            }
            // The service's own order (`Tick::answer`): the command, then the steps.
            let mut made = WrenchCommand::default();
            stepped = tick.answer(i.now_ns, i.clock_ns, i.max_steps, rejected, |c| made = *c);
            made
        };
        report.ticks += 1;
        report.commands_compared += 1;
        if let Some(d) = first_difference(
            "WrenchCommand",
            c.seq,
            c.seq,
            command_fields(c),
            command_fields(&made),
        ) {
            report.first_difference = Some(d);
            break;
        }
        if c.flags & command_flags::SAFE_STOP != 0 {
            continue;
        }
        let i = c.inputs;
        if stepped > 0 {
            // As the service's shell does: a default sample, filled in place.
            *avatar = AvatarState::default();
            tick.fill_avatar(&mut avatar, i.now_ns);
            while next_avatar < avatars.len() && avatars[next_avatar].1 < avatar.seq {
                next_avatar += 1;
            }
            match avatars.get(next_avatar) {
                Some(&(_, seq, index)) if seq == avatar.seq => {
                    let recorded: AvatarState = rec.decode(&samples[index], index)?;
                    report.avatars_compared += 1;
                    if let Some(d) = first_difference(
                        "AvatarState",
                        c.seq,
                        seq,
                        avatar_fields(&recorded),
                        avatar_fields(&avatar),
                    ) {
                        report.first_difference = Some(d);
                        break;
                    }
                }
                _ => report.avatars_missing += 1,
            }
        }
    }
    report.replay_s = started.elapsed().as_secs_f64();
    if let (Some(a), Some(b)) = (
        commands.first(),
        commands.iter().rev().find(|c| c.inputs.now_ns > 0),
    ) {
        report.recorded_s = b.inputs.now_ns.saturating_sub(a.inputs.now_ns) as f64 * 1e-9;
    }
    report.verdict = if report.first_difference.is_some() {
        "different"
    } else if report.reason.is_some() {
        "not_replayable"
    } else {
        "identical"
    };
    Ok(report)
}
