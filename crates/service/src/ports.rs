//! The service's iceoryx2 ports, and the only service-side module that touches iceoryx2. It opens the
//! instance's services with the shared settings of [`shm_types::topology`] (so the driver, the bridge
//! and watchers may start before or after the service), holds the instance lock that refuses a second
//! service of the same prefix, and exposes newest-sample reads and publishes that do not allocate.

use core::fmt::Debug;
use core::time::Duration;

use crate::runloop::in_port_call;
use iceoryx2::node::Node;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::event::PortFactory as EventFactory;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;
use shm_types::{topology, AvatarState, DeviceState, Diagnostics, MocapFrame, WrenchCommand};

/// Why the ports could not be opened.
#[derive(Debug, thiserror::Error)]
pub enum PortsError {
    /// The prefix cannot name files and services.
    #[error("invalid --prefix {prefix:?}: {reason}")]
    Prefix {
        /// The prefix given.
        prefix: String,
        /// Why.
        reason: String,
    },
    /// Another manikin service of this prefix is running.
    #[error(
        "another manikin service is already running with --prefix {prefix:?} (it holds {service:?}); \
         stop it first, or start this one with another --prefix"
    )]
    AlreadyRunning {
        /// The prefix.
        prefix: String,
        /// The lock service.
        service: String,
    },
    /// iceoryx2 refused to create a node, a service or a port.
    #[error("cannot open {what} {service:?}: {detail}")]
    Iceoryx {
        /// `node`, `service`, `publisher`, ...
        what: &'static str,
        /// The full service (or domain) name.
        service: String,
        /// iceoryx2's error and a hint.
        detail: String,
    },
}

/// A failure exchanging samples; the loop counts these, it does not stop on them. The client
/// library's ports report the same (`client::IoError`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum PortError {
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

/// Every port of the running service.
pub struct Ports {
    // Ports first: fields drop in order, ports before their services and node.
    device_subscriber: Subscriber<ipc::Service, DeviceState, ()>,
    device_listener: Listener<ipc::Service>,
    mocap_subscriber: Subscriber<ipc::Service, MocapFrame, ()>,
    command_publisher: Publisher<ipc::Service, WrenchCommand, ()>,
    command_notifier: Notifier<ipc::Service>,
    avatar_publisher: Publisher<ipc::Service, AvatarState, ()>,
    diagnostics_publisher: Publisher<ipc::Service, Diagnostics, ()>,
    _device: PubSubFactory<ipc::Service, DeviceState, ()>,
    _device_event: EventFactory<ipc::Service>,
    _mocap: PubSubFactory<ipc::Service, MocapFrame, ()>,
    _command: PubSubFactory<ipc::Service, WrenchCommand, ()>,
    _command_event: EventFactory<ipc::Service>,
    _avatar: PubSubFactory<ipc::Service, AvatarState, ()>,
    _diagnostics: PubSubFactory<ipc::Service, Diagnostics, ()>,
    _lock: EventFactory<ipc::Service>,
    node: Node<ipc::Service>,
    prefix: String,
    dead_nodes_cleaned_at_start: u64,
}

/// A wire pose as an isometry (the quaternion renormalised; validation has bounded its norm).
pub fn pose_from_wire(p: &shm_types::Pose) -> nalgebra::Isometry3<f64> {
    let [x, y, z, w] = p.rotation_xyzw;
    nalgebra::Isometry3::from_parts(
        nalgebra::Translation3::new(p.position_m[0], p.position_m[1], p.position_m[2]),
        nalgebra::UnitQuaternion::new_normalize(nalgebra::Quaternion::new(w, x, y, z)),
    )
}

/// The wire form of a pose (nalgebra's quaternion coordinates are already `[x, y, z, w]`).
pub fn pose_to_wire(p: &nalgebra::Isometry3<f64>) -> shm_types::Pose {
    let (t, q) = (p.translation.vector, p.rotation.coords);
    shm_types::Pose {
        position_m: [t.x, t.y, t.z],
        rotation_xyzw: [q[0], q[1], q[2], q[3]],
    }
}

