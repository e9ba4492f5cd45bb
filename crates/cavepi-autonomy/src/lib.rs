//! The CavePI autonomy in one place: perception, planner, autopilot and ground follower as
//! plain values stepped with the time passed in.
//!
//! ```text
//!   down-camera frame --Perception::observe(image, segmenter, t_capture, t_deliver)--> LineObservation
//!        (classical detector or an external Segmenter, region filter, forward ROI, contours)
//!
//!   every control tick:
//!   Autonomy::step(t, [Observed], Option<SensorFrame>, DiverCommand) -> Decision
//!        each delivered observation -> Planner (Algorithm 1 or deployed) -> Guidance
//!                                     (+ GroundFollower::observe when controller = "ours")
//!        SensorFrame + the tick's last Guidance + diver -> Autopilot -> ActuatorCommand
//!                                     (+ follower::steer when controller = "ours")
//! ```
//!
//! Nothing here reads a clock, opens a socket or spawns a thread: the hosts do. The twin's
//! lockstep runner (`cavepi_sim::runner`), `cavepi run` on a vehicle or `cavepi sitl`, and the
//! ROS 2 nodes all build one [`Autonomy`] and one [`Perception`] from an [`AutonomyConfig`]
//! and call them; what differs between hosts is only where frames, sensor readings and time
//! come from and where commands go.
//!
//! [`Preset`] names two configurations: `paper`, the paper's algorithm and gains (the
//! defaults of every part), and `cavepi`, our best measured combination.

mod perception;
pub mod safety;
mod step;
pub mod survey;

pub use perception::{Perception, PerceptionConfig, PerceptionError, Segmentation};
pub use safety::{Event, EventKind, SafetyConfig};
pub use step::{Autonomy, AutonomyError, Decision, GuidanceStep, Observed};
pub use survey::{Survey, SurveyConfig};

use cavepi_core::messages::{DiverCommand, LineObservation, RgbImage, SensorFrame};

/// One control tick as an observer sees it: everything [`Autonomy::step`] was given, and what
/// it decided.
#[derive(Debug, Clone, Copy)]
pub struct Tick<'a> {
    /// The tick's time, s.
    pub t_s: f64,
    /// The observations delivered in this tick.
    pub delivered: &'a [Observed],
    /// The sensor frame, if the host had one.
    pub sensors: Option<&'a SensorFrame>,
    /// The diver's command.
    pub diver: DiverCommand,
    /// What the autonomy decided.
    pub decision: &'a Decision,
}

/// What a host shows an observer (a dive record, a live view) as it runs the autonomy: each
/// processed frame and each control tick. An observer only looks; a host's run is the same
/// with or without one.
pub trait StepObserver {
    /// A down-camera frame captured at `t_s` and what perception made of it.
    fn frame(&mut self, _t_s: f64, _image: &RgbImage, _obs: &LineObservation) {}
    /// A control tick.
    fn tick(&mut self, _tick: &Tick) {}
    /// A front-camera frame the host received at `t_s` (the camera the diver shows QR codes to).
    fn front_frame(&mut self, _t_s: f64, _image: &RgbImage) {}
}

/// The observer that looks at nothing.
impl StepObserver for () {}

use cavepi_control::autopilot::AutopilotConfig;
use cavepi_control::follower::FollowerConfig;
use cavepi_control::planner::{PlannerConfig, RegionSelect};
use serde::{Deserialize, Serialize};

/// Which horizontal guidance flies the Follow phase.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ControllerKind {
    /// The paper's: the planner's psi into the autopilot's PD heading loop, x = 190 / -30.
    #[default]
    Paper,
    /// `cavepi_control::follower::GroundFollower`: ground-plane pure pursuit with latency
    /// compensation, a current observer and model-based thrust allocation (docs/follower.md).
    /// Depth, arming, the state machine and the lost search stay the paper's.
    Ours,
}

impl ControllerKind {
    /// The name used in configs and on the command line.
    pub fn as_str(&self) -> &'static str {
        match self {
            ControllerKind::Paper => "paper",
            ControllerKind::Ours => "ours",
        }
    }
}

