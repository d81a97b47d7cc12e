//! The C ABI of the driver side of manikin's haptic port, for exoskeleton drivers written in C or
//! C++ against a vendor SDK: a thin layer over [`client::DeviceLink`], the link `manikin device-sim`
//! uses. The header `include/manikin.h` is generated from this file by cbindgen (`tests/header.rs`
//! regenerates it and fails on any difference; `MANIKIN_BLESS=1` rewrites it).
//!
//! One device period of a driver:
//!
//! 1. [`manikin_take_command`]: the newest valid `WrenchCommand`, or zero force when the watchdog
//!    saw none for `watchdog_periods` periods (or the service stopped: safe-stop);
//! 2. render its `wrench`, measure the device;
//! 3. [`manikin_publish`] the measured `DeviceState`; the service answers it with the next command
//!    (its `device_seq` echoes the state's `seq`).
//!
//! Rules kept by every function:
//! - a panic never crosses the boundary: each `extern "C"` function runs its body under
//!   `catch_unwind` and returns [`ManikinStatus::ErrPanic`] (after which the link should be
//!   detached);
//! - no allocation of its own after [`manikin_attach`], except in [`manikin_housekeeping`] when its
//!   cleanup is due and in [`manikin_detach`]; iceoryx2 0.10 itself allocates one small block per
//!   loan, so per [`manikin_publish`] (`tests/link.rs` checks a period allocates as many times as
//!   bare iceoryx2 loans do);
//! - every function taking a link refuses a call from another thread than the attaching one with
//!   [`ManikinStatus::ErrThread`];
//! - pointers are checked for NULL ([`ManikinStatus::ErrNull`]); the values given are checked
//!   (a non-finite pose is refused with [`ManikinStatus::ErrInvalid`] before it reaches the service).
//!
//! Thread safety: a [`ManikinLink`] belongs to the thread that attached it (iceoryx2's ports are
//! single-threaded); a call from another thread is refused with [`ManikinStatus::ErrThread`].
//! [`manikin_attach`], [`manikin_status_name`], [`manikin_now_ns`] and [`manikin_config_default`]
//! may be called from any thread at any time.

use core::ffi::{c_char, CStr};
use core::time::Duration;
use std::panic::{catch_unwind, AssertUnwindSafe};

use client::clock::monotonic_ns;
use client::{AttachError, Command, CommandSource, DeviceLink, DeviceLinkConfig, Domain};
use shm_types::{validate, DeviceState, WrenchCommand};

/// Version of this ABI: +1 on any incompatible change of a function or a struct.
pub const MANIKIN_ABI_VERSION: u32 = 1;

/// `ManikinWrenchCommand.flags`: last command of a stopping service (zero wrench).
pub const MANIKIN_COMMAND_SAFE_STOP: u32 = 1;
/// `ManikinWrenchCommand.flags`: the wrench was clamped to the device's limits.
pub const MANIKIN_COMMAND_SATURATED: u32 = 2;
/// `ManikinWrenchCommand.flags`: the step's wrench was not finite and was replaced by zero.
pub const MANIKIN_COMMAND_NONFINITE_ZEROED: u32 = 4;
/// `ManikinWrenchCommand.flags`: this tick's device state was rejected; the last valid one was used.
pub const MANIKIN_COMMAND_INPUT_REJECTED: u32 = 8;
/// `ManikinWrenchCommand.flags`: no valid device state received yet (zero wrench).
pub const MANIKIN_COMMAND_NO_DEVICE_INPUT: u32 = 16;
/// `ManikinWrenchCommand.flags`: the change of the wrench was rate-limited.
pub const MANIKIN_COMMAND_RATE_LIMITED: u32 = 32;
/// `ManikinWrenchCommand.flags`: the passivity controller added damping.
pub const MANIKIN_COMMAND_PASSIVITY_ACTIVE: u32 = 64;
/// `ManikinWrenchCommand.flags`: zero wrench, the device states were stale.
pub const MANIKIN_COMMAND_DEVICE_STALE: u32 = 128;
/// `ManikinWrenchCommand.flags`: zero wrench, the end effector jumped.
pub const MANIKIN_COMMAND_DEVICE_TELEPORT: u32 = 256;
/// `ManikinWrenchCommand.flags`: zero wrench, a second driver publishes states.
pub const MANIKIN_COMMAND_SECOND_PUBLISHER: u32 = 512;
/// `ManikinWrenchCommand.flags`: zero wrench, a device state was not finite.
pub const MANIKIN_COMMAND_DEVICE_NONFINITE: u32 = 1024;
/// `ManikinWrenchCommand.flags`: zero wrench, a device state was physically implausible.
pub const MANIKIN_COMMAND_DEVICE_IMPLAUSIBLE: u32 = 2048;
/// `ManikinWrenchCommand.flags`: zero (or fading) wrench, the worn device's segment is untracked.
pub const MANIKIN_COMMAND_MOUNT_UNTRACKED: u32 = 4096;
/// `ManikinWrenchCommand.flags`: the hand cannot follow; the force is bounded below the limit.
pub const MANIKIN_COMMAND_CONFLICT: u32 = 8192;
/// `ManikinDeviceState.flags` (set by [`manikin_publish`]): the watchdog renders zero force.
pub const MANIKIN_DEVICE_WATCHDOG_ZERO_FORCE: u32 = 1;
/// `ManikinDeviceState.flags` (set by [`manikin_publish`]): the last command was a safe-stop.
pub const MANIKIN_DEVICE_SAFE_STOP: u32 = 2;

