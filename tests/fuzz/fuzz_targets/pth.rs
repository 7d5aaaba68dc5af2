//! A `.pth` checkpoint (zip + pickle + raw storages), as bytes in memory.
//! Any input: an error or a consistent tensor map, never a panic, and never
//! more live heap than 8 bytes per input byte plus 1 MiB (see tests/README.md).
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| s2m2_fuzz::fuzz_checkpoint(data));
