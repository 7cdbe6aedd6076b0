//! `GET /vehicles` and `GET /vehicles/{name}`: what the API reports about each vehicle — from the
//! vehicle's own reports and the world, never from what was asked of it.

use super::Running;
use super::*;
use crate::geometry::Vec3Ext;
use crate::openapi::Schema;
use crate::supervisor::machine::{Failsafe, Mode};
use crate::supervisor::tick::VehicleStatus;
use axum::extract::{Path, State};
use axum::http::StatusCode;
use axum::Json;
use serde::Serialize;
use serde_json::{json, Value};

impl Schema for Mode {
    fn schema() -> Value {
        json!({"type": "string", "enum": ["disconnected", "landed", "taking_off", "hovering", "tracking", "landing", "failsafe"]})
    }
}

impl Schema for Failsafe {
    fn schema() -> Value {
        json!({"type": "string", "enum": ["mocap_lost", "target_lost", "link_lost", "geofence", "vehicle_mode", "landing_timeout"]})
    }
}

crate::api_type! {
    #[derive(Serialize)]
    pub(super) struct LinkView {
        connected: bool,
        heartbeat_age_s: Option<f64>,
        loss_pct: f64,
        /// MAVLink from systems other than the vehicle, ignored.
        foreign_messages: u64,
        /// Bytes that were not valid MAVLink (noise, bad CRC or signature), ignored.
        garbage_bytes: u64,
        /// The local address of the link's UDP socket (what the vehicle must reach).
        local_address: Option<String>,
        /// MAVLink claiming the vehicle's system id from another address than its own, ignored.
        spoofed_messages: u64,
        /// The address the vehicle's frames are taken from (pinned at its first heartbeat).
        peer_address: Option<String>,
        /// Velocity setpoints sent to the vehicle so far (the control steps' and, while none
        /// is running, the stream's repeats).
        setpoints_sent: u64,
        /// Control steps run for the vehicle so far (each writes one setpoint at once).
        control_steps: u64,
        /// The vehicle's clock − fieldpilot's, s, from TIMESYNC (null until it answers).
        clock_offset_s: Option<f64>,
        /// The last TIMESYNC round trip, ms.
        timesync_rtt_ms: Option<f64>,
        /// The vehicle's TIMESYNC requests answered (PX4 converts the vision stamps with them).
        timesync_answers: u64,
    }
}

crate::api_type! {
    #[derive(Serialize)]
    pub(super) struct MocapView {
        tracked: bool,
        age_s: Option<f64>,
        /// How long the vehicle's own pose has been forwarded to it, s.
        forwarded_s: Option<f64>,
    }
}

crate::api_type! {
    #[derive(Serialize)]
    pub(super) struct BatteryView {
        voltage_v: f64,
    }
}

crate::api_type! {
    /// One vehicle (`GET /vehicles/{name}`, an element of `GET /vehicles`, SSE `state`).
    #[derive(Serialize)]
    pub(super) struct VehicleView {
        name: String,
        mode: Mode,
        failsafe: Option<Failsafe>,
        /// The mode the vehicle's own heartbeat reports (`OFFBOARD`, `AUTO.LOITER`, `GUIDED`, …).
        vehicle_mode: Option<std::borrow::Cow<'static, str>>,
        armed: bool,
        link: LinkView,
        mocap: MocapView,
        position_ned: Option<[f64; 3]>,
        velocity_ned: Option<[f64; 3]>,
        yaw_rad: Option<f64>,
        goal: Option<[f64; 3]>,
        setpoint: Option<[f64; 3]>,
        battery: Option<BatteryView>,
    }
}

pub(super) fn vehicle_json(s: &VehicleStatus, timeout_s: f64) -> Value {
    serde_json::to_value(vehicle_view(s, timeout_s)).unwrap_or(Value::Null)
}

/// A vehicle as the API shows it (serialized straight to text for lists: a swarm's list through
/// `serde_json::Value` costs a map and a string per field of every vehicle).
pub(super) fn vehicle_view(s: &VehicleStatus, timeout_s: f64) -> VehicleView {
    VehicleView {
        name: s.name.to_string(),
        mode: s.mode,
        failsafe: s.failsafe,
        vehicle_mode: s.vehicle_mode.clone(),
        armed: s.armed,
        link: LinkView {
            connected: s.connected,
            heartbeat_age_s: s.heartbeat_age_s,
            loss_pct: s.loss_pct,
            foreign_messages: s.foreign_messages,
            garbage_bytes: s.garbage_bytes,
            local_address: s.link_local_addr.map(|a| a.to_string()),
            spoofed_messages: s.spoofed_messages,
            peer_address: s.link_peer_addr.map(|a| a.to_string()),
            setpoints_sent: s.setpoints_sent,
            control_steps: s.control_steps,
            clock_offset_s: s.clock_offset_s,
            timesync_rtt_ms: s.timesync_rtt_ms,
            timesync_answers: s.timesync_answers,
        },
        mocap: MocapView {
            tracked: s.mocap_age_s.is_some_and(|a| a <= timeout_s),
            age_s: s.mocap_age_s,
            forwarded_s: s.pose_forwarded_s,
        },
        position_ned: s.position_ned.map(|p| p.to_array()),
        velocity_ned: s.velocity_ned.map(|p| p.to_array()),
        yaw_rad: s.yaw_rad,
        goal: s.goal.map(|p| p.to_array()),
        setpoint: s.setpoint.map(|p| p.to_array()),
        battery: s.battery_v.map(|voltage_v| BatteryView { voltage_v }),
    }
}

pub(super) async fn vehicles(State(st): State<Running>) -> Json<Vec<VehicleView>> {
    // A copy, and the views built after the lock is released: the loop publishes every step
    // and must not wait for a swarm's worth of formatting.
    let now = statuses(&st);
    Json(
        now.iter()
            .map(|s| vehicle_view(s, MOCAP_TIMEOUT_S))
            .collect(),
    )
}

/// The vehicles' latest status, copied out of the loop's watch (the read lock is held for the
/// copy only).
pub(super) fn statuses(st: &Running) -> Vec<VehicleStatus> {
    st.supervisor.status.borrow().clone()
}

pub(super) async fn vehicle(
    State(st): State<Running>,
    Path(name): Path<String>,
) -> Result<Json<Value>, ApiError> {
    st.supervisor
        .status
        .borrow()
        .iter()
        .find(|s| *s.name == *name)
        .map(|s| Json(vehicle_json(s, MOCAP_TIMEOUT_S)))
        .ok_or_else(|| {
            ApiError::new(
                StatusCode::NOT_FOUND,
                "unknown_vehicle",
                format!("unknown vehicle {name}"),
            )
        })
}
