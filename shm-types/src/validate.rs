//! Validation of received samples, shared by every process: finite values, unit quaternions, counts
//! within capacity, known point ids, weights in range, and sequence numbers that only go up within a
//! publisher's session. A sample that fails is rejected whole and counted; the reader keeps using its
//! last valid sample.

use crate::{DeviceState, MocapFrame, Pose, WrenchCommand, MAX_TRACKED_POINTS};

/// How far a quaternion's norm may be from 1 (mocap sources quantise; the reader renormalises).
pub const UNIT_QUATERNION_TOLERANCE: f64 = 1e-3;

/// Farthest a mocap target may be from the world's origin, m: a capture volume is tens of metres,
/// so a target farther away is a broken source, not a pose (its spring force would be absurd).
pub const MAX_TARGET_DISTANCE_M: f64 = 100.0;
/// Fastest a mocap target may move, m/s (a thrown ball is 40 m/s; a hand rarely exceeds 10).
pub const MAX_TARGET_SPEED_M_PER_S: f64 = 50.0;
/// Fastest a mocap target may turn, rad/s (a wrist turns at tens; a bridge's finite difference
/// over a marker flip of a quarter turn in one 10 ms frame gives 157).
pub const MAX_TARGET_ANGULAR_SPEED_RAD_PER_S: f64 = 1000.0;

/// Why a sample was rejected.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Rejection {
    /// A NaN or infinite value.
    NonFinite,
    /// A count beyond the array's capacity.
    CountOutOfRange,
    /// A point id that is not one of [`crate::point`].
    UnknownPoint,
    /// A quaternion whose norm differs from 1 by more than [`UNIT_QUATERNION_TOLERANCE`].
    NonUnitQuaternion,
    /// A sequence number not greater than the last accepted one of the same session.
    SequenceNotIncreasing,
    /// A weight outside `0..=1`, or another field out of its range.
    OutOfRange,
}

impl Rejection {
    /// A short description, for messages.
    pub fn as_str(self) -> &'static str {
        match self {
            Rejection::NonFinite => "a value is NaN or infinite",
            Rejection::CountOutOfRange => "a count exceeds its capacity",
            Rejection::UnknownPoint => "a point id is unknown",
            Rejection::NonUnitQuaternion => "a quaternion is not of unit norm",
            Rejection::SequenceNotIncreasing => "the sequence number went back",
            Rejection::OutOfRange => "a field is out of its range",
        }
    }
}

impl core::fmt::Display for Rejection {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// All values finite.
pub fn finite(values: &[f64]) -> Result<(), Rejection> {
    if values.iter().all(|v| v.is_finite()) {
        Ok(())
    } else {
        Err(Rejection::NonFinite)
    }
}

/// A finite quaternion of unit norm (within [`UNIT_QUATERNION_TOLERANCE`]).
pub fn unit_quaternion(q: &[f64; 4]) -> Result<(), Rejection> {
    finite(q)?;
    // Squared norm against squared bounds: `core` has no `sqrt`.
    let norm2 = q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3];
    let (lo, hi) = (
        1.0 - UNIT_QUATERNION_TOLERANCE,
        1.0 + UNIT_QUATERNION_TOLERANCE,
    );
    if (lo * lo..=hi * hi).contains(&norm2) {
        Ok(())
    } else {
        Err(Rejection::NonUnitQuaternion)
    }
}

/// A finite position and a unit quaternion.
pub fn pose(p: &Pose) -> Result<(), Rejection> {
    finite(&p.position_m)?;
    unit_quaternion(&p.rotation_xyzw)
}

/// `count` within `capacity`.
pub fn count_within(count: u32, capacity: usize) -> Result<(), Rejection> {
    if (count as usize) <= capacity {
        Ok(())
    } else {
        Err(Rejection::CountOutOfRange)
    }
}

