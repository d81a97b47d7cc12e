//! Coulomb friction against an external oracle: MuJoCo 4.2's box slide
//! (`tests/data/mujoco_box_slide.json`, written by `scripts/mujoco-friction-oracle.py`, which says
//! how to reproduce it). A 0.2 x 0.2 x 0.1 m box of 10 kg on a floor at μ = 0.6, under gravity, is
//! pushed through its centre by a constant horizontal force at θ = 0°, 30° and 45° to the x axis,
//! at 0.5, 0.8 and 1.5 times μmg. Here the same box is a one-link URDF on a floating root, pushed
//! by a control point's spring whose target is re-placed every step at `F / k` ahead of it (a
//! constant force), for the same 1 s after it has settled.
//!
//! MuJoCo is second order with soft contacts, this step first order with hard ones, so their
//! speeds differ; what friction decides is the same: whether the box sticks or slides, and the
//! contact forces (`F/mg` of the normal while it sticks; μ at each contact while it slides).
//! Against MuJoCo's elliptic (circular) cone eight of the nine cases agree. Against its pyramidal
//! cone, whose four edges are fixed along x and y (`μ/√2` on a diagonal), the cases along x agree,
//! and at 30° with 0.8 μmg its smaller cone slides where this step's, turned to each contact's last
//! friction force, holds.
//!
//! Known limits, asserted as they are. Pushed at 45° with 0.8 μmg, which a circular cone holds,
//! the box slides here: its first step meets the fixed basis's diagonal (0.71 μ) and slides, and a
//! pyramid turned to its last force keeps any vertex within 45° of the slip (that vertex stays the
//! most dissipative one), so it never turns to hold. And in a diagonal slide every corner pushes μ
//! times its load but along that vertex, not against the slip, so the net friction falls short of
//! μ (the figure `friction.box_slide_net_short`, as low as MuJoCo's fixed pyramid at 45°).
//! Turning a sliding contact's pyramid against its slip (half way from its last force) fixes all
//! three, but put the pressed hand's force 18 % short of μN at its worst step (`friction.rs`): not
//! done yet.

#![allow(clippy::unwrap_used)] // a failed unwrap in a test is a failed test

use engine::contact::collision::ContactOther;
use engine::contact::constraints::ConstraintConfig;
use engine::contact::scene::Scene;
use engine::control::ControlPointSpec;
use engine::math::Vec6;
use engine::model::urdf::{load_urdf_str_with, LoadOptions};
use engine::model::Pose;
use engine::step::{Controller, StepConfig, Target};
use nalgebra::{Isometry3, Translation3, Vector3};
use serde_json::Value;
use testkit::figure;

const MU: f64 = 0.6;
const MASS: f64 = 10.0;
const G: f64 = 9.81;
/// The push spring's translational stiffness (N/m).
const K: f64 = 1e4;

/// The box as a one-link URDF (its inertia a solid box's).
fn box_urdf() -> String {
    let (a, b, c) = (0.2f64, 0.2f64, 0.1f64);
    let i = |x: f64, y: f64| MASS * (x * x + y * y) / 12.0;
    format!(
        r#"<robot name="box"><link name="box"><inertial><mass value="{MASS}"/><inertia ixx="{}" iyy="{}" izz="{}" ixy="0" ixz="0" iyz="0"/></inertial><collision><geometry><box size="{a} {b} {c}"/></geometry></collision></link></robot>"#,
        i(b, c),
        i(a, c),
        i(a, b)
    )
}

/// What this step did with one push.
#[derive(Debug)]
struct Push {
    slid: bool,
    speed_m_per_s: f64,
    tangential_over_normal: f64,
    net_over_normal: f64,
}

/// Settles the box for 0.5 s, then pushes it at `theta_deg` with `share` μmg for 1 s; measures the
/// last 0.5 s.
fn push(theta_deg: f64, share: f64) -> Push {
    let model = load_urdf_str_with(
        &box_urdf(),
        "box.urdf",
        LoadOptions {
            floating_root: true,
            ..LoadOptions::default()
        },
    )
    .unwrap();
    let link = model.link_index("box").unwrap();
    let mut cfg = StepConfig::default_for(&model);
    cfg.control_points = vec![ControlPointSpec {
        name: "box".into(),
        link: "box".into(),
        offset: Pose::identity(),
        stiffness: Vec6::new(K, K, K, 200.0, 200.0, 200.0),
        // Rotational damping in the coupling (implicit in eq. 10) keeps the box from rocking.
        coupling_damping: Vec6::new(0.0, 0.0, 0.0, 50.0, 50.0, 50.0),
    }];
    let mut q0 = model.neutral();
    q0[2] = 0.0505; // the box's centre: its bottom 0.5 mm above the floor
    cfg.q0 = Some(q0);
    cfg.gravity = Some(Vector3::new(0.0, 0.0, -G));
    let scene = Scene {
        name: "floor".into(),
        floor_height: Some(0.0),
        floor_friction: MU,
        ..Scene::empty()
    };
    cfg.constraints = Some(ConstraintConfig::with_scene(scene));
    let mut c = Controller::new(model, cfg).unwrap();
    let start = c.point_pose(0);
    let hold = Target::hold(start);
    for _ in 0..500 {
        assert!(!c.step(&[hold]).nonfinite);
    }
    let th = theta_deg.to_radians();
    let force = share * MU * MASS * G * Vector3::new(th.cos(), th.sin(), 0.0);
    let (mut speed, mut ratio, mut net_ratio, mut n) = (0.0, 0.0, 0.0, 0usize);
    for k in 0..1000 {
        let p = c.point_pose(0);
        // The spring's force is `K (x_d − x)` in translation: the target F/K ahead, the height and
        // the orientation of the start (so the spring neither lifts nor turns the box).
        let mut x = p.translation.vector + force / K;
        x.z = start.translation.vector.z;
        let target = Target::hold(Isometry3::from_parts(Translation3::from(x), start.rotation));
        let out = c.step(&[target]).clone();
        assert!(!out.nonfinite);
        if k < 500 {
            continue;
        }
        speed += out.points[0].twist.fixed_rows::<2>(0).norm();
        // While the box sticks the net tangential force is the push's, `|Σ f_t| / Σ λ_n`; while it
        // slides Coulomb's law holds at each contact, `Σ |f_t| / Σ λ_n` = μ (its corners slide in
        // slightly different directions as it turns, so their forces are not parallel: the net is
        // also kept, `net_over_normal`).
        let (mut normal, mut net, mut each) = (0.0, Vector3::zeros(), 0.0);
        for ct in c
            .contacts()
            .iter()
            .filter(|ct| ct.link == link && matches!(ct.other, ContactOther::Floor))
        {
            normal += ct.lambda;
            let [t1, t2] = ct.tangents;
            let f = t1 * (ct.friction[0] - ct.friction[1]) + t2 * (ct.friction[2] - ct.friction[3]);
            net += f;
            each += f.norm();
        }
        assert!(normal > 0.0, "the box left the floor at step {k}");
        let sliding = out.points[0].twist.fixed_rows::<2>(0).norm() > 1e-6;
        ratio += if sliding { each } else { net.norm() } / normal;
        net_ratio += net.norm() / normal;
        n += 1;
    }
    let speed = speed / n as f64;
    Push {
        // First order and hard contacts: a sticking box does not move at all.
        slid: speed > 1e-6,
        speed_m_per_s: speed,
        tangential_over_normal: ratio / n as f64,
        net_over_normal: net_ratio / n as f64,
    }
}

