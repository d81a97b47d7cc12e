//! Coulomb friction in the LCP (`engine::contact::constraints`, "Friction"): a hand pressed on a
//! table top at μ = 0.6 holds a 2 cm lateral pull of its target within 0.5 mm, and slides under a
//! pull beyond its cone with the tangential force at μ times the normal one (within 5 %). Friction
//! only dissipates: the ledger's friction term is never negative and the contacts create nothing
//! while the hand slides. Friction off, the same pull slides the hand: the first test can fail.

#![allow(clippy::unwrap_used)]

mod bench_press;

use bench_press::{press_path, LIFT_S, PRESS_S};
use engine::contact::collision::ContactOther;
use engine::contact::constraints::ConstraintConfig;
use engine::step::Target;
use nalgebra::{Isometry3, Translation3, Vector3};
use testkit::figure;

/// The table's μ (a hand on a table).
const MU: f64 = 0.6;

/// What the pull did to the hand.
#[derive(Debug, Default)]
struct Pull {
    /// Largest displacement of the hand's skin at its contact from where the pull began (m): the
    /// material point of the hand under its deepest contact then.
    slip_m: f64,
    /// The hand's sliding contacts' force while it slid, summed over them: tangential over
    /// μ·normal, worst relative error from 1, and the number of steps measured.
    slide_ratio_err: f64,
    slide_steps: usize,
    /// Contacts created, and friction dissipated, over the pull (J); the smallest per-step
    /// friction term (J).
    created_j: f64,
    friction_j: f64,
    friction_step_min_j: f64,
    /// Seconds of the pull in which a hand contact slid.
    sliding_s: f64,
    /// Normal force on the hand when the pull began (N).
    normal_n: f64,
}

/// Presses the right hand `press` m into the bench top with the stiffest configured spring, then
/// moves its target `pull` m sideways (+y) over 0.5 s and holds it for 1 s.
fn run(friction: bool, press: f64, pull: f64) -> Pull {
    let mut cc = ConstraintConfig::with_scene(bench_press::bench(MU));
    cc.friction = friction;
    let (mut c, hand_i) = bench_press::controller(Some(cc));
    let hand_link = c.model().link_index("right_hand").unwrap();
    let np = c.point_names().len();
    let start: Vec<Isometry3<f64>> = (0..np).map(|i| c.point_pose(i)).collect();
    let mut targets: Vec<Target> = start.iter().map(|p| Target::hold(*p)).collect();
    let h0 = start[hand_i];
    let smooth = |x: f64| {
        let x = x.clamp(0.0, 1.0);
        x * x * (3.0 - 2.0 * x)
    };
    let (lift, down, settle, ramp, hold) = (LIFT_S, PRESS_S, 1.0, 0.5, 1.0);
    let steps = ((lift + down + settle + ramp + hold) / 1e-3) as usize;
    let mut r = Pull {
        friction_step_min_j: f64::INFINITY,
        ..Default::default()
    };
    // The hand's material point under its deepest contact at the pull's start, in the hand's frame.
    let mut skin: Option<nalgebra::Point3<f64>> = None;
    let mut x0 = Vector3::zeros();
    for k in 0..steps {
        let t = k as f64 * 1e-3;
        let p = if t < lift + down {
            press_path(&h0, press, t)
        } else {
            let s = smooth((t - lift - down - settle) / ramp);
            press_path(&h0, press, t) + Vector3::new(0.0, pull * s, 0.0)
        };
        targets[hand_i].pose = Isometry3::from_parts(Translation3::from(p), h0.rotation);
        let out = c.step(&targets).clone();
        assert!(!out.nonfinite, "step {k}");
        let pose = c.outputs().link_poses[hand_link];
        let pulling = t >= lift + down + settle;
        if !pulling {
            continue;
        }
        let at = *skin.get_or_insert_with(|| {
            let deepest = c
                .contacts()
                .iter()
                .filter(|c| c.link == hand_link)
                .min_by(|a, b| a.gap.total_cmp(&b.gap))
                .expect("the hand touches the bench when the pull begins");
            r.normal_n = hand_forces(c.contacts(), hand_link).0;
            x0 = deepest.point;
            pose.inverse_transform_point(&deepest.point.into())
        });
        let y = pose.transform_point(&at).coords - x0;
        let l = &out.ledger;
        r.created_j += l.contacts.created.step;
        r.friction_j += l.friction_dissipated.step;
        r.friction_step_min_j = r.friction_step_min_j.min(l.friction_dissipated.step);
        r.slip_m = r.slip_m.max(y.norm());
        let (_, tangential, sliding_normal, sliding) = hand_forces(c.contacts(), hand_link);
        if sliding {
            r.sliding_s += 1e-3;
            // Away from the ramp's start, where the slip begins.
            if t > lift + down + settle + 0.2 && sliding_normal > 1.0 {
                let err = (tangential / (MU * sliding_normal) - 1.0).abs();
                r.slide_ratio_err = r.slide_ratio_err.max(err);
                r.slide_steps += 1;
            }
        }
    }
    r
}

