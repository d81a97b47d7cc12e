//! Multi-process tests of the data flow: real `manikin` processes, real iceoryx2 shared memory,
//! a unique prefix per test. Nothing is asserted against wall time: rates and timing are checked
//! against the samples' own sequence numbers, step indices and timestamps and against the counts
//! the service reports (ticks, overruns, stale inputs); waits are bounded, and the bounds assert
//! nothing. Timing figures are `manikin bench`'s.

#![allow(clippy::unwrap_used)] // tests: a panic is a failure report

use std::time::Duration;

use crate::support::{diagnostics_until, serial, wait_for, Instance, BOUND};
use client::clock::monotonic_ns;
use client::{CommandSource, DeviceLink, DeviceLinkConfig, Measurement, MocapSource, Reader};
use shm_types::{
    clock_mode, point, AvatarState, DeviceState, Diagnostics, MocapFrame, Pose, TrackedPoint,
};

const START: Duration = Duration::from_secs(20);
/// `manikin serve`'s default rate and its period.
const RATE_HZ: f64 = 1000.0;
const PERIOD_NS: u64 = 1_000_000;

fn hand_pose() -> Pose {
    Pose {
        position_m: [0.3, -0.2, 1.0],
        rotation_xyzw: [0.0, 0.0, 0.0, 1.0],
    }
}

fn measurement() -> Measurement {
    Measurement {
        timestamp_ns: 0,
        pose: hand_pose(),
        twist: [0.0; 6],
        applied_wrench: [0.0; 6],
    }
}

/// States the round trip publishes.
const ROUND_TRIP_STATES: u64 = 300;
/// How old (ms) a device state may be when the service reads it. The default (20 ms) refuses a
/// state read after a stall of this test or of the service between publishing and reading, which
/// a shared VM has now and then, and such a state is never answered (nor used): the round trip
/// and the malformed-samples test allow a minute, so that every state must be answered or used.
const DEVICE_STALE_MS: &str = "60000";

/// `serve` with `flags` and the minute's staleness in an instance of its own (tag `tag`), its
/// first Diagnostics read, and a device link attached; with the "no command yet" a driver sends.
fn serve_and_link(tag: &str, flags: &[&str]) -> (Instance, usize, DeviceLink, client::Command) {
    let inst = Instance::new(tag, Duration::from_secs(90));
    let mut args = vec!["serve"];
    args.extend_from_slice(flags);
    args.extend_from_slice(&["--device-stale-ms", DEVICE_STALE_MS]);
    let serve = inst.spawn("serve", &args);
    let domain = inst.domain();
    let mut diag = Reader::<Diagnostics>::diagnostics(&domain).unwrap();
    diagnostics_until(&mut diag, "the service's first Diagnostics", START, |_| {
        true
    });
    let link = DeviceLink::attach(&domain, DeviceLinkConfig::default()).unwrap();
    let none = client::Command {
        wrench: [0.0; 6],
        source: CommandSource::None,
        command: None,
        age_ns: u64::MAX,
    };
    (inst, serve, link, none)
}

fn round_trip(clock: &str) {
    let (inst, serve, mut link, none) = serve_and_link(&format!("rt{clock}"), &["--clock", clock]);
    for _ in 0..ROUND_TRIP_STATES {
        let seq = link.publish(&measurement(), &none).unwrap();
        // The service answers each state at its next tick; the bound only ends the wait for one
        // it lost.
        let waited = link.wait_reply(seq, BOUND, false).unwrap();
        assert!(waited.is_some(), "state {seq} was not answered");
        let c = link.take_command(monotonic_ns()).unwrap().command.unwrap();
        assert_eq!(
            c.device_seq, seq,
            "the command must echo the state it answers"
        );
        assert_eq!(c.device_session, link.session());
        assert!(c.wrench.iter().all(|x| x.is_finite()));
        std::thread::sleep(Duration::from_millis(1));
    }
    let (status, out, err) = inst.stop(serve);
    assert!(status.success(), "serve failed: {err}");
    let summary: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(summary["nonfinite_outputs"], 0);
    assert_eq!(summary["rejected_inputs"], 0);
    assert_eq!(summary["haptic"]["device_stale"], 0);
    assert_eq!(summary["haptic"]["device_second_publisher"], 0);
}

