//! The built world's geometry: the floor as a depth function of (n, e), the walls as vertical
//! planes, and the caveline as a polyline of capsules in NED metres, with their queries.

use super::spec::{Axis, CavelineSpec, FloorSpec, WallSpec, BURY_RAMP_M};

/// The floor as a depth function.
#[derive(Debug, Clone)]
pub enum Floor {
    /// Constant depth, m.
    Flat(f64),
    /// Piecewise-linear profile along an axis.
    Slopes {
        /// The axis.
        axis: Axis,
        /// (coordinate, depth) pairs.
        profile: Vec<[f64; 2]>,
    },
    /// Bilinear grid.
    Heightmap {
        /// Origin (n, e), m.
        origin: [f64; 2],
        /// Spacing, m.
        cell: f64,
        /// Depths, rows north.
        depths: Vec<Vec<f64>>,
        /// A bound on the horizontal gradient of the depth, m/m (for the renderer's march).
        max_slope: f64,
    },
}

impl Floor {
    /// Builds from the spec.
    pub fn from_spec(spec: &FloorSpec, water_depth_m: f64) -> Self {
        match spec {
            FloorSpec::Flat { .. } => Floor::Flat(water_depth_m),
            FloorSpec::Slopes { axis, profile_m, .. } => Floor::Slopes { axis: *axis, profile: profile_m.clone() },
            FloorSpec::Heightmap { origin_m, cell_m, depths_m, .. } => {
                // bilinear: each partial derivative is bounded by the largest difference
                // between neighbouring nodes along its axis over the cell size
                let (mut gn, mut ge) = (0f64, 0f64);
                for (i, row) in depths_m.iter().enumerate() {
                    for (j, d) in row.iter().enumerate() {
                        if let Some(next) = depths_m.get(i + 1).and_then(|r| r.get(j)) {
                            gn = gn.max((next - d).abs());
                        }
                        if let Some(next) = row.get(j + 1) {
                            ge = ge.max((next - d).abs());
                        }
                    }
                }
                let max_slope = gn.hypot(ge) / cell_m;
                Floor::Heightmap { origin: *origin_m, cell: *cell_m, depths: depths_m.clone(), max_slope }
            }
        }
    }

    /// Floor depth at (n, e), m.
    pub fn depth_m(&self, n: f64, e: f64) -> f64 {
        match self {
            Floor::Flat(d) => *d,
            Floor::Slopes { axis, profile } => {
                let x = match axis {
                    Axis::North => n,
                    Axis::East => e,
                };
                interp_profile(profile, x)
            }
            Floor::Heightmap { origin, cell, depths, .. } => {
                let rows = depths.len();
                let cols = depths[0].len();
                let fi = ((n - origin[0]) / cell).clamp(0.0, (rows - 1) as f64);
                let fj = ((e - origin[1]) / cell).clamp(0.0, (cols - 1) as f64);
                let i0 = (fi as usize).min(rows - 2); // fi >= 0: truncation is the floor
                let j0 = (fj as usize).min(cols - 2);
                let (ti, tj) = (fi - i0 as f64, fj - j0 as f64);
                let a = depths[i0][j0] * (1.0 - tj) + depths[i0][j0 + 1] * tj;
                let b = depths[i0 + 1][j0] * (1.0 - tj) + depths[i0 + 1][j0 + 1] * tj;
                a * (1.0 - ti) + b * ti
            }
        }
    }

    /// Whether the floor is a single plane (the renderer then intersects it exactly).
    pub fn is_flat(&self) -> bool {
        matches!(self, Floor::Flat(_))
    }

