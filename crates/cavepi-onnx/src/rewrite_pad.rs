//! An exact rewrite of zero-padded depthwise convolutions whose outputs are mostly border
//! pixels into an explicit zero padding (zeros concatenated along W, then along H; a `Pad`
//! would be folded straight back into the convolution by tract) followed by the same
//! convolution without padding.
//!
//! ONNX `Conv` padding is zero padding, so `Conv(x, pads = p) == Conv(Pad(x, p, 0), pads = 0)`
//! by definition: the same products on the same values, the padded ones exact zeros either way.
//!
//! Why: tract's depthwise kernel cuts the output into zones by the set of taps that read real
//! input, and runs each zone, per channel, with its own loop; a zone of a few pixels costs
//! about as much as a large one. The 5x5 dilation-2 depthwise convolutions of DeepLabV3's
//! MobileNetV3 backbone on its 16x16 map (padding 4) have 25 zones, and three quarters of their
//! outputs are border pixels. On the padded copy (24x24) there is one zone; measured, they go
//! from ~2-3 ms to ~0.6-0.75 ms each (1 thread), the two copies costing ~0.2 ms each.
//!
//! Exactness: the padded taps contribute `0 * w`, an exact zero (or a signed zero, which adds
//! to nothing), so the result is the original's up to the order tract sums the taps in
//! (float rounding, a few ulps; the tests bound it).
//!
//! A `Conv` node of the main graph is rewritten when all of these hold, and left alone
//! otherwise:
//! - the model imports the default ONNX domain at opset >= 4 (`Concat` with a required `axis`);
//! - its input's shape is known (tract's analysis with the given model input shape) and 4-D;
//! - it is depthwise: `group` equals the input's channels and the weight is a float32
//!   initializer stored in the file (not a graph input) of shape `C x 1 x kh x kw`, its
//!   `kernel_shape` attribute, if any, agreeing;
//! - `auto_pad` is absent or `NOTSET`, every pad is >= 0 and some pad is > 0, strides and
//!   dilations are >= 1;
//! - at most [`MAX_INTERIOR_FRACTION`] of its outputs read no padding (otherwise the copy costs
//!   more than the border zones it removes).

use std::collections::HashMap;
use std::path::Path;

use tract_onnx::pb;

use crate::error::Result;
use crate::rewrite::pass::{conv_facts, imports_default_opset, int_attr, set_ints, ConvFacts, NodeShapes, Pass};

/// Depthwise convolutions with more than this fraction of interior outputs (outputs whose
/// taps all read real input) are left alone.
pub const MAX_INTERIOR_FRACTION: f64 = 0.5;

/// One convolution whose padding was made explicit.
#[derive(Debug, Clone, PartialEq)]
pub struct PaddedConv {
    /// The ONNX node's name (or its first output's name if it has none).
    pub node: String,
    /// Input `[C, H, W]` at that node.
    pub input_chw: [usize; 3],
    /// Kernel size `[kh, kw]`.
    pub kernel: [usize; 2],
    /// Dilations `[dh, dw]`.
    pub dilations: [usize; 2],
    /// The pads moved into the `Pad` node (`[top, left, bottom, right]`).
    pub pads: [usize; 4],
    /// Fraction of the outputs that read no padding.
    pub interior_fraction: f64,
}

/// Outputs along one axis, and how many of them read no padding.
fn interior(n: usize, k: usize, d: usize, s: usize, p0: usize, p1: usize) -> Option<(usize, usize)> {
    let span = d * (k - 1) + 1;
    let padded = n + p0 + p1;
    if padded < span {
        return None;
    }
    let outs = (padded - span) / s + 1;
    let inner = (0..outs).filter(|&i| i * s >= p0 && i * s - p0 + span <= n).count();
    Some((outs, inner))
}

/// What the rewrite of `node` of `graph` makes explicit, if it passes the module docs'
/// conditions.
fn pad_plan(node: &pb::NodeProto, graph: &pb::GraphProto, shapes: &HashMap<String, NodeShapes>) -> Option<PaddedConv> {
    if node.output.len() != 1 || node.input.len() < 2 || node.input.len() > 3 {
        return None;
    }
    let ConvFacts {
        name, weight_dims: [m, cin, kh, kw], input_nchw: shape, group, strides, dilations: dil, pads, ..
    } = conv_facts(node, graph, shapes)?;
    let c = shape[1];
    let depthwise = group == c as i64 && c > 1 && m == c && cin == 1;
    if !depthwise || strides.len() != 2 || dil.len() != 2 || pads.len() != 4 {
        return None;
    }
    if strides.iter().chain(&dil).any(|&v| v < 1) || pads.iter().any(|&p| p < 0) || pads.iter().all(|&p| p == 0) {
        return None;
    }
    let p: Vec<usize> = pads.iter().map(|&v| v as usize).collect();
    let (oh, ih) = interior(shape[2], kh, dil[0] as usize, strides[0] as usize, p[0], p[2])?;
    let (ow, iw) = interior(shape[3], kw, dil[1] as usize, strides[1] as usize, p[1], p[3])?;
    let fraction = (ih * iw) as f64 / (oh * ow) as f64;
    if fraction > MAX_INTERIOR_FRACTION {
        return None;
    }
    Some(PaddedConv {
        node: name,
        input_chw: [c, shape[2], shape[3]],
        kernel: [kh, kw],
        dilations: [dil[0] as usize, dil[1] as usize],
        pads: [p[0], p[1], p[2], p[3]],
        interior_fraction: fraction,
    })
}

