//! Small ONNX models cavepi writes itself, so the whole chain (both backends, onnxruntime
//! and the Python peer, `sim --perception onnx:`) can be exercised with a model whose
//! output means something without downloading weights.
//!
//! [`colour_classifier`]: a per-pixel linear colour classifier as one 1x1 convolution,
//! `logit_line - logit_background = w . (r, g, b) + b` on the raw 8-bit colours, folded into
//! the network's normalised input (`paper`: `x = (2/255) p - 1`). With
//! [`ColourRule::redness`] (`r - (g + b)/2 > 60.25`) it segments the twin's red rope about as
//! the classical detector does (without its 3x3 majority filter). It is a baseline and a
//! test model, not a substitute for a trained network: colour alone fails on real caves.

use prost::Message as _;
use tract_onnx::pb;

use crate::image::ChannelOrder;
use crate::metadata::{KEY_CHANNEL_ORDER, KEY_INPUT_SIZE, KEY_NORMALIZE};

/// A linear rule on 8-bit colours: line where `w_rgb . (r, g, b) > threshold`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ColourRule {
    /// Weights of r, g, b.
    pub w_rgb: [f32; 3],
    /// Threshold, grey levels.
    pub threshold: f32,
}

impl ColourRule {
    /// `r - (g + b) / 2 > 60.25`: the twin's red rope (about 200, 30, 30 lit) on grey and
    /// sandy floors. The quarter level keeps integer colours off the decision boundary, so
    /// float rounding in different runtimes cannot flip a pixel.
    pub fn redness() -> Self {
        Self { w_rgb: [1.0, -0.5, -0.5], threshold: 60.25 }
    }
}

/// The ONNX bytes of `rule` as a `1x3xHxW -> 1x2xHxW` model on the paper's normalisation,
/// input channels in `order`, with cavepi's metadata keys set (`hw` = `[H, W]`).
pub fn colour_classifier(rule: &ColourRule, hw: [usize; 2], order: ChannelOrder) -> Vec<u8> {
    // p = 127.5 (x + 1), so w . p - t = 127.5 w . x + (127.5 sum(w) - t); scaled by 1/64 to
    // keep logits small.
    let scale = 1.0f32 / 64.0;
    let w: Vec<f32> = rule.w_rgb.iter().map(|v| 127.5 * v * scale).collect();
    let bias = (127.5 * rule.w_rgb.iter().sum::<f32>() - rule.threshold) * scale;
    let by_channel = match order {
        ChannelOrder::Bgr => [w[2], w[1], w[0]],
        ChannelOrder::Rgb => [w[0], w[1], w[2]],
    };
    let weights: Vec<f32> = [0.0, 0.0, 0.0].into_iter().chain(by_channel).collect();
    let [h, wd] = hw;
    let (h, wd) = (h as i64, wd as i64);
    let tensor = |name: &str, dims: Vec<i64>, v: &[f32]| pb::TensorProto {
        name: name.into(),
        dims,
        data_type: 1,
        raw_data: v.iter().flat_map(|x| x.to_le_bytes()).collect(),
        ..Default::default()
    };
    let node = pb::NodeProto {
        name: "colour".into(),
        op_type: "Conv".into(),
        input: vec!["input".into(), "w".into(), "b".into()],
        output: vec!["logits".into()],
        attribute: vec![pb::AttributeProto {
            name: "kernel_shape".into(),
            r#type: 7,
            ints: vec![1, 1],
            ..Default::default()
        }],
        ..Default::default()
    };
    let meta = |k: &str, v: String| pb::StringStringEntryProto { key: k.into(), value: v };
    let model = pb::ModelProto {
        ir_version: 8,
        producer_name: "cavepi".into(),
        producer_version: env!("CARGO_PKG_VERSION").into(),
        opset_import: vec![pb::OperatorSetIdProto { domain: String::new(), version: 17 }],
        metadata_props: vec![
            meta(KEY_INPUT_SIZE, format!("{wd}x{h}")),
            meta(KEY_NORMALIZE, "paper".into()),
            meta(KEY_CHANNEL_ORDER, crate::metadata::channel_order_name(order).into()),
            meta("cavepi.model", format!("colour classifier {:?} > {}", rule.w_rgb, rule.threshold)),
        ],
        graph: Some(pb::GraphProto {
            name: "colour_classifier".into(),
            node: vec![node],
            initializer: vec![tensor("w", vec![2, 3, 1, 1], &weights), tensor("b", vec![2], &[0.0, bias])],
            input: vec![value_info("input", &[1, 3, h, wd])],
            output: vec![value_info("logits", &[1, 2, h, wd])],
            ..Default::default()
        }),
        ..Default::default()
    };
    model.encode_to_vec()
}

