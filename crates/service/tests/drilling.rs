//! The paper's drilling experiment (§IV, Fig. 7): with the guides on, the drill's axis error is small
//! and much smaller than free-hand, the bit stays on the hole's axis, the lamp stays aimed.

#![allow(clippy::unwrap_used)] // a failed unwrap in a test is a failed test

use service::anthropometry::{default_manikin, standing_configuration};
use service::drilling::{run, DrillingSetup};

#[test]
fn guides_make_the_drill_straight_and_the_lamp_aimed() {
    let m = default_manikin(1.75, 75.0).unwrap();
    let q0 = standing_configuration(&m, 1.75);
    let setup = DrillingSetup::default();
    let free = run(&m, &q0, &setup, false).unwrap();
    let guided = run(&m, &q0, &setup, true).unwrap();
    let (f, g) = (free.figures, guided.figures);
    println!("unguided: {f:?}");
    println!("guided:   {g:?}");
    let deepest = guided
        .samples
        .iter()
        .map(|s| s.tip_depth_m)
        .fold(f64::MIN, f64::max);
    println!("guided: deepest tip {deepest:.4} m");
    assert!(
        g.drill_angle_rms_deg <= 0.5,
        "guided drill angle RMS {} deg",
        g.drill_angle_rms_deg
    );
    assert!(
        g.drill_angle_rms_deg * 10.0 <= f.drill_angle_rms_deg,
        "not 10x better: {} vs {}",
        g.drill_angle_rms_deg,
        f.drill_angle_rms_deg
    );
    assert!(
        g.drill_tip_axis_distance_max_m <= 1e-3,
        "tip off the axis by {} m",
        g.drill_tip_axis_distance_max_m
    );
    assert!(
        g.lamp_aim_error_rms_deg <= 1.0,
        "lamp aim RMS {} deg",
        g.lamp_aim_error_rms_deg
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
}

#[test]
fn fig9_the_hand_leans_on_the_workshop_table_without_entering_it() {
    let m = default_manikin(1.75, 75.0).unwrap();
    let q0 = standing_configuration(&m, 1.75);
    let (samples, top, clearance) = service::drilling::lean_on_table(&m, &q0).unwrap();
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
