//! `manikin replay` over the shared motions, through the real binary: the DeepMimic walk, run and
//! jump drive `deepmimic_humanoid.urdf` (scale 0.25, floating) and the default manikin, and
//! `mocapbank.bvh` drives the default manikin, with bounded tracking error and no non-finite
//! output; two runs print the same `output_sha256`.
//!
//! Bounds: measured values (debug build, this machine) with about 50 % margin. The errors are lag:
//! the manikin is massless and damped (`B_a q' = Γ`), so a point moving at speed `v` trails its
//! target by about `B_a v / ΣK` (the floating root's 750 N·s/m over the springs' 60 kN/m gives
//! 1.3 cm at 1 m/s); the run (3.5 m/s) trails most.
//!
//! Foot skate (issue 6): the mean horizontal speed of each foot's lowest skin point while the floor
//! pushes on it. With the retargeting's foot lock (on by default) the default manikin measures
//! 0.031 / 0.031 m/s (left / right) on the walk and 0.145 / 0.204 m/s on the run; without it
//! (`--no-foot-lock`) 0.237 / 0.108 and 1.235 / 0.415. The bounds (walk 0.05, run 0.3 m/s per foot)
//! keep about 50 % margin over the locked figures and sit well under the unlocked ones.

#![allow(clippy::unwrap_used)] // tests: a panic is a failure report

use std::path::Path;
use std::process::Command;

use serde_json::Value;
use testkit::figure;

/// (point, rms bound, max bound) in metres.
type Bounds = &'static [(&'static str, f64, f64)];

fn data(f: &str) -> String {
    format!("{}/tests/data/{f}", env!("CARGO_MANIFEST_DIR"))
}

