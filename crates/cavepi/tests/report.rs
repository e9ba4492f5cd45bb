//! `cavepi report RUN_DIR`: the page of a `cavepi sim --mcap` run, read by headless Chromium
//! (tests/peers/chromium_page.py, through the DevTools protocol, in a private network
//! namespace with only `lo`): every image decodes and is drawn, every plot is there, the
//! numbers are summary.json's, nothing outside the page is loaded; the same folder gives the
//! same page; a vehicle's folder (only the record) gets its page from the record; bad folders
//! are errors that name the path.

mod common;

use common::{cavepi, BIN};
use serde_json::Value;
use std::path::Path;
use std::process::Command;

/// Chromium's reading of `page` (a machine without Chromium fails: scripts/test.sh installs
/// Debian's `chromium`).
fn chromium(page: &Path) -> Value {
    let python = cavepi_testkit::peer_python(
        env!("CARGO_MANIFEST_DIR"),
        "websockets, cv2",
        "websockets==17.4 opencv-python-headless",
    );
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/peers/chromium_page.py");
    let shot = page.with_extension("png");
    let o = Command::new("unshare")
        .args(["-rn", "sh", "-c", "ip link set lo up && exec \"$0\" \"$@\""])
        .arg(&python)
        .arg(&script)
        .arg(page)
        .arg(&shot)
        .output()
        .expect("run unshare (util-linux) for a private network namespace");
    let stdout = String::from_utf8_lossy(&o.stdout);
    let r: Value = serde_json::from_str(stdout.trim())
        .unwrap_or_else(|e| panic!("no report ({e}): {stdout}\n{}", String::from_utf8_lossy(&o.stderr)));
    assert_eq!(r["problems"], serde_json::json!([]), "{r}");
    assert!(o.status.success(), "{stdout}");
    r
}

fn images_all_drawn(r: &Value) -> usize {
    let images = r["dom"]["images"].as_array().unwrap();
    for im in images {
        assert_eq!(im["complete"], true, "{im}");
        assert!(im["width"].as_u64().unwrap() > 0 && im["height"].as_u64().unwrap() > 0, "a broken image: {im}");
        assert_eq!(im["data_uri"], true, "{im}");
        assert!(im["drawn_std"].as_f64().unwrap() > 5.0, "drawn blank in the screenshot: {im}");
    }
    assert_eq!(r["dom"]["external"], serde_json::json!([]), "the page refers outside itself: {r}");
    assert_eq!(r["dom"]["resources"], serde_json::json!([]), "the page loaded resources: {r}");
    assert_eq!(r["console_errors"], serde_json::json!([]), "{r}");
    images.len()
}

fn svg_ids(r: &Value) -> Vec<String> {
    let svgs = r["dom"]["svgs"].as_array().unwrap();
    for s in svgs {
        assert!(s["rect"][2].as_f64().unwrap() > 100.0, "{s}");
        assert!(s["drawn_std"].as_f64().unwrap() > 5.0, "a blank plot: {s}");
    }
    svgs.iter().map(|s| s["id"].as_str().unwrap().to_string()).collect()
}

