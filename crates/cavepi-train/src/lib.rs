//! Training caveline segmentation networks on the CPU (candle), and their ONNX export.
//!
//! - [`model`]: `lite`, our small dilated encoder-decoder for Raspberry Pi 5-class CPUs.
//! - [`deeplab`]: `deeplabv3-mnv3l`, torchvision's DeepLabV3 on MobileNetV3-Large (the paper's),
//!   with torchvision's names; weights from its ONNX export or state dict.
//! - [`net`]: either architecture behind one type, for the trainer, checkpoints and export.
//! - [`loss`]: cross-entropy, class-weighted cross-entropy, Dice; IoU and mIoU.
//! - [`schedule`]: the paper's cosine annealing (PyTorch `CosineAnnealingLR`).
//! - [`optim`]: Adam with PyTorch's defaults, its state open for checkpoints.
//! - [`augment`]: flips, rotation, gamma / contrast / brightness, colour cast, blur, noise,
//!   random crops, deterministic for a seed.
//! - [`data`]: labelled folders (several layouts), resized into memory; batches.
//! - [`trainer`]: the loop, validation every epoch, checkpoints, metrics log and curve.
//! - [`checkpoint`]: safetensors with the optimiser state and the epoch, for `--resume`.
//! - [`export`]: ONNX for cavepi's runtime, with its metadata.
//! - [`calibrate`]: the decision bias on the caveline logit that maximises the validation IoU,
//!   baked into the export.
//!
//! Known limitations (intentional): float32 on the CPU; `cuda` builds candle's CUDA backend
//! but is untested here (no GPU); two architectures (`lite`, `deeplabv3-mnv3l`); two classes.
#![deny(missing_docs)]

pub mod augment;
pub mod calibrate;
pub mod checkpoint;
pub mod data;
pub mod deeplab;
pub mod error;
pub mod export;
pub mod loss;
pub mod model;
pub mod net;
pub mod optim;
pub mod schedule;
pub mod trainer;

/// The tensor device (candle's), so callers need no direct candle dependency.
pub use candle_core::Device;
pub use data::{ChannelOrder, InputConvention, Normalize, SegData};
pub use deeplab::{DeepLab, DeepLabConfig};
pub use error::{Error, Result};
pub use model::Lite;
pub use net::{Net, NetRef};
pub use trainer::{fit, EpochRecord, Event, RunFiles, TrainConfig, Trainer};
