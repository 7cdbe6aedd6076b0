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
use axum::response::Response;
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
    /// A capped link (`radio_baud`): what it sends first is heartbeats and commands, then the
    /// vision poses, then as many setpoints as fit, then the rest.
    #[derive(Serialize)]
    pub(super) struct RadioView {
        /// The radio's budget (`radio_baud` / 10, 90 % of it), B/s.
        bytes_per_s: f64,
        /// Setpoints held back to fit it (the next step's goes out when there is room).
        held_setpoints: u64,
        /// Vision poses held back (only when even the setpoints' share is spent).
        held_poses: u64,
        /// TIMESYNC answers and the other messages held back.
        held_other: u64,
    }
}

crate::api_type! {
    #[derive(Serialize)]
    pub(super) struct LinkView {
        /// A message of the vehicle (of any kind) within `link_timeout_s`.
        connected: bool,
        heartbeat_age_s: Option<f64>,
        /// Seconds since the vehicle's last message of any kind.
        rx_age_s: Option<f64>,
        loss_pct: f64,
        /// The vehicle's frames that came twice (a Wi-Fi's or a router's copy), dropped.
        duplicate_messages: u64,
        /// A capped link's budget and what it held back (`null`: no `radio_baud`).
        radio: Option<RadioView>,
        /// MAVLink from systems other than the vehicle, ignored.
        foreign_messages: u64,
        /// Bytes that were not valid MAVLink (noise, bad CRC or signature), ignored.
        garbage_bytes: u64,
        /// The local address of the link's UDP socket (what the vehicle must reach).
        local_address: Option<Shown<std::net::SocketAddr>>,
        /// MAVLink claiming the vehicle's system id from another address than its own, ignored.
        spoofed_messages: u64,
        /// The vehicle's command acks and TIMESYNCs addressed to another ground station or
        /// component (a QGroundControl or MAVROS on the same vehicle), set aside.
        for_other_stations: u64,
        /// Messages of the vehicle's system from another component than its autopilot (a
        /// companion computer, a camera), ignored.
        other_components: u64,
        /// Heartbeats of another ground station with fieldpilot's own system and component
        /// ids (the vehicle's answers to it look like answers to us: give one another id).
        same_id_stations: u64,
        /// The address the vehicle's frames are taken from (pinned at its first heartbeat).
        peer_address: Option<Shown<std::net::SocketAddr>>,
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
        name: Shown<std::sync::Arc<str>>,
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
        name: Shown(s.name.clone()),
        mode: s.mode,
        failsafe: s.failsafe,
        vehicle_mode: s.vehicle_mode.clone(),
        armed: s.armed,
        link: LinkView {
            connected: s.connected,
            heartbeat_age_s: s.heartbeat_age_s,
            rx_age_s: s.rx_age_s,
            loss_pct: s.loss_pct,
            duplicate_messages: s.duplicate_messages,
            radio: s.radio.map(|r| RadioView {
                bytes_per_s: r.bytes_per_s,
                held_setpoints: r.held_setpoints,
                held_poses: r.held_poses,
                held_other: r.held_other,
            }),
            foreign_messages: s.foreign_messages,
            garbage_bytes: s.garbage_bytes,
            local_address: s.link_local_addr.map(Shown),
            spoofed_messages: s.spoofed_messages,
            for_other_stations: s.for_other_stations,
            other_components: s.other_components,
            same_id_stations: s.same_id_stations,
            peer_address: s.link_peer_addr.map(Shown),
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

pub(super) async fn vehicles(State(st): State<Running>) -> Response {
    json_bytes(fleet(&st).json)
}

/// The vehicles' latest status, copied out of the loop's watch (the read lock is held for the
/// copy only).
pub(super) fn statuses(st: &Running) -> Vec<VehicleStatus> {
    st.supervisor.status.borrow().clone()
}

/// A value shown as its text in JSON (`Display`: a socket address, a name), with no `String`
/// made for it on the way.
pub(super) struct Shown<T>(pub T);

impl<T: std::fmt::Display> Serialize for Shown<T> {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(&self.0)
    }
}

impl<T> Schema for Shown<T> {
    fn schema() -> Value {
        String::schema()
    }
}

/// The vehicles as `GET /vehicles` lists them and the SSE `state` event sends them, made once
/// for each status the loop publishes and shared by every request and event stream that asks
/// while it is the latest (the streams tick together, `api::events`): at 500 vehicles the
/// list is 380 kB of JSON, about 2 ms of the API thread on the 2-core VM each time it is made.
pub struct FleetJson {
    rx: tokio::sync::watch::Receiver<Vec<VehicleStatus>>,
    last: Option<Fleet>,
}

impl FleetJson {
    pub fn new(rx: tokio::sync::watch::Receiver<Vec<VehicleStatus>>) -> FleetJson {
        FleetJson { rx, last: None }
    }
}

/// One published status of the fleet, its JSON, and the SSE `state` event carrying it (one
/// buffer: the JSON is a slice of the event, neither is copied per request or stream).
#[derive(Clone)]
pub(super) struct Fleet {
    pub statuses: std::sync::Arc<Vec<VehicleStatus>>,
    pub json: axum::body::Bytes,
    pub event: axum::body::Bytes,
}

impl FleetJson {
    /// The latest status of the fleet and its JSON, made now if the loop published since it
    /// was last made.
    fn latest(&mut self) -> Fleet {
        // A stopped loop (`Err`) publishes no more: the last one stays the latest.
        let changed = self.rx.has_changed().unwrap_or(false);
        if let (false, Some(f)) = (changed, &self.last) {
            return f.clone();
        }
        // A copy, and the JSON made after the watch's read lock is released: the loop
        // publishes every step and must not wait for a swarm's worth of formatting.
        let now = self.rx.borrow_and_update().clone();
        let hint = self.last.as_ref().map_or(0, |f| f.event.len());
        let (event, json) = fleet_json(&now, hint + hint / 8 + 64);
        let f = Fleet {
            json,
            event,
            statuses: std::sync::Arc::new(now),
        };
        self.last = Some(f.clone());
        f
    }
}

/// [`FleetJson::latest`] of the daemon's.
pub(super) fn fleet(st: &Running) -> Fleet {
    st.fleet
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
        .latest()
}

/// The SSE `state` event and the list's JSON inside it, made in a buffer of `capacity` bytes
/// (the last one's size and some: no copying as it grows).
fn fleet_json(now: &[VehicleStatus], capacity: usize) -> (axum::body::Bytes, axum::body::Bytes) {
    use serde::Serializer as _;
    let mut ev = super::events::EventBuf::new("state", capacity);
    let mut ser = serde_json::Serializer::new(ev.data());
    // Writing into a `Vec` does not fail, nor do these types (a non-finite number is `null`).
    if ser
        .collect_seq(now.iter().map(|s| vehicle_view(s, MOCAP_TIMEOUT_S)))
        .is_err()
    {
        ev.replace_data(b"[]");
    }
    ev.finish()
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_list_is_made_again_only_when_the_loop_publishes() {
        let (tx, rx) = tokio::sync::watch::channel(vec![VehicleStatus::disconnected("drone1")]);
        let mut cache = FleetJson::new(rx);
        let first = cache.latest();
        let v: Value = serde_json::from_slice(&first.json).unwrap();
        assert_eq!(v[0]["name"], "drone1");
        assert_eq!(v[0]["mode"], "disconnected");
        assert_eq!(v[0]["link"]["peer_address"], Value::Null);
        // Nothing published since: the same bytes, not made again.
        assert_eq!(cache.latest().json.as_ptr(), first.json.as_ptr());
        tx.send_modify(|l| {
            l[0].armed = true;
            l[0].link_peer_addr = Some("127.0.0.1:14550".parse().unwrap());
        });
        let next = cache.latest();
        let v: Value = serde_json::from_slice(&next.json).unwrap();
        assert_eq!(v[0]["armed"], true);
        assert_eq!(v[0]["link"]["peer_address"], "127.0.0.1:14550");
        // The list's element is what `GET /vehicles/{name}` sends for the vehicle.
        assert_eq!(v[0], vehicle_json(&next.statuses[0], MOCAP_TIMEOUT_S));
        assert!(next.statuses[0].armed);
    }
}
