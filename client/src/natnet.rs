//! OptiTrack NatNet (Motive) as a source of [`LiveFrame`]s: `manikin mocap --live natnet:SERVER`.
//!
//! The protocol (NatNet 3.0-4.1) is decoded by the `natnet` crate; this module owns the sockets
//! and the mapping:
//!
//! - **Connection.** A NAT_CONNECT to the server's command port (1510 by default) is answered by
//!   SERVERINFO (the protocol version, unicast or multicast, the data port and group); the client
//!   then asks for the MODELDEF (the names of the rigid bodies and skeleton bones). Unicast frames
//!   come to the command socket as long as it sends a NAT_KEEPALIVE every 250 ms; multicast frames
//!   come to the group, joined on the interface that routes to the server. When no frame has come
//!   for [`RECONNECT_AFTER`], the client sends NAT_CONNECT again once a second, so a restarted
//!   server is picked up by itself (with its new MODELDEF: ids may change).
//! - **Mapping.** A [`PointMap`] names, per control point, the rigid body or skeleton bone that
//!   drives it; [`motive_map`] is the built-in one for Motive's default skeleton (`Hip`, `Head`,
//!   `LHand`, ...; a `Skeleton_` prefix of older Motive versions is ignored). Names the server
//!   streams and the map does not use are reported once ([`Event::Model`]).
//! - **Axes.** Motive is Y up (x left of an actor facing +z); the manikin's world is Z up, x
//!   forward, y left: `(x, y, z)_world = (z, x, y)_Motive`, a proper rotation, applied to positions
//!   and to the quaternions' vector parts ([`position_to_world`], [`rotation_to_world`]).
//! - **Bones.** Motive streams skeleton bones relative to their parent by default ("local"); the
//!   world pose of a bone is its parents' composed with its own ([`BoneCoordinates`]).
//! - **Time.** A frame's `t` is its own software timestamp (s on Motive's clock), so the
//!   service's interpolation between frames runs on the capture's clock, not on the arrival's.
//!   A timestamp that goes back, or frames resuming after a silence, mean a restarted server
//!   ([`Event::Frame`]'s `restarted`): its frames are taken afresh.
//!
//! Nothing here panics on input: a datagram that does not decode is an [`Event::Malformed`] with
//! its reason, and is skipped.

use std::collections::{HashMap, HashSet, VecDeque};
use std::io;
use std::net::{Ipv4Addr, SocketAddr, SocketAddrV4, ToSocketAddrs, UdpSocket};
use std::time::{Duration, Instant};

use nalgebra::{Quaternion, Translation3, UnitQuaternion, Vector3};
use natnet::{
    DataSet, Decoder, FrameOfData, Message, ModelDef, ParsePolicy, RigidBody, ServerInfo,
};

use crate::live::LiveFrame;
use crate::motion::{PointMap, Pose, POINTS};

/// Motive's default command port.
pub const DEFAULT_COMMAND_PORT: u16 = 1510;
/// A unicast client sends NAT_KEEPALIVE this often (as the NatNet SDK's sample client does).
pub const KEEPALIVE_INTERVAL: Duration = Duration::from_millis(250);
/// No frame for this long: the client sends NAT_CONNECT again, once a second, until the server
/// answers.
pub const RECONNECT_AFTER: Duration = Duration::from_secs(1);
/// How long one [`NatNetClient::poll`] waits for a datagram.
const POLL_WAIT: Duration = Duration::from_millis(20);
/// The largest UDP datagram.
const MAX_DATAGRAM: usize = 65_536;

/// The server of a `natnet:SERVER[:PORT]` spec (the text after `natnet:`): an IPv4 address or a
/// host name, and the command port (1510 when left out).
pub fn parse_server(text: &str) -> Result<SocketAddrV4, String> {
    let (host, port) = match text.rsplit_once(':') {
        Some((h, p)) => {
            let port: u16 = p.parse().map_err(|_| {
                format!("the port `{p}` must be a number 1-65535 (natnet:SERVER[:PORT])")
            })?;
            if port == 0 {
                return Err("the port must be a number 1-65535 (natnet:SERVER[:PORT])".into());
            }
            (h, port)
        }
        None => (text, DEFAULT_COMMAND_PORT),
    };
    if host.is_empty() {
        return Err("no server: expected natnet:SERVER[:PORT], e.g. natnet:192.168.1.10".into());
    }
    (host, port)
        .to_socket_addrs()
        .map_err(|e| format!("cannot resolve the server `{host}`: {e}"))?
        .find_map(|a| match a {
            SocketAddr::V4(a) => Some(a),
            SocketAddr::V6(_) => None,
        })
        .ok_or_else(|| format!("the server `{host}` has no IPv4 address (NatNet is IPv4)"))
}

