//! The control tick: delivered observations, the latest sensor frame and the diver's command
//! in; the command for the flight controller and what was decided out.

use crate::safety::{Event, EventKind, Safety};
use crate::{AutonomyConfig, ControllerKind};
use cavepi_control::autopilot::{Autopilot, AutopilotStatus, Phase};
use cavepi_control::follower::{self, FrameUpdate, GroundFollower};
use cavepi_control::planner::Planner;
use cavepi_core::frames::{Euler, Pinhole};
use cavepi_core::messages::{ActuatorCommand, DiverCommand, Guidance, LineObservation, SensorFrame, TrackingSignal};
use serde::{Deserialize, Serialize};

/// An observation as it reaches the control tick, with what the vehicle knew at its capture.
#[derive(Debug, Clone, PartialEq)]
pub struct Observed {
    /// The perception result (`t_capture_s`: the frame's capture, `t_s`: its delivery).
    pub obs: LineObservation,
    /// The attitude at capture (the ground follower projects the mask with it; without it
    /// the follower skips the frame).
    pub attitude_at_capture: Option<Euler>,
    /// The last accepted sonar range to the floor at capture, m (the follower's camera
    /// height; without it the follower uses its configured height).
    pub bottom_range_m: Option<f64>,
}

/// What one observation made of the guidance.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GuidanceStep {
    /// The planner's output, merged with the follower's view of the frame.
    pub guidance: Guidance,
    /// What the ground follower did with the frame (`controller = "ours"`, with an attitude).
    pub follower: Option<FrameUpdate>,
}

/// What one control tick decided.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Decision {
    /// One step per delivered observation, in order; the last one's guidance reached the
    /// autopilot.
    pub guidance: Vec<GuidanceStep>,
    /// The command for the flight controller (`None` without a sensor frame: the autopilot
    /// was not stepped and the host keeps the sticks neutral).
    pub command: Option<ActuatorCommand>,
    /// The autopilot after the tick.
    pub status: AutopilotStatus,
    /// What the safety layer noticed in this tick (rejected readings, a safe stop).
    pub events: Vec<Event>,
}

/// An input the autonomy cannot use.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum AutonomyError {
    /// The ground follower projects masks with the down camera's intrinsics; a frame of
    /// another size cannot be projected.
    #[error(
        "controller \"ours\" projects the mask with the down camera's intrinsics ({cam_w}x{cam_h}, \
         sensors.down_camera), but the camera sends {w}x{h} frames: set them with --set or --config"
    )]
    FrameSize {
        /// The configured camera's size, px.
        cam_w: u32,
        /// The configured camera's size, px.
        cam_h: u32,
        /// The frame's size, px.
        w: u32,
        /// The frame's size, px.
        h: u32,
    },
}

/// The autonomy's state between ticks (see the crate docs).
#[derive(Debug, Clone)]
pub struct Autonomy {
    planner: Planner,
    autopilot: Autopilot,
    /// The ground follower, with `controller = "ours"`.
    follower: Option<GroundFollower>,
    camera: Pinhole,
    safety: Safety,
}

impl Autonomy {
    /// A disarmed autonomy for a vehicle whose down camera is `camera`.
    pub fn new(cfg: &AutonomyConfig, camera: Pinhole) -> Self {
        Self {
            planner: Planner::new(cfg.planner),
            autopilot: Autopilot::new(cfg.autopilot),
            follower: (cfg.controller == ControllerKind::Ours).then(|| GroundFollower::new(cfg.follower)),
            camera,
            safety: Safety::new(cfg.safety),
        }
    }

    /// Why the safety layer stopped the vehicle, while the stop holds (until the diver arms
    /// again).
    pub fn safe_stop(&self) -> Option<EventKind> {
        self.safety.stopped()
    }

    /// The autopilot's phase.
    pub fn phase(&self) -> Phase {
        self.autopilot.phase()
    }

    /// The autopilot's tracking signal.
    pub fn tracking(&self) -> TrackingSignal {
        self.autopilot.tracking()
    }

    /// The autopilot's snapshot.
    pub fn status(&self) -> AutopilotStatus {
        self.autopilot.status()
    }

    /// The autopilot's depth target, m.
    pub fn depth_target_m(&self) -> f64 {
        self.autopilot.depth_target_m()
    }