/// What a function returns: 0 is success, 1 a timeout, negative values errors.
/// [`manikin_status_name`] names each.
#[repr(i32)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ManikinStatus {
    /// Success.
    Ok = 0,
    /// The wait ended without a command (not an error).
    Timeout = 1,
    /// A required pointer was NULL.
    ErrNull = -1,
    /// The prefix is not valid UTF-8 or cannot name an instance (letters, digits, `-`, `_`).
    ErrPrefix = -2,
    /// Another driver is attached to this instance (each instance has one device publisher).
    ErrDeviceTaken = -3,
    /// iceoryx2 could not create the node or open the services (permissions on /dev/shm and
    /// /tmp/iceoryx2? a service of another version?); the error text says which.
    ErrAttach = -4,
    /// Sending or receiving on shared memory failed.
    ErrIo = -5,
    /// A value given is out of range: a non-finite or non-unit pose, a non-finite twist or wrench,
    /// a zero period.
    ErrInvalid = -6,
    /// The library panicked (a bug); the call had no effect that can be relied on.
    ErrPanic = -7,
    /// The link was used from a thread other than the one that attached it.
    ErrThread = -8,
}

/// Where the wrench of a [`ManikinCommand`] comes from.
#[repr(u32)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ManikinCommandSource {
    /// No valid command was received yet: zero wrench.
    None = 0,
    /// A command that arrived since the last take.
    Fresh = 1,
    /// The last command again, still within the watchdog's limit.
    Held = 2,
    /// The watchdog tripped (no command for `watchdog_periods` periods): zero wrench.
    Watchdog = 3,
    /// The service is stopping (its last command): zero wrench.
    SafeStop = 4,
}

/// Settings of a link ([`manikin_config_default`] gives the defaults).
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ManikinConfig {
    /// The device's period, ns (default 1 000 000: 1 kHz).
    pub period_ns: u64,
    /// Periods without a valid command after which the watchdog commands zero force (default 3).
    pub watchdog_periods: u32,
    /// Reserved, zero.
    pub reserved: u32,
    /// How often [`manikin_housekeeping`] removes dead nodes of crashed processes, ns (default
    /// 1 s; 0: only at attach).
    pub cleanup_interval_ns: u64,
}

/// What the device should render now ([`manikin_take_command`]).
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ManikinCommand {
    /// Wrench `[fx, fy, fz, tx, ty, tz]` to render, N and N·m, in the device frame: the command's
    /// when `source` is FRESH or HELD, else zero.
    pub wrench: [f64; 6],
    /// Where the wrench comes from.
    pub source: ManikinCommandSource,
    /// 1 when `command` holds the last command received, 0 when none was received (`command` is
    /// then zero).
    pub has_command: u32,
    /// Time since that command arrived, ns (`UINT64_MAX`: none).
    pub age_ns: u64,
    /// The last valid command received, as the service sent it (its `device_seq` echoes the state
    /// it answers).
    pub command: WrenchCommand,
}