/// A mocap frame's content (not its sequence number: see [`SequenceTracker`]).
pub fn mocap_frame(f: &MocapFrame) -> Result<(), Rejection> {
    count_within(f.count, MAX_TRACKED_POINTS)?;
    let points = &f.points[..f.count as usize];
    for (i, p) in points.iter().enumerate() {
        if crate::point::name_of(p.point).is_none() {
            return Err(Rejection::UnknownPoint);
        }
        pose(&p.pose)?;
        finite(&p.twist)?;
        finite(&[p.weight])?;
        if !(0.0..=1.0).contains(&p.weight) {
            return Err(Rejection::OutOfRange);
        }
        // Finite but absurd: beyond any capture volume, or faster than a body moves.
        let sq = |v: &[f64]| v.iter().map(|x| x * x).sum::<f64>();
        if sq(&p.pose.position_m) > MAX_TARGET_DISTANCE_M * MAX_TARGET_DISTANCE_M
            || sq(&p.twist[..3]) > MAX_TARGET_SPEED_M_PER_S * MAX_TARGET_SPEED_M_PER_S
            || sq(&p.twist[3..])
                > MAX_TARGET_ANGULAR_SPEED_RAD_PER_S * MAX_TARGET_ANGULAR_SPEED_RAD_PER_S
        {
            return Err(Rejection::OutOfRange);
        }
        // A point twice in one frame has no one target.
        if points[..i].iter().any(|q| q.point == p.point) {
            return Err(Rejection::OutOfRange);
        }
    }
    Ok(())
}

/// A device state's content.
pub fn device_state(s: &DeviceState) -> Result<(), Rejection> {
    pose(&s.pose)?;
    finite(&s.twist)?;
    finite(&s.applied_wrench)?;
    if s.period_ns == 0 {
        return Err(Rejection::OutOfRange);
    }
    Ok(())
}

/// A wrench command's content.
pub fn wrench_command(c: &WrenchCommand) -> Result<(), Rejection> {
    finite(&c.wrench)?;
    finite(&[c.port_energy_j, c.passivity_alpha])?;
    pose(&c.hand_pose)
}

/// Checks that sequence numbers only go up within a publisher's session. A new session (a restarted
/// publisher) starts afresh.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct SequenceTracker {
    last: Option<(u64, u64)>,
}

impl SequenceTracker {
    /// A tracker that has accepted nothing yet.
    pub const fn new() -> Self {
        SequenceTracker { last: None }
    }

    /// Whether `(session, seq)` may follow the last accepted sample.
    pub fn check(&self, session: u64, seq: u64) -> Result<(), Rejection> {
        match self.last {
            Some((s, last)) if s == session && seq <= last => Err(Rejection::SequenceNotIncreasing),
            _ => Ok(()),
        }
    }

    /// Records `(session, seq)` as accepted.
    pub fn commit(&mut self, session: u64, seq: u64) {
        self.last = Some((session, seq));
    }

    /// `check` then `commit`.
    pub fn accept(&mut self, session: u64, seq: u64) -> Result<(), Rejection> {
        self.check(session, seq)?;
        self.commit(session, seq);
        Ok(())
    }

