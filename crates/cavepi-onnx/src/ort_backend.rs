//! [`OrtSegmenter`]: the same two-class segmentation contract as [`crate::OnnxSegmenter`], run
//! by [onnxruntime](https://onnxruntime.ai) through the [`ort`] crate.
//!
//! The onnxruntime shared library is loaded at run time (`ort`'s `load-dynamic`): nothing is
//! downloaded or linked at build time. It is found, in order ([`find_onnxruntime`]):
//! 1. [`OrtOptions::dylib_path`], where given;
//! 2. `$ORT_DYLIB_PATH` (a file that must exist: a wrong value is an error, not a fallback);
//! 3. the `capi/` folder of the `onnxruntime` Python package of the interpreter `$CAVEPI_PYTHON`
//!    names, then of `python3` (`pip install onnxruntime` provides `libonnxruntime.so.*`).
//!
//! Otherwise loading fails with [`Error::OnnxRuntimeLibrary`], saying where it looked and how to
//! install it. The library and onnxruntime's environment are process-wide: the first successful
//! load fixes them, later loads reuse them (a later `$ORT_DYLIB_PATH` is not looked at again, an
//! explicit [`OrtOptions::dylib_path`] naming another file is an error). A failed load fixes
//! nothing, so a later one may still succeed.
//!
//! Scope and limitations:
//! - Batch 1, float32, NCHW, one input and one output, the input's H x W fixed in the model or
//!   given in [`SegmenterConfig::input_hw`] (symbolic dimensions are then fixed for onnxruntime's
//!   optimiser); the output shape is checked at load by one run on zeros, and on every run.
//! - Graph optimisation level "all"; intra-op threads = [`SegmenterConfig::threads`] (`None`:
//!   the available parallelism; onnxruntime's pool includes the calling thread), inter-op 1
//!   (sequential execution). onnxruntime's workers spin briefly after each run (its default).
//! - [`SegmenterConfig::rewrite_saturated_dilations`] is tract-specific and ignored here.
//! - One inference at a time per segmenter (`ort` needs `&mut` to run; the session sits behind
//!   a mutex); load one segmenter per thread for concurrent inference.
//! - Execution providers ([`Provider`]): CUDA and TensorRT are used only where the loaded
//!   library was built with them (the pip `onnxruntime` package is CPU-only; `onnxruntime-gpu`
//!   has CUDA); [`OrtSegmenter::provider`] says which one the session got.

use std::fmt;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::{Arc, Mutex, PoisonError};

use ort::environment::Environment;
use ort::ep::{self, ExecutionProvider as _};
use ort::session::builder::GraphOptimizationLevel;
use ort::session::Session;
use ort::value::{TensorElementType, TensorRef, ValueType};
use prost::Message as _;
use tract_onnx::pb;

use crate::backend::{Backend, Segmenter};
use crate::error::{Error, Result};
use crate::segmenter::SegmenterConfig;

/// An onnxruntime execution provider.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Provider {
    /// The default CPU provider (always available).
    Cpu,
    /// NVIDIA CUDA (needs a CUDA build of onnxruntime, e.g. `onnxruntime-gpu`, and the CUDA libraries).
    Cuda,
    /// NVIDIA TensorRT (registered ahead of CUDA, which takes what TensorRT does not).
    TensorRt,
}

impl Provider {
    /// A short name: `"CPU"`, `"CUDA"`, `"TensorRT"`.
    pub fn name(self) -> &'static str {
        match self {
            Provider::Cpu => "CPU",
            Provider::Cuda => "CUDA",
            Provider::TensorRt => "TensorRT",
        }
    }
}

impl fmt::Display for Provider {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.pad(self.name())
    }
}

/// onnxruntime-only options of [`OrtSegmenter::load_with`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct OrtOptions {
    /// Execution providers to try, in order; the first one that the library has and that
    /// accepts the model is used. Default: CUDA, then CPU. An empty list means CPU.
    pub providers: Vec<Provider>,
    /// The onnxruntime shared library to load, ahead of the search [`find_onnxruntime`] makes;
    /// default `None` (search).
    pub dylib_path: Option<PathBuf>,
}

