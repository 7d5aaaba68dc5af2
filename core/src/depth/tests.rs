#![allow(clippy::unwrap_used)]

use super::*;
use crate::image_io::{self, FloatMap, Png16Kind};

/// A synthetic Middlebury rig: f = 1000 px, principal point (320, 240),
/// the right camera's at x = 330 (doffs 10), baseline 100 mm.
const MIDDLEBURY: &str = "cam0=[1000 0 320; 0 1000 240; 0 0 1]\n\
cam1=[1000 0 330; 0 1000 240; 0 0 1]\n\
doffs=10\n\
baseline=100\n\
width=640\n\
height=480\n\
ndisp=128\n";

fn close(a: f32, b: f64) -> bool {
    (f64::from(a) - b).abs() <= 1e-5 * b.abs().max(1.0)
}

#[test]
fn middlebury_depth_and_points_match_a_hand_computation() {
    let rig = parse_calibration(MIDDLEBURY).unwrap();
    assert_eq!(rig.size, Some((640, 480)));
    // Z = f·B / (d + doffs) = 1000 · 0.1 / (40 + 10) = 2 m.
    assert!(close(depth_of(&rig, 40.0).unwrap(), 2.0));
    // x = 820 is 500 px right of cx: X = 500 · 2 / 1000 = 1 m; y = 140 is
    // 100 px above cy: Y = −0.2 m.
    let p = point_of(&rig, 820, 140, 40.0).unwrap();
    assert!(
        close(p[0], 1.0) && close(p[1], -0.2) && close(p[2], 2.0),
        "{p:?}"
    );
    // d + doffs ≤ 0, or not finite: no depth.
    assert_eq!(depth_of(&rig, -10.0), None);
    assert_eq!(depth_of(&rig, f32::INFINITY), None);
    assert_eq!(depth_of(&rig, f32::NAN), None);
}

/// An OpenCV rig after stereoRectify (a lens with distortion, rectified):
/// f = 700, cx = 320, cy = 240, cx' = 330, Tx = −0.12 m.
fn opencv_yaml(with_q: bool, with_p: bool) -> String {
    let mut s = String::from(
        "%YAML:1.0\n---\n\
K1: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n   data: [ 7.1e+02, 0., 3.2e+02, 0., 7.1e+02,\n       2.4e+02, 0., 0., 1. ]\n\
D1: !!opencv-matrix\n   rows: 1\n   cols: 5\n   dt: d\n   data: [ -0.28, 0.07, 1.e-03, -2.e-04, 0. ]\n\
K2: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n   data: [ 7.1e+02, 0., 3.3e+02, 0., 7.1e+02,\n       2.4e+02, 0., 0., 1. ]\n\
D2: !!opencv-matrix\n   rows: 1\n   cols: 5\n   dt: d\n   data: [ -0.27, 0.06, 0., 0., 0. ]\n\
R: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n   data: [ 1., 0., 0., 0., 1., 0., 0., 0., 1. ]\n\
T: !!opencv-matrix\n   rows: 3\n   cols: 1\n   dt: d\n   data: [ -0.12, 0., 0. ]\n",
    );
    if with_p {
        s += "P1: !!opencv-matrix\n   rows: 3\n   cols: 4\n   dt: d\n   data: [ 700., 0., 320., 0., 0., 700., 240., 0., 0., 0., 1., 0. ]\n\
P2: !!opencv-matrix\n   rows: 3\n   cols: 4\n   dt: d\n   data: [ 700., 0., 330., -84., 0., 700., 240., 0., 0., 0., 1.,\n       0. ]\n";
    }
    if with_q {
        // (cx − cx') / Tx = −10 / −0.12.
        s += "Q: !!opencv-matrix\n   rows: 4\n   cols: 4\n   dt: d\n   data: [ 1., 0., 0., -320., 0., 1., 0., -240., 0., 0., 0., 700., 0., 0.,\n       8.3333333333333339e+00, 8.3333333333333329e+01 ]\n";
    }
    s
}

#[test]
fn opencv_depth_from_q_or_from_p1_p2_matches_a_hand_computation() {
    for (q, p) in [(true, true), (true, false), (false, true)] {
        let rig = parse_calibration(&opencv_yaml(q, p)).unwrap();
        // Z = 700 · 0.12 / (20 + 10) = 2.8 m.
        assert!(close(depth_of(&rig, 20.0).unwrap(), 2.8), "{rig:?}");
        // 70 px left of cx, 35 below cy: X = −70 · 2.8 / 700, Y = 35 · 2.8 / 700.
        let p3 = point_of(&rig, 250, 275, 20.0).unwrap();
        assert!(close(p3[0], -0.28) && close(p3[1], 0.14), "{p3:?}");
    }
}

#[test]
fn opencv_xml_reads_like_yaml() {
    let xml = "<?xml version=\"1.0\"?>\n<opencv_storage>\n<Q type_id=\"opencv-matrix\">\n  <rows>4</rows>\n  <cols>4</cols>\n  <dt>d</dt>\n  <data>\n    1. 0. 0. -320. 0. 1. 0. -240. 0. 0. 0. 700. 0. 0.\n    8.3333333333333339e+00 8.3333333333333329e+01</data></Q>\n</opencv_storage>\n";
    let rig = parse_calibration(xml).unwrap();
    assert_eq!(rig, parse_calibration(&opencv_yaml(true, false)).unwrap());
}

