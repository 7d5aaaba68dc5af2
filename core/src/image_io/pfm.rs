//! Portable Float Map, as Middlebury uses it for disparities.
//!
//! Layout: magic `Pf` (one channel) or `PF` (three), width, height and a
//! scale, separated by any whitespace, then exactly one whitespace byte and
//! the raw float32 samples, rows bottom-to-top. A negative scale means little
//! endian, a positive one big endian; its magnitude is not applied.

use std::path::Path;

use super::{FloatMap, ImageIoError, io_err};

/// Parses PFM bytes into a map with the top row first.
///
/// A three-channel `PF` file yields its first (red) channel: some tools store
/// a disparity replicated over three channels. Malformed input (bad magic,
/// zero or overflowing size, zero or non-finite scale, truncated data) is an
/// [`ImageIoError::BadPfm`] whose path is `<memory>`; bytes after the samples
/// are ignored.
pub fn parse_pfm(bytes: &[u8]) -> Result<FloatMap, ImageIoError> {
    parse(bytes).map_err(|reason| ImageIoError::BadPfm {
        path: "<memory>".into(),
        reason,
    })
}

/// Reads a PFM file; see [`parse_pfm`] for what is accepted.
pub fn read_pfm(path: &Path) -> Result<FloatMap, ImageIoError> {
    let bytes = std::fs::read(path).map_err(io_err(path))?;
    parse(&bytes).map_err(|reason| ImageIoError::BadPfm {
        path: path.to_path_buf(),
        reason,
    })
}

/// Writes a single-channel little-endian PFM (`Pf\n{w} {h}\n-1\n`), rows
/// bottom-to-top. Every bit pattern, `inf` and NaN included, is kept.
pub fn write_pfm(path: &Path, map: &FloatMap) -> Result<(), ImageIoError> {
    map.check()?;
    if map.width == 0 || map.height == 0 {
        // Readers (ours included) reject empty PFMs, so don't produce one.
        return Err(ImageIoError::Encode {
            path: path.to_path_buf(),
            reason: format!("empty {}x{} map", map.width, map.height),
        });
    }
    let header = format!("Pf\n{} {}\n-1\n", map.width, map.height);
    let mut out = Vec::with_capacity(header.len() + 4 * map.data.len());
    out.extend_from_slice(header.as_bytes());
    for row in map.data.chunks_exact(map.width).rev() {
        out.extend(row.iter().flat_map(|v| v.to_le_bytes()));
    }
    std::fs::write(path, out).map_err(io_err(path))
}

fn parse(bytes: &[u8]) -> Result<FloatMap, String> {
    let mut cur = Cursor { bytes, pos: 0 };
    let channels = match cur.token() {
        Some(b"Pf") => 1,
        Some(b"PF") => 3,
        Some(t) => return Err(format!("bad magic {:?} (expected Pf or PF)", lossy(t))),
        None => return Err("empty file".into()),
    };
    let width = cur.dimension("width")?;
    let height = cur.dimension("height")?;
    let scale_tok = cur.token().ok_or("missing scale")?;
    let scale: f32 = std::str::from_utf8(scale_tok)
        .ok()
        .and_then(|s| s.parse().ok())
        .ok_or_else(|| format!("bad scale {:?}", lossy(scale_tok)))?;
    if scale == 0.0 || !scale.is_finite() {
        return Err(format!("scale {scale} gives no byte order"));
    }
    let little_endian = scale < 0.0;

    let needed = width
        .checked_mul(height)
        .and_then(|n| n.checked_mul(channels * 4))
        .ok_or_else(|| format!("size {width}x{height} overflows"))?;
    // The token scan stopped on the single whitespace byte that ends the header.
    let mut start = cur.pos + 1;
    // Tolerate a CRLF header end, but only when the sizes say it is one.
    if bytes.get(cur.pos) == Some(&b'\r')
        && bytes.get(start) == Some(&b'\n')
        && bytes.len().saturating_sub(start + 1) == needed
    {
        start += 1;
    }
    let data = bytes.get(start..).unwrap_or_default();
    if data.len() < needed {
        return Err(format!(
            "truncated: {width}x{height}x{channels} needs {needed} data bytes, found {}",
            data.len()
        ));
    }

    let mut out = vec![0.0f32; width * height];
    let row_bytes = width * channels * 4;
    // Disk rows run bottom-to-top; `rev` puts the top row first.
    for (src, dst) in data[..needed]
        .chunks_exact(row_bytes)
        .zip(out.chunks_exact_mut(width).rev())
    {
        for (px, v) in src.chunks_exact(channels * 4).zip(dst) {
            let b = [px[0], px[1], px[2], px[3]];
            *v = if little_endian {
                f32::from_le_bytes(b)
            } else {
                f32::from_be_bytes(b)
            };
        }
    }
    Ok(FloatMap {
        width,
        height,
        data: out,
    })
}

