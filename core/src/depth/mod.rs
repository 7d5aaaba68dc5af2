//! From disparity to metric depth and point clouds, for a rectified rig
//! ([`RectifiedRig`], read from Middlebury's `calib.txt` or OpenCV's
//! `stereoRectify` outputs).
//!
//! A pixel has depth where its disparity `d` is finite, `d + doffs > 0`
//! and its confidence is at least the threshold; elsewhere its depth is 0
//! (the ROS / RealSense "no depth"). A point cloud keeps those pixels that
//! are also visible in the right image (occlusion map ≥ 0.5).

pub mod calib;
mod ply;
pub mod rectify;

pub use calib::{CalibError, RectifiedRig, parse_calibration, read_calibration};
pub use ply::{PlyError, read_ply, write_ply};

/// Depth of one pixel of disparity `d`, metres; `None` where it has none.
pub fn depth_of(rig: &RectifiedRig, d: f32) -> Option<f32> {
    let shifted = f64::from(d) + rig.doffs;
    (d.is_finite() && shifted > 0.0).then(|| (rig.focal_px * rig.baseline_m / shifted) as f32)
}

/// The 3-D point of pixel `(x, y)` (its centre at integer coordinates, as
/// OpenCV's `reprojectImageTo3D`) at disparity `d`, in the left camera's
/// frame (x right, y down, z forward), metres.
pub fn point_of(rig: &RectifiedRig, x: usize, y: usize, d: f32) -> Option<[f32; 3]> {
    let z = f64::from(depth_of(rig, d)?);
    let px = (x as f64 - rig.cx) * z / rig.focal_px;
    let py = (y as f64 - rig.cy) * z / rig.focal_px;
    Some([px as f32, py as f32, z as f32])
}

/// The depth map of a disparity map, metres, 0 where there is none (see
/// the module's rule; `confidence` may be empty: then every finite
/// disparity counts).
pub fn depth_map(
    rig: &RectifiedRig,
    disparity: &[f32],
    confidence: &[f32],
    min_confidence: f32,
) -> Vec<f32> {
    disparity
        .iter()
        .enumerate()
        .map(|(i, &d)| {
            let sure = confidence.get(i).is_none_or(|&c| c >= min_confidence);
            if sure {
                depth_of(rig, d).unwrap_or(0.0)
            } else {
                0.0
            }
        })
        .collect()
}

/// One point of a cloud: where, its colour, how sure.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CloudPoint {
    pub xyz: [f32; 3],
    pub rgb: [u8; 3],
    pub confidence: f32,
}

/// The maps a cloud is made of, row-major, `width × height` each.
#[derive(Debug, Clone, Copy)]
pub struct CloudInput<'a> {
    pub width: usize,
    pub height: usize,
    pub disparity: &'a [f32],
    pub confidence: &'a [f32],
    /// ≈ 1 visible in the right image, ≈ 0 occluded.
    pub occlusion: &'a [f32],
    /// The left image, packed RGB.
    pub rgb: &'a [u8],
}

/// The points of the pixels that have depth, are at least
/// `min_confidence` sure and visible in the right image, in row order.
/// Maps of the wrong size give no points rather than a panic.
pub fn point_cloud(
    rig: &RectifiedRig,
    input: &CloudInput<'_>,
    min_confidence: f32,
) -> Vec<CloudPoint> {
    let n = input.width * input.height;
    if [
        input.disparity.len(),
        input.confidence.len(),
        input.occlusion.len(),
    ]
    .iter()
    .any(|&l| l != n)
        || input.rgb.len() != 3 * n
    {
        return Vec::new();
    }
    let mut out = Vec::new();
    for y in 0..input.height {
        for x in 0..input.width {
            let i = y * input.width + x;
            let confidence = input.confidence[i];
            if confidence < min_confidence || input.occlusion[i] < 0.5 {
                continue;
            }
            if let Some(xyz) = point_of(rig, x, y, input.disparity[i]) {
                let rgb = [input.rgb[3 * i], input.rgb[3 * i + 1], input.rgb[3 * i + 2]];
                out.push(CloudPoint {
                    xyz,
                    rgb,
                    confidence,
                });
            }
        }
    }
    out
}

#[cfg(test)]
mod tests;
