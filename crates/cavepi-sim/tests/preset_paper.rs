//! `--preset paper` is the default mission as it has always flown: the built-in default world
//! (`tank-rectangle`), seed 1, the paper's configuration gives `summary.json` byte for byte as
//! the stored copy, apart from `wall_time_s`. A change that moves any number of the paper's
//! mission fails here; a change made on purpose replaces the stored copy
//! (`cavepi sim --preset paper --out DIR`, then copy `DIR/summary.json`) and says why.

use cavepi_sim::runner::{run, Preset, RunConfig};
use cavepi_sim::world::World;

const STORED: &str = include_str!("data/default-mission-summary.json");

#[test]
fn the_paper_preset_reproduces_the_stored_default_mission() {
    let world = World::load("tank-rectangle").unwrap();
    let cfg = RunConfig::preset(Preset::Paper);
    assert_eq!(cfg, RunConfig::default(), "the paper's preset is every part's defaults");
    let out = run(&world, &cfg, 1, &mut |_| {}).unwrap();
    let stored: serde_json::Value = serde_json::from_str(STORED).unwrap();
    // what `cavepi sim` adds: the wall time and the detector's description
    let mut got = serde_json::to_value(&out.summary).unwrap();
    got["wall_time_s"] = stored["wall_time_s"].clone();
    got["perception"] = serde_json::Value::String(cfg.autonomy.perception.classical_detector().describe());
    let text = serde_json::to_string_pretty(&got).unwrap() + "\n";
    if text != STORED {
        let (a, b): (Vec<&str>, Vec<&str>) = (STORED.lines().collect(), text.lines().collect());
        let diff: Vec<String> =
            a.iter().zip(&b).filter(|(x, y)| x != y).take(20).map(|(x, y)| format!("stored {x}\n   now {y}")).collect();
        panic!("summary.json differs from the stored copy ({} vs {} lines):\n{}", a.len(), b.len(), diff.join("\n"));
    }
}
