//! Exactness and preconditions of the explicit padding of depthwise convolutions
//! ([`cavepi_onnx::rewrite_pad`]): on both fixtures the padded model gives the unpadded model's
//! logits (to float rounding; measured bit-identical) and PyTorch's within the fixture bounds,
//! with the same argmax, on 1 and 2 threads; on synthetic models it fires where its
//! preconditions hold (and is exact there, also multi-threaded) and leaves every other
//! convolution, and then the whole model, byte for byte as it was.

use cavepi_onnx::rewrite::read_model_proto;
use cavepi_onnx::rewrite_pad::{pad_depthwise_borders, MAX_INTERIOR_FRACTION};
use cavepi_onnx::SegmenterConfig;

mod rewrite_common;
use rewrite_common::*;

/// Padded vs unpadded: the same products, plus exact zeros; only the summation order may change.
const PAD_MAX_ABS: f32 = 1e-5;

/// Everything else at its default (the other rewrites on, eager im2col on).
fn cfg(pad: bool, threads: usize) -> SegmenterConfig {
    SegmenterConfig { pad_depthwise_borders: pad, threads: Some(threads), ..Default::default() }
}

fn check_fixture(stem: &str) {
    let fx = Fixture::load(stem);
    // What fires: the backbone's three 5x5 dilation-2 depthwise convolutions at 16x16
    // (blocks 13, 14, 15), a quarter of whose outputs read no padding.
    let mut proto = read_model_proto(&fx.model).expect("read");
    let padded = pad_depthwise_borders(&mut proto, &[1, 3, 256, 256], &fx.model).expect("pad");
    println!("{stem}: padded {padded:?}");
    assert_eq!(padded.len(), 3, "{padded:?}");
    for (p, block) in padded.iter().zip([13, 14, 15]) {
        assert!(p.node.contains(&format!("backbone.{block}/")), "{p:?}");
        assert_eq!((p.kernel, p.dilations, p.pads), ([5, 5], [2, 2], [4; 4]), "{p:?}");
        assert_eq!(&p.input_chw[1..], &[16, 16]);
        assert!((p.interior_fraction - 0.25).abs() < 1e-12);
    }

    let plain = fx.logits(cfg(false, 1));
    for threads in [1, 2] {
        let fast = fx.logits(cfg(true, threads));
        fx.assert_close(&format!("padded ({threads} thr)"), &fast, "unpadded", &plain, PAD_MAX_ABS);
    }
}

#[test]
fn tiny_model_padding_is_exact() {
    check_fixture("deeplabv3_mnv3l_w025_tiny");
}

#[test]
fn full_model_padding_is_exact() {
    check_fixture("deeplabv3_mnv3l_full_bncal");
}

// ---- synthetic models: input -> 1x1 conv (3 -> C) -> the convolution under test ----

/// The padding fires on `spec` and gives the unpadded logits, on 1 and 2 threads.
fn assert_padded_exact(spec: &ConvSpec) {
    let proto = model(spec);
    let (padded, done) = rewritten(&proto, spec.hw, pad_depthwise_borders);
    assert_eq!(done.len(), 1, "{done:?}");
    assert_eq!(done[0].node, "dilated");
    assert!(done[0].interior_fraction <= MAX_INTERIOR_FRACTION);
    let graph = padded.graph.as_ref().unwrap();
    let conv = graph.node.iter().find(|n| n.name == "dilated").unwrap();
    assert!(conv.attribute.iter().any(|a| a.name == "pads" && a.ints == [0; 4]));
    assert_eq!(graph.node.iter().filter(|n| n.op_type == "Concat").count(), 2);
    assert_inputs_not_shadowed(&proto, &padded);
    assert_same_logits(&proto, &padded, spec.hw, cfg, 1e-5);
}

/// The padding must not fire on `spec`, and must leave the model byte for byte as it was.
fn assert_not_padded(spec: &ConvSpec) {
    assert_untouched(&model(spec), spec.hw, pad_depthwise_borders);
}

#[test]
fn fires_and_is_exact_on_mostly_border_depthwise_convs() {
    // The backbone's case: 5x5, dilation 2, on 16x16 (interior 1/4).
    assert_padded_exact(&ConvSpec::same_depthwise([16, 16], [5, 5], [2, 2]));
    // No bias; a rectangular map; different dilations per axis.
    let mut s = ConvSpec::same_depthwise([16, 12], [3, 5], [4, 2]);
    s.bias = false;
    assert_padded_exact(&s);
    // Asymmetric pads that still keep the size (3 + 5 = 2 * 4).
    let mut s = ConvSpec::same_depthwise([16, 16], [5, 5], [2, 2]);
    s.pads = vec![3, 4, 5, 4];
    assert_padded_exact(&s);
    // 3x3, dilation 2, on 8x8 (interior (4/8)^2).
    assert_padded_exact(&ConvSpec::same_depthwise([8, 8], [3, 3], [2, 2]));
}

#[test]
fn does_not_fire_outside_its_preconditions() {
    let base = ConvSpec::same_depthwise([16, 16], [5, 5], [2, 2]);
    // Mostly interior: 3x3 "same" on 16x16 (interior (14/16)^2 = 0.77).
    assert_not_padded(&ConvSpec::same_depthwise([16, 16], [3, 3], [1, 1]));
    // Not depthwise: group 1.
    let mut s = base.clone();
    s.group = 1;
    assert_not_padded(&s);
    // No padding at all (a 1x1 output-size-keeping depthwise).
    assert_not_padded(&ConvSpec::same_depthwise([16, 16], [1, 1], [1, 1]));
    // auto_pad set.
    let mut s = base.clone();
    s.auto_pad = Some("SAME_UPPER");
    assert_not_padded(&s);
    // The weight can be overridden by a graph input.
    let mut s = base.clone();
    s.weight_is_graph_input = true;
    assert_not_padded(&s);
    // Opset too old.
    let mut s = base.clone();
    s.opset = 3;
    assert_not_padded(&s);
}