/// The built-in map of Motive's default skeleton names (the Baseline and Core marker sets).
pub fn motive_map() -> PointMap {
    let names = |l: &[&str]| l.iter().map(|s| s.to_string()).collect::<Vec<_>>();
    PointMap {
        name: "motive".to_string(),
        candidates: [
            names(&["Hip", "Hips", "Pelvis"]),
            names(&["Head"]),
            names(&["LHand", "LeftHand"]),
            names(&["RHand", "RightHand"]),
            names(&["LFoot", "LeftFoot"]),
            names(&["RFoot", "RightFoot"]),
        ],
    }
}

/// Motive's Y-up position (m) in the manikin's Z-up world: `(x, y, z)_world = (z, x, y)_Motive`.
pub fn position_to_world(p: [f32; 3]) -> Vector3<f64> {
    Vector3::new(f64::from(p[2]), f64::from(p[0]), f64::from(p[1]))
}

/// Motive's Y-up orientation (`[x, y, z, w]`) in the manikin's Z-up world (the same permutation of
/// the vector part as [`position_to_world`]); `None` when not finite or of zero length.
pub fn rotation_to_world(q: [f32; 4]) -> Option<UnitQuaternion<f64>> {
    let [x, y, z, w] = q.map(f64::from);
    let q = Quaternion::new(w, z, x, y);
    (q.coords.iter().all(|c| c.is_finite()) && q.norm() > 1e-6)
        .then(|| UnitQuaternion::from_quaternion(q))
}

/// How the server streams skeleton bones (Motive: Settings > Streaming > Skeleton Coordinates).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BoneCoordinates {
    /// Each bone relative to its parent bone; the root in the world (Motive's default).
    Local,
    /// Each bone in the world.
    Global,
}

impl BoneCoordinates {
    /// `local` or `global`.
    pub fn parse(s: &str) -> Option<BoneCoordinates> {
        match s {
            "local" => Some(BoneCoordinates::Local),
            "global" => Some(BoneCoordinates::Global),
            _ => None,
        }
    }
}

/// What drives a point: a rigid body or a skeleton's bone, by streaming id.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Body {
    Rigid(i32),
    Bone { skeleton: i32, bone: i32 },
}

/// The bodies of a MODELDEF that drive the control points, and what the map left out.
#[derive(Debug, Clone, Default)]
pub struct BodyMap {
    /// Per point of [`POINTS`], the body driving it and its name.
    points: [Option<(Body, String)>; 6],
    /// Per skeleton id, the parent of each bone id (`None`: a root).
    parents: HashMap<i32, HashMap<i32, Option<i32>>>,
    /// Names the server streams that no point uses, in the MODELDEF's order.
    pub unmapped: Vec<String>,
    /// Points the map names candidates for that the server does not stream: `point (names)`.
    pub missing: Vec<String>,
}

