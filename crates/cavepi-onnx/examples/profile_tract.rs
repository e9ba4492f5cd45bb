//! Profiling and timing harnesses for the rewrites (they time, they do not check; an example,
//! not a test, so CI does not run them):
//! `cargo run --release -p cavepi-onnx --example profile_tract -- NAME` with NAME one of
//! - `profile_full_model`: per-node times of the full model's plan (mean of 20 runs after 3
//!   warm-ups, summed per op kind, then the `PROF_TOP` slowest nodes; `PROF_SHORT=1` shortens
//!   the op descriptions; `PROF_REWRITE=0`, `PROF_SPLIT=0`, `PROF_RESIZE=0`, `PROF_PAD=0`, `PROF_TAPS=0`,
//!   `PROF_EAGER=0` turn the rewrites and the eager-im2col knobs off one by one);
//! - `knobs`: the default configuration without / with the depthwise padding and eager im2col,
//!   and onnxruntime, interleaved (`PROF_THREADS`, `PROF_ROUNDS`, `PROF_VARIANTS` = a comma list
//!   of the variant names to run; onnxruntime needs
//!   `CAVEPI_PYTHON` or `ORT_DYLIB_PATH`);
//! - `state_reuse`: `plan.run` (a fresh state per call) vs one reused state;
//! - `interleaved_medians`: `infer_logits` medians of the plain / saturated-rewrite-only /
//!   previous-default / default configurations on 1 and 2 threads, interleaved round-robin (`PROF_ROUNDS`);
//! - `variants`: the same for pre-rewritten protos (`PROF_THREADS`).
use std::collections::HashMap;
use std::path::Path;
use std::time::Instant;

use cavepi_onnx::rewrite::{read_model_proto, rewrite_saturated_dilations};
use cavepi_onnx::rewrite_borders::split_dilated_borders;
use tract_onnx::prelude::*;
use tract_onnx::tract_core::plan::SimpleState;

