//! `deeplabv3-mnv3l`: torchvision's weights imported from the fixtures reproduce PyTorch's
//! output; the export agrees with cavepi's tract runtime and onnxruntime (Python peer; a
//! missing onnxruntime fails the test); a torchvision state dict round-trips through
//! safetensors; training lowers the loss, and a resumed run ends where an uninterrupted one does.

use std::path::{Path, PathBuf};

mod common;

use candle_core::{Device, Tensor};
use cavepi_core::rng::Rng;
use cavepi_onnx::metadata::{resolve, ModelInfo, Requested};
use cavepi_onnx::{OnnxSegmenter, SegmenterConfig};
use cavepi_train::deeplab::{DeepLab, DeepLabConfig, ARCH};
use cavepi_train::export::export_onnx;
use cavepi_train::loss::{loss, LossKind};
use cavepi_train::optim::Adam;
use cavepi_train::{fit, InputConvention, RunFiles, TrainConfig, Trainer};

/// Where `stem`'s model and tensors are: the tiny model ships with cavepi-onnx's tests, the
/// full one is one of the shared fixtures beside the repository (../shared/fixtures); a
/// missing one fails the test with its path.
fn fixtures_for(stem: &str) -> PathBuf {
    let dir = if stem.contains("tiny") {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../cavepi-onnx/tests/fixtures")
    } else {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/fixtures")
    };
    let model = dir.join(format!("{stem}.onnx"));
    assert!(model.exists(), "{} is absent", model.display());
    dir
}

