//! The report: `bench.json` as typed records (the keys are docs/guide/benchmarks.md's and `tests/it/bench_quick.rs`'s),
//! the goals, the machine's summary, `bench.md`, and what the benchmark reads back from the
//! summaries of the `serve` and `device-sim` processes it starts.

use std::path::Path;

use hdrhistogram::Histogram;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use super::bridge::BridgeLatency;
use super::overload::OverloadRun;
use super::system::cpu_count;
use super::zwidth::ZWidth;

/// `bench.json`.
#[derive(Serialize, Debug)]
pub(super) struct Report {
    pub command: String,
    /// When and from what the run was made: the UTC date and the source's commit.
    pub stamp: Stamp,
    pub quick: bool,
    pub machine: Machine,
    pub elapsed_s: f64,
    pub step: Vec<StepCost>,
    pub ipc: Ipc,
    pub jitter: Jitter,
    pub scaling: Scaling,
    pub memory: Memory,
    /// The haptic port's Z-width (in-process, deterministic).
    pub zwidth: ZWidth,
    /// The service under two busy processes per core, default scheduler and `--fifo`.
    pub overload: Vec<OverloadRun>,
    /// A MocapFrame through two zenoh bridges, beside the local path.
    pub bridge: BridgeLatency,
    pub goals: Vec<Goal>,
    pub valgrind: bool,
}

/// When and from which source a report was made, printed at the top of every generated table.
#[derive(Serialize, Debug, Clone)]
pub(super) struct Stamp {
    /// UTC date of the run, `YYYY-MM-DD`.
    pub date: String,
    /// `git rev-parse --short HEAD` in the working directory (`unknown` outside a clone).
    pub commit: String,
}

impl Stamp {
    /// Now, and the working directory's commit.
    pub fn now() -> Stamp {
        let days = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_secs() / 86_400) as i64;
        let commit = std::process::Command::new("git")
            .args(["rev-parse", "--short", "HEAD"])
            .output()
            .ok()
            .filter(|o| o.status.success())
            .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
            .filter(|c| !c.is_empty())
            .unwrap_or_else(|| "unknown".into());
        Stamp {
            date: civil_date(days),
            commit,
        }
    }
}

/// The proleptic Gregorian date of `days` since 1970-01-01 (Howard Hinnant's `civil_from_days`).
fn civil_date(days: i64) -> String {
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!("{y:04}-{m:02}-{d:02}")
}

/// The machine the run was on.
#[derive(Serialize, Debug)]
pub(super) struct Machine {
    pub cpus: usize,
    pub cpu_model: String,
    pub kernel: String,
    pub loadavg_at_start: String,
    pub summary: String,
}

/// p50, p99, p99.9 and max of a histogram of nanoseconds, in µs, with its count: the benchmark's
/// own histograms, and device-sim's round trips.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, Default)]
pub(super) struct Percentiles {
    pub count: u64,
    pub p50: f64,
    pub p99: f64,
    pub p999: f64,
    pub max: f64,
}

impl Percentiles {
    /// Of a histogram of nanoseconds; all zero when it is empty.
    pub fn of(h: &Histogram<u64>) -> Percentiles {
        if h.is_empty() {
            return Percentiles::default();
        }
        let us = |ns: u64| ns as f64 / 1000.0;
        Percentiles {
            count: h.len(),
            p50: us(h.value_at_quantile(0.5)),
            p99: us(h.value_at_quantile(0.99)),
            p999: us(h.value_at_quantile(0.999)),
            max: us(h.max()),
        }
    }
}

/// p50, p99, p99.9 and max in µs as the service's summary has them (no count).
#[derive(Serialize, Deserialize, Clone, Copy, Debug)]
pub(super) struct ServicePercentiles {
    pub p50: f64,
    pub p99: f64,
    pub p999: f64,
    pub max: f64,
}

/// The p50 of a percentile set that may be missing (a summary not written): 0 then.
pub(super) fn p50_or_zero(p: Option<ServicePercentiles>) -> f64 {
    p.map_or(0.0, |p| p.p50)
}

/// Step cost of the default manikin with `contacts` contacts.
#[derive(Serialize, Clone, Debug)]
pub(super) struct StepCost {
    /// "free step (no stage)", "stage on, nothing near", "N contacts".
    pub case: String,
    /// "current" or "former" (the constraint stage before the sparse rows, same run).
    pub path: &'static str,
    /// The contact capacity (0: free or clear).
    pub contacts: usize,
    pub gap_margin_m: f64,
    pub steps: u64,
    pub time_us: Percentiles,
    pub contacts_mean: f64,
    pub lcp_rows_mean: f64,
    pub active_rows_mean: f64,
    pub iterations_mean: f64,
    pub iterations_max: u64,
    pub allocations: u64,
    /// From callgrind; `null` without valgrind, with `--quick` past the first row, or on failure.
    pub instructions_per_step: Option<f64>,
}

