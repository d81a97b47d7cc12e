//! `manikin bench`: latency and jitter benchmarks on this machine, each figure measured next to its
//! floor in the same run and reported as a ratio as well as in microseconds. In one invocation:
//!
//! 1. step cost of the default manikin (5 control points, 0/16/64 contacts): p50, p99, max, LCP
//!    iterations, and instructions per step from callgrind when `valgrind` is installed;
//! 2. the raw iceoryx2 ping-pong floor between two processes (DeviceState/WrenchCommand payloads,
//!    busy-polling and waking on an event), then the device → service → device round trip in
//!    `--clock device` for each wake-up strategy, with the service's CPU share, and the same
//!    round trip through the C ABI (`manikin_capi`, what a C driver links) with `--wake block`;
//! 3. lateness of the 1 kHz loop: a bare sleep-then-spin loop doing nothing, then the service in
//!    `--clock timer` with device-sim, mocap and a 60 Hz viewer attached, unpinned and pinned;
//! 4. step cost against degrees of freedom and contacts, with the fitted exponent;
//! 5. allocations after start-up and the service's resident memory over each run;
//! 6. the haptic port's Z-width: free-air felt damping and the stiffest passive wall with 0, 1, 2
//!    and 5 ms of device delay, passivity controller off and on (in-process, deterministic);
//! 7. overload: the service and a driver beside two busy processes per core, under the default
//!    scheduler and with `--fifo 80` (rate, late ticks, overruns, the driver's watchdog trips).
//! 8. the latency a MocapFrame gains through two `manikin bridge --zenoh` (another host's mocap
//!    room, on loopback), beside the local path, on the same frames.
//!
//! `--soak SECONDS` runs only the soak instead (`soak`): every process of a session for SECONDS,
//! watched from outside.
//!
//! Writes `DIR/bench.json` and `DIR/bench.md`. The processes are this same binary; hidden `--role`
//! values are the helpers (the pong side of the ping-pong, and N steps for callgrind). Every run uses
//! its own instance prefix, and its files are removed at the end.

mod bridge;
mod capi;
mod goals;
mod ipc;
mod jitter;
mod markdown;
mod overload;
mod report;
mod soak;
mod step;
mod system;
mod zwidth;

use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{anyhow, Context};
use client::domain::remove_instance_files;
use hdrhistogram::Histogram;

use super::bad_input;
use crate::common::Children;

use goals::{goals_of, MujocoStep};
use ipc::{ping_pong, role_pong, round_trip};
use jitter::{bare_loop, service_jitter};
use markdown::{headline, markdown};
use overload::OverloadRun;
use report::{
    machine_summary, ContactRow, DofRow, Ipc, Jitter, Memory, MemoryRun, Percentiles, Report,
    Scaling, Stamp, StepCost,
};
use step::{
    case_controller, default_controller, have_valgrind, instructions_per_step, loglog_slope,
    role_steps, step_cost, synthetic_controller, time_steps, StagePath, StepCase,
};
use system::cpu_count;

/// Hidden helper roles (processes the benchmark starts).
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum Role {
    /// The pong side of the raw iceoryx2 ping-pong.
    Pong,
    /// Build the benchmark controller and run `--steps` steps (for callgrind).
    Steps,
}

/// How the ping-pong sides wait.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum PongMode {
    /// Busy-poll the subscriber; no event is sent.
    Poll,
    /// Busy-poll, but notify an event after each sample (as DeviceLink and the service do).
    PollNotify,
    /// Both sides block on an iceoryx2 event.
    Event,
    /// The pong side blocks on the event, the ping side busy-polls (as `serve --wake block`
    /// answering `device-sim --wait-reply poll`).
    EventPong,
}

impl PongMode {
    fn name(self) -> &'static str {
        match self {
            PongMode::Poll => "poll",
            PongMode::PollNotify => "poll-notify",
            PongMode::Event => "event",
            PongMode::EventPong => "event-pong",
        }
    }

    /// Whether the pong side blocks on the event.
    fn pong_blocks(self) -> bool {
        matches!(self, PongMode::Event | PongMode::EventPong)
    }
}

