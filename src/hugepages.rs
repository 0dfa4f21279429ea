//! The process allocator: the system's, with every large block advised to transparent huge pages, and the
//! large blocks a forward pass frees kept for the next buffer of the same size.
//!
//! A forward pass makes hundreds of fresh buffers of tens of MB (a block's MLP activation is 50 MB at 12 views).
//! The system allocator maps each one anew, and the first write to each 4 KiB page faults into the kernel: on the
//! VMs measured that cost ~1.7 µs a page, more than the op that wrote it (a 50 MB copy took 51 ms, 10 ms with huge
//! pages). Advised blocks fault once per 2 MiB instead. Even so, the kernel zeroes every fresh huge page, and
//! the DPT heads' maps (100 MB a tensor at 6 views) are allocated and freed conv after conv: that zeroing was a
//! fifth of the head's time. So freed blocks of [`CACHE_FROM`] or more stay mapped, up to [`CACHE_BYTES`] in
//! all, and a large allocation takes kept pages back: the most recent block of its rounded size, else the start of
//! a larger one, else the kept blocks moved into its fresh mapping (`FreeBlocks::obtain`).
//! Linux only (elsewhere this is the system allocator), and the advice only where THP is in `madvise` or `always`
//! mode; the binary installs it as its `#[global_allocator]`.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::Mutex;

/// Blocks from this size on are advised (smaller ones rarely cover a whole aligned huge page).
const ADVISE_FROM: usize = 4 << 20;
const HUGE_PAGE: usize = 2 << 20;

/// Blocks from this size on are rounded up to whole huge pages and recycled.
const CACHE_FROM: usize = 4 << 20;
/// The most freed bytes kept mapped: bounds what stays resident after a peak (the cache never raises the peak
/// itself). A training step's maps swing by gigabytes between a piece's recompute and its backward, and fresh
/// pages are dear on the VMs measured (in a profile, a 2-view step's 2.3 GiB of them took 7.4 s of CPU in page
/// faults), so it is large.
const CACHE_BYTES: usize = 4 << 30;
/// The most freed blocks kept.
const CACHE_SLOTS: usize = 256;
/// Alignment of every recycled block, so that any request up to it can take any block of its size.
const CACHE_ALIGN: usize = 4096;

pub struct HugePageAlloc;

/// Freed large blocks, oldest first: (address, rounded size). A fixed array: the allocator cannot allocate.
struct FreeBlocks {
    blocks: [(usize, usize); CACHE_SLOTS],
    len: usize,
    bytes: usize,
}

static FREE_BLOCKS: Mutex<FreeBlocks> = Mutex::new(FreeBlocks { blocks: [(0, 0); CACHE_SLOTS], len: 0, bytes: 0 });

/// The rounded size and layout a recycled request is served with, or `None` for one the system serves as asked.
fn recycled_layout(layout: Layout) -> Option<Layout> {
    (cfg!(target_os = "linux") && layout.size() >= CACHE_FROM && layout.align() <= CACHE_ALIGN)
        .then(|| Layout::from_size_align(layout.size().next_multiple_of(HUGE_PAGE), CACHE_ALIGN).ok())
        .flatten()
}