/// `x` (`1 x C x H x W`) with `before` and `after` zero rows (`axis` 2) or columns (`axis`
/// 3) concatenated to it, where `hw` is its `[H, W]`; names from `node`.
fn zero_pad(
    pass: &mut Pass,
    node: &str,
    x: String,
    [before, after]: [usize; 2],
    axis: usize,
    c: usize,
    hw: [usize; 2],
) -> String {
    if before == 0 && after == 0 {
        return x;
    }
    let mut zeros = |n: usize, side: &str| -> String {
        let dims = if axis == 3 { [1, c, hw[0], n] } else { [1, c, n, hw[1]] };
        pass.add_f32(&format!("{node}__pad_zeros_{side}"), &dims, &vec![0.0; dims.iter().product()])
    };
    let mut parts = vec![];
    if before > 0 {
        parts.push(zeros(before, if axis == 3 { "left" } else { "top" }));
    }
    parts.push(x);
    if after > 0 {
        parts.push(zeros(after, if axis == 3 { "right" } else { "bottom" }));
    }
    let out = pass.fresh(&format!("{node}__pad_axis{axis}"));
    pass.add_node(
        "Concat",
        &format!("{node}__pad_concat{axis}"),
        parts,
        out.clone(),
        vec![int_attr("axis", axis as i64)],
    );
    out
}

/// Make, in place, the padding of every depthwise convolution of `proto`'s main graph that fits
/// the module docs' conditions an explicit `Pad`. `input_shape` is the model input's
/// `N x C x H x W`; `path` only names the file in errors. Returns what it rewrote.
pub fn pad_depthwise_borders(
    proto: &mut pb::ModelProto,
    input_shape: &[usize],
    path: &Path,
) -> Result<Vec<PaddedConv>> {
    if !imports_default_opset(proto, 4..) {
        return Ok(vec![]);
    }
    let (mut pass, old_nodes) = Pass::begin(proto, input_shape, path, "Conv")?;
    let mut done = vec![];
    for mut node in old_nodes {
        let Some(padded) = pad_plan(&node, pass.graph, &pass.shapes) else {
            pass.keep(node);
            continue;
        };
        // The zeros are concatenated, not `Pad`ded: tract folds a zero `Pad` straight back
        // into the convolution's padding.
        let [c, h, w] = padded.input_chw;
        let [t, l, b, r] = padded.pads;
        let x = zero_pad(&mut pass, &padded.node, node.input[0].clone(), [l, r], 3, c, [h, w]);
        node.input[0] = zero_pad(&mut pass, &padded.node, x, [t, b], 2, c, [h, w + l + r]);
        set_ints(&mut node, "pads", vec![0; 4]);
        pass.keep(node);
        done.push(padded);
    }
    pass.finish();
    Ok(done)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn interior_counts() {
        // 5x5, dilation 2, pad 4 on 16: outputs 4..12 read no padding.
        assert_eq!(interior(16, 5, 2, 1, 4, 4), Some((16, 8)));
        // 3x3 "same" on 16: all but the two edges.
        assert_eq!(interior(16, 3, 1, 1, 1, 1), Some((16, 14)));
        // 3x3 stride 2 pad 1 on 16: 8 outputs, output 0 reads the top pad.
        assert_eq!(interior(16, 3, 1, 2, 1, 1), Some((8, 7)));
        // Kernel longer than the padded input.
        assert_eq!(interior(2, 5, 1, 1, 1, 1), None);
        // Brute force against the definition.
        for n in 1..20 {
            for k in [1, 3, 5] {
                for d in 1..4 {
                    for s in 1..3 {
                        for p0 in 0..5 {
                            for p1 in 0..5 {
                                let Some((o, i)) = interior(n, k, d, s, p0, p1) else { continue };
                                let want = (0..o)
                                    .filter(|&x| {
                                        (0..k).all(|j| {
                                            let src = (x * s + j * d) as i64 - p0 as i64;
                                            (0..n as i64).contains(&src)
                                        })
                                    })
                                    .count();
                                assert_eq!(i, want, "n{n} k{k} d{d} s{s} p{p0},{p1}");
                            }
                        }
                    }
                }
            }
        }
    }
}
