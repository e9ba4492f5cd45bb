//! The training loop: epochs of shuffled, augmented batches, validation every epoch, best and
//! last checkpoints, the metrics log and the training curve.
//!
//! Determinism: the initial weights come from `seed`, the shuffle of epoch `e` from
//! `(seed, e)`, every augmentation (and the random crop window) from `(seed, e, sample)`;
//! candle's CPU kernels reduce in a fixed order for a given thread count. So two runs with the
//! same seed, data and thread count give the same weights bit for bit, and a run resumed from
//! the checkpoint of epoch `e` is the same as one that never stopped.
//!
//! With [`TrainConfig::crop`], training batches are random windows of the samples; validation
//! ([`Trainer::evaluate`]) and the decision-bias calibration ([`Trainer::calibrate_bias`]) run on
//! whole samples.
//!
//! Progress is pushed to the caller through [`Event`]s; the loop itself prints nothing.

use std::io::Write;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::augment::Augment;
use crate::calibrate::{BiasSweep, Calibration};
use crate::checkpoint;
use crate::data::{InputConvention, SegData};
use crate::deeplab::DeepLabConfig;
use crate::error::{Error, Result};
use crate::loss::{loss, AddLogits, Confusion, LossKind};
use crate::net::{size_multiple, Net};
use crate::optim::Adam;
use crate::schedule::CosineAnnealing;

/// Everything that decides a training run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    /// Architecture: `lite` or `deeplabv3-mnv3l`.
    pub arch: String,
    /// `deeplabv3-mnv3l`'s width and ASPP channels (absent: torchvision's, 1.0 and 256; unused by `lite`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub deeplab: Option<DeepLabConfig>,
    /// Epochs to train in total (the paper: at most 50).
    pub epochs: usize,
    /// Batch size.
    pub batch: usize,
    /// Network input `[H, W]`, multiples of 8 (`lite`) or 16 (`deeplabv3-mnv3l`).
    pub hw: [usize; 2],
    /// Seed of the weights, the shuffles and the augmentation.
    pub seed: u64,
    /// The loss.
    pub loss: LossKind,
    /// Learning-rate schedule (Adam's rate per epoch).
    pub schedule: CosineAnnealing,
    /// Augmentation of training batches.
    pub augment: Augment,
    /// Input normalisation and channel order (written into the exported model).
    pub input: InputConvention,
    /// Train on random `[H, W]` windows of the (augmented) samples instead of whole ones: each
    /// side a multiple of the architecture's size multiple, no larger than [`TrainConfig::hw`].
    /// Validation and the export stay at `hw` (the networks are fully convolutional). Absent
    /// (older checkpoints too): whole samples.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub crop: Option<[usize; 2]>,
}

impl TrainConfig {
    /// The paper's recipe for `lite`: 50 epochs, batch 8, 256 x 256, Adam 1e-3, cosine T_max 20,
    /// cross-entropy; ImageNet normalisation on RGB.
    pub fn paper() -> Self {
        Self {
            arch: "lite".into(),
            deeplab: None,
            epochs: 50,
            batch: 8,
            hw: [256, 256],
            seed: 1,
            loss: LossKind::Ce,
            schedule: CosineAnnealing::paper(),
            augment: Augment::default(),
            input: InputConvention::paper(),
            crop: None,
        }
    }

    /// Refuse values training cannot run with.
    pub fn validate(&self) -> Result<()> {
        let multiple = size_multiple(&self.arch)?;
        if self.epochs == 0 || self.epochs > 1000 {
            return Err(Error::Config(format!("epochs {}: expected 1 to 1000", self.epochs)));
        }
        if self.batch == 0 || self.batch > 512 {
            return Err(Error::Config(format!("batch {}: expected 1 to 512", self.batch)));
        }
        let [h, w] = self.hw;
        if h < multiple
            || w < multiple
            || !h.is_multiple_of(multiple)
            || !w.is_multiple_of(multiple)
            || h > 2048
            || w > 2048
        {
            return Err(Error::Config(format!(
                "size {w}x{h}: for {} each side must be a multiple of {multiple}, {multiple} to 2048",
                self.arch
            )));
        }
        if let Some([ch, cw]) = self.crop {
            if ch < multiple
                || cw < multiple
                || !ch.is_multiple_of(multiple)
                || !cw.is_multiple_of(multiple)
                || ch > h
                || cw > w
            {
                return Err(Error::Config(format!(
                    "crop {cw}x{ch}: for {} each side must be a multiple of {multiple}, from {multiple} to the \
                     training size {w}x{h}",
                    self.arch
                )));
            }
        }
        if !(self.schedule.base_lr > 0.0 && self.schedule.base_lr.is_finite()) {
            return Err(Error::Config(format!("learning rate {}: must be positive", self.schedule.base_lr)));
        }
        Ok(())
    }
}

