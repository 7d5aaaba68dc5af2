//! The building blocks of NETWORK.md §2, generic over where weights live.

use super::band::Bands;
use super::params::{LoadResult, ParamSource, Prefix};
use crate::backend::{Activation, AttentionLayout, AttentionWeights, Backend, BackendError};

type Result<T> = std::result::Result<T, BackendError>;

/// A convolution (or transposed convolution) with optional bias.
#[derive(Debug)]
pub struct Conv<W> {
    pub weight: W,
    pub bias: Option<W>,
}

impl<W> Conv<W> {
    /// Weight `[co, ci, kh, kw]` with bias.
    pub fn load<S: ParamSource<Param = W>>(
        p: &mut S,
        at: &Prefix,
        co: usize,
        ci: usize,
        k: (usize, usize),
    ) -> LoadResult<Self> {
        Ok(Self {
            weight: p.param(&at.key("weight"), &[co, ci, k.0, k.1])?,
            bias: Some(p.param(&at.key("bias"), &[co])?),
        })
    }
    pub fn load_no_bias<S: ParamSource<Param = W>>(
        p: &mut S,
        at: &Prefix,
        co: usize,
        ci: usize,
        k: (usize, usize),
    ) -> LoadResult<Self> {
        Ok(Self {
            weight: p.param(&at.key("weight"), &[co, ci, k.0, k.1])?,
            bias: None,
        })
    }
    /// Transposed convolution: weight `[ci, co, kh, kw]`, bias `[co]`.
    pub fn load_transposed<S: ParamSource<Param = W>>(
        p: &mut S,
        at: &Prefix,
        ci: usize,
        co: usize,
        k: usize,
    ) -> LoadResult<Self> {
        Ok(Self {
            weight: p.param(&at.key("weight"), &[ci, co, k, k])?,
            bias: Some(p.param(&at.key("bias"), &[co])?),
        })
    }

    pub fn forward<B: Backend<Weight = W>>(
        &self,
        be: &B,
        x: &B::Tensor,
        stride: usize,
        pad: (usize, usize),
        act: Activation,
    ) -> Result<B::Tensor> {
        be.conv2d(x, &self.weight, self.bias.as_ref(), stride, pad, act)
    }

    /// Same-size convolution with padding k/2.
    pub fn same<B: Backend<Weight = W>>(
        &self,
        be: &B,
        x: &B::Tensor,
        act: Activation,
    ) -> Result<B::Tensor> {
        let s = be.weight_shape(&self.weight);
        let pad = (s[2] / 2, s[3] / 2);
        be.conv2d(x, &self.weight, self.bias.as_ref(), 1, pad, act)
    }

    pub fn transposed<B: Backend<Weight = W>>(
        &self,
        be: &B,
        x: &B::Tensor,
        stride: usize,
        pad: usize,
        act: Activation,
    ) -> Result<B::Tensor> {
        be.conv_transpose2d(x, &self.weight, self.bias.as_ref(), stride, pad, act)
    }
}

/// A token-wise Linear layer, weight `[out, in]`.
#[derive(Debug)]
pub struct Linear<W> {
    pub weight: W,
    pub bias: Option<W>,
}

impl<W> Linear<W> {
    pub fn load<S: ParamSource<Param = W>>(
        p: &mut S,
        at: &Prefix,
        out: usize,
        inp: usize,
    ) -> LoadResult<Self> {
        Ok(Self {
            weight: p.param(&at.key("weight"), &[out, inp])?,
            bias: Some(p.param(&at.key("bias"), &[out])?),
        })
    }
    pub fn forward<B: Backend<Weight = W>>(
        &self,
        be: &B,
        x: &B::Tensor,
        act: Activation,
    ) -> Result<B::Tensor> {
        be.linear(x, &self.weight, self.bias.as_ref(), act)
    }
}

