//! The calibrated stereo rigs of the configuration (`[[rig]]` tables): what
//! a request naming one gets — its pair rectified first when the
//! calibration is a raw one, and a depth plane when it asks for it.
//!
//! Calibrations are read and rectified once, at start: a request pays only
//! the remap of its two images and the conversion of its disparities.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use s2m2_core::ImageView;
use s2m2_core::depth::RectifiedRig;
use s2m2_core::depth::calib::{CalibError, StereoCalibration, read_stereo_calibration};
use s2m2_core::depth::rectify::{
    Camera, RectifyError, RemapTable, RemappedImage, rectify_maps, remap_pair, stereo_rectify,
};
use s2m2_schemas::{FrameLayout, Reason};

use crate::config::RigConfig;

/// One rig, ready for requests.
#[derive(Debug)]
pub struct Rig {
    /// `[[rig]] id`: what a request's `rig` field names.
    pub id: u16,
    /// `[[rig]] name`.
    pub name: String,
    /// The rectified rig: focal length, principal point, baseline, doffs.
    pub depth: RectifiedRig,
    /// The image size the calibration is for (`None`: the file does not
    /// say, any size is taken).
    pub size: Option<(usize, usize)>,
    /// The remap tables of the left and right camera, for a raw
    /// calibration; `None` when the pairs come rectified.
    /// (Shared: a device backend keeps a copy per table.)
    pub maps: Option<[Arc<RemapTable>; 2]>,
    /// Pixels less confident than this have no depth.
    pub min_confidence: f32,
    /// The calibration file.
    pub calibration: PathBuf,
    /// Pairs rectified so far on the host ([`Rig::rectify`]).
    pub rectified_on_host: AtomicU64,
    /// Pairs rectified so far by the network's input step on the device.
    pub rectified_on_device: AtomicU64,
}

/// The daemon's rigs, by id.
#[derive(Debug, Clone, Default)]
pub struct Rigs(Vec<Arc<Rig>>);

/// Why a rig of the configuration could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum RigError {
    #[error("rig {name:?}: calibration {path}: {source}")]
    Calibration {
        name: String,
        path: PathBuf,
        source: CalibError,
    },
    #[error(
        "rig {name:?}: calibration {path} is a raw one (K1 D1 K2 D2 R T) without an image \
         size: add image_width and image_height to the file"
    )]
    RawWithoutSize { name: String, path: PathBuf },
    #[error("rig {name:?}: cannot rectify calibration {path}: {source}")]
    Rectify {
        name: String,
        path: PathBuf,
        source: RectifyError,
    },
}

/// Why a request's rig cannot serve it (the wire reason and a log line).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum RigRefusal {
    #[error("rig {id} is not configured")]
    Unknown { id: u16 },
    #[error("rig {id} is calibrated for {want_w}x{want_h} images, the frame is {w}x{h}")]
    Size {
        id: u16,
        want_w: usize,
        want_h: usize,
        w: u32,
        h: u32,
    },
}

impl RigRefusal {
    /// The response's reason.
    pub fn reason(&self) -> Reason {
        match self {
            RigRefusal::Unknown { .. } => Reason::UnknownRig,
            RigRefusal::Size { .. } => Reason::RigSizeMismatch,
        }
    }
}

impl Rigs {
    /// Reads every rig's calibration and rectifies the raw ones.
    pub fn load(configs: &[RigConfig]) -> Result<Rigs, RigError> {
        let mut rigs = Vec::with_capacity(configs.len());
        for c in configs {
            rigs.push(Arc::new(Rig::load(c)?));
        }
        Ok(Rigs(rigs))
    }

    /// The rig of `id`.
    pub fn get(&self, id: u16) -> Option<&Arc<Rig>> {
        self.0.iter().find(|r| r.id == id)
    }

    /// Every rig, in the configuration's order.
    pub fn iter(&self) -> impl Iterator<Item = &Arc<Rig>> {
        self.0.iter()
    }

