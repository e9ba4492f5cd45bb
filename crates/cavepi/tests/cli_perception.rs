//! The perception verbs end to end through the binary: `detect` on images, folders and a
//! video (ffmpeg from the imageio-ffmpeg peer package), `eval-seg` on rendered image/mask
//! pairs, `bench` side by side with the authors' Python pipeline, `sim --perception onnx:`
//! with a network in the closed loop, and the errors bad models and inputs must give
//! (a message and a non-zero exit, never a panic).

use cavepi_eval::images::{load_gray, save_gray, save_rgb};
use cavepi_sim::sensors::SensorParams;
use cavepi_sim::world::World;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn cavepi(python: Option<&Path>, args: &[&str]) -> Output {
    let mut c = Command::new(env!("CARGO_BIN_EXE_cavepi"));
    c.args(args);
    if let Some(p) = python {
        c.env("CAVEPI_PYTHON", p);
    }
    c.output().expect("run cavepi")
}

fn ok(o: &Output) -> String {
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "cavepi failed ({}): {err}", o.status);
    String::from_utf8_lossy(&o.stdout).to_string()
}

/// A failed run with a message and no panic; returns stderr.
fn fails(o: &Output) -> String {
    let err = String::from_utf8_lossy(&o.stderr).to_string();
    assert!(!o.status.success(), "expected a failure, got success: {}", String::from_utf8_lossy(&o.stdout));
    assert!(!err.contains("panicked"), "panicked: {err}");
    assert!(err.contains("error"), "no error message: {err}");
    err
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// `n` down-camera frames (and their true masks) over the default world's line.
fn rendered(dir: &Path, n: usize, masks: bool) -> Vec<PathBuf> {
    let w = World::load("tank-rectangle").unwrap();
    let cam = SensorParams::default().down_camera;
    let (img_dir, mask_dir) =
        if masks { (dir.join("images"), dir.join("masks")) } else { (dir.to_path_buf(), dir.into()) };
    std::fs::create_dir_all(&img_dir).unwrap();
    std::fs::create_dir_all(&mask_dir).unwrap();
    (0..n)
        .map(|k| {
            let f = cavepi_sim::render::render_on_line(
                &w,
                &cam,
                (k as f64 + 0.4) / n as f64,
                0.03 * k as f64,
                0.3,
                Some(k as u64),
            );
            let p = img_dir.join(format!("{k:06}.png"));
            save_rgb(&p, &f.image).unwrap();
            if masks {
                save_gray(&mask_dir.join(format!("{k:06}.png")), &f.rope_mask).unwrap();
            }
            p
        })
        .collect()
}

fn redness_model(dir: &Path) -> PathBuf {
    let m = dir.join("redness.onnx");
    ok(&cavepi(None, &["colour-model", "--out", s(&m)]));
    m
}

fn tiny_model() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../cavepi-onnx/tests/fixtures/deeplabv3_mnv3l_w025_tiny.onnx")
}

fn lines(p: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(p).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect()
}

