//! The perception verbs: `detect`, `eval-seg`, `bench`, and the network behind
//! `sim --perception onnx:M`. Wall-clock timing lives here, not in the library crates (their
//! stages are pure functions; this module times the calls).

use anyhow::{bail, Context, Result};
use cavepi_control::planner::{Planner, PlannerConfig, PlannerKind};
use cavepi_core::messages::{GrayImage, Guidance, LineObservation, RgbImage};
use cavepi_eval::confusion::Confusion;
use cavepi_eval::images::{load_gray, load_rgb, save_gray, save_rgb};
use cavepi_eval::overlay::{detection_overlay, OverlayStyle};
use cavepi_onnx::metadata::{self, ModelInfo, Requested, Resolved};
use cavepi_onnx::{load_segmenter, stages, Backend, Segmenter, SegmenterConfig};
use cavepi_perception::pipeline::{observe, ContourConfig};
use cavepi_perception::{ClassicalDetector, ClassicalKind};
use indicatif::{ProgressBar, ProgressStyle};
use serde::Serialize;
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdout, Command, Stdio};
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
            return Ok(Detector::Classical(ClassicalDetector { kind, ..Default::default() }));
        }
        let Some(path) = &self.model else { bail!("give a model (--model M.onnx) or --classical") };
        let backend: Backend = self.backend.parse()?;
        if self.threads == Some(0) {
            bail!("--threads must be at least 1");
        }
        load_network(path, backend, self.threads, &self.requested()?)
    }
}

/// The name that stands for the shipped learned model (`--model default`, `onnx:default`).
pub(crate) const DEFAULT_MODEL: &str = "default";
/// The shipped model's files in the repository's `models/` (docs/training.md, "The shipped
/// model"): the ONNX model and its checkpoint (for `train --init default`).
pub(crate) const DEFAULT_MODEL_ONNX: &str = "lite-default.onnx";
pub(crate) const DEFAULT_MODEL_CHECKPOINT: &str = "lite-default.safetensors";

/// `default` as the shipped model's path (see [`shipped_file`]); any other path is returned
/// as it is.
pub(crate) fn resolve_model(path: &Path) -> Result<PathBuf> {
    if path != Path::new(DEFAULT_MODEL) {
        return Ok(path.to_path_buf());
    }
    shipped_file(DEFAULT_MODEL_ONNX)
}

/// A file of the shipped model (`lite-default.onnx`, `lite-default.safetensors`):
/// `$CAVEPI_MODELS/NAME` if that variable is set, else the repository's `models/NAME` (found
/// from this source tree, so it works from a clone at any working directory).
pub(crate) fn shipped_file(name: &str) -> Result<PathBuf> {
    let candidate = match std::env::var_os("CAVEPI_MODELS") {
        Some(dir) => PathBuf::from(dir).join(name),
        None => Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models").join(name),
    };
    if !candidate.is_file() {
        bail!(
            "`default`: the shipped model file {} is missing (a clone of the repository has it; or set \
             CAVEPI_MODELS to the folder holding {name})",
            candidate.display()
        );
    }
    Ok(candidate.canonicalize().unwrap_or(candidate))
}

/// Load `path` (or `default`) on `backend` with the resolved input settings.
pub(crate) fn load_network(path: &Path, backend: Backend, threads: Option<usize>, req: &Requested) -> Result<Detector> {
    let path = &resolve_model(path)?;
    let info = ModelInfo::read(path)?;
    let resolved = metadata::resolve(&info, req)?;
    let mut cfg = SegmenterConfig { threads, ..Default::default() };
    resolved.apply(&mut cfg);
    let seg = load_segmenter(path, backend, cfg)?;
    Ok(Detector::Network { path: path.to_path_buf(), seg, resolved })
}

/// A loaded mask maker.
#[derive(Debug)]
pub(crate) enum Detector {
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

/// Milliseconds per stage of one frame.
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub(crate) struct StageMs {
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

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

impl Detector {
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

    /// The frame's 0/255 (edges: 0..255) mask, with the preprocess / inference / mask-resize times.
    pub fn mask(&self, frame: &RgbImage, t: &mut StageMs) -> Result<GrayImage> {
        match self {
            Detector::Classical(c) => {
                stages::check_frame(frame)?;
                let t0 = Instant::now();
                let m = c.mask(frame);
                t.inference = ms(t0);
                Ok(m)
            }
            Detector::Network { seg, .. } => {
                let t0 = Instant::now();
                let x = stages::preprocess(frame, seg.input_hw(), seg.config())?;
                t.preprocess = ms(t0);
                let t1 = Instant::now();
                let logits = seg.infer_logits(&x)?;
                t.inference = ms(t1);
                let t2 = Instant::now();
                let m = stages::logits_to_mask(&logits, seg.input_hw(), frame.width, frame.height);
                t.postprocess = ms(t2);
                Ok(m)
            }
        }
    }

    /// Frame to observation (and the stage times); `t_s` stamps the observation.
    pub fn observe(
        &self,
        frame: &RgbImage,
        contours: &ContourConfig,
        forward_frac: f64,
        t_s: f64,
        t: &mut StageMs,
    ) -> Result<(GrayImage, LineObservation)> {
        let mask = self.mask(frame, t)?;
        let t0 = Instant::now();
        let obs = observe(&mask, contours, forward_frac, t_s, t_s);
        t.postprocess += ms(t0);
        Ok((mask, obs))
    }
}

/// The twin's hook: a network as the down camera's segmenter (deterministic: same frame,
/// same mask).
pub(crate) struct SimSegmentation<'a>(pub &'a Detector);

impl cavepi_autonomy::Segmentation for SimSegmentation<'_> {
    fn name(&self) -> String {
        match self.0 {
            Detector::Classical(_) => "classical".into(),
            Detector::Network { path, seg, .. } => format!("{} ({})", path.display(), seg.backend()),
        }
    }

