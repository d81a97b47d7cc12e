//! The paper's drilling experiment (§IV, Fig. 7): with the guides on, the drill's axis error is small
//! and much smaller than free-hand, the bit stays on the hole's axis, the lamp stays aimed.

#![allow(clippy::unwrap_used)] // a failed unwrap in a test is a failed test

use engine::model::anthropometry::{default_manikin, standing_configuration};
use engine::scenario::drilling::{run, DrillingScenario, ToolRole};
use testkit::figure;

/// How far a spring's power form (`∫ K e·ė`, what the ledger books) may part from its potential's
/// change (`½ eᵀK e`, from the pose error): the rotational part's first-order error, which grows with
/// the orientation error while a target turns. The lamp turns from the start to its aim within
/// 1.5 s: 0.11 J apart over the unguided run (measured), against 2 J in its damper.
const SPRING_TOLERANCE_J: f64 = 0.15;

#[test]
fn guides_make_the_drill_straight_and_the_lamp_aimed() {
    let m = default_manikin(1.75, 75.0).unwrap();
    let q0 = standing_configuration(&m, 1.75);
    // The embedded default scenario file: guides, tools and skins as `manikin demo` runs them.
    let scenario = DrillingScenario::default_drilling().unwrap();
    let contacts = scenario.contacts.unwrap();
    assert!(
        contacts.joint_limits && contacts.self_collision,
        "the default scenario runs with joint limits and self-collision"
    );
    let free = run(&m, &q0, &scenario, false).unwrap();
    let guided = run(&m, &q0, &scenario, true).unwrap();
    let (f, g) = (&free.figures, &guided.figures);
    println!("unguided: {f:?}");
    println!("guided:   {g:?}");
    let deepest = guided
        .samples
        .iter()
        .map(|s| s.tip_depth_m)
        .fold(f64::MIN, f64::max);
    println!("guided: deepest tip {deepest:.4} m");
    println!("guided ports: {:?}", guided.ports);
    println!("guided infeasible: {:?}", guided.infeasible);
    println!("unguided infeasible: {:?}", free.infeasible);
    figure!(
        "drilling.angle_rms_off_deg",
        format!("{:.2}°", f.drill_angle_rms_deg)
    );
    figure!(
        "drilling.angle_rms_on_deg",
        format!("{:.3}°", g.drill_angle_rms_deg)
    );
    figure!(
        "drilling.hole_err_off_mm",
        format!("{:.1} mm", f.hole_position_error_m * 1e3)
    );
    figure!(
        "drilling.hole_err_on_mm",
        format!("{:.2} mm", g.hole_position_error_m * 1e3)
    );
    figure!(
        "drilling.limit_margin_off_deg",
        format!("{:.1}°", f.joint_limit_margin_deg)
    );
    figure!(
        "drilling.limit_margin_on_deg",
        format!("{:.1}°", g.joint_limit_margin_deg)
    );
    // A person's posture: every joint that carries a tool stays inside its range, and no control
    // point is reported infeasible at any time of either run.
    for (name, r) in [("unguided", &free), ("guided", &guided)] {
        assert!(
            r.figures.joint_limit_margin_deg >= 1.0,
            "{name}: {} came within {:.2}° of its limit",
            r.figures.joint_limit_nearest,
            r.figures.joint_limit_margin_deg
        );
        assert!(
            r.infeasible.is_empty(),
            "{name}: reported infeasible in a feasible run: {:?}",
            r.infeasible
        );
    }
    // A worker standing under gravity (the default scenario: gravity, balanced mode, the trunk's
    // tone): the feet carry the body at every step, its centre of mass stays over them, and the
    // tone's stored energy is its potential's change (the state function, not the power form).
    assert!(scenario.gravity.is_some() && scenario.balanced && scenario.tone.is_some());
    for (name, r) in [("unguided", &free), ("guided", &guided)] {
        println!("{name}: balance {:?}", r.balance);
        assert!(
            r.balance.weight_share_min > 0.99,
            "{name}: the contacts carried only {} of the weight at one step",
            r.balance.weight_share_min
        );
        assert!(
            r.balance.com_inside_share > 0.999,
            "{name}: the centre of mass left the feet's polygon"
        );
        let [u0, u1] = r.tone_potential_j;
        let tone = r.ledger.tone_stored.total;
        println!("{name}: tone stored {tone:.6} J, its potential {u0:.6} -> {u1:.6} J");
        assert!(
            u1 - u0 > 1e-3 && (tone - (u1 - u0)).abs() < 1e-3 * (u1 - u0),
            "{name}: the tone stored {tone} J, its potential changed by {} J",
            u1 - u0
        );
    }
    figure!(
        "drilling.tip_axis_off_mm",
        format!("{:.1} mm", f.drill_tip_axis_distance_max_m * 1e3)
    );
    figure!(
        "drilling.tip_axis_on_mm",
        format!("{:.1} mm", g.drill_tip_axis_distance_max_m * 1e3)
    );
    figure!(
        "drilling.weight_share_min",
        format!("{:.3}", guided.balance.weight_share_min)
    );
    figure!(
        "drilling.lamp_aim_rms_off_deg",
        format!("{:.2}°", f.lamp_aim_error_rms_deg)
    );
    figure!(
        "drilling.lamp_aim_rms_on_deg",
        format!("{:.2}°", g.lamp_aim_error_rms_deg)
    );
    assert!(
        g.drill_angle_rms_deg <= 0.5,
        "guided drill angle RMS {} deg",
        g.drill_angle_rms_deg
    );
    // Under gravity the arm's weight hangs on the hand's spring (nothing else holds it in eq. 10's
    // first-order body), which sags the bit off the guide's axis by ~2 mm: the guided advantage is
    // smaller than the weightless run's (0.012° against 1.79°), and the assertions say so.
    assert!(
        g.drill_angle_rms_deg * 5.0 <= f.drill_angle_rms_deg,
        "not 5x better: {} vs {}",
        g.drill_angle_rms_deg,
        f.drill_angle_rms_deg
    );
    assert!(
        g.drill_tip_axis_distance_max_m <= 2.5e-3
            && g.drill_tip_axis_distance_max_m * 2.0 <= f.drill_tip_axis_distance_max_m,
        "tip off the axis by {} m (free-hand {} m)",
        g.drill_tip_axis_distance_max_m,
        f.drill_tip_axis_distance_max_m
    );
    assert!(
        g.lamp_aim_error_rms_deg <= 1.5
            && g.lamp_aim_error_rms_deg * 2.0 <= f.lamp_aim_error_rms_deg,
        "lamp aim RMS {} deg (free-hand {} deg)",
        g.lamp_aim_error_rms_deg,
        f.lamp_aim_error_rms_deg
    );
    assert!(
        deepest > 0.02,
        "the drill went {deepest} m into the wall, not about 3 cm"
    );
    assert!(
        g.operator_energy_min_j > -g.guide_stored_start_j - 1e-6,
        "the guides gave the operator {} J, more than the {} J stored at the start",
        -g.operator_energy_min_j,
        g.guide_stored_start_j
    );
    assert!(guided.samples.iter().all(|s| s.drill_angle_deg.is_finite()));
    // Each port's energy against its own elements, each from its own state: what the target
    // supplied went into the spring (its potential's change, from the pose error), the damper
    // (dissipated, ≥ 0) and the manikin (`∫ W·V` by the step's quadrature of its stage twists and
    // wrenches, `DrillingRun::ports`). A repulsive spring, a dropped `B_c` or a wrench that is not
    // the one the body moved with leaves the difference.
    for (name, r) in [("unguided", &free), ("guided", &guided)] {
        for (p, l) in r.ledger_points.iter().zip(&r.ledger.points) {
            let port = r.ports.iter().find(|q| &q.point == p).unwrap();
            let stored = l.spring_potential_j - l.spring_potential_start_j;
            // Balanced mode: the part of the spring's work the root's motion did, which the
            // body's joints do not receive (the ledger's root actuation, per point).
            let cut = l.root_actuation.net.total;
            let accounted = stored + l.damper_dissipated.total + port.final_j - cut;
            let tolerance = SPRING_TOLERANCE_J + 1e-4 * l.spring_potential_start_j;
            println!(
                "{name} {p}: supplied {:.4} J = potential change {stored:.4} + damper {:.4} + \
                 port {:.4} - root actuation {cut:.4} (off by {:.2e} J)",
                l.supplied.total,
                l.damper_dissipated.total,
                port.final_j,
                l.supplied.total - accounted
            );
            assert!(
                l.damper_dissipated.total >= 0.0,
                "{name} {p}: a damper supplied energy"
            );
            assert!(
                (l.supplied.total - accounted).abs() < tolerance,
                "{name} {p}: supplied {} J, accounted for {accounted} J",
                l.supplied.total
            );
        }
    }
    // Issue 13's ledger over both runs: it closes every step, each guide's own balance closes, and
    // the energy the guides created (engage ramps, the objects' one-step-old tool pose) is shown.
    for (name, r) in [("unguided", &free), ("guided", &guided)] {
        for (p, l) in r.ledger_points.iter().zip(&r.ledger.points) {
            println!(
                "{name} {p}: supplied {:.4} J, spring stored {:.4} J (potential {:.4} J at the \
                 start, {:.4} J now), damper {:.4} J",
                l.supplied.total,
                l.spring_stored.total,
                l.spring_potential_start_j,
                l.spring_potential_j,
                l.damper_dissipated.total
            );
            // Power form against the state function: what the ledger says the spring stored is
            // its potential's change, to the rotational part's first-order error. A target moved
            // without its twist (a guide ramp that does not declare `ṫ Δx`) breaks this by the
            // work it did unseen.
            let change = l.spring_potential_j - l.spring_potential_start_j;
            let tolerance = SPRING_TOLERANCE_J + 1e-4 * l.spring_potential_start_j;
            assert!(
                (l.spring_stored.total - change).abs() < tolerance,
                "{name} {p}: spring stored {} J, its potential changed by {change} J",
                l.spring_stored.total
            );
        }
        assert!(
            r.ledger_max_step_residual_relative < 1e-9,
            "{name}: ledger residual {:e} of the step's largest term",
            r.ledger_max_step_residual_relative
        );
    }
    // The lamp hand's spring in the guided run: power form against its potential's change.
    let lamp = scenario
        .points
        .iter()
        .find(|p| p.tool == Some(ToolRole::Lamp))
        .map(|p| p.name.as_str())
        .unwrap();
    let lamp_i = guided.ledger_points.iter().position(|p| p == lamp).unwrap();
    let lamp_l = &guided.ledger.points[lamp_i];
    figure!(
        "ledger.lamp_spring_stored_j",
        format!("{:.2} J", lamp_l.spring_stored.total)
    );
    figure!(
        "ledger.lamp_spring_potential_change_j",
        format!(
            "{:.2} J",
            lamp_l.spring_potential_j - lamp_l.spring_potential_start_j
        )
    );
    println!(
        "guides: delivered {:.4} J, injected created {:.4} J ({:.4} J in ramps), absorbed {:.4} J, \
         balance residual {:e} J",
        g.guide_delivered_j,
        g.guide_injected_created_j,
        g.guide_injected_ramp_created_j,
        g.guide_injected_absorbed_j,
        g.guide_balance_residual_max_j
    );
    figure!(
        "ledger.guides_created_j",
        format!("{:.2} J", g.guide_injected_created_j)
    );
    assert!(g.guide_balance_residual_max_j < 1e-12);
    // Each guide's end stops only absorb (`stop_absorbed` from the clamp's own force, not the
    // balance's remainder: the residual above is then a check of every term).
    assert!(
        g.guide_stop_absorbed_min_j >= -1e-12,
        "an end stop put {} J into its object in one step",
        -g.guide_stop_absorbed_min_j
    );
    assert!(
        g.guide_delivered_j > 1.0,
        "the guides delivered {} J",
        g.guide_delivered_j
    );
    assert!(
        g.hole_position_error_m <= 2.5e-3 && g.hole_position_error_m < f.hole_position_error_m,
        "the bit entered the wall {} m off the hole (free-hand {} m)",
        g.hole_position_error_m,
        f.hole_position_error_m
    );
}