    /// The rig a validated request names, checked against its frame; `None`
    /// when it names none.
    pub fn for_frame(&self, frame: &FrameLayout) -> Result<Option<Arc<Rig>>, RigRefusal> {
        let Some(id) = frame.options.rig else {
            return Ok(None);
        };
        let rig = self.get(id).ok_or(RigRefusal::Unknown { id })?;
        if let Some((want_w, want_h)) = rig.size
            && (want_w, want_h) != (frame.width as usize, frame.height as usize)
        {
            return Err(RigRefusal::Size {
                id,
                want_w,
                want_h,
                w: frame.width,
                h: frame.height,
            });
        }
        Ok(Some(Arc::clone(rig)))
    }
}

impl Rig {
    fn load(c: &RigConfig) -> Result<Rig, RigError> {
        let (name, path) = (c.name.clone(), c.calibration.clone());
        let read =
            read_stereo_calibration(&c.calibration).map_err(|source| RigError::Calibration {
                name: name.clone(),
                path: path.clone(),
                source,
            })?;
        let (depth, size, maps) = match read {
            StereoCalibration::Rectified(rig) => (rig, rig.size, None),
            StereoCalibration::Raw(raw) => {
                let size = raw.size.ok_or_else(|| RigError::RawWithoutSize {
                    name: name.clone(),
                    path: path.clone(),
                })?;
                let rectify_error = |source| RigError::Rectify {
                    name: name.clone(),
                    path: path.clone(),
                    source,
                };
                let rect = stereo_rectify(&raw, size, c.alpha).map_err(rectify_error)?;
                let depth = rect.rig().map_err(rectify_error)?;
                let maps = [
                    Arc::new(rectify_maps(&rect, Camera::Left, size)),
                    Arc::new(rectify_maps(&rect, Camera::Right, size)),
                ];
                (depth, Some(size), Some(maps))
            }
        };
        Ok(Rig {
            id: c.id,
            name,
            depth,
            size,
            maps,
            min_confidence: c.min_confidence,
            calibration: path,
            rectified_on_host: AtomicU64::new(0),
            rectified_on_device: AtomicU64::new(0),
        })
    }

    /// Whether a request naming this rig has its pair rectified first.
    pub fn rectifies(&self) -> bool {
        self.maps.is_some()
    }

    /// Both images rectified on the host (bilinear, as `s2m2 infer --calib`
    /// does), packed in their own pixel format; `None` when the rig's pairs
    /// come rectified.
    pub fn rectify(
        &self,
        left: ImageView<'_>,
        right: ImageView<'_>,
    ) -> Result<Option<(RemappedImage, RemappedImage)>, RectifyError> {
        let Some([lmap, rmap]) = &self.maps else {
            return Ok(None);
        };
        let pair = remap_pair(left, right, [lmap, rmap])?;
        self.rectified_on_host.fetch_add(1, Ordering::Relaxed);
        Ok(Some(pair))
    }

    /// Writes the depth of every pixel into `out`: `disparity` is in
    /// pixels of a pass `scale` times smaller than the frame (1 for the
    /// final answer), `confidence` (when there is one) gates it by
    /// [`Rig::min_confidence`]; 0 = no depth, as
    /// [`s2m2_core::depth::depth_map`].
    pub fn depth_into(
        &self,
        disparity: &[f32],
        confidence: Option<&[f32]>,
        scale: f32,
        out: &mut [f32],
    ) {
        let rig = &self.depth;
        for (i, (o, &d)) in out.iter_mut().zip(disparity).enumerate() {
            let sure = confidence
                .and_then(|c| c.get(i))
                .is_none_or(|&c| c >= self.min_confidence);
            *o = if sure {
                s2m2_core::depth::depth_of(rig, d * scale).unwrap_or(0.0)
            } else {
                0.0
            };
        }
    }
}
