//! `torch.save` archives: a zip of stored entries, `<folder>/data.pkl` plus one
//! raw little-endian entry `<folder>/data/<key>` per storage.
//!
//! The zip crate only parses the directory; entry payloads are sliced straight
//! out of the caller's bytes (usually a memory map), so each tensor is decoded
//! from the file into its own `Vec<f32>` with no copy in between.

use std::collections::HashMap;
use std::io::{self, Read, Seek, SeekFrom};

use zip::result::ZipError;
use zip::{CompressionMethod, ZipArchive};

use super::dtype::{self, Elem};
use super::pickle::{self, StorageType, TensorSpec};
use super::progress::Progress;
use super::{CheckpointError, TensorMap};
use crate::tensor::HostTensor;

type Zip<'a> = ZipArchive<OneEnd<'a>>;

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
    let reader = OneEnd::new(bytes)?;
    ZipArchive::new(reader).map_err(|e| {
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

/// The smallest central-directory entry (its fixed fields, an empty name).
const MIN_DIRECTORY_ENTRY: u64 = 46;

/// Refuses an end-of-central-directory record whose entry count cannot fit
/// in the directory it describes, before the zip crate sees it: the crate
/// reserves memory for every declared entry (216 bytes each) before reading
/// any, so a file of a few KiB could make it reserve megabytes. With the
/// checks, what it reserves is at most 216 / 46 ≈ 4.7 bytes per byte of the
/// file.
///
/// Checked: the last end record in the file (`PK\x05\x06`), the one the
/// crate is shown (see [`OneEnd`]), and the zip64 end record its locator
/// names, if any: its entries must fit in its directory (46 bytes at least
/// each), and its directory before it. A real archive always passes.
fn check_directory_counts(bytes: &[u8]) -> Result<[Option<usize>; 2], CheckpointError> {
    let u16_at = |at: usize| -> Option<u64> {
        Some(u16::from_le_bytes(bytes.get(at..at + 2)?.try_into().ok()?).into())
    };
    let u32_at = |at: usize| -> Option<u64> {
        Some(u32::from_le_bytes(bytes.get(at..at + 4)?.try_into().ok()?).into())
    };
    let u64_at = |at: usize| -> Option<u64> {
        Some(u64::from_le_bytes(bytes.get(at..at + 8)?.try_into().ok()?))
    };
    let too_many = |what: &str, at: usize, count: u64, size: u64| CheckpointError::NotACheckpoint {
        reason: format!(
            "the zip {what} at byte {at} declares {count} entries in a {size}-byte central \
             directory (each entry takes at least {MIN_DIRECTORY_ENTRY} bytes, and the \
             directory lies before the record)"
        ),
    };
    let Some(eocd) = memchr::memmem::rfind(bytes, b"PK\x05\x06") else {
        return Ok([None, None]); // the zip crate's own error follows
    };
    let (Some(on_disk), Some(count), Some(size)) =
        (u16_at(eocd + 8), u16_at(eocd + 10), u32_at(eocd + 12))
    else {
        return Ok([Some(eocd), None]);
    };
    let count = count.max(on_disk);
    // The zip crate takes the zip64 record when the end record may point to
    // one and a locator right before it names one; otherwise these values.
    let may_be_zip64 =
        count == 0xffff || size == 0xffff_ffff || u32_at(eocd + 16) == Some(0xffff_ffff);
    let locator = eocd
        .checked_sub(20)
        .filter(|&at| bytes[at..].starts_with(b"PK\x06\x07"));
    let record = locator
        .filter(|_| may_be_zip64)
        .and_then(|at| u64_at(at + 8))
        .and_then(|at| usize::try_from(at).ok())
        .filter(|&at| {
            bytes
                .get(at..)
                .is_some_and(|r| r.starts_with(b"PK\x06\x06"))
        });
    let Some(record) = record else {
        // The directory lies before its end record.
        if count.saturating_mul(MIN_DIRECTORY_ENTRY) > size || size > eocd as u64 {
            return Err(too_many("end record", eocd, count, size));
        }
        return Ok([Some(eocd), None]);
    };
    let (Some(on_disk), Some(count), Some(size)) = (
        u64_at(record + 24),
        u64_at(record + 32),
        u64_at(record + 40),
    ) else {
        return Ok([Some(eocd), Some(record)]);
    };
    let count = count.max(on_disk);
    if count.saturating_mul(MIN_DIRECTORY_ENTRY) > size || size > record as u64 {
        return Err(too_many("zip64 end record", record, count, size));
    }
    Ok([Some(eocd), Some(record)])
}

/// The archive's bytes as the zip crate reads them, with one end record.
///
/// The crate looks for end-of-central-directory records from the end of the
/// file backwards and, when one fails, tries the one before — each try
/// reserving memory for the entries it declares. This reader shows it only
/// the last end record (and only the zip64 end record that record's locator
/// names): every other occurrence of their signatures reads with its first
/// byte zeroed, so the record [`check_directory_counts`] checked is the only
/// one the crate can use. A real archive has no other occurrence (barring
/// the signature's 4 bytes appearing inside a storage, where zeroing them is
/// harmless: payloads are sliced from the original bytes, not read here).
struct OneEnd<'a> {
    bytes: &'a [u8],
    pos: u64,
    /// Sorted offsets of the signatures to hide.
    hidden: Vec<usize>,
}

impl<'a> OneEnd<'a> {
    fn new(bytes: &'a [u8]) -> Result<Self, CheckpointError> {
        let kept = check_directory_counts(bytes)?;
        let mut hidden: Vec<usize> = memchr::memmem::find_iter(bytes, b"PK\x05\x06")
            .chain(memchr::memmem::find_iter(bytes, b"PK\x06\x06"))
            .filter(|at| !kept.contains(&Some(*at)))
            .collect();
        hidden.sort_unstable();
        Ok(OneEnd {
            bytes,
            pos: 0,
            hidden,
        })
    }
}

impl Read for OneEnd<'_> {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        let start = usize::try_from(self.pos)
            .unwrap_or(usize::MAX)
            .min(self.bytes.len());
        let n = buf.len().min(self.bytes.len() - start);
        buf[..n].copy_from_slice(&self.bytes[start..start + n]);
        let first = self.hidden.partition_point(|&at| at < start);
        for &at in self.hidden[first..]
            .iter()
            .take_while(|&&at| at < start + n)
        {
            buf[at - start] = 0;
        }
        self.pos += n as u64;
        Ok(n)
    }
}

impl Seek for OneEnd<'_> {
    fn seek(&mut self, to: SeekFrom) -> io::Result<u64> {
        let (base, delta) = match to {
            SeekFrom::Start(n) => (0, i128::from(n)),
            SeekFrom::End(d) => (self.bytes.len() as u64, i128::from(d)),
            SeekFrom::Current(d) => (self.pos, i128::from(d)),
        };
        let pos = u64::try_from(i128::from(base) + delta)
            .map_err(|_| io::Error::new(io::ErrorKind::InvalidInput, "seek before the start"))?;
        self.pos = pos;
        Ok(pos)
    }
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
