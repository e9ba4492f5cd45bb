//! ONNX export of a trained [`Lite`] for cavepi's runtime (docs/perception.md, "The model
//! contract"): one input `input` `[1, 3, H, W]`, one output `logits` `[1, 2, H, W]`, opset 17,
//! batch norms folded into the convolutions (the network in `model.eval()` form), and the
//! metadata keys `cavepi.input_size`, `cavepi.normalize`, `cavepi.channel_order`,
//! `cavepi.classes` (`background,caveline`), `cavepi.arch`, plus any extra pairs given.
//!
//! Operators: `Conv` (with strides, pads, dilations), `Relu`, `Add`, `Resize` (nearest,
//! `asymmetric` coordinates, `floor`: exactly the pixel repetition of training) and the
//! pixel shuffle as `Reshape`, `Transpose`, `Reshape`.
//! The graph is the one [`crate::model`] runs, emitted by the same dataflow function.
//!
//! `deeplabv3-mnv3l` ([`crate::deeplab`]) is exported the same way (`cavepi.arch` =
//! `deeplabv3-mnv3l`), with `Conv` (also grouped, `group` = channels for the depthwise ones),
//! `Relu`, `HardSwish`, `HardSigmoid` (alpha 1/6, beta 0.5), `GlobalAveragePool`, `Mul`, `Add`,
//! `Concat` and `Resize` (linear, `half_pixel`: PyTorch's bilinear with align_corners=False; the
//! ASPP pooling branch back to the feature map and the logits to the input size);
//! dropout is absent (eval mode).
//!
//! A decision bias `delta` ([`export_onnx_biased`], from [`crate::calibrate`]) is added to the
//! bias of the last convolution's caveline outputs, so the exported logits satisfy
//! `l1 - l0 = (l1 - l0 of the network) + delta` everywhere: for `lite` the head's channels 4 to 7
//! (the pixel shuffle takes class `c` from channels `4c .. 4c + 3`), for `deeplabv3-mnv3l`
//! `classifier.4`'s channel 1, before the bilinear upsampling (whose weights sum to 1, so a
//! constant passes through it unchanged). The value is recorded as [`KEY_DECISION_BIAS`].

use cavepi_onnx::models::value_info;
use prost::Message as _;
use tract_onnx::pb;

use crate::data::InputConvention;
use crate::deeplab::{deeplab_graph, Act, DeepLab, DlBuilder, DlConv};
use crate::error::Result;
use crate::model::{lite_graph, ConvSpec, GraphBuilder, Lite};
use crate::net::NetRef;

/// Metadata key of the class names (comma-separated, by class index).
pub const KEY_CLASSES: &str = "cavepi.classes";
/// Metadata key of the architecture name.
pub const KEY_ARCH: &str = "cavepi.arch";
/// Metadata key of the decision bias baked into the caveline logit (informational: the
/// runtime needs nothing but the logits).
pub const KEY_DECISION_BIAS: &str = "cavepi.decision_bias";

/// Add `delta` to the caveline outputs of the last layer's bias `b` (`cout` = 2 classes x `per`
/// sub-pixel channels, class-major).
fn bias_line_class(b: &mut [f32], delta: f32) {
    let per = b.len() / 2;
    b[per..].iter_mut().for_each(|v| *v += delta);
}

struct OnnxBuilder<'a> {
    net: &'a Lite,
    delta: f32,
    nodes: Vec<pb::NodeProto>,
    inits: Vec<pb::TensorProto>,
    n: usize,
}

fn tensor(name: &str, dims: Vec<i64>, v: &[f32]) -> pb::TensorProto {
    pb::TensorProto {
        name: name.into(),
        dims,
        data_type: 1,
        raw_data: v.iter().flat_map(|x| x.to_le_bytes()).collect(),
        ..Default::default()
    }
}

fn int64s(name: &str, v: &[i64]) -> pb::TensorProto {
    pb::TensorProto {
        name: name.into(),
        dims: vec![v.len() as i64],
        data_type: 7,
        int64_data: v.to_vec(),
        ..Default::default()
    }
}

