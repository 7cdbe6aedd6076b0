//! `GET /openapi.json`: the OpenAPI 3.1 description, built from the same types the handlers
//! parse and answer with.

use super::Running;
use super::*;
use crate::openapi::Schema;
use crate::supervisor::tick::VirtualObstacle;
use axum::extract::State;
use axum::Json;
use serde_json::{json, Value};

pub(super) fn schema_of<T: Schema>() -> Value {
    T::schema()
}

pub(super) fn list_of<T: Schema>() -> Value {
    Vec::<T>::schema()
}

pub(super) fn injected() -> Value {
    json!({"type": "object", "properties": {"injected": {"type": "boolean"}, "target": {"type": "string"}, "duration_s": {"type": "number"}}})
}

pub(super) fn lab_schema() -> Value {
    json!({"type": "object", "properties": {
        "geofence": {"anyOf": [{"type": "object", "properties": {"min": <[f64; 3]>::schema(), "max": <[f64; 3]>::schema()}}, {"type": "null"}]},
        "waypoints": {"anyOf": [crate::config::daemon::WaypointPlan::schema(), {"type": "null"}]},
        "rate_hz": {"type": "number"}, "token_required": {"type": "boolean"}, "mock": {"type": "boolean"},
        "vehicles": {"type": "array", "items": {"type": "object", "properties": {
            "name": {"type": "string"}, "flavour": {"type": "string"}, "controller": {"type": "string"},
            "radius_m": {"type": "number"}, "influence_m": {"type": "number"}, "safe_distance_m": {"type": "number"}}}},
    }})
}

/// Limits the handlers enforce, shared with the OpenAPI document.
pub(super) const STANDOFF_MAX_M: f64 = 10.0;
pub const POINT_LIMIT_M: f64 = 100.0;
pub(super) const OBSTACLE_RADIUS_MAX_M: f64 = 10.0;
pub(super) const FAULT_DURATION_MAX_S: f64 = 60.0;

pub(super) fn takeoff_request() -> Value {
    let t = crate::supervisor::machine::Timeouts::default();
    let mut s = TakeoffBody::schema();
    crate::openapi::bound(
        &mut s,
        "altitude_m",
        Some(t.min_altitude_m),
        Some(t.max_altitude_m),
        false,
    );
    s
}

pub(super) fn identify_request() -> Value {
    let mut s = super::identify::IdentifyBody::schema();
    crate::openapi::bound(
        &mut s,
        "box_m",
        Some(crate::tune::flight::BOX_MIN_M),
        Some(crate::tune::flight::BOX_MAX_M),
        false,
    );
    s
}

pub(super) fn identify_state() -> Value {
    json!({"type": "object", "required": ["vehicle", "state"], "properties": {
        "vehicle": {"type": "string"},
        "state": {"type": "string", "enum": ["none", "running", "aborted", "done"]},
        "reason": {"type": "string"}, "box_m": {"type": "number"}, "legs": {"type": "integer"},
        "hover_ned": <[f64; 3]>::schema(), "duration_s": {"type": "number"},
        "horizontal": {"type": "object"}, "vertical": {"type": "object"},
    }})
}

pub(super) fn gains_request() -> Value {
    let mut s = super::gains::GainsBody::schema();
    s["properties"]["source"] = json!({"type": "string", "enum": ["identify"]});
    for (k, lo, hi) in crate::supervisor::tick::Tuning::RANGES {
        crate::openapi::bound(&mut s, k, Some(lo), Some(hi), false);
    }
    let (lo, hi) = crate::supervisor::tick::Tuning::ETA3_RANGE;
    crate::openapi::bound(&mut s, "eta3", Some(lo), Some(hi), false);
    s
}

pub(super) fn gains_state() -> Value {
    let tuning = crate::supervisor::tick::Tuning::schema();
    json!({"type": "object", "required": ["vehicle", "source", "gains"], "properties": {
        "vehicle": {"type": "string"},
        "source": {"type": "string", "enum": ["configuration", "identify", "request"]},
        "gains": {"oneOf": [tuning, {"type": "null"}]},
        "applied_unix_s": {"type": "number"},
        "previous": {"type": "object"},
    }})
}

