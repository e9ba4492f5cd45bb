//! A rewrite of 2-D bilinear `Resize` into two matrix products: linear interpolation is
//! separable and linear, so resizing `X` (`N x C x h x w`) to `H x W` is `Rh . X . Rw^T`, with
//! `Rh` (`H x h`) and `Rw` (`W x w`) the interpolation matrices (two non-zero weights per row:
//! `1 - t` and `t` at the two neighbours). tract's generic resize costs ~10 ns per output
//! point; the products are small matrix multiplications its kernels run at full speed.
//!
//! In DeepLabV3 it fires twice: the final 16x16 -> 256x256 upsampling of the logits and the
//! ASPP pooling branch's 1x1 -> 16x16 (there `Rh` and `Rw` are columns of ones: products by
//! exact ones of one-term sums, a bit-exact broadcast). (An `Expand` would say the same, but
//! tract 0.23.10's declutter then pushes the broadcast through the following projection
//! `EinSum` and fails with "Trying to substitute a 256,16,16,F32 by 256,1,1,F32".)
//!
//! Exactness: each output is `sum_k Rh[i,k] (sum_l X[k,l] Rw[j,l])` where all but two terms per
//! sum are products with exact zeros, so it is the bilinear value up to the order of the two
//! additions and where the weights are rounded (a few ulps); the weights are computed in
//! float32 exactly as tract's resize computes them (`x_in = (x_out + 0.5) / scale - 0.5`,
//! `scale = out / in`, clamped to the edges).
//!
//! A `Resize` node of the main graph is rewritten when all of these hold, and left alone
//! otherwise:
//! - the model imports the default ONNX domain at opset 11 to 17 (Resize-10 has other
//!   coordinates; Resize-18 adds `axes` and `antialias`, not handled);
//! - `mode` is `linear`, `coordinate_transformation_mode` is `half_pixel` or
//!   `pytorch_half_pixel` (identical for output sizes > 1, which is required), and
//!   `exclude_outside` is absent or 0;
//! - its input and output shapes are known (tract's analysis with the given model input shape),
//!   4-D, with the same first two dimensions (only H and W are resized) and every size > 0;
//! - every output size is > 1, and the input H x W is at most [`MAX_INPUT_HW`] (the products'
//!   cost grows with the input size, the resize's does not).

use std::collections::{HashMap, HashSet};
use std::path::Path;

use tract_onnx::pb::{self, tensor_proto::DataType};
use tract_onnx::prelude::*;

use crate::error::{Error, Result};
use crate::rewrite::{int, tract_name};

/// Resizes from inputs larger than this many pixels (H x W) are left to tract.
pub const MAX_INPUT_HW: usize = 64 * 64;

/// One resize the rewrite replaced.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ResizeAsMatMul {
    /// The ONNX node's name (or its first output's name if it has none).
    pub node: String,
    /// Input `[h, w]`.
    pub from_hw: [usize; 2],
    /// Output `[H, W]`.
    pub to_hw: [usize; 2],
}

fn string_attr(node: &pb::NodeProto, name: &str) -> Option<Vec<u8>> {
    node.attribute.iter().find(|a| a.name == name).map(|a| a.s.clone())
}

/// The `out x in` half-pixel linear interpolation matrix, row-major, weights computed as
/// tract's resize does.
pub(crate) fn interpolation_matrix(len_in: usize, len_out: usize) -> Vec<f32> {
    let scale = len_out as f32 / len_in as f32;
    let mut m = vec![0f32; len_out * len_in];
    for o in 0..len_out {
        let x = ((o as f32 + 0.5) / scale - 0.5).clamp(0.0, (len_in - 1) as f32);
        let x0 = (x.floor() as usize).min(len_in - 1);
        let x1 = (x0 + 1).min(len_in - 1);
        let t = x - x0 as f32;
        if x0 == x1 {
            m[o * len_in + x0] = 1.0;
        } else {
            m[o * len_in + x0] = 1.0 - t;
            m[o * len_in + x1] += t;
        }
    }
    m
}

fn f32_tensor(name: String, dims: &[usize], v: &[f32]) -> pb::TensorProto {
    pb::TensorProto {
        name,
        dims: dims.iter().map(|&d| d as i64).collect(),
        data_type: DataType::Float as i32,
        raw_data: v.iter().flat_map(|x| x.to_le_bytes()).collect(),
        ..Default::default()
    }
}

/// A node's input and output shapes.
type IoShapes = (Vec<usize>, Vec<usize>);

/// Input and output shapes of every `Resize` node, from tract's analysis of the model with its
/// input fixed to `input_shape`; missing entries mean unknown.
fn resize_shapes(proto: &pb::ModelProto, input_shape: &[usize], path: &Path) -> Result<HashMap<String, IoShapes>> {
    let mut model = tract_onnx::onnx().model_for_proto_model(proto).map_err(|e| Error::tract(path, "parse", e))?;
    model = model
        .with_input_fact(0, f32::fact(input_shape).into())
        .map_err(|e| Error::tract(path, "set the input shape of", e))?;
    let _ = model.analyse(false);
    let mut shapes = HashMap::new();
    let graph = proto.graph.as_ref().map(|g| g.node.as_slice()).unwrap_or(&[]);
    for name in graph.iter().filter(|n| n.op_type == "Resize").filter_map(tract_name) {
        let Ok(node) = model.node_by_name(&name) else { continue };
        let Some(&input) = node.inputs.first() else { continue };
        let concrete = |o: OutletId| {
            model.outlet_fact(o).ok().and_then(|f| f.shape.as_concrete_finite().ok().flatten().map(|s| s.to_vec()))
        };
        if let (Some(i), Some(o)) = (concrete(input), concrete(OutletId::new(node.id, 0))) {
            shapes.insert(name, (i, o));
        }
    }
    Ok(shapes)
}

