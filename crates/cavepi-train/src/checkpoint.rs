//! Checkpoints: the network, the optimiser and where training stands, in one safetensors file.
//!
//! Tensors: `param/<name>` (trainable), `buffer/<name>` (batch-norm running statistics),
//! `adam.m/<name>` and `adam.v/<name>` (Adam's moments). Metadata (strings): `format`
//! (`cavepi-train checkpoint 1`), `arch`, `next_epoch` (the first epoch a resumed run trains),
//! `adam_t` (Adam's step count), `best_miou`, `config` (the [`TrainConfig`] as JSON) and
//! `history` (every epoch's record so far, JSON). Parameter names are PyTorch's state-dict
//! names (`lite`: `stem.conv.weight`, `stem.bn.running_mean`, ...; `deeplabv3-mnv3l`:
//! torchvision's, `backbone.0.0.weight`, ...), so the weights can be read there. `arch` is
//! `lite` or `deeplabv3-mnv3l` (its width in `config`).

use std::collections::HashMap;
use std::path::Path;

use candle_core::{Device, Tensor};

use crate::error::{Error, Result};
use crate::net::Net;
use crate::optim::Adam;
use crate::trainer::{EpochRecord, TrainConfig};

const FORMAT: &str = "cavepi-train checkpoint 1";

/// What a checkpoint restores.
pub struct Checkpoint {
    /// The network.
    pub net: Net,
    /// The optimiser.
    pub opt: Adam,
    /// The training configuration it was written with.
    pub config: TrainConfig,
    /// The next epoch to train (0-based).
    pub next_epoch: usize,
    /// Best validation mIoU so far.
    pub best_miou: f64,
    /// The records of the epochs trained.
    pub history: Vec<EpochRecord>,
}

/// Write a checkpoint.
pub fn save(
    path: &Path,
    net: &Net,
    opt: &Adam,
    config: &TrainConfig,
    next_epoch: usize,
    best_miou: f64,
    history: &[EpochRecord],
) -> Result<()> {
    let mut tensors: Vec<(String, Tensor)> = Vec::new();
    tensors.extend(net.params().iter().map(|(k, v)| (format!("param/{k}"), v.as_tensor().clone())));
    tensors.extend(net.buffers().iter().map(|(k, v)| (format!("buffer/{k}"), v.clone())));
    tensors.extend(opt.m.iter().map(|(k, v)| (format!("adam.m/{k}"), v.clone())));
    tensors.extend(opt.v.iter().map(|(k, v)| (format!("adam.v/{k}"), v.clone())));
    let meta: HashMap<String, String> = [
        ("format", FORMAT.to_string()),
        ("arch", config.arch.clone()),
        ("next_epoch", next_epoch.to_string()),
        ("adam_t", opt.t.to_string()),
        ("best_miou", format!("{best_miou:?}")),
        ("config", serde_json::to_string(config)?),
        ("history", serde_json::to_string(history)?),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect();
    // write to a temporary file and rename, so an interrupted write never leaves a torn checkpoint
    let tmp = path.with_extension("safetensors.partial");
    safetensors::serialize_to_file(tensors, Some(meta), &tmp)
        .map_err(|e| Error::Checkpoint { path: path.to_path_buf(), message: e.to_string() })?;
    std::fs::rename(&tmp, path).map_err(Error::io(path))
}

/// Read a checkpoint written by [`save`].
pub fn load(path: &Path, device: &Device) -> Result<Checkpoint> {
    let bad = |message: String| Error::Checkpoint { path: path.to_path_buf(), message };
    let bytes = std::fs::read(path).map_err(Error::io(path))?;
    let (_, header) = safetensors::SafeTensors::read_metadata(&bytes).map_err(|e| bad(e.to_string()))?;
    let meta = header.metadata().clone().ok_or_else(|| bad("no metadata: not a cavepi-train checkpoint".into()))?;
    let get = |k: &str| meta.get(k).ok_or_else(|| bad(format!("metadata has no `{k}`")));
    if get("format")? != FORMAT {
        return Err(bad(format!("format {:?}, expected {FORMAT:?}", get("format")?)));
    }
    let config: TrainConfig = serde_json::from_str(get("config")?).map_err(|e| bad(format!("config: {e}")))?;
    let history: Vec<EpochRecord> = serde_json::from_str(get("history")?).map_err(|e| bad(format!("history: {e}")))?;
    let num = |k: &str| -> Result<f64> { get(k)?.parse::<f64>().map_err(|e| bad(format!("{k}: {e}"))) };
    let next_epoch = num("next_epoch")? as usize;
    let adam_t = num("adam_t")? as u64;
    let best_miou = num("best_miou")?;
    if get("arch")? != &config.arch {
        return Err(bad(format!("metadata arch {:?} but config arch {:?}", get("arch")?, config.arch)));
    }
    let tensors = candle_core::safetensors::load_buffer(&bytes, device).map_err(|e| bad(e.to_string()))?;
    let mut net = Net::new(&config.arch, config.deeplab, config.seed, device).map_err(|e| bad(e.to_string()))?;
    let mut opt = Adam::new(net.params())?;
    let take = |prefix: &str, name: &str, like: &Tensor| -> Result<Tensor> {
        let key = format!("{prefix}/{name}");
        let t = tensors.get(&key).ok_or_else(|| bad(format!("missing tensor {key}")))?;
        if t.dims() != like.dims() {
            return Err(bad(format!("{key} has shape {:?}, the network wants {:?}", t.dims(), like.dims())));
        }
        Ok(t.clone())
    };
    for (k, v) in net.params() {
        v.set(&take("param", k, v.as_tensor())?)?;
        opt.m.insert(k.clone(), take("adam.m", k, v.as_tensor())?);
        opt.v.insert(k.clone(), take("adam.v", k, v.as_tensor())?);
    }
    let names: Vec<String> = net.buffers().keys().cloned().collect();
    for k in names {
        let t = take("buffer", &k, &net.buffers()[&k])?;
        net.buffers_mut().insert(k, t);
    }
    opt.t = adam_t;
    if let Net::DeepLab(d) = &mut net {
        // one training-mode forward per Adam step: the dropout masks continue where they stopped
        d.train_forwards = adam_t;
    }
    Ok(Checkpoint { net, opt, config, next_epoch, best_miou, history })
}
