//! The loop thread's allocator: after warm-up, a tick makes no call into the system allocator.
//!
//! tract allocates the intermediate tensors of every model run and frees them at its end, so a
//! tick with a model makes the same few dozen allocations every time (the rest of the tick
//! allocates nothing). [`RtAlloc`] is a global allocator over [`System`] that keeps, for a
//! thread that has called [`enter_loop_thread`], the blocks it frees on per-size free lists of
//! its own and hands them back out to its next allocations of the same size class: after a
//! model's first few ticks (three for the shipped models), tract's tensors are recycled in a few
//! instructions, with no lock, no system call and no page fault, and the tick's time no longer
//! depends on the state of the process's heap. Every other thread allocates from [`System`] as
//! usual.
//!
//! The binary installs it (`#[global_allocator]` in `main.rs`); without it the loop runs
//! unchanged on whatever allocator the program has, and [`stats`] stays at zero.
//!
//! Sizes are rounded up to one of four classes per power of two (at most a quarter more memory)
//! for every thread, so that any block freed on the loop thread fits any later request of its
//! class, whichever thread allocated it. Blocks over [`MAX_CLASS`] bytes or aligned to more than
//! 128 bytes are never cached. The cache holds at most [`MAX_CACHED`] bytes; what the thread
//! frees beyond that goes back to the system, and [`LoopThreadGuard`] returns all of it when
//! the thread leaves loop mode.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::UnsafeCell;
use std::ptr;

/// The smallest block, bytes (room for the free list's pointer).
const MIN_CLASS: usize = 16;
/// The largest block the loop thread caches, bytes.
pub const MAX_CLASS: usize = 1 << 22;
/// Size classes: 16, then four per power of two up to [`MAX_CLASS`].
const N_CLASSES: usize = 1 + 4 * (22 - 4);
/// Alignments cached: up to 16, 32, 64 and 128 bytes.
const N_ALIGNS: usize = 4;
/// The most the loop thread keeps on its free lists, bytes.
pub const MAX_CACHED: usize = 64 << 20;

/// Counts of the calling thread's allocations while in loop mode.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct AllocStats {
    /// Allocations (and reallocations to another class) that went to the system allocator.
    pub system: u64,
    /// Allocations served from the thread's free lists.
    pub recycled: u64,
    /// Bytes on the free lists now.
    pub cached_bytes: u64,
}

struct Cache {
    on: bool,
    heads: [[*mut u8; N_CLASSES]; N_ALIGNS],
    cached: usize,
    system: u64,
    recycled: u64,
}

impl Cache {
    const fn new() -> Cache {
        Cache {
            on: false,
            heads: [[ptr::null_mut(); N_CLASSES]; N_ALIGNS],
            cached: 0,
            system: 0,
            recycled: 0,
        }
    }

    /// A block of class `(a, c)` off the free list, if there is one.
    fn pop(&mut self, a: usize, c: usize, size: usize) -> Option<*mut u8> {
        let head = self.heads[a][c];
        if head.is_null() {
            return None;
        }
        // SAFETY: every block on a list is at least MIN_CLASS bytes, owned by the list, and
        // holds the next block's address in its first bytes (written by `push`).
        let next = unsafe { head.cast::<*mut u8>().read_unaligned() };
        self.heads[a][c] = next;
        self.cached -= size;
        self.recycled += 1;
        Some(head)
    }

    /// Puts a block of class `(a, c)` on its free list; `false` when the cache is full.
    fn push(&mut self, a: usize, c: usize, size: usize, block: *mut u8) -> bool {
        if self.cached + size > MAX_CACHED {
            return false;
        }
        // SAFETY: the block is at least MIN_CLASS bytes and no longer used by its owner.
        unsafe { block.cast::<*mut u8>().write_unaligned(self.heads[a][c]) };
        self.heads[a][c] = block;
        self.cached += size;
        true
    }
}

thread_local! {
    static CACHE: UnsafeCell<Cache> = const { UnsafeCell::new(Cache::new()) };
}

/// Runs `f` on the calling thread's cache. `f` must not allocate.
fn with_cache<R>(f: impl FnOnce(&mut Cache) -> R) -> Option<R> {
    // SAFETY: the cache is the calling thread's own and `f` does not reenter the allocator, so
    // this is the only reference to it.
    CACHE.try_with(|c| f(unsafe { &mut *c.get() })).ok()
}

/// The class of a request: (alignment index, size index, block size); `None` for blocks that
/// are never cached (and never rounded).
fn class_of(layout: Layout) -> Option<(usize, usize, usize)> {
    let a = match layout.align() {
        0..=16 => 0,
        32 => 1,
        64 => 2,
        128 => 3,
        _ => return None,
    };
    let size = layout.size();
    if size <= MIN_CLASS {
        return Some((a, 0, MIN_CLASS));
    }
    if size > MAX_CLASS {
        return None;
    }
    // 2^(p-1) < size <= 2^p, p >= 5; four classes of 2^(p-3) bytes between the two.
    let p = (usize::BITS - (size - 1).leading_zeros()) as usize;
    let step = 1usize << (p - 3);
    let block = (size + step - 1) & !(step - 1);
    let quarter = (block - (1usize << (p - 1))) / step;
    Some((a, (p - 5) * 4 + quarter, block))
}

