//! The live session of `manikin demo`: the service, the mocap bridge and `device-sim` as three
//! processes of this binary, the demo's mocap script, the status line, `hand.csv`, and what the
//! live streams said.

use std::io::Write;
use std::path::Path;
use std::process::{ExitStatus, Stdio};
use std::time::Duration;

use client::clock::monotonic_ns;
use client::{Domain, Reader};
use nalgebra::Isometry3;
use serde_json::json;
use shm_types::{point, topology, AvatarState, Diagnostics, WrenchCommand};

use super::push::{operator_s, since, PushLog, TablePush};
use super::Args;
use crate::common::{wait_for_service, Children, ManikinArgs};

/// The demo's mocap script, fed to the mocap bridge (`manikin mocap --live stdin`) as JSON lines at
/// `MOCAP_HZ` until `stop`: the pelvis, head and feet held at their standing poses, the left hand
/// (the lamp) in a slow loop on the hanging arm's sphere (`client::scripted::lamp`), the right hand
/// left to the exoskeleton.
///
/// Why held, not the bridge's `--scripted` sway (pelvis ±1 cm, head ±1.5 cm at 0.25 Hz): with the
/// hand pushed onto the table at the arm's full reach, the swaying trunk moves the shoulder and,
/// through the straight arm, the loaded hand: the mocap targets then do work on the operator, which
/// the port's observer rightly counts as energy the virtual side generated (measured: E down to
/// −0.003 … −0.05 J, the passivity controller saturating at its largest damping), and the push's
/// figures would be the sway's, not the table's.
fn feed_mocap(
    mut w: impl Write,
    starts: &[(String, Isometry3<f64>)],
    stop: &std::sync::atomic::AtomicBool,
) {
    let t0 = monotonic_ns();
    let period = Duration::from_secs_f64(1.0 / MOCAP_HZ);
    while !stop.load(std::sync::atomic::Ordering::Relaxed) {
        let t = since(t0, monotonic_ns());
        let mut points = serde_json::Map::new();
        for (name, base) in starts {
            let mut p = base.translation.vector;
            match name.as_str() {
                "right_hand" => continue,
                "left_hand" => p += client::scripted::lamp(t).0,
                _ => {}
            }
            let q = base.rotation;
            points.insert(
                name.clone(),
                json!({ "position": [p.x, p.y, p.z], "rotation": [q.w, q.i, q.j, q.k] }),
            );
        }
        let line = json!({ "t": t, "points": points });
        if writeln!(w, "{line}").and_then(|_| w.flush()).is_err() {
            return;
        }
        std::thread::sleep(period);
    }
}

