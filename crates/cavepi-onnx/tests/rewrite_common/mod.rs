//! What the rewrite tests share: the fixtures and their comparison against PyTorch; running a
//! rewrite on a synthetic model and checking it left the model alone, or that the segmenter
//! gives the same logits with it; and the builders of the small synthetic ONNX models (seeded
//! weights, fixed shapes).
// Each test binary uses a part of this.
#![allow(dead_code)]

use std::fmt::Debug;
use std::path::{Path, PathBuf};

use cavepi_onnx::rewrite_borders::SplitConv;
use cavepi_onnx::{OnnxSegmenter, SegmenterConfig};
use prost::Message as _;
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

/// One of the fixture models, with its input and PyTorch's logits for it.
pub struct Fixture {
    /// The file name without `.onnx`.
    pub stem: String,
    /// The model file.
    pub model: PathBuf,
    /// The NCHW input.
    pub input: Vec<f32>,
    /// PyTorch's logits for `input`.
    pub torch: Vec<f32>,
}

impl Fixture {
    /// The fixture `stem`; panics, saying where it belongs, if its model is absent.
    pub fn load(stem: &str) -> Self {
        let model = fixture(&format!("{stem}.onnx"));
        assert!(
            model.exists(),
            "{stem}: {} is absent: the full model is one of the shared fixtures beside the repository (../shared/fixtures)",
            model.display()
        );
        let input = read_f32(&fixture(&format!("{stem}_input.f32")));
        let torch = read_f32(&fixture(&format!("{stem}_output_torch.f32")));
        Fixture { stem: stem.into(), model, input, torch }
    }

    /// The logits of the model loaded with `config`.
    pub fn logits(&self, config: SegmenterConfig) -> Vec<f32> {
        OnnxSegmenter::load_with(&self.model, config).expect("load").infer_logits(&self.input).unwrap()
    }

    /// `got` (the logits with `what`) is within `max_abs_bound` of `reference` (the logits
    /// `without`), within the fixture bounds of PyTorch's, and has the argmax of both.
    pub fn assert_close(&self, what: &str, got: &[f32], without: &str, reference: &[f32], max_abs_bound: f32) {
        let stem = &self.stem;
        let (d, dt, l2) = (max_abs(got, reference), max_abs(got, &self.torch), rel_l2(got, &self.torch));
        println!("{stem}: {what} vs {without}: max abs {d:.3e}; vs torch: max abs {dt:.3e}, rel L2 {l2:.3e}");
        assert!(d <= max_abs_bound, "{stem}: {what} changed the logits by {d}");
        assert!(dt <= TORCH_MAX_ABS && l2 <= TORCH_REL_L2, "{stem}: {dt} / {l2} from torch");
        assert_eq!(argmax(got), argmax(&self.torch), "{stem}: argmax differs from torch");
        assert_eq!(argmax(got), argmax(reference), "{stem}: argmax differs from {without}");
    }
}

// ---- a rewrite on a synthetic model ----

/// A rewrite pass's signature.
pub type Rewrite<T> = fn(&mut pb::ModelProto, &[usize], &Path) -> cavepi_onnx::Result<Vec<T>>;

/// Where the synthetic models "are" (only named in errors).
pub const SYNTHETIC: &str = "synthetic.onnx";

/// `proto` rewritten by `rewrite` for a `1 x 3 x hw` input, and what it reported.
pub fn rewritten<T>(proto: &pb::ModelProto, hw: [usize; 2], rewrite: Rewrite<T>) -> (pb::ModelProto, Vec<T>) {
    let mut out = proto.clone();
    let done = rewrite(&mut out, &[1, 3, hw[0], hw[1]], Path::new(SYNTHETIC)).expect("rewrite");
    (out, done)
}

/// A split pass on `model(spec)` fired once, on the convolution "dilated", in `parts` parts;
/// the convolution and its kernel are gone, no graph input is written over, and on
/// `config(on, threads)` the model gives the same logits, on 1 and 2 threads. Returns the
/// rewritten model and what the pass reported.
pub fn assert_split_once(
    spec: &ConvSpec,
    parts: usize,
    split: Rewrite<SplitConv>,
    config: impl Fn(bool, usize) -> SegmenterConfig,
) -> (pb::ModelProto, SplitConv) {
    let proto = model(spec);
    let (out, done) = rewritten(&proto, spec.hw, split);
    assert_eq!(done.len(), 1, "{done:?}");
    assert_eq!(done[0].node, "dilated");
    assert_eq!(done[0].parts, parts, "{done:?}");
    let graph = out.graph.as_ref().unwrap();
    assert!(graph.node.iter().all(|n| n.op_type != "Conv" || n.name != "dilated"));
    assert!(graph.initializer.iter().all(|t| t.name != "w1"), "the replaced kernel is dropped");
    assert_inputs_not_shadowed(&proto, &out);
    assert_same_logits(&proto, &out, spec.hw, config, 1e-5);
    let done = done.into_iter().next().unwrap();
    (out, done)
}

