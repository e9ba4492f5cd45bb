//! `cavepi train`: fit a segmentation network on labelled folders or on twin data, validate
//! every epoch, checkpoint, and export the best epoch as ONNX for the runtime
//! (docs/training.md). The loop, the model and the export live in `cavepi-train`; this is
//! the glue: flags, data, the progress bar and the summary.

use anyhow::{bail, Context, Result};
use cavepi_onnx::detector::{shipped_file, DEFAULT_MODEL, DEFAULT_MODEL_CHECKPOINT};
use cavepi_sim::dataset::{DatasetSpec, Split};
use cavepi_train::data::{load_folders, ChannelOrder, Normalize};
use cavepi_train::loss::{class_weights, LossKind};
use cavepi_train::{fit, Event, RunFiles, SegData, TrainConfig, Trainer};
use indicatif::{ProgressBar, ProgressStyle};
use std::path::{Path, PathBuf};

#[derive(clap::Args)]
pub(crate) struct TrainArgs {
    /// Training data: folders with images/ and masks/ (mask pixels > 0 = caveline; other
    /// layouts: docs/training.md), comma-separated.
    #[arg(long, value_delimiter = ',', conflicts_with = "synthetic")]
    data: Vec<PathBuf>,
    /// Train on N images rendered by the twin (`cavepi dataset`, train split) instead, and
    /// validate on N/10 (at least 8) of its val split. Written to RUN_DIR/data and reused.
    #[arg(long, value_name = "N")]
    synthetic: Option<usize>,
    /// With --synthetic, also train on M images of the twin's `challenge` split (dark, turbid,
    /// distractors) rendered with the same data seed; score on a challenge split of another seed.
    #[arg(long, value_name = "M", requires = "synthetic")]
    synthetic_challenge: Option<usize>,
    /// Worlds for --synthetic, comma-separated (default: every built-in world).
    #[arg(long, value_delimiter = ',', requires = "synthetic")]
    worlds: Vec<String>,
    /// Seed of the --synthetic data (the training seed is --seed).
    #[arg(long, default_value_t = 1)]
    data_seed: u64,
    /// Validation folders (default: every 10th sample of --data is held out).
    #[arg(long, value_delimiter = ',')]
    val: Vec<PathBuf>,
    /// Architecture: `lite` (ours, for Raspberry Pi 5-class CPUs; sizes multiples of 8) or
    /// `deeplabv3-mnv3l` (the paper's: torchvision's DeepLabV3 on MobileNetV3-Large, 11.0 M
    /// parameters; sizes multiples of 16).
    #[arg(long, default_value = "lite")]
    arch: String,
    /// Epochs in total (the paper: at most 50) [default: 50, or the checkpoint's with --resume].
    #[arg(long)]
    epochs: Option<usize>,
    /// Batch size [default: 8].
    #[arg(long)]
    batch: Option<usize>,
    /// Network input: N (square) or WxH, multiples of 8 [default: 256].
    #[arg(long)]
    size: Option<String>,
    /// Loss: `ce` (the paper's), `wce` (class-weighted from the data), `dice`, `ce+dice` [default: ce].
    #[arg(long)]
    loss: Option<String>,
    /// Adam's initial learning rate (cosine schedule, T_max 20 epochs) [default: 0.001].
    #[arg(long)]
    lr: Option<f64>,
    /// Half period of the cosine schedule in epochs (the paper: 20; a run shorter than 20 epochs
    /// that should end annealed sets it to --epochs) [default: 20].
    #[arg(long)]
    t_max: Option<usize>,
    /// Seed of the weights, shuffles and augmentation [default: 1].
    #[arg(long)]
    seed: Option<u64>,
    /// Input normalisation written into the model: `paper` ((2/255) p - 1, the authors' deployed
    /// contract) or `imagenet` [default: paper].
    #[arg(long)]
    normalize: Option<String>,
    /// Input colour order written into the model: `bgr` (the authors') or `rgb` [default: bgr].
    #[arg(long)]
    channel_order: Option<String>,
    /// No augmentation.
    #[arg(long)]
    no_augment: bool,
    /// Train on random N x N (or WxH) windows of the augmented samples: steps about
    /// (size / crop)^2 times cheaper for the same number of samples. Multiples of 8 (16 for
    /// deeplabv3-mnv3l), at most --size; validation and the export stay at --size [default: none].
    #[arg(long, value_name = "N")]
    crop: Option<String>,
    /// After training, choose the decision bias on the caveline logit that maximises the
    /// validation caveline IoU (grid -3.0 to 3.0, step 0.1) and bake it into the export
    /// (the default).
    #[arg(long, overrides_with = "no_calibrate_bias")]
    calibrate_bias: bool,
    /// Export the best epoch's logits unchanged (no decision-bias calibration).
    #[arg(long, overrides_with = "calibrate_bias")]
    no_calibrate_bias: bool,
    /// Start from the weights of a checkpoint (a run's best.safetensors, or `default`: the
    /// shipped model's, models/lite-default.safetensors) with a fresh optimiser and schedule:
    /// fine-tuning. Its architecture, input size and input convention are kept unless the flags
    /// say otherwise.
    #[arg(long, value_name = "CKPT", conflicts_with = "resume")]
    init: Option<PathBuf>,
    /// Continue from a checkpoint (RUN_DIR/last.safetensors); its configuration is used, and
    /// --epochs may extend it.
    #[arg(long, value_name = "CKPT")]
    resume: Option<PathBuf>,
    /// The exported model.
    #[arg(long, default_value = "model.onnx")]
    out: PathBuf,
    /// Checkpoints, metrics.csv / metrics.json, curve.png [default: runs/train-<seed>, which
    /// must not hold another run's checkpoints; a folder given here is overwritten].
    #[arg(long)]
    run_dir: Option<PathBuf>,
    /// No progress bar.
    #[arg(long, short)]
    quiet: bool,
}

