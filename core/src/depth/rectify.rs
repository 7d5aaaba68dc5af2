//! Rectification of a raw stereo calibration, the model of OpenCV's
//! `stereoRectify` with `CALIB_ZERO_DISPARITY` (Bouguet's algorithm) and
//! `initUndistortRectifyMap`, plus a bilinear `remap`.
//!
//! [`stereo_rectify`] turns `K1 D1 K2 D2 R T` ([`RawStereoCalibration`],
//! read by [`parse_opencv_raw`](super::calib::parse_opencv_raw)) into the
//! rectifying rotations `R1 R2`, the projections `P1 P2` and the
//! reprojection matrix `Q`, as OpenCV (checked against OpenCV 5.1's numbers
//! in `tests/fixtures/rectify/`):
//!
//! 1. each camera turns by half of `R`, in opposite directions, so both look
//!    the same way; then both turn together so the baseline lies along x
//!    (along y when it is mostly vertical);
//! 2. the rectified focal length is the mean of the cameras' `fy` (`fx` for
//!    a vertical rig), and both principal points are the mean of where the
//!    two images' corners land (zero disparity at infinity);
//! 3. `alpha` scales the focal length: 0 keeps only valid pixels (the
//!    rectified image is filled, some source pixels are lost), 1 keeps every
//!    source pixel (black borders), in between blends the two; negative
//!    (OpenCV's default −1) leaves the focal length of step 2.
//!
//! [`rectify_maps`] gives, for every rectified pixel, where it comes from in
//! the distorted source image (the forward lens model `k1 k2 p1 p2 k3`, so
//! no iteration), and [`remap_bilinear`] samples an image there.

use rayon::prelude::*;

use crate::input::{ImageView, PixelOrder};

pub use super::calib::RawStereoCalibration;
use super::calib::RectifiedRig;

type M3 = [[f64; 3]; 3];
type V3 = [f64; 3];

/// One camera of the pair.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Camera {
    /// The first camera (`K1 D1`, `R1 P1`).
    Left,
    /// The second camera (`K2 D2`, `R2 P2`).
    Right,
}

impl std::fmt::Display for Camera {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Camera::Left => "left",
            Camera::Right => "right",
        })
    }
}

/// Why a calibration cannot be rectified, or an image remapped.
#[derive(Debug, thiserror::Error)]
pub enum RectifyError {
    #[error("the {camera} camera matrix is invalid: {reason}")]
    CameraMatrix { camera: Camera, reason: String },
    #[error("the {camera} camera's distortion coefficients must be finite")]
    Distortion { camera: Camera },
    #[error("R is not a rotation: {0}")]
    NotARotation(String),
    #[error("T must be finite and not zero (the cameras' centres coincide)")]
    Baseline,
    #[error("alpha must be in [0, 1] or negative (OpenCV's default), not {0}")]
    Alpha(f64),
    #[error("the image size {width} × {height} is too small to rectify")]
    ImageSize { width: usize, height: usize },
    #[error("the rectification is degenerate: {0}")]
    Degenerate(&'static str),
    #[error(
        "the rig is rectified vertically (its baseline is mostly along y); depth needs a horizontal one"
    )]
    Vertical,
    #[error("the left camera must be the left one (rectified Tx < 0), Tx is {0}")]
    Swapped(f64),
    #[error("{channels} channels per pixel: remap takes 1 (gray) to 4")]
    Channels { channels: usize },
    #[error("the image has {got} bytes, {width} × {height} × {channels} is {expected}")]
    ImageLength {
        width: usize,
        height: usize,
        channels: usize,
        expected: usize,
        got: usize,
    },
    #[error("the remap table has {got} entries, {width} × {height} is {expected}")]
    TableLength {
        width: usize,
        height: usize,
        expected: usize,
        got: usize,
    },
    #[error("the left and right remap tables differ in size: {left:?} and {right:?}")]
    PairSize {
        left: (usize, usize),
        right: (usize, usize),
    },
    #[error(transparent)]
    View(#[from] crate::input::ViewError),
}

/// The outputs of [`stereo_rectify`], as OpenCV's `stereoRectify`, plus the
/// inputs [`rectify_maps`] needs.
#[derive(Debug, Clone, PartialEq)]
pub struct Rectification {
    /// Rotation of the left camera's frame into the rectified one.
    pub r1: M3,
    /// Rotation of the right camera's frame into the rectified one.
    pub r2: M3,
    /// Left rectified projection `[f 0 cx 0; 0 f cy 0; 0 0 1 0]`.
    pub p1: [[f64; 4]; 3],
    /// Right rectified projection, `P2[0][3] = Tx·f` (`P2[1][3] = Ty·f` for
    /// a vertical rig).
    pub p2: [[f64; 4]; 3],
    /// Disparity-to-depth matrix (OpenCV's `Q`).
    pub q: [[f64; 4]; 4],
    /// The image size, `(width, height)`.
    pub size: (usize, usize),
    /// Whether the baseline is vertical (rectified along y).
    pub vertical: bool,
    raw: RawStereoCalibration,
}

/// For every pixel of a rectified image, where to sample the source image
/// (as `initUndistortRectifyMap` with `CV_32FC1`), row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct RemapTable {
    /// Width of the rectified (output) image.
    pub width: usize,
    /// Height of the rectified (output) image.
    pub height: usize,
    /// Source column of each output pixel (pixel centres at integers).
    pub map_x: Vec<f32>,
    /// Source row of each output pixel.
    pub map_y: Vec<f32>,
}

/// How far `R` may be from orthonormal (`‖RᵀR − I‖∞`, `|det R − 1|`):
/// calibrations written with 6 to 9 significant digits pass.
const ROTATION_TOLERANCE: f64 = 1e-5;

/// The fixed-point iterations of `undistort_point`: OpenCV's
/// `undistortPoints` default, so the principal points and the `alpha`
/// rectangles land where OpenCV's do even where 5 rounds have not
/// converged (strong distortion at the corners).
const UNDISTORT_ITERATIONS: usize = 5;

