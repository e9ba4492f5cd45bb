//! Every transition and command of the autopilot's state machine, through the public API.
//!
//! Time is `k * 0.05 s` (the 20 Hz tick); guidance is fed on every tick unless a test says
//! otherwise, stamped with the tick's time.

use cavepi_control::{Autopilot, AutopilotConfig, Phase, PlannerConfig};
use cavepi_core::frames::Euler;
use cavepi_core::messages::{
    ActuatorCommand, DiverCommand, Guidance, ImuReading, ManualControl, PressureReading, SensorFrame, SonarReading,
    TrackingSignal,
};
use cavepi_core::units::{press_abs_hpa_from_depth, FlightMode};

const DT: f64 = 0.05;
const TARGET: f64 = 0.35;

struct H {
    ap: Autopilot,
    k: u64,
    dt: f64,
    depth_m: f64,
    sonar: Option<(u32, u8)>,
}

enum G {
    None,
    Seen(f64),
    Unseen,
}

impl H {
    fn new(cfg: AutopilotConfig) -> Self {
        Self { ap: Autopilot::new(cfg), k: 0, dt: DT, depth_m: TARGET, sonar: None }
    }

    fn t(&self) -> f64 {
        self.k as f64 * self.dt
    }

    fn tick_with(&mut self, g: G, diver: DiverCommand) -> ActuatorCommand {
        let t = self.t();
        let frame = SensorFrame {
            t_s: t,
            imu: ImuReading { t_s: t, attitude: Euler::default(), rates_body_rps: [0.0; 3] },
            pressure: PressureReading { t_s: t, press_abs_hpa: press_abs_hpa_from_depth(self.depth_m) },
            sonar: self.sonar.map(|(distance_mm, confidence_pct)| SonarReading { t_s: t, distance_mm, confidence_pct }),
        };
        let guidance = match g {
            G::None => None,
            G::Seen(psi) => Some(Guidance {
                t_s: t,
                line_seen: true,
                direction: PlannerConfig::default().classify(psi),
                waypoint_px: Some([0.0, 0.0]),
                psi_deg: psi,
            }),
            G::Unseen => Some(Guidance {
                t_s: t,
                line_seen: false,
                direction: TrackingSignal::Lost,
                waypoint_px: None,
                psi_deg: 0.0,
            }),
        };
        let cmd = self.ap.step(t, &frame, guidance.as_ref(), diver);
        assert_eq!(cmd.t_s, t);
        assert_eq!(cmd.manual.y, 0, "y is always 0");
        self.k += 1;
        cmd
    }

    fn tick(&mut self, g: G) -> ActuatorCommand {
        self.tick_with(g, DiverCommand::Keep)
    }

    /// Arm at the current tick, STABILIZE on the next; returns with the phase Acquire.
    fn arm(&mut self) {
        self.tick_with(G::None, DiverCommand::Arm);
        self.tick(G::None);
        assert_eq!(self.ap.phase(), Phase::Acquire);
    }

    /// Arms and feeds `psi` every tick until the phase is Follow.
    fn to_follow(cfg: AutopilotConfig, psi: f64) -> Self {
        let mut h = H::new(cfg);
        h.arm();
        for _ in 0..1000 {
            h.tick(G::Seen(psi));
            if h.ap.phase() == Phase::Follow {
                return h;
            }
        }
        panic!("never reached Follow");
    }
}

fn no_requests(c: &ActuatorCommand) -> bool {
    c.arm.is_none() && c.mode.is_none() && c.lights_on.is_none()
}

#[test]
fn disarmed_ignores_guidance() {
    let mut h = H::new(AutopilotConfig::paper());
    for _ in 0..400 {
        let c = h.tick(G::Seen(0.0));
        assert_eq!(c.manual, ManualControl::NEUTRAL);
        assert!(no_requests(&c));
        assert_eq!(h.ap.phase(), Phase::Disarmed);
    }
    // Line time spent disarmed does not count towards the acquisition.
    h.arm();
    for _ in 0..97 {
        h.tick(G::Seen(0.0));
    }
    assert_eq!(h.ap.phase(), Phase::Acquire);
}

