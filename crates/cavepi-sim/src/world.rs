//! Worlds: water, floor, walls, the caveline and the mission, loaded from TOML.
//!
//! The format is documented in `docs/worlds.md`. Loading is two passes: serde parses the
//! text (unknown keys are errors, so a typo is never silently ignored) and
//! [`WorldSpec::validate`] checks the physics (the line under the surface and above the
//! floor, the start inside the water, ...). Every error names the file and the key.
//!
//! Geometry after loading lives in [`World`]: the floor as a depth function of (n, e), the
//! walls as vertical planes, and the caveline as a polyline of capsules in NED metres.
//! Limitations (intentional, for now): walls are vertical and span the whole water column;
//! there is no ceiling; the current is uniform and constant.

use serde::{Deserialize, Serialize};
use std::path::Path;

/// A world file's contents, as written.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WorldSpec {
    /// Short name, used in output folders.
    pub name: String,
    /// One line for `cavepi worlds`.
    #[serde(default)]
    pub description: String,
    /// The water body.
    pub water: WaterSpec,
    /// The floor (defaults to flat at `water.depth_m`).
    #[serde(default)]
    pub floor: FloorSpec,
    /// Vertical walls (tank sides, rock faces).
    #[serde(default)]
    pub walls: Vec<WallSpec>,
    /// The guide line.
    pub caveline: CavelineSpec,
    /// Where the vehicle starts.
    pub vehicle: VehicleStartSpec,
    /// What the mission asks for.
    pub mission: MissionSpec,
    /// The physically based camera model (docs/rendering.md); absent = the simple shading.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub optics: Option<crate::optics::OpticsSpec>,
    /// Scene content: materials, ceiling, tank edge, markers, distractors (docs/worlds.md);
    /// absent = the plain floor, walls and line.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scene: Option<crate::scene::SceneSpec>,
}

/// `[water]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WaterSpec {
    /// Floor depth where the floor is flat, m.
    pub depth_m: f64,
    /// Uniform water current in NED, m/s.
    #[serde(default)]
    pub current_mps: [f64; 3],
    /// Colour of distant water (what a ray that hits nothing sees), RGB.
    #[serde(default = "default_water_rgb")]
    pub color_rgb: [u8; 3],
    /// Attenuation of the simple renderer's shading with range, 1/m.
    #[serde(default = "default_attenuation")]
    pub attenuation_per_m: f64,
}

fn default_water_rgb() -> [u8; 3] {
    [20, 60, 70]
}
fn default_attenuation() -> f64 {
    0.15
}

/// `[floor]`: `kind = "flat" | "slopes" | "heightmap"`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum FloorSpec {
    /// Flat at `water.depth_m`.
    Flat {
        /// Floor colour, RGB.
        #[serde(default = "default_floor_rgb")]
        color_rgb: [u8; 3],
        /// Tile size of a grid texture, m (0 = plain).
        #[serde(default)]
        tile_m: f64,
    },
    /// A piecewise-linear depth profile along one axis (ramps up and down).
    Slopes {
        /// `"north"` or `"east"`: the axis the profile runs along.
        axis: Axis,
        /// `[[coordinate_m, depth_m], ...]`, coordinates increasing; clamped beyond the ends.
        profile_m: Vec<[f64; 2]>,
        /// Floor colour, RGB.
        #[serde(default = "default_floor_rgb")]
        color_rgb: [u8; 3],
        /// Tile size of a grid texture, m (0 = plain).
        #[serde(default)]
        tile_m: f64,
    },
    /// A regular grid of depths, bilinear between cells.
    Heightmap {
        /// North and east of grid node [0][0], m.
        origin_m: [f64; 2],
        /// Grid spacing, m.
        cell_m: f64,
        /// `depths_m[i][j]` is the depth at north = origin + i cell, east = origin + j cell.
        depths_m: Vec<Vec<f64>>,
        /// Floor colour, RGB.
        #[serde(default = "default_floor_rgb")]
        color_rgb: [u8; 3],
        /// Tile size of a grid texture, m (0 = plain).
        #[serde(default)]
        tile_m: f64,
    },
}

