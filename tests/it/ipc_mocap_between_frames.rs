//! Mocap between frames, with real processes: `manikin serve` and this test as a 30 Hz mocap
//! source whose left hand sways sideways. The service interpolates between the two newest frames,
//! so the left hand's spring force (eq. 9) changes smoothly at 1 kHz instead of stepping at every
//! frame; when the frames stop, the targets hold (flag HELD) and fade out after the timeout, the
//! force falling to zero without a jump, and the points end inactive.

#![allow(clippy::unwrap_used)] // tests: a panic is a failure report

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use crate::support::{
    diagnostics_until, serial, standing_controller, standing_points, Instance, BOUND,
};
use client::mocap::to_wire_pose as wire;
use client::{MocapSource, Reader};
use shm_types::{point, point_flags, topology, AvatarState, Diagnostics, TrackedPoint};
use testkit::figure;

const PERIOD_S: f64 = 1.0 / 30.0;
/// The sway of the left hand: amplitude (m) and frequency (Hz); peak speed 2π·0.06·0.5 = 0.19 m/s.
const SWAY_M: f64 = 0.06;
const SWAY_HZ: f64 = 0.5;
/// Frames the source publishes (2.5 s at 30 Hz); their seq runs 1..=FRAMES.
const FRAMES: u32 = 75;
const LAST_SEQ: u64 = FRAMES as u64;
/// Steps read after the targets faded out.
const TAIL_STEPS: u64 = 100;
/// The fade in (300 ms) and a margin, on the service's clock: skipped in the flowing phase.
const FADE_IN_NS: u64 = 400_000_000;
/// The steps caught while the frames flow must span these frames: from at most this seq ...
const FLOW_FROM_SEQ: u64 = 20;
/// ... to at least LAST_SEQ minus this.
const FLOW_TO_GAP: u64 = 5;
/// Fewest consecutive step pairs of a phase, and frame arrivals, that must be caught (the test
/// reads every ~0.2 ms; these only make sure a phase was seen at all).
const MIN_PAIRS: usize = 20;
const MIN_ARRIVALS: usize = 10;

