//! cavepi-sim: the digital twin.
//!
//! World model and loader ([`world`]), vehicle parameters and Fossen 6-DOF dynamics
//! ([`vehicle`], [`dynamics`]), T200-like thrusters ([`thruster`]), an ArduSub-like flight
//! controller ([`flight_controller`]), hull contact ([`contact`]), sensors ([`sensors`]),
//! the ray-casting renderer ([`render`]) and the lockstep mission runner ([`runner`]).
#![deny(missing_docs)]
// `!(x > 0.0)` is how the validators reject NaN along with out-of-range values: on purpose.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

pub mod campaign;
pub mod contact;
pub mod dataset;
pub mod dynamics;
pub mod faults;
pub mod flight_controller;
pub mod optics;
pub mod render;
pub mod runner;
pub mod scene;
pub mod sensors;
pub mod thruster;
pub mod tune;
pub mod twin;
pub mod vehicle;
pub mod world;
