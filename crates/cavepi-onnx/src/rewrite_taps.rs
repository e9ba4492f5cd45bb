//! A per-tap split of the same "same"-padded dilated convolutions that
//! [`crate::rewrite_borders`] splits into blocks: here each kernel tap `(a, b)` becomes one 1x1
//! convolution (the weights `W[:, :, a, b]`) on the slice of the input it reads without padding,
//! zero-padded back to the output's size and summed.
//!
//! Why: the border split's blocks each carry every tap they need, so a tap's weights are read
//! once per block that uses it (the ASPP's rate-12 3x3 on 960 channels: 9 blocks read ~24 MB of
//! weights for 256 output pixels); per tap, each weight is read once (~9 MB), and tract's matrix
//! products on so few pixels are bound by those reads.
//!
//! Exactness: output pixel `(i, j)` is the sum, over the taps that read real input there, of the
//! same products the original computes, the others being products with padding zeros, i.e.
//! exact zeros; but the summation order changes (per tap, then across taps, where the original
//! sums over channels and taps in one product), so the result equals the original up to float
//! rounding, not bit for bit. The tests bound it on both fixtures (the fixture bounds vs PyTorch
//! and the same argmax).
//!
//! The same holds of any small-map "same" convolution, dilated or not (DeepLabV3's 3x3 head
//! convolution, 256 -> 256 channels on the 16x16 map: 2.4 MB of weights and as large a patch
//! matrix, which tract's single product streams from L3; per tap, each product's 256 KB of
//! weights and inputs stay in L2, and the patch matrix is never built).
//!
//! Preconditions: those of [`crate::rewrite_borders`] (the node's kind, weights, strides 1,
//! odd kernels with "same" pads, more than one block) except the kept fraction, which may be
//! anything here; the output has at most [`MAX_PIXELS`] pixels (per tap, the padding and the
//! sums cost a pass over the output each, which only small maps pay back); and the model
//! imports the default ONNX domain at opset >= 11 (`Pad` with `pads` as an input).

use std::collections::HashSet;
use std::path::Path;

use tract_onnx::pb::{self, attribute_proto::AttributeType, tensor_proto::DataType};

use crate::error::{Error, Result};
use crate::rewrite::conv_input_shapes;
use crate::rewrite_borders::{border_plan, default_opset, i64_tensor, int_attr, ints_attr, BorderPlan};

/// Convolutions with outputs of more than this many pixels (H x W) are left alone.
pub const MAX_PIXELS: usize = 1024;

/// One convolution the per-tap split replaced.
#[derive(Debug, Clone, PartialEq)]
pub struct TapSplitConv {
    /// The ONNX node's name (or its first output's name if it has none).
    pub node: String,
    /// Input spatial size `[H, W]` at that node.
    pub feature_hw: [usize; 2],
    /// Original kernel size `[kh, kw]`.
    pub kernel: [usize; 2],
    /// Original dilations `[dh, dw]`.
    pub dilations: [usize; 2],
    /// Number of taps that read real input somewhere (the 1x1 convolutions it became).
    pub taps: usize,
    /// Fraction of the original multiply-adds they compute.
    pub kept_fraction: f64,
}

/// Outputs `lo..hi` along an axis of `n` read real input through the tap `t` of a kernel `k`
/// dilated by `d` with "same" padding; they read input `lo + s..hi + s`, with `s` returned too.
fn tap_range(n: usize, k: usize, d: usize, t: usize) -> Option<(usize, usize, i64)> {
    let s = (t as i64 - (k as i64 - 1) / 2) * d as i64;
    let (lo, hi) = ((-s).clamp(0, n as i64), (n as i64 - s).clamp(0, n as i64));
    (lo < hi).then_some((lo as usize, hi as usize, s))
}

