//! The bench's goals, each measured against its bound, and the MuJoCo step they compare with.

use super::bad_input;
use super::bridge::BridgeLatency;
use super::overload::OverloadRun;
use super::report::{self, Goal, Ipc, Jitter, Memory, StepCost};
use super::step::{StagePath, StepCase};

/// The goals of the report, each measured against its bound.
pub(super) fn goals_of(
    steps: &[StepCost],
    mujoco: Option<&MujocoStep>,
    ipc: &Ipc,
    jitter: &Jitter,
    overload_runs: &[OverloadRun],
    bridge: &BridgeLatency,
    memory: &Memory,
) -> Vec<Goal> {
    let (trips, services, bare) = (&ipc.round_trip, &jitter.service, &jitter.bare);
    let loop_allocs = memory.service_loop_allocations_total;
    let mut goals = step_goals(steps, mujoco);
    // The operator feels the absolute latency: every wake-up is judged against the raw poll
    // ping-pong of the same run (its own wake-up's raw floor is in the round-trip table).
    for t in trips {
        goals.push(Goal::new(
            format!("round trip − raw poll floor, p50, --wake {}", t.wake),
            t.minus_poll_floor_p50_us,
            5.0,
            "µs",
            format!(
                "p50 {:.1} µs against the raw poll {:.1} µs (same run)",
                t.p50(),
                t.p50() - t.minus_poll_floor_p50_us
            ),
        ));
        goals.push(Goal::new(
            format!("round trip p99 vs raw poll floor p99, --wake {}", t.wake),
            t.ratio_p99_vs_poll_floor_p99,
            2.0,
            "×",
            format!("p99 {:.1} µs", t.round_trip_us.map_or(0.0, |p| p.p99),),
        ));
        goals.push(Goal::new(
            format!("service CPU outside its steps, --wake {}", t.wake),
            t.service_cpu_share_outside_steps,
            0.25,
            "core",
            "process CPU time (/proc/PID/stat) minus 1000 ticks/s × tick p50".into(),
        ));
    }
    for (v, b) in services.iter().zip(bare) {
        goals.push(Goal::new(
            format!(
                "timer lateness p99 vs bare loop, {}",
                if v.pinned { "pinned" } else { "unpinned" }
            ),
            v.ratio_p99_vs_bare,
            1.2,
            "×",
            format!(
                "service p99 {:.1} µs, bare p99 {:.1} µs",
                v.lateness_us.map_or(0.0, |p| p.p99),
                b.lateness_us.p99
            ),
        ));
    }
    for r in overload_runs.iter().filter(|r| r.fifo_granted) {
        goals.push(Goal::new(
            "tick rate error under overload, SCHED_FIFO".into(),
            r.rate_error_pct.map_or(100.0, f64::abs),
            1.0,
            "%",
            format!(
                "{} busy processes, {:.1} Hz",
                r.busy_processes,
                r.tick_rate_hz.unwrap_or(0.0)
            ),
        ));
    }
    goals.push(Goal::new(
        "MocapFrame latency added by two zenoh bridges, p99".into(),
        bridge.added_p99_us,
        2000.0,
        "µs",
        format!(
            "bridged p99 {:.0} µs against the local {:.1} µs; a quarter of a 120 Hz frame period",
            bridge.bridged_us.p99, bridge.local_us.p99
        ),
    ));
    goals.push(Goal::new(
        "calls to the system allocator from the service loop after start-up".into(),
        loop_allocs,
        0.0,
        "",
        "sum over the service runs with the pool".into(),
    ));
    goals
}

/// MuJoCo's Euler step on the same manikin, with floor contacts and without, from
/// `benches/mujoco/step.py`'s JSON.
#[derive(Debug, Clone, PartialEq)]
pub(super) struct MujocoStep {
    /// Its p50 per step with contacts (µs).
    pub p50_us: f64,
    /// Its p50 per step with contacts disabled (µs), when the file has that case.
    pub free_p50_us: Option<f64>,
    /// MuJoCo's version, as the script read it (`?` when the file does not say).
    pub version: String,
    /// Where it came from, for the report.
    pub source: String,
}

impl MujocoStep {
    pub(super) fn read(path: &std::path::Path) -> anyhow::Result<MujocoStep> {
        let bad = |e: String| bad_input(format!("--mujoco {}: {e}", path.display()));
        let text = std::fs::read_to_string(path).map_err(|e| bad(e.to_string()))?;
        MujocoStep::parse(&text, path.display().to_string()).map_err(bad)
    }

    /// The JSON of `benches/mujoco/step.py`, parsed once: the Euler case with floor contacts
    /// (required), the one with contacts disabled (when there), MuJoCo's version.
    pub(super) fn parse(text: &str, source: String) -> Result<MujocoStep, String> {
        let v: serde_json::Value = serde_json::from_str(text)
            .map_err(|e| format!("not JSON at line {}, column {}: {e}", e.line(), e.column()))?;
        let version = v
            .get("mujoco_version")
            .and_then(|x| x.as_str())
            .unwrap_or("?")
            .to_string();
        Ok(MujocoStep {
            p50_us: euler_p50(&v, Contacts::On)?,
            free_p50_us: euler_p50(&v, Contacts::Disabled).ok(),
            version,
            source,
        })
    }
}

/// Which of step.py's Euler cases.
#[derive(Clone, Copy)]
enum Contacts {
    /// `"contacts": "on"`.
    On,
    /// `"contacts": "disabled (mjDSBL_CONTACT)"`.
    Disabled,
}

