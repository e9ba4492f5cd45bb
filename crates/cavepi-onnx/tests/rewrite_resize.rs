//! Exactness and preconditions of the bilinear-resize-as-matrix-products rewrite
//! ([`cavepi_onnx::rewrite_resize`]): on both fixtures the rewritten model gives the original's
//! logits (to float rounding) and PyTorch's within the fixture bounds, with the same argmax; on
//! synthetic models it fires where its preconditions hold (and matches tract's own resize
//! there, also multi-threaded), and leaves every other resize untouched.

use cavepi_onnx::rewrite::read_model_proto;
use cavepi_onnx::rewrite_resize::resize_as_matmuls;
use cavepi_onnx::SegmenterConfig;
use tract_onnx::pb::{self, tensor_proto::DataType};

mod rewrite_common;
use rewrite_common::*;

/// Rewritten vs tract's resize: two-term sums in another order, weights rounded alike.
const RESIZE_MAX_ABS: f32 = 1e-5;

/// Only the resize rewrite, on or off (the other rewrites off, so it is tested alone).
fn cfg(resize: bool, threads: usize) -> SegmenterConfig {
    SegmenterConfig {
        rewrite_saturated_dilations: false,
        split_dilated_borders: false,
        split_dilated_taps: false,
        pad_depthwise_borders: false,
        eager_im2col: false,
        resize_as_matmuls: resize,
        threads: Some(threads),
        ..Default::default()
    }
}

fn check_fixture(stem: &str) {
    let fx = Fixture::load(stem);
    let mut proto = read_model_proto(&fx.model).expect("read");
    let done = resize_as_matmuls(&mut proto, &[1, 3, 256, 256], &fx.model).expect("rewrite");
    println!("{stem}: {done:?}");
    let mut got: Vec<([usize; 2], [usize; 2])> = done.iter().map(|r| (r.from_hw, r.to_hw)).collect();
    got.sort();
    assert_eq!(got, vec![([1, 1], [16, 16]), ([16, 16], [256, 256])]);

    let reference = fx.logits(cfg(false, 1));
    for threads in [1, 2] {
        let fast = fx.logits(cfg(true, threads));
        let what = format!("resize as matmuls ({threads} thr)");
        fx.assert_close(&what, &fast, "tract's resize", &reference, RESIZE_MAX_ABS);
    }
}

#[test]
fn tiny_model_resize_rewrite_is_exact() {
    check_fixture("deeplabv3_mnv3l_w025_tiny");
}

#[test]
fn full_model_resize_rewrite_is_exact() {
    check_fixture("deeplabv3_mnv3l_full_bncal");
}

// ---- synthetic models: input -> (Conv kxk stride k | GlobalAveragePool + Conv 1x1) -> Resize ----

#[derive(Clone)]
struct Spec {
    hw: [usize; 2],
    /// Downsampling factor before the resize; 0 = global average pool (a 1x1 map).
    down: usize,
    mode: &'static str,
    coord: Option<&'static str>,
    exclude_outside: Option<i64>,
    use_scales: bool,
    opset: i64,
}

impl Spec {
    fn new(hw: [usize; 2], down: usize) -> Self {
        Spec {
            hw,
            down,
            mode: "linear",
            coord: Some("half_pixel"),
            exclude_outside: None,
            use_scales: false,
            opset: 17,
        }
    }
}

fn tensor(name: &str, dt: DataType, raw: Vec<u8>, len: usize) -> pb::TensorProto {
    pb::TensorProto {
        name: name.into(),
        dims: vec![len as i64],
        data_type: dt as i32,
        raw_data: raw,
        ..Default::default()
    }
}

