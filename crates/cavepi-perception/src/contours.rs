//! Outer contours by Suzuki-Abe border following, as `cv2.findContours(img,
//! RETR_EXTERNAL, CHAIN_APPROX_SIMPLE)` returns them, plus `cv2.boundingRect` and the
//! spatial moments `cv2.moments` gives for a contour.
//!
//! The planner consumes contour point lists (line fits, centroids, bounding boxes), so the
//! traversal is reproduced step for step from OpenCV's classic implementation
//! (`icvFetchContour` and the raster scan of `cvFindNextContour`):
//!
//! * every non-zero pixel is foreground, 8-connectivity;
//! * the image is framed by a one-pixel zero border (OpenCV pads with `copyMakeBorder`),
//!   so objects touching the image edge are traced along the edge;
//! * the raster scan starts an outer border at a `0 -> 1` transition, unless the last
//!   border pixel met on the row to its left was marked as a left (positive) border, which
//!   means the transition is inside an object already traced: with `RETR_EXTERNAL` such
//!   borders (and all holes) are skipped;
//! * the trace searches clockwise from the west neighbour for the first step, then
//!   counter-clockwise (in image coordinates, y down) around each border pixel, marking
//!   pixels whose east neighbour was examined as background with a negative label;
//! * `CHAIN_APPROX_SIMPLE` keeps a point wherever the chain code changes direction;
//! * contours are returned in reverse order of discovery (OpenCV inserts each new contour
//!   at the head of its sibling list), i.e. the last one found by the raster scan first.

use cavepi_core::messages::GrayImage;

/// One outer contour: its simple-chain points (x, y) in pixel coordinates, in OpenCV's
/// traversal order (counter-clockwise on screen for an outer border).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Contour {
    /// Points (x, y), px.
    pub points: Vec<[i32; 2]>,
}

/// Chain-code steps (dx, dy): 0 east, then counter-clockwise on screen (1 = north-east).
const CODE_DELTAS: [[i32; 2]; 8] = [[1, 0], [1, -1], [0, -1], [-1, -1], [-1, 0], [-1, 1], [0, 1], [1, 1]];

/// Label given to traced border pixels (OpenCV's `nbd`, fixed at 2 for 8-bit images).
const NBD: i8 = 2;
/// Label of a traced pixel whose east neighbour is background (`nbd | -128`).
const NBD_RIGHT: i8 = NBD | -128;

/// Which border points a contour keeps (OpenCV's `CHAIN_APPROX_*`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ChainApprox {
    /// Every border pixel visited (`CHAIN_APPROX_NONE`); a pixel visited twice, as on a
    /// one-pixel-wide line, appears twice.
    None,
    /// Only the points where the chain changes direction (`CHAIN_APPROX_SIMPLE`), what
    /// the deployed code uses.
    Simple,
}

/// Traces one border starting at padded index `i0` (image pixel `pt`), outer border
/// semantics, returning its points. Mirrors `icvFetchContour`.
fn fetch_contour(
    img: &mut [i8],
    deltas: &[isize; 16],
    i0: usize,
    mut pt: [i32; 2],
    approx: ChainApprox,
) -> Vec<[i32; 2]> {
    let mut points = Vec::new();
    let at = |k: usize, d: isize| (k as isize + d) as usize;
    // Clockwise search from the west neighbour for the last border pixel i1.
    let s_end0 = 4usize;
    let mut s = s_end0;
    let mut i1;
    loop {
        s = (s + 7) & 7;
        i1 = at(i0, deltas[s]);
        if img[i1] != 0 || s == s_end0 {
            break;
        }
    }
    if s == s_end0 && img[i1] == 0 {
        // Isolated pixel.
        img[i0] = NBD_RIGHT;
        points.push(pt);
        return points;
    }
    // OpenCV's loop ends with `s == s_end` as the isolated test even when the west pixel
    // is non-zero; that cannot happen for an outer border (the west pixel is background).
    let mut i3 = i0;
    let mut prev_s = s ^ 4;
    loop {
        let s_end = s;
        let mut i4;
        loop {
            s += 1;
            i4 = at(i3, deltas[s]);
            if img[i4] != 0 || s >= 15 {
                break;
            }
        }
        s &= 7;
        // East neighbour examined and background: a right border pixel.
        if s.wrapping_sub(1) < s_end {
            img[i3] = NBD_RIGHT;
        } else if img[i3] == 1 {
            img[i3] = NBD;
        }
        if s != prev_s || approx == ChainApprox::None {
            points.push(pt);
            prev_s = s;
        }
        pt[0] += CODE_DELTAS[s][0];
        pt[1] += CODE_DELTAS[s][1];
        if i4 == i0 && i3 == i1 {
            break;
        }
        i3 = i4;
        s = (s + 4) & 7;
    }
    points
}