#[test]
fn fig9_the_hand_leans_on_the_workshop_table_without_entering_it() {
    let m = default_manikin(1.75, 75.0).unwrap();
    let q0 = standing_configuration(&m, 1.75);
    let (samples, top, clearance) = engine::scenario::drilling::lean_on_table(
        &m,
        &q0,
        &DrillingScenario::default_drilling().unwrap().scene,
    )
    .unwrap();
    let lowest = samples
        .iter()
        .map(|s| s.target_z_m)
        .fold(f64::MAX, f64::min);
    println!("table top {top:.3} m, target down to {lowest:.3} m, min hand-table clearance {clearance:.4} m");
    assert!(lowest < top - 0.09, "the target goes 10 cm into the top");
    assert!(clearance.is_finite(), "the hand reached the table");
    assert!(
        clearance > -1e-3,
        "the hand entered the table by {} m",
        -clearance
    );
}

#[test]
fn the_drills_body_is_stopped_by_the_wall_the_bit_passes_its_opening() {
    let m = default_manikin(1.75, 75.0).unwrap();
    let q0 = standing_configuration(&m, 1.75);
    let scenario = DrillingScenario::default_drilling().unwrap();
    // The drill's body (a capsule whose front is 7 cm behind the bit tip) against the wall; the
    // target goes 10 cm past the wall's surface.
    let with = engine::scenario::drilling::push_drill_into_wall(&m, &q0, &scenario, 0.10).unwrap();
    // The same push without the tools' skins: only the hand itself would meet the wall.
    let mut bare = scenario.clone();
    for p in &mut bare.points {
        p.skin.clear();
    }
    let without = engine::scenario::drilling::push_drill_into_wall(&m, &q0, &bare, 0.10).unwrap();
    println!("with tool skins: {with:?}; without: {without:?}");
    figure!(
        "drilling.wall_push_tip_depth_mm",
        format!("{:.0} mm", with.deepest_tip_m * 1e3)
    );
    // Bit tip (22 cm along the fingers from the palm) to the body's front along the drill's axis
    // (its capsule ends 12 cm along, radius 3 cm: 7 cm), plus how far the body's rounded front
    // sinks into the wall's 3 cm square opening before it rests on its edges.
    let (r, h) = (0.03f64, 0.015f64);
    let body_reach = 0.22 - (0.12 + r) + (r - (r * r - h * h).sqrt());
    assert!(
        with.min_wall_gap_m > -1e-3,
        "the drill entered the wall by {} m",
        -with.min_wall_gap_m
    );
    assert!(
        with.min_wall_gap_m < 0.005,
        "the drill never reached the wall (gap {} m)",
        with.min_wall_gap_m
    );
    assert!(
        (with.deepest_tip_m - body_reach).abs() < 1.5e-3,
        "the bit went {} m past the surface; the body stops it at {body_reach} m",
        with.deepest_tip_m
    );
    // Without them the hand's own skin (its fingers, 8.6 cm behind the tip) meets the wall later.
    assert!(
        without.deepest_tip_m > with.deepest_tip_m + 0.005,
        "without the tools' skins the bit should go further than {} m, went {} m",
        with.deepest_tip_m,
        without.deepest_tip_m
    );
}