/// Counters of a link ([`manikin_stats`]).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ManikinStats {
    /// The session id of this link's states (the `device_session` of the commands answering them).
    pub session: u64,
    /// `seq` of the last state published (0: none).
    pub last_seq: u64,
    /// How many times the watchdog tripped.
    pub watchdog_trips: u64,
    /// Commands refused (non-finite, non-unit pose, sequence going back).
    pub rejected_commands: u64,
    /// Dead nodes of crashed processes this link removed.
    pub dead_nodes_cleaned: u64,
}

/// An attached driver (opaque): made by [`manikin_attach`], freed by [`manikin_detach`].
pub struct ManikinLink {
    link: DeviceLink,
    /// The last take, for the watchdog flags of the next state.
    last: Command,
    last_seq: u64,
    prefix: String,
    /// The thread that attached: the only one that may use the link.
    thread: std::thread::ThreadId,
}

/// The link behind `link` if it is not NULL and this is its thread.
///
/// # Safety
/// `link` is NULL or a live link (not used concurrently: it belongs to one thread, checked here).
unsafe fn owned<'a>(link: *mut ManikinLink) -> Result<&'a mut ManikinLink, ManikinStatus> {
    if link.is_null() {
        return Err(ManikinStatus::ErrNull);
    }
    // SAFETY: a live link (the contract); only its own thread gets past the check below, so no
    // two references to it exist at once.
    let l = unsafe { &mut *link };
    if l.thread != std::thread::current().id() {
        return Err(ManikinStatus::ErrThread);
    }
    Ok(l)
}

const NO_COMMAND: Command = Command {
    wrench: [0.0; 6],
    source: CommandSource::None,
    command: None,
    age_ns: u64::MAX,
};

/// Runs `f`, turning a panic into [`ManikinStatus::ErrPanic`].
fn guard(f: impl FnOnce() -> ManikinStatus) -> ManikinStatus {
    catch_unwind(AssertUnwindSafe(f)).unwrap_or(ManikinStatus::ErrPanic)
}

/// Copies `text` into the caller's buffer `buf` of `len` bytes, truncated at a character boundary
/// and NUL-terminated (nothing when `buf` is NULL or `len` is 0).
///
/// # Safety
/// `buf` is NULL or points to `len` writable bytes.
unsafe fn write_text(buf: *mut c_char, len: usize, text: &str) {
    if buf.is_null() || len == 0 {
        return;
    }
    let mut n = text.len().min(len - 1);
    while !text.is_char_boundary(n) {
        n -= 1;
    }
    // SAFETY: the caller gives `len` writable bytes; `n < len`, and the source is `n` bytes of
    // `text`, which cannot overlap a buffer the caller owns mutably.
    unsafe {
        core::ptr::copy_nonoverlapping(text.as_ptr(), buf.cast::<u8>(), n);
        *buf.add(n) = 0;
    }
}

fn source_of(s: CommandSource) -> ManikinCommandSource {
    match s {
        CommandSource::None => ManikinCommandSource::None,
        CommandSource::Fresh => ManikinCommandSource::Fresh,
        CommandSource::Held => ManikinCommandSource::Held,
        CommandSource::Watchdog => ManikinCommandSource::Watchdog,
        CommandSource::SafeStop => ManikinCommandSource::SafeStop,
    }
}

/// The default settings: 1 kHz, watchdog after 3 periods, dead-node cleanup every second.
///
/// Thread safety: any thread.
#[no_mangle]
pub extern "C" fn manikin_config_default() -> ManikinConfig {
    let d = DeviceLinkConfig::default();
    ManikinConfig {
        period_ns: d.period_ns,
        watchdog_periods: d.watchdog_periods,
        reserved: 0,
        cleanup_interval_ns: d.cleanup_interval_ns,
    }
}

