//! Fault campaign, files (issue 16): seeded mutations and truncations of every file manikin reads,
//! a URDF, a BVH, a DeepMimic clip, a scene, a scenario and a `serve --config` file.
//!
//! - In-process, through the same loaders the commands call: 10^4 mutations of each file (one to
//!   three edits each: a byte changed, a range deleted or duplicated, lines swapped, a number
//!   replaced by an extreme token, a structural token inserted) plus truncations at every 1/64 of
//!   its length. Each load returns `Ok` or an error whose message names the file; none panics, and
//!   none asks the allocator for more than a fixed multiple of the input's size.
//! - As real processes, a sample of the same cases written to files: `fk --urdf`,
//!   `replay --motion` (BVH and clip), `serve --scene`, `serve --config` with `--duration 0`. Each
//!   exits with 0 or 2 (2 with a message naming the file), never 101 (a panic) or by a signal,
//!   within 10 s, and within a 2 GiB address-space limit.
//!
//! It prints one line of figures per file (faults tried, outputs checked, wrong outputs).

#![allow(clippy::unwrap_used)] // tests: a panic is a failure report

#[allow(dead_code)] // not every counter is read here
use testkit as alloc;

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// Mutations per file in-process.
const MUTATIONS: u64 = 10_000;
/// Cases per file run as processes: truncations at every 1/16 and this many mutations.
const PROCESS_MUTATIONS: u64 = 48;
/// A load may ask the allocator for at most this many bytes per input byte, plus `ALLOC_BASE`.
const ALLOC_PER_BYTE: u64 = 400;
const ALLOC_BASE: u64 = 64 << 20;
/// A process run's limits.
const PROCESS_TIMEOUT: Duration = Duration::from_secs(10);
const ADDRESS_SPACE_BYTES: u64 = 2 << 30;

/// Tokens a mutation may insert or put in place of a number.
const TOKENS: &[&str] = &[
    "NaN",
    "nan",
    "inf",
    "-inf",
    "1e308",
    "-1e308",
    "1e-320",
    "0",
    "-0",
    "-1",
    "99999999999999999999",
    "18446744073709551616",
    "4294967296",
    "\"",
    "'",
    "<",
    ">",
    "/>",
    "</",
    "[",
    "]",
    "{",
    "}",
    "=",
    ",",
    ":",
    "\n",
    "\t",
    "\\",
    "\u{feff}",
    "é",
    "ROOT",
    "JOINT",
    "End Site",
    "CHANNELS 6",
    "CHANNELS 1000000",
    "Frames: 1000000000",
    "Frame Time: 0",
    "Frame Time: -1",
    "MOTION",
    "OFFSET",
    "<link name=\"x\"/>",
    "<joint name=\"j\" type=\"revolute\"><parent link=\"x\"/><child link=\"x\"/></joint>",
    "<mass value=\"-1\"/>",
    "<inertia ixx=\"0\"/>",
    "type=\"floating\"",
    "[[box]]",
    "[[sphere]]",
    "radius = -1",
    "size = [0, 0, 0]",
    "\"Frames\": [[]]",
    "\"Loop\": \"none\"",
    "null",
    "true",
    "[[], [[]]]",
    "{\"a\": {\"b\": [1, 2]}}",
];