    /// The floor's upward normal in NED (pointing up = -d) at (n, e): exact for a flat floor
    /// and for a height map's bilinear patch (zero slope outside the map, where its edge is
    /// held), by finite differences on slopes.
    pub fn normal_ned(&self, n: f64, e: f64) -> [f64; 3] {
        let (dn, de) = match self {
            Floor::Flat(_) => return [0.0, 0.0, -1.0],
            Floor::Heightmap { origin, cell, depths, .. } => {
                let (rows, cols) = (depths.len(), depths[0].len());
                let (xi, xj) = ((n - origin[0]) / cell, (e - origin[1]) / cell);
                let (fi, fj) = (xi.clamp(0.0, (rows - 1) as f64), xj.clamp(0.0, (cols - 1) as f64));
                let i0 = (fi as usize).min(rows - 2); // fi >= 0: truncation is the floor
                let j0 = (fj as usize).min(cols - 2);
                let (ti, tj) = (fi - i0 as f64, fj - j0 as f64);
                let (d00, d01, d10, d11) =
                    (depths[i0][j0], depths[i0][j0 + 1], depths[i0 + 1][j0], depths[i0 + 1][j0 + 1]);
                let inside = |x: f64, k: usize| x > 0.0 && x < (k - 1) as f64;
                let dn = if inside(xi, rows) { ((d10 - d00) * (1.0 - tj) + (d11 - d01) * tj) / cell } else { 0.0 };
                let de = if inside(xj, cols) { ((d01 - d00) * (1.0 - ti) + (d11 - d10) * ti) / cell } else { 0.0 };
                (dn, de)
            }
            Floor::Slopes { .. } => {
                let h = 1e-3;
                (
                    (self.depth_m(n + h, e) - self.depth_m(n - h, e)) / (2.0 * h),
                    (self.depth_m(n, e + h) - self.depth_m(n, e - h)) / (2.0 * h),
                )
            }
        };
        // surface d = f(n, e); gradient of (f - d) is (dn, de, -1): points up.
        let len = (dn * dn + de * de + 1.0).sqrt();
        [dn / len, de / len, -1.0 / len]
    }
}

fn interp_profile(p: &[[f64; 2]], x: f64) -> f64 {
    if x <= p[0][0] {
        return p[0][1];
    }
    for w in p.windows(2) {
        if x <= w[1][0] {
            let t = (x - w[0][0]) / (w[1][0] - w[0][0]);
            return w[0][1] + t * (w[1][1] - w[0][1]);
        }
    }
    p[p.len() - 1][1]
}

/// A vertical wall plane segment in the horizontal plane.
#[derive(Debug, Clone, Copy)]
pub struct WallPlane {
    /// One end (n, e), m.
    pub a: [f64; 2],
    /// Other end (n, e), m.
    pub b: [f64; 2],
    /// Unit normal (n, e) pointing to the water side (for box sides), or either side.
    pub normal: [f64; 2],
    /// Whether only the normal side is water (box sides).
    pub one_sided: bool,
    /// Colour, RGB.
    pub color_rgb: [u8; 3],
}

/// All walls.
#[derive(Debug, Clone, Default)]
pub struct Walls {
    /// The planes.
    pub planes: Vec<WallPlane>,
}

impl Walls {
    /// Builds from the specs; a box becomes four inward-facing one-sided planes.
    pub fn from_specs(specs: &[WallSpec]) -> Self {
        let mut planes = Vec::new();
        for s in specs {
            match s {
                WallSpec::Box { min_m, max_m, color_rgb } => {
                    let (n0, e0, n1, e1) = (min_m[0], min_m[1], max_m[0], max_m[1]);
                    let c = *color_rgb;
                    planes.push(WallPlane {
                        a: [n0, e0],
                        b: [n1, e0],
                        normal: [0.0, 1.0],
                        one_sided: true,
                        color_rgb: c,
                    });
                    planes.push(WallPlane {
                        a: [n0, e1],
                        b: [n1, e1],
                        normal: [0.0, -1.0],
                        one_sided: true,
                        color_rgb: c,
                    });
                    planes.push(WallPlane {
                        a: [n0, e0],
                        b: [n0, e1],
                        normal: [1.0, 0.0],
                        one_sided: true,
                        color_rgb: c,
                    });
                    planes.push(WallPlane {
                        a: [n1, e0],
                        b: [n1, e1],
                        normal: [-1.0, 0.0],
                        one_sided: true,
                        color_rgb: c,
                    });
                }
                WallSpec::Segment { from_m, to_m, color_rgb } => {
                    let (dn, de) = (to_m[0] - from_m[0], to_m[1] - from_m[1]);
                    let l = dn.hypot(de);
                    planes.push(WallPlane {
                        a: *from_m,
                        b: *to_m,
                        normal: [-de / l, dn / l],
                        one_sided: false,
                        color_rgb: *color_rgb,
                    });
                }
            }
        }
        Walls { planes }
    }