impl Default for OrtOptions {
    fn default() -> Self {
        Self { providers: vec![Provider::Cuda, Provider::Cpu], dylib_path: None }
    }
}

/// The process-wide onnxruntime: the library loaded and the one environment `ort` allows.
struct Runtime {
    env: Environment,
    dylib: PathBuf,
    version: String,
}

static RUNTIME: Mutex<Option<Arc<Runtime>>> = Mutex::new(None);

#[cfg(target_os = "windows")]
const LIB_NAME: &str = "onnxruntime.dll";
#[cfg(target_os = "macos")]
const LIB_NAME: &str = "libonnxruntime.dylib";
#[cfg(not(any(target_os = "windows", target_os = "macos")))]
const LIB_NAME: &str = "libonnxruntime.so";

/// Is `name` the onnxruntime library, maybe versioned (`libonnxruntime.so.1.32.0`,
/// `libonnxruntime.1.32.0.dylib`), and not one of its provider libraries?
fn is_onnxruntime_lib(name: &str) -> bool {
    let prefix = format!("{}onnxruntime.", std::env::consts::DLL_PREFIX);
    name.starts_with(&prefix) && name.contains(std::env::consts::DLL_SUFFIX)
}

/// The onnxruntime library in `dir`, preferring the unversioned name.
fn lib_in(dir: &Path) -> Option<PathBuf> {
    let mut names: Vec<String> = std::fs::read_dir(dir)
        .ok()?
        .filter_map(|e| e.ok()?.file_name().into_string().ok())
        .filter(|n| is_onnxruntime_lib(n))
        .collect();
    names.sort_by(|a, b| (a.len(), a).cmp(&(b.len(), b)));
    names.first().map(|n| dir.join(n))
}

/// The folder of the `onnxruntime` Python package of `python`, or why not.
fn python_package_dir(python: &Path) -> std::result::Result<PathBuf, String> {
    let code = "import onnxruntime, os; print(os.path.dirname(onnxruntime.__file__))";
    match Command::new(python).args(["-c", code]).output() {
        Err(e) => Err(format!("cannot run {}: {e}", python.display())),
        Ok(o) if !o.status.success() => {
            let err = String::from_utf8_lossy(&o.stderr);
            Err(format!("{} cannot import onnxruntime ({})", python.display(), err.trim().lines().last().unwrap_or("")))
        }
        Ok(o) => Ok(PathBuf::from(String::from_utf8_lossy(&o.stdout).trim())),
    }
}

fn install_hint() -> String {
    format!(
        "install it with `pip install onnxruntime` (the tests pin onnxruntime==1.32.0 in tests/peers/requirements.txt) \
         into the Python that CAVEPI_PYTHON names (or python3), or set ORT_DYLIB_PATH to the {LIB_NAME} file"
    )
}

/// Where the onnxruntime shared library is: `$ORT_DYLIB_PATH`, else the `capi/` folder of the
/// `onnxruntime` Python package of `$CAVEPI_PYTHON`, then of `python3`. The error says where it
/// looked and how to install it.
pub fn find_onnxruntime() -> Result<PathBuf> {
    if let Some(p) = std::env::var_os("ORT_DYLIB_PATH").filter(|p| !p.is_empty()) {
        let p = PathBuf::from(p);
        if p.is_file() {
            return Ok(p);
        }
        return Err(Error::OnnxRuntimeLibrary {
            what: format!(
                "ORT_DYLIB_PATH={} is not a file; point it at {LIB_NAME} (e.g. in the capi/ folder of the onnxruntime \
                 Python package), or unset it to search the Python package and {}",
                p.display(),
                install_hint()
            ),
        });
    }
    let mut pythons = vec![];
    if let Some(p) = std::env::var_os("CAVEPI_PYTHON").filter(|p| !p.is_empty()) {
        pythons.push(PathBuf::from(p));
    }
    pythons.push(PathBuf::from("python3"));
    let mut tried = vec!["ORT_DYLIB_PATH is unset".to_string()];
    for python in &pythons {
        match python_package_dir(python) {
            Ok(dir) => match lib_in(&dir.join("capi")) {
                Some(lib) => return Ok(lib),
                None => tried.push(format!("no {LIB_NAME}* in {}", dir.join("capi").display())),
            },
            Err(why) => tried.push(why),
        }
    }
    Err(Error::OnnxRuntimeLibrary { what: format!("no {LIB_NAME} found ({}); {}", tried.join("; "), install_hint()) })
}

