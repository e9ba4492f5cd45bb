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

mod geometry;
mod spec;

pub use geometry::{Caveline, Floor, WallPlane, Walls, DRAPE_STEP_M};
pub use spec::{
    builtin_toml, Axis, BuriedSpec, CavelineSpec, FloorSpec, MissionSpec, VehicleStartSpec, WallSpec, WaterSpec,
    WorldError, WorldSpec, BUILTIN_WORLDS, BURY_RAMP_M, DEFAULT_WORLD,
};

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
    fn optics_override() {
        let w = World::load("cave-grotto").unwrap();
        assert!(w.optics.is_some());
        assert!(w.clone().with_optics("simple").unwrap().optics.is_none());
        let t = World::load(DEFAULT_WORLD).unwrap().with_optics("coastal").unwrap();
        assert_eq!(t.optics.unwrap().water, "coastal");
        let e = w.with_optics("murky").unwrap_err().to_string();
        assert!(e.contains("murky") && e.contains("silty-cave"), "{e}");
    }
}