#[test]
fn the_box_slide_agrees_with_mujoco_where_the_cones_agree() {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../tests/data/mujoco_box_slide.json"
    );
    let doc: Value = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    let cases = doc["cases"].as_array().unwrap();
    let find = |cone: &str, theta: f64, share: f64| {
        cases
            .iter()
            .find(|c| {
                c["cone"] == cone
                    && c["theta_deg"].as_f64() == Some(theta)
                    && c["force_over_mu_weight"].as_f64() == Some(share)
            })
            .unwrap()
    };
    let (mut agree_elliptic, mut worst_net, mut total) = (0, 0.0f64, 0);
    for theta in [0.0, 30.0, 45.0] {
        for share in [0.5, 0.8, 1.5] {
            let ours = push(theta, share);
            let ell = find("elliptic", theta, share);
            let pyr = find("pyramidal", theta, share);
            println!(
                "θ {theta:>4}°, {share} μmg: here slid {} ({:.4} m/s), T/N {:.5} (net {:.5}); MuJoCo \
                 elliptic slid {} T/N {:.5}; pyramidal slid {} T/N {:.5}",
                ours.slid,
                ours.speed_m_per_s,
                ours.tangential_over_normal,
                ours.net_over_normal,
                ell["slid"],
                ell["tangential_over_normal"].as_f64().unwrap(),
                pyr["slid"],
                pyr["tangential_over_normal"].as_f64().unwrap()
            );
            total += 1;
            // The expected ratio of either: F/mg sticking, μ sliding.
            let expected = if ours.slid { MU } else { share * MU };
            assert!(
                (ours.tangential_over_normal - expected).abs() < 1e-3 * expected,
                "θ {theta}°, {share}: T/N {} where friction gives {expected}",
                ours.tangential_over_normal
            );
            // Against the circular cone: the same outcome and the same ratio.
            let ell_ratio = ell["tangential_over_normal"].as_f64().unwrap();
            let rel = (ours.tangential_over_normal - ell_ratio).abs() / ell_ratio;
            if theta == 45.0 && share == 0.8 {
                // The known limit (module doc): the first step's diagonal slides the box, and the
                // pyramid turned to its force stays on that vertex.
                assert!(
                    ours.slid && !ell["slid"].as_bool().unwrap(),
                    "θ 45°, 0.8: the known limit changed (here slid {}): update the docs",
                    ours.slid
                );
            } else {
                assert_eq!(
                    ours.slid,
                    ell["slid"].as_bool().unwrap(),
                    "θ {theta}°, {share}: MuJoCo's elliptic cone disagrees on sliding"
                );
                if !ours.slid {
                    assert!(
                        rel < 0.01,
                        "θ {theta}°, {share}: T/N {} against MuJoCo's elliptic {ell_ratio}",
                        ours.tangential_over_normal
                    );
                }
                agree_elliptic += 1;
            }
            if ours.slid {
                worst_net = worst_net.max(1.0 - ours.net_over_normal / MU);
            }
            // Against the fixed pyramid: the same along x; at 30° with 0.8 μmg its smaller cone
            // slides and this step's turned one holds.
            let pyr_slid = pyr["slid"].as_bool().unwrap();
            if theta == 30.0 && share == 0.8 {
                assert!(
                    pyr_slid && !ours.slid,
                    "θ 30°, 0.8: the fixed pyramid should slide, the turned one hold"
                );
            } else {
                assert_eq!(
                    ours.slid, pyr_slid,
                    "θ {theta}°, {share}: against the pyramid"
                );
            }
        }
    }
    figure!(
        "friction.mujoco_elliptic_agree",
        format!("{agree_elliptic} of {total}")
    );
    figure!(
        "friction.box_slide_net_short",
        format!("{:.1} %", worst_net * 100.0)
    );
}
