//! A checkpoint must never make the loader allocate what it merely declares:
//! archives and safetensors files that declare huge storages, shapes,
//! headers or entry counts are refused with an error while the heap grows
//! by no more than the file's own size plus a small fixed amount, measured
//! by a counting global allocator (this test binary's own).
//!
//! Every test takes one lock first, so only one test allocates at a time
//! and the counter sees the loader's allocations alone.

#![allow(clippy::unwrap_used)] // a failed unwrap is a failed test

use std::alloc::{GlobalAlloc, Layout, System};
use std::io::{Cursor, Write};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Mutex, MutexGuard};

use s2m2_core::checkpoint::{CheckpointError, TensorMap, load_tensors_from_bytes};
use zip::write::SimpleFileOptions;
use zip::{CompressionMethod, ZipWriter};

struct Counting;

static LIVE: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);

fn grew(n: usize) {
    let live = LIVE.fetch_add(n, Ordering::Relaxed) + n;
    PEAK.fetch_max(live, Ordering::Relaxed);
}

// SAFETY: forwards every call to the system allocator unchanged.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        grew(layout.size());
        // SAFETY: the caller's layout.
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        grew(layout.size());
        // SAFETY: the caller's layout.
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        LIVE.fetch_sub(layout.size(), Ordering::Relaxed);
        // SAFETY: allocated here with this layout.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if new_size >= layout.size() {
            grew(new_size - layout.size());
        } else {
            LIVE.fetch_sub(layout.size() - new_size, Ordering::Relaxed);
        }
        // SAFETY: the caller's pointer, layout and size.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

static ONE_AT_A_TIME: Mutex<()> = Mutex::new(());

/// Taken first by every test: while one test measures, no other allocates.
fn one_at_a_time() -> MutexGuard<'static, ()> {
    ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner())
}

/// Loads `bytes`, returning the result and the most heap it held at once
/// beyond what was live before.
fn load_measured(bytes: &[u8]) -> (Result<TensorMap, CheckpointError>, usize) {
    let before = LIVE.load(Ordering::Relaxed);
    PEAK.store(before, Ordering::Relaxed);
    let out = load_tensors_from_bytes(bytes);
    (out, PEAK.load(Ordering::Relaxed) - before)
}

/// What a refused file may cost beyond its own size.
const SLACK: usize = 256 << 10;

/// Loads `bytes`, which must be refused, within its size plus [`SLACK`].
#[track_caller]
fn refused_within_bound(bytes: &[u8]) -> CheckpointError {
    let (out, peak) = load_measured(bytes);
    let bound = bytes.len() + SLACK;
    assert!(
        peak <= bound,
        "loading a {}-byte file held {peak} bytes at once (bound {bound})",
        bytes.len()
    );
    match out {
        Ok(map) => panic!("loaded {} tensors", map.len()),
        Err(e) => e,
    }
}

// --- builders -------------------------------------------------------------

fn zip(entries: &[(&str, &[u8])]) -> Vec<u8> {
    let mut w = ZipWriter::new(Cursor::new(Vec::new()));
    let opts = SimpleFileOptions::default().compression_method(CompressionMethod::Stored);
    for (name, data) in entries {
        w.start_file(*name, opts).unwrap();
        w.write_all(data).unwrap();
    }
    w.finish().unwrap().into_inner()
}

fn str_op(p: &mut Vec<u8>, s: &str) {
    p.push(b'X');
    p.extend((s.len() as u32).to_le_bytes());
    p.extend(s.as_bytes());
}

/// LONG1 with 8 bytes: any i64.
fn int_op(p: &mut Vec<u8>, v: i64) {
    p.extend([0x8a, 8]);
    p.extend(v.to_le_bytes());
}

fn ints_op(p: &mut Vec<u8>, vs: &[i64]) {
    p.push(b'(');
    for &v in vs {
        int_op(p, v);
    }
    p.push(b't');
}