/// The grid (per side) of source points whose rectified positions bound
/// the valid and the whole image for `alpha`.
const RECT_GRID: usize = 9;

/// Rectifies a raw calibration for images of `size = (width, height)`
/// (OpenCV's `stereoRectify` with `flags = CALIB_ZERO_DISPARITY` and
/// `newImageSize = imageSize`). `alpha`: 0 crops to valid pixels only, 1
/// keeps all source pixels, values between blend, negative keeps the
/// unscaled focal length (OpenCV's default −1); see the module.
pub fn stereo_rectify(
    raw: &RawStereoCalibration,
    size: (usize, usize),
    alpha: f64,
) -> Result<Rectification, RectifyError> {
    let (w, h) = size;
    if w < 2 || h < 2 {
        return Err(RectifyError::ImageSize {
            width: w,
            height: h,
        });
    }
    if alpha.is_nan() || alpha > 1.0 {
        return Err(RectifyError::Alpha(alpha));
    }
    check_camera(&raw.k1, &raw.d1, Camera::Left)?;
    check_camera(&raw.k2, &raw.d2, Camera::Right)?;
    check_rotation(&raw.r)?;
    let tnorm = norm(raw.t);
    if !(tnorm.is_finite() && tnorm > 0.0) {
        return Err(RectifyError::Baseline);
    }

    // Half of R for each camera, in opposite senses, so the two image
    // planes become parallel with the least turning of either.
    let half = rodrigues(scale(log_rotation(&raw.r), -0.5));
    let t = mul_v(&half, raw.t);
    let idx = if t[0].abs() > t[1].abs() { 0 } else { 1 };
    // Then a common turn that brings the baseline onto the x (or y) axis.
    let c = t[idx];
    let mut axis = [0.0; 3];
    axis[idx] = if c > 0.0 { 1.0 } else { -1.0 };
    let mut ww = cross(t, axis);
    let nw = norm(ww);
    if nw > 0.0 {
        ww = scale(ww, (c.abs() / norm(t)).clamp(-1.0, 1.0).acos() / nw);
    }
    let wr = rodrigues(ww);
    let r1 = mul(&wr, &transpose(&half));
    let r2 = mul(&wr, &half);
    let t = mul_v(&r2, raw.t);

    // One focal length for both: the mean of the focal lengths across the
    // baseline, which is what OpenCV 5.1 computes (the fixture pins it).
    let other = idx ^ 1;
    let mut f = 0.5 * (raw.k1[other][other] + raw.k2[other][other]);

    // Principal points: centre each image's four corners, rectified; then
    // one point for both (CALIB_ZERO_DISPARITY: no disparity at infinity).
    let (nx, ny) = (w as f64, h as f64);
    let centre = |k: &M3, d: &[f64; 5], r: &M3| -> [f64; 2] {
        let mut avg = [0.0; 2];
        for (u, v) in [
            (0.0, 0.0),
            (nx - 1.0, 0.0),
            (0.0, ny - 1.0),
            (nx - 1.0, ny - 1.0),
        ] {
            let (x, y) = undistort_point(k, d, u, v);
            let p = mul_v(r, [x, y, 1.0]);
            avg[0] += 0.25 * f * p[0] / p[2];
            avg[1] += 0.25 * f * p[1] / p[2];
        }
        [(nx - 1.0) / 2.0 - avg[0], (ny - 1.0) / 2.0 - avg[1]]
    };
    let c1 = centre(&raw.k1, &raw.d1, &r1);
    let c2 = centre(&raw.k2, &raw.d2, &r2);
    let cc = [0.5 * (c1[0] + c2[0]), 0.5 * (c1[1] + c2[1])];
    if !(cc[0].is_finite() && cc[1].is_finite()) {
        return Err(RectifyError::Degenerate(
            "the image corners do not land in front of the rectified cameras",
        ));
    }

    if alpha >= 0.0 {
        // Scale f so the valid area (inner rectangle, alpha 0) or the whole
        // image (outer rectangle, alpha 1) just spans the rectified image.
        let pk = |f: f64| [[f, 0.0, cc[0]], [0.0, f, cc[1]], [0.0, 0.0, 1.0]];
        let p = pk(f);
        let (in1, out1) = rectangles(&raw.k1, &raw.d1, &r1, &p, size);
        let (in2, out2) = rectangles(&raw.k2, &raw.d2, &r2, &p, size);
        // How much f must grow so that a rectangle's side reaches the
        // image's side (the image's last pixel is w − 1, h − 1).
        let reach = |r: &Rect| {
            [
                cc[0] / (cc[0] - r.x0),
                cc[1] / (cc[1] - r.y0),
                (nx - 1.0 - cc[0]) / (r.x1 - cc[0]),
                (ny - 1.0 - cc[1]) / (r.y1 - cc[1]),
            ]
        };
        let s0 = reach(&in1)
            .into_iter()
            .chain(reach(&in2))
            .fold(f64::NEG_INFINITY, f64::max);
        let s1 = reach(&out1)
            .into_iter()
            .chain(reach(&out2))
            .fold(f64::INFINITY, f64::min);
        let s = s0 * (1.0 - alpha) + s1 * alpha;
        if !(s.is_finite() && s > 0.0) {
            return Err(RectifyError::Degenerate(
                "the valid image area does not surround the principal point",
            ));
        }
        f *= s;
    }

    let proj = |tx: f64| {
        let mut p = [
            [f, 0.0, cc[0], 0.0],
            [0.0, f, cc[1], 0.0],
            [0.0, 0.0, 1.0, 0.0],
        ];
        p[idx][3] = tx * f;
        p
    };
    let p1 = proj(0.0);
    let p2 = proj(t[idx]);
    // Zero disparity: both principal points equal, so Q[3][3] = 0.
    let q = [
        [1.0, 0.0, 0.0, -cc[0]],
        [0.0, 1.0, 0.0, -cc[1]],
        [0.0, 0.0, 0.0, f],
        [0.0, 0.0, -1.0 / t[idx], 0.0],
    ];
    let out = Rectification {
        r1,
        r2,
        p1,
        p2,
        q,
        size,
        vertical: idx == 1,
        raw: *raw,
    };
    if !out.all_finite() {
        return Err(RectifyError::Degenerate("a matrix is not finite"));
    }
    Ok(out)
}

