//! Losses on two-class logits and the segmentation metrics.
//!
//! Every loss takes logits `[N, 2, H, W]` and the caveline target `[N, 1, H, W]` (1.0 =
//! caveline, 0.0 = background) and returns a scalar:
//!
//! - [`LossKind::Ce`]: mean per-pixel cross-entropy (PyTorch `nn.CrossEntropyLoss()`).
//! - [`LossKind::WeightedCe`]: class-weighted cross-entropy with PyTorch's `weight=` semantics
//!   for `reduction='mean'`: `sum_i w[y_i] ce_i / sum_i w[y_i]`.
//! - [`LossKind::Dice`]: soft Dice on the caveline probability over the whole batch,
//!   `1 - (2 sum p t + 1) / (sum p + sum t + 1)` (smoothing 1, so an empty target with an
//!   empty prediction costs 0).
//! - [`LossKind::CeDice`]: cross-entropy + Dice, equal weights.
//!
//! Metrics count pixels with the runtime's decision (`l1 > l0`, ties to background, as
//! `cavepi_onnx::stages::logits_to_mask`), summed over a whole set, not averaged per image.

use std::fmt;
use std::str::FromStr;

use candle_core::Tensor;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
pub use cavepi_eval::confusion::Confusion;

/// Which training loss.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum LossKind {
    /// Cross-entropy (the paper's).
    Ce,
    /// Class-weighted cross-entropy, weights `[background, caveline]`.
    WeightedCe([f32; 2]),
    /// Soft Dice on the caveline class.
    Dice,
    /// Cross-entropy + Dice.
    CeDice,
}

impl fmt::Display for LossKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            LossKind::Ce => f.write_str("ce"),
            LossKind::WeightedCe(w) => write!(f, "wce (weights {:.3}, {:.3})", w[0], w[1]),
            LossKind::Dice => f.write_str("dice"),
            LossKind::CeDice => f.write_str("ce+dice"),
        }
    }
}

/// The loss named on the command line; `wce` gets its weights later from the data
/// ([`class_weights`]), here `[1, 1]`.
impl FromStr for LossKind {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s.trim().to_ascii_lowercase().as_str() {
            "ce" => Ok(LossKind::Ce),
            "wce" => Ok(LossKind::WeightedCe([1.0, 1.0])),
            "dice" => Ok(LossKind::Dice),
            "ce+dice" | "cedice" => Ok(LossKind::CeDice),
            other => Err(Error::Config(format!("loss {other:?}: expected ce, wce, dice or ce+dice"))),
        }
    }
}

/// Class weights for [`LossKind::WeightedCe`] from the caveline pixel fraction `f` of the
/// training masks: inverse square-root frequency, background 1, caveline
/// `sqrt((1 - f) / f)` clamped to [1, 20] (a 1 % rope gets about 10).
pub fn class_weights(line_fraction: f64) -> [f32; 2] {
    let f = line_fraction.clamp(1e-6, 1.0 - 1e-6);
    [1.0, ((1.0 - f) / f).sqrt().clamp(1.0, 20.0) as f32]
}

/// The loss of `logits` `[N, 2, H, W]` against `target` `[N, 1, H, W]` (0.0 / 1.0).
pub fn loss(kind: LossKind, logits: &Tensor, target: &Tensor) -> Result<Tensor> {
    let (n, c, h, w) = logits.dims4()?;
    if c != 2 || target.dims() != [n, 1, h, w] {
        return Err(Error::Config(format!(
            "loss wants logits [N, 2, H, W] and target [N, 1, H, W], got {:?} and {:?}",
            logits.dims(),
            target.dims()
        )));
    }
    match kind {
        LossKind::Ce => Ok(pixel_ce(logits, target)?.mean_all()?),
        LossKind::WeightedCe([w0, w1]) => {
            let wt = ((target * (w1 - w0) as f64)? + w0 as f64)?;
            let num = (pixel_ce(logits, target)? * &wt)?.sum_all()?;
            Ok((num / wt.sum_all()?)?)
        }
        LossKind::Dice => dice(logits, target),
        LossKind::CeDice => Ok((pixel_ce(logits, target)?.mean_all()? + dice(logits, target)?)?),
    }
}

