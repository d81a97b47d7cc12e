//! The C ABI from C and C++: `examples/c/driver.c` is compiled with the system's C compiler against
//! `libmanikin_capi.a` (built by cargo because the root package depends on `manikin-capi`: it lies
//! next to this test's executable, in `target/*/deps`) and run against a real `manikin serve` with
//! the scripted mocap holding the body, as a vendor's driver would run. Asserted from the driver's
//! log of every period and its summary:
//! - the commands it takes answer its own states: they carry its session and echo a seq it
//!   published (never a later one), in order;
//! - when `serve` is SIGKILLed (no safe-stop command), the last command is held for less than 3
//!   periods and then zero force is rendered, from the first period at which the command is 3
//!   periods old, until the end;
//! - a second C driver on the same instance is refused at attach with MANIKIN_STATUS_ERR_DEVICE_TAKEN
//!   and the sentence naming the cause.
//!
//! And `capi/include/manikin.hpp` (the C++ RAII wrapper) compiles with g++ `-fno-exceptions`
//! against `libmanikin_capi.so` and runs its checks (`examples/c/wrapper_check.cpp`).

#![allow(clippy::unwrap_used)] // tests: a panic is a failure report

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use crate::support::{diagnostics_until, serial, Instance, BOUND};
use client::Reader;
use shm_types::Diagnostics;

/// The driver's period (its config: `manikin_config_default`), ns, and its watchdog, periods.
const PERIOD_NS: u64 = 1_000_000;
const WATCHDOG_PERIODS: u64 = 3;
/// `ManikinCommandSource` values in the log.
const FRESH: u32 = 1;
const HELD: u32 = 2;
const WATCHDOG: u32 = 3;
/// The force of the last command before the kill must be at least this, N (so that the zeroing
/// is seen: the driver pushes 2 cm into the held arm, which takes several N).
const MIN_FORCE_BEFORE_KILL_N: f64 = 0.5;
/// serve's `--device-stale-ms`: a minute (see the test).
const DEVICE_STALE_MS: &str = "60000";

/// Where cargo put `libmanikin_capi.{a,so}`: the directory of this test's executable.
fn lib_dir() -> PathBuf {
    let exe = std::env::current_exe().unwrap();
    let dir = exe.parent().unwrap().to_path_buf();
    assert!(
        dir.join("libmanikin_capi.a").exists() && dir.join("libmanikin_capi.so").exists(),
        "libmanikin_capi.a and .so are not in {} (the root package depends on manikin-capi, so cargo builds them there)",
        dir.display()
    );
    dir
}

fn repo() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

/// A scratch directory for this test's binaries and logs, removed on drop.
struct Scratch(PathBuf);

