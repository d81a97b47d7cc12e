//! [`Reader`]: a latest-sample reader for watchers, viewers and recorders. Its subscriber buffers
//! one sample with safe overflow (`subscriber_max_buffer_size(1)`), so however slowly it reads, the
//! publisher never waits and the reader sees only the newest sample. A buffered one
//! ([`Reader::attach_buffered`], [`Reader::oldest`]) sees every sample of a window.

use core::fmt::Debug;
use core::time::Duration;

use iceoryx2::node::Node;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use shm_types::{topology, AvatarState, DeviceState, Diagnostics, WrenchCommand};

use crate::clock::monotonic_ns;
use crate::domain::{AttachError, Domain, IoError};

/// Reads the newest sample of one service.
pub struct Reader<T: Debug + ZeroCopySend + Copy + 'static> {
    // Field order: the subscriber is dropped before its node.
    subscriber: Subscriber<ipc::Service, T, ()>,
    node: Node<ipc::Service>,
    last: Option<T>,
}

impl<T: Debug + ZeroCopySend + Copy + 'static> Reader<T> {
    /// A reader of the sample service `leaf` of [`topology`] in `domain`.
    pub fn attach(domain: &Domain, leaf: &str, node_name: &str) -> Result<Reader<T>, AttachError> {
        let node = domain.node(node_name)?;
        let subscriber = domain.subscriber::<T>(&node, leaf)?;
        Ok(Reader {
            subscriber,
            node,
            last: None,
        })
    }

    /// A reader of `leaf` whose subscriber buffers up to `buffer` samples (at most
    /// [`topology::SUBSCRIBER_MAX_BUFFER_SIZE`]): read with [`Reader::oldest`] it sees every
    /// sample as long as it drains them faster than `buffer` arrive; when it does not, the oldest
    /// are dropped (the publisher never waits) and the samples' seqs show the gap.
    pub fn attach_buffered(
        domain: &Domain,
        leaf: &str,
        node_name: &str,
        buffer: usize,
    ) -> Result<Reader<T>, AttachError> {
        let node = domain.node(node_name)?;
        let subscriber = domain.subscriber_with_buffer::<T>(&node, leaf, buffer)?;
        Ok(Reader {
            subscriber,
            node,
            last: None,
        })
    }

    /// The oldest sample waiting, if any (for a reader made by [`Reader::attach_buffered`]).
    pub fn oldest(&mut self) -> Result<Option<T>, IoError> {
        let s = self
            .subscriber
            .receive()
            .map_err(IoError::Receive)?
            .map(|sample| *sample.payload());
        if s.is_some() {
            self.last = s;
        }
        Ok(s)
    }

    /// The newest sample that arrived since the last call, if any (older ones were overwritten).
    pub fn latest(&mut self) -> Result<Option<T>, IoError> {
        let mut newest = None;
        while let Some(sample) = self.subscriber.receive().map_err(IoError::Receive)? {
            newest = Some(*sample.payload());
        }
        if newest.is_some() {
            self.last = newest;
        }
        Ok(newest)
    }

    /// Like [`Reader::latest`], also returning how many samples were waiting (1 when the reader
    /// keeps only the newest; a sample arriving during the drain can make it 2).
    pub fn latest_counted(&mut self) -> Result<(Option<T>, usize), IoError> {
        let mut newest = None;
        let mut n = 0;
        while let Some(sample) = self.subscriber.receive().map_err(IoError::Receive)? {
            newest = Some(*sample.payload());
            n += 1;
        }
        if newest.is_some() {
            self.last = newest;
        }
        Ok((newest, n))
    }

    /// Waits up to `timeout` for a new sample, polling every `poll`.
    pub fn wait_latest(&mut self, timeout: Duration, poll: Duration) -> Result<Option<T>, IoError> {
        let end = monotonic_ns() + timeout.as_nanos() as u64;
        loop {
            if let Some(s) = self.latest()? {
                return Ok(Some(s));
            }
            if monotonic_ns() >= end {
                return Ok(None);
            }
            std::thread::sleep(poll);
        }
    }

    /// The last sample ever read.
    pub fn last(&self) -> Option<&T> {
        self.last.as_ref()
    }

    /// The node (for dead-node cleanup by a watcher).
    pub fn node(&self) -> &Node<ipc::Service> {
        &self.node
    }
}

impl Reader<AvatarState> {
    /// A reader of the service's AvatarState.
    pub fn avatar(domain: &Domain) -> Result<Self, AttachError> {
        Reader::attach(domain, topology::AVATAR_STATE, "manikin-avatar-reader")
    }
}

impl Reader<Diagnostics> {
    /// A reader of the service's Diagnostics.
    pub fn diagnostics(domain: &Domain) -> Result<Self, AttachError> {
        Reader::attach(domain, topology::DIAGNOSTICS, "manikin-diagnostics-reader")
    }
}

impl Reader<DeviceState> {
    /// A reader of the driver's DeviceState (a monitor, not the service).
    pub fn device_state(domain: &Domain) -> Result<Self, AttachError> {
        Reader::attach(domain, topology::DEVICE_STATE, "manikin-device-monitor")
    }
}

impl Reader<WrenchCommand> {
    /// A reader of the service's WrenchCommand (a monitor, not the driver).
    pub fn wrench_command(domain: &Domain) -> Result<Self, AttachError> {
        Reader::attach(domain, topology::WRENCH_COMMAND, "manikin-command-monitor")
    }
}
