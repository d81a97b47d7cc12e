//! Libraries for the processes that attach to a running manikin service by service name: an
//! exoskeleton driver ([`DeviceLink`]), a mocap bridge ([`MocapSource`]) and watchers or recorders
//! ([`Reader`]). They start and stop in any order relative to the service and may crash without
//! taking it down. [`Domain`] is the instance: iceoryx2's `Config.global.prefix` and the root of the
//! service names, both set from one `--prefix`.

pub mod bvh;
pub mod clip;
pub mod clock;
pub mod device;
pub mod domain;
pub mod exo_sim;
pub mod live;
pub mod mocap;
pub mod motion;
pub mod natnet;
pub mod reader;
pub mod retarget;
pub mod scripted;
pub mod signal;

pub use device::{Command, CommandSource, DeviceLink, DeviceLinkConfig, Measurement};
pub use domain::{AttachError, Domain, IoError};
pub use mocap::MocapSource;
pub use reader::Reader;