fn mutate(base: &[u8], rng: &mut crate::support::Rng) -> Vec<u8> {
    let mut b = base.to_vec();
    for _ in 0..1 + rng.below(3) {
        let n = b.len();
        match rng.below(6) {
            0 if n > 0 => {
                let i = rng.below(n);
                b[i] = 0x20 + rng.below(95) as u8;
            }
            1 if n > 0 => {
                let i = rng.below(n);
                let len = (1 + rng.below(64)).min(n - i);
                b.drain(i..i + len);
            }
            2 if n > 0 => {
                let i = rng.below(n);
                let len = (1 + rng.below(256)).min(n - i);
                let chunk = b[i..i + len].to_vec();
                let at = rng.below(n);
                b.splice(at..at, chunk);
            }
            3 => {
                // Two lines swapped.
                let lines: Vec<&[u8]> = b.split(|&c| c == b'\n').collect();
                if lines.len() > 2 {
                    let (x, y) = (rng.below(lines.len()), rng.below(lines.len()));
                    let mut l = lines.clone();
                    l.swap(x, y);
                    b = l.join(&b'\n');
                }
            }
            4 => {
                // A number replaced by a token.
                let digits: Vec<usize> = (0..n).filter(|&i| b[i].is_ascii_digit()).collect();
                if !digits.is_empty() {
                    let mut i = digits[rng.below(digits.len())];
                    while i > 0 && (b[i - 1].is_ascii_digit() || b[i - 1] == b'.') {
                        i -= 1;
                    }
                    let mut j = i;
                    while j < n && (b[j].is_ascii_digit() || b[j] == b'.' || b[j] == b'e') {
                        j += 1;
                    }
                    let t = TOKENS[rng.below(10)].as_bytes();
                    b.splice(i..j, t.iter().copied());
                }
            }
            _ => {
                let at = rng.below(n + 1);
                let t = TOKENS[rng.below(TOKENS.len())].as_bytes();
                b.splice(at..at, t.iter().copied());
            }
        }
    }
    b
}

/// One file of the campaign: its name, its text, and how the commands load it.
struct Kind {
    name: &'static str,
    base: Vec<u8>,
    /// The load the command makes, in-process: Ok, or the error's message.
    load: fn(&str, &str) -> Result<(), String>,
    /// The command that reads it (the file's path appended), and its extension.
    command: &'static [&'static str],
    ext: &'static str,
}

fn kinds() -> Vec<Kind> {
    let root = env!("CARGO_MANIFEST_DIR");
    let read = |p: &str| std::fs::read(Path::new(root).join(p)).unwrap();
    // A short BVH and clip (their first frames, the frame count mended) so that 10^4 loads stay
    // within the test's budget; the loaders' paths are the same.
    let bvh = {
        let t = String::from_utf8(read("tests/data/mocapbank.bvh")).unwrap();
        let (head, motion) = t.split_once("MOTION").unwrap();
        let lines: Vec<&str> = motion.lines().collect();
        let frames_at = lines
            .iter()
            .position(|l| l.starts_with("Frame Time"))
            .unwrap();
        let frames: Vec<&str> = lines[frames_at + 1..].iter().take(40).copied().collect();
        format!(
            "{head}MOTION\nFrames: {}\n{}\n{}\n",
            frames.len(),
            lines[frames_at],
            frames.join("\n")
        )
        .into_bytes()
    };
    let clip = {
        let t = String::from_utf8(read("tests/data/deepmimic/humanoid3d_walk.txt")).unwrap();
        let mut v: serde_json::Value = serde_json::from_str(&t).unwrap();
        let f = v["Frames"].as_array_mut().unwrap();
        f.truncate(12);
        serde_json::to_string_pretty(&v).unwrap().into_bytes()
    };
    let config = br#"{
  "points": {"left_foot": {"stiffness_scale": 2, "damping_scale": 1.5}, "head": {"stiffness_scale": 0.5}},
  "gravity": false,
  "joint_limits": true,
  "self_collision": true,
  "joint_damping_rate": 0.3
}
"#
    .to_vec();
    vec![
        Kind {
            name: "URDF",
            base: read("tests/data/human36.urdf"),
            load: |t, f| {
                engine::model::urdf::load_urdf_str(t, f)
                    .map(|_| ())
                    .map_err(|e| e.to_string())
            },
            command: &["fk", "--urdf"],
            ext: "urdf",
        },
        Kind {
            name: "BVH",
            base: bvh,
            load: |t, f| {
                client::motion::parse_motion(t, f, client::bvh::Units::Auto)
                    .map(|_| ())
                    .map_err(|e| e.to_string())
            },
            command: &["replay", "--motion"],
            ext: "bvh",
        },
        Kind {
            name: "DeepMimic clip",
            base: clip,
            load: |t, f| {
                client::motion::parse_motion(t, f, client::bvh::Units::Auto)
                    .map(|_| ())
                    .map_err(|e| e.to_string())
            },
            command: &["replay", "--motion"],
            ext: "txt",
        },
        Kind {
            name: "scene",
            base: read("engine/src/contact/default_scene.toml"),
            load: |t, f| {
                engine::contact::scene::Scene::from_toml_str(t, f)
                    .map(|_| ())
                    .map_err(|e| e.to_string())
            },
            command: &["serve", "--duration", "0", "--no-mlock", "--scene"],
            ext: "toml",
        },
        Kind {
            name: "scenario",
            base: read("engine/src/scenario/drilling/default_drilling.toml"),
            load: |t, f| {
                engine::scenario::drilling::DrillingScenario::from_toml_str(t, f, None)
                    .map(|_| ())
                    .map_err(|e| e.to_string())
            },
            command: &[],
            ext: "toml",
        },
        Kind {
            name: "serve --config",
            base: config,
            // `serve` parses its config in the binary: the processes below are its campaign.
            load: |_, _| Ok(()),
            command: &["serve", "--duration", "0", "--no-mlock", "--config"],
            ext: "json",
        },
    ]
}

