//! A global allocator that counts, and can cap, the heap: for the benchmark's allocations per
//! glimpse, the no-allocation tests and the simulated firmware's `--heap-limit`.
//!
//! Register it in a binary or test with
//! `#[global_allocator] static HEAP: CountingAllocator = CountingAllocator::new();`
//! and read [`CountingAllocator::stats`]. With a cap set ([`CountingAllocator::set_limit`]), an
//! allocation that would take the live heap above it fails (the allocation returns null, which
//! Rust turns into an allocation-failure abort with the size named), as it would on a device.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

/// Counters of a [`CountingAllocator`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct HeapStats {
    /// Allocations (including reallocations) since the start.
    pub allocations: usize,
    /// Bytes requested by them.
    pub allocated_bytes: usize,
    /// Live bytes now, and the most ever live.
    pub live_bytes: usize,
    pub peak_bytes: usize,
    /// Allocations refused by the cap.
    pub refused: usize,
}

impl HeapStats {
    /// The counters from `earlier` to `self` (peak: the later's).
    pub fn since(&self, earlier: &HeapStats) -> HeapStats {
        HeapStats {
            allocations: self.allocations - earlier.allocations,
            allocated_bytes: self.allocated_bytes - earlier.allocated_bytes,
            live_bytes: self.live_bytes,
            peak_bytes: self.peak_bytes,
            refused: self.refused - earlier.refused,
        }
    }
}

/// The system allocator, counted. See the module docs.
pub struct CountingAllocator {
    allocations: AtomicUsize,
    allocated_bytes: AtomicUsize,
    live_bytes: AtomicUsize,
    peak_bytes: AtomicUsize,
    refused: AtomicUsize,
    limit: AtomicUsize,
}

impl CountingAllocator {
    pub const fn new() -> CountingAllocator {
        CountingAllocator {
            allocations: AtomicUsize::new(0),
            allocated_bytes: AtomicUsize::new(0),
            live_bytes: AtomicUsize::new(0),
            peak_bytes: AtomicUsize::new(0),
            refused: AtomicUsize::new(0),
            limit: AtomicUsize::new(usize::MAX),
        }
    }

    pub fn stats(&self) -> HeapStats {
        HeapStats {
            allocations: self.allocations.load(Ordering::Relaxed),
            allocated_bytes: self.allocated_bytes.load(Ordering::Relaxed),
            live_bytes: self.live_bytes.load(Ordering::Relaxed),
            peak_bytes: self.peak_bytes.load(Ordering::Relaxed),
            refused: self.refused.load(Ordering::Relaxed),
        }
    }

    /// Caps the live heap at `bytes` (`None`: no cap).
    pub fn set_limit(&self, bytes: Option<usize>) {
        self.limit.store(bytes.unwrap_or(usize::MAX), Ordering::Relaxed);
    }

    /// Restarts the peak at the live heap.
    pub fn reset_peak(&self) {
        self.peak_bytes.store(self.live_bytes.load(Ordering::Relaxed), Ordering::Relaxed);
    }

    /// Reserves `size` more live bytes, or refuses them over the cap.
    fn reserve(&self, size: usize) -> bool {
        let limit = self.limit.load(Ordering::Relaxed);
        let mut live = self.live_bytes.load(Ordering::Relaxed);
        loop {
            let next = match live.checked_add(size) {
                Some(n) if n <= limit => n,
                _ => {
                    self.refused.fetch_add(1, Ordering::Relaxed);
                    return false;
                }
            };
            match self.live_bytes.compare_exchange_weak(live, next, Ordering::Relaxed, Ordering::Relaxed) {
                Ok(_) => {
                    self.peak_bytes.fetch_max(next, Ordering::Relaxed);
                    self.allocations.fetch_add(1, Ordering::Relaxed);
                    self.allocated_bytes.fetch_add(size, Ordering::Relaxed);
                    return true;
                }
                Err(now) => live = now,
            }
        }
    }
}

impl Default for CountingAllocator {
    fn default() -> Self {
        CountingAllocator::new()
    }
}

// SAFETY: every call is forwarded to `System` with the caller's layout; the counters only decide
// whether to forward an allocation at all.
unsafe impl GlobalAlloc for CountingAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if !self.reserve(layout.size()) {
            return std::ptr::null_mut();
        }
        let p = System.alloc(layout);
        if p.is_null() {
            self.live_bytes.fetch_sub(layout.size(), Ordering::Relaxed);
        }
        p
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        if !self.reserve(layout.size()) {
            return std::ptr::null_mut();
        }
        let p = System.alloc_zeroed(layout);
        if p.is_null() {
            self.live_bytes.fetch_sub(layout.size(), Ordering::Relaxed);
        }
        p
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        System.dealloc(ptr, layout);
        self.live_bytes.fetch_sub(layout.size(), Ordering::Relaxed);
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        let old = layout.size();
        if new_size > old && !self.reserve(new_size - old) {
            return std::ptr::null_mut();
        }
        if new_size <= old {
            self.allocations.fetch_add(1, Ordering::Relaxed);
        }
        let p = System.realloc(ptr, layout, new_size);
        if p.is_null() {
            if new_size > old {
                self.live_bytes.fetch_sub(new_size - old, Ordering::Relaxed);
            }
        } else if new_size < old {
            self.live_bytes.fetch_sub(old - new_size, Ordering::Relaxed);
        }
        p
    }
}
