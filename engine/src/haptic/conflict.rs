//! The bounded resistance of a real conflict: the coupling's force on the operator shaped below the
//! device's limit when the body cannot follow the device.

use crate::math::Vec6;

/// The bounded resistance of a real conflict: unless a contact holds the hand (a push on a
/// surface is the task), a coupling force beyond the knee is the body failing to follow the
/// device (out of reach, held by a joint limit, dragging the body along), and the coupling's force
/// on the operator `f` is shaped to `s(|f|) f/|f|`, with `s(x) = x` up to the knee and
/// `k + (c − k) tanh((x − k)/(c − k))` above it (continuous with its first derivative, below `c`
/// always), blended in and out over `ramp_s` so that a change of feasibility never jumps. The
/// torque is shaped alike.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ConflictConfig {
    /// Force below which nothing changes, N.
    pub knee_n: f64,
    /// Largest force felt in a conflict, N (`inf`: no bound).
    pub ceiling_n: f64,
    /// Torque below which nothing changes, N·m.
    pub knee_nm: f64,
    /// Largest torque felt in a conflict, N·m.
    pub ceiling_nm: f64,
    /// Time the bound takes to come in or go out, s.
    pub ramp_s: f64,
}

impl Default for ConflictConfig {
    fn default() -> Self {
        ConflictConfig {
            knee_n: 12.0,
            ceiling_n: 20.0,
            knee_nm: 1.2,
            ceiling_nm: 2.0,
            ramp_s: 0.1,
        }
    }
}

/// `s(x)` of [`ConflictConfig`]: `x` up to `knee`, then rising to `ceiling` with slope 1 at the
/// knee.
pub fn soft_bound(x: f64, knee: f64, ceiling: f64) -> f64 {
    if x <= knee || ceiling.is_nan() || ceiling == f64::INFINITY {
        return x;
    }
    let room = (ceiling - knee).max(0.0);
    if room <= 0.0 {
        return knee.max(0.0);
    }
    knee + room * ((x - knee) / room).tanh()
}

/// Shapes the force and torque of `w` by [`soft_bound`], blended by `level` in `0..=1` (0: not
/// at all); returns whether it changed anything.
pub fn conflict_bound(w: &mut Vec6, c: &ConflictConfig, level: f64) -> bool {
    if level.is_nan() || level <= 0.0 {
        return false;
    }
    let mut changed = false;
    for (start, knee, ceiling) in [(0, c.knee_n, c.ceiling_n), (3, c.knee_nm, c.ceiling_nm)] {
        let x = w.fixed_rows::<3>(start).norm();
        let s = soft_bound(x, knee, ceiling);
        if x > 0.0 && s < x {
            let scale = 1.0 - level.min(1.0) * (1.0 - s / x);
            w.fixed_rows_mut::<3>(start).scale_mut(scale);
            changed = true;
        }
    }
    changed
}
