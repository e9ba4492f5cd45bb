//! Canny edge detection, reproducing `cv2.Canny(img, low, high)` with its defaults.
//!
//! The deployed CavePI code runs Canny on the segmentation mask before looking for
//! contours, so the contours the planner sees are the contours *of the edge map*, not of
//! the mask. Reproducing OpenCV's exact edge placement matters: on a 0/255 mask every
//! gradient magnitude is a multiple of 255, so ties between neighbours are the rule, and
//! which side of a step the edge lands on is decided purely by OpenCV's asymmetric
//! `>` / `>=` comparisons in non-maximum suppression.
//!
//! What is reproduced (OpenCV's `canny.cpp`, the non-IPP path):
//! * 3x3 Sobel derivatives (`apertureSize = 3`), `BORDER_REPLICATE`, in integers;
//! * L1 magnitude `|dx| + |dy|` (`L2gradient = false`);
//! * thresholds swapped when `low > high`, then floored to integers; a pixel is a
//!   candidate when `m > low` and strong when `m > high`;
//! * sector test with `TG22 = round(tan(22.5 deg) * 2^15)` in fixed point: horizontal
//!   neighbours when `|dy| * 2^15 < |dx| * TG22` (compared `m > left && m >= right`),
//!   vertical when `|dy| * 2^15 > |dx| * (TG22 + 2^16)` (`m > up && m >= down`), otherwise
//!   the diagonal selected by the signs of `dx`, `dy` with strict `>` on both sides;
//! * magnitudes outside the image are 0 (so border pixels can be edges);
//! * hysteresis with 8-connectivity from the strong pixels through the candidates.
//!
//! Output is 0/255, same size as the input.

use cavepi_core::messages::GrayImage;

/// Fixed-point shift of OpenCV's sector test.
const CANNY_SHIFT: u32 = 15;
/// `tan(22.5 deg)` in `CANNY_SHIFT` fixed point, rounded as OpenCV does (13573).
const TG22: i64 = 13573;

/// Map states, as in OpenCV: the pixel may belong to an edge.
const MAYBE: u8 = 0;
/// The pixel cannot belong to an edge.
const NOT_EDGE: u8 = 1;
/// The pixel is an edge.
const EDGE: u8 = 2;

/// Converts a threshold the way `cvFloor` does, guarding the cases where C++ would be
/// undefined: NaN counts as 0 (every non-zero gradient passes), infinities saturate.
fn floor_thresh(t: f64) -> i64 {
    if t.is_nan() {
        0
    } else {
        // Clamped so infinities map to huge finite values; magnitudes never exceed 2040.
        t.floor().clamp(-1.0e12, 1.0e12) as i64
    }
}

/// Column bitsets, one `Vec<u64>` of `words` per row.
struct Bits {
    words: usize,
    data: Vec<u64>,
}

impl Bits {
    fn new(words: usize, rows: usize) -> Self {
        Self { words, data: vec![0; words * rows] }
    }

    fn row(&self, y: usize) -> &[u64] {
        &self.data[y * self.words..(y + 1) * self.words]
    }

    fn row_mut(&mut self, y: usize) -> &mut [u64] {
        &mut self.data[y * self.words..(y + 1) * self.words]
    }
}

/// Bit `j` set where `a[j] != b[j]` (both 64 long or shorter at the row's end).
#[inline]
fn diff_word(a: &[u8], b: &[u8]) -> u64 {
    if a == b {
        return 0;
    }
    a.iter().zip(b).enumerate().fold(0u64, |acc, (j, (p, q))| acc | (((p != q) as u64) << j))
}

