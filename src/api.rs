//! The HTTP API (axum), JSON under `/api/v1`. Handlers are thin: they parse, call the
//! supervisor, and map its typed errors to status codes with a JSON body
//! `{"error": "<code>", "message": "…"}` — 400 malformed, 422 invalid, 401 missing token, 404
//! unknown vehicle, 409 wrong state or refused by the vehicle, 503 no link / no mocap, 504 the
//! vehicle did not answer. Request bodies are limited to 16 KiB.

use crate::daemon::Running;
use crate::mocap::world::Role;
use crate::openapi::Schema;
use crate::supervisor::machine::Refusal;
use crate::supervisor::machine::{Failsafe, Mode};
use crate::supervisor::tick::VirtualObstacle;
use crate::supervisor::tick::{Operator, RequestError, TrackSpec, VehicleFailure, VehicleStatus};
use axum::body::Bytes;
use axum::extract::{DefaultBodyLimit, Path, State};
use axum::http::{HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};

/// An API error: status and JSON body.
pub struct ApiError {
    status: StatusCode,
    code: &'static str,
    message: String,
}

impl ApiError {
    fn new(status: StatusCode, code: &'static str, message: impl Into<String>) -> ApiError {
        ApiError {
            status,
            code,
            message: message.into(),
        }
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        (
            self.status,
            Json(json!({"error": self.code, "message": self.message})),
        )
            .into_response()
    }
}

impl From<RequestError> for ApiError {
    fn from(e: RequestError) -> ApiError {
        let msg = e.to_string();
        match e {
            RequestError::UnknownVehicle(_) => {
                ApiError::new(StatusCode::NOT_FOUND, "unknown_vehicle", msg)
            }
            RequestError::Refused(Refusal::WrongState { .. }) => {
                ApiError::new(StatusCode::CONFLICT, "wrong_state", msg)
            }
            RequestError::Refused(Refusal::Invalid(_)) => {
                ApiError::new(StatusCode::UNPROCESSABLE_ENTITY, "invalid", msg)
            }
            RequestError::Refused(Refusal::Unavailable(_)) => {
                ApiError::new(StatusCode::SERVICE_UNAVAILABLE, "unavailable", msg)
            }
            RequestError::Vehicle(_) | RequestError::Command { .. } => match e.vehicle_failure() {
                Some(VehicleFailure::TimedOut) => {
                    ApiError::new(StatusCode::GATEWAY_TIMEOUT, "vehicle_timeout", msg)
                }
                Some(VehicleFailure::NoLink) => {
                    ApiError::new(StatusCode::SERVICE_UNAVAILABLE, "no_link", msg)
                }
                _ => ApiError::new(StatusCode::CONFLICT, "vehicle_refused", msg),
            },
            RequestError::ModeNotReported { .. } => {
                ApiError::new(StatusCode::GATEWAY_TIMEOUT, "vehicle_mode_unconfirmed", msg)
            }
            RequestError::Superseded => ApiError::new(StatusCode::CONFLICT, "superseded", msg),
        }
    }
}

/// Parses a JSON body: syntax errors are 400, wrong or unknown fields 422.
fn parse<T: serde::de::DeserializeOwned>(body: &Bytes) -> Result<T, ApiError> {
    serde_json::from_slice(body).map_err(|e| {
        if e.is_data() {
            ApiError::new(StatusCode::UNPROCESSABLE_ENTITY, "invalid", e.to_string())
        } else {
            ApiError::new(StatusCode::BAD_REQUEST, "malformed", e.to_string())
        }
    })
}

/// Compares two byte strings in time that depends on their lengths only, not on where they
/// first differ (a token guessed byte by byte over the network learns nothing from timing).
pub fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    if a.len() != b.len() {
        return false;
    }
    let diff = a
        .iter()
        .zip(b)
        .fold(0u8, |acc, (x, y)| acc | std::hint::black_box(x ^ y));
    std::hint::black_box(diff) == 0
}

/// The token of an `Authorization: Bearer <token>` header (the scheme in any case, RFC 9110).
pub fn bearer_token(value: &str) -> Option<&str> {
    let (scheme, token) = value.trim().split_once(char::is_whitespace)?;
    scheme
        .eq_ignore_ascii_case("bearer")
        .then(|| token.trim())
        .filter(|t| !t.is_empty())
}