#[test]
fn arm_requests_manual_arm_and_lights_then_stabilize() {
    let mut h = H::new(AutopilotConfig::paper());
    let c = h.tick_with(G::None, DiverCommand::Arm);
    assert_eq!((c.arm, c.mode, c.lights_on), (Some(true), Some(FlightMode::Manual), Some(true)));
    assert_eq!(c.manual, ManualControl::NEUTRAL);
    assert_eq!(h.ap.phase(), Phase::Arming);
    let c = h.tick(G::None);
    assert_eq!((c.arm, c.mode, c.lights_on), (None, Some(FlightMode::Stabilize), None));
    assert_eq!(h.ap.phase(), Phase::Acquire);
    assert_eq!(c.manual, ManualControl::NEUTRAL);
    // A second Arm while armed changes nothing.
    let c = h.tick_with(G::None, DiverCommand::Arm);
    assert!(no_requests(&c));
    assert_eq!(h.ap.phase(), Phase::Acquire);
    assert!(h.ap.status().lights_on);
}

#[test]
fn depth_hold_after_5_s_in_view_with_alt_hold_requested_once() {
    let mut h = H::new(AutopilotConfig::paper());
    h.arm();
    let t0 = h.t();
    let mut alt_holds = 0;
    loop {
        let t = h.t();
        let c = h.tick(G::Seen(0.0));
        if c.mode == Some(FlightMode::AltHold) {
            alt_holds += 1;
        }
        if t - t0 < 4.9 + 1e-9 {
            assert_eq!(h.ap.phase(), Phase::Acquire, "t - t0 = {}", t - t0);
            assert_eq!(c.manual, ManualControl::NEUTRAL);
        }
        if (t - t0 - 5.0).abs() < 1e-9 {
            assert_eq!(h.ap.phase(), Phase::DepthHold);
            assert_eq!(c.mode, Some(FlightMode::AltHold));
        }
        if t - t0 > 8.0 {
            break;
        }
    }
    assert_eq!(alt_holds, 1);
}

#[test]
fn acquire_hold_depth_asks_for_alt_hold_at_once_and_only_once() {
    let cfg = AutopilotConfig { acquire_hold_depth: true, ..AutopilotConfig::paper() };
    let mut h = H::new(cfg);
    let c = h.tick_with(G::None, DiverCommand::Arm);
    assert_eq!((c.arm, c.mode), (Some(true), Some(FlightMode::Manual)));
    let c = h.tick(G::None);
    assert_eq!(h.ap.phase(), Phase::Acquire);
    assert_eq!(c.mode, Some(FlightMode::AltHold));
    // neutral sticks: ArduSub's ALT_HOLD keeps the depth where the throttle is centred
    assert_eq!(c.manual, ManualControl::NEUTRAL);
    let t0 = h.t();
    let mut modes = 0;
    while h.t() - t0 < 8.0 {
        let c = h.tick(G::Seen(0.0));
        modes += usize::from(c.mode.is_some());
    }
    // the same 5 s acquisition, then depth hold with no second mode request
    assert_eq!(h.ap.phase(), Phase::DepthHold);
    assert_eq!(modes, 0);
}

#[test]
fn acquisition_restarts_when_the_line_drops_out() {
    let mut h = H::new(AutopilotConfig::paper());
    h.arm();
    for _ in 0..80 {
        h.tick(G::Seen(0.0)); // 4 s
    }
    h.tick(G::Unseen);
    for _ in 0..98 {
        h.tick(G::Seen(0.0)); // 4.85 s since the new first sighting
    }
    assert_eq!(h.ap.phase(), Phase::Acquire);
    // Ticks without new guidance keep the latest (seen) state.
    h.tick(G::None);
    h.tick(G::None); // 4.95 s
    assert_eq!(h.ap.phase(), Phase::Acquire);
    h.tick(G::None); // 5.0 s
    assert_eq!(h.ap.phase(), Phase::DepthHold);
}

