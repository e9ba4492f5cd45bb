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

/// 3x3 Sobel derivatives with `BORDER_REPLICATE`, as `cv2.Sobel(img, CV_16S, 1, 0, 3)`
/// and `(0, 1, 3)` give them. Returned row-major, `i32` (the values fit `i16`).
fn sobel3(img: &GrayImage) -> (Vec<i32>, Vec<i32>) {
    let w = img.width as usize;
    let h = img.height as usize;
    let mut dx = vec![0i32; w * h];
    let mut dy = vec![0i32; w * h];
    let px = |x: usize, y: usize| img.data[y * w + x] as i32;
    for y in 0..h {
        let ym = y.saturating_sub(1);
        let yp = (y + 1).min(h - 1);
        for x in 0..w {
            let xm = x.saturating_sub(1);
            let xp = (x + 1).min(w - 1);
            let gx = (px(xp, ym) - px(xm, ym)) + 2 * (px(xp, y) - px(xm, y)) + (px(xp, yp) - px(xm, yp));
            let gy = (px(xm, yp) - px(xm, ym)) + 2 * (px(x, yp) - px(x, ym)) + (px(xp, yp) - px(xp, ym));
            dx[y * w + x] = gx;
            dy[y * w + x] = gy;
        }
    }
    (dx, dy)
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

    let (dx, dy) = sobel3(img);
    // Magnitudes with a one-pixel zero frame, so neighbour look-ups never leave the buffer.
    let mw = w + 2;
    let mut mag = vec![0i64; mw * (h + 2)];
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            mag[(y + 1) * mw + x + 1] = (dx[i].abs() + dy[i].abs()) as i64;
        }
    }

    // Map with a frame of NOT_EDGE, as OpenCV's, so hysteresis never walks off the image.
    let mut map = vec![NOT_EDGE; mw * (h + 2)];
    let mut stack: Vec<usize> = Vec::new();
    for y in 0..h {
        for x in 0..w {
            let k = (y + 1) * mw + x + 1;
            let m = mag[k];
            let mut keep = false;
            if m > low {
                let xs = dx[y * w + x] as i64;
                let ys = dy[y * w + x] as i64;
                let ax = xs.abs();
                let ay = ys.abs() << CANNY_SHIFT;
                let tg22x = ax * TG22;
                if ay < tg22x {
                    keep = m > mag[k - 1] && m >= mag[k + 1];
                } else {
                    let tg67x = tg22x + (ax << (CANNY_SHIFT + 1));
                    if ay > tg67x {
                        keep = m > mag[k - mw] && m >= mag[k + mw];
                    } else {
                        // Same signs: the (x-1, y-1) / (x+1, y+1) diagonal; else the other.
                        let s: isize = if (xs ^ ys) < 0 { -1 } else { 1 };
                        let up = (k as isize - mw as isize - s) as usize;
                        let down = (k as isize + mw as isize + s) as usize;
                        keep = m > mag[up] && m > mag[down];
                    }
                }
            }
            if keep {
                if m > high {
                    map[k] = EDGE;
                    stack.push(k);
                } else {
                    map[k] = MAYBE;
                }
            } else {
                map[k] = NOT_EDGE;
            }
        }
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
        for x in 0..w {
            if map[(y + 1) * mw + x + 1] == EDGE {
                out.data[y * w + x] = 255;
            }
        }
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
