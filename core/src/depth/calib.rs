//! Stereo calibrations of a rectified rig: Middlebury's `calib.txt` and
//! OpenCV's `FileStorage` files (YAML or XML) after `stereoRectify`.
//!
//! What depth needs from either is the rectified geometry: the focal length
//! and principal point of the left camera in pixels, the baseline, and the
//! disparity offset between the two principal points
//! ([`RectifiedRig`]). Raw calibrations (`K1 D1 K2 D2 R T` without the
//! rectification `P1 P2` or `Q`) are refused with [`CalibError::NotRectified`].

use std::path::{Path, PathBuf};

/// The geometry of a rectified pair: `Z = focal_px · baseline_m / (d + doffs)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RectifiedRig {
    /// Focal length of the rectified cameras, pixels.
    pub focal_px: f64,
    /// Principal point of the left camera, pixels.
    pub cx: f64,
    pub cy: f64,
    /// Distance between the optical centres, metres (see [`read_calibration`]
    /// for units).
    pub baseline_m: f64,
    /// `cx_right − cx_left`, pixels: added to every disparity.
    pub doffs: f64,
    /// The image size the calibration is for, where the file says.
    pub size: Option<(usize, usize)>,
}

/// Why a calibration cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum CalibError {
    #[error("cannot read the calibration {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("the calibration has no `{0}`")]
    Missing(&'static str),
    #[error("the calibration's `{field}` is malformed: {reason}")]
    Malformed { field: &'static str, reason: String },
    #[error(
        "the calibration is not rectified: it has K1 D1 K2 D2 R T but neither P1 and P2 nor Q \
         (run OpenCV's stereoRectify and save its outputs; rectifying raw pairs is not built yet)"
    )]
    NotRectified,
    #[error(
        "not a calibration this reads: expected Middlebury calib.txt (cam0=…) or an OpenCV \
         FileStorage file (%YAML or <opencv_storage>)"
    )]
    UnknownFormat,
}

impl RectifiedRig {
    fn checked(self) -> Result<RectifiedRig, CalibError> {
        let bad = |field, reason: &str| CalibError::Malformed {
            field,
            reason: reason.into(),
        };
        if !(self.focal_px.is_finite() && self.focal_px > 0.0) {
            return Err(bad("focal length", "must be a positive number of pixels"));
        }
        if !(self.baseline_m.is_finite() && self.baseline_m > 0.0) {
            return Err(bad("baseline", "must be positive (left camera first)"));
        }
        if ![self.cx, self.cy, self.doffs].iter().all(|v| v.is_finite()) {
            return Err(bad("principal point", "must be finite"));
        }
        Ok(self)
    }
}

/// Reads a calibration file, by its content: Middlebury `calib.txt`
/// (baseline in millimetres, as Middlebury writes it) or an OpenCV file
/// with `P1` and `P2` or `Q` (translations taken to be in metres: OpenCV
/// keeps no units, they are those of the calibration target's squares).
pub fn read_calibration(path: &Path) -> Result<RectifiedRig, CalibError> {
    parse_calibration(&read_text(path)?)
}

fn read_text(path: &Path) -> Result<String, CalibError> {
    std::fs::read_to_string(path).map_err(|source| CalibError::Io {
        path: path.to_owned(),
        source,
    })
}

/// What a calibration file holds: a rectified rig, or a raw OpenCV
/// calibration to rectify the pairs with first (`depth::rectify`).
#[derive(Debug, Clone, PartialEq)]
pub enum StereoCalibration {
    Rectified(RectifiedRig),
    Raw(Box<RawStereoCalibration>),
}

/// Reads a calibration file as [`read_calibration`] does, taking a raw
/// OpenCV calibration (`K1 D1 K2 D2 R T` only) too.
pub fn read_stereo_calibration(path: &Path) -> Result<StereoCalibration, CalibError> {
    parse_stereo_calibration(&read_text(path)?)
}

