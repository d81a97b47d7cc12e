//! Forward kinematics and Jacobians of `human36.urdf` against Pinocchio 4.1.0 (fixed base), every
//! case, every link, every listed Jacobian, to 1e-9 (tests/data/human36_kinematics.json).

#![allow(clippy::unwrap_used)] // a failed unwrap in a test is a failed test

use std::path::PathBuf;

use engine::kinematics::{Kinematics, PointJacobian};
use engine::model::urdf::load_urdf_file;
use testkit::figure;

fn data(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../tests/data")
        .join(name)
}

#[test]
fn human36_matches_pinocchio_to_1e9() {
    let model = load_urdf_file(&data("human36.urdf")).expect("human36 loads");
    let text = std::fs::read_to_string(data("human36_kinematics.json")).expect("oracle file");
    let oracle: serde_json::Value = serde_json::from_str(&text).expect("oracle json");
    let order: Vec<String> = oracle["joint_order"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap().to_string())
        .collect();
    assert_eq!(
        order,
        model.velocity_names(),
        "column order differs from Pinocchio's"
    );
    let mut kin = Kinematics::new(&model);
    let cases = oracle["cases"].as_array().unwrap();
    assert_eq!(cases.len(), 12);
    let (mut worst_pose, mut worst_jac, mut n_links, mut n_jac) = (0.0f64, 0.0f64, 0, 0);
    for (ci, case) in cases.iter().enumerate() {
        let mut q = model.neutral();
        for (name, v) in case["q"].as_object().unwrap() {
            let j = model
                .joint_index(name)
                .unwrap_or_else(|| panic!("joint {name} not in model"));
            q[model.joints[j].q_index] = v.as_f64().unwrap();
        }
        kin.forward(&model, &q);
        for (lname, lv) in case["links"].as_object().unwrap() {
            let l = model
                .link_index(lname)
                .unwrap_or_else(|| panic!("link {lname} not in model"));
            let t = &kin.link_poses[l];
            let r = t.rotation.to_rotation_matrix();
            for k in 0..3 {
                let d = (t.translation.vector[k] - lv["translation"][k].as_f64().unwrap()).abs();
                worst_pose = worst_pose.max(d);
                for c in 0..3 {
                    let d = (r[(k, c)] - lv["rotation"][k][c].as_f64().unwrap()).abs();
                    worst_pose = worst_pose.max(d);
                }
            }
            n_links += 1;
        }
        for (lname, jv) in case["jacobians"].as_object().unwrap() {
            let l = model.link_index(lname).unwrap();
            let mut jac = PointJacobian::for_link(&model, l);
            kin.point_jacobian(
                &model,
                &kin.link_poses[l].translation.vector.clone(),
                &mut jac,
            );
            let dense = jac.dense(model.nv);
            let rows = jv.as_array().unwrap();
            assert_eq!(rows.len(), 6);
            for (r, row) in rows.iter().enumerate() {
                for (c, v) in row.as_array().unwrap().iter().enumerate() {
                    let d = (dense[c][r] - v.as_f64().unwrap()).abs();
                    assert!(
                        d < 1e-9,
                        "case {ci} link {lname} J[{r}][{c}] differs by {d}"
                    );
                    worst_jac = worst_jac.max(d);
                }
            }
            n_jac += 1;
        }
        assert!(worst_pose < 1e-9, "case {ci}: pose differs by {worst_pose}");
    }
    println!("{n_links} link poses, {n_jac} Jacobians: worst pose error {worst_pose:.2e}, worst Jacobian error {worst_jac:.2e}");
    figure!("oracle.fk_pose_err", format!("{worst_pose:.1e}"));
    figure!("oracle.fk_jacobian_err", format!("{worst_jac:.1e}"));
    assert_eq!(n_links, 12 * 37);
    assert_eq!(n_jac, 12 * 5);
}
