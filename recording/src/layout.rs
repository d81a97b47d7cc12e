//! The layout of a manikin MCAP recording, shared by `manikin record` (writes it) and `manikin
//! replay --mcap` (reads it back): the channels of the five services, the two encodings of each
//! sample, the metadata and attachments, and a reader that turns a bad file into a clear error.
//!
//! Every sample goes out twice:
//! - `/manikin/raw/<service>`, message encoding [`RAW_ENCODING`]: the sample's own `#[repr(C)]`
//!   bytes (little-endian, the wire type named by the schema), cut after the last valid entry of
//!   its fixed arrays (a MocapFrame's `points[..count]`, an AvatarState's `links[..link_count]`).
//!   This is what the replay reads: exact f64 bits, nothing parsed.
//! - `/manikin/<service>`, message encoding `json` with a `jsonschema` schema: the same sample's
//!   fields for Foxglove's plots and tables (valid entries only; an AvatarState's link poses are
//!   left to the raw channel, they are 64 × 7 numbers a tick).
//!
//! A message's `log_time` is when the recorder received it, its `publish_time` the sample's own
//! `timestamp_ns`, both `CLOCK_MONOTONIC` ns; its `sequence` is the sample's `seq` (low 32 bits).

use std::borrow::Cow;
use std::collections::BTreeMap;
use std::path::Path;

use serde_json::{json, Value};
use shm_types::{
    topology, AvatarState, DeviceState, Diagnostics, MocapFrame, Pose, TrackedPoint, WrenchCommand,
    MAX_LINKS, MAX_TRACKED_POINTS,
};

use crate::refused as bad_input;

/// Message encoding of the raw channels: the wire type's `#[repr(C)]` bytes.
pub const RAW_ENCODING: &str = "manikin-repr-c";
/// Schema encoding of the raw channels' schemas (the schema's name is the wire type's versioned
/// iceoryx2 type name, its data a sentence on the layout).
pub const RAW_SCHEMA_ENCODING: &str = "manikin-repr-c";
/// Name of the metadata record describing the recording.
pub const METADATA_NAME: &str = "manikin.recording";
/// Name of the metadata record the recorder writes at the end: counts and losses per channel.
pub const METADATA_COUNTS: &str = "manikin.recorder";

/// The five services of an instance, as a recording's channels.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum Service {
    /// MocapFrame: bridge → service.
    Mocap,
    /// DeviceState: driver → service.
    Device,
    /// WrenchCommand: service → driver.
    Command,
    /// AvatarState: service → viewers.
    Avatar,
    /// Diagnostics: service → watchers.
    Diagnostics,
}

impl Service {
    /// Every service, in channel order.
    pub const ALL: [Service; 5] = [
        Service::Mocap,
        Service::Device,
        Service::Command,
        Service::Avatar,
        Service::Diagnostics,
    ];

    /// The short name: `mocap_frame`, `device_state`, ...
    pub fn name(self) -> &'static str {
        match self {
            Service::Mocap => "mocap_frame",
            Service::Device => "device_state",
            Service::Command => "wrench_command",
            Service::Avatar => "avatar_state",
            Service::Diagnostics => "diagnostics",
        }
    }

    /// The iceoryx2 service leaf ([`topology`]).
    pub fn leaf(self) -> &'static str {
        match self {
            Service::Mocap => topology::MOCAP_FRAME,
            Service::Device => topology::DEVICE_STATE,
            Service::Command => topology::WRENCH_COMMAND,
            Service::Avatar => topology::AVATAR_STATE,
            Service::Diagnostics => topology::DIAGNOSTICS,
        }
    }

    /// The raw channel's topic.
    pub fn raw_topic(self) -> String {
        format!("/manikin/raw/{}", self.name())
    }

    /// The JSON channel's topic.
    pub fn view_topic(self) -> String {
        format!("/manikin/{}", self.name())
    }

    /// The service of a raw topic.
    pub fn of_raw_topic(topic: &str) -> Option<Service> {
        Service::ALL.into_iter().find(|s| s.raw_topic() == topic)
    }

    /// The wire type's versioned name (its iceoryx2 `type_name`).
    pub fn type_name(self) -> &'static str {
        match self {
            Service::Mocap => MocapFrame::TYPE_NAME,
            Service::Device => DeviceState::TYPE_NAME,
            Service::Command => WrenchCommand::TYPE_NAME,
            Service::Avatar => AvatarState::TYPE_NAME,
            Service::Diagnostics => Diagnostics::TYPE_NAME,
        }
    }
}

