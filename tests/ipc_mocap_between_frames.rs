//! Mocap between frames, with real processes: `manikin serve` and this test as a 30 Hz mocap
//! source whose left hand sways sideways. The service interpolates between the two newest frames,
//! so the left hand's spring force (eq. 9) changes smoothly at 1 kHz instead of stepping at every
//! frame; when the frames stop, the targets hold (flag HELD) and fade out after the timeout, the
//! force falling to zero without a jump, and the points end inactive.

#![allow(clippy::unwrap_used)] // tests: a panic is a failure report

mod ipc_support;

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use client::mocap::to_wire_pose as wire;
use client::{MocapSource, Reader};
use ipc_support::{diagnostics_until, serial, standing_controller, standing_points, Instance};
use shm_types::{point, point_flags, AvatarState, Diagnostics, TrackedPoint};

const PERIOD_S: f64 = 1.0 / 30.0;
/// The sway of the left hand: amplitude (m) and frequency (Hz); peak speed 2π·0.06·0.5 = 0.19 m/s.
const SWAY_M: f64 = 0.06;
const SWAY_HZ: f64 = 0.5;

#[test]
fn targets_are_interpolated_between_30_hz_frames_then_held_and_faded_without_force_jumps() {
    let _g = serial();
    let inst = Instance::new("between", Duration::from_secs(90));
    let serve = inst.spawn(
        "serve",
        &[
            "serve",
            "--mocap-timeout-ms",
            "200",
            "--mocap-fade-ms",
            "300",
        ],
    );
    let domain = inst.domain();
    let mut diag = Reader::<Diagnostics>::diagnostics(&domain).unwrap();
    diagnostics_until(
        &mut diag,
        "the service running",
        Duration::from_secs(20),
        |_| true,
    );

    // The standing poses of the control points, as `manikin serve` starts the manikin, and the
    // left hand's stiffness.
    let c = standing_controller();
    let k_left = c
        .config()
        .control_points
        .iter()
        .find(|p| p.name == "left_hand")
        .unwrap()
        .stiffness[0];
    let standing: Vec<_> = standing_points(&c)
        .into_iter()
        .filter(|(id, _)| *id != point::RIGHT_HAND)
        .collect();

    let stop = Arc::new(AtomicBool::new(false));
    let frames = 75; // 2.5 s at 30 Hz
    let source = {
        let (stop, domain) = (stop.clone(), inst.domain());
        std::thread::spawn(move || {
            let mut src = MocapSource::attach(&domain).unwrap();
            let start = std::time::Instant::now();
            for k in 0..frames {
                if stop.load(Ordering::Relaxed) {
                    break;
                }
                let t = k as f64 * PERIOD_S;
                let w = 2.0 * std::f64::consts::PI * SWAY_HZ;
                let points: Vec<TrackedPoint> = standing
                    .iter()
                    .map(|(id, p)| {
                        let mut pose = *p;
                        let mut twist = [0.0; 6];
                        if *id == point::LEFT_HAND {
                            pose.translation.vector.y += SWAY_M * (w * t).sin();
                            twist[1] = SWAY_M * w * (w * t).cos();
                        }
                        TrackedPoint {
                            point: *id,
                            pose: wire(&pose),
                            twist,
                            weight: 1.0,
                            ..TrackedPoint::INACTIVE
                        }
                    })
                    .collect();
                src.publish((t * 1e9) as u64, &points).unwrap();
                let next = Duration::from_secs_f64((k + 1) as f64 * PERIOD_S);
                if let Some(d) = next.checked_sub(start.elapsed()) {
                    std::thread::sleep(d);
                }
            }
        })
    };

    // Every avatar state we can catch (the reader keeps only the newest): step index, the left
    // hand's flags and spring force, and whether the service still calls mocap connected.
    let mut avatars = Reader::<AvatarState>::avatar(&domain).unwrap();
    let mut log: Vec<(u64, u32, [f64; 3], u64)> = Vec::new();
    let end = std::time::Instant::now() + Duration::from_secs(5);
    while std::time::Instant::now() < end {
        if let Some(a) = avatars.latest().unwrap() {
            let n = a.point_count as usize;
            if let Some(p) = a.points[..n].iter().find(|p| p.point == point::LEFT_HAND) {
                log.push((
                    a.step_index,
                    p.flags,
                    [p.wrench[0], p.wrench[1], p.wrench[2]],
                    a.timestamp_ns,
                ));
            }
        }
        std::thread::sleep(Duration::from_micros(200));
    }
    source.join().unwrap();
    stop.store(true, Ordering::Relaxed);
    let (status, _, err) = inst.stop(serve);
    assert!(status.success(), "serve failed: {err}");
    drop((avatars, diag));
    assert!(
        inst.leftover_files().is_empty(),
        "{:?}",
        inst.leftover_files()
    );

    let mut last = u32::MAX;
    for r in &log {
        if r.1 != last {
            eprintln!("step {}: left hand flags {:#x}", r.0, r.1);
            last = r.1;
        }
    }
    let active = |f: u32| f & point_flags::ACTIVE != 0;
    let held = |f: u32| f & point_flags::HELD != 0;
    let first_active = log.iter().position(|r| active(r.1)).unwrap();
    let first_held = log.iter().position(|r| held(r.1)).expect("never HELD");
    let last_active = log.iter().rposition(|r| active(r.1)).unwrap();
    assert!(first_active < first_held && first_held < last_active);
    assert!(
        log[last_active + 1..].len() > 100 && log[last_active + 1..].iter().all(|r| r.1 == 0),
        "the faded points must end inactive"
    );

    // Change of the left hand's spring force between consecutive steps we caught, per 1 ms of
    // the loop's clock: a loop stalled for some ms by the shared VM legitimately sees the target
    // move farther between two steps, while a staircase steps within one 1 ms tick.
    let jumps = |rows: &[(u64, u32, [f64; 3], u64)]| -> (f64, usize) {
        let mut max: f64 = 0.0;
        let mut n = 0;
        for w in rows.windows(2) {
            if w[1].0 == w[0].0 + 1 {
                let d = nalgebra::Vector3::from(w[1].2) - nalgebra::Vector3::from(w[0].2);
                let ms = (w[1].3.saturating_sub(w[0].3) as f64 * 1e-6).max(1.0);
                max = max.max(d.norm() / ms);
                n += 1;
            }
        }
        (max, n)
    };
    // While the frames flow, after the fade in (300 ms): a target that stepped at every frame
    // would jump the force by about K·v·T (K·0.19 m/s·33 ms); interpolated, it moves by about
    // K·v·dt per step, 33 times less. Allow a quarter of the staircase.
    let flowing: Vec<_> = log[first_active..first_held]
        .iter()
        .skip_while(|r| r.0 < log[first_active].0 + 400)
        .copied()
        .collect();
    let (max_flow, n_flow) = jumps(&flowing);
    let staircase = k_left * SWAY_M * 2.0 * std::f64::consts::PI * SWAY_HZ * PERIOD_S;
    eprintln!(
        "while frames flow: largest force change {max_flow:.3} N per ms over {n_flow} step pairs; a 30 Hz staircase would step {staircase:.2} N"
    );
    assert!(n_flow > 200, "too few consecutive steps caught: {n_flow}");
    assert!(
        max_flow < staircase / 4.0,
        "the hand's force steps {max_flow} N (staircase {staircase} N)"
    );
    // Held and faded: no jump either (the fade takes 300 steps).
    let (max_fade, n_fade) = jumps(&log[first_held..=last_active.min(log.len() - 1)]);
    eprintln!(
        "held and fading: largest force change {max_fade:.3} N per ms over {n_fade} step pairs"
    );
    assert!(
        n_fade > 50,
        "too few consecutive steps caught while fading: {n_fade}"
    );
    assert!(
        max_fade < staircase / 4.0,
        "force jumped {max_fade} N while held/fading"
    );
}