fn follow_start_after_first_sighting(cfg: AutopilotConfig) -> f64 {
    let mut h = H::new(cfg);
    h.arm();
    let t0 = h.t();
    loop {
        let t = h.t();
        h.tick(G::Seen(0.0));
        if h.ap.phase() == Phase::Follow {
            return t - t0;
        }
        assert!(t - t0 < 60.0);
    }
}

#[test]
fn follow_starts_at_the_configured_time() {
    assert!((follow_start_after_first_sighting(AutopilotConfig::paper()) - 15.0).abs() < 1e-6);
    assert!((follow_start_after_first_sighting(AutopilotConfig::deployed()) - 10.0).abs() < 1e-6);
    let custom = AutopilotConfig { heading_enable_after_depth_hold_s: 2.0, ..AutopilotConfig::paper() };
    assert!((follow_start_after_first_sighting(custom) - 7.0).abs() < 1e-6);
}

#[test]
fn depth_hold_waits_with_x_and_r_zero() {
    let mut h = H::new(AutopilotConfig::paper());
    h.arm();
    while h.ap.phase() != Phase::DepthHold {
        h.tick(G::Seen(40.0));
    }
    for _ in 0..100 {
        let c = h.tick(G::Seen(40.0));
        assert_eq!((c.manual.x, c.manual.r), (0, 0));
        assert_eq!(h.ap.tracking(), TrackingSignal::Wait);
        assert!(c.mode.is_none());
    }
}

#[test]
fn straight_command_is_190_and_minus_pid() {
    let mut h = H::to_follow(AutopilotConfig::paper(), 10.0);
    assert_eq!(h.ap.tracking(), TrackingSignal::Straight);
    let c = h.tick(G::Seen(10.0));
    assert_eq!((c.manual.x, c.manual.r), (190, -34)); // -(3.4 * 10), no D on a constant psi
    let c = h.tick(G::Seen(-20.0));
    // -(3.4 * -20 + 0.9 * (-30 / 0.05)) = 68 + 540 -> clipped to 200
    assert_eq!(c.manual.r, 200);
    let c = h.tick(G::Seen(-20.0));
    assert_eq!(c.manual.r, 68);
}

#[test]
fn turn_command_is_minus_30_and_twice_kp() {
    let mut h = H::to_follow(AutopilotConfig::paper(), 26.0);
    assert_eq!(h.ap.tracking(), TrackingSignal::Turn);
    let c = h.tick(G::Seen(26.0));
    assert_eq!((c.manual.x, c.manual.r), (-30, -177)); // -(6.8 * 26) = -176.8
    let c = h.tick(G::Seen(-28.0));
    assert_eq!(c.manual.x, -30);
    let c = h.tick(G::Seen(-28.0));
    assert_eq!(c.manual.r, 190); // 6.8 * 28 = 190.4
}

#[test]
fn yaw_is_clipped_to_200() {
    // Straight at 170 deg: -(3.4 * 170) = -578.
    let mut h = H::to_follow(AutopilotConfig::paper(), 170.0);
    assert_eq!(h.ap.tracking(), TrackingSignal::Straight);
    assert_eq!(h.tick(G::Seen(170.0)).manual.r, -200);
    // Turn at -90 deg: 6.8 * 90 = 612.
    let mut h = H::to_follow(AutopilotConfig::paper(), -90.0);
    assert_eq!(h.tick(G::Seen(-90.0)).manual.r, 200);
}

#[test]
fn straight_after_turn_needs_three_confirmations() {
    let mut h = H::to_follow(AutopilotConfig::paper(), 60.0);
    assert_eq!(h.ap.tracking(), TrackingSignal::Turn);
    h.tick(G::Seen(5.0));
    h.tick(G::Seen(5.0));
    assert_eq!(h.ap.tracking(), TrackingSignal::Turn, "two straights are not enough");
    // A turn in between restarts the count.
    h.tick(G::Seen(60.0));
    h.tick(G::Seen(5.0));
    h.tick(G::Seen(5.0));
    let c = h.tick(G::None); // no new guidance: no confirmation
    assert_eq!(c.manual.x, -30);
    assert_eq!(h.ap.tracking(), TrackingSignal::Turn);
    let c = h.tick(G::Seen(5.0));
    assert_eq!(h.ap.tracking(), TrackingSignal::Straight);
    assert_eq!(c.manual.x, 190);
}