impl Rectification {
    /// The rectified rig depth works with (left camera's `P1`, baseline
    /// `−Tx`, no disparity offset). Vertical rigs and swapped cameras are
    /// refused: disparities are taken along +x from left to right.
    pub fn rig(&self) -> Result<RectifiedRig, RectifyError> {
        if self.vertical {
            return Err(RectifyError::Vertical);
        }
        let f = self.p1[0][0];
        let tx = self.p2[0][3] / self.p2[0][0];
        // NaN cannot reach here (`all_finite`), but refuse it all the same.
        if tx.is_nan() || tx >= 0.0 {
            return Err(RectifyError::Swapped(tx));
        }
        Ok(RectifiedRig {
            focal_px: f,
            cx: self.p1[0][2],
            cy: self.p1[1][2],
            baseline_m: -tx,
            doffs: self.p2[0][2] - self.p1[0][2],
            size: Some(self.size),
        })
    }

    fn all_finite(&self) -> bool {
        let m = self.r1.iter().chain(&self.r2).flatten();
        let p = self.p1.iter().chain(&self.p2).flatten();
        m.chain(p)
            .chain(self.q.iter().flatten())
            .all(|v| v.is_finite())
    }
}

/// The map from each pixel of camera `which`'s rectified image of `size`
/// to its source pixel (OpenCV's `initUndistortRectifyMap` with `R1, P1` or
/// `R2, P2`, `CV_32FC1`). Skew in `K` is honoured (OpenCV's map ignores it;
/// calibrations almost always have none).
pub fn rectify_maps(rect: &Rectification, which: Camera, size: (usize, usize)) -> RemapTable {
    let (k, d, r, p) = match which {
        Camera::Left => (&rect.raw.k1, &rect.raw.d1, &rect.r1, &rect.p1),
        Camera::Right => (&rect.raw.k2, &rect.raw.d2, &rect.r2, &rect.p2),
    };
    let p3 = [
        [p[0][0], p[0][1], p[0][2]],
        [p[1][0], p[1][1], p[1][2]],
        [p[2][0], p[2][1], p[2][2]],
    ];
    // Rectified pixel → ray in the source camera's frame: (P·R)⁻¹ = Rᵀ·P⁻¹
    // (R is a rotation; P's 3×3 part is upper triangular with f > 0).
    let back = mul(&transpose(r), &inverse_upper(&p3));
    let (w, h) = size;
    let mut map_x = vec![0.0f32; w * h];
    let mut map_y = vec![0.0f32; w * h];
    if w > 0 {
        map_x
            .par_chunks_mut(w)
            .zip(map_y.par_chunks_mut(w))
            .enumerate()
            .for_each(|(v, (mx, my))| {
                for (u, (ox, oy)) in mx.iter_mut().zip(my.iter_mut()).enumerate() {
                    let ray = mul_v(&back, [u as f64, v as f64, 1.0]);
                    let (sx, sy) = distort_project(k, d, ray[0] / ray[2], ray[1] / ray[2]);
                    *ox = sx as f32;
                    *oy = sy as f32;
                }
            });
    }
    RemapTable {
        width: w,
        height: h,
        map_x,
        map_y,
    }
}

/// Samples `src` (`width × height`, `channels` interleaved bytes per pixel:
/// 1 gray, 3 RGB, …) at every entry of `table`, bilinearly; neighbours
/// outside the image count as 0, as OpenCV's `remap` with `INTER_LINEAR`
/// and `BORDER_CONSTANT` (but in floating point, not its 1/32-pixel fixed
/// point). Returns a `table.width × table.height` image.
pub fn remap_bilinear(
    src: &[u8],
    channels: usize,
    width: usize,
    height: usize,
    table: &RemapTable,
) -> Result<Vec<u8>, RectifyError> {
    if !(1..=4).contains(&channels) {
        return Err(RectifyError::Channels { channels });
    }
    let expected = width * height * channels;
    if src.len() != expected {
        return Err(RectifyError::ImageLength {
            width,
            height,
            channels,
            expected,
            got: src.len(),
        });
    }
    let n = table.width * table.height;
    if table.map_x.len() != n || table.map_y.len() != n {
        return Err(RectifyError::TableLength {
            width: table.width,
            height: table.height,
            expected: n,
            got: table.map_x.len().min(table.map_y.len()),
        });
    }
    let mut out = vec![0u8; n * channels];
    if n == 0 {
        return Ok(out);
    }
    let row = table.width * channels;
    out.par_chunks_mut(row).enumerate().for_each(|(v, line)| {
        let maps = table.map_x[v * table.width..]
            .iter()
            .zip(&table.map_y[v * table.width..]);
        match channels {
            1 => remap_row::<1>(src, width, height, maps, line),
            3 => remap_row::<3>(src, width, height, maps, line),
            _ => {
                for (px, (&mx, &my)) in line.chunks_exact_mut(channels).zip(maps) {
                    sample(src, channels, width, height, mx, my, px);
                }
            }
        }
    });
    Ok(out)
}

/// A remapped image: packed rows in the source view's pixel order.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RemappedImage {
    pub width: usize,
    pub height: usize,
    pub format: PixelOrder,
    pub data: Vec<u8>,
}

impl RemappedImage {
    /// A view of it, for the engines.
    pub fn view(&self) -> ImageView<'_> {
        ImageView {
            width: self.width,
            height: self.height,
            row_stride: self.width * self.format.bytes_per_pixel(),
            format: self.format,
            data: &self.data,
        }
    }
}

