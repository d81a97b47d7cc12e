//! Smoke test of `manikin bench --quick`: it runs to the end, writes bench.json and bench.md with the
//! expected keys and finite numbers, and leaves no shared-memory file behind. No timing is asserted:
//! the figures of a quick run on a shared machine are not measurements.

#![allow(clippy::unwrap_used)]

use std::time::Duration;

use serde_json::Value;

fn number(v: &Value, path: &str) -> f64 {
    let mut x = v;
    for k in path.split('.') {
        x = match k.parse::<usize>() {
            Ok(i) => &x[i],
            Err(_) => &x[k],
        };
    }
    let n = x
        .as_f64()
        .unwrap_or_else(|| panic!("{path} is not a number: {x}"));
    assert!(n.is_finite(), "{path} = {n} is not finite");
    n
}

fn all_finite(v: &Value, path: &str) {
    match v {
        Value::Number(n) => {
            let f = n.as_f64().unwrap();
            assert!(f.is_finite(), "{path} = {f}");
        }
        Value::Array(a) => a
            .iter()
            .enumerate()
            .for_each(|(i, x)| all_finite(x, &format!("{path}.{i}"))),
        Value::Object(o) => o
            .iter()
            .for_each(|(k, x)| all_finite(x, &format!("{path}.{k}"))),
        _ => {}
    }
}

/// A Markdown report's keys: its bold section titles and the header row of each table.
fn table_keys(md: &str) -> Vec<String> {
    let lines: Vec<&str> = md.lines().collect();
    let mut keys = Vec::new();
    for (i, l) in lines.iter().enumerate() {
        if l.starts_with("**") {
            keys.push(l.split("**").nth(1).unwrap_or("").to_string());
        }
        if lines.get(i + 1).is_some_and(|n| n.starts_with("|---")) {
            keys.push(l.to_string());
        }
    }
    keys
}

/// The first cell of each body row of the Markdown tables in `md`.
fn row_keys(md: &str) -> Vec<String> {
    md.lines()
        .filter(|l| l.starts_with("| ") && !l.starts_with("|---"))
        .skip(1)
        .map(|l| l.split('|').nth(1).unwrap_or("").trim().to_string())
        .collect()
}

