//! `manikin mocap` as a real process: a BVH file replayed in real time, live JSON lines on stdin
//! (one malformed), and a bad file; a subscriber of the instance reads the MocapFrames.

#![allow(clippy::unwrap_used)] // tests: a panic is a failure report

mod ipc_support;

use std::io::{Read, Write};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use client::Reader;
use ipc_support::{serial, Instance};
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
    let mut frames = Vec::new();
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

#[test]
fn bvh_file_is_published_in_real_time_at_the_asked_rate() {
    let _g = serial();
    let inst = Instance::new("mocap_bvh", Duration::from_secs(60));
    let mut reader =
        Reader::<MocapFrame>::attach(&inst.domain(), topology::MOCAP_FRAME, "test-reader").unwrap();
    let child = bin()
        .args(["mocap", "tests/data/mocapbank.bvh", "--rate-hz", "200"])
        .args(["--duration", "2", "--right-hand", "--prefix", &inst.prefix])
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let frames = collect(&mut reader, Duration::from_secs(20), |f| {
        f.last().is_some_and(|l| l.source_time_ns >= 1_900_000_000)
    });
    let (code, _, err) = wait(child, Duration::from_secs(20));
    assert_eq!(code, Some(0), "{err}");
    assert!(frames.len() > 50, "{} frames; {err}", frames.len());
    for w in frames.windows(2) {
        assert!(w[1].seq > w[0].seq, "seq {} then {}", w[0].seq, w[1].seq);
        assert!(w[1].source_time_ns > w[0].source_time_ns);
        assert!(w[1].timestamp_ns > w[0].timestamp_ns);
        assert_eq!(w[1].session, w[0].session);
    }
    for f in &frames {
        check_frame(f);
        assert_eq!(f.count, 6, "all six points of mocapbank.bvh");
    }
    // The publish rate, from the bridge's own timestamps: 200 Hz.
    let (a, b) = (frames[0], frames[frames.len() - 1]);
    let rate = (b.seq - a.seq) as f64 / ((b.timestamp_ns - a.timestamp_ns) as f64 * 1e-9);
    assert!((170.0..230.0).contains(&rate), "publish rate {rate} Hz");
    // source_time advances 5 ms per frame.
    let dt = (b.source_time_ns - a.source_time_ns) as f64 / (b.seq - a.seq) as f64;
    assert!((dt - 5e6).abs() < 0.5e6, "{dt} ns per frame");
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
    let lines = [
        r#"{"t": 0.00, "points": {"left_hand": {"position": [0.3, 0.2, 1.0], "rotation": [1, 0, 0, 0]}, "pelvis": {"position": [0, 0, 0.95]}}}"#,
        r#"{"t": 0.01, "points": {"left_hand": {"position": [0.31, 0.2, 1.0], "rotation": [0.7071068, 0, 0, 0.7071068]}}}"#,
        r#"{"t": 0.02, "points": {"left_hand": {"position": [0.32, "x", 1.0]}}}"#,
        r#"{"points": {"left_hand": {"position": [0.33, 0.2, 1.0]}}}"#,
    ];
    let mut stdin = child.stdin.take().unwrap();
    let mut frames = Vec::new();
    for l in lines {
        writeln!(stdin, "{l}").unwrap();
        stdin.flush().unwrap();
        // One line at a time, so the reader (which keeps the newest sample only) sees each frame.
        frames.extend(collect(&mut reader, Duration::from_millis(500), |f| {
            !f.is_empty()
        }));
    }
    drop(stdin);
    let (code, _, err) = wait(child, Duration::from_secs(10));
    assert_eq!(code, Some(0), "{err}");
    assert_eq!(frames.len(), 3, "{frames:?}\n{err}");
    assert_eq!(
        frames.iter().map(|f| f.seq).collect::<Vec<_>>(),
        vec![1, 2, 3]
    );
    for f in &frames {
        check_frame(f);
    }
    assert_eq!(frames[0].count, 2);
    assert_eq!(frames[1].source_time_ns, 10_000_000);
    // The left hand's second pose: 90° about z, [x, y, z, w] on the wire.
    let lh = frames[1].points[..2].iter().find(|p| p.point == 2).unwrap();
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
    assert!(err.contains("stdin: line 3:"), "{err}");
    assert!(err.contains("3 good lines, 1 refused"), "{err}");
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
    let (code, _, err) = wait(child, Duration::from_secs(10));
    std::fs::remove_dir_all(&dir).unwrap();
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains(&format!("line {}", k + 1)), "{err}");
    assert!(
        inst.leftover_files().is_empty(),
        "{:?}",
        inst.leftover_files()
    );
}
