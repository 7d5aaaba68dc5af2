//! Image and disparity-map I/O: RGB inputs (PNG/JPEG/PNM), float maps as
//! Middlebury PFM or 16-bit PNG (KITTI disparity, probability), and
//! colour-mapped previews.
//!
//! Conventions shared by every map here: [`FloatMap`] is row-major with the
//! top row first, and an unknown disparity is `f32::INFINITY`.

mod color;
mod pfm;
mod png16;

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use image::codecs::png::PngEncoder;
use image::{DynamicImage, ExtendedColorType, ImageEncoder, ImageError};

pub use color::{colorize, write_color};
pub use pfm::{parse_pfm, read_pfm, write_pfm};
pub use png16::{Png16Kind, parse_png16, read_png16, write_png16};

/// Errors of image and map I/O. Every variant names the file involved, except
/// [`ImageIoError::SizeMismatch`], which is about in-memory data.
#[derive(Debug, thiserror::Error)]
pub enum ImageIoError {
    #[error("I/O error on {}: {source}", .path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("cannot decode {}: {reason}", .path.display())]
    Decode { path: PathBuf, reason: String },
    #[error("cannot encode {}: {reason}", .path.display())]
    Encode { path: PathBuf, reason: String },
    /// A malformed PFM. `path` is `<memory>` for [`parse_pfm`] on raw bytes.
    #[error("bad PFM {}: {reason}", .path.display())]
    BadPfm { path: PathBuf, reason: String },
    #[error("unsupported extension {ext:?} of {} (expected .pfm or .png)", .path.display())]
    UnsupportedExtension { path: PathBuf, ext: String },
    #[error("{width}x{height} image with {channels} channel(s) does not match {actual} values")]
    SizeMismatch {
        width: usize,
        height: usize,
        channels: usize,
        actual: usize,
    },
}

/// An 8-bit RGB image, row-major, 3 bytes per pixel, no padding.
#[derive(Clone, Debug, PartialEq)]
pub struct RgbImage {
    pub width: usize,
    pub height: usize,
    pub data: Vec<u8>,
}

impl RgbImage {
    /// An image from its pixels; errors unless `data.len() == width * height * 3`.
    pub fn new(width: usize, height: usize, data: Vec<u8>) -> Result<Self, ImageIoError> {
        check_len(width, height, 3, data.len())?;
        Ok(Self {
            width,
            height,
            data,
        })
    }

    /// The pixel at column `x`, row `y` (top row 0).
    ///
    /// # Panics
    /// When `(x, y)` lies outside the image, like slice indexing; see [`RgbImage::get`].
    pub fn pixel(&self, x: usize, y: usize) -> [u8; 3] {
        assert!(
            x < self.width && y < self.height,
            "pixel ({x}, {y}) outside {}x{}",
            self.width,
            self.height
        );
        let i = 3 * (y * self.width + x);
        [self.data[i], self.data[i + 1], self.data[i + 2]]
    }

    /// The pixel at `(x, y)`, or `None` outside the image.
    pub fn get(&self, x: usize, y: usize) -> Option<[u8; 3]> {
        if x >= self.width || y >= self.height {
            return None;
        }
        let i = 3 * (y * self.width + x);
        Some([
            *self.data.get(i)?,
            *self.data.get(i + 1)?,
            *self.data.get(i + 2)?,
        ])
    }
}

/// A single-channel float32 map, row-major, top row first.
#[derive(Clone, Debug, PartialEq)]
pub struct FloatMap {
    pub width: usize,
    pub height: usize,
    pub data: Vec<f32>,
}

impl FloatMap {
    /// A map from its values; errors unless `data.len() == width * height`.
    pub fn new(width: usize, height: usize, data: Vec<f32>) -> Result<Self, ImageIoError> {
        check_len(width, height, 1, data.len())?;
        Ok(Self {
            width,
            height,
            data,
        })
    }

