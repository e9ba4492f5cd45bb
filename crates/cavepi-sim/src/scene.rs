//! Scene content of a world: floor and wall materials, a ceiling, the tank's edge, cracks,
//! markers on the line and distractors (roots, moss, other ropes), each with a class id for
//! the class mask (docs/rendering.md). All of it is optional (`[scene]` in the world file,
//! docs/worlds.md): a world without `[scene]` renders exactly as before.
//!
//! Geometry stays exact: markers are flat discs and triangles, strands are capsule chains
//! (like the caveline), the ceiling is a plane; textures (materials, cracks, the edge band)
//! only change a surface's colour and class, never where a ray hits.

use crate::world::{Caveline, CavelineSpec, Floor};
use cavepi_core::frames::Vec3;
use cavepi_core::rng::Rng;
use serde::{Deserialize, Serialize};

/// Class ids of the class mask.
pub mod class {
    /// Water, floor, anything else.
    pub const BACKGROUND: u8 = 0;
    /// The caveline.
    pub const CAVELINE: u8 = 1;
    /// An arrow marker on the line.
    pub const ARROW: u8 = 2;
    /// A cookie (disc) marker on the line.
    pub const COOKIE: u8 = 3;
    /// A tree root.
    pub const ROOT: u8 = 4;
    /// A moss strand.
    pub const MOSS: u8 = 5;
    /// Another rope (not the guide line).
    pub const OTHER_ROPE: u8 = 6;
    /// A crack in the floor.
    pub const CRACK: u8 = 7;
    /// The tank's edge: the band where walls meet the floor, and the rim at the surface.
    pub const TANK_EDGE: u8 = 8;
    /// A wall (tank side or rock face).
    pub const WALL: u8 = 9;
    /// The ceiling (overhead rock).
    pub const CEILING: u8 = 10;
    /// Names by id, for meta.jsonl and the docs.
    pub const NAMES: [&str; 11] = [
        "background",
        "caveline",
        "arrow",
        "cookie",
        "root",
        "moss",
        "other_rope",
        "crack",
        "tank_edge",
        "wall",
        "ceiling",
    ];
}

/// `[scene]`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SceneSpec {
    /// Procedural floor texture (`plain` keeps `floor.color_rgb` and its tile grid).
    #[serde(default)]
    pub floor_material: Material,
    /// Procedural wall texture.
    #[serde(default)]
    pub wall_material: Material,
    /// Feature size of the textures' noise, m.
    #[serde(default = "default_texture_m")]
    pub texture_m: f64,
    /// How strongly the texture modulates the albedo (0 = not at all, 1 = fully).
    #[serde(default = "default_contrast")]
    pub texture_contrast: f64,
    /// Seed of the textures and of `scatter`.
    #[serde(default)]
    pub seed: u64,
    /// Depth of a flat ceiling of overhead rock, m (absent = open water to the surface).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ceiling_depth_m: Option<f64>,
    /// Ceiling colour, RGB.
    #[serde(default = "default_ceiling_rgb")]
    pub ceiling_rgb: [u8; 3],
    /// Width of the tank's edge band where walls meet the floor and at the rim, m (0 = none).
    #[serde(default)]
    pub tank_edge_m: f64,
    /// Colour of the edge band, RGB.
    #[serde(default = "default_edge_rgb")]
    pub edge_rgb: [u8; 3],
    /// Markers on the caveline.
    #[serde(default)]
    pub markers: Vec<MarkerSpec>,
    /// Explicit distractor strands.
    #[serde(default)]
    pub strands: Vec<StrandSpec>,
    /// Randomly placed strands near the line.
    #[serde(default)]
    pub scatter: Vec<ScatterSpec>,
    /// Cracks in the floor.
    #[serde(default)]
    pub cracks: Vec<CrackSpec>,
    /// How roots look: `bark` (the default: each root tapers from its start to 40 % of its
    /// diameter at its tip, and its bark is furrowed along it, 0.55 to 1.15 times its colour)
    /// or `rope` (a uniform capsule chain of one flat colour, like the caveline: the twin's
    /// roots before 2026-12-21).
    #[serde(default)]
    pub root_look: RootLook,
}