/// A wire type as raw bytes.
///
/// # Safety
/// Implement only for `#[repr(C)]` types made of integers and floats (and arrays and structs of
/// them) with no implicit padding (every gap is a `reserved` field; `shm-types` pins the sizes),
/// so that every byte is initialised and every bit pattern is a valid value.
pub unsafe trait Raw: Copy + Default {
    /// The versioned type name (as the iceoryx2 `type_name`).
    const TYPE_NAME: &'static str;
    /// The length of the valid prefix: the fixed arrays' unused tail is not stored.
    fn valid_len(&self) -> usize {
        core::mem::size_of::<Self>()
    }
    /// The shortest valid prefix (the header before the first array).
    const MIN_LEN: usize = core::mem::size_of::<Self>();
}

// SAFETY: plain data without implicit padding (shm-types' `sizes_and_alignments_are_pinned`).
unsafe impl Raw for MocapFrame {
    const TYPE_NAME: &'static str = "manikin.MocapFrame.v1";
    fn valid_len(&self) -> usize {
        core::mem::offset_of!(MocapFrame, points)
            + (self.count as usize).min(MAX_TRACKED_POINTS) * core::mem::size_of::<TrackedPoint>()
    }
    const MIN_LEN: usize = core::mem::offset_of!(MocapFrame, points);
}
// SAFETY: as above.
unsafe impl Raw for DeviceState {
    const TYPE_NAME: &'static str = "manikin.DeviceState.v1";
}
// SAFETY: as above.
unsafe impl Raw for WrenchCommand {
    const TYPE_NAME: &'static str = "manikin.WrenchCommand.v3";
}
// SAFETY: as above.
unsafe impl Raw for AvatarState {
    const TYPE_NAME: &'static str = "manikin.AvatarState.v1";
    fn valid_len(&self) -> usize {
        core::mem::offset_of!(AvatarState, links)
            + (self.link_count as usize).min(MAX_LINKS) * core::mem::size_of::<Pose>()
    }
    const MIN_LEN: usize = core::mem::offset_of!(AvatarState, links);
}
// SAFETY: as above.
unsafe impl Raw for Diagnostics {
    const TYPE_NAME: &'static str = "manikin.Diagnostics.v4";
}

/// The stored bytes of `v`: its valid prefix.
pub fn to_raw<T: Raw>(v: &T) -> &[u8] {
    // SAFETY: `T: Raw` has no uninitialised bytes; the slice borrows `v`.
    let all = unsafe {
        core::slice::from_raw_parts(v as *const T as *const u8, core::mem::size_of::<T>())
    };
    &all[..v.valid_len().min(all.len())]
}

/// A value from its stored bytes (the unstored tail as in `T::default()`); `None` when the
/// length does not match what the bytes say their valid prefix is.
pub fn from_raw<T: Raw>(bytes: &[u8]) -> Option<T> {
    if bytes.len() < T::MIN_LEN || bytes.len() > core::mem::size_of::<T>() {
        return None;
    }
    let mut v = T::default();
    // SAFETY: `bytes.len() <= size_of::<T>()`; every bit pattern is a valid `T` (`T: Raw`).
    unsafe {
        core::ptr::copy_nonoverlapping(bytes.as_ptr(), &mut v as *mut T as *mut u8, bytes.len())
    };
    (v.valid_len() == bytes.len()).then_some(v)
}

/// The raw channel's schema text: what the bytes are.
pub fn raw_schema_text(s: Service) -> String {
    format!(
        "{}: the #[repr(C)] little-endian bytes of shm_types::{} ({} bytes; see shm-types/src/lib.rs), \
         cut after the last valid entry of its fixed arrays",
        s.type_name(),
        match s {
            Service::Mocap => "MocapFrame",
            Service::Device => "DeviceState",
            Service::Command => "WrenchCommand",
            Service::Avatar => "AvatarState",
            Service::Diagnostics => "Diagnostics",
        },
        match s {
            Service::Mocap => core::mem::size_of::<MocapFrame>(),
            Service::Device => core::mem::size_of::<DeviceState>(),
            Service::Command => core::mem::size_of::<WrenchCommand>(),
            Service::Avatar => core::mem::size_of::<AvatarState>(),
            Service::Diagnostics => core::mem::size_of::<Diagnostics>(),
        }
    )
}