/// For every row, the columns whose 3x3 Sobel neighbourhood (with `BORDER_REPLICATE`) is not
/// constant. Everywhere else both derivatives are zero, so the magnitude is zero and no pixel
/// can pass non-maximum suppression (`0 > neighbour` is false): skipping those pixels changes
/// no output. A horizontal change between columns `c - 1` and `c` in rows `y - 1..=y + 1`
/// makes `x = c - 1, c` active; a vertical change at column `c` between row `y` and a
/// neighbour makes `x = c - 1..=c + 1` active. A segmentation mask is mostly constant, so
/// this leaves a few percent of the pixels (the OpenCV peer tests check the edges).
fn active_columns(img: &GrayImage) -> Bits {
    let w = img.width as usize;
    let h = img.height as usize;
    let words = w.div_ceil(64);
    let rows: Vec<&[u8]> = img.data[..w * h].chunks_exact(w).collect();
    // hz bit c: row[c] != row[c - 1] (c >= 1); vt bit c: rows y and y + 1 differ at c
    let mut hz = Bits::new(words, h);
    let mut vt = Bits::new(words, h.saturating_sub(1).max(1));
    for (y, r) in rows.iter().enumerate() {
        if r.iter().all(|&v| v == r[0]) {
            continue;
        }
        let out = hz.row_mut(y);
        for (k, o) in out.iter_mut().enumerate() {
            let c0 = (k * 64).max(1);
            let c1 = ((k + 1) * 64).min(w);
            if c0 < c1 {
                *o = diff_word(&r[c0..c1], &r[c0 - 1..c1 - 1]) << (c0 - k * 64);
            }
        }
    }
    for y in 0..h.saturating_sub(1) {
        let (a, b) = (rows[y], rows[y + 1]);
        if a == b {
            continue;
        }
        let out = vt.row_mut(y);
        for (k, o) in out.iter_mut().enumerate() {
            let (c0, c1) = (k * 64, ((k + 1) * 64).min(w));
            *o = diff_word(&a[c0..c1], &b[c0..c1]);
        }
    }
    let mut act = Bits::new(words, h);
    let zero = vec![0u64; words];
    let tail_mask = if w.is_multiple_of(64) { u64::MAX } else { (1u64 << (w % 64)) - 1 };
    for y in 0..h {
        let ym = y.saturating_sub(1);
        let yp = (y + 1).min(h - 1);
        let v_up = if y > 0 { vt.row(y - 1) } else { &zero };
        let v_dn = if y + 1 < h { vt.row(y) } else { &zero };
        let (h0, h1, h2) = (hz.row(ym), hz.row(y), hz.row(yp));
        let out = act.row_mut(y);
        for (k, o) in out.iter_mut().enumerate() {
            let hw = |k: usize| h0[k] | h1[k] | h2[k];
            let vw = |k: usize| v_up[k] | v_dn[k];
            let (hk, vk) = (hw(k), vw(k));
            // the next word's bit 0 shifted down into bit 63; the previous word's bit 63 up into bit 0
            let (h_next, v_next) = if k + 1 < words { (hw(k + 1) << 63, vw(k + 1) << 63) } else { (0, 0) };
            let v_prev = if k > 0 { vw(k - 1) >> 63 } else { 0 };
            // c -> {c - 1, c} for horizontal, c -> {c - 1, c, c + 1} for vertical changes
            *o = hk | (hk >> 1) | h_next | vk | (vk >> 1) | v_next | (vk << 1) | v_prev;
        }
        out[words - 1] &= tail_mask;
    }
    act
}

/// Calls `f(x)` for every set bit of a row bitset, in increasing `x`.
#[inline]
fn for_each_bit(row: &[u64], mut f: impl FnMut(usize)) {
    for (k, &word) in row.iter().enumerate() {
        let mut b = word;
        while b != 0 {
            let j = b.trailing_zeros() as usize;
            f(k * 64 + j);
            b &= b - 1;
        }
    }
}

