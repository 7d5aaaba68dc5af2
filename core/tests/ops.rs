//! Operation-level tests of every `Backend` method, generic over the backend.
//!
//! Each test compares a backend's result with an independent float64
//! reference written here straight from the formulas of NETWORK.md (plain
//! nested loops; no backend helper is used for a reference, except the fixed
//! relative-position table `PositionTables::pair`, which is data, not
//! attention). Inputs are random (a SplitMix64 generator, deterministic) and
//! sizes are deliberately awkward: odd, 1 pixel wide or high, 1 channel, not
//! multiples of any block size, and large enough where a backend splits work
//! (the CPU's im2col bands and attention query blocks).
//!
//! `backend_suite!` at the bottom instantiates the whole suite for one backend;
//! another backend adds one line.
//!
//! Tolerances: an f32 result `a` must satisfy `|a − ref| ≤ rtol·(1 + max|ref|)`
//! over the whole tensor with `rtol = 1e-5` (a few ulps of f32 accumulated over
//! sums of up to a few hundred terms; the CPU backend stays near 1e-6) unless
//! a test says otherwise: single roundings (add, mul, scale, the merges) use
//! 1e-7, pooling and upsampling 1e-6, attention with scores beyond exp's f32
//! range 1e-4 (justified there); pure data movement (concat, slices, batch
//! items, ReLU, the mask) must be exact. The global matching leaves out the
//! disparity/confidence of pixels whose top-2 probabilities are within 1e-3
//! relative (a legitimate argmax flip, NETWORK.md §8), at most 5% of them.

mod common;

use s2m2_core::HostTensor;
use s2m2_core::backend::{Activation, AttentionLayout, AttentionWeights, Backend};
use s2m2_core::network::position::PositionTables;

// ---------------------------------------------------------------------------
// Deterministic random numbers

/// SplitMix64.
struct Rng(u64);

impl Rng {
    fn new(seed: u64) -> Self {
        Self(seed)
    }

    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1).
    fn unit(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.unit()
    }

    fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n as u64) as usize
    }

    fn vec(&mut self, n: usize, lo: f64, hi: f64) -> Vec<f32> {
        (0..n).map(|_| self.range(lo, hi) as f32).collect()
    }
}

// ---------------------------------------------------------------------------
// Moving data and comparing

fn up<B: Backend>(be: &B, shape: [usize; 4], data: &[f32]) -> B::Tensor {
    be.upload(shape, data.to_vec())
        .unwrap_or_else(|e| panic!("upload {shape:?}: {e}"))
}

fn wt<B: Backend>(be: &B, shape: &[usize], data: &[f32]) -> B::Weight {
    let host =
        HostTensor::new(shape.to_vec(), data.to_vec()).expect("weight data matches its shape");
    be.weight(host)
        .unwrap_or_else(|e| panic!("weight {shape:?}: {e}"))
}

/// Downloads `t`, checking its shape.
fn down<B: Backend>(be: &B, t: &B::Tensor, shape: [usize; 4], what: &str) -> Vec<f32> {
    assert_eq!(be.shape(t), shape, "{what}: shape");
    let host = be
        .download(t)
        .unwrap_or_else(|e| panic!("{what}: download: {e}"));
    assert_eq!(host.shape, shape.to_vec(), "{what}: downloaded shape");
    host.data
}

fn ok<T>(what: &str, r: Result<T, s2m2_core::backend::BackendError>) -> T {
    r.unwrap_or_else(|e| panic!("{what}: unexpected error: {e}"))
}

/// `|got − want| ≤ rtol·(1 + max|want|)` everywhere (and no NaN), restricted
/// to the entries where `keep` is true when given.
fn close_where(what: &str, got: &[f32], want: &[f64], rtol: f64, keep: Option<&[bool]>) -> f64 {
    assert_eq!(
        got.len(),
        want.len(),
        "{what}: {} values, want {}",
        got.len(),
        want.len()
    );
    let scale = 1.0 + want.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    let tol = rtol * scale;
    let mut worst: Option<(usize, f64)> = None;
    let mut max_err = 0.0f64;
    for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
        if keep.is_some_and(|k| !k[i]) {
            continue;
        }
        let e = (g as f64 - w).abs();
        let e = if e.is_nan() { f64::INFINITY } else { e };
        max_err = max_err.max(e);
        if e > tol && worst.is_none_or(|(_, we)| e > we) {
            worst = Some((i, e));
        }
    }
    if let Some((i, e)) = worst {
        let bad = got
            .iter()
            .zip(want)
            .filter(|&(&g, &w)| {
                let e = (g as f64 - w).abs();
                e.is_nan() || e > tol
            })
            .count();
        panic!(
            "{what}: {bad} of {} values off; worst at flat index {i}: got {}, want {}, error {e:.3e} > tolerance {tol:.3e}",
            got.len(),
            got[i],
            want[i]
        );
    }
    max_err / scale
}

fn close(what: &str, got: &[f32], want: &[f64], rtol: f64) -> f64 {
    close_where(what, got, want, rtol, None)
}

fn exact(what: &str, got: &[f32], want: &[f32]) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!(
            g.to_bits() == w.to_bits(),
            "{what}: index {i}: got {g}, want {w}"
        );
    }
}

/// Operations expected to fail with an `Err`: a wrong `Ok` or a panic is
/// recorded (panics are caught so that one report lists every failure).
#[derive(Default)]
struct ErrChecks(Vec<String>);

impl ErrChecks {
    fn expect_err<T>(
        &mut self,
        what: &str,
        f: impl FnOnce() -> Result<T, s2m2_core::backend::BackendError>,
    ) {
        match std::panic::catch_unwind(std::panic::AssertUnwindSafe(f)) {
            Ok(Err(_)) => {}
            Ok(Ok(_)) => self.0.push(format!("{what}: returned Ok")),
            Err(payload) => {
                let msg = payload
                    .downcast_ref::<String>()
                    .cloned()
                    .or_else(|| payload.downcast_ref::<&str>().map(|s| s.to_string()))
                    .unwrap_or_default();
                self.0
                    .push(format!("{what}: panicked instead of returning Err ({msg})"));
            }
        }
    }

    fn finish(self, test: &str) {
        assert!(
            self.0.is_empty(),
            "{test}: {} checks failed:\n  {}",
            self.0.len(),
            self.0.join("\n  ")
        );
    }
}

const RTOL: f64 = 1e-5;

// ---------------------------------------------------------------------------
// Scalar references (f64)

/// erf in f64: Taylor series below 3, the continued fraction of erfc above
/// (accurate to ~1e-14; checked against known values in `erf_reference_is_accurate`).
fn erf(x: f64) -> f64 {
    if x < 0.0 {
        return -erf(-x);
    }
    let two_over_sqrt_pi = 2.0 / std::f64::consts::PI.sqrt();
    if x < 3.0 {
        // erf x = 2/√π Σ_n (−1)^n x^(2n+1) / (n! (2n+1))
        let x2 = x * x;
        let mut term = x; // (−1)^n x^(2n+1) / n!
        let mut sum = x;
        for n in 1..200 {
            term *= -x2 / n as f64;
            let add = term / (2 * n + 1) as f64;
            sum += add;
            if add.abs() < 1e-18 {
                break;
            }
        }
        sum * two_over_sqrt_pi
    } else {
        // erfc x = e^(−x²)/√π · 1/(x + (1/2)/(x + 1/(x + (3/2)/(x + 2/(x + …)))))
        let mut t = x;
        for n in (1..=120).rev() {
            t = x + (n as f64 / 2.0) / t;
        }
        1.0 - (-x * x).exp() / (std::f64::consts::PI.sqrt() * t)
    }
}

fn act_ref(x: f64, act: Activation) -> f64 {
    match act {
        Activation::None => x,
        Activation::Gelu => 0.5 * x * (1.0 + erf(x / std::f64::consts::SQRT_2)),
        Activation::Relu => x.max(0.0),
        Activation::Sigmoid => 1.0 / (1.0 + (-x).exp()),
        Activation::Tanh => x.tanh(),
    }
}

