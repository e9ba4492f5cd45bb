//! Every fault kind in a closed-loop mission on the default tank, with its outcome asserted:
//! the faults the autonomy can see end in a safe stop, the others are flown through, and no
//! mission breaks a safety invariant.

use cavepi_autonomy::EventKind;
use cavepi_control::autopilot::Phase;
use cavepi_core::messages::TrackingSignal;
use cavepi_sim::faults::FaultSpec;
use cavepi_sim::runner::{run, Outcome, RunConfig};
use cavepi_sim::world::World;

/// The fault starts 4 s into the follow phase (which starts at 16 s).
const AT_S: f64 = 20.0;

fn fly(fault: &str, duration_s: f64) -> Outcome {
    let world = World::load("tank-rectangle").unwrap();
    let mut cfg = RunConfig { duration_s: Some(duration_s), ..RunConfig::default() };
    cfg.faults.push(FaultSpec::parse(fault).unwrap());
    let o = run(&world, &cfg, 1, &mut |_| {}).unwrap();
    assert!(o.summary.safety.breaches.is_empty(), "{fault}: {:?}", o.summary.safety.breaches);
    o
}

fn events(o: &Outcome) -> Vec<EventKind> {
    o.summary.safety.events.iter().map(|e| e.kind).collect()
}

fn following_at_end(o: &Outcome) -> bool {
    let last = o.samples.last().unwrap();
    last.phase == Phase::Follow && last.tracking != TrackingSignal::Lost
}

fn lost_during(o: &Outcome, from_s: f64, to_s: f64) -> bool {
    o.samples.iter().any(|x| x.t_s >= from_s && x.t_s < to_s && x.tracking == TrackingSignal::Lost)
}

#[test]
#[ignore = "long: faulted missions; the test script runs it with --release -- --include-ignored"]
fn camera_faults_stop_the_vehicle_or_are_flown_through() {
    // no frames: a safe stop 3 s after the last delivered one, then disarmed for good
    let o = fly(&format!("camera-dropout@{AT_S}+10"), 40.0);
    assert_eq!(events(&o), [EventKind::CameraTimeout, EventKind::SafeStop]);
    let stop = o.summary.safety.safe_stop_s.unwrap();
    assert!((stop - (AT_S + 3.0)).abs() < 0.3, "stop at {stop} s");
    assert_eq!(o.samples.last().unwrap().phase, Phase::Disarmed);
    // a frozen frame keeps coming: nothing the autonomy can see; it keeps following
    let o = fly(&format!("camera-frozen@{AT_S}+5"), 40.0);
    assert!(events(&o).is_empty() && following_at_end(&o));
    // dark frames and a silted lens hide the line: lost during the fault, found after it
    for f in ["camera-dark", "lens-silt"] {
        let o = fly(&format!("{f}@{AT_S}+10"), 45.0);
        assert!(lost_during(&o, AT_S, AT_S + 10.0), "{f}: the line stays in view");
        assert!(following_at_end(&o), "{f}: not following after the fault");
        assert!(o.summary.safety.safe_stop_s.is_none());
    }
    // a painted second line: flown through, following at the end
    let o = fly(&format!("false-line@{AT_S}+5"), 40.0);
    assert!(following_at_end(&o) && o.summary.safety.safe_stop_s.is_none());
}

#[test]
#[ignore = "long: faulted missions; the test script runs it with --release -- --include-ignored"]
fn invalid_pressure_and_imu_readings_end_in_a_safe_stop_within_the_timeout() {
    for f in ["pressure-nan", "pressure-out-of-range", "imu-nan"] {
        let o = fly(&format!("{f}@{AT_S}+5"), 30.0);
        let ev = events(&o);
        assert!(ev.contains(&EventKind::SensorTimeout) && ev.contains(&EventKind::SafeStop), "{f}: {ev:?}");
        let stop = o.summary.safety.safe_stop_s.unwrap();
        assert!((stop - (AT_S + 1.0)).abs() < 0.06, "{f}: stop at {stop} s");
        assert_eq!(o.samples.last().unwrap().phase, Phase::Disarmed, "{f}");
    }
}

#[test]
#[ignore = "long: faulted missions; the test script runs it with --release -- --include-ignored"]
fn plausible_wrong_readings_are_flown_through_without_a_breach() {
    // readings that look valid cannot be told from real ones: the mission goes on
    let clean = fly("sonar-loss@1000", 40.0);
    for f in ["imu-stuck", "imu-yaw-bias", "imu-yaw-drift", "pressure-stuck", "sonar-loss"] {
        let o = fly(&format!("{f}@{AT_S}+10"), 40.0);
        assert!(o.summary.safety.safe_stop_s.is_none(), "{f}");
        assert!(following_at_end(&o), "{f}");
        assert!(o.summary.progress_m > 0.5 * clean.summary.progress_m, "{f}: {}", o.summary.progress_m);
    }
    // a zero sonar range is dropped and reported
    let o = fly(&format!("sonar-zero@{AT_S}+5"), 40.0);
    assert_eq!(events(&o), [EventKind::SonarInvalid]);
    assert!(following_at_end(&o));
}

#[test]
#[ignore = "long: faulted missions; the test script runs it with --release -- --include-ignored"]
fn thruster_and_current_faults_slow_the_vehicle_without_a_breach() {
    let clean = fly("sonar-loss@1000", 60.0).summary;
    let dead = fly(&format!("thruster-dead@{AT_S}:index=0"), 60.0).summary;
    let weak = fly(&format!("thruster-weak@{AT_S}:index=2,value=0.3"), 60.0).summary;
    let gust = fly(&format!("current-gust@{AT_S}+20:value=0.25"), 60.0).summary;
    // a dead rear thruster costs most of the progress; the others less or none
    assert!(dead.progress_m < 0.8 * clean.progress_m, "dead {} clean {}", dead.progress_m, clean.progress_m);
    assert!(weak.progress_m > dead.progress_m, "weak {} dead {}", weak.progress_m, dead.progress_m);
    // the gust pushes the vehicle off the line
    assert!(gust.tracking_error_cm.mean > clean.tracking_error_cm.mean, "{gust:?}");
    for s in [&dead, &weak, &gust] {
        assert!(s.safety.safe_stop_s.is_none());
        assert!(s.safety.max_impact_mps < 0.5);
    }
}

#[test]
fn a_run_with_faults_is_deterministic_and_a_bad_fault_is_refused_by_key() {
    let a = fly(&format!("lens-silt@{AT_S}+3"), 30.0).summary;
    let b = fly(&format!("lens-silt@{AT_S}+3"), 30.0).summary;
    assert_eq!(a, b);
    let world = World::load("tank-rectangle").unwrap();
    let mut cfg = RunConfig::default();
    let mut f = FaultSpec::parse("thruster-dead@5:index=1").unwrap();
    f.index = Some(7);
    cfg.faults.push(f);
    let e = run(&world, &cfg, 1, &mut |_| {}).unwrap_err().to_string();
    assert!(e.contains("faults[0]") && e.contains("not a thruster"), "{e}");
}
