//! The binary's global allocator: allocation counting on the loop thread, and the loop thread's
//! pool ([`crate::alloc_pool`]).
//!
//! [`CountingAllocator`] forwards to `System`, except on a thread that has opted in to the pool
//! ([`use_pool_on_this_thread`]): there every allocation is served from the pool while it has a
//! block that fits. Blocks of the pool are given back to it from whichever thread frees them.
//! On threads that asked for counting ([`count_allocations_on_this_thread`]: the service's loop,
//! the benchmark's measured threads) it counts every call that reaches the system allocator
//! (allocation, reallocation and free, whatever the caller, iceoryx2's included) in
//! [`system_calls`], those inside iceoryx2 calls ([`in_endpoint_call`]) also apart in
//! [`port_system_calls`]. With the pool on, the loop's goal is `system_calls() == 0`.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use crate::alloc_pool::POOL;

const COUNT_OFF: u8 = 0;
const COUNT_LOOP: u8 = 1;
const COUNT_PORT: u8 = 2;

thread_local! {
    static COUNT_MODE: Cell<u8> = const { Cell::new(COUNT_OFF) };
    static POOLED: Cell<bool> = const { Cell::new(false) };
    // Per thread, so that a thread's figures are its own (the loop reads its own; tests that
    // count on several threads at once do not see each other's).
    static SYSTEM_CALLS: Cell<u64> = const { Cell::new(0) };
    static PORT_SYSTEM_CALLS: Cell<u64> = const { Cell::new(0) };
}

/// The global allocator of the binary and of the service's unit tests (install it with
/// `#[global_allocator]`; set [`crate::runloop::RunConfig::count_allocations`]).
pub struct CountingAllocator;

#[inline]
fn mode() -> u8 {
    COUNT_MODE.try_with(|c| c.get()).unwrap_or(COUNT_OFF)
}

#[inline]
fn pooled() -> bool {
    POOLED.try_with(|c| c.get()).unwrap_or(false)
}

/// Counts one call that reaches the system allocator, if this thread counts.
#[inline]
fn count_system_call() {
    let bump = |c: &'static std::thread::LocalKey<Cell<u64>>| {
        let _ = c.try_with(|c| c.set(c.get() + 1));
    };
    match mode() {
        COUNT_LOOP => bump(&SYSTEM_CALLS),
        COUNT_PORT => {
            bump(&SYSTEM_CALLS);
            bump(&PORT_SYSTEM_CALLS);
        }
        _ => {}
    }
}