/// A block of class `(a, c)` from the calling thread's free list in loop mode; `None` when the
/// caller must ask the system (counted in loop mode).
fn recycled(a: usize, c: usize, size: usize) -> Option<*mut u8> {
    with_cache(|k| {
        if !k.on {
            return None;
        }
        let got = k.pop(a, c, size);
        if got.is_none() {
            k.system += 1;
        }
        got
    })
    .flatten()
}

/// The global allocator (see the module's documentation).
pub struct RtAlloc;

// SAFETY: every block handed out is either fresh from `System` with at least the requested
// size and alignment, or a block of the same class (same rounded size and alignment) that was
// freed; blocks are returned to `System` with the layout they were allocated with.
unsafe impl GlobalAlloc for RtAlloc {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let Some((a, c, size)) = class_of(layout) else {
            return System.alloc(layout);
        };
        match recycled(a, c, size) {
            Some(block) => block,
            None => System.alloc(Layout::from_size_align_unchecked(size, layout.align())),
        }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        let Some((a, c, size)) = class_of(layout) else {
            return System.alloc_zeroed(layout);
        };
        match recycled(a, c, size) {
            Some(block) => {
                ptr::write_bytes(block, 0, layout.size());
                block
            }
            None => System.alloc_zeroed(Layout::from_size_align_unchecked(size, layout.align())),
        }
    }

    unsafe fn dealloc(&self, block: *mut u8, layout: Layout) {
        let Some((a, c, size)) = class_of(layout) else {
            return System.dealloc(block, layout);
        };
        let kept = with_cache(|k| k.on && k.push(a, c, size, block)).unwrap_or(false);
        if !kept {
            System.dealloc(
                block,
                Layout::from_size_align_unchecked(size, layout.align()),
            );
        }
    }

    unsafe fn realloc(&self, block: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        let new_layout = Layout::from_size_align_unchecked(new_size, layout.align());
        let (old, new) = (class_of(layout), class_of(new_layout));
        match (old, new) {
            (Some((_, c0, _)), Some((_, c1, _))) if c0 == c1 => block,
            (Some((_, _, s0)), Some((_, _, s1))) if !with_cache(|k| k.on).unwrap_or(false) => {
                System.realloc(
                    block,
                    Layout::from_size_align_unchecked(s0, layout.align()),
                    s1,
                )
            }
            (None, None) => System.realloc(block, layout, new_size),
            _ => {
                let fresh = self.alloc(new_layout);
                if !fresh.is_null() {
                    ptr::copy_nonoverlapping(block, fresh, layout.size().min(new_size));
                    self.dealloc(block, layout);
                }
                fresh
            }
        }
    }
}

/// Loop mode of the calling thread; leaving it (dropping the guard) returns the thread's cached
/// blocks to the system allocator.
#[must_use = "loop mode ends when the guard is dropped"]
pub struct LoopThreadGuard {
    _not_send: std::marker::PhantomData<*mut u8>,
}

/// Puts the calling thread in loop mode: the blocks it frees are kept for its next allocations
/// of the same size class (only with [`RtAlloc`] installed as the global allocator).
pub fn enter_loop_thread() -> LoopThreadGuard {
    with_cache(|k| k.on = true);
    LoopThreadGuard {
        _not_send: std::marker::PhantomData,
    }
}

impl Drop for LoopThreadGuard {
    fn drop(&mut self) {
        // Collect the lists first: freeing with the cache still on would put them back.
        let heads = with_cache(|k| {
            k.on = false;
            k.cached = 0;
            std::mem::replace(&mut k.heads, [[ptr::null_mut(); N_CLASSES]; N_ALIGNS])
        });
        let Some(heads) = heads else { return };
        for (a, row) in heads.iter().enumerate() {
            for (c, &head) in row.iter().enumerate() {
                let size = class_size(c);
                let mut block = head;
                while !block.is_null() {
                    // SAFETY: as in `Cache::pop`; the block came from `System` with this class's
                    // size and alignment.
                    unsafe {
                        let next = block.cast::<*mut u8>().read_unaligned();
                        System.dealloc(block, Layout::from_size_align_unchecked(size, 16 << a));
                        block = next;
                    }
                }
            }
        }
    }
}

/// The block size of size index `c`.
fn class_size(c: usize) -> usize {
    if c == 0 {
        return MIN_CLASS;
    }
    let (p, quarter) = (5 + (c - 1) / 4, (c - 1) % 4 + 1);
    (1usize << (p - 1)) + quarter * (1usize << (p - 3))
}

