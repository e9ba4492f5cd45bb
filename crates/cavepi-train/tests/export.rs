//! The export round trip: candle's forward, cavepi's tract runtime and onnxruntime (the Python
//! peer) agree on the exported `lite` within max abs 1e-4 on random inputs, and the runtime
//! reads the metadata. A missing Python or onnxruntime fails the test (testkit policy).

mod common;

use candle_core::{Device, Tensor};
use cavepi_onnx::metadata::{resolve, ModelInfo, Requested};
use cavepi_onnx::{ChannelOrder, Normalisation, OnnxSegmenter, SegmenterConfig};
use cavepi_train::export::export_onnx;
use cavepi_train::{InputConvention, Lite};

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