fn parse_size(s: &str) -> Result<[usize; 2]> {
    let s = s.trim();
    if let Ok(n) = s.parse::<usize>() {
        return Ok([n, n]);
    }
    cavepi_onnx::metadata::parse_size_wh(s)
        .with_context(|| format!("--size {s}: expected N or WxH, e.g. 256 or 320x256"))
}

/// `base` with the flags given applied.
fn apply_flags(base: TrainConfig, a: &TrainArgs) -> Result<TrainConfig> {
    let mut c = base;
    if !cavepi_train::net::ARCHS.contains(&a.arch.as_str()) {
        bail!("--arch {}: expected one of {}", a.arch, cavepi_train::net::ARCHS.join(", "));
    }
    c.arch = a.arch.clone();
    if let Some(e) = a.epochs {
        c.epochs = e;
    }
    if let Some(b) = a.batch {
        c.batch = b;
    }
    if let Some(s) = &a.size {
        c.hw = parse_size(s)?;
    }
    if let Some(s) = &a.crop {
        c.crop = Some(parse_size(s).map_err(|e| anyhow::anyhow!("--crop: {e:#}"))?);
    }
    if let Some(l) = &a.loss {
        c.loss = l.parse().map_err(|e| anyhow::anyhow!("--loss: {e}"))?;
    }
    if let Some(lr) = a.lr {
        c.schedule.base_lr = lr;
    }
    if let Some(t) = a.t_max {
        if t == 0 {
            bail!("--t-max 0: expected a half period of at least 1 epoch");
        }
        c.schedule.t_max = t;
    }
    if let Some(s) = a.seed {
        c.seed = s;
    }
    if a.no_augment {
        c.augment.geometric = false;
        c.augment.photometric = false;
    }
    let mut input = c.input;
    if let Some(n) = &a.normalize {
        input.normalize = match n.as_str() {
            "imagenet" => Normalize::ImageNet,
            "paper" => Normalize::Paper,
            o => bail!("--normalize {o}: expected `imagenet` or `paper`"),
        };
    }
    if let Some(o) = &a.channel_order {
        input.channel_order = match o.as_str() {
            "rgb" => ChannelOrder::Rgb,
            "bgr" => ChannelOrder::Bgr,
            o => bail!("--channel-order {o}: expected `rgb` or `bgr`"),
        };
    }
    c.input = input;
    c.validate()?;
    Ok(c)
}

