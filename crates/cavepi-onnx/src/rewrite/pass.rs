//! What every graph rewrite pass is built on: the opset gate, the shapes tract's analysis gives
//! the nodes a pass looks at, the names the graph already uses (and fresh ones that do not clash
//! with them), and the node list and initializers the pass rebuilds ([`Pass`]); the facts of a
//! `Conv` node every convolution pass checks first ([`conv_facts`]); and the readers and
//! builders of the attributes and tensors the passes read and write.

use std::collections::{HashMap, HashSet};
use std::ops::RangeBounds;
use std::path::Path;

use tract_onnx::pb::{self, attribute_proto::AttributeType, tensor_proto::DataType};
use tract_onnx::prelude::*;

use crate::error::{Error, Result};

/// One convolution a split pass replaced (the border split's padding-free blocks, the per-tap
/// split's 1x1 convolutions).
#[derive(Debug, Clone, PartialEq)]
pub struct SplitConv {
    /// The ONNX node's name (or its first output's name if it has none).
    pub node: String,
    /// Input spatial size `[H, W]` at that node.
    pub feature_hw: [usize; 2],
    /// Original kernel size `[kh, kw]`.
    pub kernel: [usize; 2],
    /// Original dilations `[dh, dw]`.
    pub dilations: [usize; 2],
    /// Number of convolutions it became: blocks (border split) or taps that read real input
    /// somewhere (per-tap split).
    pub parts: usize,
    /// Fraction of the original multiply-adds they compute.
    pub kept_fraction: f64,
}

/// The version of the default ONNX domain (`""` or `ai.onnx`) that `proto` imports, if any.
pub(crate) fn default_opset(proto: &pb::ModelProto) -> Option<i64> {
    proto.opset_import.iter().find(|o| is_default_domain(&o.domain)).map(|o| o.version)
}

/// Whether `proto` imports the default ONNX domain at a version in `opsets` (a model that does
/// not import it is outside every range).
pub(crate) fn imports_default_opset(proto: &pb::ModelProto, opsets: impl RangeBounds<i64>) -> bool {
    default_opset(proto).is_some_and(|v| opsets.contains(&v))
}

fn is_default_domain(domain: &str) -> bool {
    domain.is_empty() || domain == "ai.onnx"
}

/// Whether `node` is an `op_type` of the default ONNX domain.
pub(crate) fn is_op(node: &pb::NodeProto, op_type: &str) -> bool {
    node.op_type == op_type && is_default_domain(&node.domain)
}

/// The name tract gives the InferenceModel node made from `node`.
pub(crate) fn tract_name(node: &pb::NodeProto) -> Option<String> {
    if !node.name.is_empty() {
        Some(node.name.clone())
    } else {
        node.output.first().filter(|o| !o.is_empty()).cloned()
    }
}

/// The concrete shapes at one node, from tract's analysis.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct NodeShapes {
    /// Its first input's shape.
    pub input: Vec<usize>,
    /// Its first output's shape, where the analysis fixed it.
    pub output: Option<Vec<usize>>,
}

/// Shapes at every `op_type` node of `proto`'s main graph whose first input's shape tract's
/// analysis of the model, with its input fixed to `input_shape`, makes concrete; keyed by
/// [`tract_name`]. A missing entry means "unknown" (a pass then leaves that node alone).
pub(crate) fn node_shapes(
    proto: &pb::ModelProto,
    input_shape: &[usize],
    path: &Path,
    op_type: &str,
) -> Result<HashMap<String, NodeShapes>> {
    let mut model = tract_onnx::onnx().model_for_proto_model(proto).map_err(|e| Error::tract(path, "parse", e))?;
    model = model
        .with_input_fact(0, f32::fact(input_shape).into())
        .map_err(|e| Error::tract(path, "set the input shape of", e))?;
    // A partial analysis is fine: shapes it cannot fix stay unknown and block the rewrite.
    let _ = model.analyse(false);
    let concrete = |o: OutletId| {
        model.outlet_fact(o).ok().and_then(|f| f.shape.as_concrete_finite().ok().flatten().map(|s| s.to_vec()))
    };
    let mut shapes = HashMap::new();
    let nodes = proto.graph.as_ref().map(|g| g.node.as_slice()).unwrap_or(&[]);
    for name in nodes.iter().filter(|n| n.op_type == op_type).filter_map(tract_name) {
        let Ok(node) = model.node_by_name(&name) else { continue };
        let Some(&first) = node.inputs.first() else { continue };
        if let Some(input) = concrete(first) {
            let output = concrete(OutletId::new(node.id, 0));
            shapes.insert(name, NodeShapes { input, output });
        }
    }
    Ok(shapes)
}

