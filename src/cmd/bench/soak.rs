//! `manikin bench --soak SECONDS`: every process of a session for a long time, watched from outside.
//!
//! The service (`--clock timer`), `device-sim`, the mocap bridge looping its scripted motion (pelvis
//! sway, lamp circle, planted feet; a clip file whose root travels, as DeepMimic's walk and even its
//! punch do, drags the exoskeleton's hand along with the body and keeps the device saturated),
//! `watch`, `view` with a WebSocket client pulling frames as a page would, and `record` run together
//! for SECONDS. Once a second this process samples every child's resident memory (/proc/PID/statm)
//! and the service's Diagnostics (the port energy E, late ticks). At the end each child is stopped
//! with SIGINT and its own summary read: the service's loop: its calls to the system allocator and its pool's figures, ticks,
//! late ticks and overruns, the observer's lowest E; the recorder's samples and samples lost.
//! A child that ends before the end of the soak is a failure of the soak, named in the error.

use std::net::TcpListener;
use std::path::Path;
use std::process::{ExitStatus, Stdio};
use std::time::{Duration, Instant};

use anyhow::{anyhow, Context};
use client::{Domain, Reader};
use serde::Serialize;
use shm_types::Diagnostics;

use super::ipc::start_service;
use super::report::Rss;
use super::system::RssTrack;
use super::{progress, s, Children, Instance, DROP_GRACE, SIGINT_GRACE};

/// One child's resident memory over the soak and how it ended.
#[derive(Serialize, Debug)]
pub(super) struct SoakProcess {
    pub name: &'static str,
    pub rss_kb: Rss,
    /// Exit status after SIGINT (0 is a clean stop).
    pub exit_code: Option<i32>,
}

/// What the recorder wrote and lost.
#[derive(Serialize, Debug, Default)]
pub(super) struct SoakRecorder {
    pub samples: u64,
    /// Samples lost (seq gaps), all channels.
    pub lost: u64,
    pub bytes: u64,
    /// `replay --mcap` of the file: its verdict, wall time (s) and highest resident set (kB,
    /// sampled every 10 ms).
    pub replay_verdict: String,
    pub replay_s: f64,
    pub replay_rss_max_kb: u64,
}

/// A second recorder started halfway through the soak: the service's keyframe when it attached,
/// and `replay --mcap` of its file from that keyframe.
#[derive(Serialize, Debug, Default)]
pub(super) struct SoakJoin {
    /// When it started, seconds after the service.
    pub joined_at_s: f64,
    pub replay_verdict: String,
    /// Where the replay started (`keyframe`), and the ticks, commands and keyframes it compared.
    pub started_from: String,
    pub ticks: u64,
    pub commands_compared: u64,
    pub keyframes_compared: u64,
}

/// Runs `manikin replay --mcap FILE` to its end; returns the report's verdict, the wall time and
/// the highest resident set seen.
fn replay_recording(file: &Path, report: &Path) -> anyhow::Result<(String, f64, u64)> {
    let t0 = Instant::now();
    let mut child = std::process::Command::new(super::exe()?)
        .args(["replay", "--mcap"])
        .arg(file)
        .arg("--report")
        .arg(report)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .context("starting manikin replay --mcap")?;
    let mut rss = 0;
    while child.try_wait()?.is_none() {
        rss = rss.max(super::system::proc_rss_kb(child.id()).unwrap_or(0));
        std::thread::sleep(Duration::from_millis(10));
    }
    let wall = t0.elapsed().as_secs_f64();
    let verdict = std::fs::read_to_string(report)
        .ok()
        .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
        .and_then(|v| v["verdict"].as_str().map(str::to_string))
        .unwrap_or_else(|| "no report".into());
    Ok((verdict, wall, rss))
}

