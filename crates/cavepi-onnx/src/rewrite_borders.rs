//! An exact rewrite of "same"-padded dilated convolutions whose taps mostly land in the zero
//! padding: the output is cut into rectangular blocks inside which the set of taps that read
//! real input (not padding) is the same for every pixel, and each block becomes a padding-free
//! convolution with only those taps, on the slice of the input they read. The blocks are then
//! concatenated back (along W within a band of rows, then the bands along H).
//!
//! In DeepLabV3's ASPP on a 256x256 input the rate-12 3x3 branch runs on a 16x16 map with
//! padding 12: along each axis the 16 outputs split into `0..4` (taps 0 and +1), `4..12`
//! (centre tap only) and `12..16` (taps -1 and 0), so only `(4*2 + 8 + 4*2) / (16*3) = 1/2`
//! of each axis' products, `1/4` of the 2-D convolution's, touch real input. tract computes
//! all of them (im2col over a padded copy); the split runs the quarter that matters.
//! (Rates 24 and 36 are the one-block special case handled by [`crate::rewrite`].)
//!
//! Exactness: every block output is the sum of exactly the products the original computed
//! minus products with padding zeros, which are exact zeros, so the result differs from the
//! original only in summation order (float rounding, a few ulps).
//!
//! A `Conv` node of the main graph is rewritten when all of these hold, and left alone
//! otherwise:
//! - the model imports the default ONNX domain at opset >= 10 (the `Slice` form with inputs);
//! - its input's shape is known (tract's analysis with the given model input shape) and 4-D;
//! - its weight is a float32 initializer stored in the file (not external, not a graph input),
//!   of shape `M x C x kh x kw` with `C` the input's channels (`group` 1), and its
//!   `kernel_shape` attribute, if any, agrees;
//! - every stride is 1, `auto_pad` is absent or `NOTSET`;
//! - on each spatial axis the kernel is odd and both pads equal `dilation * (k - 1) / 2` (so the
//!   output has the input's size and tap `j` of output `i` reads input `i + j * dilation`);
//! - the blocks are more than one (one block of only the centre tap is the saturated case,
//!   left to [`crate::rewrite`]) and the products they keep are at most
//!   [`MAX_KEPT_FRACTION`] of the original's (otherwise the extra nodes cost more than the
//!   padding products they skip).

use std::collections::HashMap;
use std::path::Path;

use tract_onnx::pb;

use crate::error::{Error, Result};
use crate::rewrite::pass::{
    conv_facts, imports_default_opset, int_attr, plain_conv_attrs, sub_kernel, ConvFacts, NodeShapes, Pass,
};

/// The split is applied only where the blocks keep at most this fraction of the original
/// convolution's multiply-adds.
pub const MAX_KEPT_FRACTION: f64 = 0.5;

pub use crate::rewrite::pass::SplitConv;

/// The (rows, columns) tap ranges a sub-kernel keeps.
type TapKey = ((usize, usize), (usize, usize));

/// One band of outputs along an axis: outputs `out.0..out.1` all read (exactly) the taps
/// `taps.0..=taps.1` (kernel indices, 0-based), i.e. input `in_start..in_start + len + span`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Band {
    pub out: (usize, usize),
    pub taps: (usize, usize),
}

/// The bands of one axis: `n` positions, odd kernel `k`, dilation `d`, "same" padding.
pub(crate) fn bands(n: usize, k: usize, d: usize) -> Vec<Band> {
    let r = (k as i64 - 1) / 2;
    let (n, d) = (n as i64, d as i64);
    // Tap j (offset -r..=r) reads real input exactly for i in max(0, -j d) .. min(n, n - j d).
    let mut cuts = vec![0, n];
    for j in -r..=r {
        cuts.push((-j * d).clamp(0, n));
        cuts.push((n - j * d).clamp(0, n));
    }
    cuts.sort_unstable();
    cuts.dedup();
    let mut out = vec![];
    for w in cuts.windows(2) {
        let (a, b) = (w[0], w[1]);
        if a >= b {
            continue;
        }
        // Valid for the whole band iff valid at a and at b - 1 (validity is an interval in i).
        let valid = |j: i64| (0..n).contains(&(a + j * d)) && (0..n).contains(&(b - 1 + j * d));
        let taps: Vec<i64> = (-r..=r).filter(|&j| valid(j)).collect();
        // j = 0 is always valid, and the valid taps are contiguous.
        let (lo, hi) = (taps[0], taps[taps.len() - 1]);
        debug_assert_eq!(taps.len() as i64, hi - lo + 1);
        out.push(Band { out: (a as usize, b as usize), taps: ((lo + r) as usize, (hi + r) as usize) });
    }
    out
}

