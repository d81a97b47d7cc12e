//! `manikin fk` and `manikin model` as a user runs them: real binary, real files.

#![allow(clippy::unwrap_used)] // a failed unwrap in a test is a failed test

use std::process::Command;

fn manikin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_manikin"))
}

fn data(name: &str) -> String {
    format!("{}/tests/data/{name}", env!("CARGO_MANIFEST_DIR"))
}

#[test]
fn fk_prints_pinocchio_values_for_an_oracle_case() {
    let oracle: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(data("human36_kinematics.json")).unwrap())
            .unwrap();
    let case = &oracle["cases"][5];
    let dir = std::env::temp_dir().join(format!("manikin-fk-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let qfile = dir.join("q.json");
    std::fs::write(&qfile, serde_json::json!({"q": case["q"]}).to_string()).unwrap();
    let out = manikin()
        .args(["fk", "--urdf", &data("human36.urdf"), "--config"])
        .arg(&qfile)
        .args(["--jacobians", "right_hand,left_foot"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let got: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(got["joint_order"], oracle["joint_order"]);
    for (name, link) in case["links"].as_object().unwrap() {
        for k in 0..3 {
            let a = got["links"][name]["translation"][k].as_f64().unwrap();
            let b = link["translation"][k].as_f64().unwrap();
            assert!((a - b).abs() < 1e-9, "{name} translation {k}: {a} vs {b}");
        }
    }
    for name in ["right_hand", "left_foot"] {
        let (a, b) = (&got["jacobians"][name], &case["jacobians"][name]);
        for r in 0..6 {
            for c in 0..36 {
                let d = (a[r][c].as_f64().unwrap() - b[r][c].as_f64().unwrap()).abs();
                assert!(d < 1e-9, "{name} J[{r}][{c}] off by {d}");
            }
        }
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn fk_refuses_bad_input_with_status_2_and_a_sentence() {
    let dir = std::env::temp_dir().join(format!("manikin-fkbad-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let cases = [
        (
            "unknown.json",
            r#"{"q": {"no_such_joint": 0.1}}"#,
            "no_such_joint",
        ),
        ("nan.json", r#"{"q": {"left_knee_Z": "x"}}"#, "left_knee_Z"),
        ("broken.json", "{\"q\": {\n\"left_knee_Z\": ", "line"),
    ];
    for (file, text, needle) in cases {
        let path = dir.join(file);
        std::fs::write(&path, text).unwrap();
        let out = manikin()
            .args(["fk", "--urdf", &data("human36.urdf"), "--config"])
            .arg(&path)
            .output()
            .unwrap();
        assert_eq!(out.status.code(), Some(2), "{file}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            err.contains(needle) && !err.contains("panicked"),
            "{file}: {err}"
        );
    }
    let out = manikin()
        .args(["fk", "--urdf", "/nonexistent.urdf"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn model_writes_a_urdf_that_loads_back_with_39_dof() {
    let dir = std::env::temp_dir().join(format!("manikin-model-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("m.urdf");
    let out = manikin()
        .args(["model", "--stature", "1.60", "--out"])
        .arg(&path)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let out = manikin()
        .args(["fk", "--floating", "--urdf"])
        .arg(&path)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let got: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(got["joint_order"].as_array().unwrap().len(), 39);
    // The head sits higher on a taller manikin.
    let z = |s: &str| {
        let out = manikin().args(["fk", "--stature", s]).output().unwrap();
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        v["links"]["head"]["translation"][2].as_f64().unwrap()
    };
    assert!(
        z("1.95") > z("1.50") + 0.1,
        "head height should grow with stature"
    );
    std::fs::remove_dir_all(&dir).ok();
}
