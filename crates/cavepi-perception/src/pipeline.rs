//! The deployed post-processing chain, from a 0/255 mask to contour summaries.
//!
//! Mirrors the reference `postprocess` after the mask: `cv2.Canny(mask, 50, 150)` ->
//! `cv2.findContours(RETR_EXTERNAL, CHAIN_APPROX_SIMPLE)` -> sort by bounding-box x,
//! descending (the robot's forward direction is image +x) -> a least-squares segment for
//! every contour of at least 5 points, and a centroid per contour.
//!
//! Deviation from the reference, on purpose: the reference drops the centroid of a
//! contour whose polygon area `m00` is zero, which silently misaligns its `centroids` list
//! with its `contours` list. A one-pixel-wide edge traced out and back (the usual Canny
//! contour of a rope running off the image on both sides) encloses no area, so here it
//! gets the mean of its points instead and every summary has a centroid.

use crate::canny::canny;
use crate::contours::{bounding_rect, find_external_contours, moments, Contour};
use crate::linefit::fit_segment;
use cavepi_core::messages::{ContourSummary, GrayImage, LineObservation};
use serde::{Deserialize, Serialize};
use std::borrow::Cow;

/// Tunables of the mask post-processing; the defaults are the deployed values.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ContourConfig {
    /// Canny lower hysteresis threshold on the L1 Sobel magnitude (deployed: 50).
    pub canny_low: f64,
    /// Canny upper hysteresis threshold (deployed: 150).
    pub canny_high: f64,
    /// Fewest simple-chain points for a line fit (deployed: 5).
    pub min_fit_points: usize,
    /// Connected regions of the mask (8-connected) with fewer pixels than this are cleared
    /// before anything reads the mask ([`remove_small_regions`]): a speck filter for a
    /// network's isolated false positives, which Algorithm 1 would otherwise take as the
    /// waypoint when they lie farthest from the image centre. Frame pixels. 0 (the default,
    /// as the paper and the deployed code) keeps every pixel.
    pub min_region_px: usize,
    /// Regions with less than this fraction of the largest region's pixels are cleared too
    /// ([`remove_small_regions`]): pieces of a root or a stain beside the line. For the
    /// planner the largest region is the largest in its forward region of interest
    /// ([`planner_view`]); for the mask samples, the largest in the whole frame. 0 (the
    /// default, as the paper) keeps them.
    pub min_region_frac: f64,
}

impl Default for ContourConfig {
    fn default() -> Self {
        Self { canny_low: 50.0, canny_high: 150.0, min_fit_points: 5, min_region_px: 0, min_region_frac: 0.0 }
    }
}

impl ContourConfig {
    /// Checks the values a user can set: `Err((field, why))` for the first one out of range.
    pub fn check(&self) -> Result<(), (String, String)> {
        let bad = |field: &str, why: &str| Err((field.to_string(), why.to_string()));
        if !(self.canny_low.is_finite() && self.canny_low >= 0.0) {
            return bad("canny_low", "must be a finite number, 0 or above");
        }
        if !(self.canny_high.is_finite() && self.canny_high >= self.canny_low) {
            return bad("canny_high", "must be a finite number, canny_low or above");
        }
        if !(0.0..=1.0).contains(&self.min_region_frac) {
            return bad("min_region_frac", "must be in [0, 1]");
        }
        Ok(())
    }
}

/// Below this |m00| a polygon counts as enclosing no area (m00 is a multiple of 0.5 for
/// integer points, so any threshold in (0, 0.5) is equivalent).
const MIN_AREA: f64 = 1e-9;

/// Summarises one contour: centroid, bounding box, point count and (when it has at least
/// `min_fit_points` points) its fitted segment.
pub fn summarise_contour(c: &Contour, min_fit_points: usize) -> ContourSummary {
    let m = moments(c);
    let centroid_px = if m.m00.abs() > MIN_AREA { [m.m10 / m.m00, m.m01 / m.m00] } else { point_mean(c) };
    let n_points = c.points.len();
    ContourSummary {
        centroid_px,
        bbox_px: bounding_rect(c),
        n_points,
        segment: if n_points >= min_fit_points { fit_segment(&c.points) } else { None },
    }
}

/// Mean of the contour's points ([0, 0] for none, which the tracer never produces).
fn point_mean(c: &Contour) -> [f64; 2] {
    if c.points.is_empty() {
        return [0.0, 0.0];
    }
    let n = c.points.len() as f64;
    let sx: f64 = c.points.iter().map(|p| p[0] as f64).sum();
    let sy: f64 = c.points.iter().map(|p| p[1] as f64).sum();
    [sx / n, sy / n]
}

