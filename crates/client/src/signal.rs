//! SIGINT/SIGTERM as a flag: the handler only stores to an atomic, and every loop polls
//! [`termination_requested`] once per tick, then shuts down in its own order (last command, close
//! ports). iceoryx2's own handler is disabled on our nodes so that there is one owner of the signals.

// One flag per process, whichever side installs the handler: the service's loop and the attached
// processes share `service::runloop`'s.
pub use service::runloop::{
    install_termination_handler, request_termination, termination_requested,
};