impl FreeBlocks {
    fn lock() -> std::sync::MutexGuard<'static, FreeBlocks> {
        // a panic elsewhere while holding it leaves the list consistent (every update is one assignment group)
        FREE_BLOCKS.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
    }

    /// A block of `size` (rounded) bytes and how many bytes at its start are recycled pages (already backed; the
    /// rest is fresh and reads zero), or a null pointer if the system has no memory. In order of preference:
    /// - the most recent kept block of exactly `size`;
    /// - the start of the smallest larger one (its tail stays kept: the cut is at a huge-page boundary);
    /// - a fresh mapping into which the kept blocks, largest first, are moved until it is covered (`mremap` moves
    ///   the page tables, not the data; the last one may be cut), so fresh pages are faulted in only for what the
    ///   whole cache cannot cover: the cache never raises the peak.
    ///
    /// Layers allocate a spread of sizes (a backward frees a map of one size and allocates the next of another):
    /// with exact matches alone a 2-view training step mapped 14.9 GiB of fresh, kernel-zeroed pages, 2.2 GiB now.
    fn obtain(&mut self, size: usize) -> (*mut u8, usize) {
        if let Some(at) = (0..self.len).rev().find(|&i| self.blocks[i].1 == size) {
            return (self.remove(at).0 as *mut u8, size);
        }
        if let Some(at) = (0..self.len).filter(|&i| self.blocks[i].1 > size).min_by_key(|&i| self.blocks[i].1) {
            let (ptr, kept) = self.remove(at);
            // SAFETY: the tail of a kept block (no owner), from a huge-page multiple on
            unsafe { self.keep((ptr + size) as *mut u8, kept - size) };
            return (ptr as *mut u8, size);
        }
        let fresh = advise(map(size), size);
        let mut filled = 0;
        while !fresh.is_null() && filled < size && self.len > 0 {
            let at = (0..self.len).max_by_key(|&i| self.blocks[i].1).expect("a kept block");
            let (ptr, kept) = self.remove(at);
            let take = kept.min(size - filled);
            // SAFETY: the first `take` bytes of a kept block (no owner) go to the uncovered part of `fresh`
            if !unsafe { move_pages(ptr as *mut u8, take, fresh.add(filled)) } {
                // SAFETY: it stayed where it was, still kept
                unsafe { self.keep(ptr as *mut u8, kept) };
                break;
            }
            if take < kept {
                // SAFETY: the rest of that block, from a huge-page multiple on
                unsafe { self.keep((ptr + take) as *mut u8, kept - take) };
            }
            filled += take;
        }
        (fresh, filled)
    }

    /// Hands the oldest kept block back to the system.
    fn release_oldest(&mut self) {
        let (old, old_size) = self.remove(0);
        // SAFETY: every kept block satisfies `keep`'s contract and has no owner
        unsafe { unmap(old as *mut u8, old_size) };
    }

    /// Hands every kept block back to the system.
    #[cfg(test)]
    fn clear(&mut self) {
        while self.len > 0 {
            self.release_oldest();
        }
    }

    fn remove(&mut self, at: usize) -> (usize, usize) {
        let block = self.blocks[at];
        self.blocks.copy_within(at + 1..self.len, at);
        self.len -= 1;
        self.bytes -= block.1;
        block
    }

    /// Keeps `(ptr, size)`, handing the oldest blocks back to the system while the list is over its bounds.
    ///
    /// # Safety
    /// `ptr .. ptr + size` is mapped memory the allocator mapped (a block from `map`, or a huge-page-aligned part of
    /// one), and no longer used by anyone.
    unsafe fn keep(&mut self, ptr: *mut u8, size: usize) {
        if size > CACHE_BYTES {
            // SAFETY: as the caller promises
            unsafe { unmap(ptr, size) };
            return;
        }
        while self.len == CACHE_SLOTS || self.bytes + size > CACHE_BYTES {
            self.release_oldest();
        }
        self.blocks[self.len] = (ptr as usize, size);
        self.len += 1;
        self.bytes += size;
    }
}

// SAFETY: requests below CACHE_FROM are forwarded to `System` unchanged; larger ones are served by page-aligned
// mappings of at least the request's size, each handed to one owner at a time (the list is behind a lock), and
// returned to the list or unmapped with the size they were mapped with. The
// advice only changes how the kernel backs the pages of a block the caller owns.
unsafe impl GlobalAlloc for HugePageAlloc {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let Some(rounded) = recycled_layout(layout) else {
            return advise(System.alloc(layout), layout.size());
        };
        FreeBlocks::lock().obtain(rounded.size()).0
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        let Some(rounded) = recycled_layout(layout) else {
            return advise(System.alloc_zeroed(layout), layout.size());
        };
        let (ptr, recycled) = FreeBlocks::lock().obtain(rounded.size());
        if !ptr.is_null() {
            // SAFETY: the first `recycled` bytes of the block are mapped and ours; the rest is fresh zero pages
            unsafe { std::ptr::write_bytes(ptr, 0, recycled.min(layout.size())) };
        }
        ptr
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        match recycled_layout(layout) {
            // SAFETY: a block of this size class was allocated with `rounded` (alloc / alloc_zeroed / realloc)
            Some(rounded) => unsafe { FreeBlocks::lock().keep(ptr, rounded.size()) },
            None => System.dealloc(ptr, layout),
        }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        // SAFETY: the caller guarantees new_size is a valid size for layout's alignment
        let new_layout = unsafe { Layout::from_size_align_unchecked(new_size, layout.align()) };
        if recycled_layout(layout).is_none() && recycled_layout(new_layout).is_none() {
            return advise(System.realloc(ptr, layout, new_size), new_size);
        }
        // either side is a recycled size class: move the contents between blocks of the right classes
        // SAFETY: the new block is at least new_size bytes; the old one is valid for layout.size() bytes
        unsafe {
            let new = self.alloc(new_layout);
            if !new.is_null() {
                std::ptr::copy_nonoverlapping(ptr, new, layout.size().min(new_size));
                self.dealloc(ptr, layout);
            }
            new
        }
    }
}

