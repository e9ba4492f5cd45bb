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