/// The calling thread's counts since it entered loop mode (zeros without [`RtAlloc`]).
pub fn stats() -> AllocStats {
    with_cache(|k| AllocStats {
        system: k.system,
        recycled: k.recycled,
        cached_bytes: k.cached as u64,
    })
    .unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn classes_cover_every_size_with_at_most_a_quarter_more() {
        let mut last = 0;
        for size in 1..=(1 << 16) {
            let (a, c, block) = class_of(Layout::from_size_align(size, 8).unwrap()).unwrap();
            assert_eq!(a, 0);
            assert!(block >= size && block >= MIN_CLASS, "{size} -> {block}");
            assert!(
                size <= 16 || (block - size) * 4 < block,
                "{size} -> {block}"
            );
            assert_eq!(class_size(c), block, "size {size}");
            assert!(c == last || c == last + 1, "classes in order at {size}");
            last = c;
        }
        let (_, c, block) = class_of(Layout::from_size_align(MAX_CLASS, 64).unwrap()).unwrap();
        assert_eq!((c, block), (N_CLASSES - 1, MAX_CLASS));
        assert!(class_of(Layout::from_size_align(MAX_CLASS + 1, 8).unwrap()).is_none());
        assert!(class_of(Layout::from_size_align(64, 256).unwrap()).is_none());
        assert_eq!(
            class_of(Layout::from_size_align(100, 128).unwrap()),
            Some((3, 11, 112))
        );
    }

    /// The allocator called directly (the unit tests run on the default global allocator):
    /// blocks of every class keep their contents through reallocations, in and out of loop
    /// mode, and freed blocks are handed out again.
    #[test]
    fn blocks_keep_their_contents_and_are_recycled_in_loop_mode() {
        let a = RtAlloc;
        let layouts: Vec<Layout> = [1usize, 15, 16, 17, 100, 1000, 5000, 70_000, 5 << 20]
            .iter()
            .flat_map(|&s| {
                [8usize, 16, 64, 128, 512].map(|al| Layout::from_size_align(s, al).unwrap())
            })
            .collect();
        let fill = |p: *mut u8, n: usize, seed: u8| unsafe {
            for i in 0..n {
                *p.add(i) = seed.wrapping_add(i as u8);
            }
        };
        let check = |p: *const u8, n: usize, seed: u8| unsafe {
            (0..n).all(|i| *p.add(i) == seed.wrapping_add(i as u8))
        };
        for loop_mode in [false, true] {
            let guard = loop_mode.then(enter_loop_thread);
            for round in 0..3u8 {
                for (k, &l) in layouts.iter().enumerate() {
                    unsafe {
                        let p = a.alloc(l);
                        assert!(
                            !p.is_null() && (p as usize).is_multiple_of(l.align()),
                            "{l:?}"
                        );
                        fill(p, l.size(), round ^ k as u8);
                        let grown = a.realloc(p, l, l.size() * 3 + 1);
                        assert!(!grown.is_null() && (grown as usize).is_multiple_of(l.align()));
                        assert!(check(grown, l.size(), round ^ k as u8), "{l:?} grown");
                        let l3 = Layout::from_size_align(l.size() * 3 + 1, l.align()).unwrap();
                        let shrunk = a.realloc(grown, l3, l.size().div_ceil(2));
                        assert!(check(shrunk, l.size().div_ceil(2), round ^ k as u8));
                        let l2 = Layout::from_size_align(l.size().div_ceil(2), l.align()).unwrap();
                        a.dealloc(shrunk, l2);
                        let z = a.alloc_zeroed(l);
                        assert!((0..l.size()).all(|i| *z.add(i) == 0), "{l:?} zeroed");
                        a.dealloc(z, l);
                    }
                }
            }
            let s = stats();
            if loop_mode {
                assert!(s.recycled > 0 && s.cached_bytes > 0, "{s:?}");
                let before = s.system;
                // The same sequence again needs nothing new from the system.
                for &l in layouts.iter().filter(|l| class_of(**l).is_some()) {
                    unsafe {
                        let p = a.alloc(l);
                        fill(p, l.size(), 7);
                        assert!(check(p, l.size(), 7));
                        a.dealloc(p, l);
                    }
                }
                assert_eq!(stats().system, before);
            } else {
                assert_eq!(s, AllocStats::default());
            }
            drop(guard);
            assert_eq!(stats().cached_bytes, 0);
        }
    }

    /// A block freed on the loop thread that another thread allocated (and the other way
    /// round) is a valid block of its class.
    #[test]
    fn blocks_cross_threads_either_way() {
        let a = RtAlloc;
        let l = Layout::from_size_align(300, 16).unwrap();
        let foreign = std::thread::spawn(move || unsafe { RtAlloc.alloc(l) as usize })
            .join()
            .unwrap() as *mut u8;
        let guard = enter_loop_thread();
        unsafe {
            a.dealloc(foreign, l);
            let again = a.alloc(Layout::from_size_align(310, 16).unwrap());
            assert_eq!(
                again, foreign,
                "the freed block serves a request of its class"
            );
            ptr::write_bytes(again, 1, 310);
            let addr = again as usize;
            std::thread::spawn(move || {
                RtAlloc.dealloc(addr as *mut u8, Layout::from_size_align(310, 16).unwrap())
            })
            .join()
            .unwrap();
        }
        drop(guard);
    }
}
