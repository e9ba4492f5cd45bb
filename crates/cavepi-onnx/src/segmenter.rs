//! [`OnnxSegmenter`]: a two-class segmentation network on tract, with the deployed chain
//! around it (resize, BGR, normalise, run, argmax, 0/255, resize back).
//!
//! Scope and limitations:
//! - Batch 1, float32, NCHW, exactly one input and one output; the input's H x W must be
//!   fixed in the model or given in [`SegmenterConfig::input_hw`].
//! - The model is fully optimised by tract for that one input shape at load time (seconds for
//!   the 44 MB model); there is no dynamic resolution.
//! - Threads: tract parallelises its matrix-product kernels (convolutions lowered to packed
//!   matrix multiplications, and some large element-wise ops) over a rayon pool private to
//!   this segmenter when [`SegmenterConfig::threads`] > 1; the rest of the graph, and the
//!   pre/post-processing here, run on the calling thread. Small products stay single-threaded
//!   (tract's own size thresholds).

use std::path::{Path, PathBuf};
use std::sync::Arc;

use cavepi_core::messages::{GrayImage, RgbImage};
use tract_linalg::multithread::Executor;
use tract_onnx::pb;
use tract_onnx::prelude::*;
use tract_onnx::tract_core::knobs::KnobScope;
use tract_onnx::tract_core::runtime::RunOptions;
use tract_onnx::tract_hir::infer::Factoid;

use crate::error::{Error, Result};
use crate::image::{ChannelOrder, Normalisation};
use crate::rewrite::{read_model_proto, rewrite_saturated_dilations, RewrittenConv};
use crate::rewrite_borders::split_dilated_borders;
use crate::rewrite_pad::pad_depthwise_borders;
use crate::rewrite_resize::resize_as_matmuls;
use crate::rewrite_taps::split_dilated_taps;

/// tract's knobs for [`SegmenterConfig::eager_im2col`]: no kernel is large enough, and no
/// patch matrix too large, for lazy im2col.
const EAGER_IM2COL_KNOBS: [(&str, &str); 2] =
    [("TRACT_LAZY_IM2COL_MIN_KERNEL", "1000000"), ("TRACT_LAZY_IM2COL_MAX_EAGER_BYTES", "100000000000")];

/// How to load and drive a model.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SegmenterConfig {
    /// Input normalisation; [`Normalisation::Paper`] by default.
    pub normalisation: Normalisation,
    /// Colour order of the network input; BGR by default (the authors feed OpenCV frames).
    pub channel_order: ChannelOrder,
    /// Worker threads for tract's matrix products: `None` (default) = the machine's available
    /// parallelism, `Some(1)` = single-threaded.
    pub threads: Option<usize>,
    /// Apply the exact saturated-dilation rewrite ([`crate::rewrite`]); on by default.
    pub rewrite_saturated_dilations: bool,
    /// Apply the exact border split of mostly-padding dilated convolutions
    /// ([`crate::rewrite_borders`], the ASPP's rate-12 branch); on by default.
    pub split_dilated_borders: bool,
    /// Split small-map "same" convolutions per kernel tap ([`crate::rewrite_taps`]: one 1x1
    /// convolution per tap on the input it reads, padded back and summed; each weight read
    /// once, equal to the original up to float rounding): the ASPP's rate-12 branch and the
    /// head's 3x3; applied before, and so instead of, [`Self::split_dilated_borders`]; on by
    /// default.
    pub split_dilated_taps: bool,
    /// Run small-input bilinear resizes as two matrix products ([`crate::rewrite_resize`]:
    /// the final 16x16 -> HxW upsampling and the ASPP pooling branch's broadcast); on by
    /// default.
    pub resize_as_matmuls: bool,
    /// Give depthwise convolutions whose outputs are mostly border pixels an explicit zero
    /// `Pad` ([`crate::rewrite_pad`]: the backbone's 5x5 dilation-2 convolutions on the 16x16
    /// map); on by default.
    pub pad_depthwise_borders: bool,
    /// Have tract lower every non-depthwise convolution it can with eager im2col (a packed copy
    /// of the patches) rather than its lazy, gather-as-you-go im2col (it keeps lazy im2col for
    /// a convolution whose output channels fit in one row panel of the CPU's matrix kernel,
    /// where both gather the same elements; some on AVX-512): tract's scopable knobs
    /// `TRACT_LAZY_IM2COL_MIN_KERNEL` and `TRACT_LAZY_IM2COL_MAX_EAGER_BYTES`, set in a
    /// [`tract_onnx::tract_core::knobs::KnobScope`] around this model's optimisation only (no
    /// process environment is touched; an explicit environment variable of the same name is
    /// still overridden by the scope). Same products, same order; on by default.
    pub eager_im2col: bool,
    /// `[H, W]` for models whose input size is symbolic; must agree with a fixed size.
    pub input_hw: Option<[usize; 2]>,
}