/// FeatureFusion(d, k): a gated blend of two maps (`feature_gate`, `feature_fusion`).
#[derive(Debug)]
pub struct FeatureFusion<W> {
    gate0: Conv<W>,
    gate2: Conv<W>,
    fuse0: Conv<W>,
    fuse2: Conv<W>,
}

impl<W> FeatureFusion<W> {
    pub fn load<S: ParamSource<Param = W>>(
        p: &mut S,
        at: &Prefix,
        d: usize,
        k: usize,
    ) -> LoadResult<Self> {
        let g = at.at("feature_gate");
        let f = at.at("feature_fusion");
        Ok(Self {
            gate0: Conv::load(p, &g.at(0), d, 2 * d, (k, k))?,
            gate2: Conv::load(p, &g.at(2), d, d, (1, 1))?,
            fuse0: Conv::load(p, &f.at(0), 2 * d, 2 * d, (k, k))?,
            fuse2: Conv::load(p, &f.at(2), d, 2 * d, (1, 1))?,
        })
    }

    /// `a` is the input weighted by the gate; in row bands.
    pub fn forward<B: Backend<Weight = W>>(
        &self,
        be: &B,
        a: &B::Tensor,
        b: &B::Tensor,
        bands: Bands<'_>,
    ) -> Result<B::Tensor> {
        let shape = be.shape(a);
        let halo = be.weight_shape(&self.gate0.weight)[2] / 2;
        bands.run(be, shape, 6 * shape[1], halo, |lo, hi| {
            self.whole(be, &be.slice_rows(a, lo, hi)?, &be.slice_rows(b, lo, hi)?)
        })
    }

    /// As [`FeatureFusion::forward`], consuming `a`: with 1x1 kernels each
    /// band's result replaces the same rows of `a` in place.
    pub fn forward_into<B: Backend<Weight = W>>(
        &self,
        be: &B,
        a: B::Tensor,
        b: &B::Tensor,
        bands: Bands<'_>,
    ) -> Result<B::Tensor> {
        if be.weight_shape(&self.gate0.weight)[2] != 1 {
            return self.forward(be, &a, b, bands);
        }
        let channels = be.shape(&a)[1];
        bands.map_rows_in_place(be, a, 6 * channels, |lo, hi, rows| {
            self.whole(be, &rows, &be.slice_rows(b, lo, hi)?)
        })
    }

    /// As [`FeatureFusion::forward_into`], with `b`'s rows made on demand by
    /// `b_rows(lo, hi)` (so `b` need not exist whole when the kernels are 1x1).
    pub fn forward_into_rows<B: Backend<Weight = W>>(
        &self,
        be: &B,
        a: B::Tensor,
        bands: Bands<'_>,
        b_rows: impl Fn(usize, usize) -> Result<B::Tensor>,
    ) -> Result<B::Tensor> {
        let [_, channels, h, _] = be.shape(&a);
        if be.weight_shape(&self.gate0.weight)[2] != 1 {
            let b = b_rows(0, h)?;
            return self.forward(be, &a, &b, bands);
        }
        bands.map_rows_in_place(be, a, 6 * channels, |lo, hi, rows| {
            self.whole(be, &rows, &b_rows(lo, hi)?)
        })
    }

    fn whole<B: Backend<Weight = W>>(
        &self,
        be: &B,
        a: &B::Tensor,
        b: &B::Tensor,
    ) -> Result<B::Tensor> {
        let cat = be.concat(&[a, b])?;
        let g = self.gate0.same(be, &cat, Activation::Gelu)?;
        let g = self.gate2.same(be, &g, Activation::Sigmoid)?;
        let f = self.fuse0.same(be, &cat, Activation::Gelu)?;
        drop(cat);
        let f = self.fuse2.same(be, &f, Activation::None)?;
        be.gate_mix(f, &g, a, b)
    }
}

/// ConvBlock(d): `conv3(GELU(conv3(z))) + conv1(ReLU(conv1(z)))`, no identity.
#[derive(Debug)]
pub struct ConvBlock<W> {
    c0: Conv<W>,
    c2: Conv<W>,
    p0: Conv<W>,
    p2: Conv<W>,
}