/// The name and meaning of a status code, as a static NUL-terminated string (never NULL; an
/// unknown code gives "MANIKIN_STATUS_UNKNOWN").
///
/// Thread safety: any thread.
#[no_mangle]
pub extern "C" fn manikin_status_name(status: i32) -> *const c_char {
    let text: &'static CStr = match status {
        0 => c"MANIKIN_STATUS_OK: success",
        1 => c"MANIKIN_STATUS_TIMEOUT: no command arrived within the timeout",
        -1 => c"MANIKIN_STATUS_ERR_NULL: a required pointer was NULL",
        -2 => c"MANIKIN_STATUS_ERR_PREFIX: the prefix cannot name an instance (UTF-8 letters, digits, '-', '_')",
        -3 => c"MANIKIN_STATUS_ERR_DEVICE_TAKEN: another driver is attached to this instance (one device per instance)",
        -4 => c"MANIKIN_STATUS_ERR_ATTACH: iceoryx2 could not create the node or open the services (see the error text)",
        -5 => c"MANIKIN_STATUS_ERR_IO: sending or receiving on shared memory failed",
        -6 => c"MANIKIN_STATUS_ERR_INVALID: a value is out of range (non-finite or non-unit pose, non-finite twist or wrench, zero period)",
        -7 => c"MANIKIN_STATUS_ERR_PANIC: the library panicked (a bug): detach the link",
        -8 => c"MANIKIN_STATUS_ERR_THREAD: the link was used from a thread other than the one that attached it",
        _ => c"MANIKIN_STATUS_UNKNOWN: not a status of this library",
    };
    text.as_ptr()
}

/// `CLOCK_MONOTONIC` now, ns: the clock of the states' timestamps and of the watchdog.
///
/// Thread safety: any thread.
#[no_mangle]
pub extern "C" fn manikin_now_ns() -> u64 {
    catch_unwind(monotonic_ns).unwrap_or(0)
}

/// Attaches a driver to the manikin instance `prefix` (as `manikin serve --prefix`), with
/// `config` (NULL: [`manikin_config_default`]). On success `*out` is the link; on failure `*out`
/// is NULL and, when `error` is not NULL, a sentence saying why is written to it (at most
/// `error_len` bytes, NUL-terminated). The service may start before or after the driver.
///
/// Returns OK, ERR_NULL (`prefix` or `out`), ERR_PREFIX, ERR_INVALID (zero period or watchdog),
/// ERR_DEVICE_TAKEN (another driver is attached), ERR_ATTACH or ERR_PANIC.
///
/// Allocates (the link's ports). Thread safety: any thread; the link then belongs to that thread.
///
/// # Safety
/// `prefix` is NULL or a NUL-terminated string; `config` is NULL or points to a `ManikinConfig`;
/// `out` is NULL or writable; `error` is NULL or points to `error_len` writable bytes.
#[no_mangle]
pub unsafe extern "C" fn manikin_attach(
    prefix: *const c_char,
    config: *const ManikinConfig,
    out: *mut *mut ManikinLink,
    error: *mut c_char,
    error_len: usize,
) -> ManikinStatus {
    guard(|| {
        // SAFETY (all blocks below): the pointers are as the caller's contract says.
        let fail = |status: ManikinStatus, text: &str| {
            unsafe { write_text(error, error_len, text) };
            status
        };
        if out.is_null() {
            return fail(ManikinStatus::ErrNull, "manikin_attach: `out` is NULL");
        }
        unsafe { *out = core::ptr::null_mut() };
        if prefix.is_null() {
            return fail(ManikinStatus::ErrNull, "manikin_attach: `prefix` is NULL");
        }
        let Ok(prefix) = unsafe { CStr::from_ptr(prefix) }.to_str() else {
            return fail(
                ManikinStatus::ErrPrefix,
                "manikin_attach: the prefix is not valid UTF-8",
            );
        };
        let c = if config.is_null() {
            manikin_config_default()
        } else {
            unsafe { *config }
        };
        if c.period_ns == 0 || c.watchdog_periods == 0 {
            return fail(
                ManikinStatus::ErrInvalid,
                "manikin_attach: period_ns and watchdog_periods must be positive",
            );
        }
        let attached = Domain::new(prefix).and_then(|domain| {
            DeviceLink::attach(
                &domain,
                DeviceLinkConfig {
                    period_ns: c.period_ns,
                    watchdog_periods: c.watchdog_periods,
                    cleanup_interval_ns: c.cleanup_interval_ns,
                },
            )
        });
        match attached {
            Ok(link) => {
                let boxed = Box::new(ManikinLink {
                    link,
                    last: NO_COMMAND,
                    last_seq: 0,
                    prefix: prefix.to_string(),
                    thread: std::thread::current().id(),
                });
                unsafe { *out = Box::into_raw(boxed) };
                ManikinStatus::Ok
            }
            Err(e) => {
                let status = match e {
                    AttachError::Prefix(_) => ManikinStatus::ErrPrefix,
                    AttachError::PublisherTaken { .. } => ManikinStatus::ErrDeviceTaken,
                    _ => ManikinStatus::ErrAttach,
                };
                fail(status, &format!("manikin_attach: --prefix {prefix}: {e}"))
            }
        }
    })
}

