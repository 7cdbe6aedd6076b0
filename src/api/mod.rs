//! The HTTP API (axum), JSON under `/api/v1`. Handlers are thin: they parse, call the
//! supervisor, and map its typed errors to status codes with a JSON body
//! `{"error": "<code>", "message": "…"}` — 400 malformed, 422 invalid or unknown target, 401
//! missing token, 404 unknown vehicle, 409 wrong state, no link, no mocap, target not tracked or
//! refused by the vehicle, 503 with `Retry-After` only for the daemon's own passing state (the pose
//! not settled yet, a connection or stream limit), 504 the vehicle did not answer. Request bodies
//! are limited to 16 KiB.

mod commands;
mod error;
mod events;
mod faults;
mod gains;
pub mod guard;
mod identify;
mod metrics;
mod spec;
mod state;
mod vehicles;
mod world;

use axum::body::Bytes;
use axum::extract::DefaultBodyLimit;
use axum::http::{HeaderMap, StatusCode};
use axum::routing::{get, post};
use axum::{Json, Router};
use commands::*;
pub use commands::{external, Refused};
use error::*;
use events::*;
use faults::*;
use metrics::*;
use serde::Serialize;
pub use spec::POINT_LIMIT_M;
use spec::*;
pub use state::{MockLab, Ros2Stats, Running};
pub use vehicles::FleetJson;
use vehicles::*;
pub use world::WorldJson;
use world::*;

/// A JSON body made already (the shared vehicles' list, the world), sent as it is.
fn json_bytes(body: Bytes) -> axum::response::Response {
    use axum::response::IntoResponse as _;
    (
        [(axum::http::header::CONTENT_TYPE, "application/json")],
        body,
    )
        .into_response()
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

const MOCAP_TIMEOUT_S: f64 = 0.25;

async fn health(axum::extract::State(st): axum::extract::State<Running>) -> Json<Health> {
    let recording = match &st.recorder {
        None => RecordingView {
            state: "off".into(),
            path: None,
            files: Vec::new(),
            messages: 0,
            dropped: 0,
            bytes: 0,
            error: None,
        },
        Some(r) => {
            let s = r.status();
            let shown = |p: &std::path::Path| p.display().to_string();
            RecordingView {
                state: serde_json::to_value(&s.state)
                    .ok()
                    .and_then(|v| v.as_str().map(str::to_string))
                    .unwrap_or_default(),
                path: s.path.as_deref().map(shown),
                files: s.files.iter().map(|p| shown(p)).collect(),
                messages: s.messages,
                dropped: s.dropped,
                bytes: s.bytes,
                error: s.error,
            }
        }
    };
    let flight_logs = match &st.supervisor.logs {
        None => FlightLogsView {
            state: "off".into(),
            failures: 0,
            error: None,
            dropped_rows: 0,
        },
        Some(l) => {
            let h = l.health.lock().map(|h| h.clone()).unwrap_or_default();
            FlightLogsView {
                state: if h.failing { "failing" } else { "ok" }.into(),
                failures: h.failures,
                error: h.error,
                dropped_rows: l.dropped.load(std::sync::atomic::Ordering::Relaxed),
            }
        }
    };
    Json(Health {
        status: "ok".into(),
        recording,
        flight_logs,
    })
}

/// A command without options: an empty body or `{}`. The content-type check (every POST is
/// `application/json`, [`guard`]) is what keeps HTML forms and `text/plain` requests out; an empty
/// JSON-typed body adds no risk, and a land is never refused for a missing `{}`.
fn no_body(body: &Bytes) -> Result<(), ApiError> {
    if body.iter().all(|b| b.is_ascii_whitespace()) {
        return Ok(());
    }
    parse::<Empty>(body).map(|_| ())
}

/// The fuzzing campaign's HTTP target ([`crate::fuzzing::http_body`]): `body` as every JSON body
/// the API takes, through the same parser and the range checks after it.
#[doc(hidden)]
pub fn fuzz_body(body: &[u8]) {
    let b = Bytes::copy_from_slice(body);
    let _ = parse::<commands::TakeoffBody>(&b);
    let _ = parse::<commands::StopBody>(&b);
    let _ = parse::<faults::FaultBody>(&b);
    if let Ok(spec) = parse::<crate::supervisor::tick::TrackSpec>(&b) {
        let _ = commands::check_track(&spec);
    }
    if let Ok(o) = parse::<world::NewObstacle>(&b) {
        let _ = world::check_obstacle(&o);
    }
    let _ = no_body(&b);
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
        .route(
            "/api/v1/vehicles/{name}/identify",
            post(identify::start).get(identify::state),
        )
        .route(
            "/api/v1/vehicles/{name}/gains",
            post(gains::apply).get(gains::state),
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
            state.clone(),
            record_requests,
        ))
        .layer(axum::middleware::from_fn_with_state(guard, guard::guard))
        .with_state(state)
}

crate::api_type! {
    #[derive(Serialize)]
    struct Health {
        status: String,
        /// The session recording.
        recording: RecordingView,
        /// The flight logs (`log_dir`).
        flight_logs: FlightLogsView,
    }
}

crate::api_type! {
    /// The flight logs (`log_dir`, docs/daemon.md): a full, read-only or failing log directory
    /// shows here; the flight goes on, and the session recording still holds it.
    #[derive(Serialize)]
    struct FlightLogsView {
        /// `off` (no `log_dir`), `ok`, `failing` (the last open, write or flush failed).
        state: String,
        /// Opens, writes, flushes and closes that failed.
        failures: u64,
        /// The last failure.
        error: Option<String>,
        /// Rows dropped because the disk did not keep up (a slow disk: the loop never waits).
        dropped_rows: u64,
    }
}

crate::api_type! {
    /// The session recording (`[record]`, docs/recording.md).
    #[derive(Serialize)]
    struct RecordingView {
        /// `off` (`[record] enabled = false`), `recording`, `failed` (a write failed: the
        /// flight goes on unrecorded; `error` says why), `closed`.
        state: String,
        /// The file being written.
        path: Option<String>,
        /// This session's files in order (a new one past `max_bytes`).
        files: Vec<String>,
        messages: u64,
        /// Records lost: the queue was full, or the recording had stopped.
        dropped: u64,
        bytes: u64,
        error: Option<String>,
    }
}