/// [`read_stereo_calibration`] on a file's text.
pub fn parse_stereo_calibration(text: &str) -> Result<StereoCalibration, CalibError> {
    match parse_calibration(text) {
        Ok(rig) => Ok(StereoCalibration::Rectified(rig)),
        Err(CalibError::NotRectified) => {
            Ok(StereoCalibration::Raw(Box::new(parse_opencv_raw(text)?)))
        }
        Err(e) => Err(e),
    }
}

/// [`read_calibration`] on a file's text.
pub fn parse_calibration(text: &str) -> Result<RectifiedRig, CalibError> {
    let start = text.trim_start();
    if start.starts_with("%YAML")
        || start.starts_with("<?xml")
        || start.contains("<opencv_storage>")
    {
        parse_opencv(text)
    } else if text.lines().any(|l| l.trim_start().starts_with("cam0")) {
        parse_middlebury(text)
    } else {
        Err(CalibError::UnknownFormat)
    }
}

/// Middlebury 2014 `calib.txt`: `cam0=[f 0 cx; 0 f cy; 0 0 1]`, `cam1=…`,
/// `doffs`, `baseline` (mm), `width`, `height` (and `ndisp` etc., unused).
pub fn parse_middlebury(text: &str) -> Result<RectifiedRig, CalibError> {
    let value = |key: &'static str| {
        text.lines().find_map(|l| {
            let (k, v) = l.split_once('=')?;
            (k.trim() == key).then(|| v.trim())
        })
    };
    let number = |key: &'static str| -> Result<f64, CalibError> {
        let v = value(key).ok_or(CalibError::Missing(key))?;
        v.parse().map_err(|_| CalibError::Malformed {
            field: key,
            reason: format!("{v:?} is not a number"),
        })
    };
    let cam0 = value("cam0").ok_or(CalibError::Missing("cam0"))?;
    let k = matrix_numbers(cam0, "cam0")?;
    if k.len() != 9 {
        return Err(CalibError::Malformed {
            field: "cam0",
            reason: format!("{} numbers, a 3×3 matrix has 9", k.len()),
        });
    }
    let size = match (value("width"), value("height")) {
        (Some(_), Some(_)) => Some((number("width")? as usize, number("height")? as usize)),
        _ => None,
    };
    RectifiedRig {
        focal_px: k[0],
        cx: k[2],
        cy: k[5],
        baseline_m: number("baseline")? / 1000.0,
        doffs: number("doffs")?,
        size,
    }
    .checked()
}

/// The numbers of `[a b c; d e f; …]` (spaces, commas or semicolons).
fn matrix_numbers(text: &str, field: &'static str) -> Result<Vec<f64>, CalibError> {
    text.trim()
        .trim_start_matches('[')
        .trim_end_matches(']')
        .split(|c: char| c.is_whitespace() || c == ';' || c == ',')
        .filter(|s| !s.is_empty())
        .map(|s| {
            s.parse().map_err(|_| CalibError::Malformed {
                field,
                reason: format!("{s:?} is not a number"),
            })
        })
        .collect()
}

/// One `!!opencv-matrix` (YAML) or `type_id="opencv-matrix"` (XML) node.
fn opencv_matrix(
    text: &str,
    name: &'static str,
    rows: usize,
    cols: usize,
) -> Result<Option<Vec<f64>>, CalibError> {
    let body = if let Some(at) = yaml_key(text, name) {
        // From the key to the end of its data list.
        let rest = &text[at..];
        let open = rest.find("data:").ok_or(CalibError::Malformed {
            field: name,
            reason: "no data".into(),
        })?;
        let rest = &rest[open + "data:".len()..];
        let close = rest.find(']').ok_or(CalibError::Malformed {
            field: name,
            reason: "its data list does not end".into(),
        })?;
        rest[..close].trim().trim_start_matches('[').to_owned()
    } else if let Some(at) = text
        .find(&format!("<{name} "))
        .or_else(|| text.find(&format!("<{name}>")))
    {
        let rest = &text[at..];
        let open = rest.find("<data>").ok_or(CalibError::Malformed {
            field: name,
            reason: "no <data>".into(),
        })?;
        let close = rest.find("</data>").ok_or(CalibError::Malformed {
            field: name,
            reason: "its <data> does not end".into(),
        })?;
        if close < open {
            return Err(CalibError::Malformed {
                field: name,
                reason: "</data> before <data>".into(),
            });
        }
        rest[open + "<data>".len()..close].to_owned()
    } else {
        return Ok(None);
    };
    let v = matrix_numbers(&body, name)?;
    if v.len() != rows * cols {
        return Err(CalibError::Malformed {
            field: name,
            reason: format!(
                "{} numbers, a {rows}×{cols} matrix has {}",
                v.len(),
                rows * cols
            ),
        });
    }
    Ok(Some(v))
}

