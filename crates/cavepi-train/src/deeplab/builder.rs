//! The dataflow written once against a builder ([`DlBuilder`]), and the builder candle executes:
//! batch norms in training or folded, depthwise convolutions as shifted sums, bilinear
//! upsampling as interpolation-matrix products, dropout.

use candle_core::Tensor;

use super::weights::bn_names;
use super::{Act, DeepLab, DlConv, Layout, DROPOUT, SIZE_MULTIPLE};
use crate::error::{Error, Result};
use crate::model::conv2d;

/// Something that can run or record the network's operations.
pub(crate) trait DlBuilder {
    /// A value in the graph.
    type T: Clone;
    /// Convolution + batch norm (or bias) + activation.
    fn conv(&mut self, c: &DlConv, x: &Self::T) -> Result<Self::T>;
    /// Element-wise sum of equal shapes.
    fn add(&mut self, a: &Self::T, b: &Self::T) -> Result<Self::T>;
    /// `x [N, C, H, W]` times `s [N, C, 1, 1]`, broadcast.
    fn scale(&mut self, x: &Self::T, s: &Self::T) -> Result<Self::T>;
    /// Mean over H and W, keeping them: `[N, C, 1, 1]`.
    fn global_avg_pool(&mut self, x: &Self::T) -> Result<Self::T>;
    /// `[N, C, 1, 1]` repeated to `[N, C, H, W]` (the bilinear resize of a 1 x 1 map).
    fn broadcast_hw(&mut self, x: &Self::T, c: usize, hw: [usize; 2]) -> Result<Self::T>;
    /// Concatenation along the channels.
    fn concat(&mut self, xs: &[Self::T]) -> Result<Self::T>;
    /// Dropout (training only).
    fn dropout(&mut self, x: &Self::T) -> Result<Self::T>;
    /// Bilinear resize (align_corners=False) of `[N, C, from]` to `[N, C, to]`.
    fn resize_bilinear(&mut self, x: &Self::T, c: usize, from: [usize; 2], to: [usize; 2]) -> Result<Self::T>;
}

/// The network's dataflow, once for every builder; `hw`: the input's `[H, W]`, multiples of 16.
pub(crate) fn deeplab_graph<B: DlBuilder>(b: &mut B, l: &Layout, x: &B::T, hw: [usize; 2]) -> Result<B::T> {
    let mut y = b.conv(&l.stem, x)?;
    for blk in &l.blocks {
        let mut z = match &blk.expand {
            Some(e) => b.conv(e, &y)?,
            None => y.clone(),
        };
        z = b.conv(&blk.dw, &z)?;
        if let Some((f1, f2)) = &blk.se {
            let s = b.global_avg_pool(&z)?;
            let s = b.conv(f1, &s)?;
            let s = b.conv(f2, &s)?;
            z = b.scale(&z, &s)?;
        }
        z = b.conv(&blk.project, &z)?;
        y = if blk.residual { b.add(&z, &y)? } else { z };
    }
    let f = b.conv(&l.last, &y)?;
    let fhw = [hw[0] / SIZE_MULTIPLE, hw[1] / SIZE_MULTIPLE];
    let mut branches = Vec::new();
    for c in &l.aspp {
        branches.push(b.conv(c, &f)?);
    }
    let p = b.global_avg_pool(&f)?;
    let p = b.conv(&l.pool, &p)?;
    branches.push(b.broadcast_hw(&p, l.pool.cout, fhw)?);
    let cat = b.concat(&branches)?;
    let y = b.conv(&l.project, &cat)?;
    let y = b.dropout(&y)?;
    let y = b.conv(&l.head, &y)?;
    let y = b.conv(&l.cls, &y)?;
    b.resize_bilinear(&y, l.cls.cout, fhw, hw)
}

/// The `[out, inp]` matrix of PyTorch's bilinear interpolation along one axis
/// (`align_corners=False`, output size given: `src = max((o + 0.5) inp / out - 0.5, 0)`).
pub fn interp_matrix(out: usize, inp: usize) -> Vec<f32> {
    let mut m = vec![0f32; out * inp];
    let scale = inp as f64 / out as f64;
    for o in 0..out {
        let src = ((o as f64 + 0.5) * scale - 0.5).max(0.0);
        let i0 = (src.floor() as usize).min(inp - 1);
        let i1 = (i0 + 1).min(inp - 1);
        let l = src - i0 as f64;
        m[o * inp + i0] += (1.0 - l) as f32;
        m[o * inp + i1] += l as f32;
    }
    m
}