/// The names a graph already gives its values and nodes, and fresh ones that clash with none
/// of them.
#[derive(Debug, Clone, Default)]
pub(crate) struct Names {
    taken: HashSet<String>,
}

impl Names {
    /// The names `graph` uses: its inputs, outputs, initializers and value annotations, and its
    /// nodes' names and outputs.
    pub fn of(graph: &pb::GraphProto) -> Self {
        let mut taken: HashSet<String> = graph.node.iter().flat_map(|n| n.output.iter().cloned()).collect();
        taken.extend(graph.node.iter().map(|n| n.name.clone()));
        taken.extend(graph.initializer.iter().map(|t| t.name.clone()));
        for values in [&graph.input, &graph.output, &graph.value_info] {
            taken.extend(values.iter().map(|v| v.name.clone()));
        }
        Names { taken }
    }

    /// `prefix` itself if no one uses it yet, else the first free `{prefix}_1`, `{prefix}_2`,
    /// ...; taken from then on.
    pub fn fresh(&mut self, prefix: &str) -> String {
        let mut name = prefix.to_string();
        let mut i = 0;
        while self.taken.contains(&name) {
            i += 1;
            name = format!("{prefix}_{i}");
        }
        self.taken.insert(name.clone());
        name
    }
}

/// A pass over a model's main graph under way: [`Pass::begin`] takes the graph's nodes out, the
/// pass walks them and [`Pass::keep`]s each, or adds what replaces it; [`Pass::finish`] puts
/// the new node list in, drops the initializers it replaced that no node reads any more and
/// adds the ones it made.
pub(crate) struct Pass<'a> {
    /// The main graph (its nodes taken out until [`Pass::finish`]).
    pub graph: &'a mut pb::GraphProto,
    /// Shapes at the nodes of the op type the pass looks at ([`node_shapes`]).
    pub shapes: HashMap<String, NodeShapes>,
    names: Names,
    nodes: Vec<pb::NodeProto>,
    inits: Vec<pb::TensorProto>,
    replaced: HashSet<String>,
}

impl<'a> Pass<'a> {
    /// Start a pass over `proto`'s main graph that looks at its `op_type` nodes; returns it
    /// with the graph's nodes, in order, for the pass to walk. `input_shape` is the model
    /// input's `N x C x H x W`; `path` only names the file in errors.
    pub fn begin(
        proto: &'a mut pb::ModelProto,
        input_shape: &[usize],
        path: &Path,
        op_type: &str,
    ) -> Result<(Self, Vec<pb::NodeProto>)> {
        let shapes = node_shapes(proto, input_shape, path, op_type)?;
        let Some(graph) = proto.graph.as_mut() else {
            return Err(Error::contract(path, "the model has no graph"));
        };
        let names = Names::of(graph);
        let old = std::mem::take(&mut graph.node);
        let nodes = Vec::with_capacity(old.len());
        Ok((Pass { graph, shapes, names, nodes, inits: vec![], replaced: HashSet::new() }, old))
    }

    /// A fresh name from `prefix` ([`Names::fresh`]).
    pub fn fresh(&mut self, prefix: &str) -> String {
        self.names.fresh(prefix)
    }

