//! The loop thread's allocation pool (issue 20): a fixed region of small blocks, set up and
//! prefaulted before the first tick, from which [`crate::alloc_count::CountingAllocator`] serves
//! every allocation the loop thread makes once it has opted in, iceoryx2's own included (0.10
//! allocates one reference-counted block per loaned or received sample).
//!
//! - **Layout.** Nine size classes, 16 B to 4 KiB (powers of two), [`BLOCKS_PER_CLASS`] blocks each,
//!   laid out one class after another in one page-aligned region of [`REGION_BYTES`]; a block is
//!   therefore aligned to its size. A request takes the smallest class that holds both its size
//!   and its alignment, or the next larger class when that one is full.
//! - **Lock-free.** A class's blocks are a bitmap of atomic words: a block is claimed by a
//!   compare-and-swap that sets its bit, and freed by an atomic AND that clears it. No lock, no
//!   syscall, nothing grows after [`set_up`].
//! - **Any thread frees.** A block is the pool's if its address is inside the region, so a block
//!   given out on the loop thread and dropped on another (a sample handed to another thread, a
//!   `Vec` sent away) goes back to the pool from there, with the same atomic AND.
//! - **Empty pool.** A request the pool cannot serve (too large, or every class it fits is full)
//!   falls back to the system allocator and is counted in [`Pool::exhausted`] (Diagnostics'
//!   `pool_exhausted`, which `manikin watch` warns about) and in the loop's system calls: the
//!   loop keeps running, visibly. Refusing instead would abort the process, and the driver's
//!   watchdog would then zero the force: safe, but a dead service for one late block.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};

/// Block sizes of the classes, bytes.
pub const CLASS_SIZES: [usize; 9] = [16, 32, 64, 128, 256, 512, 1024, 2048, 4096];
/// Blocks in each class.
pub const BLOCKS_PER_CLASS: usize = 256;
const WORDS: usize = BLOCKS_PER_CLASS / 64;
const PAGE: usize = 4096;

const fn class_offset(c: usize) -> usize {
    let mut off = 0;
    let mut i = 0;
    while i < c {
        off += CLASS_SIZES[i] * BLOCKS_PER_CLASS;
        i += 1;
    }
    off
}

/// Bytes of the whole region (2 MiB less a page).
pub const REGION_BYTES: usize = class_offset(CLASS_SIZES.len());

/// The pool's state: the region's address and, per class, which blocks are in use.
pub struct Pool {
    base: AtomicUsize,
    used: [[AtomicU64; WORDS]; CLASS_SIZES.len()],
    in_use_bytes: AtomicUsize,
    high_water_bytes: AtomicUsize,
    served: AtomicU64,
    exhausted: AtomicU64,
}

/// The process's one pool.
pub static POOL: Pool = Pool::new();

/// The pool's lifetime figures.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct PoolStats {
    /// Allocations the pool served.
    pub served: u64,
    /// Requests it could not serve (sent to the system allocator instead).
    pub exhausted: u64,
    /// Bytes of blocks in use now.
    pub in_use_bytes: usize,
    /// The most bytes of blocks ever in use at once.
    pub high_water_bytes: usize,
}

impl Pool {
    #[allow(clippy::declare_interior_mutable_const)]
    const fn new() -> Pool {
        const ZERO: AtomicU64 = AtomicU64::new(0);
        const CLASS: [AtomicU64; WORDS] = [ZERO; WORDS];
        Pool {
            base: AtomicUsize::new(0),
            used: [CLASS; CLASS_SIZES.len()],
            in_use_bytes: AtomicUsize::new(0),
            high_water_bytes: AtomicUsize::new(0),
            served: AtomicU64::new(0),
            exhausted: AtomicU64::new(0),
        }
    }

    /// Whether `ptr` is one of the pool's blocks.
    #[inline]
    pub fn contains(&self, ptr: *mut u8) -> bool {
        let b = self.base.load(Ordering::Acquire);
        let p = ptr as usize;
        b != 0 && p >= b && p < b + REGION_BYTES
    }

