//! Test oracles shared by the engine's test binaries (off the real-time path, allocating, dense):
//! `projections`, the paper's §II-B projections as dense operators. Each binary uses a part of
//! it, so what one leaves unused is not dead code.
#![allow(dead_code)]

pub mod projections;