/// The version in onnxruntime's build string (`git-branch=rel-1.32.0`), else in the file name.
fn version_of(dylib: &Path) -> String {
    let from_info = ort::info().split([',', ' ']).find_map(|t| t.strip_prefix("git-branch=rel-")).map(str::to_string);
    let from_name = || {
        let name = dylib.file_name()?.to_str()?;
        let v: Vec<&str> = name.split('.').filter(|p| !p.is_empty() && p.bytes().all(|b| b.is_ascii_digit())).collect();
        (!v.is_empty()).then(|| v.join("."))
    };
    from_info.or_else(from_name).unwrap_or_else(|| "(version unknown)".into())
}

/// The process-wide runtime, loading the library and creating the environment on first use.
fn runtime(explicit: Option<&Path>) -> Result<Arc<Runtime>> {
    let mut slot = RUNTIME.lock().unwrap_or_else(PoisonError::into_inner);
    let canonical = |p: &Path| p.canonicalize().unwrap_or_else(|_| p.to_path_buf());
    if let Some(rt) = slot.as_ref() {
        if let Some(want) = explicit {
            if canonical(want) != rt.dylib {
                return Err(Error::OnnxRuntimeLibrary {
                    what: format!(
                        "this process already loaded {} (onnxruntime {}); it cannot also load {} (one library per \
                         process)",
                        rt.dylib.display(),
                        rt.version,
                        want.display()
                    ),
                });
            }
        }
        return Ok(rt.clone());
    }
    let dylib = match explicit {
        Some(p) if p.is_file() => p.to_path_buf(),
        Some(p) => {
            return Err(Error::OnnxRuntimeLibrary {
                what: format!("OrtOptions::dylib_path {} is not a file; {}", p.display(), install_hint()),
            })
        }
        None => find_onnxruntime()?,
    };
    let dylib = canonical(&dylib);
    let lib_err = |what: String| Error::OnnxRuntimeLibrary { what: format!("{what}; {}", install_hint()) };
    let builder = ort::init_from(&dylib).map_err(|e| lib_err(format!("cannot load {}: {e}", dylib.display())))?;
    let env = builder
        .with_name("cavepi")
        .with_telemetry(false)
        .build()
        .map_err(|e| lib_err(format!("cannot create the onnxruntime environment from {}: {e}", dylib.display())))?;
    let version = version_of(&dylib);
    let rt = Arc::new(Runtime { env, dylib, version });
    *slot = Some(rt.clone());
    Ok(rt)
}

/// `1x?x8x8` for onnxruntime dims (-1 = unknown).
fn show(dims: &[i64]) -> String {
    let s: Vec<String> = dims.iter().map(|&d| if d < 0 { "?".into() } else { d.to_string() }).collect();
    s.join("x")
}

/// Name overrides for the symbolic batch, H and W of the model's input (batch 1, H and W from
/// `input_hw`), so onnxruntime optimises for the one shape it will see.
fn dimension_overrides(proto: &pb::ModelProto, input_hw: Option<[usize; 2]>) -> Vec<(String, i64)> {
    use pb::tensor_shape_proto::dimension::Value;
    let Some(graph) = proto.graph.as_ref() else { return vec![] };
    let inits: std::collections::HashSet<&str> = graph.initializer.iter().map(|t| t.name.as_str()).collect();
    let mut real = graph.input.iter().filter(|i| !inits.contains(i.name.as_str()));
    let (Some(input), None) = (real.next(), real.next()) else { return vec![] };
    let Some(pb::type_proto::Value::TensorType(t)) = input.r#type.as_ref().and_then(|t| t.value.as_ref()) else {
        return vec![];
    };
    let Some(shape) = t.shape.as_ref().filter(|s| s.dim.len() == 4) else { return vec![] };
    let want = [Some(1), None, input_hw.map(|hw| hw[0] as i64), input_hw.map(|hw| hw[1] as i64)];
    let mut out: Vec<(String, i64)> = vec![];
    let mut conflicting = vec![];
    for (d, want) in shape.dim.iter().zip(want) {
        let (Some(Value::DimParam(name)), Some(v)) = (d.value.as_ref(), want) else { continue };
        if name.is_empty() {
            continue;
        }
        match out.iter().find(|(n, _)| n == name) {
            Some(&(_, old)) if old != v => conflicting.push(name.clone()),
            Some(_) => {}
            None => out.push((name.clone(), v)),
        }
    }
    out.retain(|(n, _)| !conflicting.contains(n));
    out
}