/// How the scene's roots are drawn (`[scene] root_look`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RootLook {
    /// Tapering, with furrowed bark.
    #[default]
    Bark,
    /// Uniform and flat-coloured, like the caveline.
    Rope,
}

fn default_texture_m() -> f64 {
    0.25
}
fn default_contrast() -> f64 {
    0.35
}
fn default_ceiling_rgb() -> [u8; 3] {
    [95, 90, 80]
}
fn default_edge_rgb() -> [u8; 3] {
    [45, 55, 60]
}

/// A procedural surface texture.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Material {
    /// The surface's own colour (and the floor's tile grid).
    #[default]
    Plain,
    /// Fine grain and ripples.
    Sand,
    /// Blotchy, high contrast, bumpy (shading follows a height field).
    Rock,
    /// Soft, low-frequency mottling.
    Silt,
    /// Square tiles with dark grout and slightly different tiles (`floor.tile_m`, else 0.25 m).
    Tiles,
}

/// `[[scene.markers]]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MarkerSpec {
    /// `arrow` or `cookie`.
    pub kind: MarkerKind,
    /// Arc length along the caveline (horizontal), m.
    pub s_m: f64,
    /// Length of an arrow, diameter of a cookie, m.
    #[serde(default = "default_marker_size")]
    pub size_m: f64,
    /// Where an arrow points: `forward` (increasing arc length) or `backward`.
    #[serde(default)]
    pub direction: Direction,
    /// Colour, RGB (default: grey arrow, white cookie).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub color_rgb: Option<[u8; 3]>,
}

fn default_marker_size() -> f64 {
    0.1
}

/// A marker's kind.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum MarkerKind {
    /// A triangle pointing along the line.
    Arrow,
    /// A disc.
    Cookie,
}

/// An arrow's direction along the line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Direction {
    /// Towards increasing arc length.
    #[default]
    Forward,
    /// Towards the line's start.
    Backward,
}

/// A distractor strand's kind.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum StrandKind {
    /// A tree root (dark brown).
    Root,
    /// A moss strand (dark green).
    Moss,
    /// Another rope.
    Rope,
}

impl StrandKind {
    /// The class id.
    pub fn class_id(self) -> u8 {
        match self {
            StrandKind::Root => class::ROOT,
            StrandKind::Moss => class::MOSS,
            StrandKind::Rope => class::OTHER_ROPE,
        }
    }

    fn default_rgb(self) -> [u8; 3] {
        match self {
            StrandKind::Root => [70, 52, 38],
            StrandKind::Moss => [45, 70, 35],
            StrandKind::Rope => [200, 185, 60],
        }
    }
}

/// `[[scene.strands]]`: a capsule chain like the caveline.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StrandSpec {
    /// `root`, `moss` or `rope`.
    pub kind: StrandKind,
    /// Points as in `caveline.points_m`: `[n, e]` on the floor or `[n, e, d]`.
    pub points_m: Vec<Vec<f64>>,
    /// Diameter, m.
    #[serde(default = "default_strand_diameter")]
    pub diameter_m: f64,
    /// Sag between tie-offs, m.
    #[serde(default)]
    pub sag_m: f64,
    /// Colour, RGB (default by kind).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub color_rgb: Option<[u8; 3]>,
}

fn default_strand_diameter() -> f64 {
    0.015
}

/// `[[scene.scatter]]`: `count` random wiggly strands on the floor starting within
/// `within_m` of the line.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScatterSpec {
    /// `root`, `moss` or `rope`.
    pub kind: StrandKind,
    /// How many.
    pub count: u32,
    /// Largest horizontal distance of a strand's start from the line, m.
    #[serde(default = "default_within")]
    pub within_m: f64,
    /// Least and largest length, m.
    #[serde(default = "default_scatter_length")]
    pub length_m: [f64; 2],
    /// Least and largest diameter, m.
    #[serde(default = "default_scatter_diameter")]
    pub diameter_m: [f64; 2],
    /// Colour, RGB (default by kind).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub color_rgb: Option<[u8; 3]>,
}

