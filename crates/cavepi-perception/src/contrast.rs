//! A classical line detector that does not care about the line's colour.
//!
//! A guide line is a thin, long structure that differs from its local surroundings in
//! brightness or colour; whether it is white, gold, orange, red or dark with biofilm does not
//! matter. The detector measures that difference directly:
//!
//! 1. each pixel in an opponent colour space: brightness `L = (r + g + b) / 3`, red-green
//!    `C1 = (r - g) / 2` and yellow-blue `C2 = (r + g - 2 b) / 4`;
//! 2. its local background, the box mean of each channel over a square of half-width
//!    [`LineContrastConfig::background_frac`] of the image width (integral images, exact
//!    integer sums), so the lamp's hot spot and its fall-off, the water's colour cast and a
//!    floor's slow shading are all background; measured twice, the second time leaving out
//!    the first pass's candidates, so a strong line does not lift its own background;
//! 3. its contrast, the distance from that background,
//!    `sqrt(dL^2 + chroma_weight (dC1^2 + dC2^2))`, measured as a ridge: against each pair of
//!    opposite halves of the square (left and right, above and below) the two differences
//!    multiplied, the least pair kept. A line differs from the floor on both its sides in the
//!    same way; a step or a ramp (the foot of a wall, the rim of the lamp's hot spot) does not;
//! 4. a threshold that follows the image's own texture: `noise_factor` times the median
//!    contrast (most of a down image is floor), and at least `min_contrast`;
//! 5. a shape test on every 8-connected region of candidates (neighbours joined only where
//!    their differences from the background point the same way, `min_colour_cos`, so a line
//!    lying across tile grout or a root stays a region of its own), from its second moments: its
//!    length (`sqrt(12 l1)`, the major axis of a bar of the same moments) at least
//!    `min_length_frac` of the image width, its mean width (area over length) at most
//!    `max_width_frac` of it, length over width at least `min_elongation`, and length over
//!    its extent across at least `min_axis_ratio`. Floor texture, snow, stones and cookies are
//!    short or round; a grid (tile grout) or a ring is as wide across as along.
//!
//! Images wider than `work_width_px` (320) are averaged down by a whole factor first and the
//! mask scaled back up: a 640 x 480 frame is measured at 320 x 240.
//!
//! Everything is a pure function of the image and the configuration, deterministic to the
//! bit (integer sums, a fixed order of operations).
//!
//! Intentional limitations: a line thinner than about 2 px (a 2 mm line from high up) has too
//! little contrast left after the camera's blur to stand out of the floor's texture; a long,
//! straight, contrasting object (a root, a second rope, a painted stripe, a crack, a tank's tile
//! grout) is a line as far as this is concerned, as it would be for a diver who did not know
//! which one to follow; a line inside the lamp's saturated hot spot has no contrast left.
//! docs/perception.md has the measured scores and speed.

use crate::rope::majority3x3;
use cavepi_core::messages::{GrayImage, RgbImage};
use serde::{Deserialize, Serialize};

/// Parameters of the contrast detector ([`contrast_mask`]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LineContrastConfig {
    /// Half-width of the local background's square, as a fraction of the image width (0.06).
    pub background_frac: f64,
    /// Weight of the two chroma differences against the brightness difference (1.0).
    pub chroma_weight: f64,
    /// A candidate's contrast is at least this many times the image's median contrast (4.0).
    pub noise_factor: f64,
    /// ... and at least this, in grey levels (12).
    pub min_contrast: f64,
    /// A 3x3 majority vote on the candidates before the shape test (default false: it
    /// removes lines of 1 px).
    pub majority_filter: bool,
    /// Least length of a kept region, fraction of the image width (0.15).
    pub min_length_frac: f64,
    /// Largest mean width of a kept region, fraction of the image width (0.08).
    pub max_width_frac: f64,
    /// Least length over mean width of a kept region (4.0).
    pub min_elongation: f64,
    /// Least ratio of a kept region's extent along its major axis to its extent across it
    /// (1.5): a straight line is far above, a right-angled corner of two equal legs 2, a grid
    /// (tile grout) or a ring (the rim of the lamp's hot spot) about 1.
    pub min_axis_ratio: f64,
    /// Two neighbouring candidates belong to one region only where their differences from
    /// the background point the same way: the cosine of the angle between them at least this
    /// (0.8), so a red line lying across dark tile grout, or a white line across a dark root,
    /// stays a region of its own.
    pub min_colour_cos: f64,
    /// Images wider than this are averaged down by a whole factor to about this width first
    /// (320 px; 0 = always at full resolution).
    pub work_width_px: u32,
    /// Learn the line's colour from the frames and keep only regions of that colour
    /// ([`LineColourModel`]; default true). A single image (`eval-seg`) has nothing to learn
    /// from and keeps every line-shaped region.
    pub track_colour: bool,
    /// Until the model has a colour, it takes the one of the straightest region that comes
    /// within this fraction of the width of the image's centre (0.2).
    pub learn_radius_frac: f64,
    /// Least cosine between a region's colour and the model's for the region to be the line (0.9).
    pub track_min_cos: f64,
    /// How far the model moves to the kept regions' colour each frame (0.1).
    pub track_rate: f64,
    /// Follow the line the vehicle is on (default false): keep the region where the line last
    /// came nearest to the image's centre (else the one of the line's colour nearest to there;
    /// the centre itself before the first), and the pieces within `track_gap_frac` of it. A
    /// second rope of the same colour, or a moss strand off the line, is then not the line;
    /// with it the gold and white lines of `worlds/lines/` are followed to their ends, which
    /// the learned colour alone does not do, but in `cave-grotto` it leaves the line at a
    /// cookie (docs/perception.md), so it is off.
    pub track_position: bool,
    /// Largest gap between two pieces of the followed line, fraction of the width (0.08): a
    /// thin line breaks into dashes, a marker splits it.
    pub track_gap_frac: f64,
    /// Frames without the line after which the remembered position is forgotten and the
    /// centre is the reference again (10).
    pub track_memory_frames: u32,
    /// A region where the followed line was (within `track_gap_frac` of it) needs only this
    /// cosine to the learned colour to be taken for the line (0.7): a line's colour
    /// against the floor changes along it (its shaded side and its lit core, the lamp's
    /// fall-off), and where the line is matters more than its exact colour. Tile grout or a
    /// crack crossing a red line passes it too (0.7 to 0.8), so of the regions there the one
    /// nearest the learned colour is taken.
    pub track_near_min_cos: f64,
    /// A piece of the followed line (a region within `track_gap_frac` of it) needs this cosine
    /// to the learned colour or to the line's region's (0.95): a moss strand or a root touching
    /// the line differs from it mostly in chroma, which a dark line's colour difference holds
    /// little of (about 0.93 from a red line in green water).
    pub track_piece_min_cos: f64,
}