impl Default for FloorSpec {
    fn default() -> Self {
        FloorSpec::Flat { color_rgb: default_floor_rgb(), tile_m: 0.0 }
    }
}

fn default_floor_rgb() -> [u8; 3] {
    [150, 150, 140]
}

/// An axis of the horizontal plane.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Axis {
    /// NED x.
    North,
    /// NED y.
    East,
}

/// `[[walls]]`: `kind = "box"` (the four sides of a tank) or `kind = "segment"`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum WallSpec {
    /// The inside of an axis-aligned box: the vehicle stays within `min_m..max_m`.
    Box {
        /// South-west corner (north, east), m.
        min_m: [f64; 2],
        /// North-east corner (north, east), m.
        max_m: [f64; 2],
        /// Wall colour, RGB.
        #[serde(default = "default_wall_rgb")]
        color_rgb: [u8; 3],
    },
    /// A vertical wall between two points (north, east); solid on both sides.
    Segment {
        /// One end, m.
        from_m: [f64; 2],
        /// The other end, m.
        to_m: [f64; 2],
        /// Wall colour, RGB.
        #[serde(default = "default_wall_rgb")]
        color_rgb: [u8; 3],
    },
}

fn default_wall_rgb() -> [u8; 3] {
    [110, 130, 135]
}

/// `[caveline]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CavelineSpec {
    /// `[[n, e, d], ...]` in NED metres (the rope's centre); a point written `[n, e]` lies
    /// on the floor, and the rope is draped over the floor between two such points.
    pub points_m: Vec<Vec<f64>>,
    /// Whether the last point joins the first.
    #[serde(default)]
    pub closed: bool,
    /// Rope diameter, m.
    #[serde(default = "default_diameter")]
    pub diameter_m: f64,
    /// Rope colour, RGB.
    #[serde(default = "default_rope_rgb")]
    pub color_rgb: [u8; 3],
    /// Sag of the rope between two points, m: the middle of each span hangs this much below
    /// the straight line between its ends (a parabola), resting on the floor where it reaches it.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub sag_m: f64,
    /// Sections of the rope partly buried in the floor.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub buried: Vec<BuriedSpec>,
}

fn is_zero(x: &f64) -> bool {
    *x == 0.0
}

/// `[[caveline.buried]]`: between arc lengths `from_s_m` and `to_s_m` the rope's centre sinks
/// to `fraction` of its diameter below resting on the floor (0 = lying on it, 1 = just
/// covered), ramping over [`BURY_RAMP_M`] at both ends.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BuriedSpec {
    /// Start, horizontal arc length, m.
    pub from_s_m: f64,
    /// End, m.
    pub to_s_m: f64,
    /// How much of the diameter is under the floor (0..1).
    pub fraction: f64,
}

/// Length of the ramp into and out of a buried section, m.
pub const BURY_RAMP_M: f64 = 0.1;

fn default_diameter() -> f64 {
    0.04
}
fn default_rope_rgb() -> [u8; 3] {
    [210, 30, 30]
}

/// `[vehicle]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VehicleStartSpec {
    /// Start position of the body origin, NED m.
    pub start_m: [f64; 3],
    /// Start heading, deg (0 north, 90 east).
    #[serde(default)]
    pub start_yaw_deg: f64,
}

/// `[mission]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MissionSpec {
    /// Depth the autopilot holds, m.
    pub target_depth_m: f64,
    /// Simulated mission length, s.
    pub duration_s: f64,
    /// Laps of a closed line after which the mission ends early (0 = run the full duration).
    #[serde(default)]
    pub stop_after_laps: u32,
}

/// A world that failed to load: which file, which key, and why.
#[derive(Debug, thiserror::Error)]
pub enum WorldError {
    /// The file could not be read.
    #[error("{file}: cannot read: {source}")]
    Io {
        /// The file.
        file: String,
        /// The cause.
        source: std::io::Error,
    },
    /// The TOML did not parse or did not match the format.
    #[error("{file}: {message}")]
    Parse {
        /// The file.
        file: String,
        /// toml's message (it names the key and the line).
        message: String,
    },
    /// A value is out of its physical range.
    #[error("{file}: key `{key}`: {why}")]
    Invalid {
        /// The file.
        file: String,
        /// Dotted key path.
        key: String,
        /// What is wrong.
        why: String,
    },
    /// No built-in world of that name.
    #[error("no built-in world `{0}` (try `cavepi worlds`), and no such file")]
    Unknown(String),
}