#[test]
fn a_hole_out_of_reach_is_flagged_and_the_joints_stay_in_range() {
    let m = default_manikin(1.75, 75.0).unwrap();
    let q0 = standing_configuration(&m, 1.75);
    // The worker stands half a metre further back: the hole is beyond the arm's reach.
    let text = engine::scenario::drilling::DEFAULT_DRILLING_TOML.replacen(
        "stand_x = 0.20",
        "stand_x = -0.30",
        1,
    );
    let far = DrillingScenario::from_toml_str(&text, "far.toml", None).unwrap();
    let r = run(&m, &q0, &far, false).unwrap();
    let drill = far
        .points
        .iter()
        .find(|p| p.tool == Some(ToolRole::Drill))
        .map(|p| p.name.as_str())
        .unwrap();
    // How long the drill's point was flagged during the working phase (2.5-6.5 s).
    let flagged: f64 = r
        .infeasible
        .iter()
        .filter(|i| i.point == drill)
        .map(|i| (i.end_s.min(6.5) - i.start_s.max(2.5)).max(0.0))
        .sum();
    println!(
        "hole out of reach: drill flagged {flagged:.2} s of 4 s ({:?}); nearest limit {} at {:.2}°",
        r.infeasible
            .iter()
            .filter(|i| i.point == drill)
            .map(|i| i.reason)
            .collect::<Vec<_>>(),
        r.figures.joint_limit_nearest,
        r.figures.joint_limit_margin_deg
    );
    assert!(
        flagged > 3.5,
        "the drill was flagged for {flagged} s of the 4 s working phase"
    );
    // The arm reaches as far as it can, to its limits and not past them.
    assert!(
        r.figures.joint_limit_margin_deg > -1.0,
        "{} went {:.2}° past its limit",
        r.figures.joint_limit_nearest,
        -r.figures.joint_limit_margin_deg
    );
}

