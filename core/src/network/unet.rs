//! The U-Net of NETWORK.md §2 and the multi-resolution transformer of §3.

use super::band::{Bands, unit_done};
use super::layers::{Conv, ConvBlock, FeatureFusion, GridBlock, RowBlock};
use super::params::{LoadResult, ParamSource, Prefix, try_array};
use crate::backend::{Activation, Backend, BackendError};

type Result<T> = std::result::Result<T, BackendError>;

/// Four feature levels, finest first (1/4, 1/8, 1/16, 1/32 of the input).
#[derive(Debug)]
pub struct Levels<T> {
    pub z0: T,
    pub z1: T,
    pub z2: T,
    pub z3: T,
}

/// `down_conv{i}.1` (AvgPool 2x2, conv 1x1) and `up_conv{i}.1` (bilinear ×2, conv 1x1).
#[derive(Debug)]
struct Resamplers<W> {
    down: [Conv<W>; 3],
    up: [Conv<W>; 3],
}

impl<W> Resamplers<W> {
    fn load<S: ParamSource<Param = W>>(p: &mut S, at: &Prefix, d: [usize; 3]) -> LoadResult<Self> {
        // (input, output) channels of down_conv{i} and up_conv{i}.
        let down = [(d[0], d[1]), (d[1], d[2]), (d[2], d[2])];
        let up = [(d[1], d[0]), (d[2], d[1]), (d[2], d[2])];
        Ok(Self {
            down: try_array(|i| {
                Conv::load(
                    p,
                    &at.at(format!("down_conv{i}")).at(1),
                    down[i].1,
                    down[i].0,
                    (1, 1),
                )
            })?,
            up: try_array(|i| {
                Conv::load(
                    p,
                    &at.at(format!("up_conv{i}")).at(1),
                    up[i].1,
                    up[i].0,
                    (1, 1),
                )
            })?,
        })
    }
    fn down<B: Backend<Weight = W>>(&self, be: &B, i: usize, x: &B::Tensor) -> Result<B::Tensor> {
        let pooled = be.avg_pool2(x)?;
        self.down[i].same(be, &pooled, Activation::None)
    }
    fn up<B: Backend<Weight = W>>(&self, be: &B, i: usize, x: &B::Tensor) -> Result<B::Tensor> {
        let up = be.upsample2(x)?;
        self.up[i].same(be, &up, Activation::None)
    }
    /// Exactly rows `a..b` of `up(i, coarse)`, from the coarse rows they
    /// reach: fine row r blends coarse rows ⌊r/2⌋−1..⌈r/2⌉, and the 1x1
    /// convolution reaches no further, so one coarse row of margin (cropped)
    /// keeps the slice's own edge clamping away from the rows kept.
    fn up_rows<B: Backend<Weight = W>>(
        &self,
        be: &B,
        i: usize,
        coarse: &B::Tensor,
        a: usize,
        b: usize,
    ) -> Result<B::Tensor> {
        let hc = be.shape(coarse)[2];
        let lo = (a / 2).saturating_sub(1);
        let hi = (b.div_ceil(2) + 1).min(hc);
        if lo == 0 && hi == hc {
            let up = self.up(be, i, coarse)?;
            return if 2 * hc == b - a {
                Ok(up)
            } else {
                be.slice_rows(&up, a, b)
            };
        }
        let up = self.up(be, i, &be.slice_rows(coarse, lo, hi)?)?;
        be.slice_rows(&up, a - 2 * lo, b - 2 * lo)
    }
}

/// UNet(d0, d1, d2, n_attn, pe).
#[derive(Debug)]
pub struct UNet<W> {
    resample: Resamplers<W>,
    concat: [FeatureFusion<W>; 3],
    enc: [ConvBlock<W>; 3],
    dec: [ConvBlock<W>; 3],
    enc3s: Vec<GridBlock<W>>,
    dec3s: Vec<GridBlock<W>>,
}

impl<W> UNet<W> {
    pub fn load<S: ParamSource<Param = W>>(
        p: &mut S,
        at: &Prefix,
        d: [usize; 3],
        n_attn: usize,
        pe: bool,
    ) -> LoadResult<Self> {
        let resample = Resamplers::load(p, at, d)?;
        let concat =
            try_array(|i| FeatureFusion::load(p, &at.at(format!("concat_conv{i}")), d[i], 1))?;
        let enc = try_array(|i| ConvBlock::load(p, &at.at(format!("enc{i}")), d[i]))?;
        let enc3s = (0..n_attn)
            .map(|i| GridBlock::load(p, &at.at("enc3s").at(i), d[2], false, pe))
            .collect::<LoadResult<Vec<_>>>()?;
        let dec = try_array(|i| ConvBlock::load(p, &at.at(format!("dec{i}")), d[i]))?;
        let dec3s = (0..n_attn)
            .map(|i| GridBlock::load(p, &at.at("dec3s").at(i), d[2], false, false))
            .collect::<LoadResult<Vec<_>>>()?;
        Ok(Self {
            resample,
            concat,
            enc,
            dec,
            enc3s,
            dec3s,
        })
    }

