//! `POST /vehicles/{name}/{takeoff,hover,land,track,emergency-stop}`: the operator's commands, and
//! the one place a refused command is logged, counted and broadcast.

use super::Running;
use super::*;
use crate::supervisor::tick::{Operator, TrackSpec};
use axum::body::Bytes;
use axum::extract::{Path, State};
use axum::http::{HeaderMap, StatusCode};
use axum::response::Response;
use axum::Json;
use serde::Deserialize;
use serde_json::{json, Value};

crate::api_type! {
    /// `POST …/takeoff`.
    #[derive(Deserialize)]
    #[serde(deny_unknown_fields)]
    pub(super) struct TakeoffBody {
        altitude_m: f64,
    }
}

crate::api_type! {
    /// `POST …/hover` and `…/land`: an empty body, or `{}`.
    #[derive(Deserialize)]
    #[serde(deny_unknown_fields)]
    pub(super) struct Empty {}
}

crate::api_type! {
    /// `POST …/emergency-stop`.
    #[derive(Deserialize)]
    #[serde(deny_unknown_fields)]
    pub(super) struct StopBody {
        confirm: bool,
    }
}

/// Wraps the command routes (`POST /vehicles/{name}/{command}`): a refused command is logged,
/// counted by error code (`/metrics`) and broadcast as an SSE `rejected` event, in one place.
/// Records every request that may change state (any method but GET, HEAD, OPTIONS) in the
/// session recording, on `/api/requests`: method, path, body, the answer's status and body,
/// and who sent it. The body is read here whole (at most the API's 16 KiB limit, or 413).
pub(super) async fn record_requests(
    State(st): State<Running>,
    req: axum::extract::Request,
    next: axum::middleware::Next,
) -> Response {
    use axum::http::Method;
    let Some(chan) = st.requests_chan.clone() else {
        return next.run(req).await;
    };
    if matches!(*req.method(), Method::GET | Method::HEAD | Method::OPTIONS) {
        return next.run(req).await;
    }
    let at = std::time::Instant::now();
    let method = req.method().to_string();
    let path = req.uri().path().to_string();
    let remote = req
        .extensions()
        .get::<axum::extract::ConnectInfo<super::guard::Remote>>()
        .map(|c| c.0 .0.to_string())
        .unwrap_or_default();
    let (head, body) = req.into_parts();
    let body = match axum::body::to_bytes(body, 16 * 1024).await {
        Ok(b) => b,
        Err(_) => {
            let e = ApiError::new(
                StatusCode::PAYLOAD_TOO_LARGE,
                "body_too_large",
                "the request body is over 16 KiB",
            );
            chan.log(
                at,
                crate::record::Payload::Json(serde_json::json!({
                    "method": method, "path": path, "body": "", "status": 413,
                    "response": "", "remote": remote,
                })),
            );
            return axum::response::IntoResponse::into_response(e);
        }
    };
    let resp = next
        .run(axum::extract::Request::from_parts(
            head,
            axum::body::Body::from(body.clone()),
        ))
        .await;
    let (rhead, rbody) = resp.into_parts();
    // Our own answers are small JSON; a larger one is passed on unrecorded.
    let rbytes = match axum::body::to_bytes(rbody, 64 * 1024).await {
        Ok(b) => b,
        Err(_) => axum::body::Bytes::new(),
    };
    chan.log(
        at,
        crate::record::Payload::Json(serde_json::json!({
            "method": method,
            "path": path,
            "body": String::from_utf8_lossy(&body),
            "status": rhead.status.as_u16(),
            "response": String::from_utf8_lossy(&rbytes),
            "remote": remote,
        })),
    );
    Response::from_parts(rhead, axum::body::Body::from(rbytes))
}