impl Default for LineContrastConfig {
    fn default() -> Self {
        Self {
            background_frac: 0.06,
            chroma_weight: 1.0,
            noise_factor: 4.0,
            min_contrast: 12.0,
            majority_filter: false,
            min_length_frac: 0.15,
            max_width_frac: 0.08,
            min_elongation: 4.0,
            min_axis_ratio: 1.5,
            min_colour_cos: 0.8,
            work_width_px: 320,
            track_colour: true,
            learn_radius_frac: 0.2,
            track_min_cos: 0.9,
            track_rate: 0.1,
            track_position: false,
            track_gap_frac: 0.08,
            track_memory_frames: 10,
            track_near_min_cos: 0.7,
            track_piece_min_cos: 0.95,
        }
    }
}

impl LineContrastConfig {
    /// Why the configuration cannot work, if it cannot.
    pub fn check(&self) -> Result<(), String> {
        let finite = [
            ("background_frac", self.background_frac),
            ("chroma_weight", self.chroma_weight),
            ("noise_factor", self.noise_factor),
            ("min_contrast", self.min_contrast),
            ("min_length_frac", self.min_length_frac),
            ("max_width_frac", self.max_width_frac),
            ("min_elongation", self.min_elongation),
            ("min_axis_ratio", self.min_axis_ratio),
            ("learn_radius_frac", self.learn_radius_frac),
            ("track_gap_frac", self.track_gap_frac),
        ];
        for (k, v) in finite {
            if !v.is_finite() || v < 0.0 {
                return Err(format!("perception.contrast.{k} = {v}: expected a finite number >= 0"));
            }
        }
        for (k, v) in [
            ("min_colour_cos", self.min_colour_cos),
            ("track_min_cos", self.track_min_cos),
            ("track_near_min_cos", self.track_near_min_cos),
            ("track_piece_min_cos", self.track_piece_min_cos),
        ] {
            if !(-1.0..=1.0).contains(&v) {
                return Err(format!("perception.contrast.{k} = {v}: expected a cosine in [-1, 1]"));
            }
        }
        if !(0.0..=1.0).contains(&self.track_rate) {
            return Err(format!("perception.contrast.track_rate = {}: expected a fraction in [0, 1]", self.track_rate));
        }
        if !(self.background_frac > 0.0 && self.background_frac <= 0.5) {
            return Err(format!(
                "perception.contrast.background_frac = {}: expected a fraction of the width in (0, 0.5]",
                self.background_frac
            ));
        }
        Ok(())
    }
}

/// Integral image of one channel: `(w + 1) x (h + 1)` sums, the first row and column 0.
fn integral(w: usize, h: usize, v: impl Fn(usize) -> i64) -> Vec<i64> {
    let mut s = vec![0i64; (w + 1) * (h + 1)];
    for y in 0..h {
        let mut row = 0i64;
        for x in 0..w {
            row += v(y * w + x);
            s[(y + 1) * (w + 1) + x + 1] = s[y * (w + 1) + x + 1] + row;
        }
    }
    s
}

/// The image's three opponent channels, times 3, 2 and 4 so they stay integers.
fn channels(img: &RgbImage) -> [Vec<i64>; 3] {
    let n = img.width as usize * img.height as usize;
    let mut ch = [vec![0i64; n], vec![0i64; n], vec![0i64; n]];
    for (i, p) in img.data.chunks_exact(3).take(n).enumerate() {
        let (r, g, b) = (p[0] as i64, p[1] as i64, p[2] as i64);
        ch[0][i] = r + g + b;
        ch[1][i] = r - g;
        ch[2][i] = r + g - 2 * b;
    }
    ch
}

/// Each pixel's contrast against its background square, as a ridge: for each pair of opposite
/// halves of the square (left and right, above and below, each half with the pixel's own
/// column or row), the pixel's differences from the two halves' means (of the pixels for which
/// `keep` is true, every pixel with `None`; from `all`, the image's sums, where none is),
/// multiplied (a weighted dot product); the contrast is the square root of the least of the pairs' products, 0 where one is negative. A
/// line differs from the floor on both of its sides in the same way, so the product is its
/// squared contrast; a pixel on a step or a ramp (a wall's foot, the rim of the lamp's hot
/// spot) is like one side or between the two, and the product is about 0 or negative. At the
/// image's border a half keeps at least the pixel's own row or column, so a structure along
/// the border is measured against itself and is not a line.
fn contrast_against(
    ch: &[Vec<i64>; 3],
    w: usize,
    h: usize,
    rad: usize,
    cw: f64,
    all: &[Vec<i64>],
    keep: Option<&[bool]>,
) -> (Vec<f32>, Vec<[f32; 3]>) {
    // `None` keeps every pixel: the kept sums are the whole image's
    let kept_sums: Vec<Vec<i64>>;
    let (sums, counts) = match keep {
        Some(keep) => {
            kept_sums = ch.iter().map(|c| integral(w, h, |i| if keep[i] { c[i] } else { 0 })).collect();
            (&kept_sums[..], integral(w, h, |i| keep[i] as i64))
        }
        None => (all, integral(w, h, |_| 1)),
    };
    let scale = [3.0f64, 2.0, 4.0];
    let weight = [1.0f64, cw, cw];
    let rect = |s: &[i64], r: [usize; 4]| {
        let [x0, x1, y0, y1] = r;
        s[y1 * (w + 1) + x1] - s[y0 * (w + 1) + x1] - s[y1 * (w + 1) + x0] + s[y0 * (w + 1) + x0]
    };
    let mut out = vec![0f32; w * h];
    let mut dirs = vec![[0f32; 3]; w * h];
    for y in 0..h {
        let (y0, y1) = (y.saturating_sub(rad), (y + rad + 1).min(h));
        for x in 0..w {
            let (x0, x1) = (x.saturating_sub(rad), (x + rad + 1).min(w));
            let i = y * w + x;
            let diff = |r: [usize; 4]| {
                let kept = rect(&counts, r);
                let (src, n) = if kept > 0 { (&sums, kept) } else { (&all, ((r[1] - r[0]) * (r[3] - r[2])) as i64) };
                let mut d = [0.0f64; 3];
                for k in 0..3 {
                    d[k] = (ch[k][i] as f64 - rect(&src[k], r) as f64 / n as f64) / scale[k];
                }
                d
            };
            let dot = |a: [f64; 3], b: [f64; 3]| (0..3).map(|k| weight[k] * a[k] * b[k]).sum::<f64>();
            let pairs = [([x0, x + 1, y0, y1], [x, x1, y0, y1]), ([x0, x1, y0, y + 1], [x0, x1, y, y1])];
            let best = pairs.iter().map(|&(a, b)| dot(diff(a), diff(b)).max(0.0)).fold(f64::INFINITY, f64::min);
            out[i] = best.sqrt() as f32;
            dirs[i] = diff([x0, x1, y0, y1]).map(|v| v as f32);
        }
    }
    (out, dirs)
}