    /// A block for `layout`, or null when the pool is not set up, the request is larger than the
    /// largest block, or every class it fits is full (counted in `exhausted`).
    pub fn alloc(&self, layout: Layout) -> *mut u8 {
        let b = self.base.load(Ordering::Acquire);
        if b == 0 {
            return core::ptr::null_mut();
        }
        let need = layout.size().max(layout.align()).max(1);
        let first = CLASS_SIZES.iter().position(|&s| s >= need);
        if let Some(first) = first {
            for (c, &size) in CLASS_SIZES.iter().enumerate().skip(first) {
                if let Some(i) = self.claim(c) {
                    let now = self.in_use_bytes.fetch_add(size, Ordering::Relaxed) + size;
                    self.high_water_bytes.fetch_max(now, Ordering::Relaxed);
                    self.served.fetch_add(1, Ordering::Relaxed);
                    return (b + class_offset(c) + i * size) as *mut u8;
                }
            }
        }
        self.exhausted.fetch_add(1, Ordering::Relaxed);
        core::ptr::null_mut()
    }

    /// Claims a free block of class `c`: its index.
    fn claim(&self, c: usize) -> Option<usize> {
        for (w, word) in self.used[c].iter().enumerate() {
            let mut cur = word.load(Ordering::Relaxed);
            while cur != u64::MAX {
                let bit = (!cur).trailing_zeros() as usize;
                match word.compare_exchange_weak(
                    cur,
                    cur | (1u64 << bit),
                    Ordering::Acquire,
                    Ordering::Relaxed,
                ) {
                    Ok(_) => return Some(w * 64 + bit),
                    Err(now) => cur = now,
                }
            }
        }
        None
    }

    /// The class and index of one of the pool's blocks.
    fn locate(&self, ptr: *mut u8) -> (usize, usize) {
        let off = ptr as usize - self.base.load(Ordering::Acquire);
        let c = (0..CLASS_SIZES.len())
            .rev()
            .find(|&c| off >= class_offset(c))
            .unwrap_or(0);
        (c, (off - class_offset(c)) / CLASS_SIZES[c])
    }

    /// The size of the block `ptr` (one of the pool's).
    pub fn block_size(&self, ptr: *mut u8) -> usize {
        CLASS_SIZES[self.locate(ptr).0]
    }

    /// Gives a block back, from any thread.
    pub fn free(&self, ptr: *mut u8) {
        let (c, i) = self.locate(ptr);
        let bit = 1u64 << (i % 64);
        let was = self.used[c][i / 64].fetch_and(!bit, Ordering::Release);
        if was & bit != 0 {
            self.in_use_bytes
                .fetch_sub(CLASS_SIZES[c], Ordering::Relaxed);
        }
    }

    /// The lifetime figures.
    pub fn stats(&self) -> PoolStats {
        PoolStats {
            served: self.served.load(Ordering::Relaxed),
            exhausted: self.exhausted.load(Ordering::Relaxed),
            in_use_bytes: self.in_use_bytes.load(Ordering::Relaxed),
            high_water_bytes: self.high_water_bytes.load(Ordering::Relaxed),
        }
    }
}

/// Sets the pool up once per process: takes its region from the system allocator and writes
/// every page, so that no block faults a page in on the loop thread (the service also
/// `mlockall`s). Returns whether the pool is ready.
pub fn set_up() -> bool {
    if POOL.base.load(Ordering::Acquire) != 0 {
        return true;
    }
    let Ok(layout) = Layout::from_size_align(REGION_BYTES, PAGE) else {
        return false;
    };
    // SAFETY: the layout has a non-zero size; the region is never freed (the pool lives as long
    // as the process, and blocks may be freed into it from any thread at any time).
    let p = unsafe { System.alloc(layout) };
    if p.is_null() {
        return false;
    }
    for off in (0..REGION_BYTES).step_by(PAGE) {
        // SAFETY: `off` is inside the region just allocated.
        unsafe { p.add(off).write_volatile(0) };
    }
    if POOL
        .base
        .compare_exchange(0, p as usize, Ordering::AcqRel, Ordering::Acquire)
        .is_err()
    {
        // Another thread set it up first.
        // SAFETY: `p` came from `System.alloc(layout)` above and was never handed out.
        unsafe { System.dealloc(p, layout) };
    }
    true
}
