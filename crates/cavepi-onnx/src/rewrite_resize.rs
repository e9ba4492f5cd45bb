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

use std::collections::HashMap;
use std::path::Path;

use tract_onnx::pb;

use crate::error::Result;
use crate::rewrite::pass::{imports_default_opset, int, is_op, string, tract_name, NodeShapes, Pass};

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

/// The name and the input and output `[H, W]` of the resize `node` if it passes the module
/// docs' conditions.
fn resize_plan(node: &pb::NodeProto, shapes: &HashMap<String, NodeShapes>) -> Option<(String, [usize; 2], [usize; 2])> {
    if !is_op(node, "Resize") || node.output.len() != 1 || node.input.is_empty() || node.input[0].is_empty() {
        return None;
    }
    let name = tract_name(node)?;
    let mode = string(node, "mode").unwrap_or_else(|| b"nearest".to_vec());
    let coord = string(node, "coordinate_transformation_mode").unwrap_or_else(|| b"half_pixel".to_vec());
    if mode != b"linear" || !(coord == b"half_pixel" || coord == b"pytorch_half_pixel") {
        return None;
    }
    if int(node, "exclude_outside").unwrap_or(0) != 0 {
        return None;
    }
    let NodeShapes { input: i, output: Some(o) } = shapes.get(&name)? else { return None };
    if i.len() != 4 || o.len() != 4 || i[..2] != o[..2] || i.iter().chain(o).any(|&d| d == 0) {
        return None;
    }
    if o[2] < 2 || o[3] < 2 || i[2] * i[3] > MAX_INPUT_HW {
        return None;
    }
    Some((name, [i[2], i[3]], [o[2], o[3]]))
}

/// Rewrite, in place, every resize of `proto`'s main graph that fits the module docs'
/// conditions. `input_shape` is the model input's `N x C x H x W`; `path` only names the file
/// in errors. Returns what it replaced.
pub fn resize_as_matmuls(
    proto: &mut pb::ModelProto,
    input_shape: &[usize],
    path: &Path,
) -> Result<Vec<ResizeAsMatMul>> {
    if !imports_default_opset(proto, 11..=17) {
        return Ok(vec![]);
    }
    let (mut pass, old_nodes) = Pass::begin(proto, input_shape, path, "Resize")?;
    let mut done = vec![];
    for node in old_nodes {
        let Some((name, [h, w], [oh, ow])) = resize_plan(&node, &pass.shapes) else {
            pass.keep(node);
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
        let rh_name = pass.add_f32(&format!("{name}__rows"), &[oh, h], &rh);
        let rwt_name = pass.add_f32(&format!("{name}__cols"), &[w, ow], &rwt);
        let mid = pass.fresh(&format!("{name}__by_cols"));
        let x = node.input[0].clone();
        pass.add_node("MatMul", &format!("{name}__matmul_cols"), vec![x, rwt_name], mid.clone(), vec![]);
        let out = node.output[0].clone();
        pass.add_node("MatMul", &format!("{name}__matmul_rows"), vec![rh_name, mid], out, vec![]);
        done.push(ResizeAsMatMul { node: name, from_hw: [h, w], to_hw: [oh, ow] });
    }
    pass.finish();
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