fn sigmoid(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

/// `logit(x, e)` with x clamped to [e, 1−e] first.
fn logit(x: f64, e: f64) -> f64 {
    let x = x.clamp(e, 1.0 - e);
    (x / (1.0 - x)).ln()
}

const ALL_ACTS: [Activation; 5] = [
    Activation::None,
    Activation::Gelu,
    Activation::Relu,
    Activation::Sigmoid,
    Activation::Tanh,
];

#[test]
fn erf_reference_is_accurate() {
    let known = [
        (0.1, 0.1124629160182849),
        (0.5, 0.5204998778130465),
        (1.0, 0.8427007929497149),
        (-1.5, -0.9661051464753108),
        (2.0, 0.9953222650189527),
        (3.0, 0.9999779095030014),
        (3.5, 0.9999992569016276),
        (4.0, 0.9999999845827421),
        (5.0, 0.9999999999984626),
    ];
    for (x, want) in known {
        let got = erf(x);
        assert!((got - want).abs() < 1e-14, "erf({x}) = {got}, want {want}");
    }
    assert_eq!(erf(0.0), 0.0);
    // The two branches meet smoothly at 3.
    assert!((erf(3.0 - 1e-12) - erf(3.0)).abs() < 1e-13);
}

// ---------------------------------------------------------------------------
// conv2d

#[derive(Clone, Copy, Debug)]
struct ConvCase {
    n: usize,
    ci: usize,
    co: usize,
    h: usize,
    w: usize,
    kh: usize,
    kw: usize,
    stride: usize,
    pad: (usize, usize),
    bias: bool,
    act: Activation,
}

#[allow(clippy::too_many_arguments)]
fn conv_ref(
    x: &[f32],
    [n, ci, h, w]: [usize; 4],
    wgt: &[f32],
    [co, kh, kw]: [usize; 3],
    bias: Option<&[f32]>,
    stride: usize,
    (ph, pw): (usize, usize),
    act: Activation,
) -> ([usize; 4], Vec<f64>) {
    let ho = (h + 2 * ph - kh) / stride + 1;
    let wo = (w + 2 * pw - kw) / stride + 1;
    let mut out = vec![0.0f64; n * co * ho * wo];
    for img in 0..n {
        for o in 0..co {
            for y in 0..ho {
                for xo in 0..wo {
                    let mut s = bias.map_or(0.0, |b| b[o] as f64);
                    for i in 0..ci {
                        for ky in 0..kh {
                            let iy = (y * stride + ky) as isize - ph as isize;
                            if iy < 0 || iy >= h as isize {
                                continue;
                            }
                            for kx in 0..kw {
                                let ix = (xo * stride + kx) as isize - pw as isize;
                                if ix < 0 || ix >= w as isize {
                                    continue;
                                }
                                let xv =
                                    x[((img * ci + i) * h + iy as usize) * w + ix as usize] as f64;
                                s += xv * wgt[((o * ci + i) * kh + ky) * kw + kx] as f64;
                            }
                        }
                    }
                    out[((img * co + o) * ho + y) * wo + xo] = act_ref(s, act);
                }
            }
        }
    }
    ([n, co, ho, wo], out)
}

/// Runs one convolution case; `gain` sets the spread of the pre-activations.
fn run_conv<B: Backend>(be: &B, rng: &mut Rng, c: ConvCase, gain: f64, rtol: f64) -> f64 {
    let what = format!("conv2d {c:?}");
    let x = rng.vec(c.n * c.ci * c.h * c.w, -1.0, 1.0);
    // Weights ~ gain/√fan_in keep the outputs O(gain) whatever the kernel.
    let ws = gain * (3.0 / (c.ci * c.kh * c.kw) as f64).sqrt();
    let wv = rng.vec(c.co * c.ci * c.kh * c.kw, -ws, ws);
    let bv = rng.vec(c.co, -0.5 * gain, 0.5 * gain);
    let xt = up(be, [c.n, c.ci, c.h, c.w], &x);
    let w = wt(be, &[c.co, c.ci, c.kh, c.kw], &wv);
    let b = c.bias.then(|| wt(be, &[c.co], &bv));
    let y = ok(
        &what,
        be.conv2d(&xt, &w, b.as_ref(), c.stride, c.pad, c.act),
    );
    let (shape, want) = conv_ref(
        &x,
        [c.n, c.ci, c.h, c.w],
        &wv,
        [c.co, c.kh, c.kw],
        c.bias.then_some(&bv[..]),
        c.stride,
        c.pad,
        c.act,
    );
    let got = down(be, &y, shape, &what);
    close(&what, &got, &want, rtol)
}

#[allow(clippy::too_many_arguments)]
fn cc(
    n: usize,
    ci: usize,
    co: usize,
    h: usize,
    w: usize,
    (kh, kw): (usize, usize),
    stride: usize,
    pad: (usize, usize),
    bias: bool,
    act: Activation,
) -> ConvCase {
    ConvCase {
        n,
        ci,
        co,
        h,
        w,
        kh,
        kw,
        stride,
        pad,
        bias,
        act,
    }
}

fn conv2d_kernels<B: Backend>(be: &B) {
    use Activation::*;
    let mut rng = Rng::new(1);
    let cases = [
        // 1x1 (the CPU's pointwise path), also 1 channel in and out and a 1-pixel-wide map
        cc(1, 3, 16, 7, 9, (1, 1), 1, (0, 0), true, Gelu),
        cc(1, 16, 16, 5, 3, (1, 1), 1, (0, 0), false, None),
        cc(1, 1, 1, 5, 1, (1, 1), 1, (0, 0), true, None),
        // 1x1 with stride 2 (not pointwise any more)
        cc(1, 4, 5, 7, 9, (1, 1), 2, (0, 0), true, None),
        // 3x3 pad 1, odd sizes, 1 pixel wide / high / both
        cc(1, 5, 7, 11, 13, (3, 3), 1, (1, 1), true, None),
        cc(1, 5, 7, 11, 13, (3, 3), 1, (1, 1), false, None),
        cc(1, 3, 2, 9, 1, (3, 3), 1, (1, 1), true, None),
        cc(1, 3, 2, 1, 9, (3, 3), 1, (1, 1), true, None),
        cc(1, 2, 3, 1, 1, (3, 3), 1, (1, 1), true, None),
        cc(1, 1, 4, 6, 5, (3, 3), 1, (1, 1), true, None),
        cc(1, 6, 1, 6, 5, (3, 3), 1, (1, 1), false, None),
        // 5x5 stride 2 pad 2 (conv1_down), odd and even sizes
        cc(1, 3, 6, 13, 11, (5, 5), 2, (2, 2), true, None),
        cc(1, 3, 6, 8, 10, (5, 5), 2, (2, 2), false, None),
        cc(1, 2, 3, 1, 3, (5, 5), 2, (2, 2), true, None),
        // 3x3 stride 2 pad 1 (conv2_down)
        cc(1, 6, 4, 9, 15, (3, 3), 2, (1, 1), true, None),
        cc(1, 6, 4, 8, 10, (3, 3), 2, (1, 1), false, None),
        cc(1, 2, 2, 1, 1, (3, 3), 2, (1, 1), true, None),
        // 3x1 pad (1, 0) and 1x3 pad (0, 1) (the GRU's convolutions)
        cc(1, 6, 3, 7, 5, (3, 1), 1, (1, 0), true, None),
        cc(1, 6, 3, 7, 5, (1, 3), 1, (0, 1), true, None),
        cc(1, 4, 2, 1, 5, (3, 1), 1, (1, 0), false, None),
        cc(1, 4, 2, 5, 1, (1, 3), 1, (0, 1), false, None),
        // no padding
        cc(1, 3, 2, 6, 7, (3, 3), 1, (0, 0), true, None),
    ];
    for c in cases {
        run_conv(be, &mut rng, c, 1.0, RTOL);
    }
}

fn conv2d_activations<B: Backend>(be: &B) {
    let mut rng = Rng::new(2);
    for act in ALL_ACTS {
        // gain 3: pre-activations spread over about ±6, where every activation bends.
        run_conv(
            be,
            &mut rng,
            cc(1, 4, 5, 7, 6, (3, 3), 1, (1, 1), true, act),
            3.0,
            RTOL,
        );
        run_conv(
            be,
            &mut rng,
            cc(1, 4, 5, 7, 6, (1, 1), 1, (0, 0), true, act),
            3.0,
            RTOL,
        );
        run_conv(
            be,
            &mut rng,
            cc(1, 4, 5, 7, 6, (3, 3), 2, (1, 1), false, act),
            3.0,
            RTOL,
        );
    }
}

fn conv2d_batch<B: Backend>(be: &B) {
    use Activation::*;
    let mut rng = Rng::new(3);
    run_conv(
        be,
        &mut rng,
        cc(2, 4, 3, 6, 7, (3, 3), 1, (1, 1), true, Relu),
        1.0,
        RTOL,
    );
    run_conv(
        be,
        &mut rng,
        cc(2, 3, 5, 5, 9, (1, 1), 1, (0, 0), true, Gelu),
        1.0,
        RTOL,
    );
    run_conv(
        be,
        &mut rng,
        cc(2, 3, 4, 9, 7, (5, 5), 2, (2, 2), true, None),
        1.0,
        RTOL,
    );
    run_conv(
        be,
        &mut rng,
        cc(2, 5, 2, 7, 4, (3, 1), 1, (1, 0), false, Sigmoid),
        1.0,
        RTOL,
    );
}

/// Large enough that the CPU's im2col is split into row bands: k = 64·3·3 = 576,
/// 576·160 = 92 160 floats per output row, so 4 Mi floats hold 45 rows and the
/// 200 output rows take 5 bands (the last one partial).
fn conv2d_bands<B: Backend>(be: &B) {
    let mut rng = Rng::new(4);
    let c = cc(
        1,
        64,
        3,
        200,
        160,
        (3, 3),
        1,
        (1, 1),
        true,
        Activation::Gelu,
    );
    run_conv(be, &mut rng, c, 1.0, RTOL);
    // Stride 2 over several bands too: 200x161 → 100x81 output, k·81 = 46 656
    // floats per row, 89 rows per band, so 2 bands (89 + 11).
    let c = cc(
        1,
        64,
        2,
        200,
        161,
        (3, 3),
        2,
        (1, 1),
        false,
        Activation::None,
    );
    run_conv(be, &mut rng, c, 1.0, RTOL);
    // Two images, each over 3 bands (100 rows of 45 + 45 + 10): the column
    // buffer is reused across images and bands.
    let c = cc(
        2,
        64,
        2,
        100,
        160,
        (3, 3),
        1,
        (1, 1),
        true,
        Activation::None,
    );
    run_conv(be, &mut rng, c, 1.0, RTOL);
}

// ---------------------------------------------------------------------------
// conv_transpose2d

/// `out[o, y, x] = b[o] + Σ_i Σ_{ky,kx} x[i, y', x'] w[i, o, ky, kx]` with
/// `y = y'·s + ky − pad`, `x = x'·s + kx − pad`; weight `[ci, co, kh, kw]`.
#[allow(clippy::too_many_arguments)]
fn conv_t_ref(
    x: &[f32],
    [n, ci, h, w]: [usize; 4],
    wgt: &[f32],
    [co, kh, kw]: [usize; 3],
    bias: Option<&[f32]>,
    stride: usize,
    pad: usize,
    act: Activation,
) -> ([usize; 4], Vec<f64>) {
    let ho = (h - 1) * stride + kh - 2 * pad;
    let wo = (w - 1) * stride + kw - 2 * pad;
    let mut out = vec![0.0f64; n * co * ho * wo];
    for img in 0..n {
        for o in 0..co {
            let b = bias.map_or(0.0, |b| b[o] as f64);
            out[(img * co + o) * ho * wo..(img * co + o + 1) * ho * wo].fill(b);
            for i in 0..ci {
                for yi in 0..h {
                    for xi in 0..w {
                        let xv = x[((img * ci + i) * h + yi) * w + xi] as f64;
                        for ky in 0..kh {
                            let y = (yi * stride + ky) as isize - pad as isize;
                            if y < 0 || y >= ho as isize {
                                continue;
                            }
                            for kx in 0..kw {
                                let xx = (xi * stride + kx) as isize - pad as isize;
                                if xx < 0 || xx >= wo as isize {
                                    continue;
                                }
                                out[((img * co + o) * ho + y as usize) * wo + xx as usize] +=
                                    xv * wgt[((i * co + o) * kh + ky) * kw + kx] as f64;
                            }
                        }
                    }
                }
            }
        }
    }
    for v in &mut out {
        *v = act_ref(*v, act);
    }
    ([n, co, ho, wo], out)
}

#[allow(clippy::too_many_arguments)]
fn conv_t_inputs(
    rng: &mut Rng,
    n: usize,
    ci: usize,
    co: usize,
    h: usize,
    w: usize,
    k: usize,
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let x = rng.vec(n * ci * h * w, -1.0, 1.0);
    let ws = (3.0 / (ci * k * k) as f64).sqrt();
    let wv = rng.vec(ci * co * k * k, -ws, ws);
    let bv = rng.vec(co, -0.5, 0.5);
    (x, wv, bv)
}

fn conv_transpose2d<B: Backend>(be: &B) {
    use Activation::*;
    let mut rng = Rng::new(5);
    // (n, ci, co, h, w, kernel, stride, pad, bias, act)
    let cases = [
        (2, 3, 5, 6, 7, 3, 1, 1, true, None),
        (1, 1, 16, 5, 9, 3, 1, 1, true, Relu), // conv_disp: 1→16
        (1, 3, 4, 1, 1, 3, 1, 1, false, None),
        (1, 4, 2, 7, 1, 3, 1, 1, true, Gelu),
        (1, 4, 3, 5, 1, 2, 2, 0, true, Relu), // conv_x: kernel 2 stride 2
        (2, 6, 9, 3, 5, 2, 2, 0, false, None),
        (1, 5, 3, 1, 1, 2, 2, 0, true, None),
        (1, 48, 9, 4, 5, 1, 1, 0, true, None), // 1x1 (the m1 head)
        (2, 3, 1, 3, 2, 1, 1, 0, false, Tanh),
        (1, 2, 3, 4, 5, 3, 1, 0, true, None), // stride 1, no padding: grows by 2
    ];
    for (n, ci, co, h, w, k, s, p, bias, act) in cases {
        let what = format!(
            "conv_transpose2d n{n} ci{ci} co{co} {h}x{w} k{k} s{s} p{p} bias {bias} {act:?}"
        );
        let (x, wv, bv) = conv_t_inputs(&mut rng, n, ci, co, h, w, k);
        let xt = up(be, [n, ci, h, w], &x);
        let wgt = wt(be, &[ci, co, k, k], &wv);
        let b = bias.then(|| wt(be, &[co], &bv));
        let y = ok(&what, be.conv_transpose2d(&xt, &wgt, b.as_ref(), s, p, act));
        let (shape, want) = conv_t_ref(
            &x,
            [n, ci, h, w],
            &wv,
            [co, k, k],
            bias.then_some(&bv[..]),
            s,
            p,
            act,
        );
        let got = down(be, &y, shape, &what);
        close(&what, &got, &want, RTOL);
    }
}

/// Combinations the network never uses: a backend may refuse them with an
/// error (never a panic); if it computes them, the result must be right.
fn conv_transpose2d_unsupported<B: Backend>(be: &B) {
    let mut rng = Rng::new(6);
    let mut refused = 0;
    // (ci, co, h, w, kernel, stride, pad)
    let cases = [
        (2, 3, 4, 5, 3, 2, 1),
        (2, 3, 4, 5, 2, 2, 1),
        (2, 2, 3, 3, 4, 2, 1),
        (1, 2, 3, 4, 1, 3, 0),
    ];
    for (ci, co, h, w, k, s, p) in cases {
        let what = format!("conv_transpose2d k{k} s{s} p{p}");
        let (x, wv, bv) = conv_t_inputs(&mut rng, 1, ci, co, h, w, k);
        let xt = up(be, [1, ci, h, w], &x);
        let wgt = wt(be, &[ci, co, k, k], &wv);
        let b = wt(be, &[co], &bv);
        match be.conv_transpose2d(&xt, &wgt, Some(&b), s, p, Activation::None) {
            Err(_) => refused += 1,
            Ok(y) => {
                let (shape, want) = conv_t_ref(
                    &x,
                    [1, ci, h, w],
                    &wv,
                    [co, k, k],
                    Some(&bv),
                    s,
                    p,
                    Activation::None,
                );
                let got = down(be, &y, shape, &what);
                close(&what, &got, &want, RTOL);
            }
        }
    }
    println!(
        "conv_transpose2d: {refused} of {} unusual combinations refused with an error",
        cases.len()
    );
}

// ---------------------------------------------------------------------------
// linear, activation, elementwise, data movement

fn linear<B: Backend>(be: &B) {
    use Activation::*;
    let mut rng = Rng::new(7);
    // (n, in, out, h, w, bias, act)
    let cases = [
        (2, 7, 5, 3, 5, true, Gelu),
        (1, 1, 3, 1, 1, false, None),
        (1, 16, 32, 4, 9, true, None),
        (2, 9, 1, 1, 7, true, Tanh),
        (1, 32, 16, 13, 1, false, Relu),
        (1, 5, 6, 3, 3, true, Sigmoid),
    ];
    for (n, ci, co, h, w, bias, act) in cases {
        let what = format!("linear n{n} {ci}->{co} {h}x{w} bias {bias} {act:?}");
        let x = rng.vec(n * ci * h * w, -1.0, 1.0);
        let ws = 2.0 * (3.0 / ci as f64).sqrt();
        let wv = rng.vec(co * ci, -ws, ws);
        let bv = rng.vec(co, -1.0, 1.0);
        let xt = up(be, [n, ci, h, w], &x);
        let wgt = wt(be, &[co, ci], &wv);
        let b = bias.then(|| wt(be, &[co], &bv));
        let y = ok(&what, be.linear(&xt, &wgt, b.as_ref(), act));
        let hw = h * w;
        let mut want = vec![0.0f64; n * co * hw];
        for img in 0..n {
            for o in 0..co {
                for p in 0..hw {
                    let mut s = if bias { bv[o] as f64 } else { 0.0 };
                    for i in 0..ci {
                        s += wv[o * ci + i] as f64 * x[(img * ci + i) * hw + p] as f64;
                    }
                    want[(img * co + o) * hw + p] = act_ref(s, act);
                }
            }
        }
        let got = down(be, &y, [n, co, h, w], &what);
        close(&what, &got, &want, RTOL);
    }
}

fn activation<B: Backend>(be: &B) {
    let mut rng = Rng::new(8);
    let shape = [2, 3, 5, 7];
    let mut x = rng.vec(shape.iter().product(), -6.0, 6.0);
    // exact and extreme values
    x[..10].copy_from_slice(&[0.0, -0.0, 1.0, -1.0, 20.0, -20.0, 80.0, -80.0, 1e-6, -3.0]);
    for act in ALL_ACTS {
        let what = format!("activation {act:?}");
        let y = ok(&what, be.activation(up(be, shape, &x), act));
        let got = down(be, &y, shape, &what);
        if matches!(act, Activation::None | Activation::Relu) {
            let want: Vec<f32> = x
                .iter()
                .map(|&v| {
                    if act == Activation::Relu {
                        v.max(0.0)
                    } else {
                        v
                    }
                })
                .collect();
            exact(&what, &got, &want);
        } else {
            let want: Vec<f64> = x.iter().map(|&v| act_ref(v as f64, act)).collect();
            close(&what, &got, &want, RTOL);
        }
    }
}

fn add_mul_scale<B: Backend>(be: &B) {
    let mut rng = Rng::new(9);
    for shape in [[2, 3, 5, 7], [1, 1, 1, 1], [1, 4, 1, 9]] {
        let len: usize = shape.iter().product();
        let a = rng.vec(len, -3.0, 3.0);
        let b = rng.vec(len, -3.0, 3.0);
        let y = ok("add", be.add(up(be, shape, &a), &up(be, shape, &b)));
        let want: Vec<f64> = a
            .iter()
            .zip(&b)
            .map(|(&x, &y)| x as f64 + y as f64)
            .collect();
        // One f32 rounding per element.
        close("add", &down(be, &y, shape, "add"), &want, 1e-7);
        let y = ok("mul", be.mul(up(be, shape, &a), &up(be, shape, &b)));
        let want: Vec<f64> = a
            .iter()
            .zip(&b)
            .map(|(&x, &y)| x as f64 * y as f64)
            .collect();
        close("mul", &down(be, &y, shape, "mul"), &want, 1e-7);
        for s in [0.01f32, -2.5, 100.0, 0.0] {
            let xt = up(be, shape, &a);
            let y = ok("scale", be.scale(&xt, s));
            let want: Vec<f64> = a.iter().map(|&x| x as f64 * s as f64).collect();
            close(
                &format!("scale {s}"),
                &down(be, &y, shape, "scale"),
                &want,
                1e-7,
            );
            // the input is left alone
            exact("scale input", &down(be, &xt, shape, "scale input"), &a);
        }
    }
}

fn concat<B: Backend>(be: &B) {
    let mut rng = Rng::new(10);
    let (n, h, w) = (2, 3, 5);
    let chans = [2, 1, 3];
    let parts: Vec<Vec<f32>> = chans
        .iter()
        .map(|&c| rng.vec(n * c * h * w, -1.0, 1.0))
        .collect();
    let ts: Vec<B::Tensor> = parts
        .iter()
        .zip(&chans)
        .map(|(p, &c)| up(be, [n, c, h, w], p))
        .collect();
    let refs: Vec<&B::Tensor> = ts.iter().collect();
    let y = ok("concat", be.concat(&refs));
    let ctot: usize = chans.iter().sum();
    let mut want = Vec::new();
    for img in 0..n {
        for (p, &c) in parts.iter().zip(&chans) {
            want.extend_from_slice(&p[img * c * h * w..(img + 1) * c * h * w]);
        }
    }
    exact("concat", &down(be, &y, [n, ctot, h, w], "concat"), &want);
    // a single part
    let y = ok("concat of one", be.concat(&refs[1..2]));
    exact(
        "concat of one",
        &down(be, &y, [n, 1, h, w], "concat of one"),
        &parts[1],
    );
    // 1-pixel-wide maps, batch 1
    let a = rng.vec(3 * 4, -1.0, 1.0);
    let b = rng.vec(2 * 4, -1.0, 1.0);
    let y = ok(
        "concat 1 wide",
        be.concat(&[&up(be, [1, 3, 4, 1], &a), &up(be, [1, 2, 4, 1], &b)]),
    );
    let want: Vec<f32> = a.iter().chain(&b).copied().collect();
    exact(
        "concat 1 wide",
        &down(be, &y, [1, 5, 4, 1], "concat 1 wide"),
        &want,
    );
}

fn slice_and_batch_item<B: Backend>(be: &B) {
    let mut rng = Rng::new(11);
    let [n, c, h, w] = [3, 7, 3, 5];
    let x = rng.vec(n * c * h * w, -1.0, 1.0);
    let xt = up(be, [n, c, h, w], &x);
    let plane = h * w;
    for (start, len) in [(0, 7), (0, 1), (3, 4), (6, 1), (2, 3)] {
        let what = format!("slice_channels {start}+{len}");
        let y = ok(&what, be.slice_channels(&xt, start, len));
        let mut want = Vec::new();
        for img in 0..n {
            want.extend_from_slice(&x[(img * c + start) * plane..(img * c + start + len) * plane]);
        }
        exact(&what, &down(be, &y, [n, len, h, w], &what), &want);
    }
    for index in 0..n {
        let what = format!("batch_item {index}");
        let y = ok(&what, be.batch_item(&xt, index));
        exact(
            &what,
            &down(be, &y, [1, c, h, w], &what),
            &x[index * c * plane..(index + 1) * c * plane],
        );
    }
    // the source is unchanged
    exact("slice source", &down(be, &xt, [n, c, h, w], "source"), &x);
}

// ---------------------------------------------------------------------------
// norms

fn group_norm<B: Backend>(be: &B) {
    let mut rng = Rng::new(12);
    // (n, c, h, w, offset, spread): the offset moves the mean away from 0
    // (variance must be computed about the mean, not as E[x²] − E[x]² in f32);
    // a spread of 0.005 gives a variance of ~8e-6, comparable to eps = 1e-5,
    // so eps must be exactly 1e-5 and inside the square root.
    for (n, c, h, w, offset, spread) in [
        (2, 16, 5, 7, 0.0, 1.0),
        (1, 8, 1, 9, 0.5, 1.0),
        (1, 24, 3, 3, 3.0, 1.0),
        (2, 8, 1, 1, 0.0, 1.0),
        (1, 64, 6, 5, 10.0, 1.0),
        (1, 16, 3, 4, 0.0, 0.005),
    ] {
        let groups = 8;
        let what = format!("group_norm n{n} c{c} {h}x{w} offset {offset} spread {spread}");
        let x = rng.vec(n * c * h * w, offset - spread, offset + spread);
        let g = rng.vec(c, 0.5, 1.5);
        let b = rng.vec(c, -0.5, 0.5);
        let y = ok(
            &what,
            be.group_norm(
                up(be, [n, c, h, w], &x),
                groups,
                &wt(be, &[c], &g),
                &wt(be, &[c], &b),
            ),
        );
        let cg = c / groups;
        let hw = h * w;
        let mut want = vec![0.0f64; x.len()];
        for img in 0..n {
            for grp in 0..groups {
                let idx = |ch: usize, p: usize| ((img * c + grp * cg + ch) * hw) + p;
                let count = (cg * hw) as f64;
                let mut mean = 0.0;
                for ch in 0..cg {
                    for p in 0..hw {
                        mean += x[idx(ch, p)] as f64;
                    }
                }
                mean /= count;
                let mut var = 0.0;
                for ch in 0..cg {
                    for p in 0..hw {
                        var += (x[idx(ch, p)] as f64 - mean).powi(2);
                    }
                }
                var /= count; // biased
                for ch in 0..cg {
                    let k = grp * cg + ch;
                    for p in 0..hw {
                        want[idx(ch, p)] = (x[idx(ch, p)] as f64 - mean) / (var + 1e-5).sqrt()
                            * g[k] as f64
                            + b[k] as f64;
                    }
                }
            }
        }
        close(&what, &down(be, &y, [n, c, h, w], &what), &want, RTOL);
    }
}

fn layer_norm_ref(
    x: &[f32],
    [n, c, h, w]: [usize; 4],
    affine: Option<(&[f32], &[f32])>,
) -> Vec<f64> {
    let hw = h * w;
    let mut out = vec![0.0f64; x.len()];
    for img in 0..n {
        for p in 0..hw {
            let at = |ch: usize| (img * c + ch) * hw + p;
            let mean = (0..c).map(|ch| x[at(ch)] as f64).sum::<f64>() / c as f64;
            let var = (0..c)
                .map(|ch| (x[at(ch)] as f64 - mean).powi(2))
                .sum::<f64>()
                / c as f64;
            for ch in 0..c {
                let (g, b) = affine.map_or((1.0, 0.0), |(g, b)| (g[ch] as f64, b[ch] as f64));
                out[at(ch)] = (x[at(ch)] as f64 - mean) / (var + 1e-5).sqrt() * g + b;
            }
        }
    }
    out
}

fn layer_norm<B: Backend>(be: &B) {
    let mut rng = Rng::new(13);
    // 17x31 = 527 pixels: not a multiple of any pixel block (the CPU uses 256).
    // (n, c, h, w, offset, spread): spread 0.005 makes eps = 1e-5 matter, as
    // in `group_norm`.
    for (n, c, h, w, offset, spread) in [
        (2, 7, 3, 5, 0.0, 1.0),
        (1, 16, 17, 31, 2.0, 1.0),
        (1, 1, 2, 3, 0.0, 1.0),
        (2, 32, 1, 9, -5.0, 1.0),
        (1, 3, 1, 1, 0.0, 1.0),
        (1, 16, 3, 5, 0.0, 0.005),
    ] {
        let shape = [n, c, h, w];
        let x = rng.vec(n * c * h * w, offset - spread, offset + spread);
        let xt = up(be, shape, &x);
        let what = format!("layer_norm {shape:?} no affine");
        let y = ok(&what, be.layer_norm(&xt, None));
        close(
            &what,
            &down(be, &y, shape, &what),
            &layer_norm_ref(&x, shape, None),
            RTOL,
        );
        let g = rng.vec(c, -1.5, 1.5);
        let b = rng.vec(c, -0.5, 0.5);
        let what = format!("layer_norm {shape:?} affine");
        let (gw, bw) = (wt(be, &[c], &g), wt(be, &[c], &b));
        let y = ok(&what, be.layer_norm(&xt, Some((&gw, &bw))));
        close(
            &what,
            &down(be, &y, shape, &what),
            &layer_norm_ref(&x, shape, Some((&g, &b))),
            RTOL,
        );
    }
}

// ---------------------------------------------------------------------------
// resampling

fn avg_pool2_ref(x: &[f32], [n, c, h, w]: [usize; 4]) -> ([usize; 4], Vec<f64>) {
    let (ho, wo) = (h / 2, w / 2);
    let mut out = vec![0.0f64; n * c * ho * wo];
    for pl in 0..n * c {
        for y in 0..ho {
            for xx in 0..wo {
                let mut s = 0.0;
                for dy in 0..2 {
                    for dx in 0..2 {
                        s += x[(pl * h + 2 * y + dy) * w + 2 * xx + dx] as f64;
                    }
                }
                out[(pl * ho + y) * wo + xx] = s / 4.0;
            }
        }
    }
    ([n, c, ho, wo], out)
}

fn avg_pool2<B: Backend>(be: &B) {
    let mut rng = Rng::new(14);
    for shape in [[2, 3, 6, 8], [1, 1, 2, 2], [1, 2, 4, 2], [1, 5, 2, 10]] {
        let what = format!("avg_pool2 {shape:?}");
        let x = rng.vec(shape.iter().product(), -2.0, 2.0);
        let y = ok(&what, be.avg_pool2(&up(be, shape, &x)));
        let (oshape, want) = avg_pool2_ref(&x, shape);
        close(&what, &down(be, &y, oshape, &what), &want, 1e-6);
    }
    // Odd sizes never occur in the network (sizes are multiples of 32): a
    // backend may refuse them; if it pools, it must floor like PyTorch.
    for shape in [[1, 2, 5, 4], [1, 1, 4, 7], [1, 1, 3, 3]] {
        let what = format!("avg_pool2 {shape:?}");
        let x = rng.vec(shape.iter().product(), -2.0, 2.0);
        if let Ok(y) = be.avg_pool2(&up(be, shape, &x)) {
            let (oshape, want) = avg_pool2_ref(&x, shape);
            close(&what, &down(be, &y, oshape, &what), &want, 1e-6);
        }
    }
}

/// Bilinear ×2 with align_corners = false: `src = max((o + 0.5)/2 − 0.5, 0)`,
/// `i0 = ⌊src⌋`, `i1 = min(i0 + 1, n − 1)`.
fn upsample2_ref(x: &[f32], [n, c, h, w]: [usize; 4]) -> Vec<f64> {
    let taps = |o: usize, len: usize| {
        let src = ((o as f64 + 0.5) / 2.0 - 0.5).max(0.0);
        let i0 = (src.floor() as usize).min(len - 1);
        let i1 = (i0 + 1).min(len - 1);
        (i0, i1, src - i0 as f64)
    };
    let (ho, wo) = (2 * h, 2 * w);
    let mut out = vec![0.0f64; n * c * ho * wo];
    for pl in 0..n * c {
        let at = |y: usize, xx: usize| x[(pl * h + y) * w + xx] as f64;
        for oy in 0..ho {
            let (y0, y1, fy) = taps(oy, h);
            for ox in 0..wo {
                let (x0, x1, fx) = taps(ox, w);
                let top = at(y0, x0) * (1.0 - fx) + at(y0, x1) * fx;
                let bot = at(y1, x0) * (1.0 - fx) + at(y1, x1) * fx;
                out[(pl * ho + oy) * wo + ox] = top * (1.0 - fy) + bot * fy;
            }
        }
    }
    out
}

fn upsample2<B: Backend>(be: &B) {
    let mut rng = Rng::new(15);
    for shape in [
        [2, 3, 5, 7],
        [1, 2, 4, 1],
        [1, 1, 1, 1],
        [1, 1, 1, 6],
        [1, 4, 8, 8],
    ] {
        let what = format!("upsample2 {shape:?}");
        let x = rng.vec(shape.iter().product(), -2.0, 2.0);
        let y = ok(&what, be.upsample2(&up(be, shape, &x)));
        let [n, c, h, w] = shape;
        close(
            &what,
            &down(be, &y, [n, c, 2 * h, 2 * w], &what),
            &upsample2_ref(&x, shape),
            1e-6,
        );
    }
}

// ---------------------------------------------------------------------------
// gated mixes

fn gate_mix<B: Backend>(be: &B) {
    let mut rng = Rng::new(16);
    let shape = [2, 3, 4, 5];
    let len: usize = shape.iter().product();
    let out = rng.vec(len, -1.0, 1.0);
    // gates well outside [0.01, 0.99] as well as inside, and the bounds themselves
    let mut gate = rng.vec(len, -0.5, 1.5);
    gate[..6].copy_from_slice(&[0.0, 1.0, 0.01, 0.99, 0.5, -3.0]);
    let a = rng.vec(len, -2.0, 2.0);
    let b = rng.vec(len, -2.0, 2.0);
    let y = ok(
        "gate_mix",
        be.gate_mix(
            up(be, shape, &out),
            &up(be, shape, &gate),
            &up(be, shape, &a),
            &up(be, shape, &b),
        ),
    );
    let want: Vec<f64> = (0..len)
        .map(|i| {
            let g = (gate[i] as f64).clamp(0.01, 0.99);
            out[i] as f64 + g * a[i] as f64 + (1.0 - g) * b[i] as f64
        })
        .collect();
    close("gate_mix", &down(be, &y, shape, "gate_mix"), &want, RTOL);
}

fn gru_mix<B: Backend>(be: &B) {
    let mut rng = Rng::new(17);
    let shape = [1, 5, 3, 7];
    let len: usize = shape.iter().product();
    let h = rng.vec(len, -1.0, 1.0);
    let mut z = rng.vec(len, 0.0, 1.0);
    z[..2].copy_from_slice(&[0.0, 1.0]);
    let q = rng.vec(len, -1.0, 1.0);
    let y = ok(
        "gru_mix",
        be.gru_mix(up(be, shape, &h), &up(be, shape, &z), &up(be, shape, &q)),
    );
    let want: Vec<f64> = (0..len)
        .map(|i| (1.0 - z[i] as f64) * h[i] as f64 + z[i] as f64 * q[i] as f64)
        .collect();
    close("gru_mix", &down(be, &y, shape, "gru_mix"), &want, RTOL);
}

// ---------------------------------------------------------------------------
// attention

struct AttnParams {
    heads: usize,
    q: Vec<f32>,
    k: Vec<f32>,
    v: Vec<f32>,
    vb: Vec<f32>,
    proj: Vec<f32>,
    /// `pe_proj` weight `[head_dim, 32]` and bias `[head_dim]`.
    pe: Option<(Vec<f32>, Vec<f32>)>,
}

/// `qk_gain` scales the q and k weights: 1 gives scores of std ≈ 6 (a
/// softmax far from uniform but not one-hot).
fn attn_params(rng: &mut Rng, d: usize, heads: usize, pe: bool, qk_gain: f64) -> AttnParams {
    let hd = d / heads;
    let s = (3.0 / d as f64).sqrt();
    let sq = 2.5 * s * qk_gain;
    AttnParams {
        heads,
        q: rng.vec(d * d, -sq, sq),
        k: rng.vec(d * d, -sq, sq),
        v: rng.vec(d * d, -s, s),
        vb: rng.vec(d, -0.5, 0.5),
        proj: rng.vec(d * d, -s, s),
        pe: pe.then(|| (rng.vec(hd * 32, -1.0, 1.0), rng.vec(hd, -0.5, 0.5))),
    }
}

fn attn_weights<B: Backend>(be: &B, p: &AttnParams, d: usize) -> AttentionWeights<B::Weight> {
    let hd = d / p.heads;
    AttentionWeights {
        heads: p.heads,
        q: wt(be, &[d, d], &p.q),
        k: wt(be, &[d, d], &p.k),
        v: wt(be, &[d, d], &p.v),
        v_bias: wt(be, &[d], &p.vb),
        proj: wt(be, &[d, d], &p.proj),
        position: p
            .pe
            .as_ref()
            .map(|(w, b)| (wt(be, &[hd, 32], w), wt(be, &[hd], b))),
    }
}

/// `proj(attn(x))` in f64, token by token, straight from NETWORK.md §2.
fn attention_ref(
    x: &[f32],
    [n, d, h, w]: [usize; 4],
    p: &AttnParams,
    layout: AttentionLayout,
    cross: bool,
) -> Vec<f64> {
    let hw = h * w;
    let hd = d / p.heads;
    // token-major projections [n, hw, d]
    let project = |m: &[f32], bias: Option<&[f32]>| {
        let mut out = vec![0.0f64; n * hw * d];
        for img in 0..n {
            for t in 0..hw {
                for o in 0..d {
                    let mut s = bias.map_or(0.0, |b| b[o] as f64);
                    for i in 0..d {
                        s += m[o * d + i] as f64 * x[(img * d + i) * hw + t] as f64;
                    }
                    out[(img * hw + t) * d + o] = s;
                }
            }
        }
        out
    };
    let q = project(&p.q, None);
    let k = project(&p.k, None);
    let v = project(&p.v, Some(&p.vb));
    let scale = (hd as f64).powf(-0.5);
    let tables = p.pe.as_ref().map(|_| PositionTables::new(h, w));
    let seqs: Vec<Vec<usize>> = match layout {
        AttentionLayout::Row => (0..h)
            .map(|y| (0..w).map(|xx| y * w + xx).collect())
            .collect(),
        AttentionLayout::Grid => vec![(0..hw).collect()],
    };
    let mut merged = vec![0.0f64; n * hw * d];
    for img in 0..n {
        let kv = if cross { 1 - img } else { img };
        for seq in &seqs {
            for head in 0..p.heads {
                let c0 = head * hd;
                for &ti in seq {
                    let qi = &q[(img * hw + ti) * d + c0..][..hd];
                    let mut a: Vec<f64> = seq
                        .iter()
                        .map(|&tj| {
                            let kj = &k[(kv * hw + tj) * d + c0..][..hd];
                            scale * qi.iter().zip(kj).map(|(a, b)| a * b).sum::<f64>()
                        })
                        .collect();
                    let max = a.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                    a.iter_mut().for_each(|s| *s = (*s - max).exp());
                    let sum: f64 = a.iter().sum();
                    a.iter_mut().for_each(|s| *s /= sum);
                    let mut o = vec![0.0f64; hd];
                    for (&aj, &tj) in a.iter().zip(seq) {
                        for (c, oc) in o.iter_mut().enumerate() {
                            *oc += aj * v[(kv * hw + tj) * d + c0 + c];
                        }
                    }
                    if let (Some(t), Some((pw, pb))) = (&tables, &p.pe) {
                        // Σ_j a_ij P[i, j], P materialised pair by pair
                        let mut f = [0.0f64; 32];
                        for (&aj, &tj) in a.iter().zip(seq) {
                            let pij = t.pair(ti, tj);
                            for (fk, &pk) in f.iter_mut().zip(&pij) {
                                *fk += aj * pk as f64;
                            }
                        }
                        for (c, oc) in o.iter_mut().enumerate() {
                            *oc += pb[c] as f64
                                + (0..32)
                                    .map(|kk| pw[c * 32 + kk] as f64 * f[kk])
                                    .sum::<f64>();
                        }
                    }
                    merged[(img * hw + ti) * d + c0..][..hd].copy_from_slice(&o);
                }
            }
        }
    }
    let mut out = vec![0.0f64; n * d * hw];
    for img in 0..n {
        for t in 0..hw {
            for o in 0..d {
                out[(img * d + o) * hw + t] = (0..d)
                    .map(|c| p.proj[o * d + c] as f64 * merged[(img * hw + t) * d + c])
                    .sum::<f64>();
            }
        }
    }
    out
}

fn run_attention<B: Backend>(
    be: &B,
    rng: &mut Rng,
    shape: [usize; 4],
    heads: usize,
    layout: AttentionLayout,
    cross: bool,
    pe: bool,
) {
    run_attention_with(be, rng, shape, heads, layout, cross, pe, 1.0, RTOL);
}

#[allow(clippy::too_many_arguments)]
fn run_attention_with<B: Backend>(
    be: &B,
    rng: &mut Rng,
    shape: [usize; 4],
    heads: usize,
    layout: AttentionLayout,
    cross: bool,
    pe: bool,
    qk_gain: f64,
    rtol: f64,
) {
    let what = format!(
        "attention {shape:?} heads {heads} {layout:?} cross {cross} pe {pe} qk gain {qk_gain}"
    );
    let d = shape[1];
    // x is already layer-normed in the network: O(1) values
    let x = rng.vec(shape.iter().product(), -1.7, 1.7);
    let p = attn_params(rng, d, heads, pe, qk_gain);
    let w = attn_weights(be, &p, d);
    let y = ok(&what, be.attention(&up(be, shape, &x), &w, layout, cross));
    let want = attention_ref(&x, shape, &p, layout, cross);
    let err = close(&what, &down(be, &y, shape, &what), &want, rtol);
    println!("{what}: rel error {err:.1e}");
}

/// Scores beyond exp's f32 range (qk gain 3: score std ≈ 56, so maxima pass
/// 88.7 where e^x overflows f32): the softmax must subtract the maximum.
/// Tolerance 1e-4, looser than the default: a score of ~150 is known in f32
/// only to ~1e-5 absolute, which exp turns into that relative error of the
/// weights (the CPU backend reaches 1.1e-6; a backend that reassociates the
/// dot products may reach more).
fn attention_large_scores<B: Backend>(be: &B) {
    let mut rng = Rng::new(33);
    run_attention_with(
        be,
        &mut rng,
        [2, 8, 3, 9],
        1,
        AttentionLayout::Row,
        true,
        false,
        3.0,
        1e-4,
    );
    run_attention_with(
        be,
        &mut rng,
        [1, 16, 4, 5],
        2,
        AttentionLayout::Grid,
        false,
        true,
        3.0,
        1e-4,
    );
}

fn attention_row<B: Backend>(be: &B) {
    let mut rng = Rng::new(18);
    let row = AttentionLayout::Row;
    for heads in [1, 2, 8] {
        run_attention(be, &mut rng, [1, 16, 3, 7], heads, row, false, false);
        run_attention(be, &mut rng, [2, 16, 2, 9], heads, row, false, false);
        run_attention(be, &mut rng, [2, 16, 3, 11], heads, row, true, false);
        // 1-pixel-wide rows: one key per query
        run_attention(
            be,
            &mut rng,
            [2, 8 * heads.min(2), 4, 1],
            heads,
            row,
            false,
            false,
        );
        run_attention(
            be,
            &mut rng,
            [2, 8 * heads.min(2), 4, 1],
            heads,
            row,
            true,
            false,
        );
    }
    // a single row, 1 channel per head
    run_attention(be, &mut rng, [2, 8, 1, 13], 8, row, true, false);
    // rows longer than 512 (a 2448-wide image has 612 at 1/4): the CPU splits
    // each row's queries into blocks of 2^18 / 700 = 374
    run_attention(be, &mut rng, [2, 8, 2, 700], 2, row, true, false);
    run_attention(be, &mut rng, [1, 8, 1, 700], 1, row, false, false);
}

fn attention_grid<B: Backend>(be: &B) {
    let mut rng = Rng::new(19);
    let grid = AttentionLayout::Grid;
    for heads in [1, 2, 8] {
        run_attention(be, &mut rng, [1, 16, 3, 5], heads, grid, false, false);
        run_attention(be, &mut rng, [2, 16, 4, 3], heads, grid, false, false);
        run_attention(be, &mut rng, [2, 16, 3, 4], heads, grid, true, false);
        run_attention(be, &mut rng, [2, 16, 1, 1], heads, grid, true, false);
        run_attention(be, &mut rng, [1, 16, 5, 1], heads, grid, false, false);
    }
}

fn attention_grid_position<B: Backend>(be: &B) {
    let mut rng = Rng::new(20);
    let grid = AttentionLayout::Grid;
    for heads in [1, 2, 8] {
        // non-square, so that x and y cannot be swapped unnoticed
        run_attention(be, &mut rng, [1, 16, 3, 5], heads, grid, false, true);
        run_attention(be, &mut rng, [2, 16, 4, 2], heads, grid, false, true);
        run_attention(be, &mut rng, [1, 16, 5, 1], heads, grid, false, true);
        run_attention(be, &mut rng, [1, 16, 1, 6], heads, grid, false, true);
    }
    run_attention(be, &mut rng, [1, 8, 1, 1], 8, grid, false, true);
}

/// Grids long enough that the CPU splits the queries into blocks of
/// 2^18 / seq_len: 24x30 = 720 tokens → 364 queries per block, 2 blocks, the
/// second partial.
fn attention_grid_blocks<B: Backend>(be: &B) {
    let mut rng = Rng::new(21);
    let grid = AttentionLayout::Grid;
    run_attention(be, &mut rng, [1, 8, 24, 30], 2, grid, false, true);
    run_attention(be, &mut rng, [2, 8, 24, 30], 2, grid, true, false);
    // 23x37 = 851 tokens → 308 per block, 3 blocks
    run_attention(be, &mut rng, [1, 8, 23, 37], 8, grid, false, true);
}

// ---------------------------------------------------------------------------
// global matching

struct MatchRef {
    disp: Vec<f64>,
    conf: Vec<f64>,
    occ: Vec<f64>,
    prob: Vec<f64>,
    /// (top-1 − top-2)/top-1 probability of each pixel (how safe its argmax is)
    gap: Vec<f64>,
}

fn lse(v: impl Iterator<Item = f64> + Clone) -> f64 {
    let max = v.clone().fold(f64::NEG_INFINITY, f64::max);
    let s: f64 = v.map(|x| (x - max).exp()).sum();
    max + s.max(1e-30).ln()
}

/// NETWORK.md §4 steps 2–8, the full (w+1)² matrix per row, in f64.
fn matching_ref(
    l: &[f32],
    r: &[f32],
    [_, c, h, w]: [usize; 4],
    allow_negative: bool,
    pinned: &[(usize, usize)],
) -> MatchRef {
    let hw = h * w;
    let m = w + 1;
    let mut out = MatchRef {
        disp: vec![0.0; hw],
        conf: vec![0.0; hw],
        occ: vec![0.0; hw],
        prob: vec![0.0; hw * w],
        gap: vec![0.0; hw],
    };
    let log_real = (1.0 / (2 * w) as f64).ln();
    let log_bin = (w as f64 / (2 * w) as f64).ln();
    let marg = |k: usize| if k < w { log_real } else { log_bin };
    for row in 0..h {
        let mut s = vec![vec![0.0f64; m]; m];
        for (i, srow) in s.iter_mut().enumerate().take(w) {
            for (j, sij) in srow.iter_mut().enumerate().take(w) {
                *sij = if !allow_negative && j > i {
                    -1e4
                } else {
                    (0..c)
                        .map(|ch| l[ch * hw + row * w + i] as f64 * r[ch * hw + row * w + j] as f64)
                        .sum()
                };
            }
        }
        let mut u = vec![0.0f64; m];
        let mut v = vec![0.0f64; m];
        for _ in 0..3 {
            for j in 0..m {
                v[j] = marg(j) - lse((0..m).map(|i| s[i][j] + u[i]));
            }
            for i in 0..m {
                u[i] = marg(i) - lse((0..m).map(|j| s[i][j] + v[j]));
            }
        }
        for i in 0..w {
            let px = row * w + i;
            let p: Vec<f64> = (0..w)
                .map(|j| {
                    if !allow_negative && j > i {
                        0.0
                    } else {
                        (s[i][j] + u[i] + v[j] + ((2 * w) as f64).ln()).exp()
                    }
                })
                .collect();
            let mut best = 0;
            for j in 1..w {
                if p[j] > p[best] {
                    best = j;
                }
            }
            let second = (0..w)
                .filter(|&j| j != best)
                .map(|j| p[j])
                .fold(0.0f64, f64::max);
            out.gap[px] = (p[best] - second) / p[best];
            if let Some(&(_, col)) = pinned.iter().find(|&&(q, _)| q == px) {
                best = col;
                out.gap[px] = f64::INFINITY;
            }
            let lo = best.saturating_sub(2);
            let hi = (best + 2).min(w - 1);
            let conf: f64 = (lo..=hi).map(|j| p[j]).sum();
            let weighted: f64 = (lo..=hi).map(|j| p[j] * j as f64).sum();
            let matched = (weighted + 1e-4) / (conf + 1e-4);
            out.disp[px] = i as f64 - matched;
            out.conf[px] = conf;
            out.occ[px] = p.iter().sum();
            out.prob[px * w..(px + 1) * w].copy_from_slice(&p);
        }
    }
    out
}

/// Left/right features with structure: right row r is the left row shifted
/// by a per-row disparity (1…3) plus noise, so most left pixels have one
/// clear match and the first few are occluded; `gain` scales the scores.
fn matching_features(
    rng: &mut Rng,
    [_, c, h, w]: [usize; 4],
    structured: bool,
    gain: f64,
) -> (Vec<f32>, Vec<f32>) {
    let hw = h * w;
    let mut l = vec![0.0f32; c * hw];
    let mut r = vec![0.0f32; c * hw];
    let amp = 3.0f64.sqrt(); // unit variance
    for row in 0..h {
        let d = 1 + row % 3;
        let base: Vec<f64> = (0..c * (w + d)).map(|_| rng.range(-amp, amp)).collect();
        for ch in 0..c {
            for x in 0..w {
                let (lv, rv) = if structured {
                    (
                        base[ch * (w + d) + x],
                        base[ch * (w + d) + x + d] + rng.range(-0.5, 0.5),
                    )
                } else {
                    (rng.range(-amp, amp), rng.range(-amp, amp))
                };
                l[ch * hw + row * w + x] = (gain * lv) as f32;
                r[ch * hw + row * w + x] = (gain * rv) as f32;
            }
        }
    }
    (l, r)
}

/// Tolerance of the matching: scores reach |S| ≈ 30 here, and an absolute f32
/// error of the scores, LSEs and `exp` arguments becomes a *relative* error
/// of the probabilities; the CPU backend stays below 1.1e-6 (printed by each
/// case), so the default 1e-5 holds with a margin of about 10.
const MATCH_RTOL: f64 = RTOL;

#[allow(clippy::too_many_arguments)]
fn run_matching<B: Backend>(
    be: &B,
    shape: [usize; 4],
    l: &[f32],
    r: &[f32],
    allow_negative: bool,
    keep_probability: bool,
    pinned: &[(usize, usize)],
    what: &str,
) -> MatchRef {
    let [_, _, h, w] = shape;
    let (res, prob) = ok(
        what,
        be.global_matching(
            &up(be, shape, l),
            &up(be, shape, r),
            allow_negative,
            keep_probability,
            pinned,
        ),
    );
    let want = matching_ref(l, r, shape, allow_negative, pinned);
    // Pixels whose top two probabilities are within 1e-3 (relative; f32
    // computes p to ~1e-5 relative) may flip their
    // argmax in f32 (NETWORK.md §8): their disparity and confidence are not
    // compared. There must be few of them or the data is useless.
    let keep: Vec<bool> = want.gap.iter().map(|&g| g > 1e-3).collect();
    let skipped = keep.iter().filter(|&&k| !k).count();
    assert!(
        skipped * 20 <= h * w,
        "{what}: {skipped} near-ties of {} pixels: pick other data",
        h * w
    );
    let map = [1, 1, h, w];
    let e_disp = close_where(
        &format!("{what}: disparity"),
        &down(be, &res.disparity, map, what),
        &want.disp,
        MATCH_RTOL,
        Some(&keep),
    );
    let e_conf = close_where(
        &format!("{what}: confidence"),
        &down(be, &res.confidence, map, what),
        &want.conf,
        MATCH_RTOL,
        Some(&keep),
    );
    let e_occ = close(
        &format!("{what}: occlusion"),
        &down(be, &res.occlusion, map, what),
        &want.occ,
        MATCH_RTOL,
    );
    let e_prob = match (keep_probability, prob) {
        (true, Some(p)) => close(
            &format!("{what}: probability"),
            &down(be, &p, [1, h, w, w], what),
            &want.prob,
            MATCH_RTOL,
        ),
        (true, None) => panic!("{what}: no probability volume although keep_probability"),
        (false, _) => 0.0,
    };
    println!(
        "{what}: rel errors disp {e_disp:.1e} conf {e_conf:.1e} occ {e_occ:.1e} prob {e_prob:.1e}; {skipped} near-ties skipped"
    );
    want
}

fn stats(v: &[f64]) -> (f64, f64) {
    (
        v.iter().copied().fold(f64::INFINITY, f64::min),
        v.iter().copied().fold(f64::NEG_INFINITY, f64::max),
    )
}

fn global_matching<B: Backend>(be: &B) {
    let mut rng = Rng::new(22);
    let shape = [1, 8, 3, 13];
    let (l, r) = matching_features(&mut rng, shape, true, 1.5);
    let want = run_matching(
        be,
        shape,
        &l,
        &r,
        false,
        true,
        &[],
        "matching structured masked",
    );
    // The data has structure: confident and occluded pixels both occur.
    let (cmin, cmax) = stats(&want.conf);
    let (omin, omax) = stats(&want.occ);
    assert!(
        cmin < 0.5 && cmax > 0.8 && omin < 0.5 && omax > 0.8,
        "conf {cmin}..{cmax}, occ {omin}..{omax}"
    );
    // without the probability volume: same maps
    run_matching(
        be,
        shape,
        &l,
        &r,
        false,
        false,
        &[],
        "matching structured masked, no volume",
    );

    let (l, r) = matching_features(&mut rng, shape, false, 1.7);
    run_matching(
        be,
        shape,
        &l,
        &r,
        false,
        true,
        &[],
        "matching random masked",
    );

    // odd channel count, a long row
    let shape = [1, 5, 2, 37];
    let (l, r) = matching_features(&mut rng, shape, true, 1.5);
    run_matching(be, shape, &l, &r, false, true, &[], "matching 2x37");
}

fn global_matching_negative<B: Backend>(be: &B) {
    let mut rng = Rng::new(23);
    let shape = [1, 8, 3, 13];
    let (l, r) = matching_features(&mut rng, shape, true, 1.5);
    let masked = matching_ref(&l, &r, shape, false, &[]);
    let want = run_matching(
        be,
        shape,
        &l,
        &r,
        true,
        true,
        &[],
        "matching structured negative allowed",
    );
    // without the mask, p is non-zero above the diagonal
    let upper: f64 = (0..3 * 13)
        .flat_map(|px| ((px % 13) + 1..13).map(move |j| (px, j)))
        .map(|(px, j)| want.prob[px * 13 + j])
        .sum();
    assert!(
        upper > 1e-3 && masked.prob != want.prob,
        "allow_negative changed nothing"
    );
    let (l, r) = matching_features(&mut rng, shape, false, 1.7);
    run_matching(
        be,
        shape,
        &l,
        &r,
        true,
        true,
        &[],
        "matching random negative allowed",
    );
}

fn global_matching_pinned<B: Backend>(be: &B) {
    let mut rng = Rng::new(24);
    let shape = [1, 8, 3, 13];
    let w = 13;
    let (l, r) = matching_features(&mut rng, shape, true, 1.5);
    let free = matching_ref(&l, &r, shape, false, &[]);
    // Pin pixels to columns away from their argmax: a mid column, column 0
    // (window clipped at the left edge) and the last column (clipped right).
    let argmax = |px: usize| {
        let p = &free.prob[px * w..(px + 1) * w];
        (0..w).fold(0, |b, j| if p[j] > p[b] { j } else { b })
    };
    let mut pinned = Vec::new();
    for (px, col) in [(w + 9, 3), (2 * w + 7, 0), (2 * w + 12, 12), (12, 8)] {
        assert!(
            argmax(px).abs_diff(col) >= 3,
            "pin must move the window off the argmax"
        );
        pinned.push((px, col));
    }
    let want = run_matching(be, shape, &l, &r, false, true, &pinned, "matching pinned");
    for &(px, _) in &pinned {
        assert!(
            (want.disp[px] - free.disp[px]).abs() > 0.1,
            "pin at {px} has no effect on the reference"
        );
    }
}

/// Exact ties take the first index: right columns 3 and 8 are identical and
/// left pixel 9 equals them, so (without the mask) S, v and p of the two
/// columns are the same and the argmax must be 3, not 8.
fn global_matching_ties<B: Backend>(be: &B) {
    let mut rng = Rng::new(32);
    let shape = [1, 6, 1, 12];
    let [_, c, _, w] = shape;
    let mut l = rng.vec(c * w, -1.7, 1.7);
    let mut r = rng.vec(c * w, -1.7, 1.7);
    for ch in 0..c {
        r[ch * w + 8] = r[ch * w + 3];
        l[ch * w + 9] = 2.0 * r[ch * w + 3];
    }
    let (res, prob) = ok(
        "matching ties",
        be.global_matching(&up(be, shape, &l), &up(be, shape, &r), true, true, &[]),
    );
    let prob = down(be, &prob.expect("probability volume"), [1, 1, w, w], "ties");
    let p9 = &prob[9 * w..10 * w];
    let best = (0..w).fold(0, |b, j| if p9[j] > p9[b] { j } else { b });
    assert!(
        best == 3 || best == 8,
        "the duplicated column must win: {p9:?}"
    );
    if p9[3].to_bits() != p9[8].to_bits() {
        println!(
            "matching ties: the backend's p differs in the two equal columns ({} vs {}): no exact tie",
            p9[3], p9[8]
        );
        return;
    }
    // disp = 9 − m with m the window mean around the chosen column
    let want = matching_ref(&l, &r, shape, true, &[]);
    assert!(
        (want.disp[9] - (9.0 - 3.0)).abs() < 0.5,
        "reference picks column 3: {}",
        want.disp[9]
    );
    let disp = down(be, &res.disparity, [1, 1, 1, w], "ties");
    close(
        "matching ties: disparity",
        &disp[9..10],
        &want.disp[9..10],
        RTOL,
    );
    let conf = down(be, &res.confidence, [1, 1, 1, w], "ties");
    close(
        "matching ties: confidence",
        &conf[9..10],
        &want.conf[9..10],
        RTOL,
    );
}

/// w = 1 and w = 2: a 2×2 / 3×3 transport problem per row.
fn global_matching_narrow<B: Backend>(be: &B) {
    let mut rng = Rng::new(25);
    for shape in [[1, 3, 2, 1], [1, 4, 3, 2], [1, 1, 1, 3]] {
        let (l, r) = matching_features(&mut rng, shape, false, 1.0);
        for allow in [false, true] {
            run_matching(
                be,
                shape,
                &l,
                &r,
                allow,
                true,
                &[],
                &format!("matching {shape:?} negative {allow}"),
            );
        }
    }
}

// ---------------------------------------------------------------------------
// correlation

/// Linear interpolation of `f` at `x`; taps outside `0..f.len()` count 0.
fn lerp_zero(f: &[f64], x: f64) -> f64 {
    let x0 = x.floor();
    let fr = x - x0;
    let tap = |i: f64| {
        if i >= 0.0 && i < f.len() as f64 {
            f[i as usize]
        } else {
            0.0
        }
    };
    tap(x0) * (1.0 - fr) + tap(x0 + 1.0) * fr
}

fn correlation_ref(
    l: &[f32],
    r: &[f32],
    d: &[f32],
    [_, c, h, w]: [usize; 4],
) -> (Vec<f64>, Vec<f64>) {
    let hw = h * w;
    let mut c1 = vec![0.0f64; 9 * hw];
    let mut c2 = vec![0.0f64; 9 * hw];
    for row in 0..h {
        for i in 0..w {
            let cv: Vec<f64> = (0..w)
                .map(|j| {
                    (0..c)
                        .map(|ch| l[ch * hw + row * w + i] as f64 * r[ch * hw + row * w + j] as f64)
                        .sum()
                })
                .collect();
            let cv2: Vec<f64> = (0..w / 2)
                .map(|m| (cv[2 * m] + cv[2 * m + 1]) / 2.0)
                .collect();
            let di = d[row * w + i] as f64;
            for k in 0..9 {
                let off = k as f64 - 4.0;
                c1[k * hw + row * w + i] = lerp_zero(&cv, i as f64 - di + off);
                c2[k * hw + row * w + i] = lerp_zero(&cv2, i as f64 / 2.0 - di / 2.0 + off);
            }
        }
    }
    (c1, c2)
}

fn correlation<B: Backend>(be: &B) {
    let mut rng = Rng::new(26);
    for shape in [
        [1, 6, 3, 11],
        [1, 4, 2, 8],
        [1, 1, 1, 1],
        [1, 3, 4, 1],
        [1, 7, 1, 2],
        [1, 16, 2, 33],
    ] {
        let [_, c, h, w] = shape;
        let what = format!("correlation {shape:?}");
        let l = rng.vec(c * h * w, -1.0, 1.0);
        let r = rng.vec(c * h * w, -1.0, 1.0);
        // disparities in [−3, w+3]: integers, halves and arbitrary values,
        // some putting samples partly or wholly outside the row
        let d: Vec<f32> = (0..h * w)
            .map(|_| {
                let v = rng.range(-3.0, w as f64 + 3.0);
                match rng.below(3) {
                    0 => v.round() as f32,
                    1 => ((2.0 * v).round() / 2.0) as f32,
                    _ => v as f32,
                }
            })
            .collect();
        let (t1, t2) = ok(
            &what,
            be.correlation(
                &up(be, shape, &l),
                &up(be, shape, &r),
                &up(be, [1, 1, h, w], &d),
            ),
        );
        let (w1, w2) = correlation_ref(&l, &r, &d, shape);
        close(
            &format!("{what}: corr1"),
            &down(be, &t1, [1, 9, h, w], &what),
            &w1,
            RTOL,
        );
        close(
            &format!("{what}: corr2"),
            &down(be, &t2, [1, 9, h, w], &what),
            &w2,
            RTOL,
        );
    }
}

// ---------------------------------------------------------------------------
// small per-pixel steps of §5 and §6

/// Confidences around every threshold: 0.2 (the strict mask test), 0.1/0.9
/// (the logit clamp of §5), 0.01/0.99 (§6), 0 and 1.
fn confidences(rng: &mut Rng, n: usize) -> Vec<f32> {
    let special = [
        0.0f32,
        1.0,
        0.2,
        f32::from_bits(0.2f32.to_bits() + 1),
        f32::from_bits(0.2f32.to_bits() - 1),
        0.1,
        0.9,
        0.05,
        0.95,
        0.01,
        0.99,
        0.005,
        0.999,
        0.5,
    ];
    (0..n)
        .map(|i| {
            if i < special.len() {
                special[i]
            } else {
                rng.range(0.0, 1.0) as f32
            }
        })
        .collect()
}

/// `conf > 0.2` as the reference evaluates it: on float32 values against
/// float32 0.2 (so conf = 0.2f32 is *not* above).
fn mask_of(conf: f32) -> f64 {
    if (conf as f64) > (0.2f32 as f64) {
        1.0
    } else {
        0.0
    }
}

fn global_refine<B: Backend>(be: &B) {
    let mut rng = Rng::new(27);
    for (h, w) in [(5, 7), (1, 1), (4, 1), (1, 19)] {
        let what = format!("global_refine {h}x{w}");
        let n = h * w;
        let conf = confidences(&mut rng, n);
        let disp = rng.vec(n, -5.0, 60.0);
        let update = rng.vec(n, -20.0, 60.0);
        let map = [1, 1, h, w];
        let (dt, ct, ut) = (up(be, map, &disp), up(be, map, &conf), up(be, map, &update));
        let (input, mask) = ok(&what, be.global_refine_input(&dt, &ct));
        let mut want_in = vec![0.0f64; 2 * n];
        let mut want_mask = vec![0.0f64; n];
        for i in 0..n {
            let m = mask_of(conf[i]);
            want_mask[i] = m;
            want_in[i] = disp[i] as f64 / 100.0 * m;
            want_in[n + i] = logit(m * conf[i] as f64, 0.1);
        }
        close(
            &format!("{what}: input"),
            &down(be, &input, [1, 2, h, w], &what),
            &want_in,
            RTOL,
        );
        close(
            &format!("{what}: mask"),
            &down(be, &mask, map, &what),
            &want_mask,
            0.0,
        );
        for clamp in [false, true] {
            let (raw, out) = ok(&what, be.global_refine_merge(&dt, &ct, &ut, clamp));
            let want_raw: Vec<f64> = (0..n)
                .map(|i| {
                    let m = mask_of(conf[i]);
                    m * disp[i] as f64 + (1.0 - m) * update[i] as f64
                })
                .collect();
            let want_out: Vec<f64> = want_raw
                .iter()
                .map(|&d| if clamp { d.max(0.0) } else { d })
                .collect();
            close(
                &format!("{what}: merge raw clamp {clamp}"),
                &down(be, &raw, map, &what),
                &want_raw,
                1e-7,
            );
            close(
                &format!("{what}: merge clamp {clamp}"),
                &down(be, &out, map, &what),
                &want_out,
                1e-7,
            );
        }
    }
}

fn confidence_logits<B: Backend>(be: &B) {
    let mut rng = Rng::new(28);
    for (h, w) in [(3, 7), (1, 1), (5, 1)] {
        let what = format!("confidence_logits {h}x{w}");
        let n = h * w;
        let conf = confidences(&mut rng, n);
        let mut occ = confidences(&mut rng, n);
        occ.reverse();
        let map = [1, 1, h, w];
        let y = ok(
            &what,
            be.confidence_logits(&up(be, map, &conf), &up(be, map, &occ)),
        );
        let want: Vec<f64> = conf
            .iter()
            .chain(&occ)
            .map(|&v| logit(v as f64, 0.01))
            .collect();
        close(&what, &down(be, &y, [1, 2, h, w], &what), &want, RTOL);
    }
}

fn local_update<B: Backend>(be: &B) {
    let mut rng = Rng::new(29);
    for (h, w) in [(4, 9), (1, 1), (3, 1), (1, 17)] {
        let n = h * w;
        let map = [1, 1, h, w];
        // Disparities and deltas are multiples of 1/8: their sums are exact in
        // f32, so `column − disp ≥ 0` (often exactly 0 here) is decided alike
        // by the backend and the reference.
        let eighths = |rng: &mut Rng, lo: i64, hi: i64| {
            (rng.range(lo as f64, hi as f64) * 8.0).round() as f32 / 8.0
        };
        let disp: Vec<f32> = (0..n)
            .map(|_| eighths(&mut rng, -2, w as i64 + 2))
            .collect();
        let delta: Vec<f32> = (0..n)
            .map(|i| {
                if i % 3 == 0 {
                    (i % w) as f32 - disp[i]
                } else {
                    eighths(&mut rng, -3, 3)
                }
            })
            .collect();
        let upd = rng.vec(2 * n, -4.0, 4.0);
        let conf = confidences(&mut rng, n);
        let occ = confidences(&mut rng, n);
        let mut logits = vec![0.0f32; 2 * n];
        for i in 0..n {
            logits[i] = logit(conf[i] as f64, 0.01) as f32;
            logits[n + i] = logit(occ[i] as f64, 0.01) as f32;
        }
        for clamp in [false, true] {
            let what = format!("local_update {h}x{w} clamp {clamp}");
            let step = ok(
                &what,
                be.local_update(
                    &up(be, map, &disp),
                    &up(be, map, &delta),
                    &up(be, [1, 2, h, w], &upd),
                    &up(be, [1, 2, h, w], &logits),
                    clamp,
                ),
            );
            let mut raw = vec![0.0f64; n];
            let mut dd = vec![0.0f64; n];
            let mut cf = vec![0.0f64; n];
            let mut oraw = vec![0.0f64; n];
            let mut oc = vec![0.0f64; n];
            for i in 0..n {
                raw[i] = disp[i] as f64 + delta[i] as f64;
                dd[i] = if clamp { raw[i].max(0.0) } else { raw[i] };
                cf[i] = sigmoid(upd[i] as f64 + logits[i] as f64);
                oraw[i] = sigmoid(upd[n + i] as f64 + logits[n + i] as f64);
                oc[i] = if (i % w) as f64 - dd[i] >= 0.0 {
                    oraw[i]
                } else {
                    0.0
                };
            }
            close(
                &format!("{what}: disparity_raw"),
                &down(be, &step.disparity_raw, map, &what),
                &raw,
                1e-7,
            );
            close(
                &format!("{what}: disparity"),
                &down(be, &step.disparity, map, &what),
                &dd,
                1e-7,
            );
            close(
                &format!("{what}: confidence"),
                &down(be, &step.confidence, map, &what),
                &cf,
                RTOL,
            );
            close(
                &format!("{what}: occlusion_raw"),
                &down(be, &step.occlusion_raw, map, &what),
                &oraw,
                RTOL,
            );
            close(
                &format!("{what}: occlusion"),
                &down(be, &step.occlusion, map, &what),
                &oc,
                RTOL,
            );
        }
    }
}

// ---------------------------------------------------------------------------
// convex combination

fn convex_ref(v: &[f32], scale: f32, [h, w]: [usize; 2], mask: &[f32], factor: usize) -> Vec<f64> {
    let (mh, mw) = (h * factor, w * factor);
    let plane = mh * mw;
    let mut out = vec![0.0f64; plane];
    for oy in 0..mh {
        for ox in 0..mw {
            let (sy, sx) = ((oy / factor) as isize, (ox / factor) as isize);
            let logits: Vec<f64> = (0..9)
                .map(|k| mask[k * plane + oy * mw + ox] as f64)
                .collect();
            let max = logits.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            let e: Vec<f64> = logits.iter().map(|l| (l - max).exp()).collect();
            let sum: f64 = e.iter().sum();
            let mut acc = 0.0;
            for dy in 0..3 {
                for dx in 0..3 {
                    // replicate padding
                    let yy = (sy + dy as isize - 1).clamp(0, h as isize - 1) as usize;
                    let xx = (sx + dx as isize - 1).clamp(0, w as isize - 1) as usize;
                    acc += e[3 * dy + dx] / sum * scale as f64 * v[yy * w + xx] as f64;
                }
            }
            out[oy * mw + ox] = acc;
        }
    }
    out
}

fn convex_combine<B: Backend>(be: &B) {
    let mut rng = Rng::new(30);
    for (h, w, factor) in [
        (3, 5, 4),
        (7, 6, 1),
        (1, 1, 4),
        (1, 9, 1),
        (9, 1, 1),
        (4, 1, 4),
        (1, 3, 4),
        (2, 2, 1),
    ] {
        let what = format!("convex_combine {h}x{w} factor {factor}");
        let maps: Vec<Vec<f32>> = (0..3).map(|_| rng.vec(h * w, -2.0, 10.0)).collect();
        let scales = [4.0f32, 1.0, -0.5];
        let (mh, mw) = (h * factor, w * factor);
        let mask = rng.vec(9 * mh * mw, -5.0, 5.0);
        let ts: Vec<B::Tensor> = maps.iter().map(|m| up(be, [1, 1, h, w], m)).collect();
        let refs: Vec<&B::Tensor> = ts.iter().collect();
        let outs = ok(
            &what,
            be.convex_combine(&refs, &scales, &up(be, [1, 9, mh, mw], &mask), factor),
        );
        assert_eq!(outs.len(), 3, "{what}: one output per map");
        for (k, out) in outs.iter().enumerate() {
            let want = convex_ref(&maps[k], scales[k], [h, w], &mask, factor);
            close(
                &format!("{what}: map {k}"),
                &down(be, out, [1, 1, mh, mw], &what),
                &want,
                RTOL,
            );
        }
        // a single map
        let outs = ok(
            &what,
            be.convex_combine(
                &refs[1..2],
                &scales[1..2],
                &up(be, [1, 9, mh, mw], &mask),
                factor,
            ),
        );
        assert_eq!(outs.len(), 1);
        let want = convex_ref(&maps[1], scales[1], [h, w], &mask, factor);
        close(
            &format!("{what}: single"),
            &down(be, &outs[0], [1, 1, mh, mw], &what),
            &want,
            RTOL,
        );
    }
    // Large logits (±300 around each pixel's own level) overflow or underflow
    // `exp` in f32 unless the softmax subtracts the maximum.
    let (h, w, factor) = (3, 4, 4);
    let (mh, mw) = (h * factor, w * factor);
    let map = rng.vec(h * w, -2.0, 10.0);
    let mut mask = rng.vec(9 * mh * mw, -5.0, 5.0);
    for px in 0..mh * mw {
        let level = if px % 2 == 0 { 300.0 } else { -300.0 };
        for k in 0..9 {
            mask[k * mh * mw + px] += level;
        }
    }
    let outs = ok(
        "convex_combine large logits",
        be.convex_combine(
            &[&up(be, [1, 1, h, w], &map)],
            &[4.0],
            &up(be, [1, 9, mh, mw], &mask),
            factor,
        ),
    );
    let want = convex_ref(&map, 4.0, [h, w], &mask, factor);
    close(
        "convex_combine large logits",
        &down(be, &outs[0], [1, 1, mh, mw], "convex large"),
        &want,
        RTOL,
    );
}

// ---------------------------------------------------------------------------
// shape errors: an Err, never a panic

fn shape_errors<B: Backend>(be: &B) {
    let mut rng = Rng::new(31);
    let mut chk = ErrChecks::default();
    let mut t = |shape: [usize; 4]| up(be, shape, &rng.vec(shape.iter().product(), -1.0, 1.0));
    let a = t([1, 2, 3, 4]);
    let b = t([1, 2, 4, 3]);
    let c = t([1, 3, 3, 4]);
    let d = t([2, 2, 3, 4]);
    let e = t([1, 2, 5, 4]);
    chk.expect_err("upload of the wrong length", || {
        be.upload([1, 2, 3, 4], vec![0.0; 23])
    });
    chk.expect_err("add of different shapes", || be.add(t([1, 2, 3, 4]), &b));
    chk.expect_err("add of different batches", || be.add(t([1, 2, 3, 4]), &d));
    chk.expect_err("mul of different shapes", || be.mul(t([1, 2, 3, 4]), &c));
    let w334 = wt(be, &[4, 5, 3, 3], &[0.1; 4 * 5 * 9]);
    chk.expect_err("conv2d with wrong input channels", || {
        be.conv2d(&a, &w334, None, 1, (1, 1), Activation::None)
    });
    let w234 = wt(be, &[4, 2, 3, 3], &[0.1; 4 * 2 * 9]);
    let bad_bias = wt(be, &[3], &[0.0; 3]);
    chk.expect_err("conv2d with a bias of the wrong length", || {
        be.conv2d(&a, &w234, Some(&bad_bias), 1, (1, 1), Activation::None)
    });
    let wt_bad = wt(be, &[3, 4, 3, 3], &[0.1; 3 * 4 * 9]);
    chk.expect_err("conv_transpose2d with wrong input channels", || {
        be.conv_transpose2d(&a, &wt_bad, None, 1, 1, Activation::None)
    });
    let lin = wt(be, &[4, 3], &[0.1; 12]);
    chk.expect_err("linear with wrong input channels", || {
        be.linear(&a, &lin, None, Activation::None)
    });
    chk.expect_err("concat of different heights", || be.concat(&[&a, &e]));
    chk.expect_err("concat of different widths", || be.concat(&[&a, &b]));
    chk.expect_err("concat of different batches", || be.concat(&[&a, &d]));
    chk.expect_err("concat of nothing", || be.concat(&[]));
    chk.expect_err("slice_channels past the end", || {
        be.slice_channels(&a, 1, 2)
    });
    chk.expect_err("batch_item past the end", || be.batch_item(&d, 2));
    let g12 = wt(be, &[12], &[1.0; 12]);
    let gn = t([1, 12, 2, 2]);
    chk.expect_err("group_norm with channels not divisible by groups", || {
        be.group_norm(gn, 8, &g12, &g12)
    });
    let g3 = wt(be, &[3], &[1.0; 3]);
    chk.expect_err("layer_norm with affine of the wrong length", || {
        be.layer_norm(&a, Some((&g3, &g3)))
    });
    chk.expect_err("gate_mix of different shapes", || {
        be.gate_mix(t([1, 2, 3, 4]), &a, &b, &a)
    });
    chk.expect_err("gru_mix of different shapes", || {
        be.gru_mix(t([1, 2, 3, 4]), &a, &c)
    });
    let p = attn_params(&mut Rng::new(1), 8, 2, false, 1.0);
    let aw = attn_weights(be, &p, 8);
    let x8 = t([1, 8, 2, 3]);
    chk.expect_err("cross attention of one image", || {
        be.attention(&x8, &aw, AttentionLayout::Grid, true)
    });
    let p3 = attn_params(&mut Rng::new(1), 8, 3, false, 1.0);
    let aw3 = attn_weights(be, &p3, 8);
    chk.expect_err("attention with heads not dividing channels", || {
        be.attention(&x8, &aw3, AttentionLayout::Row, false)
    });
    chk.expect_err("global_matching of different shapes", || {
        be.global_matching(&a, &b, false, false, &[])
    });
    chk.expect_err("global_matching of different channels", || {
        be.global_matching(&a, &c, false, false, &[])
    });
    chk.expect_err("global_matching of a batch of 2", || {
        be.global_matching(&d, &d, false, false, &[])
    });
    let disp_bad = t([1, 1, 3, 3]);
    chk.expect_err("correlation with a disparity of the wrong size", || {
        be.correlation(&a, &a, &disp_bad)
    });
    chk.expect_err("correlation of different shapes", || {
        be.correlation(&a, &b, &t([1, 1, 3, 4]))
    });
    let m34 = t([1, 1, 3, 4]);
    let m43 = t([1, 1, 4, 3]);
    chk.expect_err("global_refine_input of different sizes", || {
        be.global_refine_input(&m34, &m43)
    });
    chk.expect_err("global_refine_input of a 2-channel map", || {
        be.global_refine_input(&a, &a)
    });
    chk.expect_err("global_refine_merge of different sizes", || {
        be.global_refine_merge(&m34, &m34, &m43, true)
    });
    chk.expect_err("confidence_logits of different sizes", || {
        be.confidence_logits(&m34, &m43)
    });
    let two34 = t([1, 2, 3, 4]);
    let two43 = t([1, 2, 4, 3]);
    chk.expect_err("local_update with wrong update maps", || {
        be.local_update(&m34, &m34, &two43, &two34, true)
    });
    chk.expect_err("local_update with wrong delta", || {
        be.local_update(&m34, &m43, &two34, &two34, true)
    });
    let mask = t([1, 9, 12, 16]);
    chk.expect_err("convex_combine with a mask of the wrong size", || {
        be.convex_combine(&[&m34], &[1.0], &mask, 2)
    });
    chk.expect_err("convex_combine with a mask of 8 channels", || {
        be.convex_combine(&[&m34], &[1.0], &t([1, 8, 12, 16]), 4)
    });
    chk.expect_err("convex_combine with scales missing", || {
        be.convex_combine(&[&m34, &m34], &[1.0], &mask, 4)
    });
    chk.expect_err("convex_combine of maps of different sizes", || {
        be.convex_combine(&[&m34, &m43], &[1.0, 1.0], &mask, 4)
    });
    chk.finish("shape_errors");
}

/// Attention weights whose shapes do not fit the input must give an `Err`:
/// `q`, `k`, `v` are `[d, d]`, `v_bias` `[d]`, `proj` `[d, d]`, `pe_proj`
/// `[d/heads, 32]` with a bias of `d/heads`.
fn attention_weight_shapes<B: Backend>(be: &B) {
    let mut chk = ErrChecks::default();
    let (d, heads) = (8, 2);
    let x = up(be, [2, d, 2, 3], &Rng::new(34).vec(2 * d * 6, -1.0, 1.0));
    let mut rng = Rng::new(36);
    // (what, slot: 0 q, 1 k, 2 v (with a bias that fits it), 3 proj, 4 pe_proj; rows, cols)
    let cases = [
        ("q of [4, 8]", 0, 4, 8),
        ("q of [16, 8]", 0, 16, 8),
        ("k of [4, 8]", 1, 4, 8),
        ("k of [16, 8]", 1, 16, 8),
        ("v of [4, 8]", 2, 4, 8),
        ("v of [16, 8]", 2, 16, 8),
        ("proj of [8, 4]", 3, 8, 4),
        ("pe_proj of [8, 32]", 4, 8, 32),
    ];
    for (what, slot, rows, cols) in cases {
        for (layout, cross) in [
            (AttentionLayout::Row, false),
            (AttentionLayout::Grid, true),
            (AttentionLayout::Grid, false),
        ] {
            if slot == 4 && layout == AttentionLayout::Row {
                continue; // no position term on rows
            }
            let p = attn_params(&mut Rng::new(35), d, heads, slot == 4, 1.0);
            let mut w = attn_weights(be, &p, d);
            let bad = wt(be, &[rows, cols], &rng.vec(rows * cols, -0.3, 0.3));
            match slot {
                0 => w.q = bad,
                1 => w.k = bad,
                2 => {
                    w.v = bad;
                    w.v_bias = wt(be, &[rows], &vec![0.1; rows]);
                }
                3 => w.proj = bad,
                _ => w.position = Some((bad, wt(be, &[rows], &vec![0.1; rows]))),
            }
            chk.expect_err(
                &format!("attention {layout:?} cross {cross} with {what}"),
                || be.attention(&x, &w, layout, cross),
            );
        }
    }
    chk.finish("attention_weight_shapes");
}

// ---------------------------------------------------------------------------
// instantiation per backend

/// `backend_suite!(name, get)`: every test above as `name::test`, on the
/// backend `get` returns (`Option<&Backend>`: `None` skips, for a GPU that
/// may be absent).
macro_rules! backend_suite {
    ($name:ident, $get:expr) => {
        backend_suite!(@tests $name, $get, @bodies);
    };
    // Every test body of the suite, passed on as a list to `@$then`.
    (@$then:ident $name:ident, $get:expr, @bodies) => {
        backend_suite!(@$then $name, $get, [
            conv2d_kernels,
            conv2d_activations,
            conv2d_batch,
            conv2d_bands,
            conv_transpose2d,
            conv_transpose2d_unsupported,
            linear,
            activation,
            add_mul_scale,
            concat,
            slice_and_batch_item,
            group_norm,
            layer_norm,
            avg_pool2,
            upsample2,
            gate_mix,
            gru_mix,
            attention_row,
            attention_grid,
            attention_grid_position,
            attention_grid_blocks,
            attention_large_scores,
            global_matching,
            global_matching_negative,
            global_matching_pinned,
            global_matching_ties,
            global_matching_narrow,
            correlation,
            global_refine,
            confidence_logits,
            local_update,
            convex_combine,
            shape_errors,
            attention_weight_shapes,
        ]);
    };
    // One test that runs every body on the backend `$get` opens (a fresh
    // one, whose split count no other test touches) and requires that the
    // suite split operations at all.
    (@splits $name:ident, $get:expr, [$($test:ident),* $(,)?]) => {
        #[test]
        fn $name() {
            let Some(be) = $get else { return };
            let mut split = Vec::new();
            $(
                let before = be.splits();
                $test(&be);
                let n = be.splits() - before;
                if n > 0 {
                    split.push(format!("{} {n}", stringify!($test)));
                }
            )*
            println!("operations split, per test body: {}", split.join(", "));
            assert!(
                !split.is_empty(),
                "no operation of the suite was split under the binding limit"
            );
        }
    };
    (@tests $name:ident, $get:expr, [$($test:ident),* $(,)?]) => {
        mod $name {
            $(
                #[test]
                fn $test() {
                    if let Some(be) = $get {
                        super::$test(be)
                    }
                }
            )*
        }
    };
}

backend_suite!(cpu, Some(&s2m2_core::CpuBackend));

/// The wgpu backend on any adapter (lavapipe in CI), opened once for all
/// tests. Without an adapter the tests pass vacuously and say so, except
/// with `CI` set, where they fail: CI installs Mesa's Vulkan driver.
fn wgpu_backend() -> Option<&'static s2m2_core::backend::gpu::GpuBackend> {
    use s2m2_core::backend::gpu::{AdapterChoice, GpuBackend};
    static BACKEND: std::sync::OnceLock<Option<GpuBackend>> = std::sync::OnceLock::new();
    BACKEND
        .get_or_init(|| common::opened_or_skip(GpuBackend::new(&AdapterChoice::Any)))
        .as_ref()
}