fn default_within() -> f64 {
    0.6
}
fn default_scatter_length() -> [f64; 2] {
    [0.3, 1.2]
}
fn default_scatter_diameter() -> [f64; 2] {
    [0.005, 0.02]
}

/// `[[scene.cracks]]`: a dark line in the floor texture.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CrackSpec {
    /// `[[n, e], ...]`, m.
    pub points_m: Vec<[f64; 2]>,
    /// Width, m.
    #[serde(default = "default_crack_width")]
    pub width_m: f64,
}

fn default_crack_width() -> f64 {
    0.02
}

impl SceneSpec {
    /// Range checks; `Err((key below scene., why))`.
    pub fn validate(&self) -> Result<(), (String, String)> {
        let fin = |v: &[f64]| v.iter().all(|x| x.is_finite());
        if !(self.texture_m > 0.0 && self.texture_m <= 100.0) {
            return Err(("texture_m".into(), format!("must be in (0, 100] m, got {}", self.texture_m)));
        }
        if !(0.0..=1.0).contains(&self.texture_contrast) {
            return Err(("texture_contrast".into(), format!("must be in [0, 1], got {}", self.texture_contrast)));
        }
        if let Some(c) = self.ceiling_depth_m {
            if !(c > 0.0 && c.is_finite()) {
                return Err(("ceiling_depth_m".into(), format!("must be > 0, got {c}")));
            }
        }
        if !(self.tank_edge_m >= 0.0 && self.tank_edge_m <= 1.0) {
            return Err(("tank_edge_m".into(), format!("must be in [0, 1] m, got {}", self.tank_edge_m)));
        }
        for (i, m) in self.markers.iter().enumerate() {
            if !(m.s_m >= 0.0 && m.s_m.is_finite()) {
                return Err((format!("markers[{i}].s_m"), format!("must be >= 0, got {}", m.s_m)));
            }
            if !(m.size_m > 0.0 && m.size_m <= 1.0) {
                return Err((format!("markers[{i}].size_m"), format!("must be in (0, 1] m, got {}", m.size_m)));
            }
        }
        for (i, s) in self.strands.iter().enumerate() {
            if s.points_m.len() < 2 {
                return Err((format!("strands[{i}].points_m"), "needs at least two points".into()));
            }
            for (j, p) in s.points_m.iter().enumerate() {
                if !(p.len() == 2 || p.len() == 3) || !fin(p) {
                    return Err((
                        format!("strands[{i}].points_m[{j}]"),
                        "must be [n, e] or [n, e, d] in metres".into(),
                    ));
                }
                if p.len() == 3 && p[2] < 0.0 {
                    return Err((format!("strands[{i}].points_m[{j}]"), "is above the surface".into()));
                }
            }
            if !(s.diameter_m > 0.0 && s.diameter_m < 0.5) {
                return Err((
                    format!("strands[{i}].diameter_m"),
                    format!("must be in (0, 0.5) m, got {}", s.diameter_m),
                ));
            }
            if !(s.sag_m >= 0.0 && s.sag_m <= 5.0) {
                return Err((format!("strands[{i}].sag_m"), format!("must be in [0, 5] m, got {}", s.sag_m)));
            }
        }
        for (i, s) in self.scatter.iter().enumerate() {
            if s.count > 2000 {
                return Err((format!("scatter[{i}].count"), format!("at most 2000, got {}", s.count)));
            }
            if !(s.within_m >= 0.0 && s.within_m <= 100.0) {
                return Err((format!("scatter[{i}].within_m"), format!("must be in [0, 100] m, got {}", s.within_m)));
            }
            let [l0, l1] = s.length_m;
            if !(l0 > 0.0 && l1 >= l0 && l1 <= 50.0) {
                return Err((format!("scatter[{i}].length_m"), "needs 0 < min <= max <= 50 m".into()));
            }
            let [d0, d1] = s.diameter_m;
            if !(d0 > 0.0 && d1 >= d0 && d1 < 0.5) {
                return Err((format!("scatter[{i}].diameter_m"), "needs 0 < min <= max < 0.5 m".into()));
            }
        }
        for (i, c) in self.cracks.iter().enumerate() {
            if c.points_m.len() < 2 || !c.points_m.iter().all(|p| fin(p)) {
                return Err((format!("cracks[{i}].points_m"), "needs at least two finite [n, e] points".into()));
            }
            if !(c.width_m > 0.0 && c.width_m <= 0.5) {
                return Err((format!("cracks[{i}].width_m"), format!("must be in (0, 0.5] m, got {}", c.width_m)));
            }
        }
        Ok(())
    }
}

