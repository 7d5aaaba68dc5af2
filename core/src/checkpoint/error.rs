//! The one error type of checkpoint loading and checking.

use std::path::PathBuf;

/// Why a checkpoint could not be loaded, or does not fit the network.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum CheckpointError {
    #[error("cannot read checkpoint {}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },

    #[error("not a checkpoint: {reason}")]
    NotACheckpoint { reason: String },

    #[error("checkpoint is truncated: {what}")]
    Truncated { what: String },

    #[error("malformed pickle (data.pkl) at byte {offset}: {reason}")]
    Pickle { offset: usize, reason: String },

    #[error(
        "checkpoint pickle refers to the forbidden global {module}.{name}; a weights file may only \
         name collections.OrderedDict, torch._utils._rebuild_tensor_v2/_rebuild_parameter and \
         torch storage classes (nothing is ever executed)"
    )]
    ForbiddenGlobal { module: String, name: String },

    #[error(
        "tensor {key} has unsupported dtype {dtype} (only float32, float16, bfloat16 and float64 load)"
    )]
    UnsupportedDtype { key: String, dtype: String },

    #[error("checkpoint lacks {} expected tensor(s): {}", keys.len(), key_list(keys))]
    MissingKeys { keys: Vec<String> },

    #[error("checkpoint has {} unexpected tensor(s): {}", keys.len(), key_list(keys))]
    UnexpectedKeys { keys: Vec<String> },

    #[error("tensor {key} has shape {found:?}, the network expects {expected:?}")]
    WrongShape {
        key: String,
        expected: Vec<usize>,
        found: Vec<usize>,
    },

    #[error("cannot detect the network configuration: {reason}")]
    BadConfig { reason: String },

    #[error("invalid safetensors file: {reason}")]
    SafeTensors { reason: String },
}

/// How many keys a message spells out before summarising the rest.
const KEYS_SHOWN: usize = 20;

fn key_list(keys: &[String]) -> String {
    let shown = keys
        .iter()
        .take(KEYS_SHOWN)
        .map(String::as_str)
        .collect::<Vec<_>>()
        .join(", ");
    match keys.len().checked_sub(KEYS_SHOWN) {
        Some(more) if more > 0 => format!("{shown} and {more} more"),
        _ => shown,
    }
}
