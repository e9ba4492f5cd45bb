//! The tuner's bookkeeping on a tiny sweep: shards merge into the one-run result.

use cavepi_sim::runner::RunConfig;
use cavepi_sim::tune::{merge, parse_grid, rows, run_sweep, Loop, TuneSpec};

fn tiny() -> TuneSpec {
    let mut base = RunConfig { duration_s: Some(25.0), ..RunConfig::default() };
    base.sensors.down_camera.width_px = 160;
    base.sensors.down_camera.height_px = 120;
    let mut pairs = parse_grid(Loop::Heading, "kp=1,3.4;kd=0.9").unwrap();
    pairs.extend(parse_grid(Loop::Depth, "kp=600;kd=50").unwrap());
    TuneSpec { world: "tank-rectangle".into(), seeds: vec![1, 2], pairs, base, metric: "progress_m".into() }
}

#[test]
fn shards_merge_to_the_single_run() {
    let spec = tiny();
    let count = std::sync::atomic::AtomicUsize::new(0);
    let tick = || {
        count.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    };
    let whole = run_sweep(&spec, None, &tick).unwrap();
    assert_eq!(whole.jobs.len(), 6);
    assert_eq!(count.load(std::sync::atomic::Ordering::Relaxed), 6);
    let a = run_sweep(&spec, Some((0, 2)), &|| {}).unwrap();
    let b = run_sweep(&spec, Some((1, 2)), &|| {}).unwrap();
    assert_eq!(a.jobs.len() + b.jobs.len(), 6);
    // through JSON, as shards travel between machines
    let a: cavepi_sim::tune::TuneReport = serde_json::from_str(&serde_json::to_string(&a).unwrap()).unwrap();
    let merged = merge(&[b.clone(), a.clone()]).unwrap();
    assert_eq!(merged, whole);
    assert_eq!(rows(&merged), rows(&whole));
    // a missing shard is an error, not a silently smaller table
    assert!(merge(&[a]).unwrap_err().to_string().contains("missing"));
    // shards of another sweep do not mix
    let mut other = tiny();
    other.seeds = vec![5, 6];
    let c = run_sweep(&other, Some((0, 2)), &|| {}).unwrap();
    assert!(merge(&[b, c]).unwrap_err().to_string().contains("different sweeps"));
}

/// Regression: serde_json parsed 0.9032258064516129 (a thruster-curve point) back as
/// ...128 without its `float_roundtrip` feature, so a shard read from disk never matched
/// its sweep.
#[test]
fn spec_round_trips_through_json_bit_for_bit() {
    let spec = tiny();
    let back: TuneSpec = serde_json::from_str(&serde_json::to_string(&spec).unwrap()).unwrap();
    assert_eq!(spec, back);
}
