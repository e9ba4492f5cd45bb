//! cavepi-core: the vocabulary every other cavepi crate speaks.
//!
//! * [`frames`]: NED world frame, FRD body frame, camera optical frame and image pixels,
//!   with the one set of rotation conventions used everywhere (Fossen's zyx Euler angles).
//! * [`messages`]: the serde-serialisable messages of the one-way data flow
//!   `SensorFrame -> LineObservation -> Guidance -> ActuatorCommand`.
//! * [`units`]: the pressure/depth conversion the CavePI autopilot uses, and ArduSub's modes.
//! * [`rng`]: a small seeded random number generator with a pinned algorithm, so the twin
//!   is bit-for-bit reproducible whatever crate versions are resolved.
//!
//! Nothing in this crate reads a clock, spawns a thread or touches a file.
#![deny(missing_docs)]

pub mod frames;
pub mod messages;
pub mod rng;
pub mod units;

pub use nalgebra;