    /// The value at column `x`, row `y` (top row 0), or `None` outside the map.
    pub fn get(&self, x: usize, y: usize) -> Option<f32> {
        if x >= self.width || y >= self.height {
            return None;
        }
        self.data.get(y * self.width + x).copied()
    }

    /// Errors unless the data length matches the dimensions (the fields are public).
    pub fn check(&self) -> Result<(), ImageIoError> {
        check_len(self.width, self.height, 1, self.data.len())
    }
}

/// Reads an 8-bit RGB image from PNG, JPEG or PNM (PPM/PGM), detected by
/// content. Alpha is dropped, gray is replicated to three channels and 16-bit
/// samples are rounded to 8 bits.
pub fn read_rgb(path: &Path) -> Result<RgbImage, ImageIoError> {
    into_rgb(decode(path)?)
}

/// [`read_rgb`] on bytes in memory; errors name the path `<memory>`.
pub fn parse_rgb(bytes: &[u8]) -> Result<RgbImage, ImageIoError> {
    into_rgb(decode_bytes(bytes)?)
}

fn into_rgb(img: DynamicImage) -> Result<RgbImage, ImageIoError> {
    let rgb = img.into_rgb8();
    let (w, h) = rgb.dimensions();
    RgbImage::new(w as usize, h as usize, rgb.into_raw())
}

/// Writes an 8-bit RGB PNG, whatever the extension.
pub fn write_rgb_png(path: &Path, img: &RgbImage) -> Result<(), ImageIoError> {
    check_len(img.width, img.height, 3, img.data.len())?;
    write_png(
        path,
        &img.data,
        img.width,
        img.height,
        ExtendedColorType::Rgb8,
    )
}

/// Writes a map by extension: `.pfm` as float32 PFM, `.png` as 16-bit PNG of
/// `kind` (case-insensitive); any other extension is an error naming it.
pub fn write_map(path: &Path, map: &FloatMap, kind: Png16Kind) -> Result<(), ImageIoError> {
    match MapFormat::of(path)? {
        MapFormat::Pfm => write_pfm(path, map),
        MapFormat::Png => write_png16(path, map, kind),
    }
}

/// Reads a disparity map by extension: `.pfm` (values as stored; Middlebury
/// marks unknown pixels with `inf`) or `.png` in KITTI encoding (0 becomes
/// `inf`).
pub fn read_disparity(path: &Path) -> Result<FloatMap, ImageIoError> {
    match MapFormat::of(path)? {
        MapFormat::Pfm => read_pfm(path),
        MapFormat::Png => read_png16(path, Png16Kind::Disparity),
    }
}

enum MapFormat {
    Pfm,
    Png,
}

impl MapFormat {
    fn of(path: &Path) -> Result<Self, ImageIoError> {
        let ext = path
            .extension()
            .map(|e| e.to_string_lossy().to_ascii_lowercase())
            .unwrap_or_default();
        match ext.as_str() {
            "pfm" => Ok(Self::Pfm),
            "png" => Ok(Self::Png),
            _ => Err(ImageIoError::UnsupportedExtension {
                path: path.to_path_buf(),
                ext,
            }),
        }
    }
}

fn check_len(
    width: usize,
    height: usize,
    channels: usize,
    actual: usize,
) -> Result<(), ImageIoError> {
    match width
        .checked_mul(height)
        .and_then(|n| n.checked_mul(channels))
    {
        Some(n) if n == actual => Ok(()),
        _ => Err(ImageIoError::SizeMismatch {
            width,
            height,
            channels,
            actual,
        }),
    }
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> ImageIoError + '_ {
    move |source| ImageIoError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Decodes any supported raster format, sniffing the content rather than
/// trusting the extension.
fn decode(path: &Path) -> Result<DynamicImage, ImageIoError> {
    let reader = image::ImageReader::open(path).map_err(io_err(path))?;
    let reader = reader.with_guessed_format().map_err(io_err(path))?;
    reader.decode().map_err(decode_err(path))
}

/// [`decode`] on bytes in memory.
fn decode_bytes(bytes: &[u8]) -> Result<DynamicImage, ImageIoError> {
    let path = Path::new(MEMORY);
    let reader = image::ImageReader::new(std::io::Cursor::new(bytes));
    let reader = reader.with_guessed_format().map_err(io_err(path))?;
    reader.decode().map_err(decode_err(path))
}

/// The path that errors of the in-memory readers name.
const MEMORY: &str = "<memory>";

fn decode_err(path: &Path) -> impl FnOnce(ImageError) -> ImageIoError + '_ {
    move |e| match e {
        ImageError::IoError(source) => ImageIoError::Io {
            path: path.to_path_buf(),
            source,
        },
        e => ImageIoError::Decode {
            path: path.to_path_buf(),
            reason: e.to_string(),
        },
    }
}