/// The built-in worlds, embedded in the binary; each is also in `worlds/NAME.toml`.
pub const BUILTIN_WORLDS: &[(&str, &str)] = &[
    ("tank-rectangle", include_str!("../../../worlds/tank-rectangle.toml")),
    ("tank-slopes", include_str!("../../../worlds/tank-slopes.toml")),
    ("hexagon", include_str!("../../../worlds/hexagon.toml")),
    ("lawnmower", include_str!("../../../worlds/lawnmower.toml")),
    ("spiral", include_str!("../../../worlds/spiral.toml")),
    ("spring-current", include_str!("../../../worlds/spring-current.toml")),
    ("cave-grotto", include_str!("../../../worlds/cave-grotto.toml")),
];

/// The default world of `cavepi sim`.
pub const DEFAULT_WORLD: &str = "tank-rectangle";

/// The TOML text of a built-in world.
pub fn builtin_toml(name: &str) -> Option<&'static str> {
    BUILTIN_WORLDS.iter().find(|(n, _)| *n == name).map(|(_, t)| *t)
}

impl WorldSpec {
    /// Parses and validates TOML text; `file` names the source in errors.
    pub fn from_toml(text: &str, file: &str) -> Result<Self, WorldError> {
        let spec: WorldSpec =
            toml::from_str(text).map_err(|e| WorldError::Parse { file: file.to_string(), message: e.to_string() })?;
        spec.validate(file)?;
        Ok(spec)
    }

    /// A built-in world by name, or a TOML file by path.
    pub fn load(name_or_path: &str) -> Result<Self, WorldError> {
        if let Some(text) = builtin_toml(name_or_path) {
            return Self::from_toml(text, &format!("built-in world {name_or_path}"));
        }
        let path = Path::new(name_or_path);
        if !path.exists() {
            return Err(WorldError::Unknown(name_or_path.to_string()));
        }
        let text = std::fs::read_to_string(path)
            .map_err(|source| WorldError::Io { file: name_or_path.to_string(), source })?;
        Self::from_toml(&text, name_or_path)
    }