/// Each pixel's contrast against its local background (see the module's doc), its
/// difference from the background's mean (brightness, red-green, yellow-blue), and the
/// threshold a candidate passes. Two passes: the first finds the candidates against the
/// whole square's mean; the second measures every pixel against the mean of the square's
/// other pixels only, so a bright line does not lift its own background and light up a halo
/// of floor beside it. At the image's own resolution (see [`contrast_mask`] for the working one).
pub fn contrast_map(img: &RgbImage, cfg: &LineContrastConfig) -> (Vec<f32>, Vec<[f32; 3]>, f32) {
    let (w, h) = (img.width as usize, img.height as usize);
    if w == 0 || h == 0 || img.data.len() < w * h * 3 {
        return (vec![0.0; w * h], vec![[0.0; 3]; w * h], f32::INFINITY);
    }
    let ch = channels(img);
    let rad = ((cfg.background_frac * w as f64).round() as usize).max(1);
    let thr = |c: &[f32]| (cfg.noise_factor * median(c)).max(cfg.min_contrast) as f32;
    let all: Vec<Vec<i64>> = ch.iter().map(|c| integral(w, h, |i| c[i])).collect();
    let (first, _) = contrast_against(&ch, w, h, rad, cfg.chroma_weight, &all, None);
    let t1 = thr(&first);
    let background: Vec<bool> = first.iter().map(|&v| v < t1).collect();
    let (second, dirs) = contrast_against(&ch, w, h, rad, cfg.chroma_weight, &all, Some(&background));
    let t2 = thr(&second);
    (second, dirs, t2)
}

/// The median of non-negative values, to 1/8 of a grey level (a histogram up to 512).
fn median(v: &[f32]) -> f64 {
    const BINS: usize = 4096;
    if v.is_empty() {
        return 0.0;
    }
    let mut hist = vec![0usize; BINS];
    for &x in v {
        hist[((x * 8.0) as usize).min(BINS - 1)] += 1;
    }
    let half = v.len().div_ceil(2);
    let mut seen = 0;
    for (b, &c) in hist.iter().enumerate() {
        seen += c;
        if seen >= half {
            return b as f64 / 8.0;
        }
    }
    (BINS - 1) as f64 / 8.0
}

/// A region's shape from its pixels' moments.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RegionShape {
    /// Pixels.
    pub area_px: usize,
    /// `sqrt(12 l1)`: the length of a bar with the region's second moments, px.
    pub length_px: f64,
    /// Area over length, px.
    pub width_px: f64,
    /// `sqrt(12 l2)`: the extent across the major axis, px (a straight bar's width; a curve's
    /// or a grid's spread).
    pub minor_px: f64,
}

impl RegionShape {
    /// The shape of the pixels `(x, y)`.
    pub fn of(pts: &[(u32, u32)]) -> RegionShape {
        let n = pts.len() as f64;
        if pts.is_empty() {
            return RegionShape { area_px: 0, length_px: 0.0, width_px: 0.0, minor_px: 0.0 };
        }
        let (mut sx, mut sy) = (0.0f64, 0.0f64);
        for &(x, y) in pts {
            sx += x as f64;
            sy += y as f64;
        }
        let (mx, my) = (sx / n, sy / n);
        let (mut cxx, mut cyy, mut cxy) = (0.0f64, 0.0f64, 0.0f64);
        for &(x, y) in pts {
            let (dx, dy) = (x as f64 - mx, y as f64 - my);
            cxx += dx * dx;
            cyy += dy * dy;
            cxy += dx * dy;
        }
        // a pixel is a unit square: its own variance 1/12 along each axis
        let (cxx, cyy, cxy) = (cxx / n + 1.0 / 12.0, cyy / n + 1.0 / 12.0, cxy / n);
        let tr = cxx + cyy;
        let det = cxx * cyy - cxy * cxy;
        let root = (tr * tr / 4.0 - det).max(0.0).sqrt();
        let (l1, l2) = (tr / 2.0 + root, (tr / 2.0 - root).max(0.0));
        let length_px = (12.0 * l1).sqrt();
        RegionShape { area_px: pts.len(), length_px, width_px: n / length_px, minor_px: (12.0 * l2).sqrt() }
    }

    /// Length over the extent across: how straight the region is (a grid or a ring about 1).
    pub fn axis_ratio(&self) -> f64 {
        self.length_px / self.minor_px.max(1e-9)
    }

    /// Whether a region of this shape in an image `width_px` wide passes `cfg`'s test.
    pub fn is_line(&self, width_px: u32, cfg: &LineContrastConfig) -> bool {
        let w = width_px as f64;
        self.length_px >= cfg.min_length_frac * w
            && self.width_px <= cfg.max_width_frac * w
            && self.length_px >= cfg.min_elongation * self.width_px
            && self.axis_ratio() >= cfg.min_axis_ratio
    }
}

/// The 8-connected regions of the pixels `on` of a `w x h` image, grown from each unvisited
/// pixel in scan order: a neighbour joins the region where `joins(region_sum, j)` (`region_sum`
/// the sum of `value` over the region's pixels so far); each region as its pixels `(x, y)` in
/// scan order.
pub fn regions_by(
    w: usize,
    h: usize,
    on: impl Fn(usize) -> bool,
    value: impl Fn(usize) -> [f64; 3],
    joins: impl Fn(&[f64; 3], usize) -> bool,
) -> Vec<Vec<(u32, u32)>> {
    let mut seen = vec![false; w * h];
    let mut out = Vec::new();
    let mut stack = Vec::new();
    for start in 0..w * h {
        if !on(start) || seen[start] {
            continue;
        }
        seen[start] = true;
        stack.push(start);
        let mut sum = [0f64; 3];
        let mut pts = Vec::new();
        while let Some(i) = stack.pop() {
            let (x, y) = (i % w, i / w);
            pts.push((x as u32, y as u32));
            let v = value(i);
            for k in 0..3 {
                sum[k] += v[k];
            }
            for dy in -1i64..=1 {
                for dx in -1i64..=1 {
                    let (nx, ny) = (x as i64 + dx, y as i64 + dy);
                    if nx < 0 || ny < 0 || nx >= w as i64 || ny >= h as i64 {
                        continue;
                    }
                    let j = ny as usize * w + nx as usize;
                    if !seen[j] && on(j) && joins(&sum, j) {
                        seen[j] = true;
                        stack.push(j);
                    }
                }
            }
        }
        pts.sort_by_key(|&(x, y)| (y, x));
        out.push(pts);
    }
    out
}

/// The 8-connected regions of the non-zero pixels of `m`, each as its pixels in scan order.
pub fn regions(m: &GrayImage) -> Vec<Vec<(u32, u32)>> {
    regions_by(m.width as usize, m.height as usize, |i| m.data[i] != 0, |_| [0.0; 3], |_, _| true)
}

/// `img` averaged over `f x f` blocks (the last partial row and column of blocks left out).
fn shrink(img: &RgbImage, f: usize) -> RgbImage {
    let (w, h) = (img.width as usize / f, img.height as usize / f);
    let mut out = RgbImage::new(w as u32, h as u32);
    let src_w = img.width as usize;
    for y in 0..h {
        for x in 0..w {
            for k in 0..3 {
                let mut sum = 0u32;
                for yy in y * f..(y + 1) * f {
                    for xx in x * f..(x + 1) * f {
                        sum += img.data[(yy * src_w + xx) * 3 + k] as u32;
                    }
                }
                let n = (f * f) as u32;
                out.data[(y * w + x) * 3 + k] = ((sum + n / 2) / n) as u8;
            }
        }
    }
    out
}

/// The factor [`contrast_mask`] shrinks an image `width_px` wide by: the whole number that
/// brings it to `work_width_px` or just above (1 for images no wider than that).
pub fn work_factor(width_px: u32, cfg: &LineContrastConfig) -> usize {
    if cfg.work_width_px == 0 {
        return 1;
    }
    ((width_px / cfg.work_width_px) as usize).max(1)
}