    fn segment(&mut self, image: &RgbImage) -> std::result::Result<GrayImage, String> {
        self.0.mask(image, &mut StageMs::default()).map_err(|e| format!("{e:#}"))
    }
}

/// A network the perception thread of `cavepi run` owns.
pub(crate) struct OwnedSegmentation(pub Detector);

impl cavepi_autonomy::Segmentation for OwnedSegmentation {
    fn name(&self) -> String {
        SimSegmentation(&self.0).name()
    }

    fn segment(&mut self, image: &RgbImage) -> std::result::Result<GrayImage, String> {
        SimSegmentation(&self.0).segment(image)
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

// ---------------------------------------------------------------- inputs

const IMAGE_EXT: &[&str] = &["png", "jpg", "jpeg"];
const VIDEO_EXT: &[&str] = &["mp4", "avi", "mkv", "mov", "webm", "m4v", "mjpeg", "mpg"];

fn ext_of(p: &Path) -> String {
    p.extension().map(|e| e.to_string_lossy().to_ascii_lowercase()).unwrap_or_default()
}

/// One thing to read frames from.
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum Input {
    /// A still image.
    Image(PathBuf),
    /// A video file (decoded by ffmpeg).
    Video(PathBuf),
}

/// Files, folders (their images, sorted by name) and videos, in the order given.
pub(crate) fn expand_inputs(inputs: &[PathBuf]) -> Result<Vec<Input>> {
    let mut out = Vec::new();
    for p in inputs {
        let meta = std::fs::metadata(p).with_context(|| format!("cannot read {}", p.display()))?;
        if meta.is_dir() {
            let mut files: Vec<PathBuf> = std::fs::read_dir(p)
                .with_context(|| format!("cannot list {}", p.display()))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|f| f.is_file() && IMAGE_EXT.contains(&ext_of(f).as_str()))
                .collect();
            if files.is_empty() {
                bail!("{}: no images (.png, .jpg) in this folder", p.display());
            }
            files.sort();
            out.extend(files.into_iter().map(Input::Image));
        } else if VIDEO_EXT.contains(&ext_of(p).as_str()) {
            out.push(Input::Video(p.clone()));
        } else {
            out.push(Input::Image(p.clone()));
        }
    }
    if out.is_empty() {
        bail!("no input given");
    }
    Ok(out)
}

/// The ffmpeg program: $CAVEPI_FFMPEG, `ffmpeg` on PATH, else the one the `imageio-ffmpeg`
/// Python package ships (through $CAVEPI_PYTHON or python3).
pub(crate) fn find_ffmpeg() -> Result<PathBuf> {
    if let Some(p) = std::env::var_os("CAVEPI_FFMPEG") {
        let p = PathBuf::from(p);
        if p.is_file() {
            return Ok(p);
        }
        bail!("CAVEPI_FFMPEG={} is not a file", p.display());
    }
    if let Some(path) = std::env::var_os("PATH") {
        for dir in std::env::split_paths(&path) {
            let c = dir.join("ffmpeg");
            if c.is_file() {
                return Ok(c);
            }
        }
    }
    let py = std::env::var_os("CAVEPI_PYTHON").unwrap_or_else(|| "python3".into());
    if let Ok(o) =
        Command::new(&py).args(["-c", "import imageio_ffmpeg; print(imageio_ffmpeg.get_ffmpeg_exe())"]).output()
    {
        let p = PathBuf::from(String::from_utf8_lossy(&o.stdout).trim());
        if o.status.success() && p.is_file() {
            return Ok(p);
        }
    }
    bail!(
        "video input needs ffmpeg: install it (`apt install ffmpeg` or `pip install imageio-ffmpeg`) or set CAVEPI_FFMPEG"
    )
}

/// `640x480` from ffmpeg's description of the first video stream.
fn parse_ffmpeg_size(stderr: &str) -> Option<(u32, u32)> {
    let line = stderr.lines().find(|l| l.contains("Stream #") && l.contains("Video:"))?;
    for tok in line.split([',', ' ']) {
        if let Some((w, h)) = tok.split_once('x') {
            if let (Ok(w), Ok(h)) = (w.parse::<u32>(), h.parse::<u32>()) {
                if w > 0 && h > 0 {
                    return Some((w, h));
                }
            }
        }
    }
    None
}

/// A video decoded to RGB frames by an ffmpeg child process.
pub(crate) struct VideoFrames {
    child: Child,
    stdout: ChildStdout,
    width: u32,
    height: u32,
    path: PathBuf,
}

impl VideoFrames {
    pub fn open(path: &Path) -> Result<Self> {
        if !path.is_file() {
            bail!("{}: no such video file", path.display());
        }
        let ffmpeg = find_ffmpeg()?;
        let probe = Command::new(&ffmpeg)
            .args(["-hide_banner", "-i"])
            .arg(path)
            .output()
            .with_context(|| format!("cannot run {}", ffmpeg.display()))?;
        let text = String::from_utf8_lossy(&probe.stderr);
        let Some((width, height)) = parse_ffmpeg_size(&text) else {
            let last = text.lines().last().unwrap_or("").trim();
            bail!("{}: ffmpeg finds no video stream in it ({last})", path.display());
        };
        let mut child = Command::new(&ffmpeg)
            .args(["-hide_banner", "-loglevel", "error", "-i"])
            .arg(path)
            .args(["-f", "rawvideo", "-pix_fmt", "rgb24", "-"])
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .with_context(|| format!("cannot run {}", ffmpeg.display()))?;
        let stdout = child.stdout.take().context("ffmpeg stdout")?;
        Ok(Self { child, stdout, width, height, path: path.to_path_buf() })
    }

