//! The raw iceoryx2 ping-pong floor between two processes, and the device → service → device
//! round trip through `manikin serve --clock device`.

use std::path::Path;
use std::process::Stdio;
use std::time::{Duration, Instant};

use anyhow::anyhow;
use client::clock::{monotonic_ns, sleep_then_spin_until_ns};
use client::Domain;
use hdrhistogram::Histogram;
use shm_types::{DeviceState, WrenchCommand};

use super::report::{
    p50_or_zero, read_summary, DeviceSummary, Floor, MemoryRun, Percentiles, RoundTrip,
    ServeSummary,
};
use super::system::{proc_cpu_ns, RssTrack};
use super::{
    hist, ratio, s, Children, Instance, PongMode, DROP_GRACE, PERIOD_NS, PING, PONG, SIGINT_GRACE,
    SPIN_US, STOP_FLAG,
};
use crate::common::wait_for_service;

/// Starts `serve` and waits for its first Diagnostics.
pub(super) fn start_service(
    children: &mut Children,
    prefix: &str,
    extra: &[String],
    summary: &Path,
    log: &Path,
) -> anyhow::Result<u32> {
    let mut args = vec![
        s("serve"),
        s("--prefix"),
        s(prefix),
        s("--spin-us"),
        SPIN_US.to_string(),
        s("--summary"),
        summary.display().to_string(),
        s("--quiet"),
    ];
    args.extend_from_slice(extra);
    let pid = children.spawn("serve", &args, log, Stdio::null())?.id();
    let domain = Domain::new(prefix).map_err(|e| anyhow!("{e}"))?;
    wait_for_service(&domain, Duration::from_secs(20), log)?;
    Ok(pid)
}

pub(super) struct PingPorts {
    publisher:
        iceoryx2::port::publisher::Publisher<iceoryx2::prelude::ipc::Service, DeviceState, ()>,
    notifier: iceoryx2::port::notifier::Notifier<iceoryx2::prelude::ipc::Service>,
    subscriber:
        iceoryx2::port::subscriber::Subscriber<iceoryx2::prelude::ipc::Service, WrenchCommand, ()>,
    listener: iceoryx2::port::listener::Listener<iceoryx2::prelude::ipc::Service>,
    _node: iceoryx2::node::Node<iceoryx2::prelude::ipc::Service>,
}

impl PingPorts {
    fn send(&self, seq: u64, flags: u32, notify: bool) -> anyhow::Result<()> {
        let sample = self
            .publisher
            .loan_uninit()
            .map_err(|e| anyhow!("loan: {e:?}"))?;
        let state = DeviceState {
            seq,
            timestamp_ns: monotonic_ns(),
            flags,
            ..DeviceState::default()
        };
        sample
            .write_payload(state)
            .send()
            .map_err(|e| anyhow!("send: {e:?}"))?;
        if notify {
            self.notifier
                .notify()
                .map_err(|e| anyhow!("notify: {e:?}"))?;
        }
        Ok(())
    }

    /// Waits until the pong of `seq` arrives or `timeout` passes; returns whether it arrived.
    fn wait(&self, seq: u64, mode: PongMode, timeout: Duration) -> anyhow::Result<bool> {
        let end = monotonic_ns() + timeout.as_nanos() as u64;
        loop {
            while let Some(sample) = self
                .subscriber
                .receive()
                .map_err(|e| anyhow!("receive: {e:?}"))?
            {
                if sample.payload().device_seq >= seq {
                    return Ok(true);
                }
            }
            let now = monotonic_ns();
            if now >= end {
                return Ok(false);
            }
            if mode == PongMode::Event {
                self.listener
                    .timed_wait(|_| {}, Duration::from_nanos(end - now))
                    .map_err(|e| anyhow!("wait: {e:?}"))?;
            } else {
                core::hint::spin_loop();
            }
        }
    }
}

/// The hidden `--role pong`: answers each DeviceState with a WrenchCommand echoing its seq.
pub(super) fn role_pong(prefix: &str, mode: PongMode) -> anyhow::Result<()> {
    let d = Domain::new(prefix).map_err(|e| anyhow!("{e}"))?;
    let node = d.node("bench-pong")?;
    let subscriber = d.subscriber::<DeviceState>(&node, PING)?;
    let listener = d.listener(&node, PING)?;
    let publisher = d.publisher::<WrenchCommand>(&node, PONG)?;
    let notifier = d.notifier(&node, PONG)?;
    let mut last_rx = monotonic_ns();
    loop {
        if mode.pong_blocks() {
            listener
                .timed_wait(|_| {}, Duration::from_millis(100))
                .map_err(|e| anyhow!("wait: {e:?}"))?;
        } else {
            let give_up = monotonic_ns() + 100_000_000;
            while !subscriber.has_samples().unwrap_or(false) && monotonic_ns() < give_up {
                core::hint::spin_loop();
            }
        }
        while let Some(sample) = subscriber
            .receive()
            .map_err(|e| anyhow!("receive: {e:?}"))?
        {
            let p = *sample.payload();
            drop(sample);
            if p.flags & STOP_FLAG != 0 {
                return Ok(());
            }
            let mut c = WrenchCommand::zero(0);
            c.seq = p.seq;
            c.device_seq = p.seq;
            c.timestamp_ns = monotonic_ns();
            publisher
                .loan_uninit()
                .map_err(|e| anyhow!("loan: {e:?}"))?
                .write_payload(c)
                .send()
                .map_err(|e| anyhow!("send: {e:?}"))?;
            if mode != PongMode::Poll {
                notifier.notify().map_err(|e| anyhow!("notify: {e:?}"))?;
            }
            last_rx = monotonic_ns();
        }
        if monotonic_ns().saturating_sub(last_rx) > 5_000_000_000 {
            return Ok(());
        }
    }
}