/// A distractor strand, resolved: a polyline of capsules.
#[derive(Debug, Clone)]
pub struct Strand {
    /// The capsule chain (built like the caveline: draped, sagging; a root with bark tapers).
    pub line: Caveline,
    /// Class id.
    pub class_id: u8,
    /// The seed of a root's bark texture; None: one flat colour.
    pub bark_seed: Option<u64>,
}

/// A barked root's diameter at its tip, as a fraction of its diameter at its start.
pub const ROOT_TIP_FRAC: f64 = 0.4;
/// Bark furrows: the texture's cell along the root and around it, m.
const BARK_ALONG_M: f64 = 0.05;
const BARK_AROUND_M: f64 = 0.004;

impl Strand {
    /// Makes `line` a root with bark: each segment's radius falls linearly with the arc
    /// length at its middle, from `radius_m` at the start to [`ROOT_TIP_FRAC`] of it at the
    /// tip, and every point is lowered by what its radius lost, so a root lying on the floor
    /// still rests on it.
    fn bark(mut line: Caveline, class_id: u8, seed: u64) -> Self {
        let len = line.length_m().max(1e-9);
        let r0 = line.radius_m;
        let f = |s: f64| 1.0 - (1.0 - ROOT_TIP_FRAC) * (s / len).clamp(0.0, 1.0);
        line.seg_radius_m = (0..line.n_segments())
            .map(|i| {
                let s1 = line.s_m.get(i + 1).copied().unwrap_or(len);
                r0 * f(0.5 * (line.s_m[i] + s1))
            })
            .collect();
        for (p, &s) in line.points.iter_mut().zip(&line.s_m) {
            p[2] += r0 * (1.0 - f(s));
        }
        Strand { line, class_id, bark_seed: Some(seed) }
    }

    /// Albedo (0..255 per channel) at the point `p` (NED) of segment `seg`, where the outward
    /// normal is `normal`: the strand's colour, and for a root with bark that colour times
    /// 0.55 to 1.15 from value noise in cells [`BARK_ALONG_M`] long and [`BARK_AROUND_M`]
    /// around (furrows along the root).
    pub fn albedo(&self, seg: usize, p: &Vec3, normal: &Vec3) -> [f64; 3] {
        let base = rgb_f(self.line.color_rgb);
        let Some(seed) = self.bark_seed else { return base };
        let (a, b) = self.line.segment(seg);
        let (a, b) = (Vec3::from(a), Vec3::from(b));
        let l = (b - a).norm().max(1e-12);
        let u = (b - a) / l;
        let along = self.line.s_m[seg] + (p - a).dot(&u).clamp(0.0, l);
        // the angle of the normal about the axis, from the horizontal side of the axis
        let n = u.y.hypot(u.x);
        let side = if n > 1e-9 { Vec3::new(u.y / n, -u.x / n, 0.0) } else { Vec3::x() };
        let angle = normal.dot(&u.cross(&side)).atan2(normal.dot(&side));
        let around = angle * self.line.seg_radius(seg);
        let k = 0.55 + 0.6 * value_noise(seed, along / BARK_ALONG_M, around / BARK_AROUND_M);
        base.map(|c| (c * k).min(255.0))
    }
}

/// A flat marker lying on the rope's top.
#[derive(Debug, Clone, Copy)]
pub struct Marker {
    /// Class id ([`class::ARROW`] or [`class::COOKIE`]).
    pub class_id: u8,
    /// Centre, NED m (on the plane d = centre.d).
    pub centre_ned_m: [f64; 3],
    /// Unit direction (n, e) an arrow points along.
    pub dir_ne: [f64; 2],
    /// Length of an arrow, diameter of a cookie, m.
    pub size_m: f64,
    /// Colour, RGB.
    pub color_rgb: [u8; 3],
}

