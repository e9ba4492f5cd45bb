//! The trainable networks behind one type: [`Net`] dispatches over `lite` ([`crate::model`]) and
//! `deeplabv3-mnv3l` ([`crate::deeplab`]), for the trainer, the checkpoints and the export.

use std::collections::BTreeMap;

use candle_core::{Device, Tensor, Var};

use crate::deeplab::{self, DeepLab, DeepLabConfig};
use crate::error::{Error, Result};
use crate::model::{self, Lite};

/// Name of the `lite` architecture.
pub const LITE: &str = "lite";

/// The architectures this build trains, by name.
pub const ARCHS: [&str; 2] = [LITE, deeplab::ARCH];

/// The spatial factor the input size of architecture `arch` must be a multiple of.
pub fn size_multiple(arch: &str) -> Result<usize> {
    match arch {
        LITE => Ok(model::SIZE_MULTIPLE),
        deeplab::ARCH => Ok(deeplab::SIZE_MULTIPLE),
        other => Err(Error::Config(format!("arch {other:?}: this build trains {}", ARCHS.join(", ")))),
    }
}

/// A network of either architecture.
pub enum Net {
    /// `lite`.
    Lite(Lite),
    /// `deeplabv3-mnv3l`.
    DeepLab(Box<DeepLab>),
}

/// A borrowed network of either architecture (what [`crate::export::export_onnx`] takes).
#[derive(Clone, Copy)]
pub enum NetRef<'a> {
    /// `lite`.
    Lite(&'a Lite),
    /// `deeplabv3-mnv3l`.
    DeepLab(&'a DeepLab),
}

impl<'a> From<&'a Lite> for NetRef<'a> {
    fn from(n: &'a Lite) -> Self {
        NetRef::Lite(n)
    }
}

impl<'a> From<&'a DeepLab> for NetRef<'a> {
    fn from(n: &'a DeepLab) -> Self {
        NetRef::DeepLab(n)
    }
}

impl<'a> From<&'a Net> for NetRef<'a> {
    fn from(n: &'a Net) -> Self {
        match n {
            Net::Lite(l) => NetRef::Lite(l),
            Net::DeepLab(d) => NetRef::DeepLab(d),
        }
    }
}

impl Net {
    /// A freshly initialised network of architecture `arch` drawn from `seed`; `deeplab` sets
    /// `deeplabv3-mnv3l`'s width (default: torchvision's).
    pub fn new(arch: &str, deeplab: Option<DeepLabConfig>, seed: u64, device: &Device) -> Result<Self> {
        match arch {
            LITE => Ok(Net::Lite(Lite::new(seed, device)?)),
            deeplab::ARCH => Ok(Net::DeepLab(Box::new(DeepLab::new(deeplab.unwrap_or_default(), seed, device)?))),
            other => Err(Error::Config(format!("arch {other:?}: this build trains {}", ARCHS.join(", ")))),
        }
    }

    /// The architecture's name.
    pub fn arch(&self) -> &'static str {
        match self {
            Net::Lite(_) => LITE,
            Net::DeepLab(_) => deeplab::ARCH,
        }
    }

    /// Trainable tensors by name.
    pub fn params(&self) -> &BTreeMap<String, Var> {
        match self {
            Net::Lite(n) => &n.params,
            Net::DeepLab(n) => &n.params,
        }
    }

    /// Batch-norm running statistics by name.
    pub fn buffers(&self) -> &BTreeMap<String, Tensor> {
        match self {
            Net::Lite(n) => &n.buffers,
            Net::DeepLab(n) => &n.buffers,
        }
    }

    /// Batch-norm running statistics by name, to restore them.
    pub fn buffers_mut(&mut self) -> &mut BTreeMap<String, Tensor> {
        match self {
            Net::Lite(n) => &mut n.buffers,
            Net::DeepLab(n) => &mut n.buffers,
        }
    }

    /// The device the tensors live on.
    pub fn device(&self) -> &Device {
        match self {
            Net::Lite(n) => n.device(),
            Net::DeepLab(n) => n.device(),
        }
    }

    /// Number of trainable scalars.
    pub fn param_count(&self) -> usize {
        self.params().values().map(|v| v.elem_count()).sum()
    }

    /// Forward pass on a normalised `[N, 3, H, W]` batch, logits `[N, 2, H, W]` (see
    /// [`Lite::forward`], [`DeepLab::forward`]).
    pub fn forward(&mut self, x: &Tensor, train: bool) -> Result<Tensor> {
        match self {
            Net::Lite(n) => n.forward(x, train),
            Net::DeepLab(n) => n.forward(x, train),
        }
    }
}