/// One chunk of the raw ping-pong at 1 kHz in `mode`: this process pings, a child pongs. Adds
/// the round trips to `h` and returns how many pings went unanswered.
pub(super) fn ping_pong_chunk(
    root: &str,
    out: &Path,
    mode: PongMode,
    secs: f64,
    h: &mut Histogram<u64>,
) -> anyhow::Result<u64> {
    let inst = Instance::new(root, &format!("f{}", mode.name().replace('-', "")));
    let d = Domain::new(&inst.prefix).map_err(|e| anyhow!("{e}"))?;
    let node = d.node("bench-ping")?;
    let ports = PingPorts {
        publisher: d.publisher::<DeviceState>(&node, PING)?,
        notifier: d.notifier(&node, PING)?,
        subscriber: d.subscriber::<WrenchCommand>(&node, PONG)?,
        listener: d.listener(&node, PONG)?,
        _node: node,
    };
    let mut children = Children::new(DROP_GRACE);
    children.spawn(
        "pong",
        &[
            s("bench"),
            s("--role"),
            s("pong"),
            s("--pong-mode"),
            s(mode.name()),
            s("--prefix"),
            inst.prefix.clone(),
        ],
        &out.join(format!("pong-{}.log", mode.name())),
        Stdio::null(),
    )?;
    let notify = mode != PongMode::Poll;
    // Until the pong process answers.
    let mut seq = 0u64;
    let start = Instant::now();
    loop {
        seq += 1;
        ports.send(seq, 0, true)?;
        if ports.wait(seq, PongMode::Poll, Duration::from_millis(20))? {
            break;
        }
        if start.elapsed() > Duration::from_secs(20) || !children.running("pong") {
            anyhow::bail!(
                "the {} pong process did not answer within 20 s",
                mode.name()
            );
        }
    }
    let mut missed = 0u64;
    let warmup = 100u64;
    let n = (secs * 1000.0) as u64;
    let mut deadline = monotonic_ns() + PERIOD_NS;
    for i in 0..warmup + n {
        sleep_then_spin_until_ns(deadline, SPIN_US * 1000);
        seq += 1;
        let t = monotonic_ns();
        ports.send(seq, 0, notify)?;
        if ports.wait(seq, mode, Duration::from_millis(100))? {
            if i >= warmup {
                h.saturating_record(monotonic_ns().saturating_sub(t).max(1));
            }
        } else if i >= warmup {
            missed += 1;
        }
        deadline = (deadline + PERIOD_NS).max(monotonic_ns());
    }
    ports.send(seq + 1, STOP_FLAG, true)?;
    children.stop("pong", Duration::from_secs(3), SIGINT_GRACE);
    drop(children);
    drop(ports);
    drop(d);
    drop(inst);
    Ok(missed)
}

/// The raw ping-pong in every mode. The modes take turns in chunks of a second (a fresh pong
/// process each), so that a burst of load from other processes falls on every mode alike.
pub(super) fn ping_pong(root: &str, out: &Path, secs: f64) -> anyhow::Result<Vec<Floor>> {
    let modes = [
        PongMode::Poll,
        PongMode::PollNotify,
        PongMode::Event,
        PongMode::EventPong,
    ];
    let mut hists = [hist()?, hist()?, hist()?, hist()?];
    let mut missed = [0u64; 4];
    let chunk = secs.min(1.0);
    let rounds = (secs / chunk).ceil() as usize;
    for _ in 0..rounds {
        for (k, &mode) in modes.iter().enumerate() {
            missed[k] += ping_pong_chunk(root, out, mode, chunk, &mut hists[k])?;
        }
        if client::signal::termination_requested() {
            anyhow::bail!("interrupted");
        }
    }
    let mut floors: Vec<Floor> = modes
        .iter()
        .zip(hists.iter().zip(missed))
        .map(|(m, (h, x))| Floor {
            mode: m.name(),
            round_trip_us: Percentiles::of(h),
            missed: x,
            ratio_p50_vs_poll: 0.0,
        })
        .collect();
    let poll = floors[0].round_trip_us.p50;
    for f in &mut floors {
        f.ratio_p50_vs_poll = ratio(f.round_trip_us.p50, poll);
    }
    Ok(floors)
}

