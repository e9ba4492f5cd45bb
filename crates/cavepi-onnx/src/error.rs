//! The crate's error type: every variant names the model file (where there is one) and what
//! is wrong with it, so a failing load in the field says which file to look at.

use std::path::PathBuf;

/// Everything that can go wrong loading or running a segmentation model.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The model file could not be read (missing, unreadable).
    #[error("cannot read ONNX model {path}: {source}")]
    Io {
        /// The model file.
        path: PathBuf,
        /// The operating system's error.
        #[source]
        source: std::io::Error,
    },
    /// The file is not a valid ONNX protobuf (truncated, corrupt, not ONNX at all).
    #[error("{path} is not a valid ONNX model (protobuf decoding failed): {source}")]
    Decode {
        /// The model file.
        path: PathBuf,
        /// prost's decoding error.
        #[source]
        source: prost::DecodeError,
    },
    /// The model decodes but does not fit the segmentation contract
    /// (one NCHW input with 3 channels, one NCHW output with 2 channels of the same size).
    #[error("{path} does not fit the segmentation contract: {what}")]
    Contract {
        /// The model file.
        path: PathBuf,
        /// What is wrong, in words (shapes found versus expected).
        what: String,
    },
    /// tract refused the model or failed while preparing or running it.
    #[error("tract failed to {stage} {path}: {message}")]
    Tract {
        /// The model file.
        path: PathBuf,
        /// What tract was doing ("parse", "analyse", "optimise", "run", ...).
        stage: &'static str,
        /// tract's error chain, flattened.
        message: String,
    },
    /// The onnxruntime shared library could not be found or loaded (the `OrtSegmenter` backend);
    /// the message says where it was looked for and how to install it.
    #[error("onnxruntime is not available: {what}")]
    OnnxRuntimeLibrary {
        /// Where the library was looked for, what failed, and how to fix it.
        what: String,
    },
    /// onnxruntime refused the model or failed while preparing or running it.
    #[error("onnxruntime failed to {stage} {path}: {message}")]
    OnnxRuntime {
        /// The model file.
        path: PathBuf,
        /// What onnxruntime was doing ("load", "run", ...).
        stage: &'static str,
        /// onnxruntime's message.
        message: String,
    },
    /// `infer_logits` was given a buffer of the wrong length.
    #[error("{path}: input has {got} floats, the model takes {expected} (1x3x{height}x{width})")]
    InputLength {
        /// The model file.
        path: PathBuf,
        /// Floats the model needs.
        expected: usize,
        /// Floats given.
        got: usize,
        /// Model input height.
        height: usize,
        /// Model input width.
        width: usize,
    },
    /// An image whose buffer does not match its declared size, or that is empty.
    #[error("bad {kind} image: {width}x{height} needs {expected} bytes, buffer has {got}")]
    Image {
        /// "RGB" or "gray".
        kind: &'static str,
        /// Declared width.
        width: u32,
        /// Declared height.
        height: u32,
        /// Bytes the size implies.
        expected: usize,
        /// Bytes present.
        got: usize,
    },
}

impl Error {
    pub(crate) fn tract(path: &std::path::Path, stage: &'static str, e: impl std::fmt::Display) -> Self {
        // `{:#}` on anyhow-style errors prints the whole context chain on one line.
        Error::Tract { path: path.to_path_buf(), stage, message: format!("{e:#}") }
    }

    pub(crate) fn ort(path: &std::path::Path, stage: &'static str, e: impl std::fmt::Display) -> Self {
        Error::OnnxRuntime { path: path.to_path_buf(), stage, message: e.to_string() }
    }

    pub(crate) fn contract(path: &std::path::Path, what: impl Into<String>) -> Self {
        Error::Contract { path: path.to_path_buf(), what: what.into() }
    }
}

/// The crate's result type.
pub type Result<T> = std::result::Result<T, Error>;
