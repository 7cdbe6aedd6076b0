//! The simulator: plants, scenarios and the runner behind `fieldpilot sim`. It drives the same
//! pure controller as the daemon; only the vehicle and the mocap are simulated. Fake hardware
//! on the wire (mock vehicles and rigs) is [`crate::mock`].

pub mod batch;
pub mod config;
pub mod plant;
pub mod report;
pub mod rng;
pub mod run;
pub mod scenario;

pub use plant::{PlantKind, PlantParams};
pub use run::{run, SimResult};
pub use scenario::{Scenario, ScenarioKind, ScenarioParams};
