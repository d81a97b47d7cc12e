//! `manikin mocap` as a real process: a BVH file replayed in real time, live JSON lines on stdin
//! (one malformed), and a bad file; a subscriber of the instance reads the MocapFrames.

#![allow(clippy::unwrap_used)] // tests: a panic is a failure report

use std::io::{Read, Write};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use crate::support::{serial, Instance, BOUND};
use client::Reader;
use shm_types::{topology, validate, MocapFrame};

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_manikin"))
}

/// Waits for `child` (SIGKILL after `timeout`); status code, stdout, stderr.
fn wait(mut child: Child, timeout: Duration) -> (Option<i32>, String, String) {
    let end = Instant::now() + timeout;
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        if Instant::now() > end {
            let _ = child.kill();
        }
        std::thread::sleep(Duration::from_millis(10));
    };
    let (mut out, mut err) = (String::new(), String::new());
    if let Some(mut o) = child.stdout.take() {
        o.read_to_string(&mut out).unwrap();
    }
    if let Some(mut e) = child.stderr.take() {
        e.read_to_string(&mut err).unwrap();
    }
    (status.code(), out, err)
}

/// Every frame published so far, read until `until` says stop or `timeout` passes.
fn collect(
    reader: &mut Reader<MocapFrame>,
    timeout: Duration,
    mut until: impl FnMut(&[MocapFrame]) -> bool,
) -> Vec<MocapFrame> {
    let end = Instant::now() + timeout;
    let mut frames: Vec<MocapFrame> = Vec::new();
    while Instant::now() < end && !until(&frames) {
        if let Some(f) = reader.latest().unwrap() {
            frames.push(f);
        }
        std::thread::sleep(Duration::from_micros(500));
    }
    frames
}

fn check_frame(f: &MocapFrame) {
    assert_eq!(validate::mocap_frame(f), Ok(()), "{f:?}");
    for p in &f.points[..f.count as usize] {
        let q = p.pose.rotation_xyzw;
        let n = (q.iter().map(|x| x * x).sum::<f64>()).sqrt();
        assert!((n - 1.0).abs() < 1e-9, "quaternion norm {n}");
        assert!(p
            .pose
            .position_m
            .iter()
            .chain(&p.twist)
            .all(|x| x.is_finite()));
        assert!(p.pose.position_m.iter().all(|x| x.abs() < 10.0), "{p:?}");
    }
}

/// The bridge's `--rate-hz` in the file test, and its period.
const RATE_HZ: u64 = 200;
const PERIOD_NS: u64 = 1_000_000_000 / RATE_HZ;
/// The file test reads until a frame this far into the motion (source time), then stops the
/// bridge.
const UNTIL_SOURCE_NS: u64 = 1_900_000_000;
/// The bridge is stopped (SIGSTOP .. SIGCONT) for STALL once a frame this far into the motion is
/// read.
const STALL_AT_SOURCE_NS: u64 = 500_000_000;
const STALL: Duration = Duration::from_millis(100);

/// `published N frames, skipped M periods, clock start S ns` from the bridge's stderr.
fn pacing(err: &str) -> (u64, u64, u64) {
    let line = err
        .lines()
        .find(|l| l.contains("manikin mocap: published "))
        .unwrap_or_else(|| panic!("no pacing line: {err}"));
    let n: Vec<u64> = line
        .split(|c: char| !c.is_ascii_digit())
        .filter(|w| !w.is_empty())
        .map(|w| w.parse().unwrap())
        .collect();
    assert_eq!(n.len(), 3, "{line}");
    (n[0], n[1], n[2])
}

