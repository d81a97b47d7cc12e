//! Fault campaign, overload (issue 16), with real processes: two busy processes per core beside
//! `serve` and a `device-sim` driver.
//!
//! - Without `--fifo`: whatever the machine gives the loop, its books balance on its own clock:
//!   every deadline is either a tick or a counted overrun (no catch-up burst: never more steps than
//!   ticks at 1 kHz), and the driver's watchdog zeroes the force whenever commands stop coming (a
//!   state whose command is 3 periods old renders zero). Every command is finite and within limits.
//! - With `--fifo 80`: the same, the loop runs SCHED_FIFO (the Diagnostics say so), and its tick
//!   rate is printed beside the first case's (the ±1 % figure belongs to `manikin bench`, where a
//!   machine's stall is a measurement, not a failure).

#![allow(clippy::unwrap_used)] // tests: a panic is a failure report

use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use crate::support::{command_wrong, diagnostics_until, serial, Instance, BOUND};
use client::Reader;
use shm_types::{DeviceState, Diagnostics, WrenchCommand};

/// How long the loaded run lasts, s.
const LOADED_S: f64 = 4.0;

/// Busy processes, killed on drop.
struct Load(Vec<Child>);

impl Load {
    fn start(n: usize) -> Load {
        Load(
            (0..n)
                .map(|_| {
                    Command::new("sh")
                        .args(["-c", "while :; do :; done"])
                        .stdout(Stdio::null())
                        .spawn()
                        .unwrap()
                })
                .collect(),
        )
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

#[derive(Default, Debug)]
struct Checked {
    commands: u64,
    states: u64,
    wrong: u64,
    stale_states: u64,
    first_wrong: Option<String>,
}

fn checker(domain: client::Domain, stop: Arc<AtomicBool>) -> std::thread::JoinHandle<Checked> {
    std::thread::spawn(move || {
        let mut commands = Reader::<WrenchCommand>::wrench_command(&domain).unwrap();
        let mut states = Reader::<DeviceState>::device_state(&domain).unwrap();
        let mut seen = Checked::default();
        let (mut last_c, mut last_s) = (0u64, 0u64);
        while !stop.load(Ordering::Relaxed) {
            if let Some(c) = commands.latest().unwrap().filter(|c| c.seq != last_c) {
                last_c = c.seq;
                seen.commands += 1;
                if let Some(w) = command_wrong(&c) {
                    seen.wrong += 1;
                    seen.first_wrong.get_or_insert(w);
                }
            }
            if let Some(s) = states.latest().unwrap().filter(|s| s.seq != last_s) {
                last_s = s.seq;
                seen.states += 1;
                if s.command_age_ns != u64::MAX && s.command_age_ns >= 3 * s.period_ns {
                    seen.stale_states += 1;
                    if s.applied_wrench.iter().any(|x| *x != 0.0) {
                        seen.wrong += 1;
                        seen.first_wrong
                            .get_or_insert(format!("stale command rendered: {s:?}"));
                    }
                }
            }
            std::thread::sleep(Duration::from_micros(100));
        }
        seen
    })
}

/// Runs serve (with `extra` flags) and a driver under two busy processes per core; returns the
/// tick rate over the loaded run on the service's clock.
fn loaded_run(test: &str, extra: &[&str]) -> (f64, Diagnostics) {
    let _g = serial();
    let inst = Instance::new(test, Duration::from_secs(120));
    let mut args = vec!["serve"];
    args.extend_from_slice(extra);
    let serve = inst.spawn("serve", &args);
    let mut diag = Reader::<Diagnostics>::diagnostics(&inst.domain()).unwrap();
    diagnostics_until(&mut diag, "the service running", BOUND, |_| true);
    let driver = inst.spawn("device-sim", &["device-sim"]);
    diagnostics_until(&mut diag, "the driver connected", BOUND, |d| {
        d.device_connected == 1
    });
    let stop = Arc::new(AtomicBool::new(false));
    let check = checker(inst.domain(), stop.clone());
    let cores = std::thread::available_parallelism().map_or(2, |n| n.get());
    let load = Load::start(2 * cores);
    let before = diagnostics_until(&mut diag, "diagnostics under load", BOUND, |_| true);
    std::thread::sleep(Duration::from_secs_f64(LOADED_S));
    let after = diagnostics_until(&mut diag, "diagnostics after the load", BOUND, |d| {
        d.seq > before.seq
    });
    drop(load);
    stop.store(true, Ordering::Relaxed);
    let seen = check.join().unwrap();
    drop(diag);
    let (status, _, err) = inst.stop(driver);
    assert!(status.success(), "device-sim failed: {err}");
    let (status, _, err) = inst.stop(serve);
    assert!(status.success(), "serve failed: {err}");

    let span_ns = after.timestamp_ns - before.timestamp_ns;
    let (ticks, overruns) = (after.ticks - before.ticks, after.overruns - before.overruns);
    let steps = after.step_index - before.step_index;
    let late = after.late_ticks - before.late_ticks;
    let rate = ticks as f64 / (span_ns as f64 * 1e-9);
    println!(
        "fault campaign overload {test}: {} busy processes for {LOADED_S} s; tick rate \
         {rate:.1} Hz, {ticks} ticks + {overruns} overruns over {:.3} s, {late} late, {steps} \
         steps; outputs checked {} ({} commands, {} states, {} of them with a stale command), \
         wrong outputs {}; realtime {}",
        2 * cores,
        span_ns as f64 * 1e-9,
        seen.commands + seen.states,
        seen.commands,
        seen.states,
        seen.stale_states,
        seen.wrong,
        after.realtime_scheduling
    );
    assert_eq!(seen.wrong, 0, "first wrong output: {:?}", seen.first_wrong);
    assert!(seen.commands > 100 && seen.states > 100, "{seen:?}");
    // Every 1 ms deadline between the two Diagnostics is a tick or a counted overrun: the
    // deadlines are a grid of the loop's clock, so they cover the span to within the one
    // deadline at each end and the lateness of the two Diagnostics' ticks.
    let deadlines = span_ns / 1_000_000;
    let lateness_ms = (after.lateness_us.max / 1000.0).ceil() as u64 + 2;
    assert!(
        (ticks + overruns).abs_diff(deadlines) <= lateness_ms,
        "{ticks} ticks + {overruns} overruns for {deadlines} deadlines (lateness max {} µs)",
        after.lateness_us.max
    );
    // No catch-up burst: at 1 kHz one step per tick, never more.
    assert!(
        steps <= ticks,
        "{steps} steps in {ticks} ticks: a catch-up burst"
    );
    (rate, after)
}

#[test]
fn under_overload_the_loop_counts_what_it_misses_and_the_watchdog_zeroes_the_force() {
    loaded_run("overload_cfs", &[]);
}

#[test]
fn under_overload_with_fifo_the_loop_runs_realtime() {
    let (rate, d) = loaded_run("overload_fifo", &["--fifo", "80"]);
    assert_eq!(
        d.realtime_scheduling, 1,
        "serve --fifo did not get SCHED_FIFO (run as root or with CAP_SYS_NICE)"
    );
    println!("with --fifo: {rate:.1} Hz");
}