#[derive(clap::Args, Debug, Clone)]
pub struct Args {
    /// Shorten every run to a few seconds (a smoke test; the figures are not measurements).
    #[arg(long)]
    pub quick: bool,
    /// Folder of bench.json and bench.md.
    #[arg(long, value_name = "DIR", default_value = "manikin-report")]
    pub out: PathBuf,
    /// Root of the instance prefixes of the runs (each run appends its pid and a tag).
    #[arg(long, value_name = "NAME", default_value = "bench")]
    pub prefix: String,
    /// Seconds of ticks per jitter run (default: 60, or 2 with --quick).
    #[arg(long, value_name = "S")]
    pub jitter_s: Option<f64>,
    /// Run only the soak instead: serve, device-sim, looping mocap, watch, view and record for
    /// this many seconds; writes `soak.json` and `soak.md` (RSS of every process, allocations, late
    /// ticks, samples lost, the extremes of E).
    #[arg(long, value_name = "SECONDS")]
    pub soak: Option<f64>,
    /// With --soak: the device worn on the pelvis (`serve --device-mount pelvis`, `device-sim
    /// --worn pelvis --reach 0,0,0`) instead of grounded.
    #[arg(long, requires = "soak")]
    pub worn: bool,
    /// Skip the callgrind instruction counts even when valgrind is installed.
    #[arg(long)]
    pub no_callgrind: bool,
    /// MuJoCo's step on the same manikin measured in this sitting: the JSON of
    /// `python3 benches/mujoco/step.py --manikin target/release/manikin`. The 16-contact goal then
    /// compares with its Euler step with floor contacts instead of 32 µs, another sitting's figure.
    #[arg(long, value_name = "FILE")]
    pub mujoco: Option<PathBuf>,
    #[arg(long, hide = true, value_enum)]
    pub role: Option<Role>,
    #[arg(long, hide = true, value_enum, default_value_t = PongMode::Poll)]
    pub pong_mode: PongMode,
    #[arg(long, hide = true, default_value_t = 0)]
    pub steps: u64,
    #[arg(long, hide = true, default_value_t = 0)]
    pub contacts: usize,
    /// With `--role steps`: the constraint stage before the sparse rows (its former, dense path).
    #[arg(long, hide = true)]
    pub former: bool,
}

/// Durations and counts of one invocation.
#[derive(Clone, Copy, Debug)]
struct Plan {
    quick: bool,
    step_samples: usize,
    scaling_samples: usize,
    callgrind_steps: u64,
    floor_s: f64,
    round_trip_s: f64,
    jitter_s: f64,
    overload_s: f64,
    bridge_s: f64,
}

const SPIN_US: u64 = 50;
const PERIOD_NS: u64 = 1_000_000;
const PING: &str = "bench/ping";
const PONG: &str = "bench/pong";
/// `flags` of the ping that ends the pong process.
const STOP_FLAG: u32 = 0x8000_0000;

fn hist() -> anyhow::Result<Histogram<u64>> {
    Histogram::<u64>::new_with_bounds(1, 60_000_000_000, 3).map_err(|e| anyhow!("histogram: {e}"))
}

fn us(ns: u64) -> f64 {
    ns as f64 / 1000.0
}

fn ratio(a: f64, b: f64) -> f64 {
    if b > 0.0 && a.is_finite() {
        a / b
    } else {
        0.0
    }
}

fn progress(msg: &str) {
    eprintln!("manikin bench: {msg}");
}

// ---------------------------------------------------------------------------------------------
// Processes

/// The binary for valgrind to run (`/proc/self/exe` would name valgrind's own under it).
fn exe() -> anyhow::Result<PathBuf> {
    std::env::current_exe().context("finding the manikin binary to start the processes")
}

/// How long a child has to end after SIGINT before SIGKILL.
const SIGINT_GRACE: Duration = Duration::from_secs(5);

/// How long the children still running when their guard is dropped have to end after SIGINT.
const DROP_GRACE: Duration = Duration::from_secs(3);

/// A unique instance prefix for one run; its files are removed on drop.
struct Instance {
    prefix: String,
}

impl Instance {
    fn new(root: &str, tag: &str) -> Instance {
        let prefix = format!("{root}{}{tag}", std::process::id());
        remove_instance_files(&prefix);
        Instance { prefix }
    }
}

impl Drop for Instance {
    fn drop(&mut self) {
        remove_instance_files(&self.prefix);
    }
}