impl BodyMap {
    /// Resolves `map` against the rigid bodies and skeleton bones of `model` (a bone's name also
    /// matches without its `SkeletonName_` prefix).
    pub fn new(model: &ModelDef, map: &PointMap) -> BodyMap {
        let mut names: Vec<String> = Vec::new();
        let mut bodies: Vec<Body> = Vec::new();
        let mut parents: HashMap<i32, HashMap<i32, Option<i32>>> = HashMap::new();
        for d in &model.datasets {
            match d {
                DataSet::RigidBody(rb) => {
                    names.push(rb.name.clone());
                    bodies.push(Body::Rigid(rb.id));
                }
                DataSet::Skeleton(sk) => {
                    let ids: HashSet<i32> = sk.rigid_bodies.iter().map(|b| b.id).collect();
                    let prefix = format!("{}_", sk.name);
                    let mut tree = HashMap::new();
                    for b in &sk.rigid_bodies {
                        let bare = b.name.strip_prefix(&prefix).unwrap_or(&b.name);
                        names.push(bare.to_string());
                        bodies.push(Body::Bone {
                            skeleton: sk.id,
                            bone: b.id,
                        });
                        let parent = (b.parent_id != b.id && ids.contains(&b.parent_id))
                            .then_some(b.parent_id);
                        tree.insert(b.id, parent);
                    }
                    parents.insert(sk.id, tree);
                }
                _ => {}
            }
        }
        let resolved = map.resolve(&names);
        let points: [Option<(Body, String)>; 6] =
            std::array::from_fn(|i| resolved[i].map(|k| (bodies[k], names[k].clone())));
        let used: HashSet<usize> = resolved.iter().flatten().copied().collect();
        let unmapped = (0..names.len())
            .filter(|k| !used.contains(k))
            .map(|k| names[k].clone())
            .collect();
        let missing = (0..6)
            .filter(|&i| resolved[i].is_none() && !map.candidates[i].is_empty())
            .map(|i| format!("{} ({})", POINTS[i], map.candidates[i].join(" | ")))
            .collect();
        BodyMap {
            points,
            parents,
            unmapped,
            missing,
        }
    }

    /// Per point of [`POINTS`], the name of the body driving it.
    pub fn driven(&self) -> [Option<&str>; 6] {
        std::array::from_fn(|i| self.points[i].as_ref().map(|(_, n)| n.as_str()))
    }

    /// The [`LiveFrame`] of a decoded frame: its timestamp and the world pose (Z up) of every
    /// mapped body the tracker reports valid. A body with a non-finite pose is left out and
    /// counted in `bad_bodies`. Errors: a skeleton section that does not decode, a timestamp that
    /// is not finite.
    pub fn live_frame(
        &self,
        frame: &FrameOfData,
        bones: BoneCoordinates,
        bad_bodies: &mut u64,
    ) -> Result<LiveFrame, String> {
        let t = frame.timing.timestamp;
        if !t.is_finite() {
            return Err(format!("the frame's timestamp {t} is not finite"));
        }
        let skeletons = if self.parents.is_empty() {
            Vec::new()
        } else {
            frame
                .decode_skeletons()
                .map_err(|e| format!("its skeleton section does not decode: {e}"))?
        };
        let mut points: [Option<Pose>; 6] = [None; 6];
        for (i, p) in self.points.iter().enumerate() {
            let Some((body, _)) = p else { continue };
            let pose = match *body {
                Body::Rigid(id) => frame
                    .rigid_bodies
                    .iter()
                    .find(|b| b.id == id)
                    .and_then(|b| tracked_pose(b, bad_bodies)),
                Body::Bone { skeleton, bone } => {
                    skeletons.iter().find(|s| s.id == skeleton).and_then(|s| {
                        self.bone_pose(skeleton, bone, &s.rigid_bodies, bones, bad_bodies)
                    })
                }
            };
            points[i] = pose;
        }
        Ok(LiveFrame { t, points })
    }

    /// The world pose of `bone` of `skeleton` from its streamed bones: composed with its
    /// ancestors' in [`BoneCoordinates::Local`]. `None` when it, or an ancestor, is not tracked.
    fn bone_pose(
        &self,
        skeleton: i32,
        bone: i32,
        streamed: &[RigidBody],
        coords: BoneCoordinates,
        bad_bodies: &mut u64,
    ) -> Option<Pose> {
        // A bone's streamed id is its bone id, possibly with the skeleton id in the high 16 bits.
        let find = |id: i32| streamed.iter().find(|b| b.id & 0xffff == id & 0xffff);
        let own = tracked_pose(find(bone)?, bad_bodies)?;
        if coords == BoneCoordinates::Global {
            return Some(own);
        }
        let tree = self.parents.get(&skeleton)?;
        let mut pose = own;
        let mut at = bone;
        // At most one step per bone: a cycle in a bad MODELDEF ends here.
        for _ in 0..tree.len() {
            let Some(parent) = tree.get(&at).copied().flatten() else {
                return Some(pose);
            };
            pose = tracked_pose(find(parent)?, bad_bodies)? * pose;
            at = parent;
        }
        None
    }
}