    /// If a point (n, e) with a clearance radius `r` m is inside a wall, the push-out
    /// direction (n, e) and depth of penetration, m (the largest over all walls).
    pub fn penetration(&self, n: f64, e: f64, r: f64) -> Option<([f64; 2], f64)> {
        let mut best: Option<([f64; 2], f64)> = None;
        for w in &self.planes {
            let (dn, de) = (w.b[0] - w.a[0], w.b[1] - w.a[1]);
            let l2 = dn * dn + de * de;
            let t = (((n - w.a[0]) * dn + (e - w.a[1]) * de) / l2).clamp(0.0, 1.0);
            let (pn, pe) = (w.a[0] + t * dn, w.a[1] + t * de);
            let signed = (n - pn) * w.normal[0] + (e - pe) * w.normal[1];
            let pen = if w.one_sided {
                // a box side: only its span counts, and the whole far side is solid
                if t <= 0.0 || t >= 1.0 {
                    continue;
                }
                r - signed
            } else {
                let dist = (n - pn).hypot(e - pe);
                r - dist
            };
            if pen > 0.0 {
                let dir = if w.one_sided {
                    w.normal
                } else {
                    let s = if signed >= 0.0 { 1.0 } else { -1.0 };
                    [w.normal[0] * s, w.normal[1] * s]
                };
                if best.is_none_or(|(_, p)| pen > p) {
                    best = Some((dir, pen));
                }
            }
        }
        best
    }
}

/// The caveline as a polyline in NED with its radius.
#[derive(Debug, Clone)]
pub struct Caveline {
    /// Points (n, e, d), m; densified where the rope drapes over the floor.
    pub points: Vec<[f64; 3]>,
    /// Whether the line is a loop (the last point joins the first).
    pub closed: bool,
    /// Rope radius, m.
    pub radius_m: f64,
    /// Colour, RGB.
    pub color_rgb: [u8; 3],
    /// Cumulative horizontal arc length at each point, m.
    pub s_m: Vec<f64>,
    /// Radius of each segment where it varies (a tapering root), m; empty: `radius_m`
    /// everywhere, and `radius_m` is never less than any of them.
    pub seg_radius_m: Vec<f64>,
}

/// Spacing of the points of a rope draped over the floor, m.
pub const DRAPE_STEP_M: f64 = 0.05;

