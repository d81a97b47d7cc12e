//! `manikin fk`: forward kinematics and Jacobians at given joint values, as JSON (docs/guide/commands.md, "Output formats").

use std::collections::BTreeMap;
use std::path::PathBuf;

use engine::kinematics::{Kinematics, PointJacobian};
use engine::model::{set_quat_at, JointKind};
use nalgebra::{UnitQuaternion, Vector3};
use serde_json::{json, Map, Value};

use super::bad_input;
use crate::common::ManikinArgs;

#[derive(clap::Args, Debug)]
pub struct Args {
    #[command(flatten)]
    pub manikin: ManikinArgs,
    /// JSON file `{"q": {"joint": value, ...}}`: radians or metres for scalar joints, a quaternion
    /// `[w, x, y, z]` or a rotation vector `[x, y, z]` for spherical joints. Missing joints are 0;
    /// a floating root stays at identity. Without it, every joint is 0.
    #[arg(long, value_name = "Q.json")]
    pub config: Option<PathBuf>,
    /// Links whose 6 x n Jacobian to print, comma separated.
    #[arg(long, value_name = "LINK,LINK", value_delimiter = ',')]
    pub jacobians: Vec<String>,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let model = a.manikin.load()?;
    let mut q = model.neutral();
    if let Some(path) = &a.config {
        let text = std::fs::read_to_string(path).map_err(|e| {
            bad_input(format!(
                "cannot read the configuration {}: {e}",
                path.display()
            ))
        })?;
        let v: Value = serde_json::from_str(&text).map_err(|e| {
            bad_input(format!(
                "{}: line {}, column {}: not valid JSON: {e}",
                path.display(),
                e.line(),
                e.column()
            ))
        })?;
        let entries = v.get("q").and_then(Value::as_object).ok_or_else(|| {
            bad_input(format!(
                "{}: expected an object {{\"q\": {{\"joint\": value, ...}}}}",
                path.display()
            ))
        })?;
        for (name, value) in entries {
            let where_ = || format!("{}: joint `{name}`", path.display());
            let j = model.joint_index(name).ok_or_else(|| {
                bad_input(format!(
                    "{}: the manikin has no joint of that name",
                    where_()
                ))
            })?;
            let joint = &model.joints[j];
            match joint.kind {
                JointKind::Fixed | JointKind::Floating => {
                    return Err(bad_input(format!(
                        "{}: a {:?} joint takes no value here",
                        where_(),
                        joint.kind
                    )))
                }
                JointKind::Spherical => {
                    let nums = numbers(value).ok_or_else(|| {
                        bad_input(format!(
                            "{}: expected [w, x, y, z] or [x, y, z] of finite numbers",
                            where_()
                        ))
                    })?;
                    let r = match nums.as_slice() {
                        [w, x, y, z] => {
                            let quat = nalgebra::Quaternion::new(*w, *x, *y, *z);
                            if quat.norm() < 1e-9 {
                                return Err(bad_input(format!(
                                    "{}: the quaternion has zero length",
                                    where_()
                                )));
                            }
                            UnitQuaternion::from_quaternion(quat)
                        }
                        [x, y, z] => engine::math::so3_exp(&Vector3::new(*x, *y, *z)),
                        _ => {
                            return Err(bad_input(format!(
                            "{}: expected 4 (quaternion) or 3 (rotation vector) numbers, got {}",
                            where_(),
                            nums.len()
                        )))
                        }
                    };
                    set_quat_at(&mut q, joint.q_index, &r);
                }
                _ => {
                    let x = value.as_f64().filter(|x| x.is_finite()).ok_or_else(|| {
                        bad_input(format!(
                            "{}: expected a finite number, got {value}",
                            where_()
                        ))
                    })?;
                    q[joint.q_index] = x;
                }
            }
        }
    }
    let mut kin = Kinematics::new(&model);
    kin.forward(&model, &q);
    let mut links = Map::new();
    for (l, t) in model.links.iter().zip(&kin.link_poses) {
        let r = t.rotation.to_rotation_matrix();
        let rows: Vec<Vec<f64>> = (0..3)
            .map(|i| (0..3).map(|k| r[(i, k)]).collect())
            .collect();
        links.insert(
            l.name.clone(),
            json!({"translation": t.translation.vector.as_slice(), "rotation": rows}),
        );
    }
    let mut jacobians = BTreeMap::new();
    for name in &a.jacobians {
        let l = model
            .link_index(name)
            .ok_or_else(|| bad_input(format!("--jacobians: the manikin has no link `{name}`")))?;
        let mut jac = PointJacobian::for_link(&model, l);
        kin.point_jacobian(&model, &kin.link_poses[l].translation.vector, &mut jac);
        let dense = jac.dense(model.nv);
        let rows: Vec<Vec<f64>> = (0..6)
            .map(|r| dense.iter().map(|c| c[r]).collect())
            .collect();
        jacobians.insert(name.clone(), rows);
    }
    let out =
        json!({"joint_order": model.velocity_names(), "links": links, "jacobians": jacobians});
    println!("{}", serde_json::to_string_pretty(&out)?);
    Ok(())
}

fn numbers(v: &Value) -> Option<Vec<f64>> {
    v.as_array()?
        .iter()
        .map(|x| x.as_f64().filter(|x| x.is_finite()))
        .collect()
}
