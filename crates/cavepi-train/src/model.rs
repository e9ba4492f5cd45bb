//! The `lite` segmentation network: its layers, its parameters and its forward pass.
//!
//! `lite` is ours, sized for a Raspberry Pi 5-class CPU (about 70 M multiply-adds at 256 x 256,
//! 39,872 parameters) and built not to lose a rope a few pixels wide:
//!
//! ```text
//! input 3 x H x W
//!  stem  3x3 s2      8   H/2 ───────────────────────────────┐
//!  down2 3x3 s2     16   H/4                                 │
//!  enc2  3x3        16   H/4 ─────────────────┐              │
//!  down3 3x3 s2     32   H/8 ──┐              │              │
//!  ctx1..3 3x3 dilation 2,4,8  + (residual)   │              │
//!  proj3 1x1 16, nearest x2 ──────────────── + ─ dec2 3x3 16 │
//!  proj2 1x1  8, nearest x2 ─────────────────────────────── +
//!  head  3x3 -> 8 = 2 classes x (2 x 2) sub-pixels at H/2, pixel shuffle -> 2 logits at H x W
//! ```
//!
//! Every convolution but the head is conv (no bias) + batch norm + ReLU. The dilated context
//! block gives a receptive field of about 250 px (the whole 256 x 256 frame); the skips at 1/4
//! and 1/2 and the sub-pixel head (a learned 2 x 2 pattern per half-resolution pixel, not an
//! interpolation) keep a rope a pixel or two wide at full resolution. H and W must be
//! multiples of 8.
//!
//! The forward pass is written once against a private graph builder: candle executes it
//! ([`Lite::forward`]) and the ONNX exporter emits it (`crate::export`), so the two cannot
//! drift apart.

use std::collections::BTreeMap;

use candle_core::{DType, Device, Tensor, Var};

use crate::error::{Error, Result};

/// Batch-norm epsilon (PyTorch's default).
pub const BN_EPS: f64 = 1e-5;
/// Batch-norm running-statistics momentum (PyTorch's default).
pub const BN_MOMENTUM: f64 = 0.1;

/// One convolution of the network.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConvSpec {
    /// Parameter-name prefix.
    pub name: &'static str,
    /// Input channels.
    pub cin: usize,
    /// Output channels.
    pub cout: usize,
    /// Square kernel size.
    pub k: usize,
    /// Stride.
    pub stride: usize,
    /// Dilation.
    pub dilation: usize,
    /// Followed by batch norm and ReLU (else: a plain convolution with bias).
    pub bn_relu: bool,
}

impl ConvSpec {
    const fn cbr(name: &'static str, cin: usize, cout: usize, k: usize, stride: usize, dilation: usize) -> Self {
        Self { name, cin, cout, k, stride, dilation, bn_relu: true }
    }

    /// Zero padding on each side ("same" for stride 1).
    pub fn padding(&self) -> usize {
        self.dilation * (self.k / 2)
    }
}

/// The layers of `lite`, in execution order.
pub const LITE: [ConvSpec; 11] = [
    ConvSpec::cbr("stem", 3, 8, 3, 2, 1),
    ConvSpec::cbr("down2", 8, 16, 3, 2, 1),
    ConvSpec::cbr("enc2", 16, 16, 3, 1, 1),
    ConvSpec::cbr("down3", 16, 32, 3, 2, 1),
    ConvSpec::cbr("ctx1", 32, 32, 3, 1, 2),
    ConvSpec::cbr("ctx2", 32, 32, 3, 1, 4),
    ConvSpec::cbr("ctx3", 32, 32, 3, 1, 8),
    ConvSpec::cbr("proj3", 32, 16, 1, 1, 1),
    ConvSpec::cbr("dec2", 16, 16, 3, 1, 1),
    ConvSpec::cbr("proj2", 16, 8, 1, 1, 1),
    ConvSpec { name: "head", cin: 8, cout: 8, k: 3, stride: 1, dilation: 1, bn_relu: false },
];

/// Name of the last layer: 2 classes x (2 x 2) sub-pixel channels, class-major (channels
/// `4c .. 4c + 3` are class `c`, the pixel shuffle of the graph).
pub const HEAD: &str = "head";