/// The figures of one soak (`soak.json`).
#[derive(Serialize, Debug)]
pub(super) struct Soak {
    pub command: String,
    pub seconds: f64,
    pub processes: Vec<SoakProcess>,
    /// Calls of the service's loop thread to the system allocator after start-up, iceoryx2's
    /// included (goal 0).
    pub loop_allocations: Option<u64>,
    /// Allocations the loop's pool served instead (iceoryx2's per-sample blocks).
    pub pool_allocations: Option<u64>,
    /// Requests the pool could not serve, and the most bytes of it in use at once.
    pub pool_exhausted: Option<u64>,
    pub pool_high_water_bytes: Option<u64>,
    pub ticks: Option<u64>,
    pub tick_rate_hz: Option<f64>,
    /// Ticks later than a quarter period.
    pub late_ticks: Option<u64>,
    /// Deadlines skipped (never run as a burst).
    pub overruns: Option<u64>,
    pub nonfinite_outputs: Option<u64>,
    pub saturated_commands: Option<u64>,
    /// Whether the device was worn on the pelvis (`--worn`: `serve --device-mount pelvis`,
    /// `device-sim --worn pelvis --reach 0,0,0`) or grounded (device-sim's default reach).
    pub worn: bool,
    /// Lowest and highest work the hand's coupling did on the manikin, `∫ W·V` at the hand
    /// (the Diagnostics' `port_energy_j`), in the 1 Hz samples, J: not the observer's E.
    pub hand_work_min_j: f64,
    pub hand_work_max_j: f64,
    /// Lowest passivity observer energy E in the 1 Hz samples, J.
    pub observer_energy_sampled_min_j: f64,
    /// The passivity observer's own lowest E, tracked every tick by the service, J.
    pub observer_energy_min_j: Option<f64>,
    /// Commands on which the passivity controller acted, and all commands.
    pub passivity_activations: Option<u64>,
    pub commands: Option<u64>,
    pub recorder: SoakRecorder,
    pub join: SoakJoin,
    /// Frames the WebSocket client received from `view`.
    pub viewer_frames: u64,
    /// Diagnostics samples read.
    pub diagnostics_samples: u64,
    /// The instance's files in /dev/shm and /tmp/iceoryx2 once every process has stopped, but
    /// iceoryx2's per-domain management segment (this process, still in the domain, removes it).
    pub files_left: Vec<String>,
}

/// A free TCP port on loopback (bound, then released for the viewer to bind).
fn free_port() -> anyhow::Result<u16> {
    let l = TcpListener::bind("127.0.0.1:0").context("finding a free port for the viewer")?;
    Ok(l.local_addr()?.port())
}

/// A page's side of the view's WebSocket: asks for the next frame as the page's script does and
/// counts the frames, until `stop`. Errors end the client (the count says how far it got).
fn view_client(
    port: u16,
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
) -> std::thread::JoinHandle<u64> {
    std::thread::spawn(move || {
        use std::sync::atomic::Ordering;
        let url = format!("ws://127.0.0.1:{port}/ws");
        let deadline = Instant::now() + Duration::from_secs(20);
        let mut socket = loop {
            match tungstenite::connect(url.as_str()) {
                Ok((s, _)) => break s,
                Err(_) if Instant::now() < deadline && !stop.load(Ordering::Relaxed) => {
                    std::thread::sleep(Duration::from_millis(200));
                }
                Err(_) => return 0,
            }
        };
        let mut frames = 0u64;
        // The first message is the page's set-up (the skeleton); frames follow each "next".
        if socket.read().is_err() {
            return 0;
        }
        while !stop.load(Ordering::Relaxed) {
            if socket
                .send(tungstenite::Message::Text("next".into()))
                .is_err()
            {
                break;
            }
            match socket.read() {
                Ok(tungstenite::Message::Text(_)) => frames += 1,
                Ok(_) => {}
                Err(_) => break,
            }
        }
        let _ = socket.close(None);
        frames
    })
}

fn code(s: Option<ExitStatus>) -> Option<i32> {
    s.and_then(|s| s.code())
}