impl Default for SegmenterConfig {
    fn default() -> Self {
        Self {
            normalisation: Normalisation::Paper,
            channel_order: ChannelOrder::Bgr,
            threads: None,
            rewrite_saturated_dilations: true,
            split_dilated_borders: true,
            split_dilated_taps: true,
            resize_as_matmuls: true,
            pad_depthwise_borders: true,
            eager_im2col: true,
            input_hw: None,
        }
    }
}

/// A loaded, optimised two-class segmentation model. `Send + Sync`; `infer_logits` and
/// `segment` take `&self` and may be called from several threads.
#[derive(Debug, Clone)]
pub struct OnnxSegmenter {
    path: PathBuf,
    plan: Arc<TypedSimplePlan>,
    hw: [usize; 2],
    config: SegmenterConfig,
    threads: usize,
    rewritten: Vec<RewrittenConv>,
}

/// The dimensions of a fact: None if the rank is unknown; a None entry if that dim is not
/// a known integer.
fn dims_of(fact: &InferenceFact) -> Option<Vec<Option<usize>>> {
    if fact.shape.is_open() {
        return None;
    }
    Some(
        fact.shape
            .dims()
            .map(|d| d.concretize().and_then(|d| d.as_i64()).and_then(|d| usize::try_from(d).ok()))
            .collect(),
    )
}

fn show(dims: &[Option<usize>]) -> String {
    let s: Vec<String> = dims.iter().map(|d| d.map_or("?".into(), |v| v.to_string())).collect();
    s.join("x")
}

/// Check the model's single input against the contract; returns its `[H, W]`.
fn input_contract(model: &InferenceModel, path: &Path, cfg: &SegmenterConfig) -> Result<[usize; 2]> {
    let inputs = model.input_outlets().map_err(|e| Error::tract(path, "list the inputs of", e))?;
    if inputs.len() != 1 {
        return Err(Error::contract(path, format!("{} inputs, expected exactly 1", inputs.len())));
    }
    let fact = model.input_fact(0).map_err(|e| Error::tract(path, "read the input of", e))?;
    if let Some(dt) = fact.datum_type.concretize() {
        if dt != f32::datum_type() {
            return Err(Error::contract(path, format!("input type is {dt:?}, expected f32")));
        }
    }
    let Some(d) = dims_of(fact) else {
        return Err(Error::contract(path, "the input's rank is unknown, expected 1x3xHxW"));
    };
    check_input_dims(path, &d, cfg)
}

