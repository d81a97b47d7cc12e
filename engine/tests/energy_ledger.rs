//! The step's energy ledger (issue 13, `engine::ledger`): `supplied + injected = Δstored +
//! dissipated` per step to 1e-9 of the step's largest term, with moving targets, gravity, the
//! workshop's contacts (a hand pressed into the table) and the rest posture of eq. 12-14; it
//! allocates nothing; and the contacts create no energy at rest and in the Fig. 9 lean.

#![allow(clippy::unwrap_used)] // a failed unwrap in a test is a failed test

use engine::contact::collision::ContactOther;
use engine::contact::constraints::ConstraintConfig;
use engine::control::{NullSpaceProjection, RestPosture};
use engine::math::Vec6;
use engine::model::anthropometry::{default_manikin, standing_configuration};
use engine::scenario::drilling::{DrillingScenario, LeanPath};
use engine::step::{Controller, EnergyLedger, StepConfig, Target};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use testkit::figure;

use testkit as alloc;

#[global_allocator]
static GLOBAL: testkit::Counting = testkit::Counting;

/// Index of `right_hand` among the first five default points (pelvis, head, hands, left foot).
const RIGHT_HAND: usize = 3;
/// Height of the workshop's table top (z 0.71-0.75, x 0.35-0.85).
const TABLE_TOP_Z: f64 = 0.75;

fn smooth(s: f64) -> (f64, f64) {
    let s = s.clamp(0.0, 1.0);
    (s * s * (3.0 - 2.0 * s), 6.0 * s * (1.0 - s))
}

/// The default manikin standing in the workshop, five points, gravity on, optionally the rest
/// posture of eq. 12-14 (weighted projector, as `step_alloc.rs` configures it).
fn controller(rest: bool) -> Controller {
    controller_with(rest, None)
}

/// [`controller`], with the contacts' `push_out_gap` replaced when given.
fn controller_with(rest: bool, push_out_gap: Option<f64>) -> Controller {
    let model = default_manikin(1.75, 75.0).unwrap();
    let q0 = standing_configuration(&model, 1.75);
    let mut config = StepConfig::default_for(&model);
    config.control_points.truncate(5);
    config.q0 = Some(q0.clone());
    config.gravity = Some(Vector3::new(0.0, 0.0, -9.81));
    let mut constraints = ConstraintConfig::default_workshop();
    if let Some(g) = push_out_gap {
        constraints.push_out_gap = g;
    }
    config.constraints = Some(constraints);
    if rest {
        let mut q_rest = q0;
        for j in &model.joints {
            if j.kind.is_scalar() {
                q_rest[j.q_index] += 0.2;
            }
        }
        config.rest_posture = Some(RestPosture {
            alpha: 1.0,
            stiffness: 20.0,
            q_rest,
            projection: NullSpaceProjection::Weighted,
            task_points: vec![],
            tank: None,
        });
    }
    Controller::new(model, config).unwrap()
}

/// The right hand's target path: up (0-0.75 s), over the table (0.75-1.5 s), `depth` m into the
/// top at x = 0.45 (1.5-2.5 s), then held there, sliding `slide` m in y at 0.5 Hz. Position and
/// velocity.
fn hand_path(h0: &Vector3<f64>, t: f64, depth: f64, slide: f64) -> (Vector3<f64>, Vector3<f64>) {
    let above = Vector3::new(0.45, h0.y, TABLE_TOP_Z + 0.20);
    let goal = Vector3::new(0.45, h0.y, TABLE_TOP_Z - depth);
    let up = Vector3::new(h0.x, h0.y, above.z);
    if t < 0.75 {
        let (s, ds) = smooth(t / 0.75);
        (h0 + (up - h0) * s, (up - h0) * ds / 0.75)
    } else if t < 1.5 {
        let (s, ds) = smooth((t - 0.75) / 0.75);
        (up + (above - up) * s, (above - up) * ds / 0.75)
    } else if t < 2.5 {
        let (s, ds) = smooth(t - 1.5);
        (above + (goal - above) * s, (goal - above) * ds)
    } else {
        let w = std::f64::consts::PI;
        let a = t - 2.5;
        (
            goal + Vector3::new(0.0, slide * (w * a).sin(), 0.0),
            Vector3::new(0.0, slide * w * (w * a).cos(), 0.0),
        )
    }
}

