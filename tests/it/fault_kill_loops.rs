//! Fault campaign, kill loops (issue 16), with real processes: `serve`, a `device-sim` driver, a
//! looping `mocap` clip, a `watch`, a `view` and a `record`, and 20 rounds of SIGKILL at random
//! moments of one of them (the service every fourth round), each victim restarted. The file a
//! killed recorder leaves is read by `replay --mcap` before the next recorder replaces it: it is
//! replays, or is refused for what it is (recorded mid-session, killed before the configuration or
//! its first bytes reached it), never as corrupt and never with a panic.
//!
//! Checked all along by this test, reading every DeviceState and WrenchCommand (buffered readers:
//! a descheduled checker catches up on the samples' own seqs and timestamps, and a lost one
//! fails the test):
//! - every command is finite and within the device's limits;
//! - the driver's watchdog: a state whose command is 3 periods old or older renders zero force;
//! - after each kill of the service, the running driver and bridge are taken by the restarted
//!   service without being restarted themselves (a command of the new service's session reaches
//!   the driver, which renders it; the new service reports the mocap connected), and the force
//!   ramps in: its first command (seq 1, which the checker must have read) is at most 0.5 N and
//!   none of its commands in the 100 ms after it (their own timestamps) exceeds 10 N.
//!
//! At the end, once the last process of the domain has stopped, nothing of it is left in
//! /dev/shm or /tmp/iceoryx2, iceoryx2's per-domain management segment included.

#![allow(clippy::unwrap_used)] // tests: a panic is a failure report

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use crate::support::{command_wrong, diagnostics_until, serial, wait_for, Instance, BOUND};
use client::Reader;
use shm_types::{device_flags, topology, DeviceState, Diagnostics, WrenchCommand};

const ROUNDS: usize = 20;
const ENGAGE_WINDOW_NS: u64 = 100_000_000;
/// The force a restarted service may command in its first 100 ms: the ramp's σ(0.1 s) of the
/// spring and damper, here with the mocap clip pulling the restarted manikin from its standing
/// start to the clip's pose (measured 5.9 N; a still driver attaching 20 cm away stays under 5 N,
/// tests/it/haptic_engage.rs), and in its first command (σ(0) = 0).
const ENGAGE_MAX_N: f64 = 10.0;
const FIRST_COMMAND_MAX_N: f64 = 0.5;

/// What the checker saw, and per service session the largest force in its first 100 ms.
#[derive(Default, Debug)]
struct Checked {
    commands: u64,
    states: u64,
    wrong: u64,
    first_wrong: Option<String>,
    /// (service session, first command's timestamp, largest |f| within the engage window, |f|
    /// of its first command, seq of its first command read, seq of its last command read).
    sessions: Vec<(u64, u64, f64, f64, u64, u64)>,
    /// Commands and states of a session missing between two read (the reader's buffer
    /// overflowed: the checker was descheduled for over a second).
    command_gaps: u64,
    state_gaps: u64,
    /// The newest device state seen.
    last_state: Option<DeviceState>,
}

fn norm3(w: &[f64]) -> f64 {
    (w[0] * w[0] + w[1] * w[1] + w[2] * w[2]).sqrt()
}

/// Moves `last` (session, seq) on to a sample's: `None` for the sample already seen, else how
/// many seqs of the same session were skipped since the last one (0 for a new session).
fn next_seq(last: &mut (u64, u64), session: u64, seq: u64) -> Option<u64> {
    if (session, seq) == *last {
        return None;
    }
    let gap = if session == last.0 && seq > last.1 + 1 {
        seq - last.1 - 1
    } else {
        0
    };
    *last = (session, seq);
    Some(gap)
}