impl std::str::FromStr for ControllerKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "paper" => Ok(ControllerKind::Paper),
            "ours" => Ok(ControllerKind::Ours),
            _ => Err(format!("unknown controller `{s}`: expected `paper` or `ours`")),
        }
    }
}

/// Everything the autonomy depends on: which perception, planner, autopilot and horizontal
/// controller, with their parameters. Defaults are the paper's ([`Preset::Paper`]).
///
/// In a run configuration these are the top-level keys `perception`, `planner`, `autopilot`,
/// `controller`, `follower` and `safety` (`cavepi config` lists them; `--set planner.select=tracked`).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AutonomyConfig {
    /// Classical perception and the steps after any mask (region filter, ROI, contours).
    pub perception: PerceptionConfig,
    /// The planner (paper or deployed).
    pub planner: PlannerConfig,
    /// The autopilot.
    pub autopilot: AutopilotConfig,
    /// Horizontal guidance in the Follow phase: `paper` (default) or `ours`.
    pub controller: ControllerKind,
    /// The ground-plane follower's settings (used when `controller = "ours"`).
    pub follower: FollowerConfig,
    /// The safety layer: sensor checks and the safe stop (the same in both presets).
    pub safety: SafetyConfig,
    /// Where the dive's survey puts its stations ([`survey::Survey`]).
    pub survey: SurveyConfig,
}

/// A named autonomy configuration.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Preset {
    /// The paper's algorithm and gains: Algorithm 1 (farthest centroid), no region filter,
    /// the PD heading loop, the red-rope threshold. Every part's defaults.
    #[default]
    Paper,
    /// Our best measured combination: the ground-plane follower (`controller = "ours"`), the
    /// tracked-region rule (`planner.select = "tracked"`) with the relative region filter
    /// (`perception.contours.min_region_frac = 0.2`), and depth held from arming
    /// (`autopilot.acquire_hold_depth`); otherwise the paper's autopilot and depth loop.
    Cavepi,
}

impl Preset {
    /// Every preset.
    pub const ALL: [Preset; 2] = [Preset::Paper, Preset::Cavepi];

    /// The name on the command line.
    pub fn as_str(self) -> &'static str {
        match self {
            Preset::Paper => "paper",
            Preset::Cavepi => "cavepi",
        }
    }

    /// The keys this preset sets, as `--set` arguments relative to [`Preset::Paper`].
    pub fn overrides(self) -> &'static [&'static str] {
        match self {
            Preset::Paper => &[],
            Preset::Cavepi => &[
                "controller=\"ours\"",
                "planner.select=\"tracked\"",
                "perception.contours.min_region_frac=0.2",
                "autopilot.acquire_hold_depth=true",
            ],
        }
    }
}

impl std::str::FromStr for Preset {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Preset::ALL
            .into_iter()
            .find(|p| p.as_str() == s)
            .ok_or_else(|| format!("unknown preset `{s}`: expected `paper` or `cavepi`"))
    }
}

impl std::fmt::Display for Preset {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl AutonomyConfig {
    /// The configuration a preset names.
    pub fn preset(p: Preset) -> Self {
        let mut c = AutonomyConfig::default();
        if p == Preset::Cavepi {
            c.controller = ControllerKind::Ours;
            c.planner.select = RegionSelect::Tracked;
            c.perception.contours.min_region_frac = 0.2;
            c.autopilot.acquire_hold_depth = true;
        }
        c
    }