/// A line-shaped region of candidates, in the working image's pixels.
#[derive(Debug, Clone, PartialEq)]
pub struct LineRegion {
    /// Its pixels `(x, y)` in the working image, in scan order.
    pub pts: Vec<(u32, u32)>,
    /// Its shape there.
    pub shape: RegionShape,
    /// The mean of its pixels' differences from their background (brightness, red-green,
    /// yellow-blue; the line's colour against the floor's).
    pub colour: [f32; 3],
}

/// An image's line-shaped regions, found in its working image.
#[derive(Debug, Clone, PartialEq)]
pub struct LineRegions {
    /// The regions.
    pub regions: Vec<LineRegion>,
    /// The factor the image was shrunk by ([`work_factor`]).
    pub factor: usize,
    /// The working image's size, px.
    pub work_width: u32,
    /// The working image's height, px.
    pub work_height: u32,
    /// The image's size, px.
    pub width: u32,
    /// The image's height, px.
    pub height: u32,
}

impl LineRegions {
    /// The 0/255 mask, the image's size, of `regions` (some of these).
    pub fn paint(&self, regions: &[&LineRegion]) -> GrayImage {
        paint(regions, self.factor, self.width, self.height)
    }
}

/// The line-shaped regions of `img` (see the module's doc), found in its working image.
pub fn line_regions(img: &RgbImage, cfg: &LineContrastConfig) -> LineRegions {
    let (w, h) = (img.width as usize, img.height as usize);
    let mut out = LineRegions {
        regions: Vec::new(),
        factor: 1,
        work_width: 0,
        work_height: 0,
        width: img.width,
        height: img.height,
    };
    if w == 0 || h == 0 || img.data.len() < w * h * 3 {
        return out;
    }
    let f = work_factor(img.width, cfg);
    let small;
    let work = if f > 1 {
        small = shrink(img, f);
        &small
    } else {
        img
    };
    let (ww, wh) = (work.width as usize, work.height as usize);
    (out.factor, out.work_width, out.work_height) = (f, work.width, work.height);
    if ww == 0 || wh == 0 {
        return out;
    }
    let (c, dirs, thr) = contrast_map(work, cfg);
    let mut cand = GrayImage { width: work.width, height: work.height, data: vec![0; ww * wh] };
    for (o, &v) in cand.data.iter_mut().zip(&c) {
        if v >= thr {
            *o = 255;
        }
    }
    if cfg.majority_filter {
        cand = majority3x3(&cand);
    }
    // a neighbour joins where its colour is within `min_colour_cos` of the region's mean so
    // far (not of its neighbour's: a gradual change along a line's edge would chain a red
    // line to the dark grout it crosses)
    let cos_min = cfg.min_colour_cos as f32;
    let value = |i: usize| dirs[i].map(|v| v as f64);
    let joins = |sum: &[f64; 3], j: usize| colour_cos(sum.map(|v| v as f32), dirs[j], cfg.chroma_weight) >= cos_min;
    for pts in regions_by(ww, wh, |i| cand.data[i] != 0, value, joins) {
        let shape = RegionShape::of(&pts);
        if !shape.is_line(work.width, cfg) {
            continue;
        }
        let mut colour = [0f64; 3];
        for &(x, y) in &pts {
            let d = dirs[y as usize * ww + x as usize];
            for k in 0..3 {
                colour[k] += d[k] as f64;
            }
        }
        let colour = colour.map(|v| (v / pts.len() as f64) as f32);
        out.regions.push(LineRegion { pts, shape, colour });
    }
    out
}

/// The cosine of the angle between two colour differences, chroma weighted by `cw`; 0 where
/// either is zero.
pub fn colour_cos(a: [f32; 3], b: [f32; 3], cw: f64) -> f32 {
    let wt = [1.0f32, cw as f32, cw as f32];
    let dot: f32 = (0..3).map(|k| wt[k] * a[k] * b[k]).sum();
    let na: f32 = (0..3).map(|k| wt[k] * a[k] * a[k]).sum();
    let nb: f32 = (0..3).map(|k| wt[k] * b[k] * b[k]).sum();
    if na <= 0.0 || nb <= 0.0 {
        return 0.0;
    }
    dot / (na * nb).sqrt()
}

/// The 0/255 mask, `width x height`, of `regions` found in a working image shrunk by `f`: each
/// working pixel a block, and the columns and rows the shrinking left out taking their
/// neighbour's value.
pub fn paint(regions: &[&LineRegion], f: usize, width: u32, height: u32) -> GrayImage {
    let (w, h) = (width as usize, height as usize);
    let mut out = GrayImage { width, height, data: vec![0; w * h] };
    if w == 0 || h == 0 {
        return out;
    }
    for r in regions {
        for &(x, y) in &r.pts {
            let (x, y) = (x as usize * f, y as usize * f);
            for yy in y..(y + f).min(h) {
                out.data[yy * w + x..yy * w + (x + f).min(w)].fill(255);
            }
        }
    }
    let (cw_px, ch_px) = ((w / f) * f, (h / f) * f);
    if f > 1 && cw_px > 0 && ch_px > 0 {
        for y in 0..h {
            let sy = y.min(ch_px - 1);
            for x in 0..w {
                if x >= cw_px || y >= ch_px {
                    out.data[y * w + x] = out.data[sy * w + x.min(cw_px - 1)];
                }
            }
        }
    }
    out
}

/// 0/255 line mask of `img`: the candidates of high local contrast (see the module's doc), then
/// only the regions shaped like a line. Images wider than `work_width_px` are first averaged
/// down by a whole factor ([`work_factor`]) and the mask is scaled back up, each working pixel
/// a block. Works for any size; data shorter than `width * height * 3` gives an all-zero mask.
pub fn contrast_mask(img: &RgbImage, cfg: &LineContrastConfig) -> GrayImage {
    let frame = line_regions(img, cfg);
    frame.paint(&frame.regions.iter().collect::<Vec<_>>())
}

/// The line's colour against the floor, learned from the frames: what keeps a line of one
/// colour apart from the roots, grout and cracks beside it, which are line-shaped too.
///
/// The vehicle starts on the line (a diver puts it there), so until it has a colour the model
/// takes the one of the straightest line-shaped region ([`RegionShape::axis_ratio`]) that comes
/// within `learn_radius_frac` of the width of the image's centre: the line rather than a
/// root's bend, a moss strand or a tile's grout grid beside it. From then on a frame keeps only the regions whose
/// colour is within `track_min_cos` of the model's, and the model moves `track_rate` of the way
/// to their area-weighted colour. With no region near the centre and no colour yet, every
/// line-shaped region is kept. With `track_position` only the line the vehicle is on is kept:
/// the region where the line last came nearest to the image's centre (within `track_gap_frac`
/// of it, its colour within `track_near_min_cos` of the model's), or else the region of the
/// line's colour nearest to there, and the pieces of it within `track_gap_frac`; a second rope
/// of the same colour beside the line is not the line.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct LineColourModel {
    /// The learned colour difference, or `None` before the first.
    pub colour: Option<[f32; 3]>,
    /// Where the followed line last came nearest to the image's centre, as fractions of the
    /// width and height (with `track_position`), or `None`.
    pub last_at: Option<[f32; 2]>,
    /// Frames in a row without the line.
    pub frames_lost: u32,
}