impl Caveline {
    /// Builds the polyline: floor points get depth `floor - radius`, and segments with a
    /// floor point at either end are resampled every [`DRAPE_STEP_M`] so they follow slopes.
    pub fn from_spec(spec: &CavelineSpec, floor: &Floor) -> Self {
        let r = 0.5 * spec.diameter_m;
        let n = spec.points_m.len();
        let mut pts = Vec::new();
        let segs = if spec.closed { n } else { n - 1 };
        let on_floor = |p: &Vec<f64>| p.len() == 2;
        let pos = |p: &Vec<f64>| -> [f64; 3] {
            if p.len() == 2 {
                [p[0], p[1], floor.depth_m(p[0], p[1]) - r]
            } else {
                [p[0], p[1], p[2]]
            }
        };
        // sag and burial need every span resampled (and change nothing when absent)
        let dense = spec.sag_m > 0.0 || !spec.buried.is_empty();
        for i in 0..segs {
            let (pa, pb) = (&spec.points_m[i], &spec.points_m[(i + 1) % n]);
            let (a, b) = (pos(pa), pos(pb));
            pts.push(a);
            let drape = on_floor(pa) || on_floor(pb);
            let len = (b[0] - a[0]).hypot(b[1] - a[1]);
            if ((drape && !floor.is_flat()) || dense) && len > DRAPE_STEP_M {
                let k = (len / DRAPE_STEP_M).ceil() as usize;
                for j in 1..k {
                    let t = j as f64 / k as f64;
                    let (pn, pe) = (a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1]));
                    // a rope tied above the floor hangs (a parabola of depth sag_m mid-span);
                    // on the floor it follows it
                    let d_lin = a[2] + t * (b[2] - a[2]) + 4.0 * spec.sag_m * t * (1.0 - t);
                    let d_floor = floor.depth_m(pn, pe) - r;
                    let d = if on_floor(pa) && on_floor(pb) { d_floor } else { d_lin.min(d_floor) };
                    pts.push([pn, pe, d]);
                }
            }
        }
        if !spec.closed {
            pts.push(pos(&spec.points_m[n - 1]));
        }
        let mut s_m = vec![0.0];
        let m = pts.len();
        let nseg = if spec.closed { m } else { m - 1 };
        for i in 0..nseg {
            let (a, b) = (pts[i], pts[(i + 1) % m]);
            let prev = *s_m.last().unwrap();
            s_m.push(prev + (b[0] - a[0]).hypot(b[1] - a[1]));
        }
        if !spec.buried.is_empty() {
            for (p, s) in pts.iter_mut().zip(&s_m) {
                let f = spec
                    .buried
                    .iter()
                    .map(|b| {
                        let ramp = ((s - b.from_s_m).min(b.to_s_m - s) / BURY_RAMP_M).clamp(0.0, 1.0);
                        b.fraction * ramp
                    })
                    .fold(0.0, f64::max);
                if f > 0.0 {
                    p[2] = p[2].max(floor.depth_m(p[0], p[1]) - r + 2.0 * r * f);
                }
            }
        }
        Caveline {
            points: pts,
            closed: spec.closed,
            radius_m: r,
            color_rgb: spec.color_rgb,
            s_m,
            seg_radius_m: Vec::new(),
        }
    }

    /// The radius of segment `i`, m.
    pub fn seg_radius(&self, i: usize) -> f64 {
        self.seg_radius_m.get(i).copied().unwrap_or(self.radius_m)
    }

    /// Number of segments.
    pub fn n_segments(&self) -> usize {
        if self.closed {
            self.points.len()
        } else {
            self.points.len() - 1
        }
    }

    /// Segment `i` as its two end points.
    pub fn segment(&self, i: usize) -> ([f64; 3], [f64; 3]) {
        (self.points[i], self.points[(i + 1) % self.points.len()])
    }

    /// Total horizontal length, m.
    pub fn length_m(&self) -> f64 {
        *self.s_m.last().unwrap()
    }

    /// Nearest point of the line's top view to (n, e): (horizontal distance m, arc length
    /// s m, signed side: + when the point is to the right of the line's direction).
    pub fn nearest_horizontal(&self, n: f64, e: f64) -> (f64, f64, f64) {
        let mut best = (f64::INFINITY, 0.0, 0.0);
        for i in 0..self.n_segments() {
            let (a, b) = self.segment(i);
            let (dn, de) = (b[0] - a[0], b[1] - a[1]);
            let l2 = dn * dn + de * de;
            let t = if l2 > 0.0 { (((n - a[0]) * dn + (e - a[1]) * de) / l2).clamp(0.0, 1.0) } else { 0.0 };
            let (pn, pe) = (a[0] + t * dn, a[1] + t * de);
            let d = (n - pn).hypot(e - pe);
            if d < best.0 {
                let cross = dn * (e - a[1]) - de * (n - a[0]);
                let side = if cross >= 0.0 { 1.0 } else { -1.0 };
                best = (d, self.s_m[i] + t * l2.sqrt(), side);
            }
        }
        best
    }

    /// The point at arc length `s` (wrapped on a loop, clamped on an open line).
    pub fn point_at(&self, s: f64) -> [f64; 3] {
        let len = self.length_m();
        let s = if self.closed { s.rem_euclid(len) } else { s.clamp(0.0, len) };
        for i in 0..self.n_segments() {
            if s <= self.s_m[i + 1] {
                let (a, b) = self.segment(i);
                let seg = self.s_m[i + 1] - self.s_m[i];
                let t = if seg > 0.0 { (s - self.s_m[i]) / seg } else { 0.0 };
                return [a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1]), a[2] + t * (b[2] - a[2])];
            }
        }
        *self.points.last().unwrap()
    }
}

#[cfg(test)]
mod tests {
    use crate::world::{World, DEFAULT_WORLD};

    #[test]
    fn slopes_drape_the_line() {
        let w = World::load("tank-slopes").unwrap();
        let pts = &w.caveline.points;
        let shallowest = pts.iter().map(|p| p[2]).fold(f64::INFINITY, f64::min);
        assert!((shallowest - (1.15 - 0.01)).abs() < 1e-9, "{shallowest}");
        for p in pts {
            assert!((p[2] - (w.floor.depth_m(p[0], p[1]) - 0.01)).abs() < 1e-9);
        }
    }

    #[test]
    fn nearest_point_and_walls() {
        let w = World::load(DEFAULT_WORLD).unwrap();
        let (d, s, side) = w.caveline.nearest_horizontal(1.0, 0.6);
        assert!((d - 0.1).abs() < 1e-12 && (s - 0.5).abs() < 1e-12);
        assert_eq!(side, 1.0); // east of a northbound line is to its right
        assert!(w.walls.penetration(1.0, 1.95, 0.1).is_some());
        assert!(w.walls.penetration(1.0, 1.0, 0.1).is_none());
        let p = w.caveline.point_at(6.5);
        assert!((p[0] - 1.0).abs() < 1e-12 && (p[1] - 0.5).abs() < 1e-12);
    }
}