// ---------------------------------------------------------------------------------------------
// The JSON view (Foxglove)

fn pose_json(p: &Pose) -> Value {
    json!({ "position": p.position_m, "orientation": {
        "x": p.rotation_xyzw[0], "y": p.rotation_xyzw[1], "z": p.rotation_xyzw[2], "w": p.rotation_xyzw[3] } })
}

/// The JSON view of a MocapFrame.
pub fn mocap_json(f: &MocapFrame) -> Value {
    let n = (f.count as usize).min(MAX_TRACKED_POINTS);
    json!({
        "seq": f.seq, "timestamp_ns": f.timestamp_ns, "session": f.session,
        "source_time_ns": f.source_time_ns, "count": f.count,
        "points": f.points[..n].iter().map(|p| json!({
            "point": shm_types::point::name_of(p.point).unwrap_or("unknown"),
            "pose": pose_json(&p.pose), "twist": p.twist, "weight": p.weight,
        })).collect::<Vec<_>>(),
    })
}

/// The JSON view of a DeviceState.
pub fn device_json(s: &DeviceState) -> Value {
    json!({
        "seq": s.seq, "timestamp_ns": s.timestamp_ns, "session": s.session, "period_ns": s.period_ns,
        "pose": pose_json(&s.pose), "twist": s.twist, "applied_wrench": s.applied_wrench,
        "command_seq": s.command_seq, "command_age_ns": s.command_age_ns, "flags": s.flags,
    })
}

/// The JSON view of a WrenchCommand.
pub fn command_json(c: &WrenchCommand) -> Value {
    let i = &c.inputs;
    json!({
        "seq": c.seq, "timestamp_ns": c.timestamp_ns, "session": c.session,
        "device_seq": c.device_seq, "device_session": c.device_session, "mocap_seq": c.mocap_seq,
        "step_index": c.step_index, "wrench": c.wrench, "hand_pose": pose_json(&c.hand_pose),
        "port_energy_j": c.port_energy_j, "passivity_alpha": c.passivity_alpha, "flags": c.flags,
        "inputs": {
            "now_ns": i.now_ns, "clock_ns": i.clock_ns, "device_session": i.device_session,
            "device_seq": i.device_seq, "mocap_session": i.mocap_session, "mocap_seq": i.mocap_seq,
            "max_steps": i.max_steps, "flags": i.flags,
        },
    })
}

/// The JSON view of an AvatarState (its link poses are on the raw channel only).
pub fn avatar_json(a: &AvatarState) -> Value {
    let n = (a.point_count as usize).min(a.points.len());
    let mut points = serde_json::Map::new();
    for p in &a.points[..n] {
        points.insert(
            shm_types::point::name_of(p.point)
                .unwrap_or("unknown")
                .to_string(),
            json!({
                "flags": p.flags, "pose": pose_json(&p.pose), "twist": p.twist, "wrench": p.wrench,
                "error_m": p.error_m, "error_rad": p.error_rad, "power_w": p.power_w,
                "energy_j": p.energy_j,
            }),
        );
    }
    json!({
        "seq": a.seq, "timestamp_ns": a.timestamp_ns, "session": a.session,
        "step_index": a.step_index, "device_seq": a.device_seq, "mocap_seq": a.mocap_seq,
        "flags": a.flags, "point_count": a.point_count, "link_count": a.link_count,
        "points": points,
    })
}

/// The JSON view of a Diagnostics (the same fields `manikin watch --json` prints).
pub fn diagnostics_json(d: &Diagnostics) -> Value {
    service::diagnostics::diagnostics_json(d)
}

/// A JSON schema (draft 2020-12) of the shape of `v`: objects with their properties, arrays of
/// the first item's shape, numbers, strings and booleans. Enough for Foxglove to list and plot
/// the fields.
pub fn schema_of(v: &Value) -> Value {
    match v {
        Value::Object(m) => json!({
            "type": "object",
            "properties": m.iter().map(|(k, v)| (k.clone(), schema_of(v))).collect::<serde_json::Map<_, _>>(),
        }),
        Value::Array(a) => match a.first() {
            Some(first) => json!({ "type": "array", "items": schema_of(first) }),
            None => json!({ "type": "array" }),
        },
        Value::Number(_) => json!({ "type": "number" }),
        Value::String(_) => json!({ "type": "string" }),
        Value::Bool(_) => json!({ "type": "boolean" }),
        Value::Null => json!({}),
    }
}