/// Build a session on one provider; the error is onnxruntime's message.
fn build_session(
    rt: &Runtime,
    path: &Path,
    threads: usize,
    provider: Provider,
    overrides: &[(String, i64)],
) -> std::result::Result<Session, String> {
    let s = |e: ort::Error<_>| e.to_string();
    let mut b = Session::builder(&rt.env)
        .map_err(|e| e.to_string())?
        .with_optimization_level(GraphOptimizationLevel::All)
        .map_err(s)?
        .with_intra_threads(threads)
        .map_err(s)?
        .with_inter_threads(1)
        .map_err(s)?
        .with_parallel_execution(false)
        .map_err(s)?;
    for (name, v) in overrides {
        b = b.with_dimension_override(name, *v).map_err(s)?;
    }
    let eps = match provider {
        Provider::Cpu => vec![],
        Provider::Cuda => vec![ep::CUDA::default().build().error_on_failure()],
        Provider::TensorRt => {
            let mut v = vec![ep::TensorRT::default().build().error_on_failure()];
            if ep::CUDA::is_available().unwrap_or(false) {
                v.push(ep::CUDA::default().build());
            }
            v
        }
    };
    if !eps.is_empty() {
        b = b.with_execution_providers(eps).map_err(s)?;
    }
    b.commit_from_file(path).map_err(|e| e.to_string())
}

fn provider_available(p: Provider) -> std::result::Result<bool, String> {
    match p {
        Provider::Cpu => Ok(true),
        Provider::Cuda => ep::CUDA::is_available().map_err(|e| e.to_string()),
        Provider::TensorRt => ep::TensorRT::is_available().map_err(|e| e.to_string()),
    }
}

/// Check the session's single input against the contract; returns its `[H, W]`.
fn input_contract(session: &Session, path: &Path, cfg: &SegmenterConfig) -> Result<[usize; 2]> {
    let inputs = session.inputs();
    if inputs.len() != 1 {
        return Err(Error::contract(path, format!("{} inputs, expected exactly 1", inputs.len())));
    }
    let (ty, dims) = match inputs[0].dtype() {
        ValueType::Tensor { ty, shape, .. } => (*ty, shape.to_vec()),
        other => return Err(Error::contract(path, format!("input is {other}, expected an f32 tensor 1x3xHxW"))),
    };
    if ty != TensorElementType::Float32 {
        return Err(Error::contract(path, format!("input type is {ty}, expected f32")));
    }
    let d: Vec<Option<usize>> = dims.iter().map(|&v| usize::try_from(v).ok()).collect();
    crate::segmenter::check_input_dims(path, &d, cfg)
}

/// Check the session's declared output (unknown dimensions pass; the run on zeros checks them).
fn output_contract(session: &Session, path: &Path, hw: [usize; 2]) -> Result<()> {
    let outputs = session.outputs();
    if outputs.len() != 1 {
        return Err(Error::contract(path, format!("{} outputs, expected exactly 1", outputs.len())));
    }
    let want = [1, 2, hw[0] as i64, hw[1] as i64];
    let ok = match outputs[0].dtype() {
        ValueType::Tensor { ty, shape, .. } => {
            *ty == TensorElementType::Float32
                && (shape.is_empty()
                    || (shape.len() == 4 && shape.iter().zip(want).all(|(&got, want)| got < 0 || got == want)))
        }
        _ => false,
    };
    if ok {
        return Ok(());
    }
    let found = match outputs[0].dtype() {
        ValueType::Tensor { ty, shape, .. } => format!("{ty} {}", show(shape)),
        other => other.to_string(),
    };
    Err(output_mismatch(path, &found, hw))
}

