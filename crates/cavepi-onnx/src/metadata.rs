//! What a model file says about itself, and how the effective input size and normalisation
//! are chosen from it.
//!
//! cavepi reads these `metadata_props` keys of an ONNX model (our exports write them; any
//! exporter can: `onnx.helper.set_model_props(model, {...})` in Python):
//!
//! | key                    | values                          | meaning                                   |
//! |------------------------|---------------------------------|-------------------------------------------|
//! | `cavepi.input_size`    | `WxH`, e.g. `256x256`           | network input width x height, pixels      |
//! | `cavepi.normalize`     | `paper` or `imagenet`           | `(2/255) x - 1`, or ImageNet mean/std     |
//! | `cavepi.channel_order` | `bgr` or `rgb`                  | colour order of the input planes          |
//!
//! Resolution, per setting, first match wins ([`resolve`]): a value given by the user
//! (command-line flag or config) > the model's metadata > the input size fixed in the
//! graph > the paper's defaults (256 x 256, `paper`, BGR: facts section 4). A flag that
//! contradicts a size fixed in the graph is an error, as is a metadata value that cannot be
//! parsed (a typo in a model should not silently fall back to a default).

use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path, PathBuf};

use tract_onnx::pb;

use crate::error::{Error, Result};
use crate::image::{ChannelOrder, Normalisation};
use crate::rewrite::read_model_proto;
use crate::segmenter::SegmenterConfig;

/// Metadata key of the input size (`WxH`).
pub const KEY_INPUT_SIZE: &str = "cavepi.input_size";
/// Metadata key of the normalisation (`paper` | `imagenet`).
pub const KEY_NORMALIZE: &str = "cavepi.normalize";
/// Metadata key of the channel order (`bgr` | `rgb`).
pub const KEY_CHANNEL_ORDER: &str = "cavepi.channel_order";

/// The paper's network input size, `[H, W]` (facts section 4).
pub const PAPER_INPUT_HW: [usize; 2] = [256, 256];

/// What a model file declares: its metadata and the input size fixed in its graph.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ModelInfo {
    /// The file.
    pub path: PathBuf,
    /// `metadata_props`, key -> value.
    pub metadata: BTreeMap<String, String>,
    /// The first graph input's `[H, W]` where both are fixed integers.
    pub graph_input_hw: Option<[usize; 2]>,
    /// `producer_name producer_version`, for logs.
    pub producer: String,
}

impl ModelInfo {
    /// Read `path` (decodes the protobuf; the weights are not interpreted).
    pub fn read(path: &Path) -> Result<Self> {
        let proto = read_model_proto(path)?;
        Ok(Self::from_proto(&proto, path))
    }

    /// From an already decoded model.
    pub fn from_proto(proto: &pb::ModelProto, path: &Path) -> Self {
        let metadata = proto.metadata_props.iter().map(|p| (p.key.clone(), p.value.clone())).collect();
        let graph_input_hw = proto.graph.as_ref().and_then(first_input_hw);
        let producer = format!("{} {}", proto.producer_name, proto.producer_version).trim().to_string();
        Self { path: path.to_path_buf(), metadata, graph_input_hw, producer }
    }
}

/// The `[H, W]` of the first graph input that is not an initializer, when fixed.
fn first_input_hw(g: &pb::GraphProto) -> Option<[usize; 2]> {
    let inits: std::collections::HashSet<&str> = g.initializer.iter().map(|t| t.name.as_str()).collect();
    let input = g.input.iter().find(|i| !inits.contains(i.name.as_str()))?;
    let Some(pb::type_proto::Value::TensorType(tt)) = input.r#type.as_ref()?.value.as_ref() else {
        return None;
    };
    let dims = &tt.shape.as_ref()?.dim;
    if dims.len() != 4 {
        return None;
    }
    let fixed = |d: &pb::tensor_shape_proto::Dimension| match d.value {
        Some(pb::tensor_shape_proto::dimension::Value::DimValue(v)) if v > 0 => Some(v as usize),
        _ => None,
    };
    Some([fixed(&dims[2])?, fixed(&dims[3])?])
}