/// Depthwise convolution `x [N, C, H, W]` with `w [C, 1, k, k]`, as a sum over the k x k taps
/// of shifted inputs scaled per channel (strided taps read from the input's stride phases).
pub(crate) fn depthwise(x: &Tensor, w: &Tensor, pad: usize, stride: usize, dil: usize) -> Result<Tensor> {
    let (n, c, h, wd) = x.dims4()?;
    let k = w.dim(2)?;
    let span = dil * (k - 1);
    if h + 2 * pad < span + 1 || wd + 2 * pad < span + 1 {
        return Err(Error::Config(format!("depthwise {k}x{k} dilation {dil}: input {h}x{wd} too small")));
    }
    let (ho, wo) = ((h + 2 * pad - span - 1) / stride + 1, (wd + 2 * pad - span - 1) / stride + 1);
    // padded size: a multiple of the stride, large enough for every tap's phase
    let hq = (h + 2 * pad).div_ceil(stride).max(span / stride + ho);
    let wq = (wd + 2 * pad).div_ceil(stride).max(span / stride + wo);
    let xp = x.pad_with_zeros(2, pad, stride * hq - h - pad)?.pad_with_zeros(3, pad, stride * wq - wd - pad)?;
    let phases: Vec<Vec<Tensor>> = if stride == 1 {
        vec![vec![xp]]
    } else {
        let r = xp.reshape((n, c, hq, stride, wq, stride))?;
        (0..stride)
            .map(|py| {
                (0..stride)
                    .map(|px| Ok(r.narrow(3, py, 1)?.narrow(5, px, 1)?.reshape((n, c, hq, wq))?))
                    .collect::<Result<Vec<_>>>()
            })
            .collect::<Result<Vec<_>>>()?
    };
    let wt = w.reshape((c, k * k))?;
    let mut acc: Option<Tensor> = None;
    for ky in 0..k {
        for kx in 0..k {
            let (oy, ox) = (ky * dil, kx * dil);
            let ph = &phases[oy % stride][ox % stride];
            let tap = ph.narrow(2, oy / stride, ho)?.narrow(3, ox / stride, wo)?;
            let wk = wt.narrow(1, ky * k + kx, 1)?.reshape((1, c, 1, 1))?;
            let t = tap.broadcast_mul(&wk)?;
            acc = Some(match acc {
                None => t,
                Some(a) => (a + t)?,
            });
        }
    }
    acc.ok_or_else(|| Error::Config("depthwise: empty kernel".into()))
}

fn activate(y: Tensor, act: Act) -> Result<Tensor> {
    Ok(match act {
        Act::None => y,
        Act::Relu => y.relu()?,
        Act::Hardswish => (&y * ((&y + 3.0)?.clamp(0f32, 6f32)? / 6.0)?)?,
        Act::Hardsigmoid => ((y + 3.0)?.clamp(0f32, 6f32)? / 6.0)?,
    })
}

fn conv_any(c: &DlConv, x: &Tensor, w: &Tensor) -> Result<Tensor> {
    let (_, _, h, wd) = x.dims4()?;
    if c.groups == 1 && c.stride == 1 && c.k > 1 && c.padding() == c.dilation * (c.k / 2) && c.dilation >= h.max(wd) {
        // every tap but the centre falls in the zero padding (the ASPP's dilation 24 and 36 on
        // a 16 x 16 map): the same convolution, and the same gradients, as a 1x1 of the centre
        let m = c.k / 2;
        return conv2d(x, &w.narrow(2, m, 1)?.narrow(3, m, 1)?.contiguous()?, 0, 1, 1);
    }
    if c.groups == 1 {
        conv2d(x, w, c.padding(), c.stride, c.dilation)
    } else if c.groups == c.cin && c.cin == c.cout {
        depthwise(x, w, c.padding(), c.stride, c.dilation)
    } else {
        Err(Error::Config(format!("{}: groups {} other than 1 or depthwise", c.conv, c.groups)))
    }
}

