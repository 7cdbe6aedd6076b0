//! The per-vehicle supervisor.
//!
//! - [`machine`]: PURE — the state machine and failsafes of DESIGN.md.
//! - [`tick`]: the fixed-rate loop that drives the machines: world + telemetry in, setpoints and
//!   vehicle commands out, operator requests with typed replies.

pub mod machine;
pub mod neighbours;
pub mod pool;
pub mod tick;