impl LineColourModel {
    /// The regions of this frame that are the line (`frame`: [`line_regions`]'s), updating
    /// the model.
    pub fn select<'a>(&mut self, frame: &'a LineRegions, cfg: &LineContrastConfig) -> Vec<&'a LineRegion> {
        let cw = cfg.chroma_weight;
        let colour = match self.colour {
            Some(c) => c,
            None => {
                let (cx, cy) = (frame.work_width as f64 / 2.0, frame.work_height as f64 / 2.0);
                let dist = |r: &LineRegion| {
                    r.pts
                        .iter()
                        .map(|&(x, y)| (x as f64 + 0.5 - cx).hypot(y as f64 + 0.5 - cy))
                        .fold(f64::INFINITY, f64::min)
                };
                let near = frame
                    .regions
                    .iter()
                    .filter(|r| dist(r) <= cfg.learn_radius_frac * frame.work_width as f64)
                    .max_by(|a, b| a.shape.axis_ratio().total_cmp(&b.shape.axis_ratio()));
                match near {
                    Some(r) => r.colour,
                    None => return frame.regions.iter().collect(),
                }
            }
        };
        let kept: Vec<&LineRegion> = if cfg.track_position {
            self.follow(frame, colour, cfg)
        } else {
            frame.regions.iter().filter(|r| colour_cos(r.colour, colour, cw) >= cfg.track_min_cos as f32).collect()
        };
        let area: usize = kept.iter().map(|r| r.pts.len()).sum();
        let mut next = colour;
        if area > 0 {
            let mut mean = [0f64; 3];
            for r in &kept {
                for (m, c) in mean.iter_mut().zip(r.colour) {
                    *m += c as f64 * r.pts.len() as f64 / area as f64;
                }
            }
            for k in 0..3 {
                next[k] = ((1.0 - cfg.track_rate) * colour[k] as f64 + cfg.track_rate * mean[k]) as f32;
            }
        }
        self.colour = Some(next);
        kept
    }

    /// The line the vehicle is on (see [`LineContrastConfig::track_position`]) among
    /// `frame`'s regions, for the learned `colour`, updating where it was.
    fn follow<'a>(
        &mut self,
        frame: &'a LineRegions,
        colour: [f32; 3],
        cfg: &LineContrastConfig,
    ) -> Vec<&'a LineRegion> {
        let (w, h) = (frame.work_width as usize, frame.work_height as usize);
        let cos = |r: &LineRegion| colour_cos(r.colour, colour, cfg.chroma_weight) as f64;
        let near = |r: &LineRegion, px: f64, py: f64| {
            r.pts
                .iter()
                .map(|&(x, y)| ((x as f64 + 0.5 - px).hypot(y as f64 + 0.5 - py), x, y))
                .min_by(|a, b| a.0.total_cmp(&b.0))
                .unwrap_or((f64::INFINITY, 0, 0))
        };
        let gap = cfg.track_gap_frac * w as f64;
        let (cx, cy) = (w as f64 / 2.0, h as f64 / 2.0);
        // where the line was: of the regions there whose colour is near enough, the one nearest
        // the line's colour is the line (tile grout crossing the line is there too); else the
        // region of the line's colour nearest to it (or to the centre, with no position)
        let at_last = self.last_at.and_then(|[fx, fy]| {
            let (rx, ry) = (fx as f64 * w as f64, fy as f64 * h as f64);
            frame
                .regions
                .iter()
                .filter(|&r| near(r, rx, ry).0 <= gap && cos(r) >= cfg.track_near_min_cos)
                .max_by(|a, b| cos(a).total_cmp(&cos(b)))
        });
        let anchor = at_last.or_else(|| {
            let (rx, ry) = self.last_at.map_or((cx, cy), |[fx, fy]| (fx as f64 * w as f64, fy as f64 * h as f64));
            frame
                .regions
                .iter()
                .filter(|r| cos(r) >= cfg.track_min_cos)
                .min_by(|a, b| near(a, rx, ry).0.total_cmp(&near(b, rx, ry).0))
        });
        let Some(anchor) = anchor else {
            self.frames_lost = self.frames_lost.saturating_add(1);
            if self.frames_lost > cfg.track_memory_frames {
                self.last_at = None;
            }
            return Vec::new();
        };
        self.frames_lost = 0;
        // the anchor and its pieces: regions near it close to the learned colour or the anchor's
        let dist = chamfer_from(&anchor.pts, w, h);
        let line: Vec<&LineRegion> = frame
            .regions
            .iter()
            .filter(|&r| {
                let like = cos(r) >= cfg.track_piece_min_cos
                    || colour_cos(r.colour, anchor.colour, cfg.chroma_weight) as f64 >= cfg.track_piece_min_cos;
                std::ptr::eq(r, anchor)
                    || (like && r.pts.iter().any(|&(x, y)| dist[y as usize * w + x as usize] as f64 <= gap))
            })
            .collect();
        self.last_at = line
            .iter()
            .map(|r| near(r, cx, cy))
            .min_by(|a, b| a.0.total_cmp(&b.0))
            .map(|(_, x, y)| [(x as f64 + 0.5) as f32 / w as f32, (y as f64 + 0.5) as f32 / h as f32]);
        line
    }
}

/// Each pixel's distance, in pixels, to the nearest of `pts` in a `w x h` image: the two-pass
/// chamfer transform with steps 1 and sqrt 2 (exact along rows, columns and diagonals, within
/// 8 % elsewhere).
fn chamfer_from(pts: &[(u32, u32)], w: usize, h: usize) -> Vec<f32> {
    let mut d = vec![f32::INFINITY; w * h];
    for &(x, y) in pts {
        d[y as usize * w + x as usize] = 0.0;
    }
    let diag = std::f32::consts::SQRT_2;
    for y in 0..h {
        for x in 0..w {
            let mut v = d[y * w + x];
            if x > 0 {
                v = v.min(d[y * w + x - 1] + 1.0);
            }
            if y > 0 {
                v = v.min(d[(y - 1) * w + x] + 1.0);
                if x > 0 {
                    v = v.min(d[(y - 1) * w + x - 1] + diag);
                }
                if x + 1 < w {
                    v = v.min(d[(y - 1) * w + x + 1] + diag);
                }
            }
            d[y * w + x] = v;
        }
    }
    for y in (0..h).rev() {
        for x in (0..w).rev() {
            let mut v = d[y * w + x];
            if x + 1 < w {
                v = v.min(d[y * w + x + 1] + 1.0);
            }
            if y + 1 < h {
                v = v.min(d[(y + 1) * w + x] + 1.0);
                if x + 1 < w {
                    v = v.min(d[(y + 1) * w + x + 1] + diag);
                }
                if x > 0 {
                    v = v.min(d[(y + 1) * w + x - 1] + diag);
                }
            }
            d[y * w + x] = v;
        }
    }
    d
}