/// The contract on an input's dimensions (`None`: not a known integer), for both backends:
/// rank 4, 3 channels, batch 1, H and W fixed in the model or given in
/// [`SegmenterConfig::input_hw`] (and then agreeing). Returns `[H, W]`.
pub(crate) fn check_input_dims(path: &Path, d: &[Option<usize>], cfg: &SegmenterConfig) -> Result<[usize; 2]> {
    if d.len() != 4 {
        return Err(Error::contract(path, format!("input has rank {} ({}), expected 4 (1x3xHxW)", d.len(), show(d))));
    }
    if d[1] != Some(3) {
        return Err(Error::contract(path, format!("input is {}, expected 3 channels (1x3xHxW)", show(d))));
    }
    if d[0].is_some_and(|n| n != 1) {
        return Err(Error::contract(path, format!("input batch is {}, only batch 1 is supported", show(d))));
    }
    match (d[2], d[3], cfg.input_hw) {
        (Some(h), Some(w), None) => Ok([h, w]),
        (Some(h), Some(w), Some(o)) if o == [h, w] => Ok([h, w]),
        (Some(h), Some(w), Some(o)) => Err(Error::contract(
            path,
            format!("the model's input is {h}x{w} but the configuration asks for {}x{}", o[0], o[1]),
        )),
        (_, _, Some(o)) if o[0] > 0 && o[1] > 0 => Ok(o),
        _ => {
            Err(Error::contract(path, format!("input is {}: H and W unknown; set SegmenterConfig::input_hw", show(d))))
        }
    }
}

fn executor(threads: usize, path: &Path) -> Result<Executor> {
    if threads <= 1 {
        return Ok(Executor::SingleThread);
    }
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .thread_name(|i| format!("cavepi-onnx-{i}"))
        .build()
        .map(|pool| Executor::MultiThread(Arc::new(pool)))
        .map_err(|e| Error::tract(path, "start a thread pool for", e))
}

impl OnnxSegmenter {
    /// Load the model at `path` with the default configuration.
    pub fn load(path: impl AsRef<Path>) -> Result<Self> {
        Self::load_with(path, SegmenterConfig::default())
    }

    /// Load the model at `path` with `config`.
    pub fn load_with(path: impl AsRef<Path>, config: SegmenterConfig) -> Result<Self> {
        let path = path.as_ref();
        let proto = read_model_proto(path)?;
        Self::from_proto(proto, path, config)
    }

    /// Build from an already decoded model; `path` names it in errors and locates external
    /// tensor data (relative to its directory).
    pub fn from_proto(mut proto: pb::ModelProto, path: &Path, config: SegmenterConfig) -> Result<Self> {
        let dir = path.parent().and_then(|d| d.to_str()).filter(|d| !d.is_empty());
        let parse = |p: &pb::ModelProto| -> Result<InferenceModel> {
            let r = tract_onnx::onnx().parse(p, dir).map_err(|e| Error::tract(path, "parse", e))?;
            if !r.unresolved_inputs.is_empty() {
                return Err(Error::contract(path, format!("unresolved inputs {:?}", r.unresolved_inputs)));
            }
            Ok(r.model)
        };
        let hw = input_contract(&parse(&proto)?, path, &config)?;
        let shape = [1, 3, hw[0], hw[1]];
        let rewritten = if config.rewrite_saturated_dilations {
            rewrite_saturated_dilations(&mut proto, &shape, path)?
        } else {
            vec![]
        };
        if config.split_dilated_taps {
            split_dilated_taps(&mut proto, &shape, path)?;
        }
        if config.split_dilated_borders {
            split_dilated_borders(&mut proto, &shape, path)?;
        }
        if config.resize_as_matmuls {
            resize_as_matmuls(&mut proto, &shape, path)?;
        }
        if config.pad_depthwise_borders {
            pad_depthwise_borders(&mut proto, &shape, path)?;
        }
        let model = parse(&proto)?
            .with_input_fact(0, f32::fact(shape).into())
            .map_err(|e| Error::tract(path, "set the input shape of", e))?;
        let typed = model.into_typed().map_err(|e| Error::tract(path, "analyse", e))?;
        let outputs = typed.output_outlets().map_err(|e| Error::tract(path, "list the outputs of", e))?;
        if outputs.len() != 1 {
            return Err(Error::contract(path, format!("{} outputs, expected exactly 1", outputs.len())));
        }
        let out = typed.output_fact(0).map_err(|e| Error::tract(path, "read the output of", e))?;
        let want = [1, 2, hw[0], hw[1]];
        if out.datum_type != f32::datum_type() || out.shape.as_concrete() != Some(&want[..]) {
            return Err(Error::contract(
                path,
                format!(
                    "output is {:?} {}, expected f32 1x2x{}x{} (two-class logits at the input size)",
                    out.datum_type,
                    out.shape.iter().map(|d| d.to_string()).collect::<Vec<_>>().join("x"),
                    hw[0],
                    hw[1]
                ),
            ));
        }
        let threads = config
            .threads
            .filter(|&n| n > 0)
            .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
        let options = RunOptions { executor: Some(executor(threads, path)?), ..Default::default() };
        let build = || -> Result<Arc<TypedSimplePlan>> {
            let optimised = typed.into_optimized().map_err(|e| Error::tract(path, "optimise", e))?;
            optimised.into_runnable_with_options(&options).map_err(|e| Error::tract(path, "plan", e))
        };
        // tract reads its scopable knobs from the calling thread's scope while it optimises
        // and plans, so this tunes this one model and nothing else in the process.
        let plan = if config.eager_im2col {
            let scope = KnobScope::new(EAGER_IM2COL_KNOBS).map_err(|e| Error::tract(path, "configure tract for", e))?;
            scope.enter(build)?
        } else {
            build()?
        };
        Ok(Self { path: path.to_path_buf(), plan, hw, config, threads, rewritten })
    }

