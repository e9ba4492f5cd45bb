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

use std::path::Path;

use tract_onnx::pb;

use crate::error::{Error, Result};
use crate::rewrite::pass::{imports_default_opset, plain_conv_attrs, string_attr, sub_kernel, Pass};
use crate::rewrite_borders::{border_plan, BorderPlan};

/// Convolutions with outputs of more than this many pixels (H x W) are left alone.
pub const MAX_PIXELS: usize = 1024;

pub use crate::rewrite::pass::SplitConv;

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
pub fn split_dilated_taps(proto: &mut pb::ModelProto, input_shape: &[usize], path: &Path) -> Result<Vec<SplitConv>> {
    if !imports_default_opset(proto, 11..) {
        return Ok(vec![]);
    }
    let (mut pass, old_nodes) = Pass::begin(proto, input_shape, path, "Conv")?;
    let mut done = vec![];
    for node in old_nodes {
        let plan = border_plan(&node, pass.graph, &pass.shapes, 1.0).filter(|p| p.hw[0] * p.hw[1] <= MAX_PIXELS);
        let Some(BorderPlan { name, wname, wv, dims, hw, d, fraction, .. }) = plan else {
            pass.keep(node);
            continue;
        };
        let [m, c, kh, kw] = dims;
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
                pass.add_slice_hw(&x, &tag, [ih0, iw0], [ih1, iw1])
            };
            let wt =
                pass.add_f32(&format!("{wname}__tap{a}x{b}"), &[m, c, 1, 1], &sub_kernel(&wv, dims, (a, a), (b, b)));
            let mut inputs = vec![input, wt];
            if acc.is_none() {
                inputs.extend(bias.clone());
            }
            let conv_out = pass.fresh(&format!("{tag}_out"));
            pass.add_node("Conv", &format!("{tag}_conv"), inputs, conv_out.clone(), plain_conv_attrs([1, 1], [1, 1]));
            let full = if (h0, h1, w0, w1) == (0, hw[0], 0, hw[1]) {
                conv_out
            } else {
                let (t, l, bo, r) = (h0 as i64, w0 as i64, (hw[0] - h1) as i64, (hw[1] - w1) as i64);
                let pads = pass.add_i64(&format!("{tag}_pads"), &[0, 0, t, l, 0, 0, bo, r]);
                let out = pass.fresh(&format!("{tag}_padded"));
                let mode = vec![string_attr("mode", "constant")];
                pass.add_node("Pad", &format!("{tag}_pad"), vec![conv_out, pads], out.clone(), mode);
                out
            };
            acc = Some(match acc {
                None => full,
                Some(prev) => {
                    let out = pass.fresh(&format!("{tag}_sum"));
                    pass.add_node("Add", &format!("{tag}_add"), vec![prev, full], out.clone(), vec![]);
                    out
                }
            });
        }
        // Rename the last sum to the original output (taps >= 2: the split has >= 2 blocks,
        // so some tap besides the centre reads real input).
        let Some(last) = pass.last_node().filter(|n| n.op_type == "Add" && taps >= 2) else {
            return Err(Error::contract(path, format!("per-tap split of {name} left its output unwired")));
        };
        last.output[0] = node.output[0].clone();
        pass.replaced(wname);
        done.push(SplitConv {
            node: name,
            feature_hw: hw,
            kernel: [kh, kw],
            dilations: d,
            parts: taps,
            kept_fraction: fraction,
        });
    }
    pass.finish();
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
