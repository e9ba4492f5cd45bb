//! Peer test on masks the twin itself renders: our Canny + Suzuki-Abe + line-fit stage
//! (cavepi-perception, the deployed chain) against OpenCV and numpy on the same masks.
//!
//! Frames come from every built-in world at poses along its line (on the line, off it,
//! turned), each as the renderer's true rope mask and as the classical segmenter's mask of
//! the noisy image. OpenCV runs `tests/peers/opencv_contours.py`.

use cavepi_core::frames::{Euler, Vec3};
use cavepi_core::messages::GrayImage;
use cavepi_sim::render::{render, CameraPose, Shading};
use cavepi_sim::sensors::SensorParams;
use cavepi_sim::world::{World, BUILTIN_WORLDS};
use std::process::Command;

fn write_pgm(path: &std::path::Path, img: &GrayImage) {
    let mut bytes = format!("P5\n{} {}\n255\n", img.width, img.height).into_bytes();
    bytes.extend_from_slice(&img.data);
    std::fs::write(path, bytes).unwrap();
}

fn twin_masks() -> Vec<(String, GrayImage)> {
    let sp = SensorParams::default();
    let cam = sp.down_camera.pinhole();
    let mut out = Vec::new();
    for (name, _) in BUILTIN_WORLDS {
        let w = World::load(name).unwrap();
        let len = w.caveline.length_m();
        let depth = w.spec.mission.target_depth_m;
        for (k, (frac, lateral_m, yaw_off_deg)) in
            [(0.05, 0.0, 0.0f64), (0.3, 0.15, 20.0), (0.55, -0.25, -35.0), (0.8, 0.05, 80.0)].into_iter().enumerate()
        {
            let s = frac * len;
            let p = w.caveline.point_at(s);
            let q = w.caveline.point_at(s + 0.05);
            let yaw = (q[1] - p[1]).atan2(q[0] - p[0]) + yaw_off_deg.to_radians();
            let att = Euler::new(0.02 * k as f64, -0.03, yaw);
            let r = att.rot_body_to_ned();
            let pos = Vec3::new(p[0], p[1], depth) + r * Vec3::new(0.0, lateral_m, 0.0);
            let pose = CameraPose { pos_ned_m: pos + r * Vec3::from(sp.down_camera.pos_body_m), rot_opt_to_ned: r };
            let fr = render(&w, &cam, &pose, &Shading::default(), Some(17 + k as u64));
            let seg = cavepi_perception::rope::rope_mask(&fr.image, &Default::default());
            out.push((format!("{name}-{k}-true.pgm"), fr.rope_mask));
            out.push((format!("{name}-{k}-seg.pgm"), seg));
        }
    }
    out
}

#[test]
#[ignore = "peer: OpenCV (Python); the test script runs it with --release -- --include-ignored"]
fn deployed_chain_matches_opencv_on_twin_masks() {
    let python = cavepi_testkit::peer_python(env!("CARGO_MANIFEST_DIR"), "cv2, numpy", "numpy opencv-python-headless");
    let dir = cavepi_testkit::temp_dir("twin-masks");
    let masks = twin_masks();
    for (name, m) in &masks {
        write_pgm(&dir.join(name), m);
    }
    let script = cavepi_testkit::workspace_root(env!("CARGO_MANIFEST_DIR")).join("tests/peers/opencv_contours.py");
    let out = Command::new(&python).arg(&script).arg(&dir).output().expect("run the OpenCV peer");
    assert!(out.status.success(), "peer failed: {}", String::from_utf8_lossy(&out.stderr));
    let doc: serde_json::Value = serde_json::from_slice(&out.stdout).expect("peer JSON");
    let images = doc["images"].as_array().unwrap();
    assert_eq!(images.len(), masks.len());
    let mut sorted = masks.clone();
    sorted.sort_by(|a, b| a.0.cmp(&b.0)); // the script reads the folder in name order
    let (mut contours, mut with_line) = (0, 0);
    for ((name, mask), img) in sorted.iter().zip(images) {
        let ours = cavepi_perception::pipeline::summarise_mask(mask, &Default::default());
        let theirs = img["contours"].as_array().unwrap();
        assert_eq!(ours.len(), theirs.len(), "{name}: contour count");
        for (o, t) in ours.iter().zip(theirs) {
            let bbox: Vec<i32> = t["bbox"].as_array().unwrap().iter().map(|v| v.as_i64().unwrap() as i32).collect();
            assert_eq!(o.bbox_px.to_vec(), bbox, "{name}: bounding box");
            let c = if t["centroid_moments"].is_null() { &t["centroid_mean"] } else { &t["centroid_moments"] };
            let (cu, cv) = (c[0].as_f64().unwrap(), c[1].as_f64().unwrap());
            assert!(
                (o.centroid_px[0] - cu).abs() <= 1.0 && (o.centroid_px[1] - cv).abs() <= 1.0,
                "{name}: centroid {:?} vs ({cu}, {cv})",
                o.centroid_px
            );
            match (o.segment, t["line"].as_array()) {
                (Some(s), Some(l)) => {
                    let l: Vec<f64> = l.iter().map(|v| v.as_f64().unwrap()).collect();
                    for (a, b) in [s.x1, s.y1, s.x2, s.y2].iter().zip(&l) {
                        assert!((a - b).abs() <= 1.0, "{name}: segment {s:?} vs {l:?}");
                    }
                    with_line += 1;
                }
                (None, None) => {}
                (a, b) => panic!("{name}: one side fitted a line and the other did not: {a:?} vs {b:?}"),
            }
            contours += 1;
        }
    }
    eprintln!(
        "{} twin masks, {contours} contours, {with_line} line fits: all agree with OpenCV {}",
        masks.len(),
        doc["versions"]["opencv"]
    );
    assert!(contours > 40 && with_line > 20, "too little to compare: {contours} contours");
    std::fs::remove_dir_all(&dir).ok();
}
