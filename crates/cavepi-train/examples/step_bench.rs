//! Time training steps (forward + backward + Adam) and the eval forward of `lite` or
//! `deeplabv3-mnv3l` on the CPU:
//! `cargo run --release -p cavepi-train --example step_bench [steps] [batch] [size] [arch] [width_mult] [aspp]`
//! (defaults 5, 8, 256, `lite`; for deeplab torchvision's width 1.0 and ASPP 256).
//! The numbers are in docs/training.md; the same `lite` step on burn is /tmp/burnbench (see there).
use candle_core::{Device, Tensor};
use cavepi_train::loss::{loss, LossKind};
use cavepi_train::optim::Adam;
use cavepi_train::{DeepLabConfig, Net};

fn main() -> cavepi_train::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let arg = |i: usize, d: f64| args.get(i).and_then(|s| s.parse().ok()).unwrap_or(d);
    let (steps, n, s) = (arg(1, 5.0).max(1.0) as usize, arg(2, 8.0) as usize, arg(3, 256.0) as usize);
    let arch = args.get(4).map_or("lite", String::as_str);
    let deeplab =
        (arch != "lite").then(|| DeepLabConfig { width_mult: arg(5, 1.0), aspp_channels: arg(6, 256.0) as usize });
    let dev = Device::Cpu;
    let mut net = Net::new(arch, deeplab, 1, &dev)?;
    let mut opt = Adam::new(net.params())?;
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
        let t_fwd = t0.elapsed().as_secs_f64();
        let grads = l.backward()?;
        opt.step(net.params(), &grads, 1e-3)?;
        let lv = l.to_scalar::<f32>()?;
        let dt = t0.elapsed().as_secs_f64();
        println!("step {i}: loss {lv:.4} {dt:.3} s (forward {t_fwd:.3} s)");
        if i > 0 {
            times.push(dt);
        }
    }
    times.sort_by(|a, b| a.total_cmp(b));
    let x1 = x.narrow(0, 0, 1)?;
    let t0 = std::time::Instant::now();
    net.forward(&x1, false)?;
    let t_eval = t0.elapsed().as_secs_f64();
    println!(
        "candle {arch}{}: median step {:.3} s over {} steps (batch {n}, {s}x{s}, {} threads, {} params); eval forward of \
         1 image {t_eval:.3} s",
        deeplab.map_or(String::new(), |c| format!(" (width {}, ASPP {})", c.width_mult, c.aspp_channels)),
        times[times.len() / 2],
        times.len(),
        candle_core::utils::get_num_threads(),
        net.param_count()
    );
    Ok(())
}