/// Writes `bytes` (native-endian for 16-bit colour types) as a PNG.
/// The caller has checked that the length matches the dimensions.
fn write_png(
    path: &Path,
    bytes: &[u8],
    width: usize,
    height: usize,
    color: ExtendedColorType,
) -> Result<(), ImageIoError> {
    let encode_err = |reason: String| ImageIoError::Encode {
        path: path.to_path_buf(),
        reason,
    };
    if width == 0 || height == 0 {
        return Err(encode_err(format!("empty {width}x{height} image")));
    }
    let (Ok(w), Ok(h)) = (u32::try_from(width), u32::try_from(height)) else {
        return Err(encode_err(format!(
            "{width}x{height} exceeds the PNG size limit"
        )));
    };
    let mut out = BufWriter::new(File::create(path).map_err(io_err(path))?);
    PngEncoder::new(&mut out)
        .write_image(bytes, w, h, color)
        .map_err(|e| match e {
            ImageError::IoError(source) => ImageIoError::Io {
                path: path.to_path_buf(),
                source,
            },
            e => encode_err(e.to_string()),
        })?;
    // BufWriter's drop swallows errors: flush explicitly.
    out.flush().map_err(io_err(path))
}

#[cfg(test)]
pub(crate) mod test_util {
    use std::path::PathBuf;
    use std::sync::atomic::{AtomicUsize, Ordering};

