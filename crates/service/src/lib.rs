//! The manikin service: the model, the passive control step of Rennuit et al. (IROS 2005) and the
//! 1 kHz loop around it. `step` is a pure function of (state, inputs, parameters): no clock, no I/O,
//! no allocation. Only `ports` and `runloop` touch iceoryx2 and the clock.

pub mod anthropometry;
pub mod collision;
pub mod constraints;
pub mod control;
pub mod drilling;
pub mod guides;
pub mod haptic;
pub mod integrate;
pub mod kinematics;
pub mod lcp;
pub mod math;
pub mod mocap_targets;
pub mod model;
pub mod ports;
pub mod projections;
pub mod runloop;
pub mod scene;
pub mod step;
pub mod urdf;
