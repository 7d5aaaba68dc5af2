//! `torch.save` archives: a zip of stored entries, `<folder>/data.pkl` plus one
//! raw little-endian entry `<folder>/data/<key>` per storage.
//!
//! The zip crate only parses the directory; entry payloads are sliced straight
//! out of the caller's bytes (usually a memory map), so each tensor is decoded
//! from the file into its own `Vec<f32>` with no copy in between.

use std::collections::HashMap;
use std::io::Cursor;

use zip::result::ZipError;
use zip::{CompressionMethod, ZipArchive};

use super::dtype::{self, Elem};
use super::pickle::{self, StorageType, TensorSpec};
use super::progress::Progress;
use super::{CheckpointError, TensorMap};
use crate::tensor::HostTensor;

type Zip<'a> = ZipArchive<Cursor<&'a [u8]>>;

pub(super) fn load(
    bytes: &[u8],
    progress: &mut Progress<'_>,
) -> Result<TensorMap, CheckpointError> {
    let mut zip = open(bytes)?;
    let folder = pickle_folder(&zip)?;
    check_byteorder(&mut zip, bytes, &folder)?;
    let pkl = entry(&mut zip, bytes, &format!("{folder}/data.pkl"))?;
    let specs = pickle::read_state_dict(pkl)?;
    let plan = plan(&mut zip, bytes, &folder, &specs)?;

    progress.start(plan.iter().map(|p| p.source_bytes).sum());
    let mut out = TensorMap::new();
    for p in plan {
        let data = dtype::gather(
            p.elem,
            p.storage,
            p.spec.offset,
            &p.spec.size,
            &p.spec.stride,
            p.numel,
        );
        out.insert(
            p.name.to_owned(),
            HostTensor {
                shape: p.spec.size.clone(),
                data,
            },
        );
        progress.tensor_done(p.source_bytes, p.storage);
    }
    Ok(out)
}

/// One tensor, checked against its storage and ready to convert.
struct Planned<'a> {
    name: &'a str,
    spec: &'a TensorSpec,
    elem: Elem,
    storage: &'a [u8],
    numel: usize,
    source_bytes: u64,
}

/// Checks every tensor before converting any, so a bad file fails fast and
/// without allocating.
fn plan<'a>(
    zip: &mut Zip<'a>,
    bytes: &'a [u8],
    folder: &str,
    specs: &'a [(String, std::rc::Rc<TensorSpec>)],
) -> Result<Vec<Planned<'a>>, CheckpointError> {
    let truncated = |what: String| CheckpointError::Truncated { what };
    let mut storages: HashMap<&str, &'a [u8]> = HashMap::new();
    let mut plan = Vec::with_capacity(specs.len());
    let mut total_numel = 0u64;
    for (name, spec) in specs {
        let storage = &spec.storage;
        let elem = match storage.ty {
            StorageType::Float(elem) => elem,
            StorageType::Unsupported(dtype) => {
                return Err(CheckpointError::UnsupportedDtype {
                    key: name.clone(),
                    dtype: dtype.into(),
                });
            }
        };
        let entry_name = format!("{folder}/data/{}", storage.key);
        let data = match storages.get(storage.key.as_str()) {
            Some(&data) => data,
            None => {
                let data = entry(zip, bytes, &entry_name)?;
                storages.insert(&storage.key, data);
                data
            }
        };
        let need = storage
            .numel
            .checked_mul(elem.size())
            .filter(|&n| n <= data.len());
        let Some(need) = need else {
            return Err(truncated(format!(
                "storage {entry_name} holds {} bytes, fewer than its {} {} elements need",
                data.len(),
                storage.numel,
                elem.name()
            )));
        };
        let view = view_extent(spec).ok_or_else(|| CheckpointError::NotACheckpoint {
            reason: format!("tensor {name}: size {:?} overflows", spec.size),
        })?;
        if let Some((numel, last)) = view {
            if last >= storage.numel {
                return Err(truncated(format!(
                    "tensor {name} (offset {}, size {:?}, stride {:?}) reaches element {last} \
                     of storage {entry_name}, which has {} elements",
                    spec.offset, spec.size, spec.stride, storage.numel
                )));
            }
            total_numel += numel as u64;
        }
        let numel = view.map_or(0, |(n, _)| n);
        plan.push(Planned {
            name,
            spec,
            elem,
            storage: &data[..need],
            numel,
            source_bytes: (numel as u64) * elem.size() as u64,
        });
    }
    // Overlapping views (stride 0, many tensors on one storage) could otherwise
    // make a small file expand without bound; real checkpoints stay far below.
    if total_numel > bytes.len() as u64 {
        return Err(CheckpointError::NotACheckpoint {
            reason: format!(
                "its tensors would expand to {total_numel} elements from a {}-byte archive \
                 (overlapping views)",
                bytes.len()
            ),
        });
    }
    Ok(plan)
}

