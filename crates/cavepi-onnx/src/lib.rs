//! ONNX segmentation for cavepi: the CavePI down camera's DeepLabV3-MobileNetV3 network run
//! on [tract](https://github.com/sonos/tract) (pure Rust) or on
//! [onnxruntime](https://onnxruntime.ai), with the authors' per-frame chain around it,
//! producing the mask that `cavepi-perception`'s contour stage consumes.
//!
//! - [`Segmenter`], [`Backend`], [`load_segmenter`]: one interface over both backends, picked
//!   by name (`"tract"`, `"onnxruntime"`).
//! - [`OnnxSegmenter`]: the tract backend: load and check a model (one 1x3xHxW input, one
//!   1x2xHxW output), [`OnnxSegmenter::infer_logits`] on raw NCHW floats and
//!   [`OnnxSegmenter::segment`] from an RGB frame to a frame-sized mask.
//! - [`OrtSegmenter`] ([`ort_backend`]): the onnxruntime backend, the same contract; the
//!   shared library is loaded at run time (`$ORT_DYLIB_PATH`, else the `onnxruntime` Python
//!   package), never downloaded at build time; execution providers in [`OrtOptions`].
//! - [`detector`]: the mask maker the command line picks (a network on a backend, or a
//!   classical detector), the shipped model behind `default`, and per-stage timing.
//! - [`image`]: the pixel stages reproduced from OpenCV/numpy (bilinear resize, BGR,
//!   normalisation, argmax).
//! - [`metadata`]: what a model declares (`cavepi.input_size`, `cavepi.normalize`,
//!   `cavepi.channel_order`) and how flags, metadata, the graph and the paper's defaults
//!   combine into the effective input settings.
//! - [`models`]: small models cavepi writes itself (a linear colour classifier as a 1x1
//!   convolution) to exercise the whole chain without downloaded weights.
//! - [`stages`]: the deployed chain in separately timed stages (preprocess, infer, mask).
//! - [`rewrite`]: an exact rewrite of convolutions whose dilation saturates their feature map
//!   (the ASPP's rates 24 and 36 at 16x16) into 1x1 convolutions, before tract optimises;
//!   [`rewrite_borders`] / [`rewrite_taps`]: the rate-12 branch split into padding-free blocks
//!   / per kernel tap; [`rewrite_resize`]: small bilinear resizes as matrix products;
//!   [`rewrite_pad`]: explicit zero padding of mostly-border depthwise convolutions.
//!
//! Limitations: batch 1, float32, fixed input size per loaded model; tract runs on the CPU
//! only, onnxruntime on the CPU or, where the loaded library has them, CUDA/TensorRT (not
//! tested here: the pinned pip package is CPU-only). onnxruntime is one library and one
//! environment per process, fixed by the first successful load. Agreement with PyTorch, and
//! of the two backends with each other, is tested on the fixtures in `tests/fixtures` and
//! `../shared/fixtures` (random, untrained weights: they check arithmetic, not accuracy).
#![deny(missing_docs)]

pub mod backend;
pub mod detector;
pub mod error;
pub mod image;
pub mod metadata;
pub mod models;
pub mod ort_backend;
pub mod rewrite;
pub mod rewrite_borders;
pub mod rewrite_pad;
pub mod rewrite_resize;
pub mod rewrite_taps;
pub mod segmenter;
pub mod stages;

pub use backend::{load_segmenter, Backend, ParseBackendError, Segmenter};
pub use error::{Error, Result};
pub use image::{ChannelOrder, Normalisation};
pub use ort_backend::{find_onnxruntime, OrtOptions, OrtSegmenter, Provider};
pub use rewrite::RewrittenConv;
pub use segmenter::{OnnxSegmenter, SegmenterConfig};
