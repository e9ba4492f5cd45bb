//! Numerical agreement of the onnxruntime backend with PyTorch on the fixtures, and of tract
//! with onnxruntime on the same input, through the `Segmenter` interface.
//!
//! onnxruntime is a peer (found as tests/ort_peer says): where its library cannot be found
//! these tests FAIL with the reason (run `bash scripts/test.sh`, or set CAVEPI_PYTHON to an
//! interpreter with `onnxruntime==1.32.0`, or ORT_DYLIB_PATH). The tiny fixture ships with the
//! crate; the full 44 MB one is read from ../shared/fixtures beside the checkout, and a
//! missing one fails the test with its path.
//!
//! Run with `cargo test --release -p cavepi-onnx --test ort_fixtures -- --nocapture` to see the
//! measured diffs.

use std::path::{Path, PathBuf};

use cavepi_core::messages::RgbImage;
use cavepi_onnx::{load_segmenter, Backend, OrtOptions, OrtSegmenter, Provider, Segmenter, SegmenterConfig};

mod ort_peer;

/// The required tolerance (fixture json `suggested_tolerance`): max abs diff <= 1e-4,
/// relative L2 <= 2e-5, identical argmax on every pixel. onnxruntime measured 5.9e-6 / 6.4e-6
/// from PyTorch on the tiny fixture (json).
const MAX_ABS: f32 = 1e-4;
const REL_L2: f64 = 2e-5;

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
    argmax_differ: usize,
    /// The smallest |logit1 - logit0| of the reference: how far the nearest pixel is from flipping.
    min_margin: f32,
}

/// `a` against the reference `b`.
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
    let argmax_differ = (0..plane).filter(|&i| cls(a, i) != cls(b, i)).count();
    let min_margin = (0..plane).map(|i| (b[plane + i] - b[i]).abs()).fold(f32::INFINITY, f32::min);
    Diff {
        max_abs,
        mean_abs: sum / a.len() as f64,
        rel_l2: (sq / norm.max(f64::MIN_POSITIVE)).sqrt(),
        argmax_differ,
        min_margin,
    }
}

fn check(what: &str, d: &Diff) {
    println!(
        "{what}: max abs {:.3e}, mean abs {:.3e}, rel L2 {:.3e}, {} pixels with another argmax (reference's smallest margin {:.3e})",
        d.max_abs, d.mean_abs, d.rel_l2, d.argmax_differ, d.min_margin
    );
    assert!(d.max_abs <= MAX_ABS, "{what}: max abs diff {} > {MAX_ABS}", d.max_abs);
    assert!(d.rel_l2 <= REL_L2, "{what}: relative L2 {} > {REL_L2}", d.rel_l2);
    assert_eq!(d.argmax_differ, 0, "{what}: {} pixels change class", d.argmax_differ);
}

/// The onnxruntime backend, or a loud failure: a peer that cannot run fails.
fn ort(model: &Path, cfg: SegmenterConfig) -> OrtSegmenter {
    ort_peer::ensure();
    OrtSegmenter::load_with(model, cfg, OrtOptions::default()).unwrap_or_else(|e| {
        panic!(
            "FAIL: the onnxruntime backend cannot run ({e}).\nRun `bash scripts/test.sh`, or point CAVEPI_PYTHON at a \
             Python with onnxruntime==1.32.0, or ORT_DYLIB_PATH at libonnxruntime.so"
        )
    })
}

fn check_fixture(stem: &str) {
    let dir = fixtures_for(stem);
    let model = dir.join(format!("{stem}.onnx"));
    assert!(
        model.exists(),
        "{stem}: {} is absent: the full model is one of the shared fixtures beside the repository (../shared/fixtures)",
        dir.display()
    );
    let input = read_f32(&dir.join(format!("{stem}_input.f32")));
    let torch = read_f32(&dir.join(format!("{stem}_output_torch.f32")));
    assert_eq!((input.len(), torch.len()), (3 * 256 * 256, 2 * 256 * 256));

    let o = ort(&model, SegmenterConfig::default());
    println!("{stem}: {}", o.describe());
    assert_eq!(o.backend(), Backend::OnnxRuntime);
    assert_eq!(o.input_hw(), [256, 256]);
    let y_ort = o.infer_logits(&input).expect("onnxruntime inference");
    check(&format!("{stem}: onnxruntime vs torch"), &diff(&y_ort, &torch));
    // Deterministic: a second run gives the same logits.
    assert_eq!(o.infer_logits(&input).expect("second run"), y_ort);
    drop(o);

    let t = load_segmenter(&model, Backend::Tract, SegmenterConfig::default()).expect("tract load");
    println!("{stem}: {}", t.describe());
    let y_tract = t.infer_logits(&input).expect("tract inference");
    check(&format!("{stem}: tract vs onnxruntime"), &diff(&y_tract, &y_ort));
}

