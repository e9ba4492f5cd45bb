//! Numerical agreement of tract with PyTorch on the shared fixtures, exactness of the
//! saturated-dilation rewrite, and the loader's errors on bad files.
//!
//! Run with `cargo test --release -p cavepi-onnx -- --nocapture` to see the measured diffs.
//! The fixtures live in `../shared/fixtures` beside the checkout (CI has them there too);
//! a missing fixture fails the test with its path.

use std::path::{Path, PathBuf};

use cavepi_core::messages::RgbImage;
use cavepi_onnx::{Error, OnnxSegmenter, SegmenterConfig};

/// PyTorch vs tract tolerance on the logits (|logit| <= 1.42). Both are float32 with
/// different summation orders (tract: packed matmul kernels, folded BatchNorm), so rounding
/// over ~70 layers accumulates: onnxruntime is 5.9e-6 / 8.7e-6 away from PyTorch (fixture
/// json), tract measured 8.1e-6 (tiny) and 9.2e-6 (full) on x86-64/AVX2. 2e-5 leaves 2x for
/// other CPUs' kernels while staying well under the full model's smallest argmax margin
/// (3.3e-3), so the mask cannot flip.
const TORCH_MAX_ABS: f32 = 2e-5;
/// Relative L2 error of the logits (the fixture json suggests 2e-5).
const TORCH_REL_L2: f64 = 2e-5;
/// Rewritten vs original model: the same products minus exact zeros, so only summation order
/// changes.
const REWRITE_MAX_ABS: f32 = 1e-5;
/// Fraction of pixels whose argmax must agree with PyTorch's.
const MIN_ARGMAX_AGREEMENT: f64 = 0.9999;

/// The tiny model ships with the crate (tests/fixtures, copied from ../shared/fixtures);
/// the 44 MB full model is read from ../shared/fixtures beside the checkout.
fn fixtures_for(stem: &str) -> PathBuf {
    let here = Path::new(env!("CARGO_MANIFEST_DIR"));
    if stem.contains("tiny") {
        here.join("tests/fixtures")
    } else {
        here.join("../../../shared/fixtures")
    }
}

fn read_f32(path: &Path) -> Vec<f32> {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("fixture {}: {e}", path.display()));
    bytes.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect()
}

struct Diff {
    max_abs: f32,
    mean_abs: f64,
    rel_l2: f64,
    argmax_agree: f64,
}

fn diff(a: &[f32], b: &[f32]) -> Diff {
    assert_eq!(a.len(), b.len());
    let mut max_abs = 0f32;
    let (mut sum, mut sq, mut norm) = (0f64, 0f64, 0f64);
    for (x, y) in a.iter().zip(b) {
        let d = (x - y).abs();
        max_abs = max_abs.max(d);
        sum += d as f64;
        sq += (d as f64).powi(2);
        norm += (*y as f64).powi(2);
    }
    let plane = a.len() / 2;
    let cls = |l: &[f32], i: usize| l[plane + i] > l[i];
    let agree = (0..plane).filter(|&i| cls(a, i) == cls(b, i)).count();
    Diff {
        max_abs,
        mean_abs: sum / a.len() as f64,
        rel_l2: (sq / norm.max(f64::MIN_POSITIVE)).sqrt(),
        argmax_agree: agree as f64 / plane as f64,
    }
}

fn config(rewrite: bool) -> SegmenterConfig {
    SegmenterConfig { rewrite_saturated_dilations: rewrite, ..Default::default() }
}

