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

use std::collections::HashSet;
use std::path::Path;

use prost::Message as _;
use tract_onnx::pb::{self, attribute_proto::AttributeType, tensor_proto::DataType};
use tract_onnx::prelude::*;

use crate::error::{Error, Result};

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

/// The name tract gives the InferenceModel node made from `node`.
pub(crate) fn tract_name(node: &pb::NodeProto) -> Option<String> {
    if !node.name.is_empty() {
        Some(node.name.clone())
    } else {
        node.output.first().filter(|o| !o.is_empty()).cloned()
    }
}

pub(crate) fn ints(node: &pb::NodeProto, name: &str) -> Option<Vec<i64>> {
    node.attribute.iter().find(|a| a.name == name).map(|a| a.ints.clone())
}

pub(crate) fn int(node: &pb::NodeProto, name: &str) -> Option<i64> {
    node.attribute.iter().find(|a| a.name == name).map(|a| a.i)
}

fn set_ints(node: &mut pb::NodeProto, name: &str, v: Vec<i64>) {
    node.attribute.retain(|a| a.name != name);
    node.attribute.push(pb::AttributeProto {
        name: name.to_string(),
        r#type: AttributeType::Ints as i32,
        ints: v,
        ..Default::default()
    });
}

/// The float32 values of an initializer held in the file, or None.
pub(crate) fn f32_values(t: &pb::TensorProto) -> Option<Vec<f32>> {
    if t.data_type != DataType::Float as i32 || !t.external_data.is_empty() {
        return None;
    }
    let n: i64 = t.dims.iter().product();
    let v: Vec<f32> = if !t.raw_data.is_empty() {
        t.raw_data.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect()
    } else {
        t.float_data.clone()
    };
    (v.len() as i64 == n).then_some(v)
}

/// Shapes of every Conv node's data input, from tract's analysis of the model with its input
/// fixed to `input_shape`. Missing entries mean "unknown" (that node is then left alone).
pub(crate) fn conv_input_shapes(
    proto: &pb::ModelProto,
    input_shape: &[usize],
    path: &Path,
) -> Result<std::collections::HashMap<String, Vec<usize>>> {
    let mut model = tract_onnx::onnx().model_for_proto_model(proto).map_err(|e| Error::tract(path, "parse", e))?;
    model = model
        .with_input_fact(0, f32::fact(input_shape).into())
        .map_err(|e| Error::tract(path, "set the input shape of", e))?;
    // A partial analysis is fine: shapes it cannot fix stay unknown and block the rewrite.
    let _ = model.analyse(false);
    let mut shapes = std::collections::HashMap::new();
    let graph = proto.graph.as_ref().map(|g| g.node.as_slice()).unwrap_or(&[]);
    for name in graph.iter().filter(|n| n.op_type == "Conv").filter_map(tract_name) {
        let Ok(node) = model.node_by_name(&name) else { continue };
        let Some(&input) = node.inputs.first() else { continue };
        if let Ok(fact) = model.outlet_fact(input) {
            if let Ok(Some(s)) = fact.shape.as_concrete_finite() {
                shapes.insert(name, s.to_vec());
            }
        }
    }
    Ok(shapes)
}

