//! cavepi-mavlink: the MAVLink link between CavePI's companion computer and ArduSub, both sides.
//!
//! * [`link`]: [`LinkCore`], the companion's (GCS-side) state machine: our HEARTBEAT at 1 Hz as a
//!   GCS (system 255, component MAV_COMP_ID_ONBOARD_COMPUTER), MANUAL_CONTROL re-sent at 20 Hz
//!   from the latest setpoint, COMMAND_LONG commands (arm/disarm, mode, DO_SET_SERVO lights)
//!   each acknowledged by COMMAND_ACK or retried with a bound, the vehicle's heartbeat tracked
//!   (lost after 3 s), ATTITUDE / SCALED_PRESSURE2 / SYS_STATUS decoded into [`Telemetry`].
//! * [`vehicle`]: [`Vehicle`], the threaded driver `cavepi run` will use: `Vehicle::connect(url,
//!   cfg)` with a reader and a ticker thread, blocking `arm` / `set_mode` / `set_lights`, and the
//!   authors' `shutdown` (lights off, sticks neutral, disarm).
//! * [`url`]: connection strings (`serial:/dev/ttyACM0:115200`, `udpin:0.0.0.0:14550`,
//!   `udpout:127.0.0.1:14550`, `tcpout:host:port`, `tcpin:addr:port`) with errors naming the part
//!   that is wrong.
//! * [`modes`]: [`SubMode`], ArduSub's modes and custom mode numbers, by name and number.
//! * [`emulator`]: [`SubEmulator`], an ArduSub-like vehicle endpoint for the twin as a pure state
//!   machine (streams, command acks, the pilot-input and GCS failsafes).
//! * [`serve`]: [`UdpSub`] / [`serve_udp`], the emulator on UDP as ArduSub SITL offers itself,
//!   for pymavlink, MAVProxy or QGroundControl.
//!
//! [`LinkCore`] and [`SubEmulator`] read no clock, open no socket and spawn no thread: time is
//! the `now_s` argument, so rates, retries and failsafes are unit-tested with injected time.
//! Only [`vehicle`] and [`serve`] do I/O and use `std::time::Instant`.
//!
//! The wire format is rust-mavlink's (`mavlink` 0.21, ardupilotmega dialect); we send MAVLink 2
//! and accept MAVLink 1 and 2. Peer tests run against pymavlink (`tests/pymavlink_*.rs`).
//!
//! # Known limitations (intentional)
//! * Only what CavePI uses is decoded: HEARTBEAT, ATTITUDE, SCALED_PRESSURE2, SYS_STATUS,
//!   COMMAND_ACK. No parameters, missions, logs or STATUSTEXT.
//! * One command is in flight at a time (ArduPilot serves commands in order anyway); a command
//!   waits in the queue until the vehicle's first heartbeat names its target.
//! * The emulator has no position estimate: AUTO, GUIDED, CIRCLE and POSHOLD are DENIED. It
//!   does not emulate ArduSub's pre-arm checks, parameters or its own MANUAL_CONTROL mixing (the
//!   twin's `cavepi_sim::flight_controller` does the mixing).
//! * `tcpin:` blocks in [`Vehicle::open`] until a peer connects (rust-mavlink accepts inside
//!   `connect`). A serial link is reported closed after about 1 s of I/O errors (an unplugged
//!   USB device); it is not reopened.
//! * MAVLink 2 signing uses rust-mavlink's `mav2-message-signing`; ArduPilot ignores signing on
//!   USB links, so on the Pi's `/dev/ttyACM0` it has no effect on the vehicle's side.
#![deny(missing_docs)]

pub mod emulator;
pub mod link;
pub mod modes;
pub mod serve;
pub mod url;
pub mod vehicle;

pub use emulator::{DisarmReason, EmulatorConfig, EmulatorEvent, PilotInput, SubEmulator, SubState};
pub use link::{
    AttitudeSample, BatterySample, Command, CommandId, CommandOutcome, LinkConfig, LinkCore, LinkEvent, PressureSample,
    Telemetry, VehicleHeartbeat, COMP_ID_ONBOARD_COMPUTER, GCS_SYSTEM_ID,
};
pub use modes::{SubMode, UnknownMode};
pub use serve::{serve_udp, ServeReport, UdpSub};
pub use url::{LinkUrl, UrlError, DEFAULT_SERIAL_BAUD};
pub use vehicle::{load_signing_key, IoStats, LinkError, Vehicle, VehicleConfig};

/// The MAVLink dialect used throughout, re-exported for callers that build messages.
pub use mavlink::dialects::ardupilotmega as dialect;

/// A blocking rust-mavlink connection speaking the ardupilotmega dialect.
pub type Connection = mavlink::Connection<mavlink::dialects::ardupilotmega::MavMessage>;
