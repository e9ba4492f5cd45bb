//! cavepi-control: planning and control for CavePI (facts sections 5 and 6).
//!
//! * [`planner`]: one `LineObservation` to one `Guidance`, as Algorithm 1 of the paper
//!   ([`PlannerKind::Paper`], the default) or as the authors' deployed code
//!   ([`PlannerKind::Deployed`]).
//! * [`pid`]: a PID with gains in physical units, output and integrator clamps,
//!   conditional-integration anti-windup, and the authors' last-N-samples integral as an
//!   option.
//! * [`autopilot`]: the deployed autopilot's state machine (arm on a diver's QR code,
//!   acquire the line, hold depth, follow), producing ArduSub `MANUAL_CONTROL` sticks and
//!   one-shot arm / mode / lights requests; the paper's timings by default
//!   ([`AutopilotConfig::paper`]) and the code's as an option ([`AutopilotConfig::deployed`]).
//! * [`follower`]: our line follower (the twin's `controller = "ours"`): the line on the floor
//!   from the mask, the camera and the sonar; pure pursuit with latency compensation by the
//!   IMU's yaw and dead reckoning; a current observer; thrust allocation through the drag
//!   model and the inverse T200 curve. It replaces only the autopilot's sticks x and r.
//!
//! Everything here is pure: time is an argument, nothing reads a clock, spawns a thread or
//! does I/O. The caller ticks the autopilot at 20 Hz and feeds it the planner's output
//! whenever a new one arrives.
#![deny(missing_docs)]

pub mod autopilot;
pub mod follower;
pub mod pid;
pub mod planner;

pub use autopilot::{Autopilot, AutopilotConfig, AutopilotStatus, Phase};
pub use follower::{FollowerCommand, FollowerConfig, FrameUpdate, GroundFollower};
pub use pid::{Pid, PidConfig, PidTerms};
pub use planner::{ParsePlannerKindError, Planner, PlannerConfig, PlannerKind, RegionSelect};