/// Rewrite, in place, every convolution of `proto`'s main graph whose dilation saturates its
/// feature map (see the module docs for the exact conditions). `input_shape` is the model
/// input's `N x C x H x W`; `path` only names the file in errors. Returns what it replaced.
pub fn rewrite_saturated_dilations(
    proto: &mut pb::ModelProto,
    input_shape: &[usize],
    path: &Path,
) -> Result<Vec<RewrittenConv>> {
    let shapes = conv_input_shapes(proto, input_shape, path)?;
    let Some(graph) = proto.graph.as_mut() else {
        return Err(Error::contract(path, "the model has no graph"));
    };
    let graph_inputs: HashSet<String> = graph.input.iter().map(|i| i.name.clone()).collect();
    let mut done = vec![];
    let mut new_inits = vec![];
    let mut replaced_weights = HashSet::new();
    for node in graph.node.iter_mut() {
        if node.op_type != "Conv" || !(node.domain.is_empty() || node.domain == "ai.onnx") {
            continue;
        }
        let (Some(name), Some(wname)) = (tract_name(node), node.input.get(1).cloned()) else { continue };
        let Some(shape) = shapes.get(&name).filter(|s| s.len() == 4) else { continue };
        if graph_inputs.contains(&wname) {
            continue;
        }
        let Some(w) = graph.initializer.iter().find(|t| t.name == wname) else { continue };
        let Some(wv) = f32_values(w) else { continue };
        if w.dims.len() != 4 || w.dims.iter().any(|&d| d <= 0) {
            continue;
        }
        let dims: Vec<usize> = w.dims.iter().map(|&d| d as usize).collect();
        let (m, c, kh, kw) = (dims[0], dims[1], dims[2], dims[3]);
        let auto_pad = node.attribute.iter().find(|a| a.name == "auto_pad").map(|a| a.s.clone());
        let ok_pad_mode = auto_pad.is_none_or(|s| s.is_empty() || s == b"NOTSET");
        let group_ok = int(node, "group").unwrap_or(1) == 1 && shape[1] == c;
        let strides = ints(node, "strides").unwrap_or_else(|| vec![1, 1]);
        let dil = ints(node, "dilations").unwrap_or_else(|| vec![1, 1]);
        let pads = ints(node, "pads").unwrap_or_else(|| vec![0; 4]);
        let kshape_ok = ints(node, "kernel_shape").is_none_or(|k| k == [kh as i64, kw as i64]);
        if !ok_pad_mode || !group_ok || !kshape_ok || strides != [1, 1] || dil.len() != 2 || pads.len() != 4 {
            continue;
        }
        let hw = [shape[2], shape[3]];
        let k = [kh, kw];
        let axis_ok = |a: usize| {
            let (k, d, n) = (k[a] as i64, dil[a], hw[a] as i64);
            let p = d * (k - 1) / 2;
            (k == 1 && pads[a] == 0 && pads[a + 2] == 0) || (k % 2 == 1 && d >= n && pads[a] == p && pads[a + 2] == p)
        };
        if !(axis_ok(0) && axis_ok(1)) || (kh == 1 && kw == 1) {
            continue;
        }
        let (ch, cw) = ((kh - 1) / 2, (kw - 1) / 2);
        let mut centre = Vec::with_capacity(m * c * 4);
        for o in 0..m {
            for i in 0..c {
                let v = wv[((o * c + i) * kh + ch) * kw + cw];
                centre.extend_from_slice(&v.to_le_bytes());
            }
        }
        let new_name = format!("{wname}__centre_1x1");
        new_inits.push(pb::TensorProto {
            name: new_name.clone(),
            dims: vec![m as i64, c as i64, 1, 1],
            data_type: DataType::Float as i32,
            raw_data: centre,
            ..Default::default()
        });
        node.input[1] = new_name;
        set_ints(node, "kernel_shape", vec![1, 1]);
        set_ints(node, "dilations", vec![1, 1]);
        set_ints(node, "pads", vec![0; 4]);
        replaced_weights.insert(wname);
        done.push(RewrittenConv {
            node: name,
            feature_hw: hw,
            kernel: [kh, kw],
            dilations: [dil[0] as usize, dil[1] as usize],
        });
    }
    swap_initializers(graph, &replaced_weights, new_inits);
    Ok(done)
}

/// After a rewrite: drops the `replaced` initializers that no node reads any more (not when a
/// subgraph could read them), then adds the rewrite's `new_inits`.
pub(crate) fn swap_initializers(
    graph: &mut pb::GraphProto,
    replaced: &HashSet<String>,
    new_inits: Vec<pb::TensorProto>,
) {
    let has_subgraphs = graph.node.iter().any(|n| n.attribute.iter().any(|a| a.g.is_some() || !a.graphs.is_empty()));
    if !has_subgraphs {
        let used: HashSet<&str> = graph.node.iter().flat_map(|n| n.input.iter().map(|s| s.as_str())).collect();
        let unused: HashSet<String> = replaced.iter().filter(|w| !used.contains(w.as_str())).cloned().collect();
        graph.initializer.retain(|t| !unused.contains(&t.name));
    }
    graph.initializer.extend(new_inits);
}

/// Decode an ONNX file into its protobuf.
pub fn read_model_proto(path: &Path) -> Result<pb::ModelProto> {
    let bytes = std::fs::read(path).map_err(|source| Error::Io { path: path.to_path_buf(), source })?;
    pb::ModelProto::decode(bytes.as_slice()).map_err(|source| Error::Decode { path: path.to_path_buf(), source })
}