/// `rewrite` reports nothing on `proto` and leaves it byte for byte as it was.
pub fn assert_untouched<T: Debug>(proto: &pb::ModelProto, hw: [usize; 2], rewrite: Rewrite<T>) {
    let (out, done) = rewritten(proto, hw, rewrite);
    assert!(done.is_empty(), "fired: {done:?}");
    assert_eq!(out.encode_to_vec(), proto.encode_to_vec(), "a model the rewrite did not fire on was changed");
}

/// On `original` with the rewrite switched on (`config(true, threads)`) and on `rewritten`
/// with it off (`config(false, threads)`), on 1 and 2 threads, the segmenter gives the logits
/// of `original` with it off on 1 thread, within `rel` of their largest magnitude (at least 1).
pub fn assert_same_logits(
    original: &pb::ModelProto,
    rewritten: &pb::ModelProto,
    hw: [usize; 2],
    config: impl Fn(bool, usize) -> SegmenterConfig,
    rel: f32,
) {
    let path = Path::new(SYNTHETIC);
    let logits = |proto: &pb::ModelProto, config| {
        OnnxSegmenter::from_proto(proto.clone(), path, config).unwrap().infer_logits(&input(hw)).unwrap()
    };
    let reference = logits(original, config(false, 1));
    let scale = reference.iter().fold(0f32, |m, v| m.max(v.abs()));
    for threads in [1, 2] {
        // through the segmenter's own path (the config flag) as well as on the rewritten proto
        for got in [logits(original, config(true, threads)), logits(rewritten, config(false, threads))] {
            let d = max_abs(&got, &reference);
            assert!(d <= rel * scale.max(1.0), "{hw:?}: the rewrite changed the logits by {d} (scale {scale})");
        }
    }
}

/// No value the rewrite added to `after` is named like one of `before`'s graph inputs: no
/// node output, no initializer.
pub fn assert_inputs_not_shadowed(before: &pb::ModelProto, after: &pb::ModelProto) {
    let graph = after.graph.as_ref().unwrap();
    for input in &before.graph.as_ref().unwrap().input {
        let writers = graph.node.iter().filter(|n| n.output.contains(&input.name)).count();
        let initializers = graph.initializer.iter().filter(|t| t.name == input.name).count();
        assert_eq!((writers, initializers), (0, 0), "the graph input {} is written over", input.name);
    }
}

// ---- builders ----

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
    cavepi_onnx::models::value_info(name, &dims.iter().map(|&d| d as i64).collect::<Vec<_>>())
}