/// The external contours of the mask's Canny edges, sorted by bounding-box x from right
/// to left, as the reference sorts them (`sorted(..., reverse=True)` is stable: contours
/// with equal x keep OpenCV's order).
pub fn sorted_edge_contours(mask: &GrayImage, cfg: &ContourConfig) -> Vec<Contour> {
    let edges = canny(mask, cfg.canny_low, cfg.canny_high);
    let mut contours = find_external_contours(&edges);
    contours.sort_by_key(|c| std::cmp::Reverse(bounding_rect(c)[0]));
    contours
}

/// Mask -> contour summaries, right to left (see the module docs).
pub fn summarise_mask(mask: &GrayImage, cfg: &ContourConfig) -> Vec<ContourSummary> {
    sorted_edge_contours(mask, cfg).iter().map(|c| summarise_contour(c, cfg.min_fit_points)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn band_mask(w: u32, h: u32, f: impl Fn(u32, u32) -> bool) -> GrayImage {
        let mut im = GrayImage::new(w, h);
        for y in 0..h {
            for x in 0..w {
                if f(x, y) {
                    im.data[(y * w + x) as usize] = 255;
                }
            }
        }
        im
    }

    #[test]
    fn config_defaults_and_serde() {
        let c = ContourConfig::default();
        assert_eq!(
            (c.canny_low, c.canny_high, c.min_fit_points, c.min_region_px, c.min_region_frac),
            (50.0, 150.0, 5, 0, 0.0)
        );
        let d: ContourConfig = serde_json::from_str("{}").unwrap();
        assert_eq!(d, c);
        let d: ContourConfig = serde_json::from_str(r#"{"min_fit_points": 3}"#).unwrap();
        assert_eq!(d.min_fit_points, 3);
        assert!(serde_json::from_str::<ContourConfig>(r#"{"canny_lo": 3}"#).is_err());
    }

    #[test]
    fn odd_masks_do_not_panic() {
        let cfg = ContourConfig::default();
        assert!(summarise_mask(&GrayImage::new(0, 0), &cfg).is_empty());
        assert!(summarise_mask(&GrayImage { width: 1, height: 1, data: vec![255] }, &cfg).is_empty());
        let white = GrayImage { width: 40, height: 30, data: vec![255; 1200] };
        assert!(summarise_mask(&white, &cfg).is_empty());
        assert!(summarise_mask(&GrayImage::new(40, 30), &cfg).is_empty());
    }

    #[test]
    fn vertical_band_gives_two_zero_area_edges_right_to_left() {
        // A band x in [20, 29] over the full height: Canny puts edges at x = 19 and 29.
        let m = band_mask(64, 48, |x, _| (20..=29).contains(&x));
        let s = summarise_mask(&m, &ContourConfig::default());
        assert_eq!(s.len(), 2, "{s:?}");
        assert_eq!(s[0].bbox_px, [29, 0, 1, 48]);
        assert_eq!(s[1].bbox_px, [19, 0, 1, 48]);
        // Out and back along a vertical line: 2 points, centroid = their mean.
        assert_eq!(s[0].n_points, 2);
        assert_eq!(s[0].centroid_px, [29.0, 23.5]);
        assert!(s[0].segment.is_none());
    }

    #[test]
    fn blob_has_area_centroid_and_segment() {
        let m = band_mask(64, 48, |x, y| (10..=40).contains(&x) && (20..=25).contains(&y));
        let s = summarise_mask(&m, &ContourConfig::default());
        assert_eq!(s.len(), 1);
        let c = s[0].centroid_px;
        assert!((c[0] - 25.0).abs() < 1.0 && (c[1] - 22.5).abs() < 1.0, "{c:?}");
        assert!(s[0].n_points >= 4);
        let cfg = ContourConfig { min_fit_points: 1, ..Default::default() };
        let seg = summarise_mask(&m, &cfg)[0].segment.unwrap();
        assert!(seg.x1 <= seg.x2);
    }

    #[test]
    fn equal_x_keeps_opencv_order() {
        // Two identical horizontal bars one above the other: same bbox x; OpenCV lists
        // the lower one first and the stable sort must keep it first.
        let m = band_mask(64, 48, |x, y| (10..=40).contains(&x) && ((5..=8).contains(&y) || (30..=33).contains(&y)));
        let s = summarise_mask(&m, &ContourConfig::default());
        assert_eq!(s.len(), 2);
        assert_eq!(s[0].bbox_px[0], s[1].bbox_px[0]);
        assert!(s[0].bbox_px[1] > s[1].bbox_px[1]);
    }
}

/// External contours of the mask itself (its connected regions, Suzuki-Abe, simple chain),
/// sorted by bounding-box x descending like [`summarise_mask`], with area centroids.
pub fn summarise_regions(mask: &GrayImage, cfg: &ContourConfig) -> Vec<ContourSummary> {
    let mut contours = find_external_contours(mask);
    contours.sort_by_key(|c| std::cmp::Reverse(bounding_rect(c)[0]));
    contours.iter().map(|c| summarise_contour(c, cfg.min_fit_points)).collect()
}

/// Clears every 8-connected region of non-zero pixels with fewer than `min_px` pixels, or
/// with less than `min_frac_of_largest` of the largest region's pixels; the rest of the mask
/// is untouched. `min_px <= 1` and `min_frac_of_largest <= 0` change nothing. Regions are
/// those of [`find_external_contours`] (8-connectivity), so a cleared region is exactly one
/// contour fewer.
pub fn remove_small_regions(mask: &mut GrayImage, min_px: usize, min_frac_of_largest: f64) {
    let w = mask.width as usize;
    let h = mask.height as usize;
    let relative = min_frac_of_largest > 0.0;
    if (min_px <= 1 && !relative) || w == 0 || h == 0 || mask.data.len() < w * h {
        return;
    }
    // Label the regions by flood fill (label 0: background), counting their pixels.
    let mut label = vec![0u32; w * h];
    let mut size: Vec<usize> = vec![0];
    let mut stack: Vec<usize> = Vec::new();
    for start in 0..w * h {
        if mask.data[start] == 0 || label[start] != 0 {
            continue;
        }
        let id = size.len() as u32;
        let mut n = 0usize;
        label[start] = id;
        stack.push(start);
        while let Some(i) = stack.pop() {
            n += 1;
            let (x, y) = (i % w, i / w);
            for ny in y.saturating_sub(1)..=(y + 1).min(h - 1) {
                for nx in x.saturating_sub(1)..=(x + 1).min(w - 1) {
                    let j = ny * w + nx;
                    if mask.data[j] != 0 && label[j] == 0 {
                        label[j] = id;
                        stack.push(j);
                    }
                }
            }
        }
        size.push(n);
    }
    let largest = size.iter().copied().max().unwrap_or(0);
    let keep: Vec<bool> =
        size.iter().map(|&n| n >= min_px && (!relative || n as f64 >= min_frac_of_largest * largest as f64)).collect();
    for (v, &l) in mask.data.iter_mut().zip(&label) {
        if l != 0 && !keep[l as usize] {
            *v = 0;
        }
    }
}

/// Clears the aft part of a down-camera mask, keeping the columns `u >= (1 - forward_frac) w`
/// (image +u is the robot's forward direction).
///
/// Why: a camera looking straight down sees the line behind the robot as well as ahead of
/// it, and Algorithm 1's contour centroid is then pulled towards the line already covered
/// (at a corner ahead it points sideways, on a straight line it sits on the image centre
/// where psi is undefined). Searching only ahead of the camera keeps the waypoint ahead.
/// `forward_frac = 1` keeps the whole image (the paper's literal algorithm).
pub fn forward_roi(mask: &mut GrayImage, forward_frac: f64) {
    let w = mask.width as usize;
    if w == 0 {
        return;
    }
    let keep_from = (((1.0 - forward_frac.clamp(0.0, 1.0)) * w as f64).round() as usize).min(w);
    for row in mask.data.chunks_mut(w) {
        row[..keep_from].fill(0);
    }
}

/// The whole frame after the region filter (`cfg.min_region_px`, `cfg.min_region_frac`:
/// [`remove_small_regions`]), as the mask samples and the paper's estimator read it. Borrows
/// the mask when the filter is off.
pub fn filtered_frame<'a>(mask: &'a GrayImage, cfg: &ContourConfig) -> Cow<'a, GrayImage> {
    if cfg.min_region_px <= 1 && cfg.min_region_frac <= 0.0 {
        return Cow::Borrowed(mask);
    }
    let mut m = mask.clone();
    remove_small_regions(&mut m, cfg.min_region_px, cfg.min_region_frac);
    Cow::Owned(m)
}

/// The mask the planner reads: the speck filter (`cfg.min_region_px`) on the whole mask, the
/// forward region of interest ([`forward_roi`]), then the relative filter
/// (`cfg.min_region_frac`) among the regions left in that view. So "the largest region" is the
/// largest one the planner sees: where a marker on the line splits it in two and the piece
/// behind the camera, with a root lying across it, is the larger, the forward piece is kept
/// (judged on the whole frame, it would be cleared and the view left empty). Borrows the mask
/// when nothing changes it.
pub fn planner_view<'a>(mask: &'a GrayImage, cfg: &ContourConfig, forward_frac: f64) -> Cow<'a, GrayImage> {
    let specks = cfg.min_region_px > 1;
    let relative = cfg.min_region_frac > 0.0;
    if !specks && !relative && forward_frac >= 1.0 {
        return Cow::Borrowed(mask);
    }
    let mut m = mask.clone();
    remove_small_regions(&mut m, cfg.min_region_px, 0.0);
    forward_roi(&mut m, forward_frac);
    remove_small_regions(&mut m, 0, cfg.min_region_frac);
    Cow::Owned(m)
}