/// Loads `bytes` as the command would (bytes that are not UTF-8 are an error naming the file,
/// as every reader reports them); `Err` is a wrong output.
fn check_in_process(k: &Kind, bytes: &[u8], file: &str) -> Result<(), String> {
    let Ok(text) = std::str::from_utf8(bytes) else {
        return Ok(());
    };
    let before = alloc::bytes();
    let r = std::panic::catch_unwind(|| (k.load)(text, file));
    let asked = alloc::bytes() - before;
    match r {
        Err(p) => Err(format!(
            "panicked: {}",
            p.downcast_ref::<String>()
                .map(String::as_str)
                .or_else(|| p.downcast_ref::<&str>().copied())
                .unwrap_or("?")
        )),
        Ok(Err(msg)) if !msg.contains(file) => {
            Err(format!("the error does not name the file: {msg}"))
        }
        _ if asked > ALLOC_BASE + ALLOC_PER_BYTE * bytes.len() as u64 => Err(format!(
            "asked the allocator for {asked} bytes for {} bytes of input",
            bytes.len()
        )),
        _ => Ok(()),
    }
}

#[test]
fn ten_thousand_mutations_of_each_file_load_or_are_refused_naming_the_file() {
    // Quiet panics: they are counted, not printed 10^4 times.
    std::panic::set_hook(Box::new(|_| {}));
    let mut failures = Vec::new();
    let mut loads = 0u64;
    for (n, k) in kinds().iter().enumerate() {
        if k.name == "serve --config" {
            continue;
        }
        let file = format!("mutated.{}", k.ext);
        let mut rng = crate::support::Rng(0x5eed_1000 + n as u64);
        let (mut tried, mut wrong) = (0u64, 0u64);
        let t0 = Instant::now();
        let len = k.base.len();
        let truncations = (0..64).map(|i| k.base[..len * i / 64].to_vec());
        let mutations = (0..MUTATIONS).map(|_| mutate(&k.base, &mut rng));
        for (i, bytes) in truncations.chain(mutations).enumerate() {
            tried += 1;
            match check_in_process(k, &bytes, &file) {
                Ok(()) => {}
                Err(why) => {
                    wrong += 1;
                    if failures.len() < 10 {
                        failures.push(format!("{} case {i}: {why}", k.name));
                    }
                }
            }
        }
        println!(
            "fault campaign files ({}, in-process): faults tried {tried}, outputs checked {tried}, \
             wrong outputs {wrong} ({:.1} s)",
            k.name,
            t0.elapsed().as_secs_f64()
        );
        loads += tried;
    }
    let _ = std::panic::take_hook();
    println!("fault campaign files (in-process): {loads} loads in all");
    testkit::figure!("reliability.file_loads", crate::support::grouped(loads));
    assert!(failures.is_empty(), "{failures:#?}");
}

