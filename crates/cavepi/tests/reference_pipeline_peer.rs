//! Peer test of the whole deployed chain against the authors' pipeline rebuilt on OpenCV and
//! onnxruntime (`tests/peers/reference_pipeline.py`, a copy of
//! `../shared/peers/reference_pipeline.py`): the same model on the same rendered twin frames,
//! and our chain (our resize, normalisation, inference on either backend, compare-not-argmax
//! mask, resize back, Canny, Suzuki-Abe, sort, polyfit) gives the same contour count,
//! centroids and line endpoints within 1 px.
//!
//! Models: cavepi's redness colour classifier (a mask that follows the rope) and the tiny
//! DeepLabV3-MobileNetV3 fixture PyTorch exported (random weights: irregular masks).
//! Frames: 3 poses in each built-in world, 640x480 PNG.

use cavepi_core::messages::RgbImage;
use cavepi_eval::images::{load_rgb, save_rgb};
use cavepi_onnx::models::{colour_classifier, ColourRule};
use cavepi_onnx::{load_segmenter, stages, Backend, ChannelOrder, SegmenterConfig};
use cavepi_perception::contours::moments;
use cavepi_perception::pipeline::{sorted_edge_contours, summarise_mask, ContourConfig};
use cavepi_sim::sensors::SensorParams;
use cavepi_sim::world::{World, BUILTIN_WORLDS};
use std::path::{Path, PathBuf};
use std::process::Command;

fn frames(dir: &Path) -> Vec<(String, RgbImage)> {
    let cam = SensorParams::default().down_camera;
    let mut out = Vec::new();
    for (name, _) in BUILTIN_WORLDS {
        let w = World::load(name).unwrap();
        for (k, (frac, lateral, yaw_deg)) in
            [(0.1, 0.0, 0.0f64), (0.45, 0.12, 25.0), (0.8, -0.2, -60.0)].into_iter().enumerate()
        {
            let f =
                cavepi_sim::render::render_on_line(&w, &cam, frac, lateral, yaw_deg.to_radians(), Some(k as u64 + 3));
            let file = format!("{name}-{k}.png");
            save_rgb(&dir.join(&file), &f.image).unwrap();
            // what the peer reads back (PNG is lossless, so this equals f.image)
            out.push((file.clone(), load_rgb(&dir.join(&file)).unwrap()));
        }
    }
    out.sort_by(|a, b| a.0.cmp(&b.0)); // the script reads the folder in name order
    out
}