#[cfg(test)]
mod roi_tests {
    use super::*;

    #[test]
    fn roi_keeps_the_forward_half() {
        let mut m = GrayImage { width: 4, height: 2, data: vec![255; 8] };
        forward_roi(&mut m, 0.5);
        assert_eq!(m.data, vec![0, 0, 255, 255, 0, 0, 255, 255]);
        let mut m = GrayImage { width: 4, height: 1, data: vec![255; 4] };
        forward_roi(&mut m, 1.0);
        assert_eq!(m.data, vec![255; 4]);
        forward_roi(&mut m, 0.0);
        assert_eq!(m.data, vec![0; 4]);
    }

    /// A 3 x 2 bar (6 px), a diagonal pair (2 px, one region under 8-connectivity), a single
    /// pixel and a 10 x 4 block (40 px) in a 16 x 12 mask.
    fn specks() -> GrayImage {
        let mut m = GrayImage::new(16, 12);
        let mut set = |x: usize, y: usize| m.data[y * 16 + x] = 255;
        for (x, y) in [(1, 1), (2, 1), (3, 1), (1, 2), (2, 2), (3, 2)] {
            set(x, y);
        }
        set(8, 1);
        set(9, 2);
        set(14, 1);
        for y in 6..10 {
            for x in 3..13 {
                set(x, y);
            }
        }
        m
    }