fn profile_full_model() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/fixtures/deeplabv3_mnv3l_full_bncal.onnx");
    let mut proto = read_model_proto(&path).unwrap();
    let rw = std::env::var("PROF_REWRITE").ok().is_none_or(|v| v != "0");
    if rw {
        rewrite_saturated_dilations(&mut proto, &[1, 3, 256, 256], &path).unwrap();
    }
    if std::env::var("PROF_TAPS").ok().is_none_or(|v| v != "0") {
        let r = cavepi_onnx::rewrite_taps::split_dilated_taps(&mut proto, &[1, 3, 256, 256], &path).unwrap();
        println!("{r:?}");
    }
    let split = std::env::var("PROF_SPLIT").ok().is_none_or(|v| v != "0");
    if split {
        println!("{:?}", split_dilated_borders(&mut proto, &[1, 3, 256, 256], &path).unwrap());
    }
    if std::env::var("PROF_RESIZE").ok().is_none_or(|v| v != "0") {
        let r = cavepi_onnx::rewrite_resize::resize_as_matmuls(&mut proto, &[1, 3, 256, 256], &path).unwrap();
        println!("{r:?}");
    }
    if std::env::var("PROF_PAD").ok().is_none_or(|v| v != "0") {
        let r = cavepi_onnx::rewrite_pad::pad_depthwise_borders(&mut proto, &[1, 3, 256, 256], &path).unwrap();
        println!("{r:?}");
    }
    let model = tract_onnx::onnx().model_for_proto_model(&proto).unwrap();
    let model = model.with_input_fact(0, f32::fact([1, 3, 256, 256]).into()).unwrap();
    let typed = model.into_typed().unwrap();
    let eager = tract_onnx::tract_core::knobs::KnobScope::new([
        ("TRACT_LAZY_IM2COL_MIN_KERNEL", "1000000"),
        ("TRACT_LAZY_IM2COL_MAX_EAGER_BYTES", "100000000000"),
    ])
    .unwrap();
    let opt = if std::env::var("PROF_EAGER").ok().is_none_or(|v| v != "0") {
        eager.enter(|| typed.into_optimized()).unwrap()
    } else {
        typed.into_optimized().unwrap()
    };
    if std::env::var("PROF_DUMP").is_ok() {
        for n in opt.nodes() {
            let f = opt.outlet_fact(OutletId::new(n.id, 0)).unwrap();
            println!("#{:3} {:40} {:30} in={:?} out={:?}", n.id, n.name, n.op().name(), n.inputs, f);
        }
    }
    let plan = opt.into_runnable().unwrap();
    let x = Tensor::zero::<f32>(&[1, 3, 256, 256]).unwrap();
    let mut state = SimpleState::new(&plan).unwrap();
    let mut times: HashMap<usize, f64> = HashMap::new();
    let n = 20;
    for i in 0..n + 3 {
        let mut local: HashMap<usize, f64> = HashMap::new();
        state
            .run_plan_with_eval(tvec![x.clone().into_tvalue()], |ctx, st, node, inputs| {
                let t = Instant::now();
                let r = tract_onnx::tract_core::plan::eval(ctx, st, node, inputs);
                *local.entry(node.id).or_default() += t.elapsed().as_secs_f64() * 1e3;
                r
            })
            .unwrap();
        if i >= 3 {
            for (k, v) in local {
                times.entry(k).or_default().push_sum(v);
            }
        }
    }
    let m = plan.model();
    let mut v: Vec<(usize, f64)> = times.into_iter().map(|(k, t)| (k, t / n as f64)).collect();
    v.sort_by(|a, b| b.1.partial_cmp(&a.1).unwrap());
    let total: f64 = v.iter().map(|x| x.1).sum();
    println!("total {total:.2} ms (rewrite {rw}, split {split})");
    let mut by_op: HashMap<String, (f64, usize)> = HashMap::new();
    for (k, t) in &v {
        let e = by_op.entry(m.node(*k).op().name().to_string()).or_default();
        e.0 += t;
        e.1 += 1;
    }
    let mut bo: Vec<_> = by_op.into_iter().collect();
    bo.sort_by(|a, b| b.1 .0.partial_cmp(&a.1 .0).unwrap());
    for (op, (t, c)) in bo {
        println!("{op:30} {c:4} {t:8.3} ms");
    }
    let top: usize = std::env::var("PROF_TOP").ok().and_then(|v| v.parse().ok()).unwrap_or(40);
    for (k, t) in v.iter().take(top) {
        let node = m.node(*k);
        let f = m.outlet_fact(OutletId::new(*k, 0)).unwrap();
        let mut desc = format!("{:?}", node.op());
        if std::env::var("PROF_SHORT").is_ok() {
            // the kernel and k of a matmul, the patch of a depthwise
            let keep: Vec<&str> = ["mmm: [", "k: Val(", "patch: ", "c_fact: "]
                .iter()
                .filter_map(|p| desc.find(p).map(|i| &desc[i..(i + 40).min(desc.len())]))
                .collect();
            desc = keep.join(" | ");
        }
        println!("{t:7.3} ms #{k:3} {:60} {desc} -> {:?}", node.name, f.shape);
    }
}

trait PushSum {
    fn push_sum(&mut self, v: f64);
}
impl PushSum for f64 {
    fn push_sum(&mut self, v: f64) {
        *self += v;
    }
}

/// `plan.run` (a fresh state per call, what `infer_logits` does) vs one reused state, medians
/// of interleaved runs: `cargo run --release -p cavepi-onnx --example profile_tract -- state_reuse`.
fn state_reuse() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/fixtures/deeplabv3_mnv3l_full_bncal.onnx");
    let mut proto = read_model_proto(&path).unwrap();
    rewrite_saturated_dilations(&mut proto, &[1, 3, 256, 256], &path).unwrap();
    split_dilated_borders(&mut proto, &[1, 3, 256, 256], &path).unwrap();
    let model = tract_onnx::onnx().model_for_proto_model(&proto).unwrap();
    let model = model.with_input_fact(0, f32::fact([1, 3, 256, 256]).into()).unwrap();
    let plan = model.into_typed().unwrap().into_optimized().unwrap().into_runnable().unwrap();
    let x = Tensor::zero::<f32>(&[1, 3, 256, 256]).unwrap();
    let mut state = SimpleState::new(&plan).unwrap();
    let (mut fresh, mut reused) = (vec![], vec![]);
    for _ in 0..3 {
        plan.run(tvec![x.clone().into_tvalue()]).unwrap();
    }
    for _ in 0..30 {
        let t = Instant::now();
        plan.run(tvec![x.clone().into_tvalue()]).unwrap();
        fresh.push(t.elapsed().as_secs_f64() * 1e3);
        let t = Instant::now();
        state.run(tvec![x.clone().into_tvalue()]).unwrap();
        reused.push(t.elapsed().as_secs_f64() * 1e3);
    }
    let med = |v: &mut Vec<f64>| {
        v.sort_by(|a, b| a.partial_cmp(b).unwrap());
        v[v.len() / 2]
    };
    println!("plan.run (fresh state) median {:.2} ms, reused state median {:.2} ms", med(&mut fresh), med(&mut reused));
}

