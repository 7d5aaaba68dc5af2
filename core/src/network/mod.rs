//! The S²M² graph (NETWORK.md §1–§7), written once against [`Backend`].

pub mod band;
pub mod layers;
pub mod params;
pub mod position;
pub mod unet;

use std::time::{Duration, Instant};

use band::{Bands, UnitGate, unit_done};
use layers::{Conv, FeatureFusion};
use params::{LoadResult, ParamSource, Prefix, ShapeRecorder};
use unet::{Levels, Mrt, UNet};

use crate::backend::{Activation, Backend, BackendError, LocalStep, MatchResult, RowMoments};

type Result<T> = std::result::Result<T, BackendError>;

/// The network's size: feature channels `C` and transformer blocks `N`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct NetworkConfig {
    pub channels: usize,
    pub blocks: usize,
}

impl NetworkConfig {
    /// The released configurations.
    pub const RELEASED: [(&'static str, NetworkConfig); 4] = [
        (
            "S",
            NetworkConfig {
                channels: 128,
                blocks: 1,
            },
        ),
        (
            "M",
            NetworkConfig {
                channels: 192,
                blocks: 2,
            },
        ),
        (
            "L",
            NetworkConfig {
                channels: 256,
                blocks: 3,
            },
        ),
        (
            "XL",
            NetworkConfig {
                channels: 384,
                blocks: 3,
            },
        ),
    ];

    /// `S`, `M`, `L` or `XL` for a released configuration.
    pub fn size_name(&self) -> Option<&'static str> {
        Self::RELEASED
            .iter()
            .find(|(_, c)| c == self)
            .map(|(n, _)| *n)
    }

    /// Every parameter name and shape this configuration expects.
    pub fn expected_parameters(&self) -> Vec<(String, Vec<usize>)> {
        let mut rec = ShapeRecorder::default();
        // The recorder never fails: every request succeeds.
        let _ = Network::load(&mut rec, *self);
        rec.requested
    }

    pub fn parameter_count(&self) -> usize {
        self.expected_parameters()
            .iter()
            .map(|(_, s)| s.iter().product::<usize>())
            .sum()
    }
}

/// Names of the timed stages, in order.
pub const STAGES: [&str; 7] = [
    "features",
    "pyramid",
    "transformer",
    "global_matching",
    "global_refinement",
    "local_refinement",
    "upsampling",
];

/// Decisions of the network's discontinuities taken as given instead of
/// computed (the golden check pins the reference's where it lies within
/// float32 rounding of them): argmax matches (§4), the `conf > 0.2` mask
/// (§5) and the in-image test (§6). Empty normally.
#[derive(Debug, Clone, Copy, Default)]
pub struct Pins<'a> {
    /// `(pixel, column)` of the global matching.
    pub matches: &'a [(usize, usize)],
    /// `(pixel, conf > 0.2)` of the global refiner.
    pub mask: &'a [(usize, bool)],
    /// `(iteration, pixel, column − disp ≥ 0)` of the local refinement.
    pub visible: &'a [(usize, usize, bool)],
}

/// What one forward pass is asked to do.
#[derive(Clone, Copy, Default)]
pub struct ForwardOptions<'a> {
    pub iterations: usize,
    pub allow_negative: bool,
    /// `(pixel, column)` argmax decisions of the global matching taken as
    /// given (the golden check pins near-ties to the reference); empty normally.
    pub pinned_matches: &'a [(usize, usize)],
    /// `(pixel, conf > 0.2)` decisions of the global refiner's mask (§5)
    /// taken as given (the golden check pins the reference's where it lies
    /// next to the threshold); empty normally.
    pub pinned_mask: &'a [(usize, bool)],
    /// `(iteration, pixel, column − disp ≥ 0)` decisions of the local
    /// refinement's in-image test (§6) taken as given; empty normally.
    pub pinned_visible: &'a [(usize, usize, bool)],
    /// Floats per band intermediate of the banded stages (memory vs. halo work).
    pub band_floats: usize,
    /// Floats per band intermediate of the upsampling (its bands recompute
    /// the widest halos, so they are best taller than the others).
    pub upsample_band_floats: usize,
    /// Largest left 1/2-scale feature map held from the stem to the upsampling.
    pub hold_left_2x_floats: usize,
    /// Rows of 1/4 scale per unit of the global matching (0: one unit).
    pub match_band_rows: usize,
    /// The stem's GroupNorm statistics are gathered band by band and the
    /// pre-norm 1/2-scale features computed again for each band of the
    /// residual convolutions, instead of holding them whole (C·H/2·W/2
    /// floats). Same values: the statistics are reduced in one fixed order.
    pub stem_two_pass: bool,
    /// Hears of every work unit's end (scheduling, cancellation, planning).
    pub gate: Option<&'a dyn UnitGate>,
}

impl std::fmt::Debug for ForwardOptions<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ForwardOptions")
            .field("iterations", &self.iterations)
            .field("allow_negative", &self.allow_negative)
            .field("pinned_matches", &self.pinned_matches.len())
            .field("pinned_mask", &self.pinned_mask.len())
            .field("pinned_visible", &self.pinned_visible.len())
            .field("band_floats", &self.band_floats)
            .field("upsample_band_floats", &self.upsample_band_floats)
            .field("hold_left_2x_floats", &self.hold_left_2x_floats)
            .field("match_band_rows", &self.match_band_rows)
            .field("stem_two_pass", &self.stem_two_pass)
            .field("gated", &self.gate.is_some())
            .finish()
    }
}

/// Default of [`ForwardOptions::hold_left_2x_floats`]: 64 Mi floats
/// (256 MiB). 2448×2048 at C = 128 is 160 Mi floats and is computed again;
/// 1216×1024 (40 Mi) is held.
pub const HOLD_LEFT_2X_FLOATS: usize = 64 << 20;

