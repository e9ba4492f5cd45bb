//! The planner: one [`LineObservation`] in, one [`Guidance`] out (facts section 5).
//!
//! Image convention (see `cavepi_core::frames`): pixels u right, v down, centre
//! `(cx, cy) = (width / 2, height / 2)`. For the down camera +u is the robot's forward
//! direction and +v is starboard, so
//!
//! ```text
//!   psi_deg = atan2(-(v - cy), u - cx)      (degrees, in [-180, 180])
//! ```
//!
//! is positive when the target lies to port. The autopilot's `r = -PID(psi)` then yaws to
//! port (ArduSub `r > 0` yaws to starboard), towards the target.
//!
//! Two variants ([`PlannerKind`]):
//!
//! * [`PlannerKind::Paper`] (default), Algorithm 1: the waypoint is the centroid of the
//!   contour farthest from the image centre; psi points at it from the centre. The contours
//!   are those of the segmentation map itself ([`LineObservation::regions`], area
//!   centroids), not of its Canny edges: an edge contour of a rope is a one-pixel curve
//!   traced out and back, whose area centroid is undefined or dominated by tiny loops. Nothing seen:
//!   `line_seen = false`, direction [`TrackingSignal::Lost`], no waypoint, psi 0.
//!
//!   Which region is "farthest" is the paper's rule ([`RegionSelect::Farthest`], the default).
//!   [`RegionSelect::Tracked`] (ours, an option to compare) keeps to the line already
//!   followed: the region whose centroid is nearest the previous frame's waypoint, and the
//!   farthest only when the previous frame saw nothing. A root or a painted edge that enters
//!   a corner of the view is then not taken for the line ahead, which the farthest rule does
//!   as soon as it is labelled line (docs/architecture.md; measured in docs/benchmarks.md).
//! * [`PlannerKind::Deployed`], the authors' code: works on the fitted segments. One
//!   segment: psi is the segment's own direction `atan2(-(y2 - y1), x2 - x1)` and the waypoint
//!   its midpoint. Several: the waypoint is the midpoint of the last segment in the
//!   right-to-left contour order and psi points at it from the centre. Nothing seen: lost,
//!   but the previous waypoint and psi are reused.
//!
//! Both label a seen frame [`TrackingSignal::Turn`] when `turn_min_deg < |psi| <
//! turn_max_deg` (exclusive bounds, as the deployed code), else [`TrackingSignal::Straight`].
//!
//! Known limitations (intentional): the paper's 360 deg search, light flashing and
//! exit-seeking along arrow markers are recovery *behaviours* and live in the autopilot (the
//! search and the lights) or are not modelled yet (arrows); the deployed variant treats
//! contours without a fitted segment (fewer than 5 points) as nothing seen, as its code does.

use cavepi_core::messages::{Guidance, LineObservation, TrackingSignal};
use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

/// Which planner to run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PlannerKind {
    /// Algorithm 1 of the paper: farthest contour centroid (the default).
    #[default]
    Paper,
    /// The authors' deployed code: fitted segments, previous waypoint reused when lost.
    Deployed,
}

impl PlannerKind {
    /// Every kind, in the order the CLI lists them.
    pub const ALL: [PlannerKind; 2] = [PlannerKind::Paper, PlannerKind::Deployed];

    /// The name used in configs and on the command line.
    pub fn as_str(self) -> &'static str {
        match self {
            PlannerKind::Paper => "paper",
            PlannerKind::Deployed => "deployed",
        }
    }
}

impl fmt::Display for PlannerKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A planner name that is not one of [`PlannerKind::ALL`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ParsePlannerKindError {
    /// What was given.
    pub given: String,
}

impl fmt::Display for ParsePlannerKindError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let names: Vec<&str> = PlannerKind::ALL.iter().map(|k| k.as_str()).collect();
        write!(f, "unknown planner kind '{}': expected one of {}", self.given, names.join(", "))
    }
}

impl std::error::Error for ParsePlannerKindError {}

impl FromStr for PlannerKind {
    type Err = ParsePlannerKindError;

    /// Case-insensitive, surrounding whitespace ignored.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let t = s.trim();
        PlannerKind::ALL
            .into_iter()
            .find(|k| k.as_str().eq_ignore_ascii_case(t))
            .ok_or_else(|| ParsePlannerKindError { given: s.to_string() })
    }
}

