//! Multi-process tests of failures: a driver killed and restarted, a service killed under a
//! running driver, and the clean state of the domain after the last process ends.

#![allow(clippy::unwrap_used)] // tests: a panic is a failure report

mod ipc_support;

use std::time::Duration;

use client::Reader;
use ipc_support::{diagnostics_until, serial, wait_for, Instance};
use shm_types::{device_flags, DeviceState, Diagnostics};

const START: Duration = Duration::from_secs(20);

#[test]
fn a_killed_driver_leaves_the_service_running_and_a_restarted_one_reattaches_within_100ms() {
    let _g = serial();
    let inst = Instance::new("reattach", Duration::from_secs(90));
    let serve = inst.spawn("serve", &["serve", "--cleanup-interval-ms", "200"]);
    let domain = inst.domain();
    let mut diag = Reader::<Diagnostics>::diagnostics(&domain).unwrap();
    diagnostics_until(&mut diag, "the service running", START, |_| true);
    let first = inst.spawn("device-sim", &["device-sim"]);
    let d = diagnostics_until(&mut diag, "the first driver connected", START, |d| {
        d.device_connected == 1
    });
    let ticks_before = d.ticks;

    inst.signal(first, libc::SIGKILL);
    let _ = inst.finish(first, Duration::from_secs(5));
    let d = diagnostics_until(
        &mut diag,
        "the service noticing the driver is gone",
        Duration::from_secs(5),
        |d| d.device_connected == 0,
    );
    assert!(
        inst.running(serve),
        "the service must survive its driver's SIGKILL"
    );
    assert!(d.ticks > ticks_before, "the loop must keep ticking");
    let before = d.device_seq;

    let second = inst.spawn("device-sim", &["device-sim"]);
    diagnostics_until(&mut diag, "the restarted driver connected", START, |d| {
        d.device_connected == 1 && d.device_seq != before
    });
    std::thread::sleep(Duration::from_millis(300));
    let (status, out, err) = inst.stop(second);
    assert!(status.success(), "{err}");
    let summary: serde_json::Value = serde_json::from_str(&out).unwrap();
    let ms = summary["attach_to_first_reply_ms"]
        .as_f64()
        .expect("the restarted driver got a reply");
    assert!(
        ms < 100.0,
        "the restarted driver got its first reply {ms:.1} ms after attaching"
    );
    assert!(inst.running(serve));
}

#[test]
fn killing_the_service_makes_the_driver_watchdog_command_zero_force_within_3_periods() {
    let _g = serial();
    let inst = Instance::new("watchdog", Duration::from_secs(90));
    let serve = inst.spawn("serve", &["serve"]);
    let domain = inst.domain();
    let mut diag = Reader::<Diagnostics>::diagnostics(&domain).unwrap();
    diagnostics_until(&mut diag, "the service running", START, |_| true);
    let driver = inst.spawn("device-sim", &["device-sim"]);
    diagnostics_until(&mut diag, "the driver connected", START, |d| {
        d.device_connected == 1
    });
    let mut states = Reader::<DeviceState>::device_state(&domain).unwrap();
    // The driver is rendering the service's commands.
    wait_for(
        "a state rendering a fresh command",
        Duration::from_secs(5),
        || {
            states
                .latest()
                .unwrap()
                .filter(|s| s.command_seq > 0 && s.flags & device_flags::WATCHDOG_ZERO_FORCE == 0)
        },
    );

    inst.signal(serve, libc::SIGKILL);
    let _ = inst.finish(serve, Duration::from_secs(5));
    let s = wait_for("the watchdog tripping", Duration::from_secs(2), || {
        states
            .latest()
            .unwrap()
            .filter(|s| s.flags & device_flags::WATCHDOG_ZERO_FORCE != 0)
    });
    assert_eq!(
        s.applied_wrench, [0.0; 6],
        "the watchdog must render zero force"
    );
    std::thread::sleep(Duration::from_millis(50));
    let s = states.latest().unwrap().unwrap_or(s);
    assert_ne!(
        s.flags & device_flags::WATCHDOG_ZERO_FORCE,
        0,
        "zero force must hold while no command arrives"
    );
    assert_eq!(s.applied_wrench, [0.0; 6]);
    drop(states);
    drop(diag);

    let (status, out, err) = inst.stop(driver);
    assert!(status.success(), "{err}");
    let summary: serde_json::Value = serde_json::from_str(&out).unwrap();
    let period = summary["period_ns"].as_u64().unwrap();
    let ages = summary["watchdog_trip_ages_ns"].as_array().unwrap();
    let last = ages
        .last()
        .and_then(|v| v.as_u64())
        .expect("the watchdog tripped");
    // It trips at the first period whose command is 3 periods old: never earlier; later only by
    // the driver's own lateness (bounded generously here).
    assert!(
        last >= 3 * period,
        "tripped after {last} ns, before 3 periods"
    );
    assert!(last <= 3 * period + 10_000_000, "tripped after {last} ns");
}

#[test]
fn after_the_last_process_ends_no_service_and_no_segment_of_the_domain_is_left() {
    let _g = serial();
    let inst = Instance::new("leftovers", Duration::from_secs(90));
    let serve = inst.spawn("serve", &["serve", "--cleanup-interval-ms", "200"]);
    let domain = inst.domain();
    {
        let mut diag = Reader::<Diagnostics>::diagnostics(&domain).unwrap();
        diagnostics_until(&mut diag, "the service running", START, |_| true);
        let driver = inst.spawn("device-sim", &["device-sim"]);
        let mocap = inst.spawn("mocap", &["mocap"]);
        diagnostics_until(&mut diag, "both inputs connected", START, |d| {
            d.device_connected == 1 && d.mocap_connected == 1
        });
        // A crash: the service removes the dead node.
        inst.signal(mocap, libc::SIGKILL);
        let _ = inst.finish(mocap, Duration::from_secs(5));
        diagnostics_until(
            &mut diag,
            "the dead mocap node removed",
            Duration::from_secs(10),
            |d| d.dead_nodes_cleaned >= 1,
        );
        let watch = inst.spawn("watch", &["watch", "--once", "--json"]);
        let (status, out, err) = inst.finish(watch, Duration::from_secs(10));
        assert!(status.success(), "{err}");
        let snapshot: serde_json::Value = serde_json::from_str(&out).unwrap();
        for key in [
            "tick_rate_hz",
            "ticks",
            "overruns",
            "step_time_us",
            "lateness_us",
            "rejected_inputs",
            "device_connected",
            "mocap_connected",
            "port_energy_j",
            "allocations_since_start",
        ] {
            assert!(
                snapshot.get(key).is_some(),
                "watch --once --json lacks {key}: {out}"
            );
        }
        for key in ["p50", "p99", "p999", "max"] {
            assert!(
                snapshot["step_time_us"].get(key).is_some()
                    && snapshot["lateness_us"].get(key).is_some()
            );
        }
        assert_eq!(
            snapshot["allocations_since_start"], 0,
            "the loop allocated outside iceoryx2"
        );
        let (status, _, err) = inst.stop(serve);
        assert!(status.success(), "{err}");
        let (status, _, err) = inst.stop(driver);
        assert!(status.success(), "{err}");
    }
    let services = domain.list_services();
    assert!(
        services.is_empty(),
        "services left in the domain: {services:?}"
    );
    let files = inst.leftover_files();
    assert!(files.is_empty(), "files left: {files:?}");
}