fn ints(name: &str, v: &[i64]) -> pb::AttributeProto {
    pb::AttributeProto { name: name.into(), r#type: 7, ints: v.to_vec(), ..Default::default() }
}

fn string(name: &str, v: &str) -> pb::AttributeProto {
    pb::AttributeProto { name: name.into(), r#type: 3, s: v.as_bytes().to_vec(), ..Default::default() }
}

/// A square `Conv`'s kernel, stride, dilation and symmetric padding attributes.
fn conv_attrs(k: usize, stride: usize, dilation: usize, pad: usize) -> Vec<pb::AttributeProto> {
    let [k, st, d, p] = [k, stride, dilation, pad].map(|v| v as i64);
    vec![
        ints("kernel_shape", &[k, k]),
        ints("strides", &[st, st]),
        ints("dilations", &[d, d]),
        ints("pads", &[p, p, p, p]),
    ]
}

/// Append node `op` to `nodes`, numbered by the counter `n`, with one output named after it.
fn push_node(
    nodes: &mut Vec<pb::NodeProto>,
    n: &mut usize,
    op: &str,
    inputs: Vec<String>,
    attribute: Vec<pb::AttributeProto>,
) -> String {
    *n += 1;
    let out = format!("{}_{}", op.to_ascii_lowercase(), n);
    nodes.push(pb::NodeProto {
        name: out.clone(),
        op_type: op.into(),
        input: inputs,
        output: vec![out.clone()],
        attribute,
        ..Default::default()
    });
    out
}

impl OnnxBuilder<'_> {
    fn node(&mut self, op: &str, inputs: Vec<String>, attribute: Vec<pb::AttributeProto>) -> String {
        push_node(&mut self.nodes, &mut self.n, op, inputs, attribute)
    }
}

impl GraphBuilder for OnnxBuilder<'_> {
    type T = String;

    fn conv(&mut self, s: &ConvSpec, x: &String) -> Result<String> {
        let (w, mut b) = self.net.folded(s)?;
        if s.name == crate::model::HEAD {
            bias_line_class(&mut b, self.delta);
        }
        let (wn, bn) = (format!("{}.weight", s.name), format!("{}.bias", s.name));
        self.inits.push(tensor(&wn, vec![s.cout as i64, s.cin as i64, s.k as i64, s.k as i64], &w));
        self.inits.push(tensor(&bn, vec![s.cout as i64], &b));
        let attrs = conv_attrs(s.k, s.stride, s.dilation, s.padding());
        let y = self.node("Conv", vec![x.clone(), wn, bn], attrs);
        Ok(if s.bn_relu { self.node("Relu", vec![y], vec![]) } else { y })
    }

    fn add(&mut self, a: &String, b: &String) -> Result<String> {
        Ok(self.node("Add", vec![a.clone(), b.clone()], vec![]))
    }

    fn up2(&mut self, x: &String) -> Result<String> {
        if !self.inits.iter().any(|t| t.name == "up2_scales") {
            self.inits.push(tensor("up2_scales", vec![4], &[1.0, 1.0, 2.0, 2.0]));
        }
        let attrs = vec![
            string("mode", "nearest"),
            string("coordinate_transformation_mode", "asymmetric"),
            string("nearest_mode", "floor"),
        ];
        Ok(self.node("Resize", vec![x.clone(), String::new(), "up2_scales".into()], attrs))
    }

    fn pixel_shuffle2(&mut self, x: &String, hw: [usize; 2]) -> Result<String> {
        // Reshape [1, C, 2, 2, h, w] -> Transpose (0, 1, 4, 2, 5, 3) -> Reshape [1, C, 2h, 2w]
        let (h, w) = (hw[0] as i64, hw[1] as i64);
        let a = format!("shuffle_shape_a_{}", self.n);
        let b = format!("shuffle_shape_b_{}", self.n);
        self.inits.push(int64s(&a, &[1, 2, 2, 2, h, w]));
        self.inits.push(int64s(&b, &[1, 2, 2 * h, 2 * w]));
        let r = self.node("Reshape", vec![x.clone(), a], vec![]);
        let t = self.node("Transpose", vec![r], vec![ints("perm", &[0, 1, 4, 2, 5, 3])]);
        Ok(self.node("Reshape", vec![t, b], vec![]))
    }
}