/// Per-pixel cross-entropy `[N, 1, H, W]`.
fn pixel_ce(logits: &Tensor, target: &Tensor) -> Result<Tensor> {
    let logp = candle_nn::ops::log_softmax(logits, 1)?;
    let lp0 = logp.narrow(1, 0, 1)?;
    let lp1 = logp.narrow(1, 1, 1)?;
    // -(t log p1 + (1 - t) log p0) = -(log p0 + t (log p1 - log p0))
    let diff = (lp1 - &lp0)?;
    Ok((lp0 + (target * diff)?)?.neg()?)
}

fn dice(logits: &Tensor, target: &Tensor) -> Result<Tensor> {
    let p1 = candle_nn::ops::softmax(logits, 1)?.narrow(1, 1, 1)?;
    let inter = (&p1 * target)?.sum_all()?;
    let denom = ((p1.sum_all()? + target.sum_all()?)? + 1.0)?;
    Ok((1.0 - ((inter * 2.0)? + 1.0)?.div(&denom)?)?)
}

/// Each pixel's background and caveline logits and whether it is caveline, from `logits`
/// (`[N, 2, H, W]` flattened, `per` = H x W pixels per image) and `truth` (`[N, H, W]`, one
/// byte per pixel, > 0 = caveline); `what` names the caller when the sizes do not match.
pub(crate) fn pixel_logits<'a>(
    logits: &'a [f32],
    truth: &'a [u8],
    per: usize,
    what: &str,
) -> Result<impl Iterator<Item = (f32, f32, bool)> + 'a> {
    if per == 0 || logits.len() != 2 * truth.len() || !truth.len().is_multiple_of(per) {
        return Err(Error::Config(format!(
            "{what}: {} logits for {} truth pixels of {per} per image",
            logits.len(),
            truth.len()
        )));
    }
    Ok(truth.chunks(per).enumerate().flat_map(move |(img, t)| {
        let base = img * 2 * per;
        let (l0, l1) = (&logits[base..base + per], &logits[base + per..base + 2 * per]);
        l0.iter().zip(l1).zip(t).map(|((&a, &b), &y)| (a, b, y > 0))
    }))
}

/// Counting a network's decisions into a [`Confusion`].
pub trait AddLogits {
    /// Add the decisions of `logits` (`[N, 2, H, W]` flattened, `per` = H x W pixels per
    /// image) against `truth` (`[N, H, W]`, one byte per pixel, > 0 = caveline).
    fn add_logits(&mut self, logits: &[f32], truth: &[u8], per: usize) -> Result<()>;
}