/// The file replayed on the bridge's clock at 200 Hz: frame `k` carries source time `k·5 ms`, is
/// published at the bridge's start plus that or later, and the frames are numbered one per
/// published period, the periods skipped after a stall (which the bridge counts) being the only
/// gaps in source time.
#[test]
fn bvh_file_is_published_in_real_time_at_the_asked_rate() {
    let _g = serial();
    let inst = Instance::new("mocap_bvh", Duration::from_secs(60));
    let mut reader =
        Reader::<MocapFrame>::attach(&inst.domain(), topology::MOCAP_FRAME, "test-reader").unwrap();
    let child = bin()
        .args(["mocap", "tests/data/mocapbank.bvh"])
        .args(["--rate-hz", &RATE_HZ.to_string()])
        .args(["--right-hand", "--prefix", &inst.prefix])
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let signal = |sig: i32| {
        // SAFETY: signalling the child this test spawned and has not reaped.
        unsafe { libc::kill(child.id() as libc::pid_t, sig) };
    };
    let reached = |t: u64| move |f: &[MocapFrame]| f.last().is_some_and(|l| l.source_time_ns >= t);
    let mut frames = collect(&mut reader, BOUND, reached(STALL_AT_SOURCE_NS));
    // A stall of the bridge (stopped for STALL): it skips the periods it missed, and counts them.
    signal(libc::SIGSTOP);
    std::thread::sleep(STALL);
    signal(libc::SIGCONT);
    frames.extend(collect(&mut reader, BOUND, reached(UNTIL_SOURCE_NS)));
    signal(libc::SIGINT);
    let (code, _, err) = wait(child, BOUND);
    assert_eq!(code, Some(0), "{err}");
    let b = *frames.last().expect("no frame");
    assert!(
        b.source_time_ns >= UNTIL_SOURCE_NS,
        "the replay never reached {UNTIL_SOURCE_NS} ns: {b:?}; {err}"
    );
    assert!(frames.len() >= 2, "{} frames; {err}", frames.len());
    let (published, skipped, start_ns) = pacing(&err);
    eprintln!(
        "{} frames read; the bridge published {published}, skipped {skipped} periods",
        frames.len()
    );
    assert!(
        published >= b.seq,
        "published {published}, read seq {}",
        b.seq
    );
    for w in frames.windows(2) {
        assert!(w[1].seq > w[0].seq, "seq {} then {}", w[0].seq, w[1].seq);
        assert!(w[1].source_time_ns > w[0].source_time_ns);
        assert!(w[1].timestamp_ns > w[0].timestamp_ns);
        assert_eq!(w[1].session, w[0].session);
    }
    let mut skipped_before = 0;
    for f in &frames {
        check_frame(f);
        assert_eq!(f.count, 6, "all six points of mocapbank.bvh");
        // Source time on the 5 ms grid ...
        assert_eq!(f.source_time_ns % PERIOD_NS, 0, "{f:?}");
        // ... one period per frame, but for the periods skipped so far: never more than the
        // bridge reports, never fewer than before.
        let periods = f.source_time_ns / PERIOD_NS;
        assert!(periods + 1 >= f.seq, "frame {} at period {periods}", f.seq);
        let skipped_here = periods + 1 - f.seq;
        assert!(
            skipped_here >= skipped_before && skipped_here <= skipped,
            "frame {} at period {periods}: {skipped_here} periods skipped before it, the bridge \
             reports {skipped} in all",
            f.seq
        );
        skipped_before = skipped_here;
        // Never early: published at its period's deadline on the bridge's clock, or later.
        assert!(
            f.timestamp_ns >= start_ns + f.source_time_ns,
            "frame {} published {} ns before its time",
            f.seq,
            start_ns + f.source_time_ns - f.timestamp_ns
        );
    }
    // The targets move (the file is replayed, not held): the pelvis travels.
    let pel = |f: &MocapFrame| {
        f.points
            .iter()
            .find(|p| p.point == 0)
            .unwrap()
            .pose
            .position_m
    };
    let (p0, p1) = (pel(&frames[0]), pel(&b));
    let d = ((p1[0] - p0[0]).powi(2) + (p1[1] - p0[1]).powi(2) + (p1[2] - p0[2]).powi(2)).sqrt();
    assert!(d > 1e-3, "pelvis moved {d} m");
    drop(reader);
    assert!(
        inst.leftover_files().is_empty(),
        "{:?}",
        inst.leftover_files()
    );
}

