//! `deeplabv3-mnv3l`: torchvision's `deeplabv3_mobilenet_v3_large(num_classes=2, aux_loss=False)`
//! (the paper's network), with torchvision's layer structure and state-dict names, so its
//! weights can be imported from torchvision and exported back.
//!
//! ```text
//! input 3 x H x W (normalised)
//!  backbone = mobilenet_v3_large(dilated=True).features, output stride 16:
//!   backbone.0        3x3 s2 conv + BN + hardswish                          H/2
//!   backbone.1 .. 15  inverted residuals: [expand 1x1] -> depthwise kxk -> [SE] -> project 1x1
//!                     (+ input when stride 1 and cin == cout); strides 2 at 2, 4, 7 (H/16);
//!                     the last stage (13 .. 15) is dilated 2 at stride 1 instead of strided
//!   backbone.16       1x1 conv + BN + hardswish, 6 x 160 = 960 channels     H/16
//!  classifier = DeepLabHead:
//!   classifier.0 ASPP: 1x1 | 3x3 dilation 12 | 24 | 36 | global average pool + 1x1, broadcast
//!                concat -> 1x1 project + BN + ReLU -> Dropout(0.5) (training only)
//!   classifier.1/.2 3x3 conv + BN + ReLU; classifier.4 1x1 conv (bias) -> 2 classes
//!  bilinear upsampling x16 to H x W (align_corners=False)
//! ```
//!
//! Squeeze-excitation (`fc1`, `fc2`: 1x1 convolutions with bias) scales the depthwise output by
//! `hardsigmoid(fc2(relu(fc1(avgpool(x)))))`. Channels are `_make_divisible(c * width_mult, 8)`
//! as in torchvision; [`DeepLabConfig`] sets the width and the ASPP channels (torchvision's
//! network: 1.0 and 256, 11,020,594 parameters). The backbone's batch norms use torchvision's
//! `eps = 0.001, momentum = 0.01`, the head's PyTorch's defaults (`1e-5`, `0.1`). H and W must
//! be multiples of 16.
//!
//! As for `lite`, the dataflow is written once (`deeplab_graph`) against a builder that
//! candle executes ([`DeepLab::forward`]) and the ONNX exporter records (`crate::export`).
//! Depthwise convolutions are computed as a sum of shifted, per-channel scaled copies (candle's
//! grouped convolution runs one convolution per channel on the CPU); bilinear upsampling is two
//! products with interpolation matrices (exact, differentiable; ONNX `Resize` linear
//! `half_pixel`).
//!
//! Weights: [`DeepLab::from_onnx`] (a torchvision export with folded batch norms, e.g. the
//! fixtures), [`DeepLab::from_safetensors`] / [`DeepLab::save_safetensors`] (torchvision state-dict
//! names, unfolded).

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use candle_core::{DType, Device, Tensor, Var};
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::model::conv2d;

/// The architecture's name (checkpoints, `--arch`, the exported `cavepi.arch`).
pub const ARCH: &str = "deeplabv3-mnv3l";
/// The spatial factor the input size must be a multiple of (the output stride).
pub const SIZE_MULTIPLE: usize = 16;
/// Dropout probability after the ASPP projection (torchvision's).
pub const DROPOUT: f64 = 0.5;
/// ASPP dilation rates (torchvision's).
pub const ATROUS_RATES: [usize; 3] = [12, 24, 36];

/// Width and head size of the network.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DeepLabConfig {
    /// MobileNetV3 `width_mult` (torchvision's default 1.0).
    pub width_mult: f64,
    /// Channels of the ASPP branches, its projection and the 3x3 head conv (torchvision: 256).
    pub aspp_channels: usize,
}

impl Default for DeepLabConfig {
    /// torchvision's `deeplabv3_mobilenet_v3_large`: width 1.0, ASPP 256.
    fn default() -> Self {
        Self { width_mult: 1.0, aspp_channels: 256 }
    }
}

/// torchvision's `_make_divisible(v, 8)`: the nearest multiple of 8, at least 8, not below 90 % of `v`.
pub fn make_divisible(v: f64) -> usize {
    let d = 8usize;
    let nv = (((v + d as f64 / 2.0) as usize) / d * d).max(d);
    if (nv as f64) < 0.9 * v {
        nv + d
    } else {
        nv
    }
}