#[test]
#[ignore = "peer: the onnxruntime library (Python package); the test script runs it with --release -- --include-ignored"]
fn ort_tiny_model_agrees_with_pytorch_and_tract() {
    check_fixture("deeplabv3_mnv3l_w025_tiny");
}

#[test]
#[ignore = "peer: the onnxruntime library (Python package); the test script runs it with --release -- --include-ignored"]
fn ort_full_model_agrees_with_pytorch_and_tract() {
    check_fixture("deeplabv3_mnv3l_full_bncal");
}

#[test]
#[ignore = "peer: the onnxruntime library (Python package); the test script runs it with --release -- --include-ignored"]
fn both_backends_segment_a_frame_alike_through_the_trait() {
    ort_peer::ensure();
    let model = fixtures_for("tiny").join("deeplabv3_mnv3l_w025_tiny.onnx");
    let cfg = SegmenterConfig { threads: Some(1), ..Default::default() };
    // Through `load_segmenter`, as the twin and the CLI will; fail loudly if onnxruntime is missing.
    let segs: Vec<Box<dyn Segmenter>> = Backend::ALL
        .iter()
        .map(|&b| load_segmenter(&model, b, cfg.clone()).unwrap_or_else(|e| panic!("FAIL: {b} cannot run: {e}")))
        .collect();
    let mut frame = RgbImage::new(320, 240);
    for (i, px) in frame.data.chunks_exact_mut(3).enumerate() {
        let (x, y) = (i % 320, i / 320);
        px.copy_from_slice(&[(x * 255 / 319) as u8, (y * 255 / 239) as u8, ((3 * x + y) % 256) as u8]);
    }
    let masks: Vec<_> = segs.iter().map(|s| s.segment(&frame).expect("segment")).collect();
    for (s, m) in segs.iter().zip(&masks) {
        println!("{}: {}", s.backend(), s.describe());
        assert_eq!(s.threads(), 1);
        assert_eq!(s.config(), &cfg);
        assert_eq!((m.width, m.height, m.data.len()), (320, 240, 320 * 240));
    }
    let differ = masks[0].data.iter().zip(&masks[1].data).filter(|(a, b)| a != b).count();
    println!("tract vs onnxruntime masks: {differ} of {} pixels differ", masks[0].data.len());
    assert_eq!(differ, 0);
    assert!(segs[0].describe().starts_with("tract 0.23, 1 thread,"), "{}", segs[0].describe());
    let d = segs[1].describe();
    assert!(d.starts_with("onnxruntime 1.") && d.ends_with(", 1 intra-op thread"), "{d}");
}

#[test]
#[ignore = "peer: the onnxruntime library (Python package); the test script runs it with --release -- --include-ignored"]
fn ort_reports_its_library_and_provider() {
    let model = fixtures_for("tiny").join("deeplabv3_mnv3l_w025_tiny.onnx");
    let s = ort(&model, SegmenterConfig { threads: Some(2), ..Default::default() });
    println!("{}", s.describe());
    assert!(s.dylib_path().is_file(), "{}", s.dylib_path().display());
    assert!(s.onnxruntime_version().starts_with("1."), "{}", s.onnxruntime_version());
    assert_eq!(s.threads(), 2);
    // CPU where the library has no CUDA (the pinned pip package); CUDA where it has.
    assert!(matches!(s.provider(), Provider::Cpu | Provider::Cuda));
    assert!(s.describe().contains(&format!(", {}, 2 intra-op threads", s.provider())), "{}", s.describe());
    let cpu = OrtSegmenter::load_with(
        &model,
        SegmenterConfig { threads: Some(2), ..Default::default() },
        OrtOptions { providers: vec![Provider::Cpu], ..Default::default() },
    )
    .expect("CPU provider");
    assert_eq!(cpu.provider(), Provider::Cpu);
}