#[test]
fn lost_grace_keeps_the_previous_signal_for_5_s() {
    let mut h = H::to_follow(AutopilotConfig::paper(), 10.0);
    let c = h.tick(G::Seen(10.0));
    assert_eq!(c.manual, ManualControl { x: 190, y: 0, z: 500, r: -34 });
    let t_seen = h.t() - DT;
    loop {
        let t = h.t();
        let c = h.tick(G::Unseen);
        let since = t - t_seen;
        if since <= 4.9 + 1e-9 {
            assert_eq!(h.ap.tracking(), TrackingSignal::Straight, "{since}");
            assert_eq!((c.manual.x, c.manual.r), (190, -34));
        } else if since >= 5.1 - 1e-9 {
            assert_eq!(h.ap.tracking(), TrackingSignal::Lost, "{since}");
            assert_eq!((c.manual.x, c.manual.r), (0, 200));
        }
        if since > 6.0 {
            break;
        }
    }
}

#[test]
fn lost_also_when_guidance_stops_arriving() {
    let mut h = H::to_follow(AutopilotConfig::paper(), 10.0);
    for _ in 0..103 {
        h.tick(G::None);
    }
    assert_eq!(h.ap.tracking(), TrackingSignal::Lost);
}

#[test]
fn reacquire_after_lost() {
    let mut h = H::to_follow(AutopilotConfig::paper(), 60.0);
    for _ in 0..120 {
        h.tick(G::Unseen);
    }
    assert_eq!(h.ap.tracking(), TrackingSignal::Lost);
    // Straight is taken at once after Lost (confirmations are only needed after a turn),
    // with no derivative kick from the psi seen before the loss.
    let c = h.tick(G::Seen(10.0));
    assert_eq!(h.ap.tracking(), TrackingSignal::Straight);
    assert_eq!((c.manual.x, c.manual.r), (190, -34));
    assert!(c.lights_on.is_none(), "lights were never off");
    for _ in 0..120 {
        h.tick(G::Unseen);
    }
    let c = h.tick(G::Seen(30.0));
    assert_eq!(h.ap.tracking(), TrackingSignal::Turn);
    assert_eq!(c.manual.x, -30);
}

#[test]
fn disarm_from_every_phase() {
    type Reach = (Phase, fn(&mut H));
    let reach: [Reach; 5] = [
        (Phase::Disarmed, |_| {}),
        (Phase::Arming, |h| {
            h.tick_with(G::None, DiverCommand::Arm);
        }),
        (Phase::Acquire, |h| h.arm()),
        (Phase::DepthHold, |h| {
            h.arm();
            for _ in 0..150 {
                h.tick(G::Seen(0.0));
            }
        }),
        (Phase::Follow, |h| {
            h.arm();
            for _ in 0..400 {
                h.tick(G::Seen(0.0));
            }
        }),
    ];
    for (phase, go) in reach {
        let mut h = H::new(AutopilotConfig::paper());
        go(&mut h);
        assert_eq!(h.ap.phase(), phase);
        let c = h.tick_with(G::Seen(0.0), DiverCommand::Disarm);
        assert_eq!((c.arm, c.lights_on), (Some(false), Some(false)), "from {phase:?}");
        assert_eq!(c.mode, Some(FlightMode::Manual));
        assert_eq!(c.manual, ManualControl::NEUTRAL);
        assert_eq!(h.ap.phase(), Phase::Disarmed);
        assert_eq!(h.ap.tracking(), TrackingSignal::Wait);
        assert!(!h.ap.status().lights_on);
        // And it can be armed again from scratch.
        h.arm();
    }
}

