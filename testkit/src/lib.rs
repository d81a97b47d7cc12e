//! The tests' one counting allocator: a global allocator that forwards to `System` and counts, per
//! thread, the allocation calls (`alloc`, `alloc_zeroed`, `realloc`) and the bytes asked for. Per
//! thread, so the harness's other threads (tests run in parallel) cannot disturb a count: a test
//! takes [`allocations`] before and after the code it checks, on its own thread.
//!
//! A test binary installs it with
//! `#[global_allocator] static GLOBAL: testkit::Counting = testkit::Counting;`; the engine's, the C
//! ABI's and the root package's tests share this one copy.
//!
//! [`figures`]: the figures the docs quote, published by the tests that measure them.

pub mod figures;

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

/// The counting allocator: forwards to `System`, counts per thread.
pub struct Counting;

thread_local! {
    static ALLOCATIONS: Cell<u64> = const { Cell::new(0) };
    static BYTES: Cell<u64> = const { Cell::new(0) };
}

fn note(bytes: usize) {
    let _ = ALLOCATIONS.try_with(|c| c.set(c.get() + 1));
    let _ = BYTES.try_with(|c| c.set(c.get() + bytes as u64));
}

// SAFETY: every call is forwarded to `System` unchanged; the counters are const-initialised
// thread-local `Cell`s without destructors, so counting cannot allocate or recurse.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        note(l.size());
        // SAFETY: the caller's contract is passed on unchanged.
        unsafe { System.alloc(l) }
    }
    unsafe fn alloc_zeroed(&self, l: Layout) -> *mut u8 {
        note(l.size());
        // SAFETY: as above.
        unsafe { System.alloc_zeroed(l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        note(n);
        // SAFETY: as above.
        unsafe { System.realloc(p, l, n) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        // SAFETY: as above.
        unsafe { System.dealloc(p, l) }
    }
}

/// Allocation calls made so far on this thread.
pub fn allocations() -> u64 {
    ALLOCATIONS.with(|c| c.get())
}

/// Bytes asked for so far on this thread.
pub fn bytes() -> u64 {
    BYTES.with(|c| c.get())
}