pub(super) fn stop_request() -> Value {
    let mut s = StopBody::schema();
    s["properties"]["confirm"] = json!({"const": true});
    s
}

pub(super) fn track_request() -> Value {
    let mut s = crate::supervisor::tick::TrackSpec::schema();
    crate::openapi::bound(&mut s, "standoff_m", Some(0.0), Some(STANDOFF_MAX_M), false);
    s["properties"]["target"] = crate::supervisor::tick::target_one_of(POINT_LIMIT_M);
    s
}

pub(super) fn obstacle_request() -> Value {
    let mut s = NewObstacle::schema();
    crate::openapi::bound_items(&mut s, "position_ned", POINT_LIMIT_M);
    crate::openapi::bound(
        &mut s,
        "radius_m",
        Some(0.0),
        Some(OBSTACLE_RADIUS_MAX_M),
        false,
    );
    s
}

pub(super) fn fault_request() -> Value {
    let mut s = FaultBody::schema();
    crate::openapi::bound(
        &mut s,
        "duration_s",
        Some(0.0),
        Some(FAULT_DURATION_MAX_S),
        true,
    );
    s
}

/// Every route (the router and this table are checked against each other in tests).
pub fn operations() -> Vec<crate::openapi::Operation> {
    let mut ops = daemon_operations();
    ops.extend(vehicle_operations());
    ops.extend(world_operations());
    ops.extend(stream_operations());
    ops
}

/// The daemon's health and its lab.
fn daemon_operations() -> Vec<crate::openapi::Operation> {
    use crate::openapi::Operation as Op;
    use crate::openapi::Reply::Json as J;
    vec![
        Op {
            method: "get",
            path: "/health",
            summary: "liveness",
            request: None,
            reply: J(200, schema_of::<Health>),
            errors: &[],
        },
        Op {
            method: "get",
            path: "/lab",
            summary:
                "what does not move: geofence, waypoints, vehicles' radii and influence distances",
            request: None,
            reply: J(200, lab_schema),
            errors: &[],
        },
    ]
}

/// The vehicles and their commands.
fn vehicle_operations() -> Vec<crate::openapi::Operation> {
    use crate::openapi::Operation as Op;
    use crate::openapi::Reply::Json as J;
    let cmd = &[404, 409, 422, 503, 504][..];
    vec![
        Op {
            method: "get",
            path: "/vehicles",
            summary: "every vehicle's state",
            request: None,
            reply: J(200, list_of::<VehicleView>),
            errors: &[],
        },
        Op {
            method: "get",
            path: "/vehicles/{name}",
            summary: "one vehicle's state",
            request: None,
            reply: J(200, schema_of::<VehicleView>),
            errors: &[404],
        },
        Op {
            method: "post",
            path: "/vehicles/{name}/takeoff",
            summary: "arm and climb; answers once the vehicle accepted",
            request: Some(takeoff_request),
            reply: J(200, schema_of::<VehicleView>),
            errors: cmd,
        },
        Op {
            method: "post",
            path: "/vehicles/{name}/hover",
            summary: "hold the current position (an empty body or {})",
            request: Some(schema_of::<Empty>),
            reply: J(200, schema_of::<VehicleView>),
            errors: cmd,
        },
        Op {
            method: "post",
            path: "/vehicles/{name}/land",
            summary: "land; answers once the vehicle accepted (an empty body or {})",
            request: Some(schema_of::<Empty>),
            reply: J(200, schema_of::<VehicleView>),
            errors: cmd,
        },
        Op {
            method: "post",
            path: "/vehicles/{name}/track",
            summary: "follow a body, a point or waypoints",
            request: Some(track_request),
            reply: J(200, schema_of::<VehicleView>),
            errors: cmd,
        },
        Op {
            method: "post",
            path: "/vehicles/{name}/emergency-stop",
            summary: "force-disarm, in the air too",
            request: Some(stop_request),
            reply: J(200, schema_of::<VehicleView>),
            errors: cmd,
        },
        Op {
            method: "post",
            path: "/vehicles/{name}/identify",
            summary: "from hovering, fly the identification manoeuvre inside a box and fit the vehicle's velocity loop (an empty body, or {\"box_m\": 0.2 to 1}); answers 202 at once, GET for the result",
            request: Some(identify_request),
            reply: J(202, identify_state),
            errors: &[404, 409, 422],
        },
        Op {
            method: "get",
            path: "/vehicles/{name}/identify",
            summary: "the identification's state: none, running, aborted (with the reason) or done (each axis group's model and the gains derived from it)",
            request: None,
            reply: J(200, identify_state),
            errors: &[404],
        },
        Op {
            method: "post",
            path: "/vehicles/{name}/gains",
            summary: "new epfc-safe gains for the vehicle, while it is landed or hovering: {\"source\": \"identify\"} (what its last identification derived; 409 no_identified_gains when the fit gives none) or lambda1, damping_ratio, lag_s and plant_gain",
            request: Some(gains_request),
            reply: J(200, gains_state),
            errors: &[404, 409, 422],
        },
        Op {
            method: "get",
            path: "/vehicles/{name}/gains",
            summary: "the epfc-safe gains in force and where they came from (configuration, identify, request)",
            request: None,
            reply: J(200, gains_state),
            errors: &[404],
        },
    ]
}