fn s(x: &str) -> String {
    x.to_string()
}

pub fn run(a: Args) -> anyhow::Result<()> {
    match a.role {
        Some(Role::Pong) => return role_pong(&a.prefix, a.pong_mode),
        Some(Role::Steps) => return role_steps(a.steps, a.contacts, a.former),
        None => {}
    }
    check_args(&a)?;
    let mujoco = match &a.mujoco {
        Some(path) => Some(MujocoStep::read(path)?),
        None => None,
    };
    if let Some(secs) = a.soak {
        return soak_only(&a, secs);
    }
    let plan = plan_of(&a);
    std::fs::create_dir_all(&a.out)
        .with_context(|| format!("creating the report folder {}", a.out.display()))?;
    let out = a.out.canonicalize().unwrap_or(a.out.clone());
    client::signal::install_termination_handler();
    let exe = exe()?;
    let work = out.join("bench-runs");
    std::fs::create_dir_all(&work).with_context(|| format!("creating {}", work.display()))?;
    let started = Instant::now();
    let command = format!(
        "manikin bench{}{} --out {}",
        if a.quick { " --quick" } else { "" },
        a.jitter_s
            .map_or(String::new(), |j| format!(" --jitter-s {j}")),
        a.out.display()
    );
    progress(&format!("{command}: writing to {}", out.display()));
    let valgrind = !a.no_callgrind && have_valgrind();
    let (steps, contact_scaling) = measure_steps(&plan, &exe, &work, valgrind)?;
    let mut memory_runs = Vec::new();
    let ipc = measure_ipc(&a.prefix, &plan, &work, &mut memory_runs)?;
    let jitter = measure_jitter(&a.prefix, &plan, &work, &mut memory_runs)?;
    let scaling = measure_scaling(&plan, contact_scaling)?;
    let memory = memory_of(memory_runs, &steps);
    progress("6/8 Z-width: free air and the stiffest passive wall, 0/1/2/5 ms, controller off/on");
    let zwidth = zwidth::zwidth(
        &crate::common::ManikinArgs::embedded(),
        if plan.quick { 5 } else { 8 },
    )?;
    let overload_runs = measure_overload(&a.prefix, &plan, &work)?;
    if client::signal::termination_requested() {
        anyhow::bail!("interrupted");
    }
    progress(&format!(
        "8/8 MocapFrame through two zenoh bridges beside the local path, {:.0} s",
        plan.bridge_s
    ));
    let bridge = bridge::bridge_latency(&a.prefix, &work, plan.bridge_s)?;
    let goals = goals_of(
        &steps,
        mujoco.as_ref(),
        &ipc,
        &jitter,
        &overload_runs,
        &bridge,
        &memory,
    );
    let report = Report {
        command,
        stamp: Stamp::now(),
        quick: plan.quick,
        machine: machine_summary(),
        elapsed_s: started.elapsed().as_secs_f64(),
        step: steps,
        ipc,
        jitter,
        scaling,
        memory,
        zwidth,
        overload: overload_runs,
        bridge,
        goals,
        valgrind,
    };
    write_report(&out, &report)?;
    progress(&format!("done in {:.0} s", started.elapsed().as_secs_f64()));
    println!("{}", out.display());
    Ok(())
}

/// The flags' values that no parser checks.
fn check_args(a: &Args) -> anyhow::Result<()> {
    if a.prefix.len() > 30 {
        return Err(bad_input(format!(
            "--prefix {:?} is longer than 30 characters (each run appends its pid and a tag)",
            a.prefix
        )));
    }
    shm_types::topology::check_prefix(&a.prefix)
        .map_err(|e| bad_input(format!("--prefix {:?}: {e}", a.prefix)))?;
    if let Some(j) = a.jitter_s {
        if !(j.is_finite() && j > 0.0) {
            return Err(bad_input(format!(
                "--jitter-s {j} must be a positive number of seconds"
            )));
        }
    }
    Ok(())
}