fn output_mismatch(path: &Path, found: &str, hw: [usize; 2]) -> Error {
    Error::contract(
        path,
        format!("output is {found}, expected f32 1x2x{}x{} (two-class logits at the input size)", hw[0], hw[1]),
    )
}

/// A loaded two-class segmentation model on onnxruntime. `Send + Sync`; `infer_logits` and
/// `segment` take `&self` and run one at a time.
pub struct OrtSegmenter {
    path: PathBuf,
    session: Mutex<Session>,
    runtime: Arc<Runtime>,
    hw: [usize; 2],
    config: SegmenterConfig,
    threads: usize,
    provider: Provider,
}

impl fmt::Debug for OrtSegmenter {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("OrtSegmenter")
            .field("path", &self.path)
            .field("dylib", &self.runtime.dylib)
            .field("version", &self.runtime.version)
            .field("hw", &self.hw)
            .field("config", &self.config)
            .field("threads", &self.threads)
            .field("provider", &self.provider)
            .finish()
    }
}

impl OrtSegmenter {
    /// Load the model at `path` with the default configuration and options.
    pub fn load(path: impl AsRef<Path>) -> Result<Self> {
        Self::load_with(path, SegmenterConfig::default(), OrtOptions::default())
    }

    /// Load the model at `path` with `config` and `options`.
    pub fn load_with(path: impl AsRef<Path>, config: SegmenterConfig, options: OrtOptions) -> Result<Self> {
        let path = path.as_ref();
        // Decode once here so that missing, corrupt and truncated files give the same typed
        // errors as the tract backend; onnxruntime then reads the file itself (external data
        // is found relative to it).
        let bytes = std::fs::read(path).map_err(|source| Error::Io { path: path.to_path_buf(), source })?;
        let proto = pb::ModelProto::decode(bytes.as_slice())
            .map_err(|source| Error::Decode { path: path.to_path_buf(), source })?;
        drop(bytes);
        if proto.graph.is_none() {
            return Err(Error::contract(path, "the file decodes but holds no graph"));
        }
        let overrides = dimension_overrides(&proto, config.input_hw);
        drop(proto);

        let runtime = runtime(options.dylib_path.as_deref())?;
        let threads = config
            .threads
            .filter(|&n| n > 0)
            .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
        let providers = if options.providers.is_empty() { vec![Provider::Cpu] } else { options.providers.clone() };
        let mut skipped = vec![];
        let mut chosen = None;
        for &p in &providers {
            match provider_available(p) {
                Ok(true) => {}
                Ok(false) => {
                    skipped.push(format!("{p}: not in this onnxruntime build"));
                    continue;
                }
                Err(e) => {
                    skipped.push(format!("{p}: {e}"));
                    continue;
                }
            }
            match build_session(&runtime, path, threads, p, &overrides) {
                Ok(s) => {
                    chosen = Some((s, p));
                    break;
                }
                // The CPU provider refusing the model is the model's fault: say so plainly.
                Err(e) if p == Provider::Cpu => return Err(Error::ort(path, "load", e)),
                Err(e) => skipped.push(format!("{p}: {e}")),
            }
        }
        let Some((session, provider)) = chosen else {
            return Err(Error::ort(
                path,
                "load",
                format!(
                    "none of the execution providers {:?} could be used ({}; onnxruntime {} from {})",
                    providers,
                    skipped.join("; "),
                    runtime.version,
                    runtime.dylib.display()
                ),
            ));
        };
        let hw = input_contract(&session, path, &config)?;
        output_contract(&session, path, hw)?;
        let seg =
            Self { path: path.to_path_buf(), session: Mutex::new(session), runtime, hw, config, threads, provider };
        // One run on zeros: checks the output shape where the model leaves it symbolic, and
        // warms up onnxruntime's allocations.
        seg.infer_logits(&vec![0.0; 3 * hw[0] * hw[1]])?;
        Ok(seg)
    }

    /// The model file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The execution provider the session runs on.
    pub fn provider(&self) -> Provider {
        self.provider
    }

    /// The onnxruntime shared library this process loaded.
    pub fn dylib_path(&self) -> &Path {
        &self.runtime.dylib
    }