    /// The last accepted `(session, seq)`.
    pub fn last(&self) -> Option<(u64, u64)> {
        self.last
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{point, TrackedPoint};

    fn frame() -> MocapFrame {
        let mut f = MocapFrame {
            count: 2,
            ..MocapFrame::default()
        };
        f.points[0] = TrackedPoint {
            point: point::HEAD,
            weight: 1.0,
            ..TrackedPoint::INACTIVE
        };
        f.points[1] = TrackedPoint {
            point: point::LEFT_HAND,
            weight: 0.5,
            ..TrackedPoint::INACTIVE
        };
        f
    }

    #[test]
    fn a_valid_frame_passes() {
        assert_eq!(mocap_frame(&frame()), Ok(()));
        assert_eq!(device_state(&DeviceState::default()), Ok(()));
        assert_eq!(wrench_command(&WrenchCommand::default()), Ok(()));
    }

    #[test]
    fn nan_is_rejected() {
        let mut f = frame();
        f.points[1].twist[4] = f64::NAN;
        assert_eq!(mocap_frame(&f), Err(Rejection::NonFinite));
        let mut s = DeviceState::default();
        s.pose.position_m[0] = f64::INFINITY;
        assert_eq!(device_state(&s), Err(Rejection::NonFinite));
        let mut c = WrenchCommand::default();
        c.wrench[0] = f64::NAN;
        assert_eq!(wrench_command(&c), Err(Rejection::NonFinite));
    }

    #[test]
    fn entries_beyond_the_count_are_ignored() {
        let mut f = frame();
        f.points[5].twist[0] = f64::NAN;
        assert_eq!(mocap_frame(&f), Ok(()));
    }

    #[test]
    fn counts_beyond_capacity_and_unknown_points_are_rejected() {
        let mut f = frame();
        f.count = MAX_TRACKED_POINTS as u32 + 1;
        assert_eq!(mocap_frame(&f), Err(Rejection::CountOutOfRange));
        let mut f = frame();
        f.points[0].point = 17;
        assert_eq!(mocap_frame(&f), Err(Rejection::UnknownPoint));
    }

    #[test]
    fn non_unit_quaternions_are_rejected() {
        let mut f = frame();
        f.points[0].pose.rotation_xyzw = [0.0, 0.0, 0.0, 1.01];
        assert_eq!(mocap_frame(&f), Err(Rejection::NonUnitQuaternion));
        f.points[0].pose.rotation_xyzw = [0.0, 0.0, 0.0, 1.0005];
        assert_eq!(mocap_frame(&f), Ok(()));
        let mut s = DeviceState::default();
        s.pose.rotation_xyzw = [0.0; 4];
        assert_eq!(device_state(&s), Err(Rejection::NonUnitQuaternion));
    }

    #[test]
    fn weights_out_of_range_are_rejected() {
        let mut f = frame();
        f.points[0].weight = 1.5;
        assert_eq!(mocap_frame(&f), Err(Rejection::OutOfRange));
    }

    #[test]
    fn absurd_targets_and_duplicate_points_are_rejected() {
        for (i, x) in [(0, 100.1), (1, -1e6), (2, 1e300)] {
            let mut f = frame();
            f.points[0].pose.position_m[i] = x;
            assert_eq!(mocap_frame(&f), Err(Rejection::OutOfRange), "{x}");
        }
        let mut f = frame();
        f.points[0].pose.position_m = [99.0, 0.0, 0.0];
        assert_eq!(mocap_frame(&f), Ok(()));
        let mut f = frame();
        f.points[1].twist[2] = 50.1;
        assert_eq!(mocap_frame(&f), Err(Rejection::OutOfRange));
        let mut f = frame();
        f.points[1].twist[5] = -1000.1;
        assert_eq!(mocap_frame(&f), Err(Rejection::OutOfRange));
        let mut f = frame();
        f.points[1].twist = [49.0, 0.0, 0.0, 0.0, 999.0, 0.0];
        assert_eq!(mocap_frame(&f), Ok(()));
        let mut f = frame();
        f.points[1].point = f.points[0].point;
        assert_eq!(mocap_frame(&f), Err(Rejection::OutOfRange));
    }

    #[test]
    fn sequences_only_go_up_within_a_session() {
        let mut t = SequenceTracker::new();
        assert_eq!(t.accept(7, 1), Ok(()));
        assert_eq!(t.accept(7, 3), Ok(()));
        assert_eq!(t.accept(7, 3), Err(Rejection::SequenceNotIncreasing));
        assert_eq!(t.accept(7, 2), Err(Rejection::SequenceNotIncreasing));
        assert_eq!(t.last(), Some((7, 3)));
        // A restarted publisher has a new session and starts again from 1.
        assert_eq!(t.accept(8, 1), Ok(()));
    }
}
