//! `manikin model`: writes the embedded anthropometric manikin as URDF, or rewrites a URDF file
//! (scaled with `--urdf-scale`) as the loader reads it.

use std::io::Write as _;
use std::path::PathBuf;

use anyhow::Context as _;
use engine::model::anthropometry::{self, AnthropometryError};
use engine::model::urdf;
use engine::model::Model;

use crate::cmd::bad_input;
use crate::common::ManikinArgs;

#[derive(clap::Args)]
#[command(
    after_help = "Examples:\n  manikin model --stature 1.60 --mass 70 --out m.urdf\n  \
                        manikin model --urdf deepmimic_humanoid.urdf --urdf-scale 0.25 --out small.urdf"
)]
pub struct Args {
    /// The manikin: generated from --stature and --mass, or read from --urdf (and written back as
    /// loaded: collision shapes, masses, centres of mass, joints and limits; meshes and inertia
    /// tensors are dropped).
    #[command(flatten)]
    pub manikin: ManikinArgs,
    /// Where to write the URDF; standard output when absent or `-`.
    #[arg(long, value_name = "FILE")]
    pub out: Option<PathBuf>,
    /// Print a JSON summary (links, joints, degrees of freedom, mass, skin height) instead of the
    /// URDF when the URDF goes to standard output, or besides writing it to --out.
    #[arg(long)]
    pub summary: bool,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let m = &a.manikin;
    let (text, model) = match &m.urdf {
        Some(_) => {
            let model = m.load()?;
            (urdf::write_urdf(&model), model)
        }
        None => {
            if m.urdf_scale != 1.0 {
                return Err(bad_input(format!(
                    "--urdf-scale {} scales a --urdf file; for a smaller or larger embedded manikin use --stature",
                    m.urdf_scale
                )));
            }
            let text =
                anthropometry::default_manikin_urdf(m.stature, m.mass).map_err(|e| match e {
                    AnthropometryError::Stature(_) | AnthropometryError::Mass(_) => {
                        bad_input(e.to_string())
                    }
                    other => anyhow::Error::new(other),
                })?;
            // The manikin as the service uses it (with its floating root), for the summary.
            (text, m.load()?)
        }
    };
    let to_stdout = a.out.as_ref().is_none_or(|p| p.as_os_str() == "-");
    if to_stdout {
        let out = if a.summary {
            format!("{}\n", summary(&model))
        } else {
            text
        };
        std::io::stdout()
            .lock()
            .write_all(out.as_bytes())
            .context("cannot write to standard output")?;
        return Ok(());
    }
    let path = a.out.as_deref().unwrap_or(std::path::Path::new("-"));
    std::fs::write(path, &text).with_context(|| format!("cannot write `{}`", path.display()))?;
    if a.summary {
        println!("{}", summary(&model));
    }
    match &m.urdf {
        None => eprintln!(
            "wrote {}: the default manikin, stature {} m, mass {} kg, {} degrees of freedom with its floating root",
            path.display(),
            m.stature,
            m.mass,
            model.nv
        ),
        Some(src) => eprintln!(
            "wrote {}: `{}` scaled by {}, {} links, {} joints, {} degrees of freedom, {} kg",
            path.display(),
            src.display(),
            m.urdf_scale,
            model.links.len(),
            model.joints.len(),
            model.nv,
            model.mass()
        ),
    }
    Ok(())
}

/// Links, joints, degrees of freedom, mass and the skin's height at neutral, as JSON.
fn summary(model: &Model) -> serde_json::Value {
    let (lo, hi) = skin_height_range(model);
    serde_json::json!({
        "name": model.name,
        "links": model.links.len(),
        "joints": model.joints.len(),
        "nq": model.nq,
        "nv": model.nv,
        "mass_kg": model.mass(),
        "skin_height_m": if hi >= lo { serde_json::json!(hi - lo) } else { serde_json::Value::Null },
        "joint_names": model.joints.iter().map(|j| j.name.clone()).collect::<Vec<_>>(),
        "velocity_names": model.velocity_names(),
    })
}

/// Lowest and highest z of the skin at the neutral posture with the root at identity.
fn skin_height_range(model: &Model) -> (f64, f64) {
    use engine::model::SkinShape;
    use nalgebra::{Point3, Vector3};
    let mut poses = vec![engine::model::Pose::identity(); model.links.len()];
    for j in &model.joints {
        let parent = poses
            .get(j.parent_link)
            .copied()
            .unwrap_or_else(engine::model::Pose::identity);
        if let Some(p) = poses.get_mut(j.child_link) {
            *p = parent * j.origin;
        }
    }
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    let mut see = |z: f64| {
        lo = lo.min(z);
        hi = hi.max(z);
    };
    for (l, pose) in model.links.iter().zip(&poses) {
        for sh in &l.skin {
            match *sh {
                SkinShape::Capsule { a, b, radius } => {
                    for p in [a, b] {
                        let z = pose.transform_point(&Point3::from(p)).z;
                        see(z - radius);
                        see(z + radius);
                    }
                }
                SkinShape::Sphere { center, radius } => {
                    let z = pose.transform_point(&Point3::from(center)).z;
                    see(z - radius);
                    see(z + radius);
                }
                SkinShape::Cuboid {
                    pose: bp,
                    half_extents: e,
                } => {
                    for k in 0..8 {
                        let c = Vector3::new(
                            if k & 1 == 0 { -e.x } else { e.x },
                            if k & 2 == 0 { -e.y } else { e.y },
                            if k & 4 == 0 { -e.z } else { e.z },
                        );
                        see((pose * bp).transform_point(&Point3::from(c)).z);
                    }
                }
                SkinShape::Cylinder {
                    pose: cp,
                    radius,
                    half_length,
                } => {
                    let w = pose * cp;
                    let axis = w.rotation * Vector3::z();
                    // The rim's vertical reach is radius * |sin| of the axis tilt.
                    let rim = radius * (1.0 - axis.z * axis.z).max(0.0).sqrt();
                    for s in [-half_length, half_length] {
                        let z = w.transform_point(&Point3::new(0.0, 0.0, s)).z;
                        see(z - rim);
                        see(z + rim);
                    }
                }
            }
        }
    }
    (lo, hi)
}
