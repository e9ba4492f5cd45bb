//! The network's layers: torchvision's `mobilenet_v3_large` table and DeepLabHead as a list of
//! convolutions with their state-dict names, channels, strides and dilations.

use serde::{Deserialize, Serialize};

use super::ATROUS_RATES;
use crate::error::{Error, Result};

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
pub(super) fn cba(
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::deeplab::DeepLab;
    use candle_core::Device;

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
}