#[test]
fn quick_bench_writes_its_report() {
    let dir = std::env::temp_dir().join(format!("manikin-bench-quick-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let prefix = format!("bq{}", std::process::id());
    let args = ["bench", "--quick", "--prefix", &prefix, "--out"].map(String::from);
    let mut args = args.to_vec();
    args.push(dir.display().to_string());
    let status = crate::support::run_to_end(&args, Duration::from_secs(300));
    assert!(status.success(), "manikin bench --quick failed: {status}");

    let report: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("bench.json")).unwrap()).unwrap();
    all_finite(&report, "bench");
    assert_eq!(report["quick"], Value::Bool(true));
    let steps = report["step"].as_array().unwrap();
    assert_eq!(steps.len(), 9);
    for (i, s) in steps.iter().enumerate() {
        for k in ["p50", "p99", "max"] {
            number(s, &format!("time_us.{k}"));
        }
        number(s, "iterations_mean");
        number(s, "allocations");
        let ins = &s["instructions_per_step"];
        assert!(ins.is_null() || ins.as_f64().is_some(), "step.{i}: {ins}");
    }
    // The step-cost table: free, then each case with its constraint stage and the former one,
    // then the three priority levels (no stage), then the demo's live set-up.
    for (i, c) in [0, 0, 0, 16, 16, 64, 64, 0, 0].iter().enumerate() {
        assert_eq!(number(&report, &format!("step.{i}.contacts")), *c as f64);
    }
    let paths: Vec<&str> = steps.iter().map(|s| s["path"].as_str().unwrap()).collect();
    assert_eq!(
        paths,
        [
            "current", "current", "former", "current", "former", "current", "former", "current",
            "current"
        ]
    );
    assert_eq!(
        steps[8]["case"],
        "the demo's live set-up (`serve --contacts`)"
    );
    assert!(
        number(&report, "step.8.contacts_mean") > 0.0,
        "the live set-up stands on the floor: {}",
        steps[8]
    );
    assert_eq!(steps[1]["case"], "stage on, nothing near");
    assert_eq!(
        number(&report, "step.1.lcp_rows_mean"),
        0.0,
        "nothing near means no row"
    );
    let floors = report["ipc"]["floor"].as_array().unwrap();
    assert_eq!(floors.len(), 4);
    for f in floors {
        for k in ["p50", "p99", "p999", "max"] {
            number(f, &format!("round_trip_us.{k}"));
        }
    }
    let trips = report["ipc"]["round_trip"].as_array().unwrap();
    let wakes: Vec<&str> = trips.iter().map(|t| t["wake"].as_str().unwrap()).collect();
    assert_eq!(wakes, ["block", "poll", "spin-window", "hybrid"]);
    for t in trips {
        for k in ["p50", "p99", "p999", "max"] {
            number(t, &format!("round_trip_us.{k}"));
        }
        number(t, "service_cpu_share");
        number(t, "service_cpu_share_outside_steps");
        number(t, "ratio_p50_vs_poll_floor");
        number(t, "minus_raw_p50_us");
        number(t, "ratio_p99_vs_raw_p99");
        number(t, "minus_poll_floor_p50_us");
        number(t, "ratio_p99_vs_poll_floor_p99");
        number(t, "raw_round_trip_us.p50");
    }
    // The C driver's round trip (the C ABI) next to device-sim's: it was answered.
    let c = &report["ipc"]["c_driver"];
    assert_eq!(c["wake"], "block");
    for k in ["p50", "p99", "p999", "max"] {
        number(c, &format!("round_trip_us.{k}"));
    }
    assert!(number(c, "round_trip_us.count") > 0.0, "{c}");
    number(c, "device_sim_round_trip_us.p50");
    number(c, "ratio_p50_vs_device_sim");
    for part in ["bare", "service"] {
        let runs = report["jitter"][part].as_array().unwrap();
        assert_eq!(runs.len(), 2, "jitter.{part}");
        for r in runs {
            for k in ["p50", "p99", "p999", "max"] {
                number(r, &format!("lateness_us.{k}"));
            }
            number(r, "ticks");
        }
    }
    for r in report["jitter"]["service"].as_array().unwrap() {
        number(r, "ratio_p99_vs_bare");
        number(r, "late_over_quarter_period");
    }
    number(&report, "scaling.dof_exponent");
    number(&report, "scaling.contacts_exponent");
    assert!(report["scaling"]["dof"].as_array().unwrap().len() >= 5);
    number(&report, "memory.service_rss_max_growth_kb");
    number(&report, "memory.service_loop_allocations_total");
    // Each run's service maps its ports' segments from /dev/shm and has touched some of them.
    for r in report["memory"]["runs"].as_array().unwrap() {
        assert!(number(r, "service_rss.shm_mapped_max_kb") > 0.0, "{r}");
        assert!(number(r, "service_rss.shm_resident_max_kb") > 0.0, "{r}");
    }
    let zw = report["zwidth"]["rows"].as_array().unwrap();
    let delays: Vec<f64> = zw.iter().map(|r| number(r, "delay_ms")).collect();
    assert_eq!(delays, [0.0, 1.0, 2.0, 5.0]);
    for r in zw {
        number(r, "free_air_damping_n_s_per_m");
        number(r, "controller_off.stiffness_n_per_m");
        number(r, "controller_on.stiffness_n_per_m");
    }
    let overload = report["overload"].as_array().unwrap();
    assert_eq!(overload.len(), 2, "overload: default scheduler and --fifo");
    for (r, fifo) in overload.iter().zip([false, true]) {
        assert_eq!(r["fifo_asked"], Value::Bool(fifo));
        assert!(number(r, "busy_processes") >= 2.0);
        // The loop's books balance under load: its summary was written and counts ticks.
        assert!(number(r, "ticks") > 0.0, "overload run {fifo}: no ticks");
        number(r, "tick_rate_hz");
        number(r, "late_ticks");
        number(r, "overruns");
        number(r, "device_watchdog_trips");
    }
    // A MocapFrame through two zenoh bridges, beside the local path: frames crossed, and each
    // path has its percentiles.
    let br = &report["bridge"];
    assert!(number(br, "frames_received") > 0.0, "{br}");
    assert!(
        number(br, "frames_received") <= number(br, "frames_sent"),
        "{br}"
    );
    for path in ["local_us", "bridged_us"] {
        assert!(number(br, &format!("{path}.count")) > 0.0, "{br}");
        for k in ["p50", "p99", "max"] {
            number(br, &format!("{path}.{k}"));
        }
    }
    number(br, "added_p50_us");
    number(br, "added_p99_us");
    for g in report["goals"].as_array().unwrap() {
        number(g, "measured");
        assert!(g["met"].is_boolean());
    }
    let md = std::fs::read_to_string(dir.join("bench.md")).unwrap();
    assert!(
        md.contains("| case | stage |")
            && md.contains("**Goals**")
            && md.contains("**Z-width**")
            && md.contains("**Mocap across hosts**"),
        "{md}"
    );

    // The published tables (docs/generated/bench.md, the README's headline) have the keys this
    // bench writes: the same section titles and table headers, and the same headline rows.
    let published = std::fs::read_to_string("docs/generated/bench.md").unwrap();
    assert_eq!(
        table_keys(&published),
        table_keys(&md),
        "docs/generated/bench.md no longer has the keys `manikin bench` writes: run \
         scripts/refresh-figures"
    );
    let headline = std::fs::read_to_string(dir.join("headline.md")).unwrap();
    let readme = std::fs::read_to_string("README.md").unwrap();
    let (a, b) = (
        readme.find("<!-- headline:begin -->").unwrap(),
        readme.find("<!-- headline:end -->").unwrap(),
    );
    assert_eq!(
        row_keys(&readme[a..b]),
        row_keys(&headline),
        "README.md's headline table no longer has the bench's rows: run scripts/refresh-figures"
    );
    assert!(row_keys(&headline).len() >= 7, "{headline}");

    let left: Vec<String> = std::fs::read_dir("/dev/shm")
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().to_string())
        .filter(|n| n.starts_with(&prefix) && !n.ends_with(".global_mgmt"))
        .collect();
    assert!(left.is_empty(), "files left in /dev/shm: {left:?}");
    let _ = std::fs::remove_dir_all(&dir);
}