struct Cursor<'a> {
    bytes: &'a [u8],
    pos: usize,
}

impl<'a> Cursor<'a> {
    /// The next whitespace-delimited token; leaves `pos` on the byte after it.
    fn token(&mut self) -> Option<&'a [u8]> {
        let rest = self.bytes.get(self.pos..)?;
        let begin = self.pos + rest.iter().position(|b| !b.is_ascii_whitespace())?;
        let len = self.bytes[begin..]
            .iter()
            .position(u8::is_ascii_whitespace)
            .unwrap_or(self.bytes.len() - begin);
        self.pos = begin + len;
        Some(&self.bytes[begin..self.pos])
    }

    fn dimension(&mut self, what: &str) -> Result<usize, String> {
        let tok = self.token().ok_or_else(|| format!("missing {what}"))?;
        match std::str::from_utf8(tok)
            .ok()
            .and_then(|s| s.parse::<usize>().ok())
        {
            Some(0) => Err(format!("zero {what}")),
            Some(n) => Ok(n),
            None => Err(format!("bad {what} {:?}", lossy(tok))),
        }
    }
}

/// A short printable excerpt of a header token for error messages.
fn lossy(tok: &[u8]) -> String {
    String::from_utf8_lossy(&tok[..tok.len().min(32)]).into_owned()
}

#[cfg(test)]
mod tests {
    use super::super::test_util::{data_file, scratch_dir};
    use super::*;
    use proptest::prelude::*;

    fn pfm_bytes(header: &str, values: &[f32], big_endian: bool) -> Vec<u8> {
        let mut b = header.as_bytes().to_vec();
        for v in values {
            b.extend(if big_endian {
                v.to_be_bytes()
            } else {
                v.to_le_bytes()
            });
        }
        b
    }

    fn bad_reason(bytes: &[u8]) -> String {
        match parse_pfm(bytes) {
            Err(ImageIoError::BadPfm { reason, .. }) => reason,
            other => panic!("expected BadPfm, got {other:?}"),
        }
    }

    #[test]
    fn reads_motorcycle_ground_truth() {
        let path = data_file("motorcycle_disp0GT.pfm");
        let raw = std::fs::read(&path).unwrap();
        assert!(
            raw.starts_with(b"Pf\n741 500\n-1.0\n"),
            "header {:?}",
            &raw[..16]
        );
        let gt = read_pfm(&path).unwrap();
        assert_eq!((gt.width, gt.height), (741, 500));
        let finite: Vec<f32> = gt.data.iter().copied().filter(|v| v.is_finite()).collect();
        // Counts and extremes from an independent Python/struct read.
        assert_eq!(finite.len(), 343_274);
        assert_eq!(
            gt.data.iter().filter(|v| **v == f32::INFINITY).count(),
            27_226
        );
        let min = finite.iter().copied().fold(f32::INFINITY, f32::min);
        let max = finite.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        assert!(
            (min - 7.191_356).abs() < 1e-4 && (max - 59.908_96).abs() < 1e-4,
            "{min}..{max}"
        );
        // The first sample on disk is the bottom-left pixel.
        assert_eq!(gt.get(0, 499), Some(58.974_007));
        assert_eq!(gt.get(0, 0), Some(f32::INFINITY));
    }

