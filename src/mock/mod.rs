//! Fake hardware on the wire: what stands in for the lab's drones and mocap rig when there is
//! none — the mock PX4/ArduPilot vehicle (MAVLink over UDP, TCP or serial), the mock rigs
//! (NatNet, and the fieldpilot-json emitter in [`rig`]; [`qtm_server`], [`vrpn_server`]) and the
//! replayed flight that moves their bodies ([`lab`]). `fieldpilot mock` and the daemon's built-in
//! demo run them; the tests fly against them. Their physics comes from [`crate::sim`].

pub mod lab;
pub mod qtm_server;
pub mod rig;
pub mod vehicle;
pub mod vrpn_server;