fn replay(args: &[&str], name: &str) -> (Value, String) {
    let dir = std::env::temp_dir().join(format!("manikin-replay-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let report = dir.join("report.json");
    let out = Command::new(env!("CARGO_BIN_EXE_manikin"))
        .arg("replay")
        .args(args)
        .arg("--report")
        .arg(&report)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(
        out.status.success(),
        "replay {args:?} failed: {}\n{stdout}",
        String::from_utf8_lossy(&out.stderr)
    );
    let r: Value = serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    let _ = std::fs::remove_dir_all(Path::new(&dir));
    (r, stdout)
}

fn num(r: &Value, path: &[&str]) -> f64 {
    let mut v = r;
    for p in path {
        v = &v[*p];
    }
    v.as_f64()
        .unwrap_or_else(|| panic!("{path:?} missing in {r}"))
}

// The six control points a replay report lists (the well-known points, by id).
use shm_types::point::NAMES as POINTS;

/// The worst control point's RMS position error (m) in a replay report.
fn worst_rms(r: &Value) -> f64 {
    POINTS
        .iter()
        .map(|p| num(r, &["control_points", p, "rms_error_m"]))
        .fold(0.0, f64::max)
}

/// The worse foot's skate (m/s) in a replay report.
fn worst_skate(r: &Value) -> f64 {
    num(r, &["foot_skate_m_per_s", "left_foot"]).max(num(r, &["foot_skate_m_per_s", "right_foot"]))
}

/// Publishes a replay's worst RMS error and its floor penetration as `mocap.{name}_rms_err_m` and
/// `mocap.{name}_floor_penetration_mm`.
fn publish_tracking(r: &Value, name: &str) {
    figure!(
        &format!("mocap.{name}_rms_err_m"),
        format!("{:.3} m", worst_rms(r))
    );
    figure!(
        &format!("mocap.{name}_floor_penetration_mm"),
        format!("{:.1} mm", num(r, &["max_penetration_m"]) * 1e3)
    );
}

/// Per point: bound on the rms and the max position error (m).
fn check(r: &Value, what: &str, bounds: &[(&str, f64, f64)]) {
    assert_eq!(num(r, &["nonfinite_outputs"]), 0.0, "{what}");
    assert!(num(r, &["steps"]) > 500.0);
    for key in ["max_penetration_m", "port_energy_min_j"] {
        assert!(num(r, &[key]).is_finite(), "{what}: {key}");
    }
    // The floor contacts of the step keep every skin within 2 mm of the floor (issue 6).
    assert_eq!(
        r["contacts"], true,
        "{what}: replay runs with contacts by default"
    );
    let pen = num(r, &["max_penetration_m"]);
    assert!(
        pen <= 0.002,
        "{what}: penetration {pen:.4} m above the 2 mm bound"
    );
    for q in ["p50", "p99", "max"] {
        assert!(num(r, &["step_time_us", q]) > 0.0);
    }
    assert!(r["output_sha256"].as_str().unwrap().len() == 64);
    // The step's energy ledger closes (issue 13): supplied + injected = stored + dissipated, over
    // the run to 1e-9 of the largest total, and in every step to 1e-9 of its largest term.
    let ledger = |k: &str| num(r, &["energy_ledger", k]);
    assert_eq!(r["energy_ledger"]["covers_priority"], true, "{what}");
    let total = ledger("residual_relative");
    let worst = ledger("max_step_residual_relative");
    assert!(
        total <= 1e-9 && worst <= 1e-9,
        "{what}: ledger residual {:e} J ({total:e} relative), worst step {worst:e}",
        ledger("residual_j")
    );
    eprintln!(
        "{what}: ledger supplied {:.3} J, injected {:.3} J (contacts {:.3} = +{:.3} -{:.3}), stored \
         {:.3} J, dissipated {:.3} J, residual {:e} relative (worst step {worst:e})",
        ledger("supplied_j"),
        ledger("injected_j"),
        num(r, &["energy_ledger", "contacts", "injected_j"]),
        num(r, &["energy_ledger", "contacts", "created_j"]),
        num(r, &["energy_ledger", "contacts", "absorbed_j"]),
        ledger("stored_j"),
        ledger("dissipated_j"),
        total
    );
    assert!(r["infeasible_intervals"].is_array());
    for (p, rms, max) in bounds {
        let (e, m) = (
            num(r, &["control_points", p, "rms_error_m"]),
            num(r, &["control_points", p, "max_error_m"]),
        );
        assert!(num(r, &["control_points", p, "rms_error_rad"]).is_finite());
        assert!(
            e <= *rms && m <= *max,
            "{what}: {p} rms {e:.4} (bound {rms}), max {m:.4} (bound {max})"
        );
    }
    for f in ["left_foot", "right_foot"] {
        assert!(num(r, &["foot_skate_m_per_s", f]).is_finite());
    }
    eprintln!(
        "{what}: {} | skate {:.3}/{:.3} m/s (targets {:.3}/{:.3}) | penetration {:.4} m | {:.1}x real time",
        POINTS
            .iter()
            .map(|p| format!("{p} {:.3}/{:.3}", num(r, &["control_points", p, "rms_error_m"]), num(r, &["control_points", p, "max_error_m"])))
            .collect::<Vec<_>>()
            .join(", "),
        num(r, &["foot_skate_m_per_s", "left_foot"]),
        num(r, &["foot_skate_m_per_s", "right_foot"]),
        num(r, &["foot_skate_targets_m_per_s", "left_foot"]),
        num(r, &["foot_skate_targets_m_per_s", "right_foot"]),
        num(r, &["max_penetration_m"]),
        num(r, &["real_time_factor"]),
    );
}

// (point, rms bound, max bound), from the measured values with margin.
const WALK_MANIKIN: Bounds = &[
    ("pelvis", 0.035, 0.045),
    ("head", 0.015, 0.02),
    ("left_hand", 0.025, 0.04),
    ("right_hand", 0.045, 0.08),
    ("left_foot", 0.012, 0.02),
    ("right_foot", 0.012, 0.02),
];

/// Foot skate bounds of the default manikin (m/s per foot): measured and targets' own.
const WALK_SKATE: (f64, f64) = (0.05, 0.02);
const RUN_SKATE: (f64, f64) = (0.3, 0.1);

fn check_skate(r: &Value, what: &str, (measured, targets): (f64, f64)) {
    assert_eq!(
        r["retarget"]["foot_lock"], true,
        "{what}: foot lock on by default"
    );
    for f in ["left_foot", "right_foot"] {
        let (m, t) = (
            num(r, &["foot_skate_m_per_s", f]),
            num(r, &["foot_skate_targets_m_per_s", f]),
        );
        assert!(
            num(r, &["foot_skate_m_per_s", &format!("{f}_contact_s")]) > 0.02,
            "{what}: {f} hardly touches the floor"
        );
        assert!(
            m <= measured && t <= targets,
            "{what}: {f} skate {m:.3} m/s (bound {measured}), targets {t:.3} (bound {targets})"
        );
    }
}

#[test]
fn foot_lock_keeps_the_feet_from_sliding() {
    for (clip, bounds) in [("walk", WALK_SKATE), ("run", RUN_SKATE)] {
        let motion = data(&format!("deepmimic/humanoid3d_{clip}.txt"));
        let (r, _) = replay(&["--motion", &motion], &format!("lock-{clip}"));
        check_skate(&r, &format!("{clip} on the default manikin"), bounds);
        if clip == "walk" {
            figure!(
                "mocap.walk_foot_skate_m_per_s",
                format!("{:.3} m/s", worst_skate(&r))
            );
        }
        // Without the lock the targets slide as the clip has them: the flag does switch it off.
        let (f, _) = replay(
            &["--motion", &motion, "--no-foot-lock"],
            &format!("free-{clip}"),
        );
        assert_eq!(f["retarget"]["foot_lock"], false);
        if clip == "walk" {
            figure!(
                "mocap.walk_foot_skate_unlocked_m_per_s",
                format!("{:.3} m/s", worst_skate(&f))
            );
            // Friction holds what it can: an unlocked foot slides while its spring pulls harder
            // than its contacts' cone `Σ μλ` holds (the clip's own targets slide; without gravity
            // only the springs press the feet on the floor).
            let drag = ["left_foot", "right_foot"]
                .map(|foot| num(&f, &["foot_skate_drag", foot, "spring_over_cone_median"]))
                .into_iter()
                .fold(0.0, f64::max);
            assert!(
                drag > 1.0,
                "an unlocked foot slid with its spring within its cone ({drag})"
            );
            figure!("mocap.walk_skate_spring_over_cone", format!("{drag:.2}"));
        }
        let slide = |r: &Value| {
            num(r, &["foot_skate_targets_m_per_s", "left_foot"])
                + num(r, &["foot_skate_targets_m_per_s", "right_foot"])
        };
        assert!(
            slide(&f) > 2.0 * slide(&r),
            "{clip}: unlocked targets slide {:.3} m/s, locked {:.3}",
            slide(&f),
            slide(&r)
        );
        eprintln!(
            "{clip}, --no-foot-lock: skate {:.3}/{:.3} m/s (targets {:.3}/{:.3})",
            num(&f, &["foot_skate_m_per_s", "left_foot"]),
            num(&f, &["foot_skate_m_per_s", "right_foot"]),
            num(&f, &["foot_skate_targets_m_per_s", "left_foot"]),
            num(&f, &["foot_skate_targets_m_per_s", "right_foot"]),
        );
    }
}

#[test]
fn deepmimic_clips_drive_the_default_manikin() {
    let cases: [(&str, Bounds); 3] = [
        ("walk", WALK_MANIKIN),
        (
            "run",
            &[
                ("pelvis", 0.12, 0.16),
                ("head", 0.075, 0.11),
                ("left_hand", 0.11, 0.2),
                ("right_hand", 0.11, 0.19),
                ("left_foot", 0.026, 0.06),
                ("right_foot", 0.035, 0.06),
            ],
        ),
        (
            "jump",
            &[
                ("pelvis", 0.055, 0.1),
                ("head", 0.04, 0.08),
                ("left_hand", 0.03, 0.07),
                ("right_hand", 0.035, 0.07),
                ("left_foot", 0.012, 0.03),
                ("right_foot", 0.014, 0.03),
            ],
        ),
    ];
    for (clip, bounds) in cases {
        let (r, _) = replay(
            &[
                "--motion",
                &data(&format!("deepmimic/humanoid3d_{clip}.txt")),
            ],
            &format!("m-{clip}"),
        );
        assert_eq!(r["map"], "deepmimic");
        check(&r, &format!("{clip} on the default manikin"), bounds);
        match clip {
            "walk" => {
                publish_tracking(&r, "walk");
                figure!(
                    "ledger.walk_contacts_created_j",
                    format!(
                        "{:.3} J",
                        num(&r, &["energy_ledger", "contacts", "created_j"])
                    )
                );
            }
            "run" => publish_tracking(&r, "run"),
            _ => {}
        }
    }
}

#[test]
fn deepmimic_clips_drive_the_deepmimic_humanoid() {
    let cases: [(&str, Bounds); 3] = [
        (
            "walk",
            &[
                ("pelvis", 0.02, 0.03),
                ("head", 0.008, 0.012),
                ("left_hand", 0.012, 0.03),
                ("right_hand", 0.015, 0.025),
                ("left_foot", 0.011, 0.02),
                ("right_foot", 0.01, 0.02),
            ],
        ),
        (
            "run",
            &[
                ("pelvis", 0.07, 0.11),
                ("head", 0.045, 0.075),
                ("left_hand", 0.08, 0.13),
                ("right_hand", 0.075, 0.12),
                ("left_foot", 0.021, 0.045),
                ("right_foot", 0.032, 0.065),
            ],
        ),
        (
            "jump",
            &[
                ("pelvis", 0.035, 0.065),
                ("head", 0.026, 0.05),
                ("left_hand", 0.023, 0.04),
                ("right_hand", 0.027, 0.045),
                ("left_foot", 0.011, 0.023),
                ("right_foot", 0.011, 0.024),
            ],
        ),
    ];
    let urdf = data("deepmimic_humanoid.urdf");
    for (clip, bounds) in cases {
        let (r, _) = replay(
            &[
                "--motion",
                &data(&format!("deepmimic/humanoid3d_{clip}.txt")),
                "--urdf",
                &urdf,
                "--urdf-scale",
                "0.25",
                "--floating",
            ],
            &format!("u-{clip}"),
        );
        // Same rig: no rescaling.
        assert!((num(&r, &["retarget", "leg_scale"]) - 1.0).abs() < 1e-6);
        check(&r, &format!("{clip} on deepmimic_humanoid.urdf"), bounds);
        if clip == "walk" {
            publish_tracking(&r, "walk_urdf");
        }
    }
}

#[test]
fn mocapbank_bvh_drives_the_default_manikin() {
    let (r, _) = replay(&["--motion", &data("mocapbank.bvh")], "bvh");
    assert_eq!(r["map"], "mocapbank");
    assert!((num(&r, &["motion_frame_rate_hz"]) - 30.0).abs() < 0.01);
    check(
        &r,
        "mocapbank.bvh on the default manikin",
        &[
            ("pelvis", 0.012, 0.03),
            ("head", 0.015, 0.026),
            ("left_hand", 0.023, 0.08),
            ("right_hand", 0.015, 0.055),
            ("left_foot", 0.004, 0.015),
            ("right_foot", 0.005, 0.018),
        ],
    );
    publish_tracking(&r, "mocapbank");
    assert!(
        r["infeasible_intervals"].as_array().unwrap().is_empty(),
        "{}",
        r["infeasible_intervals"]
    );
}

#[test]
fn replay_twice_prints_the_same_hash() {
    let (a, out_a) = replay(&[], "det-a");
    let (b, out_b) = replay(&[], "det-b");
    let line = |s: &str| {
        s.lines()
            .find(|l| l.starts_with("output_sha256: "))
            .map(str::to_string)
            .unwrap()
    };
    assert_eq!(line(&out_a), line(&out_b));
    assert_eq!(a["output_sha256"], b["output_sha256"]);
    assert_eq!(
        line(&out_a),
        format!("output_sha256: {}", a["output_sha256"].as_str().unwrap())
    );
    // The embedded default is the walk clip on the default manikin.
    check(&a, "default replay", WALK_MANIKIN);
    check_skate(&a, "default replay", WALK_SKATE);
}

#[test]
fn bad_motion_files_exit_with_status_2_and_the_line() {
    let dir = std::env::temp_dir().join(format!("manikin-replay-bad-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let f = dir.join("bad.bvh");
    let text = std::fs::read_to_string(data("mocapbank.bvh"))
        .unwrap()
        .replacen("-7.98", "nan", 1);
    std::fs::write(&f, text).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_manikin"))
        .args(["replay", "--motion"])
        .arg(&f)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains("line 120") && err.contains("not a finite number"),
        "{err}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// Landings create no energy: over DeepMimic's walk, jump and kick on the default manikin (with
/// gravity, the weight landing on the feet, and without) and the kick on its own humanoid, the
/// contacts' created energy stays ≤ 1e-3 J and the skins within 2.5 mm of the floor. A contact
/// does work only through its bias (`λ·w = 0`): the speculative row only absorbs, and the push-out
/// acts only beyond a 2 mm penetration (`ConstraintConfig::push_out_gap`), which no clip reaches.
#[test]
fn landings_create_no_energy() {
    let urdf = data("deepmimic_humanoid.urdf");
    let mut runs: Vec<(String, Vec<String>)> = Vec::new();
    for clip in ["walk", "jump", "kick"] {
        let motion = data(&format!("deepmimic/humanoid3d_{clip}.txt"));
        runs.push((clip.into(), vec!["--motion".into(), motion.clone()]));
        runs.push((
            format!("{clip}, gravity"),
            vec!["--motion".into(), motion, "--gravity".into()],
        ));
    }
    runs.push((
        "kick on deepmimic_humanoid.urdf".into(),
        [
            "--motion",
            &data("deepmimic/humanoid3d_kick.txt"),
            "--urdf",
            &urdf,
            "--urdf-scale",
            "0.25",
            "--floating",
        ]
        .map(String::from)
        .to_vec(),
    ));
    let (mut created, mut penetration): (f64, f64) = (0.0, 0.0);
    for (what, args) in &runs {
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        let (r, _) = replay(&args, &format!("landing-{}", what.replace([' ', ','], "-")));
        let c = num(&r, &["energy_ledger", "contacts", "created_j"]);
        let p = num(&r, &["max_penetration_m"]);
        eprintln!(
            "{what}: contacts created {c:.2e} J, absorbed {:.3} J, deepest {:.2} mm",
            num(&r, &["energy_ledger", "contacts", "absorbed_j"]),
            p * 1e3
        );
        assert!(c <= 1e-3, "{what}: the contacts created {c} J");
        assert!(p <= 2.5e-3, "{what}: a skin went {p} m into the floor");
        created = created.max(c);
        penetration = penetration.max(p);
    }
    figure!("landing.created_max_j", format!("{created:.1e} J"));
    figure!(
        "landing.penetration_max_mm",
        format!("{:.2} mm", penetration * 1e3)
    );
}

/// The balance summary of a replay: with gravity the walk's report says how much of the weight the
/// contacts carried and how much the springs did (the sky-hook), in the default mode and in
/// balanced mode, where the pelvis's spring acts through the stance leg (the root only when
/// neither foot is loaded); without gravity the contacts carry none.
#[test]
fn the_walk_reports_what_holds_it_up() {
    let motion = data("deepmimic/humanoid3d_walk.txt");
    let (free, _) = replay(&["--motion", &motion], "balance-free");
    assert_eq!(num(&free, &["balance", "weight_share_mean"]), 0.0);
    let mut shares = Vec::new();
    for (mode, extra) in [("default", &[][..]), ("balanced", &["--balanced"][..])] {
        let mut args = vec!["--motion", motion.as_str(), "--gravity"];
        args.extend_from_slice(extra);
        let (r, _) = replay(&args, &format!("balance-{mode}"));
        let share = num(&r, &["balance", "weight_share_mean"]);
        let sky = num(&r, &["balance", "skyhook_force_mean_n"]);
        eprintln!(
            "walk, gravity, {mode}: weight on the contacts {share:.3}, sky-hook {sky:.0} N (mean), \
             centre of mass over the support {:.2} of the time",
            num(&r, &["balance", "com_inside_support_share"])
        );
        assert!(share > 0.0 && share <= 1.1, "{mode}: weight share {share}");
        if mode == "default" {
            assert!(sky > 100.0, "{mode}: the springs hold nothing up ({sky} N)");
        } else {
            // Balanced mode: the pelvis's coupling goes through the stance leg, so the contacts
            // carry the body but when neither foot is loaded.
            assert!(
                share >= 0.9,
                "{mode}: the contacts carry only {share} of the weight"
            );
        }
        shares.push(share);
    }
    figure!("balance.walk_weight_share", format!("{:.2}", shares[0]));
    figure!(
        "balance.walk_weight_share_balanced",
        format!("{:.2}", shares[1])
    );
}