/// `bench --soak S` alone: every process of a session watched from outside.
fn soak_only(a: &Args, secs: f64) -> anyhow::Result<()> {
    if !(secs.is_finite() && secs > 0.0 && secs <= 86_400.0) {
        return Err(bad_input(format!(
            "--soak {secs} must be a number of seconds in (0, 86400]"
        )));
    }
    std::fs::create_dir_all(&a.out)
        .with_context(|| format!("creating the report folder {}", a.out.display()))?;
    let out = a.out.canonicalize().unwrap_or(a.out.clone());
    client::signal::install_termination_handler();
    let command = format!(
        "manikin bench --soak {secs}{} --out {}",
        if a.worn { " --worn" } else { "" },
        a.out.display()
    );
    soak::run_soak(&a.prefix, &out, secs, a.worn, command)
}

/// How long each measurement runs: `--quick` (CI) or the full run.
fn plan_of(a: &Args) -> Plan {
    if a.quick {
        Plan {
            quick: true,
            step_samples: 1_000,
            scaling_samples: 200,
            callgrind_steps: 20,
            floor_s: 1.0,
            round_trip_s: 1.5,
            jitter_s: a.jitter_s.unwrap_or(2.0),
            overload_s: 2.0,
            bridge_s: 1.0,
        }
    } else {
        Plan {
            quick: false,
            step_samples: 20_000,
            scaling_samples: 3_000,
            callgrind_steps: 500,
            floor_s: 10.0,
            round_trip_s: 15.0,
            jitter_s: a.jitter_s.unwrap_or(60.0),
            overload_s: 20.0,

            bridge_s: 10.0,
        }
    }
}

/// Section 1, the step's cost per case, with callgrind's instruction counts; returns the rows and the
/// contact rows for the scaling.
fn measure_steps(
    plan: &Plan,
    exe: &Path,
    work: &Path,
    valgrind: bool,
) -> anyhow::Result<(Vec<StepCost>, Vec<StepCost>)> {
    let mut steps = Vec::new();
    let mut contact_scaling = Vec::new();
    let cases = [
        (StepCase::Free, StagePath::Current),
        (StepCase::Clear, StagePath::Current),
        (StepCase::Clear, StagePath::Former),
        (StepCase::Contacts(16), StagePath::Current),
        (StepCase::Contacts(16), StagePath::Former),
        (StepCase::Contacts(64), StagePath::Current),
        (StepCase::Contacts(64), StagePath::Former),
        (StepCase::Priority, StagePath::Current),
        (StepCase::Live, StagePath::Current),
    ];
    for (case, path) in cases {
        progress(&format!(
            "1/8 step cost, {}, {} stage, {} steps",
            case.label(),
            path.name(),
            plan.step_samples
        ));
        let (mut c, margin) = case_controller(case, path)?;
        let st = time_steps(&mut c, plan.step_samples)?;
        let mut row = step_cost(case, path, margin, &st);
        let count = valgrind && (!plan.quick || case == StepCase::Free);
        if count {
            progress(&format!(
                "1/8 callgrind, {}, {} stage, {} steps",
                case.label(),
                path.name(),
                plan.callgrind_steps
            ));
            row.instructions_per_step = instructions_per_step(
                exe,
                work,
                plan.callgrind_steps,
                case.code(),
                path == StagePath::Former,
            );
        }
        if matches!(case, StepCase::Contacts(_)) && path == StagePath::Current {
            contact_scaling.push(row.clone());
        }
        steps.push(row);
        if client::signal::termination_requested() {
            anyhow::bail!("interrupted");
        }
    }
    Ok((steps, contact_scaling))
}

/// Section 2, the raw iceoryx2 floor, the device round trip per wake strategy, and the C driver's.
fn measure_ipc(
    prefix: &str,
    plan: &Plan,
    work: &Path,
    memory_runs: &mut Vec<MemoryRun>,
) -> anyhow::Result<Ipc> {
    progress(&format!(
        "2/8 raw iceoryx2 ping-pong, poll / poll-notify / event in turns, {:.0} s each",
        plan.floor_s
    ));
    let floors = ping_pong(prefix, work, plan.floor_s)?;
    let mut trips = Vec::new();
    for wake in ["block", "poll", "spin-window", "hybrid"] {
        if client::signal::termination_requested() {
            anyhow::bail!("interrupted");
        }
        progress(&format!(
            "2/8 device round trip, --wake {wake}, {:.0} s",
            plan.round_trip_s
        ));
        trips.push(round_trip(
            prefix,
            work,
            wake,
            plan.round_trip_s,
            &floors,
            memory_runs,
        )?);
    }

    progress(&format!(
        "2/8 C driver round trip (the C ABI), --wake block, {:.0} s",
        plan.round_trip_s
    ));
    let c_driver = capi::c_driver_round_trip(prefix, work, "block", plan.round_trip_s, &trips)?;
    Ok(Ipc {
        floor: floors,
        round_trip: trips,
        c_driver,
    })
}