/// `OnnxSegmenter::infer_logits` medians, the configurations interleaved round-robin so that
/// machine noise hits them alike: `cargo run --release -p cavepi-onnx --example profile_tract -- interleaved_medians` (`PROF_ROUNDS`, default 25).
fn interleaved_medians() {
    use cavepi_onnx::{OnnxSegmenter, SegmenterConfig};
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/fixtures");
    let path = dir.join("deeplabv3_mnv3l_full_bncal.onnx");
    let b = std::fs::read(dir.join("deeplabv3_mnv3l_full_bncal_input.f32")).unwrap();
    let x: Vec<f32> = b.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
    let rounds: usize = std::env::var("PROF_ROUNDS").ok().and_then(|v| v.parse().ok()).unwrap_or(25);
    let mut segs = vec![];
    for t in [1, 2] {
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
            segs.push((format!("{label}/{t}thr"), OnnxSegmenter::load_with(&path, cfg).unwrap(), vec![]));
        }
    }
    for (_, s, _) in &segs {
        s.infer_logits(&x).unwrap();
    }
    for _ in 0..rounds {
        for (_, s, times) in segs.iter_mut() {
            let t = Instant::now();
            std::hint::black_box(s.infer_logits(&x).unwrap());
            times.push(t.elapsed().as_secs_f64() * 1e3);
        }
    }
    for (name, _, times) in segs.iter_mut() {
        times.sort_by(|a, b| a.partial_cmp(b).unwrap());
        let n = times.len();
        println!(
            "{name:22} median {:7.2} ms  (p25 {:7.2}, p75 {:7.2}, n {n})",
            times[n / 2],
            times[n / 4],
            times[3 * n / 4]
        );
    }
}

/// Pre-transformed protos, interleaved medians on `PROF_THREADS` (default 1) threads:
/// `cargo run --release -p cavepi-onnx --example profile_tract -- variants`.
fn variants() {
    use cavepi_onnx::{OnnxSegmenter, SegmenterConfig};
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/fixtures");
    let path = dir.join("deeplabv3_mnv3l_full_bncal.onnx");
    let b = std::fs::read(dir.join("deeplabv3_mnv3l_full_bncal_input.f32")).unwrap();
    let x: Vec<f32> = b.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
    let rounds: usize = std::env::var("PROF_ROUNDS").ok().and_then(|v| v.parse().ok()).unwrap_or(25);
    let threads: usize = std::env::var("PROF_THREADS").ok().and_then(|v| v.parse().ok()).unwrap_or(1);
    let shape = [1, 3, 256, 256];
    let base = read_model_proto(&path).unwrap();
    let mut a = base.clone();
    rewrite_saturated_dilations(&mut a, &shape, &path).unwrap();
    split_dilated_borders(&mut a, &shape, &path).unwrap();
    let mut bb = a.clone();
    cavepi_onnx::rewrite_resize::resize_as_matmuls(&mut bb, &shape, &path).unwrap();
    let off = SegmenterConfig {
        rewrite_saturated_dilations: false,
        split_dilated_borders: false,
        resize_as_matmuls: false,
        split_dilated_taps: false,
        pad_depthwise_borders: false,
        eager_im2col: false,
        threads: Some(threads),
        ..Default::default()
    };
    let mut segs: Vec<(&str, OnnxSegmenter, Vec<f64>)> =
        [("as exported", base), ("sat+border", a), ("sat+border+resize", bb)]
            .into_iter()
            .map(|(n, p)| (n, OnnxSegmenter::from_proto(p, &path, off.clone()).unwrap(), vec![]))
            .collect();
    let r0 = segs[0].1.infer_logits(&x).unwrap();
    for (n, s, _) in &segs {
        let r = s.infer_logits(&x).unwrap();
        let d = r.iter().zip(&r0).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
        println!("{n}: max abs vs first {d:.3e}");
    }
    for _ in 0..rounds {
        for (_, s, times) in segs.iter_mut() {
            let t = Instant::now();
            std::hint::black_box(s.infer_logits(&x).unwrap());
            times.push(t.elapsed().as_secs_f64() * 1e3);
        }
    }
    for (name, _, times) in segs.iter_mut() {
        times.sort_by(|a, b| a.partial_cmp(b).unwrap());
        let n = times.len();
        println!(
            "{name:22} {threads} thr median {:7.2} ms  (p25 {:7.2}, p75 {:7.2}, n {n})",
            times[n / 2],
            times[n / 4],
            times[3 * n / 4]
        );
    }
}

