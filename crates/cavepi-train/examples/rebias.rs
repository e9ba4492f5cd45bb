//! Re-export a training checkpoint as ONNX with a decision bias of your choice, to see what a
//! network's operating point does (docs/training.md, "Recipes that did worse", has a sweep):
//! `cargo run --release -p cavepi-train --example rebias CKPT DELTA OUT.onnx`.
//! `DELTA` is added to the caveline logit (`l1 - l0 + DELTA > 0` is caveline; negative is
//! stricter); the shipped model is `models/lite-default.safetensors` with -1.3 (the model
//! shipped before it, `git show 7234e84:models/lite-default.safetensors`, with -0.3).
//! `cavepi train` chooses the bias itself (`--calibrate-bias`); this only re-exports, it
//! trains nothing.
use cavepi_train::trainer::Trainer;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [ckpt, delta, out] = args.as_slice() else {
        return Err(
            "usage: rebias CKPT DELTA OUT.onnx (for example models/lite-default.safetensors -1.3 m.onnx)".into()
        );
    };
    let delta: f64 = delta.parse().map_err(|e| format!("DELTA {delta}: {e}"))?;
    let t = Trainer::resume(std::path::Path::new(ckpt), &candle_core::Device::Cpu)?;
    let extra = [("cavepi.train.checkpoint".to_string(), ckpt.clone())];
    let bytes = cavepi_train::export::export_onnx_biased(&t.net, t.config.hw, &t.config.input, &extra, Some(delta))?;
    std::fs::write(out, bytes).map_err(|e| format!("cannot write {out}: {e}"))?;
    println!("wrote {out}: {ckpt} with decision bias {delta:+}");
    Ok(())
}