struct DlOnnxBuilder<'a> {
    net: &'a DeepLab,
    delta: f32,
    nodes: Vec<pb::NodeProto>,
    inits: Vec<pb::TensorProto>,
    n: usize,
}

impl DlOnnxBuilder<'_> {
    fn node(&mut self, op: &str, inputs: Vec<String>, attribute: Vec<pb::AttributeProto>) -> String {
        push_node(&mut self.nodes, &mut self.n, op, inputs, attribute)
    }
}

fn float(name: &str, v: f32) -> pb::AttributeProto {
    pb::AttributeProto { name: name.into(), r#type: 1, f: v, ..Default::default() }
}

fn int(name: &str, v: i64) -> pb::AttributeProto {
    pb::AttributeProto { name: name.into(), r#type: 2, i: v, ..Default::default() }
}

impl DlBuilder for DlOnnxBuilder<'_> {
    type T = String;

    fn conv(&mut self, c: &DlConv, x: &String) -> Result<String> {
        let (w, mut b) = self.net.folded(c)?;
        if c.conv == self.net.layout.cls.conv {
            bias_line_class(&mut b, self.delta);
        }
        let (wn, bn) = (format!("{}.weight", c.conv), format!("{}.bias", c.conv));
        self.inits.push(tensor(&wn, c.weight_shape().iter().map(|&d| d as i64).collect(), &w));
        self.inits.push(tensor(&bn, vec![c.cout as i64], &b));
        let mut attrs = conv_attrs(c.k, c.stride, c.dilation, c.padding());
        attrs.push(int("group", c.groups as i64));
        let y = self.node("Conv", vec![x.clone(), wn, bn], attrs);
        Ok(match c.act {
            Act::None => y,
            Act::Relu => self.node("Relu", vec![y], vec![]),
            Act::Hardswish => self.node("HardSwish", vec![y], vec![]),
            Act::Hardsigmoid => self.node("HardSigmoid", vec![y], vec![float("alpha", 1.0 / 6.0), float("beta", 0.5)]),
        })
    }

    fn add(&mut self, a: &String, b: &String) -> Result<String> {
        Ok(self.node("Add", vec![a.clone(), b.clone()], vec![]))
    }

    fn scale(&mut self, x: &String, s: &String) -> Result<String> {
        Ok(self.node("Mul", vec![s.clone(), x.clone()], vec![]))
    }

    fn global_avg_pool(&mut self, x: &String) -> Result<String> {
        Ok(self.node("GlobalAveragePool", vec![x.clone()], vec![]))
    }

    fn broadcast_hw(&mut self, x: &String, c: usize, hw: [usize; 2]) -> Result<String> {
        // as torchvision exports it: a linear Resize of the 1 x 1 map (tract 0.23.10 fails to
        // optimise an `Expand` feeding the concatenation)
        self.resize_bilinear(x, c, [1, 1], hw)
    }

    fn concat(&mut self, xs: &[String]) -> Result<String> {
        Ok(self.node("Concat", xs.to_vec(), vec![int("axis", 1)]))
    }

    fn dropout(&mut self, x: &String) -> Result<String> {
        Ok(x.clone())
    }

    fn resize_bilinear(&mut self, x: &String, c: usize, _from: [usize; 2], to: [usize; 2]) -> Result<String> {
        let sizes = format!("resize_sizes_{}", self.n);
        self.inits.push(int64s(&sizes, &[1, c as i64, to[0] as i64, to[1] as i64]));
        let attrs = vec![string("mode", "linear"), string("coordinate_transformation_mode", "half_pixel")];
        Ok(self.node("Resize", vec![x.clone(), String::new(), String::new(), sizes], attrs))
    }
}

/// The ONNX bytes of `net` (a [`Lite`], a [`DeepLab`] or a [`crate::Net`]) for inputs of `hw`
/// (`[H, W]`) with the convention `conv`; `extra` metadata pairs are appended (e.g. training
/// provenance).
pub fn export_onnx<'a>(
    net: impl Into<NetRef<'a>>,
    hw: [usize; 2],
    conv: &InputConvention,
    extra: &[(String, String)],
) -> Result<Vec<u8>> {
    export_onnx_biased(net, hw, conv, extra, None)
}

