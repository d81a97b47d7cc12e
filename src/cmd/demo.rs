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
    /// Drilling scenario file (TOML: hole, per control point tool, skin and guides); default: the
    /// embedded `default_drilling.toml`.
    #[arg(long, value_name = "FILE")]
    pub scenario: Option<PathBuf>,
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

/// A named, coloured series of `(t, value)` points.
type Series<'a> = (&'a str, &'a str, Vec<(f64, f64)>);

/// One SVG with up to two series over time, each scaled to its own range (labelled).
fn svg_series(path: &Path, title: &str, series: &[Series]) -> anyhow::Result<()> {
    let (w, h, m) = (800.0, 300.0, 50.0);
    let t_max = series
        .iter()
        .flat_map(|s| s.2.last().map(|p| p.0))
        .fold(1e-3, f64::max);
    let mut body = String::new();
    let mut legend = String::new();
    for (k, (name, color, pts)) in series.iter().enumerate() {
        let lo = pts.iter().map(|p| p.1).fold(0.0, f64::min);
        let hi = pts.iter().map(|p| p.1).fold(lo + 1e-9, f64::max);
        let line: Vec<String> = pts
            .iter()
            .map(|p| {
                format!(
                    "{:.1},{:.1}",
                    m + p.0 / t_max * (w - 2.0 * m),
                    h - m - (p.1 - lo) / (hi - lo) * (h - 2.0 * m)
                )
            })
            .collect();
        body.push_str(&format!(
            "<polyline fill=\"none\" stroke=\"{color}\" points=\"{}\"/>\n",
            line.join(" ")
        ));
        legend.push_str(&format!(
            "<text x=\"{m}\" y=\"{}\" fill=\"{color}\">{name}: {lo:.4} .. {hi:.4}</text>\n",
            36 + 14 * k
        ));
    }
    let svg = format!(
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\" font-family=\"sans-serif\" font-size=\"12\">\n\
         <rect width=\"100%\" height=\"100%\" fill=\"white\"/>\n<text x=\"{m}\" y=\"18\">{title} over {t_max:.1} s</text>\n{legend}\
         <line x1=\"{m}\" y1=\"{b}\" x2=\"{r}\" y2=\"{b}\" stroke=\"black\"/>\n{body}</svg>\n",
        b = h - m,
        r = w - m,
    );
    std::fs::write(path, svg)?;
    Ok(())
}

/// The port's plots from the driver's log: `port_energy.svg` (observed energy and the passivity
/// controller's α) and `push.svg` (felt vertical force and how far the operator's intent is below
/// the hand, i.e. the push's depth into what resists it); returns the port's summary for the report.
fn port_plots(out: &Path) -> anyhow::Result<Value> {
    let Ok(text) = std::fs::read_to_string(out.join("device.csv")) else {
        return Ok(Value::Null);
    };
    let rows: Vec<Vec<f64>> = text
        .lines()
        .skip(1)
        .filter_map(|l| l.split(',').map(|x| x.parse::<f64>().ok()).collect())
        .filter(|r: &Vec<f64>| r.len() >= 11)
        .collect();
    let every = (rows.len() / 2000).max(1);
    let pick = |f: &dyn Fn(&[f64]) -> f64| -> Vec<(f64, f64)> {
        rows.iter().step_by(every).map(|r| (r[0], f(r))).collect()
    };
    svg_series(
        &out.join("port_energy.svg"),
        "haptic port: observed energy E (J) and passivity damping alpha (N s/m)",
        &[
            ("E (J)", "#1f77b4", pick(&|r| r[8])),
            ("alpha (N s/m)", "#d62728", pick(&|r| r[9])),
        ],
    )?;
    svg_series(
        &out.join("push.svg"),
        "push: felt vertical force (N) and depth of the operator's intent below the hand (m)",
        &[
            ("felt force z (N)", "#d62728", pick(&|r| r[7])),
            (
                "push depth (m)",
                "#2ca02c",
                pick(&|r| (r[3] - r[4]).max(0.0)),
            ),
        ],
    )?;
    let min_e = rows.iter().map(|r| r[8]).fold(f64::INFINITY, f64::min);
    let serve = read_json(&out.join("serve.json"));
    Ok(json!({
        "energy_min_j": if min_e.is_finite() { json!(min_e) } else { Value::Null },
        "energy_final_j": rows.last().map(|r| r[8]),
        "max_felt_force_n": rows.iter().map(|r| (r[5] * r[5] + r[6] * r[6] + r[7] * r[7]).sqrt()).fold(0.0, f64::max),
        "passivity": serve.get("haptic").cloned().unwrap_or(Value::Null),
        "plots": ["port_energy.svg", "push.svg"],
    }))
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
    // The drilling scenario is read first: a bad file is refused before any process starts.
    let scenario = match &a.scenario {
        Some(path) => service::drilling::DrillingScenario::from_file(path),
        None => service::drilling::DrillingScenario::default_drilling(),
    }
    .map_err(|e| bad_input(e.to_string()))?;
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
        // The floor, the workshop's table and wall, self-collision and joint limits.
        s("--contacts"),
    ];
    let device_args = vec![
        s("device-sim"),
        s("--prefix"),
        p.clone(),
        s("--summary"),
        out.join("device.json").display().to_string(),
        s("--log"),
        out.join("device.csv").display().to_string(),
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
                    super::watch::status_line(d, None)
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
    let port = port_plots(&out)?;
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
        "port": port,
        "exit_codes": { "serve": status(serve_status), "device-sim": status(device_status), "mocap": status(mocap_status) },
        "files": ["report.json", "hand.csv", "hand_error.svg", "serve.json", "device.json", "device.csv", "port_energy.svg", "push.svg", "serve.log", "device-sim.log", "mocap.log"],
    });
    let mut report = report;
    // The paper's drilling figures (Fig. 7), from the same step run in-process, guides off and on.
    eprintln!("demo: running the drilling experiment, guides off and on ...");
    let embedded = super::common::ManikinArgs {
        urdf: None,
        urdf_scale: 1.0,
        floating: false,
        stature: 1.75,
        mass: 75.0,
    };
    let drilling = super::drill_report::write(&out, &embedded, &scenario)?;
    let live_min = report["port"]["energy_min_j"]
        .as_f64()
        .unwrap_or(f64::INFINITY);
    for key in [
        "guided",
        "unguided",
        "drill_tip_axis_distance_max_m",
        "hole_position_error_m",
        "infeasible_intervals",
        "lamp_aim_error_rms_deg",
        "hand_table_min_clearance_m",
        "port_energy_min_j",
    ] {
        report[key] = drilling[key].clone();
    }
    // The lowest port energy of the live session and of the drilling runs.
    if let Some(d) = report["port_energy_min_j"].as_f64() {
        report["port_energy_min_j"] = json!(d.min(live_min));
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