/// Sets the targets at time `t`: the other points on sinusoids (position and rotation, with their
/// twists), the right hand on [`hand_path`].
fn set_targets(targets: &mut [Target], start: &[Isometry3<f64>], t: f64, depth: f64, slide: f64) {
    for (i, tg) in targets.iter_mut().enumerate() {
        if i == RIGHT_HAND {
            let (p, v) = hand_path(&start[i].translation.vector, t, depth, slide);
            tg.pose = Isometry3::from_parts(Translation3::from(p), start[i].rotation);
            tg.twist = Vec6::new(v.x, v.y, v.z, 0.0, 0.0, 0.0);
            continue;
        }
        let f = 1.0 + 0.5 * i as f64;
        let a = 0.04;
        let (s, c) = (f * t).sin_cos();
        let d = Vector3::new(a * s, 0.5 * a * s, 0.3 * a * s);
        let dv = Vector3::new(a * f * c, 0.5 * a * f * c, 0.3 * a * f * c);
        let ang = 0.2 * s;
        tg.pose = Isometry3::from_parts(
            Translation3::from(start[i].translation.vector + d),
            UnitQuaternion::from_euler_angles(ang, 0.0, 0.0) * start[i].rotation,
        );
        tg.twist = Vec6::new(dv.x, dv.y, dv.z, 0.2 * f * c, 0.0, 0.0);
    }
}

/// What an identity run found.
#[derive(Debug, Default)]
struct Identity {
    /// Largest |residual| / (largest |term| + 1e-12) over the steps, and its step.
    worst: f64,
    worst_step: usize,
    /// Steps with active constraint rows (the feet on the floor, the hand on the table).
    active_steps: usize,
    /// Steps where the table pushes on the right hand (a hand-table contact with λ > 0).
    hand_on_table_steps: usize,
    /// Largest |residual| with one term dropped (the broken ledgers), relative.
    without_gravity: f64,
    without_contacts: f64,
    without_rest: f64,
    without_rest_stored: f64,
}

fn relative(residual: f64, l: &EnergyLedger) -> f64 {
    residual.abs() / (l.largest_term_j + 1e-12)
}

fn identity_run(rest: bool, steps: usize) -> (Identity, EnergyLedger) {
    let mut c = controller(rest);
    let np = c.point_names().len();
    assert_eq!(c.point_names()[RIGHT_HAND], "right_hand");
    let start: Vec<Isometry3<f64>> = (0..np).map(|i| c.point_pose(i)).collect();
    let mut targets: Vec<Target> = start.iter().map(|p| Target::hold(*p)).collect();
    let mut r = Identity::default();
    let hand = c.model().link_index("right_hand").unwrap();
    let table = ConstraintConfig::default_workshop()
        .scene
        .boxes
        .iter()
        .position(|b| b.name == "table_top")
        .unwrap();
    for k in 0..steps {
        let t = k as f64 * 1e-3;
        set_targets(&mut targets, &start, t, 0.03, 0.03);
        let out = c.step(&targets);
        assert!(!out.nonfinite, "step {k}");
        let active = out.constraints.active_rows > 0;
        let on_table = c
            .contacts()
            .iter()
            .any(|ct| ct.link == hand && ct.other == ContactOther::Scene(table) && ct.lambda > 0.0);
        r.hand_on_table_steps += usize::from(on_table);
        let out = c.outputs();
        let l = &out.ledger;
        assert!(l.covers_priority);
        if active {
            r.active_steps += 1;
        }
        let rel = relative(l.residual.step, l);
        if rel > r.worst {
            r.worst = rel;
            r.worst_step = k;
        }
        assert!(
            rel <= 1e-9,
            "step {k}: residual {:e} J against the largest term {:e} J (supplied {:e}, injected {:e}, \
             stored {:e}, dissipated {:e})",
            l.residual.step,
            l.largest_term_j,
            l.supplied.step,
            l.injected.step,
            l.stored.step,
            l.dissipated.step
        );
        r.without_gravity = r
            .without_gravity
            .max(relative(l.residual.step + l.gravity_stored.step, l));
        r.without_contacts = r
            .without_contacts
            .max(relative(l.residual.step - l.contacts.net.step, l));
        r.without_rest = r
            .without_rest
            .max(relative(l.residual.step - l.rest_posture.net.step, l));
        r.without_rest_stored = r
            .without_rest_stored
            .max(relative(l.residual.step + l.rest_stored.step, l));
    }
    (r, c.outputs().ledger.clone())
}

