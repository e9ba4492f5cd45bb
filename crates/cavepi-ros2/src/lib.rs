//! cavepi as two ROS 2 nodes over ros2-client (RustDDS: no ROS install needed), thin hosts of
//! the vehicle runtime (`cavepi_vehicle`) and so of the one autonomy (`cavepi_autonomy`):
//!
//! ```text
//!  perception node (Jetson)                          control node (Pi)
//!  camera -> start_perception -> Perceived           line_observation -> Perceived -> control_loop
//!    -> down_camera/image_raw, map, detected_lines,     -> MAVLink (Autonomy::step)
//!       closest_point, line_observation  ==DDS==>     -> angle, state, waypoints, phase, depth_m,
//!    (UDP JSON :5005 while no reader is found) --->      pressure, sonar, imu
//! ```
//!
//! Neither node composes perception, planner or autopilot: the perception node calls the
//! runtime's perception thread, the control node its control loop; the nodes move data between
//! those and DDS (and the authors' UDP fallback), stamp it and log it. Topics, types and rates:
//! [`topics`] and docs/ros2.md.
#![deny(missing_docs)]

pub mod control_node;
pub mod fallback;
pub mod logtap;
pub mod msg;
pub mod observation;
pub mod perception_node;
pub mod record;
pub mod topics;

pub use control_node::{run_control_node, ControlNodeConfig};
pub use perception_node::{run_perception_node, DownCamera, PerceptionEnd, PerceptionNodeConfig};
pub use ros2_client::Publisher;