/// `{"state_dict": OrderedDict(name_i → tensor_i)}`; each tensor
/// `(name, storage key, storage numel, size, stride)` is float32.
fn pickle(tensors: &[(String, &str, i64, Vec<i64>, Vec<i64>)]) -> Vec<u8> {
    let mut p = vec![0x80, 2, b'}'];
    str_op(&mut p, "state_dict");
    p.extend(b"ccollections\nOrderedDict\n)R(");
    for (name, key, numel, size, stride) in tensors {
        str_op(&mut p, name);
        p.extend(b"ctorch._utils\n_rebuild_tensor_v2\n((");
        str_op(&mut p, "storage");
        p.extend(b"ctorch\nFloatStorage\n");
        str_op(&mut p, key);
        str_op(&mut p, "cpu");
        int_op(&mut p, *numel);
        p.extend(b"tQ");
        int_op(&mut p, 0);
        ints_op(&mut p, size);
        ints_op(&mut p, stride);
        p.extend(b"\x89ccollections\nOrderedDict\n)RtR");
    }
    p.extend(b"us.");
    p
}

fn pth(pkl: &[u8], storages: &[(&str, &[u8])]) -> Vec<u8> {
    let names: Vec<String> = storages
        .iter()
        .map(|(k, _)| format!("archive/data/{k}"))
        .collect();
    let mut entries: Vec<(&str, &[u8])> =
        vec![("archive/data.pkl", pkl), ("archive/byteorder", b"little")];
    entries.extend(
        names
            .iter()
            .map(String::as_str)
            .zip(storages.iter().map(|s| s.1)),
    );
    zip(&entries)
}

fn tensor(
    name: &str,
    key: &'static str,
    numel: i64,
    size: &[i64],
) -> (String, &'static str, i64, Vec<i64>, Vec<i64>) {
    let mut stride = vec![1i64; size.len()];
    for d in (0..size.len().saturating_sub(1)).rev() {
        stride[d] = stride[d + 1].saturating_mul(size[d + 1]);
    }
    (name.to_owned(), key, numel, size.to_vec(), stride)
}

fn safetensors(header: &str, data: &[u8]) -> Vec<u8> {
    let mut out = (header.len() as u64).to_le_bytes().to_vec();
    out.extend(header.as_bytes());
    out.extend(data);
    out
}

// --- the counter itself ---------------------------------------------------

/// The measurement can fail: loading 1 Mi float32 values does hold at
/// least their 4 MiB.
#[test]
fn the_counter_sees_what_a_real_load_allocates() {
    let _one = one_at_a_time();
    let n = 1 << 20;
    let data = vec![0u8; 4 * n];
    let bytes = pth(
        &pickle(&[tensor("w", "0", n as i64, &[n as i64])]),
        &[("0", &data)],
    );
    let (out, peak) = load_measured(&bytes);
    assert_eq!(out.unwrap()["w"].data.len(), n);
    assert!(peak >= 4 * n, "counted only {peak} bytes");
}

// --- .pth ------------------------------------------------------------------

#[test]
fn a_pth_storage_declaring_2_pow_40_elements_is_refused_without_allocating() {
    let _one = one_at_a_time();
    let bytes = pth(
        &pickle(&[tensor("w", "0", 1 << 40, &[1 << 20, 1 << 20])]),
        &[("0", &[0; 16])],
    );
    let e = refused_within_bound(&bytes);
    assert!(matches!(e, CheckpointError::Truncated { .. }), "{e}");
}

#[test]
fn a_pth_storage_declaring_more_than_usize_bytes_is_refused() {
    let _one = one_at_a_time();
    let bytes = pth(
        &pickle(&[tensor("w", "0", i64::MAX, &[i64::MAX])]),
        &[("0", &[0; 16])],
    );
    let e = refused_within_bound(&bytes);
    assert!(matches!(e, CheckpointError::Truncated { .. }), "{e}");
}

