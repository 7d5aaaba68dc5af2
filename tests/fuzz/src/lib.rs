//! Shared parts of the fuzz targets: a global allocator that bounds what one
//! input may make the code under test allocate, and the archive wrapper of
//! the `pickle` target.
//!
//! The allocator counts the bytes live on Rust's heap. [`Budget::check`]
//! runs a closure with a ceiling of live bytes above those already live: an
//! allocation that would cross it fails, which aborts the process with
//! "memory allocation of N bytes failed" — a crash for libFuzzer, with the
//! input that caused it. The largest amount reached is checked again after
//! the closure. libFuzzer's own allocations (C++) do not pass through here.

use std::alloc::{GlobalAlloc, Layout, System};
use std::io::{Cursor, Write};
use std::sync::atomic::{AtomicUsize, Ordering};

struct Counting;

static LIVE: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);
/// Live bytes at which allocations fail; `usize::MAX` outside a check.
static CEILING: AtomicUsize = AtomicUsize::new(usize::MAX);

// SAFETY: every call is forwarded to the system allocator unchanged; the
// counters only decide whether to forward an allocation at all.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if !reserve(layout.size()) {
            return std::ptr::null_mut();
        }
        // SAFETY: the caller's layout, as GlobalAlloc requires.
        let p = unsafe { System.alloc(layout) };
        if p.is_null() {
            LIVE.fetch_sub(layout.size(), Ordering::Relaxed);
        }
        p
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        if !reserve(layout.size()) {
            return std::ptr::null_mut();
        }
        // SAFETY: as in `alloc`.
        let p = unsafe { System.alloc_zeroed(layout) };
        if p.is_null() {
            LIVE.fetch_sub(layout.size(), Ordering::Relaxed);
        }
        p
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: `ptr` came from this allocator with this layout.
        unsafe { System.dealloc(ptr, layout) };
        LIVE.fetch_sub(layout.size(), Ordering::Relaxed);
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        let old = layout.size();
        if new_size > old && !reserve(new_size - old) {
            return std::ptr::null_mut();
        }
        // SAFETY: the caller's pointer, layout and size, as GlobalAlloc requires.
        let p = unsafe { System.realloc(ptr, layout, new_size) };
        if p.is_null() {
            if new_size > old {
                LIVE.fetch_sub(new_size - old, Ordering::Relaxed);
            }
        } else if new_size < old {
            LIVE.fetch_sub(old - new_size, Ordering::Relaxed);
        }
        p
    }
}

/// Counts `n` more live bytes unless that crosses the ceiling.
fn reserve(n: usize) -> bool {
    let live = LIVE.fetch_add(n, Ordering::Relaxed).saturating_add(n);
    if live > CEILING.load(Ordering::Relaxed) {
        LIVE.fetch_sub(n, Ordering::Relaxed);
        // Disarm, so that reporting the failure (the message, a backtrace)
        // can allocate.
        CEILING.store(usize::MAX, Ordering::Relaxed);
        return false;
    }
    PEAK.fetch_max(live, Ordering::Relaxed);
    true
}

#[global_allocator]
static GLOBAL: Counting = Counting;

/// How much one input may make the code under test allocate: `per_byte`
/// bytes per input byte plus `fixed`.
#[derive(Clone, Copy, Debug)]
pub struct Budget {
    pub per_byte: usize,
    pub fixed: usize,
}

impl Budget {
    /// The bound for an input of `len` bytes.
    pub fn bytes(self, len: usize) -> usize {
        len.saturating_mul(self.per_byte).saturating_add(self.fixed)
    }

    /// Runs `f` with at most [`Budget::bytes`]`(len)` more bytes live at any
    /// moment than before it; panics (a finding) if the peak went over.
    /// Single-threaded targets only: other threads' allocations would count.
    pub fn check<R>(self, len: usize, f: impl FnOnce() -> R) -> R {
        let bound = self.bytes(len);
        let before = LIVE.load(Ordering::Relaxed);
        PEAK.store(before, Ordering::Relaxed);
        CEILING.store(before.saturating_add(bound), Ordering::Relaxed);
        let out = f();
        CEILING.store(usize::MAX, Ordering::Relaxed);
        let peak = PEAK.load(Ordering::Relaxed) - before;
        assert!(
            peak <= bound,
            "allocated {peak} bytes at once for a {len}-byte input (bound {bound})"
        );
        out
    }
}

/// `pickle` as the `data.pkl` of a `torch.save`-like archive (stored
/// entries, folder `archive`), with float32 storages `0`, `1` and `2` of 16
/// elements, a float16 storage `3` of 16 elements and a float64 storage `4`
/// of 2 elements.
pub fn archive_around(pickle: &[u8]) -> Vec<u8> {
    let mut entries: Vec<(String, Vec<u8>)> = vec![
        ("archive/data.pkl".into(), pickle.to_vec()),
        ("archive/byteorder".into(), b"little".to_vec()),
    ];
    for key in 0..3 {
        let data = (0..16).flat_map(|i| (i as f32).to_le_bytes()).collect();
        entries.push((format!("archive/data/{key}"), data));
    }
    entries.push(("archive/data/3".into(), vec![0x00, 0x3c].repeat(16)));
    entries.push(("archive/data/4".into(), 0.5f64.to_le_bytes().repeat(2)));
    zip(&entries)
}

/// A zip of stored entries.
pub fn zip(entries: &[(String, Vec<u8>)]) -> Vec<u8> {
    use zip::write::SimpleFileOptions;
    let mut w = zip::ZipWriter::new(Cursor::new(Vec::new()));
    let opts = SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    for (name, data) in entries {
        // Writing to memory with valid names cannot fail; a failure would be
        // a bug of this harness, so a panic (a crash report) is right.
        w.start_file(name.as_str(), opts).expect("zip entry");
        w.write_all(data).expect("zip data");
    }
    w.finish().expect("zip directory").into_inner()
}

/// The checkpoint targets (`pth`, `safetensors`; one loader, which tells
/// the format by content, and two corpora): an error or a consistent tensor
/// map, never a panic, and never more live heap than 8 bytes per input
/// byte plus 1 MiB.
pub fn fuzz_checkpoint(data: &[u8]) {
    const BUDGET: Budget = Budget {
        per_byte: 8,
        fixed: 1 << 20,
    };
    let loaded = BUDGET.check(data.len(), || {
        s2m2_core::checkpoint::load_tensors_from_bytes(data)
    });
    if let Ok(map) = loaded {
        check_tensors(&map);
    }
}

/// Every loaded tensor holds as many values as its shape says.
pub fn check_tensors(map: &s2m2_core::checkpoint::TensorMap) {
    for (name, t) in map {
        let numel: Option<usize> = t.shape.iter().try_fold(1usize, |n, &d| n.checked_mul(d));
        assert_eq!(
            numel,
            Some(t.data.len()),
            "tensor {name}: shape {:?} but {} values",
            t.shape,
            t.data.len()
        );
    }
}
