//! `cavepi train` end to end: twin data at a tiny size, export, the runtime loads the model,
//! resume extends the run, random crops and the decision-bias calibration, and bad input is a
//! clear error.

use std::path::Path;
use std::process::{Command, Output};

fn cavepi(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_cavepi")).args(args).output().expect("run cavepi")
}

fn text(o: &Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr))
}

fn csv_rows(dir: &Path) -> usize {
    std::fs::read_to_string(dir.join("metrics.csv")).unwrap().lines().count() - 1
}

#[test]
fn synthetic_training_exports_a_model_the_runtime_scores_and_resume_extends_it() {
    let d = cavepi_testkit::temp_dir("cli-train");
    let (run, model) = (d.join("run"), d.join("m.onnx"));
    let (run_s, model_s) = (run.to_str().unwrap(), model.to_str().unwrap());
    let base =
        ["train", "--synthetic", "16", "--size", "32", "--batch", "8", "--run-dir", run_s, "--out", model_s, "-q"];
    let o = cavepi(&[&base[..], &["--epochs", "2", "--loss", "wce"]].concat());
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    assert!(t.contains("train: arch lite, 2 epochs, batch 8, input 32x32, loss wce (weights"), "{t}");
    assert!(t.contains("16 training, 8 validation samples"), "{t}");
    assert!(model.is_file() && run.join("best.safetensors").is_file() && run.join("curve.png").is_file());
    assert_eq!(csv_rows(&run), 2);

    // the runtime reads the model and its metadata
    let val = run.join("data/val");
    let o = cavepi(&[
        "eval-seg",
        "--model",
        model_s,
        "--data",
        val.to_str().unwrap(),
        "--out",
        d.join("eval").to_str().unwrap(),
    ]);
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    assert!(t.contains("input 32x32 (model metadata)") && t.contains("paper (model metadata)"), "{t}");

    // resume to 3 epochs: the data is reused, one more row
    let last = run.join("last.safetensors");
    let o = cavepi(&[&base[..], &["--resume", last.to_str().unwrap(), "--epochs", "3"]].concat());
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    assert!(t.contains("resuming") && t.contains("at epoch 2 of 3") && t.contains("reusing train data"), "{t}");
    assert_eq!(csv_rows(&run), 3);
    // a flag that would change the resumed run is refused
    let o = cavepi(&[&base[..], &["--resume", last.to_str().unwrap(), "--loss", "dice"]].concat());
    assert!(!o.status.success() && text(&o).contains("drop --loss"), "{}", text(&o));

    // fine-tuning: --init starts a new run (new directory, epoch 0) from the trained weights
    // and keeps their input size without --size; its first epoch starts where they ended
    let (run2, model2) = (d.join("run2"), d.join("m2.onnx"));
    let best = run.join("best.safetensors");
    let o = cavepi(&[
        "train",
        "--init",
        best.to_str().unwrap(),
        "--data",
        run.join("data/train").to_str().unwrap(),
        "--val",
        val.to_str().unwrap(),
        "--epochs",
        "1",
        "--lr",
        "1e-5",
        "--run-dir",
        run2.to_str().unwrap(),
        "--out",
        model2.to_str().unwrap(),
        "-q",
    ]);
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    assert!(t.contains("initialised from") && t.contains("input 32x32"), "{t}");
    assert_eq!(csv_rows(&run2), 1);
    let miou = |dir: &Path| -> Vec<f64> {
        let j: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("metrics.json")).unwrap()).unwrap();
        j.as_array().unwrap().iter().map(|r| r["val_miou"].as_f64().unwrap()).collect()
    };
    let (before, after) = (miou(&run), miou(&run2));
    let best_before = before.iter().cloned().fold(f64::MIN, f64::max);
    assert!((after[0] - best_before).abs() < 0.05, "fine-tune epoch 0 {} vs the trained {}", after[0], best_before);
    let o = cavepi(&["train", "--init", d.join("missing.safetensors").to_str().unwrap(), "--synthetic", "16"]);
    assert!(!o.status.success() && text(&o).contains("--init") && !text(&o).contains("panicked"), "{}", text(&o));
    std::fs::remove_dir_all(&d).ok();
}

