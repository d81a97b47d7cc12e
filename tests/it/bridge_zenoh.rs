//! `manikin bridge --zenoh` between two iceoryx2 domains on this machine, as between two hosts:
//! domain A is the mocap room (`manikin mocap`, a reader, a bridge with `--remote-service`),
//! domain B the service's host (`manikin serve`, a bridge listening on 127.0.0.1 at a free port).
//! Explicit endpoints, scouting off (the bridge's default), no multicast.
//!
//! - a clip played into A drives B's service, and its AvatarState errors are those of the same
//!   clip played by a local bridge; every frame the mocap source published reaches B's service;
//! - B's AvatarState reaches a reader in A at the decimated rate (counted over the samples' own
//!   timestamps), with B's Diagnostics;
//! - killing either bridge makes B's points hold, then fade, as when a local bridge stops; a
//!   restarted bridge resumes them, the other one reconnecting by itself;
//! - the device services are refused.

#![allow(clippy::unwrap_used)] // tests: a panic is a failure report

use std::collections::BTreeMap;
use std::process::Command;
use std::time::{Duration, Instant};

use crate::support::{serial, wait_for, Instance, BOUND};
use client::Reader;
use shm_types::{point, point_flags, topology, AvatarState, Diagnostics};

/// The AvatarState rate the service's bridge sends to A, Hz.
const AVATAR_HZ: f64 = 50.0;
/// The clip and the mocap rate.
const CLIP: &str = "tests/data/mocapbank.bvh";
const MOCAP_HZ: u64 = 120;
/// Seconds of the clip played (lead-in 1 s, then the motion).
const PLAY_S: &str = "3.5";
/// The errors are compared over the steps that used frames `FROM_SEQ..=TO_SEQ` (1.5 s to 3.3 s
/// of play at 120 Hz: after the lead-in and the service's 300 ms fade-in).
const FROM_SEQ: u64 = 180;
const TO_SEQ: u64 = 400;

/// A TCP port free on 127.0.0.1 now.
pub(crate) fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// The counts a bridge prints as it ends: `manikin bridge: carried k=v ...`.
pub(crate) fn carried(err: &str) -> BTreeMap<String, u64> {
    let line = err
        .lines()
        .find(|l| l.starts_with("manikin bridge: carried "))
        .unwrap_or_else(|| panic!("no counts line in: {err}"));
    line["manikin bridge: carried ".len()..]
        .split_whitespace()
        .map(|kv| {
            let (k, v) = kv.split_once('=').unwrap();
            (k.to_string(), v.parse().unwrap())
        })
        .collect()
}

fn service_bridge(b: &Instance, port: u16, key: &str) -> usize {
    let hz = AVATAR_HZ.to_string();
    let listen = format!("tcp/127.0.0.1:{port}");
    b.spawn(
        "bridge-b",
        &[
            "bridge",
            "--zenoh",
            "--listen",
            &listen,
            "--key",
            key,
            "--avatar-hz",
            &hz,
        ],
    )
}

fn remote_bridge(a: &Instance, port: u16, key: &str) -> usize {
    let connect = format!("tcp/127.0.0.1:{port}");
    a.spawn(
        "bridge-a",
        &[
            "bridge",
            "--zenoh",
            "--remote-service",
            "--connect",
            &connect,
            "--key",
            key,
        ],
    )
}

/// A reader of `domain`'s AvatarState that sees every step: one second of samples buffered.
pub(crate) fn every_step(domain: &client::Domain) -> Reader<AvatarState> {
    Reader::attach_buffered(
        domain,
        topology::AVATAR_STATE,
        "test-every-step",
        topology::RECORDER_BUFFER_SIZE,
    )
    .unwrap()
}