#[test]
fn detect_writes_masks_overlays_and_one_json_line_per_frame() {
    let dir = cavepi_testkit::temp_dir("cli-detect");
    let frames = dir.join("frames");
    rendered(&frames, 3, false);
    let model = redness_model(&dir);
    let out = dir.join("out");
    let text = ok(&cavepi(None, &["detect", s(&frames), "--model", s(&model), "--out", s(&out), "-q"]));
    assert!(text.contains("3 frames") && text.contains("peak memory"), "{text}");
    let recs = lines(&out.join("detections.jsonl"));
    assert_eq!(recs.len(), 3);
    for (k, r) in recs.iter().enumerate() {
        assert_eq!(r["image"], format!("{k:06}"));
        assert_eq!(r["frame"], k);
        assert!(["straight", "turn", "lost"].contains(&r["state"].as_str().unwrap()), "{r}");
        assert!(r["latency_ms"]["total"].as_f64().unwrap() > 0.0);
        assert!(r["latency_ms"]["inference"].as_f64().unwrap() > 0.0);
        let m = load_gray(&out.join(format!("masks/{k:06}.png"))).unwrap();
        assert_eq!((m.width, m.height), (640, 480));
        assert!(m.data.contains(&255), "the rope is in the mask");
        assert!(out.join(format!("overlays/{k:06}.png")).is_file());
    }
    assert!(recs.iter().filter(|r| r["line_seen"] == true).count() >= 2, "{recs:?}");
    let seen = recs.iter().find(|r| r["line_seen"] == true).unwrap();
    assert!(seen["psi_deg"].is_number() && seen["waypoint_px"].is_array() && seen["contours"].is_array());

    // the classical detector on one file, deployed planner, no images
    let out2 = dir.join("out2");
    let one = frames.join("000001.png");
    ok(&cavepi(
        None,
        &["detect", s(&one), "--classical", "--planner", "deployed", "--no-images", "--out", s(&out2), "-q"],
    ));
    assert_eq!(lines(&out2.join("detections.jsonl")).len(), 1);
    assert!(!out2.join("masks").exists());
    // the region filter: only the largest region is left at a fraction of 1; out of range refused
    let out3 = dir.join("out3");
    let args = ["detect", s(&one), "--classical", "--no-images", "--min-region-frac", "1", "--out", s(&out3), "-q"];
    ok(&cavepi(None, &args));
    let rec = &lines(&out3.join("detections.jsonl"))[0];
    assert_eq!(rec["regions"], 1, "{rec}");
    let e = fails(&cavepi(None, &["detect", s(&one), "--classical", "--min-region-frac", "1.5", "--out", s(&out3)]));
    assert!(e.contains("--min-region-frac 1.5"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
#[ignore = "peer: imageio-ffmpeg (Python); the test script runs it with --release -- --include-ignored"]
fn detect_reads_a_video_through_ffmpeg() {
    let python = cavepi_testkit::peer_python(env!("CARGO_MANIFEST_DIR"), "imageio_ffmpeg", "imageio-ffmpeg");
    let o = Command::new(&python)
        .args(["-c", "import imageio_ffmpeg; print(imageio_ffmpeg.get_ffmpeg_exe())"])
        .output()
        .unwrap();
    let ffmpeg = String::from_utf8_lossy(&o.stdout).trim().to_string();
    let dir = cavepi_testkit::temp_dir("cli-video");
    let frames = dir.join("frames");
    rendered(&frames, 5, false);
    let video = dir.join("dive.mp4");
    let enc = Command::new(&ffmpeg)
        .args(["-hide_banner", "-loglevel", "error", "-framerate", "5", "-i"])
        .arg(frames.join("%06d.png"))
        .args(["-c:v", "libx264", "-crf", "12", "-pix_fmt", "yuv444p"])
        .arg(&video)
        .output()
        .unwrap();
    assert!(enc.status.success(), "ffmpeg: {}", String::from_utf8_lossy(&enc.stderr));
    let out = dir.join("out");
    // ffmpeg found through $CAVEPI_PYTHON's imageio-ffmpeg, as on a machine without ffmpeg on PATH
    let text = ok(&cavepi(Some(&python), &["detect", s(&video), "--classical", "--out", s(&out), "-q"]));
    assert!(text.contains("5 frames"), "{text}");
    let recs = lines(&out.join("detections.jsonl"));
    assert_eq!(recs.len(), 5);
    assert_eq!(recs[4]["image"], "dive_000004");
    assert!(recs.iter().filter(|r| r["line_seen"] == true).count() >= 4, "{recs:?}");
    // a file with no video stream
    let bad = dir.join("bad.mp4");
    std::fs::write(&bad, b"not a video at all").unwrap();
    let err = fails(&cavepi(Some(&python), &["detect", s(&bad), "--classical", "--out", s(&out)]));
    assert!(err.contains("bad.mp4"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn eval_seg_scores_detectors_on_image_mask_pairs() {
    let dir = cavepi_testkit::temp_dir("cli-eval-seg");
    let data = dir.join("data");
    rendered(&data, 4, true);
    let out = dir.join("out");
    let text = ok(&cavepi(None, &["eval-seg", "--classical", "--data", s(&data), "--out", s(&out), "-q"]));
    assert!(text.contains("| images |"), "{text}");
    let j: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("eval-seg.json")).unwrap()).unwrap();
    assert_eq!(j["images"], 4);
    assert_eq!(j["pixels"], 4 * 640 * 480);
    let iou = j["iou_caveline"].as_f64().unwrap();
    assert!(iou > 0.6 && iou < 1.0, "classical IoU on the clean tank {iou}");
    let miou = j["miou"].as_f64().unwrap();
    assert!((miou - 0.5 * (iou + j["iou_background"].as_f64().unwrap())).abs() < 1e-12);
    let csv = std::fs::read_to_string(out.join("eval-seg.csv")).unwrap();
    assert_eq!(csv.lines().count(), 5, "{csv}");
    // the same through a network and the --images/--masks layout
    let model = redness_model(&dir);
    let out2 = dir.join("out2");
    ok(&cavepi(
        None,
        &[
            "eval-seg",
            "--model",
            s(&model),
            "--images",
            s(&data.join("images")),
            "--masks",
            s(&data.join("masks")),
            "--out",
            s(&out2),
            "-q",
        ],
    ));
    let j2: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out2.join("eval-seg.json")).unwrap()).unwrap();
    assert!(j2["iou_caveline"].as_f64().unwrap() > 0.3, "{j2}");
    // a missing mask is named
    std::fs::remove_file(data.join("masks/000002.png")).unwrap();
    let err = fails(&cavepi(None, &["eval-seg", "--classical", "--data", s(&data), "--out", s(&out)]));
    assert!(err.contains("000002"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
#[ignore = "peer: the authors' Python pipeline (OpenCV, onnxruntime); the test script runs it with --release -- --include-ignored"]
fn bench_times_both_backends_beside_the_python_pipeline() {
    let python = cavepi_testkit::peer_python(
        env!("CARGO_MANIFEST_DIR"),
        "cv2, numpy, onnxruntime",
        "numpy opencv-python-headless onnxruntime",
    );
    let dir = cavepi_testkit::temp_dir("cli-bench");
    let frames = dir.join("frames");
    rendered(&frames, 2, false);
    let out = dir.join("out");
    let peer = cavepi_testkit::workspace_root(env!("CARGO_MANIFEST_DIR")).join("tests/peers/reference_pipeline.py");
    let tiny = tiny_model();
    let text = ok(&cavepi(
        Some(&python),
        &[
            "bench",
            "--model",
            s(&tiny),
            "--threads",
            "1",
            "--frames",
            s(&frames),
            "--repeat",
            "2",
            "--warmup",
            "1",
            "--classical",
            "--peer",
            s(&peer),
            "--out",
            s(&out),
            "-q",
        ],
    ));
    assert!(text.contains("| model | backend |"), "{text}");
    let j: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("bench.json")).unwrap()).unwrap();
    let rows = j["rows"].as_array().unwrap();
    let backends: Vec<&str> = rows.iter().map(|r| r["backend"].as_str().unwrap()).collect();
    assert_eq!(backends, ["tract", "onnxruntime", "cavepi", "cavepi", "python (OpenCV + onnxruntime)"], "{text}");
    let classical: Vec<&str> = rows[2..4].iter().map(|r| r["model"].as_str().unwrap()).collect();
    assert_eq!(classical, ["classical contrast", "classical red"], "{text}");
    for r in rows {
        assert!(r["total_ms"].as_f64().unwrap() > 0.0, "{r}");
        assert!(r["fps"].as_f64().unwrap() > 0.0, "{r}");
    }
    assert_eq!(rows[0]["runs"], 4);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_network_flies_the_closed_loop() {
    let dir = cavepi_testkit::temp_dir("cli-sim-onnx");
    let model = redness_model(&dir);
    let perception = format!("--perception=onnx:{}", model.display());
    let run = |out: &Path, duration: &str, extra: &[&str]| {
        let mut args = vec!["sim", perception.as_str(), "--duration", duration, "--no-plots", "-q", "--out", s(out)];
        args.extend_from_slice(extra);
        let o = cavepi(None, &args);
        ok(&o);
        let j: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
        (j, String::from_utf8_lossy(&o.stderr).to_string())
    };
    let strip = |mut v: serde_json::Value| {
        v.as_object_mut().unwrap().remove("wall_time_s");
        v.as_object_mut().unwrap().remove("perception");
        v
    };

    // `--latency-model measured` (the default) times the chain on this machine and flies with
    // that latency, at no more frames per second than it allows (25 s: through the arm, the
    // acquisition and the depth hold into the follow phase, each fed by the network)
    let (a, err) = run(&dir.join("a"), "25", &[]);
    assert!(a["perception"].as_str().unwrap().contains("redness.onnx"), "{}", a["perception"]);
    let latency = a["config"]["perception_latency_s"].as_f64().unwrap();
    let rate = a["config"]["perception_rate_hz"].as_f64().unwrap();
    eprintln!("measured perception chain: {:.1} ms, {rate} Hz", latency * 1e3);
    // The redness chain takes a few ms on a 2-core machine (about 2 ms idle, up to about 20 ms
    // at a load average of 10), so 0.25 s leaves a margin of more than ten for a slower or
    // busier machine. It is still under one frame period at 3.6 Hz (0.278 s): a measurement that
    // timed the wait for a frame, a frame of backlog or the render with the chain, or took
    // milliseconds for seconds, exceeds it.
    assert!(latency.is_finite() && latency > 0.0 && latency < 0.25, "measured latency {latency} s");
    assert_eq!(rate, 3.6f64.min(1.0 / latency), "the rate is capped at the measured latency's inverse");
    let echo = format!("latency {latency:.3} s, rate {rate:.2} Hz");
    assert!(err.contains("perception chain: median") && err.contains(&echo), "no {echo:?} in: {err}");
    // ... and that is all it changes: the configured run with the measured numbers is the same
    // run, bit for bit, whatever the numbers were
    let (a2, _) = run(
        &dir.join("a2"),
        "25",
        &[
            "--latency-model",
            "config",
            "--set",
            &format!("perception_latency_s={latency:?}"),
            "--set",
            &format!("perception_rate_hz={rate:?}"),
        ],
    );
    assert_eq!(strip(a), strip(a2), "the measured run against the configured run with its numbers");

    // with the configured latency (the paper's 0.275 s) the network follows the line, and the
    // loop is deterministic, bit for bit, on any number of inference threads
    let (b, _) = run(&dir.join("b"), "45", &["--latency-model", "config"]);
    let (c, _) = run(&dir.join("c"), "45", &["--latency-model", "config", "--threads", "1"]);
    assert_eq!(b["config"]["perception_latency_s"], 0.275);
    assert!(b["progress_m"].as_f64().unwrap() > 1.0, "it follows the line: {b}");
    assert_eq!(b["collisions"], 0);
    assert_eq!(strip(b), strip(c));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn bad_models_and_inputs_fail_cleanly() {
    let dir = cavepi_testkit::temp_dir("cli-errors");
    let frames = dir.join("frames");
    rendered(&frames, 1, false);
    let img = frames.join("000000.png");
    let out = dir.join("out");
    let d = |args: &[&str]| {
        let mut v = vec!["detect"];
        v.extend_from_slice(args);
        v.extend_from_slice(&["--out", s(&out)]);
        fails(&cavepi(None, &v))
    };
    // truncated model
    let trunc = dir.join("trunc.onnx");
    std::fs::write(&trunc, &std::fs::read(tiny_model()).unwrap()[..5000]).unwrap();
    let e = d(&[s(&img), "--model", s(&trunc)]);
    assert!(e.contains("trunc.onnx") && e.contains("not a valid ONNX"), "{e}");
    // missing model, an empty file
    assert!(d(&[s(&img), "--model", s(&dir.join("nope.onnx"))]).contains("nope.onnx"));
    let empty = dir.join("empty.onnx");
    std::fs::write(&empty, b"").unwrap();
    assert!(d(&[s(&img), "--model", s(&empty)]).contains("empty.onnx"));
    // a size that contradicts the graph
    let model = redness_model(&dir);
    let e = d(&[s(&img), "--model", s(&model), "--input-size", "128x128"]);
    assert!(e.contains("256x256"), "{e}");
    // not a model at all (an image)
    let e = d(&[s(&img), "--model", s(&img)]);
    assert!(e.contains("000000.png"), "{e}");
    // an image that will not decode, an empty folder, a missing input, a bad backend
    let bad = dir.join("bad.png");
    std::fs::write(&bad, b"\x89PNG\r\n\x1a\ngarbage").unwrap();
    assert!(d(&[s(&bad), "--classical"]).contains("bad.png"));
    let empty_dir = dir.join("nothing");
    std::fs::create_dir_all(&empty_dir).unwrap();
    assert!(d(&[s(&empty_dir), "--classical"]).contains("no images"));
    assert!(d(&[s(&dir.join("missing.png")), "--classical"]).contains("missing.png"));
    assert!(d(&[s(&img), "--model", s(&model), "--backend", "torch"]).contains("torch"));
    assert!(d(&[s(&img)]).contains("--model"));
    // sim with a bad perception spec or model
    let e = fails(&cavepi(None, &["sim", "--perception", "magic", "--duration", "5", "--out", s(&out)]));
    assert!(e.contains("magic"), "{e}");
    let e = fails(&cavepi(None, &["sim", &format!("--perception=onnx:{}", trunc.display()), "--out", s(&out)]));
    assert!(e.contains("trunc.onnx"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

/// The shipped model (models/lite-default.onnx) works from a clone by name: `detect --model
/// default` finds the line, `eval-seg` scores it well above chance on fresh twin frames, and
/// `sim --perception onnx:default` follows the line (at the configured latency); a folder
/// without it is a clear error.
#[test]
fn the_shipped_model_works_by_name() {
    let dir = cavepi_testkit::temp_dir("cli-default-model");
    let data = dir.join("data");
    rendered(&data, 4, true);
    let out = dir.join("eval");
    ok(&cavepi(None, &["eval-seg", "--model", "default", "--data", s(&data), "--out", s(&out), "-q"]));
    let j: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("eval-seg.json")).unwrap()).unwrap();
    let iou = j["iou_caveline"].as_f64().unwrap();
    assert!(iou > 0.5, "the shipped model's caveline IoU on tank frames: {iou}");
    let det = dir.join("detect");
    ok(&cavepi(None, &["detect", "--model", "default", s(&data.join("images")), "--out", s(&det), "--no-images"]));
    let frames = lines(&det.join("detections.jsonl"));
    assert_eq!(frames.len(), 4);
    assert!(frames.iter().all(|f| f["line_seen"] == true), "{frames:?}");
    let sim = dir.join("sim");
    ok(&cavepi(
        None,
        &[
            "sim",
            "--perception",
            "onnx:default",
            "--latency-model",
            "config",
            "--duration",
            "45",
            "--no-plots",
            "-q",
            "--out",
            s(&sim),
        ],
    ));
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(sim.join("summary.json")).unwrap()).unwrap();
    assert!(summary["perception"].as_str().unwrap().contains("lite-default.onnx"), "{}", summary["perception"]);
    // with the paper's latency, not this machine's: the outcome is the model's alone
    assert_eq!(summary["config"]["perception_latency_s"], 0.275);
    assert!(summary["progress_m"].as_f64().unwrap() > 1.0, "it follows the line: {summary}");
    assert_eq!(summary["collisions"], 0, "{summary}");
    // CAVEPI_MODELS pointing elsewhere: the error names the file it looked for
    let mut c = Command::new(env!("CARGO_BIN_EXE_cavepi"));
    c.env("CAVEPI_MODELS", &dir).args(["detect", "--model", "default", s(&data.join("images"))]);
    let err = fails(&c.output().unwrap());
    assert!(err.contains("lite-default.onnx") && err.contains("CAVEPI_MODELS"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}