/// A streamed body's pose in the world, when the tracker reports it valid and it is finite.
fn tracked_pose(b: &RigidBody, bad_bodies: &mut u64) -> Option<Pose> {
    if !b.tracking_valid() {
        return None;
    }
    let p = position_to_world(b.position);
    match rotation_to_world(b.orientation) {
        Some(r) if p.iter().all(|x| x.is_finite()) => {
            Some(Pose::from_parts(Translation3::from(p), r))
        }
        _ => {
            *bad_bodies += 1;
            None
        }
    }
}

/// What [`NatNetClient::poll`] saw.
#[derive(Debug, Clone, PartialEq)]
pub enum Event {
    /// The server answered NAT_CONNECT (again, after a silence, when `reconnect`).
    Connected {
        /// `Motive 3.1.2.1, NatNet 4.1.0.0, unicast` and the like.
        description: String,
        /// Not the first connection of this client.
        reconnect: bool,
    },
    /// A MODELDEF, mapped. Its names that no point uses and that were not reported before are in
    /// `new_unmapped`.
    Model {
        /// Per point of [`POINTS`], the body driving it.
        driven: [Option<String>; 6],
        /// Streamed names no point uses, not reported before.
        new_unmapped: Vec<String>,
        /// Points whose map names match nothing streamed.
        missing: Vec<String>,
    },
    /// A frame of data, mapped.
    Frame {
        /// The frame's points at its own timestamp.
        frame: Box<LiveFrame>,
        /// Motive's frame number.
        number: i32,
        /// The first frame after a silence of [`RECONNECT_AFTER`] or more, or one whose timestamp
        /// is before the previous frame's: a restarted server, whose clock may differ; take it
        /// as a first frame.
        restarted: bool,
    },
    /// A datagram from the server that does not decode: why (it is skipped).
    Malformed(String),
    /// Something to tell the operator (a server's message string, an unsupported version).
    Note(String),
}

/// The counts of a [`NatNetClient`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct NatNetCounts {
    /// Datagrams received from the server.
    pub datagrams: u64,
    /// Frames of data decoded and mapped.
    pub frames: u64,
    /// Datagrams that did not decode (skipped).
    pub malformed: u64,
    /// Frames that came before the server's MODELDEF (skipped).
    pub before_model: u64,
    /// Bodies left out of a frame for a non-finite pose.
    pub bad_bodies: u64,
    /// Datagrams from another address than the server's (ignored).
    pub foreign: u64,
    /// SERVERINFO replies taken (1 + reconnections).
    pub connections: u64,
}

/// A NatNet client: one command socket (unicast frames arrive there too) and, for a multicast
/// server, a data socket joined to its group. See the module docs.
pub struct NatNetClient {
    server: SocketAddrV4,
    interface: Ipv4Addr,
    command: UdpSocket,
    /// The multicast data socket and the group and port it joined.
    data: Option<(UdpSocket, Ipv4Addr, u16)>,
    map: PointMap,
    bones: BoneCoordinates,
    info: Option<ServerInfo>,
    decoder: Option<Decoder>,
    bodies: Option<BodyMap>,
    reported: HashSet<String>,
    last_connect: Option<Instant>,
    last_keepalive: Option<Instant>,
    last_modeldef_request: Option<Instant>,
    last_frame: Option<Instant>,
    last_timestamp: Option<f64>,
    frames_since_connect: u64,
    /// The next mapped frame is [`Event::Frame`]`::restarted` (after a silence or a reconnection).
    restart_pending: bool,
    events: VecDeque<Event>,
    buf: Vec<u8>,
    /// What came so far.
    pub counts: NatNetCounts,
}

