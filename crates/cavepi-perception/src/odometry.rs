//! Visual odometry on the down camera: how far the floor moved in the image between two
//! frames, by phase correlation.
//!
//! Each frame is turned into grey (BT.601 luma), averaged over `downsample` x `downsample`
//! blocks, cut to its centre (at most `crop_px` a side, in downsampled pixels), weighted with
//! a Hann window and Fourier transformed. The shift `d` of the new frame against the previous
//! one is the peak of the inverse transform of the normalised cross-power spectrum `F_new
//! conj(F_prev) / |F_new conj(F_prev)|` (a pure translation `new(x) = prev(x - d)` gives a
//! delta at `d`). The normalisation whitens the spectrum, so no other filtering is needed: a
//! linear filter applied to both frames cancels out. The peak is refined to a fraction of a
//! pixel from its larger neighbour along each axis: the peak of a shift between pixels is a
//! sampled sinc, whose neighbour ratio gives the fraction (Foroosh, Zerubia and Berthod
//! 2002; OpenCV's `cv2.phaseCorrelate` takes a weighted centroid instead). The peak's height
//! (about 1 for a pure translation, near 0 for noise) is the `response`.
//!
//! Limits: a translation only (a yaw between the frames blurs the peak; a turn in place gives
//! a low response and about no shift); shifts beyond half the analysed window alias; a
//! featureless floor gives a low response (the caller decides what to trust).

use cavepi_core::messages::RgbImage;
use rustfft::num_complex::Complex;
use rustfft::{Fft, FftPlanner};
use std::sync::Arc;

/// The floor's apparent motion from one frame to the next, in the full image's pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImageShift {
    /// Along u (image x, to the right), px.
    pub dx_px: f64,
    /// Along v (image y, down), px.
    pub dy_px: f64,
    /// The correlation peak's height: about 1 for a clean translation, near 0 for none.
    pub response: f64,
}

/// Phase correlation of consecutive frames of one size (see the module docs).
#[derive(Clone)]
pub struct PhaseCorrelator {
    /// The frames' size, px.
    frame: (usize, usize),
    /// The analysed window's size and its top-left corner, downsampled px.
    width: usize,
    height: usize,
    origin: (usize, usize),
    downsample: usize,
    window: Vec<f32>,
    row_fft: Arc<dyn Fft<f32>>,
    col_fft: Arc<dyn Fft<f32>>,
    row_ifft: Arc<dyn Fft<f32>>,
    col_ifft: Arc<dyn Fft<f32>>,
    /// The previous frame's spectrum.
    prev: Option<Vec<Complex<f32>>>,
}

impl std::fmt::Debug for PhaseCorrelator {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PhaseCorrelator")
            .field("width", &self.width)
            .field("height", &self.height)
            .field("downsample", &self.downsample)
            .field("has_previous", &self.prev.is_some())
            .finish()
    }
}

impl PhaseCorrelator {
    /// A correlator for frames of `width` x `height` px, downsampled by `downsample` (>= 1),
    /// on the centre of at most `crop_px` x `crop_px` downsampled pixels.
    pub fn new(width: u32, height: u32, downsample: u32, crop_px: u32) -> Self {
        let downsample = downsample.max(1) as usize;
        let (fw, fh) = ((width as usize / downsample).max(1), (height as usize / downsample).max(1));
        let crop = crop_px.max(2) as usize;
        let (w, h) = (fw.min(crop), fh.min(crop));
        let origin = ((fw - w) / 2, (fh - h) / 2);
        let hann = |n: usize| -> Vec<f64> {
            (0..n)
                .map(|i| {
                    if n > 1 {
                        0.5 - 0.5 * (2.0 * std::f64::consts::PI * i as f64 / (n - 1) as f64).cos()
                    } else {
                        1.0
                    }
                })
                .collect()
        };
        let (wx, wy) = (hann(w), hann(h));
        let window = wy.iter().flat_map(|y| wx.iter().map(move |x| (x * y) as f32)).collect();
        let mut planner = FftPlanner::new();
        Self {
            frame: (width as usize, height as usize),
            width: w,
            height: h,
            origin,
            downsample,
            window,
            row_fft: planner.plan_fft_forward(w),
            col_fft: planner.plan_fft_forward(h),
            row_ifft: planner.plan_fft_inverse(w),
            col_ifft: planner.plan_fft_inverse(h),
            prev: None,
        }
    }

    /// Forgets the previous frame (the next [`PhaseCorrelator::push`] gives `None`).
    pub fn reset(&mut self) {
        self.prev = None;
    }

    /// Takes the next frame: its shift against the previous one (`None` for the first frame
    /// or a frame of another size, which starts over).
    pub fn push(&mut self, image: &RgbImage) -> Option<ImageShift> {
        self.push_within(image, None)
    }

