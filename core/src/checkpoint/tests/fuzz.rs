//! No input may panic the loader (or make it allocate absurdly): arbitrary
//! bytes, and real and hand-made archives with bytes flipped or cut.

use std::sync::OnceLock;

use proptest::prelude::*;

use super::support::{Pkl, T, f32_bytes, golden, pth, safetensors};
use crate::checkpoint::load_tensors_from_bytes;

/// A small archive exercising shared storages, strides and all float dtypes.
fn small_archive() -> Vec<u8> {
    let ts = [
        T::f32("a", "0", &[2, 3]),
        T {
            name: "b",
            key: "0",
            numel: 6,
            offset: 1,
            size: vec![2, 2],
            stride: vec![1, 2],
            ..T::f32("", "", &[])
        },
        T {
            class: "HalfStorage",
            ..T::f32("h", "1", &[4])
        },
        T {
            class: "DoubleStorage",
            ..T::f32("d", "2", &[1])
        },
    ];
    let storages = [
        ("0", f32_bytes(&[0., 1., 2., 3., 4., 5.])),
        ("1", vec![0, 0x3c, 0, 0xc0, 0xff, 0x7b, 1, 0]),
        ("2", 0.5f64.to_le_bytes().to_vec()),
    ];
    pth("archive", &Pkl::state_dict(&ts), &storages)
}

fn tiny() -> Option<&'static [u8]> {
    static TINY: OnceLock<Option<Vec<u8>>> = OnceLock::new();
    TINY.get_or_init(|| golden("tiny/weights.pth").map(|p| std::fs::read(p).unwrap()))
        .as_deref()
}

fn small_safetensors() -> Vec<u8> {
    safetensors(&[
        ("a", "F32", &[2], &f32_bytes(&[1., 2.])),
        ("b", "F16", &[1], &[0, 0x3c]),
    ])
}

#[test]
fn the_fuzz_seeds_are_valid() {
    assert_eq!(load_tensors_from_bytes(&small_archive()).unwrap().len(), 4);
    assert_eq!(
        load_tensors_from_bytes(&small_safetensors()).unwrap().len(),
        2
    );
}

#[test]
fn every_prefix_of_a_small_archive_fails_cleanly() {
    let bytes = small_archive();
    for n in 0..bytes.len() {
        assert!(
            load_tensors_from_bytes(&bytes[..n]).is_err(),
            "prefix {n} loaded"
        );
    }
}

#[test]
fn every_prefix_of_a_pickle_fails_cleanly() {
    let pkl = Pkl::state_dict(&[T::f32("a", "0", &[2, 3])]);
    for n in 0..pkl.len() {
        let archive = pth("archive", &pkl[..n], &[("0", f32_bytes(&[0.; 6]))]);
        assert!(
            load_tensors_from_bytes(&archive).is_err(),
            "pickle prefix {n} loaded"
        );
    }
}

/// Flips `(position, xor)` pairs, positions taken modulo the length.
fn flip(mut bytes: Vec<u8>, flips: &[(usize, u8)]) -> Vec<u8> {
    let n = bytes.len();
    for &(at, x) in flips {
        bytes[at % n] ^= x.max(1);
    }
    bytes
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 512, ..ProptestConfig::default() })]

    #[test]
    fn arbitrary_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..4096)) {
        let _ = load_tensors_from_bytes(&bytes);
    }

    #[test]
    fn arbitrary_bytes_behind_a_magic_never_panic(
        magic in prop_oneof![Just(&b"PK\x03\x04"[..]), Just(&b"\x10\x00\x00\x00\x00\x00\x00\x00{"[..])],
        tail in proptest::collection::vec(any::<u8>(), 0..4096),
    ) {
        let _ = load_tensors_from_bytes(&[magic, &tail].concat());
    }

    #[test]
    fn a_small_archive_with_flipped_bytes_never_panics(flips in proptest::collection::vec((any::<usize>(), any::<u8>()), 1..8)) {
        let _ = load_tensors_from_bytes(&flip(small_archive(), &flips));
    }

    #[test]
    fn a_small_safetensors_with_flipped_bytes_never_panics(flips in proptest::collection::vec((any::<usize>(), any::<u8>()), 1..8)) {
        let _ = load_tensors_from_bytes(&flip(small_safetensors(), &flips));
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 48, ..ProptestConfig::default() })]

    /// The real archive, flipped where its structure lives: the pickle near
    /// the start and the central directory at the end.
    #[test]
    fn the_real_tiny_archive_with_flipped_bytes_never_panics(
        flips in proptest::collection::vec((any::<bool>(), 0usize..150_000, any::<u8>()), 1..6),
    ) {
        let Some(tiny) = tiny() else { return Ok(()) };
        let mut bytes = tiny.to_vec();
        let n = bytes.len();
        for (tail, at, x) in flips {
            let at = if tail { n - 1 - at % 70_000 } else { at };
            bytes[at] ^= x.max(1);
        }
        let _ = load_tensors_from_bytes(&bytes);
    }
}