/// The p50 (µs) of the case with integrator `euler`, its contacts as `contacts` says, and no
/// widened pair gap.
fn euler_p50(v: &serde_json::Value, contacts: Contacts) -> Result<f64, String> {
    let cases = v
        .get("cases")
        .and_then(|c| c.as_array())
        .ok_or("no `cases` array (is it the output of benches/mujoco/step.py?)")?;
    let (matches, named): (fn(&str) -> bool, &str) = match contacts {
        Contacts::On => (|c| c == "on", "on"),
        Contacts::Disabled => (|c| c.starts_with("disabled"), "disabled"),
    };
    let case = cases
        .iter()
        .find(|c| {
            c.get("integrator").and_then(|x| x.as_str()) == Some("euler")
                && c.get("contacts")
                    .and_then(|x| x.as_str())
                    .is_some_and(matches)
                && c.get("pair_gap_m").and_then(|x| x.as_f64()) == Some(0.0)
        })
        .ok_or(format!(
            "no case with integrator \"euler\", contacts \"{named}\" and pair_gap_m 0"
        ))?;
    let p50 = case
        .pointer("/time_us_per_step/p50")
        .and_then(|x| x.as_f64())
        .ok_or("the Euler case has no time_us_per_step.p50")?;
    if !(p50.is_finite() && p50 > 0.0) {
        return Err(format!("the Euler case's p50 {p50} is not a positive time"));
    }
    Ok(p50)
}

/// Issue 19's goals from the step-cost rows of this run: instructions with 16 and 64 contacts
/// against the free step's, the stage's fixed cost with nothing near (time above the free step's,
/// p50), and the 16-contact step against MuJoCo's Euler step with floor contacts on the same model:
/// `mujoco`'s, measured in this sitting, or else the 32 µs (another sitting's).
fn step_goals(steps: &[report::StepCost], mujoco: Option<&MujocoStep>) -> Vec<Goal> {
    let row = |case: StepCase, path: StagePath| {
        steps
            .iter()
            .find(|r| r.case == case.label() && r.path == path.name())
    };
    let free = row(StepCase::Free, StagePath::Current);
    let free_ins = free.and_then(|r| r.instructions_per_step);
    let free_p50 = free.map_or(f64::NAN, |r| r.time_us.p50);
    let mut goals = Vec::new();
    for (n, limit) in [(16usize, 1.5), (64, 3.0)] {
        let now = row(StepCase::Contacts(n), StagePath::Current);
        let before = row(StepCase::Contacts(n), StagePath::Former);
        let ratio = |r: Option<&report::StepCost>| match (
            r.and_then(|r| r.instructions_per_step),
            free_ins,
        ) {
            (Some(a), Some(f)) if f > 0.0 => a / f,
            _ => f64::NAN,
        };
        // Without callgrind (or with --quick, which counts the free step only) there is nothing
        // to judge.
        if ratio(now).is_finite() {
            goals.push(Goal::new(
                format!("instructions per step, {n} contacts / free step"),
                ratio(now),
                limit,
                "×",
                format!(
                    "callgrind; the former stage in the same run: {:.2}×",
                    ratio(before)
                ),
            ));
        }
    }
    // Issue 33: three priority levels with their tank against the free step.
    let prio = row(StepCase::Priority, StagePath::Current).and_then(|r| r.instructions_per_step);
    if let (Some(p), Some(f)) = (prio, free_ins) {
        if f > 0.0 {
            goals.push(Goal::new(
                "instructions per step, three priority levels / free step".into(),
                p / f,
                2.0,
                "×",
                "callgrind; eq. 3 with its energy tank, no constraint stage".into(),
            ));
        }
    }
    let clear = |path| row(StepCase::Clear, path).map_or(f64::NAN, |r| r.time_us.p50 - free_p50);
    goals.push(Goal::new(
        "stage on, nothing near: p50 above the free step's".into(),
        clear(StagePath::Current),
        2.0,
        "µs",
        format!(
            "the former stage in the same run: {:.1} µs",
            clear(StagePath::Former)
        ),
    ));
    // Issue 36: half of MuJoCo's Euler step on the same model in the same sitting, with floor
    // contacts (our 16 against its own few) and without.
    let (limit, note) = match mujoco {
        Some(m) => (
            0.5 * m.p50_us,
            format!(
                "half of MuJoCo {}'s Euler step with floor contacts on the same manikin, this \
                 sitting: {:.1} µs ({})",
                m.version, m.p50_us, m.source
            ),
        ),
        None => (
            16.0,
            "half of MuJoCo 4.0.1's Euler step with floor contacts on the same model (32 µs, \
             another sitting's figure; --mujoco for this one's)"
                .into(),
        ),
    };
    goals.push(Goal::new(
        "step p50 with 16 contacts".into(),
        row(StepCase::Contacts(16), StagePath::Current).map_or(f64::NAN, |r| r.time_us.p50),
        limit,
        "µs",
        note,
    ));
    if let Some((m, free_mj)) = mujoco.and_then(|m| Some((m, m.free_p50_us?))) {
        goals.push(Goal::new(
            "free step p50".into(),
            free_p50,
            0.5 * free_mj,
            "µs",
            format!(
                "half of MuJoCo {}'s Euler step without contacts on the same manikin, this \
                 sitting: {free_mj:.1} µs",
                m.version
            ),
        ));
    }
    // Issue 36: the configuration users run, built as `serve --contacts` builds it.
    if let Some(live) = row(StepCase::Live, StagePath::Current) {
        goals.push(Goal::new(
            "step p50, the demo's live set-up (scene, joint limits, self-collision)".into(),
            live.time_us.p50,
            40.0,
            "µs",
            format!(
                "p99 {:.1} µs, {:.1} contacts on average; the free step {:.1} µs in the same run",
                live.time_us.p99, live.contacts_mean, free_p50
            ),
        ));
    }
    goals
}