/// How the paper's planner picks one region among several (the deployed planner ignores it).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RegionSelect {
    /// Algorithm 1: the region whose centroid is farthest from the image centre (default).
    #[default]
    Farthest,
    /// The region whose centroid is nearest the previous frame's waypoint; the farthest when
    /// the previous frame saw nothing.
    Tracked,
}

/// Planner settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PlannerConfig {
    /// Which variant. Default [`PlannerKind::Paper`].
    pub kind: PlannerKind,
    /// `|psi|` above this (exclusive) is a turn, deg. Default 25.
    pub turn_min_deg: f64,
    /// `|psi|` below this (exclusive) is a turn, deg. Default 155.
    pub turn_max_deg: f64,
    /// How the paper's planner picks its region. Default [`RegionSelect::Farthest`], the
    /// paper's.
    pub select: RegionSelect,
}

impl Default for PlannerConfig {
    fn default() -> Self {
        Self { kind: PlannerKind::Paper, turn_min_deg: 25.0, turn_max_deg: 155.0, select: RegionSelect::Farthest }
    }
}

impl PlannerConfig {
    /// Checks the turn band: `Err((field, why))` unless `0 <= turn_min_deg <= turn_max_deg <= 180`.
    pub fn check(&self) -> Result<(), (String, String)> {
        let bad = |field: &str, why: &str| Err((field.to_string(), why.to_string()));
        if !(0.0..=180.0).contains(&self.turn_min_deg) {
            return bad("turn_min_deg", "must be in [0, 180] deg");
        }
        if !(0.0..=180.0).contains(&self.turn_max_deg) {
            return bad("turn_max_deg", "must be in [0, 180] deg");
        }
        if self.turn_min_deg > self.turn_max_deg {
            return bad("turn_min_deg", "must not be above turn_max_deg");
        }
        Ok(())
    }

    /// The defaults with the given variant.
    pub fn with_kind(kind: PlannerKind) -> Self {
        Self { kind, ..Self::default() }
    }

    /// The planner's name for reports: the kind, and the region rule where it is not the
    /// paper's (`paper`, `deployed`, `paper, tracked region`).
    pub fn label(&self) -> String {
        match (self.kind, self.select) {
            (PlannerKind::Paper, RegionSelect::Tracked) => "paper, tracked region".to_string(),
            (k, _) => k.as_str().to_string(),
        }
    }

    /// Straight or turn for a heading error, deg.
    pub fn classify(&self, psi_deg: f64) -> TrackingSignal {
        let a = psi_deg.abs();
        if self.turn_min_deg < a && a < self.turn_max_deg {
            TrackingSignal::Turn
        } else {
            TrackingSignal::Straight
        }
    }
}

/// The planner's state: the last waypoint (the deployed variant reuses it when nothing is
/// seen; the paper's, with [`RegionSelect::Tracked`], picks the region nearest it).
#[derive(Debug, Clone, PartialEq)]
pub struct Planner {
    cfg: PlannerConfig,
    prev_waypoint_px: Option<[f64; 2]>,
    prev_psi_deg: f64,
}

/// `psi_deg = atan2(-(v - cy), u - cx)` in degrees: positive when the target lies to port.
pub fn psi_from_centre_deg(u_px: f64, v_px: f64, width_px: u32, height_px: u32) -> f64 {
    let (cx, cy) = image_centre(width_px, height_px);
    (-(v_px - cy)).atan2(u_px - cx).to_degrees()
}

fn image_centre(width_px: u32, height_px: u32) -> (f64, f64) {
    (0.5 * width_px as f64, 0.5 * height_px as f64)
}

impl Planner {
    /// A planner with nothing seen yet.
    pub fn new(cfg: PlannerConfig) -> Self {
        Self { cfg, prev_waypoint_px: None, prev_psi_deg: 0.0 }
    }

    /// The configuration.
    pub fn config(&self) -> &PlannerConfig {
        &self.cfg
    }

    /// One observation to one guidance (`t_s` copied from the observation).
    pub fn step(&mut self, obs: &LineObservation) -> Guidance {
        match self.cfg.kind {
            PlannerKind::Paper => self.step_paper(obs),
            PlannerKind::Deployed => self.step_deployed(obs),
        }
    }

    /// A frame with the line: remembered (the deployed variant reuses it when nothing is seen).
    fn seen(&mut self, t_s: f64, waypoint: [f64; 2], psi_deg: f64) -> Guidance {
        self.prev_waypoint_px = Some(waypoint);
        self.prev_psi_deg = psi_deg;
        Guidance { t_s, line_seen: true, direction: self.cfg.classify(psi_deg), waypoint_px: Some(waypoint), psi_deg }
    }