#[test]
fn sonar_below_90_pct_confidence_is_ignored() {
    let mut h = H::new(AutopilotConfig::paper());
    h.sonar = Some((1200, 95));
    h.tick(G::None);
    assert_eq!(h.ap.status().bottom_m, Some(1.2));
    h.sonar = Some((100, 89));
    h.tick(G::None);
    assert_eq!(h.ap.status().bottom_m, Some(1.2));
    h.sonar = Some((100, 90));
    h.tick(G::None);
    assert_eq!(h.ap.status().bottom_m, Some(0.1));
    h.sonar = None;
    h.tick(G::None);
    assert_eq!(h.ap.status().bottom_m, Some(0.1));
}

/// The first DepthHold tick's z (no derivative yet) for a depth and a sonar reading.
fn first_depth_hold_z(cfg: AutopilotConfig, depth_m: f64, sonar: Option<(u32, u8)>) -> i16 {
    let mut h = H::new(cfg);
    h.depth_m = depth_m;
    h.sonar = sonar;
    h.arm();
    loop {
        let c = h.tick(G::Seen(0.0));
        if h.ap.phase() == Phase::DepthHold {
            return c.manual.z;
        }
    }
}

#[test]
fn depth_pid_sign_too_deep_ascends() {
    let cfg = AutopilotConfig::paper();
    // 0.1 m too deep: e = +0.1, z = 500 + 600 * 0.1 = 560 (> 500 ascends in ArduSub).
    assert_eq!(first_depth_hold_z(cfg, TARGET + 0.1, None), 560);
    assert_eq!(first_depth_hold_z(cfg, TARGET - 0.1, None), 440);
    assert_eq!(first_depth_hold_z(cfg, TARGET, None), 500);
}

#[test]
fn bottom_clearance_pushes_up() {
    let cfg = AutopilotConfig::paper();
    // At the target depth with 1 m of water below: neutral.
    assert_eq!(first_depth_hold_z(cfg, TARGET, Some((1000, 100))), 500);
    // 0.1 m above the floor: e = 0 - 0.1 + 0.3 = 0.2, z = 620: up, away from the floor.
    assert_eq!(first_depth_hold_z(cfg, TARGET, Some((100, 100))), 620);
    // A low-confidence "floor" is ignored.
    assert_eq!(first_depth_hold_z(cfg, TARGET, Some((100, 50))), 500);
}

#[test]
fn throttle_is_clipped_to_200_800() {
    let cfg = AutopilotConfig::paper();
    assert_eq!(first_depth_hold_z(cfg, 3.0, None), 800);
    assert_eq!(first_depth_hold_z(cfg, -1.0, None), 200);
}

#[test]
fn depth_target_can_be_overridden() {
    let cfg = AutopilotConfig { depth_target_m: 0.525, ..AutopilotConfig::paper() };
    assert_eq!(first_depth_hold_z(cfg, 0.525, None), 500);
    let mut ap = Autopilot::new(AutopilotConfig::paper());
    ap.set_depth_target_m(1.4);
    assert_eq!(ap.depth_target_m(), 1.4);
    assert_eq!(ap.status().depth_target_m, 1.4);
}

/// z on the tick after depth hold starts, when the depth rises by 0.01 m over `dt`.
fn z_after_depth_step(dt: f64) -> i16 {
    let mut h = H::new(AutopilotConfig::paper());
    h.dt = dt;
    h.arm();
    while h.ap.phase() != Phase::DepthHold {
        h.tick(G::Seen(0.0));
    }
    h.depth_m = TARGET + 0.01;
    h.tick(G::Seen(0.0)).manual.z
}

