//! Least-squares straight lines through contour points, as the deployed code fits them.
//!
//! The reference does `slope, intercept = np.polyfit(x, y, 1)` over a contour's points
//! and reports the segment from the smallest to the largest x on that line. The same
//! least-squares problem is solved here in closed form about the mean (numerically the
//! well-conditioned way), which agrees with numpy's scaled `lstsq` to rounding.
//!
//! Deliberate deviation: when every x is equal (a vertical contour, common for a rope
//! that runs straight down the image), `polyfit` is rank deficient; numpy warns and
//! returns a minimum-norm solution whose "segment" collapses to a point. Here such a
//! contour gives the vertical segment `x1 = x2 = x`, `y1 = min y`, `y2 = max y`, which is
//! what the line actually is.

use cavepi_core::messages::Segment;

/// A fitted line `y = slope * x + intercept`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LineFit {
    /// dy/dx.
    pub slope: f64,
    /// y at x = 0, px.
    pub intercept: f64,
}

/// Least-squares `y = a x + b` through the points, as `np.polyfit(x, y, 1)`; `None` when
/// there are no points or every x is equal (the fit is then undefined).
pub fn polyfit1(points: &[[i32; 2]]) -> Option<LineFit> {
    if points.is_empty() {
        return None;
    }
    let n = points.len() as f64;
    let xm = points.iter().map(|p| p[0] as f64).sum::<f64>() / n;
    let ym = points.iter().map(|p| p[1] as f64).sum::<f64>() / n;
    let (mut sxx, mut sxy) = (0.0f64, 0.0f64);
    for p in points {
        let dx = p[0] as f64 - xm;
        sxx += dx * dx;
        sxy += dx * (p[1] as f64 - ym);
    }
    // Integer inputs: sxx is exactly 0 only when all x are equal.
    if sxx <= 0.0 {
        return None;
    }
    let slope = sxy / sxx;
    Some(LineFit { slope, intercept: ym - slope * xm })
}

/// The segment the reference reports for a contour: the least-squares line evaluated at
/// the smallest and the largest x. A vertical contour gives the vertical segment spanning
/// its y range (see the module docs); no points give `None`.
pub fn fit_segment(points: &[[i32; 2]]) -> Option<Segment> {
    let first = points.first()?;
    let (mut xmin, mut xmax) = (first[0], first[0]);
    let (mut ymin, mut ymax) = (first[1], first[1]);
    for p in points {
        xmin = xmin.min(p[0]);
        xmax = xmax.max(p[0]);
        ymin = ymin.min(p[1]);
        ymax = ymax.max(p[1]);
    }
    match polyfit1(points) {
        Some(l) => {
            let (x1, x2) = (xmin as f64, xmax as f64);
            Some(Segment { x1, y1: l.slope * x1 + l.intercept, x2, y2: l.slope * x2 + l.intercept })
        }
        None => Some(Segment { x1: xmin as f64, y1: ymin as f64, x2: xmin as f64, y2: ymax as f64 }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exact_line() {
        let pts: Vec<[i32; 2]> = (0..6).map(|x| [x, 2 * x + 3]).collect();
        let l = polyfit1(&pts).unwrap();
        assert!((l.slope - 2.0).abs() < 1e-12);
        assert!((l.intercept - 3.0).abs() < 1e-12);
        let s = fit_segment(&pts).unwrap();
        assert_eq!((s.x1, s.x2), (0.0, 5.0));
        assert!((s.y1 - 3.0).abs() < 1e-12 && (s.y2 - 13.0).abs() < 1e-12);
    }

    #[test]
    fn hand_computed_fit() {
        // x = 0, 1, 2, 3; y = 1, 3, 2, 5: xm = 1.5, ym = 2.75, sxx = 5, sxy = 5.5.
        let pts = [[0, 1], [1, 3], [2, 2], [3, 5]];
        let l = polyfit1(&pts).unwrap();
        assert!((l.slope - 1.1).abs() < 1e-12);
        assert!((l.intercept - (2.75 - 1.1 * 1.5)).abs() < 1e-12);
        // Order of points does not matter.
        let l2 = polyfit1(&[[3, 5], [0, 1], [2, 2], [1, 3]]).unwrap();
        assert!((l.slope - l2.slope).abs() < 1e-12);
    }

    #[test]
    fn vertical_contour_fallback() {
        let pts = [[7, 9], [7, 2], [7, 30], [7, 4], [7, 11]];
        assert!(polyfit1(&pts).is_none());
        let s = fit_segment(&pts).unwrap();
        assert_eq!(s, Segment { x1: 7.0, y1: 2.0, x2: 7.0, y2: 30.0 });
    }

    #[test]
    fn degenerate_inputs() {
        assert!(polyfit1(&[]).is_none());
        assert!(fit_segment(&[]).is_none());
        let s = fit_segment(&[[4, 5]]).unwrap();
        assert_eq!(s, Segment { x1: 4.0, y1: 5.0, x2: 4.0, y2: 5.0 });
    }
}