    fn step_paper(&mut self, obs: &LineObservation) -> Guidance {
        let (cx, cy) = image_centre(obs.width_px, obs.height_px);
        // The farthest centroid from the centre, or (tracked, after a seen frame) the nearest
        // to the previous waypoint; the first one wins a tie (stable in the contour order).
        let (ru, rv, nearest) = match (self.cfg.select, self.prev_waypoint_px) {
            (RegionSelect::Tracked, Some([u, v])) => (u, v, true),
            _ => (cx, cy, false),
        };
        let mut best: Option<([f64; 2], f64)> = None;
        for c in &obs.regions {
            let [u, v] = c.centroid_px;
            if !(u.is_finite() && v.is_finite()) {
                continue;
            }
            let d2 = (u - ru).powi(2) + (v - rv).powi(2);
            if best.is_none_or(|(_, b)| if nearest { d2 < b } else { d2 > b }) {
                best = Some((c.centroid_px, d2));
            }
        }
        match best {
            Some((wp, _)) => {
                let psi = psi_from_centre_deg(wp[0], wp[1], obs.width_px, obs.height_px);
                self.seen(obs.t_s, wp, psi)
            }
            None => {
                // Nothing to keep to: the next seen frame starts from the farthest again.
                self.prev_waypoint_px = None;
                Guidance {
                    t_s: obs.t_s,
                    line_seen: false,
                    direction: TrackingSignal::Lost,
                    waypoint_px: None,
                    psi_deg: 0.0,
                }
            }
        }
    }