    /// The next frame, `None` at the end.
    pub fn next_frame(&mut self) -> Result<Option<RgbImage>> {
        let mut img = RgbImage::new(self.width, self.height);
        let mut got = 0;
        while got < img.data.len() {
            let n = self.stdout.read(&mut img.data[got..]).context("reading ffmpeg's output")?;
            if n == 0 {
                break;
            }
            got += n;
        }
        if got == 0 {
            let status = self.child.wait()?;
            if !status.success() {
                let mut err = String::new();
                if let Some(mut e) = self.child.stderr.take() {
                    let _ = e.read_to_string(&mut err);
                }
                bail!("{}: ffmpeg failed ({status}): {}", self.path.display(), err.trim());
            }
            return Ok(None);
        }
        if got < img.data.len() {
            bail!("{}: the last frame is truncated ({got} of {} bytes)", self.path.display(), img.data.len());
        }
        Ok(Some(img))
    }
}

impl Drop for VideoFrames {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Peak resident memory of this process (VmHWM), MB; None off Linux.
pub(crate) fn peak_rss_mb() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

fn bar(len: u64, what: &str, quiet: bool) -> ProgressBar {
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

fn median(v: &mut [f64]) -> f64 {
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

// ---------------------------------------------------------------- detect

#[derive(clap::Args)]
pub(crate) struct DetectArgs {
    /// Images, folders of images, or video files (video needs ffmpeg).
    #[arg(required = true)]
    inputs: Vec<PathBuf>,
    #[command(flatten)]
    model: ModelArgs,
    /// Planner for the waypoint: `paper` (Algorithm 1) or `deployed`.
    #[arg(long, default_value = "paper")]
    planner: String,
    /// Fraction of the image, from its forward (right) edge, searched for the line
    /// (1 = the whole image, as the authors' detector; the twin's closed loop uses 0.4).
    #[arg(long, default_value_t = 1.0)]
    forward_roi: f64,
    /// Clear the mask's 8-connected regions of fewer pixels than this before the contours
    /// (a speck filter, `perception.contours.min_region_px` in the twin); 0 keeps every pixel,
    /// as the paper. The masks written are the detector's own, unfiltered.
    #[arg(long, default_value_t = 0)]
    min_region_px: usize,
    /// Clear, too, the regions with less than this fraction (0 to 1) of the largest region's
    /// pixels (`perception.contours.min_region_frac`): the largest within --forward-roi for the
    /// waypoint; 0 keeps them, as the paper.
    #[arg(long, default_value_t = 0.0)]
    min_region_frac: f64,
    /// Output folder: masks/, overlays/ and detections.jsonl.
    #[arg(long, default_value = "runs/detect")]
    out: PathBuf,
    /// Do not write the mask and overlay PNGs (only detections.jsonl).
    #[arg(long)]
    no_images: bool,
    /// Frames per second of a folder of images, for the observations' time stamps.
    #[arg(long, default_value_t = 30.0)]
    fps: f64,
    /// No progress bar.
    #[arg(long, short)]
    quiet: bool,
}

#[derive(Serialize)]
struct DetectionRecord<'a> {
    image: String,
    frame: usize,
    width_px: u32,
    height_px: u32,
    state: &'static str,
    line_seen: bool,
    psi_deg: Option<f64>,
    waypoint_px: Option<[f64; 2]>,
    contours: &'a [cavepi_core::messages::ContourSummary],
    regions: usize,
    latency_ms: StageMs,
}

pub(crate) fn detect(a: DetectArgs) -> Result<()> {
    if a.forward_roi.is_nan() || a.forward_roi <= 0.0 || a.forward_roi > 1.0 {
        bail!("--forward-roi {}: must be in (0, 1]", a.forward_roi);
    }
    if !(0.0..=1.0).contains(&a.min_region_frac) {
        bail!("--min-region-frac {}: must be in [0, 1]", a.min_region_frac);
    }
    if a.fps.is_nan() || a.fps <= 0.0 {
        bail!("--fps {}: must be > 0", a.fps);
    }
    let kind: PlannerKind =
        a.planner.parse().map_err(|_| anyhow::anyhow!("--planner {}: expected `paper` or `deployed`", a.planner))?;
    let inputs = expand_inputs(&a.inputs)?;
    let det = a.model.load()?;
    eprintln!(
        "cavepi detect: {} | planner {} | forward ROI {} | min region {} px, {} of the largest",
        det.describe(),
        kind.as_str(),
        a.forward_roi,
        a.min_region_px,
        a.min_region_frac
    );
    let (masks_dir, overlays_dir) = (a.out.join("masks"), a.out.join("overlays"));
    for d in [&a.out, &masks_dir, &overlays_dir] {
        if a.no_images && d != &a.out {
            continue;
        }
        std::fs::create_dir_all(d).with_context(|| format!("cannot create {}", d.display()))?;
    }
    let jsonl_path = a.out.join("detections.jsonl");
    let mut jsonl = std::io::BufWriter::new(
        std::fs::File::create(&jsonl_path).with_context(|| format!("cannot create {}", jsonl_path.display()))?,
    );
    let contours = ContourConfig {
        min_region_px: a.min_region_px,
        min_region_frac: a.min_region_frac,
        ..ContourConfig::default()
    };
    let mut planner = Planner::new(PlannerConfig::with_kind(kind));
    let n_images = inputs.iter().filter(|i| matches!(i, Input::Image(_))).count() as u64;
    let pb = bar(n_images, "detect", a.quiet || inputs.iter().any(|i| matches!(i, Input::Video(_))));
    let mut times: Vec<StageMs> = Vec::new();
    let mut seen = 0usize;
    let mut frame_no = 0usize;
    let mut process = |name: String, frame: RgbImage, decode_ms: f64, jsonl: &mut dyn Write| -> Result<()> {
        let mut t = StageMs { decode: decode_ms, ..Default::default() };
        let t_s = frame_no as f64 / a.fps;
        let (mask, obs) = det.observe(&frame, &contours, a.forward_roi, t_s, &mut t).with_context(|| name.clone())?;
        let t0 = Instant::now();
        let g = planner.step(&obs);
        t.planner = ms(t0);
        t.total = t.preprocess + t.inference + t.postprocess + t.planner;
        seen += g.line_seen as usize;
        let rec = DetectionRecord {
            image: name.clone(),
            frame: frame_no,
            width_px: frame.width,
            height_px: frame.height,
            state: g.direction.name(),
            line_seen: g.line_seen,
            psi_deg: g.line_seen.then_some(g.psi_deg),
            waypoint_px: g.waypoint_px.filter(|_| g.line_seen),
            contours: &obs.contours,
            regions: obs.regions.len(),
            latency_ms: t,
        };
        writeln!(jsonl, "{}", serde_json::to_string(&rec)?)?;
        if !a.no_images {
            save_gray(&masks_dir.join(format!("{name}.png")), &mask)?;
            let shown: Vec<_> = match kind {
                PlannerKind::Paper => obs.regions.clone(),
                PlannerKind::Deployed => obs.contours.clone(),
            };
            let g_shown = if g.line_seen { g } else { Guidance { waypoint_px: None, ..g } };
            let ov = detection_overlay(&frame, &mask, &shown, &g_shown, &OverlayStyle::default(), &name)?;
            save_rgb(&overlays_dir.join(format!("{name}.png")), &ov)?;
        }
        times.push(t);
        frame_no += 1;
        Ok(())
    };
    for input in &inputs {
        match input {
            Input::Image(p) => {
                let t0 = Instant::now();
                let frame = load_rgb(p)?;
                let stem = p.file_stem().map(|s| s.to_string_lossy().to_string()).unwrap_or_else(|| "image".into());
                process(stem, frame, ms(t0), &mut jsonl)?;
                pb.inc(1);
            }
            Input::Video(p) => {
                let mut v = VideoFrames::open(p)?;
                let stem = p.file_stem().map(|s| s.to_string_lossy().to_string()).unwrap_or_else(|| "video".into());
                let mut k = 0usize;
                loop {
                    let t0 = Instant::now();
                    let Some(frame) = v.next_frame()? else { break };
                    process(format!("{stem}_{k:06}"), frame, ms(t0), &mut jsonl)?;
                    k += 1;
                }
                if k == 0 {
                    bail!("{}: the video has no frames", p.display());
                }
                eprintln!("{}: {k} frames", p.display());
            }
        }
    }
    pb.finish_and_clear();
    jsonl.flush()?;
    let n = times.len();
    let med = |f: fn(&StageMs) -> f64| median(&mut times.iter().map(f).collect::<Vec<_>>());
    println!(
        "{n} frames, line seen in {seen} | median ms: decode {:.2}, preprocess {:.2}, inference {:.2}, postprocess {:.2}, planner {:.3}, total {:.2} ({:.1} fps)",
        med(|t| t.decode),
        med(|t| t.preprocess),
        med(|t| t.inference),
        med(|t| t.postprocess),
        med(|t| t.planner),
        med(|t| t.total),
        1e3 / med(|t| t.total)
    );
    if let Some(mb) = peak_rss_mb() {
        println!("peak memory (VmHWM) {mb:.0} MB");
    }
    println!("wrote {}", jsonl_path.display());
    Ok(())
}

// ---------------------------------------------------------------- eval-seg

#[derive(clap::Args)]
pub(crate) struct EvalSegArgs {
    #[command(flatten)]
    model: ModelArgs,
    /// A data folder with images/ and masks/ (as `cavepi dataset` writes).
    #[arg(long, required_unless_present = "images")]
    data: Option<PathBuf>,
    /// Images folder (instead of --data).
    #[arg(long, requires = "masks", conflicts_with = "data")]
    images: Option<PathBuf>,
    /// Masks folder (with --images): mask pixels > 0 mark the line.
    #[arg(long, requires = "images")]
    masks: Option<PathBuf>,
    /// Output folder: eval-seg.csv (per image) and eval-seg.json.
    #[arg(long, default_value = "runs/eval-seg")]
    out: PathBuf,
    /// No progress bar.
    #[arg(long, short)]
    quiet: bool,
}

/// Image/mask pairs matched by file stem (a mask may add `_mask`, `-mask` or `_label`).
pub(crate) fn pair_files(images: &Path, masks: &Path) -> Result<Vec<(PathBuf, PathBuf)>> {
    let list = |d: &Path| -> Result<Vec<PathBuf>> {
        let mut v: Vec<PathBuf> = std::fs::read_dir(d)
            .with_context(|| format!("cannot list {}", d.display()))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|f| f.is_file() && IMAGE_EXT.contains(&ext_of(f).as_str()))
            .collect();
        v.sort();
        Ok(v)
    };
    let imgs = list(images)?;
    if imgs.is_empty() {
        bail!("{}: no images (.png, .jpg)", images.display());
    }
    let mut by_stem = std::collections::HashMap::new();
    for m in list(masks)? {
        let stem = m.file_stem().unwrap_or_default().to_string_lossy().to_string();
        let base = ["_mask", "-mask", "_label"].iter().find_map(|s| stem.strip_suffix(s)).unwrap_or(&stem).to_string();
        by_stem.insert(base, m);
    }
    let mut pairs = Vec::new();
    let mut missing = Vec::new();
    for i in imgs {
        let stem = i.file_stem().unwrap_or_default().to_string_lossy().to_string();
        match by_stem.get(&stem) {
            Some(m) => pairs.push((i, m.clone())),
            None => missing.push(stem),
        }
    }
    if !missing.is_empty() {
        bail!(
            "{} image(s) have no mask in {}: {}{}",
            missing.len(),
            masks.display(),
            missing.iter().take(5).cloned().collect::<Vec<_>>().join(", "),
            if missing.len() > 5 { ", ..." } else { "" }
        );
    }
    Ok(pairs)
}

/// The colour group of a line colour: `white`, `yellow`, `orange`, `pink`, `red` or `other`
/// (grey, dark, green, blue), by hue and saturation.
pub(crate) fn colour_group(rgb: [u8; 3]) -> &'static str {
    let [r, g, b] = rgb.map(|v| v as f64);
    let (mx, mn) = (r.max(g).max(b), r.min(g).min(b));
    if mx <= 0.0 || (mx - mn) / mx < 0.25 {
        return if mn >= 150.0 { "white" } else { "other" };
    }
    let d = mx - mn;
    let hue = if mx == r {
        (60.0 * (g - b) / d).rem_euclid(360.0)
    } else if mx == g {
        60.0 * (b - r) / d + 120.0
    } else {
        60.0 * (r - g) / d + 240.0
    };
    match hue {
        h if !(15.0..348.0).contains(&h) => "red",
        h if h < 36.0 => "orange",
        h if h < 70.0 => "yellow",
        h if h >= 290.0 => "pink",
        _ => "other",
    }
}

/// Each image's line colour group (by file stem) from a data set's `meta.jsonl`: its
/// `line_rgb`, or where that is absent its built-in world's line colour. Empty without the file.
fn line_colour_groups(data: &Path) -> Result<std::collections::HashMap<String, &'static str>> {
    let mut out = std::collections::HashMap::new();
    let path = data.join("meta.jsonl");
    let Ok(text) = std::fs::read_to_string(&path) else { return Ok(out) };
    let mut worlds: std::collections::HashMap<String, Option<[u8; 3]>> = Default::default();
    for (k, line) in text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty()) {
        let m: serde_json::Value =
            serde_json::from_str(line).with_context(|| format!("{} line {}", path.display(), k + 1))?;
        let Some(id) = m["id"].as_str() else { continue };
        let rgb = match serde_json::from_value::<[u8; 3]>(m["line_rgb"].clone()) {
            Ok(rgb) => Some(rgb),
            Err(_) => {
                let name = m["world"].as_str().unwrap_or_default().to_string();
                *worlds
                    .entry(name.clone())
                    .or_insert_with(|| cavepi_sim::world::World::load(&name).ok().map(|w| w.spec.caveline.color_rgb))
            }
        };
        out.insert(id.to_string(), rgb.map_or("unknown", colour_group));
    }
    Ok(out)
}

