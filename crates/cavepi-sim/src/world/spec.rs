//! The world file's format: the serde structs of its tables, the built-in worlds, and parsing
//! and validation with errors that name the file and the key.

use super::geometry::{Floor, Walls};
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
    ("tank-rectangle", include_str!("../../../../worlds/tank-rectangle.toml")),
    ("tank-slopes", include_str!("../../../../worlds/tank-slopes.toml")),
    ("hexagon", include_str!("../../../../worlds/hexagon.toml")),
    ("lawnmower", include_str!("../../../../worlds/lawnmower.toml")),
    ("spiral", include_str!("../../../../worlds/spiral.toml")),
    ("spring-current", include_str!("../../../../worlds/spring-current.toml")),
    ("cave-grotto", include_str!("../../../../worlds/cave-grotto.toml")),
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::world::World;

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
}
