//! Pixel counts of a line mask against the truth, and the scores made of them: caveline and
//! background IoU, mIoU, precision and recall. One type for `cavepi eval-seg` and the
//! trainer's validation, so both score the same way.

use cavepi_core::messages::GrayImage;
use serde::{Deserialize, Serialize};

/// Pixel counts (caveline = the positive class).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Confusion {
    /// Caveline predicted and true.
    pub tp: u64,
    /// Caveline predicted, background true.
    pub fp: u64,
    /// Background predicted, caveline true.
    pub fn_: u64,
    /// Background predicted and true.
    pub tn: u64,
}

impl Confusion {
    /// The counts of `pred` against `truth`, both the same size: a predicted pixel is line
    /// when >= 128 (a 0/255 mask, or one resized with interpolation), a true one when > 0.
    pub fn of(pred: &GrayImage, truth: &GrayImage) -> Self {
        let mut c = Confusion::default();
        for (&p, &t) in pred.data.iter().zip(&truth.data) {
            c.add(p >= 128, t > 0);
        }
        c
    }

    /// Counts one pixel.
    pub fn add(&mut self, predicted_line: bool, true_line: bool) {
        match (predicted_line, true_line) {
            (true, true) => self.tp += 1,
            (true, false) => self.fp += 1,
            (false, true) => self.fn_ += 1,
            (false, false) => self.tn += 1,
        }
    }

    /// Adds another set of counts.
    pub fn merge(&mut self, o: &Confusion) {
        self.tp += o.tp;
        self.fp += o.fp;
        self.fn_ += o.fn_;
        self.tn += o.tn;
    }

    fn ratio(a: u64, b: u64) -> Option<f64> {
        (b > 0).then(|| a as f64 / b as f64)
    }

    /// IoU of the caveline class; `None` where it is in neither the truth nor the prediction.
    pub fn iou_line(&self) -> Option<f64> {
        Self::ratio(self.tp, self.tp + self.fp + self.fn_)
    }

    /// IoU of the background class; `None` where it is in neither.
    pub fn iou_background(&self) -> Option<f64> {
        Self::ratio(self.tn, self.tn + self.fp + self.fn_)
    }

    /// IoU of `[background, caveline]`.
    pub fn iou(&self) -> [Option<f64>; 2] {
        [self.iou_background(), self.iou_line()]
    }

    /// Mean of the classes' IoU that are defined; `None` where neither is.
    pub fn miou(&self) -> Option<f64> {
        let v: Vec<f64> = self.iou().into_iter().flatten().collect();
        (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
    }

    /// Of the pixels predicted line, the share that is.
    pub fn precision(&self) -> Option<f64> {
        Self::ratio(self.tp, self.tp + self.fp)
    }

    /// Of the line's pixels, the share predicted.
    pub fn recall(&self) -> Option<f64> {
        Self::ratio(self.tp, self.tp + self.fn_)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counts_and_scores() {
        let pred = GrayImage { width: 4, height: 2, data: vec![255, 255, 0, 0, 130, 0, 0, 127] };
        let truth = GrayImage { width: 4, height: 2, data: vec![1, 0, 1, 0, 255, 0, 0, 9] };
        let c = Confusion::of(&pred, &truth);
        assert_eq!(c, Confusion { tp: 2, fp: 1, fn_: 2, tn: 3 });
        assert_eq!(c.iou_line(), Some(0.4));
        assert_eq!(c.iou_background(), Some(0.5));
        assert_eq!(c.miou(), Some(0.45));
        assert_eq!((c.precision(), c.recall()), (Some(2.0 / 3.0), Some(0.5)));
        let mut m = c;
        m.merge(&c);
        assert_eq!(m, Confusion { tp: 4, fp: 2, fn_: 4, tn: 6 });
        // a class absent from both: its IoU is undefined, and mIoU is the other's
        let bg = Confusion { tn: 5, ..Default::default() };
        assert_eq!((bg.iou_line(), bg.miou()), (None, Some(1.0)));
        assert_eq!(Confusion::default().miou(), None);
    }
}