impl NatNetClient {
    /// A client of `server` (its command port). `interface`: the local IPv4 address to use
    /// (multicast joins there); by default the one that routes to the server. Nothing is sent
    /// before the first [`NatNetClient::poll`].
    pub fn new(
        server: SocketAddrV4,
        interface: Option<Ipv4Addr>,
        map: PointMap,
        bones: BoneCoordinates,
    ) -> io::Result<NatNetClient> {
        let interface = match interface {
            Some(i) => i,
            None => route_to(server)?,
        };
        let command = UdpSocket::bind(SocketAddrV4::new(Ipv4Addr::UNSPECIFIED, 0))?;
        command.set_read_timeout(Some(POLL_WAIT))?;
        Ok(NatNetClient {
            server,
            interface,
            command,
            data: None,
            map,
            bones,
            info: None,
            decoder: None,
            bodies: None,
            reported: HashSet::new(),
            last_connect: None,
            last_keepalive: None,
            last_modeldef_request: None,
            last_frame: None,
            last_timestamp: None,
            frames_since_connect: 0,
            restart_pending: false,
            events: VecDeque::new(),
            buf: vec![0; MAX_DATAGRAM],
            counts: NatNetCounts::default(),
        })
    }

    /// The name of the map in use (`motive` or the map file's path).
    pub fn map_name(&self) -> &str {
        &self.map.name
    }

    /// Sends what is due (NAT_CONNECT while not connected or after a silence, the MODELDEF
    /// request, keepalives), waits up to 20 ms for a datagram and returns the next event, if any.
    /// Errors: the sockets failing (not the server's silence, nor its bad datagrams).
    pub fn poll(&mut self) -> io::Result<Option<Event>> {
        if let Some(e) = self.events.pop_front() {
            return Ok(Some(e));
        }
        let now = Instant::now();
        self.send_due(now)?;
        let multicast = self.data.is_some();
        if let Some((data, _, _)) = &self.data {
            if let Some((n, from)) = receive(data, &mut self.buf)? {
                let bytes = self.buf[..n].to_vec();
                self.datagram(&bytes, from);
            }
        }
        // With multicast, the command socket only carries replies: do not wait on it too long.
        self.command.set_read_timeout(Some(if multicast {
            Duration::from_millis(1)
        } else {
            POLL_WAIT
        }))?;
        if let Some((n, from)) = receive(&self.command, &mut self.buf)? {
            let bytes = self.buf[..n].to_vec();
            self.datagram(&bytes, from);
        }
        Ok(self.events.pop_front())
    }

    /// Sends NAT_DISCONNECT (best effort), for a clean end.
    pub fn disconnect(&self) {
        let _ = self
            .command
            .send_to(&natnet::command::disconnect_datagram(), self.server);
    }

    fn send_due(&mut self, now: Instant) -> io::Result<()> {
        let due = |last: Option<Instant>, every: Duration| last.is_none_or(|t| now - t >= every);
        let silent = self
            .last_frame
            .or(self.last_connect)
            .is_none_or(|t| now - t >= RECONNECT_AFTER);
        if silent && self.frames_since_connect > 0 && self.bodies.is_some() {
            // The frames stopped: a restarted server may stream other ids under the same names,
            // so nothing is mapped again before its MODELDEF, and its clock may differ.
            self.bodies = None;
            self.restart_pending = true;
        }
        if (self.info.is_none() || silent) && due(self.last_connect, Duration::from_secs(1)) {
            if let Ok(request) = natnet::command::connect_request() {
                self.send(request.as_bytes())?;
            }
            self.last_connect = Some(now);
        }
        let Some(info) = &self.info else {
            return Ok(());
        };
        if !info.connection.multicast && due(self.last_keepalive, KEEPALIVE_INTERVAL) {
            self.send(&natnet::command::keepalive_datagram())?;
            self.last_keepalive = Some(now);
        }
        if self.bodies.is_none() && due(self.last_modeldef_request, Duration::from_millis(500)) {
            if let Ok(request) = natnet::command::request_modeldef() {
                self.send(request.as_bytes())?;
            }
            self.last_modeldef_request = Some(now);
        }
        Ok(())
    }

    fn send(&self, bytes: &[u8]) -> io::Result<()> {
        match self.command.send_to(bytes, self.server) {
            Ok(_) => Ok(()),
            // A server not (yet) listening: ICMP port unreachable shows up here on some systems.
            Err(e) if e.kind() == io::ErrorKind::ConnectionRefused => Ok(()),
            Err(e) => Err(e),
        }
    }

