#![allow(clippy::unwrap_used)]
//! Throughput of the CPU backend's convolution shapes that dominate the network.
use s2m2_core::backend::{Activation, Backend};
use s2m2_core::{CpuBackend, HostTensor};
use std::time::Instant;
const ACT: Activation = Activation::Gelu;
fn main() {
    let be = CpuBackend;
    for &(ci, co, k, h, w) in &[
        (128usize, 128usize, 3usize, 120usize, 160usize),
        (256, 128, 3, 120, 160),
        (256, 128, 1, 120, 160),
        (128, 128, 1, 120, 160),
    ] {
        let x = be
            .upload(
                [1, ci, h, w],
                (0..ci * h * w).map(|i| (i % 13) as f32 * 0.1).collect(),
            )
            .unwrap();
        let wt = HostTensor::new(
            vec![co, ci, k, k],
            (0..co * ci * k * k)
                .map(|i| (i % 7) as f32 * 0.01)
                .collect(),
        )
        .unwrap();
        let b = HostTensor::new(vec![co], vec![0.1; co]).unwrap();
        let _ = be
            .conv2d(&x, &wt, Some(&b), 1, (k / 2, k / 2), ACT)
            .unwrap();
        let t = Instant::now();
        let n = 5;
        for _ in 0..n {
            let _ = be
                .conv2d(&x, &wt, Some(&b), 1, (k / 2, k / 2), ACT)
                .unwrap();
        }
        let s = t.elapsed().as_secs_f64() / n as f64;
        let flop = 2.0 * (co * ci * k * k * h * w) as f64;
        println!(
            "conv {ci}->{co} k{k} {w}x{h}: {:.2} ms, {:.1} GFLOP/s",
            s * 1e3,
            flop / s / 1e9
        );
    }
}