    /// Append `node` to the new node list as it is.
    pub fn keep(&mut self, node: pb::NodeProto) {
        self.nodes.push(node);
    }

    /// Append a new `op_type` node with a fresh name from `name`, reading `input`, writing
    /// `output`.
    pub fn add_node(
        &mut self,
        op_type: &str,
        name: &str,
        input: Vec<String>,
        output: String,
        attribute: Vec<pb::AttributeProto>,
    ) {
        let name = self.fresh(name);
        self.nodes.push(pb::NodeProto {
            name,
            op_type: op_type.into(),
            input,
            output: vec![output],
            attribute,
            ..Default::default()
        });
    }

    /// The last node of the new node list.
    pub fn last_node(&mut self) -> Option<&mut pb::NodeProto> {
        self.nodes.last_mut()
    }

    /// Add a float32 initializer of `dims` holding `values` (row-major) under a fresh name
    /// from `prefix`; returns its name.
    pub fn add_f32(&mut self, prefix: &str, dims: &[usize], values: &[f32]) -> String {
        let name = self.fresh(prefix);
        self.inits.push(pb::TensorProto {
            name: name.clone(),
            dims: dims.iter().map(|&d| d as i64).collect(),
            data_type: DataType::Float as i32,
            raw_data: values.iter().flat_map(|x| x.to_le_bytes()).collect(),
            ..Default::default()
        });
        name
    }

    /// Add a 1-D int64 initializer holding `values` under a fresh name from `prefix`; returns
    /// its name.
    pub fn add_i64(&mut self, prefix: &str, values: &[i64]) -> String {
        let name = self.fresh(prefix);
        self.inits.push(pb::TensorProto {
            name: name.clone(),
            dims: vec![values.len() as i64],
            data_type: DataType::Int64 as i32,
            raw_data: values.iter().flat_map(|x| x.to_le_bytes()).collect(),
            ..Default::default()
        });
        name
    }

    /// Add a `Slice` of `x` to rows `start[0]..end[0]` and columns `start[1]..end[1]` (axes 2
    /// and 3), its initializers and output named from `tag`; returns its output.
    pub fn add_slice_hw(&mut self, x: &str, tag: &str, start: [usize; 2], end: [usize; 2]) -> String {
        let starts = self.add_i64(&format!("{tag}_starts"), &[start[0] as i64, start[1] as i64]);
        let ends = self.add_i64(&format!("{tag}_ends"), &[end[0] as i64, end[1] as i64]);
        let axes = self.add_i64(&format!("{tag}_axes"), &[2, 3]);
        let out = self.fresh(&format!("{tag}_in"));
        self.add_node("Slice", &format!("{tag}_slice"), vec![x.to_string(), starts, ends, axes], out.clone(), vec![]);
        out
    }

    /// Note that the initializer `name` was replaced: [`Pass::finish`] drops it if no node
    /// reads it any more.
    pub fn replaced(&mut self, name: String) {
        self.replaced.insert(name);
    }

    /// Put the new node list into the graph, drop the replaced initializers no node reads any
    /// more (none when a subgraph could read them), then add the new initializers.
    pub fn finish(self) {
        let Pass { graph, nodes, inits, replaced, .. } = self;
        graph.node = nodes;
        let has_subgraphs =
            graph.node.iter().any(|n| n.attribute.iter().any(|a| a.g.is_some() || !a.graphs.is_empty()));
        if !has_subgraphs && !replaced.is_empty() {
            let used: HashSet<&str> = graph.node.iter().flat_map(|n| n.input.iter().map(|s| s.as_str())).collect();
            let unused: HashSet<&String> = replaced.iter().filter(|w| !used.contains(w.as_str())).collect();
            graph.initializer.retain(|t| !unused.contains(&t.name));
        }
        graph.initializer.extend(inits);
    }
}

