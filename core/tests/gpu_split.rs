//! Tensors beyond the binding limit: every operation of the wgpu backend on
//! inputs larger than a forced 16 KiB limit (so each one is split into
//! windows, row bands, images or heads) must give exactly what the same
//! backend gives without the limit, and agree with the CPU backend.
//!
//! Each case also checks that a split happened (the backend counts them),
//! so a case cannot pass by not exercising the split path. The count is the
//! backend's, shared by the tests that run in parallel: each case runs its
//! split operations alone (under [`SPLIT_CASE`]), so the splits it counts
//! are its own. Without a GPU adapter the tests say they skipped, except
//! with `CI` set (`gpu.rs`'s `gpu_adapter_present_or_allowed` fails then,
//! unless `S2M2_ALLOW_NO_GPU=1`).

mod common;

use std::sync::{Mutex, OnceLock};

use s2m2_core::CpuBackend;
use s2m2_core::HostTensor;
use s2m2_core::backend::gpu::{AdapterChoice, GpuBackend};
use s2m2_core::backend::{Activation, AttentionLayout, AttentionWeights, Backend};

/// The forced binding limit.
const LIMIT: u64 = 16 << 10;

/// Held while a case runs on the limited backend, so that the change of its
/// split count is that case's alone.
static SPLIT_CASE: Mutex<()> = Mutex::new(());

struct Backends {
    whole: GpuBackend,
    split: GpuBackend,
}

fn backends() -> Option<&'static Backends> {
    static B: OnceLock<Option<Backends>> = OnceLock::new();
    B.get_or_init(|| {
        let open = |limit| {
            common::opened_or_skip(GpuBackend::with_binding_limit(&AdapterChoice::Any, limit))
        };
        Some(Backends {
            whole: open(None)?,
            split: open(Some(LIMIT))?,
        })
    })
    .as_ref()
}

/// Deterministic values in [-1, 1).
fn values(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect()
}

fn host(shape: &[usize], seed: u64) -> HostTensor {
    HostTensor {
        shape: shape.to_vec(),
        data: values(shape.iter().product(), seed),
    }
}

/// Runs `op` on the CPU, on the GPU and on the GPU with the small limit;
/// `inputs` are uploaded to each. Checks: a split happened; split and whole
/// GPU results are identical; the GPU is within `rtol·(1 + max|cpu|)` of
/// the CPU (`None`: not compared, for argmax-based outputs).
fn run(
    name: &str,
    inputs: Vec<HostTensor>,
    rtol: Option<f32>,
    op: impl Fn(&dyn Erased) -> Vec<HostTensor>,
) {
    let inputs = &inputs[..];
    let Some(b) = backends() else { return };
    assert!(
        inputs.iter().any(|t| (t.data.len() * 4) as u64 > LIMIT),
        "{name}: no input crosses the limit, the case proves nothing"
    );
    let cpu = op(&On(&CpuBackend, inputs));
    let whole = op(&On(&b.whole, inputs));
    let split = {
        let _alone = SPLIT_CASE.lock().unwrap_or_else(|p| p.into_inner());
        let before = b.split.splits();
        let split = op(&On(&b.split, inputs));
        assert!(b.split.splits() > before, "{name}: nothing was split");
        split
    };
    for (i, ((c, w), s)) in cpu.iter().zip(&whole).zip(&split).enumerate() {
        assert_eq!(w.shape, s.shape, "{name}[{i}] shape");
        assert!(
            w.data
                .iter()
                .zip(&s.data)
                .all(|(a, b)| a.to_bits() == b.to_bits()),
            "{name}[{i}]: split result differs from the whole one"
        );
        if let Some(rtol) = rtol {
            let scale = 1.0 + c.data.iter().fold(0.0f32, |m, v| m.max(v.abs()));
            let worst = c
                .data
                .iter()
                .zip(&w.data)
                .fold(0.0f32, |m, (a, b)| m.max((a - b).abs()));
            assert!(
                worst <= rtol * scale,
                "{name}[{i}]: GPU differs from the CPU by {worst} (scale {scale})"
            );
        }
    }
}

