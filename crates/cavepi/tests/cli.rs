//! The command line as a user meets it.

use std::process::Command;

fn cavepi() -> Command {
    Command::new(env!("CARGO_BIN_EXE_cavepi"))
}

fn tmp(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("cavepi-cli-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A world written by someone else, in the documented format, loads and runs.
#[test]
fn foreign_world_runs() {
    let dir = tmp("foreign");
    let world = dir.join("pool.toml");
    std::fs::write(
        &world,
        r#"
name = "someones-pool"
[water]
depth_m = 1.8
[floor]
kind = "heightmap"
origin_m = [0.0, 0.0]
cell_m = 2.0
depths_m = [[1.8, 1.7, 1.8], [1.7, 1.6, 1.7], [1.8, 1.7, 1.8]]
[[walls]]
kind = "segment"
from_m = [0.0, 3.5]
to_m = [4.0, 3.5]
[caveline]
points_m = [[0.5, 1.0], [3.5, 1.0, 1.5]]
diameter_m = 0.01
color_rgb = [230, 200, 40]
[vehicle]
start_m = [0.8, 1.0, 0.2]
[mission]
target_depth_m = 0.6
duration_s = 12.0
"#,
    )
    .unwrap();
    let out = dir.join("run");
    let st =
        cavepi().args(["sim", "--quiet", "--no-plots", "--world"]).arg(&world).arg("--out").arg(&out).output().unwrap();
    assert!(st.status.success(), "{}", String::from_utf8_lossy(&st.stderr));
    let summary: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["world"], "someones-pool");
    assert!(summary["sim_time_s"].as_f64().unwrap() > 11.9);
    for key in [
        "tracking_error_cm",
        "depth_error_cm",
        "line_lost_events",
        "progress_m",
        "laps",
        "lap_time_s",
        "collisions",
        "config",
    ] {
        assert!(summary.get(key).is_some(), "summary.json lacks {key}");
    }
    std::fs::remove_dir_all(&dir).ok();
}

/// A broken world file is refused with the file and the key named, and a non-zero exit.
#[test]
fn broken_world_names_the_key() {
    let dir = tmp("broken");
    let world = dir.join("bad.toml");
    std::fs::write(&world, "name = \"bad\"\n[water]\ndepth_m = 2.0\n[caveline]\npoints_m = [[0.0, 0.0], [1.0, 0.0]]\ndiameter_m = 0.9\n[vehicle]\nstart_m = [0.0, 0.0, 0.5]\n[mission]\ntarget_depth_m = 0.5\nduration_s = 10.0\n").unwrap();
    let st = cavepi().args(["sim", "--quiet", "--world"]).arg(&world).output().unwrap();
    assert!(!st.status.success());
    let err = String::from_utf8_lossy(&st.stderr);
    assert!(err.contains("bad.toml") && err.contains("caveline.diameter_m"), "{err}");
    let st = cavepi().args(["sim", "--world", "no-such-world"]).output().unwrap();
    assert!(!st.status.success());
    assert!(String::from_utf8_lossy(&st.stderr).contains("no built-in world"));
    let st = cavepi().args(["sim", "--set", "autopilot.heading_kq=1"]).output().unwrap();
    assert!(!st.status.success());
    assert!(String::from_utf8_lossy(&st.stderr).contains("heading_kq"));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn worlds_are_listed_and_shown() {
    let st = cavepi().arg("worlds").output().unwrap();
    let text = String::from_utf8_lossy(&st.stdout);
    for w in ["tank-rectangle", "tank-slopes", "hexagon", "lawnmower", "spiral"] {
        assert!(text.contains(w), "{text}");
        let shown = cavepi().args(["world", "show", w]).output().unwrap();
        assert!(shown.status.success());
        let body = String::from_utf8_lossy(&shown.stdout);
        assert!(body.contains(&format!("name = \"{w}\"")));
        // and it is the file shipped in worlds/
        let shipped = std::fs::read_to_string(format!("{}/../../worlds/{w}.toml", env!("CARGO_MANIFEST_DIR"))).unwrap();
        assert_eq!(body, shipped);
    }
}

/// The default config printed by `cavepi config` is a valid config file.
/// `--preset` names a whole autonomy; a partial `--config` file replaces only its keys.
#[test]
fn presets_are_printed_and_a_partial_file_goes_on_top() {
    let out = |args: &[&str]| {
        let st = cavepi().args(args).output().unwrap();
        assert!(st.status.success(), "{args:?}: {}", String::from_utf8_lossy(&st.stderr));
        String::from_utf8(st.stdout).unwrap()
    };
    let default = out(&["config"]);
    assert_eq!(default, out(&["config", "--preset", "paper"]), "paper is the default");
    let cavepi_toml = out(&["config", "--preset", "cavepi"]);
    let ours: toml::Table = toml::from_str(&cavepi_toml).unwrap();
    assert_eq!(ours["controller"].as_str(), Some("ours"));
    assert_eq!(ours["planner"]["select"].as_str(), Some("tracked"));
    assert_eq!(ours["perception"]["contours"]["min_region_frac"].as_float(), Some(0.2));
    let paper: toml::Table = toml::from_str(&default).unwrap();
    assert_eq!(paper["controller"].as_str(), Some("paper"));
    let st = cavepi().args(["config", "--preset", "best"]).output().unwrap();
    assert!(!st.status.success());
    let e = String::from_utf8_lossy(&st.stderr);
    assert!(e.contains("paper") && e.contains("cavepi"), "{e}");

    // a file with two keys over the cavepi preset: the run echoes both and keeps the preset's
    let dir = tmp("preset");
    let f = dir.join("part.toml");
    std::fs::write(&f, "perception_rate_hz = 2.0\n[autopilot]\nheading_kd = 0.5\n").unwrap();
    let run = dir.join("run");
    let st = cavepi()
        .args(["sim", "--quiet", "--no-plots", "--duration", "3", "--preset", "cavepi", "--config"])
        .arg(&f)
        .arg("--out")
        .arg(&run)
        .output()
        .unwrap();
    assert!(st.status.success(), "{}", String::from_utf8_lossy(&st.stderr));
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("summary.json")).unwrap()).unwrap();
    let c = &summary["config"];
    assert_eq!((c["perception_rate_hz"].as_f64(), c["autopilot"]["heading_kd"].as_f64()), (Some(2.0), Some(0.5)));
    assert_eq!(c["controller"], "ours");
    assert_eq!(c["planner"]["select"], "tracked");
    std::fs::write(&f, "[planner]\nselekt = \"tracked\"\n").unwrap();
    let st = cavepi().args(["sim", "--quiet", "--config"]).arg(&f).output().unwrap();
    assert!(!st.status.success());
    let e = String::from_utf8_lossy(&st.stderr);
    assert!(e.contains("part.toml") && e.contains("selekt"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn config_round_trips() {
    let dir = tmp("config");
    let st = cavepi().arg("config").output().unwrap();
    assert!(st.status.success());
    let f = dir.join("c.toml");
    std::fs::write(&f, &st.stdout).unwrap();
    let out = dir.join("run");
    let st = cavepi()
        .args(["sim", "--quiet", "--no-plots", "--duration", "3", "--config"])
        .arg(&f)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(st.status.success(), "{}", String::from_utf8_lossy(&st.stderr));
    std::fs::remove_dir_all(&dir).ok();
}