impl AddLogits for Confusion {
    fn add_logits(&mut self, logits: &[f32], truth: &[u8], per: usize) -> Result<()> {
        for (l0, l1, line) in pixel_logits(logits, truth, per, "confusion")? {
            self.add(l1 > l0, line);
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn t(v: &[f32], shape: (usize, usize, usize, usize)) -> Tensor {
        Tensor::from_vec(v.to_vec(), shape, &Device::Cpu).unwrap()
    }

    fn scalar(x: Tensor) -> f64 {
        x.to_scalar::<f32>().unwrap() as f64
    }

    // two pixels: logits (l0, l1) = (0, 0) truth line, (2, 0) truth background
    fn case() -> (Tensor, Tensor) {
        (t(&[0.0, 2.0, 0.0, 0.0], (1, 2, 1, 2)), t(&[1.0, 0.0], (1, 1, 1, 2)))
    }

    #[test]
    fn cross_entropy_by_hand() {
        let (l, y) = case();
        // pixel 1: -log(1/2) = ln 2; pixel 2: -log(e^2 / (e^2 + 1)) = ln(1 + e^-2)
        let (a, b) = (2f64.ln(), (1.0 + (-2f64).exp()).ln());
        assert!((scalar(loss(LossKind::Ce, &l, &y).unwrap()) - (a + b) / 2.0).abs() < 1e-6);
        // weights [1, 3]: (3 a + b) / 4
        let wce = scalar(loss(LossKind::WeightedCe([1.0, 3.0]), &l, &y).unwrap());
        assert!((wce - (3.0 * a + b) / 4.0).abs() < 1e-6, "{wce}");
        // equal weights are plain CE
        let eq = scalar(loss(LossKind::WeightedCe([2.0, 2.0]), &l, &y).unwrap());
        assert!((eq - (a + b) / 2.0).abs() < 1e-6);
    }

    #[test]
    fn dice_by_hand() {
        let (l, y) = case();
        // p1 = [0.5, 1/(1+e^2)], t = [1, 0]: 1 - (2 * 0.5 + 1) / (0.5 + p + 1 + 1)
        let p = 1.0 / (1.0 + 2f64.exp());
        let want = 1.0 - 2.0 / (2.5 + p);
        assert!((scalar(loss(LossKind::Dice, &l, &y).unwrap()) - want).abs() < 1e-6);
        let ce = scalar(loss(LossKind::Ce, &l, &y).unwrap());
        assert!((scalar(loss(LossKind::CeDice, &l, &y).unwrap()) - (ce + want)).abs() < 1e-6);
        // a perfect, confident prediction has (almost) zero Dice loss
        let good = t(&[-20.0, 20.0, 20.0, -20.0], (1, 2, 1, 2));
        assert!(scalar(loss(LossKind::Dice, &good, &y).unwrap()) < 1e-6);
    }

    #[test]
    fn loss_rejects_bad_shapes_and_names() {
        let (l, _) = case();
        assert!(loss(LossKind::Ce, &l, &t(&[1.0], (1, 1, 1, 1))).is_err());
        assert!("lovasz".parse::<LossKind>().is_err());
        assert_eq!("CE+Dice".parse::<LossKind>().unwrap(), LossKind::CeDice);
    }

    #[test]
    fn confusion_iou_by_hand() {
        // 2 images of 4 pixels, class-major logits per image
        let logits = [
            0.0, 0.0, 1.0, 1.0, /* l1 */ 1.0, 0.0, 0.0, 2.0, // image 0: pred L B B L
            0.0, 0.0, 0.0, 0.0, /* l1 */ 0.0, 0.0, 0.0, 0.0, // image 1: ties -> all B
        ];
        let truth = [255, 255, 0, 0, 0, 0, 0, 1];
        let mut c = Confusion::default();
        c.add_logits(&logits, &truth, 4).unwrap();
        assert!(Confusion::default().add_logits(&logits, &truth[..7], 4).is_err());
        // image 0: L/L tp, B/L fn, B/B tn, L/B fp; image 1: tn tn tn fn
        assert_eq!(c, Confusion { tp: 1, fp: 1, fn_: 2, tn: 4 });
        let [bg, line] = c.iou();
        assert!((line.unwrap() - 0.25).abs() < 1e-12);
        assert!((bg.unwrap() - 4.0 / 7.0).abs() < 1e-12);
        assert!((c.miou().unwrap() - (0.25 + 4.0 / 7.0) / 2.0).abs() < 1e-12);
        // no caveline anywhere: its IoU is undefined, mIoU is the background's
        let mut e = Confusion::default();
        e.add(false, false);
        assert_eq!(e.iou(), [Some(1.0), None]);
        assert_eq!(e.miou(), Some(1.0));
    }

    #[test]
    fn class_weights_from_frequency() {
        assert_eq!(class_weights(0.5), [1.0, 1.0]);
        assert!((class_weights(0.01)[1] - 99f32.sqrt()).abs() < 1e-4);
        assert_eq!(class_weights(0.0)[1], 20.0);
    }
}