#[derive(Serialize)]
struct GroupScore {
    group: &'static str,
    images: usize,
    iou_caveline: Option<f64>,
    precision_caveline: Option<f64>,
    recall_caveline: Option<f64>,
}

#[derive(Serialize)]
struct EvalSummary {
    detector: String,
    images: usize,
    pixels: u64,
    iou_background: Option<f64>,
    iou_caveline: Option<f64>,
    miou: Option<f64>,
    precision_caveline: Option<f64>,
    recall_caveline: Option<f64>,
    totals: Confusion,
    /// By the line's colour group, from the data set's meta.jsonl (empty without it).
    by_line_colour: Vec<GroupScore>,
}

pub(crate) fn eval_seg(a: EvalSegArgs) -> Result<()> {
    let (images, masks) = match (&a.data, &a.images, &a.masks) {
        (Some(d), _, _) => (d.join("images"), d.join("masks")),
        (None, Some(i), Some(m)) => (i.clone(), m.clone()),
        _ => bail!("give --data DIR (with images/ and masks/) or --images DIR --masks DIR"),
    };
    for d in [&images, &masks] {
        if !d.is_dir() {
            bail!("{}: not a folder (--data DIR needs images/ and masks/ in it)", d.display());
        }
    }
    let pairs = pair_files(&images, &masks)?;
    let groups = match &a.data {
        Some(d) => line_colour_groups(d)?,
        None => Default::default(),
    };
    let mut by_group: std::collections::BTreeMap<&'static str, (usize, Confusion)> = Default::default();
    // the images are unrelated: nothing is learned from one for the next
    let det = a.model.load()?.for_single_images();
    eprintln!("cavepi eval-seg: {} | {} image/mask pairs from {}", det.describe(), pairs.len(), images.display());
    std::fs::create_dir_all(&a.out).with_context(|| format!("cannot create {}", a.out.display()))?;
    let csv_path = a.out.join("eval-seg.csv");
    let mut csv = std::io::BufWriter::new(std::fs::File::create(&csv_path)?);
    writeln!(csv, "image,tp,fp,fn,tn,iou_caveline,iou_background,precision,recall")?;
    let pb = bar(pairs.len() as u64, "eval-seg", a.quiet);
    let mut total = Confusion::default();
    let opt = |v: Option<f64>| v.map_or(String::new(), |x| format!("{x:.5}"));
    for (ip, mp) in &pairs {
        let frame = load_rgb(ip)?;
        let truth = load_gray(mp)?;
        if (truth.width, truth.height) != (frame.width, frame.height) {
            bail!(
                "{} is {}x{} but its image {} is {}x{}",
                mp.display(),
                truth.width,
                truth.height,
                ip.display(),
                frame.width,
                frame.height
            );
        }
        let pred = det.mask(&frame, &mut StageMs::default()).with_context(|| ip.display().to_string())?;
        let c = Confusion::of(&pred, &truth);
        total.merge(&c);
        let stem = ip.file_stem().unwrap_or_default().to_string_lossy();
        if let Some(g) = groups.get(stem.as_ref()) {
            let e = by_group.entry(g).or_default();
            e.0 += 1;
            e.1.merge(&c);
        }
        let name = ip.file_name().unwrap_or_default().to_string_lossy();
        writeln!(
            csv,
            "{name},{},{},{},{},{},{},{},{}",
            c.tp,
            c.fp,
            c.fn_,
            c.tn,
            opt(c.iou_line()),
            opt(c.iou_background()),
            opt(c.precision()),
            opt(c.recall())
        )?;
        pb.inc(1);
    }
    pb.finish_and_clear();
    csv.flush()?;
    let s = EvalSummary {
        detector: det.describe(),
        images: pairs.len(),
        pixels: total.tp + total.fp + total.fn_ + total.tn,
        iou_background: total.iou_background(),
        iou_caveline: total.iou_line(),
        miou: total.miou(),
        precision_caveline: total.precision(),
        recall_caveline: total.recall(),
        totals: total,
        by_line_colour: by_group
            .iter()
            .map(|(g, (n, c))| GroupScore {
                group: g,
                images: *n,
                iou_caveline: c.iou_line(),
                precision_caveline: c.precision(),
                recall_caveline: c.recall(),
            })
            .collect(),
    };
    std::fs::write(a.out.join("eval-seg.json"), serde_json::to_string_pretty(&s)? + "\n")?;
    let f = |v: Option<f64>| v.map_or("-".to_string(), |x| format!("{:.4}", x));
    println!("| images | IoU background | IoU caveline | mIoU | precision | recall |");
    println!("|---:|---:|---:|---:|---:|---:|");
    println!(
        "| {} | {} | {} | {} | {} | {} |",
        s.images,
        f(s.iou_background),
        f(s.iou_caveline),
        f(s.miou),
        f(s.precision_caveline),
        f(s.recall_caveline)
    );
    if !s.by_line_colour.is_empty() {
        println!();
        println!("| line colour | images | IoU caveline | precision | recall |");
        println!("|---|---:|---:|---:|---:|");
        for g in &s.by_line_colour {
            let (i, p, r) = (f(g.iou_caveline), f(g.precision_caveline), f(g.recall_caveline));
            println!("| {} | {} | {i} | {p} | {r} |", g.group, g.images);
        }
    }
    println!("wrote {} and eval-seg.json", csv_path.display());
    Ok(())
}

