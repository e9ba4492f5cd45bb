//! Decision-bias calibration: the constant `delta` added to the caveline logit that maximises
//! the caveline IoU on the validation set.
//!
//! The runtime calls a pixel caveline iff `l1 > l0` (ties to background). A network trained with
//! cross-entropy on a rope of 1 to 3 % of the pixels tends to sit on the background side of that
//! threshold; shifting the decision to `l1 - l0 + delta > 0` trades false negatives against
//! false positives. `delta` is chosen from a grid ([`bias_grid`]: -3.0 to 3.0 in steps of 0.1,
//! 0 included) on the logits of the whole validation set, computed once, with the pixel counts
//! summed over the set as [`Confusion`] does; ties go to the smallest `|delta|`, so the chosen
//! IoU is never below the IoU at `delta = 0`. The export bakes `delta` into the bias of the
//! last layer's caveline channels ([`crate::export::export_onnx_biased`]), so the runtime's
//! decision needs no change.
//!
//! The sweep is one pass over the pixels: for each pixel the first grid index at which it turns
//! caveline (a binary search on the ascending grid) goes into a histogram per true class, and
//! the counts at every `delta` are prefix sums of those histograms.

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::loss::Confusion;

/// Smallest `delta` of [`bias_grid`].
pub const GRID_MIN: f64 = -3.0;
/// Largest `delta` of [`bias_grid`].
pub const GRID_MAX: f64 = 3.0;
/// Step of [`bias_grid`].
pub const GRID_STEP: f64 = 0.1;

/// The calibration grid: -3.0 to 3.0 in steps of 0.1 (61 values, 0 exactly among them), ascending.
pub fn bias_grid() -> Vec<f64> {
    // integer tenths, so 0 and 1.0 are exact
    (-30..=30).map(|i| i as f64 / 10.0).collect()
}

/// The result of a calibration.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Calibration {
    /// The chosen decision bias, added to the caveline logit (`l1 - l0 + delta > 0`).
    pub delta: f64,
    /// Pixel counts at `delta = 0` (the uncalibrated decision, `l1 > l0`).
    pub before: Confusion,
    /// Pixel counts at the chosen `delta`.
    pub after: Confusion,
}

impl Calibration {
    /// Caveline IoU at `delta = 0` (`NaN` where undefined).
    pub fn iou_caveline_before(&self) -> f64 {
        self.before.iou()[1].unwrap_or(f64::NAN)
    }

    /// Caveline IoU at the chosen `delta` (`NaN` where undefined).
    pub fn iou_caveline_after(&self) -> f64 {
        self.after.iou()[1].unwrap_or(f64::NAN)
    }

    /// The record written to `calibration.json`: delta, the grid, the IoUs and mIoUs before and
    /// after, the pixel counts.
    pub fn to_json(&self) -> serde_json::Value {
        let n = |v: f64| if v.is_finite() { serde_json::json!(v) } else { serde_json::Value::Null };
        serde_json::json!({
            "decision_bias": self.delta,
            "grid": { "min": GRID_MIN, "max": GRID_MAX, "step": GRID_STEP },
            "val_iou_caveline_before": n(self.iou_caveline_before()),
            "val_iou_caveline_after": n(self.iou_caveline_after()),
            "val_miou_before": self.before.miou().unwrap_or(0.0),
            "val_miou_after": self.after.miou().unwrap_or(0.0),
            "before": counts(&self.before),
            "after": counts(&self.after),
        })
    }
}

/// Pixel counts as JSON: `tp`, `fp`, `fn`, `tn`.
fn counts(c: &Confusion) -> serde_json::Value {
    serde_json::json!({ "tp": c.tp, "fp": c.fp, "fn": c.fn_, "tn": c.tn })
}

/// Pixel counts at every `delta` of a grid, accumulated over batches of logits.
#[derive(Debug, Clone)]
pub struct BiasSweep {
    grid: Vec<f64>,
    /// Per true class (background, caveline): pixels by the first grid index at which they are
    /// predicted caveline (`grid.len()`: at none).
    first: [Vec<u64>; 2],
}

impl BiasSweep {
    /// An empty sweep over `grid` (finite, strictly ascending, with 0 among its values).
    pub fn new(grid: &[f64]) -> Result<Self> {
        if grid.is_empty()
            || grid.iter().any(|d| !d.is_finite())
            || grid.windows(2).any(|p| p[0] >= p[1])
            || !grid.contains(&0.0)
        {
            return Err(Error::Config(format!(
                "decision-bias grid {grid:?}: expected finite, strictly ascending values including 0"
            )));
        }
        let n = grid.len() + 1;
        Ok(Self { grid: grid.to_vec(), first: [vec![0; n], vec![0; n]] })
    }

    /// Add `logits` (`[N, 2, H, W]` flattened, `per` = H x W pixels per image) against `truth`
    /// (`[N, H, W]`, > 0 = caveline), as [`crate::loss::AddLogits::add_logits`] takes them.
    pub fn add_logits(&mut self, logits: &[f32], truth: &[u8], per: usize) -> Result<()> {
        for (l0, l1, line) in crate::loss::pixel_logits(logits, truth, per, "bias sweep")? {
            self.add_margin(l1 as f64 - l0 as f64, line);
        }
        Ok(())
    }

    /// Count one pixel of margin `l1 - l0`.
    pub fn add_margin(&mut self, margin: f64, true_line: bool) {
        // predicted caveline at delta iff margin + delta > 0: a suffix of the ascending grid
        let k = self.grid.partition_point(|&d| margin + d <= 0.0 || margin.is_nan());
        self.first[usize::from(true_line)][k] += 1;
    }