/// What every convolution pass reads off a `Conv` node before its own conditions.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct ConvFacts {
    /// The node's [`tract_name`].
    pub name: String,
    /// The weight initializer's name.
    pub weight: String,
    /// Its float32 values, row-major.
    pub weights: Vec<f32>,
    /// Its shape `[M, C / group, kh, kw]`.
    pub weight_dims: [usize; 4],
    /// The data input's `[N, C, H, W]`.
    pub input_nchw: [usize; 4],
    /// `group` (1 where absent).
    pub group: i64,
    /// `strides` (`[1, 1]` where absent).
    pub strides: Vec<i64>,
    /// `dilations` (`[1, 1]` where absent).
    pub dilations: Vec<i64>,
    /// `pads`, `[top, left, bottom, right]` (zeros where absent).
    pub pads: Vec<i64>,
}

/// The facts of `node` where it is a `Conv` of the default domain whose data input's shape is
/// known and 4-D, whose weight is a float32 initializer of `graph` held in the file (not
/// external, not a graph input that could override it) of shape `M x C/group x kh x kw`, its
/// `kernel_shape` attribute, if any, agreeing, and whose `auto_pad` is absent or `NOTSET`;
/// `None` otherwise.
pub(crate) fn conv_facts(
    node: &pb::NodeProto,
    graph: &pb::GraphProto,
    shapes: &HashMap<String, NodeShapes>,
) -> Option<ConvFacts> {
    if !is_op(node, "Conv") {
        return None;
    }
    let name = tract_name(node)?;
    let weight = node.input.get(1)?.clone();
    let input_nchw: [usize; 4] = shapes.get(&name)?.input.as_slice().try_into().ok()?;
    if graph.input.iter().any(|i| i.name == weight) {
        return None;
    }
    let w = graph.initializer.iter().find(|t| t.name == weight)?;
    let weights = f32_values(w)?;
    let dims: [i64; 4] = w.dims.as_slice().try_into().ok()?;
    if dims.iter().any(|&d| d <= 0) {
        return None;
    }
    let weight_dims = dims.map(|d| d as usize);
    let auto_pad = string(node, "auto_pad");
    let pad_mode_ok = auto_pad.is_none_or(|s| s.is_empty() || s == b"NOTSET");
    let kernel_ok = ints(node, "kernel_shape").is_none_or(|k| k == [dims[2], dims[3]]);
    if !pad_mode_ok || !kernel_ok {
        return None;
    }
    Some(ConvFacts {
        name,
        weight,
        weights,
        weight_dims,
        input_nchw,
        group: int(node, "group").unwrap_or(1),
        strides: ints(node, "strides").unwrap_or_else(|| vec![1, 1]),
        dilations: ints(node, "dilations").unwrap_or_else(|| vec![1, 1]),
        pads: ints(node, "pads").unwrap_or_else(|| vec![0; 4]),
    })
}

