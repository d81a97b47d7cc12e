//! `manikin demo`: the main job on embedded defaults. Starts the service, a simulated exoskeleton
//! and the mocap bridge as three processes (this same binary), shows a live status line, stops them
//! after the scenario, and writes `DIR/report.json` with `DIR/hand.csv` and `DIR/hand_error.svg`.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use anyhow::Context;
use client::clock::monotonic_ns;
use client::{Domain, Reader};
use serde_json::{json, Value};
use shm_types::{point, AvatarState, Diagnostics};

use super::bad_input;

#[derive(clap::Args, Debug, Clone)]
pub struct Args {
    /// Instance name (iceoryx2 domain and service-name root) for the three processes.
    #[arg(long, value_name = "NAME", default_value = "manikin")]
    pub prefix: String,
    /// Length of the scenario, s.
    #[arg(long, value_name = "S", default_value_t = 10.0)]
    pub duration: f64,
    /// Folder of the report.
    #[arg(long, value_name = "DIR", default_value = "manikin-report")]
    pub out: PathBuf,
    /// Clocking of the service: timer or device.
    #[arg(long, value_name = "MODE", default_value = "timer")]
    pub clock: String,
    /// Wake-up strategy of the service: block, poll or spin-window.
    #[arg(long, value_name = "MODE", default_value = "block")]
    pub wake: String,
    /// No live status line.
    #[arg(long)]
    pub quiet: bool,
}