/// The operations the cases use, on any backend; arguments are indices
/// into the case's inputs (activations are uploaded, weights loaded).
trait Erased {
    fn conv2d(
        &self,
        x: usize,
        w: usize,
        b: usize,
        stride: usize,
        pad: (usize, usize),
    ) -> HostTensor;
    fn conv_t(&self, x: usize, w: usize, b: usize, stride: usize, pad: usize) -> HostTensor;
    fn linear(&self, x: usize, w: usize, b: usize) -> HostTensor;
    fn layer_norm(&self, x: usize, g: usize, b: usize) -> HostTensor;
    fn group_norm(&self, x: usize, groups: usize, g: usize, b: usize) -> HostTensor;
    fn pool_and_upsample(&self, x: usize) -> Vec<HostTensor>;
    fn pointwise(&self, a: usize, b: usize, c: usize) -> Vec<HostTensor>;
    fn attention(
        &self,
        x: usize,
        w: &[usize],
        heads: usize,
        layout: AttentionLayout,
        cross: bool,
        pe: bool,
    ) -> HostTensor;
    fn matching(&self, l: usize, r: usize) -> Vec<HostTensor>;
    fn correlation(&self, l: usize, r: usize, d: usize) -> Vec<HostTensor>;
    fn convex(&self, v: usize, mask: usize, factor: usize) -> HostTensor;
}

struct On<'a, B: Backend>(&'a B, &'a [HostTensor]);

fn shape4(t: &HostTensor) -> [usize; 4] {
    let mut s = [1; 4];
    s[4 - t.shape.len()..].copy_from_slice(&t.shape);
    s
}

impl<B: Backend> On<'_, B> {
    fn act(&self, i: usize) -> B::Tensor {
        let t = &self.1[i];
        self.0.upload(shape4(t), t.data.clone()).expect("upload")
    }
    fn weight(&self, i: usize) -> B::Weight {
        self.0.weight(self.1[i].clone()).expect("weight")
    }
    fn down(&self, t: &B::Tensor) -> HostTensor {
        self.0.download(t).expect("download")
    }
}