    fn step_deployed(&mut self, obs: &LineObservation) -> Guidance {
        let segments: Vec<_> = obs.contours.iter().filter_map(|c| c.segment).collect();
        let found = match segments.as_slice() {
            [] => None,
            [s] => Some((s.midpoint(), (-(s.y2 - s.y1)).atan2(s.x2 - s.x1).to_degrees())),
            [.., last] => {
                let wp = last.midpoint();
                Some((wp, psi_from_centre_deg(wp[0], wp[1], obs.width_px, obs.height_px)))
            }
        };
        match found {
            Some((wp, psi)) => self.seen(obs.t_s, wp, psi),
            None => Guidance {
                t_s: obs.t_s,
                line_seen: false,
                direction: TrackingSignal::Lost,
                waypoint_px: self.prev_waypoint_px,
                psi_deg: self.prev_psi_deg,
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use cavepi_core::messages::{ContourSummary, Segment};

    const W: u32 = 640;
    const H: u32 = 480;

    fn contour(u: f64, v: f64, segment: Option<Segment>) -> ContourSummary {
        ContourSummary { centroid_px: [u, v], bbox_px: [u as i32 - 5, v as i32 - 5, 10, 10], n_points: 8, segment }
    }

    fn obs(contours: Vec<ContourSummary>) -> LineObservation {
        LineObservation {
            t_capture_s: 1.0,
            t_s: 1.2,
            width_px: W,
            height_px: H,
            regions: contours.clone(),
            contours,
            mask_samples_px: Vec::new(),
        }
    }

    fn seg(x1: f64, y1: f64, x2: f64, y2: f64) -> Segment {
        Segment { x1, y1, x2, y2 }
    }

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-9
    }

    #[test]
    fn contour_to_port_gives_positive_psi_and_a_turn_at_90_deg() {
        // Port is image -v (up in the image): straight "above" the centre.
        let mut p = Planner::new(PlannerConfig::default());
        let g = p.step(&obs(vec![contour(320.0, 40.0, None)]));
        assert!(g.line_seen);
        assert!(close(g.psi_deg, 90.0), "{}", g.psi_deg);
        assert_eq!(g.direction, TrackingSignal::Turn);
        assert_eq!(g.waypoint_px, Some([320.0, 40.0]));
        assert_eq!(g.t_s, 1.2);
        // Starboard is negative.
        let g = p.step(&obs(vec![contour(400.0, 400.0, None)]));
        assert!(g.psi_deg < 0.0);
        // Ahead is zero and straight.
        let g = p.step(&obs(vec![contour(600.0, 240.0, None)]));
        assert!(close(g.psi_deg, 0.0));
        assert_eq!(g.direction, TrackingSignal::Straight);
    }

    #[test]
    fn paper_picks_the_farthest_centroid_among_three() {
        let mut p = Planner::new(PlannerConfig::default());
        let g = p.step(&obs(vec![
            contour(350.0, 250.0, None),
            contour(100.0, 100.0, None), // farthest: (-220, -140)
            contour(500.0, 300.0, None),
        ]));
        assert_eq!(g.waypoint_px, Some([100.0, 100.0]));
        let expected = (140.0f64).atan2(-220.0).to_degrees();
        assert!(close(g.psi_deg, expected));
        assert!(g.psi_deg > 90.0 && g.psi_deg < 180.0);
    }

    #[test]
    fn tracked_keeps_to_the_region_nearest_the_last_waypoint() {
        let tracked = PlannerConfig { select: RegionSelect::Tracked, ..PlannerConfig::default() };
        let mut p = Planner::new(tracked);
        let mut paper = Planner::new(PlannerConfig::default());
        // First frame: only the line ahead, a little to port.
        let line = || contour(560.0, 220.0, None);
        for q in [&mut p, &mut paper] {
            assert_eq!(q.step(&obs(vec![line()])).waypoint_px, Some([560.0, 220.0]));
        }
        // A root enters the view's corner, farther from the centre than the line's centroid.
        let root = || contour(620.0, 460.0, None);
        let moved = || contour(565.0, 225.0, None);
        let g = p.step(&obs(vec![root(), moved()]));
        assert_eq!(g.waypoint_px, Some([565.0, 225.0]));
        assert_eq!(g.direction, TrackingSignal::Straight);
        // The paper's rule turns to the root.
        let g = paper.step(&obs(vec![root(), moved()]));
        assert_eq!(g.waypoint_px, Some([620.0, 460.0]));
        assert_eq!(g.direction, TrackingSignal::Turn);
        // Nothing seen, then the root alone and then both: the tracked planner starts from the
        // farthest again and keeps to it.
        assert!(!p.step(&obs(vec![])).line_seen);
        assert_eq!(p.step(&obs(vec![moved(), root()])).waypoint_px, Some([620.0, 460.0]));
        assert_eq!(p.step(&obs(vec![moved(), contour(615.0, 455.0, None)])).waypoint_px, Some([615.0, 455.0]));
    }

    #[test]
    fn paper_lost_has_no_waypoint() {
        let mut p = Planner::new(PlannerConfig::default());
        p.step(&obs(vec![contour(320.0, 40.0, None)]));
        let g = p.step(&obs(vec![]));
        assert!(!g.line_seen);
        assert_eq!(g.direction, TrackingSignal::Lost);
        assert_eq!(g.waypoint_px, None);
    }

    #[test]
    fn deployed_single_segment_uses_its_direction() {
        let mut p = Planner::new(PlannerConfig::with_kind(PlannerKind::Deployed));
        // Rising towards the top of the image (port) at 45 deg, far from the centre.
        let s = seg(500.0, 400.0, 600.0, 300.0);
        let g = p.step(&obs(vec![contour(550.0, 350.0, Some(s))]));
        assert!(close(g.psi_deg, 45.0), "{}", g.psi_deg);
        assert_eq!(g.waypoint_px, Some([550.0, 350.0]));
        assert_eq!(g.direction, TrackingSignal::Turn);
        // A segment along +u is straight, wherever it lies.
        let g = p.step(&obs(vec![contour(100.0, 50.0, Some(seg(50.0, 50.0, 150.0, 50.0)))]));
        assert!(close(g.psi_deg, 0.0));
        assert_eq!(g.direction, TrackingSignal::Straight);
    }

    #[test]
    fn deployed_several_segments_aim_at_the_last_midpoint() {
        let mut p = Planner::new(PlannerConfig::with_kind(PlannerKind::Deployed));
        let a = seg(500.0, 200.0, 600.0, 220.0);
        let b = seg(100.0, 100.0, 200.0, 140.0); // last in right-to-left order
        let g = p.step(&obs(vec![
            contour(550.0, 210.0, Some(a)),
            contour(300.0, 300.0, None), // no fitted segment: skipped
            contour(150.0, 120.0, Some(b)),
        ]));
        assert_eq!(g.waypoint_px, Some([150.0, 120.0]));
        assert!(close(g.psi_deg, psi_from_centre_deg(150.0, 120.0, W, H)));
        assert!(close(g.psi_deg, (120.0f64).atan2(-170.0).to_degrees()));
    }

    #[test]
    fn deployed_reuses_the_previous_waypoint_when_nothing_is_seen() {
        let mut p = Planner::new(PlannerConfig::with_kind(PlannerKind::Deployed));
        // Nothing ever seen: no waypoint.
        let g0 = p.step(&obs(vec![]));
        assert_eq!((g0.line_seen, g0.waypoint_px), (false, None));
        let s = seg(500.0, 400.0, 600.0, 300.0);
        let seen = p.step(&obs(vec![contour(550.0, 350.0, Some(s))]));
        // A contour without a segment counts as nothing seen in the deployed code.
        for o in [obs(vec![]), obs(vec![contour(10.0, 10.0, None)])] {
            let g = p.step(&o);
            assert!(!g.line_seen);
            assert_eq!(g.direction, TrackingSignal::Lost);
            assert_eq!(g.waypoint_px, seen.waypoint_px);
            assert_eq!(g.psi_deg, seen.psi_deg);
        }
    }

    #[test]
    fn turn_and_straight_boundaries_are_exclusive() {
        let c = PlannerConfig::default();
        for (psi, want) in [
            (25.0, TrackingSignal::Straight),
            (25.01, TrackingSignal::Turn),
            (-25.0, TrackingSignal::Straight),
            (-25.01, TrackingSignal::Turn),
            (154.99, TrackingSignal::Turn),
            (155.0, TrackingSignal::Straight),
            (-155.0, TrackingSignal::Straight),
            (180.0, TrackingSignal::Straight),
            (0.0, TrackingSignal::Straight),
        ] {
            assert_eq!(c.classify(psi), want, "psi {psi}");
        }
        // The same through the planner, either side of 25 and 155 deg.
        let mut p = Planner::new(c);
        for (deg, want) in [
            (20.0f64, TrackingSignal::Straight),
            (30.0, TrackingSignal::Turn),
            (150.0, TrackingSignal::Turn),
            (-160.0, TrackingSignal::Straight),
        ] {
            let a = deg.to_radians();
            let g = p.step(&obs(vec![contour(320.0 + 200.0 * a.cos(), 240.0 - 200.0 * a.sin(), None)]));
            assert!((g.psi_deg - deg).abs() < 1e-9, "{} vs {deg}", g.psi_deg);
            assert_eq!(g.direction, want, "psi {deg}");
        }
    }

    #[test]
    fn kind_parses_and_serialises_lowercase() {
        assert_eq!("paper".parse::<PlannerKind>(), Ok(PlannerKind::Paper));
        assert_eq!(" Deployed ".parse::<PlannerKind>(), Ok(PlannerKind::Deployed));
        let e = "papr".parse::<PlannerKind>().unwrap_err().to_string();
        assert!(e.contains("papr") && e.contains("paper") && e.contains("deployed"), "{e}");
        assert_eq!(serde_json::to_string(&PlannerKind::Deployed).unwrap(), "\"deployed\"");
        for k in PlannerKind::ALL {
            assert_eq!(k.to_string().parse::<PlannerKind>(), Ok(k));
        }
    }

    #[test]
    fn config_defaults_and_rejects_unknown_fields() {
        let c: PlannerConfig = serde_json::from_str("{}").unwrap();
        assert_eq!(c, PlannerConfig::default());
        assert_eq!((c.kind, c.turn_min_deg, c.turn_max_deg), (PlannerKind::Paper, 25.0, 155.0));
        assert_eq!(c.check(), Ok(()));
        let field = |c: PlannerConfig| c.check().unwrap_err().0;
        assert_eq!(field(PlannerConfig { turn_min_deg: -1.0, ..c }), "turn_min_deg");
        assert_eq!(field(PlannerConfig { turn_max_deg: f64::NAN, ..c }), "turn_max_deg");
        assert_eq!(field(PlannerConfig { turn_min_deg: 170.0, ..c }), "turn_min_deg");
        let c: PlannerConfig = serde_json::from_str(r#"{"kind": "deployed"}"#).unwrap();
        assert_eq!(c.kind, PlannerKind::Deployed);
        assert!(serde_json::from_str::<PlannerConfig>(r#"{"turn_min": 3}"#).is_err());
        assert_eq!(c.select, RegionSelect::Farthest);
        let c: PlannerConfig = serde_json::from_str(r#"{"select": "tracked"}"#).unwrap();
        assert_eq!(c.select, RegionSelect::Tracked);
        assert!(serde_json::from_str::<PlannerConfig>(r#"{"select": "nearest"}"#).is_err());
        assert_eq!(c.label(), "paper, tracked region");
        assert_eq!(PlannerConfig::default().label(), "paper");
        let d = PlannerConfig { select: RegionSelect::Tracked, ..PlannerConfig::with_kind(PlannerKind::Deployed) };
        assert_eq!(d.label(), "deployed");
    }
}