/// Where [`Network::stem_image`] writes: `x4` rows of batch item `.1`, the
/// left `x2`, and (golden recording) `x2` of both images.
struct StemSinks<'a, T> {
    x4: Option<(&'a mut T, usize)>,
    left_2x: Option<&'a mut T>,
    both_2x: Option<(&'a mut T, usize)>,
    /// Hand on the image's GroupNorm statistics also when they were not
    /// gathered by bands (the upsampling normalises its rows again).
    moments: bool,
}

/// What the stem hands on: `x4`, the left `x2` if held, and the left
/// image's GroupNorm statistics if gathered (two-pass, or the left `x2`
/// not held on a backend that keeps row moments).
type StemOutput<T> = (T, Option<T>, Option<RowMoments>);

/// The left image's 1/2-scale features for the upsampling: held whole, or
/// computed again band by band from the stem's GroupNorm statistics.
enum Left2x<T> {
    Whole(T),
    Rows(RowMoments),
}

/// Full-resolution outputs, `[1, 1, H, W]` each.
#[derive(Debug)]
pub struct ForwardOutput<T> {
    pub disparity: T,
    pub confidence: T,
    pub occlusion: T,
    pub stage_times: Vec<(&'static str, Duration)>,
}

/// Receives named intermediate tensors (golden names) when recording.
pub type Tap<'a, T> = Option<&'a mut dyn FnMut(&str, &T)>;

#[derive(Debug)]
struct Stem<W> {
    conv0_0: Conv<W>,
    conv0_2: Conv<W>,
    down0: Conv<W>,
    down2: Conv<W>,
    norm_w: W,
    norm_b: W,
    conv2_0: Conv<W>,
    conv2_2: Conv<W>,
    down2x: Conv<W>,
}

#[derive(Debug)]
struct GlobalRefiner<W> {
    init0: Conv<W>,
    init2: Conv<W>,
    unet: UNet<W>,
    out: Conv<W>,
}

#[derive(Debug)]
struct Gru<W> {
    z: [Conv<W>; 2],
    r: [Conv<W>; 2],
    q: [Conv<W>; 2],
}

#[derive(Debug)]
struct LocalRefiner<W> {
    corr1: [Conv<W>; 2],
    corr2: [Conv<W>; 2],
    disp: [Conv<W>; 2],
    conf_occ: [Conv<W>; 2],
    cat: [Conv<W>; 2],
    unet: UNet<W>,
    gru: Gru<W>,
    disp_update: [Conv<W>; 2],
    conf_occ_update: [Conv<W>; 2],
}

#[derive(Debug)]
struct Upsampler<W> {
    x4: Conv<W>,
    y4: Conv<W>,
    cat4_0: Conv<W>,
    cat4_2: Conv<W>,
    disp1: Conv<W>,
    rgb1: Conv<W>,
    ctx1: Conv<W>,
    cat1_0: Conv<W>,
    cat1_2: Conv<W>,
}

/// The whole network with its parameters of type `W`.
#[derive(Debug)]
pub struct Network<W> {
    pub config: NetworkConfig,
    stem: Stem<W>,
    pyramid: UNet<W>,
    transformer: Vec<Mrt<W>>,
    match_norm: (W, W),
    global: GlobalRefiner<W>,
    fusion: FeatureFusion<W>,
    ctx: [Conv<W>; 2],
    local: LocalRefiner<W>,
    upsample: Upsampler<W>,
}

fn pair<W, S: ParamSource<Param = W>>(
    p: &mut S,
    at: &Prefix,
    first: (usize, usize, (usize, usize)),
    second: (usize, usize, (usize, usize)),
    second_bias: bool,
) -> LoadResult<[Conv<W>; 2]> {
    let a = Conv::load(p, &at.at(0), first.0, first.1, first.2)?;
    let b = if second_bias {
        Conv::load(p, &at.at(2), second.0, second.1, second.2)?
    } else {
        Conv::load_no_bias(p, &at.at(2), second.0, second.1, second.2)?
    };
    Ok([a, b])
}

impl<W> Network<W> {
    /// Assembles the network, asking `p` for every parameter.
    pub fn load<S: ParamSource<Param = W>>(p: &mut S, config: NetworkConfig) -> LoadResult<Self> {
        let c = config.channels;
        let cnn = Prefix::root("cnn_backbone");
        let stem = Stem {
            conv0_0: Conv::load(p, &cnn.at("conv0.0"), 16, 3, (1, 1))?,
            conv0_2: Conv::load(p, &cnn.at("conv0.2"), 16, 16, (1, 1))?,
            down0: Conv::load(p, &cnn.at("conv1_down.0"), 64, 16, (5, 5))?,
            down2: Conv::load(p, &cnn.at("conv1_down.2"), c, 64, (3, 3))?,
            norm_w: p.param("cnn_backbone.norm1.weight", &[c])?,
            norm_b: p.param("cnn_backbone.norm1.bias", &[c])?,
            conv2_0: Conv::load(p, &cnn.at("conv2.0"), c, c, (3, 3))?,
            conv2_2: Conv::load(p, &cnn.at("conv2.2"), c, c, (3, 3))?,
            down2x: Conv::load(p, &cnn.at("conv2_down.0"), c, c, (3, 3))?,
        };
        let pyramid = UNet::load(
            p,
            &Prefix::root("feat_pyramid"),
            [c, c, 2 * c],
            2 * config.blocks,
            true,
        )?;
        let tr = Prefix::root("transformer.uformer_list");
        let transformer = (0..config.blocks)
            .map(|n| Mrt::load(p, &tr.at(n), c))
            .collect::<LoadResult<Vec<_>>>()?;
        let match_norm = (
            p.param("disp_init.layer_norm.weight", &[c])?,
            p.param("disp_init.layer_norm.bias", &[c])?,
        );
        let g = Prefix::root("global_refiner");
        let global = GlobalRefiner {
            init0: Conv::load(p, &g.at("init_feat.0"), c, c + 2, (3, 3))?,
            init2: Conv::load(p, &g.at("init_feat.2"), c, c, (1, 1))?,
            unet: UNet::load(p, &g.at("refine_unet"), [c, c, c], 1, false)?,
            out: Conv::load(p, &g.at("out_feat.0"), 1, c, (3, 3))?,
        };
        let fusion = FeatureFusion::load(p, &Prefix::root("feat_fusion_layer"), c, 3)?;
        let ctx = pair(
            p,
            &Prefix::root("ctx_feat"),
            (c, c, (1, 1)),
            (c, c, (1, 1)),
            true,
        )?;
        let r = Prefix::root("refiner");
        let gru = r.at("gru");
        let gconv = |p: &mut S, name: &str, k| Conv::load(p, &gru.at(name), c, 2 * c, k);
        let local = LocalRefiner {
            disp: pair(
                p,
                &r.at("disp_feat"),
                (96, 1, (3, 3)),
                (96, 96, (3, 3)),
                true,
            )?,
            corr1: pair(
                p,
                &r.at("corr_feat1"),
                (96, 9, (1, 1)),
                (64, 96, (1, 1)),
                true,
            )?,
            corr2: pair(
                p,
                &r.at("corr_feat2"),
                (96, 9, (1, 1)),
                (64, 96, (1, 1)),
                true,
            )?,
            conf_occ: pair(
                p,
                &r.at("conf_occ_feat"),
                (64, 2, (3, 3)),
                (32, 64, (1, 1)),
                true,
            )?,
            cat: pair(
                p,
                &r.at("disp_corr_ctx_cat"),
                (2 * c, 256 + c, (1, 1)),
                (c, 2 * c, (3, 3)),
                true,
            )?,
            disp_update: pair(
                p,
                &r.at("disp_update"),
                (c, c, (3, 3)),
                (1, c, (3, 3)),
                false,
            )?,
            conf_occ_update: pair(
                p,
                &r.at("conf_occ_update"),
                (c, c, (3, 3)),
                (2, c, (3, 3)),
                false,
            )?,
            gru: Gru {
                z: [gconv(p, "convz1", (3, 1))?, gconv(p, "convz2", (1, 3))?],
                r: [gconv(p, "convr1", (3, 1))?, gconv(p, "convr2", (1, 3))?],
                q: [gconv(p, "convq1", (3, 1))?, gconv(p, "convq2", (1, 3))?],
            },
            unet: UNet::load(p, &r.at("refine_unet"), [c, c, 2 * c], 1, false)?,
        };
        let u1 = Prefix::root("upsample_mask_1x");
        let u4 = Prefix::root("upsample_mask_4x_refine");
        let upsample = Upsampler {
            disp1: Conv::load_transposed(p, &u1.at("conv_disp.0"), 1, 16, 3)?,
            rgb1: Conv::load_transposed(p, &u1.at("conv_rgb.0"), 3, 16, 3)?,
            ctx1: Conv::load_transposed(p, &u1.at("conv_ctx"), c, 16, 2)?,
            cat1_0: Conv::load(p, &u1.at("conv_concat.0"), 48, 48, (3, 3))?,
            cat1_2: Conv::load_transposed(p, &u1.at("conv_concat.2"), 48, 9, 1)?,
            x4: Conv::load_transposed(p, &u4.at("conv_x"), c, 64, 2)?,
            y4: Conv::load(p, &u4.at("conv_y"), 64, c, (3, 3))?,
            cat4_0: Conv::load(p, &u4.at("conv_concat.0"), 128, 128, (3, 3))?,
            cat4_2: Conv::load_transposed(p, &u4.at("conv_concat.2"), 128, 9, 2)?,
        };
        Ok(Self {
            config,
            stem,
            pyramid,
            transformer,
            match_norm,
            global,
            fusion,
            ctx,
            local,
            upsample,
        })
    }
}

/// Ends the backend's frame however the forward pass leaves (an error or a
/// cut between units included).
struct FrameEnd<'a, B: Backend>(&'a B);

impl<B: Backend> Drop for FrameEnd<'_, B> {
    fn drop(&mut self) {
        self.0.end_frame();
    }
}

