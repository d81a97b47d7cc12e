//! Lateness of a 1 kHz loop: a bare sleep-then-spin loop, and the service's timer loop with its
//! processes attached.

use std::path::Path;
use std::process::Stdio;
use std::time::{Duration, Instant};

use anyhow::anyhow;
use client::clock::{monotonic_ns, sleep_until_ns};
use client::{Domain, Reader};
use shm_types::AvatarState;

use super::ipc::start_service;
use super::report::{
    read_summary, BareLoop, MemoryRun, Percentiles, ServeSummary, ServiceJitter, ServicePercentiles,
};
use super::system::{cpu_count, set_affinity, RssTrack};
use super::{
    hist, progress, ratio, s, Children, Instance, DROP_GRACE, PERIOD_NS, SIGINT_GRACE, SPIN_US,
};

/// The bare loop: absolute 1 kHz deadlines, sleep to `SPIN_US` before each, spin the rest, no
/// work. Lateness = wake-up − deadline. Runs on its own thread, optionally pinned.
pub(super) fn bare_loop(secs: f64, cpu: Option<usize>) -> anyhow::Result<BareLoop> {
    let handle = std::thread::spawn(move || -> anyhow::Result<BareLoop> {
        let pinned = cpu.is_some_and(|c| set_affinity(0, &[c]));
        let mut h = hist()?;
        let (mut over_half, mut over_quarter, mut overruns) = (0u64, 0u64, 0u64);
        let end = monotonic_ns() + (secs * 1e9) as u64;
        let mut deadline = monotonic_ns() + PERIOD_NS;
        while deadline < end {
            sleep_until_ns(deadline.saturating_sub(SPIN_US * 1000));
            let woke = loop {
                let now = monotonic_ns();
                if now >= deadline {
                    break now;
                }
                core::hint::spin_loop();
            };
            let late = woke - deadline;
            h.saturating_record(late.max(1));
            if late > PERIOD_NS / 2 {
                over_half += 1;
            }
            if late > PERIOD_NS / 4 {
                over_quarter += 1;
            }
            let now = monotonic_ns();
            let mut next = deadline + PERIOD_NS;
            if now > next {
                let missed = (now - next) / PERIOD_NS + 1;
                overruns += missed;
                next += missed * PERIOD_NS;
            }
            deadline = next;
        }
        Ok(BareLoop {
            pinned,
            lateness_us: Percentiles::of(&h),
            ticks: h.len(),
            late_over_half_period: over_half,
            late_over_quarter_period: over_quarter,
            overruns,
        })
    });
    handle
        .join()
        .map_err(|_| anyhow!("the bare loop thread panicked"))?
}

/// The service in `--clock timer` with device-sim, mocap and a 60 Hz viewer (this thread), against
/// the bare loop `bare`; the service's memory over the run goes to `runs`.
pub(super) fn service_jitter(
    root: &str,
    out: &Path,
    pinned: bool,
    pool: bool,
    secs: f64,
    bare: &BareLoop,
    runs: &mut Vec<MemoryRun>,
) -> anyhow::Result<ServiceJitter> {
    let tag = if pinned { "pinned" } else { "unpinned" };
    let inst = Instance::new(root, &format!("j{}{}", &tag[..1], u8::from(pool)));
    let serve_json = out.join(format!("jitter-{tag}-{}-serve.json", u8::from(pool)));
    let mut children = Children::new(DROP_GRACE);
    let two = cpu_count() >= 2;
    let mut extra = vec![s("--clock"), s("timer")];
    if pinned && two {
        extra.extend([s("--cpu"), s("1")]);
    }
    if !pool {
        extra.push(s("--no-alloc-pool"));
    }
    // The driver and the bridge first (processes attach in any order), so that their start-up is
    // not inside the service's lateness histogram.
    let dev = children
        .spawn(
            "device-sim",
            &[
                s("device-sim"),
                s("--prefix"),
                inst.prefix.clone(),
                s("--quiet"),
            ],
            &out.join(format!("jitter-{tag}-device.log")),
            Stdio::null(),
        )?
        .id();
    let mocap = children
        .spawn(
            "mocap",
            &[s("mocap"), s("--prefix"), inst.prefix.clone(), s("--quiet")],
            &out.join(format!("jitter-{tag}-mocap.log")),
            Stdio::null(),
        )?
        .id();
    let mut others_pinned = false;
    if pinned && two {
        others_pinned = set_affinity(dev, &[0]) & set_affinity(mocap, &[0]) & set_affinity(0, &[0]);
    }
    std::thread::sleep(Duration::from_millis(1500));
    let serve_pid = start_service(
        &mut children,
        &inst.prefix,
        &extra,
        &serve_json,
        &out.join(format!("jitter-{tag}-serve.log")),
    )?;
    let domain = Domain::new(&inst.prefix).map_err(|e| anyhow!("{e}"))?;
    let mut viewer = Reader::<AvatarState>::avatar(&domain)?;
    let mut frames = 0u64;
    let mut track = RssTrack::default();
    let t0 = Instant::now();
    let frame_ns = 1_000_000_000u64 / 60;
    let start = monotonic_ns();
    let mut k = 0u64;
    let mut next_rss = 0.0;
    let mut last_print = 0.0;
    while t0.elapsed().as_secs_f64() < secs {
        k += 1;
        sleep_until_ns(start + k * frame_ns);
        if viewer.latest()?.is_some() {
            frames += 1;
        }
        let t = t0.elapsed().as_secs_f64();
        if t >= next_rss {
            next_rss = t + 1.0;
            track.sample(serve_pid, t);
        }
        if t - last_print >= 10.0 {
            last_print = t;
            progress(&format!("  {tag}: {t:.0}/{secs:.0} s"));
        }
    }
    drop(viewer);
    drop(domain);
    if pinned && two {
        let all: Vec<usize> = (0..cpu_count()).collect();
        set_affinity(0, &all);
    }
    // The service first: its last command is a safe-stop.
    children.stop("serve", Duration::ZERO, SIGINT_GRACE);
    children.stop("device-sim", Duration::ZERO, SIGINT_GRACE);
    children.stop("mocap", Duration::ZERO, SIGINT_GRACE);
    drop(children);
    let serve: ServeSummary = read_summary(&serve_json);
    runs.push(MemoryRun::of(
        format!("timer loop, {tag}{}", if pool { "" } else { ", no pool" }),
        track.summary(),
        &serve,
        pool,
    ));
    // Each percentile against the bare loop's (0 when the service wrote no summary).
    let vs_bare = |q: fn(&ServicePercentiles) -> f64, b: f64| {
        ratio(serve.lateness_us.as_ref().map_or(0.0, q), b)
    };
    let b = &bare.lateness_us;
    Ok(ServiceJitter {
        pinned: pinned && two,
        others_pinned_to_cpu0: others_pinned,
        lateness_us: serve.lateness_us,
        ticks: serve.ticks,
        tick_rate_hz: serve.tick_rate_hz,
        late_over_quarter_period: serve.late_ticks,
        overruns: serve.overruns,
        service_tick_us: serve.step_time_us,
        viewer_frames: frames,
        service_allocations_since_start: serve.allocations_since_start,
        service_pool_allocations_since_start: serve.pool_allocations_since_start,
        ratio_p50_vs_bare: vs_bare(|p| p.p50, b.p50),
        ratio_p99_vs_bare: vs_bare(|p| p.p99, b.p99),
        ratio_p999_vs_bare: vs_bare(|p| p.p999, b.p999),
        ratio_max_vs_bare: vs_bare(|p| p.max, b.max),
        realtime_messages: serve.realtime_messages,
    })
}