/// The JSON view's schema of a service, from a default sample (arrays with one entry).
pub fn view_schema(s: Service) -> Value {
    let mut schema = schema_of(&match s {
        Service::Mocap => mocap_json(&MocapFrame {
            count: 1,
            ..MocapFrame::default()
        }),
        Service::Device => device_json(&DeviceState::default()),
        Service::Command => command_json(&WrenchCommand::default()),
        Service::Avatar => {
            let mut a = AvatarState {
                point_count: shm_types::point::NAMES.len() as u32,
                ..AvatarState::default()
            };
            for (i, p) in a
                .points
                .iter_mut()
                .take(shm_types::point::NAMES.len())
                .enumerate()
            {
                p.point = i as u32;
            }
            avatar_json(&a)
        }
        Service::Diagnostics => diagnostics_json(&Diagnostics::default()),
    });
    if let Some(o) = schema.as_object_mut() {
        o.insert(
            "$schema".into(),
            "https://json-schema.org/draft/2020-12/schema".into(),
        );
        o.insert("title".into(), s.type_name().into());
    }
    schema
}

// ---------------------------------------------------------------------------------------------
// Reading back

/// One recorded raw sample.
pub struct RawSample<'a> {
    /// Its service.
    pub service: Service,
    /// Its stored bytes.
    pub data: Cow<'a, [u8]>,
}

/// A recording read back: the whole file, its metadata and attachments, and its raw samples.
pub struct Recording {
    /// The file's bytes.
    pub bytes: Vec<u8>,
    /// Its path, for messages.
    pub path: String,
}

/// Why a file is not a readable recording: the message names the file and what is wrong.
fn refuse(path: &str, what: impl std::fmt::Display) -> anyhow::Error {
    bad_input(format!("{path}: {what}"))
}

impl Recording {
    /// Reads `path` whole (a missing or unreadable file is bad input).
    pub fn open(path: &Path) -> anyhow::Result<Recording> {
        let name = path.display().to_string();
        let bytes =
            std::fs::read(path).map_err(|e| refuse(&name, format_args!("cannot read: {e}")))?;
        const MAGIC: &[u8] = b"\x89MCAP0\r\n";
        if bytes.len() < MAGIC.len() || &bytes[..MAGIC.len()] != MAGIC {
            return Err(refuse(
                &name,
                "not an MCAP file (it does not start with the MCAP magic bytes)",
            ));
        }
        if bytes.len() < 2 * MAGIC.len() || &bytes[bytes.len() - MAGIC.len()..] != MAGIC {
            return Err(refuse(
                &name,
                format_args!(
                    "truncated MCAP file ({} bytes, no closing magic: was the recorder killed \
                     before it finished?)",
                    bytes.len()
                ),
            ));
        }
        Ok(Recording { bytes, path: name })
    }

    /// The summary section (channels, statistics, indexes of attachments and metadata).
    fn summary(&self) -> anyhow::Result<mcap::Summary> {
        match mcap::Summary::read(&self.bytes) {
            Ok(Some(s)) => Ok(s),
            Ok(None) => Err(refuse(&self.path, "the MCAP file has no summary section")),
            Err(e) => Err(refuse(
                &self.path,
                format_args!("corrupt MCAP summary section: {e}"),
            )),
        }
    }

    /// The metadata record `name`, if present.
    pub fn metadata(&self, name: &str) -> anyhow::Result<Option<BTreeMap<String, String>>> {
        let summary = self.summary()?;
        let Some(index) = summary.metadata_indexes.iter().find(|i| i.name == name) else {
            return Ok(None);
        };
        let m = mcap::read::metadata(&self.bytes, index).map_err(|e| {
            refuse(
                &self.path,
                format_args!("corrupt metadata record {name:?}: {e}"),
            )
        })?;
        Ok(Some(m.metadata))
    }

    /// The attachments: `(name, bytes)`.
    pub fn attachments(&self) -> anyhow::Result<Vec<(String, Vec<u8>)>> {
        let summary = self.summary()?;
        summary
            .attachment_indexes
            .iter()
            .map(|index| {
                mcap::read::attachment(&self.bytes, index)
                    .map(|a| (a.name, a.data.into_owned()))
                    .map_err(|e| {
                        refuse(
                            &self.path,
                            format_args!("corrupt attachment {:?}: {e}", index.name),
                        )
                    })
            })
            .collect()
    }