/// Times stages, forwards taps and marks unit boundaries.
struct Recorder<'a, 'g, T> {
    tap: Tap<'a, T>,
    gate: Option<&'g dyn UnitGate>,
    band_floats: usize,
    upsample_band_floats: usize,
    times: Vec<(&'static str, Duration)>,
    started: Instant,
}

impl<'g, T> Recorder<'_, 'g, T> {
    fn tap(&mut self, name: &str, t: &T) {
        if let Some(f) = self.tap.as_mut() {
            f(name, t);
        }
    }
    fn recording(&self) -> bool {
        self.tap.is_some()
    }
    fn stage_done<B: Backend<Tensor = T>>(&mut self, be: &B, name: &'static str) -> Result<()> {
        be.stage_boundary(name);
        let now = Instant::now();
        self.times.push((name, now - self.started));
        self.started = now;
        unit_done(self.gate, name)
    }
    fn bands(&self, stage: &'static str) -> Bands<'g> {
        Bands {
            floats: self.band_floats,
            single: self.recording(),
            gate: self.gate,
            stage,
        }
    }
}

impl<W: Send + Sync> Network<W> {
    /// Runs the network on normalised images `[2, 3, H, W]` (left, right),
    /// H and W multiples of 32.
    pub fn forward<B: Backend<Weight = W>>(
        &self,
        be: &B,
        images: B::Tensor,
        opts: ForwardOptions<'_>,
        tap: Tap<'_, B::Tensor>,
    ) -> Result<ForwardOutput<B::Tensor>> {
        let [n, ch, h, w] = be.shape(&images);
        if n != 2 || ch != 3 || h % 32 != 0 || w % 32 != 0 || h == 0 || w == 0 {
            return Err(BackendError::Shape(format!(
                "network input {:?}: want [2, 3, 32k, 32m]",
                [n, ch, h, w]
            )));
        }
        let mut rec = Recorder {
            tap,
            gate: opts.gate,
            band_floats: opts.band_floats.max(1),
            upsample_band_floats: opts.upsample_band_floats.max(1),
            times: Vec::new(),
            started: Instant::now(),
        };
        be.begin_frame();
        let _frame = FrameEnd(be);
        let clamp = !opts.allow_negative;

        // §1 CNN stem. On large frames the left image's 1/2-scale features
        // (C·H/2·W/2 floats) are not held through the 1/4-scale stages but
        // computed again for the upsampling: the peak memory sits in local
        // refinement, and this takes them out of it.
        let [_, _, h, w] = be.shape(&images);
        let keep_left_2x =
            rec.recording() || self.config.channels * (h / 2) * (w / 2) <= opts.hold_left_2x_floats;
        let two_pass = opts.stem_two_pass && !rec.recording();
        let (x4, left_2x, left_moments) =
            self.stem(be, &images, keep_left_2x, two_pass, &mut rec)?;
        // From here on only the left image is read (the upsampling's guide).
        let images = {
            let left = be.batch_item(&images, 0)?;
            drop(images);
            left
        };
        rec.stage_done(be, "features")?;

        // §3 pyramid and transformer.
        let bands = rec.bands("pyramid");
        let levels = self.pyramid.forward(be, x4, bands)?;
        rec.tap("pyramid.4x", &levels.z0);
        rec.tap("pyramid.8x", &levels.z1);
        rec.tap("pyramid.16x", &levels.z2);
        rec.tap("pyramid.32x", &levels.z3);
        let f4_left = be.batch_item(&levels.z0, 0)?;
        rec.stage_done(be, "pyramid")?;
        let mut levels: Levels<B::Tensor> = levels;
        for mrt in &self.transformer {
            levels = mrt.forward(be, levels, bands.in_stage("transformer"))?;
        }
        let t4 = levels.z0;
        drop((levels.z1, levels.z2, levels.z3));
        rec.tap("transformer.feature_tr_4x", &t4);
        rec.stage_done(be, "transformer")?;

        // §4 global matching on layer-normed features.
        // Split before normalising (the norm is per pixel), so that no
        // second two-image map exists beside `t4`.
        let norm = Some((&self.match_norm.0, &self.match_norm.1));
        let t4_left = be.batch_item(&t4, 0)?;
        let t4_right = be.batch_item(&t4, 1)?;
        drop(t4);
        let feat_r = be.layer_norm(&t4_right, norm)?;
        drop(t4_right);
        let feat_l = be.layer_norm(&t4_left, norm)?;
        rec.tap("disp_init.left_features", &feat_l);
        rec.tap("disp_init.right_features", &feat_r);
        let (m, prob) = self.match_rows(be, &feat_l, &feat_r, &opts, &rec)?;
        if let Some(prob) = &prob {
            rec.tap("disp_init.prob", prob);
        }
        rec.tap("disp_init.disp", &m.disparity);
        rec.tap("disp_init.conf", &m.confidence);
        rec.tap("disp_init.occ", &m.occlusion);
        rec.stage_done(be, "global_matching")?;

        // §5 global refinement.
        let bands = bands.in_stage("global_refinement");
        let g = &self.global;
        // Pinned mask decisions act through the confidence the mask is taken
        // from (only here; §6 gets the confidence unchanged).
        let pinned_conf = pin_mask(be, &m.confidence, opts.pinned_mask)?;
        let mask_conf = pinned_conf.as_ref().unwrap_or(&m.confidence);
        let (prefix, mask) = be.global_refine_input(&m.disparity, mask_conf)?;
        rec.tap("global.mask", &mask);
        let [_, c, h4, w4] = be.shape(&t4_left);
        let feat = bands.run(be, [1, c, h4, w4], 3 * c, 1, |lo, hi| {
            let feat = be.concat(&[
                &be.slice_rows(&prefix, lo, hi)?,
                &be.slice_rows(&t4_left, lo, hi)?,
            ])?;
            let feat = g.init0.same(be, &feat, Activation::Gelu)?;
            g.init2.same(be, &feat, Activation::None)
        })?;
        let r = g.unet.forward(be, feat, bands)?.z0;
        let update = bands.run(be, [1, 1, h4, w4], c, 1, |lo, hi| {
            g.out
                .same(be, &be.slice_rows(&r, lo, hi)?, Activation::None)
        })?;
        drop(r);
        let update = be.scale(&update, 100.0)?;
        let (raw, mut disp) = be.global_refine_merge(&m.disparity, mask_conf, &update, clamp)?;
        drop(pinned_conf);
        rec.tap("global.disp_raw", &raw);
        rec.tap("global.disp", &disp);
        let (mut conf, mut occ) = (m.confidence, m.occlusion);
        rec.stage_done(be, "global_refinement")?;

        // §6 local iterative refinement.
        let bands = bands.in_stage("local_refinement");
        let fu = self.fusion.forward(be, &t4_left, &f4_left, bands)?;
        drop((t4_left, f4_left));
        rec.tap("fusion.feature0_fusion_4x", &fu);
        // A block, so that the first convolution's output is dropped here
        // (a shadowed binding would live through the whole refinement).
        let ctx = {
            let ctx0 = self.ctx[0].same(be, &fu, Activation::Gelu)?;
            drop(fu);
            self.ctx[1].same(be, &ctx0, Activation::None)?
        };
        rec.tap("ctx.ctx0", &ctx);
        let mut hidden = be.scale(&ctx, 1.0)?;
        hidden = self.tanh(be, hidden)?;
        rec.tap("ctx.hidden0", &hidden);
        let l = &self.local;
        for iter in 0..opts.iterations {
            let name = |s: &str| format!("local.iter{iter}.{s}");
            let (corr1, corr2) = be.correlation(&feat_l, &feat_r, &disp)?;
            rec.tap(&name("corr1"), &corr1);
            rec.tap(&name("corr2"), &corr2);
            let logits = be.confidence_logits(&conf, &occ)?;
            // The refinement head (3x3 reach 3 rows), banded.
            let x = bands.run(be, [1, c, h4, w4], 256 + 3 * c, 3, |lo, hi| {
                let sl = |t: &B::Tensor| be.slice_rows(t, lo, hi);
                let a =
                    l.corr1[0].same(be, &be.scale(&sl(&corr1)?, 1.0 / 16.0)?, Activation::Gelu)?;
                let a = l.corr1[1].same(be, &a, Activation::None)?;
                let b =
                    l.corr2[0].same(be, &be.scale(&sl(&corr2)?, 1.0 / 16.0)?, Activation::Gelu)?;
                let b = l.corr2[1].same(be, &b, Activation::None)?;
                let e = l.disp[0].same(be, &be.scale(&sl(&disp)?, 0.01)?, Activation::Gelu)?;
                let e = l.disp[1].same(be, &e, Activation::None)?;
                let q = l.conf_occ[0].same(be, &sl(&logits)?, Activation::Gelu)?;
                let q = l.conf_occ[1].same(be, &q, Activation::None)?;
                let x = be.concat(&[&e, &a, &b, &sl(&ctx)?, &q])?;
                drop((a, b, e, q));
                let x = l.cat[0].same(be, &x, Activation::Gelu)?;
                l.cat[1].same(be, &x, Activation::None)
            })?;
            drop((corr1, corr2));
            let x = l.unet.forward(be, x, bands)?.z0;
            // The ConvGRU: 3x1 then 1x3 convolutions, q after r: 2 rows of reach.
            hidden = bands.run_in_place(be, hidden, 6 * c, 2, |hidden, lo, hi| {
                let mut hidden = be.slice_rows(hidden, lo, hi)?;
                let x = be.slice_rows(&x, lo, hi)?;
                for k in 0..2 {
                    let hx = be.concat(&[&hidden, &x])?;
                    let z = l.gru.z[k].same(be, &hx, Activation::Sigmoid)?;
                    let r = l.gru.r[k].same(be, &hx, Activation::Sigmoid)?;
                    drop(hx);
                    let rh = be.mul(r, &hidden)?;
                    let rhx = be.concat(&[&rh, &x])?;
                    drop(rh);
                    let q = l.gru.q[k].same(be, &rhx, Activation::Tanh)?;
                    hidden = be.gru_mix(hidden, &z, &q)?;
                }
                Ok(hidden)
            })?;
            drop(x);
            rec.tap(&name("hidden"), &hidden);
            // Disparity and confidence/occlusion updates (two 3x3 each), banded.
            let updates = bands.run(be, [1, 3, h4, w4], 3 * c, 2, |lo, hi| {
                let hs = be.slice_rows(&hidden, lo, hi)?;
                let delta = l.disp_update[0].same(be, &hs, Activation::Gelu)?;
                let delta = l.disp_update[1].same(be, &delta, Activation::None)?;
                let dcdo = l.conf_occ_update[0].same(be, &hs, Activation::Gelu)?;
                let dcdo = l.conf_occ_update[1].same(be, &dcdo, Activation::None)?;
                be.concat(&[&delta, &dcdo])
            })?;
            let delta = be.slice_channels(&updates, 0, 1)?;
            let dcdo = be.slice_channels(&updates, 1, 2)?;
            drop(updates);
            let mut step = be.local_update(&disp, &delta, &dcdo, &logits, clamp)?;
            pin_visible(be, &mut step, iter, opts.pinned_visible)?;
            rec.tap(&name("disp_raw"), &step.disparity_raw);
            rec.tap(&name("conf"), &step.confidence);
            rec.tap(&name("occ_raw"), &step.occlusion_raw);
            rec.tap(&name("disp"), &step.disparity);
            rec.tap(&name("occ"), &step.occlusion);
            (disp, conf, occ) = (step.disparity, step.confidence, step.occlusion);
            if iter + 1 < opts.iterations {
                unit_done(rec.gate, "local_refinement")?;
            }
        }
        drop((feat_l, feat_r, ctx));
        rec.stage_done(be, "local_refinement")?;

        // §7 upsampling to full resolution.
        // Not held: its rows are computed again where each band needs them
        // (from the stem's statistics), or whole when there are none.
        let left_2x = match (left_2x, left_moments) {
            (Some(t), _) => Left2x::Whole(t),
            (None, Some(m)) => Left2x::Rows(m),
            (None, None) => Left2x::Whole(self.left_2x(be, &images, &rec)?),
        };
        let (disparity, confidence, occlusion) = self.upsample(
            be,
            &images,
            &hidden,
            left_2x,
            [&disp, &occ, &conf],
            &mut rec,
        )?;
        drop(hidden);
        rec.stage_done(be, "upsampling")?;
        // Where the device timed the stages, its times replace the host's
        // (which only measure how long recording the work took).
        let device = be.device_stage_spans()?;
        if device.len() == rec.times.len() {
            rec.times = device.iter().map(|s| (s.stage, s.end - s.start)).collect();
            if let Some(gate) = rec.gate {
                gate.device_spans(&device);
            }
        }
        Ok(ForwardOutput {
            disparity,
            confidence,
            occlusion,
            stage_times: rec.times,
        })
    }