/// The iceoryx2 configuration of the instance `prefix`: files named `PREFIX_...`.
pub fn domain_config(prefix: &str) -> Result<Config, PortsError> {
    topology::check_prefix(prefix).map_err(|e| PortsError::Prefix {
        prefix: prefix.to_string(),
        reason: e.to_string(),
    })?;
    let mut config = Config::global_config().clone();
    config.global.prefix =
        FileName::new(format!("{prefix}_").as_bytes()).map_err(|e| PortsError::Prefix {
            prefix: prefix.to_string(),
            reason: format!("{e:?}"),
        })?;
    Ok(config)
}

/// A node of the instance `prefix`, with iceoryx2's signal handling off (the run loop owns SIGINT
/// and SIGTERM).
pub fn domain_node(prefix: &str, name: &str) -> Result<Node<ipc::Service>, PortsError> {
    let config = domain_config(prefix)?;
    let err = |detail: String| PortsError::Iceoryx {
        what: "node",
        service: prefix.to_string(),
        detail,
    };
    let node_name = NodeName::new(name).map_err(|e| err(format!("{e:?}")))?;
    NodeBuilder::new()
        .name(&node_name)
        .config(&config)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(|e| {
            err(format!(
                "{e:?} (can this user write /dev/shm and /tmp/iceoryx2?)"
            ))
        })
}

/// Removes the resources of dead nodes of crashed processes; returns how many were removed.
pub fn cleanup_dead_nodes(node: &Node<ipc::Service>) -> u64 {
    node.try_cleanup_dead_nodes().cleanups
}

fn name(prefix: &str, leaf: &str) -> Result<(String, ServiceName), PortsError> {
    let full = format!("{prefix}/{leaf}");
    let sn = ServiceName::new(&full).map_err(|e| PortsError::Iceoryx {
        what: "service",
        service: full.clone(),
        detail: format!("{e:?}"),
    })?;
    Ok((full, sn))
}

/// Opens or creates the publish-subscribe service `sn` with the instance's settings
/// (`shm_types::topology`). Every process opens its services through this one function (the
/// client library too): iceoryx2 refuses to open a service with other settings.
pub fn open_or_create_pubsub<T: Debug + ZeroCopySend + Copy + 'static>(
    node: &Node<ipc::Service>,
    sn: &ServiceName,
) -> Result<
    PubSubFactory<ipc::Service, T, ()>,
    iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenOrCreateError,
> {
    node.service_builder(sn)
        .publish_subscribe::<T>()
        .enable_safe_overflow(true)
        .history_size(topology::HISTORY_SIZE)
        .subscriber_max_buffer_size(topology::SUBSCRIBER_BUFFER_SIZE)
        .subscriber_max_borrowed_samples(topology::SUBSCRIBER_MAX_BORROWED_SAMPLES)
        .max_publishers(topology::MAX_PUBLISHERS)
        .max_subscribers(topology::MAX_SUBSCRIBERS)
        .max_nodes(topology::MAX_NODES)
        .open_or_create()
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

fn pubsub<T: Debug + ZeroCopySend + Copy + 'static>(
    node: &Node<ipc::Service>,
    prefix: &str,
    leaf: &str,
) -> Result<(String, PubSubFactory<ipc::Service, T, ()>), PortsError> {
    let (full, sn) = name(prefix, leaf)?;
    let f = open_or_create_pubsub::<T>(node, &sn)
        .map_err(|e| PortsError::Iceoryx {
            what: "service",
            service: full.clone(),
            detail: format!(
                "{e:?} (a process built from another version of the wire types, or with other settings, holds it)"
            ),
        })?;
    Ok((full, f))
}

fn event(
    node: &Node<ipc::Service>,
    prefix: &str,
    leaf: &str,
) -> Result<(String, EventFactory<ipc::Service>), PortsError> {
    let (full, sn) = name(prefix, leaf)?;
    let f = open_or_create_event(node, &sn).map_err(|e| PortsError::Iceoryx {
        what: "event service",
        service: full.clone(),
        detail: format!("{e:?}"),
    })?;
    Ok((full, f))
}

