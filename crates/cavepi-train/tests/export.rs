//! The export round trip: candle's forward, cavepi's tract runtime and onnxruntime (the Python
//! peer) agree on the exported `lite` within max abs 1e-4 on random inputs, and the runtime
//! reads the metadata; a decision bias baked into the export shifts `l1 - l0` by exactly that
//! much everywhere, for `lite` and `deeplabv3-mnv3l`. A missing Python or onnxruntime fails the
//! test (testkit policy).

mod common;

use candle_core::{Device, Tensor};
use cavepi_onnx::metadata::{resolve, ModelInfo, Requested};
use cavepi_onnx::{ChannelOrder, Normalisation, OnnxSegmenter, SegmenterConfig};
use cavepi_train::deeplab::{DeepLab, DeepLabConfig};
use cavepi_train::export::{export_onnx, export_onnx_biased, KEY_DECISION_BIAS};
use cavepi_train::{InputConvention, Lite, NetRef};

const TOL: f32 = 1e-4;

/// A network with non-trivial batch-norm statistics: a few training-mode passes on random data.
fn trained_net(seed: u64, hw: [usize; 2]) -> Lite {
    let dev = Device::Cpu;
    let mut net = Lite::new(seed, &dev).unwrap();
    let mut g = cavepi_core::rng::Rng::new(seed, 99);
    for _ in 0..3 {
        let v: Vec<f32> = (0..2 * 3 * hw[0] * hw[1]).map(|_| (g.gauss(1.5) + 0.3) as f32).collect();
        net.forward(&Tensor::from_vec(v, (2, 3, hw[0], hw[1]), &dev).unwrap(), true).unwrap();
    }
    // move the affine parameters off their initial values too
    for (k, p) in &net.params {
        if k.ends_with("bn.weight") || k.ends_with("bn.bias") || k.ends_with("head.bias") {
            let n = p.elem_count();
            let v: Vec<f32> =
                (0..n).map(|_| (g.uniform() * 0.8 + if k.ends_with("weight") { 0.6 } else { -0.4 }) as f32).collect();
            p.set(&Tensor::from_vec(v, n, &dev).unwrap()).unwrap();
        }
    }
    net
}

