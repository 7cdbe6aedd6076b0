//! The simulator: plants, scenarios and the runner behind `fieldpilot sim`. It drives the same
//! pure controller as the daemon; only the vehicle and the mocap are simulated.

pub mod batch;
pub mod lab;
pub mod plant;
pub mod qtm_server;
pub mod report;
pub mod rig;
pub mod rng;
pub mod run;
pub mod scenario;
pub mod vehicle;
pub mod vrpn_server;

pub use plant::{PlantKind, PlantParams};
pub use run::{run, SimResult};
pub use scenario::{Scenario, ScenarioKind, ScenarioParams};