    /// §1 for both images, in row bands: returns `x4` `[2, C, H/4, W/4]` and,
    /// when `keep_left_2x`, the left image's `x2` `[1, C, H/2, W/2]` for the
    /// upsamplers (otherwise they get it from [`Network::left_2x`] later).
    fn stem<B: Backend<Weight = W>>(
        &self,
        be: &B,
        images: &B::Tensor,
        keep_left_2x: bool,
        two_pass: bool,
        rec: &mut Recorder<'_, '_, B::Tensor>,
    ) -> Result<StemOutput<B::Tensor>> {
        let [_, _, h, w] = be.shape(images);
        let (h2, w2, h4, w4) = (h / 2, w / 2, h / 4, w / 4);
        let c = self.config.channels;
        let single = rec.recording();
        let mut x4 = be.zeros([2, c, h4, w4])?;
        let mut left_2x = if keep_left_2x {
            Some(be.zeros([1, c, h2, w2])?)
        } else {
            None
        };
        let mut both_2x = if single {
            Some(be.zeros([2, c, h2, w2])?)
        } else {
            None
        };
        let mut left_moments = None;
        for image in 0..2 {
            let mut sinks = StemSinks {
                x4: Some((&mut x4, image)),
                left_2x: if image == 0 { left_2x.as_mut() } else { None },
                both_2x: both_2x.as_mut().map(|t| (t, image)),
                moments: image == 0 && !keep_left_2x && be.gathers_row_moments(),
            };
            let moments =
                self.stem_image(be, images, image, rec, two_pass, "features", &mut sinks)?;
            if image == 0 {
                left_moments = moments;
                unit_done(rec.gate, "features")?;
            }
        }
        rec.tap("cnn.feature_4x", &x4);
        if let Some(both) = &both_2x {
            rec.tap("cnn.feature_2x", both);
        }
        Ok((x4, left_2x, left_moments))
    }

