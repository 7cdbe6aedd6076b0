//! The daemon as a ROS 2 node on the wire (DDS/RTPS, no ROS install): the lab's bodies and
//! vehicles published in REP 103's conventions, goals and take-off/land/hover from ROS 2
//! (docs/ros2.md). The DDS is RustDDS, through `ros2-client`.
//!
//! - [`msg`]: the messages, as their IDL lays them out, and NED/FRD → ENU/FLU.
//! - [`node`]: the node's thread: publishing what the world and the loop publish, and the
//!   commands, which go through the API's own checks ([`crate::api::external`]).

pub mod msg;
pub mod node;

pub use crate::config::ros2::{token_of, Ros2Config, ServiceMapping};
