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
    use pb::tensor_shape_proto::{dimension::Value, Dimension};
    let dim =
        dims.iter().map(|&d| Dimension { value: Some(Value::DimValue(d as i64)), ..Default::default() }).collect();
    pb::ValueInfoProto {
        name: name.into(),
        r#type: Some(pb::TypeProto {
            value: Some(pb::type_proto::Value::TensorType(pb::type_proto::Tensor {
                elem_type: DataType::Float as i32,
                shape: Some(pb::TensorShapeProto { dim }),
            })),
            ..Default::default()
        }),
        ..Default::default()
    }
}

pub fn attr_ints(name: &str, v: &[i64]) -> pb::AttributeProto {
    pb::AttributeProto { name: name.into(), r#type: AttributeType::Ints as i32, ints: v.to_vec(), ..Default::default() }
}

pub fn input(hw: [usize; 2]) -> Vec<f32> {
    (0..3 * hw[0] * hw[1]).map(|i| ((i * 7919 % 1009) as f32 / 1009.0 - 0.5) * 2.0).collect()
}