/// Section 3, the bare 1 kHz loop and the service's timer lateness, unpinned and pinned.
fn measure_jitter(
    prefix: &str,
    plan: &Plan,
    work: &Path,
    memory_runs: &mut Vec<MemoryRun>,
) -> anyhow::Result<Jitter> {
    let mut bare = Vec::new();
    let mut services = Vec::new();
    for pinned in [false, true] {
        if client::signal::termination_requested() {
            anyhow::bail!("interrupted");
        }
        let tag = if pinned { "pinned" } else { "unpinned" };
        progress(&format!(
            "3/8 bare 1 kHz loop, {tag}, {:.0} s",
            plan.jitter_s
        ));
        let cpu = (pinned && cpu_count() >= 2).then_some(1);
        let b = bare_loop(plan.jitter_s, cpu)?;
        progress(&format!(
            "3/8 service --clock timer with device-sim, mocap and a 60 Hz viewer, {tag}, {:.0} s",
            plan.jitter_s
        ));
        let v = service_jitter(prefix, work, pinned, true, plan.jitter_s, &b, memory_runs)?;
        if !pinned {
            // The same run without the loop's allocation pool: issue 20's "before", whose
            // iceoryx2 blocks come from the system allocator (its tick percentiles and calls go
            // to the memory table; its lateness is not one of the jitter rows).
            progress(&format!(
                "3/8 the same, unpinned, serve --no-alloc-pool, {:.0} s",
                plan.jitter_s
            ));
            service_jitter(prefix, work, false, false, plan.jitter_s, &b, memory_runs)?;
        }
        bare.push(b);
        services.push(v);
    }
    Ok(Jitter {
        bare,
        service: services,
        period_us: PERIOD_NS as f64 / 1000.0,
        spin_us: SPIN_US,
    })
}

/// Section 4, the step's cost against the degrees of freedom and the contacts.
fn measure_scaling(plan: &Plan, mut contact_scaling: Vec<StepCost>) -> anyhow::Result<Scaling> {
    let mut dof_rows = Vec::new();
    let mut dof_points = Vec::new();
    for (branches, depth) in [(2usize, 3usize), (3, 3), (4, 4), (5, 5), (5, 7), (6, 8)] {
        let mut c = synthetic_controller(branches, depth)?;
        let dof = c.model().nv;
        progress(&format!(
            "4/8 scaling, {dof} dof, {} steps",
            plan.scaling_samples
        ));
        let st = time_steps(&mut c, plan.scaling_samples)?;
        let p50 = us(st.time.value_at_quantile(0.5));
        dof_points.push((dof as f64, p50));
        dof_rows.push(DofRow {
            dof,
            branches,
            time_us: Percentiles::of(&st.time),
        });
    }
    for contacts in [8usize, 32] {
        progress(&format!(
            "4/8 scaling, {contacts} contacts, {} steps",
            plan.scaling_samples.max(1000)
        ));
        let (mut c, margin) = default_controller(contacts)?;
        let st = time_steps(&mut c, plan.scaling_samples.max(1000))?;
        contact_scaling.push(step_cost(
            StepCase::Contacts(contacts),
            StagePath::Current,
            margin,
            &st,
        ));
    }
    contact_scaling.sort_by_key(|r| r.contacts);
    let contact_points: Vec<(f64, f64)> = contact_scaling
        .iter()
        .map(|r| (r.contacts_mean, r.time_us.p50))
        .collect();
    Ok(Scaling {
        dof: dof_rows,
        dof_exponent: loglog_slope(&dof_points),
        contacts: contact_scaling
            .iter()
            .map(|r| ContactRow {
                contacts: r.contacts,
                contacts_mean: r.contacts_mean,
                time_us: r.time_us,
                iterations_mean: r.iterations_mean,
            })
            .collect(),
        contacts_exponent: loglog_slope(&contact_points),
        note: "dof: synthetic trees (floating root + chains of revolute joints, 5 control points, no contacts); contacts: the default manikin, exponent fitted on the contacts found",
    })
}

