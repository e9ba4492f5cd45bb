//! Exactness of [`SegmenterConfig::eager_im2col`] (tract's eager rather than lazy im2col, set
//! through a knob scope around the load): on both fixtures it gives the lazy plan's logits (the
//! same products in the same order; measured bit-identical) and PyTorch's within the fixture
//! bounds, with the same argmax, on 1 and 2 threads; and the scope does not outlive the load.

use std::path::Path;

use cavepi_onnx::{OnnxSegmenter, SegmenterConfig};
use tract_onnx::prelude::*;
use tract_onnx::tract_core::knobs::KnobScope;

mod rewrite_common;
use rewrite_common::*;

/// Eager vs lazy: the same products; only the summation order may change.
const EAGER_MAX_ABS: f32 = 1e-5;

/// Everything else at its default (the other rewrites on, eager im2col on).
fn cfg(eager: bool, threads: usize) -> SegmenterConfig {
    SegmenterConfig { eager_im2col: eager, threads: Some(threads), ..Default::default() }
}

fn check_fixture(stem: &str) {
    let fx = Fixture::load(stem);
    let model = &fx.model;
    let lazy = fx.logits(cfg(false, 1));
    for threads in [1, 2] {
        let fast = fx.logits(cfg(true, threads));
        fx.assert_close(&format!("eager ({threads} thr)"), &fast, "lazy", &lazy, EAGER_MAX_ABS);
    }
    // The knobs do change the plan (tract's own optimisation in the scope has fewer lazy
    // im2col nodes), and the scope ended with the load: tract's optimisation on this thread
    // after an eager load is the lazy one again. Not none: tract keeps lazy im2col, whatever
    // the knobs, for a convolution whose output channels fit in one row panel of the CPU's
    // matrix kernel (tract-core's `should_use_lazy`: with one panel both gather the same
    // elements). On AVX2 that leaves none in these models; on AVX-512, whose kernels have
    // more rows, three in the tiny one.
    let lazy_ops = || lazy_im2col_ops(model, None);
    let before = lazy_ops();
    assert!(before > 0, "{stem}: tract's default plan has no lazy im2col to replace");
    let scope = KnobScope::new([
        ("TRACT_LAZY_IM2COL_MIN_KERNEL", "1000000"),
        ("TRACT_LAZY_IM2COL_MAX_EAGER_BYTES", "100000000000"),
    ])
    .unwrap();
    let after = lazy_im2col_ops(model, Some(&scope));
    println!("{stem}: lazy im2col nodes {before} by default, {after} with the knobs");
    assert!(after < before, "{stem}: the knobs left all {before} lazy im2col nodes");
    OnnxSegmenter::load_with(model, cfg(true, 1)).expect("load");
    assert_eq!(lazy_ops(), before, "{stem}: the eager scope leaked out of the load");
}

/// LazyIm2col nodes in tract's optimised plan of `model` (as exported), optimised in `scope`.
fn lazy_im2col_ops(model: &Path, scope: Option<&KnobScope>) -> usize {
    let m = tract_onnx::onnx().model_for_path(model).unwrap();
    let typed = m.with_input_fact(0, f32::fact([1, 3, 256, 256]).into()).unwrap().into_typed().unwrap();
    let opt = match scope {
        Some(s) => s.enter(|| typed.into_optimized()).unwrap(),
        None => typed.into_optimized().unwrap(),
    };
    opt.nodes().iter().filter(|n| n.op().name() == "LazyIm2col").count()
}

#[test]
fn tiny_model_eager_im2col_is_exact() {
    check_fixture("deeplabv3_mnv3l_w025_tiny");
}

#[test]
fn full_model_eager_im2col_is_exact() {
    check_fixture("deeplabv3_mnv3l_full_bncal");
}
