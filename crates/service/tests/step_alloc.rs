//! The tick allocates nothing: a counting global allocator over 10,000 steps of the default manikin
//! with 5 moving control points (STYLE.md habit 4). Counting is per thread, so the test harness's
//! own threads do not disturb it.

#![allow(clippy::unwrap_used)] // a failed unwrap in a test is a failed test

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use nalgebra::{Isometry3, Translation3, UnitQuaternion};
use service::anthropometry::{default_manikin, standing_configuration};
use service::math::Vec6;
use service::step::{Controller, StepConfig, Target};

struct Counting;

thread_local! {
    static ALLOCS: Cell<u64> = const { Cell::new(0) };
    static BYTES: Cell<u64> = const { Cell::new(0) };
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        let _ = ALLOCS.try_with(|c| c.set(c.get() + 1));
        let _ = BYTES.try_with(|c| c.set(c.get() + l.size() as u64));
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        unsafe { System.dealloc(p, l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        let _ = ALLOCS.try_with(|c| c.set(c.get() + 1));
        let _ = BYTES.try_with(|c| c.set(c.get() + n as u64));
        unsafe { System.realloc(p, l, n) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn counts() -> (u64, u64) {
    (ALLOCS.with(|c| c.get()), BYTES.with(|c| c.get()))
}

#[test]
fn ten_thousand_steps_allocate_nothing() {
    let model = default_manikin(1.75, 75.0).unwrap();
    let q0 = standing_configuration(&model, 1.75);
    let mut config = StepConfig::default_for(&model);
    config.control_points.truncate(5);
    config.q0 = Some(q0);
    config.gravity = Some(nalgebra::Vector3::new(0.0, 0.0, -9.81));
    let mut c = Controller::new(model, config).unwrap();
    let start: Vec<Isometry3<f64>> = (0..5).map(|i| c.point_pose(i)).collect();
    let mut targets: Vec<Target> = start.iter().map(|p| Target::hold(*p)).collect();
    let before = counts();
    for k in 0..10_000 {
        let t = k as f64 * 1e-3;
        for (i, tg) in targets.iter_mut().enumerate() {
            let d = 0.1 * (t * (1.0 + i as f64)).sin();
            tg.pose = Isometry3::from_parts(
                Translation3::from(
                    start[i].translation.vector + nalgebra::Vector3::new(d, 0.5 * d, 0.2 * d),
                ),
                UnitQuaternion::from_euler_angles(0.3 * d, 0.0, 0.0) * start[i].rotation,
            );
            tg.twist = Vec6::new(0.1, 0.05, 0.02, 0.03, 0.0, 0.0) * (t * (1.0 + i as f64)).cos();
        }
        let out = c.step(&targets);
        assert!(!out.nonfinite);
    }
    let after = counts();
    assert_eq!(after.0 - before.0, 0, "allocations during 10,000 steps");
    assert_eq!(after.1 - before.1, 0, "bytes allocated during 10,000 steps");
    // The counter works: an allocation here is seen.
    let v: Vec<u8> = Vec::with_capacity(16);
    drop(v);
    assert!(counts().0 > after.0, "the counting allocator counts");
}
