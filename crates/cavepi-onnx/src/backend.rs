//! [`Segmenter`]: one interface over the inference backends, so the twin and the vehicle can
//! pick one by name ([`Backend`], e.g. from a `--backend onnxruntime` flag) and
//! [`load_segmenter`] it.
//!
//! - [`Backend::Tract`]: [`OnnxSegmenter`], pure Rust, always available.
//! - [`Backend::OnnxRuntime`]: [`OrtSegmenter`], onnxruntime loaded at run time from a shared
//!   library found as [`crate::ort_backend`] describes; fails with
//!   [`Error::OnnxRuntimeLibrary`] where there is none.
//!
//! Scope and limitations: both backends take the same [`SegmenterConfig`] and make the same
//! contract checks (one 1x3xHxW float32 input, one 1x2xHxW output, batch 1); the deployed
//! chain ([`Segmenter::segment`]) is the same code for both. Options only one backend has
//! (onnxruntime's execution providers) are in that backend's own loader
//! ([`OrtSegmenter::load_with`]).

use std::fmt;
use std::path::Path;
use std::str::FromStr;

use cavepi_core::messages::{GrayImage, RgbImage};

use crate::error::Result;
use crate::ort_backend::{OrtOptions, OrtSegmenter};
use crate::segmenter::{OnnxSegmenter, SegmenterConfig};
use crate::stages::{logits_to_mask, preprocess};

/// An inference backend.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Backend {
    /// [tract](https://github.com/sonos/tract), pure Rust ([`OnnxSegmenter`]).
    Tract,
    /// [onnxruntime](https://onnxruntime.ai) through the `ort` crate, loaded at run time
    /// ([`OrtSegmenter`]).
    OnnxRuntime,
}

impl Backend {
    /// Every backend, in the order they are documented.
    pub const ALL: [Backend; 2] = [Backend::Tract, Backend::OnnxRuntime];

    /// The name [`FromStr`] accepts and [`fmt::Display`] writes: `"tract"` or `"onnxruntime"`.
    pub fn name(self) -> &'static str {
        match self {
            Backend::Tract => "tract",
            Backend::OnnxRuntime => "onnxruntime",
        }
    }
}

impl fmt::Display for Backend {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.pad(self.name())
    }
}

/// The error of parsing a [`Backend`] name.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown backend {0:?}: expected \"tract\" or \"onnxruntime\" (or \"ort\")")]
pub struct ParseBackendError(pub String);

impl FromStr for Backend {
    type Err = ParseBackendError;

    /// `"tract"`, `"onnxruntime"` or `"ort"`, ignoring ASCII case and surrounding blanks.
    fn from_str(s: &str) -> std::result::Result<Self, Self::Err> {
        match s.trim().to_ascii_lowercase().as_str() {
            "tract" => Ok(Backend::Tract),
            "onnxruntime" | "ort" => Ok(Backend::OnnxRuntime),
            _ => Err(ParseBackendError(s.to_string())),
        }
    }
}

/// A loaded two-class segmentation model, whichever backend runs it. `infer_logits` and
/// `segment` take `&self` and may be called from several threads (the onnxruntime backend
/// runs one inference at a time).
pub trait Segmenter: Send + Sync + fmt::Debug {
    /// The backend running the model.
    fn backend(&self) -> Backend;

    /// The model's input `[H, W]`.
    fn input_hw(&self) -> [usize; 2];

    /// The configuration it was loaded with.
    fn config(&self) -> &SegmenterConfig;

    /// Threads one inference uses (tract's matrix-product pool, onnxruntime's intra-op pool).
    fn threads(&self) -> usize;

    /// One line for logs: backend, version, where it runs and with how many threads, e.g.
    /// `"tract 0.23, 2 threads, 2 convolutions rewritten"` or
    /// `"onnxruntime 1.32.0 (/path/libonnxruntime.so.1.32.0), CPU, 2 intra-op threads"`.
    fn describe(&self) -> String;

    /// Run the network on a `1 x 3 x H x W` float32 NCHW buffer; returns the `1 x 2 x H x W`
    /// logits, NCHW.
    fn infer_logits(&self, input: &[f32]) -> Result<Vec<f32>>;

    /// The deployed chain on one camera frame (see [`OnnxSegmenter::segment`]): resize to the
    /// model size, colour order, normalise, run, argmax (ties to background), 0/255, resize
    /// back to the frame size; [`crate::stages`]' three stages in a row.
    fn segment(&self, frame: &RgbImage) -> Result<GrayImage> {
        let hw = self.input_hw();
        let x = preprocess(frame, hw, self.config())?;
        let logits = self.infer_logits(&x)?;
        Ok(logits_to_mask(&logits, hw, frame.width, frame.height))
    }
}

/// The tract backend. (Here rather than in `segmenter.rs` so that the two files change
/// independently; every method delegates to `OnnxSegmenter`'s own.)
impl Segmenter for OnnxSegmenter {
    fn backend(&self) -> Backend {
        Backend::Tract
    }

    fn input_hw(&self) -> [usize; 2] {
        OnnxSegmenter::input_hw(self)
    }

    fn config(&self) -> &SegmenterConfig {
        OnnxSegmenter::config(self)
    }

    fn threads(&self) -> usize {
        OnnxSegmenter::threads(self)
    }

    fn describe(&self) -> String {
        let n = OnnxSegmenter::threads(self);
        let r = self.rewritten().len();
        format!(
            "tract 0.23, {n} thread{}, {r} convolution{} rewritten",
            if n == 1 { "" } else { "s" },
            if r == 1 { "" } else { "s" }
        )
    }

    fn infer_logits(&self, input: &[f32]) -> Result<Vec<f32>> {
        OnnxSegmenter::infer_logits(self, input)
    }

    fn segment(&self, frame: &RgbImage) -> Result<GrayImage> {
        OnnxSegmenter::segment(self, frame)
    }
}

/// Load the model at `path` on `backend` with `cfg`; onnxruntime with its default options
/// ([`OrtOptions::default`]: CUDA where the library has it, else CPU).
pub fn load_segmenter(path: &Path, backend: Backend, cfg: SegmenterConfig) -> Result<Box<dyn Segmenter>> {
    Ok(match backend {
        Backend::Tract => Box::new(OnnxSegmenter::load_with(path, cfg)?),
        Backend::OnnxRuntime => Box::new(OrtSegmenter::load_with(path, cfg, OrtOptions::default())?),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn backend_names_round_trip() {
        for b in Backend::ALL {
            assert_eq!(b.to_string().parse::<Backend>(), Ok(b));
        }
        assert_eq!("ort".parse::<Backend>(), Ok(Backend::OnnxRuntime));
        assert_eq!(" ONNXRuntime ".parse::<Backend>(), Ok(Backend::OnnxRuntime));
        let e = "torch".parse::<Backend>().unwrap_err();
        assert!(e.to_string().contains("\"torch\"") && e.to_string().contains("onnxruntime"), "{e}");
    }
}