/// Per point, the RMS position error of the steps that used frames FROM_SEQ..=TO_SEQ, read from
/// `r` (every step: [`every_step`]) until a step used a frame past TO_SEQ (or the source ended:
/// `done`). The reader must lose no step of the window (consecutive seqs), so the errors are those
/// of every step that used the window's frames, however the test process was scheduled; which
/// frames the service used depends on the service's and the bridges' timing and is only printed
/// (that every frame reached the service is the bridges' and the service's counts, below).
fn errors_over_the_window(
    r: &mut Reader<AvatarState>,
    mut done: impl FnMut() -> bool,
) -> BTreeMap<u32, (f64, usize)> {
    let mut sums: BTreeMap<u32, (f64, usize)> = BTreeMap::new();
    // Per point, the steps flagged HELD (printed; see the test's report).
    let mut held: BTreeMap<u32, usize> = BTreeMap::new();
    let mut used = std::collections::BTreeSet::new();
    let mut prev_seq: Option<u64> = None;
    let end = Instant::now() + BOUND;
    loop {
        assert!(
            Instant::now() < end,
            "no step used frame {TO_SEQ} within {BOUND:?}"
        );
        let Some(a) = r.oldest().unwrap() else {
            assert!(
                !done(),
                "the mocap source ended before frame {TO_SEQ} was used"
            );
            std::thread::sleep(Duration::from_micros(300));
            continue;
        };
        if a.mocap_seq >= FROM_SEQ {
            // From the window's first step on, no step is missing.
            if let Some(p) = prev_seq {
                assert_eq!(a.seq, p + 1, "the reader lost steps {} to {}", p + 1, a.seq);
            }
            prev_seq = Some(a.seq);
        }
        if a.mocap_seq > TO_SEQ {
            break;
        }
        if a.mocap_seq >= FROM_SEQ {
            used.insert(a.mocap_seq);
            for p in &a.points[..a.point_count as usize] {
                if p.flags & point_flags::ACTIVE != 0 {
                    if p.flags & point_flags::HELD != 0 {
                        *held.entry(p.point).or_default() += 1;
                    }
                    let e = sums.entry(p.point).or_default();
                    e.0 += p.error_m * p.error_m;
                    e.1 += 1;
                }
            }
        }
    }
    eprintln!(
        "the steps used {} of the window's {} frames; steps flagged HELD per point: {held:?}",
        used.len(),
        TO_SEQ - FROM_SEQ + 1
    );
    sums.into_iter()
        .map(|(k, (s, n))| (k, ((s / n as f64).sqrt(), n)))
        .collect()
}

/// The clip played by a local `manikin mocap` into a local `manikin serve`: the reference errors.
fn local_errors() -> BTreeMap<u32, (f64, usize)> {
    let l = Instance::new("brL", Duration::from_secs(60));
    l.spawn("serve", &["serve"]);
    let mut diag = Reader::<Diagnostics>::diagnostics(&l.domain()).unwrap();
    crate::support::diagnostics_until(&mut diag, "the local service running", BOUND, |_| true);
    let mut avatar = every_step(&l.domain());
    let hz = MOCAP_HZ.to_string();
    let m = l.spawn(
        "mocap",
        &["mocap", CLIP, "--rate-hz", &hz, "--duration", PLAY_S],
    );
    let e = errors_over_the_window(&mut avatar, || !l.running(m));
    let _ = l.finish(m, BOUND);
    e
}

