//! The dive's cave survey: `cavepi sim` writes survey.svx and survey.csv; Survex's own
//! `cavern` (Debian package `survex`) must accept the file with warnings as errors, and the
//! station positions in the `.3d` file it writes, read back with `dump3d`, must be the run's
//! estimates. On the built-in cave the survey ends within 3 % of the distance travelled.
//! `cavepi survey RECORD` makes the same survey from the dive record.

mod common;

use common::{cavepi, BIN};
use serde_json::Value;
use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;

/// A Survex program; a machine without Survex fails the test (README: the test script
/// installs the `survex` package).
fn survex(program: &str, dir: &Path, args: &[&str]) -> String {
    let o = Command::new(program).current_dir(dir).args(args).output().unwrap_or_else(|e| {
        panic!("cannot run Survex's `{program}` ({e}): install the Debian package `survex` (scripts/test.sh does)")
    });
    assert!(
        o.status.success(),
        "{program} {args:?} failed\n{}\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// survey.csv's stations: (n, e, depth) by number.
fn stations(dir: &Path) -> Vec<[f64; 3]> {
    let csv = std::fs::read_to_string(dir.join("survey.csv")).unwrap();
    let mut lines = csv.lines();
    let head: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = |n: &str| head.iter().position(|h| *h == n).unwrap();
    let (n, e, d) = (col("n_m"), col("e_m"), col("depth_m"));
    lines
        .map(|l| {
            let f: Vec<f64> = l.split(',').map(|x| x.parse().unwrap()).collect();
            [f[n], f[e], f[d]]
        })
        .collect()
}

/// Runs cavern on survey.svx (warnings are errors) and reads the station positions of the
/// `.3d` it writes with dump3d: station number -> (east, north, up).
fn cavern_positions(dir: &Path) -> BTreeMap<usize, [f64; 3]> {
    let log = survex("cavern", dir, &["-q", "-w", "survey.svx"]);
    assert!(!log.to_lowercase().contains("warning"), "cavern warned:\n{log}");
    let dump = survex("dump3d", dir, &["survey.3d"]);
    let mut out = BTreeMap::new();
    for l in dump.lines().filter(|l| l.starts_with("NODE ")) {
        // NODE 18.28 18.04 -22.75 [cave_grotto.14] UNDERGROUND
        let f: Vec<&str> = l.split_whitespace().collect();
        let name = f[4].trim_matches(|c| c == '[' || c == ']');
        let k: usize = name.rsplit('.').next().unwrap().parse().unwrap();
        out.insert(k, [f[1].parse().unwrap(), f[2].parse().unwrap(), f[3].parse().unwrap()]);
    }
    out
}

/// cavern's station positions are the survey's estimates (to the file's mm rounding).
fn cavern_agrees(dir: &Path) {
    let ours = stations(dir);
    let theirs = cavern_positions(dir);
    assert_eq!(theirs.len(), ours.len(), "cavern has {} stations, survey.csv {}", theirs.len(), ours.len());
    for (k, [n, e, d]) in ours.iter().enumerate() {
        let [x, y, z] = theirs[&k];
        // dump3d prints cm; each leg rounds to the mm (tape up, compass to 0.1 deg), so the
        // difference grows along the survey
        let tol = 0.0051 + 0.002 * k as f64;
        assert!((x - e).abs() < tol && (y - n).abs() < tol, "station {k}: cavern ({x}, {y}), survey ({e}, {n})");
        assert!((z + d).abs() < 0.0051 + 0.0005, "station {k}: cavern up {z}, survey depth {d}");
    }
}

fn summary(dir: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap()
}

#[test]
#[ignore = "long: the whole built-in cave (about 2 minutes); the test script runs it with --release -- --include-ignored"]
fn the_survey_of_the_built_in_cave_is_within_3_percent_and_cavern_accepts_it() {
    let dir = cavepi_testkit::temp_dir("survey-cave");
    let out = dir.join("run");
    let run = cavepi(&[
        "sim",
        "--world",
        "cave-grotto",
        "--preset",
        "cavepi",
        "--no-plots",
        "--quiet",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(String::from_utf8_lossy(&run.stdout).contains("survey (survey.svx)"));
    let s = summary(&out);
    let sv = &s["survey"];
    let t = &sv["truth"];
    let pct = t["end_error_pct"].as_f64().unwrap();
    let travelled = t["true_length_m"].as_f64().unwrap();
    assert!(travelled > 25.0, "the mission travelled only {travelled} m: {s}");
    assert!(pct <= 3.0, "the survey ends {pct} % of {travelled} m off the truth: {sv}");
    assert_eq!(sv["config"]["distance"], "visual");
    let v = &sv["visual"];
    let (measured, bridged) = (v["visual"].as_u64().unwrap(), v["bridged"].as_u64().unwrap());
    assert!(measured > bridged, "the camera measured {measured} intervals, the surge model bridged {bridged}");
    cavern_agrees(&out);
}

/// The tank's floor is tiles: one tile off correlates almost as well as the true shift, and
/// only the bound on how far the floor can move between two frames keeps the survey's length
/// near the distance travelled.
#[test]
#[ignore = "long: two 120 s missions; the test script runs it with --release -- --include-ignored"]
fn on_the_tanks_tiled_floor_the_survey_does_not_jump_a_tile() {
    let dir = cavepi_testkit::temp_dir("survey-tiles");
    let length = |max_speed: &str| -> (f64, f64, Value) {
        let out = dir.join(max_speed);
        let set = format!("survey.max_speed_mps={max_speed}");
        cavepi(&["sim", "--duration", "120", "--no-plots", "--quiet", "--set", &set, "--out", out.to_str().unwrap()]);
        let sv = summary(&out)["survey"].clone();
        (sv["length_m"].as_f64().unwrap(), sv["truth"]["true_length_m"].as_f64().unwrap(), sv)
    };
    let (bounded, travelled, sv) = length("0.5");
    assert!(travelled > 5.0, "{sv}");
    assert!((0.9..=1.12).contains(&(bounded / travelled)), "{bounded} m surveyed for {travelled} m travelled: {sv}");
    assert!(sv["truth"]["max_station_error_m"].as_f64().unwrap() < 0.4, "{sv}");
    let (free, _, sv) = length("1000");
    assert!(free / travelled > 1.3, "without the bound: {free} m surveyed for {travelled} m travelled: {sv}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// The survey from a record with lossless frames is the one the mission made while it ran;
/// with the surge model instead of the camera, another survey that cavern also accepts.
#[test]
#[ignore = "peer: Survex's cavern and dump3d; the test script runs it with --release -- --include-ignored"]
fn a_record_gives_the_survey_the_mission_made_and_cavern_reads_it() {
    let dir = cavepi_testkit::temp_dir("survey-record");
    let out = dir.join("run");
    let o = out.to_str().unwrap();
    cavepi(&[
        "sim",
        "--world",
        "cave-grotto",
        "--duration",
        "70",
        "--no-plots",
        "--quiet",
        "--mcap",
        "--mcap-frames",
        "png",
        "--out",
        o,
    ]);
    let live = stations(&out);
    assert!(live.len() >= 3, "{live:?}");
    cavern_agrees(&out);

    let again = dir.join("from-record");
    cavepi(&["survey", "--quiet", out.join("dive").to_str().unwrap(), "--out", again.to_str().unwrap()]);
    assert_eq!(stations(&again), live);
    let svx = |d: &Path| -> Vec<String> {
        let t = std::fs::read_to_string(d.join("survey.svx")).unwrap();
        t.lines().filter(|l| !l.starts_with(';')).map(String::from).collect()
    };
    let name_free = |v: Vec<String>| -> Vec<String> {
        v.into_iter().filter(|l| !l.starts_with("*begin") && !l.starts_with("*end")).collect()
    };
    assert_eq!(name_free(svx(&again)), name_free(svx(&out)));
    let j: Value = serde_json::from_str(&std::fs::read_to_string(again.join("survey.json")).unwrap()).unwrap();
    assert!(j["truth"]["end_error_m"].as_f64().unwrap() < 0.5, "{j}");

    let surge = dir.join("surge");
    cavepi(&[
        "survey",
        "--quiet",
        out.join("dive").to_str().unwrap(),
        "--set",
        "survey.distance=surge-model",
        "--out",
        surge.to_str().unwrap(),
    ]);
    assert_ne!(stations(&surge), live);
    cavern_agrees(&surge);
}

#[test]
fn bad_survey_settings_and_inputs_are_named() {
    let dir = cavepi_testkit::temp_dir("survey-bad");
    let o = Command::new(BIN)
        .args(["sim", "--duration", "5", "--no-plots", "--quiet", "--set", "survey.leg_max_m=0", "--out"])
        .arg(dir.join("a"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("survey.leg_max_m"), "{err}");
    let o = Command::new(BIN)
        .args(["sim", "--duration", "5", "--no-plots", "--quiet", "--set", "survey.distance=sonar", "--out"])
        .arg(dir.join("b"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("survey.distance"), "{err}");
    let o = Command::new(BIN)
        .args(["sim", "--duration", "5", "--no-plots", "--quiet", "--set", "survey.max_speed_mps=-1", "--out"])
        .arg(dir.join("c"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("survey.max_speed_mps"), "{err}");
    let o = Command::new(BIN).args(["survey"]).arg(dir.join("nothing-here")).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("nothing-here"), "{err}");
}