#[cfg(test)]
mod tests {
    use super::*;
    use cavepi_core::rng::Rng;

    /// A textured floor (value noise in 8-px cells, +-`texture` around `floor`, plus sensor
    /// noise of sd 2.5) with a line of colour `line`, `width` px wide, along
    /// `y = slope x + y0`; a lamp fall-off darkens the corners to 60 %.
    fn render(floor: [f64; 3], line: [f64; 3], width: f64, texture: f64, seed: u64) -> (RgbImage, Vec<bool>) {
        let (w, h) = (320u32, 240u32);
        let mut img = RgbImage::new(w, h);
        let mut truth = vec![false; (w * h) as usize];
        let mut rng = Rng::new(seed, 7);
        let cells: Vec<f64> = (0..(w / 8 + 2) * (h / 8 + 2)).map(|_| rng.uniform() * 2.0 - 1.0).collect();
        let cw = (w / 8 + 2) as usize;
        let (slope, y0) = (0.35, 60.0);
        for y in 0..h {
            for x in 0..w {
                let d = ((y as f64) - (slope * x as f64 + y0)).abs() / (1.0 + slope * slope).sqrt();
                let on = d <= width / 2.0;
                truth[(y * w + x) as usize] = on;
                let (cx, cy) = (x as usize / 8, y as usize / 8);
                let (fx, fy) = ((x % 8) as f64 / 8.0, (y % 8) as f64 / 8.0);
                let v = cells[cy * cw + cx] * (1.0 - fx) * (1.0 - fy)
                    + cells[cy * cw + cx + 1] * fx * (1.0 - fy)
                    + cells[(cy + 1) * cw + cx] * (1.0 - fx) * fy
                    + cells[(cy + 1) * cw + cx + 1] * fx * fy;
                let r2 = ((x as f64 - 160.0) / 160.0).powi(2) + ((y as f64 - 120.0) / 120.0).powi(2);
                let lamp = 1.0 - 0.2 * r2;
                for k in 0..3 {
                    let base = if on { line[k] } else { floor[k] * (1.0 + texture * v) };
                    let val = (base * lamp + rng.gauss(2.5)).round().clamp(0.0, 255.0);
                    img.data[((y * w + x) * 3) as usize + k] = val as u8;
                }
            }
        }
        (img, truth)
    }

    /// (true positives, false positives, false negatives) of `m` against `truth`.
    fn score(m: &GrayImage, truth: &[bool]) -> (usize, usize, usize) {
        let mut s = (0, 0, 0);
        for (&p, &t) in m.data.iter().zip(truth) {
            match (p != 0, t) {
                (true, true) => s.0 += 1,
                (true, false) => s.1 += 1,
                (false, true) => s.2 += 1,
                _ => {}
            }
        }
        s
    }

    #[test]
    fn lines_of_every_colour_and_width_on_textured_floors() {
        let floors = [("sand", [150.0, 135.0, 105.0]), ("silt", [70.0, 66.0, 58.0]), ("grey", [110.0, 112.0, 115.0])];
        let lines = [
            ("white", [230.0, 225.0, 210.0]),
            ("gold", [225.0, 180.0, 40.0]),
            ("orange", [230.0, 115.0, 30.0]),
            ("red", [190.0, 30.0, 30.0]),
            ("dark", [25.0, 25.0, 22.0]),
        ];
        let cfg = LineContrastConfig::default();
        for (fi, (fname, floor)) in floors.iter().enumerate() {
            for (li, (lname, line)) in lines.iter().enumerate() {
                if fname == &"silt" && lname == &"dark" {
                    continue; // too little contrast to ask for
                }
                for (wi, width) in [3.0, 8.0, 16.0].into_iter().enumerate() {
                    let (img, truth) = render(*floor, *line, width, 0.15, (fi * 100 + li * 10 + wi) as u64);
                    let m = contrast_mask(&img, &cfg);
                    let (tp, fp, fn_) = score(&m, &truth);
                    let precision = tp as f64 / (tp + fp).max(1) as f64;
                    let recall = tp as f64 / (tp + fn_).max(1) as f64;
                    assert!(
                        precision > 0.9 && recall > 0.5,
                        "{lname} {width} px line on {fname}: precision {precision:.3}, recall {recall:.3}"
                    );
                }
            }
        }
    }

    #[test]
    fn textured_floors_without_a_line_give_nothing() {
        let cfg = LineContrastConfig::default();
        for (i, floor) in [[150.0, 135.0, 105.0], [70.0, 66.0, 58.0], [110.0, 112.0, 115.0]].iter().enumerate() {
            // a "line" of the floor's own colour: nothing to see
            let (img, _) = render(*floor, *floor, 8.0, 0.25, 900 + i as u64);
            let m = contrast_mask(&img, &cfg);
            let on = m.data.iter().filter(|&&v| v != 0).count();
            assert!(on < img.data.len() / 3 / 1000, "floor {floor:?}: {on} px labelled line");
        }
    }

    /// Pixel `(x, y)` of `img` set to `c` plus sensor noise of sd 2.5 per channel.
    fn put_noisy(img: &mut RgbImage, x: u32, y: u32, c: [f64; 3], rng: &mut Rng) {
        let i = ((y * img.width + x) * 3) as usize;
        for (k, ck) in c.iter().enumerate() {
            img.data[i + k] = (ck + rng.gauss(2.5)).round().clamp(0.0, 255.0) as u8;
        }
    }

    /// A sand floor (sensor noise of sd 2.5) with two gold bars 6 px wide, a slight slant,
    /// their centres crossing the middle row at `xs` (px), 320 x 240; the first bar's pixels.
    fn two_ropes(xs: [f64; 2], seed: u64) -> (RgbImage, Vec<bool>) {
        let (w, h) = (320u32, 240u32);
        let mut img = RgbImage::new(w, h);
        let mut first = vec![false; (w * h) as usize];
        let mut rng = Rng::new(seed, 11);
        for y in 0..h {
            for x in 0..w {
                let at = |x0: f64| ((x as f64) - (x0 + 0.1 * (y as f64 - 120.0))).abs() <= 3.0;
                first[(y * w + x) as usize] = at(xs[0]);
                let c = if at(xs[0]) || at(xs[1]) { [235.0, 190.0, 45.0] } else { [150.0, 140.0, 110.0] };
                put_noisy(&mut img, x, y, c, &mut rng);
            }
        }
        (img, first)
    }