#[test]
fn a_clip_in_a_drives_b_as_a_local_bridge_and_b_reaches_a_decimated() {
    let _g = serial();
    let reference = local_errors();

    let a = Instance::new("brA", Duration::from_secs(90));
    let b = Instance::new("brB", Duration::from_secs(90));
    let (port, key) = (free_port(), format!("manikin-test-{}", std::process::id()));
    let serve = b.spawn("serve", &["serve"]);
    let bridge_b = service_bridge(&b, port, &key);
    let bridge_a = remote_bridge(&a, port, &key);
    // B's Diagnostics in A: the session is up, both ways declared.
    let mut diag_a = Reader::<Diagnostics>::diagnostics(&a.domain()).unwrap();
    let first =
        crate::support::diagnostics_until(&mut diag_a, "B's Diagnostics in A", BOUND, |_| true);
    let mut avatar_b = every_step(&b.domain());
    let session_b = wait_for("B's AvatarState", BOUND, || avatar_b.latest().unwrap()).session;

    let hz = MOCAP_HZ.to_string();
    let mocap = a.spawn(
        "mocap",
        &["mocap", CLIP, "--rate-hz", &hz, "--duration", PLAY_S],
    );
    // Every AvatarState A receives while the clip plays, and B's own errors over the window.
    let domain_a = a.domain();
    let reading = std::thread::spawn(move || {
        let mut avatar_a = every_step(&domain_a);
        let mut got: Vec<AvatarState> = Vec::new();
        let end = Instant::now() + BOUND;
        while Instant::now() < end && got.len() < 150 {
            match avatar_a.oldest().unwrap() {
                Some(s) => got.push(s),
                None => std::thread::sleep(Duration::from_millis(1)),
            }
        }
        got
    });
    let bridged = errors_over_the_window(&mut avatar_b, || false);
    let in_a = reading.join().unwrap();
    let (code, _, mocap_err) = a.finish(mocap, BOUND);
    assert!(code.success(), "{mocap_err}");
    eprintln!("{mocap_err}");

    // The errors are those of the local bridge (the bridges add well under a millisecond to
    // frames 8 ms apart), for the same points: no worse than the local ones by more than half
    // and a millimetre.
    eprintln!("RMS error per point, local vs bridged: {reference:?} {bridged:?}");
    assert_eq!(
        reference.keys().collect::<Vec<_>>(),
        bridged.keys().collect::<Vec<_>>(),
        "the same points are driven"
    );
    assert!(!bridged.is_empty());
    for (p, (e, n)) in &bridged {
        let (r, _) = reference[p];
        assert!(*n >= 100, "point {p}: only {n} steps in the window");
        assert!(
            *e <= 1.5 * r + 0.001,
            "point {}: RMS error {e:.4} m through the bridges, {r:.4} m locally",
            point::name_of(*p).unwrap()
        );
    }

    // A's AvatarState is B's, decimated: one sample per 1/AVATAR_HZ of its own timestamps.
    assert!(in_a.len() >= 100, "{} AvatarStates reached A", in_a.len());
    let period_ns = (1e9 / AVATAR_HZ) as u64;
    // Slots of 1/AVATAR_HZ between two samples A received in which it received none.
    let mut missing_slots = 0;
    for w in in_a.windows(2) {
        missing_slots +=
            (w[1].timestamp_ns / period_ns).saturating_sub(w[0].timestamp_ns / period_ns + 1);
        assert_eq!(w[1].session, session_b, "A reads B's service");
        assert!(
            w[1].seq > w[0].seq,
            "seq went back: {} then {}",
            w[0].seq,
            w[1].seq
        );
        // Never two in one period of the samples' timestamps.
        assert!(w[1].timestamp_ns / period_ns > w[0].timestamp_ns / period_ns);
    }
    let span_ns = in_a.last().unwrap().timestamp_ns - in_a[0].timestamp_ns;
    let periods = span_ns as f64 / period_ns as f64;
    let intervals = (in_a.len() - 1) as f64;
    assert!(
        intervals <= periods + 1.0,
        "{intervals} intervals over {periods:.1} periods of 1/{AVATAR_HZ} s"
    );
    // And A's Diagnostics are B's, the service's own 10 Hz.
    let d = crate::support::diagnostics_until(&mut diag_a, "newer Diagnostics in A", BOUND, |d| {
        d.seq > first.seq
    });
    assert_eq!(d.session, first.session);
    assert!(d.mocap_seq > 0, "B's service used the frames: {d:?}");

    // Accounting: every frame published in A (seq 1 to n) was sent by bridge A, received by
    // bridge B and accepted by B's service (none refused, the last one used).
    let (_, _, err_a) = a.stop(bridge_a);
    let (_, _, err_b) = b.stop(bridge_b);
    let (ca, cb) = (carried(&err_a), carried(&err_b));
    eprintln!("bridge A {ca:?}\nbridge B {cb:?}");
    let n = ca["mocap_out"];
    assert!(n > TO_SEQ, "bridge A sent {n} frames: {err_a}");
    assert_eq!(
        ca["mocap_gaps"], 0,
        "bridge A's buffer dropped frames: {err_a}"
    );
    // Every slot of 1/AVATAR_HZ A received no AvatarState in is one B sent none in (B reads the
    // newest AvatarState: a slot passes unsent only when B or the service was descheduled for a
    // whole period, which B counts); so a stall cannot fail this, a lost sample does.
    eprintln!(
        "{intervals} intervals over {periods:.1} periods of 1/{AVATAR_HZ} s in A: {missing_slots} \
         slots without a sample; bridge B skipped {} slots",
        cb["avatar_slots_skipped"]
    );
    assert!(
        missing_slots <= cb["avatar_slots_skipped"],
        "A received no AvatarState in {missing_slots} slots of 1/{AVATAR_HZ} s, bridge B skipped \
         only {}: {err_b}",
        cb["avatar_slots_skipped"]
    );
    assert_eq!(cb["mocap_in"], n, "bridge B published every frame: {err_b}");
    assert_eq!(cb["stale"], 0, "no frame judged stale on loopback: {err_b}");
    assert_eq!(cb["malformed"] + ca["malformed"], 0);
    assert!(ca["avatar_in"] >= in_a.len() as u64 && cb["avatar_out"] >= ca["avatar_in"]);
    let mut diag_b = Reader::<Diagnostics>::diagnostics(&b.domain()).unwrap();
    let db = crate::support::diagnostics_until(&mut diag_b, "B's Diagnostics", BOUND, |_| true);
    assert_eq!(db.rejected_inputs, 0, "{:?}", db.rejected);
    assert_eq!(db.mocap_seq, n, "the service used the last frame");
    drop((diag_a, diag_b, avatar_b));
    b.stop(serve);
    assert!(a.leftover_files().is_empty(), "{:?}", a.leftover_files());
    assert!(b.leftover_files().is_empty(), "{:?}", b.leftover_files());
}

