//! The iceoryx2 settings of an instance's services, in one place for every process: the domain
//! configuration (files named `PREFIX_...`), nodes without iceoryx2's signal handling, and the
//! publish-subscribe and event services opened with [`crate::topology`]'s limits. iceoryx2 refuses
//! to open a service with other settings, so the service and every client open theirs here.

use core::fmt::Debug;

use iceoryx2::node::Node;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::event::PortFactory as EventFactory;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;

use crate::topology;

/// The prefix cannot name an instance's files and services.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("invalid --prefix {prefix:?}: {reason}")]
pub struct DomainError {
    /// The prefix given.
    pub prefix: String,
    /// Why it cannot be used.
    pub reason: String,
}

/// A failure exchanging samples on an iceoryx2 endpoint (loan, send, receive, notify, wait). The
/// service's loop counts these and goes on; the client library returns them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum ExchangeError {
    /// Loaning a sample failed.
    #[error("cannot loan a sample: {0:?}")]
    Loan(iceoryx2::port::LoanError),
    /// Sending failed.
    #[error("cannot send a sample: {0:?}")]
    Send(iceoryx2::port::SendError),
    /// Receiving failed.
    #[error("cannot receive a sample: {0:?}")]
    Receive(iceoryx2::port::ReceiveError),
    /// Notifying failed.
    #[error("cannot notify: {0:?}")]
    Notify(iceoryx2::port::notifier::NotifierNotifyError),
    /// Waiting failed.
    #[error("cannot wait on an event: {0:?}")]
    Wait(iceoryx2::port::listener::ListenerWaitError),
    /// More tracked points than a frame holds (a mocap source's input).
    #[error("{0} tracked points exceed the capacity of a MocapFrame")]
    TooManyPoints(usize),
}

/// The iceoryx2 configuration of the instance `prefix`: files named `PREFIX_...`.
pub fn domain_config(prefix: &str) -> Result<Config, DomainError> {
    let err = |reason: String| DomainError {
        prefix: prefix.to_string(),
        reason,
    };
    topology::check_prefix(prefix).map_err(|e| err(e.to_string()))?;
    let mut config = Config::global_config().clone();
    config.global.prefix =
        FileName::new(format!("{prefix}_").as_bytes()).map_err(|e| err(format!("{e:?}")))?;
    let root = root_path();
    config
        .global
        .set_root_path(&Path::new(root.as_bytes()).map_err(|e| err(format!("{root}: {e:?}")))?);
    Ok(config)
}

/// This user's iceoryx2 directory: iceoryx2's own `/tmp/iceoryx2/` for root, `/tmp/iceoryx2-uUID/`
/// for every other user. iceoryx2 makes its directory 0750, owned by whoever ran first; one
/// directory for all would leave every later user of the machine unable to make a node at all,
/// even in a domain of their own. Each user's processes meet in theirs; another user's are
/// refused by the domain's owner-only files in /dev/shm ([`create_node`] says so).
pub fn root_path() -> String {
    match euid() {
        0 => "/tmp/iceoryx2/".to_string(),
        uid => format!("/tmp/iceoryx2-u{uid}/"),
    }
}

/// This process's effective uid.
pub fn euid() -> u32 {
    // SAFETY: geteuid has no preconditions.
    unsafe { libc::geteuid() }
}

/// The owner of the first of instance `file_prefix`'s files in /dev/shm that is not user `me`'s.
fn other_owner(file_prefix: &str, me: u32) -> Option<(u32, std::path::PathBuf)> {
    use std::os::unix::fs::MetadataExt;
    std::fs::read_dir("/dev/shm")
        .ok()?
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().starts_with(file_prefix))
        .find_map(|e| {
            let uid = e.metadata().ok()?.uid();
            (uid != me).then(|| (uid, e.path()))
        })
}

/// A node named `name` in the domain `config`, with iceoryx2's signal handling off (the process's
/// loop owns SIGINT and SIGTERM, see [`super::signal`]). The error is iceoryx2's, as text.
pub fn create_node(config: &Config, name: &str) -> Result<Node<ipc::Service>, String> {
    let node_name = NodeName::new(name).map_err(|e| format!("{e:?}"))?;
    let node = NodeBuilder::new()
        .name(&node_name)
        .config(config)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>();
    let file_prefix = String::from_utf8_lossy(config.global.prefix.as_bytes()).to_string();
    let root = String::from_utf8_lossy(config.global.root_path().as_bytes()).to_string();
    let me = euid();
    let node = node.map_err(|e| match other_owner(&file_prefix, me) {
        Some((uid, file)) => format!(
            "{e:?}: this instance is another user's (uid {uid} owns {}): a domain's processes \
             all run as its owner; use another --prefix, or run as that user",
            file.display()
        ),
        None => format!("{e:?} (can this user write /dev/shm and {root}?)"),
    })?;
    // A directory made by another user before this one's first node would let them into its
    // domains: refused.
    {
        use std::os::unix::fs::MetadataExt;
        if let Ok(m) = std::fs::metadata(&root) {
            if m.uid() != me {
                return Err(format!(
                    "{root} belongs to uid {}, not to this user (uid {me}): another user made it; \
                     remove it and start again",
                    m.uid()
                ));
            }
        }
    }
    restrict_global_mgmt(&file_prefix);
    Ok(node)
}