/// `view` sampled at every entry of `table` ([`remap_bilinear`]) in its own
/// pixel order. Packed rows are read in place; padded ones are packed first.
pub fn remap_view(view: ImageView<'_>, table: &RemapTable) -> Result<RemappedImage, RectifyError> {
    view.check()?;
    let channels = view.format.bytes_per_pixel();
    let row = view.width * channels;
    let packed: std::borrow::Cow<'_, [u8]> = if view.row_stride == row {
        view.data[..row * view.height].into()
    } else {
        let mut packed = Vec::with_capacity(row * view.height);
        for y in 0..view.height {
            let start = y * view.row_stride;
            packed.extend_from_slice(&view.data[start..start + row]);
        }
        packed.into()
    };
    let data = remap_bilinear(&packed, channels, view.width, view.height, table)?;
    Ok(RemappedImage {
        width: table.width,
        height: table.height,
        format: view.format,
        data,
    })
}

/// Both views of a pair remapped with their tables (left, right), side by
/// side on the thread pool.
pub fn remap_pair(
    left: ImageView<'_>,
    right: ImageView<'_>,
    tables: [&RemapTable; 2],
) -> Result<(RemappedImage, RemappedImage), RectifyError> {
    let [lt, rt] = tables;
    if (lt.width, lt.height) != (rt.width, rt.height) {
        return Err(RectifyError::PairSize {
            left: (lt.width, lt.height),
            right: (rt.width, rt.height),
        });
    }
    let (l, r) = rayon::join(|| remap_view(left, lt), || remap_view(right, rt));
    Ok((l?, r?))
}

/// One output row of `C`-channel pixels. Samples whose four neighbours are
/// all inside take a fast path with the same sum in the same order as
/// [`sample`] (so the same bytes); the others go through it.
fn remap_row<'a, const C: usize>(
    src: &[u8],
    width: usize,
    height: usize,
    maps: impl Iterator<Item = (&'a f32, &'a f32)>,
    line: &mut [u8],
) {
    let (wmax, hmax) = (width as f32 - 1.0, height as f32 - 1.0);
    for (px, (&x, &y)) in line.chunks_exact_mut(C).zip(maps) {
        // x0 + 1 < width and y0 + 1 < height (false for NaN).
        if !(x >= 0.0 && y >= 0.0 && x < wmax && y < hmax) {
            sample(src, C, width, height, x, y, px);
            continue;
        }
        // Non-negative here: truncation is the floor, without a libm call
        // (baseline x86-64 has no rounding instruction).
        let (x0, y0) = (x as usize, y as usize);
        let (ax, ay) = (x - x0 as f32, y - y0 as f32);
        let at = (y0 * width + x0) * C;
        let below = at + width * C;
        let (top, bottom) = (&src[at..at + 2 * C], &src[below..below + 2 * C]);
        let weights = [
            (1.0 - ax) * (1.0 - ay),
            ax * (1.0 - ay),
            (1.0 - ax) * ay,
            ax * ay,
        ];
        for (c, o) in px.iter_mut().enumerate() {
            let taps = [top[c], top[C + c], bottom[c], bottom[C + c]];
            // A zero weight adds +0 to a sum that is ≥ +0: skipping it, as
            // `sample` does, gives the same bits.
            let mut acc = 0.0f32;
            for (w, t) in weights.iter().zip(taps) {
                acc += w * f32::from(t);
            }
            // acc ≥ 0: the saturating cast is floor and clamp in one.
            *o = (acc + 0.5) as u8;
        }
    }
}

/// One bilinear sample at `(x, y)` into `px` (left 0 where it is far out).
fn sample(src: &[u8], channels: usize, width: usize, height: usize, x: f32, y: f32, px: &mut [u8]) {
    // Beyond one pixel outside every neighbour is 0: skip (also NaN).
    let inside = x > -1.0 && y > -1.0 && x < width as f32 && y < height as f32;
    if !inside {
        return;
    }
    let (x0, y0) = (x.floor(), y.floor());
    let (ax, ay) = (x - x0, y - y0);
    let (x0, y0) = (x0 as isize, y0 as isize);
    let mut acc = [0.0f32; 4];
    for (dy, wy) in [(0, 1.0 - ay), (1, ay)] {
        for (dx, wx) in [(0, 1.0 - ax), (1, ax)] {
            let (sx, sy) = (x0 + dx, y0 + dy);
            let weight = wx * wy;
            if weight == 0.0 || sx < 0 || sy < 0 {
                continue;
            }
            let (sx, sy) = (sx as usize, sy as usize);
            if sx >= width || sy >= height {
                continue;
            }
            let at = (sy * width + sx) * channels;
            for (a, &s) in acc.iter_mut().zip(&src[at..at + channels]) {
                *a += weight * f32::from(s);
            }
        }
    }
    for (o, a) in px.iter_mut().zip(acc) {
        *o = (a + 0.5).floor().clamp(0.0, 255.0) as u8;
    }
}

/// Axis-aligned bounds of a rectified image's valid (inner) or whole
/// (outer) area.
struct Rect {
    x0: f64,
    y0: f64,
    x1: f64,
    y1: f64,
}

