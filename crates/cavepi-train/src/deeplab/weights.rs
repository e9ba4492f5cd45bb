//! Weights in and out: batch norms folded into the convolutions, torchvision's ONNX export
//! (folded) and state dict in safetensors (unfolded).

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};

use super::{DeepLab, DeepLabConfig, DlConv, Layout};
use crate::error::{Error, Result};

pub(super) fn bn_names(bn: &str) -> [String; 4] {
    ["weight", "bias", "running_mean", "running_var"].map(|s| format!("{bn}.{s}"))
}

impl DeepLab {
    /// The convolution `c` with its batch norm folded in (running statistics):
    /// `(weight [cout, cin / groups, k, k], bias [cout])` as plain f32 vectors.
    pub fn folded(&self, c: &DlConv) -> Result<(Vec<f32>, Vec<f32>)> {
        let wv: Vec<f32> = self.param(&format!("{}.weight", c.conv))?.flatten_all()?.to_vec1()?;
        let Some(bn) = &c.bn else {
            return Ok((wv, self.param(&format!("{}.bias", c.conv))?.to_vec1()?));
        };
        let [g, b, m, v] = bn_names(bn);
        let g: Vec<f32> = self.param(&g)?.to_vec1()?;
        let be: Vec<f32> = self.param(&b)?.to_vec1()?;
        let rm: Vec<f32> = self.buffer(&m)?.to_vec1()?;
        let rv: Vec<f32> = self.buffer(&v)?.to_vec1()?;
        let per = wv.len() / c.cout;
        let mut fw = wv;
        let mut fb = vec![0f32; c.cout];
        for o in 0..c.cout {
            let scale = (g[o] as f64 / (rv[o] as f64 + c.bn_eps).sqrt()) as f32;
            fw[o * per..(o + 1) * per].iter_mut().for_each(|x| *x *= scale);
            fb[o] = be[o] - rm[o] * scale;
        }
        Ok((fw, fb))
    }

    /// Set every convolution from folded `(weight, bias)` pairs in [`Layout::convs`] order:
    /// a batch norm becomes the identity with the folded bias (gamma 1, beta = bias, mean 0,
    /// var = 1 - eps), so the folded eval forward reproduces the given convolutions.
    fn set_folded(&mut self, folded: Vec<(Vec<f32>, Vec<f32>)>) -> Result<()> {
        let convs: Vec<DlConv> = self.layout.convs().into_iter().cloned().collect();
        let dev = self.device.clone();
        for (c, (w, b)) in convs.iter().zip(folded) {
            self.params[&format!("{}.weight", c.conv)].set(&Tensor::from_vec(w, &c.weight_shape(), &dev)?)?;
            match &c.bn {
                Some(bn) => {
                    let [g, be, m, v] = bn_names(bn);
                    self.params[&g].set(&Tensor::ones(c.cout, DType::F32, &dev)?)?;
                    self.params[&be].set(&Tensor::from_vec(b, c.cout, &dev)?)?;
                    self.buffers.insert(m, Tensor::zeros(c.cout, DType::F32, &dev)?);
                    let var = vec![(1.0 - c.bn_eps) as f32; c.cout];
                    self.buffers.insert(v, Tensor::from_vec(var, c.cout, &dev)?);
                }
                None => self.params[&format!("{}.bias", c.conv)].set(&Tensor::from_vec(b, c.cout, &dev)?)?,
            }
        }
        Ok(())
    }

    /// Import a torchvision `deeplabv3_mobilenet_v3_large` exported to ONNX with batch norms
    /// folded (e.g. `torch.onnx.export` of `model.eval()`): the `Conv` nodes, in graph order,
    /// give the convolutions (initialiser names may be anonymous, `Identity` aliases are
    /// followed); width and ASPP channels are inferred from their shapes. `seed` is 0 (the
    /// dropout masks' seed; set [`DeepLab::seed`] to change it).
    pub fn from_onnx(path: &Path, device: &Device) -> Result<Self> {
        use prost::Message as _;
        let bad = |m: String| Error::Data { path: path.to_path_buf(), message: m };
        let bytes = std::fs::read(path).map_err(Error::io(path))?;
        let model = tract_onnx::pb::ModelProto::decode(&bytes[..]).map_err(|e| bad(format!("not ONNX: {e}")))?;
        let graph = model.graph.ok_or_else(|| bad("no graph".into()))?;
        let mut inits: HashMap<String, (Vec<usize>, Vec<f32>)> = HashMap::new();
        for t in &graph.initializer {
            if t.data_type != 1 {
                continue;
            }
            let v: Vec<f32> = if !t.raw_data.is_empty() {
                t.raw_data.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect()
            } else {
                t.float_data.clone()
            };
            inits.insert(t.name.clone(), (t.dims.iter().map(|&d| d.max(0) as usize).collect(), v));
        }
        let mut alias: HashMap<String, String> = HashMap::new();
        for n in graph.node.iter().filter(|n| n.op_type == "Identity") {
            if let (Some(i), Some(o)) = (n.input.first(), n.output.first()) {
                alias.insert(o.clone(), i.clone());
            }
        }
        let resolve = |name: &str| -> Option<&(Vec<usize>, Vec<f32>)> {
            let mut n = name.to_string();
            for _ in 0..16 {
                if let Some(t) = inits.get(&n) {
                    return Some(t);
                }
                n = alias.get(&n)?.clone();
            }
            None
        };
        let mut convs: Vec<(Vec<usize>, Vec<f32>, Vec<f32>)> = Vec::new();
        for (i, n) in graph.node.iter().filter(|n| n.op_type == "Conv").enumerate() {
            let w = n.input.get(1).and_then(|w| resolve(w)).ok_or_else(|| bad(format!("Conv #{i}: no weight")))?;
            let cout = w.0.first().copied().unwrap_or(0);
            let b = match n.input.get(2).filter(|b| !b.is_empty()) {
                Some(b) => resolve(b).ok_or_else(|| bad(format!("Conv #{i}: bias {b} not found")))?.1.clone(),
                None => vec![0.0; cout],
            };
            convs.push((w.0.clone(), w.1.clone(), b));
        }
        let shapes: Vec<Vec<usize>> = convs.iter().map(|c| c.0.clone()).collect();
        let config = infer_config(|l| {
            let want: Vec<Vec<usize>> = l.convs().iter().map(|c| c.weight_shape().to_vec()).collect();
            want == shapes
        })
        .ok_or_else(|| {
            bad(format!(
                "{} Conv nodes whose shapes match no deeplabv3_mobilenet_v3_large width (first {:?})",
                shapes.len(),
                shapes.first()
            ))
        })?;
        let mut net = DeepLab::new(config, 0, device)?;
        for (c, (_, w, b)) in net.layout.convs().iter().zip(&convs) {
            if b.len() != c.cout || w.len() != c.weight_shape().iter().product::<usize>() {
                return Err(bad(format!("{}: {} weights, {} biases do not fit {:?}", c.conv, w.len(), b.len(), c)));
            }
        }
        net.set_folded(convs.into_iter().map(|(_, w, b)| (w, b)).collect())?;
        Ok(net)
    }