impl Marker {
    /// Whether (n, e) lies on the marker (in its plane).
    pub fn contains(&self, n: f64, e: f64) -> bool {
        let (x, y) = (n - self.centre_ned_m[0], e - self.centre_ned_m[1]);
        if self.class_id == class::COOKIE {
            let r = 0.5 * self.size_m;
            return x * x + y * y <= r * r;
        }
        // triangle: tip at +0.6 size along dir, base at -0.4 size, half-width 0.35 size
        let [dn, de] = self.dir_ne;
        let along = x * dn + y * de;
        let across = -x * de + y * dn;
        let s = self.size_m;
        if along < -0.4 * s || along > 0.6 * s {
            return false;
        }
        across.abs() <= 0.35 * s * (0.6 * s - along) / s
    }

    /// The corners of a horizontal square that holds the marker, NED m.
    pub fn bounds_ned_m(&self) -> [[f64; 3]; 4] {
        let [n, e, d] = self.centre_ned_m;
        let r = 0.6 * self.size_m;
        [[n - r, e - r, d], [n + r, e - r, d], [n + r, e + r, d], [n - r, e + r, d]]
    }
}

/// A crack, resolved, with its bounding box.
#[derive(Debug, Clone)]
pub struct Crack {
    /// The polyline (n, e), m.
    pub points_m: Vec<[f64; 2]>,
    /// Half the width, m.
    pub half_width_m: f64,
    /// (min n, min e, max n, max e) grown by the half width.
    pub bbox: [f64; 4],
}

/// A world's scene content, resolved.
#[derive(Debug, Clone)]
pub struct Scene {
    /// The spec it came from.
    pub spec: SceneSpec,
    /// Markers on the line.
    pub markers: Vec<Marker>,
    /// Strands (explicit, then scattered).
    pub strands: Vec<Strand>,
    /// Cracks.
    pub cracks: Vec<Crack>,
}

/// Seed stream of `scatter` draws.
const SCATTER_STREAM: u64 = 0x7363_6174;

/// The bark texture's seed of the scene's strand number `i` (explicit strands first, then
/// scattered ones): not drawn from the scatter stream, so the roots lie where they did.
fn bark_seed(scene_seed: u64, i: u64) -> u64 {
    scene_seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ (0x6261_726b_0000_0000 | i)
}

