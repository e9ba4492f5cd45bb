//! The paper's learning-rate schedule: cosine annealing (PyTorch `CosineAnnealingLR`).
//!
//! `lr(e) = eta_min + (base - eta_min) (1 + cos(pi e / T_max)) / 2` for epoch `e` (0-based;
//! the scheduler is stepped once per epoch, as in the paper's recipe). This is PyTorch's
//! closed form (`_get_closed_form_lr`), and its recursive `step()` gives the same values.
//!
//! After `T_max` the cosine is not clamped: PyTorch keeps following it, so the rate is 0 at
//! epoch `T_max` (20), climbs back to `base` at `2 T_max` (40) and falls again (period
//! `2 T_max`). With the paper's 50 epochs that is a warm restart from epoch 21 on, and
//! epoch 20 itself trains with lr 0 (its updates change only the batch-norm statistics).
//! We keep that behaviour, to match the recipe, and document it here and in docs/training.md.

/// Cosine annealing, per epoch.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CosineAnnealing {
    /// Initial rate (the paper: 1e-3).
    pub base_lr: f64,
    /// Half period in epochs (the paper: 20).
    pub t_max: usize,
    /// Minimum rate (PyTorch's default 0).
    pub eta_min: f64,
}

impl CosineAnnealing {
    /// The paper's: base 1e-3, `T_max` 20, `eta_min` 0.
    pub fn paper() -> Self {
        Self { base_lr: 1e-3, t_max: 20, eta_min: 0.0 }
    }

    /// The rate of epoch `epoch` (0-based).
    pub fn lr(&self, epoch: usize) -> f64 {
        let t = self.t_max.max(1) as f64;
        self.eta_min + (self.base_lr - self.eta_min) * (1.0 + (std::f64::consts::PI * epoch as f64 / t).cos()) / 2.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// PyTorch's recursive `CosineAnnealingLR.step()`, transcribed (torch/optim/lr_scheduler.py).
    fn pytorch_recursive(base: f64, t_max: usize, eta_min: f64, epochs: usize) -> Vec<f64> {
        let pi = std::f64::consts::PI;
        let t = t_max as f64;
        let mut lr = base;
        let mut out = vec![lr];
        for last_epoch in 1..epochs {
            let e = last_epoch as f64;
            lr = if (last_epoch as i64 - 1 - t_max as i64).rem_euclid(2 * t_max as i64) == 0 {
                lr + (base - eta_min) * (1.0 - (pi / t).cos()) / 2.0
            } else {
                (1.0 + (pi * e / t).cos()) / (1.0 + (pi * (e - 1.0) / t).cos()) * (lr - eta_min) + eta_min
            };
            out.push(lr);
        }
        out
    }

    #[test]
    fn values_computed_by_hand() {
        let s = CosineAnnealing::paper();
        // 1e-3 (1 + cos(pi e / 20)) / 2
        let want = [
            (0, 1e-3),
            (1, 0.000_993_844_170_297_569),   // cos(pi/20) = 0.987688340595138
            (5, 0.000_853_553_390_593_273_8), // cos(pi/4)
            (10, 0.000_5),
            (15, 0.000_146_446_609_406_726_2),
            (20, 0.0),
            (30, 0.000_5),
            (40, 1e-3),
        ];
        for (e, v) in want {
            assert!((s.lr(e) - v).abs() < 1e-15, "epoch {e}: {} vs {v}", s.lr(e));
        }
        // epoch 49: cos(49 pi / 20) = cos(9 pi / 20) = 0.156434465040231
        assert!((s.lr(49) - 1e-3 * (1.0 + 0.156_434_465_040_231) / 2.0).abs() < 1e-15);
    }

    #[test]
    fn closed_form_matches_pytorch_recursion_over_50_epochs() {
        let s = CosineAnnealing::paper();
        for (e, r) in pytorch_recursive(1e-3, 20, 0.0, 50).iter().enumerate() {
            assert!((s.lr(e) - r).abs() < 1e-12, "epoch {e}: closed {} recursive {r}", s.lr(e));
        }
        let m = CosineAnnealing { base_lr: 0.01, t_max: 7, eta_min: 1e-4 };
        for (e, r) in pytorch_recursive(0.01, 7, 1e-4, 30).iter().enumerate() {
            assert!((m.lr(e) - r).abs() < 1e-12, "epoch {e}");
        }
    }
}