// ---------------------------------------------------------------- bench

#[derive(clap::Args)]
pub(crate) struct BenchArgs {
    /// ONNX models to time (repeatable).
    #[arg(long = "model", required_unless_present = "classical")]
    models: Vec<PathBuf>,
    /// Also time the classical detectors (contrast and red).
    #[arg(long)]
    classical: bool,
    /// Backends, comma-separated.
    #[arg(long, default_value = "tract,onnxruntime", value_delimiter = ',')]
    backends: Vec<String>,
    /// Thread counts, comma-separated (default: 1 and all cores).
    #[arg(long, value_delimiter = ',')]
    threads: Vec<usize>,
    /// Frames to use (a folder of images); default: 4 frames rendered from the default world.
    #[arg(long)]
    frames: Option<PathBuf>,
    /// Timed runs per frame (after `--warmup` untimed ones).
    #[arg(long, default_value_t = 10)]
    repeat: usize,
    /// Untimed runs per frame first.
    #[arg(long, default_value_t = 3)]
    warmup: usize,
    /// The authors' Python pipeline to time side by side (e.g. tests/peers/reference_pipeline.py).
    #[arg(long)]
    peer: Option<PathBuf>,
    /// Python for --peer (default: $CAVEPI_PYTHON, else python3).
    #[arg(long)]
    python: Option<PathBuf>,
    /// Output folder: bench.json and frames/.
    #[arg(long, default_value = "runs/bench")]
    out: PathBuf,
    /// No progress bar.
    #[arg(long, short)]
    quiet: bool,
}