impl Scene {
    /// Builds markers, strands and cracks for a world's floor and line.
    pub fn new(spec: &SceneSpec, floor: &Floor, line: &Caveline) -> Self {
        let markers = spec
            .markers
            .iter()
            .map(|m| {
                let len = line.length_m();
                let s = m.s_m.min(len);
                let p = line.point_at(s);
                let (a, b) = (line.point_at((s - 0.02).max(0.0)), line.point_at((s + 0.02).min(len)));
                let (mut dn, mut de) = (b[0] - a[0], b[1] - a[1]);
                let l = dn.hypot(de).max(1e-12);
                (dn, de) = (dn / l, de / l);
                if m.direction == Direction::Backward {
                    (dn, de) = (-dn, -de);
                }
                let (class_id, rgb) = match m.kind {
                    MarkerKind::Arrow => (class::ARROW, [150, 150, 150]),
                    MarkerKind::Cookie => (class::COOKIE, [235, 235, 225]),
                };
                Marker {
                    class_id,
                    // lying on top of the rope, 2 mm above it
                    centre_ned_m: [p[0], p[1], p[2] - line.radius_m - 0.002],
                    dir_ne: [dn, de],
                    size_m: m.size_m,
                    color_rgb: m.color_rgb.unwrap_or(rgb),
                }
            })
            .collect();
        let strand = |kind: StrandKind, points: Vec<Vec<f64>>, dia: f64, sag: f64, rgb: Option<[u8; 3]>, seed: u64| {
            let cs = CavelineSpec {
                points_m: points,
                closed: false,
                diameter_m: dia,
                color_rgb: rgb.unwrap_or(kind.default_rgb()),
                sag_m: sag,
                buried: Vec::new(),
            };
            let line = Caveline::from_spec(&cs, floor);
            if kind == StrandKind::Root && spec.root_look == RootLook::Bark {
                Strand::bark(line, kind.class_id(), seed)
            } else {
                Strand { line, class_id: kind.class_id(), bark_seed: None }
            }
        };
        let mut strands: Vec<Strand> = spec
            .strands
            .iter()
            .enumerate()
            .map(|(i, s)| {
                let seed = bark_seed(spec.seed, i as u64);
                strand(s.kind, s.points_m.clone(), s.diameter_m, s.sag_m, s.color_rgb, seed)
            })
            .collect();
        for (k, sc) in spec.scatter.iter().enumerate() {
            let mut g = Rng::new(spec.seed, SCATTER_STREAM + k as u64);
            for _ in 0..sc.count {
                let s = g.uniform() * line.length_m();
                let p = line.point_at(s);
                let ang = g.uniform() * std::f64::consts::TAU;
                let r = sc.within_m * g.uniform().sqrt();
                let (mut n, mut e) = (p[0] + r * ang.cos(), p[1] + r * ang.sin());
                let length = sc.length_m[0] + (sc.length_m[1] - sc.length_m[0]) * g.uniform();
                let dia = sc.diameter_m[0] + (sc.diameter_m[1] - sc.diameter_m[0]) * g.uniform();
                let mut heading = g.uniform() * std::f64::consts::TAU;
                let steps = 8;
                let mut pts = vec![vec![n, e]];
                for _ in 0..steps {
                    heading += g.gauss(0.5);
                    n += length / steps as f64 * heading.cos();
                    e += length / steps as f64 * heading.sin();
                    pts.push(vec![n, e]);
                }
                let seed = bark_seed(spec.seed, strands.len() as u64);
                strands.push(strand(sc.kind, pts, dia, 0.0, sc.color_rgb, seed));
            }
        }
        let cracks = spec
            .cracks
            .iter()
            .map(|c| {
                let hw = 0.5 * c.width_m;
                let mut bbox = [f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY];
                for p in &c.points_m {
                    bbox = [
                        bbox[0].min(p[0] - hw),
                        bbox[1].min(p[1] - hw),
                        bbox[2].max(p[0] + hw),
                        bbox[3].max(p[1] + hw),
                    ];
                }
                Crack { points_m: c.points_m.clone(), half_width_m: hw, bbox }
            })
            .collect();
        Scene { spec: spec.clone(), markers, strands, cracks }
    }

    /// Whether (n, e) on the floor lies in a crack.
    pub fn in_crack(&self, n: f64, e: f64) -> bool {
        self.cracks.iter().any(|c| {
            if n < c.bbox[0] || e < c.bbox[1] || n > c.bbox[2] || e > c.bbox[3] {
                return false;
            }
            c.points_m.windows(2).any(|w| seg_dist(n, e, w[0], w[1]) <= c.half_width_m)
        })
    }

    /// The floor's albedo (0..255 per channel) and class at a point, and the bump of its
    /// shading normal (d height / d n, d height / d e; zero except on rock).
    pub fn floor_look(
        &self,
        p: [f64; 3],
        base_rgb: [u8; 3],
        tile_m: f64,
        wall_dist_m: f64,
    ) -> ([f64; 3], u8, [f64; 2]) {
        let s = &self.spec;
        if s.tank_edge_m > 0.0 && wall_dist_m < s.tank_edge_m {
            return (rgb_f(s.edge_rgb), class::TANK_EDGE, [0.0; 2]);
        }
        let (mut rgb, bump) = self.material(s.floor_material, p[0], p[1], base_rgb, tile_m);
        if self.in_crack(p[0], p[1]) {
            rgb = rgb.map(|x| 0.25 * x);
            return (rgb, class::CRACK, [0.0; 2]);
        }
        (rgb, class::BACKGROUND, bump)
    }

    /// A wall's albedo and class at a point `along_m` along it and `p` NED, `height_m` above
    /// the floor there.
    pub fn wall_look(&self, along_m: f64, p: [f64; 3], height_m: f64, base_rgb: [u8; 3]) -> ([f64; 3], u8) {
        let s = &self.spec;
        if s.tank_edge_m > 0.0 && (height_m < s.tank_edge_m || p[2] < s.tank_edge_m) {
            return (rgb_f(s.edge_rgb), class::TANK_EDGE);
        }
        let (rgb, _) = self.material(s.wall_material, along_m, p[2], base_rgb, 0.0);
        (rgb, class::WALL)
    }

