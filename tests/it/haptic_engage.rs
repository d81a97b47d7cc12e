//! The soft engage, with real processes: a first `manikin device-sim` session moves the hand
//! 20 cm away from where the manikin stood and leaves; a second one attaches where the hand
//! stood (device-sim starts its operator at the standing hand), 20 cm from the hand, and holds
//! still. The coupling comes in without a yank: at most 5 N felt during the first 100 ms, no
//! command saturated, the port energy above −ε; and the hand comes to the device.
//!
//! Without the ramp (`--engage-ramp-s 0`) the second session feels the 2000 N/m spring stretched
//! 20 cm at once: the 40 N limit from the first period.

#![allow(clippy::unwrap_used)] // tests: a panic is a failure report

use std::time::Duration;

use crate::support::{diagnostics_until, serial, Instance, BOUND};
use client::Reader;
use shm_types::Diagnostics;
use testkit::figure;

/// The first session's reach from the standing hand, m (device frame = world: no calibration).
const REACH: [f64; 3] = [0.12, 0.0, 0.16];
/// The first session: the reach's duration and the session's, s.
const REACH_S: f64 = 1.0;
const FIRST_S: f64 = 2.5;
/// The second session holds still this long, s.
const SECOND_S: f64 = 2.0;
/// The window after the attach and the force it may feel, s and N.
const ENGAGE_WINDOW_S: f64 = 0.1;
const ENGAGE_MAX_N: f64 = 5.0;
/// Port energy floor, J.
const EPS_J: f64 = 0.03;

fn device_sim(inst: &Instance, args: &[&str], secs: f64) -> serde_json::Value {
    let d = secs.to_string();
    let mut all = vec!["device-sim", "--duration", &d];
    all.extend_from_slice(args);
    let p = inst.spawn("device-sim", &all);
    let (status, out, err) = inst.finish(p, BOUND + Duration::from_secs_f64(secs));
    assert!(status.success(), "device-sim failed: {err}");
    serde_json::from_str(&out).unwrap()
}

#[test]
fn a_driver_attaching_20_cm_from_the_hand_is_not_yanked() {
    let _g = serial();
    let inst = Instance::new("engage", Duration::from_secs(90));
    let dir = std::env::temp_dir().join(format!("manikin-engage-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let log = dir.join("second.csv");
    let serve = inst.spawn("serve", &["serve"]);
    let mut diag = Reader::<Diagnostics>::diagnostics(&inst.domain()).unwrap();
    diagnostics_until(&mut diag, "the service running", BOUND, |_| true);
    let reach = format!("{},{},{}", REACH[0], REACH[1], REACH[2]);
    let first = device_sim(
        &inst,
        &["--reach", &reach, "--reach-s", &REACH_S.to_string()],
        FIRST_S,
    );
    let second = device_sim(
        &inst,
        &["--reach", "0,0,0", "--log", log.to_str().unwrap()],
        SECOND_S,
    );
    let (status, serve_out, err) = inst.stop(serve);
    assert!(status.success(), "serve failed: {err}");
    drop(diag);
    let serve_summary: serde_json::Value = serde_json::from_str(&serve_out).unwrap();
    let rows = crate::support::device_log_rows(&log);
    let _ = std::fs::remove_dir_all(&dir);
    let pos = |v: &serde_json::Value| -> [f64; 3] {
        let a = v.as_array().unwrap();
        [0, 1, 2].map(|i| a[i].as_f64().unwrap())
    };
    // Where the first session left the hand (the first command answering the second session;
    // device frame = world), and where the second attaches.
    let _ = &first;
    let left = pos(&second["answers"]["first_hand_world_m"]);
    let start = [rows[0][1], rows[0][2], rows[0][3]];
    let gap = ((left[0] - start[0]).powi(2)
        + (left[1] - start[1]).powi(2)
        + (left[2] - start[2]).powi(2))
    .sqrt();
    let felt = |r: &Vec<f64>| crate::support::felt_n(r);
    let early = crate::support::peak_felt_within(&rows, ENGAGE_WINDOW_S);
    let peak = rows.iter().map(felt).fold(0.0, f64::max);
    let end = pos(&second["operator"]["final_position_m"]);
    eprintln!(
        "second session attached {:.3} m from where the first left the hand: felt at most \
         {early:.2} N in the first {ENGAGE_WINDOW_S} s, {peak:.2} N over the session; port: {}",
        gap, second["port"]
    );
    eprintln!("serve clock: {}", serve_summary["clock_summary"]);
    figure!("haptic.engage_first_100ms_n", format!("{early:.2} N"));
    assert!(gap > 0.15, "the second session attached only {gap} m away");
    assert!(
        rows.iter().filter(|r| r[0] <= ENGAGE_WINDOW_S).count() >= 50,
        "the log does not cover the engage"
    );
    assert!(
        early <= ENGAGE_MAX_N,
        "{early} N felt in the first {ENGAGE_WINDOW_S} s"
    );
    assert_eq!(second["port"]["saturated_commands"], 0);
    assert!(second["port"]["min_port_energy_j"].as_f64().unwrap() >= -EPS_J);
    assert!(
        serve_summary["haptic"]["passivity_energy_min_j"]
            .as_f64()
            .unwrap()
            >= -EPS_J
    );
    // Both sessions engaged (each a ramp).
    assert!(serve_summary["clock_summary"]["engages"].as_u64().unwrap() >= 2);
    // The operator held still: the device ends near where it attached (the coupling brought
    // the hand to it, not the operator to the hand).
    let moved =
        ((end[0] - start[0]).powi(2) + (end[1] - start[1]).powi(2) + (end[2] - start[2]).powi(2))
            .sqrt();
    assert!(moved < 0.05, "the operator was pulled {moved} m");
}