/// With --resume, flags that would change the checkpoint's run are refused rather than
/// silently ignored (repeating the original command's flags is fine; --epochs may change).
fn check_resume_flags(ck: &TrainConfig, a: &TrainArgs) -> Result<()> {
    let want = apply_flags(ck.clone(), a)?;
    let same_loss = match (want.loss, ck.loss) {
        // wce's weights come from the data: the flag names the kind only
        (LossKind::WeightedCe(_), LossKind::WeightedCe(_)) => true,
        (x, y) => x == y,
    };
    let differ: Vec<&str> = [
        (want.batch != ck.batch, "--batch"),
        (want.hw != ck.hw, "--size"),
        (!same_loss, "--loss"),
        (want.schedule != ck.schedule, "--lr/--t-max"),
        (want.seed != ck.seed, "--seed"),
        (want.input != ck.input, "--normalize/--channel-order"),
        (want.augment != ck.augment, "--no-augment"),
        (want.crop != ck.crop, "--crop"),
    ]
    .into_iter()
    .filter_map(|(d, n)| d.then_some(n))
    .collect();
    if !differ.is_empty() {
        bail!(
            "--resume continues the checkpoint's configuration ({}); drop {} (only --epochs may change)",
            describe(ck),
            differ.join(", ")
        );
    }
    Ok(())
}

/// Render a split of twin data into `dir` (reused when its stamp matches).
fn synthetic(dir: &Path, count: usize, seed: u64, split: Split, worlds: &[String], hw: [usize; 2]) -> Result<()> {
    let stamp = dir.join("synthetic.json");
    let want = serde_json::json!({ "count": count, "seed": seed, "split": split.name(), "worlds": worlds, "size": [hw[1], hw[0]] });
    if std::fs::read_to_string(&stamp).ok().and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
        == Some(want.clone())
    {
        eprintln!("reusing {} data in {}", split.name(), dir.display());
        return Ok(());
    }
    let spec = DatasetSpec {
        count,
        seed,
        split,
        worlds: worlds.to_vec(),
        width_px: hw[1] as u32,
        height_px: hw[0] as u32,
        decoy_frac: 0.0,
        line_colour_frac: 0.0,
    };
    crate::dataset::generate(&spec, dir, false)?;
    std::fs::write(&stamp, want.to_string()).with_context(|| format!("cannot write {}", stamp.display()))?;
    Ok(())
}

/// A fine-tuning run from `path`: one of our checkpoints (its architecture, size and input
/// convention are the defaults), or for `--arch deeplabv3-mnv3l` torchvision weights, as a
/// state dict in safetensors or an ONNX export with folded batch norms.
fn init_trainer(path: &Path, a: &TrainArgs, device: &cavepi_train::Device) -> Result<Trainer> {
    use cavepi_train::deeplab::DeepLab;
    use cavepi_train::net::Net;
    let is_onnx = path.extension().is_some_and(|e| e.eq_ignore_ascii_case("onnx"));
    if a.arch == cavepi_train::deeplab::ARCH && is_onnx {
        let net = DeepLab::from_onnx(path, device).with_context(|| format!("--init {}", path.display()))?;
        eprintln!("initialised from torchvision ONNX weights {}", path.display());
        return Ok(Trainer::with_net(apply_flags(TrainConfig::paper(), a)?, Net::DeepLab(Box::new(net)))?);
    }
    let ck = match cavepi_train::checkpoint::load(path, device) {
        Ok(ck) => ck,
        Err(e) if a.arch == cavepi_train::deeplab::ARCH => {
            let net = DeepLab::from_safetensors(path, device).with_context(|| {
                format!("--init {}: neither a cavepi checkpoint ({e}) nor a torchvision state dict", path.display())
            })?;
            eprintln!("initialised from the torchvision state dict {}", path.display());
            return Ok(Trainer::with_net(apply_flags(TrainConfig::paper(), a)?, Net::DeepLab(Box::new(net)))?);
        }
        Err(e) => return Err(e).with_context(|| format!("--init {}", path.display())),
    };
    let base = TrainConfig {
        arch: ck.config.arch.clone(),
        hw: ck.config.hw,
        input: ck.config.input,
        deeplab: ck.config.deeplab,
        ..TrainConfig::paper()
    };
    let cfg = apply_flags(base, a)?;
    if cfg.arch != ck.config.arch {
        bail!("--init {}: a {} network, but --arch {}", path.display(), ck.config.arch, cfg.arch);
    }
    eprintln!("initialised from {} (after epoch {} of its run)", path.display(), ck.next_epoch);
    Ok(Trainer::with_net(cfg, ck.net)?)
}