    /// A fresh, empty scratch directory for one test.
    pub fn scratch_dir(name: &str) -> PathBuf {
        static N: AtomicUsize = AtomicUsize::new(0);
        let n = N.fetch_add(1, Ordering::Relaxed);
        let dir = std::env::temp_dir().join(format!("s2m2-core-{}-{n}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    /// The shared test data folder (`S2M2_DATA`, else `shared/data` beside the repository).
    pub fn data_file(name: &str) -> PathBuf {
        let dir = std::env::var_os("S2M2_DATA")
            .map(PathBuf::from)
            .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/data"));
        let path = dir.join(name);
        assert!(
            path.is_file(),
            "test data {} missing (set S2M2_DATA)",
            path.display()
        );
        path
    }
}

#[cfg(test)]
mod tests {
    use super::test_util::{data_file, scratch_dir};
    use super::*;

    #[test]
    fn motorcycle_png_matches_independent_decode() {
        let img = read_rgb(&data_file("motorcycle_left.png")).unwrap();
        assert_eq!((img.width, img.height), (741, 500));
        assert_eq!(img.data.len(), 741 * 500 * 3);
        // Reference values from a stdlib-only Python decoder (zlib + PNG filters).
        assert_eq!(img.pixel(0, 0), [127, 79, 53]);
        assert_eq!(img.pixel(370, 250), [103, 92, 82]);
        assert_eq!(img.pixel(100, 400), [185, 175, 171]);
        assert_eq!(img.pixel(740, 499), [164, 142, 134]);
        let right = read_rgb(&data_file("motorcycle_right.png")).unwrap();
        assert_eq!((right.width, right.height), (741, 500));
        assert_eq!(right.pixel(0, 0), [102, 48, 24]);
    }

    #[test]
    fn parse_rgb_reads_bytes_like_read_rgb_a_file() {
        let path = data_file("motorcycle_left.png");
        let bytes = std::fs::read(&path).unwrap();
        assert_eq!(parse_rgb(&bytes).unwrap(), read_rgb(&path).unwrap());
        let err = parse_rgb(b"not an image").unwrap_err();
        assert!(err.to_string().contains("<memory>"), "{err}");
    }

    #[test]
    fn hand_written_ppm_reads_like_the_png() {
        let png = read_rgb(&data_file("motorcycle_left.png")).unwrap();
        let dir = scratch_dir("ppm");
        let ppm = dir.join("motorcycle.ppm");
        let mut bytes =
            format!("P6\n# written by hand\n{} {}\n255\n", png.width, png.height).into_bytes();
        bytes.extend_from_slice(&png.data);
        std::fs::write(&ppm, bytes).unwrap();
        assert_eq!(read_rgb(&ppm).unwrap(), png);
        // Content, not extension, decides the format.
        let disguised = dir.join("motorcycle.png");
        std::fs::copy(&ppm, &disguised).unwrap();
        assert_eq!(read_rgb(&disguised).unwrap(), png);
    }

    #[test]
    fn gray_rgba_and_16_bit_convert_to_rgb8() {
        let dir = scratch_dir("convert");
        let gray = image::GrayImage::from_fn(3, 2, |x, y| image::Luma([(10 * x + 100 * y) as u8]));
        gray.save(dir.join("gray.png")).unwrap();
        let img = read_rgb(&dir.join("gray.png")).unwrap();
        assert_eq!((img.width, img.height), (3, 2));
        assert_eq!(img.pixel(2, 1), [120, 120, 120]);
        assert_eq!(img.pixel(0, 0), [0, 0, 0]);

        let rgba = image::RgbaImage::from_fn(2, 2, |x, y| image::Rgba([x as u8, y as u8, 7, 0]));
        rgba.save(dir.join("rgba.png")).unwrap();
        let img = read_rgb(&dir.join("rgba.png")).unwrap();
        assert_eq!(img.pixel(1, 1), [1, 1, 7]);
        assert_eq!(img.data.len(), 12);

        let wide = image::ImageBuffer::<image::Rgb<u16>, _>::from_fn(2, 1, |x, _| {
            if x == 0 {
                image::Rgb([0, 257 * 100, 65535])
            } else {
                image::Rgb([257 * 3, 0, 0])
            }
        });
        wide.save(dir.join("rgb16.png")).unwrap();
        let img = read_rgb(&dir.join("rgb16.png")).unwrap();
        assert_eq!(img.pixel(0, 0), [0, 100, 255]);
        assert_eq!(img.pixel(1, 0), [3, 0, 0]);

        // 8-bit PGM: gray replicated.
        std::fs::write(dir.join("g.pgm"), b"P5 2 1 255 \x05\xfa").unwrap();
        let img = read_rgb(&dir.join("g.pgm")).unwrap();
        assert_eq!(img.data, vec![5, 5, 5, 250, 250, 250]);
    }

    #[test]
    fn jpeg_reads_with_its_size() {
        let dir = scratch_dir("jpeg");
        let path = dir.join("flat.jpg");
        image::RgbImage::from_pixel(16, 8, image::Rgb([200, 40, 40]))
            .save(&path)
            .unwrap();
        let img = read_rgb(&path).unwrap();
        assert_eq!((img.width, img.height), (16, 8));
        let [r, g, b] = img.pixel(5, 5);
        assert!(
            r.abs_diff(200) < 8 && g.abs_diff(40) < 8 && b.abs_diff(40) < 8,
            "{r} {g} {b}"
        );
    }

    #[test]
    fn read_rgb_errors_name_the_file() {
        let dir = scratch_dir("rgb-errors");
        let missing = dir.join("nope.png");
        let err = read_rgb(&missing).unwrap_err();
        assert!(matches!(err, ImageIoError::Io { .. }), "{err}");
        assert!(err.to_string().contains("nope.png"), "{err}");

        let junk = dir.join("junk.png");
        std::fs::write(&junk, b"definitely not an image").unwrap();
        let err = read_rgb(&junk).unwrap_err();
        assert!(matches!(err, ImageIoError::Decode { .. }), "{err}");

        let truncated = dir.join("cut.png");
        let full = std::fs::read(data_file("motorcycle_left.png")).unwrap();
        std::fs::write(&truncated, &full[..full.len() / 2]).unwrap();
        assert!(read_rgb(&truncated).is_err());
    }

    #[test]
    fn constructors_check_lengths() {
        assert!(RgbImage::new(2, 2, vec![0; 12]).is_ok());
        let err = RgbImage::new(2, 2, vec![0; 11]).unwrap_err();
        assert!(err.to_string().contains("11"), "{err}");
        assert!(FloatMap::new(3, 2, vec![0.0; 6]).is_ok());
        assert!(FloatMap::new(3, 2, vec![0.0; 5]).is_err());
        assert!(FloatMap::new(usize::MAX, 2, vec![]).is_err());
        let map = FloatMap::new(2, 1, vec![1.0, 2.0]).unwrap();
        assert_eq!(map.get(1, 0), Some(2.0));
        assert_eq!(map.get(2, 0), None);
        let img = RgbImage::new(1, 1, vec![1, 2, 3]).unwrap();
        assert_eq!(img.get(0, 0), Some([1, 2, 3]));
        assert_eq!(img.get(0, 1), None);
    }

    #[test]
    fn write_map_and_read_disparity_dispatch_on_extension() {
        let dir = scratch_dir("dispatch");
        let map = FloatMap::new(2, 2, vec![1.5, f32::INFINITY, 30.25, 0.5]).unwrap();

        write_map(&dir.join("d.pfm"), &map, Png16Kind::Disparity).unwrap();
        assert!(
            std::fs::read(dir.join("d.pfm"))
                .unwrap()
                .starts_with(b"Pf\n")
        );
        assert_eq!(read_disparity(&dir.join("d.pfm")).unwrap(), map);

        write_map(&dir.join("d.PNG"), &map, Png16Kind::Disparity).unwrap();
        assert!(
            std::fs::read(dir.join("d.PNG"))
                .unwrap()
                .starts_with(b"\x89PNG")
        );
        // All values are multiples of 1/256, so the KITTI encoding is exact.
        assert_eq!(read_disparity(&dir.join("d.PNG")).unwrap(), map);

        for name in ["d.tiff", "noext"] {
            let err = write_map(&dir.join(name), &map, Png16Kind::Disparity).unwrap_err();
            assert!(
                matches!(err, ImageIoError::UnsupportedExtension { .. }),
                "{err}"
            );
            assert!(!dir.join(name).exists());
        }
        let err = read_disparity(&dir.join("d.exr")).unwrap_err();
        assert!(err.to_string().contains("\"exr\""), "{err}");
    }

    #[test]
    fn write_rgb_png_round_trips() {
        let dir = scratch_dir("rgbpng");
        let img = RgbImage::new(2, 1, vec![1, 2, 3, 250, 251, 252]).unwrap();
        write_rgb_png(&dir.join("x.png"), &img).unwrap();
        assert_eq!(read_rgb(&dir.join("x.png")).unwrap(), img);
        let bad = RgbImage {
            width: 3,
            height: 1,
            data: vec![0; 3],
        };
        assert!(matches!(
            write_rgb_png(&dir.join("y.png"), &bad),
            Err(ImageIoError::SizeMismatch { .. })
        ));
        let empty = RgbImage {
            width: 0,
            height: 4,
            data: vec![],
        };
        assert!(matches!(
            write_rgb_png(&dir.join("z.png"), &empty),
            Err(ImageIoError::Encode { .. })
        ));
        let err = write_rgb_png(&dir.join("no/such/dir.png"), &img).unwrap_err();
        assert!(matches!(err, ImageIoError::Io { .. }), "{err}");
    }
}