/// The taps `rows.0..=rows.1` x `cols.0..=cols.1` (kernel indices) of the row-major
/// `M x C x kh x kw` kernel `w`, as a row-major `M x C x th x tw` kernel.
pub(crate) fn sub_kernel(w: &[f32], dims: [usize; 4], rows: (usize, usize), cols: (usize, usize)) -> Vec<f32> {
    let [m, c, kh, kw] = dims;
    let mut out = Vec::with_capacity(m * c * (rows.1 + 1 - rows.0) * (cols.1 + 1 - cols.0));
    for o in 0..m {
        for i in 0..c {
            for y in rows.0..=rows.1 {
                let row = ((o * c + i) * kh + y) * kw;
                out.extend_from_slice(&w[row + cols.0..=row + cols.1]);
            }
        }
    }
    out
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

/// The `ints` of `node`'s attribute `name`, if it has one.
pub(crate) fn ints(node: &pb::NodeProto, name: &str) -> Option<Vec<i64>> {
    node.attribute.iter().find(|a| a.name == name).map(|a| a.ints.clone())
}

/// The `i` of `node`'s attribute `name`, if it has one.
pub(crate) fn int(node: &pb::NodeProto, name: &str) -> Option<i64> {
    node.attribute.iter().find(|a| a.name == name).map(|a| a.i)
}

/// The `s` of `node`'s attribute `name`, if it has one.
pub(crate) fn string(node: &pb::NodeProto, name: &str) -> Option<Vec<u8>> {
    node.attribute.iter().find(|a| a.name == name).map(|a| a.s.clone())
}

/// Replace `node`'s attribute `name` (if any) by the ints `v`, appended last.
pub(crate) fn set_ints(node: &mut pb::NodeProto, name: &str, v: Vec<i64>) {
    node.attribute.retain(|a| a.name != name);
    node.attribute.push(ints_attr(name, v));
}

/// An `INTS` attribute.
pub(crate) fn ints_attr(name: &str, v: Vec<i64>) -> pb::AttributeProto {
    pb::AttributeProto { name: name.to_string(), r#type: AttributeType::Ints as i32, ints: v, ..Default::default() }
}

/// An `INT` attribute.
pub(crate) fn int_attr(name: &str, v: i64) -> pb::AttributeProto {
    pb::AttributeProto { name: name.to_string(), r#type: AttributeType::Int as i32, i: v, ..Default::default() }
}

/// A `STRING` attribute.
pub(crate) fn string_attr(name: &str, v: &str) -> pb::AttributeProto {
    pb::AttributeProto {
        name: name.to_string(),
        r#type: AttributeType::String as i32,
        s: v.as_bytes().to_vec(),
        ..Default::default()
    }
}

/// The attributes of a padding-free, unstrided, ungrouped convolution with `kernel` and
/// `dilations`.
pub(crate) fn plain_conv_attrs(kernel: [usize; 2], dilations: [usize; 2]) -> Vec<pb::AttributeProto> {
    vec![
        ints_attr("kernel_shape", vec![kernel[0] as i64, kernel[1] as i64]),
        ints_attr("dilations", vec![dilations[0] as i64, dilations[1] as i64]),
        ints_attr("pads", vec![0; 4]),
        ints_attr("strides", vec![1, 1]),
        int_attr("group", 1),
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    fn value(name: &str) -> pb::ValueInfoProto {
        pb::ValueInfoProto { name: name.into(), ..Default::default() }
    }

    #[test]
    fn fresh_names_avoid_every_name_the_graph_uses() {
        let graph = pb::GraphProto {
            node: vec![pb::NodeProto {
                name: "node".into(),
                op_type: "Relu".into(),
                input: vec!["input".into()],
                output: vec!["hidden".into()],
                ..Default::default()
            }],
            initializer: vec![pb::TensorProto { name: "weight".into(), ..Default::default() }],
            input: vec![value("input")],
            output: vec![value("output")],
            value_info: vec![value("annotated")],
            ..Default::default()
        };
        let mut names = Names::of(&graph);
        for taken in ["node", "input", "hidden", "weight", "output", "annotated"] {
            assert_eq!(names.fresh(taken), format!("{taken}_1"));
        }
        assert_eq!(names.fresh("input"), "input_2");
        assert_eq!(names.fresh("new"), "new");
        assert_eq!(names.fresh("new"), "new_1");
    }

    #[test]
    fn sub_kernels_keep_the_taps_in_order() {
        // 2 x 1 x 3 x 3, values = index.
        let w: Vec<f32> = (0..18).map(|i| i as f32).collect();
        assert_eq!(sub_kernel(&w, [2, 1, 3, 3], (1, 1), (1, 1)), [4.0, 13.0]);
        assert_eq!(sub_kernel(&w, [2, 1, 3, 3], (0, 1), (1, 2)), [1.0, 2.0, 4.0, 5.0, 10.0, 11.0, 13.0, 14.0]);
        assert_eq!(sub_kernel(&w, [2, 1, 3, 3], (0, 2), (0, 2)), w);
    }
}
