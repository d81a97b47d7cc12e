//! [`MocapSource`]: the mocap bridge's side. It publishes one [`MocapFrame`] per captured frame, with
//! targets for some of the control points.

use core::time::Duration;

use iceoryx2::node::Node;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::prelude::*;
use shm_types::{topology, MocapFrame, TrackedPoint, MAX_TRACKED_POINTS};

use crate::clock::{monotonic_ns, new_session};
use crate::domain::{AttachError, Domain, IoError};

/// The bridge's attachment to the service.
pub struct MocapSource {
    node: Node<ipc::Service>,
    publisher: Publisher<ipc::Service, MocapFrame, ()>,
    session: u64,
    seq: u64,
    /// When [`MocapSource::housekeeping`] next removes dead nodes (monotonic ns).
    next_cleanup_ns: u64,
}

/// How often [`MocapSource::housekeeping`] removes dead nodes (ns).
const CLEANUP_INTERVAL_NS: u64 = 1_000_000_000;

impl MocapSource {
    /// Attaches a bridge to the instance `domain` (removing dead nodes first, as a crashed bridge
    /// holds the one publisher slot until then).
    pub fn attach(domain: &Domain) -> Result<MocapSource, AttachError> {
        let node = domain.node("manikin-mocap")?;
        Domain::cleanup_dead_nodes(&node, Duration::from_millis(50));
        let mut attempt = 0;
        let publisher = loop {
            match domain.publisher::<MocapFrame>(&node, topology::MOCAP_FRAME) {
                Ok(p) => break p,
                Err(_) if attempt < 20 => {
                    attempt += 1;
                    std::thread::sleep(Duration::from_millis(2));
                    Domain::cleanup_dead_nodes(&node, Duration::from_millis(10));
                }
                Err(e) => return Err(e),
            }
        };
        Ok(MocapSource {
            node,
            publisher,
            session: new_session(),
            seq: 0,
            // attach has just cleaned up: the next one is due a second from now.
            next_cleanup_ns: monotonic_ns() + CLEANUP_INTERVAL_NS,
        })
    }

    /// Publishes a frame of `points` (at most [`MAX_TRACKED_POINTS`]); returns its `seq`.
    pub fn publish(
        &mut self,
        source_time_ns: u64,
        points: &[TrackedPoint],
    ) -> Result<u64, IoError> {
        if points.len() > MAX_TRACKED_POINTS {
            return Err(IoError::TooManyPoints(points.len()));
        }
        self.seq += 1;
        let mut frame = MocapFrame {
            seq: self.seq,
            timestamp_ns: monotonic_ns(),
            session: self.session,
            source_time_ns,
            count: points.len() as u32,
            ..MocapFrame::default()
        };
        frame.points[..points.len()].copy_from_slice(points);
        self.publish_raw(&frame)?;
        Ok(self.seq)
    }

    /// Publishes a frame exactly as given (tests of the service's validation use this).
    pub fn publish_raw(&self, frame: &MocapFrame) -> Result<(), IoError> {
        let sample = self.publisher.loan_uninit().map_err(IoError::Loan)?;
        sample.write_payload(*frame).send().map_err(IoError::Send)?;
        Ok(())
    }

    /// The session id of this source's frames.
    pub fn session(&self) -> u64 {
        self.session
    }

    /// Removes dead nodes of crashed processes once a second (as `DeviceLink::housekeeping`); call
    /// from the publishing loop with the monotonic time, cheap when not due. Returns how many it
    /// removed.
    pub fn housekeeping(&mut self, now_ns: u64) -> u64 {
        if now_ns < self.next_cleanup_ns {
            return 0;
        }
        self.next_cleanup_ns = now_ns + CLEANUP_INTERVAL_NS;
        Domain::cleanup_dead_nodes(&self.node, Duration::ZERO)
    }
}

/// The wire pose of a pose: the service's conversion.
pub use engine::wire::pose_to_wire as to_wire_pose;