/// Activation after a convolution.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Act {
    /// None.
    None,
    /// ReLU.
    Relu,
    /// Hardswish, `x * relu6(x + 3) / 6`.
    Hardswish,
    /// Hardsigmoid, `relu6(x + 3) / 6` (the squeeze-excitation's scale).
    Hardsigmoid,
}

/// One convolution of the network, with its batch norm (if any) and activation.
#[derive(Debug, Clone, PartialEq)]
pub struct DlConv {
    /// State-dict prefix of the convolution (`backbone.0.0`): `<conv>.weight` `[cout, cin / groups, k, k]`,
    /// and `<conv>.bias` `[cout]` when there is no batch norm.
    pub conv: String,
    /// State-dict prefix of the batch norm (`backbone.0.1`), if any.
    pub bn: Option<String>,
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
    /// Groups (`cin` for a depthwise convolution).
    pub groups: usize,
    /// Activation after the batch norm (or the bias).
    pub act: Act,
    /// Batch-norm epsilon.
    pub bn_eps: f64,
    /// Batch-norm running-statistics momentum.
    pub bn_momentum: f64,
}

impl DlConv {
    /// Zero padding on each side (torchvision's `(k - 1) / 2 * dilation`).
    pub fn padding(&self) -> usize {
        (self.k - 1) / 2 * self.dilation
    }

    /// Shape of the weight, `[cout, cin / groups, k, k]`.
    pub fn weight_shape(&self) -> [usize; 4] {
        [self.cout, self.cin / self.groups, self.k, self.k]
    }

    /// Number of trainable scalars (weight, and bias or batch-norm affine).
    pub fn param_count(&self) -> usize {
        self.weight_shape().iter().product::<usize>() + if self.bn.is_some() { 2 * self.cout } else { self.cout }
    }
}

/// One inverted residual block.
#[derive(Debug, Clone, PartialEq)]
pub struct Block {
    /// The 1x1 expansion (absent when the expanded width equals the input's).
    pub expand: Option<DlConv>,
    /// The depthwise kxk convolution.
    pub dw: DlConv,
    /// Squeeze-excitation `(fc1, fc2)`.
    pub se: Option<(DlConv, DlConv)>,
    /// The 1x1 projection (no activation).
    pub project: DlConv,
    /// Adds the block's input to its output.
    pub residual: bool,
}

/// Every layer of the network.
#[derive(Debug, Clone, PartialEq)]
pub struct Layout {
    /// `backbone.0`.
    pub stem: DlConv,
    /// `backbone.1` .. `backbone.15`.
    pub blocks: Vec<Block>,
    /// `backbone.16`.
    pub last: DlConv,
    /// ASPP branches `classifier.0.convs.0` .. `.3` (1x1 and the three dilated 3x3).
    pub aspp: Vec<DlConv>,
    /// ASPP pooling branch's 1x1 (`classifier.0.convs.4`).
    pub pool: DlConv,
    /// ASPP projection (`classifier.0.project`).
    pub project: DlConv,
    /// `classifier.1` / `classifier.2`: 3x3 conv + BN + ReLU.
    pub head: DlConv,
    /// `classifier.4`: 1x1 to the classes, with bias.
    pub cls: DlConv,
}

const BB_EPS: f64 = 1e-3;
const BB_MOMENTUM: f64 = 0.01;
const HEAD_EPS: f64 = 1e-5;
const HEAD_MOMENTUM: f64 = 0.1;

