//! Adam (Kingma and Ba), exactly as PyTorch's `torch.optim.Adam` with its defaults
//! (`betas = (0.9, 0.999)`, `eps = 1e-8`, no weight decay, no AMSGrad), with its state in the
//! open so a checkpoint can carry it.

use std::collections::BTreeMap;

use candle_core::backprop::GradStore;
use candle_core::{Tensor, Var};

use crate::error::Result;

/// Adam's state: the step count and the two moment estimates of every parameter.
pub struct Adam {
    /// beta1.
    pub beta1: f64,
    /// beta2.
    pub beta2: f64,
    /// eps.
    pub eps: f64,
    /// Steps taken.
    pub t: u64,
    /// First moments by parameter name.
    pub m: BTreeMap<String, Tensor>,
    /// Second moments by parameter name.
    pub v: BTreeMap<String, Tensor>,
}

impl Adam {
    /// PyTorch's defaults, zero moments for `params`.
    pub fn new(params: &BTreeMap<String, Var>) -> Result<Self> {
        let mut m = BTreeMap::new();
        let mut v = BTreeMap::new();
        for (k, p) in params {
            m.insert(k.clone(), p.as_tensor().zeros_like()?);
            v.insert(k.clone(), p.as_tensor().zeros_like()?);
        }
        Ok(Self { beta1: 0.9, beta2: 0.999, eps: 1e-8, t: 0, m, v })
    }

    /// One update of every parameter that has a gradient in `grads`, at rate `lr`.
    pub fn step(&mut self, params: &BTreeMap<String, Var>, grads: &GradStore, lr: f64) -> Result<()> {
        self.t += 1;
        let bc1 = 1.0 - self.beta1.powi(self.t as i32);
        let bc2 = 1.0 - self.beta2.powi(self.t as i32);
        for (k, p) in params {
            let Some(g) = grads.get(p.as_tensor()) else { continue };
            // the gradient is a graph node: without detaching, each step's moments would keep
            // that step's whole forward/backward graph alive, and every graph before it (a run
            // of 400 images at 256 x 256 grew to 24 GB in 3 epochs)
            let g = g.detach();
            let g = &g;
            let (Some(m), Some(v)) = (self.m.get(k), self.v.get(k)) else { continue };
            let m = ((m * self.beta1)? + (g * (1.0 - self.beta1))?)?;
            let v = ((v * self.beta2)? + (g.sqr()? * (1.0 - self.beta2))?)?;
            // p -= lr * (m / bc1) / (sqrt(v / bc2) + eps)
            let denom = ((&v / bc2)?.sqrt()? + self.eps)?;
            let update = ((&m / bc1)? / denom)?;
            p.set(&(p.as_tensor() - (update * lr)?)?)?;
            self.m.insert(k.clone(), m);
            self.v.insert(k.clone(), v);
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn moments_do_not_keep_the_graph_alive() {
        // regression: Adam's moments held the step's gradient graph (memory grew without bound)
        let dev = Device::Cpu;
        let mut params = BTreeMap::new();
        params.insert("p".to_string(), Var::new(&[1f32, 2.0], &dev).unwrap());
        let mut opt = Adam::new(&params).unwrap();
        for _ in 0..2 {
            let loss = (params["p"].as_tensor().sqr().unwrap() * 3.0).unwrap().sum_all().unwrap();
            opt.step(&params, &loss.backward().unwrap(), 0.1).unwrap();
        }
        assert!(!opt.m["p"].track_op() && !opt.v["p"].track_op());
        assert!(!params["p"].as_tensor().track_op() || params["p"].as_tensor().is_variable());
    }

    #[test]
    fn first_steps_by_hand() {
        // f(p) = p^2 from p = 1: g = 2p. Step 1: m = 0.2, v = 0.004, m^ = 2, v^ = 4,
        // p = 1 - lr * 2 / (2 + 1e-8). The first Adam step always moves by about lr.
        let dev = Device::Cpu;
        let mut params = BTreeMap::new();
        params.insert("p".to_string(), Var::new(&[1f32], &dev).unwrap());
        let mut opt = Adam::new(&params).unwrap();
        let mut p = 1f64;
        let (mut m, mut v) = (0f64, 0f64);
        for t in 1..=3 {
            let loss = params["p"].as_tensor().sqr().unwrap().sum_all().unwrap();
            let grads = loss.backward().unwrap();
            opt.step(&params, &grads, 0.1).unwrap();
            let g = 2.0 * p;
            m = 0.9 * m + 0.1 * g;
            v = 0.999 * v + 0.001 * g * g;
            p -= 0.1 * (m / (1.0 - 0.9f64.powi(t))) / ((v / (1.0 - 0.999f64.powi(t))).sqrt() + 1e-8);
            let got = params["p"].as_tensor().to_vec1::<f32>().unwrap()[0] as f64;
            assert!((got - p).abs() < 1e-6, "step {t}: {got} vs {p}");
        }
        assert!((p - 0.7).abs() < 0.01, "three steps of about lr each: {p}");
        assert_eq!(opt.t, 3);
    }
}
