//! Issue 20: the loop calls no allocator, iceoryx2 included. The real service runs with a driver
//! (`device-sim`), a bridge (`mocap`) and a viewer (`view`) attached, for 10 s on its timer clock
//! and for 3 s on the device's clock; its own counting allocator counts every call that reaches
//! the system allocator from the loop thread (allocations, reallocations, frees, whoever makes
//! them), and the loop's fixed pool counts what it served instead. Asserted from the service's
//! summary: zero system calls, the pool never exhausted, and the pool serving at least one block
//! per tick (iceoryx2 0.10 allocates one per loaned sample, so a pool that served nothing would
//! mean the count missed them). The same run with `--no-alloc-pool` must count calls: the counter
//! can fail.

#![allow(clippy::unwrap_used)] // tests: a panic is a failure report

use std::time::Duration;

use crate::support::{serial, Instance, BOUND};
use serde_json::Value;

fn summary(inst: &Instance, tag: &str, serve_args: &[&str], with_view: bool) -> Value {
    let dir = std::env::temp_dir().join(format!("manikin-alloc-{}-{tag}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("serve.json");
    let driver = inst.spawn("device-sim", &["device-sim"]);
    let mocap = inst.spawn("mocap", &["mocap"]);
    let view = with_view.then(|| {
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        inst.spawn("view", &["view", "--bind", &format!("127.0.0.1:{port}")])
    });
    let mut args = vec!["serve", "--summary", path.to_str().unwrap()];
    args.extend_from_slice(serve_args);
    let serve = inst.spawn("serve", &args);
    let (status, _, err) = inst.finish(serve, BOUND + Duration::from_secs(15));
    assert!(status.success(), "serve {serve_args:?} failed: {err}");
    for p in [Some(driver), Some(mocap), view].into_iter().flatten() {
        let (status, _, err) = inst.stop(p);
        assert!(status.success(), "{err}");
    }
    let s: Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    let _ = std::fs::remove_dir_all(&dir);
    println!(
        "{tag}: ticks {} system-allocator calls {} pool allocations {} exhausted {} high water {} B",
        s["ticks"],
        s["allocations_since_start"],
        s["pool_allocations_since_start"],
        s["pool_exhausted"],
        s["pool_high_water_bytes"]
    );
    s
}

fn u(s: &Value, k: &str) -> u64 {
    s[k].as_u64()
        .unwrap_or_else(|| panic!("summary: {k} = {}", s[k]))
}

#[test]
fn the_loop_thread_calls_no_system_allocator_with_every_process_attached() {
    let _g = serial();
    for (tag, args) in [
        ("timer", &["--duration", "10"][..]),
        ("device", &["--clock", "device", "--duration", "3"][..]),
    ] {
        let inst = Instance::new(&format!("alloc_{tag}"), Duration::from_secs(90));
        let s = summary(&inst, tag, args, true);
        let ticks = u(&s, "ticks");
        assert!(ticks > 1000, "{tag}: {ticks} ticks");
        assert_eq!(
            u(&s, "allocations_since_start"),
            0,
            "{tag}: the loop thread reached the system allocator"
        );
        assert_eq!(u(&s, "pool_exhausted"), 0, "{tag}");
        assert!(
            u(&s, "pool_allocations_since_start") >= ticks,
            "{tag}: the pool served fewer blocks than there were ticks"
        );
        assert!(u(&s, "pool_high_water_bytes") > 0);
        let files = inst.leftover_files();
        assert!(files.is_empty(), "files left: {files:?}");
    }
}

#[test]
fn without_the_pool_the_same_loop_is_counted_calling_the_system_allocator() {
    let _g = serial();
    let inst = Instance::new("alloc_nopool", Duration::from_secs(60));
    let s = summary(
        &inst,
        "no pool",
        &["--no-alloc-pool", "--duration", "2"],
        false,
    );
    let ticks = u(&s, "ticks");
    assert!(
        u(&s, "allocations_since_start") >= ticks,
        "iceoryx2's per-sample blocks were not counted: {} calls in {ticks} ticks",
        s["allocations_since_start"]
    );
    assert_eq!(s["pool_allocations_since_start"], Value::Null);
}