/// torchvision's `mobilenet_v3_large` table: (input, kernel, expanded, output, SE, hardswish, stride).
const MNV3L: [(usize, usize, usize, usize, bool, bool, usize); 15] = [
    (16, 3, 16, 16, false, false, 1),
    (16, 3, 64, 24, false, false, 2),
    (24, 3, 72, 24, false, false, 1),
    (24, 5, 72, 40, true, false, 2),
    (40, 5, 120, 40, true, false, 1),
    (40, 5, 120, 40, true, false, 1),
    (40, 3, 240, 80, false, true, 2),
    (80, 3, 200, 80, false, true, 1),
    (80, 3, 184, 80, false, true, 1),
    (80, 3, 184, 80, false, true, 1),
    (80, 3, 480, 112, true, true, 1),
    (112, 3, 672, 112, true, true, 1),
    (112, 5, 672, 160, true, true, 2),
    (160, 5, 960, 160, true, true, 1),
    (160, 5, 960, 160, true, true, 1),
];
/// The first block of the dilated last stage (`dilated=True`: dilation 2, stride 1).
const DILATED_FROM: usize = 12;

#[allow(clippy::too_many_arguments)]
fn cba(
    conv: String,
    bn: Option<String>,
    cin: usize,
    cout: usize,
    k: usize,
    stride: usize,
    dil: usize,
    groups: usize,
    act: Act,
    head: bool,
) -> DlConv {
    let (bn_eps, bn_momentum) = if head { (HEAD_EPS, HEAD_MOMENTUM) } else { (BB_EPS, BB_MOMENTUM) };
    DlConv { conv, bn, cin, cout, k, stride, dilation: dil, groups, act, bn_eps, bn_momentum }
}

impl Layout {
    /// The layers for `cfg`, with torchvision's names.
    pub fn new(cfg: &DeepLabConfig) -> Result<Self> {
        if !(cfg.width_mult > 0.0 && cfg.width_mult <= 4.0) || cfg.aspp_channels == 0 || cfg.aspp_channels > 4096 {
            return Err(Error::Config(format!(
                "deeplabv3-mnv3l: width_mult {} (expected (0, 4]) and aspp_channels {} (1 to 4096)",
                cfg.width_mult, cfg.aspp_channels
            )));
        }
        let adj = |c: usize| make_divisible(c as f64 * cfg.width_mult);
        let n = |s: String| (s.clone() + ".0", Some(s + ".1"));
        let (c0, b0) = n("backbone.0".into());
        let stem = cba(c0, b0, 3, adj(16), 3, 2, 1, 1, Act::Hardswish, false);
        let mut blocks = Vec::new();
        for (i, &(cin, k, exp, cout, se, hs, stride)) in MNV3L.iter().enumerate() {
            let (cin, exp, cout) = (adj(cin), adj(exp), adj(cout));
            let act = if hs { Act::Hardswish } else { Act::Relu };
            let dil = if i >= DILATED_FROM { 2 } else { 1 };
            let stride = if dil > 1 { 1 } else { stride };
            let p = format!("backbone.{}.block", i + 1);
            let mut j = 0;
            let mut next = || {
                j += 1;
                format!("{p}.{}", j - 1)
            };
            let expand = (exp != cin).then(|| {
                let (c, b) = n(next());
                cba(c, b, cin, exp, 1, 1, 1, 1, act, false)
            });
            let (c, b) = n(next());
            let dw = cba(c, b, exp, exp, k, stride, dil, exp, act, false);
            let se = se.then(|| {
                let s = next();
                let sq = make_divisible((exp / 4) as f64);
                (
                    cba(format!("{s}.fc1"), None, exp, sq, 1, 1, 1, 1, Act::Relu, false),
                    cba(format!("{s}.fc2"), None, sq, exp, 1, 1, 1, 1, Act::Hardsigmoid, false),
                )
            });
            let (c, b) = n(next());
            let project = cba(c, b, exp, cout, 1, 1, 1, 1, Act::None, false);
            blocks.push(Block { expand, dw, se, project, residual: stride == 1 && cin == cout });
        }
        let cl = blocks.last().map(|b| b.project.cout).unwrap_or(16);
        let (c, b) = n("backbone.16".into());
        let last = cba(c, b, cl, 6 * cl, 1, 1, 1, 1, Act::Hardswish, false);
        let (f, a) = (last.cout, cfg.aspp_channels);
        let hd = |s: &str| (format!("{s}.0"), Some(format!("{s}.1")));
        let mut aspp = Vec::new();
        let (c, b) = hd("classifier.0.convs.0");
        aspp.push(cba(c, b, f, a, 1, 1, 1, 1, Act::Relu, true));
        for (r, rate) in ATROUS_RATES.iter().enumerate() {
            let (c, b) = hd(&format!("classifier.0.convs.{}", r + 1));
            aspp.push(cba(c, b, f, a, 3, 1, *rate, 1, Act::Relu, true));
        }
        let pool = cba(
            "classifier.0.convs.4.1".into(),
            Some("classifier.0.convs.4.2".into()),
            f,
            a,
            1,
            1,
            1,
            1,
            Act::Relu,
            true,
        );
        let (c, b) = hd("classifier.0.project");
        let project = cba(c, b, 5 * a, a, 1, 1, 1, 1, Act::Relu, true);
        let head = cba("classifier.1".into(), Some("classifier.2".into()), a, a, 3, 1, 1, 1, Act::Relu, true);
        let cls = cba("classifier.4".into(), None, a, 2, 1, 1, 1, 1, Act::None, true);
        Ok(Self { stem, blocks, last, aspp, pool, project, head, cls })
    }

