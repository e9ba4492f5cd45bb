//! The training loop end to end on a tiny synthetic set (seconds): it lowers the loss and
//! raises the caveline IoU, two runs with one seed are identical bit for bit, and a run
//! resumed from a checkpoint ends exactly where an uninterrupted run ends; the same with random
//! crops; the decision-bias calibration never lowers the validation IoU.

mod common;

use candle_core::Device;
use cavepi_train::loss::LossKind;
use cavepi_train::{fit, RunFiles, TrainConfig, Trainer};

fn config(epochs: usize) -> TrainConfig {
    TrainConfig {
        epochs,
        batch: 4,
        hw: [32, 32],
        seed: 3,
        loss: LossKind::CeDice,
        schedule: cavepi_train::schedule::CosineAnnealing { base_lr: 1e-2, t_max: 20, eta_min: 0.0 },
        ..TrainConfig::paper()
    }
}

fn params(t: &Trainer) -> Vec<Vec<f32>> {
    t.net.params().values().map(|v| v.as_tensor().flatten_all().unwrap().to_vec1().unwrap()).collect()
}

#[test]
fn training_lowers_the_loss_and_raises_the_iou() {
    let (train, val) = (common::lines(24, [32, 32], 1, 1.0), common::lines(8, [32, 32], 2, 1.0));
    let mut t = Trainer::new(config(12), &Device::Cpu).unwrap();
    let (l0, c0) = t.evaluate(&val).unwrap();
    let dir = cavepi_testkit::temp_dir("train-loop");
    let files = RunFiles { dir: dir.clone() };
    let mut steps = 0;
    fit(&mut t, &train, &val, &files, &mut |e| {
        if let cavepi_train::Event::Step { .. } = e {
            steps += 1
        }
    })
    .unwrap();
    assert_eq!(steps, 12 * 6);
    let (l1, c1) = t.evaluate(&val).unwrap();
    let (i0, i1) = (c0.iou()[1].unwrap_or(0.0), c1.iou()[1].unwrap_or(0.0));
    assert!(l1 < 0.5 * l0, "validation loss {l0} -> {l1}");
    assert!(i1 > i0 + 0.2 && i1 > 0.3, "caveline IoU {i0} -> {i1}");
    assert!(t.history[11].train_loss < t.history[0].train_loss);
    eprintln!("val loss {l0} -> {l1}, caveline IoU {i0} -> {i1}");
    for f in [files.last(), files.best(), files.csv(), files.json(), files.curve()] {
        assert!(f.is_file(), "{} missing", f.display());
    }
    let csv = std::fs::read_to_string(files.csv()).unwrap();
    assert_eq!(csv.lines().count(), 13, "{csv}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn same_seed_same_weights_and_resume_continues_exactly() {
    let (train, val) = (common::lines(12, [32, 32], 7, 1.0), common::lines(4, [32, 32], 8, 1.0));
    let run = |epochs: usize, dir: &std::path::Path| {
        let mut t = Trainer::new(config(epochs), &Device::Cpu).unwrap();
        fit(&mut t, &train, &val, &RunFiles { dir: dir.to_path_buf() }, &mut |_| {}).unwrap();
        t
    };
    let (da, db, dc) =
        (cavepi_testkit::temp_dir("det-a"), cavepi_testkit::temp_dir("det-b"), cavepi_testkit::temp_dir("det-c"));
    let a = run(3, &da);
    let b = run(3, &db);
    assert_eq!(params(&a), params(&b), "two runs with one seed differ");
    assert_eq!(
        a.history.iter().map(|r| r.train_loss).collect::<Vec<_>>(),
        b.history.iter().map(|r| r.train_loss).collect::<Vec<_>>()
    );
    // another seed gives other weights (the test above can fail)
    let mut other = Trainer::new(TrainConfig { seed: 4, ..config(1) }, &Device::Cpu).unwrap();
    other.train_epoch(&train, &mut |_| {}).unwrap();
    assert_ne!(params(&other)[0], params(&a)[0]);

    // stop after 1 epoch, resume to 3
    let first = run(1, &dc);
    assert_eq!(first.next_epoch, 1);
    let files = RunFiles { dir: dc.clone() };
    let mut r = Trainer::resume(&files.last(), &Device::Cpu).unwrap();
    assert_eq!((r.next_epoch, r.history.len(), r.opt.t), (1, 1, first.opt.t));
    assert_eq!(params(&r), params(&first));
    r.config.epochs = 3;
    fit(&mut r, &train, &val, &files, &mut |_| {}).unwrap();
    assert_eq!(params(&r), params(&a), "resumed run differs from the uninterrupted one");
    assert_eq!(r.history.len(), 3);
    assert_eq!(r.history[2].train_loss, a.history[2].train_loss);
    for d in [da, db, dc] {
        std::fs::remove_dir_all(d).ok();
    }
}

#[test]
fn bad_config_and_checkpoint_are_errors() {
    assert!(Trainer::new(TrainConfig { hw: [30, 32], ..config(1) }, &Device::Cpu).is_err());
    assert!(Trainer::new(TrainConfig { batch: 0, ..config(1) }, &Device::Cpu).is_err());
    let dir = cavepi_testkit::temp_dir("bad-ckpt");
    let p = dir.join("x.safetensors");
    std::fs::write(&p, b"not a checkpoint").unwrap();
    let e = Trainer::resume(&p, &Device::Cpu).err().unwrap().to_string();
    assert!(e.contains("x.safetensors"), "{e}");
    let mut t = Trainer::new(config(1), &Device::Cpu).unwrap();
    assert!(t.train_epoch(&common::lines(2, [16, 16], 1, 1.0), &mut |_| {}).is_err(), "size mismatch must be an error");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn random_crops_train_validate_at_full_size_and_resume_exactly() {
    let (train, val) = (common::lines(24, [32, 32], 1, 1.0), common::lines(8, [32, 32], 2, 1.0));
    let crop = |epochs| TrainConfig { crop: Some([16, 16]), ..config(epochs) };
    let mut t = Trainer::new(crop(12), &Device::Cpu).unwrap();
    let (l0, c0) = t.evaluate(&val).unwrap();
    let dir = cavepi_testkit::temp_dir("train-crop");
    let files = RunFiles { dir: dir.clone() };
    fit(&mut t, &train, &val, &files, &mut |_| {}).unwrap();
    let (l1, c1) = t.evaluate(&val).unwrap();
    let (i0, i1) = (c0.iou()[1].unwrap_or(0.0), c1.iou()[1].unwrap_or(0.0));
    let losses: Vec<f64> = t.history.iter().map(|r| r.train_loss).collect();
    eprintln!("crop 16 of 32: val loss {l0} -> {l1}, caveline IoU {i0} -> {i1}, train losses {losses:?}");
    assert!(losses[11] < 0.7 * losses[0], "train loss {losses:?}");
    assert!(l1 < l0 && i1 > i0 + 0.1, "validation at full size: loss {l0} -> {l1}, IoU {i0} -> {i1}");
    // the crop is part of the configuration: checkpoints keep it
    let ck = Trainer::resume(&files.last(), &Device::Cpu).unwrap();
    assert_eq!(ck.config.crop, Some([16, 16]));

    // the calibration on the same validation set: never worse than delta 0, which is the
    // trainer's own decision
    let cal = t.calibrate_bias(&val, &cavepi_train::calibrate::bias_grid()).unwrap();
    assert_eq!(cal.before, c1);
    assert!(cal.iou_caveline_after() >= cal.iou_caveline_before(), "{cal:?}");
    eprintln!("calibration: delta {} IoU {} -> {}", cal.delta, cal.iou_caveline_before(), cal.iou_caveline_after());

    // deterministic, and a resumed cropped run ends where an uninterrupted one does
    let run = |epochs: usize, dir: &std::path::Path| {
        let mut t = Trainer::new(crop(epochs), &Device::Cpu).unwrap();
        fit(&mut t, &train, &val, &RunFiles { dir: dir.to_path_buf() }, &mut |_| {}).unwrap();
        t
    };
    let (da, db) = (cavepi_testkit::temp_dir("crop-a"), cavepi_testkit::temp_dir("crop-b"));
    let a = run(2, &da);
    let first = run(1, &db);
    assert_eq!(params(&first), params(&run(1, &db)), "two cropped runs with one seed differ");
    let mut r = Trainer::resume(&RunFiles { dir: db.clone() }.last(), &Device::Cpu).unwrap();
    r.config.epochs = 2;
    fit(&mut r, &train, &val, &RunFiles { dir: db.clone() }, &mut |_| {}).unwrap();
    assert_eq!(params(&r), params(&a), "resumed cropped run differs from the uninterrupted one");
    // and the crop changes what is trained
    let mut whole = Trainer::new(config(1), &Device::Cpu).unwrap();
    whole.train_epoch(&train, &mut |_| {}).unwrap();
    assert_ne!(params(&whole), params(&first));
    for d in [dir, da, db] {
        std::fs::remove_dir_all(d).ok();
    }
}

#[test]
fn a_bad_crop_is_refused_naming_it() {
    for (crop, want) in [([20, 20], "crop 20x20"), ([16, 40], "crop 40x16"), ([0, 16], "crop 16x0")] {
        let e = Trainer::new(TrainConfig { crop: Some(crop), ..config(1) }, &Device::Cpu).err().unwrap().to_string();
        assert!(e.contains(want) && e.contains("multiple of 8") && e.contains("32x32"), "{e}");
    }
    // a crop of the whole sample is allowed, and old configurations without the field still load
    Trainer::new(TrainConfig { crop: Some([32, 32]), ..config(1) }, &Device::Cpu).unwrap();
    let mut json = serde_json::to_value(config(1)).unwrap();
    assert!(json.get("crop").is_none(), "no crop is not written");
    json.as_object_mut().unwrap().remove("crop");
    let back: TrainConfig = serde_json::from_value(json).unwrap();
    assert_eq!(back, config(1));
}