/// A fresh private anonymous mapping of `size` bytes (page-aligned, zero), or null. Recycled blocks bypass the
/// system allocator: what the list releases goes back to the kernel at once, instead of staying in malloc's free
/// bins (with those, the 6-view training step peaked 1.5 GiB higher).
fn map(size: usize) -> *mut u8 {
    #[cfg(target_os = "linux")]
    {
        // map a huge page more and trim both ends, so that the block starts on a huge-page boundary and every one
        // of its pages can be a huge page
        let len = size + HUGE_PAGE;
        // SAFETY: a new anonymous mapping aliases nothing
        let raw = unsafe {
            libc::mmap(std::ptr::null_mut(), len, libc::PROT_READ | libc::PROT_WRITE, libc::MAP_PRIVATE | libc::MAP_ANONYMOUS, -1, 0)
        };
        if raw == libc::MAP_FAILED {
            return std::ptr::null_mut();
        }
        let (raw, start) = (raw as usize, (raw as usize).next_multiple_of(HUGE_PAGE));
        // SAFETY: both pieces lie inside the mapping just made and outside the block handed out
        unsafe {
            if start > raw {
                libc::munmap(raw as *mut libc::c_void, start - raw);
            }
            if raw + len > start + size {
                libc::munmap((start + size) as *mut libc::c_void, raw + len - start - size);
            }
        }
        start as *mut u8
    }
    #[cfg(not(target_os = "linux"))]
    {
        // unreachable: `recycled_layout` recycles nothing off Linux
        let _ = size;
        std::ptr::null_mut()
    }
}

/// Moves the `size` bytes of mapped pages at `from` to `to` (replacing what is mapped there); false if the system
/// refused (a range over several mappings, say), and then nothing moved.
unsafe fn move_pages(from: *mut u8, size: usize, to: *mut u8) -> bool {
    #[cfg(target_os = "linux")]
    {
        // SAFETY: both ranges are whole mappings (or their start) owned by the allocator
        let moved = unsafe {
            libc::mremap(from as *mut libc::c_void, size, size, libc::MREMAP_MAYMOVE | libc::MREMAP_FIXED, to as *mut libc::c_void)
        };
        moved == to as *mut libc::c_void
    }
    #[cfg(not(target_os = "linux"))]
    {
        let _ = (from, size, to);
        false
    }
}

/// Hands a block from [`map`] back to the kernel.
///
/// # Safety
/// `ptr` came from `map(size)` and nobody uses it any more.
unsafe fn unmap(ptr: *mut u8, size: usize) {
    #[cfg(target_os = "linux")]
    // SAFETY: as the caller promises; failure (impossible for a whole mapping) would only leak it
    unsafe {
        libc::munmap(ptr as *mut libc::c_void, size);
    }
    #[cfg(not(target_os = "linux"))]
    let _ = (ptr, size);
}

/// Asks the kernel to back the whole huge pages inside `[ptr, ptr + size)` with huge pages; returns `ptr`.
fn advise(ptr: *mut u8, size: usize) -> *mut u8 {
    #[cfg(target_os = "linux")]
    if !ptr.is_null() && size >= ADVISE_FROM {
        let start = (ptr as usize).next_multiple_of(HUGE_PAGE);
        let end = (ptr as usize + size) / HUGE_PAGE * HUGE_PAGE;
        if end > start {
            // SAFETY: the range lies inside a block just handed to the caller; MADV_HUGEPAGE changes no contents.
            // Failure (THP compiled out) only leaves the normal pages.
            unsafe { libc::madvise(start as *mut libc::c_void, end - start, libc::MADV_HUGEPAGE) };
        }
    }
    let _ = size;
    ptr
}

