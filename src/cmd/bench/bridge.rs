//! The latency a MocapFrame gains crossing hosts: published in domain A, through `manikin bridge
//! --zenoh --remote-service` (A), zenoh over TCP on loopback, and `manikin bridge --zenoh` (B), to
//! a subscriber in domain B; beside the local path, a subscriber in A, on the same frames of the
//! same run. Both are the subscriber's receive time minus the frame's `timestamp_ns` (one
//! `CLOCK_MONOTONIC` on one machine); a real network adds its own transit on top.

use std::path::Path;
use std::process::Stdio;
use std::time::Duration;

use anyhow::anyhow;
use client::clock::monotonic_ns;
use client::{Domain, MocapSource};
use hdrhistogram::Histogram;
use serde::Serialize;
use shm_types::{point, topology, MocapFrame, TrackedPoint};

use super::report::Percentiles;
use super::{hist, s, Children, Instance, DROP_GRACE, SIGINT_GRACE};

/// Frames per second of the measurement (a mocap system's rate).
const RATE_HZ: f64 = 200.0;

/// The bridged path next to the local one.
#[derive(Serialize, Debug)]
pub(super) struct BridgeLatency {
    pub rate_hz: f64,
    pub frames_sent: u64,
    /// Frames of the measurement that reached B.
    pub frames_received: u64,
    /// Publish → a subscriber in the same domain, µs.
    pub local_us: Percentiles,
    /// Publish in A → a subscriber in B, through the two bridges, µs.
    pub bridged_us: Percentiles,
    /// bridged − local, p50 and p99, µs.
    pub added_p50_us: f64,
    pub added_p99_us: f64,
    pub note: &'static str,
}

type Sub = iceoryx2::port::subscriber::Subscriber<iceoryx2::prelude::ipc::Service, MocapFrame, ()>;

/// Records receive time − `timestamp_ns` of every frame waiting on `sub` from seq `first` on;
/// returns how many.
fn latencies(sub: &Sub, first: u64, h: &mut Histogram<u64>) -> u64 {
    let mut n = 0;
    while let Ok(Some(f)) = sub.receive() {
        let now = monotonic_ns();
        if f.seq >= first {
            let _ = h.record(now.saturating_sub(f.timestamp_ns).max(1));
            n += 1;
        }
    }
    n
}

/// A free TCP port on loopback.
fn free_port() -> anyhow::Result<u16> {
    Ok(std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()?
        .port())
}

pub(super) fn bridge_latency(
    root: &str,
    work: &Path,
    seconds: f64,
) -> anyhow::Result<BridgeLatency> {
    let (ia, ib) = (Instance::new(root, "za"), Instance::new(root, "zb"));
    let port = free_port()?;
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let key = format!("{root}{}", std::process::id());
    let mut children = Children::new(DROP_GRACE);
    let common = |prefix: &str| {
        vec![
            s("bridge"),
            s("--zenoh"),
            s("--prefix"),
            s(prefix),
            s("--key"),
            key.clone(),
            s("--allow"),
            s("mocap"),
            s("--quiet"),
        ]
    };
    let mut b = common(&ib.prefix);
    b.extend([s("--listen"), endpoint.clone()]);
    children.spawn("bridge-b", &b, &work.join("bridge-b.log"), Stdio::null())?;
    let mut a = common(&ia.prefix);
    a.extend([s("--remote-service"), s("--connect"), endpoint]);
    children.spawn("bridge-a", &a, &work.join("bridge-a.log"), Stdio::null())?;

    let (da, db) = (
        Domain::new(&ia.prefix).map_err(|e| anyhow!("{e}"))?,
        Domain::new(&ib.prefix).map_err(|e| anyhow!("{e}"))?,
    );
    let mut source = MocapSource::attach(&da)?;
    let (na, nb) = (da.node("bench-local")?, db.node("bench-remote")?);
    let local = da.subscriber_with_buffer::<MocapFrame>(&na, topology::MOCAP_FRAME, 16)?;
    let remote = db.subscriber_with_buffer::<MocapFrame>(&nb, topology::MOCAP_FRAME, 16)?;
    let points = [TrackedPoint {
        point: point::HEAD,
        weight: 1.0,
        ..TrackedPoint::INACTIVE
    }];
    let period_ns = (1e9 / RATE_HZ) as u64;

    // Until a frame crosses: the bridges are up and connected.
    let give_up = monotonic_ns() + 30_000_000_000;
    let first = loop {
        let seq = source.publish(0, &points)?;
        std::thread::sleep(Duration::from_nanos(period_ns));
        let mut crossed = false;
        while let Ok(Some(_)) = remote.receive() {
            crossed = true;
        }
        while let Ok(Some(_)) = local.receive() {}
        if crossed {
            break seq + 1;
        }
        if let Some(n) = children.any_exited() {
            anyhow::bail!("{n} ended; see {}", work.join(format!("{n}.log")).display());
        }
        if monotonic_ns() > give_up || client::signal::termination_requested() {
            anyhow::bail!(
                "no MocapFrame crossed the two bridges within 30 s; see {}",
                work.join("bridge-a.log").display()
            );
        }
    };

    let (mut hl, mut hr) = (hist()?, hist()?);
    let record = |sub: &Sub, h: &mut Histogram<u64>| latencies(sub, first, h);
    let t0 = monotonic_ns();
    let end = t0 + (seconds * 1e9) as u64;
    let mut next = t0;
    let (mut sent, mut received) = (0u64, 0u64);
    while monotonic_ns() < end && !client::signal::termination_requested() {
        if monotonic_ns() >= next {
            source.publish(0, &points)?;
            sent += 1;
            next += period_ns;
        }
        record(&local, &mut hl);
        received += record(&remote, &mut hr);
        std::thread::yield_now();
    }
    // The last frames' way through.
    let drain = monotonic_ns() + 200_000_000;
    while monotonic_ns() < drain {
        record(&local, &mut hl);
        received += record(&remote, &mut hr);
        std::thread::sleep(Duration::from_micros(100));
    }
    drop((local, remote, source, na, nb));
    children.stop("bridge-a", Duration::ZERO, SIGINT_GRACE);
    children.stop("bridge-b", Duration::ZERO, SIGINT_GRACE);
    let (lp, bp) = (Percentiles::of(&hl), Percentiles::of(&hr));
    Ok(BridgeLatency {
        rate_hz: RATE_HZ,
        frames_sent: sent,
        frames_received: received,
        local_us: lp,
        bridged_us: bp,
        added_p50_us: bp.p50 - lp.p50,
        added_p99_us: bp.p99 - lp.p99,
        note: "publish → subscriber; bridged: MocapSource in A → bridge --remote-service (A) → zenoh TCP on 127.0.0.1 → bridge (B) → subscriber in B; both bridges poll their iceoryx2 side every 250 µs at most",
    })
}
