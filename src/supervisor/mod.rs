//! The per-vehicle supervisor.
//!
//! - [`machine`]: PURE — the state machine and failsafes of DESIGN.md.
//!
//! The fixed-rate tick that drives it (world + telemetry in, setpoints out) comes with the
//! daemon.

pub mod machine;
