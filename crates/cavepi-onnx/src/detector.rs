//! The down camera's mask maker as the command line picks it: a network (an ONNX model on a
//! [`Backend`], its input settings resolved from flags, metadata and graph) or one of
//! `cavepi-perception`'s classical detectors, with the wall-clock time of each stage of a frame
//! ([`StageMs`]).
//!
//! The model name `default` ([`DEFAULT_MODEL`]) stands for the shipped learned model, found by
//! [`shipped_file`] (`$CAVEPI_MODELS`, else the repository's `models/`).

use crate::metadata::{self, ModelInfo, Requested, Resolved};
use crate::{load_segmenter, stages, Backend, Segmenter, SegmenterConfig};
use cavepi_core::messages::{GrayImage, LineObservation, RgbImage};
use cavepi_perception::pipeline::{observe, ContourConfig};
use cavepi_perception::{ClassicalDetector, ClassicalKind};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// The name that stands for the shipped learned model (`--model default`, `onnx:default`).
pub const DEFAULT_MODEL: &str = "default";
/// The shipped model's ONNX file in the repository's `models/` (docs/training.md, "The
/// shipped model").
pub const DEFAULT_MODEL_ONNX: &str = "lite-default.onnx";
/// The shipped model's checkpoint in the repository's `models/` (for `train --init default`).
pub const DEFAULT_MODEL_CHECKPOINT: &str = "lite-default.safetensors";

/// A detector that could not be made.
#[derive(Debug, thiserror::Error)]
pub enum DetectorError {
    /// A file of the shipped model is not where [`shipped_file`] looks.
    #[error(
        "`default`: the shipped model file {path} is missing (a clone of the repository has it; or set \
         CAVEPI_MODELS to the folder holding {name})"
    )]
    ShippedFileMissing {
        /// Where it was looked for.
        path: PathBuf,
        /// The file's name.
        name: String,
    },
    /// The model could not be read, resolved or loaded.
    #[error(transparent)]
    Model(#[from] crate::Error),
}

/// `default` as the shipped model's path (see [`shipped_file`]); any other path is returned
/// as it is.
pub fn resolve_model(path: &Path) -> Result<PathBuf, DetectorError> {
    if path != Path::new(DEFAULT_MODEL) {
        return Ok(path.to_path_buf());
    }
    shipped_file(DEFAULT_MODEL_ONNX)
}

/// A file of the shipped model ([`DEFAULT_MODEL_ONNX`], [`DEFAULT_MODEL_CHECKPOINT`]):
/// `$CAVEPI_MODELS/NAME` if that variable is set, else the repository's `models/NAME` (found
/// from this source tree, so it works from a clone at any working directory).
pub fn shipped_file(name: &str) -> Result<PathBuf, DetectorError> {
    let candidate = match std::env::var_os("CAVEPI_MODELS") {
        Some(dir) => PathBuf::from(dir).join(name),
        None => Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models").join(name),
    };
    if !candidate.is_file() {
        return Err(DetectorError::ShippedFileMissing { path: candidate, name: name.to_string() });
    }
    Ok(candidate.canonicalize().unwrap_or(candidate))
}

/// Milliseconds per stage of one frame.
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct StageMs {
    /// Reading and decoding the image (not part of `total`).
    pub decode: f64,
    /// Resize, colour order, normalisation.
    pub preprocess: f64,
    /// The network (or the classical mask).
    pub inference: f64,
    /// Logits to mask, resize back, contours, fits.
    pub postprocess: f64,
    /// Algorithm 1 (or the deployed planner).
    pub planner: f64,
    /// preprocess + inference + postprocess + planner.
    pub total: f64,
}

