//! A `.safetensors` checkpoint as bytes in memory (the loader tells the
//! format by content, so this target's seeds are what make it safetensors).
//! Same checks as `pth`.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| s2m2_fuzz::fuzz_checkpoint(data));