fn max_abs(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

fn rel_l2(a: &[f32], b: &[f32]) -> f64 {
    let num: f64 = a.iter().zip(b).map(|(x, y)| ((x - y) as f64).powi(2)).sum();
    let den: f64 = b.iter().map(|y| (*y as f64).powi(2)).sum();
    (num / den).sqrt()
}

/// Pixels whose argmax over the 2 classes differs (`[1, 2, H, W]` logits).
fn argmax_disagreements(a: &[f32], b: &[f32]) -> usize {
    let p = a.len() / 2;
    (0..p).filter(|&i| (a[p + i] > a[i]) != (b[p + i] > b[i])).count()
}

fn eval(net: &mut DeepLab, x: &[f32], hw: [usize; 2]) -> Vec<f32> {
    let t = Tensor::from_vec(x.to_vec(), (1, 3, hw[0], hw[1]), &Device::Cpu).unwrap();
    net.forward(&t, false).unwrap().flatten_all().unwrap().to_vec1().unwrap()
}

fn check_fixture(stem: &str, config: DeepLabConfig, params: usize) {
    let d = fixtures_for(stem);
    let t0 = std::time::Instant::now();
    let mut net = DeepLab::from_onnx(&d.join(format!("{stem}.onnx")), &Device::Cpu).unwrap();
    let t_import = t0.elapsed().as_secs_f64();
    assert_eq!(net.config, config);
    assert_eq!(net.param_count(), params);
    let x = common::read_f32(&d.join(format!("{stem}_input.f32")));
    let want = common::read_f32(&d.join(format!("{stem}_output_torch.f32")));
    let t1 = std::time::Instant::now();
    let got = eval(&mut net, &x, [256, 256]);
    let t_fwd = t1.elapsed().as_secs_f64();
    let (d, r, a) = (max_abs(&got, &want), rel_l2(&got, &want), argmax_disagreements(&got, &want));
    eprintln!(
        "{stem}: candle vs PyTorch max abs {d:e}, rel L2 {r:e}, argmax disagreements {a}; import {t_import:.2} s, forward {t_fwd:.2} s"
    );
    assert!(d <= 1e-4, "max abs {d}");
    assert!(r <= 2e-5, "rel L2 {r}");
    assert_eq!(a, 0, "argmax disagreements");
}

#[test]
fn tiny_fixture_import_reproduces_pytorch() {
    check_fixture("deeplabv3_mnv3l_w025_tiny", DeepLabConfig { width_mult: 0.25, aspp_channels: 32 }, 456_450);
}

#[test]
fn full_fixture_import_reproduces_pytorch() {
    check_fixture("deeplabv3_mnv3l_full_bncal", DeepLabConfig::default(), 11_020_594);
}

/// Images as the fixtures' input: `clip(0.5 N(0, 1), -1, 1)`, `[n, 3, H, W]`.
fn images(n: usize, hw: [usize; 2], g: &mut Rng) -> Vec<f32> {
    (0..n * 3 * hw[0] * hw[1]).map(|_| (0.5 * g.normal()).clamp(-1.0, 1.0) as f32).collect()
}

/// The tiny fixture's weights with the batch norms' statistics re-estimated on other images
/// `hw` (as the fixture's were; a DeepLab's statistics depend on the input size), so no batch
/// norm is the identity any more.
fn tiny_with_stats(hw: [usize; 2]) -> DeepLab {
    let dev = Device::Cpu;
    let mut net =
        DeepLab::from_onnx(&fixtures_for("deeplabv3_mnv3l_w025_tiny").join("deeplabv3_mnv3l_w025_tiny.onnx"), &dev)
            .unwrap();
    let mut g = Rng::new(8, 8);
    // 8 images, as the fixtures' calibration (the pooling branch's batch norm sees one value per image)
    let x = images(8, hw, &mut g);
    net.calibrate_batch_norms(&Tensor::from_vec(x, (8, 3, hw[0], hw[1]), &dev).unwrap()).unwrap();
    let rv: Vec<f32> = net.buffers["backbone.5.block.1.1.running_var"].to_vec1().unwrap();
    assert!(rv.iter().all(|v| (v - (1.0 - 1e-3)).abs() > 1e-6), "statistics not re-estimated");
    net
}

#[test]
#[ignore = "peer: onnxruntime (Python); the test script runs it with --release -- --include-ignored"]
fn export_agrees_with_tract_and_onnxruntime() {
    // the fixture's size, and a non-square one (catches an H/W swap in the final resize)
    let dir = cavepi_testkit::temp_dir("deeplab-export");
    let py = cavepi_testkit::peer_python(env!("CARGO_MANIFEST_DIR"), "onnxruntime, numpy", "onnxruntime numpy");
    // the tiny network with re-estimated statistics at two sizes, and the full imported one
    let full = || {
        DeepLab::from_onnx(
            &fixtures_for("deeplabv3_mnv3l_full_bncal").join("deeplabv3_mnv3l_full_bncal.onnx"),
            &Device::Cpu,
        )
        .unwrap()
    };
    for (hw, full_width) in [([256, 256], false), ([96, 160], false), ([256, 256], true)] {
        let mut net = if full_width { full() } else { tiny_with_stats(hw) };
        let bytes = export_onnx(&net, hw, &InputConvention::imagenet_rgb(), &[]).unwrap();
        let path = dir.join(format!("deeplab-{}x{}.onnx", hw[1], hw[0]));
        std::fs::write(&path, &bytes).unwrap();
        let info = ModelInfo::read(&path).unwrap();
        assert_eq!(resolve(&info, &Requested::default()).unwrap().input_hw, hw);
        assert_eq!(info.metadata.get("cavepi.arch").map(String::as_str), Some(ARCH));
        assert_eq!(info.metadata.get("cavepi.classes").map(String::as_str), Some("background,caveline"));
        let seg = OnnxSegmenter::load_with(&path, SegmenterConfig { threads: Some(1), ..Default::default() }).unwrap();
        let mut g = Rng::new(21, hw[1] as u64);
        let x = images(1, hw, &mut g);
        let c = eval(&mut net, &x, hw);
        let peak = c.iter().map(|v| v.abs()).fold(0.0, f32::max);
        assert!(peak > 0.1 && peak < 100.0, "logits of an unrealistic size: max abs {peak}");
        let tr = seg.infer_logits(&x).unwrap();
        let d_tract = max_abs(&c, &tr);
        let y_ort = common::onnxruntime_logits(&py, &path, &x, hw, &dir, "");
        let d_ort = max_abs(&c, &y_ort);
        eprintln!(
            "{}x{} (width {}): max |logit| {peak:.3}; candle vs tract max abs {d_tract:e} (rel L2 {:e}), candle vs onnxruntime {d_ort:e} (rel L2 {:e}); argmax disagreements {} / {}",
            hw[1],
            hw[0],
            net.config.width_mult,
            rel_l2(&tr, &c),
            rel_l2(&y_ort, &c),
            argmax_disagreements(&c, &tr),
            argmax_disagreements(&c, &y_ort),
        );
        eprintln!("tract vs onnxruntime max abs {:e}", max_abs(&tr, &y_ort));
        assert!(d_tract <= 1e-4, "candle vs tract: max abs {d_tract}");
        assert!(d_ort <= 1e-4, "candle vs onnxruntime: max abs {d_ort}");
        assert!(rel_l2(&tr, &c) <= 2e-5 && rel_l2(&y_ort, &c) <= 2e-5, "relative L2");
        assert_eq!(argmax_disagreements(&c, &tr) + argmax_disagreements(&c, &y_ort), 0, "argmax");
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn state_dict_round_trip_through_safetensors() {
    let mut net = tiny_with_stats([64, 96]);
    let dir = cavepi_testkit::temp_dir("deeplab-sd");
    let path = dir.join("state_dict.safetensors");
    net.save_safetensors(&path).unwrap();
    // torchvision's names, with num_batches_tracked as PyTorch writes it
    let bytes = std::fs::read(&path).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    for k in ["backbone.0.0.weight", "backbone.0.1.running_var", "backbone.4.block.2.fc1.bias", "classifier.4.bias"] {
        assert!(st.names().contains(&k), "{k} missing");
    }
    assert!(st.names().contains(&"classifier.0.convs.4.2.num_batches_tracked"));
    let mut back = DeepLab::from_safetensors(&path, &Device::Cpu).unwrap();
    assert_eq!(back.config, net.config);
    let mut g = Rng::new(5, 5);
    let x: Vec<f32> = (0..3 * 64 * 96).map(|_| g.gauss(1.0) as f32).collect();
    assert_eq!(eval(&mut net, &x, [64, 96]), eval(&mut back, &x, [64, 96]));
    for k in net.buffers.keys() {
        let a: Vec<f32> = net.buffers[k].to_vec1().unwrap();
        let b: Vec<f32> = back.buffers[k].to_vec1().unwrap();
        assert_eq!(a, b, "{k}");
    }
    // a file of another network is refused, naming the problem
    let lite = dir.join("other.safetensors");
    safetensors::serialize_to_file(
        vec![(
            "stem.conv.weight".to_string(),
            Tensor::zeros((8, 3, 3, 3), candle_core::DType::F32, &Device::Cpu).unwrap(),
        )],
        None,
        &lite,
    )
    .unwrap();
    assert!(DeepLab::from_safetensors(&lite, &Device::Cpu).is_err());
    std::fs::remove_dir_all(&dir).ok();
}

/// A small network for training tests: width 0.25, ASPP 16 channels.
fn small() -> DeepLabConfig {
    DeepLabConfig { width_mult: 0.25, aspp_channels: 16 }
}

#[test]
fn training_steps_lower_the_loss() {
    let dev = Device::Cpu;
    let mut net = DeepLab::new(small(), 2, &dev).unwrap();
    let data = common::lines(4, [64, 64], 7, 1.5);
    let (x, t, _) = data.batch(&[0, 1, 2, 3], &InputConvention::imagenet_rgb(), None);
    let x = Tensor::from_vec(x, (4, 3, 64, 64), &dev).unwrap();
    let t = Tensor::from_vec(t, (4, 1, 64, 64), &dev).unwrap();
    let mut opt = Adam::new(&net.params).unwrap();
    let mut losses = Vec::new();
    for _ in 0..10 {
        let l = loss(LossKind::Ce, &net.forward(&x, true).unwrap(), &t).unwrap();
        let grads = l.backward().unwrap();
        opt.step(&net.params, &grads, 3e-3).unwrap();
        losses.push(l.to_scalar::<f32>().unwrap());
    }
    eprintln!("losses {losses:?}");
    assert!(losses[9] < 0.85 * losses[0], "loss {losses:?}");
    // the batch norms' running statistics moved with PyTorch's momentum 0.01 (backbone)
    let rv: Vec<f32> = net.buffers["backbone.0.1.running_var"].to_vec1().unwrap();
    assert!(rv.iter().any(|v| (v - 1.0).abs() > 1e-4));
}

#[test]
fn trainer_checkpoints_resumes_and_exports_deeplab() {
    let (train, val) = (common::lines(8, [32, 32], 1, 1.5), common::lines(4, [32, 32], 2, 1.5));
    let config = |epochs| TrainConfig {
        arch: ARCH.into(),
        deeplab: Some(small()),
        epochs,
        batch: 4,
        hw: [32, 32],
        seed: 3,
        loss: LossKind::CeDice,
        schedule: cavepi_train::schedule::CosineAnnealing { base_lr: 3e-3, t_max: 20, eta_min: 0.0 },
        ..TrainConfig::paper()
    };
    // sizes the network cannot take are refused up front
    assert!(Trainer::new(TrainConfig { hw: [40, 40], ..config(1) }, &Device::Cpu).is_err());
    let dir = cavepi_testkit::temp_dir("deeplab-train");
    let (a, b) = (RunFiles { dir: dir.join("a") }, RunFiles { dir: dir.join("b") });
    let mut straight = Trainer::new(config(2), &Device::Cpu).unwrap();
    fit(&mut straight, &train, &val, &a, &mut |_| {}).unwrap();
    let mut first = Trainer::new(config(1), &Device::Cpu).unwrap();
    fit(&mut first, &train, &val, &b, &mut |_| {}).unwrap();
    let mut resumed = Trainer::resume(&b.last(), &Device::Cpu).unwrap();
    assert_eq!(resumed.net.arch(), ARCH);
    resumed.config.epochs = 2;
    fit(&mut resumed, &train, &val, &b, &mut |_| {}).unwrap();
    let params = |t: &Trainer| -> Vec<Vec<f32>> {
        t.net.params().values().map(|v| v.as_tensor().flatten_all().unwrap().to_vec1().unwrap()).collect()
    };
    assert!(params(&straight) == params(&resumed), "resumed run differs from the uninterrupted one");
    let ck = cavepi_train::checkpoint::load(&a.last(), &Device::Cpu).unwrap();
    assert_eq!(ck.config.deeplab, Some(small()));
    let bytes = export_onnx(&ck.net, [32, 32], &ck.config.input, &[]).unwrap();
    let p = dir.join("m.onnx");
    std::fs::write(&p, bytes).unwrap();
    assert_eq!(ModelInfo::read(&p).unwrap().metadata.get("cavepi.arch").map(String::as_str), Some(ARCH));
    std::fs::remove_dir_all(&dir).ok();
}
