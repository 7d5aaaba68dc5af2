//! Checking a loaded tensor map against the network: its configuration and
//! the exact names and shapes it expects.

use std::collections::{BTreeSet, HashSet};

use super::{CheckpointError, TensorMap};

/// The tensor whose first dimension is the feature channel count C.
const CHANNELS_KEY: &str = "cnn_backbone.conv1_down.2.weight";
/// Transformer blocks are numbered `transformer.uformer_list.{n}.…`.
const BLOCK_PREFIX: &str = "transformer.uformer_list.";

/// `(C, N)`: feature channels and number of transformer blocks.
pub fn detect_config(t: &TensorMap) -> Result<(usize, usize), CheckpointError> {
    let bad = |reason: String| CheckpointError::BadConfig { reason };
    let conv = t
        .get(CHANNELS_KEY)
        .ok_or_else(|| bad(format!("no tensor {CHANNELS_KEY}")))?;
    let channels = match conv.shape[..] {
        [c, 64, 3, 3] if c > 0 => c,
        _ => {
            return Err(bad(format!(
                "{CHANNELS_KEY} has shape {:?}, expected [C, 64, 3, 3]",
                conv.shape
            )));
        }
    };

    let mut blocks = BTreeSet::new();
    for key in t.keys() {
        let Some(rest) = key.strip_prefix(BLOCK_PREFIX) else {
            continue;
        };
        let index = rest
            .split_once('.')
            .map(|(n, _)| n)
            .filter(|n| is_decimal(n));
        let Some(n) = index.and_then(|n| n.parse::<usize>().ok()) else {
            return Err(bad(format!(
                "{key} does not name a numbered transformer block"
            )));
        };
        blocks.insert(n);
    }
    let count = blocks.len();
    if count == 0 {
        return Err(bad(format!("no {BLOCK_PREFIX}{{n}}.* tensors")));
    }
    if blocks.last() != Some(&(count - 1)) {
        let found: Vec<_> = blocks.iter().collect();
        return Err(bad(format!(
            "transformer blocks {found:?} are not numbered 0..{count}"
        )));
    }
    Ok((channels, count))
}

/// Plain digits, so "+1" or "01" can't alias another block.
fn is_decimal(s: &str) -> bool {
    !s.is_empty() && s.bytes().all(|b| b.is_ascii_digit()) && (s == "0" || !s.starts_with('0'))
}

/// Missing keys first (all of them, sorted), then unexpected ones, then the
/// first tensor, in `expected` order, whose shape differs.
pub fn validate(t: &TensorMap, expected: &[(String, Vec<usize>)]) -> Result<(), CheckpointError> {
    let mut missing: Vec<String> = expected
        .iter()
        .filter(|(k, _)| !t.contains_key(k))
        .map(|(k, _)| k.clone())
        .collect();
    if !missing.is_empty() {
        missing.sort_unstable();
        missing.dedup();
        return Err(CheckpointError::MissingKeys { keys: missing });
    }
    let wanted: HashSet<&str> = expected.iter().map(|(k, _)| k.as_str()).collect();
    // TensorMap is ordered, so these come out sorted.
    let unexpected: Vec<String> = t
        .keys()
        .filter(|k| !wanted.contains(k.as_str()))
        .cloned()
        .collect();
    if !unexpected.is_empty() {
        return Err(CheckpointError::UnexpectedKeys { keys: unexpected });
    }
    for (key, shape) in expected {
        let found = t.get(key).map(|x| &x.shape);
        if let Some(found) = found.filter(|f| *f != shape) {
            return Err(CheckpointError::WrongShape {
                key: key.clone(),
                expected: shape.clone(),
                found: found.clone(),
            });
        }
    }
    Ok(())
}