/// One epoch's numbers.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EpochRecord {
    /// Epoch (0-based).
    pub epoch: usize,
    /// Learning rate used.
    pub lr: f64,
    /// Mean training loss over the epoch's batches.
    pub train_loss: f64,
    /// Validation loss (`NaN` without validation data).
    pub val_loss: f64,
    /// Validation IoU of the background.
    pub val_iou_background: f64,
    /// Validation IoU of the caveline.
    pub val_iou_caveline: f64,
    /// Validation mIoU.
    pub val_miou: f64,
    /// Wall time of the epoch (training and validation), s.
    pub seconds: f64,
}

/// Progress pushed to the caller.
#[derive(Debug, Clone, Copy)]
pub enum Event {
    /// A training batch finished.
    Step {
        /// Epoch (0-based).
        epoch: usize,
        /// Batch within the epoch (1-based).
        step: usize,
        /// Batches per epoch.
        steps: usize,
        /// This batch's loss.
        loss: f64,
    },
    /// An epoch finished (validated, checkpointed, logged).
    Epoch(EpochRecord),
}

/// A network, its optimiser and where training stands.
pub struct Trainer {
    /// The configuration.
    pub config: TrainConfig,
    /// The network.
    pub net: Net,
    /// The optimiser.
    pub opt: Adam,
    /// The next epoch to train.
    pub next_epoch: usize,
    /// Best validation mIoU so far (`-1` before any).
    pub best_miou: f64,
    /// Records of the epochs trained.
    pub history: Vec<EpochRecord>,
}

/// The order of epoch `epoch`'s samples: a Fisher-Yates shuffle seeded by `(seed, epoch)`.
pub fn epoch_order(n: usize, seed: u64, epoch: usize) -> Vec<usize> {
    let mut g = cavepi_core::rng::Rng::new(seed, 0x5f_0000_0000 ^ epoch as u64);
    let mut v: Vec<usize> = (0..n).collect();
    for i in (1..n).rev() {
        let j = (g.next_u64() % (i as u64 + 1)) as usize;
        v.swap(i, j);
    }
    v
}

impl Trainer {
    /// A fresh run.
    pub fn new(config: TrainConfig, device: &Device) -> Result<Self> {
        config.validate()?;
        let net = Net::new(&config.arch, config.deeplab, config.seed, device)?;
        Self::with_net(config, net)
    }

    /// A fresh run from given weights (e.g. [`crate::deeplab::DeepLab::from_safetensors`] of a
    /// torchvision model, to fine-tune); `net` must be of `config.arch`.
    pub fn with_net(mut config: TrainConfig, net: Net) -> Result<Self> {
        config.validate()?;
        if net.arch() != config.arch {
            return Err(Error::Config(format!("a {} network for an {} run", net.arch(), config.arch)));
        }
        if let Net::DeepLab(d) = &net {
            config.deeplab = Some(d.config);
        }
        let opt = Adam::new(net.params())?;
        Ok(Self { config, net, opt, next_epoch: 0, best_miou: -1.0, history: Vec::new() })
    }

    /// Continue from a checkpoint.
    pub fn resume(path: &Path, device: &Device) -> Result<Self> {
        let c = checkpoint::load(path, device)?;
        Ok(Self {
            config: c.config,
            net: c.net,
            opt: c.opt,
            next_epoch: c.next_epoch,
            best_miou: c.best_miou,
            history: c.history,
        })
    }

    fn tensors(&self, x: Vec<f32>, t: Vec<f32>, n: usize, hw: [usize; 2]) -> Result<(Tensor, Tensor)> {
        let [h, w] = hw;
        let dev = self.net.device().clone();
        Ok((Tensor::from_vec(x, (n, 3, h, w), &dev)?, Tensor::from_vec(t, (n, 1, h, w), &dev)?))
    }