fn publisher<T: Debug + ZeroCopySend + Copy + 'static>(
    full: &str,
    prefix: &str,
    f: &PubSubFactory<ipc::Service, T, ()>,
) -> Result<Publisher<ipc::Service, T, ()>, PortsError> {
    f.publisher_builder()
        .max_loaned_samples(1)
        .create()
        .map_err(|e| match e {
            iceoryx2::port::publisher::PublisherCreateError::ExceedsMaxSupportedPublishers => {
                PortsError::AlreadyRunning {
                    prefix: prefix.to_string(),
                    service: full.to_string(),
                }
            }
            _ => PortsError::Iceoryx {
                what: "publisher",
                service: full.to_string(),
                detail: format!("{e:?}"),
            },
        })
}

fn subscriber<T: Debug + ZeroCopySend + Copy + 'static>(
    full: &str,
    f: &PubSubFactory<ipc::Service, T, ()>,
) -> Result<Subscriber<ipc::Service, T, ()>, PortsError> {
    f.subscriber_builder()
        .buffer_size(topology::SUBSCRIBER_BUFFER_SIZE)
        .create()
        .map_err(|e| PortsError::Iceoryx {
            what: "subscriber",
            service: full.to_string(),
            detail: format!("{e:?}"),
        })
}

impl Ports {
    /// Opens every service of the instance `prefix`: removes dead nodes first (a crashed service
    /// leaves its lock and publisher slots behind until then), takes the instance lock (refusing a
    /// second service), then opens or creates the sample and event services and their ports.
    pub fn open(prefix: &str) -> Result<Ports, PortsError> {
        set_log_level_from_env_or(LogLevel::Error);
        let node = domain_node(prefix, "manikin-service")?;
        let cleaned = node
            .blocking_cleanup_dead_nodes(Duration::from_millis(200))
            .cleanups;
        let (lock_name, lock_sn) = name(prefix, topology::INSTANCE_LOCK)?;
        let lock = node
            .service_builder(&lock_sn)
            .event()
            .create()
            .map_err(|e| match e {
                iceoryx2::service::builder::event::EventCreateError::AlreadyExists
                | iceoryx2::service::builder::event::EventCreateError::IsBeingCreatedByAnotherInstance => {
                    PortsError::AlreadyRunning {
                        prefix: prefix.to_string(),
                        service: lock_name.clone(),
                    }
                }
                _ => PortsError::Iceoryx {
                    what: "instance lock",
                    service: lock_name.clone(),
                    detail: format!("{e:?}"),
                },
            })?;
        let (device_name, device) = pubsub::<DeviceState>(&node, prefix, topology::DEVICE_STATE)?;
        let (device_event_name, device_event) = event(&node, prefix, topology::DEVICE_STATE)?;
        let (mocap_name, mocap) = pubsub::<MocapFrame>(&node, prefix, topology::MOCAP_FRAME)?;
        let (command_name, command) =
            pubsub::<WrenchCommand>(&node, prefix, topology::WRENCH_COMMAND)?;
        let (command_event_name, command_event) = event(&node, prefix, topology::WRENCH_COMMAND)?;
        let (avatar_name, avatar) = pubsub::<AvatarState>(&node, prefix, topology::AVATAR_STATE)?;
        let (diagnostics_name, diagnostics) =
            pubsub::<Diagnostics>(&node, prefix, topology::DIAGNOSTICS)?;

        let device_listener =
            device_event
                .listener_builder()
                .create()
                .map_err(|e| PortsError::Iceoryx {
                    what: "listener",
                    service: device_event_name,
                    detail: format!("{e:?}"),
                })?;
        let command_notifier = command_event
            .notifier_builder()
            .default_event_id(EventId::new(topology::EVENT_SAMPLE_SENT))
            .create()
            .map_err(|e| PortsError::Iceoryx {
                what: "notifier",
                service: command_event_name,
                detail: format!("{e:?}"),
            })?;
        Ok(Ports {
            device_subscriber: subscriber(&device_name, &device)?,
            device_listener,
            mocap_subscriber: subscriber(&mocap_name, &mocap)?,
            command_publisher: publisher(&command_name, prefix, &command)?,
            command_notifier,
            avatar_publisher: publisher(&avatar_name, prefix, &avatar)?,
            diagnostics_publisher: publisher(&diagnostics_name, prefix, &diagnostics)?,
            _device: device,
            _device_event: device_event,
            _mocap: mocap,
            _command: command,
            _command_event: command_event,
            _avatar: avatar,
            _diagnostics: diagnostics,
            _lock: lock,
            node,
            prefix: prefix.to_string(),
            dead_nodes_cleaned_at_start: cleaned,
        })
    }