/// Detaches and frees the link (NULL: nothing). The service sees no more states and, after its
/// own timeout, commands zero force; when this was the instance's last process, its files in
/// /dev/shm and /tmp/iceoryx2 are removed. The link must not be used afterwards.
///
/// Returns OK, ERR_NULL, ERR_THREAD (nothing freed) or ERR_PANIC. Allocates and frees. Thread
/// safety: the link's own thread.
///
/// # Safety
/// `link` is NULL or a link from [`manikin_attach`] not yet detached.
#[no_mangle]
pub unsafe extern "C" fn manikin_detach(link: *mut ManikinLink) -> ManikinStatus {
    guard(|| {
        // SAFETY: NULL or a live link (the contract).
        if let Err(e) = unsafe { owned(link) } {
            return e;
        }
        // SAFETY: made by Box::into_raw in manikin_attach and not freed yet (the caller's
        // contract); the reference `owned` made is gone.
        let l = unsafe { Box::from_raw(link) };
        let prefix = l.prefix.clone();
        drop(l);
        client::domain::release_if_last(&prefix);
        ManikinStatus::Ok
    })
}

/// Publishes the measured state `*state`. The driver fills `timestamp_ns` (its measurement time
/// on `CLOCK_MONOTONIC`, [`manikin_now_ns`]; 0: now), `pose` (position m, unit quaternion
/// `[x, y, z, w]`, in the device frame), `twist` `[v; ω]` and `applied_wrench` (what the device
/// renders now); the library fills `seq`, `session`, `period_ns`, `command_seq`,
/// `command_age_ns` and `flags` from the last [`manikin_take_command`] (the other fields given are
/// ignored). `*seq_out` (if not NULL) gets the seq sent, which the answering command echoes in
/// `device_seq`.
///
/// Returns OK, ERR_NULL, ERR_INVALID (nothing sent), ERR_IO or ERR_PANIC. No allocation but
/// iceoryx2's own in its loan (one small block). Thread safety: the link's own thread.
///
/// # Safety
/// `link` is a live link; `state` is NULL or points to a `ManikinDeviceState`; `seq_out` is NULL
/// or writable.
#[no_mangle]
pub unsafe extern "C" fn manikin_publish(
    link: *mut ManikinLink,
    state: *const DeviceState,
    seq_out: *mut u64,
) -> ManikinStatus {
    guard(|| {
        // SAFETY: NULL or a live link (the contract).
        let l = match unsafe { owned(link) } {
            Ok(l) => l,
            Err(e) => return e,
        };
        if state.is_null() {
            return ManikinStatus::ErrNull;
        }
        // SAFETY: a readable state (the contract).
        let s = unsafe { *state };
        let check = DeviceState { period_ns: 1, ..s };
        if validate::device_state(&check).is_err() {
            return ManikinStatus::ErrInvalid;
        }
        let m = client::Measurement {
            timestamp_ns: s.timestamp_ns,
            pose: s.pose,
            twist: s.twist,
            applied_wrench: s.applied_wrench,
        };
        match l.link.publish(&m, &l.last) {
            Ok(seq) => {
                l.last_seq = seq;
                if !seq_out.is_null() {
                    // SAFETY: writable (the contract).
                    unsafe { *seq_out = seq };
                }
                ManikinStatus::Ok
            }
            Err(_) => ManikinStatus::ErrIo,
        }
    })
}