    /// Train one epoch (the next) on `train`; returns the mean batch loss.
    pub fn train_epoch(&mut self, train: &SegData, on: &mut dyn FnMut(Event)) -> Result<f64> {
        if train.is_empty() || train.hw != self.config.hw {
            return Err(Error::Config(format!(
                "training data: {} samples at {:?}, the run wants {:?}",
                train.len(),
                train.hw,
                self.config.hw
            )));
        }
        let epoch = self.next_epoch;
        let lr = self.config.schedule.lr(epoch);
        let order = epoch_order(train.len(), self.config.seed, epoch);
        let steps = order.len().div_ceil(self.config.batch);
        let mut sum = 0.0;
        for (s, idx) in order.chunks(self.config.batch).enumerate() {
            let aug = Some((&self.config.augment, self.config.seed, epoch));
            let (x, t, _) = train.batch_cropped(idx, &self.config.input, aug, self.config.crop);
            let (x, t) = self.tensors(x, t, idx.len(), self.config.crop.unwrap_or(self.config.hw))?;
            let logits = self.net.forward(&x, true)?;
            let l = loss(self.config.loss, &logits, &t)?;
            let grads = l.backward()?;
            self.opt.step(self.net.params(), &grads, lr)?;
            let lv = l.to_scalar::<f32>()? as f64;
            if !lv.is_finite() {
                return Err(Error::Config(format!("the loss diverged at epoch {epoch} batch {} ({lv})", s + 1)));
            }
            sum += lv;
            on(Event::Step { epoch, step: s + 1, steps, loss: lv });
        }
        self.next_epoch += 1;
        Ok(sum / steps as f64)
    }

    /// Loss and pixel counts on `data` with the network in evaluation mode.
    pub fn evaluate(&mut self, data: &SegData) -> Result<(f64, Confusion)> {
        let mut conf = Confusion::default();
        let mut sum = 0.0;
        let (kind, per) = (self.config.loss, data.hw[0] * data.hw[1]);
        self.for_each_eval_batch(data, |logits, target, truth| {
            sum += loss(kind, logits, target)?.to_scalar::<f32>()? as f64 * (truth.len() / per) as f64;
            conf.add_logits(&logits.flatten_all()?.to_vec1::<f32>()?, truth, per)
        })?;
        Ok((sum / data.len().max(1) as f64, conf))
    }

    /// The network in evaluation mode over `data` in batches of at most 8 whole samples:
    /// `f(logits, target, truth)` for each.
    fn for_each_eval_batch(
        &mut self,
        data: &SegData,
        mut f: impl FnMut(&Tensor, &Tensor, &[u8]) -> Result<()>,
    ) -> Result<()> {
        let all: Vec<usize> = (0..data.len()).collect();
        for idx in all.chunks(self.config.batch.clamp(1, 8)) {
            let (x, t, truth) = data.batch(idx, &self.config.input, None);
            let (x, t) = self.tensors(x, t, idx.len(), data.hw)?;
            let logits = self.net.forward(&x, false)?;
            f(&logits, &t, &truth)?;
        }
        Ok(())
    }

    /// Decision-bias calibration of the network as it stands on `data` (the validation set):
    /// the logits once in evaluation mode, then the `delta` of `grid` (ascending; see
    /// [`crate::calibrate::bias_grid`]) that maximises the caveline IoU summed over the set when
    /// a pixel is caveline iff `l1 - l0 + delta > 0`.
    pub fn calibrate_bias(&mut self, data: &SegData, grid: &[f64]) -> Result<Calibration> {
        if data.is_empty() {
            return Err(Error::Config("decision-bias calibration: no validation samples".into()));
        }
        let mut sweep = BiasSweep::new(grid)?;
        let per = data.hw[0] * data.hw[1];
        self.for_each_eval_batch(data, |logits, _, truth| {
            sweep.add_logits(&logits.flatten_all()?.to_vec1::<f32>()?, truth, per)
        })?;
        Ok(sweep.calibration())
    }
}

/// Where a run writes its files.
#[derive(Debug, Clone)]
pub struct RunFiles {
    /// The folder.
    pub dir: PathBuf,
}

impl RunFiles {
    /// `last.safetensors`: written after every epoch.
    pub fn last(&self) -> PathBuf {
        self.dir.join("last.safetensors")
    }
    /// `best.safetensors`: the epoch with the best validation mIoU.
    pub fn best(&self) -> PathBuf {
        self.dir.join("best.safetensors")
    }
    /// `metrics.csv`.
    pub fn csv(&self) -> PathBuf {
        self.dir.join("metrics.csv")
    }
    /// `metrics.json`.
    pub fn json(&self) -> PathBuf {
        self.dir.join("metrics.json")
    }
    /// `curve.png`.
    pub fn curve(&self) -> PathBuf {
        self.dir.join("curve.png")
    }
    /// `calibration.json`: the decision-bias calibration ([`Calibration`]), when one was run.
    pub fn calibration(&self) -> PathBuf {
        self.dir.join("calibration.json")
    }
}