#[test]
fn pids_use_the_injected_dt() {
    // Depth: 600 * 0.01 + 50 * 0.01 / dt.
    assert_eq!(z_after_depth_step(0.05), 516);
    assert_eq!(z_after_depth_step(0.1), 511);
    // Heading: psi 10 -> 12 after a gap; dt is the time since the previous guidance.
    for (gap_ticks, want_r) in [(5u32, -48i16), (10, -44)] {
        let mut h = H::to_follow(AutopilotConfig::paper(), 10.0);
        for _ in 0..gap_ticks - 1 {
            h.tick(G::None);
        }
        let c = h.tick(G::Seen(12.0));
        // -(3.4 * 12 + 0.9 * 2 / (gap * 0.05))
        assert_eq!(c.manual.r, want_r, "gap {gap_ticks}");
    }
}

#[test]
fn paper_flashes_the_lights_after_lost_flash_after_s() {
    let mut h = H::to_follow(AutopilotConfig::paper(), 0.0);
    let mut t_lost = None;
    let mut toggles = Vec::new();
    for _ in 0..(60.0 / DT) as usize {
        let t = h.t();
        let c = h.tick(G::Unseen);
        if h.ap.tracking() == TrackingSignal::Lost && t_lost.is_none() {
            t_lost = Some(t);
        }
        assert_eq!((c.manual.x, c.manual.r), if t_lost.is_some() { (0, 200) } else { (190, 0) });
        if let Some(on) = c.lights_on {
            toggles.push((t - t_lost.unwrap(), on));
        }
    }
    assert!(toggles.len() >= 10, "{toggles:?}");
    for (i, &(since, on)) in toggles.iter().enumerate() {
        assert!((since - (40.0 + i as f64)).abs() < 1e-6, "toggle {i} at {since}");
        assert_eq!(on, i % 2 == 1, "starts by switching the (on) lights off");
    }
    // Re-acquiring with the lights off switches them back on.
    let lights_now = toggles.last().unwrap().1;
    let c = h.tick(G::Seen(0.0));
    assert_eq!(c.lights_on, if lights_now { None } else { Some(true) });
    assert!(h.ap.status().lights_on);
    // And a later loss waits the full time again.
    for _ in 0..(30.0 / DT) as usize {
        assert!(h.tick(G::Unseen).lights_on.is_none());
    }
}

#[test]
fn deployed_searches_without_flashing() {
    let mut h = H::to_follow(AutopilotConfig::deployed(), 0.0);
    for _ in 0..(120.0 / DT) as usize {
        let c = h.tick(G::Unseen);
        assert!(c.lights_on.is_none());
    }
    assert_eq!(h.ap.tracking(), TrackingSignal::Lost);
}

#[test]
fn config_defaults_are_the_paper_and_unknown_fields_are_rejected() {
    let c: AutopilotConfig = serde_json::from_str("{}").unwrap();
    assert_eq!(c, AutopilotConfig::paper());
    assert_eq!(AutopilotConfig::default(), AutopilotConfig::paper());
    let p = AutopilotConfig::paper();
    assert_eq!((p.heading_kp, p.heading_ki, p.heading_kd), (3.4, 0.0, 0.9));
    assert_eq!((p.depth_kp, p.depth_ki, p.depth_kd), (600.0, 0.0, 50.0));
    assert_eq!((p.throttle_min_z, p.throttle_max_z, p.yaw_limit_r), (200, 800, 200));
    assert_eq!((p.straight_x, p.turn_x, p.lost_r), (190, -30, 200));
    assert_eq!((p.heading_enable_after_depth_hold_s, p.pid_integral_window), (10.0, None));
    let d = AutopilotConfig::deployed();
    assert_eq!((d.heading_enable_after_depth_hold_s, d.pid_integral_window), (5.0, Some(10)));
    assert_eq!(d.lost_flash_after_s, None);
    let c: AutopilotConfig = serde_json::from_str(r#"{"depth_target_m": 0.525}"#).unwrap();
    assert_eq!(c.depth_target_m, 0.525);
    assert!(serde_json::from_str::<AutopilotConfig>(r#"{"depth_target": 1}"#).is_err());
    assert_eq!(serde_json::to_string(&Phase::DepthHold).unwrap(), "\"depth_hold\"");
}