fn run_reference(python: &Path, model: &Path, images: &Path, json: &Path) -> serde_json::Value {
    let script = cavepi_testkit::workspace_root(env!("CARGO_MANIFEST_DIR")).join("tests/peers/reference_pipeline.py");
    let out = Command::new(python)
        .arg(&script)
        .arg("--model")
        .arg(model)
        .arg("--images")
        .arg(images)
        .args(["--repeat", "1", "--threads", "1", "--json"])
        .arg(json)
        .output()
        .expect("run reference_pipeline.py");
    assert!(out.status.success(), "reference pipeline failed: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&std::fs::read(json).unwrap()).expect("reference JSON")
}

fn near(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1.0
}

/// Compares our chain on `backend` with the reference's records; returns (frames, contours,
/// lines) compared.
///
/// tract's float arithmetic differs from onnxruntime's in the last bits, so with a random
/// network a pixel whose two logits (nearly) tie can fall the other way. Such frames are
/// checked for that cause (every pixel where tract's class differs from onnxruntime's has
/// |l1 - l0| < 1e-3 in onnxruntime's logits) and then left out of the geometric comparison,
/// which is about post-processing, not arithmetic.
fn compare(
    model: &Path,
    backend: Backend,
    frames: &[(String, RgbImage)],
    reference: &serde_json::Value,
) -> (usize, usize, usize) {
    let cfg1 = || SegmenterConfig { threads: Some(1), ..Default::default() };
    let seg =
        load_segmenter(model, backend, cfg1()).unwrap_or_else(|e| panic!("load {} on {backend}: {e}", model.display()));
    let ort = load_segmenter(model, Backend::OnnxRuntime, cfg1()).expect("load on onnxruntime");
    let records = reference["records"].as_array().unwrap();
    assert_eq!(records.len(), frames.len());
    let cfg = ContourConfig::default();
    let (mut n_frames, mut n_contours, mut n_lines) = (0, 0, 0);
    for ((name, frame), rec) in frames.iter().zip(records) {
        assert!(rec["image"].as_str().unwrap().ends_with(name.as_str()), "{name} vs {}", rec["image"]);
        let tag = format!("{} on {backend}, {name}", model.file_name().unwrap().to_string_lossy());
        let x = stages::preprocess(frame, seg.input_hw(), seg.config()).unwrap();
        let logits = seg.infer_logits(&x).unwrap();
        if backend != Backend::OnnxRuntime {
            let l_ort = ort.infer_logits(&x).unwrap();
            let plane = logits.len() / 2;
            let flips: Vec<f32> = (0..plane)
                .filter(|&i| (logits[plane + i] > logits[i]) != (l_ort[plane + i] > l_ort[i]))
                .map(|i| (l_ort[plane + i] - l_ort[i]).abs())
                .collect();
            if !flips.is_empty() {
                let worst = flips.iter().cloned().fold(0.0f32, f32::max);
                assert!(worst < 1e-3, "{tag}: {} pixels change class with margin up to {worst}", flips.len());
                eprintln!(
                    "{tag}: {} near-tie pixel(s) (margin <= {worst:e}) fall the other way; not compared",
                    flips.len()
                );
                continue;
            }
        }
        let mask = stages::logits_to_mask(&logits, seg.input_hw(), frame.width, frame.height);
        let ours = summarise_mask(&mask, &cfg);
        assert_eq!(ours.len() as u64, rec["contours"].as_u64().unwrap(), "{tag}: contour count");
        // lines: one per contour of >= 5 points, in the sorted order
        let lines = rec["lines"].as_array().unwrap();
        let our_lines: Vec<_> = ours.iter().filter_map(|c| c.segment).collect();
        assert_eq!(our_lines.len(), lines.len(), "{tag}: line count");
        for (o, t) in our_lines.iter().zip(lines) {
            let t: Vec<f64> = t.as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
            assert!(
                near(o.x1, t[0]) && near(o.y1, t[1]) && near(o.x2, t[2]) && near(o.y2, t[3]),
                "{tag}: line {o:?} vs {t:?}"
            );
        }
        // centroids: the reference keeps only contours enclosing area (m00 != 0)
        let raw = sorted_edge_contours(&mask, &cfg);
        let our_c: Vec<[f64; 2]> = raw
            .iter()
            .filter_map(|c| {
                let m = moments(c);
                (m.m00 != 0.0).then(|| [m.m10 / m.m00, m.m01 / m.m00])
            })
            .collect();
        let cents = rec["centroids"].as_array().unwrap();
        assert_eq!(our_c.len(), cents.len(), "{tag}: centroid count");
        for (o, t) in our_c.iter().zip(cents) {
            let (u, v) = (t[0].as_f64().unwrap(), t[1].as_f64().unwrap());
            assert!(near(o[0], u) && near(o[1], v), "{tag}: centroid {o:?} vs ({u}, {v})");
        }
        n_frames += 1;
        n_contours += ours.len();
        n_lines += lines.len();
    }
    (n_frames, n_contours, n_lines)
}

#[test]
#[ignore = "peer: the authors' pipeline in Python (OpenCV, onnxruntime); the test script runs it with --release -- --include-ignored"]
fn deployed_chain_matches_the_reference_pipeline_on_twin_frames() {
    let python = cavepi_testkit::peer_python(
        env!("CARGO_MANIFEST_DIR"),
        "cv2, numpy, onnxruntime",
        "numpy opencv-python-headless onnxruntime",
    );
    let dir = cavepi_testkit::temp_dir("reference-pipeline");
    let images = dir.join("frames");
    std::fs::create_dir_all(&images).unwrap();
    let frames = frames(&images);
    let redness = dir.join("redness.onnx");
    std::fs::write(&redness, colour_classifier(&ColourRule::redness(), [256, 256], ChannelOrder::Bgr)).unwrap();
    let tiny: PathBuf =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../cavepi-onnx/tests/fixtures/deeplabv3_mnv3l_w025_tiny.onnx");
    for model in [&redness, &tiny] {
        let reference = run_reference(&python, model, &images, &dir.join("reference.json"));
        for backend in [Backend::OnnxRuntime, Backend::Tract] {
            let (f, c, l) = compare(model, backend, &frames, &reference);
            eprintln!(
                "{} on {backend}: {f} of {} frames, {c} contours and {l} lines agree",
                model.display(),
                frames.len()
            );
            if backend == Backend::OnnxRuntime || model == &redness {
                assert_eq!(f, frames.len(), "every frame compared");
            } else {
                assert!(f + 3 >= frames.len(), "too many frames with near-tie flips: {f} of {}", frames.len());
            }
            if model == &redness {
                assert!(l >= frames.len(), "the redness model should find the rope in most frames ({l} lines)");
            }
        }
    }
}