    /// The ceiling's albedo at (n, e).
    pub fn ceiling_look(&self, n: f64, e: f64) -> [f64; 3] {
        self.material(Material::Rock, n, e, self.spec.ceiling_rgb, 0.0).0
    }

    /// A material's albedo at surface coordinates (x, y), m, and its height-field slope.
    fn material(&self, m: Material, x: f64, y: f64, base: [u8; 3], tile_m: f64) -> ([f64; 3], [f64; 2]) {
        let s = &self.spec;
        let (sc, k, seed) = (s.texture_m, s.texture_contrast, s.seed);
        let b = rgb_f(base);
        let (fx, fy) = (x / sc, y / sc);
        match m {
            Material::Plain => {
                let mut c = b;
                if tile_m > 0.0 {
                    c = rgb_f(tiles_grout(x, y, base, tile_m));
                }
                (c, [0.0; 2])
            }
            Material::Sand => {
                let grain = fbm(seed, 4.0 * fx, 4.0 * fy, 2);
                let ripple = (std::f64::consts::TAU * (0.8 * fx + 0.3 * fy) + 3.0 * fbm(seed ^ 1, fx, fy, 2)).sin();
                let f = 1.0 + k * (0.6 * (grain - 0.5) + 0.25 * ripple);
                (b.map(|c| (c * f).clamp(0.0, 255.0)), [0.0; 2])
            }
            Material::Silt => {
                let f = 1.0 + k * (fbm(seed, 0.5 * fx, 0.5 * fy, 3) - 0.5) * 1.2;
                (b.map(|c| (c * f).clamp(0.0, 255.0)), [0.0; 2])
            }
            Material::Rock => {
                let h = |u: f64, v: f64| fbm(seed, u, v, 4);
                let v = h(fx, fy);
                let eps = 0.05;
                let slope =
                    [(h(fx + eps, fy) - v) / (eps * sc) * 0.5 * sc, (h(fx, fy + eps) - v) / (eps * sc) * 0.5 * sc];
                let f = 1.0 + k * 1.6 * (v - 0.5);
                (b.map(|c| (c * f).clamp(0.0, 255.0)), slope)
            }
            Material::Tiles => {
                let t = if tile_m > 0.0 { tile_m } else { 0.25 };
                let g = tiles_grout(x, y, base, t);
                if g != base {
                    return (rgb_f(g), [0.0; 2]);
                }
                let cell = hash2(seed, floor_fast(x / t) as i64, floor_fast(y / t) as i64);
                let f = 1.0 + k * 0.3 * (cell - 0.5) + k * 0.1 * (fbm(seed, 3.0 * fx, 3.0 * fy, 1) - 0.5);
                (b.map(|c| (c * f).clamp(0.0, 255.0)), [0.0; 2])
            }
        }
    }
}

fn rgb_f(c: [u8; 3]) -> [f64; 3] {
    [c[0] as f64, c[1] as f64, c[2] as f64]
}

/// The tile grid of the plain floor (dark grout lines 6 mm wide).
pub(crate) fn tiles_grout(n: f64, e: f64, base: [u8; 3], tile_m: f64) -> [u8; 3] {
    let (qx, qy) = (n / tile_m, e / tile_m);
    let (fx, fy) = (qx - floor_fast(qx), qy - floor_fast(qy));
    let grout = 0.006 / tile_m;
    if fx < grout || fy < grout {
        [base[0] / 2 + 20, base[1] / 2 + 20, base[2] / 2 + 20]
    } else {
        base
    }
}

/// Horizontal distance from (n, e) to the segment a-b.
fn seg_dist(n: f64, e: f64, a: [f64; 2], b: [f64; 2]) -> f64 {
    let (dn, de) = (b[0] - a[0], b[1] - a[1]);
    let l2 = dn * dn + de * de;
    let t = if l2 > 0.0 { (((n - a[0]) * dn + (e - a[1]) * de) / l2).clamp(0.0, 1.0) } else { 0.0 };
    (n - a[0] - t * dn).hypot(e - a[1] - t * de)
}

