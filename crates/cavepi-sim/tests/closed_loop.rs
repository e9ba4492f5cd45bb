//! Closed-loop missions: the CavePI autonomy flying the twin.
//!
//! The short ones run in every `cargo test`; the long ones (a whole world) are ignored by
//! default and run by the test script with `--release -- --include-ignored`.

use cavepi_sim::runner::{run, Outcome, RunConfig};
use cavepi_sim::world::{World, WorldSpec};

fn fly(world: &str, cfg: &RunConfig, seed: u64) -> Outcome {
    let w = World::load(world).unwrap();
    run(&w, cfg, seed, &mut |_| {}).unwrap()
}

fn report(o: &Outcome) -> String {
    let s = &o.summary;
    format!(
        "{}: laps {} {:?}, progress {:.2}/{:.2} m, tracking mean {:.1} cm max {:.1}, depth mean {:.1} cm, lost {} ({:.1} s), collisions {}, completed {}",
        s.world, s.laps, s.lap_time_s, s.progress_m, s.line_length_m, s.tracking_error_cm.mean, s.tracking_error_cm.max,
        s.depth_error_cm.mean, s.line_lost_events, s.line_lost_time_s, s.collisions, s.completed
    )
}

/// The main job: one lap of the paper's tank with the paper's gains, in about the
/// paper's two minutes, without touching the floor or the walls.
#[test]
fn tank_rectangle_lap() {
    let cfg = RunConfig { stop_after_laps: Some(1), ..RunConfig::default() };
    let o = fly("tank-rectangle", &cfg, 1);
    let s = &o.summary;
    eprintln!("{}", report(&o));
    assert_eq!(s.laps, 1, "{}", report(&o));
    assert_eq!(s.collisions, 0, "{}", report(&o));
    assert!(s.completed);
    assert!((80.0..170.0).contains(&s.lap_time_s[0]), "lap {:?}", s.lap_time_s);
    assert!(s.tracking_error_cm.mean < 15.0 && s.tracking_error_cm.max < 40.0, "{}", report(&o));
    assert!(s.depth_error_cm.mean < 3.0, "{}", report(&o));
    assert_eq!(s.line_lost_events, 0);
    assert_eq!(s.stall_events, 0, "{}", report(&o));
    assert!(s.stalled_s == 0.0 && s.stalled_s.is_sign_positive(), "{}", s.stalled_s);
    // the paper's on-board estimator, re-aligned with the heading, agrees with the truth
    let a = &s.estimator_agreement_cm;
    assert!(a.n > 300 && a.heading_frame_mean < 2.5, "{a:?}");
    // with {N} fixed at the start it cannot be right after the corners
    assert!(a.paper_mean > a.heading_frame_mean, "{a:?}");
}

/// Same world, seed and config: the same summary, bit for bit (the runner leaves
/// wall_time_s at 0; the caller fills it in).
#[test]
fn deterministic_for_a_seed() {
    let cfg = RunConfig { duration_s: Some(30.0), ..RunConfig::default() };
    let a = serde_json::to_string(&fly("tank-rectangle", &cfg, 7).summary).unwrap();
    let b = serde_json::to_string(&fly("tank-rectangle", &cfg, 7).summary).unwrap();
    assert_eq!(a, b);
    // and the seed matters: the noise differs
    let c = serde_json::to_string(&fly("tank-rectangle", &cfg, 8).summary).unwrap();
    assert_ne!(a, c);
}

/// The renderer splits frames over threads; the result must not depend on how many.
#[test]
fn deterministic_across_thread_counts() {
    let cfg = RunConfig { duration_s: Some(20.0), ..RunConfig::default() };
    let on = |n: usize| {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(n).build().unwrap();
        pool.install(|| serde_json::to_string(&fly("tank-rectangle", &cfg, 3).summary).unwrap())
    };
    assert_eq!(on(1), on(3));
}

/// The compute latency is what makes corners overshoot: more latency, more error.
#[test]
#[ignore = "long: two 120 s tank missions; the test script runs it with --release -- --include-ignored"]
fn latency_worsens_tracking() {
    let base = RunConfig { duration_s: Some(120.0), ..RunConfig::default() };
    let slow = RunConfig { perception_latency_s: 1.5, ..base.clone() };
    let a = fly("tank-rectangle", &base, 2).summary;
    let b = fly("tank-rectangle", &slow, 2).summary;
    eprintln!("latency 0.275 s: {:.1} cm, 1.5 s: {:.1} cm", a.tracking_error_cm.mean, b.tracking_error_cm.mean);
    assert!(
        b.tracking_error_cm.mean > a.tracking_error_cm.mean,
        "{} vs {}",
        b.tracking_error_cm.mean,
        a.tracking_error_cm.mean
    );
}

fn follows(world: &str) {
    let o = fly(world, &RunConfig::default(), 1);
    eprintln!("{}", report(&o));
    let s = &o.summary;
    assert!(s.completed, "{}", report(&o));
    assert_eq!(s.collisions, 0, "{}", report(&o));
    assert!(s.tracking_error_cm.mean < 20.0, "{}", report(&o));
}

#[test]
#[ignore = "long: a whole mission; the test script runs it with --release -- --include-ignored"]
fn tank_slopes_lap() {
    follows("tank-slopes");
}