/// The hand's contacts with the bench: total normal force (N); the tangential force (N) and the
/// normal force of those that slide (their cone's `β > 0`, pressed); whether one slides.
fn hand_forces(
    contacts: &[engine::contact::collision::Contact],
    hand: usize,
) -> (f64, f64, f64, bool) {
    let mut normal = 0.0;
    let mut sliding_normal = 0.0;
    let mut t = Vector3::zeros();
    for c in contacts
        .iter()
        .filter(|c| c.link == hand && matches!(c.other, ContactOther::Scene(_)))
    {
        normal += c.lambda;
        if c.lambda > 0.0 && c.slide > 0.0 {
            let [t1, t2] = c.tangents;
            t += t1 * (c.friction[0] - c.friction[1]) + t2 * (c.friction[2] - c.friction[3]);
            sliding_normal += c.lambda;
        }
    }
    (normal, t.norm(), sliding_normal, sliding_normal > 0.0)
}

#[test]
fn a_pressed_hand_holds_a_small_pull_and_slides_beyond_its_cone() {
    let hold = run(true, 0.02, 0.02);
    println!("friction, 2 cm pull: {hold:?}");
    figure!(
        "friction.hold_slip_mm",
        format!("{:.3} mm", hold.slip_m * 1e3)
    );
    assert!(
        hold.slip_m <= 0.5e-3,
        "the hand slipped {} m under a 2 cm pull",
        hold.slip_m
    );
    assert!(
        hold.friction_step_min_j >= -1e-12,
        "friction created {} J in a step",
        hold.friction_step_min_j
    );

    let slide = run(true, 0.02, 0.3);
    println!("friction, 15 cm pull: {slide:?}");
    figure!(
        "friction.slide_force_ratio_err",
        format!("{:.2} %", slide.slide_ratio_err * 100.0)
    );
    figure!(
        "friction.sliding_created_j_per_s",
        format!("{:.1e} J/s", slide.created_j / slide.sliding_s.max(1e-3))
    );
    assert!(
        slide.slip_m > 5e-3,
        "the hand held a 15 cm pull ({} m)",
        slide.slip_m
    );
    assert!(
        slide.slide_steps > 100,
        "slid in {} steps",
        slide.slide_steps
    );
    assert!(
        slide.slide_ratio_err <= 0.05,
        "tangential force off μN by {}",
        slide.slide_ratio_err
    );
    assert!(
        slide.friction_step_min_j >= -1e-12,
        "friction created {} J in a step",
        slide.friction_step_min_j
    );
    assert!(
        slide.friction_j > 0.0,
        "nothing dissipated by a sliding hand"
    );
    assert!(
        slide.created_j <= 1e-9 * slide.sliding_s.max(1e-3),
        "contacts created {} J over {} s of sliding",
        slide.created_j,
        slide.sliding_s
    );
}

#[test]
fn without_friction_the_small_pull_slides_the_hand() {
    let free = run(false, 0.02, 0.02);
    println!("frictionless, 2 cm pull: {free:?}");
    assert!(
        free.slip_m > 5e-3,
        "the hand held without friction ({} m)",
        free.slip_m
    );
}