    #[test]
    fn small_regions_are_cleared_and_large_ones_kept_whole() {
        let m0 = specks();
        assert_eq!(find_external_contours(&m0).len(), 4);
        let count = |m: &GrayImage| m.data.iter().filter(|&&v| v != 0).count();
        let filtered = |min_px: usize, frac: f64| {
            let mut m = m0.clone();
            remove_small_regions(&mut m, min_px, frac);
            m
        };
        // min 2: only the single pixel goes; the diagonal pair is one 2-px region
        let m = filtered(2, 0.0);
        assert_eq!(count(&m), 6 + 2 + 40);
        assert_eq!(m.data[16 + 14], 0);
        assert_eq!(find_external_contours(&m).len(), 3);
        // min 6: a region of exactly 6 px is kept
        assert_eq!(count(&filtered(6, 0.0)), 6 + 40);
        // min 7: only the block is left, untouched
        let m = filtered(7, 0.0);
        assert_eq!(count(&m), 40);
        let block: Vec<usize> = (0..m.data.len()).filter(|&i| m0.data[i] != 0 && (6..10).contains(&(i / 16))).collect();
        assert!(block.iter().all(|&i| m.data[i] == 255));
        // 0 and 1 change nothing; more than every region clears the mask
        for k in [0, 1] {
            assert_eq!(filtered(k, 0.0), m0);
        }
        assert_eq!(count(&filtered(41, 0.0)), 0);
        remove_small_regions(&mut GrayImage::new(0, 0), 5, 0.5);
        // relative to the largest (40 px): 0.15 of it is 6 px, so the 6-px bar stays
        assert_eq!(count(&filtered(0, 0.15)), 6 + 40);
        assert_eq!(count(&filtered(0, 0.16)), 40);
        // both bounds: the larger one decides
        assert_eq!(count(&filtered(2, 0.01)), 6 + 2 + 40);
        assert_eq!(count(&filtered(0, 1.0)), 40, "the largest region is always kept");
    }
}

/// A whole [`LineObservation`] from a frame-sized 0/255 mask, as the twin, `cavepi detect` and
/// `cavepi run` build it: the 4-px mask samples of [`filtered_frame`] (the region filter,
/// off by default), then, on the planner's view
/// ([`planner_view`]: the forward region of interest, `forward_frac = 1` for the whole image,
/// filtered the same way), the deployed chain's edge contours ([`summarise_mask`]) and the
/// paper's mask regions ([`summarise_regions`]).
pub fn observe(
    mask: &GrayImage,
    cfg: &ContourConfig,
    forward_frac: f64,
    t_capture_s: f64,
    t_s: f64,
) -> LineObservation {
    let mask_samples_px = filtered_frame(mask, cfg).samples(cavepi_core::messages::MASK_SAMPLE_STEP_PX);
    let view = planner_view(mask, cfg, forward_frac);
    let m = view.as_ref();
    LineObservation {
        t_capture_s,
        t_s,
        width_px: mask.width,
        height_px: mask.height,
        contours: summarise_mask(m, cfg),
        regions: summarise_regions(m, cfg),
        mask_samples_px,
    }
}