backend_suite!(wgpu, super::wgpu_backend());

/// Bytes the `wgpu_small_bindings` suite may bind at once: far below every
/// larger tensor of the suite, so the split paths (windows over pieces of a
/// tensor, row bands) compute those operations.
const SMALL_BINDING: u64 = 128 << 10;

/// The wgpu backend again, never binding more than [`SMALL_BINDING`] bytes.
fn wgpu_small_bindings() -> Option<&'static s2m2_core::backend::gpu::GpuBackend> {
    use s2m2_core::backend::gpu::GpuBackend;
    static BACKEND: std::sync::OnceLock<Option<GpuBackend>> = std::sync::OnceLock::new();
    BACKEND.get_or_init(fresh_small_bindings).as_ref()
}

backend_suite!(wgpu_small_bindings, super::wgpu_small_bindings());

/// A small-binding backend of its own for [`wgpu_small_bindings_splits`].
fn fresh_small_bindings() -> Option<s2m2_core::backend::gpu::GpuBackend> {
    use s2m2_core::backend::gpu::{AdapterChoice, GpuBackend};
    common::opened_or_skip(GpuBackend::with_binding_limit(
        &AdapterChoice::Any,
        Some(SMALL_BINDING),
    ))
}

// The `wgpu_small_bindings` suite's tests share one backend and run in
// parallel, so none of them can tell whether it split; this one runs the
// same bodies on a backend of its own and requires splits.
backend_suite!(@splits wgpu_small_bindings_splits, fresh_small_bindings(), @bodies);
