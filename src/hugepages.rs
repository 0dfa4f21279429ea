//! The process allocator: the system's, with every large block advised to transparent huge pages.
//!
//! A forward pass makes hundreds of fresh buffers of tens of MB (a block's MLP activation is 50 MB at 12 views).
//! The system allocator maps each one anew, and the first write to each 4 KiB page faults into the kernel: on the
//! VMs measured that cost ~1.7 µs a page, more than the op that wrote it (a 50 MB copy took 51 ms, 10 ms with huge
//! pages). Advised blocks fault once per 2 MiB instead. Linux only (elsewhere this is the system allocator), and
//! only where THP is in `madvise` or `always` mode; the binary installs it as its `#[global_allocator]`.

use std::alloc::{GlobalAlloc, Layout, System};

/// Blocks from this size on are advised (smaller ones rarely cover a whole aligned huge page).
const ADVISE_FROM: usize = 4 << 20;
const HUGE_PAGE: usize = 2 << 20;

pub struct HugePageAlloc;

// SAFETY: every call is forwarded to `System` with the same arguments; the advice only changes how the kernel
// backs the pages of a block the caller owns.
unsafe impl GlobalAlloc for HugePageAlloc {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        advise(System.alloc(layout), layout.size())
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        advise(System.alloc_zeroed(layout), layout.size())
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        System.dealloc(ptr, layout)
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        advise(System.realloc(ptr, layout, new_size), new_size)
    }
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

    #[test]
    fn large_blocks_are_backed_by_huge_pages() {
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