    /// Takes one datagram from `from`.
    fn datagram(&mut self, bytes: &[u8], from: SocketAddr) {
        if from.ip() != std::net::IpAddr::V4(*self.server.ip()) {
            self.counts.foreign += 1;
            return;
        }
        self.counts.datagrams += 1;
        let malformed = |why: String| {
            let header = natnet::MessageHeader::parse(bytes).ok();
            let of = header.map_or(String::new(), |h| {
                format!(
                    " (message id {}, {} bytes, the header declares {} after it)",
                    h.message_id,
                    bytes.len(),
                    h.declared_size
                )
            });
            Event::Malformed(format!("a datagram from {from}{of}: {why}"))
        };
        let header = match natnet::MessageHeader::parse(bytes) {
            Ok(h) => h,
            Err(_) => {
                self.counts.malformed += 1;
                self.events.push_back(Event::Malformed(format!(
                    "a datagram from {from} of {} bytes, shorter than NatNet's 4-byte header",
                    bytes.len()
                )));
                return;
            }
        };
        match header.message_id {
            natnet::NAT_SERVERINFO => match ServerInfo::parse(bytes) {
                Ok(info) => self.server_info(info),
                Err(e) => {
                    self.counts.malformed += 1;
                    self.events.push_back(malformed(format!("SERVERINFO: {e}")));
                }
            },
            natnet::NAT_MODELDEF | natnet::NAT_FRAMEOFDATA => {
                let Some(decoder) = self.decoder else {
                    // Before SERVERINFO the layout is unknown.
                    self.counts.before_model += 1;
                    return;
                };
                match decoder.parse(bytes) {
                    Ok(m) => match m.into_message() {
                        Message::ModelDef(model) => self.model(&model),
                        Message::FrameOfData(frame) => self.frame(&frame),
                        _ => {}
                    },
                    Err(e) => {
                        self.counts.malformed += 1;
                        self.events.push_back(malformed(e.to_string()));
                    }
                }
            }
            natnet::NAT_MESSAGESTRING => {
                if let Ok(text) = natnet::parse_message_string(bytes) {
                    self.events
                        .push_back(Event::Note(format!("the server says: {text}")));
                }
            }
            natnet::NAT_RESPONSE
            | natnet::NAT_ECHORESPONSE
            | natnet::NAT_UNRECOGNIZED_REQUEST
            | natnet::NAT_KEEPALIVE
            | natnet::NAT_DISCONNECT => {}
            id => {
                self.counts.malformed += 1;
                self.events
                    .push_back(malformed(format!("{id} is not a NatNet message id")));
            }
        }
    }

    fn server_info(&mut self, info: ServerInfo) {
        let version = info.protocol_version;
        let decoder = match Decoder::new(version) {
            Ok(d) => d.with_policy(ParsePolicy::Compatible),
            Err(e) => {
                self.events.push_back(Event::Note(format!(
                    "the server streams NatNet {version}, which this bridge cannot decode \
                     (3.0 to 4.1): {e}"
                )));
                return;
            }
        };
        let reconnect = self.counts.connections > 0;
        // The same server answering a repeated NAT_CONNECT while its frames flow, or while it
        // has sent none since the last answer (Motive paused): nothing changes.
        if self.info.as_ref() == Some(&info) && (!self.silent() || self.frames_since_connect == 0) {
            self.last_frame = Some(Instant::now());
            return;
        }
        self.frames_since_connect = 0;
        self.counts.connections += 1;
        if info.connection.multicast {
            let group = info.multicast_group();
            let port = info.connection.data_port;
            if !matches!(&self.data, Some((_, g, p)) if *g == group && *p == port) {
                match join(group, port, self.interface) {
                    Ok(s) => self.data = Some((s, group, port)),
                    Err(e) => {
                        self.events.push_back(Event::Note(format!(
                            "cannot join the multicast group {group}:{port} on {}: {e}",
                            self.interface
                        )));
                        return;
                    }
                }
            }
        } else {
            self.data = None;
        }
        let description = format!(
            "{} {}, NatNet {version}, {}",
            info.application_name,
            info.server_version,
            if info.connection.multicast {
                format!(
                    "multicast {}:{} on {}",
                    info.multicast_group(),
                    info.connection.data_port,
                    self.interface
                )
            } else {
                "unicast".to_string()
            }
        );
        self.decoder = Some(decoder);
        self.info = Some(info);
        // Ids may change with a restart: wait for the new MODELDEF.
        self.bodies = None;
        self.restart_pending = self.counts.frames > 0;
        self.last_modeldef_request = None;
        self.last_keepalive = None;
        self.last_frame = Some(Instant::now());
        self.events.push_back(Event::Connected {
            description,
            reconnect,
        });
    }