#[test]
#[ignore = "peer: headless Chromium (Python driver); the test script runs it with --release -- --include-ignored"]
fn the_report_of_a_sim_run_renders_in_chromium_with_every_image_plot_and_number() {
    let dir = cavepi_testkit::temp_dir("report");
    let d = dir.to_str().unwrap();
    cavepi(&["sim", "--duration", "50", "--quiet", "--mcap", "--out", d]);
    let o = cavepi(&["report", d, "--frames", "8", "--quiet"]);
    assert!(String::from_utf8_lossy(&o.stdout).contains("report.html"));
    let page = dir.join("report.html");
    let html = std::fs::read(&page).unwrap();
    // the same folder, the same page
    let again = dir.join("again.html");
    cavepi(&["report", d, "--frames", "8", "--quiet", "--out", again.to_str().unwrap()]);
    assert!(std::fs::read(&again).unwrap() == html, "two reports of one folder differ");

    let r = chromium(&page);
    let dom = &r["dom"];
    assert!(dom["title"].as_str().unwrap().contains("world tank-rectangle"), "{}", dom["title"]);
    assert_eq!(dom["headings"], serde_json::json!(["numbers", "timeline", "events", "plots", "frames", "survey"]));
    // 8 key frames at half size, and trajectory.png
    let n = images_all_drawn(&r);
    assert_eq!(n, 9, "{dom}");
    let frames: Vec<&Value> =
        dom["images"].as_array().unwrap().iter().filter(|i| i["alt"].as_str().unwrap().starts_with("frame")).collect();
    assert_eq!(frames.len(), 8);
    for f in frames {
        assert_eq!((f["width"].as_u64(), f["height"].as_u64()), (Some(320), Some(240)), "{f}");
    }
    let ids = svg_ids(&r);
    for id in ["phases", "tracking", "depth", "psi", "plan"] {
        assert!(ids.iter().any(|i| i == id), "no {id} plot: {ids:?}");
    }
    // the numbers are summary.json's
    let summary: Value = serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap();
    let rows: Vec<(String, String)> = dom["summary"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| (r[0].as_str().unwrap().to_string(), r[1].as_str().unwrap().to_string()))
        .collect();
    let cell = |k: &str| rows.iter().find(|r| r.0 == k).map(|r| r.1.clone()).unwrap_or_else(|| panic!("no row {k}"));
    // to 3 decimals
    for (key, v) in [
        ("tracking_error_cm.mean", &summary["tracking_error_cm"]["mean"]),
        ("progress_m", &summary["progress_m"]),
        ("survey.truth.end_error_pct", &summary["survey"]["truth"]["end_error_pct"]),
    ] {
        let shown: f64 = cell(key).parse().unwrap_or_else(|_| panic!("{key}: {}", cell(key)));
        assert!((shown - v.as_f64().unwrap()).abs() <= 0.0005 + 1e-12, "{key}: {shown} against {v}");
    }
    assert_eq!(cell("perception_frames"), summary["perception_frames"].to_string());
    assert_eq!(cell("survey.stations"), summary["survey"]["stations"].to_string());
    assert_eq!(cell("world"), "tank-rectangle");
    // the phases as events, from the record
    let events: Vec<String> =
        dom["events"].as_array().unwrap().iter().map(|e| e[1].as_str().unwrap().to_string()).collect();
    assert!(events.iter().any(|e| e == "phase: follow"), "{events:?}");
    assert_eq!(events[0], "phase: disarmed", "{events:?}");
    let shot = &r["screenshot"];
    assert!(shot["height"].as_u64().unwrap() >= dom["page_height"].as_u64().unwrap(), "{shot}");
    assert!(shot["non_white_fraction"].as_f64().unwrap() > 0.1, "{shot}");

    // a vehicle's folder: the record only
    let vehicle = dir.join("vehicle");
    std::fs::create_dir_all(vehicle.join("dive")).unwrap();
    for f in std::fs::read_dir(dir.join("dive")).unwrap() {
        let f = f.unwrap();
        std::fs::copy(f.path(), vehicle.join("dive").join(f.file_name())).unwrap();
    }
    cavepi(&["report", vehicle.to_str().unwrap(), "--frames", "4", "--quiet"]);
    let r = chromium(&vehicle.join("report.html"));
    assert_eq!(images_all_drawn(&r), 4);
    let ids = svg_ids(&r);
    assert_eq!(ids, ["phases", "depth", "psi"], "{ids:?}");
    assert!(r["dom"]["title"].as_str().unwrap().starts_with("cavepi sim"), "{}", r["dom"]["title"]);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_folder_that_is_not_a_run_is_an_error_naming_it() {
    let dir = cavepi_testkit::temp_dir("report-bad");
    let fail = |args: &[&str]| {
        let o = Command::new(BIN).args(args).output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr).into_owned();
        assert!(!o.status.success(), "{args:?} succeeded");
        assert!(!err.contains("panicked"), "{err}");
        err
    };
    let d = dir.to_str().unwrap();
    assert!(fail(&["report", d]).contains("not a run folder"));
    let missing = dir.join("nothing-here");
    assert!(fail(&["report", missing.to_str().unwrap()]).contains("nothing-here"));
    std::fs::write(dir.join("summary.json"), "{ not json").unwrap();
    assert!(fail(&["report", d]).contains("summary.json: not JSON"));
    std::fs::write(dir.join("summary.json"), "{}").unwrap();
    std::fs::write(dir.join("samples.csv"), "t_s,depth_m\n0,1\n").unwrap();
    assert!(fail(&["report", d]).contains("no column `depth_target_m`"));
    std::fs::remove_file(dir.join("samples.csv")).unwrap();
    std::fs::create_dir_all(dir.join("dive")).unwrap();
    std::fs::write(dir.join("dive").join("dive_0.mcap"), "not an mcap").unwrap();
    let err = fail(&["report", d]);
    assert!(err.contains("dive_0.mcap: not an MCAP file"), "{err}");
    assert!(fail(&["report", d, "--frames", "500"]).contains("--frames 500"));
    assert!(!dir.join("report.html").exists());
    let _ = std::fs::remove_dir_all(&dir);
}
