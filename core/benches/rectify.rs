//! `cargo bench -p s2m2-core --bench rectify`: what a raw rig costs per
//! calibration (stereoRectify's model and the two remap tables, once) and
//! per frame (the bilinear remap of both RGB images, and the depth map of
//! a disparity map), at three frame sizes, on one and on two threads.
//! Medians of several runs. A measurement, not a test: it asserts nothing
//! about speed.

use std::time::{Duration, Instant};

use s2m2_core::depth::calib::RawStereoCalibration;
use s2m2_core::depth::depth_map;
use s2m2_core::depth::rectify::{Camera, rectify_maps, remap_bilinear, stereo_rectify};

fn median(mut v: Vec<Duration>) -> f64 {
    v.sort();
    v[v.len() / 2].as_secs_f64() * 1e3
}

/// A distorted, slightly rotated rig scaled to `w` × `h`.
fn calibration(w: usize, h: usize) -> RawStereoCalibration {
    let f = 0.9 * w as f64;
    let (cx, cy) = (w as f64 / 2.0 - 1.5, h as f64 / 2.0 + 0.5);
    let (s, c) = (0.01f64.sin(), 0.01f64.cos());
    RawStereoCalibration {
        k1: [[f, 0.0, cx], [0.0, f * 1.004, cy], [0.0, 0.0, 1.0]],
        d1: [-0.21, 0.05, 0.001, -0.0005, 0.0],
        k2: [
            [f * 1.01, 0.0, cx + 3.0],
            [0.0, f * 1.01, cy - 2.0],
            [0.0, 0.0, 1.0],
        ],
        d2: [-0.18, 0.04, -0.0008, 0.0006, 0.0],
        r: [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]],
        t: [-0.12, 0.001, 0.002],
        size: Some((w, h)),
    }
}

fn run(w: usize, h: usize, runs: usize) {
    let raw = calibration(w, h);
    let started = Instant::now();
    let rect = stereo_rectify(&raw, (w, h), 0.0).expect("rectify");
    let rig = rect.rig().expect("rig");
    let (lt, rt) = (
        rectify_maps(&rect, Camera::Left, (w, h)),
        rectify_maps(&rect, Camera::Right, (w, h)),
    );
    let setup = started.elapsed().as_secs_f64() * 1e3;
    let image: Vec<u8> = (0..w * h * 3).map(|i| (i * 7919 % 251) as u8).collect();
    let disparity: Vec<f32> = (0..w * h).map(|i| (i % 97) as f32 * 0.75).collect();
    let confidence: Vec<f32> = (0..w * h).map(|i| (i % 10) as f32 / 10.0).collect();
    for threads in [1, 2] {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .expect("pool");
        let (mut remaps, mut depths) = (Vec::new(), Vec::new());
        for _ in 0..runs + 1 {
            let t = Instant::now();
            pool.install(|| {
                let (a, b) = rayon::join(
                    || remap_bilinear(&image, 3, w, h, &lt),
                    || remap_bilinear(&image, 3, w, h, &rt),
                );
                std::hint::black_box((a.expect("left"), b.expect("right")));
            });
            remaps.push(t.elapsed());
            let t = Instant::now();
            std::hint::black_box(depth_map(&rig, &disparity, &confidence, 0.5));
            depths.push(t.elapsed());
        }
        // The first run warms the caches and the pool.
        remaps.remove(0);
        depths.remove(0);
        println!(
            "{w}x{h}, {threads} thread(s): set-up {setup:.1} ms once; remap of both images {:.2} ms, \
             depth map {:.2} ms (medians of {runs})",
            median(remaps),
            median(depths)
        );
    }
}

fn main() {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| {
            t.lines()
                .find(|l| l.starts_with("model name"))
                .map(|l| l.split(':').nth(1).unwrap_or("").trim().to_owned())
        })
        .unwrap_or_default();
    println!("cpu: {cpu}");
    for (w, h, runs) in [(741, 500, 21), (1216, 1024, 11), (2448, 2048, 7)] {
        run(w, h, runs);
    }
}