    /// Every convolution in execution order (the order of the `Conv` nodes of torchvision's ONNX export).
    pub fn convs(&self) -> Vec<&DlConv> {
        let mut v = vec![&self.stem];
        for b in &self.blocks {
            v.extend(b.expand.iter());
            v.push(&b.dw);
            if let Some((f1, f2)) = &b.se {
                v.push(f1);
                v.push(f2);
            }
            v.push(&b.project);
        }
        v.push(&self.last);
        v.extend(self.aspp.iter());
        v.extend([&self.pool, &self.project, &self.head, &self.cls]);
        v
    }

    /// Multiply-adds of one forward pass at `[H, W]` (convolutions only).
    pub fn macs(&self, hw: [usize; 2]) -> u64 {
        let mut f = 1usize;
        let mut sum = 0u64;
        for c in self.convs() {
            let pooled = c.conv.contains(".fc") || c.conv == self.pool.conv;
            if c.stride == 2 {
                f *= 2;
            }
            let px = if pooled { 1 } else { (hw[0] / f) * (hw[1] / f) };
            sum += (px * c.weight_shape().iter().product::<usize>()) as u64;
        }
        sum
    }
}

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

/// `deeplabv3-mnv3l`'s parameters (trainable) and batch-norm running statistics, by
/// torchvision state-dict name (`backbone.0.0.weight`, `backbone.0.1.running_var`,
/// `classifier.4.bias`, ...).
pub struct DeepLab {
    /// Width and head size.
    pub config: DeepLabConfig,
    /// The layers.
    pub layout: Layout,
    /// Trainable tensors by name (sorted, so iteration order is fixed).
    pub params: BTreeMap<String, Var>,
    /// Running mean and variance of every batch norm, by name.
    pub buffers: BTreeMap<String, Tensor>,
    /// Seed of the dropout masks.
    pub seed: u64,
    /// Training-mode forward passes so far: the dropout mask of a pass is drawn from
    /// `(seed, train_forwards)` (a checkpoint restores it from Adam's step count).
    pub train_forwards: u64,
    device: Device,
}

fn bn_names(bn: &str) -> [String; 4] {
    ["weight", "bias", "running_mean", "running_var"].map(|s| format!("{bn}.{s}"))
}

