//! Any device rate, with real processes: `manikin serve --clock device` answers each DeviceState
//! with a WrenchCommand made before the manikin steps, and the manikin keeps its own 1 ms clock,
//! stepping once per ms of the device's own timestamps whatever the device's rate.
//!
//! - A 4 kHz `manikin device-sim`: one command per state (none repeated, each echoing the newest
//!   state the driver had published when it took the command), and the manikin's simulated time
//!   against the device's time within ±1 %, both measured on the device's timestamps and the
//!   commands' step index (not on the test's wall clock). Steps the service reports it skipped
//!   (it fell behind) or lost (the device was silent) are the only time it may miss.
//! - A flood: this test publishes states as fast as it can while declaring a 1 ms period. The
//!   service counts them rate-limited, answers at most twice per declared period and steps at
//!   most once per ms of the states' timestamps.
//!
//! Before this (one step per DeviceState) the 4 kHz device made the manikin live 4 s per second
//! and the flood stepped it once per state.

#![allow(clippy::unwrap_used)] // tests: a panic is a failure report

use std::time::Duration;

use crate::support::{diagnostics_until, serial, Instance, BOUND};
use client::clock::monotonic_ns;
use client::{CommandSource, DeviceLink, DeviceLinkConfig, Measurement, Reader};
use shm_types::Diagnostics;

/// The 4 kHz device's run, s of its own clock.
const DEVICE_S: f64 = 3.0;
/// The manikin's step, s (serve's default).
const DT_S: f64 = 1e-3;
/// How long the flood publishes, ns of its own timestamps.
const FLOOD_SPAN_NS: u64 = 1_000_000_000;
/// The flood's declared period, ns.
const FLOOD_PERIOD_NS: u64 = 1_000_000;

fn json(text: &str, what: &str) -> serde_json::Value {
    serde_json::from_str(text).unwrap_or_else(|e| panic!("{what} printed no JSON ({e}): {text}"))
}

fn f(v: &serde_json::Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"))
}

#[test]
fn a_4khz_device_gets_one_command_per_state_and_the_manikin_lives_in_real_time() {
    let _g = serial();
    let inst = Instance::new("rate4k", Duration::from_secs(90));
    let serve = inst.spawn("serve", &["serve", "--clock", "device"]);
    let mut diag = Reader::<Diagnostics>::diagnostics(&inst.domain()).unwrap();
    diagnostics_until(&mut diag, "the service running", BOUND, |_| true);
    let device = inst.spawn(
        "device-sim",
        &[
            "device-sim",
            "--rate-hz",
            "4000",
            "--duration",
            &DEVICE_S.to_string(),
            "--reach",
            "0.05,0,0.05",
            "--reach-s",
            "1",
        ],
    );
    let (status, out, err) = inst.finish(device, BOUND + Duration::from_secs_f64(DEVICE_S));
    assert!(status.success(), "device-sim failed: {err}");
    let (status, serve_out, err) = inst.stop(serve);
    assert!(status.success(), "serve failed: {err}");
    drop(diag);
    let d = json(&out, "device-sim");
    let s = json(&serve_out, "serve");
    let a = &d["answers"];
    let clock = &s["clock_summary"];
    eprintln!("device-sim answers: {a}");
    eprintln!("serve clock: {clock}");
    let states = d["ticks"].as_u64().unwrap();
    let commands = a["commands"].as_u64().unwrap();
    let newest = a["echo_newest"].as_u64().unwrap();
    assert_eq!(d["period_ns"], 250_000);
    // One command per state: no state answered twice, and the answers the driver took echo the
    // newest state it had published (a late answer echoes an older one; a slow moment makes a
    // few, not half).
    assert_eq!(a["repeated"], 0, "a state was answered twice");
    assert!(
        2 * commands >= states && 2 * newest >= commands,
        "{states} states, {commands} fresh commands, {newest} echoing the newest"
    );
    let served = clock["commands"].as_u64().unwrap();
    assert!(served >= commands, "serve made {served} commands");
    // The manikin's time against the device's, on the device's timestamps: never faster, and
    // slower only by what the service reports it skipped or lost.
    let steps = f(&a["steps"]);
    let device_s = f(&a["device_time_s"]);
    let lost_s = f(&clock["lost_ms"]) * 1e-3;
    assert!(device_s > 0.5 * DEVICE_S, "the answers span {device_s} s");
    let sim_s = steps * DT_S;
    eprintln!(
        "simulated {sim_s:.4} s in {device_s:.4} s of the device's clock (ratio {:.4}); the service \
         lost {lost_s:.4} s",
        sim_s / device_s
    );
    assert!(
        sim_s <= 1.01 * device_s,
        "the manikin lived {sim_s} s in {device_s} s of the device's time"
    );
    assert!(
        sim_s + lost_s >= 0.99 * device_s,
        "the manikin lived {sim_s} s (+{lost_s} s lost) in {device_s} s of the device's time"
    );
    assert_eq!(s["nonfinite_outputs"], 0);
    // Stale-flagged commands only if a process stalled (they are what a 20 ms stall causes).
    crate::support::assert_zero_force_faults_only_stale(
        &d,
        &s,
        engine::haptic::GuardConfig::default().stale_ns,
    );
}