    /// Every raw sample, in file order; a corrupt record or a sample whose bytes do not fit its
    /// type is bad input naming the message.
    pub fn raw_samples(&self) -> anyhow::Result<Vec<RawSample<'_>>> {
        // Chunk CRCs checked: a flipped bit is refused, never read as a different sample.
        let stream = mcap::MessageStream::new_with_options(
            &self.bytes,
            mcap::read::Options::ValidateChunkCrcs.into(),
        )
        .map_err(|e| refuse(&self.path, format_args!("not a readable MCAP file: {e}")))?;
        let mut out = Vec::new();
        for (i, m) in stream.enumerate() {
            let m = m.map_err(|e| {
                refuse(
                    &self.path,
                    format_args!("corrupt or truncated after {i} messages: {e}"),
                )
            })?;
            if m.channel.message_encoding != RAW_ENCODING {
                continue;
            }
            let service = Service::of_raw_topic(&m.channel.topic).ok_or_else(|| {
                refuse(
                    &self.path,
                    format_args!("raw channel {:?} is not a manikin service", m.channel.topic),
                )
            })?;
            if let Some(schema) = &m.channel.schema {
                if schema.name != service.type_name() {
                    return Err(refuse(
                        &self.path,
                        format_args!(
                            "channel {} holds {} samples; this build reads {}",
                            m.channel.topic,
                            schema.name,
                            service.type_name()
                        ),
                    ));
                }
            }
            out.push(RawSample {
                service,
                data: m.data,
            });
        }
        Ok(out)
    }

    /// Decodes a raw sample of type `T` (message `i` for the error).
    pub fn decode<T: Raw>(&self, s: &RawSample<'_>, i: usize) -> anyhow::Result<T> {
        from_raw::<T>(&s.data).ok_or_else(|| {
            refuse(
                &self.path,
                format_args!(
                    "message {i} on {}: {} bytes do not make a {}",
                    s.service.raw_topic(),
                    s.data.len(),
                    s.service.type_name()
                ),
            )
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_raw_type_names_are_the_wire_types_own() {
        use iceoryx2::prelude::ZeroCopySend;
        // SAFETY: `type_name` only returns the derive's literal.
        unsafe {
            assert_eq!(
                MocapFrame::TYPE_NAME,
                <MocapFrame as ZeroCopySend>::type_name()
            );
            assert_eq!(
                DeviceState::TYPE_NAME,
                <DeviceState as ZeroCopySend>::type_name()
            );
            assert_eq!(
                WrenchCommand::TYPE_NAME,
                <WrenchCommand as ZeroCopySend>::type_name()
            );
            assert_eq!(
                AvatarState::TYPE_NAME,
                <AvatarState as ZeroCopySend>::type_name()
            );
            assert_eq!(
                Diagnostics::TYPE_NAME,
                <Diagnostics as ZeroCopySend>::type_name()
            );
        }
    }

    #[test]
    fn raw_bytes_round_trip_their_valid_prefix_and_refuse_a_wrong_length() {
        let mut a = AvatarState {
            link_count: 3,
            seq: 9,
            ..AvatarState::default()
        };
        a.links[2].position_m[1] = -0.0;
        a.points[0].energy_j = f64::from_bits(0x7ff8_0000_0000_0123);
        let bytes = to_raw(&a).to_vec();
        assert_eq!(
            bytes.len(),
            core::mem::offset_of!(AvatarState, links) + 3 * 56
        );
        let b: AvatarState = from_raw(&bytes).unwrap();
        assert_eq!(to_raw(&b), &bytes[..]);
        assert_eq!(b.links[2].position_m[1].to_bits(), (-0.0f64).to_bits());
        assert!(from_raw::<AvatarState>(&bytes[..bytes.len() - 1]).is_none());
        assert!(from_raw::<AvatarState>(&[0u8; 3]).is_none());
        let f = MocapFrame {
            count: 99,
            ..MocapFrame::default()
        };
        // A count beyond capacity stores the whole array; it reads back as stored.
        let back: MocapFrame = from_raw(to_raw(&f)).unwrap();
        assert_eq!(back.count, 99);
    }
}