/// The spatial factor the input size must be a multiple of.
pub const SIZE_MULTIPLE: usize = 8;

/// Something that can run or record the network's operations.
pub(crate) trait GraphBuilder {
    /// A value in the graph.
    type T: Clone;
    /// Convolution (+ batch norm + ReLU where the spec says so).
    fn conv(&mut self, spec: &ConvSpec, x: &Self::T) -> Result<Self::T>;
    /// Element-wise sum.
    fn add(&mut self, a: &Self::T, b: &Self::T) -> Result<Self::T>;
    /// Nearest-neighbour upsampling by 2 in H and W.
    fn up2(&mut self, x: &Self::T) -> Result<Self::T>;
    /// PyTorch's `pixel_shuffle` by 2 (ONNX `DepthToSpace`, CRD): `[N, 4C, H, W]` to
    /// `[N, C, 2H, 2W]`, output pixel `(2y + i, 2x + j)` of class `c` from channel `4c + 2i + j`.
    fn pixel_shuffle2(&mut self, x: &Self::T, hw: [usize; 2]) -> Result<Self::T>;
}

fn spec(name: &str) -> &'static ConvSpec {
    LITE.iter().find(|s| s.name == name).expect("layer names are constants of this module")
}

/// The network's dataflow, once for every builder.
/// `hw`: the input's `[H, W]`.
pub(crate) fn lite_graph<B: GraphBuilder>(b: &mut B, x: &B::T, hw: [usize; 2]) -> Result<B::T> {
    let s1 = b.conv(spec("stem"), x)?;
    let s2 = b.conv(spec("down2"), &s1)?;
    let s2 = b.conv(spec("enc2"), &s2)?;
    let s3 = b.conv(spec("down3"), &s2)?;
    let c = b.conv(spec("ctx1"), &s3)?;
    let c = b.conv(spec("ctx2"), &c)?;
    let c = b.conv(spec("ctx3"), &c)?;
    let c = b.add(&c, &s3)?;
    let p3 = b.conv(spec("proj3"), &c)?;
    let u3 = b.up2(&p3)?;
    let d2 = b.add(&u3, &s2)?;
    let d2 = b.conv(spec("dec2"), &d2)?;
    let p2 = b.conv(spec("proj2"), &d2)?;
    let u2 = b.up2(&p2)?;
    let d1 = b.add(&u2, &s1)?;
    let h = b.conv(spec(HEAD), &d1)?;
    b.pixel_shuffle2(&h, [hw[0] / 2, hw[1] / 2])
}

/// Multiply-adds of one forward pass at `[H, W]`.
pub fn lite_macs(hw: [usize; 2]) -> u64 {
    LITE.iter()
        .map(|s| {
            let f = match s.name {
                "stem" | "head" => 2,
                "down2" | "enc2" | "dec2" | "proj2" => 4,
                _ => 8,
            };
            ((hw[0] / f) * (hw[1] / f) * s.cout * s.cin * s.k * s.k) as u64
        })
        .sum()
}

/// The `lite` network's parameters (trainable) and batch-norm running statistics.
///
/// Names follow PyTorch's state-dict convention: `stem.conv.weight`, `stem.bn.weight`,
/// `stem.bn.bias`, `stem.bn.running_mean`, `stem.bn.running_var`, `head.weight`, `head.bias`.
pub struct Lite {
    /// Trainable tensors by name (sorted, so iteration order is fixed).
    pub params: BTreeMap<String, Var>,
    /// Running mean and variance of every batch norm, by name.
    pub buffers: BTreeMap<String, Tensor>,
    device: Device,
}

/// Parameter names of a layer: (conv weight, bn weight, bn bias, conv bias).
fn names(s: &ConvSpec) -> (String, String, String, String) {
    if s.bn_relu {
        (
            format!("{}.conv.weight", s.name),
            format!("{}.bn.weight", s.name),
            format!("{}.bn.bias", s.name),
            String::new(),
        )
    } else {
        (format!("{}.weight", s.name), String::new(), String::new(), format!("{}.bias", s.name))
    }
}

