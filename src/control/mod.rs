//! The controller core. **Pure**: no I/O, no async, no clock — time enters only as arguments
//! (`dt`, timestamps), so the same code runs in the simulator, the daemon's tick and the tests.
//!
//! - [`epfc`]: the traditional PFC and the extended PFC (corrected form of DESIGN.md), term by term.
//! - [`safe`]: `epfc-safe`, the project's controller: the ePFC plus feed-forward, continuous
//!   repulsion, saddle escape and a control-barrier safety filter.
//! - [`goal`]: what the drone is attracted to: standoff, face-the-target yaw, waypoint sequencing.
//! - [`limits`]: speed and acceleration saturation, the box geofence.
//! - [`estimate`]: velocity from timestamped positions.
//! - [`metrics`]: overshoot, settling time, clearance, tracking error — one definition everywhere.

pub mod controller;
pub mod epfc;
pub mod estimate;
pub mod goal;
pub mod limits;
pub mod metrics;
pub mod safe;

pub use controller::Controller;
pub use epfc::{ControllerKind, Gains, Obstacle, RepulsionGate, Terms, VehicleState};
pub use goal::{Goal, YawMode};
pub use limits::{Fence, Limits};
pub use safe::SafeParams;

use crate::geometry::Vec3;

/// One controller output: what is sent to the vehicle.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Command {
    /// Velocity setpoint, NED, m/s. Always finite and within [`Limits`].
    pub vel_ned: Vec3,
    /// Yaw-rate setpoint, rad/s (NED: positive clockwise seen from above). Always finite.
    pub yaw_rate: f64,
    /// True when an intermediate value was not finite and the command was replaced by zero
    /// velocity (hover). Counted by callers; never expected in normal flight.
    pub sanitized: bool,
}

/// Errors a caller can branch on when a controller parameter is invalid.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{key}: {message}")]
pub struct ParamError {
    /// The config key, e.g. `controller.lambda1`.
    pub key: String,
    pub message: String,
}

impl ParamError {
    pub fn new(key: impl Into<String>, message: impl Into<String>) -> Self {
        ParamError {
            key: key.into(),
            message: message.into(),
        }
    }
}

/// Checks that `value` is finite and ≥ 0 (or > 0 with `strict`), naming `key` otherwise.
pub(crate) fn check_nonneg(key: &str, value: f64, strict: bool) -> Result<(), ParamError> {
    if !value.is_finite() {
        return Err(ParamError::new(
            key,
            format!("must be a finite number, got {value}"),
        ));
    }
    if strict && value <= 0.0 {
        return Err(ParamError::new(key, format!("must be > 0, got {value}")));
    }
    if value < 0.0 {
        return Err(ParamError::new(key, format!("must be ≥ 0, got {value}")));
    }
    Ok(())
}