fn describe(c: &TrainConfig) -> String {
    let crop = c.crop.map(|[h, w]| format!(" (random {w}x{h} crops)")).unwrap_or_default();
    format!(
        "arch {}, {} epochs, batch {}, input {}x{}{crop}, loss {}, Adam lr {} cosine T_max {} (eta_min {}), seed {}, \
         augment {}, normalise {} {}",
        c.arch,
        c.epochs,
        c.batch,
        c.hw[1],
        c.hw[0],
        c.loss,
        c.schedule.base_lr,
        c.schedule.t_max,
        c.schedule.eta_min,
        c.seed,
        if c.augment.geometric || c.augment.photometric { "on" } else { "off" },
        c.input.normalize.name(),
        c.input.channel_order.name()
    )
}

/// `runs/train-<seed>`, unless it holds another run's checkpoints: a second run with the same
/// seed would overwrite them, so that is refused (resuming from them is not).
fn default_run_dir(seed: u64, resume: Option<&Path>) -> Result<PathBuf> {
    let dir = PathBuf::from(format!("runs/train-{seed}"));
    let last = dir.join("last.safetensors");
    if !last.exists() {
        return Ok(dir);
    }
    let same = |p: &Path| std::fs::canonicalize(p).ok();
    let resuming_it = resume.and_then(|r| same(r)?.parent().map(Path::to_path_buf)) == same(&dir);
    if resuming_it {
        return Ok(dir);
    }
    bail!(
        "{} holds an earlier run's checkpoints and this run would overwrite them: give --run-dir DIR \
         (a new folder, or this one to overwrite it), or --resume {} to continue it",
        dir.display(),
        last.display()
    )
}

