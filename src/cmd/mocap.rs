//! `manikin mocap`: the mocap bridge process, built on `client::MocapSource`. This build publishes a
//! SCRIPTED trajectory (no file formats yet): the pelvis sways, the head follows, the left hand (the
//! lamp) moves in a slow circle and the feet stay planted, all around the manikin's initial pose.

use std::path::PathBuf;

use client::clock::{monotonic_ns, sleep_until_ns};
use client::{Domain, MocapSource};
use nalgebra::{Isometry3, Vector3};
use shm_types::{point, Pose, TrackedPoint};

use super::bad_input;
use super::common::ManikinArgs;

#[derive(clap::Args, Debug, Clone)]
#[command(
    about = "A mocap bridge process. This build replays a SCRIPTED trajectory (pelvis sway, lamp circle, planted feet); motion files are not read yet",
    long_about = None
)]
pub struct Args {
    /// Motion file to replay. Not supported yet by this build: leave it out to publish the
    /// scripted trajectory.
    #[arg(value_name = "FILE")]
    pub file: Option<PathBuf>,
    /// Instance name (iceoryx2 domain and service-name root).
    #[arg(long, value_name = "NAME", default_value = "manikin")]
    pub prefix: String,
    #[command(flatten)]
    pub manikin: ManikinArgs,
    /// Publish rate, Hz.
    #[arg(long, value_name = "HZ", default_value_t = 120.0)]
    pub rate_hz: f64,
    /// Repeat the motion (the scripted trajectory is periodic and always repeats).
    #[arg(long = "loop")]
    pub repeat: bool,
    /// Stop after this many seconds (default: until SIGINT/SIGTERM).
    #[arg(long, value_name = "S")]
    pub duration: Option<f64>,
    /// Print nothing.
    #[arg(long)]
    pub quiet: bool,
}

fn tracked(id: u32, p: Vector3<f64>, v: Vector3<f64>, base: &Isometry3<f64>) -> TrackedPoint {
    let q = base.rotation.coords;
    TrackedPoint {
        point: id,
        reserved: 0,
        pose: Pose {
            position_m: [p.x, p.y, p.z],
            rotation_xyzw: [q[0], q[1], q[2], q[3]],
        },
        twist: [v.x, v.y, v.z, 0.0, 0.0, 0.0],
        weight: 1.0,
    }
}

/// The scripted frame at time `t` (s): targets around the initial poses.
fn scripted(t: f64, starts: &[(u32, Isometry3<f64>)], out: &mut Vec<TrackedPoint>) {
    out.clear();
    let two_pi = 2.0 * std::f64::consts::PI;
    for (id, base) in starts {
        let p0 = base.translation.vector;
        let (dp, dv) = match *id {
            point::PELVIS | point::HEAD => {
                let w = two_pi * 0.25;
                let a = if *id == point::PELVIS { 0.01 } else { 0.015 };
                (
                    Vector3::new(0.0, a * (w * t).sin(), 0.0),
                    Vector3::new(0.0, a * w * (w * t).cos(), 0.0),
                )
            }
            point::LEFT_HAND => {
                let w = two_pi * 0.2;
                let r = 0.05;
                (
                    Vector3::new(0.0, r * (w * t).sin(), r * ((w * t).cos() - 1.0)),
                    Vector3::new(0.0, r * w * (w * t).cos(), -r * w * (w * t).sin()),
                )
            }
            _ => (Vector3::zeros(), Vector3::zeros()),
        };
        out.push(tracked(*id, p0 + dp, dv, base));
    }
}

pub fn run(a: Args) -> anyhow::Result<()> {
    if let Some(f) = &a.file {
        return Err(bad_input(format!(
            "{}: this build of `manikin mocap` does not read motion files yet; run it without FILE to publish the scripted trajectory",
            f.display()
        )));
    }
    if !(a.rate_hz.is_finite() && a.rate_hz > 0.0 && a.rate_hz <= 10_000.0) {
        return Err(bad_input(format!(
            "--rate-hz {} must be in (0, 10000]",
            a.rate_hz
        )));
    }
    // The exoskeleton drives the right hand; mocap drives the other points it knows.
    let starts: Vec<(u32, Isometry3<f64>)> = super::serve::initial_points(&a.manikin)?
        .into_iter()
        .filter_map(|(n, p)| point::id_of(&n).map(|id| (id, p)))
        .filter(|(id, _)| *id != point::RIGHT_HAND)
        .collect();
    let domain = Domain::new(&a.prefix).map_err(|e| bad_input(e.to_string()))?;
    client::signal::install_termination_handler();
    let mut source = MocapSource::attach(&domain)?;
    if !a.quiet {
        eprintln!(
            "manikin mocap: publishing the scripted trajectory ({} points) at {} Hz on --prefix {}",
            starts.len(),
            a.rate_hz,
            a.prefix
        );
    }
    let period_ns = (1e9 / a.rate_hz).round() as u64;
    let t0 = monotonic_ns();
    let end = a.duration.map(|d| t0 + (d * 1e9) as u64);
    let mut frame = Vec::with_capacity(starts.len());
    let mut k: u64 = 0;
    let mut next_cleanup = t0 + 1_000_000_000;
    while !client::signal::termination_requested() && end.is_none_or(|e| monotonic_ns() < e) {
        let t_ns = k * period_ns;
        sleep_until_ns(t0 + t_ns);
        scripted(t_ns as f64 * 1e-9, &starts, &mut frame);
        source.publish(t_ns, &frame)?;
        k += 1;
        let now = monotonic_ns();
        if now >= next_cleanup {
            next_cleanup = now + 1_000_000_000;
            source.cleanup_dead_nodes();
        }
        // No catch-up after a stall: resume from now.
        if now > t0 + k * period_ns + 10 * period_ns {
            k = (now - t0) / period_ns + 1;
        }
    }
    Ok(())
}