/// Milliseconds since `t`.
pub fn ms_since(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

/// A loaded mask maker.
#[derive(Debug)]
pub enum Detector {
    /// A classical detector.
    Classical(ClassicalDetector),
    /// A network.
    Network {
        /// The model file.
        path: PathBuf,
        /// The loaded model.
        seg: Box<dyn Segmenter>,
        /// Its effective input settings.
        resolved: Resolved,
    },
}

impl Detector {
    /// The classical detector `kind` with its default parameters.
    pub fn classical(kind: ClassicalKind) -> Self {
        Detector::Classical(ClassicalDetector { kind, ..Default::default() })
    }

    /// The network `path` (or `default`, [`resolve_model`]) on `backend` with `threads`
    /// inference threads (None: all cores), its input settings resolved from `requested`,
    /// the model's metadata and its graph ([`metadata::resolve`]).
    pub fn load_network(
        path: &Path,
        backend: Backend,
        threads: Option<usize>,
        requested: &Requested,
    ) -> Result<Self, DetectorError> {
        let path = &resolve_model(path)?;
        let info = ModelInfo::read(path)?;
        let resolved = metadata::resolve(&info, requested)?;
        let mut cfg = SegmenterConfig { threads, ..Default::default() };
        resolved.apply(&mut cfg);
        let seg = load_segmenter(path, backend, cfg)?;
        Ok(Detector::Network { path: path.to_path_buf(), seg, resolved })
    }

    /// The same detector for single, unrelated images: the classical contrast detector learns
    /// no line colour (it keeps every line-shaped region).
    pub fn for_single_images(mut self) -> Self {
        if let Detector::Classical(c) = &mut self {
            c.contrast.track_colour = false;
        }
        self
    }

    /// One line for logs.
    pub fn describe(&self) -> String {
        match self {
            Detector::Classical(c) => c.describe(),
            Detector::Network { path, seg, resolved } => {
                format!("{} on {} | {}", path.display(), seg.describe(), resolved.describe())
            }
        }
    }

    /// The frame's 0/255 (edges: 0..255) mask, with the preprocess / inference / mask-resize
    /// times in `t`.
    pub fn mask(&self, frame: &RgbImage, t: &mut StageMs) -> crate::Result<GrayImage> {
        match self {
            Detector::Classical(c) => {
                stages::check_frame(frame)?;
                let t0 = Instant::now();
                let m = c.mask(frame);
                t.inference = ms_since(t0);
                Ok(m)
            }
            Detector::Network { seg, .. } => {
                let t0 = Instant::now();
                let x = stages::preprocess(frame, seg.input_hw(), seg.config())?;
                t.preprocess = ms_since(t0);
                let t1 = Instant::now();
                let logits = seg.infer_logits(&x)?;
                t.inference = ms_since(t1);
                let t2 = Instant::now();
                let m = stages::logits_to_mask(&logits, seg.input_hw(), frame.width, frame.height);
                t.postprocess = ms_since(t2);
                Ok(m)
            }
        }
    }

    /// Frame to observation (and the stage times in `t`); `t_s` stamps the observation, the
    /// line is searched in the `forward_frac` of the image from its forward (right) edge.
    pub fn observe(
        &self,
        frame: &RgbImage,
        contours: &ContourConfig,
        forward_frac: f64,
        t_s: f64,
        t: &mut StageMs,
    ) -> crate::Result<(GrayImage, LineObservation)> {
        let mask = self.mask(frame, t)?;
        let t0 = Instant::now();
        let obs = observe(&mask, contours, forward_frac, t_s, t_s);
        t.postprocess += ms_since(t0);
        Ok((mask, obs))
    }
}

/// The detector as the autonomy's segmenter (deterministic: same frame, same mask).
impl cavepi_autonomy::Segmentation for Detector {
    fn name(&self) -> String {
        match self {
            Detector::Classical(_) => "classical".into(),
            Detector::Network { path, seg, .. } => format!("{} ({})", path.display(), seg.backend()),
        }
    }

    fn segment(&mut self, image: &RgbImage) -> Result<GrayImage, String> {
        self.mask(image, &mut StageMs::default()).map_err(|e| e.to_string())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use cavepi_autonomy::Segmentation;

    #[test]
    fn default_is_the_shipped_model_and_other_paths_pass_through() {
        let p = Path::new("some/where/model.onnx");
        assert_eq!(resolve_model(p).unwrap(), p);
        let shipped = resolve_model(Path::new(DEFAULT_MODEL)).unwrap();
        assert!(shipped.is_file() && shipped.ends_with(DEFAULT_MODEL_ONNX), "{}", shipped.display());
        let e = shipped_file("no-such-model.onnx").unwrap_err().to_string();
        assert!(e.contains("no-such-model.onnx") && e.contains("CAVEPI_MODELS"), "{e}");
    }

    #[test]
    fn a_classical_detector_masks_a_frame_of_its_size() {
        let mut frame = RgbImage::new(64, 48);
        // a red vertical band on grey
        for y in 0..48 {
            for x in 0..64 {
                let i = 3 * (y * 64 + x);
                let px = if (30..34).contains(&x) { [210, 30, 30] } else { [90, 90, 85] };
                frame.data[i..i + 3].copy_from_slice(&px);
            }
        }
        let mut det = Detector::classical(ClassicalKind::Red);
        let mut t = StageMs::default();
        let m = det.mask(&frame, &mut t).unwrap();
        assert_eq!((m.width, m.height), (64, 48));
        assert!(m.data.iter().any(|&v| v > 0) && t.inference >= 0.0);
        assert_eq!(det.name(), "classical");
        assert_eq!(det.segment(&frame).unwrap().data, m.data);
        assert!(det.segment(&RgbImage::new(0, 0)).is_err());
        let single = Detector::classical(ClassicalKind::Contrast).for_single_images();
        assert!(matches!(single, Detector::Classical(c) if !c.contrast.track_colour));
    }
}