pub(crate) fn train(a: TrainArgs) -> Result<()> {
    if a.data.is_empty() && a.synthetic.is_none() {
        bail!("give training data: --data DIR[,DIR...] or --synthetic N");
    }
    if let Some(n) = a.synthetic {
        if !(8..=1_000_000).contains(&n) {
            bail!("--synthetic {n}: expected 8 to 1000000 images");
        }
    }
    let device = cavepi_train::Device::Cpu;
    let mut trainer = match &a.resume {
        Some(ck) => {
            let mut t = Trainer::resume(ck, &device)?;
            check_resume_flags(&t.config, &a)?;
            if let Some(e) = a.epochs {
                t.config.epochs = e;
            }
            t.config.validate()?;
            eprintln!("resuming {} at epoch {} of {}", ck.display(), t.next_epoch, t.config.epochs);
            t
        }
        None => match &a.init {
            Some(init) => {
                let path = if init == Path::new(DEFAULT_MODEL) {
                    shipped_file(DEFAULT_MODEL_CHECKPOINT)?
                } else {
                    init.clone()
                };
                init_trainer(&path, &a, &device)?
            }
            None => Trainer::new(apply_flags(TrainConfig::paper(), &a)?, &device)?,
        },
    };
    let cfg = trainer.config.clone();
    let run_dir = match &a.run_dir {
        Some(d) => d.clone(),
        None => default_run_dir(cfg.seed, a.resume.as_deref())?,
    };
    let t_data = std::time::Instant::now();
    let (train_data, val_data, data_desc) = match a.synthetic {
        Some(n) => {
            let (td, vd) = (run_dir.join("data/train"), run_dir.join("data/val"));
            let nv = (n / 10).max(8);
            synthetic(&td, n, a.data_seed, Split::Train, &a.worlds, cfg.hw)?;
            synthetic(&vd, nv, a.data_seed, Split::Val, &a.worlds, cfg.hw)?;
            let mut train_dirs = vec![td];
            let mut desc = format!("synthetic {n}");
            if let Some(m) = a.synthetic_challenge.filter(|&m| m > 0) {
                let cd = run_dir.join("data/challenge");
                synthetic(&cd, m, a.data_seed, Split::Challenge, &a.worlds, cfg.hw)?;
                train_dirs.push(cd);
                desc = format!("{desc} + challenge {m}");
            }
            let val = if a.val.is_empty() { load_folders(&[vd], cfg.hw)? } else { load_folders(&a.val, cfg.hw)? };
            let worlds = if a.worlds.is_empty() { "all built-in worlds".to_string() } else { a.worlds.join(",") };
            (load_folders(&train_dirs, cfg.hw)?, val, format!("{desc} (data seed {}, {worlds})", a.data_seed))
        }
        None => {
            let all = load_folders(&a.data, cfg.hw)?;
            let desc = a.data.iter().map(|d| d.display().to_string()).collect::<Vec<_>>().join(",");
            if a.val.is_empty() {
                if all.len() < 2 {
                    bail!(
                        "{desc}: {} sample(s); give at least 2 (every 10th is held out for validation) or --val",
                        all.len()
                    );
                }
                let k = if all.len() >= 20 { 10 } else { 2 };
                let (t, v) = all.split_every(k);
                (t, v, format!("{desc} (every 10th held out for validation)"))
            } else {
                (all, load_folders(&a.val, cfg.hw)?, desc)
            }
        }
    };
    if let LossKind::WeightedCe(w) = trainer.config.loss {
        if a.resume.is_none() && w == [1.0, 1.0] {
            trainer.config.loss = LossKind::WeightedCe(class_weights(train_data.line_fraction()));
        }
    }
    let cfg = trainer.config.clone();
    // the model's provenance names the weights a fine-tuning run started from
    let data_desc = match &a.init {
        Some(p) => format!("{data_desc}; initialised from {}", p.display()),
        None => data_desc,
    };
    println!("train: {}", describe(&cfg));
    println!(
        "data: {data_desc}: {} training, {} validation samples ({:.2} % caveline pixels), loaded in {:.1} s",
        train_data.len(),
        val_data.len(),
        100.0 * train_data.line_fraction(),
        t_data.elapsed().as_secs_f64()
    );
    println!(
        "run: {} (checkpoints, metrics.csv, metrics.json, curve.png); model -> {}",
        run_dir.display(),
        a.out.display()
    );
    let files = RunFiles { dir: run_dir.clone() };
    let t0 = std::time::Instant::now();
    run_with_progress(&mut trainer, &train_data, &val_data, &files, a.quiet)?;
    let train_s = t0.elapsed().as_secs_f64();
    let best = trainer.history.iter().max_by(|x, y| x.val_miou.total_cmp(&y.val_miou));
    if let Some(b) = best {
        println!(
            "best epoch {}: val mIoU {:.4} (caveline IoU {:.4}, background {:.4}); trained in {:.1} s",
            b.epoch, b.val_miou, b.val_iou_caveline, b.val_iou_background, train_s
        );
    }
    export_best(&trainer, &files, &a.out, &data_desc, (!a.no_calibrate_bias).then_some(&val_data))?;
    println!("wrote {}", a.out.display());
    Ok(())
}

