//! Exactness and preconditions of the per-tap split of dilated convolutions
//! ([`cavepi_onnx::rewrite_taps`]): on both fixtures the split model gives the unsplit model's
//! logits (to float rounding: the summation order changes) and PyTorch's within the fixture
//! bounds, with the same argmax, on 1 and 2 threads; on synthetic one-convolution models it
//! fires where its preconditions hold (and is exact to rounding there, also multi-threaded),
//! and leaves every other convolution, and then the whole model, byte for byte as it was.

use cavepi_onnx::rewrite::read_model_proto;
use cavepi_onnx::rewrite_taps::{split_dilated_taps, MAX_PIXELS};
use cavepi_onnx::SegmenterConfig;

mod rewrite_common;
use rewrite_common::*;

/// Split vs unsplit: the same products minus exact zeros, summed in another order.
const SPLIT_MAX_ABS: f32 = 1e-5;

/// The per-tap split on or off; the border split off (so that "off" is the unsplit
/// convolution), the rest at its default.
fn cfg(taps: bool, threads: usize) -> SegmenterConfig {
    SegmenterConfig {
        split_dilated_taps: taps,
        split_dilated_borders: false,
        threads: Some(threads),
        ..Default::default()
    }
}

fn check_fixture(stem: &str) {
    let fx = Fixture::load(stem);
    let model = &fx.model;
    // What fires: exactly the ASPP's rate-12 3x3 at 16x16 (after the saturated rewrite, which
    // the segmenter applies first; without it rates 24/36 are one centre block and do not
    // qualify either), keeping 1/4 of the products, and the head's 3x3 at 16x16 (dilation 1,
    // keeping (46/48)^2), 9 taps each.
    for saturated_first in [false, true] {
        let mut proto = read_model_proto(model).expect("read");
        if saturated_first {
            cavepi_onnx::rewrite::rewrite_saturated_dilations(&mut proto, &[1, 3, 256, 256], model).expect("rw");
        }
        let split = split_dilated_taps(&mut proto, &[1, 3, 256, 256], model).expect("split");
        println!("{stem}: split {split:?}");
        assert_eq!(split.len(), 2, "{split:?}");
        assert!(split[0].node.ends_with("convs.1/convs.1.0/Conv"), "{split:?}");
        assert_eq!(split[0].dilations, [12, 12]);
        assert!((split[0].kept_fraction - 0.25).abs() < 1e-12);
        assert!(split[1].node.ends_with(".1/Conv"), "{split:?}");
        assert_eq!(split[1].dilations, [1, 1]);
        assert!((split[1].kept_fraction - (46.0f64 / 48.0).powi(2)).abs() < 1e-12);
        for s in &split {
            assert_eq!((s.feature_hw, s.kernel, s.parts), ([16, 16], [3, 3], 9), "{s:?}");
        }
    }

    let plain = fx.logits(cfg(false, 1));
    for threads in [1, 2] {
        let fast = fx.logits(cfg(true, threads));
        fx.assert_close(&format!("per-tap ({threads} thr)"), &fast, "unsplit", &plain, SPLIT_MAX_ABS);
    }
}

#[test]
fn tiny_model_tap_split_is_exact() {
    check_fixture("deeplabv3_mnv3l_w025_tiny");
}

#[test]
fn full_model_tap_split_is_exact() {
    check_fixture("deeplabv3_mnv3l_full_bncal");
}

// ---- synthetic one-convolution models ----

/// The per-tap split fires on `spec` in `taps` taps and gives the unsplit logits (to
/// rounding), on 1 and 2 threads.
fn assert_split_exact(spec: &ConvSpec, taps: usize) {
    assert!(spec.hw[0] * spec.hw[1] <= MAX_PIXELS);
    let (split, _) = assert_split_once(spec, taps, split_dilated_taps, cfg);
    let graph = split.graph.as_ref().unwrap();
    assert_eq!(graph.node.iter().filter(|n| n.op_type == "Conv").count(), 1 + taps);
}

/// The per-tap split must not fire on `spec`, and must leave the model byte for byte as it was.
fn assert_not_split(spec: &ConvSpec) {
    assert_untouched(&model(spec), spec.hw, split_dilated_taps);
}

#[test]
fn fires_and_is_exact_on_aspp_like_convs() {
    for (spec, parts) in aspp_like_convs() {
        assert_split_exact(&spec, parts);
    }
    // Not dilated ("same" 3x3, as the head's), rate 6, and a map of exactly MAX_PIXELS.
    assert_split_exact(&ConvSpec::same([16, 16], [3, 3], [1, 1]), 9);
    assert_split_exact(&ConvSpec::same([16, 16], [3, 3], [6, 6]), 9);
    assert_split_exact(&ConvSpec::same([32, 32], [3, 3], [1, 1]), 9);
    // More channels.
    let mut s = ConvSpec::same([16, 16], [3, 3], [12, 12]);
    s.channels = 24;
    assert_split_exact(&s, 9);
}

#[test]
fn does_not_fire_outside_its_preconditions() {
    let base = ConvSpec::same([16, 16], [3, 3], [12, 12]);
    // A map larger than MAX_PIXELS (33 x 32 > 1024), dilated or not.
    assert_not_split(&ConvSpec::same([33, 32], [3, 3], [1, 1]));
    assert_not_split(&ConvSpec::same([33, 32], [3, 3], [12, 12]));
    // Saturated (rate >= size): the centre tap only, the saturated rewrite's job.
    assert_not_split(&ConvSpec::same([16, 16], [3, 3], [24, 24]));
    // A 1x1 kernel: one block.
    assert_not_split(&ConvSpec::same([16, 16], [1, 1], [1, 1]));
    // And what no split applies to (opset 10 is too old for Pad with inputs).
    for (what, s) in outside_split_preconditions(&base, 10) {
        println!("not split: {what}");
        assert_not_split(&s);
    }
}
