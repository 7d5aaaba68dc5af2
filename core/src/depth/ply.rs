//! Point clouds as binary little-endian PLY: `x y z` (float, metres),
//! `red green blue` (uchar), `confidence` (float) per vertex.

use std::io::{BufRead, Read, Write};
use std::path::{Path, PathBuf};

use super::CloudPoint;

/// Why a PLY file cannot be written or read.
#[derive(Debug, thiserror::Error)]
pub enum PlyError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: not a point cloud this writes: {reason}")]
    Format { path: PathBuf, reason: String },
}

const PROPERTIES: &str = "property float x\nproperty float y\nproperty float z\n\
property uchar red\nproperty uchar green\nproperty uchar blue\nproperty float confidence\n";

/// Writes `points` to `path`.
pub fn write_ply(path: &Path, points: &[CloudPoint]) -> Result<(), PlyError> {
    let io = |source| PlyError::Io {
        path: path.to_owned(),
        source,
    };
    let file = std::fs::File::create(path).map_err(io)?;
    let mut w = std::io::BufWriter::new(file);
    write!(
        w,
        "ply\nformat binary_little_endian 1.0\ncomment s2m2 point cloud, metres, left camera frame\n\
         element vertex {}\n{PROPERTIES}end_header\n",
        points.len()
    )
    .map_err(io)?;
    for p in points {
        for v in p.xyz {
            w.write_all(&v.to_le_bytes()).map_err(io)?;
        }
        w.write_all(&p.rgb).map_err(io)?;
        w.write_all(&p.confidence.to_le_bytes()).map_err(io)?;
    }
    w.flush().map_err(io)
}

/// Reads a cloud [`write_ply`] wrote (its exact header).
pub fn read_ply(path: &Path) -> Result<Vec<CloudPoint>, PlyError> {
    let io = |source| PlyError::Io {
        path: path.to_owned(),
        source,
    };
    let format = |reason: &str| PlyError::Format {
        path: path.to_owned(),
        reason: reason.to_owned(),
    };
    let file = std::fs::File::open(path).map_err(io)?;
    let mut r = std::io::BufReader::new(file);
    let mut header = String::new();
    let mut count = None;
    loop {
        let mut line = String::new();
        if r.read_line(&mut line).map_err(io)? == 0 {
            return Err(format("the header does not end"));
        }
        if let Some(n) = line.strip_prefix("element vertex ") {
            count = Some(
                n.trim()
                    .parse::<usize>()
                    .map_err(|_| format("bad vertex count"))?,
            );
        }
        if line == "end_header\n" {
            break;
        }
        header.push_str(&line);
        if header.len() > 4096 {
            return Err(format("the header is too long"));
        }
    }
    if !header.starts_with("ply\nformat binary_little_endian 1.0\n")
        || !header.ends_with(PROPERTIES)
    {
        return Err(format("another layout of vertices"));
    }
    let count = count.ok_or_else(|| format("no vertex count"))?;
    let mut body = Vec::new();
    r.read_to_end(&mut body).map_err(io)?;
    const VERTEX: usize = 3 * 4 + 3 + 4;
    if body.len() != count.saturating_mul(VERTEX) {
        return Err(format("the body does not hold the vertex count"));
    }
    let f = |b: &[u8]| f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
    Ok(body
        .chunks_exact(VERTEX)
        .map(|v| CloudPoint {
            xyz: [f(&v[0..4]), f(&v[4..8]), f(&v[8..12])],
            rgb: [v[12], v[13], v[14]],
            confidence: f(&v[15..19]),
        })
        .collect())
}