/// Where a grid over the source image lands once rectified with `r` and
/// `p`: the largest rectangle inside its border (inner) and the smallest
/// around all of it (outer).
fn rectangles(k: &M3, d: &[f64; 5], r: &M3, p: &M3, (w, h): (usize, usize)) -> (Rect, Rect) {
    let pr = mul(p, r);
    let mut inner = Rect {
        x0: f64::NEG_INFINITY,
        y0: f64::NEG_INFINITY,
        x1: f64::INFINITY,
        y1: f64::INFINITY,
    };
    let mut outer = Rect {
        x0: f64::INFINITY,
        y0: f64::INFINITY,
        x1: f64::NEG_INFINITY,
        y1: f64::NEG_INFINITY,
    };
    let last = RECT_GRID - 1;
    for gy in 0..RECT_GRID {
        for gx in 0..RECT_GRID {
            // From the first pixel's centre to the last's, as OpenCV 5.1
            // (the fixture's alpha 0 case tells the two apart).
            let u = (gx * (w - 1)) as f64 / last as f64;
            let v = (gy * (h - 1)) as f64 / last as f64;
            let (x, y) = undistort_point(k, d, u, v);
            let q = mul_v(&pr, [x, y, 1.0]);
            let (qx, qy) = (q[0] / q[2], q[1] / q[2]);
            outer.x0 = outer.x0.min(qx);
            outer.x1 = outer.x1.max(qx);
            outer.y0 = outer.y0.min(qy);
            outer.y1 = outer.y1.max(qy);
            if gx == 0 {
                inner.x0 = inner.x0.max(qx);
            }
            if gx == last {
                inner.x1 = inner.x1.min(qx);
            }
            if gy == 0 {
                inner.y0 = inner.y0.max(qy);
            }
            if gy == last {
                inner.y1 = inner.y1.min(qy);
            }
        }
    }
    (inner, outer)
}

/// Distorted normalised coordinates of an undistorted ray `(x, y, 1)`,
/// projected with `K`: the forward lens model.
fn distort_project(k: &M3, d: &[f64; 5], x: f64, y: f64) -> (f64, f64) {
    let [k1, k2, p1, p2, k3] = *d;
    let r2 = x * x + y * y;
    let radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
    let xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x);
    let yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y;
    (
        k[0][0] * xd + k[0][1] * yd + k[0][2],
        k[1][1] * yd + k[1][2],
    )
}

/// Undistorted normalised coordinates of source pixel `(u, v)`: the
/// fixed-point inversion of the lens model, as `undistortPoints`.
fn undistort_point(k: &M3, d: &[f64; 5], u: f64, v: f64) -> (f64, f64) {
    let [k1, k2, p1, p2, k3] = *d;
    let y0 = (v - k[1][2]) / k[1][1];
    let x0 = (u - k[0][2] - k[0][1] * y0) / k[0][0];
    let (mut x, mut y) = (x0, y0);
    for _ in 0..UNDISTORT_ITERATIONS {
        let r2 = x * x + y * y;
        let inv = 1.0 / (1.0 + r2 * (k1 + r2 * (k2 + r2 * k3)));
        if inv < 0.0 {
            // Past the fold of the radial model: no sensible inverse.
            return (x0, y0);
        }
        let dx = 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x);
        let dy = p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y;
        x = (x0 - dx) * inv;
        y = (y0 - dy) * inv;
    }
    (x, y)
}

fn check_camera(k: &M3, d: &[f64; 5], camera: Camera) -> Result<(), RectifyError> {
    let bad = |reason: &str| RectifyError::CameraMatrix {
        camera,
        reason: reason.into(),
    };
    if !k.iter().flatten().all(|v| v.is_finite()) {
        return Err(bad("not finite"));
    }
    if !(k[0][0] > 0.0 && k[1][1] > 0.0) {
        return Err(bad("the focal lengths fx, fy must be positive"));
    }
    if k[1][0] != 0.0 || k[2][0] != 0.0 || k[2][1] != 0.0 || (k[2][2] - 1.0).abs() > 1e-12 {
        return Err(bad("the last two rows must be [0 fy cy; 0 0 1]"));
    }
    if !d.iter().all(|v| v.is_finite()) {
        return Err(RectifyError::Distortion { camera });
    }
    Ok(())
}

fn check_rotation(r: &M3) -> Result<(), RectifyError> {
    if !r.iter().flatten().all(|v| v.is_finite()) {
        return Err(RectifyError::NotARotation("not finite".into()));
    }
    let rtr = mul(&transpose(r), r);
    let off = (0..3)
        .flat_map(|i| (0..3).map(move |j| (i, j)))
        .map(|(i, j)| (rtr[i][j] - f64::from(u8::from(i == j))).abs())
        .fold(0.0, f64::max);
    if off > ROTATION_TOLERANCE {
        return Err(RectifyError::NotARotation(format!(
            "RᵀR is {off:.2e} from the identity"
        )));
    }
    let det = det(r);
    if (det - 1.0).abs() > ROTATION_TOLERANCE {
        return Err(RectifyError::NotARotation(format!(
            "its determinant is {det}, not 1"
        )));
    }
    Ok(())
}

/// The rotation of angle `‖v‖` about `v` (Rodrigues' formula).
fn rodrigues(v: V3) -> M3 {
    let theta = norm(v);
    let mut r = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    if theta < 1e-300 {
        return r;
    }
    let a = scale(v, 1.0 / theta);
    let (s, c) = theta.sin_cos();
    let skew = [[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]];
    for i in 0..3 {
        for j in 0..3 {
            r[i][j] = c * r[i][j] + (1.0 - c) * a[i] * a[j] + s * skew[i][j];
        }
    }
    r
}

/// The rotation vector of a rotation matrix (inverse of [`rodrigues`]).
fn log_rotation(r: &M3) -> V3 {
    let w = [r[2][1] - r[1][2], r[0][2] - r[2][0], r[1][0] - r[0][1]];
    let cos = ((r[0][0] + r[1][1] + r[2][2] - 1.0) / 2.0).clamp(-1.0, 1.0);
    let sin = 0.5 * norm(w);
    let theta = sin.atan2(cos);
    if sin > 1e-5 {
        return scale(w, theta / (2.0 * sin));
    }
    if cos > 0.0 {
        // θ ≈ 0: θ / (2 sin θ) → 1/2.
        return scale(w, 0.5);
    }
    // θ ≈ π: the axis from R = 2aaᵀ − I, signs from the off-diagonal.
    let mut a = [0.0; 3];
    for (i, ai) in a.iter_mut().enumerate() {
        *ai = ((r[i][i] + 1.0) / 2.0).max(0.0).sqrt();
    }
    let big = (0..3).fold(0, |b, i| if a[i] > a[b] { i } else { b });
    for i in 0..3 {
        if i != big && r[big][i] + r[i][big] < 0.0 {
            a[i] = -a[i];
        }
    }
    scale(a, theta / norm(a).max(1e-300))
}