/// One row of the bench table.
#[derive(Debug, Clone, Serialize)]
pub(crate) struct BenchRow {
    pub model: String,
    pub backend: String,
    pub threads: usize,
    pub runs: usize,
    pub preprocess_ms: f64,
    pub inference_ms: f64,
    pub postprocess_ms: f64,
    pub total_ms: f64,
    pub fps: f64,
    pub load_s: f64,
    pub describe: String,
}

impl BenchRow {
    /// Time `det` on `frames` (`a.warmup` + `a.repeat` runs each) into a row.
    #[allow(clippy::too_many_arguments)]
    fn timed(
        model: String,
        backend: String,
        threads: usize,
        det: &Detector,
        frames: &[RgbImage],
        a: &BenchArgs,
        pb: &ProgressBar,
        load_s: f64,
    ) -> Result<Self> {
        let [p, i, q, total] = time_detector(det, frames, a.repeat, a.warmup, pb)?;
        Ok(BenchRow {
            model,
            backend,
            threads,
            runs: frames.len() * a.repeat,
            preprocess_ms: p,
            inference_ms: i,
            postprocess_ms: q,
            total_ms: total,
            fps: 1e3 / total,
            load_s,
            describe: det.describe(),
        })
    }
}

/// Frames for the bench: four poses along the default world's line, written as PNG.
fn render_bench_frames(dir: &Path) -> Result<()> {
    let world = cavepi_sim::world::World::load(cavepi_sim::world::DEFAULT_WORLD)?;
    let cam = cavepi_sim::runner::RunConfig::default().sensors.down_camera;
    std::fs::create_dir_all(dir)?;
    for k in 0..4 {
        let f = cavepi_sim::render::render_on_line(&world, &cam, (k as f64 + 0.3) / 4.0, 0.05, 0.2, Some(k + 1));
        save_rgb(&dir.join(format!("frame{k}.png")), &f.image)?;
    }
    Ok(())
}