/// Waits until `manikin record` has subscribed to every service (its file then has its header
/// and channels on disk).
fn wait_for_recorder(file: &Path, log: &Path) -> anyhow::Result<()> {
    let end = monotonic_ns() + 10_000_000_000;
    while monotonic_ns() < end {
        if std::fs::metadata(file).is_ok_and(|m| m.len() > 0) {
            return Ok(());
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    anyhow::bail!(
        "the recorder did not start within 10 s; see {}",
        log.display()
    )
}

/// Rate of the demo's mocap script, Hz.
const MOCAP_HZ: f64 = 100.0;

/// How long a process has to end after SIGINT before SIGKILL.
const GRACE: Duration = Duration::from_secs(5);

/// What the live session left for the report.
pub(super) struct Session {
    /// `(t_s, hand error m, coupling force N)` per row of hand.csv.
    pub samples: Vec<(f64, f64, f64)>,
    /// What the live streams said about the push.
    pub log: PushLog,
    /// The last Diagnostics read live.
    pub last_diag: Option<Diagnostics>,
    /// How each process ended (`None`: not known).
    pub serve_status: Option<ExitStatus>,
    pub device_status: Option<ExitStatus>,
    pub mocap_status: Option<ExitStatus>,
    /// The process that ended before the scenario did.
    pub exited: Option<String>,
}

/// The live session: starts the service, the mocap bridge (fed the demo's script) and
/// `device-sim` (the operator's push) on `domain`'s instance, writes `out/hand.csv` and shows the
/// status line until `--duration` passes or a process ends, stops the three, and removes the
/// instance's files.
pub(super) fn session(
    a: &Args,
    out: &Path,
    domain: Domain,
    push: &TablePush,
    embedded: &ManikinArgs,
) -> anyhow::Result<Session> {
    let p = a.prefix.clone();
    let s = |x: &str| x.to_string();
    let serve_args = vec![
        s("serve"),
        s("--prefix"),
        p.clone(),
        s("--clock"),
        flag_value(a.clock),
        s("--wake"),
        flag_value(a.wake),
        s("--summary"),
        out.join("serve.json").display().to_string(),
        // The floor, the workshop's table and wall, self-collision and joint limits.
        s("--contacts"),
    ];
    let mut device_args = vec![
        s("device-sim"),
        s("--prefix"),
        p.clone(),
        s("--summary"),
        out.join("device.json").display().to_string(),
        s("--log"),
        out.join("device.csv").display().to_string(),
    ];
    // The operator pushes the hand onto the workshop table.
    device_args.extend(push.device_args());
    let mocap_args = vec![
        s("mocap"),
        s("--prefix"),
        p.clone(),
        s("--live"),
        s("stdin"),
    ];

    // On an early return, the processes still running get SIGINT and 300 ms to end.
    let mut children = Children::new(Duration::from_millis(300));
    let log_of = |name: &str| out.join(format!("{name}.log"));
    let stop_mocap = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    // The recorder first, so that session.mcap holds the service from its first tick and
    // `manikin replay --mcap` reproduces it bit for bit (from the configuration the service
    // publishes).
    let session_mcap = out.join("session.mcap");
    let record_args = vec![
        s("record"),
        s("--prefix"),
        p.clone(),
        s("--out"),
        session_mcap.display().to_string(),
    ];
    children.spawn("record", &record_args, &log_of("record"), Stdio::null())?;
    wait_for_recorder(&session_mcap, &log_of("record"))?;
    children.spawn("serve", &serve_args, &log_of("serve"), Stdio::null())?;
    let mut diag = wait_for_service(&domain, Duration::from_secs(10), &log_of("serve"))?;
    if a.view {
        // The viewer is its own process on latest-only readers: it costs the loop nothing.
        let view_args = vec![
            s("view"),
            s("--prefix"),
            p.clone(),
            s("--contacts"),
            s("--bind"),
            a.view_bind.clone(),
        ];
        children.spawn("view", &view_args, &log_of("view"), Stdio::null())?;
        eprintln!(
            "demo: watch the manikin at http://{}/ (the live session lasts {} s; see {} if it does not open)",
            a.view_bind,
            a.duration,
            log_of("view").display()
        );
    }
    let t0 = monotonic_ns();
    // Every AvatarState and WrenchCommand (one second buffered): the push's figures see every step
    // however this process is scheduled.
    let mut avatar: Reader<AvatarState> = Reader::attach_buffered(
        &domain,
        topology::AVATAR_STATE,
        "manikin-demo-avatar",
        topology::RECORDER_BUFFER_SIZE,
    )?;
    let mut commands: Reader<WrenchCommand> = Reader::attach_buffered(
        &domain,
        topology::WRENCH_COMMAND,
        "manikin-demo-commands",
        topology::RECORDER_BUFFER_SIZE,
    )?;
    let mut log = PushLog::default();
    // The scripted mocap first: the held body is in place when the operator starts lifting.
    let mocap = children.spawn("mocap", &mocap_args, &log_of("mocap"), Stdio::piped())?;
    let feeder = mocap.stdin.take().map(|stdin| {
        let starts = embedded.initial_points();
        let stop = stop_mocap.clone();
        std::thread::spawn(move || {
            if let Ok(starts) = starts {
                feed_mocap(stdin, &starts, &stop);
            }
        })
    });
    // Let the bridge connect before the operator starts.
    std::thread::sleep(Duration::from_millis(300));
    children.spawn(
        "device-sim",
        &device_args,
        &log_of("device-sim"),
        Stdio::null(),
    )?;

    let mut csv = std::io::BufWriter::new(std::fs::File::create(out.join("hand.csv"))?);
    writeln!(csv, "t_s,step_index,hand_error_m,hand_error_rad,device_force_n,port_energy_j,device_seq,mocap_seq")?;
    let mut samples: Vec<(f64, f64, f64)> = Vec::new();
    let end = t0 + (a.duration * 1e9) as u64;
    // The session runs --duration, and on while the operator's timeline (device-sim's clock,
    // behind the demo's after a slow start or a stalled driver) has not covered the push, up to
    // twice --duration.
    let last_end = t0 + (2.0 * a.duration * 1e9) as u64;
    let mut next_status = t0;
    let mut next_row = t0;
    let mut stderr = std::io::stderr();
    let mut exited = None;
    // Every 1 ms: the AvatarStates and WrenchCommands that came (all of them) for the push; every
    // 10 ms a row of hand.csv from the newest state.
    let running = |log: &PushLog| {
        let now = monotonic_ns();
        now < last_end && (now < end || !log.push_covered(push))
    };
    while running(&log) && !client::signal::termination_requested() {
        std::thread::sleep(Duration::from_millis(1));
        while let Some(c) = commands.oldest()? {
            log.record_command(&c);
        }
        let mut state = None;
        while let Some(st) = avatar.oldest()? {
            log.record_state(push, &st);
            state = Some(st);
        }
        if let Some(d) = diag.latest()?.filter(|d| d.device_seq > 0) {
            log.diagnostics.push((
                operator_s(d.device_seq),
                d.passivity_dissipated_j,
                d.passivity_energy_j,
            ));
        }
        let row_due = monotonic_ns() >= next_row;
        if let Some(st) = state.filter(|_| row_due) {
            next_row = monotonic_ns() + 10_000_000;
            let n = st.point_count as usize;
            if let Some(hand) = st.points[..n.min(st.points.len())]
                .iter()
                .find(|p| p.point == point::RIGHT_HAND)
            {
                let t = (monotonic_ns() - t0) as f64 * 1e-9;
                let f = (hand.wrench[0].powi(2) + hand.wrench[1].powi(2) + hand.wrench[2].powi(2))
                    .sqrt();
                writeln!(
                    csv,
                    "{t:.4},{},{:.6},{:.6},{:.4},{:.6},{},{}",
                    st.step_index,
                    hand.error_m,
                    hand.error_rad,
                    f,
                    hand.energy_j,
                    st.device_seq,
                    st.mocap_seq
                )?;
                samples.push((t, hand.error_m, f));
            }
        }
        let now = monotonic_ns();
        if now >= next_status {
            next_status = now + 250_000_000;
            if let (false, Some(d)) = (a.quiet, diag.last()) {
                let _ = write!(
                    stderr,
                    "\r\x1b[2K[{:>4.1}/{:.0} s] {}",
                    (now - t0) as f64 * 1e-9,
                    a.duration,
                    service::diagnostics::status_line(d, None)
                );
            }
        }
        if let Some(n) = children.any_exited() {
            exited = Some(n);
            break;
        }
    }
    if !a.quiet {
        let _ = writeln!(stderr);
    }
    csv.flush()?;
    let last_diag = diag.last().copied();
    drop(avatar);
    drop(commands);
    drop(diag);
    // The service first: its last command is a safe-stop the driver renders as zero force.
    let serve_status = children.stop("serve", Duration::ZERO, GRACE);
    std::thread::sleep(Duration::from_millis(50));
    let device_status = children.stop("device-sim", Duration::ZERO, GRACE);
    stop_mocap.store(true, std::sync::atomic::Ordering::Relaxed);
    if let Some(f) = feeder {
        let _ = f.join();
    }
    let mocap_status = children.stop("mocap", Duration::ZERO, GRACE);
    let _ = children.stop("view", Duration::ZERO, GRACE);
    // The recorder last: it has the service's safe-stop command.
    let _ = children.stop("record", Duration::ZERO, GRACE);
    drop(children);
    // Every process of the instance has ended: leave nothing of it in /dev/shm or /tmp/iceoryx2
    // (iceoryx2 itself keeps the domain's management segment).
    drop(domain);
    client::domain::remove_instance_files(&a.prefix);
    Ok(Session {
        samples,
        log,
        last_diag,
        serve_status,
        device_status,
        mocap_status,
        exited,
    })
}

/// The name `serve` takes for a value of one of its flags (clap's, as it parses it back).
fn flag_value(v: impl clap::ValueEnum) -> String {
    v.to_possible_value()
        .map_or_else(String::new, |p| p.get_name().to_string())
}