    /// Physical checks that serde cannot express.
    pub fn validate(&self, file: &str) -> Result<(), WorldError> {
        let bad =
            |key: &str, why: String| Err(WorldError::Invalid { file: file.to_string(), key: key.to_string(), why });
        let finite = |v: &[f64]| v.iter().all(|x| x.is_finite());
        if self.name.trim().is_empty() {
            return bad("name", "must not be empty".into());
        }
        if !(self.water.depth_m.is_finite() && self.water.depth_m > 0.0) {
            return bad("water.depth_m", format!("must be > 0, got {}", self.water.depth_m));
        }
        if !finite(&self.water.current_mps) || self.water.current_mps.iter().any(|c| c.abs() > 5.0) {
            return bad("water.current_mps", "must be finite and below 5 m/s per axis".into());
        }
        if !(self.water.attenuation_per_m >= 0.0 && self.water.attenuation_per_m.is_finite()) {
            return bad("water.attenuation_per_m", "must be >= 0".into());
        }
        match &self.floor {
            FloorSpec::Flat { tile_m, .. } => {
                if !(*tile_m >= 0.0) {
                    return bad("floor.tile_m", "must be >= 0".into());
                }
            }
            FloorSpec::Slopes { profile_m, tile_m, .. } => {
                if profile_m.len() < 2 {
                    return bad("floor.profile_m", "needs at least two [coordinate, depth] pairs".into());
                }
                for (i, p) in profile_m.iter().enumerate() {
                    if !finite(p) || p[1] <= 0.0 {
                        return bad(&format!("floor.profile_m[{i}]"), "depth must be > 0 and finite".into());
                    }
                    if i > 0 && p[0] <= profile_m[i - 1][0] {
                        return bad(&format!("floor.profile_m[{i}]"), "coordinates must increase".into());
                    }
                }
                if !(*tile_m >= 0.0) {
                    return bad("floor.tile_m", "must be >= 0".into());
                }
            }
            FloorSpec::Heightmap { origin_m, cell_m, depths_m, tile_m, .. } => {
                if !finite(origin_m) {
                    return bad("floor.origin_m", "must be finite".into());
                }
                if !(*cell_m > 0.0) {
                    return bad("floor.cell_m", format!("must be > 0, got {cell_m}"));
                }
                if depths_m.len() < 2 || depths_m[0].len() < 2 {
                    return bad("floor.depths_m", "needs at least a 2 x 2 grid".into());
                }
                let cols = depths_m[0].len();
                for (i, row) in depths_m.iter().enumerate() {
                    if row.len() != cols {
                        return bad(
                            &format!("floor.depths_m[{i}]"),
                            format!("has {} values, row 0 has {cols}", row.len()),
                        );
                    }
                    if !finite(row) || row.iter().any(|d| *d <= 0.0) {
                        return bad(&format!("floor.depths_m[{i}]"), "depths must be > 0 and finite".into());
                    }
                }
                if !(*tile_m >= 0.0) {
                    return bad("floor.tile_m", "must be >= 0".into());
                }
            }
        }
        for (i, w) in self.walls.iter().enumerate() {
            match w {
                WallSpec::Box { min_m, max_m, .. } => {
                    if !finite(min_m) || !finite(max_m) || min_m[0] >= max_m[0] || min_m[1] >= max_m[1] {
                        return bad(&format!("walls[{i}]"), "box needs min_m < max_m on both axes".into());
                    }
                }
                WallSpec::Segment { from_m, to_m, .. } => {
                    if !finite(from_m) || !finite(to_m) || (from_m[0] - to_m[0]).hypot(from_m[1] - to_m[1]) < 1e-6 {
                        return bad(&format!("walls[{i}]"), "segment needs two distinct finite ends".into());
                    }
                }
            }
        }
        let floor = Floor::from_spec(&self.floor, self.water.depth_m);
        let c = &self.caveline;
        if c.points_m.len() < 2 {
            return bad("caveline.points_m", "needs at least two points".into());
        }
        if !(c.diameter_m > 0.0 && c.diameter_m < 0.5) {
            return bad("caveline.diameter_m", format!("must be in (0, 0.5) m, got {}", c.diameter_m));
        }
        if !(c.sag_m >= 0.0 && c.sag_m <= 5.0) {
            return bad("caveline.sag_m", format!("must be in [0, 5] m, got {}", c.sag_m));
        }
        for (i, b) in c.buried.iter().enumerate() {
            let key = format!("caveline.buried[{i}]");
            if !(b.from_s_m >= 0.0 && b.to_s_m > b.from_s_m && b.to_s_m.is_finite()) {
                return bad(&format!("{key}.to_s_m"), "needs 0 <= from_s_m < to_s_m".into());
            }
            if !(0.0..=1.0).contains(&b.fraction) {
                return bad(&format!("{key}.fraction"), format!("must be in [0, 1], got {}", b.fraction));
            }
        }
        for (i, p) in c.points_m.iter().enumerate() {
            let key = format!("caveline.points_m[{i}]");
            if !(p.len() == 2 || p.len() == 3) || !finite(p) {
                return bad(&key, "must be [n, e] (on the floor) or [n, e, d] in metres".into());
            }
            if p.len() == 3 {
                let fd = floor.depth_m(p[0], p[1]);
                if p[2] < 0.0 {
                    return bad(&key, format!("depth {} m is above the surface", p[2]));
                }
                if p[2] > fd + 1e-6 {
                    return bad(&key, format!("depth {} m is below the floor ({fd:.3} m there)", p[2]));
                }
            }
        }
        let s = &self.vehicle.start_m;
        if !finite(s) || !self.vehicle.start_yaw_deg.is_finite() {
            return bad("vehicle.start_m", "must be finite".into());
        }
        if s[2] < 0.0 || s[2] > floor.depth_m(s[0], s[1]) - 0.1 {
            return bad("vehicle.start_m", "start must be in the water, at least 0.1 m above the floor".into());
        }
        let walls = Walls::from_specs(&self.walls);
        if walls.penetration(s[0], s[1], 0.0).is_some() {
            return bad("vehicle.start_m", "start is outside the walls".into());
        }
        let m = &self.mission;
        if !(m.duration_s > 0.0 && m.duration_s <= 36_000.0) {
            return bad("mission.duration_s", format!("must be in (0, 36000] s, got {}", m.duration_s));
        }
        if let Some(o) = &self.optics {
            if let Err((key, why)) = o.resolve() {
                return bad(&format!("optics.{key}"), why);
            }
        }
        if let Some(sc) = &self.scene {
            if let Err((key, why)) = sc.validate() {
                return bad(&format!("scene.{key}"), why);
            }
            if let Some(c) = sc.ceiling_depth_m {
                if !(c < m.target_depth_m && c < s[2]) {
                    return bad(
                        "scene.ceiling_depth_m",
                        format!("the ceiling ({c} m) must be above the start and the target depth"),
                    );
                }
            }
        }
        let fd = floor.depth_m(s[0], s[1]);
        if !(m.target_depth_m > 0.0 && m.target_depth_m < fd) {
            return bad(
                "mission.target_depth_m",
                format!("must be between the surface and the floor ({fd:.2} m at the start), got {}", m.target_depth_m),
            );
        }
        Ok(())
    }
}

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

