//! Summary statistics.

use serde::{Deserialize, Serialize};

/// Statistics of a sample: mean, population standard deviation, 95th percentile (nearest
/// rank) and maximum. All zero for an empty sample, with `n` = 0 saying so.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Stats {
    /// Mean.
    pub mean: f64,
    /// Population standard deviation.
    pub std: f64,
    /// 95th percentile (nearest rank).
    pub p95: f64,
    /// Maximum.
    pub max: f64,
    /// Number of samples.
    pub n: usize,
}

impl Stats {
    /// Computes the statistics of `xs` (NaNs are not expected and are not filtered).
    pub fn of(xs: &[f64]) -> Self {
        let n = xs.len();
        if n == 0 {
            return Self::default();
        }
        let mean = xs.iter().sum::<f64>() / n as f64;
        let var = xs.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / n as f64;
        let mut sorted = xs.to_vec();
        sorted.sort_by(|a, b| a.total_cmp(b));
        let rank = ((0.95 * n as f64).ceil() as usize).clamp(1, n);
        Self { mean, std: var.sqrt(), p95: sorted[rank - 1], max: sorted[n - 1], n }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn known_values() {
        let xs: Vec<f64> = (1..=100).map(|i| i as f64).collect();
        let s = Stats::of(&xs);
        assert_eq!(s.mean, 50.5);
        assert_eq!(s.p95, 95.0);
        assert_eq!(s.max, 100.0);
        assert!((s.std - (9999.0f64 / 12.0).sqrt()).abs() < 1e-12); // sd of 1..=100: sqrt((n^2 - 1) / 12)
        assert_eq!(Stats::of(&[]).n, 0);
        assert_eq!(Stats::of(&[3.0]).std, 0.0);
    }
}