fn python() -> PathBuf {
    std::env::var_os("CAVEPI_PYTHON").map(PathBuf::from).unwrap_or_else(|| "python3".into())
}

/// The peer's stage medians for `model` at `threads`.
fn run_peer(py: &Path, peer: &Path, model: &Path, frames: &Path, threads: usize, repeat: usize) -> Result<BenchRow> {
    let o = Command::new(py)
        .arg(peer)
        .arg("--model")
        .arg(model)
        .arg("--images")
        .arg(frames)
        .args(["--threads", &threads.to_string(), "--repeat", &(repeat + 3).to_string()])
        .output()
        .with_context(|| format!("cannot run {} {}", py.display(), peer.display()))?;
    if !o.status.success() {
        bail!("{} failed ({}): {}", peer.display(), o.status, String::from_utf8_lossy(&o.stderr).trim());
    }
    let text = String::from_utf8_lossy(&o.stdout);
    let line = text.lines().find(|l| l.starts_with("{\"summary\"")).context("the peer printed no summary line")?;
    let v: serde_json::Value = serde_json::from_str(line)?;
    let s = &v["summary"];
    let get = |k: &str| s[k]["median_ms"].as_f64().with_context(|| format!("peer summary has no {k}"));
    let total = get("total")?;
    Ok(BenchRow {
        model: model.display().to_string(),
        backend: "python (OpenCV + onnxruntime)".into(),
        threads,
        runs: s["total"]["n"].as_u64().unwrap_or(0) as usize,
        preprocess_ms: get("preprocess")?,
        inference_ms: get("inference")?,
        postprocess_ms: get("postprocess")?,
        total_ms: total,
        fps: 1e3 / total,
        load_s: f64::NAN,
        describe: format!("{} {}", peer.display(), s["versions"]),
    })
}

fn time_detector(
    det: &Detector,
    frames: &[RgbImage],
    repeat: usize,
    warmup: usize,
    pb: &ProgressBar,
) -> Result<[f64; 4]> {
    let contours = ContourConfig::default();
    let mut t = [Vec::new(), Vec::new(), Vec::new(), Vec::new()];
    for f in frames {
        for k in 0..warmup + repeat {
            let mut s = StageMs::default();
            let t0 = Instant::now();
            det.observe(f, &contours, 1.0, 0.0, &mut s)?;
            let total = ms(t0);
            if k >= warmup {
                t[0].push(s.preprocess);
                t[1].push(s.inference);
                t[2].push(s.postprocess);
                t[3].push(total);
            }
            pb.inc(1);
        }
    }
    Ok([median(&mut t[0]), median(&mut t[1]), median(&mut t[2]), median(&mut t[3])])
}