impl DeepLab {
    /// A freshly initialised network as torchvision initialises it: the backbone as MobileNetV3
    /// (Kaiming-normal convolutions, fan-out, ReLU gain; zero biases), the head with PyTorch's
    /// `Conv2d` default (uniform within `1 / sqrt(fan_in)`, biases too); batch norms at
    /// identity; drawn from `seed` only.
    pub fn new(config: DeepLabConfig, seed: u64, device: &Device) -> Result<Self> {
        let layout = Layout::new(&config)?;
        let mut rng = cavepi_core::rng::Rng::new(seed, 0xd1_ab);
        let mut params = BTreeMap::new();
        let mut buffers = BTreeMap::new();
        for c in layout.convs() {
            let ws = c.weight_shape();
            let n = ws.iter().product::<usize>();
            // the head is not re-initialised by torchvision: PyTorch's Conv2d default,
            // kaiming_uniform(a = sqrt 5), i.e. U(-1/sqrt(fan_in), 1/sqrt(fan_in)), bias the same
            let head = c.conv.starts_with("classifier");
            let bound = 1.0 / ((ws[1] * c.k * c.k) as f64).sqrt();
            let v: Vec<f32> = if head {
                (0..n).map(|_| (bound * (2.0 * rng.uniform() - 1.0)) as f32).collect()
            } else {
                let sd = (2.0 / (c.cout * c.k * c.k) as f64).sqrt();
                (0..n).map(|_| rng.gauss(sd) as f32).collect()
            };
            params.insert(format!("{}.weight", c.conv), Var::from_tensor(&Tensor::from_vec(v, &ws, device)?)?);
            match &c.bn {
                Some(bn) => {
                    let [g, b, m, v] = bn_names(bn);
                    params.insert(g, Var::ones(c.cout, DType::F32, device)?);
                    params.insert(b, Var::zeros(c.cout, DType::F32, device)?);
                    buffers.insert(m, Tensor::zeros(c.cout, DType::F32, device)?);
                    buffers.insert(v, Tensor::ones(c.cout, DType::F32, device)?);
                }
                None => {
                    let b: Vec<f32> = (0..c.cout)
                        .map(|_| if head { (bound * (2.0 * rng.uniform() - 1.0)) as f32 } else { 0.0 })
                        .collect();
                    params.insert(format!("{}.bias", c.conv), Var::from_tensor(&Tensor::from_vec(b, c.cout, device)?)?);
                }
            }
        }
        Ok(Self { config, layout, params, buffers, seed, train_forwards: 0, device: device.clone() })
    }

    /// The device the tensors live on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Number of trainable scalars (torchvision's count: 11,020,594 at width 1.0, ASPP 256).
    pub fn param_count(&self) -> usize {
        self.params.values().map(|v| v.elem_count()).sum()
    }

    /// Forward pass on a normalised `[N, 3, H, W]` batch (H, W multiples of 16), logits `[N, 2, H, W]`.
    ///
    /// `train`: batch norms use the batch's statistics and update their running statistics as
    /// PyTorch does, dropout is on; else the running statistics are folded into the
    /// convolutions exactly as the ONNX export does (`model.eval()`).
    pub fn forward(&mut self, x: &Tensor, train: bool) -> Result<Tensor> {
        let (_, c, h, w) = x.dims4()?;
        if c != 3 || h == 0 || w == 0 || !h.is_multiple_of(SIZE_MULTIPLE) || !w.is_multiple_of(SIZE_MULTIPLE) {
            return Err(Error::Config(format!(
                "{ARCH} takes [N, 3, H, W] with H and W multiples of {SIZE_MULTIPLE}, got {:?}",
                x.dims()
            )));
        }
        let layout = self.layout.clone();
        let mut b = CandleBuilder { net: self, train, calibrate: false, updates: Vec::new() };
        let y = deeplab_graph(&mut b, &layout, x, [h, w])?;
        let updates = std::mem::take(&mut b.updates);
        for (k, v) in updates {
            self.buffers.insert(k, v);
        }
        if train {
            self.train_forwards += 1;
        }
        Ok(y)
    }

    /// Re-estimate every batch norm's running statistics on the batch `x` `[N, 3, H, W]`, as
    /// PyTorch does after `reset_running_stats()` with `momentum=None` and one training-mode
    /// forward of the batch norms only (dropout off): each running mean and variance becomes
    /// the batch's (unbiased variance). The parameters and [`DeepLab::train_forwards`] stay.
    pub fn calibrate_batch_norms(&mut self, x: &Tensor) -> Result<()> {
        let (_, c, h, w) = x.dims4()?;
        if c != 3 || h == 0 || w == 0 || !h.is_multiple_of(SIZE_MULTIPLE) || !w.is_multiple_of(SIZE_MULTIPLE) {
            return Err(Error::Config(format!("{ARCH}: calibration batch {:?}", x.dims())));
        }
        let layout = self.layout.clone();
        let mut b = CandleBuilder { net: self, train: true, calibrate: true, updates: Vec::new() };
        deeplab_graph(&mut b, &layout, &x.detach(), [h, w])?;
        let updates = std::mem::take(&mut b.updates);
        for (k, v) in updates {
            self.buffers.insert(k, v);
        }
        Ok(())
    }

