//! Time a training step (forward + backward + Adam) of `lite` at batch 8, 256 x 256 on the CPU:
//! `cargo run --release -p cavepi-train --example step_bench [steps] [batch] [size]`.
//! The numbers are in docs/training.md; the same step on burn is /tmp/burnbench (see there).
use candle_core::{Device, Tensor};
use cavepi_train::loss::{loss, LossKind};
use cavepi_train::optim::Adam;
use cavepi_train::Lite;

fn main() -> cavepi_train::Result<()> {
    let arg = |i: usize, d: usize| std::env::args().nth(i).and_then(|s| s.parse().ok()).unwrap_or(d);
    let (steps, n, s) = (arg(1, 5).max(1), arg(2, 8), arg(3, 256));
    let dev = Device::Cpu;
    let mut net = Lite::new(1, &dev)?;
    let mut opt = Adam::new(&net.params)?;
    let mut g = cavepi_core::rng::Rng::new(7, 7);
    let x: Vec<f32> = (0..n * 3 * s * s).map(|_| g.gauss(1.0) as f32).collect();
    let x = Tensor::from_vec(x, (n, 3, s, s), &dev)?;
    let t: Vec<f32> = (0..n * s * s).map(|i| ((i / 7) % 5 == 0) as u8 as f32).collect();
    let t = Tensor::from_vec(t, (n, 1, s, s), &dev)?;
    let mut times = Vec::new();
    for i in 0..=steps {
        let t0 = std::time::Instant::now();
        let logits = net.forward(&x, true)?;
        let l = loss(LossKind::Ce, &logits, &t)?;
        let grads = l.backward()?;
        opt.step(&net.params, &grads, 1e-3)?;
        let lv = l.to_scalar::<f32>()?;
        let dt = t0.elapsed().as_secs_f64();
        println!("step {i}: loss {lv:.4} {dt:.3} s");
        if i > 0 {
            times.push(dt);
        }
    }
    times.sort_by(|a, b| a.total_cmp(b));
    println!(
        "candle: median step {:.3} s over {} steps (batch {n}, {s}x{s}, {} threads, {} params)",
        times[times.len() / 2],
        times.len(),
        candle_core::utils::get_num_threads(),
        net.param_count()
    );
    Ok(())
}