    /// The loaded onnxruntime's version, e.g. `"1.32.0"`.
    pub fn onnxruntime_version(&self) -> &str {
        &self.runtime.version
    }
}

impl Segmenter for OrtSegmenter {
    fn backend(&self) -> Backend {
        Backend::OnnxRuntime
    }

    fn input_hw(&self) -> [usize; 2] {
        self.hw
    }

    fn config(&self) -> &SegmenterConfig {
        &self.config
    }

    fn threads(&self) -> usize {
        self.threads
    }

    fn describe(&self) -> String {
        format!(
            "onnxruntime {} ({}), {}, {} intra-op thread{}",
            self.runtime.version,
            self.runtime.dylib.display(),
            self.provider,
            self.threads,
            if self.threads == 1 { "" } else { "s" }
        )
    }

    fn infer_logits(&self, input: &[f32]) -> Result<Vec<f32>> {
        let [h, w] = self.hw;
        if input.len() != 3 * h * w {
            return Err(Error::InputLength {
                path: self.path.clone(),
                expected: 3 * h * w,
                got: input.len(),
                height: h,
                width: w,
            });
        }
        let x = TensorRef::from_array_view(([1usize, 3, h, w], input))
            .map_err(|e| Error::ort(&self.path, "build the input of", e))?;
        let mut session = self.session.lock().unwrap_or_else(PoisonError::into_inner);
        let outputs = session.run(ort::inputs![x]).map_err(|e| Error::ort(&self.path, "run", e))?;
        let (shape, data) =
            outputs[0].try_extract_tensor::<f32>().map_err(|e| Error::ort(&self.path, "read the output of", e))?;
        if shape[..] != [1, 2, h as i64, w as i64] {
            return Err(output_mismatch(&self.path, &format!("f32 {}", show(shape)), self.hw));
        }
        Ok(data.to_vec())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn library_names() {
        if cfg!(target_os = "linux") {
            assert!(is_onnxruntime_lib("libonnxruntime.so"));
            assert!(is_onnxruntime_lib("libonnxruntime.so.1.32.0"));
            assert!(!is_onnxruntime_lib("libonnxruntime_providers_shared.so"));
            assert!(!is_onnxruntime_lib("libonnxruntime_providers_cuda.so"));
            assert!(!is_onnxruntime_lib("onnxruntime_pybind11_state.cpython-311-x86_64-linux-gnu.so"));
        }
    }

    #[test]
    fn symbolic_input_dims_are_fixed_by_name() {
        use pb::tensor_shape_proto::{dimension, Dimension};
        let dims = |v: &[&str]| {
            v.iter()
                .map(|s| Dimension {
                    value: Some(match s.parse::<i64>() {
                        Ok(n) => dimension::Value::DimValue(n),
                        Err(_) => dimension::Value::DimParam(s.to_string()),
                    }),
                    ..Default::default()
                })
                .collect()
        };
        let model = |v: &[&str]| pb::ModelProto {
            graph: Some(pb::GraphProto {
                input: vec![pb::ValueInfoProto {
                    name: "x".into(),
                    r#type: Some(pb::TypeProto {
                        value: Some(pb::type_proto::Value::TensorType(pb::type_proto::Tensor {
                            elem_type: 1,
                            shape: Some(pb::TensorShapeProto { dim: dims(v) }),
                        })),
                        ..Default::default()
                    }),
                    ..Default::default()
                }],
                ..Default::default()
            }),
            ..Default::default()
        };
        let o = dimension_overrides(&model(&["n", "3", "h", "w"]), Some([64, 96]));
        assert_eq!(o, vec![("n".into(), 1), ("h".into(), 64), ("w".into(), 96)]);
        assert_eq!(dimension_overrides(&model(&["n", "3", "h", "w"]), None), vec![("n".into(), 1)]);
        // One symbol for H and W but a non-square size: leave it to onnxruntime.
        assert_eq!(dimension_overrides(&model(&["1", "3", "s", "s"]), Some([64, 96])), vec![]);
        assert_eq!(dimension_overrides(&model(&["1", "3", "s", "s"]), Some([64, 64])), vec![("s".into(), 64)]);
    }
}