fn run_with_progress(t: &mut Trainer, train: &SegData, val: &SegData, files: &RunFiles, quiet: bool) -> Result<()> {
    let steps = train.len().div_ceil(t.config.batch) as u64;
    let total = (t.config.epochs.saturating_sub(t.next_epoch)) as u64 * steps;
    let pb = if quiet { ProgressBar::hidden() } else { ProgressBar::new(total) };
    pb.set_style(
        ProgressStyle::with_template("{spinner} train [{elapsed_precise}] {bar:30} {pos}/{len} {msg} (eta {eta})")
            .expect("template")
            .progress_chars("=> "),
    );
    let mut last_miou = f64::NAN;
    let mut run_loss = f64::NAN;
    fit(t, train, val, files, &mut |e| match e {
        Event::Step { epoch, loss, .. } => {
            run_loss = if run_loss.is_finite() { 0.9 * run_loss + 0.1 * loss } else { loss };
            pb.set_message(format!("epoch {epoch} loss {run_loss:.4} val mIoU {last_miou:.4}"));
            pb.inc(1);
        }
        Event::Epoch(r) => {
            last_miou = r.val_miou;
            let line = format!(
                "epoch {:>3}  lr {:.2e}  train loss {:.4}  val loss {:.4}  IoU line {:.4}  mIoU {:.4}  ({:.1} s)",
                r.epoch, r.lr, r.train_loss, r.val_loss, r.val_iou_caveline, r.val_miou, r.seconds
            );
            // a hidden bar prints nothing: the epoch lines still go out with --quiet
            if quiet {
                println!("{line}");
            } else {
                pb.println(line);
            }
        }
    })?;
    pb.finish_and_clear();
    Ok(())
}

/// Export the best checkpoint (or the last one if none was better) to `out`; with `calibrate`
/// (the validation data), the decision bias chosen on it is baked in, printed, written to
/// RUN_DIR/calibration.json and into the model's metadata.
fn export_best(t: &Trainer, files: &RunFiles, out: &Path, data: &str, calibrate: Option<&SegData>) -> Result<()> {
    let best_path = files.best();
    let src = if best_path.is_file() { best_path } else { files.last() };
    let mut ck = Trainer::resume(&src, t.net.device())?;
    let best = ck.history.last().copied();
    let mut extra = vec![
        ("cavepi.train.data".to_string(), data.to_string()),
        ("cavepi.train.config".to_string(), serde_json::to_string(&ck.config)?),
        ("cavepi.train.checkpoint".to_string(), src.display().to_string()),
    ];
    if let Some(b) = best {
        extra.push(("cavepi.train.epoch".into(), b.epoch.to_string()));
        extra.push(("cavepi.train.val_miou".into(), format!("{:.4}", b.val_miou)));
        extra.push(("cavepi.train.val_iou_caveline".into(), format!("{:.4}", b.val_iou_caveline)));
    }
    let delta = match calibrate {
        Some(val) => {
            let cal = ck.calibrate_bias(val, &cavepi_train::calibrate::bias_grid())?;
            let (before, after) = (cal.iou_caveline_before(), cal.iou_caveline_after());
            println!(
                "decision bias {:+.1} on the caveline logit (chosen on {} validation samples): val caveline IoU \
                 {before:.4} -> {after:.4}, mIoU {:.4} -> {:.4}",
                cal.delta,
                val.len(),
                cal.before.miou().unwrap_or(0.0),
                cal.after.miou().unwrap_or(0.0)
            );
            let path = files.calibration();
            let mut record = cal.to_json();
            record["checkpoint"] = serde_json::json!(src.display().to_string());
            record["val_samples"] = serde_json::json!(val.len());
            std::fs::write(&path, serde_json::to_string_pretty(&record)?)
                .with_context(|| format!("cannot write {}", path.display()))?;
            extra.push(("cavepi.train.val_iou_caveline_calibrated".into(), format!("{after:.4}")));
            extra.push(("cavepi.train.val_miou_calibrated".into(), format!("{:.4}", cal.after.miou().unwrap_or(0.0))));
            Some(cal.delta)
        }
        None => None,
    };
    let bytes = cavepi_train::export::export_onnx_biased(&ck.net, ck.config.hw, &ck.config.input, &extra, delta)?;
    if let Some(d) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(d).with_context(|| format!("cannot create {}", d.display()))?;
    }
    std::fs::write(out, bytes).with_context(|| format!("cannot write {}", out.display()))?;
    Ok(())
}
