//! `cavepi bench`: the perception chain timed per stage for each model, backend and thread
//! count (and the classical detectors, and the authors' Python pipeline side by side): a
//! table and bench.json.

use crate::perception::{bar, median};
use anyhow::{bail, Context, Result};
use cavepi_core::messages::RgbImage;
use cavepi_eval::images::{load_rgb, save_rgb};
use cavepi_eval::video::{expand_inputs, Input};
use cavepi_onnx::detector::{ms_since, Detector, StageMs};
use cavepi_onnx::metadata::Requested;
use cavepi_onnx::Backend;
use cavepi_perception::pipeline::ContourConfig;
use cavepi_perception::ClassicalKind;
use indicatif::ProgressBar;
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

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
            let total = ms_since(t0);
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
                let det = Detector::load_network(m, b, Some(n), &Requested::default())?;
                let load_s = t0.elapsed().as_secs_f64();
                rows.push(BenchRow::timed(m.display().to_string(), b.to_string(), n, &det, &frames, &a, &pb, load_s)?);
            }
        }
    }
    if a.classical {
        for kind in [ClassicalKind::Contrast, ClassicalKind::Red] {
            let det = Detector::classical(kind);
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
