//! Exactness and preconditions of the border split of dilated convolutions
//! ([`cavepi_onnx::rewrite_borders`]): on both fixtures the split model gives the unsplit
//! model's logits (to float rounding) and PyTorch's within the fixture bounds, with the same
//! argmax; on synthetic one-convolution models it fires where its preconditions hold (and is
//! exact there, also multi-threaded), and leaves every other convolution untouched.

use cavepi_onnx::rewrite::read_model_proto;
use cavepi_onnx::rewrite_borders::{split_dilated_borders, MAX_KEPT_FRACTION};
use cavepi_onnx::SegmenterConfig;

mod rewrite_common;
use rewrite_common::*;

/// Split vs unsplit: the same products minus exact zeros, only the summation order changes.
const SPLIT_MAX_ABS: f32 = 1e-5;

/// The saturated rewrite and the border split on or off; the per-tap split off (it would take
/// the convolution first), the rest at its default.
fn cfg(saturated: bool, split: bool, threads: usize) -> SegmenterConfig {
    SegmenterConfig {
        rewrite_saturated_dilations: saturated,
        split_dilated_borders: split,
        split_dilated_taps: false,
        threads: Some(threads),
        ..Default::default()
    }
}

fn check_fixture(stem: &str) {
    let fx = Fixture::load(stem);
    // What fires: exactly the ASPP's rate-12 3x3 at 16x16, in 9 blocks keeping 1/4.
    let mut proto = read_model_proto(&fx.model).expect("read");
    let split = split_dilated_borders(&mut proto, &[1, 3, 256, 256], &fx.model).expect("split");
    println!("{stem}: split {split:?}");
    assert_eq!(split.len(), 1, "{split:?}");
    assert_eq!(split[0].dilations, [12, 12]);
    assert_eq!(split[0].feature_hw, [16, 16]);
    assert_eq!(split[0].kernel, [3, 3]);
    assert_eq!(split[0].parts, 9);
    assert!((split[0].kept_fraction - 0.25).abs() < 1e-12);

    let plain = fx.logits(cfg(false, false, 1));
    for (saturated, threads) in [(false, 1), (true, 1), (true, 2)] {
        let fast = fx.logits(cfg(saturated, true, threads));
        let reference = if saturated { fx.logits(cfg(true, false, 1)) } else { plain.clone() };
        let what = format!("split (saturated {saturated}, {threads} thr)");
        fx.assert_close(&what, &fast, "unsplit", &reference, SPLIT_MAX_ABS);
        assert_eq!(argmax(&fast), argmax(&plain), "{stem}: argmax differs from the unsplit model");
    }
}

#[test]
fn tiny_model_split_is_exact() {
    check_fixture("deeplabv3_mnv3l_w025_tiny");
}

#[test]
fn full_model_split_is_exact() {
    check_fixture("deeplabv3_mnv3l_full_bncal");
}

// ---- synthetic one-convolution models ----

/// Split fires on `spec` and gives the unsplit logits, on 1 and 2 threads.
fn assert_split_exact(spec: &ConvSpec, blocks: usize) {
    let (_, done) = assert_split_once(spec, blocks, split_dilated_borders, |on, threads| cfg(false, on, threads));
    assert!(done.kept_fraction <= MAX_KEPT_FRACTION);
}

/// Split must not fire on `spec`, and must leave the model byte for byte as it was.
fn assert_not_split(spec: &ConvSpec) {
    assert_untouched(&model(spec), spec.hw, split_dilated_borders);
}

#[test]
fn fires_and_is_exact_on_aspp_like_convs() {
    for (spec, parts) in aspp_like_convs() {
        assert_split_exact(&spec, parts);
    }
}

#[test]
fn does_not_fire_outside_its_preconditions() {
    let base = ConvSpec::same([16, 16], [3, 3], [12, 12]);
    // Dilation 1 (almost every tap reads real input: kept fraction 0.88).
    assert_not_split(&ConvSpec::same([16, 16], [3, 3], [1, 1]));
    // Rate 6 at 16x16: kept (36/48)^2 = 0.56 > 0.5 -> not (rate 10: (28/48)^2 = 0.34 fires).
    assert_not_split(&ConvSpec::same([16, 16], [3, 3], [6, 6]));
    // Saturated (rate >= size): one centre block, the saturated rewrite's job.
    assert_not_split(&ConvSpec::same([16, 16], [3, 3], [24, 24]));
    // And what no split applies to (opset 9 is too old for Slice with inputs).
    for (what, s) in outside_split_preconditions(&base, 9) {
        println!("not split: {what}");
        assert_not_split(&s);
    }
}

#[test]
fn rate_10_on_16_fires() {
    assert_split_exact(&ConvSpec::same([16, 16], [3, 3], [10, 10]), 9);
}

#[test]
fn new_names_do_not_shadow_the_graph_input() {
    // The model input named like what the split of the first block would write: its slice's
    // bounds and output, its convolution's output, the first band's concatenation.
    let spec = ConvSpec::same([16, 16], [3, 3], [12, 12]);
    for taken in
        ["dilated__border_r0c0_starts", "dilated__border_r0c0_in", "dilated__border_r0c0_out", "dilated__border_r0"]
    {
        let mut proto = model(&spec);
        let graph = proto.graph.as_mut().unwrap();
        graph.input[0].name = taken.into();
        graph.node[0].input[0] = taken.into();
        let (split, done) = rewritten(&proto, spec.hw, split_dilated_borders);
        assert_eq!(done.len(), 1, "{taken}: {done:?}");
        assert_inputs_not_shadowed(&proto, &split);
        assert_same_logits(&proto, &split, spec.hw, |on, threads| cfg(false, on, threads), 1e-5);
    }
}
