//! What the rewrite tests share: the fixtures and their comparison against PyTorch, and the
//! builders of the small synthetic ONNX models (seeded weights, fixed shapes).
// Each test binary uses a part of this.
#![allow(dead_code)]

use std::path::{Path, PathBuf};

use tract_onnx::pb::{self, attribute_proto::AttributeType, tensor_proto::DataType};

/// The fixture bounds vs PyTorch.
pub const TORCH_MAX_ABS: f32 = 1e-4;
/// The fixture bounds vs PyTorch (relative L2).
pub const TORCH_REL_L2: f64 = 2e-5;

pub fn fixture(stem: &str) -> PathBuf {
    let here = Path::new(env!("CARGO_MANIFEST_DIR"));
    if stem.contains("tiny") { here.join("tests/fixtures") } else { here.join("../../../shared/fixtures") }.join(stem)
}

pub fn read_f32(path: &Path) -> Vec<f32> {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("fixture {}: {e}", path.display()));
    bytes.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect()
}

pub fn max_abs(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

pub fn rel_l2(a: &[f32], b: &[f32]) -> f64 {
    let num: f64 = a.iter().zip(b).map(|(x, y)| ((x - y) as f64).powi(2)).sum();
    let den: f64 = b.iter().map(|y| (*y as f64).powi(2)).sum();
    (num / den.max(f64::MIN_POSITIVE)).sqrt()
}

pub fn argmax(l: &[f32]) -> Vec<bool> {
    let plane = l.len() / 2;
    (0..plane).map(|i| l[plane + i] > l[i]).collect()
}

pub fn f32_tensor(name: &str, dims: &[usize], seed: u32) -> pb::TensorProto {
    let n: usize = dims.iter().product();
    let mut s = seed.wrapping_mul(2654435761).wrapping_add(12345);
    let raw = (0..n)
        .flat_map(|_| {
            s = s.wrapping_mul(1664525).wrapping_add(1013904223);
            ((s >> 8) as f32 / (1 << 24) as f32 - 0.5).to_le_bytes()
        })
        .collect();
    pb::TensorProto {
        name: name.into(),
        dims: dims.iter().map(|&d| d as i64).collect(),
        data_type: DataType::Float as i32,
        raw_data: raw,
        ..Default::default()
    }
}

pub fn value_info(name: &str, dims: &[usize]) -> pb::ValueInfoProto {
    cavepi_onnx::models::value_info(name, &dims.iter().map(|&d| d as i64).collect::<Vec<_>>())
}

pub fn attr_ints(name: &str, v: &[i64]) -> pb::AttributeProto {
    pb::AttributeProto { name: name.into(), r#type: AttributeType::Ints as i32, ints: v.to_vec(), ..Default::default() }
}

pub fn input(hw: [usize; 2]) -> Vec<f32> {
    (0..3 * hw[0] * hw[1]).map(|i| ((i * 7919 % 1009) as f32 / 1009.0 - 0.5) * 2.0).collect()
}

// ---- synthetic models: input -> 1x1 conv (3 -> C) -> the convolution under test ----

/// The test convolution's parameters.
#[derive(Clone)]
pub struct ConvSpec {
    pub hw: [usize; 2],
    pub channels: usize,
    pub kernel: [usize; 2],
    pub dilations: Vec<i64>,
    pub pads: Vec<i64>,
    pub strides: Vec<i64>,
    pub group: i64,
    pub auto_pad: Option<&'static str>,
    pub bias: bool,
    pub weight_is_graph_input: bool,
    pub opset: i64,
}

impl ConvSpec {
    /// A "same" convolution C = 4 -> 2 with dilation `d` and a bias.
    pub fn same(hw: [usize; 2], kernel: [usize; 2], d: [i64; 2]) -> Self {
        let p = [d[0] * (kernel[0] as i64 - 1) / 2, d[1] * (kernel[1] as i64 - 1) / 2];
        ConvSpec {
            hw,
            channels: 4,
            kernel,
            dilations: d.to_vec(),
            pads: vec![p[0], p[1], p[0], p[1]],
            strides: vec![1, 1],
            group: 1,
            auto_pad: None,
            bias: true,
            weight_is_graph_input: false,
            opset: 17,
        }
    }

    /// A "same" depthwise convolution on 2 channels (the model's 2-class output).
    pub fn same_depthwise(hw: [usize; 2], kernel: [usize; 2], d: [i64; 2]) -> Self {
        ConvSpec { channels: 2, group: 2, ..ConvSpec::same(hw, kernel, d) }
    }
}

/// `input 1x3xHxW -> Conv 1x1 (3 -> C) -> Conv under test (C -> 2) -> output`.
pub fn model(spec: &ConvSpec) -> pb::ModelProto {
    let [h, w] = spec.hw;
    let c = spec.channels;
    let cin = c / spec.group as usize;
    let mut init = vec![f32_tensor("w0", &[c, 3, 1, 1], 1), f32_tensor("b0", &[c], 2)];
    let wt = f32_tensor("w1", &[2, cin, spec.kernel[0], spec.kernel[1]], 3);
    let mut inputs = vec![value_info("input", &[1, 3, h, w])];
    if spec.weight_is_graph_input {
        inputs.push(value_info("w1", &[2, cin, spec.kernel[0], spec.kernel[1]]));
    }
    init.push(wt);
    let mut conv_inputs = vec!["x0".to_string(), "w1".to_string()];
    if spec.bias {
        init.push(f32_tensor("b1", &[2], 4));
        conv_inputs.push("b1".into());
    }
    let mut attribute = vec![
        attr_ints("kernel_shape", &[spec.kernel[0] as i64, spec.kernel[1] as i64]),
        attr_ints("dilations", &spec.dilations),
        attr_ints("pads", &spec.pads),
        attr_ints("strides", &spec.strides),
        pb::AttributeProto {
            name: "group".into(),
            r#type: AttributeType::Int as i32,
            i: spec.group,
            ..Default::default()
        },
    ];
    if let Some(p) = spec.auto_pad {
        attribute.push(pb::AttributeProto {
            name: "auto_pad".into(),
            r#type: AttributeType::String as i32,
            s: p.as_bytes().to_vec(),
            ..Default::default()
        });
    }
    let nodes = vec![
        pb::NodeProto {
            name: "pre".into(),
            op_type: "Conv".into(),
            input: vec!["input".into(), "w0".into(), "b0".into()],
            output: vec!["x0".into()],
            attribute: vec![attr_ints("kernel_shape", &[1, 1])],
            ..Default::default()
        },
        pb::NodeProto {
            name: "dilated".into(),
            op_type: "Conv".into(),
            input: conv_inputs,
            output: vec!["output".into()],
            attribute,
            ..Default::default()
        },
    ];
    pb::ModelProto {
        ir_version: 8,
        opset_import: vec![pb::OperatorSetIdProto { domain: String::new(), version: spec.opset }],
        graph: Some(pb::GraphProto {
            name: "g".into(),
            node: nodes,
            initializer: init,
            input: inputs,
            output: vec![value_info("output", &[1, 2, h, w])],
            ..Default::default()
        }),
        ..Default::default()
    }
}