impl<B: Backend> Erased for On<'_, B> {
    fn conv2d(
        &self,
        x: usize,
        w: usize,
        b: usize,
        stride: usize,
        pad: (usize, usize),
    ) -> HostTensor {
        let y = self
            .0
            .conv2d(
                &self.act(x),
                &self.weight(w),
                Some(&self.weight(b)),
                stride,
                pad,
                Activation::Gelu,
            )
            .expect("conv2d");
        self.down(&y)
    }
    fn conv_t(&self, x: usize, w: usize, b: usize, stride: usize, pad: usize) -> HostTensor {
        let y = self
            .0
            .conv_transpose2d(
                &self.act(x),
                &self.weight(w),
                Some(&self.weight(b)),
                stride,
                pad,
                Activation::None,
            )
            .expect("conv_transpose2d");
        self.down(&y)
    }
    fn linear(&self, x: usize, w: usize, b: usize) -> HostTensor {
        let y = self
            .0
            .linear(
                &self.act(x),
                &self.weight(w),
                Some(&self.weight(b)),
                Activation::Relu,
            )
            .expect("linear");
        self.down(&y)
    }
    fn layer_norm(&self, x: usize, g: usize, b: usize) -> HostTensor {
        let (g, b) = (self.weight(g), self.weight(b));
        let y = self
            .0
            .layer_norm(&self.act(x), Some((&g, &b)))
            .expect("layer_norm");
        self.down(&y)
    }
    fn group_norm(&self, x: usize, groups: usize, g: usize, b: usize) -> HostTensor {
        let y = self
            .0
            .group_norm(self.act(x), groups, &self.weight(g), &self.weight(b))
            .expect("group_norm");
        self.down(&y)
    }
    fn pool_and_upsample(&self, x: usize) -> Vec<HostTensor> {
        let x = self.act(x);
        let p = self.0.avg_pool2(&x).expect("avg_pool2");
        let u = self.0.upsample2(&x).expect("upsample2");
        vec![self.down(&p), self.down(&u)]
    }
    fn pointwise(&self, a: usize, b: usize, c: usize) -> Vec<HostTensor> {
        let be = self.0;
        let (ta, tb, tc) = (self.act(a), self.act(b), self.act(c));
        let sum = be.add(self.act(a), &tb).expect("add");
        let prod = be.mul(self.act(a), &tb).expect("mul");
        let scaled = be.scale(&ta, -1.5).expect("scale");
        let gelu = be.activation(self.act(c), Activation::Gelu).expect("gelu");
        let gate = be.gate_mix(self.act(a), &tb, &tc, &ta).expect("gate_mix");
        let gru = be.gru_mix(self.act(a), &tb, &tc).expect("gru_mix");
        let [_, _, h, _] = be.shape(&ta);
        let mut rows = be.zeros(be.shape(&ta)).expect("zeros");
        let band = be.slice_rows(&tc, 3, h - 2).expect("slice_rows");
        be.write_rows(&mut rows, &band, 0, 3).expect("write_rows");
        let cat = be.concat(&[&ta, &tb]).expect("concat");
        let ch = be.slice_channels(&cat, 2, 5).expect("slice_channels");
        [sum, prod, scaled, gelu, gate, gru, rows, ch]
            .iter()
            .map(|t| self.down(t))
            .collect()
    }
    fn attention(
        &self,
        x: usize,
        w: &[usize],
        heads: usize,
        layout: AttentionLayout,
        cross: bool,
        pe: bool,
    ) -> HostTensor {
        let weights = AttentionWeights {
            heads,
            q: self.weight(w[0]),
            k: self.weight(w[1]),
            v: self.weight(w[2]),
            v_bias: self.weight(w[3]),
            proj: self.weight(w[4]),
            position: pe.then(|| (self.weight(w[5]), self.weight(w[6]))),
        };
        let y = self
            .0
            .attention(&self.act(x), &weights, layout, cross)
            .expect("attention");
        self.down(&y)
    }
    fn matching(&self, l: usize, r: usize) -> Vec<HostTensor> {
        let (m, _) = self
            .0
            .global_matching(&self.act(l), &self.act(r), false, false, &[])
            .expect("global_matching");
        vec![
            self.down(&m.disparity),
            self.down(&m.confidence),
            self.down(&m.occlusion),
        ]
    }
    fn correlation(&self, l: usize, r: usize, d: usize) -> Vec<HostTensor> {
        let (a, b) = self
            .0
            .correlation(&self.act(l), &self.act(r), &self.act(d))
            .expect("correlation");
        vec![self.down(&a), self.down(&b)]
    }
    fn convex(&self, v: usize, mask: usize, factor: usize) -> HostTensor {
        let out = self
            .0
            .convex_combine(&[&self.act(v)], &[2.0], &self.act(mask), factor)
            .expect("convex_combine");
        self.down(&out[0])
    }
}

#[test]
fn convolutions() {
    run(
        "conv 3x3, two images",
        vec![
            host(&[2, 5, 37, 29], 1),
            host(&[7, 5, 3, 3], 2),
            host(&[7], 3),
        ],
        Some(1e-5),
        |e| vec![e.conv2d(0, 1, 2, 1, (1, 1))],
    );
    run(
        "conv 3x3 stride 2",
        vec![
            host(&[1, 6, 41, 33], 4),
            host(&[5, 6, 3, 3], 5),
            host(&[5], 6),
        ],
        Some(1e-5),
        |e| vec![e.conv2d(0, 1, 2, 2, (1, 1))],
    );
    run(
        "conv 7x1",
        vec![
            host(&[1, 4, 45, 26], 7),
            host(&[3, 4, 7, 1], 8),
            host(&[3], 9),
        ],
        Some(1e-5),
        |e| vec![e.conv2d(0, 1, 2, 1, (3, 0))],
    );
    run(
        "conv 1x1",
        vec![
            host(&[1, 9, 30, 31], 10),
            host(&[4, 9, 1, 1], 11),
            host(&[4], 12),
        ],
        Some(1e-5),
        |e| vec![e.conv2d(0, 1, 2, 1, (0, 0))],
    );
    run(
        "transposed conv 3x3 stride 1",
        vec![
            host(&[1, 4, 30, 40], 13),
            host(&[4, 3, 3, 3], 14),
            host(&[3], 15),
        ],
        Some(1e-5),
        |e| vec![e.conv_t(0, 1, 2, 1, 1)],
    );
    run(
        "transposed conv 2x2 stride 2",
        vec![
            host(&[1, 6, 20, 37], 16),
            host(&[6, 3, 2, 2], 17),
            host(&[3], 18),
        ],
        Some(1e-5),
        |e| vec![e.conv_t(0, 1, 2, 2, 0)],
    );
}