/// Children that are stopped (SIGINT, then SIGKILL after a grace period) when dropped.
struct Children(Vec<(&'static str, Child)>);

impl Children {
    fn stop(&mut self, name: &str, grace: Duration) -> Option<std::process::ExitStatus> {
        let i = self.0.iter().position(|(n, _)| *n == name)?;
        let (_, mut child) = self.0.remove(i);
        // SAFETY: kill on a pid this process spawned and has not reaped.
        unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGINT) };
        let end = monotonic_ns() + grace.as_nanos() as u64;
        loop {
            if let Ok(Some(s)) = child.try_wait() {
                return Some(s);
            }
            if monotonic_ns() > end {
                let _ = child.kill();
                return child.wait().ok();
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    fn any_exited(&mut self) -> Option<&'static str> {
        self.0
            .iter_mut()
            .find_map(|(n, c)| matches!(c.try_wait(), Ok(Some(_))).then_some(*n))
    }
}

impl Drop for Children {
    fn drop(&mut self) {
        for (_, c) in &mut self.0 {
            // SAFETY: as in `stop`.
            unsafe { libc::kill(c.id() as libc::pid_t, libc::SIGINT) };
        }
        std::thread::sleep(Duration::from_millis(300));
        for (_, c) in &mut self.0 {
            if !matches!(c.try_wait(), Ok(Some(_))) {
                let _ = c.kill();
            }
            let _ = c.wait();
        }
    }
}

fn spawn(name: &'static str, args: &[String], out: &Path) -> anyhow::Result<Child> {
    let exe =
        std::env::current_exe().context("finding the manikin binary to start the processes")?;
    let log = std::fs::File::create(out.join(format!("{name}.log")))?;
    Command::new(exe)
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(log)
        .spawn()
        .with_context(|| format!("starting `manikin {}`", args.join(" ")))
}

fn svg_plot(samples: &[(f64, f64, f64)], path: &Path) -> anyhow::Result<()> {
    let (w, h, m) = (800.0, 300.0, 40.0);
    let t_max = samples.last().map_or(1.0, |s| s.0).max(1e-3);
    let e_max = samples.iter().map(|s| s.1).fold(1e-6, f64::max);
    let f_max = samples.iter().map(|s| s.2).fold(1e-6, f64::max);
    let line = |f: &dyn Fn(&(f64, f64, f64)) -> f64, max: f64| {
        samples
            .iter()
            .map(|s| {
                format!(
                    "{:.1},{:.1}",
                    m + s.0 / t_max * (w - 2.0 * m),
                    h - m - f(s) / max * (h - 2.0 * m)
                )
            })
            .collect::<Vec<_>>()
            .join(" ")
    };
    let svg = format!(
        r##"<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" font-family="sans-serif" font-size="12">
<rect width="100%" height="100%" fill="white"/>
<text x="{m}" y="20">right hand: position error (blue, max {e:.1} mm) and device force (red, max {f:.1} N) over {t:.1} s</text>
<line x1="{m}" y1="{b}" x2="{r}" y2="{b}" stroke="black"/><line x1="{m}" y1="{m}" x2="{m}" y2="{b}" stroke="black"/>
<polyline fill="none" stroke="#1f77b4" points="{pe}"/>
<polyline fill="none" stroke="#d62728" points="{pf}"/>
</svg>
"##,
        e = e_max * 1e3,
        f = f_max,
        t = t_max,
        b = h - m,
        r = w - m,
        pe = line(&|s| s.1, e_max),
        pf = line(&|s| s.2, f_max),
    );
    std::fs::write(path, svg)?;
    Ok(())
}

fn read_json(path: &Path) -> Value {
    std::fs::read_to_string(path)
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .unwrap_or(Value::Null)
}

pub fn run(a: Args) -> anyhow::Result<()> {
    if !(a.duration.is_finite() && a.duration > 0.0) {
        return Err(bad_input(format!(
            "--duration {} must be a positive number of seconds",
            a.duration
        )));
    }
    if !["timer", "device"].contains(&a.clock.as_str()) {
        return Err(bad_input(format!(
            "--clock {:?}: expected timer or device",
            a.clock
        )));
    }
    if !["block", "poll", "spin-window"].contains(&a.wake.as_str()) {
        return Err(bad_input(format!(
            "--wake {:?}: expected block, poll or spin-window",
            a.wake
        )));
    }
    let domain = Domain::new(&a.prefix).map_err(|e| bad_input(e.to_string()))?;
    std::fs::create_dir_all(&a.out)
        .with_context(|| format!("creating the report folder {}", a.out.display()))?;
    let out = a.out.canonicalize().unwrap_or(a.out.clone());
    client::signal::install_termination_handler();
    let p = a.prefix.clone();
    let s = |x: &str| x.to_string();
    let serve_args = vec![
        s("serve"),
        s("--prefix"),
        p.clone(),
        s("--clock"),
        a.clock.clone(),
        s("--wake"),
        a.wake.clone(),
        s("--summary"),
        out.join("serve.json").display().to_string(),
    ];
    let device_args = vec![
        s("device-sim"),
        s("--prefix"),
        p.clone(),
        s("--summary"),
        out.join("device.json").display().to_string(),
    ];
    let mocap_args = vec![s("mocap"), s("--prefix"), p.clone()];

    let mut children = Children(Vec::new());
    children
        .0
        .push(("serve", spawn("serve", &serve_args, &out)?));
    let mut diag = Reader::<Diagnostics>::diagnostics(&domain)?;
    if diag
        .wait_latest(Duration::from_secs(10), Duration::from_millis(10))?
        .is_none()
    {
        anyhow::bail!(
            "the service did not start within 10 s; see {}",
            out.join("serve.log").display()
        );
    }
    children
        .0
        .push(("device-sim", spawn("device-sim", &device_args, &out)?));
    children
        .0
        .push(("mocap", spawn("mocap", &mocap_args, &out)?));
    let mut avatar = Reader::<AvatarState>::avatar(&domain)?;

    let mut csv = std::io::BufWriter::new(std::fs::File::create(out.join("hand.csv"))?);
    writeln!(csv, "t_s,step_index,hand_error_m,hand_error_rad,device_force_n,port_energy_j,device_seq,mocap_seq")?;
    let mut samples: Vec<(f64, f64, f64)> = Vec::new();
    let t0 = monotonic_ns();
    let end = t0 + (a.duration * 1e9) as u64;
    let mut next_status = t0;
    let mut stderr = std::io::stderr();
    let mut exited = None;
    while monotonic_ns() < end && !client::signal::termination_requested() {
        std::thread::sleep(Duration::from_millis(10));
        if let Some(st) = avatar.latest()? {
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
        let _ = diag.latest()?;
        let now = monotonic_ns();
        if now >= next_status {
            next_status = now + 250_000_000;
            if let (false, Some(d)) = (a.quiet, diag.last()) {
                let _ = write!(
                    stderr,
                    "\r\x1b[2K[{:>4.1}/{:.0} s] {}",
                    (now - t0) as f64 * 1e-9,
                    a.duration,
                    super::watch::status_line(d)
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
    drop(diag);
    // The service first: its last command is a safe-stop the driver renders as zero force.
    let serve_status = children.stop("serve", Duration::from_secs(5));
    std::thread::sleep(Duration::from_millis(50));
    let device_status = children.stop("device-sim", Duration::from_secs(5));
    let mocap_status = children.stop("mocap", Duration::from_secs(5));
    drop(children);

    svg_plot(&samples, &out.join("hand_error.svg"))?;
    let n = samples.len().max(1) as f64;
    let rms = (samples.iter().map(|s| s.1 * s.1).sum::<f64>() / n).sqrt();
    let max_err = samples.iter().map(|s| s.1).fold(0.0, f64::max);
    let max_force = samples.iter().map(|s| s.2).fold(0.0, f64::max);
    let status = |s: Option<std::process::ExitStatus>| s.map_or(Value::Null, |s| json!(s.code()));
    let report = json!({
        "scenario": "drilling: exoskeleton on the right hand (scripted operator), scripted mocap for pelvis, head, left hand and feet",
        "prefix": a.prefix,
        "duration_s": a.duration,
        "clock": a.clock,
        "wake": a.wake,
        "ended_early_because": exited.map(|n| format!("`manikin {n}` exited")),
        "hand": {
            "samples": samples.len(),
            "rms_error_m": rms,
            "max_error_m": max_err,
            "max_coupling_force_n": max_force,
        },
        "service": read_json(&out.join("serve.json")),
        "service_last_live_diagnostics": last_diag.map(|d| super::watch::diagnostics_json(&d)),
        "device": read_json(&out.join("device.json")),
        "exit_codes": { "serve": status(serve_status), "device-sim": status(device_status), "mocap": status(mocap_status) },
        "files": ["report.json", "hand.csv", "hand_error.svg", "serve.json", "device.json", "serve.log", "device-sim.log", "mocap.log"],
    });
    let mut report = report;
    // The paper's drilling figures (Fig. 7), from the same step run in-process, guides off and on.
    eprintln!("demo: running the drilling experiment, guides off and on ...");
    let embedded = super::common::ManikinArgs { urdf: None, urdf_scale: 1.0, floating: false, stature: 1.75, mass: 75.0 };
    let drilling = super::drill_report::write(&out, &embedded)?;
    for key in ["guided", "unguided", "drill_tip_axis_distance_max_m", "lamp_aim_error_rms_deg", "port_energy_min_j"] {
        report[key] = drilling[key].clone();
    }
    report["drilling"] = drilling;
    std::fs::write(
        out.join("report.json"),
        serde_json::to_string_pretty(&report)?,
    )?;
    println!("{}", out.display());
    if let Some(n) = exited {
        anyhow::bail!(
            "`manikin {n}` exited before the end of the scenario; see {}",
            out.join(format!("{n}.log")).display()
        );
    }
    Ok(())
}