/// Where the top-level YAML key `name:` starts a line.
fn yaml_key(text: &str, name: &str) -> Option<usize> {
    let mut at = 0;
    for line in text.split_inclusive('\n') {
        if line
            .strip_prefix(name)
            .is_some_and(|rest| rest.trim_start().starts_with(':'))
        {
            return Some(at);
        }
        at += line.len();
    }
    None
}

/// An OpenCV `FileStorage` file with the outputs of `stereoRectify`: `Q`
/// (`[1 0 0 −cx; 0 1 0 −cy; 0 0 0 f; 0 0 −1/Tx (cx−cx')/Tx]`), or `P1` and
/// `P2` (`P2[0][3] = Tx·f`).
pub fn parse_opencv(text: &str) -> Result<RectifiedRig, CalibError> {
    if let Some(q) = opencv_matrix(text, "Q", 4, 4)? {
        let q32 = q[14];
        if q32 == 0.0 {
            return Err(CalibError::Malformed {
                field: "Q",
                reason: "Q[3][2] = −1/Tx is 0".into(),
            });
        }
        return RectifiedRig {
            focal_px: q[11],
            cx: -q[3],
            cy: -q[7],
            baseline_m: 1.0 / q32,
            doffs: q[15] / q32,
            size: None,
        }
        .checked();
    }
    match (
        opencv_matrix(text, "P1", 3, 4)?,
        opencv_matrix(text, "P2", 3, 4)?,
    ) {
        (Some(p1), Some(p2)) => {
            let f = p1[0];
            RectifiedRig {
                focal_px: f,
                cx: p1[2],
                cy: p1[6],
                baseline_m: -p2[3] / p2[0],
                doffs: p2[2] - p1[2],
                size: None,
            }
            .checked()
        }
        (Some(_), None) => Err(CalibError::Missing("P2")),
        (None, Some(_)) => Err(CalibError::Missing("P1")),
        (None, None) => {
            if opencv_matrix(text, "K1", 3, 3)?.is_some()
                && opencv_matrix(text, "T", 3, 1)?.is_some()
            {
                Err(CalibError::NotRectified)
            } else {
                Err(CalibError::Missing("Q (or P1 and P2)"))
            }
        }
    }
}

/// A raw OpenCV stereo calibration (`stereoCalibrate`'s outputs, before
/// `stereoRectify`): matrices row-major, translations in the calibration's
/// units (taken as metres, see [`read_calibration`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RawStereoCalibration {
    /// Left camera matrix `[fx s cx; 0 fy cy; 0 0 1]`.
    pub k1: [[f64; 3]; 3],
    /// Left distortion `k1 k2 p1 p2 k3` (missing ones 0).
    pub d1: [f64; 5],
    /// Right camera matrix.
    pub k2: [[f64; 3]; 3],
    /// Right distortion `k1 k2 p1 p2 k3`.
    pub d2: [f64; 5],
    /// Rotation from the left camera's frame to the right's.
    pub r: [[f64; 3]; 3],
    /// Translation from the left camera's frame to the right's (`Tx < 0`
    /// when the right camera is to the right).
    pub t: [f64; 3],
    /// `(width, height)`, where the file says (`width`/`height` or
    /// `image_width`/`image_height`).
    pub size: Option<(usize, usize)>,
}