    #[test]
    fn the_followed_line_is_kept_and_a_second_rope_of_its_colour_is_not() {
        // the vehicle starts over the first rope (30 px left of the centre); a second rope of
        // the same colour lies 110 px to its right. Both drift left 15 px a frame, so after
        // four frames the second rope is nearer the centre than the first.
        let follow = LineContrastConfig { track_position: true, ..LineContrastConfig::default() };
        let colour_only = LineContrastConfig { track_position: false, ..follow };
        let (mut a, mut b) = (LineColourModel::default(), LineColourModel::default());
        for k in 0..6 {
            let x0 = 130.0 - 15.0 * k as f64;
            let (img, first) = two_ropes([x0, x0 + 110.0], 40 + k);
            let on_first = |m: &GrayImage| (0..first.len()).filter(|&i| m.data[i] != 0 && first[i]).count();
            let off_first = |m: &GrayImage| (0..first.len()).filter(|&i| m.data[i] != 0 && !first[i]).count();
            let frame = line_regions(&img, &follow);
            assert_eq!(frame.regions.len(), 2, "frame {k}: both ropes are line-shaped");
            let m = frame.paint(&a.select(&frame, &follow));
            let truth = first.iter().filter(|&&t| t).count();
            assert!(on_first(&m) > truth / 2, "frame {k}: the followed rope is kept ({} of {truth} px)", on_first(&m));
            assert!(
                off_first(&m) < truth / 10,
                "frame {k}: the second rope is not ({} px off the first)",
                off_first(&m)
            );
            // by colour alone both ropes are the line
            let frame = line_regions(&img, &colour_only);
            let m = frame.paint(&b.select(&frame, &colour_only));
            assert!(off_first(&m) > truth / 2, "frame {k}: by colour alone the second rope is kept too");
        }
        assert!(
            a.last_at.is_some_and(|[x, _]| x < 0.5),
            "the remembered position is the first rope's: {:?}",
            a.last_at
        );
        // frames without the line: the position is forgotten after track_memory_frames
        let empty = LineRegions { regions: vec![], ..line_regions(&two_ropes([130.0, 240.0], 1).0, &follow) };
        for _ in 0..=follow.track_memory_frames {
            assert!(a.select(&empty, &follow).is_empty());
        }
        assert_eq!(a.last_at, None);
    }

    #[test]
    fn where_the_line_was_the_region_of_its_colour_wins_over_the_grout_crossing_it() {
        // the model's red line and a grey grout line, both within the gap of where the line
        // was; the grout (cosine 0.8 to the line's colour: it passes the near test) is nearer
        let cfg = LineContrastConfig { track_position: true, ..LineContrastConfig::default() };
        let region = |pts: Vec<(u32, u32)>, colour: [f32; 3]| LineRegion { shape: RegionShape::of(&pts), pts, colour };
        let red = [-87.0f32, 57.0, 29.0];
        let grout = [-87.0f32, 0.0, 0.0];
        assert!((0.7..0.9).contains(&colour_cos(grout, red, 1.0)));
        let frame = LineRegions {
            regions: vec![
                region((60..180).map(|y| (160, y)).collect(), grout),
                region((0..100).map(|x| (110 + x, 124)).collect(), red),
            ],
            factor: 1,
            work_width: 320,
            work_height: 240,
            width: 320,
            height: 240,
        };
        let mut model = LineColourModel { colour: Some(red), last_at: Some([0.5, 0.5]), ..Default::default() };
        let kept = model.select(&frame, &cfg);
        assert_eq!(kept.len(), 1);
        assert_eq!(kept[0].colour, red, "the line, not the grout");
    }

    #[test]
    fn a_moss_strand_touching_the_line_is_not_a_piece_of_it_and_a_dash_of_the_line_is() {
        // a red line along a row, a dash of it further on past a gap, and a dark green strand
        // starting next to its end (cosine about 0.93 to the red: within track_min_cos, not
        // within track_piece_min_cos)
        let cfg = LineContrastConfig { track_position: true, ..LineContrastConfig::default() };
        let region = |pts: Vec<(u32, u32)>, colour: [f32; 3]| LineRegion { shape: RegionShape::of(&pts), pts, colour };
        let red = [-80.0f32, 70.0, 31.0];
        let moss = [-66.0f32, 23.0, 18.0];
        let cos = colour_cos(moss, red, cfg.chroma_weight) as f64;
        assert!(cos >= cfg.track_min_cos && cos < cfg.track_piece_min_cos, "{cos}");
        let frame = LineRegions {
            regions: vec![
                region((100..200).map(|x| (x, 120)).collect(), red),
                region((215..300).map(|x| (x, 121)).collect(), [-78.0, 68.0, 30.0]),
                region((0..90).map(|k| (205 + k / 3, 128 + k)).collect(), moss),
            ],
            factor: 1,
            work_width: 320,
            work_height: 240,
            width: 320,
            height: 240,
        };
        let mut model = LineColourModel { colour: Some(red), last_at: Some([0.5, 0.5]), ..Default::default() };
        let kept: Vec<[f32; 3]> = model.select(&frame, &cfg).iter().map(|r| r.colour).collect();
        assert_eq!(kept, vec![red, [-78.0, 68.0, 30.0]], "the line and its dash, not the strand");
        // by colour alone the strand is the line too
        let colour_only = LineContrastConfig { track_position: false, ..cfg };
        let mut model = LineColourModel { colour: Some(red), ..Default::default() };
        assert_eq!(model.select(&frame, &colour_only).len(), 3);
    }

    #[test]
    fn the_chamfer_distance() {
        let d = chamfer_from(&[(2, 1)], 5, 4);
        let at = |x: usize, y: usize| d[y * 5 + x];
        assert_eq!(at(2, 1), 0.0);
        assert_eq!(at(4, 1), 2.0);
        assert_eq!(at(2, 3), 2.0);
        assert!((at(4, 3) - 2.0 * std::f32::consts::SQRT_2).abs() < 1e-6);
        assert!(chamfer_from(&[], 3, 3).iter().all(|v| v.is_infinite()));
    }

    #[test]
    fn round_blobs_and_steps_are_not_lines() {
        // a bright disc of radius 20 and a step from dark to bright at x = 200
        let (w, h) = (320u32, 240u32);
        let mut img = RgbImage::new(w, h);
        for y in 0..h {
            for x in 0..w {
                let disc = (x as f64 - 80.0).powi(2) + (y as f64 - 120.0).powi(2) <= 400.0;
                let v = if disc {
                    230
                } else if x >= 200 {
                    160
                } else {
                    70
                };
                img.data[((y * w + x) * 3) as usize..][..3].copy_from_slice(&[v, v, v]);
            }
        }
        let m = contrast_mask(&img, &LineContrastConfig::default());
        let on = m.data.iter().filter(|&&v| v != 0).count();
        assert_eq!(on, 0, "{on} px labelled line");
    }

    /// A grey tiled floor (dark grout 2 px wide every 40 px) with a `line`-coloured band 8 px
    /// wide along `y = 0.35 x + 60`, `w x h`, sensor noise of sd 2.5.
    fn tiles(line: [f64; 3], w: u32, h: u32, seed: u64) -> (RgbImage, Vec<bool>) {
        let mut img = RgbImage::new(w, h);
        let mut truth = vec![false; (w * h) as usize];
        let mut rng = Rng::new(seed, 9);
        let s = w as f64 / 320.0;
        for y in 0..h {
            for x in 0..w {
                let d = ((y as f64) - (0.35 * x as f64 + 60.0 * s)).abs() / (1.0f64 + 0.35 * 0.35).sqrt();
                let on = d <= 4.0 * s;
                truth[(y * w + x) as usize] = on;
                let grout = (x as f64 / s) as u32 % 40 == 17
                    || (x as f64 / s) as u32 % 40 == 18
                    || (y as f64 / s) as u32 % 40 == 7
                    || (y as f64 / s) as u32 % 40 == 8;
                let c = if on {
                    line
                } else if grout {
                    [70.0, 75.0, 75.0]
                } else {
                    [160.0, 165.0, 160.0]
                };
                put_noisy(&mut img, x, y, c, &mut rng);
            }
        }
        (img, truth)
    }