/// Section 5, memory and allocations over the service runs and the step cases.
fn memory_of(memory_runs: Vec<MemoryRun>, steps: &[StepCost]) -> Memory {
    let max_growth = memory_runs
        .iter()
        .map(|r| r.service_rss.growth_kb)
        .fold(0.0, f64::max);
    let loop_allocs: f64 = memory_runs
        .iter()
        .filter(|r| r.pool)
        .map(|r| r.allocations.unwrap_or(0) as f64)
        .sum();
    let step_allocs: f64 = steps.iter().map(|s| s.allocations as f64).sum();
    Memory {
        runs: memory_runs,
        service_rss_max_growth_kb: max_growth,
        service_loop_allocations_total: loop_allocs,
        step_allocations_total: step_allocs,
        note: "loop allocations: calls of the service's loop thread to the system allocator after start-up (allocations, reallocations, frees; iceoryx2's included), summed over the runs with the pool; pool allocations: those its fixed pool served instead. RSS sampled from /proc/PID/statm.",
    }
}

/// Section 7, the loop beside busy processes, without and with SCHED_FIFO.
fn measure_overload(prefix: &str, plan: &Plan, work: &Path) -> anyhow::Result<Vec<OverloadRun>> {
    let mut overload_runs = Vec::new();
    for fifo in [false, true] {
        if client::signal::termination_requested() {
            anyhow::bail!("interrupted");
        }
        overload_runs.push(overload::overload(prefix, work, plan.overload_s, fifo)?);
    }
    Ok(overload_runs)
}

/// `bench.json` and `bench.md` into `out`.
fn write_report(out: &Path, report: &Report) -> anyhow::Result<()> {
    std::fs::write(
        out.join("bench.json"),
        serde_json::to_string_pretty(report)?,
    )
    .with_context(|| format!("writing {}", out.join("bench.json").display()))?;
    std::fs::write(out.join("bench.md"), markdown(report))
        .with_context(|| format!("writing {}", out.join("bench.md").display()))?;
    std::fs::write(out.join("headline.md"), headline(report))
        .with_context(|| format!("writing {}", out.join("headline.md").display()))?;
    let _ = std::io::stderr().flush();
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::goals::MujocoStep;

    #[test]
    fn mujoco_json_gives_the_euler_floor_contact_p50() {
        let case = |integrator: &str, contacts: &str, gap: f64, p50: f64| {
            format!(
                r#"{{"integrator": "{integrator}", "contacts": "{contacts}", "pair_gap_m": {gap},
                    "time_us_per_step": {{"p50": {p50}, "p90": 1.0}}}}"#
            )
        };
        let doc = format!(
            r#"{{"mujoco_version": "4.0.1", "cases": [{}, {}, {}, {}, {}]}}"#,
            case("euler", "off", 0.0, 30.5),
            case("euler", "disabled (mjDSBL_CONTACT)", 0.0, 28.25),
            case("rk4", "on", 0.0, 159.0),
            case("euler", "on", 0.05, 46.6),
            case("euler", "on", 0.0, 42.45)
        );
        let parse = |t: &str| MujocoStep::parse(t, "test".into());
        let m = parse(&doc).unwrap();
        assert_eq!((m.p50_us, m.free_p50_us), (42.45, Some(28.25)));
        assert_eq!(m.version, "4.0.1");
        // Without the contacts-disabled case (`step.py --no-free`) or a version: still read.
        let only_on = format!(r#"{{"cases": [{}]}}"#, case("euler", "on", 0.0, 42.45));
        let m = parse(&only_on).unwrap();
        assert_eq!((m.free_p50_us, m.version.as_str()), (None, "?"));
        // What is wrong, said.
        let err = |t: &str| parse(t).unwrap_err();
        assert!(err("{\"cases\": [").contains("not JSON at line 1"));
        assert!(err("{}").contains("no `cases` array"));
        let no_euler = format!(r#"{{"cases": [{}]}}"#, case("rk4", "on", 0.0, 1.0));
        assert!(err(&no_euler).contains("no case with integrator"));
        let negative = format!(r#"{{"cases": [{}]}}"#, case("euler", "on", 0.0, -1.0));
        assert!(err(&negative).contains("not a positive time"));
    }
}