    /// The model's input `[H, W]`.
    pub fn input_hw(&self) -> [usize; 2] {
        self.hw
    }

    /// The model file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The configuration it was loaded with.
    pub fn config(&self) -> &SegmenterConfig {
        &self.config
    }

    /// Threads tract's matrix products use.
    pub fn threads(&self) -> usize {
        self.threads
    }

    /// The convolutions the saturated-dilation rewrite replaced (empty if off or none fit).
    pub fn rewritten(&self) -> &[RewrittenConv] {
        &self.rewritten
    }

    /// Run the network on a `1 x 3 x H x W` float32 NCHW buffer; returns the `1 x 2 x H x W`
    /// logits, NCHW.
    pub fn infer_logits(&self, input: &[f32]) -> Result<Vec<f32>> {
        let [h, w] = self.hw;
        if input.len() != 3 * h * w {
            return Err(Error::InputLength {
                path: self.path.clone(),
                expected: 3 * h * w,
                got: input.len(),
                height: h,
                width: w,
            });
        }
        let run = |stage| move |e| Error::tract(&self.path, stage, e);
        let x = Tensor::from_shape(&[1, 3, h, w], input).map_err(run("build the input of"))?;
        let out = self.plan.run(tvec![x.into_tvalue()]).map_err(run("run"))?;
        let y = out.first().ok_or_else(|| Error::contract(&self.path, "the model returned no output"))?;
        let v = y.try_as_plain_ram().and_then(|v| v.as_slice::<f32>().map(|s| s.to_vec()));
        v.map_err(run("read the output of"))
    }

    /// The deployed chain on one camera frame: resize to the model size (bilinear, as
    /// `cv2.resize`), colour order, normalise, run, argmax (ties to background), 0/255, and
    /// resize back to the frame size (bilinear, as `cv2.resize` on the 8-bit mask: edge
    /// pixels take intermediate values, which the next stage's Canny handles).
    pub fn segment(&self, frame: &RgbImage) -> Result<GrayImage> {
        let x = crate::stages::preprocess(frame, self.hw, &self.config)?;
        let logits = self.infer_logits(&x)?;
        Ok(crate::stages::logits_to_mask(&logits, self.hw, frame.width, frame.height))
    }
}