/// Rewrite, in place, every resize of `proto`'s main graph that fits the module docs'
/// conditions. `input_shape` is the model input's `N x C x H x W`; `path` only names the file
/// in errors. Returns what it replaced.
pub fn resize_as_matmuls(
    proto: &mut pb::ModelProto,
    input_shape: &[usize],
    path: &Path,
) -> Result<Vec<ResizeAsMatMul>> {
    let opset = proto.opset_import.iter().find(|o| o.domain.is_empty() || o.domain == "ai.onnx").map(|o| o.version);
    if !opset.is_some_and(|v| (11..=17).contains(&v)) {
        return Ok(vec![]);
    }
    let shapes = resize_shapes(proto, input_shape, path)?;
    let Some(graph) = proto.graph.as_mut() else {
        return Err(Error::contract(path, "the model has no graph"));
    };
    let mut taken: HashSet<String> = graph.node.iter().flat_map(|n| n.output.iter().cloned()).collect();
    taken.extend(graph.initializer.iter().map(|t| t.name.clone()));
    taken.extend(graph.node.iter().map(|n| n.name.clone()));
    taken.extend(graph.input.iter().map(|n| n.name.clone()));
    let mut fresh = |want: String| -> String {
        let mut name = want.clone();
        let mut i = 0;
        while taken.contains(&name) {
            i += 1;
            name = format!("{want}_{i}");
        }
        taken.insert(name.clone());
        name
    };
    let mut done = vec![];
    let mut new_inits = vec![];
    let old_nodes = std::mem::take(&mut graph.node);
    let mut new_nodes = Vec::with_capacity(old_nodes.len());
    for node in old_nodes {
        let plan = (|| {
            if node.op_type != "Resize" || !(node.domain.is_empty() || node.domain == "ai.onnx") {
                return None;
            }
            if node.output.len() != 1 || node.input.is_empty() || node.input[0].is_empty() {
                return None;
            }
            let name = tract_name(&node)?;
            let mode = string_attr(&node, "mode").unwrap_or_else(|| b"nearest".to_vec());
            let coord = string_attr(&node, "coordinate_transformation_mode").unwrap_or_else(|| b"half_pixel".to_vec());
            if mode != b"linear" || !(coord == b"half_pixel" || coord == b"pytorch_half_pixel") {
                return None;
            }
            if int(&node, "exclude_outside").unwrap_or(0) != 0 {
                return None;
            }
            let (i, o) = shapes.get(&name)?;
            if i.len() != 4 || o.len() != 4 || i[..2] != o[..2] || i.iter().chain(o).any(|&d| d == 0) {
                return None;
            }
            if o[2] < 2 || o[3] < 2 || i[2] * i[3] > MAX_INPUT_HW {
                return None;
            }
            Some((name, [i[2], i[3]], [o[2], o[3]]))
        })();
        let Some((name, [h, w], [oh, ow])) = plan else {
            new_nodes.push(node);
            continue;
        };
        let rh = interpolation_matrix(h, oh);
        let rw = interpolation_matrix(w, ow);
        // Rw^T: w x W.
        let mut rwt = vec![0f32; w * ow];
        for j in 0..ow {
            for l in 0..w {
                rwt[l * ow + j] = rw[j * w + l];
            }
        }
        let rh_name = fresh(format!("{name}__rows"));
        let rwt_name = fresh(format!("{name}__cols"));
        new_inits.push(f32_tensor(rh_name.clone(), &[oh, h], &rh));
        new_inits.push(f32_tensor(rwt_name.clone(), &[w, ow], &rwt));
        let mid = fresh(format!("{name}__by_cols"));
        new_nodes.push(pb::NodeProto {
            name: fresh(format!("{name}__matmul_cols")),
            op_type: "MatMul".into(),
            input: vec![node.input[0].clone(), rwt_name],
            output: vec![mid.clone()],
            ..Default::default()
        });
        new_nodes.push(pb::NodeProto {
            name: fresh(format!("{name}__matmul_rows")),
            op_type: "MatMul".into(),
            input: vec![rh_name, mid],
            output: vec![node.output[0].clone()],
            ..Default::default()
        });
        done.push(ResizeAsMatMul { node: name, from_hw: [h, w], to_hw: [oh, ow] });
    }
    graph.node = new_nodes;
    graph.initializer.extend(new_inits);
    Ok(done)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn interpolation_rows_sum_to_one_and_match_half_pixel() {
        for (i, o) in [(1, 16), (16, 256), (3, 7), (7, 3), (5, 5), (2, 9)] {
            let m = interpolation_matrix(i, o);
            for r in 0..o {
                let row = &m[r * i..(r + 1) * i];
                let s: f32 = row.iter().sum();
                assert!((s - 1.0).abs() < 1e-6, "{i}->{o} row {r}: {row:?}");
                assert!(row.iter().filter(|&&v| v != 0.0).count() <= 2);
            }
        }
        // 1 -> n is a broadcast: a column of exact ones.
        assert!(interpolation_matrix(1, 16).iter().all(|&v| v == 1.0));
        // 16 -> 256: output 0 (x = -15/32) clamps to input 0; output 8 is at x = 0.03125.
        let m = interpolation_matrix(16, 256);
        assert_eq!(m[0], 1.0);
        assert_eq!(&m[8 * 16..8 * 16 + 2], &[1.0 - 0.03125, 0.03125]);
    }
}