/// The trunk's tone is what holds the spine: the default scenario without it (gravity and balanced
/// mode still on) lets the spine, which no tracked point holds, sag under gravity to its thoracic
/// limit. The feet still carry the body; the guides still straighten the drill.
#[test]
fn without_the_postural_tone_the_spine_sags_to_its_limit() {
    let m = default_manikin(1.75, 75.0).unwrap();
    let q0 = standing_configuration(&m, 1.75);
    let text = engine::scenario::drilling::DEFAULT_DRILLING_TOML;
    let line = text.lines().find(|l| l.starts_with("tone = ")).unwrap();
    let s =
        DrillingScenario::from_toml_str(&text.replacen(line, "", 1), "no-tone.toml", None).unwrap();
    assert!(s.gravity.is_some() && s.balanced && s.tone.is_none());
    let guided = run(&m, &q0, &s, true).unwrap();
    let g = &guided.figures;
    println!(
        "no tone, guided: {g:?}; nearest limit {} at {:.2}°; balance {:?}",
        g.joint_limit_nearest, g.joint_limit_margin_deg, guided.balance
    );
    assert!(
        guided.balance.weight_share_min > 0.99,
        "the contacts carried only {} of the weight at one step",
        guided.balance.weight_share_min
    );
    assert!(
        g.joint_limit_margin_deg < 0.5 && g.joint_limit_nearest.starts_with("thoracic"),
        "without the tone the spine stayed {:.2}° from its limit ({})",
        g.joint_limit_margin_deg,
        g.joint_limit_nearest
    );
    assert_eq!(guided.ledger.tone_stored.total, 0.0);
    figure!(
        "drilling.no_tone_limit_margin_on_deg",
        format!(
            "{:.1}° ({})",
            g.joint_limit_margin_deg, g.joint_limit_nearest
        )
    );
}