/// The IPC section: the raw floor, then the round trips through the service.
#[derive(Serialize, Debug)]
pub(super) struct Ipc {
    pub floor: Vec<Floor>,
    pub round_trip: Vec<RoundTrip>,
    /// The same round trip through the C ABI (`bench/capi.rs`).
    pub c_driver: CDriverRoundTrip,
}

/// device → service → device through the C ABI (`manikin_capi`), next to device-sim's.
#[derive(Serialize, Debug)]
pub(super) struct CDriverRoundTrip {
    pub wake: &'static str,
    pub round_trip_us: Percentiles,
    pub replies_missed: u64,
    pub periods: u64,
    /// device-sim's round trip with the same `--wake`, this run.
    pub device_sim_round_trip_us: Option<Percentiles>,
    pub ratio_p50_vs_device_sim: f64,
}

/// The raw iceoryx2 ping-pong in one mode.
#[derive(Serialize, Debug)]
pub(super) struct Floor {
    pub mode: &'static str,
    pub round_trip_us: Percentiles,
    pub missed: u64,
    pub ratio_p50_vs_poll: f64,
}

/// device → service → device in `--clock device` with one wake-up strategy.
#[derive(Serialize, Debug)]
pub(super) struct RoundTrip {
    pub wake: &'static str,
    pub round_trip_us: Option<Percentiles>,
    pub replies_missed: Option<u64>,
    pub device_ticks: Option<u64>,
    pub service_tick_us: Option<ServicePercentiles>,
    pub service_cpu_share: f64,
    pub service_cpu_share_outside_steps: f64,
    pub service_allocations_since_start: Option<u64>,
    pub service_pool_allocations_since_start: Option<u64>,
    pub service_ticks: Option<u64>,
    /// The raw ping-pong of the same wake-up (see `ipc::raw_mode_of`), measured in the same run.
    pub raw_mode: &'static str,
    pub raw_round_trip_us: Percentiles,
    /// Round trip p50 minus the raw one's, µs: what the service adds (its command, the port's
    /// shaping, the publish) to the bare exchange.
    pub minus_raw_p50_us: f64,
    /// Round trip p99 over the raw one's.
    pub ratio_p99_vs_raw_p99: f64,
    pub ratio_p50_vs_poll_floor: f64,
    /// The raw poll ping-pong of the same run (the floor the operator's latency is judged
    /// against, whatever the wake-up): the round trip p50 minus its p50, µs, and the p99s' ratio.
    pub minus_poll_floor_p50_us: f64,
    pub ratio_p99_vs_poll_floor_p99: f64,
}

impl RoundTrip {
    /// The device's round trip p50, µs (0 when device-sim wrote none).
    pub fn p50(&self) -> f64 {
        self.round_trip_us.map_or(0.0, |p| p.p50)
    }
}

/// The jitter section.
#[derive(Serialize, Debug)]
pub(super) struct Jitter {
    pub bare: Vec<BareLoop>,
    pub service: Vec<ServiceJitter>,
    pub period_us: f64,
    pub spin_us: u64,
}

/// The bare sleep-then-spin loop.
#[derive(Serialize, Debug)]
pub(super) struct BareLoop {
    pub pinned: bool,
    pub lateness_us: Percentiles,
    pub ticks: u64,
    pub late_over_half_period: u64,
    pub late_over_quarter_period: u64,
    pub overruns: u64,
}

/// The service's timer loop with device-sim, mocap and a viewer attached.
#[derive(Serialize, Debug)]
pub(super) struct ServiceJitter {
    pub pinned: bool,
    pub others_pinned_to_cpu0: bool,
    pub lateness_us: Option<ServicePercentiles>,
    pub ticks: Option<u64>,
    pub tick_rate_hz: Option<f64>,
    pub late_over_quarter_period: Option<u64>,
    pub overruns: Option<u64>,
    pub service_tick_us: Option<ServicePercentiles>,
    pub viewer_frames: u64,
    pub service_allocations_since_start: Option<u64>,
    pub service_pool_allocations_since_start: Option<u64>,
    pub realtime_messages: Option<Vec<String>>,
    pub ratio_p50_vs_bare: f64,
    pub ratio_p99_vs_bare: f64,
    pub ratio_p999_vs_bare: f64,
    pub ratio_max_vs_bare: f64,
}

/// Step cost against degrees of freedom and contacts.
#[derive(Serialize, Debug)]
pub(super) struct Scaling {
    pub dof: Vec<DofRow>,
    pub dof_exponent: f64,
    pub contacts: Vec<ContactRow>,
    pub contacts_exponent: f64,
    pub note: &'static str,
}

/// One synthetic tree.
#[derive(Serialize, Debug)]
pub(super) struct DofRow {
    pub dof: usize,
    pub branches: usize,
    pub time_us: Percentiles,
}

/// The default manikin with some contacts.
#[derive(Serialize, Debug)]
pub(super) struct ContactRow {
    pub contacts: usize,
    pub contacts_mean: f64,
    pub time_us: Percentiles,
    pub iterations_mean: f64,
}

