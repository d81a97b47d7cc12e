//! SIGINT/SIGTERM as a flag: the handler only stores to an atomic, and every loop polls
//! [`termination_requested`] once per tick, then shuts down in its own order (last command, close
//! ports). iceoryx2's own handler is disabled on our nodes so that there is one owner of the signals.

use std::sync::atomic::{AtomicBool, Ordering};

static TERMINATE: AtomicBool = AtomicBool::new(false);

extern "C" fn on_signal(_: libc::c_int) {
    TERMINATE.store(true, Ordering::SeqCst);
}

/// Installs the SIGINT and SIGTERM handlers (idempotent).
pub fn install_termination_handler() {
    for sig in [libc::SIGINT, libc::SIGTERM] {
        // SAFETY: a zeroed sigaction is valid; the handler is async-signal-safe (one atomic store).
        unsafe {
            let mut action: libc::sigaction = core::mem::zeroed();
            action.sa_sigaction = on_signal as *const () as usize;
            libc::sigemptyset(&mut action.sa_mask);
            libc::sigaction(sig, &action, core::ptr::null_mut());
        }
    }
}

/// Whether SIGINT or SIGTERM arrived.
pub fn termination_requested() -> bool {
    TERMINATE.load(Ordering::Relaxed)
}

/// Requests termination from inside the process (a `--duration` elapsed, a test).
pub fn request_termination() {
    TERMINATE.store(true, Ordering::SeqCst);
}
