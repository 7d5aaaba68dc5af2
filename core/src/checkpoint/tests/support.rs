//! Test helpers: where the golden files are, and builders for hand-made
//! pickles, `.pth` archives and safetensors files.

use std::io::{Cursor, Write};
use std::path::PathBuf;

use zip::write::SimpleFileOptions;
use zip::{CompressionMethod, ZipWriter};

/// `$S2M2_GOLDEN_DIR`, else `shared/golden` beside the repository.
pub fn golden_dir() -> PathBuf {
    match std::env::var_os("S2M2_GOLDEN_DIR") {
        Some(dir) => PathBuf::from(dir),
        None => PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/golden"),
    }
}

/// A golden file, or `None` after printing "skipped" (a hard failure under CI).
pub fn golden(rel: &str) -> Option<PathBuf> {
    // The tiny case is also checked in as a fixture; prefer it.
    let fixture = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(rel);
    let path = if fixture.is_file() {
        fixture
    } else {
        golden_dir().join(rel)
    };
    if path.is_file() {
        return Some(path);
    }
    if std::env::var_os("CI").is_some() {
        panic!("golden file {} is missing (CI is set)", path.display());
    }
    eprintln!(
        "skipped: golden file {} not found (set S2M2_GOLDEN_DIR)",
        path.display()
    );
    None
}

/// `key<TAB>[shape]<TAB>dtype` lines of a `manifest_*.txt`.
pub fn manifest(text: &str) -> Vec<(String, Vec<usize>)> {
    text.lines()
        .filter(|l| !l.starts_with('#') && !l.starts_with("TOTAL_PARAMS") && !l.trim().is_empty())
        .map(|l| {
            let mut cols = l.split('\t');
            let key = cols.next().unwrap().to_owned();
            let shape = cols.next().unwrap().trim_matches(['[', ']']);
            let shape = shape
                .split(',')
                .filter(|s| !s.trim().is_empty())
                .map(|s| s.trim().parse().unwrap());
            (key, shape.collect())
        })
        .collect()
}

pub fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// A protocol-2 pickle written opcode by opcode.
pub struct Pkl(Vec<u8>);

impl Pkl {
    pub fn new() -> Self {
        Pkl(vec![0x80, 2])
    }
    pub fn raw(mut self, bytes: &[u8]) -> Self {
        self.0.extend(bytes);
        self
    }
    pub fn op(mut self, code: u8) -> Self {
        self.0.push(code);
        self
    }
    pub fn str(mut self, s: &str) -> Self {
        self.0.push(b'X');
        self.0.extend((s.len() as u32).to_le_bytes());
        self.0.extend(s.as_bytes());
        self
    }
    pub fn int(mut self, v: i32) -> Self {
        self.0.push(b'J');
        self.0.extend(v.to_le_bytes());
        self
    }
    pub fn global(mut self, module: &str, name: &str) -> Self {
        self.0.push(b'c');
        self.0.extend(format!("{module}\n{name}\n").as_bytes());
        self
    }
    pub fn ints(self, v: &[usize]) -> Self {
        v.iter()
            .fold(self.op(b'('), |p, &i| p.int(i as i32))
            .op(b't')
    }
    pub fn empty_ordered_dict(self) -> Self {
        self.global("collections", "OrderedDict").op(b')').op(b'R')
    }
    /// `_rebuild_tensor_v2(storage, offset, size, stride, False, OrderedDict())`.
    pub fn tensor(self, t: &T) -> Self {
        self.global("torch._utils", "_rebuild_tensor_v2")
            .op(b'(')
            .op(b'(')
            .str("storage")
            .global("torch", t.class)
            .str(t.key)
            .str("cpu")
            .int(t.numel as i32)
            .op(b't')
            .op(b'Q')
            .int(t.offset as i32)
            .ints(&t.size)
            .ints(&t.stride)
            .op(0x89)
            .empty_ordered_dict()
            .op(b't')
            .op(b'R')
    }
    /// `{"state_dict": OrderedDict(name → tensor, …)}`.
    pub fn state_dict(ts: &[T]) -> Vec<u8> {
        let p = Pkl::new()
            .op(b'}')
            .str("state_dict")
            .empty_ordered_dict()
            .op(b'(');
        ts.iter()
            .fold(p, |p, t| p.str(t.name).tensor(t))
            .op(b'u')
            .op(b's')
            .stop()
    }
    pub fn stop(self) -> Vec<u8> {
        self.op(b'.').0
    }
}