    /// The convolution `c` with its batch norm folded in (running statistics):
    /// `(weight [cout, cin / groups, k, k], bias [cout])` as plain f32 vectors.
    pub fn folded(&self, c: &DlConv) -> Result<(Vec<f32>, Vec<f32>)> {
        let wv: Vec<f32> = self.param(&format!("{}.weight", c.conv))?.flatten_all()?.to_vec1()?;
        let Some(bn) = &c.bn else {
            return Ok((wv, self.param(&format!("{}.bias", c.conv))?.to_vec1()?));
        };
        let [g, b, m, v] = bn_names(bn);
        let g: Vec<f32> = self.param(&g)?.to_vec1()?;
        let be: Vec<f32> = self.param(&b)?.to_vec1()?;
        let rm: Vec<f32> = self.buffer(&m)?.to_vec1()?;
        let rv: Vec<f32> = self.buffer(&v)?.to_vec1()?;
        let per = wv.len() / c.cout;
        let mut fw = wv;
        let mut fb = vec![0f32; c.cout];
        for o in 0..c.cout {
            let scale = (g[o] as f64 / (rv[o] as f64 + c.bn_eps).sqrt()) as f32;
            fw[o * per..(o + 1) * per].iter_mut().for_each(|x| *x *= scale);
            fb[o] = be[o] - rm[o] * scale;
        }
        Ok((fw, fb))
    }

    pub(crate) fn param(&self, name: &str) -> Result<&Tensor> {
        self.params
            .get(name)
            .map(|v| v.as_tensor())
            .ok_or_else(|| Error::Config(format!("{ARCH} has no parameter {name}")))
    }

    fn buffer(&self, name: &str) -> Result<&Tensor> {
        self.buffers.get(name).ok_or_else(|| Error::Config(format!("{ARCH} has no buffer {name}")))
    }

    /// Set every convolution from folded `(weight, bias)` pairs in [`Layout::convs`] order:
    /// a batch norm becomes the identity with the folded bias (gamma 1, beta = bias, mean 0,
    /// var = 1 - eps), so the folded eval forward reproduces the given convolutions.
    fn set_folded(&mut self, folded: Vec<(Vec<f32>, Vec<f32>)>) -> Result<()> {
        let convs: Vec<DlConv> = self.layout.convs().into_iter().cloned().collect();
        let dev = self.device.clone();
        for (c, (w, b)) in convs.iter().zip(folded) {
            self.params[&format!("{}.weight", c.conv)].set(&Tensor::from_vec(w, &c.weight_shape(), &dev)?)?;
            match &c.bn {
                Some(bn) => {
                    let [g, be, m, v] = bn_names(bn);
                    self.params[&g].set(&Tensor::ones(c.cout, DType::F32, &dev)?)?;
                    self.params[&be].set(&Tensor::from_vec(b, c.cout, &dev)?)?;
                    self.buffers.insert(m, Tensor::zeros(c.cout, DType::F32, &dev)?);
                    let var = vec![(1.0 - c.bn_eps) as f32; c.cout];
                    self.buffers.insert(v, Tensor::from_vec(var, c.cout, &dev)?);
                }
                None => self.params[&format!("{}.bias", c.conv)].set(&Tensor::from_vec(b, c.cout, &dev)?)?,
            }
        }
        Ok(())
    }