impl Lite {
    /// A freshly initialised network: Kaiming-normal convolutions (fan-in, ReLU gain), batch
    /// norms at identity, zero biases; drawn from `seed` only, so the same seed gives the same
    /// weights on every machine.
    pub fn new(seed: u64, device: &Device) -> Result<Self> {
        let mut rng = cavepi_core::rng::Rng::new(seed, 0x11_7e);
        let mut params = BTreeMap::new();
        let mut buffers = BTreeMap::new();
        for s in &LITE {
            let (w, g, b, bias) = names(s);
            let fan_in = (s.cin * s.k * s.k) as f64;
            let sd = (2.0 / fan_in).sqrt();
            let n = s.cout * s.cin * s.k * s.k;
            let v: Vec<f32> = (0..n).map(|_| rng.gauss(sd) as f32).collect();
            params.insert(w, Var::from_tensor(&Tensor::from_vec(v, (s.cout, s.cin, s.k, s.k), device)?)?);
            if s.bn_relu {
                params.insert(g, Var::ones(s.cout, DType::F32, device)?);
                params.insert(b, Var::zeros(s.cout, DType::F32, device)?);
                buffers.insert(format!("{}.bn.running_mean", s.name), Tensor::zeros(s.cout, DType::F32, device)?);
                buffers.insert(format!("{}.bn.running_var", s.name), Tensor::ones(s.cout, DType::F32, device)?);
            } else {
                params.insert(bias, Var::zeros(s.cout, DType::F32, device)?);
            }
        }
        Ok(Self { params, buffers, device: device.clone() })
    }

    /// The device the tensors live on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Number of trainable scalars.
    pub fn param_count(&self) -> usize {
        self.params.values().map(|v| v.elem_count()).sum()
    }

    /// Forward pass on a normalised `[N, 3, H, W]` batch, logits `[N, 2, H, W]`.
    ///
    /// `train`: batch norms use the batch's statistics and their running statistics are
    /// updated (PyTorch's `model.train()`); else the running statistics are used, folded into
    /// the convolutions exactly as the ONNX export does (`model.eval()`).
    pub fn forward(&mut self, x: &Tensor, train: bool) -> Result<Tensor> {
        let (_, c, h, w) = x.dims4()?;
        if c != 3 || h % SIZE_MULTIPLE != 0 || w % SIZE_MULTIPLE != 0 || h == 0 || w == 0 {
            return Err(Error::Config(format!(
                "lite takes [N, 3, H, W] with H and W multiples of {SIZE_MULTIPLE}, got {:?}",
                x.dims()
            )));
        }
        let mut b = CandleBuilder { net: self, train, updates: Vec::new() };
        let y = lite_graph(&mut b, x, [h, w])?;
        let updates = std::mem::take(&mut b.updates);
        for (k, v) in updates {
            self.buffers.insert(k, v);
        }
        Ok(y)
    }

    /// The convolution of layer `s` with its batch norm folded in (running statistics):
    /// `(weight [cout, cin, k, k], bias [cout])` as plain f32 vectors.
    pub fn folded(&self, s: &ConvSpec) -> Result<(Vec<f32>, Vec<f32>)> {
        let (w, g, b, bias) = names(s);
        let wv: Vec<f32> = self.param(&w)?.flatten_all()?.to_vec1()?;
        if !s.bn_relu {
            return Ok((wv, self.param(&bias)?.to_vec1()?));
        }
        let g: Vec<f32> = self.param(&g)?.to_vec1()?;
        let be: Vec<f32> = self.param(&b)?.to_vec1()?;
        let rm: Vec<f32> = self.buffer(&format!("{}.bn.running_mean", s.name))?.to_vec1()?;
        let rv: Vec<f32> = self.buffer(&format!("{}.bn.running_var", s.name))?.to_vec1()?;
        let per = s.cin * s.k * s.k;
        let mut fw = wv;
        let mut fb = vec![0f32; s.cout];
        for o in 0..s.cout {
            let scale = (g[o] as f64 / (rv[o] as f64 + BN_EPS).sqrt()) as f32;
            fw[o * per..(o + 1) * per].iter_mut().for_each(|x| *x *= scale);
            fb[o] = be[o] - rm[o] * scale;
        }
        Ok((fw, fb))
    }