/// Parses the raw matrices `K1 D1 K2 D2 R T` of an OpenCV `FileStorage`
/// file (YAML or XML), and the image size if it has one. `D1`/`D2` may hold
/// 4 or 5 coefficients (missing ones are 0), or 8, 12 or 14 whose extra
/// terms (rational, thin prism, tilt) are all 0: the 5-coefficient model is
/// the one rectification implements.
pub fn parse_opencv_raw(text: &str) -> Result<RawStereoCalibration, CalibError> {
    let square = |name: &'static str| -> Result<[[f64; 3]; 3], CalibError> {
        let v = opencv_matrix(text, name, 3, 3)?.ok_or(CalibError::Missing(name))?;
        Ok([[v[0], v[1], v[2]], [v[3], v[4], v[5]], [v[6], v[7], v[8]]])
    };
    let t = opencv_matrix(text, "T", 3, 1)?.ok_or(CalibError::Missing("T"))?;
    let size = match (
        opencv_scalar(text, "width")?.zip(opencv_scalar(text, "height")?),
        opencv_scalar(text, "image_width")?.zip(opencv_scalar(text, "image_height")?),
    ) {
        (Some(wh), _) | (None, Some(wh)) => Some(image_size(wh)?),
        (None, None) => None,
    };
    Ok(RawStereoCalibration {
        k1: square("K1")?,
        d1: distortion(text, "D1")?,
        k2: square("K2")?,
        d2: distortion(text, "D2")?,
        r: square("R")?,
        t: [t[0], t[1], t[2]],
        size,
    })
}

/// A distortion vector of any of OpenCV's lengths, as `k1 k2 p1 p2 k3`.
fn distortion(text: &str, name: &'static str) -> Result<[f64; 5], CalibError> {
    // `opencv_matrix` checks the count, so try the lengths OpenCV writes.
    let mut found = None;
    for n in [5, 4, 8, 12, 14] {
        match opencv_matrix(text, name, 1, n) {
            Ok(Some(v)) => {
                found = Some(v);
                break;
            }
            Ok(None) => return Err(CalibError::Missing(name)),
            Err(CalibError::Malformed { .. }) => {}
            Err(e) => return Err(e),
        }
    }
    let v = match found {
        Some(v) => v,
        // None of the lengths: the 5-coefficient attempt says why.
        None => opencv_matrix(text, name, 1, 5)?.ok_or(CalibError::Missing(name))?,
    };
    if v.iter().skip(5).any(|&c| c != 0.0) {
        return Err(CalibError::Malformed {
            field: name,
            reason: "only the k1 k2 p1 p2 k3 model is supported; the extra terms must be 0".into(),
        });
    }
    let mut d = [0.0; 5];
    for (slot, c) in d.iter_mut().zip(v) {
        *slot = c;
    }
    Ok(d)
}

/// A top-level scalar `name: value` (YAML) or `<name>value</name>` (XML).
fn opencv_scalar(text: &str, name: &'static str) -> Result<Option<f64>, CalibError> {
    let raw = if let Some(at) = yaml_key(text, name) {
        let line = text[at..].lines().next().unwrap_or("");
        line.split_once(':').map(|(_, v)| v.trim())
    } else if let Some(at) = text.find(&format!("<{name}>")) {
        let rest = &text[at + name.len() + 2..];
        rest.find(&format!("</{name}>"))
            .map(|end| rest[..end].trim())
    } else {
        None
    };
    raw.map(|v| {
        v.parse().map_err(|_| CalibError::Malformed {
            field: name,
            reason: format!("{v:?} is not a number"),
        })
    })
    .transpose()
}

fn image_size((w, h): (f64, f64)) -> Result<(usize, usize), CalibError> {
    let ok = |v: f64| v.is_finite() && v >= 1.0 && v.fract() == 0.0;
    if ok(w) && ok(h) {
        Ok((w as usize, h as usize))
    } else {
        Err(CalibError::Malformed {
            field: "image size",
            reason: format!("{w} × {h} is not a size in pixels"),
        })
    }
}