pub fn attr_ints(name: &str, v: &[i64]) -> pb::AttributeProto {
    pb::AttributeProto { name: name.into(), r#type: AttributeType::Ints as i32, ints: v.to_vec(), ..Default::default() }
}

pub fn attr_int(name: &str, v: i64) -> pb::AttributeProto {
    pb::AttributeProto { name: name.into(), r#type: AttributeType::Int as i32, i: v, ..Default::default() }
}

pub fn attr_str(name: &str, v: &str) -> pb::AttributeProto {
    pb::AttributeProto {
        name: name.into(),
        r#type: AttributeType::String as i32,
        s: v.as_bytes().to_vec(),
        ..Default::default()
    }
}

pub fn input(hw: [usize; 2]) -> Vec<f32> {
    (0..3 * hw[0] * hw[1]).map(|i| ((i * 7919 % 1009) as f32 / 1009.0 - 0.5) * 2.0).collect()
}

// ---- synthetic models: input -> 1x1 conv (3 -> C) -> the convolution under test ----

/// The test convolution's parameters.
#[derive(Clone)]
pub struct ConvSpec {
    pub hw: [usize; 2],
    pub channels: usize,
    pub kernel: [usize; 2],
    pub dilations: Vec<i64>,
    pub pads: Vec<i64>,
    pub strides: Vec<i64>,
    pub group: i64,
    pub auto_pad: Option<&'static str>,
    pub bias: bool,
    pub weight_is_graph_input: bool,
    pub opset: i64,
}

impl ConvSpec {
    /// A "same" convolution C = 4 -> 2 with dilation `d` and a bias.
    pub fn same(hw: [usize; 2], kernel: [usize; 2], d: [i64; 2]) -> Self {
        let p = [d[0] * (kernel[0] as i64 - 1) / 2, d[1] * (kernel[1] as i64 - 1) / 2];
        ConvSpec {
            hw,
            channels: 4,
            kernel,
            dilations: d.to_vec(),
            pads: vec![p[0], p[1], p[0], p[1]],
            strides: vec![1, 1],
            group: 1,
            auto_pad: None,
            bias: true,
            weight_is_graph_input: false,
            opset: 17,
        }
    }

    /// A "same" depthwise convolution on 2 channels (the model's 2-class output).
    pub fn same_depthwise(hw: [usize; 2], kernel: [usize; 2], d: [i64; 2]) -> Self {
        ConvSpec { channels: 2, group: 2, ..ConvSpec::same(hw, kernel, d) }
    }
}

/// "Same" convolutions like the ASPP's that both splits fire on, with the number of parts
/// each becomes, the same for the border split's blocks and the per-tap split's taps: 3x3 at
/// rate 12 on 16x16; without a bias on 16x10 (W saturates: one block, the centre column of
/// taps); 5x5 at rate 5 on 12x12 (five bands per axis; every tap reads some input); other
/// rates per axis; a 1-wide kernel axis.
pub fn aspp_like_convs() -> Vec<(ConvSpec, usize)> {
    let mut no_bias = ConvSpec::same([16, 10], [3, 3], [12, 12]);
    no_bias.bias = false;
    vec![
        (ConvSpec::same([16, 16], [3, 3], [12, 12]), 9),
        (no_bias, 3),
        (ConvSpec::same([12, 12], [5, 5], [5, 5]), 25),
        (ConvSpec::same([16, 20], [3, 3], [10, 14]), 9),
        (ConvSpec::same([16, 16], [3, 1], [12, 1]), 3),
    ]
}

/// What no convolution split applies to, as variants of `base` (a "same" 3x3 it splits) with
/// what each breaks: a stride, pads that are not "same" (asymmetric, or smaller), groups,
/// `auto_pad`, a weight a graph input can override, an even kernel, and `old_opset` (too old
/// for the operators the pass writes).
pub fn outside_split_preconditions(base: &ConvSpec, old_opset: i64) -> Vec<(&'static str, ConvSpec)> {
    let with = |f: &dyn Fn(&mut ConvSpec)| {
        let mut s = base.clone();
        f(&mut s);
        s
    };
    vec![
        ("strided", with(&|s| s.strides = vec![2, 2])),
        ("asymmetric pads", with(&|s| s.pads = vec![12, 12, 11, 12])),
        ("smaller pads", with(&|s| s.pads = vec![6, 6, 6, 6])),
        ("grouped", with(&|s| s.group = 2)),
        ("auto_pad", with(&|s| s.auto_pad = Some("SAME_UPPER"))),
        ("weight a graph input", with(&|s| s.weight_is_graph_input = true)),
        ("even kernel", {
            let mut s = ConvSpec::same(base.hw, [2, 2], [12, 12]);
            s.pads = vec![6, 6, 6, 6];
            s
        }),
        ("old opset", with(&|s| s.opset = old_opset)),
    ]
}

/// `input 1x3xHxW -> Conv 1x1 (3 -> C) -> Conv under test (C -> 2) -> output`.
pub fn model(spec: &ConvSpec) -> pb::ModelProto {
    let [h, w] = spec.hw;
    let c = spec.channels;
    let cin = c / spec.group as usize;
    let mut init = vec![f32_tensor("w0", &[c, 3, 1, 1], 1), f32_tensor("b0", &[c], 2)];
    let wt = f32_tensor("w1", &[2, cin, spec.kernel[0], spec.kernel[1]], 3);
    let mut inputs = vec![value_info("input", &[1, 3, h, w])];
    if spec.weight_is_graph_input {
        inputs.push(value_info("w1", &[2, cin, spec.kernel[0], spec.kernel[1]]));
    }
    init.push(wt);
    let mut conv_inputs = vec!["x0".to_string(), "w1".to_string()];
    if spec.bias {
        init.push(f32_tensor("b1", &[2], 4));
        conv_inputs.push("b1".into());
    }
    let mut attribute = vec![
        attr_ints("kernel_shape", &[spec.kernel[0] as i64, spec.kernel[1] as i64]),
        attr_ints("dilations", &spec.dilations),
        attr_ints("pads", &spec.pads),
        attr_ints("strides", &spec.strides),
        attr_int("group", spec.group),
    ];
    if let Some(p) = spec.auto_pad {
        attribute.push(attr_str("auto_pad", p));
    }
    let nodes = vec![
        pb::NodeProto {
            name: "pre".into(),
            op_type: "Conv".into(),
            input: vec!["input".into(), "w0".into(), "b0".into()],
            output: vec!["x0".into()],
            attribute: vec![attr_ints("kernel_shape", &[1, 1])],
            ..Default::default()
        },
        pb::NodeProto {
            name: "dilated".into(),
            op_type: "Conv".into(),
            input: conv_inputs,
            output: vec!["output".into()],
            attribute,
            ..Default::default()
        },
    ];
    graph_model(spec.opset, nodes, init, inputs, [h, w])
}

/// A model importing the default domain at `opset`, of one graph of `node`s and `initializer`s
/// from `input`s to one `output` of `1 x 2 x hw`.
pub fn graph_model(
    opset: i64,
    node: Vec<pb::NodeProto>,
    initializer: Vec<pb::TensorProto>,
    input: Vec<pb::ValueInfoProto>,
    hw: [usize; 2],
) -> pb::ModelProto {
    pb::ModelProto {
        ir_version: 8,
        opset_import: vec![pb::OperatorSetIdProto { domain: String::new(), version: opset }],
        graph: Some(pb::GraphProto {
            name: "g".into(),
            node,
            initializer,
            input,
            output: vec![value_info("output", &[1, 2, hw[0], hw[1]])],
            ..Default::default()
        }),
        ..Default::default()
    }
}