#[test]
fn bad_input_is_a_clear_error() {
    let d = cavepi_testkit::temp_dir("cli-train-bad");
    let cases: [(&[&str], &str); 8] = [
        (&["train"], "give training data"),
        (&["train", "--synthetic", "16", "--size", "30"], "multiple of 8"),
        (&["train", "--synthetic", "16", "--arch", "resnet"], "--arch resnet"),
        (&["train", "--data", "/nonexistent/cavepi-data"], "/nonexistent/cavepi-data"),
        (&["train", "--synthetic", "16", "--loss", "focal"], "expected ce, wce, dice or ce+dice"),
        (&["train", "--synthetic", "16", "--size", "32", "--crop", "20"], "crop 20x20"),
        (&["train", "--synthetic", "16", "--size", "32", "--crop", "64"], "crop 64x64"),
        (&["train", "--synthetic", "16", "--crop", "big"], "--crop"),
    ];
    for (args, want) in cases {
        let run = d.join("run");
        let o = cavepi(&[args, &["--run-dir", run.to_str().unwrap(), "-q"]].concat());
        let t = text(&o);
        assert!(!o.status.success(), "{args:?} succeeded: {t}");
        assert!(t.contains(want), "{args:?}: {t}");
    }
    std::fs::remove_dir_all(&d).ok();
}

#[test]
fn random_crops_and_the_decision_bias_calibration() {
    let d = cavepi_testkit::temp_dir("cli-train-crop");
    let (run, model) = (d.join("run"), d.join("m.onnx"));
    let (run_s, model_s) = (run.to_str().unwrap(), model.to_str().unwrap());
    let with_crop = |crop: &'static str| {
        let common = ["--batch", "8", "--epochs", "1", "--loss", "ce+dice", "--run-dir", run_s, "--out", model_s, "-q"];
        [&["train", "--synthetic", "16", "--size", "32", "--crop", crop][..], &common[..]].concat()
    };
    let base = with_crop("16");
    // calibration is on by default: printed, recorded, baked in and named in the metadata
    let o = cavepi(&base);
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    assert!(t.contains("input 32x32 (random 16x16 crops)"), "{t}");
    assert!(t.contains("decision bias ") && t.contains("val caveline IoU"), "{t}");
    let cal: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("calibration.json")).unwrap()).unwrap();
    let delta = cal["decision_bias"].as_f64().unwrap();
    assert!((-3.0..=3.0).contains(&delta), "{cal}");
    let (before, after) = (cal["val_iou_caveline_before"].as_f64(), cal["val_iou_caveline_after"].as_f64());
    assert!(after.unwrap_or(0.0) >= before.unwrap_or(0.0), "{cal}");
    let has_key = |p: &Path| {
        let b = std::fs::read(p).unwrap();
        b.windows(b"cavepi.decision_bias".len()).any(|w| w == b"cavepi.decision_bias")
    };
    assert!(has_key(&model));
    // the model still scores with the runtime (its metadata read, the bias inside the weights)
    let o = cavepi(&[
        "eval-seg",
        "--model",
        model_s,
        "--data",
        run.join("data/val").to_str().unwrap(),
        "--out",
        d.join("eval").to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    // resuming with another crop is refused
    let last = run.join("last.safetensors");
    let o = cavepi(&[&with_crop("8")[..], &["--resume", last.to_str().unwrap()]].concat());
    assert!(!o.status.success() && text(&o).contains("drop --crop"), "{}", text(&o));
    // --no-calibrate-bias exports the logits unchanged
    let o = cavepi(&[&base[..], &["--no-calibrate-bias"]].concat());
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    assert!(!t.contains("decision bias"), "{t}");
    assert!(!has_key(&model));
    std::fs::remove_dir_all(&d).ok();
}

#[test]
fn a_second_run_does_not_overwrite_the_default_run_dir() {
    let d = cavepi_testkit::temp_dir("cli-train-default-dir");
    let run = |extra: &[&str]| {
        let base = ["train", "--synthetic", "8", "--size", "32", "--batch", "8", "--out", "m.onnx", "-q"];
        Command::new(env!("CARGO_BIN_EXE_cavepi"))
            .args([&base[..], extra].concat())
            .current_dir(&d)
            .output()
            .expect("run cavepi")
    };
    let o = run(&["--epochs", "1"]);
    assert!(o.status.success(), "{}", text(&o));
    let last = d.join("runs/train-1/last.safetensors");
    let before = std::fs::read(&last).unwrap();
    // the same seed again: refused, naming the way out, and the checkpoints are kept
    let o = run(&["--epochs", "1", "--loss", "ce+dice"]);
    let t = text(&o);
    assert!(!o.status.success(), "{t}");
    assert!(t.contains("runs/train-1 holds an earlier run's checkpoints") && t.contains("--run-dir"), "{t}");
    assert_eq!(std::fs::read(&last).unwrap(), before);
    // resuming that run writes to it
    let o = run(&["--resume", "runs/train-1/last.safetensors", "--epochs", "2"]);
    assert!(o.status.success(), "{}", text(&o));
    assert_eq!(csv_rows(&d.join("runs/train-1")), 2);
    std::fs::remove_dir_all(&d).ok();
}
