//! `manikin serve`: the service alone. Reads its configuration (`service::config`: the flags and
//! `--config`), opens the instance's iceoryx2 services (refusing a second service of the same
//! `--prefix`), prepares the process for real time, then runs the 1 kHz loop (`service::runloop`)
//! until SIGINT/SIGTERM or `--duration`, and prints a JSON summary.

use std::path::PathBuf;

use anyhow::Context;
use service::config::{Configured, ServiceConfig};
use service::diagnostics;
use service::runloop;

use super::bad_input;

#[derive(clap::Args, Debug, Clone)]
pub struct Args {
    #[command(flatten)]
    pub service: ServiceConfig,
    /// A JSON file of settings: any of the flags above by its name with underscores
    /// (`"max_force_n": 30`), and the step's keys only a file sets: `{"points": {"left_foot":
    /// {"stiffness_scale": 2, "damping_scale": 2}}, "gravity": false, "joint_limits": true,
    /// "self_collision": true, "feasibility": {"error_m": 0.03, "error_rad": 0.3, "after_ms":
    /// 100}}` (every key optional; the last three apply with --contacts or --scene). A flag given
    /// on the command line wins over the file.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Also write the JSON summary to this file.
    #[arg(long, value_name = "FILE")]
    pub summary: Option<PathBuf>,
    /// Print nothing but the summary.
    #[arg(long)]
    pub quiet: bool,
}

/// The configuration serve runs with: the flags, and `--config`'s keys that no flag in `given`
/// (the ids of the flags on the command line) set.
/// Returns it with what serve runs, built; a refusal from the build names the file and the line
/// when the file set the key.
pub fn configuration(a: &Args, given: &[String]) -> anyhow::Result<(ServiceConfig, Configured)> {
    let Some(path) = &a.config else {
        let built = a.service.build()?;
        return Ok((a.service.clone(), built));
    };
    let text = std::fs::read_to_string(path).map_err(|e| {
        bad_input(format!(
            "cannot read the configuration {}: {e}",
            path.display()
        ))
    })?;
    let file = path.display().to_string();
    let c = ServiceConfig::with_file(
        &a.service,
        &|key| given.iter().any(|g| g == key),
        &file,
        &text,
    )?;
    let built = c.build().map_err(|e| e.located(&file, &text))?;
    Ok((c, built))
}

/// Runs `serve` with the flags `a`, of which `given` were on the command line.
pub fn run(a: Args, given: &[String]) -> anyhow::Result<()> {
    let (
        service,
        Configured {
            controller,
            run: config,
            calibration,
        },
    ) = configuration(&a, given)?;
    let step_json = diagnostics::step_settings_json(controller.config());
    let config_mount = config.haptic.mount;
    if service.duration == Some(0.0) {
        // Everything is loaded and checked (`ServiceConfig::build` validated every value); nothing
        // is attached.
        if !a.quiet {
            eprintln!("manikin serve: --duration 0: the model, files and settings are valid");
        }
        return Ok(());
    }
    shm_types::ipc::signal::install_termination_handler();
    let prepared = runloop::prepare(controller, config).map_err(|e| match e {
        runloop::RunError::Config(m) => bad_input(m),
        other => anyhow::Error::new(other),
    })?;
    if !a.quiet {
        for m in &prepared.realtime().messages {
            eprintln!("manikin serve: {m}");
        }
        eprintln!(
            "manikin serve: running, --prefix {} --clock {:?} --wake {:?} at {} Hz; SIGINT or SIGTERM stops",
            service.prefix, service.clock, service.wake, service.rate_hz
        );
    }
    let summary = prepared.run();
    let mut json =
        diagnostics::summary_json(&summary, &step_json, &calibration, config_mount.as_ref());
    if let (Some(o), Ok(c)) = (json.as_object_mut(), serde_json::to_value(&service)) {
        // What the service ran with, as it published it.
        o.insert("config".into(), c);
    }
    let text = serde_json::to_string_pretty(&json)?;
    if let Some(path) = &a.summary {
        std::fs::write(path, &text)
            .with_context(|| format!("writing the summary {}", path.display()))?;
    }
    println!("{text}");
    Ok(())
}