/// One tensor of a hand-made state dict.
#[derive(Clone, Debug)]
pub struct T {
    pub name: &'static str,
    pub class: &'static str,
    pub key: &'static str,
    pub numel: usize,
    pub offset: usize,
    pub size: Vec<usize>,
    pub stride: Vec<usize>,
}

impl T {
    /// A contiguous float32 tensor alone on its storage.
    pub fn f32(name: &'static str, key: &'static str, size: &[usize]) -> Self {
        let mut stride = vec![1; size.len()];
        for d in (0..size.len().saturating_sub(1)).rev() {
            stride[d] = stride[d + 1] * size[d + 1];
        }
        T {
            name,
            class: "FloatStorage",
            key,
            numel: size.iter().product(),
            offset: 0,
            size: size.to_vec(),
            stride,
        }
    }
}

/// A zip of stored entries, each name given in full.
pub fn zip(entries: &[(&str, &[u8])]) -> Vec<u8> {
    let mut w = ZipWriter::new(Cursor::new(Vec::new()));
    let opts = SimpleFileOptions::default().compression_method(CompressionMethod::Stored);
    for (name, data) in entries {
        w.start_file(*name, opts).unwrap();
        w.write_all(data).unwrap();
    }
    w.finish().unwrap().into_inner()
}

/// A torch.save-like archive: `folder/data.pkl`, `folder/byteorder` and the
/// storages as `folder/data/<key>`.
pub fn pth(folder: &str, pkl: &[u8], storages: &[(&str, Vec<u8>)]) -> Vec<u8> {
    let mut entries = vec![
        (format!("{folder}/data.pkl"), pkl.to_vec()),
        (format!("{folder}/byteorder"), b"little".to_vec()),
    ];
    entries.extend(
        storages
            .iter()
            .map(|(k, d)| (format!("{folder}/data/{k}"), d.clone())),
    );
    let refs: Vec<(&str, &[u8])> = entries
        .iter()
        .map(|(n, d)| (n.as_str(), d.as_slice()))
        .collect();
    zip(&refs)
}

/// A safetensors file: `(name, dtype, shape, raw bytes)` in data order.
pub fn safetensors(tensors: &[(&str, &str, &[usize], &[u8])]) -> Vec<u8> {
    let mut at = 0;
    let mut fields = Vec::new();
    for (name, dtype, shape, data) in tensors {
        let shape: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
        let end = at + data.len();
        fields.push(format!(
            r#""{name}":{{"dtype":"{dtype}","shape":[{}],"data_offsets":[{at},{end}]}}"#,
            shape.join(",")
        ));
        at = end;
    }
    let header = format!("{{{}}}", fields.join(","));
    let mut out = (header.len() as u64).to_le_bytes().to_vec();
    out.extend(header.as_bytes());
    for (_, _, _, data) in tensors {
        out.extend(*data);
    }
    out
}

/// The raw bytes of tensor `name` in a safetensors file, read with a hand
/// parser of the JSON header (independent of the code under test).
pub fn safetensors_raw<'a>(file: &'a [u8], name: &str) -> (&'a [u8], String) {
    let n = u64::from_le_bytes(file[..8].try_into().unwrap()) as usize;
    let header = std::str::from_utf8(&file[8..8 + n]).unwrap();
    let at = header.find(&format!("\"{name}\":")).unwrap();
    let entry = &header[at..at + header[at..].find('}').unwrap()];
    let field = |key: &str| {
        let i = entry.find(key).unwrap() + key.len();
        entry[i..].trim_start_matches([':', '"', ' ']).to_owned()
    };
    let dtype: String = field("\"dtype\"")
        .chars()
        .take_while(|c| c.is_ascii_alphanumeric())
        .collect();
    let offsets = field("\"data_offsets\"");
    let offsets = offsets.trim_start_matches('[');
    let nums: Vec<usize> = offsets[..offsets.find(']').unwrap()]
        .split(',')
        .map(|s| s.trim().parse().unwrap())
        .collect();
    (&file[8 + n + nums[0]..8 + n + nums[1]], dtype)
}
