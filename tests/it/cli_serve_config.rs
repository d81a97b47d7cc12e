//! `manikin serve --config FILE`: any of serve's settings from a JSON file (a flag on the command
//! line wins), refused with the file, the line and the key when wrong, and visible in the run's
//! summary when right.

#![allow(clippy::unwrap_used)] // tests: a panic is a failure report

use std::process::Command;

fn serve(prefix: &str, args: &[&str]) -> (Option<i32>, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_manikin"))
        .arg("serve")
        .args(args)
        .args(["--prefix", prefix, "--quiet", "--no-mlock"])
        .output()
        .unwrap();
    (
        out.status.code(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn bad_configs_are_refused_and_a_good_one_sets_the_step() {
    let dir = std::env::temp_dir().join(format!("manikin-serve-config-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let prefix = format!("it{}_scfg", std::process::id());
    let write = |name: &str, text: &str| {
        let p = dir.join(name);
        std::fs::write(&p, text).unwrap();
        p.to_str().unwrap().to_string()
    };
    for (name, text, says) in [
        (
            "unknown_key.json",
            r#"{"gravty": true}"#,
            ":1: `gravty`: not a setting of serve (one of balanced, calibration,",
        ),
        ("bad_json.json", "{\n  \"gravity\": tru\n}", "line 3"),
        (
            "unknown_point.json",
            r#"{"points": {"left_elbow": {"stiffness_scale": 2}}}"#,
            "`points.left_elbow`: not a control point",
        ),
        (
            "negative.json",
            r#"{"points": {"left_foot": {"stiffness_scale": -1}}}"#,
            "`points.left_foot`: stiffness_scale and damping_scale must be numbers in [0, 100]",
        ),
        (
            "feasibility.json",
            r#"{"feasibility": {"error_m": 0, "error_rad": 0.3, "after_ms": 100}}"#,
            "`feasibility`: error_m and error_rad must be positive",
        ),
        (
            "priority.json",
            r#"{"priority": {"levels": [["left_foot"], ["left_elbow"]]}}"#,
            "`priority.levels`: `left_elbow` is not a control point",
        ),
        (
            "flag_key.json",
            "{\n  \"rate_hz\": 500,\n  \"max_jump_m\": -0.1\n}",
            ":3: `max_jump_m` (--max-jump-m): -0.1: must be a positive number",
        ),
        (
            "flag_type.json",
            r#"{"clock": "sundial"}"#,
            ":1: `clock` (--clock): unknown variant `sundial`, expected `timer` or `device`",
        ),
    ] {
        let path = write(name, text);
        let (code, _, err) = serve(&prefix, &["--config", &path, "--duration", "0.2"]);
        assert_eq!(code, Some(2), "{name}: {err}");
        assert!(err.contains(&path) && err.contains(says), "{name}: {err}");
    }
    let (code, _, err) = serve(&prefix, &["--config", "/nonexistent/serve.json"]);
    assert_eq!(code, Some(2), "{err}");
    assert!(
        err.contains("cannot read the configuration /nonexistent/serve.json"),
        "{err}"
    );

    let good = write(
        "good.json",
        r#"{"points": {"left_foot": {"stiffness_scale": 2, "damping_scale": 3}},
            "gravity": true, "joint_limits": false, "self_collision": false,
            "feasibility": {"error_m": 0.05, "error_rad": 0.4, "after_ms": 250},
            "priority": {"levels": [["left_foot", "right_foot"], ["pelvis", "head"]]}}"#,
    );
    let (code, out, err) = serve(
        &prefix,
        &["--config", &good, "--contacts", "--duration", "0.3"],
    );
    assert_eq!(code, Some(0), "{err}");
    let summary: serde_json::Value = serde_json::from_str(&out).unwrap();
    let step = &summary["step"];
    assert_eq!(step["gravity"], true);
    // The priority levels with their tank, and the tank's level in the service's Diagnostics.
    assert_eq!(step["priority"]["levels"][1][0], "pelvis", "{step}");
    assert_eq!(step["priority"]["tank"]["initial_j"], 1.0, "{step}");
    let p = &summary["priority"];
    let (gamma, tank) = (p["gamma"].as_f64().unwrap(), p["tank_j"].as_f64().unwrap());
    assert!((0.0..=1.0).contains(&gamma) && tank > 0.0, "{p}");
    let c = &step["constraints"];
    assert_eq!(c["joint_limits"], false);
    assert_eq!(c["self_collision"], false);
    assert_eq!(c["infeasible_error_m"], 0.05);
    assert_eq!(c["infeasible_after_steps"], 250);
    let point = |n: &str| {
        step["control_points"]
            .as_array()
            .unwrap()
            .iter()
            .find(|p| p["name"] == n)
            .unwrap()
            .clone()
    };
    // The left foot's gains are the right foot's (the same defaults), scaled.
    let (l, r) = (point("left_foot"), point("right_foot"));
    for i in 0..6 {
        let (kl, kr) = (
            l["stiffness"][i].as_f64().unwrap(),
            r["stiffness"][i].as_f64().unwrap(),
        );
        let (bl, br) = (
            l["damping"][i].as_f64().unwrap(),
            r["damping"][i].as_f64().unwrap(),
        );
        assert!(
            (kl - 2.0 * kr).abs() < 1e-9 * kr.abs().max(1.0),
            "K[{i}] {kl} vs {kr}"
        );
        assert!(
            (bl - 3.0 * br).abs() < 1e-9 * br.abs().max(1.0),
            "B[{i}] {bl} vs {br}"
        );
    }
    // Any flag's key in the file; the command line wins over it.
    let flags = write(
        "flags.json",
        r#"{"max_force_n": 25, "rate_hz": 500, "engage_ramp_s": 0.25}"#,
    );
    let (code, out, err) = serve(
        &prefix,
        &[
            "--config",
            &flags,
            "--max-force-n",
            "30",
            "--duration",
            "0.3",
        ],
    );
    assert_eq!(code, Some(0), "{err}");
    let summary: serde_json::Value = serde_json::from_str(&out).unwrap();
    let config = &summary["config"];
    assert_eq!(config["max_force_n"], 30.0, "the flag wins: {config}");
    assert_eq!(config["rate_hz"], 500.0, "the file sets: {config}");
    assert_eq!(config["engage_ramp_s"], 0.25);
    assert_eq!(summary["rate_hz"], 500.0, "the loop ran at the file's rate");
    let _ = std::fs::remove_dir_all(&dir);
    // iceoryx2 keeps one management segment per domain on purpose; remove it, refuse the rest.
    let left: Vec<_> = client::domain::instance_files(&prefix)
        .into_iter()
        .filter(|p| !p.to_string_lossy().ends_with(".global_mgmt"))
        .collect();
    client::domain::remove_instance_files(&prefix);
    assert!(left.is_empty(), "left behind: {left:?}");
}
