//! The C ABI against a stand-in service in this process (a thread answering each DeviceState with
//! a WrenchCommand echoing it, as `manikin serve` does): the round trip works through the
//! `extern "C"` functions, a period of take + publish + wait allocates after attach no more than
//! iceoryx2 0.10's own `loan` does (it allocates one small block per loan: the README's memory
//! table counts it apart for the service), a call from another thread is refused, and detaching
//! the instance's last link removes its files.

#![allow(clippy::unwrap_used)] // tests: a panic is a failure report

use testkit as alloc;

#[global_allocator]
static GLOBAL: testkit::Counting = testkit::Counting;

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use manikin_capi::*;
use shm_types::{topology, DeviceState, Pose, WrenchCommand};

/// Answers every state with a command echoing it, until `stop`.
fn stand_in_service(prefix: String, stop: Arc<AtomicBool>, ready: Arc<AtomicBool>) {
    let d = client::Domain::new(&prefix).unwrap();
    let node = d.node("stand-in-service").unwrap();
    let states = d
        .subscriber::<DeviceState>(&node, topology::DEVICE_STATE)
        .unwrap();
    let wake = d.listener(&node, topology::DEVICE_STATE).unwrap();
    let commands = d
        .publisher::<WrenchCommand>(&node, topology::WRENCH_COMMAND)
        .unwrap();
    let notify = d.notifier(&node, topology::WRENCH_COMMAND).unwrap();
    ready.store(true, Ordering::Release);
    let mut seq = 0;
    while !stop.load(Ordering::Acquire) {
        wake.timed_wait(|_| {}, Duration::from_millis(10)).unwrap();
        while let Some(s) = states.receive().unwrap() {
            let s = *s.payload();
            seq += 1;
            let c = WrenchCommand {
                seq,
                session: 7,
                device_seq: s.seq,
                device_session: s.session,
                wrench: [0.0, 0.0, 1.5, 0.0, 0.0, 0.0],
                hand_pose: Pose::IDENTITY,
                ..WrenchCommand::zero(0)
            };
            commands
                .loan_uninit()
                .unwrap()
                .write_payload(c)
                .send()
                .unwrap();
            notify.notify().unwrap();
        }
    }
}

/// Removes the instance's files on drop, so a failing test leaves nothing in /dev/shm or
/// /tmp/iceoryx2 either.
struct Files(String);

impl Drop for Files {
    fn drop(&mut self) {
        client::domain::remove_instance_files(&self.0);
    }
}