    fn param(&self, name: &str) -> Result<&Tensor> {
        self.params
            .get(name)
            .map(|v| v.as_tensor())
            .ok_or_else(|| Error::Config(format!("lite has no parameter {name}")))
    }

    fn buffer(&self, name: &str) -> Result<&Tensor> {
        self.buffers.get(name).ok_or_else(|| Error::Config(format!("lite has no buffer {name}")))
    }
}

/// `x.conv2d(w, padding, stride, dilation, 1)`, working around candle 0.9.2's tiled CPU
/// convolution, which reads a contiguous NCHW input as NHWC when C == H == W (its layout test
/// compares the NCHW strides with NHWC-contiguous ones, and those coincide then): such an input
/// is handed over in NHWC memory order, which takes candle's general strided copy. Without
/// this, `lite` at 256 x 256 (32 channels on a 32 x 32 map) trained a different network from the
/// one it exports.
pub(crate) fn conv2d(x: &Tensor, w: &Tensor, padding: usize, stride: usize, dilation: usize) -> Result<Tensor> {
    let (_, c, h, wd) = x.dims4()?;
    let (_, _, kh, kw) = w.dims4()?;
    if c > 1 && c == h && h == wd && (kh, kw) != (1, 1) {
        let x = x.permute((0, 2, 3, 1))?.contiguous()?.permute((0, 3, 1, 2))?;
        return Ok(x.conv2d(w, padding, stride, dilation, 1)?);
    }
    Ok(x.conv2d(w, padding, stride, dilation, 1)?)
}

struct CandleBuilder<'a> {
    net: &'a Lite,
    train: bool,
    updates: Vec<(String, Tensor)>,
}