/// The wire form of point `i`'s (index into [`crate::motion::POINTS`]) target.
pub fn tracked_point(i: usize, t: &engine::control::Target) -> TrackedPoint {
    TrackedPoint {
        point: i as u32,
        reserved: 0,
        pose: to_wire_pose(&t.pose),
        twist: [
            t.twist[0], t.twist[1], t.twist[2], t.twist[3], t.twist[4], t.twist[5],
        ],
        weight: t.weight.clamp(0.0, 1.0),
    }
}

/// A retargeted motion played in real time: the targets of every driven point at any play time,
/// once or looping, resampled from the file's frames (cubic Hermite positions, SLERP rotations),
/// twists by central finite differences.
///
/// Play time `t` runs from 0: the lead-in (the manikin's start poses blend to the motion's first
/// frame), then the motion. When looping, each further pass starts with a return of the same length
/// from the motion's last frame to its first (smoothstep, SLERP), so the targets never jump; a
/// wrapping clip's root walks back to where it started rather than advancing forever.
#[derive(Debug, Clone)]
pub struct Playback {
    /// The tracked points of the motion, in the manikin's world (Z up).
    pub motion: crate::motion::Motion,
    /// How the motion's points become the manikin's targets (scaling, lead-in, foot locks).
    pub retarget: crate::retarget::Retarget,
    /// Play the motion again and again (each pass after a return to its first frame), not once.
    pub looping: bool,
    /// Half the finite-difference interval of the twists (s).
    pub fd_half_step_s: f64,
}

impl Playback {
    /// A playback from play time 0, twists by central differences over ±2.5 ms.
    pub fn new(
        motion: crate::motion::Motion,
        retarget: crate::retarget::Retarget,
        looping: bool,
    ) -> Playback {
        Playback {
            motion,
            retarget,
            looping,
            fd_half_step_s: 2.5e-3,
        }
    }

    fn lead(&self) -> f64 {
        self.retarget.cfg.lead_in_s.max(0.0)
    }

    /// Play time of the end of the first pass (lead-in plus motion), s.
    pub fn first_pass_s(&self) -> f64 {
        self.retarget.end_time(&self.motion)
    }

    /// True once a non-looping playback has played everything.
    pub fn finished(&self, t: f64) -> bool {
        !self.looping && t > self.first_pass_s()
    }

    /// Which pass play time `t` is in (0 for the first).
    pub fn pass(&self, t: f64) -> u64 {
        let end = self.first_pass_s();
        let len = self.lead() + self.motion.duration();
        if !self.looping || t <= end || len <= 0.0 {
            0
        } else {
            ((t - end) / len).floor() as u64 + 1
        }
    }

    /// Pose of point `i` at play time `t` (floor applied), and how far the floor raised it (m).
    pub fn pose(&self, i: usize, t: f64) -> Option<(crate::motion::Pose, f64)> {
        let rt = &self.retarget;
        let end = self.first_pass_s();
        let t = if t.is_finite() { t.max(0.0) } else { 0.0 };
        if !self.looping || t <= end {
            return rt.pose_at(&self.motion, i, t.min(end));
        }
        let lead = self.lead();
        let len = lead + self.motion.duration();
        if len <= 0.0 {
            return rt.pose_at(&self.motion, i, end);
        }
        let tau = (t - end).rem_euclid(len);
        if tau >= lead {
            return rt.pose_at(&self.motion, i, tau);
        }
        let (a, la) = rt.pose_at(&self.motion, i, end)?;
        let (b, lb) = rt.pose_at(&self.motion, i, lead)?;
        let u = (tau / lead).clamp(0.0, 1.0);
        let s = u * u * (3.0 - 2.0 * u);
        let pos = a.translation.vector.lerp(&b.translation.vector, s);
        Some((
            crate::motion::Pose::from_parts(
                nalgebra::Translation3::from(pos),
                crate::motion::slerp(&a.rotation, &b.rotation, s),
            ),
            la + (lb - la) * s,
        ))
    }