#[test]
fn a_flood_is_rate_limited_counted_and_does_not_fast_forward_the_manikin() {
    let _g = serial();
    let inst = Instance::new("flood", Duration::from_secs(90));
    let serve = inst.spawn("serve", &["serve", "--clock", "device"]);
    let domain = inst.domain();
    let mut diag = Reader::<Diagnostics>::diagnostics(&domain).unwrap();
    diagnostics_until(&mut diag, "the service running", BOUND, |_| true);
    let pose = crate::support::standing_hand();
    let mut link = DeviceLink::attach(
        &domain,
        DeviceLinkConfig {
            period_ns: FLOOD_PERIOD_NS,
            ..DeviceLinkConfig::default()
        },
    )
    .unwrap();
    let none = client::Command {
        wrench: [0.0; 6],
        source: CommandSource::None,
        command: None,
        age_ns: u64::MAX,
    };
    let t0 = monotonic_ns();
    let mut published = 0u64;
    let mut t_last = t0;
    while t_last < t0 + FLOOD_SPAN_NS {
        t_last = monotonic_ns();
        let m = Measurement {
            timestamp_ns: t_last,
            pose,
            twist: [0.0; 6],
            applied_wrench: [0.0; 6],
        };
        link.publish(&m, &none).unwrap();
        published += 1;
    }
    drop(link);
    let (status, serve_out, err) = inst.stop(serve);
    assert!(status.success(), "serve failed: {err}");
    drop(diag);
    let s = json(&serve_out, "serve");
    let clock = &s["clock_summary"];
    eprintln!("flood: {published} states over {FLOOD_SPAN_NS} ns; serve clock: {clock}");
    let commands = clock["commands"].as_u64().unwrap();
    let limited = clock["rate_limited_states"].as_u64().unwrap();
    let steps = clock["steps"].as_u64().unwrap();
    let span_ns = t_last - t0;
    // Answered at most once per half declared period of the states' timestamps, the rest
    // counted; stepped at most once per ms of them.
    assert!(limited > 0, "the flood was not rate-limited");
    assert!(
        commands <= 2 * span_ns / FLOOD_PERIOD_NS + 1,
        "{commands} commands for {span_ns} ns of states declaring {FLOOD_PERIOD_NS} ns"
    );
    assert!(
        published > 4 * commands,
        "the flood ({published} states) was not faster than the answers ({commands})"
    );
    assert!(
        steps <= span_ns / 1_000_000 + 2,
        "{steps} steps for {span_ns} ns of the device's time"
    );
    assert_eq!(s["nonfinite_outputs"], 0);
}
