//! Disparity error statistics against a ground truth (Middlebury/KITTI style).

use std::fmt::Write as _;

use crate::image_io::FloatMap;

/// Errors of [`evaluate`].
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error("disparity is {disp_width}x{disp_height} but ground truth is {gt_width}x{gt_height}")]
    SizeMismatch {
        disp_width: usize,
        disp_height: usize,
        gt_width: usize,
        gt_height: usize,
    },
    #[error("{which} map is {width}x{height} but holds {len} values")]
    BadMap {
        which: &'static str,
        width: usize,
        height: usize,
        len: usize,
    },
    #[error("no valid ground-truth pixel among {total} (max_disp {max_disp:?})")]
    NoValidPixels { total: usize, max_disp: Option<f32> },
}

/// Error statistics over the pixels whose ground truth is valid.
///
/// `epe` and `rms` are in pixels; `bad_x` is the percentage of valid pixels
/// with `|d - gt| > x`.
#[derive(Clone, Debug, PartialEq)]
pub struct EvalReport {
    /// Pixels with valid ground truth (finite, `> 0`, and `<= max_disp` if given).
    pub valid_pixels: usize,
    pub total_pixels: usize,
    /// Valid pixels whose prediction is non-finite (no estimate).
    pub missing_pixels: usize,
    /// Mean absolute error over valid pixels with a finite prediction.
    pub epe: f64,
    /// Root mean square error over the same pixels as `epe`.
    pub rms: f64,
    pub bad_0_5: f64,
    pub bad_1: f64,
    pub bad_2: f64,
    pub bad_4: f64,
}

/// The bad-x thresholds, in the order of the report's fields.
const THRESHOLDS: [f64; 4] = [0.5, 1.0, 2.0, 4.0];

/// Compares a predicted disparity map with the ground truth.
///
/// A ground-truth pixel is valid when finite and `> 0`, and, with `max_disp`,
/// `<= max_disp` (a NaN `max_disp` admits nothing). On valid pixels a
/// non-finite prediction counts as missing: it is an infinite error for
/// every bad-x, but is left out of EPE and RMS, which average the finite
/// errors only; when every prediction is missing they are NaN.
pub fn evaluate(
    disp: &FloatMap,
    gt: &FloatMap,
    max_disp: Option<f32>,
) -> Result<EvalReport, EvalError> {
    if (disp.width, disp.height) != (gt.width, gt.height) {
        return Err(EvalError::SizeMismatch {
            disp_width: disp.width,
            disp_height: disp.height,
            gt_width: gt.width,
            gt_height: gt.height,
        });
    }
    for (which, map) in [("disparity", disp), ("ground truth", gt)] {
        if map.check().is_err() {
            return Err(EvalError::BadMap {
                which,
                width: map.width,
                height: map.height,
                len: map.data.len(),
            });
        }
    }

    let mut valid = 0usize;
    let mut missing = 0usize;
    let mut bad = [0usize; 4];
    let (mut sum_abs, mut sum_sq) = (0.0f64, 0.0f64);
    for (&d, &g) in disp.data.iter().zip(&gt.data) {
        if !(g.is_finite() && g > 0.0 && max_disp.is_none_or(|m| g <= m)) {
            continue;
        }
        valid += 1;
        if !d.is_finite() {
            missing += 1;
            bad.iter_mut().for_each(|b| *b += 1);
            continue;
        }
        // f64 so that d - gt is exact for f32 inputs.
        let err = (f64::from(d) - f64::from(g)).abs();
        sum_abs += err;
        sum_sq += err * err;
        for (b, t) in bad.iter_mut().zip(THRESHOLDS) {
            *b += usize::from(err > t);
        }
    }
    if valid == 0 {
        return Err(EvalError::NoValidPixels {
            total: gt.data.len(),
            max_disp,
        });
    }

    let finite = (valid - missing) as f64;
    let pct = |n: usize| 100.0 * n as f64 / valid as f64;
    Ok(EvalReport {
        valid_pixels: valid,
        total_pixels: gt.data.len(),
        missing_pixels: missing,
        epe: sum_abs / finite,
        rms: (sum_sq / finite).sqrt(),
        bad_0_5: pct(bad[0]),
        bad_1: pct(bad[1]),
        bad_2: pct(bad[2]),
        bad_4: pct(bad[3]),
    })
}