/// The raw ping-pong whose wake-ups match `serve --wake wake` answering `device-sim --wait-reply
/// poll` (the device busy-polls for the reply and notifies after each state): `block` waits on the
/// event like `event-pong`'s pong; `poll` busy-polls like `poll-notify`'s; `spin-window` and
/// `hybrid` take the sample by busy-polling when it comes in their window, as `poll-notify`.
pub(super) fn raw_mode_of(wake: &str) -> PongMode {
    match wake {
        "block" => PongMode::EventPong,
        _ => PongMode::PollNotify,
    }
}

/// The device → service → device round trip with `--wake wake` for `secs`, against the raw
/// floors of the same run (`floors`: the round trip minus the raw one of the same wake-up, and the
/// p99s' ratio); the service's memory over the run goes to `runs`.
pub(super) fn round_trip(
    root: &str,
    out: &Path,
    wake: &'static str,
    secs: f64,
    floors: &[Floor],
    runs: &mut Vec<MemoryRun>,
) -> anyhow::Result<RoundTrip> {
    let raw_mode = raw_mode_of(wake).name();
    let raw = floors
        .iter()
        .find(|f| f.mode == raw_mode)
        .map(|f| f.round_trip_us)
        .unwrap_or_default();
    let poll_floor = floors.first().map(|f| f.round_trip_us).unwrap_or_default();
    let inst = Instance::new(root, &format!("r{}", wake.replace('-', "")));
    let serve_json = out.join(format!("rt-{wake}-serve.json"));
    let device_json = out.join(format!("rt-{wake}-device.json"));
    let mut children = Children::new(DROP_GRACE);
    let serve_pid = start_service(
        &mut children,
        &inst.prefix,
        &[s("--clock"), s("device"), s("--wake"), s(wake)],
        &serve_json,
        &out.join(format!("rt-{wake}-serve.log")),
    )?;
    children.spawn(
        "mocap",
        &[s("mocap"), s("--prefix"), inst.prefix.clone(), s("--quiet")],
        &out.join(format!("rt-{wake}-mocap.log")),
        Stdio::null(),
    )?;
    let warm = 1.0;
    children.spawn(
        "device-sim",
        &[
            s("device-sim"),
            s("--prefix"),
            inst.prefix.clone(),
            s("--wait-reply"),
            s("poll"),
            s("--duration"),
            format!("{}", secs + 2.0 * warm),
            s("--summary"),
            device_json.display().to_string(),
            s("--quiet"),
        ],
        &out.join(format!("rt-{wake}-device.log")),
        Stdio::null(),
    )?;
    let t0 = Instant::now();
    let mut track = RssTrack::default();
    std::thread::sleep(Duration::from_secs_f64(warm));
    let cpu0 = proc_cpu_ns(serve_pid);
    let w0 = monotonic_ns();
    while t0.elapsed().as_secs_f64() < warm + secs {
        track.sample(serve_pid, t0.elapsed().as_secs_f64());
        std::thread::sleep(Duration::from_millis(250));
    }
    let cpu1 = proc_cpu_ns(serve_pid);
    let wall = monotonic_ns().saturating_sub(w0).max(1);
    children.stop(
        "device-sim",
        Duration::from_secs_f64(warm + 10.0),
        SIGINT_GRACE,
    );
    children.stop("serve", Duration::ZERO, SIGINT_GRACE);
    children.stop("mocap", Duration::ZERO, SIGINT_GRACE);
    drop(children);
    let serve: ServeSummary = read_summary(&serve_json);
    let device: DeviceSummary = read_summary(&device_json);
    let cpu_share = match (cpu0, cpu1) {
        (Some(a), Some(b)) => b.saturating_sub(a) as f64 / wall as f64,
        _ => 0.0,
    };
    let tick_p50 = p50_or_zero(serve.step_time_us);
    let ticks_per_s = 1000.0;
    let outside = (cpu_share - ticks_per_s * tick_p50 * 1e-6).max(0.0);
    runs.push(MemoryRun::of(
        format!("round trip, --wake {wake}"),
        track.summary(),
        &serve,
        true,
    ));
    let p50 = device.round_trip_us.map_or(0.0, |p| p.p50);
    let p99 = device.round_trip_us.map_or(0.0, |p| p.p99);
    Ok(RoundTrip {
        wake,
        round_trip_us: device.round_trip_us,
        replies_missed: device.replies_missed,
        device_ticks: device.ticks,
        service_tick_us: serve.step_time_us,
        service_cpu_share: cpu_share,
        service_cpu_share_outside_steps: outside,
        service_allocations_since_start: serve.allocations_since_start,
        service_pool_allocations_since_start: serve.pool_allocations_since_start,
        service_ticks: serve.ticks,
        raw_mode,
        raw_round_trip_us: raw,
        minus_raw_p50_us: p50 - raw.p50,
        ratio_p99_vs_raw_p99: ratio(p99, raw.p99),
        ratio_p50_vs_poll_floor: ratio(p50, poll_floor.p50),
        minus_poll_floor_p50_us: p50 - poll_floor.p50,
        ratio_p99_vs_poll_floor_p99: ratio(p99, poll_floor.p99),
    })
}