/// A loaded world, ready for the twin.
#[derive(Debug, Clone)]
pub struct World {
    /// What was loaded.
    pub spec: WorldSpec,
    /// The floor.
    pub floor: Floor,
    /// The walls.
    pub walls: Walls,
    /// The line.
    pub caveline: Caveline,
    /// The resolved physical camera model, when the world has `[optics]`.
    pub optics: Option<crate::optics::Optics>,
    /// The resolved scene content, when the world has `[scene]`.
    pub scene: Option<crate::scene::Scene>,
}

impl World {
    /// Builds the geometry from a validated spec.
    pub fn new(spec: WorldSpec) -> Self {
        let floor = Floor::from_spec(&spec.floor, spec.water.depth_m);
        let walls = Walls::from_specs(&spec.walls);
        let caveline = Caveline::from_spec(&spec.caveline, &floor);
        // validated by WorldSpec::validate; an unvalidated spec with bad optics panics here
        let optics = spec.optics.as_ref().map(|o| o.resolve().unwrap_or_else(|(k, why)| panic!("optics.{k}: {why}")));
        let scene = spec.scene.as_ref().map(|s| crate::scene::Scene::new(s, &floor, &caveline));
        World { spec, floor, walls, caveline, optics, scene }
    }

    /// Loads a built-in world by name or a TOML file.
    pub fn load(name_or_path: &str) -> Result<Self, WorldError> {
        Ok(Self::new(WorldSpec::load(name_or_path)?))
    }

    /// This world rendered with another camera model: `simple` (the simple shading, no
    /// `[optics]`) or a water preset of [`crate::optics::PRESETS`] (the physical model with that
    /// preset, replacing the world's `[optics]`). For `--optics` on the command line.
    pub fn with_optics(self, preset: &str) -> Result<Self, WorldError> {
        let mut spec = self.spec;
        if preset == "simple" {
            spec.optics = None;
        } else if crate::optics::preset(preset).is_some() {
            spec.optics = Some(crate::optics::OpticsSpec { water: Some(preset.to_string()), ..Default::default() });
        } else {
            let names: Vec<&str> = crate::optics::PRESETS.iter().map(|p| p.name).collect();
            return Err(WorldError::Invalid {
                file: "--optics".into(),
                key: "optics".into(),
                why: format!("no preset `{preset}`: expected `simple` or one of {}", names.join(", ")),
            });
        }
        Ok(Self::new(spec))
    }