/// Live JSON lines: each good line is one frame, in order, with its content; the malformed third
/// line is refused (reported by line) and publishes nothing, so the frame after the second one
/// carries the fourth line's content.
#[test]
fn live_stdin_publishes_good_lines_and_reports_the_bad_one_by_line() {
    let _g = serial();
    let inst = Instance::new("mocap_live", Duration::from_secs(60));
    let mut reader =
        Reader::<MocapFrame>::attach(&inst.domain(), topology::MOCAP_FRAME, "test-reader").unwrap();
    let mut child = bin()
        .args(["mocap", "--live", "stdin", "--prefix", &inst.prefix])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Each step writes lines, then waits for the frame they must publish (the reader keeps the
    // newest sample only): the seq expected; the third line is malformed.
    let steps: [(&[&str], u64); 3] = [
        (
            &[
                r#"{"t": 0.00, "points": {"left_hand": {"position": [0.3, 0.2, 1.0], "rotation": [1, 0, 0, 0]}, "pelvis": {"position": [0, 0, 0.95]}}}"#,
            ],
            1,
        ),
        (
            &[
                r#"{"t": 0.01, "points": {"left_hand": {"position": [0.31, 0.2, 1.0], "rotation": [0.7071068, 0, 0, 0.7071068]}}}"#,
            ],
            2,
        ),
        (
            &[
                r#"{"t": 0.02, "points": {"left_hand": {"position": [0.32, "x", 1.0]}}}"#,
                r#"{"points": {"left_hand": {"position": [0.33, 0.2, 1.0]}}}"#,
            ],
            3,
        ),
    ];
    let mut stdin = child.stdin.take().unwrap();
    let mut frames: Vec<MocapFrame> = Vec::new();
    for (lines, seq) in steps {
        if let Some(f1) = frames.first() {
            // The fourth line has no "t": the bridge stamps it with its arrival on its clock,
            // which started before frame 1 was published; that must come after the second
            // line's t (0.01 s), so it is written 20 ms after frame 1 (a precondition, not a
            // bound).
            let at = f1.timestamp_ns + 20_000_000;
            while client::clock::monotonic_ns() < at {
                std::thread::sleep(Duration::from_millis(1));
            }
        }
        for l in lines {
            writeln!(stdin, "{l}").unwrap();
        }
        stdin.flush().unwrap();
        let f = collect(&mut reader, BOUND, |f| f.iter().any(|f| f.seq >= seq));
        let f = *f
            .iter()
            .find(|f| f.seq >= seq)
            .unwrap_or_else(|| panic!("no frame {seq} published"));
        assert_eq!(f.seq, seq, "{f:?}");
        frames.push(f);
    }
    drop(stdin);
    let (code, _, err) = wait(child, BOUND);
    assert_eq!(code, Some(0), "{err}");
    for f in &frames {
        check_frame(f);
    }
    assert_eq!(frames[0].count, 2);
    assert_eq!(frames[1].source_time_ns, 10_000_000);
    let left = |f: &MocapFrame| {
        *f.points[..f.count as usize]
            .iter()
            .find(|p| p.point == 2)
            .unwrap()
    };
    // The left hand's second pose: 90° about z, [x, y, z, w] on the wire.
    let lh = left(&frames[1]);
    assert!(
        (lh.pose.rotation_xyzw[2] - std::f64::consts::FRAC_1_SQRT_2).abs() < 1e-6,
        "{lh:?}"
    );
    assert!((lh.pose.position_m[0] - 0.31).abs() < 1e-12);
    assert!(
        lh.twist[0] > 0.5,
        "finite-difference velocity {:?}",
        lh.twist
    );
    // The third frame is the fourth line's: the malformed third line published nothing.
    let lh = left(&frames[2]);
    assert!((lh.pose.position_m[0] - 0.33).abs() < 1e-12, "{lh:?}");
    assert!(err.contains("stdin: line 3:"), "{err}");
    assert!(
        err.contains("3 good lines, 1 refused, 3 frames published"),
        "{err}"
    );
    drop(reader);
    assert!(
        inst.leftover_files().is_empty(),
        "{:?}",
        inst.leftover_files()
    );
}

#[test]
fn a_bad_file_exits_2_with_its_line() {
    let _g = serial();
    let inst = Instance::new("mocap_bad", Duration::from_secs(30));
    let dir = std::env::temp_dir().join(format!("mocap_bad_{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let bvh = std::fs::read_to_string("tests/data/mocapbank.bvh").unwrap();
    // A non-number in the first frame's line.
    let mut lines: Vec<String> = bvh.lines().map(String::from).collect();
    let k = lines
        .iter()
        .position(|l| l.starts_with("Frame Time"))
        .unwrap()
        + 1;
    lines[k] = lines[k].replacen(' ', " nope ", 1);
    let path = dir.join("bad.bvh");
    std::fs::write(&path, lines.join("\n")).unwrap();
    let child = bin()
        .arg("mocap")
        .arg(&path)
        .args(["--prefix", &inst.prefix])
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let (code, _, err) = wait(child, BOUND);
    std::fs::remove_dir_all(&dir).unwrap();
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains(&format!("line {}", k + 1)), "{err}");
    assert!(
        inst.leftover_files().is_empty(),
        "{:?}",
        inst.leftover_files()
    );
}
