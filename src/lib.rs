//! # fieldpilot
//!
//! A ground-station daemon that flies drones in a motion-capture lab with the extended potential
//! field controller (ePFC) of Woods & La, in the corrected form of `DESIGN.md`.
//!
//! # Layout
//!
//! - [`geometry`]: the NED world frame, yaw, quaternions, body ↔ world rotations.
//! - [`control`]: **pure** controller core — PFC/ePFC terms, goals, limits, estimation, metrics.
//! - [`link`]: the MAVLink link (flavours, codec, command protocol).
//! - [`mocap`]: NatNet and `fieldpilot-json` ingest, axes mapped to NED, the world model.
//! - [`daemon`]: `fieldpilot run` — configuration and wiring (mock lab included).
//! - [`api`]: the HTTP API (axum) under `/api/v1`: one file per resource (vehicles, commands,
//!   world and obstacles, events, metrics, mock faults, the OpenAPI description), its errors, its
//!   state, and the guard (Host, Origin and content-type checks, the connection limit).
//! - [`flightlog`]: per-flight CSV + JSON, flushed every second; `fieldpilot report`.
//! - [`record`]: the session recording (MCAP, Foxglove's channels), reading it back, tlog export.
//! - [`replay`]: `fieldpilot replay`: a recording's mocap and control steps through the same
//!   decoders, world and controller again, compared bit for bit; what-ifs with `--set`.
//! - [`plot`]: the SVG charts both `sim` and the flight logs draw.
//! - [`fuzzing`]: the fuzzing campaign's entry points, one per target (`fuzz/`, and the corpus
//!   replayed by `tests/fuzz_corpus.rs`).
//! - [`config`]: TOML → validated configuration: the shared machinery (errors name the offending
//!   key), the daemon's configuration, the loading of every configuration file.
//! - [`supervisor`]: the per-vehicle state machine and failsafes (pure).
//! - [`mock`]: fake hardware on the wire — the mock PX4/ArduPilot vehicle, the mock NatNet, QTM
//!   and VRPN rigs, the replayed flight that moves them.
//! - [`sync`]: the priority-inheriting mutex for what the (real-time) loop shares with normal
//!   threads.
//! - [`sim`]: plants (lag, ardrone, quadrotor), scenarios and the simulation runner behind
//!   `fieldpilot sim`.
//! - [`ros2`]: the daemon as a ROS 2 node (RustDDS): bodies, vehicles and diagnostics
//!   published in REP 103's frames, goals and take-off/land/hover services taken.
//! - [`tune`]: `fieldpilot identify`: a vehicle's velocity loop (a lag with dead time and gain,
//!   per axis group) fitted from its flight log or recording, or from the in-flight manoeuvre
//!   it plans; the gains derived from the model.

pub mod api;
pub mod config;
pub mod control;
pub mod daemon;
pub mod flightlog;
#[doc(hidden)]
pub mod fuzzing;
pub mod geometry;
pub mod link;
pub mod mocap;
pub mod mock;
pub mod openapi;
pub mod plot;
pub mod record;
pub mod replay;
pub mod ros2;
pub mod sim;
pub mod supervisor;
pub mod sync;
pub mod timing;
pub mod tune;
pub mod web;