/// [`export_onnx`] with a decision bias: `Some(delta)` adds `delta` to the caveline logit (the
/// last layer's caveline bias, see the module documentation) and records it as
/// [`KEY_DECISION_BIAS`]; `None` is [`export_onnx`].
pub fn export_onnx_biased<'a>(
    net: impl Into<NetRef<'a>>,
    hw: [usize; 2],
    conv: &InputConvention,
    extra: &[(String, String)],
    decision_bias: Option<f64>,
) -> Result<Vec<u8>> {
    if let Some(d) = decision_bias.filter(|d| !d.is_finite()) {
        return Err(crate::error::Error::Config(format!("decision bias {d}: must be finite")));
    }
    let delta = decision_bias.unwrap_or(0.0) as f32;
    let input = "input".to_string();
    let (mut nodes, initializer, out, arch, graph_name) = match net.into() {
        NetRef::Lite(net) => {
            let mut b = OnnxBuilder { net, delta, nodes: Vec::new(), inits: Vec::new(), n: 0 };
            let out = lite_graph(&mut b, &input, hw)?;
            (b.nodes, b.inits, out, crate::net::LITE, "cavepi_lite")
        }
        NetRef::DeepLab(net) => {
            let [h, w] = hw;
            let m = crate::deeplab::SIZE_MULTIPLE;
            if h == 0 || w == 0 || !h.is_multiple_of(m) || !w.is_multiple_of(m) {
                return Err(crate::error::Error::Config(format!(
                    "{}: export size {w}x{h}, each side must be a multiple of {m}",
                    crate::deeplab::ARCH
                )));
            }
            let mut b = DlOnnxBuilder { net, delta, nodes: Vec::new(), inits: Vec::new(), n: 0 };
            let out = deeplab_graph(&mut b, &net.layout, &input, hw)?;
            (b.nodes, b.inits, out, crate::deeplab::ARCH, "cavepi_deeplabv3_mnv3l")
        }
    };
    // the graph's output is `logits`, as the contract's examples name it
    for o in nodes.iter_mut().flat_map(|n| n.output.iter_mut()).filter(|o| **o == out) {
        *o = "logits".into();
    }
    let (h, w) = (hw[0] as i64, hw[1] as i64);
    let meta = |k: &str, v: String| pb::StringStringEntryProto { key: k.into(), value: v };
    let mut metadata_props = vec![
        meta("cavepi.input_size", format!("{w}x{h}")),
        meta("cavepi.normalize", conv.normalize.name().into()),
        meta("cavepi.channel_order", conv.channel_order.name().into()),
        meta(KEY_CLASSES, "background,caveline".into()),
        meta(KEY_ARCH, arch.into()),
    ];
    if let Some(d) = decision_bias {
        metadata_props.push(meta(KEY_DECISION_BIAS, format!("{d}")));
    }
    metadata_props.extend(extra.iter().map(|(k, v)| meta(k, v.clone())));
    let model = pb::ModelProto {
        ir_version: 8,
        producer_name: "cavepi-train".into(),
        producer_version: env!("CARGO_PKG_VERSION").into(),
        opset_import: vec![pb::OperatorSetIdProto { domain: String::new(), version: 17 }],
        metadata_props,
        graph: Some(pb::GraphProto {
            name: graph_name.into(),
            node: nodes,
            initializer,
            input: vec![value_info("input", &[1, 3, h, w])],
            output: vec![value_info("logits", &[1, 2, h, w])],
            ..Default::default()
        }),
        ..Default::default()
    };
    Ok(model.encode_to_vec())
}