impl GraphBuilder for CandleBuilder<'_> {
    type T = Tensor;

    fn conv(&mut self, s: &ConvSpec, x: &Tensor) -> Result<Tensor> {
        let p = s.padding();
        if !s.bn_relu {
            let (w, _, _, bias) = names(s);
            let y = conv2d(x, self.net.param(&w)?, p, s.stride, s.dilation)?;
            return Ok(y.broadcast_add(&self.net.param(&bias)?.reshape((1, s.cout, 1, 1))?)?);
        }
        if !self.train {
            let (fw, fb) = self.net.folded(s)?;
            let dev = &self.net.device;
            let w = Tensor::from_vec(fw, (s.cout, s.cin, s.k, s.k), dev)?;
            let b = Tensor::from_vec(fb, (1, s.cout, 1, 1), dev)?;
            return Ok(conv2d(x, &w, p, s.stride, s.dilation)?.broadcast_add(&b)?.relu()?);
        }
        let (w, g, b, _) = names(s);
        let y = conv2d(x, self.net.param(&w)?, p, s.stride, s.dilation)?;
        let (n, c, h, wd) = y.dims4()?;
        let count = (n * h * wd) as f64;
        let mean = y.mean_keepdim((0, 2, 3))?;
        let centred = y.broadcast_sub(&mean)?;
        let var = centred.sqr()?.mean_keepdim((0, 2, 3))?;
        let xhat = centred.broadcast_div(&(var.clone() + BN_EPS)?.sqrt()?)?;
        let gamma = self.net.param(&g)?.reshape((1, c, 1, 1))?;
        let beta = self.net.param(&b)?.reshape((1, c, 1, 1))?;
        let out = xhat.broadcast_mul(&gamma)?.broadcast_add(&beta)?.relu()?;
        // running statistics as PyTorch keeps them: the unbiased variance, momentum 0.1
        let (rm_name, rv_name) = (format!("{}.bn.running_mean", s.name), format!("{}.bn.running_var", s.name));
        let rm = self.net.buffer(&rm_name)?;
        let rv = self.net.buffer(&rv_name)?;
        let mean = mean.detach().flatten_all()?;
        let unbiased = (var.detach().flatten_all()? * (count / (count - 1.0).max(1.0)))?;
        let rm = ((rm * (1.0 - BN_MOMENTUM))? + (mean * BN_MOMENTUM)?)?;
        let rv = ((rv * (1.0 - BN_MOMENTUM))? + (unbiased * BN_MOMENTUM)?)?;
        self.updates.push((rm_name, rm));
        self.updates.push((rv_name, rv));
        Ok(out)
    }

    fn add(&mut self, a: &Tensor, b: &Tensor) -> Result<Tensor> {
        Ok((a + b)?)
    }

    fn up2(&mut self, x: &Tensor) -> Result<Tensor> {
        // as a broadcast, so the backward pass is a plain sum (candle's nearest upsampling
        // backward is a grouped convolution, split per channel on the CPU)
        let (n, c, h, w) = x.dims4()?;
        let y = x.reshape((n, c, h, 1, w, 1))?.broadcast_as((n, c, h, 2, w, 2))?.contiguous()?;
        Ok(y.reshape((n, c, 2 * h, 2 * w))?)
    }

    fn pixel_shuffle2(&mut self, x: &Tensor, _hw: [usize; 2]) -> Result<Tensor> {
        let (n, c4, h, w) = x.dims4()?;
        let c = c4 / 4;
        let y = x.reshape((n, c, 2, 2, h, w))?.permute((0, 1, 4, 2, 5, 3))?.contiguous()?;
        Ok(y.reshape((n, c, 2 * h, 2 * w))?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn convolution_with_as_many_channels_as_rows_and_columns() {
        // regression: candle 0.9.2 computed a wrong convolution when C == H == W (NCHW read
        // as NHWC); compare with a direct sum at C = H = W = 4, dilation 2
        let dev = Device::Cpu;
        let mut g = cavepi_core::rng::Rng::new(2, 2);
        let mut r = |n: usize| -> Vec<f32> { (0..n).map(|_| g.gauss(1.0) as f32).collect() };
        let (xv, wv) = (r(2 * 4 * 4 * 4), r(3 * 4 * 3 * 3));
        let x = Tensor::from_vec(xv.clone(), (2, 4, 4, 4), &dev).unwrap();
        let w = Tensor::from_vec(wv.clone(), (3, 4, 3, 3), &dev).unwrap();
        let y: Vec<f32> = conv2d(&x, &w, 2, 1, 2).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        let mut want = Vec::new();
        for n in 0..2 {
            for o in 0..3 {
                for yy in 0..4i64 {
                    for xx in 0..4i64 {
                        let mut acc = 0f64;
                        for c in 0..4 {
                            for ky in 0..3i64 {
                                for kx in 0..3i64 {
                                    let (iy, ix) = (yy + 2 * ky - 2, xx + 2 * kx - 2);
                                    if (0..4).contains(&iy) && (0..4).contains(&ix) {
                                        let xi = ((n * 4 + c) * 4 + iy as usize) * 4 + ix as usize;
                                        let wi = ((o * 4 + c) * 3 + ky as usize) * 3 + kx as usize;
                                        acc += xv[xi] as f64 * wv[wi] as f64;
                                    }
                                }
                            }
                        }
                        want.push(acc as f32);
                    }
                }
            }
        }
        let d = y.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
        assert!(d < 1e-4, "conv2d at C == H == W: max abs {d}");
    }

    #[test]
    fn shapes_and_size_checks() {
        let dev = Device::Cpu;
        let mut net = Lite::new(1, &dev).unwrap();
        let x = Tensor::zeros((2, 3, 16, 24), DType::F32, &dev).unwrap();
        let y = net.forward(&x, false).unwrap();
        assert_eq!(y.dims(), &[2, 2, 16, 24]);
        let bad = Tensor::zeros((1, 3, 12, 16), DType::F32, &dev).unwrap();
        assert!(net.forward(&bad, false).is_err());
        assert_eq!(net.param_count(), net.params.values().map(|v| v.elem_count()).sum::<usize>());
        assert!(lite_macs([256, 256]) > 50_000_000 && lite_macs([256, 256]) < 120_000_000);
    }

    #[test]
    fn folded_eval_matches_batch_norm_with_running_stats() {
        // set non-trivial running statistics and affine parameters, then compare the folded
        // convolution with conv -> (x - mean) / sqrt(var + eps) * gamma + beta -> relu
        let dev = Device::Cpu;
        let mut net = Lite::new(3, &dev).unwrap();
        let s = LITE[0];
        let mut g = cavepi_core::rng::Rng::new(9, 9);
        let mut rnd = |n: usize, lo: f64, hi: f64| -> Tensor {
            let v: Vec<f32> = (0..n).map(|_| (lo + (hi - lo) * g.uniform()) as f32).collect();
            Tensor::from_vec(v, n, &dev).unwrap()
        };
        net.buffers.insert("stem.bn.running_mean".into(), rnd(8, -1.0, 1.0));
        net.buffers.insert("stem.bn.running_var".into(), rnd(8, 0.2, 3.0));
        net.params["stem.bn.weight"].set(&rnd(8, 0.5, 1.5)).unwrap();
        net.params["stem.bn.bias"].set(&rnd(8, -0.5, 0.5)).unwrap();
        let x = rnd(3 * 8 * 8, -2.0, 2.0).reshape((1, 3, 8, 8)).unwrap();
        let (fw, fb) = net.folded(&s).unwrap();
        let folded = x
            .conv2d(&Tensor::from_vec(fw, (8, 3, 3, 3), &dev).unwrap(), 1, 2, 1, 1)
            .unwrap()
            .broadcast_add(&Tensor::from_vec(fb, (1, 8, 1, 1), &dev).unwrap())
            .unwrap();
        let conv = x.conv2d(net.params["stem.conv.weight"].as_tensor(), 1, 2, 1, 1).unwrap();
        let r = |n: &str| net.buffers[n].reshape((1, 8, 1, 1)).unwrap();
        let p = |n: &str| net.params[n].as_tensor().reshape((1, 8, 1, 1)).unwrap();
        let reference = conv
            .broadcast_sub(&r("stem.bn.running_mean"))
            .unwrap()
            .broadcast_div(&(r("stem.bn.running_var") + BN_EPS).unwrap().sqrt().unwrap())
            .unwrap()
            .broadcast_mul(&p("stem.bn.weight"))
            .unwrap()
            .broadcast_add(&p("stem.bn.bias"))
            .unwrap();
        let d = (folded - reference).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(d < 1e-5, "folded vs reference: {d}");
    }

    #[test]
    fn train_mode_updates_running_stats_like_pytorch() {
        // one batch: running_mean = 0.9 * 0 + 0.1 * batch mean; running_var = 0.9 + 0.1 * unbiased var
        let dev = Device::Cpu;
        let mut net = Lite::new(5, &dev).unwrap();
        let v: Vec<f32> = (0..2 * 3 * 16 * 16).map(|i| ((i * 37 % 101) as f32) / 50.0 - 1.0).collect();
        let x = Tensor::from_vec(v, (2, 3, 16, 16), &dev).unwrap();
        let conv = x.conv2d(net.params["stem.conv.weight"].as_tensor(), 1, 2, 1, 1).unwrap();
        let y: Vec<Vec<f32>> = conv.transpose(0, 1).unwrap().flatten_from(1).unwrap().to_vec2().unwrap();
        net.forward(&x, true).unwrap();
        let rm: Vec<f32> = net.buffers["stem.bn.running_mean"].to_vec1().unwrap();
        let rv: Vec<f32> = net.buffers["stem.bn.running_var"].to_vec1().unwrap();
        for c in 0..8 {
            let n = y[c].len() as f64;
            let m = y[c].iter().map(|&a| a as f64).sum::<f64>() / n;
            let var = y[c].iter().map(|&a| (a as f64 - m).powi(2)).sum::<f64>() / (n - 1.0);
            assert!((rm[c] as f64 - 0.1 * m).abs() < 1e-5, "mean {c}");
            assert!((rv[c] as f64 - (0.9 + 0.1 * var)).abs() < 1e-4, "var {c}");
        }
    }
}