pub(super) async fn note_rejections(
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
pub(super) async fn command(
    st: &Running,
    name: &str,
    op: Operator,
) -> Result<Json<Value>, ApiError> {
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

pub(super) async fn takeoff(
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

pub(super) async fn hover(
    State(st): State<Running>,
    Path(name): Path<String>,
    headers: HeaderMap,
    body: Bytes,
) -> Result<Json<Value>, ApiError> {
    authorize(&st, &headers)?;
    no_body(&body)?;
    command(&st, &name, Operator::Hover).await
}

pub(super) async fn land(
    State(st): State<Running>,
    Path(name): Path<String>,
    headers: HeaderMap,
    body: Bytes,
) -> Result<Json<Value>, ApiError> {
    authorize(&st, &headers)?;
    no_body(&body)?;
    command(&st, &name, Operator::Land).await
}

pub(super) async fn track(
    State(st): State<Running>,
    Path(name): Path<String>,
    headers: HeaderMap,
    body: Bytes,
) -> Result<Json<Value>, ApiError> {
    authorize(&st, &headers)?;
    let spec: TrackSpec = parse(&body)?;
    check_track(&spec)?;
    command(&st, &name, Operator::Track(spec)).await
}

/// A track request's ranges (its shape is the type's): standoff, a point's coordinates.
pub(super) fn check_track(spec: &TrackSpec) -> Result<(), ApiError> {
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
    Ok(())
}

pub(super) async fn emergency_stop(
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

/// A refused command from outside HTTP: the status and error code the HTTP API would answer.
#[derive(Clone, Debug, PartialEq)]
pub struct Refused {
    pub status: u16,
    pub code: &'static str,
    pub message: String,
}

/// A command from outside HTTP (the ROS 2 node): the HTTP API's checks and state rules, and
/// its logging, counting (`/metrics`), `rejected` event and recording (on `/api/requests`, the
/// method naming the source, the path the topic or service it came on, `remote` the source).
/// Answers the vehicle as `GET /vehicles/{name}` shows it.
pub async fn external(
    st: &Running,
    source: &'static str,
    path: &str,
    vehicle: &str,
    op: Operator,
) -> Result<Value, Refused> {
    let at = std::time::Instant::now();
    let (what, body) = describe(&op);
    let out = async {
        if let Operator::Track(spec) = &op {
            check_track(spec)?;
        }
        command(st, vehicle, op).await
    }
    .await;
    let (status, response) = match &out {
        Ok(Json(v)) => (200u16, v.clone()),
        Err(e) => (
            e.status.as_u16(),
            json!({"error": e.code, "message": e.message}),
        ),
    };
    if let Some(chan) = &st.requests_chan {
        chan.log(
            at,
            crate::record::Payload::Json(json!({
                "method": source.to_uppercase(), "path": path, "body": body.to_string(),
                "status": status, "response": response.to_string(), "remote": source,
            })),
        );
    }
    match out {
        Ok(Json(v)) => Ok(v),
        Err(e) => {
            tracing::warn!(
                vehicle,
                command = what,
                source,
                status,
                error = e.code,
                message = e.message,
                "command rejected"
            );
            if let Ok(mut m) = st.rejections.lock() {
                *m.entry(e.code.to_string()).or_insert(0) += 1;
            }
            let _ = st.notices.send(json!({
                "vehicle": vehicle, "command": what, "status": status,
                "error": e.code, "message": e.message, "source": source,
            }));
            Err(Refused {
                status,
                code: e.code,
                message: e.message,
            })
        }
    }
}

/// A command's name and its body as the HTTP API would take it (for the recording).
fn describe(op: &Operator) -> (&'static str, Value) {
    match op {
        Operator::Takeoff { altitude_m } => ("takeoff", json!({ "altitude_m": altitude_m })),
        Operator::Hover => ("hover", json!({})),
        Operator::Land => ("land", json!({})),
        Operator::EmergencyStop => ("emergency-stop", json!({"confirm": true})),
        Operator::Track(spec) => ("track", serde_json::to_value(spec).unwrap_or(Value::Null)),
        Operator::Tune(t) => ("gains", serde_json::to_value(t).unwrap_or(Value::Null)),
    }
}
