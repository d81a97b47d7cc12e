//! The C driver's round trip: device-sim's `--wait-reply poll` exchange against `serve --clock
//! device --wake WAKE`, driven through the C ABI (`manikin_capi`'s `extern "C"` functions, the
//! library `examples/c/driver.c` links) from this process: take the command, publish the state,
//! busy-poll for the answer to it, once per 1 ms period. What a C driver adds on top is a function
//! call per entry point, so this is its round trip without needing a C compiler at bench time.

use std::ffi::CString;
use std::path::Path;
use std::process::Stdio;
use std::time::Duration;

use anyhow::anyhow;
use client::clock::{monotonic_ns, sleep_then_spin_until_ns};
use manikin_capi::{
    manikin_attach, manikin_config_default, manikin_detach, manikin_publish, manikin_status_name,
    manikin_take_command, manikin_wait_reply, ManikinCommand, ManikinLink, ManikinStatus,
};
use shm_types::{DeviceState, Pose};

use super::ipc::start_service;
use super::report::{CDriverRoundTrip, Percentiles, RoundTrip};
use super::{hist, ratio, s, Children, Instance, DROP_GRACE, PERIOD_NS, SIGINT_GRACE, SPIN_US};

fn status_text(s: ManikinStatus) -> String {
    // SAFETY: manikin_status_name returns a static NUL-terminated string.
    unsafe { std::ffi::CStr::from_ptr(manikin_status_name(s as i32)) }
        .to_string_lossy()
        .into_owned()
}

/// The C ABI's round trip with `--wake wake` for `secs` (after a second of warm-up), against
/// device-sim's of the same wake-up in `trips` (same run).
pub(super) fn c_driver_round_trip(
    root: &str,
    out: &Path,
    wake: &'static str,
    secs: f64,
    trips: &[RoundTrip],
) -> anyhow::Result<CDriverRoundTrip> {
    let inst = Instance::new(root, &format!("c{}", wake.replace('-', "")));
    let mut children = Children::new(DROP_GRACE);
    start_service(
        &mut children,
        &inst.prefix,
        &[s("--clock"), s("device"), s("--wake"), s(wake)],
        &out.join(format!("c-{wake}-serve.json")),
        &out.join(format!("c-{wake}-serve.log")),
    )?;
    children.spawn(
        "mocap",
        &[s("mocap"), s("--prefix"), inst.prefix.clone(), s("--quiet")],
        &out.join(format!("c-{wake}-mocap.log")),
        Stdio::null(),
    )?;
    // The device holds still where the manikin's right hand stands (device frame = world).
    let hand = crate::common::ManikinArgs::embedded()
        .initial_points()?
        .into_iter()
        .find(|(n, _)| n == "right_hand")
        .map(|(_, p)| p)
        .ok_or_else(|| anyhow!("the embedded manikin has no right_hand"))?;
    let (t, q) = (hand.translation.vector, hand.rotation.coords);
    let mut state = DeviceState {
        pose: Pose {
            position_m: [t.x, t.y, t.z],
            rotation_xyzw: [q[0], q[1], q[2], q[3]],
        },
        ..DeviceState::default()
    };
    let prefix = CString::new(inst.prefix.clone())?;
    let config = manikin_config_default();
    let mut link: *mut ManikinLink = core::ptr::null_mut();
    // SAFETY: a NUL-terminated prefix, a config and an output pointer that outlive the call.
    let st = unsafe {
        manikin_attach(
            prefix.as_ptr(),
            &config,
            &mut link,
            core::ptr::null_mut(),
            0,
        )
    };
    if st != ManikinStatus::Ok {
        anyhow::bail!("manikin_attach: {}", status_text(st));
    }
    let mut h = hist()?;
    let (mut missed, mut periods) = (0u64, 0u64);
    let warm_ns = 1_000_000_000u64;
    let t0 = monotonic_ns();
    let end = t0 + warm_ns + (secs * 1e9) as u64;
    let mut deadline = t0 + PERIOD_NS;
    let mut command = core::mem::MaybeUninit::<ManikinCommand>::uninit();
    let mut failure = None;
    while monotonic_ns() < end && !client::signal::termination_requested() {
        sleep_then_spin_until_ns(deadline, SPIN_US * 1000);
        let now = monotonic_ns();
        state.timestamp_ns = now;
        let (mut seq, mut wait) = (0u64, 0u64);
        // SAFETY: the link is live and used by this thread only; the pointers outlive the calls.
        let answered = unsafe {
            let a = manikin_take_command(link, now, command.as_mut_ptr());
            let b = manikin_publish(link, &state, &mut seq);
            if a != ManikinStatus::Ok || b != ManikinStatus::Ok {
                failure = Some(if a != ManikinStatus::Ok { a } else { b });
                break;
            }
            manikin_wait_reply(link, seq, PERIOD_NS * 9 / 10, 1, &mut wait)
        };
        if now >= t0 + warm_ns {
            periods += 1;
            if answered == ManikinStatus::Ok {
                h.saturating_record(monotonic_ns().saturating_sub(now).max(1));
            } else {
                missed += 1;
            }
        }
        deadline = (deadline + PERIOD_NS).max(monotonic_ns());
    }
    // SAFETY: the link from manikin_attach, not used afterwards.
    unsafe { manikin_detach(link) };
    children.stop("serve", Duration::ZERO, SIGINT_GRACE);
    children.stop("mocap", Duration::ZERO, SIGINT_GRACE);
    drop(children);
    drop(inst);
    if let Some(f) = failure {
        anyhow::bail!("the C ABI's take or publish failed: {}", status_text(f));
    }
    let device_sim = trips
        .iter()
        .find(|t| t.wake == wake)
        .and_then(|t| t.round_trip_us);
    let round_trip_us = Percentiles::of(&h);
    Ok(CDriverRoundTrip {
        wake,
        round_trip_us,
        replies_missed: missed,
        periods,
        device_sim_round_trip_us: device_sim,
        ratio_p50_vs_device_sim: ratio(round_trip_us.p50, device_sim.map_or(0.0, |p| p.p50)),
    })
}