/// Runs the soak for `secs` under the instance root `root`, its files in `work`.
pub(super) fn soak(
    root: &str,
    work: &Path,
    secs: f64,
    worn: bool,
    command: String,
) -> anyhow::Result<Soak> {
    let inst = Instance::new(root, "soak");
    let p = inst.prefix.clone();
    let mut children = Children::new(DROP_GRACE);
    let log = |n: &str| work.join(format!("soak-{n}.log"));
    let summary = |n: &str| work.join(format!("soak-{n}.json"));
    let mcap = work.join("soak.mcap");
    let port = free_port()?;
    // The recorder first, so that it sees every service from its first sample.
    let record_args = vec![
        s("record"),
        s("--prefix"),
        p.clone(),
        s("--out"),
        mcap.display().to_string(),
        s("--summary"),
        summary("record").display().to_string(),
        s("--quiet"),
    ];
    let mut pids: Vec<(&'static str, u32)> = Vec::new();
    let spawns: [(&'static str, Vec<String>); 5] = [
        ("record", record_args),
        (
            "device-sim",
            [
                vec![
                    s("device-sim"),
                    s("--prefix"),
                    p.clone(),
                    s("--quiet"),
                    s("--summary"),
                    summary("device").display().to_string(),
                ],
                if worn {
                    vec![s("--worn"), s("pelvis"), s("--reach"), s("0,0,0")]
                } else {
                    vec![]
                },
            ]
            .concat(),
        ),
        (
            "mocap",
            vec![
                s("mocap"),
                s("--scripted"),
                s("--prefix"),
                p.clone(),
                s("--quiet"),
            ],
        ),
        (
            "watch",
            vec![
                s("watch"),
                s("--prefix"),
                p.clone(),
                s("--json"),
                s("--timeout-ms"),
                s("30000"),
            ],
        ),
        (
            "view",
            vec![
                s("view"),
                s("--prefix"),
                p.clone(),
                s("--bind"),
                format!("127.0.0.1:{port}"),
                s("--quiet"),
            ],
        ),
    ];
    for (name, args) in &spawns {
        let pid = children.spawn(name, args, &log(name), Stdio::null())?.id();
        pids.push((name, pid));
    }
    std::thread::sleep(Duration::from_millis(1000));
    let serve_args = if worn {
        vec![s("--clock"), s("timer"), s("--device-mount"), s("pelvis")]
    } else {
        vec![s("--clock"), s("timer")]
    };
    let serve_pid = start_service(
        &mut children,
        &p,
        &serve_args,
        &summary("serve"),
        &log("serve"),
    )?;
    pids.insert(0, ("serve", serve_pid));
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let client = view_client(port, stop.clone());
    let domain = Domain::new(&p).map_err(|e| anyhow!("{e}"))?;
    let mut diagnostics = Reader::<Diagnostics>::diagnostics(&domain)?;
    let mut tracks: Vec<RssTrack> = pids.iter().map(|_| RssTrack::default()).collect();
    let (mut e_min, mut e_max, mut samples) = (f64::INFINITY, f64::NEG_INFINITY, 0u64);
    let mut observer_min = f64::INFINITY;
    let t0 = Instant::now();
    let mut last_print = 0.0;
    let mut failed = None;
    let join_mcap = work.join("soak-join.mcap");
    let mut joined_at_s = None;
    loop {
        let t = t0.elapsed().as_secs_f64();
        if joined_at_s.is_none() && t >= secs / 2.0 {
            // A recorder joining the running session: it replays from the keyframe the service
            // publishes when it attaches.
            let args = [
                s("record"),
                s("--prefix"),
                p.clone(),
                s("--out"),
                join_mcap.display().to_string(),
                s("--quiet"),
            ];
            children.spawn("record-join", &args, &log("record-join"), Stdio::null())?;
            joined_at_s = Some(t);
        }
        for ((_, pid), track) in pids.iter().zip(&mut tracks) {
            track.sample(*pid, t);
        }
        if let Some(d) = diagnostics.latest()? {
            samples += 1;
            e_min = e_min.min(d.port_energy_j);
            e_max = e_max.max(d.port_energy_j);
            observer_min = observer_min.min(d.passivity_energy_j);
        }
        if let Some(n) = children.any_exited() {
            failed = Some(n);
            break;
        }
        if t >= secs || client::signal::termination_requested() {
            break;
        }
        if t - last_print >= 30.0 {
            last_print = t;
            progress(&format!("  soak: {t:.0}/{secs:.0} s"));
        }
        std::thread::sleep(Duration::from_secs_f64((secs - t).clamp(0.0, 1.0)));
    }
    let seconds = t0.elapsed().as_secs_f64();
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    drop(diagnostics);
    drop(domain);
    // The recorder first (its file ends with the counts), then the readers, then the service
    // (its last command is a safe-stop), then the driver and the bridge.
    let mut exits = std::collections::BTreeMap::new();
    for name in [
        "record",
        "record-join",
        "view",
        "watch",
        "serve",
        "device-sim",
        "mocap",
    ] {
        exits.insert(
            name,
            code(children.stop(name, Duration::ZERO, SIGINT_GRACE)),
        );
    }
    let viewer_frames = client.join().unwrap_or(0);
    drop(children);
    let files_left: Vec<String> = client::domain::instance_files(&p)
        .iter()
        .map(|f| f.display().to_string())
        .filter(|n| !n.ends_with(".global_mgmt"))
        .collect();
    if let Some(n) = failed {
        return Err(anyhow!(
            "soak: `{n}` ended after {seconds:.1} s, before the end of the soak (its log: {})",
            log(&n).display()
        ));
    }
    let serve: serde_json::Value = std::fs::read_to_string(summary("serve"))
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .unwrap_or_default();
    let record: serde_json::Value = std::fs::read_to_string(summary("record"))
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .unwrap_or_default();
    progress("  soak: replaying the recording");
    let (replay_verdict, replay_s, replay_rss_max_kb) =
        replay_recording(&mcap, &work.join("soak-replay.json"))?;
    progress("  soak: replaying the joined recording from its first keyframe");
    let join_report = work.join("soak-join-replay.json");
    let (join_verdict, _, _) = replay_recording(&join_mcap, &join_report)?;
    let jr: serde_json::Value = std::fs::read_to_string(&join_report)
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .unwrap_or_default();
    let join = SoakJoin {
        joined_at_s: joined_at_s.unwrap_or(0.0),
        replay_verdict: join_verdict,
        started_from: jr["started_from"].as_str().unwrap_or("").to_string(),
        ticks: jr["ticks"].as_u64().unwrap_or(0),
        commands_compared: jr["commands_compared"].as_u64().unwrap_or(0),
        keyframes_compared: jr["keyframes_compared"].as_u64().unwrap_or(0),
    };
    let _ = std::fs::remove_file(&mcap);
    let u = |v: &serde_json::Value, k: &str| v.get(k).and_then(|x| x.as_u64());
    let recorder = SoakRecorder {
        samples: record
            .get("channels")
            .and_then(|c| c.as_object())
            .map_or(0, |c| c.values().filter_map(|v| u(v, "samples")).sum()),
        lost: u(&record, "lost").unwrap_or(u64::MAX),
        bytes: u(&record, "bytes").unwrap_or(0),
        replay_verdict,
        replay_s,
        replay_rss_max_kb,
    };
    let processes = pids
        .iter()
        .zip(&tracks)
        .map(|((name, _), track)| SoakProcess {
            name,
            rss_kb: track.summary(),
            exit_code: exits.get(name).copied().flatten(),
        })
        .collect();
    let haptic = serve.get("haptic").cloned().unwrap_or_default();
    Ok(Soak {
        command,
        seconds,
        processes,
        loop_allocations: u(&serve, "allocations_since_start"),
        pool_allocations: u(&serve, "pool_allocations_since_start"),
        pool_exhausted: u(&serve, "pool_exhausted"),
        pool_high_water_bytes: u(&serve, "pool_high_water_bytes"),
        ticks: u(&serve, "ticks"),
        tick_rate_hz: serve.get("tick_rate_hz").and_then(|x| x.as_f64()),
        late_ticks: u(&serve, "late_ticks"),
        overruns: u(&serve, "overruns"),
        nonfinite_outputs: u(&serve, "nonfinite_outputs"),
        saturated_commands: u(&haptic, "saturated_commands"),
        worn,
        hand_work_min_j: if samples > 0 { e_min } else { f64::NAN },
        hand_work_max_j: if samples > 0 { e_max } else { f64::NAN },
        observer_energy_sampled_min_j: if samples > 0 { observer_min } else { f64::NAN },
        observer_energy_min_j: haptic
            .get("passivity_energy_min_j")
            .and_then(|x| x.as_f64()),
        passivity_activations: u(&haptic, "passivity_activations"),
        commands: serve
            .get("clock_summary")
            .and_then(|c| c.get("commands"))
            .and_then(|x| x.as_u64()),
        recorder,
        join,
        viewer_frames,
        diagnostics_samples: samples,
        files_left,
    })
}

/// The soak as a Markdown table.
pub(super) fn soak_markdown(s: &Soak) -> String {
    let opt = |v: Option<u64>| v.map_or("?".to_string(), |v| v.to_string());
    let mut m = format!(
        "# manikin soak\n\n`{}`: {:.0} s.\n\n| process | RSS first / last / max (MB) | growth (MB) | shared memory mapped (resident) MB | exit |\n|---|---|---|---|---|\n",
        s.command, s.seconds
    );
    for p in &s.processes {
        m += &format!(
            "| {} | {:.1} / {:.1} / {:.1} | {:+.2} | {:.1} ({:.1}) | {} |\n",
            p.name,
            p.rss_kb.first_kb as f64 / 1024.0,
            p.rss_kb.last_kb as f64 / 1024.0,
            p.rss_kb.max_kb as f64 / 1024.0,
            p.rss_kb.growth_kb / 1024.0,
            p.rss_kb.shm_mapped_max_kb as f64 / 1024.0,
            p.rss_kb.shm_resident_max_kb as f64 / 1024.0,
            p.exit_code.map_or("?".to_string(), |c| c.to_string()),
        );
    }
    m += &format!(
        "\n| figure | value |\n|---|---|\n| ticks (rate) | {} ({:.1} Hz) |\n| late ticks (> ¼ period) / overruns | {} / {} |\n| the loop's calls to the system allocator after start-up | {} |\n| allocations served by the loop's pool / pool exhausted / high water (B) | {} / {} / {} |\n| non-finite outputs / saturated commands | {} / {} |\n| device | {} |\n| the hand's work ∫W·V on the manikin, min / max over 1 Hz samples (J) | {:.4} / {:.4} |\n| passivity observer's E, lowest of the 1 Hz samples / lowest every tick (J) | {:.4} / {} |\n| passivity controller's activations / commands | {} / {} |\n| recorder (zstd chunks): samples / lost / MB (per minute) | {} / {} / {:.0} ({:.1}) |\n| `replay --mcap` of the recording: verdict / wall time (× real time) / highest RSS | {} / {:.1} s ({:.1}×) / {:.0} MB |\n| viewer frames over the WebSocket | {} |\n",
        opt(s.ticks),
        s.tick_rate_hz.unwrap_or(0.0),
        opt(s.late_ticks),
        opt(s.overruns),
        opt(s.loop_allocations),
        opt(s.pool_allocations),
        opt(s.pool_exhausted),
        opt(s.pool_high_water_bytes),
        opt(s.nonfinite_outputs),
        opt(s.saturated_commands),
        if s.worn {
            "worn on the pelvis"
        } else {
            "grounded"
        },
        s.hand_work_min_j,
        s.hand_work_max_j,
        s.observer_energy_sampled_min_j,
        s.observer_energy_min_j
            .map_or("?".to_string(), |e| format!("{e:.4}")),
        opt(s.passivity_activations),
        opt(s.commands),
        s.recorder.samples,
        s.recorder.lost,
        s.recorder.bytes as f64 / 1e6,
        s.recorder.bytes as f64 / 1e6 * 60.0 / s.seconds.max(1e-9),
        s.recorder.replay_verdict,
        s.recorder.replay_s,
        s.seconds / s.recorder.replay_s.max(1e-9),
        s.recorder.replay_rss_max_kb as f64 / 1024.0,
        s.viewer_frames,
    );
    m += &format!(
        "| a recorder joining at {:.1} s: `replay --mcap` from its first keyframe: verdict / started from / ticks / keyframes compared | {} / {} / {} / {} |\n",
        s.join.joined_at_s,
        s.join.replay_verdict,
        s.join.started_from,
        s.join.ticks,
        s.join.keyframes_compared,
    );
    m
}

/// `manikin bench --soak`: runs the soak, writes `soak.json` and `soak.md` into `out`, prints the
/// one-line figures.
/// The recorder's and the replay's figures of a soak, the README's table of recordings.
fn soak_headline(s: &Soak) -> String {
    let r = &s.recorder;
    format!(
        "| a recorded session of {:.0} s (`bench --soak`) | |\n|---|---|\n| samples recorded / lost | {} / {} |\n| file size, per minute (zstd chunks, AvatarState whole every 10th tick and every tick's digest) | {:.1} MB |\n| `replay --mcap`: verdict | {} |\n| `replay --mcap`: speed, highest resident memory | {:.1}× real time, {:.0} MB |\n| a recorder started {:.0} s into the session: `replay --mcap` from the keyframe the service published when it attached | {}, {} ticks bit for bit, {} later keyframes equal byte for byte |\n",
        s.seconds,
        r.samples,
        r.lost,
        r.bytes as f64 / 1e6 * 60.0 / s.seconds.max(1e-9),
        r.replay_verdict,
        s.seconds / r.replay_s.max(1e-9),
        r.replay_rss_max_kb as f64 / 1024.0,
        s.join.joined_at_s,
        s.join.replay_verdict,
        s.join.ticks,
        s.join.keyframes_compared,
    )
}

pub(super) fn run_soak(
    root: &str,
    out: &Path,
    secs: f64,
    worn: bool,
    command: String,
) -> anyhow::Result<()> {
    let work = out.join("bench-runs");
    std::fs::create_dir_all(&work).with_context(|| format!("creating {}", work.display()))?;
    progress(&format!(
        "soak: serve, device-sim, looping mocap, watch, view and record for {secs:.0} s"
    ));
    let s = soak(root, &work, secs, worn, command)?;
    std::fs::write(out.join("soak.json"), serde_json::to_string_pretty(&s)?)
        .with_context(|| format!("writing {}", out.join("soak.json").display()))?;
    std::fs::write(out.join("soak.md"), soak_markdown(&s))
        .with_context(|| format!("writing {}", out.join("soak.md").display()))?;
    std::fs::write(out.join("soak-headline.md"), soak_headline(&s))
        .with_context(|| format!("writing {}", out.join("soak-headline.md").display()))?;
    let growth = s
        .processes
        .iter()
        .max_by(|a, b| a.rss_kb.growth_kb.total_cmp(&b.rss_kb.growth_kb))
        .map_or(String::new(), |p| {
            format!("{} {:+.2} MB", p.name, p.rss_kb.growth_kb / 1024.0)
        });
    eprintln!(
        "soak: {:.0} s, {} processes, largest RSS growth {growth}, loop's system-allocator calls {}, pool allocations {} (exhausted {}), late ticks {}, overruns {}, recorder lost {} of {}, viewer frames {}, hand's ∫W·V min {:.4} J, observer E min {} ({} α activations of {} commands)",
        s.seconds,
        s.processes.len(),
        s.loop_allocations.map_or("?".into(), |v| v.to_string()),
        s.pool_allocations.map_or("?".into(), |v| v.to_string()),
        s.pool_exhausted.map_or("?".into(), |v| v.to_string()),
        s.late_ticks.map_or("?".into(), |v| v.to_string()),
        s.overruns.map_or("?".into(), |v| v.to_string()),
        s.recorder.lost,
        s.recorder.samples,
        s.viewer_frames,
        s.hand_work_min_j,
        s.observer_energy_min_j.map_or("?".into(), |e| format!("{e:.4} J")),
        s.passivity_activations.map_or("?".into(), |v| v.to_string()),
        s.commands.map_or("?".into(), |v| v.to_string()),
    );
    println!("{}", out.display());
    Ok(())
}
