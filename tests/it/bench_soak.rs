//! `manikin bench --soak 30` (issue 16's soak at its CI size): serve, device-sim, a looping clip,
//! watch, view (with a WebSocket client) and record run together for 30 s. Asserted: every process
//! was still running at the end and stopped cleanly; the service's loop allocated nothing after
//! start-up (no call reached the system allocator: its pool served them) and sent no non-finite
//! output; the recorder lost no sample; the viewer streamed; the extremes of E are finite; no process's resident memory grew by more than a bound; and
//! nothing is left in /dev/shm. The figures are printed; no time is asserted.

#![allow(clippy::unwrap_used)]

use std::time::Duration;

use serde_json::Value;

/// The soak's length, s (the README's figure is a 600 s run of the same command).
const SOAK_S: f64 = 30.0;
/// Largest growth of any process's resident memory from its first sample (1 s after start) to
/// its last, kB.
const RSS_GROWTH_KB: f64 = 8.0 * 1024.0;

#[test]
fn a_soak_of_every_process_keeps_its_books() {
    let dir = std::env::temp_dir().join(format!("manikin-bench-soak-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let prefix = format!("bs{}", std::process::id());
    let args = [
        "bench".to_string(),
        "--soak".into(),
        SOAK_S.to_string(),
        "--prefix".into(),
        prefix,
        "--out".into(),
        dir.display().to_string(),
    ];
    let status = crate::support::run_to_end(&args, Duration::from_secs_f64(SOAK_S + 120.0));
    assert!(status.success(), "manikin bench --soak failed: {status}");
    let s: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("soak.json")).unwrap()).unwrap();
    println!("{}", std::fs::read_to_string(dir.join("soak.md")).unwrap());
    let u = |k: &str| {
        s[k].as_u64()
            .unwrap_or_else(|| panic!("soak.json: {k} = {}", s[k]))
    };
    let names: Vec<&str> = s["processes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p["name"].as_str().unwrap())
        .collect();
    assert_eq!(
        names,
        ["serve", "record", "device-sim", "mocap", "watch", "view"]
    );
    for p in s["processes"].as_array().unwrap() {
        let name = p["name"].as_str().unwrap();
        assert_eq!(p["exit_code"], 0, "{name} did not stop cleanly: {p}");
        let rss = &p["rss_kb"];
        assert!(
            rss["samples"].as_u64().unwrap() as f64 >= SOAK_S * 0.5,
            "{name}: too few RSS samples: {rss}"
        );
        let growth = rss["growth_kb"].as_f64().unwrap();
        assert!(
            growth <= RSS_GROWTH_KB,
            "{name}: resident memory grew by {growth} kB in {SOAK_S} s: {rss}"
        );
    }
    assert_eq!(
        u("loop_allocations"),
        0,
        "the loop called the system allocator"
    );
    assert_eq!(u("pool_exhausted"), 0);
    assert!(u("pool_allocations") > 0, "the pool served nothing");
    assert_eq!(u("nonfinite_outputs"), 0);
    assert!(u("ticks") as f64 >= SOAK_S * 100.0, "ticks: {}", s["ticks"]);
    assert_eq!(s["recorder"]["lost"], 0, "the recorder lost samples");
    assert!(s["recorder"]["samples"].as_u64().unwrap() > u("ticks"));
    // The soak's recording replays bit for bit, and the replay's peak memory is reported.
    assert_eq!(
        s["recorder"]["replay_verdict"], "identical",
        "{}",
        s["recorder"]
    );
    assert!(s["recorder"]["replay_rss_max_kb"].as_u64().unwrap() > 0);
    assert!(u("viewer_frames") > 0, "the viewer streamed no frame");
    assert!(u("diagnostics_samples") as f64 >= SOAK_S * 0.5);
    // The hand's work on the manikin and the observer's E are reported under their own names;
    // E is not bounded here (tests/it/haptic_worn.rs bounds it for the worn device on a swaying
    // operator; the device-only sessions of the fault campaign assert E >= -ε).
    for k in [
        "hand_work_min_j",
        "hand_work_max_j",
        "observer_energy_sampled_min_j",
        "observer_energy_min_j",
    ] {
        assert!(s[k].as_f64().unwrap().is_finite(), "{k} = {}", s[k]);
    }
    assert!(u("passivity_activations") <= u("commands") && u("commands") > 0);
    assert_eq!(s["worn"], false);
    assert_eq!(
        s["files_left"],
        Value::Array(vec![]),
        "the processes left files behind"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
