//! The simulator: plants, scenarios and the runner behind `fieldpilot sim`. It drives the same
//! pure controller as the daemon; only the vehicle and the mocap are simulated.

pub mod plant;
pub mod rng;