    /// The left image's `x2` `[1, C, H/2, W/2]`, computed again (the same
    /// arithmetic as in [`Network::stem`], so the same values).
    fn left_2x<B: Backend<Weight = W>>(
        &self,
        be: &B,
        images: &B::Tensor,
        rec: &Recorder<'_, '_, B::Tensor>,
    ) -> Result<B::Tensor> {
        let [_, _, h, w] = be.shape(images);
        let mut left_2x = be.zeros([1, self.config.channels, h / 2, w / 2])?;
        let mut sinks = StemSinks {
            x4: None,
            left_2x: Some(&mut left_2x),
            both_2x: None,
            moments: false,
        };
        self.stem_image(be, images, 0, rec, false, "upsampling", &mut sinks)?;
        Ok(left_2x)
    }

    /// §1 for one image, writing the requested outputs. With `two_pass` the
    /// pre-norm features are never whole: a first pass over bands gathers the
    /// GroupNorm statistics, and each band of the residual convolutions
    /// computes its pre-norm rows again.
    #[allow(clippy::too_many_arguments)]
    fn stem_image<B: Backend<Weight = W>>(
        &self,
        be: &B,
        images: &B::Tensor,
        image: usize,
        rec: &Recorder<'_, '_, B::Tensor>,
        two_pass: bool,
        stage: &'static str,
        sinks: &mut StemSinks<'_, B::Tensor>,
    ) -> Result<Option<RowMoments>> {
        let s = &self.stem;
        let (budget, single, gate) = (rec.band_floats, rec.recording(), rec.gate);
        let [_, _, h, w] = be.shape(images);
        let (h2, w2, h4) = (h / 2, w / 2, h / 4);
        let c = self.config.channels;
        let img = be.batch_item(images, image)?;
        let pre_chain = |lo: usize, hi: usize| self.pre_chain(be, &img, lo, hi);
        let pre_rows = |a: usize, b: usize| self.pre_rows(be, &img, a, b);
        let pre_band = band::band_rows(64.max(c).max(32), w2, 1, h2, budget, single);
        let held = if two_pass {
            let mut moments = RowMoments::new(c, h2, w2);
            let mut a = 0;
            while a < h2 {
                let b = (a + pre_band).min(h2);
                be.add_row_moments(&pre_rows(a, b)?, a, &mut moments)?;
                a = b;
                unit_done(gate, stage)?;
            }
            Err(moments)
        } else {
            let pre = band::banded(
                be,
                gate,
                stage,
                [1, c, h2, w2],
                h2,
                pre_band,
                2,
                1,
                1,
                &pre_chain,
            )?;
            // GroupNorm needs whole-image statistics; kept for the upsampling
            // when it computes this image's rows again (the same reduction
            // `group_norm` makes, so the same values).
            let kept = if sinks.moments {
                let mut moments = RowMoments::new(c, h2, w2);
                be.add_row_moments(&pre, 0, &mut moments)?;
                Some(moments)
            } else {
                None
            };
            Ok((be.group_norm(pre, 8, &s.norm_w, &s.norm_b)?, kept))
        };
        // conv2 (residual) and conv2_down in bands of 1/4-scale rows (halo 2).
        let band = band::band_rows(2 * c, 2 * w2, 1, h4, budget, single);
        let mut a = 0;
        while a < h4 {
            let b = (a + band).min(h4);
            let (lo, hi) = (a.saturating_sub(2), (b + 2).min(h4));
            let xs = match &held {
                Ok((x2, _)) => be.slice_rows(x2, 2 * lo, 2 * hi)?,
                Err(moments) => {
                    be.group_norm_with(pre_rows(2 * lo, 2 * hi)?, 8, moments, &s.norm_w, &s.norm_b)?
                }
            };
            let y = s.conv2_0.same(be, &xs, Activation::Gelu)?;
            let y = s.conv2_2.same(be, &y, Activation::None)?;
            let y = be.add(y, &xs)?;
            drop(xs);
            let kept = be.slice_rows(&y, 2 * (a - lo), 2 * (b - lo))?;
            if let Some(t) = sinks.left_2x.as_deref_mut() {
                be.write_rows(t, &kept, 0, 2 * a)?;
            }
            if let Some((t, i)) = sinks.both_2x.as_mut() {
                be.write_rows(t, &kept, *i, 2 * a)?;
            }
            drop(kept);
            if let Some((t, i)) = sinks.x4.as_mut() {
                let q = s.down2x.forward(be, &y, 2, (1, 1), Activation::None)?;
                be.write_rows(t, &be.slice_rows(&q, a - lo, b - lo)?, *i, a)?;
            }
            a = b;
            if a < h4 {
                unit_done(gate, stage)?;
            }
        }
        Ok(match held {
            Ok((_, kept)) => kept,
            Err(moments) => Some(moments),
        })
    }