/// What to render now: receives the waiting commands, keeps the newest valid one and applies the
/// watchdog on the driver's clock `now_ns` (`CLOCK_MONOTONIC` ns; 0: now). `out->wrench` is the
/// wrench to render: zero unless `out->source` is FRESH or HELD. Call it once per period, before
/// rendering; a failure leaves `*out` as zero force (source NONE).
///
/// Returns OK, ERR_NULL, ERR_IO or ERR_PANIC. No allocation. Thread safety: the link's own
/// thread.
///
/// # Safety
/// `link` is a live link; `out` is NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn manikin_take_command(
    link: *mut ManikinLink,
    now_ns: u64,
    out: *mut ManikinCommand,
) -> ManikinStatus {
    if out.is_null() {
        return ManikinStatus::ErrNull;
    }
    let zero = ManikinCommand {
        wrench: [0.0; 6],
        source: ManikinCommandSource::None,
        has_command: 0,
        age_ns: u64::MAX,
        command: WrenchCommand::zero(0),
    };
    // SAFETY: writable (the contract). Zero force first, whatever happens below.
    unsafe { *out = zero };
    guard(|| {
        // SAFETY: NULL or a live link (the contract).
        let l = match unsafe { owned(link) } {
            Ok(l) => l,
            Err(e) => return e,
        };
        let now = if now_ns == 0 { monotonic_ns() } else { now_ns };
        match l.link.take_command(now) {
            Ok(c) => {
                l.last = c;
                let taken = ManikinCommand {
                    wrench: c.wrench,
                    source: source_of(c.source),
                    has_command: u32::from(c.command.is_some()),
                    age_ns: c.age_ns,
                    command: c.command.unwrap_or(WrenchCommand::zero(0)),
                };
                // SAFETY: as above.
                unsafe { *out = taken };
                ManikinStatus::Ok
            }
            Err(_) => ManikinStatus::ErrIo,
        }
    })
}

/// Blocks until a command event arrives or `timeout_ns` passes (for drivers that wait for the
/// service instead of sleeping to their next period); then call [`manikin_take_command`].
///
/// Returns OK (an event arrived), TIMEOUT, ERR_NULL, ERR_IO or ERR_PANIC. No allocation. Thread
/// safety: the link's own thread.
///
/// # Safety
/// `link` is a live link.
#[no_mangle]
pub unsafe extern "C" fn manikin_wait_command(
    link: *mut ManikinLink,
    timeout_ns: u64,
) -> ManikinStatus {
    guard(|| {
        // SAFETY: NULL or a live link (the contract).
        let l = match unsafe { owned(link) } {
            Ok(l) => l,
            Err(e) => return e,
        };
        match l.link.wait_command_event(Duration::from_nanos(timeout_ns)) {
            Ok(true) => ManikinStatus::Ok,
            Ok(false) => ManikinStatus::Timeout,
            Err(_) => ManikinStatus::ErrIo,
        }
    })
}

/// Waits up to `timeout_ns` for the command answering state `seq` (its `device_seq` is `seq` or
/// later, of this link's session), blocking on the command event (`busy` 0) or busy-polling
/// (`busy` not 0); `*wait_ns` (if not NULL) gets the wait. The command is kept for the next
/// [`manikin_take_command`]. For drivers that render the answer to their own state within the
/// period, and to measure the round trip.
///
/// Returns OK, TIMEOUT, ERR_NULL, ERR_IO or ERR_PANIC. No allocation. Thread safety: the link's own
/// thread.
///
/// # Safety
/// `link` is a live link; `wait_ns` is NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn manikin_wait_reply(
    link: *mut ManikinLink,
    seq: u64,
    timeout_ns: u64,
    busy: u32,
    wait_ns: *mut u64,
) -> ManikinStatus {
    guard(|| {
        // SAFETY: NULL or a live link (the contract).
        let l = match unsafe { owned(link) } {
            Ok(l) => l,
            Err(e) => return e,
        };
        match l
            .link
            .wait_reply(seq, Duration::from_nanos(timeout_ns), busy != 0)
        {
            Ok(Some(w)) => {
                if !wait_ns.is_null() {
                    // SAFETY: writable (the contract).
                    unsafe { *wait_ns = w };
                }
                ManikinStatus::Ok
            }
            Ok(None) => ManikinStatus::Timeout,
            Err(_) => ManikinStatus::ErrIo,
        }
    })
}

/// The flags of the last take: `*command_flags` (if not NULL) those of the last command received
/// (`MANIKIN_COMMAND_*`, 0: none yet), `*device_flags` (if not NULL) those the next state will
/// carry (`MANIKIN_DEVICE_*`: the watchdog's zero force, safe-stop).
///
/// Returns OK, ERR_NULL or ERR_PANIC. No allocation. Thread safety: the link's own thread.
///
/// # Safety
/// `link` is a live link; the outputs are NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn manikin_flags(
    link: *mut ManikinLink,
    command_flags: *mut u32,
    device_flags: *mut u32,
) -> ManikinStatus {
    guard(|| {
        // SAFETY: NULL or a live link (the contract).
        let l = match unsafe { owned(link) } {
            Ok(l) => l,
            Err(e) => return e,
        };
        let mut d = 0;
        if l.last.source == CommandSource::Watchdog {
            d |= MANIKIN_DEVICE_WATCHDOG_ZERO_FORCE;
        }
        if l.last.source == CommandSource::SafeStop {
            d |= MANIKIN_DEVICE_SAFE_STOP;
        }
        // SAFETY: writable when not NULL (the contract).
        unsafe {
            if !command_flags.is_null() {
                *command_flags = l.last.command.map_or(0, |c| c.flags);
            }
            if !device_flags.is_null() {
                *device_flags = d;
            }
        }
        ManikinStatus::Ok
    })
}