fn checker(
    domain: client::Domain,
    stop: Arc<AtomicBool>,
    seen: Arc<Mutex<Checked>>,
) -> std::thread::JoinHandle<()> {
    std::thread::spawn(move || {
        let mut commands = Reader::<WrenchCommand>::attach_buffered(
            &domain,
            topology::WRENCH_COMMAND,
            "kill-loops-command-checker",
            topology::RECORDER_BUFFER_SIZE,
        )
        .unwrap();
        let mut states = Reader::<DeviceState>::attach_buffered(
            &domain,
            topology::DEVICE_STATE,
            "kill-loops-state-checker",
            topology::RECORDER_BUFFER_SIZE,
        )
        .unwrap();
        let (mut last_c, mut last_s) = ((0u64, 0u64), (0u64, 0u64));
        // Drains both readers on each pass (every sample, oldest first), until `stop` and then
        // once more.
        let mut stopping = false;
        loop {
            let mut any = true;
            while any {
                any = false;
                if let Some(c) = commands.oldest().unwrap() {
                    any = true;
                    if let Some(gap) = next_seq(&mut last_c, c.session, c.seq) {
                        let mut s = seen.lock().unwrap();
                        s.command_gaps += gap;
                        s.commands += 1;
                        let f = norm3(&c.wrench[..3]);
                        if let Some(w) = command_wrong(&c) {
                            s.wrong += 1;
                            s.first_wrong.get_or_insert(w);
                        }
                        match s.sessions.last_mut() {
                            Some(l) if l.0 == c.session => {
                                if c.timestamp_ns < l.1 + ENGAGE_WINDOW_NS {
                                    l.2 = l.2.max(f);
                                }
                                l.5 = c.seq;
                            }
                            _ => s
                                .sessions
                                .push((c.session, c.timestamp_ns, f, f, c.seq, c.seq)),
                        }
                    }
                }
                if let Some(st) = states.oldest().unwrap() {
                    any = true;
                    if let Some(gap) = next_seq(&mut last_s, st.session, st.seq) {
                        let mut s = seen.lock().unwrap();
                        s.state_gaps += gap;
                        s.states += 1;
                        s.last_state = Some(st);
                        // The watchdog: a command 3 periods old or older is never rendered.
                        let stale =
                            st.command_age_ns != u64::MAX && st.command_age_ns >= 3 * st.period_ns;
                        let rendered = st.applied_wrench.iter().any(|x| *x != 0.0);
                        if stale && rendered {
                            s.wrong += 1;
                            s.first_wrong.get_or_insert(format!(
                            "state {} renders {:?} with a command {} ns old (period {} ns, flags {:#x})",
                            st.seq, st.applied_wrench, st.command_age_ns, st.period_ns, st.flags
                        ));
                        }
                    }
                }
            }
            if stopping {
                return;
            }
            stopping = stop.load(Ordering::Relaxed);
            std::thread::sleep(Duration::from_micros(100));
        }
    })
}