/// Edge map of `img` as `cv2.Canny(img, low_thresh, high_thresh)` computes it (aperture 3,
/// L1 gradient). Thresholds are on the L1 Sobel magnitude (a 0 -> 255 step gives 1020).
///
/// Empty images give an empty image; any size works, including 1x1 (no gradient, so no
/// edges). Never panics.
pub fn canny(img: &GrayImage, low_thresh: f64, high_thresh: f64) -> GrayImage {
    let w = img.width as usize;
    let h = img.height as usize;
    let mut out = GrayImage { width: img.width, height: img.height, data: vec![0; w * h] };
    if w == 0 || h == 0 || img.data.len() < w * h {
        return out;
    }
    let (mut lo, mut hi) = (low_thresh, high_thresh);
    if lo > hi {
        std::mem::swap(&mut lo, &mut hi);
    }
    let low = floor_thresh(lo);
    let high = floor_thresh(hi);

    let act = active_columns(img);
    // 3x3 Sobel derivatives with BORDER_REPLICATE (as cv2.Sobel(img, CV_16S, 1, 0, 3) and
    // (0, 1, 3)) and their L1 magnitude, at the active pixels only, in a ring of three
    // magnitude rows (with a zero column either side) and two derivative rows, as OpenCV's
    // own loop: little memory, so no page faults on large frames.
    let mw = w + 2;
    let mut mag = [vec![0i64; mw], vec![0i64; mw], vec![0i64; mw]];
    let mut dxy = [vec![(0i32, 0i32); w], vec![(0i32, 0i32); w]];
    let px = |x: usize, y: usize| img.data[y * w + x] as i32;
    let sobel_row = |y: usize, mag_row: &mut [i64], d_row: &mut [(i32, i32)]| {
        mag_row.fill(0);
        let ym = y.saturating_sub(1);
        let yp = (y + 1).min(h - 1);
        for_each_bit(act.row(y), |x| {
            let xm = x.saturating_sub(1);
            let xp = (x + 1).min(w - 1);
            let gx = (px(xp, ym) - px(xm, ym)) + 2 * (px(xp, y) - px(xm, y)) + (px(xp, yp) - px(xm, yp));
            let gy = (px(xm, yp) - px(xm, ym)) + 2 * (px(x, yp) - px(x, ym)) + (px(xp, yp) - px(xp, ym));
            d_row[x] = (gx, gy);
            mag_row[x + 1] = (gx.abs() + gy.abs()) as i64;
        });
    };
    sobel_row(0, &mut mag[0], &mut dxy[0]);

    // Map with a frame of NOT_EDGE, as OpenCV's, so hysteresis never walks off the image.
    // Inactive pixels have zero magnitude and stay NOT_EDGE.
    let mut map = vec![NOT_EDGE; mw * (h + 2)];
    let mut stack: Vec<usize> = Vec::new();
    for y in 0..h {
        if y + 1 < h {
            let [a, b] = &mut dxy;
            sobel_row(y + 1, &mut mag[(y + 1) % 3], if y % 2 == 0 { b } else { a });
        } else {
            mag[(y + 1) % 3].fill(0);
        }
        let (up, mid, down) = (&mag[(y + 2) % 3], &mag[y % 3], &mag[(y + 1) % 3]);
        let d_row = &dxy[y % 2];
        for_each_bit(act.row(y), |x| {
            let c = x + 1; // column in the magnitude rows
            let m = mid[c];
            let mut keep = false;
            if m > low {
                let (xs, ys) = (d_row[x].0 as i64, d_row[x].1 as i64);
                let ax = xs.abs();
                let ay = ys.abs() << CANNY_SHIFT;
                let tg22x = ax * TG22;
                if ay < tg22x {
                    keep = m > mid[c - 1] && m >= mid[c + 1];
                } else {
                    let tg67x = tg22x + (ax << (CANNY_SHIFT + 1));
                    if ay > tg67x {
                        keep = m > up[c] && m >= down[c];
                    } else {
                        // Same signs: the (x-1, y-1) / (x+1, y+1) diagonal; else the other.
                        let (cu, cd) = if (xs ^ ys) < 0 { (c + 1, c - 1) } else { (c - 1, c + 1) };
                        keep = m > up[cu] && m > down[cd];
                    }
                }
            }
            if keep {
                let k = (y + 1) * mw + c;
                if m > high {
                    map[k] = EDGE;
                    stack.push(k);
                } else {
                    map[k] = MAYBE;
                }
            }
        });
    }

    // Hysteresis: grow the strong edges through 8-connected candidates.
    let offsets: [isize; 8] =
        [-1, 1, -(mw as isize) - 1, -(mw as isize), -(mw as isize) + 1, mw as isize - 1, mw as isize, mw as isize + 1];
    while let Some(k) = stack.pop() {
        for &o in &offsets {
            let n = (k as isize + o) as usize;
            if map[n] == MAYBE {
                map[n] = EDGE;
                stack.push(n);
            }
        }
    }

    for y in 0..h {
        for_each_bit(act.row(y), |x| {
            if map[(y + 1) * mw + x + 1] == EDGE {
                out.data[y * w + x] = 255;
            }
        });
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn img_from(w: u32, h: u32, f: impl Fn(u32, u32) -> u8) -> GrayImage {
        let mut im = GrayImage::new(w, h);
        for y in 0..h {
            for x in 0..w {
                im.data[(y * w + x) as usize] = f(x, y);
            }
        }
        im
    }

    fn edge_pixels(e: &GrayImage) -> Vec<(u32, u32)> {
        let mut v = Vec::new();
        for y in 0..e.height {
            for x in 0..e.width {
                if e.get(x, y) != 0 {
                    assert_eq!(e.get(x, y), 255);
                    v.push((x, y));
                }
            }
        }
        v
    }

    #[test]
    fn empty_and_tiny_images() {
        let e = canny(&GrayImage::new(0, 0), 50.0, 150.0);
        assert_eq!((e.width, e.height, e.data.len()), (0, 0, 0));
        let e = canny(&GrayImage::new(0, 7), 50.0, 150.0);
        assert!(e.data.is_empty());
        let one = GrayImage { width: 1, height: 1, data: vec![255] };
        assert_eq!(canny(&one, 50.0, 150.0).data, vec![0]);
        let col = img_from(1, 5, |_, y| if y < 2 { 0 } else { 255 });
        // A 1-px wide column still has a vertical gradient.
        assert_eq!(edge_pixels(&canny(&col, 50.0, 150.0)), vec![(0, 1)]);
    }

    #[test]
    fn flat_images_have_no_edges() {
        for v in [0u8, 255, 128] {
            let im = img_from(17, 9, |_, _| v);
            assert!(edge_pixels(&canny(&im, 50.0, 150.0)).is_empty());
        }
    }

    #[test]
    fn vertical_step_edge_is_on_the_left_pixel() {
        // Dark -> bright at x = 5|6: ties (1020 both sides) resolve to the left pixel.
        let im = img_from(12, 6, |x, _| if x <= 5 { 0 } else { 255 });
        let e = edge_pixels(&canny(&im, 50.0, 150.0));
        assert_eq!(e, (0..6).map(|y| (5, y)).collect::<Vec<_>>());
        // Bright -> dark: still the left pixel of the transition.
        let im = img_from(12, 6, |x, _| if x <= 5 { 255 } else { 0 });
        let e = edge_pixels(&canny(&im, 50.0, 150.0));
        assert_eq!(e, (0..6).map(|y| (5, y)).collect::<Vec<_>>());
    }

    #[test]
    fn horizontal_step_edge_is_on_the_upper_pixel() {
        let im = img_from(6, 10, |_, y| if y <= 3 { 0 } else { 255 });
        let e = edge_pixels(&canny(&im, 50.0, 150.0));
        assert_eq!(e, (0..6).map(|x| (x, 3)).collect::<Vec<_>>());
    }

    #[test]
    fn single_pixel_line_gives_edges_beside_it() {
        // A 1-px bright vertical line at x = 4: magnitude 1020 at x = 3 and 5, 0 on it.
        let im = img_from(9, 5, |x, _| if x == 4 { 255 } else { 0 });
        let e = edge_pixels(&canny(&im, 50.0, 150.0));
        let mut want = Vec::new();
        for y in 0..5 {
            want.push((3, y));
            want.push((5, y));
        }
        assert_eq!(e, want);
    }

    #[test]
    fn thresholds_and_hysteresis() {
        // A weak ramp step (magnitude 4 * 30 = 120) is between low and high: no seed,
        // so no edges; with low 50 / high 100 it is strong.
        let im = img_from(10, 4, |x, _| if x < 5 { 100 } else { 130 });
        assert!(edge_pixels(&canny(&im, 50.0, 150.0)).is_empty());
        assert_eq!(edge_pixels(&canny(&im, 50.0, 100.0)).len(), 4);
        // Swapped thresholds behave as OpenCV's (swapped back).
        assert_eq!(canny(&im, 100.0, 50.0), canny(&im, 50.0, 100.0));
        // Weak pixels connected to a strong one survive: step 30 on the top rows, 60
        // below; magnitudes 120 (weak) on top and 240 (strong) below, 8-connected.
        let im = img_from(10, 8, |x, y| {
            let hi = if y < 4 { 130 } else { 160 };
            if x < 5 {
                100
            } else {
                hi
            }
        });
        let e = edge_pixels(&canny(&im, 50.0, 150.0));
        assert!(e.contains(&(4, 0)), "weak top end kept via hysteresis: {e:?}");
        assert!(e.contains(&(4, 7)));
    }

    #[test]
    fn nan_and_infinite_thresholds_do_not_panic() {
        let im = img_from(8, 8, |x, _| if x < 4 { 0 } else { 255 });
        let _ = canny(&im, f64::NAN, f64::NAN);
        assert!(edge_pixels(&canny(&im, 50.0, f64::INFINITY)).is_empty());
        assert!(!edge_pixels(&canny(&im, f64::NEG_INFINITY, 150.0)).is_empty());
    }

    #[test]
    fn short_data_is_treated_as_empty() {
        let bad = GrayImage { width: 4, height: 4, data: vec![255; 3] };
        assert_eq!(canny(&bad, 50.0, 150.0).data, vec![0; 16]);
    }
}

#[cfg(test)]
mod active_tests {
    use super::*;

    /// The plain definition: a pixel is active when its replicated 3x3 window is not constant.
    fn active_naive(img: &GrayImage, x: usize, y: usize) -> bool {
        let (w, h) = (img.width as usize, img.height as usize);
        let v = |x: usize, y: usize| img.data[y * w + x];
        let c = v(x, y);
        let xs = [x.saturating_sub(1), x, (x + 1).min(w - 1)];
        let ys = [y.saturating_sub(1), y, (y + 1).min(h - 1)];
        ys.iter().any(|&yy| xs.iter().any(|&xx| v(xx, yy) != c))
    }

    #[test]
    fn active_columns_cover_every_non_constant_window() {
        let mut rng = cavepi_core::rng::Rng::new(5, 0);
        for (w, h) in [(1u32, 1u32), (64, 3), (65, 7), (130, 40), (200, 1), (1, 50)] {
            // sparse blobs, as a mask: mostly 0 with a few runs of 255 and 128
            let mut img = GrayImage::new(w, h);
            for _ in 0..(w * h / 20).max(1) {
                let i = (rng.next_u64() % (w as u64 * h as u64)) as usize;
                let run = 1 + (rng.next_u64() % 5) as usize;
                for k in i..(i + run).min(img.data.len()) {
                    img.data[k] = if k % 3 == 0 { 128 } else { 255 };
                }
            }
            let act = active_columns(&img);
            for y in 0..h as usize {
                let mut set = vec![false; w as usize];
                for_each_bit(act.row(y), |x| set[x] = true);
                for (x, &s) in set.iter().enumerate() {
                    // exactly the non-constant windows, never a column beyond the image
                    assert_eq!(s, active_naive(&img, x, y), "{w}x{h} at ({x}, {y})");
                }
            }
        }
    }
}