/// tract knob scopes around the load (default configuration) vs onnxruntime, interleaved
/// round-robin on `PROF_THREADS` (default 1) threads: `CAVEPI_PYTHON=/work/main/.venv/bin/python
/// cargo run --release -p cavepi-onnx --example profile_tract -- knobs`.
fn knobs() {
    use cavepi_onnx::{OnnxSegmenter, OrtOptions, OrtSegmenter, Segmenter, SegmenterConfig};
    use tract_onnx::tract_core::knobs::KnobScope;
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/fixtures");
    let path = dir.join("deeplabv3_mnv3l_full_bncal.onnx");
    let b = std::fs::read(dir.join("deeplabv3_mnv3l_full_bncal_input.f32")).unwrap();
    let x: Vec<f32> = b.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
    let rounds: usize = std::env::var("PROF_ROUNDS").ok().and_then(|v| v.parse().ok()).unwrap_or(25);
    let threads: usize = std::env::var("PROF_THREADS").ok().and_then(|v| v.parse().ok()).unwrap_or(1);
    let cfg = SegmenterConfig { threads: Some(threads), ..Default::default() };
    // name, pad_depthwise_borders, eager_im2col, split_dilated_taps, knobs
    type Variant<'a> = (&'a str, bool, bool, bool, Vec<(&'a str, &'a str)>);
    let variants: Vec<Variant> = vec![
        ("before", false, false, false, vec![]),
        ("pad", true, false, false, vec![]),
        ("eager", false, true, false, vec![]),
        ("pad+eager", true, true, false, vec![]),
        ("pad+eager+taps", true, true, true, vec![]),
    ];
    type Run = (String, Box<dyn Fn() -> Vec<f32>>, Vec<f64>);
    let mut runs: Vec<Run> = vec![];
    let only = std::env::var("PROF_VARIANTS").ok();
    let only: Option<Vec<&str>> = only.as_deref().map(|v| v.split(',').collect());
    for (name, pad, eager, taps, kv) in variants {
        if only.as_ref().is_some_and(|o| !o.contains(&name)) {
            continue;
        }
        let scope = KnobScope::new(kv).unwrap();
        let c = SegmenterConfig {
            pad_depthwise_borders: pad,
            eager_im2col: eager,
            split_dilated_taps: taps,
            ..cfg.clone()
        };
        let seg = scope.enter(|| OnnxSegmenter::load_with(&path, c)).unwrap();
        let x = x.clone();
        runs.push((format!("tract {name}"), Box::new(move || seg.infer_logits(&x).unwrap()), vec![]));
    }
    if std::env::var("CAVEPI_PYTHON").is_ok() || std::env::var("ORT_DYLIB_PATH").is_ok() {
        let ort = OrtSegmenter::load_with(&path, cfg.clone(), OrtOptions::default()).unwrap();
        let x = x.clone();
        runs.push(("onnxruntime".into(), Box::new(move || ort.infer_logits(&x).unwrap()), vec![]));
    }
    let r0 = (runs[0].1)();
    for (n, f, _) in &runs {
        let r = f();
        let d = r.iter().zip(&r0).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
        println!("{n}: max abs vs first {d:.3e}");
    }
    for _ in 0..rounds {
        for (_, f, times) in runs.iter_mut() {
            let t = Instant::now();
            std::hint::black_box(f());
            times.push(t.elapsed().as_secs_f64() * 1e3);
        }
    }
    for (name, _, times) in runs.iter_mut() {
        times.sort_by(|a, b| a.partial_cmp(b).unwrap());
        let n = times.len();
        println!(
            "{name:22} {threads} thr median {:7.2} ms  (p25 {:7.2}, p75 {:7.2}, n {n})",
            times[n / 2],
            times[n / 4],
            times[3 * n / 4]
        );
    }
}

fn main() {
    let name = std::env::args().nth(1).unwrap_or_default();
    match name.as_str() {
        "profile_full_model" => profile_full_model(),
        "state_reuse" => state_reuse(),
        "interleaved_medians" => interleaved_medians(),
        "variants" => variants(),
        "knobs" => knobs(),
        _ => {
            eprintln!("usage: profile_tract profile_full_model|state_reuse|interleaved_medians|variants|knobs");
            std::process::exit(2);
        }
    }
}