pub(crate) fn bench(a: BenchArgs) -> Result<()> {
    if a.repeat == 0 {
        bail!("--repeat must be at least 1");
    }
    let all = std::thread::available_parallelism().map_or(1, |n| n.get());
    let threads = if a.threads.is_empty() {
        if all > 1 {
            vec![1, all]
        } else {
            vec![1]
        }
    } else {
        a.threads.clone()
    };
    if threads.contains(&0) {
        bail!("--threads: every count must be at least 1");
    }
    let backends: Vec<Backend> = a.backends.iter().map(|b| b.parse()).collect::<std::result::Result<_, _>>()?;
    std::fs::create_dir_all(&a.out).with_context(|| format!("cannot create {}", a.out.display()))?;
    let frames_dir = match &a.frames {
        Some(d) => d.clone(),
        None => {
            let d = a.out.join("frames");
            render_bench_frames(&d)?;
            d
        }
    };
    let frames: Vec<RgbImage> = expand_inputs(std::slice::from_ref(&frames_dir))?
        .iter()
        .map(|i| match i {
            Input::Image(p) => load_rgb(p).map_err(anyhow::Error::from),
            Input::Video(p) => bail!("{}: bench takes image folders", p.display()),
        })
        .collect::<Result<_>>()?;
    let configs = a.models.len() * backends.len() * threads.len() + 2 * a.classical as usize;
    let pb = bar((configs * frames.len() * (a.repeat + a.warmup)) as u64, "bench", a.quiet);
    let mut rows = Vec::new();
    for m in &a.models {
        for &b in &backends {
            for &n in &threads {
                let t0 = Instant::now();
                let det = load_network(m, b, Some(n), &Requested::default())?;
                let load_s = t0.elapsed().as_secs_f64();
                rows.push(BenchRow::timed(m.display().to_string(), b.to_string(), n, &det, &frames, &a, &pb, load_s)?);
            }
        }
    }
    if a.classical {
        for kind in [ClassicalKind::Contrast, ClassicalKind::Red] {
            let det = Detector::Classical(ClassicalDetector { kind, ..Default::default() });
            let name = format!("classical {}", kind.name());
            rows.push(BenchRow::timed(name, "cavepi".into(), 1, &det, &frames, &a, &pb, 0.0)?);
        }
    }
    pb.finish_and_clear();
    if let Some(peer) = &a.peer {
        let py = a.python.clone().unwrap_or_else(python);
        for m in &a.models {
            for &n in &threads {
                eprintln!("peer: {} --threads {n}", peer.display());
                rows.push(run_peer(&py, peer, m, &frames_dir, n, a.repeat.max(10))?);
            }
        }
    }
    println!(
        "frames: {} from {} ({}x{}), {} timed runs each after {} warm-up",
        frames.len(),
        frames_dir.display(),
        frames[0].width,
        frames[0].height,
        a.repeat,
        a.warmup
    );
    println!("| model | backend | threads | preprocess ms | inference ms | postprocess ms | total ms | fps |");
    println!("|---|---|---:|---:|---:|---:|---:|---:|");
    for r in &rows {
        let name = Path::new(&r.model).file_name().map_or(r.model.clone(), |f| f.to_string_lossy().to_string());
        println!(
            "| {name} | {} | {} | {:.2} | {:.2} | {:.2} | {:.2} | {:.1} |",
            r.backend, r.threads, r.preprocess_ms, r.inference_ms, r.postprocess_ms, r.total_ms, r.fps
        );
    }
    let json = serde_json::json!({
        "frames": frames_dir.display().to_string(),
        "n_frames": frames.len(),
        "repeat": a.repeat,
        "warmup": a.warmup,
        "machine_threads": all,
        "rows": rows,
    });
    std::fs::write(a.out.join("bench.json"), serde_json::to_string_pretty(&json)? + "\n")?;
    println!("wrote {}", a.out.join("bench.json").display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn line_colours_fall_into_their_groups() {
        // the data set's palette, the twin's red lines, the gold line of spring-gold
        let want = [
            ([235, 235, 225], "white"),
            ([225, 195, 40], "yellow"),
            ([250, 200, 40], "yellow"),
            ([235, 120, 30], "orange"),
            ([225, 110, 150], "pink"),
            ([150, 25, 30], "red"),
            ([210, 30, 30], "red"),
            ([250, 40, 20], "red"),
            ([90, 90, 85], "other"),
            ([30, 60, 200], "other"),
            ([0, 0, 0], "other"),
        ];
        for (rgb, g) in want {
            assert_eq!(colour_group(rgb), g, "{rgb:?}");
        }
        // the palette's +-20 jitter keeps each colour in its group
        for (base, g) in [([235, 235, 225], "white"), ([225, 195, 40], "yellow"), ([235, 120, 30], "orange")] {
            for d in [-20i32, 20] {
                for k in 0..3 {
                    let mut c = base.map(|v: i32| v);
                    c[k] = (c[k] + d).clamp(0, 255);
                    assert_eq!(colour_group(c.map(|v| v as u8)), g, "{c:?}");
                }
            }
        }
    }

    #[test]
    fn ffmpeg_size_is_parsed() {
        let s = "Input #0, avi, from 'a.avi':\n  Stream #0:0: Video: mjpeg (Baseline) (MJPG / 0x47504A4D), yuvj420p(pc, bt470bg/unknown/unknown), 640x480 [SAR 1:1 DAR 4:3], 30 fps";
        assert_eq!(parse_ffmpeg_size(s), Some((640, 480)));
        assert_eq!(parse_ffmpeg_size("Stream #0:0: Audio: aac, 44100 Hz"), None);
    }

    #[test]
    fn median_even_and_odd() {
        assert_eq!(median(&mut [3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&mut [4.0, 1.0, 2.0, 3.0]), 2.5);
        assert!(median(&mut []).is_nan());
    }
}