/// The link's counters.
///
/// Returns OK, ERR_NULL or ERR_PANIC. No allocation. Thread safety: the link's own thread.
///
/// # Safety
/// `link` is a live link; `out` is NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn manikin_stats(
    link: *mut ManikinLink,
    out: *mut ManikinStats,
) -> ManikinStatus {
    guard(|| {
        // SAFETY: NULL or a live link (the contract).
        let l = match unsafe { owned(link) } {
            Ok(l) => l,
            Err(e) => return e,
        };
        if out.is_null() {
            return ManikinStatus::ErrNull;
        }
        let s = ManikinStats {
            session: l.link.session(),
            last_seq: l.last_seq,
            watchdog_trips: l.link.watchdog_trips(),
            rejected_commands: l.link.rejected().total(),
            dead_nodes_cleaned: l.link.dead_nodes_cleaned(),
        };
        unsafe { *out = s };
        ManikinStatus::Ok
    })
}

/// Removes dead nodes of crashed processes when the config's `cleanup_interval_ns` has passed
/// since the last time (cheap when not due). Call it once per period or from a slower thread
/// (not concurrently with other calls on the link).
///
/// Returns OK, ERR_NULL or ERR_PANIC. Allocates when the cleanup is due (iceoryx2 lists the
/// nodes); nothing otherwise. Thread safety: the link's own thread.
///
/// # Safety
/// `link` is a live link.
#[no_mangle]
pub unsafe extern "C" fn manikin_housekeeping(
    link: *mut ManikinLink,
    now_ns: u64,
) -> ManikinStatus {
    guard(|| {
        // SAFETY: NULL or a live link (the contract).
        let l = match unsafe { owned(link) } {
            Ok(l) => l,
            Err(e) => return e,
        };
        l.link
            .housekeeping(if now_ns == 0 { monotonic_ns() } else { now_ns });
        ManikinStatus::Ok
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use shm_types::{command_flags, device_flags};

    /// The header's flag values are the wire's.
    #[test]
    fn the_flags_are_the_wire_flags() {
        let pairs = [
            (MANIKIN_COMMAND_SAFE_STOP, command_flags::SAFE_STOP),
            (MANIKIN_COMMAND_SATURATED, command_flags::SATURATED),
            (
                MANIKIN_COMMAND_NONFINITE_ZEROED,
                command_flags::NONFINITE_ZEROED,
            ),
            (
                MANIKIN_COMMAND_INPUT_REJECTED,
                command_flags::INPUT_REJECTED,
            ),
            (
                MANIKIN_COMMAND_NO_DEVICE_INPUT,
                command_flags::NO_DEVICE_INPUT,
            ),
            (MANIKIN_COMMAND_RATE_LIMITED, command_flags::RATE_LIMITED),
            (
                MANIKIN_COMMAND_PASSIVITY_ACTIVE,
                command_flags::PASSIVITY_ACTIVE,
            ),
            (MANIKIN_COMMAND_DEVICE_STALE, command_flags::DEVICE_STALE),
            (
                MANIKIN_COMMAND_DEVICE_TELEPORT,
                command_flags::DEVICE_TELEPORT,
            ),
            (
                MANIKIN_COMMAND_SECOND_PUBLISHER,
                command_flags::SECOND_PUBLISHER,
            ),
            (
                MANIKIN_COMMAND_DEVICE_NONFINITE,
                command_flags::DEVICE_NONFINITE,
            ),
            (
                MANIKIN_COMMAND_DEVICE_IMPLAUSIBLE,
                command_flags::DEVICE_IMPLAUSIBLE,
            ),
            (
                MANIKIN_COMMAND_MOUNT_UNTRACKED,
                command_flags::MOUNT_UNTRACKED,
            ),
            (MANIKIN_COMMAND_CONFLICT, command_flags::CONFLICT),
            (
                MANIKIN_DEVICE_WATCHDOG_ZERO_FORCE,
                device_flags::WATCHDOG_ZERO_FORCE,
            ),
            (MANIKIN_DEVICE_SAFE_STOP, device_flags::SAFE_STOP),
        ];
        for (i, (c, wire)) in pairs.iter().enumerate() {
            assert_eq!(c, wire, "flag {i}");
        }
    }

    /// Every status has its own name, which starts with the constant's C name.
    #[test]
    fn every_status_is_named() {
        for (s, name) in [
            (ManikinStatus::Ok, "MANIKIN_STATUS_OK"),
            (ManikinStatus::Timeout, "MANIKIN_STATUS_TIMEOUT"),
            (ManikinStatus::ErrNull, "MANIKIN_STATUS_ERR_NULL"),
            (ManikinStatus::ErrPrefix, "MANIKIN_STATUS_ERR_PREFIX"),
            (
                ManikinStatus::ErrDeviceTaken,
                "MANIKIN_STATUS_ERR_DEVICE_TAKEN",
            ),
            (ManikinStatus::ErrAttach, "MANIKIN_STATUS_ERR_ATTACH"),
            (ManikinStatus::ErrIo, "MANIKIN_STATUS_ERR_IO"),
            (ManikinStatus::ErrInvalid, "MANIKIN_STATUS_ERR_INVALID"),
            (ManikinStatus::ErrPanic, "MANIKIN_STATUS_ERR_PANIC"),
            (ManikinStatus::ErrThread, "MANIKIN_STATUS_ERR_THREAD"),
        ] {
            // SAFETY: manikin_status_name returns a static NUL-terminated string.
            let text = unsafe { CStr::from_ptr(manikin_status_name(s as i32)) }
                .to_str()
                .unwrap();
            assert!(text.starts_with(&format!("{name}:")), "{text}");
        }
        // SAFETY: as above.
        let unknown = unsafe { CStr::from_ptr(manikin_status_name(42)) };
        assert!(unknown.to_str().unwrap().contains("UNKNOWN"));
    }

    /// Bad arguments are refused with their codes and a sentence, never a crash.
    #[test]
    fn bad_arguments_are_refused_with_a_code_and_a_sentence() {
        let mut link: *mut ManikinLink = core::ptr::null_mut();
        let mut err = [0 as c_char; 256];
        // SAFETY: valid pointers and lengths throughout.
        unsafe {
            assert_eq!(
                manikin_attach(
                    core::ptr::null(),
                    core::ptr::null(),
                    &mut link,
                    err.as_mut_ptr(),
                    err.len()
                ),
                ManikinStatus::ErrNull
            );
            assert_eq!(
                manikin_attach(
                    c"a/b".as_ptr(),
                    core::ptr::null(),
                    &mut link,
                    err.as_mut_ptr(),
                    err.len()
                ),
                ManikinStatus::ErrPrefix
            );
            assert!(link.is_null());
            let text = CStr::from_ptr(err.as_ptr()).to_str().unwrap();
            assert!(text.contains("a/b"), "{text}");
            // A buffer too short for the sentence gets its start, NUL-terminated.
            let mut short = [1 as c_char; 8];
            manikin_attach(
                c"a/b".as_ptr(),
                core::ptr::null(),
                &mut link,
                short.as_mut_ptr(),
                short.len(),
            );
            assert_eq!(CStr::from_ptr(short.as_ptr()).to_bytes().len(), 7);
            let zero = ManikinConfig {
                period_ns: 0,
                ..manikin_config_default()
            };
            assert_eq!(
                manikin_attach(c"unit".as_ptr(), &zero, &mut link, core::ptr::null_mut(), 0),
                ManikinStatus::ErrInvalid
            );
            let mut c = core::mem::MaybeUninit::<ManikinCommand>::uninit();
            assert_eq!(
                manikin_take_command(core::ptr::null_mut(), 0, c.as_mut_ptr()),
                ManikinStatus::ErrNull
            );
            assert_eq!(c.assume_init().wrench, [0.0; 6]);
            assert_eq!(
                manikin_publish(
                    core::ptr::null_mut(),
                    core::ptr::null(),
                    core::ptr::null_mut()
                ),
                ManikinStatus::ErrNull
            );
            manikin_detach(core::ptr::null_mut());
        }
    }
}
