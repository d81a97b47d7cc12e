//! End to end with real processes: `manikin serve`, `manikin device-sim` whose operator reaches
//! 10 cm down from the manikin's right hand and pushes, and this test as the mocap source holding
//! the pelvis, head, left hand and feet still at their standing poses. The step has no table
//! contact on the haptic path yet, so the environment the operator feels is the hand's coupling
//! spring against a manikin held by its other control points (a passive environment: held
//! springs and dampers): the felt force must rise to balance the push, stay within the device's
//! limits, and the port energy the service reports in every command must stay above -ε. (With
//! the scripted mocap clip instead, the actor's motion does work on the operator through the
//! manikin and the port energy goes negative by design: the mocap is an energy source.)

#![allow(clippy::unwrap_used)] // tests: a panic is a failure report

mod ipc_support;

use std::time::Duration;

use client::{MocapSource, Reader};
use ipc_support::{diagnostics_until, serial, Instance};
use service::step::{Controller, StepConfig};
use shm_types::Diagnostics;
use shm_types::{point, Pose, TrackedPoint};

const EPS_J: f64 = 0.03;

#[test]
fn device_sim_pushes_the_hand_down_the_felt_force_rises_and_the_port_stays_passive() {
    let _g = serial();
    let inst = Instance::new("haptic", Duration::from_secs(120));
    let dir = std::env::temp_dir().join(format!("manikin-haptic-e2e-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let log = dir.join("device.csv");
    let serve = inst.spawn("serve", &["serve"]);
    let domain = inst.domain();
    let mut diag = Reader::<Diagnostics>::diagnostics(&domain).unwrap();
    diagnostics_until(
        &mut diag,
        "the service running",
        Duration::from_secs(20),
        |_| true,
    );
    // The standing poses of the other control points, as `manikin serve` starts the manikin.
    let model = service::anthropometry::default_manikin(1.75, 75.0).unwrap();
    let mut config = StepConfig::default_for(&model);
    config.q0 = Some(service::anthropometry::standing_configuration(&model, 1.75));
    let c = Controller::new(model, config).unwrap();
    let held: Vec<TrackedPoint> = c
        .point_names()
        .iter()
        .enumerate()
        .filter(|(_, n)| n.as_str() != "right_hand")
        .map(|(i, n)| {
            let p = c.point_pose(i);
            let (t, q) = (p.translation.vector, p.rotation.coords);
            TrackedPoint {
                point: point::id_of(n).unwrap(),
                pose: Pose {
                    position_m: [t.x, t.y, t.z],
                    rotation_xyzw: [q[0], q[1], q[2], q[3]],
                },
                weight: 1.0,
                ..TrackedPoint::INACTIVE
            }
        })
        .collect();
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let holder = {
        let (stop, domain) = (stop.clone(), inst.domain());
        std::thread::spawn(move || {
            let mut src = MocapSource::attach(&domain).unwrap();
            while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                src.publish(0, &held).unwrap();
                std::thread::sleep(Duration::from_millis(5));
            }
        })
    };
    diagnostics_until(&mut diag, "mocap connected", Duration::from_secs(20), |d| {
        d.mocap_connected == 1
    });
    let device = inst.spawn(
        "device-sim",
        &[
            "device-sim",
            "--duration",
            "4",
            "--reach",
            "0,0,-0.10",
            "--reach-s",
            "1.5",
            "--log",
            log.to_str().unwrap(),
        ],
    );
    let (status, out, err) = inst.finish(device, Duration::from_secs(30));
    assert!(status.success(), "device-sim failed: {err}");
    let summary: serde_json::Value = serde_json::from_str(&out).unwrap();
    let (status, serve_out, err) = inst.stop(serve);
    assert!(status.success(), "serve failed: {err}");
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    holder.join().unwrap();
    let serve_summary: serde_json::Value = serde_json::from_str(&serve_out).unwrap();
    eprintln!(
        "device-sim: {}",
        serde_json::to_string_pretty(&summary["operator"]).unwrap()
    );
    eprintln!(
        "device-sim port: {}",
        serde_json::to_string_pretty(&summary["port"]).unwrap()
    );
    eprintln!(
        "serve haptic: {}",
        serde_json::to_string_pretty(&serve_summary["haptic"]).unwrap()
    );

    // The energy log: every period the driver saw a command.
    let text = std::fs::read_to_string(&log).unwrap();
    let rows: Vec<Vec<f64>> = text
        .lines()
        .skip(1)
        .map(|l| l.split(',').map(|x| x.parse::<f64>().unwrap()).collect())
        .collect();
    let _ = std::fs::remove_dir_all(&dir);
    assert!(rows.len() > 3000, "only {} periods logged", rows.len());
    let min_e = rows.iter().map(|r| r[8]).fold(f64::INFINITY, f64::min);
    assert!(min_e >= -EPS_J, "port energy fell to {min_e} J");
    for r in &rows {
        let f = (r[5] * r[5] + r[6] * r[6] + r[7] * r[7]).sqrt();
        assert!(
            f.is_finite() && f <= 40.0 + 1e-3,
            "felt force {f} N at t = {} s",
            r[0]
        );
    }
    // The felt force rises during the push: quiet at the start, balancing the arm at the end.
    let force_at = |t0: f64, t1: f64| {
        let sel: Vec<f64> = rows
            .iter()
            .filter(|r| r[0] >= t0 && r[0] < t1)
            .map(|r| r[7])
            .collect();
        sel.iter().sum::<f64>() / sel.len().max(1) as f64
    };
    let (early, late) = (force_at(0.0, 0.2), force_at(3.0, 4.0));
    eprintln!("felt vertical force: {early:.2} N at the start, {late:.2} N while pushing");
    assert!(early.abs() < 2.0, "force before the push: {early} N");
    assert!(
        late > 5.0,
        "the felt force must rise to push back up: {late} N"
    );
    // It balances the push: the hand is held where the arm's spring equals the felt force.
    let last = rows.last().unwrap();
    let arm = 300.0 * (last[2 + 1] - last[4]);
    assert!(
        (arm - last[7]).abs() < 0.2 * late.abs() + 1.0,
        "arm {arm:.2} N against felt {:.2} N",
        last[7]
    );
    assert_eq!(summary["port"]["zero_force_fault_commands"], 0);
    assert_eq!(serve_summary["nonfinite_outputs"], 0);
    assert!(
        serve_summary["haptic"]["passivity_energy_min_j"]
            .as_f64()
            .unwrap()
            >= -EPS_J
    );
}