fn authorize(state: &Running, headers: &HeaderMap) -> Result<(), ApiError> {
    let Some(token) = &state.token else {
        return Ok(());
    };
    let given = headers
        .get(axum::http::header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(bearer_token);
    if given.is_some_and(|g| constant_time_eq(g.as_bytes(), token.as_bytes())) {
        Ok(())
    } else {
        Err(ApiError::new(
            StatusCode::UNAUTHORIZED,
            "unauthorized",
            "a valid bearer token is required",
        ))
    }
}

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
    struct LinkView {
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
    struct MocapView {
        tracked: bool,
        age_s: Option<f64>,
        /// How long the vehicle's own pose has been forwarded to it, s.
        forwarded_s: Option<f64>,
    }
}

crate::api_type! {
    #[derive(Serialize)]
    struct BatteryView {
        voltage_v: f64,
    }
}

crate::api_type! {
    /// One vehicle (`GET /vehicles/{name}`, an element of `GET /vehicles`, SSE `state`).
    #[derive(Serialize)]
    struct VehicleView {
        name: String,
        mode: Mode,
        failsafe: Option<Failsafe>,
        /// The mode the vehicle's own heartbeat reports (`OFFBOARD`, `AUTO.LOITER`, `GUIDED`, …).
        vehicle_mode: Option<String>,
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

crate::api_type! {
    /// `{"error": "<code>", "message": "…"}`.
    #[derive(Serialize)]
    struct ErrorBody {
        error: String,
        message: String,
    }
}

crate::api_type! {
    #[derive(Serialize)]
    struct BodyView {
        name: String,
        id: Option<i32>,
        /// vehicle, target, obstacle or unused.
        role: String,
        position_ned: [f64; 3],
        velocity_ned: [f64; 3],
        /// Heading, rad, clockwise from north (NED), whatever the rig's axes.
        yaw_rad: f64,
        /// Attitude (body → NED) as w, x, y, z.
        quat_wxyz: [f64; 4],
        tracked: bool,
        age_s: f64,
        radius_m: f64,
    }
}

crate::api_type! {
    #[derive(Serialize)]
    struct MocapStatsView {
        rate_hz: f64,
        frames: u64,
        decode_errors: u64,
        /// Datagrams from senders other than the configured mocap server, dropped.
        foreign_datagrams: u64,
        dropped_frames: u64,
        /// Why the mocap source is not streaming (cannot connect, refused, no bodies), while
        /// it is not.
        problem: Option<String>,
    }
}

crate::api_type! {
    /// `GET /world`, SSE `world`.
    #[derive(Serialize)]
    struct WorldView {
        bodies: Vec<BodyView>,
        mocap: MocapStatsView,
    }
}

crate::api_type! {
    #[derive(Serialize)]
    struct Health {
        status: String,
    }
}

fn vehicle_json(s: &VehicleStatus, timeout_s: f64) -> Value {
    serde_json::to_value(vehicle_view(s, timeout_s)).unwrap_or(Value::Null)
}

/// A vehicle as the API shows it (serialized straight to text for lists: a swarm's list through
/// `serde_json::Value` costs a map and a string per field of every vehicle).
fn vehicle_view(s: &VehicleStatus, timeout_s: f64) -> VehicleView {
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

const MOCAP_TIMEOUT_S: f64 = 0.25;

async fn health() -> Json<Health> {
    Json(Health {
        status: "ok".into(),
    })
}

async fn vehicles(State(st): State<Running>) -> Json<Vec<VehicleView>> {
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
fn statuses(st: &Running) -> Vec<VehicleStatus> {
    st.supervisor.status.borrow().clone()
}

async fn vehicle(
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

async fn world(State(st): State<Running>) -> Json<Value> {
    Json(world_json(&st))
}

/// The static layout: geofence, waypoints, vehicles' radii and influence distances.
async fn lab(State(st): State<Running>) -> Json<Value> {
    Json(st.lab.clone())
}

/// Every mocap body with its role, then the virtual obstacles, and the mocap source's health.
fn world_json(st: &Running) -> Value {
    let now = st.base.elapsed().as_secs_f64();
    let w = st.world.borrow();
    let mut bodies: Vec<BodyView> = w
        .bodies
        .iter()
        .map(|b| BodyView {
            name: b.key.clone(),
            id: b.id,
            role: match b.role {
                Some(Role::Vehicle) => "vehicle",
                Some(Role::Target) => "target",
                Some(Role::Obstacle) => "obstacle",
                None => "unused",
            }
            .into(),
            position_ned: b.pos.to_array(),
            velocity_ned: b.vel.to_array(),
            yaw_rad: b.yaw,
            quat_wxyz: [b.att.w, b.att.x, b.att.y, b.att.z],
            tracked: b.tracked && b.is_fresh(now, MOCAP_TIMEOUT_S),
            age_s: b.age(now),
            radius_m: b.radius_m,
        })
        .collect();
    for o in st.supervisor.virtual_obstacles.borrow().iter() {
        bodies.push(BodyView {
            name: format!("virtual-{}", o.id),
            id: None,
            role: "obstacle".into(),
            position_ned: o.position_ned,
            velocity_ned: [0.0; 3],
            yaw_rad: 0.0,
            quat_wxyz: [1.0, 0.0, 0.0, 0.0],
            tracked: true,
            age_s: 0.0,
            radius_m: o.radius_m,
        });
    }
    let view = WorldView {
        bodies,
        mocap: MocapStatsView {
            rate_hz: w.stats.rate_hz,
            frames: w.stats.frames,
            decode_errors: w.stats.decode_errors,
            foreign_datagrams: w.stats.foreign_datagrams,
            dropped_frames: w.stats.dropped_frames,
            problem: w.stats.problem.clone(),
        },
    };
    serde_json::to_value(view).unwrap_or(Value::Null)
}

crate::api_type! {
    /// `POST …/takeoff`.
    #[derive(Deserialize)]
    #[serde(deny_unknown_fields)]
    struct TakeoffBody {
        altitude_m: f64,
    }
}

crate::api_type! {
    /// `POST …/hover` and `…/land`: no body, or `{}`.
    #[derive(Deserialize)]
    #[serde(deny_unknown_fields)]
    struct Empty {}
}

crate::api_type! {
    /// `POST …/emergency-stop`.
    #[derive(Deserialize)]
    #[serde(deny_unknown_fields)]
    struct StopBody {
        confirm: bool,
    }
}

/// Wraps the command routes (`POST /vehicles/{name}/{command}`): a refused command is logged,
/// counted by error code (`/metrics`) and broadcast as an SSE `rejected` event, in one place.
async fn note_rejections(
    State(st): State<Running>,
    req: axum::extract::Request,
    next: axum::middleware::Next,
) -> Response {
    let path = req.uri().path().to_string();
    let resp = next.run(req).await;
    if resp.status().is_success() {
        return resp;
    }
    let mut parts = path.trim_start_matches("/api/v1/vehicles/").splitn(2, '/');
    let vehicle = parts.next().unwrap_or("").to_string();
    let cmd = parts.next().unwrap_or("").to_string();
    let (head, body) = resp.into_parts();
    // Our own error bodies are small JSON; anything larger is passed on unread.
    let bytes = match axum::body::to_bytes(body, 64 * 1024).await {
        Ok(b) => b,
        Err(_) => return Response::from_parts(head, axum::body::Body::empty()),
    };
    let err: Value = serde_json::from_slice(&bytes).unwrap_or(Value::Null);
    let code = err["error"].as_str().unwrap_or("error").to_string();
    let message = err["message"].as_str().unwrap_or("").to_string();
    tracing::warn!(
        vehicle,
        command = cmd,
        status = head.status.as_u16(),
        error = code,
        message,
        "command rejected"
    );
    if let Ok(mut m) = st.rejections.lock() {
        *m.entry(code.clone()).or_insert(0) += 1;
    }
    let _ = st.notices.send(json!({
        "vehicle": vehicle, "command": cmd, "status": head.status.as_u16(),
        "error": code, "message": message,
    }));
    Response::from_parts(head, axum::body::Body::from(bytes))
}

/// Runs an operator request (the handler has authorised and parsed it already).
async fn command(st: &Running, name: &str, op: Operator) -> Result<Json<Value>, ApiError> {
    st.supervisor.request(name, op).await?;
    let s = st
        .supervisor
        .status
        .borrow()
        .iter()
        .find(|s| *s.name == *name)
        .map(|s| vehicle_json(s, MOCAP_TIMEOUT_S));
    Ok(Json(s.unwrap_or(Value::Null)))
}

/// `{}`: commands without options still carry a JSON body, so that no HTML form or
/// `text/plain` request can send them.
fn no_body(body: &Bytes) -> Result<(), ApiError> {
    if body.iter().all(|b| b.is_ascii_whitespace()) {
        return Err(ApiError::new(
            StatusCode::BAD_REQUEST,
            "malformed",
            "a JSON body is required: {} for a command without options",
        ));
    }
    parse::<Empty>(body).map(|_| ())
}

async fn takeoff(
    State(st): State<Running>,
    Path(name): Path<String>,
    headers: HeaderMap,
    body: Bytes,
) -> Result<Json<Value>, ApiError> {
    authorize(&st, &headers)?;
    let b: TakeoffBody = parse(&body)?;
    command(
        &st,
        &name,
        Operator::Takeoff {
            altitude_m: b.altitude_m,
        },
    )
    .await
}

async fn hover(
    State(st): State<Running>,
    Path(name): Path<String>,
    headers: HeaderMap,
    body: Bytes,
) -> Result<Json<Value>, ApiError> {
    authorize(&st, &headers)?;
    no_body(&body)?;
    command(&st, &name, Operator::Hover).await
}

async fn land(
    State(st): State<Running>,
    Path(name): Path<String>,
    headers: HeaderMap,
    body: Bytes,
) -> Result<Json<Value>, ApiError> {
    authorize(&st, &headers)?;
    no_body(&body)?;
    command(&st, &name, Operator::Land).await
}

async fn track(
    State(st): State<Running>,
    Path(name): Path<String>,
    headers: HeaderMap,
    body: Bytes,
) -> Result<Json<Value>, ApiError> {
    authorize(&st, &headers)?;
    let spec: TrackSpec = parse(&body)?;
    if !(spec.standoff_m.is_finite() && (0.0..=STANDOFF_MAX_M).contains(&spec.standoff_m)) {
        return Err(ApiError::new(
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid",
            "standoff_m must be 0 to 10 m",
        ));
    }
    if let crate::supervisor::tick::Target::Point(p) = spec.target {
        if p.iter().any(|c| !c.is_finite() || c.abs() > POINT_LIMIT_M) {
            return Err(ApiError::new(
                StatusCode::UNPROCESSABLE_ENTITY,
                "invalid",
                "point must be finite and within 100 m",
            ));
        }
    }
    command(&st, &name, Operator::Track(spec)).await
}

async fn emergency_stop(
    State(st): State<Running>,
    Path(name): Path<String>,
    headers: HeaderMap,
    body: Bytes,
) -> Result<Json<Value>, ApiError> {
    authorize(&st, &headers)?;
    let b: StopBody = parse(&body)?;
    if !b.confirm {
        return Err(ApiError::new(
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid",
            "emergency stop needs {\"confirm\": true}",
        ));
    }
    command(&st, &name, Operator::EmergencyStop).await
}

/// Prometheus text exposition of the vehicles and the mocap source.
async fn metrics(State(st): State<Running>) -> impl IntoResponse {
    let mut out = String::new();
    write_vehicle_metrics(&mut out, &st);
    write_loop_metrics(&mut out, &st);
    write_api_metrics(&mut out, &st);
    write_mocap_metrics(&mut out, &st);
    (
        [(
            axum::http::header::CONTENT_TYPE,
            "text/plain; version=0.0.4",
        )],
        out,
    )
}

/// Per vehicle: armed, link, mocap age (the vehicle's own reports).
fn write_vehicle_metrics(out: &mut String, st: &Running) {
    use std::fmt::Write as _;
    let _ = writeln!(out, "# TYPE fieldpilot_vehicle_armed gauge");
    for s in statuses(st).iter() {
        let l = format!("vehicle=\"{}\"", s.name);
        let _ = writeln!(out, "fieldpilot_vehicle_armed{{{l}}} {}", u8::from(s.armed));
        let _ = writeln!(
            out,
            "fieldpilot_vehicle_link_connected{{{l}}} {}",
            u8::from(s.connected)
        );
        let _ = writeln!(
            out,
            "fieldpilot_vehicle_link_loss_percent{{{l}}} {}",
            s.loss_pct
        );
        let _ = writeln!(
            out,
            "fieldpilot_vehicle_link_foreign_messages_total{{{l}}} {}",
            s.foreign_messages
        );
        let _ = writeln!(
            out,
            "fieldpilot_vehicle_link_spoofed_messages_total{{{l}}} {}",
            s.spoofed_messages
        );
        let _ = writeln!(
            out,
            "fieldpilot_vehicle_link_garbage_bytes_total{{{l}}} {}",
            s.garbage_bytes
        );
        let _ = writeln!(
            out,
            "fieldpilot_vehicle_mode{{{l},mode=\"{}\"}} 1",
            serde_json::to_value(s.mode)
                .ok()
                .and_then(|v| v.as_str().map(str::to_string))
                .unwrap_or_default()
        );
        if let Some(a) = s.mocap_age_s {
            let _ = writeln!(out, "fieldpilot_vehicle_mocap_age_seconds{{{l}}} {a}");
        }
    }
}

/// The loop: period, jitter, clock lateness, step work, flight-log drops, mocap → setpoint.
fn write_loop_metrics(out: &mut String, st: &Running) {
    use std::fmt::Write as _;
    let sup = &st.supervisor;
    let summary = |out: &mut String, name: &str, labels: &str, s: crate::timing::Summary| {
        let sep = if labels.is_empty() { "" } else { "," };
        for (q, v) in [("0.5", s.p50), ("0.99", s.p99), ("1", s.max)] {
            let _ = writeln!(out, "{name}{{{labels}{sep}quantile=\"{q}\"}} {v}");
        }
        let _ = writeln!(out, "{name}_count{{{labels}}} {}", s.count);
        let _ = writeln!(out, "{name}_max_ever{{{labels}}} {}", s.max_ever);
    };
    let _ = writeln!(out, "# TYPE fieldpilot_tick_jitter_seconds summary");
    let _ = writeln!(out, "fieldpilot_tick_period_seconds {}", sup.period_s);
    summary(
        out,
        "fieldpilot_tick_jitter_seconds",
        "",
        sup.tick_jitter.summary(),
    );
    let _ = writeln!(out, "# TYPE fieldpilot_tick_clock_lateness_seconds summary");
    summary(
        out,
        "fieldpilot_tick_clock_lateness_seconds",
        "",
        sup.clock_lateness.summary(),
    );
    let _ = writeln!(out, "# TYPE fieldpilot_tick_busy_seconds summary");
    summary(
        out,
        "fieldpilot_tick_busy_seconds",
        "",
        sup.tick_busy.summary(),
    );
    if let Some(logs) = &sup.logs {
        let _ = writeln!(out, "# TYPE fieldpilot_flight_log_dropped_total counter");
        let _ = writeln!(
            out,
            "fieldpilot_flight_log_dropped_total {}",
            logs.dropped.load(std::sync::atomic::Ordering::Relaxed)
        );
    }
    let _ = writeln!(out, "# TYPE fieldpilot_mocap_to_setpoint_seconds summary");
    for (name, l) in &sup.latency {
        summary(
            out,
            "fieldpilot_mocap_to_setpoint_seconds",
            &format!("vehicle=\"{name}\""),
            l.summary(),
        );
    }
}

/// The API: rejected commands, refused requests and connections, open event streams.
fn write_api_metrics(out: &mut String, st: &Running) {
    use std::fmt::Write as _;
    if let Ok(m) = st.rejections.lock() {
        let _ = writeln!(out, "# TYPE fieldpilot_api_rejected_commands_total counter");
        for (code, n) in m.iter() {
            let _ = writeln!(
                out,
                "fieldpilot_api_rejected_commands_total{{error=\"{code}\"}} {n}"
            );
        }
    }
    if let Ok(m) = st.guard.refused.lock() {
        let _ = writeln!(out, "# TYPE fieldpilot_api_refused_requests_total counter");
        for (reason, n) in m.iter() {
            let _ = writeln!(
                out,
                "fieldpilot_api_refused_requests_total{{reason=\"{reason}\"}} {n}"
            );
        }
    }
    let _ = writeln!(
        out,
        "fieldpilot_api_refused_connections_total {}",
        st.guard
            .over_limit
            .load(std::sync::atomic::Ordering::Relaxed)
    );
    let _ = writeln!(
        out,
        "fieldpilot_api_event_streams {}",
        st.event_streams.load(std::sync::atomic::Ordering::Relaxed)
    );
}

/// The mocap source: frames, rate, latency, restarts, drops, rejections by reason.
fn write_mocap_metrics(out: &mut String, st: &Running) {
    use std::fmt::Write as _;
    let w = st.world.borrow();
    let _ = writeln!(out, "# TYPE fieldpilot_mocap_frames_total counter");
    let _ = writeln!(out, "fieldpilot_mocap_frames_total {}", w.stats.frames);
    let _ = writeln!(out, "fieldpilot_mocap_rate_hz {}", w.stats.rate_hz);
    if let Some(l) = w.stats.latency_s {
        let _ = writeln!(out, "fieldpilot_mocap_latency_seconds {l}");
    }
    let _ = writeln!(
        out,
        "fieldpilot_mocap_decode_errors_total {}",
        w.stats.decode_errors
    );
    let _ = writeln!(
        out,
        "fieldpilot_mocap_foreign_datagrams_total {}",
        w.stats.foreign_datagrams
    );
    let _ = writeln!(
        out,
        "fieldpilot_mocap_dropped_frames_total {}",
        w.stats.dropped_frames
    );
    for (reason, n) in &w.stats.rejected {
        let r = serde_json::to_value(reason)
            .ok()
            .and_then(|v| v.as_str().map(str::to_string))
            .unwrap_or_default();
        let _ = writeln!(out, "fieldpilot_mocap_rejected_total{{reason=\"{r}\"}} {n}");
    }
}

/// Server-sent events. Every 50 ms: `state` (the vehicles, as `GET /vehicles`) and `world` (as
/// `GET /world`); as they happen: `mode` (`{"vehicle", "from", "to", "failsafe"}`), `failsafe`
/// (`{"vehicle", "failsafe", "mode"}`, when one fires) and `rejected` (a refused command:
/// `{"vehicle", "command", "status", "error", "message"}`).
async fn events(State(st): State<Running>) -> Response {
    use crate::supervisor::machine::{Failsafe, Mode};
    use axum::response::sse::{Event, KeepAlive, Sse};
    use std::sync::atomic::Ordering;
    /// Counts the stream as open until it is dropped (the client went away or the daemon stops).
    struct Open(std::sync::Arc<std::sync::atomic::AtomicUsize>);
    impl Drop for Open {
        fn drop(&mut self) {
            self.0.fetch_sub(1, Ordering::AcqRel);
        }
    }
    struct Feed {
        st: Running,
        tick: tokio::time::Interval,
        notices: tokio::sync::broadcast::Receiver<Value>,
        last: Vec<(String, Mode, Option<Failsafe>)>,
        _open: Open,
    }
    if st.event_streams.fetch_add(1, Ordering::AcqRel) >= st.max_event_streams {
        st.event_streams.fetch_sub(1, Ordering::AcqRel);
        tracing::warn!(
            max = st.max_event_streams,
            "refusing an event stream: at [api] max_event_streams"
        );
        return ApiError::new(
            StatusCode::SERVICE_UNAVAILABLE,
            "too_many_event_streams",
            format!(
                "at most {} event streams are served at once ([api] max_event_streams)",
                st.max_event_streams
            ),
        )
        .into_response();
    }
    let feed = Feed {
        notices: st.notices.subscribe(),
        tick: tokio::time::interval(std::time::Duration::from_millis(50)),
        last: Vec::new(),
        _open: Open(st.event_streams.clone()),
        st,
    };
    let stream = futures_util::stream::unfold(feed, |mut f| async move {
        let mut events = Vec::new();
        tokio::select! {
            _ = f.st.stopping.cancelled() => return None,
            n = f.notices.recv() => match n {
                Ok(v) => events.push(Event::default().event("rejected").data(v.to_string())),
                Err(tokio::sync::broadcast::error::RecvError::Lagged(k)) => {
                    tracing::warn!(missed = k, "an SSE client fell behind on rejected-command events");
                }
                Err(tokio::sync::broadcast::error::RecvError::Closed) => return None,
            },
            _ = f.tick.tick() => {
                let now = statuses(&f.st);
                for (i, s) in now.iter().enumerate() {
                    // The list keeps its order: the vehicle's own place first.
                    let at = match f.last.get(i) {
                        Some((n, _, _)) if **n == *s.name => Some(i),
                        _ => f.last.iter().position(|(n, _, _)| **n == *s.name),
                    };
                    match at.and_then(|k| f.last.get_mut(k)) {
                        Some((_, m, fs)) => {
                            if *m != s.mode {
                                events.push(Event::default().event("mode").data(
                                    json!({"vehicle": &*s.name, "from": *m, "to": s.mode, "failsafe": s.failsafe}).to_string(),
                                ));
                                *m = s.mode;
                            }
                            if *fs != s.failsafe {
                                if s.failsafe.is_some() {
                                    events.push(Event::default().event("failsafe").data(
                                        json!({"vehicle": &*s.name, "failsafe": s.failsafe, "mode": s.mode}).to_string(),
                                    ));
                                }
                                *fs = s.failsafe;
                            }
                        }
                        None => f.last.push((s.name.to_string(), s.mode, s.failsafe)),
                    }
                }
                let list: Vec<VehicleView> = now.iter().map(|s| vehicle_view(s, MOCAP_TIMEOUT_S)).collect();
                events.push(Event::default().event("state").data(serde_json::to_string(&list).unwrap_or_default()));
                events.push(Event::default().event("world").data(world_json(&f.st).to_string()));
            }
        }
        Some((
            futures_util::stream::iter(events.into_iter().map(Ok::<_, std::convert::Infallible>)),
            f,
        ))
    });
    use futures_util::StreamExt as _;
    Sse::new(stream.flatten())
        .keep_alive(KeepAlive::default())
        .into_response()
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields, rename_all = "snake_case")]
enum FaultKind {
    /// The body is reported untracked by the rig (the vehicle: mocap lost; the wand: target lost).
    MocapDropout,
    /// The mock vehicle goes silent both ways (a Wi-Fi drop-out).
    LinkOutage,
    /// The pilot flips the RC mode switch to position hold: the vehicle leaves offboard/guided
    /// by itself (`duration_s` is not used).
    RcModeSwitch,
    /// The vehicle denies take-offs for `duration_s` (a failing pre-flight check).
    RefuseTakeoff,
}

crate::api_type! {
    /// `POST /mock/faults`.
    #[derive(Deserialize)]
    #[serde(deny_unknown_fields)]
    struct FaultBody {
        fault: FaultKind,
        /// A body name (mocap_dropout) or a vehicle name (link_outage).
        target: String,
        duration_s: f64,
    }
}

impl Schema for FaultKind {
    fn schema() -> Value {
        json!({"type": "string", "enum": ["mocap_dropout", "link_outage", "rc_mode_switch", "refuse_takeoff"]})
    }
}

/// `POST /mock/faults`: injects a fault into the in-process mock lab (failsafe drills).
async fn mock_fault(
    State(st): State<Running>,
    headers: HeaderMap,
    body: Bytes,
) -> Result<Json<Value>, ApiError> {
    authorize(&st, &headers)?;
    let f: FaultBody = parse(&body)?;
    let Some(lab) = &st.mock else {
        return Err(ApiError::new(
            StatusCode::NOT_FOUND,
            "no_mock_lab",
            "faults can only be injected into the mock lab",
        ));
    };
    if !(f.duration_s.is_finite() && f.duration_s > 0.0 && f.duration_s <= FAULT_DURATION_MAX_S) {
        return Err(ApiError::new(
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid",
            "duration_s must be more than 0 and at most 60 s",
        ));
    }
    let unknown = |what: &str| {
        ApiError::new(
            StatusCode::NOT_FOUND,
            "unknown_target",
            format!("the mock lab has no {what} {:?}", f.target),
        )
    };
    match f.fault {
        FaultKind::MocapDropout => {
            if !lab.bodies.contains(&f.target) {
                return Err(unknown("body"));
            }
            let until = st.base.elapsed().as_secs_f64() + f.duration_s;
            if let Ok(mut h) = lab.hidden.lock() {
                h.push((f.target.clone(), until));
            }
        }
        FaultKind::LinkOutage | FaultKind::RcModeSwitch | FaultKind::RefuseTakeoff => {
            let Some((_, v)) = lab.vehicles.iter().find(|(n, _)| *n == f.target) else {
                return Err(unknown("vehicle"));
            };
            let d = std::time::Duration::from_secs_f64(f.duration_s);
            match f.fault {
                FaultKind::LinkOutage => v.outage(d),
                FaultKind::RcModeSwitch => {
                    v.rc_switch_to_hold();
                }
                _ => {
                    v.refuse_takeoff(true);
                    let v = v.clone();
                    tokio::spawn(async move {
                        tokio::time::sleep(d).await;
                        v.refuse_takeoff(false);
                    });
                }
            }
        }
    }
    tracing::warn!(target_name = %f.target, duration_s = f.duration_s, "mock lab: fault injected");
    Ok(Json(
        json!({"injected": true, "target": f.target, "duration_s": f.duration_s}),
    ))
}

crate::api_type! {
    /// `POST /obstacles`.
    #[derive(Deserialize)]
    #[serde(deny_unknown_fields)]
    struct NewObstacle {
        position_ned: [f64; 3],
        radius_m: f64,
    }
}

async fn list_obstacles(State(st): State<Running>) -> Json<Value> {
    Json(json!(*st.supervisor.virtual_obstacles.borrow()))
}

async fn add_obstacle(
    State(st): State<Running>,
    headers: HeaderMap,
    body: Bytes,
) -> Result<(StatusCode, Json<Value>), ApiError> {
    authorize(&st, &headers)?;
    let o: NewObstacle = parse(&body)?;
    if o.position_ned
        .iter()
        .any(|c| !c.is_finite() || c.abs() > POINT_LIMIT_M)
        || !(o.radius_m.is_finite() && (0.0..=OBSTACLE_RADIUS_MAX_M).contains(&o.radius_m))
    {
        return Err(ApiError::new(
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid",
            "position_ned within 100 m and radius_m 0 to 10 m",
        ));
    }
    let mut created = None;
    st.supervisor.virtual_obstacles.send_modify(|list| {
        if list.len() < 1000 {
            let id = list.iter().map(|x| x.id).max().map_or(1, |m| m + 1);
            let v = crate::supervisor::tick::VirtualObstacle {
                id,
                position_ned: o.position_ned,
                radius_m: o.radius_m,
            };
            list.push(v);
            created = Some(v);
        }
    });
    match created {
        Some(v) => Ok((StatusCode::CREATED, Json(json!(v)))),
        None => Err(ApiError::new(
            StatusCode::CONFLICT,
            "too_many",
            "at most 1000 virtual obstacles",
        )),
    }
}

async fn delete_obstacle(
    State(st): State<Running>,
    headers: HeaderMap,
    Path(id): Path<u32>,
) -> Result<StatusCode, ApiError> {
    authorize(&st, &headers)?;
    let mut found = false;
    st.supervisor.virtual_obstacles.send_modify(|list| {
        let before = list.len();
        list.retain(|x| x.id != id);
        found = list.len() != before;
    });
    if found {
        Ok(StatusCode::NO_CONTENT)
    } else {
        Err(ApiError::new(
            StatusCode::NOT_FOUND,
            "unknown_obstacle",
            format!("no virtual obstacle {id}"),
        ))
    }
}

fn schema_of<T: Schema>() -> Value {
    T::schema()
}

fn list_of<T: Schema>() -> Value {
    Vec::<T>::schema()
}

fn injected() -> Value {
    json!({"type": "object", "properties": {"injected": {"type": "boolean"}, "target": {"type": "string"}, "duration_s": {"type": "number"}}})
}

fn lab_schema() -> Value {
    json!({"type": "object", "properties": {
        "geofence": {"anyOf": [{"type": "object", "properties": {"min": <[f64; 3]>::schema(), "max": <[f64; 3]>::schema()}}, {"type": "null"}]},
        "waypoints": {"anyOf": [crate::daemon::WaypointPlan::schema(), {"type": "null"}]},
        "rate_hz": {"type": "number"}, "token_required": {"type": "boolean"}, "mock": {"type": "boolean"},
        "vehicles": {"type": "array", "items": {"type": "object", "properties": {
            "name": {"type": "string"}, "flavour": {"type": "string"}, "controller": {"type": "string"},
            "radius_m": {"type": "number"}, "influence_m": {"type": "number"}, "safe_distance_m": {"type": "number"}}}},
    }})
}

/// Limits the handlers enforce, shared with the OpenAPI document.
const STANDOFF_MAX_M: f64 = 10.0;
const POINT_LIMIT_M: f64 = 100.0;
const OBSTACLE_RADIUS_MAX_M: f64 = 10.0;
const FAULT_DURATION_MAX_S: f64 = 60.0;

fn takeoff_request() -> Value {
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

fn stop_request() -> Value {
    let mut s = StopBody::schema();
    s["properties"]["confirm"] = json!({"const": true});
    s
}

fn track_request() -> Value {
    let mut s = crate::supervisor::tick::TrackSpec::schema();
    crate::openapi::bound(&mut s, "standoff_m", Some(0.0), Some(STANDOFF_MAX_M), false);
    s["properties"]["target"] = crate::supervisor::tick::target_one_of(POINT_LIMIT_M);
    s
}

fn obstacle_request() -> Value {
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

fn fault_request() -> Value {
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

/// Every route (the router below and this table are checked against each other in tests).
pub fn operations() -> Vec<crate::openapi::Operation> {
    use crate::openapi::Operation as Op;
    use crate::openapi::Reply::{Empty as NoBody, Json as J, Text};
    let cmd = &[404, 409, 422, 503, 504][..];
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
            summary: "hold the current position (body {})",
            request: Some(schema_of::<Empty>),
            reply: J(200, schema_of::<VehicleView>),
            errors: cmd,
        },
        Op {
            method: "post",
            path: "/vehicles/{name}/land",
            summary: "land; answers once the vehicle accepted (body {})",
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

fn openapi_schema() -> Value {
    json!({"type": "object", "required": ["openapi", "paths"]})
}

async fn openapi_json(State(st): State<Running>) -> Json<Value> {
    Json(crate::openapi::document(
        &operations(),
        ErrorBody::schema(),
        st.token.is_some(),
    ))
}

async fn not_found(uri: axum::http::Uri) -> ApiError {
    ApiError::new(
        StatusCode::NOT_FOUND,
        "not_found",
        format!("no such path: {}", uri.path()),
    )
}

/// The router, callable from tests without a server.
pub fn app(state: Running) -> Router {
    let guard = state.guard.clone();
    let commands = Router::new()
        .route("/api/v1/vehicles/{name}/takeoff", post(takeoff))
        .route("/api/v1/vehicles/{name}/hover", post(hover))
        .route("/api/v1/vehicles/{name}/land", post(land))
        .route("/api/v1/vehicles/{name}/track", post(track))
        .route(
            "/api/v1/vehicles/{name}/emergency-stop",
            post(emergency_stop),
        )
        .route_layer(axum::middleware::from_fn_with_state(
            state.clone(),
            note_rejections,
        ));
    Router::new()
        .merge(commands)
        .route("/", get(crate::web::index))
        .route("/app.js", get(crate::web::app_js))
        .route("/style.css", get(crate::web::style_css))
        .route("/api/v1/health", get(health))
        .route("/api/v1/lab", get(lab))
        .route("/api/v1/vehicles", get(vehicles))
        .route("/api/v1/vehicles/{name}", get(vehicle))
        .route("/api/v1/world", get(world))
        .route("/api/v1/metrics", get(metrics))
        .route("/api/v1/obstacles", get(list_obstacles).post(add_obstacle))
        .route(
            "/api/v1/obstacles/{id}",
            axum::routing::delete(delete_obstacle),
        )
        .route("/api/v1/events", get(events))
        .route("/api/v1/mock/faults", post(mock_fault))
        .route("/api/v1/openapi.json", get(openapi_json))
        .fallback(not_found)
        .layer(DefaultBodyLimit::max(16 * 1024))
        .layer(axum::middleware::from_fn_with_state(
            guard,
            crate::api_guard::guard,
        ))
        .with_state(state)
}