/// Load `stem` without and with the rewrite (each once), compare with PyTorch and each other.
fn check_fixture(stem: &str) {
    let dir = fixtures_for(stem);
    assert!(
        dir.join(format!("{stem}.onnx")).exists(),
        "{stem}: {} is absent: the full model is one of the shared fixtures beside the repository (../shared/fixtures)",
        dir.display()
    );
    let model = dir.join(format!("{stem}.onnx"));
    let input = read_f32(&dir.join(format!("{stem}_input.f32")));
    let torch = read_f32(&dir.join(format!("{stem}_output_torch.f32")));
    assert_eq!(input.len(), 3 * 256 * 256);
    assert_eq!(torch.len(), 2 * 256 * 256);

    let plain = OnnxSegmenter::load_with(&model, config(false)).expect("load without rewrite");
    assert_eq!(plain.input_hw(), [256, 256]);
    assert!(plain.rewritten().is_empty());
    let logits = plain.infer_logits(&input).expect("infer");
    let d = diff(&logits, &torch);
    println!(
        "{stem}: tract vs torch: max abs {:.3e}, mean abs {:.3e}, rel L2 {:.3e}, argmax agreement {:.6} ({} threads)",
        d.max_abs,
        d.mean_abs,
        d.rel_l2,
        d.argmax_agree,
        plain.threads()
    );
    assert!(d.rel_l2 <= TORCH_REL_L2, "{stem}: relative L2 {}", d.rel_l2);
    assert!(d.max_abs <= TORCH_MAX_ABS, "{stem}: max abs diff {} > {TORCH_MAX_ABS}", d.max_abs);
    assert!(d.argmax_agree >= MIN_ARGMAX_AGREEMENT, "{stem}: argmax agreement {}", d.argmax_agree);
    drop(plain);

    let fast = OnnxSegmenter::load_with(&model, config(true)).expect("load with rewrite");
    let mut rates: Vec<[usize; 2]> = fast.rewritten().iter().map(|r| r.dilations).collect();
    rates.sort();
    println!("{stem}: rewritten: {:?}", fast.rewritten());
    assert_eq!(rates, vec![[24, 24], [36, 36]], "the ASPP's rate-24 and rate-36 convs, not rate 12");
    assert!(fast.rewritten().iter().all(|r| r.feature_hw == [16, 16] && r.kernel == [3, 3]));
    let logits_fast = fast.infer_logits(&input).expect("infer rewritten");
    let r = diff(&logits_fast, &logits);
    let t = diff(&logits_fast, &torch);
    println!(
        "{stem}: rewritten vs original: max abs {:.3e}, mean abs {:.3e}; rewritten vs torch: max abs {:.3e}, argmax agreement {:.6}",
        r.max_abs, r.mean_abs, t.max_abs, t.argmax_agree
    );
    assert!(r.max_abs <= REWRITE_MAX_ABS, "{stem}: rewrite changed logits by {}", r.max_abs);
    assert!(t.max_abs <= TORCH_MAX_ABS && t.argmax_agree >= MIN_ARGMAX_AGREEMENT);
}

#[test]
fn tiny_model_agrees_with_pytorch_and_rewrite_is_exact() {
    check_fixture("deeplabv3_mnv3l_w025_tiny");
}

#[test]
fn full_model_agrees_with_pytorch_and_rewrite_is_exact() {
    check_fixture("deeplabv3_mnv3l_full_bncal");
}

#[test]
fn segment_gives_a_frame_sized_mask_and_rejects_bad_frames() {
    let seg = OnnxSegmenter::load(fixtures_for("tiny").join("deeplabv3_mnv3l_w025_tiny.onnx")).expect("load");
    let mut frame = RgbImage::new(640, 480);
    for (i, px) in frame.data.chunks_exact_mut(3).enumerate() {
        let (x, y) = (i % 640, i / 640);
        px.copy_from_slice(&[(x * 255 / 639) as u8, (y * 255 / 479) as u8, ((x + y) % 256) as u8]);
    }
    let mask = seg.segment(&frame).expect("segment");
    assert_eq!((mask.width, mask.height, mask.data.len()), (640, 480, 640 * 480));
    let white = mask.data.iter().filter(|&&v| v == 255).count();
    let black = mask.data.iter().filter(|&&v| v == 0).count();
    println!("segment: {white} px 255, {black} px 0, {} in between", mask.data.len() - white - black);
    assert!(white + black > mask.data.len() / 2, "mostly 0/255");

    let bad = RgbImage { width: 640, height: 480, data: vec![0; 10] };
    assert!(matches!(seg.segment(&bad), Err(Error::Image { expected: 921600, got: 10, .. })));
    assert!(matches!(seg.segment(&RgbImage::new(0, 0)), Err(Error::Image { .. })));
    match seg.infer_logits(&[0.0; 5]) {
        Err(e @ Error::InputLength { expected: 196608, got: 5, .. }) => println!("{e}"),
        other => panic!("{other:?}"),
    }
}