/// The world and the virtual obstacles.
fn world_operations() -> Vec<crate::openapi::Operation> {
    use crate::openapi::Operation as Op;
    use crate::openapi::Reply::{Empty as NoBody, Json as J};
    vec![
        Op {
            method: "get",
            path: "/world",
            summary: "every mocap and virtual body with its role",
            request: None,
            reply: J(200, schema_of::<WorldView>),
            errors: &[],
        },
        Op {
            method: "get",
            path: "/obstacles",
            summary: "virtual obstacles",
            request: None,
            reply: J(200, list_of::<VirtualObstacle>),
            errors: &[],
        },
        Op {
            method: "post",
            path: "/obstacles",
            summary: "add a virtual obstacle",
            request: Some(obstacle_request),
            reply: J(201, schema_of::<VirtualObstacle>),
            errors: &[409, 422],
        },
        Op {
            method: "delete",
            path: "/obstacles/{id}",
            summary: "remove a virtual obstacle",
            request: None,
            reply: NoBody(204),
            errors: &[400, 404],
        },
    ]
}

/// Events, metrics, the mock lab's faults, this document.
fn stream_operations() -> Vec<crate::openapi::Operation> {
    use crate::openapi::Operation as Op;
    use crate::openapi::Reply::{Json as J, Text};
    vec![
        Op {
            method: "get",
            path: "/events",
            summary: "SSE: state and world at 20 Hz; mode, failsafe and rejected events",
            request: None,
            reply: Text("text/event-stream"),
            errors: &[],
        },
        Op {
            method: "get",
            path: "/metrics",
            summary: "Prometheus text exposition",
            request: None,
            reply: Text("text/plain"),
            errors: &[],
        },
        Op {
            method: "post",
            path: "/mock/faults",
            summary: "inject a fault into the mock lab",
            request: Some(fault_request),
            reply: J(200, injected),
            errors: &[404, 422],
        },
        Op {
            method: "get",
            path: "/openapi.json",
            summary: "this document",
            request: None,
            reply: J(200, openapi_schema),
            errors: &[],
        },
    ]
}

pub(super) fn openapi_schema() -> Value {
    json!({"type": "object", "required": ["openapi", "paths"]})
}

pub(super) async fn openapi_json(State(st): State<Running>) -> Json<Value> {
    Json(crate::openapi::document(
        &operations(),
        ErrorBody::schema(),
        st.token.is_some(),
    ))
}
