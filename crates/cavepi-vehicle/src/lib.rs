//! cavepi on a vehicle: the runtime around the autonomy (`cavepi_autonomy`) that `cavepi run`
//! wires, against the twin's `cavepi sitl` or a real ArduSub vehicle.
//!
//! ```text
//!  camera thread      CameraSource (tcp: CPF1 | V4L2 | FramePlayer) -> Latest (the newest frame)
//!  perception thread  Latest -> Perception (classical or a Segmentation) -> Perceived -> channel
//!  sonar thread       PingClient every 0.1 s -> SonarMsg -> channel
//!  control loop       every control_period_s: Perceived + SonarMsg + Link::telemetry
//!                     -> Autonomy::step -> Link (MANUAL_CONTROL, mode, arm, lights) ; RunLog
//! ```
//!
//! Time comes from an injected [`clock::Clock`] (the wall clock on a vehicle, a
//! [`clock::ManualClock`] in tests) and the vehicle from a [`control::Link`]
//! (`cavepi_mavlink::Vehicle`), so the control loop is tested without a network or a clock.
//! Cameras are opened with the authors' retries (10 at start, 5 after each drop,
//! `cavepi_v4l2::retry`); the lights use the outputs and pulse widths of the link's
//! configuration.

pub mod camera;
pub mod camera_stream;
pub mod clock;
pub mod control;
pub mod log;
pub mod perception;
pub mod sonar;

pub use camera::{start_camera, CameraSource, Frame, FramePlayer, Latest};
pub use clock::{Clock, ManualClock, SharedClock, WallClock};
pub use control::{control_loop, End, Link, LoopConfig, LoopInputs, Perceived};
pub use log::RunLog;
pub use perception::{start_perception, BoxedSegmentation};
pub use perception::{Observers, SharedObserver};
pub use sonar::{start_sonar, SonarMsg};
