//! `infer_logits` on both fixtures as exported, with the saturated-dilation rewrite only, with
//! the previous default (and the border split, the resizes as matrix products) and with the
//! default (and the per-tap split, the depthwise padding, eager im2col), on 1 thread and on all
//! available ones, and the whole `segment` chain on a 640x480 frame.
//! Small samples (10) so it runs in a couple of minutes:
//! `cargo bench -p cavepi-onnx --bench segment`.

use std::path::{Path, PathBuf};
use std::time::Duration;

use cavepi_core::messages::RgbImage;
use cavepi_onnx::{OnnxSegmenter, SegmenterConfig};
use criterion::{criterion_group, criterion_main, Criterion};

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/fixtures")
}

fn input(stem: &str) -> Vec<f32> {
    let p = fixtures().join(format!("{stem}_input.f32"));
    let b = std::fs::read(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    b.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()
}

fn bench(c: &mut Criterion) {
    let all = std::thread::available_parallelism().map_or(1, |n| n.get());
    let mut threads = vec![1];
    if all > 1 {
        threads.push(all);
    }
    let mut g = c.benchmark_group("infer_logits");
    for (stem, short) in [("deeplabv3_mnv3l_w025_tiny", "tiny"), ("deeplabv3_mnv3l_full_bncal", "full")] {
        let x = input(stem);
        for &t in &threads {
            // plain: as exported; rewrite: the saturated-dilation rewrite only (rates 24/36);
            // previous: and the border split of the rate-12 conv and the resizes as matrix
            // products (the previous default); default: the per-tap split of the rate-12 conv
            // instead, the explicit padding of the 5x5 dilated depthwise convs, eager im2col.
            for (label, level) in [("plain", 0), ("rewrite", 1), ("previous", 2), ("default", 3)] {
                let cfg = SegmenterConfig {
                    rewrite_saturated_dilations: level >= 1,
                    split_dilated_borders: level >= 2,
                    resize_as_matmuls: level >= 2,
                    split_dilated_taps: level >= 3,
                    pad_depthwise_borders: level >= 3,
                    eager_im2col: level >= 3,
                    threads: Some(t),
                    ..Default::default()
                };
                let seg = OnnxSegmenter::load_with(fixtures().join(format!("{stem}.onnx")), cfg).expect("load");
                let name = format!("{short}/{label}/{t}thr");
                g.bench_function(name, |b| b.iter(|| seg.infer_logits(std::hint::black_box(&x)).expect("infer")));
            }
        }
    }
    g.finish();

    let mut frame = RgbImage::new(640, 480);
    for (i, v) in frame.data.iter_mut().enumerate() {
        *v = ((i * 7919) % 251) as u8;
    }
    let mut g = c.benchmark_group("segment_640x480");
    for &t in &threads {
        let cfg = SegmenterConfig { threads: Some(t), ..Default::default() };
        let seg = OnnxSegmenter::load_with(fixtures().join("deeplabv3_mnv3l_full_bncal.onnx"), cfg).expect("load");
        g.bench_function(format!("full/default/{t}thr"), |b| {
            b.iter(|| seg.segment(std::hint::black_box(&frame)).expect("segment"))
        });
    }
    g.finish();
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(10).warm_up_time(Duration::from_secs(1)).measurement_time(Duration::from_secs(3));
    targets = bench
}
criterion_main!(benches);