    /// Pre-norm x2 of 1/2-scale rows `lo..hi` of one image `[1, 3, H, W]`
    /// as computed from those image rows alone: the 5x5/2 and 3x3 convs
    /// reach 2 rows, so rows within 2 of a cut that is not the border are wrong.
    fn pre_chain<B: Backend<Weight = W>>(
        &self,
        be: &B,
        img: &B::Tensor,
        lo: usize,
        hi: usize,
    ) -> Result<B::Tensor> {
        let s = &self.stem;
        let rows = be.slice_rows(img, 2 * lo, 2 * hi)?;
        let x = s.conv0_0.same(be, &rows, Activation::Gelu)?;
        let x = s.conv0_2.same(be, &x, Activation::None)?;
        let x = s.down0.forward(be, &x, 2, (2, 2), Activation::Gelu)?;
        s.down2.same(be, &x, Activation::None)
    }

    /// Exactly rows `a..b` of the pre-norm x2 of `img`.
    fn pre_rows<B: Backend<Weight = W>>(
        &self,
        be: &B,
        img: &B::Tensor,
        a: usize,
        b: usize,
    ) -> Result<B::Tensor> {
        let h2 = be.shape(img)[2] / 2;
        let (lo, hi) = (a.saturating_sub(2), (b + 2).min(h2));
        let t = self.pre_chain(be, img, lo, hi)?;
        if lo == a && hi == b {
            return Ok(t);
        }
        be.slice_rows(&t, a - lo, b - lo)
    }