    /// [`PhaseCorrelator::push`] with the peak searched only among shifts of at most
    /// `max_shift_px` (full-image pixels) along each axis: a floor that repeats (tiles, a
    /// grating) correlates almost as well one period off, and a bound on how far the camera
    /// can have moved rules those peaks out.
    pub fn push_within(&mut self, image: &RgbImage, max_shift_px: Option<f64>) -> Option<ImageShift> {
        let (w, h, k) = (self.width, self.height, self.downsample);
        if (image.width as usize, image.height as usize) != self.frame
            || image.data.len() < image.width as usize * image.height as usize * 3
        {
            self.prev = None;
            return None;
        }
        let grey = downsampled_luma(image, k, self.origin, w, h);
        let mut spec: Vec<Complex<f32>> =
            grey.iter().zip(&self.window).map(|(v, win)| Complex::new(*v as f32 * win, 0.0)).collect();
        fft2(&mut spec, w, h, &self.row_fft, &self.col_fft);
        let prev = self.prev.replace(spec.clone())?;
        let mut cross: Vec<Complex<f32>> = spec
            .iter()
            .zip(&prev)
            .map(|(a, b)| {
                let c = a * b.conj();
                let m = c.norm();
                if m > 1e-20 {
                    c / m
                } else {
                    Complex::new(0.0, 0.0)
                }
            })
            .collect();
        fft2(&mut cross, w, h, &self.row_ifft, &self.col_ifft);
        let n = (w * h) as f64;
        let surf: Vec<f64> = cross.iter().map(|c| f64::from(c.re) / n).collect();
        let wrap = |p: isize, n: usize| if p > n as isize / 2 { p - n as isize } else { p } as f64;
        let reach = max_shift_px.map_or(f64::INFINITY, |m| m / k as f64);
        let (mut best, mut bi) = (f64::NEG_INFINITY, 0usize);
        for (i, v) in surf.iter().enumerate() {
            let (x, y) = (wrap((i % w) as isize, w), wrap((i / w) as isize, h));
            if *v > best && x.abs() <= reach && y.abs() <= reach {
                (best, bi) = (*v, i);
            }
        }
        let (px, py) = ((bi % w) as isize, (bi / w) as isize);
        // the peak of a shift between pixels is a sampled sinc: with the larger neighbour
        // c1 on one side, c(1) / c(0) = d / (1 - d) gives d = c1 / (c1 + c0) (Foroosh et al.)
        let value =
            |x: isize, y: isize| surf[y.rem_euclid(h as isize) as usize * w + x.rem_euclid(w as isize) as usize];
        let sub = |minus: f64, plus: f64| -> f64 {
            let (side, c1) = if plus >= minus { (1.0, plus) } else { (-1.0, minus) };
            if c1 > 0.0 && best > 0.0 {
                side * c1 / (c1 + best)
            } else {
                0.0
            }
        };
        let fx = sub(value(px - 1, py), value(px + 1, py));
        let fy = sub(value(px, py - 1), value(px, py + 1));
        Some(ImageShift {
            dx_px: (wrap(px, w) + fx) * k as f64,
            dy_px: (wrap(py, h) + fy) * k as f64,
            response: best.max(0.0),
        })
    }
}

/// The luma of the `w` x `h` window at `origin` of the image averaged over `k` x `k` blocks.
fn downsampled_luma(image: &RgbImage, k: usize, origin: (usize, usize), w: usize, h: usize) -> Vec<f64> {
    let stride = image.width as usize * 3;
    let mut out = vec![0.0; w * h];
    let norm = 1.0 / (k * k) as f64;
    for y in 0..h {
        for x in 0..w {
            let mut s = 0.0;
            for dy in 0..k {
                let row = &image.data[((origin.1 + y) * k + dy) * stride..];
                for dx in 0..k {
                    let p = &row[((origin.0 + x) * k + dx) * 3..];
                    s += 0.299 * f64::from(p[0]) + 0.587 * f64::from(p[1]) + 0.114 * f64::from(p[2]);
                }
            }
            out[y * w + x] = s * norm;
        }
    }
    out
}

