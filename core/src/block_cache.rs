//! A global allocator that keeps large freed blocks for reuse instead of handing them back to
//! the operating system.
//!
//! Why: a training step allocates and frees its whole activation set (≈ 1.2 GB at the paper
//! config) every step. glibc serves blocks that large from `mmap` or from per-thread heaps it
//! unmaps again when they empty, so every step touched fresh pages: a page fault, a memory
//! cgroup charge and a zeroing per 4 KiB page, and TLB shootdowns on release. Measured on the
//! paper-config STA step: 7% of the time in the kernel, nearly all of it that.
//!
//! How: blocks of at least [`MIN_CACHED`] bytes are rounded up to a size class (four per
//! power of two, so at most 25% slack) and, when freed, pushed onto that class's stack; the
//! next request of the class pops one. Everything smaller goes straight to the system
//! allocator. The cache holds at most [`DEFAULT_CAP_MB`] MiB (`CROSTA_BLOCK_CACHE_MB`
//! overrides it; 0 disables caching): beyond that, freed blocks go back to the system.
//! `alloc_zeroed` of a reused block zeroes it with `memset` (cheaper than a fault per page).
//!
//! Binaries opt in with `#[global_allocator] static A: BlockCache = BlockCache;`
//! (the `crosta` CLI does).

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

/// Smallest block the cache keeps (256 KiB).
pub const MIN_CACHED: usize = 1 << 18;
/// Largest alignment a cached block may ask for (one page).
const MAX_ALIGN: usize = 4096;
/// Default cap on the bytes held in the cache.
pub const DEFAULT_CAP_MB: usize = 4096;
/// Size classes: 4 per octave from 2^18 up to 2^40 bytes.
const CLASSES: usize = 4 * (40 - 18);
/// Free blocks kept per class.
const SLOTS: usize = 512;

struct Stack {
    len: usize,
    ptrs: [usize; SLOTS],
}

#[allow(clippy::declare_interior_mutable_const)]
const EMPTY: Mutex<Stack> = Mutex::new(Stack {
    len: 0,
    ptrs: [0; SLOTS],
});
static FREE: [Mutex<Stack>; CLASSES] = [EMPTY; CLASSES];
/// Bytes currently held in the stacks.
static CACHED: AtomicUsize = AtomicUsize::new(0);
/// The cap in bytes; `usize::MAX` until read from the environment.
static CAP: AtomicUsize = AtomicUsize::new(usize::MAX);

/// The caching allocator (see the module doc).
pub struct BlockCache;

/// `(class index, class size in bytes)` for a block of `size ≥ MIN_CACHED` bytes.
fn class_of(size: usize) -> Option<(usize, usize)> {
    let octave = (usize::BITS - 1 - size.leading_zeros()) as usize; // floor(log2 size)
    let base = 1usize << octave;
    let quarter = base / 4;
    // Smallest q in 1..=4 with base + q·quarter ≥ size (q = 0 when size is a power of two).
    let q = (size - base).div_ceil(quarter);
    let (octave, q) = if q == 4 { (octave + 1, 0) } else { (octave, q) };
    let idx = (octave.checked_sub(18)?) * 4 + q;
    (idx < CLASSES).then(|| (idx, (1usize << octave) + q * ((1usize << octave) / 4)))
}

fn cap() -> usize {
    let c = CAP.load(Ordering::Relaxed);
    if c != usize::MAX {
        return c;
    }
    // Reading the environment allocates, but only small blocks, which bypass the cache.
    let mb = std::env::var("CROSTA_BLOCK_CACHE_MB")
        .ok()
        .and_then(|v| v.trim().parse::<usize>().ok())
        .unwrap_or(DEFAULT_CAP_MB);
    let c = mb.saturating_mul(1 << 20).min(usize::MAX - 1);
    CAP.store(c, Ordering::Relaxed);
    c
}

/// The layout a cached class is allocated with: page-aligned, so that any request of the
/// class (alignment ≤ [`MAX_ALIGN`]) can take any of its blocks.
fn class_layout(class_size: usize) -> Layout {
    // SAFETY: class sizes are ≥ 2^18 and < 2^41; 4096 is a power of two.
    unsafe { Layout::from_size_align_unchecked(class_size, MAX_ALIGN) }
}

fn cacheable(layout: &Layout) -> Option<(usize, usize)> {
    if layout.size() >= MIN_CACHED && layout.align() <= MAX_ALIGN {
        class_of(layout.size())
    } else {
        None
    }
}

fn pop(idx: usize, class_size: usize) -> Option<*mut u8> {
    let mut s = FREE[idx].lock().unwrap_or_else(|e| e.into_inner());
    if s.len == 0 {
        return None;
    }
    s.len -= 1;
    CACHED.fetch_sub(class_size, Ordering::Relaxed);
    Some(s.ptrs[s.len] as *mut u8)
}

