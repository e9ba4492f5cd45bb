//! The ground-plane follower (`controller = "ours"`) flying the twin, against the paper's
//! controller on the same world and seed (docs/follower.md).

use cavepi_sim::runner::{run, ControllerKind, Outcome, RunConfig};
use cavepi_sim::world::{World, WorldSpec};

fn fly(w: &World, cfg: &RunConfig, seed: u64) -> Outcome {
    run(w, cfg, seed, &mut |_| {}).unwrap()
}

fn report(o: &Outcome) -> String {
    let s = &o.summary;
    format!(
        "laps {} {:?}, progress {:.2} m, tracking mean {:.2} cm p95 {:.2} max {:.2}, depth mean {:.2} cm, lost {}, collisions {}",
        s.laps,
        s.lap_time_s,
        s.progress_m,
        s.tracking_error_cm.mean,
        s.tracking_error_cm.p95,
        s.tracking_error_cm.max,
        s.depth_error_cm.mean,
        s.line_lost_events,
        s.collisions
    )
}

#[test]
fn controller_is_the_papers_by_default_and_set_by_overrides() {
    let c = RunConfig::default();
    assert_eq!(c.autonomy.controller, ControllerKind::Paper);
    let o = c
        .with_overrides(&["controller=ours".into(), "follower.lookahead_m=0.4".into(), "follower.max_r=500".into()])
        .unwrap();
    assert_eq!(o.autonomy.controller, ControllerKind::Ours);
    assert_eq!(o.autonomy.follower.lookahead_m, 0.4);
    assert_eq!(o.autonomy.follower.max_r, 500.0);
    assert!(c.with_overrides(&["controller=mine".into()]).is_err());
    assert!(c.with_overrides(&["follower.lookahed_m=0.4".into()]).is_err());
}

/// One lap of the paper's tank each: ours completes it without touching anything, in about
/// the paper's lap time, with a much smaller tracking error (measured: about -70 %).
#[test]
#[ignore = "long: two tank laps; the test script runs it with --release -- --include-ignored"]
fn ours_laps_the_tank_closer_to_the_line_than_the_papers() {
    let w = World::load("tank-rectangle").unwrap();
    let paper_cfg = RunConfig { stop_after_laps: Some(1), duration_s: Some(170.0), ..RunConfig::default() };
    let mut ours_cfg = paper_cfg.clone();
    ours_cfg.autonomy.controller = ControllerKind::Ours;
    let (p, o) = (fly(&w, &paper_cfg, 1), fly(&w, &ours_cfg, 1));
    eprintln!("paper: {}\nours:  {}", report(&p), report(&o));
    let (ps, os) = (&p.summary, &o.summary);
    assert_eq!(os.laps, 1, "{}", report(&o));
    assert_eq!(os.collisions, 0, "{}", report(&o));
    assert_eq!(os.line_lost_events, 0, "{}", report(&o));
    assert!(os.depth_error_cm.mean < 1.0, "{}", report(&o));
    assert!(os.tracking_error_cm.mean < 0.6 * ps.tracking_error_cm.mean, "ours {} paper {}", report(&o), report(&p));
    let (lo, lp) = (os.lap_time_s[0], ps.lap_time_s[0]);
    assert!((lo / lp - 1.0).abs() < 0.1, "lap ours {lo} s, paper {lp} s");
}

/// A 0.1 m/s current across the tank's long legs (east): the paper's controller, which
/// cannot sway and does nothing horizontally while the depth settles, is carried into the
/// wall; ours holds station over the line in the start-up phases and crabs into the current.
#[test]
#[ignore = "long: two 140 s missions (about 30 s in release); the test script runs it with --release -- --include-ignored"]
fn ours_laps_the_tank_in_a_cross_current_where_the_papers_does_not() {
    let mut spec = WorldSpec::load("tank-rectangle").unwrap();
    spec.water.current_mps = [0.0, 0.1, 0.0];
    let w = World::new(spec);
    let paper_cfg = RunConfig { duration_s: Some(140.0), ..RunConfig::default() };
    let mut ours_cfg = paper_cfg.clone();
    ours_cfg.autonomy.controller = ControllerKind::Ours;
    let (p, o) = (fly(&w, &paper_cfg, 1), fly(&w, &ours_cfg, 1));
    eprintln!("paper: {}\nours:  {}", report(&p), report(&o));
    assert_eq!(p.summary.laps, 0, "{}", report(&p));
    assert!(o.summary.laps >= 1, "{}", report(&o));
    assert!(o.summary.tracking_error_cm.mean < 0.5 * p.summary.tracking_error_cm.mean);
}