#[test]
fn errors_name_what_is_missing_or_malformed() {
    let msg = |text: &str| parse_calibration(text).unwrap_err().to_string();
    assert!(matches!(
        parse_calibration(&opencv_yaml(false, false)),
        Err(CalibError::NotRectified)
    ));
    assert!(msg(&MIDDLEBURY.replace("baseline=100\n", "")).contains("`baseline`"));
    assert!(msg(&MIDDLEBURY.replace("doffs=10", "doffs=ten")).contains("`doffs`"));
    assert!(msg(&MIDDLEBURY.replace("0; 0 0 1]\ncam1", "0]\ncam1")).contains("`cam0`"));
    assert!(msg(&MIDDLEBURY.replace("baseline=100", "baseline=-100")).contains("baseline"));
    let short_q = opencv_yaml(true, false).replace(" 0., 0.,\n       8.3", "\n       8.3");
    assert!(msg(&short_q).contains("`Q`"), "{}", msg(&short_q));
    let only_p1 = opencv_yaml(false, true);
    let only_p1 = &only_p1[..only_p1.find("P2:").unwrap()];
    assert!(msg(only_p1).contains("`P2`"));
    assert!(matches!(
        parse_calibration("hello"),
        Err(CalibError::UnknownFormat)
    ));
}

#[test]
fn depth_maps_drop_unsure_pixels_and_png_holds_millimetres() {
    let rig = parse_calibration(MIDDLEBURY).unwrap();
    let disparity = [40.0, 40.0, -20.0, 190.0, f32::INFINITY, 0.5];
    let confidence = [0.9, 0.2, 0.9, 0.9, 0.9, 0.9];
    let depth = depth_map(&rig, &disparity, &confidence, 0.5);
    // 2 m; unsure; behind; 100/200 = 0.5 m; none; 100/10.5 m.
    assert_eq!(depth[1], 0.0);
    assert_eq!(depth[2], 0.0);
    assert_eq!(depth[4], 0.0);
    assert!(close(depth[0], 2.0) && close(depth[3], 0.5) && close(depth[5], 100.0 / 10.5));
    let dir = image_io::test_util::scratch_dir("depth-png");
    let path = dir.join("depth.png");
    let map = FloatMap::new(3, 2, depth.clone()).unwrap();
    image_io::write_map(&path, &map, Png16Kind::DepthMm).unwrap();
    let back = image_io::read_png16(&path, Png16Kind::DepthMm).unwrap();
    // 2000 mm, 0, 0, 500 mm, 0, 9524 mm.
    assert_eq!(back.data, [2.0, 0.0, 0.0, 0.5, 0.0, 9.524]);
    // Beyond 65.535 m there are no 16 bits of millimetres: no depth.
    let far = FloatMap::new(1, 1, vec![70.0]).unwrap();
    image_io::write_map(&path, &far, Png16Kind::DepthMm).unwrap();
    assert_eq!(
        image_io::read_png16(&path, Png16Kind::DepthMm)
            .unwrap()
            .data,
        [0.0]
    );
}

#[test]
fn a_cloud_keeps_sure_visible_pixels_and_reads_back_from_ply() {
    let rig = parse_calibration(MIDDLEBURY).unwrap();
    // 2 × 2: sure and visible; unsure; occluded; sure and visible.
    let input = CloudInput {
        width: 2,
        height: 2,
        disparity: &[40.0, 40.0, 40.0, 90.0],
        confidence: &[0.8, 0.1, 0.9, 0.7],
        occlusion: &[0.9, 0.9, 0.2, 0.6],
        rgb: &[10, 20, 30, 0, 0, 0, 0, 0, 0, 40, 50, 60],
    };
    let cloud = point_cloud(&rig, &input, 0.5);
    assert_eq!(cloud.len(), 2);
    assert_eq!((cloud[0].rgb, cloud[1].rgb), ([10, 20, 30], [40, 50, 60]));
    // Pixel (1, 1) at d = 90: Z = 100 / 100 = 1 m, X = (1 − 320)/1000, Y = (1 − 240)/1000.
    let p = cloud[1].xyz;
    assert!(
        close(p[2], 1.0) && close(p[0], -0.319) && close(p[1], -0.239),
        "{p:?}"
    );
    let dir = image_io::test_util::scratch_dir("depth-ply");
    let path = dir.join("cloud.ply");
    write_ply(&path, &cloud).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    let text = String::from_utf8_lossy(&bytes);
    assert!(text.starts_with("ply\nformat binary_little_endian 1.0\n"));
    assert!(text.contains("element vertex 2\n"));
    // Header, then 2 × 19 bytes.
    let body = bytes.len() - (text.find("end_header\n").unwrap() + "end_header\n".len());
    assert_eq!(body, 2 * 19);
    assert_eq!(read_ply(&path).unwrap(), cloud);
    // Maps of the wrong size: no points, no panic.
    let short = CloudInput {
        disparity: &[1.0],
        ..input
    };
    assert!(point_cloud(&rig, &short, 0.5).is_empty());
}