/// A float32 tensor's `ValueInfoProto` (a graph input or output) with the given dimensions.
pub fn value_info_dims(name: &str, dim: Vec<pb::tensor_shape_proto::Dimension>) -> pb::ValueInfoProto {
    pb::ValueInfoProto {
        name: name.into(),
        r#type: Some(pb::TypeProto {
            value: Some(pb::type_proto::Value::TensorType(pb::type_proto::Tensor {
                elem_type: 1,
                shape: Some(pb::TensorShapeProto { dim }),
            })),
            ..Default::default()
        }),
        ..Default::default()
    }
}

/// A float32 tensor's `ValueInfoProto` of fixed dimensions.
pub fn value_info(name: &str, dims: &[i64]) -> pb::ValueInfoProto {
    use pb::tensor_shape_proto::{dimension, Dimension};
    let dim = dims.iter().map(|&d| Dimension { value: Some(dimension::Value::DimValue(d)), ..Default::default() });
    value_info_dims(name, dim.collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::image::rgb_to_chw;
    use crate::metadata::{resolve, ModelInfo, Requested};
    use crate::{Normalisation, OnnxSegmenter, SegmenterConfig};

    #[test]
    fn redness_model_decides_like_its_rule() {
        let bytes = colour_classifier(&ColourRule::redness(), [4, 4], ChannelOrder::Bgr);
        let path = std::env::temp_dir().join(format!("cavepi-colour-{}.onnx", std::process::id()));
        std::fs::write(&path, &bytes).unwrap();
        let info = ModelInfo::read(&path).unwrap();
        let r = resolve(&info, &Requested::default()).unwrap();
        assert_eq!((r.input_hw, r.channel_order, r.normalisation), ([4, 4], ChannelOrder::Bgr, Normalisation::Paper));
        let seg = OnnxSegmenter::load_with(&path, SegmenterConfig { threads: Some(1), ..Default::default() }).unwrap();
        // 16 colours around the threshold and far from it
        let colours: [[u8; 3]; 16] = [
            [200, 30, 30],
            [120, 120, 120],
            [180, 160, 120],
            [91, 30, 30],
            [90, 30, 30],
            [255, 0, 0],
            [0, 0, 0],
            [255, 255, 255],
            [150, 90, 89],
            [150, 90, 90],
            [150, 89, 90],
            [100, 20, 60],
            [80, 10, 0],
            [60, 0, 0],
            [61, 0, 0],
            [200, 200, 10],
        ];
        let rgb: Vec<u8> = colours.iter().flatten().copied().collect();
        let x = rgb_to_chw(&rgb, 4, 4, ChannelOrder::Bgr, Normalisation::Paper);
        let logits = seg.infer_logits(&x).unwrap();
        for (i, c) in colours.iter().enumerate() {
            let rule = c[0] as f32 - 0.5 * (c[1] as f32 + c[2] as f32) > 60.25;
            assert_eq!(logits[16 + i] > logits[i], rule, "{c:?}: logits {} {}", logits[i], logits[16 + i]);
        }
        std::fs::remove_file(&path).ok();
    }
}