#[test]
fn round_trip_echoes_sequence_numbers_timer_clock() {
    let _g = serial();
    round_trip("timer");
}

#[test]
fn round_trip_echoes_sequence_numbers_device_clock() {
    let _g = serial();
    round_trip("device");
}

/// Pairs of states the second-state test publishes per wake-up strategy.
const PAIRS: u64 = 100;
/// A second state answered later than this is counted late: an answer comes within a period or
/// two, a notification the service consumed with the first state's would leave the second
/// unanswered until the loop's 50 ms idle timeout. Stalls of a shared VM make a few late.
const PAIR_LATE: Duration = Duration::from_millis(25);

/// A state that arrives while the service answers the one before it (its notification consumed
/// with that one's, after the tick) is answered at once, under every wake-up strategy of the
/// device clock: the loop looks at the subscriber's buffer before it blocks.
#[test]
fn a_state_arriving_during_the_answer_to_the_last_is_answered_under_every_wake() {
    let _g = serial();
    for wake in ["block", "poll", "spin-window", "hybrid"] {
        let (inst, serve, mut link, none) = serve_and_link(
            &format!("pair{}", wake.replace('-', "")),
            &["--clock", "device", "--wake", wake],
        );
        let mut late = 0;
        for _ in 0..PAIRS {
            // The second state as soon as the first is answered: while the service steps, after
            // the command and before its notifications are consumed.
            let first = link.publish(&measurement(), &none).unwrap();
            let answered = link.wait_reply(first, BOUND, true).unwrap();
            assert!(
                answered.is_some(),
                "--wake {wake}: state {first} never answered"
            );
            let second = link.publish(&measurement(), &none).unwrap();
            if link.wait_reply(second, PAIR_LATE, true).unwrap().is_none() {
                late += 1;
                let answered = link.wait_reply(second, BOUND, false).unwrap();
                assert!(
                    answered.is_some(),
                    "--wake {wake}: state {second} never answered"
                );
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        let (status, _, err) = inst.stop(serve);
        assert!(status.success(), "serve --wake {wake} failed: {err}");
        assert!(
            late <= PAIRS / 10,
            "--wake {wake}: {late} of {PAIRS} second states answered later than {PAIR_LATE:?}"
        );
    }
}

/// Reads of the slow reader.
const SLOW_READS: usize = 100;
/// The slow reader's pause between reads.
const SLOW_READ_PAUSE: Duration = Duration::from_millis(20);
/// How long the service is stopped (SIGSTOP .. SIGCONT) to make its loop miss deadlines.
const STALL: Duration = Duration::from_millis(30);
/// Diagnostics read while looking for one whose interval had no late tick (see `clean_diagnostics`).
const CLEAN_TRIES: usize = 50;
/// The schedule is checked over at least this much of the service's clock, ns.
const SCHEDULE_WINDOW_NS: u64 = 2_000_000_000;

/// The largest lateness the service reports (its histogram's max rounds up), ns.
fn lateness_max_ns(d: &Diagnostics) -> u64 {
    (d.lateness_us.max * 1000.0).ceil() as u64 + 1000
}

/// Reads consecutive Diagnostics newer than `after` and published at `from_ns` or later until one
/// follows its predecessor (seq + 1) with the same `late_ticks`: then every tick of its 100 ms
/// interval, the one that published it included, woke within a quarter period of its deadline.
/// Returns it and `true`, or after [`CLEAN_TRIES`] Diagnostics without such an interval the last
/// one and `false`.
fn clean_diagnostics(r: &mut Reader<Diagnostics>, after: u64, from_ns: u64) -> (Diagnostics, bool) {
    let mut prev: Option<Diagnostics> = None;
    for _ in 0..CLEAN_TRIES {
        let d = wait_for("a new Diagnostics", BOUND, || {
            r.latest()
                .unwrap()
                .filter(|d| d.seq > after && d.timestamp_ns >= from_ns)
        });
        if prev.is_some_and(|p| p.seq + 1 == d.seq && p.late_ticks == d.late_ticks) {
            return (d, true);
        }
        prev = Some(d);
    }
    (prev.unwrap(), false)
}

/// AvatarState once per step of the 1 kHz timer clock: a reader taking one sample per 20 ms sees
/// only the newest sample each time, a newer one each time, one per step; and between two
/// Diagnostics every deadline of the 1 ms schedule is either a tick or a counted overrun, also
/// across a stall of the service.
#[test]
fn avatar_state_flows_at_1khz_and_a_slow_reader_sees_only_the_newest() {
    let _g = serial();
    let inst = Instance::new("rate", Duration::from_secs(90));
    let serve = inst.spawn("serve", &["serve"]);
    let domain = inst.domain();
    let mut fast = Reader::<AvatarState>::avatar(&domain).unwrap();
    let mut slow =
        Reader::<AvatarState>::attach(&domain, shm_types::topology::AVATAR_STATE, "slow-reader")
            .unwrap();
    let mut diag = Reader::<Diagnostics>::diagnostics(&domain).unwrap();
    let first = wait_for("the first AvatarState", START, || fast.latest().unwrap());

    // The slow reader: each read finds one waiting sample (two if one arrived during the
    // drain), newer than the last, and the samples are numbered one per step.
    let _ = slow.latest().unwrap();
    let mut reads: Vec<AvatarState> = Vec::with_capacity(SLOW_READS);
    for _ in 0..SLOW_READS {
        std::thread::sleep(SLOW_READ_PAUSE);
        let (s, n) = wait_for("a new AvatarState for the slow reader", BOUND, || {
            let (s, n) = slow.latest_counted().unwrap();
            s.map(|s| (s, n))
        });
        assert!(
            n <= 2,
            "the slow reader found {n} samples waiting: it must keep only the newest"
        );
        if let Some(p) = reads.last() {
            assert!(
                s.step_index > p.step_index,
                "the newest sample must be newer than the last read ({} -> {})",
                p.step_index,
                s.step_index
            );
            assert_eq!(
                s.seq - p.seq,
                s.step_index - p.step_index,
                "one AvatarState per step"
            );
            assert!(s.timestamp_ns > p.timestamp_ns);
        }
        reads.push(s);
    }
    let (a, b) = (reads[0], reads[reads.len() - 1]);
    // Each step starts at its own deadline or after it, the deadlines 1 ms apart (skipped ones
    // included): the steps between two samples took at least their periods, less the first
    // one's lateness.
    let d = wait_for("a Diagnostics after the slow reads", BOUND, || {
        diag.latest()
            .unwrap()
            .filter(|d| d.step_index >= b.step_index)
    });
    assert!(
        b.timestamp_ns - a.timestamp_ns + lateness_max_ns(&d)
            >= (b.step_index - a.step_index) * PERIOD_NS,
        "{} steps in {} ns of the samples' own clock (lateness max {} us): faster than 1 kHz",
        b.step_index - a.step_index,
        b.timestamp_ns - a.timestamp_ns,
        d.lateness_us.max
    );

    // The schedule, from the service's own counts: between two Diagnostics the 1 ms deadlines
    // passed are the ticks plus the overruns, to the lateness of the two publishing ticks. A
    // stall (the service stopped for STALL) makes the loop miss deadlines, which it must count.
    let (d1, clean1) = clean_diagnostics(&mut diag, d.seq, 0);
    inst.signal(serve, libc::SIGSTOP);
    std::thread::sleep(STALL);
    inst.signal(serve, libc::SIGCONT);
    let (d2, clean2) = clean_diagnostics(&mut diag, d1.seq, d1.timestamp_ns + SCHEDULE_WINDOW_NS);
    assert_eq!(d2.clock, clock_mode::TIMER);
    assert_eq!(d2.rate_hz, RATE_HZ);
    assert_eq!(d2.session, d1.session);
    let ticks = d2.ticks - d1.ticks;
    let overruns = d2.overruns - d1.overruns;
    assert!(ticks > 0);
    assert_eq!(d2.step_index - d1.step_index, ticks, "one step per tick");
    let elapsed_ns = d2.timestamp_ns - d1.timestamp_ns;
    let residual = elapsed_ns as i128 - ((ticks + overruns) * PERIOD_NS) as i128;
    // Both publishing ticks woke within a quarter period when their intervals had no late tick;
    // else within the largest lateness the service reports.
    let tolerance = if clean1 && clean2 {
        PERIOD_NS / 4
    } else {
        lateness_max_ns(&d2)
    };
    eprintln!(
        "{ticks} ticks + {overruns} overruns in {elapsed_ns} ns of the service's clock: residual \
         {residual} ns (tolerance {tolerance} ns; clean intervals {clean1}/{clean2}; lateness max \
         {} us)",
        d2.lateness_us.max
    );
    assert!(
        residual.unsigned_abs() <= u128::from(tolerance),
        "{ticks} ticks + {overruns} overruns do not fill {elapsed_ns} ns of 1 ms deadlines \
         (residual {residual} ns, tolerance {tolerance} ns)"
    );
    assert_eq!(
        b.seq - first.seq,
        b.step_index - first.step_index,
        "one AvatarState per step"
    );
    assert!(b.link_count > 0 && b.point_count > 0);
}

fn connected(inst: &Instance) {
    let domain = inst.domain();
    let mut diag = Reader::<Diagnostics>::diagnostics(&domain).unwrap();
    diagnostics_until(&mut diag, "device and mocap connected", START, |d| {
        d.device_connected == 1 && d.mocap_connected == 1 && d.device_seq > 0 && d.mocap_seq > 0
    });
    let mut avatar = Reader::<AvatarState>::avatar(&domain).unwrap();
    wait_for("an AvatarState echoing both inputs", BOUND, || {
        avatar
            .latest()
            .unwrap()
            .filter(|a| a.device_seq > 0 && a.mocap_seq > 0)
    });
}

#[test]
fn processes_start_in_any_order() {
    let _g = serial();
    let orders: [[&str; 3]; 3] = [
        ["device-sim", "mocap", "serve"],
        ["mocap", "serve", "device-sim"],
        ["serve", "device-sim", "mocap"],
    ];
    for (k, order) in orders.iter().enumerate() {
        let inst = Instance::new(&format!("order{k}"), Duration::from_secs(90));
        let mut ids = Vec::new();
        for cmd in order {
            ids.push(inst.spawn(cmd, &[cmd]));
            // The order of the scenario (each process a moment before the next), not a bound.
            std::thread::sleep(Duration::from_millis(300));
        }
        connected(&inst);
        for i in ids {
            assert!(inst.running(i), "a process of order {order:?} exited");
        }
    }
}

#[test]
fn malformed_samples_are_rejected_counted_and_the_last_valid_input_is_used() {
    let _g = serial();
    let inst = Instance::new("malformed", Duration::from_secs(90));
    // Single valid states, published once, must be used: staleness is not what this test is
    // about, and the default (20 ms) would refuse one read after a stall of this test or of the
    // service between stamping and reading it (as in the round trip).
    let serve = inst.spawn("serve", &["serve", "--device-stale-ms", DEVICE_STALE_MS]);
    let domain = inst.domain();
    let mut diag = Reader::<Diagnostics>::diagnostics(&domain).unwrap();
    diagnostics_until(&mut diag, "the service's first Diagnostics", START, |_| {
        true
    });
    let mut avatar = Reader::<AvatarState>::avatar(&domain).unwrap();
    let link = DeviceLink::attach(&domain, DeviceLinkConfig::default()).unwrap();
    let session = link.session();
    let state = |seq: u64| DeviceState {
        seq,
        session,
        timestamp_ns: monotonic_ns(),
        pose: hand_pose(),
        ..DeviceState::default()
    };
    let t = BOUND;

    link.publish_raw(&state(1)).unwrap();
    wait_for("the valid state used", t, || {
        avatar.latest().unwrap().filter(|a| a.device_seq == 1)
    });

    let mut nan = state(2);
    nan.pose.position_m[1] = f64::NAN;
    link.publish_raw(&nan).unwrap();
    diagnostics_until(&mut diag, "a NaN state rejected", t, |d| {
        d.rejected.nonfinite == 1
    });

    let mut quat = state(3);
    quat.pose.rotation_xyzw = [0.0, 0.0, 0.5, 1.0];
    link.publish_raw(&quat).unwrap();
    diagnostics_until(&mut diag, "a non-unit quaternion rejected", t, |d| {
        d.rejected.non_unit_quaternion == 1
    });

    link.publish_raw(&state(1)).unwrap();
    diagnostics_until(&mut diag, "a sequence going back rejected", t, |d| {
        d.rejected.sequence_not_increasing == 1
    });

    let mocap = MocapSource::attach(&domain).unwrap();
    let mut frame = MocapFrame {
        seq: 1,
        session: 7,
        count: 1,
        ..MocapFrame::default()
    };
    frame.points[0] = TrackedPoint {
        point: point::HEAD,
        weight: 1.0,
        pose: hand_pose(),
        ..TrackedPoint::INACTIVE
    };
    mocap.publish_raw(&frame).unwrap();
    wait_for("the valid mocap frame used", t, || {
        avatar.latest().unwrap().filter(|a| a.mocap_seq == 1)
    });
    let mut wrong_count = frame;
    wrong_count.seq = 2;
    wrong_count.count = 99;
    mocap.publish_raw(&wrong_count).unwrap();
    diagnostics_until(&mut diag, "a frame with a wrong count rejected", t, |d| {
        d.rejected.count_out_of_range == 1
    });
    let mut weight = frame;
    weight.seq = 3;
    weight.points[0].weight = 2.0;
    mocap.publish_raw(&weight).unwrap();
    let d = diagnostics_until(&mut diag, "a frame with a bad weight rejected", t, |d| {
        d.rejected.out_of_range == 1
    });
    assert_eq!(d.rejected_inputs, 5);

    // The step kept using the last valid inputs: a step after every rejection above.
    let a = wait_for("an AvatarState after the rejections", t, || {
        avatar
            .latest()
            .unwrap()
            .filter(|a| a.step_index > d.step_index)
    });
    assert_eq!((a.device_seq, a.mocap_seq), (1, 1));
    assert_eq!(a.flags & shm_types::avatar_flags::NONFINITE, 0);
    assert!(a.points[..a.point_count as usize].iter().all(|p| p
        .pose
        .position_m
        .iter()
        .all(|x| x.is_finite())));

    // A valid state after the rejected ones is used again.
    link.publish_raw(&state(10)).unwrap();
    wait_for("the next valid state used", t, || {
        avatar.latest().unwrap().filter(|a| a.device_seq == 10)
    });
    drop((link, mocap, avatar, diag));
    let (status, out, _) = inst.stop(serve);
    assert!(status.success());
    let summary: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(summary["rejected_inputs"], 5);
}

#[test]
fn a_second_service_instance_is_refused() {
    let _g = serial();
    let inst = Instance::new("second", Duration::from_secs(60));
    let first = inst.spawn("serve", &["serve"]);
    let domain = inst.domain();
    let mut diag = Reader::<Diagnostics>::diagnostics(&domain).unwrap();
    let d = diagnostics_until(&mut diag, "the first service running", START, |_| true);
    let second = inst.spawn("serve2", &["serve"]);
    let (status, _, err) = inst.finish(second, START);
    assert_eq!(status.code(), Some(1), "{err}");
    assert!(err.contains("already running"), "{err}");
    // The first one keeps publishing: a Diagnostics of its session newer than any published
    // before the second was refused.
    let _ = diag.latest().unwrap();
    let last = diag.last().copied().unwrap_or(d);
    diagnostics_until(&mut diag, "the first service still running", BOUND, |n| {
        n.session == d.session && n.seq > last.seq
    });
    assert!(inst.running(first));
}
