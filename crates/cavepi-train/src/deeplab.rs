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

mod builder;
mod layout;
mod weights;

pub use builder::interp_matrix;
pub(crate) use builder::{deeplab_graph, DlBuilder};
pub use layout::{make_divisible, Act, Block, DeepLabConfig, DlConv, Layout};

use std::collections::BTreeMap;

use candle_core::{DType, Device, Tensor, Var};

use crate::error::{Error, Result};
use builder::CandleBuilder;
use weights::bn_names;

/// The architecture's name (checkpoints, `--arch`, the exported `cavepi.arch`).
pub const ARCH: &str = "deeplabv3-mnv3l";
/// The spatial factor the input size must be a multiple of (the output stride).
pub const SIZE_MULTIPLE: usize = 16;
/// Dropout probability after the ASPP projection (torchvision's).
pub const DROPOUT: f64 = 0.5;
/// ASPP dilation rates (torchvision's).
pub const ATROUS_RATES: [usize; 3] = [12, 24, 36];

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

    pub(crate) fn param(&self, name: &str) -> Result<&Tensor> {
        self.params
            .get(name)
            .map(|v| v.as_tensor())
            .ok_or_else(|| Error::Config(format!("{ARCH} has no parameter {name}")))
    }

    fn buffer(&self, name: &str) -> Result<&Tensor> {
        self.buffers.get(name).ok_or_else(|| Error::Config(format!("{ARCH} has no buffer {name}")))
    }
}