pub(super) struct CandleBuilder<'a> {
    pub(super) net: &'a DeepLab,
    pub(super) train: bool,
    /// Batch-norm calibration: momentum 1, no dropout.
    pub(super) calibrate: bool,
    pub(super) updates: Vec<(String, Tensor)>,
}

impl DlBuilder for CandleBuilder<'_> {
    type T = Tensor;

    fn conv(&mut self, c: &DlConv, x: &Tensor) -> Result<Tensor> {
        let dev = &self.net.device;
        let Some(bn) = &c.bn else {
            let y = conv_any(c, x, self.net.param(&format!("{}.weight", c.conv))?)?;
            let b = self.net.param(&format!("{}.bias", c.conv))?.reshape((1, c.cout, 1, 1))?;
            return activate(y.broadcast_add(&b)?, c.act);
        };
        if !self.train {
            let (fw, fb) = self.net.folded(c)?;
            let w = Tensor::from_vec(fw, &c.weight_shape(), dev)?;
            let b = Tensor::from_vec(fb, (1, c.cout, 1, 1), dev)?;
            return activate(conv_any(c, x, &w)?.broadcast_add(&b)?, c.act);
        }
        let y = conv_any(c, x, self.net.param(&format!("{}.weight", c.conv))?)?;
        let [g, b, rm_name, rv_name] = bn_names(bn);
        let (n, ch, h, wd) = y.dims4()?;
        let count = (n * h * wd) as f64;
        let mean = y.mean_keepdim((0, 2, 3))?;
        let centred = y.broadcast_sub(&mean)?;
        let var = centred.sqr()?.mean_keepdim((0, 2, 3))?;
        let xhat = centred.broadcast_div(&(var.clone() + c.bn_eps)?.sqrt()?)?;
        let gamma = self.net.param(&g)?.reshape((1, ch, 1, 1))?;
        let beta = self.net.param(&b)?.reshape((1, ch, 1, 1))?;
        let out = activate(xhat.broadcast_mul(&gamma)?.broadcast_add(&beta)?, c.act)?;
        // running statistics as PyTorch keeps them: the unbiased variance, the layer's momentum
        let rm = self.net.buffer(&rm_name)?;
        let rv = self.net.buffer(&rv_name)?;
        let mean = mean.detach().flatten_all()?;
        let unbiased = (var.detach().flatten_all()? * (count / (count - 1.0).max(1.0)))?;
        let m = if self.calibrate { 1.0 } else { c.bn_momentum };
        let rm = ((rm * (1.0 - m))? + (mean * m)?)?;
        let rv = ((rv * (1.0 - m))? + (unbiased * m)?)?;
        self.updates.push((rm_name, rm));
        self.updates.push((rv_name, rv));
        Ok(out)
    }

    fn add(&mut self, a: &Tensor, b: &Tensor) -> Result<Tensor> {
        Ok((a + b)?)
    }

    fn scale(&mut self, x: &Tensor, s: &Tensor) -> Result<Tensor> {
        Ok(x.broadcast_mul(s)?)
    }

    fn global_avg_pool(&mut self, x: &Tensor) -> Result<Tensor> {
        Ok(x.mean_keepdim((2, 3))?)
    }

    fn broadcast_hw(&mut self, x: &Tensor, _c: usize, hw: [usize; 2]) -> Result<Tensor> {
        let (n, c, _, _) = x.dims4()?;
        Ok(x.broadcast_as((n, c, hw[0], hw[1]))?.contiguous()?)
    }

    fn concat(&mut self, xs: &[Tensor]) -> Result<Tensor> {
        Ok(Tensor::cat(xs, 1)?)
    }

    fn dropout(&mut self, x: &Tensor) -> Result<Tensor> {
        if !self.train || self.calibrate {
            return Ok(x.clone());
        }
        let mut g = cavepi_core::rng::Rng::new(self.net.seed ^ 0xd0_0d, self.net.train_forwards);
        let keep = 1.0 - DROPOUT;
        let m: Vec<f32> =
            (0..x.elem_count()).map(|_| if g.uniform() < keep { (1.0 / keep) as f32 } else { 0.0 }).collect();
        Ok((x * Tensor::from_vec(m, x.dims(), x.device())?)?)
    }

    fn resize_bilinear(&mut self, x: &Tensor, _c: usize, from: [usize; 2], to: [usize; 2]) -> Result<Tensor> {
        let (n, c, h, w) = x.dims4()?;
        if [h, w] != from {
            return Err(Error::Config(format!("resize: input {h}x{w}, expected {from:?}")));
        }
        let dev = x.device();
        // rows of Rx^T: [w, W]; Ry^T: [h, H]
        let rx = Tensor::from_vec(interp_matrix(to[1], w), (to[1], w), dev)?.t()?.contiguous()?;
        let ry = Tensor::from_vec(interp_matrix(to[0], h), (to[0], h), dev)?.t()?.contiguous()?;
        let y = x.reshape((n * c * h, w))?.matmul(&rx)?; // [N C h, W]
        let y = y.reshape((n * c, h, to[1]))?.transpose(1, 2)?.contiguous()?.reshape((n * c * to[1], h))?;
        let y = y.matmul(&ry)?; // [N C W, H]
        Ok(y.reshape((n, c, to[1], to[0]))?.transpose(2, 3)?.contiguous()?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::deeplab::layout::cba;
    use candle_core::{Device, Var};

    #[test]
    fn dilation_beyond_the_map_is_its_centre_tap() {
        let dev = Device::Cpu;
        let mut g = cavepi_core::rng::Rng::new(6, 6);
        let mut r = |n: usize| -> Vec<f32> { (0..n).map(|_| g.gauss(1.0) as f32).collect() };
        let x = Var::from_vec(r(2 * 5 * 6 * 4), (2, 5, 6, 4), &dev).unwrap();
        let w = Var::from_vec(r(3 * 5 * 9), (3, 5, 3, 3), &dev).unwrap();
        let c = cba("t".into(), None, 5, 3, 3, 1, 6, 1, Act::None, true);
        let fast = conv_any(&c, x.as_tensor(), w.as_tensor()).unwrap();
        let full = x.as_tensor().conv2d(w.as_tensor(), 6, 1, 6, 1).unwrap();
        let d = (&fast - &full).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(d < 1e-5, "forward {d}");
        let (gf, gr) = (
            fast.sqr().unwrap().sum_all().unwrap().backward().unwrap(),
            full.sqr().unwrap().sum_all().unwrap().backward().unwrap(),
        );
        for v in [&x, &w] {
            let d = (gf.get(v.as_tensor()).unwrap() - gr.get(v.as_tensor()).unwrap())
                .unwrap()
                .abs()
                .unwrap()
                .max_all()
                .unwrap();
            assert!(d.to_scalar::<f32>().unwrap() < 1e-4, "gradient");
        }
    }

    #[test]
    fn depthwise_matches_grouped_convolution() {
        let dev = Device::Cpu;
        let mut g = cavepi_core::rng::Rng::new(4, 4);
        let mut r = |n: usize| -> Vec<f32> { (0..n).map(|_| g.gauss(1.0) as f32).collect() };
        for (k, s, d, h, w) in [(3, 1, 1, 9, 7), (3, 2, 1, 8, 8), (5, 2, 1, 9, 12), (5, 1, 2, 8, 8), (3, 2, 1, 7, 5)] {
            let c = 3;
            let x = Tensor::from_vec(r(2 * c * h * w), (2, c, h, w), &dev).unwrap();
            let wt = Tensor::from_vec(r(c * k * k), (c, 1, k, k), &dev).unwrap();
            let p = (k - 1) / 2 * d;
            let want = x.conv2d(&wt, p, s, d, c).unwrap();
            let got = depthwise(&x, &wt, p, s, d).unwrap();
            assert_eq!(got.dims(), want.dims(), "k {k} s {s} d {d}");
            let diff = (got - want).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
            assert!(diff < 1e-5, "k {k} s {s} d {d}: {diff}");
        }
    }

    #[test]
    fn interpolation_matrix_rows_sum_to_one_and_match_pytorch_at_the_edges() {
        let m = interp_matrix(32, 2);
        for o in 0..32 {
            assert!((m[o * 2] + m[o * 2 + 1] - 1.0).abs() < 1e-6);
        }
        // output 0..7 clamp to input 0 (src < 0); output 8: src = 8.5/16 - 0.5 = 0.03125
        assert_eq!(m[0], 1.0);
        assert!((m[8 * 2 + 1] - 0.03125).abs() < 1e-7);
        assert_eq!(m[31 * 2 + 1], 1.0);
    }
}