fn max_abs(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

#[test]
#[ignore = "peer: onnxruntime (Python); the test script runs it with --release -- --include-ignored"]
fn candle_tract_and_onnxruntime_agree_on_the_export() {
    // not square: catches an H/W swap; 256 x 256: the paper's size, where tract's rewrites of
    // dilated convolutions see other map sizes
    for hw in [[48, 64], [256, 256]] {
        agree(hw);
    }
}

fn agree(hw: [usize; 2]) {
    let mut net = trained_net(4, hw);
    let bytes = export_onnx(&net, hw, &InputConvention::imagenet_rgb(), &[("cavepi.test".into(), "1".into())]).unwrap();
    let dir = cavepi_testkit::temp_dir("train-export");
    let path = dir.join("lite.onnx");
    std::fs::write(&path, &bytes).unwrap();

    // the runtime reads our metadata
    let info = ModelInfo::read(&path).unwrap();
    let r = resolve(&info, &Requested::default()).unwrap();
    assert_eq!((r.input_hw, r.normalisation, r.channel_order), (hw, Normalisation::ImageNet, ChannelOrder::Rgb));
    assert_eq!(info.metadata.get("cavepi.classes").map(String::as_str), Some("background,caveline"));

    let seg = OnnxSegmenter::load_with(&path, SegmenterConfig { threads: Some(1), ..Default::default() }).unwrap();
    let mut g = cavepi_core::rng::Rng::new(17, 1);
    let inputs: Vec<Vec<f32>> = (0..3).map(|_| (0..3 * hw[0] * hw[1]).map(|_| g.gauss(1.2) as f32).collect()).collect();
    let mut candle_out = Vec::new();
    for x in &inputs {
        let t = Tensor::from_vec(x.clone(), (1, 3, hw[0], hw[1]), &Device::Cpu).unwrap();
        let c: Vec<f32> = net.forward(&t, false).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        let tr = seg.infer_logits(x).unwrap();
        let d = max_abs(&c, &tr);
        assert!(d <= TOL, "candle vs tract: max abs {d}");
        eprintln!("input {}: candle vs tract max abs {d:e}", candle_out.len());
        // the logits are not trivially small, so the tolerance means something
        assert!(c.iter().map(|v| v.abs()).fold(0.0, f32::max) > 0.5);
        candle_out.push(c);
    }

    let py = cavepi_testkit::peer_python(env!("CARGO_MANIFEST_DIR"), "onnxruntime, numpy", "onnxruntime numpy");
    for (i, x) in inputs.iter().enumerate() {
        let y = common::onnxruntime_logits(&py, &path, x, hw, &dir, &i.to_string());
        let d = max_abs(&candle_out[i], &y);
        assert!(d <= TOL, "candle vs onnxruntime: max abs {d}");
        eprintln!("input {i}: candle vs onnxruntime max abs {d:e}");
    }
    std::fs::remove_dir_all(&dir).ok();
}

/// `l1 - l0` per pixel of `[1, 2, H, W]` logits.
fn margins(l: &[f32]) -> Vec<f32> {
    let p = l.len() / 2;
    (0..p).map(|i| l[p + i] - l[i]).collect()
}

/// Export `net` plain and with the decision bias `delta`; through tract and onnxruntime, the
/// biased model's `l1 - l0` is the plain one's plus `delta` at every pixel and `l0` is unchanged.
fn bias_shifts_the_margin(net: NetRef<'_>, hw: [usize; 2], delta: f64, tag: &str) {
    let dir = cavepi_testkit::temp_dir(&format!("train-export-bias-{tag}"));
    let conv = InputConvention::imagenet_rgb();
    let (plain, biased) = (dir.join("plain.onnx"), dir.join("biased.onnx"));
    std::fs::write(&plain, export_onnx(net, hw, &conv, &[]).unwrap()).unwrap();
    std::fs::write(&biased, export_onnx_biased(net, hw, &conv, &[], Some(delta)).unwrap()).unwrap();
    let key = |p: &std::path::Path| ModelInfo::read(p).unwrap().metadata.get(KEY_DECISION_BIAS).cloned();
    assert_eq!(key(&plain), None);
    assert_eq!(key(&biased).map(|v| v.parse::<f64>().unwrap()), Some(delta));
    let load = |p: &std::path::Path| {
        OnnxSegmenter::load_with(p, SegmenterConfig { threads: Some(1), ..Default::default() }).unwrap()
    };
    let (sp, sb) = (load(&plain), load(&biased));
    let py = cavepi_testkit::peer_python(env!("CARGO_MANIFEST_DIR"), "onnxruntime, numpy", "onnxruntime numpy");
    let mut g = cavepi_core::rng::Rng::new(23, 4);
    for i in 0..2 {
        let x: Vec<f32> = (0..3 * hw[0] * hw[1]).map(|_| g.gauss(1.2) as f32).collect();
        let runs = [
            ("tract", sp.infer_logits(&x).unwrap(), sb.infer_logits(&x).unwrap()),
            (
                "onnxruntime",
                common::onnxruntime_logits(&py, &plain, &x, hw, &dir, &format!("p{i}")),
                common::onnxruntime_logits(&py, &biased, &x, hw, &dir, &format!("b{i}")),
            ),
        ];
        for (rt, p, b) in runs {
            let (mp, mb) = (margins(&p), margins(&b));
            let d = mp.iter().zip(&mb).map(|(a, b)| (b - a - delta as f32).abs()).fold(0.0, f32::max);
            let n = p.len() / 2;
            let d0 = max_abs(&p[..n], &b[..n]);
            eprintln!("{tag} {rt} input {i}: max |margin shift - {delta}| {d:e}, background logit max abs {d0:e}");
            assert!(d <= TOL, "{tag} {rt}: the margin moved by {delta} +- {d}");
            assert!(d0 <= TOL, "{tag} {rt}: the background logit moved by {d0}");
            // the shift changes decisions, or the test would not see a wrong channel
            assert!(mp.iter().zip(&mb).any(|(a, b)| (*a > 0.0) != (*b > 0.0)), "{tag} {rt}: no decision changed");
        }
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
#[ignore = "peer: onnxruntime (Python); the test script runs it with --release -- --include-ignored"]
fn decision_bias_shifts_the_caveline_margin_in_the_export() {
    let hw = [48, 64];
    let lite = trained_net(6, hw);
    bias_shifts_the_margin(NetRef::Lite(&lite), hw, 0.7, "lite");
    bias_shifts_the_margin(NetRef::Lite(&lite), hw, -1.3, "lite-neg");
    let small = DeepLabConfig { width_mult: 0.25, aspp_channels: 32 };
    let dl = DeepLab::new(small, 5, &Device::Cpu).unwrap();
    bias_shifts_the_margin(NetRef::DeepLab(&dl), [32, 48], 0.4, "deeplab");
}