    #[test]
    fn round_trip_is_bit_exact() {
        let dir = scratch_dir("pfm-roundtrip");
        let specials = [
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::NAN,
            f32::from_bits(0x7fc0_1234), // NaN with a payload
            -0.0,
            0.0,
            f32::MIN_POSITIVE / 8.0, // subnormal
            f32::MAX,
            12.345,
        ];
        let data: Vec<f32> = (0..15)
            .map(|i| specials[i % specials.len()] * if i > 9 { 2.0 } else { 1.0 })
            .collect();
        let map = FloatMap::new(5, 3, data).unwrap();
        let path = dir.join("rt.pfm");
        write_pfm(&path, &map).unwrap();
        let back = read_pfm(&path).unwrap();
        assert_eq!((back.width, back.height), (5, 3));
        let bits = |m: &FloatMap| m.data.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&back), bits(&map));
    }

    #[test]
    fn rows_are_bottom_to_top_on_disk() {
        let dir = scratch_dir("pfm-rows");
        let path = dir.join("rows.pfm");
        // 2 wide, 3 high: top row [0, 1], bottom row [4, 5].
        let map = FloatMap::new(2, 3, vec![0.0, 1.0, 2.0, 3.0, 4.0, 5.0]).unwrap();
        write_pfm(&path, &map).unwrap();
        let raw = std::fs::read(&path).unwrap();
        let header = b"Pf\n2 3\n-1\n";
        assert_eq!(&raw[..header.len()], header);
        let on_disk: Vec<f32> = raw[header.len()..]
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        assert_eq!(on_disk, vec![4.0, 5.0, 2.0, 3.0, 0.0, 1.0]);
    }

    #[test]
    fn big_endian_and_free_header_layouts() {
        // Positive scale: big endian; bottom row [3, 4] first on disk.
        let map = parse_pfm(&pfm_bytes("Pf\n2 2\n1.0\n", &[3.0, 4.0, 1.0, 2.0], true)).unwrap();
        assert_eq!(map.data, vec![1.0, 2.0, 3.0, 4.0]);
        for header in [
            "Pf 2 2 -1 ",
            "Pf\t2\n\n 2\r\n-0.5\n",
            "  Pf\n2\n2\n-1.0\t",
            "Pf\n2 2\n-1\r\n",
        ] {
            let map = parse_pfm(&pfm_bytes(header, &[3.0, 4.0, 1.0, 2.0], false)).unwrap();
            assert_eq!(map.data, vec![1.0, 2.0, 3.0, 4.0], "header {header:?}");
        }
        // A CRLF header end is only skipped as a pair when the sizes agree; a
        // sample whose first byte is '\n' after a plain '\r' still reads.
        let v = f32::from_le_bytes([b'\n', 0, 0x80, 0x3f]);
        assert_eq!(
            parse_pfm(&pfm_bytes("Pf\n1 1\n-1\r", &[v], false))
                .unwrap()
                .data[0]
                .to_bits(),
            v.to_bits()
        );
        // Trailing bytes are ignored.
        let mut b = pfm_bytes("Pf\n1 1\n-1\n", &[7.5], false);
        b.extend_from_slice(b"\n\n");
        assert_eq!(parse_pfm(&b).unwrap().data, vec![7.5]);
    }

    #[test]
    fn color_pfm_takes_first_channel() {
        // 2x1 RGB, one row: pixels (1, 10, 100) and (2, 20, 200).
        let map = parse_pfm(&pfm_bytes(
            "PF\n2 1\n-1\n",
            &[1.0, 10.0, 100.0, 2.0, 20.0, 200.0],
            false,
        ))
        .unwrap();
        assert_eq!((map.width, map.height), (2, 1));
        assert_eq!(map.data, vec![1.0, 2.0]);
    }

    #[test]
    fn malformed_headers_are_errors() {
        let ok = pfm_bytes("Pf\n2 2\n-1\n", &[0.0; 4], false);
        assert!(bad_reason(&ok[..ok.len() - 1]).contains("truncated"));
        assert!(bad_reason(b"").contains("empty"));
        assert!(bad_reason(b"P5\n2 2\n255\n").contains("magic"));
        assert!(bad_reason(b"pf\n2 2\n-1\n\0\0\0\0").contains("magic"));
        assert!(bad_reason(b"Pf\n0 2\n-1\n").contains("zero width"));
        assert!(bad_reason(b"Pf\n2 0\n-1\n").contains("zero height"));
        assert!(bad_reason(b"Pf\n-2 2\n-1\n").contains("bad width"));
        assert!(bad_reason(b"Pf\n2 x\n-1\n").contains("bad height"));
        assert!(bad_reason(b"Pf\n2 2\n").contains("missing scale"));
        assert!(bad_reason(b"Pf\n2").contains("missing height"));
        assert!(bad_reason(b"Pf\n2 2\nabc\n").contains("bad scale"));
        assert!(bad_reason(b"Pf\n2 2\n0.0\n\0\0\0\0").contains("byte order"));
        assert!(bad_reason(b"Pf\n2 2\nNaN\n").contains("byte order"));
        assert!(bad_reason(b"Pf\n2 2\ninf\n").contains("byte order"));
        assert!(bad_reason(b"Pf\n99999999999999999999999 2\n-1\n").contains("bad width"));
        assert!(bad_reason(b"PF\n4294967296 4294967296\n-1\n").contains("overflows"));
        // Large but representable: refused without allocating for it.
        assert!(bad_reason(b"Pf\n100000 100000\n-1\n").contains("truncated"));
        // No whitespace before the data: the scale token swallows it.
        assert!(bad_reason(b"Pf\n1 1\n-1\xff\xff\xff\xff").contains("bad scale"));
        assert!(bad_reason(b"Pf\n1 1\n-1").contains("truncated"));
    }

    #[test]
    fn read_and_write_errors_name_the_file() {
        let dir = scratch_dir("pfm-errors");
        let path = dir.join("bad.pfm");
        std::fs::write(&path, b"Pf\n2 2\n-1\n").unwrap();
        let err = read_pfm(&path).unwrap_err();
        assert!(
            err.to_string().contains("bad.pfm") && err.to_string().contains("truncated"),
            "{err}"
        );
        assert!(matches!(
            read_pfm(&dir.join("missing.pfm")),
            Err(ImageIoError::Io { .. })
        ));
        let empty = FloatMap {
            width: 0,
            height: 0,
            data: vec![],
        };
        assert!(matches!(
            write_pfm(&dir.join("e.pfm"), &empty),
            Err(ImageIoError::Encode { .. })
        ));
        let short = FloatMap {
            width: 2,
            height: 2,
            data: vec![0.0; 3],
        };
        assert!(matches!(
            write_pfm(&dir.join("s.pfm"), &short),
            Err(ImageIoError::SizeMismatch { .. })
        ));
    }

    proptest! {
        #[test]
        fn random_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..256)) {
            let _ = parse_pfm(&bytes);
        }

        #[test]
        fn random_headers_never_panic(
            magic in prop::sample::select(vec!["Pf", "PF", "pf", "P5"]),
            w in prop::sample::select(vec!["0", "1", "3", "18446744073709551615", "4294967297", "-1", "x"]),
            h in prop::sample::select(vec!["0", "1", "2", "9223372036854775807", "1e3", ""]),
            scale in prop::sample::select(vec!["-1", "1", "0", "-0.0", "nan", "-inf", "1e40", "q"]),
            sep in prop::sample::select(vec![" ", "\n", "\r\n", "\t", ""]),
            tail in proptest::collection::vec(any::<u8>(), 0..64),
        ) {
            let mut bytes = format!("{magic}{sep}{w}{sep}{h}{sep}{scale}{sep}").into_bytes();
            bytes.extend(tail);
            if let Ok(map) = parse_pfm(&bytes) {
                prop_assert_eq!(map.data.len(), map.width * map.height);
            }
        }

        #[test]
        fn write_read_round_trip(w in 1usize..6, h in 1usize..6, seed in proptest::collection::vec(any::<u32>(), 36)) {
            let data: Vec<f32> = seed[..w * h].iter().map(|b| f32::from_bits(*b)).collect();
            let map = FloatMap::new(w, h, data).unwrap();
            let dir = scratch_dir("pfm-prop");
            let path = dir.join("p.pfm");
            write_pfm(&path, &map).unwrap();
            let back = read_pfm(&path).unwrap();
            let _ = std::fs::remove_dir_all(&dir);
            prop_assert_eq!(back.data.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                            map.data.iter().map(|v| v.to_bits()).collect::<Vec<_>>());
        }
    }
}