#[test]
fn a_pth_tensor_whose_shape_overflows_is_refused() {
    let _one = one_at_a_time();
    let bytes = pth(
        &pickle(&[tensor("w", "0", 4, &[1 << 40, 1 << 40, 1 << 40])]),
        &[("0", &[0; 16])],
    );
    refused_within_bound(&bytes);
}

#[test]
fn pth_views_expanding_one_small_storage_are_refused_without_allocating() {
    let _one = one_at_a_time();
    // 64 tensors of 2^24 elements, each a stride-0 view of one element:
    // 4 GiB of float32 from a file of a few KiB.
    let tensors: Vec<_> = (0..64)
        .map(|i| (format!("t{i}"), "0", 1, vec![1 << 24], vec![0]))
        .collect();
    let bytes = pth(&pickle(&tensors), &[("0", &[0; 4])]);
    let e = refused_within_bound(&bytes);
    assert!(e.to_string().contains("overlapping views"), "{e}");
}

#[test]
fn a_pth_entry_declaring_more_bytes_than_the_file_is_refused() {
    let _one = one_at_a_time();
    let mut bytes = pth(&pickle(&[tensor("w", "0", 4, &[4])]), &[("0", &[0; 16])]);
    // Every size field of the storage's entry (local header and central
    // directory) says 2^31 bytes.
    let mut patched = 0;
    for sig in [&b"PK\x03\x04"[..], &b"PK\x01\x02"[..]] {
        let (name_at, sizes_at) = if sig == b"PK\x03\x04" {
            (30, 18)
        } else {
            (46, 20)
        };
        let mut at = 0;
        while let Some(i) = find(&bytes[at..], sig) {
            let h = at + i;
            if bytes[h + name_at..].starts_with(b"archive/data/0") {
                for f in [sizes_at, sizes_at + 4] {
                    bytes[h + f..h + f + 4].copy_from_slice(&(1u32 << 31).to_le_bytes());
                }
                patched += 1;
            }
            at = h + 4;
        }
    }
    assert_eq!(patched, 2);
    refused_within_bound(&bytes);
}

#[test]
fn a_zip_directory_declaring_65535_entries_is_refused_within_its_size() {
    let _one = one_at_a_time();
    let mut bytes = pth(&pickle(&[tensor("w", "0", 4, &[4])]), &[("0", &[0; 16])]);
    let eocd = bytes.len() - 22;
    assert_eq!(&bytes[eocd..eocd + 4], b"PK\x05\x06");
    bytes[eocd + 8..eocd + 12].copy_from_slice(&[0xff, 0xff, 0xff, 0xff]);
    refused_within_bound(&bytes);
}

/// The count fits a directory that the record claims to be 4 GiB long, in a
/// file of a few hundred bytes.
#[test]
fn a_zip_directory_longer_than_the_file_is_refused_within_its_size() {
    let _one = one_at_a_time();
    let mut bytes = pth(&pickle(&[tensor("w", "0", 4, &[4])]), &[("0", &[0; 16])]);
    let eocd = bytes.len() - 22;
    bytes[eocd + 8..eocd + 12].copy_from_slice(&[0xfe, 0xff, 0xfe, 0xff]);
    bytes[eocd + 12..eocd + 16].copy_from_slice(&0xffff_fff0u32.to_le_bytes());
    let e = refused_within_bound(&bytes);
    assert!(e.to_string().contains("entries"), "{e}");
}

