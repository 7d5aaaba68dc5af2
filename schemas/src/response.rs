//! Layout of a response payload: a reserved area, then the requested float32
//! planes in the fixed order disparity, confidence, occlusion, depth.
//!
//! ```text
//! 0 .. 64                      reserved, zero
//! 64 ..                        first requested plane, width·height f32, row-major, rows packed
//! next multiple of 64 ..       second requested plane, same shape
//! next multiple of 64 ..       third requested plane, same shape
//! next multiple of 64 ..       the depth plane, when requested (version 5)
//! ```
//!
//! Because the first plane starts at [`PLANES_START`] (64), offset 0 never names
//! a plane, which is why 0 in a header means "absent".

use core::ops::Range;

use crate::codes::Outputs;
use crate::header::ResponseHeader;

/// Bytes reserved at the start of every response payload that has planes.
pub const PLANES_START: usize = 64;
/// Every plane offset is a multiple of this.
pub const PLANE_ALIGN: usize = 64;

/// One output plane (float32, one value per pixel).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Plane {
    /// Disparity in full-resolution pixels of the left image.
    Disparity,
    /// Confidence, 0..1.
    Confidence,
    /// Occlusion, 0..1 (≈1 = visible).
    Occlusion,
    /// Depth along the rectified left camera's axis, metres; 0 = no depth
    /// (version 5, for a request that names a rig).
    Depth,
}

impl Plane {
    /// All planes, in payload order.
    pub const ALL: [Plane; 4] = [
        Plane::Disparity,
        Plane::Confidence,
        Plane::Occlusion,
        Plane::Depth,
    ];

    /// The request `outputs` bit that asks for this plane.
    pub const fn output(self) -> Outputs {
        match self {
            Plane::Disparity => Outputs::DISPARITY,
            Plane::Confidence => Outputs::CONFIDENCE,
            Plane::Occlusion => Outputs::OCCLUSION,
            Plane::Depth => Outputs::DEPTH,
        }
    }
}

/// Why [`response_layout`] could not size a response.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum ResponseLayoutError {
    /// Width or height is zero.
    #[error("response planes of {width}x{height} have zero size")]
    ZeroSize {
        /// Requested plane width.
        width: u32,
        /// Requested plane height.
        height: u32,
    },
    /// The planes do not fit in the address space.
    #[error("response planes of {width}x{height} are too large to address")]
    TooLarge {
        /// Requested plane width.
        width: u32,
        /// Requested plane height.
        height: u32,
    },
}

/// Sizes and offsets of one response payload, from [`response_layout`].
/// Offsets are 0 for absent planes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ResponseLayout {
    /// Plane width in pixels.
    pub width: u32,
    /// Plane height in pixels.
    pub height: u32,
    /// Bytes of one plane: width · height · 4.
    pub plane_len: usize,
    /// Bytes the payload must have.
    pub total_len: usize,
    /// Offset of the disparity plane, 0 = absent.
    pub disparity_offset: usize,
    /// Offset of the confidence plane, 0 = absent.
    pub confidence_offset: usize,
    /// Offset of the occlusion plane, 0 = absent.
    pub occlusion_offset: usize,
    /// Offset of the depth plane, 0 = absent.
    pub depth_offset: usize,
}

impl ResponseLayout {
    /// The offset of `plane`, `None` when it is absent.
    pub fn offset(&self, plane: Plane) -> Option<usize> {
        let off = match plane {
            Plane::Disparity => self.disparity_offset,
            Plane::Confidence => self.confidence_offset,
            Plane::Occlusion => self.occlusion_offset,
            Plane::Depth => self.depth_offset,
        };
        (off != 0).then_some(off)
    }

    /// The byte range of `plane` in the payload, `None` when it is absent.
    pub fn range(&self, plane: Plane) -> Option<Range<usize>> {
        // Cannot overflow: `response_layout` checked offset + plane_len ≤ total_len.
        self.offset(plane).map(|o| o..o + self.plane_len)
    }

    /// Writes the plane size and offsets into a response header.
    pub fn write_to(&self, header: &mut ResponseHeader) {
        header.width = self.width;
        header.height = self.height;
        header.disparity_offset = self.disparity_offset as u64;
        header.confidence_offset = self.confidence_offset as u64;
        header.occlusion_offset = self.occlusion_offset as u64;
        header.timings.depth_offset = self.depth_offset as u64;
    }
}