    /// Exactly rows `a..b` of the left image's x2 (after the residual
    /// convolutions), from the image and the stem's GroupNorm statistics.
    fn left_2x_rows<B: Backend<Weight = W>>(
        &self,
        be: &B,
        img: &B::Tensor,
        moments: &RowMoments,
        a: usize,
        b: usize,
    ) -> Result<B::Tensor> {
        let s = &self.stem;
        let h2 = be.shape(img)[2] / 2;
        let (lo, hi) = (a.saturating_sub(2), (b + 2).min(h2));
        let xs = be.group_norm_with(
            self.pre_rows(be, img, lo, hi)?,
            8,
            moments,
            &s.norm_w,
            &s.norm_b,
        )?;
        let y = s.conv2_0.same(be, &xs, Activation::Gelu)?;
        let y = s.conv2_2.same(be, &y, Activation::None)?;
        let y = be.add(y, &xs)?;
        if lo == a && hi == b {
            return Ok(y);
        }
        be.slice_rows(&y, a - lo, b - lo)
    }

    /// §4 on layer-normed features, in bands of rows where nothing is
    /// recorded or pinned: each row's matching is independent (epipolar
    /// lines stay whole), so bands give the same maps.
    #[allow(clippy::type_complexity)]
    fn match_rows<B: Backend<Weight = W>>(
        &self,
        be: &B,
        feat_l: &B::Tensor,
        feat_r: &B::Tensor,
        opts: &ForwardOptions<'_>,
        rec: &Recorder<'_, '_, B::Tensor>,
    ) -> Result<(MatchResult<B::Tensor>, Option<B::Tensor>)> {
        let [_, _, h4, w4] = be.shape(feat_l);
        let rows = opts.match_band_rows;
        if rec.recording() || !opts.pinned_matches.is_empty() || rows == 0 || rows >= h4 {
            return be.global_matching(
                feat_l,
                feat_r,
                opts.allow_negative,
                rec.recording(),
                opts.pinned_matches,
            );
        }
        let maps = band::banded(
            be,
            rec.gate,
            "global_matching",
            [1, 3, h4, w4],
            h4,
            rows,
            0,
            1,
            1,
            |lo, hi| {
                let (m, _) = be.global_matching(
                    &be.slice_rows(feat_l, lo, hi)?,
                    &be.slice_rows(feat_r, lo, hi)?,
                    opts.allow_negative,
                    false,
                    &[],
                )?;
                be.concat(&[&m.disparity, &m.confidence, &m.occlusion])
            },
        )?;
        let m = MatchResult {
            disparity: be.slice_channels(&maps, 0, 1)?,
            confidence: be.slice_channels(&maps, 1, 1)?,
            occlusion: be.slice_channels(&maps, 2, 1)?,
        };
        Ok((m, None))
    }