    /// Checks the values the parts cannot check themselves: `Err((dotted key, why))`.
    pub fn validate(&self) -> Result<(), (String, String)> {
        let bad = |key: &str, why: &str| Err((key.to_string(), why.to_string()));
        let within = |part: &str, r: Result<(), (String, String)>| r.map_err(|(f, why)| (format!("{part}.{f}"), why));
        within("perception.contours", self.perception.contours.check())?;
        within("planner", self.planner.check())?;
        within("autopilot", self.autopilot.check())?;
        within("follower", self.follower.check())?;
        if !(self.perception.forward_roi_frac > 0.0 && self.perception.forward_roi_frac <= 1.0) {
            return bad("perception.forward_roi_frac", "must be in (0, 1]");
        }
        if let Err(why) = self.perception.contrast.check() {
            return bad("perception.contrast", &why);
        }
        self.survey.check()?;
        self.safety.check()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_parse_and_differ_only_where_named() {
        assert_eq!("paper".parse::<Preset>().unwrap(), Preset::Paper);
        assert_eq!("cavepi".parse::<Preset>().unwrap(), Preset::Cavepi);
        let e = "best".parse::<Preset>().unwrap_err();
        assert!(e.contains("paper") && e.contains("cavepi"), "{e}");
        assert_eq!(AutonomyConfig::preset(Preset::Paper), AutonomyConfig::default());
        let c = AutonomyConfig::preset(Preset::Cavepi);
        assert_eq!(c.controller, ControllerKind::Ours);
        assert_eq!(c.planner.select, RegionSelect::Tracked);
        assert_eq!(c.perception.contours.min_region_frac, 0.2);
        assert!(c.autopilot.acquire_hold_depth);
        // nothing else moves: the autopilot, follower gains and detector are the paper's defaults
        let mut back = c.clone();
        back.controller = ControllerKind::Paper;
        back.planner.select = RegionSelect::default();
        back.perception.contours.min_region_frac = 0.0;
        back.autopilot.acquire_hold_depth = false;
        assert_eq!(back, AutonomyConfig::default());
        assert!(c.validate().is_ok());
    }

    #[test]
    fn overrides_name_the_same_keys_as_the_preset() {
        // the `--set` form of a preset, applied to the paper's, gives the preset
        let mut table = toml::Table::try_from(AutonomyConfig::default()).unwrap();
        for set in Preset::Cavepi.overrides() {
            let (key, raw) = set.split_once('=').unwrap();
            let v: toml::Value = toml::from_str::<toml::Table>(&format!("v = {raw}")).unwrap()["v"].clone();
            let parts: Vec<&str> = key.split('.').collect();
            let mut node = &mut table;
            for p in &parts[..parts.len() - 1] {
                node = node.get_mut(*p).unwrap().as_table_mut().unwrap();
            }
            node.insert(parts[parts.len() - 1].to_string(), v);
        }
        let c: AutonomyConfig = table.try_into().unwrap();
        assert_eq!(c, AutonomyConfig::preset(Preset::Cavepi));
    }

    #[test]
    fn bad_values_name_their_key() {
        let mut c = AutonomyConfig::default();
        c.perception.contours.min_region_frac = 1.5;
        assert_eq!(c.validate().unwrap_err().0, "perception.contours.min_region_frac");
        let mut c = AutonomyConfig::default();
        c.perception.forward_roi_frac = 0.0;
        assert_eq!(c.validate().unwrap_err().0, "perception.forward_roi_frac");
        let mut c = AutonomyConfig::default();
        c.follower.corner_speed_frac = 2.0;
        assert_eq!(c.validate().unwrap_err().0, "follower.corner_speed_frac");
        let mut c = AutonomyConfig::default();
        c.autopilot.throttle_min_z = 900;
        assert_eq!(c.validate().unwrap_err().0, "autopilot.throttle_min_z");
        let mut c = AutonomyConfig::default();
        c.planner.turn_min_deg = 170.0;
        assert_eq!(c.validate().unwrap_err().0, "planner.turn_min_deg");
        let mut c = AutonomyConfig::default();
        c.perception.contours.canny_high = 10.0;
        assert_eq!(c.validate().unwrap_err().0, "perception.contours.canny_high");
        let e = toml::from_str::<AutonomyConfig>("[planner]\nkind = \"paper\"\nselekt = \"tracked\"").unwrap_err();
        assert!(e.to_string().contains("selekt"), "{e}");
    }
}
