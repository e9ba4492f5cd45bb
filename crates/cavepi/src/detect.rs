//! `cavepi detect`: the detector and the planner on images, folders of images and videos:
//! one line of detections.jsonl per frame, with its masks and overlays, and the median time
//! of each stage.

use crate::perception::{bar, median, ModelArgs};
use anyhow::{bail, Context, Result};
use cavepi_control::planner::{Planner, PlannerConfig, PlannerKind};
use cavepi_core::messages::{Guidance, RgbImage};
use cavepi_eval::images::{load_rgb, save_gray, save_rgb};
use cavepi_eval::overlay::{detection_overlay, OverlayStyle};
use cavepi_eval::video::{expand_inputs, Input, VideoFrames};
use cavepi_onnx::detector::{ms_since, StageMs};
use cavepi_perception::pipeline::ContourConfig;
use serde::Serialize;
use std::io::Write;
use std::path::PathBuf;
use std::time::Instant;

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
        t.planner = ms_since(t0);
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
                process(stem, frame, ms_since(t0), &mut jsonl)?;
                pb.inc(1);
            }
            Input::Video(p) => {
                let mut v = VideoFrames::open(p)?;
                let stem = p.file_stem().map(|s| s.to_string_lossy().to_string()).unwrap_or_else(|| "video".into());
                let mut k = 0usize;
                loop {
                    let t0 = Instant::now();
                    let Some(frame) = v.next_frame()? else { break };
                    process(format!("{stem}_{k:06}"), frame, ms_since(t0), &mut jsonl)?;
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

/// Peak resident memory of this process (VmHWM), MB; None off Linux.
fn peak_rss_mb() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}
