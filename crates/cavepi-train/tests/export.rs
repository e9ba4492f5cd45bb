//! The export round trip: candle's forward, cavepi's tract runtime and onnxruntime (the Python
//! peer) agree on the exported `lite` within max abs 1e-4 on random inputs, and the runtime
//! reads the metadata. A missing onnxruntime fails the test (testkit policy), it never skips
//! quietly unless there is no Python at all.

use std::process::Command;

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
        let xin = dir.join(format!("x{i}.f32"));
        let yout = dir.join(format!("y{i}.f32"));
        std::fs::write(&xin, x.iter().flat_map(|v| v.to_le_bytes()).collect::<Vec<u8>>()).unwrap();
        let script = format!(
            "import numpy as np, onnxruntime as ort\n\
             s = ort.InferenceSession({m:?}, providers=['CPUExecutionProvider'])\n\
             x = np.fromfile({x:?}, dtype='<f4').reshape(1, 3, {h}, {w})\n\
             y = s.run(['logits'], {{'input': x}})[0]\n\
             assert y.shape == (1, 2, {h}, {w}), y.shape\n\
             y.astype('<f4').tofile({y:?})\n",
            m = path.to_str().unwrap(),
            x = xin.to_str().unwrap(),
            y = yout.to_str().unwrap(),
            h = hw[0],
            w = hw[1]
        );
        let o = Command::new(&py).args(["-c", &script]).output().unwrap();
        assert!(o.status.success(), "onnxruntime peer failed: {}", String::from_utf8_lossy(&o.stderr));
        let y: Vec<f32> = std::fs::read(&yout)
            .unwrap()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        let d = max_abs(&candle_out[i], &y);
        assert!(d <= TOL, "candle vs onnxruntime: max abs {d}");
        eprintln!("input {i}: candle vs onnxruntime max abs {d:e}");
    }
    std::fs::remove_dir_all(&dir).ok();
}
