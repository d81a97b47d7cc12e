//! `--calibration` of `manikin serve` and `manikin device-sim` as a user types it: bad text is bad
//! input (exit status 2) with a sentence saying which value is wrong and why, before any process
//! is attached; nothing is left in /dev/shm.

#![allow(clippy::unwrap_used)] // a failed unwrap in a test is a failed test

use std::process::Command;

fn run(args: &[&str]) -> (Option<i32>, String) {
    let prefix = format!("it{}_calib", std::process::id());
    let out = Command::new(env!("CARGO_BIN_EXE_manikin"))
        .args(args)
        .args(["--prefix", &prefix, "--quiet", "--duration", "0.2"])
        .output()
        .unwrap();
    (
        out.status.code(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn bad_calibrations_are_refused_with_what_and_where() {
    for cmd in ["serve", "device-sim"] {
        for (text, says) in [
            ("0,0,0,1,1,0,0", "norm 1.414"),
            ("0,0,0,1,NaN,0,0", "value 5 (QX) is NaN"),
            ("0.1,0.2,inf,1,0,0,0", "value 3 (Z) is inf"),
            ("0,0,0,1,0,0", "expected 7 numbers"),
            ("0,0,0,1,0,zero,0", "value 6 (QY) `zero` is not a number"),
        ] {
            let (code, err) = run(&[cmd, "--calibration", text]);
            assert_eq!(code, Some(2), "{cmd} --calibration {text}: {err}");
            assert!(
                err.contains("--calibration") && err.contains(says),
                "{cmd} --calibration {text}: {err}"
            );
        }
    }
    let prefix = format!("it{}_calib", std::process::id());
    let left = client::domain::instance_files(&prefix);
    assert!(left.is_empty(), "left behind: {left:?}");
}
