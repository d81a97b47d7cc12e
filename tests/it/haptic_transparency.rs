//! Transparency, with real processes: `manikin serve` (defaults) and `manikin device-sim` moving
//! the hand in free air along its reach and circle paths at up to 0.3 m/s. After the soft engage
//! (0.5 s), the force the operator feels stays within 5 N (the floor; its goal is 3 N)
//! at every hand speed up to 0.3 m/s, and the port energy stays above −ε. Speeds are measured on
//! the driver's own log (its periods), not on the test's clock.
//!
//! With the engine's joint damping rate (`--joint-damping-rate 10`) the same paths feel
//! 18-19 N: B_a seen through the arm.

#![allow(clippy::unwrap_used)] // tests: a panic is a failure report

use std::time::Duration;

use crate::support::{diagnostics_until, serial, Instance, BOUND};
use client::Reader;
use shm_types::Diagnostics;
use testkit::figure;

/// The floor on the felt force in free air, N.
const MAX_FELT_N: f64 = 5.0;
/// Hand speeds up to this are checked, m/s.
const MAX_SPEED: f64 = 0.3;
/// After the soft engage, s.
const FROM_S: f64 = 0.6;
const RUN_S: f64 = 4.0;
const EPS_J: f64 = 0.03;

/// (largest felt force at speeds up to MAX_SPEED, largest speed, lowest port energy) of a run:
/// `serve` with `serve_args`, `device-sim` with `args`.
fn felt(serve_args: &[&str], args: &[&str], name: &str) -> (f64, f64, f64) {
    let inst = Instance::new(name, Duration::from_secs(60));
    let dir = std::env::temp_dir().join(format!("manikin-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let log = dir.join("device.csv");
    let serve = inst.spawn("serve", &[&["serve"][..], serve_args].concat());
    let mut diag = Reader::<Diagnostics>::diagnostics(&inst.domain()).unwrap();
    diagnostics_until(&mut diag, "the service running", BOUND, |_| true);
    let d = RUN_S.to_string();
    let mut all = vec![
        "device-sim",
        "--duration",
        &d,
        "--log",
        log.to_str().unwrap(),
    ];
    all.extend_from_slice(args);
    let p = inst.spawn("device-sim", &all);
    let (status, _, err) = inst.finish(p, BOUND + Duration::from_secs_f64(RUN_S));
    assert!(status.success(), "device-sim failed: {err}");
    let (status, _, err) = inst.stop(serve);
    assert!(status.success(), "serve failed: {err}");
    drop(diag);
    let rows = crate::support::device_log_rows(&log);
    let _ = std::fs::remove_dir_all(&dir);
    let (mut f_max, mut v_max, mut e_min) = (0.0f64, 0.0f64, f64::INFINITY);
    for w in rows.windows(2) {
        let (a, b) = (&w[0], &w[1]);
        e_min = e_min.min(b[8]);
        if b[0] < FROM_S {
            continue;
        }
        let dt = b[0] - a[0];
        let v = ((b[1] - a[1]).powi(2) + (b[2] - a[2]).powi(2) + (b[3] - a[3]).powi(2)).sqrt() / dt;
        if v <= MAX_SPEED {
            let f = (b[5].powi(2) + b[6].powi(2) + b[7].powi(2)).sqrt();
            f_max = f_max.max(f);
            v_max = v_max.max(v);
        }
    }
    (f_max, v_max, e_min)
}

#[test]
fn free_air_feels_light_along_the_reach_and_the_circles() {
    let _g = serial();
    for (name, args) in [
        ("reach", &["--reach", "0.1,0,0.15", "--reach-s", "1"][..]),
        (
            "circle",
            &[
                "--reach",
                "0.1,0,0.15",
                "--reach-s",
                "1",
                "--amplitude-m",
                "0.09",
            ][..],
        ),
    ] {
        let (f, v, e) = felt(&[], args, &format!("transp{name}"));
        eprintln!("{name}: felt at most {f:.2} N at speeds up to {v:.3} m/s; E >= {e:.4} J");
        assert!(v > 0.2, "{name}: the hand moved at {v} m/s at most");
        assert!(f <= MAX_FELT_N, "{name}: {f} N felt in free air");
        assert!(e >= -EPS_J, "{name}: port energy {e} J");
        if name == "reach" {
            figure!("haptic.transparency_reach_n", format!("{f:.2} N"));
        }
    }
}

/// The reach with the engine's joint damping rate (`--joint-damping-rate 10`): B_a seen through
/// the arm, felt several times more than with serve's default rate.
#[test]
fn the_engines_joint_damping_rate_feels_heavy_along_the_reach() {
    let _g = serial();
    let reach = ["--reach", "0.1,0,0.15", "--reach-s", "1"];
    let (f, v, e) = felt(&["--joint-damping-rate", "10"], &reach, "transpreach10");
    eprintln!("reach, --joint-damping-rate 10: felt at most {f:.2} N at speeds up to {v:.3} m/s; E >= {e:.4} J");
    assert!(v > 0.2, "the hand moved at {v} m/s at most");
    assert!(
        f > MAX_FELT_N,
        "{f} N felt with the engine's damping rate: no heavier than the floor"
    );
    assert!(e >= -EPS_J, "port energy {e} J");
    figure!("haptic.transparency_reach_rate10_n", format!("{f:.1} N"));
}
