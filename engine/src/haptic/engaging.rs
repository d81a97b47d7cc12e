//! The port's soft engage: when it begins, the hand's target through its slide, and the felt force's
//! ramp (the slide and the ramp themselves are [`super::engage`]).

use super::*;

impl HapticPort {
    /// Call before making the command at `now_ns`, with the hand at `hand`: begins an engage when
    /// the coupling renders again after a command that did not (the first, after a fault, a stale
    /// device, a release or a failed step): the felt force's ramp, and the slide of the hand's
    /// target from the hand to the device ([`EngageSlide`]). Returns whether one began now.
    pub fn begin_engage(&mut self, now_ns: u64, hand: &Isometry3<f64>) -> bool {
        if !self.rendering && self.renderable(now_ns) {
            self.engage_ns = Some(now_ns);
            self.stats.engages += 1;
            self.slide = self
                .hand_target(now_ns)
                .map(|target| EngageSlide::begin(now_ns, hand, &target));
            true
        } else {
            false
        }
    }

    /// The hand's target at `now_ns` as the coupling sees it, for a hand at `hand` coupled with
    /// stiffness `stiffness` (N/m, N·m/rad) and damping `damping` (N·s/m, N·m·s/rad): the device's
    /// ([`Self::hand_target`]) through the engage's slide, which advances here and ends once the
    /// hand has come to the device.
    pub fn coupling_target(
        &mut self,
        now_ns: u64,
        hand: &Isometry3<f64>,
        stiffness: [f64; 2],
        damping: [f64; 2],
    ) -> Option<Target> {
        let target = self.hand_target(now_ns)?;
        let Some(slide) = self.slide.as_mut() else {
            return Some(target);
        };
        let (shaped, over) = slide.shape(
            &target,
            hand,
            now_ns,
            &self.config.engage,
            stiffness,
            damping,
        );
        if over {
            self.slide = None;
        }
        Some(shaped)
    }

    /// The engage ramp's `(σ, σ')` at `now_ns` (`(1, 0)` outside a ramp).
    pub fn engage_ramp(&self, now_ns: u64) -> (f64, f64) {
        match self.engage_ns {
            Some(t) => engage_ramp(
                now_ns.saturating_sub(t) as f64 * 1e-9,
                self.config.engage.ramp_s,
            ),
            None => (1.0, 0.0),
        }
    }
}