/// A zip64 end record declaring 2^40 entries (with a directory offset past
/// them) after a valid archive.
#[test]
fn a_zip64_directory_declaring_2_pow_40_entries_is_refused_without_allocating() {
    let _one = one_at_a_time();
    let mut bytes = pth(&pickle(&[tensor("w", "0", 4, &[4])]), &[("0", &[0; 16])]);
    let record_at = bytes.len() as u64;
    bytes.extend(b"PK\x06\x06");
    bytes.extend(44u64.to_le_bytes()); // size of the rest of the record
    bytes.extend([45, 0, 45, 0]); // versions made by / needed
    bytes.extend([0; 8]); // this disk, the directory's disk
    bytes.extend((1u64 << 40).to_le_bytes()); // entries on this disk
    bytes.extend((1u64 << 40).to_le_bytes()); // entries in all
    bytes.extend(0u64.to_le_bytes()); // directory size
    bytes.extend((1u64 << 41).to_le_bytes()); // directory offset
    bytes.extend(b"PK\x06\x07");
    bytes.extend(0u32.to_le_bytes());
    bytes.extend(record_at.to_le_bytes());
    bytes.extend(1u32.to_le_bytes());
    bytes.extend(b"PK\x05\x06\0\0\0\0\xff\xff\xff\xff\xff\xff\xff\xff\xff\xff\xff\xff\0\0");
    refused_within_bound(&bytes);
}

/// Inputs the fuzz targets found (`tests/fuzz`): archives of 1-2 KiB whose
/// end records declare thousands of entries; the zip crate reserved 216
/// bytes per declared entry before reading one (2.6, 3.3, 3.6 and 14 MB here),
/// trying one earlier end record after another when the last one failed
/// (the first two), trusting a directory longer than the file (the third),
/// or 65 535 entries of an end record marked zip64 without a zip64 record
/// (the fourth, 272 bytes: 14 MB).
#[test]
fn fuzz_finding_zip_directory_counts_are_refused_within_their_size() {
    let _one = one_at_a_time();
    for name in [
        "pth-zip-directory-count.pth",
        "safetensors-target-zip-directory-count.pth",
        "pth-zip-directory-longer-than-file.pth",
        "safetensors-target-zip-counts-without-zip64.pth",
    ] {
        let path = format!("{}/tests/fixtures/fuzz/{name}", env!("CARGO_MANIFEST_DIR"));
        refused_within_bound(&std::fs::read(&path).unwrap());
    }
}

fn find(hay: &[u8], needle: &[u8]) -> Option<usize> {
    hay.windows(needle.len()).position(|w| w == needle)
}

// --- .safetensors -----------------------------------------------------------

#[test]
fn a_safetensors_shape_of_2_pow_62_elements_is_refused_without_allocating() {
    let _one = one_at_a_time();
    let bytes = safetensors(
        r#"{"w":{"dtype":"F32","shape":[2147483648,2147483648],"data_offsets":[0,16]}}"#,
        &[0; 16],
    );
    refused_within_bound(&bytes);
}

#[test]
fn a_safetensors_shape_overflowing_usize_is_refused() {
    let _one = one_at_a_time();
    let bytes = safetensors(
        r#"{"w":{"dtype":"F32","shape":[18446744073709551615,18446744073709551615],"data_offsets":[0,16]}}"#,
        &[0; 16],
    );
    refused_within_bound(&bytes);
}

#[test]
fn safetensors_offsets_past_the_file_are_refused_without_allocating() {
    let _one = one_at_a_time();
    let bytes = safetensors(
        r#"{"w":{"dtype":"F32","shape":[1073741824],"data_offsets":[0,4294967296]}}"#,
        &[0; 16],
    );
    let e = refused_within_bound(&bytes);
    assert!(matches!(e, CheckpointError::Truncated { .. }), "{e}");
}

#[test]
fn a_safetensors_header_length_of_100_mb_is_refused_without_allocating() {
    let _one = one_at_a_time();
    let mut bytes = 100_000_000u64.to_le_bytes().to_vec();
    bytes.extend(br#"{"w":{}}"#);
    let e = refused_within_bound(&bytes);
    assert!(matches!(e, CheckpointError::Truncated { .. }), "{e}");
}

#[test]
fn a_safetensors_header_length_of_2_pow_63_is_refused() {
    let _one = one_at_a_time();
    let mut bytes = (1u64 << 63).to_le_bytes().to_vec();
    bytes.extend(br#"{"w":{}}"#);
    refused_within_bound(&bytes);
}
