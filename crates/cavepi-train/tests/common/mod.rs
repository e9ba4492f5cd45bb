//! Test data shared by the training tests.
#![allow(dead_code)]

use std::path::Path;
use std::process::Command;

use cavepi_core::rng::Rng;
use cavepi_train::SegData;

/// `n` images `hw` of a reddish line `2 half_width_px` wide at a random angle through the
/// middle, on a noisy sandy floor, with its mask.
pub fn lines(n: usize, hw: [usize; 2], seed: u64, half_width_px: f64) -> SegData {
    let [h, w] = hw;
    let mut g = Rng::new(seed, 5);
    let mut d = SegData { hw, ..Default::default() };
    for i in 0..n {
        let (cx, cy) = (w as f64 * (0.3 + 0.4 * g.uniform()), h as f64 * (0.3 + 0.4 * g.uniform()));
        let (s, c) = (g.uniform() * std::f64::consts::PI).sin_cos();
        let base = 90.0 + 60.0 * g.uniform();
        let mut img = Vec::with_capacity(h * w * 3);
        let mut mask = Vec::with_capacity(h * w);
        for y in 0..h {
            for x in 0..w {
                let on = ((x as f64 - cx) * s - (y as f64 - cy) * c).abs() < half_width_px;
                let px = if on { [190.0, 50.0, 45.0] } else { [base, base * 0.9, base * 0.7] };
                for v in px {
                    img.push((v + g.gauss(12.0)).clamp(0.0, 255.0) as u8);
                }
                mask.push(u8::from(on));
            }
        }
        d.images.push(img);
        d.masks.push(mask);
        d.names.push(format!("synthetic-{i}").into());
    }
    d
}

/// onnxruntime's logits `[1, 2, H, W]` of `model` on the normalised input `x` `[1, 3, H, W]`,
/// through the Python peer `py`; the tensors pass through `tag`.f32 files in `dir`.
pub fn onnxruntime_logits(py: &Path, model: &Path, x: &[f32], hw: [usize; 2], dir: &Path, tag: &str) -> Vec<f32> {
    let (xin, yout) = (dir.join(format!("x{tag}.f32")), dir.join(format!("y{tag}.f32")));
    std::fs::write(&xin, x.iter().flat_map(|v| v.to_le_bytes()).collect::<Vec<u8>>()).unwrap();
    let script = format!(
        "import numpy as np, onnxruntime as ort\n\
         s = ort.InferenceSession({m:?}, providers=['CPUExecutionProvider'])\n\
         x = np.fromfile({x:?}, dtype='<f4').reshape(1, 3, {h}, {w})\n\
         y = s.run(['logits'], {{'input': x}})[0]\n\
         assert y.shape == (1, 2, {h}, {w}), y.shape\n\
         y.astype('<f4').tofile({y:?})\n",
        m = model.to_str().unwrap(),
        x = xin.to_str().unwrap(),
        y = yout.to_str().unwrap(),
        h = hw[0],
        w = hw[1]
    );
    let o = Command::new(py).args(["-c", &script]).output().unwrap();
    assert!(o.status.success(), "onnxruntime peer failed: {}", String::from_utf8_lossy(&o.stderr));
    read_f32(&yout)
}

/// A raw little-endian f32 file.
pub fn read_f32(p: &Path) -> Vec<f32> {
    std::fs::read(p)
        .unwrap_or_else(|e| panic!("{}: {e}", p.display()))
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect()
}