fn model(spec: &Spec) -> pb::ModelProto {
    let [h, w] = spec.hw;
    let mut init = vec![];
    let mut nodes = vec![];
    let (sh, sw) = if spec.down == 0 {
        nodes.push(pb::NodeProto {
            name: "pool".into(),
            op_type: "GlobalAveragePool".into(),
            input: vec!["input".into()],
            output: vec!["p".into()],
            ..Default::default()
        });
        init.push(f32_tensor("w", &[2, 3, 1, 1], 1));
        nodes.push(pb::NodeProto {
            name: "conv".into(),
            op_type: "Conv".into(),
            input: vec!["p".into(), "w".into()],
            output: vec!["x".into()],
            attribute: vec![attr_ints("kernel_shape", &[1, 1])],
            ..Default::default()
        });
        (1, 1)
    } else {
        let k = spec.down;
        init.push(f32_tensor("w", &[2, 3, k, k], 1));
        nodes.push(pb::NodeProto {
            name: "conv".into(),
            op_type: "Conv".into(),
            input: vec!["input".into(), "w".into()],
            output: vec!["x".into()],
            attribute: vec![
                attr_ints("kernel_shape", &[k as i64, k as i64]),
                attr_ints("strides", &[k as i64, k as i64]),
            ],
            ..Default::default()
        });
        (h / k, w / k)
    };
    let mut attribute = vec![attr_str("mode", spec.mode)];
    if let Some(c) = spec.coord {
        attribute.push(attr_str("coordinate_transformation_mode", c));
    }
    if let Some(e) = spec.exclude_outside {
        attribute.push(attr_int("exclude_outside", e));
    }
    let inputs = if spec.use_scales {
        let scales = [1.0f32, 1.0, h as f32 / sh as f32, w as f32 / sw as f32];
        init.push(tensor("scales", DataType::Float, scales.iter().flat_map(|v| v.to_le_bytes()).collect(), 4));
        vec!["x".into(), String::new(), "scales".into()]
    } else {
        let sizes = [1i64, 2, h as i64, w as i64];
        init.push(tensor("sizes", DataType::Int64, sizes.iter().flat_map(|v| v.to_le_bytes()).collect(), 4));
        vec!["x".into(), String::new(), String::new(), "sizes".into()]
    };
    let inputs = if spec.opset < 11 { vec!["x".into(), "scales".into()] } else { inputs };
    if spec.opset < 11 && !spec.use_scales {
        let scales = [1.0f32, 1.0, h as f32 / sh as f32, w as f32 / sw as f32];
        init.push(tensor("scales", DataType::Float, scales.iter().flat_map(|v| v.to_le_bytes()).collect(), 4));
    }
    nodes.push(pb::NodeProto {
        name: "resize".into(),
        op_type: "Resize".into(),
        input: inputs,
        output: vec!["output".into()],
        attribute,
        ..Default::default()
    });
    graph_model(spec.opset, nodes, init, vec![value_info("input", &[1, 3, h, w])], [h, w])
}

fn assert_rewrite_exact(spec: &Spec) {
    let proto = model(spec);
    let (rewritten, done) = rewritten(&proto, spec.hw, resize_as_matmuls);
    assert_eq!(done.len(), 1, "{done:?}");
    assert_eq!(done[0].to_hw, spec.hw);
    let graph = rewritten.graph.as_ref().unwrap();
    assert!(graph.node.iter().all(|n| n.op_type != "Resize"));
    assert_inputs_not_shadowed(&proto, &rewritten);
    assert_same_logits(&proto, &rewritten, spec.hw, cfg, 2e-6);
}

fn assert_not_rewritten(spec: &Spec) {
    assert_untouched(&model(spec), spec.hw, resize_as_matmuls);
}

#[test]
fn fires_and_matches_tracts_resize() {
    // The DeepLabV3 shapes, scaled down: 16x upsampling, and the 1x1 broadcast.
    assert_rewrite_exact(&Spec::new([64, 64], 16));
    assert_rewrite_exact(&Spec::new([32, 48], 0));
    // Rectangular, non-power-of-two factors, pytorch_half_pixel, scales instead of sizes.
    assert_rewrite_exact(&Spec::new([24, 40], 4));
    let mut s = Spec::new([30, 18], 3);
    s.coord = Some("pytorch_half_pixel");
    assert_rewrite_exact(&s);
    let mut s = Spec::new([32, 32], 8);
    s.use_scales = true;
    assert_rewrite_exact(&s);
    // No coordinate_transformation_mode attribute: half_pixel is the default.
    let mut s = Spec::new([16, 16], 2);
    s.coord = None;
    assert_rewrite_exact(&s);
}

#[test]
fn does_not_fire_outside_its_preconditions() {
    let base = Spec::new([64, 64], 16);
    for mode in ["nearest", "cubic"] {
        let mut s = base.clone();
        s.mode = mode;
        assert_not_rewritten(&s);
    }
    for coord in ["align_corners", "asymmetric", "tf_crop_and_resize", "half_pixel_symmetric"] {
        let mut s = base.clone();
        s.coord = Some(coord);
        assert_not_rewritten(&s);
    }
    let mut s = base.clone();
    s.exclude_outside = Some(1);
    assert_not_rewritten(&s);
    // Resize-10 (other coordinates) and Resize-18 (axes, antialias).
    for opset in [10, 18] {
        let mut s = base.clone();
        s.opset = opset;
        assert_not_rewritten(&s);
    }
    // An input map above MAX_INPUT_HW (80x80 = 6400 > 4096): 80x80 -> 160x160.
    assert_not_rewritten(&Spec::new([160, 160], 2));
}
