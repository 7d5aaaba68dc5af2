//! Loading S²M² checkpoints without Python.
//!
//! Two formats, told apart by content: PyTorch `.pth` archives (a zip holding a
//! pickle and raw storages, see `shared/notes/checkpoint-format.md`) and
//! `.safetensors`. Either loads into a [`TensorMap`] of f32 [`HostTensor`]s;
//! [`detect_config`] and [`validate`] then check it against the network.
//!
//! The pickle is interpreted, never executed: only the handful of globals a
//! state dict needs are recognised, and any other import is an error.
//!
//! Memory: the file is memory-mapped and each tensor is decoded from the map
//! directly into its own `Vec<f32>`, after which its pages are given back, so
//! the peak is the result itself plus about one tensor.

mod dtype;
mod error;
mod pickle;
mod progress;
mod pth;
mod safetensors;
mod validate;

#[cfg(test)]
#[allow(clippy::unwrap_used)] // a failed unwrap is a failed test
mod tests;

use std::collections::BTreeMap;
use std::fs::File;
use std::path::Path;

pub use error::CheckpointError;
pub use validate::{detect_config, validate};

use crate::tensor::HostTensor;
use progress::Progress;

/// Tensors by their `state_dict` name, in name order.
pub type TensorMap = BTreeMap<String, HostTensor>;

/// How far loading has got, in bytes of tensor data as stored in the file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LoadProgress {
    pub bytes_done: u64,
    pub bytes_total: u64,
}

/// Loads a `.pth` (zip + pickle) or `.safetensors` file, recognised by its
/// content, not its extension.
///
/// `progress` is called once before the first tensor is converted and after
/// each one; the last call has `bytes_done == bytes_total`.
pub fn load_tensors(
    path: &Path,
    progress: &mut dyn FnMut(LoadProgress),
) -> Result<TensorMap, CheckpointError> {
    let io = |source| CheckpointError::Io {
        path: path.to_owned(),
        source,
    };
    let file = File::open(path).map_err(io)?;
    if file.metadata().map_err(io)?.len() == 0 {
        return Err(CheckpointError::NotACheckpoint {
            reason: format!("{} is empty", path.display()),
        });
    }
    // SAFETY: the map is read-only and dropped before returning. Another process
    // truncating or rewriting the file meanwhile could fault or change what we
    // read, as with any memory-mapped file; checkpoints are not written while
    // they are loaded.
    let map = unsafe { memmap2::Mmap::map(&file) }.map_err(io)?;
    load(&map, &mut Progress::new(progress, Some(&map)))
}

/// [`load_tensors`] on bytes already in memory.
pub fn load_tensors_from_bytes(bytes: &[u8]) -> Result<TensorMap, CheckpointError> {
    load(bytes, &mut Progress::new(&mut |_| {}, None))
}

fn load(bytes: &[u8], progress: &mut Progress<'_>) -> Result<TensorMap, CheckpointError> {
    if bytes.starts_with(b"PK\x03\x04") {
        pth::load(bytes, progress)
    } else if looks_like_safetensors(bytes) {
        safetensors::load(bytes, progress)
    } else {
        Err(CheckpointError::NotACheckpoint {
            reason: unrecognised(bytes),
        })
    }
}

/// safetensors: an 8-byte little-endian header length, then a JSON object.
fn looks_like_safetensors(bytes: &[u8]) -> bool {
    bytes.get(8) == Some(&b'{')
}

fn unrecognised(bytes: &[u8]) -> String {
    let head: Vec<String> = bytes.iter().take(8).map(|b| format!("{b:02x}")).collect();
    let hint = if bytes.first() == Some(&0x80) {
        " (a bare pickle: the legacy pre-1.6 torch.save format, which is not supported; \
         re-save it with a current torch)"
    } else {
        ""
    };
    format!(
        "{} bytes starting with [{}] are neither a zip archive (.pth) nor a safetensors file{hint}",
        bytes.len(),
        head.join(" ")
    )
}