    #[test]
    fn the_learned_colour_keeps_the_line_apart_from_tile_grout() {
        let cfg = LineContrastConfig::default();
        for (name, line) in [("red", [190.0, 35.0, 30.0]), ("white", [235.0, 235.0, 225.0])] {
            let (img, truth) = tiles(line, 320, 240, 1);
            let frame = line_regions(&img, &cfg);
            // without a colour the grout's grid is line-shaped too
            let (tp, fp, fn_) = score(&frame.paint(&frame.regions.iter().collect::<Vec<_>>()), &truth);
            assert!(tp > (tp + fn_) * 9 / 10 && fp > tp, "{name}: {tp} {fp} {fn_}");
            // the line passes the centre: the model learns its colour, and keeps it
            let mut model = LineColourModel::default();
            for k in 0..3 {
                let kept = model.select(&frame, &cfg);
                let (tp, fp, fn_) = score(&frame.paint(&kept), &truth);
                let (p, r) = (tp as f64 / (tp + fp).max(1) as f64, tp as f64 / (tp + fn_).max(1) as f64);
                assert!(p > 0.9 && r > 0.9, "{name} line on tiles, frame {k}: precision {p:.3}, recall {r:.3}");
            }
            assert!(model.colour.is_some());
            // following the line it is on: the grout crossing it there is not the line either
            let follow = LineContrastConfig { track_position: true, ..cfg };
            let mut model = LineColourModel::default();
            for k in 0..3 {
                let kept = model.select(&frame, &follow);
                let (tp, fp, fn_) = score(&frame.paint(&kept), &truth);
                let (p, r) = (tp as f64 / (tp + fp).max(1) as f64, tp as f64 / (tp + fn_).max(1) as f64);
                assert!(
                    p > 0.9 && r > 0.9,
                    "{name} line on tiles, followed, frame {k}: precision {p:.3}, recall {r:.3}"
                );
            }
            // joined with the grout the line is no region of its own
            let joined = LineContrastConfig { min_colour_cos: -1.0, ..cfg };
            let (tp, _, _) = score(&contrast_mask(&img, &joined), &truth);
            let on_line = truth.iter().filter(|&&t| t).count();
            assert!(tp < on_line / 5, "{name}: {tp} of {on_line} line px found through the grout's grid");
        }
        // nothing near the centre and no colour yet: every line-shaped region is kept
        let mut model = LineColourModel::default();
        let (img, _) = render([110.0, 112.0, 115.0], [230.0, 225.0, 210.0], 8.0, 0.15, 5);
        let far = LineContrastConfig { learn_radius_frac: 0.0, ..cfg };
        let frame = line_regions(&img, &far);
        assert_eq!(model.select(&frame, &far).len(), frame.regions.len());
        assert_eq!(model.colour, None);
    }

    #[test]
    fn wide_images_are_measured_at_the_working_width() {
        let cfg = LineContrastConfig::default();
        assert_eq!((work_factor(640, &cfg), work_factor(256, &cfg), work_factor(1280, &cfg)), (2, 1, 4));
        assert_eq!(work_factor(640, &LineContrastConfig { work_width_px: 0, ..cfg }), 1);
        // 641 x 481: a partial block at the right and bottom edges
        let (img, truth) = tiles([235.0, 235.0, 225.0], 641, 481, 2);
        let frame = line_regions(&img, &cfg);
        assert_eq!((frame.factor, frame.work_width, frame.work_height), (2, 320, 240));
        let m = frame.paint(&LineColourModel::default().select(&frame, &cfg));
        assert_eq!((m.width, m.height, m.data.len()), (641, 481, 641 * 481));
        let (tp, fp, fn_) = score(&m, &truth);
        let (p, r) = (tp as f64 / (tp + fp).max(1) as f64, tp as f64 / (tp + fn_).max(1) as f64);
        assert!(p > 0.8 && r > 0.8, "at half resolution: precision {p:.3}, recall {r:.3}");
        // the line reaches the right edge, so the left-out column is filled from its neighbour
        assert!((0..481).any(|y| m.data[y * 641 + 640] != 0));
    }

    #[test]
    fn region_shapes() {
        let bar: Vec<(u32, u32)> = (0..100).flat_map(|x| (0..4).map(move |y| (x, y))).collect();
        let s = RegionShape::of(&bar);
        assert_eq!(s.area_px, 400);
        assert!((s.length_px - 100.0).abs() < 0.1, "{s:?}");
        assert!((s.width_px - 4.0).abs() < 0.01, "{s:?}");
        let cfg = LineContrastConfig::default();
        assert!(s.is_line(320, &cfg));
        assert!(!s.is_line(1000, &cfg), "too short for a 1000 px image");
        let square: Vec<(u32, u32)> = (0..30).flat_map(|x| (0..30).map(move |y| (x, y))).collect();
        assert!(!RegionShape::of(&square).is_line(100, &cfg));
        assert_eq!(RegionShape::of(&[]).area_px, 0);
        // two regions, 8-connected diagonally within one
        let mut m = GrayImage::new(6, 4);
        for (x, y) in [(0, 0), (1, 1), (2, 2), (5, 0)] {
            m.data[y * 6 + x] = 255;
        }
        let r = regions(&m);
        assert_eq!(r, vec![vec![(0, 0), (1, 1), (2, 2)], vec![(5, 0)]]);
    }

    #[test]
    fn odd_images_and_config() {
        let cfg = LineContrastConfig::default();
        assert!(contrast_mask(&RgbImage::new(0, 0), &cfg).data.is_empty());
        assert_eq!(contrast_mask(&RgbImage { width: 1, height: 1, data: vec![9, 9, 9] }, &cfg).data, vec![0]);
        let short = RgbImage { width: 8, height: 4, data: vec![255; 5] };
        assert_eq!(contrast_mask(&short, &cfg).data, vec![0; 32]);
        let flat = RgbImage { width: 64, height: 48, data: vec![100; 64 * 48 * 3] };
        assert!(contrast_mask(&flat, &cfg).data.iter().all(|&v| v == 0));
        assert!(cfg.check().is_ok());
        assert!(LineContrastConfig { noise_factor: f64::NAN, ..cfg }.check().unwrap_err().contains("noise_factor"));
        assert!(LineContrastConfig { background_frac: 0.0, ..cfg }.check().is_err());
        assert!(LineContrastConfig { min_colour_cos: 1.5, ..cfg }.check().unwrap_err().contains("min_colour_cos"));
        let d: LineContrastConfig = serde_json::from_str("{}").unwrap();
        assert_eq!(d, cfg);
        assert!(serde_json::from_str::<LineContrastConfig>(r#"{"k": 1}"#).is_err());
    }

    #[test]
    fn deterministic() {
        let (img, _) = render([150.0, 135.0, 105.0], [230.0, 225.0, 210.0], 6.0, 0.15, 3);
        let cfg = LineContrastConfig::default();
        assert_eq!(contrast_mask(&img, &cfg), contrast_mask(&img, &cfg));
    }
}