/// Train until `trainer.config.epochs`, validating on `val` every epoch, writing checkpoints,
/// logs and the curve into `files.dir` after every epoch.
pub fn fit(
    trainer: &mut Trainer,
    train: &SegData,
    val: &SegData,
    files: &RunFiles,
    on: &mut dyn FnMut(Event),
) -> Result<()> {
    std::fs::create_dir_all(&files.dir).map_err(Error::io(&files.dir))?;
    if val.is_empty() || val.hw != trainer.config.hw {
        return Err(Error::Config(format!("validation data: {} samples at {:?}", val.len(), val.hw)));
    }
    while trainer.next_epoch < trainer.config.epochs {
        let t0 = std::time::Instant::now();
        let epoch = trainer.next_epoch;
        let lr = trainer.config.schedule.lr(epoch);
        let train_loss = trainer.train_epoch(train, on)?;
        let (val_loss, conf) = trainer.evaluate(val)?;
        let [bg, line] = conf.iou();
        let rec = EpochRecord {
            epoch,
            lr,
            train_loss,
            val_loss,
            val_iou_background: bg.unwrap_or(f64::NAN),
            val_iou_caveline: line.unwrap_or(f64::NAN),
            val_miou: conf.miou().unwrap_or(0.0),
            seconds: t0.elapsed().as_secs_f64(),
        };
        trainer.history.push(rec);
        let improved = rec.val_miou > trainer.best_miou;
        if improved {
            trainer.best_miou = rec.val_miou;
        }
        let save = |p: &Path, t: &Trainer| {
            checkpoint::save(p, &t.net, &t.opt, &t.config, t.next_epoch, t.best_miou, &t.history)
        };
        if improved {
            save(&files.best(), trainer)?;
        }
        save(&files.last(), trainer)?;
        write_logs(&trainer.history, files)?;
        on(Event::Epoch(rec));
    }
    Ok(())
}

/// `metrics.csv`, `metrics.json` and `curve.png` of `history`.
pub fn write_logs(history: &[EpochRecord], files: &RunFiles) -> Result<()> {
    let csv = files.csv();
    let mut f = std::io::BufWriter::new(std::fs::File::create(&csv).map_err(Error::io(&csv))?);
    let mut text = String::from("epoch,lr,train_loss,val_loss,val_iou_background,val_iou_caveline,val_miou,seconds\n");
    for r in history {
        text.push_str(&format!(
            "{},{:e},{:.6},{:.6},{:.6},{:.6},{:.6},{:.2}\n",
            r.epoch, r.lr, r.train_loss, r.val_loss, r.val_iou_background, r.val_iou_caveline, r.val_miou, r.seconds
        ));
    }
    f.write_all(text.as_bytes()).and_then(|_| f.flush()).map_err(Error::io(&csv))?;
    let json = files.json();
    // NaN is not JSON: missing values are written as null
    let rows: Vec<serde_json::Value> = history
        .iter()
        .map(|r| {
            let n = |v: f64| if v.is_finite() { serde_json::json!(v) } else { serde_json::Value::Null };
            serde_json::json!({
                "epoch": r.epoch, "lr": r.lr, "train_loss": n(r.train_loss), "val_loss": n(r.val_loss),
                "val_iou_background": n(r.val_iou_background), "val_iou_caveline": n(r.val_iou_caveline),
                "val_miou": n(r.val_miou), "seconds": r.seconds,
            })
        })
        .collect();
    std::fs::write(&json, serde_json::to_string_pretty(&rows)?).map_err(Error::io(&json))?;
    let pts =
        |f: fn(&EpochRecord) -> f64| -> Vec<(f64, f64)> { history.iter().map(|r| (r.epoch as f64, f(r))).collect() };
    let (tl, vl, mi, li) =
        (pts(|r| r.train_loss), pts(|r| r.val_loss), pts(|r| r.val_miou), pts(|r| r.val_iou_caveline));
    use cavepi_eval::plots::{time_series, Series};
    time_series(
        &files.curve(),
        "training: loss and validation IoU per epoch",
        "epoch",
        "loss / IoU",
        &[
            Series { label: "train loss", points: &tl, color: (31, 119, 180) },
            Series { label: "val loss", points: &vl, color: (255, 127, 14) },
            Series { label: "val mIoU", points: &mi, color: (44, 160, 44) },
            Series { label: "val IoU caveline", points: &li, color: (214, 39, 40) },
        ],
        &[],
    )?;
    Ok(())
}
