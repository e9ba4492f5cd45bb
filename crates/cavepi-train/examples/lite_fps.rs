//! Frames per second of an exported `lite` in cavepi's tract runtime on one core:
//! `cargo run --release -p cavepi-train --example lite_fps [size] [frames]`.
//! Exports a freshly initialised network (speed does not depend on the weights).
use cavepi_onnx::{OnnxSegmenter, SegmenterConfig};
use cavepi_train::{InputConvention, Lite};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let arg = |i: usize, d: usize| std::env::args().nth(i).and_then(|s| s.parse().ok()).unwrap_or(d);
    let (s, frames) = (arg(1, 256), arg(2, 200));
    let net = Lite::new(1, &candle_core::Device::Cpu)?;
    let bytes = cavepi_train::export::export_onnx(&net, [s, s], &InputConvention::imagenet_rgb(), &[])?;
    let path = std::env::temp_dir().join(format!("cavepi-lite-fps-{}.onnx", std::process::id()));
    std::fs::write(&path, &bytes)?;
    for threads in [1usize, 2] {
        let seg = OnnxSegmenter::load_with(&path, SegmenterConfig { threads: Some(threads), ..Default::default() })?;
        let x = vec![0.1f32; 3 * s * s];
        for _ in 0..10 {
            seg.infer_logits(&x)?;
        }
        let mut t = Vec::new();
        for _ in 0..frames {
            let t0 = std::time::Instant::now();
            seg.infer_logits(&x)?;
            t.push(t0.elapsed().as_secs_f64());
        }
        t.sort_by(|a, b| a.total_cmp(b));
        let med = t[t.len() / 2];
        println!(
            "lite {s}x{s} tract, {threads} thread(s): median {:.2} ms = {:.0} fps, best {:.2} ms = {:.0} fps ({} MMAC, {} bytes)",
            med * 1e3,
            1.0 / med,
            t[0] * 1e3,
            1.0 / t[0],
            cavepi_train::model::lite_macs([s, s]) / 1_000_000,
            bytes.len()
        );
    }
    std::fs::remove_file(&path).ok();
    Ok(())
}