/// Pushes a freed block; false when the class's stack or the cap is full.
fn push(idx: usize, class_size: usize, p: *mut u8) -> bool {
    if CACHED.load(Ordering::Relaxed) + class_size > cap() {
        return false;
    }
    let mut s = FREE[idx].lock().unwrap_or_else(|e| e.into_inner());
    if s.len == SLOTS {
        return false;
    }
    let n = s.len;
    s.ptrs[n] = p as usize;
    s.len += 1;
    CACHED.fetch_add(class_size, Ordering::Relaxed);
    true
}

// SAFETY: every block handed out is either from `System` with the class layout (cached
// sizes) or from `System` with the caller's layout (the rest), and is released the same way;
// a cached block is owned by exactly one stack slot or one caller at any time.
unsafe impl GlobalAlloc for BlockCache {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        match cacheable(&layout) {
            Some((idx, size)) => pop(idx, size).unwrap_or_else(|| System.alloc(class_layout(size))),
            None => System.alloc(layout),
        }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        match cacheable(&layout) {
            Some((idx, size)) => match pop(idx, size) {
                Some(p) => {
                    std::ptr::write_bytes(p, 0, layout.size());
                    p
                }
                None => System.alloc_zeroed(class_layout(size)),
            },
            None => System.alloc_zeroed(layout),
        }
    }

    unsafe fn dealloc(&self, p: *mut u8, layout: Layout) {
        match cacheable(&layout) {
            Some((idx, size)) => {
                if !push(idx, size, p) {
                    System.dealloc(p, class_layout(size))
                }
            }
            None => System.dealloc(p, layout),
        }
    }

    unsafe fn realloc(&self, p: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        // SAFETY (of the layout): the caller guarantees new_size is valid for the alignment.
        let new_layout = Layout::from_size_align_unchecked(new_size, layout.align());
        match (cacheable(&layout), cacheable(&new_layout)) {
            (None, None) => System.realloc(p, layout, new_size),
            (Some((a, _)), Some((b, _))) if a == b => p,
            _ => {
                let q = self.alloc(new_layout);
                if !q.is_null() {
                    std::ptr::copy_nonoverlapping(p, q, layout.size().min(new_size));
                    self.dealloc(p, layout);
                }
                q
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn classes_cover_the_size_with_at_most_a_quarter_of_slack() {
        let mut last: Option<(usize, usize)> = None;
        for size in (MIN_CACHED..MIN_CACHED * 64).step_by(4093) {
            let (idx, cs) = class_of(size).unwrap();
            assert!(cs >= size, "{size} -> {cs}");
            assert!((cs - size) * 4 <= size, "{size} -> {cs}");
            // Classes grow with the size, and one index always means one size.
            if let Some((li, ls)) = last {
                assert!(idx >= li && (idx != li || cs == ls), "{size}");
            }
            last = Some((idx, cs));
        }
        assert_eq!(class_of(MIN_CACHED), Some((0, MIN_CACHED)));
        assert_eq!(
            class_of(MIN_CACHED + 1),
            Some((1, MIN_CACHED + MIN_CACHED / 4))
        );
        assert_eq!(class_of(2 * MIN_CACHED), Some((4, 2 * MIN_CACHED)));
    }

    #[test]
    fn blocks_are_reused_zeroed_and_resized() {
        let a = BlockCache;
        // 3·2^18 is a class boundary: 1000 bytes below it leaves room to grow within the class.
        let layout = Layout::from_size_align(MIN_CACHED * 3 - 1000, 64).unwrap();
        unsafe {
            let p = a.alloc(layout);
            assert!(!p.is_null());
            std::ptr::write_bytes(p, 0xAB, layout.size());
            a.dealloc(p, layout);
            // Other tests run in this process with the system allocator, so the cache is
            // ours alone: the same class gives the same block back, zeroed when asked.
            let q = a.alloc_zeroed(layout);
            assert_eq!(q, p);
            let bytes = std::slice::from_raw_parts(q, layout.size());
            assert!(bytes.iter().all(|&b| b == 0));
            // Growing within the class keeps the block; beyond it moves and keeps the data.
            *q = 7;
            let r = a.realloc(q, layout, layout.size() + 100);
            assert_eq!(r, q);
            let grown = Layout::from_size_align(layout.size() + 100, 64).unwrap();
            let s = a.realloc(r, grown, MIN_CACHED * 8);
            assert_eq!(*s, 7);
            a.dealloc(s, Layout::from_size_align(MIN_CACHED * 8, 64).unwrap());
            // Small blocks bypass the cache.
            let small = Layout::from_size_align(64, 8).unwrap();
            let t = a.alloc(small);
            a.dealloc(t, small);
        }
    }
}