impl<W> ConvBlock<W> {
    pub fn load<S: ParamSource<Param = W>>(p: &mut S, at: &Prefix, d: usize) -> LoadResult<Self> {
        let c = at.at("convs");
        let x = at.at("convs_1x");
        Ok(Self {
            c0: Conv::load(p, &c.at(0), d, d, (3, 3))?,
            c2: Conv::load(p, &c.at(2), d, d, (3, 3))?,
            p0: Conv::load(p, &x.at(0), d, d, (1, 1))?,
            p2: Conv::load(p, &x.at(2), d, d, (1, 1))?,
        })
    }
    /// As [`ConvBlock::forward`], consuming `z`: each band's result replaces
    /// its rows of `z` (no second full-size tensor).
    pub fn forward_owned<B: Backend<Weight = W>>(
        &self,
        be: &B,
        z: B::Tensor,
        bands: Bands<'_>,
    ) -> Result<B::Tensor> {
        let channels = be.shape(&z)[1];
        bands.run_in_place(be, z, 5 * channels, 2, |z, lo, hi| {
            self.whole(be, &be.slice_rows(z, lo, hi)?)
        })
    }

    /// In row bands (two 3x3 convolutions: halo 2).
    pub fn forward<B: Backend<Weight = W>>(
        &self,
        be: &B,
        z: &B::Tensor,
        bands: Bands<'_>,
    ) -> Result<B::Tensor> {
        let shape = be.shape(z);
        bands.run(be, shape, 5 * shape[1], 2, |lo, hi| {
            self.whole(be, &be.slice_rows(z, lo, hi)?)
        })
    }

    fn whole<B: Backend<Weight = W>>(&self, be: &B, z: &B::Tensor) -> Result<B::Tensor> {
        let a = self.c0.same(be, z, Activation::Gelu)?;
        let a = self.c2.same(be, &a, Activation::None)?;
        let b = self.p0.same(be, z, Activation::Relu)?;
        let b = self.p2.same(be, &b, Activation::None)?;
        be.add(a, &b)
    }
}

/// One attention layer's weights under `<at>.attn`.
pub fn load_attention<S: ParamSource>(
    p: &mut S,
    at: &Prefix,
    d: usize,
    heads: usize,
    position: bool,
) -> LoadResult<AttentionWeights<S::Param>> {
    let a = at.at("attn");
    let hd = d / heads;
    let position = if position {
        Some((
            p.param(&a.key("pe_proj.weight"), &[hd, 32])?,
            p.param(&a.key("pe_proj.bias"), &[hd])?,
        ))
    } else {
        None
    };
    Ok(AttentionWeights {
        heads,
        q: p.param(&a.key("q.weight"), &[d, d])?,
        k: p.param(&a.key("k.weight"), &[d, d])?,
        v: p.param(&a.key("v.weight"), &[d, d])?,
        v_bias: p.param(&a.key("v.bias"), &[d])?,
        proj: p.param(&a.key("proj.weight"), &[d, d])?,
        position,
    })
}

/// `z + proj(attn(LN(z)))`.
fn attention_block<B: Backend>(
    be: &B,
    w: &AttentionWeights<B::Weight>,
    z: B::Tensor,
    layout: AttentionLayout,
    cross: bool,
) -> Result<B::Tensor> {
    let x = be.layer_norm(&z, None)?;
    let delta = be.attention(&x, w, layout, cross)?;
    drop(x);
    be.add(z, &delta)
}

/// FFN block: `z + Linear(GELU(Linear(LN(z))))` (keys `ffn.0`, `ffn.2`).
#[derive(Debug)]
pub struct Ffn<W> {
    l0: Linear<W>,
    l2: Linear<W>,
}