fn print_totals(what: &str, l: &EnergyLedger) {
    println!(
        "{what}: supplied {:.6} J, injected {:.6} J (contacts {:.6} = +{:.6} -{:.6}, rest {:.6} = \
         +{:.6} -{:.6}), stored {:.6} J (gravity {:.6}), dissipated {:.6} J (B_a {:.6}), residual \
         {:e} J",
        l.supplied.total,
        l.injected.total,
        l.contacts.net.total,
        l.contacts.created.total,
        l.contacts.absorbed.total,
        l.rest_posture.net.total,
        l.rest_posture.created.total,
        l.rest_posture.absorbed.total,
        l.stored.total,
        l.gravity_stored.total,
        l.dissipated.total,
        l.joint_damping_dissipated.total,
        l.residual.total
    );
    for (i, p) in l.points.iter().enumerate() {
        println!(
            "  point {i}: supplied {:.6} J, spring {:.6} J, damper {:.6} J",
            p.supplied.total, p.spring_stored.total, p.damper_dissipated.total
        );
    }
}

#[test]
fn the_ledger_closes_every_step_with_gravity_and_contacts() {
    let (r, l) = identity_run(false, 10_000);
    println!("{r:?}");
    print_totals("10^4 steps, contacts, gravity", &l);
    assert!(
        r.hand_on_table_steps > 5000,
        "the hand pressed on the table: {} steps",
        r.hand_on_table_steps
    );
    assert!(l.contacts.created.total > 0.0 && l.contacts.absorbed.total > 0.0);
    // The check can fail: each term dropped breaks the identity far beyond the tolerance.
    assert!(r.without_gravity > 1e-3, "{}", r.without_gravity);
    assert!(r.without_contacts > 1e-3, "{}", r.without_contacts);
    // The totals close too, relative to the largest total.
    let scale = [
        l.supplied.total,
        l.stored.total,
        l.dissipated.total,
        l.injected.total,
    ]
    .iter()
    .fold(0.0f64, |m, x| m.max(x.abs()));
    assert!(
        l.residual.total.abs() <= 1e-9 * scale,
        "{:e}",
        l.residual.total
    );
}

#[test]
fn the_ledger_closes_every_step_with_the_rest_posture() {
    let (r, l) = identity_run(true, 10_000);
    println!("{r:?}");
    print_totals("10^4 steps, contacts, gravity, rest posture", &l);
    figure!("ledger.worst_step_residual", format!("{:.1e}", r.worst));
    assert!(
        r.hand_on_table_steps > 5000,
        "{} steps on the table",
        r.hand_on_table_steps
    );
    assert!(l.rest_posture.created.total > 0.0 || l.rest_posture.absorbed.total > 0.0);
    assert!(r.without_rest > 1e-3, "{}", r.without_rest);
    assert!(r.without_rest_stored > 1e-3, "{}", r.without_rest_stored);
}

