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
    let text = std::fs::read_to_string(path).map_err(|source| CalibError::Io {
        path: path.to_owned(),
        source,
    })?;
    parse_calibration(&text)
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