/// Allocations and resident memory over the service's runs.
#[derive(Serialize, Debug)]
pub(super) struct Memory {
    pub runs: Vec<MemoryRun>,
    pub service_rss_max_growth_kb: f64,
    pub service_loop_allocations_total: f64,
    pub step_allocations_total: f64,
    pub note: &'static str,
}

/// One run of the service.
#[derive(Serialize, Debug)]
pub(super) struct MemoryRun {
    pub run: String,
    pub service_rss: Rss,
    /// Whether the loop's allocations came from its pool (`serve --no-alloc-pool`: not).
    pub pool: bool,
    /// Calls of the service's loop thread to the system allocator after start-up, iceoryx2's
    /// included (goal 0).
    pub allocations: Option<u64>,
    /// Allocations the loop's pool served (iceoryx2's per-sample blocks).
    pub pool_allocations: Option<u64>,
    pub pool_exhausted: Option<u64>,
    pub pool_high_water_bytes: Option<u64>,
    /// The service's tick (wake-up to the end of its work), µs.
    pub tick_us: Option<ServicePercentiles>,
}

impl MemoryRun {
    /// One run's row from the service's summary.
    pub fn of(run: String, service_rss: Rss, serve: &ServeSummary, pool: bool) -> MemoryRun {
        MemoryRun {
            run,
            pool,
            service_rss,
            allocations: serve.allocations_since_start,
            pool_allocations: serve.pool_allocations_since_start,
            pool_exhausted: serve.pool_exhausted,
            pool_high_water_bytes: serve.pool_high_water_bytes,
            tick_us: serve.step_time_us,
        }
    }
}

/// Resident memory of one process over a run, kB.
#[derive(Serialize, Clone, Copy, Debug)]
pub(super) struct Rss {
    pub samples: usize,
    pub first_kb: u64,
    pub last_kb: u64,
    pub max_kb: u64,
    pub growth_kb: f64,
    /// The largest shared memory mapped (its /dev/shm mappings' sizes) and resident (`RssShmem`,
    /// part of the resident set) over the samples, kB.
    pub shm_mapped_max_kb: u64,
    pub shm_resident_max_kb: u64,
}

/// One goal and how this run fares against it.
#[derive(Serialize, Debug)]
pub(super) struct Goal {
    pub goal: String,
    pub measured: f64,
    pub limit: f64,
    pub unit: &'static str,
    pub met: bool,
    /// measured / limit when missed, 1 when met.
    pub by: f64,
    pub note: String,
}

impl Goal {
    pub fn new(name: String, measured: f64, limit: f64, unit: &'static str, note: String) -> Goal {
        Goal {
            goal: name,
            measured,
            limit,
            unit,
            met: measured <= limit,
            by: if measured > limit {
                measured / limit.max(1e-12)
            } else {
                1.0
            },
            note,
        }
    }
}

/// What the benchmark reads from `manikin serve --summary` (a few of its keys).
#[derive(Deserialize, Default, Debug)]
#[serde(default)]
pub(super) struct ServeSummary {
    pub ticks: Option<u64>,
    pub tick_rate_hz: Option<f64>,
    pub late_ticks: Option<u64>,
    pub overruns: Option<u64>,
    pub step_time_us: Option<ServicePercentiles>,
    pub lateness_us: Option<ServicePercentiles>,
    pub allocations_since_start: Option<u64>,
    pub pool_allocations_since_start: Option<u64>,
    pub pool_exhausted: Option<u64>,
    pub pool_high_water_bytes: Option<u64>,
    pub realtime_messages: Option<Vec<String>>,
}

/// What the benchmark reads from `manikin device-sim --summary` (a few of its keys).
#[derive(Deserialize, Default, Debug)]
#[serde(default)]
pub(super) struct DeviceSummary {
    pub ticks: Option<u64>,
    pub replies_missed: Option<u64>,
    pub round_trip_us: Option<Percentiles>,
}

/// A process's JSON summary; every key missing when the file is missing or unreadable.
pub(super) fn read_summary<T: DeserializeOwned + Default>(path: &Path) -> T {
    std::fs::read_to_string(path)
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .unwrap_or_default()
}

/// The machine: CPUs, model, kernel and load average now.
pub(super) fn machine_summary() -> Machine {
    let kernel = std::fs::read_to_string("/proc/sys/kernel/osrelease")
        .map(|s| s.trim().to_string())
        .unwrap_or_default();
    let model = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| {
            t.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|s| s.trim().to_string())
        })
        .unwrap_or_default();
    let load = std::fs::read_to_string("/proc/loadavg")
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_default();
    Machine {
        cpus: cpu_count(),
        summary: format!(
            "{} CPUs, {}, Linux {}, load average {} at start",
            cpu_count(),
            model,
            kernel,
            load
        ),
        cpu_model: model,
        kernel,
        loadavg_at_start: load,
    }
}