/// Settings the user asked for explicitly (flags or config); `None` = not given.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Requested {
    /// `[H, W]`.
    pub input_hw: Option<[usize; 2]>,
    /// Normalisation.
    pub normalisation: Option<Normalisation>,
    /// Channel order.
    pub channel_order: Option<ChannelOrder>,
}

/// Where an effective setting came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Source {
    /// The user (a flag or the config).
    Requested,
    /// The model's `metadata_props`.
    Metadata,
    /// The input shape fixed in the graph.
    Graph,
    /// The paper's default.
    PaperDefault,
}

impl fmt::Display for Source {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Source::Requested => "requested",
            Source::Metadata => "model metadata",
            Source::Graph => "model graph",
            Source::PaperDefault => "paper default",
        })
    }
}

/// The effective input settings and where each came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Resolved {
    /// `[H, W]`.
    pub input_hw: [usize; 2],
    /// Where the size came from.
    pub input_hw_source: Source,
    /// Normalisation.
    pub normalisation: Normalisation,
    /// Where it came from.
    pub normalisation_source: Source,
    /// Channel order.
    pub channel_order: ChannelOrder,
    /// Where it came from.
    pub channel_order_source: Source,
}

impl Resolved {
    /// Apply to a segmenter configuration (threads and rewrites are left as they are).
    pub fn apply(&self, cfg: &mut SegmenterConfig) {
        cfg.input_hw = Some(self.input_hw);
        cfg.normalisation = self.normalisation;
        cfg.channel_order = self.channel_order;
    }

    /// One line for logs.
    pub fn describe(&self) -> String {
        format!(
            "input {}x{} ({}), normalise {} ({}), {} ({})",
            self.input_hw[1],
            self.input_hw[0],
            self.input_hw_source,
            normalisation_name(self.normalisation),
            self.normalisation_source,
            channel_order_name(self.channel_order),
            self.channel_order_source
        )
    }
}

/// `paper` / `imagenet`.
pub fn normalisation_name(n: Normalisation) -> &'static str {
    match n {
        Normalisation::Paper => "paper",
        Normalisation::ImageNet => "imagenet",
    }
}

/// `bgr` / `rgb`.
pub fn channel_order_name(c: ChannelOrder) -> &'static str {
    match c {
        ChannelOrder::Bgr => "bgr",
        ChannelOrder::Rgb => "rgb",
    }
}

/// Parse `paper` | `imagenet` (case-insensitive).
pub fn parse_normalisation(s: &str) -> Option<Normalisation> {
    match s.trim().to_ascii_lowercase().as_str() {
        "paper" => Some(Normalisation::Paper),
        "imagenet" => Some(Normalisation::ImageNet),
        _ => None,
    }
}

/// Parse `bgr` | `rgb` (case-insensitive).
pub fn parse_channel_order(s: &str) -> Option<ChannelOrder> {
    match s.trim().to_ascii_lowercase().as_str() {
        "bgr" => Some(ChannelOrder::Bgr),
        "rgb" => Some(ChannelOrder::Rgb),
        _ => None,
    }
}

/// Parse `WxH` (e.g. `256x256`) into `[H, W]`; both in 1..=4096.
pub fn parse_size_wh(s: &str) -> Option<[usize; 2]> {
    let (w, h) = s.trim().split_once(['x', 'X'])?;
    let (w, h): (usize, usize) = (w.trim().parse().ok()?, h.trim().parse().ok()?);
    ((1..=4096).contains(&w) && (1..=4096).contains(&h)).then_some([h, w])
}

