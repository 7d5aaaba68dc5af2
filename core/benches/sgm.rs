//! `cargo bench -p s2m2-core --bench sgm`: the classical engine on the
//! Middlebury pair (`../shared/data`, or `S2M2_DATA_DIR`) and on synthetic
//! frames up to 2448×2048, median wall time per stage over several runs.
//! A measurement, not a test: it asserts nothing about speed.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use s2m2_core::image_io::{self, RgbImage};
use s2m2_core::model::OutputPlanes;
use s2m2_core::sgm::{self, SgmParams, SgmPaths};

fn median(mut v: Vec<Duration>) -> f64 {
    v.sort();
    v[v.len() / 2].as_secs_f64() * 1e3
}

fn run(name: &str, left: &RgbImage, right: &RgbImage, max_disparity: i32, runs: usize) {
    // S2M2_BENCH_PATHS=5: that path count only.
    let only: Option<SgmPaths> = std::env::var("S2M2_BENCH_PATHS")
        .ok()
        .and_then(|s| s.parse().ok());
    for paths in [SgmPaths::Eight, SgmPaths::Five, SgmPaths::Three] {
        if only.is_some_and(|o| o != paths) {
            continue;
        }
        let name = format!("{name} ({paths} paths)");
        run_paths(&name, left, right, max_disparity, paths, runs);
    }
}

fn run_paths(
    name: &str,
    left: &RgbImage,
    right: &RgbImage,
    max_disparity: i32,
    paths: SgmPaths,
    runs: usize,
) {
    let params = SgmParams {
        max_disparity: Some(max_disparity),
        paths,
        ..SgmParams::default()
    };
    let plan = match sgm::plan(left.width, left.height, &params, None) {
        Ok(p) => p,
        Err(e) => {
            eprintln!("{name}: {e}");
            return;
        }
    };
    let n = left.width * left.height;
    let (mut d, mut c, mut o) = (vec![0.0; n], vec![0.0; n], vec![0.0; n]);
    let mut totals = Vec::new();
    let mut stages: Vec<(&'static str, Vec<Duration>)> = Vec::new();
    for _ in 0..runs + 1 {
        let started = Instant::now();
        let planes = OutputPlanes {
            disparity: Some(&mut d),
            confidence: Some(&mut c),
            occlusion: Some(&mut o),
        };
        let times = match sgm::match_into(left.into(), right.into(), &params, &plan, planes, None) {
            Ok(t) => t,
            Err(e) => {
                eprintln!("{name}: {e}");
                return;
            }
        };
        totals.push(started.elapsed());
        for (i, (stage, t)) in times.into_iter().enumerate() {
            if stages.len() <= i {
                stages.push((stage, Vec::new()));
            }
            stages[i].1.push(t);
        }
    }
    // The first run warms the allocator and caches.
    totals.remove(0);
    let per_stage: Vec<String> = stages
        .into_iter()
        .map(|(s, mut t)| {
            t.remove(0);
            format!("{s} {:.1}", median(t))
        })
        .collect();
    println!(
        "{name:<36} {}x{} D {max_disparity:<4} strips {:<2} peak {:>7.1} MiB  median {:>8.1} ms  ({} ms)",
        left.width,
        left.height,
        plan.strips,
        plan.peak_bytes as f64 / (1 << 20) as f64,
        median(totals),
        per_stage.join(", ")
    );
}

/// The Motorcycle pair resized (nearest neighbour) to `w`×`h`.
fn resized(img: &RgbImage, w: usize, h: usize) -> RgbImage {
    let mut data = Vec::with_capacity(w * h * 3);
    for y in 0..h {
        for x in 0..w {
            data.extend_from_slice(&img.pixel(x * img.width / w, y * img.height / h));
        }
    }
    RgbImage::new(w, h, data).expect("sizes match")
}

fn main() {
    let dir = std::env::var_os("S2M2_DATA_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/data"));
    let (Ok(left), Ok(right)) = (
        image_io::read_rgb(&dir.join("motorcycle_left.png")),
        image_io::read_rgb(&dir.join("motorcycle_right.png")),
    ) else {
        eprintln!("no Middlebury pair in {}: set S2M2_DATA_DIR", dir.display());
        std::process::exit(2);
    };
    println!("threads {}", rayon::current_num_threads());
    run("motorcycle", &left, &right, 80, 9);
    // S2M2_BENCH_QUICK=1: the Middlebury pair only (for profiling).
    if std::env::var_os("S2M2_BENCH_QUICK").is_some() {
        return;
    }
    let (l, r) = (resized(&left, 1216, 1024), resized(&right, 1216, 1024));
    run("motorcycle 1216x1024", &l, &r, 160, 5);
    let (l, r) = (resized(&left, 2448, 2048), resized(&right, 2448, 2048));
    run("motorcycle 2448x2048", &l, &r, 256, 3);
}