// SAFETY: a pointer is the pool's exactly when `POOL.contains` says so; pool blocks are sized and
// aligned for the layout they were given for (`Pool::alloc`), go back to the pool on free, and are
// copied out on a reallocation they cannot hold; every other call is forwarded to `System` with
// the caller's contract unchanged. The thread-locals are const-initialised `Cell`s without
// destructors, read with `try_with` (safe inside the allocator, even during thread teardown).
unsafe impl GlobalAlloc for CountingAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if pooled() {
            let p = POOL.alloc(layout);
            if !p.is_null() {
                return p;
            }
        }
        count_system_call();
        // SAFETY: the caller's contract is passed on unchanged.
        unsafe { System.alloc(layout) }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        if pooled() {
            let p = POOL.alloc(layout);
            if !p.is_null() {
                // SAFETY: the block holds at least `layout.size()` bytes.
                unsafe { p.write_bytes(0, layout.size()) };
                return p;
            }
        }
        count_system_call();
        // SAFETY: as above.
        unsafe { System.alloc_zeroed(layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if POOL.contains(ptr) {
            if new_size <= POOL.block_size(ptr) {
                return ptr;
            }
            // SAFETY: the caller guarantees `new_size`, rounded up to `layout.align()`, does not
            // overflow isize.
            let grown = unsafe { Layout::from_size_align_unchecked(new_size, layout.align()) };
            // SAFETY: `grown` has a non-zero size (`new_size` > the block's size).
            let p = unsafe { self.alloc(grown) };
            if !p.is_null() {
                // SAFETY: both blocks hold `layout.size()` bytes and are distinct.
                unsafe { core::ptr::copy_nonoverlapping(ptr, p, layout.size()) };
                POOL.free(ptr);
            }
            return p;
        }
        count_system_call();
        // SAFETY: as above.
        unsafe { System.realloc(ptr, layout, new_size) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        if POOL.contains(ptr) {
            POOL.free(ptr);
            return;
        }
        count_system_call();
        // SAFETY: as above.
        unsafe { System.dealloc(ptr, layout) }
    }
}

/// Calls that reached the system allocator so far on this thread while it counted (allocations,
/// reallocations and frees; iceoryx2's included). Needs [`CountingAllocator`].
pub fn system_calls() -> u64 {
    SYSTEM_CALLS.try_with(|c| c.get()).unwrap_or(0)
}

/// The part of [`system_calls`] made inside iceoryx2 calls.
pub fn port_system_calls() -> u64 {
    PORT_SYSTEM_CALLS.try_with(|c| c.get()).unwrap_or(0)
}

/// Counts (or stops counting) this thread's calls to the system allocator.
pub fn count_allocations_on_this_thread(on: bool) {
    COUNT_MODE.with(|c| c.set(if on { COUNT_LOOP } else { COUNT_OFF }));
}

/// Serves (or stops serving) this thread's allocations from the pool; `true` sets the pool up
/// first (once per process) and returns whether it is ready.
pub fn use_pool_on_this_thread(on: bool) -> bool {
    let ready = !on || crate::alloc_pool::set_up();
    POOLED.with(|c| c.set(on && ready));
    ready
}

/// Runs `f` (an iceoryx2 call) with its system-allocator calls also counted in
/// [`port_system_calls`].
pub fn in_endpoint_call<R>(f: impl FnOnce() -> R) -> R {
    if mode() == COUNT_LOOP {
        let _ = COUNT_MODE.try_with(|c| c.set(COUNT_PORT));
        let r = f();
        let _ = COUNT_MODE.try_with(|c| c.set(COUNT_LOOP));
        r
    } else {
        f()
    }
}

#[cfg(test)]
mod tests {
    //! The pool through the crate's test allocator (`lib.rs` installs [`CountingAllocator`]), so
    //! these are the real allocator's paths. One test at a time touches the pool's thread state.
    use super::*;
    use crate::alloc_pool::{PoolStats, CLASS_SIZES};

    /// The pool's counters are process-wide: these tests take turns.
    static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

    fn stats() -> PoolStats {
        POOL.stats()
    }

    #[test]
    fn a_pooled_thread_calls_no_system_allocator_and_other_threads_free_into_the_pool() {
        let _turn = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
        let h = std::thread::spawn(|| {
            assert!(use_pool_on_this_thread(true));
            count_allocations_on_this_thread(true);
            let calls0 = system_calls();
            let served0 = stats().served;
            // Small and odd sizes, alignment, growth within and beyond a block, zeroed blocks.
            let mut v: Vec<u64> = Vec::with_capacity(3);
            for i in 0..100u64 {
                v.push(i);
            }
            let s = String::from("a block of the pool");
            let z = vec![0u8; 300];
            assert!(z.iter().all(|&b| b == 0));
            #[repr(align(256))]
            struct Aligned([u8; 8]);
            let a = Box::new(Aligned([1; 8]));
            assert_eq!((&*a as *const Aligned as usize) % 256, 0);
            assert_eq!(a.0, [1; 8]);
            assert!(POOL.contains(v.as_ptr() as *mut u8));
            let boxed: Box<[u8; 64]> = Box::new([7; 64]);
            let calls = system_calls() - calls0;
            let served = stats().served - served0;
            count_allocations_on_this_thread(false);
            use_pool_on_this_thread(false);
            assert_eq!(calls, 0, "the pooled thread reached the system allocator");
            assert!(served >= 5, "served {served}");
            assert_eq!(v.iter().sum::<u64>(), 4950);
            drop((s, z, a));
            boxed
        });
        let boxed = h.join().unwrap();
        // Freed on this thread (not pooled): back into the pool.
        let p = &*boxed as *const [u8; 64] as *mut u8;
        assert!(POOL.contains(p));
        let before = stats().in_use_bytes;
        drop(boxed);
        assert_eq!(stats().in_use_bytes, before - 64);
    }

    #[test]
    fn an_exhausted_pool_falls_back_to_the_system_allocator_and_says_so() {
        let _turn = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
        let h = std::thread::spawn(|| {
            assert!(use_pool_on_this_thread(true));
            count_allocations_on_this_thread(true);
            let (calls0, ex0) = (system_calls(), stats().exhausted);
            // Larger than the largest block: never the pool's.
            let big = vec![1u8; CLASS_SIZES[CLASS_SIZES.len() - 1] + 1];
            let (calls, ex) = (system_calls() - calls0, stats().exhausted - ex0);
            assert!(!POOL.contains(big.as_ptr() as *mut u8));
            drop(big);
            count_allocations_on_this_thread(false);
            use_pool_on_this_thread(false);
            (calls, ex)
        });
        let (calls, ex) = h.join().unwrap();
        assert_eq!(ex, 1, "the refused request is counted");
        assert_eq!(calls, 1, "and reached the system allocator, counted");
    }

    #[test]
    fn a_thread_that_did_not_opt_in_uses_the_system_allocator() {
        let b = Box::new([0u8; 32]);
        assert!(!POOL.contains(&*b as *const [u8; 32] as *mut u8));
    }
}