/// One AvatarState as seen for the left hand.
#[derive(Clone, Copy, Debug)]
struct Row {
    step: u64,
    flags: u32,
    force: [f64; 3],
    timestamp_ns: u64,
    mocap_seq: u64,
}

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
    diagnostics_until(&mut diag, "the service running", BOUND, |_| true);

    // The standing poses of the control points, as `manikin serve` starts the manikin.
    let c = standing_controller();
    let standing: Vec<_> = standing_points(&c)
        .into_iter()
        .filter(|(id, _)| *id != point::RIGHT_HAND)
        .collect();

    let stop = Arc::new(AtomicBool::new(false));
    let source = {
        let (stop, domain) = (stop.clone(), inst.domain());
        std::thread::spawn(move || {
            let mut src = MocapSource::attach(&domain).unwrap();
            let start = std::time::Instant::now();
            for k in 0..FRAMES {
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

    // Every avatar state (one second buffered, so however this thread is scheduled): step index,
    // the left hand's flags and spring force, the step's timestamp and the newest frame it used;
    // until the last frame's targets have faded out and TAIL_STEPS steps more.
    let mut avatars: Reader<AvatarState> = Reader::attach_buffered(
        &domain,
        topology::AVATAR_STATE,
        "test-every-step",
        topology::RECORDER_BUFFER_SIZE,
    )
    .unwrap();
    let mut log: Vec<Row> = Vec::new();
    let end = std::time::Instant::now() + BOUND;
    let mut faded_at: Option<u64> = None;
    'read: loop {
        while let Some(a) = avatars.oldest().unwrap() {
            let n = a.point_count as usize;
            if let Some(p) = a.points[..n].iter().find(|p| p.point == point::LEFT_HAND) {
                log.push(Row {
                    step: a.step_index,
                    flags: p.flags,
                    force: [p.wrench[0], p.wrench[1], p.wrench[2]],
                    timestamp_ns: a.timestamp_ns,
                    mocap_seq: a.mocap_seq,
                });
                if faded_at.is_none() && a.mocap_seq == LAST_SEQ && p.flags == 0 {
                    faded_at = Some(a.step_index);
                }
                if faded_at.is_some_and(|s| a.step_index >= s + TAIL_STEPS) {
                    break 'read;
                }
            }
        }
        assert!(
            std::time::Instant::now() < end,
            "timed out after {BOUND:?} waiting for the last frame's targets to fade out"
        );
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
        if r.flags != last {
            eprintln!(
                "step {}: left hand flags {:#x} (mocap seq {})",
                r.step, r.flags, r.mocap_seq
            );
            last = r.flags;
        }
    }
    let active = |f: u32| f & point_flags::ACTIVE != 0;
    let held = |f: u32| f & point_flags::HELD != 0;
    // The phases by the samples' content: the frames flow while the newest frame a step used is
    // not the last one; after the last frame the targets hold (HELD), fade, and end inactive.
    let first_active = log.iter().position(|r| active(r.flags)).unwrap();
    let last_active = log.iter().rposition(|r| active(r.flags)).unwrap();
    let tail = &log[last_active + 1..];
    assert!(
        tail.iter().all(|r| r.flags == 0 && r.mocap_seq == LAST_SEQ),
        "the faded points must end inactive"
    );
    let span = |rows: &[Row]| rows.last().map_or(0, |l| l.step - rows[0].step);
    assert!(
        span(tail) >= TAIL_STEPS - 1,
        "inactive for only {} steps after the fade",
        span(tail)
    );
    let ending: Vec<Row> = log[first_active..=last_active]
        .iter()
        .filter(|r| r.mocap_seq == LAST_SEQ)
        .copied()
        .collect();
    assert!(
        ending.iter().any(|r| active(r.flags) && held(r.flags)),
        "never HELD after the last frame"
    );

    // Change of the left hand's spring force between consecutive steps we caught, per 1 ms of
    // the loop's clock: a loop stalled for some ms legitimately sees the target move farther
    // between two steps, while a staircase steps within one 1 ms tick.
    let per_ms = |a: &Row, b: &Row| {
        let d = nalgebra::Vector3::from(b.force) - nalgebra::Vector3::from(a.force);
        let ms = (b.timestamp_ns.saturating_sub(a.timestamp_ns) as f64 * 1e-6).max(1.0);
        d.norm() / ms
    };
    let pairs = |rows: &[Row]| -> Vec<(Row, Row)> {
        rows.windows(2)
            .filter(|w| w[1].step == w[0].step + 1)
            .map(|w| (w[0], w[1]))
            .collect()
    };
    // A target that stepped at every frame would move by up to v·T (0.19 m/s·33 ms) at each
    // frame's arrival; interpolated, by v·dt per step, 33 times less. The force step the
    // controller renders for the largest such jump, measured in-process; allow a quarter of it.
    let staircase = crate::support::staircase_force_step(
        SWAY_M * 2.0 * std::f64::consts::PI * SWAY_HZ * PERIOD_S,
    );
    let limit = staircase / 4.0;
    // While the frames flow, after the fade in (300 ms of the service's clock).
    let t_active = log[first_active].timestamp_ns;
    let flowing: Vec<Row> = log[first_active..=last_active]
        .iter()
        .filter(|r| r.mocap_seq < LAST_SEQ && r.timestamp_ns >= t_active + FADE_IN_NS)
        .copied()
        .collect();
    assert!(!flowing.is_empty(), "no step caught while the frames flow");
    let (lo, hi) = (
        flowing.iter().map(|r| r.mocap_seq).min().unwrap(),
        flowing.iter().map(|r| r.mocap_seq).max().unwrap(),
    );
    assert!(
        lo <= FLOW_FROM_SEQ && hi + FLOW_TO_GAP >= LAST_SEQ,
        "the steps caught while the frames flow span frames {lo}..{hi} only"
    );
    let flow_pairs = pairs(&flowing);
    // Between arrivals the targets are interpolated, extrapolated or held: no jump at all.
    let between: Vec<f64> = flow_pairs
        .iter()
        .filter(|(a, b)| a.mocap_seq == b.mocap_seq)
        .map(|(a, b)| per_ms(a, b))
        .collect();
    // At a frame's arrival (one new frame, the targets not held before it: a frame arriving after
    // the hold restarts from it, a legitimate step). A frame that comes late by most of a period
    // (the test's source thread stalled) ends an extrapolation with a small step, so a few may
    // exceed the limit; a staircase exceeds it at almost every arrival.
    let arrivals: Vec<f64> = flow_pairs
        .iter()
        .filter(|(a, b)| b.mocap_seq == a.mocap_seq + 1 && !held(a.flags))
        .map(|(a, b)| per_ms(a, b))
        .collect();
    let max = |v: &[f64]| v.iter().copied().fold(0.0, f64::max);
    let over = arrivals.iter().filter(|&&x| x >= limit).count();
    eprintln!(
        "while frames flow (frames {lo}..{hi}): largest force change {:.3} N per ms over {} step \
         pairs between arrivals, {:.3} N per ms over {} arrivals ({over} above {limit:.3}); a 30 Hz \
         staircase would step {staircase:.2} N",
        max(&between),
        between.len(),
        max(&arrivals),
        arrivals.len()
    );
    figure!(
        "mocap.between_frames_force_step_n",
        format!("{:.2} N", max(&between))
    );
    assert!(
        between.len() >= MIN_PAIRS,
        "too few consecutive steps caught: {}",
        between.len()
    );
    assert!(
        max(&between) < limit,
        "the hand's force steps {} N between frames (staircase {staircase} N)",
        max(&between)
    );
    assert!(
        arrivals.len() >= MIN_ARRIVALS,
        "too few frame arrivals caught: {}",
        arrivals.len()
    );
    assert!(
        over * 4 <= arrivals.len(),
        "the hand's force steps at {over} of {} frame arrivals (largest {} N per ms, staircase \
         {staircase} N)",
        arrivals.len(),
        max(&arrivals)
    );
    // Held and faded after the last frame: no jump either (the fade takes 300 ms).
    let fade: Vec<f64> = pairs(&ending).iter().map(|(a, b)| per_ms(a, b)).collect();
    eprintln!(
        "held and fading: largest force change {:.3} N per ms over {} step pairs",
        max(&fade),
        fade.len()
    );
    assert!(
        fade.len() >= MIN_PAIRS,
        "too few consecutive steps caught while fading: {}",
        fade.len()
    );
    assert!(
        max(&fade) < limit,
        "force jumped {} N while held/fading",
        max(&fade)
    );
}