/// `Some(None)` for an empty view, `Some(Some((numel, last element index)))`
/// otherwise, `None` on arithmetic overflow.
fn view_extent(spec: &TensorSpec) -> Option<Option<(usize, usize)>> {
    let mut numel = 1usize;
    let mut last = spec.offset;
    for (&n, &s) in spec.size.iter().zip(&spec.stride) {
        if n == 0 {
            return Some(None);
        }
        numel = numel.checked_mul(n)?;
        last = last.checked_add((n - 1).checked_mul(s)?)?;
    }
    Some(Some((numel, last)))
}

fn open(bytes: &[u8]) -> Result<Zip<'_>, CheckpointError> {
    ZipArchive::new(Cursor::new(bytes)).map_err(|e| {
        if !has_end_record(bytes) || is_eof(&e) {
            CheckpointError::Truncated {
                what: format!(
                    "zip archive of {} bytes has no readable central directory ({e})",
                    bytes.len()
                ),
            }
        } else {
            CheckpointError::NotACheckpoint {
                reason: format!("invalid zip archive: {e}"),
            }
        }
    })
}

/// Whether the end-of-central-directory signature is where a zip keeps it
/// (in the last 64 KiB + 22 bytes); a file cut short has lost it.
fn has_end_record(bytes: &[u8]) -> bool {
    let tail = &bytes[bytes.len().saturating_sub(65_557)..];
    tail.windows(4).any(|w| w == b"PK\x05\x06")
}

fn is_eof(e: &ZipError) -> bool {
    matches!(e, ZipError::Io(io) if io.kind() == std::io::ErrorKind::UnexpectedEof)
}

/// The folder holding `data.pkl` (torch names it after the file's stem).
fn pickle_folder(zip: &Zip<'_>) -> Result<String, CheckpointError> {
    let mut found: Vec<&str> = zip
        .file_names()
        .filter_map(|n| n.strip_suffix("/data.pkl"))
        .filter(|folder| !folder.is_empty() && !folder.contains('/'))
        .collect();
    found.sort_unstable();
    match found[..] {
        [folder] => Ok(folder.to_owned()),
        [] => Err(CheckpointError::NotACheckpoint {
            reason: "the zip archive has no <folder>/data.pkl entry (not a torch.save file)".into(),
        }),
        _ => Err(CheckpointError::NotACheckpoint {
            reason: format!(
                "the zip archive has several data.pkl entries, in {}",
                found.join(", ")
            ),
        }),
    }
}

fn check_byteorder(zip: &mut Zip<'_>, bytes: &[u8], folder: &str) -> Result<(), CheckpointError> {
    let name = format!("{folder}/byteorder");
    if zip.index_for_name(&name).is_none() {
        return Ok(()); // older writers omit it; they were little-endian only
    }
    let order = entry(zip, bytes, &name)?;
    if order.trim_ascii() != b"little" {
        return Err(CheckpointError::NotACheckpoint {
            reason: format!(
                "byteorder is {:?}; only little-endian checkpoints are supported",
                String::from_utf8_lossy(order)
            ),
        });
    }
    Ok(())
}

/// The payload of a stored entry, as a slice of `bytes`.
fn entry<'a>(zip: &mut Zip<'_>, bytes: &'a [u8], name: &str) -> Result<&'a [u8], CheckpointError> {
    let not = |reason: String| CheckpointError::NotACheckpoint { reason };
    let index = zip
        .index_for_name(name)
        .ok_or_else(|| not(format!("the archive has no entry {name}")))?;
    let file = zip.by_index_raw(index).map_err(|e| {
        if is_eof(&e) {
            CheckpointError::Truncated {
                what: format!("zip entry {name}: {e}"),
            }
        } else {
            not(format!("invalid zip entry {name}: {e}"))
        }
    })?;
    if file.encrypted() {
        return Err(not(format!("entry {name} is encrypted")));
    }
    if file.compression() != CompressionMethod::Stored {
        return Err(not(format!(
            "entry {name} is compressed ({}); only stored entries are supported, as torch.save writes them",
            file.compression()
        )));
    }
    if file.size() != file.compressed_size() {
        return Err(not(format!(
            "stored entry {name} claims {} bytes but occupies {}",
            file.size(),
            file.compressed_size()
        )));
    }
    let start = file.data_start();
    let range = usize::try_from(start)
        .ok()
        .zip(usize::try_from(file.size()).ok())
        .and_then(|(start, len)| Some(start..start.checked_add(len)?))
        .filter(|r| r.end <= bytes.len());
    range.map(|r| &bytes[r]).ok_or_else(|| CheckpointError::Truncated {
        what: format!(
            "zip entry {name} ({} bytes at offset {start}) runs past the end of the {}-byte file",
            file.size(),
            bytes.len()
        ),
    })
}