#[test]
fn twenty_rounds_of_sigkill_leave_no_wrong_command_and_nothing_behind() {
    let _g = serial();
    let inst = Instance::new("kill_loops", Duration::from_secs(300));
    let clip = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/mocapbank.bvh");
    let serve_args = ["serve", "--cleanup-interval-ms", "200"];
    let dir = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("kill_loops");
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let recording = dir.join("run.mcap").display().to_string();
    let mut serve = inst.spawn("serve", &serve_args);
    let domain = inst.domain();
    let mut diag = Reader::<Diagnostics>::diagnostics(&domain).unwrap();
    diagnostics_until(&mut diag, "the service running", BOUND, |_| true);
    let roles: [(&str, Vec<&str>); 5] = [
        ("device-sim", vec!["device-sim"]),
        ("mocap", vec!["mocap", clip, "--loop"]),
        ("watch", vec!["watch", "--interval-ms", "1000"]),
        ("view", vec!["view", "--bind", "127.0.0.1:0"]),
        ("record", vec!["record", "--out", &recording]),
    ];
    let mut killed_recordings = Vec::new();
    let mut procs: Vec<usize> = roles.iter().map(|(n, a)| inst.spawn(n, a)).collect();
    std::thread::sleep(Duration::from_secs(3));
    for (i, p) in procs.iter().enumerate() {
        if !inst.running(*p) {
            let (st, out, err) = inst.finish(*p, BOUND);
            panic!("{} ended: {st:?} {out} {err}", roles[i].0);
        }
    }
    diagnostics_until(&mut diag, "driver and bridge connected", BOUND, |d| {
        d.device_connected == 1 && d.mocap_connected == 1
    });
    let seen = Arc::new(Mutex::new(Checked::default()));
    let stop = Arc::new(AtomicBool::new(false));
    let check = checker(inst.domain(), stop.clone(), seen.clone());
    let mut rng = crate::support::Rng(0x5eed_0004);
    let mut service_kills = 0;
    for round in 0..ROUNDS {
        std::thread::sleep(Duration::from_millis(200 + rng.next() % 800));
        if round % 4 == 3 {
            // The service: killed and restarted under the running driver and bridge.
            service_kills += 1;
            let old_session = seen.lock().unwrap().sessions.last().map_or(0, |x| x.0);
            let killed_at_command_seq = seen
                .lock()
                .unwrap()
                .last_state
                .map_or(u64::MAX, |st| st.command_seq);
            inst.signal(serve, libc::SIGKILL);
            let _ = inst.finish(serve, BOUND);
            std::thread::sleep(Duration::from_millis(rng.next() % 300));
            serve = inst.spawn("serve", &serve_args);
            let d = diagnostics_until(&mut diag, "the restarted service", BOUND, |d| {
                d.device_connected == 1 && d.mocap_connected == 1 && d.session != old_session
            });
            let session = d.session;
            // A command of the new session reaches the readers that were attached all along
            // (this test's checker) ...
            wait_for("a command of the restarted service", BOUND, || {
                let s = seen.lock().unwrap();
                s.sessions.last().filter(|x| x.0 == session).map(|_| ())
            });
            // ... and the driver, which was not restarted, renders one: its states report a
            // command seq of the new session (they restart from 1) without the watchdog flag.
            wait_for(
                "the driver rendering the restarted service's commands",
                BOUND,
                || {
                    let s = seen.lock().unwrap();
                    s.last_state.filter(|st| {
                        st.command_seq > 0
                            && st.command_seq < killed_at_command_seq
                            && st.flags & device_flags::WATCHDOG_ZERO_FORCE == 0
                    })
                },
            );
        } else {
            let k = (rng.next() % roles.len() as u64) as usize;
            inst.signal(procs[k], libc::SIGKILL);
            let _ = inst.finish(procs[k], BOUND);
            if roles[k].0 == "record" {
                killed_recordings.push(replay_killed(&recording, &dir));
            }
            procs[k] = inst.spawn(roles[k].0, &roles[k].1);
            if k < 2 {
                diagnostics_until(&mut diag, "the restarted input connected", BOUND, |d| {
                    d.device_connected == 1 && d.mocap_connected == 1
                });
            }
        }
    }
    // A last window for the newest session's engage.
    std::thread::sleep(Duration::from_millis(300));
    stop.store(true, Ordering::Relaxed);
    check.join().unwrap();
    drop(diag);
    for p in procs.iter().chain([&serve]) {
        let _ = inst.stop(*p);
    }
    let seen = seen.lock().unwrap();
    let engage_max = seen
        .sessions
        .iter()
        .skip(1)
        .map(|s| s.2)
        .fold(0.0, f64::max);
    println!(
        "fault campaign kill_loops: faults tried {ROUNDS} SIGKILLs ({service_kills} of the \
         service), outputs checked {} ({} commands, {} device states), wrong outputs {}; {} \
         service sessions, largest force in the first 100 ms of a restarted one {engage_max:.2} N",
        seen.commands + seen.states,
        seen.commands,
        seen.states,
        seen.wrong,
        seen.sessions.len()
    );
    println!("killed recorders' files through replay --mcap: {killed_recordings:?}");
    for (code, err) in &killed_recordings {
        // Replayed, or refused clearly for what it is: started mid-session, killed before the
        // configuration reached it, or before it wrote its first bytes.
        let clear = [
            "recorded mid-session",
            "no service configuration",
            "not an MCAP file",
            "cannot read",
        ];
        assert!(
            *code == Some(0) || (*code == Some(2) && clear.iter().any(|c| err.contains(c))),
            "a killed recorder's file: exit {code:?}: {err}"
        );
        assert!(
            !err.contains("panicked") && !err.contains("corrupt"),
            "{err}"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
    assert_eq!(seen.wrong, 0, "first wrong output: {:?}", seen.first_wrong);
    // Every command and state of a session was read (none lost to a descheduled checker), and
    // each restarted service's from its first on: the engage checks below saw all of its window.
    assert_eq!(
        (seen.command_gaps, seen.state_gaps),
        (0, 0),
        "commands and states missed by the checker"
    );
    for s in seen.sessions.iter().skip(1) {
        assert_eq!(
            s.4, 1,
            "the first command read of service session {:#x} is its seq {}, not its first",
            s.0, s.4
        );
    }
    assert_eq!(
        seen.sessions.len(),
        service_kills + 1,
        "{:?}",
        seen.sessions
    );
    let first_max = seen
        .sessions
        .iter()
        .skip(1)
        .map(|s| s.3)
        .fold(0.0, f64::max);
    println!("largest first command of a restarted service: {first_max:.3} N");
    assert!(
        first_max <= FIRST_COMMAND_MAX_N,
        "a restarted service's first command is {first_max} N: the force must ramp in from zero"
    );
    assert!(
        engage_max <= ENGAGE_MAX_N,
        "a restarted service yanked the driver: {engage_max} N in its first 100 ms"
    );
    assert!(seen.commands > 1000 && seen.states > 1000);
    // Everything of the domain is gone, the management segment included.
    let left = client::domain::instance_files(&inst.prefix);
    assert!(left.is_empty(), "left behind: {left:?}");
}

/// `manikin replay --mcap` of the file a killed recorder left: its exit code and standard error.
fn replay_killed(recording: &str, dir: &std::path::Path) -> (Option<i32>, String) {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_manikin"))
        .args(["replay", "--mcap", recording, "--report"])
        .arg(dir.join("replay.json"))
        .output()
        .unwrap();
    (
        out.status.code(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}
