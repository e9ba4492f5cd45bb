//! An exact graph rewrite of the ONNX model, done on the protobuf before tract sees it:
//! a convolution whose dilation is at least the feature map's size only ever reads the
//! centre tap of its kernel (every other tap lands in the zero padding), so it equals a 1x1
//! convolution with the centre weights.
//!
//! In DeepLabV3's ASPP on a 256x256 input the backbone gives a 16x16 map, and the 3x3
//! branches of rates 24 and 36 are such convolutions (rate 12 is not: its taps reach inside).
//! tract spends most of its time in them; the 1x1 form costs 1/9 of the multiply-adds.
//!
//! The rewrite is applied only where it is provably exact; a `Conv` node is rewritten when
//! all of these hold, and left alone otherwise:
//! - its input's spatial size is known (tract's shape analysis of the model with the given
//!   input shape gives a concrete `N x C x H x W`);
//! - its weight is a float32 initializer stored in the file (not external, not a graph
//!   input that could be overridden), of shape `M x C x kh x kw`, and its `kernel_shape`
//!   attribute, if any, agrees;
//! - `group` is 1, every stride is 1, `auto_pad` is absent or `NOTSET`;
//! - on each spatial axis with a kernel longer than 1, the kernel is odd, the dilation is at
//!   least that axis' size, and both pads equal `dilation * (k - 1) / 2` (so the output has
//!   the input's size and the centre tap sits on the output pixel).
//!
//! Proof sketch: with pad `p = d (k-1)/2`, output `i` reads input `i + j d` for
//! `j = -(k-1)/2 ..= (k-1)/2`; for `j != 0`, `|j d| >= d >= H`, so the index is outside
//! `0..H`, i.e. in the zero padding. Only `j = 0` contributes: a 1x1 convolution with
//! the centre weights, no padding, same bias.

use std::path::Path;

use prost::Message as _;
use tract_onnx::pb;

use crate::error::{Error, Result};

pub(crate) mod pass;

use pass::{conv_facts, set_ints, sub_kernel, ConvFacts, Pass};

/// One convolution the rewrite replaced.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RewrittenConv {
    /// The ONNX node's name (or its first output's name if it has none).
    pub node: String,
    /// Input spatial size `[H, W]` at that node.
    pub feature_hw: [usize; 2],
    /// Original kernel size `[kh, kw]`.
    pub kernel: [usize; 2],
    /// Original dilations `[dh, dw]`.
    pub dilations: [usize; 2],
}

/// Rewrite, in place, every convolution of `proto`'s main graph whose dilation saturates its
/// feature map (see the module docs for the exact conditions). `input_shape` is the model
/// input's `N x C x H x W`; `path` only names the file in errors. Returns what it replaced.
pub fn rewrite_saturated_dilations(
    proto: &mut pb::ModelProto,
    input_shape: &[usize],
    path: &Path,
) -> Result<Vec<RewrittenConv>> {
    let (mut pass, old_nodes) = Pass::begin(proto, input_shape, path, "Conv")?;
    let mut done = vec![];
    for mut node in old_nodes {
        let plan = conv_facts(&node, pass.graph, &pass.shapes).and_then(|f| Some((saturated(&f)?, f)));
        if let Some((rewritten, ConvFacts { weight, weights, weight_dims: [m, c, kh, kw], .. })) = plan {
            let (ch, cw) = ((kh - 1) / 2, (kw - 1) / 2);
            let centre = sub_kernel(&weights, [m, c, kh, kw], (ch, ch), (cw, cw));
            node.input[1] = pass.add_f32(&format!("{weight}__centre_1x1"), &[m, c, 1, 1], &centre);
            set_ints(&mut node, "kernel_shape", vec![1, 1]);
            set_ints(&mut node, "dilations", vec![1, 1]);
            set_ints(&mut node, "pads", vec![0; 4]);
            pass.replaced(weight);
            done.push(rewritten);
        }
        pass.keep(node);
    }
    pass.finish();
    Ok(done)
}

/// What the rewrite replaces of a convolution with `facts`, if they pass the module docs'
/// conditions.
fn saturated(facts: &ConvFacts) -> Option<RewrittenConv> {
    let ConvFacts { input_nchw: shape, weight_dims: [_, c, kh, kw], group, strides, dilations: dil, pads, .. } = facts;
    let group_ok = *group == 1 && shape[1] == *c;
    if !group_ok || strides != &[1, 1] || dil.len() != 2 || pads.len() != 4 {
        return None;
    }
    let hw = [shape[2], shape[3]];
    let k = [*kh, *kw];
    let axis_ok = |a: usize| {
        let (k, d, n) = (k[a] as i64, dil[a], hw[a] as i64);
        let p = d * (k - 1) / 2;
        (k == 1 && pads[a] == 0 && pads[a + 2] == 0) || (k % 2 == 1 && d >= n && pads[a] == p && pads[a + 2] == p)
    };
    if !(axis_ok(0) && axis_ok(1)) || k == [1, 1] {
        return None;
    }
    Some(RewrittenConv {
        node: facts.name.clone(),
        feature_hw: hw,
        kernel: k,
        dilations: [dil[0] as usize, dil[1] as usize],
    })
}

/// Decode an ONNX file into its protobuf.
pub fn read_model_proto(path: &Path) -> Result<pb::ModelProto> {
    let bytes = std::fs::read(path).map_err(|source| Error::Io { path: path.to_path_buf(), source })?;
    pb::ModelProto::decode(bytes.as_slice()).map_err(|source| Error::Decode { path: path.to_path_buf(), source })
}
