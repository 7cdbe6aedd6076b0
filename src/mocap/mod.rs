//! Motion-capture ingest: decoders at the edge (NatNet, `fieldpilot-json`), the mapping of every
//! source's axes to NED, and the world model of tracked bodies.
//!
//! - [`natnet`]: PURE OptiTrack NatNet decoder/encoder.
//! - [`json`]: PURE `fieldpilot-json` datagram decoder.
//! - [`qtm`]: PURE Qualisys QTM RT packets and 6D frames; [`qtm_source`]: the QTM client.
//! - [`vrpn`]: PURE VRPN framing and tracker reports; [`vrpn_source`]: the VRPN client.
//! - [`session`]: PURE a connected source's session events, recorded for the replay.
//! - [`world`]: PURE world model: roles, velocity filters, rejections with reasons, snapshots.
//! - [`arrival`]: datagrams with the kernel's receive time.
//! - [`capture`]: PURE capture times from a source's own clock (the jitter of its delivery
//!   taken out).
//! - [`ingest`]: the socket tasks that feed the world model and publish it on a `watch`.

pub mod arrival;
pub mod capture;
pub mod ingest;
pub mod json;
pub mod natnet;
pub mod qtm;
pub mod qtm_source;
pub mod session;
pub mod vrpn;
pub mod vrpn_source;
pub mod world;

use crate::geometry::{Quat, Vec3};
use serde::{Deserialize, Serialize};

/// The `[mocap]` configuration: where poses come from and what each body is.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MocapConfig {
    pub source: ingest::SourceConfig,
    pub world: world::WorldConfig,
}

impl MocapConfig {
    // (loaded from TOML by `MocapConfig::from_toml_str`, in `crate::config::load`)

    pub fn validate(&self) -> Result<(), crate::control::ParamError> {
        use crate::control::{check_nonneg, ParamError};
        self.world.validate("world")?;
        check_nonneg(
            "source.yaw_offset_deg",
            self.source.yaw_offset_deg.abs(),
            false,
        )?;
        check_nonneg(
            "source.server_timeout_s",
            self.source.server_timeout_s,
            true,
        )?;
        self.source
            .requested_version()
            .map_err(|e| ParamError::new("source.version", e))?;
        self.source
            .allowed_senders()
            .map_err(|e| ParamError::new("source.allow", e))?;
        Ok(())
    }
}

/// One body as a source reported it, already in NED.
#[derive(Clone, Debug, PartialEq)]
pub struct BodySample {
    /// Streaming id (NatNet), if the source has one.
    pub id: Option<i32>,
    /// Name, if known (NatNet: from MODELDEF).
    pub name: Option<String>,
    pub pos: Vec3,
    pub att: Quat,
    pub tracked: bool,
}

/// One frame of a source, in NED.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct MocapFrame {
    /// The source's frame counter, if it has one.
    pub frame_number: Option<i64>,
    /// The source's timestamp, s (the velocity filters use it).
    pub timestamp_s: f64,
    /// Mid-exposure → transmit, s, when the source reports it.
    pub latency_s: Option<f64>,
    /// The source's clock when it sent the frame, s, when the source reports it (NatNet's
    /// transmit timestamp): the delivery's jitter is judged on it ([`capture`]).
    pub sent_s: Option<f64>,
    pub bodies: Vec<BodySample>,
}