/// What the border split (and the per-tap split) of one `Conv` needs to know: the node passed
/// every precondition of the module docs.
pub(crate) struct BorderPlan {
    pub name: String,
    pub wname: String,
    pub wv: Vec<f32>,
    pub dims: [usize; 4],
    pub hw: [usize; 2],
    pub d: [usize; 2],
    pub bh: Vec<Band>,
    pub bw: Vec<Band>,
    pub fraction: f64,
}

/// The plan for `node` of `graph` if it passes the module docs' preconditions, with
/// `max_kept_fraction` for [`MAX_KEPT_FRACTION`].
pub(crate) fn border_plan(
    node: &pb::NodeProto,
    graph: &pb::GraphProto,
    shapes: &HashMap<String, NodeShapes>,
    max_kept_fraction: f64,
) -> Option<BorderPlan> {
    if node.output.len() != 1 || node.input.len() < 2 || node.input.len() > 3 {
        return None;
    }
    let ConvFacts { name, weight, weights, weight_dims, input_nchw: shape, group, strides, dilations: dil, pads } =
        conv_facts(node, graph, shapes)?;
    let [_, c, kh, kw] = weight_dims;
    if group != 1 || shape[1] != c || strides != [1, 1] || dil.len() != 2 || pads.len() != 4 {
        return None;
    }
    if dil.iter().any(|&d| d < 1) {
        return None;
    }
    let hw = [shape[2], shape[3]];
    let k = [kh, kw];
    let d = [dil[0] as usize, dil[1] as usize];
    for a in 0..2 {
        let p = (d[a] * (k[a] - 1) / 2) as i64;
        if k[a] % 2 != 1 || pads[a] != p || pads[a + 2] != p || hw[a] == 0 {
            return None;
        }
    }
    let bh = bands(hw[0], kh, d[0]);
    let bw = bands(hw[1], kw, d[1]);
    let kept = |b: &[Band], n: usize, k: usize| {
        b.iter().map(|b| (b.out.1 - b.out.0) * (b.taps.1 - b.taps.0 + 1)).sum::<usize>() as f64 / (n * k) as f64
    };
    let fraction = kept(&bh, hw[0], kh) * kept(&bw, hw[1], kw);
    if bh.len() * bw.len() < 2 || fraction > max_kept_fraction {
        return None;
    }
    Some(BorderPlan { name, wname: weight, wv: weights, dims: weight_dims, hw, d, bh, bw, fraction })
}

