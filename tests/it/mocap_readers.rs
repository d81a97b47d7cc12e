//! The motion readers on the shared files, and on random and mutated text: they refuse bad input
//! with a line and a reason and never panic.

#![allow(clippy::unwrap_used)] // tests: a panic is a failure report

use client::bvh::{parse_bvh, Units};
use client::clip::parse_clip;
use client::motion::{parse_motion, Motion, PointMap, LEFT_FOOT, PELVIS, RIGHT_FOOT};
use proptest::prelude::*;

const BVH: &str = include_str!("../data/mocapbank.bvh");
const WALK: &str = include_str!("../data/deepmimic/humanoid3d_walk.txt");

#[test]
fn mocapbank_reads_in_centimetres_and_maps_every_point() {
    let b = parse_bvh(BVH, "mocapbank.bvh").unwrap();
    assert_eq!(b.frames.len(), 455);
    assert_eq!(b.joints.len(), 19);
    assert_eq!(b.metres_per_unit(Units::Auto), 0.01);
    let data = b.to_motion(Units::Auto, "mocapbank.bvh").unwrap();
    let map = PointMap::detect(&data.names);
    assert_eq!(map.name, "mocapbank");
    let m = Motion::new(&data, &map).unwrap();
    assert!((0..6).all(|i| m.is_driven(i)));
    // Y up, metres: the hips stand about 0.94 m above the soles.
    let h = m.rest[PELVIS].unwrap().translation.z - m.rest_floor;
    assert!((0.85..1.05).contains(&h), "{h}");
    // Z up in the manikin's world: the left foot is on +y.
    let (l, r) = (
        m.rest[LEFT_FOOT].unwrap().translation.vector,
        m.rest[RIGHT_FOOT].unwrap().translation.vector,
    );
    assert!(l.y > r.y + 0.1 && (l.z - r.z).abs() < 0.02, "{l} {r}");
    assert!((m.duration() - 454.0 * 0.033333).abs() < 1e-9);
}

#[test]
fn every_shared_clip_reads_and_resamples() {
    for name in ["walk", "run", "jump", "kick", "punch", "getup_faceup"] {
        let path = format!(
            "{}/tests/data/deepmimic/humanoid3d_{name}.txt",
            env!("CARGO_MANIFEST_DIR")
        );
        let text = std::fs::read_to_string(&path).unwrap();
        let data = parse_motion(&text, &path, Units::Auto).unwrap();
        let m = Motion::new(&data, &PointMap::detect(&data.names)).unwrap();
        assert_eq!(m.map_name, "deepmimic");
        // Resampled at 1 kHz the positions are continuous: no jump above 5 cm per ms.
        let mut prev = m.pose(PELVIS, 0.0).unwrap();
        let mut t = 0.0;
        while t < m.duration() {
            t += 1e-3;
            let p = m.pose(PELVIS, t).unwrap();
            assert!(
                (p.translation.vector - prev.translation.vector).norm() < 0.05,
                "{name} at {t}"
            );
            prev = p;
        }
    }
    let c = parse_clip(WALK, "walk").unwrap();
    assert!(c.wrap && c.frames.len() == 39);
}

fn check_error(msg: &str) {
    assert!(
        msg.contains("line ") || msg.contains("the motion") || msg.contains("frame"),
        "no place in: {msg}"
    );
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    #[test]
    fn random_text_never_panics(text in "\\PC{0,400}") {
        if let Err(e) = parse_bvh(&text, "r.bvh") { check_error(&e.to_string()); }
        if let Err(e) = parse_clip(&text, "r.txt") { check_error(&e.to_string()); }
    }

    #[test]
    fn mutated_bvh_is_read_or_refused_with_a_line(pos in 0usize..BVH.len(), cut in any::<bool>(), byte in prop::sample::select(vec![b'x', b'-', b'.', b' ', b'\n', b'{', b'}', b'9', b'e', b'N'])) {
        let mut bytes = BVH.as_bytes().to_vec();
        if cut { bytes.truncate(pos); } else { bytes[pos] = byte; }
        let text = String::from_utf8_lossy(&bytes);
        match parse_bvh(&text, "m.bvh") {
            Ok(b) => { let _ = b.to_motion(Units::Auto, "m.bvh"); }
            Err(e) => check_error(&e.to_string()),
        }
    }

    #[test]
    fn mutated_clip_is_read_or_refused_with_a_line(pos in 0usize..WALK.len(), cut in any::<bool>(), byte in prop::sample::select(vec![b'x', b'-', b'.', b' ', b',', b'[', b']', b'9', b'"', b'N'])) {
        let mut bytes = WALK.as_bytes().to_vec();
        if cut { bytes.truncate(pos); } else { bytes[pos] = byte; }
        let text = String::from_utf8_lossy(&bytes);
        match parse_clip(&text, "m.txt") {
            Ok(c) => { let _ = c.to_motion("m.txt"); }
            Err(e) => check_error(&e.to_string()),
        }
    }
}

#[test]
fn nan_and_wrong_counts_are_refused_with_their_line() {
    let lines: Vec<&str> = BVH.lines().collect();
    let first_frame = lines
        .iter()
        .position(|l| l.starts_with("Frame Time"))
        .unwrap()
        + 2;
    let mut bad = lines.clone();
    let nan = bad[first_frame + 3].replacen(' ', " NaN ", 1);
    bad[first_frame + 3] = &nan;
    let e = parse_bvh(&bad.join("\n"), "b.bvh").unwrap_err().to_string();
    assert!(
        e.contains(&format!("line {}:", first_frame + 4)) && e.contains("not a finite number"),
        "{e}"
    );
    let mut short = lines.clone();
    let nums: Vec<&str> = short[first_frame + 10].split_whitespace().collect();
    let cut = nums[..nums.len() - 1].join(" ");
    short[first_frame + 10] = &cut;
    let e = parse_bvh(&short.join("\n"), "b.bvh")
        .unwrap_err()
        .to_string();
    assert!(
        e.contains(&format!("line {}:", first_frame + 11)) && e.contains("numbers"),
        "{e}"
    );
    let truncated = lines[..first_frame + 100].join("\n");
    let e = parse_bvh(&truncated, "b.bvh").unwrap_err().to_string();
    assert!(e.contains("truncated"), "{e}");
}
