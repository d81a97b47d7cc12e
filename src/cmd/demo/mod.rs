//! `manikin demo`: the main job on embedded defaults. Starts the service (with the workshop's
//! contacts), a simulated exoskeleton and the mocap bridge as three processes (this same binary),
//! shows a live status line, stops them after the scenario, and writes `DIR/report.json` with
//! `DIR/hand.csv`, `DIR/hand_error.svg`, the haptic port's `port_energy.svg` and `push.svg`, then
//! the drilling experiment's figures (in-process), with the energy ledgers of the drilling runs and
//! of the Fig. 9 lean (`energy_ledger`, `energy_ledger.svg`), and last the drilling task's
//! assessment at five statures (`assessment`, `DIR/assess.md`: "can a worker do it?").
//!
//! The live session is issue 5's push: `device-sim`'s operator lifts the exoskeleton-worn right hand
//! over the workshop table and pushes it down onto the top (see [`TablePush`]) while the demo's
//! mocap script holds the body. From the live AvatarState, WrenchCommand and Diagnostics streams
//! the demo records the felt force, the hand skin's clearance to the table and the port's energy,
//! and reports them under `push`.

mod drill;
mod live;
mod push;
mod transparency;
mod worn;

use std::path::{Path, PathBuf};

use anyhow::Context;
use client::Domain;
use serde_json::{json, Value};
use service::config::{Clock, Wake};

use super::bad_input;
use crate::plot::{panels_plot, Panel, Series};
use push::{port_plots, push_report, TablePush};

#[derive(clap::Args, Debug, Clone)]
pub struct Args {
    /// Instance name (iceoryx2 domain and service-name root) for the three processes.
    #[arg(long, value_name = "NAME", default_value = "manikin")]
    pub prefix: String,
    /// Length of the live session, s; longer, up to twice as long, while device-sim's operator has
    /// not yet finished the push on its own clock (a slow start or a stalled driver).
    #[arg(long, value_name = "S", default_value_t = 10.0)]
    pub duration: f64,
    /// Folder of the report.
    #[arg(long, value_name = "DIR", default_value = "manikin-report")]
    pub out: PathBuf,
    /// Clocking of the service (`serve --clock`).
    #[arg(long, value_name = "MODE", value_enum, default_value_t = Clock::Timer)]
    pub clock: Clock,
    /// Wake-up strategy of the service (`serve --wake`).
    #[arg(long, value_name = "MODE", value_enum, default_value_t = Wake::Hybrid)]
    pub wake: Wake,
    /// No live status line.
    #[arg(long)]
    pub quiet: bool,
    /// Drilling scenario file (TOML: hole, per control point tool, skin and guides); default: the
    /// embedded `default_drilling.toml`.
    #[arg(long, value_name = "FILE")]
    pub scenario: Option<PathBuf>,
    /// Also start `manikin view` during the live session and print its address (open it in a
    /// browser to watch the manikin).
    #[arg(long)]
    pub view: bool,
    /// Address of the view's page with --view.
    #[arg(long, value_name = "ADDR:PORT", default_value = "127.0.0.1:8080")]
    pub view_bind: String,
}

/// `hand_error.svg`: the right hand's position error and the device's force over the live session,
/// from the rows of hand.csv (`(t_s, error m, force N)`).
fn hand_plot(samples: &[(f64, f64, f64)], path: &Path) -> anyhow::Result<()> {
    let t_max = samples.last().map_or(1.0, |s| s.0).max(1e-3);
    let e_max = samples.iter().map(|s| s.1).fold(1e-6, f64::max);
    let f_max = samples.iter().map(|s| s.2).fold(1e-6, f64::max);
    panels_plot(
        path,
        &format!(
            "right hand: position error (max {:.1} mm) and device force (max {f_max:.1} N) over {t_max:.1} s",
            e_max * 1e3
        ),
        "time (s)",
        &[
            Panel {
                y_label: "position error (mm)",
                series: vec![Series {
                    name: "right hand's position error",
                    points: samples.iter().map(|s| (s.0, s.1 * 1e3)).collect(),
                }],
            },
            Panel {
                y_label: "device force (N)",
                series: vec![Series {
                    name: "coupling force on the right hand",
                    points: samples.iter().map(|s| (s.0, s.2)).collect(),
                }],
            },
        ],
    )
}

fn read_json(path: &Path) -> Value {
    std::fs::read_to_string(path)
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .unwrap_or(Value::Null)
}

/// The statures the demo assesses its drilling task at (m).
const ASSESS_STATURES: [f64; 5] = [1.50, 1.62, 1.75, 1.88, 1.95];
/// The drill's mass in the right hand (kg): a cordless drill with its battery.
const DRILL_KG: f64 = 2.0;
/// The lamp's mass in the left hand (kg).
const LAMP_KG: f64 = 0.5;

