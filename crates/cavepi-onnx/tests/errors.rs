//! The loader's typed errors on missing, corrupt and contract-breaking models, and the
//! rewrite leaving alone a convolution it cannot prove equivalent. The wrong models are built
//! here as ONNX protobufs (one Conv), written to the temp dir and loaded like any file.

use std::path::{Path, PathBuf};

use cavepi_onnx::rewrite::rewrite_saturated_dilations;
use cavepi_onnx::{Error, OnnxSegmenter, SegmenterConfig};
use prost::Message as _;
use tract_onnx::pb;

fn tmp(name: &str) -> PathBuf {
    std::env::temp_dir().join(format!("cavepi-onnx-test-{}-{name}", std::process::id()))
}

use cavepi_onnx::models::value_info;

fn ints(name: &str, v: &[i64]) -> pb::AttributeProto {
    pb::AttributeProto { name: name.into(), r#type: 7, ints: v.to_vec(), ..Default::default() }
}

/// `x: 1 x cin x hw x hw` -> Conv(w: cout x cin x k x k, dilation d, pad p) -> `y`.
fn conv_model(cin: i64, cout: i64, hw: i64, k: i64, d: i64, p: i64) -> pb::ModelProto {
    let n = (cout * cin * k * k) as usize;
    let w: Vec<u8> = (0..n).flat_map(|i| (i as f32 * 0.01 - 0.3).to_le_bytes()).collect();
    let node = pb::NodeProto {
        name: "conv".into(),
        op_type: "Conv".into(),
        input: vec!["x".into(), "w".into()],
        output: vec!["y".into()],
        attribute: vec![
            ints("kernel_shape", &[k, k]),
            ints("dilations", &[d, d]),
            ints("pads", &[p; 4]),
            ints("strides", &[1, 1]),
        ],
        ..Default::default()
    };
    let out = hw + 2 * p - d * (k - 1);
    pb::ModelProto {
        ir_version: 8,
        opset_import: vec![pb::OperatorSetIdProto { domain: String::new(), version: 17 }],
        graph: Some(pb::GraphProto {
            name: "g".into(),
            node: vec![node],
            initializer: vec![pb::TensorProto {
                name: "w".into(),
                dims: vec![cout, cin, k, k],
                data_type: 1,
                raw_data: w,
                ..Default::default()
            }],
            input: vec![value_info("x", &[1, cin, hw, hw])],
            output: vec![value_info("y", &[1, cout, out, out])],
            ..Default::default()
        }),
        ..Default::default()
    }
}

fn write(name: &str, bytes: &[u8]) -> PathBuf {
    let p = tmp(name);
    std::fs::write(&p, bytes).expect("write temp model");
    p
}

fn load(p: &Path) -> Result<OnnxSegmenter, Error> {
    OnnxSegmenter::load_with(p, SegmenterConfig { threads: Some(1), ..Default::default() })
}

#[test]
fn missing_file_is_io_error_naming_it() {
    let p = tmp("does-not-exist.onnx");
    let e = load(&p).unwrap_err();
    assert!(matches!(&e, Error::Io { path, .. } if path == &p), "{e:?}");
    assert!(e.to_string().contains("does-not-exist.onnx"), "{e}");
}

#[test]
fn corrupt_and_truncated_files_are_errors_not_panics() {
    let p = write("garbage.onnx", b"this is not a protobuf \xff\xff\xff\xff");
    let e = load(&p).unwrap_err();
    assert!(matches!(e, Error::Decode { .. }), "{e:?}");
    println!("{e}");
    let real = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/deeplabv3_mnv3l_w025_tiny.onnx");
    let bytes = std::fs::read(&real).expect("fixture");
    for cut in [10, 1000, bytes.len() / 2, bytes.len() - 3] {
        let p = write(&format!("cut{cut}.onnx"), &bytes[..cut]);
        let e = load(&p).unwrap_err();
        assert!(matches!(e, Error::Decode { .. } | Error::Tract { .. } | Error::Contract { .. }), "{e:?}");
        assert!(e.to_string().contains(&format!("cut{cut}.onnx")), "{e}");
        let _ = std::fs::remove_file(p);
    }
    let empty = write("empty.onnx", b"");
    assert!(load(&empty).is_err());
}

#[test]
fn wrong_channel_counts_are_contract_errors() {
    // Input with 4 channels.
    let p = write("in4.onnx", &conv_model(4, 2, 8, 1, 1, 0).encode_to_vec());
    let e = load(&p).unwrap_err();
    println!("{e}");
    assert!(matches!(&e, Error::Contract { what, .. } if what.contains("3 channels")), "{e:?}");
    // Output with 3 channels.
    let p = write("out3.onnx", &conv_model(3, 3, 8, 1, 1, 0).encode_to_vec());
    let e = load(&p).unwrap_err();
    println!("{e}");
    assert!(matches!(&e, Error::Contract { what, .. } if what.contains("output")), "{e:?}");
    // Output smaller than the input (3x3, no padding).
    let p = write("shrink.onnx", &conv_model(3, 2, 8, 3, 1, 0).encode_to_vec());
    let e = load(&p).unwrap_err();
    println!("{e}");
    assert!(matches!(&e, Error::Contract { what, .. } if what.contains("1x2x8x8")), "{e:?}");
    // A correct one loads, and its logits have the right size.
    let p = write("ok.onnx", &conv_model(3, 2, 8, 1, 1, 0).encode_to_vec());
    let s = load(&p).expect("a 1x1 conv 3 -> 2 fits the contract");
    assert_eq!(s.infer_logits(&[0.5; 3 * 64]).unwrap().len(), 2 * 64);
}

#[test]
fn rewrite_only_where_provably_exact() {
    let path = Path::new("synthetic.onnx");
    // Dilation 8 on an 8x8 map with pad 8: rewritten.
    let mut m = conv_model(3, 2, 8, 3, 8, 8);
    let done = rewrite_saturated_dilations(&mut m, &[1, 3, 8, 8], path).unwrap();
    assert_eq!(done.len(), 1);
    // Dilation 7 on an 8x8 map: the corner taps reach the far pixel, must stay.
    let mut m = conv_model(3, 2, 8, 3, 7, 7);
    assert!(rewrite_saturated_dilations(&mut m, &[1, 3, 8, 8], path).unwrap().is_empty());
    // Padding not equal to the dilation: must stay.
    let mut m = conv_model(3, 2, 8, 3, 8, 4);
    assert!(rewrite_saturated_dilations(&mut m, &[1, 3, 8, 8], path).unwrap().is_empty());

    // And the rewritten one computes the same thing as the original on tract.
    let orig = write("sat.onnx", &conv_model(3, 2, 8, 3, 8, 8).encode_to_vec());
    let cfg = |r| SegmenterConfig { rewrite_saturated_dilations: r, threads: Some(1), ..Default::default() };
    let a = OnnxSegmenter::load_with(&orig, cfg(false)).unwrap();
    let b = OnnxSegmenter::load_with(&orig, cfg(true)).unwrap();
    assert_eq!(b.rewritten().len(), 1);
    let x: Vec<f32> = (0..3 * 64).map(|i| ((i * 37) % 11) as f32 / 5.0 - 1.0).collect();
    let (ya, yb) = (a.infer_logits(&x).unwrap(), b.infer_logits(&x).unwrap());
    let max = ya.iter().zip(&yb).map(|(p, q)| (p - q).abs()).fold(0f32, f32::max);
    assert!(max <= 1e-6, "{max}");
}