#[test]
fn a_period_allocates_nothing_after_attach_and_the_link_stays_on_its_thread() {
    let prefix = format!("capi{}_link", std::process::id());
    client::domain::remove_instance_files(&prefix);
    let _files = Files(prefix.clone());
    let (stop, ready) = (
        Arc::new(AtomicBool::new(false)),
        Arc::new(AtomicBool::new(false)),
    );
    let service = {
        let (p, s, r) = (prefix.clone(), stop.clone(), ready.clone());
        std::thread::spawn(move || stand_in_service(p, s, r))
    };
    while !ready.load(Ordering::Acquire) {
        std::thread::sleep(Duration::from_millis(1));
    }
    let c_prefix = std::ffi::CString::new(prefix.clone()).unwrap();
    // No cleanup (it allocates when due), and a watchdog of 10 s: this test checks the answers,
    // tests/c_driver.rs the watchdog.
    let config = ManikinConfig {
        cleanup_interval_ns: 0,
        watchdog_periods: 10_000,
        ..manikin_config_default()
    };
    let mut link: *mut ManikinLink = core::ptr::null_mut();
    let state = DeviceState {
        pose: Pose::IDENTITY,
        ..DeviceState::default()
    };
    let mut command = core::mem::MaybeUninit::<ManikinCommand>::uninit();
    // SAFETY (all calls): valid pointers; the link is used on this thread until detached.
    unsafe {
        assert_eq!(
            manikin_attach(
                c_prefix.as_ptr(),
                &config,
                &mut link,
                core::ptr::null_mut(),
                0
            ),
            ManikinStatus::Ok
        );
        let mut period = |k: u64| {
            let mut seq = 0;
            assert_eq!(
                manikin_take_command(link, 0, command.as_mut_ptr()),
                ManikinStatus::Ok
            );
            assert_eq!(manikin_publish(link, &state, &mut seq), ManikinStatus::Ok);
            assert_eq!(seq, k);
            let mut wait = 0;
            assert_eq!(
                manikin_wait_reply(link, seq, 1_000_000_000, 0, &mut wait),
                ManikinStatus::Ok,
                "no answer to state {seq}"
            );
            assert_eq!(manikin_housekeeping(link, 0), ManikinStatus::Ok);
        };
        for k in 1..=100 {
            period(k);
        }
        let before = alloc::allocations();
        for k in 101..=1100 {
            period(k);
        }
        let made = alloc::allocations() - before;
        // The same number of bare iceoryx2 loans and sends, on a publisher of this thread.
        let bare = {
            let d = client::Domain::new(&prefix).unwrap();
            let node = d.node("bare-loans").unwrap();
            let p = d
                .publisher::<DeviceState>(&node, "test/bare-loans")
                .unwrap();
            for _ in 0..100 {
                p.loan_uninit()
                    .unwrap()
                    .write_payload(state)
                    .send()
                    .unwrap();
            }
            let before = alloc::allocations();
            for _ in 0..1000 {
                p.loan_uninit()
                    .unwrap()
                    .write_payload(state)
                    .send()
                    .unwrap();
            }
            alloc::allocations() - before
        };
        assert_eq!(
            made, bare,
            "1000 periods through the C ABI allocated {made} times, 1000 bare iceoryx2 loans {bare}"
        );

        // The answer to the last state is taken, fresh, echoing it.
        assert_eq!(
            manikin_take_command(link, 0, command.as_mut_ptr()),
            ManikinStatus::Ok
        );
        let c = command.assume_init();
        assert_eq!(c.source, ManikinCommandSource::Fresh);
        assert_eq!((c.has_command, c.wrench[2]), (1, 1.5));
        assert_eq!(c.command.device_seq, 1100);
        let mut stats = ManikinStats::default();
        assert_eq!(manikin_stats(link, &mut stats), ManikinStatus::Ok);
        assert_eq!(c.command.device_session, stats.session);
        assert_eq!((stats.last_seq, stats.watchdog_trips), (1100, 0));

        // From another thread: refused, nothing touched (not even freed).
        let raw = link as usize;
        let (take, detach) = std::thread::spawn(move || {
            let l = raw as *mut ManikinLink;
            let mut c = core::mem::MaybeUninit::<ManikinCommand>::uninit();
            (
                manikin_take_command(l, 0, c.as_mut_ptr()),
                manikin_detach(l),
            )
        })
        .join()
        .unwrap();
        assert_eq!(
            (take, detach),
            (ManikinStatus::ErrThread, ManikinStatus::ErrThread)
        );
        assert_eq!(manikin_stats(link, &mut stats), ManikinStatus::Ok);

        // A state that is not finite never leaves.
        let mut bad = state;
        bad.twist[0] = f64::NAN;
        assert_eq!(
            manikin_publish(link, &bad, core::ptr::null_mut()),
            ManikinStatus::ErrInvalid
        );
        assert_eq!(manikin_stats(link, &mut stats), ManikinStatus::Ok);
        assert_eq!(stats.last_seq, 1100);

        stop.store(true, Ordering::Release);
        service.join().unwrap();
        assert_eq!(manikin_detach(link), ManikinStatus::Ok);
    }
    let left = client::domain::instance_files(&prefix);
    assert!(left.is_empty(), "the last link left {left:?}");
}