/// A deterministic value in [0, 1) for an integer lattice point.
fn hash2(seed: u64, i: i64, j: i64) -> f64 {
    let mut x = seed ^ (i as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ (j as u64).wrapping_mul(0xc2b2_ae3d_27d4_eb4f);
    x ^= x >> 33;
    x = x.wrapping_mul(0xff51_afd7_ed55_8ccd);
    x ^= x >> 33;
    x = x.wrapping_mul(0xc4ce_b9fe_1a85_ec53);
    x ^= x >> 33;
    (x >> 11) as f64 / (1u64 << 53) as f64
}

/// `x.floor()`, without the library call that a target without SSE4.1 makes of it (the
/// textures take several floors a pixel); the same value for every finite `x`.
#[inline]
pub(crate) fn floor_fast(x: f64) -> f64 {
    if x.abs() < 4.0e15 {
        let t = x as i64 as f64;
        if t > x {
            t - 1.0
        } else {
            // -0.0 floors to itself
            t.copysign(x)
        }
    } else {
        x.floor()
    }
}

/// Value noise in [0, 1] (smoothstep between lattice values).
fn value_noise(seed: u64, x: f64, y: f64) -> f64 {
    let (i, j) = (floor_fast(x), floor_fast(y));
    let (fx, fy) = (x - i, y - j);
    let (i, j) = (i as i64, j as i64);
    let s = |t: f64| t * t * (3.0 - 2.0 * t);
    let (sx, sy) = (s(fx), s(fy));
    let a = hash2(seed, i, j) * (1.0 - sx) + hash2(seed, i + 1, j) * sx;
    let b = hash2(seed, i, j + 1) * (1.0 - sx) + hash2(seed, i + 1, j + 1) * sx;
    a * (1.0 - sy) + b * sy
}

/// Fractal value noise in [0, 1]: `octaves` octaves, each twice the frequency, half the amplitude.
pub fn fbm(seed: u64, x: f64, y: f64, octaves: u32) -> f64 {
    let (mut sum, mut amp, mut norm, mut f) = (0.0, 1.0, 0.0, 1.0);
    for o in 0..octaves {
        sum += amp * value_noise(seed.wrapping_add(o as u64 * 0x51ed), x * f, y * f);
        norm += amp;
        amp *= 0.5;
        f *= 2.03;
    }
    sum / norm
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn floor_fast_is_floor() {
        for x in [0.0, -0.0, 0.5, -0.5, 1.0, -1.0, 2.999_999, -2.000_001, 1e15 + 0.5, -1e15 - 0.5, 5e15, -7e20, 1e-300]
        {
            assert_eq!(floor_fast(x).to_bits(), x.floor().to_bits(), "{x}");
        }
        let mut g = cavepi_core::rng::Rng::new(3, 0);
        for _ in 0..10_000 {
            let x = (g.uniform() - 0.5) * 1e4;
            assert_eq!(floor_fast(x), x.floor(), "{x}");
        }
    }

    #[test]
    fn noise_is_deterministic_and_bounded() {
        for k in 0..200 {
            let (x, y) = (k as f64 * 0.37 - 20.0, k as f64 * -0.11 + 3.0);
            let v = fbm(7, x, y, 4);
            assert!((0.0..=1.0).contains(&v));
            assert_eq!(v.to_bits(), fbm(7, x, y, 4).to_bits());
        }
        assert_ne!(fbm(1, 0.5, 0.5, 3), fbm(2, 0.5, 0.5, 3));
    }

    #[test]
    fn marker_shapes() {
        let m = Marker {
            class_id: class::ARROW,
            centre_ned_m: [0.0; 3],
            dir_ne: [1.0, 0.0],
            size_m: 0.1,
            color_rgb: [0; 3],
        };
        assert!(m.contains(0.05, 0.0) && m.contains(-0.03, 0.03) && !m.contains(0.07, 0.0) && !m.contains(0.05, 0.01));
        let c = Marker { class_id: class::COOKIE, ..m };
        assert!(c.contains(0.0, 0.049) && !c.contains(0.036, 0.036));
    }
}