/// Gravity's stored energy is the potential's change: `∫ −ν·Γ_g` against `Σ m 9.81 (z(T) − z(0))`
/// (the quadrature of the RK stages against the configuration the RK step reaches).
#[test]
fn gravity_stored_is_the_potential_change() {
    let mut c = controller(false);
    let potential = |c: &Controller| {
        let m = c.model();
        let mut kin = engine::kinematics::Kinematics::new(m);
        kin.forward(m, c.q());
        m.links
            .iter()
            .zip(&kin.link_poses)
            .map(|(l, t)| 9.81 * l.mass * (t * nalgebra::Point3::from(l.com)).z)
            .sum::<f64>()
    };
    let np = c.point_names().len();
    let start: Vec<Isometry3<f64>> = (0..np).map(|i| c.point_pose(i)).collect();
    let mut targets: Vec<Target> = start.iter().map(|p| Target::hold(*p)).collect();
    let u0 = potential(&c);
    for k in 0..3000 {
        set_targets(&mut targets, &start, k as f64 * 1e-3, 0.03, 0.03);
        c.step(&targets);
    }
    let du = potential(&c) - u0;
    let dg = c.outputs().ledger.gravity_stored.total;
    println!(
        "potential change {du:.9} J, ledger's gravity stored {dg:.9} J, difference {:e} J",
        du - dg
    );
    assert!((du - dg).abs() <= 1e-4 * du.abs().max(1.0), "{du} vs {dg}");
}

#[test]
fn the_ledger_allocates_nothing() {
    let mut c = controller(true);
    let np = c.point_names().len();
    let start: Vec<Isometry3<f64>> = (0..np).map(|i| c.point_pose(i)).collect();
    let mut targets: Vec<Target> = start.iter().map(|p| Target::hold(*p)).collect();
    // Warm up to the table, so the constrained path is the one counted.
    for k in 0..2500 {
        set_targets(&mut targets, &start, k as f64 * 1e-3, 0.03, 0.03);
        c.step(&targets);
    }
    let before = alloc::allocations();
    let mut active = 0;
    for k in 2500..3500 {
        set_targets(&mut targets, &start, k as f64 * 1e-3, 0.03, 0.03);
        let out = c.step(&targets);
        active += usize::from(out.constraints.active_rows > 0);
        assert!(out.ledger.residual.step.is_finite());
    }
    let n = alloc::allocations() - before;
    println!("allocations over 1000 steps with the ledger: {n} ({active} with active rows)");
    assert_eq!(n, 0);
    assert!(active > 900);
}

/// Contacts' injected energy per second (created, absorbed, net) over `[from, to)` seconds.
fn injected_rate(
    c: &mut Controller,
    steps: usize,
    from: f64,
    mut targets_at: impl FnMut(f64, &mut [Target]),
) -> (f64, f64, f64) {
    let np = c.point_names().len();
    let mut targets: Vec<Target> = (0..np).map(|i| Target::hold(c.point_pose(i))).collect();
    let (mut cr, mut ab) = (0.0, 0.0);
    let dt = c.config().dt;
    for k in 0..steps {
        let t = k as f64 * dt;
        targets_at(t, &mut targets);
        let out = c.step(&targets);
        assert!(!out.nonfinite);
        if t >= from {
            cr += out.ledger.contacts.created.step;
            ab += out.ledger.contacts.absorbed.step;
        }
    }
    let span = steps as f64 * dt - from;
    (cr / span, ab / span, (cr - ab) / span)
}

/// Issue 13: contacts create at most 1e-6 J/s at rest. Two things make a resting contact's work
/// zero (module doc of `engine::contact::constraints`): the push-out's dead band
/// (`ConstraintConfig::push_out_gap`) makes its bias 0, so its work `−λᵀb` is 0, and the LCP is
/// solved at every RKMK stage, so that this holds at each stage the ledger weighs. Measured:
/// 7e-14 J/s resting, 1.1e-13 J/s in the lean (rounding). Without the dead band (`push_out_gap =
/// rest_gap`, the former bias `(g − rest_gap)/Δt`) the resting hand creates 1.5e-5 J/s and fails
/// (`contacts_created_energy_without_the_dead_band`); with the dead band but the former single
/// LCP per step (stage 0's correction added to stages 1-3) it created 9.8e-4 J/s, and before both
/// changes 4.2e-4 J/s resting, 9.0e-4 J/s in the lean.
const CREATED_AT_REST_J_PER_S: f64 = 1e-6;