/// Lays out the requested planes of `width` × `height` float32 values.
pub fn response_layout(
    width: u32,
    height: u32,
    outputs: Outputs,
) -> Result<ResponseLayout, ResponseLayoutError> {
    if width == 0 || height == 0 {
        return Err(ResponseLayoutError::ZeroSize { width, height });
    }
    let too_large = ResponseLayoutError::TooLarge { width, height };
    let plane_len = usize::try_from(width)
        .ok()
        .and_then(|w| w.checked_mul(usize::try_from(height).ok()?))
        .and_then(|n| n.checked_mul(size_of::<f32>()))
        .ok_or(too_large)?;
    let padded = plane_len
        .checked_next_multiple_of(PLANE_ALIGN)
        .ok_or(too_large)?;

    let mut cursor = PLANES_START;
    let mut offsets = [0usize; 4];
    for (slot, plane) in offsets.iter_mut().zip(Plane::ALL) {
        if outputs.contains(plane.output()) {
            *slot = cursor;
            cursor = cursor.checked_add(padded).ok_or(too_large)?;
        }
    }
    let [
        disparity_offset,
        confidence_offset,
        occlusion_offset,
        depth_offset,
    ] = offsets;
    Ok(ResponseLayout {
        width,
        height,
        plane_len,
        total_len: cursor,
        disparity_offset,
        confidence_offset,
        occlusion_offset,
        depth_offset,
    })
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn all_planes_2448x2048() {
        let l = response_layout(2448, 2048, Outputs::ALL).unwrap();
        let plane = 2448 * 2048 * 4; // 20_054_016, a multiple of 64
        assert_eq!(l.plane_len, plane);
        assert_eq!(l.disparity_offset, 64);
        assert_eq!(l.confidence_offset, 64 + plane);
        assert_eq!(l.occlusion_offset, 64 + 2 * plane);
        assert_eq!(l.total_len, 64 + 3 * plane);
        assert_eq!(
            l.range(Plane::Occlusion),
            Some(64 + 2 * plane..64 + 3 * plane)
        );
    }

    #[test]
    fn planes_are_padded_to_64_bytes_and_absent_ones_are_zero() {
        // 5x3 floats = 60 bytes, padded to 64.
        let l = response_layout(5, 3, Outputs::DISPARITY | Outputs::OCCLUSION).unwrap();
        assert_eq!(l.plane_len, 60);
        assert_eq!(l.disparity_offset, 64);
        assert_eq!(l.confidence_offset, 0);
        assert_eq!(l.occlusion_offset, 128);
        assert_eq!(l.total_len, 192);
        assert_eq!(l.offset(Plane::Confidence), None);
        assert_eq!(l.range(Plane::Confidence), None);

        let c = response_layout(1, 1, Outputs::CONFIDENCE).unwrap();
        assert_eq!(
            (c.disparity_offset, c.confidence_offset, c.occlusion_offset),
            (0, 64, 0)
        );
        assert_eq!(c.total_len, 128);
        for o in [l.disparity_offset, l.occlusion_offset, c.confidence_offset] {
            assert_eq!(o % PLANE_ALIGN, 0);
            assert!(o >= PLANES_START);
        }
    }

    #[test]
    fn readme_table() {
        // (w, h, outputs) -> (P, disparity, confidence, occlusion, total), as in README.md.
        let rows = [
            (
                (2448, 2048, Outputs::ALL),
                (20_054_016, 64, 20_054_080, 40_108_096, 60_162_112),
            ),
            (
                (640, 480, Outputs::ALL),
                (1_228_800, 64, 1_228_864, 2_457_664, 3_686_464),
            ),
            (
                (5, 3, Outputs::DISPARITY | Outputs::OCCLUSION),
                (60, 64, 0, 128, 192),
            ),
        ];
        for ((w, h, o), expected) in rows {
            let l = response_layout(w, h, o).unwrap();
            let got = (
                l.plane_len,
                l.disparity_offset,
                l.confidence_offset,
                l.occlusion_offset,
                l.total_len,
            );
            assert_eq!(got, expected, "{w}x{h}");
        }
    }

    #[test]
    fn write_to_header() {
        let l = response_layout(640, 480, Outputs::ALL).unwrap();
        let mut h = ResponseHeader::default();
        l.write_to(&mut h);
        assert_eq!((h.width, h.height), (640, 480));
        assert_eq!(h.disparity_offset, 64);
        assert_eq!(h.confidence_offset, 64 + 640 * 480 * 4);
        assert_eq!(h.occlusion_offset, 64 + 2 * 640 * 480 * 4);
        assert_eq!(h.timings.depth_offset, 0);
        let d = response_layout(640, 480, Outputs::DISPARITY | Outputs::DEPTH).unwrap();
        d.write_to(&mut h);
        assert_eq!((h.disparity_offset, h.confidence_offset), (64, 0));
        assert_eq!(h.timings.depth_offset, 64 + 640 * 480 * 4);
    }

    #[test]
    fn depth_comes_last() {
        let plane = 5 * 3 * 4;
        let l = response_layout(5, 3, Outputs::from_bits(15).unwrap()).unwrap();
        assert_eq!(l.depth_offset, 64 + 3 * 64);
        assert_eq!(l.total_len, 64 + 4 * 64);
        assert_eq!(l.range(Plane::Depth), Some(256..256 + plane));
        let only = response_layout(5, 3, Outputs::DEPTH).unwrap();
        assert_eq!(
            (
                only.disparity_offset,
                only.occlusion_offset,
                only.depth_offset
            ),
            (0, 0, 64)
        );
    }

    #[test]
    fn errors_name_the_size() {
        let e = response_layout(0, 5, Outputs::ALL).unwrap_err();
        assert_eq!(
            e,
            ResponseLayoutError::ZeroSize {
                width: 0,
                height: 5
            }
        );
        assert!(e.to_string().contains("0x5"));
        #[cfg(target_pointer_width = "64")]
        {
            let e = response_layout(u32::MAX, u32::MAX, Outputs::ALL).unwrap_err();
            assert_eq!(
                e,
                ResponseLayoutError::TooLarge {
                    width: u32::MAX,
                    height: u32::MAX
                }
            );
        }
        #[cfg(target_pointer_width = "32")]
        assert!(response_layout(65536, 65536, Outputs::ALL).is_err());
    }
}