/// Choose the effective settings for `info` given what was `requested` (see the module docs).
pub fn resolve(info: &ModelInfo, requested: &Requested) -> Result<Resolved> {
    let bad = |key: &str, value: &str, want: &str| {
        Error::contract(&info.path, format!("metadata `{key}` = {value:?} is not {want}"))
    };
    let meta_hw = match info.metadata.get(KEY_INPUT_SIZE) {
        Some(v) => Some(parse_size_wh(v).ok_or_else(|| bad(KEY_INPUT_SIZE, v, "WxH (e.g. 256x256)"))?),
        None => None,
    };
    let meta_norm = match info.metadata.get(KEY_NORMALIZE) {
        Some(v) => Some(parse_normalisation(v).ok_or_else(|| bad(KEY_NORMALIZE, v, "paper or imagenet"))?),
        None => None,
    };
    let meta_order = match info.metadata.get(KEY_CHANNEL_ORDER) {
        Some(v) => Some(parse_channel_order(v).ok_or_else(|| bad(KEY_CHANNEL_ORDER, v, "bgr or rgb"))?),
        None => None,
    };
    let (input_hw, input_hw_source) = match (requested.input_hw, meta_hw, info.graph_input_hw) {
        (Some(r), _, _) => (r, Source::Requested),
        (None, Some(m), _) => (m, Source::Metadata),
        (None, None, Some(g)) => (g, Source::Graph),
        (None, None, None) => (PAPER_INPUT_HW, Source::PaperDefault),
    };
    if let Some(g) = info.graph_input_hw {
        if g != input_hw {
            return Err(Error::contract(
                &info.path,
                format!(
                    "the graph's input is {}x{} (WxH) but the {} says {}x{}",
                    g[1], g[0], input_hw_source, input_hw[1], input_hw[0]
                ),
            ));
        }
    }
    let (normalisation, normalisation_source) = match (requested.normalisation, meta_norm) {
        (Some(r), _) => (r, Source::Requested),
        (None, Some(m)) => (m, Source::Metadata),
        (None, None) => (Normalisation::Paper, Source::PaperDefault),
    };
    let (channel_order, channel_order_source) = match (requested.channel_order, meta_order) {
        (Some(r), _) => (r, Source::Requested),
        (None, Some(m)) => (m, Source::Metadata),
        (None, None) => (ChannelOrder::Bgr, Source::PaperDefault),
    };
    Ok(Resolved { input_hw, input_hw_source, normalisation, normalisation_source, channel_order, channel_order_source })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn info(meta: &[(&str, &str)], graph: Option<[usize; 2]>) -> ModelInfo {
        ModelInfo {
            path: "m.onnx".into(),
            metadata: meta.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect(),
            graph_input_hw: graph,
            producer: String::new(),
        }
    }

    #[test]
    fn paper_defaults_when_nothing_is_said() {
        let r = resolve(&info(&[], None), &Requested::default()).unwrap();
        assert_eq!(r.input_hw, [256, 256]);
        assert_eq!(r.input_hw_source, Source::PaperDefault);
        assert_eq!((r.normalisation, r.channel_order), (Normalisation::Paper, ChannelOrder::Bgr));
    }

    #[test]
    fn graph_then_metadata_then_request() {
        let r = resolve(&info(&[], Some([240, 320])), &Requested::default()).unwrap();
        assert_eq!((r.input_hw, r.input_hw_source), ([240, 320], Source::Graph));
        let m = info(&[(KEY_INPUT_SIZE, "320x240"), (KEY_NORMALIZE, "imagenet"), (KEY_CHANNEL_ORDER, "RGB")], None);
        let r = resolve(&m, &Requested::default()).unwrap();
        assert_eq!((r.input_hw, r.input_hw_source), ([240, 320], Source::Metadata));
        assert_eq!((r.normalisation, r.channel_order), (Normalisation::ImageNet, ChannelOrder::Rgb));
        let req =
            Requested { normalisation: Some(Normalisation::Paper), input_hw: Some([128, 128]), ..Default::default() };
        let r = resolve(&m, &req).unwrap();
        assert_eq!((r.input_hw, r.input_hw_source), ([128, 128], Source::Requested));
        assert_eq!((r.normalisation, r.normalisation_source), (Normalisation::Paper, Source::Requested));
        assert_eq!(r.channel_order_source, Source::Metadata);
    }

    #[test]
    fn contradictions_and_typos_are_errors() {
        let e = resolve(&info(&[], Some([256, 256])), &Requested { input_hw: Some([128, 128]), ..Default::default() });
        assert!(e.unwrap_err().to_string().contains("graph's input is 256x256"));
        let e = resolve(&info(&[(KEY_NORMALIZE, "imagnet")], None), &Requested::default()).unwrap_err();
        assert!(e.to_string().contains("cavepi.normalize"), "{e}");
        assert!(resolve(&info(&[(KEY_INPUT_SIZE, "256")], None), &Requested::default()).is_err());
        assert_eq!(parse_size_wh("640x480"), Some([480, 640]));
        assert_eq!(parse_size_wh("0x480"), None);
    }
}