fn resting_hand(push_out_gap: Option<f64>) -> (f64, f64, f64) {
    // A hand resting on the table: 3 cm into the top, held still from 2.5 s; measured over 5 s
    // after 1 s of settling (3.5-8.5 s).
    let mut c = controller_with(false, push_out_gap);
    let start: Vec<Isometry3<f64>> = (0..5).map(|i| c.point_pose(i)).collect();
    injected_rate(&mut c, 8500, 3.5, |t, tg| {
        let (p, v) = hand_path(&start[RIGHT_HAND].translation.vector, t, 0.03, 0.0);
        tg[RIGHT_HAND].pose =
            Isometry3::from_parts(Translation3::from(p), start[RIGHT_HAND].rotation);
        tg[RIGHT_HAND].twist = Vec6::new(v.x, v.y, v.z, 0.0, 0.0, 0.0);
    })
}

/// The Fig. 9 lean as `engine::scenario::drilling::lean_on_table` sets it up (six points, the
/// drilling scene, target 10 cm into the top), measured over its 2.5 s hold.
fn fig9_lean(push_out_gap: Option<f64>) -> (f64, f64, f64) {
    let model = default_manikin(1.75, 75.0).unwrap();
    let q0 = standing_configuration(&model, 1.75);
    let scene = DrillingScenario::default_drilling().unwrap().scene;
    let top_z = scene
        .boxes
        .iter()
        .find(|b| b.name == "table_top")
        .map(|b| b.pose.translation.z + b.half_extents.z)
        .unwrap();
    let mut cfg = StepConfig::default_for(&model);
    let mut constraints = ConstraintConfig::with_scene(scene);
    if let Some(g) = push_out_gap {
        constraints.push_out_gap = g;
    }
    cfg.constraints = Some(constraints);
    cfg.q0 = Some(q0);
    cfg.gravity = Some(Vector3::new(0.0, 0.0, -9.81));
    let rh = cfg
        .control_points
        .iter()
        .position(|p| p.name == "right_hand")
        .unwrap();
    let mut c = Controller::new(model, cfg).unwrap();
    // The lean's own path (engine::scenario::drilling::LeanPath), measured over its hold.
    let path = LeanPath::new(c.point_pose(rh), top_z);
    let steps = (path.duration_s() / 1e-3_f64).round() as usize;
    injected_rate(&mut c, steps, path.lift_s + path.press_s, |t, tg| {
        tg[rh] = path.target(t)
    })
}

#[test]
fn contacts_create_no_energy_at_rest_and_in_the_lean() {
    let (cr, ab, net) = resting_hand(None);
    println!(
        "hand at rest on the table, 5 s: contacts created {cr:.3e} J/s, absorbed {ab:.3e} J/s, net \
         injected {net:.3e} J/s (target <= {CREATED_AT_REST_J_PER_S:e} J/s created)"
    );
    figure!(
        "ledger.resting_contacts_created_j_per_s",
        format!("{cr:.1e} J/s")
    );
    assert!(
        cr <= CREATED_AT_REST_J_PER_S && ab.is_finite(),
        "resting hand: contacts created {cr:.3e} J/s"
    );
    let (cr, ab, net) = fig9_lean(None);
    println!(
        "Fig. 9 lean, 2.5 s hold: contacts created {cr:.3e} J/s, absorbed {ab:.3e} J/s, net \
         injected {net:.3e} J/s (target <= {CREATED_AT_REST_J_PER_S:e} J/s created)"
    );
    assert!(
        cr <= CREATED_AT_REST_J_PER_S && ab.is_finite(),
        "Fig. 9 lean: contacts created {cr:.3e} J/s"
    );
}