/// The left hand's flags and the frame of AvatarState `a`.
pub(crate) fn left_hand_of(a: &AvatarState) -> Option<(u32, u64)> {
    let p = a.points[..a.point_count as usize]
        .iter()
        .find(|p| p.point == point::LEFT_HAND)?;
    Some((p.flags, a.mocap_seq))
}

/// The left hand's flags and the frame of the newest AvatarState of B.
pub(crate) fn left_hand(r: &mut Reader<AvatarState>) -> Option<(u32, u64)> {
    left_hand_of(&r.latest().unwrap()?)
}

/// Waits until B's left hand follows frames newer than `after`, ten frames in a row beyond the
/// first one seen (the frames flow again, not one frame); returns the last frame's seq.
pub(crate) fn tracking(r: &mut Reader<AvatarState>, after: u64, what: &str) -> u64 {
    let mut first = None;
    // The hand's (flags, frame) as they change, for the failure message.
    let mut seen: Vec<(u32, u64)> = Vec::new();
    let end = Instant::now() + BOUND;
    loop {
        if let Some((f, seq)) = left_hand(r) {
            if seen.last() != Some(&(f, seq)) && seen.len() < 200 {
                seen.push((f, seq));
            }
            if seq > after {
                let first = *first.get_or_insert(seq);
                if f & point_flags::ACTIVE != 0 && f & point_flags::HELD == 0 && seq >= first + 10 {
                    return seq;
                }
            }
        }
        assert!(
            Instant::now() < end,
            "timed out after {BOUND:?} waiting for {what}: the left hand's (flags, frame) after frame {after}: {seen:?}"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// How the frames end before the hand fades.
#[derive(Clone, Copy, PartialEq, Eq)]
pub(crate) enum Ending {
    /// They stop: the hand is held on the last one, then fades, the frame not moving.
    Stop,
    /// They trickle in late (a throttled link) until they are stale: the hand fades on the last
    /// one it had, held or not meanwhile.
    Trickle,
}

/// After the frames stop ([`Ending::Stop`]): the hand is held (flag HELD) on the last frame, then
/// faded out (inactive), the frame not moving; or ([`Ending::Trickle`]) faded out. Every step is
/// read (`r` is [`every_step`]'s; none may be lost), so a descheduled test cannot miss the hold.
/// Returns the last frame's seq.
pub(crate) fn held_then_faded(r: &mut Reader<AvatarState>, what: &str, ending: Ending) -> u64 {
    // The hand's (flags, frame) as they change, for the failure message.
    let mut seen: Vec<(u32, u64)> = Vec::new();
    let mut held_seq = None;
    let mut prev_seq: Option<u64> = None;
    let end = Instant::now() + BOUND;
    loop {
        let Some(a) = r.oldest().unwrap() else {
            assert!(
                Instant::now() < end,
                "{what}: not held then faded within {BOUND:?}: {seen:?}"
            );
            std::thread::sleep(Duration::from_millis(2));
            continue;
        };
        if let Some(p) = prev_seq {
            assert_eq!(
                a.seq,
                p + 1,
                "{what}: the reader lost steps {} to {}",
                p + 1,
                a.seq
            );
        }
        prev_seq = Some(a.seq);
        if let Some((f, seq)) = left_hand_of(&a) {
            if seen
                .last()
                .is_none_or(|&(lf, ls)| lf != f || (ls != seq && seen.len() < 200))
            {
                seen.push((f, seq));
            }
            if f & point_flags::HELD != 0 && held_seq.is_none() {
                held_seq = Some(seq);
            }
            // A hold the frames ended (a slow moment before the kill, read from the buffer) is
            // not the last one.
            if f & point_flags::ACTIVE != 0 && f & point_flags::HELD == 0 {
                held_seq = None;
            }
            if f & point_flags::ACTIVE == 0 {
                if ending == Ending::Stop {
                    let held = held_seq
                        .unwrap_or_else(|| panic!("{what}: faded without a hold: {seen:?}"));
                    assert_eq!(held, seq, "{what}: no frame arrived while held: {seen:?}");
                }
                return seq;
            }
        }
    }
}

#[test]
fn a_lost_bridge_holds_then_fades_the_points_and_reconnection_resumes_them() {
    let _g = serial();
    let a = Instance::new("brKA", Duration::from_secs(120));
    let b = Instance::new("brKB", Duration::from_secs(120));
    let (port, key) = (free_port(), format!("manikin-test-k{}", std::process::id()));
    let serve = b.spawn(
        "serve",
        &[
            "serve",
            "--mocap-timeout-ms",
            "200",
            "--mocap-fade-ms",
            "300",
        ],
    );
    let bridge_b = service_bridge(&b, port, &key);
    let bridge_a = remote_bridge(&a, port, &key);
    let mocap = a.spawn("mocap", &["mocap", "--scripted"]);
    // Every step, for `held_then_faded` (`tracking` reads the newest, draining the rest).
    let mut avatar = every_step(&b.domain());
    let seq = tracking(&mut avatar, 0, "the scripted mocap driving B");

    // The mocap room's bridge dies: B's service holds, then fades, as for a silent local bridge.
    a.signal(bridge_a, libc::SIGKILL);
    let _ = a.finish(bridge_a, BOUND);
    let last = held_then_faded(&mut avatar, "bridge A killed", Ending::Stop);
    assert!(last >= seq);
    // Restarted, it resumes the same source's frames (the seq goes on: none refused).
    let bridge_a = remote_bridge(&a, port, &key);
    let seq = tracking(&mut avatar, last, "bridge A restarted");

    // The service host's bridge dies (its publisher with it): the same hold and fade. Restarted
    // on the same port, bridge A (not restarted) reconnects by itself.
    b.signal(bridge_b, libc::SIGKILL);
    let _ = b.finish(bridge_b, BOUND);
    let last = held_then_faded(&mut avatar, "bridge B killed", Ending::Stop);
    assert!(last >= seq);
    let bridge_b = service_bridge(&b, port, &key);
    tracking(
        &mut avatar,
        last,
        "bridge B restarted, bridge A reconnected",
    );

    let mut diag = Reader::<Diagnostics>::diagnostics(&b.domain()).unwrap();
    // Connected (a frame within the 200 ms timeout): a Diagnostics saying so, not the first one
    // read, which a stall of a bridge for 200 ms may make say otherwise.
    let d = crate::support::diagnostics_until(&mut diag, "B's mocap connected", BOUND, |d| {
        d.mocap_connected == 1
    });
    assert_eq!(d.rejected_inputs, 0, "{:?}", d.rejected);
    drop((avatar, diag));
    for (inst, i) in [(&a, mocap), (&a, bridge_a), (&b, bridge_b), (&b, serve)] {
        let (status, _, err) = inst.stop(i);
        assert!(status.success(), "{err}");
    }
    assert!(a.leftover_files().is_empty(), "{:?}", a.leftover_files());
    assert!(b.leftover_files().is_empty(), "{:?}", b.leftover_files());
}

#[test]
fn the_device_services_are_refused_with_the_reason() {
    for allow in ["mocap,device", "device/state", "WrenchCommand"] {
        let out = Command::new(env!("CARGO_BIN_EXE_manikin"))
            .args([
                "bridge",
                "--zenoh",
                "--prefix",
                "it-bridge-refused",
                "--allow",
                allow,
            ])
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "--allow {allow}: {err}");
        assert!(
            err.contains("never leave this host") && err.contains("delayed system"),
            "--allow {allow}: {err}"
        );
    }
    // Endpoints are explicit TCP ones.
    let out = Command::new(env!("CARGO_BIN_EXE_manikin"))
        .args(["bridge", "--zenoh", "--prefix", "it-bridge-refused"])
        .args(["--connect", "udp/224.0.0.224:7446"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(client::domain::instance_files("it-bridge-refused").is_empty());
}

/// A zenoh peer of the test's own, connected to `port` with scouting off.
fn test_peer(port: u16) -> zenoh::Session {
    use zenoh::Wait;
    let mut c = zenoh::Config::default();
    for (k, v) in [
        ("mode", "\"peer\"".to_string()),
        ("connect/endpoints", format!("[\"tcp/127.0.0.1:{port}\"]")),
        ("listen/endpoints", "[]".to_string()),
        ("scouting/multicast/enabled", "false".to_string()),
        ("scouting/gossip/enabled", "false".to_string()),
    ] {
        c.insert_json5(k, &v).unwrap();
    }
    zenoh::open(c).wait().unwrap()
}

/// Malformed remote samples (too short, another schema version, NaN) are counted and dropped by
/// the bridge; a duplicate and an older frame reach the service, whose sequence check refuses
/// them as it does a local bridge's.
#[test]
fn malformed_remote_samples_are_dropped_and_duplicates_refused_by_the_service() {
    use zenoh::Wait;
    let _g = serial();
    let b = Instance::new("brM", Duration::from_secs(60));
    let (port, key) = (free_port(), format!("manikin-test-m{}", std::process::id()));
    let serve = b.spawn("serve", &["serve"]);
    let mut diag = Reader::<Diagnostics>::diagnostics(&b.domain()).unwrap();
    crate::support::diagnostics_until(&mut diag, "the service running", BOUND, |_| true);
    let bridge = service_bridge(&b, port, &key);
    let peer = test_peer(port);
    let good_key = format!("{key}/mocap/frame/manikin.MocapFrame.v1");
    // The bridge's AvatarState reaching the test's peer: connected, both ways declared.
    let avatars = peer
        .declare_subscriber(format!("{key}/avatar/state/*"))
        .wait()
        .unwrap();
    wait_for("AvatarState from the bridge", BOUND, || {
        avatars.try_recv().unwrap()
    });

    let mut frame = shm_types::MocapFrame {
        seq: 5,
        session: 77,
        count: 1,
        ..Default::default()
    };
    frame.points[0].point = point::HEAD;
    frame.points[0].pose.position_m = [0.1, 0.0, 1.6];
    frame.points[0].weight = 1.0;
    let bytes = |f: &shm_types::MocapFrame| shm_types::bytes::as_bytes(f).to_vec();
    let mut nan = frame;
    nan.seq = 6;
    nan.points[0].twist[2] = f64::NAN;
    let put = |k: &str, b: Vec<u8>| peer.put(k, b).wait().unwrap();
    put(&good_key, bytes(&frame)[..100].to_vec());
    put(
        &format!("{key}/mocap/frame/manikin.MocapFrame.v0"),
        bytes(&frame),
    );
    put(&good_key, bytes(&nan));
    put(&good_key, bytes(&frame)); // seq 5: used
    let used =
        crate::support::diagnostics_until(&mut diag, "frame 5 used", BOUND, |d| d.mocap_seq == 5);
    assert_eq!(used.rejected_inputs, 0, "{:?}", used.rejected);
    // The service reads the newest frame only: one refusal at a time.
    put(&good_key, bytes(&frame)); // seq 5 again: a duplicate
    crate::support::diagnostics_until(&mut diag, "the duplicate refused", BOUND, |d| {
        d.rejected.sequence_not_increasing >= 1
    });
    let mut older = frame;
    older.seq = 4;
    put(&good_key, bytes(&older)); // reordered
    let d = crate::support::diagnostics_until(&mut diag, "the older frame refused", BOUND, |d| {
        d.rejected.sequence_not_increasing >= 2
    });
    assert_eq!(d.rejected.sequence_not_increasing, 2, "{:?}", d.rejected);
    assert_eq!(
        d.rejected_inputs, 2,
        "only the sequence check refused: {:?}",
        d.rejected
    );
    assert_eq!(d.mocap_seq, 5);

    drop(avatars);
    peer.close().wait().unwrap();
    let (status, _, err) = b.stop(bridge);
    assert!(status.success(), "{err}");
    let c = carried(&err);
    assert_eq!(c["malformed"], 3, "{err}");
    assert_eq!(
        c["mocap_in"], 3,
        "the good frame, its duplicate and the older one: {err}"
    );
    drop(diag);
    b.stop(serve);
    assert!(b.leftover_files().is_empty(), "{:?}", b.leftover_files());
}
