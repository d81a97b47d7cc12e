//! The figures of a run (Fig. 7): the drill's angle and the lamp's aim over the working phase, the
//! bit tip's distance from the hole's axis, and the energies that show the loop passive.

use super::DrillingSample;

/// Figures of one run.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct DrillingFigures {
    /// RMS of `drill_angle_deg` over the working phase, 2.5 s to 6.5 s (degrees).
    pub drill_angle_rms_deg: f64,
    /// Largest `drill_angle_deg` over the working phase (degrees).
    pub drill_angle_max_deg: f64,
    /// While drilling.
    pub drill_tip_axis_distance_max_m: f64,
    /// Off-axis distance of the bit tip where it crossed the wall's surface (m; NaN if it never did).
    pub hole_position_error_m: f64,
    /// RMS of `lamp_aim_deg` over the working phase (degrees).
    pub lamp_aim_error_rms_deg: f64,
    /// Lowest total energy the manikin took in through all its ports (J). The manikin stores none
    /// (eq. 10 is first order, no gravity here), so a passive loop keeps it >= 0: single ports may
    /// give energy back, never more than the others brought in.
    pub port_energy_min_j: f64,
    /// Lowest energy the operator supplied through the guides' couplings (J); passive guides keep it
    /// above minus the couplings' stored energy at the start (`guide_stored_start_j`).
    pub operator_energy_min_j: f64,
    /// Energy stored in the guides' operator couplings at the start, t = 0 (J).
    pub guide_stored_start_j: f64,
    /// The guides' injected energy (module `guides`, "Energy"; `run`'s doc for the formula): the
    /// sum over steps of its positive part (J, ≥ 0): energy the guided control points received
    /// that no guide object delivered and the operator did not supply directly.
    pub guide_injected_created_j: f64,
    /// Same, the negative part (J, ≥ 0): delivered by an object and not received by the manikin.
    pub guide_injected_absorbed_j: f64,
    /// The part of `guide_injected_created_j` created during engage and release ramps (J).
    pub guide_injected_ramp_created_j: f64,
    /// What the guide objects delivered to the manikin's tools in all (J), for scale.
    pub guide_delivered_j: f64,
    /// Largest |residual| of a guide's own balance in one step (J; rounding).
    pub guide_balance_residual_max_j: f64,
    /// Smallest energy a guide's end stops absorbed in one step (J; ≥ 0 for an inelastic stop).
    pub guide_stop_absorbed_min_j: f64,
    /// The joint-limit margin: the smallest distance of a joint that carries a tool (on the chain
    /// from the root to the drill's or the lamp's link: trunk, shoulder, elbow, wrist) to any of
    /// its limits over the run, every step (degrees; negative past a limit; NaN when none has one).
    pub joint_limit_margin_deg: f64,
    /// Which joint and bound that was (`"right_shoulder swing"`; empty without limits).
    pub joint_limit_nearest: String,
}

impl DrillingFigures {
    /// The figures of `samples`. `hole_position_error_m` and `port_energy_min_j` are the samples'
    /// approximations; `run` replaces them with the per-step values.
    pub(super) fn from_samples(
        samples: &[DrillingSample],
        operator_energy_min_j: f64,
        guide_stored_start_j: f64,
    ) -> DrillingFigures {
        // Figures over the working phase (from settling at the hole to the end of drilling).
        let work: Vec<&DrillingSample> = samples
            .iter()
            .filter(|s| (2.5..6.5).contains(&s.t_s))
            .collect();
        let n = work.len().max(1) as f64;
        let rms = |f: &dyn Fn(&DrillingSample) -> f64| {
            (work.iter().map(|s| f(s).powi(2)).sum::<f64>() / n).sqrt()
        };
        let drilling: Vec<&&DrillingSample> = work.iter().filter(|s| s.drilling).collect();
        DrillingFigures {
            drill_angle_rms_deg: rms(&|s| s.drill_angle_deg),
            drill_angle_max_deg: work.iter().map(|s| s.drill_angle_deg).fold(0.0, f64::max),
            drill_tip_axis_distance_max_m: drilling
                .iter()
                .map(|s| s.tip_axis_distance_m)
                .fold(0.0, f64::max),
            hole_position_error_m: drilling
                .iter()
                .map(|s| s.tip_axis_distance_m)
                .fold(0.0, f64::max),
            lamp_aim_error_rms_deg: rms(&|s| s.lamp_aim_deg),
            port_energy_min_j: samples.iter().map(|s| s.port_energy_j).fold(0.0, f64::min),
            operator_energy_min_j,
            guide_stored_start_j,
            ..DrillingFigures::default()
        }
    }
}