/// The outer borders of the non-zero regions of `binary`, as `cv2.findContours(binary,
/// cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)` returns them (same points, same order).
///
/// Holes, and objects inside holes, are ignored. Empty images give no contours.
pub fn find_external_contours(binary: &GrayImage) -> Vec<Contour> {
    find_external_contours_approx(binary, ChainApprox::Simple)
}

/// [`find_external_contours`] with a choice of chain approximation (`ChainApprox::None`
/// gives the full border, which the tests use to check the simple chains against).
pub fn find_external_contours_approx(binary: &GrayImage, approx: ChainApprox) -> Vec<Contour> {
    let w = binary.width as usize;
    let h = binary.height as usize;
    if w == 0 || h == 0 || binary.data.len() < w * h {
        return Vec::new();
    }
    // Padded 0/1 copy with a zero frame; i8 so traced pixels can carry OpenCV's labels.
    let pw = w + 2;
    let ph = h + 2;
    let mut img = vec![0i8; pw * ph];
    for (y, src) in binary.data[..w * h].chunks_exact(w).enumerate() {
        if src.iter().all(|&v| v == 0) {
            continue; // already zero (a mask is mostly empty rows)
        }
        let dst = &mut img[(y + 1) * pw + 1..(y + 1) * pw + 1 + w];
        for (d, &v) in dst.iter_mut().zip(src) {
            *d = (v != 0) as i8;
        }
    }
    let st = pw as isize;
    let base: [isize; 8] = [1, -st + 1, -st, -st - 1, -1, st - 1, st, st + 1];
    let mut deltas = [0isize; 16];
    deltas[..8].copy_from_slice(&base);
    deltas[8..].copy_from_slice(&base);

    let mut found: Vec<Contour> = Vec::new();
    for y in 1..ph - 1 {
        let row = y * pw;
        let mut prev: i8 = 0;
        let mut lnbd_x = 0usize;
        let mut x = 1usize;
        while x < pw - 1 {
            let p = img[row + x];
            if p == prev {
                // nothing happens until the value changes: jump to the next change
                let rest = &img[row + x..row + pw - 1];
                x += rest.iter().position(|&v| v != prev).unwrap_or(rest.len());
                continue;
            }
            let outer = prev == 0 && p == 1;
            if outer {
                if img[row + lnbd_x] > 0 {
                    // Inside an object already traced (RETR_EXTERNAL skips it).
                    prev = p;
                } else {
                    let pts = fetch_contour(&mut img, &deltas, row + x, [x as i32 - 1, y as i32 - 1], approx);
                    found.push(Contour { points: pts });
                    // The scan resumes after the start pixel, now labelled.
                    prev = img[row + x];
                    lnbd_x = x;
                }
            } else {
                if p == 0 && prev >= 1 && (prev as u8 & 0xFE) != 0 {
                    // A hole start (skipped); OpenCV still moves lnbd to the pixel
                    // before it when that pixel is labelled.
                    lnbd_x = x - 1;
                }
                prev = p;
                if (prev as u8 & 0xFE) != 0 {
                    lnbd_x = x;
                }
            }
            x += 1;
        }
    }
    found.reverse();
    found
}

/// Bounding box `[x, y, w, h]` of the points, as `cv2.boundingRect` gives it (inclusive
/// pixel extent, so a single point is 1x1). An empty contour gives all zeros.
pub fn bounding_rect(c: &Contour) -> [i32; 4] {
    let Some(first) = c.points.first() else {
        return [0; 4];
    };
    let (mut x0, mut y0, mut x1, mut y1) = (first[0], first[1], first[0], first[1]);
    for p in &c.points {
        x0 = x0.min(p[0]);
        y0 = y0.min(p[1]);
        x1 = x1.max(p[0]);
        y1 = y1.max(p[1]);
    }
    [x0, y0, x1 - x0 + 1, y1 - y0 + 1]
}

/// The spatial moments of order <= 1 of a contour polygon.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Moments {
    /// Area.
    pub m00: f64,
    /// First moment about x (sum x dA).
    pub m10: f64,
    /// First moment about y (sum y dA).
    pub m01: f64,
}