    /// The ground follower, when `controller = "ours"`.
    pub fn follower(&self) -> Option<&GroundFollower> {
        self.follower.as_ref()
    }

    /// Whether the ground follower flies the Follow phase (`controller = "ours"`).
    pub fn uses_follower(&self) -> bool {
        self.follower.is_some()
    }

    /// One control tick at `t_s`: the observations delivered since the last tick go through
    /// the planner (and the follower) in order, then, with a sensor frame, the autopilot
    /// steps with the last of them and the diver's command. Without a sensor frame the
    /// observations still update the planner and the follower but no command is made.
    pub fn step(
        &mut self,
        t_s: f64,
        delivered: &[Observed],
        sensors: Option<&SensorFrame>,
        diver: DiverCommand,
    ) -> Result<Decision, AutonomyError> {
        let mut steps = Vec::with_capacity(delivered.len());
        for o in delivered {
            let mut g = self.planner.step(&o.obs);
            let mut update = None;
            if let Some(f) = self.follower.as_mut() {
                let (w, h) = (o.obs.width_px, o.obs.height_px);
                let cam = &self.camera;
                if (w, h) != (cam.width_px, cam.height_px) {
                    return Err(AutonomyError::FrameSize { cam_w: cam.width_px, cam_h: cam.height_px, w, h });
                }
                if let Some(att) = o.attitude_at_capture {
                    let u = f.observe(&o.obs, cam, att, o.bottom_range_m);
                    follower::merge_guidance(&mut g, self.autopilot.phase(), u);
                    update = Some(u);
                }
            }
            steps.push(GuidanceStep { guidance: g, follower: update });
        }
        if !delivered.is_empty() {
            self.safety.frames(t_s);
        }
        let mut events = Vec::new();
        let command = sensors.map(|raw| {
            let frame = self.safety.check(t_s, raw, &mut events);
            let was_disarmed = self.autopilot.phase() == Phase::Disarmed;
            if !was_disarmed && diver != DiverCommand::Disarm {
                if let Some((kind, why)) = self.safety.must_stop(t_s) {
                    events.push(Event { t_s, kind, detail: why });
                    events.push(Event { t_s, kind: EventKind::SafeStop, detail: "disarm, MANUAL, lights off".into() });
                    self.safety.stop(kind);
                    return self.autopilot.step(t_s, &frame, None, DiverCommand::Disarm);
                }
            }
            let guidance = steps.last().map(|s| &s.guidance);
            let mut cmd = self.autopilot.step(t_s, &frame, guidance, diver);
            match (was_disarmed, self.autopilot.phase() == Phase::Disarmed) {
                (true, false) => self.safety.armed(t_s),
                (_, true) => self.safety.disarmed(),
                _ => {}
            }
            if let Some(f) = self.follower.as_mut() {
                follower::steer(f, &mut cmd, &frame.imu, self.autopilot.phase(), self.autopilot.tracking());
            }
            cmd
        });
        Ok(Decision { guidance: steps, command, status: self.autopilot.status(), events })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{Perception, Preset};
    use cavepi_core::messages::{ImuReading, PressureReading, RgbImage, SonarReading};
    use cavepi_core::units::FlightMode;

    fn cam() -> Pinhole {
        Pinhole::from_hfov(160, 120, 1.396)
    }

    /// A level vehicle at `depth_m` with a good sonar reading.
    fn sensors(t_s: f64, depth_m: f64) -> SensorFrame {
        SensorFrame {
            t_s,
            imu: ImuReading { t_s, attitude: Euler::default(), rates_body_rps: [0.0; 3] },
            pressure: PressureReading { t_s, press_abs_hpa: cavepi_core::units::press_abs_hpa_from_depth(depth_m) },
            sonar: Some(SonarReading { t_s, distance_mm: 1000, confidence_pct: 100 }),
        }
    }

    /// A red line along the vehicle's heading (the down image's u axis points forward, v to
    /// starboard), `offset_px` to starboard of the centre.
    fn frame(offset_px: i32) -> RgbImage {
        let (w, h) = (160u32, 120u32);
        let mut data = Vec::new();
        for v in 0..h {
            for _u in 0..w {
                let on = (v as i32 - (h as i32 / 2 + offset_px)).abs() < 5;
                data.extend_from_slice(if on { &[200, 30, 30] } else { &[90, 90, 90] });
            }
        }
        RgbImage { width: w, height: h, data }
    }

    /// Runs `secs` of 20 Hz ticks with a frame every 0.25 s, delivered 0.25 s later; the
    /// vehicle holds `depth_m`. Returns every command.
    fn fly(a: &mut Autonomy, p: &mut Perception, secs: f64, offset_px: i32, depth_m: f64) -> Vec<ActuatorCommand> {
        let mut pending: Vec<Observed> = Vec::new();
        let mut out = Vec::new();
        for k in 0..(secs * 20.0) as u32 {
            let t = k as f64 * 0.05;
            if k % 5 == 0 {
                let (_, obs) = p.observe(&frame(offset_px), None, t, t + 0.25).unwrap();
                pending.push(Observed { obs, attitude_at_capture: Some(Euler::default()), bottom_range_m: Some(1.0) });
            }
            let due: Vec<Observed> = pending.iter().filter(|o| o.obs.t_s <= t + 1e-9).cloned().collect();
            pending.retain(|o| o.obs.t_s > t + 1e-9);
            let diver = if k == 20 { DiverCommand::Arm } else { DiverCommand::Keep };
            let d = a.step(t, &due, Some(&sensors(t, depth_m)), diver).unwrap();
            assert_eq!(d.guidance.len(), due.len());
            out.push(d.command.unwrap());
        }
        out
    }

    /// [`fly`] with frames only where `camera(t)` and the sensor frame `sensors_at(t)`;
    /// returns every decision.
    fn fly_with(
        a: &mut Autonomy,
        p: &mut Perception,
        secs: f64,
        camera: impl Fn(f64) -> bool,
        sensors_at: impl Fn(f64) -> SensorFrame,
    ) -> Vec<Decision> {
        let mut pending: Vec<Observed> = Vec::new();
        let mut out = Vec::new();
        for k in 0..(secs * 20.0) as u32 {
            let t = k as f64 * 0.05;
            if k % 5 == 0 && camera(t) {
                let (_, obs) = p.observe(&frame(0), None, t, t + 0.25).unwrap();
                pending.push(Observed { obs, attitude_at_capture: Some(Euler::default()), bottom_range_m: Some(1.0) });
            }
            let due: Vec<Observed> = pending.iter().filter(|o| o.obs.t_s <= t + 1e-9).cloned().collect();
            pending.retain(|o| o.obs.t_s > t + 1e-9);
            let diver = if k == 20 { DiverCommand::Arm } else { DiverCommand::Keep };
            out.push(a.step(t, &due, Some(&sensors_at(t)), diver).unwrap());
        }
        out
    }

    /// The events' kinds, with their times to the tick (50 ms).
    fn kinds(ds: &[Decision]) -> Vec<(f64, crate::EventKind)> {
        ds.iter().flat_map(|d| d.events.iter().map(|e| ((e.t_s * 20.0).round() / 20.0, e.kind))).collect()
    }

    #[test]
    fn a_camera_that_stops_while_armed_ends_in_a_safe_stop() {
        use crate::EventKind::*;
        let cfg = AutonomyConfig::default();
        let (mut a, mut p) = (Autonomy::new(&cfg, cam()), Perception::new(&cfg.perception));
        let depth = cfg.autopilot.depth_target_m;
        // frames until 30 s (the last delivered at 30.0 s), then none
        let ds = fly_with(&mut a, &mut p, 40.0, |t| t < 29.9, |t| sensors(t, depth));
        assert_eq!(kinds(&ds), vec![(33.0, CameraTimeout), (33.0, SafeStop)]);
        let stop = ds.iter().find(|d| !d.events.is_empty()).unwrap().command.unwrap();
        assert_eq!((stop.arm, stop.mode, stop.lights_on), (Some(false), Some(FlightMode::Manual), Some(false)));
        // then disarmed with neutral sticks and no further requests
        assert_eq!(a.phase(), Phase::Disarmed);
        assert_eq!(a.safe_stop(), Some(CameraTimeout));
        let after: Vec<_> = ds.iter().filter(|d| d.status.t_s > 33.0).map(|d| d.command.unwrap()).collect();
        assert!(after.iter().all(|c| c.manual == cavepi_core::messages::ManualControl::NEUTRAL && c.arm.is_none()));
        // a camera that never delivered anything after arming stops too, 3 s after the arming
        let (mut a, mut p) = (Autonomy::new(&cfg, cam()), Perception::new(&cfg.perception));
        let ds = fly_with(&mut a, &mut p, 10.0, |_| false, |t| sensors(t, depth));
        assert_eq!(kinds(&ds), vec![(4.0, CameraTimeout), (4.0, SafeStop)]);
        // while disarmed nothing is timed
        let (mut a, mut p) = (Autonomy::new(&cfg, cam()), Perception::new(&cfg.perception));
        for k in 0..200 {
            let t = f64::from(k) * 0.05;
            let d = a.step(t, &[], Some(&sensors(t, depth)), DiverCommand::Keep).unwrap();
            assert!(d.events.is_empty());
        }
        let _ = &mut p;
    }

    #[test]
    fn invalid_readings_never_reach_the_autopilot_and_a_lasting_one_stops_the_vehicle() {
        use crate::EventKind::*;
        let cfg = AutonomyConfig::default();
        let depth = cfg.autopilot.depth_target_m;
        // NaN pressure for 0.5 s (shorter than the 1 s timeout): the last good depth is kept
        let (mut a, mut p) = (Autonomy::new(&cfg, cam()), Perception::new(&cfg.perception));
        let nan = |t: f64, from: f64, to: f64| {
            let mut f = sensors(t, depth);
            if t >= from && t < to {
                f.pressure.press_abs_hpa = f64::NAN;
                f.imu.rates_body_rps[2] = f64::INFINITY;
            }
            f
        };
        let ds = fly_with(&mut a, &mut p, 40.0, |_| true, |t| nan(t, 30.0, 30.5));
        let k = kinds(&ds);
        assert_eq!(k, vec![(30.0, PressureInvalid), (30.0, ImuInvalid), (30.5, PressureBack), (30.5, ImuBack)]);
        assert_eq!(a.phase(), Phase::Follow);
        assert!(ds.iter().all(|d| d.status.depth_m.is_finite()));
        // for 2 s: a safe stop 1 s after the first bad reading
        let (mut a, mut p) = (Autonomy::new(&cfg, cam()), Perception::new(&cfg.perception));
        let ds = fly_with(&mut a, &mut p, 40.0, |_| true, |t| nan(t, 30.0, 32.0));
        let k = kinds(&ds);
        assert_eq!(&k[2..4], &[(31.0, SensorTimeout), (31.0, SafeStop)], "{k:?}");
        assert_eq!(a.phase(), Phase::Disarmed);
        // an absurd depth and a jump are rejected as well
        let (mut a, mut p) = (Autonomy::new(&cfg, cam()), Perception::new(&cfg.perception));
        let ds = fly_with(
            &mut a,
            &mut p,
            12.0,
            |_| true,
            |t| {
                let mut f = sensors(t, depth);
                if (10.0..10.2).contains(&t) {
                    f.pressure.press_abs_hpa = 0.0; // -10 m
                }
                if (11.0..11.2).contains(&t) {
                    f.pressure = sensors(t, depth + 3.0).pressure; // 3 m in 50 ms
                }
                f
            },
        );
        let k = kinds(&ds);
        assert_eq!(
            k,
            vec![(10.0, PressureInvalid), (10.2, PressureBack), (11.0, PressureInvalid), (11.2, PressureBack)]
        );
        assert!(ds.iter().all(|d| (d.status.depth_m - depth).abs() < 0.01));
    }

    #[test]
    fn the_diver_can_arm_again_after_a_safe_stop() {
        let cfg = AutonomyConfig::default();
        let (mut a, mut p) = (Autonomy::new(&cfg, cam()), Perception::new(&cfg.perception));
        let depth = cfg.autopilot.depth_target_m;
        fly_with(&mut a, &mut p, 10.0, |_| false, |t| sensors(t, depth));
        assert!(a.safe_stop().is_some());
        let d = a.step(10.0, &[], Some(&sensors(10.0, depth)), DiverCommand::Arm).unwrap();
        assert_eq!(d.command.unwrap().arm, Some(true));
        assert_eq!(a.safe_stop(), None);
        assert_ne!(a.phase(), Phase::Disarmed);
    }

    #[test]
    fn arms_on_the_divers_code_and_follows_a_line_in_view() {
        let cfg = AutonomyConfig::default();
        let mut a = Autonomy::new(&cfg, cam());
        let mut p = Perception::new(&cfg.perception);
        assert_eq!(a.phase(), Phase::Disarmed);
        let target = cfg.autopilot.depth_target_m;
        let cmds = fly(&mut a, &mut p, 40.0, 0, target);
        // the diver's "1" at t = 1 s: arm, MANUAL, lights on, then STABILIZE
        let arm = cmds.iter().position(|c| c.arm == Some(true)).unwrap();
        assert_eq!(cmds[arm].t_s, 1.0);
        assert_eq!((cmds[arm].mode, cmds[arm].lights_on), (Some(FlightMode::Manual), Some(true)));
        assert_eq!(cmds[arm + 1].mode, Some(FlightMode::Stabilize));
        assert!(cmds[..arm].iter().all(|c| c.manual == cavepi_core::messages::ManualControl::NEUTRAL));
        // the line stays in view at the target depth: following, forward, no turn
        assert_eq!(a.phase(), Phase::Follow);
        let last = cmds.last().unwrap();
        assert!(last.manual.x > 0, "{last:?}");
        assert_eq!(a.tracking(), TrackingSignal::Straight);
    }

    #[test]
    fn without_sensors_observations_count_but_no_command_is_made() {
        let cfg = AutonomyConfig::default();
        let mut a = Autonomy::new(&cfg, cam());
        let mut p = Perception::new(&cfg.perception);
        let (_, obs) = p.observe(&frame(0), None, 0.0, 0.0).unwrap();
        let o = Observed { obs, attitude_at_capture: None, bottom_range_m: None };
        let d = a.step(0.0, &[o], None, DiverCommand::Arm).unwrap();
        assert!(d.command.is_none());
        assert_eq!(d.guidance.len(), 1);
        assert!(d.guidance[0].guidance.line_seen);
        assert_eq!(a.phase(), Phase::Disarmed, "the diver's code needs the autopilot to step");
    }

    #[test]
    fn the_same_inputs_give_the_same_commands() {
        for preset in Preset::ALL {
            let cfg = AutonomyConfig::preset(preset);
            let run = || {
                let mut a = Autonomy::new(&cfg, cam());
                let mut p = Perception::new(&cfg.perception);
                fly(&mut a, &mut p, 30.0, 25, cfg.autopilot.depth_target_m)
            };
            assert_eq!(run(), run(), "{preset}");
        }
    }

    #[test]
    fn the_follower_steers_only_with_controller_ours() {
        let paper = AutonomyConfig::preset(Preset::Paper);
        let ours = AutonomyConfig::preset(Preset::Cavepi);
        let mut a = Autonomy::new(&paper, cam());
        let mut b = Autonomy::new(&ours, cam());
        assert!(!a.uses_follower() && b.uses_follower());
        let (mut pa, mut pb) = (Perception::new(&paper.perception), Perception::new(&ours.perception));
        // the line 25 px to starboard: both turn towards it, by different laws
        let ca = fly(&mut a, &mut pa, 40.0, 25, paper.autopilot.depth_target_m);
        let cb = fly(&mut b, &mut pb, 40.0, 25, ours.autopilot.depth_target_m);
        assert_eq!((a.phase(), b.phase()), (Phase::Follow, Phase::Follow));
        assert!(b.follower().unwrap().estimate().is_some());
        let (ra, rb) = (ca.last().unwrap().manual.r, cb.last().unwrap().manual.r);
        assert!(ra > 0 && rb > 0, "paper r {ra}, ours r {rb}");
        assert_ne!(ca, cb);
    }

    #[test]
    fn a_frame_the_camera_model_does_not_fit_is_an_error_with_the_follower() {
        let ours = AutonomyConfig::preset(Preset::Cavepi);
        let mut b = Autonomy::new(&ours, Pinhole::from_hfov(640, 480, 1.396));
        let mut p = Perception::new(&ours.perception);
        let (_, obs) = p.observe(&frame(0), None, 0.0, 0.0).unwrap();
        let o = Observed { obs, attitude_at_capture: Some(Euler::default()), bottom_range_m: None };
        let e = b.step(0.0, &[o], Some(&sensors(0.0, 0.35)), DiverCommand::Keep).unwrap_err();
        assert_eq!(e, AutonomyError::FrameSize { cam_w: 640, cam_h: 480, w: 160, h: 120 });
        assert!(e.to_string().contains("160x120"), "{e}");
    }
}
