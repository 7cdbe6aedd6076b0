//! The MAVLink link to a vehicle (PX4 or ArduPilot), through the `mavlink` crate.
//!
//! - [`flavour`]: PURE — PX4 versus ArduPilot mode encodings.
//! - [`codec`]: PURE — intents (setpoints, external pose, commands) → MAVLink; MAVLink →
//!   [`codec::Telemetry`].
//! - [`command`]: PURE — the command protocol (ACK matching, retries, IN_PROGRESS, timeout).
//! - [`session`]: the task per vehicle — heartbeat, detection, commands, setpoint stream,
//!   pose forwarding, telemetry on a `watch`.
//! - [`udp`]: the UDP transport (`udpin:`/`udpout:`): counts every byte that is not MAVLink,
//!   sends from any thread (the supervisor writes setpoints itself). TCP and serial use the
//!   crate's connections.

pub mod codec;
pub mod command;
pub mod flavour;
pub mod session;
pub mod timesync;
pub mod udp;
