//! The GPU device layer on whatever adapter wgpu finds (lavapipe in CI): the
//! tiled matrix multiply against a float64 reference on awkward shapes, the
//! row-block split under a forced small binding limit, buffer reuse and the
//! freeing of buffers no frame uses any more.
//!
//! Without an adapter the tests print that they skipped; with `CI` set they
//! fail instead (CI installs Mesa's Vulkan driver). So that a skip shows in
//! the summary, `gpu_adapter_present_or_allowed` fails without an adapter
//! unless `S2M2_ALLOW_NO_GPU=1` says that is expected.

mod common;

use s2m2_core::backend::gpu::{AdapterChoice, GpuContext, GpuError, list_adapters};

/// What was opened, or `None` (skip) without an adapter outside CI.
fn opened<T>(result: Result<T, GpuError>) -> Option<T> {
    common::opened_or_skip(result)
}

/// Fails when no GPU adapter opens, unless `S2M2_ALLOW_NO_GPU=1`: without
/// one, every wgpu test of the workspace passes without running anything,
/// and this is the one that says so in the test summary.
#[test]
fn gpu_adapter_present_or_allowed() {
    if let Err(e) = GpuContext::with_binding_limit(&AdapterChoice::Any, None) {
        let allowed = std::env::var_os("S2M2_ALLOW_NO_GPU").is_some_and(|v| v == "1");
        assert!(
            allowed,
            "no GPU adapter opens ({e}), so the wgpu tests (the wgpu suites of ops.rs, gpu.rs, \
             gpu_split.rs, the wgpu golden tests, the CLI and the daemon on wgpu) skipped \
             without running. Install a Vulkan driver (Debian: apt-get install \
             mesa-vulkan-drivers libvulkan1), or set S2M2_ALLOW_NO_GPU=1 to accept the skip"
        );
        println!("skipped (S2M2_ALLOW_NO_GPU=1): no GPU adapter: {e}");
    }
}

fn context(limit: Option<u64>) -> Option<GpuContext> {
    opened(GpuContext::with_binding_limit(&AdapterChoice::Any, limit))
}

fn random(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    (0..n)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect()
}

fn reference(
    a: &[f32],
    b: &[f32],
    bias: Option<&[f32]>,
    (m, k, n): (usize, usize, usize),
) -> Vec<f64> {
    let mut c = vec![0f64; m * n];
    for i in 0..m {
        for j in 0..n {
            let mut acc = bias.map_or(0.0, |b| f64::from(b[j]));
            for p in 0..k {
                acc += f64::from(a[i * k + p]) * f64::from(b[p * n + j]);
            }
            c[i * n + j] = acc;
        }
    }
    c
}

fn check(ctx: &GpuContext, dims: (usize, usize, usize), with_bias: bool, seed: u64) {
    let (m, k, n) = dims;
    let (a, b, bias) = (
        random(m * k, seed),
        random(k * n, seed + 1),
        random(n, seed + 2),
    );
    let bias = with_bias.then_some(bias.as_slice());
    let got = ctx.matmul(&a, &b, bias, dims).expect("matmul runs");
    let want = reference(&a, &b, bias, dims);
    assert_eq!(got.len(), want.len());
    // f32 accumulation of k products of values in [-1, 1].
    let tol = 1e-6 * (k as f64 + 1.0) * 8.0;
    for (i, (g, w)) in got.iter().zip(&want).enumerate() {
        assert!(
            (f64::from(*g) - w).abs() <= tol,
            "{dims:?} at {i}: {g} vs {w}"
        );
    }
}

#[test]
fn adapters_are_listed_with_their_limits() {
    let list = list_adapters();
    if list.is_empty() {
        assert!(std::env::var_os("CI").is_none(), "no GPU adapter in CI");
        println!("skipped: no adapter");
        return;
    }
    for a in &list {
        assert!(!a.name.is_empty());
        assert!(a.max_storage_buffer_binding_size >= 1 << 20, "{a:?}");
        assert!(a.max_compute_invocations_per_workgroup >= 256, "{a:?}");
    }
}

#[test]
fn matmul_matches_a_float64_reference_on_awkward_shapes() {
    let Some(ctx) = context(None) else { return };
    for (i, dims) in [
        (1, 1, 1),
        (17, 33, 5),
        (64, 1, 130),
        (1, 300, 7),
        (31, 16, 16),
        (100, 77, 3),
    ]
    .into_iter()
    .enumerate()
    {
        check(&ctx, dims, i % 2 == 0, i as u64 * 10);
    }
    assert_eq!(
        ctx.matmul(&[], &[], None, (0, 0, 4)).expect("empty"),
        Vec::<f32>::new()
    );
    assert!(matches!(
        ctx.matmul(&[1.0], &[1.0, 2.0], None, (1, 1, 1)),
        Err(GpuError::Shape(_))
    ));
}

