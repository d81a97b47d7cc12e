//! `manikin watch`: live status of a running service from its Diagnostics (rates, step time and
//! lateness percentiles, energy, warnings) and its AvatarState (control points that are
//! infeasible, with the reason, or whose mocap target is held); `--once --json` prints one
//! snapshot and exits.

use std::io::Write;
use std::time::Duration;

use client::{Domain, Reader};
use serde_json::Value;
use service::diagnostics::{diagnostics_json, points_json, status_line};
use shm_types::{AvatarState, Diagnostics};

#[derive(clap::Args, Debug, Clone)]
pub struct Args {
    /// Instance name (iceoryx2 domain and service-name root) of the service to watch.
    #[arg(long, value_name = "NAME", default_value = "manikin")]
    pub prefix: String,
    /// Print one snapshot and exit.
    #[arg(long)]
    pub once: bool,
    /// Print JSON instead of a status line.
    #[arg(long)]
    pub json: bool,
    /// Refresh interval of the live screen, ms.
    #[arg(long, value_name = "MS", default_value_t = 500)]
    pub interval_ms: u64,
    /// How long to wait for the first Diagnostics, ms.
    #[arg(long, value_name = "MS", default_value_t = 3000)]
    pub timeout_ms: u64,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let domain = Domain::new(&a.prefix).map_err(|e| super::bad_input(e.to_string()))?;
    client::signal::install_termination_handler();
    let mut reader = Reader::<Diagnostics>::diagnostics(&domain)?;
    // The avatar stream is optional (an older service, or one without it): watch still shows
    // the diagnostics.
    let mut avatars = Reader::<AvatarState>::avatar(&domain).ok();
    let mut avatar = |wait: bool| -> Option<AvatarState> {
        let r = avatars.as_mut()?;
        let got = if wait {
            r.wait_latest(Duration::from_millis(200), Duration::from_millis(5))
        } else {
            r.latest()
        };
        match got {
            Ok(Some(a)) => Some(a),
            _ => r.last().copied(),
        }
    };
    let snapshot = |d: &Diagnostics, a: Option<&AvatarState>| -> Value {
        let mut j = diagnostics_json(d);
        if let (Some(o), Some(a)) = (j.as_object_mut(), a) {
            o.insert("points".into(), points_json(a));
        }
        j
    };
    let poll = Duration::from_millis(5);
    let first = reader.wait_latest(Duration::from_millis(a.timeout_ms), poll)?;
    let Some(mut d) = first else {
        anyhow::bail!(
            "no Diagnostics from a manikin service with --prefix {:?} within {} ms: is `manikin serve --prefix {}` running?",
            a.prefix,
            a.timeout_ms,
            a.prefix
        );
    };
    if a.once {
        let av = avatar(true);
        if a.json {
            println!(
                "{}",
                serde_json::to_string_pretty(&snapshot(&d, av.as_ref()))?
            );
        } else {
            println!("{}", status_line(&d, av.as_ref()));
        }
        return Ok(());
    }
    let mut out = std::io::stdout();
    while !client::signal::termination_requested() {
        let av = avatar(false);
        if a.json {
            writeln!(out, "{}", snapshot(&d, av.as_ref()))?;
        } else {
            write!(out, "\r\x1b[2K{}", status_line(&d, av.as_ref()))?;
        }
        out.flush()?;
        std::thread::sleep(Duration::from_millis(a.interval_ms.max(10)));
        match reader.latest()? {
            Some(n) => d = n,
            None => match reader.wait_latest(Duration::from_millis(a.timeout_ms), poll)? {
                Some(n) => d = n,
                None => {
                    writeln!(out)?;
                    anyhow::bail!(
                        "the service with --prefix {:?} stopped publishing Diagnostics",
                        a.prefix
                    );
                }
            },
        }
    }
    writeln!(out)?;
    Ok(())
}