/// Fig. 9 in balanced mode, with gravity: the hand leans on the table with nothing holding the body
/// from the sky (the pelvis's coupling through its stance leg, the other points through the
/// joints), the hand stays out of the table and the ledger closes. The figures say how much of the
/// weight the contacts carried, in both modes, and how often the centre of mass stayed over the
/// support: in balanced mode the leaning body tips.
#[test]
fn fig9_in_balanced_mode_nothing_holds_the_leaning_body_from_the_sky() {
    let m = default_manikin(1.75, 75.0).unwrap();
    let q0 = standing_configuration(&m, 1.75);
    let scene = DrillingScenario::default_drilling().unwrap().scene;
    let free = engine::scenario::drilling::lean_on_table_in(&m, &q0, &scene, false).unwrap();
    let held = engine::scenario::drilling::lean_on_table_in(&m, &q0, &scene, true).unwrap();
    println!(
        "lean: default {:?}\nlean: balanced {:?}; clearance {:.4} m, ledger residual {:e}",
        free.balance, held.balance, held.min_clearance_m, held.ledger_max_step_residual_relative
    );
    figure!(
        "balance.lean_weight_share",
        format!("{:.2}", free.balance.weight_share_mean)
    );
    figure!(
        "balance.lean_weight_share_balanced",
        format!("{:.2}", held.balance.weight_share_mean)
    );
    figure!(
        "balance.lean_com_inside_balanced",
        format!("{:.2}", held.balance.com_inside_share)
    );
    assert!(
        free.balance.skyhook_force_max_n > 100.0,
        "default mode: the springs hold the body ({} N at most)",
        free.balance.skyhook_force_max_n
    );
    assert_eq!(
        held.balance.skyhook_force_max_n, 0.0,
        "balanced: a spring held the body from the sky"
    );
    assert!(
        held.min_clearance_m > -1e-3,
        "balanced: the hand entered the table by {} m",
        -held.min_clearance_m
    );
    assert!(held.ledger_max_step_residual_relative < 1e-9);
}