    /// Import a torchvision state dict saved as safetensors (`backbone.*`, `classifier.*`,
    /// unfolded batch norms; `num_batches_tracked` and `aux_classifier.*` are ignored). Width
    /// and ASPP channels are inferred from the shapes.
    pub fn from_safetensors(path: &Path, device: &Device) -> Result<Self> {
        let bad = |m: String| Error::Checkpoint { path: path.to_path_buf(), message: m };
        let bytes = std::fs::read(path).map_err(Error::io(path))?;
        let tensors = candle_core::safetensors::load_buffer(&bytes, device).map_err(|e| bad(e.to_string()))?;
        let tensors: HashMap<String, Tensor> = tensors
            .into_iter()
            .filter(|(k, _)| !k.ends_with("num_batches_tracked") && !k.starts_with("aux_classifier."))
            .map(|(k, v)| (k.strip_prefix("module.").map(str::to_string).unwrap_or(k), v))
            .collect();
        let config = infer_config(|l| {
            l.convs().iter().all(|c| {
                tensors.get(&format!("{}.weight", c.conv)).map(|t| t.dims() == c.weight_shape()).unwrap_or(false)
            })
        })
        .ok_or_else(|| bad("the weights' shapes match no deeplabv3_mobilenet_v3_large width".into()))?;
        let mut net = DeepLab::new(config, 0, device)?;
        let mut used = 0;
        for (k, v) in &net.params {
            let t = tensors.get(k).ok_or_else(|| bad(format!("missing tensor {k}")))?;
            if t.dims() != v.dims() {
                return Err(bad(format!("{k} has shape {:?}, the network wants {:?}", t.dims(), v.dims())));
            }
            v.set(&t.to_dtype(DType::F32)?)?;
            used += 1;
        }
        let names: Vec<String> = net.buffers.keys().cloned().collect();
        for k in names {
            let t = tensors.get(&k).ok_or_else(|| bad(format!("missing tensor {k}")))?;
            if t.dims() != net.buffers[&k].dims() {
                return Err(bad(format!("{k} has shape {:?}", t.dims())));
            }
            net.buffers.insert(k, t.to_dtype(DType::F32)?);
            used += 1;
        }
        if used != tensors.len() {
            let extra: Vec<&String> =
                tensors.keys().filter(|k| !net.params.contains_key(*k) && !net.buffers.contains_key(*k)).collect();
            return Err(bad(format!("unexpected tensors {extra:?}")));
        }
        Ok(net)
    }

    /// Write the weights as a torchvision state dict in safetensors (parameters, running
    /// statistics and a zero `num_batches_tracked` (i64) per batch norm), loadable with
    /// `model.load_state_dict(safetensors.torch.load_file(path))`.
    pub fn save_safetensors(&self, path: &Path) -> Result<()> {
        let mut tensors: Vec<(String, Tensor)> = Vec::new();
        tensors.extend(self.params.iter().map(|(k, v)| (k.clone(), v.as_tensor().clone())));
        tensors.extend(self.buffers.iter().map(|(k, v)| (k.clone(), v.clone())));
        for c in self.layout.convs() {
            if let Some(bn) = &c.bn {
                tensors.push((format!("{bn}.num_batches_tracked"), Tensor::new(0i64, &self.device)?));
            }
        }
        safetensors::serialize_to_file(tensors, None, path)
            .map_err(|e| Error::Checkpoint { path: path.to_path_buf(), message: e.to_string() })
    }
}

/// The configuration whose layout `fits`: the widths torchvision's builders take, then every
/// 1/100 from 0.05 to 4; ASPP channels are read off the candidate layout's own shapes.
fn infer_config(fits: impl Fn(&Layout) -> bool) -> Option<DeepLabConfig> {
    let mut widths = vec![1.0, 0.75, 0.5, 0.35, 0.25, 1.25, 1.5, 2.0];
    widths.extend((5..=400).map(|i| i as f64 / 100.0));
    for wm in widths {
        for aspp in [256, 128, 64, 32, 16, 8, 512] {
            let cfg = DeepLabConfig { width_mult: wm, aspp_channels: aspp };
            if Layout::new(&cfg).map(|l| fits(&l)).unwrap_or(false) {
                return Some(cfg);
            }
        }
    }
    None
}