    /// The instance prefix.
    pub fn prefix(&self) -> &str {
        &self.prefix
    }

    /// Dead nodes removed while opening.
    pub fn dead_nodes_cleaned_at_start(&self) -> u64 {
        self.dead_nodes_cleaned_at_start
    }

    /// The newest DeviceState that arrived since the last call (older ones were overwritten).
    pub fn take_device(&self) -> Result<Option<DeviceState>, PortError> {
        in_port_call(|| newest(&self.device_subscriber))
    }

    /// Whether a DeviceState is waiting (cheap: no syscall; for busy-polling).
    pub fn device_pending(&self) -> bool {
        in_port_call(|| self.device_subscriber.has_samples().unwrap_or(false))
    }

    /// The newest MocapFrame that arrived since the last call.
    pub fn take_mocap(&self) -> Result<Option<MocapFrame>, PortError> {
        in_port_call(|| newest(&self.mocap_subscriber))
    }

    /// Blocks until the driver notifies a DeviceState or `timeout` passes; consumes every pending
    /// notification. Returns whether one arrived.
    pub fn wait_device_event(&self, timeout: Duration) -> Result<bool, PortError> {
        let n = in_port_call(|| self.device_listener.timed_wait(|_| {}, timeout))
            .map_err(PortError::Wait)?;
        Ok(n > 0)
    }

    /// Consumes pending DeviceState notifications without blocking.
    pub fn drain_device_events(&self) -> Result<(), PortError> {
        in_port_call(|| self.device_listener.try_wait(|_| {})).map_err(PortError::Wait)?;
        Ok(())
    }

    /// Publishes a command and notifies the driver.
    pub fn publish_command(&self, c: &WrenchCommand) -> Result<(), PortError> {
        in_port_call(|| {
            let s = self
                .command_publisher
                .loan_uninit()
                .map_err(PortError::Loan)?;
            s.write_payload(*c).send().map_err(PortError::Send)?;
            self.command_notifier.notify().map_err(PortError::Notify)?;
            Ok(())
        })
    }

    /// Publishes an AvatarState, written in place in shared memory by `fill` (no 5 kB copy).
    pub fn publish_avatar(&self, fill: impl FnOnce(&mut AvatarState)) -> Result<(), PortError> {
        let s = in_port_call(|| self.avatar_publisher.loan_uninit()).map_err(PortError::Loan)?;
        let mut s = s.write_payload(AvatarState::default());
        fill(s.payload_mut());
        in_port_call(|| s.send()).map_err(PortError::Send)?;
        Ok(())
    }

    /// Publishes Diagnostics.
    pub fn publish_diagnostics(&self, d: &Diagnostics) -> Result<(), PortError> {
        in_port_call(|| {
            let s = self
                .diagnostics_publisher
                .loan_uninit()
                .map_err(PortError::Loan)?;
            s.write_payload(*d).send().map_err(PortError::Send)?;
            Ok(())
        })
    }

    /// Removes dead nodes of crashed processes; returns how many.
    pub fn cleanup_dead_nodes(&self) -> u64 {
        cleanup_dead_nodes(&self.node)
    }
}

fn newest<T: Debug + ZeroCopySend + Copy + 'static>(
    sub: &Subscriber<ipc::Service, T, ()>,
) -> Result<Option<T>, PortError> {
    let mut out = None;
    while let Some(s) = sub.receive().map_err(PortError::Receive)? {
        out = Some(*s.payload());
    }
    Ok(out)
}