impl EvalReport {
    /// A human-readable table, one metric per line.
    pub fn to_table(&self) -> String {
        let mut s = String::new();
        let share = 100.0 * self.valid_pixels as f64 / self.total_pixels.max(1) as f64;
        // Writing to a String cannot fail.
        let _ = writeln!(
            s,
            "{:<8} {} of {} ({share:.1} %)",
            "valid", self.valid_pixels, self.total_pixels
        );
        let _ = writeln!(s, "{:<8} {}", "missing", self.missing_pixels);
        let _ = writeln!(s, "{:<8} {:.4} px", "EPE", self.epe);
        let _ = writeln!(s, "{:<8} {:.4} px", "RMS", self.rms);
        for (name, v) in self.bad() {
            let _ = writeln!(s, "{name:<8} {v:.2} %");
        }
        s
    }

    /// A one-line JSON object with the field names as keys; a non-finite
    /// number (EPE/RMS with no finite prediction) is written as `null`.
    pub fn to_json(&self) -> String {
        let num = |v: f64| {
            if v.is_finite() {
                format!("{v}")
            } else {
                "null".to_owned()
            }
        };
        format!(
            "{{\"valid_pixels\":{},\"total_pixels\":{},\"missing_pixels\":{},\"epe\":{},\"rms\":{},\
             \"bad_0_5\":{},\"bad_1\":{},\"bad_2\":{},\"bad_4\":{}}}",
            self.valid_pixels,
            self.total_pixels,
            self.missing_pixels,
            num(self.epe),
            num(self.rms),
            num(self.bad_0_5),
            num(self.bad_1),
            num(self.bad_2),
            num(self.bad_4),
        )
    }