    /// Import a torchvision `deeplabv3_mobilenet_v3_large` exported to ONNX with batch norms
    /// folded (e.g. `torch.onnx.export` of `model.eval()`): the `Conv` nodes, in graph order,
    /// give the convolutions (initialiser names may be anonymous, `Identity` aliases are
    /// followed); width and ASPP channels are inferred from their shapes. `seed` is 0 (the
    /// dropout masks' seed; set [`DeepLab::seed`] to change it).
    pub fn from_onnx(path: &Path, device: &Device) -> Result<Self> {
        use prost::Message as _;
        let bad = |m: String| Error::Data { path: path.to_path_buf(), message: m };
        let bytes = std::fs::read(path).map_err(Error::io(path))?;
        let model = tract_onnx::pb::ModelProto::decode(&bytes[..]).map_err(|e| bad(format!("not ONNX: {e}")))?;
        let graph = model.graph.ok_or_else(|| bad("no graph".into()))?;
        let mut inits: HashMap<String, (Vec<usize>, Vec<f32>)> = HashMap::new();
        for t in &graph.initializer {
            if t.data_type != 1 {
                continue;
            }
            let v: Vec<f32> = if !t.raw_data.is_empty() {
                t.raw_data.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect()
            } else {
                t.float_data.clone()
            };
            inits.insert(t.name.clone(), (t.dims.iter().map(|&d| d.max(0) as usize).collect(), v));
        }
        let mut alias: HashMap<String, String> = HashMap::new();
        for n in graph.node.iter().filter(|n| n.op_type == "Identity") {
            if let (Some(i), Some(o)) = (n.input.first(), n.output.first()) {
                alias.insert(o.clone(), i.clone());
            }
        }
        let resolve = |name: &str| -> Option<&(Vec<usize>, Vec<f32>)> {
            let mut n = name.to_string();
            for _ in 0..16 {
                if let Some(t) = inits.get(&n) {
                    return Some(t);
                }
                n = alias.get(&n)?.clone();
            }
            None
        };
        let mut convs: Vec<(Vec<usize>, Vec<f32>, Vec<f32>)> = Vec::new();
        for (i, n) in graph.node.iter().filter(|n| n.op_type == "Conv").enumerate() {
            let w = n.input.get(1).and_then(|w| resolve(w)).ok_or_else(|| bad(format!("Conv #{i}: no weight")))?;
            let cout = w.0.first().copied().unwrap_or(0);
            let b = match n.input.get(2).filter(|b| !b.is_empty()) {
                Some(b) => resolve(b).ok_or_else(|| bad(format!("Conv #{i}: bias {b} not found")))?.1.clone(),
                None => vec![0.0; cout],
            };
            convs.push((w.0.clone(), w.1.clone(), b));
        }
        let shapes: Vec<Vec<usize>> = convs.iter().map(|c| c.0.clone()).collect();
        let config = infer_config(|l| {
            let want: Vec<Vec<usize>> = l.convs().iter().map(|c| c.weight_shape().to_vec()).collect();
            want == shapes
        })
        .ok_or_else(|| {
            bad(format!(
                "{} Conv nodes whose shapes match no deeplabv3_mobilenet_v3_large width (first {:?})",
                shapes.len(),
                shapes.first()
            ))
        })?;
        let mut net = DeepLab::new(config, 0, device)?;
        for (c, (_, w, b)) in net.layout.convs().iter().zip(&convs) {
            if b.len() != c.cout || w.len() != c.weight_shape().iter().product::<usize>() {
                return Err(bad(format!("{}: {} weights, {} biases do not fit {:?}", c.conv, w.len(), b.len(), c)));
            }
        }
        net.set_folded(convs.into_iter().map(|(_, w, b)| (w, b)).collect())?;
        Ok(net)
    }