/// `m00`, `m10`, `m01` of the closed polygon through the points, exactly as
/// `cv2.moments(contour)` computes them: Green's formula over the edges (the last point
/// joined to the first), the sign normalised so that the area is positive whichever way
/// the polygon winds, and all zero when `|2 * area| <= FLT_EPSILON` (degenerate polygons,
/// such as a one-pixel-wide line traced out and back).
pub fn moments(c: &Contour) -> Moments {
    let n = c.points.len();
    if n == 0 {
        return Moments::default();
    }
    let (mut a00, mut a10, mut a01) = (0.0f64, 0.0f64, 0.0f64);
    let mut xp = c.points[n - 1][0] as f64;
    let mut yp = c.points[n - 1][1] as f64;
    for p in &c.points {
        let (xi, yi) = (p[0] as f64, p[1] as f64);
        let dxy = xp * yi - xi * yp;
        a00 += dxy;
        a10 += dxy * (xp + xi);
        a01 += dxy * (yp + yi);
        xp = xi;
        yp = yi;
    }
    if a00.abs() <= f32::EPSILON as f64 {
        return Moments::default();
    }
    let sign = if a00 > 0.0 { 1.0 } else { -1.0 };
    Moments { m00: a00 * 0.5 * sign, m10: a10 * sign / 6.0, m01: a01 * sign / 6.0 }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn img_from(w: u32, h: u32, f: impl Fn(i32, i32) -> bool) -> GrayImage {
        let mut im = GrayImage::new(w, h);
        for y in 0..h {
            for x in 0..w {
                if f(x as i32, y as i32) {
                    im.data[(y * w + x) as usize] = 255;
                }
            }
        }
        im
    }

    #[test]
    fn empty_images() {
        assert!(find_external_contours(&GrayImage::new(0, 0)).is_empty());
        assert!(find_external_contours(&GrayImage::new(5, 0)).is_empty());
        assert!(find_external_contours(&GrayImage::new(5, 5)).is_empty());
    }

    #[test]
    fn single_pixels() {
        let one = GrayImage { width: 1, height: 1, data: vec![255] };
        let c = find_external_contours(&one);
        assert_eq!(c, vec![Contour { points: vec![[0, 0]] }]);
        assert_eq!(bounding_rect(&c[0]), [0, 0, 1, 1]);
        assert_eq!(moments(&c[0]), Moments::default());
    }

    #[test]
    fn all_white_image_is_one_border_contour() {
        let im = img_from(6, 4, |_, _| true);
        let c = find_external_contours(&im);
        assert_eq!(c.len(), 1);
        assert_eq!(c[0].points, vec![[0, 0], [0, 3], [5, 3], [5, 0]]);
        assert_eq!(bounding_rect(&c[0]), [0, 0, 6, 4]);
    }

    #[test]
    fn filled_rectangle_corners_counter_clockwise() {
        let im = img_from(20, 15, |x, y| (3..=10).contains(&x) && (4..=8).contains(&y));
        let c = find_external_contours(&im);
        assert_eq!(c.len(), 1);
        // Start at the top-left, go down the left side first (as OpenCV does).
        assert_eq!(c[0].points, vec![[3, 4], [3, 8], [10, 8], [10, 4]]);
        assert_eq!(bounding_rect(&c[0]), [3, 4, 8, 5]);
        let m = moments(&c[0]);
        assert_eq!(m.m00, 7.0 * 4.0);
        assert!((m.m10 / m.m00 - 6.5).abs() < 1e-12);
        assert!((m.m01 / m.m00 - 6.0).abs() < 1e-12);
    }

    #[test]
    fn ring_gives_outer_border_only() {
        let im = img_from(30, 30, |x, y| {
            let inner = (10..=19).contains(&x) && (10..=19).contains(&y);
            let outer = (5..=24).contains(&x) && (5..=24).contains(&y);
            let island = (14..=15).contains(&x) && (14..=15).contains(&y);
            (outer && !inner) || island
        });
        let c = find_external_contours(&im);
        assert_eq!(c.len(), 1, "{c:?}");
        assert_eq!(c[0].points, vec![[5, 5], [5, 24], [24, 24], [24, 5]]);
    }

    #[test]
    fn two_blobs_last_found_first() {
        let im = img_from(30, 20, |x, y| {
            ((2..=5).contains(&x) && (2..=4).contains(&y)) || ((20..=25).contains(&x) && (10..=12).contains(&y))
        });
        let c = find_external_contours(&im);
        assert_eq!(c.len(), 2);
        assert_eq!(bounding_rect(&c[0]), [20, 10, 6, 3]);
        assert_eq!(bounding_rect(&c[1]), [2, 2, 4, 3]);
    }

    #[test]
    fn blob_touching_the_border_is_traced_along_it() {
        let im = img_from(10, 10, |x, y| x <= 3 && y <= 2);
        let c = find_external_contours(&im);
        assert_eq!(c.len(), 1);
        assert_eq!(c[0].points, vec![[0, 0], [0, 2], [3, 2], [3, 0]]);
        assert_eq!(moments(&c[0]).m00, 6.0);
    }

    #[test]
    fn diagonal_line_traced_out_and_back() {
        let im = img_from(10, 10, |x, y| x == y && (2..=6).contains(&x));
        let c = find_external_contours(&im);
        assert_eq!(c.len(), 1);
        assert_eq!(c[0].points, vec![[2, 2], [6, 6]]);
        assert_eq!(moments(&c[0]).m00, 0.0);
        // Anti-diagonal: starts at its top (right) end.
        let im = img_from(10, 10, |x, y| x + y == 9 && (2..=6).contains(&x));
        let c = find_external_contours(&im);
        assert_eq!(c[0].points, vec![[6, 3], [2, 7]]);
    }

    #[test]
    fn horizontal_and_vertical_lines() {
        let im = img_from(10, 10, |x, y| y == 4 && (1..=7).contains(&x));
        assert_eq!(find_external_contours(&im)[0].points, vec![[1, 4], [7, 4]]);
        let im = img_from(10, 10, |x, y| x == 4 && (1..=7).contains(&y));
        assert_eq!(find_external_contours(&im)[0].points, vec![[4, 1], [4, 7]]);
    }

    #[test]
    fn moments_of_a_square_either_winding() {
        let ccw = Contour { points: vec![[0, 0], [0, 4], [4, 4], [4, 0]] };
        let mut cw = ccw.clone();
        cw.points.reverse();
        for c in [ccw, cw] {
            let m = moments(&c);
            assert_eq!(m.m00, 16.0);
            assert_eq!(m.m10, 32.0);
            assert_eq!(m.m01, 32.0);
        }
        assert_eq!(moments(&Contour { points: vec![] }), Moments::default());
        assert_eq!(bounding_rect(&Contour { points: vec![] }), [0; 4]);
    }

    /// Seeded property test on random filled convex blobs (ellipses, some clipped by the
    /// image border): the simple chain is the full chain's direction changes, in order;
    /// every full-chain point is a foreground pixel with a background 4-neighbour (or on
    /// the image edge); and the polygon area matches the pixel count within the border
    /// length (Pick: area = pixels - border / 2 - 1 for a simple border).
    #[test]
    fn property_simple_chain_and_area_on_convex_blobs() {
        let mut rng = cavepi_core::rng::Rng::new(11, 5);
        for _ in 0..200 {
            let (w, h) = (20 + (rng.uniform() * 60.0) as u32, 20 + (rng.uniform() * 60.0) as u32);
            let cx = rng.uniform() * w as f64;
            let cy = rng.uniform() * h as f64;
            let (a, b) = (1.0 + rng.uniform() * 25.0, 1.0 + rng.uniform() * 25.0);
            let th = rng.uniform() * std::f64::consts::PI;
            let (c, s) = (th.cos(), th.sin());
            let im = img_from(w, h, |x, y| {
                let (dx, dy) = (x as f64 - cx, y as f64 - cy);
                let (u, v) = (c * dx + s * dy, -s * dx + c * dy);
                (u / a).powi(2) + (v / b).powi(2) <= 1.0
            });
            let pixels = im.data.iter().filter(|v| **v != 0).count();
            let simple = find_external_contours(&im);
            let full = find_external_contours_approx(&im, ChainApprox::None);
            if pixels == 0 {
                assert!(simple.is_empty() && full.is_empty());
                continue;
            }
            assert_eq!(simple.len(), 1, "convex blob is one contour");
            assert_eq!(full.len(), 1);
            let (sp, fp) = (&simple[0].points, &full[0].points);
            // Subsequence, in order, starting at the same point.
            assert_eq!(sp[0], fp[0]);
            let mut k = 0;
            for p in fp {
                if k < sp.len() && *p == sp[k] {
                    k += 1;
                }
            }
            assert_eq!(k, sp.len(), "simple {sp:?} not a subsequence of full {fp:?}");
            // Border pixels only.
            let fg =
                |x: i32, y: i32| x >= 0 && y >= 0 && x < w as i32 && y < h as i32 && im.get(x as u32, y as u32) != 0;
            for p in fp {
                assert!(fg(p[0], p[1]));
                let edge = !fg(p[0] - 1, p[1]) || !fg(p[0] + 1, p[1]) || !fg(p[0], p[1] - 1) || !fg(p[0], p[1] + 1);
                assert!(edge, "{p:?} is interior");
            }
            // Same polygon, so the same area, whichever chain.
            let (ms, mf) = (moments(&simple[0]), moments(&full[0]));
            assert!((ms.m00 - mf.m00).abs() < 1e-9);
            assert!((ms.m10 - mf.m10).abs() < 1e-6 * ms.m10.abs().max(1.0));
            let err = (pixels as f64 - ms.m00).abs();
            assert!(err <= fp.len() as f64, "area {} vs {pixels} px, border {}", ms.m00, fp.len());
            assert_eq!(bounding_rect(&simple[0]), bounding_rect(&full[0]));
        }
    }
}