/// The breakage the test above is built to catch: without the dead band (`push_out_gap =
/// rest_gap`, the former bias) the resting hand creates energy above the target (1.5e-5 J/s).
#[test]
fn contacts_created_energy_without_the_dead_band() {
    let rest = ConstraintConfig::default_workshop().rest_gap;
    let (cr, _, _) = resting_hand(Some(rest));
    println!("resting hand without the dead band: contacts created {cr:.3e} J/s");
    assert!(cr > 5.0 * CREATED_AT_REST_J_PER_S, "created {cr:.3e} J/s");
}

/// A weight ramp (mocap fade-out and fade-in) is work no port does: the spring's potential
/// `½eᵀwKe` jumps by `½Δw eᵀKe` each step. The ledger books it as weight-ramp injected and as spring
/// stored, so the identity closes every step and the hand's stored total is its potential's change.
/// Dropping the jump from spring stored breaks the potential check (by the ramps' net);
/// dropping it from injected breaks the identity at the first ramp step.
#[test]
fn weight_ramps_are_injected_and_the_spring_follows_its_potential() {
    let model = default_manikin(1.75, 75.0).unwrap();
    let mut config = StepConfig::default_for(&model);
    config.control_points.truncate(5);
    config.q0 = Some(standing_configuration(&model, 1.75));
    let mut c = Controller::new(model, config).unwrap();
    let np = c.point_names().len();
    let mut targets: Vec<Target> = (0..np).map(|i| Target::hold(c.point_pose(i))).collect();
    // The hand's target 5 cm forward of it (translation only: the potential is exact there).
    let h = c.point_pose(RIGHT_HAND);
    targets[RIGHT_HAND].pose = Isometry3::from_parts(
        Translation3::from(h.translation.vector + Vector3::new(0.05, 0.0, 0.0)),
        h.rotation,
    );
    let mut worst: f64 = 0.0;
    for k in 0..2000 {
        let t = k as f64 * 1e-3;
        // Faded out over the first 50 ms (the spring still stretched), off to 0.3 s (the hand
        // stays away from its target), faded in by 0.35 s; the target moves along with its twist.
        let w = if t < 0.05 {
            1.0 - t / 0.05
        } else if t < 0.3 {
            0.0
        } else {
            ((t - 0.3) / 0.05).min(1.0)
        };
        targets[RIGHT_HAND].weight = w;
        targets[RIGHT_HAND].pose.translation.vector.y = h.translation.y + 0.05 * (2.0 * t).sin();
        targets[RIGHT_HAND].twist = Vec6::new(0.0, 0.1 * (2.0 * t).cos(), 0.0, 0.0, 0.0, 0.0);
        let out = c.step(&targets);
        assert!(!out.nonfinite);
        let l = &out.ledger;
        let rel = relative(l.residual.step, l);
        worst = worst.max(rel);
        assert!(
            rel <= 1e-9,
            "step {k}: residual {:e} of {:e}",
            l.residual.step,
            l.largest_term_j
        );
    }
    let l = &c.outputs().ledger;
    let p = &l.points[RIGHT_HAND];
    let change = p.spring_potential_j - p.spring_potential_start_j;
    println!(
        "weight ramps: injected {:.6} J (+{:.6} −{:.6}); hand spring stored {:.9} J, potential \
         {:.9} → {:.9} J (change {:.9}); worst residual {worst:e}",
        l.weight_ramps.net.total,
        l.weight_ramps.created.total,
        l.weight_ramps.absorbed.total,
        p.spring_stored.total,
        p.spring_potential_start_j,
        p.spring_potential_j,
        change
    );
    assert!(l.weight_ramps.created.total > 0.1 && l.weight_ramps.absorbed.total > 0.1);
    assert_eq!(l.weight_ramps.net.total, p.weight_ramp.net.total);
    assert!(
        (p.spring_stored.total - change).abs() < 1e-4 * p.spring_potential_start_j.max(1.0),
        "stored {} J, the potential changed by {change} J",
        p.spring_stored.total
    );
}