    fn bad(&self) -> [(&'static str, f64); 4] {
        [
            ("bad-0.5", self.bad_0_5),
            ("bad-1", self.bad_1),
            ("bad-2", self.bad_2),
            ("bad-4", self.bad_4),
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::image_io::read_pfm;

    fn map(w: usize, h: usize, data: Vec<f32>) -> FloatMap {
        FloatMap::new(w, h, data).unwrap()
    }

    /// Errors 0.25, 0.75, 1.5, 3 and 5 (exact in binary) on gt = 10.
    fn five_errors() -> (FloatMap, FloatMap) {
        let gt = map(5, 1, vec![10.0; 5]);
        let disp = map(5, 1, vec![10.25, 9.25, 11.5, 7.0, 15.0]);
        (disp, gt)
    }

    #[test]
    fn known_errors_give_known_statistics() {
        let (disp, gt) = five_errors();
        let r = evaluate(&disp, &gt, None).unwrap();
        assert_eq!(
            (r.valid_pixels, r.total_pixels, r.missing_pixels),
            (5, 5, 0)
        );
        // (0.25 + 0.75 + 1.5 + 3 + 5) / 5
        assert_eq!(r.epe, 2.1);
        // sqrt((0.0625 + 0.5625 + 2.25 + 9 + 25) / 5) = sqrt(7.375)
        assert!((r.rms - 7.375f64.sqrt()).abs() < 1e-12, "{}", r.rms);
        assert_eq!(
            (r.bad_0_5, r.bad_1, r.bad_2, r.bad_4),
            (80.0, 60.0, 40.0, 20.0)
        );
    }

    #[test]
    fn threshold_is_strict() {
        let gt = map(4, 1, vec![10.0; 4]);
        let disp = map(4, 1, vec![10.5, 11.0, 12.0, 14.0]);
        let r = evaluate(&disp, &gt, None).unwrap();
        // Errors exactly 0.5, 1, 2, 4: each is bad only for the smaller thresholds.
        assert_eq!(
            (r.bad_0_5, r.bad_1, r.bad_2, r.bad_4),
            (75.0, 50.0, 25.0, 0.0)
        );
    }

    #[test]
    fn invalid_ground_truth_is_excluded() {
        let (mut disp, mut gt) = five_errors();
        // Four invalid GT pixels with wild predictions, all ignored.
        for g in [f32::INFINITY, f32::NAN, 0.0, -2.0] {
            gt.data.push(g);
            disp.data.push(1000.0);
        }
        gt.width = 9;
        disp.width = 9;
        let r = evaluate(&disp, &gt, None).unwrap();
        assert_eq!((r.valid_pixels, r.total_pixels), (5, 9));
        assert_eq!(r.epe, 2.1);
        assert_eq!(r.bad_0_5, 80.0);
    }

    #[test]
    fn max_disp_filters_ground_truth() {
        let gt = map(4, 1, vec![10.0, 20.0, 30.0, 40.0]);
        let disp = map(4, 1, vec![11.0, 20.0, 50.0, 0.0]);
        let r = evaluate(&disp, &gt, Some(20.0)).unwrap();
        // Only gt 10 (error 1) and 20 (error 0); gt == max_disp is kept.
        assert_eq!(r.valid_pixels, 2);
        assert_eq!(r.epe, 0.5);
        assert_eq!((r.bad_0_5, r.bad_1), (50.0, 0.0));
        let all = evaluate(&disp, &gt, None).unwrap();
        assert_eq!(all.valid_pixels, 4);
        assert_eq!(all.epe, (1.0 + 0.0 + 20.0 + 40.0) / 4.0);
        assert!(matches!(
            evaluate(&disp, &gt, Some(5.0)),
            Err(EvalError::NoValidPixels {
                total: 4,
                max_disp: Some(5.0)
            })
        ));
        assert!(matches!(
            evaluate(&disp, &gt, Some(f32::NAN)),
            Err(EvalError::NoValidPixels { .. })
        ));
    }

    #[test]
    fn missing_predictions_are_bad_but_not_averaged() {
        let gt = map(4, 1, vec![10.0; 4]);
        let disp = map(4, 1, vec![10.0, 13.0, f32::INFINITY, f32::NAN]);
        let r = evaluate(&disp, &gt, None).unwrap();
        assert_eq!((r.valid_pixels, r.missing_pixels), (4, 2));
        assert_eq!(r.epe, 1.5);
        assert_eq!(r.rms, 4.5f64.sqrt());
        assert_eq!((r.bad_0_5, r.bad_2, r.bad_4), (75.0, 75.0, 50.0));

        let none = map(4, 1, vec![f32::NAN; 4]);
        let r = evaluate(&none, &gt, None).unwrap();
        assert!(r.epe.is_nan() && r.rms.is_nan());
        assert_eq!(r.bad_4, 100.0);
        assert!(
            r.to_json().contains("\"epe\":null,\"rms\":null"),
            "{}",
            r.to_json()
        );
    }

    #[test]
    fn shape_errors() {
        let a = map(2, 3, vec![1.0; 6]);
        let b = map(3, 2, vec![1.0; 6]);
        let err = evaluate(&a, &b, None).unwrap_err();
        assert!(matches!(
            err,
            EvalError::SizeMismatch {
                disp_width: 2,
                gt_width: 3,
                ..
            }
        ));
        assert!(
            err.to_string().contains("2x3") && err.to_string().contains("3x2"),
            "{err}"
        );
        let broken = FloatMap {
            width: 3,
            height: 2,
            data: vec![1.0; 5],
        };
        assert!(matches!(
            evaluate(&broken, &b, None),
            Err(EvalError::BadMap {
                which: "disparity",
                len: 5,
                ..
            })
        ));
        let empty = FloatMap {
            width: 0,
            height: 0,
            data: vec![],
        };
        assert!(matches!(
            evaluate(&empty, &empty, None),
            Err(EvalError::NoValidPixels { total: 0, .. })
        ));
    }

    #[test]
    fn table_and_json() {
        let (disp, gt) = five_errors();
        let r = evaluate(&disp, &gt, None).unwrap();
        let expected = format!(
            "{{\"valid_pixels\":5,\"total_pixels\":5,\"missing_pixels\":0,\"epe\":2.1,\"rms\":{},\
             \"bad_0_5\":80,\"bad_1\":60,\"bad_2\":40,\"bad_4\":20}}",
            7.375f64.sqrt()
        );
        assert_eq!(r.to_json(), expected);
        let table = r.to_table();
        for line in [
            "valid    5 of 5 (100.0 %)",
            "EPE      2.1000 px",
            "RMS      2.7157 px",
            "bad-0.5  80.00 %",
            "bad-4    20.00 %",
        ] {
            assert!(table.lines().any(|l| l == line), "{line:?} not in\n{table}");
        }
    }

    #[test]
    fn motorcycle_ground_truth_against_itself_is_perfect() {
        let path = crate::image_io::test_util::data_file("motorcycle_disp0GT.pfm");
        let gt = read_pfm(&path).unwrap();
        let r = evaluate(&gt, &gt, None).unwrap();
        assert_eq!(
            (r.valid_pixels, r.total_pixels, r.missing_pixels),
            (343_274, 741 * 500, 0)
        );
        assert_eq!(
            (r.epe, r.rms, r.bad_0_5, r.bad_1, r.bad_2, r.bad_4),
            (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        );
        // One pixel off by 3 px moves EPE by 3 / valid.
        let mut off = gt.clone();
        let i = off.data.iter().position(|v| v.is_finite()).unwrap();
        off.data[i] += 3.0;
        let r = evaluate(&off, &gt, Some(100.0)).unwrap();
        assert!((r.epe - 3.0 / 343_274.0).abs() < 1e-9, "{}", r.epe);
        assert!((r.bad_2 - 100.0 / 343_274.0).abs() < 1e-9);
    }
}