/// In-place 2-D transform: every row, then every column.
fn fft2(data: &mut [Complex<f32>], w: usize, h: usize, row: &Arc<dyn Fft<f32>>, col: &Arc<dyn Fft<f32>>) {
    row.process(data);
    let mut column = vec![Complex::new(0.0, 0.0); h];
    for x in 0..w {
        for y in 0..h {
            column[y] = data[y * w + x];
        }
        col.process(&mut column);
        for y in 0..h {
            data[y * w + x] = column[y];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A smooth random texture sampled at (x - ox, y - oy): a sum of sinusoids, so a
    /// fractional shift is exact.
    fn texture(w: u32, h: u32, ox: f64, oy: f64) -> RgbImage {
        let waves: Vec<(f64, f64, f64)> = (0..40)
            .map(|i| {
                let a = i as f64 * 2.399;
                let f = 0.05 + 0.25 * ((i * 7919) % 97) as f64 / 97.0;
                (f * a.cos(), f * a.sin(), i as f64 * 1.3)
            })
            .collect();
        let mut data = Vec::with_capacity((w * h * 3) as usize);
        for y in 0..h {
            for x in 0..w {
                let (u, v) = (x as f64 - ox, y as f64 - oy);
                let s: f64 = waves.iter().map(|(kx, ky, p)| (kx * u + ky * v + p).sin()).sum::<f64>();
                let g = (128.0 + 12.0 * s).clamp(0.0, 255.0) as u8;
                data.extend_from_slice(&[g, g, g]);
            }
        }
        RgbImage { width: w, height: h, data }
    }

    #[test]
    fn recovers_a_known_shift_with_its_sign() {
        for (dx, dy) in [(6.0, 0.0), (-5.5, 1.25), (0.0, -9.0), (13.0, 7.0)] {
            let mut c = PhaseCorrelator::new(320, 240, 1, 1024);
            assert!(c.push(&texture(320, 240, 0.0, 0.0)).is_none());
            let s = c.push(&texture(320, 240, dx, dy)).unwrap();
            assert!((s.dx_px - dx).abs() < 0.35 && (s.dy_px - dy).abs() < 0.35, "({dx}, {dy}): {s:?}");
            assert!(s.response > 0.1, "{s:?}");
        }
    }

    /// A flat floor under the camera's own noise: nothing to correlate.
    #[test]
    fn a_featureless_floor_gives_a_low_response() {
        let mut state = 7u32;
        let mut noisy = || {
            let data = (0..160 * 120 * 3)
                .map(|_| {
                    state = state.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
                    90 + (state >> 29) as u8
                })
                .collect();
            RgbImage { width: 160, height: 120, data }
        };
        let mut c = PhaseCorrelator::new(160, 120, 1, 1024);
        c.push(&noisy());
        let s = c.push(&noisy()).unwrap();
        assert!(s.response < 0.05, "{s:?}");
    }

    /// Tiles with dark joints every 40 px over a faint texture, seen shifted by (ox, oy).
    fn tiles(ox: f64, oy: f64) -> RgbImage {
        let mut img = texture(320, 240, ox, oy);
        for y in 0..240u32 {
            for x in 0..320u32 {
                let (u, v) = ((x as f64 - ox).rem_euclid(40.0), (y as f64 - oy).rem_euclid(40.0));
                if u < 3.0 || v < 3.0 {
                    let k = ((y * 320 + x) * 3) as usize;
                    img.data[k..k + 3].copy_from_slice(&[40, 40, 40]);
                }
            }
        }
        img
    }

    #[test]
    fn a_bounded_search_finds_the_shift_inside_the_bound_and_nothing_beyond_it() {
        let (dx, dy) = (4.0, -3.0);
        let mut c = PhaseCorrelator::new(320, 240, 1, 1024);
        c.push_within(&tiles(0.0, 0.0), Some(15.0));
        let s = c.push_within(&tiles(dx, dy), Some(15.0)).unwrap();
        assert!((s.dx_px - dx).abs() < 0.5 && (s.dy_px - dy).abs() < 0.5, "{s:?}");
        // a shift beyond the bound is not reported as one inside it
        let shifted = |bound: Option<f64>| {
            let mut c = PhaseCorrelator::new(320, 240, 1, 1024);
            c.push(&texture(320, 240, 0.0, 0.0));
            c.push_within(&texture(320, 240, 13.0, 0.0), bound).unwrap()
        };
        let (far, free) = (shifted(Some(8.0)), shifted(None));
        assert!((free.dx_px - 13.0).abs() < 0.35, "{free:?}");
        assert!(far.dx_px.abs() <= 8.5 && far.dy_px.abs() <= 8.5, "{far:?}");
        assert!(far.response < 0.5 * free.response, "{far:?} against {free:?}");
    }

    #[test]
    fn a_frame_of_another_size_starts_over() {
        let mut c = PhaseCorrelator::new(320, 240, 1, 1024);
        c.push(&texture(320, 240, 0.0, 0.0));
        assert!(c.push(&texture(160, 120, 0.0, 0.0)).is_none());
        assert!(c.push(&texture(320, 240, 0.0, 0.0)).is_none());
        assert!(c.push(&texture(320, 240, 1.0, 0.0)).is_some());
    }
}