/// Split, in place, every convolution of `proto`'s main graph that fits the module docs'
/// conditions into one 1x1 convolution per tap. `input_shape` is the model input's
/// `N x C x H x W`; `path` only names the file in errors. Returns what it replaced.
pub fn split_dilated_taps(proto: &mut pb::ModelProto, input_shape: &[usize], path: &Path) -> Result<Vec<TapSplitConv>> {
    if default_opset(proto).is_none_or(|v| v < 11) {
        return Ok(vec![]);
    }
    let shapes = conv_input_shapes(proto, input_shape, path)?;
    let Some(graph) = proto.graph.as_mut() else {
        return Err(Error::contract(path, "the model has no graph"));
    };
    let graph_inputs: HashSet<String> = graph.input.iter().map(|i| i.name.clone()).collect();
    let mut taken: HashSet<String> = graph.node.iter().flat_map(|n| n.output.iter().cloned()).collect();
    taken.extend(graph.initializer.iter().map(|t| t.name.clone()));
    taken.extend(graph.node.iter().map(|n| n.name.clone()));
    taken.extend(graph_inputs.iter().cloned());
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
    let mut replaced_weights = HashSet::new();
    let mut new_nodes: Vec<pb::NodeProto> = Vec::with_capacity(graph.node.len());
    let old_nodes = std::mem::take(&mut graph.node);
    for node in old_nodes {
        let Some(BorderPlan { name, wname, wv, dims: [m, c, kh, kw], hw, d, fraction, .. }) =
            border_plan(&node, graph, &shapes, &graph_inputs, 1.0).filter(|p| p.hw[0] * p.hw[1] <= MAX_PIXELS)
        else {
            new_nodes.push(node);
            continue;
        };
        let x = node.input[0].clone();
        let bias = node.input.get(2).filter(|b| !b.is_empty()).cloned();
        // The centre tap reads the whole input: it goes first, with the bias, and the others
        // are added to it in kernel order.
        let (ch, cw) = ((kh - 1) / 2, (kw - 1) / 2);
        let mut order = vec![(ch, cw)];
        order.extend((0..kh).flat_map(|a| (0..kw).map(move |b| (a, b))).filter(|&t| t != (ch, cw)));
        let mut acc: Option<String> = None;
        let mut taps = 0;
        for (a, b) in order {
            let (Some((h0, h1, sh)), Some((w0, w1, sw))) =
                (tap_range(hw[0], kh, d[0], a), tap_range(hw[1], kw, d[1], b))
            else {
                continue;
            };
            taps += 1;
            let tag = format!("{name}__tap{a}x{b}");
            let (ih0, iw0) = ((h0 as i64 + sh) as usize, (w0 as i64 + sw) as usize);
            let (ih1, iw1) = (ih0 + (h1 - h0), iw0 + (w1 - w0));
            let input = if (ih0, ih1, iw0, iw1) == (0, hw[0], 0, hw[1]) {
                x.clone()
            } else {
                let starts = fresh(format!("{tag}_starts"));
                let ends = fresh(format!("{tag}_ends"));
                let axes = fresh(format!("{tag}_axes"));
                new_inits.push(i64_tensor(starts.clone(), &[ih0 as i64, iw0 as i64]));
                new_inits.push(i64_tensor(ends.clone(), &[ih1 as i64, iw1 as i64]));
                new_inits.push(i64_tensor(axes.clone(), &[2, 3]));
                let out = fresh(format!("{tag}_in"));
                new_nodes.push(pb::NodeProto {
                    name: fresh(format!("{tag}_slice")),
                    op_type: "Slice".into(),
                    input: vec![x.clone(), starts, ends, axes],
                    output: vec![out.clone()],
                    ..Default::default()
                });
                out
            };
            let mut raw = Vec::with_capacity(m * c * 4);
            for o in 0..m {
                for i in 0..c {
                    raw.extend_from_slice(&wv[((o * c + i) * kh + a) * kw + b].to_le_bytes());
                }
            }
            let wt = fresh(format!("{wname}__tap{a}x{b}"));
            new_inits.push(pb::TensorProto {
                name: wt.clone(),
                dims: vec![m as i64, c as i64, 1, 1],
                data_type: DataType::Float as i32,
                raw_data: raw,
                ..Default::default()
            });
            let mut inputs = vec![input, wt];
            if acc.is_none() {
                inputs.extend(bias.clone());
            }
            let conv_out = fresh(format!("{tag}_out"));
            new_nodes.push(pb::NodeProto {
                name: fresh(format!("{tag}_conv")),
                op_type: "Conv".into(),
                input: inputs,
                output: vec![conv_out.clone()],
                attribute: vec![
                    ints_attr("kernel_shape", vec![1, 1]),
                    ints_attr("dilations", vec![1, 1]),
                    ints_attr("pads", vec![0; 4]),
                    ints_attr("strides", vec![1, 1]),
                    int_attr("group", 1),
                ],
                ..Default::default()
            });
            let full = if (h0, h1, w0, w1) == (0, hw[0], 0, hw[1]) {
                conv_out
            } else {
                let pads = fresh(format!("{tag}_pads"));
                let (t, l, bo, r) = (h0 as i64, w0 as i64, (hw[0] - h1) as i64, (hw[1] - w1) as i64);
                new_inits.push(i64_tensor(pads.clone(), &[0, 0, t, l, 0, 0, bo, r]));
                let out = fresh(format!("{tag}_padded"));
                new_nodes.push(pb::NodeProto {
                    name: fresh(format!("{tag}_pad")),
                    op_type: "Pad".into(),
                    input: vec![conv_out, pads],
                    output: vec![out.clone()],
                    attribute: vec![pb::AttributeProto {
                        name: "mode".into(),
                        r#type: AttributeType::String as i32,
                        s: b"constant".to_vec(),
                        ..Default::default()
                    }],
                    ..Default::default()
                });
                out
            };
            acc = Some(match acc {
                None => full,
                Some(prev) => {
                    let out = fresh(format!("{tag}_sum"));
                    new_nodes.push(pb::NodeProto {
                        name: fresh(format!("{tag}_add")),
                        op_type: "Add".into(),
                        input: vec![prev, full],
                        output: vec![out.clone()],
                        ..Default::default()
                    });
                    out
                }
            });
        }
        // Rename the last sum to the original output (taps >= 2: the split has >= 2 blocks,
        // so some tap besides the centre reads real input).
        let Some(last) = new_nodes.last_mut().filter(|n| n.op_type == "Add" && taps >= 2) else {
            return Err(Error::contract(path, format!("per-tap split of {name} left its output unwired")));
        };
        last.output[0] = node.output[0].clone();
        replaced_weights.insert(wname);
        done.push(TapSplitConv {
            node: name,
            feature_hw: hw,
            kernel: [kh, kw],
            dilations: d,
            taps,
            kept_fraction: fraction,
        });
    }
    graph.node = new_nodes;
    crate::rewrite::swap_initializers(graph, &replaced_weights, new_inits);
    Ok(done)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tap_ranges_read_exactly_the_real_input() {
        // Rate 12 on 16: tap 0 (offset -12) serves outputs 12..16 from input 0..4.
        assert_eq!(tap_range(16, 3, 12, 0), Some((12, 16, -12)));
        assert_eq!(tap_range(16, 3, 12, 1), Some((0, 16, 0)));
        assert_eq!(tap_range(16, 3, 12, 2), Some((0, 4, 12)));
        assert_eq!(tap_range(16, 3, 24, 0), None);
        for n in 1..30 {
            for k in [1, 3, 5] {
                for d in 1..35 {
                    for t in 0..k {
                        let want: Vec<usize> = (0..n)
                            .filter(|&i| {
                                (0..n as i64).contains(&(i as i64 + (t as i64 - (k as i64 - 1) / 2) * d as i64))
                            })
                            .collect();
                        match tap_range(n, k, d, t) {
                            None => assert!(want.is_empty()),
                            Some((lo, hi, _)) => assert_eq!(want, (lo..hi).collect::<Vec<_>>()),
                        }
                    }
                }
            }
        }
    }
}
