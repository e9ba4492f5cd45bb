//! The digital twin's classical rope segmenter, standing in for the deployed network.
//!
//! The twin renders a clean red guide rope (about RGB 200, 30, 30 when lit) on grey or
//! sandy floors with Gaussian sensor noise (sd about 2.5 grey levels). Such a rope is
//! separated from those floors by redness alone: the floor's red excess over its other
//! channels stays well below the rope's, lighting changes scale both, and noise of a few
//! levels cannot bridge a margin of tens. A 3x3 majority vote then removes the isolated
//! pixels that noise does flip near the threshold, so Canny does not turn each of them
//! into a speck contour.
//!
//! Intentional limitations: no colour constancy, no learned model; a red object on the
//! floor is rope as far as this is concerned.

use crate::pipeline::{summarise_mask, ContourConfig};
use cavepi_core::messages::{ContourSummary, GrayImage, RgbImage};
use serde::{Deserialize, Serialize};

/// Thresholds of the redness segmenter.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RopeMaskConfig {
    /// Least `r - max(g, b)` for a rope pixel (default 60).
    pub min_redness: i32,
    /// Least red channel value for a rope pixel (default 80), so dark noise is not rope.
    pub min_red: i32,
    /// Apply the 3x3 majority cleanup (default true).
    pub majority_filter: bool,
}

impl Default for RopeMaskConfig {
    fn default() -> Self {
        Self { min_redness: 60, min_red: 80, majority_filter: true }
    }
}

/// 0/255 rope mask of `img`: 255 where `r - max(g, b) >= min_redness` and `r >= min_red`,
/// then (optionally) a 3x3 majority vote (the 3x3 median, borders replicated). Works for any size,
/// including empty images; data shorter than `width * height * 3` gives an all-zero mask.
pub fn rope_mask(img: &RgbImage, cfg: &RopeMaskConfig) -> GrayImage {
    let w = img.width as usize;
    let h = img.height as usize;
    let mut raw = GrayImage { width: img.width, height: img.height, data: vec![0; w * h] };
    if w == 0 || h == 0 || img.data.len() < w * h * 3 {
        return raw;
    }
    for (o, px) in raw.data.iter_mut().zip(img.data.chunks_exact(3)) {
        let (r, g, b) = (px[0] as i32, px[1] as i32, px[2] as i32);
        if r - g.max(b) >= cfg.min_redness && r >= cfg.min_red {
            *o = 255;
        }
    }
    if !cfg.majority_filter {
        return raw;
    }
    majority3x3(&raw)
}

/// 3x3 majority vote on a 0/255 image with replicated borders: the 3x3 median, as
/// `cv2.medianBlur(mask, 3)` computes it on a binary mask.
pub(crate) fn majority3x3(m: &GrayImage) -> GrayImage {
    let w = m.width as usize;
    let h = m.height as usize;
    let mut out = GrayImage { width: m.width, height: m.height, data: vec![0; w * h] };
    for y in 0..h {
        let rows = [y.saturating_sub(1), y, (y + 1).min(h - 1)];
        for x in 0..w {
            let cols = [x.saturating_sub(1), x, (x + 1).min(w - 1)];
            let mut on = 0usize;
            for yy in rows {
                for xx in cols {
                    on += (m.data[yy * w + xx] != 0) as usize;
                }
            }
            if on >= 5 {
                out.data[y * w + x] = 255;
            }
        }
    }
    out
}

/// Camera image -> (rope mask, contour summaries right to left): the twin's whole
/// perception front end.
pub fn detect(img: &RgbImage, rope: &RopeMaskConfig, contours: &ContourConfig) -> (GrayImage, Vec<ContourSummary>) {
    let mask = rope_mask(img, rope);
    let summaries = summarise_mask(&mask, contours);
    (mask, summaries)
}

#[cfg(test)]
mod tests {
    use super::*;
    use cavepi_core::rng::Rng;