#[cfg(all(test, target_os = "linux"))]
mod tests {
    use super::*;

    /// Kernel's huge-page backing (kB) of the mapping that contains `addr`, from /proc/self/smaps.
    fn anon_huge_kb(addr: usize) -> Option<usize> {
        let smaps = std::fs::read_to_string("/proc/self/smaps").ok()?;
        let mut inside = false;
        for line in smaps.lines() {
            if let Some((range, _)) = line.split_once(' ').filter(|(r, _)| r.contains('-') && !r.ends_with(':')) {
                let (a, b) = range.split_once('-')?;
                let (a, b) = (usize::from_str_radix(a, 16).ok()?, usize::from_str_radix(b, 16).ok()?);
                inside = (a..b).contains(&addr);
            } else if inside && line.starts_with("AnonHugePages:") {
                return line.split_whitespace().nth(1)?.parse().ok();
            }
        }
        None
    }

    /// The free list is one per process: the tests that go through it take turns.
    static SERIAL: Mutex<()> = Mutex::new(());

    #[test]
    fn freed_large_blocks_come_back_zeroed_when_asked_and_misses_release_them() {
        let _turn = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
        let size = 10 << 20;
        let layout = Layout::from_size_align(size, 64).unwrap();
        // SAFETY: plain allocations, each used within its size and freed with its layout
        unsafe {
            FreeBlocks::lock().clear();
            let p = HugePageAlloc.alloc(layout);
            assert!(!p.is_null());
            std::ptr::write_bytes(p, 7, size);
            HugePageAlloc.dealloc(p, layout);
            assert_eq!(FreeBlocks::lock().bytes, size, "the freed block is kept");
            let q = HugePageAlloc.alloc(layout);
            assert_eq!(q, p, "an allocation of the same rounded size takes the freed block back");
            assert_eq!(*q.add(size - 1), 7, "alloc leaves the recycled contents (the caller writes them)");
            HugePageAlloc.dealloc(q, layout);
            let z = HugePageAlloc.alloc_zeroed(Layout::from_size_align(size - 4096, 4096).unwrap());
            assert_eq!(z, p, "the same rounded size at a larger alignment is served by the same block");
            assert!((0..size - 4096).step_by(4093).all(|i| *z.add(i) == 0), "alloc_zeroed zeroes a recycled block");
            HugePageAlloc.dealloc(z, Layout::from_size_align(size - 4096, 4096).unwrap());
            // a larger request takes the kept block's pages along: nothing stays kept beside its fresh mapping
            let bigger = Layout::from_size_align(size + (4 << 20), 64).unwrap();
            let b = HugePageAlloc.alloc(bigger);
            assert!(!b.is_null());
            assert_eq!(FreeBlocks::lock().bytes, 0, "a miss released the cached block");
            // growing and shrinking across the size classes keeps the contents
            let small = Layout::from_size_align(1 << 20, 64).unwrap();
            let s = HugePageAlloc.alloc(small);
            for i in 0..(1 << 20) {
                *s.add(i) = (i % 251) as u8;
            }
            let grown = HugePageAlloc.realloc(s, small, size);
            assert!((0..1 << 20).all(|i| *grown.add(i) == (i % 251) as u8), "realloc into a recycled class");
            let shrunk = HugePageAlloc.realloc(grown, layout, 1 << 19);
            assert!((0..1 << 19).all(|i| *shrunk.add(i) == (i % 251) as u8), "realloc out of a recycled class");
            HugePageAlloc.dealloc(shrunk, Layout::from_size_align(1 << 19, 64).unwrap());
            HugePageAlloc.dealloc(b, bigger);
            // the list stays within its byte bound (blocks never touched: only address space)
            let huge = Layout::from_size_align(400 << 20, 64).unwrap();
            let blocks: Vec<*mut u8> = (0..4).map(|_| HugePageAlloc.alloc(huge)).collect();
            for &blk in &blocks {
                HugePageAlloc.dealloc(blk, huge);
                assert!(FreeBlocks::lock().bytes <= CACHE_BYTES);
            }
            let over = Layout::from_size_align(CACHE_BYTES + (2 << 20), 64).unwrap();
            let o = HugePageAlloc.alloc(over);
            HugePageAlloc.dealloc(o, over);
            assert!(FreeBlocks::lock().bytes <= CACHE_BYTES, "a block over the bound goes straight back");
        }
    }