    fn silent(&self) -> bool {
        self.last_frame
            .is_none_or(|t| t.elapsed() >= RECONNECT_AFTER)
    }

    fn model(&mut self, model: &ModelDef) {
        let bodies = BodyMap::new(model, &self.map);
        let new_unmapped: Vec<String> = bodies
            .unmapped
            .iter()
            .filter(|n| self.reported.insert((*n).clone()))
            .cloned()
            .collect();
        let missing = bodies.missing.clone();
        let driven = bodies.driven().map(|d| d.map(str::to_string));
        self.bodies = Some(bodies);
        self.events.push_back(Event::Model {
            driven,
            new_unmapped,
            missing,
        });
    }

    fn frame(&mut self, frame: &FrameOfData) {
        self.last_frame = Some(Instant::now());
        self.frames_since_connect += 1;
        let Some(bodies) = &self.bodies else {
            self.counts.before_model += 1;
            return;
        };
        match bodies.live_frame(frame, self.bones, &mut self.counts.bad_bodies) {
            Ok(f) => {
                self.counts.frames += 1;
                let restarted =
                    self.restart_pending || self.last_timestamp.is_some_and(|last| f.t < last);
                self.restart_pending = false;
                self.last_timestamp = Some(f.t);
                self.events.push_back(Event::Frame {
                    frame: Box::new(f),
                    number: frame.frame_number,
                    restarted,
                });
            }
            Err(why) => {
                self.counts.malformed += 1;
                self.events.push_back(Event::Malformed(format!(
                    "frame {} from {}: {why}",
                    frame.frame_number, self.server
                )));
            }
        }
    }
}

/// One datagram from `socket` within its read timeout: `None` when none came.
fn receive(socket: &UdpSocket, buf: &mut [u8]) -> io::Result<Option<(usize, SocketAddr)>> {
    match socket.recv_from(buf) {
        Ok(r) => Ok(Some(r)),
        Err(e)
            if matches!(
                e.kind(),
                io::ErrorKind::WouldBlock
                    | io::ErrorKind::TimedOut
                    | io::ErrorKind::Interrupted
                    | io::ErrorKind::ConnectionRefused
                    | io::ErrorKind::ConnectionReset
            ) =>
        {
            Ok(None)
        }
        Err(e) => Err(e),
    }
}

/// The local IPv4 address the system routes to `server` from.
fn route_to(server: SocketAddrV4) -> io::Result<Ipv4Addr> {
    let s = UdpSocket::bind(SocketAddrV4::new(Ipv4Addr::UNSPECIFIED, 0))?;
    s.connect(server)?;
    match s.local_addr()? {
        SocketAddr::V4(a) => Ok(*a.ip()),
        SocketAddr::V6(_) => Err(io::Error::other("the route to the server is IPv6")),
    }
}

/// A socket on `port` joined to `group` on `interface`.
fn join(group: Ipv4Addr, port: u16, interface: Ipv4Addr) -> io::Result<UdpSocket> {
    let s = UdpSocket::bind(SocketAddrV4::new(Ipv4Addr::UNSPECIFIED, port))?;
    s.join_multicast_v4(&group, &interface)?;
    s.set_read_timeout(Some(POLL_WAIT))?;
    Ok(s)
}

#[cfg(test)]
mod tests {
    use super::*;
    use natnet::{RigidBodyDef, Skeleton, SkeletonDef, Version};

    fn bone(name: &str, id: i32, parent: i32) -> RigidBodyDef {
        RigidBodyDef {
            name: name.into(),
            id,
            parent_id: parent,
            offset: [0.0; 3],
            tail: 0i32.to_le_bytes().to_vec(),
        }
    }

