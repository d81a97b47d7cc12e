//! The manikin service: the 1 kHz loop around the engine's pure step (`engine::step`), its iceoryx2
//! endpoints, real-time set-up and diagnostics. Only this crate's `endpoints` and `runloop` touch
//! iceoryx2 and the clock on the service side; the step reads no clock and allocates nothing.

pub mod alloc_count;
pub mod alloc_pool;
pub mod config;
pub mod diagnostics;
pub mod endpoints;
pub mod runloop;
pub mod tick;

// The unit tests count the pure tick's allocations with the service's own counting allocator.
#[cfg(test)]
#[global_allocator]
static TEST_ALLOCATOR: alloc_count::CountingAllocator = alloc_count::CountingAllocator;