fn mul(a: &M3, b: &M3) -> M3 {
    let mut c = [[0.0; 3]; 3];
    for (i, row) in c.iter_mut().enumerate() {
        for (j, cij) in row.iter_mut().enumerate() {
            *cij = (0..3).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    c
}

fn mul_v(a: &M3, v: V3) -> V3 {
    [0, 1, 2].map(|i| a[i][0] * v[0] + a[i][1] * v[1] + a[i][2] * v[2])
}

fn transpose(a: &M3) -> M3 {
    [0, 1, 2].map(|i| [a[0][i], a[1][i], a[2][i]])
}

fn det(a: &M3) -> f64 {
    a[0][0] * (a[1][1] * a[2][2] - a[1][2] * a[2][1])
        - a[0][1] * (a[1][0] * a[2][2] - a[1][2] * a[2][0])
        + a[0][2] * (a[1][0] * a[2][1] - a[1][1] * a[2][0])
}

/// The inverse of `[f s cx; 0 f cy; 0 0 1]`-shaped matrices (upper
/// triangular, unit last row), exactly.
fn inverse_upper(p: &M3) -> M3 {
    let (a, b, c, d, e) = (p[0][0], p[0][1], p[0][2], p[1][1], p[1][2]);
    [
        [1.0 / a, -b / (a * d), (b * e - c * d) / (a * d)],
        [0.0, 1.0 / d, -e / d],
        [0.0, 0.0, 1.0],
    ]
}

fn cross(a: V3, b: V3) -> V3 {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

fn norm(v: V3) -> f64 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

fn scale(v: V3, s: f64) -> V3 {
    v.map(|x| x * s)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]

    use super::*;
    use crate::depth::calib::parse_opencv_raw;
    use serde_json::Value;

    /// OpenCV's numbers (bench/rectify-reference/make_reference.py).
    fn fixture() -> Value {
        let path = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/tests/fixtures/rectify/reference.json"
        );
        serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
    }

    fn rows(v: &Value) -> Vec<Vec<f64>> {
        v.as_array()
            .unwrap()
            .iter()
            .map(|r| {
                r.as_array()
                    .unwrap()
                    .iter()
                    .map(|x| x.as_f64().unwrap())
                    .collect()
            })
            .collect()
    }

    fn m3(v: &Value) -> M3 {
        let r = rows(v);
        [0, 1, 2].map(|i| [r[i][0], r[i][1], r[i][2]])
    }

    fn numbers(v: &Value) -> Vec<f64> {
        v.as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect()
    }

    fn raw_of(case: &Value) -> RawStereoCalibration {
        let d = |v: &Value| {
            let mut d = [0.0; 5];
            for (s, c) in d.iter_mut().zip(numbers(v)) {
                *s = c;
            }
            d
        };
        let t = numbers(&case["T"]);
        RawStereoCalibration {
            k1: m3(&case["K1"]),
            d1: d(&case["D1"]),
            k2: m3(&case["K2"]),
            d2: d(&case["D2"]),
            r: m3(&case["R"]),
            t: [t[0], t[1], t[2]],
            size: None,
        }
    }

    fn max_diff<'a>(ours: impl IntoIterator<Item = &'a f64>, theirs: &[Vec<f64>]) -> f64 {
        ours.into_iter()
            .zip(theirs.iter().flatten())
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max)
    }

    /// Rotations within 1e-9, P and Q within 1e-4 (f, cx, cy, Tx·f are
    /// hundreds: OpenCV computes the corner points in f32).
    #[test]
    fn matrices_match_opencv() {
        let fx = fixture();
        let size = (
            fx["width"].as_u64().unwrap() as usize,
            fx["height"].as_u64().unwrap() as usize,
        );
        for case in fx["cases"].as_array().unwrap() {
            let raw = raw_of(case);
            for res in case["results"].as_array().unwrap() {
                let alpha = res["alpha"].as_f64().unwrap();
                let ours = stereo_rectify(&raw, size, alpha).unwrap();
                let name = case["name"].as_str().unwrap();
                let er = max_diff(ours.r1.iter().flatten(), &rows(&res["R1"]))
                    .max(max_diff(ours.r2.iter().flatten(), &rows(&res["R2"])));
                let ep = max_diff(ours.p1.iter().flatten(), &rows(&res["P1"]))
                    .max(max_diff(ours.p2.iter().flatten(), &rows(&res["P2"])));
                let eq = max_diff(ours.q.iter().flatten(), &rows(&res["Q"]));
                println!("{name} alpha {alpha}: |ΔR| {er:.2e} |ΔP| {ep:.2e} |ΔQ| {eq:.2e}");
                assert!(er < 1e-9, "{name} alpha {alpha}: R off by {er}");
                assert!(ep < 1e-4, "{name} alpha {alpha}: P off by {ep}");
                assert!(eq < 1e-4, "{name} alpha {alpha}: Q off by {eq}");
            }
        }
    }

    /// Every sampled map value within 0.05 px of OpenCV's.
    #[test]
    fn maps_match_opencv() {
        let fx = fixture();
        let size = (
            fx["width"].as_u64().unwrap() as usize,
            fx["height"].as_u64().unwrap() as usize,
        );
        let xs: Vec<usize> = numbers(&fx["xs"]).iter().map(|&x| x as usize).collect();
        let ys: Vec<usize> = numbers(&fx["ys"]).iter().map(|&y| y as usize).collect();
        for case in fx["cases"].as_array().unwrap() {
            let raw = raw_of(case);
            for res in case["results"].as_array().unwrap() {
                let alpha = res["alpha"].as_f64().unwrap();
                let rect = stereo_rectify(&raw, size, alpha).unwrap();
                for (cam, which) in [("left", Camera::Left), ("right", Camera::Right)] {
                    let table = rectify_maps(&rect, which, size);
                    let mx = rows(&res["maps"][cam]["map_x"]);
                    let my = rows(&res["maps"][cam]["map_y"]);
                    let mut worst: f64 = 0.0;
                    for (j, &y) in ys.iter().enumerate() {
                        for (i, &x) in xs.iter().enumerate() {
                            let at = y * size.0 + x;
                            let dx = (f64::from(table.map_x[at]) - mx[j][i]).abs();
                            let dy = (f64::from(table.map_y[at]) - my[j][i]).abs();
                            worst = worst.max(dx).max(dy);
                        }
                    }
                    let name = case["name"].as_str().unwrap();
                    println!("{name} alpha {alpha} {cam}: max map error {worst:.2e} px");
                    assert!(worst <= 0.05, "{name} alpha {alpha} {cam}: {worst} px");
                }
            }
        }
    }

    /// A table that samples at the given points, one row.
    fn table(points: &[(f32, f32)]) -> RemapTable {
        RemapTable {
            width: points.len(),
            height: 1,
            map_x: points.iter().map(|p| p.0).collect(),
            map_y: points.iter().map(|p| p.1).collect(),
        }
    }

    /// A 4 × 3 RGB image whose every byte differs.
    fn image() -> Vec<u8> {
        (0..4 * 3 * 3).map(|i| (i * 7 % 251) as u8).collect()
    }

    #[test]
    fn remap_at_integer_positions_copies_the_source() {
        let src = image();
        let points: Vec<(f32, f32)> = (0..3)
            .flat_map(|y| (0..4).map(move |x| (x as f32, y as f32)))
            .collect();
        let out = remap_bilinear(&src, 3, 4, 3, &table(&points)).unwrap();
        assert_eq!(out, src);
        // Gray, one pixel.
        let gray: Vec<u8> = (0..12).map(|i| 20 * i as u8).collect();
        let out = remap_bilinear(&gray, 1, 4, 3, &table(&[(2.0, 1.0)])).unwrap();
        assert_eq!(out, [gray[6]]);
    }

    #[test]
    fn remap_interpolates_bilinearly_and_borders_are_zero() {
        let src = image();
        let px = |x: usize, y: usize, c: usize| f32::from(src[(y * 4 + x) * 3 + c]);
        // (1.5, 0.5): the mean of the four neighbours; (2.25, 1.0): 3:1
        // between columns 2 and 3.
        let out = remap_bilinear(&src, 3, 4, 3, &table(&[(1.5, 0.5), (2.25, 1.0)])).unwrap();
        for c in 0..3 {
            let mean = (px(1, 0, c) + px(2, 0, c) + px(1, 1, c) + px(2, 1, c)) / 4.0;
            assert_eq!(out[c], (mean + 0.5).floor() as u8, "channel {c}");
            let lerp = 0.75 * px(2, 1, c) + 0.25 * px(3, 1, c);
            assert_eq!(out[3 + c], (lerp + 0.5).floor() as u8, "channel {c}");
        }
        // Half a pixel left of the image: half the edge pixel (the outside
        // neighbour is 0); far out or NaN: 0.
        let out = remap_bilinear(
            &src,
            3,
            4,
            3,
            &table(&[(-0.5, 0.0), (9.0, 1.0), (f32::NAN, 0.0)]),
        )
        .unwrap();
        for (c, &o) in out[..3].iter().enumerate() {
            assert_eq!(o, (px(0, 0, c) / 2.0 + 0.5).floor() as u8);
        }
        assert_eq!(&out[3..], &[0; 6]);
        // Wrong lengths are errors, not panics.
        assert!(matches!(
            remap_bilinear(&src[1..], 3, 4, 3, &table(&[(0.0, 0.0)])),
            Err(RectifyError::ImageLength { .. })
        ));
        assert!(matches!(
            remap_bilinear(&src, 0, 4, 3, &table(&[(0.0, 0.0)])),
            Err(RectifyError::Channels { .. })
        ));
    }

    #[test]
    fn the_fast_path_gives_the_bytes_of_the_general_one() {
        // Positions all over a 9 × 7 image and around it, edges included.
        let (w, h) = (9usize, 7usize);
        let mut points = Vec::new();
        for i in 0..400 {
            let x = (i * 37 % 113) as f32 * 0.0973 - 1.3;
            let y = (i * 53 % 101) as f32 * 0.0851 - 1.2;
            points.push((x, y));
        }
        points.extend([
            (0.0, 0.0),
            (8.0, 6.0),
            (7.999, 5.999),
            (7.5, 0.0),
            (0.0, 5.5),
        ]);
        let t = table(&points);
        for channels in [1usize, 3] {
            let src: Vec<u8> = (0..w * h * channels)
                .map(|i| (i * 89 % 256) as u8)
                .collect();
            let fast = remap_bilinear(&src, channels, w, h, &t).unwrap();
            let mut general = vec![0u8; points.len() * channels];
            for (px, &(x, y)) in general.chunks_exact_mut(channels).zip(&points) {
                sample(&src, channels, w, h, x, y, px);
            }
            assert_eq!(fast, general, "{channels} channel(s)");
        }
    }

    fn simple_raw() -> RawStereoCalibration {
        let k = [[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]];
        RawStereoCalibration {
            k1: k,
            d1: [-0.1, 0.01, 0.0, 0.0, 0.0],
            k2: k,
            d2: [0.0; 5],
            r: rodrigues([0.0, 0.01, 0.0]),
            t: [-0.1, 0.0, 0.0],
            size: None,
        }
    }

    #[test]
    fn invalid_calibrations_are_typed_errors() {
        let size = (640, 480);
        assert!(stereo_rectify(&simple_raw(), size, 0.0).is_ok());
        let mut zero_f = simple_raw();
        zero_f.k2[0][0] = 0.0;
        assert!(matches!(
            stereo_rectify(&zero_f, size, 0.0),
            Err(RectifyError::CameraMatrix {
                camera: Camera::Right,
                ..
            })
        ));
        let mut sheared = simple_raw();
        sheared.r[0][1] = 0.2;
        assert!(matches!(
            stereo_rectify(&sheared, size, 0.0),
            Err(RectifyError::NotARotation(_))
        ));
        let mut mirrored = simple_raw();
        mirrored.r[2] = mirrored.r[2].map(|v| -v);
        assert!(matches!(
            stereo_rectify(&mirrored, size, 0.0),
            Err(RectifyError::NotARotation(_))
        ));
        let mut no_baseline = simple_raw();
        no_baseline.t = [0.0; 3];
        assert!(matches!(
            stereo_rectify(&no_baseline, size, 0.0),
            Err(RectifyError::Baseline)
        ));
        let mut nan_d = simple_raw();
        nan_d.d1[1] = f64::NAN;
        assert!(matches!(
            stereo_rectify(&nan_d, size, 0.0),
            Err(RectifyError::Distortion {
                camera: Camera::Left
            })
        ));
        assert!(matches!(
            stereo_rectify(&simple_raw(), size, 1.5),
            Err(RectifyError::Alpha(_))
        ));
        assert!(matches!(
            stereo_rectify(&simple_raw(), (1, 480), 0.0),
            Err(RectifyError::ImageSize { .. })
        ));
        // Left and right swapped: rectifies, but is no rig for depth.
        let mut swapped = simple_raw();
        swapped.t[0] = 0.1;
        let rect = stereo_rectify(&swapped, size, 0.0).unwrap();
        assert!(matches!(rect.rig(), Err(RectifyError::Swapped(_))));
    }

    #[test]
    fn rotations_round_trip() {
        for v in [
            [0.0, 0.0, 0.0],
            [1e-7, -2e-7, 0.0],
            [0.3, -0.2, 0.1],
            [0.0, 3.0, 0.1],
        ] {
            let back = log_rotation(&rodrigues(v));
            let err = (0..3).map(|i| (back[i] - v[i]).abs()).fold(0.0, f64::max);
            assert!(err < 1e-9, "{v:?} → {back:?}");
        }
    }

    #[test]
    fn raw_yaml_and_xml_parse_and_rectify_into_a_rig() {
        let yaml = "%YAML:1.0\n---\nimage_width: 640\nimage_height: 480\n\
K1: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n   data: [ 600., 0., 320., 0., 600., 240., 0., 0., 1. ]\n\
D1: !!opencv-matrix\n   rows: 1\n   cols: 4\n   dt: d\n   data: [ -0.1, 0.01, 0., 0. ]\n\
K2: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n   data: [ 600., 0., 320., 0., 600., 240., 0., 0., 1. ]\n\
D2: !!opencv-matrix\n   rows: 5\n   cols: 1\n   dt: d\n   data: [ 0., 0., 0., 0., 0. ]\n\
R: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n   data: [ 1., 0., 0., 0., 1., 0., 0., 0., 1. ]\n\
T: !!opencv-matrix\n   rows: 3\n   cols: 1\n   dt: d\n   data: [ -0.1, 0., 0. ]\n";
        let raw = parse_opencv_raw(yaml).unwrap();
        assert_eq!(raw.size, Some((640, 480)));
        assert_eq!(raw.d1, [-0.1, 0.01, 0.0, 0.0, 0.0]);
        assert_eq!(raw.t, [-0.1, 0.0, 0.0]);
        let rig = stereo_rectify(&raw, (640, 480), -1.0)
            .unwrap()
            .rig()
            .unwrap();
        // Identical cameras side by side: f and the baseline are kept.
        assert!((rig.focal_px - 600.0).abs() < 1e-9, "{rig:?}");
        assert!(
            (rig.baseline_m - 0.1).abs() < 1e-12 && rig.doffs == 0.0,
            "{rig:?}"
        );
        assert_eq!(rig.size, Some((640, 480)));

        let xml = "<?xml version=\"1.0\"?>\n<opencv_storage>\n<width>800</width>\n<height>600</height>\n\
<K1 type_id=\"opencv-matrix\"><rows>3</rows><cols>3</cols><dt>d</dt><data>600 0 400 0 600 300 0 0 1</data></K1>\n\
<D1 type_id=\"opencv-matrix\"><rows>1</rows><cols>8</cols><dt>d</dt><data>-0.1 0.01 0 0 0.001 0 0 0</data></D1>\n\
<K2 type_id=\"opencv-matrix\"><rows>3</rows><cols>3</cols><dt>d</dt><data>600 0 400 0 600 300 0 0 1</data></K2>\n\
<D2 type_id=\"opencv-matrix\"><rows>1</rows><cols>5</cols><dt>d</dt><data>0 0 0 0 0</data></D2>\n\
<R type_id=\"opencv-matrix\"><rows>3</rows><cols>3</cols><dt>d</dt><data>1 0 0 0 1 0 0 0 1</data></R>\n\
<T type_id=\"opencv-matrix\"><rows>3</rows><cols>1</cols><dt>d</dt><data>-0.1 0 0</data></T>\n</opencv_storage>\n";
        let raw = parse_opencv_raw(xml).unwrap();
        assert_eq!(raw.size, Some((800, 600)));
        assert_eq!(raw.d1, [-0.1, 0.01, 0.0, 0.0, 0.001]);
        // A rational term that is not 0 cannot be honoured.
        let rational = xml.replace("0.001 0 0 0", "0.001 0.2 0 0");
        assert!(matches!(
            parse_opencv_raw(&rational),
            Err(crate::depth::CalibError::Malformed { field: "D1", .. })
        ));
        let no_t = xml.replace("<T ", "<X ").replace("</T>", "</X>");
        assert!(matches!(
            parse_opencv_raw(&no_t),
            Err(crate::depth::CalibError::Missing("T"))
        ));
    }
}