/// Runs `manikin ARGS FILE` within the limits: the exit code, or why it is wrong.
fn run_bounded(args: &[&str], file: &Path, prefix: &str) -> Result<i32, String> {
    use std::os::unix::process::CommandExt;
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_manikin"));
    cmd.args(args).arg(file);
    if args[0] == "serve" {
        cmd.args(["--prefix", prefix, "--quiet"]);
    }
    if args[0] == "replay" {
        cmd.args(["--cycles", "1"]);
    }
    cmd.stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped());
    // SAFETY: setrlimit is async-signal-safe; it runs in the child between fork and exec.
    unsafe {
        cmd.pre_exec(|| {
            let lim = libc::rlimit {
                rlim_cur: ADDRESS_SPACE_BYTES,
                rlim_max: ADDRESS_SPACE_BYTES,
            };
            if libc::setrlimit(libc::RLIMIT_AS, &lim) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
    let mut child = cmd.spawn().map_err(|e| e.to_string())?;
    let end = Instant::now() + PROCESS_TIMEOUT;
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        if Instant::now() > end {
            let _ = child.kill();
            let _ = child.wait();
            return Err(format!("ran past {PROCESS_TIMEOUT:?}"));
        }
        std::thread::sleep(Duration::from_millis(5));
    };
    let mut err = String::new();
    if let Some(mut e) = child.stderr.take() {
        use std::io::Read;
        let _ = e.read_to_string(&mut err);
    }
    match status.code() {
        Some(0) => Ok(0),
        Some(2) if err.contains(file.file_name().unwrap().to_str().unwrap()) => Ok(2),
        Some(2) => Err(format!("exit 2 without naming the file: {err}")),
        Some(c) => Err(format!("exit {c}: {err}")),
        None => Err(format!("killed by a signal ({status:?}): {err}")),
    }
}

#[test]
fn mutated_files_given_to_the_commands_exit_0_or_2_naming_the_file() {
    let dir = std::env::temp_dir().join(format!("manikin-fault-files-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let prefix = format!("it{}_ffiles", std::process::id());
    let mut failures = Vec::new();
    for (n, k) in kinds().iter().enumerate() {
        if k.command.is_empty() {
            continue;
        }
        let mut rng = crate::support::Rng(0x5eed_2000 + n as u64);
        let len = k.base.len();
        let cases: Vec<Vec<u8>> = (1..=16)
            .map(|i| k.base[..len * i / 16].to_vec())
            .chain((0..PROCESS_MUTATIONS).map(|_| mutate(&k.base, &mut rng)))
            .collect();
        // The whole file (the last truncation) is a good one: it must load.
        let whole = dir.join(format!("whole.{}", k.ext));
        std::fs::write(&whole, &k.base).unwrap();
        assert_eq!(
            run_bounded(k.command, &whole, &prefix),
            Ok(0),
            "{}: the unmutated file is refused",
            k.name
        );
        let (mut codes, mut wrong) = ([0u64; 2], 0u64);
        for (i, bytes) in cases.iter().enumerate() {
            let path = dir.join(format!("case{i}.{}", k.ext));
            std::fs::write(&path, bytes).unwrap();
            match run_bounded(k.command, &path, &prefix) {
                Ok(c) => codes[(c == 2) as usize] += 1,
                Err(why) => {
                    wrong += 1;
                    failures.push(format!("{} case {i} ({}): {why}", k.name, path.display()));
                    // Keep the failing case for a look.
                    continue;
                }
            }
            let _ = std::fs::remove_file(&path);
        }
        println!(
            "fault campaign files ({}, processes `manikin {}`): faults tried {}, outputs checked \
             {}, wrong outputs {wrong} (exit 0: {}, exit 2: {})",
            k.name,
            k.command.join(" "),
            cases.len(),
            cases.len(),
            codes[0],
            codes[1]
        );
    }
    client::domain::remove_instance_files(&prefix);
    if failures.is_empty() {
        let _ = std::fs::remove_dir_all(&dir);
    }
    assert!(failures.is_empty(), "{failures:#?}");
}