    /// The floor's colour and tile size.
    pub fn floor_look(&self) -> ([u8; 3], f64) {
        match &self.spec.floor {
            FloorSpec::Flat { color_rgb, tile_m } => (*color_rgb, *tile_m),
            FloorSpec::Slopes { color_rgb, tile_m, .. } => (*color_rgb, *tile_m),
            FloorSpec::Heightmap { color_rgb, tile_m, .. } => (*color_rgb, *tile_m),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn builtins_load() {
        for (name, _) in BUILTIN_WORLDS {
            let w = World::load(name).unwrap_or_else(|e| panic!("{name}: {e}"));
            assert_eq!(&w.spec.name, name);
            assert!(w.caveline.length_m() > 5.0);
        }
        let tank = World::load(DEFAULT_WORLD).unwrap();
        assert!((tank.caveline.length_m() - 6.0).abs() < 1e-9);
        assert!(tank.caveline.closed);
    }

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

    fn err(text: &str) -> String {
        WorldSpec::from_toml(text, "my.toml").unwrap_err().to_string()
    }

    const OK: &str = "name = \"x\"\n[water]\ndepth_m = 2.0\n[caveline]\npoints_m = [[0.0, 0.0], [1.0, 0.0]]\n[vehicle]\nstart_m = [0.0, 0.0, 0.5]\n[mission]\ntarget_depth_m = 0.5\nduration_s = 10.0\n";

    #[test]
    fn minimal_world_loads() {
        let s = WorldSpec::from_toml(OK, "my.toml").unwrap();
        assert_eq!(s.caveline.diameter_m, 0.04);
    }

    #[test]
    fn errors_name_the_key() {
        let e = err(&OK.replace("depth_m = 2.0", "depth_m = -2.0"));
        assert!(e.contains("my.toml") && e.contains("water.depth_m"), "{e}");
        let e = err(&OK.replace("[water]", "[water]\ncurent_mps = [0.0, 0.0, 0.0]"));
        assert!(e.contains("curent_mps"), "{e}");
        let e = err(&OK.replace("[[0.0, 0.0], [1.0, 0.0]]", "[[0.0, 0.0], [1.0, 0.0, 3.0]]"));
        assert!(e.contains("caveline.points_m[1]") && e.contains("below the floor"), "{e}");
        let e = err(&OK.replace("target_depth_m = 0.5", "target_depth_m = 2.5"));
        assert!(e.contains("mission.target_depth_m"), "{e}");
        let e = err(&OK.replace("[mission]", "[floor]\nkind = \"lumpy\"\n[mission]"));
        assert!(e.contains("lumpy"), "{e}");
        let e = err(&OK.replace("duration_s = 10.0", "duration_s = \"long\""));
        assert!(e.contains("duration_s"), "{e}");
    }

    #[test]
    fn optics_table_loads_and_errors_name_the_key() {
        let w = World::new(
            WorldSpec::from_toml(&format!("{OK}[optics]\nwater = \"silty-cave\"\ngain = 3.0\n"), "my.toml").unwrap(),
        );
        let o = w.optics.unwrap();
        assert_eq!((o.water.as_str(), o.gain), ("silty-cave", 3.0));
        assert!(World::new(WorldSpec::from_toml(OK, "my.toml").unwrap()).optics.is_none());
        let e = err(&format!("{OK}[optics]\nwater = \"murky\"\n"));
        assert!(e.contains("optics.water") && e.contains("clear-spring"), "{e}");
        let e = err(&format!("{OK}[optics]\nvignetting = 2.0\n"));
        assert!(e.contains("optics.vignetting"), "{e}");
        let e = err(&format!("{OK}[optics]\nbeta_d = [0.1, 0.1, 0.1]\n"));
        assert!(e.contains("beta_d"), "{e}");
        let e = err(&format!(
            "{OK}[optics]\n[[optics.lights]]\npos_body_m = [0.0, 0.0, 0.0]\ndir_body = [0.0, 0.0, 0.0]\n"
        ));
        assert!(e.contains("optics.lights[0].dir_body"), "{e}");
    }

    #[test]
    fn optics_override() {
        let w = World::load("cave-grotto").unwrap();
        assert!(w.optics.is_some());
        assert!(w.clone().with_optics("simple").unwrap().optics.is_none());
        let t = World::load(DEFAULT_WORLD).unwrap().with_optics("coastal").unwrap();
        assert_eq!(t.optics.unwrap().water, "coastal");
        let e = w.with_optics("murky").unwrap_err().to_string();
        assert!(e.contains("murky") && e.contains("silty-cave"), "{e}");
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