    /// Target of point `i` at play time `t` (`None` when the motion does not drive it), and the
    /// floor's lift (m).
    pub fn target(&self, i: usize, t: f64) -> Option<(engine::control::Target, f64)> {
        let (pose, lift) = self.pose(i, t)?;
        let h = self.fd_half_step_s;
        let (ta, tb) = ((t - h).max(0.0), t + h);
        let tb = if self.looping {
            tb
        } else {
            tb.min(self.first_pass_s())
        };
        let mut twist = engine::math::Vec6::zeros();
        if tb > ta {
            let (a, _) = self.pose(i, ta)?;
            let (b, _) = self.pose(i, tb)?;
            let v = (b.translation.vector - a.translation.vector) / (tb - ta);
            let w = engine::math::so3_log(&(b.rotation * a.rotation.inverse())) / (tb - ta);
            twist = engine::math::Vec6::new(v.x, v.y, v.z, w.x, w.y, w.z);
        }
        Some((
            engine::control::Target {
                pose,
                twist,
                weight: 1.0,
            },
            lift,
        ))
    }

    /// The frame at play time `t`: every driven point whose `wanted[i]` is true.
    pub fn frame(&self, t: f64, wanted: &[bool; 6], out: &mut Vec<TrackedPoint>) {
        out.clear();
        for (i, w) in wanted.iter().enumerate() {
            if !w {
                continue;
            }
            if let Some((tg, _)) = self.target(i, t) {
                if tg.is_valid() {
                    out.push(tracked_point(i, &tg));
                }
            }
        }
    }
}

/// How far a live line's `t` may run ahead of its arrival, relative to the previous line, s.
pub const MAX_LIVE_T_LEAD_S: f64 = 1.0;

/// Live tracked poses, one JSON line at a time (schema in [`crate::live`]; `t` may be left out, then
/// the arrival time is used). Keeps the counts of good and refused lines.
#[derive(Debug, Clone)]
pub struct LiveInput {
    /// The interpolating buffer of the newest frames.
    pub buffer: crate::live::LiveBuffer,
    /// The input's name in messages (`stdin`, `udp:127.0.0.1:9000`).
    pub source: String,
    /// Lines parsed and taken.
    pub good_lines: u64,
    /// Lines refused (blank lines are neither good nor bad).
    pub bad_lines: u64,
    /// The last good line's `t` and arrival time (s).
    last_t: Option<(f64, f64)>,
}

impl LiveInput {
    /// `source` names the input in messages (`stdin`, `udp:127.0.0.1:9000`).
    pub fn new(source: &str, timeout_s: f64, fade_s: f64) -> LiveInput {
        LiveInput {
            buffer: crate::live::LiveBuffer::new(timeout_s, fade_s),
            source: source.to_string(),
            good_lines: 0,
            bad_lines: 0,
            last_t: None,
        }
    }

    /// Takes one line received at `arrival_s` (the bridge's clock, s). A blank line is skipped
    /// (`Ok(None)`); a good one gives the frame to publish: its time (s) and the targets of every
    /// point seen so far (the buffer's hold and fade for those this line leaves out). A bad one is
    /// counted and its reason returned, with the line number.
    pub fn line(
        &mut self,
        text: &str,
        line: usize,
        arrival_s: f64,
        out: &mut Vec<TrackedPoint>,
    ) -> Result<Option<f64>, crate::motion::MotionError> {
        let text = text.trim();
        if text.is_empty() {
            return Ok(None);
        }
        let f = self
            .parse(text, line, arrival_s)
            .inspect_err(|_| self.bad_lines += 1)?;
        self.take(&f, arrival_s, out);
        Ok(Some(f.t))
    }

    /// Takes one frame of a non-text source (NatNet) received at `arrival_s` (the bridge's
    /// clock, s), with the same checks, counts and buffer as [`LiveInput::line`]: a good frame
    /// fills `out` with the targets of every point seen so far and counts as a good line; a bad
    /// one is counted as a refused line and its reason returned (the caller names the frame).
    pub fn frame(
        &mut self,
        f: &crate::live::LiveFrame,
        arrival_s: f64,
        out: &mut Vec<TrackedPoint>,
    ) -> Result<(), String> {
        self.check(f, arrival_s)
            .inspect_err(|_| self.bad_lines += 1)?;
        self.take(f, arrival_s, out);
        Ok(())
    }