#[test]
fn linear_and_norms() {
    run(
        "linear",
        vec![
            host(&[2, 24, 9, 31], 20),
            host(&[10, 24], 21),
            host(&[10], 22),
        ],
        Some(1e-5),
        |e| vec![e.linear(0, 1, 2)],
    );
    run(
        "layer norm",
        vec![host(&[2, 12, 13, 27], 23), host(&[12], 24), host(&[12], 25)],
        Some(1e-5),
        |e| vec![e.layer_norm(0, 1, 2)],
    );
    run(
        "group norm",
        vec![host(&[1, 16, 20, 30], 26), host(&[16], 27), host(&[16], 28)],
        Some(1e-5),
        |e| vec![e.group_norm(0, 4, 1, 2)],
    );
}

#[test]
fn resampling_and_pointwise() {
    run(
        "pool and upsample",
        vec![host(&[2, 5, 22, 40], 30)],
        Some(1e-6),
        |e| e.pool_and_upsample(0),
    );
    run(
        "pointwise, slices and rows",
        vec![
            host(&[1, 7, 31, 41], 31),
            host(&[1, 7, 31, 41], 32),
            host(&[1, 7, 31, 41], 33),
        ],
        Some(1e-6),
        |e| e.pointwise(0, 1, 2),
    );
}

fn attention_inputs(x: &[usize], d: usize, hd: usize, seed: u64) -> Vec<HostTensor> {
    let mut v = vec![host(x, seed)];
    for (i, s) in [[d, d], [d, d], [d, d]].iter().enumerate() {
        v.push(host(s, seed + 1 + i as u64));
    }
    v.push(host(&[d], seed + 4));
    v.push(host(&[d, d], seed + 5));
    v.push(host(&[hd, 32], seed + 6));
    v.push(host(&[hd], seed + 7));
    v
}

#[test]
fn attention() {
    let w = [1, 2, 3, 4, 5, 6, 7];
    run(
        "row cross attention",
        attention_inputs(&[2, 8, 17, 45], 8, 4, 40),
        Some(1e-5),
        |e| vec![e.attention(0, &w, 2, AttentionLayout::Row, true, false)],
    );
    run(
        "grid attention with the position term",
        attention_inputs(&[1, 16, 12, 30], 16, 8, 50),
        Some(1e-5),
        |e| vec![e.attention(0, &w, 2, AttentionLayout::Grid, false, true)],
    );
    run(
        "grid cross attention",
        attention_inputs(&[2, 8, 16, 40], 8, 4, 60),
        Some(1e-5),
        |e| vec![e.attention(0, &w, 2, AttentionLayout::Grid, true, false)],
    );
}

#[test]
fn matching_correlation_and_convex() {
    // The argmax may flip between backends on near-ties: the matching is
    // compared split against whole only.
    run(
        "global matching",
        vec![host(&[1, 16, 9, 40], 70), host(&[1, 16, 9, 40], 71)],
        None,
        |e| e.matching(0, 1),
    );
    let mut disp = host(&[1, 1, 9, 40], 72);
    disp.data.iter_mut().for_each(|d| *d = (*d + 1.0) * 6.0);
    run(
        "correlation",
        vec![host(&[1, 16, 9, 40], 73), host(&[1, 16, 9, 40], 74), disp],
        Some(1e-5),
        |e| e.correlation(0, 1, 2),
    );
    run(
        "convex combination",
        vec![host(&[1, 1, 10, 12], 75), host(&[1, 9, 40, 48], 76)],
        Some(1e-5),
        |e| vec![e.convex(0, 1, 4)],
    );
}