impl Scratch {
    fn new(name: &str) -> Scratch {
        let d = std::env::temp_dir().join(format!("manikin-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        Scratch(d)
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// Runs a compiler command; fails the test with its output if it fails.
fn compile(cmd: &mut Command, what: &str) {
    let out = cmd
        .output()
        .unwrap_or_else(|e| panic!("{what}: cannot run the compiler ({e}): is it installed?"));
    assert!(
        out.status.success(),
        "{what} failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// A C driver process, SIGKILLed on drop if still running.
struct Driver(Option<Child>);

impl Driver {
    fn spawn(exe: &Path, prefix: &str, seconds: &str, log: Option<&Path>) -> Driver {
        let mut c = Command::new(exe);
        c.arg(prefix).arg(seconds);
        if let Some(l) = log {
            c.arg(l);
        }
        let child = c
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        Driver(Some(child))
    }

    /// SIGINT (the driver then detaches and prints its summary).
    fn interrupt(&self) {
        let pid = self.0.as_ref().unwrap().id();
        // SAFETY: signalling a child this test spawned and has not reaped.
        unsafe { libc::kill(pid as libc::pid_t, libc::SIGINT) };
    }

    /// Waits for the end (SIGKILL after `timeout`): status, stdout, stderr.
    fn finish(mut self, timeout: Duration) -> (std::process::ExitStatus, String, String) {
        let mut child = self.0.take().unwrap();
        let end = Instant::now() + timeout;
        while child.try_wait().unwrap().is_none() && Instant::now() < end {
            std::thread::sleep(Duration::from_millis(10));
        }
        let _ = child.kill();
        let out = child.wait_with_output().unwrap();
        (
            out.status,
            String::from_utf8_lossy(&out.stdout).into_owned(),
            String::from_utf8_lossy(&out.stderr).into_owned(),
        )
    }
}

impl Drop for Driver {
    fn drop(&mut self) {
        if let Some(mut c) = self.0.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// One period of the driver's log.
#[derive(Debug, Clone, Copy)]
struct Row {
    t_ns: u64,
    seq: u64,
    source: u32,
    device_seq: u64,
    own: bool,
    age_ns: u64,
    force_n: f64,
}

fn read_log(path: &Path) -> Vec<Row> {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    text.lines()
        .skip(1)
        // The last line may be half written while the driver runs.
        .filter(|l| l.split(',').count() == 10 && l.ends_with(|c: char| c.is_ascii_digit()))
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            let n = |i: usize| f[i].parse::<f64>().unwrap();
            Row {
                t_ns: f[0].parse().unwrap(),
                seq: f[1].parse().unwrap(),
                source: f[2].parse().unwrap(),
                device_seq: f[3].parse().unwrap(),
                own: f[4] == "1",
                age_ns: f[5].parse().unwrap(),
                force_n: (n(6).powi(2) + n(7).powi(2) + n(8).powi(2)).sqrt(),
            }
        })
        .collect()
}

#[test]
fn a_c_driver_is_answered_falls_to_zero_force_when_serve_dies_and_a_second_is_refused() {
    let _serial = serial();
    let libs = lib_dir();
    let scratch = Scratch::new("c-driver");
    let exe = scratch.0.join("driver");
    compile(
        Command::new("cc")
            .args([
                "-std=c11",
                "-Wall",
                "-Wextra",
                "-Werror",
                "-pedantic",
                "-O2",
            ])
            .arg("-I")
            .arg(repo().join("capi/include"))
            .arg(repo().join("examples/c/driver.c"))
            .arg(libs.join("libmanikin_capi.a"))
            .args(["-lm", "-lpthread", "-ldl", "-o"])
            .arg(&exe),
        "cc examples/c/driver.c",
    );

    let inst = Instance::new("cdriver", Duration::from_secs(120));
    // Staleness is not what this test is about: with the default 20 ms, a stall of the driver or
    // of the service shortly before the kill refuses a state, zeroes the force and re-engages
    // through the 0.5 s ramp, and the last command before the kill pushes less than
    // MIN_FORCE_BEFORE_KILL_N. A minute of staleness leaves the watchdog (the driver's own
    // clock) as the only thing that zeroes the force here.
    let serve = inst.spawn("serve", &["serve", "--device-stale-ms", DEVICE_STALE_MS]);
    let mut diag = Reader::<Diagnostics>::diagnostics(&inst.domain()).unwrap();
    diagnostics_until(&mut diag, "the service running", BOUND, |_| true);
    inst.spawn("mocap", &["mocap"]);
    let log = scratch.0.join("driver.csv");
    let driver = Driver::spawn(&exe, &inst.prefix, "0", Some(&log));

    // Until the push is established: fresh commands answering the driver, pushing back.
    crate::support::wait_for("the C driver's push to be answered", BOUND, || {
        let rows = read_log(&log);
        let pushed = rows
            .iter()
            .filter(|r| r.source == FRESH && r.own && r.force_n > MIN_FORCE_BEFORE_KILL_N)
            .count();
        (pushed > 500).then_some(())
    });

    // A second driver of the same instance is refused at attach, naming why.
    let (status, _, err) = Driver::spawn(&exe, &inst.prefix, "1", None).finish(BOUND);
    assert_eq!(status.code(), Some(2), "the second driver: {err}");
    assert!(
        err.contains("MANIKIN_STATUS_ERR_DEVICE_TAKEN") && err.contains("already publishes"),
        "the second driver's refusal: {err}"
    );

    // The service dies without its safe-stop command.
    inst.signal(serve, libc::SIGKILL);
    let killed_at = read_log(&log).len();
    crate::support::wait_for("zero force after the kill", BOUND, || {
        let rows = read_log(&log);
        (rows[killed_at..]
            .iter()
            .filter(|r| r.source == WATCHDOG)
            .count()
            > 200)
            .then_some(())
    });
    driver.interrupt();
    let (status, out, err) = driver.finish(BOUND);
    assert!(status.success(), "the driver: {status:?}\n{err}");
    let summary: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    let rows = read_log(&log);

    // Commands answer the driver's own states, echoing seqs it published, in order: once the
    // first answer came, every fresh command is one.
    let first = rows
        .iter()
        .position(|r| r.source == FRESH && r.own)
        .unwrap();
    let mut last_echo = 0;
    let mut own = 0;
    for w in rows[first - 1..].windows(2) {
        let (before, r) = (w[0], w[1]);
        if r.source != FRESH {
            continue;
        }
        assert!(
            r.own,
            "a fresh command does not answer the driver's session: {r:?}"
        );
        own += 1;
        assert!(
            r.device_seq <= before.seq && r.device_seq >= last_echo,
            "a command echoes seq {} after the driver published up to {} and echoes up to {last_echo}",
            r.device_seq,
            before.seq
        );
        last_echo = r.device_seq;
    }
    // (The wait above saw more than 500 of them pushing.)
    assert!(own > 500, "only {own} commands answered the driver");
    assert_eq!(summary["echoed"], own as u64, "{summary}");

    // After the last fresh command: held while younger than 3 periods, then zero force to the end.
    let f = rows.iter().rposition(|r| r.source == FRESH).unwrap();
    let last = rows[f];
    assert!(
        last.force_n > MIN_FORCE_BEFORE_KILL_N,
        "the last command before the kill pushed only {} N",
        last.force_n
    );
    let limit = WATCHDOG_PERIODS * PERIOD_NS;
    let mut zeroed = false;
    for r in &rows[f + 1..] {
        let age = r.t_ns - last.t_ns;
        assert_eq!(r.age_ns, age, "the command's age is on the driver's clock");
        if age < limit {
            assert!(
                r.source == HELD && r.force_n == last.force_n,
                "{age} ns after the last command: {r:?}"
            );
        } else {
            assert!(
                r.source == WATCHDOG && r.force_n == 0.0,
                "{age} ns after the last command (limit {limit}): {r:?}"
            );
            zeroed = true;
        }
    }
    assert!(zeroed, "no zero force after the kill");
    // (A service hiccup before the kill may have tripped it too: the rows above show this trip.)
    assert!(
        summary["watchdog_trips"].as_u64().unwrap() >= 1,
        "{summary}"
    );
    assert_eq!(summary["rejected"], 0, "{summary}");
}

#[test]
fn the_cpp_wrapper_compiles_without_exceptions_and_links_the_shared_library() {
    let _serial = serial();
    let libs = lib_dir();
    let scratch = Scratch::new("cpp-wrapper");
    let exe = scratch.0.join("wrapper_check");
    compile(
        Command::new("g++")
            .args([
                "-std=c++17",
                "-Wall",
                "-Wextra",
                "-Werror",
                "-pedantic",
                "-fno-exceptions",
            ])
            .arg("-I")
            .arg(repo().join("capi/include"))
            .arg(repo().join("examples/c/wrapper_check.cpp"))
            .arg("-L")
            .arg(&libs)
            .arg("-lmanikin_capi")
            .arg(format!("-Wl,-rpath,{}", libs.display()))
            .arg("-o")
            .arg(&exe),
        "g++ examples/c/wrapper_check.cpp",
    );
    let inst = Instance::new("cppwrap", Duration::from_secs(60));
    let out = Command::new(&exe).arg(&inst.prefix).output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "wrapper_check: {text}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        text.contains("second: MANIKIN_STATUS_ERR_DEVICE_TAKEN"),
        "{text}"
    );
    // The RAII link detached: the last process of the instance removed its files.
    assert_eq!(inst.leftover_files(), Vec::<String>::new());
}
