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
}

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

    /// Removes dead nodes of crashed processes; returns how many.
    pub fn cleanup_dead_nodes(&self) -> u64 {
        Domain::cleanup_dead_nodes(&self.node, Duration::ZERO)
    }
}
