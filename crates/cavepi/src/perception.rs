//! What the perception verbs (`detect`, `eval-seg`, `bench`, and `run`, `replay`, `node`
//! with a network) share: the detector flags ([`ModelArgs`]), the progress bar and medians,
//! and the measured latency of the chain behind `sim --perception onnx:M --latency-model
//! measured`. The detector itself is `cavepi_onnx::detector`.

use anyhow::{bail, Context, Result};
use cavepi_onnx::detector::{Detector, StageMs};
use cavepi_onnx::metadata::{self, Requested};
use cavepi_onnx::Backend;
use cavepi_perception::ClassicalKind;
use indicatif::{ProgressBar, ProgressStyle};
use std::path::PathBuf;
use std::time::Instant;

/// How masks are made: a network (`--model`) or a classical detector (`--classical`).
#[derive(clap::Args, Clone)]
pub(crate) struct ModelArgs {
    /// An ONNX segmentation model (1x3xHxW in, 1x2xHxW logits out), or `default`: the shipped
    /// `lite` model trained on twin data (models/lite-default.onnx, docs/training.md).
    #[arg(long, conflicts_with = "classical")]
    pub model: Option<PathBuf>,
    /// Use a classical detector instead of a network: `red` (the red-rope threshold, the
    /// default when the flag has no value) or `contrast` (a line of any colour; docs/perception.md).
    #[arg(long, num_args = 0..=1, default_missing_value = "red", value_name = "KIND")]
    pub classical: Option<ClassicalKind>,
    /// Inference backend: `tract` (pure Rust, always there) or `onnxruntime` (the shared
    /// library from $ORT_DYLIB_PATH or the `onnxruntime` Python package).
    #[arg(long, default_value = "tract")]
    pub backend: String,
    /// Inference threads (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Network input size WxH (default: the model's metadata, its graph, else 256x256).
    #[arg(long, value_name = "WxH")]
    pub input_size: Option<String>,
    /// Input normalisation: `paper` ((2/255) x - 1) or `imagenet` (default: metadata, else paper).
    #[arg(long)]
    pub normalize: Option<String>,
    /// Colour order of the network input: `bgr` (the authors') or `rgb` (default: metadata, else bgr).
    #[arg(long)]
    pub channel_order: Option<String>,
}

impl ModelArgs {
    fn requested(&self) -> Result<Requested> {
        let mut r = Requested::default();
        if let Some(s) = &self.input_size {
            r.input_hw = Some(
                metadata::parse_size_wh(s).with_context(|| format!("--input-size {s}: expected WxH, e.g. 256x256"))?,
            );
        }
        if let Some(s) = &self.normalize {
            r.normalisation = Some(
                metadata::parse_normalisation(s)
                    .with_context(|| format!("--normalize {s}: expected `paper` or `imagenet`"))?,
            );
        }
        if let Some(s) = &self.channel_order {
            r.channel_order = Some(
                metadata::parse_channel_order(s)
                    .with_context(|| format!("--channel-order {s}: expected `bgr` or `rgb`"))?,
            );
        }
        Ok(r)
    }

    /// Load what the flags ask for; `None` model and no `--classical` is an error.
    pub fn load(&self) -> Result<Detector> {
        if let Some(kind) = self.classical {
            return Ok(Detector::classical(kind));
        }
        let Some(path) = &self.model else { bail!("give a model (--model M.onnx) or --classical") };
        let backend: Backend = self.backend.parse()?;
        if self.threads == Some(0) {
            bail!("--threads must be at least 1");
        }
        Ok(Detector::load_network(path, backend, self.threads, &self.requested()?)?)
    }
}

/// Median wall time, s, of the whole perception chain (mask, contours, fits) on 6 frames
/// rendered along `world`'s line with `cfg`'s down camera, after 2 warm-up runs: what
/// `sim --latency-model measured` uses as the twin's perception latency.
pub(crate) fn measure_chain_s(
    det: &Detector,
    world: &cavepi_sim::world::World,
    cfg: &cavepi_sim::runner::RunConfig,
) -> Result<f64> {
    let cam = &cfg.sensors.down_camera;
    let mut t = Vec::new();
    for k in 0..6u64 {
        let f = cavepi_sim::render::render_on_line(world, cam, (k as f64 + 0.5) / 6.0, 0.0, 0.0, Some(k + 1));
        for rep in 0..3 {
            let t0 = Instant::now();
            det.observe(
                &f.image,
                &cfg.autonomy.perception.contours,
                cfg.autonomy.perception.forward_roi_frac,
                0.0,
                &mut StageMs::default(),
            )?;
            if rep > 0 || k > 1 {
                t.push(t0.elapsed().as_secs_f64());
            }
        }
    }
    Ok(median(&mut t))
}

/// A progress bar of `len` steps labelled `what` (hidden when `quiet`).
pub(crate) fn bar(len: u64, what: &str, quiet: bool) -> ProgressBar {
    let pb = if quiet { ProgressBar::hidden() } else { ProgressBar::new(len) };
    pb.set_style(
        ProgressStyle::with_template(&format!(
            "{{spinner}} {what} [{{elapsed_precise}}] {{bar:40}} {{pos}}/{{len}} ({{per_sec}}, eta {{eta}})"
        ))
        .expect("template")
        .progress_chars("=> "),
    );
    pb
}

/// The median of `v` (sorted in place), NaN when empty.
pub(crate) fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn median_even_and_odd() {
        assert_eq!(median(&mut [3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&mut [4.0, 1.0, 2.0, 3.0]), 2.5);
        assert!(median(&mut []).is_nan());
    }
}