    /// §7: convex ×4 upsampling, then the edge-guided full-resolution filter,
    /// fused in one pass of full-resolution row bands: each band computes
    /// the left 1/2-scale features it needs once, the ×4 mask and the
    /// upsampled maps of its rows (with their halos), then the filter. No
    /// full-resolution mask or upsampled map is ever whole. `maps` are
    /// disparity, occlusion and confidence at 1/4.
    fn upsample<B: Backend<Weight = W>>(
        &self,
        be: &B,
        images: &B::Tensor,
        hidden: &B::Tensor,
        left_2x: Left2x<B::Tensor>,
        maps: [&B::Tensor; 3],
        rec: &mut Recorder<'_, '_, B::Tensor>,
    ) -> Result<(B::Tensor, B::Tensor, B::Tensor)> {
        const STAGE: &str = "upsampling";
        let u = &self.upsample;
        let [_, _, h, w] = be.shape(images);
        let (h2, h4) = (h / 2, h / 4);
        let left_image = be.batch_item(images, 0)?;
        let left_rows = |a: usize, b: usize| -> Result<B::Tensor> {
            match &left_2x {
                Left2x::Whole(t) => be.slice_rows(t, a, b),
                Left2x::Rows(m) => self.left_2x_rows(be, &left_image, m, a, b),
            }
        };
        let single = rec.recording();
        // Rows per band, a multiple of 4 (whole 1/4-scale rows); the filter's
        // widest intermediate has 2·48 channels at full resolution.
        let band = band::band_rows(2 * 48, w, 4, h, rec.upsample_band_floats, single);
        // Recording (one band): the whole intermediates for the taps.
        let mut taps: Option<[B::Tensor; 5]> = None;
        let out = band::banded(
            be,
            rec.gate,
            STAGE,
            [1, 3, h, w],
            h,
            band,
            // The filter (ConvT 3x3, conv 3x3, combine) reaches 3 rows.
            4,
            4,
            1,
            |lo, hi| {
                // 1/4-scale rows the convex combination of rows lo..hi reads
                // (it pads by replication, so only the frame's edges clip).
                let (q0, q1) = ((lo / 4).saturating_sub(1), (hi / 4 + 1).min(h4));
                // 1/2-scale rows of the mask chain for those, with its halo
                // (conv_y and conv_concat.0 reach 2 rows); all even.
                let (p0, p1) = (2 * q0, 2 * q1);
                let (m0, m1) = (p0.saturating_sub(2), (p1 + 2).min(h2));
                let ls = left_rows(m0, m1)?;
                let hs = be.slice_rows(hidden, m0 / 2, m1 / 2)?;
                let a = u.x4.transposed(be, &hs, 2, 0, Activation::None)?;
                drop(hs);
                let b = u.y4.same(be, &ls, Activation::None)?;
                let ab = be.concat(&[&a, &b])?;
                drop((a, b));
                let m = u.cat4_0.same(be, &ab, Activation::Relu)?;
                drop(ab);
                let m4 = u.cat4_2.transposed(be, &m, 2, 0, Activation::None)?;
                drop(m);
                // Full-resolution rows 4·q0..4·q1 of the mask.
                let m4 = be.slice_rows(&m4, 2 * (p0 - m0), 2 * (p1 - m0))?;
                let values = maps
                    .iter()
                    .map(|t| be.slice_rows(t, q0, q1))
                    .collect::<Result<Vec<_>>>()?;
                let refs: Vec<&B::Tensor> = values.iter().collect();
                let up = be.convex_combine(&refs, &[4.0, 1.0, 1.0], &m4, 4)?;
                drop(values);
                let (o0, o1) = (lo - 4 * q0, hi - 4 * q0);
                let d = be.slice_rows(&up[0], o0, o1)?;
                let o = be.slice_rows(&up[1], o0, o1)?;
                let c = be.slice_rows(&up[2], o0, o1)?;
                let a = u.disp1.transposed(be, &d, 1, 1, Activation::Relu)?;
                let b = u.rgb1.transposed(
                    be,
                    &be.slice_rows(&left_image, lo, hi)?,
                    1,
                    1,
                    Activation::Relu,
                )?;
                let cx = be.slice_rows(&ls, lo / 2 - m0, hi / 2 - m0)?;
                drop(ls);
                let cx = u.ctx1.transposed(be, &cx, 2, 0, Activation::None)?;
                let abc = be.concat(&[&a, &b, &cx])?;
                drop((a, b, cx));
                let m = u.cat1_0.same(be, &abc, Activation::Relu)?;
                drop(abc);
                let m1 = u.cat1_2.transposed(be, &m, 1, 0, Activation::None)?;
                drop(m);
                let out = be.convex_combine(&[&d, &o, &c], &[1.0; 3], &m1, 1)?;
                if single {
                    let [ud, uo, uc]: [B::Tensor; 3] = up
                        .try_into()
                        .map_err(|_| BackendError::Shape("convex combine result count".into()))?;
                    taps = Some([m4, ud, uo, uc, m1]);
                }
                let refs: Vec<&B::Tensor> = out.iter().collect();
                be.concat(&refs)
            },
        )?;
        if let Some([m4, ud, uo, uc, m1]) = &taps {
            rec.tap("up4x.mask", m4);
            rec.tap("up4x.disp", ud);
            rec.tap("up4x.occ", uo);
            rec.tap("up4x.conf", uc);
            rec.tap("up1x.filter_weights", m1);
        }
        drop(taps);
        let disparity = be.slice_channels(&out, 0, 1)?;
        let occlusion = be.slice_channels(&out, 1, 1)?;
        let confidence = be.slice_channels(&out, 2, 1)?;
        rec.tap("out.disp", &disparity);
        rec.tap("out.occ", &occlusion);
        rec.tap("out.conf", &confidence);
        Ok((disparity, confidence, occlusion))
    }

    fn tanh<B: Backend<Weight = W>>(&self, be: &B, x: B::Tensor) -> Result<B::Tensor> {
        be.activation(x, Activation::Tanh)
    }
}

/// The confidence with the pinned `conf > 0.2` decisions of §5 forced: a
/// pixel pinned above the threshold gets at least the next float above 0.2,
/// one pinned below at most 0.2. `None` when nothing is pinned.
fn pin_mask<B: Backend>(
    be: &B,
    confidence: &B::Tensor,
    pins: &[(usize, bool)],
) -> Result<Option<B::Tensor>> {
    if pins.is_empty() {
        return Ok(None);
    }
    let mut host = be.download(confidence)?;
    const THRESHOLD: f32 = 0.2;
    for &(i, above) in pins {
        if let Some(v) = host.data.get_mut(i) {
            if above && *v <= THRESHOLD {
                *v = THRESHOLD.next_up();
            } else if !above && *v > THRESHOLD {
                *v = THRESHOLD;
            }
        }
    }
    let shape = be.shape(confidence);
    Ok(Some(be.upload(shape, host.data)?))
}

/// Forces the pinned in-image decisions of §6 for iteration `iter`: a pixel
/// pinned visible keeps its occlusion before the test, one pinned outside
/// gets 0.
fn pin_visible<B: Backend>(
    be: &B,
    step: &mut LocalStep<B::Tensor>,
    iter: usize,
    pins: &[(usize, usize, bool)],
) -> Result<()> {
    if !pins.iter().any(|p| p.0 == iter) {
        return Ok(());
    }
    let raw = be.download(&step.occlusion_raw)?;
    let mut occ = be.download(&step.occlusion)?;
    for &(_, i, visible) in pins.iter().filter(|p| p.0 == iter) {
        if let (Some(o), Some(&r)) = (occ.data.get_mut(i), raw.data.get(i)) {
            *o = if visible { r } else { 0.0 };
        }
    }
    let shape = be.shape(&step.occlusion);
    step.occlusion = be.upload(shape, occ.data)?;
    Ok(())
}
