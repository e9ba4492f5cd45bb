//! ONNX segmentation for cavepi: the CavePI down camera's DeepLabV3-MobileNetV3 network run
//! on [tract](https://github.com/sonos/tract) (pure Rust), with the authors' per-frame chain
//! around it, producing the mask that `cavepi-perception`'s contour stage consumes.
//!
//! - [`OnnxSegmenter`]: load and check a model (one 1x3xHxW input, one 1x2xHxW output),
//!   [`OnnxSegmenter::infer_logits`] on raw NCHW floats and [`OnnxSegmenter::segment`] from an
//!   RGB frame to a frame-sized mask.
//! - [`image`]: the pixel stages reproduced from OpenCV/numpy (bilinear resize, BGR,
//!   normalisation, argmax).
//! - [`rewrite`]: an exact rewrite of convolutions whose dilation saturates their feature map
//!   (the ASPP's rates 24 and 36 at 16x16) into 1x1 convolutions, before tract optimises.
//!
//! Limitations: CPU only, batch 1, float32, fixed input size per loaded model; agreement with
//! PyTorch is tested on the fixtures in `../shared/fixtures` (random, untrained weights: they
//! check arithmetic, not accuracy).
#![deny(missing_docs)]

pub mod error;
pub mod image;
pub mod rewrite;
pub mod segmenter;

pub use error::{Error, Result};
pub use image::{ChannelOrder, Normalisation};
pub use rewrite::RewrittenConv;
pub use segmenter::{OnnxSegmenter, SegmenterConfig};
