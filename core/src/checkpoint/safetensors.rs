//! `.safetensors` files, parsed by the `safetensors` crate over the caller's
//! bytes (usually a memory map); each tensor is decoded straight into its f32 Vec.

use ::safetensors::{Dtype, SafeTensorError, SafeTensors};

use super::dtype::{self, Elem};
use super::progress::Progress;
use super::{CheckpointError, TensorMap};
use crate::tensor::HostTensor;

pub(super) fn load(
    bytes: &[u8],
    progress: &mut Progress<'_>,
) -> Result<TensorMap, CheckpointError> {
    check_offsets(bytes)?;
    let file = SafeTensors::deserialize(bytes).map_err(|e| match e {
        SafeTensorError::InvalidHeaderLength => CheckpointError::Truncated {
            what: format!(
                "safetensors header is longer than the {}-byte file",
                bytes.len()
            ),
        },
        e => CheckpointError::SafeTensors {
            reason: e.to_string(),
        },
    })?;

    // Sorted, so that which bad tensor gets reported does not depend on hashing.
    let mut tensors = file.tensors();
    tensors.sort_unstable_by(|a, b| a.0.cmp(&b.0));
    let mut elems = Vec::with_capacity(tensors.len());
    for (name, view) in &tensors {
        let elem = match view.dtype() {
            Dtype::F32 => Elem::F32,
            Dtype::F16 => Elem::F16,
            Dtype::BF16 => Elem::BF16,
            Dtype::F64 => Elem::F64,
            other => {
                return Err(CheckpointError::UnsupportedDtype {
                    key: name.clone(),
                    dtype: other.to_string(),
                });
            }
        };
        elems.push(elem);
    }

    // The crate has checked that each data slice is exactly numel × dtype size.
    progress.start(tensors.iter().map(|(_, v)| v.data().len() as u64).sum());
    let mut out = TensorMap::new();
    for ((name, view), elem) in tensors.into_iter().zip(elems) {
        let numel = view.data().len() / elem.size();
        let shape = view.shape().to_vec();
        let data = dtype::gather(elem, view.data(), 0, &[numel], &[1], numel);
        out.insert(name, HostTensor { shape, data });
        progress.tensor_done(view.data().len() as u64, view.data());
    }
    Ok(out)
}

/// The largest header the safetensors crate accepts.
const MAX_HEADER: u64 = 100_000_000;

/// Every tensor's `data_offsets` must lie inside the file's data section.
///
/// Checked before the crate sees the file: it adds the offsets up without
/// overflow checks (a crafted header panics, or slices out of bounds), and a
/// file cut short shows up here as offsets past its end.
fn check_offsets(bytes: &[u8]) -> Result<(), CheckpointError> {
    let bad = |reason: String| CheckpointError::SafeTensors { reason };
    let Some((len, rest)) = bytes.split_first_chunk::<8>() else {
        return Err(bad("shorter than its 8-byte header length".into()));
    };
    let len = u64::from_le_bytes(*len);
    if len > MAX_HEADER {
        return Err(bad(format!(
            "header length {len} is over the {MAX_HEADER}-byte limit"
        )));
    }
    let Some((header, data)) = usize::try_from(len)
        .ok()
        .and_then(|n| rest.split_at_checked(n))
    else {
        return Err(CheckpointError::Truncated {
            what: format!(
                "safetensors header of {len} bytes is longer than the {}-byte file",
                bytes.len()
            ),
        });
    };
    let header: serde_json::Map<String, serde_json::Value> = serde_json::from_slice(header)
        .map_err(|e| bad(format!("header is not a JSON object: {e}")))?;
    for (name, info) in &header {
        let offsets = info.get("data_offsets").and_then(|v| v.as_array());
        for end in offsets.into_iter().flatten().filter_map(|v| v.as_u64()) {
            if end > data.len() as u64 {
                return Err(CheckpointError::Truncated {
                    what: format!(
                        "tensor {name} ends at data offset {end}, past the {}-byte data section",
                        data.len()
                    ),
                });
            }
        }
    }
    Ok(())
}