    /// Forgets the source's clock and the buffered poses: the next frame is taken as a first one
    /// whatever its time (a restarted NatNet server starts its clock again). The counts stay.
    pub fn restart(&mut self) {
        self.last_t = None;
        self.buffer = crate::live::LiveBuffer::new(self.buffer.timeout_s, self.buffer.fade_s);
    }

    /// Counts a checked frame, buffers it and fills `out` (see [`LiveInput::line`]).
    fn take(&mut self, f: &crate::live::LiveFrame, arrival_s: f64, out: &mut Vec<TrackedPoint>) {
        self.good_lines += 1;
        self.last_t = Some((f.t, arrival_s));
        self.buffer.push(f);
        out.clear();
        for i in 0..crate::motion::POINTS.len() {
            if let Some(tg) = self.buffer.target(i, f.t) {
                if tg.is_valid() {
                    out.push(tracked_point(i, &tg));
                }
            }
        }
    }

    fn parse(
        &self,
        text: &str,
        line: usize,
        arrival_s: f64,
    ) -> Result<crate::live::LiveFrame, crate::motion::MotionError> {
        let err = |r: String| crate::motion::MotionError::at(&self.source, line, r);
        let mut v: serde_json::Value =
            serde_json::from_str(text).map_err(|e| err(format!("not valid JSON: {e}")))?;
        let obj = v
            .as_object_mut()
            .ok_or_else(|| err("a line must be one JSON object".into()))?;
        if let Some(k) = obj
            .keys()
            .find(|k| !matches!(k.as_str(), "t" | "points"))
            .cloned()
        {
            return Err(err(format!(
                "unknown key `{k}` (a line has `points` and an optional `t`)"
            )));
        }
        if !obj.contains_key("t") {
            obj.insert("t".into(), serde_json::json!(arrival_s));
        }
        let f = crate::live::parse_line(&v.to_string(), &self.source, line)?;
        self.check(&f, arrival_s).map_err(err)?;
        Ok(f)
    }

    /// What is wrong with a parsed frame received at `arrival_s`, if anything: its time not after
    /// the previous frame's or too far ahead of it, a position beyond
    /// [`shm_types::validate::MAX_TARGET_DISTANCE_M`], no point at all.
    fn check(&self, f: &crate::live::LiveFrame, arrival_s: f64) -> Result<(), String> {
        if let Some((last, last_arrival)) = self.last_t {
            if f.t <= last {
                return Err(format!(
                    "`t` {} is not after the previous frame's {}",
                    f.t, last
                ));
            }
            // A sender's clock runs with ours: `t` may not run ahead of the time between the two
            // arrivals by more than MAX_LIVE_T_LEAD_S (one absurd `t` would otherwise make every
            // later line's `t` "not after the previous one").
            let lead = (f.t - last) - (arrival_s - last_arrival);
            if lead > MAX_LIVE_T_LEAD_S {
                return Err(format!(
                    "`t` {} is {lead:.3} s ahead of the previous frame's {last} plus the time \
                     between their arrivals (at most {MAX_LIVE_T_LEAD_S} s)",
                    f.t
                ));
            }
        }
        if let Some(p) = f
            .points
            .iter()
            .flatten()
            .find(|p| p.translation.vector.norm() > shm_types::validate::MAX_TARGET_DISTANCE_M)
        {
            return Err(format!(
                "a position {:?} m is farther than {} m from the origin",
                p.translation.vector.as_slice(),
                shm_types::validate::MAX_TARGET_DISTANCE_M
            ));
        }
        if f.points.iter().all(|p| p.is_none()) {
            return Err("`points` is empty".into());
        }
        Ok(())
    }
}