#[test]
fn results_beyond_the_binding_limit_are_computed_in_row_blocks() {
    // 2 KiB per binding: 70 rows of 33 floats do not fit one binding.
    let Some(ctx) = context(Some(2048)) else {
        return;
    };
    check(&ctx, (70, 33, 9), true, 99);
    // b itself may not exceed the limit.
    let big_b = vec![0.0; 64 * 64];
    match ctx.matmul(&vec![0.0; 64], &big_b, None, (1, 64, 64)) {
        Err(GpuError::TooLarge { what, .. }) => assert_eq!(what, "matrix b"),
        other => panic!("expected TooLarge, got {other:?}"),
    }
}

#[test]
fn buffers_are_reused_between_calls() {
    let Some(ctx) = context(None) else { return };
    check(&ctx, (40, 20, 30), false, 5);
    let first = ctx.pool_stats();
    for seed in 0..3 {
        check(&ctx, (40, 20, 30), false, seed);
    }
    let later = ctx.pool_stats();
    assert_eq!(
        later.allocations, first.allocations,
        "{first:?} -> {later:?}"
    );
    assert_eq!(later.high_water_bytes, first.high_water_bytes);
    assert!(later.reuses >= first.reuses + 3 * 6);
}

/// Frames age idle buffers: a size no frame asks for any more is freed after
/// `IDLE_FRAMES` frames, while a size every frame uses is reused, never
/// allocated again.
#[test]
fn idle_buffers_of_a_size_no_longer_used_are_freed() {
    use s2m2_core::backend::Backend;
    use s2m2_core::backend::gpu::{GpuBackend, IDLE_FRAMES};
    let Some(be) = opened(GpuBackend::new(&AdapterChoice::Any)) else {
        return;
    };
    let stats = || be.context().pool_stats();
    // 1 MiB and 4 KiB buffers: distinct size classes.
    let (large, small) = ([1, 1, 512, 512], [1, 1, 32, 32]);
    Backend::begin_frame(&be);
    drop(be.zeros(large).expect("large"));
    drop(be.zeros(small).expect("small"));
    let held = stats();
    // Frames of the small size only: the large buffer stays for IDLE_FRAMES
    // frames, then goes.
    for frame in 1..=IDLE_FRAMES + 1 {
        Backend::begin_frame(&be);
        drop(be.zeros(small).expect("small"));
        let now = stats();
        if frame <= IDLE_FRAMES {
            assert_eq!(
                now.allocated_bytes, held.allocated_bytes,
                "frame {frame}: {now:?}"
            );
        } else {
            assert_eq!(now.frees, held.frees + 1, "{held:?} -> {now:?}");
            assert_eq!(now.allocated_bytes, held.allocated_bytes - (1 << 20));
        }
        assert_eq!(
            now.allocations, held.allocations,
            "the small buffer is reused"
        );
    }
    // Asked for again, the large size is allocated anew.
    Backend::begin_frame(&be);
    drop(be.zeros(large).expect("large"));
    assert_eq!(stats().allocations, held.allocations + 1);
}

/// The backend choice: refusals, a named adapter that must exist, and
/// `auto` never taking a software adapter unless it is named.
#[test]
fn backend_selection() {
    use s2m2_core::BackendChoice;
    use s2m2_core::select::{BackendRequest, SelectedBackend, select_backend};
    let req = |choice, adapter: Option<&str>, f16| BackendRequest {
        choice,
        adapter: adapter.map(str::to_owned),
        f16,
    };
    for bad in [
        req(BackendChoice::Cpu, Some("llvmpipe"), false),
        req(BackendChoice::Cpu, None, true),
        req(BackendChoice::Auto, Some("no-such-adapter-xyz"), false),
        req(BackendChoice::Wgpu, Some("no-such-adapter-xyz"), false),
    ] {
        assert!(select_backend(&bad).is_err(), "{bad:?} accepted");
    }
    let (cpu, note) = select_backend(&req(BackendChoice::Cpu, None, false)).expect("cpu");
    assert!(matches!(cpu, SelectedBackend::Cpu(_)) && note.is_none());
    let hardware = list_adapters().iter().any(|a| !a.software);
    let (auto, note) = select_backend(&req(BackendChoice::Auto, None, false)).expect("auto");
    match auto {
        SelectedBackend::Gpu(g) => assert!(hardware && !g.context().adapter().software),
        SelectedBackend::Cpu(_) => assert!(!hardware && note.is_some(), "says why: {note:?}"),
    }
    // A software adapter by name is taken, by auto too.
    if let Some(soft) = list_adapters().into_iter().find(|a| a.software) {
        let (b, _) = select_backend(&req(BackendChoice::Auto, Some(&soft.name), false))
            .expect("named software adapter");
        assert!(matches!(b, SelectedBackend::Gpu(_)));
    }
}