    /// A floor of colour `floor` with a red rope band `|y - (0.3 x + 100)| <= 8` and
    /// Gaussian noise of sd 2.5 on every channel.
    fn render(floor: [f64; 3], rope: [f64; 3], seed: u64) -> (RgbImage, Vec<bool>) {
        let (w, h) = (160u32, 120u32);
        let mut img = RgbImage::new(w, h);
        let mut truth = vec![false; (w * h) as usize];
        let mut rng = Rng::new(seed, 1);
        for y in 0..h {
            for x in 0..w {
                let on = ((y as f64) - (0.3 * x as f64 + 30.0)).abs() <= 8.0;
                truth[(y * w + x) as usize] = on;
                let c = if on { rope } else { floor };
                for (k, ck) in c.iter().enumerate() {
                    let v = (ck + rng.gauss(2.5)).round().clamp(0.0, 255.0);
                    img.data[((y * w + x) * 3) as usize + k] = v as u8;
                }
            }
        }
        (img, truth)
    }

    #[test]
    fn config_serde() {
        let d: RopeMaskConfig = serde_json::from_str("{}").unwrap();
        assert_eq!(d, RopeMaskConfig::default());
        assert!(serde_json::from_str::<RopeMaskConfig>(r#"{"red": 1}"#).is_err());
    }

    #[test]
    fn red_rope_on_noisy_floors_is_segmented_exactly() {
        let floors = [[128.0, 128.0, 128.0], [190.0, 170.0, 130.0], [60.0, 60.0, 65.0]];
        let ropes = [[200.0, 30.0, 30.0], [120.0, 25.0, 25.0]];
        for (i, f) in floors.iter().enumerate() {
            for (j, r) in ropes.iter().enumerate() {
                let (img, truth) = render(*f, *r, (i * 10 + j) as u64);
                let m = rope_mask(&img, &RopeMaskConfig::default());
                let wrong = m.data.iter().zip(&truth).filter(|(a, t)| (**a != 0) != **t).count();
                let bad: Vec<usize> = (0..truth.len()).filter(|&i| (m.data[i] != 0) != truth[i]).collect();
                assert_eq!(
                    wrong,
                    0,
                    "floor {f:?} rope {r:?}: {:?}",
                    bad.iter().map(|i| (i % 160, i / 160)).collect::<Vec<_>>()
                );
                let (_, s) = detect(&img, &RopeMaskConfig::default(), &ContourConfig::default());
                // Two long edges of the band, each entering and leaving the image.
                assert_eq!(s.len(), 2, "floor {f:?} rope {r:?}: {s:?}");
            }
        }
    }

    #[test]
    fn majority_removes_salt_noise() {
        let mut img = RgbImage::new(20, 20);
        for px in img.data.chunks_exact_mut(3) {
            px.copy_from_slice(&[100, 100, 100]);
        }
        img.data[(5 * 20 + 5) * 3..(5 * 20 + 5) * 3 + 3].copy_from_slice(&[220, 20, 20]);
        let raw = rope_mask(&img, &RopeMaskConfig { majority_filter: false, ..Default::default() });
        assert_eq!(raw.data.iter().filter(|v| **v == 255).count(), 1);
        let m = rope_mask(&img, &RopeMaskConfig::default());
        assert!(m.data.iter().all(|v| *v == 0));
    }

    #[test]
    fn odd_images() {
        let cfg = RopeMaskConfig::default();
        assert!(rope_mask(&RgbImage::new(0, 0), &cfg).data.is_empty());
        let one = RgbImage { width: 1, height: 1, data: vec![200, 30, 30] };
        assert_eq!(rope_mask(&one, &cfg).data, vec![255]);
        let white = RgbImage { width: 8, height: 4, data: vec![255; 96] };
        assert!(rope_mask(&white, &cfg).data.iter().all(|v| *v == 0));
        let short = RgbImage { width: 8, height: 4, data: vec![255; 5] };
        assert_eq!(rope_mask(&short, &cfg).data, vec![0; 32]);
        let all_red =
            RgbImage { width: 8, height: 4, data: [200u8, 30, 30].iter().copied().cycle().take(96).collect() };
        let (m, s) = detect(&all_red, &cfg, &ContourConfig::default());
        assert!(m.data.iter().all(|v| *v == 255));
        assert!(s.is_empty());
    }
}