    /// The grid.
    pub fn grid(&self) -> &[f64] {
        &self.grid
    }

    /// Pixel counts at `grid()[k]`.
    pub fn confusion(&self, k: usize) -> Confusion {
        let on = |c: usize| self.first[c][..=k].iter().sum::<u64>();
        let all = |c: usize| self.first[c].iter().sum::<u64>();
        let (tp, fp) = (on(1), on(0));
        Confusion { tp, fp, fn_: all(1) - tp, tn: all(0) - fp }
    }

    /// The grid index of the `delta` with the best caveline IoU (ties: the smallest `|delta|`,
    /// then the lower); `delta = 0`'s when the truth holds no caveline.
    pub fn best_index(&self) -> usize {
        let zero = self.grid.iter().position(|&d| d == 0.0).expect("the grid holds 0 (checked in new)");
        if self.first[1].iter().sum::<u64>() == 0 {
            return zero;
        }
        let mut best = zero;
        let mut best_iou = self.confusion(zero).iou()[1].unwrap_or(0.0);
        for k in 0..self.grid.len() {
            let iou = self.confusion(k).iou()[1].unwrap_or(0.0);
            if iou > best_iou || (iou == best_iou && self.grid[k].abs() < self.grid[best].abs()) {
                (best, best_iou) = (k, iou);
            }
        }
        best
    }

    /// The calibration: the best `delta` with the counts before (`delta = 0`) and after.
    pub fn calibration(&self) -> Calibration {
        let zero = self.grid.iter().position(|&d| d == 0.0).expect("the grid holds 0 (checked in new)");
        let k = self.best_index();
        Calibration { delta: self.grid[k], before: self.confusion(zero), after: self.confusion(k) }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::loss::AddLogits;

    #[test]
    fn the_grid() {
        let g = bias_grid();
        assert_eq!(g.len(), 61);
        assert_eq!((g[0], g[30], g[40], g[60]), (-3.0, 0.0, 1.0, 3.0));
        assert!(g.windows(2).all(|p| p[0] < p[1]));
        assert!(BiasSweep::new(&[0.1, 0.2]).is_err());
        assert!(BiasSweep::new(&[0.0, -0.1]).is_err());
    }

    /// One image, class-major logits from margins `l1 - l0` (l0 = 0).
    fn logits(margins: &[f32]) -> Vec<f32> {
        let mut v = vec![0.0; margins.len()];
        v.extend_from_slice(margins);
        v
    }

    #[test]
    fn a_known_best_delta() {
        // 2 caveline pixels found; 3 missed just below the threshold (margin -0.95: delta 1.0
        // turns them into true positives); background at -1.5 (caveline from delta 1.6 on) and
        // at -3.5 (never)
        let margins = [2.0, 2.0, -0.95, -0.95, -0.95, -1.5, -1.5, -3.5, -3.5, -3.5];
        let truth = [1, 1, 1, 1, 1, 0, 0, 0, 0, 0];
        let mut s = BiasSweep::new(&bias_grid()).unwrap();
        s.add_logits(&logits(&margins), &truth, margins.len()).unwrap();
        let c = s.calibration();
        assert_eq!(c.delta, 1.0);
        assert_eq!(c.before, Confusion { tp: 2, fp: 0, fn_: 3, tn: 5 });
        assert_eq!(c.after, Confusion { tp: 5, fp: 0, fn_: 0, tn: 5 });
        assert_eq!((c.iou_caveline_before(), c.iou_caveline_after()), (0.4, 1.0));
        // delta 0.9 is not enough, 1.6 adds the two false positives
        let at = |d: f64| s.confusion(s.grid().iter().position(|&g| (g - d).abs() < 1e-9).unwrap());
        assert_eq!(at(0.9).tp, 2);
        assert_eq!(at(1.6), Confusion { tp: 5, fp: 2, fn_: 0, tn: 3 });
        // a network that is already right keeps delta 0
        let mut z = BiasSweep::new(&bias_grid()).unwrap();
        z.add_logits(&logits(&[0.05, -0.05]), &[1, 0], 2).unwrap();
        assert_eq!(z.calibration().delta, 0.0);
    }

    #[test]
    fn the_sweep_equals_confusion_at_every_delta_and_never_loses() {
        let mut g = cavepi_core::rng::Rng::new(3, 3);
        let (n, per) = (3, 200);
        let lg: Vec<f32> = (0..2 * n * per).map(|_| g.gauss(1.5) as f32).collect();
        let truth: Vec<u8> = (0..n * per).map(|_| u8::from(g.uniform() < 0.2)).collect();
        let grid = bias_grid();
        let mut s = BiasSweep::new(&grid).unwrap();
        s.add_logits(&lg, &truth, per).unwrap();
        for (k, &d) in grid.iter().enumerate() {
            let mut c = Confusion::default();
            for img in 0..n {
                for p in 0..per {
                    let (a, b) = (lg[img * 2 * per + p], lg[img * 2 * per + per + p]);
                    c.add(b as f64 - a as f64 + d > 0.0, truth[img * per + p] > 0);
                }
            }
            assert_eq!(s.confusion(k), c, "delta {d}");
        }
        // delta 0 is the runtime's decision, l1 > l0
        let mut plain = Confusion::default();
        plain.add_logits(&lg, &truth, per).unwrap();
        let cal = s.calibration();
        assert_eq!(cal.before, plain);
        assert!(cal.iou_caveline_after() >= cal.iou_caveline_before());
        assert!(bias_grid().iter().enumerate().all(|(k, _)| s.confusion(k).iou()[1] <= cal.after.iou()[1]));
        assert!(s.add_logits(&lg[1..], &truth, per).is_err());
    }
}