impl<W> Ffn<W> {
    pub fn load<S: ParamSource<Param = W>>(p: &mut S, at: &Prefix, d: usize) -> LoadResult<Self> {
        let f = at.at("ffn");
        Ok(Self {
            l0: Linear::load(p, &f.at(0), d, d)?,
            l2: Linear::load(p, &f.at(2), d, d)?,
        })
    }
    pub fn forward<B: Backend<Weight = W>>(&self, be: &B, z: B::Tensor) -> Result<B::Tensor> {
        let x = be.layer_norm(&z, None)?;
        let x = self.l0.forward(be, &x, Activation::Gelu)?;
        let x = self.l2.forward(be, &x, Activation::None)?;
        be.add(z, &x)
    }
}

/// RowBlock (`BasicAttnBlock`): 1-D cross-attn, FFN, 1-D self-attn, FFN.
#[derive(Debug)]
pub struct RowBlock<W> {
    cross: AttentionWeights<W>,
    ffn_c: Ffn<W>,
    selfa: AttentionWeights<W>,
    ffn: Ffn<W>,
}

impl<W> RowBlock<W> {
    pub fn load<S: ParamSource<Param = W>>(
        p: &mut S,
        at: &Prefix,
        d: usize,
        heads: usize,
    ) -> LoadResult<Self> {
        Ok(Self {
            cross: load_attention(p, &at.at("cross_attn"), d, heads, false)?,
            ffn_c: Ffn::load(p, &at.at("ffn_c"), d)?,
            selfa: load_attention(p, &at.at("self_attn"), d, heads, false)?,
            ffn: Ffn::load(p, &at.at("ffn"), d)?,
        })
    }
    /// Row attention only mixes pixels of one row (and the other image's same
    /// row), so bands of rows need no halo.
    pub fn forward<B: Backend<Weight = W>>(
        &self,
        be: &B,
        z: B::Tensor,
        bands: Bands<'_>,
    ) -> Result<B::Tensor> {
        let channels = be.shape(&z)[1];
        bands.map_rows_in_place(be, z, 8 * channels, |_, _, rows| self.whole(be, rows))
    }

    fn whole<B: Backend<Weight = W>>(&self, be: &B, z: B::Tensor) -> Result<B::Tensor> {
        let z = attention_block(be, &self.cross, z, AttentionLayout::Row, true)?;
        let z = self.ffn_c.forward(be, z)?;
        let z = attention_block(be, &self.selfa, z, AttentionLayout::Row, false)?;
        self.ffn.forward(be, z)
    }
}

/// GridBlock (`GlobalAttnBlock`): optional 2-D cross-attn + FFN, then 2-D
/// self-attn (with the position term if `pe`) + FFN. Always 8 heads.
#[derive(Debug)]
pub struct GridBlock<W> {
    cross: Option<(AttentionWeights<W>, Ffn<W>)>,
    selfa: AttentionWeights<W>,
    ffn: Ffn<W>,
}

pub const GRID_HEADS: usize = 8;

impl<W> GridBlock<W> {
    pub fn load<S: ParamSource<Param = W>>(
        p: &mut S,
        at: &Prefix,
        d: usize,
        cross: bool,
        pe: bool,
    ) -> LoadResult<Self> {
        let selfa = load_attention(p, &at.at("self_attn"), d, GRID_HEADS, pe)?;
        let cross = if cross {
            Some((
                load_attention(p, &at.at("cross_attn"), d, GRID_HEADS, false)?,
                Ffn::load(p, &at.at("ffn_c"), d)?,
            ))
        } else {
            None
        };
        Ok(Self {
            cross,
            selfa,
            ffn: Ffn::load(p, &at.at("ffn"), d)?,
        })
    }
    pub fn forward<B: Backend<Weight = W>>(&self, be: &B, mut z: B::Tensor) -> Result<B::Tensor> {
        if let Some((attn, ffn)) = &self.cross {
            z = attention_block(be, attn, z, AttentionLayout::Grid, true)?;
            z = ffn.forward(be, z)?;
        }
        let z = attention_block(be, &self.selfa, z, AttentionLayout::Grid, false)?;
        self.ffn.forward(be, z)
    }
}