#[cfg(test)]
mod observe_tests {
    use super::*;

    #[test]
    fn observe_matches_the_parts() {
        let mut m = GrayImage { width: 64, height: 48, data: vec![0; 64 * 48] };
        for y in 20..26 {
            for x in 5..60 {
                m.data[y * 64 + x] = 255;
            }
        }
        let cfg = ContourConfig::default();
        let o = observe(&m, &cfg, 1.0, 1.0, 1.25);
        assert_eq!(o.contours, summarise_mask(&m, &cfg));
        assert_eq!(o.regions, summarise_regions(&m, &cfg));
        assert_eq!((o.width_px, o.height_px, o.t_capture_s, o.t_s), (64, 48, 1.0, 1.25));
        assert_eq!(o.mask_samples_px, m.samples(cavepi_core::messages::MASK_SAMPLE_STEP_PX));
        let half = observe(&m, &cfg, 0.5, 0.0, 0.0);
        assert!(half.regions[0].bbox_px[0] >= 32);
        assert_eq!(half.mask_samples_px, o.mask_samples_px, "samples come from the whole mask");
        // a 2 x 2 speck in the far corner: Algorithm 1's farthest region until it is filtered
        for y in 0..2 {
            for x in 60..62 {
                m.data[y * 64 + x] = 255;
            }
        }
        let raw = observe(&m, &cfg, 1.0, 0.0, 0.0);
        assert_eq!(raw.regions.len(), 2);
        assert_ne!(raw.mask_samples_px, o.mask_samples_px, "the speck is on the sample grid");
        let filtered = ContourConfig { min_region_px: 5, ..cfg };
        let f = observe(&m, &filtered, 1.0, 0.0, 0.0);
        assert_eq!(f.regions, o.regions);
        assert_eq!(f.contours, o.contours);
        assert_eq!(f.mask_samples_px, o.mask_samples_px);
        let relative = ContourConfig { min_region_frac: 0.1, ..cfg };
        assert_eq!(observe(&m, &relative, 1.0, 1.0, 1.25), o);
    }

    #[test]
    fn the_largest_region_is_the_largest_the_planner_sees() {
        // a line split by a marker at x 30..34; behind the marker a root crosses it, which
        // makes that piece (276 px) the frame's largest region; ahead of it, 156 px of line
        let mut m = GrayImage { width: 64, height: 48, data: vec![0; 64 * 48] };
        for y in 0..48 {
            for x in 0..64 {
                let band = (20..26).contains(&y) && ((5..30).contains(&x) || (34..60).contains(&x));
                if band || (14..17).contains(&x) {
                    m.data[y * 64 + x] = 255;
                }
            }
        }
        let largest = ContourConfig { min_region_frac: 1.0, ..ContourConfig::default() };
        let o = observe(&m, &largest, 0.5, 0.0, 0.0);
        assert_eq!(o.regions.len(), 1);
        assert_eq!(o.regions[0].bbox_px[0], 34, "the forward piece");
        // the whole-frame filter, which the samples read, keeps the piece behind instead
        let mut whole = m.clone();
        remove_small_regions(&mut whole, 0, 1.0);
        assert_eq!((whole.data[22 * 64 + 40], whole.data[22 * 64 + 15]), (0, 255));
        assert_eq!(o.mask_samples_px, whole.samples(cavepi_core::messages::MASK_SAMPLE_STEP_PX));
        // with the whole image in view both are the same
        assert_eq!(planner_view(&m, &largest, 1.0).as_ref(), &whole);
        // the speck filter counts a region's pixels in the whole frame: the piece behind passes
        // 150 px with its 276, though only 126 of them are in a view that starts at x = 16
        let specks = ContourConfig { min_region_px: 150, ..ContourConfig::default() };
        let v = planner_view(&m, &specks, 0.75);
        assert_eq!((v.data[2 * 64 + 16], v.data[2 * 64 + 15]), (255, 0));
        // nothing to change: the mask itself
        assert!(matches!(planner_view(&m, &ContourConfig::default(), 1.0), Cow::Borrowed(_)));
    }
}
