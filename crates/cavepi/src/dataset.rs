//! `cavepi dataset`: labelled down-camera images from the twin with the physical camera
//! model (docs/rendering.md), for training and scoring segmenters; the images are
//! `cavepi_sim::dataset`'s, this is the command line and the progress bar.

use anyhow::{Context, Result};
use cavepi_sim::dataset::{DatasetSpec, Split};
use std::path::{Path, PathBuf};

#[derive(clap::Args)]
pub(crate) struct DatasetArgs {
    /// Output folder (images/, masks/, classes/, meta.jsonl).
    #[arg(long)]
    out: PathBuf,
    /// Number of images.
    #[arg(long)]
    count: usize,
    /// Seed: the same seed, split and count give byte-identical files.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Worlds to sample, comma-separated built-in names or TOML files (default: every built-in world).
    #[arg(long, value_delimiter = ',')]
    worlds: Vec<String>,
    /// Image size WxH.
    #[arg(long, default_value = "640x480", value_name = "WxH")]
    size: String,
    /// `train`, `val` (the same conditions, other draws) or `challenge` (dark, turbid, strong
    /// backscatter, dense snow, high gain, motion blur).
    #[arg(long, default_value = "train")]
    split: String,
    /// Fraction of the images with decoys: roots, moss and tank edges painted a line-like
    /// red (docs/rendering.md), 0 to 1. The images without are those of `--decoys 0`.
    #[arg(long, value_name = "FRACTION", default_value_t = 0.0)]
    decoys: f64,
    /// Fraction of the images in which the line takes another colour of cave line (white,
    /// yellow, orange, pink or a darker red; docs/rendering.md), 0 to 1, so that a segmenter
    /// cannot tell the line by its red alone. The images without are those of `--line-colours 0`.
    #[arg(long, value_name = "FRACTION", default_value_t = 0.0)]
    line_colours: f64,
    /// No progress bar.
    #[arg(long, short)]
    quiet: bool,
}

pub(crate) fn dataset(a: DatasetArgs) -> Result<()> {
    let split = Split::from_name(&a.split)
        .with_context(|| format!("--split {}: expected `train`, `val` or `challenge`", a.split))?;
    let wh = cavepi_onnx::metadata::parse_size_wh(&a.size)
        .with_context(|| format!("--size {}: expected WxH, e.g. 256x256", a.size))?;
    // parse_size_wh gives [height, width]
    let spec = DatasetSpec {
        count: a.count,
        seed: a.seed,
        split,
        worlds: a.worlds,
        width_px: wh[1] as u32,
        height_px: wh[0] as u32,
        decoy_frac: a.decoys,
        line_colour_frac: a.line_colours,
    };
    generate(&spec, &a.out, a.quiet)
}

/// Write the data set `spec` into `out` with a progress bar (none when `quiet`) and a line
/// of counts at the end.
pub(crate) fn generate(spec: &DatasetSpec, out: &Path, quiet: bool) -> Result<()> {
    let pb = crate::perception::bar(spec.count as u64, "dataset", quiet);
    let t0 = std::time::Instant::now();
    let s = cavepi_sim::dataset::generate(spec, out, &|| pb.inc(1))?;
    pb.finish_and_clear();
    let dt = t0.elapsed().as_secs_f64();
    println!(
        "wrote {} {} images {}x{} ({} away from the line, {} with markers or distractors, {} with decoys) to {} in {:.1} s ({:.1} images/s)",
        s.images,
        spec.split.name(),
        spec.width_px,
        spec.height_px,
        s.away,
        s.distractors,
        s.decoys,
        out.display(),
        dt,
        s.images as f64 / dt
    );
    Ok(())
}