    fn body(id: i32, p: [f32; 3], q: [f32; 4]) -> RigidBody {
        RigidBody {
            id,
            position: p,
            orientation: q,
            mean_marker_error: 0.0,
            params: 1,
        }
    }

    #[test]
    fn y_up_becomes_z_up_and_local_bones_compose() {
        // Motive: up is +y; the manikin's world: up is +z.
        assert_eq!(
            position_to_world([1.0, 2.0, 3.0]),
            Vector3::new(3.0, 1.0, 2.0)
        );
        // 90° about Motive's up (y) is 90° about the world's up (z).
        let s = std::f32::consts::FRAC_1_SQRT_2;
        let r = rotation_to_world([0.0, s, 0.0, s]).unwrap();
        let z = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), std::f64::consts::FRAC_PI_2);
        assert!(r.angle_to(&z) < 1e-6);
        assert!(rotation_to_world([0.0, 0.0, 0.0, 0.0]).is_none());
        assert!(rotation_to_world([f32::NAN, 0.0, 0.0, 1.0]).is_none());

        let model = ModelDef {
            datasets: vec![DataSet::Skeleton(SkeletonDef {
                name: "Skeleton".into(),
                id: 1,
                rigid_bodies: vec![
                    bone("Skeleton_Hip", 1, 0),
                    bone("Skeleton_Ab", 2, 1),
                    bone("Skeleton_LHand", 3, 2),
                ],
            })],
        };
        let map = BodyMap::new(&model, &motive_map());
        assert_eq!(map.driven()[0], Some("Hip"));
        assert_eq!(map.driven()[2], Some("LHand"));
        assert_eq!(map.unmapped, vec!["Ab".to_string()]);
        assert_eq!(
            map.missing.len(),
            4,
            "head, right hand, feet: {:?}",
            map.missing
        );
        // Hip at 1 m up, turned 90° about up; Ab 0.2 m up from it; the hand 0.3 m along the
        // Ab's +z: after the turn, along Motive's +x (world +y).
        let skeleton = Skeleton {
            id: 1,
            rigid_bodies: vec![
                body(1 << 16 | 1, [0.0, 1.0, 0.0], [0.0, s, 0.0, s]),
                body(1 << 16 | 2, [0.0, 0.2, 0.0], [0.0, 0.0, 0.0, 1.0]),
                body(1 << 16 | 3, [0.0, 0.0, 0.3], [0.0, 0.0, 0.0, 1.0]),
            ],
        };
        let server = natnet::SyntheticServer::new(Version::V4_1, 1_000_000);
        let frame = server
            .frame_with_sections(
                7,
                12.5,
                &[],
                &natnet::PlannedSections {
                    skeletons: vec![skeleton],
                    ..Default::default()
                },
            )
            .unwrap();
        let mut bad = 0;
        let f = map
            .live_frame(&frame, BoneCoordinates::Local, &mut bad)
            .unwrap();
        assert_eq!(f.t, 12.5);
        let hand = f.points[2].unwrap().translation.vector;
        assert!((hand - Vector3::new(0.0, 0.3, 1.2)).norm() < 1e-6, "{hand}");
        let pelvis = f.points[0].unwrap().translation.vector;
        assert!((pelvis - Vector3::new(0.0, 0.0, 1.0)).norm() < 1e-6);
        let g = map
            .live_frame(&frame, BoneCoordinates::Global, &mut bad)
            .unwrap();
        let hand = g.points[2].unwrap().translation.vector;
        assert!((hand - Vector3::new(0.3, 0.0, 0.0)).norm() < 1e-6, "{hand}");
        assert_eq!(bad, 0);
    }

    #[test]
    fn server_specs() {
        assert_eq!(
            parse_server("127.0.0.1").unwrap(),
            SocketAddrV4::new(Ipv4Addr::LOCALHOST, 1510)
        );
        assert_eq!(parse_server("127.0.0.1:4000").unwrap().port(), 4000);
        for bad in ["", ":1510", "127.0.0.1:x", "127.0.0.1:0", "127.0.0.1:70000"] {
            assert!(parse_server(bad).is_err(), "{bad}");
        }
    }
}
