//! `cavepi eval-seg`: a detector's masks scored against the truth of a labelled folder
//! (images/ and masks/, as `cavepi dataset` writes): per-image counts in eval-seg.csv, the
//! totals and the scores by line colour in eval-seg.json.

use crate::perception::{bar, ModelArgs};
use anyhow::{bail, Context, Result};
use cavepi_eval::confusion::Confusion;
use cavepi_eval::images::{load_gray, load_rgb};
use cavepi_eval::video::list_images;
use cavepi_onnx::detector::StageMs;
use serde::Serialize;
use std::io::Write;
use std::path::{Path, PathBuf};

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
    let imgs = list_images(images)?;
    if imgs.is_empty() {
        bail!("{}: no images (.png, .jpg)", images.display());
    }
    let mut by_stem = std::collections::HashMap::new();
    for m in list_images(masks)? {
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
}