#[test]
#[ignore = "long: a whole mission; the test script runs it with --release -- --include-ignored"]
fn hexagon_lap() {
    follows("hexagon");
}

#[test]
#[ignore = "long: a whole mission; the test script runs it with --release -- --include-ignored"]
fn lawnmower_to_the_end() {
    follows("lawnmower");
}

#[test]
#[ignore = "long: a whole mission; the test script runs it with --release -- --include-ignored"]
fn spiral_to_the_end() {
    follows("spiral");
}

#[test]
#[ignore = "long: a whole mission; the test script runs it with --release -- --include-ignored"]
fn cave_grotto_to_the_end() {
    // the physical model in the dark, roots, moss and arrows beside the line
    follows("cave-grotto");
}

/// A gold line in open water: the red threshold never sees it, so the vehicle never starts
/// following; the contrast detector, which learns the line's colour at the start, follows it
/// for metres.
#[test]
#[ignore = "long: two missions of 150 s; the test script runs it with --release -- --include-ignored"]
fn a_gold_line_is_followed_by_the_contrast_detector_only() {
    let world = concat!(env!("CARGO_MANIFEST_DIR"), "/../../worlds/lines/spring-gold.toml");
    let base = RunConfig { duration_s: Some(150.0), ..RunConfig::default() };
    let red = fly(world, &base, 1);
    eprintln!("red: {}", report(&red));
    assert_eq!(red.summary.follow_start_s, None, "{}", report(&red));
    assert_eq!(red.summary.progress_m, 0.0, "{}", report(&red));
    let cfg = base.with_overrides(&["perception.classical=contrast".into()]).unwrap();
    let o = fly(world, &cfg, 1);
    eprintln!("contrast: {}", report(&o));
    assert!(o.summary.follow_start_s.is_some(), "{}", report(&o));
    assert!(o.summary.progress_m > 1.5, "{}", report(&o));
    assert_eq!(o.summary.collisions, 0, "{}", report(&o));
}

/// The gold zig-zag beside a yellow rope and moss strands, with our preset and the contrast
/// detector: by its learned colour alone the detector takes a dark moss strand for the line
/// (in daylight the gold line is darker than the sand, as the moss is) and gets a few metres;
/// following the line it is on (`perception.contrast.track_position`), it reaches the end.
#[test]
#[ignore = "long: two missions of up to 400 s; the test script runs it with --release -- --include-ignored"]
fn the_gold_line_is_followed_to_its_end_when_the_detector_follows_the_line_it_is_on() {
    use cavepi_autonomy::Preset;
    let world = concat!(env!("CARGO_MANIFEST_DIR"), "/../../worlds/lines/spring-gold.toml");
    let base = RunConfig::preset(Preset::Cavepi).with_overrides(&["perception.classical=contrast".into()]).unwrap();
    let colour = fly(world, &base, 1);
    eprintln!("learned colour only: {}", report(&colour));
    assert!(colour.summary.progress_m < 0.5 * colour.summary.line_length_m, "{}", report(&colour));
    let cfg = base.with_overrides(&["perception.contrast.track_position=true".into()]).unwrap();
    let o = fly(world, &cfg, 1);
    let s = &o.summary;
    eprintln!("following the line it is on: {}", report(&o));
    assert!(s.completed && s.progress_m >= 0.9 * s.line_length_m, "{}", report(&o));
    assert!(s.tracking_error_cm.mean < 10.0, "{}", report(&o));
    assert_eq!((s.collisions, s.stall_events), (0, 0), "{}", report(&o));
}

/// An open line that ends: the camera reaches its end, the line runs out of view and the
/// autopilot declares it lost. That last loss is the mission's end, not a line loss: it is
/// reported apart (`lost_after_line_end_s`) and `line_lost_events` stays 0.
#[test]
fn the_line_running_out_is_not_a_loss() {
    let spec = WorldSpec::from_toml(
        r#"
name = "short-line"
[water]
depth_m = 1.5
[floor]
kind = "flat"
[caveline]
points_m = [[0.5, 1.0], [3.0, 1.0]]
diameter_m = 0.02
color_rgb = [210, 30, 30]
[vehicle]
start_m = [0.9, 1.0, 0.1]
[mission]
target_depth_m = 0.35
duration_s = 200.0
"#,
        "short-line.toml",
    )
    .unwrap();
    let o = run(&World::new(spec), &RunConfig::default(), 1, &mut |_| {}).unwrap();
    let s = &o.summary;
    assert!(s.completed, "{}", report(&o));
    eprintln!("{}; lost after the line's end {:.2} s", report(&o), s.lost_after_line_end_s);
    assert!(s.lost_after_line_end_s > 0.0, "{}", report(&o));
    assert_eq!(s.line_lost_events, 0, "{}", report(&o));
    assert_eq!(s.line_lost_time_s, 0.0, "{}", report(&o));
    assert!(o.lost_intervals.is_empty() && o.lost_at.is_empty(), "{:?}", o.lost_intervals);
    // parked at the end for 5 s: not a stall, the mission is over
    assert_eq!(s.stall_events, 0, "{}", report(&o));
}
