//! The service under overload: two busy processes per core beside `serve --clock timer` and a
//! `device-sim` driver, once under the default scheduler and once with `--fifo 80` (SCHED_FIFO,
//! when the process may have it). The figures of issue 16's overload campaign: the tick rate on the
//! loop's own clock (ticks over deadlines, a deadline being a tick or a counted overrun) and its
//! error against 1 kHz, late ticks and overruns (skipped deadlines, never run as a burst), the
//! lateness percentiles, and the driver's watchdog trips (a command 3 periods old renders zero).

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use anyhow::Context;
use serde::Serialize;

use super::ipc::start_service;
use super::report::{read_summary, ServeSummary, ServicePercentiles};
use super::system::cpu_count;
use super::{progress, s, Children, Instance, DROP_GRACE, SIGINT_GRACE};

/// Real-time priority asked for with `--fifo`.
const FIFO_PRIORITY: u32 = 80;

/// One overloaded run.
#[derive(Serialize, Debug)]
pub(super) struct OverloadRun {
    /// Whether `--fifo` was asked for, and whether the loop got SCHED_FIFO.
    pub fifo_asked: bool,
    pub fifo_granted: bool,
    pub busy_processes: usize,
    pub seconds: f64,
    pub ticks: Option<u64>,
    /// The rate over the whole run on the loop's own clock: ticks per deadline (ticks + counted
    /// overruns) times the nominal 1 kHz.
    pub tick_rate_hz: Option<f64>,
    /// (rate − 1000) / 1000, %.
    pub rate_error_pct: Option<f64>,
    /// The service's rate over its last Diagnostics window (100 ms), Hz.
    pub last_window_rate_hz: Option<f64>,
    pub late_ticks: Option<u64>,
    pub overruns: Option<u64>,
    pub lateness_us: Option<ServicePercentiles>,
    pub device_watchdog_trips: Option<u64>,
    pub realtime_messages: Option<Vec<String>>,
}

/// What the benchmark reads of the driver's summary here.
#[derive(serde::Deserialize, Default, Debug)]
#[serde(default)]
struct DriverTrips {
    watchdog_trips: Option<u64>,
}

/// Busy processes (`sh -c 'while :; do :; done'`), killed on drop.
struct Load(Vec<Child>);

impl Load {
    fn start(n: usize) -> anyhow::Result<Load> {
        let mut v = Vec::with_capacity(n);
        for _ in 0..n {
            v.push(
                Command::new("sh")
                    .args(["-c", "while :; do :; done"])
                    .stdin(Stdio::null())
                    .stdout(Stdio::null())
                    .spawn()
                    .context("starting a busy process (sh)")?,
            );
        }
        Ok(Load(v))
    }
}

impl Drop for Load {
    fn drop(&mut self) {
        for c in &mut self.0 {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// One run of `secs` seconds under two busy processes per core.
pub(super) fn overload(
    root: &str,
    work: &Path,
    secs: f64,
    fifo: bool,
) -> anyhow::Result<OverloadRun> {
    let tag = if fifo { "fifo" } else { "cfs" };
    let inst = Instance::new(root, &format!("o{}", &tag[..1]));
    let mut children = Children::new(DROP_GRACE);
    let device_json = work.join(format!("overload-{tag}-device.json"));
    let serve_json = work.join(format!("overload-{tag}-serve.json"));
    children.spawn(
        "device-sim",
        &[
            s("device-sim"),
            s("--prefix"),
            inst.prefix.clone(),
            s("--quiet"),
            s("--summary"),
            device_json.display().to_string(),
        ],
        &work.join(format!("overload-{tag}-device.log")),
        Stdio::null(),
    )?;
    let mut extra = vec![s("--clock"), s("timer")];
    if fifo {
        extra.extend([s("--fifo"), FIFO_PRIORITY.to_string()]);
    }
    start_service(
        &mut children,
        &inst.prefix,
        &extra,
        &serve_json,
        &work.join(format!("overload-{tag}-serve.log")),
    )?;
    let busy = 2 * cpu_count();
    let load = Load::start(busy)?;
    progress(&format!(
        "7/8 overload, {busy} busy processes, {tag}, {secs:.0} s"
    ));
    std::thread::sleep(Duration::from_secs_f64(secs));
    drop(load);
    children.stop("serve", Duration::ZERO, SIGINT_GRACE);
    children.stop("device-sim", Duration::ZERO, SIGINT_GRACE);
    drop(children);
    let serve: ServeSummary = read_summary(&serve_json);
    let granted = std::fs::read_to_string(&serve_json)
        .ok()
        .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
        .and_then(|v| v.get("realtime_scheduling").and_then(|x| x.as_bool()))
        .unwrap_or(false);
    let trips: DriverTrips = read_summary(&device_json);
    let rate = match (serve.ticks, serve.overruns) {
        (Some(t), Some(o)) if t + o > 0 => Some(1000.0 * t as f64 / (t + o) as f64),
        _ => None,
    };
    Ok(OverloadRun {
        fifo_asked: fifo,
        fifo_granted: granted,
        busy_processes: busy,
        seconds: secs,
        ticks: serve.ticks,
        tick_rate_hz: rate,
        rate_error_pct: rate.map(|r| (r - 1000.0) / 10.0),
        last_window_rate_hz: serve.tick_rate_hz,
        late_ticks: serve.late_ticks,
        overruns: serve.overruns,
        lateness_us: serve.lateness_us,
        device_watchdog_trips: trips.watchdog_trips,
        realtime_messages: serve.realtime_messages,
    })
}