/// iceoryx2 0.10 creates the domain's node management segment (`/dev/shm/PREFIX_…global_mgmt`)
/// readable and writable by every user (0666), where every other file of the domain is its
/// owner's alone (0600 segments, 0400 service files under the owner's 0750 [`root_path`]). Another
/// user could open that one file and write into the domain's management state. Each process makes it owner-only (0600) once its
/// node exists: the domain's processes all run as its owner. Files of another owner are left as
/// they are (the change is refused).
pub fn restrict_global_mgmt(file_prefix: &str) {
    use std::os::unix::fs::PermissionsExt;
    let Ok(rd) = std::fs::read_dir("/dev/shm") else {
        return;
    };
    for e in rd.flatten() {
        let name = e.file_name();
        let name = name.to_string_lossy();
        if !(name.starts_with(file_prefix) && name.ends_with(".global_mgmt")) {
            continue;
        }
        if let Ok(m) = e.metadata() {
            if m.permissions().mode() & 0o077 != 0 {
                let _ = std::fs::set_permissions(e.path(), std::fs::Permissions::from_mode(0o600));
            }
        }
    }
}

/// The error of opening or creating a publish-subscribe service.
pub type PubSubError =
    iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenOrCreateError;

/// Opens or creates the publish-subscribe service `sn` with the instance's settings and the given
/// history and subscriber sizes (the one place they are all written).
fn pubsub_with<T: Debug + ZeroCopySend + Copy + 'static>(
    node: &Node<ipc::Service>,
    sn: &ServiceName,
    history: usize,
    max_buffer: usize,
    max_borrowed: usize,
) -> Result<PubSubFactory<ipc::Service, T, ()>, PubSubError> {
    node.service_builder(sn)
        .publish_subscribe::<T>()
        .enable_safe_overflow(true)
        .history_size(history)
        .subscriber_max_buffer_size(max_buffer)
        .subscriber_max_borrowed_samples(max_borrowed)
        .max_publishers(topology::MAX_PUBLISHERS)
        .max_subscribers(topology::MAX_SUBSCRIBERS)
        .max_nodes(topology::MAX_NODES)
        .open_or_create()
}

/// Opens or creates the publish-subscribe service `sn` with the instance's settings.
pub fn open_or_create_pubsub<T: Debug + ZeroCopySend + Copy + 'static>(
    node: &Node<ipc::Service>,
    sn: &ServiceName,
) -> Result<PubSubFactory<ipc::Service, T, ()>, PubSubError> {
    pubsub_with(
        node,
        sn,
        topology::HISTORY_SIZE,
        topology::SUBSCRIBER_MAX_BUFFER_SIZE,
        topology::SUBSCRIBER_MAX_BORROWED_SAMPLES,
    )
}

/// Opens or creates the configuration service `sn` ([`topology::SERVICE_CONFIG`]): as
/// [`open_or_create_pubsub`], with a history of one sample for readers that attach later, each
/// holding one.
pub fn open_or_create_config_pubsub(
    node: &Node<ipc::Service>,
    sn: &ServiceName,
) -> Result<PubSubFactory<ipc::Service, crate::ServiceConfigText, ()>, PubSubError> {
    pubsub_with(node, sn, 1, 1, 1)
}

/// Opens or creates the keyframe service `sn` ([`topology::KEYFRAME`]): as
/// [`open_or_create_pubsub`], without history, [`topology::KEYFRAME_BUFFER_SIZE`] waiting per
/// reader, each holding one.
pub fn open_or_create_keyframe_pubsub(
    node: &Node<ipc::Service>,
    sn: &ServiceName,
) -> Result<PubSubFactory<ipc::Service, crate::Keyframe, ()>, PubSubError> {
    pubsub_with(node, sn, 0, topology::KEYFRAME_BUFFER_SIZE, 1)
}

/// Opens or creates the event service `sn` with the instance's settings (see
/// [`open_or_create_pubsub`]).
pub fn open_or_create_event(
    node: &Node<ipc::Service>,
    sn: &ServiceName,
) -> Result<EventFactory<ipc::Service>, iceoryx2::service::builder::event::EventOpenOrCreateError> {
    node.service_builder(sn)
        .event()
        .max_notifiers(topology::MAX_EVENT_PORTS)
        .max_listeners(topology::MAX_EVENT_PORTS)
        .max_nodes(topology::MAX_NODES)
        .open_or_create()
}