pub fn run(a: Args) -> anyhow::Result<()> {
    if !(a.duration.is_finite() && a.duration > 0.0) {
        return Err(bad_input(format!(
            "--duration {} must be a positive number of seconds",
            a.duration
        )));
    }
    // The drilling scenario is read first: a bad file is refused before any process starts.
    let scenario = match &a.scenario {
        Some(path) => engine::scenario::drilling::DrillingScenario::from_file(path),
        None => engine::scenario::drilling::DrillingScenario::default_drilling(),
    }
    .map_err(|e| bad_input(e.to_string()))?;
    let domain = Domain::new(&a.prefix).map_err(|e| bad_input(e.to_string()))?;
    std::fs::create_dir_all(&a.out)
        .with_context(|| format!("creating the report folder {}", a.out.display()))?;
    let out = a.out.canonicalize().unwrap_or(a.out.clone());
    // The embedded manikin, as the three processes load it by default.
    let embedded = crate::common::ManikinArgs::embedded();
    let push = TablePush::plan(&embedded)?;
    client::signal::install_termination_handler();
    let live = live::session(&a, &out, domain, &push, &embedded)?;
    let samples = &live.samples;

    hand_plot(samples, &out.join("hand_error.svg"))?;
    let port = port_plots(&out, &live.log)?;
    let push_section = push_report(&out, &push, &live.log)?;
    // Free-air felt force against hand speed, in-process (the service's tick and exo_sim).
    let transparency_section = transparency::write(&out, &embedded)?;
    let worn_section = worn::write(&out, &embedded)?;
    let n = samples.len().max(1) as f64;
    let rms = (samples.iter().map(|s| s.1 * s.1).sum::<f64>() / n).sqrt();
    let max_err = samples.iter().map(|s| s.1).fold(0.0, f64::max);
    let max_force = samples.iter().map(|s| s.2).fold(0.0, f64::max);
    let status = |s: Option<std::process::ExitStatus>| s.map_or(Value::Null, |s| json!(s.code()));
    let report = json!({
        "scenario": "live: exoskeleton on the right hand (device-sim's operator pushes it onto the workshop table), the demo's mocap script through the bridge (--live stdin) holding the pelvis, head and feet, the left hand (lamp) circling; then the drilling experiment in-process",
        "prefix": a.prefix,
        "duration_s": a.duration,
        "clock": a.clock,
        "wake": a.wake,
        "ended_early_because": live.exited.as_ref().map(|n| format!("`manikin {n}` exited")),
        "hand": {
            "samples": samples.len(),
            "rms_error_m": rms,
            "max_error_m": max_err,
            "max_coupling_force_n": max_force,
        },
        "service": read_json(&out.join("serve.json")),
        "service_last_live_diagnostics": live.last_diag.map(|d| service::diagnostics::diagnostics_json(&d)),
        "device": read_json(&out.join("device.json")),
        "port": port,
        "push": push_section,
        "transparency": transparency_section,
        "worn": worn_section,
        "exit_codes": { "serve": status(live.serve_status), "device-sim": status(live.device_status), "mocap": status(live.mocap_status) },
        "files": ["report.json", "hand.csv", "hand_error.svg", "serve.json", "device.json", "device.csv", "port_energy.svg", "push.svg", "transparency.svg", "worn.svg", "serve.log", "device-sim.log", "mocap.log", "session.mcap", "record.log", "assess.md"],
    });
    let mut report = report;
    // The paper's drilling figures (Fig. 7), from the same step run in-process, guides off and on.
    eprintln!("demo: running the drilling experiment, guides off and on ...");
    let drilling = drill::write(&out, &embedded, &scenario)?;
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
        "energy_ledger",
    ] {
        report[key] = drilling[key].clone();
    }
    // The lowest port energy of the live session and of the drilling runs.
    if let Some(d) = report["port_energy_min_j"].as_f64() {
        report["port_energy_min_j"] = json!(d.min(live_min));
    }
    report["drilling"] = drilling;
    // "Can a worker do it?": the guided drilling run at five statures, the drill and the lamp in
    // the hands.
    eprintln!("demo: assessing the drilling task at five statures ...");
    let with = (
        engine::assess::strength::StrengthTable::embedded(),
        engine::assess::strength::Population::Female,
        engine::assess::TaskConditions {
            hand_load_kg: [LAMP_KG, DRILL_KG],
            repeated: false,
        },
    );
    let list: Vec<(String, f64)> = ASSESS_STATURES
        .iter()
        .map(|h| (format!("{h:.2} m"), *h))
        .collect();
    let rows = crate::common::drilling_assessments(&scenario, &with, &list)?;
    let doc = json!({
        "task": "the demo's drilling task, guides on",
        "loads": [format!("left_hand={LAMP_KG}"), format!("right_hand={DRILL_KG}")],
        "population": "female",
        "statures": rows,
    });
    let md = crate::common::assessment_markdown(&doc);
    std::fs::write(out.join("assess.md"), &md)?;
    eprint!("{md}");
    report["assessment"] = doc;
    std::fs::write(
        out.join("report.json"),
        serde_json::to_string_pretty(&report)?,
    )?;
    println!("{}", out.display());
    if let Some(n) = &live.exited {
        anyhow::bail!(
            "`manikin {n}` exited before the end of the scenario; see {}",
            out.join(format!("{n}.log")).display()
        );
    }
    Ok(())
}