    /// Import a torchvision state dict saved as safetensors (`backbone.*`, `classifier.*`,
    /// unfolded batch norms; `num_batches_tracked` and `aux_classifier.*` are ignored). Width
    /// and ASPP channels are inferred from the shapes.
    pub fn from_safetensors(path: &Path, device: &Device) -> Result<Self> {
        let bad = |m: String| Error::Checkpoint { path: path.to_path_buf(), message: m };
        let bytes = std::fs::read(path).map_err(Error::io(path))?;
        let tensors = candle_core::safetensors::load_buffer(&bytes, device).map_err(|e| bad(e.to_string()))?;
        let tensors: HashMap<String, Tensor> = tensors
            .into_iter()
            .filter(|(k, _)| !k.ends_with("num_batches_tracked") && !k.starts_with("aux_classifier."))
            .map(|(k, v)| (k.strip_prefix("module.").map(str::to_string).unwrap_or(k), v))
            .collect();
        let config = infer_config(|l| {
            l.convs().iter().all(|c| {
                tensors.get(&format!("{}.weight", c.conv)).map(|t| t.dims() == c.weight_shape()).unwrap_or(false)
            })
        })
        .ok_or_else(|| bad("the weights' shapes match no deeplabv3_mobilenet_v3_large width".into()))?;
        let mut net = DeepLab::new(config, 0, device)?;
        let mut used = 0;
        for (k, v) in &net.params {
            let t = tensors.get(k).ok_or_else(|| bad(format!("missing tensor {k}")))?;
            if t.dims() != v.dims() {
                return Err(bad(format!("{k} has shape {:?}, the network wants {:?}", t.dims(), v.dims())));
            }
            v.set(&t.to_dtype(DType::F32)?)?;
            used += 1;
        }
        let names: Vec<String> = net.buffers.keys().cloned().collect();
        for k in names {
            let t = tensors.get(&k).ok_or_else(|| bad(format!("missing tensor {k}")))?;
            if t.dims() != net.buffers[&k].dims() {
                return Err(bad(format!("{k} has shape {:?}", t.dims())));
            }
            net.buffers.insert(k, t.to_dtype(DType::F32)?);
            used += 1;
        }
        if used != tensors.len() {
            let extra: Vec<&String> =
                tensors.keys().filter(|k| !net.params.contains_key(*k) && !net.buffers.contains_key(*k)).collect();
            return Err(bad(format!("unexpected tensors {extra:?}")));
        }
        Ok(net)
    }

    /// Write the weights as a torchvision state dict in safetensors (parameters, running
    /// statistics and a zero `num_batches_tracked` (i64) per batch norm), loadable with
    /// `model.load_state_dict(safetensors.torch.load_file(path))`.
    pub fn save_safetensors(&self, path: &Path) -> Result<()> {
        let mut tensors: Vec<(String, Tensor)> = Vec::new();
        tensors.extend(self.params.iter().map(|(k, v)| (k.clone(), v.as_tensor().clone())));
        tensors.extend(self.buffers.iter().map(|(k, v)| (k.clone(), v.clone())));
        for c in self.layout.convs() {
            if let Some(bn) = &c.bn {
                tensors.push((format!("{bn}.num_batches_tracked"), Tensor::new(0i64, &self.device)?));
            }
        }
        safetensors::serialize_to_file(tensors, None, path)
            .map_err(|e| Error::Checkpoint { path: path.to_path_buf(), message: e.to_string() })
    }
}

/// The configuration whose layout `fits`: the widths torchvision's builders take, then every
/// 1/100 from 0.05 to 4; ASPP channels are read off the candidate layout's own shapes.
fn infer_config(fits: impl Fn(&Layout) -> bool) -> Option<DeepLabConfig> {
    let mut widths = vec![1.0, 0.75, 0.5, 0.35, 0.25, 1.25, 1.5, 2.0];
    widths.extend((5..=400).map(|i| i as f64 / 100.0));
    for wm in widths {
        for aspp in [256, 128, 64, 32, 16, 8, 512] {
            let cfg = DeepLabConfig { width_mult: wm, aspp_channels: aspp };
            if Layout::new(&cfg).map(|l| fits(&l)).unwrap_or(false) {
                return Some(cfg);
            }
        }
    }
    None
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

struct CandleBuilder<'a> {
    net: &'a DeepLab,
    train: bool,
    /// Batch-norm calibration: momentum 1, no dropout.
    calibrate: bool,
    updates: Vec<(String, Tensor)>,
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
    fn channel_rounding_and_parameter_count_match_torchvision() {
        assert_eq!(
            [make_divisible(16.0), make_divisible(4.0), make_divisible(18.0), make_divisible(42.0)],
            [16, 8, 24, 40]
        );
        let full = DeepLab::new(DeepLabConfig::default(), 1, &Device::Cpu).unwrap();
        assert_eq!(full.param_count(), 11_020_594);
        assert_eq!(full.layout.convs().len(), 70);
        let tiny = DeepLab::new(DeepLabConfig { width_mult: 0.25, aspp_channels: 32 }, 1, &Device::Cpu).unwrap();
        assert_eq!(tiny.param_count(), 456_450);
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