    /// Consumes its input and every skip tensor as soon as it is merged.
    pub fn forward<B: Backend<Weight = W>>(
        &self,
        be: &B,
        z: B::Tensor,
        bands: Bands<'_>,
    ) -> Result<Levels<B::Tensor>> {
        let z0 = self.enc[0].forward_owned(be, z, bands)?;
        let z1 = self.enc[1].forward_owned(be, self.resample.down(be, 0, &z0)?, bands)?;
        let z2 = self.enc[2].forward_owned(be, self.resample.down(be, 1, &z1)?, bands)?;
        let mut z3 = self.resample.down(be, 2, &z2)?;
        // Each whole-frame attention block is a work unit of its own.
        for block in self.enc3s.iter().chain(&self.dec3s) {
            z3 = block.forward(be, z3)?;
            unit_done(bands.gate, bands.stage)?;
        }
        // The upsampled coarse level is made band by band inside the fusion,
        // so it never exists whole beside the skip tensor.
        let merge = |level: usize, skip: B::Tensor, coarse: &B::Tensor| -> Result<B::Tensor> {
            let fused = self.concat[level].forward_into_rows(be, skip, bands, |lo, hi| {
                self.resample.up_rows(be, level, coarse, lo, hi)
            })?;
            self.dec[level].forward_owned(be, fused, bands)
        };
        let y2 = merge(2, z2, &z3)?;
        let y1 = merge(1, z1, &y2)?;
        let y0 = merge(0, z0, &y1)?;
        Ok(Levels {
            z0: y0,
            z1: y1,
            z2: y2,
            z3,
        })
    }
}

/// One multi-resolution transformer block (`transformer.uformer_list.{n}`).
#[derive(Debug)]
pub struct Mrt<W> {
    resample: Resamplers<W>,
    down_concat: [FeatureFusion<W>; 3],
    up_concat: [FeatureFusion<W>; 3],
    enc: [RowBlock<W>; 3],
    dec: [RowBlock<W>; 3],
    enc3s: Vec<GridBlock<W>>,
    dec3s: Vec<GridBlock<W>>,
}

impl<W> Mrt<W> {
    pub fn load<S: ParamSource<Param = W>>(p: &mut S, at: &Prefix, c: usize) -> LoadResult<Self> {
        let d = [c, c, 2 * c];
        let heads = [1, 2, 4];
        let resample = Resamplers::load(p, at, d)?;
        let down_concat = try_array(|j| {
            let i = j + 1;
            FeatureFusion::load(p, &at.at(format!("down_concat{i}")), d[(i).min(2)], 1)
        })?;
        let up_concat =
            try_array(|i| FeatureFusion::load(p, &at.at(format!("up_concat{i}")), d[i], 1))?;
        let enc = try_array(|i| RowBlock::load(p, &at.at(format!("enc_attn{i}")), d[i], heads[i]))?;
        let dec = try_array(|i| RowBlock::load(p, &at.at(format!("dec_attn{i}")), d[i], heads[i]))?;
        let enc3s = (0..2)
            .map(|i| GridBlock::load(p, &at.at("enc_attn3s").at(i), d[2], true, false))
            .collect::<LoadResult<Vec<_>>>()?;
        let dec3s = (0..2)
            .map(|i| GridBlock::load(p, &at.at("dec_attn3s").at(i), d[2], true, false))
            .collect::<LoadResult<Vec<_>>>()?;
        Ok(Self {
            resample,
            down_concat,
            up_concat,
            enc,
            dec,
            enc3s,
            dec3s,
        })
    }

    pub fn forward<B: Backend<Weight = W>>(
        &self,
        be: &B,
        z: Levels<B::Tensor>,
        bands: Bands<'_>,
    ) -> Result<Levels<B::Tensor>> {
        let Levels { z0, z1, z2, z3 } = z;
        // Each level is consumed when merged, so no stale copy outlives its use.
        let down = |level: usize, skip: B::Tensor, fine: &B::Tensor| -> Result<B::Tensor> {
            let down = self.resample.down(be, level, fine)?;
            self.down_concat[level].forward_into(be, skip, &down, bands)
        };
        let up = |level: usize, skip: B::Tensor, coarse: &B::Tensor| -> Result<B::Tensor> {
            let fused = self.up_concat[level].forward_into_rows(be, skip, bands, |lo, hi| {
                self.resample.up_rows(be, level, coarse, lo, hi)
            })?;
            self.dec[level].forward(be, fused, bands)
        };
        let z0 = self.enc[0].forward(be, z0, bands)?;
        let z1 = self.enc[1].forward(be, down(0, z1, &z0)?, bands)?;
        let z2 = self.enc[2].forward(be, down(1, z2, &z1)?, bands)?;
        let mut z3 = down(2, z3, &z2)?;
        // Each whole-frame attention block is a work unit of its own.
        for block in self.enc3s.iter().chain(&self.dec3s) {
            z3 = block.forward(be, z3)?;
            unit_done(bands.gate, bands.stage)?;
        }
        let z2 = up(2, z2, &z3)?;
        let z1 = up(1, z1, &z2)?;
        let z0 = up(0, z0, &z1)?;
        Ok(Levels { z0, z1, z2, z3 })
    }
}