    /// A request no kept block fits exactly takes the start of the smallest larger one (its tail stays kept), else
    /// gathers the kept blocks into its fresh mapping, largest first: recycled pages keep their contents, the rest
    /// reads zero, and nothing that was handed out stays kept.
    #[test]
    fn other_sizes_reuse_kept_pages_by_cutting_or_moving_them() {
        let _turn = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
        let (small, large) = (Layout::from_size_align(6 << 20, 64).unwrap(), Layout::from_size_align(10 << 20, 64).unwrap());
        // SAFETY: plain allocations, each used within its size and freed with its layout
        unsafe {
            FreeBlocks::lock().clear();
            let a = HugePageAlloc.alloc(large);
            std::ptr::write_bytes(a, 7, large.size());
            HugePageAlloc.dealloc(a, large);
            let cut = HugePageAlloc.alloc(small);
            assert_eq!(cut, a, "the larger kept block serves the smaller request");
            assert!((0..small.size()).step_by(4093).all(|i| *cut.add(i) == 7), "its pages are the kept ones");
            assert_eq!(FreeBlocks::lock().bytes, large.size() - small.size(), "its tail stays kept");
            std::ptr::write_bytes(cut, 9, small.size());
            HugePageAlloc.dealloc(cut, small);
            let gathered = HugePageAlloc.alloc(large);
            assert!(!gathered.is_null());
            assert!((0..small.size()).step_by(4093).all(|i| *gathered.add(i) == 9), "the largest kept block comes first");
            assert!((small.size()..large.size()).step_by(4093).all(|i| *gathered.add(i) == 7), "then the kept tail");
            assert_eq!(FreeBlocks::lock().bytes, 0);
            std::ptr::write_bytes(gathered, 5, large.size());
            HugePageAlloc.dealloc(gathered, large);
            let larger = Layout::from_size_align(14 << 20, 64).unwrap();
            let grown = HugePageAlloc.alloc(larger);
            assert!((0..large.size()).step_by(4093).all(|i| *grown.add(i) == 5), "the kept pages moved to the start");
            assert!((large.size()..larger.size()).step_by(4093).all(|i| *grown.add(i) == 0), "the rest is fresh");
            assert_eq!(FreeBlocks::lock().bytes, 0);
            std::ptr::write_bytes(grown, 3, larger.size());
            HugePageAlloc.dealloc(grown, larger);
            let zeroed = HugePageAlloc.alloc_zeroed(small);
            assert!((0..small.size()).step_by(4093).all(|i| *zeroed.add(i) == 0), "alloc_zeroed zeroes a cut block");
            HugePageAlloc.dealloc(zeroed, small);
            let zeroed = HugePageAlloc.alloc_zeroed(larger);
            assert!((0..larger.size()).step_by(4093).all(|i| *zeroed.add(i) == 0), "alloc_zeroed zeroes gathered pages");
            HugePageAlloc.dealloc(zeroed, larger);
        }
    }

    #[test]
    fn large_blocks_are_backed_by_huge_pages() {
        let _turn = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
        let mode = std::fs::read_to_string("/sys/kernel/mm/transparent_hugepage/enabled").unwrap_or_default();
        if mode.contains("[never]") || mode.is_empty() {
            eprintln!("transparent huge pages are off on this machine ({mode:?}): nothing to check");
            return;
        }
        let size = 32 << 20;
        let layout = Layout::from_size_align(size, 64).unwrap();
        // SAFETY: plain allocation, written in full, freed with its layout
        unsafe {
            let p = HugePageAlloc.alloc(layout);
            assert!(!p.is_null());
            std::ptr::write_bytes(p, 1, size);
            let huge = anon_huge_kb(p as usize + size / 2).expect("the block's mapping is in /proc/self/smaps");
            // the block holds at least 14 whole aligned huge pages; allow the kernel to miss a few
            assert!(huge >= 8 * 2048, "only {huge} kB of the 32 MiB block on huge pages (THP mode {mode:?})");
            assert_eq!(*p.add(size - 1), 1);
            HugePageAlloc.dealloc(p, layout);
        }
    }
}