/// Split, in place, every convolution of `proto`'s main graph that fits the module docs'
/// conditions. `input_shape` is the model input's `N x C x H x W`; `path` only names the file
/// in errors. Returns what it replaced.
pub fn split_dilated_borders(proto: &mut pb::ModelProto, input_shape: &[usize], path: &Path) -> Result<Vec<SplitConv>> {
    if !imports_default_opset(proto, 10..) {
        return Ok(vec![]);
    }
    let (mut pass, old_nodes) = Pass::begin(proto, input_shape, path, "Conv")?;
    let mut done = vec![];
    for node in old_nodes {
        let plan = border_plan(&node, pass.graph, &pass.shapes, MAX_KEPT_FRACTION);
        let Some(BorderPlan { name, wname, wv, dims, hw, d, bh, bw, fraction }) = plan else {
            pass.keep(node);
            continue;
        };
        let [_, _, kh, kw] = dims;
        let x = node.input[0].clone();
        let bias = node.input.get(2).filter(|b| !b.is_empty()).cloned();
        let mut sub_weights: HashMap<TapKey, String> = HashMap::new();
        let mut rows = vec![];
        for (ri, r) in bh.iter().enumerate() {
            let mut cols = vec![];
            for (ci, cb) in bw.iter().enumerate() {
                let (th, tw) = (r.taps.1 - r.taps.0 + 1, cb.taps.1 - cb.taps.0 + 1);
                // Input rows a + (lo - rh) d .. b + (hi - rh) d, where rh is the centre index.
                let span = |b: &Band, k: usize, d: usize, n: usize| {
                    let rc = (k - 1) / 2;
                    let start = (b.out.0 as i64 + (b.taps.0 as i64 - rc as i64) * d as i64) as usize;
                    let end = (b.out.1 as i64 + (b.taps.1 as i64 - rc as i64) * d as i64) as usize;
                    debug_assert!(start < end && end <= n);
                    (start, end)
                };
                let (h0, h1) = span(r, kh, d[0], hw[0]);
                let (w0, w1) = span(cb, kw, d[1], hw[1]);
                let tag = format!("{name}__border_r{ri}c{ci}");
                let input = if (h0, h1, w0, w1) == (0, hw[0], 0, hw[1]) {
                    x.clone()
                } else {
                    pass.add_slice_hw(&x, &tag, [h0, w0], [h1, w1])
                };
                let wsub = match sub_weights.get(&(r.taps, cb.taps)) {
                    Some(w) => w.clone(),
                    None => {
                        let values = sub_kernel(&wv, dims, r.taps, cb.taps);
                        let n = format!("{wname}__taps_{}_{}x{}_{}", r.taps.0, r.taps.1, cb.taps.0, cb.taps.1);
                        let w = pass.add_f32(&n, &[dims[0], dims[1], th, tw], &values);
                        sub_weights.insert((r.taps, cb.taps), w.clone());
                        w
                    }
                };
                let out = pass.fresh(&format!("{tag}_out"));
                let mut inputs = vec![input, wsub];
                inputs.extend(bias.clone());
                let dh = if th > 1 { d[0] } else { 1 };
                let dw = if tw > 1 { d[1] } else { 1 };
                pass.add_node(
                    "Conv",
                    &format!("{tag}_conv"),
                    inputs,
                    out.clone(),
                    plain_conv_attrs([th, tw], [dh, dw]),
                );
                cols.push(out);
            }
            let row = if cols.len() == 1 {
                cols.pop().unwrap_or_default()
            } else {
                let out =
                    if bh.len() == 1 { node.output[0].clone() } else { pass.fresh(&format!("{name}__border_r{ri}")) };
                let concat = format!("{name}__border_r{ri}_concat");
                pass.add_node("Concat", &concat, cols, out.clone(), vec![int_attr("axis", 3)]);
                out
            };
            rows.push(row);
        }
        if bh.len() > 1 {
            let concat = format!("{name}__border_concat");
            pass.add_node("Concat", &concat, rows, node.output[0].clone(), vec![int_attr("axis", 2)]);
        } else if rows[0] != node.output[0] {
            // A single band of rows with a single column block cannot happen (>= 2 blocks).
            return Err(Error::contract(path, format!("border split of {name} left its output unwired")));
        }
        pass.replaced(wname);
        done.push(SplitConv {
            node: name,
            feature_hw: hw,
            kernel: [kh, kw],
            dilations: d,
            parts: bh.len() * bw.len(),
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
    fn aspp_rate_12_on_16_has_three_bands() {
        let b = bands(16, 3, 12);
        assert_eq!(
            b,
            vec![
                Band { out: (0, 4), taps: (1, 2) },
                Band { out: (4, 12), taps: (1, 1) },
                Band { out: (12, 16), taps: (0, 1) },
            ]
        );
        // Saturated: one band, centre only.
        assert_eq!(bands(16, 3, 24), vec![Band { out: (0, 16), taps: (1, 1) }]);
        // Dilation 1: the two border pixels lose one tap each.
        assert_eq!(bands(16, 3, 1).len(), 3);
    }

    #[test]
    fn bands_cover_the_axis_and_keep_exactly_the_valid_taps() {
        for n in 1..40 {
            for k in [1, 3, 5, 7] {
                for d in 1..45 {
                    let b = bands(n, k, d);
                    assert_eq!(b[0].out.0, 0);
                    assert_eq!(b[b.len() - 1].out.1, n);
                    for w in b.windows(2) {
                        assert_eq!(w[0].out.1, w[1].out.0);
                    }
                    let r = (k as i64 - 1) / 2;
                    for band in &b {
                        for i in band.out.0..band.out.1 {
                            for t in 0..k {
                                let src = i as i64 + (t as i64 - r) * d as i64;
                                let valid = (0..n as i64).contains(&src);
                                assert_eq!(valid, (band.taps.0..=band.taps.1).contains(&t), "n{n} k{k} d{d} i{i} t{t}");
                            }
                        }
                    }
                }
            }
        }
    }
}
